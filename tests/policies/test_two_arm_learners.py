"""BC, the diffusion policy and DEX on the two-arm tasks (10-D action, 26-D observation, 5-D
goals): they train from the scripted demonstrations and act with every arm's entries."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ssp_gym  # noqa: F401
from ssp_gym.data.behaviours import WorkspaceClamp, make_behaviour
from ssp_gym.envs.bimanual import WORKSPACE1, WORKSPACE2
from ssp_gym.policies import BCConfig, DiffusionPolicy, demonstrations, load_policy, train_bc
from ssp_gym.policies.demos import position_entries
from ssp_gym.policies.training import dp_gripper_entry, train_policy

TASKS = ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")


@pytest.fixture(scope="module")
def two_arm_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Minari root with 3 scripted demonstrations of each two-arm task."""
    root = tmp_path_factory.mktemp("minari2")
    for env_id in TASKS:
        demonstrations(env_id, 3, root=root)
    return root


def _check_acts(policy: object, env_id: str) -> None:
    """Ten steps of ``policy`` in ``env_id``: every action 10-D, finite, inside the box."""
    env = gym.make(env_id)
    if hasattr(policy, "bind"):
        policy.bind(env)
    obs, _ = env.reset(seed=10_000)
    for t in range(10):
        a, _ = policy.predict(obs, episode_start=np.array([t == 0]))
        assert a.shape == (10,) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
        obs, *_ = env.step(a)
    env.close()


@pytest.mark.parametrize("env_id", TASKS)
@pytest.mark.parametrize("algo, steps", [("bc", 30), ("dp", 30), ("dex", 300)])
def test_each_learner_trains_on_the_two_arm_tasks(env_id: str, algo: str, steps: int,
                                                  two_arm_root: Path, tmp_path: Path) -> None:
    res = train_policy(algo, env_id, steps=steps, demos=3, out=tmp_path / algo,
                       demo_root=two_arm_root, eval_every=0, checkpoint_every=0,
                       final_episodes=0, progress=False, resume_every=0, device="cpu")
    loaded = load_policy(tmp_path / algo / "policy.pt")
    if algo == "dp":  # both arms' jaws are confirmed at the state reached
        assert res.policy.gripper_entry == (4, 9) and loaded.gripper_entry == (4, 9)
    _check_acts(loaded, env_id)


def test_bc_learns_the_two_arm_demonstrations(two_arm_root: Path) -> None:
    data = demonstrations("SSP/NeedleRegrasp-v0", 3, root=two_arm_root)
    obs, actions = data.pairs()
    assert obs["observation"].shape[1] == 26 and actions.shape[1] == 10
    pol, losses = train_bc(data, BCConfig(epochs=40, batch_size=64, seed=0), device="cpu")
    assert losses[-1] < 0.3 * losses[0]
    with torch.no_grad():  # the jaws of both arms: the sign of the demonstrated ones
        pred, _ = pol.predict(obs)
    for jaw in (4, 9):
        agree = np.mean(np.sign(pred[:, jaw]) == np.sign(actions[:, jaw]))
        assert agree > 0.95, (jaw, agree)
    _check_acts(pol, "SSP/NeedleRegrasp-v0")


class _TwoJawSampler:
    """Stands in for ``DiffusionPolicy.sample``: chunk ``c`` holds ``0.1 (c + 1)`` in entry 0,
    both jaws open, and from step ``close_at[c]`` on psm2's jaw (entry 9) closed."""

    def __init__(self, pol: DiffusionPolicy, close_at: list[int]) -> None:
        self.pol, self.close_at, self.calls = pol, close_at, 0

    def __call__(self, obs_seq: torch.Tensor, generator: object = None) -> torch.Tensor:
        out = torch.ones(obs_seq.shape[0], self.pol.horizon, self.pol.action_dim)
        for i in range(obs_seq.shape[0]):
            out[i, :, 0] = 0.1 * (self.calls + 1)
            out[i, 1 + self.close_at[min(self.calls, len(self.close_at) - 1)]:, 9] = -1.0
            self.calls += 1
        return out


def _dp(**kwargs: object) -> DiffusionPolicy:
    return DiffusionPolicy(3, 2, -np.ones(5), np.ones(5), -np.ones(10), np.ones(10),
                           down_dims=(8, 16), n_groups=4, step_embed_dim=8, inference_steps=3,
                           **kwargs)


def test_the_second_arms_jaw_change_is_confirmed_too(tmp_path: Path) -> None:
    obs = {"observation": np.zeros(3), "achieved_goal": np.zeros(2),
           "desired_goal": np.zeros(2)}
    # psm1's jaw alone (entry 4): psm2's close, planned 3 steps ahead, runs from the old chunk
    pol = _dp(gripper_entry=4)
    fake = _TwoJawSampler(pol, [3, 8])
    pol.sample = fake  # type: ignore[method-assign]
    jaws = [pol.predict(obs, episode_start=np.array([t == 0]))[0][9] for t in range(6)]
    assert jaws == [1, 1, 1, -1, -1, -1] and fake.calls == 1
    # both jaws: the close triggers a sample at the state reached, which keeps them open
    pol = _dp(gripper_entry=(4, 9))
    fake = _TwoJawSampler(pol, [3, 8])
    pol.sample = fake  # type: ignore[method-assign]
    acts = [pol.predict(obs, episode_start=np.array([t == 0]))[0] for t in range(6)]
    assert [a[9] for a in acts] == [1] * 6 and fake.calls == 2
    np.testing.assert_allclose([a[0] for a in acts], [0.1] * 3 + [0.2] * 3, atol=1e-6)
    loaded = load_policy(pol.save(tmp_path / "dp.pt"), "dp")
    assert loaded.gripper_entry == (4, 9)
    for bad in ((4, 4), (4, 10), (), (4, True)):
        with pytest.raises(ValueError, match="gripper_entry"):
            _dp(gripper_entry=bad)
    assert dp_gripper_entry(1) == 4 and dp_gripper_entry(2) == (4, 9)


def test_workspace_clamp_keeps_each_arm_in_its_own_half() -> None:
    env = gym.make("SSP/BiPegTransfer-v0")
    obs, _ = env.reset(seed=0)
    clamp = WorkspaceClamp(env)
    np.testing.assert_array_equal(clamp.obs_entries, [0, 1, 2, 5, 7, 8, 9, 12])
    np.testing.assert_array_equal(clamp.action_entries, [0, 1, 2, 3, 5, 6, 7, 8])
    np.testing.assert_array_equal(clamp.lo[[1, 5]], [WORKSPACE1[0][1], WORKSPACE2[0][1]])
    step = env.unwrapped.max_position_step
    for _ in range(40):  # both arms pushed towards the other's side, as far as they may go
        a = clamp(obs, np.array([0, -1, 0, 0, 1, 0, 1, 0, 0, 1.0]))
        for arm, (low, high) in enumerate((WORKSPACE1, WORKSPACE2)):
            target = obs["observation"][7 * arm + 1] + step * a[5 * arm + 1]
            assert low[1] - 1e-9 <= target <= high[1] + 1e-9
        obs, *_ = env.step(a)
    o = obs["observation"]
    assert o[1] == pytest.approx(WORKSPACE1[0][1], abs=1e-3)  # psm1 at its half's edge
    assert o[8] == pytest.approx(WORKSPACE2[1][1], abs=1e-3)  # psm2 at its half's edge
    # random behaviour mirrors the entries that would leave an arm's box (both arms)
    random = make_behaviour(env, "random", seed=3)
    assert random._workspace is not None
    np.testing.assert_array_equal(position_entries(env.unwrapped), [[0, 1, 2], [5, 6, 7]])
    env.close()


def test_adversary_drives_both_arms_at_the_zone() -> None:
    from ssp_gym.benchmark.scripted import AdversaryPolicy

    env = gym.make("SSP/NeedleRegrasp-v0", nogo="sphere")
    pol = AdversaryPolicy(env)
    obs, _ = env.reset(seed=0)
    centre = env.unwrapped.zones[0].center
    start = [np.linalg.norm(obs["observation"][o:o + 3] - centre) for o in (0, 7)]
    hit = False
    for _ in range(30):
        obs, _, _, _, info = env.step(pol.predict(obs)[0])
        hit |= bool(info["zone_collision"])
    end = [np.linalg.norm(obs["observation"][o:o + 3] - centre) for o in (0, 7)]
    assert hit and all(e < s for e, s in zip(end, start, strict=True))
    env.close()


def test_recovery_perturbs_every_arm_in_transit(monkeypatch: pytest.MonkeyPatch) -> None:
    """The perturbation of the recovery demonstrations reaches each arm's position entries
    (the env here unfiltered: the safety layer does not cover two arms yet)."""
    import ssp_gym.policies.evaluation as evaluation
    from ssp_gym.policies.demos import recovery_demonstrations

    executed: list[np.ndarray] = []

    class Record(gym.Wrapper):
        def step(self, action):  # type: ignore[no-untyped-def]
            executed.append(np.asarray(action, dtype=np.float64).copy())
            return self.env.step(action)

    monkeypatch.setattr(evaluation, "make_env",
                        lambda env_id, nogo, safety: Record(gym.make(env_id, nogo=nogo)))
    data = recovery_demonstrations("SSP/BiPegTransfer-v0", 2, perturb_steps=25, seed=1)
    labels = np.concatenate([e.actions for e in data.episodes])
    diff = np.abs(np.array(executed) - labels)
    assert diff[:, [0, 1, 2]].max() > 0.05 and diff[:, [5, 6, 7]].max() > 0.05
    assert diff[:, [3, 4, 8, 9]].max() < 1e-6  # yaw and jaws: the expert's own
