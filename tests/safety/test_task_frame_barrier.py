"""The behavioural tube in a per-phase frame: value, derivatives, frame changes, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssp_gym.safety import SafetyFilter, TaskFrameBarrier, TaskSpaceBarrier
from ssp_gym.safety.systems import SingleIntegrator

seeds = st.integers(0, 2**31 - 1)
SCALE = [100.0, 100.0, 100.0, 10.0, 10.0, 10.0]


def fd_gradient(fun, x, h=1e-7):
    g = np.zeros_like(x)
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        g[j] = (fun(x + e) - fun(x - e)) / (2 * h)
    return g


def tube(rng, m=300):
    rel = rng.uniform(-0.02, 0.02, (m, 6))
    phases = rng.integers(0, 2, m)
    return rel, phases, TaskFrameBarrier(rel, phases, 2.0, scale=SCALE)


@settings(max_examples=40, deadline=None)
@given(seeds)
def test_value_and_gradient_match_the_definition_and_finite_differences(seed):
    """``b = d^2 - min_j ||W ((s - A) - r_j)||^2`` over phase p's states (brute force), its
    gradient the central difference of the value inside a Voronoi cell, the Hessian
    ``-2 W^T W``."""
    rng = np.random.default_rng(seed)
    rel, phases, bt = tube(rng)
    w = np.asarray(SCALE)
    for _ in range(5):
        anchor = rng.uniform(-0.05, 0.05, 6)
        p = int(rng.integers(0, 2))
        bt.set_frame(anchor, p)
        s = anchor + rng.uniform(-0.03, 0.03, 6)
        d2 = (((s - anchor - rel[phases == p]) * w) ** 2).sum(axis=1)
        assert np.isclose(bt.value(s), 4.0 - d2.min())
        v, g, h = bt.point_all(s)
        assert np.isclose(v, 4.0 - d2.min())
        near = [bt.nearest((s + d)[None])[1] for d in (-1e-6, 1e-6)]
        if np.array_equal(near[0], near[1]):  # inside one Voronoi cell: smooth there
            fd = fd_gradient(lambda x: float(bt.value(x)), s)
            assert np.allclose(g, fd, rtol=1e-4, atol=1e-4 * np.abs(fd).max())
            assert np.allclose(bt.gradient(s), g)
        assert np.allclose(h, -2 * np.diag(w**2))
        assert np.allclose(bt.hessian(s), h)


@settings(max_examples=20, deadline=None)
@given(seeds)
def test_is_the_plain_tube_over_the_translated_states(seed):
    """In a fixed frame the barrier is :class:`TaskSpaceBarrier` over ``A + r_j`` of phase p,
    also along a walk that reuses the cached neighbour and across frame changes."""
    rng = np.random.default_rng(seed)
    rel, phases, bt = tube(rng)
    s = rng.uniform(-0.03, 0.03, 6)
    for _ in range(4):
        anchor = rng.uniform(-0.05, 0.05, 6)
        p = int(rng.integers(0, 2))
        bt.set_frame(anchor, p)
        plain = TaskSpaceBarrier(anchor + rel[phases == p], 2.0, scale=SCALE)
        np.testing.assert_allclose(bt.states, plain.states)
        for _ in range(30):
            s = s + rng.normal(0.0, 5e-4, 6)
            v, g, h = bt.point_all(s)
            pv, pg, ph = plain.point_all(s)
            assert np.isclose(v, pv, atol=1e-12)
            np.testing.assert_allclose(g, pg, atol=1e-9)
            np.testing.assert_allclose(h, ph)


def test_set_frame_reports_changes_and_refuses_bad_frames():
    bt = TaskFrameBarrier(np.zeros((4, 2)), [0, 0, 2, 2], 0.5, phase_names=["a", "b", "c"])
    assert bt.phase == 0 and np.array_equal(bt.anchor, [0.0, 0.0])
    assert not bt.set_frame(np.zeros(2), 0)
    assert bt.set_frame(np.array([1.0, 0.0]), 0)
    assert bt.set_frame(np.array([1.0, 0.0]), 2)
    with pytest.raises(ValueError, match="phase 1 .'b'."):
        bt.set_frame(np.zeros(2), 1)
    with pytest.raises(ValueError, match="anchor"):
        bt.set_frame(np.zeros(3), 0)
    with pytest.raises(ValueError, match="anchor"):
        bt.set_frame(np.array([np.nan, 0.0]), 0)
    assert bt.behavioural


@pytest.mark.parametrize("make", [
    lambda: TaskFrameBarrier(np.zeros((0, 3)), [], 0.5),
    lambda: TaskFrameBarrier(np.zeros((3, 3)), [0, 1], 0.5),
    lambda: TaskFrameBarrier(np.zeros((3, 3)), [0.0, 1.0, 0.0], 0.5),
    lambda: TaskFrameBarrier(np.zeros((3, 3)), [0, -1, 0], 0.5),
    lambda: TaskFrameBarrier(np.zeros((3, 3)), [0, 1, 2], 0.5, phase_names=["a"]),
    lambda: TaskFrameBarrier(np.zeros((3, 3)), [0, 1, 1], -0.5),
])
def test_bad_construction_raises(make):
    with pytest.raises(ValueError):
        make()


def test_filter_follows_the_frame():
    """A point mass sitting at the tube's phase-0 states is pushed towards phase 1's states
    once the frame says phase 1: the same QP, its rows from the new frame."""
    rel = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    bt = TaskFrameBarrier(rel, [0, 1], 0.2, scale=[1.0, 1.0, 1.0])
    filt = SafetyFilter([bt], -np.ones(3), np.ones(3), gamma=5.0, n_state=3)
    model = SingleIntegrator(3)
    s = np.zeros(3)
    a = filt.filter(s, np.zeros(3), model)
    assert a.status == "ok" and np.allclose(a.action, 0.0)
    bt.set_frame(np.zeros(3), 1)
    filt.point_evaluator.key = None  # the frame changed at the same state
    b = filt.filter(s, np.zeros(3), model)
    assert b.action[0] > 0.5  # towards x = 1
