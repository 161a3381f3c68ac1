"""``cosim report``: a sweep directory (``cosim sweep``) turned into the paper's figures and tables.

Pure functions build matplotlib ``Figure`` objects from run data (Agg canvas, no display, no
pyplot state); :func:`write_report` writes ``report.md`` and ``figures/*.png`` (file names name
the paper figure: ``fig04_workpiece_xy.png`` ...). All text that states a result is generated
from the data, including where our Fig. 12 departs from the paper's and which model choices the
paper leaves open may explain it.

Bad input (no ``sweep.json``, a missing run directory, a truncated ``.npy``) is reported as one
line naming the path and what was expected (:class:`ReportError`); what can still be written is
written, and the problems are listed at the end of ``report.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from cosim import timeseries
from cosim.scenario import Scenario
from robot_node.model import T_RAMP, T_V, RobotParams
from workpiece_node.cutting import CutParams
from workpiece_node.model import WorkpieceParams

# The paper's numbers (Dantinne et al., "Performance and efficiency of co-simulation for milling
# operations in robotic machining"): sec. 4, Table 2 (h = 1e-5 s against the monolithic model at
# 1e-5 s) and the text around Fig. 12 and the wall times. The paper prints no values for Fig. 12
# itself; its one number on that curve is Table 2's mean total error at h = 1e-5 s, and the rest is
# what sec. 4 says of the curve.
PAPER: dict[str, Any] = {
    "table2_h_s": 1e-5,
    "table2_m": {"q1_m": 8.7e-10, "q2_m": 2.3e-9, "q7_m": 1.6e-6, "q8_m": 7.2e-7, "mte": 7.9e-7},
    "fig12_points_m": {1e-5: 7.9e-7},  # (h [s], mean total error [m]): Table 2
    "fig12_text": (
        "the error increases with h",
        "under h = 1e-4 s the error does not seem to evolve substantially",
        "above h = 1e-3 s the evolution becomes erratic",
        "for some values of h the coupled solver cannot process the entire simulation",
    ),
    "wall_h_s": 1e-4,
    "wall_span_s": 5.0,  # the paper's timings are of the whole 5 s operation
    "wall_cosim_s": 26.26,
    "wall_mono_s": 13.48,
    "wall_cpu": "Intel Core i9-9900",
}

TABLE2_ROWS = (("q1_m", "RMSE_1, robot x (eq. 3)"), ("q2_m", "RMSE_2, robot y (eq. 3)"),
               ("q7_m", "RMSE_7, workpiece x (eq. 3)"), ("q8_m", "RMSE_8, workpiece y (eq. 3)"),
               ("mte", "mean total error (eq. 2)"))
ERROR_FIGURES = (("fig08_error_workpiece_x", "q7_m", "workpiece", "x", 8),
                 ("fig09_error_workpiece_y", "q8_m", "workpiece", "y", 9),
                 ("fig10_error_robot_x", "q1_m", "robot", "x", 10),
                 ("fig11_error_robot_y", "q2_m", "robot", "y", 11))
ENVELOPE_S = 5e-3  # window of the max |error| envelope in Figs. 8-11 (b)
PLOT_POINTS = 4000  # min/max pairs per line after decimation (the full series is 500 001 rows)
SCHEME_COLORS = {"jacobi": "tab:blue", "gauss-seidel": "tab:green", "iterative": "tab:orange"}


class ReportError(ValueError):
    """Input the report cannot use: one line naming the path and what was expected; exit code 2."""


@dataclass
class Case:
    """One entry of ``sweep.json`` with what its run directory holds."""

    scheme: str
    h: float
    status: str
    reason: str
    dir: Path
    metrics: dict[str, Any] | None
    summary: dict[str, Any] | None = None
    series: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok" and self.metrics is not None

    @property
    def label(self) -> str:
        return f"{self.scheme}, h = {self.h:g} s"


@dataclass
class ReportData:
    sweep_dir: Path
    sweep: dict[str, Any]
    cases: list[Case]
    default_scheme: str
    mono_dir: Path
    mono: np.ndarray | None
    mono_summary: dict[str, Any] | None
    scenario: dict[str, Any] | None
    problems: list[str] = field(default_factory=list)
    timing_run: tuple[Path, dict[str, Any]] | None = None
    timing_mono: tuple[Path, dict[str, Any]] | None = None
    converged_dir: Path | None = None  # cosim reference: the total error and the split
    converged: dict[str, Any] | None = None  # its summary

    def schemes(self) -> list[str]:
        return list(dict.fromkeys(c.scheme for c in self.cases))

    def ok_cases(self, scheme: str) -> list[Case]:
        return sorted((c for c in self.cases if c.scheme == scheme and c.ok), key=lambda c: c.h)

    def case(self, scheme: str, h: float) -> Case | None:
        return next((c for c in self.cases if c.scheme == scheme and math.isclose(c.h, h, rel_tol=1e-9)), None)

    def table2_case(self) -> Case | None:
        """The paper's Table 2 and Figs. 4-11 run: the default scheme at the smallest h that ran."""
        for scheme in [self.default_scheme, *self.schemes()]:
            ok = self.ok_cases(scheme)
            if ok:
                return ok[0]
        return None


# ----------------------------------------------------------------------------------------- input

def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReportError(f"{path}: missing (expected {what})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ReportError(f"{path}: unreadable (expected {what}: {exc})") from None
    if not isinstance(data, dict):
        raise ReportError(f"{path}: expected {what} (a JSON object)")
    return data


def read_series(run_dir: Path) -> np.ndarray:
    """The whole time series of a run, checked: ReportError if missing, truncated or foreign."""
    path = run_dir / timeseries.FILENAME
    if not run_dir.is_dir():
        raise ReportError(f"{run_dir}: missing run directory (expected the output of cosim run/mono/launch)")
    try:
        data = timeseries.read(run_dir)
    except FileNotFoundError:
        raise ReportError(f"{path}: missing (expected the run's time series)") from None
    except (ValueError, EOFError, OSError) as exc:
        raise ReportError(f"{path}: unreadable or truncated .npy (expected the structured time series: {exc})") from None
    names = data.dtype.names or ()
    needed = ("t_s", *timeseries.DOFS, "vr_x_m_s")
    missing = [n for n in needed if n not in names]
    if missing or data.ndim != 1 or len(data) < 2:
        raise ReportError(f"{path}: not a cosim time series (expected fields {', '.join(needed)} and at least 2 rows)")
    return np.asarray(data)


def _resolve(sweep_dir: Path, given: str) -> Path:
    """A run directory of the sweep: as recorded, else by name inside the sweep directory (moved sweeps)."""
    p = Path(given)
    if p.is_dir():
        return p
    return sweep_dir / p.name


def load(sweep_dir: str | Path, timing_run: str | Path | None = None,
         timing_mono: str | Path | None = None, converged: str | Path | None = None) -> ReportData:
    """Read a sweep directory. Raises ReportError when sweep.json is unusable; other problems
    (a missing run directory, a truncated series) are collected in ``problems``. ``converged``
    (default: the sweep's own, if it made one): a cosim reference directory; runs whose metrics
    lack the error split get it computed here."""
    sd = Path(sweep_dir)
    if not sd.is_dir():
        raise ReportError(f"{sd}: not a directory (expected the --out directory of cosim sweep)")
    sweep = _read_json(sd / "sweep.json", "the sweep.json that cosim sweep writes")
    if not isinstance(sweep.get("runs"), list):
        raise ReportError(f"{sd / 'sweep.json'}: no 'runs' list (expected the sweep.json that cosim sweep writes)")
    problems: list[str] = []
    mono_dir = _resolve(sd, str(sweep.get("reference", sd / "mono")))
    mono: np.ndarray | None = None
    mono_summary = scenario = None
    try:
        mono = read_series(mono_dir)
        mono_summary = _read_json(mono_dir / "summary.json", "the summary of the monolithic reference")
        scenario = _read_json(mono_dir / "scenario.json", "the validated scenario of the reference")
    except ReportError as exc:
        problems.append(str(exc))
    cases: list[Case] = []
    for i, entry in enumerate(sweep["runs"]):
        try:
            case = Case(str(entry["scheme"]), float(entry["h"]), str(entry["status"]), str(entry.get("reason", "")),
                        _resolve(sd, str(entry["dir"])), entry.get("metrics"))
        except (KeyError, TypeError, ValueError):
            raise ReportError(f"{sd / 'sweep.json'}: runs[{i}] lacks scheme, h, status or dir "
                              "(expected the sweep.json that cosim sweep writes)") from None
        cases.append(case)
        if case.status == "failed":
            continue  # a failed run may have left anything or nothing
        try:
            case.summary = _read_json(case.dir / "summary.json", "the summary of a cosim run")
        except ReportError as exc:
            problems.append(str(exc) if case.dir.is_dir() else
                            f"{case.dir}: missing run directory (expected the output of cosim run for {case.label})")
    scheme = str((scenario or {}).get("cosim", {}).get("scheme", "iterative"))
    data = ReportData(sd, sweep, cases, scheme, mono_dir, mono, mono_summary, scenario, problems)
    given = converged if converged is not None else sweep.get("converged")
    if given:
        _load_converged(data, Path(given) if converged is not None else _resolve(sd, str(given)))
    # the series the figures need: the Table 2 run and every run of the default scheme
    wanted = {id(c) for c in data.ok_cases(scheme)}
    t2 = data.table2_case()
    if t2 is not None:
        wanted.add(id(t2))
    for case in cases:
        if id(case) in wanted and case.summary is not None:
            try:
                case.series = read_series(case.dir)
            except ReportError as exc:
                problems.append(str(exc))
    for given, slot, what in ((timing_run, "timing_run", "a co-simulation run directory (cosim launch or run)"),
                              (timing_mono, "timing_mono", "a cosim mono run directory")):
        if given is None:
            continue
        p = Path(given)
        try:
            if not p.is_dir():
                raise ReportError(f"{p}: missing directory (expected {what})")
            summ = _read_json(p / "summary.json", f"the summary.json of {what}")
            if "wall_time_s" not in summ:
                raise ReportError(f"{p / 'summary.json'}: no wall_time_s (expected {what})")
            setattr(data, slot, (p, summ))
        except ReportError as exc:
            problems.append(str(exc))
    return data


def _load_converged(data: ReportData, path: Path) -> None:
    from cosim.tools import metrics

    try:
        summ = _read_json(path / "summary.json", "the summary of a cosim reference")
        if summ.get("kind") != metrics.CONVERGED:
            raise ReportError(f"{path}: not a converged reference (expected the output of cosim reference)")
    except ReportError as exc:
        data.problems.append(str(exc))
        return
    data.converged_dir, data.converged = path, summ
    for case in data.cases:
        if case.ok and "split" not in (case.metrics or {}):
            try:
                case.metrics = metrics.split(case.dir, data.mono_dir, path)
            except metrics.CompareError as exc:
                data.problems.append(f"{case.label}: no error split ({exc})")


def split_value(c: Case, part: str, key: str, dof: str | None = None) -> float | None:
    """One number of a run's error split (part: coupling, discretisation, total), None without it."""
    sp = (c.metrics or {}).get("split")
    if not sp:
        return None
    v = sp[part][key]
    return float(v[dof] if dof else v)


# ------------------------------------------------------------------------------------- numerics

def on_grid(series: np.ndarray, mono: np.ndarray) -> np.ndarray:
    """Rows of the (finer) monolithic series at the instants of ``series``."""
    dt = float(series["t_s"][1] - series["t_s"][0])
    dm = float(mono["t_s"][1] - mono["t_s"][0])
    k = int(round(dt / dm))
    rows = mono[: (len(series) - 1) * k + 1: k]
    if k < 1 or len(rows) != len(series) or not np.allclose(rows["t_s"], series["t_s"], rtol=0, atol=1e-9 * dt):
        raise ReportError(f"time grids do not match: {len(series)} rows every {dt:g} s against {len(mono)} "
                          f"every {dm:g} s (expected one inside the other)")
    return rows


def error(series: np.ndarray, mono: np.ndarray, dof: str) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1: ``q_k^CS(t) - q_k^Mono(t)`` on the co-simulation's instants."""
    ref = on_grid(series, mono)
    return np.asarray(series["t_s"]), np.asarray(series[dof] - ref[dof])


def envelope(t: np.ndarray, y: np.ndarray, window: float) -> tuple[np.ndarray, np.ndarray]:
    """max |y| over consecutive windows of ``window`` seconds (bin centres, maxima)."""
    dt = float(t[1] - t[0])
    n = max(1, int(round(window / dt)))
    starts = np.arange(0, len(y), n)
    peak = np.maximum.reduceat(np.abs(y), starts)
    centre = t[starts] + 0.5 * n * dt
    return centre, peak


def decimate(t: np.ndarray, y: np.ndarray, points: int = PLOT_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Min and max of each of ``points`` bins, in time order: the plotted line looks like the full one."""
    if len(y) <= 2 * points:
        return t, y
    n = len(y) // points
    m = n * points
    yb = y[:m].reshape(points, n)
    tb = t[:m].reshape(points, n)
    imin, imax = yb.argmin(axis=1), yb.argmax(axis=1)
    rows = np.arange(points)
    first = np.minimum(imin, imax)
    second = np.maximum(imin, imax)
    tt = np.column_stack([tb[rows, first], tb[rows, second]]).ravel()
    yy = np.column_stack([yb[rows, first], yb[rows, second]]).ravel()
    return np.append(tt, t[m:]), np.append(yy, y[m:])


def commanded_acceleration(mono: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d^2 q4 / dt^2 by the second central difference of the commanded base x (q4), at the micro step."""
    t = np.asarray(mono["t_s"])
    q = np.asarray(mono["q4_m"])
    dt = float(t[1] - t[0])
    a = np.empty_like(q)
    a[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) / (dt * dt)
    a[0], a[-1] = a[1], a[-2]
    return t, a


def mass_acceleration(series: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d v_r,x / dt of the robot mass (absolute), second-order central differences (numpy.gradient)."""
    t = np.asarray(series["t_s"])
    return t, np.gradient(np.asarray(series["vr_x_m_s"]), t)


def engagement(mono: np.ndarray) -> tuple[float, float] | None:
    """First and last instant with a cutting force: the tool's entry and exit (or the run's end)."""
    if "fcut_x_N" not in (mono.dtype.names or ()):
        return None
    f = np.abs(mono["fcut_x_N"]) + np.abs(mono["fcut_y_N"])
    idx = np.flatnonzero(f > 1e-9)
    if not len(idx):
        return None
    return float(mono["t_s"][idx[0]]), float(mono["t_s"][idx[-1]])


def time_scales(sc: dict[str, Any]) -> dict[str, float]:
    """Periods of the model that set how coarse h may be (from the validated scenario, file units;
    the SI parameters as the models derive them)."""
    scenario = Scenario(sc)
    rob, wp = RobotParams.from_scenario(scenario), WorkpieceParams.from_scenario(scenario)
    v, ramp = float(rob.trajectory[T_V]), float(rob.trajectory[T_RAMP])

    def mode(k: np.ndarray, m: np.ndarray) -> float:  # x axis [Hz]
        return math.sqrt(float(k[0]) / float(m[0])) / (2 * math.pi)

    return {
        "tooth_period_s": CutParams.from_scenario(sc).tooth_period,
        "tool_mode_Hz": mode(wp.tool_stiffness, wp.tool_mass), "robot_mode_Hz": mode(rob.stiffness, rob.mass),
        "workpiece_mode_Hz": mode(wp.stiffness, wp.mass),
        "tool_mass_kg": sc["tool"]["mass_kg"], "ramp_time_s": ramp, "peak_accel_m_s2": 2.0 * v / ramp, "feed_m_s": v,
        "robot_zeta": sc["robot"]["damping_ratio"][0], "tool_zeta": sc["tool"]["damping_ratio"][0],
        "workpiece_zeta": sc["workpiece"]["damping_ratio"][0],
    }


# -------------------------------------------------------------------------------------- figures

def _figure(rows: int = 1, height: float = 3.4) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(8.0, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(rows, 1, i + 1) for i in range(rows)]
    return fig, axes


def fig_displacements(cs: np.ndarray, mono: np.ndarray, cs_label: str, body: str, dofs: tuple[str, str],
                      paper_fig: int, unit: str = "um") -> Figure:
    """Figs. 4 and 6: x and y of one body, co-simulation drawn over the monolithic reference."""
    scale, ulabel = (1e6, "µm") if unit == "um" else (1e3, "mm")
    fig, axes = _figure(2)
    what = "deflection" if body == "robot" else "displacement"
    for ax, dof, axis in zip(axes, dofs, ("x", "y"), strict=True):
        ax.plot(*decimate(np.asarray(mono["t_s"]), np.asarray(mono[dof]) * scale), color="black", lw=1.6,
                label="monolithic (micro step)")
        ax.plot(*decimate(np.asarray(cs["t_s"]), np.asarray(cs[dof]) * scale), color="tab:orange", lw=0.8, ls="--",
                label=f"co-simulation ({cs_label})")
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{body} {axis} {what} {dof[:-2]} [{ulabel}]")
        ax.set_title(f"{body.capitalize()} {axis} {what} ({dof[:-2]})")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Fig. {paper_fig}: {body} x and y {what}s, co-simulation over monolithic")
    return fig


def fig_robot_acceleration(cs: np.ndarray, mono: np.ndarray, cs_label: str) -> Figure:
    """Fig. 7: the robot's acceleration along x. The paper plots the commanded motion q4 (a
    triangular profile, sec. 4); we draw it and, beside it, the robot mass's absolute acceleration."""
    fig, axes = _figure(1, 4.2)
    ax = axes[0]
    t, a = commanded_acceleration(mono)
    ax.plot(*decimate(*mass_acceleration(mono)), color="0.6", lw=0.6, label="robot mass, monolithic (d v_r,x / dt)")
    ax.plot(*decimate(*mass_acceleration(cs)), color="tab:orange", lw=0.5, ls="--",
            label=f"robot mass, co-simulation {cs_label} (d v_r,x / dt)")
    ax.plot(*decimate(t, a), color="black", lw=1.8, label="commanded base, d² q4 / dt² (the paper's Fig. 7)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("acceleration along x [m/s²]")
    ax.set_title("Fig. 7: acceleration of the robot along the x axis")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def fig_error(runs: list[tuple[str, np.ndarray]], mono: np.ndarray, dof: str, body: str, axis: str,
              paper_fig: int, entry: tuple[float, float] | None = None) -> Figure:
    """Figs. 8-11: eq. 1 for one dof. (a) signed, for the first run (the paper's h = 1e-5 s case);
    (b) max |error| over 5 ms windows for every run given, log scale."""
    fig, axes = _figure(2)
    label0, s0 = runs[0]
    t, e = error(s0, mono, dof)
    axes[0].plot(*decimate(t, e), color="tab:orange", lw=0.7, label=f"co-simulation − monolithic ({label0})")
    axes[0].set_title(f"(a) eq. 1 error, {body} {axis} ({dof[:-2]}), {label0}")
    axes[0].set_ylabel(f"ε {dof[:-2]} [m]")
    colors = ["tab:orange", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray"]
    for i, (label, s) in enumerate(runs):
        t, e = error(s, mono, dof)
        tc, peak = envelope(t, e, max(ENVELOPE_S, 2 * float(t[1] - t[0])))
        peak = np.where(peak > 0, peak, np.nan)
        axes[1].semilogy(tc, peak, color=colors[i % len(colors)], lw=1.0, label=label)
    axes[1].set_title(f"(b) max |eq. 1 error| over {ENVELOPE_S * 1e3:g} ms windows, {body} {axis}")
    axes[1].set_ylabel(f"max |ε {dof[:-2]}| [m]")
    for ax in axes:
        if entry is not None:
            for x in entry:
                ax.axvline(x, color="0.5", lw=0.8, ls=":")
            ax.plot([], [], color="0.5", lw=0.8, ls=":", label="tool entry / exit (monolithic)")
        ax.set_xlabel("time [s]")
        ax.legend(loc="best", fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"Fig. {paper_fig}: eq. 1 error for the {axis} {'deflection' if body == 'robot' else 'displacement'} "
                 f"of the {body}")
    return fig


def _mte_points(cases: list[Case]) -> list[dict[str, Any]]:
    out = []
    for c in cases:
        m = c.metrics or {}
        out.append({"scheme": c.scheme, "h": c.h, "status": c.status, "reason": c.reason,
                    "mte": m.get("mean_total_error_m"), "mte_abs": m.get("mean_total_abs_error_m"),
                    "total_abs": split_value(c, "total", "mean_total_abs_error_m") if c.ok else None,
                    "total": split_value(c, "total", "mean_total_error_m") if c.ok else None,
                    "disc_abs": split_value(c, "discretisation", "mean_total_abs_error_m") if c.ok else None})
    return out


def fig_mte(points: list[dict[str, Any]], paper: dict[str, Any] = PAPER, ref_error: float | None = None) -> Figure:
    """Fig. 12: mean total error (eq. 2, absolute variant) against h, per scheme: the total error
    (against the converged reference, solid) and the coupling error (against mono at the same micro
    step, dashed); the converged reference's own error as a band; failed and diverged runs marked.
    Without a converged reference: the coupling error, signed (solid) and absolute (dashed)."""
    fig, axes = _figure(1, 4.8)
    ax = axes[0]
    schemes = list(dict.fromkeys(p["scheme"] for p in points))
    split = any(p.get("total_abs") is not None for p in points)
    keys = ("total_abs", "mte_abs") if split else ("mte", "mte_abs")
    finite = [abs(p[k]) for p in points for k in keys
              if p["status"] == "ok" and p.get(k) is not None and math.isfinite(p[k]) and p[k] != 0]
    finite += list(paper["fig12_points_m"].values())
    top = max(finite) * 30 if finite else 1.0
    for scheme in schemes:
        color: Any = SCHEME_COLORS.get(scheme)
        ok = sorted((p for p in points if p["scheme"] == scheme and p["status"] == "ok"), key=lambda p: p["h"])
        h = np.array([p["h"] for p in ok])
        coupling = np.array([p["mte_abs"] for p in ok], dtype=float)
        if split:
            total = np.array([p["total_abs"] for p in ok], dtype=float)
            (line,) = ax.loglog(h, total, "o-", color=color, lw=1.5, label=f"{scheme}: total (against the converged "
                                                                            "reference)")
            ax.loglog(h, coupling, "s--", color=line.get_color(), lw=1.0, ms=4, mfc="white",
                      label=f"{scheme}: coupling (against mono at the same micro step)")
            continue
        signed = np.array([p["mte"] for p in ok], dtype=float)
        (line,) = ax.loglog(h, np.abs(signed), "-", color=color, lw=1.5, label=f"{scheme}: |eq. 2| (signed sum)")
        color = line.get_color()
        ax.loglog(h[signed > 0], signed[signed > 0], "o", color=color)
        ax.loglog(h[signed <= 0], np.abs(signed[signed <= 0]), "o", mfc="white", color=color)
        ax.loglog(h, coupling, "--", color=color, lw=1.0, label=f"{scheme}: mean total |error| (absolute variant)")
    bad = [p for p in points if p["status"] != "ok"]
    if bad:
        ys = [abs(p["mte"]) if p["mte"] is not None and math.isfinite(p["mte"]) and abs(p["mte"]) < top else top
              for p in bad]
        ax.loglog([p["h"] for p in bad], ys, "x", color="red", ms=10, mew=2.5,
                  label="failed or diverged (at the top: no result; reason in the report)")
        for p, y in zip(bad, ys, strict=True):
            ax.annotate(f"{p['scheme']} {p['status']}", (p["h"], y), fontsize=7, color="red",
                        textcoords="offset points", xytext=(4, -10))
    disc = [p["disc_abs"] for p in points if p.get("disc_abs") is not None]
    if disc:
        ax.axhline(disc[0], color="0.4", lw=0.8, ls=":", label=f"discretisation error of mono at the micro step: "
                                                               f"{disc[0]:.1e} m")
    if ref_error is not None and ref_error > 0:
        low = min([v for v in finite if v > 0] + [ref_error]) / 3
        ax.axhspan(low, ref_error, color="tab:purple", alpha=0.15, zorder=0,
                   label=f"the converged reference's own error ({ref_error:.1e} m): total errors below are not resolved")
    for h, v in paper["fig12_points_m"].items():
        ax.loglog([h], [v], "*", color="black", ms=12, label=f"paper, Table 2 (h = {h:g} s): {v:.1e} m")
    ax.axvspan(min([p["h"] for p in points] + [1e-5]) / 1.5, 1e-4, color="0.9", zorder=0,
               label="paper: error 'does not evolve substantially' here")
    if not split:
        ax.plot([], [], "o", color="0.3", label="filled: eq. 2 > 0, open: eq. 2 < 0")
    ax.set_xlabel("macro step h [s]")
    ax.set_ylabel("mean total error, eq. 2 absolute variant [m]" if split else "mean total error, eq. 2 [m]")
    ax.set_title("Fig. 12: displacement mean total error against the macro step")
    ax.legend(loc="best", fontsize=7)
    ax.grid(alpha=0.3, which="both")
    return fig


def fig_iterations_energy(cases: list[Case]) -> Figure:
    """Mean iterations per macro step and interface energy residual against h, per scheme."""
    fig, axes = _figure(2)
    schemes = list(dict.fromkeys(c.scheme for c in cases))
    for scheme in schemes:
        ok = sorted((c for c in cases if c.scheme == scheme and c.ok), key=lambda c: c.h)
        h = [c.h for c in ok]
        it = [(c.metrics or {}).get("mean_iterations") or 1.0 for c in ok]
        en = [abs((c.metrics or {}).get("energy_residual_J", float("nan"))) for c in ok]
        color = SCHEME_COLORS.get(scheme)
        axes[0].semilogx(h, it, "o-", color=color, label=scheme)
        axes[1].loglog(h, en, "o-", color=color, label=scheme)
    axes[0].set_ylabel("mean iterations per macro step [-]")
    axes[0].set_title("Iterations per macro step")
    axes[1].set_ylabel("|interface energy residual| [J]")
    axes[1].set_title("Interface energy residual over the run")
    for ax in axes:
        ax.set_xlabel("macro step h [s]")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3, which="both")
    return fig


def figures(data: ReportData) -> dict[str, Figure]:
    """Every figure the data allows, by file stem. Figures that need the reference series are
    skipped when it is missing (the problem is in ``data.problems``)."""
    out: dict[str, Figure] = {}
    t2 = data.table2_case()
    mono = data.mono
    if mono is not None and t2 is not None and t2.series is not None:
        cs, label = t2.series, t2.label
        out["fig04_workpiece_xy"] = fig_displacements(cs, mono, label, "workpiece", ("q7_m", "q8_m"), 4, "um")
        out["fig06_robot_xy"] = fig_displacements(cs, mono, label, "robot", ("q1_m", "q2_m"), 6, "mm")
        out["fig07_robot_acceleration_x"] = fig_robot_acceleration(cs, mono, label)
        runs = [(t2.label, cs)] + [(c.label, c.series) for c in data.ok_cases(t2.scheme)
                                   if c is not t2 and c.series is not None]
        entry = engagement(mono)
        for stem, dof, body, axis, num in ERROR_FIGURES:
            try:
                out[stem] = fig_error(runs, mono, dof, body, axis, num, entry)  # type: ignore[arg-type]
            except ReportError as exc:
                data.problems.append(f"{stem}: {exc}")
                break
    own = (data.converged or {}).get("estimated_error", {}).get("mean_total_abs_error_m")
    out["fig12_mte_vs_h"] = fig_mte(_mte_points(data.cases), ref_error=own)
    out["iterations_energy"] = fig_iterations_energy(data.cases)
    return out


# ---------------------------------------------------------------------------------------- text

def _e(v: float | None, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{v:.{digits}e}"


def _near(data: ReportData, scheme: str, h: float) -> Case | None:
    c = data.case(scheme, h)
    return c if c is not None and c.ok else None


def _mte(c: Case) -> float:
    return float((c.metrics or {})["mean_total_error_m"])


def _mte_abs(c: Case) -> float:
    return float((c.metrics or {})["mean_total_abs_error_m"])


def _erratic(data: ReportData) -> bool | None:
    """Whether |eq. 2| is non-monotonic in h at h >= 1e-3 s for some scheme (None: too few runs there)."""
    seen = None
    for scheme in data.schemes():
        vals = [abs(_mte(c)) for c in data.ok_cases(scheme) if c.h >= 1e-3 * (1 - 1e-9)]
        if len(vals) >= 2:
            seen = bool(seen) or any(b < a for a, b in zip(vals, vals[1:], strict=False))
    return seen


def _below_1e4(data: ReportData) -> str:
    """How the default scheme's absolute-variant error behaves at h <= 1e-4 s, in one sentence."""
    ok = [c for c in data.ok_cases(data.default_scheme) if c.h <= 1e-4 * (1 + 1e-9)]
    if len(ok) < 2:
        return ""
    vals = [_mte_abs(c) for c in ok]
    trend = "falls as h falls, at every step" if all(b > a for a, b in zip(vals, vals[1:], strict=False)) else \
        "is not monotonic in h"
    return (f"Below 1e-4 s our mean total |error| {trend}: " +
            ", ".join(f"{_e(v)} m at {c.h:g} s" for v, c in zip(vals, ok, strict=True)) + ". ")


def _total_findings(data: ReportData) -> list[str]:
    """What the total error (against the converged reference) does with h, per scheme."""
    out = []
    disc = None
    for scheme in data.schemes():
        ok = [c for c in data.ok_cases(scheme) if split_value(c, "total", "mean_total_abs_error_m") is not None]
        if len(ok) < 2:
            continue
        tot = [split_value(c, "total", "mean_total_abs_error_m") or 0.0 for c in ok]
        disc = split_value(ok[0], "discretisation", "mean_total_abs_error_m")
        low = [v for v, c in zip(tot, ok, strict=True) if c.h <= 1e-4 * (1 + 1e-9)]
        text = (f"Total error of {scheme} (eq. 2 absolute, against the converged reference): " +
                ", ".join(f"{_e(v)} m at {c.h:g} s" for v, c in zip(tot, ok, strict=True)) + ".")
        if len(low) >= 2:
            text += (f" Up to h = 1e-4 s it stays within a factor {max(low) / min(low):.3g} (the paper: 'does not "
                     "evolve substantially' below 1e-4 s)")
            text += (f", at the discretisation error of the mono at the micro step ({_e(disc)} m), which dominates "
                     "it there." if disc else ".")
        signed = [split_value(c, "total", "mean_total_error_m") or 0.0 for c in ok if c.h >= 1e-3 * (1 - 1e-9)]
        if len(signed) >= 3:
            flips = sum(1 for a, b in zip(signed, signed[1:], strict=False) if (a > 0) != (b > 0))
            falls = sum(1 for a, b in zip(signed, signed[1:], strict=False) if abs(b) < abs(a))
            text += (f" From 1e-3 s up the signed eq. 2 is {', '.join(_e(v) for v in signed)} m: "
                     + ("erratic (it changes sign or falls as h grows), as the paper says." if flips or falls else
                        "still rising."))
        out.append(text)
    return out


def findings(data: ReportData) -> list[str]:
    """The statements the report makes about Fig. 12, each computed from the runs."""
    out: list[str] = list(_total_findings(data))
    s = data.default_scheme
    c5, c4, c3 = _near(data, s, 1e-5), _near(data, s, 1e-4), _near(data, s, 1e-3)
    paper_floor = PAPER["table2_m"]["mte"]
    peak_q1 = float(np.abs(data.mono["q1_m"]).max()) if data.mono is not None else None
    if c5 and c4:
        d = abs(_mte(c4) - _mte(c5))
        rel = d / abs(_mte(c5)) if _mte(c5) != 0 else float("inf")
        text = (f"Coupling error only (against mono at the same micro step), default scheme ({s}): from h = 1e-5 to "
                f"1e-4 s the mean total error (eq. 2) goes from {_e(_mte(c5))} "
                f"to {_e(_mte(c4))} m, a change of {_e(d)} m ({rel * 100:.3g} % of its value at 1e-5 s; "
                f"{d / paper_floor * 100:.2g} % of the paper's 7.9e-7 m")
        if peak_q1:
            text += f"; {d / peak_q1:.1e} of the peak robot x deflection, {peak_q1 * 1e3:.3g} mm"
        text += ")."
        if rel > 10:
            text += (" The percentage is large only because the error at 1e-5 s is at the level of the iteration "
                     "tolerance and round-off: at h = micro step the co-simulation and the reference solve the same "
                     "discrete equations.")
        out.append(text)
    if c4 and c3:
        f = abs(_mte(c3)) / abs(_mte(c4)) if _mte(c4) != 0 else float("inf")
        fa = _mte_abs(c3) / _mte_abs(c4) if _mte_abs(c4) else float("inf")
        out.append(f"From h = 1e-4 to 1e-3 s it grows by a factor {f:.3g} (|eq. 2|; the absolute variant by {fa:.3g}), "
                   f"to {_e(_mte(c3))} m.")
    at3 = [c for c in data.cases if c.ok and math.isclose(c.h, 1e-3, rel_tol=1e-9)]
    if at3:
        best = min(at3, key=_mte_abs)
        bounded = math.isfinite(_mte(best)) and abs(_mte(best)) < 1e-3
        out.append(f"Best scheme at h = 1e-3 s (smallest mean total |error|): {best.scheme}, eq. 2 = {_e(_mte(best))} m, "
                   f"absolute variant {_e(_mte_abs(best))} m: {'bounded' if bounded else 'NOT bounded'} "
                   f"(ratio to the paper's 1e-5 s value: {abs(_mte(best)) / paper_floor:.2g}).")
    for scheme in data.schemes():
        ok = data.ok_cases(scheme)
        above = [c for c in ok if c.h >= 1e-3 * (1 - 1e-9)]
        if len(above) >= 2:
            vals = [abs(_mte(c)) for c in above]
            mono_ = all(b >= a for a, b in zip(vals, vals[1:], strict=False))
            out.append(f"{scheme} at h >= 1e-3 s: |eq. 2| = " + ", ".join(f"{_e(v)} m (h = {c.h:g} s)"
                                                                         for v, c in zip(vals, above, strict=True))
                       + (": still rising." if mono_ else ": not monotonic in h (the paper: 'erratic' above 1e-3 s)."))
    bad = [c for c in data.cases if not c.ok]
    if bad:
        out.append("Runs without a usable result: " + "; ".join(f"{c.label} {c.status} ({c.reason or 'no reason given'})"
                                                               for c in bad) + ".")
    else:
        out.append("Every run of the sweep completed and stayed bounded (the paper: 'for some values of h, the coupled "
                   "solver cannot process the entire simulation').")
    return out


def departures(data: ReportData) -> list[str]:
    """Where our curve departs from the paper's, with the numbers, and the model differences that
    the paper leaves open (docs/model.md, scenarios/paper.toml)."""
    out: list[str] = []
    t2 = data.table2_case()
    paper = PAPER["table2_m"]
    if t2 is not None and t2.metrics:
        ours = _mte(t2)
        r = t2.metrics["rmse_m"]
        total = split_value(t2, "total", "mean_total_error_m")
        if total is not None:
            tabs = split_value(t2, "total", "mean_total_abs_error_m") or 0.0
            out.append(
                f"Level at the paper's h = 1e-5 s: our total error (against the converged reference) is {_e(total)} m "
                f"signed, {_e(tabs)} m absolute ({t2.label}), against the paper's {paper['mte']:.1e} m: "
                f"{paper['mte'] / max(tabs, 1e-300):.3g} times lower (absolute variant). Of it, the coupling error is "
                f"{_e(_mte_abs(t2))} m and the discretisation error of our mono at the micro step "
                f"{_e(split_value(t2, 'discretisation', 'mean_total_abs_error_m'))} m. The paper's co-simulation "
                "(Easydyn + Dystamill) and its monolithic model are different programs, and it deactivates the tool "
                "spring/damper out of the cut (sec. 4), which we do not need to (the force vanishes with the geometry); "
                "which of these sets its 7.9e-7 m floor its text does not let us check.")
        else:
            out.append(
                f"Level at the paper's h = 1e-5 s: our coupling error (against mono at the same micro step) is "
                f"{_e(ours)} m ({t2.label}) against the paper's {paper['mte']:.1e} m; at h = micro step it is the "
                "iteration tolerance by construction, so this is not a like-for-like comparison: `cosim reference` "
                "gives the total error. " + _below_1e4(data))
        ratio_p = paper["q7_m"] / paper["q1_m"]
        ratio_o = r["q7_m"] / r["q1_m"] if r["q1_m"] > 0 else float("inf")
        c3 = _near(data, data.default_scheme, 1e-3)
        t7, t1 = split_value(t2, "total", "rmse_m", "q7_m"), split_value(t2, "total", "rmse_m", "q1_m")
        text = (f"Which body carries the error: in the paper RMSE_7 / RMSE_1 (workpiece x over robot x) = {ratio_p:.3g}; "
                + (f"ours = {t7 / t1:.3g} with the total error (RMSE_7 {_e(t7)}, RMSE_1 {_e(t1)} m), "
                   if t7 is not None and t1 else "") + f"{ratio_o:.3g} with the coupling error at {t2.label}")
        if c3 and c3.metrics and c3.metrics["rmse_m"]["q1_m"] > 0:
            text += f", {c3.metrics['rmse_m']['q7_m'] / c3.metrics['rmse_m']['q1_m']:.3g} at {c3.label}"
        out.append(text + ".")
        if c3 and c3.metrics:
            r3 = c3.metrics["rmse_m"]
            share = {q: r3[q] for q in ("q1_m", "q2_m", "q3_m", "q7_m", "q8_m", "q9_m")}
            top = max(share, key=lambda q: share[q])
            out.append(f"At h = 1e-3 s ({c3.scheme}) the largest RMSE is {top[:-2]} ({_e(share[top])} m; q7 "
                       f"{_e(share['q7_m'])} m): the robot deflection, not the workpiece, dominates our mean total error "
                       "at large h." if top in ("q1_m", "q2_m", "q3_m") else
                       f"At h = 1e-3 s ({c3.scheme}) the largest RMSE is {top[:-2]} ({_e(share[top])} m).")
            if data.mono is not None and c3.series is not None:
                t, e = error(c3.series, data.mono, top)
                i = int(np.argmax(np.abs(e)))
                ent = engagement(data.mono)
                where = f", {(t[i] - ent[0]) * 1e3:.0f} ms after the tool enters (t = {ent[0]:.3f} s)" if ent else ""
                text = f"Its largest eq. 1 error, {_e(float(abs(e[i])))} m, is at t = {t[i]:.3f} s{where}."
                if ent and t[0] < ent[0] < t[-1]:
                    before = float(np.abs(e[t < ent[0]]).max())
                    text += (f" Before the tool enters, while only the trajectory ramp drives the robot (which drags the "
                             f"tool tip through the coupling), its max |error| is already {_e(before)} m, "
                             f"{before / float(abs(e[i])) * 100:.2g} % of the largest: the ramp, not only the cut, "
                             "sets part of our error.")
                out.append(text)
    if data.scenario is not None:
        ts = time_scales(data.scenario)
        tp, ft = ts["tooth_period_s"], ts["tool_mode_Hz"]
        out.append(
            f"Time scales of our model: tooth passing period {tp * 1e3:.3g} ms (Table 1: 11250 rpm, 2 flutes), tool "
            f"mode {ft:.0f} Hz (period {1e3 / ft:.3g} ms), workpiece mode {ts['workpiece_mode_Hz']:.0f} Hz, robot x mode "
            f"{ts['robot_mode_Hz']:.2f} Hz. At h = 1e-4 s the coupling force is sampled {tp / 1e-4:.0f} times per tooth "
            f"period and {1 / (ft * 1e-4):.1f} times per tool period; at 1e-3 s {tp / 1e-3:.2g} and "
            f"{1 / (ft * 1e-3):.2g} times, so the force the robot receives is aliased. That is our reading of why the "
            "error grows fastest between 1e-4 and 1e-3 s" + {True: " and why, above, it depends erratically on h",
                                                            False: "", None: ""}[_erratic(data)] +
            "; we have not isolated it by a separate experiment.")
        out.append(sampling_note(data.scenario, ts))
        ee = _entry_exit(data, t2) if t2 is not None else None
        if ee:
            out.append(ee)
        out.append(
            "Choices the paper leaves open that move our curve (docs/model.md, scenarios/paper.toml): tool mass "
            f"{ts['tool_mass_kg']:g} kg (sets the tool mode above; the paper gives no mass), damping ratios robot "
            f"{ts['robot_zeta']:g}, tool {ts['tool_zeta']:g}, workpiece {ts['workpiece_zeta']:g} (the paper: 'tuned to get "
            f"an admissible behaviour'), trajectory: a {ts['ramp_time_s']:g} s triangular-acceleration ramp to "
            f"{ts['feed_m_s'] * 1e3:.4g} mm/s (peak {ts['peak_accel_m_s2']:.3g} m/s²), which sets the robot's "
            "acceleration-reaction deflection and the tool's entry time. The paper gives neither its ramp nor its "
            "start position (Fig. 5 is not reproduced in text).")
    return out


SAMPLING_NEAR = 0.1  # a harmonic of the sampling pattern within 10 % of a mode is warned about


def sampling_note(sc: dict[str, Any], ts: dict[str, float]) -> str:
    """Samples per revolution at the micro step, the repeat frequency of where the samples fall on
    the tooth path, and a warning when one of its first four harmonics lies near a structural mode."""
    from cosim.tools.reference import sampling

    info = sampling(Scenario(sc), float(sc["scenario"]["micro_step_s"]))
    text = (f"Sampling: the micro step {info['micro_step_s']:g} s gives {info['samples_per_revolution']:.6g} samples "
            f"per spindle revolution ({info['samples_per_tooth_period']:.6g} per mean tooth period)")
    f = info["pattern_repeat_hz"]
    if not f:
        return text + ", a whole number: the samples fall at the same tooth angles every revolution."
    text += (f"; where they fall on the tooth path repeats every {info['pattern_repeat_revolutions']} revolutions "
             f"({f:.4g} Hz)")
    modes = {"workpiece": ts["workpiece_mode_Hz"], "tool": ts["tool_mode_Hz"], "robot x": ts["robot_mode_Hz"]}
    near = [(k * f, name, fm) for k in range(1, 5) for name, fm in modes.items() if abs(k * f - fm) <= SAMPLING_NEAR * fm]
    if near:
        hf, name, fm = near[0]
        text += (f". WARNING: its harmonic at {hf:.4g} Hz lies within {SAMPLING_NEAR * 100:.0f} % of the {name} mode "
                 f"({fm:.4g} Hz), which the sampling pattern can excite: the mono's error in that body may be a beat. "
                 f"A micro step with whole samples per revolution avoids it: scenario.micro_steps_per_revolution = "
                 f"{round(info['samples_per_revolution'])} (a micro step of "
                 f"{60.0 / (sc['cutting']['spindle_speed_rpm'] * round(info['samples_per_revolution'])):.6g} s; the "
                 "macro step must then be a whole multiple of it)")
    return text + "."


def _entry_exit(data: ReportData, t2: Case) -> str | None:
    """Total error of the Table 2 run around the tool's entry and exit, per body (the paper: larger
    at exit, especially for the workpiece)."""
    if data.converged_dir is None or t2.series is None or data.mono is None:
        return None
    ent = engagement(data.mono)
    if ent is None:
        return None
    try:
        conv = read_series(data.converged_dir)
    except ReportError as exc:
        data.problems.append(str(exc))
        return None
    window = 0.05
    parts = []
    for q in ("q1_m", "q2_m", "q7_m", "q8_m"):
        t, e = error(t2.series, conv, q)
        at = [float(np.abs(e[(t >= x - window) & (t <= x + window)]).max(initial=0.0)) for x in ent]
        parts.append(f"{q[:-2]} {_e(at[0])} / {_e(at[1])} m")
    return (f"Entry against exit ({t2.label}, max |total error| within {window * 1e3:.0f} ms of the entry at "
            f"{ent[0]:.3f} s / of the exit at {ent[1]:.3f} s): " + ", ".join(parts) +
            ". The paper finds the errors larger at the exit, especially for the workpiece.")


def _table2(data: ReportData) -> list[str]:
    t2 = data.table2_case()
    lines = ["## Table 2: RMSE and mean total error", ""]
    if t2 is None:
        return lines + ["No run of the sweep completed: nothing to compare.", ""]
    others = [c for c in (data.case(s, t2.h) for s in data.schemes() if s != t2.scheme) if c is not None and c.ok]
    has_split = split_value(t2, "total", "mean_total_error_m") is not None
    head = f"| indicator [m] | paper (h = {PAPER['table2_h_s']:g} s) |"
    sep = "|---|---|"
    if has_split:
        head += (f" ours, total error, {t2.label} (against the converged reference) | ours, coupling error (against "
                 f"mono at the same micro step) | discretisation error of that mono |")
        sep += "---|---|---|"
    else:
        head += f" ours, coupling error, {t2.label} (against mono at the same micro step) |"
        sep += "---|"
    for c in others:
        head += f" ours, {'total' if has_split else 'coupling'}, {c.label} |"
        sep += "---|"
    lines += [head, sep]
    rows = TABLE2_ROWS + (("mte_abs", "mean total error, absolute variant"),)
    for key, name in rows:
        def val(c: Case, part: str, k: str = key) -> float | None:
            if part != "coupling":
                if k in ("mte", "mte_abs"):
                    return split_value(c, part, "mean_total_error_m" if k == "mte" else "mean_total_abs_error_m")
                return split_value(c, part, "rmse_m", k)
            m = c.metrics or {}
            return float(m["mean_total_error_m" if k == "mte" else "mean_total_abs_error_m"]) if k in ("mte", "mte_abs") \
                else float(m["rmse_m"][k])
        paper = PAPER["table2_m"].get(key)
        row = f"| {name} | {'-' if paper is None else f'{paper:.1e}'} |"
        parts = ("total", "coupling", "discretisation") if has_split else ("coupling",)
        row += "".join(f" {_e(val(t2, part))} |" for part in parts)
        for c in others:
            row += f" {_e(val(c, parts[0]))} |"
        lines.append(row)
    m = t2.metrics or {}
    lines += ["", f"N_inc = {m.get('n_inc')} instants; the paper's h = 1e-5 s is Table 1's. The paper's errors are "
              "against its monolithic model, a different program from its co-simulation, so they include what we call "
              "discretisation error: our total error is the like-for-like comparison."]
    if has_split and data.converged:
        own = data.converged.get("estimated_error", {})
        lines += ["", f"The converged reference (`{data.converged_dir}`, {data.converged.get('method', '')}) is itself "
                  f"uncertain by about: RMSE q1 {_e(own.get('rmse_m', {}).get('q1_m'))}, q7 "
                  f"{_e(own.get('rmse_m', {}).get('q7_m'))} m, eq. 2 absolute "
                  f"{_e(own.get('mean_total_abs_error_m'))} m; errors below that are not resolved."]
    elif not has_split:
        lines += ["", "No converged reference in this sweep (cosim sweep --no-converged): only the coupling error is "
                  "shown, which is not what the paper's numbers measure; `cosim report DIR --converged REF` adds the "
                  "split."]
    lines += [""]
    if not math.isclose(t2.h, PAPER["table2_h_s"], rel_tol=1e-9):
        lines += [f"Note: the sweep has no completed run of {data.default_scheme} at h = 1e-5 s; the smallest h that "
                  "ran is used.", ""]
    return lines


def _fig12_table(data: ReportData) -> list[str]:
    lines = ["## Fig. 12 data: mean total error against h", "",
             "Total: against the converged reference; coupling: against mono at the same micro step (- without a "
             "converged reference).", "",
             "| scheme | h [s] | status | total, eq. 2 absolute [m] | total, eq. 2 signed [m] | coupling, eq. 2 absolute "
             "[m] | coupling, eq. 2 signed [m] | total RMSE q1 [m] | total RMSE q7 [m] | coupling RMSE q1 [m] | "
             "coupling RMSE q7 [m] | reason |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in sorted(data.cases, key=lambda c: (data.schemes().index(c.scheme), c.h)):
        m = c.metrics or {}
        r = m.get("rmse_m", {})
        status = c.status if c.ok else f"**{c.status.upper()}**"
        lines.append(f"| {c.scheme} | {c.h:g} | {status} | {_e(split_value(c, 'total', 'mean_total_abs_error_m'))} | "
                     f"{_e(split_value(c, 'total', 'mean_total_error_m'))} | {_e(m.get('mean_total_abs_error_m'))} | "
                     f"{_e(m.get('mean_total_error_m'))} | {_e(split_value(c, 'total', 'rmse_m', 'q1_m'))} | "
                     f"{_e(split_value(c, 'total', 'rmse_m', 'q7_m'))} | {_e(r.get('q1_m'))} | {_e(r.get('q7_m'))} | "
                     f"{(c.reason or '').replace('|', '/')} |")
    if data.converged:
        own = data.converged.get("estimated_error", {}).get("mean_total_abs_error_m")
        disc = [v for v in (split_value(c, "discretisation", "mean_total_abs_error_m") for c in data.cases if c.ok)
                if v is not None]
        lines += ["", f"Discretisation error of the mono at the micro step (eq. 2 absolute): "
                  f"{_e(disc[0] if disc else None)} m, the floor of every total error; the converged reference's own "
                  f"error: {_e(own)} m."]
    lines += ["", "Paper: " + "; ".join(PAPER["fig12_text"]) + " (sec. 4). Its only number on the curve is Table 2's "
              "7.9e-7 m at h = 1e-5 s; the figure's other values are not given in the text.", ""]
    return lines


def _wall_times(data: ReportData) -> list[str]:
    lines = ["## Wall time at h = 1e-4 s", ""]
    s = data.default_scheme
    rows: list[tuple[str, float | None, str, float]] = []
    if data.timing_run is not None:
        p, summ = data.timing_run
        rows.append((f"co-simulation ({summ.get('kind', '?')}, {summ.get('scheme', '?')}, h = "
                     f"{summ.get('macro_step_s', float('nan')):g} s, {summ.get('duration_s', '?')} s simulated)",
                     float(summ["wall_time_s"]), f"`{p}` (--timing-run)", PAPER["wall_cosim_s"]))
    else:
        c = data.case(s, 1e-4)
        wt = (c.summary or {}).get("wall_time_s") if c else None
        rows.append((f"co-simulation (in-process, {s}, h = 1e-4 s)", float(wt) if wt is not None else None,
                     f"`{c.dir}` (the sweep's run; ran in parallel with the other cases)" if c else
                     "no such run in the sweep",
                     PAPER["wall_cosim_s"]))
    if data.timing_mono is not None:
        p, summ = data.timing_mono
        rows.append((f"monolithic (micro step {summ.get('micro_step_s', float('nan')):g} s, "
                     f"{summ.get('duration_s', '?')} s simulated)", float(summ["wall_time_s"]),
                     f"`{p}` (--timing-mono)", PAPER["wall_mono_s"]))
    else:
        ms = data.mono_summary or {}
        rows.append((f"monolithic (micro step {ms.get('micro_step_s', float('nan')):g} s, "
                     f"{ms.get('duration_s', '?')} s simulated)",
                     float(ms["wall_time_s"]) if "wall_time_s" in ms else None,
                     f"`{data.mono_dir}` (the sweep's reference; ran alone, before the cases)", PAPER["wall_mono_s"]))
    compute = [summ.get("compute_s") for summ in ((data.timing_mono or (None, data.mono_summary or {}))[1],)]
    c4 = data.case(s, 1e-4)
    run_summary = data.timing_run[1] if data.timing_run else (c4.summary if c4 else None) or {}
    mono_summary = data.timing_mono[1] if data.timing_mono else data.mono_summary or {}
    spans = [run_summary.get("duration_s"), mono_summary.get("duration_s")]
    lines += [f"| run | ours [s] | simulated [s] | ours per simulated second [s/s] | from | paper [s], "
              f"{PAPER['wall_span_s']:g} s simulated | paper per simulated second [s/s] |", "|---|---|---|---|---|---|---|"]
    for (name, ours, src, paper), span in zip(rows, spans, strict=True):
        per = f"{ours / float(span):.3g}" if ours is not None and span else "-"
        lines.append(f"| {name} | {'-' if ours is None else f'{ours:.2f}'} | {'-' if span is None else f'{float(span):g}'} "
                     f"| {per} | {src} | {paper:.2f} | {paper / PAPER['wall_span_s']:.3g} |")
    if any(span is not None and not math.isclose(float(span), PAPER["wall_span_s"]) for span in spans):
        lines += ["", f"Our simulated span differs from the paper's {PAPER['wall_span_s']:g} s: compare the per-second "
                  "columns, not the totals."]
    if compute[0] is not None:
        lines += ["", f"The monolithic run's stepping alone (compute_s in its summary.json): {float(compute[0]):.2f} s."]
    co, mo = rows[0][1], rows[1][1]
    if co is not None and mo:
        lines += ["", f"Co-simulation over monolithic: ours {co / mo:.3g}, the paper's "
                  f"{PAPER['wall_cosim_s'] / PAPER['wall_mono_s']:.3g}."]
    lines += ["", f"The paper's times ran on an {PAPER['wall_cpu']} (sec. 4); ours on this machine. Our times are "
              "wall_time_s of each run's summary.json: the run loop with its output writing, without process start and "
              "JIT loading. The paper's 26.26 s "
              "measures its co-simulation of two programs exchanging data; the distributed three-process run "
              "(cosim launch) is the comparable one, the in-process run has no transport. Whether the paper's "
              "monolithic model ran at 1e-4 s or at 1e-5 s the text does not say; ours runs at the micro step shown."]
    if data.timing_run is not None:
        summ = data.timing_run[1]
        n = summ.get("rows", 0) - 1
        if n > 0:
            lines += ["", f"Per macro step of the timing run: {float(summ['wall_time_s']) / n * 1e3:.3g} ms "
                      f"({summ.get('mean_iterations', 1.0):.3g} iterations per step)."]
    others = [c for c in data.cases if math.isclose(c.h, 1e-4, rel_tol=1e-9) and c.summary and
              (c.scheme != s or data.timing_run is not None)]
    if others:
        lines += ["", "In-process runs at h = 1e-4 s in the sweep (in parallel with the other cases): " + ", ".join(
            f"{c.scheme} {float((c.summary or {}).get('wall_time_s', float('nan'))):.2f} s" for c in others) + "."]
    return lines + [""]


def _rank_correlation(x: list[float], y: list[float]) -> float | None:
    """Spearman's rho (no ties expected in these sweeps)."""
    if len(x) < 3:
        return None
    rx, ry = (np.argsort(np.argsort(np.asarray(v))).astype(float) for v in (x, y))
    rx -= rx.mean()
    ry -= ry.mean()
    den = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
    return float((rx * ry).sum() / den) if den else None


def _energy_tracking(data: ReportData) -> list[str]:
    """Over which range of h the absolute energy residual ranks the runs as the coupling error does."""
    out = []
    for scheme in data.schemes():
        ok = [c for c in data.ok_cases(scheme) if (c.metrics or {}).get("energy_residual_abs_J") is not None]
        parts = []
        for top in (2e-4, 1e-3, float("inf")):
            sel = [c for c in ok if c.h <= top * (1 + 1e-9)]
            rho = _rank_correlation([float((c.metrics or {})["energy_residual_abs_J"]) for c in sel],
                                    [_mte_abs(c) for c in sel])
            if rho is not None:
                parts.append(f"rho = {rho:.2f} over h = {sel[0].h:g}-{sel[-1].h:g} s ({len(sel)} runs)")
        if parts:
            out.append(f"- {scheme}: rank correlation of the absolute energy residual with the coupling error (eq. 2 "
                       "absolute): " + "; ".join(dict.fromkeys(parts)) + ".")
    return out + ([""] if out else [])


def _iterations_energy(data: ReportData) -> list[str]:
    lines = ["## Iterations per step and energy residual", "",
             "| scheme | h [s] | mean iterations per step | max iterations | steps not converged | "
             "interface energy residual, signed sum [J] | sum of per-step absolute values [J] | wall time [s] (in "
             "parallel) |", "|---|---|---|---|---|---|---|---|"]
    for c in sorted(data.cases, key=lambda c: (data.schemes().index(c.scheme), c.h)):
        su, m = c.summary or {}, c.metrics or {}
        it = m.get("mean_iterations", su.get("mean_iterations"))
        en = m.get("energy_residual_J", su.get("energy_residual_J"))
        wt = su.get("wall_time_s")
        if not c.ok:
            it = f"{c.status} (no result)"
        elif it is not None:
            it = f"{float(it):.3f}"
        lines.append(f"| {c.scheme} | {c.h:g} | {'-' if it is None else it} | {su.get('max_iterations', '-')} | "
                     f"{su.get('not_converged_steps', '-')} | {_e(en)} | {_e(m.get('energy_residual_abs_J'))} | "
                     f"{'-' if wt is None else f'{wt:.2f}'} |")
    lines += ["", "Energy residual: over the run, the work of the coupling force on the robot minus the work of the "
              "coupling force along the robot's motion as the workpiece side saw it (zero for a monolithic run; the "
              "paper does not use it, sec. 4). The signed sum cancels between steps; the sum of the per-step absolute "
              "values is the one to read.", ""]
    lines += _energy_tracking(data)
    for scheme in data.schemes():
        ok = data.ok_cases(scheme)
        if ok:
            its = [float((c.metrics or {}).get("mean_iterations") or 1.0) for c in ok]
            ens = [abs(float((c.metrics or {}).get("energy_residual_J", 0.0))) for c in ok]
            lines.append(f"- {scheme}: {min(its):.3g}-{max(its):.3g} iterations per step, |energy residual| "
                         f"{min(ens):.2e}-{max(ens):.2e} J over h = {ok[0].h:g}-{ok[-1].h:g} s.")
    return lines + [""]


CAPTIONS = {
    "fig04_workpiece_xy": "Fig. 4: workpiece x and y displacement (q7, q8), co-simulation (dashed) over the monolithic "
                          "reference.",
    "fig06_robot_xy": "Fig. 6: robot x and y deflection from the commanded base (q1, q2), co-simulation over monolithic.",
    "fig07_robot_acceleration_x": "Fig. 7: robot acceleration along x. The paper's Fig. 7 is the commanded motion's "
                                  "acceleration (q4, triangular profile, sec. 4): here the second central difference of "
                                  "q4 at the micro step. Grey/dashed: the robot mass's absolute acceleration, "
                                  "numpy.gradient (second-order central differences) of v_r,x, monolithic and "
                                  "co-simulation.",
    "fig08_error_workpiece_x": "Fig. 8: eq. 1 error of the workpiece x displacement (q7).",
    "fig09_error_workpiece_y": "Fig. 9: eq. 1 error of the workpiece y displacement (q8).",
    "fig10_error_robot_x": "Fig. 10: eq. 1 error of the robot x deflection (q1).",
    "fig11_error_robot_y": "Fig. 11: eq. 1 error of the robot y deflection (q2).",
    "fig12_mte_vs_h": "Fig. 12: mean total error (eq. 2, absolute variant) against h; solid: total error (against the "
                      "converged reference), dashed: coupling error (against mono at the same micro step), dotted: the "
                      "discretisation error of that mono, band: below the converged reference's own error; red "
                      "crosses: failed or diverged runs; star: the paper's Table 2 value.",
    "iterations_energy": "Mean iterations per macro step and |interface energy residual| against h, per scheme.",
}


def markdown(data: ReportData, written: list[str]) -> str:
    sw = data.sweep
    t2 = data.table2_case()
    lines = [
        "# Co-simulation against the monolithic reference: the paper's figures and tables", "",
        f"Sweep `{data.sweep_dir}` of `{sw.get('scenario')}`" + (
            f" with overrides `{' '.join(sw.get('overrides') or [])}`" if sw.get("overrides") else "") +
        f"; reference `{data.mono_dir}`; {len(data.cases)} runs, schemes {', '.join(data.schemes())}, "
        f"h = {', '.join(f'{h:g}' for h in sorted({c.h for c in data.cases}))} s. Default scheme (cosim.scheme of the "
        f"scenario): {data.default_scheme}. Figs. 4-11 and Table 2 use {t2.label if t2 else '(none)'}.", "",
        "Paper: Dantinne et al., *Performance and efficiency of co-simulation for milling operations in robotic "
        "machining*, sec. 4.", "",
        "## Findings (computed from the runs)", "",
    ]
    lines += [f"- {s}" for s in findings(data)]
    lines += ["", "## Where our curve departs from the paper's, and why", ""]
    lines += [f"- {s}" for s in departures(data)]
    lines += [""]
    lines += _table2(data)
    lines += _fig12_table(data)
    lines += _wall_times(data)
    lines += _iterations_energy(data)
    lines += ["## Figures", ""]
    for stem in written:
        lines += [f"![{CAPTIONS.get(stem, stem)}](figures/{stem}.png)", "", f"*{CAPTIONS.get(stem, stem)}*", ""]
    if data.problems:
        lines += ["## Problems with the input", ""] + [f"- {p}" for p in data.problems] + [""]
    return "\n".join(lines)


@dataclass
class ReportResult:
    path: Path
    figures: list[Path]
    problems: list[str]


def write_report(sweep_dir: str | Path, out_dir: str | Path | None = None, timing_run: str | Path | None = None,
                 timing_mono: str | Path | None = None, dpi: int = 110,
                 converged: str | Path | None = None) -> ReportResult:
    """Write ``OUT/report.md`` and ``OUT/figures/*.png`` (OUT defaults to the sweep directory).
    Raises ReportError when sweep.json is unusable; other problems are returned (and listed in
    the report) after everything that could be written has been."""
    data = load(sweep_dir, timing_run, timing_mono, converged)
    out = Path(out_dir) if out_dir is not None else Path(sweep_dir)
    figdir = out / "figures"
    figdir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for stem, fig in figures(data).items():
        path = figdir / f"{stem}.png"
        fig.savefig(path, dpi=dpi)
        written.append(path)
    report = out / "report.md"
    report.write_text(markdown(data, [p.stem for p in written]), encoding="utf-8")
    return ReportResult(report, written, data.problems)
