"""Scenario files: TOML in the paper's units (the unit is in every key name), validated in full.

A scenario is read once, checked against ``SPEC`` and the cross-field rules below, and kept as a
plain nested dict of validated values in the file's units. Models convert their own sections to
SI (``robot_node.model``, ``workpiece_node.model``, ``fixture_node.model``), so the scenario file
stays readable by people and the models stay free of file handling.

Every violation raises :class:`ScenarioError` with one line naming the key, the value and what was
expected; the CLI turns it into exit code 2.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

_REQUIRED = object()


class ScenarioError(ValueError):
    """A user mistake in a scenario file or an override: one line, exit code 2."""


@dataclass(frozen=True)
class Field:
    """One scenario key: its type, the range it must lie in, and its default if optional.

    Every number has a range (``lo``/``hi``, each end open or closed): physical where physics
    gives one (a damping ratio below 1), else practical, wide enough for any milling set-up a
    researcher would simulate and narrow enough that no value makes a run allocate gigabytes or
    loop for days (further bounds on combinations are in :func:`_derived_checks`)."""

    kind: str  # "float", "int", "str", "bool", "vec3" (3 floats), "floats" (list of floats), "names" (list of names)
    lo: float = -math.inf
    hi: float = math.inf
    default: Any = _REQUIRED
    choices: tuple[str, ...] = ()
    doc: str = ""
    unit: str = ""
    lo_open: bool = False  # True: lo itself is outside the range
    hi_open: bool = False

    def range_text(self) -> str:
        lo, hi = _num(self.lo), _num(self.hi)
        text = f"{'(' if self.lo_open else '['}{lo}, {hi}{')' if self.hi_open else ']'}"
        return f"{text} {self.unit}" if self.unit else text


def _num(v: float) -> str:
    return str(int(v)) if float(v).is_integer() and abs(v) < 1e6 else f"{v:g}"


def _f(lo: float, hi: float, unit: str, default: Any = _REQUIRED, doc: str = "", lo_open: bool = True,
       hi_open: bool = False, kind: str = "float") -> Field:
    """A number; by default in (lo, hi]: most quantities are strictly positive."""
    return Field(kind, lo, hi, default, doc=doc, unit=unit, lo_open=lo_open, hi_open=hi_open)


def _v3(lo: float, hi: float, unit: str, doc: str = "", lo_open: bool = True, hi_open: bool = False,
        default: Any = _REQUIRED) -> Field:
    return _f(lo, hi, unit, default, doc=doc, lo_open=lo_open, hi_open=hi_open, kind="vec3")


def _int(lo: int, hi: int, default: Any = _REQUIRED, doc: str = "") -> Field:
    return Field("int", lo, hi, default, doc=doc)


def _ratio(doc: str = "", default: Any = _REQUIRED) -> Field:
    return _v3(0, 1, "", doc, lo_open=False, hi_open=True, default=default)  # damping ratio: underdamped, [0, 1)


MOUNTS = ("ground", "fixture")
SCHEMES = ("jacobi", "gauss-seidel", "iterative", "parallel-iterative")
ACCELERATIONS = ("none", "constant", "aitken", "iqn-ils")
STIFFNESS = (0, 1e8, "N/mm")  # a compliant fixture to a carbide shank and beyond
MAX_MICRO_STEPS = 10_000_000  # 100 s at 1e-5 s: 1.9 GB of timeseries.npy for cosim mono (192 B a row)
MAX_MICRO_PER_MACRO = 100_000
MAX_HISTORY_MB = 256.0  # the workpiece's chip history (workpiece_node.cutting.Cutter's rings)

SPEC: dict[str, dict[str, Field]] = {
    "scenario": {
        "name": Field("str", doc="short identifier used in file names and reports"),
        "description": Field("str", default="", doc="free text"),
        "duration_s": _f(0, 3600, "s", doc="simulated time"),
        "micro_step_s": _f(1e-8, 1e-3, "s", lo_open=False,
                           doc="fixed integration step of every subsystem and of the monolithic reference"),
        "micro_steps_per_revolution": _int(0, 10**7, 0, doc="if > 0: the micro step is the spindle revolution over "
                                            "this many (micro_step_s must lie within 10 % of it); 0: micro_step_s "
                                            "as given"),
    },
    "robot": {
        "mass_kg": _f(0, 1e5, "kg", doc="robot point mass (half the tool mass is added to it)"),
        "stiffness_N_mm": _v3(*STIFFNESS, doc="Cartesian stiffness to the commanded base, x/y/z"),
        "damping_ratio": _ratio("modal damping ratio per axis"),
        "fmu": Field("str", default="", doc="an FMI 2.0 or 3.0 co-simulation FMU in the native robot's place (docs/fmu.md); "
                     "a path relative to the scenario file (from --set: to the working directory); empty: the native "
                     "model"),
    },
    "tool": {
        "diameter_mm": _f(0, 200, "mm"),
        "flutes": _int(1, 32),
        "pitch_deg": _f(0, 360, "degrees", kind="floats", doc="angle from each flute to the next; sums to 360"),
        "helix_deg": _f(0, 90, "degrees", lo_open=False, hi_open=True),
        "flute_length_mm": _f(0, 1000, "mm"),
        "mass_kg": _f(0, 1000, "kg", doc="not in the paper; half goes to the robot, half to the tool tip"),
        "stiffness_N_mm": _v3(*STIFFNESS),
        "damping_ratio": _ratio(),
        "runout_offset_um": _f(0, 1e5, "um", 0.0, lo_open=False, doc="offset of the tool axis from the spindle axis"),
        "runout_angle_deg": _f(-360, 360, "degrees", 0.0, lo_open=False,
                               doc="direction of the offset, from flute 1, against rotation"),
        "slices": _int(1, 1000, doc="axial slices (layers) over the axial depth of cut"),
    },
    "workpiece": {
        "mass_kg": _f(0, 1e5, "kg"),
        "stiffness_N_mm": _v3(*STIFFNESS),
        "damping_ratio": _ratio(),
        "length_mm": _f(0, 1e4, "mm", doc="extent along the feed (x)"),
        "width_mm": _f(0, 1e4, "mm", doc="extent along y, from the face the tool engages"),
        "material": Field("str", default="", doc="label only"),
        "mount": Field("str", default="ground", choices=MOUNTS,
                       doc="what the workpiece's spring and damper hold it to: the fixed ground, or the [fixture] "
                       "mass (a participant of its own)"),
    },
    "fixture": {  # optional: read only when workpiece.mount = "fixture"
        "mass_kg": _f(0, 1e5, "kg", 100.0, doc="fixture and table mass under the workpiece's mount"),
        "stiffness_N_mm": _v3(*STIFFNESS, default=[30000.0, 30000.0, 150000.0],
                              doc="stiffness of the fixture to the ground, x/y/z"),
        "damping_ratio": _ratio("modal damping ratio of the fixture on its stiffness, per axis",
                                default=[0.05, 0.05, 0.05]),
    },
    "cutting": {
        "spindle_speed_rpm": _f(1, 200_000, "rpm", lo_open=False),
        "axial_depth_mm": _f(0, 1000, "mm"),
        "radial_depth_mm": _f(0, 200, "mm"),
        "feed_per_tooth_mm": _f(0, 10, "mm"),
        "mode": Field("str", choices=("up", "down")),
        "Ktc_MPa": _f(0, 1e5, "MPa", lo_open=False),
        "Krc_MPa": _f(0, 1e5, "MPa", lo_open=False),
        "Kac_MPa": _f(0, 1e5, "MPa", lo_open=False),
        "Kte_N_mm": _f(0, 1e4, "N/mm", 0.0, lo_open=False),
        "Kre_N_mm": _f(0, 1e4, "N/mm", 0.0, lo_open=False),
        "Kae_N_mm": _f(0, 1e4, "N/mm", 0.0, lo_open=False),
    },
    "trajectory": {
        "start_x_mm": _f(-1e4, 1e4, "mm", lo_open=False,
                         doc="commanded base x at rest, relative to the workpiece's entry face"),
        "start_time_s": _f(0, 3600, "s", lo_open=False, doc="time the base starts to move"),
        "ramp_time_s": _f(0, 3600, "s", doc="duration of each triangular-acceleration ramp"),
        "cruise_time_s": _f(0, 3600, "s", lo_open=False, doc="time at the feed speed between the two ramps"),
    },
    "cosim": {
        "macro_step_s": _f(1e-8, 1.0, "s", lo_open=False,
                           doc="communication step h, a whole multiple of the micro step"),
        "scheme": Field("str", default="iterative", choices=SCHEMES),
        "participants": Field("names", default=["robot", "workpiece"],
                              doc="the participants, each a model that reads its own sections (master_node.harness."
                                  "PARTICIPANTS), initialised in this order: one whose outputs at t = 0 need its inputs "
                                  "(the workpiece) after its sources"),
        "first": Field("str", default="robot", doc="who steps first in gauss-seidel and iterative (one of participants)"),
        "order": Field("names", default=[], doc="gauss-seidel and iterative: the order of all participants (default: "
                                               "first, then the others as declared)"),
        "extrapolation": _int(0, 2, 1, doc="order of the input extrapolation for whoever steps first"),
        "acceleration": Field("str", default="none", choices=ACCELERATIONS, doc="iterative scheme only"),
        "relaxation": _f(0, 1, "", 0.5, doc="constant relaxation factor; first factor of aitken and iqn-ils"),
        "max_iterations": _int(1, 1000, 20),
        "strict": Field("bool", default=False, doc="true: not converging within max_iterations is an error"),
        "iqn_reuse": _int(0, 100, 0, doc="time steps whose secant pairs iqn-ils keeps"),
        "abs_tol_position_m": _f(0, 1e-3, "m", 1e-12),
        "abs_tol_velocity_m_s": _f(0, 1.0, "m/s", 1e-9),
        "abs_tol_force_N": _f(0, 100.0, "N", 1e-6),
        "rel_tol": _f(0, 1.0, "", 1e-10),
    },
}


class Sections(Protocol):
    """What a model's parameters are read from: the validated sections in the file's units (a
    :class:`Scenario`, or its ``data`` as an ``init`` message carries it)."""

    def __getitem__(self, section: str) -> dict[str, Any]: ...


@dataclass
class Scenario:
    """A validated scenario: ``data[section][key]`` in the file's units, plus where it came from."""

    data: dict[str, dict[str, Any]]
    source: str = "<memory>"
    text: str = ""
    overrides: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return str(self.data["scenario"]["name"])

    def __getitem__(self, section: str) -> dict[str, Any]:
        return self.data[section]

    @property
    def micro_step(self) -> float:
        return float(self.data["scenario"]["micro_step_s"])

    @property
    def duration(self) -> float:
        return float(self.data["scenario"]["duration_s"])

    @property
    def n_steps(self) -> int:
        """Number of micro steps in the run (duration is rounded to whole micro steps)."""
        return int(round(self.duration / self.micro_step))

    @property
    def macro_step(self) -> float:
        return float(self.data["cosim"]["macro_step_s"])

    @property
    def micro_per_macro(self) -> int:
        return int(round(self.macro_step / self.micro_step))

    @property
    def n_macro(self) -> int:
        """Macro steps in the run (the duration is rounded down to whole macro steps)."""
        return self.n_steps // self.micro_per_macro

    @property
    def participants(self) -> list[str]:
        return list(self.data["cosim"]["participants"])

    @property
    def connections(self) -> list[dict[str, Any]]:
        """The declared ``[[connections]]`` (empty: by port name, cosim.coupling)."""
        tables: list[dict[str, Any]] = self.data.get(CONNECTIONS, [])  # type: ignore[assignment]
        return list(tables)

    @property
    def order(self) -> list[str]:
        """Who steps first, second ...: ``cosim.order``, else ``cosim.first`` and the others as declared."""
        c = self.data["cosim"]
        if c["order"]:
            return list(c["order"])
        names = self.participants
        head = [c["first"]] if c["first"] in names else []
        return head + [n for n in names if n not in head]

    @property
    def feed_speed(self) -> float:
        """Nominal feed speed in m/s: f_z * N * rpm / 60."""
        c = self.data["cutting"]
        return c["feed_per_tooth_mm"] * 1e-3 * self.data["tool"]["flutes"] * c["spindle_speed_rpm"] / 60.0

    @property
    def tool_tip_mass(self) -> float:
        """[kg] The tool's mass splits in two halves: the tip (the workpiece subsystem's tool tip)
        and the rest, which moves with the spindle (added to the robot's mass). Both models read
        their half from here."""
        return 0.5 * self.data["tool"]["mass_kg"]

    def with_overrides(self, assignments: list[str]) -> Scenario:
        data = copy.deepcopy(self.data)
        for item in assignments:
            apply_override(data, item)
        checked = validate(data, self.source)
        _resolve_files(checked)
        return Scenario(checked, self.source, self.text, self.overrides + list(assignments))


def _fmt(value: Any) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def _bad(key: str, value: Any, expected: str) -> ScenarioError:
    return ScenarioError(f"{key} = {_fmt(value)}: expected {expected}")


def _number(key: str, value: Any, spec: Field) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _bad(key, value, "a number")
    try:
        v = float(value)
    except OverflowError:
        raise _bad(key, value, "a finite number") from None
    if not math.isfinite(v):
        raise _bad(key, value, f"a finite number in {spec.range_text()}")
    below = v <= spec.lo if spec.lo_open else v < spec.lo
    above = v >= spec.hi if spec.hi_open else v > spec.hi
    if below or above:
        raise _bad(key, value, f"a number in {spec.range_text()}")
    return v


def _check_field(key: str, spec: Field, value: Any) -> Any:
    if spec.kind == "str":
        if not isinstance(value, str):
            raise _bad(key, value, "a string")
        if spec.choices and value not in spec.choices:
            raise _bad(key, value, "one of " + ", ".join(repr(c) for c in spec.choices))
        return value
    if spec.kind == "names":
        if not isinstance(value, list) or not all(isinstance(v, str) and v.isidentifier() for v in value):
            raise _bad(key, value, "a list of names (letters, digits, _)")
        if len(value) > 64 or len(set(value)) != len(value):
            raise _bad(key, value, "at most 64 names, each once")
        return list(value)
    if spec.kind == "bool":
        if not isinstance(value, bool):
            raise _bad(key, value, "true or false")
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int) or not spec.lo <= value <= spec.hi:
            raise _bad(key, value, f"an integer in {spec.range_text()}")
        return value
    if spec.kind == "float":
        return _number(key, value, spec)
    if spec.kind in ("vec3", "floats"):
        if not isinstance(value, list) or (spec.kind == "vec3" and len(value) != 3) or not value:
            raise _bad(key, value, "a list of 3 numbers (x, y, z)" if spec.kind == "vec3" else "a list of numbers")
        if len(value) > 64:
            raise _bad(key, f"[{len(value)} numbers]", "at most 64")
        return [_number(f"{key}[{i}]", item, spec) for i, item in enumerate(value)]
    raise AssertionError(spec.kind)


def validate(raw: dict[str, Any], source: str = "<memory>") -> dict[str, dict[str, Any]]:
    """Check every section and key of ``raw``; return a new dict with defaults filled in."""
    if not isinstance(raw, dict):
        raise ScenarioError(f"{source}: expected a TOML table at the top level")
    for section in raw:
        if section not in SPEC and section != CONNECTIONS:
            raise _bad(section, "[...]", "a known section (" + ", ".join([*SPEC, f"[[{CONNECTIONS}]]"]) + ")")
    out: dict[str, Any] = {CONNECTIONS: _connections(raw.get(CONNECTIONS, []))}
    for section, fields in SPEC.items():
        given = raw.get(section)
        if given is None and all(f.default is not _REQUIRED for f in fields.values()):
            given = {}  # a section of defaults only may be left out
        if given is None:
            raise ScenarioError(f"[{section}]: missing section")
        if not isinstance(given, dict):
            raise _bad(section, given, "a table [" + section + "]")
        for key in given:
            if key not in fields:
                raise _bad(f"{section}.{key}", given[key], "a known key of [" + section + "] (" + ", ".join(fields) + ")")
        sec: dict[str, Any] = {}
        for key, spec in fields.items():
            full = f"{section}.{key}"
            if key not in given:
                if spec.default is _REQUIRED:
                    raise ScenarioError(f"{full}: missing key ({spec.kind}{', ' + spec.doc if spec.doc else ''})")
                sec[key] = list(spec.default) if isinstance(spec.default, list) else spec.default  # not shared
                continue
            sec[key] = _check_field(full, spec, given[key])
        out[section] = sec
    _cross_checks(out)
    return out


CONNECTIONS = "connections"  # [[connections]]: from = "p.output", to = "q.input", abs_tol = (optional)


def _port_ref(key: str, value: Any) -> str:
    if not isinstance(value, str) or value.count(".") != 1 or not all(x.isidentifier() for x in value.split(".")):
        raise _bad(key, value, "a port as \"participant.port\"")
    return value


def _connections(given: Any) -> list[dict[str, Any]]:
    """``[[connections]]``: output port -> input port, each an SSP-style entry; the ports, units
    and sizes are checked against the participants' (cosim.coupling) once they are known."""
    if not isinstance(given, list) or not all(isinstance(c, dict) for c in given):
        raise _bad(CONNECTIONS, given, "an array of tables [[connections]] with from = \"p.out\", to = \"q.in\"")
    if len(given) > 256:
        raise _bad(CONNECTIONS, f"[{len(given)} tables]", "at most 256")
    out = []
    for i, c in enumerate(given):
        key = f"connections[{i}]"
        for k in c:
            if k not in ("from", "to", "abs_tol"):
                raise _bad(f"{key}.{k}", c[k], "a known key of a connection (from, to, abs_tol)")
        for k in ("from", "to"):
            if k not in c:
                raise ScenarioError(f"{key}.{k}: missing key (a port as \"participant.port\")")
        item: dict[str, Any] = {"from": _port_ref(f"{key}.from", c["from"]), "to": _port_ref(f"{key}.to", c["to"])}
        if "abs_tol" in c:
            item["abs_tol"] = _number(f"{key}.abs_tol", c["abs_tol"], Field("float", 0, 1e6, lo_open=True))
        out.append(item)
    return out


def _cross_checks(d: dict[str, Any]) -> None:
    c = d["cosim"]
    names = c["participants"]
    if not names:
        raise _bad("cosim.participants", names, "at least one participant")
    if c["first"] not in names and (c["first"] != "robot" or c["order"]):
        raise _bad("cosim.first", c["first"], "one of cosim.participants (" + ", ".join(names) + ")")
    if c["order"] and sorted(c["order"]) != sorted(names):
        raise _bad("cosim.order", c["order"], "every one of cosim.participants (" + ", ".join(names) + ") once")
    for i, conn in enumerate(d[CONNECTIONS]):
        for k in ("from", "to"):
            who = conn[k].split(".")[0]
            if who not in names:
                raise _bad(f"connections[{i}].{k}", conn[k], "a port of one of cosim.participants (" + ", ".join(names)
                           + ")")
    tool, cut, sc = d["tool"], d["cutting"], d["scenario"]
    pitch = tool["pitch_deg"]
    if len(pitch) != tool["flutes"]:
        raise _bad("tool.pitch_deg", pitch, f"{tool['flutes']} angles, one per flute (tool.flutes)")
    if abs(sum(pitch) - 360.0) > 1e-6:
        raise _bad("tool.pitch_deg", pitch, "angles that sum to 360")
    if cut["axial_depth_mm"] > tool["flute_length_mm"]:
        raise _bad("cutting.axial_depth_mm", cut["axial_depth_mm"],
                   f"at most the flute length tool.flute_length_mm = {tool['flute_length_mm']}")
    if cut["radial_depth_mm"] > tool["diameter_mm"]:
        raise _bad("cutting.radial_depth_mm", cut["radial_depth_mm"],
                   f"at most the tool diameter tool.diameter_mm = {tool['diameter_mm']}")
    if tool["runout_offset_um"] * 1e-3 >= tool["diameter_mm"] / 2:
        raise _bad("tool.runout_offset_um", tool["runout_offset_um"], "an offset smaller than the tool radius")
    per_rev = sc["micro_steps_per_revolution"]
    if per_rev:
        # a whole number of samples per revolution: the samples fall at the same tooth angles every
        # revolution, so the sampling pattern has no beat below the spindle frequency
        exact = 60.0 / (cut["spindle_speed_rpm"] * per_rev)
        if abs(exact - sc["micro_step_s"]) > 0.1 * exact:
            raise _bad("scenario.micro_steps_per_revolution", per_rev,
                       f"a count whose micro step (60 / (cutting.spindle_speed_rpm * count) = {exact:.6g} s) lies "
                       f"within 10 % of scenario.micro_step_s = {sc['micro_step_s']} (change both)")
        sc["micro_step_s"] = exact
    micro = sc["micro_step_s"]
    if sc["duration_s"] < micro:
        raise _bad("scenario.duration_s", sc["duration_s"], f"at least one micro step ({micro} s)")
    macro = d["cosim"]["macro_step_s"]
    ratio = macro / micro
    if not math.isfinite(ratio) or round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise _bad("cosim.macro_step_s", macro, f"a whole multiple of scenario.micro_step_s = {micro}" + (
            f" (the revolution over scenario.micro_steps_per_revolution = {per_rev})" if per_rev else ""))
    _derived_checks(d)


def _derived_checks(d: dict[str, dict[str, Any]]) -> None:
    """Bounds on what legal values imply together: the run's length in steps and the memory the
    workpiece's chip history takes, so that no combination allocates gigabytes or runs for days."""
    sc, tool, macro = d["scenario"], d["tool"], d["cosim"]["macro_step_s"]
    micro, duration = sc["micro_step_s"], sc["duration_s"]
    steps = round(duration / micro)
    if steps > MAX_MICRO_STEPS:
        raise _bad("scenario.duration_s", duration, f"at most {MAX_MICRO_STEPS} micro steps of "
                   f"scenario.micro_step_s = {micro} s, i.e. {MAX_MICRO_STEPS * micro:g} s (this is {steps:.3g} steps)")
    per_macro = round(macro / micro)
    if per_macro > MAX_MICRO_PER_MACRO:
        raise _bad("cosim.macro_step_s", macro, f"at most {MAX_MICRO_PER_MACRO} micro steps of {micro} s "
                   f"({MAX_MICRO_PER_MACRO * micro:g} s)")
    if per_macro > steps:
        raise _bad("cosim.macro_step_s", macro, f"at most the duration scenario.duration_s = {duration} s "
                   f"(a run of at least one macro step)")
    per_tooth = 60.0 / (d["cutting"]["spindle_speed_rpm"] * micro * tool["flutes"])
    if per_tooth < 4:
        raise _bad("scenario.micro_step_s", micro, f"at least 4 micro steps per tooth pass (cutting.spindle_speed_rpm "
                   f"= {d['cutting']['spindle_speed_rpm']}, tool.flutes = {tool['flutes']} give {per_tooth:.3g})")
    # as workpiece_node.cutting.Cutter sizes its rings: two revolutions behind, the search's
    # window (search_window: the angle of twice the feed travel over them, plus twice the run-out,
    # seen from the tool radius) and one macro step ahead, rounded up to a power of two; x and y
    # per slice and flute
    radius = tool["diameter_mm"] / 2
    reach = 4 * tool["flutes"] * d["cutting"]["feed_per_tooth_mm"] + 2e-3 * tool["runout_offset_um"]
    window = math.ceil(math.asin(min(1.0, reach / radius)) / (2 * math.pi) * per_tooth * tool["flutes"]) + 2
    ring = 2 ** math.ceil(math.log2(2 * per_tooth * tool["flutes"] + window + 4 + per_macro))
    mb = 16 * tool["slices"] * tool["flutes"] * ring / 1e6
    if mb > MAX_HISTORY_MB:
        raise ScenarioError(f"tool.slices = {tool['slices']}, tool.flutes = {tool['flutes']}, "
                            f"cutting.spindle_speed_rpm = {d['cutting']['spindle_speed_rpm']}: expected a chip history "
                            f"of at most {MAX_HISTORY_MB:g} MB; these need {mb:.0f} MB (two revolutions of "
                            f"{per_tooth * tool['flutes']:.0f} micro steps per slice and flute)")


def parse_text(text: str, source: str = "<memory>") -> Scenario:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    return Scenario(validate(raw, source), source, text)


def load(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Read, validate and apply ``--set`` overrides (which go through the same validation)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{path}: scenario file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read scenario file ({exc})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    robot = raw.get("robot")
    if isinstance(robot, dict) and isinstance(robot.get("fmu"), str) and robot["fmu"]:
        robot["fmu"] = str(p.parent / robot["fmu"])  # the file's own paths are relative to it
    for item in overrides or []:
        apply_override(raw, item)
    try:
        data = validate(raw, str(p))
        _resolve_files(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    return Scenario(data, str(p), text, list(overrides or []))


def _resolve_files(data: dict[str, dict[str, Any]]) -> None:
    """Files a scenario names, made absolute (a participant process elsewhere on this host reads
    the same file) and checked to exist where the scenario is loaded; not in :func:`validate`,
    which also checks a scenario received over the bus, on a host that may not hold the file."""
    path = data["robot"]["fmu"]
    if path:
        resolved = Path(path).resolve()
        if not resolved.is_file():
            raise _bad("robot.fmu", path, "an FMU file (no such file)")
        data["robot"]["fmu"] = str(resolved)


def parse_value(text: str) -> Any:
    """A ``--set`` value is a TOML value; a bare word that is not TOML is taken as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_override(raw: dict[str, Any], item: str) -> None:
    key, sep, value = item.partition("=")
    key = key.strip()
    if not sep or "." not in key:
        raise ScenarioError(f"--set {item!r}: expected section.key=value, e.g. robot.mass_kg=500")
    section, _, name = key.partition(".")
    if section not in SPEC:
        raise _bad(section, "[...]", "a known section (" + ", ".join(SPEC) + ")")
    if name not in SPEC[section]:
        raise _bad(key, value.strip(), "a known key of [" + section + "] (" + ", ".join(SPEC[section]) + ")")
    sec = raw.setdefault(section, {})
    if not isinstance(sec, dict):
        raise _bad(section, sec, "a table [" + section + "]")
    sec[name] = parse_value(value.strip())
