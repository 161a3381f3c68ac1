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


# The modules that take longest (seconds on the 2-core VM, serial, 2026-12-17), first: with two
# workers taking a module each at a time (pyproject's addopts), the run ends when the last module
# does, so the long ones go out while there is still other work to pair them with.
LONGEST_FIRST = ("test_deploy", "test_distributed", "test_recording", "test_interrupts", "test_trust", "test_report",
                 "test_cosim", "test_liveview", "test_damaged", "test_mistakes", "test_fmu")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.module.__name__ if item.module else "", len(rank)))
