"""Benchmark configuration: which grid to run, with which budgets (a TOML file per profile).

A profile is a TOML file. The shipped ones (``quick``, ``full``, ``results``, ``table2``, ...) are
package data in ``ssp_gym/benchmark/profiles/`` (:func:`load_config` finds them by name, through
:mod:`importlib.resources`, so an installed wheel has them too); a user's own is given by path
(``ssp-gym benchmark --config my.toml``). Keys (all optional, defaults below)::

    name = "quick"                      # label written into the results
    tasks = ["NeedleReach", "NeedlePick", "GauzeRetrieve", "PegTransfer"]  # the default; or
                                        # "NeedleRegrasp", "BiPegTransfer" (benchmark.grid.tasks)
    zones = ["cylinder", "sphere"]      # no-go zone shapes (the env's default zone of each),
                                        # "random": zones sampled per episode ([random_zones]),
                                        # or "none": no zone (Table II's zone-free env;
                                        # bare cells only)
    policies = ["clf", "dp", "dex"]     # clf, dp, dex, bc, sac, td3, ddpg (with HER), ppo,
                                        # expert, adversary
    safety = [false, true]              # without / with the SSP safety layer
    constraints = ["joint"]             # what the SSP rows enforce: "spatial" (the zones and
                                        # walls, SafetyFilterWrapper), "behavioural" (the
                                        # demonstrations, TaskSpaceWrapper), "joint" (both in
                                        # one QP, behavioural rows relaxed first: the paper's)
    pretrained = []                     # trained policies taken from the shipped files
                                        # (ssp_gym.policies.load_pretrained) instead of
                                        # trained here, e.g. ["dp", "dex"]; `ssp-gym benchmark
                                        # --train` trains them anyway
    seeds = [0, 1, 2]                   # training seed of a policy; also picks its rollouts
    rollouts = 20                       # evaluation episodes per cell and seed
    demos = 100                         # expert demonstrations per task (DP, DEX, BC)
    workers = 0                         # parallel processes (0: one per CPU core)
    device = "auto"                     # where the trainings run: "auto" (CUDA, else MPS,
                                        # else the CPU of the machine a unit runs on), "cpu",
                                        # "cuda", "cuda:N", "mps" (ssp_gym.devices); the
                                        # evaluation cells always run on the CPU. Not part of
                                        # a cache key: it says where, not what
    gpus_per_unit = 1                   # --backend ray: GPUs each training unit requests
                                        # (a fraction below 1, e.g. 0.25 puts four on a GPU);
                                        # unset: 1 where device names CUDA, or is "auto" on
                                        # a Ray cluster with GPUs, else 0. Evaluation units
                                        # request none
    tf32 = false                        # CUDA may compute float32 in TF32 (ssp_gym.devices);
                                        # when true, part of the trainings' cache keys

    [budgets]                           # training steps: env steps (dex, sac, td3, ddpg, ppo),
                                        # gradient steps (dp, bc); a trained policy without
                                        # one: ssp_gym.policies.training.DEFAULT_STEPS
    dp = 20000
    dex = 100000

    [algo_kwargs.sac]                   # constructor keywords of a trained algorithm
    train_freq = 100                    # (train_policy's algo_kwargs), e.g. the original DEX
    gradient_steps = 40                 # code base's schedule for every agent; part of the
                                        # training's cache key

    [task_algo_kwargs.NeedlePick.dex]   # per task: keywords over [algo_kwargs.<algo>] for the
    updates_per_episode = 100           # trainings of that task only (part of their cache
                                        # keys; the other tasks' keys stay as they were)

    [recovery_demos]                    # recovery demonstrations of the imitation learners
    dp = 100                            # (ssp_gym.policies.demos.recovery_demonstrations) on
                                        # top of `demos`, on every task; unset: the per-task
                                        # default (ssp_gym.policies.demos.DP_RECOVERY_DEMOS)

    [filter]                            # keyword arguments of SafetyFilterWrapper (those
    gamma = 10.0                        # TaskSpaceWrapper shares reach it too)

    [task_space]                        # the behavioural barrier (TaskSpaceWrapper) of the
    radius = 2.0                        # behavioural and joint rows: radius, scale, frame
    demos = 100                         # ("task" or "absolute") and the scripted
    frame = "task"                      # demonstrations it keeps near (zone-free, reset
                                        # seeds 0..demos-1, collected once per task)

    [custom_policies]                   # your own agents (NAME also in policies; rows NAME,
    mine = "runs/mine/model.zip"        # SSP-NAME): an SB3 zip, a .pt policy file or a
    other = "my_pkg.agents:make"        # factory (ssp_gym.benchmark.grid.agents); not trained

    [random_zones]                      # the zones of zones = ["random"] (every key:
    count = [1, 3]                      #  ssp_gym.benchmark.grid.random_zones.RandomZones)

    [clf]                               # keyword arguments of the CLF follower (CLFPolicy):
    saturation = "clip"                 # beta, delta, c, via_radius, via_patience, saturation,
                                        # position_only

    [paths]                             # the path-following experiment and the gain ablations
    enabled = true                      # (every other key: ssp_gym.benchmark.paths
    episodes = 20                       #  .PathExperimentConfig)

Policies are trained once per (task, algorithm, seed) on the env **without** zones (the
paper's base policies are the zone-unaware ones) and evaluated on every zone shape, bare and
under the safety layer (once per entry of ``constraints``). ``clf``, ``expert`` and
``adversary`` need no training.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any

from ssp_gym.benchmark.grid.agents import check_policy_names
from ssp_gym.benchmark.grid.config_schema import (  # the names and checks of a profile's keys
    _ZONES,
    ALL_TASKS,
    BENCH_POLICIES,
    CLF_KEYS,
    CONFIG_SCHEMA,
    CONSTRAINTS,
    FILTER_KEYS,
    FILTER_SCHEMA,
    TASK_SPACE_DEFAULTS,
    TASK_SPACE_SCHEMA,
    TRAINED_POLICIES,
    TUBE_FRAMES,
    _is_int,
    check_config_table,
)
from ssp_gym.benchmark.grid.tasks import PAPER_TASKS, env_id, grid_problem
from ssp_gym.benchmark.profile_files import (
    GRID,
    Traversable,
    find_packaged,
    packaged_names,
    profile_file,
    read_toml,
)

__all__ = [
    "ALL_TASKS",
    "BENCH_POLICIES",
    "BenchmarkConfig",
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
    "digest",
    "find_profile",
    "load_config",
    "profile_names",
]


@dataclass
class BenchmarkConfig:
    """One benchmark profile (see the module docstring for every key)."""

    name: str = "custom"
    tasks: list[str] = field(default_factory=lambda: list(PAPER_TASKS))
    zones: list[str] = field(default_factory=lambda: list(_ZONES))
    policies: list[str] = field(default_factory=lambda: ["clf", "dp", "dex"])
    safety: list[bool] = field(default_factory=lambda: [False, True])
    constraints: list[str] = field(default_factory=lambda: ["joint"])
    pretrained: list[str] = field(default_factory=list)
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    rollouts: int = 20
    demos: int = 100
    workers: int = 0
    device: str = "auto"
    gpus_per_unit: float | None = None
    tf32: bool = False
    budgets: dict[str, int] = field(default_factory=lambda: {"dp": 20_000, "dex": 100_000,
                                                             "bc": 4_000})
    recovery_demos: dict[str, int] = field(default_factory=dict)
    algo_kwargs: dict[str, dict[str, Any]] = field(default_factory=dict)
    task_algo_kwargs: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    filter: dict[str, Any] = field(default_factory=dict)
    clf: dict[str, Any] = field(default_factory=dict)
    task_space: dict[str, Any] = field(default_factory=dict)
    random_zones: dict[str, Any] = field(default_factory=dict)
    paths: dict[str, Any] = field(default_factory=lambda: {"enabled": True})
    custom_policies: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        def bad(msg: str) -> ValueError:
            return ValueError(f"benchmark config {self.name!r}: {msg}")

        check_config_table({key: getattr(self, key) for key in CONFIG_SCHEMA},
                           f"benchmark config {self.name!r}")

        for key in ("tasks", "zones", "policies", "safety", "constraints", "seeds"):
            value = getattr(self, key)
            if not isinstance(value, list) or not value:
                raise bad(f"{key} must be a non-empty list, got {value!r}")
            if len(set(map(repr, value))) != len(value):
                raise bad(f"{key} has duplicates: {value!r}")
        for task in self.tasks:
            if task not in ALL_TASKS:
                raise bad(f"unknown task {task!r}; choose from {list(ALL_TASKS)}")
        if (problem := grid_problem(self.tasks, self.zones, self.safety)) is not None:
            raise bad(problem)
        for zone in self.zones:
            if zone not in _ZONES:
                raise bad(f"unknown zone shape {zone!r}; choose from {list(_ZONES)}")
        check_policy_names(self)  # built-in or [custom_policies]; one-line errors
        for kind in self.constraints:
            if kind not in CONSTRAINTS:
                raise bad(f"unknown constraints {kind!r}; choose from {list(CONSTRAINTS)}")
        if "random" in self.zones or self.random_zones:
            self.random_zone_config()  # bad settings fail now, not in a worker
        if not all(isinstance(s, bool) for s in self.safety):
            raise bad(f"safety must be a list of booleans, got {self.safety!r}")
        if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                   for s in self.seeds):
            raise bad(f"seeds must be non-negative integers, got {self.seeds!r}")
        for key in ("rollouts", "demos"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise bad(f"{key} must be an integer >= 1, got {value!r}")
        if not _is_int(self.workers) or self.workers < 0:
            raise bad(f"workers must be an integer >= 0 (0: one per core), got {self.workers!r}")
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.devices import check_device_spec

        self.device = check_device_spec("device", self.device)
        if self.gpus_per_unit and self.device.split(":")[0] in ("cpu", "mps"):
            raise bad(f"gpus_per_unit = {self.gpus_per_unit} with device = {self.device!r}: "
                      "the trainings would hold GPUs they do not use (Ray manages CUDA GPUs "
                      "only); set device = 'cuda' or 'auto', or drop gpus_per_unit")
        for key in ("budgets", "filter"):
            if not isinstance(getattr(self, key), dict):
                raise bad(f"[{key}] must be a table, got {getattr(self, key)!r}")
        bad_pre = [a for a in self.pretrained if a not in TRAINED_POLICIES or a not in
                   self.policies]
        if bad_pre:
            raise bad(f"pretrained must name trained policies of this profile "
                      f"({[a for a in self.policies if a in TRAINED_POLICIES]}), got {bad_pre}")
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.policies.training import DEFAULT_STEPS

        for algo in self.trained_policies:
            self.budgets.setdefault(algo, DEFAULT_STEPS[algo])
            steps = self.budgets.get(algo)
            if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
                raise bad(f"budgets.{algo} must be an integer >= 1 (training steps of {algo}), "
                          f"got {steps!r}")
        unknown = set(self.budgets) - set(TRAINED_POLICIES)
        if unknown:
            raise bad(f"budgets for untrained or unknown policies: {sorted(unknown)}")
        if not isinstance(self.clf, dict):
            raise bad("[clf] must be a table")
        if self.clf:
            # (here, not at the top: start-up time of the command line, which imports this module)
            from ssp_gym.policies import CLFPolicy

            try:
                CLFPolicy(None, **self.clf)  # bad values fail now, not in a worker
            except (TypeError, ValueError) as exc:
                raise bad(f"bad [clf] table: {exc}") from exc
        if not isinstance(self.paths, dict):
            raise bad("[paths] must be a table")
        if self.paths_enabled:
            self.path_config()  # bad path settings fail now, not after the grid

    @property
    def task_space_settings(self) -> dict[str, Any]:
        """``[task_space]`` over :data:`TASK_SPACE_DEFAULTS`: the behavioural barrier's radius,
        frame, optional scale and number of demonstrations."""
        return {**TASK_SPACE_DEFAULTS, **self.task_space}

    def recovery_count(self, algo: str, task: str) -> int:
        """Recovery demonstrations ``algo`` trains with on ``task``: ``[recovery_demos]``, or
        where it does not name ``algo`` :func:`ssp_gym.policies.demos.default_recovery`."""
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.policies.demos import default_recovery

        if algo in self.recovery_demos:
            return int(self.recovery_demos[algo])
        return default_recovery(algo, env_id(task))

    def algo_kwargs_for(self, algo: str, task: str) -> dict[str, Any]:
        """Constructor keywords ``algo`` trains with on ``task``: ``[algo_kwargs.<algo>]``
        updated with ``[task_algo_kwargs.<task>.<algo>]`` (empty when neither sets any)."""
        return {**self.algo_kwargs.get(algo, {}),
                **self.task_algo_kwargs.get(task, {}).get(algo, {})}

    def training_kwargs_note(self) -> str:
        """The keywords the trainings get, for the reports: ``"dex: k = v; dex on NeedlePick:
        k = v"`` (empty when there are none)."""
        def fmt(kwargs: dict[str, Any]) -> str:
            return ", ".join(f"{k} = {v}" for k, v in kwargs.items())

        trained = self.trained_policies
        parts = [f"{a}: {fmt(kw)}" for a, kw in self.algo_kwargs.items() if kw and a in trained]
        parts += [f"{a} on {task}: {fmt(kw)}" for task, table in self.task_algo_kwargs.items()
                  if task in self.tasks for a, kw in table.items() if kw and a in trained]
        return "; ".join(parts)

    def random_zone_config(self) -> Any:
        """The :class:`~ssp_gym.benchmark.grid.random_zones.RandomZones` of ``[random_zones]``."""
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.benchmark.grid.random_zones import RandomZones

        try:
            return RandomZones.from_dict(self.random_zones)
        except (TypeError, ValueError) as exc:
            raise ValueError(
                f"benchmark config {self.name!r}: bad [random_zones] table: {exc}") from exc

    def train_gpus(self, cluster_gpus: float) -> float:
        """GPUs a training unit requests from Ray: ``gpus_per_unit``, or where unset 1 if
        ``device`` names CUDA or is ``"auto"`` while the cluster has ``cluster_gpus > 0``,
        else 0 (the module docstring)."""
        if self.gpus_per_unit is not None:
            return float(self.gpus_per_unit)
        kind = self.device.split(":")[0]
        return 1.0 if kind == "cuda" or (kind == "auto" and cluster_gpus > 0) else 0.0

    @property
    def trained_policies(self) -> list[str]:
        """The configured policies that need training here (not taken from shipped files)."""
        return [a for a in self.policies if a in TRAINED_POLICIES and a not in self.pretrained]

    @property
    def paths_enabled(self) -> bool:
        """Whether the path-following experiment runs (``[paths] enabled``, checked to be a
        bool: ``"no"`` is refused, not read as true)."""
        enabled = self.paths.get("enabled", True)
        if not isinstance(enabled, bool):
            raise ValueError(f"benchmark config {self.name!r}: [paths] enabled must be true or "
                             f"false, got {enabled!r}")
        return enabled

    def path_config(self) -> Any:
        """The :class:`~ssp_gym.benchmark.paths.PathExperimentConfig` of ``[paths]``."""
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.benchmark.paths.config import PathExperimentConfig

        table = {k: v for k, v in self.paths.items() if k != "enabled"}
        try:
            return PathExperimentConfig(**table)
        except TypeError as exc:
            raise ValueError(f"benchmark config {self.name!r}: bad [paths] table: {exc}") from exc

    def as_dict(self) -> dict[str, Any]:
        """Plain dict (what ``config.json`` of a run holds)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], name: str | None = None) -> BenchmarkConfig:
        """Build from a parsed TOML/JSON table; unknown keys and an empty table raise
        ``ValueError`` (an empty profile would run the whole default grid: hours of
        training)."""
        source = f"benchmark config {name!r}" if name else "benchmark config"
        check_config_table(data, source)
        if not data:
            raise ValueError(f"{source} is empty: it would run the whole default grid (hours "
                             "of training); name at least the tasks, zones and policies (see "
                             "the quick profile, ssp_gym/benchmark/profiles/quick.toml)")
        data = dict(data)
        if name is not None and "name" not in data:
            data["name"] = name
        return cls(**data)


def digest(obj: Any) -> str:
    """Short stable hash of a JSON-serialisable object (cache keys)."""
    text = json.dumps(obj, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:10]


def profile_names() -> list[str]:
    """The names of the shipped grid profiles (``["clf_heldout", ..., "quick", ...]``), sorted."""
    return packaged_names(GRID)


def find_profile(name: str) -> Traversable:
    """The shipped grid profile ``name`` (package data, ``ssp_gym/benchmark/profiles/NAME.toml``
    read with :mod:`importlib.resources`; ``random-zones`` finds ``random_zones.toml``).

    Only the package is searched, not the current directory: a name means the same profile
    wherever the command runs (a user's own file is given by path, ``--config PATH``).

    Raises:
        ValueError: no such profile (the message lists the shipped ones).
    """
    return find_packaged(name, GRID)


def load_config(profile_or_path: str | os.PathLike[str]) -> BenchmarkConfig:
    """Load a shipped profile by name (``"quick"``, ``"full"``, ``"random_zones"``:
    :func:`find_profile`) or a TOML file by path (text ending in ``.toml``, or an existing
    file); a missing file, a file that is not TOML and a bad key or value raise ``ValueError``
    naming the file."""
    path = profile_file(profile_or_path, GRID)
    data = read_toml(path)
    if not data:
        raise ValueError(f"{path}: the benchmark config is empty: it would run the whole "
                         "default grid (hours of training); name at least the tasks, zones and "
                         "policies (see the quick profile, "
                         "ssp_gym/benchmark/profiles/quick.toml)")
    check_config_table(data, str(path))  # names the file and the key
    try:
        return BenchmarkConfig.from_dict(data, name=PurePath(path.name).stem)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
