"""FMI 2.0 and 3.0 co-simulation FMUs as participants, through fmpy (the ``fmu`` extra).

An FMU takes the place of a role (any registered participant: robot, workpiece, fixture): it has that role's name,
ports and time-series columns, so the master, the node and the records cannot tell it from the
native model. What the FMU's model description must say (docs/fmu.md):

- **ports**: its variables of causality ``input`` / ``output`` (type Real, FMI 3.0: Float64), but for the outputs
  that fill a column or give the interface work (below). A vector port is one
  scalar per component named ``name[1]``, ``name[2]``, ... (FMI's structured naming, 1-based,
  no gaps); a name without an index is a port of size 1. Every component carries the port's unit
  (``unit`` or its declared type's), the unit the role expects (``m``, ``m/s``, ``N``). The ports
  must be exactly the role's: a missing, extra, resized or differently-united port is refused.
- **parameters**: a variable of causality ``parameter`` named like a scenario key
  (``robot.mass_kg``, ``robot.stiffness_N_mm[2]``) is set from the scenario, in the scenario's
  units, before initialisation; any other parameter keeps its start value.
- **observed columns**: a variable of causality ``output`` or ``local`` named like one of the role's
  time-series columns (``q1_m``, ``vr_x_m_s``; cosim.timeseries) fills that column; a column the
  FMU has no variable for is NaN. A variable named ``interface_work_J`` gives the work of the
  coupling force over the last step (the energy residual), else it counts as 0.

Inputs over a macro step: our masters hand a participant a polynomial in s = (t - t_n)/h. An FMU
without ``canInterpolateInputs`` holds each input constant over ``doStep``; we set it to the
polynomial's **mean over the step**, ``sum_i c_i / (i + 1)``, so the impulse the FMU receives
over the step is the polynomial's exactly. What that costs: the force error within a step is
``c_1 (s - 1/2) + c_2 (s^2 - 1/3)``, zero on average, and on a mass ``m`` it leaves a
displacement error of ``-c_1 h^2 / (12 m)`` per step that does not accumulate (a step's error
is undone by the next with the same slope); so the positions differ by about
``max|dF/dt| h^3 / (12 m)`` and the velocities by the same order over h (docs/fmu.md, measured
in tests/test_fmu.py). With a held (order 0) polynomial the FMU sees exactly what a native
model sees. ``canInterpolateInputs`` (input derivatives) is not used yet.

Save/restore (the iterative schemes) go through ``fmi2GetFMUstate``/``fmi2SetFMUstate``
(``fmi3GetFMUState``/``fmi3SetFMUState``) when the FMU declares ``canGetAndSetFMUstate``
(``canGetAndSetFMUState``); an FMU that does not is refused, in one line, for an
iterative scheme. Without it, a restore to t = 0 (a node's warm-up step) re-instantiates the FMU.

Every problem found before the run (a file that does not load, no co-simulation interface, ports
that do not fit the role) raises :class:`FmuError`: one line naming the file and the variable.
"""

from __future__ import annotations

import atexit
import contextlib
import re
import shutil
import tempfile
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cosim.extras import missing
from cosim.participant import Participant, Port
from cosim.scenario import Scenario, ScenarioError

ITERATIVE = ("iterative", "parallel-iterative")  # the schemes that restore states
WORK = "interface_work_J"
REAL = ("Real", "Float64")  # FMI 2.0, 3.0
INTEGER = ("Integer", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")
_INDEXED = re.compile(r"^(.*)\[(\d+)\]$")


class FmuError(ScenarioError):
    """An FMU that cannot take the role it was given: one line, exit code 2 (a scenario's
    mistake, when the scenario names the FMU; the CLI and the node treat it as one)."""


@dataclass(frozen=True)
class Description:
    """What a participant needs from a model description, read and checked once."""

    path: str
    model_identifier: str
    guid: str
    inputs: dict[str, tuple[Port, list[int]]]  # port name -> port, value references in component order
    outputs: dict[str, tuple[Port, list[int]]]
    variables: dict[str, Any]  # name -> fmpy ModelVariable
    can_save: bool
    fmi: int = 2  # the FMI major version, 2 or 3


def describe(path: str | Path) -> Description:
    """Read and check ``path``'s model description; :class:`FmuError` names what is wrong."""
    problem = missing("fmpy")
    if problem:
        raise FmuError(f"{path}: an FMU participant {problem}")
    from fmpy import read_model_description

    p = Path(path)
    if not p.is_file():
        raise FmuError(f"{path}: no such FMU file")
    if not zipfile.is_zipfile(p):
        raise FmuError(f"{path}: not an FMU (not a zip archive)")
    try:
        md = read_model_description(str(p))
    except Exception as exc:  # noqa: BLE001 (fmpy raises many kinds: a missing or invalid modelDescription.xml)
        raise FmuError(f"{path}: not an FMU ({_first_line(exc)})") from None
    if not md.fmiVersion.startswith(("2.", "3.")):
        raise FmuError(f"{path}: FMI {md.fmiVersion}: expected an FMI 2.0 or 3.0 FMU")
    if md.coSimulation is None:
        raise FmuError(f"{path}: no co-simulation interface (a model-exchange FMU): expected an FMI "
                       f"{md.fmiVersion} co-simulation FMU")
    return Description(str(p), md.coSimulation.modelIdentifier, md.guid, _ports(path, md, "input"),
                       _ports(path, md, "output"), {v.name: v for v in md.modelVariables},
                       bool(md.coSimulation.canGetAndSetFMUstate), int(md.fmiVersion[0]))


def _first_line(exc: BaseException) -> str:
    """One line of an exception's text: fmpy's validation errors list their problems on the lines
    after a heading, so the first of them joins it."""
    lines = [line.strip().lstrip("- ") for line in str(exc).strip().splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    return f"{lines[0]} {lines[1]}" if lines[0].endswith(":") and len(lines) > 1 else lines[0]


def _ports(path: str | Path, md: Any, causality: str) -> dict[str, tuple[Port, list[int]]]:
    """The variables of one causality grouped into ports by the ``name[i]`` convention, in the
    order their first component appears."""
    groups: dict[str, list[tuple[int, Any]]] = {}
    for v in md.modelVariables:
        if v.causality != causality:
            continue
        m = _INDEXED.match(v.name)
        base, index = (m.group(1), int(m.group(2))) if m else (v.name, 0)
        if v.type not in REAL:
            want = "Real" if md.fmiVersion.startswith("2.") else "Float64"
            raise FmuError(f"{path}: {causality} {v.name} is of type {v.type}: expected {want}")
        groups.setdefault(base, []).append((index, v))
    ports: dict[str, tuple[Port, list[int]]] = {}
    for base, items in groups.items():
        items.sort(key=lambda item: item[0])
        indices = [i for i, _ in items]
        if indices != [0] and indices != list(range(1, len(items) + 1)):
            raise FmuError(f"{path}: {causality} port {base} has components {indices}: expected {base}[1] .. "
                           f"{base}[{len(items)}] (or one scalar {base})")
        units = {_unit(v) for _, v in items}
        if len(units) > 1:
            raise FmuError(f"{path}: {causality} port {base} mixes units {sorted(units)}: expected one unit")
        ports[base] = (Port(base, units.pop(), len(items)), [v.valueReference for _, v in items])
    return ports


def _unit(v: Any) -> str:
    if v.unit:
        return str(v.unit)
    declared = v.declaredType
    return str(declared.unit) if declared is not None and getattr(declared, "unit", None) else ""


def _spell(port: Port) -> str:
    comp = f"{port.name}[1..{port.size}]" if port.size > 1 else port.name
    return f"{comp} in {port.unit or 'no unit'}"


def match(desc: Description, role: type[Participant]) -> tuple[list[int], list[int]]:
    """Value references of the role's inputs and outputs, in the role's port order; the FMU's
    ports must be exactly the role's (name, size, unit), else :class:`FmuError` naming the port."""
    refs: list[list[int]] = []
    for kind, expected, got in (("input", role.inputs, desc.inputs), ("output", role.outputs, desc.outputs)):
        need = ", ".join(_spell(p) for p in expected) or "none"
        for port in expected:
            if port.name not in got:
                raise FmuError(f"{desc.path}: no {kind} port {_spell(port)}: the {role.name} role's {kind}s are {need}")
            have = got[port.name][0]
            if have.size != port.size or have.unit != port.unit:
                raise FmuError(f"{desc.path}: {kind} port {_spell(have)}: the {role.name} role expects {_spell(port)}")
        # outputs that fill the role's time-series columns or give the interface work are not ports
        observed = set(role.columns) | {WORK} if kind == "output" else set()
        extra = [name for name in got if name not in {p.name for p in expected} and name not in observed]
        if extra:
            raise FmuError(f"{desc.path}: {kind} port {_spell(got[extra[0]][0])} is not one of the {role.name} "
                           f"role's {kind}s ({need})")
        refs.append([vr for port in expected for vr in got[port.name][1]])
    return refs[0], refs[1]


def _parameters(desc: Description, sc: Scenario) -> list[tuple[Any, Any]]:
    """(variable, value) for every FMU parameter named like a scenario key."""
    out = []
    for name, v in desc.variables.items():
        if v.causality != "parameter":
            continue
        m = _INDEXED.match(name)
        key, index = (m.group(1), int(m.group(2))) if m else (name, 0)
        section, _, field = key.partition(".")
        if section not in sc.data or field not in sc.data[section]:
            continue
        value = sc.data[section][field]
        if index:
            if not isinstance(value, list) or not 1 <= index <= len(value):
                raise FmuError(f"{desc.path}: parameter {name}: scenario key {key} = {value!r} has no component {index}")
            value = value[index - 1]
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        fits = (number if v.type in REAL else number and isinstance(value, int) if v.type in INTEGER else
                isinstance(value, bool) if v.type == "Boolean" else isinstance(value, str) if v.type == "String" else
                False)
        if not fits:
            raise FmuError(f"{desc.path}: parameter {name} of type {v.type} cannot take the scenario's {key} = {value!r}")
        out.append((v, float(value) if v.type in REAL else value))
    return out


def _refuse_iterative(desc: Description, sc: Scenario) -> None:
    scheme = sc["cosim"]["scheme"]
    if scheme in ITERATIVE and not desc.can_save:
        raise FmuError(f"{desc.path}: the {scheme} scheme restores states, and this FMU cannot "
                       f"(canGetAndSetFMUstate is false): use jacobi or gauss-seidel")


class FmuParticipant(Participant):
    """A co-simulation FMU in the place of ``role`` (a participant class whose name, ports and
    columns it takes); see the module docstring for what the FMU must declare."""

    def __init__(self, path: str | Path, sc: Scenario, role: type[Participant]) -> None:
        self.desc = describe(path)
        self.in_refs, self.out_refs = match(self.desc, role)
        _refuse_iterative(self.desc, sc)
        self.name, self.inputs, self.outputs, self.columns = role.name, role.inputs, role.outputs, role.columns
        self.work_sign = role.work_sign
        self.micro_step = sc.micro_step
        observed = [(i, v.valueReference) for i, c in enumerate(role.columns)
                    if (v := self.desc.variables.get(c)) is not None and v.causality in ("output", "local")]
        self._obs_at = [i for i, _ in observed]
        self._obs_refs = [vr for _, vr in observed]
        work = self.desc.variables.get(WORK)
        self._work_ref = [work.valueReference] if work is not None else []
        self._work = 0.0
        self._params = _parameters(self.desc, sc)
        self._dir = tempfile.mkdtemp(prefix="cosim-fmu-")
        # the extracted FMU goes with the process, if no one closes this participant (a node does not)
        atexit.register(shutil.rmtree, self._dir, ignore_errors=True)
        self._fmu: Any = None
        self._state: Any = None
        self.step_index = 0
        self._saved_step = 0
        try:
            from fmpy import extract

            extract(self.desc.path, self._dir)
            self._instantiate()
        except FmuError:
            self.close()
            raise
        except Exception as exc:  # noqa: BLE001 (a binary that does not load, an FMU that fails to initialise)
            self.close()
            raise FmuError(f"{path}: cannot instantiate ({_first_line(exc)})") from None

    def _instantiate(self) -> None:
        kw = {"guid": self.desc.guid, "unzipDirectory": self._dir, "modelIdentifier": self.desc.model_identifier,
              "instanceName": self.name}
        if self.desc.fmi == 2:
            from fmpy.fmi2 import FMU2Slave

            fmu: Any = FMU2Slave(**kw)
            fmu.instantiate()
            self._fmu = fmu
            fmu.setupExperiment(startTime=0.0)
            setters: dict[str, Callable[[list[int], list[Any]], None]] = {
                "Real": fmu.setReal, "Integer": fmu.setInteger, "Boolean": fmu.setBoolean, "String": fmu.setString}
            self._get, self._set = fmu.getReal, fmu.setReal
            self._states = (fmu.getFMUstate, fmu.setFMUstate, fmu.freeFMUstate)
        else:
            from fmpy.fmi3 import FMU3Slave

            fmu = FMU3Slave(**kw)
            fmu.instantiate()
            self._fmu = fmu
            setters = {t: getattr(fmu, f"set{t}") for t in (*REAL[1:], "Float32", *INTEGER[1:], "Boolean", "String")
                       if hasattr(fmu, f"set{t}")}
            self._get, self._set = fmu.getFloat64, fmu.setFloat64
            self._states = (fmu.getFMUState, fmu.setFMUState, fmu.freeFMUState)
        for v, value in self._params:
            setters[v.type]([v.valueReference], [value])
        if self.desc.fmi == 2:
            fmu.enterInitializationMode()
        else:
            fmu.enterInitializationMode(startTime=0.0)
        fmu.exitInitializationMode()  # FMI 3.0: into step mode (no event mode asked for)
        self.step_index = 0

    def _do_step(self, t: float, h: float) -> None:
        if self.desc.fmi == 2:
            self._fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        else:  # the iterative schemes may set an earlier state again
            self._fmu.doStep(currentCommunicationPoint=t, communicationStepSize=h,
                             noSetFMUStatePriorToCurrentPoint=False)

    def _outputs(self) -> np.ndarray:
        return np.array(self._get(self.out_refs), dtype=np.float64)

    def initial_outputs(self, u0: np.ndarray | None) -> np.ndarray:
        if u0 is not None and self.in_refs:
            self._set(self.in_refs, [float(x) for x in u0])
        return self._outputs()

    def save(self) -> None:
        self._saved_step = self.step_index
        if self.desc.can_save:
            get, _, free = self._states
            if self._state is not None:
                free(self._state)
            self._state = get()

    def restore(self) -> None:
        if self.desc.can_save:
            self._states[1](self._state)
        elif self._saved_step == 0:
            self._release()  # back to t = 0 the only way an FMU without states can: start it again
            self._instantiate()
        else:
            raise RuntimeError(f"{self.desc.path}: cannot restore the state of step {self._saved_step} "
                               f"(canGetAndSetFMUstate is false)")
        self.step_index = self._saved_step

    def begin_step(self, step: int, n_micro: int, coeffs: np.ndarray) -> None:
        if step != self.step_index:
            raise RuntimeError(f"{self.name}: asked for micro step {step}, the FMU is at {self.step_index}")
        if self.in_refs:
            # held over the step at the polynomial's mean: the step's impulse is exact (module docstring)
            u = np.array(coeffs[0], dtype=np.float64)
            for i in range(1, coeffs.shape[0]):
                u += coeffs[i] / (i + 1)
            self._set(self.in_refs, u.tolist())
        self._do_step(step * self.micro_step, n_micro * self.micro_step)
        self.step_index = step + n_micro
        if self._work_ref:
            self._work = float(self._get(self._work_ref)[0])

    def end_step(self) -> np.ndarray:
        return self._outputs()

    def interface_work(self) -> float:
        return self._work

    def observe(self, out: np.ndarray) -> None:
        out[:] = np.nan
        if self._obs_refs:
            out[self._obs_at] = self._get(self._obs_refs)

    def _release(self) -> None:
        fmu, self._fmu = self._fmu, None
        if fmu is None:
            return
        if self._state is not None:
            self._states[2](self._state)
            self._state = None
        with contextlib.suppress(Exception):  # one that failed to initialise may refuse; it is freed all the same
            fmu.terminate()
        fmu.freeInstance()

    def close(self) -> None:
        try:
            self._release()
        finally:
            shutil.rmtree(self._dir, ignore_errors=True)


def check(path: str | Path, sc: Scenario, role: type[Participant]) -> None:
    """Everything :class:`FmuParticipant` would refuse, found before a run starts (the model
    description only: nothing is instantiated)."""
    desc = describe(path)
    match(desc, role)
    _refuse_iterative(desc, sc)
    _parameters(desc, sc)


def factory(role: type[Participant]) -> Callable[[Scenario], Participant]:
    """The role's participant for a scenario: the FMU its section names (``[robot] fmu = ...``),
    else the native model (``role.from_scenario``)."""

    def make(sc: Scenario) -> Participant:
        path = sc.data.get(role.name, {}).get("fmu")
        if path:
            return FmuParticipant(path, sc, role)
        return role.from_scenario(sc)

    return make
