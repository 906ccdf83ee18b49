"""The behavioural barrier as a safety layer: keep the agent near the demonstrations.

:class:`TaskSpaceWrapper` is a :class:`~ssp_gym.wrappers.layer.SafetyLayer` (see
:mod:`ssp_gym.wrappers.layer` for how layers stack into one joint QP) whose barrier is the
paper's tube ``b_T = d^2 - ||W (s - s_min)||^2`` around the demonstration states, in one of two
frames (``frame=``):

* ``"task"`` (default): :class:`~ssp_gym.safety.TaskFrameBarrier`. Each demonstration state is
  stored relative to its own episode's *anchor*, per *phase*, both read from its observation
  with the env's ``behaviour_frame(obs)`` (:class:`ssp_gym.safety.BehaviourFrameEnv`; for the
  SSP tasks see :mod:`ssp_gym.envs.behaviour`): NeedleReach measures the tool from the goal;
  NeedlePick and GauzeRetrieve from the object (position and folded yaw) until it is held, then
  from the goal; PegTransfer from the block's grasp point until it is held, then from the
  block's place on the target peg. At every step the wrapper reads this episode's anchor and
  phase from the observation and the tube compares ``s - anchor`` with that phase's stored
  states, so demonstrations of other episodes cover this episode's object and goal. ``s`` is
  the model state (the tool pose) and the anchor a constant between observations, so the CBF
  rows (value and gradient wrt the tool pose) are exact within a step. A phase change switches
  the tube to the new phase's states at the step its observation shows it; a jump of ``b_T``
  below zero is then what any start outside the tube is: the behavioural row asks for a return
  at rate ``gamma`` and is relaxed (before any spatial row) when the QP cannot meet it.
* ``"absolute"``: :class:`~ssp_gym.safety.TaskSpaceBarrier` over the demonstration states in
  world coordinates (a demonstration then only covers goals near its own).

The wrapper reads each observation before any layer above it (an internal pass-through wrapper
just inside it), so in a stack the leader's QP and its post-step check always see the frame of
the observation they filter from.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, BehaviourFrameEnv, TaskFrameBarrier, TaskSpaceBarrier
from ssp_gym.validation import check_choice
from ssp_gym.wrappers.layer import SafetyLayer, env_id_of
from ssp_gym.wrappers.plant import Plant, StateFn

__all__ = ["DEFAULT_DEMOS", "DEFAULT_RADIUS", "FRAMES", "TaskSpaceWrapper",
           "default_demonstrations"]

#: Scripted demonstrations collected for the default behavioural barrier (the paper's 100).
DEFAULT_DEMOS = 100
#: The frames the tube can be measured in (module docstring).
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
    # function-local: minari and the data layer load only when demonstrations are needed
    from ssp_gym.data import collect_demonstrations, default_dataset_id
    from ssp_gym.data.minari_io import dataset_exists

    dataset_id = default_dataset_id(env_id, behaviour=f"expert{DEFAULT_DEMOS}")
    if not dataset_exists(dataset_id):
        collect_demonstrations(env_id, DEFAULT_DEMOS, seed=0, dataset_id=dataset_id,
                               exist_ok=True)
    return dataset_id


class _FrameReader(gym.Wrapper):
    """Passes everything through and hands each observation to its :class:`TaskSpaceWrapper`
    first (so the tube's frame is current before any layer above evaluates it). Invisible in
    the env's spec: the :class:`TaskSpaceWrapper` that made it records the arguments."""

    def __init__(self, env: gym.Env, owner: TaskSpaceWrapper) -> None:
        super().__init__(env)
        self._owner = owner

    @property
    def spec(self) -> Any:
        return self.env.spec

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._owner.observe(obs)
        return obs, info

    def step(self, action: Any):
        out = self.env.step(action)
        self._owner.observe(out[0])
        return out


class TaskSpaceWrapper(SafetyLayer, RecordConstructorArgs):
    """Keep the agent near the demonstration states (the behavioural barrier).

    ``b_T(s) = d^2 - ||W (s - s_min)||^2`` with ``s_min`` the nearest demonstration state, by
    default in the task's frame (module docstring: positions relative to the object, goal or peg
    of the current phase, phase by phase), else in world coordinates. Alone it filters with this
    barrier only; stacked with :class:`SafetyFilterWrapper` (either order) both are solved in
    one QP, the behavioural rows relaxed before any spatial row when the QP is infeasible.

    >>> import gymnasium as gym, ssp_gym
    >>> from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper
    >>> env = SafetyFilterWrapper(TaskSpaceWrapper(gym.make("SSP/NeedlePick-v0",
    ...                                                     nogo="cylinder")))
    >>> obs, info = env.reset(seed=0)  # the first call collects 100 demonstrations
    >>> obs, *_, info = env.step(env.unwrapped.oracle_action(obs))
    >>> info["safety"]["status"] in ("ok", "relaxed")
    True

    Args:
        env: the env to filter.
        demonstrations: a Minari dataset id, or a sequence of episodes: :class:`ssp_gym.data.
            Episode` s (as :func:`ssp_gym.data.load_episodes` reads them, with their
            ``desired_goals``) or goal-dict observation batches (``{"observation": (T, d),
            "desired_goal": (T, g)}``); with ``frame="absolute"`` also demonstration states
            ``(M, n)`` in the model's state coordinates, or anything with an ``observations``
            array per episode. States are read with the model's ``state_fn``. Default
            (``None``): the task's :data:`DEFAULT_DEMOS` scripted demonstrations,
            :func:`default_demonstrations` (collected once into Minari's store, then reused).
        radius: ``d`` in scaled units; default :data:`DEFAULT_RADIUS` (2.0: 20 mm or 0.2 rad;
            the paper's 0.5 is in a scaling it does not state, see :data:`DEFAULT_RADIUS`).
        scale: ``W`` per state dimension. Default: 1/(0.01 m) for positions and 1/(0.1 rad)
            for angles on the 6-D pose (1 scaled unit = 10 mm or 0.1 rad).
        dynamics, gamma, state_fn, action_indices, e_sdot, e_s, robust, sampled_data,
        invalid_action, record_timing, adapt_bounds, allow_model_mismatch: as for
            :class:`SafetyFilterWrapper`.
        frame: ``"task"`` (default) or ``"absolute"`` (:data:`FRAMES`, module docstring).
            ``"task"`` needs an env with ``behaviour_frame(obs)`` and ``behaviour_phases``
            (:class:`ssp_gym.safety.BehaviourFrameEnv`, every SSP env) and a model whose state
            is a selection of the tool pose (its ``state_indices``; the shipped models' are).

    Raises:
        ValueError: an unknown ``frame``; ``frame="task"`` on an env without behaviour frames;
            (at the first ``reset``) demonstrations without what the frame reads, or a phase of
            the task no demonstration reached.
    """

    model_kind = "full"

    def __init__(
        self,
        env: gym.Env,
        demonstrations: Any = None,
        radius: float = DEFAULT_RADIUS,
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
        frame: str = "task",
    ) -> None:
        frame = check_choice("frame", frame, FRAMES)
        RecordConstructorArgs.__init__(
            self, demonstrations=demonstrations if isinstance(demonstrations, str) else None,
            radius=radius, gamma=gamma, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action, record_timing=record_timing,
            adapt_bounds=adapt_bounds, allow_model_mismatch=allow_model_mismatch, frame=frame,
        )
        source = None
        if frame == "task":
            source = env.unwrapped
            if not isinstance(source, BehaviourFrameEnv) or not source.behaviour_phases:
                raise ValueError(
                    f"frame='task' needs an env that says what its task is about per "
                    f"observation: {type(source).__name__} has no behaviour_frame(obs) / "
                    "behaviour_phases, or no phases (ssp_gym.safety.BehaviourFrameEnv); use "
                    "frame='absolute'")
            env = _FrameReader(env, self)
        SafetyLayer.__init__(
            self, env, dynamics, gamma=gamma, state_fn=state_fn, action_indices=action_indices,
            e_sdot=e_sdot, e_s=e_s, robust=robust, sampled_data=sampled_data,
            invalid_action=invalid_action, escape_deadlock=False, record_timing=record_timing,
            adapt_bounds=adapt_bounds, allow_model_mismatch=allow_model_mismatch,
        )
        if not (np.isfinite(radius) and radius > 0):
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.frame = frame
        self.demonstrations = demonstrations
        self.scale = None if scale is None else np.asarray(scale, dtype=np.float64)
        self._frame_source: BehaviourFrameEnv | None = source
        self._anchor_entries: np.ndarray | None = None  # model state entry -> anchor entry
        self._pending: tuple[np.ndarray, int] | None = None  # last frame, before the barrier
        self._barrier: TaskSpaceBarrier | TaskFrameBarrier | None = None

    # ------------------------------------------------------------------ the frame per step
    def observe(self, obs: Any) -> None:
        """Read the task's anchor and phase from ``obs`` (``frame="task"``; the internal reader
        calls this for every observation before any layer above sees it). With
        ``frame="absolute"`` there is no frame to read: nothing happens."""
        if self._frame_source is None:
            return
        anchor, phase = self._frame_source.behaviour_frame(obs)
        barrier = self._barrier
        if not isinstance(barrier, TaskFrameBarrier):
            self._pending = (np.asarray(anchor, dtype=np.float64), int(phase))
            return
        if barrier.set_frame(np.asarray(anchor, dtype=np.float64)[self._anchor_entries],
                             int(phase)):
            try:
                filt = self.safety_filter
            except RuntimeError:  # no QP yet: nothing was evaluated in the old frame
                return
            # the group's filter keeps the barriers it evaluated at a state for the next QP at
            # that state: a new frame at the same state must be evaluated again
            filt.point_evaluator.key = None

    # ------------------------------------------------------------------ demonstrations
    def _episodes(self) -> Any:
        demos = self.demonstrations
        if demos is None:
            demos = default_demonstrations(env_id_of(self.env))
            from ssp_gym.data import load_episodes

            episodes = load_episodes(demos)
            if len(episodes) != DEFAULT_DEMOS:
                raise ValueError(
                    f"dataset {demos!r} holds {len(episodes)} episodes, not {DEFAULT_DEMOS}: "
                    "delete it from the Minari store and it is collected again")
            return episodes
        if isinstance(demos, str):
            from ssp_gym.data import load_episodes

            return load_episodes(demos)
        return demos

    def _absolute_states(self, demos: Any, state_fn: StateFn) -> np.ndarray:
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

    def _framed_states(self, demos: Any, plant: Plant) -> tuple[np.ndarray, np.ndarray]:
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
            anchor, phase = self._frame_source.behaviour_frame(obs)
            anchor = np.asarray(anchor, dtype=np.float64)
            if anchor.ndim and self._anchor_entries.max() >= anchor.shape[-1]:
                raise ValueError(
                    f"frame='task' needs a model state within the anchor's {anchor.shape[-1]} "
                    f"entries (the tool pose); this model reads observation entries "
                    f"{self._anchor_entries.tolist()}: use frame='absolute'")
            if states.ndim != 2 or anchor.shape[:-1] != states.shape[:1]:
                raise ValueError(
                    f"demonstration {i}: {states.shape[0] if states.ndim else 0} states but "
                    f"frames of shape {anchor.shape}; give one goal-dict row per state")
            rel.append(states - anchor[:, self._anchor_entries])
            phases.append(np.asarray(phase, dtype=np.int64).reshape(-1))
        if not rel:
            raise ValueError("demonstrations is empty: give at least one episode")
        return np.concatenate(rel, axis=0), np.concatenate(phases)

    def _anchor_map(self, plant: Plant) -> np.ndarray:
        """Which observation entry (an entry of the anchor, the tool pose) each model state
        entry is: the model's ``state_indices``."""
        entries = getattr(plant.model, "state_indices", None)
        if entries is None or not plant.batch_state:
            raise ValueError(
                "frame='task' measures the model state from the task's anchor through the "
                "model's state_indices (a selection of the tool pose); this model / state_fn "
                "has none: use frame='absolute'")
        return np.asarray(entries, dtype=int)

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        if self._barrier is None:
            n = plant.n_state
            scale = self.scale
            if scale is None:
                scale = np.where(np.arange(n) < 3, POSITION_SCALE, ANGLE_SCALE)
            demos = self._episodes()
            if self.frame == "absolute":
                states = self._absolute_states(demos, plant.state_fn)
                self._check_width(states, n)
                self._barrier = TaskSpaceBarrier(
                    states, self.radius, scale=scale, state_indices=tuple(range(n)))
            else:
                self._anchor_entries = self._anchor_map(plant)
                rel, phases = self._framed_states(demos, plant)
                self._check_width(rel, n)
                names = tuple(self._frame_source.behaviour_phases)
                missing = sorted(set(range(len(names))) - set(np.unique(phases).tolist()))
                if missing:
                    raise ValueError(
                        f"no demonstration state is in phase {[names[p] for p in missing]} of "
                        f"the task's {list(names)}: the tube has nothing to keep the tool near "
                        "there; give demonstrations that go through every phase")
                self._barrier = TaskFrameBarrier(
                    rel, phases, self.radius, scale=scale, state_indices=tuple(range(n)),
                    phase_names=names)
                if self._pending is not None:
                    anchor, phase = self._pending
                    self._barrier.set_frame(anchor[self._anchor_entries], phase)
        return [self._barrier]

    @staticmethod
    def _check_width(states: np.ndarray, n: int) -> None:
        if states.shape[1] != n:
            raise ValueError(
                f"demonstration states have {states.shape[1]} entries but the model state "
                f"has {n}"
            )
