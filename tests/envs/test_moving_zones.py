"""Zones that move: specs, the env's clock, positions, drawing, substep collisions, validation."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.envs.motion import MAX_ZONE_SPEED, LinearMotion, PeriodicMotion
from ssp_gym.envs.zones import approach_spec, zone_from_dict

ZERO = np.zeros(5, dtype=np.float32)


def _reset(env_id: str = "SSP/NeedleReach-v0", seed: int = 3, **kwargs):
    env = gym.make(env_id, **kwargs)
    obs, info = env.reset(seed=seed)
    return env, obs, info


def test_velocity_zone_moves_as_specified_and_zones_version_stays() -> None:
    env, obs, _ = _reset()
    u = env.unwrapped
    try:
        tip = obs["observation"][:3]
        c0 = tip + np.array([0.0, 0.03, 0.0])
        v = np.array([0.004, -0.01, 0.002])
        u.set_nogo({"type": "sphere", "center": c0.tolist(), "radius": 0.004,
                    "velocity": v.tolist()})
        version = u.zones_version
        t0 = u.episode_time
        for k in range(1, 8):
            env.step(ZERO)
            expected = c0 + v * k * u.control_dt
            spec = u.zone_specs()[0]
            np.testing.assert_allclose(spec["center"], expected, atol=1e-12)
            np.testing.assert_allclose(spec["velocity"], v, atol=0)
            np.testing.assert_allclose(u.zones[0].center, expected, atol=1e-12)
            assert u.episode_time == pytest.approx(t0 + k * u.control_dt, abs=1e-12)
        assert u.zones_version == version  # moving by itself never replaces the zones
        motion = u.zone_motion()
        np.testing.assert_allclose(motion["center"][0], expected, atol=1e-12)
        np.testing.assert_allclose(motion["velocity"][0], v)
        np.testing.assert_array_equal(motion["acceleration"], np.zeros((1, 3)))
        # a reset restarts the clock: the zone is back at its spec's centre
        env.reset(seed=3)
        assert u.episode_time == 0.0
        np.testing.assert_allclose(u.zone_specs()[0]["center"], c0, atol=1e-15)
    finally:
        env.close()


def test_still_zone_specs_report_zero_velocity_and_motion_arrays() -> None:
    env, _, _ = _reset(nogo="cylinder")
    try:
        u = env.unwrapped
        spec = u.zone_specs()[0]
        assert spec["velocity"] == [0.0, 0.0, 0.0] and "motion" not in spec
        m = u.zone_motion()
        np.testing.assert_array_equal(m["center"][0], spec["center"])
        np.testing.assert_array_equal(m["velocity"], np.zeros((1, 3)))
        assert m["time"] == 0.0
    finally:
        env.close()


def test_periodic_zone_follows_the_breathing_formula_and_round_trips() -> None:
    env, obs, _ = _reset()
    u = env.unwrapped
    try:
        c0 = obs["observation"][:3] + np.array([0.0, 0.0, -0.03])
        amp, period, phase = np.array([0.0, 0.002, 0.005]), 3.0, 0.4
        u.set_nogo({"type": "sphere", "center": c0.tolist(), "radius": 0.004,
                    "motion": {"amplitude": amp.tolist(), "period": period, "phase": phase}})
        t0 = u.episode_time
        omega = 2 * math.pi / period

        def centre(t: float) -> np.ndarray:
            return c0 + amp * (np.sin(omega * (t - t0) + phase) - math.sin(phase))

        for _ in range(6):
            env.step(ZERO)
        t = u.episode_time
        spec = u.zone_specs()[0]
        np.testing.assert_allclose(spec["center"], centre(t), atol=1e-12)
        np.testing.assert_allclose(spec["velocity"], amp * omega * np.cos(omega * (t - t0) + phase),
                                   atol=1e-12)
        np.testing.assert_allclose(u.zone_motion()["acceleration"][0], amp * omega**2)
        # set_nogo(zone_specs()) keeps the zone on its course
        u.set_nogo(u.zone_specs())
        for _ in range(9):
            env.step(ZERO)
        np.testing.assert_allclose(u.zone_specs()[0]["center"], centre(u.episode_time),
                                   atol=1e-12)
    finally:
        env.close()


def test_drawn_zone_follows_the_moving_zone() -> None:
    env, obs, _ = _reset(render_mode="rgb_array")
    u = env.unwrapped
    try:
        c0 = obs["observation"][:3] + np.array([0.02, 0.0, 0.0])
        u.set_nogo([{"type": "sphere", "center": c0.tolist(), "radius": 0.004,
                     "velocity": [0.0, 0.02, 0.0]},
                    {"type": "cylinder", "center": (c0 + [0, 0, -0.02]).tolist(),
                     "axis": [1.0, 0.0, 0.0], "radius": 0.003, "length": 0.01,
                     "motion": {"amplitude": [0.0, 0.0, 0.004], "period": 2.0}}])
        for _ in range(4):
            env.step(ZERO)
        for body, spec in zip(u._zone_bodies, u.zone_specs()):
            pos, _ = p.getBasePositionAndOrientation(body, physicsClientId=u._client)
            np.testing.assert_allclose(pos, spec["center"], atol=1e-9)
        frame = env.render()
        assert frame.shape == (u.render_height, u.render_width, 3)
    finally:
        env.close()


def test_collision_is_detected_against_the_moving_zone_between_control_steps() -> None:
    # a small sphere sweeping through the tip within one control step: outside at both ends of
    # the step, inside at the substeps in between
    env, obs, info = _reset(physics_substeps=10)
    u = env.unwrapped
    try:
        tip = obs["observation"][:3]
        r = 0.003
        start, end = tip + [0.006, 0.0, 0.0], tip - [0.006, 0.0, 0.0]
        v = (end - start) / u.control_dt
        u.set_nogo({"type": "sphere", "center": start.tolist(), "radius": r,
                    "velocity": v.tolist()})
        obs, _, _, _, info = env.step(ZERO)
        assert info["collision"] and info["cost"] == 1.0
        assert info["safe_margin"] < -0.002  # the sphere passed (nearly) through the tip
        np.testing.assert_allclose(u.zone_specs()[0]["center"], end, atol=1e-12)
        # a still zone at either end of that sweep is no collision
        for centre in (start, end):
            u.set_nogo({"type": "sphere", "center": centre.tolist(), "radius": r})
            _, _, _, _, info = env.step(ZERO)
            assert not info["collision"] and info["safe_margin"] > 0.0
    finally:
        env.close()


def test_moving_zone_episodes_are_deterministic() -> None:
    spec = {"type": "cylinder", "center": [0.0, 0.01, 0.02], "axis": [0, 0, 1], "radius": 0.004,
            "length": 0.02, "motion": {"amplitude": [0.003, 0.0, 0.0], "period": 1.3}}
    runs = []
    for _ in range(2):
        env, _, info = _reset(nogo=spec, seed=5)
        margins = [info["tool_margin"]]
        for k in range(6):
            *_, info = env.step(np.array([0.5, -0.3, 0.2, 0.0, 0.0]) * (-1) ** k)
            margins.append(info["tool_margin"])
        runs.append((margins, env.unwrapped.zone_specs()))
        env.close()
    assert runs[0] == runs[1]


def test_approach_spec_points_the_velocity_at_the_target() -> None:
    spec = approach_spec({"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.01},
                         target=[0.03, 0.04, 0.0], speed=0.025)
    np.testing.assert_allclose(spec["velocity"], [0.015, 0.02, 0.0])
    zone = zone_from_dict(spec)
    assert isinstance(zone.motion, LinearMotion)
    with pytest.raises(ValueError, match="target"):
        approach_spec(spec, target=[0.0, 0.0, 0.0], speed=0.01)
    with pytest.raises(ValueError, match="speed"):
        approach_spec(spec, target=[1.0, 0.0, 0.0], speed=-0.01)


def test_still_specs_are_still_zones() -> None:
    base = {"type": "sphere", "center": [0.0, 0.0, 0.0], "radius": 0.01}
    assert zone_from_dict({**base, "velocity": [0, 0, 0]}).motion is None
    assert zone_from_dict({**base, "motion": {"amplitude": [0, 0, 0], "period": 1.0}}).motion \
        is None
    periodic = zone_from_dict({**base, "motion": {"amplitude": [0, 0, 0.01], "period": 2.0}})
    assert isinstance(periodic.motion, PeriodicMotion) and periodic.motion.phase == 0.0
    # zone_specs() form: a periodic spec with its own velocity at the start is accepted
    spec = periodic.moved(0.3).to_dict()
    assert set(spec) == {"type", "center", "radius", "velocity", "motion"}
    again = zone_from_dict(spec).moved(0.2)
    np.testing.assert_allclose(again.center, periodic.center_at(0.5), atol=1e-15)


@pytest.mark.parametrize("extra, error, match", [
    ({"velocity": [0.01, 0.0]}, ValueError, "velocity' must have 3 entries"),
    ({"velocity": [0.01, float("nan"), 0.0]}, ValueError, "finite"),
    ({"velocity": "fast"}, TypeError, "velocity"),
    ({"velocity": [2.0, 0.0, 0.0]}, ValueError, "metres per second"),
    ({"motion": [0.01, 0.0, 0.0]}, TypeError, "'motion' must be a dict"),
    ({"motion": {"amplitude": [0, 0, 0.01]}}, ValueError, "missing \\['period'\\]"),
    ({"motion": {"amplitude": [0, 0, 0.01], "period": 0.0}}, ValueError, "period"),
    ({"motion": {"amplitude": [0, 0, 0.01], "period": -2.0}}, ValueError, "period"),
    ({"motion": {"amplitude": [0, 0, 0.01], "period": True}}, TypeError, "period"),
    ({"motion": {"amplitude": [0, 0, 0.5], "period": 3.0}}, ValueError, "amplitude"),
    ({"motion": {"amplitude": [0, 0, 0.05], "period": 0.1}}, ValueError, "m/s"),
    ({"motion": {"amplitude": [0, 0, 0.01], "period": 3.0, "freq": 1}}, ValueError,
     "unknown keys \\['freq'\\]"),
    ({"motion": {"amplitude": [0, 0, 0.01], "period": 3.0, "phase": float("inf")}}, ValueError,
     "phase"),
    ({"velocity": [0.0, 0.0, 0.01], "motion": {"amplitude": [0, 0, 0.01], "period": 3.0}},
     ValueError, "both 'velocity'"),
    ({"speed": 0.01}, ValueError, "unknown keys \\['speed'\\]"),
])
def test_bad_motion_specs_raise_precisely(extra: dict, error: type, match: str) -> None:
    for base in ({"type": "sphere", "center": [0, 0, 0.03], "radius": 0.01},
                 {"type": "cylinder", "center": [0, 0, 0.03], "axis": [0, 0, 1], "radius": 0.01,
                  "length": 0.02}):
        with pytest.raises(error, match=match):
            zone_from_dict({**base, **extra})
    # the env refuses it before a simulator exists, and set_nogo leaves the zones unchanged
    with pytest.raises(error, match=match):
        gym.make("SSP/NeedleReach-v0", nogo={**base, **extra})
    env, _, _ = _reset(nogo="sphere")
    try:
        before, version = env.unwrapped.zone_specs(), env.unwrapped.zones_version
        with pytest.raises(error, match=match):
            env.unwrapped.set_nogo([{**base, **extra}])
        assert env.unwrapped.zone_specs() == before and env.unwrapped.zones_version == version
    finally:
        env.close()


def test_speed_limit_is_the_documented_one() -> None:
    ok = {"type": "sphere", "center": [0, 0, 0], "radius": 0.01,
          "velocity": [MAX_ZONE_SPEED * 0.999, 0.0, 0.0]}
    assert zone_from_dict(ok).moves


def test_two_arm_env_moves_zones_and_checks_both_arms_at_substeps() -> None:
    env = gym.make("SSP/NeedleRegrasp-v0")
    try:
        env.reset(seed=2)
        u = env.unwrapped
        tip2 = u.tool_points()[1, 2]
        start, end = tip2 + [0.006, 0.0, 0.0], tip2 - [0.006, 0.0, 0.0]
        v = (end - start) / u.control_dt
        u.set_nogo({"type": "sphere", "center": start.tolist(), "radius": 0.003,
                    "velocity": v.tolist()})
        _, _, _, _, info = env.step(np.zeros(10))
        assert info["zone_collision"] and info["collision"]
        np.testing.assert_allclose(u.zone_specs()[0]["center"], end, atol=1e-12)
        assert u.zone_motion()["time"] == pytest.approx(u.control_dt)
    finally:
        env.close()
