"""The one policy interface of :mod:`ssp_gym.policies` and its safe file format.

Every policy (DEX, the SB3 baselines, behaviour cloning, the diffusion policy, the CLF follower)
answers ``predict(obs, state=None, episode_start=None, deterministic=True) -> (action, state)``
exactly as stable-baselines3 does: ``obs`` is one goal dict (arrays of shape ``(d,)``) or a batch
(arrays of shape ``(N, d)``) and the action comes back unbatched or batched to match.

File format (:func:`write_policy_file` / :func:`read_policy_file`): one ``torch.save`` file holding
only a JSON string and a flat ``str -> Tensor`` dict, read back with
``torch.load(weights_only=True)``, so loading never unpickles code. The JSON carries the format
name, its version, the algorithm and everything needed to rebuild the networks, the file's
``identity`` (task, env id, the ssp-gym version that wrote it, observation and action spaces;
``None`` when the policy was saved without knowing its env) and a ``checksum`` over the header
and the tensors (:mod:`ssp_gym.file_identity`). Reading verifies the checksum and refuses
non-finite weights; :func:`ssp_gym.policies.load_policy` with an env also refuses a policy of
another task unless ``allow_other_task=True``. Files of version 1 (no identity, no checksum)
are refused with the command that upgrades them (:func:`upgrade_policy_file`, ``ssp-gym
upgrade-files``), which keeps their tensors byte for byte.

Compact files (``write_policy_file(..., half_precision=True)``, :func:`compact_policy_file`): the
large float tensors (the weight matrices, :data:`COMPACT_MIN_ELEMENTS` entries or more) are
stored as float16, which halves the file; the header's ``"compact"`` entry names them with their
original dtype and :func:`read_policy_file` casts them back, so every loader sees the same dtypes
as from a full file. Small tensors (biases, normalisation statistics such as an observation mean
in metres, whose float16 rounding would shift every normalised input) stay in full precision.
"""

from __future__ import annotations

import json
import os
from abc import ABC, abstractmethod
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.checkpoint_shapes import check_shapes_first
from ssp_gym.file_identity import check_checksum, content_digest, identity, with_checksum
from ssp_gym.outputs import atomic_write, check_output_file

__all__ = [
    "COMPACT_MIN_ELEMENTS",
    "FILE_FORMAT",
    "FILE_VERSION",
    "OBS_KEYS",
    "Policy",
    "batch_obs",
    "compact_policy_file",
    "policy_model_digest",
    "flat_state",
    "goal_relative_state",
    "read_policy_file",
    "upgrade_policy_file",
    "write_policy_file",
]

#: Name written into every policy file (checked on load).
FILE_FORMAT = "ssp-gym-policy"
#: Version of the file layout (2: with ``identity`` and ``checksum``).
FILE_VERSION = 2
#: Header entries of the file itself (not a policy's metadata).
_FILE_KEYS = ("format", "version", "algo", "compact", "identity", "checksum")
#: The goal-dict entries a policy's state is made of, in this order (``achieved_goal`` is part of
#: ``observation`` in every SSP task, and HER relabels ``desired_goal``).
OBS_KEYS: tuple[str, ...] = ("observation", "desired_goal")
#: A compact file stores float tensors with at least this many entries as float16.
COMPACT_MIN_ELEMENTS = 256
#: The largest finite float16 value: a tensor reaching it is kept in full precision.
_FLOAT16_MAX = 65504.0


def batch_obs(obs: Mapping[str, Any]) -> tuple[dict[str, np.ndarray], bool]:
    """Goal dict -> (dict of float64 arrays ``(N, d)``, whether the input was a single obs)."""
    if not isinstance(obs, Mapping):
        raise ValueError(
            f"obs must be a goal dict with keys {OBS_KEYS}, got {type(obs).__name__}"
        )
    missing = [k for k in OBS_KEYS if k not in obs]
    if missing:
        raise ValueError(f"obs is missing {missing}; it must be a goal dict with keys {OBS_KEYS}")
    out: dict[str, np.ndarray] = {}
    single = None
    for key, value in obs.items():
        arr = np.asarray(value, dtype=np.float64)
        if arr.ndim not in (1, 2):
            raise ValueError(f"obs[{key!r}] must have shape (d,) or (N, d), got {arr.shape}")
        is_single = arr.ndim == 1
        if single is None:
            single = is_single
        elif single != is_single:
            raise ValueError("obs entries mix single (d,) and batched (N, d) arrays")
        out[key] = arr[None] if is_single else arr
    return out, bool(single)


def flat_state(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """``[observation, desired_goal]`` of a batched goal dict, ``(N, d_obs + d_goal)``."""
    return np.concatenate([np.asarray(obs[k], dtype=np.float64) for k in OBS_KEYS], axis=-1)


def goal_relative_state(obs: Mapping[str, np.ndarray]) -> np.ndarray:
    """``[observation, desired_goal, desired_goal - achieved_goal]`` of a batched goal dict.

    The last block is what a goal-reaching action depends on. A network given only the absolute
    positions must form that difference itself, to a millimetre, from two inputs that each span
    the workspace; given the difference it reads the remaining error directly (used by the
    diffusion policy's ``goal_relative`` option).
    """
    if "achieved_goal" not in obs:
        raise ValueError(
            "a goal-relative policy needs obs['achieved_goal'] (the full goal dict of the env)"
        )
    achieved = np.asarray(obs["achieved_goal"], dtype=np.float64)
    desired = np.asarray(obs["desired_goal"], dtype=np.float64)
    if achieved.shape != desired.shape:
        raise ValueError(f"obs['achieved_goal'] has shape {achieved.shape}, obs['desired_goal'] "
                         f"{desired.shape}: they must match")
    return np.concatenate((flat_state(obs), desired - achieved), axis=-1)


class Policy(ABC):
    """Base class of the non-SB3 policies: SB3-style ``predict`` plus safe ``save``/``load``.

    Subclasses implement :meth:`_act` (batched states -> batched actions), :meth:`_metadata`,
    :meth:`_tensors` and :meth:`_from_file`.
    """

    #: Name of the algorithm in the file (``"bc"``, ``"dp"``, ``"clf"``...).
    algo: str = ""
    #: What the policy was trained for (:func:`ssp_gym.file_identity.identity`): written into
    #: its file by :meth:`save`, read back by :meth:`load`; ``None``: not known.
    identity: dict[str, Any] | None = None

    def predict(
        self,
        observation: Mapping[str, Any],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """The action for ``observation`` (SB3's signature; ``state`` is passed through)."""
        obs, single = batch_obs(observation)
        if episode_start is not None:
            self._episode_start(np.atleast_1d(np.asarray(episode_start, dtype=bool)))
        actions = np.asarray(self._act(obs, deterministic), dtype=np.float32)
        actions = np.clip(actions, -1.0, 1.0)
        return (actions[0] if single else actions), state

    def _episode_start(self, starts: np.ndarray) -> None:
        """Hook called with SB3's ``episode_start`` flags (stateless policies ignore it)."""
        return None

    @abstractmethod
    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        """Batched goal dict ``(N, .)`` -> actions ``(N, 5)``."""

    @abstractmethod
    def _metadata(self) -> dict[str, Any]:
        """JSON-serialisable constructor arguments."""

    def _tensors(self) -> dict[str, Any]:
        """Tensors to store (``str -> torch.Tensor``)."""
        return {}

    @classmethod
    @abstractmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> Policy:
        """Rebuild from :meth:`_metadata` and :meth:`_tensors`."""

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the policy to ``path`` (safe format, see the module docstring), with its
        :attr:`identity`."""
        return write_policy_file(path, self.algo, self._metadata(), self._tensors(),
                                 identity=self.identity)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Policy:
        """Read a policy written by :meth:`save`; ``ValueError`` on a wrong or broken file."""
        meta, tensors = read_policy_file(path, expected_algo=cls.algo or None)
        try:
            # declared layer sizes are checked against the tensors before they are allocated
            policy = check_shapes_first(lambda: cls._from_file(meta, tensors), path)
        except (KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(f"{path}: the {cls.algo} policy file is inconsistent: {exc}") from exc
        policy.identity = meta.get("identity")
        return policy


def write_policy_file(
    path: str | os.PathLike[str], algo: str, meta: dict[str, Any], tensors: dict[str, Any],
    *, half_precision: bool = False, identity: dict[str, Any] | None = None,
) -> Path:
    """``torch.save`` of ``{"meta": json, "tensors": {...}}`` (parents are created).

    ``half_precision=True`` writes a compact file (see the module docstring): float32/float64
    tensors of :data:`COMPACT_MIN_ELEMENTS` entries or more whose values fit float16 are stored
    as float16 and read back in their original dtype. ``identity`` (default: the one ``meta``
    carries, if any) says what the policy is for; the checksum is computed here. The file is
    written next to ``path`` and renamed into place, so an interrupted write never leaves a
    truncated policy file and a failed one leaves the previous file as it was.
    """
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    path = Path(path)
    if identity is None:
        identity = meta.get("identity")
    stored: dict[str, Any] = {}
    compact: dict[str, str] = {}
    for key, value in tensors.items():
        value = value.detach().cpu().clone()
        if (half_precision and value.dtype in (torch.float32, torch.float64)
                and value.numel() >= COMPACT_MIN_ELEMENTS and bool(torch.isfinite(value).all())
                and float(value.abs().max()) < _FLOAT16_MAX):
            compact[key] = str(value.dtype).removeprefix("torch.")
            value = value.to(torch.float16)
        stored[key] = value
    header = {"format": FILE_FORMAT, "version": FILE_VERSION, "algo": algo,
              **{k: v for k, v in meta.items() if k not in _FILE_KEYS}}
    if compact:  # the tensors of this file are listed afresh
        header["compact"] = {"dtype": "float16", "tensors": compact}
    return _save_payload(path, header, stored, identity)


def _save_payload(path: Path, header: dict[str, Any], stored: dict[str, Any],
                  identity: dict[str, Any] | None) -> Path:
    """Add ``identity`` and the checksum to ``header`` and write the file atomically."""
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    header = with_checksum({**header, "identity": identity}, stored)
    with atomic_write(path) as tmp:
        torch.save({"meta": json.dumps(header), "tensors": stored}, tmp)
    return path


def compact_policy_file(
    src: str | os.PathLike[str], dst: str | os.PathLike[str]
) -> Path:
    """Write a compact copy of the policy file ``src`` to ``dst`` (same policy, float16 weights).

    ``src`` may itself be compact (its tensors are then stored unchanged). ``dst`` may be
    ``src``. Raises ``ValueError`` as :func:`read_policy_file` does.
    """
    meta, tensors = read_policy_file(src)
    algo = meta["algo"]
    rest = {k: v for k, v in meta.items() if k not in _FILE_KEYS}
    return write_policy_file(dst, algo, rest, tensors, half_precision=True,
                             identity=meta.get("identity"))


def _read_payload(path: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """The header and the stored tensors of a policy file of any version (nothing verified
    but the layout)."""
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    if not path.is_file():
        raise ValueError(f"no policy file at {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on corrupted files
        raise ValueError(
            f"{path} is not a readable ssp-gym policy file ({type(exc).__name__}: {exc})"
        ) from exc
    if not isinstance(payload, dict) or "meta" not in payload or "tensors" not in payload:
        raise ValueError(f"{path} is not an ssp-gym policy file (no meta/tensors entries)")
    try:
        meta = json.loads(payload["meta"])
    except (TypeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: corrupted metadata ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FILE_FORMAT:
        raise ValueError(f"{path} is not an ssp-gym policy file (format {meta!r:.60})")
    tensors = payload["tensors"]
    if not isinstance(tensors, dict):
        raise ValueError(f"{path}: corrupted tensor table")
    return meta, tensors


#: Header entries that are the file's bookkeeping, not what the policy does.
_BOOKKEEPING = ("format", "version", "identity", "checksum")


def policy_model_digest(path: str | os.PathLike[str]) -> str:
    """sha256 (first 16 hex digits) of what a policy file makes the policy do: its tensors and
    every header entry but the file's bookkeeping (format, version, identity, checksum), hashed
    as :func:`~ssp_gym.file_identity.content_digest` does. A file rewritten in a newer format
    with the same weights (``ssp-gym upgrade-files``) keeps its digest; the benchmark keys its
    cached cells by it."""
    meta, tensors = _read_payload(Path(path))
    model = {k: v for k, v in meta.items() if k not in _BOOKKEEPING}
    return content_digest(model, tensors)[:16]


def read_policy_file(
    path: str | os.PathLike[str], expected_algo: str | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Metadata and tensors of a policy file, checked; ``ValueError`` says what is wrong (and
    names the file): not a policy file, damaged (checksum), of another version or algorithm,
    or holding non-finite weights."""
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    path = Path(path)
    meta, tensors = _read_payload(path)
    if meta.get("version") == 1:
        raise ValueError(
            f"{path} is a version-1 policy file (no task, spaces or checksum), this ssp-gym "
            f"reads version {FILE_VERSION}: upgrade it, tensors unchanged, with `ssp-gym "
            f"upgrade-files {path} --env ENV_ID --in-place` (ENV_ID: the env it was trained on)")
    if meta.get("version") != FILE_VERSION:
        raise ValueError(
            f"{path} has policy file version {meta.get('version')}, this ssp-gym reads "
            f"{FILE_VERSION}"
        )
    check_checksum(meta, tensors, str(path))  # before anything is built from the file
    if expected_algo is not None and meta.get("algo") != expected_algo:
        raise ValueError(
            f"{path} holds a {meta.get('algo')!r} policy, not {expected_algo!r}: pass the "
            "matching --algo"
        )
    if "compact" in meta:
        tensors = _restore_compact(path, meta["compact"], tensors)
    for key, value in tensors.items():
        if (isinstance(value, torch.Tensor) and value.is_floating_point()
                and not bool(torch.isfinite(value).all())):
            raise ValueError(f"{path}: tensor {key!r} holds NaN or inf: the policy would act "
                             "on non-finite weights; retrain it or restore the file")
    return meta, tensors


def upgrade_policy_file(
    src: str | os.PathLike[str], dst: str | os.PathLike[str], env_id: str | None = None, *,
    overwrite: bool = False,
) -> Path:
    """Rewrite the policy file ``src`` in the current format at ``dst`` (may be ``src`` with
    ``overwrite=True``): its tensors byte for byte as stored (float16 copies stay float16), its
    metadata unchanged, and the identity of ``env_id`` (default: the one the file records) with
    the spaces of that env, and a fresh checksum.

    A version-1 file has no checksum, so nothing shows whether it was damaged before; the
    upgrade only records what it holds. A current file is verified first.

    Raises:
        ValueError: not a policy file; a current file whose checksum fails; no ``env_id``
            given for a file that records none; an env id that is not registered.
        FileExistsError: ``dst`` exists and not ``overwrite``.
    """
    src, dst = Path(src), Path(dst)
    meta, stored = _read_payload(src)
    if meta.get("version") == FILE_VERSION:
        check_checksum(meta, stored, str(src))
    elif meta.get("version") != 1:
        raise ValueError(f"{src} has policy file version {meta.get('version')}; this ssp-gym "
                         f"upgrades version 1 to {FILE_VERSION}")
    own = (meta.get("identity") or {}).get("env_id")
    env_id = env_id or own
    if env_id is None:
        raise ValueError(f"{src} records no env: pass the env id it was trained on (--env)")
    if env_id not in gym.registry:
        ssp_ids = sorted(k for k in gym.registry if k.startswith("SSP/"))
        raise ValueError(f"unknown env id {env_id!r}; SSP ids: {ssp_ids}")
    check_output_file(dst, overwrite=overwrite, flag="output")
    env = gym.make(env_id)
    try:
        ident = identity(env_id, env.observation_space, env.action_space)
    finally:
        env.close()
    header = {k: v for k, v in meta.items() if k not in ("identity", "checksum")}
    header["version"] = FILE_VERSION
    return _save_payload(dst, header, stored, ident)


def _restore_compact(path: Path, compact: Any, tensors: dict[str, Any]) -> dict[str, Any]:
    """The tensors of a compact file in their original dtypes (``ValueError`` if the header's
    list does not fit the tensors)."""
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    names = compact.get("tensors") if isinstance(compact, dict) else None
    if not isinstance(names, dict) or compact.get("dtype") != "float16":
        raise ValueError(f"{path}: corrupted compact-storage header {compact!r:.80}")
    out = dict(tensors)
    for key, dtype in names.items():
        value = out.get(key)
        if (not isinstance(value, torch.Tensor) or value.dtype != torch.float16
                or dtype not in ("float32", "float64")):
            raise ValueError(f"{path}: the compact-storage header lists {key!r} as a float16 "
                             f"copy of a {dtype!r} tensor, which the file does not hold")
        out[key] = value.to(getattr(torch, dtype))
    return out
