"""Every barrier's value, gradient and Hessian at one state, into buffers the row builder reads.

The single-step filter (:class:`~ssp_gym.safety.SafetyFilter`) evaluates its barriers once per
state: after a step at the measured state (the "violated" check), and the next QP reuses that
evaluation. :class:`PointEvaluator` plans the evaluation once per barrier list, in four kinds:

* **compiled groups** (when numba is available, :data:`ssp_gym.kernels.JIT_ENABLED`): every
  barrier on one contiguous 3-entry slice whose ``jit_point_params()`` describes it (plain
  spheres and cylinders, the tool's shaft points over them) in one call of
  :func:`ssp_gym.kernels.point_group`, which writes the buffers directly;
* **groups**: barriers of one class on one state slice that ``Barrier.stack()`` evaluates
  together (spheres, half-spaces), their constant derivatives written once;
* **float groups**: three or more barriers on one 3-entry slice whose ``point_floats3`` gives
  exactly ``point_all``'s numbers (``Barrier.point_floats3_exact``: the cylinder, the tool's
  shaft points) are evaluated in Python floats and written with one assignment per buffer (at
  this size numpy's small-array calls cost more than the arithmetic);
* **shared groups**: barriers that are entries of one joint evaluation
  (``shared_evaluation()`` gives its owner and their index in it: the capsule pairs of two
  instruments, :mod:`ssp_gym.safety.instruments`) with one ``owner.at(x)`` call per owner and
  one write per buffer;
* **slots**: one ``point_all()`` call for each of the others.

Zones that translate (:mod:`ssp_gym.safety.motion`): :meth:`PointEvaluator.move_centers`
moves their barriers and the copies of their centres the plan holds (the compiled groups'
parameter rows, the stacked groups), without planning again.

Every kind writes the same numbers its barriers' ``point_all`` would (the plan changes only
how many numpy calls it takes; the stacked spheres' einsum may round a sum differently).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from ssp_gym import kernels
from ssp_gym.safety.barriers import Barrier

__all__ = ["PointEvaluator", "FLOAT_GROUP_MIN"]

#: Float-exact barriers on one state slice are evaluated together from this many on; fewer go
#: one by one through ``point_all`` (the list-to-buffer writes do not pay for one or two).
FLOAT_GROUP_MIN = 3

Buffers = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def state_slice(state_indices: Sequence[int]) -> tuple[slice | np.ndarray, tuple]:
    """A barrier's state entries as a slice when contiguous (faster indexing), and the index of
    its Hessian block."""
    idx = np.asarray(state_indices)
    if np.all(np.diff(idx) == 1):
        sl = slice(int(idx[0]), int(idx[-1]) + 1)
        return sl, (sl, sl)
    return idx, np.ix_(idx, idx)


def row_index(rows: Sequence[int]) -> slice | np.ndarray:
    """Buffer rows as a slice when consecutive (its writes are basic indexing, cheaper), else
    as an index array."""
    r = np.asarray(rows)
    return slice(int(r[0]), int(r[-1]) + 1) if np.all(np.diff(r) == 1) else r


class PointEvaluator:
    """The evaluation plan of ``barriers`` (module docstring) and its buffers per state size.

    ``buffers(n)`` gives ``b (r,)``, ``grad (r, n)``, ``hess (r, n, n)`` and ``hg (r, n + 1,
    n)``, of which ``grad`` and ``hess`` are views (``[hess | grad]``, as
    :class:`~ssp_gym.safety.cbf.SingleRowBuilder` takes them); entries outside each barrier's
    slice stay zero. ``evaluate(s, key)`` fills them at ``s`` and records ``key`` (the state's
    bytes) in :attr:`key`, so a caller evaluates a state once.
    """

    def __init__(self, barriers: Sequence[Barrier]) -> None:
        self.barriers = list(barriers)
        #: The state (its bytes) the buffers were last evaluated at.
        self.key: bytes | None = None
        self._bufs: dict[int, Buffers] = {}
        self._groups: list[tuple] = []
        self._slots: list[tuple] = []
        self._float_groups: list[tuple[slice | np.ndarray, int, list[Callable]]] = []
        self._jit_groups: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []
        self._shared: list[tuple] = []
        grouped: set[int] = set()
        owners: dict[tuple[int, tuple[int, ...]], tuple[object, list[int], list[tuple]]] = {}
        for i, bar in enumerate(self.barriers):
            shared = getattr(bar, "shared_evaluation", None)
            if shared is not None:
                owner, index = shared()
                key = (id(owner), tuple(bar.state_indices))
                owners.setdefault(key, (owner, [], []))[1].append(i)
                owners[key][2].append(tuple(index))
        for (_, state_idx), (owner, rows, index) in owners.items():
            sl, _ = state_slice(state_idx)
            r = np.asarray(rows)
            at = tuple(np.asarray(k) for k in zip(*index))  # per axis of the owner's arrays
            gix = (r, sl) if isinstance(sl, slice) else np.ix_(r, sl)
            hix = (r, sl, sl) if isinstance(sl, slice) else np.ix_(r, sl, sl)
            self._shared.append((owner, sl, r, at, gix, hix))
            grouped.update(rows)
        if kernels.JIT_ENABLED:
            by_start: dict[int, list[tuple[int, tuple[int, np.ndarray]]]] = {}
            for i, bar in enumerate(self.barriers):
                sl, _ = state_slice(bar.state_indices)
                spec = bar.jit_point_params()
                if spec is not None and isinstance(sl, slice) and sl.stop - sl.start == 3:
                    by_start.setdefault(sl.start, []).append((i, spec))
            for j, items in by_start.items():
                rows = np.array([i for i, _ in items], dtype=np.int64)
                kinds = np.array([spec[0] for _, spec in items], dtype=np.int64)
                params = np.array([spec[1] for _, spec in items], dtype=np.float64)
                self._jit_groups.append((j, kinds, params, rows))
                grouped.update(rows.tolist())
        by_kind: dict[tuple, list[int]] = {}
        for i, bar in enumerate(self.barriers):
            if i not in grouped:
                by_kind.setdefault((type(bar), bar.state_indices), []).append(i)
        for (kind, state_idx), rows in by_kind.items():
            stacked = kind.stack([self.barriers[i] for i in rows]) if len(rows) > 1 else None
            if stacked is None:
                continue
            grouped.update(rows)
            sl, _ = state_slice(state_idx)
            r = np.asarray(rows)
            rsl = row_index(rows)
            sidx = np.asarray(state_idx)
            if isinstance(rsl, slice) and isinstance(sl, slice):
                gix, hix = (rsl, sl), (rsl, sl, sl)
            else:
                gix, hix = np.ix_(r, sidx), np.ix_(r, sidx, sidx)
            self._groups.append((stacked, sl, rsl, gix, hix))
        floats: dict[int, list[int]] = {}  # first state index -> rows
        for i, bar in enumerate(self.barriers):
            if i in grouped:
                continue
            sl, _ = state_slice(bar.state_indices)
            if (type(bar).__dict__.get("point_floats3_exact", False) and isinstance(sl, slice)
                    and sl.stop - sl.start == 3):
                floats.setdefault(sl.start, []).append(i)
            else:
                self._slots.append(i)
        for j, rows in floats.items():
            if len(rows) >= FLOAT_GROUP_MIN:
                fns = [self.barriers[i].point_floats3 for i in rows]
                self._float_groups.append((row_index(rows), j, fns))
            else:
                self._slots.extend(rows)
        self._slots = [(i, self.barriers[i]) + state_slice(self.barriers[i].state_indices)
                       for i in sorted(self._slots)]
        # where each planned copy of a barrier's parameters lives: row -> (jit group, position)
        # and row -> stacked group index (for move_centers)
        self._jit_rows = {int(r): (g, p) for g, (_, _, _, rows) in enumerate(self._jit_groups)
                          for p, r in enumerate(rows.tolist())}
        self._stacked_rows = {int(r): g for g, grp in enumerate(self._groups)
                              for r in np.atleast_1d(np.arange(len(self.barriers))[grp[2]])}
        self._move_plans: dict[tuple[int, ...], tuple[list, list[int]]] = {}

    def move_centers(self, rows: Sequence[int], centers: np.ndarray) -> None:
        """Translate barriers ``rows`` to the zone centres ``centers`` ``(P, 3)``
        (:meth:`Barrier.set_zone_center`) and update the plan's copies of their parameters;
        the next :meth:`evaluate` is computed afresh (:attr:`key` is cleared)."""
        key = tuple(rows)
        plan = self._move_plans.get(key)
        if plan is None:  # where the copies of these rows live (once per set of rows)
            jit: dict[int, tuple[list[int], list[int]]] = {}
            restack: set[int] = set()
            for p, row in enumerate(rows):
                where = self._jit_rows.get(row)
                if where is not None:
                    pos, idx = jit.setdefault(where[0], ([], []))
                    pos.append(where[1])
                    idx.append(p)
                elif row in self._stacked_rows:
                    restack.add(self._stacked_rows[row])
            plan = self._move_plans[key] = (
                [(g, np.asarray(pos), np.asarray(idx)) for g, (pos, idx) in jit.items()],
                sorted(restack))
        for p, row in enumerate(rows):
            self.barriers[row].set_zone_center(centers[p])
        for g, pos, idx in plan[0]:
            kernels.set_centers(self._jit_groups[g][2], pos, centers[idx])
        for g in plan[1]:  # stacked copies are made again from the moved barriers
            _, sl, rsl, gix, hix = self._groups[g]
            members = [self.barriers[int(r)] for r in np.arange(len(self.barriers))[rsl]]
            stacked = type(members[0]).stack(members)
            self._groups[g] = (stacked, sl, rsl, gix, hix)
            for buf in self._bufs.values():
                buf[2][hix] = stacked.hessian
                if stacked.gradient is not None:
                    buf[1][gix] = stacked.gradient
        self.key = None

    def plan(self) -> dict[str, int]:
        """How many stacked groups, float groups, shared groups and one-by-one barriers the plan
        has."""
        return {"groups": len(self._groups), "float_groups": len(self._float_groups),
                "jit_groups": len(self._jit_groups), "shared": len(self._shared),
                "single": len(self._slots)}

    def buffers(self, n: int) -> Buffers:
        """The buffers for state size ``n`` (made on first use)."""
        buf = self._bufs.get(n)
        if buf is None:
            r = len(self.barriers)
            hg = np.zeros((r, n + 1, n))
            buf = (np.zeros(r), hg[:, n], hg[:, :n], hg)
            for stacked, _, _, gix, hix in self._groups:  # their constant derivatives
                buf[2][hix] = stacked.hessian
                if stacked.gradient is not None:
                    buf[1][gix] = stacked.gradient
            self._bufs[n] = buf
        return buf

    def evaluate(self, s: np.ndarray, key: bytes) -> None:
        """Every barrier's value, gradient and Hessian at ``s (n,)`` into the buffers."""
        b, grad, hess, hg = self.buffers(s.shape[0])
        for j, kinds, params, rows in self._jit_groups:
            if kernels.point_group(s, j, kinds, params, rows, b, hg):
                raise ValueError(
                    "tip position at the shaft's pivot: the tool geometry is undefined")
        for stacked, sl, rows, gix, _ in self._groups:
            v, gl = stacked.values_gradients(s[sl])
            b[rows] = v
            if gl is not None:  # else constant, written once into the buffer
                grad[gix] = gl
        for owner, sl, r, at, gix, hix in self._shared:
            v, gl, hl = owner.at(np.ascontiguousarray(s[sl], dtype=np.float64))
            b[r] = v[at]
            grad[gix] = gl[at]
            hess[hix] = hl[at]
        for i, bar, sl, ix in self._slots:
            v, gl, hl = bar.point_all(s[sl])
            b[i] = v
            grad[i, sl] = gl
            hess[i][ix] = hl
        if self._float_groups:
            x = s.tolist()
            for rows, j, fns in self._float_groups:
                x0, x1, x2 = x[j : j + 3]
                # each barrier's 13 numbers (value, gradient, Hessian rows) into one flat list,
                # made into one array: fewer conversions than a nested list per buffer
                flat: list[float] = []
                for fn in fns:
                    v, g, (h0, h1, h2) = fn(x0, x1, x2)
                    flat.append(v)
                    flat.extend(g)
                    flat.extend(h0)
                    flat.extend(h1)
                    flat.extend(h2)
                vals = np.array(flat).reshape(len(fns), 13)
                b[rows] = vals[:, 0]
                grad[rows, j : j + 3] = vals[:, 1:4]
                hess[rows, j : j + 3, j : j + 3] = vals[:, 4:].reshape(-1, 3, 3)
        self.key = key
