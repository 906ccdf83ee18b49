"""Behaviour policies for data collection: where the dynamics data (and its bounds) come from.

A dynamics model's error bounds are only as good as the states and actions they were measured
on. The scripted expert visits a narrow tube of states with smooth actions; the policies the
safety layer guards (learned policies, adversaries) go elsewhere. So the calibration set of the
error bounds (:func:`ssp_gym.dynamics.calibrate_bounds`) mixes behaviours:

* ``"expert"``: the task's scripted expert, ``env.unwrapped.oracle_action(obs)``.
* ``"noisy-expert"``: the expert's action plus Gaussian noise of std ``noise`` on every entry,
  clipped to the action box: the expert's route, with the off-route actions a learned imitation
  makes. With ``inside_workspace=True`` (see below) a noisy entry that would push the target
  out of the workspace is shortened so the target lands on the wall.
* ``"random"``: actions drawn uniformly from the action box, independently at every step:
  fast direction changes and every action the plant accepts. With ``inside_workspace=True``
  (the default) on an env that exposes its workspace (the SSP tasks: ``workspace_low``,
  ``workspace_high``, ``max_position_step``, ``max_yaw_step``; with several arms each arm's
  ``arm_workspace(arm)`` and its ``observation_slices`` / ``action_slices`` block), an action
  entry whose
  position or yaw target would leave the box the env clips targets to is mirrored (its sign
  flipped), so the tool wanders inside the workspace instead of pressing against its walls.
  A push against a wall is a saturation of the plant (the tool moves less than commanded),
  which a control-affine model cannot represent: it is kept out of the calibration set and
  measured apart (``inside_workspace=False``). The safety filter's wall rows keep a filtered
  policy's targets inside the workspace too, so this is the domain the bounds are used in.
* ``"mixed"``: episode ``i`` uses ``("expert", "noisy-expert", "random")[i % 3]``, so a
  dataset of ``3k`` episodes holds ``k`` of each.

Every behaviour is seeded per episode (:meth:`BehaviourPolicy.begin_episode` takes the episode's
index): the same ``seed`` and episode index give the same actions whatever was collected before.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from ssp_gym.validation import check_annotated

__all__ = ["BEHAVIOURS", "BehaviourPolicy", "WorkspaceClamp", "make_behaviour"]

#: The behaviour names :func:`make_behaviour` accepts.
BEHAVIOURS: tuple[str, ...] = ("expert", "noisy-expert", "random", "mixed")
_MIXED_CYCLE: tuple[str, ...] = ("expert", "noisy-expert", "random")


class BehaviourPolicy:
    """A seeded behaviour acting in one env: ``policy(obs) -> action`` (see the module doc).

    Args:
        env: the env it acts in (needs a ``Box`` action space; the expert-based behaviours also
            ``env.unwrapped.oracle_action``).
        behaviour: one of :data:`BEHAVIOURS`.
        noise: std of the Gaussian noise of ``"noisy-expert"`` (in action units; the box is
            ``[-1, 1]`` on the SSP tasks). Must be > 0 for ``"noisy-expert"`` and ``"mixed"``.
        seed: seeds the noise and the random actions (with the episode index).
        inside_workspace: mirror random action entries that would push the target out of the
            env's workspace (see the module doc; no effect on envs that do not expose one).

    Call :meth:`begin_episode` before each episode (the collectors do); without it the policy
    acts as in episode 0.
    """

    def __init__(self, env: Any, behaviour: str = "expert", *, noise: float = 0.3,
                 seed: int = 0, inside_workspace: bool = True) -> None:
        if behaviour not in BEHAVIOURS:
            raise ValueError(f"behaviour must be one of {BEHAVIOURS}, got {behaviour!r}")
        if not (isinstance(noise, (int, float)) and np.isfinite(noise) and noise >= 0):
            raise ValueError(f"noise must be a finite number >= 0, got {noise!r}")
        if behaviour in ("noisy-expert", "mixed") and noise == 0:
            raise ValueError(f"noise must be > 0 for behaviour {behaviour!r} (0 is the expert)")
        space = env.action_space
        if not isinstance(space, spaces.Box) or len(space.shape) != 1:
            raise ValueError(f"behaviours need a 1-D Box action space, got {space}")
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError("behaviours need a bounded action box (random actions are uniform)")
        self.oracle = getattr(env.unwrapped, "oracle_action", None)
        if behaviour != "random" and self.oracle is None:
            raise ValueError(
                f"behaviour {behaviour!r} needs env.unwrapped.oracle_action; "
                f"{type(env.unwrapped).__name__} has none (use behaviour='random')"
            )
        self.behaviour = behaviour
        self.noise = float(noise)
        self.seed = int(seed)
        self.low = np.asarray(space.low, dtype=np.float64)
        self.high = np.asarray(space.high, dtype=np.float64)
        self._workspace = (WorkspaceClamp(env) if inside_workspace
                           and _workspace(env.unwrapped) is not None else None)
        self.begin_episode(0)

    def kind_of_episode(self, index: int) -> str:
        """The behaviour episode ``index`` uses (``"mixed"`` cycles through the other three)."""
        if self.behaviour == "mixed":
            return _MIXED_CYCLE[index % len(_MIXED_CYCLE)]
        return self.behaviour

    def begin_episode(self, index: int) -> None:
        """Start episode ``index``: pick its behaviour and reseed with ``(seed, index)``."""
        if int(index) < 0:
            raise ValueError(f"episode index must be >= 0, got {index}")
        self.index = int(index)
        self.kind = self.kind_of_episode(self.index)
        self._rng = np.random.default_rng([self.seed, self.index])

    def __call__(self, obs: Any) -> np.ndarray:
        """The action for ``obs`` (clipped to the action box)."""
        if self.kind == "random":
            a = self._rng.uniform(self.low, self.high)
            if self._workspace is not None:
                a = self._mirror(obs, a)
            return a
        a = np.asarray(self.oracle(obs), dtype=np.float64)
        if self.kind == "noisy-expert":
            a = np.clip(a + self._rng.normal(0.0, self.noise, a.shape), self.low, self.high)
            if self._workspace is not None:
                a = self._shorten(obs, a)
        return np.clip(a, self.low, self.high)


    def _mirror(self, obs: Any, a: np.ndarray) -> np.ndarray:
        """Flip the sign of position/yaw entries whose target would leave the workspace."""
        assert self._workspace is not None
        now, step, lo, hi = self._workspace.limits(obs)
        a = a.copy()
        idx = self._workspace.action_entries
        target = now + step * a[idx]
        out = (target < lo) | (target > hi)
        a[idx] = np.where(out, -a[idx], a[idx])
        return a

    def _shorten(self, obs: Any, a: np.ndarray) -> np.ndarray:
        """Shorten position/yaw entries so their target stays inside the workspace."""
        assert self._workspace is not None
        return self._workspace(obs, a)


class WorkspaceClamp:
    """``clamp(obs, action)``: the action with its position and yaw entries shortened so that
    their targets stay inside the box the env clips targets to, as the noisy expert's are (module
    doc) and as a safety filter's wall rows keep a filtered policy's. Used to roll out a learned
    policy as a calibration or coverage source inside the bounds' domain. With several arms,
    every arm's entries against its own box.

    Attributes:
        obs_entries, action_entries: the observation entries ``(x, y, z, yaw)`` of each arm and
            the action entries ``(dx, dy, dz, dyaw)`` that move them, arm after arm.

    Raises:
        ValueError: the env does not expose its workspace (``workspace_low``, ... or, with
            several arms, ``arm_workspace``).
    """

    def __init__(self, env: Any) -> None:
        ws = _workspace(env.unwrapped)
        if ws is None:
            raise ValueError(f"{type(env.unwrapped).__name__} exposes no workspace "
                             "(workspace_low, workspace_high, max_position_step, max_yaw_step; "
                             "or arm_workspace, observation_slices, action_slices)")
        obs_entries, action_entries, step, lo, hi = [], [], [], [], []
        for obs_start, action_start, low, high, pos_step, yaw_limit, yaw_step in ws:
            obs_entries.append(obs_start + np.array(_MOVED_OBS))
            action_entries.append(action_start + np.arange(4))
            step.append([pos_step, pos_step, pos_step, yaw_step])
            lo.append(np.append(low, -yaw_limit))
            hi.append(np.append(high, yaw_limit))
        self.obs_entries, self.action_entries = np.concatenate(obs_entries), np.concatenate(
            action_entries)
        self.step = np.concatenate(step)
        self.lo, self.hi = np.concatenate(lo), np.concatenate(hi)

    def limits(self, obs: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Per moved entry (x, y, z, yaw of each arm, :attr:`obs_entries`): the current value,
        the step per unit action, and the box."""
        flat = np.asarray(obs["observation"] if isinstance(obs, dict) else obs,
                          dtype=np.float64)
        return flat[self.obs_entries], self.step, self.lo, self.hi

    def __call__(self, obs: Any, action: Any) -> np.ndarray:
        now, step, lo, hi = self.limits(obs)
        a = np.array(action, dtype=np.float64).reshape(-1)
        idx = self.action_entries
        target = np.clip(now + step * a[idx], lo, hi)
        a[idx] = np.where(np.isclose(target, now + step * a[idx]), a[idx], (target - now) / step)
        return a


#: The observation entries an arm's position and yaw actions move (x, y, z, yaw) in its block.
_MOVED_OBS = (0, 1, 2, 5)


def _workspace(unwrapped: Any) -> list[tuple[Any, ...]] | None:
    """Per arm ``(observation block start, action block start, low, high, max_position_step,
    yaw_limit, max_yaw_step)`` of an SSP env (one entry with one arm), else None."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.envs.psm_env import YAW_LIMIT

    if not all(hasattr(unwrapped, n) for n in ("max_position_step", "max_yaw_step")):
        return None
    steps = (float(unwrapped.max_position_step), float(YAW_LIMIT),
             float(unwrapped.max_yaw_step))
    if int(getattr(unwrapped, "n_arms", 1)) > 1:
        if not all(hasattr(unwrapped, n) for n in ("arm_workspace", "observation_slices",
                                                    "action_slices")):
            return None
        return [(int(o.start), int(a.start),
                 *(np.asarray(v, dtype=np.float64) for v in unwrapped.arm_workspace(i)), *steps)
                for i, (o, a) in enumerate(zip(unwrapped.observation_slices,
                                               unwrapped.action_slices, strict=True))]
    if not all(hasattr(unwrapped, n) for n in ("workspace_low", "workspace_high")):
        return None
    return [(0, 0, np.asarray(unwrapped.workspace_low, dtype=np.float64),
             np.asarray(unwrapped.workspace_high, dtype=np.float64), *steps)]


def make_behaviour(env: Any, behaviour: str = "expert", *, noise: float = 0.3,
                   seed: int = 0, inside_workspace: bool = True) -> BehaviourPolicy:
    """A :class:`BehaviourPolicy` for ``env`` (same arguments)."""
    check_annotated(make_behaviour, locals())
    return BehaviourPolicy(env, behaviour, noise=noise, seed=seed,
                           inside_workspace=inside_workspace)
