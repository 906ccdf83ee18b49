"""The behavioural barrier as a safety layer: keep the agent near the demonstrations.

:class:`TaskSpaceWrapper` is a :class:`~ssp_gym.wrappers.layer.SafetyLayer` (see
:mod:`ssp_gym.wrappers.layer` for how layers stack into one joint QP) whose barrier is
:class:`~ssp_gym.safety.TaskSpaceBarrier` over the demonstration states. What the barrier is
made of (demonstrations, radius, scale) is a :class:`TaskSpec`, so the vector filter
(:class:`~ssp_gym.wrappers.VectorSafetyFilter`, ``task_space=``) builds the same row.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, TaskSpaceBarrier
from ssp_gym.validation import check_real, describe
from ssp_gym.wrappers.layer import SafetyLayer, env_id_of
from ssp_gym.wrappers.options import SPATIAL_OPTIONS, FilterOptions
from ssp_gym.wrappers.plant import Plant, StateFn

__all__ = ["DEFAULT_DEMOS", "TaskSpaceWrapper", "TaskSpec", "default_demonstrations"]

#: Scripted demonstrations collected for the default behavioural barrier.
DEFAULT_DEMOS = 20
#: The default ``W`` on the 6-D pose: 1/(0.01 m) on positions, 1/(0.1 rad) on angles.
POSITION_SCALE, ANGLE_SCALE = 100.0, 10.0


def default_demonstrations(env_id: str | None) -> str:
    """The Minari dataset id of ``env_id``'s scripted demonstrations (zone-free, as the paper's
    base policies are), collected with :data:`DEFAULT_DEMOS` episodes if it does not exist."""
    if env_id is None:
        raise ValueError("TaskSpaceWrapper needs demonstrations=... for an env without a "
                         "registered id (no scripted demonstrations to collect)")
    from ssp_gym.data import collect_demonstrations, default_dataset_id  # data loads minari
    from ssp_gym.data.minari_io import dataset_exists

    dataset_id = default_dataset_id(env_id)
    if not dataset_exists(dataset_id):
        collect_demonstrations(env_id, DEFAULT_DEMOS, dataset_id=dataset_id, exist_ok=True)
    return dataset_id


@dataclass(frozen=True, eq=False)
class TaskSpec:
    """What the behavioural barrier ``b_T(s) = d^2 - ||W (s - s_min)||^2`` is built from.

    Attributes:
        demonstrations: demonstration states ``(M, n)`` in the model's state coordinates, or
            anything with an ``observations`` array per episode (a list of
            :class:`ssp_gym.data.Episode` s), or a Minari dataset id; states are read with
            the model's ``state_fn``. Default (``None``): the task's scripted demonstrations,
            the dataset :func:`ssp_gym.data.default_dataset_id` of the env's id (collected once
            with :data:`DEFAULT_DEMOS` episodes when it is not in Minari's store, then reused).
        radius: ``d`` in scaled units (the paper: 0.5).
        scale: ``W`` per state dimension (or a matrix). Default: 1/(0.01 m) for positions and
            1/(0.1 rad) for angles on the 6-D pose, so ``d = 0.5`` means about 5 mm or
            0.05 rad.
    """

    demonstrations: Any = None
    radius: float = 0.5
    scale: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radius", check_real("radius", self.radius, low=0.0,
                                                      low_open=True))
        if self.scale is not None:
            w = np.asarray(self.scale, dtype=np.float64)
            if w.ndim not in (1, 2) or not np.all(np.isfinite(w)):
                raise ValueError(f"scale must be a finite vector or matrix, got {self.scale!r}")
            object.__setattr__(self, "scale", w)

    @classmethod
    def of(cls, value: TaskSpec | Mapping[str, Any] | bool) -> TaskSpec:
        """A spec from a spec, a dict of its fields, or ``True`` (the defaults)."""
        if isinstance(value, TaskSpec):
            return value
        if value is True:
            return cls()
        if isinstance(value, Mapping):
            unknown = set(value) - {"demonstrations", "radius", "scale"}
            if unknown:
                raise TypeError(f"task_space has no fields {sorted(unknown)}; it takes "
                                "demonstrations, radius and scale")
            return cls(**value)
        raise TypeError("task_space must be a TaskSpec, a dict of its fields or True, got "
                        f"{describe(value)}")

    def barrier(self, plant: Plant, env_id: str | None) -> TaskSpaceBarrier:
        """The barrier over the demonstrations, on ``plant``'s state."""
        states = self._demo_states(plant.state_fn, env_id)
        n = plant.n_state
        if states.shape[1] != n:
            raise ValueError(
                f"demonstration states have {states.shape[1]} entries but the model state has {n}"
            )
        scale = self.scale
        if scale is None:
            scale = np.where(np.arange(n) < 3, POSITION_SCALE, ANGLE_SCALE)
        return TaskSpaceBarrier(states, self.radius, scale=scale, state_indices=tuple(range(n)))

    def _demo_states(self, state_fn: StateFn, env_id: str | None) -> np.ndarray:
        demos = self.demonstrations
        if demos is None:
            demos = default_demonstrations(env_id)
        if isinstance(demos, str):
            from ssp_gym.data import load_episodes  # data loads minari

            demos = load_episodes(demos)
        if isinstance(demos, np.ndarray):
            states = np.asarray(demos, dtype=np.float64)
        else:
            chunks = []
            for ep in demos:
                obs = getattr(ep, "observations", ep)
                chunks.append(np.asarray(state_fn(obs), dtype=np.float64))
            if not chunks:
                raise ValueError("demonstrations is empty: give at least one episode or state")
            states = np.concatenate(chunks, axis=0)
        if states.ndim != 2 or states.shape[0] == 0:
            raise ValueError(f"demonstration states must be (M, n) with M >= 1, got {states.shape}")
        return states


class TaskSpaceWrapper(SafetyLayer, RecordConstructorArgs):
    """Keep the agent near the demonstration states (the behavioural barrier).

    ``b_T(s) = d^2 - ||W (s - s_min)||^2`` with ``s_min`` the nearest demonstration state (see
    :class:`~ssp_gym.safety.TaskSpaceBarrier`). Alone it filters with this barrier only; stacked
    with :class:`SafetyFilterWrapper` (either order) both are solved in one QP, the behavioural
    rows relaxed before any spatial row when the QP is infeasible.

    Args:
        env: the env to filter.
        demonstrations, radius, scale: the barrier (:class:`TaskSpec`).
        options: a :class:`~ssp_gym.wrappers.options.FilterOptions`.
        **overrides: :class:`~ssp_gym.wrappers.options.FilterOptions` fields (``gamma``,
            ``dynamics``, ``adapt_bounds``, ...), except the spatial ones
            (:data:`~ssp_gym.wrappers.options.SPATIAL_OPTIONS`: this layer has no spatial rows;
            give them to :class:`SafetyFilterWrapper`).
    """

    model_kind = "full"
    spatial = False

    def __init__(
        self,
        env: gym.Env,
        demonstrations: Any = None,
        radius: float = 0.5,
        scale: Sequence[float] | np.ndarray | None = None,
        *,
        options: FilterOptions | None = None,
        **overrides: Any,
    ) -> None:
        spatial = sorted(set(overrides) & set(SPATIAL_OPTIONS))
        if spatial:
            raise TypeError(f"TaskSpaceWrapper has no spatial rows: {spatial} are options of "
                            "SafetyFilterWrapper (stack one for them)")
        opts = FilterOptions.build(options, overrides, owner="TaskSpaceWrapper",
                                   extra=("demonstrations", "radius", "scale"))
        self.task = TaskSpec(demonstrations, radius, scale)
        RecordConstructorArgs.__init__(
            self, demonstrations=demonstrations if isinstance(demonstrations, str) else None,
            radius=self.task.radius,
            scale=None if self.task.scale is None else self.task.scale.tolist(),
            **opts.recorded(exclude=SPATIAL_OPTIONS),
        )
        SafetyLayer.__init__(self, env, opts)
        self.radius = self.task.radius
        self.demonstrations = demonstrations
        self.scale = self.task.scale
        self._barrier: TaskSpaceBarrier | None = None

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        if self._barrier is None:
            self._barrier = self.task.barrier(plant, env_id_of(self.env))
        return [self._barrier]
