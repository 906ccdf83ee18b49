"""Exactly known control-affine systems: public examples of the
:class:`~ssp_gym.safety.protocols.ControlAffine` protocol (and the test beds of the filters),
:class:`TranslatedSystem`, any such system moved by a constant offset in its state, and
:class:`BlockDiagonalSystem`, several such systems side by side (each arm of a multi-arm robot
moving only its own state with its own action).

All accept one state ``(n,)`` or a batch ``(N, n)`` in :meth:`fg` and :meth:`fg_jacobian`.

>>> import numpy as np
>>> from ssp_gym.safety.protocols import ControlAffine
>>> isinstance(SingleIntegrator(3), ControlAffine), isinstance(DoubleIntegrator(3), ControlAffine)
(True, True)
>>> f, g = DoubleIntegrator(1).fg(np.array([0.0, 2.0]))
>>> f.tolist(), g.tolist()
([2.0, 0.0], [[0.0], [1.0]])
"""

from __future__ import annotations

import numpy as np

from ssp_gym.safety.protocols import ControlAffine

__all__ = ["SingleIntegrator", "DoubleIntegrator", "TranslatedSystem", "BlockDiagonalSystem"]


class _Linear:
    """``sdot = A s + B a`` with constant ``A``, ``B``."""

    def __init__(self, a_mat: np.ndarray, b_mat: np.ndarray):
        self.A = a_mat
        self.B = b_mat
        self.n_state, self.n_action = b_mat.shape

    def _state(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        if s.shape[-1] != self.n_state or s.ndim not in (1, 2):
            raise ValueError(
                f"state must be ({self.n_state},) or (N, {self.n_state}), got {s.shape}"
            )
        return s

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``f(s) = A s`` and ``g(s) = B``."""
        s = self._state(s)
        g = self.B if s.ndim == 1 else np.broadcast_to(self.B, s.shape[:1] + self.B.shape)
        return s @ self.A.T, g.copy()

    def fg_jacobian(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``f, g, df/ds = A, dg/ds = 0``."""
        f, g = self.fg(s)
        lead = np.asarray(s).shape[:-1]
        df = np.broadcast_to(self.A, lead + self.A.shape).copy()
        dg = np.zeros(lead + (self.n_state, self.n_action, self.n_state))
        return f, g, df, dg

    def step(self, s: np.ndarray, a: np.ndarray, dt: float, disturbance: np.ndarray | None = None):
        """Exact zero-order-hold step of ``sdot = A s + B a + d`` (held ``a`` and ``d``)."""
        u = np.asarray(a) @ self.B.T
        if disturbance is not None:
            u = u + disturbance
        return s @ self._phi(dt).T + u @ self._gam(dt).T

    def _phi(self, dt: float) -> np.ndarray:
        # A is nilpotent of order 2 for both integrators: exp(A dt) = I + A dt
        return np.eye(self.n_state) + self.A * dt

    def _gam(self, dt: float) -> np.ndarray:
        return np.eye(self.n_state) * dt + self.A * (0.5 * dt * dt)


class SingleIntegrator(_Linear):
    """``pdot = a`` in ``dim`` dimensions (state = position, action = velocity)."""

    def __init__(self, dim: int = 3):
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        super().__init__(np.zeros((dim, dim)), np.eye(dim))


class DoubleIntegrator(_Linear):
    """``pdot = v, vdot = a`` (state ``[p, v]`` of size ``2 dim``, action = acceleration)."""

    def __init__(self, dim: int = 3):
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        a_mat = np.zeros((2 * dim, 2 * dim))
        a_mat[:dim, dim:] = np.eye(dim)
        b_mat = np.zeros((2 * dim, dim))
        b_mat[dim:] = np.eye(dim)
        super().__init__(a_mat, b_mat)


class TranslatedSystem:
    """``system`` moved by ``offset`` in its state: ``sdot = f(s - offset) + g(s - offset) a``.

    A model of one robot arm fitted where that arm stood, used for an identical arm standing
    elsewhere (the two PSMs of the bimanual tasks are the single-arm PSM moved to their own
    remote centres of motion): ``offset`` is where the other stands minus where the fitted one
    stood, zero in the entries that do not move with it (angles, the jaw).

    >>> sys = TranslatedSystem(DoubleIntegrator(1), [1.0, 0.0])
    >>> sys.fg(np.array([3.0, 2.0]))[0].tolist()
    [2.0, 0.0]

    Args:
        system: any :class:`~ssp_gym.safety.protocols.ControlAffine`.
        offset: ``(n,)``, in the units of the state.
    """

    def __init__(self, system: ControlAffine, offset: np.ndarray | list[float]) -> None:
        self.system = system
        self.n_state, self.n_action = int(system.n_state), int(system.n_action)
        off = np.asarray(offset, dtype=float)
        if off.shape != (self.n_state,) or not np.all(np.isfinite(off)):
            raise ValueError(f"offset must be a finite ({self.n_state},) array, got {offset!r}")
        self.offset = off

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``f(s - offset)`` and ``g(s - offset)`` of the system."""
        return self.system.fg(np.asarray(s, dtype=float) - self.offset)

    def fg_jacobian(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``f, g, df/ds, dg/ds`` of the system at ``s - offset`` (a translation leaves the
        Jacobians as they are)."""
        return self.system.fg_jacobian(np.asarray(s, dtype=float) - self.offset)


class BlockDiagonalSystem:
    """Several control-affine systems side by side: the state is their states concatenated, the
    action their actions, and system ``k``'s state moves with its own action only, so ``f`` is
    the stacked ``f_k`` and ``g`` (and every Jacobian) is block-diagonal.

    What a multi-arm robot is to a filter over all its arms: each arm's own model, placed where
    that arm stands (:class:`TranslatedSystem`), one QP over the whole action.

    >>> sys = BlockDiagonalSystem([SingleIntegrator(2), SingleIntegrator(1)])
    >>> f, g = sys.fg(np.array([1.0, 2.0, 3.0]))
    >>> sys.n_state, sys.n_action, g.tolist()
    (3, 3, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])

    Args:
        systems: the blocks (any :class:`~ssp_gym.safety.protocols.ControlAffine`, at least one).
    """

    def __init__(self, systems: list[ControlAffine]) -> None:
        if not systems:
            raise ValueError("BlockDiagonalSystem needs at least one system")
        self.systems = list(systems)
        ns = [int(m.n_state) for m in self.systems]
        na = [int(m.n_action) for m in self.systems]
        self.n_state, self.n_action = sum(ns), sum(na)
        self._s = np.cumsum([0, *ns])
        self._a = np.cumsum([0, *na])

    def _state(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        if s.ndim not in (1, 2) or s.shape[-1] != self.n_state:
            raise ValueError(
                f"state must be ({self.n_state},) or (N, {self.n_state}), got {s.shape}")
        return s

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``f`` ``(..., n)`` stacked and ``g`` ``(..., n, m)`` block-diagonal."""
        s = self._state(s)
        lead = s.shape[:-1]
        f = np.empty(lead + (self.n_state,))
        g = np.zeros(lead + (self.n_state, self.n_action))
        for k, m in enumerate(self.systems):
            s0, s1, a0, a1 = self._s[k], self._s[k + 1], self._a[k], self._a[k + 1]
            fk, gk = m.fg(s[..., s0:s1])
            f[..., s0:s1] = fk
            g[..., s0:s1, a0:a1] = gk
        return f, g

    def fg_jacobian(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``f, g`` and their Jacobians ``df/ds`` ``(..., n, n)``, ``dg/ds`` ``(..., n, m, n)``,
        zero outside the blocks."""
        s = self._state(s)
        lead = s.shape[:-1]
        n, m_ = self.n_state, self.n_action
        f = np.empty(lead + (n,))
        g = np.zeros(lead + (n, m_))
        df = np.zeros(lead + (n, n))
        dg = np.zeros(lead + (n, m_, n))
        for k, m in enumerate(self.systems):
            s0, s1, a0, a1 = self._s[k], self._s[k + 1], self._a[k], self._a[k + 1]
            fk, gk, dfk, dgk = m.fg_jacobian(s[..., s0:s1])
            f[..., s0:s1] = fk
            g[..., s0:s1, a0:a1] = gk
            df[..., s0:s1, s0:s1] = dfk
            dg[..., s0:s1, a0:a1, s0:s1] = dgk
        return f, g, df, dg
