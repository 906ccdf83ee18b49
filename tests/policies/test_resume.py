"""Resumable RL training: the saved state restores exactly, and a cut-off run continues."""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401
from ssp_gym.cli import main
from ssp_gym.policies import Demonstrations, load_policy, train_policy
from ssp_gym.policies import resume as resume_mod
from ssp_gym.policies.evaluation import make_env
from ssp_gym.policies.resume import (
    RESUME_FILE,
    ResumeStateError,
    load_training_state,
    read_progress,
    read_settings,
    resume_seed,
    save_training_state,
)
from ssp_gym.policies.sb3 import make_sb3

ENV = "SSP/NeedleReach-v0"
SMALL = {"net_arch": [32, 32], "batch_size": 16}
SETTINGS = {"algo": "dex", "seed": 0}


def _model(demos: Demonstrations, algo: str = "dex", seed: int = 0) -> Any:
    return make_sb3(algo, make_env(ENV, None, False), demos.subset(3), seed=seed,
                    net_arch=(32, 32), batch_size=16,
                    learning_starts=100)  # HER needs one finished episode to sample


@pytest.mark.parametrize("algo", ["dex", "sac"])
def test_state_round_trip_is_exact(reach_demos: Demonstrations, tmp_path: Path,
                                   algo: str) -> None:
    a = _model(reach_demos, algo)
    a.learn(250)  # stops at the budget, not at the end of the training round
    path = save_training_state(a, tmp_path / RESUME_FILE, settings=SETTINGS,
                               train_seconds=12.5, counters={"collision_steps": 3})
    draws_a = (np.random.rand(4), torch.rand(4), random.random())

    b = _model(reach_demos, algo, seed=7)  # other seed: every value must come from the file
    if algo == "dex":  # entries cached for b's own (other) rows must not survive the restore
        b.replay_buffer.expert_cached[:] = True
    info = load_training_state(b, path, settings=SETTINGS)
    if algo == "dex":
        assert not b.replay_buffer.expert_cached.any()
    draws_b = (np.random.rand(4), torch.rand(4), random.random())
    assert info == {"num_timesteps": 250, "train_seconds": 12.5,
                    "counters": {"collision_steps": 3}}
    assert (b.num_timesteps, b._n_updates, b._episode_num) == (
        a.num_timesteps, a._n_updates, a._episode_num)
    assert a._n_updates > 0
    np.testing.assert_array_equal(draws_a[0], draws_b[0])
    assert torch.equal(draws_a[1], draws_b[1]) and draws_a[2] == draws_b[2]
    for (name, pa), pb in zip(a.policy.state_dict().items(), b.policy.state_dict().values(),
                              strict=True):
        assert torch.equal(pa, pb), name
    sa, sb = a.critic.optimizer.state_dict(), b.critic.optimizer.state_dict()
    for k in sa["state"]:
        assert torch.equal(sa["state"][k]["exp_avg"], sb["state"][k]["exp_avg"])
    if algo == "sac":
        assert torch.equal(a.log_ent_coef, b.log_ent_coef)
    ra, rb = a.replay_buffer, b.replay_buffer
    n = ra.pos
    assert (rb.pos, rb.full) == (ra.pos, ra.full) and n == 300 * (algo == "dex") + 250
    for key in ra.observations:
        np.testing.assert_array_equal(ra.observations[key][:n], rb.observations[key][:n])
        np.testing.assert_array_equal(ra.next_observations[key][:n],
                                      rb.next_observations[key][:n])
    for name in ("actions", "rewards", "dones", "timeouts", "ep_start", "ep_length"):
        np.testing.assert_array_equal(getattr(ra, name)[:n], getattr(rb, name)[:n])
    # The restored buffer samples HER minibatches, and the model trains on.
    b.learn(60, reset_num_timesteps=False)
    assert b.num_timesteps == 310


def test_state_file_is_safe_to_load(reach_demos: Demonstrations, tmp_path: Path) -> None:
    a = _model(reach_demos)
    a.learn(60)
    path = save_training_state(a, tmp_path / RESUME_FILE, settings=SETTINGS, train_seconds=0.0)
    torch.load(path, weights_only=True)  # no pickled objects inside
    assert read_settings(path) == SETTINGS
    assert read_progress(path) == {"num_timesteps": 60, "train_seconds": 0.0,
                                   "settings": SETTINGS}
    assert not path.with_name(RESUME_FILE + ".tmp").exists()


def test_bad_state_files_raise(reach_demos: Demonstrations, tmp_path: Path) -> None:
    a = _model(reach_demos)
    a.learn(60)
    path = save_training_state(a, tmp_path / RESUME_FILE, settings=SETTINGS, train_seconds=0.0)
    with pytest.raises(ResumeStateError, match=r"other settings \(seed: 0 there, 1 now\)"):
        load_training_state(_model(reach_demos), path, settings={"algo": "dex", "seed": 1})
    with pytest.raises(ResumeStateError, match="do not fit"):
        load_training_state(_model(reach_demos, "sac"), path, settings=SETTINGS)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(path.read_bytes()[:1000])  # truncated
    with pytest.raises(ResumeStateError, match="not a readable training state"):
        load_training_state(_model(reach_demos), bad, settings=SETTINGS)
    torch.save({"format": 99}, bad)
    with pytest.raises(ResumeStateError, match="format"):
        read_settings(bad)


def test_resume_seed_depends_on_seed_and_step() -> None:
    assert resume_seed(0, 5000) == resume_seed(0, 5000)
    assert len({resume_seed(0, 5000), resume_seed(1, 5000), resume_seed(0, 5100)}) == 3


class _Cut(Exception):
    """Stands in for a session that ends right after a state was saved."""


def _train(out: Path, demo_root: Path, steps: int = 400, **kw: Any) -> Any:
    return train_policy("dex", ENV, steps=steps, demos=3, seed=0, out=out, eval_every=0,
                        checkpoint_every=0, final_episodes=0, demo_root=demo_root,
                        progress=False, algo_kwargs=dict(SMALL), resume_every=150, **kw)


def test_cut_off_training_continues(reach_demos: Demonstrations, demo_root: Path,
                                    tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run"
    saved: list[int] = []
    original = resume_mod.save_training_state

    def save_then_cut(model: Any, path: Any, **kw: Any) -> Path:
        original(model, path, **kw)
        saved.append(model.num_timesteps)
        raise _Cut

    monkeypatch.setattr(resume_mod, "save_training_state", save_then_cut)
    with pytest.raises(_Cut):
        _train(out, demo_root)
    monkeypatch.undo()
    assert len(saved) == 1 and 150 <= saved[0] < 400
    assert (out / RESUME_FILE).is_file() and not (out / "policy.pt").exists()

    # Other settings: refused by default, started afresh with resume="auto".
    with pytest.raises(ResumeStateError, match="steps: 400 there, 500 now"):
        _train(out, demo_root, steps=500)
    assert (out / RESUME_FILE).is_file()  # nothing is lost by a refused resume

    finals: list[int] = []
    from ssp_gym.policies.sb3 import SB3Policy

    original_from_model = SB3Policy.from_model.__func__  # type: ignore[attr-defined]

    def record(cls: Any, model: Any, algo: str) -> Any:
        finals.append(model.num_timesteps)
        return original_from_model(cls, model, algo)

    monkeypatch.setattr(SB3Policy, "from_model", classmethod(record))
    res = _train(out, demo_root)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["resumed_at_step"] == saved[0]
    assert finals[-1] == 400  # the resumed run trained the rest of the budget, not all of it
    assert not (out / RESUME_FILE).exists()  # removed once the run is complete
    assert res.wall_seconds > 0
    load_policy(out / "policy.pt")


def test_auto_and_no_resume_start_afresh(reach_demos: Demonstrations, demo_root: Path,
                                         tmp_path: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / RESUME_FILE).write_bytes(b"not a torch file")
    with pytest.raises(ResumeStateError, match="not a readable training state"):
        _train(out, demo_root, steps=120)
    with pytest.warns(RuntimeWarning, match="starting afresh"):
        _train(out, demo_root, steps=120, resume="auto")
    assert json.loads((out / "summary.json").read_text())["resumed_at_step"] is None
    (out / RESUME_FILE).write_bytes(b"not a torch file")
    rc = main(["train", "--algo", "dex", "--env", ENV, "--steps", "120", "--demos", "3",
               "--out", str(out), "--eval-every", "0", "--final-episodes", "0",
               "--checkpoint-every", "0", "--demo-root", str(demo_root), "--no-progress",
               "--no-resume", "--overwrite"])  # (out holds the finished run made above)
    assert rc == 0 and not (out / RESUME_FILE).exists()
    with pytest.raises(ValueError, match="resume must be"):
        _train(out, demo_root, resume="yes")
