"""The safety wrappers on a point-mass env that is not an SSP env (exact, known dynamics)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from ssp_gym.safety import Sphere, TaskSpaceBarrier
from ssp_gym.safety.filter import SafetyFilter
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper

CENTER = np.array([0.5, 0.0, 0.0])
RADIUS = 0.2


class PointMass3D(gym.Env):
    """``xdot = a`` in 3-D, action held for ``dt`` and integrated in 20 substeps; the info reports
    a collision with a sphere at any substep (ground truth)."""

    def __init__(self, start=(0.0, 0.0, 0.0), substeps: int = 20):
        self.observation_space = gym.spaces.Box(-10, 10, (3,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)
        self.control_dt = 0.1
        self.substeps = substeps
        self.start = np.asarray(start, dtype=np.float64)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.start + self.np_random.uniform(-0.05, 0.05, 3)
        return self.x.copy(), {}

    def step(self, action):
        a = np.clip(action, -1, 1)
        collision = False
        h = self.control_dt / self.substeps
        for _ in range(self.substeps):
            self.x = self.x + h * a
            collision |= bool(np.linalg.norm(self.x - CENTER) < RADIUS)
        return self.x.copy(), 0.0, False, False, {"collision": collision}


def make(**kw) -> SafetyFilterWrapper:
    kw.setdefault("gamma", 5.0)  # gamma * dt < 1: strictly inside the safe set (module doc)
    return SafetyFilterWrapper(
        PointMass3D(),
        dynamics=SingleIntegrator(3),
        barriers=[Sphere(CENTER, RADIUS)],
        state_fn=lambda obs: obs,
        action_indices=[0, 1, 2],
        **kw,
    )


def test_point_mass_never_enters_zone() -> None:
    env = make(escape_deadlock=False)
    for seed in range(20):
        obs, _ = env.reset(seed=seed)
        for _ in range(30):
            to_goal = np.array([1.0, 0.0, 0.0]) - obs  # straight through the sphere
            obs, _, _, _, info = env.step(np.clip(to_goal * 5, -1, 1))
            assert not info["collision"]
        assert obs[0] < CENTER[0]  # it was really held back, not teleported past
    stats_env = make(escape_deadlock=False)
    stats_env.reset(seed=0)
    info = {}
    intervened = []
    for _ in range(10):
        *_, info = stats_env.step(np.array([1.0, 0.0, 0.0]))
        intervened.append(info["safety"]["intervened"])
    assert not intervened[0] and any(intervened)
    assert info["safety"]["min_spatial_barrier"] >= 0


def test_deadlock_escape_goes_around_without_collision() -> None:
    env = make()
    for seed in range(10):
        obs, _ = env.reset(seed=seed)
        escaped = False
        for _ in range(60):
            to_goal = np.array([1.0, 0.0, 0.0]) - obs
            obs, _, _, _, info = env.step(np.clip(to_goal * 5, -1, 1))
            assert not info["collision"]
            escaped |= info["safety"]["deadlock_escape"]
        assert escaped
        assert np.linalg.norm(obs - [1.0, 0.0, 0.0]) < 0.05  # reached the goal behind the zone


def test_unfiltered_point_mass_collides() -> None:
    env = PointMass3D()
    env.reset(seed=0)
    hits = [env.step(np.array([1.0, 0.0, 0.0]))[4]["collision"] for _ in range(10)]
    assert any(hits)


def test_far_zone_no_intervention() -> None:
    env = SafetyFilterWrapper(
        PointMass3D(), dynamics=SingleIntegrator(3), barriers=[Sphere([5.0, 5.0, 5.0], 0.1)],
        state_fn=lambda o: o, action_indices=[0, 1, 2],
    )
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 3)
        _, _, _, _, info = env.step(a)
        np.testing.assert_allclose(info["safety"]["action"], a, atol=1e-9)
        assert not info["safety"]["intervened"]


def test_joint_qp_equals_single_qp_in_both_orders() -> None:
    demos = np.stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)], axis=1)
    kw = dict(dynamics=SingleIntegrator(3), state_fn=lambda o: o, action_indices=[0, 1, 2])
    spatial = [Sphere(CENTER, RADIUS)]
    no_escape = dict(escape_deadlock=False)

    def stack(order: str):
        base = PointMass3D()
        if order == "spatial_inside":
            inner = SafetyFilterWrapper(base, barriers=spatial, **kw, **no_escape)
            return TaskSpaceWrapper(inner, demonstrations=demos, radius=0.5, scale=[1, 1, 1],
                                    frame="absolute", **kw)
        inner = TaskSpaceWrapper(base, demonstrations=demos, radius=0.5, scale=[1, 1, 1],
                                 frame="absolute", **kw)
        return SafetyFilterWrapper(inner, barriers=spatial, **kw, **no_escape)

    a_env, b_env = stack("spatial_inside"), stack("task_inside")
    reference = SafetyFilter(
        spatial + [TaskSpaceBarrier(demos, 0.5, scale=[1, 1, 1])],
        -np.ones(3), np.ones(3), gamma=10.0, n_state=3,
    )
    model = SingleIntegrator(3)
    rng = np.random.default_rng(1)
    oa, _ = a_env.reset(seed=3)
    ob, _ = b_env.reset(seed=3)
    assert len(a_env.safety_filter.barriers) == 2
    for _ in range(15):
        a = np.clip(np.array([1.0, 0.6, -0.3]) + 0.2 * rng.standard_normal(3), -1, 1)
        expect = reference.filter(oa, a, model).action
        oa, _, _, _, ia = a_env.step(a)
        ob, _, _, _, ib = b_env.step(a)
        np.testing.assert_allclose(ia["safety"]["action"], expect, atol=1e-6)
        np.testing.assert_allclose(ib["safety"]["action"], expect, atol=1e-6)
        np.testing.assert_allclose(oa, ob, atol=1e-9)
        assert "safety" in ia and len(ia["safety"]["barrier_values"]) == 2


@pytest.mark.parametrize("bad", [np.array([np.nan, 0, 0]), np.zeros(2), np.zeros((3, 1))])
def test_bad_actions_raise(bad) -> None:
    env = make()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(bad)


def test_bad_action_brake_mode_is_flagged() -> None:
    env = make(invalid_action="brake")
    obs, _ = env.reset(seed=0)
    obs2, _, _, _, info = env.step(np.array([np.nan, 0.0, 0.0]))
    assert info["safety"]["fallback"] == "invalid_action"
    np.testing.assert_allclose(info["safety"]["action"], 0.0)
    np.testing.assert_allclose(obs2, obs)


def test_start_inside_zone() -> None:
    inside = SafetyFilterWrapper(
        PointMass3D(start=CENTER), dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
        state_fn=lambda o: o, action_indices=[0, 1, 2],
    )
    with pytest.raises(ValueError, match="starts inside a no-go zone"):
        inside.reset(seed=0)


def test_nothing_to_enforce() -> None:
    with pytest.raises(ValueError, match="nothing to enforce|needs something to enforce"):
        SafetyFilterWrapper(PointMass3D(), dynamics=SingleIntegrator(3),
                            state_fn=lambda o: o, action_indices=[0, 1, 2])


def test_bad_model_selection() -> None:
    env = SafetyFilterWrapper(
        PointMass3D(), dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
        state_fn=lambda o: o, action_indices=[0, 1],
    )
    with pytest.raises(ValueError, match="action_indices"):
        env.reset(seed=0)


def test_episode_statistics() -> None:
    env = SafetyFilterWrapper(
        gym.wrappers.TimeLimit(PointMass3D(), max_episode_steps=12),
        dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
        state_fn=lambda o: o, action_indices=[0, 1, 2],
    )
    env.reset(seed=0)
    info = {}
    for _ in range(12):
        *_, info = env.step(np.array([1.0, 0.0, 0.0]))
    ep = info["safety_episode"]
    assert ep["steps"] == 12 and ep["collisions"] == 0
    assert 0 < ep["interventions"] <= 12
    assert ep["max_correction"] >= ep["mean_correction"] > 0
    assert ep["min_barrier"] >= 0


def test_halfspace_fast_path_matches_generic() -> None:
    from ssp_gym.safety import HalfSpace

    wall = HalfSpace([0.0, 0.0, 2.0], [0.0, 0.0, 0.01])
    rng = np.random.default_rng(0)
    for x in rng.uniform(-0.1, 0.1, (20, 3)):
        v, g, h = wall.point_all(x)
        v2, g2, h2 = wall.local_all(x[None])
        assert v == pytest.approx(x[2] - 0.01, abs=1e-15) and v == pytest.approx(v2[0])
        np.testing.assert_allclose(g, g2[0])
        np.testing.assert_allclose(h, h2[0])


@pytest.mark.parametrize("jit", [False, True])
def test_stacked_halfspaces_and_spheres_equal_batched_rows(jit, monkeypatch) -> None:
    """The filter evaluates the workspace walls and the shifted zone spheres of an SSP env in
    two stacked passes (Barrier.stack), or the spheres in one compiled call (``jit``); its rows
    must equal the one-barrier-at-a-time path."""
    from ssp_gym import kernels
    from ssp_gym.safety import HalfSpace

    if jit and not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(kernels, "JIT_ENABLED", jit)
    from ssp_gym.wrappers.zones import workspace_barriers

    rng = np.random.default_rng(2)
    walls = workspace_barriers([-0.1, -0.1, -0.05], [0.1, 0.1, 0.15])
    spheres = [Sphere(rng.uniform(-0.05, 0.05, 3), 0.02 + 0.002 * k) for k in range(5)]
    extra = HalfSpace(rng.normal(size=3), [0.0, 0.0, 0.0])
    bars = spheres + walls + [extra]
    filt = SafetyFilter(bars, -np.ones(3), np.ones(3), gamma=10.0, e_sdot=1e-3 * np.ones(3),
                        e_s=1e-4 * np.ones(3))
    plan = filt.point_evaluator.plan()
    assert (plan["groups"], plan["jit_groups"]) == ((1, 1) if jit else (2, 0))
    assert not plan["single"] and not plan["float_groups"]
    model = SingleIntegrator(3)
    for _ in range(50):
        s = rng.uniform(-0.09, 0.09, 3)
        a_des = rng.uniform(-1, 1, 3)
        one = filt.filter(s, a_des, model)
        f, g, df, dg = model.fg_jacobian(s[None])
        gm, h, b = filt.rows(s[None], f, g, df, dg)
        norm = np.maximum(np.linalg.norm(gm[0], axis=1), 1e-9)
        np.testing.assert_allclose(one.barrier_values, b[0], rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(
            one.residual, (gm[0] / norm[:, None]) @ one.action - h[0] / norm, atol=1e-9
        )
