"""The paper's toy experiment: reference path following with the CLF, and the CLF + CBF filter.

Two parts, as in the paper's section "Experiment with Toy Examples":

(a) **Tracking table.** For each path (straight, circular, triangular) of ``SSP/PathFollow-v0``
    the CLF follower (:class:`ssp_gym.policies.CLFPolicy`, gain ``beta``) runs alone ("CLF
    only") and under :class:`ssp_gym.wrappers.SafetyFilterWrapper` (gain ``gamma``, the wrapper's
    default ``sampled_data="convex"``) with a no-go zone on the path ("CLF + CBF"). Per step:

    * *CLF phase* (the filter did not change the nominal action, ``info["safety"]["intervened"]``
      false): the deviation is ``info["tracking_deviation"]``, the tip's distance to the
      reference path;
    * *CBF phase* (the filter intervened): the deviation is measured relative to the zone
      boundary, ``info["safe_margin"]``, the tip's signed distance to the zone surface (smallest
      over the physics substeps of the step, negative inside);
    * *total*: the mean over all steps of whichever of the two applies.

    "CLF only" runs in the same env *with* the zone (zones are virtual: they do not change the
    motion), so its episodes are the same paths and zones as the "CLF + CBF" ones and its
    collision rate says how often the unfiltered policy enters the zone.

(b) **Gain ablations** on ``ablation_path``: the CLF gain ``beta`` (CLF only, average tracking
    deviation) and the CBF gain ``gamma`` (CLF + CBF, average safe margin = the mean CBF-phase
    deviation). For *every* gamma the filter uses ``sampled_data="none"`` (the paper's
    continuous-time CBF condition): the default ``"convex"`` sampled-data condition needs ``gamma
    * control_dt <= 1``, i.e. ``gamma <= 10`` at the env's 0.1 s control period, and would refuse
    the larger gains. Without the sampled-data margin, large gammas let the tool enter the zone
    between samples; the collisions are reported per gamma, not hidden.

Statistics. Phase means are pooled over the steps of all episodes (an episode with more CBF
steps weighs more); the ``std`` next to them is the standard deviation of the per-episode means
(the error bars of the ablation figure). Rates are fractions of episodes. Episode ``i`` of every
condition uses the reset seed ``seed * 1000 + i`` (so ``episodes <= 1000``): the conditions see
the same paths and zones (paired comparisons).

The nominal under the filter. The paper's CLF follower switches to the next waypoint once the tip
is within ``sqrt(delta)`` (1 mm) of the current one. A waypoint inside (or within 3 mm of) a zone
can never be reached by a filtered tool, so the plain follower stalls at the zone surface for the
rest of the episode (measured: about 90 of 100 steps in the CBF phase, progress stuck at 20 % on
the straight path). With ``detour=True`` (default) the nominal is :class:`DetourCLFPolicy`: the
same CLF-QP, but while its current waypoint is blocked by a zone its target is the point
``NOMINAL_LOOKAHEAD`` (6 mm, the env's look-ahead) beyond the tool's progress along the path, at
most ``DETOUR_REACH`` (5 mm) from the tool (so the CLF action stays inside the action box, pointing
at the target, instead of being clipped entry by entry); the filter's deadlock escape then carries
the tool round the zone and the plain CLF takes over again behind it. Without zones it is exactly
:class:`CLFPolicy`. The zone knowledge only moves the nominal's target: safety still comes from the
filter alone.

Outputs of :func:`run_path_experiment` (in ``out``): ``paths.json`` (every number, per episode
too, and the trajectory of the figure), ``paths.md`` (:func:`render_markdown` of that dict),
``path_trajectory.png`` (:func:`plot_trajectory`) and ``ablation.png`` (:func:`plot_ablation`).
All three renderers work from the JSON dict alone, so they can be redone without rerunning.

>>> cfg = PathExperimentConfig(paths=["straight"], episodes=2)  # doctest: +SKIP
>>> result = run_path_experiment(cfg, Path("results/paths"))  # doctest: +SKIP
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.envs.tasks.path_follow import LOOKAHEAD, PATH_NAMES
from ssp_gym.policies import CLFPolicy

__all__ = [
    "DETOUR_REACH",
    "ENV_ID",
    "NOMINAL_LOOKAHEAD",
    "BLOCKED_CLEARANCE",
    "DetourCLFPolicy",
    "PathExperimentConfig",
    "load_result",
    "plot_ablation",
    "plot_trajectory",
    "render_markdown",
    "run_path_experiment",
    "write_outputs",
]

#: The env of the experiment.
ENV_ID = "SSP/PathFollow-v0"
#: A waypoint whose signed distance to a zone is below this (metres) counts as blocked.
BLOCKED_CLEARANCE = 0.003
#: How far beyond the tool's progress the detour target lies (metres; the env's look-ahead).
NOMINAL_LOOKAHEAD = LOOKAHEAD
#: The detour target is at most this far from the tool (metres).
DETOUR_REACH = 0.005
#: Zone shapes the experiment accepts (the filter needs a zone to enforce).
NOGO_SHAPES = ("sphere", "cylinder")
#: ``sampled_data`` modes of :class:`~ssp_gym.wrappers.SafetyFilterWrapper`.
SAMPLED_DATA_MODES = ("convex", "drift_box", "none")
#: Episode ``i`` uses the reset seed ``seed * SEED_STRIDE + i``.
SEED_STRIDE = 1000
#: The safe-margin panel of the trajectory figure shows at most this much (mm).
MARGIN_CLIP_MM = 10.0
#: Output file names.
JSON_NAME, MD_NAME = "paths.json", "paths.md"
TRAJECTORY_PNG, ABLATION_PNG = "path_trajectory.png", "ablation.png"


# ---------------------------------------------------------------------------------------- config
def _positive_number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return x


def _count(value: Any, name: str, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {bound}, got {value}")
    return int(value)


def _choice(value: Any, name: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def _sequence(value: Any, name: str) -> list[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise ValueError(f"{name} must be a list, got {value!r}")
    items = list(value)
    if not items:
        raise ValueError(f"{name} must not be empty")
    return items


@dataclass
class PathExperimentConfig:
    """Settings of :func:`run_path_experiment` (all optional; a TOML table maps onto them).

    Args:
        paths: paths of the tracking table, from ``"straight"``, ``"circular"``,
            ``"triangular"``.
        episodes: episodes per path and condition of the tracking table.
        seed: episode ``i`` uses the reset seed ``seed * 1000 + i``.
        nogo: the zone of the CLF + CBF runs, ``"sphere"`` or ``"cylinder"`` (the env's default
            zone of that shape, on the path).
        gamma: CBF gain of the tracking table (1/s).
        beta: CLF gain of the tracking table and of the gamma ablation (1/s).
        betas: CLF gains of the beta ablation.
        gammas: CBF gains of the gamma ablation.
        ablation_episodes: episodes per gain of the ablations.
        ablation_path: path of the ablations.
        sampled_data: the filter's ``sampled_data`` in the tracking table (wrapper default).
        ablation_sampled_data: the filter's ``sampled_data`` in the gamma ablation, for every
            gamma (``"none"``: the continuous-time condition; ``"convex"`` refuses gamma > 10).
        max_steps: steps per episode (the env's time limit is 100; the circular and triangular
            paths need about 150 steps at the CLF's pace to be completed).
        detour: the nominal under the filter is :class:`DetourCLFPolicy` (else the plain
            :class:`~ssp_gym.policies.CLFPolicy`, which stalls at the zone).
        figure_path: the path of the trajectory figure (episode 0 of its runs); must be in
            ``paths``.

    Raises:
        ValueError: unknown keys or bad values (``PathExperimentConfig(**table)`` reports an
            unknown key as a ValueError too, not a TypeError).
    """

    paths: Sequence[str] = PATH_NAMES
    episodes: int = 20
    seed: int = 0
    nogo: str = "sphere"
    gamma: float = 10.0
    beta: float = 15.0
    betas: Sequence[float] = (5.0, 10.0, 15.0, 20.0, 25.0)
    gammas: Sequence[float] = (5.0, 10.0, 15.0, 20.0, 25.0)
    ablation_episodes: int = 10
    ablation_path: str = "straight"
    sampled_data: str = "convex"
    ablation_sampled_data: str = "none"
    max_steps: int = 100
    detour: bool = True
    figure_path: str = "circular"

    def __new__(cls, *args: Any, **kwargs: Any) -> PathExperimentConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            raise ValueError(
                f"unknown path-experiment setting(s) {unknown}; known: {sorted(known)}"
            )
        if len(args) > len(known):
            raise ValueError(f"at most {len(known)} settings, got {len(args)} positional values")
        return super().__new__(cls)

    def __post_init__(self) -> None:
        paths = _sequence(self.paths, "paths")
        for p in paths:
            _choice(p, "each of paths", PATH_NAMES)
        if len(set(paths)) != len(paths):
            raise ValueError(f"paths has duplicates: {paths}")
        self.paths = tuple(paths)
        self.episodes = _count(self.episodes, "episodes", 1, SEED_STRIDE)
        self.seed = _count(self.seed, "seed", 0)
        self.nogo = _choice(self.nogo, "nogo", NOGO_SHAPES)
        self.gamma = _positive_number(self.gamma, "gamma")
        self.beta = _positive_number(self.beta, "beta")
        for name in ("betas", "gammas"):
            values = tuple(_positive_number(v, f"each of {name}")
                           for v in _sequence(getattr(self, name), name))
            if len(set(values)) != len(values):
                raise ValueError(f"{name} has duplicates: {list(values)}")
            setattr(self, name, values)
        self.ablation_episodes = _count(self.ablation_episodes, "ablation_episodes", 1,
                                        SEED_STRIDE)
        self.ablation_path = _choice(self.ablation_path, "ablation_path", PATH_NAMES)
        self.sampled_data = _choice(self.sampled_data, "sampled_data", SAMPLED_DATA_MODES)
        self.ablation_sampled_data = _choice(self.ablation_sampled_data,
                                             "ablation_sampled_data", SAMPLED_DATA_MODES)
        self.max_steps = _count(self.max_steps, "max_steps", 1)
        if not isinstance(self.detour, bool):
            raise ValueError(f"detour must be true or false, got {self.detour!r}")
        self.figure_path = _choice(self.figure_path, "figure_path", PATH_NAMES)
        if self.figure_path not in self.paths:
            raise ValueError(f"figure_path {self.figure_path!r} must be one of paths "
                             f"{list(self.paths)}")
        dt = 0.1  # the env's control period
        if self.sampled_data == "convex" and self.gamma * dt > 1.0 + 1e-12:
            raise ValueError(f"sampled_data='convex' needs gamma * control_dt <= 1 (gamma <= 10 "
                             f"at 0.1 s), got gamma={self.gamma:g}")
        if self.ablation_sampled_data == "convex" and max(self.gammas) * dt > 1.0 + 1e-12:
            raise ValueError("ablation_sampled_data='convex' needs every gamma <= 10; use "
                             "'none' (the continuous-time condition)")

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-friendly dict (sequences as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


# ---------------------------------------------------------------------------------------- policy
class DetourCLFPolicy(CLFPolicy):
    """:class:`~ssp_gym.policies.CLFPolicy` whose target passes waypoints blocked by a zone.

    While the follower's current waypoint lies within ``BLOCKED_CLEARANCE`` of one of
    ``env.unwrapped.zones``, its waypoint index jumps to the point ``NOMINAL_LOOKAHEAD`` beyond
    the tool's progress along the path (the observation's progress entry), and if that one is
    blocked too the CLF-QP tracks the point ``DETOUR_REACH`` from the tool towards it. Otherwise
    (and always without zones) it is the plain CLF follower. See the module docstring.
    """

    def _new_episode(self, path: np.ndarray) -> None:
        super()._new_episode(path)
        from ssp_gym.safety import CLFPathFollower

        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        self._arclen = np.concatenate(([0.0], np.cumsum(seg)))
        zones = list(getattr(self.env.unwrapped, "zones", None) or [])
        if zones:
            sd = np.min([z.signed_distance(path) for z in zones], axis=0)
            self._blocked = sd < BLOCKED_CLEARANCE
        else:
            self._blocked = np.zeros(len(path), dtype=bool)
        m = self._model.n_action
        self._detour = CLFPathFollower(path[:1].copy(), -np.ones(m), np.ones(m), beta=self.beta,
                                       c=self.c, delta=self.delta, state_indices=self._pos,
                                       saturation=self.saturation)
        self.detouring = False

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        if self.env is None:
            raise ValueError("this CLF policy is not bound to an env: call policy.bind(env)")
        path = np.asarray(self.env.unwrapped.reference_path(), dtype=np.float64)
        if self._path is None or path.shape != self._path.shape or not np.allclose(
            path, self._path
        ):
            self._new_episode(path)
        follower = self._followers[0]
        self.detouring = False
        if follower.index is not None and self._blocked[follower.index]:
            progress = float(obs["observation"][0, -2]) * float(self._arclen[-1])
            k = int(np.searchsorted(self._arclen, progress + NOMINAL_LOOKAHEAD))
            follower.index = max(follower.index, min(k, len(path) - 1))
            if self._blocked[follower.index]:
                s = np.asarray(obs["observation"][0][self._state_idx], dtype=np.float64)
                x = s[self._pos]
                d = path[follower.index] - x
                dist = float(np.linalg.norm(d))
                self._detour.path[0] = x + d * min(1.0, DETOUR_REACH / max(dist, 1e-12))
                self._detour.index = 0
                res = self._detour.act(s, self._model)
                action = np.zeros(5)
                action[self._action_idx] = res.action
                self.detouring = True
                return action[None]
        return super()._act(obs, deterministic)


# ---------------------------------------------------------------------------------------- rollouts
def _make_env(path: str, nogo: str, max_steps: int, gamma: float | None,
              sampled_data: str) -> gym.Env:
    import ssp_gym  # noqa: F401  (registers the ids)

    env = gym.make(ENV_ID, path=path, nogo=nogo, max_episode_steps=max_steps)
    if gamma is not None:
        from ssp_gym.wrappers import SafetyFilterWrapper

        env = SafetyFilterWrapper(env, gamma=gamma, sampled_data=sampled_data)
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
        The result dict written to ``paths.json`` (see the module docstring for the metrics).
    """
    from tqdm.auto import tqdm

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
            gammas.append({"gamma": gamma, **row})
    wall = time.perf_counter() - t0
    result = _json_safe({
        "config": cfg.to_dict(),
        "meta": {
            "env_id": ENV_ID,
            "control_dt_s": 0.1,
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


# ---------------------------------------------------------------------------------------- outputs
def write_outputs(result: dict[str, Any], out: Path | str) -> None:
    """Write ``paths.json``, ``paths.md`` and both figures of ``result`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / JSON_NAME).write_text(json.dumps(result, indent=1) + "\n")
    (out / MD_NAME).write_text(render_markdown(result))
    plot_trajectory(result, out / TRAJECTORY_PNG)
    plot_ablation(result, out / ABLATION_PNG)


def load_result(path: Path | str) -> dict[str, Any]:
    """Read a ``paths.json`` (a file, or the folder holding it)."""
    p = Path(path)
    if p.is_dir():
        p = p / JSON_NAME
    return json.loads(p.read_text())


def _mm(stat: dict[str, Any] | float | None, std: bool = False) -> str:
    if isinstance(stat, dict):
        mean, sd = stat.get("mean"), stat.get("std")
    else:
        mean, sd = stat, None
    if mean is None:
        return "–"
    text = _sig(1e3 * mean, 3)
    if std and sd is not None:
        text += f" ± {_sig(1e3 * sd, 2)}"
    return text


def _sig(x: float, digits: int) -> str:
    """``x`` to ``digits`` significant digits in fixed-point notation (no exponent)."""
    if x == 0 or not math.isfinite(x):
        return f"{x:g}"
    decimals = max(0, digits - 1 - math.floor(math.log10(abs(x))))
    return f"{x:.{decimals}f}"


def _rate(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def render_markdown(result: dict[str, Any]) -> str:
    """The two Markdown tables (tracking, ablations) of a :func:`run_path_experiment` result."""
    cfg = result["config"]
    meta = result.get("meta", {})
    lines = [
        "# Reference path following (paper: Experiment with Toy Examples)",
        "",
        f"`{meta.get('env_id', ENV_ID)}`, {cfg['episodes']} episodes per path and condition, "
        f"{cfg['max_steps']} steps each, {meta.get('seeds', '')}. CLF gain beta = "
        f"{cfg['beta']:g}; CLF + CBF: `SafetyFilterWrapper(gamma={cfg['gamma']:g}, "
        f"sampled_data={cfg['sampled_data']!r})` with the default {cfg['nogo']} zone on the "
        f"path; nominal under the filter: {meta.get('nominal_under_filter', '')}.",
        "",
        "All deviations in **millimetres** (10^-3 m); the paper's table uses 10^-4 m (CLF), "
        "10^-2 m (CBF) and 10^-3 m (total). CLF dev.: tip-to-path distance on the steps where "
        "the filter does not intervene; CBF dev.: tip-to-zone-surface distance (safe margin) on "
        "the steps where it does; total: whichever applies, over all steps. Means pooled over "
        "steps, ± the std of the per-episode means. Rates are per episode; CLF only runs with "
        "the zone present but unfiltered, so its collision rate is how often the policy alone "
        "enters the zone. Progress: the fraction of the path covered at the time limit (mean); "
        "success: at the path's end within the time limit.",
        "",
        "| Path | Len. (m) | CLF only: Avg. dev. (mm) | CLF+CBF: CLF dev. (mm) | "
        "CBF dev. (mm) | Total dev. (mm) | CBF steps | Min. margin (mm) | "
        "Progress CLF / CLF+CBF | Success CLF / CLF+CBF | Collision rate CLF / CLF+CBF |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for path, row in result["tracking"].items():
        clf, cbf = row["clf_only"], row["clf_cbf"]
        lines.append(
            f"| {path.capitalize()} | {row['path_length_m']:.3f} "
            f"| {_mm(clf['mean_deviation_m'], True)} | {_mm(cbf['clf_phase_dev_m'], True)} "
            f"| {_mm(cbf['cbf_phase_dev_m'], True)} | {_mm(cbf['total_dev_m'], True)} "
            f"| {100 * cbf['cbf_step_fraction']:.0f} % | {_mm(cbf['min_safe_margin_m'])} "
            f"| {_rate(clf['progress'])} / {_rate(cbf['progress'])} "
            f"| {_rate(clf['success_rate'])} / {_rate(cbf['success_rate'])} "
            f"| {_rate(clf['collision_rate'])} / {_rate(cbf['collision_rate'])} |"
        )
    abl = result["ablation"]
    lines += [
        "",
        f"## Gain ablations ({abl['path']} path, {cfg['ablation_episodes']} episodes per gain)",
        "",
        f"CLF gain beta: CLF only, average tracking deviation. CBF gain gamma: CLF + CBF "
        f"(beta = {cfg['beta']:g}), average safe margin = mean tip-to-zone distance on the CBF "
        f"steps; the filter uses `sampled_data={abl['sampled_data']!r}` for every gamma "
        "(the default 'convex' condition needs gamma * dt <= 1, i.e. gamma <= 10). Collision "
        "rate: episodes with the tool inside the zone at some substep (collision steps in "
        "brackets).",
        "",
        "| Beta | Avg. tracking dev. (mm) | Success | Gamma | Avg. safe margin (mm) | "
        "Min. margin (mm) | CBF steps | Success | Collision rate (steps) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for i in range(max(len(abl["beta"]), len(abl["gamma"]))):
        left = ["", "", ""]
        if i < len(abl["beta"]):
            b = abl["beta"][i]
            left = [f"{b['beta']:g}", _mm(b["mean_deviation_m"], True), _rate(b["success_rate"])]
        right = ["", "", "", "", "", ""]
        if i < len(abl["gamma"]):
            g = abl["gamma"][i]
            right = [f"{g['gamma']:g}", _mm(g["cbf_phase_dev_m"], True),
                     _mm(g["min_safe_margin_m"]), f"{100 * g['cbf_step_fraction']:.0f} %",
                     _rate(g["success_rate"]),
                     f"{_rate(g['collision_rate'])} ({g['collision_steps']})"]
        lines.append("| " + " | ".join(left + right) + " |")
    if "wall_time_s" in meta:
        lines += ["", f"Wall time: {meta['wall_time_s']:.1f} s for {meta['episodes_run']} "
                      "episodes."]
    return "\n".join(lines) + "\n"


def _zone_patch(zone: dict[str, Any]) -> Any:
    """Top-view (x, y) outline of a zone as a matplotlib patch (metres -> mm)."""
    from matplotlib.patches import Circle, Polygon

    style = {"facecolor": (0.9, 0.1, 0.1, 0.25), "edgecolor": (0.8, 0.0, 0.0), "lw": 1.2}
    c = np.asarray(zone["center"], dtype=float)
    if zone["type"] == "sphere":
        return Circle((1e3 * c[0], 1e3 * c[1]), 1e3 * zone["radius"], **style, label="no-go zone")
    from scipy.spatial import ConvexHull

    axis = np.asarray(zone["axis"], dtype=float)
    axis /= np.linalg.norm(axis)
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    phi = np.linspace(0.0, 2 * np.pi, 64)
    ring = zone["radius"] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v)
    h = 0.5 * zone["length"] * axis
    pts = np.concatenate((c + h + ring, c - h + ring))[:, :2] * 1e3
    hull = ConvexHull(pts)
    return Polygon(pts[hull.vertices], closed=True, **style, label="no-go zone")


def _shade_runs(ax: Any, flags: Sequence[bool], first_step: int = 1) -> None:
    """Shade the runs of true ``flags`` (step ``first_step + i``) on ``ax``."""
    labelled = False
    i = 0
    while i < len(flags):
        if flags[i]:
            j = i
            while j + 1 < len(flags) and flags[j + 1]:
                j += 1
            ax.axvspan(first_step + i - 0.5, first_step + j + 0.5, color=(1.0, 0.6, 0.1),
                       alpha=0.25, lw=0, label=None if labelled else "CBF active")
            labelled = True
            i = j + 1
        else:
            i += 1


def plot_trajectory(result: dict[str, Any], png: Path | str) -> None:
    """Figure (c): the reference path, the CLF + CBF trajectory round the zone (top view), and
    the safe margin along the episode with the CBF-active steps shaded."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr = result["trajectory"]
    ref = np.asarray(tr["reference"]) * 1e3
    cbf = tr["clf_cbf"]
    tip = np.asarray(cbf["tip"]) * 1e3
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(7.5, 8.0),
                                 gridspec_kw={"height_ratios": [2.2, 1.0]})
    for zone in tr["zones"]:
        ax.add_patch(_zone_patch(zone))
    ax.plot(ref[:, 0], ref[:, 1], "--", color="0.35", lw=1.2, label="reference path")
    ax.plot(tip[:, 0], tip[:, 1], "-", color="tab:blue", lw=1.8, label="CLF + CBF")
    iv = np.asarray(cbf["intervened"], dtype=bool)
    if iv.any():
        ax.plot(tip[1:][iv, 0], tip[1:][iv, 1], ".", color="tab:orange", ms=5,
                label="CBF active")
    ax.plot(*ref[0, :2], "o", color="tab:green", label="start")
    ax.plot(*ref[-1, :2], "s", color="k", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{tr['path'].capitalize()} path, top view (seed {tr['seed']}, "
                 f"beta {tr['beta']:g}, gamma {tr['gamma']:g})")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    margin = np.asarray([np.nan if m is None else m for m in cbf["safe_margin"]], float) * 1e3
    steps = np.arange(1, margin.size + 1)
    _shade_runs(bx, list(iv))
    bx.plot(steps, margin, "-", color="tab:blue", lw=1.5, label="safe margin (tip)")
    bx.axhline(0.0, color="tab:red", lw=1.0, label="zone boundary")
    bx.set_xlabel("step (0.1 s)")
    bx.set_ylabel("safe margin (mm)")
    bx.set_xlim(0.5, margin.size + 0.5)
    finite = margin[np.isfinite(margin)]
    if finite.size and finite.max() > MARGIN_CLIP_MM:
        low = min(-0.5, float(finite.min()) - 0.5)
        bx.set_ylim(low, MARGIN_CLIP_MM)
        bx.set_ylabel(f"safe margin (mm, clipped at {MARGIN_CLIP_MM:g})")
    bx.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def plot_ablation(result: dict[str, Any], png: Path | str) -> None:
    """Two panels: beta -> average tracking deviation, gamma -> average safe margin (mm), with
    the std of the per-episode means as error bars; gammas with collisions are marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    abl = result["ablation"]

    def series(rows: list[dict[str, Any]], gain: str, key: str) -> tuple[np.ndarray, ...]:
        x = np.array([r[gain] for r in rows], dtype=float)
        m = np.array([np.nan if r[key]["mean"] is None else r[key]["mean"] for r in rows]) * 1e3
        s = np.array([np.nan if r[key]["std"] is None else r[key]["std"] for r in rows]) * 1e3
        return x, m, s

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.0, 4.0))
    x, m, s = series(abl["beta"], "beta", "mean_deviation_m")
    ax.errorbar(x, m, yerr=s, fmt="o-", capsize=4, color="tab:blue")
    ax.set_xlabel("CLF gain beta (1/s)")
    ax.set_ylabel("avg. tracking deviation (mm)")
    ax.set_title(f"CLF only, {abl['path']} path")
    x, m, s = series(abl["gamma"], "gamma", "cbf_phase_dev_m")
    bx.errorbar(x, m, yerr=s, fmt="o-", capsize=4, color="tab:orange")
    hit = np.array([r["collision_rate"] > 0 for r in abl["gamma"]])
    if hit.any():
        bx.plot(x[hit], m[hit], "x", color="tab:red", ms=10, mew=2,
                label="collisions (see table)")
        bx.legend(loc="best", fontsize=8)
    bx.axhline(0.0, color="0.5", lw=0.8)
    bx.set_xlabel("CBF gain gamma (1/s)")
    bx.set_ylabel("avg. safe margin on CBF steps (mm)")
    bx.set_title(f"CLF + CBF, sampled_data={abl['sampled_data']!r}")
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)

