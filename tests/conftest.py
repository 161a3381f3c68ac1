"""Every run the tests start is an authenticated one (cosim.auth): one run key for the session,
in a private file that every process the tests start finds in COSIM_KEY_FILE."""

from __future__ import annotations

import os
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
