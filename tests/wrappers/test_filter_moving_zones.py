"""Safety filter and moving zones on the PSM: declared velocities, breathing, set_nogo motion
(the velocity estimator), counted at physics substeps; the follower and estimator themselves."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.envs.psm_env import WORKSPACE_HIGH, WORKSPACE_LOW
from ssp_gym.envs.zones import approach_spec
from ssp_gym.safety import Cylinder, Sphere
from ssp_gym.wrappers import SafetyFilterWrapper
from ssp_gym.wrappers.moving_zones import EXPIRY_FACTOR, ZoneVelocityEstimator
from ssp_gym.wrappers.spatial_rows import spatial_barriers
from ssp_gym.wrappers.tool_points import ShaftPointBarrier

ZERO = np.zeros(5)
DT = 0.1


def _zone_beside(tip: np.ndarray, shape: str, gap: float) -> tuple[dict, np.ndarray]:
    """A zone ``gap`` metres from the tip on the side away from the workspace's centre (so the
    tool has room to back away from it), and the unit direction from the zone to the tool."""
    d = 0.5 * (WORKSPACE_LOW + WORKSPACE_HIGH) - tip
    d /= np.linalg.norm(d)
    if shape == "sphere":
        r = 0.008
        return {"type": "sphere", "center": (tip - d * (r + gap)).tolist(), "radius": r}, d
    axis = np.cross(d, [0.0, 0.0, 1.0])
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-6 else np.array([1.0, 0, 0])
    r = 0.005
    return {"type": "cylinder", "center": (tip - d * (r + gap)).tolist(), "axis": axis.tolist(),
            "radius": r, "length": 0.03}, d


def _run(env: gym.Env, steps: int, action=None, between=None) -> tuple[int, dict, dict]:
    """Steps with ``action(obs)`` (default: hold still), ``between(k)`` after each; the substep
    collisions, the status counts and the last info."""
    obs = env.unwrapped._get_obs()
    hits, status = 0, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for k in range(steps):
            obs, _, _, _, info = env.step(ZERO if action is None else action(obs))
            hits += int(info["collision"])
            st = info["safety"]["status"]
            status[st] = status.get(st, 0) + 1
            if between is not None:
                between(k)
    return hits, status, info


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_zone_closing_in_on_a_still_tool_never_collides(shape: str) -> None:
    # 2.5 mm per control step towards the tool (half its top speed), for 3 cm
    for seed in range(3):
        env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo=shape))
        obs, _ = env.reset(seed=seed)
        tip = obs["observation"][:3].copy()
        spec, d = _zone_beside(tip, shape, gap=0.006)
        env.unwrapped.set_nogo(approach_spec(spec, tip, 0.025))
        hits, status, info = _run(env, 12)
        swept = (np.asarray(env.unwrapped.zone_specs()[0]["center"]) - tip) @ d
        env.close()
        assert swept > 0.01  # the zone's centre went 1 cm past where the tool started ...
        assert hits == 0, (shape, seed, status)  # ... and never touched the tool
        assert status.get("violated", 0) == 0


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_breathing_zone_on_the_route_and_the_scripted_expert(shape: str) -> None:
    # +-5 mm, 3 s period, the default zone blocking the expert's straight route
    successes = 0
    for seed in range(2):
        env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo=shape))
        env.reset(seed=seed)
        spec = env.unwrapped.zone_specs()[0]
        spec.pop("velocity")
        spec["motion"] = {"amplitude": [0.0, 0.0, 0.005], "period": 3.0}
        env.unwrapped.set_nogo([spec])
        env.reset(seed=seed)
        base = env.unwrapped
        hits, status, info = _run(env, 60, action=base.oracle_action)
        env.close()
        assert hits == 0, (shape, seed, status)
        successes += bool(info["is_success"])
    assert successes >= 1


@pytest.mark.parametrize("shape", ["sphere", "cylinder"])
def test_zone_moved_by_set_nogo_every_step_is_estimated(shape: str) -> None:
    # 2 mm per step towards the tool, each new position given to set_nogo without a velocity
    for seed in range(2):
        env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo=shape))
        obs, _ = env.reset(seed=seed)
        tip = obs["observation"][:3].copy()
        spec, d = _zone_beside(tip, shape, gap=0.010)
        base = env.unwrapped
        base.set_nogo(spec)
        centre = np.asarray(spec["center"])

        def move(k: int, spec=spec, centre=centre, d=d, base=base) -> None:
            spec["center"] = (centre + 0.002 * (k + 1) * d).tolist()
            base.set_nogo([spec])

        hits, status, _ = _run(env, 14, between=move)
        env.close()
        assert hits == 0, (shape, seed, status)


def test_follower_keeps_the_rows_on_the_moving_zones() -> None:
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="cylinder"))
    obs, _ = env.reset(seed=1)
    base = env.unwrapped
    tip = obs["observation"][:3]
    base.set_nogo([
        {"type": "sphere", "center": (tip + [0.03, 0.0, 0.0]).tolist(), "radius": 0.006,
         "velocity": [-0.01, 0.004, 0.0]},
        {"type": "cylinder", "center": (tip + [0.0, -0.03, 0.0]).tolist(), "axis": [0, 0, 1],
         "radius": 0.004, "length": 0.02,
         "motion": {"amplitude": [0.0, 0.004, 0.002], "period": 2.0, "phase": 0.5}},
        {"type": "sphere", "center": (tip + [0.0, 0.03, -0.02]).tolist(), "radius": 0.005}])
    _run(env, 1)  # the filter is rebuilt for the new zones ...
    first = env.safety_filter
    _run(env, 5, action=lambda o: np.array([0.3, -0.2, 0.1, 0.0, 0.0]))
    filt = env.safety_filter
    assert filt is first  # ... and not again while they move
    s = env.unwrapped._get_obs()["observation"][:3]
    want = spatial_barriers(base.zone_specs(), geometry=base.tool_point_geometry(),
                            workspace=(base.workspace_low, base.workspace_high), margin=0.001)
    np.testing.assert_allclose(filt.barrier_values(s), [float(b.value(s)) for b in want],
                               rtol=0, atol=1e-12)
    # the moving rows carry their zones' velocities, the still zone's rows are not moving
    motion = filt.motion
    zones = [filt.barriers[r].zone_index for r in motion.rows.tolist()]
    assert set(zones) == {0, 1}
    m = base.zone_motion()
    for p, z in enumerate(zones):
        np.testing.assert_allclose(motion.velocity[p], m["velocity"][z])
        assert np.all(motion.velocity_error[p] == 0.5 * DT * m["acceleration"][z])
    env.close()


def test_still_zones_have_no_motion_rows() -> None:
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
    env.reset(seed=0)
    _run(env, 3)
    assert env.safety_filter.motion is None and not env.zone_follower.live
    env.close()


def test_shaft_point_center_gradient_matches_finite_differences() -> None:
    for inner in (Sphere([0.01, 0.02, 0.03], 0.01), Cylinder([0.0, 0.01, 0.03], [1, 0, 1],
                                                              0.005, 0.02)):
        bar = ShaftPointBarrier(inner, base=[0, 0, 0.0102], lever=0.0091, pivot=[0, 0, 0.19])
        x = np.array([0.02, -0.01, 0.02])
        dc = bar.center_gradient(x, bar.gradient(x))
        c0, eps = np.array(inner.center), 1e-7
        numeric = []
        for e in np.eye(3):
            inner.set_zone_center(c0 + eps * e)
            plus = float(bar.value(x))
            inner.set_zone_center(c0 - eps * e)
            minus = float(bar.value(x))
            numeric.append((plus - minus) / (2 * eps))
        inner.set_zone_center(c0)
        np.testing.assert_allclose(dc, numeric, rtol=1e-5, atol=1e-9)


def _sphere(center, radius=0.01) -> dict:
    return {"type": "sphere", "center": list(center), "radius": radius}


def test_estimator_matches_by_index_then_by_nearest_same_shape() -> None:
    est = ZoneVelocityEstimator()
    a, b = _sphere([0.0, 0.0, 0.0]), _sphere([0.05, 0.0, 0.0], 0.02)
    est.observe([a, b], 0.0)
    # the list order changes: b is found by shape, a by index's failure then nearest
    out = est.observe([_sphere([0.05, 0.002, 0.0], 0.02), _sphere([0.001, 0.0, 0.0])], 0.1)
    np.testing.assert_allclose(out[0][0], [0.0, 0.02, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[1][0], [0.01, 0.0, 0.0], atol=1e-12)
    # a zone of another size is a new zone (no estimate), as is a relocation
    out = est.observe([_sphere([0.05, 0.004, 0.0], 0.03), _sphere([0.001, 0.09, 0.0])], 0.2)
    assert out == [None, None]


def test_estimator_bound_and_expiry() -> None:
    est = ZoneVelocityEstimator()
    steps = [0.0, 0.002, 0.004, 0.006, 0.009, 0.012]  # 2 mm/step, then 3 mm/step
    for k, x in enumerate(steps):
        out = est.observe([_sphere([x, 0.0, 0.0])], 0.1 * k)
    v, e = out[0]
    assert v[0] == pytest.approx(0.03)
    assert e[0] == pytest.approx(0.01)  # the 2 -> 3 mm/step change is still in the window
    assert not est.expire(0.5 + EXPIRY_FACTOR * 0.1 - 1e-6)
    assert est.expire(0.5 + EXPIRY_FACTOR * 0.1 + 1e-6) and not est.active
    assert est.estimates() == [None]


_MOVING = [
    {"type": "sphere", "center": [0.0, 0.02, 0.03], "radius": 0.006,
     "motion": {"amplitude": [0.012, 0.0, 0.004], "period": 2.0}},
    {"type": "cylinder", "center": [0.02, -0.02, 0.02], "axis": [0, 0, 1], "radius": 0.004,
     "length": 0.03, "velocity": [-0.01, 0.005, 0.0]},
]


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_batched_filter_follows_moving_zones_as_the_per_env_wrapper(mode: str) -> None:
    from functools import partial

    from ssp_gym.wrappers.vector import VectorSafetyFilter

    kw = {"num_envs": 2, "vectorization_mode": "sync", "vector_kwargs": {"autoreset_mode": mode},
          "nogo": _MOVING, "max_episode_steps": 10}
    plain = {"escape_deadlock": False, "adapt_bounds": False}
    ref = gym.make_vec("SSP/NeedleReach-v0", wrappers=[partial(SafetyFilterWrapper, **plain)],
                       **kw)
    envs = VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", **kw), **plain)
    try:
        ref.reset(seed=4)
        obs, _ = envs.reset(seed=4)
        worst, hits, moving = 0.0, 0, 0
        for _ in range(25):
            act = np.zeros((2, 5))
            for i, zones in enumerate(envs.get_attr("zones")):
                d = zones[0].center - obs["observation"][i, :3]  # at the breathing sphere
                act[i, :3] = d / (np.abs(d).max() + 1e-12)
            _, _, _, _, info_r = ref.step(act)
            obs, _, _, _, info = envs.step(act)
            live = info["safety"]["status"] != "autoreset"
            hits += int(np.sum(info["collision"][live]))
            if "safety" in info_r and live.any():
                m = info_r["_safety"] & live
                worst = max(worst, float(np.abs(info_r["safety"]["action"][m]
                                                - info["safety"]["action"][m]).max()))
            moving += envs.safety_filter.single.motion is not None
        assert hits == 0
        assert worst < 1e-6, worst
        assert moving >= 20  # the rows carried the zones' motion
    finally:
        ref.close()
        envs.close()


def test_batched_filter_estimates_zones_moved_by_set_nogo() -> None:
    from ssp_gym.wrappers.vector import VectorSafetyFilter

    envs = VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", num_envs=2,
                                           vectorization_mode="sync", nogo="sphere"))
    try:
        obs, _ = envs.reset(seed=0)
        subs = [e.unwrapped for e in envs.unwrapped.envs]
        specs, dirs = [], []
        for i, base in enumerate(subs):
            tip = obs["observation"][i, :3].copy()
            spec, d = _zone_beside(tip, "sphere", gap=0.010)
            spec = {k: v for k, v in spec.items() if k != "velocity"}
            base.set_nogo(spec)
            specs.append(spec)
            dirs.append(d)
        hits = 0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for _ in range(14):
                _, _, _, _, info = envs.step(np.zeros((2, 5)))
                hits += int(np.sum(info["collision"]))
                for base, spec, d in zip(subs, specs, dirs):
                    spec["center"] = (np.asarray(spec["center"]) + 0.002 * d).tolist()
                    base.set_nogo([spec])
        assert hits == 0
        motion = envs.safety_filter.single.motion
        assert motion is not None and motion.per_system
        np.testing.assert_allclose(np.abs(motion.velocity).max(axis=(1, 2)), 0.02 * np.abs(
            np.asarray(dirs)).max(axis=1), rtol=1e-6)
    finally:
        envs.close()


def test_drift_box_with_a_moving_zone_is_refused_clearly() -> None:
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo={
        "type": "sphere", "center": [0.0, 0.0, 0.02], "radius": 0.005,
        "velocity": [0.0, 0.01, 0.0]}), sampled_data="drift_box", gamma=5.0)
    with pytest.raises(ValueError, match="drift box"):
        env.reset(seed=0)
    env.close()
