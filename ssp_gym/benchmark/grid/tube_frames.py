"""The behavioural tube's frame against the number of demonstrations (RESULTS.md's row pair).

One grid (the ``tube_frames`` profile, ``ssp_gym/benchmark/profiles/tube_frames.toml``: SSP-CLF
and the shipped SSP-DP and SSP-DEX under the joint QP, every task and default zone shape) is run
once per ``[task_space]`` variant: the tube in the world frame (``"absolute"``) or the task frame
(``"task"``, :mod:`ssp_gym.wrappers.task_space`), around 100 or 1000 scripted demonstrations. Every
variant's cells share one output directory (a cell's file is keyed by its settings; both frames
read the same demonstration datasets). :func:`frames_summary` reads them back,
:func:`frames_section` writes the Markdown of ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import copy
import statistics
from pathlib import Path
from typing import Any

from ssp_gym.benchmark.grid.config import BenchmarkConfig
from ssp_gym.benchmark.grid.report import rollout_rows, summarise
from ssp_gym.benchmark.grid.runner import cached_cells

__all__ = ["DEMOS", "FIELDS", "FRAMES", "frames_section", "frames_summary", "frame_variant"]

#: The ``[task_space]`` variants, in the order of the table.
FRAMES = ("absolute", "task")
DEMOS = (100, 1000)
#: What each variant reports, averaged over its cells.
FIELDS = ("success", "success_no_violation", "collision", "relaxed")
#: A cell whose success without violation is this much below the task frame's at the same
#: number of demonstrations is listed under the table.
SHORTFALL = 0.05


def frame_variant(base: BenchmarkConfig, frame: str, demos: int) -> BenchmarkConfig:
    """``base`` with the behavioural tube in ``frame`` around ``demos`` demonstrations."""
    cfg = copy.deepcopy(base)
    cfg.task_space = {**cfg.task_space, "frame": frame, "demos": demos}
    return cfg


def frames_summary(base: BenchmarkConfig, out: str | Path) -> dict[str, Any]:
    """Per variant and policy the means over the cells of :data:`FIELDS`, and every cell's.

    Raises:
        SystemExit: a variant's cell is missing from ``out`` (run the grid first).
    """
    rows, cells = [], []
    for frame in FRAMES:
        for demos in DEMOS:
            cfg = frame_variant(base, frame, demos)
            done, missing = cached_cells(cfg, out)
            if missing:
                raise SystemExit(f"{out} lacks {len(missing)} cells of frame={frame} "
                                 f"demos={demos} (e.g. {missing[0]}): run "
                                 "benchmarks/tube_frames.py again")
            per_cell = summarise(rollout_rows(done))
            for algo in cfg.policies:
                mine = [r for r in per_cell if r["algo"] == algo]
                rows.append({"frame": frame, "demos": demos, "algo": algo,
                             "method": mine[0]["method"], "cells": len(mine),
                             "episodes": sum(r["rollouts"] for r in mine),
                             **{k: statistics.fmean(r[k] for r in mine) for k in FIELDS}})
            cells += [{"frame": frame, "demos": demos,
                       **{k: r[k] for k in ("zone", "task", "algo", "method", "rollouts",
                                            *FIELDS)}} for r in per_cell]
    return {"profile": base.name, "tasks": list(base.tasks), "zones": list(base.zones),
            "seeds": list(base.seeds), "rollouts": base.rollouts,
            "radius": base.task_space_settings["radius"], "rows": rows, "cells": cells}


def _outcome(row: dict[str, Any]) -> str:
    return (f"{row['success']:.2f} / {row['success_no_violation']:.2f} / "
            f"{row['collision']:.2f}")


def frames_section(data: dict[str, Any], command: str) -> list[str]:
    """The Markdown lines of the row pair (a heading, the table, what it shows) from
    :func:`frames_summary`'s ``data``; ``command`` is what produced it."""
    rows = {(r["frame"], r["demos"], r["algo"]): r for r in data["rows"]}
    algos = list(dict.fromkeys(r["algo"] for r in data["rows"]))
    names = {"absolute": "World frame (absolute)", "task": "Task frame (transferred)"}
    lines = [
        "", "### The tube's frame and the number of demonstrations", "",
        f"Produced by `{command}`: SSP rows of the joint QP with the behavioural tube "
        f"(radius {data['radius']:g} scaled units) in the world frame, where a demonstration "
        "covers only goals near its own, or in the task frame (positions relative to the "
        "object, goal or peg of the current phase, the phase itself, "
        "`TaskSpaceWrapper(frame=\"task\")`, the default), around 100 or 1000 zone-free "
        f"scripted demonstrations per task; {len(data['tasks'])} tasks x "
        f"{', '.join(data['zones'])}, seeds {data['seeds']} x {data['rollouts']} rollouts per "
        "cell; DP and DEX are the shipped pretrained policies "
        "(`ssp_gym.policies.load_pretrained`). Each entry: success / success without "
        "violation / collision rate, the mean over the policy's cells.", "",
        "| Tube | Policy | " + " | ".join(f"{d} demonstrations" for d in DEMOS) + " |",
        "|---|---|" + "--:|" * len(DEMOS),
    ]
    for algo in algos:
        for frame in FRAMES:
            method = rows[(frame, DEMOS[0], algo)]["method"]
            lines.append(f"| {names[frame]} | {method} | " + " | ".join(
                _outcome(rows[(frame, d, algo)]) for d in DEMOS) + " |")
    cells = {(c["frame"], c["demos"], c["algo"], c["task"], c["zone"]): c for c in data["cells"]}
    def behind(c: dict[str, Any], other: str) -> bool:
        mate = cells[(other, c["demos"], c["algo"], c["task"], c["zone"])]
        # (a tolerance of rounding: one episode of 20 is exactly SHORTFALL)
        return mate["success_no_violation"] - c["success_no_violation"] > SHORTFALL + 1e-9

    short = [c for c in data["cells"] if c["frame"] == "absolute" and behind(c, "task")]
    worse = [c for c in data["cells"] if c["frame"] == "task" and behind(c, "absolute")]
    hits = sum(c["collision"] > 0 for c in data["cells"])
    text = (f"What it shows: cells with a collision: {hits} of {len(data['cells'])}. ")
    if short:
        text += ("Cells where the world-frame tube does worse than the task frame at the same "
                 f"number of demonstrations (by more than {SHORTFALL:g} in success without "
                 "violation): " + ", ".join(
                     f"{c['method']} {c['task']} {c['zone']} {c['demos']} demonstrations "
                     f"{c['success_no_violation']:.2f} (task frame "
                     f"{cells[('task', c['demos'], c['algo'], c['task'], c['zone'])]['success_no_violation']:.2f})"  # noqa: E501
                     for c in short) + ". ")
    else:
        text += ("The world-frame tube holds no policy short of the task frame's success in any "
                 f"cell by more than {SHORTFALL:g}. ")
    if worse:
        text += ("Cells where the task frame does worse by more than "
                 f"{SHORTFALL:g}: " + ", ".join(
                     f"{c['method']} {c['task']} {c['zone']} {c['demos']} demonstrations "
                     f"{c['success_no_violation']:.2f}" for c in worse) + ".")
    else:
        text += f"The task frame is never worse than the world frame by more than {SHORTFALL:g}."
    text += (" (The tables above this one come from the run named at the top of this file, with "
             "the tube it names.)")
    return lines + ["", text, ""]
