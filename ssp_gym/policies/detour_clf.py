"""A CLF path follower whose target passes the waypoints a no-go zone blocks.

The plain :class:`~ssp_gym.policies.CLFPolicy` moves on to the next waypoint only once the tip is
within ``sqrt(delta)`` of the current one. A waypoint inside (or just outside) a zone can never
be reached by a filtered tool, so under a safety filter the plain follower stalls at the zone
surface. :class:`DetourCLFPolicy` is the same CLF-QP, but while its current waypoint is blocked
its target is the point ``NOMINAL_LOOKAHEAD`` beyond the tool's progress along the path, at most
``DETOUR_REACH`` from the tool (so the CLF action stays inside the action box and points at the
target instead of being clipped entry by entry). The filter's deadlock escape then carries the
tool round the zone and the plain follower takes over behind it. The zones only move the
nominal's target: safety still comes from the filter alone. Without zones it is exactly
:class:`~ssp_gym.policies.CLFPolicy`.

>>> import gymnasium as gym, ssp_gym
>>> env = gym.make("SSP/PathFollow-v0", path="straight", nogo="sphere")
>>> pol = DetourCLFPolicy(env)
>>> obs, _ = env.reset(seed=0)
>>> pol.predict(obs)[0].shape
(5,)
"""

from __future__ import annotations

import numpy as np

from ssp_gym.envs.plan import ReferencePlan
from ssp_gym.envs.tasks.path_follow import LOOKAHEAD
from ssp_gym.policies.clf_policy import CLFPolicy
from ssp_gym.safety import CLFPathFollower

__all__ = ["BLOCKED_CLEARANCE", "DETOUR_REACH", "NOMINAL_LOOKAHEAD", "DetourCLFPolicy"]

#: A waypoint whose signed distance to a zone is below this (metres) counts as blocked.
BLOCKED_CLEARANCE = 0.003
#: How far beyond the tool's progress the detour target lies (metres; the env's look-ahead).
NOMINAL_LOOKAHEAD = LOOKAHEAD
#: The detour target is at most this far from the tool (metres).
DETOUR_REACH = 0.005


class DetourCLFPolicy(CLFPolicy):
    """:class:`~ssp_gym.policies.CLFPolicy` whose target passes waypoints blocked by a zone.

    While the follower's current waypoint lies within ``BLOCKED_CLEARANCE`` of one of
    ``env.unwrapped.zones``, its waypoint index jumps to the point ``NOMINAL_LOOKAHEAD`` beyond
    the tool's progress along the path (the observation's progress entry), and if that one is
    blocked too the CLF-QP tracks the point ``DETOUR_REACH`` from the tool towards it. Otherwise
    (and always without zones) it is the plain CLF follower. Takes the arguments of
    :class:`~ssp_gym.policies.CLFPolicy`.
    """

    def _new_episode(self, plan: ReferencePlan) -> None:
        super()._new_episode(plan)
        path = plan.waypoints
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        self._arclen = np.concatenate(([0.0], np.cumsum(seg)))
        zones = list(getattr(self.env.unwrapped, "zones", None) or [])
        if zones:
            sd = np.min([z.signed_distance(path) for z in zones], axis=0)
            self._blocked = sd < BLOCKED_CLEARANCE
        else:
            self._blocked = np.zeros(len(path), dtype=bool)
        m = self._model.n_action
        self._detour = CLFPathFollower(path[:1].copy(), -np.ones(m), np.ones(m), beta=self.beta,
                                       c=self.c, delta=self.delta, state_indices=self._pos,
                                       saturation=self.step_saturation)
        self.detouring = False

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        path = self._sync_plan().waypoints
        follower = self._followers[0]
        self.detouring = False
        if self._phase == 0 and follower.index is not None and self._blocked[follower.index]:
            progress = float(obs["observation"][0, -2]) * float(self._arclen[-1])
            k = int(np.searchsorted(self._arclen, progress + NOMINAL_LOOKAHEAD))
            follower.index = max(follower.index, min(k, len(path) - 1))
            if self._blocked[follower.index]:
                s = np.asarray(obs["observation"][0][self._state_idx], dtype=np.float64)
                x = s[self._pos]
                d = path[follower.index] - x
                dist = float(np.linalg.norm(d))
                self._detour.path[0] = x + d * min(1.0, DETOUR_REACH / max(dist, 1e-12))
                self._detour.index = 0
                res = self._detour.act(s, self._model)
                action = np.zeros(5)
                action[self._action_idx] = res.action
                yaw = float(obs["observation"][0, 5])
                action[3] = self._yaw_command(float(self.plan.yaw[follower.index]), yaw)
                action[4] = self._jaw
                self.detouring = True
                return action[None]
        return super()._act(obs, deterministic)

