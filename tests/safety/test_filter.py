"""The CBF-QP: row satisfaction, closed-form agreement, infeasibility cascade, batching."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from ssp_gym import kernels
from ssp_gym.safety import (
    Barrier,
    BatchSafetyFilter,
    Cylinder,
    SafetyFilter,
    SingleIntegrator,
    Sphere,
    TaskSpaceBarrier,
    robust_cbf_rows,
)

seeds = st.integers(0, 2**31 - 1)


class Linear(Barrier):
    """``b(s) = c + w . s``: a half-space, so ``G = -w g`` and ``h = w.f + gamma b`` exactly."""

    def __init__(self, w, c, behavioural=False):
        super().__init__(tuple(range(len(w))), behavioural=behavioural)
        self.w = np.asarray(w, float)
        self.c = float(c)

    def local_value_gradient(self, x):
        return self.c + x @ self.w, np.broadcast_to(self.w, x.shape).copy()


def random_problem(rng, n=6, m=4, rows=3):
    f = rng.normal(size=n)
    g = rng.normal(size=(n, m))
    df = rng.normal(size=(n, n)) * 0.1
    dg = rng.normal(size=(n, m, n)) * 0.1
    s = rng.uniform(-0.2, 0.2, n)
    bars = [Sphere(rng.uniform(-0.5, 0.5, 3), rng.uniform(0.05, 0.3)) for _ in range(rows - 1)]
    bars.append(Cylinder(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3), 0.1, 0.2))
    return s, f, g, df, dg, bars


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_solution_satisfies_every_row(seed):
    rng = np.random.default_rng(seed)
    s, f, g, df, dg, bars = random_problem(rng)
    filt = SafetyFilter(
        bars,
        -np.ones(4),
        np.ones(4),
        gamma=10.0,
        e_sdot=0.01 * np.ones(6),
        e_s=0.001 * np.ones(6),
        dt=0.01,
    )
    for _ in range(5):  # the same QP object, warm-started
        a_des = rng.uniform(-2, 2, 4)
        res = filt.filter_arrays(s, a_des, f, g, df, dg)
        gm, h, _ = filt.rows(s[None], f[None], g[None], df[None], dg[None])
        resid = gm[0] @ res.action - h[0]
        scale = np.maximum(np.linalg.norm(gm[0], axis=1), 1.0)
        if res.status == "ok":
            assert np.all(resid <= 1e-6 * scale), resid
            assert res.max_violation <= 1e-6
        else:
            assert res.intervened or res.status == "fallback"
        assert np.all(res.action >= -1 - 1e-12) and np.all(res.action <= 1 + 1e-12)
        assert res.solve_time > 0


@settings(max_examples=60, deadline=None)
@given(seeds)
def test_single_active_row_equals_closed_form_projection(seed):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=3)
    bar = Linear(w, c=rng.uniform(-0.1, 0.1))
    model = SingleIntegrator(3)
    filt = SafetyFilter([bar], -100 * np.ones(3), 100 * np.ones(3), gamma=5.0)
    s = rng.normal(size=3)
    a_des = rng.normal(size=3)
    res = filt.filter(s, a_des, model)
    # row: -w . a <= gamma b(s)  ->  projection onto the half-space
    G, h = -w, 5.0 * float(bar.value(s))
    expected = a_des - max(0.0, G @ a_des - h) / (G @ G) * G
    assert np.allclose(res.action, expected, atol=1e-7)
    assert res.status == "ok"
    assert bool(res.active[0]) == bool(G @ a_des > h)
    assert res.intervened == bool(G @ a_des > h + 1e-9)


def test_behavioural_rows_are_relaxed_first():
    model = SingleIntegrator(2)
    spatial = Linear([1.0, 0.0], c=0.0)  # safe x >= 0 ; at x=0: a_x >= 0
    # behavioural barrier that demands a_x <= -1 (incompatible with the spatial one)
    behav = Linear([-1.0, 0.0], c=-1.0 / 5.0, behavioural=True)
    filt = SafetyFilter([behav, spatial], -2 * np.ones(2), 2 * np.ones(2), gamma=5.0)
    res = filt.filter(np.zeros(2), np.array([-1.5, 0.3]), model)
    assert res.status == "relaxed" and res.relaxed
    assert res.fallback is None
    assert res.action[0] >= -1e-7  # the spatial row held
    assert res.slack[0] > 0.5
    assert not res.behavioural[0] and res.behavioural[1]  # spatial rows are ordered first
    assert res.as_dict()["status"] == "relaxed"


def test_spatial_infeasible_uses_documented_fallback():
    model = SingleIntegrator(2)
    # two spatial rows that cannot both hold: a_x >= 1 and a_x <= -1
    r1 = Linear([1.0, 0.0], c=-1.0 / 5.0)
    r2 = Linear([-1.0, 0.0], c=-1.0 / 5.0)
    for fb in ("max_margin", "zero"):
        filt = SafetyFilter([r1, r2], -2 * np.ones(2), 2 * np.ones(2), gamma=5.0, fallback=fb)
        a_des = np.array([1.7, 0.4])
        res = filt.filter(np.zeros(2), a_des, model)
        assert res.status == "fallback" and res.fallback == fb
        assert res.max_violation > 0
        assert not np.allclose(res.action, a_des)
        if fb == "max_margin":  # minimises the worst violation: a_x = 0
            assert abs(res.action[0]) < 1e-4
        else:
            assert np.allclose(res.action, 0.0)
    # box too small for the one row: a_x >= 3 with |a| <= 2 -> fallback pushes as far as it can
    filt = SafetyFilter(
        [Linear([1.0, 0.0], c=-3.0 / 5.0)], -2 * np.ones(2), 2 * np.ones(2), gamma=5.0
    )
    res = filt.filter(np.zeros(2), np.array([-1.0, 0.0]), model)
    assert res.status == "fallback" and np.isclose(res.action[0], 2.0, atol=1e-5)
    # and the filter recovers on the next, feasible step (warm start does not stick)
    res = filt.filter(np.array([1.0, 0.0]), np.array([-1.0, 0.0]), model)
    assert res.status == "ok"


def test_dual_norm_forms():
    rng = np.random.default_rng(3)
    b = rng.uniform(0, 1, (4, 2))
    grad = rng.normal(size=(4, 2, 5))
    f = rng.normal(size=(4, 5))
    g = rng.normal(size=(4, 5, 3))
    e = rng.uniform(0, 0.1, 5)
    G1, h1 = robust_cbf_rows(b, grad, None, f, g, gamma=2.0, e_sdot=e)
    G2, h2 = robust_cbf_rows(b, grad, None, f, g, gamma=2.0, e_sdot=e, dual="l1")
    G0, h0 = robust_cbf_rows(b, grad, None, f, g, gamma=2.0)
    assert np.allclose(G1, G2) and np.allclose(G0, G1)
    assert np.allclose(h0 - h1, np.abs(grad) @ e)  # sound elementwise term
    assert np.allclose(h0 - h2, np.abs(grad).max(axis=2) * e.sum())  # paper's ||.||_inf E
    assert np.all(h2 <= h1 + 1e-12)  # the L1 form is the looser one


def test_state_box_and_drift_tighten_rows():
    model = SingleIntegrator(3)
    sph = Sphere([0, 0, 0], 0.1)
    s = np.array([0.2, 0.0, 0.0])
    base = SafetyFilter([sph], -np.ones(3), np.ones(3))
    robust = SafetyFilter([sph], -np.ones(3), np.ones(3), e_s=0.01 * np.ones(3), dt=0.05)
    f, g, df, dg = model.fg_jacobian(s)
    _, h0, _ = base.rows(s[None], f[None], g[None])
    _, h1, _ = robust.rows(s[None], f[None], g[None], df[None], dg[None])
    assert h1[0, 0] < h0[0, 0]
    with pytest.raises(ValueError, match="df"):
        robust.filter_arrays(s, np.zeros(3), f, g)


@pytest.mark.parametrize("backend", ["closed_form", "proxsuite_parallel"])
def test_batched_equals_single(backend):
    rng = np.random.default_rng(5)
    demos = rng.uniform(-0.3, 0.3, (200, 6))
    n_sys = 64
    bars = [
        Sphere([0.05, 0.0, 0.0], 0.08),
        Cylinder([-0.05, 0.05, 0.0], [0, 0, 1], 0.05, 0.2),
        TaskSpaceBarrier(demos, 0.3),
    ]
    kw = dict(gamma=10.0, e_sdot=0.01 * np.ones(6), e_s=1e-3 * np.ones(6), dt=0.02)
    single = SafetyFilter(bars, -np.ones(4), np.ones(4), **kw)
    batch = BatchSafetyFilter(SafetyFilter(bars, -np.ones(4), np.ones(4), **kw), n_sys, backend)
    for _ in range(3):
        s = rng.uniform(-0.2, 0.2, (n_sys, 6))
        f = rng.normal(size=(n_sys, 6)) * 0.1
        g = rng.normal(size=(n_sys, 6, 4)) * 0.2
        df = rng.normal(size=(n_sys, 6, 6)) * 0.01
        dg = rng.normal(size=(n_sys, 6, 4, 6)) * 0.01
        a_des = rng.uniform(-1.5, 1.5, (n_sys, 4))
        res = batch.filter_arrays(s, a_des, f, g, df, dg)
        for i in range(n_sys):
            one = single.filter_arrays(s[i], a_des[i], f[i], g[i], df[i], dg[i])
            assert one.status == res.status[i]
            assert np.allclose(one.action, res.actions[i], atol=1e-6), (i, res.method[i])
            assert np.allclose(one.barrier_values, res.barrier_values[i])
        assert set(res.status) >= {"ok"}


def test_bad_inputs_raise():
    sph = Sphere([0, 0, 0], 0.1)
    with pytest.raises(ValueError, match="gamma"):
        SafetyFilter([sph], -np.ones(3), np.ones(3), gamma=0.0)
    with pytest.raises(ValueError, match="action"):
        SafetyFilter([sph], -np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match="action"):
        SafetyFilter([sph], np.ones(3), -np.ones(3))
    with pytest.raises(ValueError, match="e_s"):
        SafetyFilter([sph], -np.ones(3), np.ones(3), e_s=[-1.0, 0, 0])
    with pytest.raises(ValueError, match="barrier"):
        SafetyFilter([], -np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="n_state"):
        SafetyFilter([sph], -np.ones(3), np.ones(3), n_state=2)
    filt = SafetyFilter([sph], -np.ones(3), np.ones(3), n_state=3)
    model = SingleIntegrator(3)
    with pytest.raises(ValueError, match="a_des"):
        filt.filter(np.ones(3), np.ones(2), model)
    with pytest.raises(ValueError, match="NaN"):
        filt.filter(np.array([np.nan, 0, 0]), np.ones(3), model)
    with pytest.raises(ValueError, match="f must"):
        filt.filter_arrays(np.ones(3), np.ones(3), np.zeros(3), np.zeros((3, 2)))
    with pytest.raises(ValueError, match="systems"):
        BatchSafetyFilter(filt, 0)
    with pytest.raises(ValueError, match="expected 2"):
        BatchSafetyFilter(filt, 2).filter(np.ones((3, 3)), np.ones((3, 3)), model)


@settings(max_examples=40, deadline=None)
@given(seeds, st.sampled_from(["elementwise", "l1"]), st.floats(0.0, 5.0))
def test_single_row_builder_equals_batched(seed, dual, curvature):
    from ssp_gym.safety.cbf import robust_cbf_rows_single

    rng = np.random.default_rng(seed)
    r, n, m = 3, 6, 4
    args = (
        rng.normal(size=(1, r)),
        rng.normal(size=(1, r, n)),
        rng.normal(size=(1, r, n, n)),
        rng.normal(size=(1, n)),
        rng.normal(size=(1, n, m)),
        rng.normal(size=(1, n, n)),
        rng.normal(size=(1, n, m, n)),
    )
    kw = dict(
        gamma=7.0,
        e_sdot=rng.uniform(0, 0.1, n),
        e_s=rng.uniform(0, 0.01, n),
        action_bound=rng.uniform(0.5, 2, m),
        dt=0.02,
        curvature=curvature,
        dual=dual,
    )
    G, h = robust_cbf_rows(*args, **kw)
    G1, h1 = robust_cbf_rows_single(*(x[0] for x in args), **kw)
    assert np.allclose(G[0], G1) and np.allclose(h[0], h1)


@pytest.mark.parametrize("which", ["f", "g", "df", "dg"])
def test_nan_dynamics_raise(which):
    model = SingleIntegrator(3)
    filt = SafetyFilter([Sphere([0, 0, 0], 0.1)], -np.ones(3), np.ones(3), e_s=1e-3 * np.ones(3))
    s = np.array([0.3, 0.0, 0.0])
    arrays = dict(zip(["f", "g", "df", "dg"], model.fg_jacobian(s)))
    arrays[which] = arrays[which].copy()
    arrays[which].flat[0] = np.nan
    with pytest.raises(ValueError, match=f"{which} contains NaN"):
        filt.filter_arrays(s, np.zeros(3), **arrays)


def test_batch_accepts_single_state_jacobian_models():
    class OneAtATime(SingleIntegrator):
        def fg_jacobian(self, s):
            if np.ndim(s) != 1:
                raise ValueError("one state only")
            return super().fg_jacobian(s)

    model = OneAtATime(3)
    kw = dict(e_s=1e-3 * np.ones(3), dt=0.01)
    single = SafetyFilter([Sphere([0, 0, 0], 0.1)], -np.ones(3), np.ones(3), **kw)
    batch = BatchSafetyFilter(
        SafetyFilter([Sphere([0, 0, 0], 0.1)], -np.ones(3), np.ones(3), **kw), 3
    )
    s = np.array([[0.15, 0, 0], [0, 0.2, 0], [0, 0, 0.5]])
    a = -np.eye(3)
    res = batch.filter(s, a, model)
    for i in range(3):
        assert np.allclose(res.actions[i], single.filter(s[i], a[i], model).action, atol=1e-7)


@settings(max_examples=50, deadline=None)
@given(seeds)
@example(165944)  # proxsuite called this feasible problem infeasible: the cascade must not brake
@example(457)  # a thin feasible set proxsuite's default infeasibility tolerance called empty
def test_auto_solver_equals_proxsuite(seed):
    rng = np.random.default_rng(seed)
    s, f, g, df, dg, bars = random_problem(rng)
    kw = dict(gamma=10.0, e_sdot=0.01 * np.ones(6), e_s=0.001 * np.ones(6), dt=0.01)
    exact = SafetyFilter(bars, -np.ones(4), np.ones(4), solver="proxsuite", **kw)
    auto = SafetyFilter(bars, -np.ones(4), np.ones(4), solver="auto", **kw)
    for _ in range(5):
        a_des = rng.uniform(-2, 2, 4)
        r1 = exact.filter_arrays(s, a_des, f, g, df, dg)
        r2 = auto.filter_arrays(s, a_des, f, g, df, dg)
        assert r1.status == r2.status
        assert np.allclose(r1.action, r2.action, atol=1e-6)


def test_non_contiguous_state_indices_single_equals_batch():
    rng = np.random.default_rng(11)
    bars = [
        Sphere([0.0, 0.0, 0.0], 0.1, state_indices=(0, 2, 4)),
        Cylinder([0.2, 0, 0], [0, 1, 0], 0.05, 0.1),
    ]
    kw = dict(gamma=5.0, e_sdot=0.01 * np.ones(5), e_s=1e-3 * np.ones(5), dt=0.01)
    single = SafetyFilter(bars, -np.ones(2), np.ones(2), **kw)
    batch = BatchSafetyFilter(SafetyFilter(bars, -np.ones(2), np.ones(2), **kw), 20)
    s = rng.uniform(-0.3, 0.3, (20, 5))
    f = rng.normal(size=(20, 5)) * 0.1
    g = rng.normal(size=(20, 5, 2))
    df = rng.normal(size=(20, 5, 5)) * 0.01
    dg = rng.normal(size=(20, 5, 2, 5)) * 0.01
    a = rng.uniform(-1, 1, (20, 2))
    res = batch.filter_arrays(s, a, f, g, df, dg)
    gm, h, b = single.rows(s, f, g, df, dg)
    for i in range(20):
        one = single.filter_arrays(s[i], a[i], f[i], g[i], df[i], dg[i])
        assert np.allclose(one.barrier_values, b[i])
        assert np.allclose(one.action, res.actions[i], atol=1e-6)


def test_assigned_settings_reach_the_cached_row_builder():
    """The single-step filter caches its row constants; assigning a setting (as the wrappers'
    uncertainty monitor does with e_sdot / e_s) must take effect on the next step."""
    rng = np.random.default_rng(3)
    s, f, g, df, dg, bars = random_problem(rng)
    a_des = rng.uniform(-1, 1, 4)
    filt = SafetyFilter(bars, -np.ones(4), np.ones(4), gamma=10.0)
    before = filt.filter_arrays(s, a_des, f, g, df, dg)
    changes = dict(
        e_sdot=0.05 * np.ones(6), e_s=0.002 * np.ones(6), gamma=3.0, dt=0.02, curvature=2.0
    )
    for name, value in changes.items():
        setattr(filt, name, value)
        if name in ("e_s", "dt"):
            filt.needs_jacobian = True
        kw = {k: getattr(filt, k) for k in changes}
        fresh = SafetyFilter(bars, -np.ones(4), np.ones(4), **kw)
        r1 = filt.filter_arrays(s, a_des, f, g, df, dg)
        r2 = fresh.filter_arrays(s, a_des, f, g, df, dg)
        # (proxsuite's warm start differs between the two, hence the tolerance)
        assert np.allclose(r1.residual, r2.residual, atol=1e-7), name
        assert np.allclose(r1.action, r2.action, atol=1e-7), name
        assert not np.allclose(r1.residual, before.residual, atol=1e-6), name
        before = r1


@settings(max_examples=200, deadline=None)
@given(seeds)
def test_single_row_root_equals_brute_force(seed):
    """The breakpoint walk of the single-row closed form against a dense search of mu."""
    from ssp_gym.safety.qp import row_root

    rng = np.random.default_rng(seed)
    m = int(rng.integers(1, 6))
    gi = rng.normal(size=m) * (rng.random(m) > 0.2)
    low = -rng.uniform(0.1, 2, m)
    high = rng.uniform(0.1, 2, m)
    a_des = rng.uniform(-3, 3, m)
    h = float(gi @ np.clip(a_des, low, high)) - rng.uniform(0, 3)
    mu = row_root(gi.tolist(), h, a_des.tolist(), low.tolist(), high.tolist())
    phi_end = float(gi @ np.clip(a_des - 1e6 * gi, low, high))
    if mu is None:
        assert phi_end > h - 1e-12  # unreachable inside the box
        return
    phi = float(gi @ np.clip(a_des - mu * gi, low, high))
    assert mu >= 0 and abs(phi - h) < 1e-9
    # smallest such mu: phi is still above h a little before it
    if mu > 1e-9:
        assert float(gi @ np.clip(a_des - (mu - 1e-7) * gi, low, high)) > h - 1e-12


class SubSphere(Sphere):
    """A Sphere subclass with other mathematics: must not be stacked with plain spheres."""

    def local_value_gradient(self, x):
        v, g = super().local_value_gradient(x)
        return 2.0 * v, 2.0 * g

    def local_hessian(self, x):
        return 2.0 * super().local_hessian(x)

    def point_all(self, x):
        v, g, h = super().point_all(x)
        return 2.0 * v, 2.0 * g, 2.0 * h


@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize("layout", ["contiguous", "interleaved"])
def test_stacked_barrier_rows_equal_batched_rows(layout, jit, monkeypatch):
    """Spheres on one state slice are evaluated together (Barrier.stack); the single-step rows
    must equal the batched path's (one barrier at a time), in every row layout, also with
    non-contiguous state indices and a subclass that must not be stacked; with the compiled
    kernels (``jit``) the plain spheres and the cylinder on (0, 1, 2) are one compiled group."""
    if jit and not kernels.HAVE_NUMBA:
        pytest.skip("numba is not installed")
    monkeypatch.setattr(kernels, "JIT_ENABLED", jit)
    rng = np.random.default_rng(8)
    n, m = 6, 3
    spheres = [Sphere(rng.uniform(-0.3, 0.3, 3), rng.uniform(0.02, 0.1)) for _ in range(3)]
    odd = [Sphere(rng.uniform(-0.3, 0.3, 3), 0.05, state_indices=(0, 2, 4)) for _ in range(2)]
    cyl = Cylinder([0.1, 0.0, 0.0], [0, 1, 1], 0.05, 0.1)
    sub = SubSphere([0.0, 0.1, 0.0], 0.05)
    if layout == "contiguous":
        bars = spheres + odd + [cyl, sub]
    else:
        bars = [spheres[0], cyl, odd[0], spheres[1], sub, odd[1], spheres[2]]
    kw = dict(gamma=8.0, e_sdot=0.01 * np.ones(n), e_s=1e-3 * np.ones(n), dt=0.01)
    single = SafetyFilter(bars, -np.ones(m), np.ones(m), **kw)
    # the plain spheres on (0, 1, 2) and on (0, 2, 4)
    plan = single.point_evaluator.plan()
    assert (plan["groups"], plan["jit_groups"]) == ((1, 1) if jit else (2, 0))
    k = 30
    s = rng.uniform(-0.3, 0.3, (k, n))
    f = rng.normal(size=(k, n)) * 0.1
    g = rng.normal(size=(k, n, m))
    df = rng.normal(size=(k, n, n)) * 0.01
    dg = rng.normal(size=(k, n, m, n)) * 0.01
    a = rng.uniform(-1, 1, (k, m))
    gm, h, b = single.rows(s, f, g, df, dg)
    norm = np.maximum(np.linalg.norm(gm, axis=2), 1e-9)
    for i in range(k):
        one = single.filter_arrays(s[i], a[i], f[i], g[i], df[i], dg[i])
        assert np.allclose(one.barrier_values, b[i], rtol=1e-12, atol=1e-15)
        resid = np.einsum("rj,j->r", gm[i] / norm[i][:, None], one.action) - h[i] / norm[i]
        assert np.allclose(one.residual, resid, atol=1e-9)


def test_refilter_reuses_the_rows():
    rng = np.random.default_rng(4)
    s, f, g, df, dg, bars = random_problem(rng)
    kw = dict(gamma=10.0, e_sdot=0.01 * np.ones(6), e_s=0.001 * np.ones(6), solver="auto")
    filt = SafetyFilter(bars, -np.ones(4), np.ones(4), **kw)
    with pytest.raises(RuntimeError, match="previous"):
        filt.refilter(np.zeros(4))
    filt.filter_arrays(s, rng.uniform(-1, 1, 4), f, g, df, dg)
    for _ in range(5):
        a_des = rng.uniform(-2, 2, 4)
        again = filt.refilter(a_des)
        fresh = SafetyFilter(bars, -np.ones(4), np.ones(4), **kw).filter_arrays(
            s, a_des, f, g, df, dg
        )
        assert again.status == fresh.status
        assert np.allclose(again.action, fresh.action, atol=1e-7)
        assert np.allclose(again.residual, fresh.residual, atol=1e-7)
        assert np.array_equal(again.barrier_values, fresh.barrier_values)
    with pytest.raises(ValueError, match="shape"):
        filt.refilter(np.zeros(3))
    with pytest.raises(ValueError, match="NaN"):  # a failed call leaves no rows to reuse
        filt.filter_arrays(s, np.full(4, np.nan), f, g, df, dg)
    with pytest.raises(RuntimeError, match="previous"):
        filt.refilter(np.zeros(4))
    filt.filter_arrays(s, rng.uniform(-1, 1, 4), f, g, df, dg)
    grads = filt.last_gradients()  # the rows' gradients at s, full state, in barrier order
    for bar, gr in zip(filt.barriers, grads):
        assert np.allclose(gr, bar.gradient(s), rtol=1e-12, atol=1e-14)
    filt.gamma = 5.0  # rows built with the old gamma must not be reused
    with pytest.raises(RuntimeError, match="previous"):
        filt.refilter(np.zeros(4))
    with pytest.raises(RuntimeError, match="previous"):
        filt.last_gradients()
