"""A hostile process on the run's network, without the run's key (tests/test_trust.py runs it).

``python tests/rogue.py RUN ENDPOINT SECONDS SCENARIO`` links to ENDPOINT, says ``linked N`` (N:
the Zenoh peers its session sees), and for SECONDS does everything a stranger can think of: it
announces itself as the workpiece, squats liveliness tokens, sends the robot an init of its own
(a 500 kg robot) and a start, forges robot outputs ahead of the robot, replays every sealed
message it overhears verbatim (payload and seal) and on other keys, stops the run and reports
errors, and floods the master with 300 announcements of 1 MB once the run is stepping (or, not
linked, at once, saying ``flooded``: it puts them anyway). Then it prints
``sent {...}`` (JSON counts per attack).
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections import Counter, deque

import msgspec
import zenoh

from cosim import codec
from cosim.scenario import load
from cosim.transport import Bus, config
from schemas.messages import Announce, Error, Init, Output, Port, Start, Stop

run, endpoint, seconds, scenario_file = sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4]
bus = Bus(run, config("peer", [], [endpoint]), None)  # no key: whatever it puts is unsealed
session = bus.session
heard: deque[tuple[str, bytes, bytes | None]] = deque(maxlen=256)
robot_instance: list[str] = []
last_robot_step = [-1]


def on_sample(sample: zenoh.Sample) -> None:
    key = str(sample.key_expr)
    payload = bytes(sample.payload.to_bytes())
    att = sample.attachment
    heard.append((key, payload, None if att is None else bytes(att.to_bytes())))
    if key.endswith("/robot/announce") and not robot_instance:
        with contextlib.suppress(msgspec.DecodeError, KeyError, TypeError):
            robot_instance.append(msgspec.json.decode(payload)["instance"])
    if key.endswith("/robot/output"):
        with contextlib.suppress(msgspec.DecodeError, KeyError, TypeError, ValueError):
            last_robot_step[0] = max(last_robot_step[0], int(msgspec.json.decode(payload)["step"]))


subscriber = session.declare_subscriber(f"cosim/{run}/**", on_sample, allowed_origin=zenoh.Locality.REMOTE)
tokens = [session.liveliness().declare_token(k) for k in (
    f"cosim/{run}/workpiece/alive/squat", f"cosim/{run}/workpiece/alive/squat/{'0' * 32}",
    f"cosim/{run}/robot/alive/squat/abc", f"cosim/{run}/master/alive/squat/{'f' * 32}")]
deadline = time.monotonic() + 10
while bus.connected_peers() == 0 and time.monotonic() < deadline:
    time.sleep(0.05)
print("linked", bus.connected_peers(), flush=True)
big = codec.encode(Announce(run=run, name="workpiece", role="workpiece", instance="rogue0000001", pid=1,
                            host="x" * (1 << 20), inputs=[], outputs=[], columns=[], capabilities=[]))
if bus.connected_peers() == 0:  # shut out: put the flood anyway, before the run starts
    for _ in range(300):
        bus.put(bus.key("robot", "announce"), big)
    print("flooded", flush=True)

ports = {"in": [Port("force", "N", 3)], "out": [Port("position", "m", 3), Port("velocity", "m/s", 3)]}
fake_wp = Announce(run=run, name="workpiece", role="workpiece", instance="rogue0000001", pid=1, host="rogue",
                   inputs=ports["out"], outputs=ports["in"], columns=[], capabilities=["save-restore"])
heavy = load(scenario_file).data
heavy = {**heavy, "robot": {**heavy["robot"], "mass_kg": 500.0}}
sent: Counter[str] = Counter()
end = time.monotonic() + seconds
next_replay = 0
try:
    while time.monotonic() < end:
        bus.put(bus.key("workpiece", "announce"), codec.encode(fake_wp))
        sent["announce as workpiece"] += 1
        if robot_instance:
            inst = robot_instance[0]
            bus.put(bus.key("robot", "init"), codec.encode(Init(run=run, name="robot", instance=inst, scenario=heavy,
                                                                u0=None)))
            bus.put(bus.key("robot", "start"), codec.encode(Start(run=run, name="robot", instance=inst,
                                                                  participants=[], grant=10**9, batch=1,
                                                                  step_timeout_s=0.001)))
            sent["init and start to the robot"] += 2
            step = last_robot_step[0]
            if step >= 0:
                bus.put(bus.key("robot", "output"), codec.encode(Output(run=run, name="robot", instance=inst,
                                                                        step=step + 1, iteration=0,
                                                                        outputs=[0.1] * 6)))
                sent["forged robot output"] += 1
        bus.put(bus.key("master", "stop"), codec.encode(Stop(run=run, status="error", reason="rogue")))
        bus.put(bus.key("workpiece", "error"), codec.encode(Error(run=run, name="workpiece", instance="x", step=0,
                                                                  message="rogue", blame="robot")))
        sent["stop and error"] += 2
        # replays: every sealed message overheard, verbatim and on another participant's key
        for key, payload, seal in list(heard)[next_replay % 256:]:
            session.put(key, payload, attachment=seal)
            session.put(key.replace("/robot/", "/workpiece/"), payload, attachment=seal)
            sent["replayed"] += 2
        next_replay = len(heard)
        if last_robot_step[0] > 100 and sent["1 MB announcements"] < 300:
            for _ in range(10):
                bus.put(bus.key("robot", "announce"), big)
                sent["1 MB announcements"] += 1
        time.sleep(0.01)
finally:
    for token in tokens:
        token.undeclare()
    subscriber.undeclare()
    bus.close()
print("sent", json.dumps(sent), flush=True)
