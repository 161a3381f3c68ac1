"""The master's view of participants in other processes: the same interface as local ones.

Outputs go from participant to participant (cosim.dataplane); the master runs its own copy of
the algorithm on :class:`Checked` participants, whose ``end_step`` takes the next record that
participant sent (in blocks, behind the data plane) and checks it against what this copy
computed: the same step, iteration, save/restore and micro steps, and bit for bit the input
polynomial the master's copy built from the other participants' recorded outputs. So every
exchange of the data plane is checked, and the time series is written from checked records.

All participants' messages arrive in one :class:`Inbox`, so that whichever participant the
master's copy waits for, an error or a lost token of any other ends the wait at once.
"""

from __future__ import annotations

import logging
import queue
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np

from cosim import codec, records
from cosim.algorithms import CouplingError
from cosim.dataplane import RESEND_S, barrier_timeout
from cosim.participant import Participant, Port
from cosim.transport import Bus
from schemas.messages import Announce, Init, Resend

SLOW_READY_S = 2.0  # a ready later than this (from a warm cache: 0.05 s) is said to be a compile

DEADLINE_SLACK_S = 0.5  # records arrive in blocks every FLUSH_AGE_S at most; the master waits this much longer
ASK_S = 0.25  # a resend is asked again at most this often while the gap stays open
# A participant whose records the master has waited this long for, with nothing arriving, is
# asked for whatever it sent after the last record the master holds (its last block may be lost)
TAIL_ASK_S = 1.0


class ParticipantLostError(CouplingError):
    """A participant died, stopped answering or reported an error."""


class Inbox:
    """Every message of every participant to the master, in arrival order."""

    def __init__(self, bus: Bus, log: logging.Logger) -> None:
        self.bus = bus
        self.log = log
        self.queue: queue.SimpleQueue[tuple[str, str, Any]] = queue.SimpleQueue()
        self.members: dict[str, Checked] = {}
        self.rejected = 0
        self._logged: set[tuple[str, str]] = set()
        self.idle: Callable[[], None] | None = None

    def add(self, member: Checked) -> None:
        self.members[member.name] = member
        for kind in ("ready", "results", "error", "bye"):
            self.bus.subscribe(self.bus.key(member.name, kind), self._into(member.name, kind))

    def _into(self, name: str, kind: str) -> Callable[[str, bytes], None]:
        return lambda key, payload: self.queue.put((name, kind, payload))

    def lost(self, name: str, reason: str) -> None:
        """From the liveliness watcher."""
        self.members[name].gone = True
        self.queue.put((name, "lost", reason))

    def _reject(self, name: str, kind: str, reason: str) -> None:
        self.rejected += 1
        if (name, kind) not in self._logged:  # once per kind and sender; the rest is counted
            self._logged.add((name, kind))
            self.log.warning("rejected %s from %s: %s", kind, name, reason)

    def _next(self, deadline: float) -> tuple[str, str, Any] | None:
        """The next (sender, kind, payload), or None at ``deadline`` (time.monotonic); ``idle``
        is called after each ``RESEND_S`` without one."""
        while (left := deadline - time.monotonic()) > 0:
            try:
                return self.queue.get(timeout=min(left, RESEND_S))
            except queue.Empty:
                if self.idle is not None:
                    self.idle()
                for member in self.members.values():
                    member.nudge()
        return None

    def wait(self, member: Checked, kind: str, deadline: float, what: str,
             slow: tuple[float, str] | None = None) -> Any:
        """Dispatch messages until ``member`` has one of ``kind`` (``ready``: returned; ``results``:
        its record queue is not empty). Any participant's error or loss raises. ``slow``: (time,
        line) said once if nothing has come by then (time.monotonic)."""
        while not (kind == "results" and member.pending):
            item = self._next(deadline if slow is None else min(deadline, slow[0]))
            if item is None and slow is not None and time.monotonic() < deadline:
                self.log.info("%s", slow[1])
                slow = None
                continue
            if item is None:
                raise ParticipantLostError(f"{member.name} did not answer {what} within "
                                           f"{member.timeout if kind == 'results' else member.init_timeout:g} s")
            name, got, payload = item
            sender = self.members[name]
            if got == "lost":
                sender.lost_seen = True
                raise ParticipantLostError(f"{name} was lost during {what} ({payload})")
            try:
                msg = codec.decode(got, payload, self.bus.run)
            except codec.DecodeError as exc:
                self._reject(name, got, str(exc))
                continue
            if msg.instance != sender.instance or msg.name != name:
                self._reject(name, got, f"from instance {msg.instance} as {msg.name}, expected {sender.instance}")
                continue
            if got == "error":
                if msg.blame in self.members and msg.blame != name:
                    raise ParticipantLostError(f"{msg.message} (reported by {name} during {what})")
                raise ParticipantLostError(f"{name} failed during {what}: {msg.message}")
            if got == "bye":
                sender.bye = msg.stats
            elif got == "results":
                try:
                    sender.take(msg)
                except (records.RecordError, CouplingError) as exc:
                    self._reject(name, got, str(exc))
            elif got == "ready":
                if sender is member and kind == "ready":
                    return msg
                self._reject(name, got, "not expected now")
        return None

    def collect_byes(self, deadline: float) -> dict[str, dict[str, Any] | None]:
        """The participants' statistics, as far as they say bye before ``deadline``. A bye comes
        after a participant's last records and before its token leaves, on the same route."""
        while any(m.bye is None and not m.lost_seen for m in self.members.values()):
            item = self._next(deadline)
            if item is None:
                break
            name, got, payload = item
            member = self.members[name]
            if got == "lost":
                member.lost_seen = True
            elif got == "bye":
                try:
                    bye = codec.decode("bye", payload, self.bus.run)
                except codec.DecodeError:
                    continue
                if bye.instance == member.instance:
                    member.bye = bye.stats
        return {name: None if m.bye is None else msgspec.structs.asdict(m.bye) for name, m in self.members.items()}


class Checked(Participant):
    """A participant in another process, as the master's copy of the algorithm sees it."""

    def __init__(self, inbox: Inbox, announce: Announce, scenario: dict[str, Any], micro_step: float,
                 step_timeout_s: float, init_timeout_s: float,
                 ports: tuple[tuple[Port, ...], tuple[Port, ...]] | None = None) -> None:
        """``ports``: (inputs, outputs) of the model this scenario makes (Participant.ports_for),
        in place of the announced ones (its class's)."""
        self.inbox = inbox
        self.bus = inbox.bus
        self.name = announce.name
        self.instance = announce.instance
        self.inputs = codec.participant_ports(announce.inputs)
        self.outputs = codec.participant_ports(announce.outputs)
        if ports is not None:
            self.inputs, self.outputs = ports
        self.columns = tuple(announce.columns)
        self.sizes = (sum(p.size for p in self.inputs), sum(p.size for p in self.outputs), len(self.columns))
        self.micro_step = micro_step
        self.timeout = step_timeout_s
        self.init_timeout = init_timeout_s
        self.scenario = scenario
        self.y0: np.ndarray | None = None
        # (step key, outputs, observed, work, compute, inputs) not yet checked
        self.pending: deque[tuple[Any, ...]] = deque()
        # the blocks in seq order: one after a gap waits for the lost one, asked for again (a
        # participant numbers its records from 1)
        self.order = records.InSeq(first=1)
        self.asks = 0  # resends asked for
        self._asked_at = -1e9
        self.waiting_since: float | None = None  # end_step waiting for this participant's records
        self._save = self._restore = False
        self._macro = self._iteration = 0
        self._expect: tuple[int, int, np.ndarray] | None = None
        self._observe: np.ndarray = np.zeros(len(self.columns))
        self._work = 0.0
        self.compute_s = 0.0
        self.gone = False
        self.lost_seen = False
        self.bye: Any = None
        inbox.add(self)

    def take(self, msg: Any) -> None:
        """A block of records: checked for its layout, queued for the algorithm's calls."""
        if (msg.n_inputs, msg.n_outputs, msg.n_observe) != self.sizes:
            raise records.RecordError(f"records of sizes {(msg.n_inputs, msg.n_outputs, msg.n_observe)}, the "
                                      f"announced ports say {self.sizes}")
        rows = records.unpack(msg)
        order = self.order
        gap_open = bool(order.held)
        for block in order.take(rows):
            # one tuple per record, made per block in bulk: end_step, once per record, only unpacks
            ins = block["inputs"]
            self.pending.extend(zip(
                zip(block["step"].tolist(), block["iteration"].tolist(), block["flags"].tolist(),
                    block["micro_index"].tolist(), block["n_micro"].tolist(), strict=True),
                list(block["outputs"].copy()), list(block["observe"]), block["work"].tolist(),
                block["compute_s"].tolist(), [ins[i, :r] for i, r in enumerate(block["input_rows"].tolist())],
                strict=True))
        if order.held:  # a block before the ones held was lost on the way: ask for it again
            if not gap_open:
                self.inbox.log.warning("%s's records %d..%d did not arrive before %d..%d: asking for them again",
                                       self.name, order.next, int(rows["seq"][0]) - 1, int(rows["seq"][0]),
                                       int(rows["seq"][-1]))
            self.ask()

    @property
    def duplicates(self) -> int:
        """Blocks that came twice (asked for again, and the first came after all)."""
        return self.order.copies

    def ask(self) -> None:
        """A ``resend`` of the records after the last one taken (up to the first one held), at
        most every ``ASK_S``."""
        now = time.monotonic()
        if now - self._asked_at < ASK_S or self.gone:
            return
        self._asked_at = now
        self.asks += 1
        order = self.order
        assert order.next is not None
        self.bus.publish(self.name, Resend(run=self.bus.run, name=self.name, instance=self.instance,
                                           after=order.next - 1, before=min(order.held) if order.held else 0))

    def nudge(self) -> None:
        """After ``RESEND_S`` with no message: ask again for a gap still open, or for the records
        of a wait that has gone on ``TAIL_ASK_S`` with nothing (the last block may be the lost one)."""
        if self.order.held or (self.waiting_since is not None and self.order.next != 1
                               and time.monotonic() - self.waiting_since > TAIL_ASK_S):
            self.ask()

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        """The handshake's init/ready exchange: the scenario out, the outputs at t = 0 back."""
        self.bus.publish(self.name, Init(run=self.bus.run, name=self.name, instance=self.instance,
                                         scenario=self.scenario, u0=None if u0 is None else u0.tolist()))
        now = time.monotonic()
        ready = self.inbox.wait(self, "ready", now + self.init_timeout, "initialisation",
                                slow=(now + SLOW_READY_S, f"{self.name} is still initialising: the first run after an "
                                      f"install or a change of the sources compiles the numba kernels (10-20 s, "
                                      f"cached afterwards)"))
        if len(ready.outputs) != self.sizes[1] or len(ready.observe) != self.sizes[2]:
            raise ParticipantLostError(f"{self.name}'s ready has {len(ready.outputs)} outputs and "
                                       f"{len(ready.observe)} observed values, its announcement {self.sizes[1:]}")
        self._observe[:] = ready.observe
        self.y0 = np.asarray(ready.outputs, dtype=np.float64)
        return self.y0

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
        self._expect = (step, n_micro, coeffs)

    def end_step(self) -> np.ndarray:
        assert self._expect is not None, "end_step without begin_step"
        step, n_micro, coeffs = self._expect
        macro, iteration = self._macro, self._iteration
        flags = (records.SAVE if self._save else 0) | (records.RESTORE if self._restore else 0)
        self._save = self._restore = False
        if not self.pending:
            what = f"step {macro} (t = {step * self.micro_step:.6g} s, iteration {iteration})"
            # before step 0 the participants meet on the data plane first (Stepper.barrier)
            wait = self.timeout + DEADLINE_SLACK_S + (barrier_timeout(self.timeout) if step == 0 else 0.0)
            self.waiting_since = time.monotonic()
            try:
                self.inbox.wait(self, "results", self.waiting_since + wait, what)
            finally:
                self.waiting_since = None
        key, outputs, observe, work, compute, rows = self.pending.popleft()
        if key != (macro, iteration, flags, step, n_micro):
            gap = self.order.gap
            lost = "" if gap is None else (f" (its records {gap[0]}..{gap[1] - 1} never arrived, asked for again "
                                           f"{self.asks} times)")
            raise CouplingError(f"{self.name}'s record says step {key[0]} iteration {key[1]} (flags {key[2]}, micro "
                                f"steps {key[3]}+{key[4]}); the master's copy of the algorithm took step {macro} "
                                f"iteration {iteration} (flags {flags}, micro steps {step}+{n_micro})" + lost)
        if coeffs.shape != rows.shape or coeffs.tobytes() != rows.tobytes():
            diff = float(np.max(np.abs(rows - coeffs))) if rows.shape == coeffs.shape else float("nan")
            raise CouplingError(f"{self.name} stepped step {macro} iteration {iteration} with inputs that differ from "
                                f"the ones the master computed from the recorded outputs (max |difference| "
                                f"{diff:.3g}): the data plane delivered something else")
        self._observe = observe
        self._work = work
        self.compute_s += compute
        return outputs  # type: ignore[no-any-return]

    def observe(self, out: np.ndarray) -> None:
        out[:] = self._observe

    def interface_work(self) -> float:
        return float(self._work)
