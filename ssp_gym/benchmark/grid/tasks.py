"""The benchmark's tasks: the grid's view of the one task table,
:data:`ssp_gym.envs.registration.TASKS`, and what the grid cannot do yet on some of them.

>>> PAPER_TASKS
('NeedleReach', 'NeedlePick', 'GauzeRetrieve', 'PegTransfer')
>>> grid_problem(["NeedleRegrasp"], ["sphere"], [False, True]) is None
True
>>> has_ssp_rows("NeedleRegrasp"), has_ssp_rows("NeedlePick")
(True, True)
>>> ssp_constraints("NeedleRegrasp", ["spatial", "behavioural", "joint"])
['spatial']
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

from ssp_gym.envs.registration import TASKS, task_entry

__all__ = ["ALL_TASKS", "PAPER_TASKS", "env_id", "grid_problem", "has_ssp_rows",
           "ssp_constraints", "two_arm_note", "uncovered_note"]

#: Short task names -> registered env ids: every task of the grid.
ALL_TASKS: dict[str, str] = {t.name: t.env_id for t in TASKS if t.benchmark}
#: The paper's four tasks: the grid of a profile that names none.
PAPER_TASKS: tuple[str, ...] = tuple(t.name for t in TASKS if t.benchmark and t.paper)


def env_id(task: str) -> str:
    """The env id of a short task name (``"NeedlePick"`` -> ``"SSP/NeedlePick-v0"``)."""
    try:
        return ALL_TASKS[task]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; choose from {list(ALL_TASKS)}") from None


def grid_problem(tasks: Sequence[str], zones: Sequence[str], safety: Sequence[bool]
                 ) -> str | None:
    """What a grid of these (known) ``tasks``, ``zones`` and ``safety`` values asks that the
    package cannot do, or ``None``. The SSP rows of a task the safety layer does not cover
    (:attr:`~ssp_gym.envs.registration.TaskEntry.safety_layer` off) are left out
    of the grid (:func:`has_ssp_rows`; the report says so), so such a task needs bare rows
    (``false`` in ``safety``); random zones on a task with several arms are refused (they are
    drawn along one tool's route)."""
    uncovered = [t for t in tasks if not task_entry(t).safety_layer]
    if uncovered and False not in safety:
        return (f"safety = [true] on {uncovered}: the safety layer does not cover these tasks, "
                "so they would have no rows at all; add false to safety (their SSP rows are "
                "left out) or drop them")
    two_arm = [t for t in tasks if task_entry(t).n_arms > 1]
    if two_arm and "random" in zones:
        return (f"zones = 'random' on the two-arm tasks {two_arm}: random zones are drawn along "
                "one tool's route; use 'cylinder', 'sphere' or 'none'")
    return None


def has_ssp_rows(task: str) -> bool:
    """Whether the grid holds SSP rows for ``task`` (a name or an env id): the safety layer
    covers it (the one switch, :attr:`~ssp_gym.envs.registration.TaskEntry.safety_layer`)."""
    return task_entry(task).safety_layer


def ssp_constraints(task: str, constraints: Sequence[str]) -> list[str]:
    """The SSP row kinds of ``task`` for a grid's ``constraints``: all of them on one arm; on
    several arms only ``"spatial"`` (the filter over every arm's zones, walls and the
    instruments' clearance), once, whichever kinds the grid names: the behavioural tube
    measures one tool pose (:mod:`ssp_gym.wrappers.multi_arm`)."""
    if task_entry(task).n_arms == 1:
        return list(constraints)
    return ["spatial"] if constraints else []


def two_arm_note(env_ids: Iterable[str]) -> str | None:
    """The report's note on the two-arm tasks among ``env_ids`` (their SSP rows are the spatial
    filter over both arms; no model error columns), or ``None`` when there are none."""
    names = sorted({task_entry(e).name for e in env_ids if task_entry(e).n_arms > 1})
    if not names:
        return None
    return (f"{', '.join(names)}: two arms. Their SSP rows are the spatial filter over both arms "
            "(every arm's zone and wall rows and the instrument-to-instrument rows in one QP; "
            "the behavioural tube measures one tool, so the grid's joint and behavioural rows "
            "are this one row), and the ṡ and s error columns read n/a (the uncertainty "
            "monitor measures one arm's model).\n")


def uncovered_note(env_ids: Iterable[str]) -> str | None:
    """The report's note on the tasks among ``env_ids`` that the safety layer does not cover
    (bare rows only, no model for the error columns), or ``None`` when there are none."""
    names = sorted({task_entry(e).name for e in env_ids if not task_entry(e).safety_layer})
    if not names:
        return None
    return (f"{', '.join(names)}: bare rows only. The safety layer does not cover these tasks "
            "(TaskEntry.safety_layer): their SSP rows are left out, and there is no model to "
            "measure their ṡ and s errors with (n/a).\n")
