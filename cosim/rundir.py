"""Run directories: what every run writes besides its time series."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from cosim.scenario import Scenario


def write_json(path: Path, data: dict[str, Any]) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")


def write_run_dir(out: Path, sc: Scenario) -> None:
    """Record what ran: the scenario file as given and the validated values used (overrides in)."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "scenario.toml").write_text(sc.text, encoding="utf-8")
    write_json(out / "scenario.json", sc.data)
