"""Run keys: only the processes of a run can speak in it.

Every run has a secret of 32 random bytes. Each message a process puts carries, in its Zenoh
attachment, a seal: the sender's random id, a sequence number (per key), the send time and a MAC
over all of these, the key expression and the payload: keyed BLAKE2b with a 128-bit tag (RFC 7693;
a MAC by construction, and 1 us a message here against 5.5 us for HMAC-SHA256 in Python). A receiver opens
the seal before anything else sees the message (the algorithm, the recorder's tap, a queue), and
refuses a message without one, with a bad MAC, older or newer than ``WINDOW_S``, or whose sequence
number is not above the last one seen from that sender on that key (a replay). The data plane's
outputs and the master's grants carry a shorter seal, the MAC alone, as the payload's last 17
bytes (version 2, below). Liveliness tokens carry no payload, so their key carries the MAC instead
(``.../alive/<instance>/<tag>``).

The same secret also derives the Zenoh user/password of the run's sessions (``zenoh_credentials``):
a process without the key cannot open a link to one of the run's processes at all, so it can
neither read the run's traffic nor flood its receive queues. docs/protocol.md says why both.

Where the key comes from (:func:`load`): ``COSIM_KEY_FD`` (a pipe `cosim launch` hands its
children: never on a command line, never in a file), else ``COSIM_KEY_FILE`` (made by `cosim key
FILE`, mode 0600; a compose secret), else the run refuses to start unless ``COSIM_INSECURE=1``.
"""

from __future__ import annotations

import hashlib
import hmac
import itertools
import os
import secrets
import stat
import struct
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

KEY_BYTES = 32
MAC_BYTES = 16
WINDOW_S = 120.0  # a sealed message older or newer than this (clock of the sender) is refused
MAX_SENDERS = 4096  # replay table entries (only senders with valid MACs get one)
_HEADER = struct.Struct("<B8sQq")  # version, sender id, sequence number, send time (ns since the epoch)
_VERSION = 1
SEAL_BYTES = _HEADER.size + MAC_BYTES
# The data plane's outputs carry their own order and origin (run, sender, instance, step and
# iteration in the payload, checked by cosim.dataplane.Outputs, which refuses any that is not
# after the last one it took from that sender), so their seal is the MAC alone: version 2, its own
# MAC domain (a version-1 seal can never pass for one). It saves the header and the sequence
# bookkeeping on every hop of the critical path (bench/bench_seal.py). It travels as the payload's
# last BARE_SEAL_BYTES, not in Zenoh's attachment (a bare-Zenoh ping-pong: +3.7 us a hop with a
# 17-byte attachment; whole runs resolve no difference, docs/protocol.md "Trust"). The master's grants take it
# too: a grant only ever raises what a participant may step to (it takes the highest it saw), so
# a copy of one, in any order, changes nothing; without a sequence a grant sent again after one
# was lost is taken at once (a version-1 sequence would hold it back until the lost one came).
_BARE = 2
BARE_SEAL_BYTES = 1 + MAC_BYTES
_BARE_PREFIX = bytes([_BARE])
# the keys whose payloads carry their own order: the data plane's outputs, the master's grants
ORDERED_SUFFIXES = ("/output", "/master/grant")


class RunKeyError(ValueError):
    """No usable run key: one line, exit code 2."""


def new_key() -> bytes:
    return secrets.token_bytes(KEY_BYTES)


def parse(text: bytes, where: str) -> bytes:
    """A key as written by :func:`write` (hex), from the file or pipe ``where``."""
    try:
        key = bytes.fromhex(text.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) < KEY_BYTES:
        raise RunKeyError(f"{where}: expected a run key of {KEY_BYTES} bytes in hex ({2 * KEY_BYTES} characters), "
                        f"as `cosim key FILE` writes it")
    return key


def write(path: Path, key: bytes) -> None:
    """A key file readable by its owner only, created that way (no window where it is not)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")


def load(environ: dict[str, str] | None = None) -> bytes | None:
    """This process's run key, or None when the user chose ``COSIM_INSECURE=1`` and gave none."""
    env = os.environ if environ is None else environ
    fd_text = env.get("COSIM_KEY_FD", "").strip()
    if fd_text:
        if not fd_text.isdigit():
            raise RunKeyError(f"COSIM_KEY_FD = {fd_text!r}: expected the number of an open pipe")
        try:
            with os.fdopen(int(fd_text), "rb") as pipe:
                data = pipe.read(4096)
        except OSError as exc:
            raise RunKeyError(f"COSIM_KEY_FD = {fd_text}: cannot read the run key ({exc.strerror})") from None
        # the pipe is read once: our own children get no key from it
        if environ is None:
            os.environ.pop("COSIM_KEY_FD", None)
        return parse(data, f"COSIM_KEY_FD = {fd_text}")
    path = env.get("COSIM_KEY_FILE", "").strip()
    if path:
        try:
            data = Path(path).read_bytes()[:4096]
            mode = os.stat(path).st_mode
        except OSError as exc:
            raise RunKeyError(f"COSIM_KEY_FILE = {path!r}: cannot read it ({exc.strerror})") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO) and not Path("/.dockerenv").exists():
            print(f"warning: COSIM_KEY_FILE = {path!r} can be read by other users (mode {stat.S_IMODE(mode):o}); "
                  f"chmod 600 it", file=sys.stderr)
        return parse(data, f"COSIM_KEY_FILE = {path!r}")
    insecure = env.get("COSIM_INSECURE", "").strip().lower()
    if insecure not in ("", "0", "1", "false", "true", "no", "yes"):
        raise RunKeyError(f"COSIM_INSECURE = {insecure!r}: expected 1 or 0 (true/false, yes/no)")
    if insecure in ("1", "true", "yes"):
        return None
    raise RunKeyError("no run key: set COSIM_KEY_FILE to a file made by `cosim key FILE` (the same file for every "
                    "process of the run), or COSIM_INSECURE=1 to let anyone on the network take part")


def _mac(key: bytes, purpose: bytes, data: bytes = b"", algorithm: Any = hashlib.blake2b) -> Any:
    """Keyed BLAKE2b (RFC 7693) with a 128-bit tag, one domain per purpose (``person``): a tag for
    one use is no tag for another. BLAKE2b rather than BLAKE2s (32-bit words) for the data plane's
    outputs too: 0.80 against 0.96-1.16 us for a copy, update and digest of an output's 242 bytes
    (timeit, 2026-12-17)."""
    return algorithm(data, key=key, digest_size=MAC_BYTES, person=purpose)


def zenoh_credentials(key: bytes) -> tuple[str, str]:
    """The Zenoh user and password every session of the run uses (derived: the key never leaves)."""
    return "cosim", _mac(key, b"cosim-usrpwd").hexdigest()


def token_tag(key: bytes | None, logical: str) -> str:
    """The MAC that makes a liveliness token ``logical`` (``cosim/<run>/<name>/alive/<instance>``) count."""
    if key is None:
        return "open"
    return str(_mac(key, b"cosim-alive", logical.encode()).hexdigest())


class _Keyed:
    """Per key expression: the MAC's state after the key expression (copied for each message)."""

    def __init__(self, key: bytes, limit: int, purpose: bytes = b"cosim-seal", algorithm: Any = hashlib.blake2b) -> None:
        self._key = key
        self._limit = limit
        self._purpose = purpose
        self._algorithm = algorithm
        self._bases: dict[str, Any] = {}

    def base(self, key_expr: str) -> Any:
        base = self._bases.get(key_expr)
        if base is None:
            base = _mac(self._key, self._purpose, key_expr.encode() + b"\0", self._algorithm)
            if len(self._bases) < self._limit:
                self._bases[key_expr] = base
        return base

    def mac(self, key_expr: str, header: bytes, payload: bytes) -> bytes:
        h = self.base(key_expr).copy()
        h.update(header)
        h.update(payload)
        return h.digest()  # type: ignore[no-any-return]


class Sealer:
    """Seals what one process (one Zenoh session) puts: one sequence per key, from 1."""

    def __init__(self, key: bytes) -> None:
        self._macs = _Keyed(key, MAX_SENDERS)
        self._bare = _Keyed(key, MAX_SENDERS, b"cosim-v2")
        self.sender_id = secrets.token_bytes(8)
        self._seqs: dict[str, itertools.count[int]] = {}

    def seal(self, key_expr: str, payload: bytes) -> bytes:
        seqs = self._seqs.get(key_expr) or self._seqs.setdefault(key_expr, itertools.count(1))
        header = _HEADER.pack(_VERSION, self.sender_id, next(seqs), time.time_ns())  # next(): atomic under the GIL
        return header + self._macs.mac(key_expr, header, payload)

    def bare_sealer(self, key_expr: str) -> Callable[[bytes], bytes]:
        """The MAC-only seal (version 2) for one key whose payloads carry their own order and
        origin (the data plane's outputs): ``seal(payload)`` is the message to put, the payload
        with its seal at the end. Whoever takes them must refuse one not after the last."""
        copy, prefix = self._bare.base(key_expr).copy, _BARE_PREFIX

        def seal(payload: bytes) -> bytes:
            h = copy()
            h.update(payload)
            return payload + prefix + h.digest()  # type: ignore[no-any-return]
        return seal


class _Slot:
    __slots__ = ("next", "held")

    def __init__(self) -> None:
        self.next = 1
        self.held: dict[int, bytes] = {}


class Opener:
    """Opens the seals of what one process receives, and hands each sender's messages on one key
    over once each and in the order they were sent. A stranger who can read the traffic can
    replay a sealed message, and a replay can overtake the original (it comes on another link):
    a copy seen before is refused, and one that arrives ahead of its predecessors waits for them
    (``HOLD`` at most: past that, the gap is taken as a start missed by a late subscriber)."""

    HOLD = 32

    def __init__(self, key: bytes, own: Sealer) -> None:
        self._macs = _Keyed(key, 256)  # the keys this process hears on are few; strangers' are not cached
        self._bare = _Keyed(key, 256, b"cosim-v2")
        self._verify = self.bare_opener()
        self._own = own.sender_id  # this process never receives its own messages but from a replay
        self._slots: dict[tuple[bytes, str], _Slot] = {}
        self._lock = threading.Lock()  # Zenoh delivers each link's messages on a thread of its own

    def open(self, key_expr: str, payload: bytes, seal: bytes | None) -> tuple[str | None, list[bytes]]:
        """(None, the payloads now due, in order) if the message is the run's own, else (why it is
        refused, []). ``seal``: the attachment (version 1); None for a version-2 message, whose
        seal is the tail of ``payload`` (only the outputs' and grants' keys take one)."""
        if seal is None:
            if not key_expr.endswith(ORDERED_SUFFIXES):
                return "no seal (sent without the run key)", []
            opened = self._verify(key_expr, payload)  # their order is the taker's to check (cosim record)
            if opened is not None:
                return None, [opened]
            return unsealed_why(payload), []
        if len(seal) != SEAL_BYTES:
            return "malformed seal", []
        header, mac = seal[:_HEADER.size], seal[_HEADER.size:]
        if not hmac.compare_digest(mac, self._macs.mac(key_expr, header, payload)):
            return "bad MAC (not sealed with the run key, or altered)", []
        version, sender, seq, sent_ns = _HEADER.unpack(header)
        if version != _VERSION:
            return "another seal version", []
        age_s = (time.time_ns() - sent_ns) / 1e9
        if abs(age_s) > WINDOW_S:
            return f"sent more than {WINDOW_S:g} s from now by its clock (a replay, or clocks apart)", []
        if sender == self._own:
            return "this process's own message, sent back (a replay)", []
        with self._lock:
            slot = self._slots.get((sender, key_expr))
            if slot is None:
                if len(self._slots) >= MAX_SENDERS:
                    return "too many senders", []
                slot = self._slots[(sender, key_expr)] = _Slot()
            if seq == slot.next and not slot.held:  # the usual case: the next one, nothing held back
                slot.next = seq + 1
                return None, [payload]
            if seq < slot.next or seq in slot.held:
                return "seen before (a replay)", []
            slot.held[seq] = payload
            if seq != slot.next and len(slot.held) <= self.HOLD:
                return None, []
            if seq != slot.next:
                slot.next = min(slot.held)
            due = []
            while slot.next in slot.held:
                due.append(slot.held.pop(slot.next))
                slot.next += 1
            return None, due

    def bare_opener(self) -> Callable[[str, bytes], bytes | None]:
        """``verify(key_expr, message)``: the payload of a version-2 message (the seal at its end
        taken off) if the seal is the run's over (key expression, payload), else None. For the keys
        whose payloads carry their own origin and order, which the taker checks
        (cosim.dataplane.Outputs). Those keys take no other seal on the data plane's receiver
        (cosim.transport), and no key but theirs (``ORDERED_SUFFIXES``) takes this one anywhere
        (:meth:`open`)."""
        base, prefix, equal, cut = self._bare.base, _BARE_PREFIX, hmac.compare_digest, -BARE_SEAL_BYTES

        def verify(key_expr: str, message: bytes) -> bytes | None:
            payload = message[:cut]
            h = base(key_expr).copy()
            h.update(payload)
            return payload if equal(message[cut:], prefix + h.digest()) else None
        return verify


def unsealed_why(message: bytes) -> str:
    """Why a version-2 message that does not open is refused: no seal at all, or a wrong one."""
    if len(message) < BARE_SEAL_BYTES or message[-BARE_SEAL_BYTES] != _BARE:
        return "no seal (sent without the run key)"
    return "bad MAC (not sealed with the run key, or altered)"


def fingerprint(key: bytes) -> str:
    """A short public name of a key (logs, summaries): says which key, reveals nothing of it."""
    return str(_mac(key, b"cosim-key-id").hexdigest()[:12])
