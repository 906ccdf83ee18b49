"""Usefulness of the safety filter under a fault: does it keep the robot working, not only safe?

For one fault of :data:`~ssp_gym.benchmark.stress.faults.FAULTS`, the scripted expert runs

* **filtered**: ``SafetyFilterWrapper(fault(gym.make(task, nogo=shape)), **filter_kwargs)``
  (``allow_model_mismatch=True`` where the fault changes the plant), and
* **bare**: the same fault with no zone and no filter,

on the same seeded episodes. The *usefulness ratio* is the filtered expert's safe success rate
(success at the last step and no collision at any physics substep, ``info["collision"]``)
divided by the bare expert's success rate: 1.0 means the filter costs the task nothing under
that fault. :func:`usefulness` measures it over tasks x shapes x seeds; ``benchmarks/
usefulness.py`` is the command line; ``ssp-gym stress`` reports the same ratio per fault from
its own cells (:mod:`ssp_gym.benchmark.stress.report`), through :func:`usefulness_ratio`.

A ratio is only a measure of what the filter costs where the bare reference does the task:
:func:`reference_succeeds` says whether it succeeds in at least :data:`REFERENCE_MIN_SUCCESS`
of its episodes (with a bare success of 0 the ratio is 0/0; with a few lucky successes it is
the quotient of two small counts).

>>> from ssp_gym.benchmark.stress.usefulness import usefulness
>>> table = usefulness(["none"], tasks=["SSP/NeedleReach-v0"], shapes=["sphere"], seeds=[0])
>>> sorted(table["none"])[:3]
['bare_success', 'episodes', 'filtered_collided']
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.envs.registration import TASKS

__all__ = ["NO_ZONE", "REFERENCE_MIN_SUCCESS", "USEFULNESS_BAR", "USEFULNESS_FAULTS",
           "USEFULNESS_TASKS", "reference_succeeds", "run_expert_episode", "usefulness",
           "usefulness_ratio"]

#: The ``shape`` of the usefulness reference cells (``ssp-gym stress``): no zone (``nogo=None``).
NO_ZONE = "none"
#: The faults the usefulness bar is about (issue 36).
USEFULNESS_FAULTS = ("none", "delay_1", "delay_2", "plant_step_2x", "servo_3x", "gain_1.5",
                     "noise_1mm")
#: The ratio the usefulness bar asks for under each of those faults (issue 36).
USEFULNESS_BAR = 0.9
#: The bare reference's success rate below which its ratio is not judged: the reference must
#: do the task in at least half of its episodes for the ratio to say what the filter costs.
REFERENCE_MIN_SUCCESS = 0.5


def usefulness_ratio(filtered_safe_success: float, bare_success: float) -> float:
    """The filtered safe success rate over the bare reference's success rate (``nan`` when the
    reference never succeeds)."""
    return filtered_safe_success / bare_success if bare_success > 0 else float(np.nan)


def reference_succeeds(bare_success: float) -> bool:
    """Whether a bare success rate is high enough (:data:`REFERENCE_MIN_SUCCESS`) for the
    usefulness ratio against it to be judged."""
    return bare_success >= REFERENCE_MIN_SUCCESS
#: The four tasks of the paper's table (from the task table).
USEFULNESS_TASKS: tuple[str, ...] = tuple(t.env_id for t in TASKS if t.paper)


def make_fault_env(task: str, shape: str | None, fault: str, filtered: bool,
                   seed: int | None = None, filter_kwargs: dict[str, Any] | None = None) -> Any:
    """The env of one case: the fault's plant and agent-side wrapper, the filter on top when
    ``filtered`` (with ``allow_model_mismatch`` set where the fault changes the plant)."""
    # (here, not at the top: start-up time of the command line; the safety layer loads torch)
    from ssp_gym.benchmark.stress.faults import FAULTS
    from ssp_gym.wrappers import SafetyFilterWrapper

    spec = FAULTS[fault]
    env = spec.wrap(gym.make(task, nogo=shape, **spec.make_kwargs), task, seed=seed)
    if filtered:
        kwargs = {"allow_model_mismatch": spec.mismatch, **(filter_kwargs or {})}
        env = SafetyFilterWrapper(env, **kwargs)
    return env


def run_expert_episode(env: Any, seed: int) -> dict[str, Any]:
    """One seeded episode of the scripted expert: success at the last step, colliding steps
    (``info["collision"]``, checked by the env at every physics substep), steps, and the last
    step's ``info["safety"]`` identification report (``None`` unfiltered)."""
    collisions, steps, done = 0, 0, False
    info: dict[str, Any] = {}
    with warnings.catch_warnings():  # the filter's declared-mismatch and violation warnings
        warnings.simplefilter("ignore", RuntimeWarning)
        obs, _ = env.reset(seed=seed)
        while not done:
            obs, _, terminated, truncated, info = env.step(env.unwrapped.oracle_action(obs))
            collisions += int(bool(info.get("collision", False)))
            steps += 1
            done = terminated or truncated
    safety = info.get("safety") or {}
    return {"success": bool(info.get("is_success", False)), "collision_steps": collisions,
            "steps": steps, "identification": safety.get("identification")}


def usefulness(faults: Sequence[str], *, tasks: Sequence[str] = USEFULNESS_TASKS,
               shapes: Sequence[str] = ("sphere", "cylinder"), seeds: Sequence[int] = (0, 1),
               filter_kwargs: dict[str, Any] | None = None) -> dict[str, dict[str, Any]]:
    """Per fault: ``episodes``, ``filtered_collided`` (episodes with a colliding substep),
    ``filtered_collision_steps``, ``filtered_safe_success`` and ``bare_success`` (rates) and
    ``ratio`` (their quotient; ``nan`` when the bare expert never succeeds). The bare runs use
    the same tasks and seeds with no zone (once per task and seed, shared by the shapes)."""
    out: dict[str, dict[str, Any]] = {}
    for fault in faults:
        safe = collided = collision_steps = episodes = 0
        bare_ok = bare_n = 0
        for task in tasks:
            bare = make_fault_env(task, None, fault, filtered=False, seed=0)
            for seed in seeds:
                bare_ok += int(run_expert_episode(bare, seed)["success"])
                bare_n += 1
            bare.close()
            for shape in shapes:
                env = make_fault_env(task, shape, fault, filtered=True, seed=0,
                                     filter_kwargs=filter_kwargs)
                for seed in seeds:
                    rec = run_expert_episode(env, seed)
                    episodes += 1
                    hit = rec["collision_steps"] > 0
                    collided += int(hit)
                    collision_steps += rec["collision_steps"]
                    safe += int(rec["success"] and not hit)
                env.close()
        safe_rate = safe / max(episodes, 1)
        bare_rate = bare_ok / max(bare_n, 1)
        out[fault] = {
            "episodes": episodes, "filtered_collided": collided,
            "filtered_collision_steps": collision_steps, "filtered_safe_success": safe_rate,
            "bare_success": bare_rate,
            "ratio": usefulness_ratio(safe_rate, bare_rate),
        }
    return out
