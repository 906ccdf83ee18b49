"""UncertaintyMonitorWrapper: online errors, flags, and bounds fed to the filter."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from point_mass import CENTER, RADIUS, GainPointMass
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401
from ssp_gym.safety import Sphere
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import UncertaintyMonitorWrapper


def test_exact_model_has_zero_error() -> None:
    env = UncertaintyMonitorWrapper(
        GainPointMass(1.0), dynamics=SingleIntegrator(3), state_fn=lambda o: o,
        action_indices=[0, 1, 2], e_sdot=[1e-9] * 3, e_s=[1e-9] * 3,
    )
    env.reset(seed=0)
    for _ in range(5):
        *_, info = env.step(np.array([0.3, -0.2, 0.1]))
        u = info["uncertainty"]
        assert np.all(u["e_sdot"] < 1e-9) and np.all(u["e_s"] < 1e-9)
        assert not u["exceeded"]


@pytest.mark.parametrize("shell", SHELLS)
def test_wrong_model_is_flagged_and_the_filter_contracts(shell: str) -> None:
    """The env moves 1.6x faster than the model says; inside the stack (per env: under the
    filter; vector: inside every sub-env) the monitor inflates the bounds, the filter keeps a
    wider berth, and nothing collides."""
    kw = dict(dynamics=SingleIntegrator(3), state_fn=lambda o: o, action_indices=[0, 1, 2])
    env = Shells(shell, lambda: UncertaintyMonitorWrapper(GainPointMass(1.6), e_sdot=[0.0] * 3,
                                                          e_s=[0.0] * 3, **kw),
                 2, barriers=[Sphere(CENTER, RADIUS)], gamma=5.0, escape_deadlock=False,
                 e_sdot=[0.0] * 3, e_s=[0.0] * 3, adapt_bounds=False,  # the monitor's alone
                 **kw)
    for seed in range(0, 10, 2):
        env.reset(seed=seed)
        for _ in range(40):
            _, infos, _ = env.step(np.tile([1.0, 0.0, 0.0], (2, 1)))
            assert not any(i["collision"] for i in infos)
    for i, info in enumerate(infos):
        u = info["uncertainty"]
        assert u["exceed_count"] > 0
        np.testing.assert_allclose(u["max_e_sdot"][0], 0.6, atol=1e-6)  # (1.6 - 1) * |a|
        np.testing.assert_allclose(env.bounds(i)[0], u["max_e_sdot"], atol=1e-12)
        assert info["safety"]["bounds_inflated"]


def test_psm_monitor_with_shipped_model() -> None:
    env = UncertaintyMonitorWrapper(gym.make("SSP/NeedleReach-v0"))
    obs, _ = env.reset(seed=0)
    exceeded = 0
    for _ in range(50):
        obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
        u = info["uncertainty"]
        exceeded += u["exceeded"]
        assert u["e_sdot"].shape == (6,) and np.all(np.isfinite(u["e_s"]))
        assert np.all(u["max_e_sdot"] >= u["e_sdot"])
    assert exceeded <= 10  # the calibrated bounds cover most real transitions
    assert u["episode_max_e_s"].max() < 0.01  # metres / radians per step: a sane model
