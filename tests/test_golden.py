"""Bit-identity guard: today's outputs of the short scenario, by hash, for every scheme and
acceleration at h = 1e-4, the monolithic reference, the rigid-tool forces and the derived
physics. A refactoring that moves code (issue 15: layers, derived physics computed once) must
leave every one of them unchanged.

The hashes were recorded on the code before that refactoring, on the platform named in
``RECORDED``. Floating-point results can legitimately differ on another CPU or another
numpy/numba (other SIMD paths, other libm): there the numeric cases skip, saying why, rather
than fail. ``time_scales`` uses only + - * / and sqrt (correctly rounded everywhere), so it is
checked on any platform.

The accelerated schemes (Aitken's dot products, IQN-ILS's least squares) go through OpenBLAS,
which picks its kernels for the CPU it finds at run time: their hashes are recorded per OpenBLAS
core (``BLAS_RUNS``). The first were recorded on an Intel Xeon VM with AVX-512, whose core name
was not logged (SkylakeX is the core OpenBLAS takes there); on 2026-12-17 the same VM came up on
an AMD EPYC (AVX2, core Haswell), where every other hash held and these three did not, with
the code unchanged. On a core with no hash recorded they skip, naming it.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import io
import platform
from pathlib import Path

import numba
import numpy as np
import pytest

from cosim.cli import main
from cosim.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
PAPER = ROOT / "scenarios" / "paper.toml"

RECORDED = {"machine": "x86_64", "numpy": "2.4.6", "numba": "0.68.1"}
HERE = {"machine": platform.machine(), "numpy": np.__version__, "numba": numba.__version__}
same_platform = pytest.mark.skipif(
    HERE != RECORDED, reason=f"hashes recorded on {RECORDED}, this is {HERE}: floating point may differ legitimately")

# (scheme, acceleration): sha256 of timeseries.npy, of iterations.npy
RUNS = {
    ("jacobi", "none"): ("38cbcaed2f448d33cd7fc3ebcd9e8c97bfbbbc9d011d28adb3e0fd17a7ca0887",
                         "54f68a6657acf43b9a5938983c13656481a61f2737566f009586dd52ba2013c3"),
    ("gauss-seidel", "none"): ("94db56467a8bb330917b008889f824583b9466f52b38000ee9c7a0167a88600c",
                               "7c1aa781cb71fad41de384a38e7f721215a4fda1d6bc705e91f30f5f2dadfcb8"),
    ("iterative", "none"): ("058042666f8b8024f4226adb388559b6380ca837833d4fadaa4440de4eec0503",
                            "eb019846c0811115308a8f3361fc5baa95e486338c93977c21d5a39905008427"),
    ("iterative", "iqn-ils"): ("013e6b213f1fc6b05fcf664f2c6a5bc65f1bd5ba850bd50a1fe381f78461f319",
                               "b2f0038b43b3fedd511f61342d270d88b8827a210de9e5e272bc6fd311d93bae"),
    ("parallel-iterative", "none"): ("651ab6d00ee92b68fae77db848b54c08818fd4f9a20fb25345bff3771a4d1e53",
                                     "0b980b6083788ea8252cbe2b3931d73e6e3add22f9b59984729aa44bd7d421e7"),
}
# the same for the cases whose numbers pass through OpenBLAS, per OpenBLAS core (see above)
BLAS_RUNS = {
    ("iterative", "aitken"): {
        "SkylakeX": ("76d502ae6161ac1e495a30d5d1b1e41137ee3fbd87817eefcd178876558cdab2",
                     "ad3dfc10759e72b5468046e7f62f68fd48c0f2c62c0b7e7047be99a2910c8bfd"),
        "Haswell": ("76d502ae6161ac1e495a30d5d1b1e41137ee3fbd87817eefcd178876558cdab2",
                    "dd0f096eef67c693c3f1343fef9dc28bcee1a89763e2c471629634ebba8a9536"),
    },
    ("parallel-iterative", "aitken"): {
        "SkylakeX": ("bf842312bad6c887ac215c8f1b74163bd4d3d5dc11406f2f04d10012ba3a1909",
                     "b5afc59849dc289abb69cc4817006ef654354f7e9585f3f0f497ad6e572e66f4"),
        "Haswell": ("f26a3ca597684150764e62ff1194abb9d2d4025197dac055d89c6170cd083d54",
                    "4c93b72880ecca4047c5d36e2caf8462cbf840b64fffa41e8a35e5f92a4213b7"),
    },
    ("parallel-iterative", "iqn-ils"): {
        "SkylakeX": ("2aca5981750c97eba611a45d9d759ea029362bd966e0c139d4a9abf6b45987cd",
                     "8f669039fab4fd3cdd8775e532d980a03db967c86d1355d166ee2fe81c2fe2b9"),
        "Haswell": ("2aca5981750c97eba611a45d9d759ea029362bd966e0c139d4a9abf6b45987cd",
                    "d9dfb283130eed4a696dc3b3895a764183fd5792d8386e137ce04ede2367c2d6"),
    },
}
MONO = "04a84338bd32498cfb91f1487aa477d3574fa272952830075095277354e361a1"  # cosim mono scenarios/short.toml
FORCES = "38bb3e847d6e4f30de5a1122e15d6aa259d42c63b15397c262036cfdfc9eca46"  # cosim forces --revolutions 3
ANALYTIC = ("-0x1.6fb646ce35a74p+5", "0x1.5da6c8c29d8acp+4", "0x1.0efa5c3ecdc17p+3")  # Altintas closed form, N
TIME_SCALES = {  # report.time_scales of short.toml; paper.toml differs only where noted
    "tooth_period_s": "0x1.5d867c3ece2a5p-9", "tool_mode_Hz": "0x1.523a47d2230a3p+10",
    "robot_mode_Hz": "0x1.616de37b615a7p+1", "workpiece_mode_Hz": "0x1.dedd0427262f4p+6",
    "tool_mass_kg": "0x1.999999999999ap-4", "ramp_time_s": "0x1.999999999999ap-5",
    "peak_accel_m_s2": "0x1.f333333333333p+0", "feed_m_s": "0x1.8f5c28f5c28f6p-5",
    "robot_zeta": "0x1.999999999999ap-3", "tool_zeta": "0x1.999999999999ap-5",
    "workpiece_zeta": "0x1.999999999999ap-5",
}
PAPER_TIME_SCALES = {**TIME_SCALES, "ramp_time_s": "0x1.999999999999ap-2", "peak_accel_m_s2": "0x1.f333333333333p-3"}


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _cli(*argv: str) -> None:
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        assert main(list(argv)) == 0


def openblas_core() -> str | None:
    """The kernel set numpy's OpenBLAS chose for this CPU (``Haswell``, ``SkylakeX``, ...), if it says."""
    libs = sorted((Path(np.__file__).parent.parent / "numpy.libs").glob("libscipy_openblas*.so"))
    for lib in libs:
        try:
            dll = ctypes.CDLL(str(lib))
        except OSError:
            continue
        for name in ("scipy_openblas_get_corename64_", "scipy_openblas_get_corename", "openblas_get_corename"):
            f = getattr(dll, name, None)
            if f is not None:
                f.restype = ctypes.c_char_p
                return str(f().decode())
    return None


def _run_hashes(tmp_path: Path, scheme: str, acceleration: str) -> tuple[str, str]:
    out = tmp_path / "run"
    _cli("run", str(SHORT), "--out", str(out), "--quiet", "--set", "cosim.macro_step_s=1e-4",
         "--set", f"cosim.scheme={scheme}", "--set", f"cosim.acceleration={acceleration}")
    return _sha256(out / "timeseries.npy"), _sha256(out / "iterations.npy")


@same_platform
@pytest.mark.parametrize(("scheme", "acceleration"), list(RUNS))
def test_cosimulation_is_bit_identical(tmp_path: Path, scheme: str, acceleration: str) -> None:
    assert _run_hashes(tmp_path, scheme, acceleration) == RUNS[scheme, acceleration]


@same_platform
@pytest.mark.parametrize(("scheme", "acceleration"), list(BLAS_RUNS))
def test_accelerated_cosimulation_is_bit_identical(tmp_path: Path, scheme: str, acceleration: str) -> None:
    core = openblas_core()
    recorded = BLAS_RUNS[scheme, acceleration]
    if core not in recorded:
        pytest.skip(f"hashes recorded for OpenBLAS cores {sorted(recorded)}, this one is {core}: its kernels may "
                    f"round otherwise")
    assert _run_hashes(tmp_path, scheme, acceleration) == recorded[core]


@same_platform
def test_monolithic_is_bit_identical(tmp_path: Path) -> None:
    _cli("mono", str(SHORT), "--out", str(tmp_path / "mono"), "--quiet", "--no-record")
    assert _sha256(tmp_path / "mono" / "timeseries.npy") == MONO


@same_platform
def test_rigid_tool_forces_are_bit_identical(tmp_path: Path) -> None:
    pytest.importorskip("pyarrow")
    _cli("forces", str(SHORT), "--csv", str(tmp_path / "f.csv"), "--revolutions", "3", "--quiet")
    assert _sha256(tmp_path / "f.csv") == FORCES


@same_platform
def test_closed_form_forces_are_bit_identical() -> None:
    from workpiece_node import analytic

    assert tuple(v.hex() for v in analytic.scenario_average_forces(load(SHORT))) == ANALYTIC


def test_time_scales_are_bit_identical() -> None:
    from cosim.tools import report

    for path, expected in ((SHORT, TIME_SCALES), (PAPER, PAPER_TIME_SCALES)):
        assert {k: float(v).hex() for k, v in report.time_scales(load(path)).items()} == expected


def test_the_algorithms_array_pieces_do_numpys_arithmetic() -> None:
    """Extrapolation and interpolation (one compiled call each) and the value at s = 1 (no reduce)
    give the same floating-point numbers as the numpy expressions they stand for, on any platform:
    every copy of the algorithm must take the same decisions from them."""
    from collections import deque

    from cosim import algorithms
    from cosim.poly import at_one

    rng = np.random.default_rng(7)
    for _ in range(2000):
        y0, y1, y2 = (rng.standard_normal(6) * 10.0 ** rng.uniform(-8, 8, 6) for _ in range(3))
        c1 = algorithms.extrapolation_coeffs(deque([y0, y1]), 2)  # a short history lowers the order
        assert np.array_equal(c1, np.stack([y0, y0 - y1]))
        c2 = algorithms.extrapolation_coeffs(deque([y0, y1, y2]), 2)
        assert np.array_equal(c2, np.stack([y0, 1.5 * y0 - 2.0 * y1 + 0.5 * y2, 0.5 * y0 - y1 + 0.5 * y2]))
        assert np.array_equal(algorithms.interpolation_coeffs(y0, y1), np.stack([y0, y1 - y0]))
        for c in (c1[:1], c1, c2):
            assert np.array_equal(at_one(c), c.sum(axis=0))
