"""Split-conformal error bounds: the quantile rule, its coverage, ErrorBounds' records."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from ssp_gym.data import Episode, Transitions
from ssp_gym.dynamics import (
    ControlAffineODE,
    ErrorBounds,
    TrainConfig,
    calibrate_bounds,
    conformal_quantile,
    coverage,
    train_dynamics,
)
from ssp_gym.dynamics.conformal import conformal_rank, min_calibration_size
from ssp_gym.dynamics.synthetic import generate_synthetic_episodes


def test_quantile_is_the_ceil_n_plus_1_level_th_smallest():
    rng = np.random.default_rng(0)
    scores = rng.permutation(np.arange(1.0, 200.0))  # 1..199 shuffled
    assert conformal_rank(199, 0.995) == 199
    assert conformal_quantile(scores, 0.995) == 199.0
    assert conformal_quantile(scores, 0.9) == 180.0  # ceil(200 * 0.9) = 180
    assert conformal_quantile(scores, 0.5) == 100.0
    # exact ranks where (n + 1) * level is an integer up to rounding (999 * 0.9 = 899.1 -> 900)
    assert conformal_rank(9, 0.9) == 9 and conformal_rank(999, 0.9) == 900
    # per column of a 2-D array
    two = np.stack([scores, 10 * scores[::-1]], axis=1)
    np.testing.assert_array_equal(conformal_quantile(two, 0.9), [180.0, 1800.0])


def test_too_few_calibration_points_are_refused():
    assert min_calibration_size(0.995) == 199 and min_calibration_size(0.9) == 9
    conformal_quantile(np.ones(199), 0.995)
    with pytest.raises(ValueError, match="need at least 199"):
        conformal_quantile(np.ones(198), 0.995)
    with pytest.raises(ValueError, match="level"):
        conformal_quantile(np.ones(10), 1.0)
    with pytest.raises(ValueError, match="NaN"):
        conformal_quantile(np.array([1.0, np.nan]), 0.5)


def test_marginal_coverage_on_iid_scores_is_at_the_level():
    # the guarantee is about the average over calibration draws: E[coverage] = k / (n + 1)
    rng = np.random.default_rng(1)
    n, level, reps = 199, 0.9, 400
    covs = []
    for _ in range(reps):
        q = conformal_quantile(rng.exponential(size=n), level)
        covs.append(np.mean(rng.exponential(size=2000) <= q))
    assert abs(np.mean(covs) - 0.9) < 0.005


def test_training_conditional_rank_holds_its_confidence():
    # the coverage of the k-th smallest of n uniform scores is Beta(k, n + 1 - k)
    n, level, conf = 300, 0.9, 0.9
    k = conformal_rank(n, level, conf)
    assert k > conformal_rank(n, level)  # stricter than the marginal rule
    rng = np.random.default_rng(5)
    cov = np.sort(rng.uniform(size=(4000, n)), axis=1)[:, k - 1]
    assert np.mean(cov >= level) >= conf - 0.015

    def p_cover(rank: int) -> float:  # P(Beta(rank, n + 1 - rank) >= level), exactly
        return sum(math.comb(n, j) * level**j * (1 - level) ** (n - j) for j in range(rank))

    assert p_cover(k) >= conf > p_cover(k - 1)  # k is the smallest such rank
    assert min_calibration_size(0.995, 0.95) == 598
    assert conformal_rank(597, 0.995, 0.95) > 597 >= conformal_rank(598, 0.995, 0.95) - 1
    b = conformal_quantile(np.arange(1.0, 601.0), 0.995, 0.95)
    assert b == conformal_rank(600, 0.995, 0.95)
    with pytest.raises(ValueError, match="confidence"):
        conformal_rank(100, 0.9, 1.5)


def _iid_transitions(n: int, seed: int) -> Transitions:
    """Transitions of sdot = A a + noise with i.i.d. states and actions (exchangeable)."""
    rng = np.random.default_rng(seed)
    s = rng.uniform(-1, 1, (n, 3))
    a = rng.uniform(-1, 1, (n, 2))
    sdot = np.stack([a[:, 0], a[:, 1], a[:, 0] - a[:, 1]], axis=1)
    s1 = s + 0.1 * (sdot + rng.standard_t(3, size=(n, 3)) * [0.01, 0.02, 0.05])
    return Transitions(s, a, s1, np.zeros(n, dtype=np.int64))


def test_calibrated_bounds_cover_fresh_iid_transitions_at_the_level():
    torch.manual_seed(0)
    model = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1), angle_dims=())
    b = calibrate_bounds(model, _iid_transitions(1999, seed=2), level=0.995)
    assert b.method == "conformal" and b.level == 0.995 and b.n_cal == 1999
    cov = coverage(model, _iid_transitions(20_000, seed=3), b)
    for c in cov.sdot_dims + cov.s_dims:
        assert 0.989 <= c <= 0.999, cov
    assert 0.989 <= cov.sdot_l1 <= 0.999 and 0.989 <= cov.s_l1 <= 0.999
    assert cov.min_sdot_dim == min(cov.sdot_dims)


@pytest.mark.slow
def test_train_dynamics_calibrates_on_the_calibration_episodes():
    episodes = generate_synthetic_episodes(8, 30, seed=0)
    cal = generate_synthetic_episodes(5, 50, seed=1)
    model = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1, 2), angle_dims=(2,))
    result = train_dynamics(episodes, model, TrainConfig(epochs=2), progress=False,
                            calibration=cal)
    b = result.bounds
    assert b.method == "conformal" and b.n_cal == 250 and b.level == 0.995
    ref = calibrate_bounds(result.model, cal, 0.995)
    np.testing.assert_array_equal(b.e_sdot, ref.e_sdot)
    assert result.model.info["calibration_episodes"] == {"all": 5}
    # per source: each calibrated on its own, the bounds are the maxima over the sources
    cal2 = generate_synthetic_episodes(4, 50, seed=7)
    by_source = calibrate_bounds(result.model, {"a": cal, "b": cal2}, 0.995)
    np.testing.assert_array_equal(
        by_source.e_s,
        np.maximum(ref.e_s, calibrate_bounds(result.model, cal2, 0.995).e_s))
    assert by_source.n_cal == 450
    with pytest.raises(ValueError, match="source 'b'"):
        calibrate_bounds(result.model, {"a": cal, "b": cal2[:1]}, 0.995)
    # too few held-out transitions for the level: refused before any training
    with pytest.raises(ValueError, match="too few for conformal bounds"):
        train_dynamics(episodes, model, TrainConfig(epochs=1), progress=False)
    bad = [Episode(np.zeros((11, 4)), np.zeros((10, 3)))]
    with pytest.raises(ValueError, match=r"calibration episodes \(all\) have"):
        train_dynamics(episodes, model, TrainConfig(epochs=1), progress=False, calibration=bad)
    with pytest.raises(ValueError, match="bound_method"):
        TrainConfig(bound_method="quantile").validate()


def test_error_bounds_json_round_trip_with_and_without_the_calibration_fields():
    b = ErrorBounds(e_sdot=np.array([0.1, 0.2]), e_s=np.array([0.01, 0.03]), E_sdot=0.25,
                    E_s=0.035, num_transitions=400, method="conformal", level=0.995, n_cal=400,
                    confidence=0.9)
    d = json.loads(json.dumps(b.to_dict()))
    back = ErrorBounds.from_dict(d)
    assert back.method == "conformal" and back.level == 0.995 and back.n_cal == 400
    assert back.confidence == 0.9 and back.scaled(1.5).confidence == 0.9
    np.testing.assert_array_equal(back.e_s, b.e_s)
    assert back.scaled(2.0).level == 0.995 and back.scaled(2.0).margin == 2.0
    # a dict written before the fields existed loads as the plain maxima
    for key in ("method", "level", "n_cal", "confidence"):
        d.pop(key)
    old = ErrorBounds.from_dict(d)
    assert old.method == "max" and old.level is None and old.n_cal is None
    assert old.confidence is None
    assert old.E_sdot == 0.25
    with pytest.raises(ValueError, match="level and n_cal"):
        ErrorBounds(e_sdot=b.e_sdot, e_s=b.e_s, E_sdot=1.0, E_s=1.0, num_transitions=1,
                    method="conformal")
    with pytest.raises(ValueError, match="method"):
        ErrorBounds(e_sdot=b.e_sdot, e_s=b.e_s, E_sdot=1.0, E_s=1.0, num_transitions=1,
                    method="guess")


def test_conformal_bounds_survive_a_checkpoint(tmp_path):
    model = ControlAffineODE(state_indices=(0, 1, 2), action_indices=(0, 1), angle_dims=())
    model.bounds = calibrate_bounds(model, _iid_transitions(300, seed=4), 0.99)
    model.plant = {"control_dt": 0.1, "gain": 0.5}
    model.save(tmp_path / "m.pt")
    loaded = ControlAffineODE.load(tmp_path / "m.pt")
    assert loaded.bounds.method == "conformal" and loaded.bounds.n_cal == 300
    assert loaded.bounds.level == 0.99 and loaded.plant == model.plant


def _clustered_scores(n_eps: int, per: int, heavy: list[int], n_heavy: int, seed: int = 0):
    """Uniform(0, 1) scores of ``n_eps`` episodes of ``per`` transitions, and ``n_heavy``
    scores of 10 to 11 in each episode of ``heavy``."""
    rng = np.random.default_rng(seed)
    scores = rng.uniform(size=(n_eps, per))
    for j in heavy:
        scores[j, :n_heavy] = 10.0 + rng.uniform(size=n_heavy)
    return scores.ravel(), np.repeat(np.arange(n_eps), per)


def test_clustered_quantile_excludes_fewer_scores_when_the_misses_cluster():
    from ssp_gym.dynamics.conformal import clustered_quantile

    # 24 large scores in 3 episodes of 50: the i.i.d. rank (5000 transitions, 0.995, 0.95)
    # excludes the 15 largest, but they come from 3 episodes, so the tail is poorly known
    scores, ids = _clustered_scores(50, 100, [3, 17, 40], 8)
    iid = conformal_quantile(scores, 0.995, confidence=0.95)
    clu = clustered_quantile(scores, ids, 0.995, confidence=0.95)
    assert iid > 10.0 and clu > iid
    excluded_iid, excluded_clu = int((scores > iid).sum()), int((scores > clu).sum())
    assert excluded_clu < excluded_iid
    # the same 24 large scores in 24 different episodes: (almost) the i.i.d. bound
    spread, ids2 = _clustered_scores(50, 100, list(range(24)), 1)
    iid2 = conformal_quantile(spread, 0.995, confidence=0.95)
    clu2 = clustered_quantile(spread, ids2, 0.995, confidence=0.95)
    assert clu2 >= iid2 and int((spread > iid2).sum()) - int((spread > clu2).sum()) <= 3
    # never below the i.i.d. bound, per column; one group gives that bound
    two = np.stack([scores, spread], axis=1)
    np.testing.assert_array_equal(clustered_quantile(two, ids, 0.995, 0.95),
                                  [clu, clustered_quantile(spread, ids, 0.995, 0.95)])
    assert clustered_quantile(scores, np.zeros_like(ids), 0.995, 0.95) == iid
    with pytest.raises(ValueError, match="confidence"):
        clustered_quantile(scores, ids, 0.995, None)
    with pytest.raises(ValueError, match="groups must have shape"):
        clustered_quantile(scores, ids[:-1], 0.995, 0.95)


def test_clustered_p_value_and_coverage_use_the_episodes():
    from ssp_gym.dynamics.coverage_stats import Coverage, clustered_p_value, coverage_p_value

    # a miss rate above 1 - level with a small standard error: significant; exactly at: 0.5
    assert clustered_p_value(0.99, 0.001, 100, 0.995) < 1e-4
    assert abs(clustered_p_value(0.995, 0.001, 100, 0.995) - 0.5) < 1e-9
    assert clustered_p_value(1.0, 0.0, 100, 0.995) == 1.0
    assert clustered_p_value(0.99, 0.0, 100, 0.995) == 0.0
    with pytest.raises(ValueError, match="n_episodes"):
        clustered_p_value(0.99, 0.001, 1, 0.995)
    # 28 misses of 2000 in a few episodes: the binomial test rejects, the clustered one need not
    clustered = Coverage(1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 2000, sdot_dims=(0.986,),
                         s_dims=(1.0,), num_episodes=20, sdot_se=(0.007,), s_se=(0.0,))
    assert coverage_p_value(0.986, 2000, 0.995) < 1e-4
    assert clustered.below_level(0.995) == []
    spread = Coverage(1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 2000, sdot_dims=(0.986,),
                      s_dims=(1.0,), num_episodes=20, sdot_se=(0.002,), s_se=(0.0,))
    assert spread.below_level(0.995) == ["sdot[0]"]


def test_coverage_reports_episodes_and_clustered_bounds_record_them():
    rng = np.random.default_rng(5)
    model = ControlAffineODE(state_indices=(0, 1), action_indices=(0,), angle_dims=())
    eps = [Episode(rng.normal(size=(31, 2)), rng.normal(size=(30, 1)), i) for i in range(30)]
    b = calibrate_bounds(model, eps, 0.99, confidence=0.9)
    assert b.n_episodes == 30 and b.n_cal == 900
    assert calibrate_bounds(model, eps, 0.99, confidence=0.9, by_episode=False).n_episodes is None
    assert calibrate_bounds(model, eps, 0.99).n_episodes is None  # the marginal rule
    assert ErrorBounds.from_dict(json.loads(json.dumps(b.to_dict()))).n_episodes == 30
    fresh = [Episode(rng.normal(size=(31, 2)), rng.normal(size=(30, 1)), i) for i in range(12)]
    cov = coverage(model, fresh, b)
    assert cov.num_episodes == 12 and len(cov.sdot_se) == 2 and len(cov.s_se) == 2
    assert all(se >= 0.0 for se in cov.sdot_se + cov.s_se)
    assert type(cov).from_dict(json.loads(json.dumps(cov.to_dict()))) == cov
    assert set(cov.p_values(0.99)) == {"sdot[0]", "sdot[1]", "s[0]", "s[1]"}


def test_simultaneous_confidence_holds_for_every_statement_at_once():
    # 20 statements (score columns) with exponential scores: a bound q covers 1 - exp(-q)
    # exactly, so each draw's coverage is known. At 90 % per statement, all 20 cover the level
    # together in about 0.9 ** 20 = 12 % of the draws; split over the family (Bonferroni),
    # in at least 90 % of them.
    from ssp_gym.dynamics.conformal import statement_confidence

    rng = np.random.default_rng(11)
    level, conf, family, reps = 0.99, 0.9, 20, 150
    each = statement_confidence(conf, family)
    assert each == pytest.approx(1 - 0.1 / 20)
    alone = together = 0
    for _ in range(reps):
        scores = rng.exponential(size=(3000, family))
        alone += np.all(1 - np.exp(-conformal_quantile(scores, level, conf)) >= level)
        together += np.all(1 - np.exp(-conformal_quantile(scores, level, each)) >= level)
    assert alone / reps < 0.35
    assert together / reps >= 0.85
    with pytest.raises(ValueError, match="family"):
        statement_confidence(0.9, 0)


def test_calibrate_bounds_simultaneous_records_its_family():
    rng = np.random.default_rng(6)
    model = ControlAffineODE(state_indices=(0, 1), action_indices=(0,), angle_dims=())
    a = [Episode(rng.normal(size=(101, 2)), rng.normal(size=(100, 1)), i) for i in range(40)]
    b = [Episode(rng.normal(size=(101, 2)), rng.normal(size=(100, 1)), i) for i in range(40)]
    each = calibrate_bounds(model, {"a": a, "b": b}, 0.99, confidence=0.9)
    both = calibrate_bounds(model, {"a": a, "b": b}, 0.99, confidence=0.9, simultaneous=True)
    assert each.family is None and each.statement_confidence == 0.9
    assert both.family == 2 * (2 * 2 + 2)  # sources x (e_sdot, e_s per dim + two scalars)
    assert both.statement_confidence == pytest.approx(1 - 0.1 / 12)
    assert np.all(both.e_sdot >= each.e_sdot) and np.all(both.e_s >= each.e_s)
    assert np.any(both.e_s > each.e_s) and both.E_s >= each.E_s
    back = ErrorBounds.from_dict(json.loads(json.dumps(both.to_dict())))
    assert back.family == 12 and back.statement_confidence == both.statement_confidence
    assert back.scaled(2.0).family == 12
    with pytest.raises(ValueError, match="confidence"):
        calibrate_bounds(model, a, 0.99, simultaneous=True)
    with pytest.raises(ValueError, match="family"):
        ErrorBounds(np.ones(2), np.ones(2), 1.0, 1.0, 10, family=3)
    with pytest.raises(ValueError, match="coverage_simultaneous"):
        TrainConfig(coverage_simultaneous=True).validate()


def test_holm_flags_only_what_survives_the_family():
    from ssp_gym.dynamics.coverage_stats import Coverage, holm_below_level

    def cov(c: float, se: float) -> Coverage:
        return Coverage(1.0, 1.0, 1.0, 1.0, 0.5, 0.5, 10_000, sdot_dims=(c, 0.999),
                        s_dims=(0.999, 0.999), num_episodes=100, sdot_se=(se, 0.0005),
                        s_se=(0.0005, 0.0005))

    # p about 0.03: flagged alone, not among 12 statements; p ~ 1e-9: flagged either way
    mild, clear = cov(0.9935, 0.00075), cov(0.98, 0.0015)
    assert mild.below_level(0.995) == ["sdot[0]"]
    fine = {"x": cov(0.999, 0.0005), "y": cov(0.999, 0.0005)}
    assert holm_below_level({"m": mild, **fine}, 0.995) == {"m": [], "x": [], "y": []}
    assert holm_below_level({"c": clear, **fine}, 0.995) == {"c": ["sdot[0]"], "x": [], "y": []}
    assert holm_below_level({"m": mild}, 0.995, alpha=0.5) == {"m": ["sdot[0]"]}
    with pytest.raises(ValueError, match="alpha"):
        holm_below_level(fine, 0.995, alpha=1.5)
