"""Who feeds whom: the connections between participants' ports, checked, and the inputs they make.

A connection takes one output port of one participant to one input port of another (SSP's and
mosaik's ``connect(a.out, b.in)``): the same unit and size, every input port fed exactly once.
A scenario declares them (``[[connections]]``, cosim.scenario); with none declared, each input port
is fed by the one output port of another participant with the same name, unit and size (the
paper's two subsystems: the robot's position and velocity, the workpiece's force).

Everything an algorithm feeds a participant is assembled here from its sources' polynomials:
``coeffs[i, j]`` multiplies ``s**i`` for input component ``j`` (cosim.participant). An input fed
whole by one source, its ports in order, is that source's array itself, not a copy: the paper's
two-participant case does the same floating-point operations as before connections existed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from cosim.participant import Port


class WiringError(ValueError):
    """Connections that do not fit the participants' ports (one line, naming the connection)."""


class HasPorts(Protocol):
    name: str
    inputs: tuple[Port, ...]
    outputs: tuple[Port, ...]


@dataclass(frozen=True)
class Connection:
    source: str
    output: str
    target: str
    input: str
    abs_tol: float | None = None  # convergence tolerance on the source's port, in its unit

    def __str__(self) -> str:
        return f"{self.source}.{self.output} -> {self.target}.{self.input}"

    @staticmethod
    def from_table(item: dict) -> Connection:
        """From a validated ``[[connections]]`` entry (cosim.scenario)."""
        source, _, output = item["from"].partition(".")
        target, _, inp = item["to"].partition(".")
        return Connection(source, output, target, inp, item.get("abs_tol"))


def _slices(ports: tuple[Port, ...]) -> dict[str, slice]:
    out, at = {}, 0
    for p in ports:
        out[p.name] = slice(at, at + p.size)
        at += p.size
    return out


def by_name(participants: Sequence[HasPorts]) -> list[Connection]:
    """The implicit connections: each input port from the other participant's output port of the
    same name (exactly one must have it)."""
    found = []
    for dst in participants:
        for port in dst.inputs:
            src = [p for p in participants if p is not dst and any(o.name == port.name for o in p.outputs)]
            if len(src) != 1:
                has = " and ".join(p.name for p in src) if src else "no other participant"
                raise WiringError(f"{dst.name}.{port.name}: {has} has an output of that name; declare the "
                                  f"participants' [[connections]] (from = \"p.out\", to = \"{dst.name}.{port.name}\")")
            found.append(Connection(src[0].name, port.name, dst.name, port.name))
    return found


class Wiring:
    """The checked connections of a run, and per target participant where each input comes from."""

    def __init__(self, participants: Sequence[HasPorts], connections: Sequence[Connection] | None = None) -> None:
        names = [p.name for p in participants]
        if len(set(names)) != len(names):
            raise WiringError(f"participants {names}: expected every name once")
        by = {p.name: p for p in participants}
        self.connections = list(connections) if connections else by_name(participants)
        outs = {p.name: _slices(p.outputs) for p in participants}
        ins = {p.name: _slices(p.inputs) for p in participants}
        fed: dict[tuple[str, str], Connection] = {}
        for c in self.connections:
            for who, name, table in ((c.source, c.output, outs), (c.target, c.input, ins)):
                if who not in by:
                    raise WiringError(f"connection {c}: no participant {who!r} (participants: {', '.join(names)})")
                if name not in table[who]:
                    kind = "output" if table is outs else "input"
                    ports = by[who].outputs if table is outs else by[who].inputs
                    raise WiringError(f"connection {c}: {who} has no {kind} {name!r} ({kind}s: "
                                      f"{', '.join(q.name for q in ports) or 'none'})")
            if c.source == c.target:
                raise WiringError(f"connection {c}: a participant's output to its own input")
            a = next(p for p in by[c.source].outputs if p.name == c.output)
            b = next(p for p in by[c.target].inputs if p.name == c.input)
            if (a.unit, a.size) != (b.unit, b.size):
                raise WiringError(f"connection {c}: {c.source}.{c.output} is {a.size} x {a.unit or '1'}, "
                                  f"{c.target}.{c.input} expects {b.size} x {b.unit or '1'}")
            if (c.target, c.input) in fed:
                raise WiringError(f"connection {c}: {c.target}.{c.input} is fed by {fed[c.target, c.input]} already")
            fed[c.target, c.input] = c
        for p in participants:
            for port in p.inputs:
                if (p.name, port.name) not in fed:
                    raise WiringError(f"{p.name}.{port.name}: no connection feeds this input")
        # per target: (source, output slice, input slice), in the target's input order
        self.feeds: dict[str, list[tuple[str, slice, slice]]] = {}
        self.whole: dict[str, str | None] = {}  # target -> the source that feeds all of it in order, if one does
        self.sources: dict[str, tuple[str, ...]] = {}
        for p in participants:
            feeds = [(fed[p.name, port.name].source, outs[fed[p.name, port.name].source][fed[p.name, port.name].output],
                      ins[p.name][port.name]) for port in p.inputs]
            self.feeds[p.name] = feeds
            self.sources[p.name] = tuple(dict.fromkeys(s for s, _, _ in feeds))
            only = self.sources[p.name]
            whole = len(only) == 1 and [fed[p.name, q.name].output for q in p.inputs] == \
                [o.name for o in by[only[0]].outputs]
            self.whole[p.name] = only[0] if whole else None
        self.size = {p.name: sum(port.size for port in p.inputs) for p in participants}
        self.feeding = tuple(dict.fromkeys(c.source for c in self.connections))  # sources, first use first
        self.tolerance: dict[tuple[str, str], float] = {}  # (source, output) -> the smallest declared abs_tol
        for c in self.connections:
            if c.abs_tol is not None:
                key = (c.source, c.output)
                self.tolerance[key] = min(self.tolerance.get(key, c.abs_tol), c.abs_tol)

    @staticmethod
    def declared(participants: Sequence[HasPorts], tables: Sequence[dict]) -> Wiring:
        """From a scenario's ``[[connections]]`` (``Scenario.connections``; empty: by port name)."""
        return Wiring(participants, [Connection.from_table(t) for t in tables])

    def inputs(self, target: str, of: Callable[[str], np.ndarray]) -> np.ndarray:
        """The target's input polynomial from its sources' (``of(source)``: rows of s**i); rows are
        padded with zeros to the longest of them."""
        whole = self.whole[target]
        if whole is not None:
            return of(whole)
        parts = {s: of(s) for s in self.sources[target]}
        c = np.zeros((max((a.shape[0] for a in parts.values()), default=1), self.size[target]))
        for src, out, inp in self.feeds[target]:
            a = parts[src]
            c[:a.shape[0], inp] = a[:, out]
        return c

    def initial(self, target: str, known: dict[str, np.ndarray]) -> np.ndarray | None:
        """The target's inputs at t = 0 from the outputs ``known`` so far, or None if a source has none yet."""
        if not self.feeds[target] or any(s not in known for s in self.sources[target]):
            return None
        return self.inputs(target, lambda s: known[s][None, :])[0]


__all__ = ["Connection", "Wiring", "WiringError", "by_name"]
