"""Connections between N participants (cosim.coupling) and the algorithms over them.

Checked against what the schemes must give by construction, on participants whose exact answer
is known: a clock (its output is the time), a gain and an offset. Gauss-Seidel through an acyclic
chain in its order is exact; Jacobi delays every hop by one macro step; the iterative scheme on
a cycle converges to the fixed point of the loop's algebraic equation.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from cosim import algorithms, scenario, timeseries
from cosim.coupling import Connection, Wiring, WiringError
from cosim.participant import Participant, Port
from master_node import harness

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
H = 1e-4  # macro step [s]: 10 micro steps of short.toml's 1e-5 s


class Linear(Participant):
    """y = gain * u(t + h) + offset, or the time t + h itself without inputs (a clock)."""

    def __init__(self, name: str, gain: float = 1.0, offset: float = 0.0, clock: bool = False) -> None:
        self.name = name
        self.inputs = () if clock else (Port("u", "1", 1),)
        self.outputs = (Port("y", "1", 1),)
        self.columns = (f"{name}_y",)
        self.micro_step = 1e-5
        self.gain, self.offset, self.clock = gain, offset, clock
        self.step_index = 0
        self.y = np.zeros(1)
        self.saved = (0, self.y)
        self.calls = 0

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        self.y = np.zeros(1) if self.clock or u0 is None else self.gain * u0 + self.offset
        return self.y.copy()

    def save(self) -> None:
        self.saved = (self.step_index, self.y.copy())

    def restore(self) -> None:
        self.step_index, self.y = self.saved[0], self.saved[1].copy()

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        self.calls += 1
        self.step_index = step + n_micro
        self.y = np.array([self.step_index * self.micro_step]) if self.clock else \
            self.gain * coeffs.sum(axis=0) + self.offset  # the input polynomial at s = 1

    def end_step(self) -> np.ndarray:
        return self.y.copy()

    def observe(self, out: np.ndarray) -> None:
        out[0] = self.y[0]


def _scenario(names: list[str], connections: list[dict], **cosim: object) -> scenario.Scenario:
    data = copy.deepcopy(scenario.load(SHORT).data)
    data["scenario"]["duration_s"] = 50 * H
    data["cosim"].update(macro_step_s=H, participants=names, **cosim)
    data["connections"] = connections
    return scenario.Scenario(scenario.validate(data))


CHAIN = [{"from": "a.y", "to": "b.u"}, {"from": "b.y", "to": "c.u"}]


def _chain() -> list[Participant]:
    return [Linear("a", clock=True), Linear("b", gain=2.0), Linear("c", offset=1.0)]


def test_gauss_seidel_through_an_acyclic_chain_is_exact(tmp_path: Path) -> None:
    sc = _scenario(["a", "b", "c"], CHAIN, scheme="gauss-seidel", extrapolation=0)
    harness.run(sc, tmp_path, participants=_chain())
    ts = np.load(tmp_path / timeseries.FILENAME)
    assert {"a_y", "b_y", "c_y"} <= set(ts.dtype.names or ())  # the participants' own columns, after the paper's
    t = ts["t_s"][1:]
    np.testing.assert_array_equal(ts["a_y"][1:], t)
    np.testing.assert_allclose(ts["c_y"][1:], 2.0 * t + 1.0, rtol=0, atol=1e-15)


def test_jacobi_delays_each_hop_by_one_macro_step(tmp_path: Path) -> None:
    sc = _scenario(["a", "b", "c"], CHAIN, scheme="jacobi", extrapolation=0)
    harness.run(sc, tmp_path, participants=_chain())
    ts = np.load(tmp_path / timeseries.FILENAME)
    t = ts["t_s"]
    # b at t_n+1 saw a held at t_n; c saw b held at t_n, which saw a at t_n-1
    np.testing.assert_allclose(ts["b_y"][2:], 2.0 * t[1:-1], rtol=0, atol=1e-15)
    np.testing.assert_allclose(ts["c_y"][3:], 2.0 * t[1:-2] + 1.0, rtol=0, atol=1e-15)


@pytest.mark.parametrize("scheme", ["iterative", "parallel-iterative"])
@pytest.mark.parametrize("acc", ["none", "aitken", "iqn-ils"])
def test_iterative_schemes_find_the_fixed_point_of_a_cycle(scheme: str, acc: str, tmp_path: Path) -> None:
    # a -> b -> c -> a with y_a = 0.5 u_a + 1, y_b = u_b, y_c = u_c: the loop's fixed point is y = 2
    cycle = [{"from": "a.y", "to": "b.u", "abs_tol": 1e-9}, {"from": "b.y", "to": "c.u", "abs_tol": 1e-9},
             {"from": "c.y", "to": "a.u", "abs_tol": 1e-9}]
    sc = _scenario(["a", "b", "c"], cycle, scheme=scheme, acceleration=acc, rel_tol=1e-12, max_iterations=200,
                   strict=True)
    members = [Linear("a", gain=0.5, offset=1.0), Linear("b"), Linear("c")]
    result = harness.run(sc, tmp_path, participants=members)
    ts = np.load(tmp_path / timeseries.FILENAME)
    for name in "abc":
        assert abs(ts[f"{name}_y"][-1] - 2.0) < 1e-8, (name, ts[f"{name}_y"][-3:])
    its = np.load(tmp_path / "iterations.npy")
    assert {"residual_a_y", "residual_b_y", "residual_c_y", "work_a_J"} <= set(its.dtype.names or ())
    assert result.not_converged == 0 and result.mean_iterations > 1.0


def test_a_unit_without_a_tolerance_is_refused_for_iterative_schemes() -> None:
    sc = _scenario(["a", "b", "c"], CHAIN + [{"from": "c.y", "to": "a.u"}], scheme="iterative")
    members = [Linear("a"), Linear("b"), Linear("c")]
    with pytest.raises(algorithms.CouplingError, match=r"a.y \[1\]: no convergence tolerance for this unit; give its "
                                                       r"connection an abs_tol"):
        algorithms.make(members, algorithms.CouplingConfig.from_scenario(sc), Wiring.declared(members, sc.connections))


@pytest.mark.parametrize(("connections", "needle"), [
    ([Connection("a", "y", "b", "u")], r"^c.u: no connection feeds this input$"),
    ([Connection("a", "y", "b", "u"), Connection("a", "y", "b", "u"), Connection("b", "y", "c", "u")],
     r"^connection a.y -> b.u: b.u is fed by a.y -> b.u already$"),
    ([Connection("a", "z", "b", "u")], r"^connection a.z -> b.u: a has no output 'z' \(outputs: y\)$"),
    ([Connection("a", "y", "d", "u")], r"^connection a.y -> d.u: no participant 'd' \(participants: a, b, c\)$"),
    ([Connection("b", "y", "b", "u")], r"^connection b.y -> b.u: a participant's output to its own input$"),
])
def test_wiring_mistakes_are_one_line(connections: list[Connection], needle: str) -> None:
    with pytest.raises(WiringError, match=needle):
        Wiring(_chain(), connections)


def test_units_and_sizes_must_match() -> None:
    a, b = Linear("a", clock=True), Linear("b")
    b.inputs = (Port("u", "N", 1),)
    with pytest.raises(WiringError, match=r"^connection a.y -> b.u: a.y is 1 x 1, b.u expects 1 x N$"):
        Wiring([a, b], [Connection("a", "y", "b", "u")])


def test_the_paper_pair_is_wired_by_port_name_and_fed_whole() -> None:
    sc = scenario.load(SHORT)
    robot, wp = harness.load_participant("robot", sc), harness.load_participant("workpiece", sc)
    w = Wiring([robot, wp])
    assert [str(c) for c in w.connections] == ["workpiece.force -> robot.force", "robot.position -> workpiece.position",
                                               "robot.velocity -> workpiece.velocity"]
    assert w.whole == {"robot": "workpiece", "workpiece": "robot"}  # no copy, no reordering: the paper's arithmetic
    y = np.arange(6.0)[None, :]
    assert w.inputs("workpiece", lambda s: y) is y


@pytest.mark.parametrize(("sets", "needle"), [
    ({"participants": []}, "cosim.participants = []: expected at least one participant"),
    ({"participants": ["robot", "robot"]}, "expected at most 64 names, each once"),
    ({"participants": ["robot", "work piece"]}, "expected a list of names"),
    ({"order": ["workpiece"]}, "cosim.order = ['workpiece']: expected every one of cosim.participants (robot, "
                               "workpiece) once"),
    ({"first": "spindle", "order": ["robot", "workpiece"]}, "cosim.first = 'spindle': expected one of "
                                                            "cosim.participants"),
])
def test_scenario_participants_mistakes(sets: dict, needle: str) -> None:
    data = copy.deepcopy(scenario.load(SHORT).data)
    data["cosim"].update(sets)
    with pytest.raises(scenario.ScenarioError, match=needle.replace("[", r"\[").replace("]", r"\]")
                       .replace("(", r"\(").replace(")", r"\)")):
        scenario.validate(data)


@pytest.mark.parametrize(("connections", "needle"), [
    ([{"from": "robot.position"}], r"connections\[0\].to: missing key"),
    ([{"from": "robot", "to": "workpiece.position"}], r"connections\[0\].from = 'robot': expected a port as "
                                                      r"\"participant.port\""),
    ([{"from": "robot.position", "to": "table.position"}], r"connections\[0\].to = 'table.position': expected a "
                                                           r"port of one of cosim.participants"),
    ([{"from": "robot.position", "to": "workpiece.position", "tol": 1}], r"connections\[0\].tol = 1: expected a "
                                                                        r"known key of a connection"),
    ([{"from": "robot.position", "to": "workpiece.position", "abs_tol": -1}], r"connections\[0\].abs_tol = -1"),
    ({"from": "robot.position"}, r"connections = .*: expected an array of tables \[\[connections\]\]"),
])
def test_scenario_connection_mistakes(connections: object, needle: str) -> None:
    data = copy.deepcopy(scenario.load(SHORT).data)
    data["connections"] = connections
    with pytest.raises(scenario.ScenarioError, match=needle):
        scenario.validate(data)
