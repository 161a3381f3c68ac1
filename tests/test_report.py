"""cosim sweep + cosim report end to end on the paper scenario, shortened (same physics, 0.9 s
instead of 5 s, start 15 mm before the entry face instead of 20, so the tool cuts from 0.41 s on):
every figure and table the report promises, the physics claims of Fig. 12, and the one-line
errors of bad input."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cosim.tools import report

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
# Same physics, fewer seconds. strict + max_iterations = 4: the iterative scheme needs 5 iterations
# per step at h = 5e-3 s, so that run fails the way the paper's solver did for some h ("cannot
# process the entire simulation"); at h <= 1e-3 s it needs at most 4 and the results are unchanged.
# the built-in (round-off) tolerances, under which h = 5e-3 s needs more than 4 iterations: a failed run to report
SHORTENED = ["scenario.duration_s=0.9", "trajectory.start_x_mm=-15", "cosim.strict=true", "cosim.max_iterations=4",
             "cosim.abs_tol_position_m=1e-12", "cosim.abs_tol_velocity_m_s=1e-9", "cosim.abs_tol_force_N=1e-6"]
HS = "1e-5,1e-4,1e-3,5e-3"
SCHEMES = "iterative,jacobi"
FIGURES = ("fig04_workpiece_xy", "fig06_robot_xy", "fig07_robot_acceleration_x", "fig08_error_workpiece_x",
           "fig09_error_workpiece_y", "fig10_error_robot_x", "fig11_error_robot_y", "fig12_mte_vs_h",
           "iterations_energy")
UNIT = re.compile(r"\[[^\]]+\]")


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)


@pytest.fixture(scope="module")
def swept(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sweep") / "paper-short"
    sets = [x for kv in SHORTENED for x in ("--set", kv)]
    proc = cli("sweep", str(PAPER), "--h", HS, "--scheme", SCHEMES, "--out", str(out), "--quiet", *sets)
    assert proc.returncode == 0, proc.stderr
    proc = cli("report", str(out))
    assert proc.returncode == 0, proc.stderr
    return out


def test_every_figure_and_table_of_the_report(swept: Path) -> None:
    for stem in FIGURES:
        png = swept / "figures" / f"{stem}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
        assert png.stat().st_size > 10_000, png
    text = (swept / "report.md").read_text()
    for stem in FIGURES:
        assert f"figures/{stem}.png" in text
    # Table 2 with the paper's column beside ours
    table2 = text.split("## Table 2")[1].split("##")[0]
    assert "| paper (h = 1e-05 s) |" in table2
    # like for like: our total error (against the converged reference) beside the paper's, the coupling error
    # in a column of its own, no ratio mixing the two
    assert "total error" in table2 and "coupling error" in table2 and "ours / paper" not in table2
    for name, paper in (("RMSE_1", "8.7e-10"), ("RMSE_2", "2.3e-09"), ("RMSE_7", "1.6e-06"), ("RMSE_8", "7.2e-07"),
                        ("mean total error", "7.9e-07")):
        row = next(line for line in table2.splitlines() if line.startswith(f"| {name}"))
        assert f"| {paper} |" in row and row.count("e-") >= 3, row
    # wall times beside the paper's, with the CPU note and where ours come from
    wall = text.split("## Wall time")[1].split("##")[0]
    assert "26.26" in wall and "13.48" in wall and "i9-9900" in wall and "in parallel" in wall
    # iterations and energy per scheme
    it = text.split("## Iterations per step")[1].split("##")[0]
    for scheme in ("iterative", "jacobi"):
        assert f"- {scheme}:" in it and "energy residual" in it
    # the failed run is marked, with its reason, in the Fig. 12 table and the findings
    fig12 = text.split("## Fig. 12 data")[1].split("##")[0]
    rows = [line for line in fig12.splitlines() if line.startswith("| iterative | 0.005 |")]
    assert len(rows) == 1 and "**FAILED**" in rows[0] and "not converged" in rows[0], rows
    assert "iterative, h = 0.005 s failed" in text
    # the departures from the paper, with numbers from the data and the open model choices
    dep = text.split("## Where our curve departs")[1].split("##")[0]
    for word in ("tool mass 0.1 kg", "damping ratios", "ramp", "7.9e-07", "tooth passing period"):
        assert word in dep, word


def _labelled(fig: object) -> None:
    axes = fig.axes  # type: ignore[attr-defined]
    assert axes
    for ax in axes:
        assert ax.get_title(), "axes without a title"
        assert UNIT.search(ax.get_xlabel()) and UNIT.search(ax.get_ylabel()), (ax.get_xlabel(), ax.get_ylabel())
        legend = ax.get_legend()
        assert legend is not None and legend.get_texts(), f"no legend on {ax.get_title()!r}"


def test_figures_have_titles_units_and_legends(swept: Path) -> None:
    data = report.load(swept)
    assert data.problems == [] and data.default_scheme == "iterative"
    figs = report.figures(data)
    assert set(figs) == set(FIGURES)
    for stem, fig in figs.items():
        _labelled(fig)
        assert fig.get_suptitle() or fig.axes[0].get_title(), stem
    # Fig. 7 draws the commanded (triangular) acceleration the paper plots: peak 2 v_f / ramp = 0.244 m/s^2
    _, a = report.commanded_acceleration(data.mono)  # type: ignore[arg-type]
    assert abs(a.max() - 2 * 48.75e-3 / 0.4) < 1e-3
    # Fig. 12 marks the failed run with its own legend entry
    texts = [t.get_text() for t in figs["fig12_mte_vs_h"].axes[0].get_legend().get_texts()]
    assert any("failed" in t for t in texts) and any("paper" in t for t in texts)
    assert any("total" in t for t in texts) and any("coupling" in t for t in texts)
    assert any("reference's own error" in t for t in texts)


def test_fig12_physics_claims(swept: Path) -> None:
    runs = json.loads((swept / "sweep.json").read_text())["runs"]
    mte = {(r["scheme"], r["h"]): r["metrics"]["mean_total_error_m"] for r in runs if r["status"] == "ok"}
    mte_abs = {(r["scheme"], r["h"]): r["metrics"]["mean_total_abs_error_m"] for r in runs if r["status"] == "ok"}
    s = "iterative"  # cosim.scheme of scenarios/paper.toml
    # Below 1e-4 s the default scheme's error changes little: by less than 1 % of its value at 1e-3 s and
    # less than 1 % of the paper's 7.9e-7 m (relative to its own 1e-5 s value it changes a lot, since
    # that value is round-off: the report says so).
    change = abs(mte[s, 1e-4] - mte[s, 1e-5])
    assert change < 0.01 * abs(mte[s, 1e-3]) and change < 0.01 * 7.9e-7, (mte[s, 1e-5], mte[s, 1e-4], mte[s, 1e-3])
    # it grows above: at 1e-3 s by more than a factor 100 over 1e-4 s, in both variants
    assert abs(mte[s, 1e-3]) > 100 * abs(mte[s, 1e-4]) and mte_abs[s, 1e-3] > 100 * mte_abs[s, 1e-4]
    # the best scheme stays bounded at 1e-3 s
    best = min(v for (_, h), v in mte_abs.items() if h == 1e-3)
    assert np.isfinite(best) and best < 1e-3
    best_signed = min((abs(v) for (_, h), v in mte.items() if h == 1e-3))
    assert best_signed < 1e-5


def test_bad_input_is_one_line_and_exit_2(swept: Path, tmp_path: Path) -> None:
    def one_line(proc: subprocess.CompletedProcess[str], *words: str) -> None:
        assert proc.returncode == 2, proc.stderr
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, proc.stderr
        for w in words:
            assert w in proc.stderr, (w, proc.stderr)

    one_line(cli("report", str(tmp_path)), "sweep.json", "expected")
    one_line(cli("report", str(tmp_path / "nowhere")), "nowhere", "expected")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "sweep.json").write_text("{not json")
    one_line(cli("report", str(broken)), "sweep.json", "unreadable")
    # a missing run directory: one line naming it, and the rest of the report is still written
    cut = tmp_path / "cut"
    shutil.copytree(swept, cut, ignore=shutil.ignore_patterns("figures", "report.md", "jacobi_h0.0001"))
    entry = json.loads((cut / "sweep.json").read_text())
    for r in entry["runs"]:
        r["dir"] = str(cut / Path(r["dir"]).name)
    entry["reference"] = str(cut / "mono")
    (cut / "sweep.json").write_text(json.dumps(entry))
    one_line(cli("report", str(cut)), "jacobi_h0.0001", "missing run directory")
    assert (cut / "report.md").exists() and (cut / "figures" / "fig12_mte_vs_h.png").exists()
    assert "## Problems with the input" in (cut / "report.md").read_text()
    # a truncated series: named, with what was expected
    shutil.copytree(swept / "jacobi_h0.0001", cut / "jacobi_h0.0001")
    npy = cut / "iterative_h1e-05" / "timeseries.npy"
    npy.write_bytes(npy.read_bytes()[: npy.stat().st_size // 2])
    one_line(cli("report", str(cut)), str(npy), "truncated")
    assert (cut / "figures" / "fig12_mte_vs_h.png").exists()
    # a bad --timing-run
    one_line(cli("report", str(swept), "--out", str(tmp_path / "r"), "--timing-run", str(tmp_path / "no-run")),
             "no-run", "expected")
