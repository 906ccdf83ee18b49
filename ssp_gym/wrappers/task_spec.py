"""What the behavioural barrier is built from, for the per-env and the vector filter alike.

A :class:`TaskSpec` (demonstrations, radius ``d``, scale ``W``, frame) builds the paper's tube
``b_T = d^2 - ||W (s - s_min)||^2`` on a plant's state: :class:`~ssp_gym.safety.TaskSpaceBarrier`
in world coordinates (``frame="absolute"``) or :class:`~ssp_gym.safety.TaskFrameBarrier`
measured from the task's anchor per phase (``frame="task"``, the default; see
:mod:`ssp_gym.wrappers.task_space` and :mod:`ssp_gym.envs.behaviour`).
:class:`~ssp_gym.wrappers.TaskSpaceWrapper` and :class:`~ssp_gym.wrappers.VectorSafetyFilter`
(``task_space=``) both build their row with :meth:`TaskSpec.build`, so both filter with the
same tube, and both add :meth:`TaskSpec.domain`: the rows that keep the full-pose model the
tube brings off the env's yaw clip (:func:`~ssp_gym.wrappers.zones.domain_barriers`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from types import SimpleNamespace
from typing import Any

import numpy as np

from ssp_gym.data import collect_demonstrations, default_dataset_id, load_episodes
from ssp_gym.data.minari_io import dataset_exists
from ssp_gym.safety import Barrier, BehaviourFrameEnv, TaskFrameBarrier, TaskSpaceBarrier
from ssp_gym.validation import check_bool, check_choice, check_real, describe
from ssp_gym.wrappers.plant import Plant, StateFn
from ssp_gym.wrappers.zones import domain_barriers

__all__ = ["ANGLE_SCALE", "DEFAULT_DEMOS", "DEFAULT_RADIUS", "FRAMES", "POSITION_SCALE",
           "TaskSpec", "check_frame_source", "default_demonstrations"]

#: Scripted demonstrations collected for the default behavioural barrier (the paper's 100).
DEFAULT_DEMOS = 100
#: The frames the tube can be measured in (:mod:`ssp_gym.wrappers.task_space`).
FRAMES = ("task", "absolute")
#: Default scale ``W``: per metre on positions, per radian on angles (1 scaled unit = 10 mm or
#: 0.1 rad).
POSITION_SCALE = 100.0
ANGLE_SCALE = 10.0
#: Default tube radius ``d`` in those units (20 mm or 0.2 rad). The paper's ``d = 0.5`` is in a
#: scaling it does not state; here the tube must leave room for a detour around a no-go zone
#: lying across the demonstrations' route (the default zones' radii reach 20 mm), which the
#: zone-free demonstrations never made. ``benchmarks/tube_transfer.py`` measures smaller radii.
DEFAULT_RADIUS = 2.0


def default_demonstrations(env_id: str | None) -> str:
    """The Minari dataset id of ``env_id``'s :data:`DEFAULT_DEMOS` scripted demonstrations
    (zone-free, as the paper's base policies are; reset seeds ``0 .. DEFAULT_DEMOS - 1``),
    ``ssp/<task>/expert100-v0``, collected into Minari's store if it is not there, then reused
    (the benchmark's behavioural barrier of 100 demonstrations reads the same dataset)."""
    if env_id is None:
        raise ValueError("TaskSpaceWrapper needs demonstrations=... for an env without a "
                         "registered id (no scripted demonstrations to collect)")
    dataset_id = default_dataset_id(env_id, behaviour=f"expert{DEFAULT_DEMOS}")
    if not dataset_exists(dataset_id):
        collect_demonstrations(env_id, DEFAULT_DEMOS, seed=0, dataset_id=dataset_id,
                               exist_ok=True)
    return dataset_id


def check_frame_source(env: Any) -> BehaviourFrameEnv:
    """``env`` (an unwrapped env) as the source of behaviour frames ``frame="task"`` reads;
    ``ValueError`` naming the fix when it publishes none."""
    if not isinstance(env, BehaviourFrameEnv) or not env.behaviour_phases:
        raise ValueError(
            f"frame='task' needs an env that says what its task is about per observation: "
            f"{type(env).__name__} has no behaviour_frame(obs) / behaviour_phases, or no phases "
            "(ssp_gym.safety.BehaviourFrameEnv); use frame='absolute'")
    return env


@dataclass(frozen=True, eq=False)
class TaskSpec:
    """What the behavioural barrier ``b_T(s) = d^2 - ||W (s - s_min)||^2`` is built from.

    Attributes:
        demonstrations: a Minari dataset id, or a sequence of episodes:
            :class:`ssp_gym.data.Episode` s (as :func:`ssp_gym.data.load_episodes` reads them,
            with their ``desired_goals``) or goal-dict observation batches (``{"observation":
            (T, d), "desired_goal": (T, g)}``); with ``frame="absolute"`` also demonstration
            states ``(M, n)`` in the model's state coordinates, or anything with an
            ``observations`` array per episode. States are read with the model's ``state_fn``.
            Default (``None``): the task's :data:`DEFAULT_DEMOS` scripted demonstrations,
            :func:`default_demonstrations` (collected once into Minari's store, then reused).
        radius: ``d`` in scaled units; default :data:`DEFAULT_RADIUS` (20 mm or 0.2 rad).
        scale: ``W`` per state dimension (or a matrix). Default: 1/(0.01 m) for positions and
            1/(0.1 rad) for angles on the 6-D pose (1 scaled unit = 10 mm or 0.1 rad).
        frame: ``"task"`` (default) or ``"absolute"`` (:data:`FRAMES`). ``"task"`` needs an
            env with ``behaviour_frame(obs)`` and ``behaviour_phases``
            (:class:`ssp_gym.safety.BehaviourFrameEnv`, every single-arm SSP env) and a model
            whose state is a selection of the tool pose (its ``state_indices``; the shipped
            models' are).
        domain_rows: with the tube, the two spatial rows that keep a model predicting the yaw
            one full yaw step inside the env's yaw clip (:meth:`domain`); ``False`` only for
            ablations (the filter may then lead the tool onto the clip, where the model's
            error bounds do not hold).
    """

    demonstrations: Any = None
    radius: float = DEFAULT_RADIUS
    scale: np.ndarray | None = field(default=None)
    frame: str = "task"
    domain_rows: bool = True

    def __post_init__(self) -> None:
        put = object.__setattr__  # frozen: the checks store the converted values
        put(self, "radius", check_real("radius", self.radius, low=0.0, low_open=True))
        put(self, "frame", check_choice("frame", self.frame, FRAMES))
        put(self, "domain_rows", check_bool("domain_rows", self.domain_rows))
        if self.scale is not None:
            w = np.asarray(self.scale, dtype=np.float64)
            if w.ndim not in (1, 2) or not np.all(np.isfinite(w)):
                raise ValueError(f"scale must be a finite vector or matrix, got {self.scale!r}")
            put(self, "scale", w)

    @classmethod
    def of(cls, value: TaskSpec | Mapping[str, Any] | bool) -> TaskSpec:
        """A spec from a spec, a dict of its fields, or ``True`` (the defaults)."""
        if isinstance(value, TaskSpec):
            return value
        if value is True:
            return cls()
        if isinstance(value, Mapping):
            unknown = set(value) - {"demonstrations", "radius", "scale", "frame",
                                    "domain_rows"}
            if unknown:
                raise TypeError(f"task_space has no fields {sorted(unknown)}; it takes "
                                "demonstrations, radius, scale, frame and domain_rows")
            return cls(**value)
        raise TypeError("task_space must be a TaskSpec, a dict of its fields or True, got "
                        f"{describe(value)}")

    # ------------------------------------------------------------------ the barrier
    def build(self, plant: Plant, env_id: str | None,
              source: BehaviourFrameEnv | None = None) -> tuple[Barrier, np.ndarray | None]:
        """The tube on ``plant``'s state, and (``frame="task"``) which anchor entry each model
        state entry is (``None`` in the absolute frame). ``source`` reads the demonstrations'
        frames (needed for ``frame="task"``).

        Raises:
            ValueError: demonstrations without what the frame reads, of the wrong width, empty,
                or missing a phase of the task.
        """
        n = plant.n_state
        scale = self.scale
        if scale is None:
            scale = np.where(np.arange(n) < 3, POSITION_SCALE, ANGLE_SCALE)
        demos = self._episodes(env_id)
        if self.frame == "absolute":
            states = _absolute_states(demos, plant.state_fn)
            _check_width(states, n)
            return TaskSpaceBarrier(states, self.radius, scale=scale,
                                    state_indices=tuple(range(n))), None
        if source is None:
            raise ValueError("frame='task' needs the env's behaviour frames (source=)")
        entries = _anchor_map(plant)
        rel, phases = _framed_states(demos, plant, source, entries)
        _check_width(rel, n)
        names = tuple(source.behaviour_phases)
        missing = sorted(set(range(len(names))) - set(np.unique(phases).tolist()))
        if missing:
            raise ValueError(
                f"no demonstration state is in phase {[names[p] for p in missing]} of the "
                f"task's {list(names)}: the tube has nothing to keep the tool near there; give "
                "demonstrations that go through every phase")
        barrier = TaskFrameBarrier(rel, phases, self.radius, scale=scale,
                                   state_indices=tuple(range(n)), phase_names=names)
        return barrier, entries

    def domain(self, contract: Any, plant: Plant) -> list[Barrier]:
        """The rows that keep ``plant``'s model inside its domain with respect to the env's yaw
        clip (:func:`~ssp_gym.wrappers.zones.domain_barriers`; none with ``domain_rows=False``,
        a contract that clips no yaw, or a model without the yaw in its state). ``contract``:
        the env's ``unwrapped``, or anything with its ``yaw_limit`` and ``max_yaw_step``."""
        if not self.domain_rows:
            return []
        return domain_barriers(contract, plant.state_layout)

    @staticmethod
    def yaw_clip_of(values: Sequence[tuple[Any, Any]]) -> Any:
        """A contract for :meth:`domain` from each sub-env's ``(yaw_limit, max_yaw_step)``
        (``None``: the sub-envs clip no yaw).

        Raises:
            ValueError: sub-envs with different yaw clips (one set of rows serves them all).
        """
        if not values:
            return None
        if any(v != values[0] for v in values):
            raise ValueError(f"the sub-envs clip the yaw differently ({list(values)}): one "
                             "model's domain rows cannot serve them all")
        return SimpleNamespace(yaw_limit=values[0][0], max_yaw_step=values[0][1])

    def _episodes(self, env_id: str | None) -> Any:
        demos = self.demonstrations
        if demos is None:
            demos = default_demonstrations(env_id)
            episodes = load_episodes(demos)
            if len(episodes) != DEFAULT_DEMOS:
                raise ValueError(
                    f"dataset {demos!r} holds {len(episodes)} episodes, not {DEFAULT_DEMOS}: "
                    "delete it from the Minari store and it is collected again")
            return episodes
        if isinstance(demos, str):
            return load_episodes(demos)
        return demos


def _absolute_states(demos: Any, state_fn: StateFn) -> np.ndarray:
    if isinstance(demos, np.ndarray):
        states = np.asarray(demos, dtype=np.float64)
    else:
        chunks = []
        for ep in demos:
            obs = ep if isinstance(ep, dict) else getattr(ep, "observations", ep)
            chunks.append(np.asarray(state_fn(obs), dtype=np.float64))
        if not chunks:
            raise ValueError("demonstrations is empty: give at least one episode or state")
        states = np.concatenate(chunks, axis=0)
    if states.ndim != 2 or states.shape[0] == 0:
        raise ValueError(f"demonstration states must be (M, n) with M >= 1, got {states.shape}")
    return states


def _framed_states(demos: Any, plant: Plant, source: BehaviourFrameEnv,
                   entries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Demonstration states relative to their anchors ``(M, n)`` and their phases."""
    if isinstance(demos, np.ndarray):
        raise ValueError(
            "frame='task' needs the demonstrations' observations (a Minari dataset id, "
            "Episodes or goal-dict batches) to read each state's anchor and phase, not "
            "bare states; pass frame='absolute' to use states")
    rel, phases = [], []
    for i, ep in enumerate(demos):
        if isinstance(ep, dict):
            obs = ep
        elif hasattr(ep, "goal_observations"):
            obs = ep.goal_observations()
        else:
            raise ValueError(
                f"demonstration {i} is a {type(ep).__name__}: frame='task' needs "
                "ssp_gym.data.Episode s with desired_goals or goal-dict batches")
        states = np.asarray(plant.state_fn(obs), dtype=np.float64)
        anchor, phase = source.behaviour_frame(obs)
        anchor = np.asarray(anchor, dtype=np.float64)
        if anchor.ndim and entries.max() >= anchor.shape[-1]:
            raise ValueError(
                f"frame='task' needs a model state within the anchor's {anchor.shape[-1]} "
                f"entries (the tool pose); this model reads observation entries "
                f"{entries.tolist()}: use frame='absolute'")
        if states.ndim != 2 or anchor.shape[:-1] != states.shape[:1]:
            raise ValueError(
                f"demonstration {i}: {states.shape[0] if states.ndim else 0} states but "
                f"frames of shape {anchor.shape}; give one goal-dict row per state")
        rel.append(states - anchor[:, entries])
        phases.append(np.asarray(phase, dtype=np.int64).reshape(-1))
    if not rel:
        raise ValueError("demonstrations is empty: give at least one episode")
    return np.concatenate(rel, axis=0), np.concatenate(phases)


def _anchor_map(plant: Plant) -> np.ndarray:
    """Which observation entry (an entry of the anchor, the tool pose) each model state entry
    is: the model's ``state_indices``."""
    entries = getattr(plant.model, "state_indices", None)
    if entries is None or not plant.batch_state:
        raise ValueError(
            "frame='task' measures the model state from the task's anchor through the model's "
            "state_indices (a selection of the tool pose); this model / state_fn has none: use "
            "frame='absolute'")
    return np.asarray(entries, dtype=int)


def _check_width(states: np.ndarray, n: int) -> None:
    if states.shape[1] != n:
        raise ValueError(
            f"demonstration states have {states.shape[1]} entries but the model state has {n}")
