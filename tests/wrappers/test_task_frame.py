"""TaskSpaceWrapper in the task frame: demonstrations of other episodes cover a new goal."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym.data import Episode, collect_demonstrations, load_episodes
from ssp_gym.safety import TaskFrameBarrier, TaskSpaceBarrier
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper
from ssp_gym.wrappers.task_space import DEFAULT_DEMOS, default_demonstrations

PICK = "SSP/NeedlePick-v0"
#: Reset seeds of the new episodes (the demonstrations use 0, 1, 2).
NEW = (20_000, 20_001)


@pytest.fixture(scope="module")
def few_demos(tmp_path_factory) -> list[Episode]:
    """Three scripted NeedlePick demonstrations in a private Minari store."""
    root = tmp_path_factory.mktemp("minari")
    ds = collect_demonstrations(PICK, 3, root=root, progress=False)
    return load_episodes(ds.id, root=root)


def joint(demos, frame: str, outer: str = "filter", nogo: str = "sphere") -> gym.Env:
    base = gym.make(PICK, nogo=nogo)
    if outer == "filter":
        return SafetyFilterWrapper(TaskSpaceWrapper(base, demonstrations=demos, frame=frame))
    return TaskSpaceWrapper(SafetyFilterWrapper(base), demonstrations=demos, frame=frame)


def tube_of(env: gym.Env):
    """The behavioural barrier of the stack's QP."""
    return next(b for b in env.get_wrapper_attr("safety_filter").barriers if b.behavioural)


def expert_episode(env: gym.Env, seed: int) -> tuple[bool, bool, list[float], np.ndarray]:
    """Success, any collision, the tube's value after every step and the tool poses."""
    obs, _ = env.reset(seed=seed)
    hit = False
    values, poses = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(100):
            obs, _, _, _, info = env.step(env.unwrapped.oracle_action(obs))
            hit |= info["collision"]
            values.append(float(info["safety"]["barrier_values"][-1]))
            poses.append(obs["observation"][:6].astype(np.float64))
    return bool(info["is_success"]), hit, values, np.array(poses)


def test_task_frame_covers_a_new_goal_where_the_absolute_tube_does_not(few_demos):
    """Three demonstrations, new needle poses and goals: in the task frame the scripted expert
    under the joint QP grasps and delivers, inside the tube at the goal; the same three
    demonstrations in world coordinates leave poses of that route outside their tube, and the
    joint QP holds the expert short of the goal."""
    for seed in NEW:
        ok, hit, values, route = expert_episode(joint(few_demos, "task"), seed)
        assert ok and not hit, seed
        assert min(values[-10:]) >= 0.0  # holding the needle at the goal: inside the tube
        absolute = joint(few_demos, "absolute")
        ok_abs, hit_abs, _, _ = expert_episode(absolute, seed)
        assert not ok_abs and not hit_abs, seed
        assert tube_of(absolute).value(route).min() < 0.0  # the route leaves the world tube


def test_both_stacking_orders_apply_the_same_actions(few_demos):
    """Through the phase change (grasp) the tube's frame is current wherever the wrapper sits:
    both orders apply the same actions."""
    a_env, b_env = joint(few_demos, "task", "filter"), joint(few_demos, "task", "tube")
    oa, _ = a_env.reset(seed=NEW[0])
    ob, _ = b_env.reset(seed=NEW[0])
    phases = set()
    for _ in range(45):
        oa, *_, ia = a_env.step(a_env.unwrapped.oracle_action(oa))
        ob, *_, ib = b_env.step(b_env.unwrapped.oracle_action(ob))
        np.testing.assert_allclose(ia["safety"]["action"], ib["safety"]["action"], atol=1e-9)
        phases.add(int(oa["observation"][14]))
    assert phases == {0, 1}


def test_vector_filter_follows_each_sub_envs_frame_as_the_per_env_stack(few_demos):
    """``VectorSafetyFilter(task_space=...)`` in the task frame: each sub-env's tube follows the
    anchor and phase of its own observation (other needles, other goals, the grasp at other
    steps), and the actions equal two per-env joint stacks' to 1e-6."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    from ssp_gym.wrappers import VectorSafetyFilter

    refs = [joint(few_demos, "task") for _ in NEW]
    vec = VectorSafetyFilter(
        SyncVectorEnv([lambda: gym.make(PICK, nogo="sphere")] * 2,
                      autoreset_mode=AutoresetMode.SAME_STEP),
        task_space={"demonstrations": few_demos})
    obs_r = [r.reset(seed=s)[0] for r, s in zip(refs, NEW)]
    obs_v, _ = vec.reset(seed=list(NEW))
    tubes = [b for b in vec.core.system_barriers(0) + vec.core.system_barriers(1)
             if b.behavioural]
    assert len(tubes) == 2 and tubes[0] is not tubes[1]
    worst, phases = 0.0, set()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(45):
            actions = np.stack([r.unwrapped.oracle_action(o) for r, o in zip(refs, obs_r)])
            out = [r.step(a) for r, a in zip(refs, actions)]
            obs_r = [o[0] for o in out]
            obs_v, *_, info = vec.step(actions)
            ref_actions = np.array([o[4]["safety"]["action"] for o in out])
            worst = max(worst, float(np.abs(np.asarray(info["safety"]["action"])
                                            - ref_actions).max()))
            phases |= {int(p) for p in obs_v["observation"][:, 14]}
    assert worst < 1e-6, worst
    assert phases == {0, 1}  # through the grasp
    assert [t.phase for t in tubes] == [int(p) for p in obs_v["observation"][:, 14]]
    for e in (*refs, vec):
        e.close()


def test_vector_task_frame_needs_in_process_sub_envs(few_demos):
    from ssp_gym.wrappers import VectorSafetyFilter

    class Remote(gym.vector.VectorWrapper):  # hides the sub-envs, as another process would
        @property
        def unwrapped(self):
            return self

        def call(self, name, *args, **kwargs):
            return self.env.call(name, *args, **kwargs)

        def get_attr(self, name):
            return self.env.get_attr(name)

    inner = gym.vector.SyncVectorEnv([lambda: gym.make(PICK, nogo="sphere")])
    with pytest.raises(ValueError, match="in-process sub-env"):
        VectorSafetyFilter(Remote(inner), task_space={"demonstrations": few_demos})
    inner.close()


def test_frame_follows_the_observation_and_refreshes_the_filter(few_demos):
    """The tube's anchor and phase are the last observation's; a new frame at an unchanged
    state is evaluated again (not taken from the filter's evaluation of the old frame)."""
    env = joint(few_demos, "task")
    obs, _ = env.reset(seed=NEW[0])
    layer = env.env
    tube = tube_of(env)
    assert isinstance(tube, TaskFrameBarrier)
    anchor, phase = env.unwrapped.behaviour_frame(obs)
    np.testing.assert_allclose(tube.anchor, anchor)
    assert tube.phase == phase == 0
    filt = env.safety_filter
    s = obs["observation"][:6].astype(np.float64)
    before = filt.barrier_values(s)[-1]
    held = {k: v.copy() for k, v in obs.items()}
    held["observation"][14] = 1.0  # the same state, now in the carry phase
    layer.observe(held)
    assert tube.phase == 1
    after = filt.barrier_values(s)[-1]
    assert after != before and np.isclose(after, tube.value(s))


def test_absolute_frame_is_the_plain_tube(few_demos):
    env = joint(few_demos, "absolute")
    env.reset(seed=NEW[0])
    tube = tube_of(env)
    assert type(tube) is TaskSpaceBarrier
    states = np.concatenate([ep.observations[:, :6] for ep in few_demos])
    np.testing.assert_allclose(tube.states, states)


def test_bad_frames_and_demonstrations_raise(few_demos):
    with pytest.raises(ValueError, match="frame must be one of"):
        TaskSpaceWrapper(gym.make(PICK), frame="world")
    with pytest.raises(ValueError, match="no phases"):  # two arms: no behaviour frame
        TaskSpaceWrapper(gym.make("SSP/NeedleRegrasp-v0"))
    point = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="behaviour_frame"):
        TaskSpaceWrapper(point, demonstrations=np.zeros((3, 4)), dynamics=SingleIntegrator(4),
                         state_fn=lambda o: o, action_indices=[0])
    cases = [
        (np.zeros((5, 6)), "not bare states"),
        ([Episode(ep.observations, ep.actions) for ep in few_demos], "no desired_goals"),
        ([Episode(ep.observations[:6], ep.actions[:5], desired_goals=ep.desired_goals[:6])
          for ep in few_demos], "phase \\['carry'\\]"),
    ]
    for demos, match in cases:
        env = TaskSpaceWrapper(gym.make(PICK), demonstrations=demos)
        with pytest.raises(ValueError, match=match):
            env.reset(seed=0)


def test_goal_dict_batches_are_demonstrations(few_demos):
    """Goal-dict observation batches work as Episodes do."""
    dicts = [ep.goal_observations() for ep in few_demos]
    a = TaskSpaceWrapper(gym.make(PICK), demonstrations=dicts)
    b = TaskSpaceWrapper(gym.make(PICK), demonstrations=few_demos)
    a.reset(seed=NEW[0])
    b.reset(seed=NEW[0])
    np.testing.assert_allclose(tube_of(a).states, tube_of(b).states)


@pytest.mark.slow
def test_default_demonstrations_are_the_papers_hundred_collected_once(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    ds_id = default_demonstrations("SSP/NeedleReach-v0")
    assert ds_id == "ssp/NeedleReach/expert100-v0"
    data = tmp_path / ds_id
    stamp = data.stat().st_mtime_ns
    assert len(load_episodes(ds_id)) == DEFAULT_DEMOS == 100
    assert default_demonstrations("SSP/NeedleReach-v0") == ds_id
    assert data.stat().st_mtime_ns == stamp  # reused, not collected again
    with pytest.raises(ValueError, match="registered id"):
        default_demonstrations(None)
