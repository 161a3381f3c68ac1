"""Accuracy machinery on this machine: the cost of the converged reference, how well it does against a
much finer run, and the margin of the chip-crossing search.

    python bench/bench_accuracy.py [--only-reference | --only-levels | --only-search] [--out bench/results/accuracy.json]

- reference: ``cosim reference scenarios/paper.toml`` (levels 1e-5 .. 1.25e-6 s, 5 s simulated), wall
  and stepping time, observed orders, estimated errors (the README quotes it; target under 60 s);
- levels: on scenarios/short.toml, mono at 1e-5 / k for k = 1, 2, 3, 4, 8, 9, 16, 32 on the 1e-5 s grid;
  every level's and several extrapolations' RMS difference to k = 32 beside their estimated error
  (whole samples per revolution at k = 3, 9 against their neighbours: the sampling beat);
- search: the smallest chip-search window with no miss per scenario and micro step, beside the one
  ``workpiece_node.cutting.search_window`` computes (their ratio is the margin).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cosim import scenario, timeseries  # noqa: E402
from cosim.tools import monolithic, reference  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
SHORT = ROOT / "scenarios" / "short.toml"
DOFS = ("q1_m", "q2_m", "q7_m", "q8_m", "tip_x_m", "fcut_x_N")


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(x[1:] ** 2)))


def bench_reference(tmp: Path) -> dict:
    out = tmp / "paper-reference"
    cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "reference", str(PAPER), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=1200, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    wall = time.perf_counter() - t0
    cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    if proc.returncode != 0:
        raise RuntimeError(proc.stderr[-2000:])
    s = json.loads((out / "summary.json").read_text())
    print(proc.stdout)
    return {"command": "cosim reference scenarios/paper.toml --out DIR", "process_wall_s": round(wall, 2),
            "process_cpu_s": round(cpu, 2), "load_average_1min_before": round(load, 2),
            "wall_s": s["wall_time_s"], "stepping_s": s["compute_s"],
            "levels": [{k: lv[k] for k in ("micro_step_s", "compute_s", "samples_per_revolution", "chip_search_misses")}
                       | {"rmse_m": lv["estimated_error"]["rmse_m"],
                          "mean_total_abs_error_m": lv["estimated_error"]["mean_total_abs_error_m"]}
                       for lv in s["levels"]],
            "observed_order": s["observed_order_all_columns"], "estimated_error": s["estimated_error"],
            "table": reference.table(s)}


def bench_levels(tmp: Path) -> dict:
    sc = scenario.load(SHORT)
    ks = (1, 2, 3, 4, 8, 9, 16, 32)
    series = {}
    for k in ks:
        d = tmp / f"k{k}"
        reference._run_level(sc, 1e-5 / k, k, d)
        series[k] = timeseries.read(d)
    truth = series[32]
    levels = {k: {q: _rms(series[k][q] - truth[q]) for q in DOFS} for k in ks[:-1]}
    extrapolations = {}
    for triple in ((1, 2, 4), (2, 4, 8), (1, 3, 9), (4, 8, 16), (1, 4, 16)):
        r = triple[1] // triple[0]
        ref, est, orders = reference.extrapolate([series[k] for k in triple], r)
        extrapolations["/".join(map(str, triple))] = {
            "actual": {q: _rms(ref[q] - truth[q]) for q in DOFS}, "estimated": {q: _rms(est[q]) for q in DOFS},
            "observed_order": {q: orders[q] for q in DOFS}}
    print("| 1e-5 / k | " + " | ".join(DOFS) + " |")
    print("|---" * (len(DOFS) + 1) + "|")
    for k, v in levels.items():
        whole = " (whole rev.)" if reference.sampling(sc, 1e-5 / k)["whole_revolution"] else ""
        print(f"| {k}{whole} | " + " | ".join(f"{v[q]:.2e}" for q in DOFS) + " |")
    for name, e in extrapolations.items():
        print(f"| R {name}: actual / estimated | " +
              " | ".join(f"{e['actual'][q]:.1e} / {e['estimated'][q]:.1e}" for q in DOFS) + " |")
    return {"scenario": "scenarios/short.toml", "truth": "mono at 1e-5/32 s", "rms_to_truth": levels,
            "extrapolations": extrapolations}


def bench_search() -> list[dict]:
    rows = []
    for path, dt in ((PAPER, 1e-5), (SHORT, 1e-5), (ROOT / "scenarios" / "light_spindle.toml", 1e-5),
                     (SHORT, 1.25e-6)):
        sc = scenario.load(path, [f"scenario.micro_step_s={dt!r}", f"cosim.macro_step_s={dt!r}"])
        computed = monolithic.Monolithic(sc).cutter.search
        lo, hi = 1, computed
        if monolithic.search_misses(sc, computed):
            rows.append({"scenario": path.name, "micro_step_s": dt, "computed": computed, "needed": None})
            continue
        while lo < hi:  # smallest window without a miss
            mid = (lo + hi) // 2
            lo, hi = (lo, mid) if monolithic.search_misses(sc, mid) == 0 else (mid + 1, hi)
        rows.append({"scenario": path.name, "micro_step_s": dt, "computed": computed, "needed": lo})
        print(f"search window {path.name} at {dt:g} s: computed {computed}, smallest without a miss {lo}")
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    only = ap.add_mutually_exclusive_group()
    for name in ("reference", "levels", "search"):
        only.add_argument(f"--only-{name}", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "accuracy.json"))
    args = ap.parse_args()
    path = Path(args.out)
    result = json.loads(path.read_text()) if path.exists() else {}
    result["date"] = datetime.now(UTC).isoformat(timespec="seconds")
    result["cpus"] = os.cpu_count()
    run_all = not (args.only_reference or args.only_levels or args.only_search)
    with tempfile.TemporaryDirectory() as tmp:
        if run_all or args.only_reference:
            result["reference"] = bench_reference(Path(tmp))
        if run_all or args.only_levels:
            result["levels"] = bench_levels(Path(tmp))
        if run_all or args.only_search:
            result["search"] = bench_search()
    path.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
