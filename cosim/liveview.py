"""Rerun view of a run, as an observer: fed with bus messages, live (``cosim view``) or from an
MCAP recording (``cosim replay --rerun``); the same code serves both.

Each accepted macro step (the last result of a step, known when the next step starts) becomes
one row of column buffers; rows go to Rerun in batches with ``send_columns`` (one call per entity
per batch, not one per value), so the view keeps up with h = 1e-5 s runs. Plots are named after
the paper's figures; a blueprint lays them out, beside a 3D view of block and tool path.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from cosim import codec, timeseries

BATCH = 4096
SINKS = ("spawn", "connect", "save", "serve")


class _ViewResult(msgspec.Struct):
    """The fields of a result the view uses (decoding only these is several times cheaper)."""

    name: str
    step: int
    t: float
    outputs: list[float]
    observe: list[float]


_RESULT = msgspec.json.Decoder(_ViewResult)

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


class RerunView:
    def __init__(self, rec: rr.RecordingStream, reference: np.ndarray | None = None) -> None:
        self.rec = rec
        self.columns: dict[str, tuple[str, ...]] = {}  # participant -> its observed columns
        self.last: dict[str, Any] = {}  # participant -> latest result of the current step
        self.iterations: dict[str, int] = {}
        self.residual: dict[str, float] = {}
        self.rows: list[np.ndarray] = []
        self.partial: dict[int, list[Any]] = {}  # step -> [row, participants in it, iterations, residual]
        self.buffers: dict[str, list[float]] = {"t": [], "iterations": [], "residual": []}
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
            self._index[ann.name] = np.array([timeseries.INDEX[c] for c in ann.columns if c in timeseries.INDEX])
        elif kind == "init" and not self.block_logged:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                self._log_block(json.loads(payload)["scenario"])
        elif kind == "result":
            try:
                res = _RESULT.decode(payload)
            except msgspec.DecodeError:
                return
            prev = self.last.get(res.name)
            if prev is not None and res.step != prev.step:
                self._accept(res.name, prev)
            if prev is not None and res.step == prev.step:
                self.iterations[res.name] = self.iterations.get(res.name, 1) + 1
                pairs = zip(res.outputs, prev.outputs, strict=False)
                self.residual[res.name] = max((abs(a - b) for a, b in pairs), default=0.0)
            else:
                self.iterations[res.name] = 1
                self.residual[res.name] = 0.0
            self.last[res.name] = res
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

    def _accept(self, name: str, res: Any) -> None:
        """The final result of ``name`` for its step. Rows are assembled per step index, not in
        arrival order: results of different participants reach an observer by different routes."""
        entry = self.partial.get(res.step)
        if entry is None:
            entry = self.partial[res.step] = [np.full(len(timeseries.NAMES), np.nan), set(), 1, 0.0]
        row, names = entry[0], entry[1]
        idx = self._index.get(name)
        if idx is not None and len(idx) == len(res.observe):
            row[idx] = res.observe
        row[0] = res.t
        names.add(name)
        entry[2] = max(entry[2], self.iterations.get(name, 1))
        entry[3] = max(entry[3], self.residual.get(name, 0.0))
        self._emit()

    def _emit(self, final: bool = False) -> None:
        """Rows of the complete steps, in step order; an incomplete step holds back the later ones
        (at the end, or when far behind, it is dropped)."""
        needed = set(self.columns)
        while self.partial:
            step = min(self.partial)
            row, names, iterations, residual = self.partial[step]
            if not (needed and names >= needed):
                if not final and len(self.partial) < 256:
                    return
                del self.partial[step]
                continue
            del self.partial[step]
            self.rows.append(row)
            self.buffers["t"].append(row[0])
            self.buffers["iterations"].append(float(iterations))
            self.buffers["residual"].append(float(residual))
            if len(self.rows) >= BATCH:
                self.flush()

    def _log_block(self, sc: dict[str, Any]) -> None:
        wp, cut, tool = sc["workpiece"], sc["cutting"], sc["tool"]
        radius = tool["diameter_mm"] * 0.5e-3
        face = radius - cut["radial_depth_mm"] * 1e-3
        width = wp["width_mm"] * 1e-3
        length = wp["length_mm"] * 1e-3
        y0 = face if cut["mode"] == "up" else -face - width
        ap = cut["axial_depth_mm"] * 1e-3
        self.rec.log("world/workpiece_block", rr.Boxes3D(mins=[[0.0, y0, 0.0]], sizes=[[length, width, ap]],
                                                         colors=[[150, 150, 160, 120]]), static=True)
        self.rec.log("world/tool", rr.Cylinders3D(lengths=[ap * 2], radii=[radius], centers=[[0.0, 0.0, ap]],
                                                  colors=[[220, 120, 40]]), static=True)
        self.block_logged = True

    def flush(self) -> None:
        if not self.rows:
            return
        data = np.array(self.rows)
        t = np.array(self.buffers["t"])
        times = [rr.TimeColumn("sim_time", duration=t)]
        for entity, col in PLOTS.items():
            self.rec.send_columns(entity, indexes=times, columns=rr.Scalars.columns(scalars=data[:, timeseries.INDEX[col]]))
        vx = data[:, timeseries.INDEX["vr_x_m_s"]]
        if len(t) > 1:
            acc = np.gradient(vx, t)
            self.rec.send_columns("fig7_robot_acceleration/x", indexes=times, columns=rr.Scalars.columns(scalars=acc))
        self.rec.send_columns("coupling/iterations", indexes=times,
                              columns=rr.Scalars.columns(scalars=np.array(self.buffers["iterations"])))
        self.rec.send_columns("coupling/residual", indexes=times,
                              columns=rr.Scalars.columns(scalars=np.array(self.buffers["residual"])))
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
        self.steps += len(self.rows)
        self.rows = []
        for buf in self.buffers.values():
            buf.clear()

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for name, res in list(self.last.items()):
            self._accept(name, res)
        self.last.clear()
        self._emit(final=True)
        self.flush()

    def finish(self) -> None:
        """Close the view and hand everything to the sink (the end of a replay or an observer)."""
        self.close()
        self.rec.flush()
        self.rec.disconnect()


__all__ = ["RerunView", "open_stream", "blueprint", "SINKS"]


__all__ = ["RerunView", "open_stream", "blueprint", "SINKS"]


class ViewProcess:
    """The live view of a run as its own, lower-priority process (``cosim view``), started by the
    master: the view's decoding and the Rerun SDK's threads never hold the master's GIL, and the
    run's processes get the cores first. Started and subscribed before the run begins."""

    def __init__(self, bus: Any, sink: list[str], connect: list[str], reference: Path | None = None,
                 timeout_s: float = 60.0) -> None:
        import subprocess
        import sys
        import time

        cmd = [sys.executable, "-m", "cosim.cli", "view", "--run", bus.run, "--rerun", *sink]
        for endpoint in connect:
            cmd += ["--connect", endpoint]
        if reference is not None:
            cmd += ["--reference", str(reference)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        deadline = time.monotonic() + timeout_s
        while not bus.alive(bus.key("viewer", "alive/*"), timeout_s=0.2):
            if self.proc.poll() is not None:
                raise RuntimeError(f"the view process exited with code {self.proc.returncode}")
            if time.monotonic() > deadline:
                self.proc.kill()
                self.proc.wait(timeout=10)
                raise RuntimeError(f"the view process did not join run {bus.run!r} within {timeout_s:g} s")
            time.sleep(0.1)

    def close(self, timeout_s: float = 120.0) -> None:
        """Wait for the view to write out what it has (it ends at the run's stop message)."""
        import subprocess

        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
