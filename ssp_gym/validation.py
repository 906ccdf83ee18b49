"""Strict checks for public parameters: one place that says what a bool, an index or a physical
quantity must be, and says it the same way everywhere.

Every check takes the parameter's ``name`` and its ``value`` and returns the value converted to
the plain Python (or numpy) type the code uses, or raises:

* ``TypeError`` when the value has the wrong *type* (a string where a bool is expected, ``True``
  or ``2.9`` where an integer is expected, a float where an index is expected);
* ``ValueError`` when the type is right but the value is outside its range (with the range,
  and, for physical limits, the reason: ``why=``).

Booleans accept only ``bool`` and ``numpy.bool_`` (``"no"`` is not ``False``). Integers accept
only integral types (``int``, ``numpy.integer``), never ``bool``. Reals accept ``int`` and
``float`` (and their numpy kinds), never ``bool`` or strings, and must be finite unless
``allow_inf``.

This module imports only numpy, so the lowest layers (``safety``, ``envs``) can use it at no
import cost. (An options library such as pydantic would add its import time to ``import
ssp_gym``, which registers the envs and must stay quick, and its strict-mode messages cannot
carry the physical reason of a limit.)

>>> check_bool("robust", True)
True
>>> check_bool("robust", "no")
Traceback (most recent call last):
...
TypeError: robust must be a bool (True or False), got 'no' (str)
>>> check_int("physics_substeps", 10, low=1, high=1000)
10
>>> check_real("control_dt", 0.3, low=0.0, high=0.2, low_open=True, why="the physics step...")
Traceback (most recent call last):
...
ValueError: control_dt must be in (0, 0.2], got 0.3: the physics step...
"""

from __future__ import annotations

import ast
import math
import numbers
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, TypeVar

import numpy as np

__all__ = [
    "MissingDependencyError",
    "check_annotated",
    "check_bool",
    "check_choice",
    "check_index_list",
    "check_int",
    "check_real",
    "check_vector",
    "closest",
    "describe",
]

T = TypeVar("T")


class MissingDependencyError(ImportError):
    """A parameter asks for a feature whose optional package is not installed (``backend=
    "ray"`` without Ray); the message names the package and how to install it. The command
    line reports it as a user error (one line, exit status 2)."""


def describe(value: Any) -> str:
    """``repr(value)`` (shortened) and its type name, for error messages."""
    text = repr(value)
    if len(text) > 80:
        text = text[:77] + "..."
    return f"{text} ({type(value).__name__})"


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def check_bool(name: str, value: Any) -> bool:
    """``value`` as a ``bool``; only ``bool`` and ``numpy.bool_`` are accepted."""
    if not _is_bool(value):
        raise TypeError(f"{name} must be a bool (True or False), got {describe(value)}")
    return bool(value)


def _range_text(low: float | None, high: float | None, low_open: bool, high_open: bool) -> str:
    def fmt(x: float) -> str:
        return f"{x:g}" if isinstance(x, float) else str(x)

    lo = "-inf" if low is None else fmt(low)
    hi = "inf" if high is None else fmt(high)
    left = "(" if low_open or low is None else "["
    right = ")" if high_open or high is None else "]"
    return f"{left}{lo}, {hi}{right}"


def _check_range(name: str, value: float, low: float | None, high: float | None,
                 low_open: bool, high_open: bool, why: str | None) -> None:
    bad = (
        (low is not None and (value < low or (low_open and value == low)))
        or (high is not None and (value > high or (high_open and value == high)))
    )
    if bad:
        msg = f"{name} must be in {_range_text(low, high, low_open, high_open)}, got {value!r}"
        raise ValueError(msg + (f": {why}" if why else ""))


def check_int(name: str, value: Any, *, low: int | None = None, high: int | None = None,
              why: str | None = None) -> int:
    """``value`` as an ``int`` in ``[low, high]``; only integral types (not ``bool``, not a
    float such as ``2.0`` or ``2.9``)."""
    if _is_bool(value) or not isinstance(value, (numbers.Integral, np.integer)):
        raise TypeError(f"{name} must be an integer, got {describe(value)}")
    out = int(value)
    _check_range(name, out, low, high, False, False, why)
    return out


def check_real(name: str, value: Any, *, low: float | None = None, high: float | None = None,
               low_open: bool = False, high_open: bool = False, allow_inf: bool = False,
               why: str | None = None) -> float:
    """``value`` as a finite ``float`` in the range (``low_open``: ``low`` itself excluded);
    ints and floats (numpy's too) are accepted, ``bool`` and strings are not."""
    if _is_bool(value) or not isinstance(value, (numbers.Real, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {describe(value)}")
    out = float(value)
    if math.isnan(out) or (math.isinf(out) and not allow_inf):
        raise ValueError(f"{name} must be a finite number, got {out!r}")
    _check_range(name, out, low, high, low_open, high_open, why)
    return out


def closest(word: str, options: Iterable[str]) -> str | None:
    """The option nearest to ``word`` (for "did you mean" hints), or ``None``."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    import difflib  # only on the error path

    match = difflib.get_close_matches(str(word), [str(o) for o in options], n=1, cutoff=0.5)
    return match[0] if match else None


def check_choice(name: str, value: Any, options: Sequence[T]) -> T:
    """``value`` when it is one of ``options`` (compared by equality and type), else a
    ``ValueError`` listing them (with the closest one for a misspelt string)."""
    for option in options:
        if type(value) is type(option) and value == option:
            return option
    hint = ""
    if isinstance(value, str):
        near = closest(value, [o for o in options if isinstance(o, str)])
        if near is not None:
            hint = f" (did you mean {near!r}?)"
    raise ValueError(f"{name} must be one of {list(options)}, got {describe(value)}{hint}")


def check_vector(name: str, value: Any, *, size: int | None = None, low: float | None = None,
                 high: float | None = None, low_open: bool = False,
                 why: str | None = None) -> np.ndarray:
    """``value`` as a finite 1-D float64 array (a copy) of ``size`` entries, each in the range;
    strings, booleans and complex numbers are refused."""
    if isinstance(value, (str, bytes)) or _is_bool(value):
        raise TypeError(f"{name} must be a sequence of numbers, got {describe(value)}")
    try:
        arr = np.array(value, copy=True)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a sequence of numbers, got {describe(value)}") from exc
    if arr.dtype.kind not in "iuf":
        raise TypeError(
            f"{name} must be a sequence of real numbers, got {describe(value)} "
            f"(dtype {arr.dtype})"
        )
    arr = arr.astype(np.float64).reshape(-1) if arr.ndim == 0 else arr.astype(np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if size is not None and arr.size != size:
        raise ValueError(f"{name} must have {size} entries, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    for x in arr.tolist():
        _check_range(name + " entries", x, low, high, low_open, False, why)
    return arr


def check_index_list(name: str, value: Any, *, size: int | None = None,
                     bound: int | None = None, unique: bool = True) -> np.ndarray:
    """``value`` as a 1-D int array of indices into a length-``bound`` axis: every entry an
    integer (``[2.9, 0.1]`` is refused, not truncated), in ``[0, bound)``, unique unless
    ``unique=False``, and ``size`` of them when given."""
    if isinstance(value, (str, bytes)) or _is_bool(value):
        raise TypeError(f"{name} must be a sequence of integer indices, got {describe(value)}")
    items = list(value) if isinstance(value, (Sequence, np.ndarray)) else None
    if items is None:
        try:
            items = list(value)
        except TypeError as exc:
            raise TypeError(
                f"{name} must be a sequence of integer indices, got {describe(value)}") from exc
    for item in items:
        if _is_bool(item) or not isinstance(item, (numbers.Integral, np.integer)):
            raise TypeError(f"{name} must hold integer indices, got {describe(item)}")
    out = np.array([int(i) for i in items], dtype=np.int64)
    if size is not None and out.size != size:
        raise ValueError(f"{name} must have {size} entries, got {out.size}")
    if bound is not None and out.size and (out.min() < 0 or out.max() >= bound):
        raise ValueError(f"{name} entries must be in [0, {bound - 1}], got {out.tolist()}")
    if unique and np.unique(out).size != out.size:
        raise ValueError(f"{name} entries must be distinct, got {out.tolist()}")
    return out


# ------------------------------------------------------------------ checks from type hints
#: Checkers of the scalar hints :func:`check_annotated` understands.
_SCALARS: dict[str, Callable[[str, Any], Any]] = {
    "int": check_int,
    "float": check_real,
    "bool": check_bool,
}
_SEQUENCES = ("tuple[", "Sequence[", "list[")
_CHECKERS: dict[str, Callable[[str, Any], Any] | None] = {}


def _check_str(name: str, value: Any) -> str:
    if not isinstance(value, str):
        raise TypeError(f"{name} must be a string, got {describe(value)}")
    return value


def _split_union(text: str) -> list[str]:
    """``"int | None"`` -> ``["int", "None"]`` (``|`` inside brackets kept)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch == "["
        depth -= ch == "]"
        if ch == "|" and depth == 0:
            parts.append(text[start:i].strip())
            start = i + 1
    parts.append(text[start:].strip())
    return parts


def _part_checker(part: str) -> Callable[[str, Any], Any] | None:
    part = part.removeprefix("typing.")
    if part in _SCALARS:
        return _SCALARS[part]
    if part == "str":
        return _check_str
    if part.startswith("Literal[") and part.endswith("]"):
        try:
            options = ast.literal_eval(f"({part[len('Literal['):-1]},)")
        except (ValueError, SyntaxError):
            return None
        return lambda name, value: check_choice(name, value, options)
    for prefix in _SEQUENCES:
        if part.startswith(prefix) and part.endswith("]"):
            inner = part[len(prefix):-1].removesuffix(", ...").strip()
            item = _SCALARS.get(inner)
            if item is None:
                return None

            def check_items(name: str, value: Any, item: Any = item) -> Any:
                if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence,
                                                                             np.ndarray)):
                    raise TypeError(f"{name} must be a sequence, got {describe(value)}")
                for entry in value:
                    item(f"{name} entries", entry)
                return value
            return check_items
    return None


def _checker(annotation: Any) -> Callable[[str, Any], Any] | None:
    """The check of one annotation (a string under ``from __future__ import annotations``),
    or ``None`` where it is not one this module understands (objects, callables...)."""
    if isinstance(annotation, str):
        text = annotation
    elif isinstance(annotation, type):
        text = annotation.__name__
    else:  # a typing construct evaluated at definition time: its repr is the hint's text
        text = repr(annotation)
    text = text.replace("typing.", "").replace("collections.abc.", "")
    if text.startswith("Optional[") and text.endswith("]"):
        text = f"{text[len('Optional['):-1]} | None"
    if text in _CHECKERS:
        return _CHECKERS[text]
    parts = _split_union(text)
    optional = "None" in parts
    checks = [_part_checker(p) for p in parts if p != "None"]
    result: Callable[[str, Any], Any] | None = None
    if checks and all(c is not None for c in checks):
        def result(name: str, value: Any) -> Any:
            if value is None and optional:
                return None
            errors: list[Exception] = []
            for check in checks:
                try:
                    return check(name, value)  # type: ignore[misc]
                except (TypeError, ValueError) as exc:
                    errors.append(exc)
            raise errors[0] if len(errors) == 1 else TypeError(
                f"{name} must be {' or '.join(parts)}, got {describe(value)}")
    _CHECKERS[text] = result
    return result


def check_annotated(owner: Any, values: Mapping[str, Any], *,
                    skip: Iterable[str] = ()) -> None:
    """Check ``values`` (a constructor's ``locals()``, a dataclass's ``vars(self)``) against
    the type hints of ``owner`` (the function or the class): ``bool``, ``int``, ``float`` and
    ``str`` (strictly: see :func:`check_bool`, :func:`check_int`, :func:`check_real`),
    ``X | None``, ``Literal[...]`` and ``tuple`` / ``Sequence`` / ``list`` of ints or floats.
    Hints of other types are not checked; ranges stay the owner's to check.

    Raises:
        TypeError, ValueError: as the checks do, naming the parameter.
    """
    hints = getattr(owner, "__annotations__", {})
    if isinstance(owner, type):  # a dataclass: its fields, base classes' too
        hints = {}
        for klass in reversed(owner.__mro__):
            hints.update(getattr(klass, "__annotations__", {}))
    skipped = set(skip)
    for name, annotation in hints.items():
        if name == "return" or name in skipped or name not in values:
            continue
        check = _checker(annotation)
        if check is not None:
            check(name, values[name])
