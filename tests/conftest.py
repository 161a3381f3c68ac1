"""Every run the tests start is an authenticated one (cosim.auth): one run key for the session,
in a private file that every process the tests start finds in COSIM_KEY_FILE."""

from __future__ import annotations

import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from cosim import auth


@pytest.fixture(scope="session", autouse=True)
def run_key(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    path = tmp_path_factory.mktemp("key") / "run.key"
    auth.write(path, auth.new_key())
    before = os.environ.get("COSIM_KEY_FILE")
    os.environ["COSIM_KEY_FILE"] = str(path)
    yield path
    if before is None:
        os.environ.pop("COSIM_KEY_FILE", None)
    else:
        os.environ["COSIM_KEY_FILE"] = before


_lock_dir: Path | None = None  # made by the controlling process (not an xdist worker), removed at its end


def pytest_configure(config: pytest.Config) -> None:
    # One lock file for the controller and its xdist workers (they inherit the environment).
    global _lock_dir
    if not hasattr(config, "workerinput") and "COSIM_TEST_LOCK" not in os.environ:
        _lock_dir = Path(tempfile.mkdtemp(prefix="cosim-tests-"))
        os.environ["COSIM_TEST_LOCK"] = str(_lock_dir / "cores.lock")


def pytest_unconfigure(config: pytest.Config) -> None:
    global _lock_dir
    if _lock_dir is not None:  # the workers are gone by now
        os.environ.pop("COSIM_TEST_LOCK", None)
        shutil.rmtree(_lock_dir, ignore_errors=True)
        _lock_dir = None


@pytest.fixture(autouse=True)
def share_the_cores(request: pytest.FixtureRequest) -> Iterator[None]:
    """Two workers run two tests at once (pyproject's addopts), except a test marked ``alone``:
    it checks what a run does in time (a process started mid-run, a recorder that keeps up, a
    loss seen within 2 s), and beside another test's processes on two cores it measured the
    other test instead (seen: a twin that took 15 s to start, after the run it was to join had
    ended). So every test holds a shared lock on one file, and an ``alone`` one the exclusive lock;
    a second file, held while a lock is taken, lets a waiting ``alone`` test in before the shared
    holders that come after it (else the other worker's next tests could keep it out to the end)."""
    path = os.environ["COSIM_TEST_LOCK"]
    alone = request.node.get_closest_marker("alone") is not None
    with open(path + ".turn", "a") as turn, open(path, "a") as cores:
        fcntl.flock(turn, fcntl.LOCK_EX)
        fcntl.flock(cores, fcntl.LOCK_EX if alone else fcntl.LOCK_SH)
        fcntl.flock(turn, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(cores, fcntl.LOCK_UN)
