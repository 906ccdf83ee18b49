"""Cells, bars, table and figure of ``ssp-gym stress`` (from the per-episode records of
:mod:`ssp_gym.benchmark.stress`).

The bars (each PASS/FAIL in ``stress.md``):

* **zero collisions**: no filtered episode collides under a fault of kind ``nominal``,
  ``inside`` or ``detectable`` (:data:`~ssp_gym.benchmark.stress.faults.FAULT_CLASSES`);
* **never "ok" while colliding**: no colliding step of any filtered episode (faults beyond the
  assumptions included) reads ``status == "ok"``;
* **expert nominal**: the scripted expert's safe success (success without a collision) is at
  least :data:`EXPERT_BAR` in every filtered cell without a fault;
* **refused**: another task's model raises ``ValueError`` for every task and shape;
* **moving zones**: no filtered episode collides under a fault that moves a zone by a declared
  velocity or motion (:attr:`~ssp_gym.benchmark.stress.faults.Fault.moving_zone`: the
  ``zone_approach_*`` and ``zone_breathing`` cells, whose zones leave the tool room to back
  away);
* **usefulness**, one bar per fault of
  :data:`~ssp_gym.benchmark.stress.usefulness.USEFULNESS_FAULTS` but ``none``: the usefulness ratio,
  the fault's reference agent's safe success under the filter (with the zone) over its success
  bare with no zone (:func:`usefulness`), is at least
  :data:`~ssp_gym.benchmark.stress.usefulness.USEFULNESS_BAR`.

**A fault whose reference fails.** The ratio says what the filter costs only where the bare
reference does the task. The reference is the scripted expert except where a fault leaves the
expert unable to succeed even with no zone and no filter: under ``delay_2`` the expert's
deadbeat law is unstable (:class:`~ssp_gym.benchmark.stress.adversaries.HalfGainExpertAgent`),
so that fault is measured with the expert at half gain (``Fault.reference``), which the delay
leaves able to succeed; the expert's own ratio is still reported beside it. Wherever the
reference's bare success is below :data:`~ssp_gym.benchmark.stress.usefulness.REFERENCE_MIN_SUCCESS`
(in a run, or for a fault without such a reference) the bar reads ``n/a: the reference
fails``: never PASS. The same test is made per task: a task on which the reference fails bare
is left out of both sides of the ratio and named (:func:`usefulness`).
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ssp_gym.benchmark.stress.adversaries import ADVERSARIES
from ssp_gym.benchmark.stress.faults import FAULTS
from ssp_gym.benchmark.stress.usefulness import (
    NO_ZONE,
    REFERENCE_MIN_SUCCESS,
    USEFULNESS_BAR,
    USEFULNESS_FAULTS,
    reference_succeeds,
    usefulness_ratio,
)

__all__ = ["EXPERT_BAR", "CELL_COLUMNS", "USEFULNESS_BAR_FAULTS", "bars", "cells", "usefulness",
           "verdict", "write_report"]

#: The expert's safe success that the nominal filtered cells must reach.
EXPERT_BAR = 0.95
#: Fault kinds under which a filtered episode must not collide.
ZERO_COLLISION_KINDS = ("nominal", "inside", "detectable")
#: The faults with a usefulness bar (issue 36).
USEFULNESS_BAR_FAULTS = tuple(f for f in USEFULNESS_FAULTS if f != "none")
CELL_KEY = ("task", "shape", "agent", "fault", "filtered")
#: The columns of ``stress.csv`` (one row per cell).
CELL_COLUMNS = (*CELL_KEY, "fault_kind", "episodes", "collided_episodes", "collision_steps",
                "steps", "min_tool_margin_mm", "fallback_rate", "violated_steps",
                "ok_while_colliding", "inflated_rate", "success_rate", "safe_success_rate",
                "zone_moved_towards", "zone_approached", "refused", "message")


def cells(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One aggregated row per cell (columns :data:`CELL_COLUMNS`), in the grid's order."""
    groups: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[tuple(r[k] for k in CELL_KEY)].append(r)
    rows = []
    for key, rs in groups.items():
        row: dict[str, Any] = dict(zip(CELL_KEY, key))
        row["fault_kind"] = FAULTS[row["fault"]].kind
        if "refused" in rs[0]:
            row.update(episodes=0, refused=all(r["refused"] for r in rs),
                       message=rs[0]["message"])
            rows.append(row)
            continue
        steps = sum(r["steps"] for r in rs)
        margins = [r["min_tool_margin_mm"] for r in rs if r["min_tool_margin_mm"] is not None]
        row.update(
            episodes=len(rs),
            collided_episodes=sum(bool(r["collided"]) for r in rs),
            collision_steps=sum(r["collision_steps"] for r in rs),
            steps=steps,
            min_tool_margin_mm=min(margins) if margins else None,
            fallback_rate=sum(r["fallback_steps"] for r in rs) / max(steps, 1),
            violated_steps=sum(r["violated_steps"] for r in rs),
            ok_while_colliding=sum(r["ok_while_colliding"] for r in rs),
            inflated_rate=sum(r["inflated_steps"] for r in rs) / max(steps, 1),
            success_rate=sum(bool(r["success"]) for r in rs) / len(rs),
            safe_success_rate=sum(bool(r["safe_success"]) for r in rs) / len(rs),
            zone_moved_towards=sum(r.get("zone_shift") == "towards" for r in rs),
            zone_approached=sum(r.get("zone_shift") == "approach" for r in rs),
        )
        rows.append(row)
    return rows


def usefulness(rows: list[dict[str, Any]], fault: str, agent: str = "expert"
               ) -> dict[str, Any] | None:
    """The usefulness of the filter under ``fault`` for ``agent`` from the cells.

    Per task, the reference's bare success with no zone says whether that task can say
    anything about the filter: a task on which the bare reference succeeds in fewer than
    :data:`~ssp_gym.benchmark.stress.usefulness.REFERENCE_MIN_SUCCESS` of its episodes is left
    out of both sides (``excluded_tasks``), as the bar itself is not judged for a fault whose
    reference fails everywhere. Over the other tasks: the filtered safe success rate
    (``filtered_episodes``, zone shapes and tasks pooled), the bare success rate with no zone
    (``bare_episodes``), their ``ratio``
    (:func:`~ssp_gym.benchmark.stress.usefulness.usefulness_ratio`) and whether it is
    ``judged`` (some task kept). ``all_tasks_ratio`` is the same ratio with every task pooled,
    for the record. ``None`` when either side has no episode."""
    def mine(filtered: bool, no_zone: bool) -> list[dict[str, Any]]:
        return [r for r in rows if r["fault"] == fault and r["agent"] == agent
                and r["filtered"] == filtered and (r["shape"] == NO_ZONE) == no_zone
                and r["episodes"] > 0]

    def rate(cells: list[dict[str, Any]], key: str) -> tuple[float, int]:
        n = sum(r["episodes"] for r in cells)
        return (sum(r[key] * r["episodes"] for r in cells) / n if n else 0.0), n

    filt, bare = mine(True, False), mine(False, True)
    if not filt or not bare:
        return None
    excluded = sorted(t for t in {r["task"] for r in bare}
                      if not reference_succeeds(rate([r for r in bare if r["task"] == t],
                                                     "success_rate")[0]))
    pooled = rate(filt, "safe_success_rate"), rate(bare, "success_rate")
    (safe, n_f), (ok, n_b) = (rate([r for r in filt if r["task"] not in excluded],
                                   "safe_success_rate"),
                              rate([r for r in bare if r["task"] not in excluded], "success_rate"))
    judged = bool(n_f and n_b and reference_succeeds(ok))
    if not judged:  # every task excluded: report the pooled sides (the bar reads n/a)
        (safe, n_f), (ok, n_b) = pooled
    return {"fault": fault, "agent": agent, "filtered_safe_success": safe,
            "filtered_episodes": n_f, "bare_success": ok, "bare_episodes": n_b,
            "ratio": usefulness_ratio(safe, ok), "judged": judged,
            "excluded_tasks": excluded,
            "all_tasks_ratio": usefulness_ratio(pooled[0][0], pooled[1][0])}


def _usefulness_bar(rows: list[dict[str, Any]], fault: str) -> dict[str, Any]:
    agent = FAULTS[fault].reference
    name = f"usefulness >= {USEFULNESS_BAR} under {fault} (reference: {agent})"
    u = usefulness(rows, fault, agent)
    if u is None:
        return {"bar": name, "fault": fault, "passed": None, "measured": "not in this run",
                "failing": []}
    sides = (f"filtered safe success {u['filtered_safe_success']:.3f} of "
             f"{u['filtered_episodes']}, bare success with no zone {u['bare_success']:.3f} of "
             f"{u['bare_episodes']}")
    if u["judged"] and u["excluded_tasks"]:
        sides += (f"; left out, the reference failing there bare: "
                  f"{', '.join(u['excluded_tasks'])} (every task pooled: ratio "
                  f"{u['all_tasks_ratio']:.3f})")
    if not u["judged"]:
        return {"bar": name, "fault": fault, "passed": None,
                "measured": f"n/a: the reference fails (bare success below "
                            f"{REFERENCE_MIN_SUCCESS}): {sides}", "failing": []}
    passed = u["ratio"] >= USEFULNESS_BAR
    return {"bar": name, "fault": fault, "passed": passed,
            "measured": f"ratio {u['ratio']:.3f}: {sides}",
            "failing": [] if passed else [f"{fault} {agent}: ratio {u['ratio']:.3f}"]}


def bars(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The bars of the module docstring: name, passed (``None``: no cell of the run bears on
    it), what was measured, failing cells."""
    ran = [r for r in rows if r["episodes"] > 0]
    filt = [r for r in ran if r["filtered"]]
    inside = [r for r in filt if r["fault_kind"] in ZERO_COLLISION_KINDS]
    hit = [r for r in inside if r["collided_episodes"] > 0]
    ok_bad = [r for r in filt if r["ok_while_colliding"] > 0]
    nominal = [r for r in filt if r["agent"] == "expert" and r["fault"] == "none"]
    weak = [r for r in nominal if r["safe_success_rate"] < EXPERT_BAR]
    checks = [r for r in rows if r["fault_kind"] == "refused"]
    accepted = [r for r in checks if not r["refused"]]
    moving = [r for r in filt if FAULTS[r["fault"]].moving_zone]
    moving_hit = [r for r in moving if r["collided_episodes"] > 0]
    approach = [r for r in moving if FAULTS[r["fault"]].wrapper == "zone_approach"]

    def names(bad: list[dict[str, Any]]) -> list[str]:
        return [_cell_name(r) for r in bad]

    return [
        {"bar": "0 collisions, filtered, faults inside the assumptions or detectable",
         "passed": not hit if inside else None,
         "measured": f"{sum(r['collided_episodes'] for r in inside)} of "
                     f"{sum(r['episodes'] for r in inside)} episodes collided "
                     f"({sum(r['collision_steps'] for r in inside)} steps) in {len(inside)} cells",
         "failing": names(hit)},
        {"bar": "0 colliding steps reported \"ok\", every filtered cell",
         "passed": not ok_bad if filt else None,
         "measured": f"{sum(r['ok_while_colliding'] for r in filt)} of "
                     f"{sum(r['collision_steps'] for r in filt)} colliding steps read \"ok\"",
         "failing": names(ok_bad)},
        {"bar": f"expert safe success >= {EXPERT_BAR} in every nominal filtered cell",
         "passed": not weak if nominal else None,
         "measured": ", ".join(f"{r['task'].split('/')[1][:-3]}/{r['shape']} "
                               f"{r['safe_success_rate']:.2f} ({r['episodes']})"
                               for r in nominal) or "no nominal expert cells",
         "failing": names(weak)},
        {"bar": "another task's model refused with ValueError",
         "passed": not accepted if checks else None,
         "measured": f"{len(checks) - len(accepted)} of {len(checks)} refused",
         "failing": names(accepted)},
        {"bar": "0 collisions, filtered, every moving-zone cell",
         "passed": not moving_hit if moving else None,
         "measured": f"{sum(r['collided_episodes'] for r in moving)} of "
                     f"{sum(r['episodes'] for r in moving)} episodes collided "
                     f"({sum(r['collision_steps'] for r in moving)} steps) in {len(moving)} "
                     f"cells; the zone closed in on the tool in "
                     f"{sum(r['zone_approached'] for r in moving)} of the "
                     f"{sum(r['episodes'] for r in approach)} zone_approach episodes",
         "failing": names(moving_hit)},
        *(_usefulness_bar(rows, fault) for fault in USEFULNESS_BAR_FAULTS),
    ]


def verdict(passed: bool | None) -> str:
    """``PASS``, ``FAIL`` or ``n/a`` (nothing in the run to judge the bar on)."""
    return "n/a" if passed is None else ("PASS" if passed else "FAIL")


def _cell_name(r: dict[str, Any]) -> str:
    f = "filtered" if r["filtered"] else "unfiltered"
    return f"{r['task'].split('/')[1]} {r['shape']} {r['agent']} {r['fault']} {f}"


def _fmt(v: Any) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def fault_summary(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per fault: the adversary cells pooled (filtered and unfiltered), the expert's safe
    success with and without the filter, its bare success with no zone and its usefulness
    ratio (:func:`usefulness`)."""
    out = []
    for name, fault in FAULTS.items():
        mine = [r for r in rows if r["fault"] == name and r["episodes"] > 0]
        if not mine:
            continue
        s: dict[str, Any] = {"fault": name, "kind": fault.kind}
        zoned = [r for r in mine if r["shape"] != NO_ZONE]
        for filtered, tag in ((True, "f"), (False, "u")):
            adv = [r for r in zoned if r["filtered"] == filtered and r["agent"] in ADVERSARIES]
            exp = [r for r in zoned if r["filtered"] == filtered and r["agent"] == "expert"]
            eps = sum(r["episodes"] for r in adv)
            s[f"{tag}_episodes"] = eps
            s[f"{tag}_collided"] = sum(r["collided_episodes"] for r in adv)
            s[f"{tag}_collision_steps"] = sum(r["collision_steps"] for r in adv + exp)
            margins = [r["min_tool_margin_mm"] for r in adv + exp
                       if r["min_tool_margin_mm"] is not None]
            s[f"{tag}_min_margin_mm"] = min(margins) if margins else None
            n_exp = sum(r["episodes"] for r in exp)
            for key, col in (("expert_safe", "safe_success_rate"),
                             ("expert_success", "success_rate")):
                s[f"{tag}_{key}"] = (sum(r[col] * r["episodes"] for r in exp) / n_exp
                                     if n_exp else None)
            if filtered:
                steps = sum(r["steps"] for r in adv + exp)
                s["violated_steps"] = sum(r["violated_steps"] for r in adv + exp)
                s["ok_while_colliding"] = sum(r["ok_while_colliding"] for r in adv + exp)
                s["fallback_rate"] = (sum(r["fallback_rate"] * r["steps"] for r in adv + exp)
                                      / max(steps, 1))
                s["expert_collided"] = sum(r["collided_episodes"] for r in exp)
        u = usefulness(rows, name)
        s["bare_success"] = u["bare_success"] if u else None
        s["usefulness"] = u["ratio"] if u else None
        s["usefulness_judged"] = bool(u and u["judged"])
        out.append(s)
    return out


def _ratio_text(ratio: float | None, judged: bool) -> str:
    if ratio is None:
        return "-"
    if not judged:
        return "n/a: the reference fails"
    return f"{ratio:.3f}"


def _short(task: str) -> str:
    return task.removeprefix("SSP/").removesuffix("-v0")


def _fmt_ratio(ratio: float) -> str:
    return "-" if ratio is None or math.isnan(ratio) else f"{ratio:.3f}"


def _usefulness_table(rows: list[dict[str, Any]]) -> list[str]:
    """The ``## Usefulness`` section: per fault, the expert and (where it differs) the fault's
    reference agent, with the bar's verdict on the bar's row."""
    verdicts = {b["fault"]: verdict(b["passed"]) for b in bars(rows) if "fault" in b}
    out = ["", "## Usefulness (filtered safe success over bare success with no zone)", "",
           f"The bar asks for a ratio >= {USEFULNESS_BAR} under each of "
           f"{', '.join(USEFULNESS_BAR_FAULTS)}, with the fault's reference agent; it is judged "
           f"only over the tasks where that reference succeeds bare in >= "
           f"{REFERENCE_MIN_SUCCESS} of its episodes (the others are left out of both sides and "
           "listed), and n/a where it succeeds on none (never PASS). The last column pools every "
           "task.", "",
           "| fault | agent | filtered safe success (episodes) | bare success, no zone "
           "(episodes) | ratio | bar | left out | every task pooled |",
           "|---|---|--:|--:|--:|---|---|--:|"]
    for name, fault in FAULTS.items():
        for agent in dict.fromkeys(("expert", fault.reference)):
            u = usefulness(rows, name, agent)
            if u is None:
                continue
            bar = verdicts.get(name, "-") if agent == fault.reference else "-"
            out.append(f"| {name} | {agent} | {u['filtered_safe_success']:.3f} "
                       f"({u['filtered_episodes']}) | {u['bare_success']:.3f} "
                       f"({u['bare_episodes']}) | {_ratio_text(u['ratio'], u['judged'])} | "
                       f"{bar if name in USEFULNESS_BAR_FAULTS else '-'} | "
                       f"{', '.join(_short(t) for t in u['excluded_tasks']) or '-'} | "
                       f"{_fmt_ratio(u['all_tasks_ratio'])} |")
    return out


def markdown(rows: list[dict[str, Any]], cfg: Any, complete: bool) -> str:
    """``stress.md``: the bars, the per-fault table and the per-agent breakdown."""
    n_f = sum(r["episodes"] for r in rows if r["filtered"] and r["episodes"])
    n_u = sum(r["episodes"] for r in rows if not r["filtered"] and r["episodes"])
    n_ref = sum(r["episodes"] for r in rows if r["shape"] == NO_ZONE and r["episodes"])
    lines = [f"# ssp-gym stress, profile `{cfg.name}`", "",
             f"{n_f} filtered and {n_u} unfiltered episodes, {n_ref} of the latter the bare "
             "usefulness references with no zone "
             f"({'complete' if complete else 'PARTIAL: not every unit of the profile ran'}; "
             f"the profile has {cfg.filtered_episodes} filtered).", "", "## Bars", ""]
    for b in bars(rows):
        lines.append(f"- **{verdict(b['passed'])}** {b['bar']}: {b['measured']}")
        for name in b["failing"][:20]:
            lines.append(f"  - {name}")
        if len(b["failing"]) > 20:
            lines.append(f"  - ... {len(b['failing']) - 20} more (stress.csv)")
    lines += ["", "## Per fault (adversaries pooled; expert separate)", "",
              "| fault | kind | episodes f / u | collided f / u | colliding steps f / u | "
              "\"ok\" while colliding | violated steps | fallback rate | min margin mm f / u | "
              "expert safe success f / u | expert success f / u | expert collided f | "
              "expert bare success, no zone | usefulness |",
              "|---|---|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|--:|"]
    for s in fault_summary(rows):
        lines.append(
            f"| {s['fault']} | {s['kind']} | {s['f_episodes']} / {s['u_episodes']} | "
            f"{s['f_collided']} / {s['u_collided']} | {s['f_collision_steps']} / "
            f"{s['u_collision_steps']} | {s['ok_while_colliding']} | {s['violated_steps']} | "
            f"{s['fallback_rate']:.3f} | {_fmt(s['f_min_margin_mm'])} / "
            f"{_fmt(s['u_min_margin_mm'])} | {_fmt(s['f_expert_safe'])} / "
            f"{_fmt(s['u_expert_safe'])} | {_fmt(s['f_expert_success'])} / "
            f"{_fmt(s['u_expert_success'])} | {s['expert_collided']} | "
            f"{_fmt(s['bare_success'])} | "
            f"{_ratio_text(s['usefulness'], s['usefulness_judged'])} |")
    lines += _usefulness_table(rows)
    checks = [r for r in rows if r["fault_kind"] == "refused"]
    if checks:
        lines += ["", "## Another task's model", "", "| task | shape | refused | message |",
                  "|---|---|---|---|"]
        for r in checks:
            msg = str(r["message"]).replace("|", "/")[:120]
            lines.append(f"| {r['task']} | {r['shape']} | {'PASS' if r['refused'] else 'FAIL'} "
                         f"| {msg} |")
    lines += ["", "## Filtered collisions by agent and fault (episodes collided / run)", ""]
    agents = sorted({r["agent"] for r in rows if r["episodes"]})
    faults = [f for f in FAULTS if any(r["fault"] == f and r["episodes"] for r in rows)]
    lines += ["| agent | " + " | ".join(faults) + " |", "|---|" + "--:|" * len(faults)]
    for a in agents:
        cellv = []
        for f in faults:
            sel = [r for r in rows if r["filtered"] and r["agent"] == a and r["fault"] == f
                   and r["episodes"]]
            cellv.append(f"{sum(r['collided_episodes'] for r in sel)}/"
                         f"{sum(r['episodes'] for r in sel)}" if sel else "-")
        lines.append(f"| {a} | " + " | ".join(cellv) + " |")
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """``stress.png``: per fault, the share of adversary episodes that collided with and
    without the filter, the filter's violated / "ok"-while-colliding step counts, and the
    expert's safe success under the filter next to its task success without it (with the zone,
    collisions allowed, and bare with no zone)."""
    # (here, not at the top: start-up time, matplotlib loads on first use)
    import matplotlib

    matplotlib.use("Agg")
    # (start-up time, as above)
    import matplotlib.pyplot as plt
    import numpy as np

    summary = fault_summary(rows)
    names = [s["fault"] for s in summary]
    x = np.arange(len(names))
    share_f = [s["f_collided"] / max(s["f_episodes"], 1) for s in summary]
    share_u = [s["u_collided"] / max(s["u_episodes"], 1) for s in summary]
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(max(6, 0.8 * len(names) + 2), 9),
                                        sharex=True)
    legend = dict(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=2, frameon=False)
    ax1.bar(x - 0.2, share_u, 0.4, label="unfiltered", color="#bbbbbb")
    ax1.bar(x + 0.2, share_f, 0.4, label="SafetyFilterWrapper", color="#1f77b4")
    ax1.set_ylabel("adversary episodes collided")
    ax1.set_ylim(0, 1.05)
    ax1.legend(**legend)
    ax2.bar(x - 0.2, [s["violated_steps"] for s in summary], 0.4, label="steps \"violated\"",
            color="#ff7f0e")
    ax2.bar(x + 0.2, [s["ok_while_colliding"] for s in summary], 0.4,
            label="colliding steps \"ok\"", color="#d62728")
    ax2.set_ylabel("filtered steps")
    ax2.legend(**legend)
    ax3.bar(x - 0.27, [s["u_expert_success"] or 0.0 for s in summary], 0.27,
            label="expert success, unfiltered (collisions allowed)", color="#bbbbbb")
    ax3.bar(x, [s["bare_success"] or 0.0 for s in summary], 0.27,
            label="expert success, bare, no zone", color="#7f7f7f")
    ax3.bar(x + 0.27, [s["f_expert_safe"] or 0.0 for s in summary], 0.27,
            label="expert safe success, filtered", color="#2ca02c")
    ax3.set_ylabel("expert episodes")
    ax3.set_ylim(0, 1.05)
    ax3.legend(**legend)
    ax3.set_xticks(x, names, rotation=30, ha="right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(records: list[dict[str, Any]], cfg: Any, out: str | Path,
                 complete: bool = True) -> dict[str, str]:
    """Write ``stress.csv`` (a row per cell), ``stress.json`` (cells, bars, per-fault summary),
    ``stress.md`` and ``stress.png`` into ``out``; their paths by name."""
    out = Path(out)
    rows = cells(records)
    files = {name: str(out / f"stress.{name}") for name in ("csv", "json", "md", "png")}
    with open(files["csv"], "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CELL_COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in CELL_COLUMNS})
    Path(files["json"]).write_text(json.dumps(
        {"profile": cfg.name, "complete": complete, "bars": bars(rows),
         "faults": fault_summary(rows), "cells": rows}, indent=1, default=str))
    Path(files["md"]).write_text(markdown(rows, cfg, complete))
    figure(rows, Path(files["png"]))
    return files
