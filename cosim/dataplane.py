"""The direct data plane: each participant process runs its own copy of the master algorithm.

In that copy, the process's own model is a :class:`Local` participant (stepping it publishes its
outputs to the peers at once) and every other participant is a :class:`Peer` (its "step" waits
for that peer's published outputs). The algorithms decide only from the outputs they are given,
in a fixed order of operations (cosim.algorithms), so every copy takes the same decisions:
extrapolation, the convergence test, relaxation, Aitken, IQN-ILS. Outputs therefore go from
participant to participant, one hop, and the master is left the control plane: it grants windows
of steps, checks every step from the records the participants send it in blocks (the same
algorithm once more, fed from the records), writes the time series, records and handles faults.

A copy that ever sees a peer's attempt it did not expect (another step or iteration) stops the
run: the copies would have disagreed, which the design rules out, so it is reported, not mended.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import msgspec
import numpy as np

from cosim import algorithms, codec
from cosim.coupling import Wiring
from cosim.participant import Participant, Port
from cosim.records import RESTORE, SAVE, RecordBuffer
from cosim.scenario import Scenario
from cosim.transport import Bus, Receiver
from schemas.messages import Grant, Output, Resend, Start

FLUSH_AGE_S = 0.05  # a block of records goes to the master at least this often: it sees progress
# Blocks of records waiting for the sending thread; when that many wait (a master far behind), the
# stepping loop waits too, as the put itself made it wait before: memory stays bounded.
OUTBOX_BLOCKS = 64
HELLO = -1  # the step index of the data plane's start barrier
# A participant that has waited this long for a peer's output sends its own latest output again.
# Each receives on a ring (cosim.transport.Receiver) that drops its oldest sample when full, so a
# flood on the outputs' key (a stranger's, with the door open: its copies pass no check before the
# ring) can push a genuine output out; both participants would then wait for each other until the
# step timeout. Whichever output was lost is the latest its sender made (it has been waiting
# since), so sending it again heals the run; the receiver takes an exact repeat of the attempt it
# took last as nothing (``Outputs.repeats``).
RESEND_S = 0.25
# The blocks of records a participant keeps after sending them, in bytes: the master asks for a
# block again (``resend``) when a later one arrives first, so one lost on the way does not end
# the run. The master checks at most a grant window (2048 steps) behind, so a few seconds of
# blocks are enough; past this, the oldest go.
KEEP_BYTES = 4 << 20
RESEND_MIN_S = 0.2  # resends served at most this often (in an open run anyone may ask)
IN_FLIGHT_S = 0.5  # a block sent less than this long ago may still be on its way


def barrier_timeout(step_timeout_s: float) -> float:
    """How long the participants may take to meet on the data plane before step 0 (at most 30 s:
    the step timeout of participants whose progress the master watches is a minute or more)."""
    return max(5.0, min(10 * step_timeout_s, 30.0))


class PeerLostError(RuntimeError):
    """A peer this participant needs stopped answering or left the run."""

    def __init__(self, peer: str, message: str) -> None:
        super().__init__(message)
        self.peer = peer


class Ended(RuntimeError):  # noqa: N818 (a control-flow signal, not a failure)
    """The master stopped the run or left it while this participant was stepping."""


class Control:
    """What the process's callbacks tell the stepping loop (set from Zenoh's threads)."""

    def __init__(self) -> None:
        self.ended = False
        self.lost: set[str] = set()  # instances of peers whose liveliness token left


class _Attempts:
    """Step and iteration of the current attempt, from the calls the algorithm makes."""

    def __init__(self) -> None:
        self.macro = 0
        self.iteration = 0
        self.restore = False
        self.save = False

    def begin(self, step: int, n_micro: int) -> None:
        if self.restore:
            self.iteration += 1
        else:
            self.iteration = 0
            self.macro = step // n_micro


class Local(Participant):
    """This process's model inside its copy of the algorithm."""

    def __init__(self, model: Participant, y0: np.ndarray, send: Callable[[bytes], None], run: str, instance: str,
                 buffer: RecordBuffer, stats: dict[str, Any], flush: Callable[[], None]) -> None:
        """``flush``: the buffer's block sent now (it holds as many records as a block may)."""
        self.model = model
        self.flush = flush
        self.name, self.inputs, self.outputs = model.name, model.inputs, model.outputs
        self.columns, self.micro_step = model.columns, model.micro_step
        self.y0 = y0
        self.send = send
        self.run, self.instance = run, instance
        self.buffer = buffer
        self.stats = stats
        self.at = _Attempts()
        self.y = y0
        self.seq = 0
        self._encode = msgspec.json.Encoder().encode
        self._obs = np.zeros(len(model.columns))

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        return self.y0

    def save(self) -> None:
        self.model.save()
        self.at.save = True

    def restore(self) -> None:
        self.model.restore()
        self.at.restore = True
        self.stats["restores"] += 1

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        at = self.at
        at.begin(step, n_micro)
        t0 = time.perf_counter()
        y = self.model.step(step, n_micro, coeffs)
        dt = time.perf_counter() - t0
        # the peers wait for this: send before anything else
        self.send(self._encode(Output(run=self.run, name=self.name, instance=self.instance, step=at.macro,
                                      iteration=at.iteration, outputs=y.tolist())))
        self.y = y
        self.seq += 1
        model = self.model
        model.observe(self._obs)
        self.buffer.add(self.seq, at.macro, at.iteration, (SAVE if at.save else 0) | (RESTORE if at.restore else 0),
                        step, n_micro, (step + n_micro) * self.micro_step, model.interface_work(), dt, coeffs, y,
                        self._obs)
        at.save = at.restore = False
        if self.buffer.over():
            self.flush()
        self.stats["commands"] += 1
        self.stats["compute_s"] += dt
        if at.iteration == 0:
            self.stats["steps"] += 1

    def end_step(self) -> np.ndarray:
        return self.y

    def interface_work(self) -> float:
        return self.model.interface_work()


class Outputs:
    """The peers' ``output`` messages of the run, from one subscriber declared before the
    handshake, sorted by sender: each peer's attempts arrive in order on their own route."""

    def __init__(self, receiver: Receiver, run: str, reject: Callable[[str], None],
                 refuse: Callable[[str, str], None]) -> None:
        self.receiver = receiver
        self.run = run
        self.reject = reject
        self.refuse = refuse  # (sender, why): a sealed output the run does not take (a replay)
        self.waiting: dict[str, deque[Output]] = {}  # peer name -> arrived for later
        self.instances: dict[str, str] = {}
        # peer -> (step, iteration) of its last output taken in: each peer's attempts come in
        # order, so one not after it is a copy (their seal is the MAC alone: cosim.auth, version 2)
        self.last: dict[str, tuple[int, int]] = {}
        self.hellos: dict[str, int] = {}  # peer -> highest hello flag heard (see Stepper.barrier)
        self.repeats = 0  # outputs of the attempt last taken from their sender, sent again (RESEND_S)
        self._decode = msgspec.json.Decoder(Output).decode

    def expect(self, name: str, instance: str) -> None:
        self.instances[name] = instance
        self.waiting[name] = deque()
        self.last[name] = (HELLO, 1 << 62)

    def next(self, name: str, deadline: float, interrupted: Callable[[], bool]) -> Output | None:
        queued = self.waiting.get(name)  # name "": only a hello is wanted
        if queued:
            return queued.popleft()
        while True:
            payload = self.receiver.wait(deadline, interrupted)
            if payload is None:
                return None
            try:
                msg = self._decode(payload)
            except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                self.reject(f"output: {exc}")
                continue
            if msg.run != self.run or self.instances.get(msg.name) != msg.instance:
                # sealed, so sent by a process holding the key: its own outputs or another run's, sent
                # back. One fixed cause and a known name (what is refused is counted per kind, sender
                # and cause: a stranger's free text in an open run must not grow that table)
                self.refuse(msg.name if msg.name in self.instances else "(not a peer)",
                            "not from a peer of this run (another instance or run: a replay)")
                continue
            if msg.step == HELLO:
                self.hellos[msg.name] = max(self.hellos.get(msg.name, 0), msg.iteration)
                if name == "":
                    return msg
                continue
            attempt = (msg.step, msg.iteration)
            if attempt == self.last[msg.name]:  # sent again by a peer that waited (or a copy): nothing new
                self.repeats += 1
                continue
            if attempt < self.last[msg.name]:
                self.refuse(msg.name, f"seen before (a replay of step {msg.step} iteration {msg.iteration})")
                continue
            self.last[msg.name] = attempt
            if msg.name == name:
                return msg
            other = self.waiting[msg.name]
            if len(other) >= 64:  # a peer is never more than one attempt ahead
                self.reject(f"output: {msg.name} too far ahead")
                continue
            other.append(msg)


class Peer(Participant):
    """Another participant inside this process's copy of the algorithm: its outputs arrive."""

    takes_inputs = False  # it builds its own from this process's outputs; a copy here would be read by no one

    def __init__(self, name: str, instance: str, inputs: tuple[Port, ...], outputs: tuple[Port, ...],
                 y0: np.ndarray, micro_step: float, arrivals: Outputs, timeout_s: float, control: Control,
                 reject: Callable[[str], None], resend: Callable[[], None] = lambda: None) -> None:
        """``resend``: this process's latest output sent again, while a wait goes past RESEND_S."""
        self.name, self.instance, self.inputs, self.outputs = name, instance, inputs, outputs
        self.micro_step = micro_step
        self.y0 = y0
        self.arrivals = arrivals
        self.timeout = timeout_s
        self.control = control
        self.reject = reject
        self.resend = resend
        self.at = _Attempts()
        self.size = len(y0)
        arrivals.expect(name, instance)

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        return self.y0

    def save(self) -> None:
        pass

    def restore(self) -> None:
        self.at.restore = True

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        self.at.begin(step, n_micro)

    def _interrupted(self) -> bool:
        return self.control.ended or self.instance in self.control.lost

    def end_step(self) -> np.ndarray:
        at = self.at
        at.restore = False
        want = (at.macro, at.iteration)
        deadline = time.monotonic() + self.timeout
        while True:
            msg = self.arrivals.next(self.name, min(deadline, time.monotonic() + RESEND_S), self._interrupted)
            if msg is None and time.monotonic() < deadline and not self._interrupted():
                self.resend()
                continue
            if msg is None:
                if self.control.ended:
                    raise Ended()
                what = f"step {want[0]} iteration {want[1]}"
                if self.instance in self.control.lost:
                    raise PeerLostError(self.name, f"{self.name} left the run (its liveliness token left) during {what}")
                raise PeerLostError(self.name, f"{self.name} sent no output for {what} within {self.timeout:g} s")
            got = (msg.step, msg.iteration)
            if got == want:
                if len(msg.outputs) != self.size:
                    raise algorithms.CouplingError(f"{self.name} sent {len(msg.outputs)} outputs, its ports say "
                                                   f"{self.size}")
                return np.asarray(msg.outputs, dtype=np.float64)
            if got < want:
                self.reject(f"output: {self.name}'s step {got[0]} iteration {got[1]} already taken")
                continue
            raise algorithms.CouplingError(
                f"{self.name} sent step {got[0]} iteration {got[1]} while this participant's copy of the algorithm "
                f"expected step {want[0]} iteration {want[1]}: the copies disagree")


class Stepper:
    """The stepping loop of one participant process, from ``start`` to its last macro step."""

    def __init__(self, model: Participant, sc: Scenario, start: Start, bus: Bus, instance: str,
                 stats: dict[str, Any], control: Control, reject: Callable[[str], None],
                 log: logging.Logger, outputs: Receiver, grants: Receiver) -> None:
        """``outputs``, ``grants``: receivers of ``cosim/<run>/*/output`` and the master's grants,
        declared before the handshake."""
        self.sc = sc
        self.bus = bus
        self.control = control
        self.log = log
        self.total = sc.n_macro
        self.granted = start.grant
        self.grants = grants
        arrivals = Outputs(outputs, bus.run, reject, lambda name, why: bus.refuse(bus.key(name, "output"), why))
        self.results = bus.sender(model.name, "results")
        # The record blocks go to the master from a thread of their own: a put of a block took 0.2-0.45
        # ms in the running processes (one every ~32 steps, 51 us in isolation), all of it on the
        # critical path when the stepping loop made it. Zenoh's put releases the GIL.
        self._outbox: queue.Queue[tuple[int, int, bytes] | None] = queue.Queue(maxsize=OUTBOX_BLOCKS)
        self._sending = threading.Thread(target=self._send_results, name="results", daemon=True)
        self._send_failed = False  # logged once
        self.stats = stats
        self.instance = instance
        # (first seq, last seq, block, when sent) of the blocks sent, KEEP_BYTES at most: what a resend takes
        self._kept: deque[tuple[int, int, bytes, float]] = deque()
        self._served_at = -1e9  # the last resend served (RESEND_MIN_S)
        self._kept_bytes = 0
        self._kept_lock = threading.Lock()  # the sending thread adds, Zenoh's thread reads (resend)
        bus.subscribe(bus.key(model.name, "resend"), self._on_resend)
        self.buffer = RecordBuffer(bus.run, model.name, instance, sum(p.size for p in model.inputs),
                                   sum(p.size for p in model.outputs), len(model.columns), max(1, start.batch))
        self.oldest = 0.0
        send_output = bus.sender(model.name, "output", ordered=True)
        latest = [b""]  # the output this process put last (RESEND_S)

        def send_kept(payload: bytes) -> None:
            latest[0] = payload
            send_output(payload)

        def resend() -> None:
            if latest[0]:
                send_output(latest[0])
        members: list[Participant] = []
        for info in start.participants:
            y0 = np.asarray(info.y0, dtype=np.float64)
            if info.name == model.name:
                members.append(Local(model, y0, send_kept, bus.run, instance, self.buffer,
                                     stats, self.flush))  # the same publisher as the hellos (one order)
            else:
                ports = codec.participant_ports(info.inputs), codec.participant_ports(info.outputs)
                members.append(Peer(info.name, info.instance, *ports, y0, model.micro_step, arrivals,
                                    start.step_timeout_s, control, reject, resend))
                bus.watch_liveliness(bus.key(info.name, f"alive/{info.instance}"),
                                     lambda key, alive: None if alive else control.lost.add(key.rsplit("/", 1)[-1]))
        self.arrivals = arrivals
        encode = msgspec.json.Encoder().encode
        self.send_hello = lambda flag: send_output(encode(Output(run=bus.run, name=model.name, instance=instance,
                                                                 step=HELLO, iteration=flag, outputs=[])))
        self.barrier_timeout = barrier_timeout(start.step_timeout_s)
        # every copy of the algorithm sees the participants in the master's order (its start's)
        self.algorithm = algorithms.make(members, algorithms.CouplingConfig.from_scenario(sc),
                                         Wiring.declared(members, sc.connections))

    def barrier(self, timeout_s: float) -> None:
        """Before step 0: every peer must receive this participant's outputs, and the other way
        round. A put reaches only the subscribers its session knows of, and two participants'
        sessions meet through the master's after the handshake began, so nothing says the link
        is up at ``start``. Hellos (step -1) every 20 ms, flag 1 once every peer was heard; done
        once every peer's flag 1 arrived (its hello reached us, ours reached it)."""
        arrivals, send = self.arrivals, self.send_hello
        peers = set(arrivals.instances)
        deadline = time.monotonic() + timeout_s
        next_hello = 0.0
        while True:
            heard_all = peers <= set(arrivals.hellos)
            now = time.monotonic()
            if all(arrivals.hellos.get(p, 0) >= 1 for p in peers):
                send(1)  # the peers that heard us only with flag 0 wait for this one
                return
            if now >= next_hello:
                send(1 if heard_all else 0)
                next_hello = now + 0.02
            if now > deadline:
                missing = sorted(p for p in peers if arrivals.hellos.get(p, 0) < 1)
                raise PeerLostError(missing[0], f"no data-plane link with {', '.join(missing)} within {timeout_s:g} s "
                                                f"({self.bus.connected_peers()} Zenoh peers connected; Zenoh's "
                                                f"gossip did not connect them: give one --listen EP, the other "
                                                f"--connect EP)")
            arrivals.next("", min(next_hello, deadline), lambda: self.control.ended)
            if self.control.ended:
                raise Ended()

    def flush(self) -> None:
        n = len(self.buffer)
        if n:
            seqs = self.buffer.rows["seq"]
            item = (int(seqs[0]), int(seqs[n - 1]), codec.encode(self.buffer.take()))
            if self._sending.is_alive():
                self._outbox.put(item)
            else:
                self._send_block(item)

    def _send_block(self, item: tuple[int, int, bytes]) -> None:
        with self._kept_lock:
            self._kept.append((*item, time.monotonic()))
            self._kept_bytes += len(item[2])
            while self._kept_bytes > KEEP_BYTES and len(self._kept) > 1:
                self._kept_bytes -= len(self._kept.popleft()[2])
        self.results(item[2])

    def _send_results(self) -> None:
        """The sending thread: each block in the order taken, until the ``None`` at the end."""
        while (item := self._outbox.get()) is not None:
            try:
                self._send_block(item)
            except Exception as exc:  # a closed session: the master's deadline and liveliness say the rest
                if not self._send_failed:
                    self._send_failed = True
                    self.log.error("cannot send records to the master: %s", exc)

    def _on_resend(self, key: str, payload: bytes) -> None:
        """The master's ``resend`` (Zenoh's thread): the kept blocks it names, sent again."""
        try:
            msg: Resend = codec.decode("resend", payload, self.bus.run)
        except codec.DecodeError as exc:
            self.log.warning("rejected: %s", exc)
            return
        now = time.monotonic()
        if msg.instance != self.instance or now - self._served_at < RESEND_MIN_S:  # the master asks every 0.25 s
            return
        self._served_at = now
        # with no later block held (``before`` 0) the master cannot tell a lost block from one on
        # its way: only those sent a while ago go again (a copy of one that arrives is counted, not taken)
        sent_by = now if msg.before > 0 else now - IN_FLIGHT_S
        with self._kept_lock:
            oldest = self._kept[0][0] if self._kept else None
            due = [b for first, last, b, at in self._kept
                   if last > msg.after and (msg.before <= 0 or first < msg.before) and at <= sent_by]
        try:
            for block in due:
                self.results(block)
        except Exception as exc:  # a closed session, at the very end
            self.log.error("cannot send records to the master again: %s", exc)
            return
        self.stats["resent"] += len(due)
        if due or msg.before > 0:
            self.log.warning("the master asked again for the records after seq %d%s: sent %d block(s)%s", msg.after,
                             f" and before {msg.before}" if msg.before > 0 else "", len(due),
                             "" if due or oldest is None or oldest <= msg.after + 1 else
                             f" (the oldest kept begins at seq {oldest}: KEEP_BYTES)")

    def _drain(self, timeout_s: float = 10.0) -> None:
        """Every block taken so far handed to Zenoh before the loop returns (the master's bye waits)."""
        if self._sending.is_alive():
            self._outbox.put(None)
            self._sending.join(timeout_s)

    def _wait_grant(self, step: int) -> None:
        self.flush()
        while step >= self.granted:
            payload = self.grants.wait(time.monotonic() + 3600.0, lambda: self.control.ended)
            if self.control.ended:
                raise Ended()
            if payload is None:
                continue
            try:
                grant: Grant = codec.decode("grant", payload, self.bus.run)
            except codec.DecodeError as exc:
                self.log.warning("rejected: %s", exc)
                continue
            self.granted = max(self.granted, min(grant.upto, self.total))

    def run(self) -> None:
        """Step to the end of the run; raises :class:`PeerLostError`, :class:`Ended` or
        :class:`~cosim.algorithms.CouplingError`, with every record taken so far sent."""
        import warnings

        alg = self.algorithm
        control = self.control
        buffer = self.buffer
        clock = time.monotonic
        self._sending.start()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", algorithms.ConvergenceWarning)  # the master counts them
                t0 = time.monotonic()
                self.barrier(self.barrier_timeout)
                self.log.info("data plane up with %s in %.0f ms", ", ".join(self.arrivals.instances),
                              1e3 * (time.monotonic() - t0))
                alg.initialize()
                for n in range(self.total):
                    if n >= self.granted:
                        self._wait_grant(n)
                    if control.ended:
                        raise Ended()
                    if not len(buffer):
                        self.oldest = clock()
                    alg.advance()
                    if buffer.full() or clock() - self.oldest > FLUSH_AGE_S:
                        self.flush()
        finally:
            self.flush()
            self._drain()
            if self.arrivals.repeats:
                self.log.info("%d outputs of an attempt already taken came again (sent again by a peer that waited "
                              "%g s, or copies)", self.arrivals.repeats, RESEND_S)


__all__ = ["Stepper", "Local", "Peer", "Control", "PeerLostError", "Ended", "FLUSH_AGE_S", "RESEND_S"]
