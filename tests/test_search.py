"""The chip-crossing search: sized from the geometry, and every miss counted in every run kind."""

from __future__ import annotations

from pathlib import Path

from cosim import scenario
from cosim.tools import monolithic
from master_node import harness
from workpiece_node.cutting import P_SEARCH

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "scenarios" / "short.toml"
FINE = 1.25e-6
# the tool enters near 0.10 s; from 0.15 s the vibration has grown enough for the fixed 64-sample
# search of old to miss passes two revolutions back (5300 misses by 0.16 s, 24000 by 0.17 s)
SETS = [f"scenario.micro_step_s={FINE}", "scenario.duration_s=0.17", "cosim.scheme=jacobi",
        "cosim.macro_step_s=1e-4"]


def test_no_misses_at_a_fine_micro_step_where_the_fixed_search_missed() -> None:
    """At 1.25e-6 s a pass two revolutions back lies ~70 samples from where the spindle angle
    puts it; the old fixed 64-sample search missed it, the geometry-sized one does not."""
    sc = scenario.load(SHORT, SETS)
    mono = monolithic.Monolithic(sc)
    assert mono.cutter.search > 64
    assert monolithic.search_misses(sc) == 0
    assert monolithic.search_misses(sc, 64) > 0  # the test bites: the old constant misses here


def test_cosimulation_counts_misses_over_accepted_steps(tmp_path: Path) -> None:
    """In-process: zero at the fine step; with a search cut short, the workpiece's count (iterations
    abandoned by restore do not count) reaches the summary and equals mono's within the cut."""
    sc = scenario.load(SHORT, SETS)
    result = harness.run(sc, tmp_path / "fine")
    assert harness.summary(sc, result, "cosim-inprocess")["chip_search_misses"] == 0

    coarse = scenario.load(SHORT, ["scenario.duration_s=0.15", "cosim.scheme=iterative", "cosim.macro_step_s=1e-5"])
    robot, wp = harness.load_participant("robot", coarse), harness.load_participant("workpiece", coarse)
    wp.cutter.params[P_SEARCH] = 6  # type: ignore[attr-defined]
    result = harness.run(coarse, tmp_path / "short-search", participants=(robot, wp))
    summary = harness.summary(coarse, result, "cosim-inprocess")
    misses = summary["chip_search_misses"]
    assert summary["counters"]["workpiece"]["chip_search_misses"] == misses
    mono = monolithic.search_misses(coarse, 6)
    assert mono > 0 and abs(misses - mono) <= 0.01 * mono, (misses, mono)
