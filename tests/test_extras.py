"""The optional dependencies (pyproject extras view, report, export, fmu): `pip install .` and the node
image leave them out, so `cosim launch` and its recording must run without them, and a command
that needs one says which extra to install (one line, exit 2)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from cosim import extras
from cosim.tools import cli, recording

ROOT = Path(__file__).resolve().parents[1]
OPTIONAL = (*extras.EXTRAS, "scipy")

# installed in every process of the run (PYTHONPATH), as if the optional packages were not there
BLOCKER = f"""
import sys

class _NotInstalled:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {OPTIONAL!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}")
        return None

sys.meta_path.insert(0, _NotInstalled())
"""


def test_the_dependencies_leave_out_the_extras() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = {dep.split(">")[0].split("=")[0].strip() for dep in project["dependencies"]}
    assert not names & {"rerun-sdk", "matplotlib", "pyarrow", "scipy"}, names
    assert set(project["optional-dependencies"]) >= {"view", "report", "export", "all", "test"}
    assert "cosim-milling[all]" in project["optional-dependencies"]["test"]


def test_launch_records_without_the_extras(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(BLOCKER)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(site), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "cosim.cli", "launch", str(ROOT / "scenarios/short.toml"), "--out",
                           str(out), "--quiet", "--set", "cosim.macro_step_s=2e-4", "--set", "scenario.duration_s=0.01"],
                          capture_output=True, text=True, timeout=180, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert json.loads((out / "summary.json").read_text())["status"] == "ok"
    assert recording.check_recording(out / "run.mcap")
    probe = subprocess.run([sys.executable, "-c", "import matplotlib"], capture_output=True, text=True, env=env, timeout=60)
    assert probe.returncode != 0  # the blocker did block


@pytest.mark.parametrize("argv, extra", [
    (["report", "DIR"], "report"),
    (["export", "run.mcap", "--csv", "out"], "export"),
    (["replay", "run.mcap", "--rerun", "save", "v.rrd"], "view"),
    (["run", str(ROOT / "scenarios/short.toml"), "--out", "o", "--set", "robot.fmu=x.fmu"], "fmu"),
])
def test_a_command_without_its_extra_is_one_line_exit_2(argv: list[str], extra: str, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    real = extras.importlib.util.find_spec
    monkeypatch.setattr(extras.importlib.util, "find_spec",
                        lambda name, *a: None if name in extras.EXTRAS else real(name, *a))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "DIR").mkdir()
    (tmp_path / "x.fmu").write_bytes(b"")
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"pip install 'cosim-milling[{extra}]'" in err, err
