"""Physics-core benchmark: cold/warm `cosim mono`, `cosim forces`, and peak memory against run length.

Usage (from anywhere; paths are resolved from the repository root):

    python bench/bench_physics.py [--out bench/results/physics.json] [--quick]

Every measurement runs on this machine in one go; the markdown table goes to stdout and the raw numbers
(with date, host, CPU and versions) to the JSON file. All `cosim` children share one numba cache
directory that starts empty, so the first run pays the JIT compile and later runs are warm; the user's
own cache (~/.cache/cosim-numba) is neither read nor written. ``--quick`` is a smoke run only: 1 s of
simulated time for the timings, 0.5/1.0 s for the memory sweep and 100 revolutions for the forces.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import platform
import re
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np
import psutil

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = "scenarios/paper.toml"
TIMEOUT_S = 600.0
REPEATS = 3
FORCES_BLOCK = 65536  # samples per RigidCut.advance call, as in `cosim forces`
GNU_TIME = Path("/usr/bin/time")
MB = 1e6

# Reference figures. Paper: Dantinne et al., monolithic model, 5 s simulated on an i9-9900 (its step is not stated;
# the co-simulation beside it ran at h = 1e-4 s).
PAPER_MONO_S = 13.48
PAPER_STEP_S = 1e-4
PAPER_DURATION_S = 5.0
TARGET_MONO_S = 2.0
TARGET_FORCES_S = 1.0
TARGET_MEMORY_MB = 300.0
FLAT_RATIO = 1.10  # "flat": peak memory of the longest run at most 10 % above the shortest


@dataclass
class Child:
    wall_s: float
    stdout: str
    max_rss_mb: float | None = None


def cosim_command() -> list[str]:
    """The `cosim` console script of this interpreter, else the first on PATH, else ``python -m cosim.cli``."""
    local = Path(sys.executable).parent / "cosim"
    if local.is_file():
        return [str(local)]
    found = shutil.which("cosim")
    return [found] if found else [sys.executable, "-m", "cosim.cli"]


def _kill_group(proc: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def _check(cmd: list[str], rc: int, stderr: str) -> None:
    if rc != 0:
        tail = "\n".join(stderr.strip().splitlines()[-15:])
        raise RuntimeError(f"command failed with exit code {rc}: {' '.join(cmd)}\n{tail}")


def run_child(cmd: list[str], env: dict[str, str], memory: bool = False) -> Child:
    """Run ``cmd`` from the repository root with a timeout; wall time of the whole process, optionally its peak RSS."""
    if memory and not GNU_TIME.is_file():
        return _run_polled(cmd, env)
    argv = [str(GNU_TIME), "-v", *cmd] if memory else cmd
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    try:
        out, err = proc.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        _kill_group(proc)
        raise RuntimeError(f"timed out after {TIMEOUT_S:g} s: {' '.join(cmd)}") from None
    wall = time.perf_counter() - t0
    _check(cmd, proc.returncode, err)
    rss = None
    if memory:
        m = re.search(r"Maximum resident set size \(kbytes\):\s*(\d+)", err)
        if m is None:
            raise RuntimeError(f"no peak RSS in the output of {GNU_TIME} -v")
        rss = int(m.group(1)) * 1024 / MB
    return Child(wall, out, rss)


def _run_polled(cmd: list[str], env: dict[str, str]) -> Child:
    """Fallback without GNU time: poll the RSS of the child and its descendants every 20 ms."""
    with tempfile.TemporaryFile("w+") as fout, tempfile.TemporaryFile("w+") as ferr:
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=fout, stderr=ferr, text=True, start_new_session=True)
        peak = 0
        watched = psutil.Process(proc.pid)
        while proc.poll() is None:
            if time.perf_counter() - t0 > TIMEOUT_S:
                _kill_group(proc)
                raise RuntimeError(f"timed out after {TIMEOUT_S:g} s: {' '.join(cmd)}")
            try:
                procs = [watched, *watched.children(recursive=True)]
                peak = max(peak, sum(p.memory_info().rss for p in procs))
            except psutil.Error:
                pass
            time.sleep(0.02)
        wall = time.perf_counter() - t0
        fout.seek(0)
        ferr.seek(0)
        out, err = fout.read(), ferr.read()
    _check(cmd, proc.returncode, err)
    return Child(wall, out, peak / MB)


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict:
    return {
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "hostname": socket.gethostname(),
        "cpu_model": cpu_model(),
        "logical_cpus": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": metadata.version("numba"),
    }


def stats(values: list[float]) -> dict:
    return {"min": min(values), "median": statistics.median(values), "all": values}


def bench_mono(cosim: list[str], env: dict[str, str], tmp: Path, overrides: list[str]) -> dict:
    """Cold start with the empty numba cache, then warm repeats with the same cache."""
    summary: dict = {}

    def once(tag: str) -> tuple[float, float]:
        out = tmp / f"mono-{tag}"
        child = run_child([*cosim, "mono", SCENARIO, "--out", str(out), "--quiet", "--no-record", *overrides], env)
        summary.update(json.loads((out / "summary.json").read_text(encoding="utf-8")))
        shutil.rmtree(out)
        return child.wall_s, float(summary["wall_time_s"])

    cold_wall, cold_step = once("cold")
    warm = [once(f"warm{i}") for i in range(REPEATS)]
    return {
        "duration_s": float(summary["duration_s"]),
        "micro_step_s": float(summary["micro_step_s"]),
        "steps": int(summary["rows"]) - 1,
        "cold": {"process_wall_s": cold_wall, "stepping_s": cold_step},
        "warm": {"process_wall_s": stats([w for w, _ in warm]), "stepping_s": stats([s for _, s in warm])},
    }


def bench_forces_cli(cosim: list[str], env: dict[str, str], tmp: Path, revolutions: int, overrides: list[str]) -> dict:
    """`cosim forces` with a warm cache: one untimed run compiles the force kernel, then timed repeats."""
    csv = tmp / "forces.csv"
    base = [*cosim, "forces", SCENARIO, "--csv", str(csv), "--quiet", *overrides]
    run_child([*base, "--revolutions", "1"], env)
    walls, inner = [], []
    samples = 0
    for _ in range(REPEATS):
        child = run_child([*base, "--revolutions", str(revolutions)], env)
        m = re.search(r"forces: .*?(\d+) samples in ([0-9.]+) s", child.stdout)
        if m is None:
            raise RuntimeError(f"unexpected `cosim forces` output:\n{child.stdout}")
        samples = int(m.group(1))
        walls.append(child.wall_s)
        inner.append(float(m.group(2)))
        csv.unlink()
    return {"samples": samples, "process_wall_s": stats(walls), "in_run_s": stats(inner)}


def bench_forces_compute(revolutions: int, overrides: list[str]) -> dict:
    """`RigidCut.advance` alone, in this process, after a warm-up call; a fresh cut per repeat (same work as the CLI)."""
    from cosim import scenario
    from workpiece_node.forces import RigidCut

    sc = scenario.load(ROOT / SCENARIO, overrides)
    warm = RigidCut.from_scenario(sc)
    total = int(round(revolutions * warm.samples_per_revolution))
    warm.advance(min(FORCES_BLOCK, total))
    times = []
    for _ in range(REPEATS):
        cut = RigidCut.from_scenario(sc)
        t0 = time.perf_counter()
        done = 0
        while done < total:
            done += len(cut.advance(min(FORCES_BLOCK, total - done)))
        times.append(time.perf_counter() - t0)
    return {"samples": total, "compute_s": stats(times)}


def bench_memory(cosim: list[str], env: dict[str, str], tmp: Path, durations: list[float]) -> dict:
    method = f"{GNU_TIME} -v (maximum resident set size)" if GNU_TIME.is_file() else "psutil RSS polling every 20 ms"
    runs = []
    for d in durations:
        out = tmp / f"mem-{d:g}"
        child = run_child([*cosim, "mono", SCENARIO, "--out", str(out), "--quiet", "--set", f"scenario.duration_s={d}"],
                          env, memory=True)
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
        shutil.rmtree(out)
        runs.append({"duration_s": d, "peak_rss_mb": child.max_rss_mb, "process_wall_s": child.wall_s,
                     "stepping_s": float(summary["wall_time_s"])})
    return {"method": method, "runs": runs, "ratio_longest_shortest": runs[-1]["peak_rss_mb"] / runs[0]["peak_rss_mb"]}


def _ok(value: float, limit: float) -> str:
    return "yes" if value <= limit else "**no**"


def table(res: dict) -> str:
    m, fc, fp, mem = res["mono"], res["forces_cli"], res["forces_compute"], res["memory"]
    cfg = res["config"]
    wp, ws = m["warm"]["process_wall_s"], m["warm"]["stepping_s"]
    paper_rate = PAPER_DURATION_S / PAPER_STEP_S / PAPER_MONO_S
    rate = m["steps"] / ws["min"]
    dur, rev = m["duration_s"], cfg["revolutions"]
    rows = [
        ("Measurement", "Ours", "Reference / target", "Meets"),
        (f"mono {dur:g} s, cold start (empty numba cache), process wall", f"{m['cold']['process_wall_s']:.2f} s", "-", "-"),
        ("mono cold, in-run stepping (includes JIT compile)", f"{m['cold']['stepping_s']:.2f} s", "-", "-"),
        (f"mono warm, process wall, min / median of {REPEATS}", f"{wp['min']:.2f} / {wp['median']:.2f} s",
         f"issue: <= {TARGET_MONO_S:g} s", _ok(wp["median"], TARGET_MONO_S)),
        (f"mono warm, in-run stepping, min / median of {REPEATS}", f"{ws['min']:.2f} / {ws['median']:.2f} s",
         f"issue: <= {TARGET_MONO_S:g} s; paper: {PAPER_MONO_S} s ({PAPER_DURATION_S:g} s, step not stated, "
         "i9-9900)", _ok(ws["median"], TARGET_MONO_S)),
        (f"mono warm throughput ({m['steps']:,} steps of {m['micro_step_s']:g} s)", f"{rate:,.0f} steps/s",
         f"paper: {paper_rate:,.0f} steps/s if its step was {PAPER_STEP_S:g} s", "-"),
        (f"forces {rev} rev ({fc['samples']:,} samples) warm, process wall, min / median",
         f"{fc['process_wall_s']['min']:.2f} / {fc['process_wall_s']['median']:.2f} s",
         f"issue: <= {TARGET_FORCES_S:g} s", _ok(fc["process_wall_s"]["median"], TARGET_FORCES_S)),
        ("forces warm, in-run time printed by the CLI (incl. CSV writing), min / median",
         f"{fc['in_run_s']['min']:.2f} / {fc['in_run_s']['median']:.2f} s", f"issue: <= {TARGET_FORCES_S:g} s",
         _ok(fc["in_run_s"]["median"], TARGET_FORCES_S)),
        (f"forces {rev} rev, `RigidCut.advance` compute only, min of {REPEATS}", f"{fp['compute_s']['min']:.3f} s",
         f"issue: <= {TARGET_FORCES_S:g} s", _ok(fp["compute_s"]["min"], TARGET_FORCES_S)),
    ]
    for run in mem["runs"]:
        rows.append((f"mono peak RSS, {run['duration_s']:g} s simulated", f"{run['peak_rss_mb']:.0f} MB",
                     f"issue: <= {TARGET_MEMORY_MB:g} MB", _ok(run["peak_rss_mb"], TARGET_MEMORY_MB)))
    first, last = mem["runs"][0]["duration_s"], mem["runs"][-1]["duration_s"]
    rows.append((f"peak RSS ratio {last:g} s / {first:g} s", f"{mem['ratio_longest_shortest']:.3f}",
                 f"flat (<= {FLAT_RATIO:.2f})", _ok(mem["ratio_longest_shortest"], FLAT_RATIO)))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |" for r in rows]
    lines.insert(1, "|" + "|".join("-" * (w + 2) for w in widths) + "|")
    mc = res["machine"]
    head = (f"Physics benchmark{' (--quick smoke run)' if cfg['quick'] else ''}: {mc['date']}, {mc['hostname']}, "
            f"{mc['cpu_model']} ({mc['logical_cpus']} logical CPUs), Python {mc['python']}, numpy {mc['numpy']}, "
            f"numba {mc['numba']}")
    foot = (f"Targets are checked on the median (on the min for the compute-only row). Peak memory: {mem['method']}; "
            "MB = 1e6 bytes.")
    return "\n".join([head, "", *lines, "", foot])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "physics.json", help="JSON results file")
    p.add_argument("--quick", action="store_true", help="smoke run: short durations, 100 revolutions")
    args = p.parse_args(argv)

    mono_overrides = ["--set", "scenario.duration_s=1.0"] if args.quick else []
    durations = [0.5, 1.0] if args.quick else [1.0, 2.5, 5.0]
    revolutions = 100 if args.quick else 1000
    cosim = cosim_command()

    with tempfile.TemporaryDirectory(prefix="cosim-bench-") as tmpdir:
        tmp = Path(tmpdir)
        cache = tmp / "numba-cache"
        cache.mkdir()
        # Before anything imports numba (which reads NUMBA_CACHE_DIR once) or cosim.jit (which honours it).
        os.environ["NUMBA_CACHE_DIR"] = str(cache)
        env = dict(os.environ)

        print(f"mono: cold start + {REPEATS} warm runs ...", file=sys.stderr, flush=True)
        mono = bench_mono(cosim, env, tmp, mono_overrides)
        print(f"forces: {revolutions} revolutions, CLI x {REPEATS} ...", file=sys.stderr, flush=True)
        forces_cli = bench_forces_cli(cosim, env, tmp, revolutions, [])
        print("forces: RigidCut.advance in process ...", file=sys.stderr, flush=True)
        forces_compute = bench_forces_compute(revolutions, [])
        print(f"memory: durations {', '.join(f'{d:g}' for d in durations)} s ...", file=sys.stderr, flush=True)
        memory = bench_memory(cosim, env, tmp, durations)

    res = {
        "machine": machine(),
        "config": {
            "quick": args.quick,
            "scenario": SCENARIO,
            "mono_overrides": mono_overrides,
            "memory_durations_s": durations,
            "revolutions": revolutions,
            "repeats": REPEATS,
            "timeout_s": TIMEOUT_S,
            "cosim": cosim,
        },
        "mono": mono,
        "forces_cli": forces_cli,
        "forces_compute": forces_compute,
        "memory": memory,
        "reference": {
            "paper_mono_s": PAPER_MONO_S, "paper_step_s": PAPER_STEP_S, "paper_duration_s": PAPER_DURATION_S,
            "paper_cpu": "Intel i9-9900", "target_mono_s": TARGET_MONO_S, "target_forces_s": TARGET_FORCES_S,
            "target_memory_mb": TARGET_MEMORY_MB, "flat_ratio": FLAT_RATIO,
        },
    }
    text = table(res)
    res["table_markdown"] = text
    print(text)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    print(f"\nresults -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
