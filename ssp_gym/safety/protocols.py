"""The interface between a dynamics model and the safety filters.

Any control-affine system ``sdot = f(s) + g(s) a`` can be filtered if it offers this protocol:
the learned Neural ODE's fast numpy route (:mod:`ssp_gym.dynamics`) implements it, and so does a
hand-written model such as a point mass. ``safety/`` depends only on this protocol, never on torch.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class ControlAffine(Protocol):
    """A control-affine system ``sdot = f(s) + g(s) a`` evaluated in numpy.

    Shapes: one state ``s`` of shape ``(n,)`` gives ``f`` of shape ``(n,)`` and ``g`` of shape
    ``(n, m)``; a batch of shape ``(N, n)`` gives ``(N, n)`` and ``(N, n, m)``.
    """

    n_state: int
    n_action: int

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Return ``f(s)`` and ``g(s)``."""
        ...

    def fg_jacobian(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return ``f, g, df/ds, dg/ds`` for one state.

        ``df/ds`` has shape ``(n, n)`` (``[i, j] = d f_i / d s_j``) and ``dg/ds`` shape
        ``(n, m, n)`` (``[i, k, j] = d g_ik / d s_j``).
        """
        ...
