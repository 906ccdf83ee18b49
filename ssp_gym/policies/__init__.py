"""Surgical policies behind one SB3-style interface (the paper's nominal policies).

* :class:`DEX` (demonstration-guided DDPG + HER, an SB3 algorithm) and its :class:`DemoExpert`;
* :class:`DiffusionPolicy` (DDPM over actions) and :class:`BCPolicy` (behaviour cloning),
  trained on Minari demonstrations (:func:`demonstrations`);
* :class:`CLFPolicy`, the CLF-QP path follower on the learned dynamics;
* :func:`make_sb3`: SAC/DDPG/TD3 + HER baselines, :class:`SB3Policy` around any SB3 actor.

Every policy has ``predict(obs, state=None, episode_start=None, deterministic=True) ->
(action, state)`` and ``save(path)``; :func:`load_policy` reads any of them back (safe format,
``torch.load(weights_only=True)``). :func:`train_policy` and :func:`evaluate_policy` are what
``ssp-gym train`` / ``ssp-gym evaluate`` run.
"""

from ssp_gym.policies.base import Policy
from ssp_gym.policies.bc import BCConfig, BCPolicy, train_bc
from ssp_gym.policies.clf_policy import CLFPolicy
from ssp_gym.policies.demos import DemoEpisode, Demonstrations, demonstrations
from ssp_gym.policies.dex import DEX, DemoExpert, prefill_her_buffer
from ssp_gym.policies.diffusion import (
    DiffusionConfig,
    DiffusionPolicy,
    cosine_schedule,
    train_diffusion,
)
from ssp_gym.policies.evaluation import (
    ALGOS,
    EvalResult,
    evaluate_policy,
    load_policy,
    make_env,
)
from ssp_gym.policies.sb3 import SB3_ALGOS, SB3Policy, make_sb3
from ssp_gym.policies.training import TrainResult, train_policy

__all__ = [
    "ALGOS",
    "BCConfig",
    "BCPolicy",
    "CLFPolicy",
    "DEX",
    "DemoEpisode",
    "DemoExpert",
    "Demonstrations",
    "DiffusionConfig",
    "DiffusionPolicy",
    "EvalResult",
    "Policy",
    "SB3Policy",
    "SB3_ALGOS",
    "TrainResult",
    "cosine_schedule",
    "demonstrations",
    "evaluate_policy",
    "load_policy",
    "make_env",
    "make_sb3",
    "prefill_her_buffer",
    "train_bc",
    "train_diffusion",
    "train_policy",
]
