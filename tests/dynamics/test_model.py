"""ControlAffineODE: shapes, integration, angle handling and the fast numpy route vs torch."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ssp_gym.dynamics import ControlAffineODE, FastControlAffine, state_difference, wrap_angle
from ssp_gym.safety.protocols import ControlAffine


def _random_model(hidden=(64,), seed=0, **kw) -> ControlAffineODE:
    torch.manual_seed(seed)
    model = ControlAffineODE(hidden=hidden, **kw)
    rng = np.random.default_rng(seed)
    n = model.n_state
    model.set_normalization(rng.normal(0.3, 0.2, (200, n)), rng.normal(0, 0.05, (200, n)))
    with torch.no_grad():  # make the net clearly nonlinear
        for p in model.net.parameters():
            p.mul_(3.0)
    return model


def test_default_selection_matches_the_psm_pose_and_motion_action():
    model = ControlAffineODE()
    assert model.state_indices == (0, 1, 2, 3, 4, 5)
    assert model.action_indices == (0, 1, 2, 3)
    assert model.angle_dims == (3, 4, 5)
    assert model.net[-1].out_features == 6 + 6 * 4
    pos = ControlAffineODE.position_only()
    assert (pos.state_indices, pos.action_indices, pos.angle_dims) == ((0, 1, 2), (0, 1, 2), ())


def test_fast_route_implements_the_control_affine_protocol():
    fast = _random_model().numpy()
    assert isinstance(fast, ControlAffine)
    assert (fast.n_state, fast.n_action) == (6, 4)


@pytest.mark.parametrize("hidden", [(64,), (32, 16)])
def test_fast_fg_matches_torch(hidden):
    model = _random_model(hidden)
    fast = model.numpy()
    rng = np.random.default_rng(1)
    S = rng.normal(0.3, 0.4, (50, 6))
    f_t, g_t = (x.detach().numpy() for x in model.fg(torch.from_numpy(S)))
    f_b, g_b = fast.fg(S)
    np.testing.assert_allclose(f_b, f_t, atol=1e-6, rtol=0)
    np.testing.assert_allclose(g_b, g_t, atol=1e-6, rtol=0)
    for i in range(5):
        f1, g1 = fast.fg(S[i])
        assert f1.shape == (6,) and g1.shape == (6, 4)
        np.testing.assert_allclose(f1, f_t[i], atol=1e-6, rtol=0)
        np.testing.assert_allclose(g1, g_t[i], atol=1e-6, rtol=0)
    # far tighter than the 1e-6 requirement in practice
    assert np.abs(f_b - f_t).max() < 1e-12


@pytest.mark.parametrize("hidden", [(64,), (32, 16)])
def test_fast_jacobians_match_torch_autograd(hidden):
    model = _random_model(hidden, seed=3)
    fast = model.numpy()
    assert fast._one_hidden == (len(hidden) == 1)  # its fused single-state path is checked too
    rng = np.random.default_rng(2)
    S = rng.normal(0.3, 0.4, (4, 6))
    batch = fast.fg_jacobian(S)
    for i, s in enumerate(S):
        st = torch.from_numpy(s)
        jf = torch.autograd.functional.jacobian(lambda x: model.fg(x)[0], st).numpy()
        jg = torch.autograd.functional.jacobian(lambda x: model.fg(x)[1], st).numpy()
        f, g, df, dg = fast.fg_jacobian(s)
        assert df.shape == (6, 6) and dg.shape == (6, 4, 6)
        np.testing.assert_allclose(df, jf, atol=1e-6, rtol=0)
        np.testing.assert_allclose(dg, jg, atol=1e-6, rtol=0)
        for single, batched in zip((f, g, df, dg), batch, strict=True):
            np.testing.assert_allclose(batched[i], single, atol=1e-12, rtol=0)


def test_fast_results_are_not_overwritten_by_the_next_call():
    fast = _random_model().numpy()
    f1, g1, df1, dg1 = fast.fg_jacobian(np.zeros(6))
    keep = [x.copy() for x in (f1, g1, df1, dg1)]
    fast.fg_jacobian(np.ones(6))
    fast.fg(np.ones(6))
    for a, b in zip((f1, g1, df1, dg1), keep, strict=True):
        np.testing.assert_array_equal(a, b)


def test_fast_step_and_derivative_match_torch():
    model = _random_model(substeps=2)
    fast = model.numpy()
    rng = np.random.default_rng(4)
    s, a = rng.normal(0.3, 0.3, (8, 6)), rng.uniform(-1, 1, (8, 4))
    with torch.no_grad():
        d_t = model.derivative(torch.from_numpy(s), torch.from_numpy(a)).numpy()
        s_t = model.step(torch.from_numpy(s), torch.from_numpy(a)).numpy()
    np.testing.assert_allclose(fast.derivative(s, a), d_t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.step(s, a), s_t, atol=1e-9, rtol=0)
    np.testing.assert_allclose(fast.step(s[0], a[0]), s_t[0], atol=1e-9, rtol=0)


def test_fast_route_rejects_wrong_shapes():
    fast = _random_model().numpy()
    with pytest.raises(ValueError, match=r"shape \(6,\)"):
        fast.fg(np.zeros(5))
    with pytest.raises(ValueError, match="shape"):
        fast.fg_jacobian(np.zeros((2, 3)))
    with pytest.raises(ValueError, match="do not fit"):
        FastControlAffine([np.zeros((4, 3)), np.zeros((5, 4))], [np.zeros(4), np.zeros(5)],
                          np.zeros(3), np.ones(3), np.ones(3), n_action=2)


def test_rk4_step_is_fourth_order_accurate():
    """Halving dt divides the one-step error (vs a fine reference) by about 2^5 = 32."""
    model = _random_model()
    s = torch.full((1, 6), 0.3, dtype=torch.float64)
    a = torch.tensor([[0.5, -0.2, 0.1, 0.3]], dtype=torch.float64)

    def integrate(dt, n):
        x = s
        for _ in range(n):
            x = model.step(x, a, dt)
        return x

    with torch.no_grad():
        ref = integrate(0.4 / 256, 256)
        e1 = (integrate(0.4, 1) - ref).abs().max().item()
        e2 = (integrate(0.2, 2) - ref).abs().max().item()
    assert e1 > 0 and 8 < e1 / e2 < 64  # global error O(dt^4) -> ratio ~16


def test_rollout_feeds_predictions_back():
    model = _random_model()
    rng = np.random.default_rng(5)
    s0 = torch.from_numpy(rng.normal(0.3, 0.2, (3, 6)))
    acts = torch.from_numpy(rng.uniform(-1, 1, (3, 4, 4)))
    with torch.no_grad():
        roll = model.rollout(s0, acts)
        x = s0
        for t in range(4):
            x = model.step(x, acts[:, t])
            torch.testing.assert_close(roll[:, t], x, atol=1e-12, rtol=0)


def test_angle_differences_wrap():
    assert wrap_angle(math.pi + 0.1) == pytest.approx(-math.pi + 0.1)
    d = state_difference(np.array([0.0, -math.pi + 0.01]), np.array([0.0, math.pi - 0.01]), [1])
    assert d[1] == pytest.approx(0.02)
    model = ControlAffineODE()
    a = torch.tensor([[0, 0, 0, 0, 0, -math.pi + 0.01]], dtype=torch.float64)
    b = torch.tensor([[0, 0, 0, 0, 0, math.pi - 0.01]], dtype=torch.float64)
    assert model.difference(a, b)[0, 5].item() == pytest.approx(0.02)
    # finite differences of a yaw crossing the cut are small, not ~2 pi / dt
    s = np.zeros((1, 6))
    s[0, 5] = math.pi - 0.01
    s1 = s.copy()
    s1[0, 5] = -math.pi + 0.01
    err_sdot, err_s = model.transition_errors(s, np.zeros((1, 4)), s1)
    assert abs(err_sdot[0, 5]) < 1.0 and abs(err_s[0, 5]) < 0.1


def test_bad_construction_and_inputs_raise_value_errors():
    with pytest.raises(ValueError, match="distinct"):
        ControlAffineODE(state_indices=(0, 0, 1))
    with pytest.raises(ValueError, match="angle_dims"):
        ControlAffineODE(state_indices=(0, 1), angle_dims=(2,))
    with pytest.raises(ValueError, match="control_dt"):
        ControlAffineODE(control_dt=0.0)
    model = ControlAffineODE()
    with pytest.raises(ValueError, match="NaN"):
        model.set_normalization(np.full((3, 6), np.nan), np.zeros((3, 6)))
    with pytest.raises(ValueError, match="shape"):
        model.transition_errors(np.zeros((2, 5)), np.zeros((2, 4)), np.zeros((2, 6)))


@settings(max_examples=25, deadline=None)
@given(
    n=st.integers(1, 6),
    m=st.integers(1, 4),
    width=st.integers(1, 40),
    seed=st.integers(0, 2**16),
)
def test_fast_route_matches_torch_for_any_shape(n, m, width, seed):
    torch.manual_seed(seed)
    model = ControlAffineODE(state_indices=range(n), action_indices=range(m), angle_dims=(),
                             hidden=(width,))
    rng = np.random.default_rng(seed)
    model.set_normalization(rng.normal(0, 1, (20, n)), rng.normal(0, 1, (20, n)))
    s = rng.normal(0, 2, n)
    f, g, df, dg = model.numpy().fg_jacobian(s)
    st_ = torch.from_numpy(s)
    f_t, g_t = model.fg(st_)
    np.testing.assert_allclose(f, f_t.detach().numpy(), atol=1e-9, rtol=0)
    np.testing.assert_allclose(g, g_t.detach().numpy(), atol=1e-9, rtol=0)
    jf = torch.autograd.functional.jacobian(lambda x: model.fg(x)[0], st_).numpy()
    jg = torch.autograd.functional.jacobian(lambda x: model.fg(x)[1], st_).numpy()
    np.testing.assert_allclose(df, jf, atol=1e-9, rtol=0)
    np.testing.assert_allclose(dg, jg, atol=1e-9, rtol=0)
