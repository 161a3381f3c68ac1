"""A participant process: serves one :class:`~cosim.participant.Participant` on the bus.

Protocol, participant side:

1. refuse to start if a process with the same name is already alive in the run;
2. declare the liveliness token, announce every 0.25 s until the master's ``init`` arrives
   (every 5 s a line saying so; no Zenoh peer or no init within the init timeout: exit 2);
3. ``init`` for another instance of the same name: leave (exit 3);
   for this one: build the model from the scenario in it, compile the kernels (one step
   saved and restored), answer ``ready`` with the outputs at t = 0;
4. ``start`` (every participant's instance, ports and outputs at t = 0, the first grant): step
   through the run with this process's own copy of the master algorithm (cosim.dataplane),
   outputs published straight to the peers, peers' outputs awaited within the step deadline,
   records sent to the master in blocks; wait for a ``grant`` before stepping past the window;
5. ``stop``: say ``bye`` with statistics; exit 0 if the run ended well, 1 otherwise;
   the master's token leaving: exit 1. A peer silent past the deadline or gone: an ``error``
   naming it (``blame``), exit 1.

Anything that does not decode, belongs to another run or another instance, or repeats an attempt
already taken is rejected, counted, and logged once per kind; it never changes the model's state.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import socket
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np

from cosim import algorithms, auth, codec, interrupts
from cosim.algorithms import CouplingError
from cosim.dataplane import Control, Ended, PeerLostError, Stepper
from cosim.participant import Participant
from cosim.progress import Reminder
from cosim.scenario import Scenario, ScenarioError, validate
from cosim.transport import Bus, MessageTooLargeError
from cosim.usage import INIT_TIMEOUT_RANGE, OneLineParser, UserError, add_bus_flags, check_environment, seconds
from schemas.messages import RECORDER, Announce, Bye, Error, Ready, Start, Stats

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_REFUSED = 0, 1, 2, 3
ACK_WAIT_S = 5.0  # after its bye, how long a participant waits for the bus recorders it sees to take it
MAX_RECORDERS = 16  # bus recorders a participant waits for (their tokens need the run key: few)


def serve(factory: Callable[[Scenario], Participant], name: str, role: str, bus: Bus,
          template: type[Participant], init_timeout_s: float = 120.0, idle_timeout_s: float = 600.0,
          log: logging.Logger | None = None, endpoint: str = "the master's endpoint") -> int:
    """Run the participant side of the protocol until the run ends; returns the exit code.
    ``template`` is the participant class (its ports and columns are announced before the model
    exists); ``endpoint``: where this process looks for the master, named while it waits."""
    instance = uuid.uuid4().hex[:12]
    try:
        return _serve(factory, name, role, bus, template, init_timeout_s, idle_timeout_s,
                      log or logging.getLogger(f"cosim.{name}"), endpoint, instance)
    except KeyboardInterrupt as exc:
        # say why before the token leaves: the master then names the signal, not a lost participant
        why = exc.reason if isinstance(exc, interrupts.Interrupted) else "interrupted"
        with contextlib.suppress(Exception):
            bus.publish(name, Error(run=bus.run, name=name, instance=instance, step=None, message=why, blame=None))
            time.sleep(0.1)
        raise


def _serve(factory: Callable[[Scenario], Participant], name: str, role: str, bus: Bus,
           template: type[Participant], init_timeout_s: float, idle_timeout_s: float, log: logging.Logger,
           endpoint: str, instance: str) -> int:
    run = bus.run
    remind = Reminder(log.info)
    start_master = f"start `cosim master SCENARIO --out DIR --run {run}` (or a router) there"
    # numba's first call in a process (0.2-0.7 s: its type system, then the cached kernels) now,
    # while the master starts, not between init and ready (the other waits on it)
    linked = time.monotonic() if bus.connected_peers() else None
    algorithms.warm_up()
    # the duplicate check below only sees the network once the session has joined it, and has
    # had 0.1 s to receive the liveliness tokens already declared there
    joined_by = time.monotonic() + init_timeout_s
    while bus.connected_peers() == 0:
        left = joined_by - time.monotonic()
        if left < 0:
            log.error("no Zenoh peer reachable on %s within %.0f s: %s", endpoint, init_timeout_s, start_master)
            return EXIT_USAGE
        remind(f"waiting for a Zenoh peer on {endpoint} ({left:.0f} s left): {start_master}")
        time.sleep(0.02)
    if linked is None:
        linked = time.monotonic()
    time.sleep(max(0.0, linked + 0.1 - time.monotonic()))
    others = bus.alive(bus.key(name, "alive/*"))
    if others:
        log.error("a participant named %r is already in run %r (%s); not starting a second one", name, run,
                  others[0].rsplit("/", 1)[-1])
        return EXIT_REFUSED
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    control = Control()

    def on_stop(key: str, payload: bytes) -> None:
        control.ended = True
        inbox.put(("stop", payload))

    def on_master(key: str, alive: bool) -> None:
        if not alive:
            control.ended = True
        inbox.put(("master-alive" if alive else "master-lost", b""))

    outputs = bus.receiver(bus.key("*", "output"), ordered=True)
    grants = bus.receiver(bus.key("master", "grant"), capacity=64, ordered=True)
    bus.subscribe(bus.key(name, "init"), lambda key, payload: inbox.put(("init", payload)))
    bus.subscribe(bus.key(name, "start"), lambda key, payload: inbox.put(("start", payload)))
    bus.subscribe(bus.key("master", "stop"), on_stop)
    bus.watch_liveliness(bus.key("master", "alive/*"), on_master)
    # bus recorders (`cosim record`) seen, and those that took this participant's bye: it keeps its
    # session open until they have (a closing session drops what it still has queued for a link
    # that lags, and a recorder on a loaded machine lags by seconds)
    recorders: set[str] = set()
    acked: set[str] = set()
    seen_lock = threading.Lock()  # Zenoh's thread adds, this one reads

    def on_recorder(key: str, alive: bool) -> None:
        rec = key.rsplit("/", 1)[-1]  # cosim/<run>/recorder/alive/<instance>
        with seen_lock:
            if not alive:
                recorders.discard(rec)
            elif len(recorders) < MAX_RECORDERS:
                recorders.add(rec)
        inbox.put(("recorder", b""))

    bus.watch_liveliness(bus.key(RECORDER, "alive/*"), on_recorder)
    bus.subscribe(bus.key(RECORDER, "ack"), lambda key, payload: inbox.put(("ack", payload)))
    bus.token(name, instance)
    announce = Announce(run=run, name=name, role=role, instance=instance, pid=os.getpid(), host=socket.gethostname(),
                        inputs=codec.ports(template.inputs), outputs=codec.ports(template.outputs),
                        columns=list(template.columns), capabilities=["save-restore", "polynomial-inputs",
                                                                      "direct-data-plane"])
    stats: dict[str, Any] = {"steps": 0, "commands": 0, "restores": 0, "rejected": 0, "compute_s": 0.0,
                             "resent": 0}
    rejected_kinds: set[str] = set()

    def reject(reason: str) -> None:
        stats["rejected"] += 1
        kind = reason.split(":", 1)[0]
        if kind not in rejected_kinds:  # once per kind: a flood must not flood the log too
            rejected_kinds.add(kind)
            log.warning("rejected: %s (further rejections of this kind are only counted)", reason)

    def decoded(kind: str, payload: bytes) -> Any:
        """The message, or None after counting it as rejected."""
        try:
            return codec.decode(kind, payload, run)
        except codec.DecodeError as exc:
            reject(str(exc))
            return None

    def error(message: str, blame: str | None = None) -> None:
        bus.publish(name, Error(run=run, name=name, instance=instance, step=None, message=message, blame=blame))

    # --- handshake ---------------------------------------------------------------------------
    model: Participant | None = None
    sc: Scenario | None = None
    start: Start | None = None
    deadline = time.monotonic() + init_timeout_s
    next_announce = 0.0
    while start is None:
        now = time.monotonic()
        if now > deadline:
            log.error("no %s from the master of run %r within %.0f s", "init" if model is None else "start", run,
                      init_timeout_s)
            return EXIT_USAGE if model is None else EXIT_FAILED
        if model is None:
            remind(f"waiting for the init of the master of run {run!r} ({deadline - now:.0f} s left; "
                   f"{bus.connected_peers()} Zenoh peers connected on {endpoint}): is its --run {run}?")
        if model is None and now >= next_announce:
            bus.publish(name, announce)
            next_announce = now + 0.25
        try:
            kind, payload = inbox.get(timeout=max(0.01, min(0.25, next_announce - now)))
        except queue.Empty:
            continue
        if kind == "master-alive":
            continue
        if kind == "master-lost" and model is not None:
            log.error("the master of run %r is gone", run)
            return EXIT_FAILED
        if kind == "stop":
            log.error("the run ended before this participant %s", "joined" if model is None else "started stepping")
            return EXIT_FAILED
        if kind == "start":
            if (msg := decoded("start", payload)) is None:
                continue
            if model is None or msg.instance != instance or msg.name != name:
                reject(f"start: for {msg.name}/{msg.instance} before or outside this participant's handshake")
                continue
            start = msg
            continue
        if kind != "init" or (init := decoded("init", payload)) is None:
            continue
        if init.instance != instance:
            if model is None:
                log.error("another %r (instance %s) joined run %r first; leaving", name, init.instance, run)
                return EXIT_REFUSED
            reject("init: for another instance")
            continue
        if model is not None:
            reject("init: repeated")
            continue
        try:
            sc = Scenario(validate(init.scenario, "init"), source="init")
            model = factory(sc)
            u0 = None if init.u0 is None else np.asarray(init.u0, dtype=np.float64)
            y0 = model.initial_outputs(u0)
            # compile the kernels now, not inside the first step's deadline
            n_in = sum(p.size for p in model.inputs)
            model.save()
            model.step(0, 1, (u0 if u0 is not None else np.zeros(n_in))[None, :].copy())
            model.restore()
        except (ScenarioError, ValueError, RuntimeError) as exc:
            log.error("cannot initialise: %s", exc)
            error(f"init: {exc}")
            return EXIT_FAILED
        obs = np.zeros(len(model.columns))
        model.observe(obs)
        bus.publish(name, Ready(run=run, name=name, instance=instance, outputs=y0.tolist(), observe=obs.tolist()))
        log.info("ready in run %r as %s", run, instance)
    assert model is not None and sc is not None

    # --- stepping: outputs straight to the peers, records in blocks to the master -------------
    try:
        cpu_started = time.process_time()
        Stepper(model, sc, start, bus, instance, stats, control, reject, log, outputs, grants).run()
    except Ended:
        pass  # the master's stop (or its leaving) is handled below
    except PeerLostError as exc:
        log.error("%s", exc)
        error(str(exc), blame=exc.peer)
        time.sleep(0.1)  # let the error leave before the session closes
        return EXIT_FAILED
    except CouplingError as exc:
        # the master's own copy meets the same condition in the records; say it anyway
        log.error("%s", exc)
        error(str(exc))
    except MessageTooLargeError as exc:  # a participant's outputs too many for the transport: a setup matter
        log.error("%s", exc)
        error(str(exc))
        time.sleep(0.1)
        return EXIT_USAGE
    except Exception as exc:  # a broken model: report and leave (failure contract)
        log.exception("step failed")
        error(str(exc))
        time.sleep(0.1)
        return EXIT_FAILED

    # --- wait for the master's stop, say bye ---------------------------------------------------
    last_message = time.monotonic()
    while True:
        try:
            # short: the master's watchdog sees this process run while it checks the last records
            kind, payload = inbox.get(timeout=0.05)
        except queue.Empty:
            if time.monotonic() - last_message > idle_timeout_s:
                log.error("no stop for %.0f s; leaving", idle_timeout_s)
                return EXIT_FAILED
            continue
        if kind == "master-lost":
            log.error("the master of run %r is gone", run)
            return EXIT_FAILED
        if kind == "stop":
            if (stop := decoded("stop", payload)) is None:
                continue
            stats["cpu_s"] = time.process_time()
            stats["stepping_cpu_s"] = stats["cpu_s"] - cpu_started
            stats["refused"] = bus.refused_total
            stats["counters"] = model.counters()
            bus.publish(name, Bye(run=run, name=name, instance=instance, stats=Stats(**stats)))  # type: ignore[arg-type]
            # give the bye time to leave before the session (and the token) closes: the master
            # closes its session once it holds every bye, so its token leaving says it arrived;
            # and every bus recorder seen the time to take it (its ack), ACK_WAIT_S at most
            left_by = time.monotonic() + 0.2
            acked_by = time.monotonic() + ACK_WAIT_S
            master_gone = False
            while True:
                now = time.monotonic()
                with seen_lock:
                    waiting = recorders - acked
                if now >= acked_by or (not waiting and (master_gone or now >= left_by)):
                    break
                try:
                    kind, payload = inbox.get(timeout=(acked_by if waiting else left_by) - now)
                except queue.Empty:
                    continue
                if kind == "master-lost":
                    master_gone = True
                elif kind == "ack" and (ack := decoded("ack", payload)) is not None and ack.of == name \
                        and ack.of_instance == instance and len(acked) < MAX_RECORDERS:
                    acked.add(ack.instance)
            if waiting:
                log.warning("%d bus recorder(s) did not acknowledge the bye within %.0f s (%s): their recording "
                            "may lack this participant's last messages", len(waiting), ACK_WAIT_S,
                            ", ".join(sorted(waiting)))
            log.info("stop (%s): %s", stop.status, stop.reason)
            return EXIT_OK if stop.status == "ok" else EXIT_FAILED
        if kind in ("init", "start"):
            reject(f"{kind}: after the handshake")


def main(argv: list[str] | None, role: str, template: type[Participant],
         factory: Callable[[Scenario], Participant]) -> int:
    """Command line of a participant process (``python -m robot_node`` and the like)."""
    import sys

    from cosim.transport import DEFAULT_ENDPOINT, TransportError, endpoints, one_runtime, process_config

    try:
        args = _arguments(argv, role)
        check_environment()
    except (UserError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name}: %(message)s", stream=sys.stderr)
    one_runtime()
    try:
        bus = Bus(args.run, process_config(args.mode, args.listen, args.connect), auth.load())
    except (ValueError, TransportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    endpoint = (endpoints(args.connect, "COSIM_CONNECT") or [DEFAULT_ENDPOINT])[0]
    try:
        return serve(factory, args.name, role, bus, template, init_timeout_s=args.init_timeout, endpoint=endpoint)
    except MessageTooLargeError as exc:  # its announcement or readiness, too large for the transport
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_FAILED
    finally:
        bus.close()


def _arguments(argv: list[str] | None, role: str) -> Any:
    from cosim.transport import DEFAULT_ENDPOINT

    ap = OneLineParser(prog=f"python -m {role}_node", description=f"The {role} participant process.")
    add_bus_flags(ap, mode=True, connect_default=DEFAULT_ENDPOINT)
    ap.add_argument("--name", default=role, help=f"participant name (default {role})")
    ap.add_argument("--init-timeout", type=seconds("--init-timeout", *INIT_TIMEOUT_RANGE), default=120.0,
                    help="seconds to wait for the master's init")
    return ap.parse_args(argv)
