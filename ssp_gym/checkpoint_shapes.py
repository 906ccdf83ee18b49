"""Refuse a checkpoint whose declared architecture does not match its tensors, before any
memory is allocated.

A policy or dynamics file stores JSON metadata (layer widths, dimensions) next to its tensors,
and loading builds the network from the metadata first. A small file that *declares* huge
layers (``hidden = [12000, 12000]``) would then allocate gigabytes before the mismatch shows.
:func:`check_shapes_first` builds the network once on PyTorch's ``meta`` device, where tensors
have shapes but no storage, lets the loader compare the file's tensors with it (a
``load_state_dict`` there checks every shape), and only then runs the real build.
"""

from __future__ import annotations

import os
import re
import warnings
from collections.abc import Callable
from typing import TypeVar

__all__ = ["check_shapes_first"]

T = TypeVar("T")

#: How PyTorch words an operation the meta device cannot run (it has shapes but no data).
_META_LIMIT = re.compile(r"\bmeta (tensor|device)", re.IGNORECASE)


def check_shapes_first(build: Callable[[], T], source: str | os.PathLike[str]) -> T:
    """``build()`` after a dry run of it on the ``meta`` device.

    Args:
        build: makes the network from a file's metadata and loads the file's tensors into it
            (raising ``RuntimeError`` / ``ValueError`` on a shape mismatch, as
            ``torch.nn.Module.load_state_dict`` does).
        source: the file, named in the error.

    Raises:
        ValueError: the dry run found tensors whose shapes differ from the declared
            architecture (nothing was allocated).
    """
    # (here, not at the top: start-up time, torch, tqdm load on first use)
    import torch

    try:
        with torch.device("meta"), warnings.catch_warnings():
            # loading real tensors into meta ones is the intended no-op here
            warnings.filterwarnings("ignore", message=".*non-meta parameter.*")
            build()
    except NotImplementedError:
        pass  # an operation the meta device cannot run: the real build checks instead
    except (RuntimeError, ValueError, TypeError) as exc:
        if _META_LIMIT.search(str(exc)):
            pass  # likewise
        elif isinstance(exc, RuntimeError):  # load_state_dict's size / key mismatch
            raise ValueError(
                f"{os.fspath(source)}: the tensors do not match the architecture its metadata "
                f"declares ({' '.join(str(exc).split())[:500]})"
            ) from exc
        else:
            raise  # the loader's own precise error, raised before anything was allocated
    return build()
