"""SB3 baselines (SAC, DDPG, TD3 with HER; PPO) and the safe file format of every SB3 policy.

:func:`make_sb3` builds an algorithm with the settings the paper's comparison implies (DEX's
shared ones: three 256-unit layers, learning rate 1e-3, gamma 0.99, tau 0.005, batch 128, buffer
1e5, HER "future" with 4 goals, Gaussian exploration noise 0.1 for the deterministic ones, the
observation standardised with demonstration statistics).

:class:`SB3Policy` wraps the trained actor for the common ``predict`` and stores it in the
package's policy file (``torch.load(weights_only=True)`` of the policy ``state_dict`` plus JSON
metadata; the spaces are rebuilt from JSON). SB3's own ``model.save`` zip also works for
resuming training: its tensors are read with ``weights_only=True`` too, but its ``data`` entry
(spaces, schedules, classes) is cloudpickled, so the policy file is what evaluation loads.
:func:`export_sb3_zip` turns a policy file into such a zip (``ssp-gym export``, ``ssp-gym
train --sb3-zip``), for users who load models with SB3's own ``SAC.load`` / ``PPO.load``.

PPO (``"ppo"``) trains on-policy from a vector env of ``n_envs`` sub-envs (see
:mod:`ssp_gym.policies.ppo`); it uses SB3's ``MultiInputPolicy`` with the same standardised
goal-dict features.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3 import DDPG, PPO, SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import MultiInputActorCriticPolicy
from stable_baselines3.her import HerReplayBuffer
from stable_baselines3.sac.policies import MultiInputPolicy as SACMulti
from stable_baselines3.td3.policies import MultiInputPolicy as TD3Multi

from ssp_gym.devices import DeviceSpec, resolve_device
from ssp_gym.outputs import atomic_write, check_output_file
from ssp_gym.policies.base import Policy, read_policy_file
from ssp_gym.policies.demos import Demonstrations
from ssp_gym.policies.dex import DEX, AppliedActionMixin
from ssp_gym.policies.networks import NormalizedGoalExtractor
from ssp_gym.validation import check_annotated, check_bool

__all__ = ["SB3_ALGOS", "SB3Policy", "export_sb3_zip", "make_sb3"]

#: Algorithms built on SB3 (``dex`` is :class:`ssp_gym.policies.DEX`).
SB3_ALGOS = ("dex", "sac", "ddpg", "td3", "ppo")
#: PPO's settings in :func:`make_sb3` (SB3's defaults, with rollouts sized for 100-step
#: episodes over a few sub-envs).
PPO_DEFAULTS: dict[str, Any] = {"learning_rate": 3e-4, "n_steps": 256, "batch_size": 256,
                                "n_epochs": 10, "gamma": 0.99, "gae_lambda": 0.95}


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
    device: DeviceSpec = "auto",
    **overrides: Any,
) -> Any:
    """A ready-to-``learn`` SB3 algorithm: ``"dex"``, ``"sac"``, ``"ddpg"``, ``"td3"`` or
    ``"ppo"`` (:data:`PPO_DEFAULTS`; ``env`` may be an SB3 ``VecEnv`` of several sub-envs).

    ``demos`` give DEX its expert and prefilled buffer; the baselines only take their
    observation statistics from them. ``env`` may be a ``VecEnv`` of several envs (the
    baselines then do one update per collected transition, as with one env). ``overrides``
    go to the algorithm's constructor, except ``store_action`` (``"nominal"``, default, or
    ``"applied"``; off-policy algorithms only): which action their buffer keeps under a safety
    filter (:class:`~ssp_gym.policies.dex.AppliedActionMixin`). ``device``: where the networks
    train (SB3's ``device``, resolved by :func:`~ssp_gym.devices.resolve_device`: ``"auto"`` is
    CUDA, else MPS, else the CPU).
    """
    check_annotated(make_sb3, locals())
    algo = algo.lower()
    if algo not in SB3_ALGOS:
        raise ValueError(f"unknown SB3 algorithm {algo!r}; choose one of {SB3_ALGOS}")
    dev = resolve_device(device)
    if algo == "ppo":
        if "store_action" in overrides:
            raise ValueError("store_action is for the off-policy algorithms (a replay buffer); "
                             "PPO learns from its own rollouts")

        settings: dict[str, Any] = {**PPO_DEFAULTS, "seed": seed, "device": dev,
                                    "tensorboard_log": tensorboard_log,
                                    "policy_kwargs": _policy_kwargs(demos, list(net_arch))}
        settings.update(overrides)
        return PPO("MultiInputPolicy", env, **settings)
    store_action = overrides.pop("store_action", "nominal")
    if algo == "dex":
        model = DEX(env, demos, seed=seed, tensorboard_log=tensorboard_log, net_arch=net_arch,
                    device=dev, **overrides)
        model.set_store_action(store_action)
        return model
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
        "device": dev,
    }
    if algo != "sac":
        common["action_noise"] = NormalActionNoise(np.zeros(m), 0.1 * np.ones(m))
    n_envs = int(getattr(env, "num_envs", 1))
    if n_envs > 1:
        common["gradient_steps"] = n_envs  # one update per transition, as with one env
    common.update(overrides)
    base = {"sac": SAC, "ddpg": DDPG, "td3": TD3}[algo]
    # Under a safety filter the buffer keeps the nominal or the applied action
    # (AppliedActionMixin).
    cls = type(base.__name__, (AppliedActionMixin, base), {"__module__": __name__})
    model = cls("MultiInputPolicy", env, **common)
    model.set_store_action(store_action)
    return model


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
    if algo == "ppo":
        return MultiInputActorCriticPolicy
    if algo == "sac":
        return SACMulti
    return TD3Multi


class SB3Policy(Policy):
    """The actor of a trained SB3 algorithm behind the common interface.

    Args:
        algo: ``"dex"``, ``"sac"``, ``"ddpg"``, ``"td3"`` or ``"ppo"``.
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
        owner = self.sb3_policy if self.algo == "ppo" else self.sb3_policy.actor
        ext = owner.features_extractor
        return {
            "observation_space": _space_to_json(self.sb3_policy.observation_space),
            "action_space": _space_to_json(self.sb3_policy.action_space),
            "net_arch": self.net_arch,
            "n_critics": self.n_critics,
            "feature_dim": int(ext.features_dim),
        }

    def _tensors(self) -> dict[str, Any]:
        return dict(self.sb3_policy.state_dict())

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
        if algo != "ppo" and (algo != "sac" or meta["n_critics"] != 2):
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
        actor = {"sac": "actor.latent_pi.", "ppo": "mlp_extractor.policy_net."}.get(
            meta["algo"], "actor.mu.")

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
        if meta["algo"] == "ppo":
            if widths("mlp_extractor.value_net.") != arch:
                raise ValueError(f"net_arch {arch} declared, but the value net has layers "
                                 f"{widths('mlp_extractor.value_net.')}")
            return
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
            policy = cls._from_file(meta, tensors)
        except (KeyError, TypeError, RuntimeError, StopIteration) as exc:
            raise ValueError(f"{path}: the SB3 policy file is inconsistent: {exc}") from exc
        policy.identity = meta.get("identity")
        return policy


class _SpacesOnlyEnv(gym.Env):
    """An env with the policy's spaces only: what an SB3 algorithm needs to be constructed
    around a trained policy for saving (it is never stepped)."""

    def __init__(self, observation_space: spaces.Space, action_space: spaces.Space) -> None:
        self.observation_space = observation_space
        self.action_space = action_space

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        raise RuntimeError("this env only carries spaces; make the real env to run the model")

    def step(self, action: Any) -> Any:
        raise RuntimeError("this env only carries spaces; make the real env to run the model")


def export_sb3_zip(policy_file: str | os.PathLike[str], out: str | os.PathLike[str], *,
                   overwrite: bool = False) -> Path:
    """Write the SB3 policy in ``policy_file`` as an SB3 model zip that SB3 itself loads.

    ``sac`` / ``td3`` / ``ddpg`` / ``ppo`` files load with ``SAC.load`` / ``TD3.load`` /
    ``DDPG.load`` / ``PPO.load``; a ``dex`` file (DDPG-like, one critic) with ``TD3.load``.
    The zip holds the trained networks and the algorithm's default training settings (no
    replay buffer, no HER settings): load it to predict or to fine-tune with your own
    settings (``SAC.load(path, env=env, ...)``). Observations keep being standardised inside
    the policy (:class:`~ssp_gym.policies.networks.NormalizedGoalExtractor`, importable
    from ssp-gym, which SB3 needs to rebuild it). The zip's ``data`` entry is cloudpickled, as
    every SB3 zip: load only files you trust; the policy file stays the safe format.

    ``out`` is checked before anything is loaded: an existing file is refused unless
    ``overwrite``, and a folder or an unwritable place raises at once; the zip is written
    next to it and renamed into place.

    Returns:
        the path written (``out``, ``.zip`` added if missing, as SB3 does).
    """
    out = Path(out)
    out = out if out.suffix == ".zip" else out.with_name(out.name + ".zip")
    check_output_file(out, overwrite=check_bool("overwrite", overwrite), flag="--out")
    policy = SB3Policy.load(policy_file)
    sb3 = policy.sb3_policy
    ext = (sb3 if policy.algo == "ppo" else sb3.actor).features_extractor
    kwargs: dict[str, Any] = {
        "net_arch": list(policy.net_arch),
        "features_extractor_class": NormalizedGoalExtractor,
        "features_extractor_kwargs": {"mean": ext.norm.mean.tolist(),
                                      "std": ext.norm.std.tolist()},
    }
    env = _SpacesOnlyEnv(sb3.observation_space, sb3.action_space)
    cls = {"sac": SAC, "td3": TD3, "ddpg": DDPG, "dex": TD3, "ppo": PPO}[policy.algo]
    settings: dict[str, Any] = {"device": "cpu", "policy_kwargs": kwargs}
    if policy.algo != "ppo":
        settings.update(buffer_size=1, learning_starts=0)
        if policy.algo != "sac" or policy.n_critics != 2:
            kwargs["n_critics"] = policy.n_critics
    model = cls("MultiInputPolicy", env, **settings)
    model.policy.load_state_dict(sb3.state_dict())
    with atomic_write(out) as tmp:  # (a .zip name: SB3 keeps it)
        model.save(tmp)
    return out
