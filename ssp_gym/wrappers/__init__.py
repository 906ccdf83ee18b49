"""Gymnasium wrappers that give any agent the SSP safety layer.

* :class:`SafetyFilterWrapper`: robust CBF-QP over the spatial barriers (the env's no-go zones).
* :class:`TaskSpaceWrapper`: the behavioural barrier around the demonstrations.
* :class:`UncertaintyMonitorWrapper`: online model-error measurement, feeding the filter.
* :class:`VectorSafetyFilter`: all sub-envs of a vector env in one batched filter call.
* :class:`FilterOptions`: every option of the three, validated once;
  :class:`FilterCore`: the filter both :class:`SafetyFilterWrapper` and
  :class:`VectorSafetyFilter` are shells over (:mod:`ssp_gym.wrappers.core`).
* :class:`SafeHerReplayBuffer`, :class:`SafetyLoggerCallback`: training SB3 agents under the filter.
* :func:`make_safe_env`: the entry point of the registered ``SSP/Safe*-v0`` variants.

Stack them in any order: the outermost safety layer solves one joint QP (see
:mod:`ssp_gym.wrappers.layer`). Names are imported on first use, so ``import ssp_gym`` (which
registers the safe variants) does not load proxsuite, scipy or SB3.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS: dict[str, str] = {
    "EpisodeSafetyStats": "ssp_gym.wrappers.stats",
    "SafetyInfo": "ssp_gym.wrappers.stats",
    "SAFETY_INFO_KEYS": "ssp_gym.wrappers.stats",
    "Plant": "ssp_gym.wrappers.plant",
    "resolve_plant": "ssp_gym.wrappers.plant",
    "spatial_barriers": "ssp_gym.wrappers.spatial_rows",
    "FilterCore": "ssp_gym.wrappers.core",
    "FilterOptions": "ssp_gym.wrappers.options",
    "TaskSpec": "ssp_gym.wrappers.task_spec",
    "SafetyFilterWrapper": "ssp_gym.wrappers.layer",
    "SafetyLayer": "ssp_gym.wrappers.layer",
    "TaskSpaceWrapper": "ssp_gym.wrappers.task_space",
    "UncertaintyMonitorWrapper": "ssp_gym.wrappers.monitor",
    "CompositeControlAffine": "ssp_gym.wrappers.composite",
    "HalfSpace": "ssp_gym.safety.shapes",
    "ShaftPointBarrier": "ssp_gym.wrappers.tool_points",
    "tool_point_barriers": "ssp_gym.wrappers.tool_points",
    "workspace_barriers": "ssp_gym.wrappers.zones",
    "domain_barriers": "ssp_gym.wrappers.zones",
    "yaw_barriers": "ssp_gym.wrappers.zones",
    "zone_barriers": "ssp_gym.wrappers.zones",
    "VectorSafetyFilter": "ssp_gym.wrappers.vector",
    "SafeHerReplayBuffer": "ssp_gym.wrappers.sb3",
    "SafeReplayBuffer": "ssp_gym.wrappers.sb3",
    "SB3VecEnv": "ssp_gym.wrappers.sb3_vec",
    "SafetyLoggerCallback": "ssp_gym.wrappers.sb3",
    "make_safe_env": "ssp_gym.wrappers.registration",
    "register_safe_envs": "ssp_gym.wrappers.registration",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ssp_gym.wrappers' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
