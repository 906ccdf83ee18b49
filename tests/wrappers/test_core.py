"""The filter core's options (one validated FilterOptions for every shell)."""

from __future__ import annotations

import gymnasium as gym
import pytest
from shells import SHELLS

import ssp_gym  # noqa: F401
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper, VectorSafetyFilter
from ssp_gym.wrappers.options import FilterOptions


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
    ({"action_delay": 4}, ValueError, "action_delay must be in"),
    ({"obs_noise": "1mm"}, TypeError, "obs_noise must be None or a number"),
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
