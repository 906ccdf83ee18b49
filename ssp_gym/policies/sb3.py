"""SB3 baselines (SAC, DDPG, TD3 with HER) and the safe file format of every SB3 policy.

:func:`make_sb3` builds an algorithm with the settings the paper's comparison implies (DEX's
shared ones: three 256-unit layers, learning rate 1e-3, gamma 0.99, tau 0.005, batch 128, buffer
1e5, HER "future" with 4 goals, Gaussian exploration noise 0.1 for the deterministic ones, the
observation standardised with demonstration statistics).

:class:`SB3Policy` wraps the trained actor for the common ``predict`` and stores it in the
package's policy file (``torch.load(weights_only=True)`` of the policy ``state_dict`` plus JSON
metadata; the spaces are rebuilt from JSON). SB3's own ``model.save`` zip also works for
resuming training: its tensors are read with ``weights_only=True`` too, but its ``data`` entry
(spaces, schedules, classes) is cloudpickled, so the policy file is what evaluation loads.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from ssp_gym.policies.base import Policy, read_policy_file, write_policy_file
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.networks import NormalizedGoalExtractor

__all__ = ["SB3_ALGOS", "SB3Policy", "make_sb3"]

#: Algorithms built on SB3 (``dex`` is :class:`ssp_gym.policies.DEX`).
SB3_ALGOS = ("dex", "sac", "ddpg", "td3")


def _policy_kwargs(demos: Demonstrations, net_arch: list[int]) -> dict[str, Any]:
    mean, std = demos.obs_stats()
    return {
        "net_arch": list(net_arch),
        "features_extractor_class": NormalizedGoalExtractor,
        "features_extractor_kwargs": {"mean": mean.tolist(), "std": std.tolist()},
    }


def make_sb3(
    algo: str,
    env: Any,
    demos: Demonstrations,
    *,
    seed: int | None = 0,
    tensorboard_log: str | None = None,
    net_arch: tuple[int, ...] = (256, 256, 256),
    **overrides: Any,
) -> Any:
    """A ready-to-``learn`` SB3 algorithm: ``"dex"``, ``"sac"``, ``"ddpg"`` or ``"td3"``.

    ``demos`` give DEX its expert and prefilled buffer; the baselines only take their
    observation statistics from them. ``overrides`` go to the algorithm's constructor.
    """
    from stable_baselines3 import DDPG, SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise
    from stable_baselines3.her import HerReplayBuffer

    from ssp_gym.policies.dex import DEX, AppliedActionMixin

    algo = algo.lower()
    if algo not in SB3_ALGOS:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; choose one of {SB3_ALGOS}")
    if algo == "dex":
        return DEX(env, demos, seed=seed, tensorboard_log=tensorboard_log, net_arch=net_arch,
                   **overrides)
    m = int(np.prod(env.action_space.shape))
    common: dict[str, Any] = {
        "learning_rate": 1e-3,
        "buffer_size": 100_000,
        "learning_starts": 1000,
        "batch_size": 128,
        "tau": 0.005,
        "gamma": 0.99,
        "replay_buffer_class": HerReplayBuffer,
        "replay_buffer_kwargs": {"n_sampled_goal": 4, "goal_selection_strategy": "future"},
        "policy_kwargs": _policy_kwargs(demos, list(net_arch)),
        "tensorboard_log": tensorboard_log,
        "seed": seed,
        "device": "cpu",
    }
    if algo != "sac":
        common["action_noise"] = NormalActionNoise(np.zeros(m), 0.1 * np.ones(m))
    common.update(overrides)
    base = {"sac": SAC, "ddpg": DDPG, "td3": TD3}[algo]
    # Under a safety filter the buffer keeps the applied action (see AppliedActionMixin).
    cls = type(base.__name__, (AppliedActionMixin, base), {"__module__": __name__})
    return cls("MultiInputPolicy", env, **common)


def _space_to_json(space: spaces.Space) -> dict[str, Any]:
    if isinstance(space, spaces.Dict):
        return {"type": "Dict", "spaces": {k: _space_to_json(v) for k, v in space.spaces.items()}}
    if isinstance(space, spaces.Box):
        return {"type": "Box", "low": space.low.tolist(), "high": space.high.tolist(),
                "dtype": str(space.dtype)}
    raise ValueError(f"cannot store a {type(space).__name__} space")


def _space_from_json(d: Mapping[str, Any]) -> spaces.Space:
    if d["type"] == "Dict":
        return spaces.Dict({k: _space_from_json(v) for k, v in d["spaces"].items()})
    if d["type"] == "Box":
        dtype = np.dtype(d["dtype"])
        return spaces.Box(np.asarray(d["low"], dtype=dtype), np.asarray(d["high"], dtype=dtype),
                          dtype=dtype)
    raise ValueError(f"unknown space type {d['type']!r}")


def _policy_class(algo: str) -> type:
    if algo == "sac":
        from stable_baselines3.sac.policies import MultiInputPolicy as SACMulti

        return SACMulti
    from stable_baselines3.td3.policies import MultiInputPolicy as TD3Multi

    return TD3Multi


class SB3Policy(Policy):
    """The actor of a trained SB3 algorithm behind the common interface.

    Args:
        algo: ``"dex"``, ``"sac"``, ``"ddpg"`` or ``"td3"``.
        sb3_policy: the algorithm's ``model.policy``.
        net_arch, n_critics: how it was built (stored for :meth:`load`).
    """

    def __init__(self, algo: str, sb3_policy: Any, net_arch: list[int], n_critics: int) -> None:
        if algo not in SB3_ALGOS:
            raise ValueError(f"unknown SB3 algorithm {algo!r}; choose one of {SB3_ALGOS}")
        self.algo = algo
        self.sb3_policy = sb3_policy
        self.net_arch = list(net_arch)
        self.n_critics = int(n_critics)

    @classmethod
    def from_model(cls, model: Any, algo: str) -> SB3Policy:
        """Wrap ``model`` (a trained SB3 algorithm) without copying it."""
        kwargs = model.policy_kwargs
        arch = kwargs.get("net_arch", [256, 256])
        if isinstance(arch, dict):
            arch = arch.get("pi", [256, 256])
        n_critics = kwargs.get("n_critics", 1 if algo in ("dex", "ddpg") else 2)
        return cls(algo, model.policy, list(arch), n_critics)

    def predict(
        self,
        observation: Mapping[str, Any],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """SB3's ``policy.predict`` (single or batched goal dicts)."""
        if not isinstance(observation, Mapping):
            raise ValueError("obs must be a goal dict")
        obs = {k: np.asarray(v, dtype=np.float64) for k, v in observation.items()}
        return self.sb3_policy.predict(obs, state, episode_start, deterministic)

    def _act(self, obs: dict[str, np.ndarray], deterministic: bool) -> np.ndarray:
        return self.sb3_policy.predict(obs, deterministic=deterministic)[0]

    def _metadata(self) -> dict[str, Any]:
        ext = self.sb3_policy.actor.features_extractor
        return {
            "observation_space": _space_to_json(self.sb3_policy.observation_space),
            "action_space": _space_to_json(self.sb3_policy.action_space),
            "net_arch": self.net_arch,
            "n_critics": self.n_critics,
            "feature_dim": int(ext.features_dim),
        }

    def _tensors(self) -> dict[str, Any]:
        return dict(self.sb3_policy.state_dict())

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the policy file (see the module docstring)."""
        return write_policy_file(path, self.algo, self._metadata(), self._tensors())

    @classmethod
    def _from_file(cls, meta: dict[str, Any], tensors: dict[str, Any]) -> SB3Policy:
        algo = meta["algo"]
        obs_space = _space_from_json(meta["observation_space"])
        act_space = _space_from_json(meta["action_space"])
        mean_key = next(k for k in tensors if k.endswith("features_extractor.norm.mean"))
        std_key = mean_key[: -len("mean")] + "std"
        kwargs: dict[str, Any] = {
            "net_arch": meta["net_arch"],
            "features_extractor_class": NormalizedGoalExtractor,
            "features_extractor_kwargs": {"mean": tensors[mean_key].tolist(),
                                          "std": tensors[std_key].tolist()},
        }
        if algo != "sac" or meta["n_critics"] != 2:
            kwargs["n_critics"] = meta["n_critics"]
        policy = _policy_class(algo)(obs_space, act_space, lambda _: 0.0, **kwargs)
        policy.load_state_dict(tensors)
        policy.set_training_mode(False)
        return cls(algo, policy, meta["net_arch"], meta["n_critics"])

    @staticmethod
    def _check_declared_layers(meta: dict[str, Any], tensors: dict[str, Any]) -> None:
        """``ValueError`` unless the file's ``net_arch`` and ``n_critics`` are those of its
        tensors (SB3 moves a policy between devices while building it, so it cannot be
        dry-run on the ``meta`` device; this reads the layer widths off the tensors instead,
        before anything is built)."""
        arch = [int(w) for w in meta["net_arch"]]
        actor = "actor.latent_pi." if meta["algo"] == "sac" else "actor.mu."

        def widths(prefix: str) -> list[int]:
            found = sorted(
                (int(k[len(prefix):].split(".")[0]), int(t.shape[0]))
                for k, t in tensors.items()
                if k.startswith(prefix) and k.endswith(".weight") and hasattr(t, "shape")
            )
            return [w for _, w in found]

        if widths(actor)[: len(arch)] != arch:
            raise ValueError(f"net_arch {arch} declared, but the actor's tensors have layers "
                             f"{widths(actor)}")
        critics = {k.split(".")[1] for k in tensors if k.startswith("critic.qf")}
        if len(critics) != int(meta["n_critics"]):
            raise ValueError(f"n_critics {meta['n_critics']} declared, but the tensors hold "
                             f"{len(critics)} critics")
        for qf in critics:
            if widths(f"critic.{qf}.")[: len(arch)] != arch:
                raise ValueError(f"net_arch {arch} declared, but critic {qf} has layers "
                                 f"{widths(f'critic.{qf}.')}")

    @classmethod
    def load(cls, path: str | os.PathLike[str], algo: str | None = None) -> SB3Policy:
        """Read an SB3 policy file; ``algo`` (when given) must match the stored one."""
        meta, tensors = read_policy_file(path, expected_algo=algo)
        if meta.get("algo") not in SB3_ALGOS:
            raise ValueError(f"{path} holds a {meta.get('algo')!r} policy, not an SB3 one")
        try:
            # declared layer sizes are checked against the tensors before they are allocated
            try:
                cls._check_declared_layers(meta, tensors)
            except ValueError as exc:
                raise ValueError(f"{path}: {exc}") from exc
            return cls._from_file(meta, tensors)
        except (KeyError, TypeError, RuntimeError, StopIteration) as exc:
            raise ValueError(f"{path}: the SB3 policy file is inconsistent: {exc}") from exc
