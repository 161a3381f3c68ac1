"""The master's view of a participant in another process: the same interface as a local one.

``save``/``restore`` do not cost a round trip: they become flags on the next step command.
``begin_step`` publishes the command, ``end_step`` waits for the matching result, bounded by
the step deadline and cut short by the participant's liveliness token leaving.
"""

from __future__ import annotations

import logging
import queue
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from cosim import codec
from cosim.participant import Participant, Port
from cosim.transport import Bus
from master_node.algorithms import CouplingError
from schemas.messages import Announce, Init, Step


class ParticipantLostError(CouplingError):
    """A participant died, stopped answering or reported an error."""


class RemoteParticipant(Participant):
    def __init__(self, bus: Bus, announce: Announce, scenario: dict[str, Any], micro_step: float,
                 step_timeout_s: float, init_timeout_s: float, log: logging.Logger) -> None:
        self.bus = bus
        self.name = announce.name
        self.instance = announce.instance
        self.inputs = tuple(Port(p.name, p.unit, p.size) for p in announce.inputs)
        self.outputs = tuple(Port(p.name, p.unit, p.size) for p in announce.outputs)
        self.columns = tuple(announce.columns)
        self.micro_step = micro_step
        self.timeout = step_timeout_s
        self.scenario = scenario
        self.init_timeout = init_timeout_s
        self.log = log
        self.inbox: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._save = False
        self._restore = False
        self._seq = 0
        self._macro = 0
        self._iteration = 0
        self._pending: Step | None = None
        self._observe = np.zeros(len(self.columns))
        self._work = 0.0
        self.compute_s = 0.0
        self.rejected = 0
        self.gone = False
        self.lost_seen = False  # the "lost" event was taken from the inbox already
        for kind in ("ready", "result", "error", "bye"):
            bus.subscribe(bus.key(self.name, kind), self._into_inbox(kind))

    def _into_inbox(self, kind: str) -> Callable[[str, bytes], None]:
        return lambda key, payload: self.inbox.put((kind, payload))

    def lost(self, reason: str) -> None:
        """Called from the liveliness watcher."""
        self.gone = True
        self.inbox.put(("lost", reason))

    def _wait(self, kind: str, timeout: float, what: str, seq: int | None = None) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise ParticipantLostError(f"{self.name} did not answer {what} within {timeout:g} s")
            try:
                got, payload = self.inbox.get(timeout=left)
            except queue.Empty:
                continue
            if got == "lost":
                self.lost_seen = True
                raise ParticipantLostError(f"{self.name} was lost during {what} ({payload})")
            if got == "bye":
                continue
            try:
                msg = codec.decode(got, payload, self.bus.run)
            except codec.DecodeError as exc:
                self.rejected += 1
                self.log.warning("rejected from %s: %s", self.name, exc)
                continue
            if msg.instance != self.instance:
                self.rejected += 1
                self.log.warning("rejected %s from another %s instance %s", got, self.name, msg.instance)
                continue
            if got == "error":
                raise ParticipantLostError(f"{self.name} failed during {what}: {msg.message}")
            if got != kind or (seq is not None and msg.seq != seq):
                self.rejected += 1
                self.log.warning("rejected %s from %s while waiting for %s", got, self.name, what)
                continue
            return msg

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        """The handshake's init/ready exchange: the scenario out, the outputs at t = 0 back."""
        self.bus.publish(self.name, Init(run=self.bus.run, name=self.name, instance=self.instance,
                                         scenario=self.scenario, u0=None if u0 is None else u0.tolist()))
        ready = self._wait("ready", self.init_timeout, "initialisation")
        self._observe[:] = ready.observe
        return np.asarray(ready.outputs, dtype=np.float64)

    def save(self) -> None:
        self._save = True

    def restore(self) -> None:
        self._restore = True

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        if self._restore:
            self._iteration += 1
        else:
            self._iteration = 0
            self._macro = step // n_micro
        self._seq += 1
        cmd = Step(run=self.bus.run, name=self.name, instance=self.instance, seq=self._seq, step=self._macro,
                   iteration=self._iteration, micro_index=step, n_micro=n_micro, t=step * self.micro_step,
                   h=n_micro * self.micro_step, save=self._save, restore=self._restore, inputs=coeffs.tolist())
        self._save = self._restore = False
        self._pending = cmd
        self.bus.publish(self.name, cmd)

    def end_step(self) -> np.ndarray:
        cmd = self._pending
        assert cmd is not None, "end_step without begin_step"
        self._pending = None
        res = self._wait("result", self.timeout, f"step {cmd.step} (t = {cmd.t:.6g} s, iteration {cmd.iteration})",
                         seq=cmd.seq)
        self._observe[:] = res.observe
        self._work = res.work
        self.compute_s += res.compute_s
        return np.asarray(res.outputs, dtype=np.float64)

    def observe(self, out: np.ndarray) -> None:
        out[:] = self._observe

    def interface_work(self) -> float:
        return self._work

    def collect_bye(self, deadline: float) -> dict[str, Any] | None:
        """The participant's statistics, if it says bye before ``deadline`` (time.monotonic). Its
        bye comes before its liveliness token leaves, so the inbox is read in order."""
        while not self.lost_seen and (left := deadline - time.monotonic()) > 0:
            try:
                got, payload = self.inbox.get(timeout=left)
            except queue.Empty:
                break
            if got == "lost":
                return None
            if got != "bye":
                continue
            try:
                bye = codec.decode("bye", payload, self.bus.run)
            except codec.DecodeError:
                continue
            if bye.instance == self.instance:
                return {"steps": bye.stats.steps, "commands": bye.stats.commands, "restores": bye.stats.restores,
                        "rejected": bye.stats.rejected, "compute_s": bye.stats.compute_s}
        return None
