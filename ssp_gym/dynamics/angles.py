"""Angle-aware differences of states (numpy and torch).

Roll, pitch and yaw live on the circle: the difference of two angles is taken as
``(a - b + pi) mod 2 pi - pi`` in ``[-pi, pi)``, so a step from ``pi - 0.01`` to ``-pi + 0.01``
counts as ``+0.02`` and not ``-2 pi + 0.02``. Every finite difference, training error and
uncertainty bound in :mod:`ssp_gym.dynamics` goes through :func:`state_difference`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

__all__ = ["wrap_angle", "state_difference", "state_difference_torch"]

_TWO_PI = 2.0 * math.pi


def wrap_angle(x: np.ndarray | float) -> np.ndarray:
    """Map angles to ``[-pi, pi)``."""
    return np.mod(np.asarray(x, dtype=np.float64) + math.pi, _TWO_PI) - math.pi


def state_difference(a: np.ndarray, b: np.ndarray, angle_dims: Sequence[int]) -> np.ndarray:
    """``a - b`` along the last axis, wrapped to ``[-pi, pi)`` on ``angle_dims``."""
    d = np.asarray(a, dtype=np.float64) - np.asarray(b, dtype=np.float64)
    if len(angle_dims):
        idx = list(angle_dims)
        d[..., idx] = wrap_angle(d[..., idx])
    return d


def state_difference_torch(
    a: torch.Tensor, b: torch.Tensor, angle_mask: torch.Tensor | None
) -> torch.Tensor:
    """Torch ``a - b`` wrapped where the boolean ``angle_mask`` (shape ``(n,)``) is true.

    Differentiable almost everywhere (the wrap has slope 1 except at the cut).
    """
    d = a - b
    if angle_mask is None:
        return d
    wrapped = torch.remainder(d + math.pi, _TWO_PI) - math.pi
    return torch.where(angle_mask, wrapped, d)
