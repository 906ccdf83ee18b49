"""The shipped profiles as package data, and reading a profile's TOML file.

The grid profiles of ``ssp-gym benchmark`` are ``ssp_gym/benchmark/profiles/NAME.toml``, the
stress profiles of ``ssp-gym stress`` ``ssp_gym/benchmark/profiles/stress/NAME.toml``. They are
read through :mod:`importlib.resources`, not through the source tree, so an installed wheel (or a
zipped package) finds them as a checkout does. Only the package is searched, not the current
directory: a name means the same profile wherever a command runs; a user's own file is given by
its path (``--config PATH``).
"""

from __future__ import annotations

import importlib.resources
import re
import sys
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    from importlib.resources.abc import Traversable

    import tomllib
else:  # pragma: no cover - Python 3.10
    from importlib.abc import Traversable

    import tomli as tomllib

__all__ = ["GRID", "STRESS", "ProfileFile", "find_packaged", "packaged_names", "profile_file",
           "read_toml"]

#: The folders (under the package ``ssp_gym.benchmark``) of the grid and the stress profiles.
GRID, STRESS = "profiles", "profiles/stress"

#: A profile file: a path on disk or a file of the package (a ``Traversable``).
ProfileFile = Path | Traversable

_NAME = re.compile(r"[A-Za-z0-9_-]+")


def _folder(kind: str) -> Traversable:
    folder = importlib.resources.files("ssp_gym.benchmark")
    for part in kind.split("/"):
        folder = folder.joinpath(part)
    return folder


def packaged_names(kind: str = GRID) -> list[str]:
    """The names of the shipped profiles in folder ``kind`` (:data:`GRID` or :data:`STRESS`),
    sorted: the stems of its ``*.toml`` files."""
    return sorted(f.name[:-len(".toml")] for f in _folder(kind).iterdir()
                  if f.name.endswith(".toml") and f.is_file())


def find_packaged(name: str, kind: str = GRID, what: str = "benchmark profile") -> Traversable:
    """The shipped profile ``name`` of folder ``kind``; a ``-`` in the name also finds a ``_``
    (``random-zones`` finds ``random_zones.toml``).

    Raises:
        ValueError: no such profile; the message lists the shipped ones.
    """
    if _NAME.fullmatch(name):
        folder = _folder(kind)
        for stem in dict.fromkeys((name, name.replace("-", "_"))):
            path = folder.joinpath(f"{stem}.toml")
            if path.is_file():
                return path
    raise ValueError(f"no {what} {name!r}; the shipped profiles: "
                     f"{', '.join(packaged_names(kind))} (or pass --config PATH of a TOML file)")


def read_toml(path: ProfileFile) -> dict[str, Any]:
    """The table of the TOML file ``path``; a file that is not UTF-8 text or not valid TOML
    raises ``ValueError`` naming it."""
    try:
        text = path.read_bytes().decode("utf-8")
        return tomllib.loads(text)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path} is not a TOML file (not UTF-8 text: byte {exc.start} is "
                         f"{exc.object[exc.start:exc.start + 1]!r})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path} is not valid TOML: {exc}") from exc


def profile_file(profile_or_path: str | Path, kind: str = GRID,
                 what: str = "benchmark profile") -> ProfileFile:
    """The file of a profile given by name (a shipped one, :func:`find_packaged`) or by path
    (text ending in ``.toml``, or naming an existing file)."""
    text = str(profile_or_path)
    path = Path(text)
    if text.endswith(".toml") or path.is_file():
        if not path.is_file():
            raise ValueError(f"{what.split()[0]} config {path} does not exist")
        return path
    return find_packaged(text, kind, what)
