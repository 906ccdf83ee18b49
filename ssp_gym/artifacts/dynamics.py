"""Regenerating the shipped dynamics models (``ssp-gym make-pretrained``).

For every task, with disjoint reset seeds for every data set:

1. **Training data**: scripted-expert demonstrations with a little action noise (identifiable
   ``g``), plus ``train_extra`` episodes each of the noisy-expert and the random behaviour
   (:mod:`ssp_gym.data.behaviours`), so the model is also fitted where learned policies and
   adversaries go (off the expert's route, fast reversals).
2. **Calibration data**: ``calibration_episodes`` episodes each of the expert, the noisy expert
   and random actions, and of each learned policy found in ``policies_dir``, never trained on.
   The bounds are split-conformal at ``level`` per source and the maxima over the sources are
   kept (:func:`~ssp_gym.dynamics.uncertainty.calibrate_bounds`), so the stated coverage holds
   for each of these sources, not only for their mix; with ``simultaneous`` (the default) the
   confidence is split over all of a model's sources and dimensions (Bonferroni), so they hold
   together.
3. **Fresh data** (other seeds again) from the sources a safety layer meets: the expert, the
   noisy expert, random actions, random actions pressing against the workspace walls (outside
   the bounds' domain: see :mod:`ssp_gym.data.behaviours`), and the adversary of the benchmark
   (full speed at the centre of a spherical zone,
   :class:`ssp_gym.benchmark.scripted.AdversaryPolicy`). The per-dimension empirical coverage of
   each is written to the checkpoint's ``info`` and to ``summary.json``, and under
   ``coverage_below_level`` the dimensions of each source in the domain whose coverage is
   significantly below ``level`` (:meth:`~ssp_gym.dynamics.coverage_stats.Coverage.below_level`,
   each statement tested alone at 5 %), and under ``coverage_below_level_familywise`` the same
   with all of a model's statements tested together
   (:func:`~ssp_gym.dynamics.coverage_stats.holm_below_level`).

Learned policies (DEX, diffusion policy) are rolled out as two more calibration and fresh
sources (disjoint seeds) when ``policies_dir`` holds them, in the layout ``ssp-gym train`` writes
(``<dir>/dex-<Task>-v0/policy.pt``, ``<dir>/dp-<Task>-v0/policy.pt``) or in the shipped
policies' (``<dir>/dex-<Task>.pt``, ``<dir>/dp-<Task>.pt``: pass ``ssp_gym/policies/pretrained``
to measure the paper-budget policies); the ones missing are listed under ``coverage_missing`` in
``summary.json``. Each rollout episode starts the policy afresh (``episode_start``), so a policy
with a history (the diffusion policy's observation history and action queue) carries nothing
over from the episode before. Rolled out bare, their actions are kept inside the workspace
(:class:`~ssp_gym.data.behaviours.WorkspaceClamp`), as the noisy expert's are: DEX and the
diffusion policy press the tool onto the workspace floor when they grasp, a saturation of the
plant that a control-affine model cannot represent (the random-walls source measures it apart).

The same policies and BC are also rolled out *under the safety filter*
(:func:`~ssp_gym.benchmark.grid.filtered_coverage.filtered_episodes`: the benchmark's joint and
spatial-only stacks, recording the actions the filter applied), ``filtered_calibration_episodes``
per policy and stack, as one calibration source per default zone shape (``filtered-sphere``,
``filtered-cylinder``), filtering with the very models being calibrated (freshly trained ones
with the bounds of the sources above, then calibrated again with these). These are the
transitions the filter lets happen: a zone changes which episodes are drawn and the routes,
and the filtered policies reach states the bare ones rarely do (lifting a grasped needle
diagonally at full speed near the tray's edge, where the models' errors are largest), so the
bounds must cover them. The filter keeps these rollouts off the yaw clip (the full-pose
model's domain, :func:`~ssp_gym.wrappers.zones.domain_barriers`); its wall rows let a policy
reach a workspace wall, where a target may be clipped by a fraction of a millimetre, and
those transitions are part of the sources as the filter produces them.
``coverage_only=True`` re-measures the coverage of the models already in ``out_dir`` (same fresh
seeds) without retraining them.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from ssp_gym.benchmark.grid.config import TASK_SPACE_DEFAULTS
from ssp_gym.benchmark.grid.filtered_coverage import (
    DEFAULT_ZONE_SHAPES,
    FILTER_STACKS,
    filtered_episodes,
)
from ssp_gym.benchmark.grid.rollout import barrier_demonstrations
from ssp_gym.benchmark.scripted import AdversaryPolicy
from ssp_gym.data import collect_demonstrations, load_episodes
from ssp_gym.data.behaviours import WorkspaceClamp, make_behaviour
from ssp_gym.data.episodes import Episode
from ssp_gym.dynamics.conformal import min_calibration_size, statement_confidence
from ssp_gym.dynamics.coverage_stats import holm_below_level
from ssp_gym.dynamics.model import ControlAffineODE
from ssp_gym.dynamics.pretrained_models import pretrained_path
from ssp_gym.dynamics.training import TrainConfig, train_dynamics
from ssp_gym.dynamics.uncertainty import calibrate_bounds, coverage
from ssp_gym.envs.registration import task_name
from ssp_gym.outputs import check_output_dir, write_text_atomic
from ssp_gym.policies.pretrained import pretrained_file
from ssp_gym.policies.registry import load_policy

__all__ = ["FRESH_SOURCES", "make_pretrained"]

#: The fresh-data sources whose coverage is reported.
FRESH_SOURCES: tuple[str, ...] = ("expert", "noisy-expert", "random", "random-walls",
                                  "adversary")
#: Sources of the issue's list that are not rolled out, with the reason (in summary.json).
MISSING_SOURCES: dict[str, str] = {
    "dex": "not measured: needs a trained DEX policy per task (ssp-gym train --algo dex)",
    "diffusion-policy": "not measured: needs a trained diffusion policy per task "
                        "(ssp-gym train --algo dp)",
}
#: Learned-policy sources and the ``ssp-gym train --algo`` name of their run folder.
POLICY_SOURCES: dict[str, str] = {"dex": "dex", "diffusion-policy": "dp"}
_CALIBRATION_SOURCES: tuple[str, ...] = ("expert", "noisy-expert", "random")
#: Learned policies rolled out under the safety filter, by the ``ssp-gym train --algo`` name of
#: their run folder.
FILTERED_POLICIES: dict[str, str] = {"dex": "dex", "diffusion-policy": "dp", "bc": "bc"}
#: The filtered calibration sources: one per default zone shape (the zone, not the policy or the
#: stack, sets how hard the episodes are: it changes which episodes are drawn and the routes).
FILTERED_SOURCES: dict[str, str] = {"filtered-sphere": "sphere", "filtered-cylinder": "cylinder"}
#: Reset seeds of the filtered sources: this plus 2000 per source plus this step per
#: (policy, stack) cell; disjoint from every other source's.
_FILTERED_SEED, _FILTERED_CELL_SEEDS = 70_000, 250
#: Fresh sources outside the bounds' domain (measured, but not tested against the level).
OUTSIDE_DOMAIN: tuple[str, ...] = ("random-walls",)


def policy_paths(policies_dir: str | Path | None, env_id: str,
                 sources: dict[str, str] = POLICY_SOURCES) -> dict[str, Path]:
    """The trained policies of ``env_id`` found in ``policies_dir`` (see the module doc), per
    source of ``sources`` (source name -> ``ssp-gym train --algo`` name)."""
    if policies_dir is None:
        return {}
    name = env_id.split("/")[-1]
    folder = Path(policies_dir)
    found: dict[str, Path] = {}
    for src, algo in sources.items():
        for path in (folder / f"{algo}-{name}" / "policy.pt",
                     pretrained_file(algo, env_id, folder)):
            if path.is_file():
                found[src] = path
                break
    return found


class _EpisodicActor:
    """``obs -> action`` of a policy with SB3's ``predict``, flagging the first step of each
    episode (the collectors call :meth:`begin_episode`), so that a policy with a history starts
    every episode afresh. ``clamp`` (``clamp(obs, action)``, e.g. a
    :class:`~ssp_gym.data.behaviours.WorkspaceClamp`) post-processes each action."""

    def __init__(self, policy: Any, clamp: Callable[[Any, Any], Any] | None = None) -> None:
        self.policy = policy
        self.clamp = clamp
        self._start = True

    def begin_episode(self, index: int) -> None:
        self._start = True

    def __call__(self, obs: Any) -> Any:
        start, self._start = self._start, False
        action = self.policy.predict(obs, episode_start=np.array([start]), deterministic=True)[0]
        return action if self.clamp is None else self.clamp(obs, action)


def _collect(env_id: str, behaviour: str, n: int, seed: int, ds_id: str, common: dict[str, Any],
             noise: float, policy_file: Path | None = None) -> Any:
    if policy_file is not None:
        env = gym.make(env_id)
        actor = _EpisodicActor(load_policy(policy_file), WorkspaceClamp(env))
        try:
            return collect_demonstrations(env, n, seed=seed, dataset_id=ds_id, policy=actor,
                                          **common)
        finally:
            env.close()
    if behaviour == "adversary":
        env = gym.make(env_id, nogo="sphere")
        adversary = AdversaryPolicy(env)
        try:
            return collect_demonstrations(env, n, seed=seed, dataset_id=ds_id,
                                          policy=lambda obs: adversary.predict(obs)[0], **common)
        finally:
            env.close()
    if behaviour == "random-walls":
        env = gym.make(env_id)
        policy = make_behaviour(env, "random", seed=seed, inside_workspace=False)
        try:
            return collect_demonstrations(env, n, seed=seed, dataset_id=ds_id, policy=policy,
                                          **common)
        finally:
            env.close()
    return collect_demonstrations(env_id, n, seed=seed, dataset_id=ds_id, behaviour=behaviour,
                                  behaviour_noise=noise, **common)


def _filtered_sets(env_id: str, paths: dict[str, Path], models: tuple[Any, Any],
                   per_cell: int, seed: int, root: str | None,
                   steps: int) -> dict[str, list[Any]]:
    """Per :data:`FILTERED_SOURCES` zone: ``per_cell`` episodes of each policy of ``paths``
    under each stack of :data:`~ssp_gym.benchmark.grid.filtered_coverage.FILTER_STACKS`, filtering
    with ``models`` (full pose, position only), at most ``steps`` steps each, numbered as one
    set. The joint stack's behavioural barrier is the benchmark's
    (:data:`~ssp_gym.benchmark.grid.config.TASK_SPACE_DEFAULTS`), its demonstrations kept in
    ``root``."""
    if not paths:
        return {}
    demos = barrier_demonstrations(env_id, int(TASK_SPACE_DEFAULTS["demos"]), root)
    cells = [(path, stack) for _, path in sorted(paths.items()) for stack in FILTER_STACKS]
    out: dict[str, list[Any]] = {}
    for k, (src, zone) in enumerate(FILTERED_SOURCES.items()):
        episodes: list[Episode] = []
        for c, (path, stack) in enumerate(cells):
            first = seed + _FILTERED_SEED + 2_000 * k + _FILTERED_CELL_SEEDS * c
            for e in filtered_episodes(env_id, load_policy(path), stack, zone, per_cell, first,
                                       demonstrations=demos, models=models,
                                       max_steps=steps):
                episodes.append(Episode(e.observations, e.actions, len(episodes)))
        out[src] = episodes
    return out


def make_pretrained(
    tasks: Sequence[str],
    out_dir: str | Path,
    *,
    episodes: int = 100,
    steps: int = 100,
    epochs: int = 200,
    action_noise: float = 0.1,
    train_extra: int = 25,
    calibration_episodes: int = 1000,
    fresh_episodes: int = 100,
    policy_calibration_episodes: int = 40,
    policy_fresh_episodes: int = 20,
    filtered_calibration_episodes: int = 10,
    behaviour_noise: float = 0.3,
    level: float = 0.995,
    seed: int = 0,
    root: str | None = None,
    threads: int | None = 1,
    confidence: float | None = 0.95,
    simultaneous: bool = True,
    policies_dir: str | Path | None = None,
    coverage_only: bool = False,
    recalibrate: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = print,
    device: Any = "auto",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Train, calibrate and check the full-pose and position-only model of every task.

    Writes ``<Task>-v0.pt``, ``<Task>-v0-position.pt`` and ``summary.json`` (updated per model
    as it finishes) into ``out_dir`` and returns the summary. See the module doc for the data,
    ``policies_dir`` and ``coverage_only``; ``recalibrate=True`` keeps the trained weights of
    the models in ``out_dir`` and only recomputes their bounds (new calibration data) and
    coverage. ``confidence``: the training-conditional conformal rule
    (:func:`~ssp_gym.dynamics.conformal.conformal_rank`; ``None``: the marginal one);
    ``simultaneous`` (with a ``confidence``): for every source and dimension of a model at
    once (Bonferroni; the
    summary's ``coverage_below_level_familywise`` tests them together likewise, with Holm).
    ``calibration_episodes`` / ``fresh_episodes`` are per behaviour (expert, noisy expert,
    random actions; and per fresh source), ``policy_calibration_episodes`` /
    ``policy_fresh_episodes`` per learned policy, ``filtered_calibration_episodes`` per learned
    policy and (stack, zone) of its filtered source (0: no filtered sources). The behaviours
    are cheap to roll out, and the
    episodes, not the transitions, are the independent draws of a calibration set
    (:func:`~ssp_gym.dynamics.conformal.clustered_quantile`): a 99.5 % bound needs on the
    order of a thousand of them to settle; a diffusion policy's rollouts cost far more.
    ``threads``: torch threads for training and for the policies' rollouts. ``device``: where the
    models train (:func:`~ssp_gym.dynamics.training.train_dynamics`); they are calibrated,
    checked and saved on the CPU.
    Datasets go to ``root`` (default: a temporary directory, removed afterwards).
    Training refuses to replace model files ``out_dir`` already holds unless ``overwrite``
    (``coverage_only`` and ``recalibrate`` rewrite them by design); every file is written
    beside its place and renamed into it, so a failed run leaves the files it did not finish
    as they were.
    """
    policy_cal, policy_fresh = policy_calibration_episodes, policy_fresh_episodes
    for name, value in (("episodes", episodes), ("steps", steps), ("epochs", epochs),
                        ("calibration_episodes", calibration_episodes),
                        ("fresh_episodes", fresh_episodes),
                        ("policy_calibration_episodes", policy_cal),
                        ("policy_fresh_episodes", policy_fresh)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if train_extra < 0:
        raise ValueError(f"train_extra must be >= 0, got {train_extra}")
    per_cell = int(filtered_calibration_episodes)
    if per_cell < 0 or per_cell > _FILTERED_CELL_SEEDS:
        raise ValueError(f"filtered_calibration_episodes must be in [0, {_FILTERED_CELL_SEEDS}]"
                         f" (the cells' reset seeds would overlap), got {per_cell}")
    if coverage_only and recalibrate:
        raise ValueError("coverage_only and recalibrate exclude each other")
    simultaneous = simultaneous and confidence is not None  # the marginal rule has none
    n_cells = len(FILTER_STACKS)  # per policy found, at least one (each source's minimum)
    assert set(FILTERED_SOURCES.values()) <= set(DEFAULT_ZONE_SHAPES)
    # the largest family a model can have: a full-pose model, every source (the learned ones
    # bare and filtered)
    family = (len(_CALIBRATION_SOURCES) + len(POLICY_SOURCES) + len(FILTERED_SOURCES)) * (
        2 * 6 + 2)
    need = min_calibration_size(
        level, statement_confidence(confidence, family) if simultaneous and confidence is not None
        else confidence)
    for name, value in (("calibration_episodes", calibration_episodes),
                        ("policy_calibration_episodes", policy_cal),
                        ("filtered_calibration_episodes x the (stack, zone) cells",
                         per_cell * n_cells if per_cell else need)):
        if value * steps < need:
            raise ValueError(
                f"{name} * steps = {value * steps} transitions per source are too few for "
                f"level {level} (confidence {confidence}): need {need}"
            )
    for name, value, room in (("calibration_episodes", calibration_episodes, 1_000),
                              ("policy_calibration_episodes", policy_cal, 1_000),
                              ("fresh_episodes", fresh_episodes, 10_000),
                              ("policy_fresh_episodes", policy_fresh, 10_000)):
        if value > room:  # the reset seeds of the sources are `room` apart
            raise ValueError(f"{name} must be <= {room} (the sources' reset seeds would "
                             f"overlap), got {value}")
    out = check_output_dir(Path(out_dir), flag="--out-dir")  # before any data is collected
    if not (coverage_only or recalibrate or overwrite):
        there = [name for env_id in tasks for name in (
            pretrained_path(env_id, False).name, pretrained_path(env_id, True).name)
            if (out / name).exists()]
        if there:
            raise FileExistsError(
                f"--out-dir {out} already holds {', '.join(there[:4])}"
                f"{', ...' if len(there) > 4 else ''}; pass --overwrite (overwrite=True) to "
                "retrain and replace them, or choose another --out-dir")
    out.mkdir(parents=True, exist_ok=True)
    tmp = None
    if root is None:
        tmp = tempfile.TemporaryDirectory(prefix="ssp-gym-demos-")
        root = tmp.name
    summary_path = out / "summary.json"
    summary: dict[str, Any] = (json.loads(summary_path.read_text()) if summary_path.is_file()
                               else {})
    common = dict(max_steps=steps, root=root, overwrite=True, progress=progress)
    threads_before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        for env_id in tasks:
            t0 = time.perf_counter()
            task = task_name(env_id)

            def ds(kind: str, n: int, offset: int, task: str = task, env_id: str = env_id,
                   noise: float = 0.0, policy_file: Path | None = None) -> list[Any]:
                d = _collect(env_id, kind, n, seed + offset, f"ssp/{task}/mp-{kind}-{offset}-v0",
                             {**common, "action_noise": noise}, behaviour_noise, policy_file)
                return load_episodes(d)

            learned = policy_paths(policies_dir, env_id)
            learned_filtered = (policy_paths(policies_dir, env_id, FILTERED_POLICIES)
                                if per_cell else {})
            fresh = {kind: ds(kind, fresh_episodes, 100_000 + 10_000 * k)
                     for k, kind in enumerate(FRESH_SOURCES)}
            for k, (src, path) in enumerate(sorted(learned.items())):
                fresh[src] = ds(src, policy_fresh, 200_000 + 10_000 * k, policy_file=path)
            missing = {k: v for k, v in MISSING_SOURCES.items() if k not in learned}

            def calibration_sets(learned: dict[str, Path] = learned) -> dict[str, list[Any]]:
                """The behaviours' calibration episodes, and the learned policies' (their own
                seeds, disjoint from the fresh ones) when ``policies_dir`` holds them."""
                sets = {kind: ds(kind, calibration_episodes, 50_000 + 1_000 * k)
                        for k, kind in enumerate(_CALIBRATION_SOURCES)}
                for k, (src, path) in enumerate(sorted(learned.items())):
                    sets[src] = ds(src, policy_cal, 60_000 + 1_000 * k, policy_file=path)
                return sets
            def calibrate_filtered(models: dict[bool, Any], calibration: dict[str, Any],
                                   env_id: str = env_id,
                                   learned_filtered: dict[str, Path] = learned_filtered) -> None:
                """Add the filtered sources (rolled out with ``models`` as they are) to
                ``calibration`` and calibrate both models on all of it."""
                pair = (models[False][0], models[True][0])
                calibration.update(_filtered_sets(env_id, learned_filtered, pair, per_cell,
                                                  seed, root, steps))
                for m, _ in models.values():
                    m.bounds = calibrate_bounds(m, calibration, level, confidence,
                                                simultaneous=simultaneous)
                    if isinstance(m.info.get("data"), dict):
                        m.info["data"].update(
                            calibration_episodes_per_source=calibration_episodes,
                            policy_calibration_episodes_per_source=policy_cal,
                            filtered_calibration_episodes_per_cell=per_cell,
                            calibration_sources=sorted(calibration))
            if coverage_only or recalibrate:
                models = {}
                for position_only in (False, True):
                    path = out / pretrained_path(env_id, position_only).name
                    models[position_only] = (ControlAffineODE.load(path), None)
                env = None
                if recalibrate:
                    calibrate_filtered(models, calibration_sets())
                t_collect = time.perf_counter() - t0
            else:
                demos_ds = _collect(env_id, "expert", episodes, seed, f"ssp/{task}/mp-demos-v0",
                                    {**common, "action_noise": action_noise}, behaviour_noise)
                train_eps = load_episodes(demos_ds)
                if train_extra:
                    for kind, offset in (("noisy-expert", 20_000), ("random", 30_000)):
                        extra = ds(kind, train_extra, offset)
                        base = len(train_eps)
                        train_eps += [type(e)(e.observations, e.actions, base + i)
                                      for i, e in enumerate(extra)]
                calibration = calibration_sets()
                t_collect = time.perf_counter() - t0
                env = demos_ds.recover_environment()
                models = {}
            try:
                if not (coverage_only or recalibrate):
                    for position_only in (False, True):
                        model = (ControlAffineODE.position_only(env_id=env_id) if position_only
                                 else ControlAffineODE(env_id=env_id))
                        cfg = TrainConfig(epochs=epochs, seed=seed, num_threads=threads,
                                          coverage_level=level, coverage_confidence=confidence,
                                          coverage_simultaneous=simultaneous)
                        result = train_dynamics(train_eps, model, cfg, progress=progress,
                                                calibration=calibration, env=env, device=device)
                        models[position_only] = (result.model, result)
                        result.model.info["data"] = {
                            "demos": episodes, "steps": steps, "action_noise": action_noise,
                            "train_extra_per_behaviour": train_extra, "seed": seed,
                            "behaviour_noise": behaviour_noise,
                            "calibration_episodes_per_source": calibration_episodes,
                            "policy_calibration_episodes_per_source": policy_cal,
                            "calibration_sources": sorted(calibration),
                        }
                    if learned_filtered:  # calibrated again, with the filter's own rollouts
                        calibrate_filtered(models, calibration)
                for position_only in (False, True):
                    m, result = models[position_only]
                    measured = {k: coverage(m, v) for k, v in fresh.items()}
                    cov = {k: c.to_dict() for k, c in measured.items()}
                    in_domain = {k: c for k, c in measured.items() if k not in OUTSIDE_DOMAIN}
                    below = {k: c.below_level(level) for k, c in in_domain.items()}
                    below_fw = holm_below_level(in_domain, level)
                    m.info["coverage_fresh"] = cov
                    m.info["coverage_missing"] = missing
                    if isinstance(m.info.get("data"), dict):  # the fresh sets of this run
                        m.info["data"].update(fresh_episodes_per_source=fresh_episodes,
                                              policy_fresh_episodes_per_source=policy_fresh)
                    path = out / pretrained_path(env_id, position_only).name
                    m.save(path)
                    key = f"{env_id}{' (position)' if position_only else ''}"
                    entry = summary.get(key, {}) if (coverage_only or recalibrate) else {}
                    entry.update({
                        "file": path.name,
                        "bytes": path.stat().st_size,
                        "plant": m.plant,
                        "data": m.info.get("data"),
                        "bounds": m.bounds.to_dict() if m.bounds else None,
                        "coverage_fresh": cov,
                        "coverage_below_level": below,
                        "coverage_below_level_familywise": below_fw,
                        "coverage_missing": missing,
                    })
                    if result is not None:
                        entry.update({
                            "collect_seconds": round(t_collect, 1),
                            "train_seconds": round(result.history.seconds, 1),
                            "val_loss": result.history.val_loss[-1],
                        })
                    summary[key] = entry
                    worst = ", ".join(f"{k} {min(c['min_sdot_dim'], c['min_s_dim']):.4f}"
                                      for k, c in cov.items())
                    flagged = "; ".join(f"{k} {', '.join(v)}" for k, v in below.items() if v)
                    flagged_fw = "; ".join(f"{k} {', '.join(v)}" for k, v in below_fw.items()
                                           if v)
                    log(f"{key}: {path.name} ({path.stat().st_size} B); worst per-dim "
                        f"coverage: {worst}; significantly below {level}: {flagged or 'none'} "
                        f"(each statement at 5 %), {flagged_fw or 'none'} (all together, Holm)")
                    write_text_atomic(summary_path,
                                      json.dumps(summary, indent=1, sort_keys=True) + "\n")
            finally:
                if env is not None:
                    env.close()
    finally:
        torch.set_num_threads(threads_before)
        if tmp is not None:
            tmp.cleanup()
    return summary
