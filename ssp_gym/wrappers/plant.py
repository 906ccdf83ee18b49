"""One resolution of what a safety layer filters with: model, bounds, state reader, action map.

Every safety component (:class:`~ssp_gym.wrappers.SafetyFilterWrapper`,
:class:`~ssp_gym.wrappers.TaskSpaceWrapper`, :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper`
and :class:`~ssp_gym.wrappers.VectorSafetyFilter`) turns its arguments into a :class:`Plant`
with :func:`resolve_plant`, so the rules below are written once:

* ``dynamics=None``: the env's shipped model (:func:`ssp_gym.dynamics.pretrained`), the
  position-only one for spatial barriers, the full-pose one for the behavioural barrier, and
  for a group with both a :class:`~ssp_gym.wrappers.composite.CompositeControlAffine` of the
  two (as in the paper); a path: a checkpoint; anything else: a model object. A group with
  both may also be given its pair, ``dynamics=(full_pose, position_only)`` (models or paths),
  combined the same way.
* A :class:`~ssp_gym.dynamics.ControlAffineODE` is checked against the env's spaces and id and
  evaluated through its numpy fast path; it carries its state selection, action selection,
  error bounds and control period. Any other :class:`~ssp_gym.safety.ControlAffine` needs
  ``state_fn`` and ``action_indices``.
* Explicit ``state_fn``, ``action_indices``, ``e_sdot``, ``e_s`` override what the model gives.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from ssp_gym.safety import ControlAffine
from ssp_gym.wrappers.composite import CompositeControlAffine

__all__ = ["Plant", "StateFn", "bound_array", "load_model", "resolve_plant", "MODEL_KINDS"]

StateFn = Callable[[Any], np.ndarray]

#: Which shipped model a safety group needs: for spatial rows only, behavioural rows only, both.
MODEL_KINDS = ("position", "full", "joint")


@dataclass(frozen=True)
class Plant:
    """The model a filter uses and how it maps onto the env.

    Attributes:
        model: the :class:`~ssp_gym.safety.ControlAffine` the filter evaluates (numpy).
        source: the model as given or loaded (e.g. the :class:`~ssp_gym.dynamics.
            ControlAffineODE`), for checks and for its metadata.
        state_fn: observation -> model state ``(n,)``.
        batch_state: whether ``state_fn`` also takes a batch of observations (a model's own
            ``select_state`` does), so a vector filter reads all states in one call.
        action_indices: the env action entries the model's action is (the rest pass through).
        e_sdot, e_s: the model's error bounds per state dimension (``None``: none known).
        dt: the control period the model integrates over (seconds).
        mismatch: how the task/plant the model was fitted on differs from the env's (empty:
            they match, or the model records none and is a hand-written one).
        state_layout: the observation entry of each model state entry when the state is the
            model's own selection (its ``state_indices``); ``None`` when a ``state_fn`` was
            given or the model does not say (then no row can be tied to an observation entry,
            e.g. :func:`~ssp_gym.wrappers.zones.domain_barriers` gives none).
        arm_blocks: several arms (:mod:`ssp_gym.wrappers.multi_arm`): each arm's tip entries
            of the state, which are also its entries of the model's action (the deadlock
            escape steers one arm); ``None``: one arm.
    """

    model: ControlAffine
    source: Any
    state_fn: StateFn
    batch_state: bool
    action_indices: np.ndarray
    e_sdot: np.ndarray | None
    e_s: np.ndarray | None
    dt: float
    mismatch: tuple[str, ...] = ()
    state_layout: tuple[int, ...] | None = None
    arm_blocks: tuple[slice, ...] | None = None

    @property
    def n_state(self) -> int:
        """The model's state dimension."""
        return int(self.model.n_state)

    def state(self, obs: Any) -> np.ndarray:
        """The model state of one observation, its shape checked."""
        s = np.asarray(self.state_fn(obs), dtype=np.float64)
        if s.shape != (self.model.n_state,):
            raise ValueError(
                f"state_fn returned shape {s.shape}; the model's state is ({self.model.n_state},)"
            )
        return s


def load_model(dynamics: Any, env_id: str | None, position_only: bool = False) -> Any:
    """``None`` -> the shipped model of ``env_id`` (full pose, or position only); a path -> a
    loaded checkpoint; anything else is returned as it is."""
    if dynamics is None:
        if env_id is None:
            raise ValueError(
                "no dynamics model given and the env has no registered id to find a shipped "
                "model for; pass dynamics=<ControlAffineODE or ControlAffine model>"
            )
        # (here, not at the top: start-up time, torch, tqdm load on first use)
        from ssp_gym.dynamics import pretrained

        return pretrained(env_id, position_only=position_only)
    if isinstance(dynamics, str):
        # (start-up time, as above)
        from ssp_gym.dynamics import ControlAffineODE

        return ControlAffineODE.load(dynamics)
    return dynamics


def _fast(model: Any) -> Any:
    """The numpy route of a Neural ODE (it has ``numpy()`` and ``save()``), else the model."""
    return model.numpy() if hasattr(model, "numpy") and hasattr(model, "save") else model


def _bounds(model: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    bounds = getattr(model, "bounds", None)
    if bounds is None:
        return None, None
    return np.asarray(bounds.e_sdot, dtype=np.float64), np.asarray(bounds.e_s, dtype=np.float64)


def _check(model: Any, env_id: str | None, observation_space: gym.Space,
           action_space: gym.Space) -> None:
    check = getattr(model, "check_spaces", None)
    if check is not None:
        check(env_id, observation_space, action_space)


def _mismatch(models: Sequence[Any], env_id: str | None,
              env_plant: dict[str, Any] | None) -> list[str]:
    """What differs between the task/plant the models record and the env's (models that carry
    no records at all, e.g. a hand-written ``ControlAffine``, are the user's to vouch for)."""
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    from ssp_gym.dynamics.compat import plant_mismatch

    out: list[str] = []
    for model in models:
        if not (hasattr(model, "plant") and hasattr(model, "env_id")):
            continue
        for line in plant_mismatch(model.env_id, model.plant, env_id, env_plant):
            if line not in out:
                out.append(line)
    return out


def resolve_plant(
    *,
    env_id: str | None,
    observation_space: gym.Space,
    action_space: gym.Space,
    control_dt: float | None,
    kind: Literal["position", "full", "joint"] = "position",
    dynamics: Any = None,
    state_fn: StateFn | None = None,
    action_indices: Sequence[int] | np.ndarray | None = None,
    e_sdot: Sequence[float] | np.ndarray | None = None,
    e_s: Sequence[float] | np.ndarray | None = None,
    env_plant: dict[str, Any] | None = None,
    allow_model_mismatch: bool = False,
) -> Plant:
    """The :class:`Plant` for an env (its id, single observation/action spaces and control
    period) and the user's arguments (module docstring).

    Args:
        env_id: the env's registered id (finds and checks shipped models), or ``None``.
        observation_space, action_space: one env's spaces (not a vector env's batched ones).
        control_dt: the env's control period, used when the model carries none.
        kind: which shipped model to use when ``dynamics`` is ``None`` (:data:`MODEL_KINDS`).
        dynamics, state_fn, action_indices, e_sdot, e_s: as the wrappers take them.
        env_plant: the env's ``plant_config()`` (``None``: not known, not checked).
        allow_model_mismatch: accept a model fitted on another task or plant (the differences
            are then in :attr:`Plant.mismatch`, for the caller to warn about and adapt to).

    Raises:
        ValueError: a model that does not fit the env's spaces; one fitted on another task or
            plant (naming every difference) unless ``allow_model_mismatch``; missing
            ``state_fn`` / ``action_indices`` for a model that carries none.
    """
    if kind not in MODEL_KINDS:
        raise ValueError(f"kind must be one of {MODEL_KINDS}, got {kind!r}")
    if not isinstance(action_space, gym.spaces.Box) or len(action_space.shape) != 1:
        raise ValueError(f"the env's action space must be a 1-D Box, got {action_space}")
    if isinstance(dynamics, (tuple, list)):
        if kind != "joint" or len(dynamics) != 2:
            raise ValueError(
                "dynamics=(full_pose, position_only) is for a group with both spatial and "
                f"behavioural barriers (SafetyFilterWrapper over TaskSpaceWrapper); got "
                f"{len(dynamics)} models for a {kind!r} group: give it one model")
        source = load_model(dynamics[0], env_id, position_only=False)
        models = [source, load_model(dynamics[1], env_id, position_only=True)]
        if not all(hasattr(m, "numpy") and hasattr(m, "state_indices") for m in models):
            raise ValueError("dynamics=(full_pose, position_only) takes two ControlAffineODE "
                             "models or checkpoint paths (they carry their state selections)")
    elif dynamics is not None or kind != "joint":
        source = load_model(dynamics, env_id, position_only=kind == "position")
        models = [source]
    else:
        source = load_model(None, env_id, position_only=False)
        models = [source, load_model(None, env_id, position_only=True)]
    mismatch = _mismatch(models, env_id, env_plant)
    for m in models:
        try:
            _check(m, env_id, observation_space, action_space)
        except ValueError as exc:  # cannot work at all; say what else differs, too
            raise ValueError(
                f"{exc}" + (f" (and the model was fitted on another env: {'; '.join(mismatch)})"
                            if mismatch else "")
            ) from None
    if mismatch and not allow_model_mismatch:
        raise ValueError(
            "the dynamics model was not fitted on this env: " + "; ".join(mismatch)
            + ". Use the model made for this env (ssp_gym.dynamics.pretrained, or "
            "`ssp-gym train-dynamics` on its data), or pass allow_model_mismatch=True to filter "
            "anyway with adaptive bounds"
        )
    if len(models) == 1:
        fast = _fast(source)
        b_sdot, b_s = _bounds(source)
    else:
        fast = CompositeControlAffine(models[0].numpy(), models[1].numpy())
        b_sdot, b_s = fast.bounds_arrays()
    if not isinstance(fast, ControlAffine):
        raise ValueError(
            f"dynamics must be a ControlAffineODE or offer fg()/fg_jacobian() "
            f"(ssp_gym.safety.ControlAffine), got {type(source).__name__}"
        )
    own_select = getattr(source, "select_state", None)
    reader = state_fn or own_select
    if state_fn is None and own_select is not None:
        reader = _consecutive_reader(own_select, getattr(source, "state_indices", None))
    if reader is None:
        raise ValueError("give state_fn=<observation -> state> for a model that has no "
                         "select_state()")
    idx = action_indices if action_indices is not None else getattr(fast, "action_indices", None)
    if idx is None:
        raise ValueError("give action_indices=<env action entries the model's action is>")
    idx = np.asarray(idx, dtype=int)
    width = action_space.shape[0]
    if (idx.ndim != 1 or idx.size != fast.n_action or np.any(idx < 0)
            or np.any(idx >= width)):
        raise ValueError(
            f"action_indices {idx.tolist()} must pick {fast.n_action} entries of the env's "
            f"{width}-D action"
        )
    if np.unique(idx).size != idx.size:
        raise ValueError(
            f"action_indices {idx.tolist()} repeats an entry: each model action must drive its "
            "own env action entry"
        )
    dt = getattr(fast, "control_dt", None)
    if dt is None:
        dt = control_dt if control_dt is not None else 0.0
    e_sdot = b_sdot if e_sdot is None else e_sdot
    e_s = b_s if e_s is None else e_s
    return Plant(
        model=fast,
        source=source,
        state_fn=reader,
        batch_state=state_fn is None and own_select is not None,
        action_indices=idx,
        e_sdot=None if e_sdot is None else bound_array("e_sdot", e_sdot, fast.n_state),
        e_s=None if e_s is None else bound_array("e_s", e_s, fast.n_state),
        dt=float(dt),
        mismatch=tuple(mismatch),
        state_layout=_state_layout(fast, source, state_fn),
    )


def _state_layout(fast: Any, source: Any, state_fn: StateFn | None) -> tuple[int, ...] | None:
    """:attr:`Plant.state_layout`: the model's ``state_indices`` when it reads the state itself."""
    if state_fn is not None:
        return None
    idx = getattr(fast, "state_indices", None)
    if idx is None:
        idx = getattr(source, "state_indices", None)
    if idx is None:
        return None
    layout = tuple(int(i) for i in idx)
    return layout if len(layout) == int(fast.n_state) else None


class _SliceReader:
    """A model's ``select_state`` for consecutive ``state_indices``, read as a slice of the
    goal dict's ``observation`` (the same values, without building an index list per call);
    anything else goes to ``select_state`` itself."""

    def __init__(self, select: StateFn, start: int, stop: int) -> None:
        self.select = select
        self.slice = slice(start, stop)

    def __call__(self, obs: Any) -> np.ndarray:
        if type(obs) is dict:
            vec = obs["observation"]
            if type(vec) is np.ndarray:
                return vec[..., self.slice].astype(np.float64)  # a copy, as the index was
        return self.select(obs)


def _consecutive_reader(select: StateFn, indices: Any) -> StateFn:
    """:class:`_SliceReader` when ``indices`` are consecutive, else ``select``."""
    if indices is None:
        return select
    idx = np.asarray(indices)
    if idx.ndim != 1 or idx.size == 0 or np.any(np.diff(idx) != 1) or idx[0] < 0:
        return select
    return _SliceReader(select, int(idx[0]), int(idx[-1]) + 1)


def bound_array(name: str, value: Any, n: int) -> np.ndarray:
    """An error bound ``value`` as ``n`` finite non-negative floats (``ValueError`` naming
    ``name`` otherwise)."""
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.size != n:
        raise ValueError(f"{name} must have {n} entries (the model's state), got {arr.size}")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be finite and non-negative, got {arr.tolist()}")
    return arr
