"""Shipped pretrained dynamics models (``ssp_gym/dynamics/pretrained/*.pt``).

Made by ``ssp-gym make-pretrained dynamics`` (see :mod:`ssp_gym.artifacts.dynamics`): for
every task it collects scripted-expert demonstrations plus noisy-expert and random-action episodes,
trains a full-pose and a position-only model with the paper's settings, calibrates
split-conformal error bounds per behaviour on episodes never trained on, records the plant
(``plant_config()``) and writes ``<Task>-v0.pt``, ``<Task>-v0-position.pt`` and
``summary.json`` (bounds and per-source coverage on fresh episodes) here.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from ssp_gym.dynamics.model import ControlAffineODE
from ssp_gym.validation import check_bool

__all__ = ["pretrained", "pretrained_path", "PRETRAINED_DIR"]

#: Where the shipped checkpoints live inside the package.
PRETRAINED_DIR = Path(str(resources.files("ssp_gym.dynamics"))) / "pretrained"


def pretrained_path(env_id: str, position_only: bool = False) -> Path:
    """The file name of the shipped model for ``env_id`` (it may not exist)."""
    name = env_id.split("/")[-1]
    return PRETRAINED_DIR / f"{name}{'-position' if position_only else ''}.pt"


def pretrained(env_id: str, position_only: bool = False) -> ControlAffineODE:
    """Load the shipped model for ``env_id`` (e.g. ``"SSP/NeedleReach-v0"``).

    Args:
        env_id: a registered SSP environment id.
        position_only: the paper's position model ``xdot = f(x) + g(x) u`` instead of the
            full-pose one.

    Raises:
        ValueError: no shipped model for that id (lists the ones there are).
    """
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be an SSP env id such as 'SSP/NeedleReach-v0', got "
                        f"{env_id!r}")
    path = pretrained_path(env_id, check_bool("position_only", position_only))
    if not path.is_file():
        have = sorted(p.name for p in PRETRAINED_DIR.glob("*.pt"))
        raise ValueError(
            f"no pretrained {'position-only ' if position_only else ''}dynamics model for "
            f"{env_id!r} (looked for {path.name}; shipped: {have or 'none'}). Train one with "
            "`ssp-gym make-pretrained dynamics --tasks ...` or `ssp-gym train-dynamics`."
        )
    model = ControlAffineODE.load(path)
    if model.env_id is not None and model.env_id != env_id:
        raise ValueError(f"{path} was trained for {model.env_id!r}, not {env_id!r}")
    return model
