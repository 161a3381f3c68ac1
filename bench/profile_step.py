"""Where a distributed macro step's time goes, per process: a sampling profile (py-spy, the
``bench`` extra) of the master, the robot and the workpiece during one real ``cosim launch``.

    python bench/profile_step.py [--scheme jacobi] [--h 1e-4] [--seconds 4] [--out bench/results/profile.json]

Each sample of a process's main thread is put in one bucket by the innermost frame of ours that
it is in: waiting (for a peer, a grant or the master's inbox), the model's kernel, the codec,
records, the algorithm copy, the master's checks and time series, the rest. Reported as a share of
the main thread's samples and, with the run's per-step wall time, as microseconds per macro step.
"""

from __future__ import annotations

import argparse
import collections
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# (bucket, substring of a frame "function (file:line)"), first match from the innermost frame out
BUCKETS = [
    ("wait", "Receiver.wait"), ("wait", "Inbox.wait"), ("wait", "Stepper._wait_grant"),
    ("model", "Participant.begin_step"), ("model", "Participant.step"), ("model", "participant.py"),
    ("codec", "msgspec"), ("codec", "codec.py"), ("codec", "Outputs.next"),
    ("records", "records.py"), ("records", "Stepper.flush"), ("records", "Checked.take"),
    ("send", "Bus.put"), ("send", "Local.begin_step"),
    ("check", "Checked.end_step"), ("time series", "harness.py"), ("tap", "observer.py"),
    ("algorithm", "algorithms.py"), ("algorithm", "acceleration.py"), ("algorithm", "dataplane.py"),
]


def bucket(stack: list[str]) -> str:
    for frame in reversed(stack):
        for name, needle in BUCKETS:
            if needle in frame:
                return name
    return "other"


def profile(scheme: str, h: float, seconds: float) -> dict:
    if shutil.which("py-spy") is None:
        raise SystemExit("py-spy is not installed: pip install -e '.[bench]'")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "run"
        run = f"profile-{int(time.time())}"
        launch = subprocess.Popen([sys.executable, "-m", "cosim.cli", "launch", str(ROOT / "scenarios" / "paper.toml"),
                                   "--out", str(out), "--quiet", "--run", run, "--set", f"cosim.scheme={scheme}", "--set",
                                   f"cosim.macro_step_s={h}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            pids: dict[str, int] = {}
            deadline = time.monotonic() + 120
            while len(pids) < 3 and time.monotonic() < deadline:
                ps = subprocess.run(["ps", "-eo", "pid,args"], capture_output=True, text=True).stdout
                for line in ps.splitlines():
                    pid, _, cmd = line.strip().partition(" ")
                    for role in ("master_node", "robot_node", "workpiece_node"):
                        if f"-m {role} " in cmd and run in cmd:
                            pids[role.split("_")[0]] = int(pid)
                time.sleep(0.2)
            # past the handshake: the time series file grows once the master checks steps
            while not (out / "iterations.npy").exists() and time.monotonic() < deadline:
                time.sleep(0.1)
            time.sleep(1.0)
            secs = str(max(1, round(seconds)))  # py-spy takes whole seconds
            spies = {name: subprocess.Popen(["py-spy", "record", "-p", str(pid), "-d", secs, "-r", "1000",
                                             "-f", "raw", "-o", f"{tmp}/{name}.txt"],
                                            stdout=subprocess.DEVNULL, stderr=open(f"{tmp}/{name}.err", "w"))  # noqa: SIM115
                     for name, pid in pids.items()}
            for spy in spies.values():
                spy.wait(timeout=seconds + 60)
            launch.wait(timeout=3600)
            for name in spies:
                err = Path(f"{tmp}/{name}.err").read_text()
                if not Path(f"{tmp}/{name}.txt").exists():
                    raise SystemExit(f"py-spy on {name}: {err.strip()[-300:]}")
            summary = json.loads((out / "summary.json").read_text())
            per_step_us = 1e6 * summary["wall_time_s"] / (summary["rows"] - 1)
            result = {"scheme": scheme, "h": h, "per_step_us": per_step_us, "mean_iterations": summary["mean_iterations"],
                      "processes": {}}
            for name in spies:
                counts: collections.Counter[str] = collections.Counter()
                for line in Path(f"{tmp}/{name}.txt").read_text().splitlines():
                    stack, _, n = line.rpartition(" ")
                    frames = stack.split(";")
                    if not any("MainThread" in f or "<module>" in f for f in frames[:3]):
                        continue  # Zenoh's callback threads and the observer feeder
                    counts[bucket(frames)] += int(n)
                total = sum(counts.values()) or 1
                result["processes"][name] = {k: {"share": v / total, "us_per_step": per_step_us * v / total}
                                             for k, v in counts.most_common()}
            return result
        finally:
            if launch.poll() is None:
                launch.kill()
                launch.wait(timeout=10)


def markdown(res: dict) -> str:
    lines = [f"Profile of one macro step, {res['scheme']}, h = {res['h']:g} s, paper scenario: "
             f"{res['per_step_us']:.0f} us per macro step ({res['mean_iterations']:.2f} iterations)", "",
             "| process | " + " | ".join(n for n, _ in dict.fromkeys((b, 0) for b, _ in BUCKETS)) + " | other |",
             "|---|" + "---|" * (len(dict.fromkeys(b for b, _ in BUCKETS)) + 1)]
    names = list(dict.fromkeys(b for b, _ in BUCKETS)) + ["other"]
    for proc, buckets in res["processes"].items():
        cells = [f"{buckets[n]['us_per_step']:.0f}" if n in buckets else "0" for n in names]
        lines.append(f"| {proc} | " + " | ".join(cells) + " |")
    lines.append("\n(us per macro step of each process's main thread; sampled by py-spy at 1 kHz)")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", default="jacobi")
    ap.add_argument("--h", type=float, default=1e-4)
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "profile.json")
    args = ap.parse_args()
    res = profile(args.scheme, args.h, args.seconds)
    res["markdown"] = markdown(res)
    print(res["markdown"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
