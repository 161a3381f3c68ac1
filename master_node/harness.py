"""The in-process co-simulation harness: local participants, a master algorithm, the outputs.

Writes, into the run directory:

- ``timeseries.npy``: the format of ``cosim mono`` (``cosim.timeseries``), one row per macro step;
- ``iterations.npy``: per macro step the iterations, convergence flag, the final residual of each
  coupling signal (max |change| / tolerance, <= 1 is converged) and the interface work each
  side saw (``work_robot_J``, ``work_workpiece_J``; their difference is the energy residual).
"""

from __future__ import annotations

import importlib
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cosim import __version__, algorithms
from cosim.participant import Participant
from cosim.scenario import Scenario
from cosim.timeseries import INDEX, NAMES, TimeSeriesWriter

# Which class implements each role; a scenario-level choice later (swap the robot model).
PARTICIPANTS = {
    "robot": "robot_node.participant:RobotParticipant",
    "workpiece": "workpiece_node.participant:WorkpieceParticipant",
}


def participant_class(role: str) -> type[Participant]:
    module, _, cls = PARTICIPANTS[role].partition(":")
    return getattr(importlib.import_module(module), cls)  # type: ignore[no-any-return]


def load_participant(role: str, sc: Scenario) -> Participant:
    return participant_class(role).from_scenario(sc)  # type: ignore[attr-defined,no-any-return]


@dataclass
class RunResult:
    macro_steps: int
    wall_s: float
    mean_iterations: float
    max_iterations: int
    not_converged: int
    energy_residual_J: float
    counters: dict[str, dict[str, int]]  # participant -> Participant.counters() at the end


def chip_search_misses(counters: dict[str, dict[str, int] | None]) -> int | None:
    """The run's chip-search misses from its participants' counters; None if one did not say."""
    if any(c is None for c in counters.values()):
        return None
    return sum(c.get("chip_search_misses", 0) for c in counters.values() if c is not None)


def summary(sc: Scenario, result: RunResult, kind: str) -> dict:
    c = sc["cosim"]
    return {
        "kind": kind,
        "scenario": sc.name,
        "scenario_file": sc.source,
        "overrides": sc.overrides,
        "version": __version__,
        "scheme": c["scheme"],
        "first": c["first"],
        "extrapolation": c["extrapolation"],
        "acceleration": c["acceleration"],
        "micro_step_s": sc.micro_step,
        "macro_step_s": sc.macro_step,
        "duration_s": sc.duration,
        "rows": result.macro_steps + 1,
        "wall_time_s": round(result.wall_s, 4),
        "mean_iterations": result.mean_iterations,
        "max_iterations": result.max_iterations,
        "not_converged_steps": result.not_converged,
        "energy_residual_J": result.energy_residual_J,
        "chip_search_misses": chip_search_misses(dict(result.counters)),
        "counters": result.counters,
        "timeseries": "timeseries.npy",
        "iterations": "iterations.npy",
    }


def iteration_dtype(master: algorithms.Master) -> np.dtype:
    fields = [("t_s", "<f8"), ("iterations", "<f8"), ("converged", "<f8")]
    for p in (master.first, master.second):
        fields += [(f"residual_{p.name}_{port.name}", "<f8") for port in p.outputs]
    fields += [("work_robot_J", "<f8"), ("work_workpiece_J", "<f8")]
    return np.dtype(fields)


def run(sc: Scenario, out_dir: str | Path, progress: Callable[[int, int], None] | None = None,
        participants: tuple[Participant, Participant] | None = None, chunk: int = 4096,
        started: Callable[[algorithms.Master], None] | None = None,
        after_step: Callable[[int], None] | None = None) -> RunResult:
    """``started(master)`` once every participant has its outputs at t = 0; ``after_step(n)``
    after each accepted macro step, ``n`` of them done (the distributed master grants from it)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    robot, workpiece = participants or (load_participant("robot", sc), load_participant("workpiece", sc))
    master = algorithms.make(robot, workpiece, algorithms.CouplingConfig.from_scenario(sc))
    master.initialize()
    if started is not None:
        started(master)
    total = sc.n_macro
    it_dtype = iteration_dtype(master)
    cols = {p.name: np.array([INDEX[c] for c in p.columns]) for p in (robot, workpiece)}
    obs = {p.name: np.zeros(len(p.columns)) for p in (robot, workpiece)}
    rows = np.zeros((chunk, len(NAMES)))
    its = np.zeros((chunk, len(it_dtype.names or ())))
    n_res = its.shape[1] - 5
    sum_it = 0
    max_it = 0
    energy = 0.0

    observers = [(p, obs[p.name], cols[p.name]) for p in (robot, workpiece)]

    def fill(i: int, t: float) -> None:
        row = rows[i]
        row[0] = t
        for p, values, idx in observers:
            p.observe(values)
            row[idx] = values

    start = time.perf_counter()
    with TimeSeriesWriter(out / "timeseries.npy", total + 1) as ts, \
            TimeSeriesWriter(out / "iterations.npy", total, it_dtype) as itw, warnings.catch_warnings():
        warnings.simplefilter("ignore", algorithms.ConvergenceWarning)  # counted and reported instead
        fill(0, 0.0)
        ts.write(rows[:1])
        done = 0
        while done < total:
            n = min(chunk, total - done)
            for i in range(n):
                try:
                    stats = master.advance()
                except algorithms.CouplingError:
                    # keep every step computed so far on disk, then let the caller report it
                    ts.write(rows[:i])
                    itw.write(its[:i])
                    raise
                t = master.step * robot.micro_step
                fill(i, t)
                w_r = robot.interface_work()
                w_w = workpiece.interface_work()
                energy += w_r - w_w
                its[i, 0] = t
                its[i, 1] = stats.iterations
                its[i, 2] = stats.converged
                its[i, 3:3 + n_res] = stats.residual
                its[i, -2] = w_r
                its[i, -1] = w_w
                sum_it += stats.iterations
                max_it = max(max_it, stats.iterations)
                if after_step is not None:
                    after_step(done + i + 1)
            ts.write(rows[:n])
            itw.write(its[:n])
            done += n
            if progress is not None:
                progress(done, total)
    wall = time.perf_counter() - start
    counters = {p.name: p.counters() for p in (robot, workpiece)}
    for p in (robot, workpiece):
        p.close()
    return RunResult(total, wall, sum_it / max(total, 1), max_it, master.not_converged, energy, counters)
