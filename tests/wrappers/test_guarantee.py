"""The filter checks its assumptions: plant and task of the model, adaptive bounds, zones that
change, "violated" instead of "ok" when unsafe, and the remaining bad inputs."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from point_mass import CENTER, RADIUS, GainPointMass
from shells import SHELLS, Shells

import ssp_gym  # noqa: F401
from ssp_gym.dynamics import pretrained
from ssp_gym.safety import Sphere
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import SafetyFilterWrapper, VectorSafetyFilter
from ssp_gym.wrappers.stats import SAFETY_INFO_KEYS

#: The point-mass filter (exact model, small calibrated bounds, no escape: straight at it).
POINT = dict(dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
             state_fn=lambda o: np.asarray(o), action_indices=[0, 1, 2], gamma=9.0,
             escape_deadlock=False, e_sdot=[0.01] * 3, e_s=[0.0] * 3)


def _point(shell: str, gain: float, n: int = 2, **kw) -> Shells:
    return Shells(shell, lambda: GainPointMass(gain), n, **{**POINT, **kw})


def _run_at_zone(env: Shells, seeds=range(0, 4, 2), steps=40) -> tuple[int, int, list]:
    """Full speed at the sphere; (colliding steps, colliding steps reported "ok", infos)."""
    hits = ok_hits = 0
    infos = []
    for seed in seeds:
        env.reset(seed=seed)
        for _ in range(steps):
            _, step_infos, _ = env.step(np.tile([1.0, 0.0, 0.0], (env.n, 1)))
            for info in step_infos:
                infos.append(info["safety"])
                hits += info["collision"]
                ok_hits += info["collision"] and info["safety"]["status"] == "ok"
    return hits, ok_hits, infos


def _psm(shell: str, n: int = 1, task: str = "SSP/NeedleReach-v0", inner=None,
         **kw) -> Shells:
    env_kwargs = kw.pop("env_kwargs", {"nogo": "sphere"})

    def make():
        env = gym.make(task, **env_kwargs)
        return env if inner is None else inner(env)

    return Shells(shell, make, n, **kw)


@pytest.mark.parametrize("shell", SHELLS)
def test_adaptation_turns_a_faster_plant_into_zero_collisions(shell: str) -> None:
    """The plant moves 1.8x faster than the model; with the bounds fixed the filter collides
    (and says "violated", never "ok"); adapting them (the default) it does not: the bounds grow
    on the first residuals, and the identified gain then replaces the growth (the corrected
    model's residuals are back within the calibrated bound)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        hits, ok_hits, _ = _run_at_zone(_point(shell, 1.8, adapt_bounds=False))
    assert hits > 0 and ok_hits == 0
    env = _point(shell, 1.8)
    hits, ok_hits, infos = _run_at_zone(env)
    assert hits == 0
    assert any(i["bounds_inflated"] for i in infos)
    assert all(env.adapter(i).exceedances > 0 for i in range(env.n))  # each its own
    for ident in [i["identification"] for i in infos[-env.n:]]:  # each sub-env identified
        assert ident["corrected"] and ident["gain_identified"][0]
        np.testing.assert_allclose(ident["gain"][0], 1.8, rtol=0.05)


@pytest.mark.parametrize("shell", SHELLS)
def test_nominal_plant_keeps_the_calibrated_bounds(shell: str) -> None:
    env = _point(shell, 1.0)
    _, _, infos = _run_at_zone(env, seeds=[0], steps=30)
    assert not any(i["bounds_inflated"] for i in infos)
    np.testing.assert_allclose(infos[-1]["e_sdot"], 0.01)


def test_adaptation_and_identification_are_per_sub_env() -> None:
    """Two sub-envs, the second with a plant 1.8x faster than the model: only its bounds grow
    and only its gain is identified (the vector filter adapts and identifies each sub-env as its
    own per-env wrapper would), and the actions equal two per-env wrappers' to 1e-6."""
    env = Shells("vector", lambda: GainPointMass(1.0), 2, **POINT)
    env.unwrapped(1).gain = 1.8
    ref = [Shells("env", lambda g=g: GainPointMass(g), 1, **POINT) for g in (1.0, 1.8)]
    env.reset(seed=0)
    for k, r in enumerate(ref):
        r.reset(seed=k)
    worst, infos = 0.0, []
    for _ in range(30):
        _, step_infos, _ = env.step(np.tile([1.0, 0.0, 0.0], (2, 1)))
        applied = [r.step_one(np.array([1.0, 0.0, 0.0]))[1]["safety"]["action"] for r in ref]
        worst = max(worst, float(np.abs(np.array(applied)
                                        - [i["safety"]["action"] for i in step_infos]).max()))
        infos.append([i["safety"] for i in step_infos])
    assert worst < 1e-6, worst
    inflated = np.array([[i["bounds_inflated"] for i in step] for step in infos])
    assert not inflated[:, 0].any() and inflated[:, 1].any()
    assert env.adapter(0).exceedances == 0 < env.adapter(1).exceedances
    assert not infos[-1][0]["identification"]["corrected"]
    assert infos[-1][1]["identification"]["corrected"]


@pytest.mark.parametrize("shell", SHELLS)
def test_changed_plant_is_refused_or_allowed_with_adaptation(shell: str) -> None:
    faster = {"nogo": "sphere", "max_position_step": 0.01}
    with pytest.raises(ValueError, match=r"max_position_step: model 0.005, env 0.01"):
        _psm(shell, env_kwargs=dict(faster)).reset(seed=0)
    with pytest.warns(RuntimeWarning, match="not fitted on"):
        env = _psm(shell, env_kwargs=dict(faster), adapt_bounds=False,
                   allow_model_mismatch=True)
        env.reset(seed=0)
    assert env.adapter() is not None  # forced on
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
@pytest.mark.parametrize("form", ["object", "numpy", "no_task_recorded"])
def test_another_tasks_model_is_refused_in_every_form(shell: str, form: str) -> None:
    model = pretrained("SSP/NeedlePick-v0", position_only=True)
    if form == "numpy":
        model = model.numpy()
    elif form == "no_task_recorded":
        model.env_id = None
    with pytest.raises(ValueError, match="task"):
        _psm(shell, dynamics=model).reset(seed=0)


@pytest.mark.parametrize("shell", SHELLS)
def test_zone_moved_onto_the_tool_is_reported_not_ok(shell: str) -> None:
    env = _psm(shell)
    obs = env.reset(seed=3)
    tip = obs[0]["observation"][:3]
    env.unwrapped().set_nogo({"type": "sphere", "center": tip.tolist(), "radius": 0.004})
    with pytest.warns(RuntimeWarning, match="inside a no-go zone"):
        _, info = env.step_one(np.zeros(5))
    assert info["collision"] and info["safety"]["status"] == "violated"
    assert info["safety"]["next_min_spatial_barrier"] < 0
    env.unwrapped().set_nogo("sphere")  # back to a zone away from the tool
    _, info = env.step_one(np.zeros(5))
    assert info["safety"]["status"] in ("ok", "fallback", "violated")
    env.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_zone_moved_mid_episode_is_followed_on_the_next_step(shell: str) -> None:
    env = _psm(shell)
    env.reset(seed=0)
    before = env.barriers()
    zone = env.unwrapped().zones[0].to_dict()
    zone["center"] = (np.asarray(zone["center"]) + [0.005, 0.0, 0.0]).tolist()
    env.unwrapped().set_nogo(zone)
    env.step_one(np.zeros(5))
    after = env.barriers()
    assert not any(a is b for a, b in zip(before, after) if hasattr(a, "center"))
    centers = [b.center for b in after if hasattr(b, "center")]
    assert any(np.allclose(c[:2], zone["center"][:2]) for c in centers)
    env.close()


class _ZoneOntoToolInsideStep(gym.Wrapper):
    """After the first step, moves the zone onto the measured tool tip (``set_nogo`` from
    inside the filter's step: the env's own collision check of that step saw the old zone)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.fired = False

    def step(self, action):
        out = self.env.step(action)
        if not self.fired:
            self.fired = True
            tip = out[0]["observation"][:3]
            self.env.unwrapped.set_nogo({"type": "sphere", "center": tip.tolist(),
                                         "radius": 0.004})
        return out


@pytest.mark.parametrize("shell", SHELLS)
def test_zone_changed_during_the_step_is_checked_at_once(shell: str) -> None:
    env = _psm(shell, inner=_ZoneOntoToolInsideStep)
    env.reset(seed=3)
    before = env.barriers()
    with pytest.warns(RuntimeWarning, match="inside a no-go zone"):
        _, info = env.step_one(np.zeros(5))
    assert not info["collision"]  # the env checked the zone it had during the step
    assert info["safety"]["status"] == "violated"
    assert info["safety"]["next_min_spatial_barrier"] < 0
    assert env.barriers()[0] is not before[0]  # the next QP uses the new zone
    env.close()


def test_vector_filter_follows_set_nogo_and_reports_the_same_keys() -> None:
    envs = VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", num_envs=2,
                                           vectorization_mode="sync", nogo="sphere"))
    single = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"))
    try:
        obs, _ = envs.reset(seed=0)
        single.reset(seed=0)
        *_, info = envs.step(np.zeros((2, 5)))
        *_, info1 = single.step(np.zeros(5))
        assert set(info["safety"]) == set(info1["safety"]) == set(SAFETY_INFO_KEYS)
        tip = obs["observation"][1, :3]
        envs.call("set_nogo", {"type": "sphere", "center": tip.tolist(), "radius": 0.004})
        with pytest.warns(RuntimeWarning, match="inside a no-go zone"):
            *_, info = envs.step(np.zeros((2, 5)))
        assert info["safety"]["status"][1] == "violated"
    finally:
        envs.close()
        single.close()


@pytest.mark.parametrize("shell", SHELLS)
def test_remaining_bad_inputs_are_refused(shell: str) -> None:
    for kw, match in [({"action_indices": [0, 0, 1]}, "repeats"),
                      ({"e_sdot": [0.1, 0.1]}, "e_sdot must have 3"),
                      ({"e_s": [0.1, -0.1, 0.1]}, "non-negative")]:
        with pytest.raises(ValueError, match=match):
            _psm(shell, **kw).reset(seed=0)
    with pytest.raises(ValueError, match="curvature"):
        _psm(shell, curvature=float("nan"))
    with pytest.raises(ValueError, match="entries"):  # a 6-D model on a 3-D point mass env
        Shells(shell, lambda: GainPointMass(1.0), dynamics=pretrained("SSP/NeedleReach-v0"),
               barriers=[Sphere(CENTER, RADIUS)]).reset(seed=0)


@pytest.mark.parametrize("shell", SHELLS)
def test_known_mismatch_starts_from_the_models_speed_bound(shell: str) -> None:
    """With allow_model_mismatch the first QP of an episode already covers a plant up to twice
    as strong (it would otherwise enter the zone on the first step): the identification's
    actuator prior, a gain tolerance of 2 in the rows (ssp_gym.wrappers.online)."""
    with pytest.warns(RuntimeWarning, match="not fitted on"):
        env = _psm(shell, env_kwargs={"nogo": "sphere", "max_position_step": 0.01},
                   allow_model_mismatch=True)
        env.reset(seed=0)
    _, info = env.step_one(np.zeros(5))
    assert info["safety"]["gain_max"] == pytest.approx(2.0)
    assert info["safety"]["identification"]["corrected"]
    env.close()
