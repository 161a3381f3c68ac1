"""A co-simulation recording made by hand: the real robot and workpiece participants, driven in
this process by a small iterative scheme (robot first, the force held over the step, the robot's
motion interpolated for the workpiece, 1-3 attempts per macro step with save/restore), each
attempt packed with ``cosim.records`` into ``results`` blocks and written with the recorder's own
``McapLog`` in the order a master's tap sees them. It needs nothing of the distributed protocol,
so the readers of recordings are tested on their own."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim import codec, records
from cosim.participant import port_size
from cosim.scenario import Scenario, load
from cosim.timeseries import DTYPE, INDEX, NAMES
from cosim.tools.recording import open_log
from robot_node.participant import RobotParticipant
from schemas.messages import Announce, Bye, Init, Ready, Stats, Stop
from workpiece_node.participant import WorkpieceParticipant

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
SETS = ["scenario.duration_s=0.1", "trajectory.start_x_mm=-5.1", "cosim.macro_step_s=1e-4", "cosim.scheme=iterative"]


def attempts(step: int) -> int:
    """Attempts at macro step ``step``: varied, so that iterations per step are checked."""
    return 1 + step % 3


@dataclass
class DrivenRun:
    path: Path
    run: str
    scenario: Scenario
    series: np.ndarray  # what the harness would write as timeseries.npy
    iterations: np.ndarray  # per macro step
    residual: np.ndarray  # per macro step: max over both sides of |last - previous attempt's outputs|
    records: dict[str, np.ndarray] = field(default_factory=dict)  # every record of each participant
    blocks: dict[str, int] = field(default_factory=dict)  # results messages per participant


def drive(path: Path, run: str = "driven", batch: int = 50, sets: list[str] | None = None) -> DrivenRun:
    sc = load(SHORT, SETS + (sets or []))
    dt, m = sc.micro_step, sc.micro_per_macro
    robot, wp = RobotParticipant.from_scenario(sc), WorkpieceParticipant.from_scenario(sc)
    parts = {"robot": robot, "workpiece": wp}
    log = open_log(path, run, SHORT, sc.data)
    clock = time.time_ns()

    def put(name: str, message: object) -> None:
        nonlocal clock
        clock += 1000
        kind = type(message).__struct_config__.tag  # type: ignore[attr-defined]
        log.write(f"cosim/{run}/{name}/{kind}", codec.encode(message), clock, clock)  # type: ignore[arg-type]

    for name, p in parts.items():
        put(name, Announce(run=run, name=name, role=name, instance=f"{name}-1", pid=1, host="here",
                           inputs=codec.ports(p.inputs), outputs=codec.ports(p.outputs), columns=list(p.columns),
                           capabilities=["save-restore"]))
    y_r = robot.initial_outputs(None)
    put("robot", Init(run=run, name="robot", instance="robot-1", scenario=sc.data, u0=None))
    put("workpiece", Init(run=run, name="workpiece", instance="workpiece-1", scenario=sc.data, u0=y_r.tolist()))
    y_w = wp.initial_outputs(y_r)
    rows = np.zeros((sc.n_macro + 1, len(NAMES)))
    obs = {name: np.zeros(len(p.columns)) for name, p in parts.items()}
    cols = {name: np.array([INDEX[c] for c in p.columns]) for name, p in parts.items()}
    for name, p in parts.items():
        p.observe(obs[name])
        rows[0, cols[name]] = obs[name]
        put(name, Ready(run=run, name=name, instance=f"{name}-1", outputs=(y_r if name == "robot" else y_w).tolist(),
                        observe=obs[name].tolist()))
    bufs = {name: records.RecordBuffer(run, name, f"{name}-1", port_size(p.inputs),
                                       port_size(p.outputs), len(p.columns), batch)
            for name, p in parts.items()}
    kept: dict[str, list[np.ndarray]] = {name: [] for name in parts}
    blocks = {name: 0 for name in parts}
    seq = {name: 0 for name in parts}
    iterations = np.zeros(sc.n_macro)
    residual = np.zeros(sc.n_macro)

    def record(name: str, n: int, k: int, flags: int, coeffs: np.ndarray, y: np.ndarray, compute: float) -> None:
        p = parts[name]
        p.observe(obs[name])
        seq[name] += 1
        r = bufs[name].append()
        r["seq"], r["step"], r["iteration"], r["flags"] = seq[name], n, k, flags
        r["micro_index"], r["n_micro"], r["input_rows"] = n * m, m, len(coeffs)
        r["t"], r["work"], r["compute_s"] = (n + 1) * m * dt, p.interface_work(), compute
        r["inputs"] = 0.0
        r["inputs"][:len(coeffs)] = coeffs
        r["outputs"], r["observe"] = y, obs[name]
        if bufs[name].full():
            flush(name)

    def flush(name: str) -> None:
        if len(bufs[name]):
            msg = bufs[name].take()
            kept[name].append(records.unpack(msg).copy())
            blocks[name] += 1
            put(name, msg)

    for n in range(sc.n_macro):
        guess = y_w
        prev: dict[str, np.ndarray] = {}
        for k in range(attempts(n)):
            flags = records.SAVE if k == 0 else records.RESTORE
            for p in parts.values():
                if k:
                    p.restore()
                else:
                    p.save()
            coeffs_r = guess[None, :]
            t0 = time.perf_counter()
            new_r = robot.step(n * m, m, coeffs_r)
            record("robot", n, k, flags, coeffs_r, new_r, time.perf_counter() - t0)
            coeffs_w = np.vstack([y_r, new_r - y_r])
            t0 = time.perf_counter()
            new_w = wp.step(n * m, m, coeffs_w)
            record("workpiece", n, k, flags, coeffs_w, new_w, time.perf_counter() - t0)
            if k:
                residual[n] = max(np.abs(new_r - prev["robot"]).max(), np.abs(new_w - prev["workpiece"]).max())
            prev = {"robot": new_r, "workpiece": new_w}
            guess = new_w
        iterations[n] = attempts(n)
        y_r, y_w = new_r, new_w
        rows[n + 1, 0] = (n + 1) * m * dt
        for name in parts:
            rows[n + 1, cols[name]] = obs[name]
    for name in parts:
        flush(name)
    put("master", Stop(run=run, status="ok", reason="done"))
    for name in parts:
        put(name, Bye(run=run, name=name, instance=f"{name}-1",
                      stats=Stats(steps=sc.n_macro, commands=seq[name], restores=0, rejected=0, compute_s=0.0)))
    log.close()
    for p in parts.values():
        p.close()
    return DrivenRun(path, run, sc, rows.view(DTYPE).reshape(-1), iterations, residual,
                     {name: np.concatenate(v) for name, v in kept.items()}, blocks)
