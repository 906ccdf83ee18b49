"""The safety wrappers on a point-mass env that is not an SSP env (exact, known dynamics)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from shells import SHELLS, Shells

from ssp_gym.safety import Sphere, TaskSpaceBarrier
from ssp_gym.safety.filter import SafetyFilter
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper, VectorSafetyFilter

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


#: The point-mass filter's model and barrier (gamma * dt < 1: strictly inside the safe set).
POINT = dict(dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
             state_fn=lambda obs: np.asarray(obs), action_indices=[0, 1, 2], gamma=5.0)


def make(**kw) -> SafetyFilterWrapper:
    return SafetyFilterWrapper(PointMass3D(), **{**POINT, **kw})


def shells(shell: str, n: int = 1, env=PointMass3D, **kw) -> Shells:
    return Shells(shell, env, n, **{**POINT, **kw})


def _to_goal(obs: list, goal=(1.0, 0.0, 0.0)) -> np.ndarray:
    """Full speed towards a goal behind the sphere (straight through it)."""
    return np.array([np.clip((np.asarray(goal) - o) * 5, -1, 1) for o in obs])


@pytest.mark.parametrize("shell", SHELLS)
def test_point_mass_never_enters_zone(shell: str) -> None:
    env = shells(shell, n=2, escape_deadlock=False)
    for seed in range(0, 20, 2):
        obs = env.reset(seed=seed)
        for _ in range(30):
            obs, infos, _ = env.step(_to_goal(obs))
            assert not any(i["collision"] for i in infos)
        assert all(o[0] < CENTER[0] for o in obs)  # it was really held back, not teleported past
    env.reset(seed=0)
    intervened = []
    for _ in range(10):
        _, infos, _ = env.step(np.tile([1.0, 0.0, 0.0], (2, 1)))
        info = infos[0]
        intervened.append(info["safety"]["intervened"])
    assert not intervened[0] and any(intervened)
    assert info["safety"]["min_spatial_barrier"] >= 0
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_deadlock_escape_goes_around_without_collision(shell: str) -> None:
    env = shells(shell, n=2)
    for seed in range(0, 10, 2):
        obs = env.reset(seed=seed)
        escaped = np.zeros(2, dtype=bool)
        for _ in range(60):
            obs, infos, _ = env.step(_to_goal(obs))
            assert not any(i["collision"] for i in infos)
            escaped |= [i["safety"]["deadlock_escape"] for i in infos]
        assert escaped.all()
        for o in obs:
            assert np.linalg.norm(o - [1.0, 0.0, 0.0]) < 0.05  # reached the goal behind the zone
    env.close()


def test_unfiltered_point_mass_collides() -> None:
    env = PointMass3D()
    env.reset(seed=0)
    hits = [env.step(np.array([1.0, 0.0, 0.0]))[4]["collision"] for _ in range(10)]
    assert any(hits)


@pytest.mark.parametrize("shell", SHELLS)
def test_far_zone_no_intervention(shell: str) -> None:
    env = shells(shell, barriers=[Sphere([5.0, 5.0, 5.0], 0.1)], gamma=10.0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-1, 1, 3)
        _, info = env.step_one(a)
        np.testing.assert_allclose(info["safety"]["action"], a, atol=1e-9)
        assert not info["safety"]["intervened"]
    env.close()


@pytest.mark.parametrize("shell", ["spatial_inside", "task_inside", "vector"])
def test_joint_qp_equals_single_qp(shell: str) -> None:
    """The joint spatial + behavioural QP, per env in both stacking orders and in the vector
    filter (``task_space=``, two sub-envs), equals one SafetyFilter over both rows."""
    demos = np.stack([np.linspace(0, 1, 50), np.zeros(50), np.zeros(50)], axis=1)
    kw = dict(dynamics=SingleIntegrator(3), state_fn=lambda o: o, action_indices=[0, 1, 2])
    spatial = [Sphere(CENTER, RADIUS)]
    ts = dict(demonstrations=demos, radius=0.5, scale=[1, 1, 1], frame="absolute")
    no_escape = dict(escape_deadlock=False)
    if shell == "spatial_inside":
        inner = SafetyFilterWrapper(PointMass3D(), barriers=spatial, **kw, **no_escape)
        env = TaskSpaceWrapper(inner, **ts, **kw)
    elif shell == "task_inside":
        env = SafetyFilterWrapper(TaskSpaceWrapper(PointMass3D(), **ts, **kw), barriers=spatial,
                                  **kw, **no_escape)
    else:
        env = VectorSafetyFilter(gym.vector.SyncVectorEnv([PointMass3D] * 2), barriers=spatial,
                                 task_space=ts, **kw, **no_escape)
    reference = SafetyFilter(
        spatial + [TaskSpaceBarrier(demos, 0.5, scale=[1, 1, 1])],
        -np.ones(3), np.ones(3), gamma=10.0, n_state=3,
    )
    model = SingleIntegrator(3)
    rng = np.random.default_rng(1)
    obs, _ = env.reset(seed=3)
    obs = np.atleast_2d(obs)
    acted = 0
    for _ in range(15):
        a = np.clip(np.array([1.0, 0.6, -0.3]) + 0.2 * rng.standard_normal(3), -1, 1)
        expect = [reference.filter(o, a, model).action for o in obs]
        out = env.step(np.tile(a, (len(obs), 1)) if shell == "vector" else a)
        obs, info = np.atleast_2d(out[0]), out[4]
        np.testing.assert_allclose(np.atleast_2d(info["safety"]["action"]), expect, atol=1e-6)
        assert np.shape(info["safety"]["barrier_values"])[-1] == 2
        acted += int(np.sum(info["safety"]["intervened"]))
    assert acted > 0  # the rows acted: the equality is not the nominal passed through
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
@pytest.mark.parametrize("bad", [np.array([np.nan, 0, 0]), np.zeros(2), np.zeros((3, 1))])
def test_bad_actions_raise(shell: str, bad) -> None:
    env = shells(shell)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step_one(bad) if shell == "env" else env.vec.step(bad[None])
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_bad_action_brake_mode_is_flagged(shell: str) -> None:
    env = shells(shell, n=2, invalid_action="brake")
    obs = env.reset(seed=0)
    obs2, infos, _ = env.step(np.array([[np.nan, 0.0, 0.0], [0.5, 0.0, 0.0]]))
    assert [i["safety"]["fallback"] for i in infos] == ["invalid_action", None]
    assert [i["safety"]["status"] for i in infos] == ["fallback", "ok"]
    np.testing.assert_allclose(infos[0]["safety"]["action"], 0.0)
    np.testing.assert_allclose(obs2[0], obs[0])
    assert not np.allclose(obs2[1], obs[1])
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_start_inside_zone(shell: str) -> None:
    with pytest.raises(ValueError, match="starts inside a no-go zone"):
        shells(shell, env=lambda: PointMass3D(start=CENTER)).reset(seed=0)
    braked = shells(shell, env=lambda: PointMass3D(start=CENTER), unsafe_start="brake")
    obs = braked.reset(seed=0)
    with pytest.warns(RuntimeWarning, match="inside a no-go zone"):  # and it still is
        obs2, info = braked.step_one(np.array([1.0, 0.0, 0.0]))
    assert info["safety"]["fallback"] == "unsafe_start"
    assert info["safety"]["status"] == "violated"
    np.testing.assert_allclose(obs2, obs[0])  # zero motion
    braked.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_nothing_to_enforce(shell: str) -> None:
    with pytest.raises(ValueError, match="nothing to enforce|needs something to enforce"):
        shells(shell, barriers=[])


@pytest.mark.parametrize("shell", SHELLS)
def test_bad_model_selection(shell: str) -> None:
    with pytest.raises(ValueError, match="action_indices"):
        shells(shell, action_indices=[0, 1]).reset(seed=0)


@pytest.mark.parametrize("shell", SHELLS)
def test_episode_statistics(shell: str) -> None:
    env = shells(shell, env=lambda: gym.wrappers.TimeLimit(PointMass3D(), max_episode_steps=12),
                 gamma=10.0)
    env.reset(seed=0)
    info, done = {}, False
    for _ in range(12):
        _, infos, ended = env.step(np.array([[1.0, 0.0, 0.0]]))
        info, done = infos[0], bool(ended[0])
    assert done
    ep = info["safety_episode"]
    assert ep["steps"] == 12 and ep["collisions"] == 0
    assert 0 < ep["interventions"] <= 12
    assert ep["max_correction"] >= ep["mean_correction"] > 0
    assert ep["min_barrier"] >= 0
    env.close()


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
