"""The benchmark's names and row order, shared by its tables
(:mod:`~ssp_gym.benchmark.grid.report`) and figures (:mod:`~ssp_gym.benchmark.grid.figures`):
the paper's task order, the methods' display names (:func:`method_name`), the order of zones,
constraint sets and rows.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

__all__ = ["ALGO_NAMES", "CONSTRAINT_ORDER", "TASK_ORDER", "cell_constraints", "method_name",
           "row_order"]

#: Paper's task order and the display names of the algorithms.
TASK_ORDER = ("NeedleReach", "GauzeRetrieve", "NeedlePick", "PegTransfer")
ALGO_NAMES = {"clf": "CLF", "dp": "DP", "dex": "DEX", "bc": "BC", "sac": "SAC+HER",
              "td3": "TD3+HER", "ddpg": "DDPG+HER", "ppo": "PPO", "expert": "Expert",
              "adversary": "Adversary"}
ALGO_ORDER = tuple(ALGO_NAMES)
#: Order of the rows of one policy: bare, then each set of constraints.
CONSTRAINT_ORDER = ("none", "spatial", "behavioural", "joint")
#: The zone axis values in the order of the tables.
_ZONE_ORDER = ("cylinder", "sphere", "random", "none")


def method_name(algo: str, safety: bool, constraints: str = "joint") -> str:
    """``("dp", True)`` -> ``"SSP-DP"`` (the paper's naming: the joint QP);
    ``("dp", True, "spatial")`` -> ``"SSP-DP (spatial)"``, ``"SSP-DP (behavioural)"``; a
    custom policy keeps its name (``("mine", True)`` -> ``"SSP-mine"``)."""
    name = ALGO_NAMES.get(algo, algo)  # a custom policy keeps its own name
    if not safety:
        return name
    return f"SSP-{name}" if constraints == "joint" else f"SSP-{name} ({constraints})"


def cell_constraints(cell: dict[str, Any]) -> str:
    """What a cell's safety layer enforced (``"none"`` bare; a cell written before the
    constraints axis existed was spatial)."""
    return cell.get("constraints", "spatial") if cell["safety"] else "none"


def _index(order: Sequence[str], value: str) -> int:
    return order.index(value) if value in order else len(order)


def row_order(row: dict[str, Any]) -> tuple[Any, ...]:
    """A rollout or summary row's place in the tables: zone, task, bare before SSP, constraint
    set, algorithm, seed, rollout."""
    kind = row.get("constraints", "spatial" if row["safety"] else "none")  # as summarise
    return (_index(_ZONE_ORDER, row["zone"]), _index(TASK_ORDER, row["task"]),
            bool(row["safety"]), _index(CONSTRAINT_ORDER, kind), _index(ALGO_ORDER, row["algo"]),
            row.get("seed", 0), row.get("rollout", 0))
