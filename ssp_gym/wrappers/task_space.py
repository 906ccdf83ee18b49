"""The behavioural barrier as a safety layer: keep the agent near the demonstrations.

:class:`TaskSpaceWrapper` is a :class:`~ssp_gym.wrappers.layer.SafetyLayer` (see
:mod:`ssp_gym.wrappers.layer` for how layers stack into one joint QP) whose barrier is the
paper's tube ``b_T = d^2 - ||W (s - s_min)||^2`` around the demonstration states, in one of two
frames (``frame=``; what the tube is made of is a :class:`~ssp_gym.wrappers.task_spec.TaskSpec`,
so the vector filter, :class:`~ssp_gym.wrappers.VectorSafetyFilter` with ``task_space=``, builds
the same row):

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

It is the layer that brings a full-pose model into a group (its ``model_kind``), so it also
brings that model's domain: the env's yaw clip as two spatial rows
(:func:`~ssp_gym.wrappers.zones.domain_barriers`), which keep the yaw one full step inside the
limit, where no commanded yaw target is clipped and the model's error bounds hold. A model
without the yaw in its state (the position-only one) gets none.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import RecordConstructorArgs

from ssp_gym.safety import Barrier, BehaviourFrameEnv, TaskFrameBarrier
from ssp_gym.wrappers.env_info import registered_env_id
from ssp_gym.wrappers.layer import SafetyLayer
from ssp_gym.wrappers.options import SPATIAL_OPTIONS, FilterOptions
from ssp_gym.wrappers.plant import Plant
from ssp_gym.wrappers.task_spec import (
    ANGLE_SCALE,
    DEFAULT_DEMOS,
    DEFAULT_RADIUS,
    FRAMES,
    POSITION_SCALE,
    TaskSpec,
    check_frame_source,
    default_demonstrations,
)

__all__ = ["ANGLE_SCALE", "DEFAULT_DEMOS", "DEFAULT_RADIUS", "FRAMES", "POSITION_SCALE",
           "TaskSpaceWrapper", "TaskSpec", "default_demonstrations"]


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
    barrier and, on an env that clips the yaw (:class:`~ssp_gym.safety.YawLimitedEnv`), two
    spatial rows that keep the yaw one step inside the clip (module docstring); stacked with
    :class:`SafetyFilterWrapper` (either order) all are solved in one QP, the behavioural rows
    relaxed before any spatial row when the QP is infeasible.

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
        demonstrations, radius, scale, frame: the tube (:class:`~ssp_gym.wrappers.task_spec.
            TaskSpec`; default radius :data:`DEFAULT_RADIUS`, frame ``"task"``).
        domain_rows: keep a model that predicts the yaw off the env's yaw clip (module
            docstring; :class:`~ssp_gym.wrappers.task_spec.TaskSpec`); ``False`` only for
            ablations: the filter may then lead the tool onto the clip, where the model's
            error bounds do not hold.
        options: a :class:`~ssp_gym.wrappers.options.FilterOptions`.
        **overrides: :class:`~ssp_gym.wrappers.options.FilterOptions` fields (``gamma``,
            ``dynamics``, ``adapt_bounds``, ...), except the spatial ones
            (:data:`~ssp_gym.wrappers.options.SPATIAL_OPTIONS`: this layer has no spatial rows;
            give them to :class:`SafetyFilterWrapper`).

    Raises:
        ValueError: an unknown ``frame``; ``frame="task"`` on an env without behaviour frames;
            (at the first ``reset``) demonstrations without what the frame reads, or a phase of
            the task no demonstration reached.
    """

    model_kind = "full"
    spatial = False

    def __init__(
        self,
        env: gym.Env,
        demonstrations: Any = None,
        radius: float = DEFAULT_RADIUS,
        scale: Sequence[float] | np.ndarray | None = None,
        *,
        frame: str = "task",
        domain_rows: bool = True,
        options: FilterOptions | None = None,
        **overrides: Any,
    ) -> None:
        spatial = sorted(set(overrides) & set(SPATIAL_OPTIONS))
        if spatial:
            raise TypeError(f"TaskSpaceWrapper has no spatial rows: {spatial} are options of "
                            "SafetyFilterWrapper (stack one for them)")
        opts = FilterOptions.build(options, overrides, owner="TaskSpaceWrapper",
                                   extra=("demonstrations", "radius", "scale", "frame",
                                          "domain_rows"))
        self.task = TaskSpec(demonstrations, radius, scale, frame, domain_rows)
        RecordConstructorArgs.__init__(
            self, demonstrations=demonstrations if isinstance(demonstrations, str) else None,
            radius=self.task.radius,
            scale=None if self.task.scale is None else self.task.scale.tolist(),
            frame=self.task.frame, domain_rows=self.task.domain_rows,
            **opts.recorded(exclude=SPATIAL_OPTIONS),
        )
        source = None
        if self.task.frame == "task":
            source = check_frame_source(env.unwrapped)
            env = _FrameReader(env, self)
        SafetyLayer.__init__(self, env, opts)
        self.radius = self.task.radius
        self.frame = self.task.frame
        self.demonstrations = demonstrations
        self.scale = self.task.scale
        self._frame_source: BehaviourFrameEnv | None = source
        self._anchor_entries: np.ndarray | None = None  # model state entry -> anchor entry
        self._pending: tuple[np.ndarray, int] | None = None  # last frame, before the barrier
        self._barrier: Barrier | None = None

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

    def layer_barriers(self, plant: Plant) -> list[Barrier]:
        if self._barrier is None:
            self._barrier, self._anchor_entries = self.task.build(
                plant, registered_env_id(self.env), self._frame_source)
            if self._pending is not None and isinstance(self._barrier, TaskFrameBarrier):
                anchor, phase = self._pending
                self._barrier.set_frame(anchor[self._anchor_entries], phase)
        # the full-pose model's domain: off the env's yaw clip (module docstring)
        return [self._barrier, *self.task.domain(self.contract, plant)]
