"""``SB3VecEnv`` in every autoreset mode of Gymnasium 1.x vector envs: values at episode
boundaries on a counting env (sync and async), the same stream in every mode, the batched
safety filter in its default mode, and SB3 PPO and SAC learning on it."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, SyncVectorEnv

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.wrappers import SB3VecEnv, VectorSafetyFilter

MODES = (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED)


class CountingEnv(gym.Env):
    """Observation ``[episode, t, draw]``: the episode counter of this env, the step within the
    episode and a number drawn from the env's generator at each reset (so a reset that was
    seeded or not is visible). Episodes end after ``length`` steps, terminated or (``truncate``)
    truncated; the reward is ``10 * episode + t``."""

    observation_space = spaces.Box(-1e6, 1e6, (3,), dtype=np.float64)
    action_space = spaces.Box(-1.0, 1.0, (1,), dtype=np.float32)

    def __init__(self, length: int = 3, truncate: bool = False) -> None:
        self.length, self.truncate = length, truncate
        self.episode, self.t, self.draw = -1, 0, 0.0

    def _obs(self) -> np.ndarray:
        return np.array([self.episode, self.t, self.draw])

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        self.draw = float(self.np_random.uniform())
        return self._obs(), {"reset_of": self.episode}

    def step(self, action: Any) -> Any:
        self.t += 1
        end = self.t >= self.length
        info = {"last_t": self.t}
        return (self._obs(), float(10 * self.episode + self.t), end and not self.truncate,
                end and self.truncate, info)


def _vec(mode: AutoresetMode, kind: str = "sync", lengths: tuple[int, ...] = (3, 5)) -> Any:
    fns = [lambda n=n, i=i: CountingEnv(n, truncate=i % 2 == 1) for i, n in enumerate(lengths)]
    cls = SyncVectorEnv if kind == "sync" else AsyncVectorEnv
    return cls(fns, autoreset_mode=mode)


def _rollout(env: SB3VecEnv, steps: int) -> list[tuple[Any, ...]]:
    """``(obs, reward, done, infos, reset_infos)`` of every step (``None`` at the reset)."""
    env.seed(7)
    out: list[tuple[Any, ...]] = [(env.reset(), None, None, None, list(env.reset_infos))]
    for _ in range(steps):
        step = env.step(np.zeros((env.num_envs, 1), dtype=np.float32))
        out.append((*step, list(env.reset_infos)))
    return out


@pytest.mark.parametrize("kind", ["sync", "async"])
@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_every_mode_resets_within_the_step(mode: AutoresetMode, kind: str) -> None:
    lengths = (3, 5)
    env = SB3VecEnv(_vec(mode, kind, lengths))
    try:
        assert env.autoreset_mode == mode
        stream = _rollout(env, 16)
    finally:
        env.close()
    first = stream[0][0]
    np.testing.assert_array_equal(first[:, :2], [[0, 0], [0, 0]])
    episode, t = [0, 0], [0, 0]
    previous = first
    for obs, reward, done, infos, reset_infos in stream[1:]:
        for i, length in enumerate(lengths):
            t[i] += 1
            assert reward[i] == 10 * episode[i] + t[i]
            assert bool(done[i]) == (t[i] == length)
            if done[i]:
                # the last observation of the episode, the info of its last step ...
                np.testing.assert_array_equal(infos[i]["terminal_observation"][:2],
                                              [episode[i], length])
                assert infos[i]["terminal_observation"][2] == previous[i, 2]
                assert infos[i]["last_t"] == length
                assert infos[i]["TimeLimit.truncated"] == (i == 1)  # sub-env 1 truncates
                # ... and the new episode's first observation, drawn afresh, in the same step
                episode[i], t[i] = episode[i] + 1, 0
                np.testing.assert_array_equal(obs[i, :2], [episode[i], 0])
                assert obs[i, 2] != previous[i, 2]
                assert reset_infos[i]["reset_of"] == episode[i]
            else:
                assert "terminal_observation" not in infos[i]
                np.testing.assert_array_equal(obs[i, :2], [episode[i], t[i]])
        previous = obs
    assert episode == [16 // 3, 16 // 5]


def test_every_mode_gives_sb3_the_same_stream() -> None:
    streams = []
    for mode in MODES:
        env = SB3VecEnv(_vec(mode))
        try:
            streams.append(_rollout(env, 12))
        finally:
            env.close()
    for other in streams[1:]:
        for (o1, r1, d1, i1, _), (o2, r2, d2, i2, _) in zip(streams[0], other, strict=True):
            np.testing.assert_array_equal(o1, o2)  # the seeded draws too
            if r1 is None:
                continue
            np.testing.assert_array_equal(r1, r2)
            np.testing.assert_array_equal(d1, d2)
            for a, b in zip(i1, i2, strict=True):
                assert ("terminal_observation" in a) == ("terminal_observation" in b)
                if "terminal_observation" in a:
                    np.testing.assert_array_equal(a["terminal_observation"],
                                                  b["terminal_observation"])


def test_refusals() -> None:
    venv = AsyncVectorEnv([CountingEnv], shared_memory=False,
                          autoreset_mode=AutoresetMode.NEXT_STEP)
    try:
        with pytest.raises(ValueError, match="shared_memory=True"):
            SB3VecEnv(venv)
    finally:
        venv.close()
    venv = _vec(AutoresetMode.NEXT_STEP)
    venv.metadata = {**venv.metadata, "autoreset_mode": "sometimes"}
    with pytest.raises(ValueError, match="autoreset_mode"):
        SB3VecEnv(venv)
    venv.close()


def _filtered(n: int, mode: AutoresetMode | None = None) -> SB3VecEnv:
    kwargs = {} if mode is None else {"vector_kwargs": {"autoreset_mode": mode}}
    return SB3VecEnv(VectorSafetyFilter(gym.make_vec(
        "SSP/NeedleReach-v0", num_envs=n, vectorization_mode="sync", nogo="sphere", **kwargs)))


def _filtered_rollout(mode: AutoresetMode | None, steps: int) -> list[tuple[Any, ...]]:
    env = _filtered(2, mode)
    try:
        env.seed(3)
        out: list[tuple[Any, ...]] = [(env.reset(), None, None, None)]
        rng = np.random.default_rng(0)
        for _ in range(steps):
            out.append(env.step(rng.uniform(-1, 1, (2, 5)).astype(np.float32)))
    finally:
        env.close()
    return out


def test_the_batched_filter_in_its_default_mode_matches_same_step() -> None:
    steps = 102  # the 100-step time limit of both sub-envs, and two steps of the next episode
    default = _filtered_rollout(None, steps)  # gym.make_vec's NEXT_STEP
    same = _filtered_rollout(AutoresetMode.SAME_STEP, steps)
    for (o1, r1, d1, i1), (o2, r2, d2, i2) in zip(default, same, strict=True):
        for k in o1:
            np.testing.assert_allclose(o1[k], o2[k], atol=1e-12)
        if r1 is None:
            continue
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)
        for a, b in zip(i1, i2, strict=True):
            np.testing.assert_allclose(a["safety"]["action"], b["safety"]["action"])
            # never "autoreset": the adapter reset the sub-env before the vector env could
            assert a["safety"]["status"] == b["safety"]["status"] != "autoreset"
    _, _, done, infos = default[100]
    assert done.all()
    for i in range(2):
        np.testing.assert_allclose(infos[i]["terminal_observation"]["desired_goal"],
                                   default[99][0]["desired_goal"][i])
        assert not np.allclose(default[100][0]["desired_goal"][i],
                               default[99][0]["desired_goal"][i])  # a new goal


@pytest.fixture
def _one_torch_thread():  # noqa: ANN202
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.mark.slow
@pytest.mark.usefixtures("_one_torch_thread")
def test_ppo_learns_on_the_batched_filter_in_the_default_mode() -> None:
    """PPO's value function fits the returns (its loss falls), and every episode SB3 records
    is the env's 100 steps (no autoreset step counted as a transition)."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    class ValueLoss(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.losses: list[float] = []

        def _on_rollout_start(self) -> None:  # after the previous iteration's update
            loss = self.model.logger.name_to_value.get("train/value_loss")
            if loss is not None:
                self.losses.append(float(loss))

        def _on_step(self) -> bool:
            return True

    monitored = VecMonitor(_filtered(2))
    # (returns of -1 per step run to -60; SB3's usual reward scaling brings them to a few
    # units, which a small value net fits within a few updates)
    env = VecNormalize(monitored, norm_obs=False, norm_reward=True)
    try:
        assert monitored.venv.autoreset_mode == AutoresetMode.NEXT_STEP  # make_vec's default
        ppo = PPO("MultiInputPolicy", env, n_steps=100, batch_size=100, n_epochs=10, seed=0,
                  learning_rate=3e-3, policy_kwargs={"net_arch": [32, 32]})
        callback = ValueLoss()
        ppo.learn(1200, callback=callback)
        assert ppo.num_timesteps == 1200
        losses = callback.losses
        assert len(losses) == 5 and losses[-1] < 0.5 * losses[0], losses
        lengths = [int(e["l"]) for e in ppo.ep_info_buffer]
        assert len(lengths) == 12 and set(lengths) == {100}  # 1200 steps of 2 sub-envs
    finally:
        env.close()


@pytest.mark.slow
@pytest.mark.usefixtures("_one_torch_thread")
def test_sac_her_learns_on_the_batched_filter_in_the_default_mode() -> None:
    """SAC with hindsight relabelling: the replay buffer holds the episodes with their true
    boundaries (100 steps each, the terminal observation as the last next observation, the new
    episode after it), and the critic learns the rewards of those transitions: Q of the
    stored (state, action) pairs falls from about 0 towards the returns of -1 per step."""
    from stable_baselines3 import SAC

    from ssp_gym.wrappers import SafeHerReplayBuffer

    env = _filtered(2)

    def mean_q(model: SAC, n: int) -> float:
        """Mean critic value of the first ``n`` stored transitions of both sub-envs."""
        rb = model.replay_buffer
        obs = {k: v[:n].reshape(-1, v.shape[-1]) for k, v in rb.observations.items()}
        actions = torch.as_tensor(rb.actions[:n].reshape(-1, rb.actions.shape[-1]))
        with torch.no_grad():
            obs_t = model.policy.obs_to_tensor(obs)[0]
            return float(torch.min(*model.critic(obs_t, actions.float())).mean())

    try:
        # (a small fixed entropy weight: with SB3's automatic one, starting at 1, the entropy
        # bonus in the targets outweighs the rewards at first)
        sac = SAC("MultiInputPolicy", env, learning_starts=202, buffer_size=1000,
                  batch_size=64, seed=0, learning_rate=1e-3, policy_kwargs={"net_arch": [32]},
                  ent_coef=0.01, replay_buffer_class=SafeHerReplayBuffer,
                  replay_buffer_kwargs={"n_sampled_goal": 4,
                                        "goal_selection_strategy": "future"})
        sac.learn(202)  # the random-action phase only: no update yet
        before = mean_q(sac, 100)
        sac.learn(258, reset_num_timesteps=False)  # 230 steps per sub-env in all
        rb = sac.replay_buffer
        assert rb.pos == 230
        for start in (0, 100):  # whole episodes of 100 steps, one after the other
            np.testing.assert_array_equal(rb.ep_start[start:start + 100], start)
            np.testing.assert_array_equal(rb.ep_length[start:start + 100], 100)
        np.testing.assert_array_equal(rb.ep_start[200:230], 200)
        assert rb.dones[:230].sum() == 4 and rb.dones[[99, 199]].all()
        assert rb.timeouts[[99, 199]].all()
        goal = rb.observations["desired_goal"]
        for end in (99, 199):  # the terminal observation, then the new episode's first
            np.testing.assert_array_equal(rb.next_observations["desired_goal"][end], goal[end])
            assert not np.allclose(goal[end + 1], goal[end])
        after = mean_q(sac, 100)
        assert abs(before) < 0.5 and after < before - 0.5, (before, after)
    finally:
        env.close()
