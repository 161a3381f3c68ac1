"""What a process of a run loads before its first step, each in a fresh interpreter: the pieces
whose absence makes a launch start in half the time (docs/protocol.md, "Starting and ending a
run"; the time itself is measured by ``bench/startup.py``, not here)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def fresh(code: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_a_kernels_first_call_does_not_import_scipy_linalg_and_blas_still_works_after() -> None:
    """numba probes for a BLAS by importing scipy.linalg (0.3 s of CPU) at its first compile or
    cache load; cosim.jit answers the probe, and an njit function with np.dot still compiles."""
    got = fresh("""
        import json, sys
        import numpy as np
        from cosim import algorithms
        algorithms.warm_up()
        before = "scipy.linalg" in sys.modules
        import numba
        dot = numba.njit(lambda a, b: np.dot(a, b))
        value = float(dot(np.arange(3.0), np.arange(3.0)))
        print(json.dumps({"linalg_after_warm_up": before, "dot": value}))
    """)
    assert got == {"linalg_after_warm_up": False, "dot": 5.0}


def test_launch_starts_its_processes_without_numba() -> None:
    """What ``cosim launch`` imports before it spawns the master and the participants."""
    got = fresh("""
        import json, sys
        from cosim.tools import cli
        from cosim import auth, interrupts
        from cosim.transport import check_run_id, free_port
        from master_node.roles import node_module, unknown_participants
        from cosim.scenario import load
        sc = load("scenarios/paper.toml", [])
        print(json.dumps({"numba": "numba" in sys.modules, "problem": unknown_participants(sc),
                          "modules": [node_module(r) for r in sc.participants]}))
    """)
    assert got == {"numba": False, "problem": None, "modules": ["robot_node", "workpiece_node"]}


def test_the_roles_are_the_masters() -> None:
    from master_node import harness, roles

    assert harness.PARTICIPANTS is roles.PARTICIPANTS
    assert all(harness.participant_class(r).__module__.startswith(roles.node_module(r)) for r in roles.PARTICIPANTS)
