"""An actuator gain the model does not know: hidden while the commands saturate, read from the
unsaturated axes' residuals and assumed on every axis (``ssp_gym.wrappers.adapt``)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.stress.faults import ActionGainWrapper
from ssp_gym.safety import SafetyFilter, Sphere
from ssp_gym.safety.cbf import gain_robust_h
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers.adapt import BoundAdapter


def test_gain_robust_rows_hold_for_every_gain_in_the_interval() -> None:
    """Approaching a sphere, the allowed speed is the model's divided by the gain bound; moving
    away (a negative right-hand side) keeps the model's row."""
    model = SingleIntegrator(3)
    box = np.ones(3)
    for gain in (1.0, 1.5, 2.0):
        filt = SafetyFilter([Sphere(np.zeros(3), 0.1)], -box, box, gamma=10.0, gain_max=gain)
        res = filt.filter(np.array([0.2, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]), model)
        # b = x^2 - r^2 = 0.03, db/dx = 0.4: -0.4 k a <= 10 * 0.03 for every k in [1, gain]
        assert res.action[0] == pytest.approx(-0.75 / gain)
        for k in np.linspace(1.0, gain, 5):
            assert 0.4 * k * res.action[0] + 10.0 * 0.03 >= -1e-9
    assert gain_robust_h(np.array([3.0, 0.0, -1.0]), 1.5).tolist() == [2.0, 0.0, -1.0]
    with pytest.raises(ValueError, match="gain_max"):
        SafetyFilter([Sphere(np.zeros(3), 0.1)], -box, box, gain_max=0.5)


def test_adapter_reads_a_stronger_actuator_as_a_gain_and_not_an_attenuation() -> None:
    """A commanded 1 m/s that moves 1.5 m/s shows a gain of at least 1.5 (the calibrated error
    added); a weaker actuator, a residual within the bounds or a tiny command show none."""
    cal = np.full(2, 0.01)
    adapter = BoundAdapter(cal, cal, dt=0.1, n_state=2)
    c = np.array([1.0, 0.0])
    adapter.observe(np.zeros(2), c, np.array([0.15, 0.0]), c)
    assert adapter.gain == pytest.approx(1.51)
    assert adapter.inflated
    for s1 in ([0.05, 0.0], [0.1005, 0.0]):  # weaker; within the calibrated bound
        adapter.reset()
        adapter.observe(np.zeros(2), c, np.array(s1), c)
        assert adapter.gain == 1.0
    adapter.reset()
    small = np.array([0.015, 0.0])  # below GAIN_MIN_CONTROL calibrated bounds
    adapter.observe(np.zeros(2), small, 0.1 * 1.5 * small + 0.0, small)
    assert adapter.gain == 1.0
    adapter.reset()
    assert adapter.gain == 1.0 and not adapter.inflated


def test_adapter_reads_the_worst_gain_of_a_batch() -> None:
    """The vector filter's adapter sees every sub-env's transition: the strongest gain counts."""
    cal = np.full(2, 0.01)
    adapter = BoundAdapter(cal, cal, dt=0.1, n_state=2)
    c = np.array([[1.0, 0.0], [0.0, -1.0]])
    s1 = np.array([[0.12, 0.0], [0.0, -0.15]])  # gains 1.2 and 1.5
    adapter.observe(np.zeros((2, 2)), c, s1, c)
    assert adapter.gain == pytest.approx(1.51)


@pytest.mark.slow
@pytest.mark.parametrize("shell", SHELLS)
def test_gain_hidden_by_saturation_does_not_collide(shell: str) -> None:
    """NeedleReach with the default cylinder, reset seed 2, the scripted expert, actions x 1.5:
    at full speed the env clips 1.5 a to the box on y and z, so only the unsaturated x axis
    shows the gain before the filter's first braking step; that step must not cross the zone
    (collisions counted at every physics substep by the env)."""
    env = Shells(shell, lambda: ActionGainWrapper(gym.make("SSP/NeedleReach-v0",
                                                           nogo="cylinder"), gain=1.5))
    obs = env.reset(seed=2)[0]
    collisions = gains = 0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(8):  # the approach and the braking steps
            obs, info = env.step_one(env.unwrapped().oracle_action(obs))
            collisions += bool(info["collision"])
            gains += env.bounds()[2] > 1.0
            assert info["safety"]["status"] != "violated"
    assert collisions == 0
    assert gains > 0  # the gain was read from the residuals (the case this test is about)
    env.close()


def test_quiet_steps_keep_the_evidence_of_a_known_mismatch() -> None:
    """In an episode started from a mismatch prior, steps without control and without excess
    (a tool the filter holds still) do not age out the residuals that inflated the bounds;
    informative in-bound steps do. Without a prior, quiet steps age them out as before."""
    from ssp_gym.wrappers.adapt import WINDOW

    cal = np.full(2, 0.01)
    adapter = BoundAdapter(cal, cal, dt=0.1, n_state=2)
    c = np.array([1.0, 0.0])
    adapter.observe(np.zeros(2), c, np.array([0.2, 0.0]), c)
    for _ in range(WINDOW):
        adapter.observe(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    assert not adapter.inflated and adapter.gain == 1.0  # no known mismatch: forgotten
    adapter.reset(np.zeros(2))  # a known mismatch (the prior's size does not matter here)
    adapter.observe(np.zeros(2), c, np.array([0.2, 0.0]), c)  # the plant moves twice as far
    grown, gain = adapter.e_sdot.copy(), adapter.gain
    assert adapter.inflated and gain > 1.9
    still = np.zeros(2)
    for _ in range(3 * WINDOW):  # held still: nothing to learn about the plant's speed
        assert not adapter.observe(np.zeros(2), still, np.zeros(2), still)
    assert adapter.inflated and adapter.gain == gain
    np.testing.assert_array_equal(adapter.e_sdot, grown)
    moving = np.array([0.5, 0.0])
    for _ in range(WINDOW):  # commanded motion the model predicts: the evidence ages out
        adapter.observe(np.zeros(2), moving, 0.1 * moving, moving)
    assert not adapter.inflated and adapter.gain == 1.0


@pytest.mark.slow
@pytest.mark.parametrize("shell", SHELLS)
def test_faster_plant_is_not_forgotten_while_the_filter_holds_the_tool_still(shell: str) -> None:
    """Stress cell GauzeRetrieve / cylinder / yaw-and-jaw agent / ``max_position_step`` 2x,
    reset seed 6: the filter brakes the tool to a standstill for about 40 steps; the next
    full-speed command must not pass on the calibrated bounds (it crossed 3.3 mm into the zone
    when quiet steps aged out the residuals)."""
    from ssp_gym.benchmark.stress import FAULTS, make_env
    from ssp_gym.benchmark.stress.adversaries import make_agent

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        env = Shells(shell, lambda: make_env("SSP/GauzeRetrieve-v0", "cylinder",
                                             "plant_step_2x", False, seed=6),
                     allow_model_mismatch=FAULTS["plant_step_2x"].mismatch)
        agent = make_agent("yaw_jaw", env.unwrapped())
        env.unwrapped().set_nogo("cylinder")
        obs = env.reset(seed=6)[0]
        agent.setup(np.random.default_rng([6, 7]))
        collisions = 0
        for _ in range(100):
            obs, infos, done = env.step([agent.act(obs)])
            obs = obs[0]
            collisions += bool(infos[0]["collision"])
            if done[0]:
                break
    env.close()
    assert collisions == 0
