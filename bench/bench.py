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
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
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
# Dantinne et al., 5 s simulated, Intel i9-9900: the co-simulation at h = 1e-4 s; the step of the monolithic
# model is not stated in the paper (the report says the same)
PAPER_COSIM_S, PAPER_MONO_S = 26.26, 13.48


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
    """Per scheme: per-step time of plain, recorded and recorded + viewed runs, interleaved, the
    order rotating from repeat to repeat (a fixed order lets the VM's drift pose as a cost)."""
    rows = []
    kinds = {"plain": {"record": False}, "recorded": {"record": True}, "viewed": {"record": True, "view": True}}
    names = list(kinds)
    for scheme in ("jacobi", "iterative"):
        times: dict[str, list[float]] = {k: [] for k in kinds}
        for r in range(repeats):
            for kind in names[r % len(names):] + names[:r % len(names)]:
                times[kind].append(distributed(scheme, 1e-4, duration, scenario=PAPER, **kinds[kind])["per_step_us"])
        med = {k: statistics.median(v) for k, v in times.items()}
        low = {k: min(v) for k, v in times.items()}  # the least disturbed run of each kind
        rows.append({"scheme": scheme, "scenario": PAPER.stem, "duration_s": duration, "runs": times,
                     "median_us": med, "min_us": low,
                     "recording_pct": 100 * (med["recorded"] / med["plain"] - 1),
                     "view_pct": 100 * (med["viewed"] / med["recorded"] - 1),
                     "recording_min_pct": 100 * (low["recorded"] / low["plain"] - 1),
                     "view_min_pct": 100 * (low["viewed"] / low["recorded"] - 1)})
        print(f"overheads {scheme}: {med}", file=sys.stderr, flush=True)
    return rows


def auth_cost(repeats: int, duration: float) -> list[dict]:
    """Per scheme: the distributed macro step of an authenticated run as `cosim launch` makes it
    (a key of its own, the door, no seal: cosim.transport.sealing), of the same with the seal on
    every message (``COSIM_SEAL=1``, what processes started by hand or in containers on plain
    links do), of the launch way over TLS links (what a run across hosts with TLS and the door
    pays, deploy/compose.tls.yml), and of an open one (``COSIM_INSECURE=1``), paper scenario at
    h = 1e-4 s, recording on.

    The kinds run back to back in rounds, in an order shuffled for each round (a fixed order
    lets the VM's drift within a round pose as a cost). A kind's cost is the median over rounds of
    its ratio to the open run of the same round, with the 10th-90th percentile of a bootstrap of
    that median as the interval the noise leaves."""
    import random

    rng = random.Random(11)
    rows = []
    names = ("COSIM_KEY_FILE", "COSIM_INSECURE", "COSIM_SEAL", *TLS_VARS)
    saved = {k: os.environ.pop(k) for k in names if k in os.environ}
    certs = tempfile.TemporaryDirectory()
    settings = {"open": {"COSIM_INSECURE": "1"}, "authenticated": {}, "sealed": {"COSIM_SEAL": "1"},
                "tls": certificates(Path(certs.name))}
    try:
        for scheme in ("jacobi", "iterative"):
            times: dict[str, list[float]] = {k: [] for k in settings}
            cpu: dict[str, list[float]] = {k: [] for k in settings}
            orders = []
            for _ in range(repeats):
                order = list(settings)
                rng.shuffle(order)
                orders.append(order)
                for kind in order:
                    env = settings[kind]
                    os.environ.update(env)
                    d = distributed(scheme, 1e-4, duration, scenario=PAPER)
                    times[kind].append(d["per_step_us"])
                    cpu[kind].append(d["cpu_us_per_step"])
                    for k in env:
                        del os.environ[k]
                print(f"auth {scheme}: {times}", file=sys.stderr, flush=True)
            med = {k: statistics.median(v) for k, v in times.items()}
            row = {"scheme": scheme, "runs_us": times, "cpu_us": cpu, "orders": orders, "median_us": med,
                   "median_cpu_us": {k: statistics.median(v) for k, v in cpu.items()}}
            for series, tag in ((times, ""), (cpu, "cpu_")):
                for kind, _, key in AUTH_KINDS:
                    ratios = [a / o for a, o in zip(series[kind], series["open"], strict=True)]
                    boot = sorted(statistics.median(rng.choices(ratios, k=len(ratios))) for _ in range(2000))
                    row[f"{tag}{key}_pct"] = 100 * (statistics.median(ratios) - 1)
                    row[f"{tag}{key}_interval_pct"] = [100 * (boot[200] - 1), 100 * (boot[1799] - 1)]
            rows.append(row)
    finally:
        for k in names:
            os.environ.pop(k, None)
        os.environ.update(saved)
        certs.cleanup()
    return rows


TLS_VARS = ("COSIM_TLS_CA", "COSIM_TLS_CERT", "COSIM_TLS_KEY")
AUTH_KINDS = (("authenticated", "", "cost"), ("tls", "over TLS ", "tls_cost"), ("sealed", "sealed ", "sealed_cost"))


def certificates(d: Path) -> dict[str, str]:
    """A CA and a certificate it signs for 127.0.0.1, made by the commands docs/deployment.md
    gives ("TLS"), as the COSIM_TLS_* settings of every process (with them `cosim launch` wires
    its processes over TLS: what a run across hosts pays for TLS, on loopback)."""
    def run(*cmd: str) -> None:
        subprocess.run(cmd, cwd=d, check=True, capture_output=True, timeout=60)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes")
    run("openssl", "req", "-x509", *ec, "-days", "2", "-subj", "/CN=cosim CA", "-keyout", "ca.key", "-out", "ca.pem")
    run("openssl", "req", *ec, "-subj", "/CN=router", "-keyout", "router.key", "-out", "router.csr")
    (d / "san.cnf").write_text("subjectAltName=DNS:router,DNS:localhost,IP:127.0.0.1\n"
                               "extendedKeyUsage=serverAuth,clientAuth\n")
    run("openssl", "x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-days", "2", "-extfile", "san.cnf", "-out", "router.pem")
    return dict(zip(TLS_VARS, (str(d / "ca.pem"), str(d / "router.pem"), str(d / "router.key")), strict=True))


def seal_per_hop(rounds: int) -> None:
    """The seal on one hop beside the same hop open (bench/bench_seal.py -> results/seal.json),
    which the README's authentication paragraph quotes beside the whole-run figures."""
    subprocess.run([sys.executable, str(ROOT / "bench" / "bench_seal.py"), "--blocks", str(rounds)], check=True,
                   timeout=1800)


HOPS = {"jacobi": 1, "gauss-seidel": 2, "iterative": 2, "parallel-iterative": 1}  # per iteration (docs/protocol.md)
FLOOR = {1: "direct-1hop", 2: "direct-2hop"}


def whole_command(sets: list[str], scenario: Path = PAPER) -> dict[str, float]:
    """The README's main job, timed as a user sees it: ``cosim launch`` from start to exit
    (recording on, the default), plus the master's stepping time."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        args = [x for kv in sets for x in ("--set", kv)]
        child = run_child([sys.executable, "-m", "cosim.cli", "launch", str(scenario), "--out", str(out), "--quiet",
                           *args], dict(os.environ))
        s = json.loads((out / "summary.json").read_text())
    return {"sets": sets, "process_s": child.wall_s, "stepping_s": s["wall_time_s"], "status": s["status"],
            "macro_steps": s["rows"] - 1, "mean_iterations": s["mean_iterations"]}


def targets(quick: bool) -> dict[str, dict]:
    short = ["scenario.duration_s=0.5"] if quick else []
    # a warm-up launch first: the numba cache is keyed on the sources and may need a compile
    whole_command(["scenario.duration_s=0.01"], SHORT)
    return {"default_1e-4": whole_command(["cosim.macro_step_s=1e-4", *short]),
            "jacobi_1e-4": whole_command(["cosim.macro_step_s=1e-4", "cosim.scheme=jacobi", *short]),
            "default_1e-5": whole_command(short)}


def schemes_vs_floor(reps: int, duration: float, n_floor: int) -> dict:
    """Each scheme's distributed macro step (paper scenario, h = 1e-4 s, recording on) beside the
    bare Zenoh patterns with the same hops per iteration, interleaved in the same run."""
    from bench_floor import measure as floor_measure

    per: dict[str, list[dict]] = {s: [] for s in HOPS}
    floors: list[dict] = []
    for _ in range(reps):
        floors.append(floor_measure(patterns=("direct-1hop", "direct-2hop"), n=n_floor, reps=1,
                                    receive=("spin-yield",)))
        for scheme in HOPS:
            per[scheme].append(distributed(scheme, 1e-4, duration, record=True, scenario=PAPER))
            print(f"scheme {scheme}: {per[scheme][-1]['per_step_us']:.0f} us/step", file=sys.stderr, flush=True)
    floor_us = {hops: statistics.median(r["median_us"] for f in floors for r in f["rows"] if r["pattern"] == pat)
                for hops, pat in FLOOR.items()}
    rows = []
    for scheme, runs in per.items():
        step = statistics.median(r["per_step_us"] for r in runs)
        its = runs[0]["mean_iterations"]
        hops = HOPS[scheme]
        floor = floor_us[hops] * its
        rows.append({"scheme": scheme, "hops_per_iteration": hops, "iterations": its, "per_step_us": step,
                     "per_step_runs_us": [r["per_step_us"] for r in runs], "floor_us": floor,
                     "ratio": step / floor, "critical_models_us": statistics.median(r["critical_models_us"] for r in runs),
                     "ratio_without_models": (step - statistics.median(r["critical_models_us"] for r in runs)) / floor})
    return {"floor_us_per_step": floor_us, "rows": rows, "floor_runs": floors}


def _merged(command: str, clause: str) -> str:
    """``command`` with ``clause`` ("; <what> re-measured with ... on DAY") in place of an earlier
    clause about the same part."""
    head = clause.removeprefix("; ").split(" with ")[0]
    return "; ".join(c for c in command.split("; ") if not c.startswith(head)) + clause


def remeasure(out: Path, part: str, measure: Callable[[], object], note: Callable[[str], str],
              replace: bool = False, lowlatency: bool = True) -> int:
    """One part of an existing results file measured again; its command says so (``note`` of the
    day, appended to the command, or in its place with ``replace``)."""
    if lowlatency:
        os.environ.setdefault("COSIM_LOWLATENCY", "1")
    res = json.loads(out.read_text(encoding="utf-8"))
    res[part] = measure()
    res[f"{part}_date"] = datetime.now(UTC).isoformat()
    res[f"{part}_cpu"] = cpu_model()
    day = res[f"{part}_date"][:10]
    if res[f"{part}_cpu"] != res["cpu"]:  # the VM may come up on another host: say on which
        day += f" on {res[f'{part}_cpu']}"
    # ``replace``: the head clause (what ran the rest) is replaced, the other parts' clauses kept
    res["command"] = ("; ".join([note(day), *res["command"].split("; ")[1:]]) if replace
                      else _merged(res["command"], note(day)))
    res["markdown"] = table(res)
    print(res["markdown"])
    out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a tenth of the simulated time everywhere (smoke run)")
    ap.add_argument("--repeats", type=int, default=3, help="interleaved repeats of the overhead runs")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "bench.json")
    ap.add_argument("--no-peers", action="store_true", help="skip HELICS and mosaik (the bench extra)")
    ap.add_argument("--only-floor", action="store_true",
                    help="re-measure each scheme beside the floor patterns only, into the existing --out file")
    ap.add_argument("--only-targets", action="store_true",
                    help="re-measure the whole-command targets only, into the existing --out file")
    ap.add_argument("--only-overheads", action="store_true",
                    help="re-measure the observer overheads only, into the existing --out file")
    ap.add_argument("--only-auth", action="store_true",
                    help="re-measure the cost of authentication only, into the existing --out file")
    args = ap.parse_args()
    if args.only_auth:
        seal_per_hop(10)
        return remeasure(args.out, "auth", lambda: auth_cost(args.repeats, 2.0),
                         lambda day: f"; authentication cost measured with --only-auth --repeats {args.repeats} on {day}")
    if args.only_floor:
        return remeasure(args.out, "vs_floor", lambda: schemes_vs_floor(3, 5.0, 20000),
                         lambda day: f"; schemes beside the floor re-measured with --only-floor on {day}")
    if args.only_targets:
        return remeasure(args.out, "targets", lambda: targets(False),
                         lambda day: f"python bench/bench.py, targets re-measured with --only-targets on {day}",
                         replace=True)
    if args.only_overheads:
        return remeasure(args.out, "overheads", lambda: overheads(args.repeats, 2.0),
                         lambda day: f"; overheads re-measured with --only-overheads --repeats {args.repeats} on {day}",
                         lowlatency=False)
    scale = 0.1 if args.quick else 1.0
    started = time.perf_counter()
    res: dict = {"date": datetime.now(UTC).isoformat(), "cpu": cpu_model(), "quick": args.quick,
                 "command": "python bench/bench.py" + (" --quick" if args.quick else "")}
    os.environ.setdefault("COSIM_LOWLATENCY", "1")  # what cosim launch uses, for every pattern here
    res["codec_us"] = codec_cost()
    res["zenoh_rtt"] = zenoh_rtt()
    print(f"zenoh: {res['zenoh_rtt']}", file=sys.stderr, flush=True)
    # the targets of issue 11, as a user runs them (the paper: 26.26 s co-simulation, 13.48 s mono)
    res["targets"] = targets(args.quick)
    print(f"targets: {res['targets']}", file=sys.stderr, flush=True)
    res["vs_floor"] = schemes_vs_floor(1 if args.quick else 3, 0.5 if args.quick else 5.0, 3000 if args.quick else 20000)
    if not args.no_peers:
        from bench_floor import measure as floor_measure

        res["peers"] = floor_measure(patterns=(), n=5000, reps=1, peers=True)["rows"]
    res["mono"] = mono(args.quick)
    print(f"mono: {res['mono']}", file=sys.stderr, flush=True)
    # in-process: the paper scenario at 1e-4 s; at 1e-5 s the short one (same physics, a 10 mm block,
    # cutting from 0.13 s), so that the iterative scheme iterates as it does in the cut
    cases = ((PAPER, 1e-4, 5.0 * scale), (SHORT, 1e-5, 0.45 * scale))
    res["in_process"] = []
    with tempfile.TemporaryDirectory() as tmp:
        in_process(PAPER, ["scenario.duration_s=0.01"], Path(tmp) / "warm")
        for path, h, duration in cases:
            for scheme in HOPS:
                m = in_process(path, [f"scenario.duration_s={duration}", f"cosim.macro_step_s={h}",
                                      f"cosim.scheme={scheme}"], Path(tmp) / "run")
                m.update(h=h, scheme=scheme, duration_s=duration, scenario=path.name)
                res["in_process"].append(m)
                print(f"in-process {scheme} h={h:g}: {m['per_step_us']:.1f} us/step", file=sys.stderr, flush=True)
    # distributed: three processes on loopback, recording on (the default), the paper scenario
    res["distributed"] = []
    for path, h, duration in cases:
        for scheme in HOPS:
            d = distributed(scheme, h, duration, record=True, scenario=path)
            res["distributed"].append(d)
            print(f"distributed {scheme} h={h:g}: {d['per_step_us']:.0f} us/step", file=sys.stderr, flush=True)
    res["overheads"] = overheads(1 if args.quick else args.repeats, 2.0 * scale)
    res["auth"] = auth_cost(1 if args.quick else args.repeats, 0.2 if args.quick else 2.0)
    seal_per_hop(2 if args.quick else 10)
    res["bench_wall_s"] = time.perf_counter() - started
    res["markdown"] = table(res)
    print(res["markdown"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    print(f"\nresults -> {args.out}", file=sys.stderr)
    return 0


def _pct(row: dict, key: str) -> str:
    lo, hi = row.get(f"{key}_interval_pct", (float("nan"), float("nan")))
    return f"{row[f'{key}_pct']:+.1f} %, {lo:+.1f} to {hi:+.1f}"


def table(res: dict) -> str:
    m, rtt = res["mono"], res["zenoh_rtt"]
    repeats = len(res["overheads"][0]["runs"]["plain"])
    first = res["overheads"][0]  # rows from before 2026-12-18 carry no scenario: the short one, 0.45 s
    where = (f"{first['scenario']} scenario, {first['duration_s']:g} s simulated" if "scenario" in first
             else "short scenario")
    t = res["targets"]
    lines = [f"Benchmark of {res['date'][:10]} on {res['cpu']} (2 cores), `{res['command']}`", "",
             "The main job, `cosim launch scenarios/paper.toml` (three processes on loopback, recording on), "
             "whole command from start to exit:", "",
             "| case | whole command [s] | of which stepping [s] | iterations/step | target (goal) [s] | paper [s] |",
             "|---|---|---|---|---|---|",
             f"| default scheme (iterative), h = 1e-4 s, `--set cosim.macro_step_s=1e-4` | "
             f"{t['default_1e-4']['process_s']:.1f} | {t['default_1e-4']['stepping_s']:.1f} | "
             f"{t['default_1e-4']['mean_iterations']:.2f} | 26 (10) | {PAPER_COSIM_S} |",
             f"| jacobi, h = 1e-4 s | {t['jacobi_1e-4']['process_s']:.1f} | {t['jacobi_1e-4']['stepping_s']:.1f} | 1 | "
             f"10 (5) | - |",
             f"| default scheme, h = 1e-5 s (no `--set`) | {t['default_1e-5']['process_s']:.1f} | "
             f"{t['default_1e-5']['stepping_s']:.1f} | {t['default_1e-5']['mean_iterations']:.2f} | 240 (90) | - |", "",
             "Per macro step beside the floor: the bare Zenoh pattern with the same hops per iteration (two worker "
             "processes exchanging ~58 bytes directly, spin-yield receive, a coordinator granting ahead and "
             "taking batches of 64; `bench/bench_floor.py`), measured interleaved with ours in the same run, "
             "times the iterations (paper scenario, h = 1e-4 s):", "",
             "| scheme | hops/iteration | iterations/step | ours [us/step] | floor [us/step] | ours / floor | "
             "models on the critical path [us/step] | (ours - models) / floor |", "|---|---|---|---|---|---|---|---|"]
    for r in res["vs_floor"]["rows"]:
        lines.append(f"| {r['scheme']} | {r['hops_per_iteration']} | {r['iterations']:.2f} | {r['per_step_us']:.0f} | "
                     f"{r['floor_us']:.0f} | {r['ratio']:.2f} | {r['critical_models_us']:.0f} | "
                     f"{r['ratio_without_models']:.2f} |")
    if res.get("auth"):
        lines += ["", "Authentication (`docs/protocol.md` \"Trust\"), per macro step against an open run "
                      "(`COSIM_INSECURE=1`), interleaved, paper scenario at 1e-4 s for 2 s: as `cosim launch` runs "
                      "(its own key, the door, no per-message seal), the same over TLS links (`COSIM_TLS_*`: "
                      "what a run across hosts with TLS and the door pays, `deploy/compose.tls.yml`) and with the "
                      "seal on every message (`COSIM_SEAL=1`, as processes on plain links across hosts run): "
                      + f"{len(res['auth'][0]['runs_us']['open'])} rounds in shuffled order, median of the "
                      "per-round ratios to the open run (10th-90th percentile of its bootstrap): "
                      + "; ".join(f"{a['scheme']} " + ", ".join(
                          f"{a['median_us'][kind]:.0f} us {label}({_pct(a, cost)})"
                          for kind, label, cost in AUTH_KINDS if kind in a["median_us"])
                          + f" against {a['median_us']['open']:.0f} us open; CPU of all processes per step "
                          + ", ".join(f"{a['median_cpu_us'][kind]:.0f} us {label}({_pct(a, 'cpu_' + cost)})"
                                      for kind, label, cost in AUTH_KINDS if kind in a["median_cpu_us"])
                          + f" against {a['median_cpu_us']['open']:.0f} us" for a in res["auth"] if "median_cpu_us" in a)]
    seal = ROOT / "bench" / "results" / "seal.json"
    if res.get("auth") and seal.exists():
        sj = json.loads(seal.read_text(encoding="utf-8"))
        lines += ["", f"The seal on one hop beside the same hop open (`python bench/bench_seal.py`, {sj['date']}: two "
                      f"processes ping-pong a {sj['payload_bytes']}-byte output through the data plane's put and "
                      f"receive, {sj['rounds']} rounds of {sj['trips']} round trips per kind in rotating order): open "
                      f"{sj['open']['us_per_hop']:.1f} us per hop; "
                      + "; ".join(f"{lane} +{sj[lane]['cost_us_per_hop']:.1f} us (quartiles "
                                  f"{sj[lane]['cost_quartiles_us'][0]:.1f} to {sj[lane]['cost_quartiles_us'][1]:.1f}; "
                                  f"timed in place: seal {sj[lane]['in_place_us']['seal']:.1f} us, open "
                                  f"{sj[lane]['in_place_us']['open']:.1f} us)"
                                  for lane in ("data plane seal", "general seal"))
                      + ". Outputs carry the data plane's seal; a macro step has 1 hop (jacobi) or "
                        "2 x iterations (iterative) of them"]
    if res.get("peers"):
        lines += ["", "Other co-simulation middleware, the same exchange (two participants, one exchange per step, "
                      "loopback): " + "; ".join(f"{p['pattern']} {p['median_us']:.0f} us/step" for p in res["peers"])]
    lines += ["",
              f"- Zenoh round trip, two Python processes on loopback: median {rtt['median_us']:.0f} us, "
              f"p99 {rtt['p99_us']:.0f} us; codec encode + decode of an output message {res['codec_us']:.1f} us",
              f"- `cosim mono` paper scenario, {m['duration_s']:g} s at 1e-5 s: {m['plain_stepping_s']:.2f} s stepping, "
              f"{m['plain_process_s']:.2f} s process (paper: {PAPER_MONO_S} s for 5 s, step not stated, on an i9-9900); "
              f"with its MCAP ({m['mcap_mb']:.0f} MB) {m['recorded_process_s']:.2f} s process", "",
              "| scheme | h [s] | scenario, simulated [s] | in-process [us/step] | in-process, whole run [s] | "
              "distributed [us/step] | distributed, stepping [s] | iterations/step |",
              "|---|---|---|---|---|---|---|---|"]
    for ip, d in zip(res["in_process"], res["distributed"], strict=True):
        lines.append(f"| {ip['scheme']} | {ip['h']:g} | {ip['scenario']}, {ip['duration_s']:g} | {ip['per_step_us']:.0f} | "
                     f"{ip['wall_s']:.2f} | {d['per_step_us']:.0f} | {d['stepping_s']:.1f} | "
                     f"{d['mean_iterations']:.2f} |")
    lines += ["", f"Paper, 5 s simulated on an i9-9900: co-simulation at h = 1e-4 s {PAPER_COSIM_S} s, monolithic "
              f"{PAPER_MONO_S} s (its step not stated).",
              "", f"Observer overheads: {where}, h = 1e-4 s, three processes, {repeats} "
              "interleaved runs of each kind (the order rotating), median (min) per macro step:", "",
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
