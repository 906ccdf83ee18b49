"""Surgical policies behind one SB3-style interface (the paper's nominal policies).

* :class:`DEX` (demonstration-guided DDPG + HER, an SB3 algorithm) and its :class:`DemoExpert`;
* :class:`DiffusionPolicy` (DDPM over actions) and :class:`BCPolicy` (behaviour cloning),
  trained on Minari demonstrations (:func:`demonstrations`);
* :class:`CLFPolicy`, the CLF-QP path follower on the learned dynamics;
* :func:`make_sb3`: SAC/DDPG/TD3 + HER baselines, :class:`SB3Policy` around any SB3 actor,
  :class:`SB3ZipPolicy` for an SB3 model zip made elsewhere (read without unpickling);
* :func:`load_pretrained`: the shipped DEX / diffusion / BC policies of each task
  (:func:`available_pretrained` lists them; :mod:`ssp_gym.artifacts.policies` makes them).

Every policy has ``predict(obs, state=None, episode_start=None, deterministic=True) ->
(action, state)`` and ``save(path)``; :func:`load_policy` reads any of them back (safe format,
``torch.load(weights_only=True)``). :func:`train_policy` and :func:`evaluate_policy` are what
``ssp-gym train`` / ``ssp-gym evaluate`` run.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

#: Public name -> defining submodule. Imported on first use (PEP 562), so that the command
#: line (:mod:`ssp_gym.cli.policies`) loads stable-baselines3 only when a command needs it.
_EXPORTS: dict[str, str] = {
    "Policy": "base",
    "BCConfig": "bc", "BCPolicy": "bc", "train_bc": "bc",
    "CLFPolicy": "clf_policy",
    "DemoEpisode": "demos", "Demonstrations": "demos", "demonstrations": "demos",
    "DEX": "dex", "AppliedActionMixin": "dex", "DemoExpert": "dex",
    "prefill_her_buffer": "dex",
    "DiffusionConfig": "diffusion_training", "DiffusionPolicy": "diffusion",
    "cosine_schedule": "diffusion", "train_diffusion": "diffusion_training",
    "ALGOS": "registry", "EvalResult": "evaluation", "evaluate_policy": "evaluation",
    "for_safety_layer": "evaluation",
    "load_policy": "registry", "make_env": "evaluation",
    "SB3_ALGOS": "sb3", "SB3Policy": "sb3", "make_sb3": "sb3", "SB3ZipPolicy": "sb3_zip",
    "available_pretrained": "pretrained", "load_pretrained": "pretrained",
    "save_compact": "pretrained",
    "DEFAULT_STEPS": "training", "TrainResult": "training", "train_policy": "training",
}

__all__ = [
    "ALGOS",
    "AppliedActionMixin",
    "BCConfig",
    "BCPolicy",
    "CLFPolicy",
    "DEFAULT_STEPS",
    "DEX",
    "DemoEpisode",
    "DemoExpert",
    "Demonstrations",
    "DiffusionConfig",
    "DiffusionPolicy",
    "EvalResult",
    "Policy",
    "SB3Policy",
    "SB3ZipPolicy",
    "SB3_ALGOS",
    "TrainResult",
    "available_pretrained",
    "cosine_schedule",
    "demonstrations",
    "evaluate_policy",
    "for_safety_layer",
    "load_policy",
    "load_pretrained",
    "make_env",
    "make_sb3",
    "prefill_her_buffer",
    "save_compact",
    "train_bc",
    "train_diffusion",
    "train_policy",
]

if TYPE_CHECKING:
    from ssp_gym.policies.base import Policy
    from ssp_gym.policies.bc import BCConfig, BCPolicy, train_bc
    from ssp_gym.policies.clf_policy import CLFPolicy
    from ssp_gym.policies.demos import DemoEpisode, Demonstrations, demonstrations
    from ssp_gym.policies.dex import DEX, AppliedActionMixin, DemoExpert, prefill_her_buffer
    from ssp_gym.policies.diffusion import DiffusionPolicy, cosine_schedule
    from ssp_gym.policies.diffusion_training import DiffusionConfig, train_diffusion
    from ssp_gym.policies.evaluation import (
        EvalResult,
        evaluate_policy,
        for_safety_layer,
        make_env,
    )
    from ssp_gym.policies.pretrained import available_pretrained, load_pretrained, save_compact
    from ssp_gym.policies.registry import ALGOS, load_policy
    from ssp_gym.policies.sb3 import SB3_ALGOS, SB3Policy, make_sb3
    from ssp_gym.policies.sb3_zip import SB3ZipPolicy
    from ssp_gym.policies.training import DEFAULT_STEPS, TrainResult, train_policy


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'ssp_gym.policies' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"ssp_gym.policies.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
