"""The pieces of :class:`~ssp_gym.wrappers.core.FilterCore`: one system's state, the hooks later
work plugs in through, and how a batch lays out per-system rows.

* :class:`SystemState`: what the core keeps per system (a per-env wrapper has one, a vector
  filter one per sub-env): the measured state, the bound adaptation, the plant identification,
  the deadlock escape, the episode statistics, the bounds its rows use.
* :func:`batch_rows`: a batch's rows from per-system barrier lists (spatial rows padded, then
  behavioural rows padded), and :class:`BatchSystemRows`: one system of a batched filter as the
  deadlock escape sees a single filter.
* :func:`monitor_state_map`: where the filter's state sits in an uncertainty monitor's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from ssp_gym.safety import (
    Barrier,
    BatchSafetyFilter,
    FilterResult,
    InactiveBarrier,
    PerSystemBarrier,
)
from ssp_gym.safety.barriers import flatten_barriers
from ssp_gym.wrappers.adapt import BoundAdapter
from ssp_gym.wrappers.escape import DeadlockEscape
from ssp_gym.wrappers.stats import EpisodeSafetyStats

__all__ = ["BatchSystemRows", "SystemState", "batch_rows", "monitor_state_map"]


class SystemState:
    """What the core keeps for one system between steps."""

    __slots__ = ("index", "state", "error", "adapter", "tracking", "escape", "stats", "braking",
                 "warned", "dirty", "inflated", "transition", "e_sdot", "e_s", "gain", "rows",
                 "spatial", "real", "solve_time")

    def __init__(self, index: int, adapter: BoundAdapter | None,
                 e_sdot: np.ndarray | None, e_s: np.ndarray | None) -> None:
        self.index = index
        #: The measured state (``None``: not read yet, or unreadable: ``error`` says why).
        self.state: np.ndarray | None = None
        self.error: str | None = None
        self.adapter = adapter
        #: The plant identification (:mod:`ssp_gym.wrappers.online`; ``None``: none).
        self.tracking: Any = None
        self.escape = DeadlockEscape()
        self.stats = EpisodeSafetyStats()
        self.braking = False  # the episode started inside a zone (unsafe_start="brake")
        self.warned = False  # "violated" was warned about in this episode
        self.dirty = False  # the bounds must be recomputed before the next QP
        self.inflated = False  # the bounds of the last QP were above the calibrated ones
        #: The last step's ``(s0, f(s0) + g(s0) a, g(s0) a)`` for the adaptation.
        self.transition: tuple[np.ndarray, ...] | None = None
        #: The bounds and gain of this system's rows before a step's identified growth (a
        #: single filter holds them too).
        self.e_sdot, self.e_s, self.gain = e_sdot, e_s, 1.0
        #: What the deadlock escape filters with (the single filter, or a BatchSystemRows).
        self.rows: Any = None
        #: Index of the real spatial rows among the filter's rows (``None``: all rows are).
        self.spatial: np.ndarray | None = None
        #: Which rows are real for this system (``None``: all; padding rows are not).
        self.real: np.ndarray | None = None
        self.solve_time = 0.0

    def start(self) -> None:
        """Forget the last episode (statistics, escape, adaptation)."""
        self.stats.reset()
        self.escape.reset()
        self.braking = False
        self.warned = False
        self.transition = None
        self.error = None
        if self.adapter is not None:
            self.adapter.reset()
            self.inflated = False


class BatchSystemRows:
    """System ``i`` of a :class:`~ssp_gym.safety.BatchSafetyFilter` as a single filter looks
    to :class:`~ssp_gym.wrappers.escape.DeadlockEscape`: its barriers in row order (padding
    rows are :class:`~ssp_gym.safety.InactiveBarrier`), the gain and box, the gradients of its
    last rows and a re-solve of its QP for another nominal."""

    def __init__(self, batch: BatchSafetyFilter, i: int, barriers: list[Barrier]) -> None:
        self.batch = batch
        self.i = i
        self.barriers = barriers
        self.gamma = batch.single.gamma
        self.low, self.high = batch.low, batch.high

    def last_gradients(self) -> np.ndarray:
        """``grad b (r, n)`` of this system's rows at its last state."""
        return self.batch.last_gradients(self.i)

    def refilter(self, a_des: np.ndarray) -> FilterResult:
        """This system's last QP for the nominal ``a_des``."""
        return self.batch.refilter(self.i, a_des)


def batch_rows(per_system: Sequence[Sequence[Barrier]],
               ) -> tuple[list[PerSystemBarrier], np.ndarray, np.ndarray]:
    """The rows of a batch from each system's barriers: the spatial ones first (system ``i``'s
    ``k``-th spatial barrier in row ``k``), padded with always-satisfied rows to the longest
    list, then the behavioural ones likewise. Returns the rows, ``real (N, r)`` (which rows are a
    system's own) and ``spatial (r,)`` (which rows are spatial)."""
    lists = [flatten_barriers(list(b)) if len(b) else [] for b in per_system]
    spatial = [[b for b in bars if not b.behavioural] for bars in lists]
    behavioural = [[b for b in bars if b.behavioural] for bars in lists]
    rows: list[PerSystemBarrier] = []
    real_cols: list[np.ndarray] = []
    for group, flag in ((spatial, False), (behavioural, True)):
        width = max((len(g) for g in group), default=0)
        for k in range(width):
            members = [g[k] if k < len(g) else None for g in group]
            first = next(m for m in members if m is not None)
            rows.append(PerSystemBarrier([
                InactiveBarrier(first.state_indices, behavioural=flag) if m is None else m
                for m in members]))
            real_cols.append(np.array([m is not None for m in members]))
    real = np.stack(real_cols, axis=1) if real_cols else np.zeros((len(lists), 0), dtype=bool)
    return rows, real, np.array([not r.behavioural for r in rows], dtype=bool)


def monitor_state_map(model: Any, monitor_indices: Sequence[int] | None,
                      monitor_n_state: int) -> np.ndarray:
    """Where each entry of the filter's state (``model``'s) sits in an
    :class:`~ssp_gym.wrappers.UncertaintyMonitorWrapper`'s state (observation entries
    ``monitor_indices`` of ``monitor_n_state``); ``ValueError`` when the monitor's model does
    not cover the filter's state."""
    mine = getattr(model, "state_indices", None)
    theirs = list(monitor_indices or [])
    if mine is None and not theirs and monitor_n_state == model.n_state:
        mine = theirs = list(range(model.n_state))  # same state coordinates
    if mine is None or not set(mine) <= set(theirs):
        raise ValueError(
            "the UncertaintyMonitorWrapper's model does not cover the filter's state "
            f"(filter reads observation {mine}, monitor {theirs}); give both the same dynamics"
        )
    return np.array([theirs.index(i) for i in mine])
