"""The behavioural (task-space) barrier: stay near the demonstrations.

``b_T(s) = d^2 - ||W (s - s_min)||^2`` with ``s_min`` the demonstration state nearest to ``s``
under the scaling ``W`` (position and angle entries have different units, so ``W`` makes them
comparable; the paper's "scaled units" with ``d = 0.5``). The nearest neighbour comes from a
:class:`scipy.spatial.cKDTree` over the scaled demonstrations, built once.

Smoothness: ``b_T`` is continuous everywhere and smooth inside each Voronoi cell of the
(scaled) demonstrations; it is only piecewise smooth across cell borders. The gradient and
Hessian returned treat ``s_min`` as fixed (``-2 W^T W (s - s_min)`` and ``-2 W^T W``), which is
the exact derivative inside a cell. Where the nearest neighbour switches, the value is continuous
and can only *increase* relative to the old cell's quadratic (the new neighbour is nearer), so the
per-cell CBF condition stays conservative across switches.

:class:`TaskFrameBarrier` is the same tube in a *frame* that moves between episodes and phases:
``b_T(s) = d^2 - min_j ||W ((s - A) - r_j)||^2`` over the demonstration states ``r_j`` of the
current phase ``p``, each recorded relative to its own episode's anchor, with ``A`` the current
anchor. The caller sets ``(A, p)`` from each observation (:meth:`TaskFrameBarrier.set_frame`);
between two settings ``A`` is a constant, so the value, gradient ``-2 W^T W ((s - A) - r_min)``
and Hessian are those of the plain tube over the translated points ``A + r_j``: the CBF rows on
the model state are exact within a step. (A changing anchor is an obstacle moving between
samples: the rows do not see its velocity.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from ssp_gym.safety.barriers import Barrier

__all__ = ["TaskFrameBarrier", "TaskSpaceBarrier"]


class TaskSpaceBarrier(Barrier):
    """``b_T(s) = d^2 - ||W (s - s_min)||^2`` over the demonstration states.

    Parameters
    ----------
    states:
        Demonstration states ``(M, k)`` in the coordinates selected by ``state_indices``.
    radius:
        ``d``, in the scaled units (``W s``).
    scale:
        ``W``: a per-dimension vector ``(k,)`` (diagonal scaling) or a matrix ``(k, k)``.
        Default: identity.
    state_indices:
        Which state entries the barrier reads (default: the first ``k``).

    >>> import numpy as np
    >>> demos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> bt = TaskSpaceBarrier(demos, radius=0.5)
    >>> float(bt.value(np.array([0.9, 0.1, 0.0])))  # 0.25 - (0.01 + 0.01)
    0.23
    """

    def __init__(
        self,
        states: np.ndarray,
        radius: float,
        scale: np.ndarray | Sequence[float] | None = None,
        state_indices: Sequence[int] | None = None,
    ):
        demos = np.asarray(states, dtype=float)
        if demos.ndim != 2 or demos.shape[0] == 0:
            raise ValueError(f"states must have shape (M, k) with M >= 1, got {demos.shape}")
        if not np.all(np.isfinite(demos)):
            raise ValueError("states contain NaN or inf")
        k = demos.shape[1]
        idx = tuple(range(k)) if state_indices is None else tuple(state_indices)
        if len(idx) != k:
            raise ValueError(f"states have {k} columns but state_indices has {len(idx)} entries")
        super().__init__(idx, behavioural=True)
        d = float(radius)
        if not np.isfinite(d) or d <= 0:
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = d
        if scale is None:
            w = np.eye(k)
        else:
            w = np.asarray(scale, dtype=float)
            if w.ndim == 1:
                if w.shape[0] != k:
                    raise ValueError(f"scale must have {k} entries, got {w.shape[0]}")
                w = np.diag(w)
            elif w.shape != (k, k):
                raise ValueError(f"scale must be ({k},) or ({k}, {k}), got {w.shape}")
        if not np.all(np.isfinite(w)) or abs(np.linalg.det(w)) < 1e-300:
            raise ValueError("scale must be finite and invertible")
        self.scale = w
        self._wtw2 = 2.0 * w.T @ w
        self._neg_wtw2 = -self._wtw2
        self._neg_wtw2.setflags(write=False)
        self.states = demos
        self._scaled = demos @ w.T
        self._tree = cKDTree(self._scaled)
        self._last: tuple[np.ndarray, int, float, float] | None = None
        # a diagonal W (the usual case) scales and weights element-wise: cheaper than products
        diag = np.diag(w)
        self._diag = diag.copy() if np.array_equal(w, np.diag(diag)) else None
        self._diag_wtw2 = None if self._diag is None else 2.0 * self._diag**2

    def nearest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled distance ``(N,)`` and nearest demonstration state ``(N, k)`` for ``x (N, k)``."""
        dist, j = self._tree.query(x @ self.scale.T)
        return dist, self.states[j]

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dist, near = self.nearest(x)
        return self.radius**2 - dist**2, -(x - near) @ self._wtw2

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        # Consecutive control steps move little, so the previous nearest neighbour is reused
        # when the triangle inequality proves it is still the nearest: the query point moved by
        # delta (scaled), the old nearest/second-nearest distances were d1 < d2, so the old
        # nearest is within d1 + delta and every other point at least d2 - delta away
        # (2 delta < d2 - d1, tested squared: 4 delta^2 < (d2 - d1)^2 with d2 > d1).
        diag = self._diag
        y = diag * x if diag is not None else self.scale @ x
        c = self._last
        if c is not None:
            yp, j, d1, d2 = c
            dy = y - yp
            gap = d2 - d1
            if gap > 0.0 and 4.0 * float(dy @ dy) < gap * gap:
                e = self._scaled[j] - y
                val = self.radius**2 - float(e @ e)
                return val, self._grad_at(j, x), self._neg_wtw2
        if self._scaled.shape[0] == 1:
            j, d1, d2 = 0, float(np.linalg.norm(self._scaled[0] - y)), math.inf
        else:
            dist, jj = self._tree.query(y, k=2)
            d1, d2 = dist.tolist()
            j = int(jj[0])
        self._last = (y, j, d1, d2)
        return self.radius**2 - d1 * d1, self._grad_at(j, x), self._neg_wtw2

    def _grad_at(self, j: int, x: np.ndarray) -> np.ndarray:
        """``-2 W^T W (x - s_j)`` for demonstration ``j``."""
        if self._diag_wtw2 is not None:
            return (self.states[j] - x) * self._diag_wtw2
        return (self.states[j] - x) @ self._wtw2

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        k = x.shape[1]
        return np.broadcast_to(-self._wtw2, (x.shape[0], k, k)).copy()

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v, g = self.local_value_gradient(x)
        return v, g, self.local_hessian(x)


class TaskFrameBarrier(Barrier):
    """The tube around demonstration states measured in a per-phase frame (module docstring).

    ``b_T(s) = d^2 - min_{j in D_p} ||W ((s - A) - r_j)||^2`` with ``(A, p)`` the frame set by
    :meth:`set_frame`: one :class:`TaskSpaceBarrier` (KD-tree) per phase over that phase's
    relative states, queried at ``s - A``.

    Parameters
    ----------
    relative_states:
        ``(M, k)`` demonstration states minus their anchors, in the coordinates selected by
        ``state_indices``.
    phases:
        ``(M,)`` the phase of each state (non-negative integers).
    radius, scale, state_indices:
        As for :class:`TaskSpaceBarrier` (the same ``W`` in every phase).
    phase_names:
        A name per phase index (for messages); default ``"0", "1", ...``.

    The frame starts at the first phase with demonstrations and anchor ``0``.

    >>> import numpy as np
    >>> rel = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    >>> bt = TaskFrameBarrier(rel, [0, 1], radius=0.5)
    >>> bt.set_frame(np.array([5.0, 0.0, 0.0]), 1)
    True
    >>> round(float(bt.value(np.array([5.9, 0.1, 0.0]))), 6)  # phase 1's state, now at x = 5
    0.23
    """

    def __init__(
        self,
        relative_states: np.ndarray,
        phases: np.ndarray | Sequence[int],
        radius: float,
        scale: np.ndarray | Sequence[float] | None = None,
        state_indices: Sequence[int] | None = None,
        phase_names: Sequence[str] | None = None,
    ):
        rel = np.asarray(relative_states, dtype=float)
        if rel.ndim != 2 or rel.shape[0] == 0:
            raise ValueError(
                f"relative_states must have shape (M, k) with M >= 1, got {rel.shape}")
        ph = np.asarray(phases)
        if ph.shape != (rel.shape[0],) or not np.issubdtype(ph.dtype, np.integer) or (
                ph.min() < 0):
            raise ValueError(
                f"phases must be {rel.shape[0]} non-negative integers (one per state), got "
                f"shape {ph.shape} dtype {ph.dtype}")
        k = rel.shape[1]
        idx = tuple(range(k)) if state_indices is None else tuple(state_indices)
        super().__init__(idx, behavioural=True)
        n_phases = int(ph.max()) + 1
        names = tuple(str(i) for i in range(n_phases)) if phase_names is None else tuple(
            str(n) for n in phase_names)
        if len(names) < n_phases:
            raise ValueError(f"phase_names has {len(names)} names but phases go up to "
                             f"{n_phases - 1}")
        self.phase_names = names
        #: The tube of each phase that has demonstration states.
        self.tubes: dict[int, TaskSpaceBarrier] = {
            int(p): TaskSpaceBarrier(rel[ph == p], radius, scale=scale, state_indices=idx)
            for p in np.unique(ph)
        }
        first = min(self.tubes)
        self.radius = self.tubes[first].radius
        self.scale = self.tubes[first].scale
        self.anchor = np.zeros(k)
        self._anchor_values = self.anchor.tolist()
        self.phase = first
        self._tube = self.tubes[first]

    def set_frame(self, anchor: np.ndarray, phase: int) -> bool:
        """Measure from ``anchor (k,)`` (model-state coordinates) against the demonstrations
        of ``phase``; returns whether the frame changed.

        Raises:
            ValueError: a wrong-sized or non-finite anchor, or a phase no demonstration
                reached (there is no tube to keep the state in).
        """
        a = np.asarray(anchor, dtype=float)
        values = a.tolist() if a.shape == self.anchor.shape else None
        # (a finite sum has no NaN or inf; lists compare faster than small arrays: every step)
        if values is None or not math.isfinite(sum(values)):
            raise ValueError(f"anchor must be finite with shape {self.anchor.shape}, got {a!r}")
        p = int(phase)
        if p == self.phase and values == self._anchor_values:
            return False
        tube = self.tubes.get(p)
        if tube is None:
            name = self.phase_names[p] if 0 <= p < len(self.phase_names) else str(p)
            raise ValueError(
                f"no demonstration state is in phase {p} ({name!r}); phases with states: "
                f"{[self.phase_names[q] for q in sorted(self.tubes)]}")
        self.anchor = a.copy()
        self._anchor_values = values
        self.phase = p
        self._tube = tube
        return True

    @property
    def states(self) -> np.ndarray:
        """The current phase's demonstration states in model coordinates (``A + r_j``)."""
        return self._tube.states + self.anchor

    def nearest(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled distance ``(N,)`` and nearest demonstration state ``(N, k)`` (model
        coordinates, the current frame) for ``x (N, k)``."""
        dist, near = self._tube.nearest(x - self.anchor)
        return dist, near + self.anchor

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self._tube.local_value_gradient(x - self.anchor)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        return self._tube.point_all(x - self.anchor)

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self._tube.local_hessian(x)

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._tube.local_all(x - self.anchor)
