"""The distributed runtime with real processes and real Zenoh sessions on loopback.

Every process is started in its own session group and killed at teardown; every wait has a
timeout. Multicast scouting is off everywhere (``cosim.transport.config``).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from cosim import auth, codec, scenario
from cosim.transport import Bus, config, free_port
from master_node import harness
from schemas.messages import SCHEMA_VERSION, Announce, Port

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable


class Procs:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.procs: list[subprocess.Popen[bytes]] = []

    def start(self, name: str, *args: str) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed with the process)
        proc = subprocess.Popen([PY, *args], stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ, PYTHONUNBUFFERED="1"))
        proc.log_file = log  # type: ignore[attr-defined]
        self.procs.append(proc)
        return proc

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def cleanup(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            proc.log_file.close()  # type: ignore[attr-defined]


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    yield p
    p.cleanup()


def start_run(procs: Procs, run: str, out: Path, *sets: str, endpoint: str, router: bool = False,
              master_args: tuple[str, ...] = ()) -> dict[str, subprocess.Popen[bytes]]:
    where = ("--connect", endpoint) if router else ("--listen", endpoint)
    sargs = [x for kv in sets for x in ("--set", kv)]
    master = procs.start(f"master-{run}", "-m", "master_node", str(SHORT), "--out", str(out), "--run", run, *where,
                         "--quiet", *sargs, *master_args)
    # the participants wired to each other as `cosim launch` does, not through Zenoh's gossip
    own = () if router else ("--listen", f"tcp/127.0.0.1:{free_port()}")
    robot = procs.start(f"robot-{run}", "-m", "robot_node", "--run", run, "--connect", endpoint, *own)
    wp = procs.start(f"workpiece-{run}", "-m", "workpiece_node", "--run", run, "--connect", endpoint,
                     *(("--connect", own[1]) if own else ()))
    return {"master": master, "robot": robot, "workpiece": wp}


def in_process(tmp: Path, *sets: str) -> tuple[np.ndarray, np.ndarray]:
    out = tmp / "inproc"
    harness.run(scenario.load(SHORT, list(sets)), out)
    return np.load(out / "timeseries.npy"), np.load(out / "iterations.npy")


def assert_identical(out: Path, ref: tuple[np.ndarray, np.ndarray]) -> None:
    ts, its = np.load(out / "timeseries.npy"), np.load(out / "iterations.npy")
    assert ts.shape == ref[0].shape and its.shape == ref[1].shape
    for name in ts.dtype.names or ():
        assert np.array_equal(ts[name], ref[0][name]), name
    for name in its.dtype.names or ():
        assert np.array_equal(its[name], ref[1][name]), name


def wait_all(ps: dict[str, subprocess.Popen[bytes]], timeout: float) -> dict[str, int]:
    deadline = time.monotonic() + timeout
    return {k: p.wait(timeout=max(0.1, deadline - time.monotonic())) for k, p in ps.items()}


def wait_for(predicate, timeout: float, what: str) -> None:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


@pytest.mark.parametrize("scheme", ["jacobi", "gauss-seidel", "iterative", "parallel-iterative:iqn-ils",
                                    "iterative:aitken", "iterative@exec"])
def test_launch_is_bit_identical_to_in_process(scheme: str, tmp_path: Path) -> None:
    """Each participant process runs its own copy of the algorithm and the master a third, fed
    from the records: the same bits as one process running it once; whether launch forks its
    children from its preloaded interpreter (the default) or execs them (``@exec``:
    ``COSIM_LAUNCH_FORK=0``)."""
    scheme, _, mode = scheme.partition("@")
    env = dict(os.environ, COSIM_LAUNCH_FORK="0" if mode == "exec" else "1")
    scheme, _, acc = scheme.partition(":")
    sets = (f"cosim.scheme={scheme}", "cosim.macro_step_s=2e-4", f"cosim.acceleration={acc or 'none'}")
    out = tmp_path / "launch"
    cmd = [PY, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet"]
    for kv in sets:
        cmd += ["--set", kv]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert_identical(out, in_process(tmp_path, *sets))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["kind"] == "cosim-distributed"
    for name in ("robot", "workpiece"):
        bye = summary["participants"][name]["bye"]
        assert bye["steps"] == 2250 and bye["rejected"] == 0
    assert summary["rejected"] == 0
    # the workpiece's chip-search count travels in its bye (cosim.participant counters)
    assert summary["participants"]["workpiece"]["bye"]["counters"] == {"chip_search_misses": 0}
    assert summary["chip_search_misses"] == 0
    its = np.load(out / "iterations.npy")
    assert summary["participants"]["robot"]["bye"]["commands"] == int(its["iterations"].sum())


# Loaded as the sitecustomize of every process of a launch: the participant COSIM_DROP_NAME keeps
# the block of records that holds seq COSIM_DROP_SEQ, and its last block, but never puts them, as
# if the link had lost them.
DROPPER = """
import importlib.abc, importlib.util, os, sys

class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "cosim.dataplane":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            from cosim import codec, records
            send, seq = module.Stepper._send_block, int(os.environ["COSIM_DROP_SEQ"])

            def dropping(self, item):
                last_step = int(records.unpack(codec.decode("results", item[2]))["step"][-1])
                if self.buffer.name == os.environ["COSIM_DROP_NAME"] and (item[0] <= seq <= item[1]
                                                                         or last_step == self.total - 1):
                    results, self.results = self.results, lambda block: None
                    try:
                        return send(self, item)
                    finally:
                        self.results = results
                return send(self, item)
            module.Stepper._send_block = dropping
        spec.loader.exec_module = exec_module
        return spec

sys.meta_path.insert(0, _Finder())
"""


def test_blocks_of_records_lost_on_the_way_are_asked_for_again(tmp_path: Path) -> None:
    """Blocks of records the master never got (here dropped before the put: one in the middle of
    the run, and the last) do not end the run: the master asks for them again, when the next
    block comes first or when it has waited a second for the last one, and the run is the
    in-process one, bit for bit, its recording whole (a redrive takes the late block in its place)."""
    from cosim.tools import recording
    from cosim.tools.runlog import read_series

    sets = ("cosim.scheme=iterative", "cosim.macro_step_s=2e-4")
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(DROPPER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT), os.environ.get("PYTHONPATH", "")]),
               COSIM_DROP_NAME="robot", COSIM_DROP_SEQ="300")
    out = tmp_path / "launch"
    cmd = [PY, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet", *(x for kv in sets
                                                                                      for x in ("--set", kv))]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stderr.count("did not arrive before") == 1, proc.stderr[-2000:]  # the middle one: a gap
    assert_identical(out, in_process(tmp_path, *sets))
    summary = json.loads((out / "summary.json").read_text())
    robot, wp = summary["participants"]["robot"], summary["participants"]["workpiece"]
    assert robot["records_asked_again"] >= 2 and robot["bye"]["resent"] == 2 and robot["blocks_twice"] == 0, robot
    assert wp["records_asked_again"] == 0 and wp["bye"]["resent"] == 0
    asked = [line for line in (out / "logs" / "robot.log").read_text().splitlines() if "the master asked again" in line]
    assert any(" and before " in line for line in asked), asked  # the gap, up to the first block held
    assert any(" and before " not in line for line in asked), asked  # the last block: whatever came after
    series, _, _ = read_series(out / "run.mcap")  # the blocks sent again are in the recording
    assert series.tobytes() == np.load(out / "timeseries.npy").tobytes()
    redrove = recording.redrive(out / "run.mcap", "robot")
    assert redrove["identical"] == redrove["commands"] == int(np.load(out / "iterations.npy")["iterations"].sum())


def test_two_runs_share_a_router_without_interfering(procs: Procs, tmp_path: Path) -> None:
    """Router, and for each of two runs a master, robot and workpiece: seven processes, explicit
    endpoints, one Zenoh network."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    procs.start("router", "-m", "cosim.cli", "router", "--listen", endpoint)
    a = start_run(procs, "run-a", tmp_path / "a", "cosim.scheme=jacobi", "cosim.macro_step_s=2e-4",
                  endpoint=endpoint, router=True)
    b = start_run(procs, "run-b", tmp_path / "b", "cosim.scheme=gauss-seidel", "cosim.macro_step_s=2e-4",
                  "cosim.extrapolation=0", endpoint=endpoint, router=True)
    codes = {**{f"a-{k}": v for k, v in wait_all(a, 240).items()}, **{f"b-{k}": v for k, v in wait_all(b, 240).items()}}
    assert all(c == 0 for c in codes.values()), (codes, procs.log("master-run-a")[-1500:])
    assert_identical(tmp_path / "a", in_process(tmp_path / "ra", "cosim.scheme=jacobi", "cosim.macro_step_s=2e-4"))
    assert_identical(tmp_path / "b", in_process(tmp_path / "rb", "cosim.scheme=gauss-seidel",
                                                "cosim.macro_step_s=2e-4", "cosim.extrapolation=0"))


LONG = ("scenario.duration_s=0.45", "cosim.scheme=iterative", "cosim.macro_step_s=1e-5")


def _stepping(out: Path) -> bool:
    """The master has written a first chunk of rows: the run is past the handshake."""
    path = out / "timeseries.npy"
    return path.exists() and path.stat().st_size > 4096 * 8 * 24


@pytest.mark.alone
@pytest.mark.parametrize("fault", ["kill", "hang"])
def test_a_lost_participant_aborts_the_run_within_2_s(fault: str, procs: Procs, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    ps = start_run(procs, "fault", out, *LONG, endpoint=endpoint)
    wait_for(lambda: _stepping(out), 120, "the run to step")
    victim = ps["robot" if fault == "kill" else "workpiece"]
    os.kill(victim.pid, signal.SIGKILL if fault == "kill" else signal.SIGSTOP)
    t0 = time.monotonic()
    code = ps["master"].wait(timeout=20)
    elapsed = time.monotonic() - t0
    assert code == 1
    assert elapsed < 2.0, f"master took {elapsed:.2f} s to abort"
    log = procs.log("master-fault")
    name = "robot" if fault == "kill" else "workpiece"
    assert f"error: {name} " in log and "step" in log, log[-1000:]
    other = ps["workpiece" if fault == "kill" else "robot"]
    assert other.wait(timeout=10) == 1
    if fault == "hang":
        os.kill(victim.pid, signal.SIGKILL)
    # what was computed so far is on disk and readable
    ts = np.load(out / "timeseries.npy")
    assert len(ts) > 4096 and np.all(np.diff(ts["t_s"]) > 0)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "aborted" and name in summary["reason"]


@pytest.mark.alone
def test_a_second_participant_with_the_same_name_is_refused(procs: Procs, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    # Long enough for a twin to start mid-run: started once the robot has joined, it announced
    # only after a run of 15000 steps (9 s) had ended, with that run's processes on both cores
    sets = ("cosim.scheme=gauss-seidel", "cosim.macro_step_s=2e-5", "scenario.duration_s=0.4")
    ps = start_run(procs, "dup", out, *sets, endpoint=endpoint)
    wait_for(lambda: "robot joined" in procs.log("master-dup"), 120, "the robot to join")
    twin = procs.start("twin", "-m", "robot_node", "--run", "dup", "--connect", endpoint)
    assert twin.wait(timeout=30) == 3
    assert "already in run 'dup'" in procs.log("twin")
    assert wait_all(ps, 240) == {"master": 0, "robot": 0, "workpiece": 0}
    assert_identical(out, in_process(tmp_path, *sets))


def _instance(procs: Procs, master: str, name: str) -> str:
    for line in procs.log(master).splitlines():
        if f"{name} joined: instance " in line:
            return line.split("instance ", 1)[1].split(",", 1)[0]
    raise AssertionError(f"{name} never joined")


@pytest.mark.parametrize("problem", ["schema", "ports"])
def test_handshake_refuses_a_bad_announcement(problem: str, procs: Procs, tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    master = procs.start("master", "-m", "master_node", str(SHORT), "--out", str(out), "--run", "hs", "--listen",
                         endpoint, "--quiet", "--init-timeout", "30")
    bus = Bus("hs", config("peer", [], [endpoint]), auth.load())  # an insider with a bad announcement
    try:
        time.sleep(1.0)
        ann = Announce(run="hs", name="robot", role="robot", instance="fake", pid=1, host="test",
                       inputs=[Port("force", "N", 3)], outputs=[Port("position", "m", 3), Port("velocity", "m/s", 3)],
                       columns=[], capabilities=[])
        if problem == "schema":
            payload = codec.encode(ann).replace(f'"schema_version":{SCHEMA_VERSION}'.encode(),
                                                f'"schema_version":{SCHEMA_VERSION + 1}'.encode())
        else:
            procs.start("workpiece", "-m", "workpiece_node", "--run", "hs", "--connect", endpoint)
            bad = Announce(**{**{f: getattr(ann, f) for f in ann.__struct_fields__},
                              "outputs": [Port("position", "mm", 3), Port("velocity", "m/s", 3)]})
            payload = codec.encode(bad)
        # again until the master answers: a put made before the link is up reaches no one (on a slow
        # machine the link took longer than the second above), and the master acts on the first it gets
        deadline = time.monotonic() + 40
        while master.poll() is None and time.monotonic() < deadline:
            bus.put(bus.key("robot", "announce"), payload)
            time.sleep(0.2)
        assert master.wait(timeout=5) == 2
    finally:
        bus.close()
    err = procs.log("master").strip().splitlines()[-1]
    assert err.startswith("error: ")
    assert ("schema_version" in err) if problem == "schema" else ("ports do not fit" in err and "position[3] mm" in err)


def test_ctrl_c_on_launch_stops_all_three_processes(tmp_path: Path) -> None:
    psutil = pytest.importorskip("psutil")
    out = tmp_path / "out"
    cmd = [PY, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet", *(x for kv in LONG
                                                                                          for x in ("--set", kv))]
    launch = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_for(lambda: _stepping(out), 120, "the run to step")
        children = psutil.Process(launch.pid).children(recursive=True)
        # master, robot, workpiece, and the master's recorder (an observer process it feeds)
        assert len(children) == 4 and sum("record" in p.cmdline() for p in children) == 1
        os.kill(launch.pid, signal.SIGINT)
        assert launch.wait(timeout=20) != 0
        gone, alive = psutil.wait_procs(children, timeout=15)
        assert not alive, [p.cmdline() for p in alive]
        assert json.loads((out / "summary.json").read_text())["status"] == "interrupted"
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
        launch.wait(timeout=10)
        if launch.stdout:
            launch.stdout.close()
