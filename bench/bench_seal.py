"""What the per-message seal costs on one hop, beside the same hop without it.

    python bench/bench_seal.py [--blocks 12] [--trips 2000] [--out bench/results/seal.json]

Two OS processes on loopback ping-pong an output-sized payload (242 bytes) through the project's
own hot path: ``Bus.sender`` (the data plane's put) and ``Bus.receiver(...).wait`` (its polled
receive with spin-yield). Each process holds three buses on sessions of their own: an open run
(``key=None``: the same code without any seal, and what `cosim launch` runs behind its door), a
sealed run as the data plane seals its outputs (``sender(..., ordered=True)``: the MAC alone,
cosim.auth version 2; the taker's order check, one tuple comparison, is not in this loop), and the
general seal every other message kind carries (version 1: sender, sequence, time and MAC). Blocks
of round trips rotate through the three (every order in turn), so the VM's drift falls on all
alike; each figure is the median over blocks of us per hop (round trip / 2), and a seal's cost
per hop is the median of its per-round differences to the open block of the same round.
Multiplied by a scheme's hops per macro step it is what authentication adds to that step on the
critical path.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

PAYLOAD = bytes(i % 256 for i in range(242))  # an output message's size


LANES = ("open", "data plane seal", "general seal")
ORDERS = ((0, 1, 2), (1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2))


def _time_seals(bus: object, acc: dict[str, list[float]]) -> None:
    """Timers around this bus's seal and open calls (~0.1 us each): what the seal adds in place."""
    pc = time.perf_counter

    def timed(f: object, label: str) -> object:
        def g(*a: object) -> object:
            t = pc()
            r = f(*a)  # type: ignore[operator]
            d = acc[label]
            d[0] += pc() - t
            d[1] += 1
            return r
        return g

    sealer, opener = bus._sealer, bus._opener  # type: ignore[attr-defined]
    sealer.seal = timed(sealer.seal, "seal")
    bare = sealer.bare_sealer
    sealer.bare_sealer = lambda key_expr: timed(bare(key_expr), "seal")
    opener.open = timed(opener.open, "open")
    bare_open = opener.bare_opener
    opener.bare_opener = lambda: timed(bare_open(), "open")


def child(role: str, ports: list[int], blocks: int, trips: int) -> None:
    from cosim import transport

    key = bytes.fromhex(os.environ["SEALBENCH_KEY"])
    os.environ.pop("COSIM_SEAL", None)
    me, peer = ("a", "b") if role == "ping" else ("b", "a")
    buses, lanes = [], []
    timers: dict[str, dict[str, list[float]]] = {}
    for port, k, ordered, run in zip(ports, (None, key, key), (False, True, False), ("sb-o", "sb-b", "sb-g"),
                                     strict=True):
        ep = f"tcp/127.0.0.1:{port}"
        conf = (transport.config(listen=[ep]) if role == "ping"
                else transport.config(listen=[], connect=[ep], plain_listener=False))
        bus = transport.Bus(run, conf, k)
        if k is not None:
            _time_seals(bus, timers.setdefault(LANES[len(buses)], {"seal": [0.0, 0], "open": [0.0, 0]}))
        buses.append(bus)
        lanes.append((bus.sender(me, "output", ordered=ordered), bus.receiver(bus.key(peer, "output"), ordered=ordered)))
    time.sleep(1.0)
    # meet: ping sends until pong answers, on each lane
    for send, recv in lanes:
        deadline = time.monotonic() + 20
        while True:
            if role == "ping":
                send(b"hello")
                if recv.wait(time.monotonic() + 0.05) is not None:
                    break
            else:
                if recv.wait(time.monotonic() + 0.05) is not None:
                    send(b"hello")
                    break
            if time.monotonic() > deadline:
                sys.exit(f"{role}: no link")
        if role == "pong":  # drain extra hellos ping sent while waiting
            t_end = time.monotonic() + 0.3
            while time.monotonic() < t_end:
                if recv.wait(time.monotonic() + 0.01) is not None:
                    send(b"hello")
    time.sleep(0.5)
    if role == "ping":
        # drain pong's extra hello answers
        for _, recv in lanes:
            while recv.wait(time.monotonic() + 0.05) is not None:
                pass
    results: dict[str, list[float]] = {lane: [] for lane in LANES}
    for b in range(3 * blocks):
        which = ORDERS[(b // 3) % len(ORDERS)][b % 3]
        send, recv = lanes[which]
        if role == "ping":
            t0 = time.perf_counter()
            for _ in range(trips):
                send(PAYLOAD)
                if recv.wait(time.monotonic() + 5) is None:
                    sys.exit("ping: lost pong")
            dt = time.perf_counter() - t0
            results[LANES[which]].append(1e6 * dt / trips / 2)
        else:
            for _ in range(trips):
                if recv.wait(time.monotonic() + 5) is None:
                    sys.exit("pong: lost ping")
                send(PAYLOAD)
    timed = {lane: {k: 1e6 * v[0] / max(v[1], 1) for k, v in t.items()} for lane, t in timers.items()}
    print(json.dumps({"results": results, "timed_" + role: timed}) if role == "ping" else json.dumps(timed),
          file=sys.stdout if role == "ping" else sys.stderr)
    for bus in buses:
        bus.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--blocks", type=int, default=12, help="rounds (one block of each kind)")
    ap.add_argument("--trips", type=int, default=2000, help="round trips per block")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "seal.json")
    ap.add_argument("--child", choices=("ping", "pong"), help=argparse.SUPPRESS)
    ap.add_argument("--ports", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, [int(p) for p in args.ports.split(",")], args.blocks, args.trips)
        return
    from cosim import auth, transport

    ports = ",".join(str(transport.free_port()) for _ in LANES)
    env = dict(os.environ, SEALBENCH_KEY=auth.new_key().hex())
    cmd = [sys.executable, str(Path(__file__).resolve()), "--blocks", str(args.blocks), "--trips", str(args.trips),
           "--ports", ports]
    ping = subprocess.Popen([*cmd, "--child", "ping"], env=env, stdout=subprocess.PIPE, text=True)
    time.sleep(0.3)
    pong = subprocess.Popen([*cmd, "--child", "pong"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    timeout = 60 + args.blocks * args.trips * 3 * 2e-3
    try:
        out, _ = ping.communicate(timeout=timeout)
        _, pong_err = pong.communicate(timeout=10)
    finally:
        for p in (ping, pong):
            if p.poll() is None:
                p.kill()
                p.wait()
    if ping.returncode != 0:
        sys.exit(f"bench_seal: ping exited {ping.returncode}")
    got = json.loads(out)
    res = got["results"]
    timed = {lane: {k: (v + json.loads(pong_err.strip().splitlines()[-1])[lane][k]) / 2 for k, v in t.items()}
             for lane, t in got["timed_ping"].items()}
    summary: dict[str, object] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                  "rounds": args.blocks, "trips": args.trips, "payload_bytes": len(PAYLOAD)}
    lines = []
    for lane in LANES:
        entry: dict[str, object] = {"us_per_hop": statistics.median(res[lane])}
        if lane != "open":
            entry["in_place_us"] = timed[lane]
            diffs = sorted(s - o for s, o in zip(res[lane], res["open"], strict=True))
            entry |= {"cost_us_per_hop": statistics.median(diffs),
                      "cost_quartiles_us": [diffs[len(diffs) // 4], diffs[(3 * len(diffs)) // 4]]}
            lines.append(f"{lane} +{entry['cost_us_per_hop']:.1f} us per hop (quartiles of the rounds "
                         f"{diffs[len(diffs) // 4]:.1f} to {diffs[(3 * len(diffs)) // 4]:.1f}; in place: seal "
                         f"{timed[lane]['seal']:.1f} us, open {timed[lane]['open']:.1f} us)")
        summary[lane] = entry
    summary["raw"] = res
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"one hop, {len(PAYLOAD)} bytes, {args.blocks} rounds of {args.trips} round trips per kind: open "
          f"{summary['open']['us_per_hop']:.1f} us; " + "; ".join(lines))  # type: ignore[index]


if __name__ == "__main__":
    main()
