"""The master process: owns simulated time and enforces the macro-step protocol over Zenoh.

Protocol, master side (docs/protocol.md):

1. declare the master's liveliness token, collect announcements of the participants the run
   needs (the scenario's ``cosim.participants``); refuse a schema version or ports that do not
   fit its connections, with one line; ignore (and log) a second instance of a name already accepted;
2. ``init`` each accepted instance with the scenario in the declared order (the robot before the
   workpiece: the workpiece needs the robot's outputs at t = 0), wait for ``ready``;
3. ``start`` each with every participant's instance, ports and outputs at t = 0 and the first
   grant; the participants then step on their own, outputs straight to each other;
4. run the scheme's algorithm once more on the records the participants send (``results``
   blocks): every attempt checked, the time series written from checked records, a ``grant``
   extending the window as it goes; a participant whose liveliness token leaves, or whom a peer
   names after the step deadline, aborts the run at once, naming it and the step;
5. ``stop`` (ok or error), collect the participants' ``bye`` statistics, write ``summary.json``.

Exit codes: 0 run complete, 1 run aborted (participant lost, divergence, a full disk) or an output
cut short (the recording), 2 bad input (an output place that cannot be written too), 128 + the
signal's number when stopped by SIGINT or SIGTERM (``cosim.interrupts``, ``cosim.rundir``).
"""

from __future__ import annotations

import logging
import os
import queue
import shlex
import signal
import sys
import time
import uuid
from pathlib import Path

from cosim import algorithms, auth, codec, interrupts, timeseries
from cosim.algorithms import CouplingError
from cosim.coupling import Wiring, WiringError
from cosim.extras import missing
from cosim.observer import RERUN_SINKS, Feed
from cosim.participant import Port
from cosim.progress import Progress, Reminder
from cosim.rundir import OutputError, begin, check_writable, check_writable_file, finish, prepare_out, storage_reason
from cosim.scenario import Scenario, ScenarioError, load
from cosim.transport import (
    DEFAULT_ENDPOINT,
    Bus,
    MessageTooLargeError,
    TransportError,
    endpoints,
    one_runtime,
    process_config,
)
from cosim.usage import (
    INIT_TIMEOUT_RANGE,
    STEP_TIMEOUT_RANGE,
    OneLineParser,
    UserError,
    add_bus_flags,
    check_environment,
    seconds,
)
from master_node import harness
from master_node.remote import Checked, Inbox, ParticipantLostError
from master_node.roles import unknown_participants
from master_node.watchdog import Watchdog, local_pid, wall_deadline
from schemas.messages import Announce, Grant, Peer, Start, Stop

BATCH = 64  # records per results message: the master checks behind the data plane, in blocks
WINDOW = 2048  # macro steps the participants may run ahead of the master's checks
log = logging.getLogger("cosim.master")


class HandshakeError(RuntimeError):
    pass


def collect(bus: Bus, timeout_s: float, endpoint: str,
            expected: dict[str, tuple[tuple[Port, ...], tuple[Port, ...]]]) -> dict[str, Announce]:
    """Announcements of the participants the run needs, first instance of each name wins; every
    few seconds a line saying which are missing and how to start them (``endpoint``: where they
    reach this master)."""
    roles = tuple(expected)
    template = {r: (harness.participant_class(r).inputs, harness.participant_class(r).outputs) for r in roles}
    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    bus.subscribe(bus.key("*", "announce"), lambda key, payload: inbox.put(payload))
    # numba's first call (0.2-0.7 s) while the participants start, not at the first step (the
    # master's check would trail the data plane by that much, and a short run would end that late), and
    # after the subscription: an announcement made meanwhile waits in the inbox
    algorithms.warm_up()
    accepted: dict[str, Announce] = {}
    deadline = time.monotonic() + timeout_s
    remind = Reminder(log.info)
    while len(accepted) < len(roles):
        left = deadline - time.monotonic()
        missing = [r for r in roles if r not in accepted]
        if left <= 0:
            raise HandshakeError(f"no announcement from {', '.join(missing)} in run {bus.run!r} within {timeout_s:g} s")
        wait = remind(f"waiting for {', '.join(missing)} to announce in run {bus.run!r} on {endpoint} "
                      f"({left:.0f} s left): start " + " and ".join(f"`cosim {r} --run {bus.run} --connect {endpoint}`"
                                                                   for r in missing))
        try:
            payload = inbox.get(timeout=min(left, wait))
        except queue.Empty:
            continue
        try:
            ann = codec.decode("announce", payload, bus.run)
        except codec.DecodeError as exc:
            raise HandshakeError(f"refused an announcement: {exc}") from None
        if ann.name not in roles:
            log.warning("ignored participant %r: this run needs %s", ann.name, ", ".join(roles))
            continue
        if ann.name in accepted:
            if ann.instance != accepted[ann.name].instance:
                log.warning("ignored a second %r (instance %s, pid %d): %s already joined", ann.name, ann.instance,
                            ann.pid, accepted[ann.name].instance)
            continue
        accepted[ann.name] = ann
        log.info("%s joined: instance %s, pid %d on %s", ann.name, ann.instance, ann.pid, ann.host)
    for r in roles:
        want = expected[r]
        got = (codec.participant_ports(accepted[r].inputs), codec.participant_ports(accepted[r].outputs))
        if got not in (want, template[r]):
            raise HandshakeError(f"ports do not fit: {r} announced inputs ({_desc(got[0])}), outputs ({_desc(got[1])}); "
                                 f"this run's {r} has inputs ({_desc(want[0])}), outputs ({_desc(want[1])})")
    return {r: accepted[r] for r in roles}


def _desc(ports: tuple[Port, ...]) -> str:
    return ", ".join(f"{p.name}[{p.size}] {p.unit}" for p in ports)


def expected_ports(sc: Scenario) -> dict[str, tuple[tuple[Port, ...], tuple[Port, ...]]]:
    """Each participant's (inputs, outputs) in this scenario, checked against its connections
    (HandshakeError): what the master holds them to, whatever their announcements said."""
    ports = {r: harness.participant_class(r).ports_for(sc) for r in sc.participants}
    try:
        Wiring.declared([_Named(r, *p) for r, p in ports.items()], sc.connections)
    except WiringError as exc:
        raise HandshakeError(str(exc)) from None
    return ports


class _Named:
    def __init__(self, name: str, inputs: tuple[Port, ...], outputs: tuple[Port, ...]) -> None:
        self.name, self.inputs, self.outputs = name, inputs, outputs


def router_answers(bus: Bus, timeout_s: float) -> str | None:
    """The id of the router this session is connected to if its admin space answers (`cosim
    router` opens it read-only; deploy/zenohd.json5 does for zenohd), else None."""
    routers = [str(z) for z in bus.session.info.routers_zid()]
    if routers and any(r.ok is not None for r in bus.session.get(f"@/{routers[0]}/router", timeout=timeout_s)):
        return routers[0]
    return None


class Granter:
    """Start messages and grants: the participants step on their own within a window of macro
    steps ahead of the master's checks, which bounds what is in flight (and the master's inbox)."""

    def __init__(self, bus: Bus, members: dict[str, Checked], total: int, step_timeout_s: float) -> None:
        self.bus = bus
        self.members = members
        self.total = total
        self.timeout = step_timeout_s
        self.granted = self.first = min(WINDOW, total)  # the start's grant
        self.done = 0  # macro steps checked
        self._send = bus.sender("master", "grant", ordered=True)  # the highest counts: copies change nothing
        self.cpu_started: float | None = None

    def started(self, master: object) -> None:
        self.cpu_started = time.process_time()  # the master's CPU from here is the stepping's
        peers = [Peer(name=m.name, instance=m.instance, inputs=codec.ports(m.inputs), outputs=codec.ports(m.outputs),
                      y0=[] if m.y0 is None else m.y0.tolist()) for m in self.members.values()]
        for m in self.members.values():
            self.bus.publish(m.name, Start(run=self.bus.run, name=m.name, instance=m.instance, participants=peers,
                                           grant=self.granted, batch=BATCH, step_timeout_s=self.timeout))

    def after_step(self, done: int) -> None:
        self.done = done
        if done + WINDOW // 2 > self.granted and self.granted < self.total:
            self.granted = min(done + WINDOW, self.total)
            self.grant()

    def grant(self) -> None:
        self._send(codec.encode(Grant(run=self.bus.run, upto=self.granted)))

    def idle(self) -> None:
        """After ``RESEND_S`` without a message: the latest grant again. Participants take grants
        from a bounded ring that a flood on the grant's key can overrun; one that lost the grant
        it waits for would otherwise wait until the master's step deadline ends the run."""
        if self.first < self.granted and self.done < self.total:  # once every step is checked, none waits for one
            self.grant()


def lost_report(bus: Bus, proxies: dict[str, Checked], router: str | None) -> str:
    """After one participant was lost: which are unreachable with it, and whether this process
    still has a Zenoh network at all (a router stopped or unplugged takes every participant with
    it; the first one the master waited for is only the first to be noticed). ``router``: the
    router that answered at the start of the run, if any."""
    if bus.connected_peers() == 0:
        return f"; lost {', '.join(proxies)}: no Zenoh router or peer is connected any more"
    # a frozen or unplugged router keeps its link until the lease ends, and the session answers
    # liveliness queries from its own cache: ask the router itself
    if router is not None and router_answers(bus, 0.3) is None:
        return f"; lost {', '.join(proxies)}: the Zenoh router {router} does not answer (stopped or unreachable)"
    alive = set(bus.alive(bus.key("*", "alive/*"), timeout_s=0.3))
    lost = [n for n, p in proxies.items() if p.gone or bus.key(n, f"alive/{p.instance}") not in alive]
    if len(lost) > 1:
        return f"; lost {', '.join(lost)}: none answers a liveliness query (router or network down?)"
    return ""


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except UserError as exc:  # before anything started: nothing to stop or to write
        print(f"error: {exc}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    ap = OneLineParser(prog="python -m master_node", description=__doc__.splitlines()[0])
    env = os.environ
    ap.add_argument("scenario", nargs="?", default=env.get("COSIM_SCENARIO") or None,
                    help="scenario file (env COSIM_SCENARIO)")
    ap.add_argument("--out", default=env.get("COSIM_OUT") or None, help="output directory (env COSIM_OUT)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="scenario override, repeatable (env COSIM_SET: space-separated KEY=VALUE, applied first)")
    add_bus_flags(ap, mode=True, connect="Zenoh endpoint(s) to connect to, e.g. a router",
                  listen_default=f"{DEFAULT_ENDPOINT} unless --connect is given")
    ap.add_argument("--step-timeout", type=seconds("--step-timeout", *STEP_TIMEOUT_RANGE), default=1.0,
                    help="seconds a participant has for one step")
    ap.add_argument("--init-timeout", type=seconds("--init-timeout", *INIT_TIMEOUT_RANGE), default=120.0,
                    help="seconds to wait for participants to join")
    ap.add_argument("--force", action="store_true", help="replace --out if it holds a run (removed first, whole)")
    ap.add_argument("--record", default=env.get("COSIM_RECORD") or None,
                    help="record every message of the run to this MCAP file (env COSIM_RECORD)")
    ap.add_argument("--rerun", nargs="+", metavar="SINK", help="live Rerun view: spawn | connect [URL] | "
                                                              "save FILE.rrd | serve")
    ap.add_argument("--reference", help="with --rerun: a cosim mono run directory for the eq. 1 error plots")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        check_environment()
    except ValueError as exc:
        raise UserError(str(exc)) from None
    interrupts.install()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s master: %(message)s", stream=sys.stderr)
    if args.scenario is None or args.out is None:
        print(f"error: {'a scenario file (argument or COSIM_SCENARIO)' if args.scenario is None else '--out (or COSIM_OUT)'}"
              f" is required", file=sys.stderr)
        return 2
    try:
        env_sets = shlex.split(env.get("COSIM_SET", ""))
    except ValueError as exc:
        print(f"error: COSIM_SET = {env.get('COSIM_SET')!r}: expected space-separated KEY=VALUE ({exc})", file=sys.stderr)
        return 2
    try:
        sc = load(args.scenario, env_sets + args.set)
    except ScenarioError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if (problem := unknown_participants(sc)) is not None:
        print(f"error: {problem}", file=sys.stderr)
        return 2
    try:
        key = auth.load()  # no key, no run: before anything is made
    except auth.RunKeyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        check_writable(out, "--out")
        if args.record:
            check_writable_file(Path(args.record), "--record")
    except OutputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    one_runtime()
    try:
        bus = Bus(args.run, process_config(args.mode, args.listen, args.connect, hub=True), key)
    except (ValueError, TransportError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        prepare_out(out, args.force)
    except UserError:
        bus.close()
        raise
    try:
        begin(out, sc, "cosim-distributed", run=args.run)
    except OutputError as exc:
        bus.close()
        print(f"error: {exc}", file=sys.stderr)
        return 1
    # Observers run in their own niced processes, fed from this bus's tap (cosim.observer): the
    # master sees every message of the protocol in the order it acted on them.
    observers: list[Feed] = []
    if args.record:
        observers.append(Feed("recorder", ["record", "--stdin", "--run", bus.run, "--out", args.record, "--scenario",
                                           args.scenario, "--scenario-json", str(out / "scenario.json"), "--nice", "10"],
                              output=args.record))
    if args.rerun:
        problem = missing("rerun")  # the view extra: a node image runs without it
        if problem is None and args.rerun[0] not in RERUN_SINKS:
            problem = f"expected one of {', '.join(RERUN_SINKS)}"
        if args.reference and not Path(args.reference).exists():
            problem = f"--reference {args.reference}: no such run directory or recording"
        if problem:
            print(f"error: --rerun {' '.join(args.rerun)}: {problem}", file=sys.stderr)
            for feed in observers:
                feed.close()
            bus.close()
            return 2
        observers.append(Feed("view", ["view", "--stdin", "--run", bus.run, "--rerun", *args.rerun]
                              + (["--reference", args.reference] if args.reference else []),
                              output=args.rerun[1] if args.rerun[0] == "save" and len(args.rerun) > 1 else None))
    for feed in observers:
        bus.taps.append(feed.tap)
    proxies: dict[str, Checked] = {}
    inbox = Inbox(bus, log)
    status, reason, code = "aborted", "", 1
    tally = harness.Tally()
    start = time.perf_counter()
    router: str | None = None
    network_gone = False
    watchdog: Watchdog | None = None
    progress: Progress | None = None
    granter: Granter | None = None
    try:
        bus.token("master", uuid.uuid4().hex[:12])
        reach = endpoints(args.connect, "COSIM_CONNECT") or endpoints(args.listen, "COSIM_LISTEN") or [DEFAULT_ENDPOINT]
        expected = expected_ports(sc)
        roles = tuple(expected)
        announced = collect(bus, args.init_timeout, reach[0], expected)
        router = router_answers(bus, 1.0)
        # participants on this host: hung when they get no CPU time for the step timeout, and
        # a wall-clock deadline wide enough for a loaded machine (master_node.watchdog)
        watched = {n: p for n, a in announced.items() if (p := local_pid(a.host, a.pid, a.role)) is not None}
        step_wall = wall_deadline(args.step_timeout) if len(watched) == len(roles) else args.step_timeout
        watchdog = Watchdog(watched, args.step_timeout, inbox.lost)
        for name in roles:
            proxies[name] = Checked(inbox, announced[name], sc.data, sc.micro_step, step_wall, args.init_timeout,
                                    expected[name])
            proxies[name].work_sign = harness.work_sign(name)

        def on_liveliness(key: str, alive: bool) -> None:
            parts = key.split("/")  # cosim/<run>/<name>/alive/<instance>
            if len(parts) == 5 and not alive and parts[2] in proxies and parts[4] == proxies[parts[2]].instance:
                inbox.lost(parts[2], "its liveliness token left the network")

        bus.watch_liveliness(bus.key("*", "alive/*"), on_liveliness)
        progress = Progress("master", sc.n_macro, enabled=not args.quiet)
        granter = Granter(bus, proxies, sc.n_macro, step_wall)
        inbox.idle = granter.idle
        watchdog.start()
        harness.run(sc, out, progress=progress, participants=[proxies[n] for n in roles],
                    started=granter.started, after_step=granter.after_step, tally=tally)
        interrupts.finishing()
        status, reason, code = "ok", "run complete", 0
    except HandshakeError as exc:
        interrupts.finishing()
        reason, code = str(exc), 2
    except MessageTooLargeError as exc:  # an init or start the transport cannot carry: a setup matter
        interrupts.finishing()
        reason, code = str(exc), 2
        log.error("aborting run %s: %s", args.run, reason)
    except (ParticipantLostError, CouplingError) as exc:
        interrupts.finishing()
        report = lost_report(bus, proxies, router) if isinstance(exc, ParticipantLostError) else ""
        network_gone = "no Zenoh router" in report or "does not answer" in report  # nobody can say bye
        reason, code = str(exc) + report, 1
        log.error("aborting run %s: %s", args.run, reason)
    except interrupts.Interrupted as exc:
        interrupts.finishing()
        status, reason, code = "interrupted", exc.reason, exc.code
        log.warning("run %s %s at macro step %d; writing the outputs", args.run, reason, tally.macro_steps)
    except KeyboardInterrupt:  # the default SIGINT handler (this main in a thread other than the main one)
        status, reason, code = "interrupted", "interrupted", 130
    except OSError as exc:  # an output that cannot be written (a full disk): what fit is kept
        interrupts.finishing()
        reason, code = storage_reason(exc), 1
        log.error("aborting run %s: %s", args.run, reason)
    finally:
        interrupts.finishing()
        if watchdog is not None:
            watchdog.stop()
        if progress is not None:
            progress.close()  # a bar half drawn on a terminal ends its line before anything else is said
        try:
            bus.publish("master", Stop(run=bus.run, status="ok" if status == "ok" else "error", reason=reason))
            deadline = time.monotonic() + (2.0 if code == 0 else 0.0 if network_gone else 0.5)
            stats = inbox.collect_byes(deadline)
        finally:
            bus.close(timeout_s=2.0 if code == 0 else 0.5)
            incomplete = [gap for feed in observers if (gap := observer_gap(feed, feed.close(), out)) is not None]
    wall = time.perf_counter() - start
    if status == "ok" and incomplete:
        status, reason, code = "incomplete", "run complete, but " + "; ".join(i["why"] for i in incomplete), 1
    result = tally.result()
    summary = harness.summary(sc, result, "cosim-distributed")
    # the participants' counters travel in their byes (None: a participant left without one)
    counters = {n: None if b is None else b["counters"] for n, b in stats.items()}
    summary.update(chip_search_misses=harness.chip_search_misses(counters), counters=counters)
    refused = {"master": dict(bus.refused)} | {n: b["refused"] for n, b in stats.items() if b and b.get("refused")}
    summary.update(rows=timeseries.count(out / timeseries.FILENAME), run=args.run, status=status, reason=reason,
                   total_wall_s=round(wall, 3), rejected=inbox.rejected, authenticated=bus.secret is not None,
                   sealed=bus.sealed, key_id=auth.fingerprint(bus.secret) if bus.secret is not None else None,
                   refused=refused, attacked=bool(bus.refused) or len(refused) > 1,
                   master_cpu_s=round(time.process_time(), 3), incomplete=incomplete,
                   master_stepping_cpu_s=None if granter is None or granter.cpu_started is None else
                   round(time.process_time() - granter.cpu_started, 3),
                   participants={n: {"instance": p.instance, "compute_s": p.compute_s, "records_asked_again": p.asks,
                                     "blocks_twice": p.duplicates, "bye": stats.get(n)}
                                 for n, p in proxies.items()})
    if not finish(out, summary) and code == 0:
        code = 1
    if code == 0:
        log.info("run %s complete: %d macro steps in %.2f s", args.run, result.macro_steps, wall)
        if summary["chip_search_misses"]:
            log.warning("%d chip-search misses in the workpiece's geometry (summary.json chip_search_misses)",
                        summary["chip_search_misses"])
    else:
        print(f"error: {reason}", file=sys.stderr)
    return code


def observer_gap(feed: Feed, code: int | None, out: Path) -> dict[str, str] | None:
    """What is missing from an observer's output (a recording cut short), or None; the file is
    named relative to the run directory ``out`` if it is in it."""
    if feed.output is None or (code == 0 and not feed.broken):  # a live view writes no output of the run
        return None
    how = f"exited with {code}" if code is not None and code >= 0 else \
        f"was killed by {signal.Signals(-code).name}" if code is not None else "did not finish"
    what = Path(feed.output).name if Path(feed.output).resolve().parent == out.resolve() else feed.output
    return {"file": what, "why": f"the {feed.name} {how} after {feed.sent} messages were sent to it: {what} is "
                                 f"missing or cut" + (" (cosim recover can rewrite what it holds)" if
                                                      what.endswith(".mcap") else "")}
