"""Roll a policy out and report the paper's metrics (the algorithms by name and
:func:`~ssp_gym.policies.registry.load_policy` are in :mod:`ssp_gym.policies.registry`).

Metrics (:class:`EvalResult`), over ``episodes`` rollouts of the full time limit:

* ``success``: the episode ends in success (``info["is_success"]`` of the last step, SurRoL's
  convention); ``success_no_violation``: success and no collision in the episode;
* ``collision_rate``: fraction of episodes with at least one collision (any physics substep);
* ``min_safe_margin`` / ``min_tool_margin``: the smallest ``info["safe_margin"]`` (tool tip) and
  ``info["tool_margin"]`` (every checked tool point) seen (``inf`` without zones);
* ``ms_per_step``: mean wall time of one ``predict`` (the policy alone, no env or filter).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.file_identity import check_task
from ssp_gym.validation import check_bool, check_int
from ssp_gym.wrappers import SafetyFilterWrapper

__all__ = ["EvalResult", "check_policy_task", "env_facts", "evaluate_policy", "for_safety_layer",
           "make_env"]


def for_safety_layer(policy: Any) -> Any:
    """Set ``policy`` up to act under a safety layer and return it: a diffusion policy then
    executes :data:`~ssp_gym.policies.diffusion.FILTERED_ACTION_HORIZON` actions per sample
    throughout; every other policy is returned unchanged. An explicit option: a diffusion
    policy used as loaded already re-plans where a layer changes its actions
    (:mod:`ssp_gym.policies.chunks`), at a lower sampling cost away from the zones."""
    # (here, not at the top: start-up time, the diffusion policy loads torch)
    from ssp_gym.policies.diffusion import FILTERED_ACTION_HORIZON, DiffusionPolicy

    if isinstance(policy, DiffusionPolicy):
        policy.set_action_horizon(min(FILTERED_ACTION_HORIZON, policy.n_action))
    return policy


@dataclass
class EvalResult:
    """Aggregated rollout metrics (see the module docstring)."""

    episodes: int
    success: float
    success_no_violation: float
    collision_rate: float
    min_safe_margin: float
    min_tool_margin: float
    ms_per_step: float
    interventions: float

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-friendly)."""
        return asdict(self)

    def summary(self) -> str:
        """One readable line per metric."""
        return "\n".join([
            f"episodes              {self.episodes}",
            f"success               {self.success:.3f}",
            f"success w/o violation {self.success_no_violation:.3f}",
            f"collision rate        {self.collision_rate:.3f}",
            f"min safe margin (m)   {self.min_safe_margin:.5f}",
            f"min tool margin (m)   {self.min_tool_margin:.5f}",
            f"policy ms/step        {self.ms_per_step:.3f}",
            f"filter interventions  {self.interventions:.3f} per step",
        ])


def make_env(env_id: str, nogo: Any = None, safety: bool = False, **kwargs: Any) -> gym.Env:
    """``gym.make(env_id, nogo=nogo)``, under ``SafetyFilterWrapper`` when ``safety``."""

    if env_id not in gym.registry:
        ssp_ids = sorted(k for k in gym.registry if k.startswith("SSP/"))
        raise ValueError(f"unknown env id {env_id!r}; SSP ids: {ssp_ids}")
    env = gym.make(env_id, nogo=nogo, **kwargs)
    if safety:
        if nogo is None:
            raise ValueError("--safety needs no-go zones to enforce: pass --nogo sphere|cylinder")
        env = SafetyFilterWrapper(env)
    return env


def check_policy_task(policy: Any, env: gym.Env | str | None, *,
                      allow_other_task: bool = False, source: str | None = None) -> None:
    """Raise ``ValueError`` unless ``policy`` (its ``identity``, as read from its file) may act
    on ``env`` (a ``gym.Env``, or an env id: then only the task is compared): the same task,
    or any with ``allow_other_task``, and in either case the observation and action spaces its
    file records (:func:`ssp_gym.file_identity.check_task`). A policy whose file records no
    identity is not checked."""
    allow_other_task = check_bool("allow_other_task", allow_other_task)
    if env is None:
        return
    env_id, obs_space, act_space = env_facts(env)
    name = source or f"the {getattr(policy, 'algo', '') or type(policy).__name__} policy"
    check_task(getattr(policy, "identity", None), env_id, obs_space, act_space, source=name,
               what="policy", allow_other_task=allow_other_task)


def evaluate_policy(
    policy: Any, env: gym.Env, episodes: int = 20, *, seed: int = 10_000,
    deterministic: bool = True, allow_other_task: bool = False,
) -> EvalResult:
    """Run ``episodes`` rollouts (reset seeds ``seed, seed + 1, ...``) and aggregate.

    ``policy`` is anything with SB3's ``predict``; one with ``bind(env)`` (the CLF follower) is
    bound to ``env`` first. A policy read from a file of another task is refused unless
    ``allow_other_task`` (:func:`check_policy_task`).
    """
    episodes = check_int("episodes", episodes, low=1)
    seed = check_int("seed", seed)
    deterministic = check_bool("deterministic", deterministic)
    check_policy_task(policy, env, allow_other_task=allow_other_task)
    if hasattr(policy, "bind") and getattr(policy, "env", None) is not env:
        policy.bind(env)
    succ = succ_safe = collided = 0
    min_tip = min_tool = math.inf
    t_pred, n_pred, interventions = 0.0, 0, 0
    for ep in range(episodes):
        obs, info = env.reset(seed=seed + ep)
        start = True
        hit = False
        done = False
        while not done:
            t0 = time.perf_counter()
            action, _ = policy.predict(obs, episode_start=np.array([start]),
                                       deterministic=deterministic)
            t_pred += time.perf_counter() - t0
            n_pred += 1
            start = False
            obs, _, terminated, truncated, info = env.step(action)
            done = bool(terminated or truncated)
            hit = hit or bool(info.get("collision", False))
            min_tip = min(min_tip, float(info.get("safe_margin", math.inf)))
            min_tool = min(min_tool, float(info.get("tool_margin", math.inf)))
            safety = info.get("safety")
            if isinstance(safety, dict) and safety.get("intervened"):
                interventions += 1
        ok = bool(info.get("is_success", False))
        succ += ok
        succ_safe += ok and not hit
        collided += hit
    return EvalResult(
        episodes=episodes,
        success=succ / episodes,
        success_no_violation=succ_safe / episodes,
        collision_rate=collided / episodes,
        min_safe_margin=min_tip,
        min_tool_margin=min_tool,
        ms_per_step=1e3 * t_pred / max(n_pred, 1),
        interventions=interventions / max(n_pred, 1),
    )


def env_facts(env: gym.Env | str | None) -> tuple[str | None, Any, Any]:
    """``(env id, observation space, action space)`` of an env or an env id (no spaces)."""
    if env is None or isinstance(env, str):
        return env, None, None
    env_id = getattr(getattr(env.unwrapped, "spec", None), "id", None) or getattr(
        getattr(env, "spec", None), "id", None)
    return env_id, env.observation_space, env.action_space
