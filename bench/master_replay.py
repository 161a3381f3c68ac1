"""The master's own work per macro step, without the run around it: its copy of the algorithm,
the checks of every record and the time series, fed the messages a recorded ``cosim launch``
received, in the order it received them.

    python bench/master_replay.py RUN_DIR [--repeats 5] [--profile]

RUN_DIR is the output directory of a ``cosim launch`` with its recording (``run.mcap``). Every
repeat builds the master's participants (``master_node.remote.Checked``) from the recorded
announcements, queues the recorded ``ready``, ``results`` and ``bye`` messages in their inbox and
runs ``master_node.harness.run`` over them into a temporary directory, so each record is checked
exactly as in the run; the replay's ``timeseries.npy`` and ``iterations.npy`` must then equal the
run's bit for bit (it says so, or exits 1). Reported: CPU and wall microseconds per macro step, the
minimum and median of the repeats. In the running master this work shares two cores with the
participants; here it runs alone, so it is the floor of what the master costs per step.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import logging
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cosim import codec  # noqa: E402
from cosim.scenario import load  # noqa: E402
from master_node import harness  # noqa: E402
from master_node.process import expected_ports  # noqa: E402
from master_node.remote import Checked, Inbox  # noqa: E402


class RecordedBus:
    """What the master's participants ask of a bus, with nothing sent anywhere."""

    def __init__(self, run: str) -> None:
        self.run = run

    def key(self, name: str, kind: str) -> str:
        return f"cosim/{self.run}/{name}/{kind}"

    def subscribe(self, key: str, callback: Any) -> None:
        pass

    def publish(self, name: str, msg: Any) -> None:
        pass


def recorded(run_dir: Path) -> tuple[str, dict[str, Any], list[tuple[str, str, bytes]]]:
    """The run id, the announcements by name and the participants' messages to the master in the
    order the recording holds them."""
    announced: dict[str, Any] = {}
    inbox: list[tuple[str, str, bytes]] = []
    run = ""
    with open(run_dir / "run.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            _, run, name, kind = channel.topic.split("/", 3)
            if kind == "announce":
                announced[name] = codec.decode("announce", message.data, run)
            elif kind in ("ready", "results", "bye"):
                inbox.append((name, kind, message.data))
    return run, announced, inbox


def replay(run_dir: Path, sc: Any, run: str, announced: dict[str, Any], messages: list[tuple[str, str, bytes]],
           out: Path, profile: cProfile.Profile | None = None) -> tuple[float, float]:
    """(CPU s, wall s) of one replay of the master's stepping, into ``out``."""
    log = logging.getLogger("replay")
    inbox = Inbox(RecordedBus(run), log)  # type: ignore[arg-type]
    expected = expected_ports(sc)
    members = []
    for name in expected:
        member = Checked(inbox, announced[name], sc.data, sc.micro_step, 10.0, 10.0, expected[name])
        member.work_sign = harness.work_sign(name)
        members.append(member)
    for item in messages:
        inbox.queue.put(item)
    cpu, wall = time.process_time(), time.perf_counter()
    if profile is not None:
        profile.enable()
    harness.run(sc, out, participants=members)
    if profile is not None:
        profile.disable()
    return time.process_time() - cpu, time.perf_counter() - wall


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--profile", action="store_true", help="cProfile one more repeat, top 25 by own time")
    args = ap.parse_args()
    summary = json.loads((args.run_dir / "summary.json").read_text())
    sc = load(summary["scenario_file"], summary["overrides"])
    run, announced, messages = recorded(args.run_dir)
    steps = sc.n_macro
    cpus, walls = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            cpu, wall = replay(args.run_dir, sc, run, announced, messages, Path(tmp) / f"r{i}")
            cpus.append(cpu)
            walls.append(wall)
        for name in ("timeseries.npy", "iterations.npy"):
            ours, theirs = np.load(Path(tmp) / "r0" / name), np.load(args.run_dir / name)
            if ours.tobytes() != theirs.tobytes():
                print(f"error: the replay's {name} differs from the run's", file=sys.stderr)
                return 1
        if args.profile:
            prof = cProfile.Profile()
            replay(args.run_dir, sc, run, announced, messages, Path(tmp) / "prof", prof)
            pstats.Stats(prof).sort_stats("tottime").print_stats(25)
    us = [1e6 * c / steps for c in cpus]
    wus = [1e6 * w / steps for w in walls]
    print(f"{summary['scheme']}, {steps} macro steps, {summary['mean_iterations']:.2f} iterations per step: the "
          f"master's stepping {min(us):.1f} us CPU per step (median {statistics.median(us):.1f}), wall "
          f"{min(wus):.1f} (median {statistics.median(wus):.1f}), over {args.repeats} repeats; the time series "
          f"bit-identical to the run's")
    return 0


if __name__ == "__main__":
    sys.exit(main())
