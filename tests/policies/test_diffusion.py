"""Diffusion policy: schedule, data windows, normalisation, learning, receding-horizon queues,
seeded fresh noise, files (new and old design) and bad input."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
import torch

from ssp_gym.policies import (
    DemoEpisode,
    Demonstrations,
    DiffusionConfig,
    load_policy,
    train_diffusion,
)
from ssp_gym.policies.base import write_policy_file
from ssp_gym.policies.demos import motion_end
from ssp_gym.policies.diffusion import DiffusionPolicy, cosine_schedule
from ssp_gym.policies.networks import RangeNormalizer
from ssp_gym.policies.unet1d import ConditionalUnet1D, MLPDenoiser

OBS_DIM, GOAL_DIM, ACT_DIM = 2, 2, 5
STEP = 0.1  # toy dynamics: x <- x + STEP * a[:2]


def _toy_expert(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Move towards the goal at full speed per axis; entries 2..4 are always 0."""
    a = np.zeros(ACT_DIM)
    a[:2] = np.clip((g - x) / STEP, -1.0, 1.0)
    return a


def _toy_demos(episodes: int = 16, steps: int = 12, seed: int = 0) -> Demonstrations:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(episodes):
        x, g = rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.5, 0.5, 2)
        xs, acts = [x.copy()], []
        for _ in range(steps):
            a = _toy_expert(x, g)
            x = x + STEP * a[:2]
            xs.append(x.copy())
            acts.append(a)
        xs_arr = np.array(xs)
        obs = {"observation": xs_arr, "achieved_goal": xs_arr,
               "desired_goal": np.repeat(g[None], steps + 1, axis=0)}
        out.append(DemoEpisode(obs, np.array(acts)))
    return Demonstrations(out)


def _policy(**kwargs: object) -> DiffusionPolicy:
    """An untrained policy on the toy ranges."""
    args: dict[str, object] = dict(down_dims=(8, 16), n_groups=4, step_embed_dim=8,
                                   inference_steps=3)
    args.update(kwargs)
    return DiffusionPolicy(OBS_DIM, GOAL_DIM, -np.ones(4), np.ones(4), -np.ones(5), np.ones(5),
                           **args)


def _obs(x: np.ndarray, g: np.ndarray) -> dict[str, np.ndarray]:
    return {"observation": x, "achieved_goal": x, "desired_goal": g}


def test_cosine_schedule() -> None:
    betas = cosine_schedule(100)
    assert betas.shape == (100,)
    assert torch.all(betas > 0) and torch.all(betas <= 0.999)
    alpha_bar = torch.cumprod(1 - betas, 0)
    assert alpha_bar[0] > 0.99 and alpha_bar[-1] < 1e-3


def test_sequences_pad_at_both_ends() -> None:
    steps = 5
    obs = {k: np.arange(steps + 1, dtype=float)[:, None] * np.ones((1, 2))
           for k in ("observation", "achieved_goal", "desired_goal")}
    actions = np.arange(steps, dtype=float)[:, None] * np.ones((1, 3))
    o, a = Demonstrations([DemoEpisode(obs, actions)]).sequences(n_obs=2, horizon=4)
    assert o.shape == (steps, 2, 4) and a.shape == (steps, 4, 3)
    np.testing.assert_array_equal(o[:, :, 0], [[0, 0], [0, 1], [1, 2], [2, 3], [3, 4]])
    # actions t-1 .. t+2, clamped to the episode
    np.testing.assert_array_equal(a[:, :, 0], [[0, 0, 1, 2], [0, 1, 2, 3], [1, 2, 3, 4],
                                               [2, 3, 4, 4], [3, 4, 4, 4]])


def test_sequences_trim_the_idle_tail() -> None:
    steps = 10
    obs = {k: np.zeros((steps + 1, 2)) for k in ("observation", "achieved_goal", "desired_goal")}
    actions = np.zeros((steps, 3))
    actions[:4, 0] = 1.0  # moves for 4 steps, then holds still
    demos = Demonstrations([DemoEpisode(obs, actions)])
    assert motion_end(actions) == 4 and motion_end(np.zeros((5, 3))) == 0
    assert demos.sequences(2, 4, idle_tail=3)[1].shape == (7, 4, 3)
    assert demos.sequences(2, 4, idle_tail=30)[1].shape == (10, 4, 3)
    assert demos.sequences(2, 4)[1].shape == (10, 4, 3)
    with pytest.raises(ValueError, match="idle_tail"):
        demos.sequences(2, 4, idle_tail=-1)


def test_range_normalizer_leaves_constant_entries_unscaled() -> None:
    norm = RangeNormalizer([0.0, -2.0, 0.3], [1.0, 2.0, 0.3 + 1e-5])
    x = torch.tensor([[0.0, -2.0, 0.3], [1.0, 2.0, 0.31]])
    y = norm(x)
    np.testing.assert_allclose(y[:, :2].numpy(), [[-1, -1], [1, 1]], atol=1e-6)
    # the near-constant yaw-like entry: centred, scale 1 (a 0.01 departure stays 0.01)
    np.testing.assert_allclose(y[:, 2].numpy(), [-5e-6, 0.01 - 5e-6], atol=1e-6)
    np.testing.assert_allclose(norm.inverse(y).numpy(), x.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="high >= low"):
        RangeNormalizer([1.0], [0.0])
    with pytest.raises(ValueError, match="1-D"):
        RangeNormalizer([0.0, 1.0], [1.0])


@pytest.mark.parametrize("denoiser", ["unet", "mlp"])
def test_denoisers_keep_the_sequence_shape(denoiser: str) -> None:
    net = (ConditionalUnet1D(5, 7, (8, 16), n_groups=4) if denoiser == "unet"
           else MLPDenoiser(5, 16, 7, (32,)))
    out = net(torch.randn(3, 16, 5), torch.tensor([0, 5, 99]), torch.randn(3, 7))
    assert out.shape == (3, 16, 5)


@pytest.mark.slow
def test_learns_and_solves_a_toy_task() -> None:
    demos = _toy_demos()
    cfg = DiffusionConfig(epochs=400, batch_size=32, lr=3e-3, warmup_steps=20, denoiser="mlp",
                          hidden=(128, 128), step_embed_dim=16, horizon=8, n_action=4,
                          inference_steps=8)
    pol, losses = train_diffusion(demos, cfg)
    assert np.mean(losses[-10:]) < np.mean(losses[:3]) / 5, (losses[:3], losses[-10:])
    # closed loop from new starts: the point reaches its goal
    rng = np.random.default_rng(123)
    errors = []
    for _ in range(6):
        x, g = rng.uniform(-0.4, 0.4, 2), rng.uniform(-0.4, 0.4, 2)
        for t in range(14):
            a, _ = pol.predict(_obs(x, g), episode_start=np.array([t == 0]))
            assert np.all(a[2:] == 0.0)  # constant in the data: emitted exactly
            x = x + STEP * a[:2]
        errors.append(np.abs(x - g).max())
    # start-to-goal distances are up to 0.8; an untrained sampler ends ~0.4 away
    assert np.mean(errors) < 0.05 and max(errors) < 0.1, errors


@pytest.mark.slow
def test_unet_loss_drops() -> None:
    cfg = DiffusionConfig(epochs=40, batch_size=32, lr=3e-3, warmup_steps=20,
                          down_dims=(16, 32), n_groups=4, step_embed_dim=16, horizon=8,
                          n_action=4)
    _, losses = train_diffusion(_toy_demos(), cfg)
    assert np.mean(losses[-5:]) < np.mean(losses[:2]) / 1.6, (losses[:2], losses[-5:])


class _FakeSampler:
    """Stands in for ``DiffusionPolicy.sample``: chunk ``c`` holds ``0.1 c + 0.01 t``."""

    def __init__(self, pol: DiffusionPolicy) -> None:
        self.pol, self.calls, self.histories = pol, 0, []

    def __call__(self, obs_seq: torch.Tensor, generator: object = None) -> torch.Tensor:
        self.histories.append(obs_seq.numpy().copy())
        n = obs_seq.shape[0]
        out = torch.zeros(n, self.pol.horizon, self.pol.action_dim)
        for i in range(n):
            out[i] = 0.1 * (self.calls + 1) + 0.01 * torch.arange(self.pol.horizon)[:, None]
            self.calls += 1
        return out


def test_receding_horizon_queue_and_episode_start() -> None:
    pol = _policy()  # n_obs 2, horizon 16, n_action 8
    fake = _FakeSampler(pol)
    pol.sample = fake  # type: ignore[method-assign]
    g = np.zeros(2)
    acts = []
    for t in range(10):
        a, _ = pol.predict(_obs(np.full(2, t / 10), g), episode_start=np.array([t == 0]))
        acts.append(a[0])
    # chunk 1 (values 0.1 + 0.01 t) executes its entries 1..8, then chunk 2 starts
    np.testing.assert_allclose(acts[:8], 0.1 + 0.01 * np.arange(1, 9), atol=1e-6)
    np.testing.assert_allclose(acts[8:], 0.2 + 0.01 * np.arange(1, 3), atol=1e-6)
    assert fake.calls == 2
    # the first history is the first state twice; the second holds states 7 and 8
    np.testing.assert_allclose(fake.histories[0][0, :, 0], [0.0, 0.0])
    np.testing.assert_allclose(fake.histories[1][0, :, 0], [0.7, 0.8])
    # an episode start empties the queue and refills the history
    a, _ = pol.predict(_obs(np.full(2, 0.5), g), episode_start=np.array([True]))
    assert fake.calls == 3
    np.testing.assert_allclose(a[0], 0.3 + 0.01, atol=1e-6)
    np.testing.assert_allclose(fake.histories[2][0, :, 0], [0.5, 0.5])


def test_one_queue_per_sub_env() -> None:
    pol = _policy(n_action=4)
    fake = _FakeSampler(pol)
    pol.sample = fake  # type: ignore[method-assign]
    batch = _obs(np.zeros((3, 2)), np.zeros((3, 2)))
    pol.predict(batch, episode_start=np.ones(3, bool))
    assert fake.calls == 3 and fake.histories[-1].shape[0] == 3
    pol.predict(batch, episode_start=np.array([False, True, False]))
    assert fake.calls == 4 and fake.histories[-1].shape[0] == 1  # only sub-env 1 resampled
    a, _ = pol.predict(batch, episode_start=np.zeros(3, bool))
    # sub-envs 0 and 2 are at their third action, sub-env 1 at its second
    np.testing.assert_allclose(a[:, 0], [0.1 + 0.03, 0.4 + 0.02, 0.3 + 0.03], atol=1e-6)
    pol.reset([2])
    pol.predict(batch)
    assert fake.calls == 5
    with pytest.raises(ValueError, match="episode_start"):
        pol.predict(batch, episode_start=np.array([True, False]))


class _JawSampler:
    """Stands in for ``DiffusionPolicy.sample``: chunk ``c`` (counted over sub-envs) holds
    ``0.1 c`` in entry 0, and in entry 4 the jaw plan ``plans[c]`` (one sign per step)."""

    def __init__(self, pol: DiffusionPolicy, plans: list[list[float]]) -> None:
        self.pol, self.plans, self.calls, self.sizes = pol, plans, 0, []

    def __call__(self, obs_seq: torch.Tensor, generator: object = None) -> torch.Tensor:
        self.sizes.append(obs_seq.shape[0])
        out = torch.zeros(obs_seq.shape[0], self.pol.horizon, self.pol.action_dim)
        for i in range(obs_seq.shape[0]):
            plan = self.plans[min(self.calls, len(self.plans) - 1)]
            out[i, :, 0] = 0.1 * (self.calls + 1)
            out[i, 1:1 + len(plan), 4] = torch.tensor(plan)
            self.calls += 1
        return out


def test_a_planned_jaw_change_is_confirmed_by_a_fresh_sample() -> None:
    obs = _obs(np.zeros(2), np.zeros(2))
    open3_close = [1, 1, 1, -1, -1, -1, -1, -1]
    # without gripper_entry the chunk closes the jaws at its 4th step, as planned
    pol = _policy()
    fake = _JawSampler(pol, [open3_close, [1] * 8])
    pol.sample = fake  # type: ignore[method-assign]
    jaw = [pol.predict(obs, episode_start=np.array([t == 0]))[0][4] for t in range(8)]
    assert jaw == [1, 1, 1, -1, -1, -1, -1, -1] and fake.calls == 1
    # with it, the planned close triggers a sample at the state reached; that chunk keeps the
    # jaws open and is executed from its first step
    pol = _policy(gripper_entry=4)
    fake = _JawSampler(pol, [open3_close, [1] * 8])
    pol.sample = fake  # type: ignore[method-assign]
    acts = [pol.predict(obs, episode_start=np.array([t == 0]))[0] for t in range(8)]
    assert [a[4] for a in acts] == [1] * 8 and fake.calls == 2
    np.testing.assert_allclose([a[0] for a in acts], [0.1] * 3 + [0.2] * 5, atol=1e-6)
    # a fresh chunk that agrees closes at once, and its own later steps follow
    pol = _policy(gripper_entry=4)
    fake = _JawSampler(pol, [open3_close, [-1, -1, 1, 1, 1, 1, 1, 1], [1] * 8])
    pol.sample = fake  # type: ignore[method-assign]
    acts = [pol.predict(obs, episode_start=np.array([t == 0]))[0] for t in range(6)]
    assert [a[4] for a in acts[:4]] == [1, 1, 1, -1]
    np.testing.assert_allclose(acts[3][0], 0.2, atol=1e-6)
    # its re-opening at step 3 was planned by that chunk: confirmed by a third sample
    assert [a[4] for a in acts[4:]] == [-1, 1] and fake.calls == 3
    np.testing.assert_allclose(acts[5][0], 0.3, atol=1e-6)


def test_jaw_confirmation_samples_only_the_sub_envs_that_change() -> None:
    pol = _policy(gripper_entry=4)
    fake = _JawSampler(pol, [[1] * 8, [1, -1, -1, -1, -1, -1, -1, -1], [1] * 8, [1] * 8])
    pol.sample = fake  # type: ignore[method-assign]
    batch = _obs(np.zeros((3, 2)), np.zeros((3, 2)))
    pol.predict(batch, episode_start=np.ones(3, bool))
    assert fake.sizes == [3]
    a, _ = pol.predict(batch, episode_start=np.zeros(3, bool))  # sub-env 1 plans a close
    assert fake.sizes == [3, 1] and a[1, 4] == 1
    a, _ = pol.predict(batch, episode_start=np.zeros(3, bool))
    assert fake.sizes == [3, 1] and list(a[:, 4]) == [1, 1, 1]


def test_gripper_entry_file_roundtrip_and_errors(tmp_path: Path) -> None:
    pol = _policy(gripper_entry=4)
    loaded = load_policy(pol.save(tmp_path / "g.pt"), "dp")
    assert isinstance(loaded, DiffusionPolicy) and loaded.gripper_entry == 4
    assert load_policy(_policy().save(tmp_path / "n.pt"), "dp").gripper_entry is None
    assert DiffusionConfig().gripper_entry == 4
    loaded.set_gripper_entry(None)
    assert loaded.gripper_entry is None
    for bad in (5, -1, True, 1.5):
        with pytest.raises(ValueError, match="gripper_entry"):
            _policy(gripper_entry=bad)
    with pytest.raises(ValueError, match="gripper_entry"):
        loaded.set_gripper_entry(7)


def test_fresh_noise_and_determinism_given_the_seed() -> None:
    obs = _obs(np.array([0.1, -0.2]), np.array([0.3, 0.0]))

    def run(pol: DiffusionPolicy) -> np.ndarray:
        return np.array([pol.predict(obs, episode_start=np.array([True]), deterministic=True)[0]
                         for _ in range(4)])

    a = run(_policy(n_action=1, seed=3))
    # the same observation and flags, yet fresh noise at every call (never frozen)
    assert all(not np.array_equal(a[i], a[i + 1]) for i in range(3))
    np.testing.assert_array_equal(a, run(_policy(n_action=1, seed=3)))  # reproducible
    assert not np.array_equal(a, run(_policy(n_action=1, seed=4)))
    pol = _policy(n_action=1, seed=3)
    first = run(pol)
    pol.reseed()
    np.testing.assert_array_equal(first, run(pol))


@pytest.mark.parametrize("denoiser", ["unet", "mlp"])
def test_save_load_roundtrip(denoiser: str, tmp_path: Path) -> None:
    pol, _ = train_diffusion(_toy_demos(episodes=2), DiffusionConfig(
        epochs=1, denoiser=denoiser, down_dims=(8, 16), n_groups=4, hidden=(16,),
        cond_hidden=(12,),
        step_embed_dim=8, n_obs=3, horizon=8, n_action=3, inference_steps=4, seed=5))
    path = pol.save(tmp_path / "dp.pt")
    loaded = load_policy(path, "dp")
    assert isinstance(loaded, DiffusionPolicy)
    assert (loaded.denoiser, loaded.n_obs, loaded.horizon, loaded.n_action) == (denoiser, 3, 8, 3)
    assert loaded.cond_hidden == (12,)
    obs = _obs(np.zeros((2, 2)), np.ones((2, 2)) * 0.1)
    for t in range(5):
        start = np.full(2, t == 0)
        np.testing.assert_array_equal(pol.predict(obs, episode_start=start)[0],
                                      loaded.predict(obs, episode_start=start)[0])


def test_goal_relative_state_roundtrip_and_errors(tmp_path: Path) -> None:
    from ssp_gym.policies.base import goal_relative_state

    x, g = np.array([[0.1, 0.2]]), np.array([[0.4, -0.1]])
    np.testing.assert_allclose(goal_relative_state(_obs(x, g)), [[0.1, 0.2, 0.4, -0.1, 0.3, -0.3]])
    demos = _toy_demos(episodes=2)
    cfg = DiffusionConfig(epochs=1, down_dims=(8, 16), n_groups=4, step_embed_dim=8, horizon=8,
                          n_action=3, inference_steps=3, goal_relative=True)
    pol, _ = train_diffusion(demos, cfg)
    assert pol.goal_relative and pol.state_dim == OBS_DIM + 2 * GOAL_DIM
    assert pol.obs_norm.low.shape == (6,)
    loaded = load_policy(pol.save(tmp_path / "gr.pt"), "dp")
    assert isinstance(loaded, DiffusionPolicy) and loaded.goal_relative
    np.testing.assert_array_equal(pol.predict(_obs(x[0], g[0]), episode_start=np.array([True]))[0],
                                  loaded.predict(_obs(x[0], g[0]),
                                                 episode_start=np.array([True]))[0])
    with pytest.raises(ValueError, match="achieved_goal"):
        pol.predict({"observation": x[0], "desired_goal": g[0]})
    with pytest.raises(ValueError, match="6 entries"):
        DiffusionPolicy(OBS_DIM, GOAL_DIM, -np.ones(4), np.ones(4), -np.ones(5), np.ones(5),
                        goal_relative=True)


def test_silu_activation_roundtrip(tmp_path: Path) -> None:
    pol = _policy(activation="silu")
    assert any(isinstance(m, torch.nn.SiLU) for m in pol.net.modules())
    assert not any(isinstance(m, torch.nn.Mish) for m in pol.net.modules())
    loaded = load_policy(pol.save(tmp_path / "silu.pt"), "dp")
    assert isinstance(loaded, DiffusionPolicy) and loaded.activation == "silu"
    with pytest.raises(ValueError, match="activation"):
        _policy(activation="relu6")


def test_old_design_file_is_refused(tmp_path: Path) -> None:
    old_meta = {"obs_dim": 2, "goal_dim": 2, "action_dim": 5, "hidden": [32, 32],
                "num_train_steps": 100, "inference_steps": 10, "eta": 0.0, "embed_dim": 32,
                "seed": 0}
    path = write_policy_file(tmp_path / "old.pt", "dp", old_meta,
                             {"norm.mean": torch.zeros(4), "norm.std": torch.ones(4)})
    with pytest.raises(ValueError, match="earlier ssp-gym design.*retrain"):
        load_policy(path)
    with pytest.raises(ValueError, match="retrain"):
        DiffusionPolicy.load(path)


def test_bad_input() -> None:
    with pytest.raises(ValueError, match="horizon >= n_obs - 1 \\+ n_action"):
        _policy(n_obs=2, horizon=8, n_action=8)
    with pytest.raises(ValueError, match="n_obs"):
        _policy(n_obs=0)
    with pytest.raises(ValueError, match="denoiser"):
        _policy(denoiser="transformer")
    with pytest.raises(ValueError, match="divisible"):
        _policy(horizon=10, n_action=4, down_dims=(8, 16, 32))
    with pytest.raises(ValueError, match="inference_steps"):
        _policy(num_train_steps=10, inference_steps=11)
    with pytest.raises(ValueError, match="eta"):
        _policy(eta=1.5)
    with pytest.raises(ValueError, match="obs_low"):
        DiffusionPolicy(3, 2, np.zeros(4), np.ones(4), np.zeros(5), np.ones(5))
    with pytest.raises(ValueError, match="n_groups"):
        ConditionalUnet1D(5, 4, (8, 12), n_groups=8)
    with pytest.raises(ValueError, match="cond_hidden"):
        ConditionalUnet1D(5, 4, (8,), n_groups=4, cond_hidden=(0,))
    with pytest.raises(ValueError, match="kernel_size"):
        ConditionalUnet1D(5, 4, (8,), kernel_size=4, n_groups=4)
    pol = _policy()
    with pytest.raises(ValueError, match="another task"):
        pol.predict(_obs(np.zeros(3), np.zeros(2)))
    with pytest.raises(ValueError, match="inference_steps"):
        pol.set_inference_steps(0)
    with pytest.raises(ValueError, match="epochs"):
        train_diffusion(_toy_demos(episodes=1), DiffusionConfig(epochs=0))
    with pytest.raises(ValueError, match="n_obs and horizon"):
        _toy_demos(episodes=1).sequences(0, 4)


def test_cli_options(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from ssp_gym.cli import main

    assert main(["train", "--algo", "bc", "--env", "SSP/NeedleReach-v0", "--horizon", "8"]) == 2
    assert "only apply to --algo dp" in capsys.readouterr().err
    out = tmp_path / "dp"
    rc = main(["train", "--algo", "dp", "--env", "SSP/NeedleReach-v0", "--steps", "2",
               "--demos", "1", "--out", str(out), "--eval-every", "0", "--final-episodes", "0",
               "--checkpoint-every", "0", "--demo-root", str(tmp_path / "minari"), "--no-progress",
               "--denoiser", "mlp", "--n-obs", "1", "--horizon", "6", "--n-action", "3",
               "--inference-steps", "4", "--dp-batch-size", "128", "--cond-hidden", "8,8",
               "--idle-tail", "5", "--gripper-entry", "none"])
    assert rc == 0
    pol = load_policy(out / "policy.pt", "dp")
    assert isinstance(pol, DiffusionPolicy)
    assert (pol.denoiser, pol.n_obs, pol.horizon, pol.n_action, pol.inference_steps) == (
        "mlp", 1, 6, 3, 4)
    assert pol.cond_hidden == (8, 8) and pol.gripper_entry is None
    import json

    from ssp_gym.cli.args import action_index_or_none
    from ssp_gym.policies.train_options import train_command

    summary = json.loads((out / "summary.json").read_text())
    assert summary["algo_kwargs"]["gripper_entry"] is None
    assert "--gripper-entry none" in train_command(summary)  # rebuilds the same policy
    assert action_index_or_none("3") == 3 and action_index_or_none("None") == "none"
    for bad in ("-1", "jaw"):
        with pytest.raises(argparse.ArgumentTypeError):
            action_index_or_none(bad)


def test_cli_cond_hidden_none_and_training_defaults() -> None:
    import argparse

    from ssp_gym.cli.args import layer_widths

    assert layer_widths("0") == () and layer_widths("none") == ()
    assert layer_widths("64,32") == (64, 32)
    for bad in ("a,b", "8,-1", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            layer_widths(bad)
    cfg = DiffusionConfig()
    assert cfg.goal_relative and cfg.cond_hidden == (256, 256)


def test_action_horizon_under_a_safety_layer() -> None:
    from ssp_gym.policies import for_safety_layer
    from ssp_gym.policies.diffusion import FILTERED_ACTION_HORIZON

    pol = _policy(horizon=8, n_action=6)
    obs = _obs(np.zeros(2), np.ones(2) * 0.1)
    pol.predict(obs, episode_start=np.array([True]))
    assert for_safety_layer(pol) is pol and pol.n_action == FILTERED_ACTION_HORIZON
    # a fresh chunk is sampled every FILTERED_ACTION_HORIZON calls
    calls = []
    real = pol.sample
    pol.sample = lambda h, generator=None: calls.append(1) or real(h, generator)  # type: ignore
    for t in range(6):
        pol.predict(obs, episode_start=np.array([t == 0]))
    assert len(calls) == 6 // FILTERED_ACTION_HORIZON
    with pytest.raises(ValueError, match="action horizon"):
        pol.set_action_horizon(8)  # horizon 8, n_obs 2: at most 7
    assert for_safety_layer("not a dp") == "not a dp"
