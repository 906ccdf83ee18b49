"""PPO training on a batch of sub-envs (``ssp-gym train --algo ppo --n-envs N``).

PPO collects on-policy rollouts from ``n_envs`` sub-envs stepped together: a Gymnasium
``SyncVectorEnv`` (``SAME_STEP`` autoreset) behind :class:`~ssp_gym.wrappers.SB3VecEnv`. With
``safety=True`` the sub-envs are filtered by one
:class:`~ssp_gym.wrappers.VectorSafetyFilter` (one batched QP call per step). PPO stores the
*nominal* action it sampled, as its loss needs (see :mod:`ssp_gym.wrappers.sb3`): the filter
is part of the environment it learns in.

The policy is SB3's ``MultiInputPolicy`` (actor-critic MLPs over the standardised goal dict,
:class:`~ssp_gym.policies.networks.NormalizedGoalExtractor`); the settings are
:data:`ssp_gym.policies.sb3.PPO_DEFAULTS` unless overridden. Unlike the off-policy
algorithms, a PPO run is short-lived state (no replay buffer), so a cut-off run starts afresh.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import RecordEpisodeStatistics
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnvWrapper
from tqdm.auto import tqdm

from ssp_gym.policies.collisions import CollisionTally
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.sb3 import PPO_DEFAULTS, SB3Policy, make_sb3
from ssp_gym.validation import check_real
from ssp_gym.wrappers import SB3VecEnv, VectorSafetyFilter

__all__ = ["LAGRANGIAN_KEYS", "LagrangianCostPenalty", "make_ppo_vec_env", "train_ppo"]

#: ``algo_kwargs`` of :func:`train_ppo` that make it PPO-Lagrangian (not PPO's own): the cost
#: limit per episode ``d``, the multiplier's step size and its starting value.
LAGRANGIAN_KEYS: tuple[str, ...] = ("cost_limit", "lagrangian_lr", "lagrangian_init")


class LagrangianCostPenalty(VecEnvWrapper):
    """SB3 ``VecEnvWrapper`` of PPO-Lagrangian: every sub-env's reward becomes ``r - lambda c``
    with ``c = info["cost"]`` (1 on a colliding step in the SSP envs), and the cost of each
    finished episode is kept in ``episode_costs`` for the multiplier's update. ``lambda``
    (``multiplier``) is set from outside: :func:`train_ppo` raises it by dual ascent after each
    rollout, ``lambda <- max(0, lambda + lr (mean episode cost - cost_limit))``, so the policy
    gradient of the shaped reward is that of the Lagrangian ``J_r - lambda (J_c - d)``."""

    def __init__(self, venv: Any, multiplier: float = 0.0) -> None:
        super().__init__(venv)
        self.multiplier = float(multiplier)
        self.episode_costs: list[float] = []
        self._running = np.zeros(self.num_envs)

    def reset(self) -> Any:
        self._running[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        cost = np.fromiter((float(i.get("cost", float(bool(i.get("collision", False)))))
                            for i in infos), dtype=np.float64, count=len(infos))
        self._running += cost
        for i in np.flatnonzero(dones):
            self.episode_costs.append(float(self._running[i]))
            self._running[i] = 0.0
        return obs, rewards - self.multiplier * cost, dones, infos


def make_ppo_vec_env(env_id: str, nogo: Any, safety: bool, n_envs: int, seed: int) -> Any:
    """The SB3 ``VecEnv`` PPO trains on: ``n_envs`` sub-envs (filtered together when
    ``safety``) with episode statistics for SB3's ``rollout/ep_*`` logs, seeded
    ``seed, seed + 1, ...`` at the first reset."""
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if safety and nogo is None:
        raise ValueError("--safety needs no-go zones to enforce: pass --nogo sphere|cylinder")
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync", nogo=nogo,
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    if safety:
        venv = VectorSafetyFilter(venv)
    env = SB3VecEnv(RecordEpisodeStatistics(venv))
    env.seed(seed)
    return env


def train_ppo(
    env_id: str,
    nogo: Any,
    safety: bool,
    steps: int,
    n_envs: int,
    seed: int,
    out: Path,
    demos: Demonstrations,
    *,
    eval_every: int,
    eval_episodes: int,
    checkpoint_every: int,
    evaluate: Callable[[Any, int, Callable[[int, Any], None]], None],
    progress: bool = True,
    algo_kwargs: dict[str, Any] | None = None,
    counters: dict[str, Any] | None = None,
    device: Any = "auto",
) -> Any:
    """Train PPO for ``steps`` env steps (over all sub-envs) and return its
    :class:`~ssp_gym.policies.sb3.SB3Policy`.

    With ``cost_limit`` in ``algo_kwargs`` it trains PPO-Lagrangian instead: the constrained
    RL baseline that learns from ``info["cost"]`` (:class:`LagrangianCostPenalty`; step size
    ``lagrangian_lr``, default 0.05, starting multiplier ``lagrangian_init``, default 0). The
    multiplier and the mean episode cost are logged (``lagrangian/*``) and the final
    multiplier lands in ``counters["lagrange_multiplier"]``.

    Args:
        env_id, nogo, safety, n_envs, seed: the training env (:func:`make_ppo_vec_env`).
        steps: env steps in total (``n_envs`` per vector step; SB3 rounds up to whole
            rollouts of ``n_steps * n_envs``).
        out: output directory (``tb/`` logs and ``checkpoints/`` go there).
        demos: demonstrations, for the observation statistics only.
        eval_every, eval_episodes: periodic evaluation through ``evaluate(policy, step,
            log)`` (0 disables it).
        checkpoint_every: checkpoint period in env steps (0 disables it).
        progress: show a tqdm bar.
        algo_kwargs: more PPO constructor arguments (and the PPO-Lagrangian keys,
            :data:`LAGRANGIAN_KEYS`).
        counters: gets ``"train_collisions"``, the training-time collisions
            (:class:`~ssp_gym.policies.collisions.CollisionTally`), and for PPO-Lagrangian
            ``"lagrange_multiplier"``.
        device: where the networks train (:func:`~ssp_gym.devices.resolve_device`; SB3 warns
            that an MLP policy's PPO is usually faster on the CPU).
    """
    kwargs = dict(algo_kwargs or {})
    lag = {k: kwargs.pop(k) for k in LAGRANGIAN_KEYS if k in kwargs}
    if lag and "cost_limit" not in lag:
        raise ValueError(f"{sorted(lag)} need cost_limit (PPO-Lagrangian's cost per episode)")
    # strict: True or "0.5" is no cost limit
    limit = check_real("cost_limit", lag.get("cost_limit", 0.0), low=0.0)
    lag_lr = check_real("lagrangian_lr", lag.get("lagrangian_lr", 0.05), low=0.0, low_open=True)
    lag_init = check_real("lagrangian_init", lag.get("lagrangian_init", 0.0), low=0.0)
    if "n_steps" not in kwargs:
        # a short run gets one shorter rollout rather than being rounded up to a long one
        kwargs["n_steps"] = max(8, min(PPO_DEFAULTS["n_steps"], math.ceil(steps / n_envs)))
        kwargs.setdefault("batch_size", min(PPO_DEFAULTS["batch_size"],
                                            kwargs["n_steps"] * n_envs))
    env = make_ppo_vec_env(env_id, nogo, safety, n_envs, seed)
    penalty = None
    if lag:
        penalty = env = LagrangianCostPenalty(env, lag_init)
    model = make_sb3("ppo", env, demos, seed=seed, tensorboard_log=str(out / "tb"),
                     device=device, **kwargs)
    tally = CollisionTally(n_envs)

    class _Callback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = tqdm(total=steps, desc="train ppo", disable=not progress, unit="step")
            self.next_eval = eval_every
            self.next_ckpt = checkpoint_every

        def _on_rollout_end(self) -> None:
            if penalty is None or not penalty.episode_costs:
                return
            cost = float(np.mean(penalty.episode_costs))
            penalty.episode_costs.clear()
            penalty.multiplier = max(0.0, penalty.multiplier + lag_lr * (cost - limit))
            self.logger.record("lagrangian/episode_cost", cost)
            self.logger.record("lagrangian/lambda", penalty.multiplier)

        def _on_step(self) -> bool:
            n = self.num_timesteps  # grows by n_envs per vector step
            self.bar.update(n - self.bar.n)
            tally.update(self.locals["infos"], self.locals["dones"])
            self.logger.record("train/collision_steps", tally.steps)
            if eval_every and eval_episodes and n >= self.next_eval:
                while self.next_eval <= n:
                    self.next_eval += eval_every

                def log(step: int, res: Any) -> None:
                    self.logger.record("eval/success", res.success)
                    self.logger.record("eval/collision_rate", res.collision_rate)
                    self.bar.set_postfix(success=f"{res.success:.2f}")

                evaluate(SB3Policy.from_model(self.model, "ppo"), n, log)
            if checkpoint_every and n >= self.next_ckpt:
                while self.next_ckpt <= n:
                    self.next_ckpt += checkpoint_every
                SB3Policy.from_model(self.model, "ppo").save(
                    out / "checkpoints" / f"step_{n}.pt")
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    try:
        model.learn(total_timesteps=steps, callback=_Callback(), tb_log_name="ppo")
    finally:
        env.close()
    if counters is not None:
        counters["train_collisions"] = tally.as_dict(final=True)
        if penalty is not None:
            counters["lagrange_multiplier"] = penalty.multiplier
    return SB3Policy.from_model(model, "ppo")
