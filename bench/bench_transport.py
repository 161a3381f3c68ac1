"""Transport benchmark: codec cost, raw Zenoh round trip between two processes on loopback, and
the distributed co-simulation per macro step for each scheme (three real processes).

    python bench/bench_transport.py [--out bench/results/transport.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import queue
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cosim import codec  # noqa: E402
from cosim.transport import Bus, config, free_port  # noqa: E402
from schemas.messages import Output  # noqa: E402


def codec_cost(n: int = 50000) -> float:
    """Encode + decode of one data-plane message (a participant's outputs)."""
    msg = Output(run="bench", name="robot", instance="0123456789ab", step=10, iteration=0,
                 outputs=np.random.rand(6).tolist())
    t = time.perf_counter()
    for _ in range(n):
        codec.decode("output", codec.encode(msg), "bench")
    return (time.perf_counter() - t) / n * 1e6


PONG = """
import sys, time
sys.path.insert(0, {root!r})
from cosim.transport import Bus, config
bus = Bus("bench", config("peer", [{ep!r}], []), None)
bus.subscribe("bench/ping", lambda k, p: bus.put("bench/pong", p))
time.sleep({secs})
bus.close()
"""


def zenoh_rtt(n: int = 3000) -> dict[str, float]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    pong = subprocess.Popen([sys.executable, "-c", PONG.format(root=str(ROOT), ep=ep, secs=30)])
    bus = Bus("bench", config("peer", [], [ep]), None)
    try:
        q: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        bus.subscribe("bench/pong", lambda k, p: q.put(p))
        payload = b"x" * 300
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # wait until the other side answers
            bus.put("bench/ping", payload)
            try:
                q.get(timeout=0.2)
                break
            except queue.Empty:
                continue
        times = []
        for _ in range(n):
            t = time.perf_counter()
            bus.put("bench/ping", payload)
            q.get(timeout=2)
            times.append(time.perf_counter() - t)
    finally:
        bus.close()
        pong.kill()
        pong.wait(timeout=10)
    times.sort()
    return {"median_us": times[n // 2] * 1e6, "p99_us": times[int(n * 0.99)] * 1e6}


def distributed(scheme: str, h: float, duration: float, record: bool = True, view: bool = False,
                scenario: Path = ROOT / "scenarios" / "short.toml") -> dict[str, float]:
    """One ``cosim launch`` (three processes on loopback); the master's stepping time per macro step."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "cosim.cli", "launch", str(scenario), "--out", str(out),
               "--quiet", "--set", f"cosim.scheme={scheme}", "--set", f"cosim.macro_step_s={h}", "--set",
               f"scenario.duration_s={duration}"] + ([] if record else ["--no-record"]) + \
            (["--rerun", "save", str(Path(tmp) / "view.rrd")] if view else [])
        subprocess.run(cmd, check=True, capture_output=True, timeout=3600)
        s = json.loads((out / "summary.json").read_text())
    steps = s["rows"] - 1
    compute = sum(p["compute_s"] for p in s["participants"].values())
    # the models' time on the critical path: both at once (jacobi-like) or one after the other
    each = [p["compute_s"] for p in s["participants"].values()]
    critical = max(each) if scheme in ("jacobi", "parallel-iterative") else sum(each)
    return {"scheme": scheme, "h": h, "duration_s": duration, "scenario": scenario.name, "record": record,
            "view": view, "macro_steps": steps, "stepping_s": s["wall_time_s"],
            "per_step_us": 1e6 * s["wall_time_s"] / steps, "models_us_per_step": 1e6 * compute / steps,
            "critical_models_us": 1e6 * critical / steps, "total_wall_s": s["total_wall_s"],
            # CPU of every process of the run per step: what authentication would add work to,
            # and far less disturbed than the wall clock by other load on the machine
            "cpu_us_per_step": 1e6 * ((s.get("master_stepping_cpu_s") or 0.0) + sum(
                (p.get("bye") or {}).get("stepping_cpu_s", 0.0) for p in s["participants"].values())) / steps,
            "mean_iterations": s["mean_iterations"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "transport.json"))
    args = ap.parse_args()
    c = codec_cost()
    print(f"codec: encode + decode of a step message {c:.2f} us", flush=True)
    rtt = zenoh_rtt()
    print(f"zenoh round trip, two processes on loopback: median {rtt['median_us']:.0f} us, p99 {rtt['p99_us']:.0f} us",
          flush=True)
    rows = [distributed(s, 1e-4, 0.45, record) for s in ("jacobi", "gauss-seidel", "iterative")
            for record in (False, True)]
    lines = [f"Transport, {datetime.now(UTC):%Y-%m-%d}, {platform.node()}, `python bench/bench_transport.py`", "",
             f"- codec, encode + decode of a step message: {c:.2f} us",
             f"- Zenoh round trip between two processes (loopback): median {rtt['median_us']:.0f} us, "
             f"p99 {rtt['p99_us']:.0f} us", "",
             "| scheme (3 processes, short scenario, h = 1e-4 s) | MCAP recorder | per macro step [us] | "
             "of which models [us] | iterations/step |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['scheme']} | {'on' if r['record'] else 'off'} | {r['per_step_us']:.0f} | "
                     f"{r['models_us_per_step']:.0f} | {r['mean_iterations']:.2f} |")
    for off, on in zip(rows[::2], rows[1::2], strict=True):
        lines.append(f"\nrecording overhead, {off['scheme']}: {100 * (on['per_step_us'] / off['per_step_us'] - 1):+.0f} %")
    for scheme in ("jacobi", "iterative"):
        plain = distributed(scheme, 1e-4, 0.45, False)
        viewed = distributed(scheme, 1e-4, 0.45, True, True)
        rows += [plain, viewed]
        extra = 100 * (viewed["per_step_us"] / plain["per_step_us"] - 1)
        lines.append(f"\nrecording + Rerun view overhead, {scheme}: {plain['per_step_us']:.0f} -> "
                     f"{viewed['per_step_us']:.0f} us per step ({extra:+.0f} %)")
    print("\n".join(lines))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"date": datetime.now(UTC).isoformat(), "codec_us": c, "zenoh_rtt": rtt,
                               "distributed": rows, "markdown": "\n".join(lines)}, indent=2))


if __name__ == "__main__":
    main()
