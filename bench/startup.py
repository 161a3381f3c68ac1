"""What a ``cosim launch`` costs besides its stepping: the phases of a run of 100 macro steps.

    python bench/startup.py [--rounds 8] [--scheme jacobi] [--duration 0.01] [--out bench/results/startup.json] [TREE ...]

Each run is ``cosim launch scenarios/paper.toml`` for 0.01 s simulated at h = 1e-4 s (recording on,
as a user runs it), so nearly all of its time is start and end. Reported, from the launch's start,
median over the rounds: the launch's first line (its own imports and checks), each participant
joined (the master took its announcement), ready (its model built), the data plane up, the
participants' stop (the master checked the last records) and the command's exit; beside them
the floor, the same three interpreters started with numpy and Zenoh imported and one session
each opened (``python -c``), in the same rounds. With several source trees (checkouts of two
commits, ``git worktree add``), each round runs each tree once, the order rotating, and the
trees after the first are compared with it per round: so the VM's drift falls on all alike.
``--duration 5``: the whole command of the README's targets instead (with ``--scheme``).
``--lane LABEL:VAR=VALUE[,VAR=VALUE]`` (repeatable) adds the first tree run with those environment
variables as a lane of its own, e.g. ``--lane exec:COSIM_LAUNCH_FORK=0`` (children exec'd, not forked).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d),(\d{3}) (\w+): (.*)$")
PHASES = ("launch line", "first joined", "last joined", "last ready", "data plane up", "stop", "exit")
FLOOR = ("import numpy, zenoh; c = zenoh.Config(); c.insert_json5('scouting/multicast/enabled', 'false'); "
         "c.insert_json5('listen/endpoints', '[\"tcp/127.0.0.1:0\"]'); s = zenoh.open(c); s.close()")


def _wall(date: str, ms: str) -> float:
    return time.mktime(time.strptime(date, "%Y-%m-%d %H:%M:%S")) + int(ms) / 1000.0


def phases(tree: Path, scheme: str, duration: float = 0.01, env: dict[str, str] | None = None) -> dict[str, float]:
    with tempfile.TemporaryDirectory(prefix="cosim-startup-") as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "cosim.cli", "launch", str(ROOT / "scenarios" / "paper.toml"), "--out", str(out),
               "--quiet", "--set", f"scenario.duration_s={duration!r}", "--set", "cosim.macro_step_s=1e-4",
               "--set", f"cosim.scheme={scheme}"]
        t0 = time.time()
        proc = subprocess.Popen(cmd, cwd=tree, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=None if env is None else dict(os.environ, **env))
        first_line = None
        lines = []
        assert proc.stdout is not None
        for line in proc.stdout:
            if first_line is None:
                first_line = time.time()
            lines.append(line)
        proc.wait(timeout=120)
        end = time.time()
        if proc.returncode != 0:
            raise SystemExit(f"error: {tree}: launch exited {proc.returncode}:\n{''.join(lines)}")
        seen: dict[str, list[float]] = {"joined": [], "ready": [], "data plane": [], "stop": []}
        texts = lines + [ln for log in (out / "logs").glob("*.log") for ln in log.read_text().splitlines()]
        for text in texts:
            m = STAMP.match(text.strip())
            if not m:
                continue
            when, what = _wall(m[1], m[2]), m[4]
            for key in seen:
                if (key == "joined" and " joined: " in what) or (key != "joined" and what.startswith(key)):
                    seen[key].append(when)
        missing = [k for k, v in seen.items() if not v]
        if missing:
            raise SystemExit(f"error: {tree}: no {', '.join(missing)} line in the run's logs (the log format changed?)")
        # log stamps are to the millisecond of wall time; the launch's start is time.time() too
        return {"launch line": (first_line or end) - t0, "first joined": min(seen["joined"]) - t0,
                "last joined": max(seen["joined"]) - t0, "last ready": max(seen["ready"]) - t0,
                "data plane up": max(seen["data plane"]) - t0, "stop": min(seen["stop"]) - t0, "exit": end - t0}


def floor() -> float:
    t0 = time.time()
    procs = [subprocess.Popen([sys.executable, "-c", FLOOR]) for _ in range(3)]
    for p in procs:
        p.wait(timeout=60)
    return time.time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("trees", nargs="*", default=[str(ROOT)], help="source trees to run (default: this one)")
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--scheme", default="jacobi")
    ap.add_argument("--duration", type=float, default=0.01, help="simulated seconds (default 0.01: 100 macro steps)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "startup.json"))
    ap.add_argument("--lane", action="append", default=[], metavar="LABEL:VAR=VALUE[,VAR=VALUE]",
                    help="the first tree with these environment variables, as a lane of its own")
    args = ap.parse_args()
    trees = [Path(t).resolve() for t in args.trees]
    os.environ.pop("COSIM_KEY_FILE", None)
    # (label, tree, environment): the trees as they are, then the first one under each --lane's variables
    lanes: list[tuple[str, Path, dict[str, str]]] = [(str(t), t, {}) for t in trees]
    for spec in args.lane:
        label, _, assigns = spec.partition(":")
        pairs = [a.partition("=") for a in assigns.split(",") if a]
        if not label or any(not k or not sep for k, sep, _ in pairs):
            raise SystemExit(f"error: --lane {spec!r}: expected LABEL:VAR=VALUE[,VAR=VALUE]")
        lanes.append((label, trees[0], {k: v for k, _, v in pairs}))
    for _, tree, env in lanes:  # a first run each: the numba cache is keyed on the sources
        phases(tree, args.scheme, env=env)
    runs: dict[str, list[dict[str, float]]] = {label: [] for label, _, _ in lanes}
    floors = []
    for r in range(args.rounds):
        floors.append(floor())
        for label, tree, env in lanes[r % len(lanes):] + lanes[:r % len(lanes)]:
            runs[label].append(phases(tree, args.scheme, args.duration, env))
        print(f"round {r + 1}: " + ", ".join(f"{Path(t).name} {v[-1]['exit']:.2f} s" for t, v in runs.items())
              + f"; floor {floors[-1]:.2f} s", file=sys.stderr, flush=True)
    res: dict[str, object] = {"when": datetime.now(UTC).isoformat(timespec="seconds"), "scheme": args.scheme,
                              "duration_s": args.duration,
                              "rounds": args.rounds, "floor_s": statistics.median(floors), "floor_runs_s": floors,
                              "trees": {}}
    first = runs[lanes[0][0]]
    for label, rs in runs.items():
        entry = {p: statistics.median(x[p] for x in rs) for p in PHASES}
        if label != lanes[0][0]:
            ratios = [b["exit"] / a["exit"] for a, b in zip(first, rs, strict=True)]
            entry["exit_ratio_median"] = statistics.median(ratios)
            entry["faster_rounds"] = sum(q < 1 for q in ratios)
        res["trees"][label] = {"median_s": entry, "runs": rs}  # type: ignore[index]
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"floor (three interpreters with numpy and zenoh, a session each): {res['floor_s']:.2f} s")
    for label, d in res["trees"].items():  # type: ignore[attr-defined]
        m = d["median_s"]
        extra = (f"  (exit ratio to the first {m['exit_ratio_median']:.3f}, faster in {m['faster_rounds']} of "
                 f"{args.rounds})") if "exit_ratio_median" in m else ""
        print(f"{label}: " + ", ".join(f"{p} {m[p]:.2f}" for p in PHASES) + extra)


if __name__ == "__main__":
    main()
