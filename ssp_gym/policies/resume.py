"""Resumable RL training: the whole state of an SB3 off-policy run in one safe file.

A 100k-step DEX training takes about an hour on one core, so a run that is cut off (a session
ends, a cluster job is pre-empted) should continue where it stopped instead of starting again.
:func:`save_training_state` writes, at an episode boundary, everything the run needs to go on:

- the networks and their targets (``policy``), the optimisers (and SAC's entropy coefficient);
- the replay buffer (a :class:`~stable_baselines3.her.HerReplayBuffer`, with its episode
  bookkeeping), the step, update and episode counters, the accumulated training wall time;
- the global ``torch``, ``numpy`` and ``random`` generator states (exploration noise, HER
  goal sampling and minibatches draw from them);
- the settings of the run (algorithm, env, zones, filter, budget, demonstrations, seed,
  algorithm arguments), checked on load.

Everything is stored as tensors, numbers, strings, lists and dicts, written with ``torch.save``
to a temporary file that replaces the old one atomically, and read with
``torch.load(..., weights_only=True)``: no pickled code. The tensors are written from the CPU
and read onto it, so a training cut off on a GPU can continue on a machine without one (or on
another GPU); the CUDA generator's state is not kept, so such a run is not bit-identical
either.

A resumed run is the same algorithm with the same budget, but not bit-identical to one that
ran through: the env starts a fresh episode at the resume point, reseeded from
``(seed, step)``. Transitions after the last saved state are lost and redone.
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["RESUME_FILE", "ResumeStateError", "load_training_state", "read_progress",
           "read_settings", "resume_seed", "save_training_state"]

#: Name of the training-state file inside a training's output directory.
RESUME_FILE = "resume.pt"
_FORMAT = 1
_BUFFER_ARRAYS = ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length")


class ResumeStateError(ValueError):
    """A training-state file cannot be used: unreadable, of another format, or written by a
    run with other settings. The message says which and what to do."""


def _settings_json(settings: dict[str, Any]) -> str:
    return json.dumps(settings, sort_keys=True, default=str)


def resume_seed(seed: int, step: int) -> int:
    """The env seed of the first episode after resuming at ``step`` (derived, not reused)."""
    return int(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(step)]).generate_state(1)[0])


def _buffer_state(buffer: Any) -> dict[str, Any]:
    # Only the filled part: rows [0, pos) until the ring buffer wraps, then all of it.
    n = buffer.buffer_size if buffer.full else buffer.pos
    state: dict[str, Any] = {
        "pos": int(buffer.pos), "full": bool(buffer.full), "rows": int(n),
        "buffer_size": int(buffer.buffer_size), "n_envs": int(buffer.n_envs),
        "current_ep_start": torch.from_numpy(np.array(buffer._current_ep_start)),
        "observations": {k: torch.from_numpy(np.ascontiguousarray(v[:n]))
                         for k, v in buffer.observations.items()},
        "next_observations": {k: torch.from_numpy(np.ascontiguousarray(v[:n]))
                              for k, v in buffer.next_observations.items()},
    }
    for name in _BUFFER_ARRAYS:
        state[name] = torch.from_numpy(np.ascontiguousarray(getattr(buffer, name)[:n]))
    return state


def _restore_buffer(buffer: Any, state: dict[str, Any], path: Path) -> None:
    if (state["buffer_size"], state["n_envs"]) != (buffer.buffer_size, buffer.n_envs):
        raise ResumeStateError(
            f"{path}: replay buffer of {state['buffer_size']} x {state['n_envs']} envs, the "
            f"model's has {buffer.buffer_size} x {buffer.n_envs}; delete the file to start afresh"
        )
    n = int(state["rows"])

    def put(dst: np.ndarray, src: torch.Tensor, name: str) -> None:
        arr = src.numpy()
        if arr.shape != (n, *dst.shape[1:]):
            raise ResumeStateError(
                f"{path}: buffer array {name!r} has shape {arr.shape}, expected "
                f"{(n, *dst.shape[1:])}; delete the file to start afresh"
            )
        dst[:n] = arr

    for group in ("observations", "next_observations"):
        target = getattr(buffer, group)
        if set(state[group]) != set(target):
            raise ResumeStateError(f"{path}: buffer keys {sorted(state[group])} differ from "
                                   f"the env's {sorted(target)}")
        for k, v in state[group].items():
            put(target[k], v, f"{group}/{k}")
    for name in _BUFFER_ARRAYS:
        put(getattr(buffer, name), state[name], name)
    buffer.pos = int(state["pos"])
    buffer.full = bool(state["full"])
    buffer._current_ep_start[:] = state["current_ep_start"].numpy()
    reset = getattr(buffer, "reset_expert_cache", None)  # DEX's cache follows the old arrays
    if callable(reset):
        reset()


def save_training_state(model: Any, path: str | os.PathLike[str], *, settings: dict[str, Any],
                        train_seconds: float, counters: dict[str, int] | None = None) -> Path:
    """Write ``model``'s whole training state to ``path`` (atomically; see the module docs).

    Call it between rollouts, when the last episode has ended and been stored (the
    training callback does). ``settings`` identify the run; :func:`load_training_state`
    refuses a state whose settings differ. ``counters`` (integers, e.g. the training-time
    collisions so far) are stored with it and returned by :func:`load_training_state`.
    """
    # (here, not at the top: start-up time, stable-baselines3 loads on first use)
    from stable_baselines3.common.save_util import recursive_getattr

    path = Path(path)
    _, variables = model._get_torch_save_params()
    np_state = np.random.get_state()
    py_state = random.getstate()
    state = {
        "format": _FORMAT,
        "settings": _settings_json(settings),
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num),
        "train_seconds": float(train_seconds),
        "counters": json.dumps({k: int(v) for k, v in (counters or {}).items()}),
        "params": _on_cpu(model.get_parameters()),
        "variables": {name: recursive_getattr(model, name).detach().cpu().clone()
                      for name in variables},
        "buffer": _buffer_state(model.replay_buffer),
        "rng": {
            "torch": torch.get_rng_state(),
            "numpy_key": torch.from_numpy(np_state[1].astype(np.int64)),
            "numpy_pos": int(np_state[2]), "numpy_has_gauss": int(np_state[3]),
            "numpy_cached_gaussian": float(np_state[4]),
            "python_version": int(py_state[0]),
            "python_state": torch.tensor(py_state[1], dtype=torch.int64),
        },
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # a cut-off write never leaves a half file behind
    return path


def _on_cpu(tree: Any) -> Any:
    """``tree`` (dicts of tensors, e.g. SB3's ``get_parameters()``) with every tensor on the CPU
    (a tensor already there is kept as it is)."""
    if isinstance(tree, torch.Tensor):
        return tree.detach().cpu()
    if isinstance(tree, dict):
        return {k: _on_cpu(v) for k, v in tree.items()}
    return tree


def _read(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupted, truncated, or not a torch file
        raise ResumeStateError(
            f"{path} is not a readable training state ({type(exc).__name__}: {exc}); delete it "
            "to start the training afresh"
        ) from exc
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise ResumeStateError(
            f"{path} is not a training state of format {_FORMAT}; delete it to start afresh"
        )
    return state


def read_settings(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The settings a training-state file was written with (raises if it is unreadable)."""
    return json.loads(_read(Path(path))["settings"])


def read_progress(path: str | os.PathLike[str]) -> dict[str, Any]:
    """``{"num_timesteps", "train_seconds", "settings"}`` of a training-state file."""
    state = _read(Path(path))
    return {"num_timesteps": int(state["num_timesteps"]),
            "train_seconds": float(state["train_seconds"]),
            "settings": json.loads(state["settings"])}


def load_training_state(model: Any, path: str | os.PathLike[str], *,
                        settings: dict[str, Any]) -> dict[str, Any]:
    """Restore a state written by :func:`save_training_state` into a freshly built ``model``
    (same algorithm, env and settings); returns ``{"num_timesteps", "train_seconds",
    "counters"}``.

    Raises :class:`ResumeStateError` if the file is unreadable or its settings differ from
    ``settings``. Reseed the env with :func:`resume_seed` afterwards; the global generators
    are restored here, last.
    """
    # (here, not at the top: start-up time, stable-baselines3 loads on first use)
    from stable_baselines3.common.save_util import recursive_getattr

    path = Path(path)
    state = _read(path)
    saved = json.loads(state["settings"])
    want = json.loads(_settings_json(settings))
    if saved != want:
        diff = sorted(k for k in set(saved) | set(want) if saved.get(k) != want.get(k))
        detail = ", ".join(f"{k}: {saved.get(k)!r} there, {want.get(k)!r} now" for k in diff)
        raise ResumeStateError(
            f"{path} was written by a training with other settings ({detail}); train with the "
            "same settings, or delete the file (or pass resume=False / --no-resume) to start "
            "afresh"
        )
    try:
        model.set_parameters(state["params"], exact_match=True)
    except (ValueError, RuntimeError, KeyError) as exc:
        raise ResumeStateError(f"{path}: the saved networks do not fit this model ({exc})"
                               ) from exc
    for name, value in state["variables"].items():
        recursive_getattr(model, name).data.copy_(value)
    _restore_buffer(model.replay_buffer, state["buffer"], path)
    model.num_timesteps = int(state["num_timesteps"])
    model._n_updates = int(state["n_updates"])
    model._episode_num = int(state["episode_num"])
    model._last_obs = None  # learn() starts a fresh episode
    rng = state["rng"]
    torch.set_rng_state(rng["torch"])
    np.random.set_state(("MT19937", rng["numpy_key"].numpy().astype(np.uint32),
                         rng["numpy_pos"], rng["numpy_has_gauss"],
                         rng["numpy_cached_gaussian"]))
    random.setstate((rng["python_version"], tuple(int(x) for x in rng["python_state"]), None))
    return {"num_timesteps": model.num_timesteps, "train_seconds": float(state["train_seconds"]),
            "counters": json.loads(state.get("counters", "{}"))}  # (absent in older states)
