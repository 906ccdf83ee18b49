"""SSP env ids and their bare task names (``"SSP/NeedlePick-v0"`` <-> ``"NeedlePick"``), as
the pretrained files and the demonstrations name tasks. Its own module, below every algorithm,
so that the demonstrations need not import :mod:`ssp_gym.policies.pretrained` (which loads
policies of every algorithm)."""

from __future__ import annotations

import re

__all__ = ["env_id_of", "task_name"]


def task_name(env_id: str) -> str:
    """The bare task of an env id: ``"SSP/NeedlePick-v0"``, ``"NeedlePick-v0"`` and
    ``"NeedlePick"`` all give ``"NeedlePick"``; an id with a version must be registered exactly
    (``"SSP/NeedlePick-v1"`` is refused). A registered safe variant
    (``"SSP/SafeNeedlePick-v0"``, the task under the safety filter) gives its task too: the
    policies act on the same observations.

    Raises:
        ValueError: not a registered SSP task.
    """
    # (here, not at the top: start-up time of the command line, which imports this module)
    import gymnasium as gym

    import ssp_gym  # noqa: F401  (registers the ids)

    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be an SSP env id such as 'SSP/NeedlePick-v0', got "
                         f"{env_id!r}")
    name = env_id.removeprefix("SSP/")
    versioned = re.fullmatch(r"(.+)-v\d+", name)
    if versioned is not None:  # a version names one env exactly: it must be registered
        if f"SSP/{name}" not in gym.registry:
            ids = sorted(k for k in gym.registry if k.startswith("SSP/"))
            raise ValueError(f"env_id {env_id!r} is not an SSP task (not a registered id); "
                             f"registered SSP ids: {ids}")
        name = versioned.group(1)
    if name.startswith("Safe") and env_id_of(name) in gym.registry and \
            env_id_of(name[4:]) in gym.registry:
        name = name[4:]
    if env_id_of(name) not in gym.registry:
        tasks = sorted(k.removeprefix("SSP/").rsplit("-v", 1)[0] for k in gym.registry
                       if k.startswith("SSP/"))
        raise ValueError(f"env_id {env_id!r} is not an SSP task; SSP tasks: {tasks}")
    return name


def env_id_of(task: str) -> str:
    """``"NeedlePick"`` -> ``"SSP/NeedlePick-v0"``."""
    return f"SSP/{task}-v0"
