"""The control-affine Neural ODE ``sdot = f(s) + g(s) a`` (paper eq. for ``f_eta``, ``g_eta``).

One MLP maps the normalised state to ``n + n*m`` outputs, read as an ``(n, m + 1)`` array whose
row ``i`` is ``[f_i, g_i1, ..., g_im]`` (the paper lists "first ``n`` are ``f``"; the row-wise
order is equivalent and lets ``f + g a`` be one product with ``[1, a]``); both are multiplied by
a per-dimension derivative scale taken from the data, so the network works with outputs of order
one. The next state comes from
fixed-step RK4 over ``control_dt`` with the action held (the environment's zero-order hold).

The state and the action are *selections* of the environment's flat observation vector (the
``"observation"`` entry of a goal dict) and action vector. Defaults follow the PSM tasks:
state = ``observation[0:6]`` = tool pose ``[x, y, z, roll, pitch, yaw]`` and action =
``action[0:4]`` = ``[dx, dy, dz, dyaw]`` (the jaw, ``action[4]``, is not modelled).
:meth:`ControlAffineODE.position_only` is the paper's ``xdot = f(x) + g(x) u`` with
``x = observation[0:3]`` and ``u = action[0:3]``.

Checkpoints (:meth:`ControlAffineODE.save` / :meth:`ControlAffineODE.load`) are a
``torch.save`` of a plain dict of tensors plus one JSON string, read back with
``torch.load(weights_only=True)``: no code is ever unpickled. The JSON records, besides the
architecture, bounds and plant, the model's ``identity`` (task, env id, the ssp-gym version
that wrote it, the env's observation and action spaces when known) and a ``checksum`` over
header and tensors (:mod:`ssp_gym.file_identity`), verified on load before anything is built;
indices, bounds and periods are checked as a user's arguments are. Version-1 checkpoints (no
identity, no checksum) are refused with the command that upgrades them
(:func:`upgrade_checkpoint`, ``ssp-gym upgrade-files``), which keeps their tensors.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp_gym.checkpoint_shapes import check_shapes_first
from ssp_gym.dynamics.angles import state_difference, state_difference_torch
from ssp_gym.dynamics.compat import check_spaces
from ssp_gym.dynamics.fast import FastControlAffine
from ssp_gym.dynamics.uncertainty import ErrorBounds
from ssp_gym.file_identity import check_checksum, identity, with_checksum
from ssp_gym.outputs import atomic_write, check_output_file
from ssp_gym.validation import check_index_list, check_int, check_real

__all__ = [
    "ControlAffineODE",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "DEFAULT_STATE_INDICES",
    "DEFAULT_ACTION_INDICES",
    "POSITION_STATE_INDICES",
    "POSITION_ACTION_INDICES",
    "ANGLE_OBSERVATION_INDICES",
    "upgrade_checkpoint",
]

#: Written into every checkpoint; :meth:`ControlAffineODE.load` refuses anything else.
CHECKPOINT_FORMAT = "ssp-gym/control-affine-ode"
#: Bumped whenever the checkpoint layout changes (2: with ``identity`` and ``checksum``).
CHECKPOINT_VERSION = 2

DEFAULT_STATE_INDICES: tuple[int, ...] = (0, 1, 2, 3, 4, 5)
DEFAULT_ACTION_INDICES: tuple[int, ...] = (0, 1, 2, 3)
POSITION_STATE_INDICES: tuple[int, ...] = (0, 1, 2)
POSITION_ACTION_INDICES: tuple[int, ...] = (0, 1, 2)
#: Observation entries that are angles (roll, pitch, yaw of the tool pose).
ANGLE_OBSERVATION_INDICES: tuple[int, ...] = (3, 4, 5)

#: Floors of the normalisation scales (SI units: 1 mm or 1 mrad; 1 mm/s or 1 mrad/s), so a
#: state entry that never moves in the data does not blow up the normalised input.
_STATE_STD_FLOOR = 1e-3
_DERIV_SCALE_FLOOR = 1e-3


class ControlAffineODE(nn.Module):
    """Control-affine Neural ODE ``sdot = f(s) + g(s) a`` over selected state/action entries.

    Args:
        state_indices: entries of the flat observation forming the state ``s`` (``n`` of them).
        action_indices: entries of the action forming the modelled input ``a`` (``m``).
        angle_dims: positions *within the state* that are angles (differences wrapped to
            ``[-pi, pi)``). ``None``: the state entries whose observation index is 3, 4 or 5.
        hidden: hidden layer widths (the paper: one layer of 64).
        control_dt: seconds between control steps (the env's; 0.1 s in the paper).
        substeps: RK4 steps per ``control_dt``.
        env_id: the Gymnasium id the model was trained for (checked by :meth:`check_compatible`).
        obs_dim, action_dim: widths of the env's flat observation/action (``None``: unchecked).

    Example:
        >>> model = ControlAffineODE()
        >>> s = torch.zeros(2, 6, dtype=torch.float64); a = torch.zeros(2, 4, dtype=torch.float64)
        >>> model.step(s, a).shape
        torch.Size([2, 6])
    """

    def __init__(
        self,
        state_indices: Sequence[int] = DEFAULT_STATE_INDICES,
        action_indices: Sequence[int] = DEFAULT_ACTION_INDICES,
        angle_dims: Sequence[int] | None = None,
        hidden: Sequence[int] = (64,),
        control_dt: float = 0.1,
        substeps: int = 1,
        env_id: str | None = None,
        obs_dim: int | None = None,
        action_dim: int | None = None,
    ) -> None:
        super().__init__()
        # strict types: an index 2.9 is refused, not truncated; True is not a width
        obs_dim = None if obs_dim is None else check_int("obs_dim", obs_dim, low=1)
        action_dim = None if action_dim is None else check_int("action_dim", action_dim, low=1)
        self.state_indices: tuple[int, ...] = _index_tuple(state_indices, "state_indices",
                                                           obs_dim, "observation")
        self.action_indices: tuple[int, ...] = _index_tuple(action_indices, "action_indices",
                                                            action_dim, "action")
        n, m = len(self.state_indices), len(self.action_indices)
        if angle_dims is None:
            angle_dims = [
                i for i, o in enumerate(self.state_indices) if o in ANGLE_OBSERVATION_INDICES
            ]
        self.angle_dims: tuple[int, ...] = tuple(
            check_index_list("angle_dims", angle_dims, bound=n).tolist())
        if isinstance(hidden, (str, bytes)) or not isinstance(hidden, Sequence):
            raise TypeError(f"hidden must be a sequence of layer widths, got {hidden!r}")
        self.hidden: tuple[int, ...] = tuple(check_int("hidden widths", h, low=1)
                                             for h in hidden)
        if not self.hidden:
            raise ValueError(f"hidden must list positive layer widths, got {hidden!r}")
        self.control_dt = check_real("control_dt", control_dt, low=0.0, low_open=True,
                                     why="seconds")
        self.substeps = check_int("substeps", substeps, low=1)
        if env_id is not None and not isinstance(env_id, str):
            raise TypeError(f"env_id must be a Gymnasium id (a string) or None, got {env_id!r}")
        self.env_id = env_id
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.bounds: ErrorBounds | None = None
        #: The env's ``plant_config()`` the model was fitted on (``None``: not recorded).
        self.plant: dict[str, Any] | None = None
        #: Free-form JSON-able notes saved with the checkpoint (training config, coverage...).
        self.info: dict[str, Any] = {}
        #: The env's spaces as :func:`ssp_gym.file_identity.space_to_dict` dicts, keys
        #: ``"observation_space"`` and ``"action_space"`` (``None``: not recorded).
        self.spaces: dict[str, Any] | None = None

        layers: list[nn.Module] = []
        width = n
        for h in self.hidden:
            layers += [nn.Linear(width, h), nn.GELU()]
            width = h
        layers.append(nn.Linear(width, n + n * m))
        self.net = nn.Sequential(*layers)
        self.register_buffer("state_mean", torch.zeros(n))
        self.register_buffer("state_std", torch.ones(n))
        self.register_buffer("deriv_scale", torch.ones(n))
        mask = torch.zeros(n, dtype=torch.bool)
        mask[list(self.angle_dims)] = True
        self.register_buffer("angle_mask", mask, persistent=False)
        self.double()

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def position_only(cls, **kwargs: Any) -> ControlAffineODE:
        """The paper's position model ``xdot = f(x) + g(x) u`` (``obs[0:3]``, ``action[0:3]``)."""
        kwargs.setdefault("state_indices", POSITION_STATE_INDICES)
        kwargs.setdefault("action_indices", POSITION_ACTION_INDICES)
        kwargs.setdefault("angle_dims", ())
        return cls(**kwargs)

    @property
    def n_state(self) -> int:
        """State dimension ``n``."""
        return len(self.state_indices)

    @property
    def n_action(self) -> int:
        """Modelled action dimension ``m``."""
        return len(self.action_indices)

    @property
    def has_angle_mask(self) -> bool:
        """Whether any state dimension is an angle."""
        return len(self.angle_dims) > 0

    def set_normalization(self, states: np.ndarray, derivatives: np.ndarray) -> None:
        """Set the input normalisation and output scale from data.

        Args:
            states: ``(N, n)`` states the model will see (mean and std per dimension).
            derivatives: ``(N, n)`` finite-difference derivatives (their std per dimension
                becomes the scale of ``f`` and of each row of ``g``).
        """
        states = np.asarray(states, dtype=np.float64)
        derivatives = np.asarray(derivatives, dtype=np.float64)
        for name, arr in (("states", states), ("derivatives", derivatives)):
            if arr.ndim != 2 or arr.shape[1] != self.n_state or arr.shape[0] == 0:
                raise ValueError(f"{name} must be (N>0, {self.n_state}), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name} contain NaN or inf")
        mean = states.mean(axis=0)
        std = np.maximum(states.std(axis=0), _STATE_STD_FLOOR)
        scale = np.maximum(np.sqrt(np.mean(derivatives**2, axis=0)), _DERIV_SCALE_FLOOR)
        with torch.no_grad():
            self.state_mean.copy_(torch.from_numpy(mean))
            self.state_std.copy_(torch.from_numpy(std))
            self.deriv_scale.copy_(torch.from_numpy(scale))

    # ------------------------------------------------------------------ dynamics (torch)
    def fg(self, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``f(s)`` of shape ``(..., n)`` and ``g(s)`` of shape ``(..., n, m)``."""
        n, m = self.n_state, self.n_action
        out = self.net((s - self.state_mean) / self.state_std)
        out = out.reshape(*out.shape[:-1], n, m + 1) * self.deriv_scale[:, None]
        return out[..., 0], out[..., 1:]

    def derivative(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """``sdot = f(s) + g(s) a`` for ``s`` ``(..., n)`` and ``a`` ``(..., m)``."""
        f, g = self.fg(s)
        return f + (g @ a.unsqueeze(-1)).squeeze(-1)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`derivative`."""
        return self.derivative(s, a)

    # The integrator runs in normalised coordinates z = (s - mean) / std, where
    # zdot = (scale / std) * (out_f + out_g a): an affine change of coordinates commutes with
    # RK4, so this is the same integration as in s, with fewer autograd nodes per step.
    def _zdot(self, z: torch.Tensor, a1: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        out = self.net(z).unflatten(-1, (self.n_state, self.n_action + 1))
        return (out * a1.unsqueeze(-2)).sum(-1) * c

    def _rk4_z(self, z: torch.Tensor, a1: torch.Tensor, c: torch.Tensor, h: float) -> torch.Tensor:
        for _ in range(self.substeps):
            k1 = self._zdot(z, a1, c)
            k2 = self._zdot(torch.add(z, k1, alpha=0.5 * h), a1, c)
            k3 = self._zdot(torch.add(z, k2, alpha=0.5 * h), a1, c)
            k4 = self._zdot(torch.add(z, k3, alpha=h), a1, c)
            z = z + (h / 6.0) * (k1 + 2.0 * (k2 + k3) + k4)
        return z

    @staticmethod
    def _augment(a: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.ones_like(a[..., :1]), a], dim=-1)

    def step(self, s: torch.Tensor, a: torch.Tensor, dt: float | None = None) -> torch.Tensor:
        """Integrate over ``dt`` (default ``control_dt``) with ``a`` held: RK4, ``substeps``."""
        h = (self.control_dt if dt is None else float(dt)) / self.substeps
        c = self.deriv_scale / self.state_std
        z = self._rk4_z((s - self.state_mean) / self.state_std, self._augment(a), c, h)
        return z * self.state_std + self.state_mean

    def rollout(self, s0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Multi-step prediction: ``s0`` ``(B, n)``, ``actions`` ``(B, H, m)`` -> ``(B, H, n)``.

        Each predicted state is the initial condition of the next step (the paper's rollout).
        """
        h = self.control_dt / self.substeps
        c = self.deriv_scale / self.state_std
        a1 = self._augment(actions)
        z = (s0 - self.state_mean) / self.state_std
        preds = []
        for t in range(actions.shape[1]):
            z = self._rk4_z(z, a1[:, t], c, h)
            preds.append(z)
        return torch.stack(preds, dim=1) * self.state_std + self.state_mean

    def difference(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """``a - b`` with angle dimensions wrapped."""
        return state_difference_torch(a, b, self.angle_mask if self.has_angle_mask else None)

    # ------------------------------------------------------------------ numpy helpers
    def transition_errors(
        self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Signed derivative and one-step errors of transitions in model coordinates.

        Returns ``(sdot* - sdot_hat, s_{t+1} - s_hat_{t+1})`` with the forward difference
        ``sdot* = (s_{t+1} - s_t) / control_dt``; see :mod:`ssp_gym.dynamics.uncertainty`.
        """
        s = _check_2d(states, self.n_state, "states")
        a = _check_2d(actions, self.n_action, "actions")
        s1 = _check_2d(next_states, self.n_state, "next_states")
        if not (s.shape[0] == a.shape[0] == s1.shape[0]):
            raise ValueError("states, actions and next_states need the same number of rows")
        fd = state_difference(s1, s, self.angle_dims) / self.control_dt
        with torch.no_grad():  # on the model's device (the CPU unless moved), numpy out
            dev = self.state_mean.device
            ts, ta = torch.from_numpy(s).to(dev), torch.from_numpy(a).to(dev)
            sdot = self.derivative(ts, ta).cpu().numpy()
            s_hat = self.step(ts, ta).cpu().numpy()
        return fd - sdot, state_difference(s1, s_hat, self.angle_dims)

    def numpy(self) -> FastControlAffine:
        """The fast numpy route (:class:`~ssp_gym.dynamics.fast.FastControlAffine`): a CPU copy
        of the weights, whatever device the model is on (what the safety filter evaluates)."""
        return FastControlAffine.from_model(self)

    # ------------------------------------------------------------------ env glue
    def select_state(self, observation: Mapping[str, Any] | np.ndarray) -> np.ndarray:
        """The model state from an env observation (a goal dict or a flat vector)."""
        obs = observation["observation"] if isinstance(observation, Mapping) else observation
        obs = np.asarray(obs, dtype=np.float64)
        return obs[..., list(self.state_indices)]

    def select_action(self, action: np.ndarray) -> np.ndarray:
        """The modelled action entries of an env action."""
        return np.asarray(action, dtype=np.float64)[..., list(self.action_indices)]

    def check_compatible(self, env: Any) -> None:
        """Raise ``ValueError`` unless ``env`` (a ``gym.Env``) fits this model.

        Checks the env id (when both are known), that the observation (or its
        ``"observation"`` entry) and the action are 1-D boxes wide enough for the selections,
        and their exact widths when the model recorded them. (The safety filter compares the
        task and the plant itself: :func:`ssp_gym.dynamics.compat.plant_mismatch`.)
        """
        env_id = getattr(getattr(env, "spec", None), "id", None)
        if self.env_id is not None and env_id is not None and env_id != self.env_id:
            raise ValueError(
                f"this dynamics model was trained on {self.env_id!r} but the env is {env_id!r}; "
                f"load the model made for {env_id!r} (ssp_gym.dynamics.pretrained({env_id!r}))"
            )
        self.check_spaces(env_id, env.observation_space, env.action_space)

    def check_spaces(self, env_id: str | None, observation_space: Any, action_space: Any) -> None:
        """Raise ``ValueError`` unless the env's (single, not batched) spaces fit the model's
        selections and recorded widths."""
        check_spaces(self.state_indices, self.action_indices, self.obs_dim, self.action_dim,
                     observation_space, action_space)

    # ------------------------------------------------------------------ checkpoints
    def metadata(self) -> dict[str, Any]:
        """Everything but the weights, JSON-able."""
        spaces = self.spaces or {}
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "env_id": self.env_id,
            "state_indices": list(self.state_indices),
            "action_indices": list(self.action_indices),
            "angle_dims": list(self.angle_dims),
            "hidden": list(self.hidden),
            "activation": "gelu",
            "control_dt": self.control_dt,
            "substeps": self.substeps,
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "bounds": None if self.bounds is None else self.bounds.to_dict(),
            "plant": self.plant,
            "info": self.info,
            "identity": None if self.env_id is None else identity(
                self.env_id, spaces.get("observation_space"), spaces.get("action_space")),
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write weights, normalisation and metadata (a safe, code-free checkpoint) with its
        checksum; written next to ``path`` and renamed into place, so a failed write leaves an
        existing file as it was."""
        tensors = {k: v.detach().cpu().clone() for k, v in self.state_dict().items()}
        _write_checkpoint(path, self.metadata(), tensors)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ControlAffineODE:
        """Read a checkpoint written by :meth:`save`; ``ValueError`` if it is not one."""
        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no dynamics checkpoint at {path!r}")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for a damaged zip or pickle
            raise ValueError(
                f"{path!r} is not a readable ssp-gym dynamics checkpoint (corrupted or not a "
                f"torch file): {type(exc).__name__}: {exc}"
            ) from exc
        return cls.from_payload(payload, source=path)

    @classmethod
    def from_payload(cls, payload: Any, source: str = "<payload>") -> ControlAffineODE:
        """Build a model from the dict :meth:`save` writes (validated)."""
        if not isinstance(payload, dict) or "metadata_json" not in payload:
            raise ValueError(f"{source!r} is not an ssp-gym dynamics checkpoint (no metadata)")
        try:
            meta = json.loads(payload["metadata_json"])
        except (TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{source!r}: checkpoint metadata is not valid JSON: {exc}") from exc
        if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(
                f"{source!r} is not an ssp-gym dynamics checkpoint "
                f"(format {meta.get('format') if isinstance(meta, dict) else None!r})"
            )
        version = meta.get("format_version")
        if version == 1:
            raise ValueError(
                f"{source!r} is a version-1 dynamics checkpoint (no identity or checksum); "
                f"this ssp-gym reads version {CHECKPOINT_VERSION}: upgrade it, tensors "
                f"unchanged, with `ssp-gym upgrade-files {source} --in-place`")
        if version != CHECKPOINT_VERSION:
            raise ValueError(
                f"{source!r} has checkpoint format version {version!r}; this ssp-gym reads "
                f"version {CHECKPOINT_VERSION}: retrain it (ssp-gym train-dynamics) or use the "
                "matching ssp-gym release"
            )
        required = ("state_indices", "action_indices", "angle_dims", "hidden", "control_dt",
                    "substeps")
        missing = [k for k in required if k not in meta]
        if missing:
            raise ValueError(f"{source!r}: checkpoint metadata lacks {missing}")
        if meta.get("activation", "gelu") != "gelu":
            raise ValueError(f"{source!r}: unsupported activation {meta['activation']!r}")
        tensors = payload.get("tensors")
        if not isinstance(tensors, dict):
            raise ValueError(f"{source!r}: checkpoint has no tensors")
        check_checksum(meta, tensors, repr(source))  # before anything is built from it
        ident = meta.get("identity")
        if ident is not None and (not isinstance(ident, dict)
                                  or ident.get("env_id") != meta.get("env_id")):
            raise ValueError(f"{source!r}: the checkpoint's identity {ident!r:.80} does not "
                             f"name its env_id {meta.get('env_id')!r}")

        def build() -> ControlAffineODE:
            try:  # the metadata's indices, widths and periods are checked as a user's are
                model = cls(
                    state_indices=meta["state_indices"],
                    action_indices=meta["action_indices"],
                    angle_dims=meta["angle_dims"],
                    hidden=meta["hidden"],
                    control_dt=meta["control_dt"],
                    substeps=meta["substeps"],
                    env_id=meta.get("env_id"),
                    obs_dim=meta.get("obs_dim"),
                    action_dim=meta.get("action_dim"),
                )
            except (TypeError, ValueError) as exc:
                raise ValueError(f"{source!r}: bad checkpoint metadata: {exc}") from exc
            _check_tensor_shapes(model, tensors, source)
            return model

        # the declared layers are compared with the tensors before they are allocated
        model = check_shapes_first(build, str(source))
        if not all(torch.all(torch.isfinite(t)) for t in tensors.values()):
            bad = next(k for k, t in tensors.items() if not torch.all(torch.isfinite(t)))
            raise ValueError(f"{source!r}: tensor {bad!r} contains NaN or inf")
        model.load_state_dict({k: t.to(torch.float64) for k, t in tensors.items()})
        if meta.get("bounds") is not None:
            model.bounds = _read_bounds(meta["bounds"], model.n_state, source)
        plant = meta.get("plant")
        if plant is not None and not isinstance(plant, dict):
            raise ValueError(f"{source!r}: checkpoint 'plant' must be a dict, got {plant!r}")
        model.plant = plant
        model.info = dict(meta.get("info") or {})
        if ident is not None and ident.get("observation_space") is not None:
            model.spaces = {"observation_space": ident["observation_space"],
                            "action_space": ident.get("action_space")}
        model.eval()
        return model


def _write_checkpoint(path: str | os.PathLike[str], meta: dict[str, Any],
                      tensors: dict[str, Any]) -> None:
    """``torch.save`` of the checkpoint payload with a fresh checksum, atomically."""
    header = with_checksum(meta, tensors)
    with atomic_write(path) as tmp:
        torch.save({"metadata_json": json.dumps(header), "tensors": tensors}, tmp)


def upgrade_checkpoint(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
                       spaces: Any = None, overwrite: bool = False) -> None:
    """Rewrite the checkpoint ``src`` in the current format at ``dst`` (may be ``src`` with
    ``overwrite=True``): the tensors and every metadata entry as they are, plus the identity of
    the env id it records and a fresh checksum. ``spaces(env_id)`` returns that env's
    ``(observation_space, action_space)`` (``None``: the spaces are not recorded; this layer
    makes no env). A version-1 file has no checksum, so nothing shows whether it was damaged
    before; a current one is verified first.

    Raises:
        ValueError: not a dynamics checkpoint, or a current one whose checksum fails.
        FileExistsError: ``dst`` exists and not ``overwrite``.
    """
    src = os.fspath(src)
    try:
        payload = torch.load(src, map_location="cpu", weights_only=True)
        meta = json.loads(payload["metadata_json"])
        tensors = payload["tensors"]
    except Exception as exc:  # torch and json raise many types on a foreign file
        raise ValueError(f"{src!r} is not a readable ssp-gym dynamics checkpoint "
                         f"({type(exc).__name__}: {exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != CHECKPOINT_FORMAT or not isinstance(
            tensors, dict):
        raise ValueError(f"{src!r} is not an ssp-gym dynamics checkpoint")
    if meta.get("format_version") == CHECKPOINT_VERSION:
        check_checksum(meta, tensors, repr(src))
    elif meta.get("format_version") != 1:
        raise ValueError(f"{src!r} has checkpoint version {meta.get('format_version')!r}; "
                         f"this ssp-gym upgrades version 1 to {CHECKPOINT_VERSION}")
    check_output_file(dst, overwrite=overwrite, flag="output")
    env_id = meta.get("env_id")
    obs_space, act_space = spaces(env_id) if spaces is not None and env_id else (None, None)
    meta = {**meta, "format_version": CHECKPOINT_VERSION,
            "identity": None if env_id is None else identity(env_id, obs_space, act_space)}
    _write_checkpoint(dst, meta, tensors)


def _read_bounds(table: Any, n_state: int, source: Any) -> ErrorBounds:
    """The checkpoint's error bounds, refused (``ValueError`` naming the file) unless they are
    finite, non-negative and one per state dimension: a filter would otherwise act on them."""
    try:
        if not isinstance(table, dict):
            raise ValueError(f"must be a table, got {table!r:.60}")
        bounds = ErrorBounds.from_dict(table)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{source!r}: the checkpoint's error bounds are not valid: {exc}") from exc
    for name in ("e_sdot", "e_s"):
        values = getattr(bounds, name)
        if values.ndim != 1 or values.size != n_state:
            raise ValueError(f"{source!r}: the checkpoint's bounds {name} have {values.size} "
                             f"entries, the model's state {n_state}")
    return bounds


def _check_tensor_shapes(model: nn.Module, tensors: dict[str, Any], source: Any) -> None:
    """``ValueError`` unless ``tensors`` has exactly ``model``'s entries, each a tensor of the
    right shape (``model`` may live on the ``meta`` device: only shapes are read)."""
    expected = model.state_dict()
    missing_t = sorted(set(expected) - set(tensors))
    extra_t = sorted(set(tensors) - set(expected))
    if missing_t or extra_t:
        raise ValueError(
            f"{source!r}: checkpoint tensors do not match the architecture in its metadata "
            f"(missing {missing_t}, unexpected {extra_t})"
        )
    for k, v in expected.items():
        t = tensors[k]
        if not isinstance(t, torch.Tensor) or t.shape != v.shape:
            raise ValueError(
                f"{source!r}: tensor {k!r} has shape "
                f"{getattr(t, 'shape', None)}, expected {tuple(v.shape)}"
            )


def _index_tuple(indices: Sequence[int], name: str, width: int | None,
                 what: str) -> tuple[int, ...]:
    """Distinct integer indices (not empty) into an axis of ``width`` entries (unchecked when
    ``None``)."""
    out = tuple(check_index_list(name, indices, bound=width).tolist())
    if not out:
        raise ValueError(f"{name} must pick at least one entry of the env's {what}")
    if width is None and min(out) < 0:
        raise ValueError(f"{name} must be distinct non-negative integers, got {indices!r}")
    return out


def _check_2d(x: np.ndarray, width: int, name: str) -> np.ndarray:
    arr = np.ascontiguousarray(x, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"{name} must have shape (N, {width}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contain NaN or inf")
    return arr

