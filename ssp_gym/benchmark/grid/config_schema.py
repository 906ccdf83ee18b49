"""The vocabulary and the typed schema of a benchmark profile
(:mod:`ssp_gym.benchmark.grid.config`).

The task, policy, zone and constraint names a profile may use, and a checker per key: the parsed
TOML is checked key by key against these (:func:`check_config_table`) before any
:class:`~ssp_gym.benchmark.grid.config.BenchmarkConfig` exists, so that a wrong type or a misspelt
key is reported with the file and the key at load time. Apart from ``config.py`` so that the
config class and its loading stay readable (and under the project's 600 lines per module);
``ssp_gym.benchmark.grid.config`` re-exports every public name.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from ssp_gym.benchmark.grid.tasks import ALL_TASKS  # short task names -> env ids (the grid's)
from ssp_gym.validation import closest

__all__ = [
    "ALL_TASKS",
    "BENCH_POLICIES",
    "CLF_KEYS",
    "CONFIG_SCHEMA",
    "CONSTRAINTS",
    "FILTER_KEYS",
    "FILTER_SCHEMA",
    "TASK_SPACE_DEFAULTS",
    "TASK_SPACE_SCHEMA",
    "TRAINED_POLICIES",
    "TUBE_FRAMES",
    "check_config_table",
]

#: Policies the grid can hold: the paper's three (clf, dp, dex), behaviour cloning, the SB3
#: baselines of the paper's Table II (SAC, TD3 and DDPG with HER; PPO), and two scripted
#: references (the task's expert and an adversary driving at the zone centre).
BENCH_POLICIES: tuple[str, ...] = ("clf", "dp", "dex", "bc", "sac", "td3", "ddpg", "ppo",
                                   "expert", "adversary")
#: The ones that are trained (``dp``, ``dex`` and ``bc`` from the demonstrations).
TRAINED_POLICIES: tuple[str, ...] = ("dp", "dex", "bc", "sac", "td3", "ddpg", "ppo")
#: Zone axis values: the env's default zone of each shape, zones sampled per episode, or no zone
#: at all (``"none"``: the zone-free env of the paper's Table II).
_ZONES = ("cylinder", "sphere", "random", "none")
#: What an SSP row enforces (see the module docstring); ``"joint"`` is the paper's method.
CONSTRAINTS: tuple[str, ...] = ("spatial", "behavioural", "joint")


# ---------------------------------------------------------------- the typed schema of a profile
# Each checker returns ``None`` for a good value, else what the value must be. The file is
# checked key by key against these before any config object exists, so a wrong type (``budgets
# = 5``, ``workers = true``, ``gamma = "ten"``) is reported with the file and key, at load time
# rather than inside a worker hours later.


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and v == v and abs(v) < 1e300


def _int_at_least(low: int) -> Any:
    return lambda v: None if _is_int(v) and v >= low else f"an integer >= {low}"


def _positive_number(v: Any) -> str | None:
    return None if _is_number(v) and v > 0 else "a positive number"


def _non_negative_number(v: Any) -> str | None:
    return None if _is_number(v) and v >= 0 else "a number >= 0"


def _bool(v: Any) -> str | None:
    return None if isinstance(v, bool) else "true or false"


def _string(v: Any) -> str | None:
    return None if isinstance(v, str) else "a string"


def _table(v: Any) -> str | None:
    return None if isinstance(v, dict) else "a table ([section] or {...})"


def _list_of(check: Any, what: str) -> Any:
    return lambda v: (None if isinstance(v, list) and all(check(x) is None for x in v)
                      else f"a list of {what}")


def _device(v: Any) -> str | None:
    # (here, not at the top: start-up time; the command line checks a profile with this module)
    from ssp_gym.devices import check_device_spec

    try:
        check_device_spec("device", v)
    except (TypeError, ValueError):
        return "'auto', 'cpu', 'cuda', 'cuda:N' or 'mps'"
    return None


def _gpus(v: Any) -> str | None:
    # Ray's rule: a fraction of one GPU, or whole GPUs (unset in TOML; None in a config.json)
    ok = v is None or (_is_number(v) and v >= 0 and (v <= 1 or float(v).is_integer()))
    return None if ok else "a number >= 0, a fraction only below 1 (0.5, 1, 2; not 1.5)"


def _bounds(v: Any) -> str | None:
    ok = _non_negative_number(v) is None or (
        isinstance(v, list) and v and all(_non_negative_number(x) is None for x in v))
    return None if ok else "a number >= 0 or a list of them"


#: Type and range of every top-level key.
CONFIG_SCHEMA: dict[str, Any] = {
    "name": _string,
    "tasks": _list_of(_string, "task names"),
    "zones": _list_of(_string, "zone shapes"),
    "policies": _list_of(_string, "policy names"),
    "safety": _list_of(_bool, "booleans"),
    "constraints": _list_of(_string, "constraint sets"),
    "pretrained": _list_of(_string, "policy names"),
    "seeds": _list_of(_int_at_least(0), "integers >= 0"),
    "rollouts": _int_at_least(1),
    "demos": _int_at_least(1),
    "workers": _int_at_least(0),
    "device": _device,
    "gpus_per_unit": _gpus,
    "tf32": _bool,
    "budgets": _table,
    "recovery_demos": _table,
    "algo_kwargs": _table,
    "task_algo_kwargs": _table,
    "filter": _table,
    "clf": _table,
    "task_space": _table,
    "random_zones": _table,
    "paths": _table,
    "custom_policies": _table,
}
#: Type and range of every ``[filter]`` key: the filter options
#: (:class:`~ssp_gym.wrappers.options.FilterOptions`) a TOML table may set (the rest take
#: objects: a model, barriers, functions). The names are checked against the options in the
#: tests; the string options' values are checked by ``FilterOptions``.
FILTER_SCHEMA: dict[str, Any] = {
    "gamma": _positive_number,
    "margin": _non_negative_number,
    "curvature": _non_negative_number,
    "e_sdot": _bounds,
    "e_s": _bounds,
    "env_zones": _bool,
    "robust": _bool,
    "escape_deadlock": _bool,
    "workspace": _bool,
    "sampled_data": _string,
    "invalid_action": _string,
    "unsafe_start": _string,
    "solver": _string,
    "adapt_bounds": _bool,
    "allow_model_mismatch": _bool,
}
FILTER_KEYS = frozenset(FILTER_SCHEMA)


def _scale(v: Any) -> str | None:
    ok = isinstance(v, list) and v and all(_positive_number(x) is None for x in v)
    return None if ok else "a list of positive numbers (one per model state entry)"


#: The frames of the behavioural tube, :data:`ssp_gym.wrappers.task_space.FRAMES` (named here
#: so that loading a profile imports no wrapper; a test ties the two).
TUBE_FRAMES = ("task", "absolute")


def _frame(v: Any) -> str | None:
    return None if v in TUBE_FRAMES else f"one of {list(TUBE_FRAMES)}"


#: Type and range of every ``[task_space]`` key: the behavioural barrier's ``radius``,
#: ``scale`` and ``frame`` (:class:`~ssp_gym.wrappers.TaskSpaceWrapper`) and how many scripted
#: demonstrations it is built from (``demos``).
TASK_SPACE_SCHEMA: dict[str, Any] = {
    "radius": _positive_number,
    "scale": _scale,
    "frame": _frame,
    "demos": _int_at_least(1),
}
#: ``[task_space]`` values a profile does not set: the wrapper's own, the paper's 100 zone-free
#: scripted demonstrations per task, the tube in the task frame (positions relative to the
#: object, goal or peg of the current phase, :mod:`ssp_gym.wrappers.task_space`) with radius 2
#: scaled units (20 mm or 0.2 rad, room for a detour around a zone on the demonstrations'
#: route). ``benchmarks/tube_frames.py`` compares this tube with the world-frame one at 100
#: and 1000 demonstrations (RESULTS.md, "Spatial and behavioural constraints").
TASK_SPACE_DEFAULTS: dict[str, Any] = {"radius": 2.0, "demos": 100, "frame": "task"}


def _refuse_unknown(keys: Any, known: Any, where: str, source: str) -> None:
    """``ValueError`` naming the first key of ``keys`` not in ``known``, with the closest known
    one (a misspelt key must not be ignored: its setting would silently not apply)."""
    known = sorted(known)
    for key in sorted(map(str, keys)):
        if key not in known:
            near = closest(key, known)
            hint = f"; did you mean {near!r}?" if near else ""
            raise ValueError(f"{source}: unknown {where} key {key!r}{hint} (known: "
                             f"{', '.join(known)})")


def check_config_table(data: Any, source: str = "benchmark config") -> None:
    """Raise :class:`ValueError` naming ``source`` (the file) and the key for the first entry of
    a parsed profile whose type or range is wrong (see :data:`CONFIG_SCHEMA`,
    :data:`FILTER_SCHEMA`); unknown keys are reported too, with the closest known key."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: a benchmark config must be a table, got {data!r}")
    _refuse_unknown(data, CONFIG_SCHEMA, "benchmark config", source)
    for key, value in data.items():
        need = CONFIG_SCHEMA[key](value)
        if need is not None:
            raise ValueError(f"{source}: {key} must be {need}, got {value!r}")
    _refuse_unknown(data.get("budgets", {}), TRAINED_POLICIES, "[budgets]", source)
    for algo, steps in data.get("budgets", {}).items():
        if not _is_int(steps) or steps < 1:
            raise ValueError(f"{source}: budgets.{algo} must be an integer >= 1 (training "
                             f"steps of {algo}), got {steps!r}")
    # (here, not at the top: start-up time, the policies' demonstrations load the envs: PyBullet)
    from ssp_gym.policies.demos import RECOVERY_ALGOS

    for algo, kwargs in data.get("algo_kwargs", {}).items():
        if algo not in TRAINED_POLICIES or not isinstance(kwargs, dict):
            raise ValueError(f"{source}: algo_kwargs.{algo} must be a table of keyword "
                             f"arguments of a trained policy {list(TRAINED_POLICIES)}, got "
                             f"{kwargs!r}")
    for task, table in data.get("task_algo_kwargs", {}).items():
        if task not in ALL_TASKS or not isinstance(table, dict):
            raise ValueError(f"{source}: task_algo_kwargs.{task} must be a table of tables per "
                             f"trained policy for one of the tasks {list(ALL_TASKS)}, got "
                             f"{table!r}")
        for algo, kwargs in table.items():
            if algo not in TRAINED_POLICIES or not isinstance(kwargs, dict):
                raise ValueError(f"{source}: task_algo_kwargs.{task}.{algo} must be a table of "
                                 f"keyword arguments of a trained policy "
                                 f"{list(TRAINED_POLICIES)}, got {kwargs!r}")
    for algo, count in data.get("recovery_demos", {}).items():  # a count for every task
        if algo not in RECOVERY_ALGOS:
            raise ValueError(f"{source}: recovery_demos.{algo}: only the imitation learners "
                             f"{list(RECOVERY_ALGOS)} learn from recovery demonstrations")
        if not _is_int(count) or count < 0:
            raise ValueError(f"{source}: recovery_demos.{algo} must be an integer >= 0, got "
                             f"{count!r}")
    table = data.get("filter", {})
    _refuse_unknown(table, FILTER_KEYS, "[filter]", source)
    for key, value in table.items():
        need = FILTER_SCHEMA[key](value)
        if need is not None:
            raise ValueError(f"{source}: [filter] {key} must be {need}, got {value!r}")
    table = data.get("task_space", {})
    _refuse_unknown(table, TASK_SPACE_SCHEMA, "[task_space]", source)
    for key, value in table.items():
        need = TASK_SPACE_SCHEMA[key](value)
        if need is not None:
            raise ValueError(f"{source}: [task_space] {key} must be {need}, got {value!r}")
    _refuse_unknown(data.get("clf", {}), CLF_KEYS, "[clf]", source)
    _check_paths_table(data.get("paths", {}), source)


def _check_paths_table(table: dict[str, Any], source: str) -> None:
    """``[paths]``: ``enabled`` strictly true or false, every other key a setting of
    :class:`~ssp_gym.benchmark.paths.config.PathExperimentConfig`, also when the experiment is
    disabled (a misspelt key must not wait for the day it is enabled)."""
    # (here, not at the top: start-up time, the path experiment's settings load its env: PyBullet)
    from ssp_gym.benchmark.paths.config import PathExperimentConfig

    if "enabled" in table and not isinstance(table["enabled"], bool):
        raise ValueError(f"{source}: [paths] enabled must be true or false, got "
                         f"{table['enabled']!r}")
    known = {"enabled", *(f.name for f in dataclasses.fields(PathExperimentConfig))}
    _refuse_unknown(table, known, "[paths]", source)


#: The :class:`~ssp_gym.policies.CLFPolicy` keywords a TOML ``[clf]`` table may set. Checked
#: against its signature in the tests.
CLF_KEYS = frozenset({"beta", "delta", "c", "via_radius", "via_patience", "saturation",
                      "position_only"})
