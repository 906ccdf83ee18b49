"""The CLF-QP path follower tracks straight, circular and triangular paths on a point mass."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.safety import CLFPathFollower, SingleIntegrator


def make_path(kind: str, n: int = 200) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    if kind == "straight":
        return np.stack([0.1 * t, 0.05 * t, 0.02 * t], axis=1)
    if kind == "circular":
        ang = 2 * np.pi * t
        return np.stack([0.05 * np.cos(ang), 0.05 * np.sin(ang), 0.01 * t], axis=1)
    corners = np.array([[0.0, 0.0, 0.0], [0.08, 0.0, 0.0], [0.04, 0.07, 0.0], [0.0, 0.0, 0.0]])
    seg = np.minimum((t * 3).astype(int), 2)
    u = (t * 3 - seg)[:, None]
    return corners[seg] * (1 - u) + corners[seg + 1] * u


def distance_to_polyline(p: np.ndarray, path: np.ndarray) -> np.ndarray:
    a, b = path[:-1], path[1:]
    ab = b - a
    t = np.clip(np.einsum("kj,nkj->nk", ab, p[:, None] - a) / np.einsum("kj,kj->k", ab, ab), 0, 1)
    closest = a + t[..., None] * ab
    return np.min(np.linalg.norm(p[:, None] - closest, axis=2), axis=1)


@pytest.mark.parametrize("saturation", ["clip", "qp"])
@pytest.mark.parametrize("kind", ["straight", "circular", "triangular"])
def test_clf_tracks_paths(kind, saturation):
    path = make_path(kind)
    model = SingleIntegrator(3)
    vmax = 0.05
    clf = CLFPathFollower(path, -vmax * np.ones(3), vmax * np.ones(3), beta=15.0,
                          delta=(5e-4) ** 2, saturation=saturation)
    status = "closed_form" if saturation == "clip" else "PROXQP_SOLVED"
    dt, sub = 0.02, 5
    p = path[0].copy()
    clf.reset(p)
    trace = []
    for _ in range(8000):
        res = clf.act(p, model)
        assert res.qp_status == status
        for _ in range(sub):
            p = model.step(p, res.action, dt / sub)
            trace.append(p.copy())
        if res.index == len(path) - 1 and np.linalg.norm(p - path[-1]) < 1e-4:
            break
    assert res.index == len(path) - 1, "did not reach the end of the path"
    dev = distance_to_polyline(np.array(trace), path)
    assert dev.mean() < 1e-3, dev.mean()


@pytest.mark.parametrize("saturation", ["clip", "qp"])
def test_clf_condition_holds_and_slack_reports_saturation(saturation):
    model = SingleIntegrator(2)
    clf = CLFPathFollower(np.array([[1.0, 0.0]]), -np.ones(2), np.ones(2), beta=2.0,
                          saturation=saturation)
    s = np.array([0.9, 0.0])
    res = clf.act(s, model)
    # exact min-norm solution of 2 e . a <= -beta |e|^2: a = -beta e / 2
    assert np.allclose(res.action, [0.1, 0.0], atol=1e-6)
    assert res.sigma < 1e-6
    far = clf.act(np.array([-9.0, 0.0]), model)  # needs |a| = 10 > 1: slack takes the rest
    assert np.isclose(far.action[0], 1.0) and far.sigma > 0


def test_clf_waypoint_rule_advances():
    path = np.array([[0.0], [1.0], [2.0]])
    clf = CLFPathFollower(path, -np.ones(1), np.ones(1), beta=1.0, delta=0.01)
    model = SingleIntegrator(1)
    assert clf.act(np.array([0.0]), model).index == 1  # at s*_0 already: move on
    assert clf.act(np.array([0.5]), model).index == 1
    assert clf.act(np.array([0.95]), model).index == 2
    assert clf.act(np.array([5.0]), model).index == 2  # the last point is held


class _Affine:
    """``sdot = f + g a`` with constant arrays (a coupled, non-diagonal ``g``)."""

    def __init__(self, f: np.ndarray, g: np.ndarray) -> None:
        self.f, self.g = f, g

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.f, self.g


def test_clip_is_the_papers_min_norm_action_clipped():
    """``saturation="clip"``: the unboxed min-norm solution of the one CLF row (proxsuite without
    a box gives the same), clipped to the box; the qp mode instead saturates every entry to the
    corner that maximises the decrease."""
    import proxsuite

    rng = np.random.default_rng(0)
    for _ in range(50):
        g = np.eye(3) * 0.03 + rng.normal(scale=0.01, size=(3, 3))
        f = rng.normal(scale=0.01, size=3)
        model = _Affine(f, g)
        target = rng.uniform(-0.05, 0.05, size=3)
        s = rng.uniform(-0.05, 0.05, size=3)
        clip = CLFPathFollower(target[None], -np.ones(3), np.ones(3), beta=15.0)
        res = clip.act(s, model)
        e = s - target
        G = (2 * e @ g)[None]
        h = np.array([-(2 * e @ f) - 15.0 * (e @ e)])
        qp = proxsuite.proxqp.dense.QP(3, 0, 1)
        qp.settings.eps_abs = 1e-12
        qp.init(2 * np.eye(3), np.zeros(3), None, None, G, np.array([-1e20]), h)
        qp.solve()
        np.testing.assert_allclose(res.action, np.clip(qp.results.x, -1, 1), atol=1e-7)
        assert res.sigma == pytest.approx(max(float(G[0] @ res.action - h[0]), 0.0)
                                          / np.linalg.norm(G), abs=1e-9)
    # far away along x, 2 cm off in y: clip keeps the y entry proportional, qp saturates it
    model = SingleIntegrator(3)
    s = np.array([-0.5, 0.02, 0.0])  # needs |a_x| = 3.75: out of the box
    a_clip = CLFPathFollower(np.zeros((1, 3)), -np.ones(3), np.ones(3), beta=15.0).act(s, model)
    a_qp = CLFPathFollower(np.zeros((1, 3)), -np.ones(3), np.ones(3), beta=15.0,
                           saturation="qp").act(s, model)
    assert a_clip.action[0] == 1.0 and a_clip.action[1] == pytest.approx(-0.15)
    assert a_qp.action[0] == 1.0 and a_qp.action[1] == pytest.approx(-1.0)


def test_clf_bad_inputs():
    with pytest.raises(ValueError):
        CLFPathFollower(np.zeros((0, 3)), -np.ones(3), np.ones(3))
    with pytest.raises(ValueError):
        CLFPathFollower(np.zeros((3, 3)), -np.ones(3), np.ones(3), beta=-1.0)
    with pytest.raises(ValueError):
        CLFPathFollower(np.zeros((3, 3)), -np.ones(3), np.ones(3), c=0.0)
    with pytest.raises(ValueError, match="saturation"):
        CLFPathFollower(np.zeros((3, 3)), -np.ones(3), np.ones(3), saturation="box")


def test_clf_dual_solution_matches_the_qp():
    """The exact fallback used when proxsuite misreports the (always feasible) CLF-QP as
    infeasible gives the QP's own solution wherever proxsuite does solve it."""
    rng = np.random.default_rng(3)
    path = np.zeros((2, 3))
    clf = CLFPathFollower(path, -np.ones(3), np.ones(3), beta=15.0, delta=1e-6, saturation="qp")
    checked = 0
    for _ in range(200):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        u = float(rng.uniform(-3.0, 1.0))
        clf._c[0, :3] = n
        clf._u[0] = u
        clf._qp.run(clf._g, clf._c, clf._u, clf._l)
        if not clf._qp.ok:
            continue
        a_qp, sig_qp = clf._qp.results.x[:3], clf._qp.results.x[3]
        a, sig = clf._dual_solution(n, u)
        np.testing.assert_allclose(a, a_qp, atol=1e-6)
        assert sig == pytest.approx(max(sig_qp, 0.0), abs=1e-6)
        assert n @ a - sig <= u + 1e-9  # the row holds
        checked += 1
    assert checked > 150
