"""Scripted-expert demonstrations in the Minari format (the Farama offline-RL standard).

Where datasets live: Minari keeps them under ``$MINARI_DATASETS_PATH`` or, when that is unset,
``~/.minari/datasets``. Every function here takes ``root=``: when given, it is used instead
(the variable is set only for the duration of the call and restored afterwards), so a test or a
one-off collection never touches the user's store. The command line's ``--root`` does the same.

Observations are kept as Minari records them: goal dicts (``observation``, ``achieved_goal``,
``desired_goal``) are stored as a Dict space and come back from ``EpisodeData.observations`` as a
dict of arrays of ``T + 1`` rows. :func:`load_episodes` turns them into
:class:`~ssp_gym.data.episodes.Episode` (the flat ``"observation"`` entry and the full action).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ssp_gym.data.episodes import (
    Episode,
    Transitions,
    episodes_to_transitions,
    validate_episodes,
)
from ssp_gym.outputs import check_output_dir
from ssp_gym.validation import check_bool, check_int, check_real

if TYPE_CHECKING:
    from minari import MinariDataset

__all__ = [
    "check_dataset_id",
    "collect_demonstrations",
    "dataset_exists",
    "datasets_dir",
    "default_dataset_id",
    "load_episodes",
    "load_transitions",
    "dataset_root",
    "open_dataset",
]

#: Steps per demonstration (the paper: 100 demonstrations of 100 steps).
DEFAULT_EPISODE_STEPS = 100


@contextlib.contextmanager
def dataset_root(root: str | os.PathLike[str] | None) -> Iterator[None]:
    """Point Minari at ``root`` (``MINARI_DATASETS_PATH``) inside the block; no-op for ``None``."""
    if root is None:
        yield
        return
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(os.path.abspath(root))
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def default_dataset_id(env_id: str, nogo: Any = None, behaviour: str = "expert") -> str:
    """``ssp/<task>[-<zone>]/<behaviour>-v0``, e.g. ``ssp/NeedleReach-sphere/expert-v0``."""
    task = env_id.split("/")[-1]
    task = re.sub(r"-v\d+$", "", task)
    if isinstance(nogo, str):
        task = f"{task}-{nogo}"
    elif nogo is not None:
        task = f"{task}-customzone"
    task = re.sub(r"[^-_\w]", "_", task)
    return f"ssp/{task}/{behaviour}-v0"


def _oracle(env: gym.Env) -> Callable[[Any], np.ndarray]:
    unwrapped = env.unwrapped
    oracle = getattr(unwrapped, "oracle_action", None)
    if oracle is None:
        raise ValueError(
            f"{type(unwrapped).__name__} has no oracle_action(obs): pass policy= explicitly"
        )
    return oracle


def collect_demonstrations(
    env: str | gym.Env,
    num_episodes: int = 100,
    *,
    max_steps: int = DEFAULT_EPISODE_STEPS,
    seed: int = 0,
    dataset_id: str | None = None,
    nogo: Any = None,
    env_kwargs: dict[str, Any] | None = None,
    policy: Callable[[Any], np.ndarray] | None = None,
    root: str | os.PathLike[str] | None = None,
    overwrite: bool = False,
    record_infos: bool = True,
    action_noise: float = 0.0,
    behaviour: str | None = None,
    behaviour_noise: float = 0.3,
    progress: bool = True,
    author: str = "ssp-gym",
    exist_ok: bool = False,
) -> MinariDataset:
    """Roll out the scripted expert and write a Minari dataset.

    Args:
        env: a registered id (made with ``gym.make(env, nogo=nogo, **env_kwargs)``) or an env.
        num_episodes: demonstrations to record.
        max_steps: steps per episode (an episode also ends when the env terminates/truncates).
        seed: episode ``i`` is reset with ``seed + i``.
        dataset_id: Minari id (default :func:`default_dataset_id`).
        nogo: the env's no-go zone option (only when ``env`` is an id).
        env_kwargs: more ``gym.make`` keywords (only when ``env`` is an id).
        policy: ``obs -> action``; default ``env.unwrapped.oracle_action``.
        root: dataset directory instead of ``MINARI_DATASETS_PATH`` / ``~/.minari/datasets``.
        overwrite: replace an existing dataset of the same id (else ``ValueError``).
        exist_ok: a dataset of that id already there (or published by another process while
            this one collects) is returned as it is instead (a cache: callers check that it
            holds what they need); not with ``overwrite``.
        record_infos: also store the numeric step-info entries present at every step
            (``is_success``, ``collision``, ``cost``, ``safe_margin``...): ``T`` rows,
            ``infos[k][t]`` from step ``t`` (no reset row).
        action_noise: std of Gaussian noise added to the expert's action before clipping
            (0: pure expert). A little noise makes ``g`` identifiable from the data: a
            deterministic expert ties the action to the state, so ``f`` and ``g a`` blur.
        behaviour: collect with a seeded behaviour of :mod:`ssp_gym.data.behaviours`
            (``"expert"``, ``"noisy-expert"``, ``"random"``, ``"mixed"``) instead of ``policy``;
            it also names the default dataset id. ``None``: ``policy`` or the plain expert.
        behaviour_noise: the noise std of the ``"noisy-expert"`` (and ``"mixed"``) behaviour.
        progress: show a tqdm bar.
        author: recorded in the dataset metadata.

    Returns:
        The new ``minari.MinariDataset``.
    """
    num_episodes = check_int("num_episodes", num_episodes, low=1)
    max_steps = check_int("max_steps", max_steps, low=1)
    seed = check_int("seed", seed)
    action_noise = check_real("action_noise", action_noise, low=0.0,
                              why="the std of the noise added to the expert's actions")
    behaviour_noise = check_real("behaviour_noise", behaviour_noise, low=0.0)
    overwrite = check_bool("overwrite", overwrite)
    exist_ok = check_bool("exist_ok", exist_ok)
    record_infos = check_bool("record_infos", record_infos)
    progress = check_bool("progress", progress)
    if overwrite and exist_ok:
        raise ValueError("pass overwrite=True (replace the dataset) or exist_ok=True (keep it), "
                         "not both")
    if dataset_id is not None:
        check_dataset_id(dataset_id)  # before an env is made or anything is written
    if isinstance(env, str):
        kwargs = dict(env_kwargs or {})
        if nogo is not None:
            kwargs["nogo"] = nogo
        env_id = env
        env = gym.make(env, **kwargs)
        owned = True
    else:
        env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        owned = False
    try:
        if behaviour is not None:
            # (here, not at the top: start-up time of the command line, which imports this module)
            from ssp_gym.data.behaviours import make_behaviour

            if policy is not None:
                raise ValueError("pass either policy= or behaviour=, not both")
            policy = make_behaviour(env, behaviour, noise=behaviour_noise, seed=seed)
        return _collect(env, env_id, num_episodes, max_steps, seed, dataset_id, nogo, policy,
                        root, overwrite, record_infos, action_noise, progress, author,
                        behaviour, behaviour_noise, exist_ok)
    finally:
        if owned:
            env.close()


def _collect(
    env: gym.Env, env_id: str, num_episodes: int, max_steps: int, seed: int,
    dataset_id: str | None, nogo: Any, policy: Callable[[Any], np.ndarray] | None,
    root: str | os.PathLike[str] | None, overwrite: bool, record_infos: bool,
    action_noise: float, progress: bool, author: str, behaviour: str | None,
    behaviour_noise: float, exist_ok: bool = False,
) -> MinariDataset:
    # (here, not at the top: start-up time, Minari, tqdm load on first use)
    import minari
    from tqdm.auto import tqdm

    ds_id = dataset_id or default_dataset_id(env_id, nogo, behaviour or "expert")
    check_dataset_id(ds_id)
    expert = policy if policy is not None else _oracle(env)
    begin_episode = getattr(expert, "begin_episode", None)
    noise_rng = np.random.default_rng(seed)

    def act(obs: Any) -> np.ndarray:
        a = np.asarray(expert(obs), dtype=np.float64)
        if action_noise > 0:
            a = a + noise_rng.normal(0.0, action_noise, a.shape)
        return a
    # Each episode is recorded by stepping the env directly and handed to
    # ``minari.create_dataset_from_buffers``: ``minari.DataCollector`` would need jax.

    with dataset_root(root):
        target = Path(datasets_dir()) / ds_id
        if target.exists():
            if exist_ok:
                return open_dataset(ds_id)
            if not overwrite:
                raise ValueError(
                    f"dataset {ds_id!r} already exists in {datasets_dir()}; pass overwrite=True "
                    "(--overwrite) or another dataset id"
                )
        check_output_dir(datasets_dir(), flag="dataset root (--root)")  # before any episode
        buffers = []
        bar = tqdm(range(num_episodes), desc=f"collect {env_id}", disable=not progress,
                   unit="episode")
        for i in bar:
            if begin_episode is not None:
                begin_episode(i)
            buffers.append(_record_episode(env, act, i, seed + i, max_steps, record_infos))
        bar.close()
        # Written into a staging store next to the target one, then moved in with one rename:
        # a reader (or a second process collecting the same id, e.g. two benchmark workers)
        # never sees a half-written dataset, and a process killed while writing leaves only
        # its staging folder behind, outside the store.
        with _staging_store(Path(datasets_dir())) as staging:
            with dataset_root(staging), warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # minari nags about metadata
                minari.create_dataset_from_buffers(
                    dataset_id=ds_id,
                    buffer=buffers,
                    env=env,
                    algorithm_name=(f"behaviour {behaviour!r} (ssp_gym.data.behaviours, noise "
                                    f"{behaviour_noise})" if behaviour is not None else
                                    "scripted-expert (env.unwrapped.oracle_action)"),
                    author=author,
                    code_permalink="https://github.com/ssp-gym/ssp-gym",
                    description=(
                        f"{num_episodes} {behaviour or 'scripted-expert'} episodes of {env_id} "
                        f"(nogo={nogo!r}, action noise std {action_noise}), up to {max_steps} "
                        "steps each, reset seeds "
                        f"{seed}..{seed + num_episodes - 1}."
                    ),
                )
            _publish(staging, Path(datasets_dir()), ds_id, overwrite, exist_ok)
        dataset = open_dataset(ds_id)
    return dataset


def _stack(values: list[Any]) -> Any:
    if isinstance(values[0], dict):
        return {k: _stack([v[k] for v in values]) for k in values[0]}
    return np.stack([np.asarray(v) for v in values])


def _numeric_infos(infos: list[dict[str, Any]]) -> dict[str, np.ndarray]:
    """Entries present in every step info with one numeric shape (others are dropped)."""
    out: dict[str, np.ndarray] = {}
    for key in infos[0]:
        try:
            vals = [np.asarray(info[key]) for info in infos]
        except KeyError:
            continue
        if all(v.dtype.kind in "biuf" and v.shape == vals[0].shape and v.ndim <= 1
               for v in vals):
            out[key] = np.stack(vals)
    return out


def _record_episode(
    env: gym.Env,
    policy: Callable[[Any], np.ndarray],
    episode_id: int,
    seed: int,
    max_steps: int,
    record_infos: bool,
) -> Any:
    """One episode as a ``minari`` ``EpisodeBuffer`` (no jax: the arrays are stacked here)."""
    # (here, not at the top: start-up time, Minari loads on first use)
    from minari.data_collector import EpisodeBuffer

    space = env.action_space
    obs, _ = env.reset(seed=seed)
    observations, actions, rewards, terms, truncs, infos = [obs], [], [], [], [], []
    for _ in range(max_steps):
        action = np.asarray(policy(obs), dtype=np.float64)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"the expert returned a non-finite action {action} in episode "
                             f"{episode_id}")
        if isinstance(space, spaces.Box):
            # Store the action the env actually applies (clipped to its box, in its dtype).
            action = np.clip(action, space.low, space.high).astype(space.dtype)
        obs, reward, terminated, truncated, info = env.step(action)
        observations.append(obs)
        actions.append(action)
        rewards.append(float(reward))
        terms.append(bool(terminated))
        infos.append(info)
        done = bool(terminated or truncated)
        truncs.append(bool(truncated) or (not done and len(actions) == max_steps))
        if done:
            break
    return EpisodeBuffer(
        id=episode_id,
        seed=seed,
        observations=_stack(observations),
        actions=np.stack(actions),
        rewards=rewards,
        terminations=terms,
        truncations=truncs,
        infos=_numeric_infos(infos) if record_infos else {},
    )


def datasets_dir() -> str:
    """The folder Minari reads and writes datasets in now: ``$MINARI_DATASETS_PATH``, else
    ``~/.minari/datasets`` (inside :func:`dataset_root` the ``root`` given there)."""
    return os.environ.get("MINARI_DATASETS_PATH", os.path.expanduser("~/.minari/datasets"))


def check_dataset_id(dataset_id: str) -> None:
    """Raise :class:`ValueError` unless ``dataset_id`` is a full Minari id,
    ``[namespace/]name-vN``, with the version (Minari accepts a missing one when creating,
    then fails half-way and leaves a folder that breaks ``minari.list_local_datasets``)."""
    # (here, not at the top: start-up time, Minari loads on first use)
    from minari.dataset.minari_dataset import DATASET_ID_RE

    match = DATASET_ID_RE.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    if match is None or match.group("version") is None:
        raise ValueError(
            f"dataset_id must look like [namespace/]name-vN (e.g. ssp/NeedleReach/expert-v0), "
            f"got {dataset_id!r}"
        )


@contextlib.contextmanager
def _staging_store(store: Path) -> Iterator[Path]:
    """A fresh, empty Minari store beside ``store`` (same file system, so a rename moves a
    dataset in at once), deleted with whatever is left in it when the block ends."""
    store.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{store.name}-staging-", dir=store.parent))
    try:
        yield staging
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def _publish(staging: Path, store: Path, dataset_id: str, overwrite: bool,
             exist_ok: bool) -> None:
    """Move the dataset ``dataset_id`` written in ``staging`` into ``store`` with one rename
    (after the namespace metadata files the store lacks). An existing dataset of that id is
    replaced when ``overwrite``; one that appeared meanwhile (another process collecting the
    same id) is kept and the staged copy dropped when ``exist_ok``, else ``ValueError``."""
    # (here, not at the top: start-up time, Minari loads on first use)
    from minari.namespace import NAMESPACE_METADATA_FILENAME as NAMESPACE_METADATA

    src, dst = staging / dataset_id, store / dataset_id
    parts = Path(dataset_id).parts
    for depth in range(1, len(parts)):  # the namespaces' metadata files (minari writes them)
        meta = staging.joinpath(*parts[:depth], NAMESPACE_METADATA)
        target_meta = store.joinpath(*parts[:depth], NAMESPACE_METADATA)
        target_meta.parent.mkdir(parents=True, exist_ok=True)
        if meta.is_file() and not target_meta.exists():
            shutil.copyfile(meta, target_meta)
    old = None
    if dst.exists() and overwrite:
        old = staging / ".replaced"
        os.rename(dst, old)
    try:
        os.rename(src, dst)
    except OSError:
        if dst.is_dir() and not overwrite:
            if exist_ok:
                return  # made by another process in the meantime: that one stays
            raise ValueError(
                f"dataset {dataset_id!r} appeared in {store} while this collection ran (another "
                "process made it); pass overwrite=True (--overwrite) to replace it, or "
                "exist_ok=True to keep it") from None
        if old is not None and not dst.exists():
            os.rename(old, dst)  # put the previous dataset back
        raise


def _flat_observations(obs: Any, episode_id: int, key: str) -> np.ndarray:
    if isinstance(obs, dict):
        if key not in obs:
            raise ValueError(
                f"episode {episode_id}: dict observations have keys {sorted(obs)}, no {key!r}"
            )
        obs = obs[key]
    arr = np.asarray(obs, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(
            f"episode {episode_id}: observations must be flat vectors, got {arr.shape}"
        )
    return arr


def _desired_goals(obs: Any) -> np.ndarray | None:
    """The ``desired_goal`` rows of a goal-dict episode's observations (``None`` otherwise)."""
    if isinstance(obs, dict) and "desired_goal" in obs:
        return np.asarray(obs["desired_goal"], dtype=np.float64)
    return None


def dataset_exists(dataset_id: str, root: str | os.PathLike[str] | None = None) -> bool:
    """Whether ``dataset_id`` has a folder in the store (``root`` or Minari's). Unlike
    ``dataset_id in minari.list_local_datasets()`` this reads no metadata, so a broken dataset
    elsewhere in the store does not make it fail."""
    with dataset_root(root):
        return (Path(datasets_dir()) / dataset_id).is_dir()


def open_dataset(dataset_id: str, root: str | os.PathLike[str] | None = None) -> MinariDataset:
    """``minari.load_dataset(dataset_id)`` (from ``root`` when given) with errors that name
    what to do: a missing dataset, or the ``metadata.json`` file that cannot be read.

    Raises:
        ValueError: there is no such dataset, or its ``metadata.json`` is not valid.
    """
    # (here, not at the top: start-up time, Minari loads on first use)
    import minari

    with dataset_root(root):
        data_dir = Path(datasets_dir()) / dataset_id / "data"
        try:
            return minari.load_dataset(dataset_id)
        except FileNotFoundError as exc:
            raise ValueError(
                f"no Minari dataset {dataset_id!r} in {datasets_dir()}: run `ssp-gym collect` "
                "first or pass the right --root"
            ) from exc
        except (json.JSONDecodeError, KeyError, TypeError, AttributeError) as exc:
            raise ValueError(
                f"{data_dir / 'metadata.json'}: the metadata of Minari dataset {dataset_id!r} "
                f"is not valid ({type(exc).__name__}: {exc}); delete the dataset and collect "
                "it again"
            ) from exc


def load_episodes(
    dataset: str | MinariDataset,
    *,
    root: str | os.PathLike[str] | None = None,
    observation_key: str = "observation",
) -> list[Episode]:
    """Read a Minari dataset (an id or a loaded ``MinariDataset``) as :class:`Episode` s (the
    ``observation_key`` entry of goal-dict observations, and their ``desired_goal`` as
    :attr:`Episode.desired_goals`)."""

    with dataset_root(root):
        if isinstance(dataset, str):
            data_dir = Path(datasets_dir()) / dataset / "data"
            ds = open_dataset(dataset)
        else:
            ds = dataset
            data_dir = Path(getattr(ds.spec, "data_path", "<dataset>"))
        ds_name = dataset if isinstance(dataset, str) else ds.spec.dataset_id
        try:
            episodes = [
                Episode(
                    observations=_flat_observations(ep.observations, int(ep.id),
                                                    observation_key),
                    actions=np.asarray(ep.actions, dtype=np.float64).reshape(len(ep), -1),
                    episode_id=int(ep.id),
                    desired_goals=_desired_goals(ep.observations),
                )
                for ep in ds.iterate_episodes()
            ]
        except (OSError, KeyError) as exc:
            name = getattr(exc, "filename", None) or data_dir / "main_data.hdf5"
            raise ValueError(
                f"{name}: the episode data of Minari dataset {ds_name!r} cannot be "
                f"read (truncated or corrupt file? {type(exc).__name__}: {exc}); recollect "
                f"it with `ssp-gym collect --env ENV --dataset-id {ds_name} --overwrite"
                + (f" --root {os.fspath(root)}" if root is not None else "")
                + f"` or delete {data_dir.parent} (a demonstration dataset that is missing is "
                "collected again on first use)"
            ) from exc
    validate_episodes(episodes)
    return episodes


def load_transitions(
    dataset: str | MinariDataset | Sequence[Episode],
    state_indices: Sequence[int] | None = None,
    action_indices: Sequence[int] | None = None,
    *,
    root: str | os.PathLike[str] | None = None,
) -> Transitions:
    """States, actions, next states and episode ids of a dataset as flat arrays.

    ``state_indices``/``action_indices`` pick entries of the flat observation/action (all when
    ``None``; a model's are ``model.state_indices`` and ``model.action_indices``).
    """
    if isinstance(dataset, Sequence) and not isinstance(dataset, str):
        episodes = list(dataset)
    else:
        episodes = load_episodes(dataset, root=root)
    return episodes_to_transitions(episodes, state_indices, action_indices)
