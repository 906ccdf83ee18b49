"""One validated set of safety-filter options for every shell of the filter core.

:class:`FilterOptions` is what :class:`~ssp_gym.wrappers.SafetyFilterWrapper`,
:class:`~ssp_gym.wrappers.TaskSpaceWrapper` and :class:`~ssp_gym.wrappers.VectorSafetyFilter`
are configured with; each option is documented here, once. The wrappers keep their keyword
arguments (``SafetyFilterWrapper(env, gamma=8.0, margin=0.002)``): they take ``options=`` and
``**overrides`` and build one :class:`FilterOptions` with :meth:`FilterOptions.build`, so a
misspelt keyword is a ``TypeError`` naming the closest option and a wrong value fails here, in
one line, before any env or model is touched.

>>> opts = FilterOptions(gamma=8.0, margin=0.002)
>>> opts.replace(robust=False).robust
False
>>> FilterOptions.build(None, {"gama": 8.0}, owner="SafetyFilterWrapper")
Traceback (most recent call last):
...
TypeError: SafetyFilterWrapper got an unexpected keyword argument 'gama' (did you mean 'gamma'?)
>>> FilterOptions(robust="no")
Traceback (most recent call last):
...
TypeError: robust must be a bool (True or False), got 'no' (str)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from ssp_gym.safety import Barrier, Union
from ssp_gym.validation import (
    check_bool,
    check_choice,
    check_index_list,
    check_int,
    check_real,
    check_vector,
    closest,
    describe,
)
from ssp_gym.wrappers.identify import MAX_DELAY

__all__ = ["FilterOptions", "ON_BAD_INPUT", "SAMPLED_DATA_MODES", "SOLVERS",
           "RECORDED_OPTIONS", "SPATIAL_OPTIONS", "check_action_delay", "check_obs_noise"]

#: How the zero-order hold over one control period is accounted for (see
#: :mod:`ssp_gym.wrappers.layer`).
SAMPLED_DATA_MODES = ("convex", "drift_box", "none")
#: What to do with an invalid action or an episode that starts inside a zone.
ON_BAD_INPUT = ("raise", "brake")
#: The single-system QP solvers (:class:`~ssp_gym.safety.SafetyFilter`'s ``solver``).
SOLVERS = ("auto", "proxsuite")


@dataclass(frozen=True)
class FilterOptions:
    """Every option of the safety filter (validated on construction; immutable).

    Model (what the QP predicts with):

    Attributes:
        dynamics: a :class:`~ssp_gym.dynamics.ControlAffineODE`, a checkpoint path, or any
            :class:`~ssp_gym.safety.ControlAffine` (then ``state_fn`` and ``action_indices``
            are needed). ``None`` (default): the env's shipped model (position-only for the
            spatial rows, full pose for the behavioural row, both composed for a joint QP;
            :mod:`ssp_gym.wrappers.plant`). A joint QP also takes its pair,
            ``(full_pose, position_only)`` (models or checkpoint paths), composed the same way.
        state_fn: observation -> model state (default: the model's own selection).
        action_indices: the env action entries the model's action is (default: the
            model's); the other entries pass through unfiltered.
        e_sdot, e_s: per-state-dimension error bounds (derivative, state) in place of the
            model's calibrated ones.
        allow_model_mismatch: accept a model fitted on another task or plant (the env's
            ``plant_config()``): warn once and force ``adapt_bounds`` on. Default: refuse it
            with a ``ValueError`` naming the differences.

    Rows (what the QP enforces):

    Attributes:
        barriers: extra barriers on the model state (spatial unless a barrier says
            otherwise), next to the env's zones and walls.
        env_zones: use the env's no-go zones as barriers (and follow them when they change).
        margin: guard band (metres) added around every env zone.
        workspace: add the env's workspace walls as spatial rows (PSM envs clip their target
            to the workspace, which the model does not know).
        gamma: CBF gain (1/s).
        robust: include the model-error terms (``e_sdot``, ``e_s``).
        sampled_data: ``"convex"`` (default), ``"drift_box"`` or ``"none"``: how the hold of
            each action over one control period is accounted for
            (:mod:`ssp_gym.wrappers.layer`).
        curvature: second-order bound for the minimum over the state box
            (:mod:`ssp_gym.safety.cbf`).
        solver: ``"auto"`` (default: the exact closed form when the nominal already satisfies
            all rows or one row is active, proxsuite otherwise) or ``"proxsuite"`` (always the
            QP solver); see :class:`~ssp_gym.safety.SafetyFilter`.

    Plant identification (:mod:`ssp_gym.wrappers.online`; per system in a vector filter):

    Attributes:
        action_delay: ``"auto"`` (default: identify an actuation delay of 0..3 control steps
            from which lag of the applied actions explains the motion) or an int that fixes it;
            with a delay the QP constrains the predicted state at which its action takes
            effect. Actuator gain and lag are identified with it (both only with
            ``adapt_bounds``); ``info["safety"]["identification"]`` reports them.
        obs_noise: the measurement noise of the state (metres, a standard deviation), which
            engages a Kalman observer from the first step; ``None`` (default): the observer
            engages only when noise beyond the model's bounds is detected, its level then
            estimated (:mod:`ssp_gym.wrappers.observer`).

    Step (what happens around the QP):

    Attributes:
        invalid_action: ``"raise"`` (default) a ``ValueError`` on a NaN or wrong-shaped action
            (a ``TypeError`` on a complex one), or ``"brake"``: apply zero motion and flag it
            (``info["safety"]["fallback"] == "invalid_action"``).
        unsafe_start: the same choice when an episode starts inside a zone or its guard band
            (``"unsafe_start"``).
        escape_deadlock: steer a head-on nominal around the zone
            (:mod:`ssp_gym.wrappers.escape`); per system in a vector filter. ``"auto"``
            (default): on for one arm, off on several (:mod:`ssp_gym.wrappers.multi_arm`:
            there the scripted experts never deadlock, and steering one arm around a zone
            took it off its handover route in 3 of 100 NeedleRegrasp episodes with the
            cylinder, 0 with it off); ``True`` / ``False`` force it.
        adapt_bounds: grow the error bounds where the observed residuals exceed them, and
            assume a stronger actuator on every axis where they show one
            (:mod:`ssp_gym.wrappers.adapt`); per system in a vector filter.
        record_timing: add the filter's own wall time (rows and QPs) to
            ``info["safety"]["solve_time"]`` (off by default: the info then depends only on
            the seed; the episode statistics always have its mean).
    """

    dynamics: Any = None
    state_fn: Callable[[Any], Any] | None = None
    action_indices: tuple[int, ...] | None = None
    e_sdot: tuple[float, ...] | None = None
    e_s: tuple[float, ...] | None = None
    allow_model_mismatch: bool = False
    barriers: tuple[Barrier | Union, ...] = ()
    env_zones: bool = True
    margin: float = 0.001
    workspace: bool = True
    gamma: float = 10.0
    robust: bool = True
    sampled_data: str = "convex"
    curvature: float = 0.0
    solver: str = "auto"
    invalid_action: str = "raise"
    unsafe_start: str = "raise"
    escape_deadlock: bool | str = "auto"
    adapt_bounds: bool = True
    record_timing: bool = False
    action_delay: int | str = "auto"
    obs_noise: float | None = None

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: the checks store the converted values
        for name in ("allow_model_mismatch", "env_zones", "workspace", "robust",
                     "adapt_bounds", "record_timing"):
            put(self, name, check_bool(name, getattr(self, name)))
        if not (isinstance(self.escape_deadlock, str) and self.escape_deadlock == "auto"):
            if isinstance(self.escape_deadlock, str):
                raise TypeError(f'escape_deadlock must be True, False or "auto" (on for one arm, '
                                f'off on several), got {self.escape_deadlock!r}')
            put(self, "escape_deadlock", check_bool("escape_deadlock", self.escape_deadlock))
        put(self, "gamma", check_real("gamma", self.gamma, low=0.0, low_open=True,
                                      why="the CBF gain is a positive rate (1/s)"))
        put(self, "margin", check_real("margin", self.margin, low=0.0,
                                       why="the guard band is a non-negative number of metres"))
        put(self, "curvature", check_real("curvature", self.curvature, low=0.0))
        put(self, "sampled_data", check_choice("sampled_data", self.sampled_data,
                                               SAMPLED_DATA_MODES))
        put(self, "solver", check_choice("solver", self.solver, SOLVERS))
        put(self, "invalid_action", check_choice("invalid_action", self.invalid_action,
                                                 ON_BAD_INPUT))
        put(self, "unsafe_start", check_choice("unsafe_start", self.unsafe_start, ON_BAD_INPUT))
        check_action_delay(self.action_delay)
        put(self, "obs_noise", check_obs_noise(self.obs_noise))
        if self.state_fn is not None and not callable(self.state_fn):
            raise TypeError(f"state_fn must be a callable observation -> state, got "
                            f"{describe(self.state_fn)}")
        if self.dynamics is not None and isinstance(self.dynamics, (bool, int, float)):
            raise TypeError("dynamics must be a model, a checkpoint path or None, got "
                            f"{describe(self.dynamics)}")
        if self.action_indices is not None:
            # repeats are the plant's to refuse (it knows the env's action size too)
            idx = check_index_list("action_indices", self.action_indices, unique=False)
            put(self, "action_indices", tuple(int(i) for i in idx))
        for name in ("e_sdot", "e_s"):
            value = getattr(self, name)
            if value is not None:
                arr = check_vector(name, value, low=0.0,
                                   why="error bounds are non-negative (per state dimension)")
                put(self, name, tuple(float(x) for x in arr))
        bars = self.barriers
        if bars is None:
            bars = ()
        if isinstance(bars, (Barrier, Union)):
            bars = (bars,)
        if isinstance(bars, (str, bytes)) or not hasattr(bars, "__iter__"):
            raise TypeError(f"barriers must be a sequence of ssp_gym.safety barriers, got "
                            f"{describe(bars)}")
        bars = tuple(bars)
        for b in bars:
            if not isinstance(b, (Barrier, Union)):
                raise TypeError(f"barriers must hold ssp_gym.safety barriers (Sphere, "
                                f"Cylinder, HalfSpace, ...), got {describe(b)}")
        put(self, "barriers", bars)

    @classmethod
    def names(cls) -> tuple[str, ...]:
        """The option names (the keywords the wrappers accept besides their own)."""
        return tuple(f.name for f in dataclasses.fields(cls))

    @classmethod
    def build(cls, options: FilterOptions | None, overrides: Mapping[str, Any], *,
              owner: str, extra: tuple[str, ...] = ()) -> FilterOptions:
        """``options`` (default: all defaults) with ``overrides`` applied, validated.

        ``owner`` names the wrapper in errors; ``extra``: the owner's own keywords (for the
        did-you-mean hint of a misspelt one). An unknown keyword raises ``TypeError`` as
        Python does for a function, naming the closest valid one.
        """
        if options is not None and not isinstance(options, FilterOptions):
            raise TypeError(f"{owner}: options must be a FilterOptions or None, got "
                            f"{describe(options)} (give a model as dynamics=...)")
        names = cls.names()
        for key in overrides:
            if key not in names:
                near = closest(key, names + tuple(extra))
                hint = f" (did you mean {near!r}?)" if near is not None else ""
                raise TypeError(f"{owner} got an unexpected keyword argument {key!r}{hint}")
        if not overrides:
            return options if options is not None else cls()
        return dataclasses.replace(options if options is not None else cls(), **dict(overrides))

    def replace(self, **changes: Any) -> FilterOptions:
        """A copy with ``changes`` applied (validated as a new object)."""
        return FilterOptions.build(self, changes, owner="FilterOptions.replace")

    def recorded(self, exclude: tuple[str, ...] = ()) -> dict[str, Any]:
        """The options as constructor keywords for ``env.spec`` (``RecordConstructorArgs``):
        plain values only (see :data:`RECORDED_OPTIONS`), but ``exclude``; a model given as a
        checkpoint path is recorded, a model object, a ``state_fn`` or barrier objects are
        not."""
        out: dict[str, Any] = {}
        for name in RECORDED_OPTIONS:
            if name in exclude:
                continue
            value = getattr(self, name)
            if name == "dynamics" and not (value is None or isinstance(value, str)):
                continue
            out[name] = list(value) if isinstance(value, tuple) else value
        return out


#: The options a wrapper's spec records (plain values that ``gym.make(env.spec)`` can pass
#: back; objects such as models, functions and barriers cannot be recorded).
RECORDED_OPTIONS: tuple[str, ...] = (
    "dynamics", "gamma", "env_zones", "margin", "robust", "sampled_data", "curvature",
    "invalid_action", "unsafe_start", "escape_deadlock", "workspace", "solver",
    "record_timing", "adapt_bounds", "allow_model_mismatch", "action_indices", "e_sdot", "e_s",
    "action_delay", "obs_noise",
)
#: The options about spatial rows (zones, walls, extra barriers, the deadlock escape around
#: zones): a layer without spatial rows (:class:`~ssp_gym.wrappers.TaskSpaceWrapper`) refuses
#: them as keywords.
SPATIAL_OPTIONS: tuple[str, ...] = ("barriers", "env_zones", "margin", "workspace",
                                    "escape_deadlock")


def check_action_delay(value: Any) -> int | None:
    """``"auto"`` -> ``None`` (estimate), an int in ``0 .. MAX_DELAY`` -> itself (strict types:
    :mod:`ssp_gym.validation`)."""
    if isinstance(value, str):
        check_choice("action_delay", value, ("auto",))
        return None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"action_delay must be 'auto' or an integer number of control steps "
                        f"0..{MAX_DELAY}, got {describe(value)}")
    return check_int("action_delay", value, low=0, high=MAX_DELAY,
                     why="the identification considers delays of 0..3 control steps")


def check_obs_noise(value: Any) -> float | None:
    """``None`` (estimate) or a finite, non-negative standard deviation in metres."""
    if value is None:
        return None
    if isinstance(value, (bool, np.bool_, str)):
        raise TypeError(f"obs_noise must be None or a number of metres, got {describe(value)}")
    return check_real("obs_noise", value, low=0.0, why="a noise level (metres) is non-negative")
