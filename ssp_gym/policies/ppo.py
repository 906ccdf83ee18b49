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

from ssp_gym.policies.demos import Demonstrations

__all__ = ["make_ppo_vec_env", "train_ppo"]


def make_ppo_vec_env(env_id: str, nogo: Any, safety: bool, n_envs: int, seed: int) -> Any:
    """The SB3 ``VecEnv`` PPO trains on: ``n_envs`` sub-envs (filtered together when
    ``safety``) with episode statistics for SB3's ``rollout/ep_*`` logs, seeded
    ``seed, seed + 1, ...`` at the first reset."""
    import gymnasium as gym
    from gymnasium.vector import AutoresetMode
    from gymnasium.wrappers.vector import RecordEpisodeStatistics

    from ssp_gym.wrappers import SB3VecEnv

    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}")
    if safety and nogo is None:
        raise ValueError("--safety needs no-go zones to enforce: pass --nogo sphere|cylinder")
    venv = gym.make_vec(env_id, num_envs=n_envs, vectorization_mode="sync", nogo=nogo,
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP})
    if safety:
        from ssp_gym.wrappers import VectorSafetyFilter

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
) -> Any:
    """Train PPO for ``steps`` env steps (over all sub-envs) and return its
    :class:`~ssp_gym.policies.sb3.SB3Policy`.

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
        algo_kwargs: more PPO constructor arguments.
    """
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    from ssp_gym.policies.sb3 import PPO_DEFAULTS, SB3Policy, make_sb3

    kwargs = dict(algo_kwargs or {})
    if "n_steps" not in kwargs:
        # a short run gets one shorter rollout rather than being rounded up to a long one
        kwargs["n_steps"] = max(8, min(PPO_DEFAULTS["n_steps"], math.ceil(steps / n_envs)))
        kwargs.setdefault("batch_size", min(PPO_DEFAULTS["batch_size"],
                                            kwargs["n_steps"] * n_envs))
    env = make_ppo_vec_env(env_id, nogo, safety, n_envs, seed)
    model = make_sb3("ppo", env, demos, seed=seed, tensorboard_log=str(out / "tb"), **kwargs)

    class _Callback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = tqdm(total=steps, desc="train ppo", disable=not progress, unit="step")
            self.next_eval = eval_every
            self.next_ckpt = checkpoint_every

        def _on_step(self) -> bool:
            n = self.num_timesteps  # grows by n_envs per vector step
            self.bar.update(n - self.bar.n)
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
    return SB3Policy.from_model(model, "ppo")
