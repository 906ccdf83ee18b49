"""Robust CBF rows ``G a <= h`` for control-affine dynamics ``sdot = f(s) + g(s) a + eps``.

The paper's robust condition for a barrier ``b`` is::

    min_{y in Y(s)} [ L_f b(y) + L_g b(y) a - |db/dy| E_sdot + gamma b(y) ] >= 0,
    Y(s) = [s - e_s, s + e_s]  (the true state lies within e_s of the observed/predicted one).

How this module turns it into linear rows (all derivatives at the observed state ``s``):

1. **Model error (dual norms).** With a per-dimension bound ``|eps_i| <= e_sdot_i`` the worst
   case of ``grad b . eps`` is ``-|grad b|^T e_sdot`` (``dual="elementwise"``, sound and the
   tightest). The paper's scalar form ``||grad b||_inf * E_sdot`` with ``E_sdot`` a bound on
   ``||eps||_1`` is available as ``dual="l1"`` (also sound, by Hoelder; looser when the error is
   spread over dimensions).
2. **Minimum over the box.** Write the robust expression as ``c(y, a) = c0(y) + c1(y) . a``.
   Its first-order Taylor expansion around ``s`` is bounded below over the box of half-width
   ``r`` by ``c(s, a) - sigma(s)^T r`` with the sensitivity::

       sigma = |J0| + |H_b| e_sdot + |J1| a_bar,
       J0 = H_b f + (df/ds)^T grad b + gamma grad b,   J1[:, k] = H_b g_k + (dg_k/ds)^T grad b,

   where ``H_b`` is the barrier Hessian and ``a_bar = max(|a_low|, |a_high|)`` bounds the action
   (the ``|J1| a_bar`` term keeps the row linear in ``a``: ``|J1 a| <= |J1| |a| <= |J1| a_bar``;
   ``|H_b| e_sdot`` bounds the change of ``|grad b|^T e_sdot``). The exact minimum differs from
   this bound only by the second-order Taylor remainder; ``curvature`` (a bound ``kappa`` on the
   magnitude of the Hessian of ``c`` in ``y`` over the box, default 0) adds
   ``kappa ||r||^2 / 2`` and makes the bound rigorous. Guarantee: the row implies the robust
   condition exactly when ``c`` is affine in ``y`` over the box, up to ``O(||r||^2)``
   otherwise, and rigorously for ``kappa`` >= the true curvature.
3. **Sampled data (zero-order hold).** The action is computed at ``t_k`` and held for ``dt``.
   During ``[t_k, t_k + dt]`` the true state moves at most ``r_drift = dt (|f| + |g| a_bar +
   e_sdot)`` per dimension away from its value at ``t_k``. The rows are imposed on the box
   enlarged by this drift, ``r = e_s + r_drift``: then ``db/dt + gamma b >= 0`` holds at *every*
   instant of the interval (not only at samples) for the held action, so ``b(t) >=
   b(t_k) exp(-gamma (t - t_k)) >= 0`` in continuous time, whatever the physics substeps.
   ``dt = 0`` gives the purely continuous-time condition.

The rows returned are ``G = -L_g b(s)`` and
``h = L_f b(s) - disturbance + gamma b(s) - sigma^T r - kappa ||r||^2 / 2``.

4. **Actuator gain (optional).** If the plant applies ``k g(s) a`` for an unknown scalar gain
   ``k`` in ``[1, k_max]`` (an actuator stronger than the model; a weaker one is covered by the
   error bounds), the condition must hold at every ``k``: ``k G a <= h``. It is affine in ``k``,
   so its two end points suffice, and since ``G`` and ``k G`` point the same way their
   intersection is one row with the same ``G``: ``G a <= h / k_max`` where ``h >= 0`` (the
   stronger gain moves the tool further towards the zone), ``G a <= h`` where ``h < 0`` (there
   the model's gain is the binding end: reaching safety takes the most action with it)
   (:func:`gain_robust_h`). ``a = 0`` stays feasible wherever it was. The box terms that bound
   the control part (``|J1| a_bar``, the drift ``|g| a_bar``) take ``k_max a_bar``.
"""

from __future__ import annotations

import numpy as np

from ssp_gym import kernels

__all__ = ["robust_cbf_rows", "robust_cbf_rows_single", "SingleRowBuilder", "gain_robust_h",
           "lie_derivative_rows"]


def lie_derivative_rows(
    grad: np.ndarray, f: np.ndarray, g: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``L_f b`` ``(N, r)`` and ``L_g b`` ``(N, r, m)`` from gradients ``(N, r, n)``.

    >>> import numpy as np
    >>> lf, lg = lie_derivative_rows(np.ones((1, 1, 2)), np.array([[1.0, 2.0]]), np.eye(2)[None])
    >>> lf.tolist(), lg.tolist()
    ([[3.0]], [[[1.0, 1.0]]])
    """
    lf = np.matmul(grad, f[:, :, None])[:, :, 0]
    lg = np.matmul(grad, g)
    return lf, lg


def gain_robust_h(h: np.ndarray, gain_max: float) -> np.ndarray:
    """The right-hand sides ``h`` of rows ``G a <= h`` made to hold for every actuator gain
    ``k`` in ``[1, gain_max]`` on the control term (module docstring, point 4): ``h / gain_max``
    where ``h >= 0``, ``h`` elsewhere. Returns a new array. ``gain_max`` may be an array
    ``(N,)``, one gain per system of rows ``h (N, r)``.

    >>> import numpy as np
    >>> gain_robust_h(np.array([3.0, -1.0]), 1.5).tolist()
    [2.0, -1.0]
    """
    if isinstance(gain_max, np.ndarray):  # one gain per system of a batch: h (N, r)
        if not np.all(gain_max >= 1.0):
            raise ValueError(f"gain_max must be >= 1, got {gain_max!r}")
        return np.where(h > 0.0, h * (1.0 / gain_max)[:, None], h)
    if not gain_max >= 1.0:
        raise ValueError(f"gain_max must be >= 1, got {gain_max!r}")
    return np.where(h > 0.0, h * (1.0 / gain_max), h)


def _times(mat: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """``mat @ vec`` over the last axis of ``mat (N, ..., k)``: ``vec (k,)`` shared by the
    batch, or ``vec (N, k)`` one per system (row ``i`` of ``mat`` times ``vec[i]``)."""
    if vec.ndim == 1:
        return mat @ vec
    shape = (vec.shape[0],) + (1,) * (mat.ndim - 3) + (vec.shape[1], 1)
    return np.matmul(mat, vec.reshape(shape))[..., 0]


def robust_cbf_rows(
    b: np.ndarray,
    grad: np.ndarray,
    hess: np.ndarray | None,
    f: np.ndarray,
    g: np.ndarray,
    df: np.ndarray | None = None,
    dg: np.ndarray | None = None,
    *,
    gamma: float,
    e_sdot: np.ndarray | None = None,
    e_s: np.ndarray | None = None,
    action_bound: np.ndarray | None = None,
    dt: float = 0.0,
    curvature: float = 0.0,
    dual: str = "elementwise",
    e_sdot_l1: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear rows ``G a <= h`` of the robust sampled-data CBF condition (see module docstring).

    Shapes: ``b (N, r)``, ``grad (N, r, n)``, ``hess (N, r, n, n)``, ``f (N, n)``,
    ``g (N, n, m)``, ``df (N, n, n)``, ``dg (N, n, m, n)``; returns ``G (N, r, m)``, ``h (N, r)``.
    ``hess``, ``df``, ``dg`` may be ``None`` only when no state box is needed
    (``e_s = 0`` and ``dt = 0``). ``e_sdot``, ``e_s`` (``(n,)``) and ``action_bound``
    (``(m,)``) are shared by the batch, or given per system (``(N, n)``, ``(N, m)``: each sub-env
    of a vector filter with its own adapted bounds and actuator gain).

    >>> import numpy as np
    >>> # single integrator in 1-D, barrier b = x (safe x >= 0), at x = 1, gamma = 2:
    >>> G, h = robust_cbf_rows(np.array([[1.0]]), np.array([[[1.0]]]), None,
    ...                        np.zeros((1, 1)), np.ones((1, 1, 1)), gamma=2.0)
    >>> G.tolist(), h.tolist()  # -a <= 2, i.e. a >= -2
    ([[[-1.0]]], [[2.0]])
    """
    lf, lg = lie_derivative_rows(grad, f, g)
    h = lf + gamma * b
    abs_grad = np.abs(grad)
    if dual == "elementwise":
        if e_sdot is not None:
            h -= _times(abs_grad, e_sdot)
    elif dual == "l1":
        if e_sdot_l1 is not None:
            e1 = e_sdot_l1
        elif e_sdot is None:
            e1 = 0.0
        else:  # (N, 1) per system, broadcast over the rows
            e1 = e_sdot.sum(axis=-1, keepdims=True) if e_sdot.ndim == 2 else e_sdot.sum()
        h -= abs_grad.max(axis=2) * e1
    else:
        raise ValueError(f"dual must be 'elementwise' or 'l1', got {dual!r}")

    need_box = (e_s is not None and np.any(e_s > 0)) or dt > 0
    if need_box:
        if hess is None or df is None or dg is None:
            raise ValueError(
                "state uncertainty e_s > 0 or dt > 0 needs the barrier Hessian and the dynamics "
                "Jacobians df, dg (use model.fg_jacobian)"
            )
        n = f.shape[1]
        abar = np.zeros(g.shape[2]) if action_bound is None else action_bound
        # J0 = H f + df^T grad + gamma grad                                    (N, r, n)
        j0 = np.matmul(hess, f[:, None, :, None])[..., 0]
        j0 += np.matmul(grad, df)
        j0 += gamma * grad
        sens = np.abs(j0)
        abs_h = np.abs(hess)
        if e_sdot is not None:
            if dual == "elementwise":
                sens += _times(abs_h, e_sdot)
            else:
                sens += abs_h.max(axis=2) * (np.asarray(e1)[..., None] if np.ndim(e1) else e1)
        # J1[..., j, k] = (H g)[j, k] + sum_i grad_i dg[i, k, j]                (N, r, n, m)
        j1 = np.matmul(hess, g[:, None])
        dg_t = dg.transpose(0, 1, 3, 2).reshape(dg.shape[0], n, -1)  # (N, i, j*m)
        j1 += np.matmul(grad, dg_t).reshape(j1.shape)
        sens += _times(np.abs(j1), abar)
        radius = np.zeros_like(f) if e_s is None else np.broadcast_to(e_s, f.shape).copy()
        if dt > 0:
            speed = np.abs(f) + _times(np.abs(g), abar)
            if e_sdot is not None:
                speed += e_sdot
            radius += dt * speed
        h -= np.matmul(sens, radius[:, :, None])[..., 0]
        if curvature > 0:
            h -= 0.5 * curvature * np.einsum("ij,ij->i", radius, radius)[:, None]
    return -lg, h


def robust_cbf_rows_single(
    b: np.ndarray,
    grad: np.ndarray,
    hess: np.ndarray | None,
    f: np.ndarray,
    g: np.ndarray,
    df: np.ndarray | None = None,
    dg: np.ndarray | None = None,
    *,
    gamma: float,
    e_sdot: np.ndarray | None = None,
    e_s: np.ndarray | None = None,
    action_bound: np.ndarray | None = None,
    dt: float = 0.0,
    curvature: float = 0.0,
    dual: str = "elementwise",
    e_sdot_l1: float | None = None,
    need_box: bool | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`robust_cbf_rows` for one system (no leading ``N`` axis), with fewer numpy calls.

    Shapes: ``b (r,)``, ``grad (r, n)``, ``hess (r, n, n)``, ``f (n,)``, ``g (n, m)``,
    ``df (n, n)``, ``dg (n, m, n)``; returns ``G (r, m)``, ``h (r,)``. Same mathematics, same
    result (a test checks it). ``need_box`` (whether ``e_s > 0`` or ``dt > 0``) may be passed
    precomputed. The single-step filter keeps a :class:`SingleRowBuilder` instead, which
    computes the per-filter constants once.
    """
    n, m = g.shape
    builder = SingleRowBuilder(
        n,
        m,
        gamma=gamma,
        e_sdot=e_sdot,
        e_s=e_s,
        action_bound=action_bound,
        dt=dt,
        curvature=curvature,
        dual=dual,
        e_sdot_l1=e_sdot_l1,
        need_box=need_box,
    )
    return builder(b, grad, hess, f, g, df, dg)


class SingleRowBuilder:
    """The rows of :func:`robust_cbf_rows_single` with the per-filter constants precomputed.

    Built once for a state size ``n``, action size ``m`` and the filter's settings; calling it
    with ``b, grad, hess, f, g, df, dg`` (shapes as in :func:`robust_cbf_rows_single`) returns
    ``G (r, m)`` and ``h (r,)``. The constants (the ``[1, a_bar]`` weights of
    ``|J0| + |J1| a_bar``, ``gamma I`` folded into ``df``, ``e_s + dt e_sdot`` and ``dt [1,
    a_bar]`` of the drift radius ``r = e_s + dt (|f| + |g| a_bar + e_sdot)``) are what would
    otherwise be rebuilt every step; the mathematics is that of :func:`robust_cbf_rows` (a test
    compares them). Settings are frozen: build a new one when ``e_sdot``, ``e_s`` etc. change.
    """

    def __init__(
        self,
        n: int,
        m: int,
        *,
        gamma: float,
        e_sdot: np.ndarray | None = None,
        e_s: np.ndarray | None = None,
        action_bound: np.ndarray | None = None,
        dt: float = 0.0,
        curvature: float = 0.0,
        dual: str = "elementwise",
        e_sdot_l1: float | None = None,
        need_box: bool | None = None,
    ) -> None:
        if dual not in ("elementwise", "l1"):
            raise ValueError(f"dual must be 'elementwise' or 'l1', got {dual!r}")
        self.n, self.m = n, m
        self.gamma = float(gamma)
        self.dual = dual
        self.e_sdot = None if e_sdot is None else np.array(e_sdot, dtype=float)  # frozen
        self.e1 = 0.0
        if dual == "l1":
            self.e1 = float(
                e_sdot_l1 if e_sdot_l1 is not None else (0.0 if e_sdot is None else e_sdot.sum())
            )
        if need_box is None:
            need_box = (e_s is not None and bool(np.any(np.asarray(e_s) > 0))) or dt > 0
        self.need_box = bool(need_box)
        self.curvature = float(curvature)
        weights = np.zeros(1 + m)  # [1, a_bar]: |J0| + |J1| a_bar in one product
        weights[0] = 1.0
        if action_bound is not None:
            weights[1:] = action_bound
        self._weights = weights
        self._gamma_eye = self.gamma * np.eye(n)
        self.dt = float(dt)
        radius = np.zeros(n) if e_s is None else np.broadcast_to(e_s, (n,)).astype(float)
        if self.dt > 0 and self.e_sdot is not None:
            radius = radius + self.dt * self.e_sdot
        self._radius0 = radius  # e_s + dt e_sdot; the drift adds dt (|f| + |g| a_bar)
        self._dt_weights = self.dt * weights
        self._fg = np.empty((n, 1 + m))
        # the fused path (elementwise dual with e_sdot, state box): [hess | grad] stacked as
        # hg (r, n + 1, n) so one product gives [H f | H g] and [L_f b | L_g b], and
        # D (n, n + 1, 1 + m), D[i, j] = [df_ij + gamma delta_ij | dg[i, :, j]], D[:, n] = 0,
        # one product the (df, dg) terms of J0 and J1
        self.fused = self.need_box and dual == "elementwise" and self.e_sdot is not None
        self._d = np.zeros((n, n + 1, 1 + m))
        self._d_f = self._d[:, :n, 0]
        self._d_g = self._d[:, :n, 1:]
        self._d_flat = self._d.reshape(n, (n + 1) * (1 + m))
        self._rad = np.zeros(n + 1)  # [radius, 0]: the 0 drops the unused row n of J
        self._rad[:n] = radius
        self._rad_n = self._rad[:n]

    def __call__(
        self,
        b: np.ndarray,
        grad: np.ndarray,
        hess: np.ndarray | None,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray | None = None,
        dg: np.ndarray | None = None,
        hg: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """``G (r, m)``, ``h (r,)``. ``hg`` (optional): ``hess`` and ``grad`` stacked as
        ``(r, n + 1, n)`` (``hg[:, :n] = hess``, ``hg[:, n] = grad``), as the filter's buffers
        hold them; saves a copy."""
        if self.fused and hess is not None and df is not None and dg is not None:
            if hg is None:
                hg = np.concatenate((hess, grad[:, None, :]), axis=1)
            return self._fused(b, hg, f, g, df, dg)
        n, m = self.n, self.m
        fg = self._fg  # [f | g]: one matmul gives L_f b and L_g b, another H f and H g
        fg[:, 0] = f
        fg[:, 1:] = g
        lie = grad @ fg
        h = self.gamma * b
        h += lie[:, 0]
        e_sdot = self.e_sdot
        elementwise = self.dual == "elementwise"
        if e_sdot is not None or not elementwise:
            abs_grad = np.abs(grad)
            h -= (abs_grad @ e_sdot) if elementwise else abs_grad.max(axis=1) * self.e1
        if self.need_box:
            if hess is None or df is None or dg is None:
                raise ValueError(
                    "state uncertainty e_s > 0 or dt > 0 needs the barrier Hessian and the "
                    "dynamics Jacobians df, dg (use model.fg_jacobian)"
                )
            jac = hess @ fg  # (r, n, 1 + m): [H f | H g]
            jac[:, :, 0] += grad @ (df + self._gamma_eye)  # + df^T grad + gamma grad
            # sum_i grad_i dg[i, k, j] without copying dg: (r, m, n) viewed as (r, n, m)
            jac[:, :, 1:] += (grad @ dg.reshape(n, m * n)).reshape(-1, m, n).transpose(0, 2, 1)
            sens = np.abs(jac) @ self._weights
            if e_sdot is not None:
                abs_h = np.abs(hess)
                sens += (abs_h @ e_sdot) if elementwise else abs_h.max(1) * self.e1
            if self.dt > 0:
                radius = np.abs(fg) @ self._dt_weights  # dt (|f| + |g| a_bar)
                radius += self._radius0
            else:
                radius = self._radius0
            h -= sens @ radius
            if self.curvature > 0:
                h -= 0.5 * self.curvature * float(radius @ radius)
        return -lie[:, 1:], h

    def _fused(
        self,
        b: np.ndarray,
        hg: np.ndarray,
        f: np.ndarray,
        g: np.ndarray,
        df: np.ndarray,
        dg: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The rows with ``hg = [hess | grad]`` (see ``__init__``): fewer numpy calls, or one
        compiled call (:func:`ssp_gym.kernels.fused_rows`, the same sums in loops)."""
        if kernels.JIT_ENABLED:
            return kernels.fused_rows(b, hg, f, g, df, dg, self.gamma, self._weights, self.e_sdot,
                                   self.dt, self._dt_weights, self._radius0, self.curvature)
        n = self.n
        fg = self._fg
        fg[:, 0] = f
        fg[:, 1:] = g
        jac = hg @ fg  # (r, n + 1, 1 + m): rows :n [H f | H g], row n [L_f b | L_g b]
        np.add(df, self._gamma_eye, out=self._d_f)
        self._d_g[...] = dg.transpose(0, 2, 1)
        # + [df^T grad + gamma grad | sum_i grad_i dg[i, k, :]] on rows :n (row n gets 0)
        jac += (hg[:, n] @ self._d_flat).reshape(jac.shape)
        sens = np.abs(jac) @ self._weights  # |J0| + |J1| a_bar (row n unused)
        err = np.abs(hg) @ self.e_sdot  # |H| e_sdot, and |grad b|^T e_sdot in column n
        sens += err
        rad = self._rad
        if self.dt > 0:
            np.add(np.abs(fg) @ self._dt_weights, self._radius0, out=self._rad_n)
        h = self.gamma * b
        h += jac[:, n, 0]
        h -= err[:, n]
        h -= sens @ rad  # rad[n] = 0
        if self.curvature > 0:
            h -= 0.5 * self.curvature * float(rad @ rad)
        return -jac[:, n, 1:], h
