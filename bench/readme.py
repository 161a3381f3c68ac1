"""Regenerate the README's results and performance blocks from their sources, so that no number in
them is typed by hand:

    cosim sweep scenarios/paper.toml --scheme jacobi,gauss-seidel,iterative --out runs/sweep-paper
        (h = 1e-5 .. 1e-2 s, and the converged reference in runs/sweep-paper/converged)
    cosim launch scenarios/paper.toml --out runs/launch-h1e-4 --set cosim.macro_step_s=1e-4 --no-record
    cosim mono scenarios/paper.toml --out runs/mono-timing --no-record
    cosim report runs/sweep-paper --timing-run runs/launch-h1e-4 --timing-mono runs/mono-timing
    python bench/bench.py
    python bench/bench_physics.py
    python bench/bench_accuracy.py
    python bench/readme.py

Blocks sit between ``<!-- begin generated: NAME -->`` and ``<!-- end generated: NAME -->``; the
Fig. 12 image is copied to ``docs/results/`` (``runs/`` is not versioned).
"""

from __future__ import annotations

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def section(markdown: str, title: str) -> str:
    """The body of the ``## title...`` section of a report."""
    match = re.search(rf"(?ms)^## {re.escape(title)}[^\n]*\n(.*?)(?=^## |\Z)", markdown)
    if match is None:
        raise SystemExit(f"error: no section '## {title}' in the report")
    return match.group(1).strip()


def fig12_pivot(body: str) -> str:
    """Fig. 12 data as h down, scheme across: eq. 2 absolute variant, total (coupling) [m]."""
    cells: dict[str, dict[str, str]] = {}
    schemes: list[str] = []
    for line in body.splitlines():
        parts = [p.strip() for p in line.strip().strip("|").split("|")]
        if len(parts) < 7 or parts[0] in ("scheme", "") or set(parts[0]) <= {"-"}:
            continue
        scheme, h, status, total_abs, _total, coupling_abs = parts[:6]
        if scheme not in schemes:
            schemes.append(scheme)
        cells.setdefault(h, {})[scheme] = f"{total_abs} ({coupling_abs})" if status == "ok" else f"{status}"
    rows = sorted(cells, key=float)
    out = ["| h [s] | " + " | ".join(schemes) + " |", "|---" * (len(schemes) + 1) + "|"]
    out += [f"| {h} | " + " | ".join(cells[h].get(s, "") for s in schemes) + " |" for h in rows]
    return "\n".join(out)


def replace_block(text: str, name: str, body: str) -> str:
    begin, end = f"<!-- begin generated: {name} -->", f"<!-- end generated: {name} -->"
    pattern = re.compile(rf"{re.escape(begin)}.*?{re.escape(end)}", re.S)
    if not pattern.search(text):
        raise SystemExit(f"error: README has no block {begin} ... {end}")
    return pattern.sub(lambda _: f"{begin}\n{body.strip()}\n{end}", text)


def reference_block(acc: dict) -> str:
    ref = acc["reference"]
    load = ref.get("load_average_1min_before")
    lines = [f"`{ref['command']}` ({acc['date'][:10]}, `python bench/bench_accuracy.py --only-reference`): "
             f"{ref['wall_s']:.1f} s wall on this {acc['cpus']}-core machine, levels side by side, "
             f"{ref['process_cpu_s']:.1f} s of CPU" + (f" (shared machine, load average {load:g} when it started)"
                                                       if load is not None else "") +
             ". Estimated RMS error (eq. 3) of every level and of the extrapolated reference, and the observed order "
             "from the last three levels:", "", ref["table"]]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report", type=Path, default=ROOT / "runs" / "sweep-paper" / "report.md")
    ap.add_argument("--bench", type=Path, default=ROOT / "bench" / "results" / "bench.json")
    ap.add_argument("--physics", type=Path, default=ROOT / "bench" / "results" / "physics.json")
    ap.add_argument("--accuracy", type=Path, default=ROOT / "bench" / "results" / "accuracy.json")
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = ap.parse_args()
    for path in (args.report, args.bench, args.readme):
        if not path.is_file():
            print(f"error: {path}: missing (see the commands in {Path(__file__).name})", file=sys.stderr)
            return 2
    report = args.report.read_text(encoding="utf-8")
    figures = ROOT / "docs" / "results"
    figures.mkdir(parents=True, exist_ok=True)
    shutil.copy(args.report.parent / "figures" / "fig12_mte_vs_h.png", figures / "fig12_mte_vs_h.png")
    iterations = [line for line in section(report, "Iterations per step").splitlines() if line.startswith("- ")]
    where = args.report.parent.relative_to(ROOT) if args.report.is_relative_to(ROOT) else args.report.parent
    results = "\n\n".join([
        f"From `cosim report {where}`"
        " (the commands are in `bench/readme.py`; the whole report with Figs. 4-11 is its `report.md`).",
        "### Table 2\n\n" + section(report, "Table 2"),
        "### Fig. 12: mean total error against h\n\n![Fig. 12](docs/results/fig12_mte_vs_h.png)\n\n"
        "Mean total error, eq. 2 absolute variant [m]: total, against the converged reference (coupling, against mono "
        "at the same micro step):\n\n" + fig12_pivot(section(report, "Fig. 12 data")),
        "### Findings\n\n" + section(report, "Findings"),
        "### Where our curve departs from the paper's\n\n" + section(report, "Where our curve departs"),
        "### Wall time at h = 1e-4 s\n\n" + section(report, "Wall time"),
        "### Iterations per step and energy residual\n\n" + "\n".join(iterations),
    ])
    bench = json.loads(args.bench.read_text(encoding="utf-8"))
    text = args.readme.read_text(encoding="utf-8")
    text = replace_block(text, "results", results)
    text = replace_block(text, "performance", bench["markdown"])
    if args.physics.is_file():  # python bench/bench_physics.py: forces, memory, cold start
        physics = json.loads(args.physics.read_text(encoding="utf-8"))
        text = replace_block(text, "physics", physics["table_markdown"])
    if args.accuracy.is_file():  # python bench/bench_accuracy.py: the converged reference's cost and error
        text = replace_block(text, "reference", reference_block(json.loads(args.accuracy.read_text(encoding="utf-8"))))
    args.readme.write_text(text, encoding="utf-8")
    print(f"README: results from {args.report}, performance from {args.bench} ({bench['date'][:10]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
