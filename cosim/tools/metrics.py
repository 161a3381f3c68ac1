"""Accuracy indicators of a co-simulation against a reference run (paper, eqs. 1-3) and the
interface energy residual the paper left out.

- eq. 1, per dof k: ``e_k(t) = q_k^CS(t) - q_k^ref(t)``; reported as its maximum |e_k|;
- eq. 2, mean total error: ``sum_t sum_k e_k(t) / N_inc`` (signed, as the paper defines it), and
  beside it the absolute variant ``sum_t sum_k |e_k(t)| / N_inc``;
- eq. 3, ``RMSE_k = sqrt(sum_t e_k(t)^2 / N_inc)``;
- energy residual: sum over the macro steps of (work of the coupling force on the robot) minus
  (work of the coupling force along the robot's motion as the workpiece side saw it); zero for a
  monolithic run, where both sides see the same force and velocity. The signed sum cancels
  between steps, so the sum of the per-step absolute values is given beside it.

The sums run over the N_inc = (t_f - t_0) / h instants t_0 + h ... t_f of the coarser run; the
finer run is sampled there, which requires its grid to contain the coarser one exactly.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cosim import timeseries
from cosim.scenario import _REQUIRED as REQUIRED
from cosim.scenario import SPEC


class CompareError(ValueError):
    """Two runs that cannot be compared: one line, exit code 2."""


PHYSICS_SECTIONS = ("robot", "tool", "workpiece", "cutting", "trajectory")
CONVERGED = "converged-reference"  # summary kind of cosim reference
SPLIT = ("coupling", "discretisation", "total")


@dataclass
class Run:
    path: Path
    summary: dict[str, Any]
    scenario: dict[str, Any]
    series: np.ndarray

    @staticmethod
    def open(path: str | Path) -> Run:
        p = Path(path)
        if p.is_file():
            from cosim.tools.recording import RecordingError
            from cosim.tools.runlog import read_series

            try:
                series, summary, scenario = read_series(p)
            except RecordingError as exc:
                raise CompareError(str(exc)) from None
            return Run(p, summary, scenario, series)
        if not p.is_dir():
            raise CompareError(f"{p}: not a run directory or MCAP recording (compare reads the directories "
                               "cosim mono, run and launch write, and their run.mcap)")
        try:
            summary = json.loads((p / "summary.json").read_text())
            scenario = json.loads((p / "scenario.json").read_text())
            series = timeseries.read(p)
        except FileNotFoundError as exc:
            raise CompareError(f"{p}: not a run directory (missing {Path(exc.filename).name})") from None
        except ValueError as exc:
            raise CompareError(f"{p}: unreadable run ({exc})") from None
        return Run(p, summary, scenario, series)

    @property
    def step(self) -> float:
        t = self.series["t_s"]
        return float(t[1] - t[0]) if len(t) > 1 else 0.0


def _aligned(*runs: Run) -> list[np.ndarray]:
    """Rows of every run at the instants of the coarsest grid."""
    coarse = max(runs, key=lambda r: r.step)
    tc = coarse.series["t_s"]
    out = []
    for fine in runs:
        ratio = coarse.step / fine.step if fine.step > 0 else 0.0
        k = int(round(ratio))
        tf = fine.series["t_s"]
        if k < 1 or abs(ratio - k) > 1e-9 * ratio or len(tf) < (len(tc) - 1) * k + 1 or \
                not np.allclose(tf[: (len(tc) - 1) * k + 1 : k], tc, rtol=0, atol=1e-9 * max(coarse.step, 1e-300)):
            raise CompareError(f"time grids do not match: {coarse.path} has {len(tc)} rows every {coarse.step:g} s, "
                               f"{fine.path} has {len(tf)} rows every {fine.step:g} s (expected one grid inside the "
                               "other)")
        out.append(fine.series[: (len(tc) - 1) * k + 1 : k])
    return out


def _check_scenarios(a: Run, b: Run) -> None:
    # a converged reference stands for every micro step (it is their limit)
    converged = CONVERGED in (a.summary.get("kind"), b.summary.get("kind"))
    # the fixture's values are physics only under a workpiece mounted on it
    mounted = "fixture" in (a.scenario.get("workpiece", {}).get("mount"), b.scenario.get("workpiece", {}).get("mount"))
    for section in PHYSICS_SECTIONS + (("fixture",) if mounted else ()) + ("scenario",):
        sa, sb = dict(a.scenario.get(section, {})), dict(b.scenario.get(section, {}))
        # a key added since one of the runs was made has its default there
        for key, spec in SPEC.get(section, {}).items():
            if spec.default is not REQUIRED:
                sa.setdefault(key, spec.default)
                sb.setdefault(key, spec.default)
        # which implementation stands in a role (an FMU, cosim.fmu) is what a comparison measures
        sa.pop("fmu", None)
        sb.pop("fmu", None)
        if section == "scenario":
            steps = ("micro_step_s", "micro_steps_per_revolution") if converged else ()
            for key in ("name", "description", *steps):
                sa.pop(key, None)
                sb.pop(key, None)
        if sa != sb:
            keys = sorted(k for k in set(sa) | set(sb) if sa.get(k) != sb.get(k))
            key = keys[0]
            raise CompareError(f"scenarios differ: {section}.{key} = {sa.get(key)!r} in {a.path}, "
                               f"{sb.get(key)!r} in {b.path}")


def indicators(err: np.ndarray) -> dict[str, Any]:
    """Eqs. 1-3 of an error ``err[k, i]`` (dof k of ``timeseries.DOFS``, the N_inc instants i)."""
    n_inc = err.shape[1]
    return {
        "rmse_m": {q: float(np.sqrt(np.mean(e * e))) for q, e in zip(timeseries.DOFS, err, strict=True)},
        "max_abs_error_m": {q: float(np.abs(e).max()) for q, e in zip(timeseries.DOFS, err, strict=True)},
        "mean_total_error_m": float(err.sum() / n_inc),
        "mean_total_abs_error_m": float(np.abs(err).sum() / n_inc),
    }


def dof_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a - b`` per dof at the N_inc instants after t_0 (rows already on one grid)."""
    return np.stack([a[q] - b[q] for q in timeseries.DOFS])[:, 1:]


def compare(run_a: str | Path, run_b: str | Path) -> dict[str, Any]:
    """Indicators of run A (co-simulation) against run B (reference)."""
    a, b = Run.open(run_a), Run.open(run_b)
    _check_scenarios(a, b)
    ra, rb = _aligned(a, b)
    err = dof_error(ra, rb)
    result: dict[str, Any] = {
        "run": str(a.path),
        "reference": str(b.path),
        "macro_step_s": a.summary.get("macro_step_s", a.step),
        "scheme": a.summary.get("scheme", a.summary.get("kind")),
        "n_inc": err.shape[1],
        **indicators(err),
        "energy_residual_J": float(a.summary.get("energy_residual_J", 0.0)) - float(b.summary.get("energy_residual_J", 0.0)),
        "energy_residual_abs_J": energy_residual_abs(a.path),
        "mean_iterations": a.summary.get("mean_iterations"),
    }
    return result


def step_energy_residual(its: np.ndarray) -> np.ndarray:
    """Per macro step, the signed sum of every participant's interface work (``work_<name>_J``
    under its class's ``Participant.work_sign``: robot - workpiece for the paper's pair, robot +
    fixture - workpiece on a fixture; a participant that is none of the known models counts +,
    the interface's default)."""
    from master_node import harness

    total = np.zeros(len(its))
    for name in its.dtype.names or ():
        if name.startswith("work_") and name.endswith("_J"):
            column = np.asarray(its[name])
            total = total + column if harness.work_sign(name[len("work_"):-len("_J")]) > 0 else total - column
    return total


def energy_residual_abs(run_dir: Path) -> float | None:
    """Sum over the macro steps of |the interface work's signed sum over the participants| (the
    signed total cancels between steps); None without the run's iterations.npy (mono, a recording)."""
    try:
        its = np.load(run_dir / "iterations.npy", mmap_mode="r") if run_dir.is_dir() else None
    except (OSError, ValueError):
        return None
    if its is None or "work_robot_J" not in (its.dtype.names or ()):
        return None
    return float(np.abs(step_energy_residual(its)).sum())


def split(run: str | Path, reference: str | Path, converged: str | Path) -> dict[str, Any]:
    """:func:`compare` of ``run`` against ``reference`` (mono at the run's micro step: the coupling
    error), plus ``split``: per indicator the coupling error, the discretisation error of that mono
    (against ``converged``, cosim reference) and the total error (run against ``converged``), all
    on the run's instants, so that the signed errors add up: total = coupling + discretisation."""
    result = compare(run, reference)
    a, b, c = Run.open(run), Run.open(reference), Run.open(converged)
    if c.summary.get("kind") != CONVERGED:
        raise CompareError(f"{c.path}: not a converged reference (summary kind {c.summary.get('kind')!r}; "
                           "expected the output of cosim reference)")
    _check_scenarios(b, c)
    ra, rb, rc = _aligned(a, b, c)
    result["converged"] = str(c.path)
    result["converged_error"] = c.summary.get("estimated_error")
    result["split"] = {"coupling": indicators(dof_error(ra, rb)), "discretisation": indicators(dof_error(rb, rc)),
                       "total": indicators(dof_error(ra, rc))}
    return result


def markdown(result: dict[str, Any]) -> str:
    lines = [
        f"Run `{result['run']}` against `{result['reference']}` ({result['n_inc']} instants, "
        f"h = {result['macro_step_s']:g} s, scheme {result['scheme']})",
        "",
        "| dof | RMSE (eq. 3) [m] | max abs error (eq. 1) [m] |",
        "|---|---|---|",
    ]
    for q in timeseries.DOFS:
        lines.append(f"| {q[:-2]} | {result['rmse_m'][q]:.3e} | {result['max_abs_error_m'][q]:.3e} |")
    lines += [
        "",
        "| indicator | value |",
        "|---|---|",
        f"| mean total error, signed (eq. 2) [m] | {result['mean_total_error_m']:.3e} |",
        f"| mean total error, absolute [m] | {result['mean_total_abs_error_m']:.3e} |",
        f"| interface energy residual, signed sum over the steps [J] | {result['energy_residual_J']:.3e} |",
    ]
    if result.get("energy_residual_abs_J") is not None:
        lines.append(f"| interface energy residual, sum of per-step absolute values [J] | "
                     f"{result['energy_residual_abs_J']:.3e} |")
    if result.get("mean_iterations") is not None:
        lines.append(f"| mean iterations per macro step | {result['mean_iterations']:.3f} |")
    if "split" in result:
        lines += ["", split_markdown(result)]
    return "\n".join(lines)


def split_markdown(result: dict[str, Any]) -> str:
    """The error split as one table: per dof RMSE (eq. 3) and max |e| (eq. 1), then eq. 2."""
    sp, ref = result["split"], result.get("converged_error") or {}
    lines = [f"Error split against the converged reference `{result['converged']}` (coupling: the run against "
             "`" + result["reference"] + "`; discretisation: that reference against the converged one; total: the run "
             "against the converged one)", "",
             "| dof | coupling RMSE [m] | discretisation RMSE [m] | total RMSE [m] | coupling max [m] | "
             "discretisation max [m] | total max [m] | converged reference's own RMSE [m] |",
             "|---|---|---|---|---|---|---|---|"]
    for q in timeseries.DOFS:
        own = ref.get("rmse_m", {}).get(q)
        lines.append(f"| {q[:-2]} | " + " | ".join(f"{sp[s]['rmse_m'][q]:.3e}" for s in SPLIT) + " | " +
                     " | ".join(f"{sp[s]['max_abs_error_m'][q]:.3e}" for s in SPLIT) +
                     f" | {'-' if own is None else f'{own:.1e}'} |")
    for key, label in (("mean_total_error_m", "eq. 2 signed"), ("mean_total_abs_error_m", "eq. 2 absolute")):
        own = ref.get(key)
        lines.append(f"| {label} | " + " | ".join(f"{sp[s][key]:.3e}" for s in SPLIT) + " | | | | " +
                     f"{'-' if own is None else f'{own:.1e}'} |")
    return "\n".join(lines)
