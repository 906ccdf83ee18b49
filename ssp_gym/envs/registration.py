"""Gymnasium registration of the SSP environments (imported by ``import ssp_gym``)."""

from __future__ import annotations

import gymnasium as gym

#: Registered id -> entry point. Episodes last 100 control steps (10 s at ``control_dt`` 0.1 s).
ENV_IDS: dict[str, str] = {
    "SSP/NeedleReach-v0": "ssp_gym.envs.tasks:NeedleReachEnv",
    "SSP/NeedlePick-v0": "ssp_gym.envs.tasks:NeedlePickEnv",
    "SSP/GauzeRetrieve-v0": "ssp_gym.envs.tasks:GauzeRetrieveEnv",
    "SSP/PegTransfer-v0": "ssp_gym.envs.tasks:PegTransferEnv",
    "SSP/PathFollow-v0": "ssp_gym.envs.tasks:PathFollowEnv",
    "SSP/NeedleRegrasp-v0": "ssp_gym.envs.tasks:NeedleRegraspEnv",
    "SSP/BiPegTransfer-v0": "ssp_gym.envs.tasks:BiPegTransferEnv",
}

MAX_EPISODE_STEPS = 100


def register_envs() -> None:
    """Register every SSP environment id with Gymnasium (idempotent)."""
    for env_id, entry_point in ENV_IDS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=MAX_EPISODE_STEPS)
