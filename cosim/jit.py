"""numba's ``njit`` with a compile cache that follows every kernel source file.

numba's own cache is checked against the file of the function it compiles only, so a kernel that
calls a jitted function from another module keeps running the old callee after that module
changes. Keying the cache directory on a hash of all the project's sources removes that trap.
Import ``njit`` from here in every kernel module.
"""

from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import numba

_PACKAGES = ("cosim", "robot_node", "workpiece_node", "fixture_node", "master_node")


def source_hash() -> str:
    root = Path(__file__).resolve().parent.parent
    digest = hashlib.sha1()
    for pkg in _PACKAGES:
        for path in sorted((root / pkg).glob("*.py")):
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


if "NUMBA_CACHE_DIR" not in os.environ:
    _base = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "cosim-numba"
    numba.config.CACHE_DIR = str(_base / source_hash())


def _skip_blas_probe() -> None:
    """numba's first compile or cache load in a process imports ``numba.np.arraymath``, which
    probes for a BLAS by importing ``scipy.linalg`` (0.3 s of CPU, ``numpy.f2py`` with it) only to
    pick the inner product of ``np.convolve`` and ``np.correlate``. No kernel of ours calls BLAS or
    those, so the probe is answered "none" at no cost; ``scipy.linalg`` itself imports as usual
    afterwards (np.dot or np.linalg in a kernel would still find it: numba asks again there)."""
    if "scipy.linalg" in sys.modules or "numba.np.arraymath" in sys.modules:
        return
    sys.modules["scipy.linalg"] = None  # type: ignore[assignment]  # an import of it raises ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        del sys.modules["scipy.linalg"]


_skip_blas_probe()
njit = numba.njit
