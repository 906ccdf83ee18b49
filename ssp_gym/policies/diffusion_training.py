"""Training the diffusion policy (:func:`train_diffusion`, what ``ssp-gym train --algo dp`` runs).

One sample per demonstrated step up to ``idle_tail`` steps after the expert's last move (the
scripted experts reach the goal in about a third of an episode and then hold still; left in,
those identical "stay" windows dominate the data and the rare last millimetres of the approach
are underfitted), AdamW (betas 0.95/0.999, weight decay 1e-6, Chi et al.'s), a linear warm-up
then cosine decay of the learning rate, and an exponential moving average of the weights with
Chi et al.'s warm-up ``decay = min(1 - (1 + step) ** -0.75, 0.9999)``. The EMA weights are the
policy's: they are evaluated, checkpointed and saved. The peak learning rate defaults to 1e-3,
not Chi et al.'s 1e-4: their 1e-4 is set for networks ~700 times larger trained for thousands
of epochs, while this policy gets the paper's 20k gradient steps; with 1e-4 the small U-Net is
still far from converged at that budget (docs/performance.md has the comparison).

The policy, its sampler and its acting are :mod:`ssp_gym.policies.diffusion`.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import flat_state, goal_relative_state
from ssp_gym.policies.chunks import DEPARTURE_THRESHOLD
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.diffusion import JAW_ACTION_ENTRY, DiffusionPolicy
from ssp_gym.validation import check_annotated

__all__ = ["DiffusionConfig", "train_diffusion", "training_windows"]


@dataclass
class DiffusionConfig:
    """Diffusion-policy training settings (the architecture ones as in :class:`DiffusionPolicy`).

    Attributes:
        epochs: passes over the training samples (:func:`training_windows`; ``ssp-gym train``
            sets it from ``--steps``).
        batch_size: samples per gradient step.
        lr: peak AdamW learning rate.
        weight_decay: AdamW weight decay.
        warmup_steps: gradient steps of the linear learning-rate warm-up (then cosine decay to 0).
        ema_power, ema_max_decay: EMA warm-up ``decay = min(1 - (1 + step) ** -power, max)``.
        n_obs, horizon, n_action: observation, prediction and action horizons.
        denoiser: ``"unet"`` or ``"mlp"``.
        down_dims, kernel_size, n_groups, cond_hidden: U-Net settings.
        hidden: MLP-denoiser widths.
        step_embed_dim: diffusion-step embedding size.
        num_train_steps: ``K`` of the noise schedule.
        inference_steps: denoising steps per sample.
        eta: DDIM stochasticity at inference.
        idle_tail: train on the steps up to this many after the expert's last move in each
            demonstration (:meth:`~ssp_gym.policies.demos.Demonstrations.sequences`); ``None``:
            every step, the idle tail included.
        seed: seed of initialisation, batches, training noise and the sampling generator.
        goal_relative: condition on the goal error too (:class:`DiffusionPolicy`).
        activation: U-Net activation (:class:`DiffusionPolicy`).
        gripper_entry: the action entry whose sign changes are confirmed by a fresh sample
            (:class:`DiffusionPolicy`; default the SSP jaw, :data:`JAW_ACTION_ENTRY`), or a
            tuple of such entries (:func:`~ssp_gym.policies.train_policy` gives the two-arm
            tasks each arm's jaw when ``gripper_entry`` is not set); it changes acting only,
            not training.
        departure_threshold: re-plan on a departure from the plan (:class:`DiffusionPolicy`);
            acting only.
    """

    epochs: int = 128
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    n_obs: int = 2
    horizon: int = 16
    n_action: int = 8
    denoiser: str = "unet"
    down_dims: tuple[int, ...] = (16, 32)
    kernel_size: int = 5
    n_groups: int = 8
    cond_hidden: tuple[int, ...] = (256, 256)
    hidden: tuple[int, ...] = (256, 256)
    step_embed_dim: int = 32
    num_train_steps: int = 100
    inference_steps: int = 10
    eta: float = 0.0
    idle_tail: int | None = 16
    seed: int = 0
    goal_relative: bool = True
    activation: str = "mish"
    gripper_entry: int | tuple[int, ...] | None = JAW_ACTION_ENTRY
    departure_threshold: float | None = DEPARTURE_THRESHOLD

    def __post_init__(self) -> None:
        check_annotated(DiffusionConfig, vars(self))  # strict types ("no" is no bool)


def training_windows(
    demos: Demonstrations, config: DiffusionConfig
) -> tuple[np.ndarray, np.ndarray]:
    """The training samples of ``config``: state histories ``(N, n_obs, d)`` and action
    sequences ``(N, horizon, m)`` (one per kept demonstrated step)."""
    state_fn = goal_relative_state if config.goal_relative else flat_state
    return demos.sequences(config.n_obs, config.horizon, config.idle_tail, state_fn)


def _lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to 0 at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def train_diffusion(
    demos: Demonstrations,
    config: DiffusionConfig | None = None,
    *,
    callback: Callable[[int, float, Any], None] | None = None,
    device: DeviceSpec = "auto",
) -> tuple[DiffusionPolicy, list[float]]:
    """Fit a :class:`DiffusionPolicy` on the demonstrations (see the module docstring).

    Returns the policy (EMA weights, sampling generator at its seed) on ``device`` and the mean
    loss of each epoch; ``callback(epoch, loss, policy)`` runs after each epoch (the policy then
    holds the EMA weights so far). ``device`` (:func:`~ssp_gym.devices.resolve_device`): where
    the denoiser trains; the weights are initialised, the batches shuffled and the noise drawn
    on the CPU either way.
    """
    cfg = config or DiffusionConfig()
    if cfg.epochs < 1 or cfg.batch_size < 1 or not cfg.lr > 0:
        raise ValueError(f"epochs and batch_size must be >= 1 and lr > 0, got {cfg.epochs}, "
                         f"{cfg.batch_size}, {cfg.lr}")
    if cfg.warmup_steps < 0 or cfg.weight_decay < 0 or not 0 <= cfg.ema_max_decay < 1:
        raise ValueError("warmup_steps and weight_decay must be >= 0, ema_max_decay in [0, 1)")
    if not cfg.ema_power > 0:
        raise ValueError(f"ema_power must be > 0, got {cfg.ema_power}")
    dev = resolve_device(device)
    first = demos.episodes[0].obs
    obs_low, obs_high = demos.obs_range(
        state_fn=goal_relative_state if cfg.goal_relative else flat_state)
    act_low, act_high = demos.action_range()
    pol = DiffusionPolicy(
        first["observation"].shape[1], first["desired_goal"].shape[1], obs_low, obs_high,
        act_low, act_high, n_obs=cfg.n_obs, horizon=cfg.horizon, n_action=cfg.n_action,
        denoiser=cfg.denoiser, down_dims=cfg.down_dims, kernel_size=cfg.kernel_size,
        n_groups=cfg.n_groups, cond_hidden=cfg.cond_hidden, hidden=cfg.hidden,
        step_embed_dim=cfg.step_embed_dim,
        num_train_steps=cfg.num_train_steps, inference_steps=cfg.inference_steps, eta=cfg.eta,
        seed=cfg.seed, goal_relative=cfg.goal_relative, activation=cfg.activation,
        gripper_entry=cfg.gripper_entry, departure_threshold=cfg.departure_threshold,
    ).to(dev)
    obs_np, act_np = training_windows(demos, cfg)
    obs_seq = torch.as_tensor(obs_np, dtype=torch.float32, device=dev)
    act_seq = torch.as_tensor(np.clip(act_np, -1.0, 1.0), dtype=torch.float32, device=dev)
    model = copy.deepcopy(pol.net).train()
    ema_params = list(pol.net.parameters())
    model_params = list(model.parameters())
    # fused (CPU and CUDA): one kernel for the whole update instead of a dozen small ops per
    # parameter; elsewhere torch's default implementation
    opt = torch.optim.AdamW(model_params, lr=cfg.lr, betas=(0.95, 0.999),
                            weight_decay=cfg.weight_decay,
                            fused=True if dev.type in ("cpu", "cuda") else None)
    n = obs_seq.shape[0]
    total_steps = cfg.epochs * math.ceil(n / cfg.batch_size)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: _lr_factor(s, cfg.warmup_steps, total_steps))
    gen = torch.Generator().manual_seed(cfg.seed)
    step = 0
    losses = []
    for epoch in range(cfg.epochs):
        perm = torch.randperm(n, generator=gen)
        total, count = 0.0, 0
        for i in range(0, n, cfg.batch_size):
            idx = perm[i : i + cfg.batch_size].to(dev)
            loss = pol.loss(obs_seq[idx], act_seq[idx], gen, net=model)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            decay = min(1.0 - (1.0 + step) ** -cfg.ema_power, cfg.ema_max_decay)
            with torch.no_grad():  # one foreach call, not a Python loop over the parameters
                torch._foreach_lerp_(ema_params, model_params, 1.0 - decay)
            total += loss.item() * idx.numel()
            count += idx.numel()
        losses.append(total / count)
        if callback is not None:
            callback(epoch, losses[-1], pol)
    pol.reseed()
    return pol, losses
