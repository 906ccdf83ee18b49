"""The fast numpy route of a trained :class:`~ssp_gym.dynamics.ControlAffineODE`.

The safety filter evaluates ``f(s)``, ``g(s)`` and their Jacobians every control step. A torch
call costs tens of microseconds in dispatch alone, so :class:`FastControlAffine` re-evaluates
the same float64 weights in numpy. The input normalisation is folded into the first layer and
the derivative scale into the last, so one state costs a handful of small BLAS calls.

Forward (one hidden layer shown, more are handled the same way)::

    h = W1' s + b1'          W1' = W1 / std (columns),  b1' = b1 - W1' mean
    z = GELU(h) = h * Phi(h) (exact erf form, torch's default ``nn.GELU()``)
    o = W2' z + b2'          W2', b2' = rows scaled by the derivative scale
    O = o.reshape(n, m + 1), f = O[:, 0],  g = O[:, 1:]

Jacobian (exact, forward mode): ``do/ds = W2' diag(GELU'(h)) W1'`` with
``GELU'(h) = Phi(h) + h phi(h)``; with ``J = (do/ds).reshape(n, m + 1, n)``,
``df/ds = J[:, 0]`` and ``dg/ds = J[:, 1:]``.

It satisfies :class:`ssp_gym.safety.protocols.ControlAffine`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from scipy.special import erf, ndtr

from ssp_gym import kernels
from ssp_gym.dynamics.angles import state_difference
from ssp_gym.dynamics.compat import check_spaces

if TYPE_CHECKING:
    from ssp_gym.dynamics.model import ControlAffineODE
    from ssp_gym.dynamics.uncertainty import ErrorBounds

__all__ = ["FastControlAffine"]

_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
_LOG_INV_SQRT_2PI = math.log(_INV_SQRT_2PI)


class FastControlAffine:
    """``sdot = f(s) + g(s) a`` in numpy (float64), with exact Jacobians.

    Build it with :meth:`ControlAffineODE.numpy() <ssp_gym.dynamics.ControlAffineODE.numpy>`
    or :meth:`from_model`. Single-state calls reuse preallocated buffers and return fresh arrays
    (safe to keep); batched calls ``(N, n)`` are vectorised.

    Attributes:
        n_state, n_action: ``n`` and ``m``.
        control_dt, substeps: the RK4 integration of :meth:`step`.
        angle_dims: state dimensions that are angles.
        state_indices, action_indices: the model's selection of env entries (for glue code).
        bounds: the model's :class:`~ssp_gym.dynamics.uncertainty.ErrorBounds` (or ``None``).
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        state_mean: np.ndarray,
        state_std: np.ndarray,
        deriv_scale: np.ndarray,
        n_action: int,
        control_dt: float = 0.1,
        substeps: int = 1,
        angle_dims: Sequence[int] = (),
        state_indices: Sequence[int] | None = None,
        action_indices: Sequence[int] | None = None,
        bounds: ErrorBounds | None = None,
        env_id: str | None = None,
        plant: dict[str, Any] | None = None,
        obs_dim: int | None = None,
        action_dim: int | None = None,
    ) -> None:
        if len(weights) != len(biases) or len(weights) < 2:
            raise ValueError("need matching weights/biases for >= 2 layers (>= 1 hidden)")
        mean = np.asarray(state_mean, dtype=np.float64)
        std = np.asarray(state_std, dtype=np.float64)
        scale = np.asarray(deriv_scale, dtype=np.float64)
        n = mean.shape[0]
        m = int(n_action)
        Ws = [np.array(w, dtype=np.float64) for w in weights]
        bs = [np.array(b, dtype=np.float64) for b in biases]
        if Ws[0].shape[1] != n or Ws[-1].shape[0] != n * (m + 1):
            raise ValueError(
                f"layer shapes {[w.shape for w in Ws]} do not fit n={n}, m={m} (output n + n*m)"
            )
        # Fold the input normalisation into layer 0 and the output scale into the last layer.
        W0 = Ws[0] / std[None, :]
        bs[0] = bs[0] - W0 @ mean
        Ws[0] = W0
        out_scale = np.repeat(scale, m + 1)
        Ws[-1] = Ws[-1] * out_scale[:, None]
        bs[-1] = bs[-1] * out_scale
        self._W = [np.ascontiguousarray(w) for w in Ws]
        self._b = [np.ascontiguousarray(b) for b in bs]
        self.n_state = int(n)
        self.n_action = m
        self.control_dt = float(control_dt)
        self.substeps = int(substeps)
        self.angle_dims = tuple(int(i) for i in angle_dims)
        self.state_indices = None if state_indices is None else tuple(state_indices)
        self.action_indices = None if action_indices is None else tuple(action_indices)
        self.bounds = bounds
        #: The task and plant the model was fitted on, and the env widths it was trained on
        #: (``None``: not recorded), as the torch model has them.
        self.env_id = env_id
        self.plant = plant
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        # Preallocated single-state buffers, one set per hidden layer.
        self._h = [np.empty(w.shape[0]) for w in self._W[:-1]]
        self._phi = [np.empty(w.shape[0]) for w in self._W[:-1]]
        self._z = [np.empty(w.shape[0]) for w in self._W[:-1]]
        self._dz = [np.empty(w.shape[0]) for w in self._W[:-1]]
        self._o = np.empty(n + n * m)
        self._s = np.empty(n)
        # one hidden layer (the shipped models): f, g and their Jacobians from one product
        # W_1 [z | diag(GELU'(h)) W_0] into these buffers (_fg_jacobian_one)
        self._one_hidden = len(self._W) == 2
        if self._one_hidden:
            width = self._W[0].shape[0]
            self._zj = np.empty((width, 1 + n))
            self._oj = np.empty((n * (m + 1), 1 + n))

    @classmethod
    def from_model(cls, model: ControlAffineODE) -> FastControlAffine:
        """Copy the weights of a torch :class:`~ssp_gym.dynamics.ControlAffineODE` into numpy on
        the CPU (from any device: a model trained on a GPU is evaluated here)."""
        def host(t: torch.Tensor) -> np.ndarray:
            return t.detach().cpu().double().numpy()

        linears = [mod for mod in model.net if isinstance(mod, torch.nn.Linear)]
        return cls(
            weights=[host(lin.weight) for lin in linears],
            biases=[host(lin.bias) for lin in linears],
            state_mean=host(model.state_mean),
            state_std=host(model.state_std),
            deriv_scale=host(model.deriv_scale),
            n_action=model.n_action,
            control_dt=model.control_dt,
            substeps=model.substeps,
            angle_dims=model.angle_dims,
            state_indices=model.state_indices,
            action_indices=model.action_indices,
            bounds=model.bounds,
            env_id=model.env_id,
            plant=model.plant,
            obs_dim=model.obs_dim,
            action_dim=model.action_dim,
        )

    def check_spaces(self, env_id: str | None, observation_space: Any, action_space: Any) -> None:
        """Raise ``ValueError`` unless the env's spaces fit the model's selections (the task and
        plant are compared by the safety filter, :func:`ssp_gym.dynamics.compat.plant_mismatch`).
        """
        if self.state_indices is None or self.action_indices is None:
            return
        check_spaces(self.state_indices, self.action_indices, self.obs_dim, self.action_dim,
                     observation_space, action_space)

    # ------------------------------------------------------------------ internals
    def _state(self, s: np.ndarray) -> np.ndarray:
        if s.shape != (self.n_state,):
            raise ValueError(f"state must have shape ({self.n_state},), got {s.shape}")
        self._s[:] = s
        return self._s

    def _forward1(self, s: np.ndarray, with_grad: bool) -> None:
        """Forward pass of one state into ``self._o`` (and GELU' into ``self._dz``)."""
        x = s
        for k in range(len(self._h)):
            h, phi, z = self._h[k], self._phi[k], self._z[k]
            np.dot(self._W[k], x, out=h)
            h += self._b[k]
            np.multiply(h, _INV_SQRT2, out=phi)
            erf(phi, out=phi)
            phi += 1.0
            phi *= 0.5  # phi = Phi(h)
            np.multiply(h, phi, out=z)
            if with_grad:
                dz = self._dz[k]
                np.multiply(h, h, out=dz)
                dz *= -0.5
                np.exp(dz, out=dz)
                dz *= h
                dz *= _INV_SQRT_2PI
                dz += phi  # GELU'(h) = Phi(h) + h phi(h)
            x = z
        np.dot(self._W[-1], x, out=self._o)
        self._o += self._b[-1]

    def _fg_jacobian_one(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`fg_jacobian` of one state for a one-hidden-layer network, in fewer numpy
        calls (the filter's hot path): ``h = W_0 s + b_0``, ``Phi(h)`` as ``ndtr``, and the
        output and its Jacobian together as ``W_1 [GELU(h) | diag(GELU'(h)) W_0]``."""
        n, m = self.n_state, self.n_action
        h, phi, t, zj, oj = self._h[0], self._phi[0], self._dz[0], self._zj, self._oj
        np.dot(self._W[0], s, out=h)
        np.add(h, self._b[0], out=h)
        ndtr(h, out=phi)  # Phi(h)
        np.multiply(h, phi, out=zj[:, 0])  # GELU(h) = h Phi(h)
        np.multiply(h, h, out=t)
        np.multiply(t, -0.5, out=t)
        np.add(t, _LOG_INV_SQRT_2PI, out=t)
        np.exp(t, out=t)  # the normal density at h
        np.multiply(t, h, out=t)
        np.add(t, phi, out=t)  # GELU'(h) = Phi(h) + h phi(h)
        np.multiply(self._W[0], t[:, None], out=zj[:, 1:])
        np.dot(self._W[1], zj, out=oj)
        o = oj[:, 0]
        o += self._b[1]
        o = o.reshape(n, m + 1)
        J = oj[:, 1:].reshape(n, m + 1, n)
        return o[:, 0].copy(), o[:, 1:].copy(), J[:, 0].copy(), J[:, 1:].copy()

    def _forward_batch(self, S: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        x = S
        dzs = []
        for k in range(len(self._h)):
            h = x @ self._W[k].T + self._b[k]
            Phi = 0.5 * (1.0 + erf(h * _INV_SQRT2))
            dzs.append(Phi + h * np.exp(-0.5 * h * h) * _INV_SQRT_2PI)
            x = h * Phi
        return x @ self._W[-1].T + self._b[-1], dzs

    # ------------------------------------------------------------------ ControlAffine API
    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``f(s)`` ``(n,)`` and ``g(s)`` ``(n, m)``; a batch ``(N, n)`` gives a leading ``N``."""
        s = np.asarray(s, dtype=np.float64)
        n, m = self.n_state, self.n_action
        if s.ndim == 1:
            self._forward1(self._state(s), with_grad=False)
            o = self._o.reshape(n, m + 1)
            return o[:, 0].copy(), o[:, 1:].copy()
        if s.ndim != 2 or s.shape[1] != n:
            raise ValueError(f"states must have shape ({n},) or (N, {n}), got {s.shape}")
        o, _ = self._forward_batch(s)
        o = o.reshape(-1, n, m + 1)
        return o[:, :, 0], o[:, :, 1:]

    def fg_jacobian(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``f, g, df/ds (n, n), dg/ds (n, m, n)`` (``[i, k, j] = d g_ik / d s_j``).

        A batch ``(N, n)`` gives a leading ``N`` axis on each.
        """
        s = np.asarray(s, dtype=np.float64)
        n, m = self.n_state, self.n_action
        if s.ndim == 1 and self._one_hidden:
            if kernels.JIT_ENABLED:  # one compiled call (the filter's hot path)
                return kernels.gelu_mlp1(self._W[0], self._b[0], self._W[1], self._b[1],
                                      self._state(s), n, m)
            return self._fg_jacobian_one(self._state(s))
        if s.ndim == 1:
            self._forward1(self._state(s), with_grad=True)
            # Forward-mode chain: J = W_L diag(dz_{L-1}) W_{L-1} ... diag(dz_0) W_0.
            J = self._W[0] * self._dz[0][:, None]
            for k in range(1, len(self._h)):
                J = (self._W[k] @ J) * self._dz[k][:, None]
            J = (self._W[-1] @ J).reshape(n, m + 1, n)
            o = self._o.reshape(n, m + 1)
            return o[:, 0].copy(), o[:, 1:].copy(), J[:, 0].copy(), J[:, 1:].copy()
        if s.ndim != 2 or s.shape[1] != n:
            raise ValueError(f"states must have shape ({n},) or (N, {n}), got {s.shape}")
        o, dzs = self._forward_batch(s)
        J = self._W[0][None, :, :] * dzs[0][:, :, None]
        for k in range(1, len(self._h)):
            J = np.einsum("ij,njk->nik", self._W[k], J) * dzs[k][:, :, None]
        J = np.einsum("ij,njk->nik", self._W[-1], J).reshape(-1, n, m + 1, n)
        o = o.reshape(-1, n, m + 1)
        return o[:, :, 0], o[:, :, 1:], J[:, :, 0], J[:, :, 1:]

    # ------------------------------------------------------------------ conveniences
    def derivative(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``f(s) + g(s) a`` (one state or a batch)."""
        f, g = self.fg(s)
        return f + np.einsum("...ij,...j->...i", g, np.asarray(a, dtype=np.float64))

    def step(self, s: np.ndarray, a: np.ndarray, dt: float | None = None) -> np.ndarray:
        """RK4 over ``dt`` (default ``control_dt``) with ``a`` held, as the torch model."""
        h = (self.control_dt if dt is None else float(dt)) / self.substeps
        s = np.asarray(s, dtype=np.float64)
        for _ in range(self.substeps):
            k1 = self.derivative(s, a)
            k2 = self.derivative(s + (0.5 * h) * k1, a)
            k3 = self.derivative(s + (0.5 * h) * k2, a)
            k4 = self.derivative(s + h * k3, a)
            s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return s

    def difference(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``a - b`` with the angle dimensions wrapped."""
        return state_difference(a, b, self.angle_dims)
