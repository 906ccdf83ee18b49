"""Every spatial row of a filter in one list: the zones for every checked tool point
(:mod:`ssp_gym.wrappers.tool_points` over :mod:`ssp_gym.wrappers.zones`) and the workspace
walls, in the order the filters keep them. Its own module because it composes both."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ssp_gym.envs.zones import Zone
from ssp_gym.safety import Barrier
from ssp_gym.wrappers.tool_points import tool_point_barriers
from ssp_gym.wrappers.zones import as_zones, workspace_barriers

__all__ = ["spatial_barriers"]


def spatial_barriers(
    zones: Sequence[Zone | Mapping[str, Any]],
    *,
    geometry: Mapping[str, Any] | None = None,
    offsets: np.ndarray | None = None,
    workspace: tuple[np.ndarray, np.ndarray] | None = None,
    margin: float = 0.0,
    extra: Sequence[Barrier] = (),
    state_indices: Sequence[int] = (0, 1, 2),
) -> list[Barrier]:
    """Every spatial row of a filter: ``extra``, the zones for every checked tool point
    (:func:`~ssp_gym.wrappers.tool_points.tool_point_barriers` with the env's ``geometry``, or
    its ``offsets`` at the current pose, or the tip alone), then the workspace walls."""
    out = list(extra)
    if zones:
        out.extend(tool_point_barriers(as_zones(zones), geometry=geometry, offsets=offsets,
                                       margin=margin, state_indices=state_indices))
    if workspace is not None:
        out.extend(workspace_barriers(workspace[0], workspace[1], state_indices))
    return out
