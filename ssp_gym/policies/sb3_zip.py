"""Read a stable-baselines3 model zip (``model.save(...)`` of SAC, TD3, DDPG, PPO, A2C) for
acting, without unpickling anything.

SB3's own ``SAC.load`` unpickles the zip's ``data`` entry (cloudpickle: spaces, schedules,
classes), so it runs whatever code the file carries. This reader uses only what is plain in the
zip: the JSON of ``data`` (the policy class's module and name, ``policy_kwargs`` when they are
plain values, the algorithm's own settings) and the policy's tensors (``policy.pth``, read with
``torch.load(weights_only=True)``). The policy network is rebuilt from SB3's own class of that
name for the spaces of the env it is to act in, and its weights are loaded strictly, so a zip
trained on other observations or actions is refused with the difference.

The algorithm is read from the zip: the policy class's module gives SAC
(``stable_baselines3.sac.policies``), TD3 or DDPG (``td3.policies``: DDPG is TD3 with one
critic, ``policy_delay`` 1 and no target smoothing, ``target_noise_clip`` 0) or an
actor-critic (``common.policies``: PPO when the settings hold ``n_epochs``, else A2C).

``policy_kwargs`` that name classes (an activation, an optimiser, one of SB3's feature
extractors, as A2C's default RMSprop) are pickled by SB3 too; SB3 also writes them readably,
``"<class 'torch.nn.modules.activation.Tanh'>"``, and those of torch's activations and
optimisers and SB3's extractors are taken by that name.

Not covered (use a factory that loads the model with SB3 yourself, ``"package.module:function"``
in a benchmark profile): ``policy_kwargs`` with functions or classes of other modules (a
custom features extractor), observation normalisation kept outside the zip (``VecNormalize``
statistics), and recurrent or discrete-action policies.
"""

from __future__ import annotations

import importlib
import io
import json
import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

__all__ = ["SB3_ZIP_ALGOS", "SB3ZipPolicy", "read_sb3_zip_header"]

#: The algorithms :func:`read_sb3_zip_header` recognises.
SB3_ZIP_ALGOS: tuple[str, ...] = ("sac", "td3", "ddpg", "ppo", "a2c")
#: Policy-class module (under ``stable_baselines3.``) -> algorithm family.
_MODULES = {"stable_baselines3.sac.policies": "sac", "stable_baselines3.td3.policies": "td3",
            "stable_baselines3.common.policies": "actor-critic"}
#: The class name in the repr SB3 writes for ``__init__`` ("<function MultiInputPolicy.__init__
#: at 0x...>").
_INIT_REPR = re.compile(r"<function ([A-Za-z_][A-Za-z0-9_]*)\.__init__ at ")
#: How SB3 writes a class it had to pickle, beside the pickle.
_CLASS_REPR = re.compile(r"^<class '([A-Za-z_][\w.]*)\.([A-Za-z_]\w*)'>$")
#: How Python writes an object that is not plain data (a class, a function, a method).
_OBJECT_REPR = re.compile(r"^<(class|function|bound method|built-in function|lambda) ")
#: Modules whose classes a ``policy_kwargs`` entry may name: activations, optimisers (used only
#: for training, but the policy's constructor builds one) and SB3's own feature extractors.
_CLASS_MODULES = ("torch.nn.modules.activation", "torch.optim",
                  "stable_baselines3.common.torch_layers")


def _read_data(path: Path) -> tuple[dict[str, Any], bytes]:
    """The JSON ``data`` entry and the raw ``policy.pth`` of an SB3 zip."""
    if not path.is_file():
        raise ValueError(f"{path}: no such file (an SB3 model zip, as model.save writes)")
    try:
        with zipfile.ZipFile(path) as z:
            names = set(z.namelist())
            missing = {"data", "policy.pth"} - names
            if missing:
                raise ValueError(f"{path} is a zip but not an SB3 model (no {sorted(missing)})")
            data = json.loads(z.read("data"))
            weights = z.read("policy.pth")
    except zipfile.BadZipFile as exc:
        raise ValueError(f"{path} is not a zip file ({exc}); an SB3 model zip was expected") \
            from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: its 'data' entry is not SB3's JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path}: its 'data' entry is not a JSON object")
    return data, weights


def read_sb3_zip_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What an SB3 zip says about itself, read without unpickling: ``algo`` (one of
    :data:`SB3_ZIP_ALGOS`), ``policy_module``, ``policy_class`` (the name) and
    ``policy_kwargs`` (a plain dict).

    Raises:
        ValueError: not an SB3 model zip, an algorithm this reader does not know, or
            ``policy_kwargs`` that SB3 had to pickle (the message says what to do instead).
    """
    path = Path(path)
    return _header(_read_data(path)[0], path)


def _header(data: dict[str, Any], path: Path) -> dict[str, Any]:
    cls = data.get("policy_class")
    module = cls.get("__module__") if isinstance(cls, dict) else None
    init = cls.get("__init__") if isinstance(cls, dict) else None
    match = _INIT_REPR.match(init) if isinstance(init, str) else None
    if module not in _MODULES or match is None:
        raise ValueError(
            f"{path}: policy class {module!r} is not one of SB3's continuous-control policies "
            f"({sorted(_MODULES)}); supported algorithms: {list(SB3_ZIP_ALGOS)}")
    family = _MODULES[module]
    if family == "td3":
        ddpg = data.get("policy_delay") == 1 and data.get("target_noise_clip") == 0.0
        algo = "ddpg" if ddpg else "td3"
    elif family == "actor-critic":
        algo = "ppo" if "n_epochs" in data else "a2c"
    else:
        algo = "sac"
    return {"algo": algo, "policy_module": module, "policy_class": match.group(1),
            "policy_kwargs": _policy_kwargs(data.get("policy_kwargs", {}), path),
            "use_sde": bool(data.get("use_sde", False))}


def _policy_kwargs(kwargs: Any, path: Path) -> dict[str, Any]:
    """The policy keywords of SB3's JSON. When one of them is not plain JSON (a class), SB3
    pickles the whole table and writes beside the pickle every entry readably, a class as
    ``"<class 'module.Name'>"``: such a class is taken by name from the modules of
    :data:`_CLASS_MODULES` (activations, optimisers, SB3's feature extractors), never from the
    pickle; anything else is refused."""
    if not isinstance(kwargs, dict):
        raise ValueError(f"{path}: policy_kwargs is not a table")
    if ":serialized:" not in kwargs:
        return dict(kwargs)
    out: dict[str, Any] = {}
    for key, value in kwargs.items():
        if key in (":type:", ":serialized:"):
            continue
        match = _CLASS_REPR.match(value) if isinstance(value, str) else None
        cls = _known_class(match.group(1), match.group(2)) if match else None
        if cls is not None:
            out[key] = cls
        elif (isinstance(value, dict) and ":serialized:" in value) or (
                isinstance(value, str) and _OBJECT_REPR.match(value)):
            raise ValueError(
                f"{path}: policy_kwargs {key!r} is {value!r}: not a class this safe reader "
                f"takes by name (those of {list(_CLASS_MODULES)}); load the model with SB3 "
                "yourself in a factory ('package.module:function' returning it) instead")
        else:
            out[key] = value
    return out


def _known_class(module: str, name: str) -> type | None:
    """``module.name`` when ``module`` is one of :data:`_CLASS_MODULES` (or below it) and the
    attribute is a class, else ``None``."""
    if not any(module == m or module.startswith(m + ".") for m in _CLASS_MODULES):
        return None
    try:
        value = getattr(importlib.import_module(module), name, None)
    except ImportError:
        return None
    return value if isinstance(value, type) else None


class SB3ZipPolicy:
    """The policy network of an SB3 model zip, rebuilt for the given spaces, with SB3's
    ``predict`` (module docstring).

    Args:
        path: the zip (``model.save(path)``).
        observation_space, action_space: the spaces of the env the policy acts in.

    Attributes:
        algo: the algorithm read from the zip.
        policy: the SB3 policy module (evaluation mode, CPU).

    Raises:
        ValueError: see :func:`read_sb3_zip_header`; also weights that do not fit these
            spaces (the message names the tensors).
    """

    def __init__(self, path: str | os.PathLike[str], observation_space: spaces.Space,
                 action_space: spaces.Space) -> None:
        # (here, not at the top: start-up time, torch loads on first use)
        import torch

        self.path = Path(path)
        data, raw = _read_data(self.path)
        header = _header(data, self.path)
        self.algo: str = header["algo"]
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"{self.path}: only continuous (Box) actions are supported, the "
                             f"env has {action_space}")
        policy_cls = getattr(importlib.import_module(header["policy_module"]),
                             header["policy_class"], None)
        # (here, not at the top: start-up time, SB3 loads on first use; the file is read without it)
        from stable_baselines3.common.policies import BasePolicy

        if not (isinstance(policy_cls, type) and issubclass(policy_cls, BasePolicy)):
            raise ValueError(f"{self.path}: {header['policy_module']}.{header['policy_class']} "
                             "is not an SB3 policy class of this stable-baselines3 version")
        kwargs = dict(header["policy_kwargs"])
        if self.algo in ("ppo", "a2c"):
            kwargs.setdefault("use_sde", header["use_sde"])
        try:
            policy = policy_cls(observation_space, action_space, lambda _: 0.0, **kwargs)
        except (TypeError, ValueError, AssertionError) as exc:
            raise ValueError(f"{self.path}: SB3's {header['policy_class']} does not take this "
                             f"zip's settings for these spaces ({exc})") from exc
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
        try:
            policy.load_state_dict(state)
        except RuntimeError as exc:
            first = str(exc).strip().splitlines()
            raise ValueError(
                f"{self.path}: its {self.algo.upper()} weights do not fit the env's spaces "
                f"(observation {observation_space}, action {action_space}): "
                f"{' '.join(line.strip() for line in first[:3])}") from exc
        policy.set_training_mode(False)
        self.policy = policy

    def predict(self, observation: Mapping[str, Any] | np.ndarray, state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        """SB3's ``policy.predict`` (single or batched observations)."""
        return self.policy.predict(observation, state, episode_start, deterministic)
