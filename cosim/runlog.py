"""Time series in MCAP: what ``cosim mono`` writes, and what ``cosim compare`` reads back from any
recording (mono or co-simulation) as the rows of ``timeseries.npy``.

A co-simulation's rows are in its ``result`` messages: each participant's ``observe`` values (the
columns its ``announce`` lists) at the end of every macro step, the last iteration of a step being
the accepted one, and its ``ready`` values at t = 0. ``cosim mono`` writes the same channels with
the same meaning: ``announce`` and ``ready`` of a robot and a workpiece, then one ``result`` of each
per micro step (outputs, observed columns, interface work) and ``stop``. It has no ``step``
channel, because nothing commands a monolithic step. Its log and publish times are the wall clock
at the start of the run plus the simulated time, so a viewer's timeline plays the run in simulated
time.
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

import msgspec
import numpy as np
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

import schemas
from cosim import __version__, codec
from cosim.participant import Participant
from cosim.recording import McapLog, RecordingError, check_recording, read_messages
from cosim.timeseries import DTYPE, INDEX, NAMES
from schemas.messages import Announce, Message, Ready, Result, Stop

FILENAME = "run.mcap"


def _idx(names: tuple[str, ...]) -> np.ndarray:
    return np.array([INDEX[n] for n in names])


_X_R = _idx(("q1_m", "q2_m", "q3_m"))
_BASE = _idx(("q4_m", "q5_m", "q6_m"))
_V_R = _idx(("vr_x_m_s", "vr_y_m_s", "vr_z_m_s"))
_F = _idx(("f_x_N", "f_y_N", "f_z_N"))


class MonoRecording:
    """``cosim mono``'s MCAP: rows in, ``result`` messages out, written by a thread so that the
    kernel (which releases the GIL) computes the next block meanwhile."""

    def __init__(self, path: Path, run: str, scenario: dict[str, Any], scenario_file: Path | None,
                 micro_step: float, templates: dict[str, type[Participant]]) -> None:
        """``templates``: the robot and workpiece participant classes, whose ports and observed
        columns the recording announces, as a co-simulation's participants do."""
        self.log = McapLog(path, run)
        self.templates = templates
        self._robot = _idx(templates["robot"].columns)
        self._workpiece = _idx(templates["workpiece"].columns)
        self.run = run
        self.dt = micro_step
        self.log.metadata("cosim", {"version": __version__, "run": run, "kind": "monolithic",
                                    "schema_version": str(schemas.SCHEMA_VERSION)})
        self.log.metadata("scenario", {"name": str(scenario["scenario"]["name"]), "scenario": json.dumps(scenario)})
        if scenario_file is not None and scenario_file.is_file():
            self.log.attach(scenario_file.name, "application/toml", scenario_file.read_bytes())
        self.start_ns = time.time_ns()
        self.step = 0
        self.seq = 0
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
        robot_out, wp_out = self._outputs(row[None, :])
        self._put("robot", Ready(run=self.run, name="robot", instance="mono", outputs=robot_out[0].tolist(),
                                 observe=row[self._robot].tolist()), 0.0)
        self._put("workpiece", Ready(run=self.run, name="workpiece", instance="mono", outputs=wp_out[0].tolist(),
                                     observe=row[self._workpiece].tolist()), 0.0)

    @staticmethod
    def _outputs(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x_r = rows[:, _X_R] + rows[:, _BASE]
        return np.hstack([x_r, rows[:, _V_R]]), rows[:, _F]

    def _block(self, rows: np.ndarray) -> None:
        prev = self._prev if self._prev is not None else rows[:1]
        both = np.vstack([prev[-1:], rows])
        power = (both[:, _F] * both[:, _V_R]).sum(axis=1)
        work = 0.5 * (power[:-1] + power[1:]) * self.dt  # the robot participant's trapezoid, per micro step
        robot_out, wp_out = self._outputs(rows)
        robot_obs, wp_obs = rows[:, self._robot].tolist(), rows[:, self._workpiece].tolist()
        robot_out_l, wp_out_l, ts, works = robot_out.tolist(), wp_out.tolist(), rows[:, 0].tolist(), work.tolist()
        for i, t in enumerate(ts):
            self.step += 1
            self.seq += 1
            w = works[i]
            self._put("robot", Result(run=self.run, name="robot", instance="mono", seq=self.seq, step=self.step - 1,
                                      iteration=0, t=t, outputs=robot_out_l[i], work=w, observe=robot_obs[i],
                                      compute_s=0.0), t)
            self._put("workpiece", Result(run=self.run, name="workpiece", instance="mono", seq=self.seq,
                                          step=self.step - 1, iteration=0, t=t, outputs=wp_out_l[i], work=w,
                                          observe=wp_obs[i], compute_s=0.0), t)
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


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, emit_chunks=False).records:
                if isinstance(rec, Metadata):
                    out[rec.name] = dict(rec.metadata)
        except Exception:  # noqa: BLE001 (a truncated tail: keep what was read)
            pass
    return out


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


def read_series(path: str | Path) -> tuple[np.ndarray, dict[str, Any], dict[str, Any]]:
    """Time series, summary and scenario of a recording, mono or co-simulation.

    The summary holds what ``cosim compare`` needs (macro step, scheme, mean iterations, energy
    residual from the participants' interface work); a mono recording adds its own."""
    p = Path(path)
    run = check_recording(p)
    meta = _metadata(p)
    if "scenario" not in meta:
        raise RecordingError(f"{p}: no scenario metadata (expected a recording written by cosim {__version__})")
    scenario = json.loads(meta["scenario"]["scenario"])
    columns: dict[str, np.ndarray] = {}
    initial: dict[str, list[float]] = {}
    last: dict[str, dict[int, Result]] = {"robot": {}, "workpiece": {}}
    decoder = msgspec.json.Decoder(Result)
    for _schema, channel, msg in read_messages(p):
        parts = channel.topic.split("/")
        if len(parts) != 4 or parts[1] != run or parts[2] not in last:
            continue
        name, kind = parts[2], parts[3]
        if kind == "result":
            res = decoder.decode(msg.data)
            last[name][res.step] = res  # in file order: the last iteration of a step wins
        elif kind == "announce":
            ann = codec.decode("announce", msg.data, run)
            columns.setdefault(name, _idx(tuple(ann.columns)))
        elif kind == "ready":
            initial.setdefault(name, codec.decode("ready", msg.data, run).observe)
    if set(columns) != {"robot", "workpiece"} or set(initial) != {"robot", "workpiece"}:
        raise RecordingError(f"{p}: no announce and ready of both robot and workpiece in run {run!r}")
    steps = min(len(last["robot"]), len(last["workpiece"]))
    for name in last:
        if sorted(last[name])[:steps] != list(range(steps)):
            raise RecordingError(f"{p}: the {name} results of run {run!r} are not contiguous from step 0")
    table = np.zeros((steps + 1, len(NAMES)))
    work = {name: 0.0 for name in last}
    iterations = np.zeros(steps)
    for name, cols in columns.items():
        table[0, cols] = initial[name]
        for n in range(steps):
            res = last[name][n]
            table[n + 1, cols] = res.observe
            work[name] += res.work
            iterations[n] = max(iterations[n], res.iteration + 1)
        if name == "robot":
            # the harness's own time: micro step index times the micro step, not t + h summed
            dt = float(scenario["scenario"]["micro_step_s"])
            table[1:, 0] = [round(last[name][n].t / dt) * dt for n in range(steps)]
    series = np.empty(steps + 1, dtype=DTYPE)
    for i, col in enumerate(NAMES):
        series[col] = table[:, i]
    cs = scenario.get("cosim", {})
    summary: dict[str, Any] = {"kind": "recording", "run": run, "rows": steps + 1,
                               "macro_step_s": float(table[1, 0] - table[0, 0]) if steps else cs.get("macro_step_s"),
                               "scheme": cs.get("scheme"), "mean_iterations": float(iterations.mean()) if steps else 0.0,
                               "energy_residual_J": work["robot"] - work["workpiece"]}
    if meta.get("cosim", {}).get("kind") == "monolithic":
        summary["scheme"] = None
    if "summary" in meta:
        summary.update(json.loads(meta["summary"]["summary"]))
    return series, summary, scenario
