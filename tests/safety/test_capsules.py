"""Capsule distances: the exact segment-segment distance against an independent solution, its
gradient against finite differences (parallel, collinear, point and touching cases included),
and the instrument margins' gradients with respect to both tips."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.safety.capsules import (
    RCMInstrument,
    capsule_margin_values,
    capsule_margins,
    instrument_margins,
    segment_distance,
    segment_distance_gradient,
)


def _point_segment(x: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = b - a
    dd = float(d @ d)
    u = 0.0 if dd == 0.0 else float(np.clip((x - a) @ d / dd, 0.0, 1.0))
    return float(np.linalg.norm(x - (a + u * d)))


def reference_distance(p0, p1, q0, q1) -> float:
    """Minimum over the box [0,1]^2 of a convex quadratic: at the interior stationary point
    when it lies inside, else on one of the four edges (each a point-segment distance)."""
    cands = [_point_segment(p0, q0, q1), _point_segment(p1, q0, q1),
             _point_segment(q0, p0, p1), _point_segment(q1, p0, p1)]
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    m = np.array([[d1 @ d1, -d1 @ d2], [-d1 @ d2, d2 @ d2]])
    if abs(np.linalg.det(m)) > 1e-14 * (d1 @ d1) * (d2 @ d2) and np.linalg.det(m) > 0:
        s, t = np.linalg.solve(m, [-(d1 @ r), d2 @ r])
        if 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0:
            cands.append(float(np.linalg.norm(p0 + s * d1 - q0 - t * d2)))
    return min(cands)


def _random_case(rng: np.random.Generator, kind: str) -> tuple[np.ndarray, ...]:
    p0, q0 = rng.normal(size=3), rng.normal(size=3)
    d = rng.normal(size=3)
    if kind == "general":
        return p0, p0 + rng.normal(size=3), q0, q0 + rng.normal(size=3)
    if kind == "parallel":
        return p0, p0 + d, q0, q0 + rng.uniform(-2, 2) * d
    if kind == "collinear":
        return p0, p0 + d, p0 + rng.uniform(-2, 2) * d, p0 + rng.uniform(-2, 2) * d
    if kind == "near_parallel":
        return p0, p0 + d, q0, q0 + d + 1e-7 * rng.normal(size=3)
    if kind == "point":
        return p0, p0.copy(), q0, q0 + d
    if kind == "points":
        return p0, p0.copy(), q0, q0.copy()
    if kind == "crossing":
        s, t = rng.uniform(0.1, 0.9, size=2)
        x = rng.normal(size=3)
        e = rng.normal(size=3)
        return x - s * d, x + (1 - s) * d, x - t * e, x + (1 - t) * e
    raise AssertionError(kind)


KINDS = ["general", "parallel", "collinear", "near_parallel", "point", "points", "crossing"]


@pytest.mark.parametrize("kind", KINDS)
def test_distance_matches_independent_solution(kind: str) -> None:
    rng = np.random.default_rng(KINDS.index(kind))
    for _ in range(300):
        p0, p1, q0, q1 = _random_case(rng, kind)
        res = segment_distance(p0, p1, q0, q1)
        want = reference_distance(p0, p1, q0, q1)
        assert res.distance == pytest.approx(want, abs=1e-9)
        # the reported parameters attain it
        cp = p0 + res.s * (p1 - p0)
        cq = q0 + res.t * (q1 - q0)
        assert 0.0 <= res.s <= 1.0 and 0.0 <= res.t <= 1.0
        assert np.linalg.norm(cp - cq) == pytest.approx(want, abs=1e-9)
        assert np.linalg.norm(res.normal) == pytest.approx(1.0)


def test_batched_equals_one_by_one() -> None:
    rng = np.random.default_rng(7)
    cases = [_random_case(rng, KINDS[i % len(KINDS)]) for i in range(70)]
    p0, p1, q0, q1 = (np.stack(c) for c in zip(*cases, strict=True))
    batch = segment_distance(p0.reshape(7, 10, 3), p1.reshape(7, 10, 3),
                             q0.reshape(7, 10, 3), q1.reshape(7, 10, 3))
    for k, case in enumerate(cases):
        one = segment_distance(*case)
        assert batch.distance.reshape(-1)[k] == one.distance
        np.testing.assert_array_equal(batch.normal.reshape(-1, 3)[k], one.normal)


def _fd(fun, x: np.ndarray, h: float = 1e-7) -> np.ndarray:
    g = np.zeros_like(x)
    for idx in np.ndindex(x.shape):
        e = np.zeros_like(x)
        e[idx] = h
        g[idx] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


@pytest.mark.parametrize("kind", ["general", "point", "collinear_apart", "parallel_apart"])
def test_gradient_matches_finite_differences(kind: str) -> None:
    rng = np.random.default_rng(11)
    checked = 0
    while checked < 40:
        if kind == "collinear_apart":  # collinear, disjoint: the minimiser is a unique end pair
            p0, d = rng.normal(size=3), rng.normal(size=3)
            ends = np.sort(rng.uniform(0, 1, 2)) * 0.3
            x = np.stack((p0, p0 + d, p0 + (1.2 + ends[0]) * d, p0 + (1.2 + ends[1]) * d))
        elif kind == "parallel_apart":
            p0, d, off = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
            x = np.stack((p0, p0 + d, p0 + 1.5 * d + off, p0 + 2.5 * d + off))
        else:
            x = np.stack(_random_case(rng, kind))
        res, grad = segment_distance_gradient(*x)
        if res.distance < 1e-3:
            continue
        fd = _fd(lambda y: float(segment_distance(*y).distance), x)
        np.testing.assert_allclose(grad, fd, atol=2e-6)
        checked += 1


@pytest.mark.parametrize("anti", [False, True])
def test_parallel_overlap_gradient_is_exact_for_translations(anti: bool) -> None:
    rng = np.random.default_rng(3)
    for _ in range(50):
        p0, d = rng.normal(size=3), rng.normal(size=3)
        off = np.cross(d, rng.normal(size=3))  # perpendicular offset: the lines' distance
        q = (p0 + 0.3 * d + off, p0 + 1.4 * d + off)
        if anti:
            q = q[::-1]
        x = np.stack((p0, p0 + d, *q))
        res, grad = segment_distance_gradient(*x)
        assert res.distance == pytest.approx(np.linalg.norm(off))
        # the midpoint of the overlap [0.3, 1.0] of q's projection onto p
        assert res.s == pytest.approx(0.65)
        # exact for every parallel-preserving motion: translations of either segment
        for w in rng.normal(size=(3, 3)):
            for rows in ((0, 1), (2, 3)):
                e = np.zeros_like(x)
                e[list(rows)] = w
                fd = (segment_distance(*(x + 1e-7 * e)).distance
                      - segment_distance(*(x - 1e-7 * e)).distance) / 2e-7
                assert float(np.sum(grad * e)) == pytest.approx(float(fd), abs=1e-6)
        # tilting an end is not differentiable there: the returned gradient is the average of
        # the one-sided derivatives (Clarke's generalised gradient)
        tilt = np.zeros_like(x)
        tilt[0] = off / np.linalg.norm(off)
        h = 1e-6
        plus = (segment_distance(*(x + h * tilt)).distance - res.distance) / h
        minus = (res.distance - segment_distance(*(x - h * tilt)).distance) / h
        assert min(plus, minus) - 1e-5 <= float(np.sum(grad * tilt)) <= max(plus, minus) + 1e-5


def test_touching_segments_get_a_unit_push_apart_direction() -> None:
    rng = np.random.default_rng(5)
    for _ in range(50):
        x = np.stack(_random_case(rng, "crossing"))
        res, grad = segment_distance_gradient(*x)
        assert res.distance < 1e-9
        n = res.normal
        assert np.linalg.norm(n) == pytest.approx(1.0)
        # moving the first segment along n separates the two at unit rate
        moved = x.copy()
        moved[:2] += 1e-4 * n
        assert segment_distance(*moved).distance == pytest.approx(1e-4, rel=1e-6)
        np.testing.assert_allclose(grad[0] + grad[1], n)
    # collinear overlapping segments touch everywhere: still a unit direction
    res = segment_distance([0, 0, 0], [1, 0, 0], [0.5, 0, 0], [2, 0, 0])
    assert res.distance == 0.0 and np.linalg.norm(res.normal) == pytest.approx(1.0)
    assert abs(res.normal[0]) < 1e-12  # perpendicular to the common line


def test_capsule_margins_values_gradients_and_exemption() -> None:
    rng = np.random.default_rng(9)
    chain_a = rng.normal(size=(4, 3))
    chain_b = rng.normal(size=(3, 3)) + 3.0
    ra, rb = np.array([0.1, 0.05, 0.02]), np.array([0.2, 0.01])
    caps = capsule_margins(chain_a, ra, chain_b, rb, clearance=0.03)
    for i in range(3):
        for j in range(2):
            d = segment_distance(chain_a[i], chain_a[i + 1], chain_b[j], chain_b[j + 1]).distance
            assert caps.values[i, j] == pytest.approx(d - ra[i] - rb[j] - 0.03)
            fd_a = _fd(lambda y, i=i, j=j: float(
                capsule_margins(y, ra, chain_b, rb, 0.03).values[i, j]), chain_a)
            fd_b = _fd(lambda y, i=i, j=j: float(
                capsule_margins(chain_a, ra, y, rb, 0.03).values[i, j]), chain_b)
            np.testing.assert_allclose(caps.grad_a[i, j], fd_a, atol=2e-6)
            np.testing.assert_allclose(caps.grad_b[i, j], fd_b, atol=2e-6)
    mask = np.zeros((3, 2), dtype=bool)
    mask[2, 1] = True
    ex = capsule_margins(chain_a, ra, chain_b, rb, 0.03, exempt=mask)
    assert ex.values[2, 1] == np.inf and not np.any(ex.grad_a[2, 1]) and not np.any(ex.grad_b[2, 1])
    np.testing.assert_array_equal(ex.values[~mask], caps.values[~mask])
    np.testing.assert_array_equal(capsule_margin_values(chain_a, ra, chain_b, rb, 0.03, mask),
                                  ex.values)
    with pytest.raises(ValueError, match="radii"):
        capsule_margins(chain_a, ra[:2], chain_b, rb)
    with pytest.raises(ValueError, match="exempt"):
        capsule_margins(chain_a, ra, chain_b, rb, exempt=np.zeros((2, 2), dtype=bool))


def _instrument(rcm: np.ndarray) -> RCMInstrument:
    from ssp_gym.envs.tool import tool_point_geometry

    geo = tool_point_geometry(rcm, np.array([-0.05, -0.05, 0.0]), np.array([0.05, 0.05, 0.07]))
    return RCMInstrument.from_geometry(rcm, geo, radii=[0.0042, 0.0032, 0.0019])


def test_instrument_margin_gradients_with_respect_to_both_tips() -> None:
    a = _instrument(np.array([0.0, 0.05, 0.2]))
    b = _instrument(np.array([0.0, -0.05, 0.2]))
    rng = np.random.default_rng(2)
    tips_a = rng.uniform([-0.03, -0.01, 0.01], [0.03, 0.03, 0.06], size=(8, 3))
    tips_b = rng.uniform([-0.03, -0.03, 0.01], [0.03, 0.01, 0.06], size=(8, 3))
    res = instrument_margins(a, tips_a, b, tips_b, clearance=0.002)
    assert res.values.shape == (8, 3, 3) and res.grad_a.shape == (8, 3, 3, 3)
    for k in range(8):
        for i in range(3):
            for j in range(3):
                one = segment_distance(*a.chain(tips_a[k])[i:i + 2], *b.chain(tips_b[k])[j:j + 2])
                if one.distance < 1e-4:
                    continue
                fa = _fd(lambda t, k=k, i=i, j=j: float(instrument_margins(
                    a, t, b, tips_b[k], 0.002).values[i, j]), tips_a[k].copy())
                fb = _fd(lambda t, k=k, i=i, j=j: float(instrument_margins(
                    a, tips_a[k], b, t, 0.002).values[i, j]), tips_b[k].copy())
                np.testing.assert_allclose(res.grad_a[k, i, j], fa, atol=2e-6)
                np.testing.assert_allclose(res.grad_b[k, i, j], fb, atol=2e-6)


def test_instrument_model_never_overstates_the_real_margin() -> None:
    """The grown capsules of the tip-only model contain the real instrument at every yaw, so
    its margins are at most the exact ones (h >= 0 for the model implies the real gap)."""
    from ssp_gym.envs import kinematics as kin

    rcm_a, rcm_b = np.array([0.0, 0.05, 0.2]), np.array([0.0, -0.05, 0.2])
    a, b = _instrument(rcm_a), _instrument(rcm_b)
    radii = np.array([0.0042, 0.0032, 0.0019])
    rng = np.random.default_rng(4)
    for _ in range(200):
        tip_a = rng.uniform([-0.05, -0.01, 0.0], [0.05, 0.05, 0.07])
        tip_b = rng.uniform([-0.05, -0.05, 0.0], [0.05, 0.01, 0.07])
        real = []
        for tip, rcm in ((tip_a, rcm_a), (tip_b, rcm_b)):
            q = kin.inverse_kinematics(tip - rcm, rng.uniform(-np.pi / 2, np.pi / 2))
            real.append(np.vstack((rcm, kin.tool_points_base(q) + rcm)))
        exact = capsule_margins(real[0], radii, real[1], radii).values
        model = instrument_margins(a, tip_a, b, tip_b).values
        assert np.all(model <= exact + 1e-12)


def test_instrument_rejects_bad_geometry() -> None:
    with pytest.raises(ValueError, match="radii"):
        RCMInstrument(np.zeros(3), np.zeros(3), np.zeros(3), 0.01, np.ones(3), 0.0, [1.0, -1, 0])
    with pytest.raises(ValueError, match="rcm"):
        RCMInstrument([0, 0], np.zeros(3), np.zeros(3), 0.01, np.ones(3), 0.0, [0.0, 0, 0])
