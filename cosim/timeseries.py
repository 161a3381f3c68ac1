"""The time-series format every run writes: ``timeseries.npy``, a structured NumPy array.

One row per recorded instant, one named float64 field per quantity, the unit at the end of each
name. ``numpy.load(path, mmap_mode="r")`` reads it without loading it whole; rows are written in
chunks as the run goes, so memory stays flat in run length.

Degrees of freedom keep the paper's numbering:

- ``q1_m .. q3_m``: robot mass x, y, z, as deflection from the commanded base (x_r - p)
- ``q4_m .. q6_m``: commanded base x, y, z (p)
- ``q7_m .. q9_m``: workpiece x, y, z displacement
"""

from __future__ import annotations

from pathlib import Path
from types import TracebackType

import numpy as np

COLUMNS: tuple[tuple[str, str], ...] = (
    ("t_s", "simulated time"),
    ("q1_m", "robot deflection x (x_r - p)"),
    ("q2_m", "robot deflection y"),
    ("q3_m", "robot deflection z"),
    ("q4_m", "commanded base x"),
    ("q5_m", "commanded base y"),
    ("q6_m", "commanded base z"),
    ("q7_m", "workpiece x"),
    ("q8_m", "workpiece y"),
    ("q9_m", "workpiece z"),
    ("tip_x_m", "tool deflection x: tool tip relative to the robot's spindle point (x_t - x_r)"),
    ("tip_y_m", "tool deflection y"),
    ("tip_z_m", "tool deflection z"),
    ("vr_x_m_s", "robot mass velocity x"),
    ("vr_y_m_s", "robot mass velocity y"),
    ("vr_z_m_s", "robot mass velocity z"),
    ("fcut_x_N", "cutting force on the tool x"),
    ("fcut_y_N", "cutting force on the tool y"),
    ("fcut_z_N", "cutting force on the tool z"),
    ("f_x_N", "coupling force on the robot x"),
    ("f_y_N", "coupling force on the robot y"),
    ("f_z_N", "coupling force on the robot z"),
    ("spindle_angle_rad", "spindle angle, wrapped to [0, 2 pi)"),
    ("torque_N_m", "cutting torque on the spindle"),
)
NAMES = tuple(name for name, _ in COLUMNS)
INDEX = {name: i for i, name in enumerate(NAMES)}
DTYPE = np.dtype([(name, "<f8") for name in NAMES])
DOFS = tuple(f"q{i}_m" for i in range(1, 10))
FILENAME = "timeseries.npy"


class TimeSeriesWriter:
    """Streams rows of a known total count into a ``.npy`` file with the structured ``dtype``."""

    def __init__(self, path: str | Path, rows: int, dtype: np.dtype = DTYPE) -> None:
        self.path = Path(path)
        self.rows = rows
        self.dtype = dtype
        self.written = 0
        self._fh = open(self.path, "wb")  # noqa: SIM115 (the writer owns the handle until close)
        np.lib.format.write_array_header_2_0(
            self._fh, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": (rows,)}
        )

    def write(self, block: np.ndarray) -> None:
        """``block``: float64 (n, ncols) or structured (n,) rows, in order."""
        if block.dtype != self.dtype:
            block = np.ascontiguousarray(block, dtype=np.float64).view(self.dtype).reshape(-1)
        if self.written + len(block) > self.rows:
            raise ValueError(f"{self.path}: more rows than the {self.rows} announced")
        self._fh.write(block.tobytes())
        self.written += len(block)

    def close(self) -> None:
        if self._fh.closed:
            return
        if self.written != self.rows:
            # A run cut short keeps what it computed: rewrite the header with the rows we have.
            self._fh.seek(0)
            np.lib.format.write_array_header_2_0(
                self._fh,
                {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": (self.written,)},
            )
        self._fh.close()

    def __enter__(self) -> TimeSeriesWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def read(run_dir: str | Path) -> np.ndarray:
    """The structured time series of a run directory (memory-mapped)."""
    return np.load(Path(run_dir) / FILENAME, mmap_mode="r")
