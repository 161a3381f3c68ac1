"""MCAP recording of a distributed run: every message, decodable from the file alone, and a
killed recorder's file recovered."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import jsonschema
import numpy as np
import psutil
import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PY = sys.executable


def launch(out: Path, *sets: str, timeout: float = 240) -> None:
    cmd = [PY, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet"]
    for kv in sets:
        cmd += ["--set", kv]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]


def test_the_mcap_holds_exactly_the_messages_exchanged(tmp_path: Path) -> None:
    out = tmp_path / "run"
    launch(out, "cosim.scheme=iterative", "cosim.macro_step_s=2e-4")
    summary = json.loads((out / "summary.json").read_text())
    run = summary["run"]
    counts: Counter[str] = Counter()
    with open(out / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        info = reader.get_summary()
        assert info is not None and info.statistics is not None
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = list(reader.iter_attachments())
        seqs: dict[str, int] = {}
        validators: dict[int, jsonschema.Draft202012Validator] = {}
        for schema, channel, message in reader.iter_messages():
            # decode with nothing but the file: JSON payload, JSON Schema from the file
            assert schema is not None and schema.encoding == "jsonschema" and channel.message_encoding == "json"
            body = json.loads(message.data)
            if schema.id not in validators:
                validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            validators[schema.id].validate(body)
            assert body["run"] == run
            counts[channel.topic.split("/", 2)[2]] += 1
            assert message.sequence == seqs.get(channel.topic, 0) + 1
            seqs[channel.topic] = message.sequence
            assert message.publish_time <= message.log_time + 10**9
    assert meta["cosim"]["run"] == run and meta["scenario"]["name"] == "short"
    assert [a.name for a in attachments] == ["short.toml"] and attachments[0].data == SHORT.read_bytes()
    # the protocol's expectation, iterations included
    for name in ("robot", "workpiece"):
        commands = summary["participants"][name]["bye"]["commands"]
        assert commands > 2250  # iterations repeat steps
        assert counts[f"{name}/step"] == commands and counts[f"{name}/result"] == commands
        assert counts[f"{name}/init"] == counts[f"{name}/ready"] == counts[f"{name}/bye"] == 1
        assert counts[f"{name}/announce"] >= 1
    assert counts["master/stop"] == 1
    assert sum(counts.values()) == info.statistics.message_count
    # export: one table per channel, columns named after the fields and ports, with units
    proc = subprocess.run([PY, "-m", "cosim.cli", "export", str(out / "run.mcap"), "--csv", str(tmp_path / "csv"),
                           "--parquet", str(tmp_path / "pq")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "pq" / "workpiece_result.parquet")
    assert table.num_rows == counts["workpiece/result"] and "fcut_y_N" in table.column_names
    with open(tmp_path / "csv" / "robot_result.csv") as fh:
        header = fh.readline().strip().split(",")
        n_rows = sum(1 for _ in fh)
    assert {"t_s", "position_x_m", "velocity_y_m_s", "work_J", "q1_m", "seq", "iteration"} <= set(header)
    assert n_rows == counts["robot/result"]
    # replay into a Rerun recording (the live view's code), inspected with the rerun CLI
    mono = tmp_path / "mono"
    assert subprocess.run([PY, "-m", "cosim.cli", "mono", str(SHORT), "--out", str(mono), "--quiet"],
                          timeout=300).returncode == 0
    rrd = tmp_path / "run.rrd"
    proc = subprocess.run([PY, "-m", "cosim.cli", "replay", str(out / "run.mcap"), "--rerun", "save", str(rrd),
                           "--reference", str(mono)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "2250 macro steps" in proc.stdout
    env = dict(os.environ, RERUN_ANALYTICS="0")
    listing = subprocess.run(["rerun", "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=120,
                             env=env).stdout
    rows: dict[str, int] = {}
    for line in listing.splitlines():
        if line.startswith("Chunk(") and " - /" in line:
            entity = line.split(" - ")[1].strip()
            rows[entity] = rows.get(entity, 0) + int(line.split(" with ")[1].split(" rows")[0])
    for entity in ("/fig4_workpiece_displacement/x_q7", "/fig6_robot_deflection/y_q2", "/fig7_robot_acceleration/x",
                   "/figs8_11_eq1_error/workpiece_x_q7", "/dofs/q9", "/coupling/iterations", "/cutting_force/y"):
        assert rows.get(entity) == 2250, (entity, rows.get(entity))
    assert "/world/workpiece_block" in rows
    # and the values in it are the recording's, read back with Rerun's own reader
    from test_liveview import rrd_scalars

    from cosim.runlog import read_series

    series, _, _ = read_series(out / "run.mcap")
    plots = rrd_scalars(rrd)
    for entity, col in (("/dofs/q7", "q7_m"), ("/fig6_robot_deflection/x_q1", "q1_m"), ("/cutting_force/x", "fcut_x_N")):
        assert np.array_equal(plots[entity][1], series[col][1:]), entity
    per_step: Counter[int] = Counter()
    with open(out / "run.mcap", "rb") as fh:
        for _schema, _channel, message in make_reader(fh).iter_messages(topics=[f"cosim/{run}/robot/result"]):
            per_step[json.loads(message.data)["step"]] += 1
    assert np.array_equal(plots["/coupling/iterations"][1], [per_step[n] for n in range(2250)])
    # redrive: the workpiece fresh against the recorded robot, bit for bit; then a changed model
    for extra, identical in (([], True), (["--set", "cutting.Ktc_MPa=800"], False)):
        report = tmp_path / "redrive.json"
        proc = subprocess.run([PY, "-m", "cosim.cli", "replay", str(out / "run.mcap"), "--redrive", "workpiece",
                               "--json", str(report), *extra], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        result = json.loads(report.read_text())
        assert result["compared"] == counts["workpiece/result"]
        assert (result["identical"] == result["compared"]) is identical
        assert (result["max_abs_diff"] == 0.0) is identical
    # --bus: the recording republished under a new run id, seen by a plain subscriber
    from cosim.transport import Bus, config, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listener = Bus("again", config("peer", [endpoint], []))
    seen: Counter[str] = Counter()
    try:
        listener.subscribe("cosim/again/**", lambda key, payload: seen.update([key.split("/", 2)[2]]))
        proc = subprocess.run([PY, "-m", "cosim.cli", "replay", str(out / "run.mcap"), "--bus", "--new-run", "again",
                               "--connect", endpoint], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        time.sleep(0.5)
    finally:
        listener.close()
    assert seen == counts


def test_a_killed_recorder_leaves_a_file_that_recover_rewrites(tmp_path: Path) -> None:
    from cosim.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "run.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []
    try:
        sets = ["--set", "cosim.macro_step_s=1e-5", "--set", "cosim.scheme=gauss-seidel"]
        procs.append(subprocess.Popen([PY, "-m", "master_node", str(SHORT), "--out", str(tmp_path / "out"),
                                       "--run", "rec", "--listen", endpoint, "--quiet", *sets], env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
        rec = subprocess.Popen([PY, "-m", "cosim.cli", "record", "--run", "rec", "--connect", endpoint, "--out",
                                str(mcap)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               start_new_session=True)
        procs.append(rec)
        assert rec.stdout is not None and rec.stdout.readline().startswith(b"recording")
        for role in ("robot", "workpiece"):
            procs.append(subprocess.Popen([PY, "-m", f"{role}_node", "--run", "rec", "--connect", endpoint], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        deadline = time.monotonic() + 120
        while mcap.stat().st_size < 2_000_000:  # several chunks written
            assert time.monotonic() < deadline, "recording did not grow"
            time.sleep(0.1)
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
            if p.stdout:
                p.stdout.close()
    with open(mcap, "rb") as fh:
        try:
            unfinished = make_reader(fh).get_summary()
        except Exception:  # noqa: BLE001 (any reader error means the same: no summary section)
            unfinished = None
    assert unfinished is None  # killed before finish: no footer, no index
    proc = subprocess.run([PY, "-m", "cosim.cli", "recover", str(mcap)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    saved = int(proc.stdout.split()[1])
    assert saved > 1000
    with open(tmp_path / "run.recovered.mcap", "rb") as fh:
        reader = make_reader(fh)
        stats = reader.get_summary().statistics  # type: ignore[union-attr]
        assert stats is not None and stats.message_count == saved
        assert sum(1 for _ in reader.iter_messages()) == saved


@pytest.mark.parametrize("victims", ["master and recorder", "master"])
def test_kill_9_of_the_master_then_recover_keeps_every_complete_chunk(victims: str, tmp_path: Path) -> None:
    from cosim.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mcap = tmp_path / "run.mcap"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs = []
    try:
        master = subprocess.Popen([PY, "-m", "master_node", str(SHORT), "--out", str(tmp_path / "out"), "--run", "km",
                                   "--listen", endpoint, "--quiet", "--record", str(mcap), "--set",
                                   "cosim.macro_step_s=1e-5", "--set", "cosim.scheme=gauss-seidel"], env=env,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        procs.append(master)
        for role in ("robot", "workpiece"):
            procs.append(subprocess.Popen([PY, "-m", f"{role}_node", "--run", "km", "--connect", endpoint], env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        deadline = time.monotonic() + 120
        while not mcap.exists() or mcap.stat().st_size < 1_500_000:
            assert time.monotonic() < deadline, "recording did not grow"
            time.sleep(0.1)
        recorder = next(p for p in psutil.Process(master.pid).children() if "record" in p.cmdline())
        if victims == "master":
            os.kill(master.pid, signal.SIGKILL)
        else:  # the master and the recorder it feeds (same process group): nobody is left to finish the file
            os.killpg(master.pid, signal.SIGKILL)
        master.wait(timeout=10)
        recorder.wait(timeout=30)
        for p in procs[1:]:
            assert p.wait(timeout=20) == 1  # the participants see the master leave
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
    # killed alone, the master leaves its recorder to read end-of-file and finish the file
    assert (mcap.read_bytes()[-8:] == b"\x89MCAP0\r\n") is (victims == "master")
    proc = subprocess.run([PY, "-m", "cosim.cli", "recover", str(mcap)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    saved = int(proc.stdout.split()[1])
    steps: dict[str, list[int]] = {"robot": [], "workpiece": []}
    with open(tmp_path / "run.recovered.mcap", "rb") as fh:
        reader = make_reader(fh)
        n = 0
        checks: dict[int, jsonschema.Draft202012Validator] = {}
        for schema, _channel, message in reader.iter_messages():
            body = json.loads(message.data)
            if schema.id not in checks:
                checks[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            checks[schema.id].validate(body)
            if body["type"] == "step":
                steps[body["name"]].append(body["step"])
            n += 1
    assert n == saved
    for name, got in steps.items():
        # every step command from the first up to the last complete chunk, none missing
        assert len(got) > 1000 and got == list(range(len(got))), name


def test_bad_recordings_give_one_line_and_exit_2(tmp_path: Path) -> None:
    from mcap.writer import Writer

    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    text = tmp_path / "text.mcap"
    text.write_text("not an mcap file\n")
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(b"\x89MCAP0\r\n\x01\x02")
    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/camera/image", "raw", 0)
        w.add_message(ch, 1, b"pixels", 1)
        w.finish()
    for path in (empty, text, truncated, foreign, tmp_path / "missing.mcap"):
        for args in (["replay", str(path), "--rerun", "save", str(tmp_path / "x.rrd")],
                     ["export", str(path), "--csv", str(tmp_path / "csv")], ["recover", str(path)],
                     ["compare", str(path), str(path)]):
            proc = subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=60)
            assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
            assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr, (args, proc.stderr)
