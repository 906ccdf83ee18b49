"""One training entry point for every policy, with progress bar, TensorBoard, periodic
evaluation and checkpoints (what ``ssp-gym train`` runs).

Output directory layout (``out``)::

    policy.pt              the final policy (safe file, load with ``load_policy``)
    checkpoints/step_N.pt  the policy every ``checkpoint_every`` steps
    resume.pt              RL only, while training: the whole training state, written at the
                           first episode end after every ``resume_every`` steps and deleted
                           when the training completes (:mod:`ssp_gym.policies.resume`)
    tb/                    TensorBoard logs (train losses, eval/success, ...)
    evaluations.json       the periodic evaluations
    summary.json           settings, device, wall time, wall time per 10k steps, final
                           evaluation; a resumed run counts the training time of its earlier
                           segments (up to the saved state) and names the step it resumed at

``steps`` counts environment steps for the RL algorithms (DEX and the SB3 baselines) and gradient
steps for the imitation learners (BC, DP; rounded up to whole epochs). The CLF follower has
nothing to train: it is written and evaluated.

An RL training that was cut off resumes from ``resume.pt`` when it is started again with the
same settings and output directory (``resume=True``, the default): it loses at most the steps
since the last saved state (see :mod:`ssp_gym.policies.resume` for what is and is not
identical to an uninterrupted run). BC and DP train in minutes and always start afresh.

``device`` picks where the networks train (``"auto"``: CUDA, else MPS, else the CPU;
:mod:`ssp_gym.devices`, which also says what a seed reproduces on each) and ``tf32`` whether
CUDA may compute float32 products in TF32 (:func:`~ssp_gym.devices.configure_backends`). The
environments, the safety filter and the demonstrations stay on the CPU; ``summary.json`` records
the device.

Nothing is replaced without asking: an ``out`` that holds anything (a finished run's
``policy.pt``, another training's files) is refused unless ``overwrite=True`` (``--overwrite``)
or it holds a ``resume.pt`` this training continues (an RL run with ``resume`` on continues it,
also with ``overwrite``; ``resume=False`` with ``overwrite`` starts afresh). With ``overwrite``
the new run is written into a hidden folder beside ``out`` (``.<name>.overwrite``, where an
interrupted overwrite resumes) and swapped in only once it is complete, so a failed or
interrupted run leaves the old one as it was. The policy file (and every checkpoint) records
the task, env id and spaces it was trained on.

``safety=True`` wraps the env in :class:`~ssp_gym.wrappers.SafetyFilterWrapper`: the RL agents
then collect their experience through the filter (their buffers keep the agent's nominal
action, ``algo_kwargs={"store_action": "applied"}`` the filter's applied one:
:class:`~ssp_gym.policies.dex.AppliedActionMixin`), and
every evaluation runs filtered. BC and DP learn offline from the expert's demonstrations, so for
them the filter only acts in the evaluations.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
import warnings
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Literal

import torch

from ssp_gym.devices import DeviceSpec, configure_backends, resolve_device
from ssp_gym.file_identity import identity
from ssp_gym.outputs import check_output_dir, write_text_atomic
from ssp_gym.policies import resume as resume_state
from ssp_gym.policies.collisions import CollisionTally
from ssp_gym.policies.demos import (
    RECOVERY_ALGOS,
    Demonstrations,
    demonstrations,
    recovery_demonstrations,
)
from ssp_gym.policies.evaluation import evaluate_policy, make_env
from ssp_gym.policies.registry import ALGOS
from ssp_gym.policies.resume import RESUME_FILE, ResumeStateError
from ssp_gym.validation import check_bool, check_int

__all__ = ["DEFAULT_STEPS", "TrainResult", "dp_gripper_entry", "train_policy"]

#: Default budget per algorithm: env steps (RL) or gradient steps (BC, DP).
DEFAULT_STEPS: dict[str, int] = {
    "dex": 100_000, "sac": 100_000, "ddpg": 100_000, "td3": 100_000,
    "bc": 4_000, "dp": 20_000, "clf": 1, "ppo": 100_000,
}


#: Action entries per arm in the SSP layout (``[dx, dy, dz, dyaw, jaw]``, arm after arm).
SSP_ARM_ACTION = 5


def dp_gripper_entry(n_arms: int = 1) -> int | tuple[int, ...]:
    """The ``gripper_entry`` a diffusion policy trains with on an SSP task with ``n_arms``
    arms: the jaw (:data:`~ssp_gym.policies.diffusion.JAW_ACTION_ENTRY`) of one arm, of each
    arm's block with several (``(4, 9)`` for two), so that every arm's jaw changes are
    confirmed at the state reached."""
    # (here, not at the top: start-up time, the diffusion policy loads torch on first use)
    from ssp_gym.policies.diffusion import JAW_ACTION_ENTRY

    if n_arms == 1:
        return JAW_ACTION_ENTRY
    return tuple(SSP_ARM_ACTION * i + JAW_ACTION_ENTRY for i in range(n_arms))


@dataclass
class TrainResult:
    """What :func:`train_policy` produced."""

    policy: Any
    out: Path
    wall_seconds: float
    seconds_per_10k_steps: float  # training only (periodic evaluations excluded)
    evaluations: list[dict[str, Any]] = field(default_factory=list)
    final: dict[str, Any] = field(default_factory=dict)
    #: RL only: collisions while training
    #: (:class:`~ssp_gym.policies.collisions.CollisionTally`), ``None`` for the algorithms
    #: that learn offline.
    train_collisions: dict[str, int] | None = None
    #: The device the networks trained on (``str(torch.device)``).
    device: str = "cpu"


def _wrap(policy_or_model: Any, algo: str) -> Any:
    # (here, not at the top: start-up time, the SB3 algorithms)
    from ssp_gym.policies.sb3 import SB3_ALGOS, SB3Policy

    return SB3Policy.from_model(policy_or_model, algo) if algo in SB3_ALGOS else policy_or_model


def train_policy(
    algo: str,
    env_id: str,
    *,
    nogo: Any = None,
    safety: bool = False,
    steps: int | None = None,
    demos: int = 100,
    recovery_demos: int = 0,
    seed: int = 0,
    out: str | os.PathLike[str] = "runs/policy",
    eval_every: int = 10_000,
    eval_episodes: int = 10,
    checkpoint_every: int = 50_000,
    final_episodes: int = 20,
    demo_root: str | os.PathLike[str] | None = None,
    progress: bool = True,
    algo_kwargs: dict[str, Any] | None = None,
    threads: int | None = 1,
    resume_every: int = 10_000,
    resume: bool | Literal["auto"] = True,
    n_envs: int = 1,
    vec_env: Literal["subproc", "dummy"] = "subproc",
    device: DeviceSpec = "auto",
    tf32: bool = False,
    overwrite: bool = False,
) -> TrainResult:
    """Train ``algo`` on ``env_id`` and write the output directory (see the module docstring).

    Args:
        algo: one of :data:`ssp_gym.policies.registry.ALGOS`.
        env_id: an SSP env id.
        nogo: the env's no-go zone option.
        safety: train (and evaluate) under :class:`ssp_gym.wrappers.SafetyFilterWrapper`.
        steps: env steps (RL) or gradient steps (BC, DP); default :data:`DEFAULT_STEPS`.
        demos: demonstrations to use (DEX expert, BC/DP data, normalisation statistics).
        recovery_demos: BC and DP only: this many more expert-labelled episodes from perturbed
            states under the safety layer (:func:`~ssp_gym.policies.demos.
            recovery_demonstrations`, seeded by ``seed``), added to the training data, so the
            cloned policy has seen how to recover where the filter steers it (0: none).
        seed: seed of everything.
        out: output directory.
        eval_every, eval_episodes: periodic evaluation (0 disables it).
        checkpoint_every: checkpoint period in steps (0 disables it).
        final_episodes: episodes of the final evaluation (0 skips it).
        demo_root: Minari dataset root (default Minari's store).
        progress: show a tqdm bar.
        algo_kwargs: more constructor/config arguments of the algorithm.
        threads: torch CPU threads (``torch.set_num_threads``; ``None`` leaves torch's
            default). One thread is the fastest for these small MLPs and does not fight other
            processes for cores.
        resume_every: RL only: save the training state (``out/resume.pt``) at the first episode
            end after every ``resume_every`` env steps (0 disables it).
        resume: RL only: what to do with an ``out/resume.pt`` left by an interrupted run.
            ``True``: continue from it, raising :class:`~ssp_gym.policies.resume.ResumeStateError`
            if it is unreadable or was written with other settings; ``"auto"``: continue from it
            when it fits, otherwise warn and start afresh; ``False``: start afresh.
        n_envs: envs collecting experience side by side. Off-policy RL: an SB3 ``VecEnv``
            (the HER buffer keeps one column per env); DEX keeps its updates per collected
            episode, the SB3 baselines their updates per transition. PPO: sub-envs stepped
            together (:mod:`ssp_gym.policies.ppo`); PPO runs always start afresh.
        vec_env: off-policy RL with ``n_envs > 1``: ``"subproc"`` (one process per env, the
            envs step in parallel) or ``"dummy"`` (all in this process, one after the other).
        device: where the networks train (:func:`~ssp_gym.devices.resolve_device`); not a
            setting of the run (a resumed run may continue on another device).
        tf32: let CUDA compute float32 matrix products and convolutions in TF32 (faster,
            10-bit mantissas; :func:`~ssp_gym.devices.configure_backends`); no effect on the
            CPU. Recorded in ``summary.json`` when on.
        overwrite: replace what ``out`` holds (see the module docstring); without it an
            ``out`` that holds anything but a ``resume.pt`` to continue is refused.

    Raises:
        ValueError, TypeError: a bad argument (before anything is written or trained).
        FileExistsError: ``out`` holds another run and ``overwrite`` is false.
    """
    if not isinstance(algo, str):
        raise TypeError(f"algo must be an algorithm name, got {algo!r}")
    algo = algo.lower()
    if algo not in ALGOS:
        raise ValueError(f"unknown algorithm {algo!r}; choose one of {ALGOS}")
    if steps is None:
        steps = DEFAULT_STEPS[algo]
    steps = check_int("steps", steps, low=1)
    demos = check_int("demos", demos, low=1)
    recovery_demos = check_int("recovery_demos", recovery_demos, low=0)
    seed = check_int("seed", seed)
    for name, value in (("eval_every", eval_every), ("eval_episodes", eval_episodes),
                        ("checkpoint_every", checkpoint_every),
                        ("final_episodes", final_episodes), ("resume_every", resume_every)):
        check_int(name, value, low=0)
    safety = check_bool("safety", safety)
    progress = check_bool("progress", progress)
    overwrite = check_bool("overwrite", overwrite)
    if algo_kwargs is not None and not isinstance(algo_kwargs, dict):
        raise TypeError(f"algo_kwargs must be a dict of keyword arguments, got {algo_kwargs!r}")
    if recovery_demos and algo not in RECOVERY_ALGOS:
        raise ValueError(f"recovery_demos is for the imitation learners {RECOVERY_ALGOS}, not "
                         f"{algo!r}")
    if min(eval_every, eval_episodes, checkpoint_every, final_episodes, resume_every) < 0:
        raise ValueError(
            "eval_every, eval_episodes, checkpoint_every, final_episodes and resume_every must "
            "be >= 0"
        )
    if not (isinstance(resume, bool) or resume == "auto"):
        raise ValueError(f"resume must be True, False or 'auto', got {resume!r}")
    n_envs = check_int("n_envs", n_envs, low=1)
    if vec_env not in ("subproc", "dummy"):
        raise ValueError(f"vec_env must be 'subproc' or 'dummy', got {vec_env!r}")
    if "device" in (algo_kwargs or {}):
        raise ValueError("pass the device as device= (ssp-gym train --device), not in "
                         "algo_kwargs")
    dev = resolve_device(device)  # an unknown or absent device fails before any output
    if n_envs > 1 and algo not in ("dex", "sac", "ddpg", "td3", "ppo"):
        raise ValueError(f"n_envs > 1 is for the off-policy RL algorithms and ppo, not {algo!r}")
    if threads is not None:
        threads = check_int("threads", threads, low=1)
        torch.set_num_threads(threads)
    configure_backends(tf32)  # (raises on a tf32 that is not a bool)
    eval_env = make_env(env_id, nogo, safety)  # bad ids and options fail before any output
    final_out = Path(out)
    try:
        out = _work_dir(final_out, overwrite, algo, resume)  # refused before any training
    except BaseException:
        eval_env.close()
        raise
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    trained_for = identity(env_id, eval_env.observation_space, eval_env.action_space)
    evaluations: list[dict[str, Any]] = []
    resumed: dict[str, Any] = {}  # filled by _train_rl when it continues a saved state
    counters: dict[str, Any] = {}  # RL: "train_collisions" (CollisionTally), PPO-Lagrangian:
    # "lagrange_multiplier"
    t0 = time.perf_counter()
    eval_seconds = [0.0]

    def evaluate(policy: Any, step: int, writer: Any) -> None:
        t_eval = time.perf_counter()
        res = evaluate_policy(policy, eval_env, eval_episodes, seed=50_000 + seed * 1000)
        row = {"step": step, "wall_s": time.perf_counter() - t0, **res.as_dict()}
        evaluations.append(row)
        (out / "evaluations.json").write_text(json.dumps(evaluations, indent=1))  # as it goes
        writer(step, res)
        eval_seconds[0] += time.perf_counter() - t_eval

    if algo in ("bc", "dp", "clf"):
        policy = _train_offline(algo, env_id, nogo, steps, demos, seed, out, eval_every,
                                eval_episodes, checkpoint_every, demo_root, progress,
                                algo_kwargs or {}, evaluate, eval_env, recovery_demos, dev)
    elif algo == "ppo":
        # (here, not at the top: start-up time, the SB3 algorithms)
        from ssp_gym.policies.ppo import train_ppo

        data = demonstrations(env_id, demos, nogo=nogo, root=demo_root, progress=progress)
        policy = train_ppo(env_id, nogo, safety, steps, n_envs, seed, out, data,
                           eval_every=eval_every, eval_episodes=eval_episodes,
                           checkpoint_every=checkpoint_every, evaluate=evaluate,
                           progress=progress, algo_kwargs=algo_kwargs, counters=counters,
                           device=dev)
    else:
        settings = {"algo": algo, "env_id": env_id, "nogo": nogo, "safety": safety,
                    "steps": steps, "demos": demos, "seed": seed,
                    "algo_kwargs": algo_kwargs or {}}
        if n_envs > 1:  # absent for one env, so that older saved states still match
            settings["n_envs"] = n_envs
        policy = _train_rl(algo, env_id, nogo, safety, n_envs, vec_env, steps, demos, seed, out,
                           eval_every,
                           eval_episodes, checkpoint_every, demo_root, progress,
                           algo_kwargs or {}, evaluate, resume_every, resume, settings,
                           evaluations, resumed, lambda: time.perf_counter() - t0
                           - eval_seconds[0], counters, dev)
    wall = time.perf_counter() - t0 + resumed.get("train_seconds", 0.0)
    train_wall = wall - eval_seconds[0]  # periodic evaluations are not training time
    policy.identity = trained_for
    policy.save(out / "policy.pt")
    final: dict[str, Any] = {}
    if final_episodes > 0:
        final = evaluate_policy(policy, eval_env, final_episodes, seed=10_000).as_dict()
    eval_env.close()
    per_10k = train_wall / steps * 10_000 if algo != "clf" else 0.0
    summary = {
        "algo": algo, "env_id": env_id, "nogo": nogo, "safety": safety, "steps": steps,
        "demos": demos, "seed": seed, "wall_seconds": wall, "eval_seconds": eval_seconds[0],
        "seconds_per_10k_steps": per_10k,
        "final_evaluation": final, "algo_kwargs": algo_kwargs or {},
        "resumed_at_step": resumed.get("num_timesteps"), "device": str(dev),
    }
    if tf32:  # absent when off, as in the summaries written before the option
        summary["tf32"] = True
    train_collisions = counters.get("train_collisions")
    if train_collisions is not None:  # RL only: the training env's collisions
        summary["train_collisions"] = train_collisions
    if "lagrange_multiplier" in counters:
        summary["lagrange_multiplier"] = counters["lagrange_multiplier"]
    if recovery_demos:  # absent when 0, as in the summaries written before the option
        summary["recovery_demos"] = recovery_demos
    write_text_atomic(out / "evaluations.json", json.dumps(evaluations, indent=1))
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=1, default=str))
    (out / RESUME_FILE).unlink(missing_ok=True)  # the run is complete and written
    if out != final_out:  # an overwrite: the finished run replaces the old one at once
        _swap_in(out, final_out)
    return TrainResult(policy, final_out, wall, per_10k, evaluations, final, train_collisions,
                       str(dev))


def _work_dir(out: Path, overwrite: bool, algo: str, resume: bool | str) -> Path:
    """Where the training writes: ``out`` itself when it is new or empty, or holds a
    ``resume.pt`` an RL training continues; with ``overwrite`` a staging folder beside it
    (:func:`_swap_in` moves it over ``out`` at the end). ``FileExistsError`` otherwise."""
    check_output_dir(out, flag="out")
    held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    resumable = bool(resume) and algo not in ("bc", "dp", "clf", "ppo") and RESUME_FILE in held
    if not held or resumable:  # (resume=False starts afresh: then only with overwrite)
        return out
    if not overwrite:
        what = "a finished training" if "policy.pt" in held else "files of another run"
        summary = out / "summary.json"
        if summary.is_file():
            try:
                done = json.loads(summary.read_text())
                what += f" ({done.get('algo')} on {done.get('env_id')})"
            except (OSError, ValueError, AttributeError):
                pass
        raise FileExistsError(
            f"out {out} already holds {what}: {', '.join(held[:6])}"
            f"{', ...' if len(held) > 6 else ''}; pass overwrite=True (--overwrite) to replace "
            "it, or choose another out")
    staging = out.with_name(f".{out.name}.overwrite")
    if staging.is_dir() and not (resume and (staging / RESUME_FILE).is_file()):
        shutil.rmtree(staging)  # an earlier overwrite that left nothing to continue
    staging.mkdir(parents=True, exist_ok=True)
    return staging


def _swap_in(staging: Path, out: Path) -> None:
    """Replace the folder ``out`` by ``staging`` (two renames; the old run is deleted last)."""
    old = out.with_name(f".{out.name}.replaced")
    if old.exists():
        shutil.rmtree(old)
    if out.exists():
        os.rename(out, old)
    os.rename(staging, out)
    shutil.rmtree(old, ignore_errors=True)


def _train_offline(
    algo: str, env_id: str, nogo: Any, steps: int, n_demos: int, seed: int, out: Path,
    eval_every: int, eval_episodes: int, checkpoint_every: int, demo_root: Any,
    progress: bool, kwargs: dict[str, Any], evaluate: Any, eval_env: Any,
    recovery_demos: int = 0, device: Any = "cpu",
) -> Any:
    # (here, not at the top: start-up time, TensorBoard and the learners load on first use)
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    from ssp_gym.policies.bc import BCConfig, train_bc
    from ssp_gym.policies.clf_policy import CLFPolicy
    from ssp_gym.policies.diffusion_training import (
        DiffusionConfig,
        train_diffusion,
        training_windows,
    )

    if algo == "clf":
        return CLFPolicy(eval_env, **kwargs)
    data = demonstrations(env_id, n_demos, nogo=nogo, root=demo_root, progress=progress)
    if recovery_demos:
        extra = recovery_demonstrations(env_id, recovery_demos, seed=seed, progress=progress)
        data = Demonstrations(data.episodes + extra.episodes)
    n_pairs = sum(e.actions.shape[0] for e in data.episodes)
    cfg: Any = (BCConfig if algo == "bc" else DiffusionConfig)(seed=seed, **kwargs)
    if algo == "dp" and "gripper_entry" not in kwargs:
        cfg.gripper_entry = dp_gripper_entry(int(getattr(eval_env.unwrapped, "n_arms", 1)))
    if algo == "dp":  # one sample per kept step (the idle tails are trimmed)
        n_pairs = training_windows(data, cfg)[1].shape[0]
    steps_per_epoch = math.ceil(n_pairs / cfg.batch_size)
    cfg.epochs = max(1, math.ceil(steps / steps_per_epoch))
    tb = SummaryWriter(str(out / "tb"))
    bar = tqdm(total=cfg.epochs * steps_per_epoch, desc=f"train {algo}", disable=not progress,
               unit="step")
    state = {"next_eval": eval_every, "next_ckpt": checkpoint_every}

    def log_eval(step: int, res: Any) -> None:
        tb.add_scalar("eval/success", res.success, step)
        tb.add_scalar("eval/collision_rate", res.collision_rate, step)

    def callback(epoch: int, loss: float, policy: Any) -> None:
        step = (epoch + 1) * steps_per_epoch
        bar.update(steps_per_epoch)
        bar.set_postfix(loss=f"{loss:.4g}")
        tb.add_scalar("train/loss", loss, step)
        if eval_every and eval_episodes and step >= state["next_eval"]:
            state["next_eval"] += eval_every
            evaluate(policy, step, log_eval)
        if checkpoint_every and step >= state["next_ckpt"]:
            state["next_ckpt"] += checkpoint_every
            policy.identity = identity(env_id, eval_env.observation_space, eval_env.action_space)
            policy.save(out / "checkpoints" / f"step_{step}.pt")

    trainer = train_bc if algo == "bc" else train_diffusion
    policy, _ = trainer(data, cfg, callback=callback, device=device)
    bar.close()
    tb.close()
    return policy


def _monitored_env(env_id: str, nogo: Any, safety: bool) -> Any:
    """One training env under SB3's ``Monitor`` (picklable for ``SubprocVecEnv``)."""
    # (here, not at the top: start-up time, stable-baselines3 loads on first use)
    from stable_baselines3.common.monitor import Monitor

    return Monitor(make_env(env_id, nogo, safety))


def _train_rl(
    algo: str, env_id: str, nogo: Any, safety: bool, n_envs: int, vec_env: str, steps: int,
    n_demos: int, seed: int,
    out: Path, eval_every: int, eval_episodes: int, checkpoint_every: int, demo_root: Any,
    progress: bool, kwargs: dict[str, Any], evaluate: Any, resume_every: int,
    resume: bool | Literal["auto"], settings: dict[str, Any], evaluations: list[dict[str, Any]],
    resumed: dict[str, Any], train_seconds: Any, counters: dict[str, Any], device: Any = "cpu",
) -> Any:
    # (here, not at the top: start-up time, the SB3 algorithms, tqdm)
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    from ssp_gym.policies.sb3 import SB3Policy, make_sb3

    data = demonstrations(env_id, n_demos, nogo=nogo, root=demo_root, progress=progress)
    if n_envs == 1:
        env = make_env(env_id, nogo, safety)
    else:
        # (here, not at the top: start-up time, stable-baselines3 loads on first use)
        from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

        factory = partial(_monitored_env, env_id, nogo, safety)
        env = (SubprocVecEnv if vec_env == "subproc" else DummyVecEnv)([factory] * n_envs)
    model = make_sb3(algo, env, data, seed=seed, tensorboard_log=str(out / "tb"), device=device,
                     **kwargs)
    state_file = out / RESUME_FILE
    if state_file.is_file() and resume:
        try:
            resumed.update(resume_state.load_training_state(model, state_file, settings=settings))
        except ResumeStateError as exc:
            if resume is True:
                raise
            warnings.warn(f"starting afresh: {exc}", RuntimeWarning, stacklevel=3)
            # the half-restored model is discarded with the file
            model = make_sb3(algo, env, data, seed=seed, tensorboard_log=str(out / "tb"),
                             device=device, **kwargs)
            state_file.unlink()
    elif state_file.is_file():
        state_file.unlink()  # resume=False: an old state must not be picked up later
    done = int(resumed.get("num_timesteps", 0))
    base_seconds = float(resumed.get("train_seconds", 0.0))
    if done:
        model.env.seed(resume_state.resume_seed(seed, done))
        old = json.loads((out / "evaluations.json").read_text()) if (
            out / "evaluations.json").is_file() else []
        evaluations.extend(row for row in old if row.get("step", 0) <= done)

    tally = CollisionTally(n_envs, resumed.get("counters"))

    class _Callback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.bar = tqdm(total=steps, initial=done, desc=f"train {algo}",
                            disable=not progress, unit="step")
            self.next_save = (done // resume_every + 1) * resume_every if resume_every else 0
            self.episode_ended = False
            self.n_envs = n_envs

        def _on_rollout_start(self) -> None:
            # Between rollouts the last transition is stored and trained on, and the env has
            # started its next episode: a clean point to save at, if that episode is new.
            n = self.num_timesteps
            if (resume_every and self.episode_ended and n > done and n >= self.next_save
                    and n < steps):
                resume_state.save_training_state(self.model, state_file, settings=settings,
                                    train_seconds=base_seconds + train_seconds(),
                                    counters=tally.as_dict())
                self.next_save = (n // resume_every + 1) * resume_every

        def _on_step(self) -> bool:
            n = self.num_timesteps
            # several envs: a save point needs every env at an episode end
            self.episode_ended = bool(self.locals["dones"].all())
            self.bar.update(self.n_envs)
            tally.update(self.locals["infos"], self.locals["dones"])
            self.logger.record("train/collision_steps", tally.steps)

            def crossed(period: int) -> bool:  # n passed a multiple of period on this step
                return n // period > (n - self.n_envs) // period

            if eval_every and eval_episodes and crossed(eval_every):
                def log(step: int, res: Any) -> None:
                    self.logger.record("eval/success", res.success)
                    self.logger.record("eval/collision_rate", res.collision_rate)
                    self.logger.dump(step)
                    self.bar.set_postfix(success=f"{res.success:.2f}")

                evaluate(SB3Policy.from_model(self.model, algo), n, log)
            if checkpoint_every and crossed(checkpoint_every):
                snapshot = SB3Policy.from_model(self.model, algo)
                snapshot.identity = identity(env_id, env.observation_space, env.action_space)
                snapshot.save(out / "checkpoints" / f"step_{n}.pt")
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    model.learn(total_timesteps=steps - done, callback=_Callback(), tb_log_name=algo,
                reset_num_timesteps=not done)
    counters["train_collisions"] = tally.as_dict(final=True)
    env.close()
    return SB3Policy.from_model(model, algo)
