"""Learned control-affine dynamics with quantified uncertainty (torch; no pybullet).

* :class:`ControlAffineODE`: ``sdot = f(s) + g(s) a`` from one MLP, RK4 over ``control_dt``,
  safe checkpoints (:meth:`~ControlAffineODE.save`, :meth:`~ControlAffineODE.load`).
* :class:`FastControlAffine`: the same weights in numpy for the safety filter's hot path
  (implements :class:`ssp_gym.safety.protocols.ControlAffine`); ``model.numpy()`` builds it.
* :func:`train_dynamics` / :class:`TrainConfig`: the paper's multi-step L1 training.
* :func:`calibrate_bounds` (split conformal, stated coverage), :func:`quantify_uncertainty`
  (maxima), :func:`coverage`, :class:`ErrorBounds`: ``E_sdot`` and ``E_s``.
* :func:`pretrained`: the shipped models, one full-pose and one position-only per task.

Example:
    >>> from ssp_gym.dynamics import ControlAffineODE, train_dynamics, TrainConfig
    >>> from ssp_gym.dynamics.synthetic import generate_synthetic_episodes
    >>> eps = generate_synthetic_episodes(num_episodes=4, steps=20)
    >>> model = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1, 2))
    >>> result = train_dynamics(eps, model, TrainConfig(epochs=1, bound_method="max"),
    ...                         progress=False)
    >>> f, g = result.model.numpy().fg(eps[0].observations[0])
    >>> f.shape, g.shape
    ((3,), (3, 3))
"""

from ssp_gym.dynamics.angles import state_difference, wrap_angle
from ssp_gym.dynamics.conformal import conformal_quantile
from ssp_gym.dynamics.coverage_stats import Coverage
from ssp_gym.dynamics.fast import FastControlAffine
from ssp_gym.dynamics.model import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    ControlAffineODE,
)
from ssp_gym.dynamics.pretrained_models import pretrained, pretrained_path
from ssp_gym.dynamics.training import (
    TrainConfig,
    TrainingHistory,
    TrainingResult,
    split_episodes,
    train_dynamics,
)
from ssp_gym.dynamics.uncertainty import (
    ErrorBounds,
    calibrate_bounds,
    coverage,
    prediction_errors,
    quantify_uncertainty,
)

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "ControlAffineODE",
    "Coverage",
    "ErrorBounds",
    "FastControlAffine",
    "TrainConfig",
    "TrainingHistory",
    "TrainingResult",
    "calibrate_bounds",
    "conformal_quantile",
    "coverage",
    "prediction_errors",
    "pretrained",
    "pretrained_path",
    "quantify_uncertainty",
    "split_episodes",
    "state_difference",
    "train_dynamics",
    "wrap_angle",
]
