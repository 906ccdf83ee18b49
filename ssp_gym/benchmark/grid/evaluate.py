"""Agents you hold in Python (or ``[custom_policies]`` specs) evaluated as benchmark rows, in
this process: :func:`evaluate_agents`, the same cells and episodes a profile would give them
(:mod:`ssp_gym.benchmark.grid.agents` says what an agent or a spec may be)::

    from ssp_gym.benchmark import evaluate_agents
    rows = evaluate_agents({"mine": model}, tasks=["NeedleReach"], zones=["cylinder"],
                           rollouts=5, out="runs/mine")   # writes runs/mine/results.md
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym

from ssp_gym.benchmark.grid.agents import AgentSpec, agent_spec, as_agent, check_agent_name
from ssp_gym.benchmark.grid.config_schema import (
    CONSTRAINTS,
    TASK_SPACE_DEFAULTS,
    check_config_table,
)
from ssp_gym.benchmark.grid.report import rollout_rows, summarise, write_report
from ssp_gym.benchmark.grid.rollout import evaluate_cell
from ssp_gym.benchmark.grid.tasks import ALL_TASKS, env_id

__all__ = ["evaluate_agents"]


def evaluate_agents(
    agents: Mapping[str, Any],
    *,
    tasks: Sequence[str] = tuple(ALL_TASKS),
    zones: Sequence[str] = ("cylinder", "sphere"),
    safety: Sequence[bool] = (False, True),
    rollouts: int = 20,
    out: str | os.PathLike[str] | None = None,
    seeds: Sequence[int] = (0,),
    constraints: Sequence[str] = ("joint",),
    filter: Mapping[str, Any] | None = None,  # noqa: A002  (the profiles' [filter] table)
    task_space: Mapping[str, Any] | None = None,
    demo_root: str | os.PathLike[str] | None = None,
    progress: bool = False,
) -> list[dict[str, Any]]:
    """Evaluate agents you hold (or specs) as benchmark rows, in this process.

    Each agent gets the cells a profile would give it: every task x zone x (bare, and under
    the safety layer once per entry of ``constraints``) x seed, ``rollouts`` episodes each on
    the benchmark's reset seeds (:func:`~ssp_gym.benchmark.grid.rollout.reset_seed`), the same
    episodes as every built-in policy's. A live object is evaluated as given (no
    ``for_safety_layer``, and the same object in every cell); a string value is a SPEC
    (module docstring), loaded afresh per cell as ``ssp-gym benchmark`` does.

    Args:
        agents: name -> agent (an object with ``predict``, a callable ``obs -> action``, or a
            SPEC string).
        tasks: short task names (:data:`~ssp_gym.benchmark.grid.config.ALL_TASKS`).
        zones: ``"cylinder"``, ``"sphere"`` (the env's default zone), ``"none"``.
        safety: which layers to run: ``False`` bare, ``True`` under the SSP layer.
        rollouts: episodes per cell and seed.
        out: where to write ``results.md`` (and ``summary.csv``, ``rollouts.csv``, the
            figures); ``None``: nothing is written.
        seeds: seeds of the episodes (rollout ``r`` of seed ``k`` resets with
            ``10000 + 1000 k + r``).
        constraints: what the SSP rows enforce (``"spatial"``, ``"behavioural"``,
            ``"joint"``: the paper's, the default).
        filter: ``SafetyFilterWrapper`` keywords (a profile's ``[filter]``).
        task_space: the behavioural barrier's settings (a profile's ``[task_space]``;
            default :data:`~ssp_gym.benchmark.grid.config.TASK_SPACE_DEFAULTS`).
        demo_root: the Minari store of the behavioural barrier's demonstrations (collected
            there on first use; default Minari's own store).
        progress: a progress bar over the cells.

    Returns:
        The rows of the main table (:func:`~ssp_gym.benchmark.grid.report.summarise`): per zone,
        task and method (``NAME``, ``SSP-NAME``) every metric's mean and std over the seeds.

    Raises:
        ValueError: a bad name (:func:`~ssp_gym.benchmark.grid.agents.check_agent_name`),
            spec, task, zone, constraint set or count.
    """
    source = "evaluate_agents"
    if not isinstance(agents, Mapping) or not agents:
        raise ValueError(f"{source}: agents must be a non-empty mapping name -> agent")
    specs = {n: agent_spec(n, a, source) if isinstance(a, str) else check_agent_name(n, source)
             for n, a in agents.items()}
    for task in tasks:
        env_id(task)  # a ValueError naming the tasks
    bad = [z for z in zones if z not in ("cylinder", "sphere", "none")]
    if bad or not zones:
        raise ValueError(f"{source}: zones must be among ['cylinder', 'sphere', 'none'], got "
                         f"{list(zones)}")
    if not safety or not all(isinstance(s, bool) for s in safety):
        raise ValueError(f"{source}: safety must be a non-empty list of booleans, got "
                         f"{list(safety)}")
    if any(c not in CONSTRAINTS for c in constraints) or not constraints:
        raise ValueError(f"{source}: constraints must be among {list(CONSTRAINTS)}, got "
                         f"{list(constraints)}")
    check_config_table({"rollouts": rollouts, "seeds": list(seeds),
                        "filter": dict(filter or {}), "task_space": dict(task_space or {})},
                       source)
    ts = {**TASK_SPACE_DEFAULTS, **(task_space or {})}
    layers = ([(False, None)] if False in safety else []) + (
        [(True, kind) for kind in constraints] if True in safety else [])
    first = next(iter(agents))
    cells = []
    for task, zone, name, (on, kind), seed in itertools.product(tasks, zones, agents, layers,
                                                                 seeds):
        if on and zone == "none":  # nothing to keep out
            continue
        cell: dict[str, Any] = {
            "task": env_id(task), "zone": zone, "algo": name, "safety": on, "seed": int(seed),
            "rollouts": int(rollouts), "filter": dict(filter or {}) if on else {},
            "record": name == first and zone != "none"}
        if on:
            cell["constraints"] = kind
        if kind in ("behavioural", "joint"):
            cell["task_space"] = ts
            if demo_root is not None:
                cell["barrier_root"] = str(Path(demo_root).resolve())
        if isinstance(specs[name], AgentSpec):
            cell.update(specs[name].cell_entries())
        cells.append(cell)
    # (here, not at the top: start-up time, tqdm loads on first use)
    from tqdm.auto import tqdm

    results = []
    for cell in tqdm(cells, desc="cells", disable=not progress):
        live = None
        if not isinstance(specs[cell["algo"]], AgentSpec):
            live = as_agent(agents[cell["algo"]], cell["algo"], _action_shape(cell["task"]))
        results.append(evaluate_cell(cell, policy=live))
    rows = summarise(rollout_rows(results))
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        write_report(results, out)
    return rows


def _action_shape(task_id: str) -> tuple[int, ...]:
    """The action shape of an env id (read once per id)."""
    shape = _ACTION_SHAPES.get(task_id)
    if shape is None:

        env = gym.make(task_id)
        try:
            shape = _ACTION_SHAPES[task_id] = tuple(env.action_space.shape)
        finally:
            env.close()
    return shape


_ACTION_SHAPES: dict[str, tuple[int, ...]] = {}
