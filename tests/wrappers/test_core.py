"""The filter core's options and hooks, through both shells."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from point_mass import CENTER, RADIUS, GainPointMass
from shells import SHELLS, Shells, cores

import ssp_gym  # noqa: F401
from ssp_gym.safety import Sphere
from ssp_gym.safety.systems import SingleIntegrator
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper, VectorSafetyFilter
from ssp_gym.wrappers.options import FilterOptions

POINT = dict(dynamics=SingleIntegrator(3), barriers=[Sphere(CENTER, RADIUS)],
             state_fn=lambda o: np.asarray(o), action_indices=[0, 1, 2], gamma=9.0,
             escape_deadlock=False, e_sdot=[0.01] * 3, e_s=[0.0] * 3)


@pytest.mark.parametrize("kw, error, match", [
    ({"robust": "no"}, TypeError, "robust must be a bool"),
    ({"curvature": "x"}, TypeError, "curvature must be a real number, got 'x'"),
    ({"gamma": -1.0}, ValueError, r"gamma must be in \(0, inf\)"),
    ({"margin": float("inf")}, ValueError, "margin must be a finite number"),
    ({"action_indices": [0.0, 1.5]}, TypeError, "action_indices must hold integer indices"),
    ({"e_sdot": [0.1, -0.1, 0.1]}, ValueError, "non-negative"),
    ({"sampled_data": "convx"}, ValueError, "did you mean 'convex'"),
    ({"invalid_action": "stop"}, ValueError, "invalid_action must be one of"),
    ({"barriers": [1.0]}, TypeError, "barriers must hold ssp_gym.safety barriers"),
    ({"state_fn": 3}, TypeError, "state_fn must be a callable"),
    ({"gama": 8.0}, TypeError, "unexpected keyword argument 'gama' .did you mean 'gamma'"),
    ({"options": 3}, TypeError, "options must be a FilterOptions"),
])
@pytest.mark.parametrize("shell", SHELLS)
def test_bad_options_fail_in_one_line(shell, kw, error, match) -> None:
    with pytest.raises(error, match=match) as exc:
        if shell == "env":
            SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), **kw)
        else:
            VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", num_envs=1,
                                            vectorization_mode="sync"), **kw)
    assert "\n" not in str(exc.value)


def test_vector_and_task_space_refuse_what_they_do_not_take() -> None:
    with pytest.raises(ValueError, match="backend must be one of"):
        VectorSafetyFilter(gym.make_vec("SSP/NeedleReach-v0", num_envs=1,
                                        vectorization_mode="sync"), backend="threads")
    with pytest.raises(TypeError, match="no spatial rows"):
        TaskSpaceWrapper(gym.make("SSP/NeedleReach-v0"), margin=0.002)
    with pytest.raises(TypeError, match="did you mean 'radius'"):
        TaskSpaceWrapper(gym.make("SSP/NeedleReach-v0"), radios=1.0)


def test_options_object_keywords_and_spec_agree() -> None:
    """``options=`` and keyword overrides build one validated object; the spec records it and
    ``gym.make(env.spec)`` rebuilds the same options."""
    base = FilterOptions(gamma=8.0, adapt_bounds=False)
    env = SafetyFilterWrapper(gym.make("SSP/NeedleReach-v0", nogo="sphere"), options=base,
                              margin=0.002)
    assert env.options == base.replace(margin=0.002)
    assert (env.gamma, env.margin, env.adapt_bounds) == (8.0, 0.002, False)
    with pytest.raises(AttributeError):
        env.no_such_option  # noqa: B018
    kwargs = env.spec.additional_wrappers[-1].kwargs
    assert kwargs["gamma"] == 8.0 and kwargs["margin"] == 0.002 and not kwargs["adapt_bounds"]
    rebuilt = gym.make(env.spec)
    assert rebuilt.options == env.options
    for e in (env, rebuilt):
        e.close()


class GainCorrection:
    """A model correction that knows the actuator gain (what an identifier would supply)."""

    def __init__(self, gain: float) -> None:
        self.gain = gain
        self.updates = 0

    def reset(self, system, measured) -> None:
        pass

    def correct(self, system, s, f, g, df, dg):
        return f, self.gain * g, df, None if dg is None else self.gain * dg

    def update(self, system, s0, f, g, applied, s1) -> None:
        self.updates += 1
        np.testing.assert_allclose((s1 - s0) / 0.1, f + g @ applied, atol=1e-9)  # exact now

    def info(self, system) -> dict:
        return {"gain_correction": self.gain}  # a hook's own info["safety"] entry


def _at_sphere(env: Shells, seeds=(0, 2), steps=40) -> tuple[int, int, int]:
    """Full speed at the sphere: (colliding steps, steps with inflated bounds, interventions)."""
    hits = inflated = acted = 0
    for seed in seeds:
        env.reset(seed=seed)
        for _ in range(steps):
            _, infos, _ = env.step(np.tile([1.0, 0.0, 0.0], (env.n, 1)))
            for info in infos:
                hits += info["collision"]
                inflated += info["safety"]["bounds_inflated"]
                acted += info["safety"]["intervened"]
    return hits, inflated, acted


@pytest.mark.parametrize("shell", SHELLS)
def test_model_correction_replaces_bound_inflation(shell: str) -> None:
    """A plant 1.8x stronger than the model (which collides with fixed bounds,
    ``test_guarantee``): with the gain corrected before the rows are built, fixed bounds
    suffice; with the adaptation on, the residuals vanish and the bounds stay calibrated."""
    for adapt in (False, True):
        env = Shells(shell, lambda: GainPointMass(1.8), 2, **POINT, adapt_bounds=adapt)
        correction = GainCorrection(1.8)
        env.reset(seed=0)
        for core in cores(env):
            core.correction = correction  # plugged in between episodes
        hits, inflated, acted = _at_sphere(env)
        assert hits == 0 and inflated == 0 and acted > 0
        assert correction.updates == 2 * 2 * 40
        if adapt:
            assert all(env.adapter(i).exceedances == 0 for i in range(2))
        env.close()


class OffsetEstimator:
    """A state estimator whose QP state is the measurement with an extra state bound."""

    def __init__(self, extra: float) -> None:
        self.extra = extra
        self.seen: list[tuple[int, np.ndarray]] = []

    def reset(self, system, measured) -> None:
        self.seen.clear()

    def update(self, system, measured, applied) -> None:
        self.seen.append((system, np.array(applied)))

    def qp_state(self, system, measured, history):
        return measured, np.full(3, self.extra)

    def info(self, system) -> dict:
        return {"estimate_extra": self.extra}


@pytest.mark.parametrize("shell", SHELLS)
def test_state_estimator_sets_the_qp_state_and_its_bound(shell: str) -> None:
    env = Shells(shell, lambda: GainPointMass(1.0), 1, **POINT)
    estimator = OffsetEstimator(0.02)
    env.reset(seed=0)
    (core,) = cores(env)
    core.estimator = estimator
    env.reset(seed=0)
    applied, acted = [], 0
    for _ in range(30):
        _, info = env.step_one(np.array([1.0, 0.0, 0.0]))
        applied.append(info["safety"]["action"])
        np.testing.assert_allclose(info["safety"]["e_s"], 0.02)  # calibrated 0 + the extra
        assert info["safety"]["estimate_extra"] == 0.02
        assert not info["collision"]
        acted += info["safety"]["intervened"]
    assert acted > 0
    # each system's applied model actions: the estimator saw them, the core keeps the last ones
    np.testing.assert_allclose([a for _, a in estimator.seen], applied)
    np.testing.assert_allclose(core.applied_history(0), applied[-len(core.applied_history(0)):])
    env.close()
