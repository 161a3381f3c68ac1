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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cosim import __version__, algorithms, interrupts, timeseries
from cosim.coupling import Wiring, WiringError
from cosim.participant import Participant
from cosim.scenario import Scenario
from cosim.timeseries import TimeSeriesWriter
from master_node.roles import PARTICIPANTS as PARTICIPANTS  # also the master's name for them

FLUSH_S = 1.0  # at most this long between two writes of rows: what a kill -9 can lose


def participant_class(role: str) -> type[Participant]:
    module, _, name = PARTICIPANTS[role].partition(":")
    cls = getattr(importlib.import_module(module), name)
    if not (isinstance(cls, type) and issubclass(cls, Participant)):
        raise TypeError(f"{PARTICIPANTS[role]} (role {role}): expected a cosim.participant.Participant subclass")
    return cls


def work_sign(role: str) -> float:
    """The sign the role's interface work counts with in the energy residual (its model's
    ``Participant.work_sign``; +1, the default, for a name no model implements)."""
    return participant_class(role).work_sign if role in PARTICIPANTS else Participant.work_sign


def load_participant(role: str, sc: Scenario) -> Participant:
    """The role's native model, or the FMU its scenario section names (cosim.fmu)."""
    from cosim.fmu import factory

    return factory(participant_class(role))(sc)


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


@dataclass
class Tally:
    """What a run has computed and written so far: its result whenever and however it ends
    (``macro_steps`` counts the steps on disk)."""

    macro_steps: int = 0
    start: float = 0.0
    sum_iterations: int = 0
    max_iterations: int = 0
    not_converged: int = 0
    energy: float = 0.0
    counters: dict[str, dict[str, int]] = field(default_factory=dict)  # participant -> its counters, at the end

    def result(self) -> RunResult:
        wall = time.perf_counter() - self.start if self.start else 0.0
        return RunResult(self.macro_steps, wall, self.sum_iterations / max(self.macro_steps, 1), self.max_iterations,
                         self.not_converged, self.energy, self.counters)


def summary(sc: Scenario, result: RunResult, kind: str) -> dict:
    c = sc["cosim"]
    return {
        "kind": kind,
        "scenario": sc.name,
        "scenario_file": sc.source,
        "overrides": sc.overrides,
        "version": __version__,
        "scheme": c["scheme"],
        "participants": sc.participants,
        "order": sc.order,
        "first": sc.order[0],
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
    for p in master.order:
        fields += [(f"residual_{p.name}_{port.name}", "<f8") for port in p.outputs]
    fields += [(f"work_{p.name}_J", "<f8") for p in master.participants]
    return np.dtype(fields)


def run(sc: Scenario, out_dir: str | Path, progress: Callable[[int, int], None] | None = None,
        participants: Sequence[Participant] | None = None, chunk: int = 4096,
        started: Callable[[algorithms.Master], None] | None = None,
        after_step: Callable[[int], None] | None = None, tally: Tally | None = None,
        flush_s: float = FLUSH_S) -> RunResult:
    """``started(master)`` once every participant has its outputs at t = 0; ``after_step(n)``
    after each accepted macro step, ``n`` of them done (the distributed master grants from it).

    Rows go to disk every ``chunk`` steps or ``flush_s`` seconds, whichever comes first, and
    whatever stops the run (an exception, a signal, a full disk) the steps computed before it
    are written first (as far as the disk takes them); ``tally`` then holds what is on disk."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tally = tally if tally is not None else Tally()
    members = list(participants) if participants is not None else [load_participant(n, sc) for n in sc.participants]
    try:
        wiring = Wiring.declared(members, sc.connections)
    except WiringError as exc:
        raise algorithms.CouplingError(str(exc)) from None
    master = algorithms.make(members, algorithms.CouplingConfig.from_scenario(sc), wiring)
    master.initialize()
    if started is not None:
        started(master)
    total = sc.n_macro
    it_dtype = iteration_dtype(master)
    ts_dtype = timeseries.dtype_with([c for p in members for c in p.columns])
    index = {name: i for i, name in enumerate(ts_dtype.names or ())}
    cols = {p.name: np.array([index[c] for c in p.columns], dtype=np.int64) for p in members}
    obs = {p.name: np.zeros(len(p.columns)) for p in members}
    rows = np.zeros((chunk, len(index)))
    its = np.zeros((chunk, len(it_dtype.names or ())))
    n_res = master.n_ports
    signs = [p.work_sign for p in members]
    pending = Tally()  # the steps in the buffer, added to ``tally`` once on disk
    broken: list[bool] = []  # a write failed: the files end there

    observers = [(p, obs[p.name], cols[p.name]) for p in members]

    def fill(i: int, t: float) -> None:
        row = rows[i]
        row[0] = t
        for p, values, idx in observers:
            p.observe(values)
            row[idx] = values

    tally.start = time.perf_counter()
    with TimeSeriesWriter(out / "timeseries.npy", total + 1, ts_dtype) as ts, \
            TimeSeriesWriter(out / "iterations.npy", total, it_dtype) as itw, warnings.catch_warnings():
        warnings.simplefilter("ignore", algorithms.ConvergenceWarning)  # counted and reported instead

        def flush(n: int) -> None:
            with interrupts.deferred():  # a signal during the write is raised after it
                try:
                    ts.write(rows[:n])
                    itw.write(its[:n])
                except OSError:
                    broken.append(True)
                    steps = min(ts.written - 1, itw.written)  # the steps both files hold
                    ts.truncate(steps + 1)
                    itw.truncate(steps)
                    tally.macro_steps = max(steps, 0)
                    raise
                tally.macro_steps += n
                tally.sum_iterations += pending.sum_iterations
                tally.max_iterations = max(tally.max_iterations, pending.max_iterations)
                tally.not_converged += pending.not_converged
                tally.energy += pending.energy
                pending.sum_iterations = pending.max_iterations = pending.not_converged = 0
                pending.energy = 0.0

        fill(0, 0.0)
        with interrupts.deferred():
            ts.write(rows[:1])
        n = 0  # complete rows in the buffer
        last = time.perf_counter()
        try:
            for done in range(1, total + 1):
                stats = master.advance()
                t = master.step * master.micro_step
                fill(n, t)
                its[n, 0] = t
                its[n, 1] = stats.iterations
                its[n, 2] = stats.converged
                its[n, 3:3 + n_res] = stats.residual
                energy = 0.0
                for j, p in enumerate(members):
                    w = p.interface_work()
                    its[n, 3 + n_res + j] = w
                    energy += w if signs[j] > 0 else -w
                pending.energy += energy
                pending.sum_iterations += stats.iterations
                pending.max_iterations = max(pending.max_iterations, stats.iterations)
                pending.not_converged += not stats.converged
                n += 1
                if n == chunk or (n % 64 == 0 and time.perf_counter() - last > flush_s):
                    # n back to 0 before the write: a signal deferred during it is raised at its end,
                    # and the handler below must not write those rows a second time
                    full, n = n, 0
                    flush(full)
                    last = time.perf_counter()
                    if progress is not None:
                        progress(done, total)
                if after_step is not None:
                    after_step(done)
        except BaseException:
            # a step half taken is not in the buffer (n counts complete rows): keep the rest
            if n and not broken:
                flush(n)
            raise
        flush(n)
        if progress is not None:
            progress(total, total)
    tally.counters = {p.name: p.counters() for p in members}
    for p in members:
        p.close()
    return tally.result()
