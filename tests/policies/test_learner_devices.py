"""Every learner trains and saves with ``device="cpu"`` and ``device="auto"``; ``"auto"`` on a
machine without a GPU is the CPU, bit for bit; files claiming CUDA storage (as written from a
GPU) load on the CPU; the safety filter evaluates such a model in numpy on the CPU.

What this machine can prove: without a GPU the "other device" is simulated at the file level.
:func:`cuda_tagged_saves` makes ``torch.save`` tag every storage ``"cuda:0"``, exactly what a
file written from CUDA tensors records (the bytes of the tensors are the same), and the tests
check that torch itself then refuses the file without ``map_location`` while every loader of
the package reads it. Training on a real GPU is ``tests/test_cuda.py`` (skipped here).
"""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.serialization

import ssp_gym  # noqa: F401
from ssp_gym.data import Episode
from ssp_gym.devices import configure_backends
from ssp_gym.dynamics import ControlAffineODE, TrainConfig, train_dynamics
from ssp_gym.dynamics.fast import FastControlAffine
from ssp_gym.policies import (
    BCConfig,
    Demonstrations,
    DiffusionConfig,
    SB3Policy,
    load_policy,
    make_sb3,
    train_bc,
    train_diffusion,
)
from ssp_gym.policies.resume import load_training_state, read_progress, save_training_state
from ssp_gym.policies.training import train_policy
from ssp_gym.wrappers import SafetyFilterWrapper

ENV_ID = "SSP/NeedleReach-v0"
#: Whether ``"auto"`` is the CPU here (the bitwise checks hold only then).
AUTO_IS_CPU = not torch.cuda.is_available() and not torch.backends.mps.is_available()
needs_cpu_only = pytest.mark.skipif(not AUTO_IS_CPU, reason="'auto' picks a GPU here")


def _tag_as_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    """From now until ``monkeypatch.undo()``, ``torch.save`` records every storage as living on
    ``cuda:0``: what a file written from CUDA tensors records."""
    monkeypatch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")


def _claims_cuda(path: Path) -> None:
    """Torch refuses ``path`` without ``map_location`` on this CPU-only machine: the file does
    record CUDA storage."""
    if torch.cuda.is_available():
        return  # it would load onto the GPU: nothing to show
    with pytest.raises(RuntimeError, match="CUDA"):
        torch.load(path, weights_only=True)


def _observations(n: int = 4) -> list[dict[str, np.ndarray]]:
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=5)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    return out


def _same_actions(a: object, b: object) -> None:
    for obs in _observations():
        np.testing.assert_array_equal(a.predict(obs)[0], b.predict(obs)[0])


def _imitation(algo: str, demos: Demonstrations, device: str) -> object:
    if algo == "bc":
        return train_bc(demos, BCConfig(epochs=2, hidden=(16, 16)), device=device)[0]
    return train_diffusion(demos, DiffusionConfig(epochs=1, down_dims=(8, 16), n_groups=4,
                                                  inference_steps=3, cond_hidden=(16,)),
                           device=device)[0]


@pytest.mark.parametrize("algo", ["bc", "dp"])
def test_imitation_learners_on_cpu_and_auto(algo: str, reach_demos: Demonstrations,
                                            tmp_path: Path) -> None:
    demos = reach_demos.subset(2)
    files = {}
    for device in ("cpu", "auto"):
        pol = _imitation(algo, demos, device)
        assert pol.device.type == ("cpu" if device == "cpu" or AUTO_IS_CPU else pol.device.type)
        # (the same file name: torch.save writes it into the archive)
        files[device] = pol.save(tmp_path / device / f"{algo}.pt")
        loaded = load_policy(files[device], algo)
        assert loaded.device == torch.device("cpu")  # files load onto the CPU
        if pol.device.type == "cpu":
            _same_actions(pol.to("cpu"), loaded)
    if AUTO_IS_CPU:
        assert files["cpu"].read_bytes() == files["auto"].read_bytes()


@pytest.mark.parametrize("algo", ["dex", "sac", "ppo"])
def test_sb3_learners_on_cpu_and_auto(algo: str, reach_demos: Demonstrations,
                                      tmp_path: Path) -> None:
    files = {}
    for device in ("cpu", "auto"):
        env = gym.make(ENV_ID)
        extra = {"n_steps": 64, "batch_size": 32} if algo == "ppo" else {
            "learning_starts": 100, "batch_size": 16}
        model = make_sb3(algo, env, reach_demos.subset(2), seed=0, net_arch=(16, 16),
                         device=device, **extra)
        if device == "cpu" or AUTO_IS_CPU:
            assert model.device == torch.device("cpu")
        model.learn(120)
        files[device] = SB3Policy.from_model(model, algo).save(tmp_path / device / "p.pt")
        loaded = load_policy(files[device])
        assert next(loaded.sb3_policy.parameters()).device == torch.device("cpu")
        env.close()
    if AUTO_IS_CPU:
        assert files["cpu"].read_bytes() == files["auto"].read_bytes()


def test_bad_device_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="device must be"):
        train_policy("bc", ENV_ID, steps=1, out=tmp_path / "a", device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="'cuda' is not available"):
            train_policy("bc", ENV_ID, steps=1, out=tmp_path / "b", device="cuda")
    with pytest.raises(ValueError, match="not in algo_kwargs"):
        train_policy("bc", ENV_ID, steps=1, out=tmp_path / "c", algo_kwargs={"device": "cpu"})
    assert not any(tmp_path.iterdir())


def test_train_policy_records_its_device(demo_root: Path, tmp_path: Path) -> None:
    res = train_policy("bc", ENV_ID, steps=5, demos=2, out=tmp_path / "bc", eval_every=0,
                       checkpoint_every=0, final_episodes=0, demo_root=demo_root,
                       progress=False, device="cpu", tf32=True)
    summary = json.loads((tmp_path / "bc" / "summary.json").read_text())
    assert res.device == summary["device"] == "cpu" and summary["tf32"] is True
    assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
    configure_backends()  # (also done by the next training: TF32 is off by default)
    torch.backends.cudnn.allow_tf32 = True  # PyTorch's own default
    res = train_policy("bc", ENV_ID, steps=5, demos=2, out=tmp_path / "bc2", eval_every=0,
                       checkpoint_every=0, final_episodes=0, demo_root=demo_root,
                       progress=False)
    summary = json.loads((tmp_path / "bc2" / "summary.json").read_text())
    assert "tf32" not in summary and summary["device"] == res.device
    assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32


@pytest.mark.parametrize("algo", ["bc", "dp"])
def test_policy_file_written_from_cuda_loads(algo: str, reach_demos: Demonstrations,
                                             tmp_path: Path, monkeypatch) -> None:
    pol = _imitation(algo, reach_demos.subset(2), "cpu")
    _tag_as_cuda(monkeypatch)
    path = pol.save(tmp_path / f"{algo}.pt")
    monkeypatch.undo()
    _claims_cuda(path)
    loaded = load_policy(path, algo)
    assert loaded.device == torch.device("cpu")
    _same_actions(pol, loaded)


def test_sb3_policy_file_written_from_cuda_loads(reach_demos: Demonstrations, tmp_path: Path,
                                                 monkeypatch) -> None:
    env = gym.make(ENV_ID)
    model = make_sb3("dex", env, reach_demos.subset(2), seed=0, net_arch=(16, 16),
                     learning_starts=100, batch_size=16, device="cpu")
    model.learn(110)
    pol = SB3Policy.from_model(model, "dex")
    _tag_as_cuda(monkeypatch)
    path = pol.save(tmp_path / "dex.pt")
    state = save_training_state(model, tmp_path / "resume.pt", settings={"s": 1},
                                train_seconds=1.0)
    monkeypatch.undo()
    _claims_cuda(path)
    _claims_cuda(state)
    _same_actions(pol, load_policy(path))
    assert read_progress(state)["num_timesteps"] == 110
    fresh = make_sb3("dex", env, reach_demos.subset(2), seed=1, net_arch=(16, 16),
                     learning_starts=100, batch_size=16, device="cpu")
    load_training_state(fresh, state, settings={"s": 1})
    for a, b in zip(fresh.policy.state_dict().values(), model.policy.state_dict().values()):
        assert torch.equal(a, b)
    env.close()


def test_dynamics_on_cpu_and_auto_and_a_cuda_checkpoint_in_the_filter(
        reach_demos: Demonstrations, tmp_path: Path, monkeypatch) -> None:
    episodes = [Episode(ep.obs["observation"], ep.actions, i)
                for i, ep in enumerate(reach_demos.episodes[:4])]
    cfg = TrainConfig(epochs=2, val_fraction=0.25, bound_method="max")
    models = {}
    data_env = gym.make(ENV_ID)  # records the task and plant the filter checks
    for device in ("cpu", "auto"):
        torch.manual_seed(0)  # the same initial weights (the model is built by the caller)
        result = train_dynamics(episodes, ControlAffineODE(env_id=ENV_ID), cfg,
                                progress=False, env=data_env, device=device)
        model = result.model
        assert {t.device for t in model.state_dict().values()} == {torch.device("cpu")}
        assert model.info["device"] == ("cpu" if AUTO_IS_CPU or device == "cpu" else "cuda")
        models[device] = model
    data_env.close()
    if AUTO_IS_CPU:
        for a, b in zip(models["cpu"].state_dict().values(),
                        models["auto"].state_dict().values()):
            assert torch.equal(a, b)
    _tag_as_cuda(monkeypatch)
    path = tmp_path / "model.pt"
    models["cpu"].save(path)
    monkeypatch.undo()
    _claims_cuda(path)
    loaded = ControlAffineODE.load(path)
    for a, b in zip(loaded.state_dict().values(), models["cpu"].state_dict().values()):
        assert torch.equal(a, b)
    # the filter evaluates the model through its numpy copy on the CPU (numba kernels and
    # proxsuite), whatever device trained it or wrote its file
    env = SafetyFilterWrapper(gym.make(ENV_ID, nogo="sphere"), dynamics=loaded)
    obs, _ = env.reset(seed=0)
    for _ in range(3):
        obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
        assert not info["collision"]
    assert isinstance(env.plant.model, FastControlAffine)
    s = np.zeros(loaded.n_state)
    f, g = env.plant.model.fg(s)
    with torch.no_grad():
        f_t, g_t = loaded.fg(torch.zeros(1, loaded.n_state, dtype=torch.float64))
    np.testing.assert_allclose(f, f_t[0].numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(g, g_t[0].numpy(), rtol=1e-12, atol=1e-12)
    env.close()


def test_cli_device_options(tmp_path: Path, capsys) -> None:
    from ssp_gym.cli import main
    from ssp_gym.policies.train_options import train_command

    for cmd in (["train", "--algo", "bc", "--env", ENV_ID], ["train-dynamics", "--dataset", "x",
                                                             "--out", str(tmp_path / "m.pt")]):
        with pytest.raises(SystemExit) as exc:
            main([*cmd, "--device", "gpu"])
        assert exc.value.code == 2 and "argument --device" in capsys.readouterr().err
    if not torch.cuda.is_available():
        out = tmp_path / "run"
        assert main(["train", "--algo", "bc", "--env", ENV_ID, "--out", str(out), "--device",
                     "cuda", "--no-progress"]) == 2
        assert "'cuda' is not available" in capsys.readouterr().err and not out.exists()
    with pytest.raises(SystemExit) as exc:  # TF32 never touches the float64 models
        main(["make-pretrained", "dynamics", "--tf32"])
    assert exc.value.code == 2 and "unrecognized arguments: --tf32" in capsys.readouterr().err
    summary = {"algo": "bc", "env_id": ENV_ID, "steps": 5, "seed": 0, "device": "cuda",
               "tf32": True}
    assert train_command(summary) == ("ssp-gym train --algo bc --env SSP/NeedleReach-v0 "
                                       "--steps 5 --seed 0 --tf32")
