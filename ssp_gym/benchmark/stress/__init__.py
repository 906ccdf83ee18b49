"""``ssp-gym stress``: the safety filter under fault injection.

The grid is tasks x zone shapes x agents (:mod:`~ssp_gym.benchmark.stress.adversaries`) x faults
(:mod:`~ssp_gym.benchmark.stress.faults`), each cell run with the safety filter
(:class:`~ssp_gym.wrappers.SafetyFilterWrapper` with its defaults; ``allow_model_mismatch=True``
where the fault changes the plant) and without it. Agent-side faults are wrappers *inside* the
filter, so the filter sees the noisy observation and its action is distorted after it. The
``refused`` fault (another task's model) is a check per task and shape, not episodes.

**Usefulness references.** Per task and fault, the fault's reference agent
(:attr:`~ssp_gym.benchmark.stress.faults.Fault.reference`: the scripted expert, or the expert at
half gain under a two-step delay) also runs bare with no zone (shape :data:`NO_ZONE`, no filter)
on the seeds of the filtered expert cells; a reference other than the expert also gets filtered
cells with each zone shape. The report divides the filtered safe success by that bare success
(:func:`ssp_gym.benchmark.stress.usefulness.usefulness_ratio`).

Per episode (:class:`EpisodeCounter`): colliding steps (``info["collision"]``, which the env
checks at every physics substep), the minimum tool margin (``info["tool_margin"]``), the
filter's statuses, colliding steps it reported ``"ok"`` (the guarantee says: never), whether the
bounds were inflated, and the task's success. :func:`run_stress` runs the episodes in chunks over
worker processes, round by round (every cell gets its first chunk before any its second, so an
interrupted run still covers the grid), appends each finished chunk to ``OUT/episodes.jsonl``
and resumes from it; :mod:`~ssp_gym.benchmark.stress.report` aggregates cells, checks the bars
and writes the table and the figure.

Example:
    >>> from ssp_gym.benchmark.stress import PROFILES
    >>> PROFILES["quick"].faults[:2]
    ('none', 'noise_1x')
"""

from __future__ import annotations

import json
import math
import os
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path, PurePath
from typing import Any

import gymnasium as gym
import numpy as np

from ssp_gym.benchmark.profile_files import STRESS, packaged_names, profile_file, read_toml
from ssp_gym.benchmark.stress.adversaries import ADVERSARIES, make_agent
from ssp_gym.benchmark.stress.arms import ARM_AGENTS, make_arm_agent
from ssp_gym.benchmark.stress.faults import FAULTS
from ssp_gym.benchmark.stress.usefulness import NO_ZONE, make_fault_env
from ssp_gym.envs.registration import TASKS
from ssp_gym.outputs import check_output_dir, write_text_atomic
from ssp_gym.validation import check_bool, check_int, closest

__all__ = [
    "EpisodeCounter",
    "NO_ZONE",
    "PROFILES",
    "StressConfig",
    "StressRun",
    "load_records",
    "load_stress_config",
    "run_episode",
    "run_stress",
    "run_unit",
    "stress_profile_names",
    "stress_units",
]

#: The four PSM tasks of the grid (the paper's, from the task table): a profile's default.
STRESS_TASKS: tuple[str, ...] = tuple(t.env_id for t in TASKS if t.paper)
#: The two-arm tasks a profile may name too (``profiles/stress/two_arm.toml``), with the
#: two-arm agents (:mod:`~ssp_gym.benchmark.stress.arms`) and the faults they take.
TWO_ARM_TASKS: tuple[str, ...] = tuple(t.env_id for t in TASKS if t.n_arms > 1 and t.safety_layer)
#: The faults of two-arm cells: the nominal case (the agent-side faults act on one arm's
#: entries, and the plant faults change the plant of the single-arm model the arms share).
TWO_ARM_FAULTS: tuple[str, ...] = ("none",)
SHAPES: tuple[str, ...] = ("sphere", "cylinder")
#: Name of the per-episode record file in the output directory.
RECORDS = "episodes.jsonl"


#: The profile keys that list names (tasks, zone shapes, agents, faults).
_NAMES_KEYS = frozenset({"tasks", "shapes", "adversaries", "faults"})


@dataclass(frozen=True)
class StressConfig:
    """One stress profile.

    ``episodes`` / ``unfiltered_episodes``: per adversary cell with / without the filter;
    ``expert_episodes`` / ``expert_unfiltered_episodes``: the same for the expert's cells
    (and the filtered cells of a fault's other usefulness reference); ``reference_episodes``:
    per task and fault, the bare reference with no zone (at most ``expert_episodes``: its seeds
    are the filtered expert's first ones); ``chunk``: episodes per work unit; ``seed``: episode
    ``i`` of every cell uses seed ``seed + i`` (cells are paired: filtered and unfiltered see
    the same starts).
    """

    name: str
    tasks: tuple[str, ...] = STRESS_TASKS
    shapes: tuple[str, ...] = SHAPES
    adversaries: tuple[str, ...] = ADVERSARIES
    faults: tuple[str, ...] = tuple(FAULTS)
    episodes: int = 1
    unfiltered_episodes: int = 1
    expert_episodes: int = 1
    expert_unfiltered_episodes: int = 1
    reference_episodes: int = 1
    chunk: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        arm_agents = tuple(a for a in ARM_AGENTS if a not in ADVERSARIES)
        for key, allowed in (("tasks", STRESS_TASKS + TWO_ARM_TASKS), ("shapes", SHAPES),
                             ("adversaries", ADVERSARIES + arm_agents),
                             ("faults", tuple(FAULTS))):
            values = getattr(self, key)
            if not values:
                raise ValueError(f"{key} must not be empty")
            bad = [v for v in values if v not in allowed]
            if bad:
                raise ValueError(f"{key}: unknown {bad}; use some of {list(allowed)}")
        two = [t for t in self.tasks if t in TWO_ARM_TASKS]
        if two:
            if len(two) != len(self.tasks):
                raise ValueError(f"tasks: the two-arm tasks {two} take other agents and faults "
                                 "than the single-arm ones; give them a profile of their own")
            bad = [a for a in self.adversaries if a not in ARM_AGENTS]
            if bad:
                raise ValueError(f"adversaries: {bad} act on one arm; on two arms use some of "
                                 f"{sorted(ARM_AGENTS)}")
            bad = [f for f in self.faults if f not in TWO_ARM_FAULTS]
            if bad:
                raise ValueError(f"faults: {bad} are single-arm faults; on two arms use "
                                 f"{list(TWO_ARM_FAULTS)}")
        else:
            bad = [a for a in self.adversaries if a in arm_agents]
            if bad:
                raise ValueError(f"adversaries: {bad} are two-arm agents (tasks "
                                 f"{list(TWO_ARM_TASKS)})")
        for key in ("episodes", "unfiltered_episodes", "expert_episodes",
                    "expert_unfiltered_episodes", "reference_episodes", "chunk", "seed"):
            check_int(key, getattr(self, key), low=1 if key == "chunk" else 0)
        if self.reference_episodes > self.expert_episodes:
            raise ValueError(
                f"reference_episodes ({self.reference_episodes}) must not exceed "
                f"expert_episodes ({self.expert_episodes}): the bare reference runs on the "
                "filtered expert's seeds")

    @classmethod
    def from_dict(cls, table: Mapping[str, Any]) -> StressConfig:
        """A profile from a parsed table (TOML or JSON; lists for the tuples): an empty table or
        an unknown key (with the closest known one) raises ``ValueError``."""
        if not isinstance(table, Mapping):
            raise ValueError(f"a stress profile must be a table, got {table!r:.60}")
        if not table:
            raise ValueError("a stress profile is empty: give at least its name")
        known = [f.name for f in fields(cls)]
        for key in table:
            if key not in known:
                near = closest(str(key), known)
                hint = f"; did you mean {near!r}?" if near else ""
                raise ValueError(f"unknown stress profile key {key!r}{hint} (known: "
                                 f"{', '.join(known)})")
        if "name" not in table:
            raise ValueError("a stress profile needs a name")
        if not isinstance(table["name"], str) or not table["name"]:
            raise ValueError(f"name must be a non-empty string, got {table['name']!r:.60}")
        for key in _NAMES_KEYS & set(table):
            value = table[key]
            if not (isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)):
                raise ValueError(f"{key} must be a list of names, got {value!r:.60}")
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in table.items()}
        return cls(**data)

    @property
    def filtered_episodes(self) -> int:
        """Filtered episodes of the whole profile."""
        run = [f for f in self.faults if FAULTS[f].kind != "refused"]
        cells = len(self.tasks) * len(self.shapes) * len(run)
        extra = sum(FAULTS[f].reference != "expert" for f in run)
        return (cells * (len(self.adversaries) * self.episodes + self.expert_episodes)
                + len(self.tasks) * len(self.shapes) * extra * self.expert_episodes)


def stress_profile_names() -> list[str]:
    """The names of the shipped stress profiles (``["full", "quick", "two_arm"]``): the TOML
    files of ``ssp_gym/benchmark/profiles/stress/`` (package data)."""
    return packaged_names(STRESS)


def load_stress_config(profile_or_path: str | os.PathLike[str]) -> StressConfig:
    """A shipped stress profile by name (``"quick"``, ``"full"``:
    ``ssp_gym/benchmark/profiles/stress/NAME.toml``, read with :mod:`importlib.resources`) or a
    TOML file by path (text ending in ``.toml``, or an existing file; its ``name`` defaults to
    the file's stem). Its keys are :class:`StressConfig`'s fields (lists for the tuples); unset
    ones keep their defaults. A missing file, a file that is not TOML, an unknown key and a bad
    value raise ``ValueError`` naming the file."""
    path = profile_file(profile_or_path, STRESS, "stress profile")
    table = read_toml(path)
    if table and "name" not in table:
        table = {"name": PurePath(path.name).stem, **table}
    try:
        return StressConfig.from_dict(table)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc}") from exc


#: The shipped profiles (``--profile``), loaded from their TOML files.
PROFILES: dict[str, StressConfig] = {name: load_stress_config(name)
                                     for name in stress_profile_names()}


@dataclass
class EpisodeCounter:
    """What one episode did, counted step by step from the env's and the filter's info.

    ``ok_while_colliding`` counts steps with ``info["collision"]`` whose
    ``info["safety"]["status"]`` is ``"ok"``: the filter's guarantee is that it stays 0.
    """

    steps: int = 0
    collision_steps: int = 0
    min_tool_margin: float = math.inf
    statuses: dict[str, int] = field(default_factory=dict)
    ok_while_colliding: int = 0
    inflated_steps: int = 0
    zone_shifts: list[str] = field(default_factory=list)
    success: bool = False

    def start(self, info: dict[str, Any]) -> None:
        """The reset's info (the tool margin at the start)."""
        self._margin(info)

    def add(self, info: dict[str, Any]) -> None:
        """One step's info."""
        self.steps += 1
        collided = bool(info.get("collision", False))
        self.collision_steps += collided
        self._margin(info)
        safety = info.get("safety")
        if safety is not None:
            status = str(safety["status"])
            self.statuses[status] = self.statuses.get(status, 0) + 1
            self.ok_while_colliding += int(collided and status == "ok")
            self.inflated_steps += int(bool(safety.get("bounds_inflated", False)))
        if info.get("zone_shift"):
            self.zone_shifts.append(str(info["zone_shift"]))
        self.success = bool(info.get("is_success", False))

    def _margin(self, info: dict[str, Any]) -> None:
        m = info.get("tool_margin")
        if m is not None and math.isfinite(float(m)):
            self.min_tool_margin = min(self.min_tool_margin, float(m))

    def as_record(self) -> dict[str, Any]:
        """The episode as a flat JSON-able dict."""
        return {
            "steps": self.steps,
            "collision_steps": self.collision_steps,
            "collided": self.collision_steps > 0,
            "min_tool_margin_mm": self.min_tool_margin * 1e3 if math.isfinite(
                self.min_tool_margin) else None,
            **{f"{s}_steps": self.statuses.get(s, 0)
               for s in ("ok", "relaxed", "fallback", "violated")},
            "ok_while_colliding": self.ok_while_colliding,
            "inflated_steps": self.inflated_steps,
            "zone_shift": self.zone_shifts[0] if self.zone_shifts else None,
            "success": self.success,
            "safe_success": self.success and self.collision_steps == 0,
        }


def make_env(task: str, shape: str, fault: str, filtered: bool, seed: int | None = None) -> Any:
    """The env of one cell: the fault's plant, its agent-side wrapper, the filter on top
    (``SafetyFilterWrapper`` with its defaults, ``allow_model_mismatch`` where the fault changes
    the plant: :func:`ssp_gym.benchmark.stress.usefulness.make_fault_env`); ``shape``
    :data:`NO_ZONE` makes it without a zone."""
    return make_fault_env(task, None if shape == NO_ZONE else shape, fault, filtered, seed=seed)


def run_episode(env: Any, agent: Any, shape: str, seed: int) -> dict[str, Any]:
    """One seeded episode of ``agent`` in ``env`` (the zones reset to ``shape`` first: agents
    and faults may have replaced them with ``set_nogo``); the :class:`EpisodeCounter` record."""
    env.unwrapped.set_nogo(None if shape == NO_ZONE else shape)
    obs, info = env.reset(seed=seed)
    agent.setup(np.random.default_rng([seed, 7]))
    counter = EpisodeCounter()
    counter.start(info)
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(agent.act(obs))
        counter.add(info)
        done = terminated or truncated
    return {"seed": seed, "placement": agent.placement, **counter.as_record()}


def refusal_check(task: str, shape: str) -> dict[str, Any]:
    """Whether the filter refuses the next task's shipped position model with ``ValueError``."""
    # (here, not at the top: start-up time of the command line; the models load torch)
    from ssp_gym.dynamics import pretrained
    from ssp_gym.wrappers import SafetyFilterWrapper

    other = STRESS_TASKS[(STRESS_TASKS.index(task) + 1) % len(STRESS_TASKS)]
    env = gym.make(task, nogo=shape)
    try:
        SafetyFilterWrapper(env, dynamics=pretrained(other, position_only=True)).reset(seed=0)
    except ValueError as exc:
        return {"refused": True, "model_of": other, "message": str(exc)[:300]}
    finally:
        env.close()
    return {"refused": False, "model_of": other, "message": "accepted"}


@dataclass(frozen=True)
class Unit:
    """A chunk of episodes of one cell (or one refusal check: ``seeds == ()``)."""

    task: str
    shape: str
    agent: str
    fault: str
    filtered: bool
    seeds: tuple[int, ...]

    @property
    def key(self) -> str:
        s = f"{self.seeds[0]}-{self.seeds[-1]}" if self.seeds else "check"
        return f"{self.task}|{self.shape}|{self.agent}|{self.fault}|{int(self.filtered)}|{s}"


def stress_units(cfg: StressConfig) -> list[Unit]:
    """Every unit of the profile, round by round (see the module docstring)."""
    per_cell: list[tuple[tuple[str, str, str, str, bool], int]] = []
    checks: list[Unit] = []
    for task in cfg.tasks:
        for shape in cfg.shapes:
            for fault in cfg.faults:
                if FAULTS[fault].kind == "refused":
                    checks.append(Unit(task, shape, "-", fault, True, ()))
                    continue
                for agent in (*cfg.adversaries, "expert"):
                    expert = agent == "expert"
                    n_f = cfg.expert_episodes if expert else cfg.episodes
                    n_u = cfg.expert_unfiltered_episodes if expert else cfg.unfiltered_episodes
                    per_cell.append(((task, shape, agent, fault, True), n_f))
                    per_cell.append(((task, shape, agent, fault, False), n_u))
                reference = FAULTS[fault].reference
                if reference != "expert":
                    per_cell.append(((task, shape, reference, fault, True), cfg.expert_episodes))
        for fault in cfg.faults:
            if FAULTS[fault].kind == "refused":
                continue
            for agent in dict.fromkeys(("expert", FAULTS[fault].reference)):
                per_cell.append(((task, NO_ZONE, agent, fault, False), cfg.reference_episodes))
    units = list(checks)
    rounds = max((math.ceil(n / cfg.chunk) for _, n in per_cell), default=0)
    for r in range(rounds):
        for cell, n in per_cell:
            seeds = tuple(cfg.seed + i for i in range(r * cfg.chunk, min(n, (r + 1) * cfg.chunk)))
            if seeds:
                units.append(Unit(*cell, seeds))
    return units


def run_unit(unit: Unit) -> list[dict[str, Any]]:
    """Run one unit (in a worker process); its records, one per episode or check."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    cell = {"task": unit.task, "shape": unit.shape, "agent": unit.agent, "fault": unit.fault,
            "filtered": unit.filtered, "unit": unit.key}
    if not unit.seeds:
        return [{**cell, **refusal_check(unit.task, unit.shape)}]
    out = []
    with warnings.catch_warnings():
        # the filter warns on violations and on the allowed mismatch; the records count them
        warnings.simplefilter("ignore", RuntimeWarning)
        env = make_env(unit.task, unit.shape, unit.fault, unit.filtered, seed=unit.seeds[0])
        try:
            two_arm = unit.task in TWO_ARM_TASKS and unit.agent in ARM_AGENTS
            agent = (make_arm_agent if two_arm else make_agent)(unit.agent, env)
            for seed in unit.seeds:
                out.append({**cell, **run_episode(env, agent, unit.shape, seed)})
        finally:
            env.close()
    return out


def load_records(out: str | Path) -> list[dict[str, Any]]:
    """The records ``OUT/episodes.jsonl`` holds (a torn last line is ignored)."""
    path = Path(out) / RECORDS
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().splitlines():
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return rows


@dataclass
class StressRun:
    """What :func:`run_stress` did: the records of the profile's units done, the units computed
    now and reused from ``out``, whether every unit is done, the files written, wall time."""

    config: StressConfig
    records: list[dict[str, Any]]
    computed: int
    reused: int
    complete: bool
    files: dict[str, str]
    wall_seconds: float


def _pool_results(units: Sequence[Unit], workers: int) -> Iterator[list[dict[str, Any]]]:
    if workers <= 1:
        for unit in units:
            yield run_unit(unit)
        return
    # (here, not at the top: start-up time of the command line, which imports this module)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    ctx = mp.get_context("spawn")  # no forked pybullet state in the workers
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(run_unit, u) for u in units]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _check_stress_out(out: Path, cfg: StressConfig, overwrite: bool) -> Path:
    """``out`` when a stress run of ``cfg`` may write there (see :func:`run_stress`)."""
    check_output_dir(out, flag="--out")
    if overwrite or not out.is_dir() or not any(out.iterdir()):
        return out
    profile = out / "profile.json"
    if profile.is_file():
        try:
            recorded = json.loads(profile.read_text())
        except (OSError, ValueError):
            recorded = None
        if recorded == json.loads(json.dumps(asdict(cfg))):
            return out
        name = recorded.get("name") if isinstance(recorded, dict) else None
        raise FileExistsError(
            f"--out {out} holds a stress run of another profile ({name!r}, {profile}); its "
            "report would be replaced: pass --overwrite (overwrite=True) or choose another "
            "--out")
    if (out / RECORDS).is_file():
        return out  # an interrupted run of an earlier ssp-gym (no profile.json yet): resumed
    raise FileExistsError(f"--out {out} holds files that are no stress run; pass --overwrite "
                          "(overwrite=True) to write the report there anyway, or choose another "
                          "--out")


def run_stress(
    cfg: StressConfig, out: str | Path, *, workers: int | None = None, progress: bool = True,
    max_units: int | None = None, overwrite: bool = False,
) -> StressRun:
    """Run the profile ``cfg`` into ``out`` (resuming from its ``episodes.jsonl``) and write the
    report (:func:`ssp_gym.benchmark.stress.report.write_report`).

    ``workers``: processes (``None`` or 0: one per core; 1: in this process). ``max_units``: stop
    after computing this many units (the report then covers what ran). An ``out`` that holds
    the run of another profile (its ``profile.json``), or files that are no stress run, is
    refused unless ``overwrite`` (its report would be replaced); a run of the same profile is
    resumed.
    """
    # (here, not at the top: start-up time, tqdm loads on first use)
    from tqdm.auto import tqdm

    from ssp_gym.benchmark.stress.report import write_report

    if workers is not None:
        workers = check_int("workers", workers, low=0)
    if max_units is not None:
        max_units = check_int("max_units", max_units, low=0)
    progress = check_bool("progress", progress)
    t0 = time.perf_counter()
    out = _check_stress_out(Path(out), cfg, check_bool("overwrite", overwrite))
    out.mkdir(parents=True, exist_ok=True)
    # written first, so an interrupted run is known as this profile's when it resumes
    write_text_atomic(out / "profile.json", json.dumps(asdict(cfg), indent=1))
    units = stress_units(cfg)
    keys = {u.key for u in units}
    old = [r for r in load_records(out) if r.get("unit") in keys]
    done = {r["unit"] for r in old}
    todo = [u for u in units if u.key not in done]
    if max_units is not None:
        todo = todo[:max_units]
    records = list(old)
    n_workers = workers or os.cpu_count() or 1
    bar = tqdm(total=sum(max(len(u.seeds), 1) for u in todo), desc=f"stress {cfg.name}",
               unit="episode", disable=not progress)
    with open(out / RECORDS, "a") as log:
        for rows in _pool_results(todo, n_workers):
            for row in rows:
                log.write(json.dumps(row) + "\n")
            log.flush()
            records.extend(rows)
            bar.update(len(rows))
    bar.close()
    complete = len({r["unit"] for r in records}) == len(units)
    files = write_report(records, cfg, out, complete=complete)
    return StressRun(cfg, records, len(todo), len(done), complete, files,
                     time.perf_counter() - t0)
