"""What an operator types and sets, checked before anything starts: one line each, exit code 2.

Every command-line parser of the project is a :class:`OneLineParser`; timeouts go through
:func:`seconds`; :func:`check_environment` reads every ``COSIM_*`` variable a process uses, so that
a bad one is refused before a process is started or a file is created (the Zenoh settings
themselves are checked where they are applied, by :mod:`cosim.transport`, with the same words).
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
from collections.abc import Callable
from typing import NoReturn

STEP_TIMEOUT_RANGE = (0.05, 3600.0)  # s: below, a loaded machine's scheduling alone would trip it
INIT_TIMEOUT_RANGE = (0.5, 86400.0)  # s: the participants' start (imports, kernel compilation) takes seconds

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"  # where a process connects or listens when no flag or COSIM_* says


class UserError(Exception):
    """A mistake in the command line or its inputs: printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse without the usage block on a mistake: the caller prints one line and exits 2."""

    def error(self, message: str) -> NoReturn:
        raise UserError(f"{self.prog}: {message}")


def seconds(flag: str, lo: float, hi: float) -> Callable[[str], float]:
    """An argparse ``type``: a finite duration in [lo, hi] seconds."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not lo <= value <= hi:  # nan fails both
            raise UserError(f"{flag} = {text}: expected seconds in [{lo:g}, {hi:g}]")
        return value

    return parse


_FLAGS = ("", "0", "1", "false", "true", "no", "yes")


def add_bus_flags(p: argparse.ArgumentParser, *, run: str | None = "env", endpoints: bool = True, mode: bool = False,
                  connect: str = "Zenoh endpoint(s) to connect to", listen: str = "Zenoh endpoint(s) to listen on",
                  connect_default: str = "", listen_default: str = "", prefix: str = "") -> None:
    """``--run``, ``--connect``, ``--listen`` and ``--mode``: which run and which Zenoh bus a
    command joins, defined here once for every parser (the node, the master, the CLI's commands).

    ``run``: ``"env"`` (default ``COSIM_RUN``, else ``default``: a process started by hand or in
    a container), ``"required"`` (an observer of a given run), ``None`` (no ``--run``), or any
    other text: its help, for a command that makes up a run id when none is given. The defaults
    say what an endpoint flag means when it is left out; ``prefix`` the option it goes with."""
    if run == "env":
        p.add_argument("--run", default=os.environ.get("COSIM_RUN", "default"), help="run id (env COSIM_RUN)")
    elif run == "required":
        p.add_argument("--run", required=True, help="run id")
    elif run is not None:
        p.add_argument("--run", help=run)
    if endpoints:
        for flag, what, default in (("connect", connect, connect_default), ("listen", listen, listen_default)):
            env = f"env COSIM_{flag.upper()}" + (f"; default {default}" if default else "")
            p.add_argument(f"--{flag}", action="append", help=f"{prefix}{what} ({env})")
    if mode:
        p.add_argument("--mode", default=os.environ.get("COSIM_MODE", "peer"), choices=("peer", "client"),
                       help="Zenoh session mode (env COSIM_MODE; default peer)")


def check_environment(environ: dict[str, str] | None = None) -> None:
    """Every ``COSIM_*`` variable the processes read (and ``ZENOH_RUNTIME``), refused with one line (a
    :class:`~cosim.transport.ConfigError`) if it is set to something they cannot use."""
    from cosim.transport import ConfigError, check_endpoint, check_run_id, check_runtime, env_settings, split_endpoints

    env = os.environ if environ is None else environ

    def get(name: str) -> str:
        return env.get(name, "").strip()

    for name in ("COSIM_LISTEN", "COSIM_CONNECT"):
        for endpoint in split_endpoints(get(name)):
            check_endpoint(endpoint, name)
    if get("COSIM_MODE") not in ("", "peer", "client"):
        raise ConfigError(f"COSIM_MODE = {get('COSIM_MODE')!r}: expected peer or client")
    if get("COSIM_RUN"):
        check_run_id(get("COSIM_RUN"), "COSIM_RUN")
    for name in ("COSIM_LOWLATENCY", "COSIM_INSECURE", "COSIM_ZENOH_AUTH", "COSIM_SEAL", "COSIM_WIRED",
                 "COSIM_LAUNCH_FORK"):
        if get(name).lower() not in _FLAGS:
            raise ConfigError(f"{name} = {get(name)!r}: expected 1 or 0 (true/false, yes/no)")
    check_runtime(env.get("ZENOH_RUNTIME", ""))
    spin = get("COSIM_SPIN_S")
    if spin:
        try:
            value = float(spin)
        except ValueError:
            value = math.nan
        if not 0 <= value <= 0.1:
            raise ConfigError(f"COSIM_SPIN_S = {spin!r}: expected seconds in [0, 0.1], e.g. 0.002")
    try:
        shlex.split(get("COSIM_SET"))
    except ValueError as exc:
        raise ConfigError(f"COSIM_SET = {get('COSIM_SET')!r}: expected space-separated KEY=VALUE ({exc})") from None
    if environ is None:
        env_settings([], [])  # COSIM_LEASE_S, COSIM_TLS_*: the values; which endpoints need TLS comes later
