"""Gymnasium wrappers that give any agent the SSP safety layer.

* :class:`SafetyFilterWrapper`: robust CBF-QP over the spatial barriers (the env's no-go zones).
* :class:`TaskSpaceWrapper`: the behavioural barrier around the demonstrations.
* :class:`UncertaintyMonitorWrapper`: online model-error measurement, feeding the filter.

Stack them in any order: the outermost safety layer solves one joint QP (see
:mod:`ssp_gym.wrappers.layer`).
"""

from ssp_gym.wrappers.layer import (
    EpisodeSafetyStats,
    SafetyFilterWrapper,
    SafetyLayer,
    TaskSpaceWrapper,
)
from ssp_gym.wrappers.monitor import UncertaintyMonitorWrapper
from ssp_gym.wrappers.zones import tool_point_offsets, zone_barriers

__all__ = [
    "EpisodeSafetyStats",
    "SafetyFilterWrapper",
    "SafetyLayer",
    "TaskSpaceWrapper",
    "UncertaintyMonitorWrapper",
    "tool_point_offsets",
    "zone_barriers",
]
