"""benchmarks/coverage_table.py: README's coverage table counts significance both ways."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).parents[2] / "benchmarks" / "coverage_table.py"


def _table():
    spec = importlib.util.spec_from_file_location("coverage_table", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.table


_TOTALS = {"sdot_per_dim": 0.98, "s_per_dim": 1.0, "sdot_l1": 0.99, "s_l1": 1.0,
           "max_ratio_sdot": 1.5, "max_ratio_s": 0.9}


def _cov(dims: list[float], se: list[float], n_eps: int) -> dict:
    return {**_TOTALS, "num_transitions": 2000, "num_episodes": n_eps, "sdot_dims": dims,
            "s_dims": [1.0] * 3, "sdot_se": se, "s_se": [0.0] * 3}


def test_clustered_and_binomial_significance_are_counted_apart() -> None:
    # x: 28 misses of 2000 clustered in few episodes (large se): the binomial test rejects,
    # the episode-level test does not; y: the same with the misses spread (small se): both do
    summary = {"SSP/NeedleReach-v0 (position)": {"coverage_fresh": {
        "random": _cov([0.986, 0.986, 0.999], [0.007, 0.002, 0.001], 20)}}}
    rows = _table()(summary).splitlines()
    random_row = next(r for r in rows if r.startswith("| random actions |"))
    cells = [c.strip() for c in random_row.strip("|").split("|")]
    assert cells[1] == "2000 (20)"
    assert cells[4] == "2 of 6" and cells[5] == "1" and cells[6] == "2"
    # together (Holm over the 6 pairs): only y's p (about 1e-4) clears 0.05 / 6
    assert cells[7] == "1"
    assert "98.60 % (NeedleReach-v0 (position), x)" == cells[2]
    # a summary without episode counts: the binomial test in both columns
    old = {"m": {"coverage_fresh": {"random": {**_TOTALS, "num_transitions": 2000,
                                               "sdot_dims": [0.986], "s_dims": [1.0]}}}}
    old_row = next(r for r in _table()(old).splitlines() if r.startswith("| random actions |"))
    assert [c.strip() for c in old_row.strip("|").split("|")][4:] == ["1 of 2", "1", "1", "1"]


def test_coverage_check_prints_every_dimension_and_the_familywise_test() -> None:
    import subprocess
    import sys

    script = SCRIPT.parent / "coverage_check.py"
    out = subprocess.run(
        [sys.executable, str(script), "--tasks", "NeedleReach", "--behaviour", "random",
         "--episodes", "2", "--steps", "10", "--seed", "300000"],
        capture_output=True, text=True, check=True, timeout=300).stdout
    assert "SSP/NeedleReach-v0: random, 2 episodes, 20 transitions" in out
    assert "SSP/NeedleReach-v0 (position): random, 2 episodes, 20 transitions" in out
    assert out.count("e_sdot: x ") == 2 and "yaw" in out  # full pose, then position only
    assert out.count("all 12 pairs tested together (Holm") == 1
    assert out.count("all 6 pairs tested together (Holm") == 1
