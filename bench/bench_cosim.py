"""In-process co-simulation benchmark: wall time per scheme and macro step, and the master's own
overhead per macro step (total minus the time spent inside the participants' step calls).

    python bench/bench_cosim.py [--duration 5.0] [--out bench/results/cosim.json]

Targets (issue 3): Jacobi on the paper scenario, 5 s simulated, at most 2 s at h = 1e-4 s and
15 s at h = 1e-5 s, JIT warm.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
import warnings
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from cosim import algorithms, scenario
from cosim.participant import Participant
from master_node import harness

ROOT = Path(__file__).resolve().parents[1]


class Timed(Participant):
    """Forwards every call to a participant and adds up the time spent in its step calls."""

    def __init__(self, inner: Participant) -> None:
        self.inner = inner
        self.name = inner.name
        self.inputs = inner.inputs
        self.outputs = inner.outputs
        self.columns = inner.columns
        self.micro_step = inner.micro_step
        self.seconds = 0.0

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        return self.inner.initial_outputs(u0)

    def save(self) -> None:
        t = time.perf_counter()
        self.inner.save()
        self.seconds += time.perf_counter() - t

    def restore(self) -> None:
        t = time.perf_counter()
        self.inner.restore()
        self.seconds += time.perf_counter() - t

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        t = time.perf_counter()
        self.inner.begin_step(step, n_micro, coeffs)
        self.seconds += time.perf_counter() - t

    def end_step(self) -> np.ndarray:
        t = time.perf_counter()
        y = self.inner.end_step()
        self.seconds += time.perf_counter() - t
        return y

    def observe(self, out: np.ndarray) -> None:
        self.inner.observe(out)

    def interface_work(self) -> float:
        return self.inner.interface_work()


def measure(path: Path, overrides: list[str], out: Path) -> dict[str, float]:
    sc = scenario.load(path, overrides)
    robot = Timed(harness.load_participant("robot", sc))
    wp = Timed(harness.load_participant("workpiece", sc))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", algorithms.ConvergenceWarning)
        t = time.perf_counter()
        result = harness.run(sc, out, participants=(robot, wp))
        wall = time.perf_counter() - t
    models = robot.seconds + wp.seconds
    steps = result.macro_steps
    return {
        "macro_steps": steps,
        "wall_s": wall,
        "models_s": models,
        "per_step_us": 1e6 * wall / steps,
        "master_and_recording_us_per_step": 1e6 * (wall - models) / steps,
        "mean_iterations": result.mean_iterations,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "paper.toml"))
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "cosim.json"))
    args = ap.parse_args()
    path = Path(args.scenario)
    base = [f"scenario.duration_s={args.duration}"]
    # warm the JIT once
    with tempfile.TemporaryDirectory() as tmp:
        measure(path, ["scenario.duration_s=0.01"], Path(tmp) / "warm")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for h in (1e-4, 1e-5):
            for scheme in ("jacobi", "gauss-seidel", "iterative"):
                m = measure(path, base + [f"cosim.macro_step_s={h}", f"cosim.scheme={scheme}"], Path(tmp) / "run")
                m.update(h=h, scheme=scheme)
                rows.append(m)
                print(f"{scheme:13s} h={h:g}: {m['wall_s']:7.2f} s wall, {m['per_step_us']:6.1f} us/step, "
                      f"master+recording {m['master_and_recording_us_per_step']:5.1f} us/step, "
                      f"{m['mean_iterations']:.2f} it/step", flush=True)
    lines = [
        f"In-process co-simulation, {args.duration:g} s simulated of `{path.name}`, "
        f"{datetime.now(UTC):%Y-%m-%d}, {platform.node()}, `python bench/bench_cosim.py`",
        "",
        "| scheme | h [s] | wall [s] | per macro step [us] | master + recording [us/step] | iterations/step |",
        "|---|---|---|---|---|---|",
    ]
    for m in rows:
        lines.append(f"| {m['scheme']} | {m['h']:g} | {m['wall_s']:.2f} | {m['per_step_us']:.1f} | "
                     f"{m['master_and_recording_us_per_step']:.1f} | {m['mean_iterations']:.2f} |")
    print("\n".join(lines))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": datetime.now(UTC).isoformat(), "host": platform.node(),
                               "duration_s": args.duration, "rows": rows, "markdown": "\n".join(lines)}, indent=2))


if __name__ == "__main__":
    main()
