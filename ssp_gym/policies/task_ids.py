"""SSP env ids and their bare task names (``"SSP/NeedlePick-v0"`` <-> ``"NeedlePick"``), as
the pretrained files and the demonstrations name tasks. Its own module, below every algorithm,
so that the demonstrations need not import :mod:`ssp_gym.policies.pretrained` (which loads
policies of every algorithm). :func:`task_name` is the task table's
(:func:`ssp_gym.envs.registration.task_name`), re-exported here."""

from __future__ import annotations

from ssp_gym.envs.registration import task_name

__all__ = ["env_id_of", "task_name"]


def env_id_of(task: str) -> str:
    """``"NeedlePick"`` -> ``"SSP/NeedlePick-v0"``."""
    return f"SSP/{task}-v0"
