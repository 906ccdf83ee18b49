"""Training on a CUDA GPU: runs where torch sees one, and is skipped cleanly elsewhere.

Every learner trains on the GPU with a tiny budget and its file (written from CPU tensors)
loads on the CPU with the same actions up to float32 rounding; the diffusion policy samples on
the GPU with the CPU's noise; a Neural ODE trained on the GPU comes back on the CPU and the
safety filter evaluates a model that lives on the GPU through its CPU numpy copy; TF32 stays
off unless asked for. (The CPU-only counterparts, with the GPU simulated at the file level:
``tests/policies/test_learner_devices.py``.)
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(),
                                reason="no CUDA GPU here (torch.cuda.is_available() is False)")

ENV_ID = "SSP/NeedleReach-v0"


@pytest.fixture(scope="module")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Minari root with three NeedleReach demonstrations."""
    import ssp_gym  # noqa: F401
    from ssp_gym.policies import demonstrations

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("minari")
    demonstrations(ENV_ID, 3, root=root)
    return root


@pytest.fixture(scope="module")
def demos(demo_root: Path):
    from ssp_gym.policies import demonstrations

    return demonstrations(ENV_ID, 3, root=demo_root)


def _observations(n: int = 4) -> list[dict[str, np.ndarray]]:
    env = gym.make(ENV_ID)
    obs, _ = env.reset(seed=7)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(env.action_space.sample())
    env.close()
    return out


def _cpu_tensors(path: Path) -> bool:
    """Whether every tensor of a policy file was written from the CPU (loaded without
    ``map_location``, torch puts each where the file says it was)."""
    payload = torch.load(path, weights_only=True)
    return all(t.device.type == "cpu" for t in payload["tensors"].values())


def test_auto_picks_the_gpu() -> None:
    from ssp_gym.devices import describe_device, resolve_device

    assert resolve_device("auto").type == "cuda"
    assert resolve_device("auto", float64=True).type == "cuda"
    assert describe_device("cuda").startswith("cuda:0 (")


@pytest.mark.parametrize("algo", ["bc", "dp"])
def test_imitation_learners_train_on_the_gpu_and_load_on_the_cpu(algo: str, demos,
                                                                  tmp_path: Path) -> None:
    from ssp_gym.policies import BCConfig, DiffusionConfig, load_policy, train_bc, train_diffusion

    if algo == "bc":
        pol, losses = train_bc(demos, BCConfig(epochs=3, hidden=(32, 32)), device="cuda")
    else:
        pol, losses = train_diffusion(demos, DiffusionConfig(epochs=2, down_dims=(8, 16),
                                                             n_groups=4, inference_steps=3),
                                      device="cuda")
    assert pol.device.type == "cuda" and all(np.isfinite(losses))
    path = pol.save(tmp_path / f"{algo}.pt")
    assert _cpu_tensors(path)
    loaded = load_policy(path, algo)
    assert loaded.device.type == "cpu"
    if algo == "dp":  # both draw the same noise from here on (the generator is on the CPU)
        pol.reseed()
    for obs in _observations():
        np.testing.assert_allclose(pol.predict(obs)[0], loaded.predict(obs)[0], atol=1e-3)


def test_diffusion_samples_on_the_gpu_with_the_cpus_noise(demos, tmp_path: Path) -> None:
    from ssp_gym.policies import DiffusionConfig, load_policy, train_diffusion

    pol, _ = train_diffusion(demos, DiffusionConfig(epochs=1, down_dims=(8, 16), n_groups=4,
                                                    inference_steps=5), device="cpu")
    path = pol.save(tmp_path / "dp.pt")
    cpu, gpu = load_policy(path, "dp"), load_policy(path, "dp").to("cuda")
    hist = torch.randn(3, cpu.n_obs, cpu.state_dim, generator=torch.Generator().manual_seed(1))
    a = cpu.sample(hist, torch.Generator().manual_seed(5))
    b = gpu.sample(hist, torch.Generator().manual_seed(5))
    assert b.device.type == "cuda"
    np.testing.assert_allclose(a.numpy(), b.cpu().numpy(), atol=1e-4)


@pytest.mark.parametrize("algo", ["dex", "sac"])
def test_sb3_learners_train_on_the_gpu(algo: str, demos, tmp_path: Path) -> None:
    from ssp_gym.policies import SB3Policy, load_policy, make_sb3
    from ssp_gym.policies.resume import load_training_state, save_training_state

    env = gym.make(ENV_ID)
    model = make_sb3(algo, env, demos, seed=0, net_arch=(32, 32), learning_starts=100,
                     batch_size=16, device="cuda")
    assert model.device.type == "cuda"
    model.learn(150)
    path = SB3Policy.from_model(model, algo).save(tmp_path / f"{algo}.pt")
    assert _cpu_tensors(path)
    loaded = load_policy(path)
    for obs in _observations():
        np.testing.assert_allclose(model.predict(obs, deterministic=True)[0],
                                   loaded.predict(obs)[0], atol=1e-5)
    state = save_training_state(model, tmp_path / "resume.pt", settings={}, train_seconds=0.0)
    on_cpu = make_sb3(algo, env, demos, seed=1, net_arch=(32, 32), learning_starts=100,
                      batch_size=16, device="cpu")
    load_training_state(on_cpu, state, settings={})  # a GPU run continues on the CPU
    for a, b in zip(on_cpu.policy.state_dict().values(), model.policy.state_dict().values()):
        assert torch.equal(a, b.cpu())
    env.close()


def test_dynamics_trains_on_the_gpu_and_the_filter_stays_on_the_cpu(demos) -> None:
    from ssp_gym.data import Episode
    from ssp_gym.dynamics import ControlAffineODE, TrainConfig, train_dynamics
    from ssp_gym.dynamics.fast import FastControlAffine
    from ssp_gym.wrappers import SafetyFilterWrapper

    episodes = [Episode(ep.obs["observation"], ep.actions, i)
                for i, ep in enumerate(demos.episodes)]
    env = gym.make(ENV_ID, nogo="sphere")
    result = train_dynamics(episodes, ControlAffineODE(env_id=ENV_ID),
                            TrainConfig(epochs=2, val_fraction=0.34, bound_method="max"),
                            progress=False, env=env, device="cuda")
    model = result.model
    assert model.info["device"].startswith("cuda")
    assert {t.device.type for t in model.state_dict().values()} == {"cpu"}
    cpu_copy = model.numpy()
    model.to("cuda")  # a model the user keeps on the GPU: the filter copies it to the CPU
    filtered = SafetyFilterWrapper(env, dynamics=model)
    obs, _ = filtered.reset(seed=0)
    assert isinstance(filtered.plant.model, FastControlAffine)
    s = np.asarray(filtered.plant.model.state_indices)
    state = np.asarray(obs["observation"], dtype=np.float64)[s]
    for got, want in zip(filtered.plant.model.fg(state), cpu_copy.fg(state)):
        np.testing.assert_array_equal(got, want)
    for _ in range(3):
        obs, _, _, _, info = filtered.step(filtered.unwrapped.oracle_action(obs))
        assert not info["collision"]
    filtered.close()


def test_tf32_is_off_unless_asked_for(demo_root: Path, tmp_path: Path) -> None:
    from ssp_gym.policies.training import train_policy

    for tf32 in (True, False):
        res = train_policy("bc", ENV_ID, steps=5, demos=3, out=tmp_path / f"bc-{tf32}",
                           eval_every=0, checkpoint_every=0, final_episodes=0,
                           progress=False, device="cuda", tf32=tf32, demo_root=demo_root)
        assert res.device.startswith("cuda")
        assert torch.backends.cuda.matmul.allow_tf32 is tf32
        assert torch.backends.cudnn.allow_tf32 is tf32
        assert torch.backends.cudnn.benchmark is False
