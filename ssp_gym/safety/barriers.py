"""Barrier functions ``b(s)`` with value, analytic gradient and Hessian.

A barrier describes a safe set ``{s : b(s) >= 0}``. Every barrier here acts on a selectable slice
of the state (``state_indices``; the tool position, the first three entries of the 6-D pose, by
default) and returns derivatives with respect to the *full* state, zero outside the slice, so the
CBF rows of :mod:`ssp_gym.safety.cbf` can use them directly.

Shapes: one state ``(n,)`` gives a scalar value, a gradient ``(n,)`` and a Hessian ``(n, n)``;
a batch ``(N, n)`` gives ``(N,)``, ``(N, n)`` and ``(N, n, n)``.

Adding your own barrier: subclass :class:`Barrier` and implement
:meth:`Barrier.local_value_gradient` on the sliced coordinates ``x`` of shape ``(N, k)``.
The Hessian (used by the robust rows) defaults to central finite differences of your gradient;
override :meth:`Barrier.local_hessian` (or :meth:`Barrier.local_all`) if you have it analytically.
The single-step filter calls :meth:`Barrier.point_all` once per barrier and step; several
barriers of one class can instead be evaluated together by returning a
:class:`StackedBarriers` from the class method :meth:`Barrier.stack` (as
:class:`~ssp_gym.safety.shapes.Sphere` does). The geometric zones live in
:mod:`ssp_gym.safety.shapes`.

>>> import numpy as np
>>> from ssp_gym.safety import Barrier
>>> class Below(Barrier):
...     '''Safe where ``x[0] <= limit``.'''
...     def __init__(self, limit, state_indices=(0, 1, 2)):
...         super().__init__(state_indices)
...         self.limit = float(limit)
...     def local_value_gradient(self, x):
...         grad = np.zeros_like(x)
...         grad[:, 0] = -1.0
...         return self.limit - x[:, 0], grad
>>> float(Below(0.5).value(np.array([0.2, 0.0, 0.0, 0.0, 0.0, 0.0])))
0.3

:class:`Union` groups zones; safe means outside every one of them. The filter gives each zone its
own QP row (the intersection of the per-zone safe sets is exactly "outside all", and each row keeps
its own smooth barrier, unlike a min over zones, which is not differentiable where zones overlap).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator, Sequence

import numpy as np

__all__ = [
    "Barrier",
    "StackedBarriers",
    "Union",
    "HighOrderBarrier",
    "InactiveBarrier",
    "flatten_barriers",
    "check_vector",
    "check_positive",
]

ArrayLike = np.ndarray | Sequence[float]


def check_vector(name: str, value: ArrayLike, size: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 1 or (size is not None and arr.shape[0] != size):
        want = f"shape ({size},)" if size is not None else "a 1-D array"
        raise ValueError(f"{name} must be {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


def check_positive(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value}")
    return v


class StackedBarriers:
    """Several barriers of one kind on the same state slice, evaluated in one numpy pass.

    What :meth:`Barrier.stack` returns; the single-step filter evaluates the rows of those
    barriers with it instead of one :meth:`Barrier.point_all` call each (same mathematics).
    ``hessian`` ``(q, k, k)`` is constant; so is ``gradient`` ``(q, k)`` when it is not ``None``
    (then :meth:`values_gradients` returns ``None`` for the gradients).
    """

    hessian: np.ndarray
    gradient: np.ndarray | None = None

    def values_gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Values ``(q,)`` and gradients ``(q, k)`` (or ``None`` if constant) at ``x (k,)``."""
        raise NotImplementedError


class Barrier(ABC):
    """Base class of all barrier functions (safe set ``b(s) >= 0``).

    Parameters
    ----------
    state_indices:
        Which entries of the state the barrier reads (``(0, 1, 2)``: the position).
    behavioural:
        ``False`` for a spatial barrier (a no-go zone: never relaxed by the filter), ``True`` for
        a behavioural one such as the task-space barrier (relaxed first when the QP is infeasible).
    """

    behavioural: bool = False
    #: Set (on the class itself: it is not inherited) by a barrier on three state entries whose
    #: ``point_floats3(x0, x1, x2)`` returns exactly :meth:`point_all`'s numbers as a float, a
    #: 3-tuple and nested 3-tuples; the single-step filter then evaluates it without small
    #: arrays. A subclass that changes ``point_all`` does not claim it by accident.
    point_floats3_exact: bool = False

    def __init__(self, state_indices: Sequence[int] = (0, 1, 2), behavioural: bool = False):
        idx = np.asarray(state_indices, dtype=int)
        if idx.ndim != 1 or idx.size == 0 or np.any(idx < 0) or np.unique(idx).size != idx.size:
            raise ValueError(
                f"state_indices must be distinct non-negative integers, got {state_indices}"
            )
        self.state_indices: tuple[int, ...] = tuple(int(i) for i in idx)
        self._idx = idx
        self.behavioural = bool(behavioural)

    # --- what a subclass implements (on sliced coordinates x of shape (N, k)) ---------------
    @abstractmethod
    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Value ``(N,)`` and gradient ``(N, k)`` on the sliced coordinates ``x`` ``(N, k)``."""

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        """Hessian ``(N, k, k)``; default: central differences of the analytic gradient."""
        n, k = x.shape
        step = 1e-6 * np.maximum(1.0, np.abs(x))
        hess = np.empty((n, k, k))
        for j in range(k):
            xp = x.copy()
            xm = x.copy()
            xp[:, j] += step[:, j]
            xm[:, j] -= step[:, j]
            gp = self.local_value_gradient(xp)[1]
            gm = self.local_value_gradient(xm)[1]
            hess[:, :, j] = (gp - gm) / (2.0 * step[:, j : j + 1])
        return 0.5 * (hess + np.swapaxes(hess, 1, 2))

    def local_all(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value, gradient and Hessian on the sliced coordinates in one call."""
        v, g = self.local_value_gradient(x)
        return v, g, self.local_hessian(x)

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        """Value, gradient ``(k,)`` and Hessian ``(k, k)`` at one sliced point ``x (k,)``.

        The single-step filter's hot path; built-in barriers override it with a version that
        makes few numpy calls. The default goes through :meth:`local_all`.
        """
        v, g, h = self.local_all(x[None])
        return float(v[0]), g[0], h[0]

    def jit_point_params(self) -> tuple[int, np.ndarray] | None:
        """``(kind, parameter row)`` for the compiled point kernel of the single-step filter
        (:mod:`ssp_gym.kernels`), or ``None`` (the default): the barrier is not one the
        kernel computes, and the filter evaluates it through :meth:`point_all`. Built-in
        spheres, cylinders and shaft points on three state entries return one; the kernel's
        numbers are :meth:`point_all`'s."""
        return None

    @classmethod
    def stack(cls, barriers: Sequence[Barrier]) -> StackedBarriers | None:
        """``barriers`` (instances of this class on the same ``state_indices``) as one
        :class:`StackedBarriers`, or ``None``: the default, they are evaluated one by one."""
        return None

    # --- zones that translate (see ssp_gym.safety.motion) ----------------------------------
    #: Set (on the class) by a barrier of the form ``b(x) = B(x - c)`` on its state slice, whose
    #: derivative with respect to the zone centre ``c`` is therefore ``-grad b``: the moving
    #: rows of :mod:`ssp_gym.safety.motion` then take it from the gradient buffer directly.
    center_gradient_is_minus_gradient: bool = False

    def zone_center(self) -> np.ndarray | None:
        """The centre ``(3,)`` of the zone this barrier keeps out of, when the barrier moves
        with it (``b(x, c)`` depends on the zone only through a translation ``c``), else
        ``None`` (the default: a barrier that cannot be translated)."""
        return None

    def set_zone_center(self, center: np.ndarray) -> None:
        """Translate the barrier's zone to ``center`` ``(3,)`` (finite; checked by the caller,
        :meth:`ssp_gym.safety.SafetyFilter.set_zone_motion`)."""
        raise TypeError(f"{type(self).__name__} cannot be translated (zone_center() is None)")

    def center_gradient(self, x: np.ndarray, grad: np.ndarray) -> np.ndarray:
        """``d b / d c`` ``(3,)`` at the sliced point ``x`` ``(k,)``, where the barrier's own
        gradient is ``grad`` ``(k,)``: how the value changes when the zone centre moves (the
        time-varying CBF term is ``d b / d c . v``)."""
        if self.center_gradient_is_minus_gradient:
            return -grad
        raise TypeError(f"{type(self).__name__} cannot be translated (zone_center() is None)")

    # --- public API on full states -------------------------------------------------------------
    def _slice(self, s: np.ndarray) -> tuple[np.ndarray, bool]:
        s = np.asarray(s, dtype=float)
        single = s.ndim == 1
        if s.ndim not in (1, 2):
            raise ValueError(f"state must have shape (n,) or (N, n), got {s.shape}")
        s2 = s[None, :] if single else s
        if s2.shape[1] <= self._idx.max():
            raise ValueError(
                f"state has {s2.shape[1]} entries but the barrier reads indices "
                f"{self.state_indices}; pass the full state or change state_indices"
            )
        if not np.all(np.isfinite(s2)):
            raise ValueError("state contains NaN or inf")
        return s2, single

    def value(self, s: ArrayLike) -> np.ndarray:
        """``b(s)``: a scalar (as a 0-d array) for ``(n,)``, ``(N,)`` for ``(N, n)``."""
        s2, single = self._slice(np.asarray(s))
        v = self.local_value_gradient(s2[:, self._idx])[0]
        return v[0] if single else v

    def gradient(self, s: ArrayLike) -> np.ndarray:
        """``db/ds`` with respect to the full state (zero outside ``state_indices``)."""
        s2, single = self._slice(np.asarray(s))
        g = np.zeros_like(s2)
        g[:, self._idx] = self.local_value_gradient(s2[:, self._idx])[1]
        return g[0] if single else g

    def hessian(self, s: ArrayLike) -> np.ndarray:
        """``d2b/ds2`` with respect to the full state (zero outside ``state_indices``)."""
        s2, single = self._slice(np.asarray(s))
        n = s2.shape[1]
        h = np.zeros((s2.shape[0], n, n))
        h[:, self._idx[:, None], self._idx[None, :]] = self.local_hessian(s2[:, self._idx])
        return h[0] if single else h

    def evaluate(self, s: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value ``(N,)``, full gradient ``(N, n)`` and full Hessian ``(N, n, n)`` of a batch."""
        s2, _ = self._slice(np.asarray(s))
        n = s2.shape[1]
        v, gl, hl = self.local_all(s2[:, self._idx])
        g = np.zeros_like(s2)
        g[:, self._idx] = gl
        h = np.zeros((s2.shape[0], n, n))
        h[:, self._idx[:, None], self._idx[None, :]] = hl
        return v, g, h

    def __iter__(self) -> Iterator[Barrier]:
        yield self


class Union:
    """Several no-go zones; safe means outside every one of them.

    The filter gives each zone its own CBF row (iterate a ``Union`` to get them); ``value`` is the
    exact but non-smooth ``min`` over the zones, for reporting.

    >>> import numpy as np
    >>> zones = Union(Sphere([0, 0, 0], 0.1), Sphere([0.15, 0, 0], 0.1))
    >>> len(list(zones))
    2
    >>> float(zones.value(np.array([0.5, 0.0, 0.0]))) > 0
    True
    """

    def __init__(self, *zones: Barrier | Union):
        flat = flatten_barriers(zones)
        if not flat:
            raise ValueError("a Union needs at least one zone")
        self.zones: list[Barrier] = flat

    def __iter__(self) -> Iterator[Barrier]:
        return iter(self.zones)

    def __len__(self) -> int:
        return len(self.zones)

    def value(self, s: ArrayLike) -> np.ndarray:
        """``min`` over the zones of their barrier values."""
        return np.min(np.stack([z.value(s) for z in self.zones]), axis=0)


def flatten_barriers(items: Barrier | Union | Sequence[Barrier | Union]) -> list[Barrier]:
    """Flatten barriers, unions and nested sequences into a list of barriers."""
    if isinstance(items, Barrier):
        return [items]
    out: list[Barrier] = []
    for it in items:
        if isinstance(it, Barrier):
            out.append(it)
        elif isinstance(it, Union):
            out.extend(it.zones)
        elif isinstance(it, (list, tuple)):
            out.extend(flatten_barriers(it))
        else:
            raise ValueError(f"expected a Barrier or Union, got {type(it).__name__}")
    return out


class HighOrderBarrier(Barrier):
    """Relative-degree-2 extension ``psi(s) = grad b(p) . v + alpha b(p)`` of a position barrier.

    For a double integrator (state ``[p, v]``, action = acceleration) a position barrier has no
    direct dependence on the action (``L_g b = 0``). ``psi >= 0`` kept invariant by the CBF
    condition gives ``db/dt + alpha b >= 0`` and hence ``b >= 0`` (a high-order CBF) provided
    the start has ``psi >= 0`` and ``b >= 0``.

    Parameters
    ----------
    base:
        The position barrier (its ``state_indices`` are the position entries).
    velocity_indices:
        Where ``dp/dt`` sits in the state.
    alpha:
        Class-K gain of the inner condition (1/s).

    >>> import numpy as np
    >>> hob = HighOrderBarrier(Sphere([0, 0, 0], 0.5), velocity_indices=(3, 4, 5), alpha=2.0)
    >>> float(hob.value(np.array([1.0, 0, 0, -1.0, 0, 0])))  # 2*1*(-1) + 2*0.75
    -0.5
    """

    def __init__(self, base: Barrier, velocity_indices: Sequence[int], alpha: float):
        pos = base.state_indices
        vel = tuple(int(i) for i in velocity_indices)
        if len(vel) != len(pos):
            raise ValueError(
                f"velocity_indices {vel} must have as many entries as the base barrier's "
                f"state_indices {pos}"
            )
        super().__init__(pos + vel, behavioural=base.behavioural)
        self.base = base
        self.alpha = check_positive("alpha", alpha)
        self._k = len(pos)

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        k = self._k
        p, v = x[:, :k], x[:, k:]
        b, gb, hb = self.base.local_all(p)
        val = np.einsum("ij,ij->i", gb, v) + self.alpha * b
        grad = np.concatenate([np.einsum("ijk,ij->ik", hb, v) + self.alpha * gb, gb], axis=1)
        return val, grad


class InactiveBarrier(Barrier):
    """A barrier that is always satisfied (``b = 1``, zero derivatives): a padding row.

    Its CBF row is ``0 . a <= gamma``, which every action meets, so it never changes the QP.
    """

    def local_value_gradient(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return np.ones(x.shape[0]), np.zeros_like(x)

    def local_hessian(self, x: np.ndarray) -> np.ndarray:
        k = x.shape[1]
        return np.zeros((x.shape[0], k, k))

    def point_all(self, x: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
        k = x.shape[0]
        return 1.0, np.zeros(k), np.zeros((k, k))

    def __repr__(self) -> str:
        return "InactiveBarrier()"
