"""The identifiers on synthetic data (ssp_gym.wrappers.identify): which lag of the applied
actions explains the motion, gain and first-order lag by RLS, what counts as excited, and the
corrected model of ssp_gym.wrappers.correction."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers.correction import (
    PlantCorrection,
    corrected_dynamics,
    effective,
    from_virtual,
    predict,
    to_virtual,
)
from ssp_gym.wrappers.identify import (
    MAX_DELAY,
    ActuatorRLS,
    DelayEstimator,
    effective_command,
    saturation_suspect,
)
from ssp_gym.wrappers.small_arrays import RowWindow, pinv_symmetric

M = 3
A_BAR = np.ones(M)
SD = np.full(M, 0.02)  # effective-command deviation of one transition (calibrated scale)


def _plant(actions: np.ndarray, delay: int = 0, gain: float = 1.0, pole: float = 0.0,
           clip: bool = True, noise: float = 0.0, seed: int = 0) -> np.ndarray:
    """The commands a plant of the identified class applies for ``actions`` ``(T, m)``."""
    rng = np.random.default_rng(seed)
    u = np.zeros(M)
    out = []
    for t in range(len(actions)):
        a = actions[t - delay] if t >= delay else np.zeros(M)
        ka = gain * a
        u = pole * u + (1.0 - pole) * (np.clip(ka, -1.0, 1.0) if clip else ka)
        out.append(u + noise * rng.standard_normal(M))
    return np.array(out)


def _commands(T: int, seed: int = 0, amp: float = 0.6) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return rng.uniform(-amp, amp, (T, M))


def _candidates(actions: np.ndarray, t: int) -> np.ndarray:
    return np.array([actions[t - k] if t >= k else np.zeros(M) for k in range(MAX_DELAY + 1)])


def _run_delay(actions: np.ndarray, measured: np.ndarray, sd=SD) -> list[int]:
    est = DelayEstimator(M, A_BAR)
    seen = []
    prev = np.zeros(M)
    for t in range(len(actions)):
        est.update(measured[t], sd, prev, _candidates(actions, t), np.full(M, 2.0), np.zeros(M))
        prev = measured[t]
        seen.append(est.delay)
    return seen


def test_effective_command_solves_the_weighted_least_squares_and_drops_unobserved_axes() -> None:
    g = np.array([[2.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 0.5]])
    u = np.array([0.3, -0.4, 0.8])
    est, sd = effective_command(g @ u, g, np.full(3, 0.01))
    np.testing.assert_allclose(est, u, atol=1e-12)
    assert np.all(np.isfinite(sd)) and sd[0] < sd[2]  # the stronger axis is known better
    est, sd = effective_command(g @ u, g, np.full(3, 0.01), valid=np.array([True, True, False]))
    assert sd[2] == np.inf and est[2] == 0.0  # its only row is invalid: unobserved
    np.testing.assert_allclose(est[:2], u[:2], atol=1e-3)


@pytest.mark.parametrize("delay", [0, 1, 2, 3])
def test_delay_is_found_exactly_from_the_applied_actions(delay: int) -> None:
    actions = _commands(20, seed=delay)
    measured = _plant(actions, delay=delay) + 0.002 * np.random.default_rng(1).standard_normal(
        (20, M))
    seen = _run_delay(actions, measured)
    assert seen[-1] == delay
    assert seen.index(delay) <= 8  # within the window's first steps
    if delay:
        assert 0 not in seen[seen.index(delay):]  # and kept


def test_measurement_noise_alone_never_moves_the_delay() -> None:
    """Noise ten times the calibrated scale inflates every lag's residual alike."""
    for seed in range(20):
        actions = _commands(60, seed=seed)
        measured = _plant(actions, noise=0.2, seed=seed)
        assert set(_run_delay(actions, measured)) == {0}, seed


def test_constant_commands_after_the_onset_keep_the_delay_the_onset_showed() -> None:
    """Only a change of command separates the lags: the onset decides, the constant commands
    after it (any lag fits them) do not undo it as the onset leaves the window."""
    actions = np.tile([0.5, -0.3, 0.2], (40, 1))
    assert set(_run_delay(actions, _plant(actions, delay=0))) == {0}
    seen = _run_delay(actions, _plant(actions, delay=1))
    assert seen[-1] == 1 and seen.index(1) <= 8


def test_a_saturating_gain_under_slowing_commands_is_not_read_as_a_delay() -> None:
    """A stronger actuator clipped at the box follows the earlier, larger command while the
    command slows down, as a delay would; the unsaturated samples tell them apart."""
    ramp = np.concatenate([np.ones(8), np.linspace(1.0, 0.1, 12)])
    actions = np.stack([ramp, 0.5 * ramp, -ramp], axis=1)
    measured = _plant(actions, gain=1.5)
    assert set(_run_delay(actions, measured)) == {0}


def _rls_run(actions, measured, rls=None, sd=SD):
    rls = rls or ActuatorRLS(M, A_BAR)
    prev = np.zeros(M)
    history = []
    for t in range(len(actions)):
        mask = rls.excites(actions[t], measured[t], prev, sd)
        rls.update(actions[t], measured[t], prev, sd, mask)
        prev = measured[t]
        history.append((rls.gain.copy(), rls.pole.copy(), rls.excited.copy(),
                        rls.gain_identified().copy(), rls.pole_identified().copy()))
    return rls, history


@pytest.mark.parametrize("gain", [0.56, 1.5, 2.0])
def test_gain_is_within_ten_percent_after_ten_excited_steps(gain: float) -> None:
    actions = _commands(10, amp=0.6)  # |a| <= 0.6: 1.5 a stays inside the box
    measured = _plant(actions, gain=gain, clip=gain <= 1.5) + 0.005 * np.random.default_rng(
        2).standard_normal((10, M))
    rls, hist = _rls_run(actions, measured)
    assert np.all(rls.excited <= 10) and np.all(rls.excited >= 8)
    np.testing.assert_allclose(rls.gain, gain, rtol=0.1)
    assert rls.gain_identified().all() and rls.differs().all()
    assert not rls.pole_identified().any()  # a pure gain: the lag model is not taken


def test_first_order_lag_is_within_ten_percent_after_ten_excited_steps() -> None:
    actions = _commands(10, seed=3)
    measured = _plant(actions, pole=0.5) + 0.005 * np.random.default_rng(4).standard_normal(
        (10, M))
    rls, _ = _rls_run(actions, measured)
    assert rls.pole_identified().all()
    np.testing.assert_allclose(rls.pole, 0.5, rtol=0.1)
    np.testing.assert_allclose(rls.gain, 1.0, rtol=0.1)
    np.testing.assert_allclose(rls.pole_used(), rls.pole)


def test_the_model_is_not_read_as_different() -> None:
    actions = _commands(60, seed=5)
    measured = _plant(actions) + 0.01 * np.random.default_rng(6).standard_normal((60, M))
    rls, _ = _rls_run(actions, measured)
    assert rls.gain_identified().all()
    assert not rls.differs().any()
    np.testing.assert_allclose(rls.gain, 1.0, atol=0.02)


def test_noise_ten_times_the_calibrated_scale_identifies_nothing() -> None:
    """The residual scale comes from predictive errors: a few noisy samples do not make a
    confident (false) gain."""
    for seed in range(10):
        actions = _commands(12, seed=seed)
        measured = _plant(actions, noise=0.2, seed=seed)
        rls, hist = _rls_run(actions, measured)
        assert not any(h[3].any() and (np.abs(h[0] - 1.0)[h[3]] > 0.15).any() for h in hist)
        assert not rls.differs().any()


def test_clipped_full_commands_do_not_count_as_excited() -> None:
    rls = ActuatorRLS(M, A_BAR)
    a = np.array([1.0, 0.4, -1.0])
    u = np.clip(1.5 * a, -1, 1)  # the env clipped the stronger command back into the box
    mask = rls.excites(a, u, np.zeros(M), SD)
    assert mask.tolist() == [False, True, False]
    # a plant that moves beyond the box (a larger step) is not clipped: it counts
    assert rls.excites(a, 2.0 * a, np.zeros(M), SD).all()
    assert saturation_suspect(a, u, np.zeros(M), SD, A_BAR, np.full(M, 2.0),
                              np.zeros(M)).tolist() == [True, False, True]


def test_corrected_model_matches_the_plant_it_describes() -> None:
    """The corrected ``f', g'`` in the QP's variable reproduce the plant's command, the action
    change is exact under the clip, and the predictor rolls the queue forward."""
    model = SingleIntegrator(3)
    low, high = -np.ones(3), np.ones(3)
    corr = PlantCorrection(1, np.array([1.5, 0.5, 2.0]), np.array([0.0, 0.3, 0.0]),
                           np.array([1.6, 0.6, 2.1]), 1.1, np.array([False, False, True]))
    assert not corr.is_model and PlantCorrection.model(3).is_model
    u_prev = np.array([0.2, -0.4, 0.1])
    for a_des in ([1.0, 1.0, 0.3], [0.2, -1.0, -0.4], [-0.9, 0.5, 1.0]):
        a_des = np.asarray(a_des)
        v = to_virtual(corr, a_des, low, high)
        a = from_virtual(corr, v)
        assert np.all(np.abs(a) <= 1.0 + 1e-12)
        f, g = model.fg(np.zeros(3))
        f2, g2, _, _ = corrected_dynamics(corr, u_prev, f, g)
        plant_u = effective(corr, a, u_prev, low, high)
        np.testing.assert_allclose(f2 + g2 @ v, f + g @ plant_u, atol=1e-12)
    # the predictor: two queued actions (delay 2) on a single integrator
    corr2 = PlantCorrection(2, np.ones(3), np.zeros(3), np.ones(3))
    queue = [np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.5, 0.0])]
    s, u_last, radius = predict(model, corr2, np.zeros(3), queue, np.zeros(3), low, high, 0.1,
                                np.full(3, 0.01))
    np.testing.assert_allclose(s, [0.1, 0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(u_last, queue[-1])
    np.testing.assert_allclose(radius, 2 * 0.1 * 0.01)  # grows with the delay


def test_pinv_symmetric_gives_numpys_pseudo_inverse_bit_for_bit() -> None:
    """The identification's pseudo-inverse is numpy's (the pinned rollouts depend on it): the
    same bytes on full-rank, rank-deficient, tied and zero matrices of sizes 1 to 4."""
    rng = np.random.default_rng(3)
    cases = [np.eye(3), np.diag([1.0, 1.0, 2.0]), np.zeros((3, 3)), np.ones((2, 2)),
             np.array([[0.0]]), np.diag([-1e-18, 1.0, 3.0])]
    for k in (1, 2, 3, 4):
        for _ in range(50):
            g = rng.normal(size=(int(rng.integers(1, 6)), k)) * 10.0 ** rng.uniform(-4, 4, k)
            cases.append(g.T @ g)
    for x in cases:
        expected = np.linalg.pinv(x, rcond=1e-12, hermitian=True)
        assert pinv_symmetric(x).tobytes() == expected.tobytes()


def test_row_window_holds_the_last_rows_oldest_first() -> None:
    """RowWindow reads as the stack of a deque(maxlen=size), contiguous, after a clear too."""
    from collections import deque

    window = RowWindow(4, (2,), (3, 2))
    rows: deque = deque(maxlen=4)
    for t in range(11):
        a, b = np.full(2, float(t)), np.full((3, 2), -float(t))
        window.push(a, b)
        rows.append((a, b))
        got_a, got_b = window.arrays()
        assert len(window) == len(rows) and got_a.flags.c_contiguous
        np.testing.assert_array_equal(got_a, np.array([r[0] for r in rows]))
        np.testing.assert_array_equal(got_b, np.array([r[1] for r in rows]))
        if t == 6:
            window.clear()
            rows.clear()
    assert len(window) == 4



@pytest.mark.parametrize("at_wall", [True, False])
def test_a_step_the_workspace_box_cut_short_does_not_inflate_the_bounds(at_wall: bool) -> None:
    """A tool commanded past the box where the plant clips its targets stops at the wall:
    that shortfall is the env's known clip, not model error, so the bound adapter must not
    grow (it held the robust rows grown for a whole window and throttled the tool). The same
    shortfall in the middle of the box is model error and must grow the bounds."""
    from ssp_gym.wrappers.adapt import BoundAdapter
    from ssp_gym.wrappers.online import OnlineIdentification

    model = SingleIntegrator(3)
    dt, e_sdot = 0.1, np.full(3, 0.005)
    box = (np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.07]))
    ident = OnlineIdentification(model, dt, e_sdot, dt * e_sdot, -np.ones(3) * 0.05,
                                 np.ones(3) * 0.05, state_box=box)
    adapter = BoundAdapter(e_sdot, dt * e_sdot, dt, 3)
    z0 = np.array([0.0, 0.0, 0.068 if at_wall else 0.03])
    ident.reset(z0)
    adapter.reset()
    a = np.array([0.0, 0.0, 0.05])                       # 5 mm up in one step
    s, v, f, g, *_ = ident.qp_inputs(z0, a, False)
    applied = ident.applied(v)
    z1 = z0.copy()
    z1[2] = 0.07 if at_wall else 0.032                  # stopped at the wall / 3 mm short
    ident.observe((z0, f + g @ applied, g @ applied), z1, adapter)
    assert adapter.inflated is (not at_wall)
    if not at_wall:
        assert adapter.e_sdot[2] > 2 * e_sdot[2]
