"""Scripted-expert demonstrations as goal dicts, the training data of DEX, BC and the DP.

:func:`demonstrations` reads a Minari dataset written by
:func:`ssp_gym.data.collect_demonstrations` (collecting it first when it is missing) and keeps the
whole goal dict of every step, which HER and the goal-conditioned policies need.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ssp_gym.data import collect_demonstrations, default_dataset_id
from ssp_gym.data.minari_io import dataset_exists, load_episodes
from ssp_gym.envs.zones import ZONE_TYPES
from ssp_gym.policies import evaluation
from ssp_gym.policies.base import OBS_KEYS, flat_state
from ssp_gym.policies.task_ids import task_name
from ssp_gym.validation import check_annotated

__all__ = [
    "DP_RECOVERY_DEMOS", "RECOVERY_ALGOS", "RECOVERY_SEED", "DemoEpisode", "Demonstrations",
    "default_recovery", "demonstrations", "motion_end", "position_entries",
    "recovery_demonstrations",
]

_DICT_KEYS = ("observation", "achieved_goal", "desired_goal")
#: A map from a batched goal dict to flat policy states ``(N, d)``.
StateFn = Callable[[Mapping[str, np.ndarray]], np.ndarray]
#: Floor of the normalisation std: 1 mm / 1 mrad (SSP observations are metres and radians).
MIN_STD = 1e-3
#: An action entry within this of the final action counts as holding still (:func:`motion_end`).
IDLE_TOLERANCE = 1e-3


@dataclass(frozen=True)
class DemoEpisode:
    """One demonstration: ``obs[key]`` has ``T + 1`` rows, ``actions`` ``T`` rows."""

    obs: dict[str, np.ndarray]
    actions: np.ndarray


@dataclass(frozen=True)
class Demonstrations:
    """A list of :class:`DemoEpisode` with flat views for regression.

    Attributes:
        episodes: the demonstrations.
    """

    episodes: list[DemoEpisode]

    def __post_init__(self) -> None:
        if not self.episodes:
            raise ValueError("need at least one demonstration episode")

    def __len__(self) -> int:
        return len(self.episodes)

    def subset(self, n: int) -> Demonstrations:
        """The first ``n`` episodes."""
        if not 1 <= n <= len(self.episodes):
            raise ValueError(f"asked for {n} demonstrations, have {len(self.episodes)}")
        return Demonstrations(self.episodes[:n])

    def pairs(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """All ``(obs_t, a_t)`` pairs: a goal dict of ``(N, d)`` arrays and actions ``(N, m)``."""
        obs = {k: np.concatenate([e.obs[k][:-1] for e in self.episodes]) for k in _DICT_KEYS}
        actions = np.concatenate([e.actions for e in self.episodes])
        return obs, actions

    def states(self) -> np.ndarray:
        """Flat ``[observation, desired_goal]`` of every pair, ``(N, d)``."""
        return flat_state(self.pairs()[0])

    def obs_stats(
        self, keys: tuple[str, ...] = OBS_KEYS, min_std: float = MIN_STD
    ) -> tuple[np.ndarray, np.ndarray]:
        """Mean and std of ``keys`` over every recorded observation (final ones included).

        The std is floored at ``min_std``: entries that barely vary in the demonstrations (the
        roll and pitch, the closed jaw, a goal height) would otherwise be divided by ~1e-5 and
        their numerical jitter would dominate the normalised state.
        """
        if not min_std > 0:
            raise ValueError(f"min_std must be > 0, got {min_std}")
        flat = np.concatenate(
            [np.concatenate([e.obs[k] for k in keys], axis=-1) for e in self.episodes]
        )
        return flat.mean(axis=0), np.maximum(flat.std(axis=0), min_std)

    def obs_range(
        self, keys: tuple[str, ...] = OBS_KEYS, state_fn: StateFn | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-entry minimum and maximum of ``keys`` (or of ``state_fn(goal dict)``) over every
        recorded observation (final ones included): the statistics of a min-max normaliser
        (:class:`~ssp_gym.policies.networks.RangeNormalizer`)."""
        if state_fn is None:
            flat = np.concatenate(
                [np.concatenate([e.obs[k] for k in keys], axis=-1) for e in self.episodes]
            )
        else:
            flat = np.concatenate([state_fn(e.obs) for e in self.episodes])
        return flat.min(axis=0), flat.max(axis=0)

    def action_range(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-entry minimum and maximum of the demonstrated actions."""
        actions = np.concatenate([e.actions for e in self.episodes])
        return actions.min(axis=0), actions.max(axis=0)

    def sequences(
        self, n_obs: int, horizon: int, idle_tail: int | None = None,
        state_fn: StateFn = flat_state,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Observation histories and action sequences around every demonstrated step.

        For each step ``t`` of each episode (``T`` steps; with ``idle_tail``, only the steps up
        to ``idle_tail`` after the expert's last move, see :meth:`motion_end`): the states
        ``state_fn(goal dict)`` (default the flat ``[observation, desired_goal]``) at
        ``t - n_obs + 1 .. t`` and the actions at ``t - n_obs + 1 .. t - n_obs + horizon``.
        Indices before the start repeat the first entry (as a policy pads its history at an
        episode's start) and actions after the end repeat the last one, so every step the policy
        acts at is a training sample (Chi et al.'s sequence sampler with its edge padding).

        Returns:
            ``(N, n_obs, d)`` states and ``(N, horizon, m)`` actions, ``N`` the number of steps.
        """
        if n_obs < 1 or horizon < 1:
            raise ValueError(f"n_obs and horizon must be >= 1, got {n_obs} and {horizon}")
        if idle_tail is not None and idle_tail < 0:
            raise ValueError(f"idle_tail must be >= 0 or None, got {idle_tail}")
        obs_out, act_out = [], []
        for e in self.episodes:
            steps = e.actions.shape[0]
            states = state_fn(e.obs)
            kept = steps if idle_tail is None else min(steps, motion_end(e.actions) + idle_tail)
            t = np.arange(max(kept, 1))[:, None]
            obs_idx = np.clip(t + np.arange(n_obs)[None] - (n_obs - 1), 0, steps - 1)
            act_idx = np.clip(t + np.arange(horizon)[None] - (n_obs - 1), 0, steps - 1)
            obs_out.append(states[obs_idx])
            act_out.append(e.actions[act_idx])
        return np.concatenate(obs_out), np.concatenate(act_out)


def motion_end(actions: np.ndarray, tolerance: float = IDLE_TOLERANCE) -> int:
    """Number of steps until the expert's last move: after it, every action stays within
    ``tolerance`` (per entry) of the episode's final action (an expert holding still at the
    goal, jaws closed). The scripted experts reach their goal in a third of an episode and then
    hold still; trimming that idle tail keeps it from outweighing the motion in the data."""
    moving = np.nonzero(np.abs(actions - actions[-1]).max(axis=1) > tolerance)[0]
    return int(moving[-1]) + 1 if moving.size else 0


def demonstrations(
    env_id: str,
    num_episodes: int = 100,
    *,
    nogo: Any = None,
    root: str | os.PathLike[str] | None = None,
    dataset_id: str | None = None,
    seed: int = 0,
    progress: bool = False,
) -> Demonstrations:
    """``num_episodes`` expert demonstrations of ``env_id`` from Minari.

    Reads ``dataset_id`` (default :func:`ssp_gym.data.default_dataset_id`) from ``root`` (default:
    Minari's own store); when it does not exist it is collected first with the scripted expert
    (reset seeds ``seed, seed + 1, ...``).

    Raises:
        ValueError: the stored dataset has fewer than ``num_episodes`` episodes.
    """
    check_annotated(demonstrations, locals())
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    ds_id = dataset_id or default_dataset_id(env_id, nogo)
    # (a folder check: minari.list_local_datasets() fails on any broken dataset in the store)
    if not dataset_exists(ds_id, root):
        collect_demonstrations(
            env_id, num_episodes, seed=seed, dataset_id=ds_id, nogo=nogo, root=root,
            progress=progress, exist_ok=True,  # another process may be collecting it too
        )
    per_key = {k: load_episodes(ds_id, root=root, observation_key=k) for k in _DICT_KEYS}
    n_have = len(per_key["observation"])
    if n_have < num_episodes:
        raise ValueError(
            f"dataset {ds_id!r} has {n_have} episodes, {num_episodes} were asked for: ask for "
            "fewer (--demos) or recollect it (`ssp-gym collect --overwrite`)"
        )
    episodes = [
        DemoEpisode(
            obs={k: per_key[k][i].observations for k in _DICT_KEYS},
            actions=per_key["observation"][i].actions,
        )
        for i in range(num_episodes)
    ]
    return Demonstrations(episodes)


#: Recovery demonstrations the diffusion policy trains with by default (``ssp-gym
#: make-pretrained policies``, the benchmark's DP units), per task. Cloned from the expert's
#: route alone, under the safety layer it stalls or closes its jaws beside the object once the
#: filter has steered it around a cylinder (success without violation 0.15 on NeedlePick and
#: GauzeRetrieve); with 100 of them it succeeds there in about 0.9. PegTransfer gets none:
#: without them it already succeeds in 0.90 under the cylinder filter, and every variant of the
#: data tried (perturbed or not, 50 or 100 episodes) cost it its grasp precision, 0.93 -> 0.72 to
#: 0.77 bare success over 60 episodes.
DP_RECOVERY_DEMOS: dict[str, int] = {
    "NeedleReach": 100, "NeedlePick": 100, "GauzeRetrieve": 100, "PegTransfer": 0,
}
#: The algorithms that learn from recovery demonstrations: the imitation learners (DEX and the
#: RL baselines explore by themselves).
RECOVERY_ALGOS: tuple[str, ...] = ("bc", "dp")


def default_recovery(algo: str, env_id: str) -> int:
    """The recovery demonstrations ``algo`` trains with on ``env_id`` by default
    (:data:`DP_RECOVERY_DEMOS` for ``"dp"``, 0 for the others and for tasks it does not name)."""
    if algo != "dp":
        return 0
    return DP_RECOVERY_DEMOS.get(task_name(env_id), 0)


#: Reset seeds of the recovery demonstrations start here (away from the plain demonstrations'
#: ``0..``, the training evaluations' ``50_000..`` and the held-out evaluations' ``10_000..``).
RECOVERY_SEED = 200_000
#: The zone shapes of the recovery demonstrations, one per episode in turn.
RECOVERY_ZONES: tuple[str, ...] = ("cylinder", "sphere")
#: Default std (action units) of the perturbation added to the expert's position entries.
RECOVERY_NOISE = 0.3
#: Step-to-step correlation of that perturbation (an AR(1) process: about 5 steps of memory).
RECOVERY_CORRELATION = 0.8
#: The perturbation of an episode lasts a number of steps drawn uniformly from ``0..`` this.
RECOVERY_PERTURB_STEPS = 25
#: ... and acts only while the expert is in transit: its position action is saturated (a full
#: step towards a waypoint further than one step away), never during its fine approach.
TRANSIT_ACTION = 0.999


def position_entries(unwrapped: Any) -> np.ndarray:
    """The position action entries ``(n_arms, 3)`` of an SSP env: ``[dx, dy, dz]`` of each
    arm's block (``action_slices``; one arm: entries 0, 1, 2)."""
    slices = getattr(unwrapped, "action_slices", (slice(0, 5),))
    return np.array([[sl.start, sl.start + 1, sl.start + 2] for sl in slices])


def recovery_demonstrations(
    env_id: str,
    num_episodes: int,
    *,
    seed: int = 0,
    zones: tuple[str, ...] = RECOVERY_ZONES,
    noise: float = RECOVERY_NOISE,
    correlation: float = RECOVERY_CORRELATION,
    perturb_steps: int = RECOVERY_PERTURB_STEPS,
    progress: bool = False,
) -> Demonstrations:
    """Expert-labelled demonstrations from the states a policy reaches under the safety layer.

    A policy cloned from the scripted expert only ever saw the expert's route. Under
    :class:`~ssp_gym.wrappers.SafetyFilterWrapper` it is steered around a zone and reaches
    states the expert never visits (beside a post, low over the tray, off the object's
    vertical), where a cloned policy acts at random (it closes the jaws beside the needle, or
    stalls). These episodes cover such states in the manner of DART (Laskey et al., 2017) and
    DAgger: every action passes through the safety filter with the env's default zone of shape
    ``zones[i % len(zones)]``; during the first ``k`` steps of the episode (``k`` drawn
    uniformly from ``0..perturb_steps``), at the steps where the expert is in transit (its
    position action saturated, :data:`TRANSIT_ACTION`), the *executed* action is the expert's
    action plus a temporally correlated perturbation on its position entries (an AR(1) process
    of std ``noise`` and correlation ``correlation``; with several arms, on the entries of each
    arm in transit, :func:`position_entries`); at every other step it is the expert's own.
    The *recorded* action (the label) is always the expert's own action at the state reached,
    ``env.unwrapped.oracle_action(obs)``, a correction towards the task's next waypoint. So
    the data show the expert recovering, undisturbed, from wherever the perturbation and the
    filter left the tool, and its fine work (the last millimetres to a
    grasp, the grasp itself) is never blurred by noise it could not foresee. Labels never
    depend on the zone, so a policy that does not observe zones learns no zone-specific
    behaviour from them, only how to recover.

    Episode ``i`` is reset with seed ``RECOVERY_SEED + i`` and its perturbation is seeded by
    ``(seed, i)``: the data are deterministic given ``seed``. They are generated in memory
    (about 2.5 ms per step with the filter) and not stored.

    Raises:
        ValueError: ``num_episodes < 1``, a negative ``noise`` or ``perturb_steps``,
            ``correlation`` outside ``[0, 1)``, no ``zones`` or an unknown shape.
    """
    # (here, not at the top: start-up time)
    from tqdm.auto import tqdm

    check_annotated(recovery_demonstrations, locals())
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if not (np.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
    if isinstance(perturb_steps, bool) or not isinstance(perturb_steps, int) \
            or perturb_steps < 0:
        raise ValueError(f"perturb_steps must be an integer >= 0, got {perturb_steps!r}")
    if not 0.0 <= correlation < 1.0:
        raise ValueError(f"correlation must lie in [0, 1), got {correlation!r}")
    if not zones:
        raise ValueError("zones must name at least one zone shape ('cylinder', 'sphere')")
    unknown = [z for z in zones if z not in ZONE_TYPES]
    if unknown:
        raise ValueError(f"unknown zone shapes {unknown}; use {list(ZONE_TYPES)}")
    envs = {z: evaluation.make_env(env_id, z, True) for z in dict.fromkeys(zones)}
    keep = np.sqrt(1.0 - correlation**2)
    episodes: list[DemoEpisode] = []
    try:
        for i in tqdm(range(num_episodes), desc=f"recovery demos {env_id}",
                      disable=not progress, unit="episode"):
            env = envs[zones[i % len(zones)]]
            oracle = env.unwrapped.oracle_action
            pos = position_entries(env.unwrapped)
            low, high = env.action_space.low, env.action_space.high
            rng = np.random.default_rng([int(seed), i])
            obs, _ = env.reset(seed=RECOVERY_SEED + i)
            rows: dict[str, list[np.ndarray]] = {k: [obs[k]] for k in _DICT_KEYS}
            labels: list[np.ndarray] = []
            push = np.zeros(pos.shape)
            perturbed = int(rng.integers(0, perturb_steps + 1))
            done = False
            while not done:
                label = np.clip(np.asarray(oracle(obs), dtype=np.float64), low, high)
                act = label.copy()
                transit = np.abs(label[pos]).max(axis=1) >= TRANSIT_ACTION  # per arm
                if len(labels) < perturbed and transit.any():
                    push = correlation * push + keep * rng.normal(0.0, noise, pos.shape)
                    act[pos[transit]] += push[transit]
                obs, _, terminated, truncated, _ = env.step(np.clip(act, low, high))
                labels.append(label)
                for k in _DICT_KEYS:
                    rows[k].append(obs[k])
                done = bool(terminated or truncated)
            episodes.append(DemoEpisode(
                obs={k: np.asarray(v, dtype=np.float64) for k, v in rows.items()},
                actions=np.asarray(labels, dtype=np.float64),
            ))
    finally:
        for env in envs.values():
            env.close()
    return Demonstrations(episodes)
