"""Operator mistakes (issue 12, section 5): each gives one line naming the value, exit code 2,
and leaves nothing half-written: the --out it names is not created, an existing one untouched.

Every case runs the real command line as a subprocess, the way an operator meets it; the cases run
a few at a time (each is mostly Python's start-up) and are checked one by one.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from cosim.transport import free_port

ROOT = Path(__file__).resolve().parents[1]
SHORT = str(ROOT / "scenarios" / "short.toml")
TINY = ("--set", "scenario.duration_s=0.01")


@dataclass
class Case:
    argv: list[str]  # after `python -m cosim.cli`; OUT, FILE, RUNDIR, REC, SWEEP are placeholders
    needles: tuple[str, ...]
    env: dict[str, str] = field(default_factory=dict)


def mono(*extra: str) -> list[str]:
    return ["mono", SHORT, "--out", "OUT", "--quiet", *extra]


def launch(*extra: str) -> list[str]:
    return ["launch", SHORT, "--out", "OUT", "--quiet", *TINY, *extra]


CASES: dict[str, Case] = {
    # run ids
    "launch-bad-run": Case(launch("--run", "bad id"), ("--run = 'bad id'", "run id of 1-64 characters")),
    "view-bad-run": Case(["view", "--run", "bad id", "--rerun", "save", "OUT/v.rrd"], ("--run = 'bad id'",)),
    "replay-bus-bad-new-run": Case(["replay", "REC", "--bus", "--new-run", "bad id"], ("--new-run = 'bad id'",)),
    "mono-bad-run": Case(mono("--run", "bad/id"), ("--run = 'bad/id'",)),
    "record-bad-run": Case(["record", "--run", "a b", "--out", "OUT/r.mcap"], ("--run = 'a b'",)),
    # --out
    "mono-out-is-a-file": Case(["mono", SHORT, "--out", "FILE", "--quiet"], ("--out", "is a file")),
    "run-out-is-a-file": Case(["run", SHORT, "--out", "FILE", "--quiet"], ("--out", "is a file")),
    "launch-out-is-a-file": Case(["launch", SHORT, "--out", "FILE", "--quiet"], ("--out", "is a file")),
    "mono-out-under-a-file": Case(["mono", SHORT, "--out", "FILE/sub", "--quiet"], ("--out", "cannot create")),
    "mono-out-holds-a-run": Case(["mono", SHORT, "--out", "RUNDIR", "--quiet"],
                                 ("--out", "already holds a run", "--force")),
    "run-out-holds-a-run": Case(["run", SHORT, "--out", "RUNDIR", "--quiet"], ("already holds a run",)),
    "launch-out-holds-a-run": Case(["launch", SHORT, "--out", "RUNDIR", "--quiet"], ("already holds a run",)),
    "master-out-holds-a-run": Case(["master", SHORT, "--out", "RUNDIR", "--listen", "LISTEN", "--quiet"],
                                   ("already holds a run",)),
    "sweep-out-holds-a-sweep": Case(["sweep", SHORT, "--h", "1e-4", "--out", "SWEEP"], ("already holds a run",
                                                                                       "sweep.json")),
    # timeouts
    "master-init-timeout-nan": Case(["master", SHORT, "--out", "OUT", "--init-timeout", "nan"],
                                    ("--init-timeout = nan", "seconds in [")),
    "master-step-timeout-nan": Case(["master", SHORT, "--out", "OUT", "--step-timeout", "nan"],
                                    ("--step-timeout = nan",)),
    "master-step-timeout-inf": Case(["master", SHORT, "--out", "OUT", "--step-timeout", "inf"],
                                    ("--step-timeout = inf",)),
    "master-step-timeout-negative": Case(["master", SHORT, "--out", "OUT", "--step-timeout=-1"],
                                         ("--step-timeout = -1",)),
    "launch-step-timeout-nan": Case(launch("--step-timeout", "nan"), ("--step-timeout = nan",)),
    "robot-init-timeout-nan": Case(["robot", "--init-timeout", "nan"], ("--init-timeout = nan",)),
    "workpiece-unknown-option": Case(["workpiece", "--bogus"], ("unrecognized arguments: --bogus",)),
    # scenario values out of their ranges
    "micro-step-1e-300": Case(mono("--set", "scenario.micro_step_s=1e-300"),
                              ("scenario.micro_step_s = 1e-300", "[1e-08, 0.001] s")),
    "slices-1e9": Case(mono("--set", "tool.slices=1000000000"), ("tool.slices = 1000000000", "[1, 1000]")),
    "duration-1e12": Case(mono("--set", "scenario.duration_s=1e12"),
                          ("scenario.duration_s = 1000000000000.0", "(0, 3600] s")),
    "spindle-1e300": Case(mono("--set", "cutting.spindle_speed_rpm=1e300"),
                          ("cutting.spindle_speed_rpm = 1e+300", "[1, 200000] rpm")),
    "macro-longer-than-duration": Case(["run", SHORT, "--out", "OUT", "--quiet", *TINY, "--h", "0.02"],
                                       ("cosim.macro_step_s = 0.02", "at most the duration")),
    "too-many-micro-steps": Case(mono("--set", "scenario.duration_s=3000"), ("at most 10000000 micro steps",)),
    "chip-history-too-big": Case(mono("--set", "cutting.spindle_speed_rpm=1", "--set", "tool.slices=1000"),
                                 ("chip history of at most 256 MB",)),
    "launch-slices-1e9": Case(launch("--set", "tool.slices=1e9"), ("tool.slices = 1000000000.0", "an integer")),
    # environment
    "launch-lease-soon": Case(launch(), ("COSIM_LEASE_S = 'soon'",), {"COSIM_LEASE_S": "soon"}),
    "launch-connect-garbage": Case(launch(), ("COSIM_CONNECT = 'nowhere'",), {"COSIM_CONNECT": "nowhere"}),
    "launch-lowlatency-maybe": Case(launch(), ("COSIM_LOWLATENCY = 'maybe'",), {"COSIM_LOWLATENCY": "maybe"}),
    "robot-wired-maybe": Case(["robot", "--run", "r"], ("COSIM_WIRED = 'maybe'",), {"COSIM_WIRED": "maybe"}),
    "launch-lowlatency-init-too-large": Case(launch("--set", "scenario.description=" + "x" * 50_000),
                                             ("COSIM_LOWLATENCY = '1'", "more than the 48000", "set 0"),
                                             {"COSIM_LOWLATENCY": "1"}),
    "seal-off-without-door": Case(["robot", "--run", "r"], ("COSIM_SEAL = 0 without COSIM_ZENOH_AUTH = 1",),
                                  {"COSIM_SEAL": "0", "COSIM_ZENOH_AUTH": "0"}),
    "seal-off-across-a-network": Case(["robot", "--run", "r", "--connect", "tcp/10.9.8.7:7447"],
                                      ("COSIM_SEAL = 0 with the endpoint 'tcp/10.9.8.7:7447'", "TLS (tls/) or loopback"),
                                      {"COSIM_SEAL": "0", "COSIM_ZENOH_AUTH": "1"}),
    "launch-spin-fast": Case(launch(), ("COSIM_SPIN_S = 'fast'",), {"COSIM_SPIN_S": "fast"}),
    "launch-zenoh-runtime-garbled": Case(launch(), ("ZENOH_RUNTIME = '(rx: many)'", "runtime settings"),
                                         {"ZENOH_RUNTIME": "(rx: many)"}),
    "launch-tls-ca-missing": Case(launch(), ("COSIM_TLS_CA", "no such file"), {"COSIM_TLS_CA": "/nonexistent.pem"}),
    "master-lease-soon": Case(["master", SHORT, "--out", "OUT", "--listen", "LISTEN"], ("COSIM_LEASE_S = 'soon'",),
                              {"COSIM_LEASE_S": "soon"}),
    "master-mode-server": Case(["master", SHORT, "--out", "OUT"], ("COSIM_MODE = 'server'",), {"COSIM_MODE": "server"}),
    "robot-bad-run-env": Case(["robot"], ("COSIM_RUN = 'a b'",), {"COSIM_RUN": "a b"}),
    "master-set-env": Case(["master", SHORT, "--out", "OUT"], ("COSIM_SET",), {"COSIM_SET": "'unclosed"}),
}


@dataclass
class Outcome:
    rc: int
    stderr: str
    stdout: str
    out: Path  # what OUT stood for
    before: dict[str, bytes]  # RUNDIR's files before the command


def _snapshot(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def outcomes(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Outcome]:
    base = tmp_path_factory.mktemp("mistakes")
    env0 = dict(os.environ, PYTHONUNBUFFERED="1")
    rec = base / "rec"
    subprocess.run([sys.executable, "-m", "cosim.cli", "mono", SHORT, "--out", str(rec), "--quiet", *TINY],
                   check=True, capture_output=True, timeout=300, env=env0)
    rundir = base / "rundir"
    rundir.mkdir()
    for name in ("scenario.json", "run.mcap", "compare.json"):
        (rundir / name).write_text("an earlier run\n")
    (rundir / "logs").mkdir()
    (rundir / "logs" / "robot.log").write_text("an earlier robot\n")
    sweep = base / "sweep"
    (sweep / "mono").mkdir(parents=True)
    (sweep / "sweep.json").write_text("{}\n")
    file = base / "a-file"
    file.write_text("not a directory\n")

    def one(item: tuple[str, Case]) -> tuple[str, Outcome]:
        name, case = item
        out = base / name
        subs = {"OUT": str(out), "FILE": str(file), "RUNDIR": str(rundir), "REC": str(rec / "run.mcap"),
                "SWEEP": str(sweep), "LISTEN": f"tcp/127.0.0.1:{free_port()}"}
        argv = [_sub(a, subs) for a in case.argv]
        before = _snapshot(rundir)
        proc = subprocess.run([sys.executable, "-m", "cosim.cli", *argv], capture_output=True, text=True, timeout=120,
                              env=dict(env0, **case.env), cwd=base)
        return name, Outcome(proc.returncode, proc.stderr, proc.stdout, out, before)

    with ThreadPoolExecutor(4) as pool:
        results = dict(pool.map(one, CASES.items()))
    results["_rundir"] = Outcome(0, "", "", rundir, _snapshot(rundir))
    results["_sweep"] = Outcome(0, "", "", sweep, _snapshot(sweep))
    return results


def _sub(arg: str, subs: dict[str, str]) -> str:
    for key, value in subs.items():
        if arg == key or arg.startswith(key + "/"):
            return value + arg[len(key):]
    return arg


@pytest.mark.parametrize("name", list(CASES))
def test_one_line_exit_2_nothing_written(outcomes: dict[str, Outcome], name: str) -> None:
    got = outcomes[name]
    assert got.rc == 2, (got.rc, got.stderr[-2000:])
    assert "Traceback" not in got.stderr
    lines = got.stderr.splitlines()
    assert len(lines) == 1, got.stderr
    assert lines[0].startswith("error: "), lines[0]
    for needle in CASES[name].needles:
        assert needle in lines[0], f"{needle!r} not in {lines[0]!r}"
    assert not got.out.exists(), f"{got.out} was created"
    # the run directory and the sweep the cases point at are as they were
    assert _snapshot(outcomes["_rundir"].out) == outcomes["_rundir"].before
    assert _snapshot(outcomes["_sweep"].out) == outcomes["_sweep"].before


def _cli(*argv: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cosim.cli", *argv], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, **(env or {})))


def test_force_replaces_a_run_directory_whole(tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.mcap").write_text("an earlier run\n")
    (out / "compare.json").write_text("{}\n")
    (out / "logs").mkdir()
    (out / "logs" / "robot.log").write_text("an earlier robot\n")
    proc = _cli("mono", SHORT, "--out", str(out), "--quiet", "--no-record", *TINY, "--force")
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == ["scenario.json", "scenario.toml", "summary.json",
                                                      "timeseries.npy"]


def test_force_never_removes_a_directory_without_a_run(tmp_path: Path) -> None:
    out = tmp_path / "notes"
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    proc = _cli("mono", SHORT, "--out", str(out), "--quiet", "--no-record", *TINY, "--force")
    assert proc.returncode == 0, proc.stderr
    assert (out / "notes.txt").read_text() == "mine\n" and (out / "timeseries.npy").exists()


def _waiting(proc: subprocess.Popen[str]) -> tuple[int, list[str]]:
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode, err.splitlines()


def test_a_process_started_alone_says_what_it_waits_for_then_exits_2(tmp_path: Path) -> None:
    """The master without participants, a robot without a master: a line every 5 s naming the
    endpoint and what to start, then exit 2 (a setup error) when the timeout ends."""
    nowhere = f"tcp/127.0.0.1:{free_port()}"
    listen = f"tcp/127.0.0.1:{free_port()}"
    py = [sys.executable, "-m", "cosim.cli"]
    robot = subprocess.Popen([*py, "robot", "--run", "alone", "--connect", nowhere, "--init-timeout", "6"],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    master = subprocess.Popen([*py, "master", SHORT, "--out", str(tmp_path / "m"), "--run", "alone2", "--listen",
                               listen, "--init-timeout", "6", "--quiet"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    rc, lines = _waiting(robot)
    assert rc == 2, lines
    said = [line for line in lines if f"waiting for a Zenoh peer on {nowhere}" in line]
    assert said and "cosim master SCENARIO --out DIR --run alone" in said[0], lines
    assert "no Zenoh peer reachable" in lines[-1]
    rc, lines = _waiting(master)
    assert rc == 2, lines
    said = [line for line in lines if "waiting for robot, workpiece to announce" in line]
    assert said and f"cosim robot --run alone2 --connect {listen}" in said[0], lines
    assert "Traceback" not in "\n".join(lines)
    assert lines[-1].startswith("error: no announcement from robot, workpiece")


def test_launch_takes_the_batching_transport_for_an_init_the_low_latency_one_cannot_carry(tmp_path: Path) -> None:
    """A scenario of 50 kB (its description) makes an init over the 48 KiB frame of Zenoh's
    low-latency transport, which would lose it and every later message on the link: launch says
    so and runs on the batching transport, to the end."""
    env = {k: v for k, v in os.environ.items() if k != "COSIM_LOWLATENCY"}
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", *launch("--set", "scenario.description=" + "x" * 50_000)
                           ], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    out = tmp_path / "OUT"
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "the run uses its batching transport (COSIM_LOWLATENCY=0)" in proc.stdout
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
