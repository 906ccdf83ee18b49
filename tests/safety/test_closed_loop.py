"""Point masses driven straight through no-go zones never enter them.

1000 random starts per case, simulated in a vectorised way with the batched filter: a nominal
controller heads straight for a goal on the far side of the zone(s); the filter sees an
observation offset within ``e_s``, the plant has a bounded disturbance within ``e_sdot``, the
action is held for the control period and collisions are checked at every physics substep.
"""

from __future__ import annotations

import numpy as np
import pytest

from ssp_gym.safety import (
    BatchSafetyFilter,
    Cylinder,
    DoubleIntegrator,
    HighOrderBarrier,
    SafetyFilter,
    SingleIntegrator,
    Sphere,
    Union,
)

N_STARTS = 1000
DT = 0.05
SUBSTEPS = 10
E_SDOT = 0.004  # m/s (single) or m/s^2 (double), per dimension
E_S = 5e-4  # m, per dimension


def zones(case: str):
    if case == "sphere":
        return [Sphere([0.0, 0.0, 0.0], 0.05)]
    if case == "cylinder":
        return [Cylinder([0.0, 0.0, 0.0], [0.3, 0.2, 1.0], 0.04, 0.12)]
    return list(
        Union(Sphere([0.0, 0.0, 0.02], 0.045), Cylinder([0.02, 0.0, -0.02], [0, 1, 0], 0.03, 0.1))
    )


def exact_outside(zone_list, p):
    ok = np.ones(p.shape[0], dtype=bool)
    for z in zone_list:
        if isinstance(z, Sphere):
            ok &= np.linalg.norm(p - z.center, axis=1) >= z.radius
        else:
            ok &= z.exact_outside(p)
    return ok


def starts(rng, n, radius):
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p0 = radius * d + rng.normal(0, 0.005, (n, 3))
    goal = -radius * d + rng.normal(0, 0.005, (n, 3))
    return p0, goal


def perturbations(rng, zl, s, noise, double):
    """Observation offset (within e_s) and plant disturbance (within e_sdot).

    ``uniform``: random in the boxes; ``adversarial``: at the bounds, the observation shifted
    away from the most critical zone and the disturbance pushing into it.
    """
    p = s[:, :3]
    if noise == "uniform":
        obs = s + rng.uniform(-E_S, E_S, s.shape)
        d = rng.uniform(-E_SDOT, E_SDOT, p.shape)
    else:
        vals = np.stack([z.value(p) for z in zl])
        grads = np.stack([z.gradient(p) for z in zl])[np.argmin(vals, 0), np.arange(len(p))]
        sg = np.sign(grads)
        obs = s + E_S * (np.concatenate([sg, sg], 1) if double else sg)
        d = -E_SDOT * sg
    if double:
        d = np.concatenate([np.zeros_like(d), d], axis=1)
    return obs, d


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["uniform", "adversarial"])
@pytest.mark.parametrize("case", ["sphere", "cylinder", "overlap"])
def test_single_integrator_never_enters(case, noise):
    rng = np.random.default_rng(0)
    zl = zones(case)
    vmax = 0.05
    model = SingleIntegrator(3)
    filt = SafetyFilter(
        zl,
        -vmax * np.ones(3),
        vmax * np.ones(3),
        gamma=10.0,
        e_sdot=E_SDOT * np.ones(3),
        e_s=E_S * np.ones(3),
        dt=DT,
    )
    batch = BatchSafetyFilter(filt, N_STARTS)
    p, goal = starts(rng, N_STARTS, 0.15)
    assert np.all(exact_outside(zl, p))
    n_fallback = 0
    for _ in range(80):
        obs, d = perturbations(rng, zl, p, noise, double=False)
        a_des = np.clip(3.0 * (goal - obs), -vmax, vmax)  # straight at the goal, through the zone
        res = batch.filter(obs, a_des, model)
        n_fallback += int(np.sum(res.status == "fallback"))
        assert not np.any(res.status == "relaxed")  # no behavioural rows here
        for _ in range(SUBSTEPS):  # physics substeps, action and disturbance held
            p = model.step(p, res.actions, DT / SUBSTEPS, d)
            assert np.all(exact_outside(zl, p)), case
    # the concave corner between two overlapping zones can, very rarely, leave no action in
    # the box meeting both rows; the braking fallback (which kept every run safe) is then used
    assert n_fallback <= 1e-3 * N_STARTS * 80, n_fallback


@pytest.mark.slow
@pytest.mark.parametrize("noise", ["uniform", "adversarial"])
@pytest.mark.parametrize("case", ["sphere", "cylinder", "overlap"])
def test_double_integrator_never_enters(case, noise):
    rng = np.random.default_rng(1)
    zl = zones(case)
    amax = 0.5
    model = DoubleIntegrator(3)
    hocbf = [HighOrderBarrier(z, velocity_indices=(3, 4, 5), alpha=4.0) for z in zl]
    filt = SafetyFilter(
        hocbf,
        -amax * np.ones(3),
        amax * np.ones(3),
        gamma=8.0,
        e_sdot=np.r_[np.zeros(3), E_SDOT * np.ones(3)],
        e_s=E_S * np.ones(6),
        dt=DT,
    )
    batch = BatchSafetyFilter(filt, N_STARTS)
    p, goal = starts(rng, N_STARTS, 0.15)
    s = np.concatenate([p, np.zeros_like(p)], axis=1)
    n_fallback = 0
    for _ in range(80):
        obs, d = perturbations(rng, zl, s, noise, double=True)
        v_ref = np.clip(2.0 * (goal - obs[:, :3]), -0.05, 0.05)  # head straight at the goal
        a_des = np.clip(5.0 * (v_ref - obs[:, 3:]), -amax, amax)
        res = batch.filter(obs, a_des, model)
        n_fallback += int(np.sum(res.status == "fallback"))
        for _ in range(SUBSTEPS):
            s = model.step(s, res.actions, DT / SUBSTEPS, d)
            assert np.all(exact_outside(zl, s[:, :3])), case
    # with bounded acceleration, the concave corner between two overlapping zones (and the
    # cylinder's rim) can make the rows conflict; the braking fallback (which kept every run
    # safe) is then used, rarely
    assert n_fallback <= 5e-3 * N_STARTS * 80, n_fallback
