"""The benchmark's grid (:mod:`ssp_gym.benchmark.grid.runner`): its evaluation cells, its training
units and their cache keys, and the cached results a run directory holds for them.

A unit's key is a hash of its settings and of the package version (a cell's also of its
policy's training key, or of a shipped or custom policy's file), leaving out the places in
``out`` so that a run directory may be moved. Apart from ``runner.py`` (which runs the units)
so that both stay under the project's 600 lines per module; ``runner`` re-exports the public
names.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ssp_gym import __version__
from ssp_gym.benchmark.grid.agents import custom_specs
from ssp_gym.benchmark.grid.config import BenchmarkConfig, digest
from ssp_gym.benchmark.grid.tasks import env_id, has_ssp_rows, ssp_constraints
from ssp_gym.envs.registration import task_name

__all__ = ["BARRIER_DEMOS", "cached_cells", "cell_specs"]

#: Folder of a run (under ``out``) holding the behavioural barrier's demonstrations.
BARRIER_DEMOS = "barrier-demos"


def _short(task: str) -> str:
    return task_name(env_id(task))


def cell_specs(cfg: BenchmarkConfig) -> list[dict[str, Any]]:
    """Every evaluation cell of ``cfg`` (without the trained policies' paths); the zone-free
    setting (``"none"``) and the tasks the safety layer does not cover yet
    (:func:`~ssp_gym.benchmark.grid.tasks.has_ssp_rows`) have bare cells only."""
    cells = []
    # rollout 0's trajectory is kept for the policy the trajectory figure shows (the CLF
    # follower when the grid has it), not for every cell: it is half of a cell file
    shown = "clf" if "clf" in cfg.policies else cfg.policies[0]
    for task in cfg.tasks:
        for zone in cfg.zones:
            for algo in cfg.policies:
                for safety, constraints in _layers(cfg, task):
                    if safety and zone == "none":  # nothing to keep out: Table II's rows
                        continue
                    if safety and not has_ssp_rows(task):  # (the report says so)
                        continue
                    for seed in cfg.seeds:
                        cell = {
                            "task": env_id(task), "zone": zone, "algo": algo, "safety": safety,
                            "seed": seed, "rollouts": cfg.rollouts,
                            "filter": dict(cfg.filter) if safety else {},
                            "record": algo == shown and zone != "none",
                        }
                        if safety:
                            cell["constraints"] = constraints
                        if constraints in ("behavioural", "joint"):
                            cell["task_space"] = cfg.task_space_settings
                        if zone == "random":
                            cell["random_zones"] = cfg.random_zone_config().as_dict()
                        if algo == "clf" and cfg.clf:  # (absent otherwise: same cache keys)
                            cell["clf"] = dict(cfg.clf)
                        cells.append(cell)
    return cells


def _layers(cfg: BenchmarkConfig, task: str) -> list[tuple[bool, str | None]]:
    """The (safety, constraints) rows of a grid on ``task``: bare once, SSP once per constraint
    set the task takes (:func:`~ssp_gym.benchmark.grid.tasks.ssp_constraints`)."""
    rows: list[tuple[bool, str | None]] = []
    for safety in cfg.safety:
        rows += ([(True, c) for c in ssp_constraints(task, cfg.constraints)] if safety
                 else [(False, None)])
    return rows


def _barrier_units(cfg: BenchmarkConfig, out: Path, tasks: set[str]) -> list[dict[str, Any]]:
    """The behavioural barrier's demonstrations of the env ids ``tasks``, one unit per task
    (the collect stage finishes before any cell starts, and every cell of the task reads the
    same dataset)."""
    root = str((out / BARRIER_DEMOS).resolve())
    return [{"for": "barrier", "env_id": env_id(t), "demos": cfg.task_space_settings["demos"],
             "root": root} for t in cfg.tasks if env_id(t) in tasks]


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None  # missing or half-written: recompute


def _write_json(path: Path, data: Any, compact: bool = False) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, default=float, **(
        {"separators": (",", ":")} if compact else {"indent": 1})))
    os.replace(tmp, path)  # atomic: an interrupted write leaves no half file behind


def _train_units(cfg: BenchmarkConfig, out: Path) -> dict[tuple[str, str, int], dict[str, Any]]:
    """The training units of ``cfg`` in ``out`` by (task id, algo, seed)."""
    root = str((out / "demos").resolve())
    units = {}
    for task in cfg.tasks:
        for algo in cfg.trained_policies:
            for seed in cfg.seeds:
                unit = {"env_id": env_id(task), "algo": algo, "seed": seed,
                        "steps": cfg.budgets[algo], "demos": cfg.demos, "root": root,
                        "version": __version__}
                recovery = cfg.recovery_count(algo, task)
                if recovery:  # absent at 0: the keys of such units stay as they were
                    unit["recovery_demos"] = recovery
                kwargs = cfg.algo_kwargs_for(algo, task)
                if kwargs:  # (absent when none: the same keys)
                    unit["algo_kwargs"] = kwargs
                if algo == "dp":  # the file records how the DP acts on gripper events
                    # (here, not at the top: start-up time of the command line)
                    from ssp_gym.envs.registration import task_entry
                    from ssp_gym.policies.training import dp_gripper_entry

                    unit["gripper_entry"] = dp_gripper_entry(task_entry(task).n_arms)
                if cfg.tf32:  # (absent when off: the same keys)
                    unit["tf32"] = True
                key = digest({k: v for k, v in unit.items() if k != "root"})  # movable out
                unit["dir"] = str((out / "policies" / f"{algo}-{_short(task)}-s{seed}").resolve())
                unit["key"] = key
                unit["device"] = cfg.device  # where, not what: outside the key
                units[(env_id(task), algo, seed)] = unit
    return units


def _cell_key(cell: dict[str, Any], out: Path,
              units: dict[tuple[str, str, int], dict[str, Any]]) -> str:
    """Set ``cell["file"]`` (and, for a trained policy, ``cell["policy_path"]``) and return the
    cell's cache key, which includes its policy's training key."""
    unit = units.get((cell["task"], cell["algo"], cell["seed"]))
    if unit is not None:
        cell["policy_path"] = str(Path(unit["dir"]) / "policy.pt")
    if "task_space" in cell:
        cell["barrier_root"] = str((out / BARRIER_DEMOS).resolve())
    layer = f"ssp-{cell['constraints']}" if cell["safety"] else "bare"
    name = (f"{cell['algo']}-{cell['task'].split('/')[-1].removesuffix('-v0')}-"
            f"{cell['zone']}-{layer}-s{cell['seed']}")
    key = digest({k: v for k, v in cell.items() if k not in _MOVABLE}  # out may be moved
                 | {"p": unit["key"] if unit else None, "version": __version__})
    cell["file"] = str(out / "cells" / f"{name}-{key}.json")
    return key


#: Cell entries that name places in ``out`` (left out of the cache key).
_MOVABLE = ("policy_path", "barrier_root")


def _paths_config(cfg: BenchmarkConfig) -> dict[str, Any]:
    return {k: v for k, v in cfg.paths.items() if k != "enabled"}


def _paths_key(cfg: BenchmarkConfig) -> str:
    return digest(_paths_config(cfg) | {"version": __version__})


def _grid(cfg: BenchmarkConfig, out: Path, units: dict[tuple[str, str, int], dict[str, Any]]
          ) -> list[tuple[dict[str, Any], dict[str, Any] | None]]:
    """Every cell of ``cfg`` (its ``key`` and ``file`` set) with its cached result, or ``None``
    where ``out`` holds none under that key (a file another profile left there is not read)."""
    grid = []
    specs = cell_specs(cfg)
    shipped = {pair: _shipped_policy(*pair) for pair in
               {(c["algo"], c["task"]) for c in specs if c["algo"] in cfg.pretrained}}
    # a custom policy's cells carry its file's content digest: an edited file is evaluated again
    custom = custom_specs(cfg) if cfg.custom_policies else {}
    for cell in specs:
        if cell["algo"] in cfg.pretrained:
            cell["policy_path"], cell["pretrained"] = shipped[(cell["algo"], cell["task"])]
        if cell["algo"] in custom:
            cell.update(custom[cell["algo"]].cell_entries())
        cell["key"] = _cell_key(cell, out, units)
        cached = _read_json(Path(cell["file"]))
        grid.append((cell, cached if cached is not None and cached.get("key") == cell["key"]
                     else None))
    return grid


def _shipped_policy(algo: str, task: str) -> tuple[str, str]:
    """Path and model digest of the shipped policy ``algo`` for ``task`` (a profile's
    ``pretrained`` entry; :func:`~ssp_gym.policies.base.policy_model_digest`); the digest
    enters the cell's cache key, so a retrained policy is evaluated again and a file only
    rewritten in a newer format is not. ``ValueError`` naming the shipped pairs when there is
    none."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies.base import policy_model_digest
    from ssp_gym.policies.pretrained import available_pretrained, pretrained_file

    path = pretrained_file(algo, task)
    if not path.is_file():
        have = ", ".join(f"{a} {t}" for a, t in available_pretrained()) or "none"
        raise ValueError(
            f"the profile takes {algo!r} from the shipped policies, but none is shipped for "
            f"{task} (shipped: {have}); make it with `ssp-gym make-pretrained policies --algos "
            f"{algo} --tasks {task.split('/')[-1].removesuffix('-v0')}` or run the benchmark "
            "with --train"
        )
    return str(path), policy_model_digest(path)


def cached_cells(cfg: BenchmarkConfig,
                 out: str | os.PathLike[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """The finished cells of a run of ``cfg`` in ``out``, in the grid's order, and the names of
    the cells it lacks. Only files whose key matches ``cfg`` (and its trained policies) count:
    a cell file another profile left in the same directory is never read."""
    out = Path(out)
    grid = _grid(cfg, out, _train_units(cfg, out))
    return ([cached for _, cached in grid if cached is not None],
            [Path(cell["file"]).name for cell, cached in grid if cached is None])
