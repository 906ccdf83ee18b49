"""DEX: demonstration-guided DDPG (Huang et al. 2023, the paper's "Demonstration-guided RL").

DDPG with hindsight experience replay whose critic target and actor objective both carry the
distance to a non-parametric expert ``pi_e``:

    y = r + gamma (1 - done) [Q'(s', pi'(s')) - lambda D(pi'(s'), pi_e(s'))]
    J(pi) = E[Q(s, pi(s)) - lambda D(pi(s), pi_e(s))],      D(a, b) = ||a - b||^2 / dim(a)

with ``lambda`` the auxiliary weight (5). ``pi_e`` (:class:`DemoExpert`) is a kernel regression
over the ``k = 5`` nearest demonstration states in the normalised ``[observation, desired_goal]``
space (a ``scipy`` ``cKDTree``):

    pi_e(s) = sum_i exp(-||s - s_i||) a_i / sum_i exp(-||s - s_i||).

The expert is evaluated on the (HER-relabelled) states of each minibatch. Where its neighbours
come from is ``expert_neighbours``:

- ``"all"`` (default): from every demonstration state (a KD-tree, :class:`DemoExpert`): exact
  neighbours; each query searches the whole demonstration set, about a third of an update's
  time once the policy explores away from the demonstrations. The minibatch's rows that HER
  did not relabel keep their expert actions in the replay buffer (:class:`DEXReplayBuffer`),
  so only the relabelled rows and the new real ones are searched: the same numbers, fewer
  searches.
- ``"minibatch"`` (as the original med-air/DEX does): from a minibatch of demonstration
  transitions sampled (and HER-relabelled, strategy "future") for every update, the same size as
  the replay minibatch; ``pi_e(s')`` uses the demonstrations' next states and next actions.
  Exact brute-force distances over ``batch x batch`` pairs, cheap next to the networks. It is
  not the default because 128 demonstration states are too coarse a neighbourhood for
  PegTransfer's grasp: at 100k env steps DEX never grasps the block with it (at 40 and at 100
  updates per episode), and grasps and places it with ``"all"`` (docs/performance.md).

The schedule is the original's: after each collected episode (``episode_steps``, 100 steps per
env), ``updates_per_episode`` gradient updates (40) per collected episode, i.e. 0.4 updates per
env step; ``train_freq`` and ``gradient_steps`` override it (SB3's meaning). On NeedlePick that
schedule often leaves the carried needle 3 to 6 mm from the goal (success: within 5 mm): near the
goal the expert term returns the zero action of a demonstration holding still at its own goal a
few millimetres away, and the actor stops there too. With 100 updates per episode the same seeds
end within 5 mm more often, so the full profile trains NeedlePick at 100
(``ssp_gym/benchmark/profiles/full.toml``, docs/performance.md). The replay buffer is prefilled
with the demonstrations themselves (``prefill_demos``). Under a safety filter the
buffer keeps the agent's nominal action, or the applied one (:class:`AppliedActionMixin`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.type_aliases import (
    TrainFreq,
    TrainFrequencyUnit,
)
from stable_baselines3.common.utils import polyak_update

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import OBS_KEYS
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.dex_buffer import AppliedActionMixin, DEXReplayBuffer, prefill_her_buffer
from ssp_gym.policies.dex_expert import DemoBatchSampler, DemoExpert, knn_regression
from ssp_gym.policies.networks import NormalizedGoalExtractor
from ssp_gym.validation import check_annotated

__all__ = ["DEX", "AppliedActionMixin", "DEXReplayBuffer", "DemoBatchSampler", "DemoExpert",
           "knn_regression", "prefill_her_buffer"]


def _fused_adam_kwargs(device: torch.device) -> dict[str, Any]:
    """``{"fused": True}`` where this torch has a fused Adam on ``device``, else
    ``{"foreach": True}``."""
    try:
        torch.optim.Adam([torch.zeros(1, device=device, requires_grad=True)], fused=True)
    except (RuntimeError, TypeError, ValueError):
        return {"foreach": True}
    return {"fused": True}


def _episode_steps(env: Any) -> int:
    spec = getattr(env, "spec", None)
    if spec is None and hasattr(env, "get_attr"):
        spec = env.get_attr("spec", [0])[0]
    steps = getattr(spec, "max_episode_steps", None)
    return int(steps) if steps else 100


class DEX(AppliedActionMixin, TD3):
    """Demonstration-guided DDPG with HER (see the module docstring); an SB3 off-policy
    algorithm (``learn``, ``predict``, callbacks and TensorBoard as for SB3's ``DDPG``).

    Args:
        env: a goal-dict env (an SSP task) or a ``VecEnv`` of them.
        demos: the demonstrations (expert regression and buffer prefill).
        aux_weight: ``lambda``, weight of the distance to the expert (DEX: 5).
        k: neighbours of the expert (5).
        expert_neighbours: ``"all"`` (among every demonstration state, default) or
            ``"minibatch"`` (the original's: among a demonstration minibatch sampled per
            update).
        prefill_demos: put the demonstrations into the replay buffer before learning.
        learning_rate: actor and critic learning rate (1e-3).
        buffer_size: replay capacity (1e5).
        learning_starts: env steps before the first update.
        batch_size: minibatch (128), of replay and of demonstration transitions.
        tau: Polyak rate (0.005).
        gamma: discount (0.99).
        action_noise_std: std of the Gaussian exploration noise (0.1).
        n_sampled_goal: HER goals per transition (4, strategy "future").
        net_arch: hidden widths of actor and critic (three 256-unit layers).
        updates_per_episode: gradient updates per collected episode (the original: 40).
        episode_steps: steps of an episode (default: the env's time limit, else 100).
        train_freq, gradient_steps: as in SB3; default (``None`` for both): the episode
            schedule above.
        policy_kwargs: more policy arguments (merged over the defaults; the optimiser is a
            fused Adam where torch has one on the device).
        tensorboard_log, verbose, seed: as in SB3.
        device: where the networks train: ``"auto"`` (CUDA, else MPS, else the CPU) or a
            device (:func:`~ssp_gym.devices.resolve_device`; SB3's own ``"auto"`` never picks
            MPS). The expert's neighbour search and the replay buffer stay in numpy on the CPU;
            a seed reproduces a CPU run bit for bit, a GPU run statistically
            (:mod:`ssp_gym.devices`).
    """

    def __init__(
        self,
        env: Any,
        demos: Demonstrations,
        *,
        aux_weight: float = 5.0,
        k: int = 5,
        expert_neighbours: str = "all",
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
        updates_per_episode: float = 40.0,
        episode_steps: int | None = None,
        train_freq: int | None = None,
        gradient_steps: int | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: DeviceSpec = "auto",
    ) -> None:
        check_annotated(DEX.__init__, locals())  # strict types: True is no buffer size
        device = resolve_device(device)
        if not aux_weight >= 0:
            raise ValueError(f"aux_weight must be >= 0, got {aux_weight}")
        if not action_noise_std >= 0:
            raise ValueError(f"action_noise_std must be >= 0, got {action_noise_std}")
        if expert_neighbours not in ("minibatch", "all"):
            raise ValueError(
                f"expert_neighbours must be 'minibatch' or 'all', got {expert_neighbours!r}")
        if not updates_per_episode > 0:
            raise ValueError(f"updates_per_episode must be > 0, got {updates_per_episode}")
        if episode_steps is not None and episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        n_envs = int(getattr(env, "num_envs", 1))
        ep_steps = int(episode_steps) if episode_steps is not None else _episode_steps(env)
        # The original's schedule (train_freq/gradient_steps None): collect one episode per env
        # (episode_steps steps), then updates_per_episode updates per collected episode; the
        # last round is cut at the budget (collect_rollouts) and train() turns the collected
        # transitions into updates (gradient_steps=-1: SB3 passes their number).
        self._rounds = train_freq is None and gradient_steps is None
        if train_freq is None:
            train_freq = ep_steps
        if gradient_steps is None:
            gradient_steps = -1 if self._rounds else max(
                1, round(updates_per_episode * n_envs * train_freq / ep_steps))
        self._updates_per_transition = float(updates_per_episode) / ep_steps
        self._update_carry = 0.0
        self.updates_per_episode = float(updates_per_episode)
        self.expert_neighbours = expert_neighbours
        self.aux_weight = float(aux_weight)
        self.k = int(k)
        # the KD-tree over every demonstration state only serves expert_neighbours="all"
        self.expert = (DemoExpert.from_demonstrations(demos, k=k)
                       if expert_neighbours == "all" else None)
        self.demos = demos
        mean, std = demos.obs_stats()
        self.demo_sampler = DemoBatchSampler(demos, mean, std, n_sampled_goal, device=device)
        kwargs: dict[str, Any] = {
            "net_arch": list(net_arch),
            "n_critics": 1,
            "features_extractor_class": NormalizedGoalExtractor,
            "features_extractor_kwargs": {"mean": mean.tolist(), "std": std.tolist()},
            "optimizer_kwargs": _fused_adam_kwargs(device),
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
            replay_buffer_class=DEXReplayBuffer,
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
        demo_dim = demos.episodes[0].actions.shape[1]
        if demo_dim != m:
            raise ValueError(
                f"demonstration actions have {demo_dim} entries, the env "
                f"{m}: are they from another task?"
            )
        # (SB3 vectorises it over several envs when learning starts)
        self.action_noise = NormalActionNoise(np.zeros(m), action_noise_std * np.ones(m))
        self.last_critic_loss = float("nan")
        self.last_actor_loss = float("nan")
        if prefill_demos:
            prefill_her_buffer(self.replay_buffer, demos, self.env)

    def _sample_action(self, learning_starts: int, action_noise: Any = None,
                       n_envs: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """SB3's exploration action (policy output plus noise, clipped), with the actor called
        directly on the normalised ``[observation, desired_goal]`` instead of through
        ``predict`` and its per-call preprocessing (the same numbers)."""
        extractor = self.actor.features_extractor
        if (self.num_timesteps < learning_starts or self._last_obs is None
                or not isinstance(extractor, NormalizedGoalExtractor)):
            return super()._sample_action(learning_starts, action_noise, n_envs)
        obs = self._last_obs
        x = np.concatenate([np.asarray(obs[k]).reshape(n_envs, -1) for k in OBS_KEYS], axis=1)
        with torch.no_grad():
            scaled = self.actor.mu(extractor.norm(
                torch.as_tensor(x, dtype=torch.float32, device=self.device))).cpu().numpy()
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        return self.policy.unscale_action(scaled), scaled

    @staticmethod
    def _states(obs: dict[str, torch.Tensor]) -> np.ndarray:
        return np.concatenate([obs[k].cpu().numpy().reshape(obs[k].shape[0], -1)
                               for k in OBS_KEYS], axis=1)

    def _expert_all(self, data: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``pi_e`` over every demonstration state at the minibatch's states and next states:
        one neighbour search for both, skipping the real rows whose actions the buffer has
        cached (:class:`DEXReplayBuffer`)."""
        assert self.expert is not None
        s, s_next = self._states(data.observations), self._states(data.next_observations)
        b = s.shape[0]
        buf = self.replay_buffer
        real = buf.last_real if isinstance(buf, DEXReplayBuffer) else None
        if real is None or self._vec_normalize_env is not None:
            out = self.expert(np.concatenate([s, s_next]))
        else:
            buf.last_real = None
            bi, ei = real
            n_real = bi.shape[0]
            if buf.expert_cache is None:
                buf.expert_cache = np.empty(
                    (buf.buffer_size, buf.n_envs, 2, self.action_space.shape[0]))
            hit = np.zeros(b, dtype=bool)
            hit[:n_real] = buf.expert_cached[bi, ei]
            need = np.flatnonzero(~hit)
            out = np.empty((2 * b, buf.expert_cache.shape[-1]))
            if need.size:
                fresh = self.expert(np.concatenate([s[need], s_next[need]]))
                out[need], out[b + need] = fresh[: need.size], fresh[need.size:]
                miss = need[need < n_real]  # real rows computed now: cache them
                buf.expert_cache[bi[miss], ei[miss], 0] = fresh[: miss.size]
                buf.expert_cache[bi[miss], ei[miss], 1] = fresh[need.size: need.size + miss.size]
                buf.expert_cached[bi[miss], ei[miss]] = True
            got = np.flatnonzero(hit)
            if got.size:
                cached = buf.expert_cache[bi[got], ei[got]]
                out[got], out[b + got] = cached[:, 0], cached[:, 1]
        actions = torch.as_tensor(out, dtype=torch.float32, device=self.device)
        return actions[:b], actions[b:]

    def _expert_pair(self, data: Any, f: torch.Tensor, f_next: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """``pi_e`` at the minibatch's states and next states."""
        if self.expert_neighbours == "all":
            return self._expert_all(data)
        z, a, z_next, a_next = self.demo_sampler.sample(f.shape[0])
        out = knn_regression(torch.stack((f, f_next)), torch.stack((z, z_next)),
                             torch.stack((a, a_next)), self.k)
        return out[0], out[1]

    def collect_rollouts(self, env: Any, callback: Any, train_freq: TrainFreq,
                         replay_buffer: Any, action_noise: Any = None,
                         learning_starts: int = 0, log_interval: int | None = None) -> Any:
        """SB3's rollout; under the episode schedule the round is cut at the ``learn`` budget,
        so that a budget that is not a whole number of episodes is not overshot."""
        if self._rounds and train_freq.unit == TrainFrequencyUnit.STEP:
            left = max(1, math.ceil((self._total_timesteps - self.num_timesteps) / env.num_envs))
            train_freq = TrainFreq(min(int(train_freq.frequency), left), train_freq.unit)
        return super().collect_rollouts(env, callback, train_freq, replay_buffer, action_noise,
                                        learning_starts, log_interval)

    def train(self, gradient_steps: int, batch_size: int = 128) -> None:
        """DDPG updates with the expert-distance term in the target and the actor loss.

        Under the episode schedule ``gradient_steps`` is the number of transitions just
        collected; it runs ``updates_per_episode / episode_steps`` updates per transition
        (fractions carried over to the next round).

        The (fixed, non-learnt) normalised features of each minibatch are computed once and fed
        to the actor, the critic and their targets, and to the expert's neighbour search; the
        actor loss back-propagates into the actor's parameters only.
        """
        if self._rounds:
            due = self._update_carry + gradient_steps * self._updates_per_transition
            gradient_steps = int(due + 1e-9)
            self._update_carry = due - gradient_steps
        if gradient_steps <= 0:
            return
        self.policy.set_training_mode(True)
        actor, critic = self.actor, self.critic
        self._update_learning_rate([actor.optimizer, critic.optimizer])
        extract = actor.features_extractor
        mu, mu_target = actor.mu, self.actor_target.mu
        q_nets, q_targets = critic.q_networks, self.critic_target.q_networks
        actor_params = list(actor.parameters())
        aux, gamma = self.aux_weight, self.gamma
        dim = float(self.action_space.shape[0])
        critic_losses, actor_losses, distances = [], [], []
        sources = [*critic.parameters(), *actor_params]
        targets = [*self.critic_target.parameters(), *self.actor_target.parameters()]
        if len(sources) != len(targets):
            raise RuntimeError("actor/critic and their targets have different parameters")
        for _ in range(gradient_steps):
            self._n_updates += 1
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
            with torch.no_grad():
                f = extract(data.observations)
                f_next = extract(data.next_observations)
                expert, expert_next = self._expert_pair(data, f, f_next)
                next_actions = mu_target(f_next).clamp(-1, 1)
                next_in = torch.cat([f_next, next_actions], dim=1)
                next_q = torch.cat([q(next_in) for q in q_targets], dim=1).min(
                    dim=1, keepdim=True).values
                aux_next = -((next_actions - expert_next) ** 2).sum(1, keepdim=True) / dim
                target = (data.rewards + (1 - data.dones) * gamma * (next_q + aux * aux_next)
                          ).clamp(max=0.0)  # rewards and the distance term are <= 0
            q_in = torch.cat([f, data.actions], dim=1)
            critic_loss = sum(F.mse_loss(q(q_in), target) for q in q_nets)
            assert isinstance(critic_loss, torch.Tensor)
            critic.optimizer.zero_grad(set_to_none=True)
            critic_loss.backward()
            critic.optimizer.step()

            pi = mu(f)
            distance = ((pi - expert) ** 2).sum(1) / dim
            q_pi = q_nets[0](torch.cat([f, pi], dim=1)).squeeze(1)
            actor_loss = (-q_pi + aux * distance).mean()
            actor.optimizer.zero_grad(set_to_none=True)
            actor_loss.backward(inputs=actor_params)
            actor.optimizer.step()
            critic_losses.append(critic_loss.detach())
            actor_losses.append(actor_loss.detach())
            distances.append(distance.detach().mean())

            # SB3's polyak_update as two foreach calls over all the tensors (the same
            # elementwise operations, so the same numbers, without a Python loop per tensor)
            with torch.no_grad():
                torch._foreach_mul_(targets, 1.0 - self.tau)
                torch._foreach_add_(targets, sources, alpha=self.tau)
            polyak_update(self.critic_batch_norm_stats, self.critic_batch_norm_stats_target, 1.0)
            polyak_update(self.actor_batch_norm_stats, self.actor_batch_norm_stats_target, 1.0)

        if not critic_losses:
            return
        self.last_critic_loss = float(torch.stack(critic_losses).mean())
        self.last_actor_loss = float(torch.stack(actor_losses).mean())
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/actor_loss", self.last_actor_loss)
        self.logger.record("train/critic_loss", self.last_critic_loss)
        self.logger.record("train/expert_distance", float(torch.stack(distances).mean()))

    def _excluded_save_params(self) -> list[str]:
        # The expert (a KD-tree), the demonstration sampler and the demonstrations are rebuilt
        # from data, never pickled.
        return [*super()._excluded_save_params(), "expert", "demo_sampler", "demos"]
