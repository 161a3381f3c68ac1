"""Encoding of bus messages: JSON, decoded into the classes of ``schemas.messages`` with full
validation (msgspec). ``decode`` never trusts the wire: a payload that is not a well-formed
message of the expected type, schema version and run raises :class:`DecodeError` with the
reason, so a node can log it and carry on.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgspec

from cosim import participant
from schemas.messages import TYPES, Message, Port

M = TypeVar("M", bound=Message)


class DecodeError(ValueError):
    pass


_ENCODER = msgspec.json.Encoder()
_DECODERS = {name: msgspec.json.Decoder(cls) for name, cls in TYPES.items()}


def ports(ports: Any) -> list[Port]:
    """A participant's ports (``cosim.participant.Port``) as the wire announces them."""
    return [Port(p.name, p.unit, p.size) for p in ports]


def participant_ports(ports: Any) -> tuple[participant.Port, ...]:
    """The wire's ports (an announcement's, a start's) as a participant's, the other way round."""
    return tuple(participant.Port(p.name, p.unit, p.size) for p in ports)


def encode(message: Message) -> bytes:
    return _ENCODER.encode(message)


def decode(kind: str, payload: bytes, run: str | None = None) -> Any:
    """Parse and check one message of type ``kind``; with ``run``, also that it belongs to it."""
    try:
        msg = _DECODERS[kind].decode(payload)
    except msgspec.ValidationError as exc:
        raise DecodeError(f"{kind}: {exc}") from None
    except msgspec.DecodeError as exc:
        raise DecodeError(f"{kind}: malformed payload of {len(payload)} bytes ({exc})") from None
    if run is not None and msg.run != run:
        raise DecodeError(f"{kind}: message for run {msg.run!r}, this is run {run!r}")
    return msg


__all__ = ["encode", "decode", "DecodeError"]
