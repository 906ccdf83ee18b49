"""Diffusion policy (Chi et al., RSS 2023, the low-dimensional variant; the paper's
"Diffusion-based Imitation Learning"): a DDPM over action sequences conditioned on the recent
observations, executed with a receding horizon.

**Horizons.** From the last ``n_obs`` states ``s_{t-n_obs+1..t}`` (flat
``[observation, desired_goal]``) the policy samples ``horizon`` actions
``a_{t-n_obs+1..t-n_obs+horizon}``, executes the ``n_action`` of them that start at ``t`` and
then samples again (Chi et al.: 2, 16, 8). Each sub-env of a batched call has its own state
history and action queue; ``predict(..., episode_start=flags)`` (SB3's argument) empties the
queue of every sub-env whose flag is set and fills its history with its first observation, as
the training windows are padded (:meth:`~ssp_gym.policies.demos.Demonstrations.sequences`). A
call with another batch size than the last one starts every sub-env afresh.

**State.** With ``goal_relative`` (the training default) the policy's state is
``[observation, desired_goal, desired_goal - achieved_goal]``
(:func:`~ssp_gym.policies.base.goal_relative_state`), not Chi et al.'s plain observation: their
tasks have fixed goals, here every episode samples one, and the last millimetres of a placement
depend on the difference of two absolute positions that each span the workspace. Given that
difference the small denoiser reads the remaining error directly instead of having to form it to
a millimetre from two inputs of ``[-1, 1]`` (README "Measured" compares both).

**Normalisation.** States and actions are min-max mapped to ``[-1, 1]`` with the
demonstrations' ranges; entries that are constant in the data (below
:data:`~ssp_gym.policies.networks.MIN_RANGE`) are only centred, never scaled
(:class:`~ssp_gym.policies.networks.RangeNormalizer`). A constant action entry (the yaw of a
task whose expert never turns the tool) is emitted at its demonstrated value: the only variation
the sampler could add there is its own error, which would accumulate into a turned tool.

**Diffusion.** The squared-cosine schedule of Nichol & Dhariwal (2021) over ``K`` training
steps, ``alpha_bar(k) = cos^2(((k / K) + s) / (1 + s) * pi / 2) / cos^2(s / (1 + s) * pi / 2)``
with ``s = 0.008`` and ``beta_k = 1 - alpha_bar(k) / alpha_bar(k - 1)`` clipped to ``0.999``. The
denoiser ``eps(a^k, k, s)`` predicts the added noise; training minimises
``||eps - eps(sqrt(ab_k) a + sqrt(1 - ab_k) eps, k, s)||^2`` over the whole sequence. Sampling
with ``inference_steps`` steps walks an evenly spaced subsequence of the ``K`` steps with the
DDIM update (Song et al. 2021): from ``a^k`` to the next step ``j < k`` (``ab = alpha_bar``)

    a0 = clip((a^k - sqrt(1 - ab_k) eps) / sqrt(ab_k), -1, 1)
    sigma = eta * sqrt((1 - ab_j) / (1 - ab_k)) * sqrt(1 - ab_k / ab_j)
    a^j = sqrt(ab_j) a0 + sqrt(1 - ab_j - sigma^2) eps + sigma z.

``eta = 0`` is DDIM; ``inference_steps == K`` with ``eta = 1`` is exactly DDPM's ancestral
sampler (Chi et al.'s low-dimensional setting, 100 network calls per sample).

**Noise.** Every draw (the initial ``a^K`` and the ``z``) comes from one ``torch.Generator``
owned by the policy and seeded with ``seed`` when the policy is built or loaded (and by
:meth:`DiffusionPolicy.reseed`): consecutive calls get fresh noise, and the same sequence of
calls on a freshly loaded policy gives the same actions. The generator stays on the CPU
whatever device the denoiser is on (:meth:`DiffusionPolicy.to`; the draws are moved there), so
a seed draws the same noise on every device, in training too (:mod:`ssp_gym.devices`).
``deterministic`` does not freeze the noise: a sampler fed the same noise at every call can
lock onto one mode of a multimodal action and repeat it while the state does not change (a
grasp that never lifts).

**Gripper events.** With ``gripper_entry`` set (the training default,
:data:`JAW_ACTION_ENTRY`, the SSP envs' jaw action: ``> 0`` opens, ``< 0`` closes), a change of
that entry's sign is executed only as the first action of a chunk sampled at the current state.
When the next queued action would open or close the jaws and it was planned steps ago, the
policy samples afresh first and executes the fresh chunk instead. Within an 8-action chunk the
moment of a grasp is planned up to 7 steps ahead, for a descent that may not go as planned; in
the failures of a NeedlePick DP executing whole chunks the jaws closed about 6 mm beside the
needle (outside the 4 mm grasp radius) and the rest of the chunk carried on as if holding it.
Re-sampling at the gripper events keeps the grasp closed-loop at the cost of one extra sample
per jaw change (a few per episode), where executing every chunk for 2 steps instead would cost
4 samples per 8 steps throughout (README, "Grasps decided at the state reached", has the
numbers).

**Denoiser.** :class:`~ssp_gym.policies.unet1d.ConditionalUnet1D` (default) or
:class:`~ssp_gym.policies.unet1d.MLPDenoiser`, conditioned on the flattened normalised history.
Training defaults to a 256x256 MLP encoding that history before FiLM (``cond_hidden``; Chi et
al. feed the low-dimensional observation straight in): FiLM only scales and shifts channels, so
without the encoder every nonlinear reading of the state (which phase of the task, how far from
the goal) must happen in the small U-Net's convolutions; with it the same U-Net fits the
demonstrations markedly better at the 20k-step budget (README "Measured").

**Training** (:func:`train_diffusion`): one sample per demonstrated step up to ``idle_tail``
steps after the expert's last move (the scripted experts reach the goal in about a third of an
episode and then hold still; left in, those identical "stay" windows dominate the data and the
rare last millimetres of the approach are underfitted), AdamW (betas 0.95/0.999, weight decay
1e-6, Chi et al.'s), a linear warm-up then cosine decay of the learning rate, and an
exponential moving average of the weights with Chi et al.'s warm-up
``decay = min(1 - (1 + step) ** -0.75, 0.9999)``. The EMA weights are the policy's: they are
evaluated, checkpointed and saved. The
peak learning rate defaults to 1e-3, not Chi et al.'s 1e-4: their 1e-4 is set for networks
~700 times larger trained for thousands of epochs, while this policy gets the paper's 20k
gradient steps; with 1e-4 the small U-Net is still far from converged at that budget (README
"Measured" has the comparison).

The schedule and the DDIM/DDPM steps are written here (a dozen lines) rather than taken from the
``diffusers`` library: that package would add a heavy dependency for two formulas, its
schedulers work on per-call step lists and tensors that add overhead to every CPU sample, and
this way the noise stays under the policy's own generator.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp_gym.checkpoint_shapes import check_shapes_first
from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import Policy, flat_state, goal_relative_state, read_policy_file
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import MIN_RANGE, RangeNormalizer
from ssp_gym.policies.unet1d import ACTIVATIONS, ConditionalUnet1D, MLPDenoiser
from ssp_gym.validation import check_annotated

__all__ = ["DENOISERS", "DP_FORMAT", "FILTERED_ACTION_HORIZON", "JAW_ACTION_ENTRY",
           "DiffusionConfig",
           "DiffusionPolicy", "cosine_schedule", "train_diffusion", "training_windows"]

#: Actions a policy executes per sample when it runs under a safety layer (the benchmark's
#: SSP cells, the shipped policies' filtered evaluations, ``ssp-gym evaluate --safety``). A
#: chunk is planned for the trajectory the policy expects; once the layer changes an action,
#: the rest of the chunk continues a plan from a state the tool never reached (a policy that
#: executes 8 open-loop actions keeps steering into the zone the layer is holding it off, and
#: stalls there). Re-planning every 2 steps keeps the receding horizon reactive to the layer.
FILTERED_ACTION_HORIZON = 2

#: The SSP envs' jaw action entry (``> 0`` opens, ``< 0`` closes the jaws): the default
#: ``gripper_entry`` of a trained policy (see "Gripper events" in the module docstring).
JAW_ACTION_ENTRY = 4

#: Denoiser networks :class:`DiffusionPolicy` can use.
DENOISERS = ("unet", "mlp")
#: Version of the DP's own file content (action chunks, min-max statistics, U-Net or MLP).
#: Files without it hold the earlier single-step design and cannot be loaded.
DP_FORMAT = 2


def cosine_schedule(num_steps: int, s: float = 0.008, max_beta: float = 0.999) -> torch.Tensor:
    """The squared-cosine ``beta_k``, ``k = 1..K`` as a ``(K,)`` tensor."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")

    def alpha_bar(t: float) -> float:
        return math.cos((t + s) / (1 + s) * math.pi / 2) ** 2

    betas = [min(1 - alpha_bar((k + 1) / num_steps) / alpha_bar(k / num_steps), max_beta)
             for k in range(num_steps)]
    return torch.tensor(betas, dtype=torch.float32)


class DiffusionPolicy(Policy):
    """Receding-horizon DDPM/DDIM action-sequence sampler (see the module docstring).

    ``predict(obs, episode_start=flags)`` pops the next action of each sub-env's queue and
    samples a new sequence for the sub-envs whose queue is empty; ``deterministic`` is accepted
    for SB3's signature and changes nothing (the noise is fresh either way, see "Noise").
    :meth:`reset` empties queues by hand, :meth:`reseed` restarts the noise.

    Args:
        obs_dim, goal_dim: sizes of ``observation`` and ``desired_goal``.
        obs_low, obs_high: range of the policy's state in the data (:meth:`state`).
        action_low, action_high: range of the actions in the data.
        n_obs: observation horizon (states the policy is conditioned on).
        horizon: prediction horizon (actions sampled at once).
        n_action: action horizon (actions executed before sampling again);
            ``n_obs - 1 + n_action <= horizon``.
        denoiser: ``"unet"`` (:class:`~ssp_gym.policies.unet1d.ConditionalUnet1D`) or ``"mlp"``.
        down_dims, kernel_size, n_groups: U-Net channels per level, temporal kernel, GroupNorm
            groups.
        cond_hidden: U-Net only: widths of an MLP encoding the observation history before FiLM
            (empty: the normalised history itself, as Chi et al.).
        hidden: MLP-denoiser hidden widths.
        step_embed_dim: size of the diffusion-step embedding.
        num_train_steps: ``K``, steps of the noise schedule.
        inference_steps: denoising steps per sample (``1..K``).
        eta: DDIM stochasticity (0: DDIM; 1 with ``inference_steps == K``: DDPM).
        seed: seed of the initialisation and of the sampling generator.
        goal_relative: condition on ``[observation, desired_goal, desired_goal -
            achieved_goal]`` (:func:`~ssp_gym.policies.base.goal_relative_state`) instead of
            ``[observation, desired_goal]``.
        activation: U-Net activation, ``"mish"`` or ``"silu"``
            (:data:`~ssp_gym.policies.unet1d.ACTIVATIONS`).
        gripper_entry: the action entry whose sign opens (``> 0``) or closes (``< 0``) a
            gripper; a change of its sign is executed only as the first action of a chunk
            sampled at the current state (module docstring, "Gripper events"). ``None`` (and
            files written before the option): every chunk runs its ``n_action`` steps
            unchanged.
    """

    algo = "dp"

    def __init__(
        self,
        obs_dim: int,
        goal_dim: int,
        obs_low: np.ndarray | Sequence[float],
        obs_high: np.ndarray | Sequence[float],
        action_low: np.ndarray | Sequence[float],
        action_high: np.ndarray | Sequence[float],
        *,
        n_obs: int = 2,
        horizon: int = 16,
        n_action: int = 8,
        denoiser: str = "unet",
        down_dims: Sequence[int] = (16, 32),
        kernel_size: int = 5,
        n_groups: int = 8,
        cond_hidden: Sequence[int] = (),
        hidden: Sequence[int] = (256, 256),
        step_embed_dim: int = 32,
        num_train_steps: int = 100,
        inference_steps: int = 10,
        eta: float = 0.0,
        seed: int = 0,
        goal_relative: bool = False,
        activation: str = "mish",
        gripper_entry: int | None = None,
    ) -> None:
        if obs_dim < 1 or goal_dim < 0:
            raise ValueError(f"obs_dim must be >= 1 and goal_dim >= 0, got {obs_dim}, {goal_dim}")
        if n_obs < 1 or n_action < 1 or horizon < n_obs - 1 + n_action:
            raise ValueError(
                f"need n_obs >= 1, n_action >= 1 and horizon >= n_obs - 1 + n_action, got "
                f"n_obs={n_obs}, horizon={horizon}, n_action={n_action}"
            )
        if denoiser not in DENOISERS:
            raise ValueError(f"denoiser must be one of {DENOISERS}, got {denoiser!r}")
        if num_train_steps < 1:
            raise ValueError(f"num_train_steps must be >= 1, got {num_train_steps}")
        if not 0.0 <= eta <= 1.0:
            raise ValueError(f"eta must be in [0, 1], got {eta}")
        if denoiser == "unet" and horizon % (2 ** (len(down_dims) - 1)):
            raise ValueError(
                f"the U-Net halves the horizon {len(down_dims) - 1} times: horizon {horizon} "
                f"must be divisible by {2 ** (len(down_dims) - 1)} (or use fewer down_dims)"
            )
        self.obs_dim, self.goal_dim = int(obs_dim), int(goal_dim)
        self.goal_relative = bool(goal_relative)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got "
                             f"{activation!r}")
        self.activation = activation
        self.state_dim = self.obs_dim + self.goal_dim * (2 if self.goal_relative else 1)
        self.obs_norm = RangeNormalizer(obs_low, obs_high, MIN_RANGE)
        self.act_norm = RangeNormalizer(action_low, action_high, MIN_RANGE)
        if self.obs_norm.low.shape[0] != self.state_dim:
            raise ValueError(f"obs_low/obs_high must have {self.state_dim} entries (the "
                             f"policy's state), got {self.obs_norm.low.shape[0]}")
        self.action_dim = int(self.act_norm.low.shape[0])
        self.gripper_entry = self._check_gripper_entry(gripper_entry)
        self.n_obs, self.horizon, self.n_action = int(n_obs), int(horizon), int(n_action)
        self.denoiser = denoiser
        self.down_dims = tuple(int(d) for d in down_dims)
        self.kernel_size, self.n_groups = int(kernel_size), int(n_groups)
        self.cond_hidden = tuple(int(h) for h in cond_hidden)
        self.hidden = tuple(int(h) for h in hidden)
        self.step_embed_dim = int(step_embed_dim)
        self.num_train_steps = int(num_train_steps)
        self.eta = float(eta)
        self.seed = int(seed)
        self.betas = cosine_schedule(self.num_train_steps)
        self.alpha_bar = torch.cumprod(1.0 - self.betas, dim=0)
        self.inference_steps = self._check_inference_steps(inference_steps)
        torch.manual_seed(self.seed)
        self.net = self.make_denoiser()
        self.net.eval()
        self.generator = torch.Generator()
        self.reseed()

    # ------------------------------------------------------------------ construction helpers
    def make_denoiser(self) -> nn.Module:
        """A new, randomly initialised denoiser of this policy's architecture."""
        cond_dim = self.n_obs * self.state_dim
        if self.denoiser == "mlp":
            return MLPDenoiser(self.action_dim, self.horizon, cond_dim, self.hidden,
                               self.step_embed_dim)
        return ConditionalUnet1D(self.action_dim, cond_dim, self.down_dims, self.kernel_size,
                                 self.n_groups, self.step_embed_dim, self.cond_hidden,
                                 self.activation)

    def state(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The flat states ``(N, state_dim)`` this policy conditions on, of a batched goal dict."""
        return goal_relative_state(obs) if self.goal_relative else flat_state(obs)

    def _check_inference_steps(self, n: int) -> int:
        if not 1 <= int(n) <= self.num_train_steps:
            raise ValueError(
                f"inference_steps must be in 1..{self.num_train_steps} (the schedule's steps), "
                f"got {n}"
            )
        return int(n)

    def set_action_horizon(self, n: int) -> None:
        """Execute ``n`` actions per sample from now on (``1 <= n <= horizon - n_obs + 1``);
        every queue is emptied, so the next call samples afresh. Under a safety layer use
        :data:`FILTERED_ACTION_HORIZON`."""
        if not 1 <= int(n) <= self.horizon - self.n_obs + 1:
            raise ValueError(f"the action horizon must be in 1..{self.horizon - self.n_obs + 1} "
                             f"(horizon {self.horizon}, n_obs {self.n_obs}), got {n}")
        self.n_action = int(n)
        self.reset()

    def _check_gripper_entry(self, entry: int | None) -> int | None:
        if entry is None:
            return None
        if isinstance(entry, bool) or not isinstance(entry, (int, np.integer)) \
                or not 0 <= int(entry) < self.action_dim:
            raise ValueError(f"gripper_entry must be None or an action index in "
                             f"0..{self.action_dim - 1}, got {entry!r}")
        return int(entry)

    def set_gripper_entry(self, entry: int | None) -> None:
        """Confirm the sign changes of action entry ``entry`` by a fresh sample (``None``:
        never; module docstring, "Gripper events"). Every queue is emptied."""
        self.gripper_entry = self._check_gripper_entry(entry)
        self.reset()

    def set_inference_steps(self, n: int) -> None:
        """Change the number of denoising steps per sample."""
        self.inference_steps = self._check_inference_steps(n)

    def parameters(self) -> Any:
        """Parameters of the (EMA) denoiser the policy samples with."""
        return self.net.parameters()

    @property
    def device(self) -> torch.device:
        """The device the denoiser is on (the CPU after :meth:`load`)."""
        return self.alpha_bar.device

    def to(self, device: DeviceSpec) -> DiffusionPolicy:
        """Move the denoiser, the normalisers and the schedule to ``device`` (any
        :func:`~ssp_gym.devices.resolve_device` spec) and return the policy. The sampling
        generator stays on the CPU (module docstring, "Noise"); actions come back as numpy
        arrays from any device."""
        dev = resolve_device(device)
        self.net.to(dev)
        self.obs_norm.to(dev)
        self.act_norm.to(dev)
        self.betas = self.betas.to(dev)
        self.alpha_bar = self.alpha_bar.to(dev)
        return self

    def reseed(self, seed: int | None = None) -> None:
        """Restart the sampling generator from ``seed`` (default: the policy's) and every queue."""
        self.generator.manual_seed(self.seed if seed is None else int(seed))
        self.reset()

    def reset(self, indices: Sequence[int] | np.ndarray | None = None) -> None:
        """Empty the action queue and history of the sub-envs ``indices`` (all when ``None``)."""
        if indices is None:
            self._history: np.ndarray | None = None  # (N, n_obs, d) flat states
            self._queue: np.ndarray | None = None  # (N, n_action, m) actions to execute
            self._left = np.zeros(0, dtype=int)  # actions left in each queue
            self._fresh = np.zeros(0, dtype=bool)  # the history must be refilled
            self._closing = np.zeros(0, dtype=bool)  # the last executed action closed the jaws
            self._pending_starts: np.ndarray | None = None
            return
        idx = np.asarray(indices, dtype=int)
        if self._history is not None:
            self._left[idx] = 0
            self._fresh[idx] = True

    # ------------------------------------------------------------------------- the diffusion
    def loss(
        self, obs_seq: torch.Tensor, act_seq: torch.Tensor, generator: torch.Generator,
        net: nn.Module | None = None,
    ) -> torch.Tensor:
        """Denoising loss on raw state histories ``(B, n_obs, d)`` and action sequences
        ``(B, horizon, m)`` on the policy's device; ``net`` (default the policy's) is the
        denoiser being trained. ``generator`` is a CPU generator (its draws are moved to the
        device)."""
        net = self.net if net is None else net
        cond = self.obs_norm(obs_seq).flatten(1)
        a0 = self.act_norm(act_seq)
        n = a0.shape[0]
        dev = a0.device
        k = torch.randint(0, self.num_train_steps, (n,), generator=generator).to(dev)
        eps = torch.randn(a0.shape, generator=generator).to(dev)
        ab = self.alpha_bar[k][:, None, None]
        a_k = ab.sqrt() * a0 + (1 - ab).sqrt() * eps
        return nn.functional.mse_loss(net(a_k, k, cond), eps)

    def _step_list(self) -> list[int]:
        steps = np.linspace(self.num_train_steps - 1, 0, self.inference_steps).round()
        return list(dict.fromkeys(int(s) for s in steps))  # strictly decreasing, unique

    @torch.no_grad()
    def sample(self, obs_seq: torch.Tensor, generator: torch.Generator | None = None
               ) -> torch.Tensor:
        """Action sequences ``(B, horizon, m)`` (raw units, on the policy's device) for state
        histories ``(B, n_obs, d)``, drawing noise from ``generator`` (a CPU generator,
        default the policy's)."""
        gen = self.generator if generator is None else generator
        n = obs_seq.shape[0]
        dev = self.device
        cond = self.obs_norm(obs_seq.to(dev)).flatten(1)
        steps = self._step_list()
        ab_all = self.alpha_bar.tolist()
        a = torch.randn((n, self.horizon, self.action_dim), generator=gen).to(dev)
        for i, k in enumerate(steps):
            ab = ab_all[k]
            ab_prev = ab_all[steps[i + 1]] if i + 1 < len(steps) else 1.0
            eps = self.net(a, torch.full((n,), k, dtype=torch.long, device=dev), cond)
            a0 = ((a - math.sqrt(1 - ab) * eps) / math.sqrt(ab)).clamp(-1.0, 1.0)
            sigma = self.eta * math.sqrt(max((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev), 0.0))
            a = math.sqrt(ab_prev) * a0 + math.sqrt(max(1 - ab_prev - sigma**2, 0.0)) * eps
            if sigma > 0 and i + 1 < len(steps):
                a = a + sigma * torch.randn(a.shape, generator=gen).to(dev)
        actions = self.act_norm.inverse(a.clamp(-1.0, 1.0))
        held = self.act_norm.constant
        actions[..., held] = self.act_norm.centre[held]
        return actions

    # ----------------------------------------------------------------- receding-horizon acting
    def _episode_start(self, starts: np.ndarray) -> None:
        self._pending_starts = starts

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        x = self.state(obs)
        if x.shape[1] != self.state_dim:
            raise ValueError(
                f"this policy takes observation+goal of {self.obs_dim}+{self.goal_dim} entries, "
                f"got {x.shape[1]}: was it trained on another task?"
            )
        n = x.shape[0]
        starts, self._pending_starts = self._pending_starts, None
        if starts is not None and starts.shape != (n,):
            raise ValueError(f"episode_start must have one flag per observation ({n}), got "
                             f"shape {starts.shape}")
        if self._history is None or self._history.shape[0] != n:
            self._history = np.repeat(x[:, None], self.n_obs, axis=1)
            self._queue = np.zeros((n, self.n_action, self.action_dim))
            self._left = np.zeros(n, dtype=int)
            self._fresh = np.zeros(n, dtype=bool)
            self._closing = np.zeros(n, dtype=bool)
        else:
            self._history = np.roll(self._history, -1, axis=1)
            self._history[:, -1] = x
        assert self._queue is not None
        restart = self._fresh if starts is None else (self._fresh | starts)
        if restart.any():
            self._history[restart] = x[restart, None]
            self._left[restart] = 0
            self._fresh[:] = False
        need = self._left == 0
        if need.any():
            self._refill(need)
        out = self._queue[np.arange(n), self.n_action - self._left]
        if self.gripper_entry is not None:
            closing = out[:, self.gripper_entry] < 0
            # a jaw change planned by an older chunk: confirm it at the state reached
            stale = ~need & (closing != self._closing)
            if stale.any():
                self._refill(stale)
                out = self._queue[np.arange(n), self.n_action - self._left]
                closing = out[:, self.gripper_entry] < 0
            self._closing = closing
        self._left -= 1
        return out

    def _refill(self, which: np.ndarray) -> None:
        """Sample new chunks for the sub-envs ``which`` from their current histories."""
        assert self._history is not None and self._queue is not None
        hist = torch.as_tensor(self._history[which], dtype=torch.float32)
        chunk = self.sample(hist).cpu().numpy()
        self._queue[which] = chunk[:, self.n_obs - 1 : self.n_obs - 1 + self.n_action]
        self._left[which] = self.n_action

    # ------------------------------------------------------------------------------ the file
    def _metadata(self) -> dict[str, Any]:
        return {
            "dp_format": DP_FORMAT, "obs_dim": self.obs_dim, "goal_dim": self.goal_dim,
            "n_obs": self.n_obs, "horizon": self.horizon, "n_action": self.n_action,
            "denoiser": self.denoiser, "down_dims": list(self.down_dims),
            "kernel_size": self.kernel_size, "n_groups": self.n_groups,
            "cond_hidden": list(self.cond_hidden), "hidden": list(self.hidden),
            "step_embed_dim": self.step_embed_dim,
            "num_train_steps": self.num_train_steps, "inference_steps": self.inference_steps,
            "eta": self.eta, "seed": self.seed, "min_range": self.obs_norm.min_range,
            "goal_relative": self.goal_relative, "activation": self.activation,
            "gripper_entry": self.gripper_entry,
        }

    def _tensors(self) -> dict[str, Any]:
        out = {f"net.{k}": v for k, v in self.net.state_dict().items()}
        out.update({f"obs_norm.{k}": v for k, v in self.obs_norm.state_dict().items()})
        out.update({f"act_norm.{k}": v for k, v in self.act_norm.state_dict().items()})
        return out

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> DiffusionPolicy:
        pol = cls(
            meta["obs_dim"], meta["goal_dim"], tensors["obs_norm.low"].numpy(),
            tensors["obs_norm.high"].numpy(), tensors["act_norm.low"].numpy(),
            tensors["act_norm.high"].numpy(), n_obs=meta["n_obs"], horizon=meta["horizon"],
            n_action=meta["n_action"], denoiser=meta["denoiser"], down_dims=meta["down_dims"],
            kernel_size=meta["kernel_size"], n_groups=meta["n_groups"],
            cond_hidden=meta.get("cond_hidden", ()), hidden=meta["hidden"],
            step_embed_dim=meta["step_embed_dim"], num_train_steps=meta["num_train_steps"],
            inference_steps=meta["inference_steps"], eta=meta["eta"], seed=meta["seed"],
            goal_relative=bool(meta.get("goal_relative", False)),
            activation=str(meta.get("activation", "mish")),
            gripper_entry=meta.get("gripper_entry"),
        )
        pol.net.load_state_dict({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
        return pol

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> DiffusionPolicy:
        """Read a policy written by :meth:`save`; ``ValueError`` on a wrong or broken file, and
        on a file of the earlier single-step design (it must be retrained)."""
        meta, tensors = read_policy_file(path, expected_algo=cls.algo)
        if meta.get("dp_format") != DP_FORMAT:
            raise ValueError(
                f"{Path(path)} holds a diffusion policy of an earlier ssp-gym design (one action "
                f"per call, an MLP on mean/std-normalised states; dp_format "
                f"{meta.get('dp_format')}, this ssp-gym reads {DP_FORMAT}): its weights do not "
                "fit the current policy, retrain it (`ssp-gym train --algo dp ...`)"
            )
        try:
            # declared layer sizes are checked against the tensors before they are allocated
            policy = check_shapes_first(lambda: cls._from_file(meta, tensors), path)
        except (KeyError, TypeError, RuntimeError) as exc:
            raise ValueError(f"{path}: the dp policy file is inconsistent: {exc}") from exc
        policy.identity = meta.get("identity")
        return policy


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
            (:class:`DiffusionPolicy`; default the SSP jaw, :data:`JAW_ACTION_ENTRY`); it
            changes acting only, not training.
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
    gripper_entry: int | None = JAW_ACTION_ENTRY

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
        gripper_entry=cfg.gripper_entry,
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
