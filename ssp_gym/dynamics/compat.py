"""Whether a dynamics model fits an env: its spaces (always required) and its task and plant.

A model is only valid for the plant it was fitted on: the task (``env_id``) and the env's
``plant_config()`` (control period, actuator scales, servo time constant, physics substeps; see
:class:`ssp_gym.safety.SafetyEnv`). Both records are written into every checkpoint the project
trains; :func:`plant_mismatch` lists what differs, for the safety filter to refuse (or, when the
user allows it, to warn about and adapt its bounds to).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from gymnasium import spaces

__all__ = ["check_spaces", "plant_mismatch", "PLANT_RTOL"]

#: Relative tolerance when plant values (floats) are compared.
PLANT_RTOL = 1e-9


def check_spaces(state_indices: Sequence[int], action_indices: Sequence[int],
                 obs_dim: int | None, action_dim: int | None, observation_space: Any,
                 action_space: Any) -> None:
    """Raise ``ValueError`` unless the env's (single) spaces are 1-D boxes wide enough for the
    model's selections, and exactly as wide as the model recorded (when it did)."""
    obs_space = observation_space
    if isinstance(obs_space, spaces.Dict):
        if "observation" not in obs_space.spaces:
            raise ValueError("goal-dict observation space has no 'observation' entry")
        obs_space = obs_space["observation"]
    for what, space, idx, width in (
        ("observation", obs_space, state_indices, obs_dim),
        ("action", action_space, action_indices, action_dim),
    ):
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"the env's {what} space must be a 1-D Box, got {space}")
        if max(idx) >= space.shape[0]:
            raise ValueError(
                f"the model reads {what} entries {list(idx)} but the env's {what} has only "
                f"{space.shape[0]} entries"
            )
        if width is not None and space.shape[0] != width:
            raise ValueError(
                f"the model was trained on a {width}-D {what} but the env's is "
                f"{space.shape[0]}-D"
            )


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return math.isclose(float(a), float(b), rel_tol=PLANT_RTOL, abs_tol=0.0)
    return a == b


def plant_mismatch(model_env_id: str | None, model_plant: Mapping[str, Any] | None,
                   env_id: str | None, env_plant: Mapping[str, Any] | None) -> list[str]:
    """What differs between the task and plant a model was fitted on and an env's, one line each
    (empty: they match). A model that recorded no task or no plant cannot be checked: that is
    reported too. ``env_id`` / ``env_plant`` ``None``: that side is not known (not checked)."""
    out: list[str] = []
    if env_id is not None:
        if model_env_id is None:
            out.append(f"task: the model records none, the env is {env_id!r}")
        elif model_env_id != env_id:
            out.append(f"task: model {model_env_id!r}, env {env_id!r}")
    if env_plant is not None:
        if model_plant is None:
            out.append("plant: the model records none (fitted before plants were recorded, or "
                       "not by ssp-gym)")
        else:
            for key in sorted(set(model_plant) | set(env_plant)):
                mv, ev = model_plant.get(key), env_plant.get(key)
                if not _same(mv, ev):
                    out.append(f"{key}: model {mv!r}, env {ev!r}")
    return out
