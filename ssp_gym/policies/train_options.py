"""The ``ssp-gym train`` options that set an algorithm's constructor keywords, and the command
line that remakes a run from its ``summary.json``.

One table per algorithm maps a command-line option (its argparse ``dest``) to the keyword it
sets: the command line (:mod:`ssp_gym.cli.policies`) reads the options through it, and
:func:`train_command` writes a run's recorded keywords back as options through it, so the two
cannot drift apart. It lives here, below the command line, because the pretrained policies
(:mod:`ssp_gym.artifacts.policies`) record the ``ssp-gym train`` line of each run too.

Standard library only.
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Mapping
from typing import Any

__all__ = [
    "ALGO_OPTIONS",
    "DEX_OPTIONS",
    "DP_OPTIONS",
    "LAGRANGIAN_OPTIONS",
    "OFF_POLICY",
    "STORE_OPTIONS",
    "TRAIN_ALGOS",
    "train_command",
]

#: The algorithms ``ssp-gym train`` trains (``clf`` needs no training: its file is written).
TRAIN_ALGOS: tuple[str, ...] = ("dex", "dp", "bc", "sac", "ddpg", "td3", "clf", "ppo")

#: Diffusion-policy options -> :class:`~ssp_gym.policies.DiffusionConfig` field.
DP_OPTIONS: dict[str, str] = {
    "n_obs": "n_obs", "horizon": "horizon", "n_action": "n_action", "denoiser": "denoiser",
    "down_dims": "down_dims", "cond_hidden": "cond_hidden",
    "inference_steps": "inference_steps", "eta": "eta", "idle_tail": "idle_tail",
    "dp_batch_size": "batch_size", "dp_lr": "lr", "goal_relative": "goal_relative",
    "activation": "activation", "gripper_entry": "gripper_entry",
    "departure_threshold": "departure_threshold"}
#: DEX options -> :class:`~ssp_gym.policies.DEX` constructor argument.
DEX_OPTIONS: dict[str, str] = {"updates_per_episode": "updates_per_episode",
                               "expert_neighbours": "expert_neighbours"}
#: The replay-buffer option of the off-policy algorithms -> ``make_sb3`` keyword.
STORE_OPTIONS: dict[str, str] = {"store_action": "store_action"}
#: The algorithms with a replay buffer, which :data:`STORE_OPTIONS` applies to.
OFF_POLICY: tuple[str, ...] = ("dex", "sac", "ddpg", "td3")
#: PPO-Lagrangian options -> ``train_ppo`` keyword.
LAGRANGIAN_OPTIONS: dict[str, str] = {"cost_limit": "cost_limit",
                                      "lagrangian_lr": "lagrangian_lr"}
#: The constructor keywords ``ssp-gym train`` can set, per algorithm (option -> keyword).
ALGO_OPTIONS: dict[str, Mapping[str, str]] = {
    "dp": DP_OPTIONS, "dex": {**DEX_OPTIONS, **STORE_OPTIONS}, "ppo": LAGRANGIAN_OPTIONS,
    **{algo: STORE_OPTIONS for algo in ("sac", "ddpg", "td3")}}


def train_command(summary: Mapping[str, Any]) -> str:
    """The ``ssp-gym train`` command line of the run whose ``summary.json`` is ``summary``.

    Rebuilt from the settings the summary records (algorithm, env, zones, safety, budget,
    demonstrations, seed and the algorithm's options), i.e. everything that decides the
    trained policy; output, logging, resume and device options are left out (a seed
    reproduces a CPU's file bit for bit and a GPU's statistically, :mod:`ssp_gym.devices`).

    Raises:
        ValueError: the summary lacks the algorithm or env, or records constructor arguments
            (``algo_kwargs``) that no ``ssp-gym train`` option sets (a run made from Python).
    """
    try:
        parts = ["ssp-gym", "train", "--algo", str(summary["algo"]), "--env",
                 str(summary["env_id"])]
    except KeyError as exc:
        raise ValueError(f"a training summary.json must record {exc}") from None
    if summary.get("nogo") is not None:
        nogo = summary["nogo"]
        parts += ["--nogo", nogo if isinstance(nogo, str) else json.dumps(nogo)]
    if summary.get("safety"):
        parts.append("--safety")
    for key in ("steps", "demos", "recovery_demos", "seed"):
        if summary.get(key) is not None:
            parts += ["--" + key.replace("_", "-"), str(summary[key])]
    if summary.get("tf32"):  # it changes the numbers on a GPU; the device itself does not
        parts.append("--tf32")
    algo = str(summary["algo"])
    options = ALGO_OPTIONS.get(algo, {})
    option_of = {field: opt for opt, field in options.items()}
    extra = summary.get("algo_kwargs") or {}
    unknown = sorted(set(extra) - set(option_of))
    if unknown:
        settable = (f"--algo {algo} sets only {sorted(option_of)}" if option_of
                    else f"--algo {algo} sets none")
        raise ValueError(f"the run's algo_kwargs {unknown} have no ssp-gym train option "
                         f"({settable}): a run made from Python is rerun from Python")
    for field_name, value in sorted(extra.items()):
        flag = "--" + option_of[field_name].replace("_", "-")
        if isinstance(value, bool):
            parts.append(flag if value else "--no-" + flag[2:])
        elif value is None:
            parts += [flag, "none"]
        elif isinstance(value, (list, tuple)):
            parts += [flag, ",".join(str(v) for v in value)]
        else:
            parts += [flag, str(value)]
    return shlex.join(parts)
