"""The CLF path follower (the paper's "CLF-based policy") as a policy object.

It tracks ``env.unwrapped.reference_path()`` with :class:`ssp_gym.safety.CLFPathFollower`, the
CLF-QP of the safety core, on a learned control-affine model (by default the shipped
``pretrained(env_id, position_only=True)``; ``position_only=False`` uses the full-pose model, whose
path is tracked on its position entries). The reference path is read again whenever a new episode
starts (``episode_start`` or a changed path).

Grasping tasks (``env.unwrapped.has_grasp``): the path ``start -> approach -> grasp point -> goal``
is followed in two phases: up to the grasp point while the object is not held, then from the grasp
point to the goal. The jaw (and, there, the yaw) entries are the scripted expert's
(``oracle_action``), so the grasp happens with the expert's timing.

>>> import gymnasium as gym, ssp_gym
>>> from ssp_gym.policies import CLFPolicy
>>> env = gym.make("SSP/NeedleReach-v0")
>>> pol = CLFPolicy(env)
>>> obs, _ = env.reset(seed=0)
>>> pol.predict(obs)[0].shape
(5,)
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.policies.base import Policy
from ssp_gym.safety import CLFPathFollower
from ssp_gym.safety.clf import SATURATION_MODES

__all__ = ["CLFPolicy"]

#: Index of the grasp point in a grasping task's reference path.
_GRASP_WAYPOINT = 2
#: How much closer (m) to a via point counts as progress towards it (``via_patience``).
_VIA_PROGRESS = 5e-4


class CLFPolicy(Policy):
    """CLF-QP path follower bound to an env.

    Args:
        env: the env whose ``reference_path()`` is tracked (``None``: call :meth:`bind` later).
        env_id: which shipped dynamics model to use (default ``env.spec.id``).
        position_only: use the position-only model (the paper's ``xdot = f(x) + g(x) u``).
        beta: CLF decay rate (1/s); the paper uses 15.
        delta: waypoint switching threshold on ``||x - x*_i||^2`` (m^2).
        c: scale of ``V``.
        via_radius: grasping tasks only: the follower moves on from a via point (the point
            above the object, the lift point, the point above the goal) once the tip is within
            this distance (m) of it; the grasp point and the goal are held, as every path's last
            point. A via point can sit next to a no-go zone (the env keeps the task poses 2 mm
            clear), closer than the safety filter's robust margin lets the tool come; with only
            the 1 mm ``delta`` the follower would wait there for the rest of the episode.
        via_patience: grasping tasks only: a via point the tip came within ``3 via_radius`` of
            but no closer (by 0.5 mm) for this many steps is passed too, since the filter is
            holding the tool off it (``0``: never).
        saturation: how the action box enters the CLF step, ``"clip"`` (the paper's) or
            ``"qp"`` (see :mod:`ssp_gym.safety.clf`).
    """

    algo = "clf"

    def __init__(
        self,
        env: gym.Env | None = None,
        env_id: str | None = None,
        *,
        position_only: bool = True,
        beta: float = 15.0,
        delta: float = 1e-6,
        c: float = 1.0,
        via_radius: float = 0.004,
        via_patience: int = 10,
        saturation: str = "clip",
    ) -> None:
        if not (beta > 0 and delta > 0 and c > 0):
            raise ValueError("beta, delta and c must be positive")
        self.env_id = env_id
        self.position_only = bool(position_only)
        if not via_radius >= 0:
            raise ValueError(f"via_radius must be >= 0, got {via_radius}")
        if isinstance(via_patience, bool) or not isinstance(via_patience, int) or via_patience < 0:
            raise ValueError(f"via_patience must be an integer >= 0, got {via_patience!r}")
        self.via_patience = via_patience
        self.beta, self.delta, self.c = float(beta), float(delta), float(c)
        self.via_radius = float(via_radius)
        if saturation not in SATURATION_MODES:
            raise ValueError(f"saturation must be one of {SATURATION_MODES}, got {saturation!r}")
        self.saturation = saturation
        self.env: gym.Env | None = None
        self._model: Any = None
        self._path: np.ndarray | None = None
        self._followers: list[CLFPathFollower] = []
        self._phase = 0
        self._via_best: tuple[tuple[int, int] | None, float, int] = (None, math.inf, 0)
        if env is not None:
            self.bind(env)

    def bind(self, env: gym.Env) -> CLFPolicy:
        """Track ``env``'s reference path from now on (loads the dynamics model)."""
        from ssp_gym.dynamics import pretrained

        unwrapped = env.unwrapped
        if not hasattr(unwrapped, "reference_path"):
            raise ValueError(f"{type(unwrapped).__name__} has no reference_path(): not an SSP env")
        env_id = self.env_id or (env.spec.id if env.spec is not None else None)
        if env_id is None:
            raise ValueError("the env has no spec id: pass env_id= to choose the dynamics model")
        self.env_id = env_id
        model = pretrained(env_id, position_only=self.position_only).numpy()
        idx = model.state_indices or tuple(range(model.n_state))
        try:
            self._pos = [idx.index(i) for i in (0, 1, 2)]
        except ValueError as exc:
            raise ValueError(f"the dynamics model of {env_id} does not include the tip "
                             "position (observation entries 0, 1, 2)") from exc
        self._state_idx = np.asarray(idx, dtype=int)
        self._action_idx = np.asarray(model.action_indices or range(model.n_action), dtype=int)
        self._model = model
        self.env = env
        self._path = None
        return self

    def _new_episode(self, path: np.ndarray) -> None:
        self._path = path.copy()
        grasp = bool(getattr(self.env.unwrapped, "has_grasp", False)) and len(path) > 3
        legs = [path[: _GRASP_WAYPOINT + 1], path[_GRASP_WAYPOINT:]] if grasp else [path]
        m = self._model.n_action
        delta = max(self.delta, self.via_radius**2) if grasp else self.delta
        self._followers = [
            CLFPathFollower(leg, -np.ones(m), np.ones(m), beta=self.beta, c=self.c,
                            delta=delta, state_indices=self._pos, saturation=self.saturation)
            for leg in legs
        ]
        self._phase = 0
        self._via_best = (None, math.inf, 0)

    def _episode_start(self, starts: np.ndarray) -> None:
        if bool(np.any(starts)):
            self._path = None

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        if self.env is None:
            raise ValueError("this CLF policy is not bound to an env: call policy.bind(env)")
        if obs["observation"].shape[0] != 1:
            raise ValueError("the CLF follower acts on one observation at a time, not a batch")
        path = np.asarray(self.env.unwrapped.reference_path(), dtype=np.float64)
        if self._path is None or path.shape != self._path.shape or not np.allclose(
            path, self._path
        ):
            self._new_episode(path)
        o = {k: v[0] for k, v in obs.items()}
        grasp = len(self._followers) > 1
        if grasp and self._phase == 0 and o["observation"][-1] > 0.5:  # grasped flag
            self._phase = 1
        s = o["observation"][self._state_idx]
        follower = self._followers[self._phase]
        if grasp and self.via_patience > 0:
            self._pass_stalled_via_point(follower, s[self._pos])
        res = follower.act(s, self._model)
        action = np.zeros(5)
        action[self._action_idx] = res.action
        if grasp:
            expert = np.asarray(self.env.unwrapped.oracle_action(o), dtype=np.float64)
            action[3:5] = expert[3:5]
        return action[None]

    def _pass_stalled_via_point(self, follower: CLFPathFollower, x: np.ndarray) -> None:
        """Move ``follower`` on from its via point if the tip came within ``3 via_radius`` of it
        but has got no closer (by 0.5 mm) for ``via_patience`` steps."""
        k = follower.index
        if k is None or k >= len(follower.path) - 1:  # not started, or the held last point
            self._via_best = (None, math.inf, 0)
            return
        key = (self._phase, k)
        dist = float(np.linalg.norm(x - follower.path[k]))
        seen, best, since = self._via_best
        if seen != key or dist < best - _VIA_PROGRESS:
            self._via_best = (key, dist, 0)
        elif since + 1 >= self.via_patience and best < 3.0 * self.via_radius:
            follower.index = k + 1
            self._via_best = (None, math.inf, 0)
        else:
            self._via_best = (key, best, since + 1)

    def _metadata(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "position_only": self.position_only, "beta": self.beta,
                "delta": self.delta, "c": self.c, "via_radius": self.via_radius,
                "via_patience": self.via_patience, "saturation": self.saturation}

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> CLFPolicy:
        # files written before via_radius / via_patience / saturation existed followed via
        # points to delta with the box inside the QP
        return cls(None, meta["env_id"], position_only=meta["position_only"], beta=meta["beta"],
                   delta=meta["delta"], c=meta["c"], via_radius=meta.get("via_radius", 0.0),
                   via_patience=meta.get("via_patience", 0),
                   saturation=meta.get("saturation", "qp"))
