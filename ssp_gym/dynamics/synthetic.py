"""A synthetic control-affine system with known ``f`` and ``g`` (for tests and benchmarks).

State ``s = [x, y, yaw]`` (``yaw`` is an angle, reported wrapped to ``[-pi, pi)``), action
``a = [u_x, u_y, u_yaw]`` in ``[-1, 1]``::

    f(s) = [-0.6 x + 0.3 sin(2 y),  -0.6 y + 0.25 cos(x),  0.2 sin(x)]
    g(s) = [[0.8 + 0.2 tanh(y), 0.1,           0  ],
            [0.1 * x,           0.7 + 0.1 x^2, 0  ],
            [0,                 0,             1.2]]

The drift is a first-order lag towards a curved set point plus a nonlinear coupling, ``g``
depends on the state, and neither depends on ``yaw`` (so wrapping is harmless for the model
input). Demonstrations integrate the true system with 20 RK4 substeps per ``control_dt`` and a
random action held over each step, like the env's zero-order hold.
"""

from __future__ import annotations

import math

import numpy as np

from ssp_gym.data.episodes import Episode
from ssp_gym.dynamics.angles import wrap_angle

__all__ = ["SyntheticSystem", "generate_synthetic_episodes"]


class SyntheticSystem:
    """The known system above; satisfies :class:`ssp_gym.safety.protocols.ControlAffine`."""

    n_state = 3
    n_action = 3
    angle_dims = (2,)

    def fg(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """True ``f(s)`` and ``g(s)`` (one state or a batch)."""
        s = np.asarray(s, dtype=np.float64)
        x, y = s[..., 0], s[..., 1]
        f = np.stack([-0.6 * x + 0.3 * np.sin(2 * y), -0.6 * y + 0.25 * np.cos(x),
                      0.2 * np.sin(x)], axis=-1)
        g = np.zeros(s.shape[:-1] + (3, 3))
        g[..., 0, 0] = 0.8 + 0.2 * np.tanh(y)
        g[..., 0, 1] = 0.1
        g[..., 1, 0] = 0.1 * x
        g[..., 1, 1] = 0.7 + 0.1 * x**2
        g[..., 2, 2] = 1.2
        return f, g

    def fg_jacobian(
        self, s: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """True ``f, g, df/ds, dg/ds`` for one state."""
        s = np.asarray(s, dtype=np.float64)
        x, y = s[0], s[1]
        f, g = self.fg(s)
        df = np.array([[-0.6, 0.6 * math.cos(2 * y), 0.0],
                       [-0.25 * math.sin(x), -0.6, 0.0],
                       [0.2 * math.cos(x), 0.0, 0.0]])
        dg = np.zeros((3, 3, 3))
        dg[0, 0, 1] = 0.2 * (1.0 - math.tanh(y) ** 2)
        dg[1, 0, 0] = 0.1
        dg[1, 1, 0] = 0.2 * x
        return f, g, df, dg

    def derivative(self, s: np.ndarray, a: np.ndarray) -> np.ndarray:
        """``f(s) + g(s) a``."""
        f, g = self.fg(s)
        return f + np.einsum("...ij,...j->...i", g, a)

    def step(self, s: np.ndarray, a: np.ndarray, dt: float, substeps: int = 20) -> np.ndarray:
        """Accurate integration (RK4, ``substeps``) with ``a`` held; angles not wrapped."""
        h = dt / substeps
        for _ in range(substeps):
            k1 = self.derivative(s, a)
            k2 = self.derivative(s + 0.5 * h * k1, a)
            k3 = self.derivative(s + 0.5 * h * k2, a)
            k4 = self.derivative(s + h * k3, a)
            s = s + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        return s


def generate_synthetic_episodes(
    num_episodes: int = 100,
    steps: int = 100,
    control_dt: float = 0.1,
    seed: int = 0,
    noise_std: float = 0.0,
) -> list[Episode]:
    """Roll out :class:`SyntheticSystem` under random held actions.

    Starts are uniform in ``[-1, 1]^2 x [-pi, pi)``; each action is uniform in ``[-1, 1]^3``
    and held for one ``control_dt``. All episodes are integrated together (vectorised).
    ``noise_std`` adds Gaussian measurement noise to the recorded observations.
    """
    if num_episodes < 1 or steps < 1:
        raise ValueError("need at least one episode of at least one step")
    rng = np.random.default_rng(seed)
    system = SyntheticSystem()
    s = np.concatenate(
        [rng.uniform(-1, 1, (num_episodes, 2)), rng.uniform(-math.pi, math.pi, (num_episodes, 1))],
        axis=1,
    )
    actions = rng.uniform(-1.0, 1.0, (num_episodes, steps, 3))
    traj = np.empty((num_episodes, steps + 1, 3))
    traj[:, 0] = s
    for t in range(steps):
        s = system.step(s, actions[:, t], control_dt)
        traj[:, t + 1] = s
    traj[..., 2] = wrap_angle(traj[..., 2])
    if noise_std > 0:
        traj = traj + rng.normal(0.0, noise_std, traj.shape)
    return [Episode(traj[i], actions[i], episode_id=i) for i in range(num_episodes)]
