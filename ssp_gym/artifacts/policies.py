"""Making the shipped pretrained policies (``ssp-gym make-pretrained --policies``).

For every task and algorithm (:data:`~ssp_gym.policies.pretrained.PRETRAINED_TASKS` x
:data:`~ssp_gym.policies.pretrained.PRETRAINED_ALGOS`):

1. **Train** with the entry point of ``ssp-gym train`` (:func:`~ssp_gym.policies.train_policy`)
   at the paper's budget (:data:`PAPER_STEPS`) into ``<runs_dir>/<algo>-<Task>/``, on one torch
   thread with the given seed, so the run is deterministic given its seed. A DEX training that
   is cut off continues from its saved state when the command is started again.
2. **Compact** the trained ``policy.pt`` into ``<out_dir>/<algo>-<Task>.pt`` (float16 weights,
   :func:`~ssp_gym.policies.base.compact_policy_file`).
3. **Evaluate** the compact file on :data:`EVAL_EPISODES` held-out episodes (reset seeds from
   :data:`EVAL_SEED`, those of ``ssp-gym evaluate``; the demonstrations use seeds from 0): bare
   (no zone), and for DEX and the diffusion policy under
   :class:`~ssp_gym.wrappers.SafetyFilterWrapper` with each default zone
   (:data:`SAFETY_ZONES`): used as loaded (``"ssp-<zone>"``, what ``load_pretrained`` gives a
   user) and set up with :func:`~ssp_gym.policies.for_safety_layer`
   (``"ssp-<zone>-for-safety-layer"``; for a policy it leaves unchanged, DEX, the same
   episodes are recorded once and copied). The full-precision policy is evaluated bare as well
   (``"bare-float32"``), so what float16 storage costs in success is on record.
4. **Record** the pair in ``<out_dir>/summary.json`` (written after every pair): the command
   that remakes it, the ``ssp-gym train`` command and settings of the run, the budget, the
   seed, the file sizes (compact and full) and the evaluations.

The command is resumable: a pair whose file and summary entry exist is skipped unless
``force``, and a pair whose training finished in ``runs_dir`` with the same settings (the
command was cut off while evaluating) is not trained again. :func:`import_run` performs steps
2-4 for a run that ``ssp-gym train`` already made; :func:`reevaluate_pretrained` (``ssp-gym
make-pretrained --policies --reevaluate``) performs step 3 again on the files as they are,
training nothing.
"""

from __future__ import annotations

import json
import os
import shlex
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ssp_gym.outputs import check_output_dir, check_output_file, json_safe
from ssp_gym.policies.base import compact_policy_file
from ssp_gym.policies.demos import RECOVERY_ALGOS, default_recovery
from ssp_gym.policies.evaluation import evaluate_policy, for_safety_layer, make_env
from ssp_gym.policies.pretrained import (
    PRETRAINED_ALGOS,
    PRETRAINED_TASKS,
    SUMMARY_FILE,
    env_id_of,
    load_pretrained,
    pretrained_root,
    regenerate_command,
    task_name,
)
from ssp_gym.policies.registry import load_policy
from ssp_gym.policies.train_options import train_command

__all__ = [
    "EVAL_EPISODES",
    "EVAL_SEED",
    "PAPER_STEPS",
    "SAFETY_ALGOS",
    "SAFETY_ZONES",
    "evaluate_pretrained",
    "import_run",
    "make_pretrained_policies",
    "reevaluate_pretrained",
    "summary_table",
]

#: The paper's budgets: env steps (DEX) or gradient steps (DP, BC).
PAPER_STEPS: dict[str, int] = {"dex": 100_000, "dp": 20_000, "bc": 4_000}
#: Held-out evaluation episodes per setting and the reset seed of the first one.
EVAL_EPISODES = 20
EVAL_SEED = 10_000
#: The default zone shapes the filtered evaluations use, and the algorithms evaluated so.
SAFETY_ZONES: tuple[str, ...] = ("cylinder", "sphere")
SAFETY_ALGOS: tuple[str, ...] = ("dex", "dp")
#: Suffix of the filtered evaluations with :func:`~ssp_gym.policies.for_safety_layer`.
FOR_SAFETY_LAYER = "-for-safety-layer"


def evaluate_pretrained(
    policy: Any, algo: str, env_id: str, *, episodes: int = EVAL_EPISODES, seed: int = EVAL_SEED,
) -> dict[str, dict[str, Any]]:
    """``{"bare": ..., "ssp-cylinder": ..., "ssp-cylinder-for-safety-layer": ..., ...}``: the
    :class:`~ssp_gym.policies.EvalResult` dicts of ``policy`` without zones and, for
    :data:`SAFETY_ALGOS`, under the safety filter with each of :data:`SAFETY_ZONES`, used as
    given and set up with :func:`~ssp_gym.policies.for_safety_layer` (module docstring, step
    3). A policy with ``reseed`` (the diffusion policy) restarts its noise for each setting,
    so each figure is reproducible on its own and the settings are compared on the same noise.
    ``policy`` is left as it was given (its generator restarted)."""
    def run(nogo: Any) -> dict[str, Any]:
        env = make_env(env_id, nogo, nogo is not None)
        if hasattr(policy, "reseed"):  # every setting from the same noise (a sampling policy)
            policy.reseed()
        try:
            return evaluate_policy(policy, env, episodes, seed=seed).as_dict()
        finally:
            env.close()

    out: dict[str, dict[str, Any]] = {"bare": run(None)}
    if algo not in SAFETY_ALGOS:
        return out
    for zone in SAFETY_ZONES:
        out[f"ssp-{zone}"] = run(zone)
    # (here, not at the top: start-up time, torch, tqdm, stable_baselines3 load on first use)
    from ssp_gym.policies.diffusion import DiffusionPolicy

    if not isinstance(policy, DiffusionPolicy):  # for_safety_layer leaves it as it is
        for zone in SAFETY_ZONES:  # (the same episodes: recorded once)
            out[f"ssp-{zone}{FOR_SAFETY_LAYER}"] = dict(out[f"ssp-{zone}"])
        return out
    n_action = policy.n_action
    for_safety_layer(policy)
    try:
        for zone in SAFETY_ZONES:
            out[f"ssp-{zone}{FOR_SAFETY_LAYER}"] = run(zone)
    finally:
        policy.set_action_horizon(n_action)
    return out


def _read_summary(out_dir: Path) -> dict[str, Any]:
    path = out_dir / SUMMARY_FILE
    if not path.is_file():
        return {"policies": {}}
    try:
        summary = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not valid JSON ({exc}); repair or delete it") from exc
    if not isinstance(summary, dict) or not isinstance(summary.get("policies"), dict):
        raise ValueError(f"{path} is not a pretrained-policies summary (no 'policies' table)")
    return summary


def summary_table(out_dir: str | os.PathLike[str] | None = None) -> str:
    """The shipped policies of ``out_dir`` (default the package's) as a Markdown table, from its
    ``summary.json``: budget, file size and the recorded held-out evaluations (bare success; for
    DEX and DP, success without violation and collision rate under the filter per zone, used as
    loaded, and in brackets the success without violation with ``for_safety_layer`` where it is
    recorded)."""
    folder = pretrained_root(out_dir)
    entries = _read_summary(folder)["policies"]
    if not entries:
        raise ValueError(f"{folder / SUMMARY_FILE} records no policies; make them with "
                         "`ssp-gym make-pretrained --policies`")
    zones = [f"ssp-{z}" for z in SAFETY_ZONES]
    head = ["policy", "task", "budget", "file", "bare success"] + [
        f"{z.removeprefix('ssp-')}: SSP success w/o violation / collisions "
        f"(for_safety_layer)" for z in zones]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "--:|" * (len(head) - 2)]
    order = {a: i for i, a in enumerate(PRETRAINED_ALGOS)}
    for name in sorted(entries, key=lambda n: (order.get(entries[n]["algo"], 99), n)):
        e = entries[name]
        ev = e.get("evaluation", {})
        cells = [e["algo"], task_name(e["env_id"]), f"{e.get('steps', '?'):,}",
                 f"{e.get('bytes', 0) / 1e6:.2f} MB",
                 f"{ev['bare']['success']:.2f}" if "bare" in ev else "-"]
        for z in zones:
            r, f = ev.get(z), ev.get(z + FOR_SAFETY_LAYER)
            cell = f"{r['success_no_violation']:.2f} / {r['collision_rate']:.2f}" if r else "-"
            cells.append(cell + (f" ({f['success_no_violation']:.2f})" if r and f else ""))
        rows.append("| " + " | ".join(cells) + " |")
    total = sum(e.get("bytes", 0) for e in entries.values())
    return "\n".join(rows) + f"\n\n{len(entries)} files, {total / 1e6:.1f} MB in all."


def _write_summary(out_dir: Path, summary: dict[str, Any]) -> None:
    path = out_dir / SUMMARY_FILE
    partial = path.with_name(path.name + ".partial")
    partial.write_text(json.dumps(json_safe(summary), indent=1, sort_keys=True) + "\n")
    partial.replace(path)


def import_run(
    run_dir: str | Path,
    algo: str,
    task: str,
    *,
    out_dir: str | Path | None = None,
    episodes: int = EVAL_EPISODES,
    seed: int = EVAL_SEED,
    command: str | None = None,
    log: Callable[[str], None] = print,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Compact, evaluate and record the ``policy.pt`` of an ``ssp-gym train`` output dir.

    Args:
        run_dir: the training's output directory (``policy.pt`` and ``summary.json``).
        algo, task: the pair it becomes (``task``: env id or bare name); the run's
            ``summary.json`` must name the same algorithm and task.
        out_dir: the pretrained folder (default :func:`~ssp_gym.policies.pretrained.
            pretrained_root`).
        episodes, seed: the held-out evaluation (see the module docstring).
        command: the command recorded as making this entry (default: the
            ``ssp-gym make-pretrained --import-run`` one).
        overwrite: replace an ``<algo>-<Task>.pt`` the folder holds already (else
            ``FileExistsError``, before anything is read).

    Returns:
        The summary entry written under ``"<algo>-<Task>"``.

    Raises:
        ValueError: no ``policy.pt`` or ``summary.json`` in ``run_dir``, or a run of another
            algorithm or task.
    """
    algo = algo.lower()
    task = task_name(task)
    env_id = env_id_of(task)
    run = Path(run_dir)
    source, run_summary_path = run / "policy.pt", run / "summary.json"
    for path in (source, run_summary_path):
        if not path.is_file():
            raise ValueError(f"run_dir {run} has no {path.name}: pass the output directory of "
                             "an `ssp-gym train` run")
    run_summary = json.loads(run_summary_path.read_text())
    if run_summary.get("algo") != algo or run_summary.get("env_id") != env_id:
        raise ValueError(f"{run} is a {run_summary.get('algo')!r} run on "
                         f"{run_summary.get('env_id')!r}, not {algo!r} on {env_id!r}")
    out = pretrained_root(out_dir)
    dst = check_output_file(out / f"{algo}-{task}.pt", overwrite=overwrite,
                            flag="--out-dir file")
    t0 = time.perf_counter()
    full_policy = load_policy(source, algo)
    compact_policy_file(source, dst)
    policy = load_pretrained(algo, env_id, root=out)
    evaluation = evaluate_pretrained(policy, algo, env_id, episodes=episodes, seed=seed)
    env = make_env(env_id)
    try:
        evaluation["bare-float32"] = evaluate_policy(full_policy, env, episodes,
                                                     seed=seed).as_dict()
    finally:
        env.close()
    try:
        train_cmd: str | None = train_command(run_summary)
    except ValueError:
        train_cmd = None  # made from Python with options the command line lacks: see settings
    settings_keys = ("algo", "env_id", "nogo", "safety", "steps", "demos", "recovery_demos",
                     "seed", "algo_kwargs",
                     "wall_seconds", "seconds_per_10k_steps", "resumed_at_step")
    entry = {
        "algo": algo,
        "env_id": env_id,
        "file": dst.name,
        "bytes": dst.stat().st_size,
        "bytes_float32": source.stat().st_size,
        "steps": run_summary.get("steps"),
        "seed": run_summary.get("seed"),
        "command": command or shlex.join(["ssp-gym", "make-pretrained", "--policies",
                                          "--import-run", str(run), "--algo", algo,
                                          "--task", task]),
        "train_command": train_cmd,
        "train_settings": {k: run_summary.get(k) for k in settings_keys},
        "eval_episodes": episodes,
        "eval_seed": seed,
        "evaluation": evaluation,
        "eval_seconds": round(time.perf_counter() - t0, 1),
    }
    summary = _read_summary(out)
    summary["policies"][f"{algo}-{task}"] = entry
    _write_summary(out, summary)
    log(f"{algo}-{task}: {dst.name} ({entry['bytes']} B, float32 {entry['bytes_float32']} B); "
        + "; ".join(f"{k} success {v['success']:.2f}, collisions {v['collision_rate']:.2f}"
                    for k, v in evaluation.items()))
    return entry


def reevaluate_pretrained(
    algos: Sequence[str] = PRETRAINED_ALGOS,
    tasks: Sequence[str] = PRETRAINED_TASKS,
    out_dir: str | Path | None = None,
    *,
    episodes: int = EVAL_EPISODES,
    seed: int = EVAL_SEED,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Evaluate the folder's files again as they are (step 3 of the module docstring, with this
    ssp-gym's acting rules), training nothing, and record it in ``summary.json``.

    Each pair's ``evaluation`` is replaced, except ``"bare-float32"``: the full-precision file
    is not part of the folder, so that entry is kept as it was measured when the pair was made.
    The entry's ``"reevaluation"`` records the command, what was kept and how long it took.

    Raises:
        ValueError: a pair without its file or its summary entry (the message gives the command
            that makes it).
    """
    algos = [a.lower() for a in algos]
    bad = [a for a in algos if a not in PAPER_STEPS]
    if bad or not algos:
        raise ValueError(f"algos must be among {sorted(PAPER_STEPS)}, got {list(algos)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    names = [task_name(t) for t in tasks]
    out = pretrained_root(out_dir)
    summary = _read_summary(out)
    for task in names:
        for algo in algos:
            key = f"{algo}-{task}"
            entry = summary["policies"].get(key)
            if not (out / f"{key}.pt").is_file() or entry is None:
                raise ValueError(f"{out / key}.pt and its {SUMMARY_FILE} entry must both exist "
                                 f"to re-evaluate it; make it with "
                                 f"`{regenerate_command(algo, task, out)}`")
    for task in names:
        for algo in algos:
            key = f"{algo}-{task}"
            t0 = time.perf_counter()
            policy = load_pretrained(algo, env_id_of(task), root=out)
            evaluation = evaluate_pretrained(policy, algo, env_id_of(task), episodes=episodes,
                                             seed=seed)
            entry = summary["policies"][key]
            kept = [k for k in ("bare-float32",) if k in entry.get("evaluation", {})]
            evaluation.update({k: entry["evaluation"][k] for k in kept})
            command = ["ssp-gym", "make-pretrained", "--policies", "--reevaluate", "--algos",
                       algo, "--tasks", task, "--eval-episodes", str(episodes)]
            if out_dir is not None:
                command += ["--out-dir", str(out)]
            entry.update(evaluation=evaluation, eval_episodes=episodes, eval_seed=seed,
                         reevaluation={"command": shlex.join(command), "kept": kept,
                                       "seconds": round(time.perf_counter() - t0, 1)})
            _write_summary(out, summary)
            log(f"{key}: re-evaluated; " + "; ".join(
                f"{k} success {v['success']:.2f}, w/o violation "
                f"{v['success_no_violation']:.2f}, collisions {v['collision_rate']:.2f}"
                for k, v in evaluation.items() if k not in kept))
    return summary


def _finished_run(run: Path, algo: str, task: str, steps: int, seed: int, demos: int,
                  recovery_demos: int = 0, tf32: bool = False) -> bool:
    """Whether ``run`` holds a completed training of exactly these settings (a command cut off
    after the training, while evaluating, does not train again)."""
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    from ssp_gym.policies.resume import RESUME_FILE

    path = run / "summary.json"
    if not (run / "policy.pt").is_file() or not path.is_file() or (run / RESUME_FILE).exists():
        return False
    try:
        done = json.loads(path.read_text())
    except json.JSONDecodeError:
        return False
    want = {"algo": algo, "env_id": env_id_of(task), "steps": steps, "seed": seed,
            "demos": demos, "nogo": None, "safety": False, "algo_kwargs": {}}
    return (isinstance(done, dict) and all(done.get(k) == v for k, v in want.items())
            and done.get("recovery_demos", 0) == recovery_demos
            and done.get("tf32", False) == tf32)


def make_pretrained_policies(
    algos: Sequence[str] = PRETRAINED_ALGOS,
    tasks: Sequence[str] = PRETRAINED_TASKS,
    out_dir: str | Path | None = None,
    *,
    steps: dict[str, int] | None = None,
    seed: int = 0,
    demos: int = 100,
    recovery_demos: dict[str, int] | None = None,
    runs_dir: str | Path = "runs/pretrained",
    episodes: int = EVAL_EPISODES,
    force: bool = False,
    demo_root: str | Path | None = None,
    threads: int = 1,
    progress: bool = True,
    log: Callable[[str], None] = print,
    device: Any = "auto",
    tf32: bool = False,
) -> dict[str, Any]:
    """Train, compact, evaluate and record every (algorithm, task) pair (module docstring).

    Args:
        algos: algorithms among :data:`PAPER_STEPS`.
        tasks: env ids or bare task names.
        out_dir: the pretrained folder (default :func:`~ssp_gym.policies.pretrained.
            pretrained_root`: the package's, or ``$SSP_GYM_PRETRAINED_DIR``).
        steps: budget per algorithm, overriding :data:`PAPER_STEPS`.
        seed: the training seed of every pair.
        demos: expert demonstrations per task (DEX's expert data, BC / DP training data).
        recovery_demos: recovery demonstrations per algorithm (BC, DP) on every task, overriding
            the defaults (:func:`~ssp_gym.policies.demos.default_recovery`: the DP's
            :data:`~ssp_gym.policies.demos.DP_RECOVERY_DEMOS`, none for BC).
        runs_dir: where the ``ssp-gym train`` output directories go.
        episodes: held-out evaluation episodes per setting.
        force: retrain the pairs that already have a file and a summary entry.
        demo_root: Minari dataset root (default Minari's store).
        threads: torch CPU threads of the trainings.
        progress: show the trainings' progress bars.
        log: receives one line per pair.
        device, tf32: where the trainings run and whether CUDA may use TF32
            (:func:`~ssp_gym.policies.train_policy`); the evaluations run on the CPU. A run
            finished on another device is reused; one with another ``tf32`` is not.

    Returns:
        The summary (as written to ``<out_dir>/summary.json``).
    """
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    from ssp_gym.policies.training import train_policy

    algos = [a.lower() for a in algos]
    bad = [a for a in algos if a not in PAPER_STEPS]
    if bad or not algos:
        raise ValueError(f"algos must be among {sorted(PAPER_STEPS)}, got {list(algos)}")
    budgets = {**PAPER_STEPS, **(steps or {})}
    if set(budgets) != set(PAPER_STEPS) or min(budgets.values()) < 1:
        raise ValueError(f"steps must map algorithms of {sorted(PAPER_STEPS)} to budgets >= 1, "
                         f"got {steps!r}")
    if episodes < 1 or demos < 1:
        raise ValueError(f"episodes and demos must be >= 1, got {episodes} and {demos}")
    given = dict(recovery_demos or {})
    if set(given) - set(RECOVERY_ALGOS) or any(not isinstance(n, int) or n < 0
                                         for n in given.values()):
        raise ValueError("recovery_demos must map bc and dp to counts >= 0 (DEX learns from "
                         f"its own exploration), got {recovery_demos!r}")
    names = [task_name(t) for t in tasks]
    if not names:
        raise ValueError("tasks must name at least one task")
    out = check_output_dir(pretrained_root(out_dir), flag="--out-dir")  # before any training
    out.mkdir(parents=True, exist_ok=True)
    for task in names:
        for algo in algos:
            key = f"{algo}-{task}"
            if (not force and (out / f"{key}.pt").is_file()
                    and key in _read_summary(out)["policies"]):
                log(f"{key}: kept (file and summary entry exist; --force remakes it)")
                continue
            run = Path(runs_dir) / key
            recovery = given.get(algo, default_recovery(algo, env_id_of(task)))
            if force or not _finished_run(run, algo, task, budgets[algo], seed, demos,
                                          recovery, tf32):
                train_policy(algo, env_id_of(task), steps=budgets[algo], demos=demos,
                             recovery_demos=recovery, seed=seed, out=run, eval_every=0,
                             checkpoint_every=0, final_episodes=0,
                             demo_root=demo_root, progress=progress, threads=threads,
                             resume=False if force else "auto", device=device, tf32=tf32,
                             overwrite=True)  # (make-pretrained's own runs)
            else:
                log(f"{key}: reusing the finished training in {run}")
            command = ["ssp-gym", "make-pretrained", "--policies", "--algos", algo, "--tasks",
                       task, f"--steps-{algo}", str(budgets[algo]), "--seed", str(seed),
                       "--demos", str(demos), "--eval-episodes", str(episodes)]
            if algo == "dp":
                command += ["--recovery-demos", str(recovery)]
            if tf32:
                command.append("--tf32")
            if out_dir is not None:
                command += ["--out-dir", str(out)]
            import_run(run, algo, task, out_dir=out, episodes=episodes,  # (kept ones skipped)
                       command=shlex.join(command), log=log, overwrite=True)
    return _read_summary(out)
