"""The transcribed paper table: its impossible cells and the feasible bar."""

from __future__ import annotations

from ssp_gym.benchmark.grid.paper import (
    PAPER_MAIN,
    best_ssp_success,
    feasible_success_no_violation,
    impossible_cells,
)


def test_impossible_cells_are_the_papers_known_ones() -> None:
    bad = set(impossible_cells())
    assert ("sphere", "GauzeRetrieve", "SSP-DEX") in bad
    assert all(PAPER_MAIN[k]["success_no_violation"] > PAPER_MAIN[k]["success"] for k in bad)
    assert all(feasible_success_no_violation(PAPER_MAIN[k]) == PAPER_MAIN[k]["success"]
               for k in bad)


def test_bar_uses_the_feasible_value() -> None:
    for zone in ("cylinder", "sphere"):
        for task in ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer"):
            rows = [v for (z, t, m), v in PAPER_MAIN.items()
                    if z == zone and t == task and m.startswith("SSP-")]
            assert best_ssp_success(zone, task) == max(
                min(v["success"], v["success_no_violation"]) for v in rows)
            assert best_ssp_success(zone, task) <= max(v["success_no_violation"] for v in rows)
