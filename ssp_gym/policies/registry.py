"""The algorithm registry: every algorithm of :mod:`ssp_gym.policies` by name, and
:func:`load_policy`, which reads any policy file back with its algorithm's class.

Kept apart from the rollout metrics (:mod:`ssp_gym.policies.evaluation`) so that the algorithm
modules, which use the metrics' helpers (``make_env``), never import the module that imports
them: the registry sits above every algorithm, the metrics below.
"""

from __future__ import annotations

import os

import gymnasium as gym

from ssp_gym.file_identity import check_task
from ssp_gym.policies.base import Policy, read_policy_file
from ssp_gym.policies.evaluation import env_facts
from ssp_gym.validation import check_bool

__all__ = ["ALGOS", "load_policy"]

#: Every algorithm of :mod:`ssp_gym.policies`.
ALGOS = ("dex", "dp", "bc", "clf", "sac", "ddpg", "td3", "ppo")


def _policy_classes() -> dict[str, type[Policy]]:
    """The class that reads the files of each algorithm outside SB3 (``"bc"``, ``"dp"``,
    ``"clf"``)."""
    # (here, not at the top: start-up time, the algorithms' modules load torch)
    from ssp_gym.policies.bc import BCPolicy
    from ssp_gym.policies.clf_policy import CLFPolicy
    from ssp_gym.policies.diffusion import DiffusionPolicy

    return {"bc": BCPolicy, "dp": DiffusionPolicy, "clf": CLFPolicy}


def load_policy(path: str | os.PathLike[str], algo: str | None = None, *,
                env: gym.Env | str | None = None, allow_other_task: bool = False) -> Policy:
    """Load any policy file; ``algo`` (when given) must be the stored algorithm, and ``env``
    (when given: the env, or its id) one the file's policy was made for, unless
    ``allow_other_task`` (:func:`~ssp_gym.policies.evaluation.check_policy_task`).

    Raises:
        ValueError: not a policy file, corrupted (checksum, non-finite weights), holding
            another algorithm, or made for another task or spaces.
    """
    # (here, not at the top: start-up time, stable-baselines3 and torch)
    from ssp_gym.policies.sb3 import SB3_ALGOS, SB3Policy

    if algo is not None and algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {ALGOS}")
    meta, _ = read_policy_file(path, expected_algo=algo)
    stored = meta.get("algo")
    classes = _policy_classes()
    if stored not in classes and stored not in SB3_ALGOS:
        raise ValueError(f"{path} holds an unknown algorithm {stored!r}")
    check_task(meta.get("identity"), *env_facts(env), source=str(path), what="policy",
               allow_other_task=check_bool("allow_other_task", allow_other_task))
    policy = SB3Policy.load(path, stored) if stored in SB3_ALGOS else classes[stored].load(path)
    policy.identity = meta.get("identity")
    return policy
