"""Wire contract: the generated JSON Schemas match the message classes and describe the bytes the
codec puts on the wire (checked with an independent JSON Schema validator)."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest

import schemas
from cosim import codec
from schemas.messages import Announce, Bye, Error, Init, Port, Ready, Result, Stats, Step, Stop

ROOT = Path(__file__).resolve().parents[1]

SAMPLES = [
    Announce(run="r", name="robot", role="robot", instance="i", pid=1, host="h", inputs=[Port("force", "N", 3)],
             outputs=[Port("position", "m", 3)], columns=["q1_m"], capabilities=["save-restore"]),
    Init(run="r", name="robot", instance="i", scenario={"scenario": {"name": "x"}}, u0=None),
    Ready(run="r", name="robot", instance="i", outputs=[1.0, 2.0], observe=[0.5]),
    Step(run="r", name="robot", instance="i", seq=3, step=2, iteration=1, micro_index=20, n_micro=10, t=2e-4, h=1e-4,
         save=False, restore=True, inputs=np.arange(6.0).reshape(2, 3).tolist()),
    Result(run="r", name="robot", instance="i", seq=3, step=2, iteration=1, t=3e-4, outputs=[0.1, 0.2, 0.3],
           work=1e-9, observe=[1.0], compute_s=1e-5),
    Stop(run="r", status="ok", reason="done"),
    Bye(run="r", name="robot", instance="i", stats=Stats(steps=1, commands=2, restores=1, rejected=0, compute_s=0.1)),
    Error(run="r", name="robot", instance="i", step=None, message="boom"),
]


def test_committed_schemas_are_generated_from_the_message_classes() -> None:
    for name in schemas.MESSAGES:
        assert (ROOT / "schemas" / f"{name}.schema.json").read_bytes() == schemas.text(name), \
            f"run python -m schemas to regenerate {name}.schema.json"


@pytest.mark.parametrize("msg", SAMPLES, ids=[type(m).__name__ for m in SAMPLES])
def test_every_message_round_trips_and_matches_its_schema(msg: object) -> None:
    kind = type(msg).__struct_config__.tag  # type: ignore[attr-defined]
    payload = codec.encode(msg)  # type: ignore[arg-type]
    assert codec.decode(kind, payload, "r") == msg
    jsonschema.validate(json.loads(payload), schemas.json_schema(kind))


@pytest.mark.parametrize(("payload", "reason"), [
    (b"\x00garbage", "malformed"),
    (b'{"type":"stop","sche', "malformed"),
    (b'{"type":"step"}', "Invalid value 'step'"),
    (b'{"type":"stop","schema_version":1,"run":"r","status":"maybe","reason":""}', "status"),
    (b'{"type":"stop","schema_version":2,"run":"r","status":"ok","reason":""}', "schema_version"),
    (b'{"type":"stop","schema_version":1,"run":"r","status":"ok","reason":"","extra":1}', "extra"),
    (b'{"type":"result","schema_version":1,"run":"r","status":"ok","reason":""}', "result"),
])
def test_bad_payloads_are_rejected_with_a_reason(payload: bytes, reason: str) -> None:
    with pytest.raises(codec.DecodeError, match=reason):
        codec.decode("stop", payload, "r")


def test_a_message_for_another_run_is_rejected() -> None:
    with pytest.raises(codec.DecodeError, match="for run 'other'"):
        codec.decode("stop", codec.encode(Stop(run="other", status="ok", reason="")), "r")
