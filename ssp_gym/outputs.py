"""Where commands write: nothing is replaced without asking, the place is checked before any
work starts, and a failed write leaves the old file as it was.

Every writer of ssp-gym (``ssp-gym train``, ``train-dynamics``, ``export``, ``make-pretrained``,
``dev render-docs``, ``demo``, the benchmarks, ``collect``) follows the same three rules:

1. **Refuse an existing output** unless the caller asked to replace it (``overwrite=True``,
   ``--overwrite`` on the command line) or the command resumes it (a training's
   ``resume.pt``, a benchmark's cached units).
2. **Check before the work**: :func:`check_output_file` / :func:`check_output_dir` are called
   before a training or a rollout starts, so a path that is a folder, lies under a file, or
   cannot be written (permissions, a read-only or virtual file system) fails at once, naming the
   path and the option, instead of after an hour of training.
3. **Write then rename**: :func:`atomic_write` writes next to the target and renames into place
   (``os.replace``, atomic on one file system), so an interrupted or failed write never leaves a
   truncated file and never destroys the file it was to replace.

JSON written for others to read (``--json``, ``summary.json``) is strict JSON: the non-finite
floats Python's :mod:`json` would write as ``Infinity`` / ``NaN`` become ``null``
(:func:`json_safe`, :func:`json_dumps`; e.g. ``min_safe_margin`` is infinite when an episode has
no zone).

Standard library only: every layer may use it.

>>> import tempfile, pathlib
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> target = check_output_file(folder / "model.pt", flag="--out")
>>> with atomic_write(target) as tmp:
...     _ = tmp.write_bytes(b"weights")
>>> check_output_file(target, flag="--out")  # doctest: +ELLIPSIS
Traceback (most recent call last):
...
FileExistsError: --out ... already exists; pass --overwrite to replace it, or choose another path
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = ["atomic_write", "check_output_dir", "check_output_file", "check_writable_folder",
           "json_dumps", "json_safe", "write_text_atomic"]


def _nearest_existing(path: Path) -> Path:
    here = path
    while not here.exists() and here != here.parent:
        here = here.parent
    return here


def check_writable_folder(folder: str | os.PathLike[str], *, flag: str = "output") -> Path:
    """Raise unless files can be created in ``folder`` (which need not exist yet: its nearest
    existing ancestor must be a folder this process can create files in).

    The check creates and removes one empty temporary file there: permission bits alone do not
    say whether a file system is read-only or virtual (``/proc``), or what root may do.

    Raises:
        NotADirectoryError: a part of the path is a file.
        PermissionError: the folder cannot be written.
    """
    folder = Path(folder)
    _check_creatable(folder, f"{flag} {folder}")
    return folder


def _check_creatable(folder: Path, what: str) -> None:
    """See :func:`check_writable_folder`; ``what`` (the option and its value) starts every
    message."""
    existing = _nearest_existing(folder.absolute())
    if not existing.is_dir():
        raise NotADirectoryError(f"{what}: {existing} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".ssp-gym-write-check-", dir=existing)
    except OSError as exc:
        raise PermissionError(
            f"{what}: cannot create files in {existing} ({exc.strerror or exc})") from None
    os.close(fd)
    os.remove(probe)


def check_output_file(path: str | os.PathLike[str], *, overwrite: bool = False,
                      flag: str = "output", overwrite_hint: str = "--overwrite") -> Path:
    """``path`` as a :class:`~pathlib.Path` once it is known to be writable as a new file.

    Args:
        path: the file a command will write.
        overwrite: an existing file may be replaced (a folder never is).
        flag: how the user gave the path (``"--out"``), named in the errors.
        overwrite_hint: how the user allows replacing (``"--overwrite"``, ``"overwrite=True"``).

    Raises:
        IsADirectoryError: ``path`` is a folder.
        FileExistsError: ``path`` exists and ``overwrite`` is false.
        NotADirectoryError, PermissionError: see :func:`check_writable_folder`.
    """
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{flag} {path} is a folder; give the path of a file in it "
                                "(e.g. " + str(path / "model.pt") + ")")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{flag} {path} already exists; pass {overwrite_hint} to replace "
                              "it, or choose another path")
    _check_creatable(path.parent, f"{flag} {path}")
    return path


def check_output_dir(path: str | os.PathLike[str], *, flag: str = "output") -> Path:
    """``path`` as a :class:`~pathlib.Path` once it is known that a folder can be there and
    files created in it (it may exist; what may be replaced in it is the caller's rule).

    Raises:
        NotADirectoryError: ``path`` (or a part of it) is a file.
        PermissionError: see :func:`check_writable_folder`.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{flag} {path} is a file, not a folder")
    _check_creatable(path, f"{flag} {path}")
    return path


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path to write to, renamed onto ``path`` when the block ends without an
    error and deleted when it raises (``path`` keeps its old content either way until the
    rename). Parent folders are created.

    The temporary file has ``path``'s own name, inside a fresh hidden folder beside it: writers
    that pick the format by the suffix (matplotlib, PIL, SB3's zips) write the right one, and
    ``torch.save``, which names its archive after the file, writes the same bytes as straight
    to ``path`` (files stay reproducible byte for byte); two processes writing the same path
    never share a temporary file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    folder = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
    tmp = folder / path.name
    try:
        yield tmp
        # a new file gets the mode the target has, or the one a plain open() would give it
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o666 & ~_umask())
        os.replace(tmp, path)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` through :func:`atomic_write`."""
    path = Path(path)
    with atomic_write(path) as tmp:
        tmp.write_text(text)
    return path


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float (``inf``, ``-inf``, ``nan``) replaced by ``None``,
    through dicts, lists and tuples; numpy scalars and arrays become Python numbers / lists."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):  # numpy
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_dumps(value: Any, **kwargs: Any) -> str:
    """Strict JSON of ``value`` (non-finite floats as ``null``, see :func:`json_safe`)."""
    return json.dumps(json_safe(value), allow_nan=False, **kwargs)
