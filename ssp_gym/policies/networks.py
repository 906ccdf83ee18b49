"""Small torch building blocks shared by the policies: MLPs and fixed observation normalisation.

The SSP observations are in metres and radians (entries of ~1e-2), so every network sees them
standardised with statistics of the demonstrations, clipped to ``+-CLIP`` as DEX's normaliser does.
"""

from __future__ import annotations

from collections.abc import Sequence

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

from ssp_gym.policies.base import OBS_KEYS

__all__ = ["CLIP", "NormalizedGoalExtractor", "Normalizer", "mlp"]

#: Normalised inputs are clipped to this many standard deviations.
CLIP = 5.0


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
