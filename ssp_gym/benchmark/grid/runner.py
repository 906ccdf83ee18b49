"""Run a benchmark profile end to end, in parallel, resumable: collect, train, evaluate, report.

Stages (each unit of work is cached on disk as it finishes, so an interrupted sweep resumes
without redoing finished units; the cache key of a unit is a hash of its settings and of the
package version, so changing a setting reruns exactly what it affects; after changing the code
itself without a new version, use a fresh ``out``):

1. **collect**: ``demos`` expert demonstrations per task that a trained policy needs (Minari
   datasets under ``out/demos``), and the behavioural barrier's ``[task_space] demos`` per task
   that a behavioural or joint SSP cell needs (under ``out/barrier-demos``: collected once per
   task, before any cell starts, and read by every cell of the task);
2. **train**: one policy per (task, algorithm, seed) on the env without zones
   (``out/policies/ALGO-TASK-sSEED/policy.pt``, via :func:`ssp_gym.policies.train_policy`);
   an RL training that is cut off keeps its state in ``resume.pt`` there (every
   :data:`RESUME_EVERY` env steps) and continues from it on the next run;
3. **evaluate**: one cell per (task, zone, policy, safety and constraints, seed) with
   ``rollouts`` episodes (``out/cells/*.json``, see :mod:`ssp_gym.benchmark.grid.rollout`);
4. **paths**: the path-following experiment and the gain ablations
   (:mod:`ssp_gym.benchmark.paths`; ``out/paths/``);
5. **report**: ``rollouts.csv`` (every rollout), ``summary.csv`` / ``summary.json`` (mean +- std
   over seeds per row), ``results.md`` (the paper-style tables) and the PNG figures
   (:mod:`ssp_gym.benchmark.grid.report`).

Stages 2 to 4 share one pool of workers. A free worker takes a waiting evaluation cell (or the
path experiment) before a waiting training: first the cells that need no trained policy, then
each trained policy's cells the moment its training finishes, ahead of the trainings still
queued. So a cell's numbers are on disk as soon as its policy is, and a run stopped at any point
(the end of a sitting) keeps the cells of every policy it trained.

Backends: ``"local"`` (default) runs units in a pool of ``workers`` processes (spawned, one torch
thread each; ``workers=1`` runs in this process); ``"ray"`` submits every unit as a Ray task
(``ray.init(address=...)``: ``None`` starts a local Ray instance, ``"auto"`` or
``"ray://host:10001"`` joins a cluster). With Ray on several machines, ``out`` must be a path every
node sees (a shared filesystem): the trained policies are written there and read back by the
evaluation tasks.

Devices: the trainings run on the profile's ``device`` (``"auto"``: the best device of the
machine a unit runs on; :mod:`ssp_gym.devices`), the evaluation cells, the demonstrations and
the path experiment on the CPU. Under Ray every unit asks for one CPU and a training unit for
:meth:`~ssp_gym.benchmark.grid.config.BenchmarkConfig.train_gpus` GPUs (``gpus_per_unit``, a
fraction allowed), an evaluation unit for none, so Ray places the trainings on GPU nodes and
the rollouts anywhere. Each training's ``unit.json`` and each cell file records where it ran
(:mod:`ssp_gym.benchmark.grid.placement`); :func:`benchmark_status` (``ssp-gym benchmark
--status``) counts them per place.
"""

from __future__ import annotations

import heapq
import itertools
import os
import shutil
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ssp_gym.benchmark.grid.cells import (  # the cells, the training units and their keys
    BARRIER_DEMOS,
    _barrier_units,
    _grid,
    _paths_config,
    _paths_key,
    _read_json,
    _train_units,
    _write_json,
    cached_cells,
    cell_specs,
)
from ssp_gym.benchmark.grid.config import BenchmarkConfig
from ssp_gym.benchmark.grid.placement import count_places, ran_on
from ssp_gym.benchmark.grid.tasks import env_id
from ssp_gym.outputs import check_output_dir
from ssp_gym.validation import MissingDependencyError, check_bool, check_int

__all__ = ["BACKENDS", "BARRIER_DEMOS", "RESUME_EVERY", "BenchmarkRun", "adopt_trained",
           "benchmark_status", "cached_cells", "cell_specs", "run_benchmark"]

BACKENDS: tuple[str, ...] = ("local", "ray")
#: Env steps between saved training states of an RL unit (a cut-off DEX training loses at most
#: this many steps plus an episode).
RESUME_EVERY = 5_000
#: Which waiting unit a free worker takes first (lower first): the cells and the path experiment
#: (seconds to minutes each) before the trainings (minutes to an hour), so that every trained
#: policy's cells are written before the next training starts.
STAGE_PRIORITY: dict[str, int] = {"collect": 0, "evaluate": 1, "paths": 1, "train": 2}


@dataclass
class BenchmarkRun:
    """What :func:`run_benchmark` did and wrote."""

    out: Path
    cells: list[dict[str, Any]]
    computed: dict[str, int] = field(default_factory=dict)  # stage -> units computed now
    cached: dict[str, int] = field(default_factory=dict)  # stage -> units read from the cache
    wall_seconds: float = 0.0
    files: dict[str, Path] = field(default_factory=dict)


# ----------------------------------------------------------------------------------- work units
def collect_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Collect (or find) the demonstrations of one task: the trained policies' (``unit["for"]
    == "train"``) or the behavioural barrier's (``"barrier"``)."""
    t0 = time.perf_counter()
    if unit.get("for") == "barrier":
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.benchmark.grid.rollout import barrier_demonstrations

        barrier_demonstrations(unit["env_id"], unit["demos"], unit["root"])
    else:
        # (start-up time, as above)
        from ssp_gym.policies import demonstrations

        demonstrations(unit["env_id"], unit["demos"], root=unit["root"])
    return {"seconds": time.perf_counter() - t0}


def train_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Train one policy (no zones) on the unit's device and return its file and where it
    ran."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies import train_policy

    res = train_policy(
        unit["algo"], unit["env_id"], steps=unit["steps"], demos=unit["demos"],
        recovery_demos=unit.get("recovery_demos", 0), seed=unit["seed"], out=unit["dir"],
        eval_every=0, checkpoint_every=0, final_episodes=0,
        demo_root=unit["root"], progress=False, threads=1, resume_every=RESUME_EVERY,
        resume="auto", algo_kwargs=unit.get("algo_kwargs"),
        device=unit.get("device", "auto"), tf32=unit.get("tf32", False),
        overwrite=True,  # the unit's own folder: a policy of an older key there is stale
    )
    return {"policy_path": str(Path(unit["dir"]) / "policy.pt"), "seconds": res.wall_seconds,
            "seconds_per_10k_steps": res.seconds_per_10k_steps, "ran_on": ran_on(res.device)}


def eval_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """Evaluate one cell on the CPU (see :func:`ssp_gym.benchmark.grid.rollout.evaluate_cell`)."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.benchmark.grid.rollout import evaluate_cell

    t0 = time.perf_counter()
    result = evaluate_cell(unit)
    result["seconds"] = time.perf_counter() - t0
    result["ran_on"] = ran_on("cpu")  # policies load onto the CPU (map_location)
    return result


def paths_unit(unit: dict[str, Any]) -> dict[str, Any]:
    """The path-following experiment and ablations."""
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    from ssp_gym.benchmark.paths import PathExperimentConfig, run_path_experiment

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = run_path_experiment(PathExperimentConfig(**unit["config"]), Path(unit["dir"]),
                                 progress=False)
    return {"result": result, "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------------------------- backends
def _worker_init() -> None:
    # (here, not at the top: start-up time, torch loads on first use)
    import torch

    torch.set_num_threads(1)


class _Scheduler:
    """Runs work units on a backend and yields each as it finishes; more units can be submitted
    while it runs (an evaluation cell as soon as its policy is trained).

    Locally, at most ``workers`` units are in flight, and a free worker takes the waiting unit
    of the highest priority (:data:`STAGE_PRIORITY`: an evaluation cell or the path experiment
    before a training; submission order within a stage). So a policy's cells are evaluated, and
    their files written, as soon as it is trained, not behind every training still queued: a
    run stopped at any point keeps the cells of every policy it finished (what a profile
    finished over several sittings needs). Ray schedules the units it is given itself, with
    the resources each stage asks for: one CPU, and ``train_gpus(cluster GPUs)`` GPUs for a
    training (none for the other stages).
    """

    def __init__(self, backend: str, workers: int, address: str | None,
                 train_gpus: Callable[[float], float] = lambda cluster: 0.0) -> None:
        self.backend, self.workers = backend, max(1, int(workers))
        self._queue: list[tuple[int, int, str, Callable[..., dict[str, Any]],
                                dict[str, Any]]] = []  # a heap: (priority, order, ...)
        self._order = itertools.count()
        self._pending: dict[Any, tuple[str, dict[str, Any]]] = {}
        self._pool: ProcessPoolExecutor | None = None
        self._remote: dict[tuple[Callable[..., dict[str, Any]], float], Any] = {}
        #: GPUs a training unit requests (Ray only; 0 for the local backend)
        self.train_gpus = 0.0
        if backend == "ray":
            # (here, not at the top: start-up time, Ray loads on first use)
            import ray

            if not ray.is_initialized():
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            self.train_gpus = float(train_gpus(float(ray.cluster_resources().get("GPU", 0))))

    def submit(self, stage: str, fn: Callable[[dict[str, Any]], dict[str, Any]],
               unit: dict[str, Any]) -> None:
        if self.backend == "ray":
            # (here, not at the top: start-up time, Ray loads on first use)
            import ray

            gpus = self.train_gpus if stage == "train" else 0.0
            if (fn, gpus) not in self._remote:
                self._remote[(fn, gpus)] = ray.remote(num_cpus=1, num_gpus=gpus)(fn)
            self._pending[self._remote[(fn, gpus)].remote(unit)] = (stage, unit)
            return
        heapq.heappush(self._queue, (STAGE_PRIORITY.get(stage, len(STAGE_PRIORITY)),
                                     next(self._order), stage, fn, unit))

    def _start_waiting(self) -> None:
        """Hand waiting units to free pool workers, highest priority first."""
        while self._queue and len(self._pending) < self.workers:
            _, _, stage, fn, unit = heapq.heappop(self._queue)
            if self._pool is None:
                # (here, not at the top: start-up time of the command line)
                import multiprocessing as mp

                ctx = mp.get_context("spawn")  # no forked pybullet/torch state in the workers
                self._pool = ProcessPoolExecutor(max_workers=self.workers, mp_context=ctx,
                                                 initializer=_worker_init)
            self._pending[self._pool.submit(fn, unit)] = (stage, unit)

    def finished(self) -> Iterator[tuple[str, dict[str, Any], dict[str, Any]]]:
        """Yield ``(stage, unit, result)`` until every unit submitted so far (also those
        submitted while iterating) has finished."""
        while self._queue or self._pending:
            if self.backend == "ray":
                # (here, not at the top: start-up time, Ray loads on first use)
                import ray

                (ref,), _ = ray.wait(list(self._pending), num_returns=1)
                stage, unit = self._pending.pop(ref)
                yield stage, unit, ray.get(ref)
            elif self.workers == 1:  # serial: run the next unit here
                _, _, stage, fn, unit = heapq.heappop(self._queue)
                yield stage, unit, fn(unit)
            else:
                self._start_waiting()
                done, _ = wait(self._pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    stage, unit = self._pending.pop(fut)
                    yield stage, unit, fut.result()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


def run_benchmark(
    cfg: BenchmarkConfig,
    out: str | os.PathLike[str],
    *,
    backend: str = "local",
    workers: int | None = None,
    address: str | None = None,
    progress: bool = True,
    report: bool = True,
    reuse: Sequence[str | os.PathLike[str]] = (),
    train: bool = True,
    overwrite: bool = False,
) -> BenchmarkRun:
    """Run (or resume) the whole profile into ``out`` and write the report.

    Args:
        cfg: the profile (:func:`ssp_gym.benchmark.load_config`).
        out: output directory; finished units found there are reused.
        backend: ``"local"`` or ``"ray"`` (see the module docstring).
        workers: parallel processes of the local backend (default ``cfg.workers``; 0 or
            ``None``: one per CPU core).
        address: Ray cluster address (``None``: a local Ray instance).
        progress: tqdm bars per stage.
        report: write the tables and figures at the end.
        reuse: other run directories: a policy one of them finished under the same training
            key (same task, algorithm, seed, budget, demonstrations and package version) is
            copied into ``out`` instead of trained again (:func:`adopt_trained`), so a profile
            that shares trainings with another (the random zones with the full profile) need
            not repeat them while keeping its own report files.
        train: ``False``: train nothing; evaluate the cells whose policies are trained and
            leave the others (``run.computed["skipped"]``), e.g. at the end of a sitting,
            so that what was trained is evaluated and kept.
        overwrite: write into an ``out`` that holds another profile's run (its
            ``config.json`` names another profile) or files that are no benchmark run: their
            report files are replaced. A run of the same profile is always resumed (its
            cached units are kept by their keys), also after the profile's settings changed.

    Raises:
        FileExistsError: ``out`` holds another profile's run or other files, without
            ``overwrite``.
        MissingDependencyError: ``backend="ray"`` without Ray installed.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if backend == "ray":
        try:
            # (here, not at the top: start-up time, Ray loads on first use)
            import ray  # noqa: F401
        except ImportError as exc:
            raise MissingDependencyError(
                "--backend ray needs Ray, which is not installed: pip install 'ssp-gym[ray]' "
                "(or use --backend local)") from exc
    if workers is not None:
        workers = check_int("workers", workers, low=0)
    n_workers = workers if workers is not None else cfg.workers
    if n_workers is None or n_workers <= 0:
        n_workers = os.cpu_count() or 1
    t0 = time.perf_counter()
    out = _check_benchmark_out(Path(out), cfg, check_bool("overwrite", overwrite))
    for sub in ("cells", "policies", "demos"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    _write_json(out / "config.json", cfg.as_dict())
    run = BenchmarkRun(out=out, cells=[])
    root = str((out / "demos").resolve())

    # 1: demonstrations for the policies still to train
    units = _train_units(cfg, out)
    run.cached["adopted"] = adopt_trained(units, reuse)
    grid = _grid(cfg, out, units)
    # a policy is trained only for cells still to evaluate: a run resumed from its cell files
    # alone (e.g. committed without the policies) trains nothing it does not need
    needed = {(c["task"], c["algo"], c["seed"]) for c, cached in grid if cached is None}
    todo_train = [u for k, u in units.items() if not _train_done(u) and k in needed]
    untrained = {k for k in needed if k in units and not _train_done(units[k])}
    if not train:
        todo_train = []
    if todo_train and backend == "local":  # an absent device fails now, not in a worker
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.devices import resolve_device

        resolve_device(cfg.device)
    collect = [{"for": "train", "env_id": env_id(t), "demos": cfg.demos, "root": root}
               for t in cfg.tasks if any(u["env_id"] == env_id(t) for u in todo_train)]
    run.cached["train"] = sum(map(_train_done, units.values()))
    run.computed.update(collect=0, train=0, evaluate=0)

    # 2 + 3 + 4: trainings, evaluation cells and the path experiment in one pool; a cell whose
    # policy is still training is submitted when that training finishes
    results: list[dict[str, Any]] = []
    ready: list[dict[str, Any]] = []
    waiting: dict[tuple[str, str, int], list[dict[str, Any]]] = {}
    training = {(u["env_id"], u["algo"], u["seed"]) for u in todo_train}
    skipped = 0
    for cell, cached in grid:
        if cached is not None:
            results.append(cached)
        elif not train and (cell["task"], cell["algo"], cell["seed"]) in untrained:
            skipped += 1  # its policy is not trained, and this run trains nothing
        elif (cell["task"], cell["algo"], cell["seed"]) in training:
            waiting.setdefault((cell["task"], cell["algo"], cell["seed"]), []).append(cell)
        else:
            ready.append(cell)
    run.cached["evaluate"] = len(results)
    if skipped:
        run.computed["skipped"] = skipped
    # the barrier's demonstrations of the tasks whose behavioural / joint cells are still to run
    collect += _barrier_units(cfg, out, {c["task"] for c in [*ready, *sum(waiting.values(), [])]
                                         if "task_space" in c})
    paths_result, paths_todo = None, None
    if cfg.paths_enabled:
        pcfg = _paths_config(cfg)
        paths_key = _paths_key(cfg)
        cached = _read_json(out / "paths" / "unit.json")
        if cached is not None and cached.get("key") == paths_key:
            paths_result = cached["result"]
            run.cached["paths"] = 1
        else:
            (out / "paths").mkdir(exist_ok=True)
            paths_todo = {"config": pcfg, "dir": str((out / "paths").resolve())}

    # (here, not at the top: start-up time, tqdm loads on first use)
    from tqdm.auto import tqdm

    totals = {"collect": len(collect), "train": len(todo_train),
              "evaluate": len(ready) + sum(map(len, waiting.values())),
              "paths": int(paths_todo is not None)}
    bars = {stage: tqdm(total=n, desc=stage, unit="unit", disable=not progress, position=i)
            for i, (stage, n) in enumerate((k, v) for k, v in totals.items() if v)}
    sched = _Scheduler(backend, n_workers, address, cfg.train_gpus)
    try:
        for unit in collect:
            sched.submit("collect", collect_unit, unit)
        for stage, _, _ in sched.finished():  # the trainings need every demonstration
            bars[stage].update(1)
            run.computed[stage] += 1
        for unit in todo_train:
            sched.submit("train", train_unit, unit)
        if paths_todo is not None:
            sched.submit("paths", paths_unit, paths_todo)
        for cell in ready:
            sched.submit("evaluate", eval_unit, cell)
        for stage, unit, result in sched.finished():
            bars[stage].update(1)
            if stage == "train":
                _write_json(Path(unit["dir"]) / "unit.json", {"key": unit["key"], **result})
                for cell in waiting.pop((unit["env_id"], unit["algo"], unit["seed"]), []):
                    sched.submit("evaluate", eval_unit, cell)
            elif stage == "evaluate":
                result["key"] = unit["key"]
                _write_json(Path(unit["file"]), result, compact=True)  # (kept in the repo)
                results.append(result)
            else:
                paths_result = result["result"]
                _write_json(out / "paths" / "unit.json", {"key": paths_key, **result})
            run.computed[stage] = run.computed.get(stage, 0) + 1
    finally:
        sched.close()
        for bar in bars.values():
            bar.close()
    order = {cell["key"]: i for i, (cell, _) in enumerate(grid)}
    results.sort(key=lambda r: order[r["key"]])  # the grid's order
    run.cells = results

    # 5: report
    if report:
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.benchmark.grid.report import write_report

        run.files = write_report(results, out, cfg, paths_result=paths_result)
    run.wall_seconds = time.perf_counter() - t0
    return run


def _check_benchmark_out(out: Path, cfg: BenchmarkConfig, overwrite: bool) -> Path:
    """``out`` when a run of ``cfg`` may write there (see :func:`run_benchmark`): checked to be
    a writable folder before any unit runs."""
    check_output_dir(out, flag="--out")
    if overwrite or not out.is_dir() or not any(out.iterdir()):
        return out
    recorded = _read_json(out / "config.json")
    if isinstance(recorded, dict):
        if recorded.get("name") == cfg.name:
            return out
        raise FileExistsError(
            f"--out {out} holds the run of benchmark profile {recorded.get('name')!r}, not "
            f"{cfg.name!r}: its report would be replaced; pass --overwrite (overwrite=True) to "
            "write there anyway (units cached under the same keys are reused), or choose "
            "another --out")
    raise FileExistsError(f"--out {out} holds files that are no benchmark run (no config.json); "
                          "pass --overwrite (overwrite=True) to write there anyway, or choose "
                          "another --out")


def adopt_trained(units: dict[tuple[str, str, int], dict[str, Any]],
                  reuse: Sequence[str | os.PathLike[str]]) -> int:
    """Copy into each unfinished training unit's directory the policy that a directory of
    ``reuse`` holds finished under the same key (its ``policy.pt`` and ``unit.json``; not its
    checkpoints or training state). Returns how many were copied. ``FileNotFoundError`` for a
    ``reuse`` entry that is not a directory (a typo would otherwise retrain everything)."""
    dirs = _reuse_dirs(reuse)
    adopted = 0
    for unit in units.values():
        if _train_done(unit) or (src := _reusable(unit, dirs)) is None:
            continue
        dst = Path(unit["dir"])
        dst.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src / "policy.pt", dst / "policy.pt")
        shutil.copyfile(src / "unit.json", dst / "unit.json")  # last: it marks the unit done
        adopted += 1
    return adopted


def _reuse_dirs(reuse: Sequence[str | os.PathLike[str]]) -> list[Path]:
    """``reuse`` as paths; ``FileNotFoundError`` for one that holds no benchmark run."""
    dirs = [Path(r) for r in reuse]
    for d in dirs:
        if not (d / "policies").is_dir():
            raise FileNotFoundError(f"--reuse {d}: no benchmark run there ({d / 'policies'} "
                                    "is not a directory)")
    return dirs


def _reusable(unit: dict[str, Any], dirs: Sequence[Path]) -> Path | None:
    """The first run directory of ``dirs`` holding ``unit`` finished under its key."""
    for d in dirs:
        src = {**unit, "dir": str(d / "policies" / Path(unit["dir"]).name)}
        if _train_done(src):
            return Path(src["dir"])
    return None


def benchmark_status(cfg: BenchmarkConfig, out: str | os.PathLike[str],
                     reuse: Sequence[str | os.PathLike[str]] = ()) -> dict[str, Any]:
    """What a run of ``cfg`` into ``out`` has finished, without running anything.

    Returns ``{"train": [...], "cells": {...}, "paths": ...}``: per training unit its name,
    ``state`` (``"done"``, ``"running or cut off"`` with the step of its saved state, ``"not
    started"``, ``"done in DIR"`` for a policy a ``reuse`` directory holds, which the run
    copies, or ``"not needed ..."`` when every cell of the policy is done) and ``step`` /
    ``steps``, and for a finished one ``ran_on`` (:mod:`~ssp_gym.benchmark.grid.placement`); the
    evaluation cells done, to do, and waiting for a policy; whether the path experiment is done
    (``None`` when the profile has none); ``places``: how many finished trainings and cells
    ran where (``{"train": {label: n}, "cells": {label: n}}``,
    :func:`~ssp_gym.benchmark.grid.placement.count_places`).
    """
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies.resume import RESUME_FILE, ResumeStateError, read_progress

    out = Path(out)
    dirs = _reuse_dirs(reuse)
    units = _train_units(cfg, out)
    grid = _grid(cfg, out, units)
    needed = {(c["task"], c["algo"], c["seed"]) for c, cached in grid if cached is None}
    train = []
    for key, unit in units.items():
        row = {"unit": Path(unit["dir"]).name, "steps": unit["steps"], "step": 0,
               "state": "not started"}
        state_file = Path(unit["dir"]) / RESUME_FILE
        if _train_done(unit):
            record = _read_json(Path(unit["dir"]) / "unit.json") or {}
            row.update(state="done", step=unit["steps"], ran_on=record.get("ran_on"))
        elif key not in needed:
            row["state"] = "not needed (its cells are done)"
        elif (src := _reusable(unit, dirs)) is not None:
            row.update(state=f"done in {src.parent.parent}", step=unit["steps"])
        elif state_file.is_file():
            try:
                row.update(state="running or cut off", step=read_progress(state_file)[
                    "num_timesteps"])
            except ResumeStateError:
                row["state"] = "unreadable state (will start afresh)"
        train.append(row)
    trained = {k for k, row in zip(units, train, strict=True) if row["state"].startswith("done")}
    cells = {"done": 0, "todo": 0, "waiting": 0}
    cell_places = []
    for cell, cached in grid:
        if cached is not None:
            cells["done"] += 1
            cell_places.append(cached.get("ran_on"))
        elif cell["algo"] in cfg.trained_policies and (
                cell["task"], cell["algo"], cell["seed"]) not in trained:
            cells["waiting"] += 1
        else:
            cells["todo"] += 1
    paths = None
    if cfg.paths_enabled:
        cached = _read_json(out / "paths" / "unit.json")
        paths = cached is not None and cached.get("key") == _paths_key(cfg)
    places = {"train": count_places(r["ran_on"] for r in train if r["state"] == "done"),
              "cells": count_places(cell_places)}
    return {"train": train, "cells": cells, "paths": paths, "places": places}


def _train_done(unit: dict[str, Any]) -> bool:
    meta = _read_json(Path(unit["dir"]) / "unit.json")
    return (meta is not None and meta.get("key") == unit["key"]
            and (Path(unit["dir"]) / "policy.pt").is_file())
