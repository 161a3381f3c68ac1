"""Message definitions of the bus, version 1. One class per message; the codec
(``cosim.codec``) decodes into them with full validation, and ``schemas/<type>.schema.json``
(JSON Schema, written by ``python -m schemas``) is generated from them for MCAP and for people.

Every message carries ``type`` (the tag), ``schema_version`` and ``run``. Units: SI, stated
per field. Times in seconds, forces in newtons, positions in metres.
"""

from __future__ import annotations

from typing import Any, Literal

import msgspec

SCHEMA_VERSION = 1


class Message(msgspec.Struct, tag_field="type", forbid_unknown_fields=True, kw_only=True):
    schema_version: Literal[1] = 1  # SCHEMA_VERSION
    run: str


class Port(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    unit: str
    size: int


class Announce(Message, tag="announce"):
    """A participant joins a run: who it is and what it exchanges."""

    name: str
    role: str
    instance: str  # unique per process
    pid: int
    host: str
    inputs: list[Port]
    outputs: list[Port]
    columns: list[str]  # time-series columns it observes
    capabilities: list[str]


class Init(Message, tag="init"):
    """The master accepts one instance and hands it the scenario (one file, at the master)."""

    name: str
    instance: str
    scenario: dict[str, Any]  # validated scenario, in the file's units
    u0: list[float] | None  # inputs at t = 0 for a participant with direct feedthrough


class Ready(Message, tag="ready"):
    """Initialised (model built, kernels compiled): outputs and observed values at t = 0."""

    name: str
    instance: str
    outputs: list[float]
    observe: list[float]


class Step(Message, tag="step"):
    """Advance one macro step from t to t + h, or repeat it (restore first)."""

    name: str
    instance: str
    seq: int  # master's sequence number of this command
    step: int  # macro step index n, t = n h
    iteration: int  # 0 for the first attempt
    micro_index: int  # micro step index of t
    n_micro: int
    t: float
    h: float
    save: bool
    restore: bool
    inputs: list[list[float]]  # row i multiplies s**i, s = (t' - t) / h; columns in port order


class Result(Message, tag="result"):
    """Outputs at t + h for the step command with the same seq."""

    name: str
    instance: str
    seq: int
    step: int
    iteration: int
    t: float  # end of the step
    outputs: list[float]
    work: float  # J: interface work over the step as this side saw it
    observe: list[float]
    compute_s: float  # time spent stepping the model


class Stop(Message, tag="stop"):
    """The master ends the run."""

    status: Literal["ok", "error"]
    reason: str


class Stats(msgspec.Struct, forbid_unknown_fields=True):
    steps: int
    commands: int
    restores: int
    rejected: int
    compute_s: float


class Bye(Message, tag="bye"):
    """A participant leaves, with its statistics."""

    name: str
    instance: str
    stats: Stats


class Error(Message, tag="error"):
    """Something went wrong; the sender says what."""

    name: str
    instance: str
    step: int | None
    message: str


TYPES: dict[str, type[Message]] = {
    "announce": Announce, "init": Init, "ready": Ready, "step": Step, "result": Result, "stop": Stop,
    "bye": Bye, "error": Error,
}
