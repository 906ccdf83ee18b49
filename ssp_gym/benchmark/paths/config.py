"""Settings of the path-following experiment (:class:`PathExperimentConfig`) and their checks."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

from ssp_gym.envs.tasks.path_follow import PATH_NAMES
from ssp_gym.validation import closest

__all__ = [
    "ABLATION_SAMPLED_DATA_MODES",
    "CONTROL_DT",
    "ENV_ID",
    "NOGO_SHAPES",
    "SAMPLED_DATA_MODES",
    "SEED_STRIDE",
    "PathExperimentConfig",
    "filter_gain",
]

#: The env of the experiment.
ENV_ID = "SSP/PathFollow-v0"
#: Its control period (s).
CONTROL_DT = 0.1
#: Zone shapes the experiment accepts (the filter needs a zone to enforce).
NOGO_SHAPES = ("sphere", "cylinder")
#: ``sampled_data`` modes of :class:`~ssp_gym.wrappers.SafetyFilterWrapper`.
SAMPLED_DATA_MODES = ("convex", "drift_box", "none")
#: What the gamma ablation may use: the wrapper's modes, and ``"zoh"`` (see :func:`filter_gain`).
ABLATION_SAMPLED_DATA_MODES = ("zoh", *SAMPLED_DATA_MODES)
#: Episode ``i`` uses the reset seed ``seed * SEED_STRIDE + i``.
SEED_STRIDE = 1000


def filter_gain(gamma: float, sampled_data: str, dt: float = CONTROL_DT) -> tuple[float, str]:
    """The ``(gamma, sampled_data)`` a :class:`~ssp_gym.wrappers.SafetyFilterWrapper` gets for
    the CBF gain ``gamma`` (1/s) of the experiment under ``sampled_data``.

    The wrapper's modes pass through. ``"zoh"`` enforces, for every ``gamma``, the
    discrete-time condition that the continuous-time one ``db/dt >= -gamma b`` implies over a
    control period ``dt`` in which the action is held: ``b(x_{k+1}) >= exp(-gamma dt) b(x_k)``.
    The wrapper's default ``"convex"`` rows give ``b(x_{k+1}) >= (1 - gamma' dt) b(x_k)`` for a
    gain ``gamma' <= 1 / dt``, so the condition is those rows at ``gamma' = (1 - exp(-gamma
    dt)) / dt``, which is below ``1 / dt`` for every ``gamma``: no gain is refused, and a larger
    ``gamma`` still lets the tool nearer the zone, but never into it between two samples (the
    continuous-time condition alone, ``"none"``, does not prevent that once ``gamma dt > 1``).
    """
    if sampled_data == "zoh":
        return (1.0 - math.exp(-gamma * dt)) / dt, "convex"
    return gamma, sampled_data


def _positive_number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    x = float(value)
    if not (math.isfinite(x) and x > 0):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return x


def _count(value: Any, name: str, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {bound}, got {value}")
    return int(value)


def _choice(value: Any, name: str, choices: Sequence[str]) -> str:
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}, got {value!r}")
    return value


def _sequence(value: Any, name: str) -> list[Any]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Iterable):
        raise ValueError(f"{name} must be a list, got {value!r}")
    items = list(value)
    if not items:
        raise ValueError(f"{name} must not be empty")
    return items


@dataclass
class PathExperimentConfig:
    """Settings of :func:`~ssp_gym.benchmark.paths.run_path_experiment` (all optional; a TOML
    table maps onto them).

    Args:
        paths: paths of the tracking table, from ``"straight"``, ``"circular"``,
            ``"triangular"``.
        episodes: episodes per path and condition of the tracking table.
        seed: episode ``i`` uses the reset seed ``seed * 1000 + i``.
        nogo: the zone of the CLF + CBF runs, ``"sphere"`` or ``"cylinder"`` (the env's default
            zone of that shape, on the path).
        gamma: CBF gain of the tracking table (1/s).
        beta: CLF gain of the tracking table and of the gamma ablation (1/s).
        betas: CLF gains of the beta ablation.
        gammas: CBF gains of the gamma ablation.
        ablation_episodes: episodes per gain of the ablations.
        ablation_path: path of the ablations.
        sampled_data: the filter's ``sampled_data`` in the tracking table (wrapper default).
        ablation_sampled_data: how the gamma ablation accounts for the held action, for every
            gamma: ``"zoh"`` (default: the discrete-time condition the paper's continuous one
            implies over a control period, through the wrapper's default ``"convex"`` rows;
            see :func:`filter_gain`) or a wrapper mode (``"convex"`` refuses gamma > 10;
            ``"none"``, the continuous-time condition alone, lets the tool into the zone
            between samples at large gammas).
        max_steps: steps per episode (the env's own time limit is 100).
        detour: the nominal under the filter is
            :class:`~ssp_gym.policies.detour_clf.DetourCLFPolicy` (else the plain
            :class:`~ssp_gym.policies.CLFPolicy`, which stalls at the zone).
        figure_path: the path of the trajectory figure (episode 0 of its runs); must be in
            ``paths``.

    Raises:
        ValueError: unknown keys or bad values (``PathExperimentConfig(**table)`` reports an
            unknown key as a ValueError too, not a TypeError).
    """

    paths: Sequence[str] = PATH_NAMES
    episodes: int = 20
    seed: int = 0
    nogo: str = "sphere"
    gamma: float = 10.0
    beta: float = 15.0
    betas: Sequence[float] = (5.0, 10.0, 15.0, 20.0, 25.0)
    gammas: Sequence[float] = (5.0, 10.0, 15.0, 20.0, 25.0)
    ablation_episodes: int = 10
    ablation_path: str = "straight"
    sampled_data: str = "convex"
    ablation_sampled_data: str = "zoh"
    max_steps: int = 100
    detour: bool = True
    figure_path: str = "circular"

    def __new__(cls, *args: Any, **kwargs: Any) -> PathExperimentConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(kwargs) - known)
        if unknown:
            near = closest(unknown[0], known)
            hint = f" (did you mean {near!r}?)" if near else ""
            raise ValueError(
                f"unknown path-experiment setting(s) {unknown}{hint}; known: {sorted(known)}"
            )
        if len(args) > len(known):
            raise ValueError(f"at most {len(known)} settings, got {len(args)} positional values")
        return super().__new__(cls)

    def __post_init__(self) -> None:
        paths = _sequence(self.paths, "paths")
        for p in paths:
            _choice(p, "each of paths", PATH_NAMES)
        if len(set(paths)) != len(paths):
            raise ValueError(f"paths has duplicates: {paths}")
        self.paths = tuple(paths)
        self.episodes = _count(self.episodes, "episodes", 1, SEED_STRIDE)
        self.seed = _count(self.seed, "seed", 0)
        self.nogo = _choice(self.nogo, "nogo", NOGO_SHAPES)
        self.gamma = _positive_number(self.gamma, "gamma")
        self.beta = _positive_number(self.beta, "beta")
        for name in ("betas", "gammas"):
            values = tuple(_positive_number(v, f"each of {name}")
                           for v in _sequence(getattr(self, name), name))
            if len(set(values)) != len(values):
                raise ValueError(f"{name} has duplicates: {list(values)}")
            setattr(self, name, values)
        self.ablation_episodes = _count(self.ablation_episodes, "ablation_episodes", 1,
                                        SEED_STRIDE)
        self.ablation_path = _choice(self.ablation_path, "ablation_path", PATH_NAMES)
        self.sampled_data = _choice(self.sampled_data, "sampled_data", SAMPLED_DATA_MODES)
        self.ablation_sampled_data = _choice(self.ablation_sampled_data,
                                             "ablation_sampled_data", ABLATION_SAMPLED_DATA_MODES)
        self.max_steps = _count(self.max_steps, "max_steps", 1)
        if not isinstance(self.detour, bool):
            raise ValueError(f"detour must be true or false, got {self.detour!r}")
        self.figure_path = _choice(self.figure_path, "figure_path", PATH_NAMES)
        if self.figure_path not in self.paths:
            raise ValueError(f"figure_path {self.figure_path!r} must be one of paths "
                             f"{list(self.paths)}")
        dt = CONTROL_DT
        if self.sampled_data == "convex" and self.gamma * dt > 1.0 + 1e-12:
            raise ValueError(f"sampled_data='convex' needs gamma * control_dt <= 1 (gamma <= 10 "
                             f"at 0.1 s), got gamma={self.gamma:g}")
        if self.ablation_sampled_data == "convex" and max(self.gammas) * dt > 1.0 + 1e-12:
            raise ValueError("ablation_sampled_data='convex' needs every gamma <= 10; use "
                             "'zoh' (the discrete-time condition for every gamma)")

    def to_dict(self) -> dict[str, Any]:
        """JSON/TOML-friendly dict (sequences as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

