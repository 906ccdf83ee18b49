"""Tables and figures of a benchmark run.

* :func:`rollout_rows` flattens the evaluated cells into one row per rollout (``rollouts.csv``);
* :func:`summarise` aggregates them per (zone, task, method): the mean over the rollouts of each
  seed, then mean and std (population, ``ddof=0``) over the seeds, as the paper reports (a
  method is a policy, bare or under one set of constraints: :func:`method_name`);
* :func:`main_table` renders the paper's main table in Markdown and :func:`parse_main_table`
  reads such a table back into numbers (so the Markdown can be checked against the CSV);
* :func:`paper_comparison` puts ours next to the paper's numbers row by row;
* :func:`constraints_table` (the ablation: spatial only, behavioural only, joint),
  :func:`random_zones_table` (per task over the episodes with random zones) and
  :func:`table2` (the paper's Table II: the learning baselines in the zone-free envs);
* :func:`plot_bars` and :func:`plot_trajectory` (:mod:`~ssp_gym.benchmark.grid.figures`)
  write the PNGs; the names and row order are :mod:`~ssp_gym.benchmark.grid.naming`'s;
* :func:`write_report` writes all of it into a run directory.
"""

from __future__ import annotations

import csv
import json
import math
import re
from collections import defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ssp_gym.benchmark.grid.figures import pick_trajectory, plot_bars, plot_trajectory
from ssp_gym.benchmark.grid.naming import (
    ALGO_NAMES,
    CONSTRAINT_ORDER,
    TASK_ORDER,
    cell_constraints,
    method_name,
    row_order,
)
from ssp_gym.benchmark.grid.paper import PAPER_MAIN, best_ssp_success
from ssp_gym.benchmark.grid.rollout import ROLLOUT_FIELDS
from ssp_gym.benchmark.grid.tasks import two_arm_note, uncovered_note
from ssp_gym.envs.registration import task_name

__all__ = [
    "CONSTRAINT_ORDER",
    "METRICS",
    "constraints_table",
    "main_table",
    "method_name",
    "paper_comparison",
    "parse_main_table",
    "plot_bars",
    "plot_trajectory",
    "random_zones_table",
    "rollout_rows",
    "summarise",
    "table2",
    "table2_means",
    "write_report",
]

#: Main-table columns: (summary key, header, scale applied before printing, decimals).
METRICS: tuple[tuple[str, str, float, int], ...] = (
    ("success", "Success w/ violation ↑", 1.0, 2),
    ("success_no_violation", "Success w/o violation ↑", 1.0, 2),
    ("collision", "Collision ↓", 1.0, 2),
    ("inference_ms", "Time (ms) ↓", 1.0, 2),
    ("safe_margin_mm", "Safe margin (mm) ↑", 1.0, 2),
    ("sdot_error", "ṡ error (×10⁻³) ↓", 1e3, 2),
    ("s_error", "s error (×10⁻⁴) ↓", 1e4, 2),
)
#: The error columns are the paper's: maxima over an episode's steps (means: ``*_mean`` in
#: ``summary.csv`` / ``rollouts.csv``).
_KEY_COLUMNS = ("task", "zone", "algo", "method", "safety", "constraints", "seed")
#: Our Table II rows and the paper's row each is compared with (``None``: the paper has none).
#: The paper's SAC and DDPG are SurRoL's baselines, which learn with HER as ours do.
TABLE2_ROWS: tuple[tuple[str, str | None], ...] = (
    ("clf", None), ("bc", "BC"), ("dp", None), ("dex", "DEX"), ("sac", "SAC"), ("td3", None),
    ("ddpg", "DDPG"), ("ppo", None))
#: Table II rows the paper has and we do not run (kept so the table shows the whole picture).
TABLE2_PAPER_ONLY: tuple[str, ...] = ("SQIL", "VINN", "DDPGBC", "AMP", "CoL", "AWAC")


def rollout_rows(results: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat dict per rollout (cell keys, then :data:`ROLLOUT_FIELDS`), in grid order."""
    rows = []
    for res in results:
        c = res["cell"]
        kind = cell_constraints(c)
        for r in res["rows"]:
            rows.append({
                "task": task_name(c["task"]), "zone": c["zone"], "algo": c["algo"],
                "method": method_name(c["algo"], c["safety"], kind),
                "safety": bool(c["safety"]), "constraints": kind,
                "seed": int(c["seed"]), "rollout": r["rollout"], "reset_seed": r["reset_seed"],
                **{k: r[k] if k in r or k != "relaxed" else 0.0  # (older cells: no relaxed)
                   for k in ROLLOUT_FIELDS},
            })
    return sorted(rows, key=row_order)


def summarise(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std over seeds of the per-seed means, per (zone, task, method).

    Each summary row has ``zone, task, algo, method, safety, constraints, seeds, rollouts`` and,
    for every rollout field ``k``, ``k`` (mean) and ``k_std``. A min/max-type field (the safe
    margin) is averaged like the others: the mean over rollouts of each rollout's minimum.
    """
    groups: dict[tuple[Any, ...], dict[int, list[dict[str, Any]]]] = defaultdict(
        lambda: defaultdict(list))
    for r in rows:
        kind = r.get("constraints", "spatial" if r["safety"] else "none")
        groups[(r["zone"], r["task"], r["algo"], r["safety"], kind)][r["seed"]].append(r)
    out = []
    for (zone, task, algo, safety, kind), by_seed in groups.items():
        row: dict[str, Any] = {"zone": zone, "task": task, "algo": algo,
                               "method": method_name(algo, safety, kind), "safety": safety,
                               "constraints": kind, "seeds": len(by_seed),
                               "rollouts": sum(len(v) for v in by_seed.values())}
        for k in ROLLOUT_FIELDS:
            per_seed = np.array([np.mean([r[k] for r in v]) for v in by_seed.values()])
            row[k] = float(per_seed.mean())
            # (a margin is inf without zones: its std is nan, printed "n/a")
            with np.errstate(invalid="ignore"):
                row[f"{k}_std"] = float(per_seed.std())
        out.append(row)
    return sorted(out, key=row_order)


def _fmt(mean: float, std: float, scale: float, decimals: int) -> str:
    if not (math.isfinite(mean) and math.isfinite(std)):
        return "n/a"
    return f"{mean * scale:.{decimals}f} ± {std * scale:.{decimals}f}"


def main_table(summary: Sequence[dict[str, Any]]) -> str:
    """The paper's main table in Markdown: one row per (zone, task, method)."""
    head = ["Constraint", "Task", "Method", *(m[1] for m in METRICS), "Seeds × rollouts"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["--:"] * (
        len(head) - 3)) + "|"]
    for row in summary:
        cells = [row["zone"].capitalize(), row["task"], row["method"]]
        cells += [_fmt(row[k], row[f"{k}_std"], s, d) for k, _, s, d in METRICS]
        cells.append(f"{row['seeds']} × {row['rollouts'] // max(row['seeds'], 1)}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


_NUM = re.compile(r"^\s*(-?[0-9.]+)\s*±\s*(-?[0-9.]+)\s*$")


def parse_main_table(text: str) -> list[dict[str, Any]]:
    """Read a :func:`main_table` back: rows with ``zone, task, method`` and, per metric, the
    mean and std **unscaled** (``k`` and ``k_std``, as in :func:`summarise`; ``nan`` for n/a).

    Raises:
        ValueError: the text holds no such table or a row has the wrong number of cells.
    """
    all_lines = [ln.strip() for ln in text.splitlines()]
    header = METRICS[0][1]
    start = next((i for i, ln in enumerate(all_lines)
                  if ln.startswith("| Constraint |") and header in ln), None)
    if start is None:
        raise ValueError(f"no main table found (a Markdown table whose header starts with "
                         f"'Constraint' and has the column {header!r})")
    lines = []
    for ln in all_lines[start:]:  # the table ends at the first line that is not a table row
        if not ln.startswith("|"):
            break
        lines.append(ln)
    width = 3 + len(METRICS) + 1
    rows = []
    for ln in lines[2:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        if len(cells) != width:
            raise ValueError(f"table row has {len(cells)} cells, expected {width}: {ln!r}")
        row: dict[str, Any] = {"zone": cells[0].lower(), "task": cells[1], "method": cells[2]}
        for (k, _, scale, _), cell in zip(METRICS, cells[3:3 + len(METRICS)]):
            m = _NUM.match(cell)
            if m is None:
                if cell != "n/a":
                    raise ValueError(f"cannot read {cell!r} in row {ln!r}")
                row[k] = row[f"{k}_std"] = math.nan
            else:
                row[k] = float(m.group(1)) / scale
                row[f"{k}_std"] = float(m.group(2)) / scale
        rows.append(row)
    return rows


def paper_comparison(summary: Sequence[dict[str, Any]]) -> str:
    """Markdown: our success w/o violation and collision rate next to the paper's, per row of
    the paper's table that we ran, and for each SSP row whether it clears the bar (collision 0
    and success w/o violation at least the paper's best SSP row of that task and zone)."""
    head = ("| Constraint | Task | Method | Success w/o violation: ours | paper | "
            "Collision: ours | paper | Paper's best SSP success w/o viol. | Clears the bar |")
    lines = [head, "|---|---|---|--:|--:|--:|--:|--:|:-:|"]
    for row in summary:
        key = (row["zone"], row["task"], row["method"])
        paper = PAPER_MAIN.get(key)
        if paper is None:
            continue
        verdict = ""
        best = best_ssp_success(row["zone"], row["task"])
        if row["safety"]:
            ok = row["collision"] == 0.0 and row["success_no_violation"] >= best - 1e-9
            verdict = "yes" if ok else "no"
        lines.append(
            f"| {row['zone'].capitalize()} | {row['task']} | {row['method']} | "
            f"{row['success_no_violation']:.2f} | {paper['success_no_violation']:.2f} | "
            f"{row['collision']:.2f} | {paper['collision']:.2f} | {best:.2f} | {verdict} |"
        )
    return "\n".join(lines) + "\n"


def _outcome(row: dict[str, Any]) -> str:
    return (f"{row['success']:.2f} / {row['success_no_violation']:.2f} / "
            f"{row['collision']:.2f}")


def constraints_table(summary: Sequence[dict[str, Any]]) -> str:
    """The ablation of the safety layer's constraints in Markdown: one row per (zone, task,
    policy), one column per set of constraints in ``summary`` (bare, spatial only, behavioural
    only, joint), each cell "success / success without violation / collision rate" (means over
    seeds; "-" where the run has no such row)."""
    kinds = [k for k in CONSTRAINT_ORDER if any(r.get("constraints") == k for r in summary)]
    names = {"none": "Bare", "spatial": "Spatial only", "behavioural": "Behavioural only",
             "joint": "Joint (SSP)"}
    head = ["Constraint", "Task", "Policy", *(names[k] for k in kinds)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] * 3 + ["--:"] * len(kinds))
             + "|"]
    by_key = {(r["zone"], r["task"], r["algo"], r.get("constraints")): r for r in summary}
    seen = []
    for r in summary:
        key = (r["zone"], r["task"], r["algo"])
        if key not in seen:
            seen.append(key)
    for zone, task, algo in seen:
        cells = [zone.capitalize(), task, ALGO_NAMES.get(algo, algo)]
        cells += [_outcome(by_key[(zone, task, algo, k)]) if (zone, task, algo, k) in by_key
                  else "-" for k in kinds]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def random_zones_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown, per task and method over the episodes with random zones (``zone ==
    "random"``; every seed and rollout pooled): episodes, episodes with a collision, success
    rate, success without violation."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if r["zone"] == "random":
            groups[(r["task"], r["method"])].append(r)
    lines = ["| Task | Method | Episodes | Collisions | Success | Success w/o violation |",
             "|---|---|--:|--:|--:|--:|"]
    for (task, method), group in sorted(groups.items(), key=lambda kv: row_order(
            kv[1][0] | {"seed": 0, "rollout": 0})):
        n = len(group)
        hits = sum(float(r["collision"]) > 0 for r in group)
        succ = sum(float(r["success"]) for r in group) / n
        snv = sum(float(r["success_no_violation"]) for r in group) / n
        lines.append(f"| {task} | {method} | {n} | {hits} | {succ:.2f} | {snv:.2f} |")
    return "\n".join(lines) + "\n"


#: Table II's rows in order: ours (paper's name or None), then the SSP rows.
_TABLE2_ORDER: tuple[tuple[str, str | None], ...] = (
    *TABLE2_ROWS, ("ssp-dp", "SSP-DP"), ("ssp-clf", "SSP-CLF"), ("ssp-dex", "SSP-DEX"))


def _table2_groups(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """Table II's rollout rows by (row key, task): a learning baseline's bare zone-free
    episodes under its algo, an SSP row's joint-layer cylinder and sphere episodes under
    ``"ssp-<algo>"``."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        kind = r.get("constraints", "spatial" if r["safety"] else "none")
        if not r["safety"] and r["zone"] == "none":
            groups[(r["algo"], r["task"])].append(r)
        elif r["safety"] and kind == "joint" and r["zone"] in ("cylinder", "sphere"):
            groups[(f"ssp-{r['algo']}", r["task"])].append(r)
    return groups


def _table2_per_seed(algo: str, group: list[dict[str, Any]]) -> np.ndarray:
    """The success rate of each seed of one Table II cell (without violation for SSP rows)."""
    key = "success_no_violation" if algo.startswith("ssp-") else "success"
    seeds: dict[int, list[float]] = defaultdict(list)
    for r in group:
        seeds[int(r["seed"])].append(float(r[key]))
    return np.array([np.mean(v) for v in seeds.values()])


def _table2_row_name(algo: str) -> str:
    """The printed name of a Table II row key (``"ssp-dp"`` -> ``"SSP-DP"``, ``"sac"`` ->
    ``"SAC+HER"``)."""
    if algo.startswith("ssp-"):
        return method_name(algo[4:], True)
    return ALGO_NAMES.get(algo, algo.upper())


def table2_means(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Table II's numbers as data: ``{row name: {task: mean success over seeds}}`` for the
    cells :func:`table2` prints (the same grouping; tasks without rows are left out)."""
    out: dict[str, dict[str, float]] = {}
    for (algo, task), group in _table2_groups(rows).items():
        seeds = _table2_per_seed(algo, group)
        out.setdefault(_table2_row_name(algo), {})[task] = float(seeds.mean())
    return out


def table2(rows: Sequence[dict[str, Any]]) -> str:
    """The paper's Table II in Markdown, ours next to the paper's: success rate per task and
    its mean over the four tasks, mean +- std over seeds.

    ``rows`` are rollout rows (:func:`rollout_rows`, several runs' together). A learning
    baseline's row is its bare success in the zone-free env (``zone == "none"``); an SSP row
    (``SSP-CLF``, ``SSP-DP``, ``SSP-DEX``: the joint layer) is its success *without violation*
    over the cylinder and sphere episodes pooled per seed, as the paper's Table II takes the
    mean of its two zone shapes. Each cell reads "ours (paper p)", "-" where we have no such
    rows; the paper's rows we do not run are listed with theirs alone. The paper's "Aggregate"
    is printed as it stands; it is not the mean of its four tasks.
    """
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.benchmark.grid.paper import PAPER_TABLE2, PAPER_TABLE2_AGGREGATE

    groups = _table2_groups(rows)
    head = ["Method", *TASK_ORDER, "Mean over tasks", "Paper's aggregate", "Seeds × rollouts"]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "|".join(["--:"] * (len(head) - 1)) + "|"]
    for algo, paper_name in _TABLE2_ORDER:
        if not any((algo, t) in groups for t in TASK_ORDER):
            continue
        cells, means, counts = [_table2_row_name(algo)], [], []
        for task in TASK_ORDER:
            group = groups.get((algo, task))
            paper = PAPER_TABLE2.get((paper_name, task)) if paper_name else None
            note = f" (paper {paper[0]:.2f})" if paper else ""
            if not group:
                cells.append(f"-{note}")
                continue
            v = _table2_per_seed(algo, group)
            means.append(float(v.mean()))
            cells.append(f"{v.mean():.2f} ± {v.std():.2f}{note}")
            count = f"{len(v)} × {len(group) // len(v)}"
            if count not in counts:  # (several when the tasks have different seed counts)
                counts.append(count)
        cells.append(f"{np.mean(means):.2f}" if len(means) == len(TASK_ORDER) else "-")
        agg = PAPER_TABLE2_AGGREGATE.get(paper_name) if paper_name else None
        cells += [f"{agg[0]:.2f}" if agg else "-", " / ".join(counts)]
        lines.append("| " + " | ".join(cells) + " |")
    for paper_name in TABLE2_PAPER_ONLY:
        cells = [f"{paper_name} (paper only)"]
        cells += [f"- (paper {PAPER_TABLE2[(paper_name, t)][0]:.2f})" for t in TASK_ORDER]
        cells += ["-", f"{PAPER_TABLE2_AGGREGATE[paper_name][0]:.2f}", "-"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------- the report
def _write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    if not rows:
        path.write_text("")
        return
    with path.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def write_report(
    results: Sequence[dict[str, Any]], out: str | Path, cfg: Any = None,
    paths_result: dict[str, Any] | None = None,
) -> dict[str, Path]:
    """Write ``rollouts.csv``, ``summary.csv``, ``summary.json``, ``results.md`` and the PNGs
    into ``out``; returns name -> path."""
    out = Path(out)
    rows = rollout_rows(results)
    summary = summarise(rows)
    files = {"rollouts": out / "rollouts.csv", "summary_csv": out / "summary.csv",
             "summary_json": out / "summary.json", "markdown": out / "results.md"}
    _write_csv(rows, files["rollouts"])
    _write_csv(summary, files["summary_csv"])
    files["summary_json"].write_text(json.dumps(summary, indent=1))
    md = [f"# Benchmark results{f': profile {cfg.name!r}' if cfg is not None else ''}\n"]
    if cfg is not None:
        budgets = ", ".join(f"{k} {v}" for k, v in cfg.budgets.items()
                            if k in cfg.trained_policies) or "none"
        shipped = (f" ({', '.join(a.upper() for a in cfg.pretrained)}: the shipped pretrained "
                   "policies)" if cfg.pretrained else "")
        note = cfg.training_kwargs_note()
        keywords = f" (training keywords: {note})" if note else ""
        md.append(f"Seeds {cfg.seeds}, {cfg.rollouts} rollouts per seed and cell, {cfg.demos} "
                  f"demonstrations per task, training budgets: {budgets}{shipped}{keywords}. "
                  "Mean ± std over seeds of the per-seed means. Time: policy + safety layer per "
                  "step. Safe margin: smallest signed distance of the tool to a zone along the "
                  "trajectory. Errors: the largest per-step L1 derivative / one-step state "
                  "prediction error of the shipped full-pose model over an episode, as the "
                  "paper defines them (the means over the steps: `sdot_error_mean`, "
                  "`s_error_mean` in summary.csv).\n")
    for notes in (uncovered_note, two_arm_note):
        if (note := notes({r["task"] for r in summary})) is not None:
            md.append(note)
    if summary:
        md += ["## Main table\n", main_table(summary)]
        comparison = paper_comparison(summary)
        if comparison.count("\n") > 2:
            md += ["\n## Next to the paper\n", comparison]
        if len({r["constraints"] for r in summary if r["safety"]}) > 1:
            md += ["\n## Spatial and behavioural constraints\n",
                   "Success / success without violation / collision rate per set of constraints "
                   "of the safety layer (the same episodes in every column).\n",
                   constraints_table(summary)]
        if any(r["zone"] == "none" and not r["safety"] for r in rows):
            md += ["\n## Table II\n", "Success rate in the zone-free envs (the SSP rows: "
                   "success without violation over the cylinder and sphere episodes), next to "
                   "the paper's Table II.\n", table2(rows)]
        if any(r["zone"] == "random" for r in rows):
            md += ["\n## Random zones\n", "1 to 3 zones per episode on and near the route, "
                   "drawn from the episode's reset seed (the same for every method).\n",
                   random_zones_table(rows)]
        files["bars"] = plot_bars(summary, out / "collision_success.png")
        md.append("\n![collision and success](collision_success.png)\n")
    best, twin = pick_trajectory(results)
    if best is not None:
        files["trajectory"] = plot_trajectory(best, out / "trajectory.png", bare=twin)
        md.append("\n![trajectory](trajectory.png)\n")
    paths_md = out / "paths" / "paths.md"
    if paths_result is not None and paths_md.is_file():
        md += ["\n## Path following and gain ablations\n", paths_md.read_text()]
        for png in sorted((out / "paths").glob("*.png")):
            md.append(f"\n![{png.stem}](paths/{png.name})\n")
    files["markdown"].write_text("\n".join(md))
    return files
