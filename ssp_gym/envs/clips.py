"""What a single-arm PSM env clips its commanded targets to, under the names a safety layer reads.

A step of an SSP env sets the tool's position target to ``tip + max_position_step * a[:3]`` and
clips it to the workspace box ``WORKSPACE_LOW .. WORKSPACE_HIGH``, and its yaw target to
``yaw + max_yaw_step * a[3]`` clipped to ``+-YAW_LIMIT``. :class:`CommandClips` offers those clips
as the public contract: ``workspace_low`` / ``workspace_high``
(:class:`~ssp_gym.safety.protocols.SafetyEnv`) and ``yaw_limit``
(:class:`~ssp_gym.safety.protocols.YawLimitedEnv`, with the env's ``max_yaw_step``). They live
here, apart from :mod:`ssp_gym.envs.psm_env`, so that the env module stays the simulation.
"""

from __future__ import annotations

import numpy as np

from ssp_gym.envs.arm import YAW_LIMIT

__all__ = ["WORKSPACE_HIGH", "WORKSPACE_LOW", "CommandClips"]

#: Task workspace box (world frame), metres: the position target is clipped to it.
WORKSPACE_LOW = np.array([-0.05, -0.05, 0.0])
WORKSPACE_HIGH = np.array([0.05, 0.05, 0.07])


class CommandClips:
    """The single-arm env's command clips as properties (a mixin of
    :class:`~ssp_gym.envs.psm_env.PSMEnv`; the bimanual env replaces them with per-arm names)."""

    @property
    def workspace_low(self) -> np.ndarray:
        """Lower corner of the box the position target is clipped to, metres."""
        return WORKSPACE_LOW.copy()

    @property
    def workspace_high(self) -> np.ndarray:
        """Upper corner of the box the position target is clipped to, metres."""
        return WORKSPACE_HIGH.copy()

    @property
    def yaw_limit(self) -> float:
        """The yaw target is clipped to ``+-yaw_limit``, rad (``YAW_LIMIT``; with the env's
        ``max_yaw_step`` the :class:`~ssp_gym.safety.protocols.YawLimitedEnv` contract)."""
        return float(YAW_LIMIT)
