"""Denoisers of the diffusion policy: a conditional 1-D temporal U-Net and an MLP.

Both map a noisy action sequence ``(B, H, m)``, the diffusion step ``(B,)`` and a conditioning
vector ``(B, c)`` (the flattened, normalised observation history) to the predicted noise
``(B, H, m)``.

:class:`ConditionalUnet1D` follows the denoiser of Chi et al. (RSS 2023, "Diffusion Policy", the
CNN variant): the action sequence is a 1-D signal over time with ``m`` channels; a U-Net of
residual blocks (two ``Conv1d -> GroupNorm -> Mish`` layers each; SiLU as an option) halves the
time axis at every level but the last and doubles it back on the way up, with skip connections. The
diffusion step goes through a sinusoidal embedding and a small MLP, is concatenated with the
observation features, and this global condition modulates the first layer of every residual block
by FiLM (a per-channel scale and bias, Perez et al. 2018). The reference network is sized for a GPU
(channels 256/512/1024, ~65M parameters); the default widths here are much smaller, so that
training and sampling stay within a CPU budget on the low-dimensional SSP tasks, and all the sizes
are arguments.

:class:`MLPDenoiser` flattens the sequence and concatenates step embedding and condition: the
simpler baseline, kept for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["ACTIVATIONS", "ConditionalUnet1D", "MLPDenoiser", "SinusoidalPosEmb"]

#: Activations the U-Net can use. Mish is Chi et al.'s; SiLU (``x * sigmoid(x)``) has the same
#: smooth, non-monotone shape and costs about a fifth of Mish on small CPU tensors (PyTorch's
#: CPU Mish is not vectorised), which is a sizeable share of a training step here.
ACTIVATIONS: dict[str, type[nn.Module]] = {"mish": nn.Mish, "silu": nn.SiLU}


def _activation(name: str) -> nn.Module:
    if name not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {name!r}")
    return ACTIVATIONS[name]()


class SinusoidalPosEmb(nn.Module):
    """Transformer-style sinusoidal embedding ``(B, dim)`` of integer steps ``(B,)``."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        if dim < 2 or dim % 2:
            raise ValueError(f"the step embedding size must be even and >= 2, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)

    def forward(self, k: torch.Tensor) -> torch.Tensor:
        args = k.float()[:, None] * self.freqs[None]
        return torch.cat([torch.sin(args), torch.cos(args)], dim=1)


def _step_encoder(dim: int, act: str = "mish") -> nn.Sequential:
    return nn.Sequential(SinusoidalPosEmb(dim), nn.Linear(dim, 4 * dim), _activation(act),
                         nn.Linear(4 * dim, dim))


class _Conv1dBlock(nn.Sequential):
    """``Conv1d -> GroupNorm -> activation`` keeping the length (odd kernel, same padding)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, groups: int, act: str = "mish"
                 ) -> None:
        super().__init__(nn.Conv1d(c_in, c_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(groups, c_out), _activation(act))


class _ResidualBlock(nn.Module):
    """Two conv blocks with FiLM on the first one's output, plus a (1x1 conv) residual."""

    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel: int, groups: int,
                 act: str = "mish") -> None:
        super().__init__()
        self.block1 = _Conv1dBlock(c_in, c_out, kernel, groups, act)
        self.block2 = _Conv1dBlock(c_out, c_out, kernel, groups, act)
        self.film = nn.Sequential(_activation(act), nn.Linear(cond_dim, 2 * c_out))
        self.residual = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        out = self.block1(x)
        scale, bias = self.film(cond).unsqueeze(-1).chunk(2, dim=1)
        out = self.block2(scale * out + bias)
        return out + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """Chi et al.'s conditional 1-D U-Net (see the module docstring).

    Args:
        action_dim: channels of the action sequence (``m``).
        cond_dim: size of the global condition (observation features).
        down_dims: channels of the U-Net levels; the time axis is halved between levels, so the
            sequence length must be divisible by ``2 ** (len(down_dims) - 1)``.
        kernel_size: odd temporal kernel of the convolutions.
        n_groups: GroupNorm groups (must divide every entry of ``down_dims``).
        step_embed_dim: size of the diffusion-step embedding (even).
        cond_hidden: hidden widths of an MLP (the activation between layers and after the
            last) that encodes the condition before FiLM; empty: the condition is used as it is
            (Chi et al.'s low-dimensional setting).
        activation: ``"mish"`` (Chi et al.) or ``"silu"`` (:data:`ACTIVATIONS`).
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: Sequence[int] = (16, 32),
        kernel_size: int = 5,
        n_groups: int = 8,
        step_embed_dim: int = 32,
        cond_hidden: Sequence[int] = (),
        activation: str = "mish",
    ) -> None:
        super().__init__()
        _activation(activation)  # validate before building anything
        dims = [int(d) for d in down_dims]
        if action_dim < 1 or cond_dim < 0:
            raise ValueError(f"action_dim must be >= 1 and cond_dim >= 0, got {action_dim}, "
                             f"{cond_dim}")
        if not dims or min(dims) < 1:
            raise ValueError(f"down_dims must be positive channel counts, got {list(down_dims)}")
        if kernel_size < 1 or kernel_size % 2 == 0:
            raise ValueError(f"kernel_size must be odd and >= 1, got {kernel_size}")
        if n_groups < 1 or any(d % n_groups for d in dims):
            raise ValueError(f"n_groups ({n_groups}) must divide every down_dims entry {dims}")
        if any(int(h) < 1 for h in cond_hidden):
            raise ValueError(f"cond_hidden must be positive widths, got {list(cond_hidden)}")
        self.levels = len(dims)
        self.step_encoder = _step_encoder(int(step_embed_dim), activation)
        widths = [int(cond_dim), *(int(h) for h in cond_hidden)]
        layers: list[nn.Module] = []
        for w_in, w_out in zip(widths[:-1], widths[1:]):
            layers += [nn.Linear(w_in, w_out), _activation(activation)]
        self.cond_encoder = nn.Sequential(*layers)  # empty: identity
        cdim = int(step_embed_dim) + widths[-1]

        def block(c_in: int, c_out: int) -> _ResidualBlock:
            return _ResidualBlock(c_in, c_out, cdim, kernel_size, n_groups, activation)

        chans = [int(action_dim), *dims]
        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(zip(chans[:-1], chans[1:])):
            last = i == len(dims) - 1
            self.down.append(nn.ModuleList([
                block(c_in, c_out), block(c_out, c_out),
                nn.Conv1d(c_out, c_out, 3, stride=2, padding=1) if not last else nn.Identity(),
            ]))
        self.mid = nn.ModuleList([block(dims[-1], dims[-1]), block(dims[-1], dims[-1])])
        self.up = nn.ModuleList()
        for c_out, c_in in zip(reversed(dims[:-1]), reversed(dims[1:])):
            self.up.append(nn.ModuleList([
                block(2 * c_in, c_out), block(c_out, c_out),
                nn.ConvTranspose1d(c_out, c_out, 4, stride=2, padding=1),
            ]))
        self.final = nn.Sequential(_Conv1dBlock(dims[0], dims[0], kernel_size, n_groups,
                                                activation),
                                   nn.Conv1d(dims[0], int(action_dim), 1))

    def forward(self, sample: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Noise ``(B, H, m)`` predicted for ``sample (B, H, m)``, steps ``k (B,)``, ``cond``."""
        if sample.shape[1] % (2 ** (self.levels - 1)):
            raise ValueError(
                f"the U-Net halves the horizon {self.levels - 1} times: the horizon must be "
                f"divisible by {2 ** (self.levels - 1)}, got {sample.shape[1]}"
            )
        g = torch.cat([self.step_encoder(k), self.cond_encoder(cond)], dim=1)
        x = sample.transpose(1, 2)
        skips = []
        for res1, res2, downsample in self.down:
            x = res2(res1(x, g), g)
            skips.append(x)
            x = downsample(x)
        for res in self.mid:
            x = res(x, g)
        for res1, res2, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(res2(res1(x, g), g))
        return self.final(x).transpose(1, 2)


class MLPDenoiser(nn.Module):
    """``MLP([flatten(sample), step embedding, cond])`` reshaped to ``(B, H, m)``.

    Args:
        action_dim, horizon: shape ``(H, m)`` of the action sequence.
        cond_dim: size of the global condition.
        hidden: hidden layer widths (Mish between layers).
        step_embed_dim: size of the sinusoidal step embedding (even).
    """

    def __init__(
        self, action_dim: int, horizon: int, cond_dim: int, hidden: Sequence[int] = (256, 256),
        step_embed_dim: int = 32,
    ) -> None:
        super().__init__()
        if action_dim < 1 or horizon < 1 or cond_dim < 0:
            raise ValueError("action_dim and horizon must be >= 1, cond_dim >= 0")
        if not hidden or min(int(h) for h in hidden) < 1:
            raise ValueError(f"hidden must be positive widths, got {list(hidden)}")
        self.horizon, self.action_dim = int(horizon), int(action_dim)
        self.step_embedding = SinusoidalPosEmb(int(step_embed_dim))
        sizes = [self.horizon * self.action_dim + int(step_embed_dim) + int(cond_dim),
                 *(int(h) for h in hidden), self.horizon * self.action_dim]
        layers: list[nn.Module] = []
        for i in range(len(sizes) - 1):
            layers.append(nn.Linear(sizes[i], sizes[i + 1]))
            if i < len(sizes) - 2:
                layers.append(nn.Mish())
        self.net = nn.Sequential(*layers)

    def forward(self, sample: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Noise ``(B, H, m)`` predicted for ``sample (B, H, m)``, steps ``k (B,)``, ``cond``."""
        if sample.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(f"sample must have shape (B, {self.horizon}, {self.action_dim}), "
                             f"got {tuple(sample.shape)}")
        inp = torch.cat([sample.flatten(1), self.step_embedding(k), cond], dim=1)
        return self.net(inp).view(-1, self.horizon, self.action_dim)
