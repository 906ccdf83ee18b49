"""The behavioural barrier as a safety layer: keep the agent near the demonstrations.

:class:`TaskSpaceWrapper` is a :class:`~ssp_gym.wrappers.layer.SafetyLayer` (see
:mod:`ssp_gym.wrappers.layer` for how layers stack into one joint QP) whose barrier is
:class:`~ssp_gym.safety.TaskSpaceBarrier` over the demonstration states.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, TaskSpaceBarrier
from ssp_gym.wrappers.layer import SafetyLayer, env_id_of
from ssp_gym.wrappers.plant import Plant, StateFn

__all__ = ["DEFAULT_DEMOS", "TaskSpaceWrapper", "default_demonstrations"]

#: Scripted demonstrations collected for the default behavioural barrier.
DEFAULT_DEMOS = 20


def default_demonstrations(env_id: str | None) -> str:
    """The Minari dataset id of ``env_id``'s scripted demonstrations (zone-free, as the paper's
    base policies are), collected with :data:`DEFAULT_DEMOS` episodes if it does not exist."""
    if env_id is None:
        raise ValueError("TaskSpaceWrapper needs demonstrations=... for an env without a "
                         "registered id (no scripted demonstrations to collect)")
    from ssp_gym.data import collect_demonstrations, default_dataset_id
    from ssp_gym.data.minari_io import dataset_exists

    dataset_id = default_dataset_id(env_id)
    if not dataset_exists(dataset_id):
        collect_demonstrations(env_id, DEFAULT_DEMOS, dataset_id=dataset_id, exist_ok=True)
    return dataset_id


class TaskSpaceWrapper(SafetyLayer, RecordConstructorArgs):
    """Keep the agent near the demonstration states (the behavioural barrier).

    ``b_T(s) = d^2 - ||W (s - s_min)||^2`` with ``s_min`` the nearest demonstration state (see
    :class:`~ssp_gym.safety.TaskSpaceBarrier`). Alone it filters with this barrier only; stacked
    with :class:`SafetyFilterWrapper` (either order) both are solved in one QP, the behavioural
    rows relaxed before any spatial row when the QP is infeasible.

    Args:
        env: the env to filter.
        demonstrations: demonstration states ``(M, n)`` in the model's state coordinates, or
            anything with an ``observations`` array per episode (a list of
            :class:`ssp_gym.data.Episode` s), or a Minari dataset id; states are read with
            the model's ``state_fn``. Default (``None``): the task's scripted demonstrations,
            the dataset :func:`ssp_gym.data.default_dataset_id` of the env's id (collected once
            with :data:`DEFAULT_DEMOS` episodes when it is not in Minari's store, then reused).
        radius: ``d`` in scaled units (the paper: 0.5).
        scale: ``W`` per state dimension. Default: 1/(0.01 m) for positions and 1/(0.1 rad)
            for angles on the 6-D pose, so ``d = 0.5`` means about 5 mm or 0.05 rad.
        dynamics, gamma, state_fn, action_indices, e_sdot, e_s, robust, sampled_data,
        invalid_action, record_timing, adapt_bounds, allow_model_mismatch: as for
            :class:`SafetyFilterWrapper`.
    """

    model_kind = "full"

    def __init__(
        self,
        env: gym.Env,
        demonstrations: Any = None,
        radius: float = 0.5,
        scale: Sequence[float] | np.ndarray | None = None,
        dynamics: Any = None,
        gamma: float = 10.0,
        *,
        state_fn: StateFn | None = None,
        action_indices: Sequence[int] | None = None,
        e_sdot: Sequence[float] | np.ndarray | None = None,
        e_s: Sequence[float] | np.ndarray | None = None,
        robust: bool = True,
        sampled_data: str = "convex",
        invalid_action: str = "raise",
        record_timing: bool = False,
        adapt_bounds: bool = True,
        allow_model_mismatch: bool = False,
    ) -> None:
        RecordConstructorArgs.__init__(
            self, demonstrations=demonstrations if isinstance(demonstrations, str) else None,
            radius=radius, gamma=gamma, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action, record_timing=record_timing,
            adapt_bounds=adapt_bounds, allow_model_mismatch=allow_model_mismatch,
        )
        SafetyLayer.__init__(
            self, env, dynamics, gamma=gamma, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action, escape_deadlock=False, record_timing=record_timing,
            adapt_bounds=adapt_bounds, allow_model_mismatch=allow_model_mismatch,
        )
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.demonstrations = demonstrations
        self.scale = None if scale is None else np.asarray(scale, dtype=np.float64)
        self._barrier: TaskSpaceBarrier | None = None

    def _demo_states(self, state_fn: StateFn) -> np.ndarray:
        demos = self.demonstrations
        if demos is None:
            demos = default_demonstrations(env_id_of(self.env))
        if isinstance(demos, str):
            from ssp_gym.data import load_episodes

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

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        if self._barrier is None:
            states = self._demo_states(plant.state_fn)
            n = plant.n_state
            if states.shape[1] != n:
                raise ValueError(
                    f"demonstration states have {states.shape[1]} entries but the model state "
                    f"has {n}"
                )
            scale = self.scale
            if scale is None:
                scale = np.where(np.arange(n) < 3, 100.0, 10.0)
            self._barrier = TaskSpaceBarrier(
                states, self.radius, scale=scale, state_indices=tuple(range(n))
            )
        return [self._barrier]
