"""Your own agent in the benchmark: ``[custom_policies]`` specs, how they are loaded, and
:func:`~ssp_gym.benchmark.grid.evaluate.evaluate_agents` for live objects.

A profile names user policies in a table ``[custom_policies]``, ``NAME = SPEC``, and lists
``NAME`` in ``policies`` like a built-in; the report then has the rows ``NAME`` and
``SSP-NAME`` with every metric of the main table, on the same seeded episodes as the built-in
policies. ``SPEC`` is one of (:func:`agent_spec`):

* an SB3 model zip (``"runs/mine/model.zip"``, ``model.save`` of SAC, TD3, DDPG, PPO or A2C;
  the algorithm is read from the zip and the policy rebuilt without unpickling anything,
  :class:`~ssp_gym.policies.sb3_zip.SB3ZipPolicy`);
* an ssp-gym policy file (``".pt"``, as ``ssp-gym train`` writes; any algorithm,
  :func:`~ssp_gym.policies.load_policy`);
* a factory ``"package.module:function"``, called with the env id of each cell
  (``"SSP/NeedlePick-v0"``) and returning an object with SB3's ``predict(obs)`` (returning
  ``(action, state)``) or a plain callable ``obs -> action`` (:class:`AgentAdapter`).

Relative paths are relative to the directory the command runs in. Cache keys: a cell of a
file-based policy is keyed by the file's content hash (SHA-256), so an edited file is evaluated
again and a moved one is not; a factory's cells by the source file of its module (edits to
other files it imports are not seen: use a fresh output directory after those).

Names must not clash with the built-in policies (:data:`RESERVED_NAMES`, case-insensitively)
and start with a letter; every problem is a one-line ``ValueError`` naming
``custom_policies.NAME``.

Live objects (an agent you hold in Python) go through
:func:`~ssp_gym.benchmark.grid.evaluate.evaluate_agents`, which runs the
same cells in this process, uncached, and returns the main table's rows::

    from ssp_gym.benchmark import evaluate_agents
    rows = evaluate_agents({"mine": model}, tasks=["NeedleReach"], zones=["cylinder"],
                           rollouts=5, out="runs/mine")   # writes runs/mine/results.md
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ssp_gym.benchmark.grid.config_schema import BENCH_POLICIES

__all__ = ["AGENT_KINDS", "RESERVED_NAMES", "AgentAdapter", "AgentSpec", "agent_spec",
           "as_agent", "check_agent_name", "check_policy_names", "custom_specs", "load_agent",
           "with_custom_policies"]

#: What a SPEC can be: an SB3 zip, an ssp-gym policy file, a factory.
AGENT_KINDS: tuple[str, ...] = ("sb3-zip", "policy-file", "factory")
#: Names a custom policy may not take (the built-in policies and every algorithm name of
#: ``ssp-gym train``), compared case-insensitively.
RESERVED_NAMES: frozenset[str] = frozenset(
    BENCH_POLICIES + ("dex", "dp", "bc", "clf", "sac", "ddpg", "td3", "ppo", "a2c"))
_NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_.-]*$")
_FACTORY = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*:[A-Za-z_][A-Za-z0-9_]*$")
_HASH_CHUNK = 1 << 20


def check_agent_name(name: Any, source: str = "benchmark config") -> str:
    """``name`` if it may name a custom policy (a letter, then letters, digits, ``_ . -``; not
    a built-in name nor ``SSP-...``), else a ``ValueError`` naming ``source``."""
    key = f"{source}: custom_policies.{name}"
    if not isinstance(name, str) or not _NAME.match(name):
        raise ValueError(f"{key}: a policy name must start with a letter and hold only "
                         "letters, digits, '_', '.' and '-'")
    if name.lower() in RESERVED_NAMES or name.lower().startswith("ssp-"):
        raise ValueError(f"{key}: {name!r} clashes with a built-in policy name "
                         f"({sorted(RESERVED_NAMES)}, or the SSP- prefix of the filtered rows); "
                         "choose another")
    return name


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(_HASH_CHUNK), b""):
            h.update(block)
    return h.hexdigest()[:16]


def _factory(spec: str, key: str) -> tuple[Callable[..., Any], str]:
    """The factory function of ``"package.module:function"`` and the digest of its module's
    source file."""
    module_name, _, func_name = spec.partition(":")
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # an import error, or anything the module raises while loading
        raise ValueError(f"{key}: cannot import module {module_name!r} "
                         f"({type(exc).__name__}: {exc})") from exc
    func = getattr(module, func_name, None)
    if not callable(func):
        raise ValueError(f"{key}: module {module_name!r} has no function {func_name!r}")
    source = getattr(module, "__file__", None)
    digest = (_file_digest(Path(source)) if source and Path(source).is_file()
              else hashlib.sha256(spec.encode()).hexdigest()[:16])
    return func, digest


@dataclass(frozen=True)
class AgentSpec:
    """A checked ``[custom_policies]`` entry.

    Attributes:
        name: the policy's name (its rows: ``name`` and ``SSP-name``).
        kind: one of :data:`AGENT_KINDS`.
        spec: the absolute file path, or the factory's ``"package.module:function"``.
        digest: the file's content hash (a factory: its module's source file's).
    """

    name: str
    kind: str
    spec: str
    digest: str

    def cell_entries(self) -> dict[str, Any]:
        """What a benchmark cell of this policy holds: ``custom`` (in its cache key: kind,
        digest and, for a factory, the spec) and, for a file, ``policy_path`` (not in the key:
        a moved file with the same content is the same policy)."""
        custom = {"name": self.name, "kind": self.kind, "digest": self.digest}
        if self.kind == "factory":
            custom["factory"] = self.spec
            return {"custom": custom}
        return {"custom": custom, "policy_path": self.spec}


def agent_spec(name: str, spec: Any, source: str = "benchmark config") -> AgentSpec:
    """Check one ``NAME = SPEC`` entry (module docstring) and return it resolved.

    Raises:
        ValueError: one line naming ``source`` and ``custom_policies.NAME``: a bad or
            reserved name, a spec that is not a string, a missing file, a file that is
            neither ``.zip`` nor ``.pt``, a factory whose module does not import or has no
            such function.
    """
    check_agent_name(name, source)
    key = f"{source}: custom_policies.{name}"
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"{key} must be a string: an SB3 zip, an ssp-gym .pt policy file or "
                         f"'package.module:function', got {spec!r}")
    spec = spec.strip()
    if _FACTORY.match(spec) and not spec.endswith((".zip", ".pt")):
        _, digest = _factory(spec, key)
        return AgentSpec(name, "factory", spec, digest)
    path = Path(spec).expanduser()
    if path.suffix not in (".zip", ".pt"):
        raise ValueError(f"{key}: {spec!r} is neither an SB3 model zip (.zip), an ssp-gym "
                         "policy file (.pt) nor a factory 'package.module:function'")
    if not path.is_file():
        raise ValueError(f"{key}: no such file {spec!r} (relative paths are relative to "
                         f"{Path.cwd()})")
    kind = "sb3-zip" if path.suffix == ".zip" else "policy-file"
    return AgentSpec(name, kind, str(path.resolve()), _file_digest(path))


def custom_specs(cfg: Any) -> dict[str, AgentSpec]:
    """The checked ``[custom_policies]`` of a
    :class:`~ssp_gym.benchmark.grid.config.BenchmarkConfig` by name (:func:`agent_spec`: kind,
    resolved path or factory, content digest)."""
    return {name: agent_spec(name, spec, f"benchmark config {cfg.name!r}")
            for name, spec in cfg.custom_policies.items()}


def check_policy_names(cfg: Any) -> None:
    """``ValueError`` (one line) for a name in ``cfg.policies`` that is neither built in nor in
    ``[custom_policies]``, a bad ``[custom_policies]`` entry (naming ``custom_policies.NAME``)
    or one that ``cfg.policies`` does not list."""
    source = f"benchmark config {cfg.name!r}"
    custom_specs(cfg)
    for algo in cfg.policies:
        if algo not in BENCH_POLICIES and algo not in cfg.custom_policies:
            raise ValueError(f"{source}: unknown policy {algo!r}; choose from "
                             f"{list(BENCH_POLICIES)} or name it in [custom_policies]")
    unlisted = [n for n in cfg.custom_policies if n not in cfg.policies]
    if unlisted:
        raise ValueError(f"{source}: custom_policies {unlisted} are not in policies "
                         f"{cfg.policies}: add them there to evaluate them")


def with_custom_policies(cfg: Any, pairs: Mapping[str, str]) -> Any:
    """A copy of ``cfg`` with ``pairs`` (NAME -> SPEC) added to ``[custom_policies]`` and each
    NAME to ``policies`` (``ssp-gym benchmark --policy NAME=SPEC``), checked as a profile is."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    import dataclasses

    policies = cfg.policies + [n for n in pairs if n not in cfg.policies]
    return dataclasses.replace(cfg, policies=policies,
                               custom_policies={**cfg.custom_policies, **pairs})


class AgentAdapter:
    """Any agent behind the benchmark's ``predict(obs, state=None, episode_start=None,
    deterministic=True) -> (action, state)``.

    ``agent`` is an object with ``predict`` (SB3 style: only the keywords its signature takes
    are passed; a recurrent state it returns is kept and handed back, and dropped at an episode
    start it cannot be told of) or a plain callable ``obs -> action``. The action must have the
    env's action shape.

    Args:
        agent: the agent.
        name: its name (in error messages).
        action_shape: the env's action shape.

    Raises:
        ValueError: ``agent`` has neither ``predict`` nor ``__call__``; at ``predict``, an
            action of another shape.
    """

    def __init__(self, agent: Any, name: str, action_shape: Sequence[int]) -> None:
        self.agent, self.name = agent, name
        self.action_shape = tuple(int(n) for n in action_shape)
        predict = getattr(agent, "predict", None)
        if callable(predict):
            self._call = predict
            params = inspect.signature(predict).parameters
            anything = any(p.kind == p.VAR_KEYWORD for p in params.values())
            self._keywords = {k for k in ("state", "episode_start", "deterministic")
                              if anything or k in params}
            self._predicts = True
        elif callable(agent):
            self._call, self._keywords, self._predicts = agent, set(), False
        else:
            raise ValueError(f"agent {name!r} ({type(agent).__name__}) has neither predict(obs) "
                             "nor __call__(obs): give an object with SB3's predict or a "
                             "function obs -> action")
        self._state: Any = None

    def predict(self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """The agent's action for ``observation`` (see the class docstring)."""
        if episode_start is not None and np.any(episode_start) \
                and "episode_start" not in self._keywords:
            self._state = None
        if self._predicts:
            given = {"state": self._state, "episode_start": episode_start,
                     "deterministic": deterministic}
            out = self._call(observation, **{k: v for k, v in given.items()
                                             if k in self._keywords})
            if isinstance(out, tuple) and len(out) == 2:
                action, self._state = out
            else:
                action = out
        else:
            action = self._call(observation)
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_shape:
            raise ValueError(f"agent {self.name!r} returned an action of shape {action.shape}; "
                             f"the env takes {self.action_shape}")
        return action, None


def as_agent(obj: Any, name: str, action_shape: Sequence[int]) -> Any:
    """``obj`` itself when it is an ssp-gym policy (so ``for_safety_layer`` and ``bind`` see
    it), else wrapped in an :class:`AgentAdapter`."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.policies.base import Policy

    return obj if isinstance(obj, Policy) else AgentAdapter(obj, name, action_shape)


def load_agent(cell: Mapping[str, Any], env: Any) -> Any:
    """The agent of a benchmark cell of a custom policy (``cell["custom"]``, from
    :meth:`AgentSpec.cell_entries`) for ``env`` (its spaces; the factory gets
    ``cell["task"]``)."""
    custom = cell["custom"]
    name, kind = custom["name"], custom["kind"]
    if kind == "sb3-zip":
        # (here, not at the top: start-up time of the command line, which imports this module)
        from ssp_gym.policies.sb3_zip import SB3ZipPolicy

        return SB3ZipPolicy(cell["policy_path"], env.observation_space, env.action_space)
    if kind == "policy-file":
        # (start-up time, as above)
        from ssp_gym.policies import load_policy

        return load_policy(cell["policy_path"], env=env)  # refuses another task's policy
    if kind == "factory":
        func, _ = _factory(custom["factory"], f"custom_policies.{name}")
        return as_agent(func(cell["task"]), name, env.action_space.shape)
    raise ValueError(f"custom_policies.{name}: unknown kind {kind!r}; one of {AGENT_KINDS}")
