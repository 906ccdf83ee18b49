"""Barrier values, analytic derivatives and the under-approximation property."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssp_gym.safety import (
    Box,
    Cylinder,
    HighOrderBarrier,
    Sphere,
    TaskSpaceBarrier,
    Union,
    smooth_max,
)

finite = st.floats(-1.0, 1.0, allow_nan=False)
seeds = st.integers(0, 2**31 - 1)


def fd_gradient(fun, x, h=1e-6):
    g = np.zeros_like(x)
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        g[j] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


def random_cylinder(rng, method="quartic"):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis) + 1e-12
    return Cylinder(
        rng.uniform(-0.2, 0.2, 3),
        axis + 1e-3,
        rng.uniform(0.01, 0.1),
        rng.uniform(0.02, 0.3),
        method=method,
    )


def barriers_for(rng):
    demos = rng.uniform(-0.3, 0.3, (50, 6))
    return [
        Sphere(rng.uniform(-0.2, 0.2, 3), rng.uniform(0.01, 0.2)),
        random_cylinder(rng),
        random_cylinder(rng, "logsumexp"),
        Box(rng.uniform(-0.2, 0.2, 3), rng.uniform(0.02, 0.1, 3)),
        TaskSpaceBarrier(demos, 0.5, scale=[1, 1, 1, 0.1, 0.1, 0.1]),
        HighOrderBarrier(Sphere(rng.uniform(-0.2, 0.2, 3), 0.05), (3, 4, 5), alpha=3.0),
    ]


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_gradient_and_hessian_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    for bar in barriers_for(rng):
        s = rng.uniform(-0.3, 0.3, 6)
        v, g, hess = (a[0] for a in bar.evaluate(s[None]))
        assert np.isclose(v, bar.value(s))
        fd = fd_gradient(lambda x, b=bar: float(b.value(x)), s)
        if isinstance(bar, TaskSpaceBarrier):
            # piecewise smooth: compare only inside a Voronoi cell
            near = [bar.nearest(s[None] + d)[1] for d in (-1e-6, 1e-6)]
            if not np.array_equal(near[0], near[1]):
                continue
        assert np.allclose(g, fd, atol=1e-5 * max(1.0, np.abs(fd).max())), (bar, g, fd)
        fdh = np.stack(
            [fd_gradient(lambda x, b=bar, i=i: float(b.gradient(x)[i]), s) for i in range(6)]
        )
        assert np.allclose(hess, fdh, atol=2e-3 * max(1.0, np.abs(fdh).max())), bar
        assert np.allclose(bar.gradient(s), g)
        assert np.allclose(bar.hessian(s), hess)


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_batch_equals_single(seed):
    rng = np.random.default_rng(seed)
    for bar in barriers_for(rng):
        s = rng.uniform(-0.3, 0.3, (7, 6))
        vb = bar.value(s)
        gb = bar.gradient(s)
        for i in range(7):
            assert np.isclose(vb[i], bar.value(s[i]))
            assert np.allclose(gb[i], bar.gradient(s[i]))


@settings(max_examples=200, deadline=None)
@given(seeds, st.sampled_from(["quartic", "logsumexp"]))
def test_cylinder_never_calls_inside_safe(seed, method):
    rng = np.random.default_rng(seed)
    cyl = random_cylinder(rng, method)
    # points concentrated around the surface, the axis, the rim and the mid-plane
    u = rng.uniform(-1.5, 1.5, (4000, 2))
    u[:500] *= 1e-3
    u[500:1000, 0] = rng.choice([-1, 1], 500) * (1 + rng.normal(0, 1e-3, 500))
    u[1000:1500, 1] = rng.choice([-1, 1], 500) * (1 + rng.normal(0, 1e-3, 500))
    perp = np.cross(cyl.axis, rng.normal(size=(4000, 3)))
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    pts = cyl.center + u[:, :1] * cyl.radius * perp + u[:, 1:] * 0.5 * cyl.length * cyl.axis
    v = cyl.value(pts)
    outside = cyl.exact_outside(pts)
    assert not np.any((v >= 0) & ~outside)
    # and the under-approximation is tight away from the rim (quartic: exact)
    w = pts - cyl.center
    z = w @ cyl.axis
    rho = np.linalg.norm(w - z[:, None] * cyl.axis, axis=1)
    br, bz = rho - cyl.radius, np.abs(z) - 0.5 * cyl.length
    exact = np.maximum(br, bz)
    assert np.all(v <= exact + 1e-12)
    if method == "quartic":
        far = (np.abs(br - bz) > cyl.smoothing) & (rho > cyl.eps) & (np.abs(z) > cyl.eps)
        assert np.allclose(v[far], exact[far], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(seeds)
def test_box_never_calls_inside_safe(seed):
    rng = np.random.default_rng(seed)
    box = Box(rng.uniform(-0.1, 0.1, 3), rng.uniform(0.01, 0.1, 3))
    pts = box.center + rng.uniform(-1.3, 1.3, (3000, 3)) * box.half_sizes
    inside = np.all(np.abs(pts - box.center) < box.half_sizes, axis=1)
    assert not np.any((box.value(pts) >= 0) & inside)


@given(finite, finite, st.floats(1e-3, 1.0))
def test_smooth_max_is_an_under_approximation(a, b, w):
    for method in ("quartic", "logsumexp"):
        m, *_ = smooth_max(np.array([a]), np.array([b]), w, method)
        assert m[0] <= max(a, b) + 1e-12


def test_quartic_smoothing_is_exact_away_from_the_edge():
    cyl = Cylinder([0, 0, 0], [0, 0, 1], 0.1, 0.4)
    assert np.isclose(cyl.value(np.array([0.3, 0.0, 0.0])), 0.2)
    assert np.isclose(cyl.value(np.array([0.0, 0.0, 0.5])), 0.3)
    assert np.isclose(cyl.value(np.array([0.0, 0.0, 0.0])), -0.1)  # on the axis, smooth there
    assert np.isclose(Sphere([0, 0, 0], 1.0).value(np.array([2.0, 0, 0])), 3.0)


def test_state_indices_select_the_slice():
    sph = Sphere([1.0, 2.0], 0.5, state_indices=(3, 5))
    s = np.zeros(6)
    s[3], s[5] = 1.0, 3.0
    assert np.isclose(sph.value(s), 0.75)
    g = sph.gradient(s)
    assert g.tolist() == [0, 0, 0, 0, 0, 2.0]


def test_union_is_outside_all():
    u = Union(Sphere([0, 0, 0], 0.1), Union(Cylinder([0.1, 0, 0], [0, 0, 1], 0.05, 0.2)))
    assert len(u) == 2
    assert u.value(np.array([0.1, 0.0, 0.0])) < 0
    assert u.value(np.array([0.5, 0.0, 0.0])) > 0


def test_task_space_barrier():
    demos = np.array([[0.0, 0.0], [1.0, 0.0]])
    bt = TaskSpaceBarrier(demos, 0.5, scale=[2.0, 1.0])
    # nearest under scaling W = diag(2, 1)
    assert np.isclose(bt.value(np.array([0.9, 0.1])), 0.25 - (0.04 + 0.01))
    assert np.allclose(bt.gradient(np.array([0.9, 0.1])), [-2 * 4 * -0.1, -2 * 0.1])
    assert bt.behavioural


@pytest.mark.parametrize(
    "make",
    [
        lambda: Sphere([0, 0, 0], 0.0),
        lambda: Sphere([0, 0, 0], -1.0),
        lambda: Sphere([0, 0], 1.0),
        lambda: Sphere([0, 0, np.nan], 1.0),
        lambda: Cylinder([0, 0, 0], [0, 0, 0], 1.0, 1.0),
        lambda: Cylinder([0, 0, 0], [0, 0, 1], 1.0, 0.0),
        lambda: Box([0, 0, 0], [1, -1, 1]),
        lambda: TaskSpaceBarrier(np.zeros((0, 3)), 0.5),
        lambda: TaskSpaceBarrier(np.zeros((3, 3)), 0.5, scale=[1, 1]),
        lambda: Sphere([0, 0, 0], 1.0, state_indices=(0, 0, 1)),
        lambda: HighOrderBarrier(Sphere([0, 0, 0], 1.0), (3, 4), 1.0),
        lambda: Union(),
    ],
)
def test_bad_construction_raises(make):
    with pytest.raises(ValueError):
        make()


def test_bad_states_raise():
    sph = Sphere([0, 0, 0], 1.0)
    with pytest.raises(ValueError, match="entries"):
        sph.value(np.zeros(2))
    with pytest.raises(ValueError, match="NaN"):
        sph.value(np.array([0.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        sph.value(np.zeros((2, 3, 3)))


@settings(max_examples=30, deadline=None)
@given(seeds, st.floats(1e-4, 0.05))
def test_task_space_cached_neighbour_is_exact(seed, step):
    rng = np.random.default_rng(seed)
    demos = rng.uniform(-0.3, 0.3, (300, 6))
    bt = TaskSpaceBarrier(demos, 0.5, scale=[1, 1, 1, 0.2, 0.2, 0.2])
    x = rng.uniform(-0.3, 0.3, 6)
    for _ in range(200):  # a random walk: many steps reuse the cached neighbour
        x = x + rng.normal(0, step, 6)
        v, g, h = bt.point_all(x)
        v2, g2, h2 = (a[0] for a in bt.local_all(x[None]))
        assert np.isclose(v, v2, atol=1e-12) and np.allclose(g, g2) and np.allclose(h, h2)


@settings(max_examples=30, deadline=None)
@given(seeds)
def test_point_all_equals_batched_derivatives(seed):
    """The single-point hot path of every built-in barrier equals its batched value, gradient
    and Hessian, also on the cylinder's axis tube, mid-plane and smooth-max band, and for a
    task-space barrier with a full (non-diagonal) scale matrix."""
    rng = np.random.default_rng(seed)
    demos = rng.uniform(-0.3, 0.3, (50, 6))
    w = np.eye(6) + 0.1 * rng.normal(size=(6, 6))
    bars = barriers_for(rng) + [TaskSpaceBarrier(demos, 0.5, scale=w)]
    for bar in bars:
        k = len(bar.state_indices)
        for _ in range(20):
            x = rng.uniform(-0.3, 0.3, k)
            if isinstance(bar, Cylinder):  # near the axis, the mid-plane or the rim
                pick = rng.integers(4)
                w0 = rng.normal(size=3) * rng.choice([1e-7, 1e-5, 1e-3, 0.05])
                if pick == 0:
                    x = bar.center + rng.uniform(-0.2, 0.2) * bar.axis + w0
                elif pick == 1:
                    x = bar.center + w0
                elif pick == 2:
                    radial = np.cross(bar.axis, rng.normal(size=3))
                    radial /= np.linalg.norm(radial)
                    x = bar.center + bar.radius * radial + 0.5 * bar.length * bar.axis + w0
            v, g, h = bar.point_all(x)
            v2, g2, h2 = (a[0] for a in bar.local_all(x[None]))
            scale = max(1.0, float(np.abs(h2).max()))
            assert np.isclose(v, v2, rtol=1e-10, atol=1e-12)
            assert np.allclose(g, g2, rtol=1e-9, atol=1e-10)
            assert np.allclose(h, h2, rtol=1e-9, atol=1e-10 * scale)
