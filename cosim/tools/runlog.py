"""Time series in MCAP: what ``cosim mono`` writes, and what ``cosim compare`` reads back from any
recording (mono or co-simulation) as the rows of ``timeseries.npy``.

A co-simulation's rows are in its ``results`` blocks (``cosim.records``): each participant's
``observe`` values (the columns its ``announce`` lists) at the end of every macro step, the last
record of a step being the accepted iteration, and its ``ready`` values at t = 0. ``cosim mono``
writes the same channels with the same meaning: ``announce`` and ``ready`` of a robot and a
workpiece, then ``results`` blocks of each (one record per micro step: outputs, observed columns,
interface work; no inputs, since nothing commands a monolithic step) and ``stop``. Its log and
publish times are the wall clock at the start of the run plus the simulated time (of a block's
last record), so a viewer's timeline plays the run in simulated time.
"""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from mcap.records import Metadata

import schemas
from cosim import __version__, codec, records, timeseries
from cosim.participant import Participant, port_size
from cosim.timeseries import INDEX, NAMES
from cosim.tools.mcapscan import McapScan
from cosim.tools.recording import McapLog, RecordingError, check_recording, open_scan, warn_damage
from schemas.messages import Announce, Message, Ready, Stop

FILENAME = "run.mcap"
BLOCK = 4096  # micro steps per results message: about 1 MB of JSON per participant


def _idx(names: tuple[str, ...], index: dict[str, int] = INDEX) -> np.ndarray:
    return np.array([index[n] for n in names], dtype=np.int64)


_X_R = _idx(("q1_m", "q2_m", "q3_m"))
_BASE = _idx(("q4_m", "q5_m", "q6_m"))
_V_R = _idx(("vr_x_m_s", "vr_y_m_s", "vr_z_m_s"))
_F = _idx(("f_x_N", "f_y_N", "f_z_N"))


class MonoRecording:
    """``cosim mono``'s MCAP: rows in, ``results`` blocks out, written by a thread so that the
    kernel (which releases the GIL) computes the next block meanwhile."""

    def __init__(self, path: Path, run: str, scenario: dict[str, Any], scenario_file: Path | None,
                 micro_step: float, templates: dict[str, type[Participant]], block: int = BLOCK) -> None:
        """``templates``: the robot and workpiece participant classes, whose ports and observed
        columns the recording announces, as a co-simulation's participants do."""
        self.log = McapLog(path, run)
        self.templates = templates
        self.block = block
        self._columns = {name: _idx(cls.columns) for name, cls in templates.items()}
        self._dtypes = {name: records.record_dtype(0, port_size(cls.outputs), len(cls.columns))
                        for name, cls in templates.items()}
        self.run = run
        self.dt = micro_step
        self.log.metadata("cosim", {"version": __version__, "run": run, "kind": "monolithic",
                                    "schema_version": str(schemas.SCHEMA_VERSION)})
        self.log.metadata("scenario", {"name": str(scenario["scenario"]["name"]), "scenario": json.dumps(scenario)})
        if scenario_file is not None and scenario_file.is_file():
            self.log.attach(scenario_file.name, "application/toml", scenario_file.read_bytes())
        self.start_ns = time.time_ns()
        self.step = 0
        self._prev: np.ndarray | None = None
        self._queue: queue.Queue[np.ndarray | None] = queue.Queue(maxsize=8)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._drain, name="mono-mcap", daemon=True)
        self._thread.start()

    def _put(self, participant: str, message: Message, t: float) -> None:
        stamp = self.start_ns + int(round(t * 1e9))
        self.log.write(f"cosim/{self.run}/{participant}/{message.__struct_config__.tag}", codec.encode(message),
                       stamp, stamp)

    def _begin(self, row: np.ndarray) -> None:
        host, pid = socket.gethostname(), os.getpid()
        for name, cls in self.templates.items():
            self._put(name, Announce(run=self.run, name=name, role=name, instance="mono", pid=pid, host=host,
                                     inputs=codec.ports(cls.inputs), outputs=codec.ports(cls.outputs),
                                     columns=list(cls.columns), capabilities=["monolithic"]), 0.0)
        outputs = self._outputs(row[None, :])
        for name in self.templates:
            self._put(name, Ready(run=self.run, name=name, instance="mono", outputs=outputs[name][0].tolist(),
                                  observe=row[self._columns[name]].tolist()), 0.0)

    @staticmethod
    def _outputs(rows: np.ndarray) -> dict[str, np.ndarray]:
        return {"robot": np.hstack([rows[:, _X_R] + rows[:, _BASE], rows[:, _V_R]]), "workpiece": rows[:, _F]}

    def _block(self, rows: np.ndarray) -> None:
        prev = self._prev if self._prev is not None else rows[:1]
        both = np.vstack([prev[-1:], rows])
        power = (both[:, _F] * both[:, _V_R]).sum(axis=1)
        work = 0.5 * (power[:-1] + power[1:]) * self.dt  # the robot participant's trapezoid, per micro step
        outputs = self._outputs(rows)
        steps = np.arange(self.step, self.step + len(rows))
        for lo in range(0, len(rows), self.block):
            hi = min(lo + self.block, len(rows))
            t_end = float(rows[hi - 1, 0])
            for name in self.templates:
                rec = np.zeros(hi - lo, self._dtypes[name])
                rec["seq"] = steps[lo:hi] + 1
                rec["step"] = rec["micro_index"] = steps[lo:hi]
                rec["n_micro"] = 1
                rec["t"] = rows[lo:hi, 0]
                rec["work"] = work[lo:hi]
                rec["outputs"] = outputs[name][lo:hi]
                rec["observe"] = rows[lo:hi, self._columns[name]]
                self._put(name, records.pack(self.run, name, "mono", rec), t_end)
        self.step += len(rows)
        self._prev = rows[-1:]
        self.log.flush()

    def _drain(self) -> None:
        first = True
        while (rows := self._queue.get()) is not None:
            if self._error is not None:
                continue
            try:
                if first:
                    self._begin(rows[0])
                    rows = rows[1:]
                    first = False
                if len(rows):
                    self._block(rows)
            except BaseException as exc:  # re-raised in close(), in the caller's thread
                self._error = exc

    def add(self, rows: np.ndarray) -> None:
        """Rows of the time series in order, the t = 0 row first (the caller may reuse its buffer)."""
        self._queue.put(np.array(rows, dtype=np.float64, copy=True))

    def close(self, summary: dict[str, Any] | None = None, status: Literal["ok", "error"] = "ok", reason: str = "") -> None:
        self._queue.put(None)
        self._thread.join()
        t_end = self.step * self.dt
        try:
            if self._error is None:
                self._put("master", Stop(run=self.run, status=status, reason=reason), t_end)
                if summary is not None:
                    self.log.metadata("summary", {"summary": json.dumps(summary)})
        finally:
            self.log.close()
        if self._error is not None:
            raise self._error


def _metadata(path: Path) -> tuple[dict[str, dict[str, str]], str | None]:
    """The metadata records that check out (chunks skipped unread: a damaged one is reported by
    the pass over the messages), and what was found damaged."""
    with open_scan(path) as scan:
        meta = {rec.name: dict(rec.metadata) for rec in scan.records(decompress=False) if isinstance(rec, Metadata)}
        return meta, scan.describe(counts=False) if scan.damage else None


def _json(path: Path, meta: dict[str, dict[str, str]], name: str) -> Any:
    try:
        return json.loads(meta[name][name])
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"{path}: the {name} metadata is damaged ({type(exc).__name__}: {str(exc)[:80]})") from None


def _ranges(missing: np.ndarray) -> str:
    """Steps as ranges, "3-7, 12" (the first few)."""
    breaks = np.flatnonzero(np.diff(missing) != 1)
    starts, ends = np.r_[missing[0], missing[breaks + 1]], np.r_[missing[breaks], missing[-1]]
    shown = [f"{a}-{b}" if b > a else f"{a}" for a, b in zip(starts[:4], ends[:4], strict=True)]
    return ", ".join(shown) + (f" and {len(starts) - 4} more gaps" if len(starts) > 4 else "")


def load_series(path: str | Path) -> np.ndarray:
    """The time series of a run directory or of a recording (:class:`ValueError`, one line, if neither)."""
    p = Path(path)
    if p.is_dir():
        from cosim import timeseries

        try:
            return timeseries.read(p)
        except (OSError, ValueError) as exc:
            raise ValueError(f"{p}: not a run directory with a readable {timeseries.FILENAME} ({exc})") from None
    return read_series(p)[0]


class _Table:
    """The rows of a time series being rebuilt, indexed by step (row = step + 1), grown as records
    of later steps come; per participant which steps it has and its work and iterations there."""

    def __init__(self, capacity: int, names: tuple[str, ...], width: int = len(NAMES)) -> None:
        self.clock = names[0]  # whose records say the time
        self.rows = np.zeros((capacity + 1, width))
        self.seen = {name: np.zeros(capacity, bool) for name in names}
        self.work = {name: np.zeros(capacity) for name in names}
        self.iterations = {name: np.zeros(capacity, np.int64) for name in names}

    def _grow(self, steps: int) -> None:
        cap = max(steps, len(self.rows) * 3 // 2)
        rows = np.zeros((cap + 1, self.rows.shape[1]))
        rows[:len(self.rows)] = self.rows
        self.rows = rows
        for per in (self.seen, self.work, self.iterations):
            for name, old in per.items():
                new = np.zeros(cap, old.dtype)
                new[:len(old)] = old
                per[name] = new

    def add(self, name: str, cols: np.ndarray, rec: np.ndarray) -> None:
        """``rec``: records in file order; of several with one step, the last is the accepted one."""
        rev = rec["step"][::-1]
        steps, first_in_rev = np.unique(rev, return_index=True)
        last = rec[len(rec) - 1 - first_in_rev]
        if steps[-1] + 1 > len(self.rows) - 1:
            self._grow(int(steps[-1]) + 1)
        self.rows[(steps + 1)[:, None], cols] = last["observe"]
        if name == self.clock:
            self.rows[steps + 1, 0] = last["t"]
        self.seen[name][steps] = True
        self.work[name][steps] = last["work"]
        self.iterations[name][steps] = last["iteration"] + 1


def _expected_steps(scenario: dict[str, Any], monolithic: bool) -> int:
    try:
        sc = scenario["scenario"]
        step = sc["micro_step_s"] if monolithic else scenario["cosim"]["macro_step_s"]
        return max(int(round(float(sc["duration_s"]) / float(step))), 1)
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        return 1024


def _fill(p: Path, run: str, scan: McapScan, expected: int, table: _Table, columns: dict[str, np.ndarray],
          initial: dict[str, list[float]], index: dict[str, int]) -> None:
    """The rows, announced columns and initial values from the recording's intact messages."""
    for _schema, channel, msg in scan.messages():
        parts = channel.topic.split("/")
        if len(parts) != 4 or parts[1] != run or parts[2] not in table.seen:
            continue
        name, kind = parts[2], parts[3]
        try:
            if kind == "results":
                if name not in columns:
                    continue  # without its announce the columns are unknown: reported by the caller
                rec = records.unpack(codec.decode("results", msg.data, run))
                if rec.dtype["observe"].shape != (len(columns[name]),):
                    raise RecordingError(f"{p}: {channel.topic} message {msg.sequence}: n_observe = "
                                         f"{rec.dtype['observe'].shape[0]}, expected {len(columns[name])} (the "
                                         f"announced columns)")
                if len(rec):
                    top = int(rec["step"].max())
                    if rec["step"].min() < 0 or top > 4 * expected + 1_000_000:
                        raise RecordingError(f"{p}: {channel.topic} message {msg.sequence}: step = {top}, expected "
                                             f"0 .. {expected} (the scenario's steps)")
                    table.add(name, columns[name], rec)
            elif kind == "announce":
                ann = codec.decode("announce", msg.data, run)
                columns.setdefault(name, _idx(tuple(ann.columns), index))
            elif kind == "ready":
                initial.setdefault(name, codec.decode("ready", msg.data, run).observe)
        except (codec.DecodeError, records.RecordError, KeyError) as exc:
            raise RecordingError(f"{p}: {channel.topic} message {msg.sequence}: {exc}") from None


def read_series(path: str | Path) -> tuple[np.ndarray, dict[str, Any], dict[str, Any]]:
    """Time series, summary and scenario of a recording, mono or co-simulation, in one pass over
    its messages, memory bounded by the series itself.

    The summary holds what ``cosim compare`` needs (macro step, scheme, mean iterations, energy
    residual from the participants' interface work); a mono recording adds its own. Of a damaged
    recording, the intact steps from 0 on (with a warning) if no step is missing before them;
    a step missing in the middle is an error that names it."""
    p = Path(path)
    run = check_recording(p)
    meta, damage = _metadata(p)
    if "scenario" not in meta:
        if damage is not None:
            raise RecordingError(f"no scenario metadata in a damaged recording (cosim recover rebuilds it from an "
                                 f"init message, if one survived): {damage}")
        raise RecordingError(f"{p}: no scenario metadata (expected a recording written by cosim {__version__})")
    scenario = _json(p, meta, "scenario")
    monolithic = meta.get("cosim", {}).get("kind") == "monolithic"
    expected = _expected_steps(scenario, monolithic)
    from master_node import harness

    declared = scenario.get("cosim", {}).get("participants") if not monolithic else None
    names = tuple(declared) if isinstance(declared, list) and declared else ("robot", "workpiece")
    known = [n for n in names if n in harness.PARTICIPANTS]
    dtype = timeseries.dtype_with([c for n in known for c in harness.participant_class(n).columns])
    index = {name: i for i, name in enumerate(dtype.names or ())}
    table = _Table(expected, names, len(index))
    columns: dict[str, np.ndarray] = {}
    initial: dict[str, list[float]] = {}
    with open_scan(p) as scan:
        _fill(p, run, scan, expected, table, columns, initial, index)
    said = scan.describe()
    why = "" if said is None else f" (the recording is damaged: {said})"
    if set(columns) != set(names) or set(initial) != set(names):
        raise RecordingError(f"{p}: no announce and ready of every participant ({', '.join(names)}) in run "
                             f"{run!r}{why}")
    steps = min(int(table.seen[name].sum()) for name in names)
    for name in names:
        if not table.seen[name][:steps].all():
            top = int(np.flatnonzero(table.seen[name]).max())
            missing = np.flatnonzero(~table.seen[name][:top])
            raise RecordingError(f"{p}: the {name} results of run {run!r} miss steps {_ranges(missing)} (of 0-{top}); "
                                 f"compare needs every step from 0 on{why}")
    warn_damage(scan, f"compared the intact steps 0-{steps}")
    rows = table.rows[:steps + 1]
    for name in names:
        rows[0, columns[name]] = initial[name]
    # the harness's own time: micro step index times the micro step, not t + h summed
    dt = float(scenario["scenario"]["micro_step_s"])
    rows[1:, 0] = np.round(rows[1:, 0] / dt) * dt
    series = np.ascontiguousarray(rows).view(dtype).reshape(-1)
    work = {name: float(table.work[name][:steps].sum()) for name in names}
    iterations = np.max([table.iterations[name][:steps] for name in names], axis=0)
    signs = {n: harness.work_sign(n) for n in names}
    cs = scenario.get("cosim", {})
    summary: dict[str, Any] = {"kind": "recording", "run": run, "rows": steps + 1,
                               "macro_step_s": float(rows[1, 0] - rows[0, 0]) if steps else cs.get("macro_step_s"),
                               "scheme": cs.get("scheme"), "mean_iterations": float(iterations.mean()) if steps else 0.0,
                               "energy_residual_J": sum(w if signs[n] > 0 else -w for n, w in work.items())}
    if monolithic:
        summary["scheme"] = None
    if "summary" in meta:
        summary.update(_json(p, meta, "summary"))
    return series, summary, scenario
