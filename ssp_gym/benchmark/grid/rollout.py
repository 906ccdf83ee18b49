"""Evaluate one grid cell: a policy on one task and zone shape, bare or under the safety layer.

The safety layer of an SSP cell is one of :data:`~ssp_gym.benchmark.grid.config.CONSTRAINTS`
(:func:`safety_stack`): ``"spatial"`` (:class:`~ssp_gym.wrappers.SafetyFilterWrapper`: the
zones and the workspace walls), ``"behavioural"`` (:class:`~ssp_gym.wrappers.TaskSpaceWrapper`:
stay near the task's scripted demonstrations) or ``"joint"``, the paper's method:
``SafetyFilterWrapper(TaskSpaceWrapper(env))``, which the outer wrapper solves as **one** QP
with both sets of rows, the behavioural ones relaxed before any spatial one when the QP is
infeasible (:mod:`ssp_gym.wrappers.layer`). The demonstrations of the behavioural barrier are
:func:`barrier_demonstrations`: the first ``demos`` scripted episodes of the task, zone-free,
the same for every cell, collected once per task by the runner.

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
* ``interventions``: fraction of steps where the filter changed the action; ``relaxed``:
  fraction of steps where the joint QP was infeasible and its behavioural rows were relaxed
  (``info["safety"]["status"] == "relaxed"``).

A cell with ``zone = "random"`` draws each episode's zones with
:func:`ssp_gym.benchmark.grid.random_zones.episode_zones` from its reset seed; the result then holds
them per rollout (``zones``).

Rollout ``r`` of seed ``k`` resets the env with seed ``10_000 + 1000 k + r``, the same episodes
for every policy and for bare and filtered runs.
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["ROLLOUT_FIELDS", "SCRIPTED_POLICIES", "TASK_SPACE_SHARED", "barrier_dataset_id",
           "barrier_demonstrations", "evaluate_cell", "load_bench_policy", "reset_seed",
           "safety_stack"]

#: Per-rollout numbers (columns of ``rollouts.csv`` after the cell keys).
ROLLOUT_FIELDS: tuple[str, ...] = (
    "success", "collision", "success_no_violation", "inference_ms", "policy_ms", "filter_ms",
    "safe_margin_mm", "tip_margin_mm", "sdot_error", "s_error", "sdot_error_mean",
    "s_error_mean", "interventions", "relaxed",
    "colliding_steps", "steps",
)
#: The ``[filter]`` keywords that :class:`~ssp_gym.wrappers.TaskSpaceWrapper` takes too: the
#: behavioural layer gets them from the profile's ``[filter]`` table, so the spatial,
#: behavioural and joint rows differ only in their barriers.
TASK_SPACE_SHARED = frozenset({"gamma", "e_sdot", "e_s", "robust", "sampled_data",
                               "invalid_action", "adapt_bounds", "allow_model_mismatch"})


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


def _scripted_policy(algo: str, clf: dict[str, Any] | None) -> Any:
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.benchmark.scripted import AdversaryPolicy, ExpertPolicy

    if algo == "expert":
        return ExpertPolicy()
    if algo == "adversary":
        return AdversaryPolicy()
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies import CLFPolicy

    return CLFPolicy(**(clf or {}))


#: Policies built rather than loaded; a new source of policies adds its builder here.
SCRIPTED_POLICIES = ("clf", "expert", "adversary")


def load_bench_policy(algo: str, path: str | None, clf: dict[str, Any] | None = None) -> Any:
    """The policy object of a cell: scripted ones are built (the CLF follower with the keywords
    ``clf``), trained ones loaded from ``path``."""
    if algo in SCRIPTED_POLICIES:
        return _scripted_policy(algo, clf)
    if path is None:
        raise ValueError(f"policy {algo!r} needs a trained policy file")
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies import load_policy

    return load_policy(path, algo)


def barrier_dataset_id(env_id: str, episodes: int) -> str:
    """The Minari id of the behavioural barrier's ``episodes`` demonstrations of ``env_id``."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.data import default_dataset_id

    return default_dataset_id(env_id, behaviour=f"expert{int(episodes)}")


@functools.lru_cache(maxsize=8)
def barrier_demonstrations(env_id: str, episodes: int, root: str | None = None) -> tuple[Any, ...]:
    """The behavioural barrier's demonstrations: ``episodes`` scripted expert episodes of
    ``env_id`` without zones (reset seeds ``0 .. episodes - 1``, so the same on every call),
    read from the Minari store ``root`` (default: Minari's own) and collected there first when
    missing. Cached per process: a worker evaluating many cells reads them once."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.data import collect_demonstrations, load_episodes
    from ssp_gym.data.minari_io import dataset_exists

    if not (isinstance(episodes, int) and not isinstance(episodes, bool) and episodes >= 1):
        raise ValueError(f"episodes must be an integer >= 1, got {episodes!r}")
    ds_id = barrier_dataset_id(env_id, episodes)
    if not dataset_exists(ds_id, root):
        collect_demonstrations(env_id, episodes, seed=0, dataset_id=ds_id, root=root,
                               progress=False, exist_ok=True)
    demos = load_episodes(ds_id, root=root)
    if len(demos) != episodes:
        raise ValueError(f"dataset {ds_id!r} in {root or 'the Minari store'} has {len(demos)} "
                         f"episodes, not {episodes}: delete it and run again")
    return tuple(demos)


def safety_stack(env: gym.Env, constraints: str, filter_kwargs: dict[str, Any] | None = None,
                 task_space: dict[str, Any] | None = None,
                 demonstrations: Any = None) -> gym.Env:
    """``env`` under the safety layer of ``constraints`` (see the module docstring).

    Args:
        env: the env to filter.
        constraints: ``"spatial"``, ``"behavioural"`` or ``"joint"``.
        filter_kwargs: :class:`~ssp_gym.wrappers.SafetyFilterWrapper` keywords (the
            :data:`TASK_SPACE_SHARED` ones reach the behavioural layer too).
        task_space: the behavioural barrier's ``radius``, ``scale`` and ``frame`` (optional),
            and ``domain_rows`` (:class:`~ssp_gym.wrappers.TaskSpaceWrapper`; default on).
        demonstrations: what :class:`~ssp_gym.wrappers.TaskSpaceWrapper` keeps near
            (default: its own default demonstrations).
    """
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.benchmark.grid.config import CONSTRAINTS
    from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper

    if constraints not in CONSTRAINTS:
        raise ValueError(f"constraints must be one of {CONSTRAINTS}, got {constraints!r}")
    kwargs = dict(filter_kwargs or {})
    if constraints == "spatial":
        return SafetyFilterWrapper(env, **kwargs)
    ts = {k: v for k, v in (task_space or {}).items()
          if k in ("radius", "scale", "frame", "domain_rows")}
    shared = {k: v for k, v in kwargs.items() if k in TASK_SPACE_SHARED}
    behavioural = TaskSpaceWrapper(env, demonstrations=demonstrations, **ts, **shared)
    if constraints == "behavioural":
        return behavioural
    return SafetyFilterWrapper(behavioural, **kwargs)  # the outer layer solves the joint QP


def _zone_record(env: gym.Env) -> list[dict[str, Any]]:
    zones = getattr(env.unwrapped, "zones", ())
    return [z.to_dict() for z in zones]


def evaluate_cell(cell: dict[str, Any], policy: Any = None) -> dict[str, Any]:
    """Roll out one cell and return ``{"cell": cell, "rows": [...], "trajectory": {...}}``.

    ``cell`` holds ``task`` (env id), ``zone`` (a shape, ``"random"`` with the
    ``random_zones`` table, or ``"none"``: no zone, so the safe margins read ``inf``),
    ``algo``, ``safety``, ``constraints`` (SSP cells; default ``"spatial"``), ``seed``,
    ``rollouts``, ``policy_path`` (trained policies), ``filter`` (``SafetyFilterWrapper``
    keywords), ``task_space`` (behavioural and joint cells: ``radius``, optional ``scale`` and
    ``frame``, ``demos``), ``barrier_root`` (the Minari store of the barrier's
    demonstrations; default Minari's), ``clf`` (optional: ``CLFPolicy`` keywords) and ``record``
    (store rollout 0's trajectory: tip positions, tool margins, interventions); a custom
    policy's cell holds ``custom`` (:meth:`ssp_gym.benchmark.grid.agents.AgentSpec.cell_entries`).

    ``policy`` (optional) is the agent to roll out, evaluated as it is given; without it the
    cell's policy is loaded (built-in or custom) and, in an SSP cell, set up with
    :func:`~ssp_gym.policies.for_safety_layer`.
    """
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    from ssp_gym.benchmark.grid.config import TASK_SPACE_DEFAULTS
    from ssp_gym.envs.registration import task_entry
    from ssp_gym.wrappers import UncertaintyMonitorWrapper

    torch.set_num_threads(1)
    random_zones = cell["zone"] == "random"
    base = gym.make(cell["task"],
                    nogo=None if random_zones or cell["zone"] == "none" else cell["zone"])
    if policy is None:
        try:
            if "custom" in cell:
                # (here, not at the top: start-up time of the command line)
                from ssp_gym.benchmark.grid.agents import load_agent

                policy = load_agent(cell, base)
            else:
                policy = load_bench_policy(cell["algo"], cell.get("policy_path"),
                                           cell.get("clf"))
        except BaseException:
            base.close()
            raise
        if cell["safety"]:
            # (here, not at the top: start-up time of the command line, which imports this module)
            from ssp_gym.policies.evaluation import for_safety_layer

            for_safety_layer(policy)
    inner = _StepClock(base)
    env: gym.Env = inner
    outer: _StepClock | None = None
    if cell["safety"]:
        constraints = cell.get("constraints", "spatial")
        ts = {**TASK_SPACE_DEFAULTS, **cell.get("task_space", {})}
        demos = None
        if constraints != "spatial":
            demos = barrier_demonstrations(cell["task"], int(ts["demos"]),
                                           cell.get("barrier_root"))
        outer = _StepClock(safety_stack(inner, constraints, cell.get("filter", {}), ts,
                                        list(demos) if demos is not None else None))
        env = outer
    entry = task_entry(cell["task"])
    if entry.safety_layer and entry.n_arms == 1:
        # (the monitor measures one arm's shipped model: the two-arm tasks' sdot / s error
        # columns read n/a)
        env = UncertaintyMonitorWrapper(env, feed_filter=False)
    if hasattr(policy, "bind"):
        policy.bind(env)
    rows: list[dict[str, Any]] = []
    trajectory: dict[str, Any] = {}
    episode_zones: list[list[dict[str, Any]]] = []
    spec = None
    if random_zones:
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.benchmark.grid.random_zones import RandomZones

        spec = RandomZones.from_dict(cell.get("random_zones", {}))
    try:
        for r in range(int(cell["rollouts"])):
            if spec is not None:
                # (here, not at the top: start-up time of the command line)
                from ssp_gym.benchmark.grid.random_zones import episode_zones as draw

                episode_zones.append(draw(env, reset_seed(cell["seed"], r), spec))
            rows.append(_rollout(env, policy, inner, outer, cell, r, trajectory))
    finally:
        env.close()
    result = {"cell": cell, "rows": rows, "trajectory": trajectory}
    if random_zones:
        result["zones"] = episode_zones
    return result


def _rollout(
    env: gym.Env, policy: Any, inner: _StepClock, outer: _StepClock | None,
    cell: dict[str, Any], r: int, trajectory: dict[str, Any],
) -> dict[str, Any]:
    obs, _ = env.reset(seed=reset_seed(cell["seed"], r))
    record = bool(cell.get("record")) and r == 0
    if record:
        # (with several arms the figure follows the first: its route, its tip, obs[0:3])
        route = (env.unwrapped.reference_path(0) if getattr(env.unwrapped, "n_arms", 1) > 1
                 else env.unwrapped.reference_path())
        trajectory.update(zones=_zone_record(env), reference=np.asarray(route).tolist(),
                          tip=[obs["observation"][:3].tolist()], margin_mm=[], intervened=[],
                          reset_seed=reset_seed(cell["seed"], r))
    inner.seconds = 0.0
    if outer is not None:
        outer.seconds = 0.0
    t_policy = 0.0
    steps = hits = interventions = relaxed = 0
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
        relaxed += bool(isinstance(safety, dict) and safety.get("status") == "relaxed")
        unc = info.get("uncertainty")
        if unc is None:  # no monitor (no model of the task): not measured
            e_sdot = e_s = max_sdot = max_s = math.nan
        else:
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
        "relaxed": relaxed / steps,
        "colliding_steps": hits,
        "steps": steps,
    }
