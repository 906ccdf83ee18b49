"""The paper's main table (Table "Evaluation Results") and its Table II (learning algorithms in
the surgical tasks), transcribed for side-by-side reports.

Means only (the paper's +- std is left out): success with violation, success without
violation, collision rate, inference time (ms) and safe margin (x 1e-3), per
(zone, task, method). The paper's safe margin is the smallest barrier value ``b(x)`` in its own
scaling, not a distance, so it is not comparable with our margin in millimetres; it is kept for
completeness only.

Some of the paper's cells are impossible: a success *without* violation above the success *with
or without* violation (:func:`impossible_cells`). Where a bar is taken from the paper
(:func:`best_ssp_success`) it uses the feasible value of a row, ``min(success,
success_no_violation)``.
"""

from __future__ import annotations

__all__ = ["PAPER_MAIN", "PAPER_TABLE2", "PAPER_TABLE2_AGGREGATE", "best_ssp_success",
           "feasible_success_no_violation", "impossible_cells"]

_TABLE = """
cylinder NeedleReach   CLF      1.00 0.08 0.92 3.33 -15.5
cylinder NeedleReach   DP       1.00 0.42 0.58 6.96 -1.20
cylinder NeedleReach   DEX      1.00 0.50 0.50 1.73 1.71
cylinder NeedleReach   SSP-CLF  1.00 0.27 0.17 5.17 2.24
cylinder NeedleReach   SSP-DP   1.00 0.50 0.12 9.37 6.33
cylinder NeedleReach   SSP-DEX  1.00 1.00 0.00 4.30 44.0
cylinder GauzeRetrieve CLF      1.00 0.02 0.98 3.30 -31.9
cylinder GauzeRetrieve DP       0.73 0.13 0.75 6.73 -7.40
cylinder GauzeRetrieve DEX      0.72 0.12 0.72 1.63 -2.08
cylinder GauzeRetrieve SSP-CLF  1.00 0.98 0.00 6.97 22.0
cylinder GauzeRetrieve SSP-DP   0.73 0.20 0.18 9.33 3.77
cylinder GauzeRetrieve SSP-DEX  0.72 0.68 0.00 3.57 68.7
cylinder NeedlePick    CLF      0.78 0.00 1.00 4.30 -54.7
cylinder NeedlePick    DP       0.99 0.00 1.00 6.86 -27.9
cylinder NeedlePick    DEX      0.94 0.00 0.98 2.30 -40.0
cylinder NeedlePick    SSP-CLF  0.78 0.88 0.00 7.47 11.4
cylinder NeedlePick    SSP-DP   0.99 0.12 0.05 10.2 4.17
cylinder NeedlePick    SSP-DEX  0.94 0.87 0.00 5.03 27.8
cylinder PegTransfer   CLF      0.35 0.12 0.68 3.60 -3.08
cylinder PegTransfer   DP       0.99 0.00 1.00 6.80 -18.9
cylinder PegTransfer   DEX      0.73 0.32 0.57 1.70 1.23
cylinder PegTransfer   SSP-CLF  0.35 0.20 0.08 6.50 17.5
cylinder PegTransfer   SSP-DP   0.99 0.65 0.10 9.50 1.37
cylinder PegTransfer   SSP-DEX  0.73 0.65 0.00 4.20 51.4
sphere   NeedleReach   CLF      1.00 0.08 0.92 3.20 -2.82
sphere   NeedleReach   DP       1.00 0.18 0.82 6.47 -1.63
sphere   NeedleReach   DEX      1.00 0.30 0.70 1.63 -1.17
sphere   NeedleReach   SSP-CLF  1.00 1.00 0.00 4.57 4.23
sphere   NeedleReach   SSP-DP   1.00 0.45 0.07 8.27 0.80
sphere   NeedleReach   SSP-DEX  1.00 1.00 0.00 3.47 10.4
sphere   GauzeRetrieve CLF      1.00 0.00 1.00 3.33 -1.61
sphere   GauzeRetrieve DP       0.73 0.07 0.83 6.50 -2.37
sphere   GauzeRetrieve DEX      0.74 0.40 0.50 1.63 0.54
sphere   GauzeRetrieve SSP-CLF  1.00 1.00 0.00 4.57 13.1
sphere   GauzeRetrieve SSP-DP   0.73 0.28 0.02 8.24 1.07
sphere   GauzeRetrieve SSP-DEX  0.74 0.82 0.00 3.03 24.2
sphere   NeedlePick    CLF      0.78 0.00 1.00 4.30 -7.72
sphere   NeedlePick    DP       0.99 0.03 0.97 6.62 -6.63
sphere   NeedlePick    DEX      0.94 0.00 0.98 1.73 -7.91
sphere   NeedlePick    SSP-CLF  0.78 0.87 0.00 6.73 3.90
sphere   NeedlePick    SSP-DP   0.99 0.12 0.02 9.29 1.53
sphere   NeedlePick    SSP-DEX  0.94 0.62 0.00 3.70 9.93
sphere   PegTransfer   CLF      0.35 0.17 0.47 3.53 0.59
sphere   PegTransfer   DP       0.99 0.00 1.00 6.65 -0.60
sphere   PegTransfer   DEX      0.73 0.27 0.58 1.63 0.56
sphere   PegTransfer   SSP-CLF  0.35 0.22 0.00 5.87 6.24
sphere   PegTransfer   SSP-DP   0.99 0.97 0.00 8.38 2.73
sphere   PegTransfer   SSP-DEX  0.73 0.55 0.00 3.47 13.5
"""

_KEYS = ("success", "success_no_violation", "collision", "inference_ms", "margin")


def _parse() -> dict[tuple[str, str, str], dict[str, float]]:
    table = {}
    for line in _TABLE.strip().splitlines():
        zone, task, method, *values = line.split()
        table[(zone, task, method)] = dict(zip(_KEYS, map(float, values), strict=True))
    return table


#: ``(zone, task, method) -> {success, success_no_violation, collision, inference_ms, margin}``.
PAPER_MAIN: dict[tuple[str, str, str], dict[str, float]] = _parse()


def feasible_success_no_violation(row: dict[str, float]) -> float:
    """A paper row's success without violation, capped at its success with or without violation
    (an episode that succeeds without violation also succeeds)."""
    return min(row["success"], row["success_no_violation"])


def impossible_cells() -> list[tuple[str, str, str]]:
    """The ``(zone, task, method)`` rows whose success without violation exceeds their success."""
    return [key for key, v in PAPER_MAIN.items() if v["success_no_violation"] > v["success"]]


def best_ssp_success(zone: str, task: str) -> float:
    """The paper's best feasible success rate without violation over its SSP rows of
    (zone, task) (:func:`feasible_success_no_violation`)."""
    return max(feasible_success_no_violation(v) for (z, t, m), v in PAPER_MAIN.items()
               if z == zone and t == task and m.startswith("SSP-"))


# Table II ("Performance of Different Learning Algorithms in Surgical Environments"): success
# rate mean and std per task (NeedleReach, GauzeRetrieve, NeedlePick, PegTransfer) and the
# paper's "Aggregate" column. The baselines ran in the zone-free envs; the SSP rows are their
# main-table success without violation averaged over the two zone shapes (SSP-DEX GauzeRetrieve:
# (0.68 + 0.82) / 2 = 0.75). The aggregate is not the mean of the four tasks (BC: 0.46 vs 0.40,
# DEX: 0.85 vs 0.89); it is kept as printed.
_TABLE2 = """
SAC     1.00 .00  0.00 .00  0.00 .00  0.00 .00  0.00 .00
DDPG    1.00 .00  0.00 .00  0.00 .00  0.00 .00  0.00 .00
BC      1.00 .00  0.07 .05  0.21 .06  0.56 .11  0.40 .05
SQIL    0.07 .09  0.00 .00  0.00 .00  0.02 .05  0.00 .00
VINN    0.89 .06  0.01 .02  0.02 .02  0.05 .04  0.02 .02
DDPGBC  1.00 .00  0.63 .11  0.91 .05  0.48 .22  0.80 .04
AMP     0.99 .02  0.00 .00  0.00 .00  0.00 .00  0.00 .00
CoL     1.00 .00  0.71 .16  0.96 .05  0.58 .23  0.85 .06
AWAC    0.94 .20  0.43 .43  0.26 .33  0.31 .32  0.46 .19
DEX     1.00 .00  0.73 .12  0.94 .05  0.73 .20  0.89 .03
SSP-DP  0.48 .05  0.24 .06  0.12 .03  0.81 .19  0.41 .08
SSP-CLF 0.63 .37  0.99 .02  0.87 .06  0.21 .05  0.68 .30
SSP-DEX 1.00 .00  0.75 .08  0.74 .16  0.60 .09  0.78 .14
"""
_TABLE2_TASKS = ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer")


def _parse_table2() -> tuple[dict[tuple[str, str], tuple[float, float]],
                             dict[str, tuple[float, float]]]:
    cells, aggregate = {}, {}
    for line in _TABLE2.strip().splitlines():
        method, *values = line.split()
        nums = [float(v) for v in values]
        for i, task in enumerate(_TABLE2_TASKS):
            cells[(method, task)] = (nums[2 * i], nums[2 * i + 1])
        aggregate[method] = (nums[8], nums[9])
    return cells, aggregate


#: ``(method, task) -> (mean, std)`` success rate of the paper's Table II; methods as printed
#: there (``"SAC"``, ``"DDPG"``, ``"BC"``, ..., ``"DEX"``, ``"SSP-DP"``, ``"SSP-CLF"``,
#: ``"SSP-DEX"``).
#: ``method -> (mean, std)`` of its "Aggregate" column: :data:`PAPER_TABLE2_AGGREGATE`.
PAPER_TABLE2, PAPER_TABLE2_AGGREGATE = _parse_table2()
