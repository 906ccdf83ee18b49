"""The tool points above the wrist move with the shaft's tilt and the yaw: their barriers must
hold over the whole workspace (ground truth: the env's collision check at physics substeps)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401
from ssp_gym.envs import kinematics as kin
from ssp_gym.envs.psm_env import RCM, WORKSPACE_HIGH, WORKSPACE_LOW
from ssp_gym.envs.zones import CylinderZone, SphereZone
from ssp_gym.policies import CLFPolicy
from ssp_gym.safety import Cylinder, Sphere
from ssp_gym.wrappers import SafetyFilterWrapper, ShaftPointBarrier, tool_point_barriers


@pytest.fixture(scope="module")
def geometry():
    env = gym.make("SSP/PegTransfer-v0")
    geo = env.unwrapped.tool_point_geometry(pad=0.0)
    env.close()
    return geo


def test_geometry_balls_hold_every_tool_point(geometry) -> None:
    rng = np.random.default_rng(0)
    worst = np.full(5, -np.inf)
    for _ in range(5000):
        tip = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
        q = kin.inverse_kinematics(tip - RCM, rng.uniform(-np.pi, np.pi))
        o5, o6, t = kin.tool_points_base(q) + RCM
        pts = np.array([o5, o6, t, 0.5 * (o5 + o6), 0.5 * (o6 + t)])
        v = geometry["pivot"] - tip
        phi = tip + geometry["base"] + geometry["lever"][:, None] * (
            np.array([0.0, 0.0, 1.0]) + v / np.linalg.norm(v)) / 2
        worst = np.maximum(worst, np.linalg.norm(pts - phi, axis=1) - geometry["radius"])
    assert np.all(worst <= 1e-12), worst
    assert worst[0] > -0.2e-3  # and the bound is tight (within 0.2 mm) for the wrist-pitch point
    # a single pose's offsets do not bound the wrist-pitch point: the yaw alone moves it mm
    assert geometry["radius"][0] > 2e-3


@pytest.mark.parametrize("inner", [Sphere([0.01, -0.02, 0.03], 0.012),
                                   Cylinder([0.0, 0.01, 0.02], [0.2, -0.3, 0.93], 0.01, 0.05)])
def test_shaft_barrier_derivatives(inner) -> None:
    bar = ShaftPointBarrier(inner, [0.0, 0.0, 0.0102], 0.0091, [0.0, 0.0, 0.19])
    rng = np.random.default_rng(1)
    x = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH, size=(40, 3))
    v, g, h = bar.local_all(x)
    v2, g2 = bar.local_value_gradient(x)
    np.testing.assert_allclose(v, v2)
    np.testing.assert_allclose(g, g2, atol=1e-12)
    eps = 1e-6
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = eps
        vp, gp = bar.local_value_gradient(x + dx)
        vm, gm = bar.local_value_gradient(x - dx)
        np.testing.assert_allclose((vp - vm) / (2 * eps), g[:, j], rtol=1e-5, atol=1e-9)
        np.testing.assert_allclose((gp - gm) / (2 * eps), h[:, :, j], rtol=1e-4, atol=1e-6)
    for i in range(5):
        pv, pg, ph = bar.point_all(x[i])
        assert pv == pytest.approx(v[i])
        np.testing.assert_allclose(pg, g[i], atol=1e-12)
        np.testing.assert_allclose(ph, h[i], atol=1e-9)
    assert bar.value(x[0]) == pytest.approx(inner.value(
        x[0] + bar.base + bar._k * (np.array([0, 0, 1.0]) + (bar.pivot - x[0]) / np.linalg.norm(
            bar.pivot - x[0]))))


@pytest.mark.slow
def test_tool_point_barriers_cover_the_true_points(geometry) -> None:
    """Wherever the barrier of a point is >= 0, the true point is outside the zone."""
    env = gym.make("SSP/PegTransfer-v0")
    zones = [SphereZone(np.array([0.0, 0.0, 0.03]), 0.012),
             CylinderZone(np.array([0.01, 0.0, 0.03]), np.array([0.0, 0.3, 1.0]), 0.01, 0.04)]
    bars = tool_point_barriers(zones, env.unwrapped.tool_point_geometry(), margin=0.0)
    env.close()
    assert len(bars) == 10 and sum(isinstance(b, ShaftPointBarrier) for b in bars) == 4
    rng = np.random.default_rng(2)
    checked = 0
    for _ in range(3000):
        tip = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH)
        q = kin.inverse_kinematics(tip - RCM, rng.uniform(-np.pi, np.pi))
        o5, o6, t = kin.tool_points_base(q) + RCM
        pts = np.array([o5, o6, t, 0.5 * (o5 + o6), 0.5 * (o6 + t)])
        for z, zone in enumerate(zones):
            for k in range(5):
                if bars[5 * z + k].value(tip) >= 0:
                    checked += 1
                    assert zone.signed_distance(pts[k][None])[0] >= -1e-12
    assert checked > 10_000


@pytest.mark.slow
@pytest.mark.parametrize("shell", SHELLS)
def test_clf_under_the_filter_never_collides(shell: str) -> None:
    """The case that found the bug (PegTransfer, cylinder, reset seed 10002: the wrist-pitch point
    entered the zone while offsets read at the start pose said it was 1 mm out), and more."""
    for task, shape, seeds in [("SSP/PegTransfer-v0", "cylinder", range(10000, 10006)),
                               ("SSP/NeedlePick-v0", "cylinder", range(10000, 10003)),
                               ("SSP/GauzeRetrieve-v0", "sphere", range(10000, 10003))]:
        env = Shells(shell, lambda task=task, shape=shape: gym.make(task, nogo=shape))
        policy = CLFPolicy(env.sub_env())
        for seed in seeds:
            obs = env.reset(seed=seed)[0]
            for t in range(100):
                action, _ = policy.predict(obs, episode_start=np.array([t == 0]))
                obs, infos, done = env.step([action])
                obs, info = obs[0], infos[0]
                assert not info["collision"], (task, shape, seed, t, info["tool_margin"])
                if done[0]:
                    break
        env.close()


@pytest.mark.parametrize("inner", [Sphere([0.01, -0.02, 0.03], 0.012),
                                   Cylinder([0.0, 0.01, 0.02], [0.2, -0.3, 0.93], 0.01, 0.05)])
def test_shaft_barrier_point_all_equals_batched(inner) -> None:
    """The single-point hot path (Python floats) equals the batched derivatives everywhere in
    the workspace, also with a horizontal base offset."""
    bar = ShaftPointBarrier(inner, [0.001, -0.002, 0.0102], 0.0091, [0.0, 0.0, 0.19])
    rng = np.random.default_rng(7)
    x = rng.uniform(WORKSPACE_LOW, WORKSPACE_HIGH, size=(300, 3))
    v, g, h = bar.local_all(x)
    for i in range(len(x)):
        pv, pg, ph = bar.point_all(x[i])
        assert pv == pytest.approx(v[i], rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(pg, g[i], rtol=1e-10, atol=1e-13)
        np.testing.assert_allclose(ph, h[i], rtol=1e-9, atol=1e-9 * max(1.0, np.abs(h[i]).max()))


def test_clf_follower_under_the_filter_reaches_the_goal() -> None:
    """NeedleReach, cylinder, reset seed 10002: proxsuite once reported the CLF-QP infeasible
    near the tray floor and the follower stopped 9 mm short (zero action); its exact dual
    fallback now carries it to the goal."""
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="cylinder"))
    policy = CLFPolicy(env)
    obs, _ = env.reset(seed=10002)
    for t in range(100):
        action, _ = policy.predict(obs, episode_start=np.array([t == 0]))
        obs, _, _, _, info = env.step(action)
        assert not info["collision"]
    assert info["is_success"]
    env.close()


@pytest.mark.parametrize("jit", [False, True])
def test_float_group_evaluation_equals_point_all(jit, monkeypatch) -> None:
    """Cylinders and shaft points evaluated together in Python floats (PointEvaluator's float
    group), or in one compiled call (``jit``), write exactly the numbers their point_all gives
    one by one."""
    from ssp_gym import kernels
    from ssp_gym.safety.point_eval import PointEvaluator

    if jit and not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(kernels, "JIT_ENABLED", jit)

    rng = np.random.default_rng(0)
    cyl = [Cylinder(rng.uniform(-0.02, 0.02, 3), rng.normal(size=3), 0.01 + 0.002 * k, 0.03)
           for k in range(3)]
    shafts = [ShaftPointBarrier(cyl[k], [0.0, 0.0, 0.004 * k], 0.01, [0.0, 0.0, 0.2])
              for k in range(2)]
    bars = cyl + shafts
    points = PointEvaluator(bars)
    assert points.plan() == {"groups": 0, "float_groups": int(not jit), "jit_groups": int(jit),
                             "shared": 0, "single": 0}
    for _ in range(20):
        s = rng.uniform(-0.05, 0.05, 3)
        points.evaluate(s, s.tobytes())
        b, grad, hess, _ = points.buffers(3)
        for i, bar in enumerate(bars):
            v, g, h = bar.point_all(s)
            assert b[i] == v and np.array_equal(grad[i], g) and np.array_equal(hess[i], h)
