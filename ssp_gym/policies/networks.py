"""Small torch building blocks shared by the policies: MLPs and fixed observation normalisation.

The SSP observations are in metres and radians (entries of ~1e-2), so every network sees them
rescaled with statistics of the demonstrations: standardised and clipped to ``+-CLIP`` as DEX's
normaliser does (:class:`Normalizer`), or min-max mapped to ``[-1, 1]`` as the diffusion policy
of Chi et al. does (:class:`RangeNormalizer`).
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from ssp_gym.policies.base import OBS_KEYS

__all__ = ["CLIP", "MIN_RANGE", "NormalizedGoalExtractor", "Normalizer", "RangeNormalizer", "mlp"]

#: Normalised inputs are clipped to this many standard deviations.
CLIP = 5.0
#: Entries whose range in the data is below this (1 mm / 1 mrad / 1e-3 of an action) are constant
#: for :class:`RangeNormalizer`: their numerical jitter must not be blown up to ``[-1, 1]``.
MIN_RANGE = 1e-3


def mlp(sizes: Sequence[int], activation: type[nn.Module] = nn.ReLU) -> nn.Sequential:
    """Linear layers of ``sizes`` with ``activation`` between them (none after the last)."""
    if len(sizes) < 2:
        raise ValueError(f"an MLP needs at least input and output sizes, got {list(sizes)}")
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(int(sizes[i]), int(sizes[i + 1])))
        if i < len(sizes) - 2:
            layers.append(activation())
    return nn.Sequential(*layers)


class Normalizer(nn.Module):
    """``clip((x - mean) / std, -CLIP, CLIP)`` with fixed statistics (buffers, saved)."""

    def __init__(self, mean: np.ndarray | Sequence[float], std: np.ndarray | Sequence[float]):
        super().__init__()
        mean_a = np.asarray(mean, dtype=np.float32)
        std_a = np.asarray(std, dtype=np.float32)
        # checked in numpy, so that the module can also be built on torch's "meta" device
        if mean_a.ndim != 1 or mean_a.shape != std_a.shape or not np.all(std_a > 0):
            raise ValueError("mean and std must be 1-D of one length, std > 0")
        self.register_buffer("mean", torch.as_tensor(mean_a))
        self.register_buffer("std", torch.as_tensor(std_a))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.clamp((x - self.mean) / self.std, -CLIP, CLIP)


class RangeNormalizer(nn.Module):
    """Min-max map of ``[low, high]`` onto ``[-1, 1]`` per entry, and back.

    An entry with ``high - low < min_range`` is constant in the data: it is only shifted so that
    its midpoint maps to 0, never scaled. Scaling it by ``2 / (high - low)`` would turn jitter of
    ~1e-5 (the yaw of a task that never turns the tool) into inputs of order one and make any
    small departure at test time look enormous (Chi et al.'s ``range_eps`` rule). Nothing is
    clipped: a state outside the demonstrated range maps outside ``[-1, 1]``.

    Args:
        low, high: per-entry data minimum and maximum (saved as buffers).
        min_range: the constant-entry threshold.
    """

    def __init__(
        self, low: np.ndarray | Sequence[float], high: np.ndarray | Sequence[float],
        min_range: float = MIN_RANGE,
    ) -> None:
        super().__init__()
        # checked in numpy, so the module can also be built on torch's meta device (the
        # architecture check of a checkpoint before anything is allocated)
        lo = np.asarray(low, dtype=np.float32)
        hi = np.asarray(high, dtype=np.float32)
        if lo.ndim != 1 or lo.shape != hi.shape:
            raise ValueError(f"low and high must be 1-D of one length, got shapes "
                             f"{lo.shape} and {hi.shape}")
        if not np.all(hi >= lo) or not np.all(np.isfinite(lo + hi)):
            raise ValueError("low and high must be finite with high >= low")
        if not min_range > 0:
            raise ValueError(f"min_range must be > 0, got {min_range}")
        self.min_range = float(min_range)
        low_t, high_t = torch.as_tensor(lo), torch.as_tensor(hi)
        self.register_buffer("low", low_t)
        self.register_buffer("high", high_t)
        constant = (high_t - low_t) < self.min_range
        scale = torch.where(constant, torch.ones_like(low_t), 2.0 / (high_t - low_t).clamp(
            min=self.min_range))
        self.register_buffer("constant", constant, persistent=False)
        self.register_buffer("scale", scale, persistent=False)
        self.register_buffer("centre", (low_t + high_t) / 2, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` (last axis the entries) mapped to ``[-1, 1]``."""
        return (x - self.centre) * self.scale

    def inverse(self, y: torch.Tensor) -> torch.Tensor:
        """The inverse map."""
        return y / self.scale + self.centre


class NormalizedGoalExtractor(BaseFeaturesExtractor):
    """SB3 features extractor for goal dicts: ``[observation, desired_goal]``, standardised.

    Args:
        observation_space: the env's Dict space.
        mean, std: statistics of the concatenated entries (e.g.
            :meth:`ssp_gym.policies.demos.Demonstrations.obs_stats`); plain lists so that SB3
            stores them as JSON.
    """

    def __init__(
        self, observation_space: gym.spaces.Dict, mean: Sequence[float], std: Sequence[float]
    ) -> None:
        dim = sum(int(np.prod(observation_space[k].shape)) for k in OBS_KEYS)
        if len(mean) != dim or len(std) != dim:
            raise ValueError(
                f"normalisation statistics have {len(mean)}/{len(std)} entries, the "
                f"observation and goal have {dim}"
            )
        super().__init__(observation_space, features_dim=dim)
        self.norm = Normalizer(mean, std)

    def forward(self, observations: dict[str, torch.Tensor]) -> torch.Tensor:
        x = torch.cat([observations[k].float().flatten(1) for k in OBS_KEYS], dim=1)
        return self.norm(x)
