"""Memory of a process that a stranger floods with 1 MB messages, four sessions of 300 each, one
after the other (docs/protocol.md "Trust"): a bare Zenoh subscriber with a no-op callback (no
project code on the receiving side), and the same behind the run key's door (Zenoh user/password).

    python bench/flood_memory.py

Measured here (zenoh 1.10.2): bare subscriber 33 -> 55, 75, 94, 114 MB (about 20 MB kept per
flooding session, by Zenoh itself); behind the door 33 -> 34.6 MB after all four (nothing links).
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cosim import auth  # noqa: E402
from cosim.transport import config, free_port, open_session  # noqa: E402

FLOOD = """
import sys, time
from cosim.transport import Bus, config
bus = Bus("fl", config("peer", [], [sys.argv[1]]), None)
t0 = time.monotonic()
while bus.connected_peers() == 0 and time.monotonic() - t0 < 5:
    time.sleep(0.05)
big = b"x" * (1 << 20)
for _ in range(300):
    bus.put("cosim/fl/robot/announce", big)
time.sleep(1)
bus.close()
"""


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def measure(door: bool) -> list[float]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(config("peer", [endpoint], []), auth.new_key() if door else None)
    sub = session.declare_subscriber("cosim/fl/**", lambda sample: None)
    sizes = [rss_mb()]
    for _ in range(4):
        subprocess.run([sys.executable, "-c", FLOOD, endpoint], capture_output=True, timeout=120)
        time.sleep(0.5)
        sizes.append(rss_mb())
    sub.undeclare()
    session.close()
    return sizes


if __name__ == "__main__":
    for door in (False, True):
        sizes = measure(door)
        print(f"{'behind the door' if door else 'bare subscriber'}: RSS " + " -> ".join(f"{s:.1f}" for s in sizes)
              + " MB")
