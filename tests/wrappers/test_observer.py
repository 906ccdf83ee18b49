"""The observer on synthetic data (ssp_gym.wrappers.observer): noise detection, the Kalman
estimate's error radius at its stated level, its model-error evidence; and the bound adapter's
two entry points the identification uses (ssp_gym.wrappers.adapt)."""

from __future__ import annotations

import numpy as np

from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.observer import OBSERVER_LEVEL, KalmanObserver, NoiseDetector

DT = 0.1
E_SDOT = np.full(3, 0.001)
E_S = np.full(3, 1e-4)


def _walk(T: int, seed: int, bias: float = 0.0):
    """A commanded single integrator with a model error within ``E_SDOT`` (a slowly turning
    bias plus white), its states and the drifts the model predicts."""
    rng = np.random.default_rng(seed)
    x = np.zeros(3)
    xs, drifts = [], []
    for t in range(T):
        drift = 0.02 * np.array([np.sin(0.1 * t), np.cos(0.07 * t), np.sin(0.05 * t + 1)])
        err = (bias + 0.5 * np.sin(0.03 * t + seed)) * E_SDOT + 0.3 * E_SDOT * rng.uniform(
            -1, 1, 3)
        x = x + DT * (drift + err)
        xs.append(x.copy())
        drifts.append(drift)
    return np.array(xs), np.array(drifts)


def test_observer_radius_covers_the_true_error_at_its_level() -> None:
    """Uniform +-1 mm noise (20 times the calibrated measurement error), noise level estimated
    from the innovations: the true error lies within e_s in at least the stated share of the
    steps (counted over 3000 steps), and e_s is well below the raw noise."""
    inside = total = 0
    radius = []
    for seed in range(10):
        xs, drifts = _walk(300, seed)
        rng = np.random.default_rng(100 + seed)
        z = xs + rng.uniform(-0.001, 0.001, xs.shape)
        obs = KalmanObserver(E_SDOT, E_S, DT)
        obs.start(z[0], np.full(3, 0.001))
        for t in range(1, len(xs)):
            obs.step(drifts[t], z[t])
            if t >= 20:  # after the noise estimate has settled
                inside += int(np.sum(np.abs(obs.estimate - xs[t]) <= obs.e_s))
                total += 3
                radius.append(obs.e_s)
    assert inside / total >= OBSERVER_LEVEL - 0.01
    # below the radius a raw measurement needs at the same level (0.995 mm)
    assert np.mean(radius) < 0.9e-3
    np.testing.assert_allclose(obs.noise_std, 0.001 / np.sqrt(3), rtol=0.3)


def test_declared_noise_is_a_floor_of_the_estimate() -> None:
    xs, drifts = _walk(100, 0)
    z = xs + np.random.default_rng(1).uniform(-0.001, 0.001, xs.shape)
    obs = KalmanObserver(E_SDOT, E_S, DT, noise_std=0.002)
    obs.start(z[0])
    for t in range(1, len(xs)):
        obs.step(drifts[t], z[t])
    assert np.all(obs.noise_std >= 0.002)


def test_observer_evidence_flags_a_model_error_beyond_its_bound_only() -> None:
    def evidence(bias: float) -> np.ndarray:
        xs, drifts = _walk(200, 3, bias=bias)
        z = xs + np.random.default_rng(2).uniform(-0.001, 0.001, xs.shape)
        obs = KalmanObserver(E_SDOT, E_S, DT)
        obs.start(z[0], np.full(3, 0.0006))
        for t in range(1, len(xs)):
            obs.step(drifts[t], z[t])
        return obs.excess()

    assert not evidence(0.0).any()                       # within the calibrated bound
    flagged = evidence(8.0)                              # 8 times the bound: a wrong model
    assert np.all(np.abs(flagged) > E_SDOT) and np.all(flagged > 0)


def test_noise_is_detected_and_a_gain_mismatch_is_not() -> None:
    rng = np.random.default_rng(0)
    noisy = NoiseDetector(E_SDOT, DT)
    v = rng.uniform(-1e-3, 1e-3, (11, 3))
    for t in range(10):
        noisy.update((v[t + 1] - v[t]) / DT)  # differences of noisy positions
    assert noisy.detected
    np.testing.assert_allclose(noisy.noise_std, 1e-3 / np.sqrt(3), rtol=0.6)
    gain = NoiseDetector(E_SDOT, DT)
    for t in range(30):
        command = 0.04 * np.array([np.sin(0.2 * t), 1.0, np.cos(0.3 * t)])
        gain.update(0.5 * command)  # a 1.5x actuator: large residuals that follow the command
    assert not gain.detected


def test_bound_adapter_rebase_and_external_residuals() -> None:
    ad = BoundAdapter(E_SDOT, E_S, DT, 3)
    assert ad.observe_residual(np.array([0.01, 0.0, 0.0]))
    assert ad.inflated and ad.e_sdot[0] > 0.01
    ad.rebase(np.full((5, 3), 0.5e-3))  # the same steps under a corrected model: within bounds
    assert not ad.inflated and np.array_equal(ad.e_sdot, E_SDOT)
    ad.reset(prior=np.full(3, 0.02))
    ad.rebase(np.full((5, 3), 0.5e-3), keep=np.array([False, True, False]))
    assert ad.inflated and ad.e_sdot[1] > 0.02 and ad.e_sdot[0] == E_SDOT[0]
