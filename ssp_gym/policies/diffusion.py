"""Diffusion policy: a DDPM over the action conditioned on the state (Chi et al. 2023, the
paper's "Diffusion-based Imitation Learning"), with a small MLP denoiser.

Noise schedule: the squared-cosine schedule of Nichol & Dhariwal (2021) over ``K`` training
steps, ``alpha_bar(k) = cos^2(((k / K) + s) / (1 + s) * pi / 2) / cos^2(s / (1 + s) * pi / 2)``
with ``s = 0.008`` and ``mu_k = 1 - alpha_bar(k) / alpha_bar(k - 1)`` clipped to ``0.999`` (the
paper's ``q(a^k | a^{k-1}) = N(sqrt(1 - mu_k) a^{k-1}, mu_k I)``). The denoiser ``g(a^k, k, s)``
predicts the added noise; training minimises ``||eps - g(a^k, k, s)||^2``.

Sampling with ``inference_steps`` steps walks an evenly spaced subsequence of the ``K`` steps with
the DDIM update (Song et al. 2021): from ``a^k``,

    a0 = clip((a^k - sqrt(1 - ab_k) g) / sqrt(ab_k), -1, 1)
    sigma = eta * sqrt((1 - ab_j) / (1 - ab_k)) * sqrt(1 - ab_k / ab_j)
    a^j = sqrt(ab_j) a0 + sqrt(1 - ab_j - sigma^2) g + sigma z

for the next step ``j < k`` (``ab = alpha_bar``). With ``inference_steps == K`` and ``eta = 1``
this is exactly the DDPM ancestral step ``alpha_1 (a^k - alpha_2 g) + N(0, alpha_3)`` of the
paper; ``eta = 0`` is deterministic given the initial noise. Every random draw comes from a
``torch.Generator`` seeded with ``seed``; ``predict(deterministic=True)`` reseeds it at every call,
so one observation always gives one action.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp_gym.policies.base import Policy, flat_state
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import Normalizer, mlp

__all__ = ["DiffusionConfig", "DiffusionPolicy", "cosine_schedule", "train_diffusion"]


def cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """The squared-cosine ``mu_k`` (DDPM's ``beta_k``), ``k = 1..K`` as a ``(K,)`` tensor."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((k + 1) / num_steps) / alpha_bar(k / num_steps), max_beta)
             for k in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float32)


def _timestep_embedding(k: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding ``(N, dim)`` of integer steps ``(N,)``."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    args = k.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=1)


class DiffusionPolicy(Policy):
    """DDPM action sampler conditioned on ``[observation, desired_goal]`` (see the module doc).

    Args:
        obs_dim, goal_dim: sizes of ``observation`` and ``desired_goal``.
        mean, std: normalisation statistics of the concatenated state.
        action_dim: action size.
        hidden: denoiser hidden widths.
        num_train_steps: ``K``, diffusion steps of the schedule.
        inference_steps: denoising steps at inference (``1..K``).
        eta: DDIM stochasticity (0 deterministic, 1 DDPM-like).
        embed_dim: size of the step embedding.
        seed: seed of the initialisation and of the sampling generator.
    """

    algo = "dp"

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        mean: np.ndarray | Sequence[float],
        std: np.ndarray | Sequence[float],
        action_dim: int = 5,
        hidden: Sequence[int] = (256, 256),
        num_train_steps: int = 100,
        inference_steps: int = 10,
        eta: float = 0.0,
        embed_dim: int = 32,
        seed: int = 0,
    ) -> None:
        if obs_dim < 1 or goal_dim < 0 or action_dim < 1 or embed_dim < 2 or embed_dim % 2:
            raise ValueError("obs_dim, action_dim >= 1, goal_dim >= 0, embed_dim even >= 2")
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {eta}")
        self.obs_dim, self.goal_dim, self.action_dim = int(obs_dim), int(goal_dim), int(action_dim)
        self.hidden = tuple(int(h) for h in hidden)
        self.num_train_steps = int(num_train_steps)
        self.embed_dim = int(embed_dim)
        self.eta = float(eta)
        self.seed = int(seed)
        self.betas = cosine_schedule(self.num_train_steps)
        self.alpha_bar = torch.cumprod(1.0 - self.betas, dim=0)
        self.inference_steps = self._check_inference_steps(inference_steps)
        torch.manual_seed(seed)
        self.norm = Normalizer(mean, std)
        if self.norm.mean.shape[0] != obs_dim + goal_dim:
            raise ValueError(f"mean/std must have {obs_dim + goal_dim} entries")
        self.net = mlp([action_dim + embed_dim + obs_dim + goal_dim, *self.hidden, action_dim],
                       activation=nn.Mish)
        self.generator = torch.Generator().manual_seed(self.seed)

    def _check_inference_steps(self, n: int) -> int:
        if not 1 <= int(n) <= self.num_train_steps:
            raise ValueError(
                f"inference_steps must be in 1..{self.num_train_steps} (the schedule's steps), "
                f"got {n}"
            )
        return int(n)

    def set_inference_steps(self, n: int) -> None:
        """Change the number of denoising steps used by :meth:`predict`."""
        self.inference_steps = self._check_inference_steps(n)

    def parameters(self) -> Any:
        """Trainable parameters."""
        return self.net.parameters()

    def noise_prediction(self, a_k: torch.Tensor, k: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``g(a^k, k, s)`` for noisy actions ``(N, m)``, steps ``(N,)`` (0-based), states."""
        inp = torch.cat([a_k, _timestep_embedding(k, self.embed_dim), self.norm(x)], dim=1)
        return self.net(inp)

    def loss(self, x: torch.Tensor, a0: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """The denoising loss on a batch of states ``x`` and clean actions ``a0``."""
        n = a0.shape[0]
        k = torch.randint(0, self.num_train_steps, (n,), generator=generator)
        eps = torch.randn(a0.shape, generator=generator)
        ab = self.alpha_bar[k][:, None]
        a_k = ab.sqrt() * a0 + (1 - ab).sqrt() * eps
        return nn.functional.mse_loss(self.noise_prediction(a_k, k, x), eps)

    @torch.no_grad()
    def sample(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Actions ``(N, m)`` for states ``(N, d)`` (see the module docstring)."""
        gen = generator if generator is not None else self.generator
        n = x.shape[0]
        steps = np.linspace(self.num_train_steps - 1, 0, self.inference_steps).round().astype(int)
        steps = list(dict.fromkeys(int(s) for s in steps))  # strictly decreasing, unique
        a = torch.randn((n, self.action_dim), generator=gen)
        for i, k in enumerate(steps):
            ab = self.alpha_bar[k]
            ab_prev = self.alpha_bar[steps[i + 1]] if i + 1 < len(steps) else torch.tensor(1.0)
            eps = self.noise_prediction(a, torch.full((n,), k, dtype=torch.long), x)
            a0 = ((a - (1 - ab).sqrt() * eps) / ab.sqrt()).clamp(-1.0, 1.0)
            sigma = self.eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
            dir_coef = (1 - ab_prev - sigma**2).clamp(min=0).sqrt()
            a = ab_prev.sqrt() * a0 + dir_coef * eps
            if i + 1 < len(steps) and float(sigma) > 0:
                a = a + sigma * torch.randn(a.shape, generator=gen)
        return a.clamp(-1.0, 1.0)

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        x = flat_state(obs)
        if x.shape[1] != self.obs_dim + self.goal_dim:
            raise ValueError(
                f"this policy takes observation+goal of {self.obs_dim}+{self.goal_dim} entries, "
                f"got {x.shape[1]}: was it trained on another task?"
            )
        gen = torch.Generator().manual_seed(self.seed) if deterministic else self.generator
        return self.sample(torch.as_tensor(x, dtype=torch.float32), gen).numpy()

    def _metadata(self) -> dict[str, Any]:
        return {
            "obs_dim": self.obs_dim, "goal_dim": self.goal_dim, "action_dim": self.action_dim,
            "hidden": list(self.hidden), "num_train_steps": self.num_train_steps,
            "inference_steps": self.inference_steps, "eta": self.eta,
            "embed_dim": self.embed_dim, "seed": self.seed,
        }

    def _tensors(self) -> dict[str, Any]:
        out = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        out.update({f"norm.{k}": v for k, v in self.norm.state_dict().items()})
        return out

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> DiffusionPolicy:
        pol = cls(
            meta["obs_dim"], meta["goal_dim"], tensors["norm.mean"].numpy(),
            tensors["norm.std"].numpy(), meta["action_dim"], meta["hidden"],
            meta["num_train_steps"], meta["inference_steps"], meta["eta"], meta["embed_dim"],
            meta["seed"],
        )
        pol.net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        return pol


@dataclass
class DiffusionConfig:
    """Diffusion-policy training settings.

    Attributes:
        epochs: passes over the demonstration pairs.
        batch_size: pairs per gradient step.
        lr: AdamW learning rate.
        hidden: denoiser hidden widths.
        num_train_steps: ``K`` of the noise schedule.
        inference_steps: denoising steps at inference.
        eta: DDIM stochasticity at inference.
        seed: seed of initialisation, batches, noise and sampling.
    """

    epochs: int = 100
    batch_size: int = 256
    lr: float = 1e-3
    hidden: tuple[int, ...] = (256, 256)
    num_train_steps: int = 100
    inference_steps: int = 10
    eta: float = 0.0
    seed: int = 0


def train_diffusion(
    demos: Demonstrations,
    config: DiffusionConfig | None = None,
    *,
    callback: Callable[[int, float, Any], None] | None = None,
) -> tuple[DiffusionPolicy, list[float]]:
    """Fit a :class:`DiffusionPolicy` on the demonstration pairs; returns it and the mean loss
    of each epoch (``callback(epoch, loss, policy)`` after each)."""
    cfg = config or DiffusionConfig()
    if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise ValueError("epochs and batch_size must be >= 1 and lr > 0")
    obs, actions = demos.pairs()
    mean, std = demos.obs_stats()
    pol = DiffusionPolicy(
        obs["observation"].shape[1], obs["desired_goal"].shape[1], mean, std, actions.shape[1],
        cfg.hidden, cfg.num_train_steps, cfg.inference_steps, cfg.eta, seed=cfg.seed,
    )
    x = torch.as_tensor(flat_state(obs), dtype=torch.float32)
    y = torch.as_tensor(np.clip(actions, -1.0, 1.0), dtype=torch.float32)
    opt = torch.optim.AdamW(pol.parameters(), lr=cfg.lr, weight_decay=1e-6)
    total_steps = cfg.epochs * math.ceil(x.shape[0] / cfg.batch_size)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=total_steps)
    gen = torch.Generator().manual_seed(cfg.seed)
    losses = []
    for epoch in range(cfg.epochs):
        perm = torch.randperm(x.shape[0], generator=gen)
        total, count = 0.0, 0
        for i in range(0, x.shape[0], cfg.batch_size):
            idx = perm[i : i + cfg.batch_size]
            loss = pol.loss(x[idx], y[idx], gen)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * idx.numel()
            count += idx.numel()
        losses.append(total / count)
        if callback is not None:
            callback(epoch, losses[-1], pol)
    return pol, losses
