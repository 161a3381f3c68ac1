"""MCAP recording of a distributed run: every message, decodable from the file alone, and a
killed recorder's file recovered; the readers of recordings (export, redrive) on recordings of
their own: mono's, and a co-simulation driven by hand (tests/driven_run.py)."""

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
from driven_run import drive
from mcap.reader import make_reader

from cosim import codec, records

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
    # the protocol's expectation: every attempt at every step, iterations included, in results blocks
    per_step: dict[str, Counter[int]] = {"robot": Counter(), "workpiece": Counter()}
    with open(out / "run.mcap", "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages(topics=[f"cosim/{run}/robot/results",
                                                                                f"cosim/{run}/workpiece/results"]):
            block = records.unpack(codec.decode("results", message.data, run))
            per_step[channel.topic.split("/")[2]].update(block["step"].tolist())
    for name in ("robot", "workpiece"):
        assert sorted(per_step[name]) == list(range(2250))
        # every attempt of every macro step, no more: the iterations the master's check accepted
        assert sum(per_step[name].values()) == int(np.load(out / "iterations.npy")["iterations"].sum()) > 2250
        assert counts[f"{name}/init"] == counts[f"{name}/ready"] == counts[f"{name}/bye"] == 1
        assert counts[f"{name}/announce"] >= 1
    assert counts["master/stop"] == 1
    assert sum(counts.values()) == info.statistics.message_count
    # export: one table per channel, a row per record, columns named after the fields and ports, with units
    proc = subprocess.run([PY, "-m", "cosim.cli", "export", str(out / "run.mcap"), "--csv", str(tmp_path / "csv"),
                           "--parquet", str(tmp_path / "pq")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "pq" / "workpiece_results.parquet")
    assert table.num_rows == sum(per_step["workpiece"].values()) and "fcut_y_N" in table.column_names
    with open(tmp_path / "csv" / "robot_results.csv") as fh:
        header = fh.readline().strip().split(",")
        n_rows = sum(1 for _ in fh)
    assert {"t_s", "position_x_m", "velocity_y_m_s", "work_J", "q1_m", "seq", "iteration",
            "inputs_s0_force_x_N"} <= set(header)
    assert n_rows == sum(per_step["robot"].values())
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

    from cosim.tools.runlog import read_series

    series, _, _ = read_series(out / "run.mcap")
    plots = rrd_scalars(rrd)
    for entity, col in (("/dofs/q7", "q7_m"), ("/fig6_robot_deflection/x_q1", "q1_m"), ("/cutting_force/x", "fcut_x_N")):
        assert np.array_equal(plots[entity][1], series[col][1:]), entity
    assert np.array_equal(plots["/coupling/iterations"][1], [per_step["robot"][n] for n in range(2250)])
    # redrive: the workpiece fresh against the recorded robot, bit for bit; then a changed model
    for extra, identical in (([], True), (["--set", "cutting.Ktc_MPa=800"], False)):
        report = tmp_path / "redrive.json"
        proc = subprocess.run([PY, "-m", "cosim.cli", "replay", str(out / "run.mcap"), "--redrive", "workpiece",
                               "--json", str(report), *extra], capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr
        result = json.loads(report.read_text())
        assert result["compared"] == sum(per_step["workpiece"].values())
        assert (result["identical"] == result["compared"]) is identical
        assert (result["max_abs_diff"] == 0.0) is identical
    # --bus: the recording republished under a new run id, seen by a plain subscriber
    from cosim import auth
    from cosim.transport import Bus, config, free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    listener = Bus("again", config("peer", [endpoint], []), auth.load())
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


def _reap(procs: list[subprocess.Popen[bytes]]) -> None:
    """Kill what is still running of ``procs`` (each its own process group) and close their pipes."""
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait(timeout=10)
        if p.stdout:
            p.stdout.close()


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
        own = f"tcp/127.0.0.1:{free_port()}"  # the participants wired to each other, as cosim launch does
        for role, wire in (("robot", ["--listen", own]), ("workpiece", ["--connect", own])):
            procs.append(subprocess.Popen([PY, "-m", f"{role}_node", "--run", "rec", "--connect", endpoint, *wire],
                                          env=env,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                          start_new_session=True))
        deadline = time.monotonic() + 120
        while mcap.stat().st_size < 2_000_000:  # several chunks written
            assert time.monotonic() < deadline, "recording did not grow"
            time.sleep(0.1)
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(timeout=10)
    finally:
        _reap(procs)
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
        own = f"tcp/127.0.0.1:{free_port()}"  # the participants wired to each other, as cosim launch does
        for role, wire in (("robot", ["--listen", own]), ("workpiece", ["--connect", own])):
            procs.append(subprocess.Popen([PY, "-m", f"{role}_node", "--run", "km", "--connect", endpoint, *wire],
                                          env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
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
            if body["type"] == "results":
                steps[body["name"]] += records.unpack(codec.decode("results", message.data))["step"].tolist()
            n += 1
    assert n == saved
    for name, got in steps.items():
        # every step record from the first up to the last complete chunk, none missing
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


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc


def test_export_gives_a_row_per_record_with_the_records_values(tmp_path: Path) -> None:
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    run = drive(tmp_path / "run.mcap", batch=64)
    cli("export", str(run.path), "--csv", str(tmp_path / "csv"), "--parquet", str(tmp_path / "pq"))
    names = {"robot_announce", "robot_init", "robot_ready", "robot_results", "robot_bye", "master_stop"}
    names |= {n.replace("robot", "workpiece") for n in names if n.startswith("robot")}
    assert {f.stem for f in (tmp_path / "csv").iterdir()} == {f.stem for f in (tmp_path / "pq").iterdir()} == names
    for name, inputs in (("robot", ("force_x_N", "force_y_N", "force_z_N")),
                         ("workpiece", ("position_x_m", "position_z_m", "velocity_y_m_s"))):
        rec = run.records[name]
        for table in (pq.read_table(tmp_path / "pq" / f"{name}_results.parquet"),
                      pacsv.read_csv(tmp_path / "csv" / f"{name}_results.csv")):
            assert table.num_rows == len(rec)
            cols = table.column_names
            assert cols[:13] == ["log_time_ns", "publish_time_ns", "sequence", "seq", "step", "iteration", "flags",
                                 "micro_index", "n_micro", "input_rows", "t_s", "work_J", "compute_s"]
            assert {f"inputs_s{i}_{c}" for i in range(3) for c in inputs} <= set(cols)
            assert len(cols) == 13 + rec.dtype["inputs"].shape[0] * rec.dtype["inputs"].shape[1] + \
                rec.dtype["outputs"].shape[0] + rec.dtype["observe"].shape[0]
            # every value as recorded, bit for bit (CSV too: Arrow writes the shortest exact decimal)
            for col, values in (("step", rec["step"]), ("flags", rec["flags"]), ("t_s", rec["t"]),
                                ("work_J", rec["work"]), (f"inputs_s1_{inputs[0]}", rec["inputs"][:, 1, 0]),
                                ("q7_m" if name == "workpiece" else "q1_m", rec["observe"][:, 0]),
                                ("force_y_N" if name == "workpiece" else "velocity_x_m_s",
                                 rec["outputs"][:, 1 if name == "workpiece" else 3])):
                assert np.array_equal(table.column(col).to_numpy(), values), (name, col)
    ready = pq.read_table(tmp_path / "pq" / "robot_ready.parquet")
    assert ready.num_rows == 1 and {"position_x_m", "q1_m", "instance"} <= set(ready.column_names)


def test_export_of_a_mono_recording(tmp_path: Path) -> None:
    mono = tmp_path / "mono"
    cli("mono", str(SHORT), "--out", str(mono), "--quiet", "--set", "scenario.duration_s=0.05")
    cli("export", str(mono / "run.mcap"), "--csv", str(tmp_path / "csv"), "--quiet")
    npy = np.load(mono / "timeseries.npy")
    for name, outputs, observe in (("robot", ["position_x_m", "position_y_m", "position_z_m", "velocity_x_m_s",
                                              "velocity_y_m_s", "velocity_z_m_s"], ["q1_m", "q4_m", "vr_z_m_s"]),
                                   ("workpiece", ["force_x_N", "force_y_N", "force_z_N"], ["q7_m", "torque_N_m"])):
        with open(tmp_path / "csv" / f"{name}_results.csv") as fh:
            header = fh.readline().strip().split(",")
            rows = sum(1 for _ in fh)
        assert rows == len(npy) - 1, name
        assert not any(c.startswith("inputs_") for c in header)  # nothing commands a mono step
        assert header[header.index("compute_s") + 1:][:len(outputs)] == outputs and set(observe) <= set(header)


def test_redrive_follows_the_records_inputs_and_flags(tmp_path: Path) -> None:
    run = drive(tmp_path / "run.mcap", batch=64)
    for role in ("robot", "workpiece"):
        report = tmp_path / f"{role}.json"
        cli("replay", str(run.path), "--redrive", role, "--json", str(report))
        result = json.loads(report.read_text())
        assert result["compared"] == result["identical"] == len(run.records[role]) and result["max_abs_diff"] == 0.0
        assert [r["iteration"] for r in result["per_command"]] == run.records[role]["iteration"].tolist()
    # a changed cutting law: the same recorded robot motion, other forces once the tool cuts
    report = tmp_path / "changed.json"
    cli("replay", str(run.path), "--redrive", "workpiece", "--json", str(report), "--set", "cutting.Ktc_MPa=800")
    result = json.loads(report.read_text())
    assert 0 < result["identical"] < result["compared"] and result["max_abs_diff"] > 1.0
    cut = [r for r in result["per_command"] if not r["identical"]]
    assert min(r["t_s"] for r in cut) > 0.05


def test_bad_blocks_and_unredrivable_recordings_give_one_line_and_exit_2(tmp_path: Path) -> None:
    from mcap.writer import Writer

    run = drive(tmp_path / "good.mcap", batch=64, sets=["scenario.duration_s=0.01"])
    bad = tmp_path / "bad.mcap"
    # the same messages, one block claiming a record more than its bytes hold
    with open(run.path, "rb") as src, open(bad, "wb") as fh:
        writer = Writer(fh)
        writer.start()
        reader = make_reader(src)
        for meta in reader.iter_metadata():
            writer.add_metadata(meta.name, dict(meta.metadata))
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        spoiled = False
        for schema, channel, message in reader.iter_messages():
            assert schema is not None
            if schema.id not in schema_ids:
                schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                channel_ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                                  schema_ids[schema.id])
            data = message.data
            if channel.topic.endswith("workpiece/results") and not spoiled:
                body = json.loads(data)
                body["count"] += 1
                data, spoiled = json.dumps(body).encode(), True
            writer.add_message(channel_ids[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    mono = tmp_path / "mono"
    cli("mono", str(SHORT), "--out", str(mono), "--quiet", "--set", "scenario.duration_s=0.01")
    for args, says in ((["export", str(bad), "--csv", str(tmp_path / "csv")], "bytes for"),
                       (["compare", str(bad), str(mono)], "bytes for"),
                       (["replay", str(bad), "--redrive", "workpiece"], "bytes for"),
                       (["replay", str(mono / "run.mcap"), "--redrive", "robot"], "no init message")):
        proc = subprocess.run([PY, "-m", "cosim.cli", *args], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (args, proc.stdout, proc.stderr)
        assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr and says in proc.stderr, (args,
                                                                                                        proc.stderr)


@pytest.mark.alone
def test_a_bus_recorder_that_missed_outputs_says_so(tmp_path: Path) -> None:
    """Two ``cosim record`` beside one run started by hand: the one there from the start has every
    participant's outputs (as many as each bye says it sent) and exits 0; the one started mid-run
    says in one line, in its exit status and in the file's metadata which outputs it lacks."""
    from cosim.transport import free_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen[bytes]] = []

    def start(*args: str, out: int | None = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
        procs.append(subprocess.Popen([PY, *args], env=env, stdout=out, stderr=subprocess.STDOUT,
                                      start_new_session=True))
        return procs[-1]

    def recorder(name: str) -> subprocess.Popen[bytes]:
        rec = start("-m", "cosim.cli", "record", "--run", "late", "--connect", endpoint, "--out",
                    str(tmp_path / name), out=subprocess.PIPE)
        assert rec.stdout is not None and rec.stdout.readline().startswith(b"recording")
        return rec

    try:
        start("-m", "master_node", str(SHORT), "--out", str(tmp_path / "out"), "--run", "late", "--listen", endpoint,
              "--quiet", "--set", "cosim.macro_step_s=2e-5", "--set", "cosim.scheme=jacobi",
              "--set", "scenario.duration_s=0.5")
        whole = recorder("whole.mcap")
        own = f"tcp/127.0.0.1:{free_port()}"
        for role, wire in (("robot", ["--listen", own]), ("workpiece", ["--connect", own])):
            start("-m", f"{role}_node", "--run", "late", "--connect", endpoint, *wire)
        deadline = time.monotonic() + 120
        # stepping (its first chunk written): on a loaded machine the late recorder takes seconds to
        # start and link, and the 25000 steps left it time enough where 15000 from 1 MB on did not
        while (tmp_path / "whole.mcap").stat().st_size < 100_000:
            assert time.monotonic() < deadline, "recording did not grow"
            time.sleep(0.05)
        late = recorder("late.mcap")
        said = {}
        for name, rec in (("whole", whole), ("late", late)):
            out, _ = rec.communicate(timeout=180)
            said[name] = (rec.returncode, out.decode())
    finally:
        _reap(procs)
    assert said["whole"][0] == 0 and "incomplete" not in said["whole"][1], said["whole"]
    code, out = said["late"]
    assert code == 1, out
    line = next((x for x in out.splitlines() if x.startswith("error: ")), out)
    assert "late.mcap is incomplete: robot: " in line and "of the 25000 outputs it sent" in line, line
    with open(tmp_path / "late.mcap", "rb") as fh:
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    assert meta["recording"]["complete"] == "false" and "workpiece: " in meta["recording"]["missing"]
    with open(tmp_path / "whole.mcap", "rb") as fh:
        assert "recording" not in {m.name for m in make_reader(fh).iter_metadata()}
