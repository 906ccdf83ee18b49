"""The boundaries of the safety core: what it asks of a model and of an environment.

* :class:`ControlAffine`: any control-affine system ``sdot = f(s) + g(s) a`` can be filtered if
  it offers this protocol: the learned Neural ODE's fast numpy route (:mod:`ssp_gym.dynamics`)
  implements it, and so does a hand-written model such as a point mass. ``safety/`` depends
  only on this protocol, never on torch.
* :class:`SafetyEnv`: what the safety wrappers (:mod:`ssp_gym.wrappers`) may read from an
  environment: its current zones (with a version number), its checked tool points, workspace,
  control period and plant configuration. Plain data and numpy: no Gymnasium, no PyBullet.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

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


@runtime_checkable
class SafetyEnv(Protocol):
    """What a safety layer may ask of an environment (the env side of the contract).

    The wrappers of :mod:`ssp_gym.wrappers` read an env only through these names (on
    ``env.unwrapped``); every SSP env implements them, and any other env that does gets the
    same defaults (its zones and walls as barriers, its checked tool points, its plant checked
    against the model's). An env without them is filtered with the barriers given explicitly.

    Attributes:
        control_dt: seconds between control steps (the action is held that long).
        zones_version: a counter the env increases whenever its no-go zones change (a reset that
            places new zones, ``set_nogo``); a filter rebuilds its zone barriers when it differs
            from the one it built them for, so it never enforces a stale copy.
        workspace_low, workspace_high: ``(3,)`` corners of the box the env keeps the tool
            position in (metres); ``None`` when it has none.
    """

    control_dt: float
    zones_version: int
    workspace_low: np.ndarray | None
    workspace_high: np.ndarray | None

    def zone_specs(self) -> list[dict[str, Any]]:
        """The current no-go zones as ``nogo=`` dicts: ``{"type": "sphere", "center": [x, y,
        z], "radius": r}`` or ``{"type": "cylinder", "center", "axis", "radius", "length"}``,
        SI units."""
        ...

    def tool_point_offsets(self) -> np.ndarray:
        """``(K, 3)`` the checked tool points relative to the tool tip, at the current pose."""
        ...

    def tool_point_geometry(self) -> dict[str, np.ndarray] | None:
        """How the checked tool points hang off the tip over the whole workspace (keys ``base
        (K, 3)``, ``lever (K,)``, ``radius (K,)``, ``pivot (3,)``; see
        :func:`ssp_gym.wrappers.tool_points.tool_point_barriers`), or ``None`` when only the
        offsets at the current pose are known."""
        ...

    def plant_config(self) -> dict[str, float | int]:
        """What a dynamics model's validity depends on (``control_dt``, actuator scales, servo
        time constant, physics substeps...): a model records it when it is fitted and a filter
        compares it with the env it wraps."""
        ...
