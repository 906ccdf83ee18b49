"""DEX: demonstration-guided DDPG (Huang et al. 2023, the paper's "Demonstration-guided RL").

DDPG with hindsight experience replay whose critic target and actor objective both carry the
distance to a non-parametric expert ``pi_e``:

    y = r + gamma (1 - done) [Q'(s', pi'(s')) - lambda D(pi'(s'), pi_e(s'))]
    J(pi) = E[Q(s, pi(s)) - lambda D(pi(s), pi_e(s))],      D(a, b) = ||a - b||^2 / dim(a)

with ``lambda`` the auxiliary weight (5). ``pi_e`` (:class:`DemoExpert`) is a kernel regression
over the ``k = 5`` nearest demonstration states in the normalised ``[observation, desired_goal]``
space (a ``scipy`` ``cKDTree``):

    pi_e(s) = sum_i exp(-||s - s_i||) a_i / sum_i exp(-||s - s_i||).

The expert is evaluated on the (HER-relabelled) states of each minibatch. The replay buffer is
prefilled with the demonstrations themselves (``prefill_demos``). Under a safety filter the
buffer keeps the applied (filtered) action (:class:`AppliedActionMixin`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from scipy.spatial import cKDTree
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.her import HerReplayBuffer

from ssp_gym.policies.base import OBS_KEYS, flat_state
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import NormalizedGoalExtractor

__all__ = ["DEX", "AppliedActionMixin", "DemoExpert", "prefill_her_buffer"]


class AppliedActionMixin:
    """Store the action the env really applied (``info["safety"]["action"]`` of a
    :class:`~ssp_gym.wrappers.SafetyFilterWrapper`) instead of the agent's nominal one, so that
    each replayed transition ``(s, a, s')`` is one the dynamics produced. Without a filter
    nothing changes. Mix in before the SB3 off-policy class. The algorithm-level counterpart
    of :class:`ssp_gym.wrappers.SafeHerReplayBuffer` (same conversion,
    :func:`ssp_gym.wrappers.sb3.to_policy_scale`), for algorithms such as :class:`DEX` that
    manage their own buffer.
    """

    def _store_transition(self, replay_buffer: Any, buffer_action: np.ndarray, new_obs: Any,
                          reward: np.ndarray, dones: np.ndarray, infos: list[dict[str, Any]]
                          ) -> None:
        from ssp_gym.wrappers.sb3 import to_policy_scale

        space = self.action_space  # type: ignore[attr-defined]
        for i, info in enumerate(infos):
            safety = info.get("safety")
            if isinstance(safety, dict) and "action" in safety:
                buffer_action = buffer_action.copy()
                applied = np.asarray(safety["action"], dtype=np.float64).reshape(-1)
                buffer_action[i] = to_policy_scale(applied, space.low, space.high)
        super()._store_transition(  # type: ignore[misc]
            replay_buffer, buffer_action, new_obs, reward, dones, infos
        )


class DemoExpert:
    """DEX's non-parametric expert over demonstration state-action pairs.

    Args:
        states: demonstration states ``(N, d)`` (``[observation, desired_goal]``).
        actions: their actions ``(N, m)``.
        k: neighbours used (the paper and DEX: 5; capped at ``N``).
        mean, std: normalisation of the states (default: the statistics of ``states``, std
            floored at 1e-6); distances are taken between normalised states.
    """

    def __init__(
        self,
        states: np.ndarray,
        actions: np.ndarray,
        k: int = 5,
        mean: np.ndarray | None = None,
        std: np.ndarray | None = None,
    ) -> None:
        s = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        if s.ndim != 2 or a.ndim != 2 or s.shape[0] != a.shape[0] or s.shape[0] == 0:
            raise ValueError(
                f"states (N, d) and actions (N, m) must have the same N >= 1, got {s.shape} "
                f"and {a.shape}"
            )
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(a))):
            raise ValueError("demonstration states and actions must be finite")
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}")
        self.mean = s.mean(axis=0) if mean is None else np.asarray(mean, dtype=np.float64)
        self.std = (np.maximum(s.std(axis=0), 1e-6) if std is None
                    else np.asarray(std, dtype=np.float64))
        if self.mean.shape != (s.shape[1],) or self.std.shape != (s.shape[1],) or np.any(
            self.std <= 0
        ):
            raise ValueError(f"mean and std must be ({s.shape[1]},) with std > 0")
        self.k = min(int(k), s.shape[0])
        self.actions = a
        self.tree = cKDTree((s - self.mean) / self.std)

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations, k: int = 5) -> DemoExpert:
        """The expert over every step of ``demos``, normalised with their statistics."""
        obs, actions = demos.pairs()
        mean, std = demos.obs_stats()
        return cls(flat_state(obs), actions, k, mean, std)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """Expert actions ``(B, m)`` for states ``(B, d)`` (or ``(m,)`` for one ``(d,)``)."""
        s = np.asarray(states, dtype=np.float64)
        single = s.ndim == 1
        s = np.atleast_2d(s)
        if s.shape[1] != self.mean.shape[0]:
            raise ValueError(f"states must have {self.mean.shape[0]} entries, got {s.shape[1]}")
        dist, idx = self.tree.query((s - self.mean) / self.std, k=self.k)
        dist = dist.reshape(s.shape[0], self.k)
        idx = idx.reshape(s.shape[0], self.k)
        # exp(-d_i) / sum_j exp(-d_j), shifted by the nearest distance for stability.
        w = np.exp(-(dist - dist[:, :1]))
        w /= w.sum(axis=1, keepdims=True)
        out = np.einsum("bk,bkm->bm", w, self.actions[idx])
        return out[0] if single else out


def prefill_her_buffer(buffer: HerReplayBuffer, demos: Demonstrations, env: Any) -> int:
    """Add every demonstration step to a HER buffer (one env); returns the steps added.

    Rewards are recomputed with ``env.compute_reward``; each demonstration ends as a time-limit
    truncation (bootstrapped, as the env's own episodes are).
    """
    if buffer.n_envs != 1:
        raise ValueError("prefilling needs a replay buffer of one env")
    added = 0
    for ep in demos.episodes:
        T = ep.actions.shape[0]
        rewards = np.asarray(
            env.env_method("compute_reward", ep.obs["achieved_goal"][1:],
                           ep.obs["desired_goal"][1:], None, indices=[0])[0]
        )
        for t in range(T):
            last = t == T - 1
            buffer.add(
                {k: v[t][None] for k, v in ep.obs.items()},
                {k: v[t + 1][None] for k, v in ep.obs.items()},
                np.clip(ep.actions[t][None], -1.0, 1.0),
                np.array([rewards[t]]),
                np.array([last]),
                [{"TimeLimit.truncated": True} if last else {}],
            )
            added += 1
    return added


class DEX(AppliedActionMixin, TD3):
    """Demonstration-guided DDPG with HER (see the module docstring); an SB3 off-policy
    algorithm (``learn``, ``predict``, callbacks and TensorBoard as for SB3's ``DDPG``).

    Args:
        env: a goal-dict env (an SSP task) or a ``VecEnv`` of one.
        demos: the demonstrations (expert regression and buffer prefill).
        aux_weight: ``lambda``, weight of the distance to the expert (DEX: 5).
        k: neighbours of the expert (5).
        prefill_demos: put the demonstrations into the replay buffer before learning.
        learning_rate: actor and critic learning rate (1e-3).
        buffer_size: replay capacity (1e5).
        learning_starts: env steps before the first update.
        batch_size: minibatch (128).
        tau: Polyak rate (0.005).
        gamma: discount (0.99).
        action_noise_std: std of the Gaussian exploration noise (0.1).
        n_sampled_goal: HER goals per transition (4, strategy "future").
        net_arch: hidden widths of actor and critic (three 256-unit layers).
        train_freq, gradient_steps: as in SB3.
        policy_kwargs: more policy arguments (merged over the defaults).
        tensorboard_log, verbose, seed, device: as in SB3.
    """

    def __init__(
        self,
        env: Any,
        demos: Demonstrations,
        *,
        aux_weight: float = 5.0,
        k: int = 5,
        prefill_demos: bool = True,
        learning_rate: float = 1e-3,
        buffer_size: int = 100_000,
        learning_starts: int = 100,
        batch_size: int = 128,
        tau: float = 0.005,
        gamma: float = 0.99,
        action_noise_std: float = 0.1,
        n_sampled_goal: int = 4,
        net_arch: Sequence[int] = (256, 256, 256),
        train_freq: int = 1,
        gradient_steps: int = 1,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: str = "cpu",
    ) -> None:
        if not aux_weight >= 0:
            raise ValueError(f"aux_weight must be >= 0, got {aux_weight}")
        if not action_noise_std >= 0:
            raise ValueError(f"action_noise_std must be >= 0, got {action_noise_std}")
        self.aux_weight = float(aux_weight)
        self.expert = DemoExpert.from_demonstrations(demos, k=k)
        self.demos = demos
        mean, std = demos.obs_stats()
        kwargs: dict[str, Any] = {
            "net_arch": list(net_arch),
            "n_critics": 1,
            "features_extractor_class": NormalizedGoalExtractor,
            "features_extractor_kwargs": {"mean": mean.tolist(), "std": std.tolist()},
        }
        kwargs.update(policy_kwargs or {})
        super().__init__(
            "MultiInputPolicy",
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            action_noise=None,
            replay_buffer_class=HerReplayBuffer,
            replay_buffer_kwargs={"n_sampled_goal": n_sampled_goal,
                                  "goal_selection_strategy": "future"},
            # DDPG: no delayed updates, no target smoothing (noise clipped to zero).
            policy_delay=1,
            target_policy_noise=0.1,
            target_noise_clip=0.0,
            policy_kwargs=kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=True,
        )
        if not isinstance(self.observation_space, spaces.Dict):
            raise ValueError("DEX needs a goal-dict env (observation, achieved/desired goal)")
        m = self.action_space.shape[0]
        if self.expert.actions.shape[1] != m:
            raise ValueError(
                f"demonstration actions have {self.expert.actions.shape[1]} entries, the env "
                f"{m}: are they from another task?"
            )
        self.action_noise = NormalActionNoise(np.zeros(m), action_noise_std * np.ones(m))
        self.last_critic_loss = float("nan")
        self.last_actor_loss = float("nan")
        if prefill_demos:
            prefill_her_buffer(self.replay_buffer, demos, self.env)

    def _expert_actions(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        state = np.concatenate([obs[k].cpu().numpy().reshape(obs[k].shape[0], -1)
                                for k in OBS_KEYS], axis=1)
        return torch.as_tensor(self.expert(state), dtype=torch.float32, device=self.device)

    def train(self, gradient_steps: int, batch_size: int = 128) -> None:
        """DDPG updates with the expert-distance term in the target and the actor loss."""
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        actor_losses, critic_losses, distances = [], [], []
        dim = float(self.action_space.shape[0])
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            with torch.no_grad():
                next_actions = self.actor_target(data.next_observations).clamp(-1, 1)
                next_q = torch.cat(self.critic_target(data.next_observations, next_actions), 1)
                next_q, _ = torch.min(next_q, dim=1, keepdim=True)
                expert_next = self._expert_actions(data.next_observations)
                aux_next = -((next_actions - expert_next) ** 2).sum(1, keepdim=True) / dim
                target = data.rewards + (1 - data.dones) * self.gamma * (
                    next_q + self.aux_weight * aux_next
                )
                target = target.clamp(max=0.0)  # rewards and the distance term are <= 0
            current = self.critic(data.observations, data.actions)
            critic_loss = sum(F.mse_loss(q, target) for q in current)
            assert isinstance(critic_loss, torch.Tensor)
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()
            critic_losses.append(critic_loss.item())

            pi = self.actor(data.observations)
            expert = self._expert_actions(data.observations)
            distance = ((pi - expert) ** 2).sum(1) / dim
            q_pi = self.critic.q1_forward(data.observations, pi).squeeze(1)
            actor_loss = (-q_pi + self.aux_weight * distance).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()
            actor_losses.append(actor_loss.item())
            distances.append(distance.mean().item())

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
            polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
            polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        self.last_critic_loss = float(np.mean(critic_losses))
        self.last_actor_loss = float(np.mean(actor_losses))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/actor_loss", self.last_actor_loss)
        self.logger.record("train/critic_loss", self.last_critic_loss)
        self.logger.record("train/expert_distance", float(np.mean(distances)))

    def _excluded_save_params(self) -> list[str]:
        # The expert (a KD-tree) and the demonstrations are rebuilt from data, never pickled.
        return [*super()._excluded_save_params(), "expert", "demos"]
