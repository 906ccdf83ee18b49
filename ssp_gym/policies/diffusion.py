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
a millimetre from two inputs of ``[-1, 1]`` (docs/performance.md compares both).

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

**Acting** (:class:`~ssp_gym.policies.chunks.ChunkQueue`): a queued chunk is dropped, and a
new one sampled at the state reached, when the observed state departs from what the chunk's
last executed action should have reached (``departure_threshold``, default
:data:`~ssp_gym.policies.chunks.DEPARTURE_THRESHOLD`: a safety layer or a wall changed the
action) and before a planned change of the jaw action's sign (``gripper_entry``). So the same
policy works bare and under a safety layer, unchanged; see :mod:`ssp_gym.policies.chunks` for
both rules and why.

**Denoiser.** :class:`~ssp_gym.policies.unet1d.ConditionalUnet1D` (default) or
:class:`~ssp_gym.policies.unet1d.MLPDenoiser`, conditioned on the flattened normalised history.
Training defaults to a 256x256 MLP encoding that history before FiLM (``cond_hidden``; Chi et
al. feed the low-dimensional observation straight in): FiLM only scales and shifts channels, so
without the encoder every nonlinear reading of the state (which phase of the task, how far from
the goal) must happen in the small U-Net's convolutions; with it the same U-Net fits the
demonstrations markedly better at the 20k-step budget (docs/performance.md).

**Training**: :mod:`ssp_gym.policies.diffusion_training`
(:func:`~ssp_gym.policies.diffusion_training.train_diffusion`).

The schedule and the DDIM/DDPM steps are written here (a dozen lines) rather than taken from the
``diffusers`` library: that package would add a heavy dependency for two formulas, its
schedulers work on per-call step lists and tensors that add overhead to every CPU sample, and
this way the noise stays under the policy's own generator.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ssp_gym.checkpoint_shapes import check_shapes_first
from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.policies.base import Policy, flat_state, goal_relative_state, read_policy_file
from ssp_gym.policies.chunks import (
    DEPARTURE_HOLD,
    DEPARTURE_THRESHOLD,
    SHORT_ACTION_HORIZON,
    ChunkQueue,
    check_departure_threshold,
    check_gripper_entry,
    resolve_tracking,
)
from ssp_gym.policies.networks import MIN_RANGE, RangeNormalizer
from ssp_gym.policies.unet1d import ACTIVATIONS, ConditionalUnet1D, MLPDenoiser
from ssp_gym.validation import check_int

__all__ = ["DENOISERS", "DP_FORMAT", "FILTERED_ACTION_HORIZON", "JAW_ACTION_ENTRY",
           "DiffusionPolicy", "cosine_schedule"]

#: Actions a policy executes per sample with :func:`~ssp_gym.policies.for_safety_layer` (the
#: benchmark's SSP cells, ``ssp-gym evaluate --safety``): fixed short chunks, an explicit
#: option next to the departure rule every policy applies anyway
#: (:mod:`ssp_gym.policies.chunks`), which re-plans only where the layer changed an action.
FILTERED_ACTION_HORIZON = SHORT_ACTION_HORIZON

#: The SSP envs' jaw action entry (``> 0`` opens, ``< 0`` closes the jaws): the default
#: ``gripper_entry`` of a trained policy (see "Gripper events" in :mod:`ssp_gym.policies.chunks`).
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
            gripper, or a sequence of such entries (one per gripper: the two-arm tasks' jaws
            4 and 9); a change of its sign is executed only as the first action of a chunk
            sampled at the current state (:mod:`ssp_gym.policies.chunks`, "Gripper events").
            ``None`` (and files written before the option): no such confirmation.
        departure_threshold: drop the queued chunk and sample at the state reached when the
            observation departs from what the last action should have reached by more than
            this fraction of a full action step (:mod:`ssp_gym.policies.chunks`,
            "Departures"); ``None``: never. Files written before the option get the default.
        departure_hold: for this many steps after a departure, execute at most
            :data:`~ssp_gym.policies.chunks.SHORT_ACTION_HORIZON` actions per chunk (0:
            never); files written before the option get the default.
        tracking: the observation entries the departure is measured on: ``"ssp"`` (the SSP
            tool position and yaw, :data:`~ssp_gym.policies.chunks.SSP_TRACKING`, where the
            policy's sizes fit them), ``None``, or a sequence of
            :class:`~ssp_gym.policies.chunks.TrackedEntry`.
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
        gripper_entry: int | Sequence[int] | None = None,
        departure_threshold: float | None = DEPARTURE_THRESHOLD,
        departure_hold: int = DEPARTURE_HOLD,
        tracking: str | Sequence[Any] | None = "ssp",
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
        self.departure_threshold = check_departure_threshold(departure_threshold)
        self.departure_hold = check_int("departure_hold", departure_hold, low=0)
        self.tracking = resolve_tracking(tracking, self.obs_dim, self.action_dim)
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

    def _check_gripper_entry(self, entry: int | Sequence[int] | None
                             ) -> int | tuple[int, ...] | None:
        return check_gripper_entry(entry, self.action_dim)[0]

    def set_gripper_entry(self, entry: int | Sequence[int] | None) -> None:
        """Confirm the sign changes of action entry ``entry`` (or of each of several) by a
        fresh sample (``None``: never; :mod:`ssp_gym.policies.chunks`, "Gripper events").
        Every queue is emptied."""
        self.gripper_entry = self._check_gripper_entry(entry)
        self.reset()

    def set_departure_threshold(self, threshold: float | None, hold: int | None = None) -> None:
        """Drop a queued chunk when the state departs from the plan by more than
        ``threshold`` of a full action step (``None``: never; :mod:`ssp_gym.policies.chunks`,
        "Departures"), and keep chunks short for ``hold`` steps after (``None``: unchanged).
        Every queue is emptied."""
        self.departure_threshold = check_departure_threshold(threshold)
        if hold is not None:
            self.departure_hold = check_int("departure_hold", hold, low=0)
        self.reset()

    @property
    def sampling_counts(self) -> dict[str, int]:
        """Since the policy was built or loaded: ``actions`` executed, ``chunks`` sampled (one
        per sub-env), and how many of those samples a departure (``departures``) and a
        planned jaw change (``gripper_events``) caused."""
        return dict(self._counts)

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
            self._fresh = np.zeros(0, dtype=bool)  # the history must be refilled
            self._pending_starts: np.ndarray | None = None
            counts = getattr(self, "_chunks", None)
            self._chunks = ChunkQueue(self.n_action, self.action_dim,
                                      gripper_entry=self.gripper_entry, tracking=self.tracking,
                                      departure_threshold=self.departure_threshold,
                                      departure_hold=self.departure_hold)
            if counts is not None:  # the counts run on over resets
                self._chunks.counts = counts.counts
            return
        idx = np.asarray(indices, dtype=int)
        if self._history is not None:
            self._chunks.reset(idx)
            self._fresh[idx] = True

    @property
    def _counts(self) -> dict[str, int]:
        return self._chunks.counts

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
            self._fresh = np.zeros(n, dtype=bool)
            restart = np.ones(n, dtype=bool)
        else:
            self._history = np.roll(self._history, -1, axis=1)
            self._history[:, -1] = x
            restart = self._fresh if starts is None else (self._fresh | starts)
            if restart.any():
                self._history[restart] = x[restart, None]
            self._fresh = np.zeros(n, dtype=bool)
        return self._chunks.act(obs["observation"], restart, self._sample_chunks)

    def _sample_chunks(self, which: np.ndarray) -> np.ndarray:
        """The executed part ``(k, n_action, m)`` of new chunks for the sub-envs ``which``,
        sampled from their current histories."""
        assert self._history is not None
        hist = torch.as_tensor(self._history[which], dtype=torch.float32)
        chunk = self.sample(hist).cpu().numpy()
        return chunk[:, self.n_obs - 1 : self.n_obs - 1 + self.n_action]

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
            "gripper_entry": (list(self.gripper_entry) if isinstance(self.gripper_entry, tuple)
                              else self.gripper_entry),
            "departure_threshold": self.departure_threshold,
            "departure_hold": self.departure_hold,
            "tracking": [list(e) for e in self.tracking],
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
            departure_threshold=meta.get("departure_threshold", DEPARTURE_THRESHOLD),
            departure_hold=meta.get("departure_hold", DEPARTURE_HOLD),
            tracking=meta.get("tracking", "ssp"),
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
