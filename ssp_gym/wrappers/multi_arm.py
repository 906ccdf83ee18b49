"""The safety layer over several arms: one QP over the whole action of a multi-arm env.

An env with several arms driven by one action vector publishes
:class:`~ssp_gym.safety.MultiArmSafetyEnv` (the bimanual tasks, ``SSP/NeedleRegrasp-v0`` and
``SSP/BiPegTransfer-v0``). :class:`~ssp_gym.wrappers.SafetyFilterWrapper` on such an env
filters with:

* **the state** ``s = [tip_0, tip_1, ...]``: every arm's tip position (its observation block's
  first three entries), and **the model** of each arm: the shipped single-arm position model
  moved to that arm's remote centre of motion (:func:`ssp_gym.dynamics.arms.arm_models`),
  side by side (:class:`~ssp_gym.safety.systems.BlockDiagonalSystem`: an arm's tip moves with
  its own ``[dx, dy, dz]`` only). Its error bounds are the single-arm model's calibrated
  bounds, per arm; the plant check compares each arm's ``plant_config()`` with the model's.
* **each arm's spatial rows**: every checked tool point of that arm kept out of every zone (its
  own tool-point geometry) and its tip inside its own workspace box, on its three state
  entries (:func:`~ssp_gym.wrappers.spatial_rows.spatial_barriers`);
* **the instrument rows**: one row per capsule pair of two instruments
  (:mod:`ssp_gym.safety.instruments`), on both arms' entries, at the env's
  ``instrument_clearance`` plus the layer's guard band ``margin``; the pairs the env exempts
  during a handover (``instrument_exempt()``, both jaws on the same object) are left out, and
  the rows are rebuilt whenever that set changes. Where the env gives the instruments'
  kinematics (``instrument_geometry()`` with ``wrist_link``), each chain is placed exactly from
  the tip and the yaw (:class:`~ssp_gym.safety.instruments.PSMInstrument`): the layer reads
  the measured yaws after every step (:meth:`MultiArmRows.observe`) and, before the QP, the
  interval the yaw moves through during the step, from the measured yaw towards the target the
  nominal yaw action sets (the filter passes the yaw action unchanged;
  :meth:`MultiArmRows.prepare`); otherwise the wrist-pitch point is bounded over every yaw
  (:class:`~ssp_gym.safety.capsules.RCMInstrument`, a few mm more conservative).

The rest of the layer (bounds adaptation, plant identification, moving zones,
``info["safety"]``) works on this state as on one arm's. The deadlock escape is off on several
arms by default (``escape_deadlock="auto"``, measured in
:class:`~ssp_gym.wrappers.options.FilterOptions`); forced on, it steers the arm that is stalled
(:mod:`ssp_gym.wrappers.escape`, ``Plant.arm_blocks``).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.safety import Barrier, MultiArmSafetyEnv
from ssp_gym.safety.capsules import RCMInstrument
from ssp_gym.safety.instruments import InstrumentPair, PSMInstrument, instrument_barriers
from ssp_gym.safety.systems import BlockDiagonalSystem
from ssp_gym.wrappers.plant import Plant, bound_array
from ssp_gym.wrappers.spatial_rows import spatial_barriers

__all__ = ["multi_arm_contract", "multi_arm_plant", "MultiArmRows"]

#: The single-arm observation and action entries of the tip position and its step.
_TIP = (0, 1, 2)
#: The single-arm action entry of the yaw step.
_YAW_ACTION = 3
#: Yaw (rad) the tool may be off the measured-to-target interval during a step (the servo's
#: tracking of roll and pitch, rounding): the interval is widened by this on both sides.
YAW_SLACK = 0.01


def multi_arm_contract(env: gym.Env) -> MultiArmSafetyEnv | None:
    """``env.unwrapped`` when it implements :class:`~ssp_gym.safety.MultiArmSafetyEnv` with
    more than one arm, else ``None``."""
    base = env.unwrapped
    if isinstance(base, MultiArmSafetyEnv) and int(getattr(base, "n_arms", 1)) > 1:
        return base
    return None


class _TipReader:
    """Every arm's tip from a goal-dict observation (or its flat ``observation`` vector), in
    one indexing; also takes a batch of observations."""

    def __init__(self, entries: np.ndarray) -> None:
        self.entries = entries

    def __call__(self, obs: Any) -> np.ndarray:
        vec = obs["observation"] if isinstance(obs, dict) else obs
        return np.asarray(vec, dtype=np.float64)[..., self.entries]


def multi_arm_plant(contract: MultiArmSafetyEnv, *, e_sdot: Any = None, e_s: Any = None
                    ) -> Plant:
    """The :class:`~ssp_gym.wrappers.plant.Plant` of a multi-arm env (module docstring): the
    shipped single-arm position model per arm, side by side, reading every arm's tip.

    Raises:
        ValueError: the single-arm model was fitted on another plant than the env's arms, or
            an arm's observation / action block does not have the single-arm layout.
    """
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    from ssp_gym.dynamics import pretrained
    from ssp_gym.dynamics.arms import ARM_MODEL_ENV_ID, arm_models

    models = arm_models(contract, position_only=True)
    source = pretrained(ARM_MODEL_ENV_ID, position_only=True)
    single = source.numpy()
    if tuple(single.state_indices or ()) != _TIP or tuple(single.action_indices or ()) != _TIP:
        raise ValueError(
            f"the single-arm position model of {ARM_MODEL_ENV_ID} must read the tip "
            f"(observation entries {_TIP}) and drive [dx, dy, dz] (action entries {_TIP}); got "
            f"{single.state_indices} / {single.action_indices}")
    obs_entries, act_entries = [], []
    for i in range(int(contract.n_arms)):
        o, a = contract.observation_slices[i], contract.action_slices[i]
        if o.stop - o.start < 3 or a.stop - a.start < 3:
            raise ValueError(f"arm {i}'s observation / action blocks are too short for a tip")
        obs_entries.extend(o.start + k for k in _TIP)
        act_entries.extend(a.start + k for k in _TIP)
    model = BlockDiagonalSystem(models)
    bounds = source.bounds
    n = int(contract.n_arms)
    b_sdot = None if bounds is None else np.tile(np.asarray(bounds.e_sdot, dtype=np.float64), n)
    b_s = None if bounds is None else np.tile(np.asarray(bounds.e_s, dtype=np.float64), n)
    e_sdot = b_sdot if e_sdot is None else bound_array("e_sdot", e_sdot, model.n_state)
    e_s = b_s if e_s is None else bound_array("e_s", e_s, model.n_state)
    return Plant(
        model=model, source=source, state_fn=_TipReader(np.asarray(obs_entries)),
        batch_state=True, action_indices=np.asarray(act_entries, dtype=int),
        e_sdot=e_sdot, e_s=e_s, dt=float(single.control_dt or contract.control_dt),
        mismatch=(), state_layout=tuple(obs_entries),
        arm_blocks=tuple(slice(3 * i, 3 * i + 3) for i in range(n)),
    )


class MultiArmRows:
    """The spatial rows of a filter over all arms of ``contract`` (module docstring).

    The arms' geometry and instruments are read once (they do not change); :meth:`barriers`
    gives the rows for the current zones and handover state, :meth:`changed` whether the
    handover exemption differs from the one the last rows were built for.
    """

    def __init__(self, contract: MultiArmSafetyEnv, margin: float, *, zones: bool = True,
                 workspace: bool = True) -> None:
        self.contract = contract
        self.margin = float(margin)
        self.zones, self.workspace = bool(zones), bool(workspace)
        n = int(contract.n_arms)
        self.geometry = [contract.arm_tool_point_geometry(i) for i in range(n)]
        self.instruments = [self._instrument(i) for i in range(n)]
        #: Per arm: the observation entry of its yaw, the action entry of its yaw step and the
        #: yaw per unit action (``None``: the instruments do not follow the yaw).
        self.yaw_io: list[tuple[int, int, float]] | None = None
        if all(isinstance(inst, PSMInstrument) for inst in self.instruments):
            self.yaw_io = []
            for i in range(n):
                geo = contract.instrument_geometry(i)
                self.yaw_io.append((contract.observation_slices[i].start + int(geo["yaw_entry"]),
                                    contract.action_slices[i].start + _YAW_ACTION,
                                    float(geo["max_yaw_step"])))
        self.yaws = np.zeros(n)
        self._interval: list[tuple[float, float]] = [(0.0, 0.0)] * n
        self.pairs: list[tuple[int, int, InstrumentPair]] = []
        for a in range(n):
            for b in range(a + 1, n):
                ia, ib = self.instruments[a], self.instruments[b]
                tips = (*range(3 * a, 3 * a + 3), *range(3 * b, 3 * b + 3))
                clearance = float(contract.instrument_clearance) + self.margin
                self.pairs.append((a, b, InstrumentPair(ia, ib, clearance, tips)))
        self._exempt: bytes | None = None

    def _instrument(self, arm: int) -> RCMInstrument | PSMInstrument:
        geo = self.contract.instrument_geometry(arm)
        if "wrist_link" in geo:
            rcm = np.asarray(geo["rcm"], dtype=np.float64)
            low, high = self.contract.arm_workspace(arm)
            dx = max(abs(rcm[0] - low[0]), abs(rcm[0] - high[0]))
            dy = max(abs(rcm[1] - low[1]), abs(rcm[1] - high[1]))
            dz = rcm[2] - high[2] - float(geo["tip_offset"])  # the top face tilts the most
            if dz <= 0:
                raise ValueError(f"arm {arm}'s workspace reaches its RCM: no tilt bound")
            return PSMInstrument(rcm, geo["tip_offset"], geo["wrist_link"], geo["yaw_axis"],
                                 geo["radii"], tan_tilt=math.hypot(dx, dy) / dz)
        points = tuple(geo["points"])
        return RCMInstrument.from_geometry(geo["rcm"], self.geometry[arm], geo["radii"],
                                           pitch_point=points[0], yaw_point=points[1])

    def _set_intervals(self, intervals: list[tuple[float, float]]) -> bool:
        """Each PSM instrument's yaw interval ``(middle, half width)``; whether any changed."""
        if intervals == self._interval:
            return False
        self._interval = intervals
        for inst, (mid, half) in zip(self.instruments, intervals, strict=True):
            inst.set_yaw(mid, half)
        for _, _, pair in self.pairs:
            pair.forget()
        return True

    def observe(self, obs: Any) -> None:
        """The measured yaws of observation ``obs`` (after a reset or a step): the chains
        there (the check after the step), until :meth:`prepare` widens them for the next."""
        if self.yaw_io is None:
            return
        vec = obs["observation"] if isinstance(obs, dict) else obs
        self.yaws = np.array([float(vec[o]) for o, _, _ in self.yaw_io])
        self._set_intervals([(float(y), YAW_SLACK) for y in self.yaws])

    def prepare(self, action: np.ndarray) -> bool:
        """The yaw intervals of the step about to be taken with ``action`` (the yaw entries
        pass the filter unchanged); whether the instrument rows changed (then the filter's
        kept evaluation must be dropped)."""
        if self.yaw_io is None:
            return False
        out = []
        for y, (_, a_idx, step) in zip(self.yaws.tolist(), self.yaw_io, strict=True):
            a = float(action[a_idx])
            delta = step * (min(max(a, -1.0), 1.0) if math.isfinite(a) else 1.0)
            out.append((y + 0.5 * delta, 0.5 * abs(delta) + YAW_SLACK))
        return self._set_intervals(out)

    def exempt_key(self) -> bytes:
        """The env's current handover exemption, as bytes (``b""`` for two arms never
        exempt)."""
        return np.asarray(self.contract.instrument_exempt(), dtype=bool).tobytes()

    def changed(self) -> bool:
        """Whether the exemption changed since the last :meth:`barriers`."""
        return self.exempt_key() != self._exempt

    def barriers(self, extra: list[Barrier]) -> list[Barrier]:
        """``extra``, every arm's zone and wall rows, then the instrument rows."""
        contract = self.contract
        specs = contract.zone_specs() if self.zones else []
        out: list[Barrier] = list(extra)
        for i, geo in enumerate(self.geometry):
            ws = contract.arm_workspace(i) if self.workspace else None
            out.extend(spatial_barriers(specs, geometry=geo, workspace=ws, margin=self.margin,
                                        state_indices=tuple(range(3 * i, 3 * i + 3))))
        self._exempt = key = self.exempt_key()
        exempt = np.frombuffer(key, dtype=bool).reshape(3, 3) if len(self.pairs) == 1 else None
        for _, _, pair in self.pairs:
            out.extend(instrument_barriers(pair, exempt))
        return out
