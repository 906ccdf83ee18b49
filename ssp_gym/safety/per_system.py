"""Barrier rows whose parameters differ per system of a batch (a vector env's sub-envs).

:class:`PerSystemBarrier` holds one member barrier per system; the batched filter
(:class:`~ssp_gym.safety.batch.BatchSafetyFilter`) evaluates row ``i`` of a batch with member
``i``. Systems with fewer rows than others get :class:`~ssp_gym.safety.barriers.InactiveBarrier`
members (always satisfied).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym import kernels
from ssp_gym.safety.barriers import Barrier
from ssp_gym.safety.shapes import Sphere

__all__ = ["PerSystemBarrier", "same_barrier"]


class PerSystemBarrier(Barrier):
    """One barrier row of a batch whose parameters differ per system.

    Evaluated on a batch ``(N, n)``, row ``i`` uses ``members[i]`` (sub-env ``i``'s zone). All
    members must read the same ``state_indices`` and agree on ``behavioural``. Replace a member
    with :meth:`set` when its sub-env starts a new episode.

    Evaluation is grouped, all exact: members equal to each other (e.g. the same workspace wall
    in every sub-env) in one vectorised call of the first; :class:`~ssp_gym.safety.Sphere` s
    (any centres and radii) by their closed form on stacked parameters; members the compiled
    point kernel computes (``jit_point_params()``: cylinders, shaft points on three state
    entries) in one :func:`ssp_gym.kernels.point_rows` call, with :meth:`point_all`'s numbers;
    the rest member by member through their single-point ``point_all``.

    >>> import numpy as np
    >>> from ssp_gym.safety import Sphere
    >>> bar = PerSystemBarrier([Sphere([0, 0, 0], 0.1), Sphere([1, 0, 0], 0.1)])
    >>> bar.value(np.array([[0.2, 0, 0], [1.2, 0, 0]])).round(6).tolist()
    [0.03, 0.03]
    """

    def __init__(self, members: Sequence[Barrier]) -> None:
        members = list(members)
        if not members:
            raise ValueError("PerSystemBarrier needs one barrier per system")
        super().__init__(members[0].state_indices, behavioural=members[0].behavioural)
        self.members: list[Barrier] = []
        for m in members:
            self._check(m)
            self.members.append(m)
        self._groups: list[tuple[str, np.ndarray, Any]] | None = None
        self._last: tuple[bytes, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        #: Systems whose member has been translated (never grouped as "same" as another).
        self._moved: set[int] = set()

    def _check(self, member: Barrier) -> None:
        if member.state_indices != self.state_indices or member.behavioural != self.behavioural:
            raise ValueError(
                f"every member must read state {self.state_indices} and have behavioural="
                f"{self.behavioural}; got {member!r} ({member.state_indices}, "
                f"{member.behavioural})"
            )

    def set(self, i: int, member: Barrier) -> None:
        """Use ``member`` for system ``i`` from now on."""
        self._check(member)
        self.members[i] = member
        self._moved.discard(i)
        self._groups = None
        self._last = None

    def move_members(self, systems: Sequence[int], centers: np.ndarray) -> None:
        """Translate the zones of the members of ``systems`` to ``centers`` ``(P, 3)`` (moving
        zones, :mod:`ssp_gym.safety.motion`; each member must have a ``zone_center()``),
        updating the grouped copies of their parameters."""
        regroup = False
        for i in systems:
            if i not in self._moved:
                self._moved.add(i)
                regroup = True  # it may sit in a "same" group: plan the groups again
        for p, i in enumerate(systems):
            self.members[i].set_zone_center(centers[p])
        if regroup or self._groups is None:
            self._groups = None
        else:
            moved = {i: p for p, i in enumerate(systems)}
            for kind, rows, data in self._groups:
                hit = [(k, moved[r]) for k, r in enumerate(rows.tolist()) if r in moved]
                if not hit:
                    continue
                pos, idx = [k for k, _ in hit], [q for _, q in hit]
                if kind == "sphere":
                    data[0][pos] = centers[idx]
                elif kind == "kernel":
                    kernels.set_centers(data[1], np.asarray(pos), centers[idx])
                # "point" members are read directly; moved members are never in "same"
        self._last = None

    def center_gradients(self, x: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``d b / d c`` ``(N, 3)`` of every system's member at its row of ``x`` ``(N, 3)``,
        ``grad`` ``(N, 3)`` its gradient there (zero for members that cannot be translated)."""
        out = np.zeros((len(self.members), 3))
        for i, member in enumerate(self.members):
            if member.zone_center() is not None:
                out[i] = member.center_gradient(x[i], grad[i])
        return out

    def _group(self) -> list[tuple[str, np.ndarray, Any]]:
        """``(kind, rows, data)`` groups: ``"same"`` (data: the barrier), ``"sphere"`` (data:
        centres and radii), ``"kernel"`` (data: the kernel's kinds and parameter rows) and
        ``"point"`` (data: the members)."""
        if self._groups is not None:
            return self._groups
        groups: list[tuple[str, np.ndarray, Any]] = []
        left = list(range(len(self.members)))
        spheres: list[int] = []
        points: list[int] = []
        compiled: list[tuple[int, tuple[int, np.ndarray]]] = []
        use_kernel = kernels.JIT_ENABLED and len(self.state_indices) == 3
        while left:
            i = left.pop(0)
            first = self.members[i]
            same = [i] if i in self._moved else [i] + [
                j for j in left if j not in self._moved and same_barrier(first, self.members[j])]
            left = [j for j in left if j not in same]
            if len(same) > 1:
                groups.append(("same", np.array(same), first))
            elif type(first) is Sphere:
                spheres.append(i)
            elif use_kernel and (spec := first.jit_point_params()) is not None:
                compiled.append((i, spec))
            else:
                points.append(i)
        if spheres:
            members = [self.members[i] for i in spheres]
            groups.append(("sphere", np.array(spheres), (
                np.stack([m.center for m in members]), np.array([m.radius for m in members]))))
        if compiled:
            groups.append(("kernel", np.array([i for i, _ in compiled]), (
                np.array([spec[0] for _, spec in compiled], dtype=np.int64),
                np.array([spec[1] for _, spec in compiled], dtype=np.float64))))
        if points:
            groups.append(("point", np.array(points), [self.members[i] for i in points]))
        self._groups = groups
        return groups

    def _rows(self, x: np.ndarray) -> None:
        if x.shape[0] != len(self.members):
            raise ValueError(
                f"a PerSystemBarrier of {len(self.members)} systems got a batch of {x.shape[0]}"
            )

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, gradient and Hessian of every system's member at its row of ``x (N, k)``.

        The last batch's result is kept (read-only arrays): the vector filter evaluates each
        state twice, for the status after a step and for the rows of the next step's QP, and
        the second call returns the first's numbers without computing them again."""
        self._rows(x)
        key = np.ascontiguousarray(x, dtype=np.float64).tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        out = self._compute_all(x)
        for a in out:
            a.setflags(write=False)
        self._last = (key, out)
        return out

    def _compute_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, k = x.shape
        v = np.empty(n)
        g = np.empty((n, k))
        h = np.empty((n, k, k))
        for kind, rows, data in self._group():
            if kind == "same":
                v[rows], g[rows], h[rows] = data.local_all(x[rows])
            elif kind == "sphere":
                centers, radii = data
                w = x[rows] - centers
                v[rows] = np.einsum("ij,ij->i", w, w) - radii**2
                g[rows] = 2.0 * w
                h[rows] = 2.0 * np.eye(k)
            elif kind == "kernel":
                kinds, params = data
                bk = np.empty(rows.shape[0])
                hg = np.empty((rows.shape[0], 4, 3))
                if kernels.point_rows(np.ascontiguousarray(x[rows], dtype=np.float64), kinds,
                                      params, bk, hg):
                    raise ValueError(
                        "tip position at the shaft's pivot: the tool geometry is undefined")
                v[rows], g[rows], h[rows] = bk, hg[:, 3], hg[:, :3]
            else:
                for r, member in zip(rows.tolist(), data):
                    v[r], g[r], h[r] = member.point_all(x[r])
        return v, g, h

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        v, g, _ = self.local_all(x)
        return v, g

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        return self.local_all(x)[2]

    def __repr__(self) -> str:
        return f"PerSystemBarrier({self.members!r})"


def same_barrier(a: Barrier, b: Barrier) -> bool:
    """Whether two barriers are the same function (same class, equal attributes)."""
    if a is b:
        return True
    if type(a) is not type(b):
        return False
    va, vb = vars(a), vars(b)
    if va.keys() != vb.keys():
        return False
    for key, x in va.items():
        y = vb[key]
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (np.shape(x) == np.shape(y) and np.array_equal(x, y)):
                return False
        elif isinstance(x, (int, float, str, bool, tuple, type(None))):
            if x != y:
                return False
        elif x is not y:
            return False
    return True
