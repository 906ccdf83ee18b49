"""Training on a synthetic control-affine system with known f and g.

Recovery bound tested (in-distribution = every state visited by the training episodes; f and g
evaluated there, compared over all entries): relative RMS error
``||f_hat - f||_rms / ||f||_rms < 0.12`` and ``||g_hat - g||_rms / ||g||_rms < 0.06`` after 80
epochs on 60 episodes of 100 steps (measured: about 0.06 and 0.02).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ssp_gym.data import Episode
from ssp_gym.dynamics import (
    ControlAffineODE,
    TrainConfig,
    coverage,
    quantify_uncertainty,
    split_episodes,
    train_dynamics,
)
from ssp_gym.dynamics.synthetic import SyntheticSystem, generate_synthetic_episodes


def _synthetic_model(**kw) -> ControlAffineODE:
    return ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1, 2), angle_dims=(2,),
                            **kw)


@pytest.fixture(scope="module")
def trained():
    import torch

    torch.set_num_threads(1)  # the same model whatever other tests set (reduction order)
    episodes = generate_synthetic_episodes(60, 100, seed=0)
    cfg = TrainConfig(epochs=80, seed=0)
    result = train_dynamics(episodes, _synthetic_model(), cfg, progress=False)
    return episodes, result


@pytest.mark.slow
def test_loss_falls(trained):
    _, result = trained
    h = result.history
    assert len(h.train_loss) == len(h.val_loss) == 80
    assert h.train_loss[-1] < 0.1 * h.train_loss[0]
    assert min(h.val_loss) < 0.1 * h.val_loss[0]
    assert all(math.isfinite(x) for x in h.train_loss)
    # one epoch = one pass of disjoint 10-step segments: 54 train episodes x 9-10 segments / 20
    assert 80 * 25 <= h.optimizer_steps <= 80 * 27


@pytest.mark.slow
def test_recovers_f_and_g_in_distribution(trained):
    episodes, result = trained
    train_ids = set(result.train_episode_ids)
    S = np.concatenate([ep.observations for ep in episodes if ep.episode_id in train_ids])
    f, g = SyntheticSystem().fg(S)
    f_hat, g_hat = result.model.numpy().fg(S)
    rel_f = np.sqrt(np.mean((f_hat - f) ** 2) / np.mean(f**2))
    rel_g = np.sqrt(np.mean((g_hat - g) ** 2) / np.mean(g**2))
    assert rel_f < 0.12, rel_f
    assert rel_g < 0.06, rel_g


@pytest.mark.slow
def test_split_is_by_episode(trained):
    episodes, result = trained
    assert len(result.val_episode_ids) == 6
    assert not set(result.val_episode_ids) & set(result.train_episode_ids)
    assert sorted(result.val_episode_ids + result.train_episode_ids) == list(range(60))


@pytest.mark.slow
def test_bounds_hold_on_held_out_transitions(trained):
    episodes, result = trained
    model, b = result.model, result.bounds
    assert b is model.bounds and b.num_transitions == b.n_cal == 600
    assert b.method == "conformal" and b.level == 0.995
    val = [ep for ep in episodes if ep.episode_id in set(result.val_episode_ids)]
    cov = coverage(model, val)
    # the ceil(601 * 0.995) = 598-th smallest of 600 scores: at least 598 of them inside
    assert min(cov.sdot_dims + cov.s_dims) >= 598 / 600 and cov.s_l1 >= 598 / 600
    # fresh episodes of the same system: near the stated level. The bound is a quantile of
    # only 6 validation episodes of correlated steps, so its true coverage varies by a few
    # percent with the trained model (0.963 to 0.986 seen for the angle's e_s, whose training
    # differs in the last bits with the floating-point reduction order); a bound that is not
    # a high quantile (the median, the train residuals' scale) covers far less.
    fresh = generate_synthetic_episodes(40, 100, seed=123)
    cov_fresh = coverage(model, fresh)
    assert cov_fresh.min_s_dim >= 0.95 and cov_fresh.min_sdot_dim >= 0.95
    # the plain maxima cover the held-out set entirely
    mx = quantify_uncertainty(model, val)
    assert mx.method == "max" and mx.level is None
    cov_max = coverage(model, val, mx)
    assert cov_max.sdot_per_dim == cov_max.s_per_dim == cov_max.sdot_l1 == cov_max.s_l1 == 1.0
    assert cov_max.max_ratio_s <= 1.0 + 1e-12
    assert np.all(mx.e_s >= b.e_s) and np.all(mx.e_sdot >= b.e_sdot)
    # the scalar L1 maxima never exceed the sum of the per-dimension maxima
    assert mx.E_sdot <= mx.e_sdot.sum() + 1e-12 and mx.E_s <= mx.e_s.sum() + 1e-12
    # a margin inflates the bounds
    wide = quantify_uncertainty(model, val, margin=2.0)
    np.testing.assert_allclose(wide.e_s, 2 * mx.e_s)
    np.testing.assert_allclose(mx.scaled(2.0).e_sdot, wide.e_sdot)
    with pytest.raises(ValueError, match=">= 1"):
        b.scaled(0.5)


@pytest.mark.slow
def test_one_step_errors_are_small_compared_to_the_motion(trained):
    episodes, result = trained
    motion = np.abs(np.diff(episodes[0].observations[:, :2], axis=0)).mean()
    assert result.bounds.e_s[:2].max() < motion


def test_position_only_variant_trains():
    episodes = generate_synthetic_episodes(6, 40, seed=2)
    model = ControlAffineODE.position_only(state_indices=(0, 1), action_indices=(0, 1))
    result = train_dynamics(episodes, model, TrainConfig(epochs=3, bound_method="max"),
                            progress=False)
    assert result.model.n_state == 2 and result.bounds.e_sdot.shape == (2,)
    assert result.bounds.method == "max"


def test_split_rules():
    eps = generate_synthetic_episodes(10, 5, seed=0)
    train, val = split_episodes(eps, 0.1, seed=0)
    assert len(val) == 1 and len(train) == 9
    train, val = split_episodes(eps[:1], 0.5, seed=0)
    assert len(val) == 0 and len(train) == 1
    train, val = split_episodes(eps, 0.0, seed=0)
    assert len(val) == 0


def test_bad_data_is_refused_with_a_clear_message():
    with pytest.raises(ValueError, match="no episodes"):
        train_dynamics([], _synthetic_model(), progress=False)
    obs = np.zeros((11, 3))
    obs[4, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        Episode(obs, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="one more observation"):
        Episode(np.zeros((10, 3)), np.zeros((10, 3)))
    eps = generate_synthetic_episodes(3, 20, seed=0)
    with pytest.raises(ValueError, match="do not fit|fit"):
        train_dynamics(eps, ControlAffineODE(), TrainConfig(epochs=1), progress=False)
    with pytest.raises(ValueError, match="horizon"):
        train_dynamics(eps, _synthetic_model(),
                       TrainConfig(epochs=1, horizon=50, bound_method="max"), progress=False)
    with pytest.raises(ValueError, match="lr"):
        train_dynamics(eps, _synthetic_model(), TrainConfig(lr=-1.0), progress=False)
