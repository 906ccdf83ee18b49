"""Shipped pretrained models and the data pipeline on the real PSM environments."""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.dynamics import ControlAffineODE, pretrained
from ssp_gym.dynamics.pretrained_models import PRETRAINED_DIR, pretrained_path

TASKS = ["SSP/NeedleReach-v0", "SSP/NeedlePick-v0", "SSP/GauzeRetrieve-v0",
         "SSP/PegTransfer-v0", "SSP/PathFollow-v0"]


def _make(env_id: str):
    gym = pytest.importorskip("gymnasium")
    try:
        return gym.make(env_id)
    except Exception as exc:  # the PSM envs need pybullet
        pytest.skip(f"{env_id} unavailable: {exc}")


def test_unknown_pretrained_id_says_what_to_do():
    with pytest.raises(ValueError, match="make-pretrained"):
        pretrained("SSP/NoSuchTask-v0")


@pytest.mark.parametrize("env_id", TASKS)
@pytest.mark.parametrize("position_only", [False, True])
def test_shipped_models_load_and_fit_their_env(env_id, position_only):
    path = pretrained_path(env_id, position_only)
    if not path.is_file():
        pytest.skip(f"{path.name} not shipped (run ssp-gym make-pretrained)")
    model = pretrained(env_id, position_only=position_only)
    assert isinstance(model, ControlAffineODE) and model.env_id == env_id
    assert model.n_state == (3 if position_only else 6)
    assert model.bounds is not None and np.all(model.bounds.e_s > 0)
    assert path.stat().st_size < 100_000
    assert path.parent == PRETRAINED_DIR
    b = model.bounds
    assert b.method == "conformal" and b.level == 0.995 and b.n_cal >= 3 * 199
    assert set(model.info["coverage_fresh"]) >= {"expert", "noisy-expert", "random", "adversary"}
    # simultaneous: 0.95 for every source's bounds of this model at once (Bonferroni)
    n_src = len(model.info["data"]["calibration_sources"])
    assert b.confidence == 0.95 and b.family == n_src * (2 * model.n_state + 2)
    assert b.n_episodes is not None and b.n_episodes >= 3 * 1000
    # and no fresh source inside the bounds' domain is significantly below the level with all
    # of the model's statements tested together
    from ssp_gym.dynamics.coverage_stats import Coverage, holm_below_level

    fresh = {k: Coverage.from_dict(v) for k, v in model.info["coverage_fresh"].items()
             if k != "random-walls"}
    assert holm_below_level(fresh, 0.995) == {k: [] for k in fresh}
    env = _make(env_id)
    model.check_compatible(env)
    assert model.plant == env.unwrapped.plant_config()
    obs, _ = env.reset(seed=0)
    s = model.select_state(obs)
    f, g, df, dg = model.numpy().fg_jacobian(s)
    assert np.all(np.isfinite(f)) and g.shape == (model.n_state, model.n_action)
    env.close()


def test_collect_two_episodes_from_a_psm_env(tmp_path):
    env = _make("SSP/NeedleReach-v0")
    from ssp_gym.data import collect_demonstrations, load_transitions

    ds = collect_demonstrations(env, 2, max_steps=10, root=tmp_path, progress=False)
    assert ds.total_episodes == 2 and ds.total_steps == 20
    d_obs = env.observation_space["observation"].shape[0]
    ep = ds[0]
    assert ep.observations["observation"].shape == (11, d_obs)
    assert ep.actions.shape == (10, 5)
    tr = load_transitions(ds, (0, 1, 2, 3, 4, 5), (0, 1, 2, 3))
    assert tr.states.shape == (20, 6) and tr.actions.shape == (20, 4)
    env.close()
