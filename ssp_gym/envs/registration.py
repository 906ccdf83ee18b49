"""Gymnasium registration of the SSP environments (imported by ``import ssp_gym``), and the one
table of the SSP tasks (:data:`TASKS`) that the rest of the package reads: their ids, entry
points, number of arms, and where they take part (the benchmark grid, the paper's tables, the
safety layer).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import gymnasium as gym

__all__ = ["ENV_IDS", "MAX_EPISODE_STEPS", "TASKS", "TaskEntry", "register_envs", "task_entry",
           "task_name"]


@dataclass(frozen=True)
class TaskEntry:
    """One SSP task.

    Attributes:
        name: the short name (``"NeedlePick"``); the env id is ``SSP/<name>-v0``.
        entry_point: the env class, ``"module:Class"``.
        n_arms: the PSMs it drives (the action has 5 entries per arm).
        paper: one of the paper's four tasks (the benchmark's default grid).
        benchmark: a task of the benchmark grid (``ssp-gym benchmark``'s ``tasks``; the path
            task has an experiment of its own).
        safety_layer: :class:`~ssp_gym.wrappers.SafetyFilterWrapper` covers it, so the grid
            may hold SSP rows for it. The two-arm tasks do not have one yet: the switch to
            turn on when they do.
    """

    name: str
    entry_point: str
    n_arms: int = 1
    paper: bool = False
    benchmark: bool = True
    safety_layer: bool = True

    @property
    def env_id(self) -> str:
        """The registered id, ``SSP/<name>-v0``."""
        return f"SSP/{self.name}-v0"


#: Every SSP task. Episodes last 100 control steps (10 s at ``control_dt`` 0.1 s).
TASKS: tuple[TaskEntry, ...] = (
    TaskEntry("NeedleReach", "ssp_gym.envs.tasks:NeedleReachEnv", paper=True),
    TaskEntry("NeedlePick", "ssp_gym.envs.tasks:NeedlePickEnv", paper=True),
    TaskEntry("GauzeRetrieve", "ssp_gym.envs.tasks:GauzeRetrieveEnv", paper=True),
    TaskEntry("PegTransfer", "ssp_gym.envs.tasks:PegTransferEnv", paper=True),
    TaskEntry("PathFollow", "ssp_gym.envs.tasks:PathFollowEnv", benchmark=False),
    TaskEntry("NeedleRegrasp", "ssp_gym.envs.tasks:NeedleRegraspEnv", n_arms=2),
    TaskEntry("BiPegTransfer", "ssp_gym.envs.tasks:BiPegTransferEnv", n_arms=2),
)
#: Registered id -> entry point.
ENV_IDS: dict[str, str] = {t.env_id: t.entry_point for t in TASKS}
_BY_NAME: dict[str, TaskEntry] = {t.name: t for t in TASKS}

MAX_EPISODE_STEPS = 100


def task_entry(task: str) -> TaskEntry:
    """The :class:`TaskEntry` of a short name (``"NeedlePick"``) or an env id
    (``"SSP/NeedlePick-v0"``).

    Raises:
        ValueError: not an SSP task (lists them).
    """
    for t in TASKS:
        if task in (t.name, t.env_id):
            return t
    raise ValueError(f"unknown SSP task {task!r}; the tasks are {[t.name for t in TASKS]}")


def task_name(env_id: str) -> str:
    """The short task name of an SSP env id, the one place that maps ids to names, read from
    :data:`TASKS`: ``"SSP/NeedlePick-v0"``, ``"NeedlePick-v0"`` and ``"NeedlePick"`` all give
    ``"NeedlePick"``. A version names one registered id exactly (``"SSP/NeedlePick-v1"`` is
    refused). The filtered variant of a task the safety layer covers
    (``"SSP/SafeNeedlePick-v0"``, registered by :mod:`ssp_gym.wrappers.registration`) gives its
    task too: policies act on the same observations.

    Raises:
        ValueError: not an SSP task (lists the registered ids and the tasks).
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be an SSP env id such as 'SSP/NeedlePick-v0', got "
                         f"{env_id!r}")
    names = _BY_NAME
    name = env_id.removeprefix("SSP/")
    versioned = re.fullmatch(r"(.+)-v(\d+)", name)
    if versioned is not None:
        name = versioned.group(1) if versioned.group(2) == "0" else ""
    if name.startswith("Safe") and name[4:] in names and names[name[4:]].safety_layer:
        name = name[4:]
    if name not in names:
        ids = sorted([t.env_id for t in TASKS]
                     + [f"SSP/Safe{t.name}-v0" for t in TASKS if t.safety_layer])
        raise ValueError(f"unknown SSP task: {env_id!r} is not an SSP task; the tasks are "
                         f"{list(names)} (registered ids: {ids})")
    return name


def register_envs() -> None:
    """Register every SSP environment id with Gymnasium (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS)
