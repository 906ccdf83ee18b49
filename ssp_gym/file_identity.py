"""What a policy or dynamics file is, and the checksum that shows it holds what it was written
with.

Every policy file (:mod:`ssp_gym.policies.base`) and dynamics checkpoint
(:mod:`ssp_gym.dynamics.model`) carries, next to its own metadata:

* an **identity** (:func:`identity`): the task (``"NeedlePick"``), the env id with its version
  (``"SSP/NeedlePick-v0"``), the ssp-gym version that wrote the file, and the env's observation
  and action spaces (:func:`space_to_dict`). ``None`` where the writer did not know its env (a
  policy trained from Python on bare demonstrations); such a file cannot be checked against a
  task, and says so when it is used on one;
* a **checksum** (:func:`content_digest`): sha256 over the file's canonical JSON header (every
  entry but the checksum itself, keys sorted) and then every tensor in the order of their
  sorted names, each as its name, dtype, shape and raw bytes (as stored: a float16 copy is
  hashed as float16). Loading recomputes it before anything is built, so a flipped byte in a
  weight, a changed header entry or a swapped tensor is refused with the file's name; it is
  not a signature (anyone can write a new file with a matching checksum), it detects damage
  and hand edits.

:func:`check_task` is the rule for using a file on an env: the same task (the safe variant
``SSP/SafeNeedlePick-v0`` is its task ``SSP/NeedlePick-v0`` under the filter) unless the caller
explicitly allows another task, and in any case spaces that fit.

The module needs only the standard library and numpy; ``torch`` is imported where tensors are
hashed (they are torch tensors).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from ssp_gym.version import __version__

__all__ = [
    "CHECKSUM_ALGORITHM",
    "base_env_id",
    "check_checksum",
    "check_task",
    "content_digest",
    "identity",
    "identity_of_env",
    "space_to_dict",
    "with_checksum",
]

#: The hash of :func:`content_digest`.
CHECKSUM_ALGORITHM = "sha256"
_SAFE_PREFIX = re.compile(r"^SSP/Safe(?=[A-Z])")


def space_to_dict(space: Any) -> dict[str, Any]:
    """A JSON-able description of a Gymnasium space (``Box``, ``Dict``, ``Discrete``; others by
    their ``repr``), compared exactly by :func:`check_task`."""
    kind = type(space).__name__
    if kind == "Dict":
        return {"type": "Dict", "spaces": {str(k): space_to_dict(v)
                                          for k, v in sorted(space.spaces.items())}}
    if kind == "Box":
        return {"type": "Box", "shape": [int(n) for n in space.shape],
                "low": np.asarray(space.low, dtype=np.float64).reshape(-1).tolist(),
                "high": np.asarray(space.high, dtype=np.float64).reshape(-1).tolist(),
                "dtype": str(np.dtype(space.dtype))}
    if kind == "Discrete":
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    return {"type": kind, "repr": repr(space)}


def base_env_id(env_id: str) -> str:
    """The task id of a safe variant (``"SSP/SafeNeedlePick-v0"`` -> ``"SSP/NeedlePick-v0"``);
    any other id unchanged."""
    return _SAFE_PREFIX.sub("SSP/", env_id)


def identity(env_id: str, observation_space: Any = None, action_space: Any = None
             ) -> dict[str, Any]:
    """The identity block of a file made for ``env_id`` (spaces given as spaces or as
    :func:`space_to_dict` dicts; ``None``: not recorded)."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a Gymnasium id such as 'SSP/NeedlePick-v0', got "
                         f"{env_id!r}")
    task = base_env_id(env_id).split("/")[-1]
    task = re.sub(r"-v\d+$", "", task)

    def spec(space: Any) -> Any:
        return space if space is None or isinstance(space, dict) else space_to_dict(space)

    return {"task": task, "env_id": env_id, "ssp_gym_version": __version__,
            "observation_space": spec(observation_space), "action_space": spec(action_space)}


def identity_of_env(env: Any) -> dict[str, Any] | None:
    """The identity of a file made on ``env`` (a ``gym.Env``): its registered id and its
    spaces; ``None`` when the env has no id."""
    env_id = getattr(getattr(env, "spec", None), "id", None)
    if env_id is None:
        return None
    return identity(env_id, env.observation_space, env.action_space)


def _canonical(header: Mapping[str, Any]) -> bytes:
    clean = {k: v for k, v in header.items() if k != "checksum"}
    # loads(dumps(.)) first: tuples become lists and keys strings, as in a file read back
    return json.dumps(json.loads(json.dumps(clean)), sort_keys=True,
                      separators=(",", ":")).encode()


def content_digest(header: Mapping[str, Any], tensors: Mapping[str, Any]) -> str:
    """sha256 (hex) over ``header`` (without its ``"checksum"``) and ``tensors`` (see the module
    docstring). ``ValueError`` for a tensor table that holds something else than tensors."""
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    h = hashlib.new(CHECKSUM_ALGORITHM)
    body = _canonical(header)
    h.update(len(body).to_bytes(8, "little"))
    h.update(body)
    for name in sorted(tensors):
        value = tensors[name]
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"tensor table entry {name!r} is a {type(value).__name__}, not a "
                             "tensor")
        flat = value.detach().cpu().contiguous().reshape(-1)
        data = flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b""
        h.update(f"{name}\0{str(value.dtype)}\0{tuple(value.shape)}\0{len(data)}\0".encode())
        h.update(data)
    return h.hexdigest()


def with_checksum(header: Mapping[str, Any], tensors: Mapping[str, Any]) -> dict[str, Any]:
    """``header`` with its ``"checksum"`` entry set to the :func:`content_digest` of the header
    and ``tensors`` (what every writer stores)."""
    out = {k: v for k, v in header.items() if k != "checksum"}
    out["checksum"] = {"algorithm": CHECKSUM_ALGORITHM, "digest": content_digest(out, tensors)}
    return out


def check_checksum(header: Mapping[str, Any], tensors: Mapping[str, Any], source: str) -> None:
    """Raise ``ValueError`` naming ``source`` unless ``header["checksum"]`` is the
    :func:`content_digest` of the header and the tensors."""
    recorded = header.get("checksum")
    if (not isinstance(recorded, dict) or recorded.get("algorithm") != CHECKSUM_ALGORITHM
            or not isinstance(recorded.get("digest"), str)):
        raise ValueError(f"{source}: the file records no valid {CHECKSUM_ALGORITHM} checksum "
                         f"(got {recorded!r:.80})")
    actual = content_digest(header, tensors)
    if actual != recorded["digest"]:
        raise ValueError(
            f"{source}: checksum mismatch: the file was damaged or edited after it was written "
            f"(its {CHECKSUM_ALGORITHM} over header and tensors is {actual[:16]}..., it records "
            f"{recorded['digest'][:16]}...); restore or regenerate it")


def check_task(file_identity: Mapping[str, Any] | None, env_id: str | None,
               observation_space: Any, action_space: Any, *, source: str, what: str,
               allow_other_task: bool = False) -> None:
    """Raise ``ValueError`` unless a file of ``file_identity`` may be used on the env
    ``env_id`` with these spaces.

    Another task is refused unless ``allow_other_task`` (the safe variant of a task is that
    task); spaces the file records must equal the env's either way (a policy cannot act on
    observations of another size). A file without an identity, or an env without an id, is not
    checked.
    """
    if not file_identity:
        return
    own = file_identity.get("env_id")
    if env_id is not None and own is not None and base_env_id(str(own)) != base_env_id(env_id) \
            and not allow_other_task:
        raise ValueError(
            f"{source}: this {what} was made for {own!r}, not {env_id!r}; use the one made for "
            f"{env_id!r}, or pass allow_other_task=True (ssp-gym evaluate: --allow-other-task) "
            "to use it on another task anyway")
    for name, space in (("observation", observation_space), ("action", action_space)):
        recorded = file_identity.get(f"{name}_space")
        if recorded is None or space is None:
            continue
        if recorded != json.loads(json.dumps(space_to_dict(space))):
            raise ValueError(
                f"{source}: this {what} was made for {name} space {_short(recorded)}, but "
                f"{env_id or 'the env'} has {_short(space_to_dict(space))}")


def _short(spec: Mapping[str, Any]) -> str:
    if spec.get("type") == "Dict":
        inner = ", ".join(f"{k}: {_short(v)}" for k, v in spec["spaces"].items())
        return "Dict(" + inner + ")"
    if spec.get("type") == "Box":
        return f"Box{tuple(spec['shape'])}"
    return str(spec.get("type"))
