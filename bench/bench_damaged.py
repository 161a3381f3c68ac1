"""``cosim recover`` on damaged copies of a recording: N bytes flipped at seeded offsets, a zeroed
64 KiB block in the middle, a cut in the middle; what it saved and dropped, how long it took, and
how long the reading alone takes (``cosim.tools.mcapscan`` over every message, best of 3, in process).

    python bench/bench_damaged.py RUN.mcap [--flips 1,10,100,1000] [--seed 0]

Prints a markdown table (the figures docs/architecture.md quotes); the intact file first.
"""

from __future__ import annotations

import argparse
import random
import re
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim.tools.mcapscan import McapScan  # noqa: E402


def variants(data: bytes, flips: list[int], seed: int) -> dict[str, bytes]:
    out = {"intact": data}
    for n in flips:
        d = bytearray(data)
        for o in random.Random(f"{seed}-{n}").sample(range(8, len(d)), n):
            d[o] ^= 0xFF
        out[f"{n} bytes flipped"] = bytes(d)
    d = bytearray(data)
    d[len(d) // 2:len(d) // 2 + 65536] = bytes(65536)
    out["64 KiB zeroed mid-file"] = bytes(d)
    out["cut mid-file"] = data[:len(data) // 2]
    return out


def scan_time(path: Path) -> float:
    best = float("inf")
    for _ in range(3):
        began = time.perf_counter()
        with warnings.catch_warnings(), McapScan(path) as scan:
            warnings.simplefilter("ignore")
            for _item in scan.messages():
                pass
        best = min(best, time.perf_counter() - began)
    return best


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap", type=Path)
    ap.add_argument("--flips", default="1,10,100,1000")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    data = args.mcap.read_bytes()
    print(f"{args.mcap}: {len(data) / 1e6:.1f} MB\n")
    print("| damage | saved | dropped | recover's time [s] | process [s] | scan alone [s] |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for name, blob in variants(data, [int(n) for n in args.flips.split(",")], args.seed).items():
            src = Path(tmp) / "damaged.mcap"
            src.write_bytes(blob)
            began = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "cosim.cli", "recover", str(src), "--out",
                                   str(Path(tmp) / "recovered.mcap")], capture_output=True, text=True, timeout=600)
            wall = time.perf_counter() - began
            m = re.match(r"recovered (\d+) messages .* in ([\d.]+) s: dropped (\d+)( and what followed the cut)?",
                         proc.stdout)
            if m is None:
                print(f"| {name} | exit {proc.returncode}: {proc.stderr.strip()[:120]} | | | {wall:.2f} |")
                continue
            dropped = m[3] + (" + the cut's tail" if m[4] else "")
            print(f"| {name} | {m[1]} | {dropped} | {m[2]} | {wall:.2f} | {scan_time(src):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
