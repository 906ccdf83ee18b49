"""Training the control-affine Neural ODE on demonstrations (the paper's "Model Parameters").

Defaults are the paper's: batches of ``B = 20`` segments of ``h = 10`` steps, multi-step RK4
rollouts at ``control_dt = 0.1`` s where each predicted state seeds the next step, L1 loss
``1/(B h) sum_j sum_t ||s_hat_t - s_t||_1`` (wrapped on angles), RMSprop with lr ``1e-3``,
200 epochs.

**Epoch.** Every epoch cuts each training episode into *disjoint* ``h``-step segments starting
at a random offset in ``[0, h)`` (a fresh offset per episode and epoch), shuffles them and makes
one optimiser step per batch of ``B``. So one epoch visits every training transition once (bar
the at most ``h - 1`` steps before the offset and after the last full segment); with 90 training
episodes of 100 steps that is 810-900 segments, 41-45 optimiser steps. Overlapping segments (one
per start step) would make an epoch ``h`` times longer without new data.

**Loss weights.** The paper sums raw L1 errors over state dimensions. Positions (metres) and
angles (radians) differ by orders of magnitude, so by default (``loss_weighting="normalized"``)
each dimension's error is divided by its typical one-step change ``deriv_scale * control_dt``;
``"paper"`` gives the raw L1 exactly. The reported losses are in the chosen weighting.

**Held-out split.** Whole episodes (``val_fraction``, at least one when there are two or more)
are held out: they give the validation loss per epoch and, with ``keep_best``, the epoch whose
weights are kept.

**Error bounds.** With ``calibration=`` episodes (never trained on, ideally a mix of behaviours:
:mod:`ssp_gym.data.behaviours`) the bounds are calibrated on them; without, on the held-out
episodes (which also chose the kept epoch, a mild reuse). ``bound_method="conformal"`` (default)
is split conformal prediction at ``coverage_level``
(:func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`, stated coverage; needs enough
transitions, checked before training starts); ``"max"`` the plain maxima.

**Device.** ``device=`` (``"auto"``: CUDA if available, else the CPU; MPS has no float64,
:func:`~ssp_gym.devices.resolve_device`) is where the optimiser runs. The initial weights, the
split, the offsets and the shuffles come from CPU generators either way, and the model comes
back on the CPU, in eval mode: the error bounds are calibrated there, and the safety filter
evaluates it in numpy on the CPU (:meth:`~ssp_gym.dynamics.ControlAffineODE.numpy`) whatever
trained it. A fixed seed reproduces the weights bit for bit on the CPU, statistically on a GPU
(:mod:`ssp_gym.devices`). The model computes in float64, so TF32 never applies.

**Plant record.** With ``env=`` (the env the data came from) the model records its task id and
``env.unwrapped.plant_config()``, which the safety filter compares with the env it guards.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ssp_gym.data.episodes import Episode, make_segments, validate_episodes
from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.dynamics.angles import state_difference
from ssp_gym.dynamics.conformal import min_calibration_size, statement_confidence
from ssp_gym.dynamics.model import ControlAffineODE
from ssp_gym.dynamics.uncertainty import (
    BOUND_METHODS,
    DEFAULT_COVERAGE_LEVEL,
    ErrorBounds,
    calibrate_bounds,
    quantify_uncertainty,
)
from ssp_gym.file_identity import space_to_dict
from ssp_gym.validation import check_annotated

__all__ = ["TrainConfig", "TrainingHistory", "TrainingResult", "record_plant", "train_dynamics"]


@dataclass
class TrainConfig:
    """Hyper-parameters of :func:`train_dynamics` (defaults: the paper's).

    Attributes:
        epochs: passes over the training episodes (see the module doc for what one pass is).
        horizon: rollout length ``h`` of each segment.
        batch_size: segments per optimiser step ``B``.
        lr: RMSprop learning rate.
        val_fraction: share of whole episodes held out (validation loss, error bounds).
        seed: seeds the split, the segment offsets, the shuffles and the initial weights.
        loss_weighting: ``"normalized"`` (per-dimension scaling, default) or ``"paper"``.
        keep_best: keep the weights of the epoch with the lowest validation loss.
        num_threads: torch threads while training (1 is fastest for this small net on CPU:
            the work is dominated by per-op overhead, not arithmetic); ``None`` leaves torch's.
        bound_margin: factor (>= 1) applied to the bounds stored.
        bound_method: ``"conformal"`` (split conformal at ``coverage_level``) or ``"max"``.
        coverage_level: the stated per-dimension coverage of conformal bounds, in ``(0, 1)``.
        coverage_confidence: ``None`` (the marginal conformal rule) or the probability that
            the coverage of the computed bounds is at least ``coverage_level`` (the
            training-conditional rule, :func:`~ssp_gym.dynamics.conformal.conformal_rank`).
        coverage_simultaneous: with a ``coverage_confidence``, every source's bounds hold
            together with that probability (Bonferroni over the statements:
            :func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`), not each on its own.
    """

    epochs: int = 200
    horizon: int = 10
    batch_size: int = 20
    lr: float = 1e-3
    val_fraction: float = 0.1
    seed: int = 0
    loss_weighting: str = "normalized"
    keep_best: bool = True
    num_threads: int | None = 1
    bound_margin: float = 1.0
    bound_method: str = "conformal"
    coverage_level: float = DEFAULT_COVERAGE_LEVEL
    coverage_confidence: float | None = None
    coverage_simultaneous: bool = False

    def validate(self) -> None:
        """Raise ``ValueError`` on a nonsensical setting (``TypeError`` on a wrong type)."""
        check_annotated(TrainConfig, vars(self))
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if self.batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not (0.0 <= self.val_fraction < 1.0):
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.loss_weighting not in ("normalized", "paper"):
            raise ValueError(
                f"loss_weighting must be 'normalized' or 'paper', got {self.loss_weighting!r}"
            )
        if self.bound_method not in BOUND_METHODS:
            raise ValueError(
                f"bound_method must be one of {BOUND_METHODS}, got {self.bound_method!r}"
            )
        if not (0.0 < self.coverage_level < 1.0):
            raise ValueError(f"coverage_level must be in (0, 1), got {self.coverage_level}")
        if self.coverage_confidence is not None and not 0.0 < self.coverage_confidence < 1.0:
            raise ValueError(
                f"coverage_confidence must be None or in (0, 1), got {self.coverage_confidence}"
            )
        if self.coverage_simultaneous and self.coverage_confidence is None:
            raise ValueError("coverage_simultaneous needs a coverage_confidence (the marginal "
                             "conformal rule states no confidence to share)")
        if not self.bound_margin >= 1.0:
            raise ValueError(f"bound_margin must be >= 1, got {self.bound_margin}")


@dataclass
class TrainingHistory:
    """Per-epoch losses (``val_loss`` entries are ``nan`` without a held-out split)."""

    train_loss: list[float] = field(default_factory=list)
    val_loss: list[float] = field(default_factory=list)
    best_epoch: int = -1
    seconds: float = 0.0
    optimizer_steps: int = 0


@dataclass
class TrainingResult:
    """What :func:`train_dynamics` returns."""

    model: ControlAffineODE
    history: TrainingHistory
    bounds: ErrorBounds | None
    train_episode_ids: list[int]
    val_episode_ids: list[int]


def split_episodes(
    episodes: Sequence[Episode], val_fraction: float, seed: int
) -> tuple[list[Episode], list[Episode]]:
    """Hold out ``round(val_fraction * E)`` whole episodes (>= 1 if ``E >= 2`` and > 0)."""
    E = len(episodes)
    n_val = 0
    if val_fraction > 0 and E >= 2:
        n_val = min(E - 1, max(1, round(val_fraction * E)))
    perm = np.random.default_rng(seed).permutation(E)
    val = sorted(perm[:n_val].tolist())
    train = sorted(perm[n_val:].tolist())
    return [episodes[i] for i in train], [episodes[i] for i in val]


def _finite_differences(model: ControlAffineODE, episodes: Sequence[Episode]) -> np.ndarray:
    si = list(model.state_indices)
    parts = [
        state_difference(ep.observations[1:, si], ep.observations[:-1, si], model.angle_dims)
        / model.control_dt
        for ep in episodes
    ]
    return np.concatenate(parts)


def record_plant(model: ControlAffineODE, env: Any) -> None:
    """Write ``env``'s task id, spaces and ``env.unwrapped.plant_config()`` into ``model``.

    ``env`` is a ``gym.Env`` (the one the training data came from). An env without a
    ``plant_config`` (not an SSP env) leaves ``model.plant`` as it is; its id is recorded when
    the env has a spec.
    """
    env_id = getattr(getattr(env, "spec", None), "id", None)
    if env_id is not None:
        model.env_id = env_id
        model.spaces = {"observation_space": space_to_dict(env.observation_space),
                        "action_space": space_to_dict(env.action_space)}
    plant_config = getattr(getattr(env, "unwrapped", env), "plant_config", None)
    if callable(plant_config):
        plant = plant_config()
        if not isinstance(plant, dict):
            raise TypeError(f"env.unwrapped.plant_config() must return a dict, got {plant!r}")
        model.plant = dict(plant)


def train_dynamics(
    episodes: Sequence[Episode],
    model: ControlAffineODE | None = None,
    config: TrainConfig | None = None,
    progress: bool = True,
    *,
    calibration: Sequence[Episode] | Mapping[str, Sequence[Episode]] | None = None,
    env: Any = None,
    device: DeviceSpec = "auto",
) -> TrainingResult:
    """Fit ``model`` (default: a new full-pose :class:`ControlAffineODE`) to ``episodes``.

    Args:
        episodes: demonstrations (flat observations and full actions; the model selects).
        model: an untrained or pre-trained model; its normalisation is (re)set from the
            training episodes.
        config: hyper-parameters (see :class:`TrainConfig`).
        progress: show a tqdm bar with the current train/val loss.
        calibration: episodes the bounds are calibrated on (never trained on; they must not
            overlap ``episodes``), or ``{source: episodes}`` to calibrate each source on its
            own and keep the maxima (see
            :func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`). ``None``: the held-out
            split of ``episodes``.
        env: the ``gym.Env`` the data came from: its id and ``plant_config()`` are recorded in
            the model (:func:`record_plant`) and its spaces checked against the model's.
        device: where to train (module docstring, "Device"); the model is returned on the CPU.

    Returns:
        A :class:`TrainingResult`; the model is in eval mode, carries ``bounds`` (see the module
        doc; ``None`` without calibration or held-out episodes) and ``info`` with the config and
        losses.

    Raises:
        ValueError: bad data or config, or too few calibration transitions for a conformal
            bound at ``config.coverage_level`` (raised before training).
    """
    cfg = config or TrainConfig()
    cfg.validate()
    dev = resolve_device(device, float64=True)
    d_obs, d_act = validate_episodes(episodes)
    groups: dict[str, list[Episode]] | None = None
    if calibration is not None:
        groups = ({str(k): list(v) for k, v in calibration.items()}
                  if isinstance(calibration, Mapping) else {"all": list(calibration)})
        if not groups or not all(groups.values()):
            raise ValueError("calibration is empty: pass calibration episodes or None")
        for name, group in groups.items():
            c_obs, c_act = validate_episodes(group)
            if (c_obs, c_act) != (d_obs, d_act):
                raise ValueError(
                    f"calibration episodes ({name}) have {c_obs}-D observations and {c_act}-D "
                    f"actions, the training episodes {d_obs}-D and {d_act}-D"
                )
    model = model if model is not None else ControlAffineODE()
    if max(model.state_indices) >= d_obs or max(model.action_indices) >= d_act:
        raise ValueError(
            f"the model reads observation entries {list(model.state_indices)} and action entries"
            f" {list(model.action_indices)}, but the data has {d_obs}-D observations and "
            f"{d_act}-D actions: choose indices that fit (e.g. --position-only)"
        )
    model.obs_dim, model.action_dim = d_obs, d_act
    if env is not None:
        model.check_spaces(None, env.observation_space, env.action_space)
        record_plant(model, env)
    if cfg.bound_method == "conformal":
        _, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
        sets = groups or {"held-out": val_eps}
        each = cfg.coverage_confidence
        if cfg.coverage_simultaneous and each is not None:
            each = statement_confidence(each, len(sets) * (2 * model.n_state + 2))
        need = min_calibration_size(cfg.coverage_level, each)
        for name, cal in sets.items():
            n_cal = sum(ep.actions.shape[0] for ep in cal)
            if cal and n_cal < need:
                raise ValueError(
                    f"{n_cal} {name} transitions are too few for conformal bounds at level "
                    f"{cfg.coverage_level}: need {need} (pass more calibration episodes, raise "
                    "val_fraction, lower coverage_level, or use bound_method='max')"
                )
    prev_threads = torch.get_num_threads()
    if cfg.num_threads is not None:
        torch.set_num_threads(cfg.num_threads)
    try:
        return _train(list(episodes), model, cfg, progress, groups, dev)
    finally:
        model.to("cpu")  # also after an error: the caller's model is never left on a GPU
        torch.set_num_threads(prev_threads)


def _bounds(model: ControlAffineODE, groups: dict[str, list[Episode]], cfg: TrainConfig
            ) -> ErrorBounds | None:
    if not any(groups.values()):
        return None
    if cfg.bound_method == "max":
        pooled = [ep for group in groups.values() for ep in group]
        return quantify_uncertainty(model, pooled, cfg.bound_margin)
    bounds = calibrate_bounds(model, groups, cfg.coverage_level, cfg.coverage_confidence,
                              simultaneous=cfg.coverage_simultaneous)
    return bounds.scaled(cfg.bound_margin) if cfg.bound_margin != 1.0 else bounds


def _train(
    episodes: list[Episode], model: ControlAffineODE, cfg: TrainConfig, progress: bool,
    groups: dict[str, list[Episode]] | None, device: torch.device,
) -> TrainingResult:
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    si, ai = model.state_indices, model.action_indices
    states = np.concatenate([ep.observations[:, list(si)] for ep in train_eps])
    model.set_normalization(states, _finite_differences(model, train_eps))
    model.to(device)
    if cfg.loss_weighting == "normalized":
        weights = 1.0 / (model.deriv_scale.detach().clone() * model.control_dt)
    else:
        weights = torch.ones(model.n_state, dtype=torch.float64, device=device)

    def loss_fn(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        err = model.difference(pred, target).abs() * weights
        return err.sum(dim=-1).mean()

    val_s = val_a = None
    if val_eps:
        vs, va = make_segments(val_eps, cfg.horizon, si, ai, offsets=0)
        val_s, val_a = torch.from_numpy(vs).to(device), torch.from_numpy(va).to(device)

    opt = torch.optim.RMSprop(model.parameters(), lr=cfg.lr)
    history = TrainingHistory()
    best_val, best_state = math.inf, None
    t_start = time.perf_counter()
    bar = tqdm(range(cfg.epochs), desc="train-dynamics", disable=not progress, unit="epoch")
    for epoch in bar:
        model.train()
        offsets = rng.integers(0, cfg.horizon, size=len(train_eps))
        seg_s, seg_a = make_segments(train_eps, cfg.horizon, si, ai, offsets=offsets)
        order = rng.permutation(seg_s.shape[0])
        S = torch.from_numpy(seg_s[order]).to(device)
        A = torch.from_numpy(seg_a[order]).to(device)
        total, count = 0.0, 0
        for start in range(0, S.shape[0], cfg.batch_size):
            sb, ab = S[start : start + cfg.batch_size], A[start : start + cfg.batch_size]
            pred = model.rollout(sb[:, 0], ab)
            loss = loss_fn(pred, sb[:, 1:])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            history.optimizer_steps += 1
            total += loss.item() * sb.shape[0]
            count += sb.shape[0]
        train_loss = total / count
        if not math.isfinite(train_loss):
            raise ValueError(
                f"training diverged at epoch {epoch} (loss {train_loss}): lower --lr or check "
                "the data for outliers"
            )
        history.train_loss.append(train_loss)
        val_loss = math.nan
        if val_s is not None:
            model.eval()
            with torch.no_grad():
                val_loss = float(loss_fn(model.rollout(val_s[:, 0], val_a), val_s[:, 1:]))
            if val_loss < best_val:
                best_val, history.best_epoch = val_loss, epoch
                if cfg.keep_best:
                    best_state = copy.deepcopy(model.state_dict())
        history.val_loss.append(val_loss)
        bar.set_postfix(train=f"{train_loss:.4g}", val=f"{val_loss:.4g}")
    bar.close()
    if best_state is not None:
        model.load_state_dict(best_state)
    history.seconds = time.perf_counter() - t_start
    model.to("cpu").eval()  # bounds, checkpoint and the filter's numpy copy: on the CPU
    bounds = _bounds(model, groups if groups is not None else {"held-out": val_eps}, cfg)
    model.bounds = bounds
    model.info = {
        "train_config": {k: v for k, v in cfg.__dict__.items()},
        "train_episodes": len(train_eps),
        "val_episodes": len(val_eps),
        "calibration_episodes": (None if groups is None
                                 else {k: len(v) for k, v in groups.items()}),
        "final_train_loss": history.train_loss[-1],
        "final_val_loss": history.val_loss[-1],
        "best_epoch": history.best_epoch,
        "train_seconds": history.seconds,
        "device": str(device),
    }
    return TrainingResult(
        model=model,
        history=history,
        bounds=bounds,
        train_episode_ids=[ep.episode_id for ep in train_eps],
        val_episode_ids=[ep.episode_id for ep in val_eps],
    )
