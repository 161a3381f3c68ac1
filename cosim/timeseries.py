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

import io
import os
import struct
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


def dtype_with(columns: list[str]) -> np.dtype:
    """The format with the columns of participants beyond the paper's two (a fixture's, say)
    after the paper's own, in the order given: the paper's runs keep ``DTYPE`` exactly."""
    extra = [c for c in dict.fromkeys(columns) if c not in INDEX]
    return DTYPE if not extra else np.dtype([(name, "<f8") for name in (*NAMES, *extra)])
FILENAME = "timeseries.npy"


class TimeSeriesWriter:
    """Streams rows of a known total count into a ``.npy`` file with the structured ``dtype``.

    The file is readable at every moment, whatever stops the process (kill -9 included): each
    ``write`` puts its rows on the kernel's page cache first, then rewrites the header's row count
    in place (the header is sized for the total up front). A write that fails half-way (a full
    disk) is not counted and is overwritten by the next; ``close`` cuts the file to the rows
    counted. Errors are :class:`OSError` naming the file.
    """

    def __init__(self, path: str | Path, rows: int, dtype: np.dtype = DTYPE) -> None:
        self.path = Path(path)
        self.rows = rows
        self.dtype = dtype
        self.written = 0
        self._size = len(header(dtype, rows))
        self._fd: int | None = None
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            self._pwrite(header(dtype, 0, self._size), 0)
        except OSError:
            self.close()
            raise

    def _pwrite(self, data: bytes | memoryview, offset: int) -> None:
        assert self._fd is not None
        view = memoryview(data).cast("B")
        try:
            while view:
                n = os.pwrite(self._fd, view, offset)
                view, offset = view[n:], offset + n
        except OSError as exc:
            raise OSError(exc.errno, exc.strerror, str(self.path)) from None

    def write(self, block: np.ndarray) -> None:
        """``block``: float64 (n, ncols) or structured (n,) rows, in order."""
        if block.dtype != self.dtype:
            block = np.ascontiguousarray(block, dtype=np.float64).view(self.dtype).reshape(-1)
        if self.written + len(block) > self.rows:
            raise ValueError(f"{self.path}: more rows than the {self.rows} announced")
        if not len(block):
            return
        self._pwrite(np.ascontiguousarray(block).data, self._size + self.written * self.dtype.itemsize)
        self.written += len(block)
        self._pwrite(header(self.dtype, self.written, self._size), 0)

    def truncate(self, rows: int) -> None:
        """Keep the first ``rows`` rows only (another output of the run holds no more)."""
        if rows < self.written:
            self.written = rows
            self._pwrite(header(self.dtype, rows, self._size), 0)

    def close(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            os.ftruncate(fd, self._size + self.written * self.dtype.itemsize)
        finally:
            os.close(fd)

    def __enter__(self) -> TimeSeriesWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def header(dtype: np.dtype, rows: int, size: int = 0) -> bytes:
    """The ``.npy`` (version 2.0) header of ``rows`` rows of ``dtype``, padded with spaces to
    ``size`` bytes (a header for fewer rows fits in the space of one for more)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_2_0(
        buf, {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": (rows,)})
    data = buf.getvalue()
    pad = size - len(data)
    if pad <= 0:
        return data
    text = data[12:-1] + b" " * pad + b"\n"
    return data[:8] + struct.pack("<I", len(text)) + text


def read_header(path: str | Path) -> tuple[np.dtype, int, int]:
    """(dtype, rows announced, header size in bytes) of a one-dimensional ``.npy`` file."""
    fmt = np.lib.format
    with open(path, "rb") as fh:
        version = fmt.read_magic(fh)
        read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
        shape, _, dtype = read(fh)
        return dtype, int(shape[0]) if shape else 0, fh.tell()


def count(path: str | Path) -> int:
    """The rows a ``.npy`` file's header announces (0 if there is no readable file)."""
    try:
        return read_header(path)[1]
    except (OSError, ValueError):
        return 0


def read(run_dir: str | Path) -> np.ndarray:
    """The structured time series of a run directory (memory-mapped)."""
    return np.load(Path(run_dir) / FILENAME, mmap_mode="r")
