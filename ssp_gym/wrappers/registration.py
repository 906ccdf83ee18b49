"""Registered safe variants: the whole filtered stack from one ``gym.make`` call.

``import ssp_gym`` registers, next to every SSP task, a safe variant whose entry point
(:func:`make_safe_env`) makes the task and wraps it in
:class:`~ssp_gym.wrappers.SafetyFilterWrapper`:

=============================  ===========================
safe variant                   task
=============================  ===========================
``SSP/SafeNeedleReach-v0``     ``SSP/NeedleReach-v0``
``SSP/SafeNeedlePick-v0``      ``SSP/NeedlePick-v0``
``SSP/SafeGauzeRetrieve-v0``   ``SSP/GauzeRetrieve-v0``
``SSP/SafePegTransfer-v0``     ``SSP/PegTransfer-v0``
``SSP/SafePathFollow-v0``      ``SSP/PathFollow-v0``
``SSP/SafeNeedleRegrasp-v0``   ``SSP/NeedleRegrasp-v0``
``SSP/SafeBiPegTransfer-v0``   ``SSP/BiPegTransfer-v0``
=============================  ===========================

Keywords: every task keyword (``nogo=``, ``path=``, ``render_mode=``, ...) goes to the task;
``safety_kwargs={...}`` goes to :class:`~ssp_gym.wrappers.SafetyFilterWrapper` (``gamma``,
``margin``, ``dynamics``, ...); ``monitor_kwargs={...}`` (default ``None``: no monitor) puts an
:class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` inside the filter, feeding it grown bounds;
``safety=False`` gives the bare task (same id and keywords, for A/B comparisons).

>>> import gymnasium as gym, ssp_gym
>>> env = gym.make("SSP/SafeNeedlePick-v0", nogo="cylinder", safety_kwargs={"gamma": 8.0})
>>> type(env).__name__, env.unwrapped.spec.id
('SafetyFilterWrapper', 'SSP/SafeNeedlePick-v0')
>>> [w.name for w in env.spec.additional_wrappers], env.spec.id
(['SafetyFilterWrapper'], 'SSP/NeedlePick-v0')
>>> rebuilt = gym.make(env.spec)  # the same stack: the task, then the recorded wrappers
>>> type(rebuilt).__name__, rebuilt.spec == env.spec
('SafetyFilterWrapper', True)

Why ``env.spec`` names the task: the safety wrappers look up the shipped model (and check a
model against the env) by the env's id, and there are models for the tasks, not for the safe
ids. So the entry point makes the task with ``gym.make(task_id)`` and pins that spec on it
before the outer ``gym.make`` writes the safe id into ``env.unwrapped.spec``. ``env.spec`` is
then "the task + the recorded wrappers" (:class:`gymnasium.utils.RecordConstructorArgs`), which
``gym.make(env.spec)`` rebuilds; ``env.unwrapped.spec`` keeps the safe id and the keywords as
given. Arguments the wrappers do not record (model objects, barrier objects, functions) are not
in the spec; pass a checkpoint path as ``dynamics`` to keep the spec complete.

No keyword on the *task* ids (``gym.make("SSP/NeedlePick-v0", safety=True)``): the task entry
points live in :mod:`ssp_gym.envs`, which knows nothing of the safety layer.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from ssp_gym.envs.registration import TASKS

__all__ = ["SAFE_ENV_IDS", "make_safe_env", "register_safe_envs", "safe_id"]

#: Safe variant id -> task id: every task the safety layer covers (the task table's
#: ``safety_layer``).
SAFE_ENV_IDS: dict[str, str] = {f"SSP/Safe{t.name}-v0": t.env_id for t in TASKS if t.safety_layer}


def safe_id(task_id: str) -> str:
    """The safe variant of a task id: ``"SSP/NeedlePick-v0"`` -> ``"SSP/SafeNeedlePick-v0"``."""
    for safe, task in SAFE_ENV_IDS.items():
        if task == task_id:
            return safe
    raise ValueError(f"no safe variant of {task_id!r}; there are {sorted(SAFE_ENV_IDS.values())}")


def make_safe_env(
    task_id: str,
    *,
    safety: bool = True,
    safety_kwargs: dict[str, Any] | None = None,
    monitor_kwargs: dict[str, Any] | None = None,
    **task_kwargs: Any,
) -> gym.Env:
    """Make ``task_id`` and wrap it in the safety layer (the safe variants' entry point).

    Args:
        task_id: the task to make (the safe ids pass theirs, see :data:`SAFE_ENV_IDS`).
        safety: ``False`` returns the bare task (``gym.make(task_id, **task_kwargs)``).
        safety_kwargs: keyword arguments of :class:`~ssp_gym.wrappers.SafetyFilterWrapper`.
        monitor_kwargs: ``None`` (no monitor) or the keyword arguments of an
            :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` placed inside the filter.
        **task_kwargs: the task's keywords (``nogo=``, ``path=``, ``render_mode=``,
            ``max_episode_steps=``, ...), passed to ``gym.make(task_id, ...)``.

    >>> env = make_safe_env("SSP/NeedleReach-v0", nogo="sphere")
    >>> obs, info = env.reset(seed=0)
    >>> _, _, _, _, info = env.step(env.action_space.sample())
    >>> "safety" in info
    True
    """
    if task_id not in gym.registry:
        raise ValueError(f"unknown task {task_id!r}; is ssp_gym imported?")
    for name, value in (("safety_kwargs", safety_kwargs), ("monitor_kwargs", monitor_kwargs)):
        if value is not None and not isinstance(value, dict):
            raise TypeError(f"{name} must be a dict of keyword arguments, got {value!r}")
    env = gym.make(task_id, **task_kwargs)
    if not safety:
        return env
    # Pin the task's spec on the task stack (each wrapper caches its spec): the outer gym.make
    # of the safe id then sets env.unwrapped.spec to the safe id, and the safety layer would
    # look for a shipped model of that id (see the module docstring).
    if env.spec is None:  # pragma: no cover - gym.make always sets one
        raise RuntimeError(f"gym.make({task_id!r}) gave an env without a spec")
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.wrappers.layer import SafetyFilterWrapper
    from ssp_gym.wrappers.monitor import UncertaintyMonitorWrapper

    if monitor_kwargs is not None:
        env = UncertaintyMonitorWrapper(env, **monitor_kwargs)
    return SafetyFilterWrapper(env, **(safety_kwargs or {}))


def register_safe_envs() -> None:
    """Register the safe variants (idempotent; ``import ssp_gym`` calls it)."""
    for env_id, task_id in SAFE_ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(
            id=env_id,
            entry_point="ssp_gym.wrappers.registration:make_safe_env",
            kwargs={"task_id": task_id},
            # the task's own gym.make adds the time limit, the order check and the env checker
            max_episode_steps=None,
            order_enforce=False,
            disable_env_checker=True,
        )
