"""What a process of a run loads before its first step, each in a fresh interpreter: the pieces
whose absence makes a launch start in half the time (docs/protocol.md, "Starting and ending a
run"; the time itself is measured by ``bench/startup.py``, not here)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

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
    """What ``cosim launch`` imports for its own checks: a bad scenario is refused before numba
    loads, and with ``COSIM_LAUNCH_FORK=0`` its exec'd children start from a light launch. (By
    default it then loads the children's code once and forks them: the next tests.)"""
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


PROBE = '''
import atexit, json, os, sys
from pathlib import Path
from cosim import auth
key = auth.load()
atexit.register(lambda: print("child's exit handler", flush=True))
print(json.dumps({"name": __name__, "argv": sys.argv[1:], "probe": os.environ.get("PROBE"),
                  "home": os.environ.get("HOME"), "key": key.hex(), "fd_env": "COSIM_KEY_FD" in os.environ,
                  "cmdline": Path("/proc/self/cmdline").read_bytes().replace(bytes(1), b" ").decode().split(),
                  "comm": Path("/proc/self/comm").read_text().strip()}))
print("to stderr", file=sys.stderr)
sys.exit(7)
'''


def test_a_forked_child_runs_its_module_as_python_m_would() -> None:
    """``cosim.tools.forked.spawn``, the way launch starts its children: the module run as
    ``__main__`` with its arguments, in the environment given, the key on a pipe that the child's
    ``auth.load`` reads and closes, stdout and stderr to the log, ``ps``'s command line that of
    the exec'd child it stands for, the exit status passed on, the child's exit handlers run and
    the parent's not."""
    got = fresh(f"""
        import atexit, json, os, sys, tempfile
        from pathlib import Path
        from cosim.tools import forked
        d = Path(tempfile.mkdtemp())
        (d / "probe_mod").mkdir()
        (d / "probe_mod" / "__init__.py").write_text("")
        (d / "probe_mod" / "__main__.py").write_text({PROBE!r})
        sys.path.insert(0, str(d))
        log = d / "child.log"
        atexit.register(lambda: log.open("a").write("parent's exit handler"))
        forked.preload(["robot", "workpiece"])
        argv = [sys.executable, "-m", "probe_mod", "--run", "r1"]
        child = forked.spawn(argv, "probe_mod", {{"PROBE": "yes", "PATH": os.environ["PATH"]}}, "ab" * 32,
                             lambda: None, log)
        code = child.wait(timeout=60)
        lines = log.read_text().splitlines()
        print(json.dumps({{"code": code, "poll": child.poll(), "child": json.loads(lines[0]), "rest": lines[1:]}}))
        sys.stdout.flush()
        os._exit(0)
    """)
    assert got["code"] == 7 and got["poll"] == 7
    child = got["child"]
    assert child["name"] == "__main__" and child["argv"] == ["--run", "r1"] and child["probe"] == "yes"
    assert child["home"] is None  # the environment given, not the parent's
    assert child["key"] == "ab" * 32 and not child["fd_env"]
    assert child["cmdline"][-4:] == ["-m", "probe_mod", "--run", "r1"]
    assert child["comm"] == Path(sys.executable).name[:15]
    assert got["rest"] == ["to stderr", "child's exit handler"]


def test_forking_is_refused_in_one_line_for_a_bad_switch() -> None:
    from cosim.tools import forked
    from cosim.transport import ConfigError
    from cosim.usage import check_environment

    assert forked.wanted({}) and not forked.wanted({"COSIM_LAUNCH_FORK": "0"})
    with pytest.raises(ConfigError) as exc:
        check_environment({"COSIM_LAUNCH_FORK": "maybe"})
    assert str(exc.value) == "COSIM_LAUNCH_FORK = 'maybe': expected 1 or 0 (true/false, yes/no)"


def test_a_child_that_cannot_be_started_stops_the_run_in_one_line(tmp_path: Path) -> None:
    """The workpiece's fork refused (as with no memory left): one line naming it, the master and
    the robot already started are stopped (the SIGTERM launch sends the robot the moment it is
    forked is not lost in its start: "did not stop, killing it" is launch's last resort), the exit
    status is 1, no traceback."""
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(f"""
        import errno, os, sys
        real, calls = os.fork, []
        def fork():
            calls.append(1)
            if len(calls) == 3:  # master, robot, then the workpiece
                raise OSError(errno.ENOMEM, os.strerror(errno.ENOMEM))
            return real()
        os.fork = fork
        from cosim.tools.cli import main
        sys.exit(main(["launch", "scenarios/short.toml", "--out", {str(tmp_path / "out")!r}, "--quiet",
                       "--set", "scenario.duration_s=0.05"]))
    """)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert "launch: cannot start the workpiece process (Cannot allocate memory); stopping the run" in proc.stderr
    assert "did not stop" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr


def test_launch_with_its_stdout_closed_runs(tmp_path: Path) -> None:
    """`cosim launch ... >&-`: a forked participant's log then comes as descriptor 1, and its key
    pipe after it (the other way round, the log's dup2 would take the pipe's place)."""
    import shlex

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "cosim.cli", "launch", "scenarios/short.toml", "--out", str(out), "--quiet",
           "--set", "scenario.duration_s=0.05"]
    proc = subprocess.run(["sh", "-c", f"exec {shlex.join(cmd)} >&-"], cwd=ROOT, stderr=subprocess.PIPE, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    assert "ready in run" in (out / "logs" / "robot.log").read_text()
