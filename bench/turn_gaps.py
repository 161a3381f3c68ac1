"""How evenly a participant's turns come: the distribution of the time between its turns, and
where the slow ones fall.

    python bench/turn_gaps.py [--scheme jacobi] [--seconds 1] [--pairs 3] [--variant V ...]
                              [--out bench/results/turn_gaps.json]

Runs real ``cosim launch``es (paper scenario, h = 1e-4 s) whose participant processes load a
``sitecustomize`` that stamps ``perf_counter`` at the start of every turn (one ``Local.begin_step``,
~0.2 us) and writes the stamps when the stepping loop ends. Per run and participant: mean, median,
p90 and p99 of the time between turns, the share of turns (and of the time) in turns over twice
the median, and the most common gap between turns over four times the median (a period, if the
slow turns have one). The first 5 % of turns (warm-up) are left out.

``--variant`` adds runs of what was tried against the slow turns, interleaved with plain runs
(``--pairs`` of each), all through the same hooks:

- ``master-yield-K``: the master's copy of the algorithm yields its core (``os.sched_yield``)
  before every K-th record it checks, so that its checking comes in short pieces;
- ``inline-flush``: the participants hand each block of records to Zenoh from the stepping loop
  instead of their sending thread;
- ``master-nice-N``: the master at nice N;
- ``switch-S``: ``sys.setswitchinterval(S)`` in the participants (how soon a thread that wants the
  GIL gets it);
- ``batch-N``: N records per block (the master's ``BATCH``) instead of 64.
"""

from __future__ import annotations

import argparse
import collections
import json
import statistics
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))

from turn_profile import launch_with_site  # noqa: E402

SITE = textwrap.dedent('''
    import importlib.abc, importlib.util, os, sys, time
    _patches = {}

    class _Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            fn = _patches.pop(name, None)
            if fn is None:
                return None
            spec = importlib.util.find_spec(name)
            run_module = spec.loader.exec_module
            def exec_module(module):
                run_module(module)
                fn(module)
            spec.loader.exec_module = exec_module
            return spec

    master = any("master_node" in a for a in sys.argv)
    v = os.environ.get("GAPS_VARIANT", "")
    if v.startswith("switch-") and not master:
        sys.setswitchinterval(float(v[7:]))
    if v.startswith("master-nice-") and master:
        os.nice(int(v[12:]))
    if v.startswith("batch-"):
        def _batch(m):
            m.BATCH = int(v[6:])
        _patches["master_node.process"] = _batch
    if v.startswith("master-yield-"):
        def _yielding(m, k=int(v[13:])):
            check, give, n = m.Checked.end_step, os.sched_yield, [0]
            def end_step(self):
                n[0] += 1
                if n[0] % k == 0:
                    give()
                return check(self)
            m.Checked.end_step = end_step
        _patches["master_node.remote"] = _yielding

    def _stamps(dp):
        import numpy as np
        buf, n, pc = np.zeros(4_000_000), [0], time.perf_counter
        begin = dp.Local.begin_step
        def begin_step(self, *a):
            i = n[0]
            if i < len(buf):
                buf[i] = pc()
                n[0] = i + 1
            return begin(self, *a)
        dp.Local.begin_step = begin_step
        run = dp.Stepper.run
        def stepper_run(self):
            try:
                return run(self)
            finally:
                np.save(os.path.join(os.environ["COSIM_TURN_DIR"], f"{self.buffer.name}.npy"), buf[:n[0]])
        dp.Stepper.run = stepper_run
        if v == "inline-flush":
            class _NoThread:
                def is_alive(self): return False
                def start(self): pass
                def join(self, timeout=None): pass
            init = dp.Stepper.__init__
            def stepper_init(self, *a, **k):
                init(self, *a, **k)
                self._sending = _NoThread()  # Stepper.flush then puts from the loop
            dp.Stepper.__init__ = stepper_init
    if not master:
        _patches["cosim.dataplane"] = _stamps
    if _patches:
        sys.meta_path.insert(0, _Finder())
''')


def gaps(stamps: np.ndarray) -> dict[str, object]:
    d = np.diff(stamps)[len(stamps) // 20:] * 1e6
    med = float(np.median(d))
    slow = d > 2 * med
    stalls = np.nonzero(d > 4 * med)[0]
    period = collections.Counter(np.diff(stalls).tolist()).most_common(1)
    return {"turns": int(len(d)), "mean_us": float(d.mean()), "median_us": med,
            "p90_us": float(np.percentile(d, 90)), "p99_us": float(np.percentile(d, 99)), "max_us": float(d.max()),
            "slow_turns_pct": 100 * float(slow.mean()), "slow_time_pct": 100 * float(d[slow].sum() / d.sum()),
            "stalls": int(len(stalls)), "stall_period_turns": period[0][0] if period else None,
            "stall_period_count": period[0][1] if period else 0}


def launch(scheme: str, seconds: float, variant: str) -> dict[str, object]:
    def read(tmp: Path, summary: dict) -> dict[str, object]:
        if summary["status"] != "ok":
            raise SystemExit(f"turn_gaps: the {variant} run ended {summary['status']}: {summary.get('reason')}")
        row: dict[str, object] = {"variant": variant, "per_step_us": 1e6 * summary["wall_time_s"] / (summary["rows"] - 1),
                                  "master_cpu_s": summary.get("master_cpu_s")}
        for name in ("robot", "workpiece"):
            row[name] = gaps(np.load(tmp / f"{name}.npy"))
        return row
    return launch_with_site(SITE, scheme, 1e-4, seconds, read, GAPS_VARIANT="" if variant == "plain" else variant)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", default="jacobi")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds of the paper scenario")
    ap.add_argument("--pairs", type=int, default=3, help="runs of each variant, interleaved with plain ones")
    ap.add_argument("--variant", action="append", default=[], help="see the module's help; repeatable")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "turn_gaps.json")
    args = ap.parse_args()
    kinds = ["plain", *args.variant]
    rows = [launch(args.scheme, args.seconds, kind) for _ in range(args.pairs) for kind in kinds]
    lines = [f"{args.scheme}, h = 1e-4 s, {args.seconds:g} s of the paper scenario, {args.pairs} runs of each, "
             "interleaved; per turn of the workpiece [us]", "",
             "| variant | us per step (median of runs) | turn mean | median | p90 | p99 | turns > 2x median | "
             "their share of the time | most common gap between turns > 4x median |",
             "|---|---|---|---|---|---|---|---|---|"]
    for kind in kinds:
        mine = [r for r in rows if r["variant"] == kind]
        w = [r["workpiece"] for r in mine]

        def med(key: str, w: list = w) -> float:
            return statistics.median(float(x[key]) for x in w)
        periods = collections.Counter(x["stall_period_turns"] for x in w).most_common(1)[0][0]
        lines.append(f"| {kind} | {statistics.median(float(r['per_step_us']) for r in mine):.0f} | "
                     f"{med('mean_us'):.0f} | {med('median_us'):.0f} | {med('p90_us'):.0f} | {med('p99_us'):.0f} | "
                     f"{med('slow_turns_pct'):.1f} % | {med('slow_time_pct'):.1f} % | {periods} turns |")
    text = "\n".join(lines)
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"scheme": args.scheme, "seconds": args.seconds, "runs": rows, "markdown": text},
                                   indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
