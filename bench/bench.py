"""The whole benchmark in one run on this machine: raw Zenoh round trip, the monolithic run, the
in-process and the distributed co-simulation per macro step at h = 1e-4 and 1e-5 s for each scheme,
and the overheads of the MCAP recording and of the live Rerun view. Prints a markdown table and
writes JSON (the README's performance table is this output).

    python bench/bench.py [--quick] [--out bench/results/bench.json]

Overheads are ratios of runs interleaved in the same invocation (plain, recorded, recorded + view,
repeated, medians), because this shared 2-core VM drifts by +-20 % between minutes.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from bench_cosim import measure as in_process  # noqa: E402
from bench_physics import cpu_model, run_child  # noqa: E402
from bench_transport import codec_cost, distributed, zenoh_rtt  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"
SHORT = ROOT / "scenarios" / "short.toml"
SCHEMES = ("jacobi", "gauss-seidel", "iterative")
PAPER_COSIM_S, PAPER_MONO_S = 26.26, 13.48  # Dantinne et al., 5 s at h = 1e-4 s, Intel i9-9900


def mono(quick: bool) -> dict[str, float]:
    """``cosim mono`` on the paper scenario (5 s at 1e-5 s), without and with its MCAP."""
    cosim = [sys.executable, "-m", "cosim.cli"]
    sets = ["--set", "scenario.duration_s=0.5"] if quick else []
    out: dict[str, float] = {}
    env = dict(os.environ)
    with tempfile.TemporaryDirectory() as tmp:
        run_child([*cosim, "mono", str(SHORT), "--out", f"{tmp}/warm", "--quiet", "--no-record"], env)
        for tag, extra in (("plain", ["--no-record"]), ("recorded", [])):
            child = run_child([*cosim, "mono", str(PAPER), "--out", f"{tmp}/{tag}", "--quiet", *extra, *sets], env)
            summary = json.loads(Path(f"{tmp}/{tag}/summary.json").read_text())
            out[f"{tag}_process_s"] = child.wall_s
            out[f"{tag}_stepping_s"] = summary["compute_s"]
            out["duration_s"] = summary["duration_s"]
            if tag == "recorded":
                out["mcap_mb"] = Path(f"{tmp}/{tag}/run.mcap").stat().st_size / 1e6
    return out


def overheads(repeats: int, duration: float) -> list[dict[str, float]]:
    """Per scheme: per-step time of plain, recorded and recorded + viewed runs, interleaved."""
    rows = []
    for scheme in ("jacobi", "iterative"):
        times: dict[str, list[float]] = {"plain": [], "recorded": [], "viewed": []}
        for _ in range(repeats):
            times["plain"].append(distributed(scheme, 1e-4, duration, record=False)["per_step_us"])
            times["recorded"].append(distributed(scheme, 1e-4, duration, record=True)["per_step_us"])
            times["viewed"].append(distributed(scheme, 1e-4, duration, record=True, view=True)["per_step_us"])
        med = {k: statistics.median(v) for k, v in times.items()}
        low = {k: min(v) for k, v in times.items()}  # the least disturbed run of each kind
        rows.append({"scheme": scheme, "runs": times, "median_us": med, "min_us": low,
                     "recording_pct": 100 * (med["recorded"] / med["plain"] - 1),
                     "view_pct": 100 * (med["viewed"] / med["recorded"] - 1),
                     "recording_min_pct": 100 * (low["recorded"] / low["plain"] - 1),
                     "view_min_pct": 100 * (low["viewed"] / low["recorded"] - 1)})
        print(f"overheads {scheme}: {med}", file=sys.stderr, flush=True)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tenth of the simulated time everywhere (smoke run)")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats of the overhead runs")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "bench.json")
    ap.add_argument("--only-overheads", action="store_true",
                    help="re-measure the observer overheads only, into the existing --out file")
    args = ap.parse_args()
    if args.only_overheads:
        res = json.loads(args.out.read_text(encoding="utf-8"))
        res["overheads"] = overheads(args.repeats, 0.45)
        res["overheads_date"] = datetime.now(UTC).isoformat()
        res["command"] = "python bench/bench.py, overheads re-measured with --only-overheads --repeats " \
                         f"{args.repeats} on {res['overheads_date'][:10]}"
        res["markdown"] = table(res)
        print(res["markdown"])
        args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
        return 0
    scale = 0.1 if args.quick else 1.0
    started = time.perf_counter()
    res: dict = {"date": datetime.now(UTC).isoformat(), "cpu": cpu_model(), "quick": args.quick,
                 "command": "python bench/bench.py" + (" --quick" if args.quick else "")}
    res["codec_us"] = codec_cost()
    res["zenoh_rtt"] = zenoh_rtt()
    print(f"zenoh: {res['zenoh_rtt']}", file=sys.stderr, flush=True)
    res["mono"] = mono(args.quick)
    print(f"mono: {res['mono']}", file=sys.stderr, flush=True)
    # in-process: the paper scenario at 1e-4 s; at 1e-5 s the short one (same physics, a 10 mm block,
    # cutting from 0.13 s), so that the iterative scheme iterates as it does in the cut
    cases = ((PAPER, 1e-4, 5.0 * scale), (SHORT, 1e-5, 0.45 * scale))
    res["in_process"] = []
    with tempfile.TemporaryDirectory() as tmp:
        in_process(PAPER, ["scenario.duration_s=0.01"], Path(tmp) / "warm")
        for path, h, duration in cases:
            for scheme in SCHEMES:
                m = in_process(path, [f"scenario.duration_s={duration}", f"cosim.macro_step_s={h}",
                                      f"cosim.scheme={scheme}"], Path(tmp) / "run")
                m.update(h=h, scheme=scheme, duration_s=duration, scenario=path.name)
                res["in_process"].append(m)
                print(f"in-process {scheme} h={h:g}: {m['per_step_us']:.1f} us/step", file=sys.stderr, flush=True)
    # distributed: three processes on loopback, recording on (the default), the paper scenario
    res["distributed"] = []
    for path, h, duration in cases:
        for scheme in SCHEMES:
            d = distributed(scheme, h, duration, record=True, scenario=path)
            res["distributed"].append(d)
            print(f"distributed {scheme} h={h:g}: {d['per_step_us']:.0f} us/step", file=sys.stderr, flush=True)
    res["overheads"] = overheads(args.repeats, 0.45 * (0.5 if args.quick else 1.0))
    res["bench_wall_s"] = time.perf_counter() - started
    res["markdown"] = table(res)
    print(res["markdown"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    print(f"\nresults -> {args.out}", file=sys.stderr)
    return 0


def table(res: dict) -> str:
    m, rtt = res["mono"], res["zenoh_rtt"]
    repeats = len(res["overheads"][0]["runs"]["plain"])
    lines = [f"Benchmark of {res['date'][:10]} on {res['cpu']} (2 cores), `{res['command']}`", "",
             f"- Zenoh round trip, two Python processes on loopback: median {rtt['median_us']:.0f} us, "
             f"p99 {rtt['p99_us']:.0f} us; codec encode + decode of a step message {res['codec_us']:.1f} us",
             f"- `cosim mono` paper scenario, {m['duration_s']:g} s at 1e-5 s: {m['plain_stepping_s']:.2f} s stepping, "
             f"{m['plain_process_s']:.2f} s process (paper: {PAPER_MONO_S} s at 1e-4 s on an i9-9900); with its "
             f"MCAP ({m['mcap_mb']:.0f} MB) {m['recorded_process_s']:.2f} s process", "",
             "| scheme | h [s] | scenario, simulated [s] | in-process [us/step] | in-process, whole run [s] | "
             "distributed [us/step] | distributed, whole run [s] | iterations/step |",
             "|---|---|---|---|---|---|---|---|"]
    for ip, d in zip(res["in_process"], res["distributed"], strict=True):
        lines.append(f"| {ip['scheme']} | {ip['h']:g} | {ip['scenario']}, {ip['duration_s']:g} | {ip['per_step_us']:.0f} | "
                     f"{ip['wall_s']:.2f} | {d['per_step_us']:.0f} | {d['stepping_s']:.1f} | "
                     f"{d['mean_iterations']:.2f} |")
    lines += ["", f"Paper, 5 s at h = 1e-4 s on an i9-9900: co-simulation {PAPER_COSIM_S} s, monolithic {PAPER_MONO_S} s.",
              "", f"Observer overheads: short scenario, h = 1e-4 s, three processes, {repeats} "
              "interleaved runs of each kind, median (min) per macro step:", "",
              "| scheme | plain [us/step] | MCAP recorded [us/step] | recorded + Rerun view (save) [us/step] | "
              "recording | view on top of it |", "|---|---|---|---|---|---|"]
    for o in res["overheads"]:
        med, low = o["median_us"], o["min_us"]
        lines.append(f"| {o['scheme']} | {med['plain']:.0f} ({low['plain']:.0f}) | {med['recorded']:.0f} "
                     f"({low['recorded']:.0f}) | {med['viewed']:.0f} ({low['viewed']:.0f}) | "
                     f"{o['recording_pct']:+.0f} % ({o['recording_min_pct']:+.0f} %) | "
                     f"{o['view_pct']:+.0f} % ({o['view_min_pct']:+.0f} %) |")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
