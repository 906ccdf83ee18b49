"""Deadlock escape: steer a nominal action that heads straight into a zone around it.

A nominal action that heads straight at a zone is projected onto the zone's tangent plane with
nothing left of it: the CBF-QP stalls at the zone. When the QP's action keeps less than
:data:`STALL_PROGRESS` of the nominal's progress and the nominal heads into the most
constraining spatial barrier within :data:`HEAD_ON_START` of head-on, a tangential component
(around a cylinder's axis, horizontally around a sphere) of the nominal's size is added to the
*nominal* and the QP is solved again. This goes on while the QP keeps intervening and the
nominal still heads into that barrier within :data:`HEAD_ON_KEEP` (a hysteresis, so that a
nominal that turns back and forth near the start threshold does not switch the escape on and
off every step). The QP's safety rows are untouched: the second QP reuses the first one's rows
(:meth:`~ssp_gym.safety.SafetyFilter.refilter`) and the applied action is still the QP's. The
sense of rotation is the side with more room to the workspace walls :data:`SIDE_PROBE` along
the tangent; it flips after :data:`STALL_FLIP_STEPS` stalled steps.

**Several arms** (``bind(..., blocks=...)``: each arm's tip is three state entries driven by
the same three action entries, as in :mod:`ssp_gym.wrappers.multi_arm`): the arm that keeps the
least of its nominal's progress is the one escaped; the most constraining barrier, the tangent
and the side probe are taken on its entries, the other arms' nominal left as it is.
"""

from __future__ import annotations

import math

import numpy as np

from ssp_gym.safety import FilterResult, HalfSpace, InactiveBarrier, SafetyFilter

__all__ = [
    "DeadlockEscape",
    "HEAD_ON_KEEP",
    "HEAD_ON_START",
    "SIDE_PROBE",
    "STALL_FLIP_STEPS",
    "STALL_PROGRESS",
    "STALL_SPEED",
]

#: The escape starts when the QP's action keeps less than this share of the nominal's progress.
STALL_PROGRESS = 0.3
#: ... and the nominal heads into the barrier with ``cos(angle to the inward normal)`` above this
#: (60 degrees from head-on).
HEAD_ON_START = 0.5
#: Once escaping, it goes on while the cosine stays above this (84 degrees from head-on).
HEAD_ON_KEEP = 0.1
#: A step counts as stalled when the escaped action's speed is below this share of the nominal's.
STALL_SPEED = 0.15
#: After this many stalled steps in a row the sense of rotation flips.
STALL_FLIP_STEPS = 5
#: How far along the escape tangent the walls are probed to pick the side (metres): about a
#: zone's radius, so that a zone touching a wall is left on the open side.
SIDE_PROBE = 0.03
#: The probed rooms must differ by this much (metres) for the walls to pick the side, and the
#: closer wall be within ``SIDE_CLOSE`` of the probe; else the nominal's side is taken.
SIDE_DIFFERENCE = 1e-3
SIDE_CLOSE = 0.01

_VERTICAL = np.array([0.0, 0.0, 1.0])
_X_AXIS = np.array([1.0, 0.0, 0.0])


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a 1-D array (what ``np.linalg.norm`` computes, with less overhead)."""
    return math.sqrt(float(v @ v))


def _cross(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``np.cross`` of two 3-vectors, with less overhead."""
    u0, u1, u2 = u.tolist()
    v0, v1, v2 = v.tolist()
    return np.array((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0))


class DeadlockEscape:
    """The escape of one filter (module docstring); :meth:`bind` it to each new filter."""

    def __init__(self) -> None:
        self.rows = np.zeros(0, dtype=int)
        self.barriers: list = []
        self.walls: list = []
        self.enabled = False
        #: Each arm's state entries (= its entries of the QP's action); one arm: ``[0:3]``.
        self.blocks: tuple[slice, ...] = (slice(0, 3),)
        self.block = self.blocks[0]
        self.reset()

    def reset(self) -> None:
        """Forget the escape state (new episode)."""
        self.sign = 0.0
        self.stalled = 0
        self.escaping = False

    def bind(self, filt: SafetyFilter, enabled: bool,
             blocks: tuple[slice, ...] | None = None) -> None:
        """Use ``filt``'s barriers: zone rows can be escaped, wall rows pick the side
        (``blocks``: each arm's entries, module docstring; default one arm, ``[0:3]``).

        ``filt`` is a :class:`~ssp_gym.safety.SafetyFilter` or anything with its ``barriers``,
        ``gamma``, ``low``, ``high``, ``last_gradients()`` and ``refilter()`` (one system of a
        batched filter: :class:`~ssp_gym.wrappers.core_parts.BatchSystemRows`, whose padding
        rows are skipped)."""
        self.rows = np.array([
            i for i, b in enumerate(filt.barriers)
            if not b.behavioural and not isinstance(b, (HalfSpace, InactiveBarrier))
            and not getattr(b, "couples_arms", False)
        ], dtype=int)
        self.barriers = [filt.barriers[i] for i in self.rows]
        self.walls = [(b, list(b.state_indices)) for b in filt.barriers if isinstance(b, HalfSpace)]
        self.enabled = bool(enabled) and bool(self.barriers)
        self.blocks = (slice(0, 3),) if blocks is None else tuple(blocks)
        if not self.escaping:
            self.block = self.blocks[0]

    def step(self, filt: SafetyFilter, s: np.ndarray, a_des: np.ndarray, f: np.ndarray,
             g: np.ndarray, result: FilterResult, intervened: bool) -> FilterResult | None:
        """The re-filtered result when this step escapes, else ``None`` (``result``: the first
        QP's, at state ``s`` with model ``f``, ``g``)."""
        if not (self.enabled and intervened and result.status == "ok"):
            self.escaping = False
            return None
        if not self.escaping:  # the arm that keeps the least of its nominal's progress
            best = None
            for blk in self.blocks:
                sp2 = float(a_des[blk] @ a_des[blk])
                prog = float(result.action[blk] @ a_des[blk]) / sp2 if sp2 > 0 else 1.0
                if best is None or prog < best[0]:
                    best = (prog, blk)
            progress, self.block = best
            if not progress < STALL_PROGRESS:
                return None
        blk = self.block
        speed2 = float(a_des[blk] @ a_des[blk])
        a_esc, self.escaping = self._steer(filt, s, a_des, f, g, result.barrier_values)
        if not self.escaping:
            return None
        first_time = result.solve_time
        result = filt.refilter(a_esc)  # same state: same rows, new nominal
        result.solve_time += first_time  # both QPs of this step
        act3 = result.action[blk]
        slow = math.sqrt(float(act3 @ act3)) < STALL_SPEED * math.sqrt(speed2)
        self.stalled = self.stalled + 1 if slow else 0
        return result

    def _steer(self, filt: SafetyFilter, s: np.ndarray, a: np.ndarray, f: np.ndarray,
               g: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, bool]:
        """The nominal with a tangential component added, and whether it was."""
        blk = self.block
        speed = math.sqrt(float(a[blk] @ a[blk]))
        if speed < 1e-9 or a.size < 3:
            return a, False
        sdot = f + g @ a
        rows = self.rows
        grads = filt.last_gradients()[rows]
        rates = grads @ sdot
        rates += filt.gamma * values[rows]
        k = int(rates.argmin())  # the first of the most negative rates
        if not rates[k] < 0.0:
            return a, False
        worst = self.barriers[k]
        worst_grad = grads[k]  # the barrier's gradient on the full state
        normal = g.T @ worst_grad  # action direction that increases b
        nn = _norm(normal)
        if nn < 1e-12:
            return a, False
        normal /= nn
        if len(self.blocks) == 1:  # one arm: over the whole action (yaw included)
            inward = -float(a @ normal) / _norm(a)
        else:  # the escaped arm's own heading
            inward = -float(a[blk] @ normal[blk]) / speed
        if inward < (HEAD_ON_KEEP if self.escaping else HEAD_ON_START):
            return a, False  # glancing: the QP slides along by itself
        axis = getattr(worst, "axis", _VERTICAL)
        tangent = np.zeros_like(a)
        tangent[blk] = _cross(worst_grad[blk], axis)
        if _norm(tangent[blk]) < 1e-9 * max(_norm(worst_grad), 1e-30):
            tangent[blk] = _cross(worst_grad[blk], _X_AXIS)
        tangent -= (tangent @ normal) * normal
        tn = _norm(tangent)
        if tn < 1e-12:
            return a, False
        tangent /= tn
        flip = self.stalled >= STALL_FLIP_STEPS
        if self.sign == 0.0 or flip:
            self.sign = self._side(s, a, tangent, flip)
            self.stalled = 0
        out = a + self.sign * speed * tangent
        return np.minimum(np.maximum(out, filt.low), filt.high), True

    def _side(self, s: np.ndarray, a: np.ndarray, tangent: np.ndarray, flip: bool) -> float:
        """Sense of rotation: the side with more room to the walls (then the nominal's side);
        after a stall, the other sense."""
        if flip:
            return -self.sign
        room = []
        for sign in (1.0, -1.0):
            probe = s.copy()
            probe[self.block] += sign * SIDE_PROBE * tangent[self.block]
            walls = [w.point_all(probe[sl])[0] for w, sl in self.walls]
            room.append(min(walls) if walls else np.inf)
        if abs(room[0] - room[1]) > SIDE_DIFFERENCE and min(room) < SIDE_CLOSE:
            return 1.0 if room[0] > room[1] else -1.0
        return 1.0 if float(tangent @ a) >= 0 else -1.0
