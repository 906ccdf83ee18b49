"""Time-varying CBF rows for translating zones (ssp_gym.safety.motion): the term, its exactness
for still zones, the moved barriers' caches, and a point mass that a sphere closes in on."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.safety import (
    BatchSafetyFilter,
    Cylinder,
    HalfSpace,
    RowMotion,
    SafetyFilter,
    Sphere,
    zone_motion_of,
)
from ssp_gym.safety.motion import sampled_velocity_error
from ssp_gym.safety.systems import SingleIntegrator

BOX = (-np.ones(3), np.ones(3))


def _filter(barriers, **kw) -> SafetyFilter:
    return SafetyFilter(barriers, *BOX, gamma=10.0, solver="auto", **kw)


def _rows(filt: SafetyFilter, s: np.ndarray, a: np.ndarray, e_sdot=None):
    model = SingleIntegrator(3)
    f, g = model.fg(s)
    filt.filter_arrays(s, a, f, g)
    gm, h, *_ = filt._last_rows
    return gm.copy(), h.copy()


@pytest.mark.parametrize("make", [
    lambda c: Sphere(c, 0.1),
    lambda c: Cylinder(c, [0.3, 0.1, 1.0], 0.08, 0.3),
])
def test_rate_term_is_the_time_derivative_of_the_barrier(make) -> None:
    c = np.array([0.05, -0.02, 0.01])
    v = np.array([0.3, -0.2, 0.5])
    x = np.array([0.25, 0.1, 0.07])
    bar = make(c)
    motion = RowMotion([bar], [0], v[None])
    grad = bar.gradient(x)[None]
    rate = float(motion.rates(x, grad)[0])
    eps = 1e-6
    numeric = (float(make(c + eps * v).value(x)) - float(make(c - eps * v).value(x))) / (2 * eps)
    assert rate == pytest.approx(numeric, rel=1e-6, abs=1e-9)
    # an uncertain velocity lowers the term by |db/dc|^T e_v
    e = np.array([0.01, 0.02, 0.03])
    motion.set(v[None], e[None])
    assert float(motion.rates(x, grad)[0]) == pytest.approx(rate - np.abs(grad[0]) @ e)


def test_zero_velocity_rows_are_bitwise_the_still_rows() -> None:
    zones = [Sphere([0.2, 0.0, 0.0], 0.1), Cylinder([-0.2, 0.1, 0.0], [0, 0, 1], 0.05, 0.2),
             HalfSpace([0, 0, 1], [0, 0, -0.5])]
    s, a = np.array([0.02, 0.05, 0.01]), np.array([1.0, -0.3, 0.2])
    still = _rows(_filter(zones), s, a)
    moving = _filter(zones)
    moving.set_zone_motion([0, 1], np.zeros((2, 3)), np.zeros((2, 3)))
    got = _rows(moving, s, a)
    assert np.array_equal(still[0], got[0]) and np.array_equal(still[1], got[1])
    # and a velocity changes exactly the moving rows' h
    moving.set_zone_motion([0, 1], np.array([[-0.5, 0, 0], [0, 0, 0.2]]))
    gm, h = _rows(moving, s, a)
    assert np.array_equal(gm, still[0]) and h[2] == still[1][2]
    assert h[0] < still[1][0]  # the sphere comes closer: tighter


@pytest.mark.parametrize("jit", [True, False])
def test_moved_barriers_give_the_rows_of_barriers_built_there(jit, monkeypatch) -> None:
    from ssp_gym import kernels

    monkeypatch.setattr(kernels, "JIT_ENABLED", jit and kernels.HAVE_NUMBA)
    old = [np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.3, 0.0]), np.array([-0.3, 0.0, 0.1]),
           np.array([0.0, -0.3, 0.1])]
    new = [c + np.array([0.05, -0.02, 0.01]) * (i + 1) for i, c in enumerate(old)]

    def make(cs):
        return [Sphere(cs[0], 0.1), Sphere(cs[1], 0.12), Cylinder(cs[2], [0, 1, 1], 0.05, 0.1),
                Cylinder(cs[3], [1, 0, 0], 0.06, 0.2), Cylinder(cs[3], [0, 0, 1], 0.06, 0.2),
                HalfSpace([1, 0, 0], [-0.9, 0, 0])]

    s, a = np.array([0.05, 0.02, 0.03]), np.array([0.8, 0.9, -0.4])
    moved = _filter(make(old))
    _rows(moved, s, a)  # evaluated once at the old centres: the caches hold them
    rows = [0, 1, 2, 3, 4]
    centres = np.array([new[0], new[1], new[2], new[3], new[3]])
    moved.set_zone_motion(rows, np.zeros((5, 3)), centers=centres)
    fresh = _filter(make(new))
    got, want = _rows(moved, s, a), _rows(fresh, s, a)
    np.testing.assert_allclose(got[1], want[1], rtol=0, atol=1e-15)
    assert np.array_equal(got[0], want[0])
    np.testing.assert_allclose(moved.barrier_values(s + 0.01), fresh.barrier_values(s + 0.01),
                               rtol=0, atol=1e-15)


def test_drift_box_and_malformed_motion_are_refused() -> None:
    filt = SafetyFilter([Sphere([0.2, 0, 0], 0.1)], *BOX, dt=0.1)
    with pytest.raises(ValueError, match="drift box"):
        filt.set_zone_motion([0], np.zeros((1, 3)))
    filt = _filter([Sphere([0.2, 0, 0], 0.1), HalfSpace([0, 0, 1], [0, 0, -1])])
    with pytest.raises(ValueError, match="cannot be translated"):
        filt.set_zone_motion([1], np.zeros((1, 3)))
    with pytest.raises(ValueError, match="shape"):
        filt.set_zone_motion([0], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=">= 0"):
        filt.set_zone_motion([0], np.zeros((1, 3)), -np.ones((1, 3)))
    with pytest.raises(ValueError, match="finite"):
        filt.set_zone_motion([0], np.full((1, 3), np.nan))
    with pytest.raises(ValueError, match="distinct"):
        filt.set_zone_motion([0, 0], np.zeros((2, 3)))
    with pytest.raises(ValueError, match=">= 0"):
        sampled_velocity_error(np.array([-1.0, 0, 0]), 0.1)
    np.testing.assert_allclose(sampled_velocity_error(np.array([0.2, 0, 0.04]), 0.1),
                               [0.01, 0, 0.002])


def test_batch_rows_carry_the_motion_term() -> None:
    single = _filter([Sphere([0.2, 0.0, 0.0], 0.1), Sphere([0.0, 0.2, 0.0], 0.05)])
    single.set_zone_motion([0], np.array([[-0.4, 0.1, 0.0]]), np.array([[0.01, 0.0, 0.0]]))
    batch = BatchSafetyFilter(single, n_systems=2)
    s = np.array([[0.05, 0.0, 0.0], [0.0, 0.0, 0.1]])
    a = np.array([[1.0, 0.0, 0.0], [0.3, 0.5, -0.2]])
    res = batch.filter(s, a, SingleIntegrator(3))
    for i in range(2):
        one = single.filter(s[i], a[i], SingleIntegrator(3))
        np.testing.assert_allclose(res.actions[i], one.action, atol=1e-7)


def _simulate(speed: float, steps: int, use_motion: bool) -> tuple[int, float]:
    """A single integrator (|a| <= 1 m/s per axis) at the origin holding still; a sphere of
    radius 0.1 starting 0.05 away closes in along +x at ``speed``. 20 substeps per 0.1 s step;
    returns the substeps inside the sphere and the smallest clearance."""
    dt, sub = 0.1, 20
    r = 0.1
    centre = np.array([-0.15 - r, 0.0, 0.0])
    v = np.array([speed, 0.0, 0.0])
    x = np.zeros(3)
    filt = SafetyFilter([Sphere(centre, r)], *BOX, gamma=0.5 / dt, solver="auto")
    model = SingleIntegrator(3)
    hits, clearance = 0, np.inf
    for _ in range(steps):
        # the zone where it is now, with its velocity (or as if it were still)
        filt.set_zone_motion([0], v[None] if use_motion else np.zeros((1, 3)),
                             centers=centre[None])
        a = filt.filter(x, np.zeros(3), model).action
        for _ in range(sub):
            x = x + dt / sub * a
            centre = centre + dt / sub * v
            d = float(np.linalg.norm(x - centre)) - r
            clearance = min(clearance, d)
            hits += d < 0
    return hits, clearance


def test_point_mass_backs_away_from_a_sphere_closing_in() -> None:
    # 0.5 m/s towards a point that can move at up to 1 m/s per axis: never inside, at any substep
    hits, clearance = _simulate(0.5, steps=30, use_motion=True)
    assert hits == 0 and clearance >= -1e-12
    # the same zone treated as still at every step walks into the point
    hits, clearance = _simulate(0.5, steps=30, use_motion=False)
    assert hits > 0 and clearance < -0.01


def test_zone_motion_of_an_env_without_zone_motion() -> None:
    class Specs:
        def zone_specs(self):
            return [{"type": "sphere", "center": [0, 0, 0.1], "radius": 0.01,
                     "velocity": [0.0, 0.01, 0.0]},
                    {"type": "sphere", "center": [0, 0.1, 0], "radius": 0.01,
                     "velocity": [0.0, 0.0, 0.0],
                     "motion": {"amplitude": [0.0, 0.0, 0.004], "period": 2.0}}]

    m = zone_motion_of(Specs())
    np.testing.assert_allclose(m["velocity"], [[0, 0.01, 0], [0, 0, 0]])
    np.testing.assert_allclose(m["acceleration"][1], [0, 0, 0.004 * np.pi**2])
    assert np.isnan(m["time"])


def test_state_error_box_lowers_the_moving_rows_by_their_change_over_it() -> None:
    c, v, e_v = np.array([0.2, 0.0, 0.0]), np.array([-0.3, 0.1, 0.0]), np.array([0.0, 0.02, 0.0])
    x = np.array([0.05, 0.01, 0.0])
    e_s = np.array([0.002, 0.001, 0.003])
    bar = Sphere(c, 0.1)
    motion = RowMotion([bar], [0], v[None], e_v[None])
    grad, hess = bar.gradient(x)[None], bar.hessian(x)[None]
    plain = float(motion.rates(x, grad)[0])
    boxed = float(motion.rates(x, grad, hess, e_s)[0])
    # sphere: H = 2 I, so the change over the box is (2 |v| + 2 e_v)^T e_s (exact: affine in x)
    assert boxed == pytest.approx(plain - (2 * np.abs(v) + 2 * e_v) @ e_s)
    worst = min(float(RowMotion([Sphere(c, 0.1)], [0], v[None], e_v[None]).rates(
        y, Sphere(c, 0.1).gradient(y)[None])[0])
        for y in x + e_s * np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T)
    assert boxed <= worst + 1e-15
