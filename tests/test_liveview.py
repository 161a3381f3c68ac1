"""cosim mono's MCAP (the same channels and results blocks as a co-simulation's), reading
recordings back (series, compare, the view's iterations), and the Rerun sinks: the view's values
read back from the viewer's own files, on loopback only."""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import psutil
import pytest
from driven_run import drive
from mcap.reader import make_reader

from cosim import codec, records
from cosim.tools.runlog import read_series
from cosim.transport import free_port

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable
ENV = dict(os.environ, RERUN_ANALYTICS="0")


def cosim(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=timeout, env=ENV)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


@pytest.fixture(scope="module")
def mono(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("mono") / "mono"
    cosim("mono", str(SHORT), "--out", str(out), "--quiet", "--run", "ref", "--set", "scenario.duration_s=0.2")
    return out


def listening_on(port: int) -> bool:
    import socket

    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def rrd_scalars(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """entity -> (sim_time in s, values) of every scalar entity, with Rerun's own reader."""
    from rerun.chunk import RrdReader

    parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if "sim_time" not in names or "Scalars:scalars" not in names:
            continue
        t = batch.column("sim_time").cast("int64").to_numpy() * 1e-9
        v = np.array([x[0] for x in batch.column("Scalars:scalars").to_pylist()])
        parts.setdefault(chunk.entity_path, []).append((t, v))
    out = {}
    for entity, items in parts.items():
        t = np.concatenate([a for a, _ in items])
        v = np.concatenate([b for _, b in items])
        order = np.argsort(t, kind="stable")
        out[entity] = (t[order], v[order])
    return out


def test_mono_records_the_channels_a_cosimulation_records(mono: Path) -> None:
    npy = np.load(mono / "timeseries.npy")
    steps = len(npy) - 1
    counts: Counter[str] = Counter()
    per_record: Counter[str] = Counter()
    validators: dict[int, jsonschema.Draft202012Validator] = {}
    with open(mono / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            validators[schema.id].validate(json.loads(message.data))
            counts[channel.topic] += 1
            if channel.topic.endswith("/results"):
                block = records.unpack(codec.decode("results", message.data, "ref"))
                assert block.dtype["inputs"].shape == (3, 0) and len(block) <= 4096
                assert np.array_equal(block["step"], np.arange(per_record[channel.topic], per_record[channel.topic]
                                                               + len(block)))
                assert (block["iteration"] == 0).all() and (block["n_micro"] == 1).all()
                per_record[channel.topic] += len(block)
    assert meta["cosim"]["kind"] == "monolithic" and meta["cosim"]["run"] == "ref"
    assert json.loads(meta["summary"]["summary"])["rows"] == steps + 1
    blocks = 2 * (steps // 8192) + -(-(steps % 8192) // 4096)  # the kernel's chunks of 8192 rows, in two
    assert counts == Counter({"cosim/ref/robot/announce": 1, "cosim/ref/workpiece/announce": 1,
                              "cosim/ref/robot/ready": 1, "cosim/ref/workpiece/ready": 1,
                              "cosim/ref/robot/results": blocks, "cosim/ref/workpiece/results": blocks,
                              "cosim/ref/master/stop": 1})
    assert per_record == Counter({"cosim/ref/robot/results": steps, "cosim/ref/workpiece/results": steps})
    # the recording holds the time series, bit for bit
    series, summary, scenario = read_series(mono / "run.mcap")
    assert series.dtype == npy.dtype and series.tobytes() == npy.tobytes()
    assert summary["energy_residual_J"] == 0.0 and scenario["scenario"]["duration_s"] == 0.2


def test_a_cosimulation_recording_gives_its_series_and_its_iterations(tmp_path: Path) -> None:
    """A co-simulation's records (driven by hand: tests/driven_run.py), iterations split across
    blocks: the time series from the accepted records, the view's iterations and residual per
    step from the successive records of each step."""
    run = drive(tmp_path / "run.mcap", batch=50)
    series, summary, _ = read_series(run.path)
    assert series.tobytes() == run.series.tobytes()
    assert summary["mean_iterations"] == run.iterations.mean() and summary["rows"] == len(run.series)
    assert (series["fcut_x_N"] != 0).any()  # the tool cuts in it
    rrd = tmp_path / "run.rrd"
    proc = cosim("replay", str(run.path), "--rerun", "save", str(rrd))
    assert f"{len(run.iterations)} macro steps" in proc.stdout
    plots = rrd_scalars(rrd)
    assert np.array_equal(plots["/coupling/iterations"][1], run.iterations)
    assert np.array_equal(plots["/coupling/residual"][1], run.residual) and run.residual.max() > 0
    for entity, col in (("/dofs/q1", "q1_m"), ("/dofs/q8", "q8_m"), ("/cutting_force/x", "fcut_x_N")):
        assert np.array_equal(plots[entity][1], run.series[col][1:]), entity
        assert np.allclose(plots[entity][0], run.series["t_s"][1:], rtol=0, atol=1e-9), entity


def test_compare_reads_recordings_and_directories_alike(tmp_path: Path, mono: Path) -> None:
    run = tmp_path / "run"
    rrd = tmp_path / "live.rrd"
    cosim("launch", str(SHORT), "--out", str(run), "--quiet", "--set", "scenario.duration_s=0.2",
          "--set", "cosim.macro_step_s=1e-4", "--set", "cosim.scheme=iterative", "--rerun", "save", str(rrd))
    npy = np.load(run / "timeseries.npy")
    series, summary, _ = read_series(run / "run.mcap")
    assert all(np.array_equal(series[n], npy[n]) for n in npy.dtype.names)
    # the live view (its own process, an observer on the bus) drew exactly what was recorded
    plots = rrd_scalars(rrd)
    for entity, col in (("/dofs/q1", "q1_m"), ("/fig4_workpiece_displacement/y_q8", "q8_m"),
                        ("/cutting_force/x", "fcut_x_N")):
        assert np.array_equal(plots[entity][1], series[col][1:]), entity
    iterations = np.load(run / "iterations.npy")["iterations"]
    assert np.array_equal(plots["/coupling/iterations"][1], iterations) and iterations.max() > 1
    cosim("compare", str(run), str(mono), "--json", str(tmp_path / "dirs.json"))
    cosim("compare", str(run / "run.mcap"), str(mono / "run.mcap"), "--json", str(tmp_path / "files.json"))
    cosim("compare", str(run / "run.mcap"), str(mono))  # the default JSON goes beside the recording
    assert json.loads((run / "run.compare.json").read_text())["n_inc"] == 2000
    a = json.loads((tmp_path / "dirs.json").read_text())
    b = json.loads((tmp_path / "files.json").read_text())
    for key in ("rmse_m", "max_abs_error_m", "mean_total_error_m", "mean_total_abs_error_m", "n_inc", "scheme"):
        assert a[key] == b[key], key
    assert a["mean_iterations"] == pytest.approx(b["mean_iterations"], rel=1e-12)
    # the energy residual is the same sum of the participants' work, summed in another order
    assert b["energy_residual_J"] == pytest.approx(a["energy_residual_J"], rel=1e-9, abs=1e-18)
    assert 1e-12 < abs(a["mean_total_error_m"]) < 1e-6


def test_connect_sink_delivers_the_recorded_values(tmp_path: Path, mono: Path) -> None:
    port = free_port()
    rrd = tmp_path / "connected.rrd"
    # The `rerun` script runs the viewer's binary as its child and SIGKILLs it on SIGINT (a cut .rrd),
    # and where the test runner ignores SIGINT (a background job) both inherit that: so the binary
    # gets the default SIGINT and the signal itself, in a group of their own that is killed after.
    server = subprocess.Popen(["rerun", "--save", str(rrd), "--bind", "127.0.0.1", "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=ENV, start_new_session=True,
                              preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 20
        while not listening_on(port):
            assert time.monotonic() < deadline and server.poll() is None, "rerun --save did not start"
            time.sleep(0.1)
        cosim("replay", str(mono / "run.mcap"), "--rerun", "connect", f"rerun+http://127.0.0.1:{port}/proxy")
        # the replay has flushed to the server, which writes what it got as it gets it: let the
        # file settle before the stop (a SIGINT while it still wrote cut the last chunks, 16383
        # of 20000 values, once in CI on a loaded machine)
        settle_until, size = time.monotonic() + 30, -1
        while time.monotonic() < settle_until and rrd.exists() and rrd.stat().st_size != size:
            size = rrd.stat().st_size
            time.sleep(1.0)
    finally:
        for child in psutil.Process(server.pid).children(recursive=True) or [psutil.Process(server.pid)]:
            child.send_signal(signal.SIGINT)
        with contextlib.suppress(subprocess.TimeoutExpired):
            server.wait(timeout=20)
        with contextlib.suppress(ProcessLookupError):  # whatever of the group is left (the binary, or both)
            os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=10)
    npy = np.load(mono / "timeseries.npy")
    plots = rrd_scalars(rrd)
    for entity, col in (("/dofs/q7", "q7_m"), ("/fig6_robot_deflection/y_q2", "q2_m"),
                        ("/cutting_force/y", "fcut_y_N"), ("/tool_tip/x", "tip_x_m")):
        t, v = plots[entity]
        assert len(v) == len(npy) - 1, entity
        assert np.array_equal(v, npy[col][1:]), entity
        assert np.allclose(t, npy["t_s"][1:], rtol=0, atol=1e-9), entity


def test_serve_sink_hosts_a_web_viewer_on_loopback_only(tmp_path: Path, mono: Path) -> None:
    grpc_port, web_port = free_port(), free_port()
    proc = cosim("replay", str(mono / "run.mcap"), "--rerun", "serve", str(grpc_port), str(web_port))
    match = re.search(r"\(pid (\d+)\)", proc.stdout)
    assert match, proc.stdout
    server = psutil.Process(int(match.group(1)))
    try:
        assert f"http://127.0.0.1:{web_port}/" in proc.stdout
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read().lower()
        family = [server, *server.children(recursive=True)]  # the rerun script may exec a binary below it
        listening = {(c.laddr.ip, c.laddr.port) for p in family for c in p.net_connections("tcp")
                     if c.status == "LISTEN"}
        assert listening == {("127.0.0.1", grpc_port), ("127.0.0.1", web_port)}
    finally:
        for p in [*server.children(recursive=True), server]:
            p.kill()
        psutil.wait_procs([server], timeout=10)


def test_bad_sinks_and_references_exit_2(tmp_path: Path, mono: Path) -> None:
    for args in (["--rerun", "serve", "http"], ["--rerun", "beam"],
                 ["--rerun", "save", str(tmp_path / "x.rrd"), "--reference", str(tmp_path / "nothing")]):
        proc = subprocess.run([PY, "-m", "cosim.cli", "replay", str(mono / "run.mcap"), *args], capture_output=True,
                              text=True, timeout=60, env=ENV)
        assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, (args,
                                                                                                       proc.stderr)
