"""Evaluate one grid cell: a policy on one task and zone shape, bare or under the safety layer.

Every rollout gives one row of the paper's metrics (:data:`ROLLOUT_FIELDS`):

* ``success``: the episode ends in success (``info["is_success"]`` of the last of its 100 steps);
  ``collision``: the tool touched a zone at some physics substep (the env checks 5 tool points
  per substep); ``success_no_violation``: both success and no collision;
* ``inference_ms``: mean time per step of the policy's ``predict`` **plus** the safety layer
  (everything the filter wrapper does on top of the env's own step, measured by clocking the env
  inside the wrapper and the wrapper from outside); ``policy_ms`` and ``filter_ms`` separately;
* ``safe_margin_mm``: the smallest signed distance (mm) of any checked tool point to a zone
  along the trajectory (negative: inside), the paper's "smallest b(x) along a trajectory" in a
  unit that means the same for spheres and cylinders; ``tip_margin_mm`` the tool tip's;
* ``sdot_error`` / ``s_error``: the dynamics model's derivative and one-step state prediction
  errors on the real transitions, ``E = ||.||_1`` over the state (the paper's uncertainty
  metrics), their maximum over the steps of the episode as the paper defines them, and
  ``sdot_error_mean`` / ``s_error_mean`` their mean over the steps (measured by
  :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper` with the env's shipped full-pose model,
  on the action really applied);
* ``interventions``: fraction of steps where the filter changed the action.

Rollout ``r`` of seed ``k`` resets the env with seed ``10_000 + 1000 k + r``, the same episodes
for every policy and for bare and filtered runs.
"""

from __future__ import annotations

import math
import time
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["ROLLOUT_FIELDS", "evaluate_cell", "load_bench_policy", "reset_seed"]

#: Per-rollout numbers (columns of ``rollouts.csv`` after the cell keys).
ROLLOUT_FIELDS: tuple[str, ...] = (
    "success", "collision", "success_no_violation", "inference_ms", "policy_ms", "filter_ms",
    "safe_margin_mm", "tip_margin_mm", "sdot_error", "s_error", "sdot_error_mean",
    "s_error_mean", "interventions",
    "colliding_steps", "steps",
)


def reset_seed(seed: int, rollout: int) -> int:
    """The env reset seed of rollout ``rollout`` of seed ``seed``."""
    return 10_000 + 1000 * int(seed) + int(rollout)


class _StepClock(gym.Wrapper):
    """Adds the wall time of the inner ``step`` to ``seconds``."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.seconds = 0.0

    def step(self, action: Any) -> Any:
        t0 = time.perf_counter()
        out = self.env.step(action)
        self.seconds += time.perf_counter() - t0
        return out


def load_bench_policy(algo: str, path: str | None, clf: dict[str, Any] | None = None) -> Any:
    """The policy object of a cell: scripted ones are built (the CLF follower with the keywords
    ``clf``), trained ones loaded from ``path``."""
    from ssp_gym.benchmark.scripted import AdversaryPolicy, ExpertPolicy

    if algo == "expert":
        return ExpertPolicy()
    if algo == "adversary":
        return AdversaryPolicy()
    if algo == "clf":
        from ssp_gym.policies import CLFPolicy

        return CLFPolicy(**(clf or {}))
    if path is None:
        raise ValueError(f"policy {algo!r} needs a trained policy file")
    from ssp_gym.policies import load_policy

    return load_policy(path, algo)


def _zone_record(env: gym.Env) -> list[dict[str, Any]]:
    zones = getattr(env.unwrapped, "zones", ())
    return [z.to_dict() for z in zones]


def evaluate_cell(cell: dict[str, Any]) -> dict[str, Any]:
    """Roll out one cell and return ``{"cell": cell, "rows": [...], "trajectory": {...}}``.

    ``cell`` holds ``task`` (env id), ``zone``, ``algo``, ``safety``, ``seed``, ``rollouts``,
    ``policy_path`` (trained policies), ``filter`` (``SafetyFilterWrapper`` keywords), ``clf``
    (optional: ``CLFPolicy`` keywords) and ``record`` (store rollout 0's trajectory: tip
    positions, tool margins, interventions).
    """
    import torch

    import ssp_gym  # noqa: F401  (registers the ids)
    from ssp_gym.wrappers import SafetyFilterWrapper, UncertaintyMonitorWrapper

    torch.set_num_threads(1)
    policy = load_bench_policy(cell["algo"], cell.get("policy_path"), cell.get("clf"))
    base = gym.make(cell["task"], nogo=cell["zone"])
    inner = _StepClock(base)
    env: gym.Env = inner
    outer: _StepClock | None = None
    if cell["safety"]:
        outer = _StepClock(SafetyFilterWrapper(inner, **cell.get("filter", {})))
        env = outer
    env = UncertaintyMonitorWrapper(env, feed_filter=False)
    if hasattr(policy, "bind"):
        policy.bind(env)
    rows: list[dict[str, Any]] = []
    trajectory: dict[str, Any] = {}
    try:
        for r in range(int(cell["rollouts"])):
            rows.append(_rollout(env, policy, inner, outer, cell, r, trajectory))
    finally:
        env.close()
    return {"cell": cell, "rows": rows, "trajectory": trajectory}


def _rollout(
    env: gym.Env, policy: Any, inner: _StepClock, outer: _StepClock | None,
    cell: dict[str, Any], r: int, trajectory: dict[str, Any],
) -> dict[str, Any]:
    obs, _ = env.reset(seed=reset_seed(cell["seed"], r))
    record = bool(cell.get("record")) and r == 0
    if record:
        trajectory.update(zones=_zone_record(env), reference=np.asarray(
            env.unwrapped.reference_path()).tolist(), tip=[obs["observation"][:3].tolist()],
            margin_mm=[], intervened=[], reset_seed=reset_seed(cell["seed"], r))
    inner.seconds = 0.0
    if outer is not None:
        outer.seconds = 0.0
    t_policy = 0.0
    steps = hits = interventions = 0
    min_tool = min_tip = math.inf
    e_sdot = e_s = 0.0
    max_sdot = max_s = 0.0
    start = True
    done = False
    info: dict[str, Any] = {}
    while not done:
        t0 = time.perf_counter()
        action, _ = policy.predict(obs, episode_start=np.array([start]), deterministic=True)
        t_policy += time.perf_counter() - t0
        start = False
        obs, _, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        steps += 1
        hit = bool(info.get("collision", False))
        hits += hit
        tool = float(info.get("tool_margin", math.inf))
        min_tool = min(min_tool, tool)
        min_tip = min(min_tip, float(info.get("safe_margin", math.inf)))
        safety = info.get("safety")
        intervened = bool(isinstance(safety, dict) and safety.get("intervened"))
        interventions += intervened
        unc = info["uncertainty"]
        e_sdot += unc["E_sdot"]
        e_s += unc["E_s"]
        max_sdot = max(max_sdot, unc["E_sdot"])
        max_s = max(max_s, unc["E_s"])
        if record:
            trajectory["tip"].append(obs["observation"][:3].tolist())
            trajectory["margin_mm"].append(1e3 * tool)
            trajectory["intervened"].append(intervened)
    filter_s = (outer.seconds - inner.seconds) if outer is not None else 0.0
    success = bool(info.get("is_success", False))
    collision = hits > 0
    return {
        "rollout": r,
        "reset_seed": reset_seed(cell["seed"], r),
        "success": float(success),
        "collision": float(collision),
        "success_no_violation": float(success and not collision),
        "inference_ms": 1e3 * (t_policy + filter_s) / steps,
        "policy_ms": 1e3 * t_policy / steps,
        "filter_ms": 1e3 * filter_s / steps,
        "safe_margin_mm": 1e3 * min_tool,
        "tip_margin_mm": 1e3 * min_tip,
        "sdot_error": max_sdot,
        "s_error": max_s,
        "sdot_error_mean": e_sdot / steps,
        "s_error_mean": e_s / steps,
        "interventions": interventions / steps,
        "colliding_steps": hits,
        "steps": steps,
    }
