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
         timing_mono: str | Path | None = None) -> ReportData:
    """Read a sweep directory. Raises ReportError when sweep.json is unusable; other problems
    (a missing run directory, a truncated series) are collected in ``problems``."""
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
    """Periods of the model that set how coarse h may be (from the validated scenario, file units)."""
    tool, rob, wp, cut, tr = sc["tool"], sc["robot"], sc["workpiece"], sc["cutting"], sc["trajectory"]
    m_tip = 0.5 * tool["mass_kg"]
    m_rob = rob["mass_kg"] + 0.5 * tool["mass_kg"]
    f_tool = math.sqrt(tool["stiffness_N_mm"][0] * 1e3 / m_tip) / (2 * math.pi)
    f_rob = math.sqrt(rob["stiffness_N_mm"][0] * 1e3 / m_rob) / (2 * math.pi)
    f_wp = math.sqrt(wp["stiffness_N_mm"][0] * 1e3 / wp["mass_kg"]) / (2 * math.pi)
    v = cut["feed_per_tooth_mm"] * 1e-3 * tool["flutes"] * cut["spindle_speed_rpm"] / 60.0
    return {
        "tooth_period_s": 60.0 / (cut["spindle_speed_rpm"] * tool["flutes"]),
        "tool_mode_Hz": f_tool, "robot_mode_Hz": f_rob, "workpiece_mode_Hz": f_wp,
        "tool_mass_kg": tool["mass_kg"], "ramp_time_s": tr["ramp_time_s"],
        "peak_accel_m_s2": 2.0 * v / tr["ramp_time_s"], "feed_m_s": v,
        "robot_zeta": rob["damping_ratio"][0], "tool_zeta": tool["damping_ratio"][0],
        "workpiece_zeta": wp["damping_ratio"][0],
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
                    "mte": m.get("mean_total_error_m"), "mte_abs": m.get("mean_total_abs_error_m")})
    return out


def fig_mte(points: list[dict[str, Any]], paper: dict[str, Any] = PAPER) -> Figure:
    """Fig. 12: mean total error (eq. 2) against h, one line per scheme; failed and diverged runs marked."""
    fig, axes = _figure(1, 4.8)
    ax = axes[0]
    schemes = list(dict.fromkeys(p["scheme"] for p in points))
    finite = [abs(p[k]) for p in points for k in ("mte", "mte_abs")
              if p["status"] == "ok" and p[k] is not None and math.isfinite(p[k]) and p[k] != 0]
    finite += list(paper["fig12_points_m"].values())
    top = max(finite) * 30 if finite else 1.0
    for scheme in schemes:
        color: Any = SCHEME_COLORS.get(scheme)
        ok = sorted((p for p in points if p["scheme"] == scheme and p["status"] == "ok"), key=lambda p: p["h"])
        h = np.array([p["h"] for p in ok])
        signed = np.array([p["mte"] for p in ok], dtype=float)
        absv = np.array([p["mte_abs"] for p in ok], dtype=float)
        (line,) = ax.loglog(h, np.abs(signed), "-", color=color, lw=1.5, label=f"{scheme}: |eq. 2| (signed sum)")
        color = line.get_color()
        ax.loglog(h[signed > 0], signed[signed > 0], "o", color=color)
        ax.loglog(h[signed <= 0], np.abs(signed[signed <= 0]), "o", mfc="white", color=color)
        ax.loglog(h, absv, "--", color=color, lw=1.0, label=f"{scheme}: mean total |error| (absolute variant)")
    bad = [p for p in points if p["status"] != "ok"]
    if bad:
        ys = [abs(p["mte"]) if p["mte"] is not None and math.isfinite(p["mte"]) and abs(p["mte"]) < top else top
              for p in bad]
        ax.loglog([p["h"] for p in bad], ys, "x", color="red", ms=10, mew=2.5,
                  label="failed or diverged (at the top: no result; reason in the report)")
        for p, y in zip(bad, ys, strict=True):
            ax.annotate(f"{p['scheme']} {p['status']}", (p["h"], y), fontsize=7, color="red",
                        textcoords="offset points", xytext=(4, -10))
    for h, v in paper["fig12_points_m"].items():
        ax.loglog([h], [v], "*", color="black", ms=12, label=f"paper, Table 2 (h = {h:g} s): {v:.1e} m")
    ax.axvspan(min([p["h"] for p in points] + [1e-5]) / 1.5, 1e-4, color="0.9", zorder=0,
               label="paper: error 'does not evolve substantially' here")
    ax.plot([], [], "o", color="0.3", label="filled: eq. 2 > 0, open: eq. 2 < 0")
    ax.set_xlabel("macro step h [s]")
    ax.set_ylabel("mean total error, eq. 2 [m]")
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
    out["fig12_mte_vs_h"] = fig_mte(_mte_points(data.cases))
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


def findings(data: ReportData) -> list[str]:
    """The statements the report makes about Fig. 12, each computed from the runs."""
    out: list[str] = []
    s = data.default_scheme
    c5, c4, c3 = _near(data, s, 1e-5), _near(data, s, 1e-4), _near(data, s, 1e-3)
    paper_floor = PAPER["table2_m"]["mte"]
    peak_q1 = float(np.abs(data.mono["q1_m"]).max()) if data.mono is not None else None
    if c5 and c4:
        d = abs(_mte(c4) - _mte(c5))
        rel = d / abs(_mte(c5)) if _mte(c5) != 0 else float("inf")
        text = (f"Default scheme ({s}): from h = 1e-5 to 1e-4 s the mean total error (eq. 2) goes from {_e(_mte(c5))} "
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
        out.append(
            f"Level at the paper's h = 1e-5 s: our mean total error is {_e(ours)} m ({t2.label}) against the paper's "
            f"{paper['mte']:.1e} m, {abs(ours) / paper['mte']:.1e} times theirs. In our code the monolithic reference and "
            "the co-simulation share the integrator (Newmark average acceleration) and the micro step, so at h = micro "
            "step a converged co-simulation differs from the reference only by the coupling tolerance. "
            + _below_1e4(data) + "The paper's curve is flat there at 7.9e-7 m, so "
            "its floor comes from something other than the exchange interval. Its co-simulation "
            "(Easydyn + Dystamill) and its monolithic model are different programs, and the paper deactivates the "
            "tool spring/damper out of the cut (sec. 4), which we do not need to (the force vanishes with the "
            "geometry). We cannot check from the paper's text which of these sets its floor.")
        ratio_p = paper["q7_m"] / paper["q1_m"]
        ratio_o = r["q7_m"] / r["q1_m"] if r["q1_m"] > 0 else float("inf")
        c3 = _near(data, data.default_scheme, 1e-3)
        text = (f"Which body carries the error: in the paper RMSE_7 / RMSE_1 (workpiece x over robot x) = {ratio_p:.3g}; "
                f"ours = {ratio_o:.3g} at {t2.label}")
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
        out.append(
            "Choices the paper leaves open that move our curve (docs/model.md, scenarios/paper.toml): tool mass "
            f"{ts['tool_mass_kg']:g} kg (sets the tool mode above; the paper gives no mass), damping ratios robot "
            f"{ts['robot_zeta']:g}, tool {ts['tool_zeta']:g}, workpiece {ts['workpiece_zeta']:g} (the paper: 'tuned to get "
            f"an admissible behaviour'), trajectory: a {ts['ramp_time_s']:g} s triangular-acceleration ramp to "
            f"{ts['feed_m_s'] * 1e3:.4g} mm/s (peak {ts['peak_accel_m_s2']:.3g} m/s²), which sets the robot's "
            "acceleration-reaction deflection and the tool's entry time. The paper gives neither its ramp nor its "
            "start position (Fig. 5 is not reproduced in text).")
    return out


def _table2(data: ReportData) -> list[str]:
    t2 = data.table2_case()
    lines = ["## Table 2: RMSE and mean total error", ""]
    if t2 is None:
        return lines + ["No run of the sweep completed: nothing to compare.", ""]
    others = [c for c in (data.case(s, t2.h) for s in data.schemes() if s != t2.scheme) if c is not None and c.ok]
    head = f"| indicator [m] | paper (h = {PAPER['table2_h_s']:g} s) | ours, {t2.label} | ours / paper |"
    sep = "|---|---|---|---|"
    for c in others:
        head += f" ours, {c.label} |"
        sep += "---|"
    lines += [head, sep]
    for key, name in TABLE2_ROWS:
        def val(c: Case, k: str = key) -> float:
            m = c.metrics or {}
            return float(m["mean_total_error_m"]) if k == "mte" else float(m["rmse_m"][k])
        v = val(t2)
        row = f"| {name} | {PAPER['table2_m'][key]:.1e} | {_e(v)} | {abs(v) / PAPER['table2_m'][key]:.1e} |"
        for c in others:
            row += f" {_e(val(c))} |"
        lines.append(row)
    m = t2.metrics or {}
    lines += ["", f"Mean total error, absolute variant (sum of |ε| over the dofs and instants, / N_inc): "
              f"{_e(m.get('mean_total_abs_error_m'))} m ({t2.label}). The paper's h = 1e-5 s is Table 1's; "
              f"N_inc = {m.get('n_inc')} instants.", ""]
    if not math.isclose(t2.h, PAPER["table2_h_s"], rel_tol=1e-9):
        lines += [f"Note: the sweep has no completed run of {data.default_scheme} at h = 1e-5 s; the smallest h that "
                  "ran is used.", ""]
    return lines


def _fig12_table(data: ReportData) -> list[str]:
    lines = ["## Fig. 12 data: mean total error against h", "",
             "| scheme | h [s] | status | eq. 2, signed [m] | absolute variant [m] | RMSE q1 [m] | RMSE q7 [m] | "
             "max abs error q1 [m] | reason |", "|---|---|---|---|---|---|---|---|---|"]
    for c in sorted(data.cases, key=lambda c: (data.schemes().index(c.scheme), c.h)):
        m = c.metrics or {}
        r, mx = m.get("rmse_m", {}), m.get("max_abs_error_m", {})
        status = c.status if c.ok else f"**{c.status.upper()}**"
        lines.append(f"| {c.scheme} | {c.h:g} | {status} | {_e(m.get('mean_total_error_m'))} | "
                     f"{_e(m.get('mean_total_abs_error_m'))} | {_e(r.get('q1_m'))} | {_e(r.get('q7_m'))} | "
                     f"{_e(mx.get('q1_m'))} | {(c.reason or '').replace('|', '/')} |")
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
    lines += ["| run | ours [s] | from | paper [s] |", "|---|---|---|---|"]
    for name, ours, src, paper in rows:
        lines.append(f"| {name} | {'-' if ours is None else f'{ours:.2f}'} | {src} | {paper:.2f} |")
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


def _iterations_energy(data: ReportData) -> list[str]:
    lines = ["## Iterations per step and energy residual", "",
             "| scheme | h [s] | mean iterations per step | max iterations | steps not converged | "
             "interface energy residual [J] | wall time [s] (in parallel) |", "|---|---|---|---|---|---|---|"]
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
                     f"{su.get('not_converged_steps', '-')} | {_e(en)} | {'-' if wt is None else f'{wt:.2f}'} |")
    lines += ["", "Energy residual: over the run, the work of the coupling force on the robot minus the work of the "
              "coupling force along the robot's motion as the workpiece side saw it (zero for a monolithic run; the "
              "paper does not use it, sec. 4).", ""]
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
    "fig12_mte_vs_h": "Fig. 12: mean total error (eq. 2) against h; solid |signed sum|, dashed absolute variant; red "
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
                 timing_mono: str | Path | None = None, dpi: int = 110) -> ReportResult:
    """Write ``OUT/report.md`` and ``OUT/figures/*.png`` (OUT defaults to the sweep directory).
    Raises ReportError when sweep.json is unusable; other problems are returned (and listed in
    the report) after everything that could be written has been."""
    data = load(sweep_dir, timing_run, timing_mono)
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
