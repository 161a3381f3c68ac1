"""A participant process: serves one :class:`~cosim.participant.Participant` on the bus.

Protocol, participant side:

1. refuse to start if a process with the same name is already alive in the run;
2. declare the liveliness token, announce every 0.25 s until the master's ``init`` arrives;
3. ``init`` for another instance of the same name: leave (exit 3);
   for this one: build the model from the scenario in it, compile the kernels (one step
   saved and restored), answer ``ready`` with the outputs at t = 0;
4. answer each ``step`` with a ``result``; restore/save as the command says;
5. ``stop``: say ``bye`` with statistics; exit 0 if the run ended well, 1 otherwise;
   the master's token leaving: exit 1.

Anything that does not decode, belongs to another run or another instance, repeats a sequence
number, or asks for a step out of order is rejected with a logged reason and counted; it never
changes the model's state.
"""

from __future__ import annotations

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

from cosim import codec
from cosim.participant import Participant
from cosim.scenario import Scenario, ScenarioError, validate
from cosim.transport import Bus
from schemas.messages import Announce, Bye, Error, Ready, Result, Stats

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_REFUSED = 0, 1, 2, 3


def serve(factory: Callable[[Scenario], Participant], name: str, role: str, bus: Bus,
          template: type[Participant], init_timeout_s: float = 120.0, idle_timeout_s: float = 600.0,
          log: logging.Logger | None = None) -> int:
    """Run the participant side of the protocol until the run ends; returns the exit code.
    ``template`` is the participant class (its ports and columns are announced before the model
    exists)."""
    log = log or logging.getLogger(f"cosim.{name}")
    run = bus.run
    instance = uuid.uuid4().hex[:12]
    # the duplicate check below only sees the network once the session has joined it
    joined_by = time.monotonic() + init_timeout_s
    while bus.connected_peers() == 0:
        if time.monotonic() > joined_by:
            log.error("no Zenoh peer reachable within %.0f s", init_timeout_s)
            return EXIT_FAILED
        time.sleep(0.02)
    time.sleep(0.1)  # and has received the liveliness tokens already declared there
    others = bus.alive(bus.key(name, "alive/*"))
    if others:
        log.error("a participant named %r is already in run %r (%s); not starting a second one", name, run,
                  others[0].rsplit("/", 1)[-1])
        return EXIT_REFUSED
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    pending_steps: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    handler: list[Callable[[bytes], None] | None] = [None]

    def on_step(key: str, payload: bytes) -> None:
        fn = handler[0]
        if fn is None:
            pending_steps.put(payload)
        else:
            fn(payload)

    bus.subscribe(bus.key(name, "init"), lambda key, payload: inbox.put(("init", payload)))
    bus.subscribe(bus.key(name, "step"), on_step)
    bus.subscribe(bus.key("master", "stop"), lambda key, payload: inbox.put(("stop", payload)))
    bus.watch_liveliness(bus.key("master", "alive/*"),
                         lambda key, alive: inbox.put(("master-alive" if alive else "master-lost", b"")))
    bus.token(name, instance)
    announce = Announce(run=run, name=name, role=role, instance=instance, pid=os.getpid(), host=socket.gethostname(),
                        inputs=codec.ports(template.inputs), outputs=codec.ports(template.outputs),
                        columns=list(template.columns), capabilities=["save-restore", "polynomial-inputs"])
    stats = {"steps": 0, "commands": 0, "restores": 0, "rejected": 0, "compute_s": 0.0}

    def reject(reason: str) -> None:
        stats["rejected"] += 1
        log.warning("rejected: %s", reason)

    # --- handshake ---------------------------------------------------------------------------
    model: Participant | None = None
    deadline = time.monotonic() + init_timeout_s
    next_announce = 0.0
    while model is None:
        now = time.monotonic()
        if now > deadline:
            log.error("no init from the master of run %r within %.0f s", run, init_timeout_s)
            return EXIT_FAILED
        if now >= next_announce:
            bus.publish(name, announce)
            next_announce = now + 0.25
        try:
            kind, payload = inbox.get(timeout=max(0.01, min(0.25, next_announce - now)))
        except queue.Empty:
            continue
        if kind in ("master-alive", "master-lost"):
            continue
        if kind == "stop":
            log.error("the run ended before this participant joined")
            return EXIT_FAILED
        try:
            init = codec.decode("init", payload, run)
        except codec.DecodeError as exc:
            reject(str(exc))
            continue
        if init.instance != instance:
            log.error("another %r (instance %s) joined run %r first; leaving", name, init.instance, run)
            return EXIT_REFUSED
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
            bus.publish(name, Error(run=run, name=name, instance=instance, step=None, message=f"init: {exc}"))
            return EXIT_FAILED
        obs = np.zeros(len(model.columns))
        model.observe(obs)
        stepper = _Stepper(model, bus, name, instance, stats, reject, log, obs, inbox)
        handler[0] = stepper.handle
        bus.publish(name, Ready(run=run, name=name, instance=instance, outputs=y0.tolist(), observe=obs.tolist()))
        log.info("ready in run %r as %s", run, instance)

    # --- stepping: in the subscriber's callback thread, which saves a thread hand-off per step
    # (about 0.2 ms on loopback); the main thread only waits for stop or the master leaving ----
    while not pending_steps.empty():  # commands that arrived before the model existed
        reject(f"step before the handshake ({len(pending_steps.get())} bytes)")
    last_message = time.monotonic()
    while True:
        try:
            kind, payload = inbox.get(timeout=1.0)
        except queue.Empty:
            if time.monotonic() - max(last_message, stepper.last_command) > idle_timeout_s:
                log.error("no command for %.0f s; leaving", idle_timeout_s)
                return EXIT_FAILED
            continue
        last_message = time.monotonic()
        if kind == "failed":
            return EXIT_FAILED
        if kind == "master-lost":
            log.error("the master of run %r is gone", run)
            return EXIT_FAILED
        if kind == "stop":
            try:
                stop = codec.decode("stop", payload, run)
            except codec.DecodeError as exc:
                reject(str(exc))
                continue
            with stepper.lock:
                handler[0] = None
                bus.publish(name, Bye(run=run, name=name, instance=instance, stats=Stats(**stats)))  # type: ignore[arg-type]
            # give the bye time to leave before the session (and the token) closes
            time.sleep(0.2)
            log.info("stop (%s): %s", stop.status, stop.reason)
            return EXIT_OK if stop.status == "ok" else EXIT_FAILED
        if kind == "init":
            reject("init after the handshake")


class _Stepper:
    """Handles step commands for one initialised model; see the module docstring."""

    def __init__(self, model: Participant, bus: Bus, name: str, instance: str, stats: dict[str, Any],
                 reject: Callable[[str], None], log: logging.Logger, obs: np.ndarray,
                 inbox: queue.SimpleQueue[tuple[str, bytes]]) -> None:
        self.model = model
        self.bus = bus
        self.name = name
        self.instance = instance
        self.stats = stats
        self.reject = reject
        self.log = log
        self.obs = obs
        self.inbox = inbox
        self.lock = threading.Lock()
        self.current = 0
        self.saved = 0
        self.last_seq = -1
        self.last_command = time.monotonic()
        self.broken = False

    def handle(self, payload: bytes) -> None:
        with self.lock:
            if self.broken:
                return
            try:
                self._handle(payload)
            except Exception as exc:  # a broken model: report and leave (failure contract)
                self.broken = True
                self.log.exception("step failed")
                self.bus.publish(self.name, Error(run=self.bus.run, name=self.name, instance=self.instance,
                                                  step=None, message=str(exc)))
                self.inbox.put(("failed", b""))

    def _handle(self, payload: bytes) -> None:
        self.last_command = time.monotonic()
        try:
            cmd = codec.decode("step", payload, self.bus.run)
        except codec.DecodeError as exc:
            self.reject(str(exc))
            return
        if cmd.name != self.name or cmd.instance != self.instance:
            self.reject(f"step {cmd.step} addressed to {cmd.name}/{cmd.instance}")
            return
        if cmd.seq <= self.last_seq:
            self.reject(f"step {cmd.step}: sequence number {cmd.seq} already seen (last {self.last_seq})")
            return
        expected = self.saved if cmd.restore else self.current
        if cmd.micro_index != expected:
            self.reject(f"step {cmd.step} iteration {cmd.iteration}: starts at micro step {cmd.micro_index}, "
                        f"the state is at {expected}")
            return
        self.last_seq = cmd.seq
        stats = self.stats
        stats["commands"] += 1
        model = self.model
        t0 = time.perf_counter()
        if cmd.restore:
            model.restore()
            stats["restores"] += 1
        if cmd.save:
            model.save()
            self.saved = cmd.micro_index
        y = model.step(cmd.micro_index, cmd.n_micro, np.asarray(cmd.inputs, dtype=np.float64))
        model.observe(self.obs)
        dt = time.perf_counter() - t0
        self.current = cmd.micro_index + cmd.n_micro
        stats["compute_s"] += dt
        if cmd.iteration == 0:
            stats["steps"] += 1
        self.bus.publish(self.name, Result(run=self.bus.run, name=self.name, instance=self.instance, seq=cmd.seq,
                                           step=cmd.step, iteration=cmd.iteration, t=cmd.t + cmd.h,
                                           outputs=y.tolist(), work=model.interface_work(),
                                           observe=self.obs.tolist(), compute_s=dt))

def main(argv: list[str] | None, role: str, template: type[Participant],
         factory: Callable[[Scenario], Participant]) -> int:
    """Command line of a participant process (``python -m robot_node`` and the like)."""
    import argparse
    import sys

    from cosim.transport import DEFAULT_ENDPOINT, TransportError, process_config

    ap = argparse.ArgumentParser(prog=f"python -m {role}_node", description=f"The {role} participant process.")
    ap.add_argument("--run", default=os.environ.get("COSIM_RUN", "default"), help="run id (env COSIM_RUN)")
    ap.add_argument("--name", default=role, help=f"participant name (default {role})")
    ap.add_argument("--connect", action="append", help=f"Zenoh endpoint(s) to connect to (env COSIM_CONNECT; "
                                                       f"default {DEFAULT_ENDPOINT})")
    ap.add_argument("--listen", action="append", help="Zenoh endpoint(s) to listen on (env COSIM_LISTEN)")
    ap.add_argument("--mode", default=os.environ.get("COSIM_MODE", "peer"), choices=("peer", "client"))
    ap.add_argument("--init-timeout", type=float, default=120.0, help="seconds to wait for the master's init")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s {args.name}: %(message)s", stream=sys.stderr)
    try:
        bus = Bus(args.run, process_config(args.mode, args.listen, args.connect))
    except (ValueError, TransportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return serve(factory, args.name, role, bus, template, init_timeout_s=args.init_timeout)
    except KeyboardInterrupt:
        return EXIT_FAILED
    finally:
        bus.close()
