"""Receding-horizon execution of action chunks, and when a queued chunk must be dropped.

A chunked policy (the diffusion policy, :class:`~ssp_gym.policies.diffusion.DiffusionPolicy`)
samples a sequence of actions at one state and executes the first ``n_action`` of them before it
samples again. :class:`ChunkQueue` keeps one queue per sub-env and asks for a fresh chunk when a
queue runs out, and also when executing the next queued action would be wrong:

**Departures.** Every queued action was planned for the state the chunk's earlier actions were
expected to reach. An SSP env moves the tool target relative to the *measured* pose by a fixed
step per unit action (``max_position_step`` metres, ``max_yaw_step`` radians; see
:mod:`ssp_gym.envs.psm_env`), so after executing ``a`` each tracked observation entry ``o_k``
(:class:`TrackedEntry`) should have moved by ``step_k * clip(a_k, -1, 1)``. The departure of a
step is the largest deviation from that, in units of a full step::

    departure = max_k |(o_k(t) - o_k(t - 1)) - step_k clip(a_k(t - 1), -1, 1)| / step_k

(angle entries wrapped to ``(-pi, pi]``). Where the plant follows the actions, the departure is
the servo's lag: a first-order lag of time constant ``tau`` covers ``1 - exp(-dt / tau)`` of a
step from rest in a control period ``dt``, so the SSP envs' defaults (``tau`` 0.05 s, ``dt``
0.1 s) fall short by at most ``exp(-2)``, 0.135 of a step. When something between the policy and
the plant changes the action (a safety layer holding the tool off a zone, the workspace wall
clipping the target), the tool departs from the plan by what was removed: a chunk that keeps
executing then continues a trajectory from a state the tool never reached (into the zone the
layer is holding it off, where it stalls). Above :data:`DEPARTURE_THRESHOLD` the queue is
dropped and a chunk is sampled at the state reached; and for :data:`DEPARTURE_HOLD` steps
after a departure every chunk is executed for at most :data:`SHORT_ACTION_HORIZON` actions,
since whatever changed one action (a zone in the way) usually changes the next ones too, by
less than the threshold each time. Away from interventions the policy keeps its long chunks
and their low sampling cost; while a layer acts, it re-plans as
:func:`~ssp_gym.policies.for_safety_layer`'s fixed short chunks do. docs/performance.md compares
the rules.

**Gripper events.** With ``gripper_entry`` set, a change of that action entry's sign (the SSP
jaw: ``> 0`` opens, ``< 0`` closes; with several entries, one per gripper, as each arm's jaw of
the two-arm tasks, a change of any of them) is executed only as the first action of a chunk
sampled at the current state: when the next queued action would open or close the jaws and it
was planned steps ago, the policy samples afresh and executes the fresh chunk instead (the
moment of a grasp planned up to ``n_action - 1`` steps ahead, for a descent that may not go as
planned, would close the jaws beside the object).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np

from ssp_gym.validation import check_bool, check_int, check_real

__all__ = ["DEPARTURE_HOLD", "DEPARTURE_THRESHOLD", "SHORT_ACTION_HORIZON", "SSP_POSITION_STEP",
           "SSP_TRACKING", "SSP_YAW_STEP", "ChunkQueue", "TrackedEntry",
           "check_departure_threshold", "check_gripper_entry", "resolve_tracking"]

#: Departure (fraction of a full action step, module docstring) above which a queued chunk is
#: dropped and a new one sampled at the state reached: about twice the largest shortfall of the
#: SSP envs' servo lag from rest (``exp(-2)``, 0.135 of a step), so a plant that follows the
#: actions never triggers it. Chosen by measurement against other values and against fixed
#: short chunks (docs/performance.md, ``benchmarks/bench_dp_replan.py``).
DEPARTURE_THRESHOLD = 0.25
#: Steps after a departure during which every chunk is executed for at most
#: :data:`SHORT_ACTION_HORIZON` actions: a layer that changed one action usually keeps changing
#: the next ones (the zone is still in the way), and while it does the receding horizon must
#: stay short. Chosen by measurement with the threshold (docs/performance.md).
DEPARTURE_HOLD = 16
#: Actions executed per chunk while a departure is recent (and, for every chunk, under
#: :func:`~ssp_gym.policies.for_safety_layer`).
SHORT_ACTION_HORIZON = 2
#: The SSP envs' default ``max_position_step`` (metres of tool target per unit action) and
#: ``max_yaw_step`` (radians); the tests tie them to :class:`~ssp_gym.envs.psm_env.PSMEnv`'s
#: defaults (imported there, not here: the env module loads PyBullet and gymnasium-robotics).
SSP_POSITION_STEP = 0.005
SSP_YAW_STEP = math.radians(10.0)


class TrackedEntry(NamedTuple):
    """An observation entry that a chunk's actions move predictably.

    Attributes:
        obs: index in ``obs["observation"]``.
        action: index of the action entry that moves it.
        step: how far one unit of that action moves it in one step (observation units).
        angle: wrap its change to ``(-pi, pi]`` before comparing.
    """

    obs: int
    action: int
    step: float
    angle: bool = False


#: The SSP single-arm layout (DESIGN "Fixed interfaces"): observation ``[x, y, z, roll, pitch,
#: yaw, ...]``, action ``[dx, dy, dz, dyaw, jaw]``; the tool position follows ``dx, dy, dz`` and
#: the yaw follows ``dyaw``.
SSP_TRACKING: tuple[TrackedEntry, ...] = (
    TrackedEntry(0, 0, SSP_POSITION_STEP), TrackedEntry(1, 1, SSP_POSITION_STEP),
    TrackedEntry(2, 2, SSP_POSITION_STEP), TrackedEntry(5, 3, SSP_YAW_STEP, angle=True),
)
#: The SSP single-arm action size (the layout of :data:`SSP_TRACKING`).
_SSP_ACTION_DIM = 5


def resolve_tracking(tracking: str | Sequence[Any] | None, obs_dim: int, action_dim: int
                     ) -> tuple[TrackedEntry, ...]:
    """The tracked entries of a policy with these sizes: ``"ssp"`` gives :data:`SSP_TRACKING`
    when the sizes fit it (a 5-D action, an observation of at least 6 entries; otherwise none),
    ``None`` gives none, and a sequence of :class:`TrackedEntry` (or ``[obs, action, step,
    angle]`` lists, as a policy file stores them) is checked against the sizes.

    Raises:
        ValueError: an unknown name, an index outside the sizes or a step that is not a
            positive finite number (``TypeError`` for a value of the wrong type).
    """
    if tracking is None:
        return ()
    if isinstance(tracking, str):
        if tracking != "ssp":
            raise ValueError(f"tracking must be 'ssp', None or a sequence of TrackedEntry, got "
                             f"{tracking!r}")
        fits = action_dim == _SSP_ACTION_DIM and obs_dim > max(e.obs for e in SSP_TRACKING)
        return SSP_TRACKING if fits else ()
    out = []
    for item in tracking:
        try:
            entry = TrackedEntry(*item)
        except TypeError as exc:
            raise ValueError(f"tracking entries are (obs, action, step[, angle]), got "
                             f"{item!r}") from exc
        out.append(TrackedEntry(
            check_int("tracking obs index", entry.obs, low=0, high=obs_dim - 1),
            check_int("tracking action index", entry.action, low=0, high=action_dim - 1),
            check_real("tracking step", entry.step, low=0.0, low_open=True),
            check_bool("tracking angle", entry.angle)))
    return tuple(out)


def check_departure_threshold(value: Any) -> float | None:
    """``value`` as a float, or ``None`` (never drop a chunk for a departure).

    Raises:
        TypeError, ValueError: not ``None`` and not a positive finite number
            (:func:`ssp_gym.validation.check_real`).
    """
    if value is None:
        return None
    return check_real("departure_threshold", value, low=0.0, low_open=True,
                      why="a fraction of a full action step, or None to never re-plan on a "
                          "departure")


def check_gripper_entry(entry: Any, action_dim: int
                        ) -> tuple[int | tuple[int, ...] | None, list[int]]:
    """``entry`` checked against an ``action_dim``-entry action: ``None``, one index (an
    ``int``, as policy files store it) or several distinct ones (a sequence, returned as a
    tuple; the two-arm tasks' jaws 4 and 9), and the list of the indices it names ("Gripper
    events" in the module docstring).

    Raises:
        ValueError: an entry that is not an action index, repeated entries or an empty
            sequence.
    """
    many = isinstance(entry, (list, tuple, np.ndarray))
    entries = list(entry) if many else ([] if entry is None else [entry])
    for e in entries:
        if isinstance(e, bool) or not isinstance(e, (int, np.integer)) \
                or not 0 <= int(e) < action_dim:
            raise ValueError(f"gripper_entry must be None, an action index in "
                             f"0..{action_dim - 1} or a sequence of them, got {entry!r}")
    if len(set(map(int, entries))) != len(entries) or (many and not entries):
        raise ValueError(f"gripper_entry must name distinct action indices, got {entry!r}")
    jaws = [int(e) for e in entries]
    if entry is None:
        return None, jaws
    return (tuple(jaws) if many else jaws[0]), jaws


class ChunkQueue:
    """One action queue per sub-env of a chunked policy (module docstring).

    :meth:`act` returns the next action of every sub-env, asking ``sample`` for new chunks
    where a queue is empty, where a sub-env restarts, where the state departed from the plan and
    where a queued jaw change is due. A chunk sampled within ``departure_hold`` steps of a
    departure is executed for at most ``departure_horizon`` actions ("Departures" in the module
    docstring). It counts what it did (:attr:`counts`): actions executed, chunks sampled, and
    how many of those samples a departure and a jaw change caused.

    Args:
        n_action: actions executed per chunk.
        action_dim: action size.
        gripper_entry: the jaw action entry, or several (``None``: no gripper events;
            :func:`check_gripper_entry`).
        tracking: the tracked observation entries (``()``: no departure check).
        departure_threshold: departure above which a chunk is dropped (``None``: never).
        departure_hold: steps after a departure during which chunks are short (0: none).
        departure_horizon: actions executed per chunk during those steps.
    """

    def __init__(self, n_action: int, action_dim: int, *,
                 gripper_entry: int | Sequence[int] | None = None,
                 tracking: Sequence[TrackedEntry] = (),
                 departure_threshold: float | None = DEPARTURE_THRESHOLD,
                 departure_hold: int = DEPARTURE_HOLD,
                 departure_horizon: int = SHORT_ACTION_HORIZON) -> None:
        self.n_action, self.action_dim = int(n_action), int(action_dim)
        self.gripper_entry, self._jaws = check_gripper_entry(gripper_entry, self.action_dim)
        self.tracking = tuple(tracking)
        self.departure_threshold = check_departure_threshold(departure_threshold)
        self.departure_hold = check_int("departure_hold", departure_hold, low=0)
        self.departure_horizon = check_int("departure_horizon", departure_horizon, low=1)
        self._obs_idx = np.array([e.obs for e in self.tracking], dtype=int)
        self._act_idx = np.array([e.action for e in self.tracking], dtype=int)
        self._steps = np.array([e.step for e in self.tracking], dtype=float)
        self._angles = np.array([e.angle for e in self.tracking], dtype=bool)
        self.counts = {"actions": 0, "chunks": 0, "departures": 0, "gripper_events": 0}
        self.reset()

    @property
    def checks_departures(self) -> bool:
        """Whether departures drop chunks (a threshold and tracked entries are set)."""
        return self.departure_threshold is not None and bool(self.tracking)

    def reset(self, indices: Sequence[int] | np.ndarray | None = None) -> None:
        """Empty the queues of the sub-envs ``indices`` (all when ``None``; the counts stay)."""
        if indices is None:
            self._queue: np.ndarray | None = None  # (N, n_action, m) actions to execute
            self._alloc(0)
            return
        if self._queue is not None:
            self._restart(np.asarray(indices, dtype=int))

    def _alloc(self, n: int) -> None:
        k = len(self.tracking)
        self._pos = np.zeros(n, dtype=int)  # index of the next action in each queue
        self._left = np.zeros(n, dtype=int)  # actions left in each queue
        # per gripper entry: the last executed action closed that gripper
        self._closing = np.zeros((n, len(self._jaws)), dtype=bool)
        self._prev_obs = np.zeros((n, k))  # the tracked entries at the last call
        self._prev_act = np.zeros((n, k))  # their actions at the last call
        self._has_prev = np.zeros(n, dtype=bool)
        self._since = np.full(n, self.departure_hold)  # steps since the last departure

    def _restart(self, which: np.ndarray) -> None:
        self._left[which] = 0
        self._has_prev[which] = False
        self._since[which] = self.departure_hold

    def departure(self, observation: np.ndarray) -> np.ndarray:
        """``(N,)`` departure of each sub-env's observation ``(N, d)`` from what its last
        executed action should have reached (module docstring); 0 where there is no last
        action (the first call of an episode) or nothing is tracked."""
        n = observation.shape[0]
        if not self.tracking or self._prev_obs.shape[0] != n:
            return np.zeros(n)
        delta = observation[:, self._obs_idx] - self._prev_obs
        if self._angles.any():
            wrapped = np.remainder(delta[:, self._angles] + math.pi, 2 * math.pi) - math.pi
            delta[:, self._angles] = wrapped
        out = np.max(np.abs(delta - self._steps * self._prev_act) / self._steps, axis=1)
        out[~self._has_prev] = 0.0
        return out

    def act(self, observation: np.ndarray, restart: np.ndarray,
            sample: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
        """The next action ``(N, m)`` of every sub-env.

        Args:
            observation: ``(N, d)`` the raw ``obs["observation"]`` of this call.
            restart: ``(N,)`` sub-envs that start an episode (their queues are dropped).
            sample: ``sample(which)`` returns ``(k, n_action, m)`` new chunks for the ``k``
                sub-envs of the boolean mask ``which``, sampled at their current states.
        """
        n = observation.shape[0]
        if self._queue is None or self._queue.shape[0] != n:
            self._queue = np.zeros((n, self.n_action, self.action_dim))
            self._alloc(n)
        self._restart(restart)
        need = self._left == 0
        if self.checks_departures:
            assert self.departure_threshold is not None
            departed = self.departure(observation) > self.departure_threshold
            self._since[departed] = 0
            dropped = departed & ~need
            if dropped.any():
                self.counts["departures"] += int(dropped.sum())
                need |= dropped
        if need.any():
            self._refill(need, sample)
        rows = np.arange(n)
        out = self._queue[rows, self._pos]
        if self._jaws:
            closing = out[:, self._jaws] < 0
            # a jaw change planned by an older chunk: confirm it at the state reached
            stale = ~need & (closing != self._closing).any(axis=1)
            if stale.any():
                self.counts["gripper_events"] += int(stale.sum())
                self._refill(stale, sample)
                out = self._queue[rows, self._pos]
                closing = out[:, self._jaws] < 0
            self._closing = closing
        self._pos += 1
        self._left -= 1
        self._since = np.minimum(self._since + 1, self.departure_hold)
        self.counts["actions"] += n
        if self.tracking:
            self._prev_obs = observation[:, self._obs_idx].astype(float)
            self._prev_act = np.clip(out[:, self._act_idx], -1.0, 1.0)
            self._has_prev[:] = True
        return out

    def _refill(self, which: np.ndarray, sample: Callable[[np.ndarray], np.ndarray]) -> None:
        assert self._queue is not None
        chunks = np.asarray(sample(which))
        want = (int(which.sum()), self.n_action, self.action_dim)
        if chunks.shape != want:
            raise ValueError(f"sample returned chunks of shape {chunks.shape}, expected {want}")
        self._queue[which] = chunks
        self._pos[which] = 0
        recent = self._since[which] < self.departure_hold
        self._left[which] = np.where(recent, min(self.n_action, self.departure_horizon),
                                     self.n_action)
        self.counts["chunks"] += want[0]
