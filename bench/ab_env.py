"""Lanes of environment settings, interleaved: one ``cosim launch`` per lane, scheme and round.

    python bench/ab_env.py [--rounds 4] [--schemes iterative,jacobi] [--duration 2] \\
        [--out bench/results/ab_env.json] "NAME:VAR=VALUE;VAR=VALUE" "NAME:" ...

Each lane is a name and the environment it runs with (``;``-separated, on top of this process's;
an empty one is the default). Every round runs every lane once per scheme, the order of the lanes
rotating from round to round, so that the VM's drift (here its CPU speed changes twofold within
seconds) falls on all of them alike. The paper scenario at h = 1e-4 s, recording on, as the
benchmark's other distributed figures (``bench_transport.distributed``). Reported per scheme and
lane: the master's stepping time per macro step, each run and the median; and for every lane
after the first, in how many rounds it was faster than the first lane and the median of the
per-round ratios to it. For example, Zenoh's default runtimes against the one every process of
ours now runs on (``cosim.transport.ONE_RUNTIME``):

    python bench/ab_env.py "one runtime:" "zenoh default:ZENOH_RUNTIME=()"
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_transport import distributed  # noqa: E402

PAPER = ROOT / "scenarios" / "paper.toml"


def lane(spec: str) -> tuple[str, dict[str, str]]:
    name, sep, settings = spec.partition(":")
    if not sep or not name:
        raise SystemExit(f"error: lane {spec!r}: expected NAME:VAR=VALUE;VAR=VALUE (or NAME: for the default)")
    env = {}
    for item in filter(None, (s.strip() for s in settings.split(";"))):
        var, eq, value = item.partition("=")
        if not eq or not var:
            raise SystemExit(f"error: lane {name!r}: {item!r} is not VAR=VALUE")
        env[var] = value
    return name, env


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("lanes", nargs="+", help='"NAME:VAR=VALUE;..." (the first is the reference)')
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--schemes", default="iterative,jacobi")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "ab_env.json"))
    args = ap.parse_args()
    lanes = [lane(s) for s in args.lanes]
    schemes = [s for s in args.schemes.split(",") if s]
    base = dict(os.environ)
    runs: dict[str, dict[str, list[float]]] = {s: {name: [] for name, _ in lanes} for s in schemes}
    for r in range(args.rounds):
        order = lanes[r % len(lanes):] + lanes[:r % len(lanes)]
        for scheme in schemes:
            for name, env in order:
                os.environ.clear()
                os.environ.update({**base, **env})
                try:
                    d = distributed(scheme, 1e-4, args.duration, record=True, scenario=PAPER)
                finally:
                    os.environ.clear()
                    os.environ.update(base)
                runs[scheme][name].append(d["per_step_us"])
                print(f"round {r + 1} {scheme} {name}: {d['per_step_us']:.0f} us per macro step", flush=True)
    ref = lanes[0][0]
    result: dict = {"date": f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC", "rounds": args.rounds,
                    "duration_s": args.duration, "lanes": {n: e for n, e in lanes}, "schemes": {}}
    for scheme in schemes:
        rows = {}
        for name, _ in lanes:
            mine = runs[scheme][name]
            row: dict = {"per_step_us": mine, "median_us": statistics.median(mine)}
            if name != ref:
                ratios = [a / b for a, b in zip(mine, runs[scheme][ref], strict=True)]
                row["median_ratio_to_" + ref] = statistics.median(ratios)
                row["rounds_faster_than_" + ref] = sum(x < 1 for x in ratios)
            rows[name] = row
        result["schemes"][scheme] = rows
        print(f"{scheme}: " + "; ".join(
            f"{name} {row['median_us']:.0f} us" + (f" ({row['median_ratio_to_' + ref] - 1:+.1%} against {ref}, "
                                                   f"faster in {row['rounds_faster_than_' + ref]} of {args.rounds} "
                                                   f"rounds)" if name != ref else "")
            for name, row in rows.items()), flush=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")


if __name__ == "__main__":
    main()
