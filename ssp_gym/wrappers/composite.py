"""One control-affine model for a joint QP from a full-pose and a position-only model.

The paper learns two Neural ODEs: the full pose ``sdot = f(s) + g(s) a`` (for the behavioural
barrier) and the position only ``xdot = f(x) + g(x) u`` (for the spatial barriers). A joint QP
needs one state and one action, so :class:`CompositeControlAffine` uses the full model's state
and action and takes the position rows from the position model: ``xdot = f_pos(x) + g_pos(x) u``
with ``u`` the position entries of the action. Spatial rows therefore see no coupling to the
angles (as with the position model alone) while the behavioural rows see the whole pose. The
error bounds are combined the same way (position dimensions from the position model).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["CompositeControlAffine"]


class CompositeControlAffine:
    """``ControlAffine`` over the full model's state whose position rows come from ``position``.

    Both models must carry their selections (``state_indices``, ``action_indices`` into the env's
    observation and action), as :class:`~ssp_gym.dynamics.FastControlAffine` does; the position
    model's selections must be contained in the full model's.
    """

    def __init__(self, full: Any, position: Any) -> None:
        fs, fa = list(full.state_indices), list(full.action_indices)
        ps, pa = list(position.state_indices), list(position.action_indices)
        if not set(ps) <= set(fs) or not set(pa) <= set(fa):
            raise ValueError(
                f"the position model reads observation {ps} / action {pa}, which the full model "
                f"(observation {fs} / action {fa}) does not contain"
            )
        self.full = full
        self.position = position
        self.n_state = full.n_state
        self.n_action = full.n_action
        self.state_indices = tuple(fs)
        self.action_indices = tuple(fa)
        self.control_dt = full.control_dt
        self.angle_dims = getattr(full, "angle_dims", ())
        self._ps = np.array([fs.index(i) for i in ps])
        self._pa = np.array([fa.index(i) for i in pa])
        self._g_block = np.ix_(self._ps, self._pa)
        self._dg_block = np.ix_(self._ps, self._pa, self._ps)
        self._df_block = np.ix_(self._ps, self._ps)

    def bounds_arrays(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``e_sdot`` and ``e_s`` over the full state, position entries from the position model."""
        fb, pb = getattr(self.full, "bounds", None), getattr(self.position, "bounds", None)
        if fb is None or pb is None:
            return None, None
        e_sdot = np.array(fb.e_sdot, dtype=np.float64)
        e_s = np.array(fb.e_s, dtype=np.float64)
        e_sdot[self._ps] = pb.e_sdot
        e_s[self._ps] = pb.e_s
        return e_sdot, e_s

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=np.float64)
        if s.ndim != 1:
            f, g = self.full.fg(s)
            fp, gp = self.position.fg(s[:, self._ps])
            f = f.copy()
            g = g.copy()
            f[:, self._ps] = fp
            g[:, self._ps, :] = 0.0
            g[:, self._ps[:, None], self._pa[None, :]] = gp
            return f, g
        f, g = self.full.fg(s)
        fp, gp = self.position.fg(s[self._ps])
        f[self._ps] = fp
        g[self._ps, :] = 0.0
        g[self._g_block] = gp
        return f, g

    def fg_jacobian(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        s = np.asarray(s, dtype=np.float64)
        if s.ndim != 1:
            raise ValueError(f"fg_jacobian takes one state (n,), got {s.shape}")
        f, g, df, dg = self.full.fg_jacobian(s)
        fp, gp, dfp, dgp = self.position.fg_jacobian(s[self._ps])
        f[self._ps] = fp
        g[self._ps, :] = 0.0
        g[self._g_block] = gp
        df[self._ps, :] = 0.0
        df[self._df_block] = dfp
        dg[self._ps] = 0.0
        dg[self._dg_block] = dgp
        return f, g, df, dg
