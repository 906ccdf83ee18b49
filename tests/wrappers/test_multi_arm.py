"""The safety layer over two arms: one QP over the 10-D action with each arm's zone and wall
rows and the instrument-to-instrument rows (ssp_gym.wrappers.multi_arm)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import ssp_gym  # noqa: F401  (registers the ids)
from ssp_gym.safety.instruments import InstrumentBarrier, InstrumentPair, PSMInstrument
from ssp_gym.safety.systems import BlockDiagonalSystem, SingleIntegrator, TranslatedSystem
from ssp_gym.wrappers import SafetyFilterWrapper, TaskSpaceWrapper
from ssp_gym.wrappers.multi_arm import MultiArmRows

TASKS = ("SSP/NeedleRegrasp-v0", "SSP/BiPegTransfer-v0")


def _run(env: gym.Env, policy, seed: int) -> dict[str, float]:
    obs, _ = env.reset(seed=seed)
    out = {"zone": 0, "clash": 0, "success": False, "violated": 0, "min_margin": np.inf}
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(policy(env, obs))
        done = term or trunc
        out["zone"] += bool(info["zone_collision"])
        out["clash"] += bool(info["clash"])
        out["min_margin"] = min(out["min_margin"], info["instrument_margin"])
        out["success"] = out["success"] or bool(info["is_success"])
        out["violated"] += info["safety"]["status"] == "violated"
    return out


def _expert(env: gym.Env, obs) -> np.ndarray:
    return env.unwrapped.oracle_action(obs)


def _at_each_other(env: gym.Env, obs) -> np.ndarray:
    """Both arms driven at full speed at the other's tip (and the jaws closed)."""
    o = obs["observation"]
    d = o[7:10] - o[0:3]
    a = np.zeros(10, dtype=np.float32)
    a[0:3] = np.clip(d / max(np.linalg.norm(d), 1e-9) * 3, -1, 1)
    a[5:8] = -a[0:3]
    a[[4, 9]] = -1.0
    return a


def _to_zone(env: gym.Env, obs) -> np.ndarray:
    """Both arms driven at the first zone's centre, yawing all the way."""
    c = np.asarray(env.unwrapped.zone_specs()[0]["center"])
    o = obs["observation"]
    a = np.ones(10, dtype=np.float32)
    for k, tip in ((0, o[0:3]), (5, o[7:10])):
        d = c - tip
        a[k:k + 3] = np.clip(d / max(np.linalg.norm(d), 1e-9) * 3, -1, 1)
    return a


def test_block_diagonal_system_values_and_jacobians() -> None:
    sys = BlockDiagonalSystem([TranslatedSystem(SingleIntegrator(3), [0.1, 0, 0]),
                               SingleIntegrator(2)])
    s = np.array([0.1, 0.2, 0.3, -0.4, 0.5])
    f, g, df, dg = sys.fg_jacobian(s)
    assert f.shape == (5,) and g.shape == (5, 5) and df.shape == (5, 5)
    assert dg.shape == (5, 5, 5)
    np.testing.assert_array_equal(g, np.eye(5))
    fb, gb = sys.fg(np.stack([s, 2 * s]))
    assert fb.shape == (2, 5) and gb.shape == (2, 5, 5)
    with pytest.raises(ValueError, match=r"\(5,\)"):
        sys.fg(np.zeros(4))


def test_psm_instrument_is_the_env_chain() -> None:
    """The chain from tip and measured yaw is the env's instrument to a few microns, and its
    Jacobian is the finite difference of the chain."""
    env = gym.make(TASKS[1])
    obs, _ = env.reset(seed=3)
    rows = MultiArmRows(env.unwrapped, 0.0)
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(15):
        obs, *_ = env.step(rng.uniform(-1, 1, 10).astype(np.float32))
        rows.observe(obs)
        chains = env.unwrapped.instrument_chains()
        for i, inst in enumerate(rows.instruments):
            assert isinstance(inst, PSMInstrument)
            worst = max(worst, float(np.abs(inst.chain(obs["observation"][7 * i:7 * i + 3])
                                            - chains[i]).max()))
    assert worst < 2e-5
    inst = rows.instruments[0]
    tip = obs["observation"][0:3]
    jac = inst.chain_jacobian(tip)
    eps = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = eps
        fd = (inst.chain(tip + d) - inst.chain(tip - d)) / (2 * eps)
        np.testing.assert_allclose(jac[:, :, k], fd, atol=1e-6)
    env.close()


def test_instrument_barrier_derivatives() -> None:
    env = gym.make(TASKS[0])
    obs, _ = env.reset(seed=0)
    rows = MultiArmRows(env.unwrapped, 0.001)
    rows.observe(obs)
    pair: InstrumentPair = rows.pairs[0][2]
    x = np.concatenate([obs["observation"][0:3], obs["observation"][7:10]])
    for bar in (InstrumentBarrier(pair, 0, 0), InstrumentBarrier(pair, 2, 1)):
        v, g, h = bar.point_all(x)
        eps = 1e-6
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            fd = (float(bar.value(x + d)) - float(bar.value(x - d))) / (2 * eps)
            assert g[k] == pytest.approx(fd, abs=1e-6)
        np.testing.assert_allclose(h, h.T)
        assert v == pytest.approx(float(bar.value(x)))
        np.testing.assert_allclose(h, bar.hessian(x), atol=1e-6)
    env.close()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("shape", ["cylinder", "sphere"])
def test_filtered_expert_safe_and_successful(task: str, shape: str) -> None:
    for seed in (7, 8):
        r = _run(SafetyFilterWrapper(gym.make(task, nogo=shape)), _expert, seed)
        assert r["zone"] == 0 and r["clash"] == 0 and r["violated"] == 0, r
        assert r["success"], r


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("policy", [_at_each_other, _to_zone])
def test_adversaries_never_collide_or_clash(task: str, policy) -> None:
    """Zone and instrument collisions are checked by the env at every physics substep."""
    env = SafetyFilterWrapper(gym.make(task, nogo="cylinder"))
    for seed in (11, 12):
        r = _run(env, policy, seed)
        assert r["zone"] == 0 and r["clash"] == 0, r
        assert r["min_margin"] >= 0.0
    env.close()


def test_handover_exemption_rebuilds_the_instrument_rows() -> None:
    env = SafetyFilterWrapper(gym.make(TASKS[0], nogo="cylinder"))
    obs, _ = env.reset(seed=7)
    counts = set()
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(env.unwrapped.oracle_action(obs))
        done = term or trunc
        counts.add(sum(isinstance(b, InstrumentBarrier) for b in env.safety_filter.barriers))
        if info["handover_exempt"]:
            assert sum(isinstance(b, InstrumentBarrier) for b in env.safety_filter.barriers) \
                == 9 - int(env.unwrapped.instrument_exempt().sum())
    assert 9 in counts and len(counts) > 1  # all pairs outside the handover, fewer inside it
    env.close()


def test_multi_arm_refusals() -> None:
    with pytest.raises(ValueError, match="spatial layers only"):
        SafetyFilterWrapper(TaskSpaceWrapper(gym.make(TASKS[0]), frame="absolute",
                                             demonstrations=[np.zeros((5, 7))])).reset(seed=0)
    env = SafetyFilterWrapper(gym.make(TASKS[0]), state_fn=lambda o: o["observation"][:6])
    with pytest.raises(ValueError, match="state_fn / action_indices"):
        env.reset(seed=0)


def test_two_arm_stress_cells_run_and_keep_both_arms_safe(tmp_path) -> None:
    """``ssp-gym stress`` on the two-arm tasks: the two-arm agents, filtered, never collide or
    clash; a single-arm agent or fault on two arms is refused by the profile."""
    from ssp_gym.benchmark.stress import StressConfig, run_stress

    cfg = StressConfig(name="two-arm-tiny", tasks=("SSP/NeedleRegrasp-v0",), shapes=("sphere",),
                       adversaries=("arms_clash", "arms_center"), faults=("none",), episodes=1,
                       unfiltered_episodes=1, expert_episodes=1, expert_unfiltered_episodes=1,
                       reference_episodes=1, chunk=1, seed=31000)
    run = run_stress(cfg, tmp_path, workers=1, progress=False)
    filtered = [r for r in run.records if r.get("filtered") and r["agent"] != "expert"]
    assert len(filtered) == 2 and all(r["collision_steps"] == 0 for r in filtered)
    with pytest.raises(ValueError, match="act on one arm"):
        StressConfig(name="x", tasks=("SSP/NeedleRegrasp-v0",), adversaries=("sweep",),
                     faults=("none",))
    with pytest.raises(ValueError, match="single-arm faults"):
        StressConfig(name="x", tasks=("SSP/NeedleRegrasp-v0",), adversaries=("random",),
                     faults=("delay_1",))


def test_vector_filter_refuses_two_arms_and_points_at_the_per_env_filter() -> None:
    from ssp_gym.wrappers import VectorSafetyFilter

    vec = gym.vector.SyncVectorEnv([lambda: gym.make(TASKS[0], nogo="sphere")] * 2)
    with pytest.raises(ValueError, match="several arms"):
        VectorSafetyFilter(vec)
    vec.close()
    per_env = gym.make_vec(TASKS[0], num_envs=2, vectorization_mode="sync",
                           wrappers=[SafetyFilterWrapper])
    per_env.reset(seed=0)
    _, _, _, _, info = per_env.step(np.zeros((2, 10), dtype=np.float32))
    assert list(info["safety"]["status"]) == ["ok", "ok"]
    per_env.close()


def test_compiled_instrument_rows_equal_the_numpy_path() -> None:
    """The compiled kernel (ssp_gym.kernels.instrument_all) gives the numpy path's margins,
    gradients and Hessians, including the parallel and touching cases of the segments."""
    from ssp_gym import kernels

    if not kernels.JIT_ENABLED:
        pytest.skip("numba not available")
    env = gym.make(TASKS[1])
    obs, _ = env.reset(seed=2)
    rows = MultiArmRows(env.unwrapped, 0.001)
    rows.observe(obs)
    rows.prepare(np.array([0, 0, 0, 0.7, 0, 0, 0, 0, -0.3, 0], dtype=float))
    pair = rows.pairs[0][2]
    rng = np.random.default_rng(5)
    x0 = np.concatenate([obs["observation"][0:3], obs["observation"][7:10]])
    cases = [x0, x0 + rng.normal(0, 0.01, 6), x0 + rng.normal(0, 0.02, 6)]
    mid = 0.5 * (x0[:3] + x0[3:])  # both tips at one point: the jaw capsules touch
    cases.append(np.concatenate([mid, mid]))
    for x in cases:
        assert pair.compiled
        pair.forget()
        v, g, h = (a.copy() for a in pair.at(x))
        pair.compiled = False
        pair.forget()
        v2, g2, h2 = pair.at(x)
        pair.compiled = True
        np.testing.assert_allclose(v, v2, rtol=0, atol=1e-12)
        np.testing.assert_allclose(g, g2, rtol=0, atol=1e-9)
        np.testing.assert_allclose(h, h2, rtol=1e-6, atol=1e-3)
    env.close()


def test_compiled_capsule_values_equal_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    from ssp_gym import kernels
    from ssp_gym.safety import capsules

    if not kernels.JIT_ENABLED:
        pytest.skip("numba not available")
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 0.02, (40, 4, 3)), rng.normal(0, 0.02, (40, 4, 3))
    b[0] = a[0]  # touching
    b[1] = a[1] + [0.0, 0.003, 0.0]  # parallel
    r = np.array([0.004, 0.003, 0.002])
    exempt = np.zeros((3, 3), bool)
    exempt[2, 2] = True
    fast = capsules.capsule_margin_values(a, r, b, r, 0.002, exempt)
    monkeypatch.setattr(kernels, "JIT_ENABLED", False)
    slow = capsules.capsule_margin_values(a, r, b, r, 0.002, exempt)
    assert np.array_equal(np.isinf(fast), np.isinf(slow))
    np.testing.assert_allclose(np.where(np.isinf(fast), 0, fast),
                               np.where(np.isinf(slow), 0, slow), rtol=0, atol=1e-15)


def test_deadlock_escape_is_off_on_two_arms_unless_asked_and_then_per_arm() -> None:
    env = SafetyFilterWrapper(gym.make(TASKS[0], nogo="cylinder"))
    env.reset(seed=0)
    assert env.core._escape_on is False and not env.core.systems[0].escape.enabled
    forced = SafetyFilterWrapper(gym.make(TASKS[0], nogo="cylinder"), escape_deadlock=True)
    forced.reset(seed=0)
    escape = forced.core.systems[0].escape
    assert escape.enabled and escape.blocks == (slice(0, 3), slice(3, 6))
    assert not any(isinstance(b, InstrumentBarrier) for b in escape.barriers)  # waited on
    one = SafetyFilterWrapper(gym.make("SSP/NeedlePick-v0", nogo="cylinder"))
    one.reset(seed=0)
    assert one.core._escape_on is True
    with pytest.raises(TypeError, match='"auto"'):
        SafetyFilterWrapper(gym.make(TASKS[0]), escape_deadlock="yes")


def test_point_evaluator_evaluates_each_instrument_pair_once_with_point_alls_numbers() -> None:
    """The capsule-pair rows of one instrument pair are one shared group of the filter's point
    evaluator: one joint evaluation per state (not one call per pair), and the buffers hold
    exactly what each barrier's point_all gives, beside the rows of other kinds."""
    from ssp_gym.safety import Sphere
    from ssp_gym.safety.instruments import instrument_barriers
    from ssp_gym.safety.point_eval import PointEvaluator

    env = gym.make(TASKS[1])
    obs, _ = env.reset(seed=3)
    rows = MultiArmRows(env.unwrapped, 0.001)
    rows.observe(obs)
    pair = rows.pairs[0][2]
    exempt = np.zeros((3, 3), bool)
    exempt[2, 2] = True  # a handover-style exemption: 8 of the 9 pairs
    bars = [Sphere(np.array([0.01, 0.0, 0.03]), 0.01, (0, 1, 2)),
            *instrument_barriers(pair, exempt),
            Sphere(np.array([0.0, 0.02, 0.03]), 0.01, (3, 4, 5))]
    ev = PointEvaluator(bars)
    assert ev.plan()["shared"] == 1 and ev.plan()["single"] <= 2
    calls = []
    real_at = pair.at
    pair.at = lambda x: calls.append(1) or real_at(x)  # type: ignore[method-assign]
    x = np.concatenate([obs["observation"][0:3], obs["observation"][7:10], [0.1]])
    pair.forget()
    ev.evaluate(x, x.tobytes())
    assert len(calls) == 1
    b, grad, hess, _ = ev.buffers(7)
    for k, bar in enumerate(bars):
        v, g, h = bar.point_all(x[list(bar.state_indices)])
        assert b[k] == v
        np.testing.assert_array_equal(grad[k, list(bar.state_indices)], g)
        np.testing.assert_array_equal(hess[k][np.ix_(bar.state_indices, bar.state_indices)], h)
        outside = np.setdiff1d(np.arange(7), bar.state_indices)
        assert not grad[k, outside].any()
    env.close()
