"""The model's domain and what the filter lets the robot reach: the yaw clip's rows
(:func:`ssp_gym.wrappers.zones.domain_barriers`) keep a filter whose model predicts the yaw off
the env's yaw clip, so its bounds hold there; the spatial filter (position-only model) keeps
its rows as they were."""

from __future__ import annotations

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401
from ssp_gym.benchmark.grid.filtered_coverage import clip_kinds, filter_coverage
from ssp_gym.data.episodes import Episode
from ssp_gym.envs.psm_env import YAW_LIMIT
from ssp_gym.safety import HalfSpace, SafetyEnv, YawLimitedEnv
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper
from ssp_gym.wrappers.plant import resolve_plant
from ssp_gym.wrappers.spatial_rows import spatial_barriers
from ssp_gym.wrappers.zones import domain_barriers, yaw_barriers

TASK = "SSP/NeedleReach-v0"
#: A tube so wide that only the yaw rows can hold the yaw (the tube alone keeps it near the
#: demonstrations' yaws, which would hide what the rows do).
WIDE_TUBE = 1e3


def _joint(task: str = TASK, nogo: str | None = None, **task_space) -> gym.Env:
    return SafetyFilterWrapper(TaskSpaceWrapper(gym.make(task, nogo=nogo), radius=WIDE_TUBE,
                                                **task_space))


def _yaw_pusher(obs: dict, t: int) -> np.ndarray:
    """Full yaw one way, and a slow circle in the plane (the tool keeps moving)."""
    return np.array([0.6 * math.cos(0.3 * t), 0.6 * math.sin(0.3 * t), 0.0, 1.0, 1.0])


def _rollout(env: gym.Env, steps: int, seed: int = 3) -> tuple[Episode, list[dict]]:
    obs, _ = env.reset(seed=seed)
    observations, actions, infos = [obs["observation"]], [], []
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a "violated" step would warn
        for t in range(steps):
            obs, *_, info = env.step(_yaw_pusher(obs, t))
            observations.append(obs["observation"])
            actions.append(info["safety"]["action"])
            infos.append(info)
    return Episode(np.array(observations), np.array(actions)), infos


def test_psm_envs_publish_their_yaw_clip() -> None:
    u = gym.make(TASK).unwrapped
    assert isinstance(u, YawLimitedEnv) and isinstance(u, SafetyEnv)
    assert u.yaw_limit == pytest.approx(YAW_LIMIT)
    assert 0 < u.max_yaw_step < u.yaw_limit


def test_domain_barriers_follow_the_models_state_layout() -> None:
    u = gym.make(TASK).unwrapped
    band = u.yaw_limit - u.max_yaw_step
    assert domain_barriers(u, (0, 1, 2)) == []  # the position-only model predicts no yaw
    assert domain_barriers(u, None) == []  # a model that does not say what its state is
    assert domain_barriers(None, tuple(range(6))) == []
    assert domain_barriers(object(), tuple(range(6))) == []  # an env without a yaw clip
    for layout, index in ((tuple(range(6)), 5), ((0, 1, 2, 5), 3)):
        rows = domain_barriers(u, layout)
        assert len(rows) == 2 and all(isinstance(r, HalfSpace) for r in rows)
        assert all(r.state_indices == (index,) for r in rows)
        s = np.zeros(len(layout))
        for yaw, inside in ((0.0, True), (band - 1e-9, True), (band + 1e-6, False),
                            (-band - 1e-6, False)):
            s[index] = yaw
            assert (min(float(r.value(s)) for r in rows) >= 0) == inside, yaw


def test_yaw_barriers_refuse_a_step_that_leaves_no_room() -> None:
    with pytest.raises(ValueError, match="not below yaw_limit"):
        yaw_barriers(math.radians(90), math.radians(90), 5)
    with pytest.raises(ValueError, match="positive"):
        yaw_barriers(math.nan, 0.1, 5)
    with pytest.raises(ValueError, match="yaw_index"):
        yaw_barriers(1.5, 0.1, -1)


def test_plant_state_layout_only_from_the_models_own_selection() -> None:
    env = gym.make(TASK)
    common = dict(env_id=TASK, observation_space=env.observation_space,
                  action_space=env.action_space, control_dt=0.1)
    assert resolve_plant(kind="position", **common).state_layout == (0, 1, 2)
    assert resolve_plant(kind="joint", **common).state_layout == tuple(range(6))
    own = resolve_plant(kind="full", state_fn=lambda o: o["observation"][:6], **common)
    assert own.state_layout is None  # the user's reader: no row is tied to an entry


def test_joint_group_takes_its_model_pair() -> None:
    from ssp_gym.dynamics import pretrained

    env = gym.make(TASK)
    common = dict(env_id=TASK, observation_space=env.observation_space,
                  action_space=env.action_space, control_dt=0.1)
    default = resolve_plant(kind="joint", **common)
    pair = resolve_plant(kind="joint", dynamics=(pretrained(TASK), pretrained(TASK, True)),
                         **common)
    s = np.array([0.01, -0.02, 0.03, 0.0, 0.0, 0.4])
    for a, b in zip(default.model.fg(s), pair.model.fg(s)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(default.e_sdot, pair.e_sdot)
    with pytest.raises(ValueError, match="one model"):
        resolve_plant(kind="position", dynamics=(pretrained(TASK), pretrained(TASK, True)),
                      **common)


def test_yaw_rows_keep_a_full_yaw_policy_off_the_clip() -> None:
    env = _joint()
    episode, infos = _rollout(env, 30)
    u = env.unwrapped
    assert sum(len(b.state_indices) == 1 for b in env.safety_filter.barriers) == 2
    yaw = episode.observations[:, 5]
    assert yaw.max() > u.yaw_limit - 2 * u.max_yaw_step  # it did push as far as allowed
    assert yaw.max() <= u.yaw_limit - u.max_yaw_step + 1e-3
    assert not np.any(clip_kinds(u, [episode]) == "yaw")  # no target was clipped
    assert all(i["safety"]["status"] == "ok" for i in infos)
    # the same agent without the rows presses on the clip
    bare, _ = _rollout(_joint(domain_rows=False), 30)
    assert np.sum(clip_kinds(u, [bare]) == "yaw") >= 10


def test_model_error_stays_within_the_bounds_on_a_filtered_yaw_pushing_rollout() -> None:
    """Every transition of a short filtered rollout of an agent that pushes the yaw lies inside
    the joint filter's bounds (the position-only model's x, y, z, the full-pose model's angles);
    without the rows the yaw's misses at the clip show the test can fail."""
    episode, _ = _rollout(_joint(), 30)
    cov = filter_coverage(TASK, [episode], "joint")
    assert cov.sdot_dims == (1.0,) * 6 and cov.s_dims == (1.0,) * 6
    bare, _ = _rollout(_joint(domain_rows=False), 30)
    cov = filter_coverage(TASK, [bare], "joint")
    assert cov.sdot_dims[5] < 0.9 and cov.s_dims[5] < 0.9


@pytest.mark.parametrize("shape", [None, "sphere", "cylinder"])
def test_spatial_filter_rows_unchanged(shape: str | None) -> None:
    """The spatial filter (position-only model) gets no yaw rows: its rows are exactly the
    zones' and the walls' that :func:`spatial_barriers` builds, as before."""
    env = SafetyFilterWrapper(gym.make(TASK, nogo=shape))
    env.reset(seed=0)
    u = env.unwrapped
    zones = u.zone_specs()
    expected = spatial_barriers(zones, geometry=u.tool_point_geometry(),
                                workspace=(u.workspace_low, u.workspace_high), margin=0.001)
    got = env.safety_filter.barriers
    assert [repr(b) for b in got] == [repr(b) for b in expected]
    assert all(b.state_indices == (0, 1, 2) for b in got)
    joint = SafetyFilterWrapper(TaskSpaceWrapper(gym.make(TASK, nogo=shape)))
    joint.reset(seed=0)
    assert len(joint.safety_filter.barriers) == len(got) + 1 + 2  # the tube and the yaw rows


@pytest.mark.parametrize("domain_rows", [True, False])
def test_vector_filter_keeps_the_same_yaw_rows(domain_rows: bool) -> None:
    """``VectorSafetyFilter(task_space=...)`` adds the yaw rows ``TaskSpaceWrapper`` adds (or,
    with ``domain_rows=False``, neither does): a full-yaw agent gets the per-env stacks'
    actions to 1e-6, and the yaw stays off the clip only with the rows."""
    from ssp_gym.wrappers import VectorSafetyFilter

    ref = [_joint(domain_rows=domain_rows) for _ in range(2)]
    envs = VectorSafetyFilter(
        gym.vector.SyncVectorEnv([lambda: gym.make(TASK)] * 2,
                                 autoreset_mode=gym.vector.AutoresetMode.SAME_STEP),
        task_space={"radius": WIDE_TUBE, "domain_rows": domain_rows})
    try:
        obs, _ = envs.reset(seed=3)
        for i, env in enumerate(ref):
            env.reset(seed=3 + i)
        worst, yaw = 0.0, []
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for t in range(30):
                act = np.stack([_yaw_pusher(obs, t)] * 2)
                obs, *_, info = envs.step(act)
                applied = [env.step(act[i])[-1]["safety"]["action"] for i, env in enumerate(ref)]
                worst = max(worst, float(np.abs(info["safety"]["action"] - applied).max()))
                yaw.append(obs["observation"][:, 5])
        u = ref[0].unwrapped
        assert worst < 1e-6, worst
        band = u.yaw_limit - u.max_yaw_step + 1e-3
        assert (np.max(yaw) <= band) == domain_rows
    finally:
        for env in ref:
            env.close()
        envs.close()


def test_task_spec_domain_rows_option() -> None:
    from ssp_gym.wrappers.task_spec import TaskSpec

    assert TaskSpec.of({"domain_rows": False}).domain_rows is False
    with pytest.raises((TypeError, ValueError), match="domain_rows"):
        TaskSpec(domain_rows="yes")
    with pytest.raises(ValueError, match="differently"):
        TaskSpec.yaw_clip_of([(1.5, 0.1), (1.5, 0.2)])
    assert TaskSpec.yaw_clip_of([]) is None
