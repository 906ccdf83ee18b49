"""One model per arm of a multi-arm env: the shipped single-arm model moved to each arm.

The arms of the bimanual scenes are the single-arm PSM (same kinematics, servo and scaling: the
env's ``plant_config()`` describes each arm, :class:`~ssp_gym.safety.MultiArmSafetyEnv`) moved
to their own remote centres of motion, so arm ``i``'s model is the shipped single-arm model of
:data:`ARM_MODEL_ENV_ID` translated by ``rcm_i - RCM``
(:class:`~ssp_gym.safety.systems.TranslatedSystem`, the offset on the position entries). Each
arm's observation block and action block have the single-arm layout, so the model reads them
as the single-arm observation and action. The CLF follower on two arms
(:mod:`ssp_gym.policies.multi_arm_clf`) and the safety layer over both arms
(:mod:`ssp_gym.wrappers.multi_arm`) use these models.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ssp_gym.safety.protocols import ControlAffine
from ssp_gym.safety.systems import TranslatedSystem

__all__ = ["ARM_MODEL_ENV_ID", "arm_models"]

#: The single-arm task whose shipped dynamics model drives each arm of a multi-arm task (the
#: plant is the same). NeedlePick's models are fitted on a grasping task over the whole
#: workspace, with both the pick's descents and its carries.
ARM_MODEL_ENV_ID = "SSP/NeedlePick-v0"
#: The single-arm observation entries of the tip position (each arm's own block has this layout).
_TIP = (0, 1, 2)


def arm_models(unwrapped: Any, position_only: bool = True,
               source: str = ARM_MODEL_ENV_ID) -> list[ControlAffine]:
    """One model per arm of the multi-arm env ``unwrapped``: the shipped single-arm model of
    ``source`` translated to each arm's remote centre of motion (the module docstring), in the
    arm's single-arm layout (its observation block, its action block).

    Raises:
        ValueError: no shipped model of ``source``, or it was fitted on another plant than the
            env's ``plant_config()`` (control period, actuator scales, servo, substeps).
    """
    # (here, not at the top: start-up time, torch loads only when a model is needed)
    from ssp_gym.dynamics import pretrained
    from ssp_gym.dynamics.compat import plant_mismatch
    from ssp_gym.envs.psm_env import RCM

    model = pretrained(source, position_only=position_only)
    diff = plant_mismatch(None, model.plant, None, unwrapped.plant_config())
    if diff:
        raise ValueError(f"the single-arm model of {source} was fitted on another plant than "
                         f"{type(unwrapped).__name__}'s arms: {'; '.join(diff)}")
    fast = model.numpy()
    idx = list(fast.state_indices or range(fast.n_state))
    out: list[ControlAffine] = []
    for arm in range(int(unwrapped.n_arms)):
        shift = np.asarray(unwrapped.instrument_geometry(arm)["rcm"], dtype=float) - RCM
        offset = np.zeros(len(idx))
        for k, entry in enumerate(_TIP):
            if entry in idx:
                offset[idx.index(entry)] = shift[k]
        out.append(TranslatedSystem(fast, offset))
    return out
