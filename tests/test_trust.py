"""Only the run's own processes can speak in it (cosim.auth), tried with a real rogue process.

The rogue (tests/rogue.py) holds no key. With the door shut (``COSIM_ZENOH_AUTH=1``, as `cosim
launch` and the compose file run) it cannot even link to the run's processes (Zenoh
user/password derived from the key). With the door open (the default for processes started by
hand) it reads all traffic and attacks every message kind; the seals alone must
then hold: the run ends ``ok``, bit-identical to the in-process run, and its summary counts what
was refused and says it was attacked.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
from mcap.reader import make_reader
from test_distributed import SHORT, Procs, assert_identical, in_process, wait_all, wait_for

from cosim import auth
from cosim.transport import ConfigError, free_port, process_config

ROGUE = Path(__file__).with_name("rogue.py")
# iterative: replays of earlier iterations meet the outputs' (step, iteration) order
SETS = ("cosim.scheme=iterative", "cosim.macro_step_s=2e-5", "scenario.duration_s=0.15")  # into the cut


@pytest.fixture
def procs(tmp_path: Path) -> Iterator[Procs]:
    p = Procs(tmp_path)
    yield p
    p.cleanup()


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _listening(port: int) -> bool:
    with socket.socket() as sock:
        return sock.connect_ex(("127.0.0.1", port)) == 0


def _attacked_run(procs: Procs, tmp_path: Path, run: str, sets: tuple[str, ...], seconds: float,
                  record: Path | None = None,
                  ) -> tuple[dict[str, subprocess.Popen[bytes]], subprocess.Popen[bytes], Path, list[float]]:
    """Master first (and ``cosim record`` to ``record``), then the rogue (linked before anyone
    announces), then the participants."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "out"
    sargs = [x for kv in sets for x in ("--set", kv)]
    master = procs.start("master", "-m", "master_node", str(SHORT), "--out", str(out), "--run", run, "--listen",
                         endpoint, "--quiet", *sargs)
    port = int(endpoint.rsplit(":", 1)[1])
    wait_for(lambda: _listening(port), 60, "the master to listen")
    time.sleep(0.5)
    own = f"tcp/127.0.0.1:{free_port()}"  # the robot's listener, which the workpiece connects to
    own_wp = f"tcp/127.0.0.1:{free_port()}"
    if record is not None:
        # wired to each participant too, as docs/protocol.md says a recorder should be: a link that
        # gossip made is never dialled again once the flood has starved it past its lease (seen here)
        procs.start("recorder", "-m", "cosim.cli", "record", "--run", run, "--connect", endpoint, "--connect", own,
                    "--connect", own_wp, "--out", str(record))
        wait_for(lambda: "recording run" in procs.log("recorder"), 60, "the recorder to be ready")
    rss = [_rss_mb(master.pid)] * 2  # the master's resident memory before the rogue, and after its flood
    rogue = procs.start("rogue", str(ROGUE), run, endpoint, str(seconds), str(SHORT))
    wait_for(lambda: "linked" in procs.log("rogue"), 30, "the rogue to try to link")
    if "linked 0" in procs.log("rogue"):
        wait_for(lambda: "flooded" in procs.log("rogue"), 60, "the rogue's flood")
        time.sleep(0.5)
        rss[1] = _rss_mb(master.pid)
    ps = {"master": master,
          "robot": procs.start("robot", "-m", "robot_node", "--run", run, "--connect", endpoint, "--listen", own),
          "workpiece": procs.start("workpiece", "-m", "workpiece_node", "--run", run, "--connect", endpoint,
                                   "--connect", own, "--listen", own_wp)}
    deadline = time.monotonic() + 240
    while master.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    return ps, rogue, out, rss


def test_a_stranger_without_the_key_cannot_link_to_the_run(procs: Procs, tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("COSIM_ZENOH_AUTH", "1")  # the door, as cosim launch and compose open it
    sets = ("cosim.scheme=jacobi", "cosim.macro_step_s=1e-4", "scenario.duration_s=0.2")
    ps, rogue, out, rss = _attacked_run(procs, tmp_path, "door", sets, 6.0)
    assert wait_all(ps, 120) == {"master": 0, "robot": 0, "workpiece": 0}
    rogue.wait(timeout=30)
    assert "linked 0" in procs.log("rogue"), procs.log("rogue")[-500:]
    assert "flooded" in procs.log("rogue")  # 300 MB put, never delivered: the master stays flat
    assert rss[1] - rss[0] < 10, rss
    assert_identical(out, in_process(tmp_path, *sets))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["authenticated"] and not summary["attacked"]


@pytest.mark.alone
def test_every_forged_replayed_or_flooded_message_is_refused(procs: Procs, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """Forged init, start, outputs, stop and error; announcing as the workpiece first; squatted
    liveliness tokens; every sealed message replayed; 1 MB announcements mid-run. None counts."""
    monkeypatch.setenv("COSIM_ZENOH_AUTH", "0")  # (the default by hand) the rogue may link: only the seals stand
    mcap = tmp_path / "bus.mcap"
    ps, rogue, out, rss = _attacked_run(procs, tmp_path, "siege", SETS, 60.0, record=mcap)
    codes = wait_all(ps, 120)
    rogue.kill()
    rogue.wait(timeout=30)
    assert codes == {"master": 0, "robot": 0, "workpiece": 0}, procs.log("master")[-2000:]
    assert "linked 1" in procs.log("rogue") or "linked 2" in procs.log("rogue") or "linked 3" in procs.log("rogue")
    assert_identical(out, in_process(tmp_path, *SETS))  # a 500 kg robot or a forged force would show
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["attacked"] is True
    refused = summary["refused"]
    master_kinds = " ".join(refused["master"])
    for kind in ("announce from 'workpiece'", "announce from 'robot'", "alive-token from 'workpiece'"):
        assert kind in master_kinds, refused["master"]
    for name in ("robot", "workpiece"):
        assert refused[name] > 0  # each participant refused the rogue's init/start/stop/outputs/replays
        assert summary["participants"][name]["bye"]["rejected"] == 0  # nothing unsealed got as far as decoding
    # With the door open Zenoh itself keeps ~20 MB per flooding session (bench/flood_memory.py: a bare
    # Zenoh subscriber, no project code); so the memory bound is the door's, tested above.
    for name in ("robot", "workpiece"):
        log = procs.log(name)
        assert "another 'workpiece'" not in log and "Traceback" not in log
    # the bus recorder took every output once: the rogue's copies of them were refused, not recorded
    wait_for(lambda: "recorded" in procs.log("recorder"), 60, "the recorder to finish")
    assert "refused" in procs.log("recorder") and "Traceback" not in procs.log("recorder"), procs.log("recorder")
    attempts: Counter[tuple[str, str, int, int]] = Counter()
    with open(mcap, "rb") as fh:
        for _schema, channel, message in make_reader(fh).iter_messages():
            if channel.topic.endswith("/output"):
                out_msg = json.loads(message.data)
                if out_msg["step"] >= 0:  # the start barrier's hellos repeat by design
                    attempts[(out_msg["name"], out_msg["instance"], out_msg["step"], out_msg["iteration"])] += 1
    assert attempts and max(attempts.values()) == 1, attempts.most_common(3)
    # Each participant's outputs as many times as it sent them; or, if the recorder's links lost some
    # under the flood (seen now and then: the run itself bit-identical, a tail of one participant's
    # outputs and records missing), the recorder says which and how many: against its bye, or, where
    # the link was lost for good before the bye (its lease starved past 3 s), that it has none.
    said = next((x for x in procs.log("recorder").splitlines() if " is incomplete: " in x), "")
    for name in ("robot", "workpiece"):
        got, sent = sum(1 for a in attempts if a[0] == name), summary["participants"][name]["bye"]["commands"]
        assert got <= sent, (name, got, sent)
        assert (got == sent or f"{name}: {got} of the {sent} outputs it sent" in said
                or f"{name}: {got} outputs, and no bye to say how many it sent" in said), (name, got, sent, said)
    recorder = next(p for p in procs.procs if "record" in p.args)  # type: ignore[operator]
    assert recorder.wait(timeout=30) == (1 if said else 0)



def test_without_a_key_a_node_refuses_to_start_unless_told_insecure(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("COSIM_")}
    for cmd in (["-m", "robot_node"], ["-m", "master_node", str(SHORT), "--out", str(tmp_path / "o")],
                ["-m", "cosim.cli", "router"], ["-m", "cosim.cli", "record", "--run", "r", "--out",
                                                str(tmp_path / "r.mcap")]):
        proc = subprocess.run([sys.executable, *cmd], env=env, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2, (cmd, proc.stderr)
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and "no run key: set COSIM_KEY_FILE" in lines[0], proc.stderr
    assert not (tmp_path / "o").exists() and not (tmp_path / "r.mcap").exists()
    bad = tmp_path / "bad.key"
    bad.write_text("abc\n")
    proc = subprocess.run([sys.executable, "-m", "robot_node"], env=dict(env, COSIM_KEY_FILE=str(bad)),
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "expected a run key of 32 bytes" in proc.stderr
    proc = subprocess.run([sys.executable, "-m", "robot_node", "--init-timeout", "0.5"],
                          env=dict(env, COSIM_INSECURE="1"), capture_output=True, text=True, timeout=60)
    assert "no run key" not in proc.stderr  # it started (and found nobody)


def test_cosim_key_writes_an_owner_only_file_once(tmp_path: Path) -> None:
    path = tmp_path / "k"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "key", str(path)], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert len(auth.parse(path.read_bytes(), "k")) == auth.KEY_BYTES
    again = subprocess.run([sys.executable, "-m", "cosim.cli", "key", str(path)], capture_output=True, text=True,
                           timeout=60)
    assert again.returncode == 2 and "exists already" in again.stderr


@pytest.mark.parametrize("fork", ["1", "0"])
def test_launch_hands_its_children_a_fresh_key_through_a_pipe(fork: str, tmp_path: Path) -> None:
    """Not in argv, not in the environment, not in a file: a pipe per child, whether launch forks
    its children (the default) or execs them (``COSIM_LAUNCH_FORK=0``). A forked child's
    ``/proc/PID/environ`` is launch's, overwritten by its title (setproctitle): it is read for key
    material all the same."""
    psutil = pytest.importorskip("psutil")
    env = {k: v for k, v in os.environ.items() if k != "COSIM_KEY_FILE"}
    env["COSIM_LAUNCH_FORK"] = fork
    out = tmp_path / "out"
    # children live for their start-up (2-3 s of imports and handshake) and 10,000 steps: time to look
    cmd = [sys.executable, "-m", "cosim.cli", "launch", str(SHORT), "--out", str(out), "--quiet", "--no-record",
           "--set", "scenario.duration_s=0.1", "--set", "cosim.macro_step_s=1e-5"]
    launch = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        wait_for(lambda: len(psutil.Process(launch.pid).children()) == 3, 60, "three children")
        time.sleep(1.0)
        for child in psutil.Process(launch.pid).children():
            environ = child.environ()
            assert "COSIM_KEY_FILE" not in environ
            assert fork == "1" or environ.get("COSIM_KEY_FD", "").isdigit()
            for text in [*child.cmdline(), *environ.values()]:
                assert not any(len(w) >= 64 and set(w) <= set("0123456789abcdef") for w in text.split()), text
        assert launch.wait(timeout=240) == 0, launch.stderr.read() if launch.stderr else ""
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, 9)
        launch.wait(timeout=10)
        if launch.stderr:
            launch.stderr.close()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["authenticated"] and summary["key_id"]
    # a key only its children hold, behind the door, on loopback: no seal per message (cosim.transport.sealing)
    assert summary["sealed"] is False


def test_with_tls_no_node_opens_a_plain_listener(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("-")
    monkeypatch.setenv("COSIM_TLS_CA", str(ca))
    conf = json.loads(str(process_config("peer", None, ["tls/router:7447"])))
    assert conf["listen"]["endpoints"] == []  # no certificate of its own: no listener at all
    with pytest.raises(ConfigError, match="with TLS every endpoint must be tls/"):
        process_config("peer", ["tcp/127.0.0.1:7448"], ["tls/router:7447"])


def test_an_output_seal_opens_only_its_own_key_and_payload_and_no_other_seal_passes_for_one() -> None:
    key = auth.new_key()
    sealer, opener = auth.Sealer(key), auth.Opener(key, auth.Sealer(key))
    verify = opener.bare_opener()
    ke, payload = "cosim/r/robot/output", b'{"step":3}'
    sealed = sealer.bare_sealer(ke)(payload)
    # the seal travels as the payload's tail: the payload itself is the first bytes, unchanged
    assert len(sealed) == len(payload) + auth.BARE_SEAL_BYTES and sealed.startswith(payload)
    assert verify(ke, sealed) == payload
    assert verify("cosim/r/workpiece/output", sealed) is None  # another key
    assert verify(ke, payload + b" " + sealed[len(payload):]) is None  # altered
    assert verify(ke, auth.Sealer(auth.new_key()).bare_sealer(ke)(payload)) is None  # another run's key
    assert verify(ke, sealed[:-1]) is None and verify(ke, b"") is None and verify(ke, payload) is None  # cut, none
    # a version-1 seal's MAC re-dressed as a version-2 one over header + payload: another domain, refused
    general = sealer.seal(ke, payload)
    header, mac = general[:-auth.MAC_BYTES], general[-auth.MAC_BYTES:]
    assert verify(ke, header + payload + b"\x02" + mac) is None
    assert verify(ke, payload + general) is None  # keys of ordered payloads take no other seal
    # and no key but the outputs' and the grants' takes that seal: not a stop's, say
    stop = "cosim/r/master/stop"
    assert opener.open(stop, sealer.bare_sealer(stop)(payload), None)[0].startswith("no seal")
    grant = "cosim/r/master/grant"
    assert opener.open(grant, sealer.bare_sealer(grant)(payload), None) == (None, [payload])
    assert opener.open(grant, sealed, None)[0].startswith("bad MAC")  # an output's seal moved to a grant's key
    assert opener.open(ke, payload, general) == (None, [payload])  # the general seal opens on the general path
    # where observers take outputs (cosim record): the MAC alone, the copies are theirs to refuse
    assert opener.open(ke, sealed, None) == (None, [payload])
    altered = sealed[:1] + b"[" + sealed[2:]
    assert opener.open(ke, altered, None)[0].startswith("bad MAC")
    assert opener.open(ke, payload, None)[0].startswith("no seal")  # an output sent without the key


def test_the_data_plane_takes_each_peer_output_once_and_in_order() -> None:
    """The version-2 seal leaves replays to the data plane: an attempt before the last one taken
    from that sender, or from an instance not of this run, is refused (counted), never taken; the
    last one again is a repeat (counted apart), never taken twice."""
    import msgspec

    from cosim.dataplane import Outputs
    from schemas.messages import Output

    def out(step: int, iteration: int, instance: str = "w1", name: str = "workpiece") -> bytes:
        return msgspec.json.encode(Output(run="r", name=name, instance=instance, step=step, iteration=iteration,
                                          outputs=[float(step)]))

    arriving = [out(0, 0), out(0, 0), out(0, 1), out(0, 0), out(0, 1, "old"), out(0, 1, "r1", "robot"), out(1, 0)]

    class Arrivals:
        def wait(self, deadline: float, interrupted: object) -> bytes | None:
            return arriving.pop(0) if arriving else None

    refused: list[tuple[str, str]] = []
    outputs = Outputs(Arrivals(), "r", lambda why: None, lambda name, why: refused.append((name, why)))  # type: ignore[arg-type]
    outputs.expect("workpiece", "w1")
    taken = [outputs.next("workpiece", time.monotonic() + 1, lambda: False) for _ in range(3)]
    assert [(m.step, m.iteration) for m in taken if m is not None] == [(0, 0), (0, 1), (1, 0)]
    # the second (0, 0) repeats the attempt last taken (a peer that waited sends its latest again,
    # cosim.dataplane.RESEND_S): nothing new, not refused; the third comes after (0, 1): refused
    assert outputs.repeats == 1
    assert [(name, why.split(" (")[0]) for name, why in refused] == [
        ("workpiece", "seen before"),
        ("workpiece", "not from a peer of this run"), ("(not a peer)", "not from a peer of this run")]


def test_the_bus_recorder_keeps_each_output_once_whatever_order_the_links_bring_them_in() -> None:
    from cosim import codec
    from cosim.tools.recording import _Copies
    from schemas.messages import Grant, Output

    def out(step: int, iteration: int = 0, instance: str = "i1") -> bytes:
        return codec.encode(Output(run="r", name="robot", instance=instance, step=step, iteration=iteration,
                                   outputs=[0.0]))

    OUT = "cosim/r/robot/output"
    copies = _Copies("r")
    # a stranger's copy of a later output ahead of the originals of earlier ones, on a lagging link
    arrivals = [out(5), out(1), out(2), out(2, 1), out(5), out(1), out(3), out(-1), out(-1), out(1, instance="i2")]
    assert [copies.new(OUT, p) for p in arrivals] == [True, True, True, True, False, False, True, True, True, True]
    small = _Copies("r")
    small.WINDOW = 3  # past the window, what is older than all it remembers counts as taken
    assert [small.new(OUT, out(s)) for s in (10, 11, 12, 13, 1, 10, 14)] == [True, True, True, True, False, False, True]
    assert copies.new(OUT, b"not json")
    assert copies.new(OUT, codec.encode(Output(run="other", name="robot", instance="i1", step=1, iteration=0, outputs=[])))
    # grants by value: the master's re-sends and strangers' copies once, a lagging original still taken
    grant = "cosim/r/master/grant"
    assert [copies.new(grant, codec.encode(Grant(run="r", upto=u))) for u in (3072, 4096, 3072, 2048, 4096)] == [
        True, True, False, True, False]


def test_a_grant_a_flood_pushed_out_of_the_ring_comes_again() -> None:
    """A participant takes grants from a bounded ring (a flood cannot grow its memory): a
    stranger's flood on the grant's key pushes the genuine grant out. The master sends its latest
    grant again after each ``RESEND_S`` without a record, and the participant takes the copy at
    once (the grant's seal is the MAC alone: no sequence to wait on). Real Zenoh sessions: the
    master's, a participant's, and a stranger's without the key."""
    import logging

    from cosim import codec
    from cosim.dataplane import RESEND_S
    from cosim.transport import Bus, config
    from master_node.process import WINDOW, Granter
    from master_node.remote import Inbox

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    key = auth.load()
    master = Bus("gr", config("peer", [endpoint], []), key)
    member = Bus("gr", config("peer", [], [endpoint]), key)
    rogue = Bus("gr", config("peer", [], [endpoint]), None)
    try:
        grants = member.receiver(member.key("master", "grant"), capacity=64, ordered=True)
        granter = Granter(master, {}, 10 * WINDOW, 60.0)
        inbox = Inbox(master, logging.getLogger("test"))
        inbox.idle = granter.idle
        deadline = time.monotonic() + 10
        while master.connected_peers() < 2 and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)  # the subscription known to the master's session
        granter.after_step(WINDOW)  # the window moves: one grant
        time.sleep(0.2)
        for _ in range(500):
            rogue.put(master.key("master", "grant"), b"x" * 64)
        time.sleep(0.5)

        def taken() -> list[int]:
            ups = []
            while (p := grants.wait(time.monotonic() + 0.05, lambda: False)) is not None:
                ups.append(codec.decode("grant", p, "gr").upto)
            return ups

        assert taken() == [], "the flood did not push the grant out: this test proves nothing"
        assert member.refused_total >= 64
        assert inbox._next(time.monotonic() + 2.5 * RESEND_S) is None  # no records: the grant again, per RESEND_S
        again = taken()
        assert len(again) >= 2 and set(again) == {WINDOW + WINDOW}, again
    finally:
        for bus in (rogue, member, master):
            bus.close()
