"""Macro-step sweep: one co-simulation per value of h (and per scheme), in parallel up to the
number of cores, each compared with one monolithic reference. A run that fails or diverges is
recorded as such (the paper reports values of h its solver could not process), not dropped."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from cosim import metrics


def _run(cmd: list[str], timeout_s: float) -> tuple[int, str]:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return 124, f"timed out after {timeout_s:g} s"
    tail = (proc.stderr or proc.stdout).strip().splitlines()
    return proc.returncode, tail[-1] if tail else ""


def sweep(scenario: str, hs: list[float], schemes: list[str], out: Path, sets: list[str], jobs: int | None = None,
          timeout_s: float = 3600.0) -> dict[str, Any]:
    out.mkdir(parents=True, exist_ok=True)
    base = [sys.executable, "-m", "cosim.cli"]
    setargs = [x for kv in sets for x in ("--set", kv)]
    mono = out / "mono"
    code, msg = _run([*base, "mono", scenario, "--out", str(mono), "--quiet", "--no-record", *setargs], timeout_s)
    if code != 0:
        raise RuntimeError(f"the monolithic reference failed: {msg}")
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
            result = metrics.compare(run_dir, mono)
        except metrics.CompareError as exc:
            entry.update(status="failed", reason=str(exc))
            return entry
        bounded = all(abs(v) < 1.0 for v in result["max_abs_error_m"].values())
        entry.update(status="ok" if bounded else "diverged", metrics=result)
        return entry

    with ThreadPoolExecutor(jobs or os.cpu_count() or 1) as pool:
        entries = list(pool.map(one, cases))
    summary = {"scenario": scenario, "overrides": sets, "reference": str(mono), "runs": entries}
    (out / "sweep.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary
