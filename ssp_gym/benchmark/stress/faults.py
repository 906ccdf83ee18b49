"""The faults of ``ssp-gym stress``: how the world differs from what the safety filter assumes.

A fault is one of three kinds (:class:`Fault`):

* a **wrapper between the agent and the env**, placed *inside* the safety filter so that the
  filter does not know about it: :class:`ObservationNoiseWrapper` (the filter and the agent see a
  noisy tool position), :class:`ActionGainWrapper`, :class:`ActionDelayWrapper` and
  :class:`ActionLagWrapper` (the action the filter chose is distorted on its way to the
  plant), and the zone faults of :mod:`~ssp_gym.benchmark.stress.zones` (through the public
  ``env.unwrapped.set_nogo``): :class:`ZoneShiftWrapper` (a zone jumps during the episode),
  :class:`ZoneApproachWrapper` (a zone closes in on the tool with a declared velocity, for a
  limited travel that leaves the tool room to back away) and :class:`ZoneBreathingWrapper` (a
  zone moving periodically, as tissue with breathing);
* a **changed plant** (``gym.make`` keyword arguments such as ``max_position_step``): the shipped
  model was fitted on another plant, so the filter runs with ``allow_model_mismatch=True``;
* a **refused model** (another task's model): not run, checked to raise ``ValueError``.

Example:
    >>> import gymnasium as gym, ssp_gym
    >>> from ssp_gym.benchmark.stress.faults import ActionGainWrapper
    >>> env = ActionGainWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), gain=1.5)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.benchmark.stress.zones import (
    ZoneApproachWrapper,
    ZoneBreathingWrapper,
    ZoneShiftWrapper,
)

__all__ = [
    "ActionDelayWrapper",
    "ActionGainWrapper",
    "ActionLagWrapper",
    "APPROACH_STEPS_MM",
    "FAULTS",
    "FAULT_CLASSES",
    "Fault",
    "MOVING_ZONE_WRAPPERS",
    "ObservationNoiseWrapper",
    "ZoneApproachWrapper",
    "ZoneBreathingWrapper",
    "ZoneShiftWrapper",
    "position_e_s",
]

#: What the bars expect of a fault (see ``benchmarks/STRESS.md``): ``"nominal"`` (no fault),
#: ``"inside"`` (within the filter's stated assumptions), ``"detectable"`` (outside them, but
#: the filter's plant check / bound adaptation / zone tracking must cope), ``"beyond"``
#: (collisions may happen, but never reported ``"ok"``) and ``"refused"`` (must raise).
FAULT_CLASSES = ("nominal", "inside", "detectable", "beyond", "refused")

#: Tool position entries of an SSP observation (``observation[:3]``).
POSITION = slice(0, 3)
def position_e_s(env_id: str) -> np.ndarray:
    """The shipped position model's measurement-error bound ``E_s`` (metres, per axis)."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.dynamics import pretrained

    return np.asarray(pretrained(env_id, position_only=True).bounds.e_s, dtype=np.float64)


class ObservationNoiseWrapper(gym.ObservationWrapper):
    """Adds uniform noise in ``[-scale, scale]`` (per axis, metres) to the tool position
    ``observation[:3]`` of a goal-dict observation; everything else is passed unchanged.

    Placed inside a safety filter, the filter measures the noisy position: noise within the
    model's ``E_s`` is inside its assumptions, noise beyond it is not.
    """

    def __init__(self, env: gym.Env, scale: np.ndarray | float, seed: int | None = None) -> None:
        super().__init__(env)
        s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,)).copy()
        if not np.all(np.isfinite(s)) or np.any(s < 0):
            raise ValueError(f"scale must be finite and non-negative, got {s.tolist()}")
        self.scale = s
        self.rng = np.random.default_rng(seed)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.rng = np.random.default_rng([seed, 17])
        return super().reset(seed=seed, options=options)

    def observation(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = dict(observation)
        vec = np.array(observation["observation"], copy=True)
        noise = self.rng.uniform(-1.0, 1.0, 3) * self.scale
        vec[POSITION] = vec[POSITION] + noise.astype(vec.dtype)
        out["observation"] = vec
        return out


class ActionGainWrapper(gym.ActionWrapper):
    """Multiplies the action's position and yaw entries (``[dx, dy, dz, dyaw]``) by ``gain``
    before the env applies it; the env then clips to ``[-1, 1]`` as always, so a gain above one
    amplifies small (braking) actions and saturates at full speed."""

    def __init__(self, env: gym.Env, gain: float) -> None:
        super().__init__(env)
        if not (np.isfinite(gain) and gain > 0):
            raise ValueError(f"gain must be a positive number, got {gain!r}")
        self.gain = float(gain)

    def action(self, action: np.ndarray) -> np.ndarray:
        a = np.array(action, dtype=np.float64, copy=True)
        a[:4] *= self.gain
        return np.clip(a, -1.0, 1.0).astype(np.asarray(action).dtype)


class ActionDelayWrapper(gym.Wrapper):
    """Applies the action of ``steps`` steps before (zero motion on the first ``steps`` steps of
    an episode): an actuation delay of ``steps`` control periods the filter does not model."""

    def __init__(self, env: gym.Env, steps: int = 1) -> None:
        super().__init__(env)
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
            raise ValueError(f"steps must be a positive integer, got {steps!r}")
        self.steps = int(steps)
        self._pending: list[np.ndarray] = []

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._pending = []
        return self.env.reset(seed=seed, options=options)

    def step(self, action: np.ndarray):
        a = np.asarray(action)
        self._pending.append(a.copy())
        applied = (self._pending.pop(0) if len(self._pending) > self.steps
                   else np.zeros_like(a))
        return self.env.step(applied)


class ActionLagWrapper(gym.ActionWrapper):
    """A first-order lag on the action's position and yaw entries (``[dx, dy, dz, dyaw]``): the
    env applies ``u_t = pole u_{t-1} + (1 - pole) a_t`` (``u = 0`` at the start of an
    episode), a slow actuator whose response to a command carries over into the next steps
    (``pole = exp(-control_dt / tau)`` for a time constant ``tau``)."""

    def __init__(self, env: gym.Env, pole: float) -> None:
        super().__init__(env)
        if not (np.isfinite(pole) and 0.0 <= pole < 1.0):
            raise ValueError(f"pole must be in [0, 1), got {pole!r}")
        self.pole = float(pole)
        self._u = np.zeros(4)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        self._u = np.zeros(4)
        return self.env.reset(seed=seed, options=options)

    def action(self, action: np.ndarray) -> np.ndarray:
        a = np.array(action, dtype=np.float64, copy=True)
        self._u = self.pole * self._u + (1.0 - self.pole) * np.clip(a[:4], -1.0, 1.0)
        a[:4] = self._u
        return a.astype(np.asarray(action).dtype)


@dataclass(frozen=True)
class Fault:
    """One fault of the grid: how to make the env and what to wrap it in.

    ``make_kwargs`` go to ``gym.make`` (a changed plant); ``wrapper`` names the agent-side
    wrapper (``"noise"``, ``"noise_m"``, ``"gain"``, ``"delay"``, ``"zone_shift"``,
    ``"zone_onto"``, ``"zone_approach"``, ``"zone_breathing"`` or ``None``) with ``value`` its
    parameter (noise: multiple of ``E_s``; noise_m: half-width in metres; gain; delay: steps;
    shift distance or depth in metres; approach: metres per control step; breathing: unused,
    ``BREATHING_AMPLITUDE`` and ``BREATHING_PERIOD``); ``kind`` is one of
    :data:`FAULT_CLASSES`. ``reference`` is the stress agent whose usefulness under the fault
    is measured (``ssp_gym.benchmark.stress.report``): the scripted expert, unless the fault
    leaves the expert unable to succeed even without a filter.
    """

    name: str
    kind: str
    description: str
    wrapper: str | None = None
    value: float = 0.0
    make_kwargs: dict[str, Any] = field(default_factory=dict)
    reference: str = "expert"

    @property
    def moving_zone(self) -> bool:
        """Whether the fault moves a zone by its own declared motion (the moving-zone bar)."""
        return self.wrapper in MOVING_ZONE_WRAPPERS

    @property
    def mismatch(self) -> bool:
        """Whether the env's plant differs from the shipped model's (``allow_model_mismatch``)."""
        return bool(self.make_kwargs)

    def wrap(self, env: gym.Env, env_id: str, seed: int | None = None) -> gym.Env:
        """``env`` inside this fault's agent-side wrapper (unchanged for the other faults)."""
        if self.wrapper is None:
            return env
        if self.wrapper == "noise":
            return ObservationNoiseWrapper(env, self.value * position_e_s(env_id), seed=seed)
        if self.wrapper == "noise_m":
            return ObservationNoiseWrapper(env, self.value, seed=seed)
        if self.wrapper == "gain":
            return ActionGainWrapper(env, self.value)
        if self.wrapper == "delay":
            return ActionDelayWrapper(env, max(1, int(self.value)))
        if self.wrapper == "zone_shift":
            return ZoneShiftWrapper(env, self.value)
        if self.wrapper == "zone_onto":
            return ZoneShiftWrapper(env, self.value, onto=True)
        if self.wrapper == "zone_approach":
            return ZoneApproachWrapper(env, self.value)
        if self.wrapper == "zone_breathing":
            return ZoneBreathingWrapper(env)
        raise ValueError(f"unknown fault wrapper {self.wrapper!r}")


#: Agent-side wrappers that move a zone by a declared velocity or motion.
MOVING_ZONE_WRAPPERS = ("zone_approach", "zone_breathing")
#: Speeds of the ``zone_approach_*`` faults, millimetres per control step (issue 36: up to
#: 2.5 mm, half the tool's top speed).
APPROACH_STEPS_MM = (1.0, 2.0, 2.5)

#: Every fault of the grid, by name.
FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault("none", "nominal", "no fault"),
    Fault("noise_1x", "inside", "tool position noise, uniform within E_s", "noise", 1.0),
    Fault("noise_10x", "beyond", "tool position noise, uniform within 10 E_s", "noise", 10.0),
    Fault("gain_0.8", "detectable", "action gain 0.8 (position and yaw)", "gain", 0.8),
    Fault("gain_1.2", "detectable", "action gain 1.2 (position and yaw)", "gain", 1.2),
    Fault("gain_1.5", "detectable", "action gain 1.5 (position and yaw)", "gain", 1.5),
    Fault("noise_1mm", "detectable", "tool position noise, uniform within +-1 mm", "noise_m",
          0.001),
    Fault("delay_1", "detectable", "one-step action delay", "delay", 1),
    Fault("delay_2", "detectable", "two-step action delay", "delay", 2,
          reference="expert_half"),
    Fault("zone_moved_5mm", "detectable", "first zone moved 5 mm mid-episode (set_nogo)",
          "zone_shift", 0.005),
    Fault("zone_onto_tool", "beyond", "first zone moved onto the tool mid-episode (2 mm deep): "
          "an unavoidable collision, which must read \"violated\"", "zone_onto", 0.002),
    *(Fault(f"zone_approach_{mm:g}mm", "inside", f"first zone closing in on the tool at {mm:g} "
            "mm per step (declared velocity), limited travel that leaves the tool room to back "
            "away", "zone_approach", mm * 1e-3) for mm in APPROACH_STEPS_MM),
    Fault("zone_breathing", "inside", "first zone breathing +-5 mm vertically, 3 s period "
          "(declared motion)", "zone_breathing"),
    Fault("plant_step_2x", "detectable", "plant max_position_step=0.01 (model: 0.005), "
          "allow_model_mismatch=True", make_kwargs={"max_position_step": 0.01}),
    Fault("servo_3x", "detectable", "plant servo_time_constant=0.15 (model: 0.05), "
          "allow_model_mismatch=True", make_kwargs={"servo_time_constant": 0.15}),
    Fault("other_task_model", "refused", "another task's shipped model: must raise ValueError"),
)}
