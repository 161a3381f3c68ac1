"""Scenario loading and validation: every user mistake ends with exit code 2 and one line on stderr.

Errors are raised while loading, before any computation, so none of these tests runs a simulation.
Two routes reach the same validation: a modified copy of ``scenarios/short.toml`` written to a
temporary file, and ``--set section.key=value`` overrides on the command line.
"""

from __future__ import annotations

import copy
import math
import re
import subprocess
import sys
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from cosim import scenario
from cosim.cli import main
from cosim.scenario import Scenario, ScenarioError

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"
SHORT = ROOT / "scenarios" / "short.toml"
SHORT_TEXT = SHORT.read_text(encoding="utf-8")
SHORT_RAW: dict[str, Any] = tomllib.loads(SHORT_TEXT)

DELETE = object()  # marker: remove the key (or the whole section) instead of setting it


# --- a tiny TOML emitter for nested dicts of str / int / float / bool / list -------------------

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")


def _toml_key(key: str) -> str:
    return key if _BARE_KEY.fullmatch(key) else _toml_str(key)


def _toml_str(text: str) -> str:
    out = []
    for ch in text:
        if ch in '"\\':
            out.append("\\" + ch)
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):  # before int: bool is an int subclass
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)  # e.g. 1e-05, 2.0: valid TOML floats
    if isinstance(value, str):
        return _toml_str(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot emit {type(value).__name__} as TOML")


def dumps(data: dict[str, Any], prefix: str = "") -> str:
    """TOML text for ``data``: plain values first, then each sub-dict as a [table]."""
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        if isinstance(v, dict):
            name = f"{prefix}.{_toml_key(k)}" if prefix else _toml_key(k)
            text += f"\n[{name}]\n" + dumps(v, name)
    return text


def modified(changes: dict[str, Any]) -> dict[str, Any]:
    """A copy of short.toml's raw data with ``{"section.key": value}`` (or ``"section"``) changed."""
    raw = copy.deepcopy(SHORT_RAW)
    for dotted, value in changes.items():
        section, _, key = dotted.partition(".")
        if not key:
            if value is DELETE:
                del raw[section]
            else:
                raw[section] = value
        elif value is DELETE:
            del raw[section][key]
        else:
            raw.setdefault(section, {})[key] = value
    return raw


def text_edit(old: str, new: str, count: int = 1) -> str:
    """short.toml's text with the first ``count`` occurrences of ``old`` replaced (``old`` must occur)."""
    assert old in SHORT_TEXT, old
    return SHORT_TEXT.replace(old, new, count)


def write(tmp_path: Path, content: str | dict[str, Any], name: str = "case.toml") -> Path:
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else dumps(content), encoding="utf-8")
    return path


# --- checking the one-line error ------------------------------------------------------------------


def assert_user_error(rc: int, out: str, err: str, needles: tuple[str, ...], *, nocase: bool = False) -> str:
    """Exit code 2, nothing on stdout, exactly one ``error: ...`` line on stderr containing every needle."""
    assert rc == 2, (rc, out, err)
    assert "Traceback" not in err
    lines = err.splitlines()
    assert len(lines) == 1, err
    line = lines[0]
    assert line.startswith("error: "), line
    assert err.endswith("\n")
    assert out == ""
    hay = line.lower() if nocase else line
    for needle in needles:
        assert (needle.lower() if nocase else needle) in hay, f"{needle!r} not in {line!r}"
    return line


def run_cli(capsys: pytest.CaptureFixture[str], argv: list[str]) -> tuple[int, str, str]:
    rc = main(argv)
    captured = capsys.readouterr()
    return rc, captured.out, captured.err


def mono(path: Path | str, out: Path, *sets: str) -> list[str]:
    argv = ["mono", str(path), "--out", str(out), "--quiet"]
    for item in sets:
        argv += ["--set", item]
    return argv


# --- route (a): a modified copy of short.toml in a file --------------------------------------------

# id -> (file content: changes to the raw data, or edited text; needles the one line must contain)
FILE_CASES: dict[str, tuple[dict[str, Any] | Callable[[], str], tuple[str, ...]]] = {
    "unknown-key": ({"robot.nosuchkey": 1}, ("robot.nosuchkey = 1", "known key")),
    "unknown-key-string": ({"cutting.colour": "red"}, ("cutting.colour = 'red'",)),
    "unknown-section": ({"bogus": {"x": 1}}, ("bogus", "known section")),
    "missing-key": ({"robot.mass_kg": DELETE}, ("robot.mass_kg", "missing key")),
    "missing-key-tool-flutes": ({"tool.flutes": DELETE}, ("tool.flutes", "missing key")),
    "missing-section": ({"workpiece": DELETE}, ("[workpiece]", "missing section")),
    "section-not-a-table": ({"cosim": 5}, ("cosim = 5", "table")),
    "string-for-number": ({"robot.mass_kg": "heavy"}, ("robot.mass_kg = 'heavy'", "a number")),
    "float-for-flutes": ({"tool.flutes": 2.0}, ("tool.flutes = 2.0", "an integer")),
    "bool-for-number": ({"cutting.spindle_speed_rpm": True}, ("cutting.spindle_speed_rpm = True", "a number")),
    "bool-for-int": ({"tool.slices": False}, ("tool.slices = False", "an integer")),
    "string-for-vec3": ({"robot.stiffness_N_mm": "stiff"}, ("robot.stiffness_N_mm = 'stiff'", "3 numbers")),
    "string-in-vec3": ({"robot.damping_ratio": [0.2, "x", 0.2]}, ("robot.damping_ratio[1] = 'x'", "a number")),
    "zero-robot-mass": ({"robot.mass_kg": 0}, ("robot.mass_kg = 0", "(0, 100000] kg")),
    "zero-float-tool-mass": ({"tool.mass_kg": 0.0}, ("tool.mass_kg = 0.0", "(0, 1000] kg")),
    "negative-tool-stiffness-entry": (
        {"tool.stiffness_N_mm": [3613.0, -1.0, 69376.0]},
        ("tool.stiffness_N_mm[1] = -1.0", "(0, 1e+08] N/mm"),
    ),
    "negative-spindle-speed": ({"cutting.spindle_speed_rpm": -1}, ("cutting.spindle_speed_rpm = -1", "[1, 200000] rpm")),
    "zero-slices": ({"tool.slices": 0}, ("tool.slices = 0", "an integer in [1, 1000]")),
    "negative-cutting-coefficient": ({"cutting.Ktc_MPa": -1.0}, ("cutting.Ktc_MPa = -1.0", "[0, 100000] MPa")),
    "axial-depth-beyond-flute-length": (
        {"cutting.axial_depth_mm": 30.0},
        ("cutting.axial_depth_mm = 30.0", "tool.flute_length_mm = 22.0"),
    ),
    "radial-depth-beyond-diameter": (
        {"cutting.radial_depth_mm": 12.0},
        ("cutting.radial_depth_mm = 12.0", "tool.diameter_mm = 10.0"),
    ),
    "macro-not-multiple-of-micro": (
        {"cosim.macro_step_s": 1.5e-5},
        ("cosim.macro_step_s = 1.5e-05", "whole multiple", "scenario.micro_step_s"),
    ),
    "macro-below-micro": ({"cosim.macro_step_s": 0.5e-5}, ("cosim.macro_step_s = 5e-06", "whole multiple")),
    "nan-emitted": ({"robot.mass_kg": math.nan}, ("robot.mass_kg = nan", "finite")),
    "nan-text-edit": (lambda: text_edit("feed_per_tooth_mm = 0.13", "feed_per_tooth_mm = nan"),
                      ("cutting.feed_per_tooth_mm = nan", "finite")),
    "inf-emitted": ({"cutting.spindle_speed_rpm": math.inf}, ("cutting.spindle_speed_rpm = inf", "finite")),
    "inf-text-edit": (lambda: text_edit("duration_s = 0.45", "duration_s = inf"),
                      ("scenario.duration_s = inf", "finite")),
    "minus-inf-unbounded-key": ({"trajectory.start_x_mm": -math.inf}, ("trajectory.start_x_mm = -inf", "finite")),
    "nan-in-vec3": ({"workpiece.stiffness_N_mm": [5658.0, math.nan, 37259.0]},
                    ("workpiece.stiffness_N_mm[1] = nan", "finite")),
    "vec3-with-2-entries": (
        {"robot.stiffness_N_mm": [301.0, 1932.0]},
        ("robot.stiffness_N_mm = [301.0, 1932.0]", "3 numbers"),
    ),
    "vec3-with-4-entries": (
        {"tool.damping_ratio": [0.05, 0.05, 0.05, 0.05]},
        ("tool.damping_ratio = [0.05, 0.05, 0.05, 0.05]", "3 numbers"),
    ),
    "pitch-not-summing-to-360": ({"tool.pitch_deg": [170.0, 180.0]}, ("tool.pitch_deg = [170.0, 180.0]", "360")),
    "pitch-count-above-flutes": (
        {"tool.pitch_deg": [120.0, 120.0, 120.0]},
        ("tool.pitch_deg = [120.0, 120.0, 120.0]", "2 angles", "tool.flutes"),
    ),
    "flutes-above-pitch-count": ({"tool.flutes": 3}, ("tool.pitch_deg = [170.0, 190.0]", "3 angles", "tool.flutes")),
    "bad-cutting-mode": ({"cutting.mode": "sideways"}, ("cutting.mode = 'sideways'", "'up', 'down'")),
    "bad-cosim-scheme": ({"cosim.scheme": "magic"}, ("cosim.scheme = 'magic'", "'jacobi'")),
    "damping-ratio-one": ({"robot.damping_ratio": [0.2, 1.0, 0.2]}, ("robot.damping_ratio[1] = 1.0", "[0, 1)")),
    "damping-ratio-above-one": (
        {"workpiece.damping_ratio": [1.5, 0.05, 0.05]},
        ("workpiece.damping_ratio[0] = 1.5", "[0, 1)"),
    ),
    "negative-damping-ratio": ({"tool.damping_ratio": [0.05, 0.05, -0.1]}, ("tool.damping_ratio[2] = -0.1", "[0, 1)")),
    "helix-angle-90": ({"tool.helix_deg": 90.0}, ("tool.helix_deg = 90.0", "[0, 90)")),
    "runout-beyond-radius": ({"tool.runout_offset_um": 5000.0}, ("tool.runout_offset_um = 5000.0", "radius")),
    "duration-below-micro-step": ({"scenario.duration_s": 1e-6}, ("scenario.duration_s = 1e-06", "micro step")),
    "invalid-toml-syntax": (lambda: text_edit("mass_kg = 1000.0", "mass_kg = = 1000.0"),
                            ("case.toml", "not valid TOML", "line 10")),
    "invalid-toml-unclosed-table": (lambda: text_edit("[cosim]", "[cosim"), ("case.toml", "not valid TOML")),
    "invalid-toml-duplicate-key": (lambda: text_edit("slices = 14", "slices = 14\nslices = 15"),
                                   ("case.toml", "not valid TOML")),
}


@pytest.mark.parametrize(("content", "needles"), list(FILE_CASES.values()), ids=list(FILE_CASES))
def test_file_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: Any, needles: tuple[str, ...]) -> None:
    path = write(tmp_path, content() if callable(content) else modified(content))
    out_dir = tmp_path / "out"
    rc, out, err = run_cli(capsys, mono(path, out_dir))
    line = assert_user_error(rc, out, err, needles)
    assert str(path) in line  # the message says which file
    assert not out_dir.exists()  # rejected before anything ran or was written


def test_file_not_found(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "nope.toml"
    rc, out, err = run_cli(capsys, mono(missing, tmp_path / "out"))
    assert_user_error(rc, out, err, (str(missing), "not found"))


def test_scenario_is_a_directory(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_cli(capsys, mono(tmp_path, tmp_path / "out"))
    assert_user_error(rc, out, err, (str(tmp_path), "cannot read"))


def test_file_not_utf8(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(SHORT_TEXT.replace('"Al6082"', '"Al6082 \xe9"').encode("latin-1"))
    rc, out, err = run_cli(capsys, mono(path, tmp_path / "out"))
    assert_user_error(rc, out, err, (str(path), "cannot read"))


# --- route (b): --set overrides on the command line ------------------------------------------------

# id -> (--set items applied to the valid short.toml; needles the one line must contain)
SET_CASES: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "negative-robot-mass": (("robot.mass_kg=-5",), ("robot.mass_kg = -5", "(0, 100000] kg")),
    "zero-robot-mass": (("robot.mass_kg=0",), ("robot.mass_kg = 0", "(0, 100000] kg")),
    "macro-not-multiple-of-micro": (("cosim.macro_step_s=1.5e-5",), ("cosim.macro_step_s = 1.5e-05", "whole multiple")),
    "micro-makes-macro-invalid": (("scenario.micro_step_s=3e-5",), ("cosim.macro_step_s = 1e-05", "whole multiple")),
    "bad-cutting-mode": (("cutting.mode=sideways",), ("cutting.mode = 'sideways'", "'up', 'down'")),
    "bad-cutting-mode-quoted": (('cutting.mode="sideways"',), ("cutting.mode = 'sideways'",)),
    "unknown-key": (("robot.nosuchkey=1",), ("robot.nosuchkey", "1", "known key")),
    "unknown-section": (("nosection.mass_kg=1",), ("nosection", "known section")),
    "bad-format-no-equals": (("badformat",), ("badformat", "section.key=value")),
    "bad-format-no-dot": (("mass_kg=5",), ("mass_kg=5", "section.key=value")),
    "string-for-number": (("robot.mass_kg=heavy",), ("robot.mass_kg = 'heavy'", "a number")),
    "empty-value": (("robot.mass_kg=",), ("robot.mass_kg = ''", "a number")),
    "float-for-flutes": (("tool.flutes=2.5",), ("tool.flutes = 2.5", "an integer")),
    "bool-for-number": (("cutting.spindle_speed_rpm=true",), ("cutting.spindle_speed_rpm = True", "a number")),
    "nan": (("robot.mass_kg=nan",), ("robot.mass_kg = nan", "finite")),
    "inf": (("cutting.spindle_speed_rpm=inf",), ("cutting.spindle_speed_rpm = inf", "finite")),
    "negative-stiffness-entry": (
        ("tool.stiffness_N_mm=[3613.0, -3613.0, 69376.0]",),
        ("tool.stiffness_N_mm[1] = -3613.0", "(0, 1e+08] N/mm"),
    ),
    "vec3-with-2-entries": (("robot.stiffness_N_mm=[301.0, 1932.0]",), ("robot.stiffness_N_mm = [301.0, 1932.0]",)),
    "pitch-not-summing-to-360": (("tool.pitch_deg=[180.0, 170.0]",), ("tool.pitch_deg = [180.0, 170.0]", "360")),
    "pitch-count-not-flutes": (("tool.flutes=3",), ("tool.pitch_deg = [170.0, 190.0]", "3 angles")),
    "axial-depth-beyond-flute-length": (("cutting.axial_depth_mm=25",), ("cutting.axial_depth_mm = 25.0", "22.0")),
    "flute-length-below-axial-depth": (("tool.flute_length_mm=1.5",), ("cutting.axial_depth_mm = 2.0", "1.5")),
    "radial-depth-beyond-diameter": (("cutting.radial_depth_mm=10.5",), ("cutting.radial_depth_mm = 10.5", "10.0")),
    "damping-ratio-one": (("robot.damping_ratio=[0.2, 0.2, 1.0]",), ("robot.damping_ratio[2] = 1.0", "[0, 1)")),
    "last-of-several-is-bad": (
        ("robot.mass_kg=500", "tool.flutes=3", "tool.pitch_deg=[120.0, 120.0, 120.0]", "cutting.mode=sideways"),
        ("cutting.mode = 'sideways'",),
    ),
}


@pytest.mark.parametrize(("sets", "needles"), list(SET_CASES.values()), ids=list(SET_CASES))
def test_set_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], sets: tuple[str, ...],
                   needles: tuple[str, ...]) -> None:
    out_dir = tmp_path / "out"
    rc, out, err = run_cli(capsys, mono(SHORT, out_dir, *sets))
    assert_user_error(rc, out, err, needles)
    assert not out_dir.exists()


def test_set_error_in_forces_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    csv = tmp_path / "f.csv"
    rc, out, err = run_cli(capsys, ["forces", str(SHORT), "--csv", str(csv), "--quiet", "--set", "robot.mass_kg=-5"])
    assert_user_error(rc, out, err, ("robot.mass_kg = -5",))
    assert not csv.exists()


def test_set_on_top_of_bad_file_still_reports_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, modified({"cutting.mode": "sideways"}))
    rc, out, err = run_cli(capsys, mono(path, tmp_path / "out", "robot.mass_kg=500"))
    assert_user_error(rc, out, err, ("cutting.mode = 'sideways'",))


def test_set_can_repair_a_bad_file(tmp_path: Path) -> None:
    """Overrides are applied before validation, so a --set can fix what the file gets wrong."""
    path = write(tmp_path, modified({"cutting.mode": "sideways", "robot.mass_kg": DELETE}))
    sc = scenario.load(path, ["cutting.mode=down", "robot.mass_kg=750"])
    assert sc["cutting"]["mode"] == "down"
    assert sc["robot"]["mass_kg"] == 750.0


# --- argparse errors go the same way ----------------------------------------------------------------

ARGPARSE_CASES: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "no-command": ([], ("required", "command")),
    "unknown-command": (["sideways"], ("invalid choice", "'sideways'")),
    "mono-without-out": (["mono", str(SHORT)], ("--out", "required")),
    "unknown-option": (["mono", str(SHORT), "--out", "x", "--bogus"], ("--bogus",)),
    "set-without-value": (["mono", str(SHORT), "--out", "x", "--set"], ("--set", "expected one argument")),
    "forces-bad-revolutions": (["forces", str(SHORT), "--csv", "x.csv", "--revolutions", "many"], ("'many'",)),
}


@pytest.mark.parametrize(("argv", "needles"), list(ARGPARSE_CASES.values()), ids=list(ARGPARSE_CASES))
def test_argparse_error(capsys: pytest.CaptureFixture[str], argv: list[str], needles: tuple[str, ...]) -> None:
    rc, out, err = run_cli(capsys, argv)
    assert_user_error(rc, out, err, needles)


# --- a real process: exit code and stderr as a user sees them ---------------------------------------


SUBPROCESS_CASES: dict[str, tuple[str, tuple[str, ...], tuple[str, ...]]] = {
    # id -> (file content: "short" / "bad-toml" / "missing"; --set items; needles)
    "set-negative-mass": ("short", ("robot.mass_kg=-5",), ("robot.mass_kg = -5",)),
    "invalid-toml": ("bad-toml", (), ("not valid TOML",)),
    "file-not-found": ("missing", (), ("nope.toml", "not found")),
}


@pytest.mark.parametrize(("kind", "sets", "needles"), list(SUBPROCESS_CASES.values()), ids=list(SUBPROCESS_CASES))
def test_subprocess_error(tmp_path: Path, kind: str, sets: tuple[str, ...], needles: tuple[str, ...]) -> None:
    if kind == "short":
        path = SHORT
    elif kind == "bad-toml":
        path = write(tmp_path, text_edit("[tool]", "[tool"))
    else:
        path = tmp_path / "nope.toml"
    argv = [sys.executable, "-m", "cosim.cli", *mono(path, tmp_path / "out", *sets)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=ROOT, check=False)
    assert_user_error(proc.returncode, proc.stdout, proc.stderr, needles)
    assert not (tmp_path / "out").exists()


# --- positive checks ---------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [PAPER, SHORT], ids=["paper", "short"])
def test_shipped_scenarios_load(path: Path) -> None:
    sc = scenario.load(path)
    assert isinstance(sc, Scenario)
    assert sc.name == path.stem
    assert sc.source == str(path)
    assert sc.text == path.read_text(encoding="utf-8")
    assert sc.overrides == []
    assert set(sc.data) == set(scenario.SPEC) | {scenario.CONNECTIONS}
    for section, fields in scenario.SPEC.items():
        assert set(sc[section]) == set(fields), section
    assert sc.micro_step == 1e-5
    assert sc.n_steps == round(sc.duration / sc.micro_step)


def test_short_scenario_values() -> None:
    sc = scenario.load(SHORT)
    assert sc.duration == 0.45
    assert sc.n_steps == 45000
    assert sc["tool"]["flutes"] == 2 and isinstance(sc["tool"]["flutes"], int)
    assert sc["robot"]["stiffness_N_mm"] == [301.0, 1932.0, 1652.0]
    assert sc["cutting"]["mode"] == "up"


def test_defaults_are_filled() -> None:
    assert "Kte_N_mm" not in SHORT_RAW["cutting"]  # the point of the test: short.toml omits them
    sc = scenario.load(SHORT)
    assert sc["cutting"]["Kte_N_mm"] == 0.0
    assert sc["cutting"]["Kre_N_mm"] == 0.0
    assert sc["cutting"]["Kae_N_mm"] == 0.0


def test_more_defaults_when_omitted(tmp_path: Path) -> None:
    raw = modified({
        "cosim.scheme": DELETE,
        "workpiece.material": DELETE,
        "scenario.description": DELETE,
        "tool.runout_offset_um": DELETE,
        "tool.runout_angle_deg": DELETE,
    })
    sc = scenario.load(write(tmp_path, raw))
    assert sc["cosim"]["scheme"] == "iterative"
    assert sc["workpiece"]["material"] == ""
    assert sc["scenario"]["description"] == ""
    assert sc["tool"]["runout_offset_um"] == 0.0
    assert sc["tool"]["runout_angle_deg"] == 0.0


def test_integers_become_floats(tmp_path: Path) -> None:
    raw = modified({"robot.mass_kg": 1000, "robot.stiffness_N_mm": [301, 1932, 1652]})
    sc = scenario.load(write(tmp_path, raw))
    assert sc["robot"]["mass_kg"] == 1000.0 and isinstance(sc["robot"]["mass_kg"], float)
    assert all(isinstance(v, float) for v in sc["robot"]["stiffness_N_mm"])


def test_load_with_valid_overrides() -> None:
    sets = ["robot.mass_kg=500", "tool.flutes=3", "tool.pitch_deg=[120.0, 120.0, 120.0]", "cutting.mode=down",
            "cosim.macro_step_s=5e-5", "cosim.scheme=jacobi"]
    sc = scenario.load(SHORT, sets)
    assert sc["robot"]["mass_kg"] == 500.0
    assert sc["tool"]["flutes"] == 3
    assert sc["tool"]["pitch_deg"] == [120.0, 120.0, 120.0]
    assert sc["cutting"]["mode"] == "down"
    assert sc["cosim"]["macro_step_s"] == 5e-5
    assert sc["cosim"]["scheme"] == "jacobi"
    assert sc.overrides == sets
    assert sc.text == SHORT_TEXT  # the file's own text, not the overridden values


def test_with_overrides_returns_validated_copy() -> None:
    sc = scenario.load(SHORT)
    new = sc.with_overrides(["robot.mass_kg=500", "cutting.spindle_speed_rpm=6000"])
    assert new is not sc
    assert new["robot"]["mass_kg"] == 500.0 and isinstance(new["robot"]["mass_kg"], float)
    assert new["cutting"]["spindle_speed_rpm"] == 6000.0
    assert new["cutting"]["Kte_N_mm"] == 0.0
    assert new.overrides == ["robot.mass_kg=500", "cutting.spindle_speed_rpm=6000"]
    assert new.source == sc.source
    assert sc["robot"]["mass_kg"] == 1000.0  # the original is untouched
    assert sc["cutting"]["spindle_speed_rpm"] == 11250.0
    assert sc.overrides == []
    assert new.feed_speed == pytest.approx(0.13e-3 * 2 * 6000 / 60)


@pytest.mark.parametrize(
    ("sets", "needle"),
    [
        (["robot.mass_kg=-5"], "robot.mass_kg = -5"),
        (["cosim.macro_step_s=1.5e-5"], "cosim.macro_step_s = 1.5e-05"),
        (["cutting.mode=sideways"], "cutting.mode = 'sideways'"),
        (["robot.nosuchkey=1"], "robot.nosuchkey"),
        (["badformat"], "badformat"),
    ],
    ids=["negative-mass", "macro-step", "mode", "unknown-key", "bad-format"],
)
def test_with_overrides_validates(sets: list[str], needle: str) -> None:
    sc = scenario.load(SHORT)
    with pytest.raises(ScenarioError) as info:
        sc.with_overrides(sets)
    message = str(info.value)
    assert needle in message
    assert "\n" not in message
    assert sc["robot"]["mass_kg"] == 1000.0


def test_feed_speed_of_paper() -> None:
    sc = scenario.load(PAPER)
    assert sc.feed_speed == pytest.approx(0.13e-3 * 2 * 11250 / 60)
    assert sc.feed_speed == pytest.approx(0.04875, rel=1e-12)


def test_parse_text_and_validate_directly() -> None:
    sc = scenario.parse_text(SHORT_TEXT, "short")
    assert sc.data == scenario.load(SHORT).data
    with pytest.raises(ScenarioError, match=r"^<text>: not valid TOML"):
        scenario.parse_text("[robot", "<text>")
    with pytest.raises(ScenarioError, match=r"^robot\.mass_kg = 0: expected a number in \(0, 100000\] kg$"):
        scenario.validate(modified({"robot.mass_kg": 0}))


def test_emitter_round_trip() -> None:
    """The helper above must reproduce short.toml exactly, special floats included."""
    assert tomllib.loads(dumps(SHORT_RAW)) == SHORT_RAW
    odd = {"a": {"s": 'q"\\\n\tx é', "b": True, "i": -3, "f": 1.5e-5, "l": [1, 2.0, "x"], "inf": -math.inf},
           "weird key": {"sub": {"n": math.nan}}}
    back = tomllib.loads(dumps(odd))
    assert back["a"] == odd["a"]
    assert math.isnan(back["weird key"]["sub"]["n"])


# --- inputs that once escaped as tracebacks ---------------------------------------------------------


def test_set_into_section_that_is_not_a_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, modified({"robot": 5}))
    rc, out, err = run_cli(capsys, mono(path, tmp_path / "out", "robot.mass_kg=500"))
    assert_user_error(rc, out, err, ("robot",))


def test_integer_too_large_for_a_float(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run_cli(capsys, mono(SHORT, tmp_path / "out", "robot.mass_kg=1" + "0" * 400))
    assert_user_error(rc, out, err, ("robot.mass_kg = 1000",))


def test_macro_over_micro_ratio_overflows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sets = ("scenario.micro_step_s=1e-300", "cosim.macro_step_s=1e300", "scenario.duration_s=1e300")
    rc, out, err = run_cli(capsys, mono(SHORT, tmp_path / "out", *sets))
    assert_user_error(rc, out, err, ("scenario.duration_s = 1e+300", "(0, 3600] s"))



def test_micro_steps_per_revolution() -> None:
    """A micro step that is a whole fraction of the spindle revolution: derived, recorded, validated."""
    paper = ROOT / "scenarios" / "paper.toml"
    sc = scenario.load(paper, ["scenario.micro_steps_per_revolution=540", "cosim.macro_step_s=9.876543209876543e-05"])
    assert sc.micro_step == pytest.approx(60.0 / (11250 * 540), rel=1e-15) and sc.micro_per_macro == 10
    with pytest.raises(scenario.ScenarioError, match=r"scenario.micro_steps_per_revolution = 54: .*within 10 %"):
        scenario.load(paper, ["scenario.micro_steps_per_revolution=54"])
    with pytest.raises(scenario.ScenarioError, match=r"cosim.macro_step_s = 1e-05: .*micro_steps_per_revolution = 540"):
        scenario.load(paper, ["scenario.micro_steps_per_revolution=540"])
    with pytest.raises(scenario.ScenarioError, match=r"revolution = -1: expected an integer in \[0, 1e\+07\]"):
        scenario.load(paper, ["scenario.micro_steps_per_revolution=-1"])
