"""Cost of the FMU robot (tests/fmu_robot.py under fmpy, cosim.fmu) against the native robot.

    python bench/bench_fmu.py [--steps 20000] [--repeats 3] [--out bench/results/fmu.json]

Per macro step of 10 micro steps (h = 1e-4 s on the short scenario), one participant alone:
``step`` (set inputs, doStep, get outputs) and ``save + restore`` (getFMUstate/setFMUstate);
then a whole in-process run (``cosim run``'s harness, gauss-seidel, 0.45 s) with each robot. The
medians of ``--repeats`` are reported; on a shared VM read them as upper bounds.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from fmu_robot import build  # noqa: E402

from cosim import scenario  # noqa: E402
from cosim.fmu import FmuParticipant  # noqa: E402
from master_node import harness  # noqa: E402
from robot_node.participant import RobotParticipant  # noqa: E402

SHORT = ROOT / "scenarios" / "short.toml"


def per_step(p, steps: int) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Microseconds per macro step, and per save + restore."""
    p.initial_outputs(None)
    force = np.full((2, 3), 50.0)
    t = time.perf_counter()
    for k in range(steps):
        p.step(10 * k, 10, force)
    stepping = (time.perf_counter() - t) / steps * 1e6
    n = max(1, steps // 10)
    t = time.perf_counter()
    for _ in range(n):
        p.save()
        p.restore()
    return stepping, (time.perf_counter() - t) / n * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", help="JSON file for the figures")
    args = ap.parse_args()
    sets = ["cosim.macro_step_s=1e-4", "cosim.scheme=gauss-seidel"]
    with tempfile.TemporaryDirectory() as tmp:
        fmu = build(Path(tmp) / "fmu", "--handle-state")
        sc = scenario.load(SHORT, sets)
        rows: dict[str, list[tuple[float, float, float]]] = {"native": [], "fmu": []}
        for r in range(args.repeats):
            for kind in ("native", "fmu"):
                p = RobotParticipant.from_scenario(sc) if kind == "native" else FmuParticipant(fmu, sc, RobotParticipant)
                try:
                    stepping, save_restore = per_step(p, args.steps)
                finally:
                    p.close()
                run_sc = scenario.load(SHORT, sets + ([f"robot.fmu={fmu}"] if kind == "fmu" else []))
                result = harness.run(run_sc, Path(tmp) / f"{kind}-{r}")
                rows[kind].append((stepping, save_restore, result.wall_s / result.macro_steps * 1e6))
    med = {k: np.median(np.array(v), axis=0).tolist() for k, v in rows.items()}
    report = {"when": datetime.now(UTC).isoformat(timespec="seconds"), "host": platform.node(),
              "command": " ".join(["python", "bench/bench_fmu.py", *sys.argv[1:]]),
              "robot_step_us": {k: round(m[0], 2) for k, m in med.items()},
              "robot_save_restore_us": {k: round(m[1], 2) for k, m in med.items()},
              "run_us_per_macro_step": {k: round(m[2], 1) for k, m in med.items()},
              "repeats": args.repeats, "steps": args.steps}
    print(json.dumps(report, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
