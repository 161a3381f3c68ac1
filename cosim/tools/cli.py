"""The ``cosim`` command line. User mistakes end with one line on stderr and exit code 2.

A tool (``cosim.tools``): it may import the framework and the node packages, lazily, inside the
command that needs them, so a command pays only for its own imports. ``cosim.cli`` re-exports
its ``main`` under the name scripts and the console script use.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cosim import __version__
from cosim.extras import MissingExtraError, require
from cosim.progress import Progress
from cosim.rundir import SWEEP_FILES, prepare_out, write_json
from cosim.scenario import Scenario, ScenarioError, load
from cosim.usage import DEFAULT_ENDPOINT, STEP_TIMEOUT_RANGE, UserError, add_bus_flags, check_environment, seconds
from cosim.usage import OneLineParser as _Parser

ZENOH_COMMANDS = ("launch", "router", "record", "view", "replay")  # the ones that read COSIM_* (cosim.usage)


class RunFailedError(Exception):
    """A run that cannot go on for a reason found while running (an output that cannot be
    written): printed as one line, exit code 1."""


def _known_participants(sc: Scenario) -> None:
    from master_node.roles import unknown_participants

    if (problem := unknown_participants(sc)) is not None:
        raise UserError(problem)


def _scenario(args: argparse.Namespace) -> Scenario:
    sc = load(args.scenario, args.set)
    _known_participants(sc)
    return sc


def _check_fmu(sc: Scenario) -> None:
    """An FMU the scenario puts in the robot's place that cannot take it: one line, exit 2,
    before any output or process is made."""
    if not sc["robot"]["fmu"]:
        return
    from cosim.fmu import FmuError, check
    from robot_node.participant import RobotParticipant

    try:
        check(sc["robot"]["fmu"], sc, RobotParticipant)
    except FmuError as exc:
        raise UserError(f"robot.fmu: {exc}") from None


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument("scenario", help="scenario TOML file, e.g. scenarios/paper.toml")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario value, e.g. --set robot.mass_kg=500 (repeatable)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_mono(args: argparse.Namespace) -> int:
    sc = _scenario(args)
    from cosim import interrupts
    from cosim.tools import monolithic

    out = Path(args.out)
    run_id = None
    if not args.no_record:
        import uuid

        from cosim.transport import check_run_id

        run_id = check_run_id(args.run, "--run") if args.run else f"mono-{uuid.uuid4().hex[:8]}"
    prepare_out(out, args.force)
    _writable(out)
    interrupts.install()
    _begin(out, sc, "monolithic")
    progress = Progress("mono", sc.n_steps, enabled=not args.quiet)
    recording = None
    incomplete: list[dict[str, str]] = []
    tally = monolithic.MonoTally()
    status, reason, code = "ok", "run complete", 0
    try:
        if run_id is not None:
            from cosim.tools.runlog import FILENAME, MonoRecording
            from master_node.harness import participant_class

            recording = MonoRecording(out / FILENAME, run_id, sc.data, Path(sc.source) if sc.source else None,
                                      sc.micro_step, {r: participant_class(r) for r in ("robot", "workpiece")})
        monolithic.run(sc, out, progress=progress, sink=recording.add if recording else None, tally=tally)
    except BaseException as exc:  # noqa: BLE001 (each way of stopping is reported below, in the summary)
        status, reason, code = _stopped(exc)
    interrupts.finishing()
    progress.close()
    result = tally.result()
    summary = {
        "kind": "monolithic",
        "scenario": sc.name,
        "scenario_file": sc.source,
        "overrides": sc.overrides,
        "version": __version__,
        "micro_step_s": sc.micro_step,
        "duration_s": sc.duration,
        "rows": result.rows,
        "wall_time_s": round(result.wall_s, 4),
        "compute_s": round(result.compute_s, 4),
        "peak_abs": result.peaks,
        "chip_search_misses": result.search_misses,
        "timeseries": "timeseries.npy",
        "status": status,
        "reason": reason,
    }
    if recording is not None:
        from cosim.tools.runlog import FILENAME

        t0 = time.perf_counter()
        try:
            recording.close(summary, status="ok" if status == "ok" else "error", reason=reason)
        except OSError as exc:
            incomplete.append({"file": FILENAME, "why": f"{FILENAME}: cannot write ({exc.strerror}) after "
                                                        f"{recording.log.written} messages: the recording is cut"})
        else:
            print(f"recorded {recording.log.written} messages in {time.perf_counter() - t0 + result.wall_s:.2f} s "
                  f"-> {out}/{FILENAME}")
    if status == "ok" and incomplete:
        status, reason, code = "incomplete", "run complete, but " + "; ".join(i["why"] for i in incomplete), 1
    summary.update(status=status, reason=reason, incomplete=incomplete)
    _warn_misses(result.search_misses)
    return _finish(out, summary, code, f"mono: {sc.n_steps} steps of {sc.micro_step:g} s in {result.wall_s:.2f} s "
                                       f"wall ({result.compute_s:.2f} s stepping) -> {out}/timeseries.npy")


def _begin(out: Path, sc: Scenario, kind: str) -> None:
    """The run directory's scenario files and ``running`` summary, or exit 1 with one line."""
    from cosim.rundir import OutputError, begin

    try:
        begin(out, sc, kind)
    except OutputError as exc:
        raise RunFailedError(str(exc)) from None


def _stopped(exc: BaseException) -> tuple[str, str, int]:
    """(status, reason, exit code) of an in-process run that ``exc`` ended early."""
    from cosim import interrupts
    from cosim.algorithms import CouplingError
    from cosim.rundir import storage_reason

    interrupts.finishing()
    if isinstance(exc, interrupts.Interrupted):
        return "interrupted", exc.reason, exc.code
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted", "interrupted", 130
    if isinstance(exc, CouplingError):
        return "aborted", str(exc), 1
    if isinstance(exc, OSError):
        return "aborted", storage_reason(exc), 1
    raise exc


def _finish(out: Path, summary: dict[str, Any], code: int, done: str) -> int:
    """Write the summary; the line saying how the run went (stdout if well, stderr if not)."""
    from cosim import timeseries
    from cosim.rundir import finish

    summary["rows"] = timeseries.count(out / timeseries.FILENAME)
    if not finish(out, summary) and code == 0:
        code = 1
    if code == 0:
        print(done)
    else:
        print(f"error: {summary['reason']} ({summary['rows']} rows in {out}/timeseries.npy, status "
              f"{summary['status']} in {out}/summary.json)", file=sys.stderr)
    return code


def cmd_reference(args: argparse.Namespace) -> int:
    sc = _scenario(args)
    if args.levels is not None and args.levels < 3:
        raise UserError(f"--levels = {args.levels}: expected at least 3 (the observed order needs three)")
    if args.ratio is not None and args.ratio < 2:
        raise UserError(f"--ratio = {args.ratio}: expected an integer of at least 2")
    from cosim.tools import reference

    out = Path(args.out)
    levels = args.levels or reference.LEVELS
    ratio = args.ratio or reference.RATIO
    for i in range(levels):  # the one-line error for a level the scenario's bounds refuse, before anything runs
        reference.level_scenario(sc, sc.micro_step / ratio**i, ratio**i)
    prepare_out(out, args.force)
    progress = Progress("reference", levels, enabled=not args.quiet)
    summary = reference.converged(sc, out, levels, ratio, args.jobs, progress=progress)
    progress.close()
    print(reference.table(summary))
    print(f"reference: {levels} levels (ratio {summary['ratio']}) in {summary['wall_time_s']:.1f} s wall "
          f"({summary['compute_s']:.1f} s stepping) -> {out}/timeseries.npy, {out}/summary.json")
    _warn_misses(summary["chip_search_misses"])
    return 0


def _warn_misses(misses: int | None) -> None:
    if misses:
        print(f"warning: {misses} chip-search misses (a pass of a tooth not found where the geometry allows: "
              "the chip thickness there is wrong; see summary.json chip_search_misses)", file=sys.stderr)


def cmd_forces(args: argparse.Namespace) -> int:
    sc = _scenario(args)
    if not args.revolutions > 0:
        raise UserError(f"--revolutions = {args.revolutions}: expected a positive number")
    require("pyarrow", "cosim forces --csv")
    from workpiece_node import analytic
    from workpiece_node.forces import COLUMNS, RigidCut

    start = None if args.start_x_mm is None else args.start_x_mm * 1e-3
    cut = RigidCut.from_scenario(sc, start)
    total = int(round(args.revolutions * cut.samples_per_revolution))
    progress = Progress("forces", total, enabled=not args.quiet)
    t0 = time.perf_counter()
    sums = [0.0, 0.0, 0.0]
    peaks = [0.0, 0.0, 0.0]
    path = Path(args.csv)
    path.parent.mkdir(parents=True, exist_ok=True)
    import pyarrow as pa
    import pyarrow.csv as pacsv

    schema = pa.schema([(name, pa.float64()) for name in COLUMNS])
    path.write_text(",".join(COLUMNS) + "\n", encoding="utf-8")
    options = pacsv.WriteOptions(include_header=False, quoting_style="none")
    with open(path, "ab") as fh, pacsv.CSVWriter(fh, schema, write_options=options) as writer, \
            ThreadPoolExecutor(1) as pool:
        # The kernel releases the GIL: the next block is computed while the last one is written.
        pending = None
        done = 0
        while done < total:
            block = cut.advance(min(65536, total - done))
            block[:, 0] = np.round(block[:, 0], 12)  # times as written by hand: 1e-05, not 1.0000000000000001e-05
            table = pa.Table.from_arrays([pa.array(block[:, i]) for i in range(len(COLUMNS))], schema=schema)
            if pending is not None:
                pending.result()
            pending = pool.submit(writer.write_table, table)
            for i in range(3):
                sums[i] += float(block[:, 1 + i].sum())
                peaks[i] = max(peaks[i], float(abs(block[:, 1 + i]).max()))
            done += len(block)
            progress(done, total)
        if pending is not None:
            pending.result()
    progress.close()
    wall = time.perf_counter() - t0
    mean = [s / total for s in sums]
    closed = analytic.scenario_average_forces(sc)
    print(f"forces: {args.revolutions:g} revolutions, {total} samples in {wall:.2f} s -> {path}")
    print("         mean Fx, Fy, Fz [N]   " + ", ".join(f"{v:8.3f}" for v in mean))
    print("  Altintas closed form [N]   " + ", ".join(f"{v:8.3f}" for v in closed) +
          "   (h = c sin phi; whole revolutions, steady cut)")
    print("         peak |F| [N]        " + ", ".join(f"{v:8.3f}" for v in peaks))
    _warn_misses(int(cut.misses[0]))
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    extra = [f"cosim.{key}={value}" for key, value in (("scheme", args.scheme), ("macro_step_s", args.h),
                                                       ("extrapolation", args.extrapolation),
                                                       ("acceleration", args.acceleration)) if value is not None]
    sc = load(args.scenario, args.set + extra)
    _known_participants(sc)
    _check_fmu(sc)
    from cosim import interrupts
    from master_node import harness

    out = Path(args.out)
    prepare_out(out, args.force)
    _writable(out)
    interrupts.install()
    _begin(out, sc, "cosim-inprocess")
    progress = Progress("run", sc.n_macro, enabled=not args.quiet)
    tally = harness.Tally()
    status, reason, code = "ok", "run complete", 0
    try:
        harness.run(sc, out, progress=progress, tally=tally)
    except BaseException as exc:  # noqa: BLE001 (each way of stopping is reported below, in the summary)
        status, reason, code = _stopped(exc)
    progress.close()
    result = tally.result()
    c = sc["cosim"]
    summary = harness.summary(sc, result, "cosim-inprocess")
    summary.update(status=status, reason=reason)
    code = _finish(out, summary, code, f"run: {result.macro_steps} macro steps of {sc.macro_step:g} s ({c['scheme']}) "
                                       f"in {result.wall_s:.2f} s wall, {result.mean_iterations:.2f} iterations per step "
                                       f"-> {out}/timeseries.npy")
    if result.not_converged:
        print(f"warning: {result.not_converged} macro steps did not converge within "
              f"cosim.max_iterations = {c['max_iterations']}", file=sys.stderr)
    _warn_misses(summary["chip_search_misses"])
    return code


def cmd_compare(args: argparse.Namespace) -> int:
    from cosim.tools import metrics

    try:
        result = metrics.split(args.run, args.reference, args.converged) if args.converged else \
            metrics.compare(args.run, args.reference)
    except metrics.CompareError as exc:
        raise UserError(str(exc)) from None
    print(metrics.markdown(result))
    run = Path(args.run)
    # beside a recording (RUN.compare.json), inside a run directory (RUN/compare.json)
    default = run.with_name(f"{run.stem}.compare.json") if run.is_file() else run / "compare.json"
    path = Path(args.json) if args.json else default
    try:
        write_json(path, result)
    except OSError as exc:
        raise UserError(f"--json {path}: cannot write ({exc.strerror})") from None
    print(f"-> {path}", file=sys.stderr)
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    require("matplotlib", "cosim report")
    from cosim.tools import report

    try:
        result = report.write_report(args.dir, args.out, args.timing_run, args.timing_mono, converged=args.converged)
    except report.ReportError as exc:
        raise UserError(str(exc)) from None
    print(f"report: {len(result.figures)} figures -> {result.path}")
    if result.problems:
        more = f" ({len(result.problems) - 1} more problems listed in {result.path})" if len(result.problems) > 1 else ""
        raise UserError(result.problems[0] + more)
    return 0


def cmd_router(args: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    from cosim import auth
    from cosim.transport import ConfigError, endpoints, open_session, process_config

    listen = endpoints(args.listen, "COSIM_LISTEN") or [DEFAULT_ENDPOINT]
    try:
        conf = process_config("router", args.listen, args.connect, hub=True)
        key = auth.load()  # with it, the router links only with the run's own processes
    except (ConfigError, auth.RunKeyError) as exc:
        raise UserError(f"router: {exc}") from None
    conf.insert_json5("adminspace/enabled", "true")  # read-only: the master asks it whether it is alive
    try:
        session = open_session(conf, key)
    except zenoh.ZError as exc:
        raise UserError(f"router: cannot listen on {', '.join(listen)}: {exc}") from None
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    print(f"router listening on {', '.join(listen)} (Ctrl-C to stop)", flush=True)
    while not done.wait(0.5):
        pass
    session.close()
    return 0


def cmd_key(args: argparse.Namespace) -> int:
    from cosim import auth

    path = Path(args.file)
    try:
        auth.write(path, auth.new_key())
    except FileExistsError:
        raise UserError(f"key file {args.file}: exists already (a run's processes must share one key: "
                        f"reuse it, or remove it first)") from None
    except OSError as exc:
        raise UserError(f"key file {args.file}: cannot create it ({exc.strerror})") from None
    print(f"key {auth.fingerprint(auth.parse(path.read_bytes(), args.file))} -> {args.file} (mode 600); give it to "
          f"every process of the run as COSIM_KEY_FILE")
    return 0


def cmd_launch(args: argparse.Namespace) -> int:
    import os
    import signal
    import subprocess
    import uuid

    from cosim import auth, interrupts
    from cosim.tools import forked
    from cosim.transport import check_run_id, free_port
    from master_node.roles import node_module

    sc = _scenario(args)  # fail early, with the one-line error, before any process starts
    _check_fmu(sc)
    # the run's key: the user's (COSIM_KEY_FILE, to let other processes join), else a new one
    # per run, handed to each child through a pipe of its own (never argv, env or a file)
    insecure = os.environ.get("COSIM_INSECURE", "").strip().lower() in ("1", "true", "yes")
    user_key = bool(os.environ.get("COSIM_KEY_FILE", "").strip())
    key = auth.load() if user_key else None if insecure else auth.new_key()
    run = check_run_id(args.run) if args.run else f"run-{uuid.uuid4().hex[:8]}"
    transport = _launch_transport(sc, run)
    # with a certificate (COSIM_TLS_CERT/KEY, COSIM_TLS_CA) every link is TLS, as across hosts
    proto = "tls" if os.environ.get("COSIM_TLS_CERT", "").strip() else "tcp"
    endpoint = f"{proto}/127.0.0.1:{free_port()}"
    # the children's code loaded once, here, and each child forked from it (cosim.tools.forked);
    # before --out is made, so that a Ctrl-C meanwhile leaves nothing behind
    fork = forked.wanted() and forked.preload(sc.participants)
    out = Path(args.out)
    prepare_out(out, args.force)
    _writable(out)
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    sets = [item for kv in args.set for item in ("--set", kv)]
    master_cmd = [sys.executable, "-m", "master_node", str(args.scenario), "--out", str(out), "--run", run,
                  "--listen", endpoint, *sets] + (["--quiet"] if args.quiet else []) + \
        ([] if args.step_timeout is None else ["--step-timeout", repr(args.step_timeout)]) + \
        ([] if args.no_record else ["--record", str(out / "run.mcap")]) + \
        (["--rerun", *args.rerun] if args.rerun else []) + (["--reference", args.reference] if args.reference else [])
    procs: dict[str, subprocess.Popen[bytes] | forked.Forked] = {}
    # the data plane: each participant listens on a port of its own and connects to the master
    # and to every participant before it, so that no link depends on Zenoh's gossip; which lets
    # the three use the low-latency transport (cosim.transport.config)
    env = {k: v for k, v in os.environ.items() if k not in ("COSIM_KEY_FILE", "COSIM_KEY_FD")}
    env.update(PYTHONUNBUFFERED="1")
    env["COSIM_LOWLATENCY"] = transport
    env["COSIM_WIRED"] = "1"  # so no session waits for Zenoh's scouting (cosim.transport.config)
    env.setdefault("COSIM_ZENOH_AUTH", "1")  # the door too: launch wires its processes explicitly
    if key is not None and not user_key and env["COSIM_ZENOH_AUTH"].strip().lower() in ("1", "true", "yes"):
        # a key only these children hold, a door that admits no one else, loopback links: a seal on
        # every message would guard against no one and cost ~7 us a hop (cosim.transport.sealing)
        env.setdefault("COSIM_SEAL", "0")
    # the children get SIGTERM when this process dies, kill -9 included: the master then writes
    # its outputs and summary as for any interrupt, and nothing runs on unsupervised
    tied = interrupts.parent_death_signal(signal.SIGTERM)
    interrupts.install()

    def spawn(cmd: list[str], log: Path | None = None, **kw: Any) -> subprocess.Popen[bytes] | forked.Forked:
        if fork:
            return forked.spawn(cmd, cmd[2], env, None if key is None else key.hex(), tied, log)
        if log is not None:
            with open(log, "wb") as log_file:
                return spawn(cmd, stdout=log_file, stderr=subprocess.STDOUT)
        if key is None:
            return subprocess.Popen(cmd, env=env, preexec_fn=tied, **kw)  # noqa: PLW1509 (no threads here)
        read, write = os.pipe()
        try:
            proc = subprocess.Popen(cmd, env=dict(env, COSIM_KEY_FD=str(read)), pass_fds=(read,),  # noqa: PLW1509
                                    preexec_fn=tied, **kw)
        finally:
            os.close(read)
        with os.fdopen(write, "w") as pipe:
            pipe.write(key.hex())
        return proc

    print(f"launch: run {run} of {sc.name} on {endpoint} -> {out}", flush=True)
    code: int | None = None
    starting, not_started = "master", False
    try:
        procs["master"] = spawn(master_cmd)
        wired = [endpoint]
        for role in sc.participants:
            starting = role
            own = f"{proto}/127.0.0.1:{free_port()}"
            procs[role] = spawn([sys.executable, "-m", node_module(role), "--run", run, "--listen", own,
                                 *(x for ep in wired for x in ("--connect", ep))], log=logs / f"{role}.log")
            wired.append(own)
        code = procs["master"].wait()
    except OSError as exc:  # fork or exec refused (no memory, too many processes): the ones started stop
        interrupts.finishing()
        print(f"launch: cannot start the {starting} process ({exc.strerror or exc}); stopping the run",
              file=sys.stderr)
        for proc in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        not_started = True
    except interrupts.Interrupted as exc:
        interrupts.finishing()
        print(f"launch: {exc.reason}, stopping the run (the master writes what was computed)", file=sys.stderr)
        master = procs.get("master")
        if master is not None and master.poll() is None:
            master.send_signal(exc.signum)  # a terminal's Ctrl-C reached it already: a second one is only logged
        code = exc.code
    finally:
        interrupts.finishing()
        # the master first, with time to finish its outputs; the participants leave on its stop
        for name, proc in procs.items():
            try:
                proc.wait(timeout=120.0 if name == "master" else 10.0)
            except subprocess.TimeoutExpired:
                print(f"launch: {name} did not stop, killing it", file=sys.stderr)
                proc.kill()
                proc.wait(timeout=5)
    if not_started:
        return 1
    if "master" in procs and procs["master"].returncode is not None:
        code = procs["master"].returncode
    if code is not None and code < 0:
        print(f"launch: the master was killed by {signal.Signals(-code).name}; `cosim recover {out}` says what "
              f"it left", file=sys.stderr)
        code = 128 - code
    for role in sc.participants:
        rc = procs[role].returncode if role in procs else None
        if rc not in (0, None) and code == 0:
            code = 1
    return code if code is not None else 1


def _launch_transport(sc: Scenario, run: str) -> str:
    """COSIM_LOWLATENCY for launch's children: Zenoh's low-latency transport, unless the master's
    init (the scenario) would be more than it carries (cosim.transport.LOWLATENCY_MAX_BYTES); the
    user's own setting is kept, or refused in one line when it cannot carry the init."""
    import os

    from cosim import codec
    from cosim.transport import LOWLATENCY_MAX_BYTES, lowlatency
    from schemas.messages import Init

    chosen = os.environ.get("COSIM_LOWLATENCY", "").strip()
    # the init as the master sends it, with room for the longest name and inputs at t = 0 beside it
    size = len(codec.encode(Init(run=run, name="x" * 64, instance="x" * 32, scenario=sc.data, u0=None))) + 4096
    if size <= LOWLATENCY_MAX_BYTES:
        return chosen or "1"
    if chosen and lowlatency():
        raise UserError(f"COSIM_LOWLATENCY = {chosen!r}: the scenario makes an init of about {size} bytes, more than "
                        f"the {LOWLATENCY_MAX_BYTES} Zenoh's low-latency transport carries: unset it, or set 0")
    if not chosen:
        print(f"launch: the scenario makes an init of about {size} bytes, more than the {LOWLATENCY_MAX_BYTES} Zenoh's "
              f"low-latency transport carries: the run uses its batching transport (COSIM_LOWLATENCY=0)", flush=True)
    return chosen or "0"


def _writable(out: Path) -> None:
    """An output directory that can be written, or the one-line error (exit 2)."""
    from cosim.rundir import OutputError, check_writable

    try:
        check_writable(out, "--out")
    except OutputError as exc:
        raise UserError(str(exc)) from None


def cmd_record(args: argparse.Namespace) -> int:
    import signal
    import threading

    from cosim.tools import recording
    from cosim.transport import check_run_id, process_config

    run = check_run_id(args.run)
    scenario_file = Path(args.scenario) if args.scenario else None
    if args.stdin:  # fed by the master that started this process (cosim.observer)
        import json

        from cosim.observer import lower_priority

        lower_priority(args.nice)
        for sig in (signal.SIGINT, signal.SIGTERM):  # they reach the whole group: finish on EOF, after the master
            signal.signal(sig, signal.SIG_IGN)
        data = json.loads(Path(args.scenario_json).read_text()) if args.scenario_json else None
        log = None
        try:
            log = recording.open_log(Path(args.out), run, scenario_file, data)
            recording.record_stream(sys.stdin.buffer, log)
        except OSError as exc:  # a full disk: the chunks written so far stay readable (cosim recover)
            got = f" after {log.written} messages" if log is not None else ""
            print(f"error: record: {exc.filename or args.out}: cannot write ({exc.strerror}){got}; the recording is "
                  f"cut", file=sys.stderr, flush=True)
            return 1
        print(f"recorded {log.written} messages on {len(log.counts)} channels -> {args.out}", flush=True)
        return 0
    from cosim.rundir import OutputError, check_writable_file

    try:
        check_writable_file(Path(args.out), "--out")
    except OutputError as exc:
        raise UserError(str(exc)) from None
    stop = threading.Event()
    ready = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    def announce_ready() -> None:
        if ready.wait(30):
            print(f"recording run {run} to {args.out}", flush=True)

    threading.Thread(target=announce_ready, daemon=True).start()
    try:
        log = recording.record(run, Path(args.out), process_config("peer", args.listen, args.connect), scenario_file,
                               ready=ready, stop=stop)
    except OSError as exc:  # a full disk: the chunks written so far stay readable (cosim recover)
        raise RunFailedError(f"record: {exc.filename or args.out}: cannot write ({exc.strerror}); the recording is "
                             f"cut") from None
    refused = sum(log.refused.values())
    print(f"recorded {log.written} messages on {len(log.counts)} channels -> {args.out}"
          + (f"; refused {refused} (not sealed by the run's key, or copies; in the log once per kind, sender and "
             f"cause)" if refused else ""), flush=True)
    if log.incomplete:  # started late, or its links lost messages: the file says so too (metadata "recording")
        print(f"error: record: {args.out} is incomplete: {'; '.join(log.incomplete)}", file=sys.stderr, flush=True)
        return 1
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from cosim.tools import sweep

    _scenario(args)  # the one-line error for a bad scenario, before anything runs
    try:
        hs = [float(v) for v in args.h.split(",") if v.strip()] if args.h else list(sweep.DEFAULT_HS)
    except ValueError:
        raise UserError(f"--h = {args.h!r}: expected comma-separated macro steps in s, e.g. 1e-5,1e-4") from None
    schemes = [v.strip() for v in args.scheme.split(",") if v.strip()]
    for scheme in schemes:  # same validation as the file, for each combination
        for h in hs:
            load(args.scenario, args.set + [f"cosim.scheme={scheme}", f"cosim.macro_step_s={h!r}"])
    if args.converged and not (Path(args.converged) / "summary.json").is_file():
        raise UserError(f"--converged {args.converged}: no summary.json there (expected a cosim reference directory)")
    prepare_out(Path(args.out), args.force, holds=SWEEP_FILES)
    converged: Path | bool = Path(args.converged) if args.converged else not args.no_converged
    try:
        result = sweep.sweep(args.scenario, hs, schemes, Path(args.out), args.set, args.jobs, converged=converged)
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print("| scheme | h [s] | status | mean total error, coupling [m] | RMSE q7, coupling [m] | "
          "mean total abs error, total [m] |")
    print("|---|---|---|---|---|---|")
    for e in result["runs"]:
        m = e.get("metrics")
        total = m["split"]["total"]["mean_total_abs_error_m"] if m and "split" in m else None
        cells = (f"{m['mean_total_error_m']:.3e} | {m['rmse_m']['q7_m']:.3e} | "
                 f"{'-' if total is None else f'{total:.3e}'}" if m else f"{e.get('reason', '')} | - | -")
        print(f"| {e['scheme']} | {e['h']:g} | {e['status']} | {cells} |")
    return 0


def _recording(path: str) -> tuple[Path, str]:
    """A cosim MCAP recording and its run id, or the one-line error saying what it is instead."""
    from cosim.tools import recording

    try:
        return Path(path), recording.check_recording(path)
    except recording.RecordingError as exc:
        raise UserError(str(exc)) from None


def cmd_recover(args: argparse.Namespace) -> int:
    from cosim.tools import recording

    if Path(args.mcap).is_dir():
        return _recover_run_dir(Path(args.mcap))
    src, _run = _recording(args.mcap)
    dst = Path(args.out) if args.out else src.with_name(src.stem + ".recovered.mcap")
    if dst.exists() and dst.samefile(src):
        raise UserError(f"recover: --out {dst} is the damaged file itself; expected another path (it is read "
                        "while the recovered file is written)")
    try:
        r = recording.recover(src, dst)
    except OSError as exc:
        raise UserError(f"recover: cannot write {dst} ({exc.strerror})") from None
    dropped = f"{sum(r.lost.values())}" + (" and what followed the cut (no summary to count it)" if r.uncounted else "")
    print(f"recovered {r.count} messages from {src} -> {dst} in {r.seconds:.2f} s: dropped {dropped}; kept "
          f"{r.metadata} metadata, {r.attachments} attachments, {r.schemas} schemas"
          + (" (the scenario metadata rebuilt from the init message)" if r.rebuilt_scenario else ""))
    for topic in sorted(set(r.saved) | set(r.lost)):
        print(f"  {topic}: saved {r.saved[topic]}, dropped {r.lost[topic]}")
    if r.damage is not None:
        print(f"warning: {r.damage}", file=sys.stderr)
    return 0


def _recover_run_dir(run_dir: Path) -> int:
    from cosim.tools import salvage

    try:
        for line in salvage.salvage(run_dir):
            print(f"recover: {line}")
    except salvage.SalvageError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise RunFailedError(f"recover: {exc.filename or run_dir}: cannot write ({exc.strerror})") from None
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from cosim.tools import recording

    require("pyarrow", "cosim export")
    src, _run = _recording(args.mcap)
    if not args.csv and not args.parquet:
        raise UserError("export: say where to: --csv DIR and/or --parquet DIR")
    progress = Progress("export", 1, enabled=not args.quiet)
    try:
        files = recording.export(src, args.csv, args.parquet, progress=progress)
    except recording.RecordingError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"export: cannot write {exc.filename or ''} ({exc.strerror})") from None
    finally:
        progress.close()
    print(f"exported {len(files)} files from {src} -> {', '.join(d for d in (args.csv, args.parquet) if d)}")
    return 0


def _open_view(args: argparse.Namespace, run: str) -> Any:
    """The Rerun view (and its sink) of replay and view; bad sinks and references exit 2 with one line."""
    from cosim.tools import liveview
    from cosim.tools.runlog import load_series

    try:
        reference = load_series(args.reference) if args.reference else None
        rec = liveview.open_stream(args.rerun, run, reference is not None)
    except (ValueError, RuntimeError) as exc:
        raise UserError(str(exc)) from None
    return liveview.RerunView(rec, reference)


def cmd_replay(args: argparse.Namespace) -> int:
    from cosim.tools import recording

    if args.rerun:
        require("rerun", "--rerun")
    src, run = _recording(args.mcap)
    if args.redrive:
        return _redrive(src, args)
    if args.bus:
        return _republish(src, run, args)
    if not args.rerun:
        raise UserError("replay: say where to: --rerun spawn | connect [URL] | save FILE.rrd | serve, --bus, "
                        "or --redrive NAME")
    view = _open_view(args, run)
    n = 0
    for _schema, channel, message in recording.paced(src, args.speed):
        view.feed(channel.topic, message.data)
        n += 1
    view.finish()
    print(f"replay: {n} messages, {view.steps} macro steps -> rerun {' '.join(args.rerun)}")
    return 0


def _redrive(src: Path, args: argparse.Namespace) -> int:
    from cosim.tools import recording

    try:
        result = recording.redrive(src, args.redrive, args.set)
    except recording.RecordingError as exc:
        raise UserError(str(exc)) from None
    out = Path(args.json) if args.json else src.with_name(f"{src.stem}.redrive-{args.redrive}.json")
    write_json(out, result)
    verdict = "bit for bit" if result["identical"] == result["compared"] else \
        f"{result['compared'] - result['identical']} differ, max |difference| {result['max_abs_diff']:.3e}"
    print(f"redrive {args.redrive}: {result['compared']} recorded step records compared, {result['identical']} identical "
          f"({verdict}) -> {out}")
    return 0


def _republish(src: Path, run: str, args: argparse.Namespace) -> int:
    import uuid

    from cosim import auth, codec
    from cosim.tools import recording
    from cosim.transport import Bus, check_run_id, process_config

    new_run = check_run_id(args.new_run, "--new-run") if args.new_run else f"replay-{uuid.uuid4().hex[:8]}"
    bus = Bus(new_run, process_config("peer", args.listen, args.connect), auth.load())
    n = 0
    try:
        time.sleep(0.5)  # let the session meet its peers before publishing
        for _schema, channel, message in recording.paced(src, args.speed):
            kind = recording.message_kind(channel.topic)
            if kind is None:
                continue
            msg = codec.decode(kind, message.data)
            msg.run = new_run
            participant = channel.topic.split("/")[2]
            bus.put(bus.key(participant, kind), codec.encode(msg))
            n += 1
        time.sleep(0.5)
    finally:
        bus.close()
    print(f"replay: {n} messages of run {run} republished as run {new_run}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    import signal

    from cosim.observer import lower_priority, read_frames
    from cosim.transport import check_run_id

    require("rerun", "cosim view")
    run = check_run_id(args.run)
    lower_priority(args.nice)  # an observer: under load the run's own processes get the cores first
    view = _open_view(args, run)
    if args.stdin:  # fed by the master that started this process (cosim.observer)
        for sig in (signal.SIGINT, signal.SIGTERM):  # they reach the whole group: finish on EOF, after the master
            signal.signal(sig, signal.SIG_IGN)
        for key, payload, _log_ns, _pub_ns in read_frames(sys.stdin.buffer):
            view.feed(key, payload)
    else:
        _view_from_bus(args, run, view)
    view.finish()
    return 0


def _view_from_bus(args: argparse.Namespace, run: str, view: Any) -> None:
    """Feed ``view`` as a subscriber on the bus until the run is over for it."""
    import signal
    import threading

    from cosim import auth
    from cosim.transport import Bus, process_config

    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    bus = Bus(run, process_config("peer", args.listen, args.connect), auth.load())
    lock = threading.Lock()

    def on_sample(key: str, payload: bytes) -> None:
        with lock:
            view.feed(key, payload)
        if view.closed:
            done.set()

    # what the view draws from: not the participants' outputs to each other, most of the traffic
    for kind in ("announce", "init", "results", "stop", "bye"):
        bus.subscribe(bus.key("*", kind), on_sample)
    # the run is over for the view when its master leaves, whether or not a stop came first
    bus.watch_liveliness(bus.key("master", "alive/*"), lambda key, alive: None if alive else done.set(), history=False)
    print(f"viewing run {run}", flush=True)
    while not done.wait(0.25):
        with lock:
            if view.stopped_at is not None and time.monotonic() - view.stopped_at > 3.0:
                break  # a participant that never says bye does not keep the view open
    bus.close()
    with lock:
        view.close()


PROCESS_COMMANDS = {"master": "master_node.process", "robot": "robot_node", "workpiece": "workpiece_node",
                    "fixture": "fixture_node"}


FMU_COMMAND = "fmu"  # cosim fmu FILE.fmu [--role R] + a participant process's options


def _serve_fmu(argv: list[str]) -> int:
    """``cosim fmu FILE.fmu --run R``: an FMU served as a participant process in a role."""
    from cosim.fmu import FmuError, FmuParticipant, describe, match
    from cosim.node import main as node_main
    from master_node.harness import PARTICIPANTS, participant_class

    roles: dict[str, Any] = {r: participant_class(r) for r in PARTICIPANTS}
    ap = _Parser(prog="cosim fmu", add_help=False, description="An FMI 2.0 or 3.0 co-simulation FMU as a participant "
                 "process (docs/fmu.md); the other options are a participant process's (--run, --connect, ...)")
    ap.add_argument("file", help="the FMU")
    ap.add_argument("--role", default="robot", choices=tuple(roles), help="the participant whose place it takes "
                    "(default robot)")
    if argv in (["--help"], ["-h"]):
        ap.print_help()
        return 0
    try:
        args, rest = ap.parse_known_args(argv)
        role = roles[args.role]
        match(describe(args.file), role)  # the ports now; the scheme once the master's scenario arrives
    except (UserError, FmuError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return node_main(rest, args.role, role, lambda sc: FmuParticipant(args.file, sc, role))


def _process_command(name: str, argv: Sequence[str]) -> int:
    from cosim import interrupts

    # SIGTERM too ends the process cleanly, and no interrupt gives a traceback (as python -m ...)
    return interrupts.guard(lambda: _run_process(name, list(argv)), name)


def _run_process(name: str, argv: list[str]) -> int:
    if name == FMU_COMMAND:
        return _serve_fmu(argv)
    if name == "master":
        from master_node.process import main as master_main

        return master_main(argv)
    from cosim.fmu import factory
    from cosim.node import main as node_main
    from master_node.harness import participant_class

    cls = participant_class(name)
    # the scenario's section may name an FMU in the native model's place (cosim.fmu)
    return node_main(argv, name, cls, factory(cls))


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="cosim", description="Co-simulation of robotic milling (robot + workpiece over Zenoh).")
    p.add_argument("--version", action="version", version=f"cosim {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    m = sub.add_parser("mono", help="monolithic reference run")
    _add_scenario(m)
    m.add_argument("--out", required=True, help="output directory (timeseries.npy, summary.json)")
    add_bus_flags(m, run="run id in the recording (default: mono-<random>)", endpoints=False)
    m.add_argument("--no-record", action="store_true", help="do not record the time series to OUT/run.mcap")
    m.add_argument("--force", action="store_true", help="replace OUT if it holds a run (removed first, whole)")
    m.set_defaults(func=cmd_mono)

    rf = sub.add_parser("reference", help="converged reference: mono at refined micro steps, Richardson-extrapolated, "
                                          "with the observed order and the error of every level")
    _add_scenario(rf)
    rf.add_argument("--out", required=True, help="output directory (timeseries.npy: the reference for cosim compare, "
                                                 "summary.json, levels/)")
    rf.add_argument("--levels", type=int, help="micro steps dt, dt/r, ...; the last three are extrapolated (default 4)")
    rf.add_argument("--ratio", type=int, help="refinement ratio r (default 2)")
    rf.add_argument("--jobs", type=int, help="levels run side by side (default: the number of cores)")
    rf.add_argument("--force", action="store_true", help="replace OUT if it holds a run already (removed first, whole)")
    rf.set_defaults(func=cmd_reference)

    f = sub.add_parser("forces", help="cutting forces of a rigid tool at the nominal feed")
    _add_scenario(f)
    f.add_argument("--revolutions", type=float, default=10.0, help="spindle revolutions to simulate")
    f.add_argument("--csv", required=True, help="output CSV (t_s, Fx_N, Fy_N, Fz_N, spindle_angle_rad, torque_N_m)")
    f.add_argument("--start-x-mm", type=float, default=None,
                   help="tool centre x at t = 0 (default: mid-block, steady cut; negative: before the entry face)")
    f.set_defaults(func=cmd_forces)

    r = sub.add_parser("run", help="in-process co-simulation (robot and workpiece participants, one master)")
    _add_scenario(r)
    r.add_argument("--out", required=True, help="output directory (timeseries.npy, iterations.npy, summary.json)")
    r.add_argument("--scheme", help="jacobi, gauss-seidel, iterative or parallel-iterative (cosim.scheme)")
    r.add_argument("--h", help="macro step in s, a whole multiple of the micro step (cosim.macro_step_s)")
    r.add_argument("--extrapolation", help="0, 1 or 2 (cosim.extrapolation)")
    r.add_argument("--acceleration", help="none, constant, aitken or iqn-ils (cosim.acceleration)")
    r.add_argument("--force", action="store_true", help="replace OUT if it holds a run (removed first, whole)")
    r.set_defaults(func=cmd_run)

    c = sub.add_parser("compare", help="accuracy of a run against a reference (eqs. 1-3, energy residual)")
    c.add_argument("run", help="run directory (the co-simulation)")
    c.add_argument("reference", help="reference run directory (usually cosim mono)")
    c.add_argument("--converged", help="a cosim reference directory: adds the error split (coupling against "
                                       "REFERENCE, discretisation of REFERENCE, total against CONVERGED)")
    c.add_argument("--json", help="where to write the JSON (default RUN/compare.json)")
    c.set_defaults(func=cmd_compare)

    la = sub.add_parser("launch", help="the three processes (master, robot, workpiece) on this machine, over Zenoh")
    _add_scenario(la)
    la.add_argument("--out", required=True, help="output directory (as cosim run, plus logs/)")
    add_bus_flags(la, run="run id (default: a new one)", endpoints=False)
    la.add_argument("--no-record", action="store_true", help="do not record the run to OUT/run.mcap")
    la.add_argument("--rerun", nargs="+", metavar="SINK", help="live Rerun view: spawn | connect [URL] | save FILE.rrd "
                                                              "| serve")
    la.add_argument("--reference", help="with --rerun: a cosim mono run directory for the eq. 1 error plots")
    la.add_argument("--force", action="store_true", help="replace OUT if it holds a run (removed first, whole)")
    la.add_argument("--step-timeout", type=seconds("--step-timeout", *STEP_TIMEOUT_RANGE),
                    help="seconds without progress after which a participant counts as hung (default: the master's)")
    la.set_defaults(func=cmd_launch)

    ky = sub.add_parser("key", help="make a run key file (COSIM_KEY_FILE) for processes started by hand or in containers")
    ky.add_argument("file", help="where to write it (created with mode 600; refused if it exists)")
    ky.set_defaults(func=cmd_key)

    ro = sub.add_parser("router", help="a Zenoh router, for nodes on several machines")
    add_bus_flags(ro, run=None, connect="other routers to connect to", listen_default=DEFAULT_ENDPOINT)
    ro.set_defaults(func=cmd_router)
    rec = sub.add_parser("record", help="record every message of a run to MCAP (an observer on the bus)")
    add_bus_flags(rec, run="required", connect_default=DEFAULT_ENDPOINT)
    rec.add_argument("--out", required=True, help="MCAP file")
    rec.add_argument("--scenario", help="scenario file to attach")
    rec.add_argument("--stdin", action="store_true", help="read the messages from a master's tap on stdin "
                                                          "(how cosim master --record runs it)")
    rec.add_argument("--scenario-json", help="with --stdin: the validated scenario, for the metadata")
    rec.add_argument("--nice", type=int, default=0, help="niceness added to this process")
    rec.set_defaults(func=cmd_record)

    rv = sub.add_parser("recover", help="rewrite a truncated MCAP file (a killed run) as a valid, indexed one; or "
                                        "make a killed run's directory readable and say so in its summary.json")
    rv.add_argument("mcap", help="FILE.mcap, or a RUN_DIR")
    rv.add_argument("--out", help="output file (default NAME.recovered.mcap)")
    rv.set_defaults(func=cmd_recover)
    ex = sub.add_parser("export", help="one CSV/Parquet table per channel of an MCAP recording")
    ex.add_argument("mcap")
    ex.add_argument("--csv", help="output directory for CSV tables")
    ex.add_argument("--parquet", help="output directory for Parquet tables")
    ex.add_argument("--quiet", action="store_true", help="no progress bar")
    ex.set_defaults(func=cmd_export)
    sw = sub.add_parser("sweep", help="one co-simulation per macro step (and scheme), each against one mono run")
    _add_scenario(sw)
    sw.add_argument("--h", help="comma-separated macro steps in s (default 1e-5,2e-5,5e-5,1e-4,2e-4,5e-4,1e-3,2e-3,"
                                "5e-3,1e-2)")
    sw.add_argument("--scheme", default="iterative", help="comma-separated schemes (default iterative)")
    sw.add_argument("--out", required=True, help="output directory (one run directory per case, sweep.json)")
    sw.add_argument("--jobs", type=int, help="parallel runs (default: the number of cores)")
    sw.add_argument("--force", action="store_true", help="replace OUT if it holds a sweep already (removed first, whole)")
    sw.add_argument("--converged", help="an existing cosim reference directory for the total error (default: one is "
                                        "computed into OUT/converged)")
    sw.add_argument("--no-converged", action="store_true", help="no converged reference: coupling errors only")
    sw.set_defaults(func=cmd_sweep)
    rpt = sub.add_parser("report", help="the paper's figures and tables from a sweep directory (report.md, figures/)")
    rpt.add_argument("dir", help="a cosim sweep --out directory (sweep.json, mono/, one run directory per case)")
    rpt.add_argument("--out", help="where to write report.md and figures/ (default DIR)")
    rpt.add_argument("--timing-run", help="co-simulation run directory for the wall-time table, e.g. from cosim launch "
                                          "at h = 1e-4 s (default: the sweep's run, which ran in parallel)")
    rpt.add_argument("--timing-mono", help="cosim mono run directory for the wall-time table (default: the sweep's)")
    rpt.add_argument("--converged", help="a cosim reference directory for the total error and the split (default: the "
                                         "sweep's own, if it made one)")
    rpt.set_defaults(func=cmd_report)

    rp = sub.add_parser("replay", help="replay an MCAP recording (into Rerun)")
    rp.add_argument("mcap")
    rp.add_argument("--rerun", nargs="+", metavar="SINK", help="spawn | connect [URL] | save FILE.rrd | serve")
    rp.add_argument("--speed", type=float, default=0.0, help="1 = as recorded, 2 = twice as fast, 0 = at once")
    rp.add_argument("--reference", help="a cosim mono run directory: adds the eq. 1 error plots")
    rp.add_argument("--bus", action="store_true", help="republish the recorded messages on Zenoh under a new run id")
    rp.add_argument("--new-run", help="run id for --bus (default: a new one)")
    add_bus_flags(rp, run=None, connect_default=DEFAULT_ENDPOINT, prefix="with --bus: ")
    rp.add_argument("--redrive", choices=tuple(n for n in PROCESS_COMMANDS if n != "master"),
                    help="run this subsystem fresh against the other's recorded outputs and compare")
    rp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="with --redrive: change the re-driven model's scenario")
    rp.add_argument("--json", help="with --redrive: where to write the per-step comparison")
    rp.set_defaults(func=cmd_replay)

    vw = sub.add_parser("view", help="live Rerun view of a run (an observer on the bus)")
    add_bus_flags(vw, run="required", connect_default=DEFAULT_ENDPOINT)
    vw.add_argument("--rerun", nargs="+", required=True, metavar="SINK",
                    help="spawn | connect [URL] | save FILE.rrd | serve")
    vw.add_argument("--reference", help="a cosim mono run directory: adds the eq. 1 error plots")
    vw.add_argument("--nice", type=int, default=10, help="niceness added to this process (default 10; 0: none)")
    vw.add_argument("--stdin", action="store_true", help="read the messages from a master's tap on stdin "
                                                         "(how cosim master --rerun runs it)")
    vw.set_defaults(func=cmd_view)
    for name in PROCESS_COMMANDS:
        sub.add_parser(name, help=f"the {name} process (same as python -m {name}_node; --help for its options)",
                       add_help=False)
    sub.add_parser(FMU_COMMAND, help="an FMI 2.0 or 3.0 co-simulation FMU as a participant process: cosim fmu "
                   "FILE.fmu --run R [--role NAME] [--connect EP ...] (docs/fmu.md)", add_help=False)
    return p


_WARNINGS: list[str] = []
_show_warning = warnings.showwarning


def _keep_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    if category.__name__ == "DamagedRecording":  # cosim.tools.recording's: one line, said once the command is done
        _WARNINGS.append(f"warning: {message}")
    else:
        _show_warning(message, category, filename, lineno, file, line)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and (argv[0] in PROCESS_COMMANDS or argv[0] == FMU_COMMAND):
        return _process_command(argv[0], argv[1:])
    warnings.showwarning = _keep_warning
    _WARNINGS.clear()
    from cosim import interrupts

    interrupts.no_collection_at_exit()
    try:
        args = build_parser().parse_args(argv)
        if args.command in ZENOH_COMMANDS:
            check_environment()  # before a process starts or a file is made
        code = int(args.func(args))
        for line in _WARNINGS:  # a failed command says its one error line only
            print(line, file=sys.stderr)
        interrupts.done()
        return code
    except (UserError, ScenarioError, MissingExtraError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunFailedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except ValueError as exc:  # a bad Zenoh setting or run key in the environment (COSIM_LEASE_S, COSIM_KEY_FILE, ...)
        from cosim.auth import RunKeyError
        from cosim.transport import ConfigError

        if not isinstance(exc, (ConfigError, RunKeyError)):
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
