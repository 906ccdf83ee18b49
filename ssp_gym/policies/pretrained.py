"""Shipped pretrained policies: one call to get a trained DEX, diffusion policy or BC for a task.

The files live in :data:`PRETRAINED_DIR` (package data), one per (algorithm, task), named
``<algo>-<Task>.pt`` (``dex-NeedlePick.pt``), next to a ``summary.json`` that records how each
was made (the ``ssp-gym make-pretrained policies`` and ``ssp-gym train`` command lines, the
budget, the seed, the file size) and its evaluation (see
:mod:`ssp_gym.artifacts.policies`). They are compact policy files
(:func:`~ssp_gym.policies.base.compact_policy_file`): float16 weights, read back as float32, in
the safe format every policy file uses (``torch.load(weights_only=True)``).

Another folder can stand in for the package's: pass ``root=`` or set the environment variable
:data:`ENV_VAR` (``SSP_GYM_PRETRAINED_DIR``), which ``ssp-gym evaluate --pretrained`` reads too.

Example (a learned policy under the safety filter)::

    import gymnasium as gym
    import ssp_gym
    from ssp_gym.policies import load_pretrained
    from ssp_gym.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"))
    policy = load_pretrained("dex", "SSP/NeedlePick-v0")
    obs, info = env.reset(seed=0)
    for _ in range(100):
        obs, reward, terminated, truncated, info = env.step(policy.predict(obs)[0])
"""

from __future__ import annotations

import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from ssp_gym.envs.registration import TASKS
from ssp_gym.policies.task_ids import env_id_of, task_name

if TYPE_CHECKING:
    from ssp_gym.policies.base import Policy

__all__ = [
    "ENV_VAR",
    "PRETRAINED_ALGOS",
    "PRETRAINED_DIR",
    "PRETRAINED_TASKS",
    "SUMMARY_FILE",
    "available_pretrained",
    "env_id_of",
    "load_pretrained",
    "pretrained_file",
    "pretrained_root",
    "regenerate_command",
    "save_compact",
    "task_name",
]

#: Where the shipped policies live inside the package.
PRETRAINED_DIR = Path(str(resources.files("ssp_gym.policies"))) / "pretrained"
#: Environment variable naming another folder of pretrained policies (tests, own trainings).
ENV_VAR = "SSP_GYM_PRETRAINED_DIR"
#: The algorithms ``ssp-gym make-pretrained policies`` trains.
PRETRAINED_ALGOS: tuple[str, ...] = ("dex", "dp", "bc")
#: The tasks ``ssp-gym make-pretrained policies`` trains them on (bare task names): the paper's
#: four, from the task table (:data:`ssp_gym.envs.registration.TASKS`).
PRETRAINED_TASKS: tuple[str, ...] = tuple(t.name for t in TASKS if t.paper)
#: The record of how the policies of a folder were made and how they did.
SUMMARY_FILE = "summary.json"


def pretrained_root(root: str | os.PathLike[str] | None = None) -> Path:
    """The folder to read: ``root``, else ``$SSP_GYM_PRETRAINED_DIR``, else the package's."""
    if root is not None:
        return Path(root)
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else PRETRAINED_DIR


def pretrained_file(algo: str, env_id: str, root: str | os.PathLike[str] | None = None) -> Path:
    """The file of ``algo`` on ``env_id`` in the folder (it may not exist)."""
    return pretrained_root(root) / f"{algo.lower()}-{task_name(env_id)}.pt"


def available_pretrained(root: str | os.PathLike[str] | None = None) -> list[tuple[str, str]]:
    """The ``(algo, env_id)`` pairs the folder holds, sorted (``[("dex", "SSP/NeedlePick-v0"),
    ...]``); files whose names are not ``<algo>-<Task>.pt`` are ignored."""
    from ssp_gym.policies.registry import ALGOS  # (start-up time: the algorithms' modules)

    folder = pretrained_root(root)
    if not folder.is_dir():
        return []
    pairs = []
    for path in folder.glob("*.pt"):
        algo, _, task = path.stem.partition("-")
        if algo in ALGOS and task and "-" not in task:
            pairs.append((algo, env_id_of(task)))
    return sorted(pairs)


def regenerate_command(algo: str, task: str, root: str | os.PathLike[str] | None = None) -> str:
    """The ``ssp-gym make-pretrained`` command that (re)makes the file of ``algo`` on ``task``
    (a bare task name) in the folder ``root`` resolves to."""
    folder = pretrained_root(root)
    out = "" if folder.resolve() == PRETRAINED_DIR.resolve() else f" --out-dir {folder}"
    return (f"ssp-gym make-pretrained policies --algos {algo} --tasks {task}{out} --force")


def _declared_obs_dims(meta: dict[str, Any]) -> tuple[int, int] | None:
    """``(observation, desired_goal)`` sizes a policy file declares (``None`` if it does not)."""
    if "obs_dim" in meta and "goal_dim" in meta:
        return int(meta["obs_dim"]), int(meta["goal_dim"])
    space = meta.get("observation_space")
    if isinstance(space, dict) and isinstance(space.get("spaces"), dict):
        sub = space["spaces"]
        if "observation" in sub and "desired_goal" in sub:
            return len(sub["observation"]["low"]), len(sub["desired_goal"]["low"])
    return None


def _env_obs_dims(env_id: str) -> tuple[int, int]:
    env = gym.make(env_id)
    try:
        space = env.observation_space
        return int(space["observation"].shape[0]), int(space["desired_goal"].shape[0])
    finally:
        env.close()


def load_pretrained(
    algo: str, env_id: str, *, root: str | os.PathLike[str] | None = None
) -> Policy:
    """The shipped ``algo`` policy for ``env_id``, with SB3's ``predict``.

    Args:
        algo: ``"dex"``, ``"dp"`` or ``"bc"`` (any algorithm a folder holds).
        env_id: ``"SSP/NeedlePick-v0"`` or the bare task name ``"NeedlePick"``.
        root: the folder to read instead of the package's (see :func:`pretrained_root`).

    Raises:
        ValueError: no such pair in the folder (the message lists the pairs there are), or a
            file that this ssp-gym cannot read or that does not fit the task's observations
            (the message gives the command that regenerates it).
    """
    # (here, not at the top: start-up time, torch and the algorithms' modules)
    from ssp_gym.policies.base import read_policy_file
    from ssp_gym.policies.registry import load_policy

    if not isinstance(algo, str) or not algo:
        raise ValueError(f"algo must be an algorithm name such as 'dex', got {algo!r}")
    algo = algo.lower()
    task = task_name(env_id)
    folder = pretrained_root(root)
    path = folder / f"{algo}-{task}.pt"
    if not path.is_file():
        have = [f"{a} {t.removeprefix('SSP/').removesuffix('-v0')}"
                for a, t in available_pretrained(folder)]
        raise ValueError(
            f"no pretrained {algo!r} policy for {task!r} in {folder} (looked for {path.name}); "
            f"available (algo, task) pairs: {', '.join(have) if have else 'none'}. Make it "
            f"with `{regenerate_command(algo, task, folder)}`"
        )
    redo = regenerate_command(algo, task, folder)
    wanted = env_id if "-v" in env_id else env_id_of(task)
    wanted = wanted if wanted.startswith("SSP/") else f"SSP/{wanted}"
    try:
        policy = load_policy(path, algo, env=wanted)  # the file must record this env's task
        declared = _declared_obs_dims(read_policy_file(path, expected_algo=algo)[0])
    except ValueError as exc:
        raise ValueError(f"{path} does not load with this ssp-gym ({exc}); regenerate it with "
                         f"`{redo}`") from exc
    expected = _env_obs_dims(env_id_of(task))
    if declared is not None and declared != expected:
        raise ValueError(
            f"{path} expects (observation, desired_goal) sizes {declared}, but "
            f"{env_id_of(task)} has {expected}: the task changed since the file was made; "
            f"regenerate it with `{redo}`"
        )
    return policy


def save_compact(policy: Any, path: str | os.PathLike[str]) -> Path:
    """Write ``policy`` (anything with ``save(path)``) as a compact policy file at ``path``.

    Float16 weights, read back as float32 by every loader (see
    :func:`~ssp_gym.policies.base.compact_policy_file`); about half the size of ``save``.
    """
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies.base import compact_policy_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".compact-") as tmp:
        full = Path(tmp) / "full.pt"
        policy.save(full)
        return compact_policy_file(full, path)
