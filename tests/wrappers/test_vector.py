"""The safety wrappers inside ``gym.make_vec`` and the batched :class:`VectorSafetyFilter`."""

from __future__ import annotations

import warnings
from functools import partial

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the envs)
from ssp_gym import kernels
from ssp_gym.safety import InactiveBarrier, PerSystemBarrier, Sphere
from ssp_gym.wrappers import SafetyFilterWrapper, UncertaintyMonitorWrapper
from ssp_gym.wrappers.vector import VectorSafetyFilter

N = 3
EPISODE = 12  # short episodes so a test sees several autoresets

def _per_env(mode: str, nogo="sphere", n: int = N) -> gym.vector.VectorEnv:
    return gym.make_vec(
        "SSP/NeedleReach-v0", num_envs=n, vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": mode},
        wrappers=[SafetyFilterWrapper], nogo=nogo,
        max_episode_steps=EPISODE,
    )


def _bare(mode: str, nogo="sphere", n: int = N, vectorization: str = "sync"):
    return gym.make_vec(
        "SSP/NeedleReach-v0", num_envs=n, vectorization_mode=vectorization,
        vector_kwargs={"autoreset_mode": mode}, nogo=nogo, max_episode_steps=EPISODE,
    )


def _at_zone(envs: gym.vector.VectorEnv, obs) -> np.ndarray:
    """Full speed straight at each sub-env's first zone centre (the filter must intervene)."""
    zones = envs.get_attr("zones")
    act = np.zeros((envs.num_envs, 5))
    for i, z in enumerate(zones):
        d = z[0].center - obs["observation"][i, :3]
        act[i, :3] = d / (np.abs(d).max() + 1e-12)
    return act


def _applied_per_env(info: dict, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Applied actions of the per-env wrappers and which sub-envs stepped (vector infos)."""
    applied = np.full((n, 5), np.nan)
    stepped = np.zeros(n, dtype=bool)
    if "safety" in info:
        m = info["_safety"]
        applied[m] = info["safety"]["action"][m]
        stepped |= m
    if "final_info" in info:  # SAME_STEP: the last step's info of a finished episode
        m = info["_final_info"]
        applied[m] = info["final_info"]["safety"]["action"][m]
        stepped |= m
    return applied, stepped


@pytest.mark.parametrize("vectorization", ["sync", "async"])
def test_wrappers_inside_make_vec(vectorization):
    envs = gym.make_vec(
        "SSP/NeedleReach-v0", num_envs=2, vectorization_mode=vectorization,
        wrappers=[SafetyFilterWrapper], nogo="sphere", max_episode_steps=4,
    )
    try:
        obs, _ = envs.reset(seed=0)
        seen_episode = False
        for _ in range(6):
            obs, _, term, trunc, info = envs.step(_at_zone(envs, obs))
            if "safety" in info:
                assert info["safety"]["action"].shape == (2, 5)
                assert not np.any(info["collision"])
            seen_episode |= "safety_episode" in info
        assert seen_episode
    finally:
        envs.close()


@pytest.mark.parametrize("vectorization", ["sync", "async"])
def test_monitored_stack_inside_make_vec(vectorization):
    envs = gym.make_vec(
        "SSP/NeedlePick-v0", num_envs=2, vectorization_mode=vectorization,
        wrappers=[UncertaintyMonitorWrapper, SafetyFilterWrapper], nogo="cylinder",
    )
    try:
        envs.reset(seed=0)
        for _ in range(3):
            _, _, _, _, info = envs.step(np.zeros((2, 5)))
        assert info["_uncertainty"].all() and info["uncertainty"]["E_sdot"].shape == (2,)
        assert info["_safety"].all()
    finally:
        envs.close()


@pytest.mark.parametrize("vectorization", ["sync", "async"])
def test_safe_variant_in_make_vec(vectorization):
    envs = gym.make_vec("SSP/SafeNeedleReach-v0", num_envs=2, vectorization_mode=vectorization,
                        nogo="cylinder")
    try:
        envs.reset(seed=0)
        _, _, _, _, info = envs.step(np.zeros((2, 5)))
        assert info["_safety"].all() and info["safety"]["action"].shape == (2, 5)
    finally:
        envs.close()


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_batched_filter_equals_per_env_wrapper(mode):
    ref = _per_env(mode)
    # the default options on both sides: the escape and the bound adaptation per sub-env
    envs = VectorSafetyFilter(_bare(mode))
    assert envs.autoreset_mode.value == mode
    try:
        obs_r, _ = ref.reset(seed=3)
        obs, _ = envs.reset(seed=3)
        worst, interventions, skipped, episodes = 0.0, 0, 0, 0
        for _ in range(3 * EPISODE + 2):
            act = _at_zone(envs, obs)
            obs_r, _, _, _, info_r = ref.step(act)
            obs, _, _, _, info = envs.step(act)
            safety = info["safety"]
            live = safety["status"] != "autoreset"
            applied_r, stepped = _applied_per_env(info_r, N)
            np.testing.assert_array_equal(stepped, live)
            if live.any():
                worst = max(worst, float(np.abs(applied_r[live] - safety["action"][live]).max()))
            interventions += int(safety["intervened"].sum())
            skipped += int((~live).sum())
            assert not np.any(info["collision"][live])
            if "safety_episode" in info:
                ended = info["_safety_episode"]
                episodes += int(ended.sum())
                ep_r = (info_r["final_info"] if mode == "SameStep" else info_r)["safety_episode"]
                np.testing.assert_array_equal(
                    info["safety_episode"]["interventions"][ended], ep_r["interventions"][ended]
                )
        assert worst < 1e-6, worst
        assert interventions > 20  # the test drives at the zone: the filter must act
        assert episodes >= 2 * N
        # NEXT_STEP: the step after each of the first two episodes only resets (13-step cycles)
        assert skipped == (2 * N if mode == "NextStep" else 0)
    finally:
        ref.close()
        envs.close()


def test_batched_filter_async_equals_sync():
    sync = VectorSafetyFilter(_bare("NextStep", nogo="cylinder", n=2))
    asyn = VectorSafetyFilter(_bare("NextStep", nogo="cylinder", n=2, vectorization="async"))
    try:
        obs_s, _ = sync.reset(seed=5)
        obs_a, _ = asyn.reset(seed=5)
        for _ in range(EPISODE + 3):
            act = _at_zone(sync, obs_s)
            obs_s, _, _, _, info_s = sync.step(act)
            obs_a, _, _, _, info_a = asyn.step(act)
            np.testing.assert_allclose(info_a["safety"]["action"], info_s["safety"]["action"],
                                       atol=1e-9)
    finally:
        sync.close()
        asyn.close()


def test_sub_envs_with_different_zone_counts_are_padded():
    two = [{"type": "sphere", "center": [0.0, 0.0, 0.02], "radius": 0.008},
           {"type": "sphere", "center": [0.02, 0.0, 0.02], "radius": 0.006}]
    nogos = ["sphere", two]

    def make(nogo):
        return gym.make("SSP/NeedleReach-v0", nogo=nogo, max_episode_steps=EPISODE)

    # reference: one wrapped env per sub-env, stepped by hand (a vector env cannot stack the
    # per-env infos, whose barrier arrays differ in length)
    ref = [SafetyFilterWrapper(make(nogo)) for nogo in nogos]
    envs = VectorSafetyFilter(gym.vector.SyncVectorEnv([partial(make, nogo) for nogo in nogos]))
    try:
        for i, env in enumerate(ref):
            env.reset(seed=i)  # SyncVectorEnv.reset(seed=0) seeds sub-env i with i
        envs.reset(seed=0)
        counts = [len(e.safety_filter.barriers) for e in ref]
        assert counts[0] < counts[1]
        act = np.tile([0.3, 0.0, -0.5, 0.0, 0.0], (2, 1))
        for _ in range(8):
            applied = [env.step(act[i])[-1]["safety"]["action"] for i, env in enumerate(ref)]
            _, _, _, _, info = envs.step(act)
            np.testing.assert_allclose(info["safety"]["action"], applied, atol=1e-6)
        values = info["safety"]["barrier_values"]
        assert np.isnan(values[0, counts[0]:]).all() and np.isfinite(values[1]).all()
    finally:
        for env in ref:
            env.close()
        envs.close()


def test_disabled_autoreset_rebuilds_on_reset_mask():
    envs = VectorSafetyFilter(_bare("Disabled", n=2))
    try:
        envs.reset(seed=1)
        old = [[r.members[i] for r in envs.safety_filter.single.barriers] for i in range(2)]
        for _ in range(EPISODE):
            _, _, term, trunc, info = envs.step(np.zeros((2, 5)))
        assert np.all(term | trunc) and info["_safety_episode"].all()
        envs.reset(options={"reset_mask": np.array([True, False])})
        new = [[r.members[i] for r in envs.safety_filter.single.barriers] for i in range(2)]
        assert all(a is not b for a, b in zip(old[0], new[0]))  # rebuilt
        assert all(a is b for a, b in zip(old[1], new[1]))  # untouched
        envs.reset(options={"reset_mask": np.array([False, True])})
        _, _, _, _, info = envs.step(np.zeros((2, 5)))
        assert info["safety"]["status"].tolist() == ["ok", "ok"]
    finally:
        envs.close()


def test_bad_actions():
    envs = VectorSafetyFilter(_bare("NextStep", n=2))
    braking = VectorSafetyFilter(_bare("NextStep", n=2), invalid_action="brake")
    try:
        envs.reset(seed=0)
        braking.reset(seed=0)
        nan = np.zeros((2, 5))
        nan[1, 0] = np.nan
        with pytest.raises(ValueError, match="NaN"):
            envs.step(nan)
        with pytest.raises(ValueError, match="shape"):
            envs.step(np.zeros((3, 5)))
        _, _, _, _, info = braking.step(nan)
        assert info["safety"]["fallback"].tolist() == [None, "invalid_action"]
        assert info["safety"]["intervened"].tolist() == [False, True]
        np.testing.assert_array_equal(info["safety"]["action"][1, :4], 0.0)
    finally:
        envs.close()
        braking.close()


def test_step_before_reset_and_zone_free_sub_envs():
    """Without zones the sub-envs' workspace walls are filtered; an env that publishes nothing
    and gets no barriers is refused."""
    bare = _bare("NextStep", nogo=None, n=2)
    try:
        envs = VectorSafetyFilter(bare)
        with pytest.raises(RuntimeError, match="reset"):
            envs.step(np.zeros((2, 5)))
        envs.reset(seed=0)
        assert len(envs.safety_filter.single.barriers) == 6  # the six walls
        down = np.tile([0.0, 0.0, -1.0, 0.0, 0.0], (2, 1))
        intervened = np.zeros(2, dtype=bool)
        for _ in range(30):
            obs, *_, info = envs.step(down)
            assert np.all(obs["observation"][:, 2] >= -1e-4)  # held above the box's floor
            intervened |= info["safety"]["intervened"]
        assert intervened.all()
    finally:
        bare.close()
    with pytest.raises(ValueError, match="something to enforce"):
        VectorSafetyFilter(gym.vector.SyncVectorEnv([PointMass3D]),
                           dynamics=__import__("ssp_gym.safety.systems").safety.systems
                           .SingleIntegrator(3), state_fn=lambda o: o, action_indices=[0, 1, 2])


class PointMass3D(gym.Env):
    """``xdot = a`` in 3-D (not an SSP env: no zones attribute, no spec); a collision is any
    of 20 substeps inside the sphere."""

    center = np.array([0.5, 0.0, 0.0])
    radius = 0.2

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-10, 10, (3,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)
        self.control_dt = 0.1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x = self.np_random.uniform(-0.05, 0.05, 3)
        return self.x.copy(), {}

    def step(self, action):
        a = np.clip(action, -1, 1)
        collision = False
        for _ in range(20):
            self.x = self.x + self.control_dt / 20 * a
            collision |= bool(np.linalg.norm(self.x - self.center) < self.radius)
        return self.x.copy(), 0.0, False, False, {"collision": collision}


def test_batched_filter_on_an_env_that_is_not_ours_async():
    from ssp_gym.safety.systems import SingleIntegrator

    kw = dict(dynamics=SingleIntegrator(3), barriers=[Sphere(PointMass3D.center,
                                                             PointMass3D.radius)],
              state_fn=lambda o: np.asarray(o), action_indices=[0, 1, 2], gamma=5.0)
    ref = [SafetyFilterWrapper(PointMass3D(), **kw) for _ in range(2)]
    envs = VectorSafetyFilter(gym.vector.AsyncVectorEnv([PointMass3D, PointMass3D]), **kw)
    try:
        obs, _ = envs.reset(seed=0)
        for i, env in enumerate(ref):
            env.reset(seed=i)
        act = np.tile([1.0, 0.0, 0.0], (2, 1))  # straight at the sphere
        for _ in range(30):
            obs, _, _, _, info = envs.step(act)
            applied = [env.step(act[i])[-1]["safety"]["action"] for i, env in enumerate(ref)]
            np.testing.assert_allclose(info["safety"]["action"], applied, atol=1e-6)
            assert not np.any(info["collision"])
        assert np.all(np.linalg.norm(obs - PointMass3D.center, axis=1) >= PointMass3D.radius)
    finally:
        envs.close()


def test_per_system_barrier_rows():
    bar = PerSystemBarrier([Sphere([0, 0, 0], 0.1), InactiveBarrier((0, 1, 2))])
    s = np.array([[0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    v, g, h = bar.evaluate(s)
    np.testing.assert_allclose(v, [0.03, 1.0])
    np.testing.assert_allclose(g, [[0.4, 0, 0], [0, 0, 0]])
    np.testing.assert_allclose(h[1], 0.0)
    with pytest.raises(ValueError, match="batch"):
        bar.evaluate(s[:1])
    with pytest.raises(ValueError, match="state"):
        bar.set(0, Sphere([0, 0], 0.1, state_indices=(0, 1)))


def test_per_system_barrier_groups_are_exact():
    from ssp_gym.safety import Box, Cylinder

    cyl = Cylinder([0.0, 0.0, 0.0], [0, 0, 1], 0.01, 0.04)
    members = [
        Sphere([0.0, 0.0, 0.0], 0.01), cyl, Sphere([0.01, 0.0, 0.0], 0.02),
        Cylinder([0.0, 0.0, 0.0], [0, 0, 1], 0.01, 0.04),  # equal to cyl: grouped with it
        Cylinder([0.01, 0.0, 0.0], [1, 0, 0], 0.005, 0.02), Box([0, 0, 0], [0.01, 0.01, 0.01]),
    ]
    bar = PerSystemBarrier(members)
    kinds = sorted(kind for kind, _, _ in bar._group())
    # the lone cylinder goes to the compiled kernel where numba is on, the box member by member
    assert kinds == (["kernel", "point", "same", "sphere"] if kernels.JIT_ENABLED
                     else ["point", "same", "sphere"])
    s = np.random.default_rng(0).uniform(-0.03, 0.03, (len(members), 3))
    v, g, h = bar.evaluate(s)
    for i, m in enumerate(members):
        vi, gi, hi = m.evaluate(s[i : i + 1])
        np.testing.assert_allclose(v[i], vi[0], atol=1e-12)
        np.testing.assert_allclose(g[i], gi[0], atol=1e-12)
        np.testing.assert_allclose(h[i], hi[0], atol=1e-9)
    bar.set(1, Sphere([0.0, 0.0, 0.01], 0.01))  # regrouped on change
    np.testing.assert_allclose(bar.value(s)[1], members[0].value(s[1] - [0, 0, 0.01]))


def test_per_system_barrier_reuses_the_last_batch(monkeypatch):
    """The vector filter evaluates each state twice (the status after a step, the next step's
    rows): the second call returns the first's numbers, read-only, without computing again;
    another state or a replaced member computes afresh."""
    bar = PerSystemBarrier([Sphere([0, 0, 0], 0.1), Sphere([1, 0, 0], 0.2)])
    computed = []
    real = PerSystemBarrier._compute_all

    def counting(self, x):
        computed.append(x.copy())
        return real(self, x)

    monkeypatch.setattr(PerSystemBarrier, "_compute_all", counting)
    s = np.array([[0.2, 0.0, 0.0], [1.0, 0.3, 0.0]])
    v1 = bar.value(s)
    v2, g2, h2 = bar.evaluate(s)
    assert len(computed) == 1
    np.testing.assert_allclose(v1, [0.03, 0.05])
    np.testing.assert_array_equal(v1, v2)
    np.testing.assert_allclose(g2, [[0.4, 0, 0], [0, 0.6, 0]])
    cached = bar.local_all(s)
    assert all(not a.flags.writeable for a in cached)
    with pytest.raises(ValueError):
        cached[0][0] = 1.0  # a caller cannot change the kept numbers
    bar.value(s + 1e-9)
    assert len(computed) == 2
    bar.set(0, Sphere([0, 0, 0], 0.15))
    np.testing.assert_allclose(bar.value(s + 1e-9)[0], (0.2 + 1e-9) ** 2 + 2e-18 - 0.15**2)
    assert len(computed) == 3


def _expert_states(task: str, episodes: int = 2, steps: int = 40) -> np.ndarray:
    """Full-pose states of the scripted expert without zones (demonstrations for the
    behavioural row)."""
    env = gym.make(task)
    out = []
    for seed in range(episodes):
        obs, _ = env.reset(seed=1000 + seed)
        for _ in range(steps):
            out.append(obs["observation"][:6].copy())
            obs, *_ = env.step(env.unwrapped.oracle_action(obs))
    env.close()
    return np.array(out)


def test_vector_equals_per_env_with_escape_adaptation_and_behavioural_rows():
    """Two sub-envs, the second with an actuator 1.5x stronger than the model, under the joint
    spatial + behavioural QP with the deadlock escape and the bound adaptation on (the
    defaults): the vector filter (``task_space=``) applies what two per-env stacks
    ``SafetyFilterWrapper(TaskSpaceWrapper(env))`` apply, to 1e-6, and each feature acted."""
    from ssp_gym.benchmark.stress.faults import ActionGainWrapper
    from ssp_gym.wrappers import TaskSpaceWrapper

    task = "SSP/NeedleReach-v0"
    ts = dict(demonstrations=_expert_states(task), radius=2.0, frame="absolute")

    def make(gain: float):
        return lambda: ActionGainWrapper(gym.make(task, nogo="cylinder"), gain=gain)

    gains = (1.0, 1.5)
    ref = [SafetyFilterWrapper(TaskSpaceWrapper(make(k)(), **ts)) for k in gains]
    envs = VectorSafetyFilter(
        gym.vector.SyncVectorEnv([make(k) for k in gains],
                                 autoreset_mode=gym.vector.AutoresetMode.SAME_STEP),
        task_space=ts)
    try:
        obs, _ = envs.reset(seed=7)
        for i, env in enumerate(ref):
            env.reset(seed=7 + i)
        worst, seen = 0.0, {"escape": np.zeros(2), "inflated": np.zeros(2), "acted": np.zeros(2)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            for _ in range(40):
                act = _at_zone(envs, obs)
                obs, _, _, _, info = envs.step(act)
                applied = [env.step(act[i])[-1]["safety"]["action"] for i, env in enumerate(ref)]
                safety = info["safety"]
                worst = max(worst, float(np.abs(safety["action"] - np.array(applied)).max()))
                seen["escape"] += safety["deadlock_escape"]
                seen["inflated"] += safety["bounds_inflated"]
                seen["acted"] += safety["intervened"]
                assert safety["slack"].shape == (2, 1)  # the behavioural row is in the QP
                assert not np.any(info["collision"])
        assert worst < 1e-6, worst
        assert seen["escape"].sum() > 0 and np.all(seen["acted"] > 0)
        assert seen["inflated"][1] > 0  # the stronger actuator was adapted to
    finally:
        for env in ref:
            env.close()
        envs.close()
