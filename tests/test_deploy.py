"""Deployment (issue 7) without a Docker engine.

- docker-compose.yml is checked by the real Compose v2 implementation (the ``docker-compose``
  binary of the compose-go package, a test dependency): the committed file passes
  ``config -q``, deliberately broken copies fail it;
- the compose topology runs as separate hosts: one network namespace for the router and one
  for each of master, robot and workpiece, joined by veth links to a bridge in the router's
  namespace, each namespace with its own address and an /etc/hosts naming the services (what
  Docker's DNS does). Every process is started with the ``command`` and ``environment`` that
  ``docker-compose config`` resolves for its service; the healthchecks are run as Docker would
  run them and gate the start order of ``depends_on``; the first exit stops the rest as
  ``--exit-code-from`` does. The run's time series equals the in-process run's bit for bit;
- the failure drill: the router killed, or its host unplugged, mid-run: the master names the
  lost participants and exits 1 within the lease; its MCAP recording is intact;
- TLS on loopback with certificates generated here, and settings errors as one line, exit 2.

Namespaces need root (CAP_NET_ADMIN); without it those tests skip and say why.
"""

from __future__ import annotations

import contextlib
import datetime
import importlib.util
import ipaddress
import itertools
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cosim import codec, records
from cosim.tools import recording
from cosim.transport import free_port

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
PY = sys.executable
STOP_GRACE_S = 10.0  # docker compose stop's default


# --- Compose ---------------------------------------------------------------------------------------

def compose_binary() -> Path:
    """The Compose v2 binary of the compose-go package. Not its ``docker-compose`` console script:
    that wrapper drops the binary's exit status (it always exits 0)."""
    spec = importlib.util.find_spec("compose")
    binary = Path(spec.origin).parent / "docker-compose" if spec and spec.origin else None
    if binary is None or not os.access(binary, os.X_OK):
        pytest.fail("compose-go is not installed: python -m pip install -e '.[test]'")
    return binary


def compose_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("COSIM_", "COMPOSE_", "DOCKER_"))}
    return {**env, **extra}


def compose(file: Path | list[Path], *args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    files = [x for f in (file if isinstance(file, list) else [file]) for x in ("-f", str(f))]
    return subprocess.run([str(compose_binary()), *files, *args], capture_output=True, text=True, timeout=60,
                          env=env if env is not None else compose_env())


def resolved_services(**env: str) -> dict[str, Any]:
    """The services of docker-compose.yml as Compose resolves them (variables interpolated), the
    run key being the tests' (conftest.py); each service's ``_secrets``: where each of its secrets
    is mounted -> the file on the host."""
    proc = compose(COMPOSE_FILE, "config", "--format", "json",
                   env=compose_env(**{"COSIM_KEY": os.environ["COSIM_KEY_FILE"], **env}))
    assert proc.returncode == 0, proc.stderr
    resolved = json.loads(proc.stdout)
    files = {name: s["file"] for name, s in (resolved.get("secrets") or {}).items()}
    for svc in resolved["services"].values():
        svc["_secrets"] = {s.get("target") or f"/run/secrets/{s['source']}": files[s["source"]]
                           for s in svc.get("secrets") or []}
    return resolved["services"]


def test_compose_file_is_valid() -> None:
    proc = compose(COMPOSE_FILE, "config", "-q")
    assert proc.returncode == 0, proc.stderr
    services = resolved_services()
    assert set(services) == {"router", "master", "robot", "workpiece"}
    for name, svc in services.items():
        assert svc["healthcheck"]["test"][0] == "CMD", name
        if name != "router":
            assert svc["depends_on"]["router"]["condition"] == "service_healthy", name
            assert svc["environment"]["COSIM_CONNECT"] == "tcp/router:7447"
    master = services["master"]
    assert {k: v["condition"] for k, v in master["depends_on"].items()} == {
        "router": "service_healthy", "robot": "service_healthy", "workpiece": "service_healthy"}
    assert master["volumes"][0]["target"] == "/runs" and master["volumes"][0]["source"] == str(ROOT / "runs")
    assert master["environment"]["COSIM_OUT"] == "/runs/demo"
    assert resolved_services(COSIM_RUN="x1")["master"]["environment"]["COSIM_RECORD"] == "/runs/x1/run.mcap"


def test_dockerfile_copies_the_installed_packages() -> None:
    """No engine to build it: check statically that the image gets every package pyproject installs,
    that .dockerignore lets each COPY source through, and that the runtime stage is slim and
    unprivileged, without the viewer binary."""
    import tomllib

    lines = (ROOT / "Dockerfile").read_text().splitlines()
    copied = {c for line in lines if line.startswith("COPY ") and "--from" not in line for c in line.split()[1:-1]}
    packages = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    top = {p.split(".")[0] for p in packages}  # COPY cosim brings cosim.tools along
    assert top | {"pyproject.toml", "README.md", "scenarios"} <= copied
    admitted = {line[1:].rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines() if line.startswith("!")}
    assert copied <= admitted and all((ROOT / c).exists() for c in copied)
    stages = [line for line in lines if line.startswith("FROM ")]
    assert len(stages) == 2 and "ARG PYTHON_IMAGE=python:3.11-slim" in lines
    runtime = lines[lines.index(stages[-1]):]
    assert "USER cosim" in runtime and not any("apt-get" in line or "gcc" in line for line in lines)
    assert any("rm -f /opt/venv/lib/python3.11/site-packages/rerun_cli/rerun" in line for line in lines)


@pytest.mark.parametrize("overlay", ["deploy/compose.tls.yml", "deploy/compose.zenohd.yml"])
def test_compose_overlays_are_valid(overlay: str) -> None:
    proc = compose([COMPOSE_FILE, ROOT / overlay], "config", "--format", "json")
    assert proc.returncode == 0, proc.stderr
    services = json.loads(proc.stdout)["services"]
    if overlay.endswith("tls.yml"):
        assert all(services[n]["environment"]["COSIM_CONNECT"] == "tls/router:7447" for n in ("master", "robot"))
        assert services["router"]["environment"]["COSIM_LISTEN"] == "tls/0.0.0.0:7447"
        # TLS and the door on every link: the seal is off, as in the TLS run on loopback below
        assert all(services[n]["environment"]["COSIM_SEAL"] == "0" for n in ("router", "master", "robot", "workpiece"))
        assert all(services[n]["environment"]["COSIM_ZENOH_AUTH"] == "1" for n in ("master", "robot", "workpiece"))
    else:
        assert services["router"]["image"].startswith("eclipse/zenoh:") and "build" not in services["router"]
        import zenoh  # the official router reads the same configuration schema as the zenoh package

        conf = json.loads(str(zenoh.Config.from_file(str(ROOT / "deploy/zenohd.json5"))))
        assert conf["mode"] == "router" and conf["scouting"]["multicast"]["enabled"] is False
        assert conf["transport"]["link"]["tx"]["lease"] == 3000 and conf["adminspace"]["enabled"] is True


BROKEN = {
    "misspelt key": (("    healthcheck:\n      test: [\"CMD\", \"python\", \"-m\", \"cosim.health\", \"listening\"]",
                      "    healthchek:\n      test: [\"CMD\", \"python\", \"-m\", \"cosim.health\", \"listening\"]"),
                     "healthchek"),
    "undefined dependency": (("      workpiece:\n        condition: service_healthy",
                              "      workpeice:\n        condition: service_healthy"), "workpeice"),
    "missing required variable": (("COSIM_RUN: ${COSIM_RUN:-demo}", "COSIM_RUN: ${COSIM_RUN:?set COSIM_RUN}"),
                                  "COSIM_RUN"),
}


@pytest.mark.parametrize("problem", list(BROKEN))
def test_compose_rejects_a_broken_copy(problem: str, tmp_path: Path) -> None:
    (old, new), needle = BROKEN[problem]
    text = COMPOSE_FILE.read_text()
    assert text.count(old) == 1, "the test's edit no longer matches docker-compose.yml"
    broken = tmp_path / "docker-compose.yml"
    broken.write_text(text.replace(old, new))
    proc = compose(broken, "config", "-q")
    assert proc.returncode != 0, f"{problem}: compose config accepted it"
    assert needle in proc.stderr, proc.stderr
    if problem == "missing required variable":  # given the variable, the same copy is fine
        assert compose(broken, "config", "-q", env=compose_env(COSIM_RUN="r")).returncode == 0


# --- one network namespace per service --------------------------------------------------------------

def sh(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=20)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {proc.stderr.strip()}")
    return proc


class Hosts:
    """A router namespace holding a bridge, and one namespace per node on a veth link to it."""

    def __init__(self, tag: str, nodes: tuple[str, ...], tmp: Path) -> None:
        self.tmp = tmp
        base = 20 + os.getpid() % 200
        self.net = ipaddress.ip_network(f"10.213.{base}.0/24")
        self.names = ("router", *nodes)
        self.ns = {name: f"cosim-{tag}-{name}" for name in self.names}
        self.addr = {name: str(self.net[1 if name == "router" else 10 + i]) for i, name in enumerate(self.names)}
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.created: list[str] = []

    def build(self) -> None:
        r = self.ns["router"]
        hosts = "127.0.0.1 localhost\n" + "".join(f"{a} {n}\n" for n, a in self.addr.items())
        for ns in self.ns.values():
            sh("ip", "netns", "add", ns)
            self.created.append(ns)
            etc = Path("/etc/netns") / ns
            etc.mkdir(parents=True, exist_ok=True)
            (etc / "hosts").write_text(hosts)  # ip netns exec binds it over /etc/hosts
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        sh("ip", "-n", r, "link", "add", "cbr", "type", "bridge")
        sh("ip", "-n", r, "addr", "add", f"{self.addr['router']}/24", "dev", "cbr")
        sh("ip", "-n", r, "link", "set", "cbr", "up")
        for name in self.names[1:]:
            # both ends are created inside namespaces: nothing appears on the host's interfaces
            sh("ip", "-n", r, "link", "add", f"v-{name[:8]}", "type", "veth", "peer", "name", "eth0", "netns",
               self.ns[name])
            sh("ip", "-n", r, "link", "set", f"v-{name[:8]}", "master", "cbr", "up")
            sh("ip", "-n", self.ns[name], "addr", "add", f"{self.addr[name]}/24", "dev", "eth0")
            sh("ip", "-n", self.ns[name], "link", "set", "eth0", "up")

    def addresses(self, name: str) -> set[str]:
        out = json.loads(sh("ip", "-n", self.ns[name], "-j", "addr", "show").stdout)
        return {a["local"] for link in out for a in link.get("addr_info", []) if a.get("family") == "inet"}

    def start(self, name: str, cmd: list[str], env: dict[str, str]) -> subprocess.Popen[bytes]:
        log = open(self.tmp / f"{name}.log", "wb")  # noqa: SIM115 (closed at cleanup)
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[name], *cmd], env=env, cwd=ROOT, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        proc.log_file = log  # type: ignore[attr-defined]
        self.procs[name] = proc
        return proc

    def run(self, name: str, cmd: list[str], env: dict[str, str], timeout: float) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["ip", "netns", "exec", self.ns[name], *cmd], env=env, cwd=ROOT, capture_output=True,
                              text=True, timeout=timeout)

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text(errors="replace")

    def cleanup(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            proc.log_file.close()  # type: ignore[attr-defined]
        for ns in reversed(self.created):  # deleting a namespace deletes its links
            sh("ip", "netns", "del", ns, check=False)
            shutil.rmtree(Path("/etc/netns") / ns, ignore_errors=True)


def _can_make_namespaces() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    probe = f"cosim-probe-{os.getpid()}"
    proc = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True, timeout=20)
    if proc.returncode != 0:
        return f"cannot create network namespaces here (needs root: CAP_NET_ADMIN and CAP_SYS_ADMIN): {proc.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=20)
    return None


_COUNTER = itertools.count()


@pytest.fixture
def hosts(tmp_path: Path) -> Iterator[Hosts]:
    reason = _can_make_namespaces()
    if reason:
        pytest.skip(reason)
    h = Hosts(f"{os.getpid()}-{next(_COUNTER)}", ("master", "robot", "workpiece"), tmp_path)
    try:
        h.build()
        yield h
    finally:
        h.cleanup()


@pytest.fixture(scope="module")
def warm(tmp_path_factory: pytest.TempPathFactory) -> None:
    """Compile the numba kernels once (cached) so no process compiles inside a timeout."""
    out = tmp_path_factory.mktemp("warm")
    subprocess.run([PY, "-m", "cosim.cli", "run", str(ROOT / "scenarios/short.toml"), "--out", str(out), "--quiet",
                    "--set", "scenario.duration_s=0.02"], check=True, capture_output=True, timeout=300)


def service_process(svc: dict[str, Any], argv: list[str]) -> tuple[list[str], dict[str, str]]:
    """What the container runs, on this host: ``cosim``/``python`` of the image are this
    interpreter's, a bind mount's target path in the environment is its source path."""
    cmd = [PY, "-m", "cosim.cli", *argv[1:]] if argv[0] == "cosim" else \
        [PY, *argv[1:]] if argv[0] == "python" else list(argv)
    env = {k: v for k, v in os.environ.items() if k in ("PATH", "HOME", "LANG", "XDG_CACHE_HOME", "NUMBA_CACHE_DIR")}
    env["PYTHONUNBUFFERED"] = "1"
    for key, value in (svc.get("environment") or {}).items():
        for vol in svc.get("volumes") or []:
            if vol["type"] == "bind" and value is not None and value.startswith(vol["target"]):
                value = vol["source"] + value[len(vol["target"]):]
        env[key] = svc.get("_secrets", {}).get(value, value) or ""
    return cmd, env


def wait_healthy(hosts: Hosts, name: str, svc: dict[str, Any], timeout: float) -> float:
    """Run the service's healthcheck in its namespace until it passes, as Docker does."""
    test = svc["healthcheck"]["test"]
    assert test[0] == "CMD"
    cmd, env = service_process(svc, test[1:])
    t0 = time.monotonic()
    while True:
        proc = hosts.procs[name]
        if proc.poll() is not None:
            raise AssertionError(f"{name} exited with {proc.returncode} before it was healthy:\n{hosts.log(name)[-1500:]}")
        if hosts.run(name, cmd, env, timeout=10).returncode == 0:
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout:
            raise AssertionError(f"{name} not healthy within {timeout:g} s:\n{hosts.log(name)[-1500:]}")
        time.sleep(0.2)


ORDER = ("router", "robot", "workpiece", "master")  # depends_on order; stopped in reverse


def compose_up(hosts: Hosts, services: dict[str, Any]) -> None:
    """``docker compose up``: each service once its dependencies meet their conditions."""
    for name in ORDER:
        svc = services[name]
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert cond["condition"] == "service_healthy", (name, dep)
            assert dep in hosts.procs, f"{name} depends on {dep}, which is not started"
        cmd, env = service_process(svc, svc["command"])
        hosts.start(name, cmd, env)
        wait_healthy(hosts, name, svc, timeout=30)


def abort_on_exit(hosts: Hosts, timeout: float) -> int:
    """``--exit-code-from master``: when any service exits, stop the others (SIGTERM, then
    SIGKILL after the grace period) in reverse dependency order; the master's status."""
    deadline = time.monotonic() + timeout
    while all(p.poll() is None for p in hosts.procs.values()):
        if time.monotonic() > deadline:
            raise AssertionError(f"the run did not end within {timeout:g} s:\n{hosts.log('master')[-2000:]}")
        time.sleep(0.05)
    for name in reversed(ORDER):
        proc = hosts.procs[name]
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=STOP_GRACE_S)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
    return hosts.procs["master"].wait(timeout=1)


def in_process(out: Path, *sets: str) -> np.ndarray:
    cmd = [PY, "-m", "cosim.cli", "run", str(ROOT / "scenarios/short.toml"), "--out", str(out), "--quiet"]
    subprocess.run([*cmd, *(x for kv in sets for x in ("--set", kv))], check=True, capture_output=True, timeout=300)
    return np.load(out / "timeseries.npy")


def assert_bit_identical(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype and a.shape == b.shape
    for name in a.dtype.names or ():
        assert np.array_equal(a[name], b[name]), name


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_compose_topology_in_namespaces_equals_the_local_run(mode: str, hosts: Hosts, warm: None,
                                                             tmp_path: Path) -> None:
    run = f"ns{os.getpid()}"
    # peer mode wired as docs/deployment.md says: the workpiece connects to the robot as well
    peer = {"COSIM_NODE_LISTEN": "tcp/0.0.0.0:7448",
            "COSIM_WORKPIECE_CONNECT": "tcp/router:7447,tcp/robot:7448"} if mode == "peer" else {}
    services = resolved_services(COSIM_RUN=run, COSIM_OUT_DIR=str(tmp_path / "runs"), COSIM_MODE=mode, **peer)
    sets = services["master"]["environment"]["COSIM_SET"]  # the compose file's demo default
    assert sets == "cosim.macro_step_s=2e-4"
    assert services["robot"]["environment"]["COSIM_MODE"] == mode
    # the router listens on 0.0.0.0 inside its namespace: its bridge address and loopback, no more
    assert services["router"]["environment"]["COSIM_LISTEN"] == "tcp/0.0.0.0:7447"
    assert hosts.addresses("router") == {"127.0.0.1", hosts.addr["router"]}
    t0 = time.monotonic()
    compose_up(hosts, services)
    code = abort_on_exit(hosts, timeout=180)
    wall = time.monotonic() - t0
    assert code == 0, "\n".join(f"--- {n}:\n{hosts.log(n)[-1500:]}" for n in reversed(ORDER))
    out = tmp_path / "runs" / run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    hosts_seen = {n: summary["participants"][n]["bye"] for n in ("robot", "workpiece")}
    assert all(b is not None and b["rejected"] == 0 for b in hosts_seen.values()), hosts_seen
    assert_bit_identical(np.load(out / "timeseries.npy"), in_process(tmp_path / "local", sets))
    assert recording.check_recording(out / "run.mcap") == run
    print(f"namespace run: {wall:.1f} s from the router's start to the last exit, bit-identical to cosim run")


LONG_SETS = "cosim.macro_step_s=1e-5 cosim.scheme=iterative"  # a long run: the fault lands mid-run
LEASE_S = 3.0  # docker-compose.yml's COSIM_LEASE_S default


@pytest.mark.alone
@pytest.mark.parametrize("fault", ["router-killed", "router-unplugged", "workpiece-hung"])
def test_router_loss_drill(fault: str, hosts: Hosts, warm: None, tmp_path: Path) -> None:
    run = f"drill{os.getpid()}"
    services = resolved_services(COSIM_RUN=run, COSIM_OUT_DIR=str(tmp_path / "runs"), COSIM_SET=LONG_SETS)
    assert float(services["master"]["environment"]["COSIM_LEASE_S"]) == LEASE_S
    out = tmp_path / "runs" / run
    compose_up(hosts, services)
    mcap = out / "run.mcap"
    deadline = time.monotonic() + 60
    while not (mcap.exists() and mcap.stat().st_size > 200_000):  # stepping, results on disk
        assert time.monotonic() < deadline and hosts.procs["master"].poll() is None, hosts.log("master")[-1500:]
        time.sleep(0.05)
    t0, t0_wall = time.monotonic(), time.time()
    if fault == "router-killed":
        os.killpg(hosts.procs["router"].pid, signal.SIGKILL)
    elif fault == "router-unplugged":  # the router's host gone without a word: no FIN, no RST, only silence
        sh("ip", "-n", hosts.ns["router"], "link", "set", "cbr", "down")
    else:  # the control case: the router is fine, one participant hangs
        os.kill(hosts.procs["workpiece"].pid, signal.SIGSTOP)
    code = hosts.procs["master"].wait(timeout=30)
    elapsed = time.monotonic() - t0
    log = hosts.log("master")
    assert code == 1, log[-1500:]
    aborting = next(line for line in log.splitlines() if " master: aborting run " in line)
    reported = datetime.datetime.strptime(aborting[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp() - t0_wall
    assert reported < LEASE_S, f"the master took {reported:.2f} s to report the loss (lease {LEASE_S:g} s)"
    assert elapsed < LEASE_S, f"the master took {elapsed:.2f} s to exit (lease {LEASE_S:g} s)"
    error = [line for line in log.splitlines() if line.startswith("error: ")][-1]
    if fault == "workpiece-hung":
        assert error.startswith("error: workpiece sent no output for step") and "lost" not in error, error
        return
    assert "lost robot, workpiece" in error and "step" in error, error
    # killed: its links close at once (and the master may notice before zenoh has dropped the router)
    assert "no Zenoh router or peer is connected" in error or "does not answer" in error, error
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "aborted" and "lost robot, workpiece" in summary["reason"]
    # the recording up to the loss: a valid, finished MCAP file, every record in it readable
    assert recording.check_recording(mcap) == run
    from mcap.reader import make_reader

    with open(mcap, "rb") as fh:
        assert make_reader(fh).get_summary() is not None  # footer and index written: finished
    steps: dict[str, list[int]] = {"robot": [], "workpiece": []}
    for _s, ch, m in recording.read_messages(mcap):
        if ch.topic.endswith("/results"):
            steps[ch.topic.split("/")[2]] += records.unpack(codec.decode("results", m.data, run))["step"].tolist()
    for got in steps.values():
        assert len(got) > 100 and got == sorted(got)
    ts = np.load(out / "timeseries.npy")
    assert len(ts) > 100 and np.all(np.diff(ts["t_s"]) > 0)
    print(f"{fault}: loss reported after {reported:.2f} s, master exit 1 after {elapsed:.2f} s, "
          f"{sum(map(len, steps.values()))} step records recorded; {error}")


# --- TLS on loopback ----------------------------------------------------------------------------------

def make_certificates(d: Path) -> dict[str, Path]:
    """A CA, a router certificate it signs (SAN 127.0.0.1, localhost, router), and an unrelated CA."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.UTC)

    def name(cn: str) -> x509.Name:
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    def write(path: Path, key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> None:
        path.with_suffix(".pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        path.with_suffix(".key").write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                               serialization.PrivateFormat.PKCS8,
                                                               serialization.NoEncryption()))

    def ca(cn: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder().subject_name(name(cn)).issuer_name(name(cn)).public_key(key.public_key())
                .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
                .not_valid_after(now + datetime.timedelta(days=1))
                .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
                .sign(key, hashes.SHA256()))
        return key, cert

    ca_key, ca_cert = ca("cosim test CA")
    write(d / "ca", ca_key, ca_cert)
    other_key, other_cert = ca("some other CA")
    write(d / "other-ca", other_key, other_cert)
    key = ec.generate_private_key(ec.SECP256R1())
    san = x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1")), x509.DNSName("localhost"),
                                       x509.DNSName("router")])
    cert = (x509.CertificateBuilder().subject_name(name("router")).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(san, critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    write(d / "router", key, cert)
    return {"ca": d / "ca.pem", "other": d / "other-ca.pem", "cert": d / "router.pem", "key": d / "router.key"}


def test_tls_run_on_loopback(warm: None, tmp_path: Path) -> None:
    certs = make_certificates(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    base = {k: v for k, v in os.environ.items() if not k.startswith("COSIM_") or k == "COSIM_KEY_FILE"}
    door = {"COSIM_ZENOH_AUTH": "1", "COSIM_SEAL": "0"}  # as deploy/compose.tls.yml: TLS and the door, no seal
    node_env = {**base, **door, "PYTHONUNBUFFERED": "1", "COSIM_RUN": "tls", "COSIM_MODE": "client",
                "COSIM_CONNECT": endpoint, "COSIM_TLS_CA": str(certs["ca"])}
    router_env = {**base, **door, "COSIM_LISTEN": endpoint, "COSIM_TLS_CA": str(certs["ca"]),
                  "COSIM_TLS_CERT": str(certs["cert"]), "COSIM_TLS_KEY": str(certs["key"])}
    sets = ("cosim.scheme=jacobi", "cosim.macro_step_s=5e-4")
    out = tmp_path / "out"
    master_cmd = [PY, "-m", "cosim.cli", "master", str(ROOT / "scenarios/short.toml"), "--out", str(out), "--quiet",
                  *(x for kv in sets for x in ("--set", kv))]
    commands = {"router": ([PY, "-m", "cosim.cli", "router"], router_env),
                "robot": ([PY, "-m", "cosim.cli", "robot"], node_env),
                "workpiece": ([PY, "-m", "cosim.cli", "workpiece"], node_env),
                "master": (master_cmd, node_env)}
    procs: dict[str, subprocess.Popen[bytes]] = {}
    try:
        for name, (cmd, env) in commands.items():
            procs[name] = subprocess.Popen(cmd, env=env, stdout=open(tmp_path / f"{name}.log", "wb"),  # noqa: SIM115
                                           stderr=subprocess.STDOUT, start_new_session=True)
        assert procs["master"].wait(timeout=120) == 0, (tmp_path / "master.log").read_text()[-2000:]
        for name in ("robot", "workpiece"):
            assert procs[name].wait(timeout=20) == 0
        assert_bit_identical(np.load(out / "timeseries.npy"), in_process(tmp_path / "local", *sets))
        summary = json.loads((out / "summary.json").read_text())
        assert summary["authenticated"] and summary["sealed"] is False and not summary["attacked"]
        # a client that trusts another CA does not get in
        import zenoh

        from cosim.transport import process_config

        os.environ["COSIM_TLS_CA"] = str(certs["other"])
        try:
            session = zenoh.open(process_config("peer", None, [endpoint]))
        finally:
            del os.environ["COSIM_TLS_CA"]
        try:
            time.sleep(2.0)
            assert list(session.info.routers_zid()) == []
        finally:
            session.close()
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
            if proc.stdout:
                proc.stdout.close()


def _listening_ports(pid: int) -> set[int]:
    """TCP ports process ``pid`` listens on (its sockets in /proc/net/tcp*, state LISTEN)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        with contextlib.suppress(OSError):
            target = os.readlink(fd)
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
    ports = set()
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/{pid}/net/{table}").read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:
                ports.add(int(f[1].rsplit(":", 1)[1], 16))
    return ports


def test_launch_over_tls_listens_on_tls_only(warm: None, tmp_path: Path) -> None:
    """With a certificate in COSIM_TLS_*, `cosim launch` wires its three processes over TLS, as a
    run across hosts would be: every port they listen on is a tls/ endpoint of theirs, and the
    run is the in-process one, bit for bit (the seal off: TLS, the door and a key of its own)."""
    certs = make_certificates(tmp_path)
    env = {k: v for k, v in os.environ.items() if not k.startswith("COSIM_")}
    env |= {"COSIM_TLS_CA": str(certs["ca"]), "COSIM_TLS_CERT": str(certs["cert"]), "COSIM_TLS_KEY": str(certs["key"]),
            "PYTHONUNBUFFERED": "1"}
    sets = ("cosim.scheme=jacobi", "cosim.macro_step_s=5e-4", "scenario.duration_s=0.3")
    out = tmp_path / "out"
    cmd = [PY, "-m", "cosim.cli", "launch", str(ROOT / "scenarios/short.toml"), "--out", str(out), "--quiet",
           *(x for kv in sets for x in ("--set", kv))]
    launch = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    seen: dict[int, tuple[set[int], set[int]]] = {}  # child pid -> (ports it listens on, its tls/ ports)
    try:
        deadline = time.monotonic() + 120
        while launch.poll() is None and time.monotonic() < deadline:
            for stat in Path("/proc").glob("[0-9]*/stat"):
                with contextlib.suppress(OSError, ValueError, IndexError):
                    pid = int(stat.parent.name)
                    if int(stat.read_text().rsplit(")", 1)[1].split()[1]) != launch.pid:
                        continue
                    # NUL-separated from an exec, one line from a fork's title (cosim.tools.forked)
                    argv = (stat.parent / "cmdline").read_bytes().replace(b"\0", b" ").split()
                    tls = {int(a.decode().rsplit(":", 1)[1]) for a in argv if a.startswith(b"tls/")}
                    ports = _listening_ports(pid)
                    if ports:
                        seen[pid] = (ports, tls)
            time.sleep(0.05)
        text = launch.communicate(timeout=30)[0].decode()
    finally:
        if launch.poll() is None:
            os.killpg(launch.pid, signal.SIGKILL)
            launch.wait(timeout=10)
    assert launch.returncode == 0, text[-2000:]
    assert " on tls/127.0.0.1:" in text, text
    assert len(seen) >= 3, seen  # master, robot and workpiece, each seen listening
    for pid, (ports, tls) in seen.items():
        assert tls and ports <= tls, f"pid {pid} listens on {sorted(ports)}, its tls/ endpoints are {sorted(tls)}"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["authenticated"] and summary["sealed"] is False
    assert_bit_identical(np.load(out / "timeseries.npy"), in_process(tmp_path / "local", *sets))


def test_mutual_tls_lets_in_only_a_node_with_a_certificate(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import zenoh

    from cosim.transport import process_config

    certs = make_certificates(tmp_path)
    endpoint = f"tls/127.0.0.1:{free_port()}"
    own = {"COSIM_TLS_CA": str(certs["ca"]), "COSIM_TLS_CERT": str(certs["cert"]), "COSIM_TLS_KEY": str(certs["key"]),
           "COSIM_TLS_MTLS": "1"}

    def open_with(env: dict[str, str], mode: str, listen: list[str] | None, connect: list[str] | None) -> Any:
        for key in own:
            monkeypatch.delenv(key, raising=False)
        for key, value in env.items():
            monkeypatch.setenv(key, value)
        return zenoh.open(process_config(mode, listen, connect, hub=listen is not None))

    router = open_with(own, "router", [endpoint], None)
    sessions = [router]
    try:
        # the router's certificate doubles as the node's (its key usage allows client auth)
        with_cert = open_with(own, "peer", None, [endpoint])
        without = open_with({"COSIM_TLS_CA": str(certs["ca"])}, "peer", None, [endpoint])
        sessions += [with_cert, without]
        deadline = time.monotonic() + 5
        while not list(with_cert.info.routers_zid()) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(list(with_cert.info.routers_zid())) == 1
        time.sleep(1.0)
        assert list(without.info.routers_zid()) == []
    finally:
        for session in reversed(sessions):
            session.close()


# --- settings errors -------------------------------------------------------------------------------------

@pytest.mark.parametrize(("command", "env", "expected"), [
    (["robot"], {"COSIM_LEASE_S": "soon"}, "COSIM_LEASE_S = 'soon': expected seconds"),
    (["workpiece"], {"COSIM_MODE": "broker"}, "COSIM_MODE = 'broker': expected peer or client"),
    (["robot"], {"COSIM_CONNECT": "router:7447"}, "COSIM_CONNECT = 'router:7447': expected a Zenoh endpoint"),
    (["robot"], {"COSIM_CONNECT": "tls/router:7447"}, "COSIM_TLS_CA unset"),
    (["robot"], {"COSIM_TLS_CA": "/nonexistent/ca.pem"}, "COSIM_TLS_CA = '/nonexistent/ca.pem': expected a readable"),
    (["router"], {"COSIM_LISTEN": "tls/0.0.0.0:7447"}, "COSIM_TLS_CERT/COSIM_TLS_KEY unset"),
    (["router"], {"COSIM_TLS_MTLS": "maybe"}, "COSIM_TLS_MTLS = 'maybe'"),
    (["workpiece"], {"COSIM_LOWLATENCY": "fast"}, "COSIM_LOWLATENCY = 'fast': expected 1 or 0"),
    (["master", "--out", "x"], {}, "a scenario file (argument or COSIM_SCENARIO) is required"),
    (["master"], {"COSIM_SCENARIO": "scenarios/short.toml", "COSIM_OUT": "x", "COSIM_SET": "cosim.scheme='x"},
     "COSIM_SET = "),
])
def test_bad_settings_are_one_line_exit_2(command: list[str], env: dict[str, str], expected: str,
                                          tmp_path: Path) -> None:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("COSIM_")}
    proc = subprocess.run([PY, "-m", "cosim.cli", *command], env={**clean, **env}, capture_output=True, text=True,
                          timeout=60, cwd=ROOT if "COSIM_SCENARIO" in env else tmp_path)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and expected in lines[0], proc.stderr


def test_lease_and_tls_settings_reach_zenoh(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from cosim.transport import process_config

    certs = make_certificates(tmp_path)
    monkeypatch.setenv("COSIM_LEASE_S", "1.5")
    monkeypatch.setenv("COSIM_TLS_CA", str(certs["ca"]))
    monkeypatch.setenv("COSIM_TLS_CERT", str(certs["cert"]))
    monkeypatch.setenv("COSIM_TLS_KEY", str(certs["key"]))
    monkeypatch.setenv("COSIM_TLS_MTLS", "1")
    conf = json.loads(str(process_config("client", None, ["tls/router:7447"])))
    link = conf["transport"]["link"]
    assert link["tx"]["lease"] == 1500
    assert link["tls"]["root_ca_certificate"] == str(certs["ca"]) and link["tls"]["enable_mtls"] is True
    assert link["tls"]["connect_certificate"] == str(certs["cert"])
    assert conf["mode"] == "client" and conf["scouting"]["multicast"]["enabled"] is False


def test_health_checks(tmp_path: Path) -> None:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("COSIM_")}
    port = free_port()
    down = subprocess.run([PY, "-m", "cosim.health", "listening"], env={**clean, "COSIM_LISTEN": f"tcp/0.0.0.0:{port}"},
                          capture_output=True, text=True, timeout=30)
    assert down.returncode == 1 and f"127.0.0.1:{port}" in down.stderr
    alone = subprocess.run([PY, "-m", "cosim.health", "connected"], env={**clean, "COSIM_CONNECT": f"tcp/h:{port}"},
                           capture_output=True, text=True, timeout=30)
    assert alone.returncode == 1 and "no established connection" in alone.stderr
