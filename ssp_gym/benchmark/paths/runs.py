"""The runs of the path-following experiment: episodes, their metrics, and the pooled summaries.

:func:`run_path_experiment` runs the tracking table and the gain ablations described in
:mod:`ssp_gym.benchmark.paths` and writes the outputs of :mod:`ssp_gym.benchmark.paths.report`.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from ssp_gym.benchmark.paths.config import (
    CONTROL_DT,
    ENV_ID,
    SEED_STRIDE,
    PathExperimentConfig,
    filter_gain,
)
from ssp_gym.benchmark.paths.report import write_outputs
from ssp_gym.policies.clf_policy import CLFPolicy
from ssp_gym.policies.detour_clf import DetourCLFPolicy
from ssp_gym.wrappers import SafetyFilterWrapper

__all__ = ["run_path_experiment"]


def _make_env(path: str, nogo: str, max_steps: int, gamma: float | None,
              sampled_data: str) -> gym.Env:

    env = gym.make(ENV_ID, path=path, nogo=nogo, max_episode_steps=max_steps)
    if gamma is not None:
        applied, mode = filter_gain(gamma, sampled_data, float(env.unwrapped.control_dt))
        env = SafetyFilterWrapper(env, gamma=applied, sampled_data=mode, record_timing=True)
    return env


def _rollout(env: gym.Env, policy: CLFPolicy, seed: int, keep_steps: bool) -> dict[str, Any]:
    """One episode; per-episode metrics (and the per-step arrays when ``keep_steps``)."""
    obs, _ = env.reset(seed=seed)
    tips = [np.asarray(obs["observation"][:3], dtype=np.float64)]
    dev, margin, intervened, collision, solve = [], [], [], [], []
    start, done = True, False
    info: dict[str, Any] = {}
    while not done:
        action, _ = policy.predict(obs, episode_start=np.array([start]))
        start = False
        obs, _, terminated, truncated, info = env.step(action)
        done = bool(terminated or truncated)
        tips.append(np.asarray(obs["observation"][:3], dtype=np.float64))
        dev.append(float(info["tracking_deviation"]))
        margin.append(float(info["safe_margin"]))
        collision.append(bool(info["collision"]))
        safety = info.get("safety")
        intervened.append(bool(isinstance(safety, dict) and safety.get("intervened")))
        if isinstance(safety, dict):
            solve.append(float(safety.get("solve_time", 0.0)))
    d, m, iv = np.array(dev), np.array(margin), np.array(intervened)
    combined = np.where(iv, m, d)
    unwrapped = env.unwrapped
    ep: dict[str, Any] = {
        "seed": seed,
        "steps": len(dev),
        "path_length_m": float(unwrapped.path_length),
        "success": bool(info.get("is_success", False)),
        "progress": float(info.get("progress", 0.0)),
        "collision": bool(np.any(collision)),
        "collision_steps": int(np.sum(collision)),
        "cbf_steps": int(iv.sum()),
        "mean_deviation_m": float(d.mean()),
        "max_deviation_m": float(d.max()),
        "clf_phase_dev_m": float(d[~iv].mean()) if (~iv).any() else None,
        "cbf_phase_dev_m": float(m[iv].mean()) if iv.any() else None,
        "total_dev_m": float(combined.mean()),
        "min_safe_margin_m": float(m.min()),
        "filter_ms_per_step": 1e3 * float(np.mean(solve)) if solve else None,
    }
    if keep_steps:
        ep["trace"] = {
            "tip": np.array(tips).tolist(),
            "tracking_deviation": d.tolist(),
            "safe_margin": m.tolist(),
            "intervened": iv.tolist(),
            "collision": collision,
            "reference": np.asarray(unwrapped.reference_path()).tolist(),
            "zones": [z.to_dict() for z in unwrapped.zones],
        }
    return ep


def _pooled(episodes: list[dict[str, Any]], key: str, count: str | None) -> dict[str, Any]:
    """Step-pooled mean of a per-episode mean (weights: ``count`` steps), std over episodes."""
    vals, weights = [], []
    for ep in episodes:
        v = ep[key]
        if v is None:
            continue
        vals.append(v)
        weights.append(ep[count] if count is not None else 1)
    if not vals or sum(weights) == 0:
        return {"mean": None, "std": None, "episodes": 0}
    v, w = np.array(vals), np.array(weights, dtype=float)
    return {"mean": float(np.sum(v * w) / w.sum()), "std": float(np.std(v)),
            "episodes": len(vals)}


def _summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    for ep in episodes:
        ep["clf_steps"] = ep["steps"] - ep["cbf_steps"]
    n = len(episodes)
    steps = sum(ep["steps"] for ep in episodes)
    filt = [ep["filter_ms_per_step"] for ep in episodes if ep["filter_ms_per_step"] is not None]
    return {
        "episodes": n,
        "success_rate": sum(ep["success"] for ep in episodes) / n,
        "collision_rate": sum(ep["collision"] for ep in episodes) / n,
        "collision_steps": sum(ep["collision_steps"] for ep in episodes),
        "cbf_step_fraction": sum(ep["cbf_steps"] for ep in episodes) / max(steps, 1),
        "progress": float(np.mean([ep["progress"] for ep in episodes])),
        "path_length_m": float(np.mean([ep["path_length_m"] for ep in episodes])),
        "mean_deviation_m": _pooled(episodes, "mean_deviation_m", "steps"),
        "clf_phase_dev_m": _pooled(episodes, "clf_phase_dev_m", "clf_steps"),
        "cbf_phase_dev_m": _pooled(episodes, "cbf_phase_dev_m", "cbf_steps"),
        "total_dev_m": _pooled(episodes, "total_dev_m", "steps"),
        "min_safe_margin_m": min(ep["min_safe_margin_m"] for ep in episodes),
        "filter_ms_per_step": float(np.mean(filt)) if filt else None,
    }


def _run_condition(path: str, cfg: PathExperimentConfig, episodes: int, *, beta: float,
                   gamma: float | None, sampled_data: str, bar: Any,
                   keep_first: bool = False) -> dict[str, Any]:
    env = _make_env(path, cfg.nogo, cfg.max_steps, gamma, sampled_data)
    try:
        cls = DetourCLFPolicy if (gamma is not None and cfg.detour) else CLFPolicy
        policy = cls(env, beta=beta)
        eps = []
        for i in range(episodes):
            eps.append(_rollout(env, policy, cfg.seed * SEED_STRIDE + i, keep_first and i == 0))
            if bar is not None:
                bar.update(1)
    finally:
        env.close()
    return {**_summarise(eps), "episodes_detail": eps}


def _json_safe(obj: Any) -> Any:
    """Replace non-finite floats by ``None`` (strict JSON) and numpy scalars by Python ones."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def run_path_experiment(cfg: PathExperimentConfig, out: Path | str,
                        progress: bool = True) -> dict[str, Any]:
    """Run the tracking table and the gain ablations; write the JSON, Markdown and figures.

    Args:
        cfg: the settings.
        out: output folder (created); receives ``paths.json``, ``paths.md``,
            ``path_trajectory.png`` and ``ablation.png``.
        progress: show a tqdm bar (one tick per episode).

    Returns:
        The result dict written to ``paths.json`` (its metrics: :mod:`ssp_gym.benchmark.paths`).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    total = (2 * len(cfg.paths) * cfg.episodes
             + (len(cfg.betas) + len(cfg.gammas)) * cfg.ablation_episodes)
    t0 = time.perf_counter()
    tracking: dict[str, Any] = {}
    trajectory: dict[str, Any] = {}
    with tqdm(total=total, desc="path experiment", disable=not progress, unit="ep") as bar:
        for path in cfg.paths:
            fig = path == cfg.figure_path
            clf = _run_condition(path, cfg, cfg.episodes, beta=cfg.beta, gamma=None,
                                 sampled_data=cfg.sampled_data, bar=bar, keep_first=fig)
            cbf = _run_condition(path, cfg, cfg.episodes, beta=cfg.beta, gamma=cfg.gamma,
                                 sampled_data=cfg.sampled_data, bar=bar, keep_first=fig)
            if fig:
                trace = cbf["episodes_detail"][0].pop("trace")
                clf_trace = clf["episodes_detail"][0].pop("trace")
                trajectory = {
                    "path": path,
                    "seed": cfg.seed * SEED_STRIDE,
                    "gamma": cfg.gamma,
                    "beta": cfg.beta,
                    "zones": trace.pop("zones"),
                    "reference": trace.pop("reference"),
                    "clf_cbf": trace,
                    "clf_only": {k: v for k, v in clf_trace.items()
                                 if k not in ("zones", "reference")},
                }
            tracking[path] = {"path_length_m": cbf["path_length_m"], "clf_only": clf,
                              "clf_cbf": cbf}
        betas = []
        for beta in cfg.betas:
            row = _run_condition(cfg.ablation_path, cfg, cfg.ablation_episodes, beta=beta,
                                 gamma=None, sampled_data=cfg.ablation_sampled_data, bar=bar)
            betas.append({"beta": beta, **row})
        gammas = []
        for gamma in cfg.gammas:
            row = _run_condition(cfg.ablation_path, cfg, cfg.ablation_episodes, beta=cfg.beta,
                                 gamma=gamma, sampled_data=cfg.ablation_sampled_data, bar=bar)
            applied, mode = filter_gain(gamma, cfg.ablation_sampled_data, CONTROL_DT)
            gammas.append({"gamma": gamma, "filter_gamma": applied, "filter_sampled_data": mode,
                           **row})
    wall = time.perf_counter() - t0
    result = _json_safe({
        "config": cfg.to_dict(),
        "meta": {
            "env_id": ENV_ID,
            "control_dt_s": CONTROL_DT,
            "seeds": f"episode i of every condition: reset seed {cfg.seed} * {SEED_STRIDE} + i",
            "units": "metres (the Markdown table shows millimetres)",
            "nominal_under_filter": "DetourCLFPolicy" if cfg.detour else "CLFPolicy",
            "wall_time_s": wall,
            "episodes_run": total,
        },
        "tracking": tracking,
        "ablation": {"path": cfg.ablation_path, "sampled_data": cfg.ablation_sampled_data,
                     "beta": betas, "gamma": gammas},
        "trajectory": trajectory,
    })
    write_outputs(result, out)
    return result

