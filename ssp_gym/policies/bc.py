"""Behaviour cloning: an MLP regressing the expert's action on the normalised state.

:func:`train_bc` trains on ``device`` (``"auto"``: CUDA, else MPS, else the CPU;
:func:`ssp_gym.devices.resolve_device`) and returns the policy there; :meth:`BCPolicy.to` moves
it, and a saved file always loads on the CPU. A fixed seed reproduces the file bit for bit on
the CPU and statistically on a GPU (:mod:`ssp_gym.devices`).

>>> import numpy as np
>>> from ssp_gym.policies import BCPolicy
>>> pol = BCPolicy(obs_dim=13, goal_dim=3, mean=np.zeros(16), std=np.ones(16), seed=0)
>>> obs = {"observation": np.zeros(13), "desired_goal": np.zeros(3)}
>>> pol.predict(obs)[0].shape
(5,)
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import Policy, flat_state
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import MIN_RANGE, Normalizer, mlp
from ssp_gym.validation import check_annotated

__all__ = ["BCConfig", "BCPolicy", "train_bc"]


class BCPolicy(Policy):
    """``a = tanh(MLP(normalise([observation, desired_goal])))``.

    Action entries that never vary in the demonstrations (the yaw of a task whose expert never
    turns the tool) are emitted at their demonstrated value (``held``): a regressed output there
    can only be the network's own error, which accumulates into a turned tool and then a state
    far outside the data (the yaw is normalised by a floored std).

    Args:
        obs_dim, goal_dim: sizes of ``observation`` and ``desired_goal``.
        mean, std: normalisation statistics of the concatenated state.
        action_dim: action size (5 in every SSP task).
        hidden: hidden layer widths.
        seed: initialisation seed.
        held: per action entry the value to emit always, NaN for the entries the network
            predicts (default: none held).
    """

    algo = "bc"

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        mean: np.ndarray | Sequence[float],
        std: np.ndarray | Sequence[float],
        action_dim: int = 5,
        hidden: Sequence[int] = (256, 256),
        seed: int = 0,
        held: np.ndarray | Sequence[float] | None = None,
    ) -> None:
        if obs_dim < 1 or goal_dim < 0 or action_dim < 1:
            raise ValueError("obs_dim and action_dim must be >= 1, goal_dim >= 0")
        self.obs_dim, self.goal_dim, self.action_dim = int(obs_dim), int(goal_dim), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        torch.manual_seed(seed)
        self.norm = Normalizer(mean, std)
        if self.norm.mean.shape[0] != obs_dim + goal_dim:
            raise ValueError(f"mean/std must have {obs_dim + goal_dim} entries")
        self.net = mlp([obs_dim + goal_dim, *self.hidden, action_dim])
        self.seed = int(seed)
        hold = np.full(action_dim, np.nan) if held is None else np.asarray(held, dtype=float)
        if hold.shape != (action_dim,):
            raise ValueError(f"held must have {action_dim} entries (NaN: not held), got shape "
                             f"{hold.shape}")
        if np.any(np.abs(hold[~np.isnan(hold)]) > 1):
            raise ValueError(f"held values must be actions in [-1, 1], got {hold}")
        self.held = torch.as_tensor(hold, dtype=torch.float32)
        self._held_mask = ~torch.isnan(self.held)

    @property
    def device(self) -> torch.device:
        """The device the network is on (the CPU after :meth:`load`)."""
        return self.held.device

    def to(self, device: DeviceSpec) -> BCPolicy:
        """Move the network to ``device`` (any :func:`~ssp_gym.devices.resolve_device` spec);
        returns the policy. Actions come back as numpy arrays from any device."""
        dev = resolve_device(device)
        self.net.to(dev)
        self.norm.to(dev)
        self.held = self.held.to(dev)
        self._held_mask = self._held_mask.to(dev)
        return self

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Flat states ``(N, d)`` on the policy's device -> actions ``(N, m)`` in ``[-1, 1]``
        (held entries fixed)."""
        out = torch.tanh(self.net(self.norm(x)))
        if bool(self._held_mask.any()):
            out = torch.where(self._held_mask, self.held, out)
        return out

    def parameters(self) -> Any:
        """Trainable parameters."""
        return self.net.parameters()

    def _check_dims(self, x: np.ndarray) -> None:
        if x.shape[1] != self.obs_dim + self.goal_dim:
            raise ValueError(
                f"this policy takes observation+goal of {self.obs_dim}+{self.goal_dim} entries, "
                f"got {x.shape[1]}: was it trained on another task?"
            )

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        x = flat_state(obs)
        self._check_dims(x)
        with torch.no_grad():
            x_t = torch.as_tensor(x, dtype=torch.float32, device=self.device)
            return self.forward(x_t).cpu().numpy()

    def _metadata(self) -> dict[str, Any]:
        return {"obs_dim": self.obs_dim, "goal_dim": self.goal_dim,
                "action_dim": self.action_dim, "hidden": list(self.hidden), "seed": self.seed}

    def _tensors(self) -> dict[str, Any]:
        out = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        out.update({f"norm.{k}": v for k, v in self.norm.state_dict().items()})
        # mask and values rather than NaN for "not held": files compare and hash exactly
        out["held_mask"] = self._held_mask.clone()
        out["held_value"] = torch.nan_to_num(self.held, nan=0.0)
        return out

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> BCPolicy:
        held = None
        if "held_mask" in tensors:
            held = np.where(tensors["held_mask"].numpy(), tensors["held_value"].double().numpy(),
                            np.nan)
        pol = cls(meta["obs_dim"], meta["goal_dim"], tensors["norm.mean"].numpy(),
                  tensors["norm.std"].numpy(), meta["action_dim"], meta["hidden"], meta["seed"],
                  held)
        pol.net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        return pol


@dataclass
class BCConfig:
    """Behaviour-cloning training settings.

    Attributes:
        epochs: passes over the demonstration pairs.
        batch_size: pairs per gradient step.
        lr: Adam learning rate.
        hidden: hidden layer widths.
        seed: seed of the initialisation and the shuffling.
    """

    epochs: int = 50
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    seed: int = 0

    def __post_init__(self) -> None:
        check_annotated(BCConfig, vars(self))  # strict types (True is no epoch count)


def train_bc(
    demos: Demonstrations,
    config: BCConfig | None = None,
    *,
    callback: Callable[[int, float, Any], None] | None = None,
    device: DeviceSpec = "auto",
) -> tuple[BCPolicy, list[float]]:
    """Fit a :class:`BCPolicy` by MSE regression; returns it and the mean loss of each epoch.

    ``callback(epoch, loss, policy)`` is called after every epoch (progress, evaluation).
    ``device``: where to train (:func:`~ssp_gym.devices.resolve_device`); the network is
    initialised and the minibatches are drawn on the CPU either way, and the policy is returned
    on ``device``.
    """
    cfg = config or BCConfig()
    if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise ValueError("epochs and batch_size must be >= 1 and lr > 0")
    dev = resolve_device(device)
    obs, actions = demos.pairs()
    mean, std = demos.obs_stats()
    low, high = demos.action_range()
    held = np.where(high - low < MIN_RANGE, (low + high) / 2, np.nan)
    pol = BCPolicy(obs["observation"].shape[1], obs["desired_goal"].shape[1], mean, std,
                   actions.shape[1], cfg.hidden, cfg.seed, np.clip(held, -1.0, 1.0)).to(dev)
    x = torch.as_tensor(flat_state(obs), dtype=torch.float32, device=dev)
    y = torch.as_tensor(actions, dtype=torch.float32, device=dev)
    opt = torch.optim.Adam(pol.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(cfg.seed)
    losses = []
    for epoch in range(cfg.epochs):
        perm = torch.randperm(x.shape[0], generator=gen)
        total, count = 0.0, 0
        for i in range(0, x.shape[0], cfg.batch_size):
            idx = perm[i : i + cfg.batch_size].to(dev)
            loss = nn.functional.mse_loss(pol.forward(x[idx]), y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * idx.numel()
            count += idx.numel()
        losses.append(total / count)
        if callback is not None:
            callback(epoch, losses[-1], pol)
    return pol, losses
