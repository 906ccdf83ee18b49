"""DEX: the expert regression by hand, the in-minibatch expert and its demonstration sampler, the
episode schedule, several envs, and a short run with a finite critic loss."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401
from ssp_gym.policies import DEX, DemoExpert, Demonstrations
from ssp_gym.policies.dex import DemoBatchSampler, knn_regression


def test_expert_matches_hand_computation() -> None:
    states = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
    actions = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0], [0.5, 0.5]])
    # Unit normalisation so that distances are the raw Euclidean ones.
    expert = DemoExpert(states, actions, k=3, mean=np.zeros(2), std=np.ones(2))
    s = np.array([0.5, 0.5])
    # The three nearest: (0,0) and (1,0) at sqrt(0.5), (0,2) at sqrt(0.25 + 2.25).
    d = np.array([math.sqrt(0.5), math.sqrt(0.5), math.sqrt(2.5)])
    w = np.exp(-d)
    hand = (w[0] * actions[0] + w[1] * actions[1] + w[2] * actions[2]) / w.sum()
    np.testing.assert_allclose(expert(s), hand, rtol=1e-12)
    # Batched, and normalisation applied before the distances.
    scaled = DemoExpert(states * [2.0, 1.0], actions, k=3, mean=np.zeros(2), std=[2.0, 1.0])
    np.testing.assert_allclose(scaled(np.array([[1.0, 0.5]]))[0], hand, rtol=1e-12)


def test_expert_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="same N"):
        DemoExpert(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="k must be"):
        DemoExpert(np.zeros((3, 2)), np.zeros((3, 2)), k=0)
    with pytest.raises(ValueError, match="entries"):
        DemoExpert(np.zeros((3, 2)), np.zeros((3, 2)))(np.zeros(3))


def test_dex_runs_with_finite_critic_loss(reach_demos: Demonstrations) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    model = DEX(env, reach_demos.subset(3), seed=0, learning_starts=50, batch_size=32,
                net_arch=(64, 64))
    assert model.replay_buffer.size() == 300  # the prefilled demonstrations
    model.learn(300)
    assert math.isfinite(model.last_critic_loss)
    assert math.isfinite(model.last_actor_loss)
    assert model.num_timesteps == 300
    obs, _ = env.reset(seed=0)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (5,) and np.all(np.abs(action) <= 1.0)


def test_expert_equals_brute_force_on_random_data() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(200, 6)) * [1.0, 2.0, 0.5, 1.0, 3.0, 1.0]
    actions = rng.uniform(-1, 1, size=(200, 5))
    expert = DemoExpert(states, actions, k=5)
    queries = rng.normal(size=(50, 6))
    z = (states - expert.mean) / expert.std
    zq = (queries - expert.mean) / expert.std
    dist = np.linalg.norm(zq[:, None, :] - z[None, :, :], axis=2)
    nearest = np.argsort(dist, axis=1)[:, :5]
    d = np.take_along_axis(dist, nearest, axis=1)
    w = np.exp(-d) / np.exp(-d).sum(axis=1, keepdims=True)
    brute = np.einsum("bk,bkm->bm", w, actions[nearest])
    np.testing.assert_allclose(expert(queries), brute, rtol=1e-10, atol=1e-12)


@pytest.mark.slow
def test_episode_schedule_counts_updates(reach_demos: Demonstrations) -> None:
    # 40 updates per collected 100-step episode; the last round is cut at the budget.
    env = gym.make("SSP/NeedleReach-v0")
    model = DEX(env, reach_demos.subset(2), seed=0, learning_starts=50, batch_size=16,
                net_arch=(16, 16))
    model.learn(250)
    assert model.num_timesteps == 250
    assert model._n_updates == 40 + 40 + 20
    other = DEX(env, reach_demos.subset(2), seed=0, learning_starts=50, batch_size=16,
                net_arch=(16, 16), updates_per_episode=10)
    other.learn(200)
    assert other._n_updates == 20
    with pytest.raises(ValueError, match="updates_per_episode"):
        DEX(env, reach_demos.subset(2), updates_per_episode=0)
    with pytest.raises(ValueError, match="expert_neighbours"):
        DEX(env, reach_demos.subset(2), expert_neighbours="some")


def test_knn_regression_matches_the_expert() -> None:
    rng = np.random.default_rng(1)
    states = rng.normal(size=(40, 4))
    actions = rng.uniform(-1, 1, size=(40, 3))
    queries = rng.normal(size=(7, 4))
    expert = DemoExpert(states, actions, k=5, mean=np.zeros(4), std=np.ones(4))
    t = [torch.as_tensor(x, dtype=torch.float64) for x in (queries, states, actions)]
    got = knn_regression(*t, k=5).numpy()
    np.testing.assert_allclose(got, expert(queries), rtol=1e-9, atol=1e-12)
    batched = knn_regression(*(torch.stack((x, x.flip(0))) for x in t), k=5).numpy()
    np.testing.assert_allclose(batched[0], got, rtol=1e-12)


def test_demo_sampler_relabels_within_the_demonstration() -> None:
    from ssp_gym.policies.demos import DemoEpisode

    T = 6
    episodes = []
    for ep in range(2):  # observation = (ep, t), achieved goal = 10 + t, desired goal = -1
        t = np.arange(T + 1, dtype=np.float64)
        episodes.append(DemoEpisode(
            obs={"observation": np.stack([np.full(T + 1, ep), t], axis=1),
                 "achieved_goal": np.repeat((10.0 + t)[:, None], 3, axis=1),
                 "desired_goal": np.full((T + 1, 3), -1.0)},
            actions=np.stack([np.full(T, 0.1 * ep), 0.1 * np.arange(T)], axis=1)))
    demos = Demonstrations(episodes)
    sampler = DemoBatchSampler(demos, np.zeros(5), np.ones(5), n_sampled_goal=4, clip=1e9)
    np.random.seed(0)
    s, a, s_next, a_next = (x.double().numpy() for x in sampler.sample(2000))
    ep, t, goal = s[:, 0].astype(int), s[:, 1].astype(int), s[:, 2]
    np.testing.assert_array_equal(s_next[:, 0], ep)  # the next state: same demonstration,
    np.testing.assert_array_equal(s_next[:, 1], t + 1)  # the next step, same goal
    np.testing.assert_array_equal(s_next[:, 2:], s[:, 2:])
    np.testing.assert_allclose(a[:, 0], 0.1 * ep)
    np.testing.assert_allclose(a[:, 1], 0.1 * t)
    np.testing.assert_allclose(a_next[:, 1], 0.1 * np.minimum(t + 1, T - 1))
    relabelled = goal != -1.0
    # HER "future": an achieved goal of a later step of the same demonstration
    assert np.all(goal[relabelled] - 10.0 >= t[relabelled] + 1)
    assert np.all(goal[relabelled] - 10.0 <= T)
    assert 0.75 < relabelled.mean() < 0.85  # 1 - 1 / (1 + 4)
    assert t.min() == 0 and t.max() == T - 1


@pytest.mark.slow
def test_dex_with_two_envs(reach_demos: Demonstrations) -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = DummyVecEnv([lambda: gym.make("SSP/NeedleReach-v0")] * 2)
    model = DEX(env, reach_demos.subset(3), seed=0, learning_starts=50, batch_size=16,
                net_arch=(16, 16))
    # three demonstrations over two env columns: the last column is filled up again
    assert model.replay_buffer.n_envs == 2 and model.replay_buffer.pos == 200
    model.learn(400)
    assert model.num_timesteps == 400
    assert model._n_updates == 2 * 80  # 40 per collected episode, two episodes a round
    assert math.isfinite(model.last_critic_loss)


def test_train_policy_with_two_envs(demo_root: Path, tmp_path: Path) -> None:
    from ssp_gym.policies import train_policy

    res = train_policy("dex", "SSP/NeedleReach-v0", steps=200, demos=2, out=tmp_path / "o",
                       eval_every=0, checkpoint_every=100, final_episodes=0,
                       demo_root=demo_root, progress=False, n_envs=2, vec_env="dummy",
                       algo_kwargs={"net_arch": (16, 16), "batch_size": 16,
                                    "learning_starts": 50})
    assert (tmp_path / "o" / "policy.pt").is_file()
    assert (tmp_path / "o" / "checkpoints" / "step_100.pt").is_file()  # crossed, not hit
    assert res.seconds_per_10k_steps > 0
    for bad in (0, -1, 1.5, True):  # (a wrong type is a TypeError since the strict checks)
        with pytest.raises((TypeError, ValueError), match="n_envs"):
            train_policy("dex", "SSP/NeedleReach-v0", steps=10, out=tmp_path / "x",
                         n_envs=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="off-policy"):
        train_policy("bc", "SSP/NeedleReach-v0", steps=10, out=tmp_path / "x", n_envs=2)
    with pytest.raises(ValueError, match="vec_env"):
        train_policy("dex", "SSP/NeedleReach-v0", steps=10, out=tmp_path / "x", n_envs=2,
                     vec_env="threads")  # type: ignore[arg-type]


def test_exploration_action_equals_sb3s(reach_demos: Demonstrations) -> None:
    from stable_baselines3 import TD3

    model = DEX(gym.make("SSP/NeedleReach-v0"), reach_demos.subset(2), seed=0,
                learning_starts=0, net_arch=(16, 16))
    model._last_obs = model.env.reset()
    model.num_timesteps = 10
    lean = model._sample_action(0, None, 1)
    sb3 = TD3._sample_action(model, 0, None, 1)
    np.testing.assert_allclose(lean[0], sb3[0], atol=1e-6)
    np.testing.assert_allclose(lean[1], sb3[1], atol=1e-6)
    assert lean[0].shape == (1, 5)


def test_dex_with_the_expert_over_every_demonstration(reach_demos: Demonstrations) -> None:
    env = gym.make("SSP/NeedleReach-v0")
    model = DEX(env, reach_demos.subset(2), seed=0, learning_starts=50, batch_size=16,
                net_arch=(16, 16), expert_neighbours="all")
    assert isinstance(model.expert, DemoExpert)
    model.learn(200)
    assert model._n_updates == 80 and math.isfinite(model.last_actor_loss)


def _short_dex(demos: Demonstrations, buffer_size: int = 100_000) -> DEX:
    return DEX(gym.make("SSP/NeedleReach-v0"), demos.subset(2), seed=3, learning_starts=50,
               batch_size=32, net_arch=(16, 16), buffer_size=buffer_size)


def test_expert_cache_leaves_training_unchanged(reach_demos: Demonstrations,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """The cached expert actions of the real rows are the expert's own numbers, and the lean
    sampler draws what SB3's does: a run with both ends with the same weights, bit for bit, as
    one with SB3's sampler that searches every row."""
    from stable_baselines3.her import HerReplayBuffer

    from ssp_gym.policies.dex import DEXReplayBuffer

    cached = _short_dex(reach_demos)
    assert isinstance(cached.replay_buffer, DEXReplayBuffer)
    cached.learn(400)
    assert cached.replay_buffer.expert_cached.sum() > 0  # rows were cached and reused
    with monkeypatch.context() as m:  # SB3's sampler, no real rows reported: no cache
        m.setattr(DEXReplayBuffer, "sample", HerReplayBuffer.sample)
        m.setattr(DEXReplayBuffer, "_get_real_samples", HerReplayBuffer._get_real_samples)
        plain = _short_dex(reach_demos)
        plain.learn(400)
        assert not plain.replay_buffer.expert_cached.any()
    for a, b in zip(cached.policy.state_dict().values(), plain.policy.state_dict().values()):
        assert torch.equal(a, b)


def test_expert_cache_entries_match_the_expert_and_die_with_their_row(
        reach_demos: Demonstrations) -> None:
    model = _short_dex(reach_demos, buffer_size=300)
    model.learn(200)
    buf = model.replay_buffer
    rows, envs = np.nonzero(buf.expert_cached)
    assert rows.size > 0 and buf.expert_cache is not None
    state = np.concatenate([buf.observations[k][rows, envs] for k in ("observation",
                                                                      "desired_goal")], axis=1)
    nxt = np.concatenate([buf.next_observations[k][rows, envs] for k in ("observation",
                                                                         "desired_goal")], axis=1)
    assert model.expert is not None
    np.testing.assert_array_equal(buf.expert_cache[rows, envs, 0], model.expert(state))
    np.testing.assert_array_equal(buf.expert_cache[rows, envs, 1], model.expert(nxt))
    # the ring buffer overwrites its oldest rows: their entries are forgotten
    pos = buf.pos
    buf.expert_cached[pos] = True
    obs = {k: v[pos].copy() for k, v in buf.observations.items()}
    buf.add(obs, obs, buf.actions[pos].copy(), np.zeros(1), np.zeros(1), [{}])
    assert not buf.expert_cached[pos].any()
    buf.reset_expert_cache()
    assert not buf.expert_cached.any() and buf.last_real is None


def test_replay_sample_equals_sb3s(reach_demos: Demonstrations) -> None:
    """DEXReplayBuffer.sample draws the same rows, goals and rewards as SB3's own sampler from
    the same random state, and marks the real rows."""
    from stable_baselines3.her import HerReplayBuffer

    model = _short_dex(reach_demos)
    model.learn(150)
    buf = model.replay_buffer
    for _ in range(3):
        state = np.random.get_state()
        ours = buf.sample(64)
        real = buf.last_real
        np.random.set_state(state)
        theirs = HerReplayBuffer.sample(buf, 64)
        assert real is not None and real[0].shape == (64 - int(buf.her_ratio * 64),)
        for group in ("observations", "next_observations"):
            a, b = getattr(ours, group), getattr(theirs, group)
            assert list(a) == list(b)
            for k in a:
                assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), (group, k)
        for name in ("actions", "dones", "rewards"):
            a, b = getattr(ours, name), getattr(theirs, name)
            assert a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b), name
