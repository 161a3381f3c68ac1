"""Which class implements each role, by name only: what ``cosim launch`` needs to start a run's
processes without importing a model (numpy, numba: a third of a second at every launch)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cosim.scenario import Scenario

# An FMU the scenario's section names takes the native model's place (``[robot] fmu``, cosim.fmu).
PARTICIPANTS = {
    "robot": "robot_node.participant:RobotParticipant",
    "workpiece": "workpiece_node.participant:WorkpieceParticipant",
    "fixture": "fixture_node.participant:FixtureParticipant",
}


def node_module(role: str) -> str:
    """The package whose ``python -m`` runs the role's participant process."""
    return PARTICIPANTS[role].partition(":")[0].rsplit(".", 1)[0]


def unknown_participants(sc: Scenario) -> str | None:
    """A one-line refusal if the scenario names a participant no model implements."""
    bad = [n for n in sc.participants if n not in PARTICIPANTS]
    if bad:
        return f"cosim.participants: {', '.join(map(repr, bad))}: expected models of {', '.join(PARTICIPANTS)}"
    return None
