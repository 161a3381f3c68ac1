"""Rerun view of a run, as an observer: fed with bus messages, live (``cosim view``) or from an
MCAP recording (``cosim replay --rerun``); the same code serves both.

Each accepted macro step (the last record of a step in the participants' ``results`` blocks,
known when a record of the next step comes) becomes one row of column buffers; blocks are
handled with numpy, whole, and rows go to Rerun in batches with ``send_columns`` (one call per
entity per batch, not one per value), so the view keeps up with h = 1e-5 s runs. Plots are named after
the paper's figures; a blueprint lays them out, beside a 3D view of block and tool path.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any, NamedTuple

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cosim import codec, records, timeseries
from cosim.observer import RERUN_SINKS as SINKS
from workpiece_node.cutting import CutParams

BATCH = 4096
HOLD = 65536  # accepted steps kept waiting for a participant that sends none, before dropping them


# entity path -> time-series column, in the paper's numbering and naming
PLOTS: dict[str, str] = {
    "fig4_workpiece_displacement/x_q7": "q7_m", "fig4_workpiece_displacement/y_q8": "q8_m",
    "fig6_robot_deflection/x_q1": "q1_m", "fig6_robot_deflection/y_q2": "q2_m",
    "dofs/q1": "q1_m", "dofs/q2": "q2_m", "dofs/q3": "q3_m", "dofs/q4": "q4_m", "dofs/q5": "q5_m",
    "dofs/q6": "q6_m", "dofs/q7": "q7_m", "dofs/q8": "q8_m", "dofs/q9": "q9_m",
    "tool_tip/x": "tip_x_m", "tool_tip/y": "tip_y_m", "tool_tip/z": "tip_z_m",
    "cutting_force/x": "fcut_x_N", "cutting_force/y": "fcut_y_N", "cutting_force/z": "fcut_z_N",
    "coupling_force/x": "f_x_N", "coupling_force/y": "f_y_N", "coupling_force/z": "f_z_N",
}


def blueprint(with_reference: bool) -> rrb.Blueprint:
    plots = [
        rrb.TimeSeriesView(origin="/fig4_workpiece_displacement", name="Fig. 4: workpiece x/y displacement [m]"),
        rrb.TimeSeriesView(origin="/fig6_robot_deflection", name="Fig. 6: robot x/y deflection [m]"),
        rrb.TimeSeriesView(origin="/fig7_robot_acceleration", name="Fig. 7: robot acceleration along x [m/s^2]"),
        rrb.TimeSeriesView(origin="/cutting_force", name="Cutting force on the tool [N]"),
        rrb.TimeSeriesView(origin="/coupling", name="Coupling: iterations per step, residual"),
    ]
    if with_reference:
        plots.insert(3, rrb.TimeSeriesView(origin="/figs8_11_eq1_error", name="Figs. 8-11: eq. 1 error [m]"))
    return rrb.Blueprint(rrb.Horizontal(rrb.Grid(*plots), rrb.Vertical(
        rrb.Spatial3DView(origin="/world", name="Tool path and workpiece block [m]"),
        rrb.TimeSeriesView(origin="/dofs", name="The nine dofs q1-q9 [m]"),
        rrb.TimeSeriesView(origin="/tool_tip", name="Tool deflection [m]"),
    ), column_shares=[2, 1]))


def serve_web(grpc_port: int, web_port: int, timeout_s: float = 20.0) -> str:
    """A web viewer and its gRPC proxy on 127.0.0.1 (the Rerun CLI, left running like a spawned
    viewer), for SDKs to connect to; the URL to open in a browser."""
    import shutil
    import socket
    import subprocess
    import sys
    import time

    beside = Path(sys.executable).with_name("rerun")
    exe = str(beside) if beside.is_file() else shutil.which("rerun")
    if exe is None:
        raise RuntimeError("the rerun CLI (from rerun-sdk) is not on PATH")
    # The SDK's own serve_grpc listens on every interface; the CLI can bind to loopback only.
    proc = subprocess.Popen([exe, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
                             "--web-viewer-port", str(web_port)], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while True:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", grpc_port)) == 0:
                break
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"the Rerun web viewer did not start on 127.0.0.1:{grpc_port}")
        time.sleep(0.1)
    return f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc_port}%2Fproxy (pid {proc.pid})"


def _port(text: str, what: str) -> int:
    if not text.isdigit() or not 0 < int(text) < 65536:
        raise ValueError(f"--rerun serve {what} port {text!r}: expected a TCP port 1-65535")
    return int(text)


def open_stream(sink: list[str], run: str, with_reference: bool) -> rr.RecordingStream:
    """``sink``: ["spawn"], ["connect", URL], ["save", FILE] or ["serve", GRPC_PORT, WEB_PORT]."""
    rec = rr.RecordingStream("cosim", recording_id=run)
    kind = sink[0]
    if kind == "save":
        rec.save(sink[1])
    elif kind == "connect":
        rec.connect_grpc(sink[1]) if len(sink) > 1 else rec.connect_grpc()
    elif kind == "spawn":
        rec.spawn()
    elif kind == "serve":
        grpc_port = _port(sink[1], "gRPC") if len(sink) > 1 else 9876
        web_port = _port(sink[2], "web") if len(sink) > 2 else 9090
        url = serve_web(grpc_port, web_port)
        rec.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy")
        print(f"rerun: web viewer at {url}", flush=True)
    else:
        raise ValueError(f"--rerun {kind}: expected one of {', '.join(SINKS)}")
    rec.send_blueprint(blueprint(with_reference))
    return rec


class _Accepted(NamedTuple):
    """Accepted records of one participant not yet in a row, in step order."""

    step: np.ndarray
    t: np.ndarray
    observe: np.ndarray
    iterations: np.ndarray
    residual: np.ndarray


class RerunView:
    def __init__(self, rec: rr.RecordingStream, reference: np.ndarray | None = None) -> None:
        self.rec = rec
        self.columns: dict[str, tuple[str, ...]] = {}  # participant -> its observed columns
        # participant -> its latest record (a one-record array), how many attempts at its step so
        # far, and the residual between the last two of them: the step is not known to be over yet
        self.last: dict[str, tuple[np.ndarray, int, float]] = {}
        self.accepted: dict[str, list[_Accepted]] = {}
        self.emitted = -1  # the highest step index that became a row (or was dropped)
        self.rows: list[np.ndarray] = []
        self.buffers: dict[str, list[np.ndarray]] = {"t": [], "iterations": [], "residual": []}
        self.pending_rows = 0
        self.reference = reference  # time series of a reference run (eq. 1 error plots)
        self.block_logged = False
        self.steps = 0
        self.closed = False
        self.stopped_at: float | None = None  # when the master's stop came
        self.byes: set[str] = set()
        self._index: dict[str, np.ndarray] = {}  # participant -> time-series columns of its observe values

    def feed(self, key: str, payload: bytes) -> None:
        kind = key.rsplit("/", 1)[-1]
        if kind == "announce":
            try:
                ann = codec.decode("announce", payload)
            except codec.DecodeError:
                return
            self.columns[ann.name] = tuple(ann.columns)
            self._index[ann.name] = np.array([timeseries.INDEX[c] for c in ann.columns if c in timeseries.INDEX],
                                             dtype=np.int64)
        elif kind == "init" and not self.block_logged:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                self._log_block(json.loads(payload)["scenario"])
        elif kind == "results":
            try:
                msg = codec.decode("results", payload)
                block = records.unpack(msg)
            except (codec.DecodeError, records.RecordError):
                return
            if len(block) and msg.name in self.columns:  # unannounced: no row has room for it
                self._records(msg.name, block)
                self._emit()
        elif kind == "stop":
            # a participant's last results may still be on their way by another route: its bye
            # comes after them on the same one
            self.stopped_at = time.monotonic()
            if self.byes >= set(self.columns):
                self.close()
        elif kind == "bye":
            with contextlib.suppress(msgspec.DecodeError):
                self.byes.add(msgspec.json.decode(payload)["name"])
            if self.stopped_at is not None and self.byes >= set(self.columns):
                self.close()

    def _records(self, name: str, block: np.ndarray) -> None:
        """One participant's block, in its order: the last record of each run of one step is the
        accepted one, with the run's length (iterations) and its last change of the outputs."""
        prev = self.last.get(name)
        if prev is not None and prev[0].dtype == block.dtype:
            rec, carried, carried_residual = np.concatenate([prev[0], block]), prev[1], prev[2]
        else:
            if prev is not None:  # another layout: that participant started over; its last step is done
                self._accept(name, prev[0], np.array([prev[1]]), np.array([prev[2]]))
            rec, carried, carried_residual = block, 1, 0.0
        step = rec["step"]
        n = len(rec)
        first = np.ones(n, bool)
        first[1:] = step[1:] != step[:-1]
        index = np.arange(n)
        run_start = np.maximum.accumulate(np.where(first, index, 0))
        iterations = index - run_start + 1
        iterations[run_start == 0] += carried - 1
        outputs = rec["outputs"]
        residual = np.zeros(n)
        if n > 1 and outputs.shape[1]:
            residual[1:] = np.abs(outputs[1:] - outputs[:-1]).max(axis=1)
        residual[first] = 0.0
        residual[0] = carried_residual  # the carried record's own (0 if there is none)
        done = np.flatnonzero(first[1:])  # a record followed by one of another step
        self._accept(name, rec[done], iterations[done], residual[done])
        self.last[name] = (rec[-1:].copy(), int(iterations[-1]), float(residual[-1]))

    def _accept(self, name: str, rec: np.ndarray, iterations: np.ndarray, residual: np.ndarray) -> None:
        if len(rec):
            self.accepted.setdefault(name, []).append(_Accepted(
                rec["step"].copy(), rec["t"].copy(), rec["observe"].copy(), iterations.astype(np.float64),
                residual.astype(np.float64)))

    def _take(self, name: str) -> _Accepted | None:
        """``name``'s accepted records as one, one per step (the later wins), newer than the rows."""
        parts = self.accepted.get(name)
        if not parts:
            return None
        a = parts[0] if len(parts) == 1 else _Accepted(*(np.concatenate(c) for c in zip(*parts, strict=True)))
        steps, first_in_rev = np.unique(a.step[::-1], return_index=True)
        keep = len(a.step) - 1 - first_in_rev
        keep = keep[steps > self.emitted]
        a = _Accepted(a.step[keep], a.t[keep], a.observe[keep], a.iterations[keep], a.residual[keep])
        self.accepted[name] = [a] if len(a.step) else []
        return a if len(a.step) else None

    def _emit(self, final: bool = False) -> None:
        """Rows of the steps every participant has, in step order. Results of different
        participants reach an observer by different routes, so a step waits until every
        participant is past it; at the end, or when one sends nothing for long, it is dropped."""
        needed = list(self.columns)
        if not needed:
            if final:
                self.accepted.clear()
            return
        taken = {name: self._take(name) for name in needed}
        have = {name: a for name, a in taken.items() if a is not None}
        if len(have) < len(needed):
            if not final and all(len(a.step) < HOLD for a in have.values()):
                return
            self.emitted = max([self.emitted, *(int(a.step[-1]) for a in have.values())])
            self.accepted.clear()
            return
        horizon = max(int(a.step[-1]) for a in have.values()) if final else min(int(a.step[-1]) for a in have.values())
        common = None
        for a in have.values():
            s = a.step[a.step <= horizon]
            common = s if common is None else np.intersect1d(common, s, assume_unique=True)
        assert common is not None
        if len(common):
            rows = np.full((len(common), len(timeseries.NAMES)), np.nan)
            iterations = np.ones(len(common))
            residual = np.zeros(len(common))
            for name, a in have.items():
                at = np.searchsorted(a.step, common)
                idx = self._index.get(name)
                if idx is not None and len(idx) == a.observe.shape[1]:
                    rows[:, idx] = a.observe[at]
                np.maximum(iterations, a.iterations[at], out=iterations)
                np.maximum(residual, a.residual[at], out=residual)
                rows[:, 0] = a.t[at]  # the same t in every participant's record
            self.rows.append(rows)
            self.buffers["t"].append(rows[:, 0])
            self.buffers["iterations"].append(iterations)
            self.buffers["residual"].append(residual)
            self.pending_rows += len(rows)
        self.emitted = max(self.emitted, horizon)
        for name, a in have.items():  # what is past the horizon waits for the others
            later = a.step > horizon
            self.accepted[name] = [_Accepted(a.step[later], a.t[later], a.observe[later], a.iterations[later],
                                             a.residual[later])] if later.any() else []
        if self.pending_rows >= BATCH or final:
            self.flush()

    def _log_block(self, sc: dict[str, Any]) -> None:
        c = CutParams.from_scenario(sc)
        radius, length, width, ap, y0 = c.radius, c.block_length, c.block_width, c.axial_depth, c.block_y[0]
        self.rec.log("world/workpiece_block", rr.Boxes3D(mins=[[0.0, y0, 0.0]], sizes=[[length, width, ap]],
                                                         colors=[[150, 150, 160, 120]]), static=True)
        self.rec.log("world/tool", rr.Cylinders3D(lengths=[ap * 2], radii=[radius], centers=[[0.0, 0.0, ap]],
                                                  colors=[[220, 120, 40]]), static=True)
        self.block_logged = True

    def flush(self) -> None:
        if not self.rows:
            return
        data = np.vstack(self.rows)
        t = np.concatenate(self.buffers["t"])
        times = [rr.TimeColumn("sim_time", duration=t)]
        for entity, col in PLOTS.items():
            self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=data[:, timeseries.INDEX[col]]))
        vx = data[:, timeseries.INDEX["vr_x_m_s"]]
        if len(t) > 1:
            acc = np.gradient(vx, t)
            self.rec.send_columns("fig7_robot_acceleration/x", indexes=times, columns=rr.Scalars.columns(scalars=acc))
        self.rec.send_columns("coupling/iterations", indexes=times,
                              columns=rr.Scalars.columns(scalars=np.concatenate(self.buffers["iterations"])))
        self.rec.send_columns("coupling/residual", indexes=times,
                              columns=rr.Scalars.columns(scalars=np.concatenate(self.buffers["residual"])))
        if self.reference is not None:
            ref = self.reference
            idx = np.searchsorted(ref["t_s"], t - 1e-12)
            idx = np.clip(idx, 0, len(ref) - 1)
            for q, label in (("q7_m", "workpiece_x_q7"), ("q8_m", "workpiece_y_q8"), ("q1_m", "robot_x_q1"),
                             ("q2_m", "robot_y_q2")):
                err = data[:, timeseries.INDEX[q]] - ref[q][idx]
                self.rec.send_columns(f"figs8_11_eq1_error/{label}", indexes=times,
                                      columns=rr.Scalars.columns(scalars=err))
        # tool path in the workpiece frame, one point in a hundred
        x = data[::100, timeseries.INDEX["q4_m"]] + data[::100, timeseries.INDEX["q1_m"]]
        pts = np.column_stack([x, np.zeros_like(x), np.zeros_like(x)])
        if len(pts) and np.all(np.isfinite(pts)):
            self.rec.log(f"world/tool_path/{self.steps}", rr.Points3D(pts, radii=2e-4, colors=[[220, 120, 40]]))
        self.steps += len(data)
        self.rows = []
        self.pending_rows = 0
        for buf in self.buffers.values():
            buf.clear()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for name, (rec, iterations, residual) in self.last.items():
            self._accept(name, rec, np.array([iterations]), np.array([residual]))
        self.last.clear()
        self._emit(final=True)
        self.flush()

    def finish(self) -> None:
        """Close the view and hand everything to the sink (the end of a replay or an observer)."""
        self.close()
        self.rec.flush()
        self.rec.disconnect()


__all__ = ["RerunView", "open_stream", "blueprint"]
