"""The compiled kernels of the filter's hot path (ssp_gym.kernels) match the Python path."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym import kernels
from ssp_gym.dynamics import ControlAffineODE
from ssp_gym.safety import Cylinder, SafetyFilter, Sphere
from ssp_gym.safety.cbf import SingleRowBuilder
from ssp_gym.safety.point_eval import PointEvaluator
from ssp_gym.wrappers import ShaftPointBarrier

pytestmark = pytest.mark.skipif(not kernels.HAVE_NUMBA, reason="numba is not installed")


def _barriers(rng: np.random.Generator) -> list:
    """Plain spheres and cylinders (both smoothings, thin bands) and shaft points over them."""
    zones = [
        Sphere(rng.uniform(-0.01, 0.01, 3), 0.01),
        Cylinder(rng.uniform(-0.01, 0.01, 3), rng.normal(size=3), 0.008, 0.02),
        Cylinder(rng.uniform(-0.01, 0.01, 3), [0.0, 0.0, 1.0], 0.01, 0.015, method="logsumexp"),
        Cylinder([0.0, 0.0, 0.0], [1.0, 0.2, 0.0], 0.006, 0.03, smoothing=0.002, eps=0.004),
    ]
    shafts = [ShaftPointBarrier(z, [0.0, 0.001 * k, 0.003 * k], 0.01 + 0.004 * k,
                                [0.002, -0.001, 0.2]) for k, z in enumerate(zones)]
    return zones + shafts


def test_point_kernel_writes_point_all_numbers_bit_for_bit(monkeypatch) -> None:
    """Every barrier the kernel computes (spheres, cylinders of both smoothings, shaft points)
    gets exactly the value, gradient and Hessian of its point_all, also inside the smoothing
    bands (near the rim, the axis and the mid-plane) where other formulas apply."""
    monkeypatch.setattr(kernels, "JIT_ENABLED", True)
    rng = np.random.default_rng(0)
    bars = _barriers(rng)
    points = PointEvaluator(bars)
    assert points.plan() == {"groups": 0, "float_groups": 0, "jit_groups": 1, "shared": 0,
                             "single": 0}
    scales = (0.03, 0.01, 3e-3, 1e-4)  # the last ones land in the eps tube and bands
    for t in range(400):
        s = rng.normal(scale=scales[t % 4], size=3)
        points.evaluate(s, s.tobytes())
        b, grad, hess, _ = points.buffers(3)
        for i, bar in enumerate(bars):
            v, g, h = bar.point_all(s)
            assert b[i] == v and np.array_equal(grad[i], g) and np.array_equal(hess[i], h), (
                t, i, bar)


def test_point_kernel_only_for_the_exact_classes_and_slices(monkeypatch) -> None:
    """Subclasses (other mathematics possible) and barriers off a contiguous 3-slice keep the
    Python path; the kernel's rows land at the barrier's state entries."""
    monkeypatch.setattr(kernels, "JIT_ENABLED", True)

    class Scaled(Sphere):
        def point_all(self, x):
            v, g, h = super().point_all(x)
            return 3.0 * v, 3.0 * g, 3.0 * h

    odd = Cylinder([0.0, 0.0, 0.0], [0, 0, 1], 0.01, 0.02, state_indices=(0, 2, 4))
    shifted = Cylinder([0.0, 0.0, 0.0], [0, 1, 0], 0.01, 0.02, state_indices=(2, 3, 4))
    bars = [Scaled([0.0, 0.0, 0.0], 0.01), odd, shifted]
    assert bars[0].jit_point_params() is None
    points = PointEvaluator(bars)
    assert points.plan()["jit_groups"] == 1 and points.plan()["single"] == 2
    rng = np.random.default_rng(1)
    for _ in range(50):
        s = rng.normal(scale=0.02, size=6)
        points.evaluate(s, s.tobytes())
        b, grad, hess, _ = points.buffers(6)
        for i, bar in enumerate(bars):
            idx = list(bar.state_indices)
            v, g, h = bar.point_all(s[idx])
            assert b[i] == v
            assert np.array_equal(grad[i, idx], g) and np.array_equal(hess[i][np.ix_(idx, idx)], h)
            others = np.setdiff1d(np.arange(6), idx)
            assert not grad[i, others].any() and not hess[i][others].any()


def test_point_kernel_refuses_the_pivot(monkeypatch) -> None:
    monkeypatch.setattr(kernels, "JIT_ENABLED", True)
    pivot = [0.0, 0.0, 0.2]
    bar = ShaftPointBarrier(Sphere([0.0, 0.0, 0.0], 0.01), [0.0, 0.0, 0.0], 0.01, pivot)
    points = PointEvaluator([bar])
    s = np.array(pivot)
    with pytest.raises(ValueError, match="pivot"):
        points.evaluate(s, s.tobytes())


@pytest.mark.parametrize("dt, curvature", [(0.0, 0.0), (0.01, 0.0), (0.01, 50.0)])
def test_compiled_rows_equal_the_numpy_rows(dt, curvature, monkeypatch) -> None:
    """SingleRowBuilder's compiled fused rows agree with its numpy products (sums taken in
    another order: equal to rounding)."""
    rng = np.random.default_rng(3)
    n, m, r = 6, 3, 9
    builder = SingleRowBuilder(n, m, gamma=7.0, e_sdot=rng.uniform(0, 0.02, n),
                               e_s=rng.uniform(0, 1e-3, n), action_bound=rng.uniform(0.5, 2, m),
                               dt=dt, curvature=curvature)
    assert builder.fused
    for _ in range(20):
        b = rng.normal(size=r)
        hg = rng.normal(size=(r, n + 1, n))
        grad, hess = hg[:, n], hg[:, :n]
        f, g = rng.normal(size=n), rng.normal(size=(n, m))
        df, dg = rng.normal(size=(n, n)), rng.normal(size=(n, m, n))
        monkeypatch.setattr(kernels, "JIT_ENABLED", True)
        g1, h1 = builder(b, grad, hess, f, g, df, dg, hg)
        monkeypatch.setattr(kernels, "JIT_ENABLED", False)
        g2, h2 = builder(b, grad, hess, f, g, df, dg, hg)
        np.testing.assert_allclose(g1, g2, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(h1, h2, rtol=1e-12, atol=1e-12)


def test_compiled_model_jacobian_equals_the_numpy_one(monkeypatch) -> None:
    """FastControlAffine.fg_jacobian of one state through the compiled kernel agrees with the
    numpy route (and so with torch autograd, tested in tests/dynamics); results are fresh
    arrays each call."""
    import torch

    torch.manual_seed(0)
    net = ControlAffineODE(state_indices=range(6), action_indices=range(4), hidden=(64,))
    with torch.no_grad():  # clearly nonlinear, hidden units in both tails of Phi
        for p in net.net.parameters():
            p.mul_(3.0)
    model = net.numpy()
    assert model._one_hidden
    rng = np.random.default_rng(4)
    for _ in range(20):
        s = rng.normal(0.3, 2.0, 6)  # also the erfc tails of Phi
        monkeypatch.setattr(kernels, "JIT_ENABLED", True)
        fast = model.fg_jacobian(s)
        again = model.fg_jacobian(s + 1.0)
        assert not any(np.shares_memory(a, b) for a, b in zip(fast, again))
        monkeypatch.setattr(kernels, "JIT_ENABLED", False)
        ref = model.fg_jacobian(s)
        for a, b in zip(fast, ref):
            assert a.shape == b.shape
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13)


def test_filter_actions_equal_with_and_without_the_kernels(monkeypatch) -> None:
    """The single-step filter's actions and statuses with the compiled kernels equal the
    Python path's to rounding."""
    rng = np.random.default_rng(5)
    bars = _barriers(rng)[:4]
    results = {}
    for jit in (True, False):
        monkeypatch.setattr(kernels, "JIT_ENABLED", jit)
        filt = SafetyFilter(bars, -np.ones(3), np.ones(3), gamma=10.0,
                            e_sdot=1e-3 * np.ones(3), e_s=1e-4 * np.ones(3))
        rr = np.random.default_rng(6)
        out = []
        for _ in range(100):
            s = rr.normal(scale=0.02, size=3)
            res = filt.filter_arrays(s, rr.uniform(-1, 1, 3), np.zeros(3), np.eye(3),
                                     np.zeros((3, 3)), np.zeros((3, 3, 3)))
            out.append((res.action, res.status))
        results[jit] = out
    for (a1, s1), (a2, s2) in zip(results[True], results[False]):
        assert s1 == s2
        np.testing.assert_allclose(a1, a2, atol=1e-10)


def test_the_environment_switch_keeps_the_python_path() -> None:
    """``SSP_GYM_JIT=0`` turns the kernels off for the process: the filter plans no compiled
    group and still filters."""
    import os
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from ssp_gym import kernels\n"
        "from ssp_gym.safety import SafetyFilter, Sphere\n"
        "assert not kernels.JIT_ENABLED\n"
        "f = SafetyFilter([Sphere([0.0, 0.0, 0.0], 0.1)], -np.ones(3), np.ones(3), gamma=5.0)\n"
        "assert f.point_evaluator.plan()['jit_groups'] == 0\n"
        "r = f.filter_arrays(np.array([0.2, 0.0, 0.0]), np.array([-1.0, 0.0, 0.0]),\n"
        "                    np.zeros(3), np.eye(3))\n"
        "assert r.action[0] > -1.0\n"
        "print('ok')\n"
    )
    env = {**os.environ, "SSP_GYM_JIT": "0"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_kernels_compile_without_a_writable_cache(monkeypatch) -> None:
    """Where numba finds no writable cache location (it raises at decoration), the kernels are
    compiled per process instead of failing the import."""
    calls = []

    def fake_njit(cache: bool):
        calls.append(cache)
        if cache:
            raise RuntimeError("cannot cache function 'f': no locator available for file 'x'")
        return lambda fn: fn

    monkeypatch.setattr(kernels, "njit", fake_njit)
    fn = kernels._compiled(lambda x: x + 1)
    assert calls == [True, False] and fn(1) == 2


def test_per_system_barrier_kernel_rows_are_point_all_bit_for_bit(monkeypatch) -> None:
    """A batch with one zone per system (PerSystemBarrier, as the vector filter builds it):
    the members the kernel computes get point_all's numbers exactly, next to the closed-form
    spheres (numpy's sums: equal to rounding), the equal members and a member the kernel does
    not know."""
    from ssp_gym.safety import PerSystemBarrier

    monkeypatch.setattr(kernels, "JIT_ENABLED", True)
    rng = np.random.default_rng(1)

    class Scaled(Cylinder):  # a subclass: other mathematics possible, Python path
        def point_all(self, x):
            v, g, h = super().point_all(x)
            return 2.0 * v, 2.0 * g, 2.0 * h

    bars = _barriers(rng)
    same = Cylinder([0.0, 0.0, 0.0], [0.0, 1.0, 0.0], 0.01, 0.02)
    members = bars + [same, same, Scaled([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], 0.01, 0.02)]
    per = PerSystemBarrier(members)
    assert [k for k, _, _ in per._group()] == ["same", "sphere", "kernel", "point"]
    in_kernel = set(per._group()[2][1].tolist())
    assert in_kernel == set(range(1, len(bars)))  # every zone and shaft but the sphere
    for t in range(200):
        x = rng.normal(scale=(0.03, 0.01, 3e-3, 1e-4)[t % 4], size=(len(members), 3))
        v, g, h = per.local_all(x)
        for i, m in enumerate(members):
            vi, gi, hi = m.point_all(x[i])
            if i in in_kernel:
                assert v[i] == vi and np.array_equal(g[i], gi) and np.array_equal(h[i], hi), (
                    t, i)
            else:
                np.testing.assert_allclose([v[i], *g[i], *h[i].ravel()],
                                           [vi, *gi, *hi.ravel()], rtol=1e-9, atol=1e-12)
    with monkeypatch.context() as m:  # the Python path gives the same numbers
        m.setattr(kernels, "JIT_ENABLED", False)
        plain = PerSystemBarrier(members)
        assert "kernel" not in [k for k, _, _ in plain._group()]
        for a, b in zip(plain.local_all(x), per.local_all(x)):
            assert np.array_equal(a, b)
    shaft = bars[len(bars) // 2 + 1]
    at_pivot = np.tile(shaft.pivot, (len(members), 1))
    with pytest.raises(ValueError, match="pivot"):
        per.local_all(at_pivot)
