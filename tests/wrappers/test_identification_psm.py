"""Plant identification of SafetyFilterWrapper on the real PSM env under injected faults
(ssp_gym.wrappers.online): the delay found exactly, gain and lag within 10 % after at most 10
excited steps, the observer's error radius covering the true error at its stated level, and
the nominal filter untouched."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.stress.faults import (
    ActionDelayWrapper,
    ActionGainWrapper,
    ActionLagWrapper,
    ObservationNoiseWrapper,
)
from ssp_gym.wrappers import SafetyFilterWrapper
from ssp_gym.wrappers.observer import OBSERVER_LEVEL

TASK = "SSP/NeedleReach-v0"
#: The workspace centre the excitation agent stays near (metres).
CENTRE = np.array([0.0, 0.0, 0.035])


def _excite(obs: dict, rng: np.random.Generator) -> np.ndarray:
    """Random commands within +-0.6 pulled towards the workspace centre (away from its walls,
    where the env clips its targets): every step excites every axis, none saturates a 1.5x
    actuator."""
    a = np.zeros(5)
    a[:3] = np.clip(rng.uniform(-0.6, 0.6, 3) + 20.0 * (CENTRE - obs["observation"][:3]),
                    -0.6, 0.6)
    return a


def _filtered(env: gym.Env, **kw) -> SafetyFilterWrapper:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return SafetyFilterWrapper(env, **kw)


def _run(env: SafetyFilterWrapper, steps: int, seed: int = 0, agent: str = "excite"):
    rng = np.random.default_rng(seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        obs, _ = env.reset(seed=seed)
        infos = []
        for _ in range(steps):
            action = _excite(obs, rng) if agent == "excite" else env.unwrapped.oracle_action(obs)
            obs, _, _, _, info = env.step(action)
            infos.append(info)
    return infos


@pytest.mark.parametrize("delay", [0, 1, 2, 3])
def test_action_delay_is_found_exactly(delay: int) -> None:
    base = gym.make(TASK)
    env = _filtered(ActionDelayWrapper(base, delay) if delay else base)
    infos = _run(env, 30, seed=delay)
    found = [i["safety"]["identification"]["delay"] for i in infos]
    assert found[-1] == delay
    if delay:
        first = found.index(delay)
        assert first <= 10 and set(found[first:]) == {delay}
        assert infos[-1]["safety"]["identification"]["delay_evidence"] > 0
    else:
        assert set(found) == {0}
    assert not any(i["collision"] for i in infos)
    env.close()


def _servo_gain(tau: float, tau_model: float, dt: float, substeps: int) -> float:
    """The per-step response of the env's first-order servo (position gain ``dt_p / tau`` per
    physics step, the target re-anchored on the measured pose every control step) relative to
    the model's: a slower servo is a smaller step gain on this plant."""
    def share(t: float) -> float:
        return 1.0 - (1.0 - min(1.0, dt / substeps / t)) ** substeps

    return share(tau) / share(tau_model)


FAULTS = {
    "gain_1.5": (lambda: ActionGainWrapper(gym.make(TASK), 1.5), 1.5, 0.0, False),
    "plant_step_2x": (lambda: gym.make(TASK, max_position_step=0.01), 2.0, 0.0, True),
    "servo_3x": (lambda: gym.make(TASK, servo_time_constant=0.15),
                 _servo_gain(0.15, 0.05, 0.1, 10), 0.0, True),
    "lag_0.5": (lambda: ActionLagWrapper(gym.make(TASK), 0.5), 1.0, 0.5, False),
}


@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_gain_and_lag_within_ten_percent_after_ten_excited_steps(fault: str) -> None:
    make, gain, pole, mismatch = FAULTS[fault]
    env = _filtered(make(), allow_model_mismatch=mismatch)
    infos = _run(env, 40)
    reports = [i["safety"]["identification"] for i in infos]
    # the first step after which every axis has been excited 10 times
    at = next(r for r in reports if r["excited_steps"].min() >= 10)
    assert at["excited_steps"].min() == 10
    np.testing.assert_allclose(at["gain"], gain, rtol=0.1)
    if pole:
        np.testing.assert_allclose(at["lag_pole"], pole, rtol=0.1)
    assert at["corrected"] and at["gain_differs"].all()
    last = reports[-1]
    assert last["gain_identified"].all()
    np.testing.assert_allclose(last["gain"], gain, rtol=0.1)
    if pole:
        np.testing.assert_allclose(last["lag_pole"], pole, rtol=0.1)
        np.testing.assert_allclose(last["lag_time_constant"], -0.1 / np.log(last["lag_pole"]))
    else:
        assert np.all(last["lag_time_constant"][last["lag_pole"] <= 0] == 0.0)
    assert not any(i["collision"] for i in infos)
    env.close()


class _Clean(gym.Wrapper):
    """Keeps the noise-free tool position of the last step (the truth the observer is
    compared against)."""

    def step(self, action):
        out = self.env.step(action)
        self.truth = out[0]["observation"][:3].copy()
        return out


@pytest.mark.parametrize("declared", [None, 0.001 / np.sqrt(3)])
def test_observer_radius_covers_the_true_error_at_its_level(declared) -> None:
    """Uniform +-1 mm noise on the tool position; the filtered expert on two tasks: once the
    observer runs (detected, or declared from the first step), its e_s holds the true error in
    at least the stated share of the steps."""
    inside = total = 0
    radii = []
    for task in ("SSP/NeedleReach-v0", "SSP/PegTransfer-v0"):
        clean = _Clean(gym.make(task, nogo="sphere"))
        env = _filtered(ObservationNoiseWrapper(clean, 0.001, seed=0), obs_noise=declared)
        for seed in range(3):
            infos = []
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)
                o, _ = env.reset(seed=seed)
                for _ in range(100):
                    o, _, _, _, info = env.step(env.unwrapped.oracle_action(o))
                    infos.append(info)
                    ident = info["safety"]["identification"]
                    if ident["observer"]:
                        err = np.abs(ident["observer_estimate"] - clean.truth)
                        inside += int(np.sum(err <= ident["observer_e_s"]))
                        total += 3
                        radii.append(ident["observer_e_s"])
            assert not any(i["collision"] for i in infos)
            if declared is not None:
                assert infos[0]["safety"]["identification"]["observer"]
        env.close()
    assert total > 1500
    assert inside / total >= OBSERVER_LEVEL - 0.01
    assert np.mean(radii) < 1e-3  # tighter than the raw +-1 mm


def test_nominal_plant_is_never_corrected() -> None:
    """No fault: the QP never sees a corrected model or the observer (bit-for-bit the filter
    without identification: tests/wrappers/test_pinned_rollout.py)."""
    for task in ("SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0",
                 "SSP/PegTransfer-v0"):
        for shape in ("sphere", "cylinder"):
            env = _filtered(gym.make(task, nogo=shape))
            infos = _run(env, 100, seed=1, agent="expert")
            assert not any(i["safety"]["identification"]["corrected"] for i in infos)
            assert infos[-1]["is_success"] and not any(i["collision"] for i in infos)
            env.close()


def test_declared_delay_and_noise_apply_from_the_first_step() -> None:
    env = _filtered(ActionDelayWrapper(gym.make(TASK), 1), action_delay=1)
    infos = _run(env, 5)
    assert all(i["safety"]["identification"]["delay"] == 1 for i in infos)
    assert infos[0]["safety"]["identification"]["corrected"]
    env.close()


def test_bad_identification_arguments_are_refused() -> None:
    for kw, err, match in [({"action_delay": "fast"}, ValueError, "auto"),
                           ({"action_delay": 4}, ValueError, "0..3"),
                           ({"action_delay": True}, TypeError, "integer"),
                           ({"action_delay": 1.0}, TypeError, "integer"),
                           ({"obs_noise": -0.001}, ValueError, "non-negative"),
                           ({"obs_noise": float("nan")}, ValueError, "finite"),
                           ({"obs_noise": "1mm"}, TypeError, "metres")]:
        with pytest.raises(err, match=match):
            SafetyFilterWrapper(gym.make(TASK), **kw)
