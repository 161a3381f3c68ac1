"""Where a participant's turn goes: every piece of one attempt at a macro step timed in place.

    python bench/turn_profile.py [--scheme iterative] [--h 1e-4] [--seconds 1] [--out bench/results/turn.json]

Runs one real ``cosim launch`` (paper scenario) whose participant processes load a
``sitecustomize`` that wraps the functions of one turn with ``perf_counter`` timers: the wait for a
peer's output (spinning included), the bus's accept (seal opened), the model's step and observe,
the put (seal + Zenoh), the record buffer, the algorithm's residual, extrapolation and
interpolation. Reported per turn (one ``Local.begin_step``, i.e. per attempt at a step) for each
participant. The timers add ~0.3 us per wrapped call, so the sum runs a little above an untimed run;
``py-spy`` (``bench/profile_step.py``) samples without that cost but cannot split C calls.

What it shows (the paper scenario, h = 1e-4 s): a participant's own share of an iteration is the
turn minus its wait; the pure hop is what is left of the iteration once both own shares are taken.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import textwrap
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SITE = textwrap.dedent('''
    import atexit, importlib.abc, json, os, sys, time
    _acc = {}
    pc = time.perf_counter

    def _wrap(owner, attr, label):
        orig = getattr(owner, attr)
        def timed(*a, **k):
            t = pc()
            try:
                return orig(*a, **k)
            finally:
                d = _acc.setdefault(label, [0.0, 0]); d[0] += pc() - t; d[1] += 1
        setattr(owner, attr, timed)

    def _patch():
        from cosim import algorithms, auth, dataplane, records, transport
        _wrap(transport.Receiver, "wait", "wait for a peer (spinning included)")
        _wrap(dataplane.Stepper, "run", "run")
        _wrap(transport.Bus, "_accept", "accept (seal opened)")
        _wrap(auth.Opener, "open", "  of which open")
        for owner, attr, label in ((transport.Bus, "_accept_ordered", "accept (seal opened)"),
                                   (auth.Opener, "bare_opener", "  of which open")):
            def make(orig=getattr(owner, attr), label=label):
                def timed_factory(self):
                    f = orig(self)
                    def timed(*a):
                        t = pc()
                        try:
                            return f(*a)
                        finally:
                            d = _acc.setdefault(label, [0.0, 0]); d[0] += pc() - t; d[1] += 1
                    return timed
                return timed_factory
            setattr(owner, attr, make())
        _wrap(dataplane.Local, "begin_step", "own step, send, record")
        _wrap(records.RecordBuffer, "add", "record buffer")
        _wrap(algorithms.Master, "_residual", "convergence test")
        _wrap(algorithms, "interpolation_coeffs", "interpolation")
        _wrap(algorithms, "extrapolation_coeffs", "extrapolation")
        _wrap(algorithms.Master, "_accept", "accept step (finite check)")
        for mod, cls in (("robot_node.participant", "RobotParticipant"),
                         ("workpiece_node.participant", "WorkpieceParticipant")):
            c = getattr(__import__(mod, fromlist=[cls]), cls)
            _wrap(c, "begin_step", "model step"); _wrap(c, "observe", "model observe")
            _wrap(c, "restore", "model restore")
        sender = transport.Bus.sender
        def timed_sender(self, participant, kind, ordered=False):
            put = sender(self, participant, kind, ordered)
            if kind != "output":
                return put
            def timed_put(payload):
                t = pc(); put(payload); d = _acc.setdefault("put (seal + Zenoh)", [0.0, 0]); d[0] += pc() - t; d[1] += 1
            return timed_put
        transport.Bus.sender = timed_sender

    def _dump():
        if "run" in _acc:
            path = os.path.join(os.environ["COSIM_TURN_DIR"], os.path.basename(os.path.dirname(sys.argv[0])) + ".json")
            with open(path, "w") as f:
                json.dump(_acc, f)

    atexit.register(_dump)

    class _Hook(importlib.abc.MetaPathFinder):
        def find_spec(self, fullname, path, target=None):
            if fullname == "cosim.node":
                sys.meta_path.remove(self)
                import cosim.dataplane, cosim.transport  # noqa: F401
                _patch()
            return None

    sys.meta_path.insert(0, _Hook())
''')


def launch_with_site(site: str, scheme: str, h: float, seconds: float, read: Callable[[Path, dict], dict],
                     **env: str) -> dict:
    """One ``cosim launch`` of the paper scenario whose processes load ``site`` as their
    ``sitecustomize`` (``COSIM_TURN_DIR`` names a directory they may write to); ``read(dir,
    summary)`` takes what they wrote there before it is removed."""
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "site").mkdir()
        (Path(tmp) / "site" / "sitecustomize.py").write_text(site)
        full = dict(os.environ, PYTHONPATH=os.pathsep.join([str(Path(tmp) / "site"), str(ROOT),
                                                            os.environ.get("PYTHONPATH", "")]),
                    COSIM_TURN_DIR=tmp, **env)
        out = Path(tmp) / "run"
        subprocess.run([sys.executable, "-m", "cosim.cli", "launch", str(ROOT / "scenarios" / "paper.toml"), "--out",
                        str(out), "--quiet", "--set", f"cosim.scheme={scheme}", "--set", f"cosim.macro_step_s={h}",
                        "--set", f"scenario.duration_s={seconds}"], env=full, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=900)
        return read(Path(tmp), json.loads((out / "summary.json").read_text()))


def profile(scheme: str, h: float, seconds: float) -> dict:
    def read(tmp: Path, summary: dict) -> dict:
        res: dict = {"scheme": scheme, "h": h, "seconds": seconds, "stepping_s": summary["wall_time_s"],
                     "macro_steps": summary["rows"] - 1,
                     "mean_iterations": summary.get("mean_iterations", 1.0), "participants": {}}
        for name in ("robot_node", "workpiece_node"):
            acc = json.loads((tmp / f"{name}.json").read_text())
            turns = acc["own step, send, record"][1]
            res["participants"][name.split("_")[0]] = {
                "turns": turns, "us_per_turn": {k: 1e6 * t / turns for k, (t, _) in acc.items()},
                "calls_per_turn": {k: n / turns for k, (_, n) in acc.items()}}
        return res
    return launch_with_site(SITE, scheme, h, seconds, read)


def table(res: dict) -> str:
    parts = res["participants"]
    names = list(parts)
    keys = sorted({k for p in parts.values() for k in p["us_per_turn"] if k != "run"},
                  key=lambda k: -parts[names[0]]["us_per_turn"].get(k, 0.0))
    turn = {n: parts[n]["us_per_turn"]["run"] for n in names}
    lines = [f"{res['scheme']}, h = {res['h']:g} s, {res['seconds']:g} s of the paper scenario: "
             f"{1e6 * res['stepping_s'] / res['macro_steps']:.0f} us per macro step, "
             f"{res['mean_iterations']:.2f} iterations; per turn (one attempt) "
             + ", ".join(f"{n} {turn[n]:.0f} us" for n in names), "",
             "| us per turn | " + " | ".join(names) + " |", "|---|" + "---|" * len(names)]
    for k in keys:
        lines.append(f"| {k} | " + " | ".join(f"{parts[n]['us_per_turn'].get(k, 0.0):.1f}" for n in names) + " |")
    own = {n: turn[n] - parts[n]["us_per_turn"]["wait for a peer (spinning included)"] for n in names}
    lines.append("| **own share (turn - wait)** | " + " | ".join(f"**{own[n]:.1f}**" for n in names) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scheme", default="iterative")
    ap.add_argument("--h", type=float, default=1e-4)
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds of the paper scenario")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "turn.json")
    args = ap.parse_args()
    res = profile(args.scheme, args.h, args.seconds)
    res["markdown"] = table(res)
    print(res["markdown"])
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(res, indent=2) + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
