"""Message definitions of the bus, version 2. One class per message; the codec
(``cosim.codec``) decodes into them with full validation, and ``schemas/<type>.schema.json``
(JSON Schema, written by ``python -m schemas``) is generated from them for MCAP and for people.

Every message carries ``type`` (the tag), ``schema_version`` and ``run``. Units: SI, stated
per field. Times in seconds, forces in newtons, positions in metres.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

SCHEMA_VERSION = 2


class Message(msgspec.Struct, tag_field="type", forbid_unknown_fields=True, kw_only=True):
    schema_version: Literal[2] = 2  # SCHEMA_VERSION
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


class Peer(msgspec.Struct, forbid_unknown_fields=True):
    """One participant of the run as the master accepted it, with its outputs at t = 0."""

    name: str
    instance: str
    inputs: list[Port]
    outputs: list[Port]
    y0: list[float]  # outputs at t = 0


class Start(Message, tag="start"):
    """After every ``ready``: who is in the run (each participant checks its peers' messages
    against these instances) and how far it may step before the next grant."""

    name: str  # the recipient
    instance: str
    participants: list[Peer]  # every participant, in the master's order
    grant: int  # macro steps 0 .. grant - 1 may be taken
    batch: int  # at most this many records per ``results`` message
    step_timeout_s: float  # how long to wait for a peer's output before blaming it


class Grant(Message, tag="grant"):
    """The master lets every participant step up to (not including) macro step ``upto``."""

    upto: int


class Output(Message, tag="output"):
    """The data plane: a participant's outputs at t + h of one attempt at a macro step, to its
    peers directly (the master is not on this path)."""

    name: str
    instance: str
    step: int  # macro step index n, the outputs are at (n + 1) h
    iteration: int  # 0 for the first attempt
    outputs: list[float]


RECORD_LAYOUT = (
    "packed little-endian records, one per attempt at a macro step (cosim.records.record_dtype): "
    "seq int64, step int64, iteration int32, flags int32 (1 save, 2 restore), micro_index int64, n_micro int32, "
    "input_rows int32, t float64 (end of the step, s), work float64 (J), compute_s float64, "
    "inputs float64[3][n_inputs] (row i multiplies s**i, s = (t' - t) / h; rows past input_rows are 0), "
    "outputs float64[n_outputs], observe float64[n_observe] (the announced columns)")


class Results(Message, tag="results"):
    """A block of one participant's step records, to the master (verification, time series) and
    into the recording: every attempt, iterations included, with the inputs it used."""

    name: str
    instance: str
    n_inputs: int  # input components recorded per coefficient row (0: no inputs recorded, e.g. mono)
    n_outputs: int
    n_observe: int
    count: int
    data: Annotated[bytes, msgspec.Meta(description=RECORD_LAYOUT)]


class Stop(Message, tag="stop"):
    """The master ends the run."""

    status: Literal["ok", "error"]
    reason: str


class Stats(msgspec.Struct, forbid_unknown_fields=True):
    steps: int
    commands: int
    restores: int
    rejected: int
    compute_s: float  # in the model's step
    cpu_s: float = 0.0  # the whole process, every thread (Zenoh's included)
    stepping_cpu_s: float = 0.0  # of which from the start message to the stop (no imports, no handshake)
    refused: int = 0  # messages and tokens the run's key did not open (strangers', replays)
    resent: int = 0  # blocks of records sent again because the master asked (a block lost on the way)
    # the model's Participant.counters() over the accepted steps, e.g. chip_search_misses
    counters: dict[str, int] = {}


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
    blame: str | None = None  # the peer this participant waited for in vain, if that is the error


RECORDER = "recorder"  # the name bus recorders take on the bus (their tokens and acks); no participant's


class Ack(Message, tag="ack"):
    """A bus recorder (``cosim record``) took a participant's bye, and with it everything that
    participant sent before it on the same route: the participant may close its session (Zenoh
    drops what a closing session still has queued for a link that lags)."""

    name: str  # the recorder's, RECORDER
    instance: str  # the recorder's
    of: str  # the participant whose bye it took
    of_instance: str


class Resend(Message, tag="resend"):
    """The master asks a participant for its blocks of records again: the ones holding records
    with sequence numbers after ``after`` and, if ``before`` is above 0, before ``before`` (the
    first it holds past the gap). A block lost on the way would otherwise end the run."""

    name: str  # the participant asked
    instance: str
    after: int
    before: int = 0


TYPES: dict[str, type[Message]] = {
    "announce": Announce, "init": Init, "ready": Ready, "start": Start, "grant": Grant, "output": Output,
    "results": Results, "stop": Stop, "bye": Bye, "error": Error, "ack": Ack,
    "resend": Resend,
}
