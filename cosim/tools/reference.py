"""``cosim reference``: a converged reference, whose own error is estimated, for ``cosim compare``.

``cosim mono`` at micro step ``dt`` is the reference a co-simulation converges to when it iterates
every macro step at that ``dt`` (the coupling error), but it carries its own discretisation error.
This module runs mono at ``dt, dt / r, ..., dt / r^(n-1)`` (every level written on the grid of
``dt``), and per time-series column on that common grid, from the last three levels A0, A1, A2:

- the observed order ``log(|A0 - A1| / |A1 - A2|) / log r`` (RMS norms over the run), reported;
- the Richardson extrapolation at the integrator's order 2, ``R = A2 - (A1 - A2) / (r^2 - 1)``,
  written as ``timeseries.npy`` (usable as the REFERENCE of ``cosim compare``);
- the estimated error of every level, ``A_i - R`` (eqs. 1-3), and of ``R`` itself: the change of
  the extrapolation when it is made one level coarser, ``R - R01``, ``R01 = A1 - (A0 - A1) / (r^2 - 1)``.

Why order 2 and not the observed one: the tool deflection and the forces converge at 2.0, but the
displacements (q1 .. q9) do not look asymptotic at any affordable step (observed 0.4 to 2.8 from
one triple of levels to the next): their error is dominated by where the samples fall against the
tooth entries and exits, which varies with the step without a trend. At order 2 the extrapolation is
never worse than at the observed one, and ``R - R01`` bounded the error of ``R`` against a 32 times
finer run in every triple tried (``python bench/bench_accuracy.py --only-levels``).

The sampling beat: at 1e-5 s the paper's spindle turns in 533.33 samples, so where the samples fall
on the tooth path repeats every 3 revolutions. Levels with whole samples per revolution (ratio 3:
1600 and 4800) are no more accurate than their neighbours (at 1e-5/9 s q1 is 2.5 times further from
the finest run than at 1e-5/8 s), so the default ratio is 2 and the bench shows both.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cosim import timeseries
from cosim.rundir import write_json, write_run_dir
from cosim.scenario import Scenario
from cosim.tools import metrics, monolithic

RATIO = 2
LEVELS = 4  # dt .. dt/8: the extrapolation from dt/2, dt/4, dt/8; dt is the scenario's own mono
# columns taken from the finest level as they are: time, and the spindle angle (exact in every
# level, and wrapped to [0, 2 pi), which an extrapolation would unwrap)
EXACT = ("t_s", "spindle_angle_rad")
ORDER = 2.0  # Newmark average acceleration


def samples_per_revolution(sc: Scenario, dt: float) -> float:
    return 60.0 / sc["cutting"]["spindle_speed_rpm"] / dt


def _whole(x: float) -> bool:
    return abs(x - round(x)) <= 1e-6 * max(1.0, abs(x))


def sampling(sc: Scenario, dt: float) -> dict[str, Any]:
    """Samples per revolution and per tooth period (the mean one, pitch_deg permitting) at ``dt``,
    and the repeat frequency of where the samples fall on the tooth path (0 if whole)."""
    rev = samples_per_revolution(sc, dt)
    teeth = int(sc["tool"]["flutes"])
    f_rev = sc["cutting"]["spindle_speed_rpm"] / 60.0
    frac = rev - math.floor(rev)
    # the pattern of sample phases repeats after q revolutions, q the denominator of frac
    q = 1
    while q <= 1000 and not _whole(frac * q):
        q += 1
    return {"micro_step_s": dt, "samples_per_revolution": rev, "whole_revolution": _whole(rev),
            "samples_per_tooth_period": rev / teeth, "whole_tooth_period": _whole(rev / teeth),
            "pattern_repeat_revolutions": q if q <= 1000 else None,
            "pattern_repeat_hz": 0.0 if q == 1 else (f_rev / q if q <= 1000 else None)}


@dataclass
class Level:
    dt: float
    stride: int
    dir: Path
    misses: int
    compute_s: float
    wall_s: float


def level_scenario(sc: Scenario, dt: float, stride: int) -> Scenario:
    """The scenario at micro step ``dt`` = its own over ``stride``, for ``stride`` times its steps
    (its duration rounded to whole steps of its own micro step, as every run does)."""
    sets = [f"scenario.micro_step_s={dt!r}", f"cosim.macro_step_s={dt!r}",
            f"scenario.duration_s={sc.n_steps * sc.micro_step!r}"]
    per_rev = int(sc["scenario"].get("micro_steps_per_revolution", 0))
    if per_rev:
        sets.append(f"scenario.micro_steps_per_revolution={per_rev * stride}")
    return sc.with_overrides(sets)


def _run_level(sc: Scenario, dt: float, stride: int, out: Path) -> Level:
    lsc = level_scenario(sc, dt, stride)
    write_run_dir(out, lsc)
    result = monolithic.run(lsc, out, stride=stride)
    write_json(out / "summary.json", {
        "kind": "monolithic", "scenario": sc.name, "micro_step_s": dt, "duration_s": lsc.duration,
        "grid_step_s": dt * stride, "rows": result.rows, "wall_time_s": round(result.wall_s, 4),
        "compute_s": round(result.compute_s, 4), "peak_abs": result.peaks,
        "chip_search_misses": result.search_misses, "timeseries": "timeseries.npy"})
    return Level(dt, stride, out, result.search_misses, result.compute_s, result.wall_s)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x * x))) if len(x) else 0.0


def observed_order(c0: np.ndarray, c1: np.ndarray, c2: np.ndarray, ratio: int) -> float | None:
    """From three levels of one column (None where the last two agree exactly)."""
    n01, n12 = _rms((c0 - c1)[1:]), _rms((c1 - c2)[1:])
    return None if n01 == 0.0 or n12 == 0.0 else math.log(n01 / n12) / math.log(ratio)


def extrapolate(levels: list[np.ndarray], ratio: int) -> tuple[np.ndarray, np.ndarray, dict[str, float | None]]:
    """Richardson extrapolation at order 2 per column of structured series on one grid (coarsest
    first; the last three are used). Returns the extrapolated series, ``R - R01`` (the estimate of
    its own error) and the observed order per column."""
    a0, a1, a2 = levels[-3:]
    out = np.empty(len(a2), dtype=timeseries.DTYPE)
    err = np.zeros(len(a2), dtype=timeseries.DTYPE)
    orders: dict[str, float | None] = {}
    k = ratio**ORDER - 1.0
    for name in timeseries.NAMES:
        if name in EXACT:
            out[name] = a2[name]
            continue
        c0, c1, c2 = (np.asarray(a[name]) for a in (a0, a1, a2))
        orders[name] = observed_order(c0, c1, c2, ratio)
        out[name] = c2 - (c1 - c2) / k
        err[name] = out[name] - (c1 - (c0 - c1) / k)
    return out, err, orders


def converged(sc: Scenario, out: Path, n_levels: int = LEVELS, ratio: int = RATIO, jobs: int | None = None,
              progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Run the levels, extrapolate, write ``out`` (see the module docstring); the summary."""
    if n_levels < 3:
        raise ValueError(f"levels = {n_levels}: expected at least 3 (the order needs three)")
    r = ratio
    dt0 = sc.micro_step
    write_run_dir(out, sc)
    start = time.perf_counter()
    specs = [(dt0 / r**i, r**i, out / "levels" / f"L{i}_dt{dt0 / r**i:.4g}") for i in range(n_levels)]
    done: list[Level] = []

    def one(spec: tuple[float, int, Path]) -> Level:
        level = _run_level(sc, *spec)
        done.append(level)
        if progress is not None:
            progress(len(done), n_levels)
        return level

    # the kernel releases the GIL: levels run side by side, the finest (the longest) first
    with ThreadPoolExecutor(jobs or min(n_levels, os.cpu_count() or 1)) as pool:
        levels = list(reversed(list(pool.map(one, reversed(specs)))))
    series = [timeseries.read(lv.dir) for lv in levels]
    n = min(len(s) for s in series)
    series = [s[:n] for s in series]
    ref, ref_err, orders = extrapolate(series, r)
    with timeseries.TimeSeriesWriter(out / timeseries.FILENAME, n) as w:
        w.write(ref)
    wall = time.perf_counter() - start
    observed = {q: orders.get(q) for q in timeseries.DOFS}
    summary: dict[str, Any] = {
        "kind": "converged-reference",
        "scenario": sc.name,
        "scenario_file": sc.source,
        "overrides": sc.overrides,
        "micro_step_s": dt0,
        "grid_step_s": dt0,
        "duration_s": sc.duration,
        "rows": n,
        "ratio": r,
        "method": f"Richardson extrapolation at order {ORDER:g} of cosim mono at the last three of {n_levels} micro "
                  f"steps (ratio {r}); error of the reference: the change when extrapolated one level coarser",
        "levels": [{"micro_step_s": lv.dt, "dir": str(lv.dir.relative_to(out)), "chip_search_misses": lv.misses,
                    "compute_s": round(lv.compute_s, 3), "wall_time_s": round(lv.wall_s, 3),
                    **{k: v for k, v in sampling(sc, lv.dt).items() if k != "micro_step_s"},
                    "estimated_error": metrics.indicators(metrics.dof_error(s, ref))}
                   for lv, s in zip(levels, series, strict=True)],
        "observed_order": observed,
        "observed_order_all_columns": orders,
        "estimated_error": metrics.indicators(metrics.dof_error(ref_err, np.zeros_like(ref_err))),
        "chip_search_misses": sum(lv.misses for lv in levels),
        "wall_time_s": round(wall, 3),
        "compute_s": round(sum(lv.compute_s for lv in levels), 3),
        "timeseries": timeseries.FILENAME,
    }
    write_json(out / "summary.json", summary)
    return summary


def table(summary: dict[str, Any]) -> str:
    """One markdown table: per dof, the observed order and the RMS error (eq. 3) of every level and
    of the reference."""
    levels = summary["levels"]
    head = "| dof | order | " + " | ".join(f"RMSE at {lv['micro_step_s']:.4g} s [m]" for lv in levels) + \
        " | RMSE of the reference [m] |"
    lines = [head, "|" + "---|" * (3 + len(levels))]
    for q in timeseries.DOFS:
        p = summary["observed_order"][q]
        if p is None:
            continue  # a column every level has alike (the commanded base, an idle axis)
        cells = " | ".join(f"{lv['estimated_error']['rmse_m'][q]:.2e}" for lv in levels)
        lines.append(f"| {q[:-2]} | {p:.2f} | {cells} | {summary['estimated_error']['rmse_m'][q]:.2e} |")
    mte = " | ".join(f"{lv['estimated_error']['mean_total_abs_error_m']:.2e}" for lv in levels)
    lines.append(f"| eq. 2 abs | | {mte} | {summary['estimated_error']['mean_total_abs_error_m']:.2e} |")
    orders = summary["observed_order_all_columns"]
    other = [f"{c} {orders[c]:.2f}" for c in ("tip_x_m", "tip_y_m", "fcut_x_N", "fcut_y_N") if orders.get(c) is not None]
    if other:
        lines += ["", "observed order of the tool deflection and cutting force: " + ", ".join(other)]
    return "\n".join(lines)
