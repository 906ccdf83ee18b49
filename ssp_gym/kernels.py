"""Compiled (numba) kernels of the single-step filter's hot path.

The filter evaluates the same few tool-point barriers at one state every control step. In
Python floats (:meth:`~ssp_gym.safety.Cylinder.point_floats3` and the shaft map of
:class:`~ssp_gym.wrappers.tool_points.ShaftPointBarrier`) that is a few microseconds of
interpreter work per barrier; :func:`point_group` does the same arithmetic, operation by
operation in the same order (no fast-math, no fused multiply-add), for a whole group of barriers
in one compiled call and writes the numbers straight into the filter's buffers. The barrier
classes describe themselves to it through ``jit_point_params()`` (:data:`PARAMS` entries).
:func:`point_rows` applies the same arithmetic to one barrier per point, for the batched
filter's per-sub-env zones (:class:`~ssp_gym.safety.PerSystemBarrier`). :func:`instrument_all`
gives the instrument-to-instrument rows of a filter over two arms
(:class:`~ssp_gym.safety.instruments.InstrumentPair`): the capsule pairs' margins, gradients and
Hessians in one call, the numpy path's rules in scalars (equal to rounding);
:func:`capsule_values` the margins alone over many chain pairs (the two-arm envs' clash check
at every physics substep).

Without numba (``HAVE_NUMBA`` false, or ``SSP_GYM_JIT=0`` in the environment) nothing here is
used and the filter keeps the Python-float path; both give the same numbers.
"""

from __future__ import annotations

import math
import os

import numpy as np

__all__ = ["HAVE_NUMBA", "JIT_ENABLED", "KIND_CYLINDER_LSE", "KIND_CYLINDER_QUARTIC",
           "KIND_SPHERE", "PARAMS", "capsule_values", "cylinder_params", "instrument_all",
           "point_group", "point_rows", "set_centers", "shaft_params", "sphere_params"]

try:  # pragma: no cover - the import itself is environment-dependent
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False

#: Whether the filter uses the compiled kernels (numba importable and not disabled by
#: ``SSP_GYM_JIT=0``).
JIT_ENABLED = HAVE_NUMBA and os.environ.get("SSP_GYM_JIT", "1") != "0"

KIND_SPHERE, KIND_CYLINDER_QUARTIC, KIND_CYLINDER_LSE = 0, 1, 2


def _compiled(fn):  # noqa: ANN001, ANN202 - a numba dispatcher
    """``fn`` compiled on first call, cached on disk (numba's cache: beside this file, else in
    the user's cache folder); without any writable cache location, compiled in every process."""
    try:
        return njit(cache=True)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return njit(cache=False)(fn)

#: Entries of a barrier's parameter row (``PARAMS`` floats): the shaft map (``shaft`` 1.0 when
#: the barrier is a shaft point, then ``pivot``, ``base`` and ``k = lever / 2``), and the zone
#: barrier it evaluates (``center``; the cylinder's ``axis``, ``radius``, half length, ``eps``,
#: ``eps ** 3``, smoothing ``wd``, ``wd ** 3``, ``4 wd ** 3``, ``wd log 2``; the sphere's
#: ``radius ** 2`` in the radius slot). The powers are computed in Python, as the float path
#: computes them.
PARAMS = 24
_SHAFT, _PIVOT, _BASE, _K = 0, 1, 4, 7
_CENTER, _AXIS, _RADIUS, _HALF, _EPS, _EPS3, _WD, _WD3, _FOUR_WD3, _WD_LOG2 = (
    8, 11, 14, 15, 16, 17, 18, 19, 20, 21)


def sphere_params(center: np.ndarray, radius: float) -> tuple[int, np.ndarray]:
    """Kind and parameter row of :class:`~ssp_gym.safety.Sphere` ``(center, radius)``."""
    p = np.zeros(PARAMS)
    p[_CENTER:_CENTER + 3] = center
    p[_RADIUS] = radius**2
    return KIND_SPHERE, p


def cylinder_params(center: np.ndarray, axis: np.ndarray, radius: float, length: float,
                    eps: float, smoothing: float, method: str) -> tuple[int, np.ndarray]:
    """Kind and parameter row of :class:`~ssp_gym.safety.Cylinder` (its normalised axis)."""
    p = np.zeros(PARAMS)
    p[_CENTER:_CENTER + 3] = center
    p[_AXIS:_AXIS + 3] = axis
    p[_RADIUS], p[_HALF] = radius, 0.5 * length
    p[_EPS], p[_EPS3] = eps, eps**3
    wd = smoothing
    p[_WD], p[_WD3], p[_FOUR_WD3], p[_WD_LOG2] = wd, wd**3, 4 * wd**3, wd * math.log(2.0)
    kind = KIND_CYLINDER_QUARTIC if method == "quartic" else KIND_CYLINDER_LSE
    return kind, p


def set_centers(params: np.ndarray, rows: np.ndarray, centers: np.ndarray) -> None:
    """Write the zone centres ``centers`` ``(P, 3)`` into the parameter rows ``params[rows]``
    (in place): a translated sphere, cylinder or shaft point over one, the rest unchanged."""
    params[rows, _CENTER:_CENTER + 3] = centers


def shaft_params(inner: tuple[int, np.ndarray], pivot: np.ndarray, base: np.ndarray,
                 k: float) -> tuple[int, np.ndarray]:
    """The inner barrier's kind and row with the shaft map ``pivot``, ``base``, ``k`` added."""
    kind, p = inner[0], inner[1].copy()
    p[_SHAFT] = 1.0
    p[_PIVOT:_PIVOT + 3] = pivot
    p[_BASE:_BASE + 3] = base
    p[_K] = k
    return kind, p


def _inner(kind, p, x0, x1, x2):  # noqa: ANN001, ANN202 - compiled below
    """Value, gradient and Hessian (13 floats) of the zone barrier at ``(x0, x1, x2)``: the
    operations of ``Sphere.point_floats3`` / ``Cylinder.point_floats3``."""
    c0, c1_, c2_ = p[_CENTER], p[_CENTER + 1], p[_CENTER + 2]
    w0, w1, w2 = x0 - c0, x1 - c1_, x2 - c2_
    if kind == KIND_SPHERE:
        val = (w0 * w0 + w1 * w1 + w2 * w2) - p[_RADIUS]
        return (val, 2.0 * w0, 2.0 * w1, 2.0 * w2,
                2.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 2.0)
    v0, v1, v2 = p[_AXIS], p[_AXIS + 1], p[_AXIS + 2]
    z = w0 * v0 + w1 * v1 + w2 * v2
    p0, p1, p2 = w0 - z * v0, w1 - z * v1, w2 - z * v2
    rho2 = p0 * p0 + p1 * p1 + p2 * p2
    eps = p[_EPS]
    eps3 = p[_EPS3]
    if rho2 < eps * eps:
        nr = 1.5 * rho2 / eps - 0.5 * rho2 * rho2 / eps3
        c1 = 3.0 / eps - 2.0 * rho2 / eps3
        c2 = -4.0 / eps3
    else:
        rho = math.sqrt(rho2)
        nr, c1, c2 = rho, 1.0 / rho, -1.0 / (rho * rho2)
    az = abs(z)
    if az < eps:
        nz = 1.5 * z * z / eps - 0.5 * math.pow(z, 4.0) / eps3
        dz = 3.0 * z / eps - 2.0 * math.pow(z, 3.0) / eps3
        ddz = 3.0 / eps - 6.0 * z * z / eps3
    else:
        nz, dz, ddz = az, math.copysign(1.0, z), 0.0
    a = nr - p[_RADIUS]
    b = nz - p[_HALF]
    wd = p[_WD]
    if kind == KIND_CYLINDER_QUARTIC:
        d = a - b
        if abs(d) < wd:
            q = 0.75 * d * d / wd - math.pow(d, 4.0) / p[_FOUR_WD3]
            q1 = 1.5 * d / wd - math.pow(d, 3.0) / p[_WD3]
            cc = 1.5 / wd - 3.0 * d * d / p[_WD3]
        else:
            q, q1, cc = 0.5 * abs(d), math.copysign(0.5, d), 0.0
        val, ma, mb = 0.5 * (a + b) + q, 0.5 + q1, 0.5 - q1
    else:
        mx = max(a, b)
        ea, eb = math.exp((a - mx) / wd), math.exp((b - mx) / wd)
        val = mx + wd * math.log(ea + eb) - p[_WD_LOG2]
        ma, mb = ea / (ea + eb), eb / (ea + eb)
        cc = ma * mb / wd
    gr0, gr1, gr2 = c1 * p0, c1 * p1, c1 * p2
    gz0, gz1, gz2 = dz * v0, dz * v1, dz * v2
    d0, d1, d2 = gr0 - gz0, gr1 - gz1, gr2 - gz2
    k1, k2, k3 = ma * c1, ma * c2, mb * ddz
    kv = k3 - k1
    h00 = k1 + k2 * p0 * p0 + kv * v0 * v0 + cc * d0 * d0
    h11 = k1 + k2 * p1 * p1 + kv * v1 * v1 + cc * d1 * d1
    h22 = k1 + k2 * p2 * p2 + kv * v2 * v2 + cc * d2 * d2
    h01 = k2 * p0 * p1 + kv * v0 * v1 + cc * d0 * d1
    h02 = k2 * p0 * p2 + kv * v0 * v2 + cc * d0 * d2
    h12 = k2 * p1 * p2 + kv * v1 * v2 + cc * d1 * d2
    return (val, ma * gr0 + mb * gz0, ma * gr1 + mb * gz1, ma * gr2 + mb * gz2,
            h00, h01, h02, h01, h11, h12, h02, h12, h22)


def _point_group(x, j, kinds, params, rows, b, hg):  # noqa: ANN001, ANN202 - compiled below
    """Every barrier of the group at ``x[j:j + 3]``: value into ``b[row]``, gradient into
    ``hg[row, n, j:j + 3]``, Hessian into ``hg[row, j:j + 3, j:j + 3]`` (``n = x.shape[0]``).
    Returns 0, or 1 when a shaft point's tip is at the pivot (the caller raises)."""
    n = x.shape[0]
    x0, x1, x2 = x[j], x[j + 1], x[j + 2]
    for i in range(rows.shape[0]):
        p = params[i]
        r = rows[i]
        if p[_SHAFT] == 0.0:
            (val, g0, g1, g2, e00, e01, e02, e10, e11, e12, e20, e21, e22) = _inner(
                kinds[i], p, x0, x1, x2)
        else:  # ShaftPointBarrier.point_floats3
            v0, v1, v2 = p[_PIVOT] - x0, p[_PIVOT + 1] - x1, p[_PIVOT + 2] - x2
            nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            if nv < 1e-9:
                return 1
            u0, u1, u2 = v0 / nv, v1 / nv, v2 / nv
            k = p[_K]
            phi0 = x0 + p[_BASE] + k * u0
            phi1 = x1 + p[_BASE + 1] + k * u1
            phi2 = x2 + p[_BASE + 2] + k * (1.0 + u2)
            (val, f0, f1, f2, h00, h01, h02, h10, h11, h12, h20, h21, h22) = _inner(
                kinds[i], p, phi0, phi1, phi2)
            gv = f0 * u0 + f1 * u1 + f2 * u2
            c = k / nv
            g0, g1, g2 = f0 - c * (f0 - gv * u0), f1 - c * (f1 - gv * u1), f2 - c * (f2 - gv * u2)
            w0 = h00 * u0 + h01 * u1 + h02 * u2
            w1 = h10 * u0 + h11 * u1 + h12 * u2
            w2 = h20 * u0 + h21 * u1 + h22 * u2
            s = u0 * w0 + u1 * w1 + u2 * w2
            a, bb, cs = (1.0 - c) * (1.0 - c), c * (1.0 - c), c * c * s
            q = c / nv
            t = cs + 3.0 * q * gv
            qg = q * gv
            e00 = a * h00 + 2.0 * (bb * u0 * w0 - q * f0 * u0) + t * u0 * u0 - qg
            e11 = a * h11 + 2.0 * (bb * u1 * w1 - q * f1 * u1) + t * u1 * u1 - qg
            e22 = a * h22 + 2.0 * (bb * u2 * w2 - q * f2 * u2) + t * u2 * u2 - qg
            e01 = a * h01 + bb * (u0 * w1 + w0 * u1) + t * u0 * u1 - q * (f0 * u1 + u0 * f1)
            e10 = a * h10 + bb * (u1 * w0 + w1 * u0) + t * u1 * u0 - q * (f1 * u0 + u1 * f0)
            e02 = a * h02 + bb * (u0 * w2 + w0 * u2) + t * u0 * u2 - q * (f0 * u2 + u0 * f2)
            e20 = a * h20 + bb * (u2 * w0 + w2 * u0) + t * u2 * u0 - q * (f2 * u0 + u2 * f0)
            e12 = a * h12 + bb * (u1 * w2 + w1 * u2) + t * u1 * u2 - q * (f1 * u2 + u1 * f2)
            e21 = a * h21 + bb * (u2 * w1 + w2 * u1) + t * u2 * u1 - q * (f2 * u1 + u2 * f1)
        b[r] = val
        hg[r, n, j], hg[r, n, j + 1], hg[r, n, j + 2] = g0, g1, g2
        hg[r, j, j], hg[r, j, j + 1], hg[r, j, j + 2] = e00, e01, e02
        hg[r, j + 1, j], hg[r, j + 1, j + 1], hg[r, j + 1, j + 2] = e10, e11, e12
        hg[r, j + 2, j], hg[r, j + 2, j + 1], hg[r, j + 2, j + 2] = e20, e21, e22
    return 0


if HAVE_NUMBA:
    _inner = _compiled(_inner)
    point_group = _compiled(_point_group)
else:  # pragma: no cover - the filter does not call it without numba
    point_group = _point_group


def _point_rows(x, kinds, params, b, hg):  # noqa: ANN001, ANN202 - compiled below
    """Barrier ``i`` (``kinds[i]``, ``params[i]``) at its own point ``x[i] (3,)``, for every
    ``i``: value into ``b[i]``, gradient into ``hg[i, 3]``, Hessian into ``hg[i, :3]`` (``hg
    (N, 4, 3)``), by :func:`point_group`'s arithmetic. The batched filter's per-system
    barriers (:class:`~ssp_gym.safety.PerSystemBarrier`: one zone per sub-env) use it. Returns
    0, or ``i + 1`` for the first shaft point whose tip is at its pivot (the caller raises)."""
    row = np.zeros(1, dtype=np.int64)
    for i in range(x.shape[0]):
        if point_group(x[i], 0, kinds[i:i + 1], params[i:i + 1], row, b[i:i + 1],
                       hg[i:i + 1]):
            return i + 1
    return 0


point_rows = _compiled(_point_rows) if HAVE_NUMBA else _point_rows


def _fused_rows(b, hg, f, g, df, dg, gamma, weights, e_sdot, dt, dt_weights,  # noqa: ANN001, ANN202
                radius0, curvature):
    """``G (r, m)`` and ``h (r,)`` of :meth:`~ssp_gym.safety.cbf.SingleRowBuilder._fused` (the
    elementwise dual with ``e_sdot`` and the state box), in loops: the same sums, each added
    in index order (numpy's products may order them otherwise: the rows agree to rounding)."""
    r = b.shape[0]
    n = f.shape[0]
    m = g.shape[1]
    rad = np.empty(n)
    for j in range(n):
        acc = radius0[j]
        if dt > 0.0:
            s = abs(f[j]) * dt_weights[0]
            for c in range(m):
                s += abs(g[j, c]) * dt_weights[1 + c]
            acc = s + radius0[j]
        rad[j] = acc
    rr = 0.0
    for j in range(n):
        rr += rad[j] * rad[j]
    gm = np.empty((r, m))
    h = np.empty(r)
    jrow = np.empty(1 + m)
    for q in range(r):
        # [L_f b | L_g b] = grad . [f | g]
        lf = 0.0
        for k in range(n):
            lf += hg[q, n, k] * f[k]
        for c in range(m):
            acc = 0.0
            for k in range(n):
                acc += hg[q, n, k] * g[k, c]
            gm[q, c] = -acc
        # |grad b|^T e_sdot
        errn = 0.0
        for k in range(n):
            errn += abs(hg[q, n, k]) * e_sdot[k]
        total = 0.0
        for j in range(n):
            # row j of J = [H f | H g] + [df^T grad + gamma grad | sum_i grad_i dg[i, :, j]]
            a0 = 0.0
            for k in range(n):
                a0 += hg[q, j, k] * f[k]
            d0 = 0.0
            for i in range(n):
                d0 += hg[q, n, i] * df[i, j]
            jrow[0] = a0 + (d0 + gamma * hg[q, n, j])
            for c in range(m):
                a1 = 0.0
                for k in range(n):
                    a1 += hg[q, j, k] * g[k, c]
                d1 = 0.0
                for i in range(n):
                    d1 += hg[q, n, i] * dg[i, c, j]
                jrow[1 + c] = a1 + d1
            sens = 0.0
            for c in range(1 + m):
                sens += abs(jrow[c]) * weights[c]
            err = 0.0
            for k in range(n):
                err += abs(hg[q, j, k]) * e_sdot[k]
            total += (sens + err) * rad[j]
        hq = gamma * b[q] + lf - errn - total
        if curvature > 0.0:
            hq -= 0.5 * curvature * rr
        h[q] = hq
    return gm, h


if HAVE_NUMBA:
    fused_rows = _compiled(_fused_rows)
else:  # pragma: no cover
    fused_rows = _fused_rows


_SQRT1_2 = 0.7071067811865476
_LOG_INV_SQRT_2PI = -0.9189385332046727  # log(1 / sqrt(2 pi))


def _ndtr(x):  # noqa: ANN001, ANN202 - compiled below
    """The standard normal CDF as scipy's ``ndtr`` computes it (erf near 0, erfc in the
    tails)."""
    y = x * _SQRT1_2
    z = abs(y)
    if z < _SQRT1_2:
        return 0.5 + 0.5 * math.erf(y)
    t = 0.5 * math.erfc(z)
    return 1.0 - t if y > 0.0 else t


def _gelu_mlp1(W0, b0, W1, b1, s, n, m):  # noqa: ANN001, ANN202 - compiled below
    """``f, g, df, dg`` of a one-hidden-layer GELU network whose output is ``[f_i, g_i.]`` per
    state entry (:meth:`ssp_gym.dynamics.fast.FastControlAffine.fg_jacobian`): the output and
    its Jacobian as ``W_1 [GELU(h) | diag(GELU'(h)) W_0]``, ``h = W_0 s + b_0``."""
    width = W0.shape[0]
    zt = np.empty((width, 1 + n))
    for k in range(width):
        acc = 0.0
        for j in range(n):
            acc += W0[k, j] * s[j]
        h = acc + b0[k]
        phi = _ndtr(h)
        zt[k, 0] = h * phi
        t = math.exp(h * h * -0.5 + _LOG_INV_SQRT_2PI) * h + phi  # GELU'(h)
        for j in range(n):
            zt[k, 1 + j] = W0[k, j] * t
    f = np.empty(n)
    g = np.empty((n, m))
    df = np.empty((n, n))
    dg = np.empty((n, m, n))
    for a in range(n):
        for c in range(1 + m):
            i = a * (m + 1) + c
            out = 0.0
            for k in range(width):
                out += W1[i, k] * zt[k, 0]
            out += b1[i]
            if c == 0:
                f[a] = out
            else:
                g[a, c - 1] = out
            for j in range(n):
                acc = 0.0
                for k in range(width):
                    acc += W1[i, k] * zt[k, 1 + j]
                if c == 0:
                    df[a, j] = acc
                else:
                    dg[a, c - 1, j] = acc
    return f, g, df, dg


if HAVE_NUMBA:
    _ndtr = _compiled(_ndtr)
    gelu_mlp1 = _compiled(_gelu_mlp1)
else:  # pragma: no cover
    gelu_mlp1 = _gelu_mlp1


# ---------------------------------------------------------------- two instruments' capsules
#: :mod:`ssp_gym.safety.capsules`' tolerances (the same numbers; kept here so that this module
#: imports nothing of the package).
_LENGTH_TOL2 = 1e-24
_PARALLEL_TOL = 1e-20
_DISTANCE_TOL = 1e-12


def _seg_dist(p0, p1, q0, q1, out):  # noqa: ANN001, ANN202 - compiled below
    """:func:`ssp_gym.safety.capsules.segment_distance` of one pair of segments (``(3,)``
    each) in scalars, its rules case by case: ``out = [distance, s, t, nx, ny, nz]``."""
    d1x, d1y, d1z = p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]
    d2x, d2y, d2z = q1[0] - q0[0], q1[1] - q0[1], q1[2] - q0[2]
    rx, ry, rz = p0[0] - q0[0], p0[1] - q0[1], p0[2] - q0[2]
    a = d1x * d1x + d1y * d1y + d1z * d1z
    e = d2x * d2x + d2y * d2y + d2z * d2z
    b = d1x * d2x + d1y * d2y + d1z * d2z
    c = d1x * rx + d1y * ry + d1z * rz
    f = d2x * rx + d2y * ry + d2z * rz
    p_point = a <= _LENGTH_TOL2
    q_point = e <= _LENGTH_TOL2
    a_safe = 1.0 if p_point else a
    e_safe = 1.0 if q_point else e
    cx, cy, cz = d1y * d2z - d1z * d2y, d1z * d2x - d1x * d2z, d1x * d2y - d1y * d2x
    denom = cx * cx + cy * cy + cz * cz
    parallel = denom <= _PARALLEL_TOL * a * e
    if parallel:
        s_q0 = -c / a_safe
        s_q1 = (b - c) / a_safe
        lo = max(0.0, min(s_q0, s_q1))
        hi = min(1.0, max(s_q0, s_q1))
        s = min(max(0.5 * (lo + hi), 0.0), 1.0)
    else:
        s = min(max((b * f - c * e) / denom, 0.0), 1.0)
    if p_point:
        s = 0.5
    t_free = (b * s + f) / e_safe
    t = min(max(t_free, 0.0), 1.0)
    if p_point:
        s = 0.5
    elif t_free < 0.0:
        s = min(max(-c / a_safe, 0.0), 1.0)
    elif t_free > 1.0:
        s = min(max((b - c) / a_safe, 0.0), 1.0)
    if q_point:
        t = 0.5
        if not p_point:
            s = min(max(-c / a_safe, 0.0), 1.0)
    dx = (p0[0] + s * d1x) - (q0[0] + t * d2x)
    dy = (p0[1] + s * d1y) - (q0[1] + t * d2y)
    dz = (p0[2] + s * d1z) - (q0[2] + t * d2z)
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    if dist > _DISTANCE_TOL:
        nx, ny, nz = dx / dist, dy / dist, dz / dist
    elif not parallel:
        cn = math.sqrt(denom)
        cn = cn if cn > 0.0 else 1.0
        nx, ny, nz = cx / cn, cy / cn, cz / cn
    else:  # a fixed perpendicular of the (point's other) segment
        ux, uy, uz = (d2x, d2y, d2z) if p_point else (d1x, d1y, d1z)
        if abs(ux) <= abs(uy):
            nx, ny, nz = 0.0, uz, -uy  # u x e_x
        else:
            nx, ny, nz = -uz, 0.0, ux  # u x e_y
        nn = math.sqrt(nx * nx + ny * ny + nz * nz)
        if nn > 0.0:
            nx, ny, nz = nx / nn, ny / nn, nz / nn
        else:
            nx, ny, nz = 0.0, 0.0, 1.0
    out[0], out[1], out[2], out[3], out[4], out[5] = dist, s, t, nx, ny, nz


def _instrument_eval(x, rcm, z, toff, wl, radii, clearance, v, g):  # noqa: ANN001, ANN202
    """Margins ``v (3, 3)`` and gradients ``g (3, 3, 6)`` of the capsule pairs of two
    :class:`~ssp_gym.safety.instruments.PSMInstrument` chains with tips ``x[0:3]``,
    ``x[3:6]`` (``rcm``, ``z``: ``(2, 3)``; ``toff``, ``wl``: ``(2,)``; ``radii (2, 3)``
    the capsule radii): the numpy path's arithmetic, in scalars."""
    pts = np.empty((2, 4, 3))
    jac = np.empty((2, 3, 3))  # d pitch point / d tip, per arm
    for k in range(2):
        tip = x[3 * k:3 * k + 3]
        o0, o1, o2 = tip[0], tip[1], tip[2] + toff[k]
        w0, w1, w2 = rcm[k, 0] - o0, rcm[k, 1] - o1, rcm[k, 2] - o2
        zz = z[k]
        wz = w0 * zz[0] + w1 * zz[1] + w2 * zz[2]
        pw0, pw1, pw2 = w0 - wz * zz[0], w1 - wz * zz[1], w2 - wz * zz[2]
        norm = math.sqrt(pw0 * pw0 + pw1 * pw1 + pw2 * pw2)
        n = (pw0 / norm, pw1 / norm, pw2 / norm)
        for c in range(3):
            pts[k, 0, c] = rcm[k, c]
        pts[k, 1, 0], pts[k, 1, 1], pts[k, 1, 2] = o0 + wl[k] * n[0], o1 + wl[k] * n[1], \
            o2 + wl[k] * n[2]
        pts[k, 2, 0], pts[k, 2, 1], pts[k, 2, 2] = o0, o1, o2
        for c in range(3):
            pts[k, 3, c] = tip[c]
        for r in range(3):  # I - wl ((I - n n^T) (I - z z^T)) / norm
            for col in range(3):
                acc = 0.0
                for m in range(3):
                    left = (1.0 if r == m else 0.0) - n[r] * n[m]
                    acc += left * ((1.0 if m == col else 0.0) - zz[m] * zz[col])
                jac[k, r, col] = (1.0 if r == col else 0.0) - wl[k] * (acc / norm)
    res = np.empty(6)
    for i in range(3):
        for j in range(3):
            _seg_dist(pts[0, i], pts[0, i + 1], pts[1, j], pts[1, j + 1], res)
            v[i, j] = res[0] - radii[0, i] - radii[1, j] - clearance
            s, t = res[1], res[2]
            for d in range(6):
                g[i, j, d] = 0.0
            # chain rule: point i + 1 of a and point j + 1 of b move with the tip (the
            # rcm does not); the jacobians of points 2 and 3 are the identity
            for side in range(2):
                w_lo = (1.0 - s) if side == 0 else -(1.0 - t)
                w_hi = s if side == 0 else -t
                lo = i if side == 0 else j
                for which in range(2):
                    point = lo + which
                    weight = w_lo if which == 0 else w_hi
                    if point == 0:
                        continue
                    for d in range(3):
                        if point == 1:
                            acc = 0.0
                            for c in range(3):
                                acc += weight * res[3 + c] * jac[side, c, d]
                        else:
                            acc = weight * res[3 + d]
                        g[i, j, 3 * side + d] += acc


def _instrument_all(x, rcm, z, toff, wl, radii, clearance, v, g, h):  # noqa: ANN001, ANN202
    """:func:`_instrument_eval` at ``x (6,)`` and the Hessians ``h (3, 3, 6, 6)`` by central
    differences of the gradients (:meth:`ssp_gym.safety.instruments.InstrumentPair.hessians`'
    steps), symmetrised."""
    _instrument_eval(x, rcm, z, toff, wl, radii, clearance, v, g)
    vp = np.empty((3, 3))
    gp = np.empty((3, 3, 6))
    gm = np.empty((3, 3, 6))
    xs = x.copy()
    raw = np.empty((3, 3, 6, 6))
    for col in range(6):
        step = 1e-6 * max(1.0, abs(x[col]))
        xs[col] = x[col] + step
        _instrument_eval(xs, rcm, z, toff, wl, radii, clearance, vp, gp)
        xs[col] = x[col] - step
        _instrument_eval(xs, rcm, z, toff, wl, radii, clearance, vp, gm)
        xs[col] = x[col]
        for i in range(3):
            for j in range(3):
                for r in range(6):
                    raw[i, j, r, col] = (gp[i, j, r] - gm[i, j, r]) / (2.0 * step)
    for i in range(3):
        for j in range(3):
            for r in range(6):
                for col in range(6):
                    h[i, j, r, col] = 0.5 * (raw[i, j, r, col] + raw[i, j, col, r])


if HAVE_NUMBA:
    _seg_dist = _compiled(_seg_dist)
    _instrument_eval = _compiled(_instrument_eval)
    instrument_all = _compiled(_instrument_all)
else:  # pragma: no cover
    instrument_all = _instrument_all


def _capsule_values(pa, ra, pb, rb, clearance, exempt, out):  # noqa: ANN001, ANN202
    """:func:`ssp_gym.safety.capsules.capsule_margin_values` of ``n`` chain pairs ``pa (n,
    Na + 1, 3)``, ``pb (n, Nb + 1, 3)`` into ``out (n, Na, Nb)`` (``exempt (Na, Nb)``: ``inf``
    there)."""
    res = np.empty(6)
    for k in range(pa.shape[0]):
        for i in range(ra.shape[0]):
            for j in range(rb.shape[0]):
                if exempt[i, j]:
                    out[k, i, j] = np.inf
                    continue
                _seg_dist(pa[k, i], pa[k, i + 1], pb[k, j], pb[k, j + 1], res)
                out[k, i, j] = res[0] - ra[i] - rb[j] - clearance


capsule_values = _compiled(_capsule_values) if HAVE_NUMBA else _capsule_values
