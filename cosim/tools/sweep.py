"""Macro-step sweep: one co-simulation per value of h (and per scheme), in parallel up to the
number of cores, each compared with one monolithic reference (the coupling error) and, unless
told not to, with a converged reference (``cosim reference``: the total error, and the
discretisation error of that mono). A run that fails or diverges is recorded as such (the paper
reports values of h its solver could not process), not dropped."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from cosim.tools import metrics

# the paper's Fig. 12 range, up to where it calls the error erratic (above 1e-3 s)
DEFAULT_HS = (1e-5, 2e-5, 5e-5, 1e-4, 2e-4, 5e-4, 1e-3, 2e-3, 5e-3, 1e-2)

def _run(cmd: list[str], timeout_s: float) -> tuple[int, str]:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return 124, f"timed out after {timeout_s:g} s"
    tail = (proc.stderr or proc.stdout).strip().splitlines()
    return proc.returncode, tail[-1] if tail else ""


def sweep(scenario: str, hs: list[float], schemes: list[str], out: Path, sets: list[str], jobs: int | None = None,
          timeout_s: float = 3600.0, converged: Path | None | bool = True) -> dict[str, Any]:
    """``converged``: True computes one into OUT/converged, a path uses that one, False none."""
    out.mkdir(parents=True, exist_ok=True)
    base = [sys.executable, "-m", "cosim.cli"]
    setargs = [x for kv in sets for x in ("--set", kv)]
    mono = out / "mono"
    code, msg = _run([*base, "mono", scenario, "--out", str(mono), "--quiet", "--no-record", *setargs], timeout_s)
    if code != 0:
        raise RuntimeError(f"the monolithic reference failed: {msg}")
    conv: Path | None = None
    if converged is True:
        conv = out / "converged"
        code, msg = _run([*base, "reference", scenario, "--out", str(conv), "--quiet", *setargs], timeout_s)
        if code != 0:
            raise RuntimeError(f"the converged reference failed: {msg}")
    elif converged:
        conv = Path(converged)
    cases = [(scheme, h) for scheme in schemes for h in hs]

    def one(case: tuple[str, float]) -> dict[str, Any]:
        scheme, h = case
        run_dir = out / f"{scheme}_h{h:g}"
        code, msg = _run([*base, "run", scenario, "--out", str(run_dir), "--quiet", "--scheme", scheme, "--h", repr(h),
                          *setargs], timeout_s)
        entry: dict[str, Any] = {"scheme": scheme, "h": h, "dir": str(run_dir)}
        if code != 0:
            entry.update(status="failed", reason=msg, exit_code=code)
            return entry
        try:
            result = metrics.split(run_dir, mono, conv) if conv else metrics.compare(run_dir, mono)
        except metrics.CompareError as exc:
            entry.update(status="failed", reason=str(exc))
            return entry
        bounded = all(abs(v) < 1.0 for v in result["max_abs_error_m"].values())
        entry.update(status="ok" if bounded else "diverged", metrics=result)
        return entry

    with ThreadPoolExecutor(jobs or os.cpu_count() or 1) as pool:
        entries = list(pool.map(one, cases))
    summary = {"scenario": scenario, "overrides": sets, "reference": str(mono),
               "converged": str(conv) if conv else None, "runs": entries}
    (out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary
