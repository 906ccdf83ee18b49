"""Minari demonstrations: collection with a goal-dict env, loading, the command line."""

from __future__ import annotations

import os

import minari
import numpy as np
import pytest
from _toy_env import ToyReachEnv, register_toy

from ssp_gym.cli import main
from ssp_gym.data import (
    collect_demonstrations,
    dataset_root,
    default_dataset_id,
    load_episodes,
    load_transitions,
    make_segments,
)
from ssp_gym.dynamics import ControlAffineODE


@pytest.fixture
def env_id() -> str:
    return register_toy()


def test_collect_two_short_episodes_gives_a_minari_dataset(env_id, tmp_path):
    before = os.environ.get("MINARI_DATASETS_PATH")
    ds = collect_demonstrations(env_id, 2, max_steps=30, root=tmp_path, progress=False)
    assert os.environ.get("MINARI_DATASETS_PATH") == before  # restored
    assert ds.id == "ssp/ToyReach/expert-v0" == default_dataset_id(env_id)
    with dataset_root(tmp_path):
        loaded = minari.load_dataset(ds.id)
    assert loaded.total_episodes == 2 and loaded.total_steps == 60
    ep = loaded[0]
    assert set(ep.observations) == {"observation", "achieved_goal", "desired_goal"}
    assert ep.observations["observation"].shape == (31, 10)
    assert ep.observations["desired_goal"].shape == (31, 3)
    assert ep.actions.shape == (30, 5)
    assert ep.truncations[-1] and not ep.terminations.any()
    assert ep.infos["is_success"].shape == (30,)
    assert loaded.env_spec.id == env_id

    episodes = load_episodes(ds.id, root=tmp_path)
    assert [e.observations.shape for e in episodes] == [(31, 10), (31, 10)]
    tr = load_transitions(ds.id, (0, 1, 2, 3, 4, 5), (0, 1, 2, 3), root=tmp_path)
    assert tr.states.shape == tr.next_states.shape == (60, 6) and tr.actions.shape == (60, 4)
    np.testing.assert_array_equal(tr.episode_ids, np.repeat([0, 1], 30))
    np.testing.assert_array_equal(tr.next_states[:29], tr.states[1:30])
    S, A = make_segments(episodes, 10, (0, 1, 2), (0, 1, 2))
    assert S.shape == (6, 11, 3) and A.shape == (6, 10, 3)


def test_existing_dataset_is_not_silently_replaced(env_id, tmp_path):
    collect_demonstrations(env_id, 1, max_steps=5, root=tmp_path, progress=False)
    with pytest.raises(ValueError, match="already exists"):
        collect_demonstrations(env_id, 1, max_steps=5, root=tmp_path, progress=False)
    ds = collect_demonstrations(env_id, 1, max_steps=7, root=tmp_path, progress=False,
                                overwrite=True)
    assert ds.total_steps == 7


def test_missing_dataset_message(tmp_path):
    with pytest.raises(ValueError, match="ssp-gym collect"):
        load_episodes("ssp/Nothing/expert-v0", root=tmp_path)


def test_cli_collect_then_train(env_id, tmp_path, capsys):
    root = str(tmp_path / "data")
    assert main(["collect", "--env", env_id, "--episodes", "4", "--steps", "40", "--root", root,
                 "--no-progress", "--action-noise", "0.2"]) == 0
    assert main(["collect", "--env", env_id, "--episodes", "6", "--steps", "40", "--root", root,
                 "--no-progress", "--behaviour", "mixed", "--seed", "1000"]) == 0
    out = tmp_path / "toy.pt"
    assert main(["train-dynamics", "--dataset", "ssp/ToyReach/expert-v0", "--root", root,
                 "--out", str(out), "--epochs", "2", "--val-fraction", "0.25",
                 "--calibration-dataset", "ssp/ToyReach/mixed-v0", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "E_sdot" in text and "E_s " in text and "split conformal at level 0.995" in text
    model = ControlAffineODE.load(out)
    assert model.env_id == env_id and model.obs_dim == 10 and model.action_dim == 5
    # the plant the data came from is recorded (the env re-made from the dataset's spec)
    assert model.plant == ToyReachEnv().plant_config()
    b = model.bounds
    assert b.method == "conformal" and b.level == 0.995 and b.n_cal == b.num_transitions == 240
    pos = tmp_path / "toy-pos.pt"
    assert main(["train-dynamics", "--dataset", "ssp/ToyReach/expert-v0", "--root", root,
                 "--out", str(pos), "--epochs", "1", "--position-only", "--no-progress",
                 "--bound-method", "max"]) == 0
    loaded = ControlAffineODE.load(pos)
    assert loaded.state_indices == (0, 1, 2) and loaded.bounds.method == "max"
    assert loaded.bounds.num_transitions == 40 and loaded.plant is not None


def test_collect_with_a_behaviour_names_the_dataset(env_id, tmp_path):
    ds = collect_demonstrations(env_id, 3, max_steps=20, root=tmp_path, progress=False,
                                behaviour="random", seed=4)
    assert ds.id == "ssp/ToyReach/random-v0" == default_dataset_id(env_id, None, "random")
    again = collect_demonstrations(env_id, 3, max_steps=20, root=tmp_path, progress=False,
                                   behaviour="random", seed=4, dataset_id="ssp/ToyReach/r2-v0")
    a, b = load_episodes(ds), load_episodes(again)
    for x, y in zip(a, b):  # seeded: the same actions again
        np.testing.assert_array_equal(x.actions, y.actions)
    assert not np.allclose(a[0].actions, a[1].actions)
    with pytest.raises(ValueError, match="not both"):
        collect_demonstrations(env_id, 1, max_steps=5, root=tmp_path, progress=False,
                               behaviour="random", policy=lambda obs: np.zeros(5),
                               overwrite=True)
