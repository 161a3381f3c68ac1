"""Our robot model (robot_node/model.py) as an FMI 2.0 co-simulation FMU, built by the tests with
``pythonfmu build -f tests/fmu_robot.py``, and as an FMI 3.0 one (``CosimRobot3``, with
``pythonfmu3 build``, when pythonfmu3 is installed), one model for both: the same equations and the same Newmark micro step,
integrated inside ``doStep`` with the force held constant over the communication step (an FMU
without ``canInterpolateInputs``). The FMU imports robot_node and cosim from the Python it runs
in (pythonfmu runs the slave in the host's interpreter); to ship it elsewhere, add them to the
build as project files.

Parameters are named like the scenario keys they come from (cosim.fmu sets them); ``position``,
``velocity`` and ``force`` are 3-vectors by the ``name[1..3]`` convention; the robot's time-series
columns are local variables of the same names, ``interface_work_J`` an output (cosim.fmu: not a
port, since the role has no such port).
"""

from pathlib import Path

import numpy as np
from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real

try:  # the FMI 3.0 build (tests/test_fmu.py skips it without)
    from pythonfmu3 import Float64, Fmi3Causality, Fmi3Slave, Fmi3StepResult, Fmi3Variability, Int32
except ImportError:  # pragma: no cover
    Fmi3Slave = object  # CosimRobot3 stays importable, and unusable

from cosim.scenario import Scenario
from robot_node.model import RobotParams, base_motion, initial_state, robot_advance

AXES = ("x", "y", "z")
SCALARS = ("robot.mass_kg", "tool.mass_kg", "trajectory.start_x_mm", "trajectory.start_time_s",
           "trajectory.ramp_time_s", "trajectory.cruise_time_s", "cutting.feed_per_tooth_mm",
           "cutting.spindle_speed_rpm", "scenario.micro_step_s")
VECTORS = ("robot.stiffness_N_mm", "robot.damping_ratio")
UNITS = {"position": "m", "velocity": "m/s", "force": "N"}
COLUMNS = ("q1_m", "q2_m", "q3_m", "q4_m", "q5_m", "q6_m", "vr_x_m_s", "vr_y_m_s", "vr_z_m_s")


class _Robot:
    """The model behind both FMI versions; ``_declare`` registers its variables with the
    version's variable classes and enumerations."""

    author = "cosim-milling tests"
    description = "robot point mass on a spring/damper to the commanded base (robot_node.model)"
    step_result = True  # what do_step returns

    def _declare(self, Real, Integer, Causality, Variability):  # noqa: N803 (the FMI versions' classes)
        self.par = {name: 1.0 for name in SCALARS} | {name: [0.1, 0.1, 0.1] for name in VECTORS}
        self.par["tool.flutes"] = 2
        self.force = np.zeros(3)
        self.work = np.zeros(1)
        self.state = np.zeros((2, 3))
        self.step = 0
        self.params = None
        self.obs = [0.0] * len(COLUMNS)
        tunable = {"causality": Causality.parameter, "variability": Variability.tunable}
        for name in SCALARS:
            self.register_variable(Real(name, getter=self._get(name), setter=self._set(name), **tunable))
        for name in VECTORS:
            for i in range(3):
                self.register_variable(Real(f"{name}[{i + 1}]", getter=self._get(name, i),
                                            setter=self._set(name, i), **tunable))
        self.register_variable(Integer("tool.flutes", getter=self._get("tool.flutes"),
                                       setter=self._set("tool.flutes"), **tunable))
        for i in range(3):
            self.register_variable(Real(f"force[{i + 1}]", causality=Causality.input,
                                        getter=lambda i=i: float(self.force[i]),
                                        setter=lambda v, i=i: self.force.__setitem__(i, v)))
        for port, row in (("position", 0), ("velocity", 1)):
            for i in range(3):
                self.register_variable(Real(f"{port}[{i + 1}]", causality=Causality.output,
                                            getter=lambda row=row, i=i: float(self.state[row, i])))
        for j, column in enumerate(COLUMNS):
            self.register_variable(Real(column, causality=Causality.local, getter=lambda j=j: self.obs[j]))
        self.register_variable(Real("interface_work_J", causality=Causality.output,  # an output, not a port
                                    getter=lambda: float(self.work[0])))

    def _get(self, name, i=None):
        return (lambda: self.par[name]) if i is None else (lambda: self.par[name][i])

    def _set(self, name, i=None):
        def put(value):
            if i is None:
                self.par[name] = value
            else:
                self.par[name][i] = value
        return put

    def _section(self, section):
        return {key.split(".", 1)[1]: value for key, value in self.par.items() if key.startswith(section + ".")}

    def exit_initialization_mode(self):
        sc = Scenario({s: self._section(s) for s in ("robot", "tool", "trajectory", "cutting")})
        self.params = RobotParams.from_scenario(sc)  # the model's own SI conversion
        self.dt = float(self.par["scenario.micro_step_s"])
        self.state = initial_state(self.params)
        self.step = 0
        self._observe()

    def do_step(self, current_time, step_size):
        p = self.params
        n = round(step_size / self.dt)
        step = round(current_time / self.dt)
        robot_advance(self.state, step, n, self.dt, p.mass, p.stiffness, p.damping, p.trajectory,
                      self.force[None, :].copy(), self.work)
        self.step = step + n
        self._observe()
        return self.step_result

    def _observe(self):
        """The time-series columns at the current step (as RobotParticipant.observe)."""
        base = base_motion(self.step * self.dt, self.params.trajectory)[0]
        x, v = self.state
        self.obs = [x[0] - base, x[1], x[2], base, 0.0, 0.0, v[0], v[1], v[2]]

    # the model's state is more than its variables: the arrays, the step, the last step's work
    def _get_fmu_state(self):
        return {"state": self.state.tolist(), "step": self.step, "work": float(self.work[0]),
                "force": self.force.tolist()}

    def _set_fmu_state(self, state):
        self.state = np.array(state["state"], dtype=np.float64)
        self.step = state["step"]
        self.work[0] = state["work"]
        self.force = np.array(state["force"], dtype=np.float64)
        self._observe()


class CosimRobot(_Robot, Fmi2Slave):
    def __init__(self, **kwargs):
        Fmi2Slave.__init__(self, **kwargs)
        self._declare(Real, Integer, Fmi2Causality, Fmi2Variability)


class CosimRobot3(_Robot, Fmi3Slave):  # at column 0: pythonfmu3's runtime finds the class by a regex
    def __init__(self, **kwargs):
        Fmi3Slave.__init__(self, **kwargs)
        self.step_result = Fmi3StepResult()
        self.time = 0.0
        # FMI 3.0 wants its one independent variable declared
        self.register_variable(Float64("time", causality=Fmi3Causality.independent,
                                       variability=Fmi3Variability.continuous))
        self._declare(Float64, Int32, Fmi3Causality, Fmi3Variability)

    def do_step(self, current_time, step_size):
        self.time = current_time + step_size
        return super().do_step(current_time, step_size)


def build(out: Path, *options: str, units: dict[str, str] = UNITS, fmi: int = 2) -> Path:
    """``pythonfmu build`` (``fmi=3``: ``pythonfmu3 build``) of this file into ``out``
    (``options``: pythonfmu's, e.g. ``--handle-state``), then the port units written into its
    model description (neither tool writes them from here); returns the FMU's path. For the tests
    and bench/bench_fmu.py."""
    import subprocess
    import sys
    import zipfile
    from xml.etree import ElementTree

    out.mkdir(parents=True, exist_ok=True)
    tool, name, element = ("pythonfmu", "CosimRobot", "Real") if fmi == 2 else ("pythonfmu3", "CosimRobot3", "Float64")
    subprocess.run([sys.executable, "-m", tool, "build", "-f", __file__, "-d", str(out), *options],
                   check=True, capture_output=True, timeout=120)
    fmu = out / f"{name}.fmu"
    with zipfile.ZipFile(fmu) as z:
        members = {name: z.read(name) for name in z.namelist()}
    root = ElementTree.fromstring(members["modelDescription.xml"])
    defs = ElementTree.Element("UnitDefinitions")
    for unit in sorted(set(units.values())):
        ElementTree.SubElement(defs, "Unit", name=unit)
    cosim = root.find("CoSimulation")
    assert cosim is not None
    root.insert(list(root).index(cosim) + 1, defs)  # where the FMI 2.0 and 3.0 schemas want it
    variables = root.iter("ScalarVariable") if fmi == 2 else root.iter(element)
    for var in variables:
        port = var.get("name", "").split("[")[0]
        typed = var.find(element) if fmi == 2 else var
        if port in units and typed is not None:
            typed.set("unit", units[port])
    members["modelDescription.xml"] = ElementTree.tostring(root, encoding="utf-8", xml_declaration=True)
    with zipfile.ZipFile(fmu, "w", zipfile.ZIP_DEFLATED) as z:
        for member, data in members.items():
            z.writestr(member, data)
    return fmu
