"""Safety core: barrier functions, robust CBF-QP safety filter and CLF-QP path follower.

Pure numpy/scipy + proxsuite; knows nothing of Gymnasium, PyBullet or torch. Works for any
control-affine system offering :class:`~ssp_gym.safety.protocols.ControlAffine`.

Modules, read in this order:

* :mod:`~ssp_gym.safety.protocols`: what the safety core asks of a model
  (:class:`ControlAffine`) and of an environment (:class:`SafetyEnv`,
  :class:`MultiArmSafetyEnv` for several arms, :class:`YawLimitedEnv` for a yaw clip).
* :mod:`~ssp_gym.safety.barriers`: :class:`Barrier` (subclass it for your own), :class:`Union`
  (one QP row per zone), :class:`HighOrderBarrier` (relative degree two).
* :mod:`~ssp_gym.safety.shapes`: :class:`Sphere`, :class:`Cylinder`, :class:`Box` (smooth
  under-approximations: ``value >= 0`` implies outside) and :class:`HalfSpace`.
* :mod:`~ssp_gym.safety.capsules`: the exact capsule-capsule distance between two instruments
  and its gradients with respect to both arms' states (the instrument-to-instrument barrier).
* :mod:`~ssp_gym.safety.task_space`: :class:`TaskSpaceBarrier` ``d^2 - ||W (s - s_min)||^2``,
  and :class:`TaskFrameBarrier`, the same tube measured from a per-phase anchor.
* :mod:`~ssp_gym.safety.cbf`: the robust, sampled-data CBF rows and how the minimum over the
  uncertainty box and the held action are bounded.
* :mod:`~ssp_gym.safety.motion`: time-varying rows for zones that translate (:class:`RowMotion`).
* :mod:`~ssp_gym.safety.qp`: the proxsuite plumbing (persistent warm-started QPs, the
  relaxation and braking cascade, the exact single-row solution).
* :mod:`~ssp_gym.safety.filter`: :class:`SafetyFilter` and its :class:`FilterResult`.
* :mod:`~ssp_gym.safety.batch`: :class:`BatchSafetyFilter` for N systems in one call, with
  :class:`PerSystemBarrier` rows (:mod:`~ssp_gym.safety.per_system`).
* :mod:`~ssp_gym.safety.clf`: :class:`CLFPathFollower`, the CLF-QP path follower.
* :mod:`~ssp_gym.safety.systems`: exact point-mass models (single and double integrator).

>>> import numpy as np
>>> from ssp_gym.safety import SafetyFilter, Sphere, Cylinder, Union
>>> from ssp_gym.safety.systems import SingleIntegrator
>>> zones = Union(Sphere([0.0, 0.0, 0.0], 0.05), Cylinder([0.1, 0, 0], [0, 0, 1], 0.02, 0.1))
>>> filt = SafetyFilter(zones, -0.1 * np.ones(3), 0.1 * np.ones(3), gamma=10.0)
>>> res = filt.filter(np.array([-0.06, 0.0, 0.0]), np.array([0.1, 0.0, 0.0]), SingleIntegrator(3))
>>> res.status, res.intervened
('ok', True)
"""

from ssp_gym.safety.barriers import (
    Barrier,
    HighOrderBarrier,
    InactiveBarrier,
    Union,
    flatten_barriers,
)
from ssp_gym.safety.batch import BatchFilterResult, BatchSafetyFilter
from ssp_gym.safety.cbf import lie_derivative_rows, robust_cbf_rows
from ssp_gym.safety.clf import CLFPathFollower, CLFResult
from ssp_gym.safety.filter import FilterResult, SafetyFilter
from ssp_gym.safety.motion import RowMotion
from ssp_gym.safety.per_system import PerSystemBarrier
from ssp_gym.safety.protocols import (
    BehaviourFrameEnv,
    ControlAffine,
    MovingZonesEnv,
    MultiArmSafetyEnv,
    SafetyEnv,
    YawLimitedEnv,
    zone_motion_of,
)
from ssp_gym.safety.qp import QPCascade, single_row_solution
from ssp_gym.safety.shapes import Box, Cylinder, HalfSpace, Sphere, smooth_max
from ssp_gym.safety.systems import DoubleIntegrator, SingleIntegrator
from ssp_gym.safety.task_space import TaskFrameBarrier, TaskSpaceBarrier

__all__ = [
    "BehaviourFrameEnv",
    "Barrier",
    "BatchFilterResult",
    "BatchSafetyFilter",
    "Box",
    "CLFPathFollower",
    "CLFResult",
    "ControlAffine",
    "Cylinder",
    "DoubleIntegrator",
    "FilterResult",
    "HalfSpace",
    "HighOrderBarrier",
    "InactiveBarrier",
    "MovingZonesEnv",
    "MultiArmSafetyEnv",
    "PerSystemBarrier",
    "QPCascade",
    "RowMotion",
    "SafetyEnv",
    "SafetyFilter",
    "SingleIntegrator",
    "Sphere",
    "TaskFrameBarrier",
    "TaskSpaceBarrier",
    "Union",
    "YawLimitedEnv",
    "flatten_barriers",
    "lie_derivative_rows",
    "robust_cbf_rows",
    "single_row_solution",
    "smooth_max",
    "zone_motion_of",
]
