"""Low-overhead numpy helpers for the identification's per-step work on tiny arrays.

The online identification (:mod:`ssp_gym.wrappers.identify`, :mod:`ssp_gym.wrappers.observer`)
works per control step on arrays of 3 to 40 numbers, where a numpy call costs microseconds of
argument handling and the arithmetic almost nothing. These helpers give the same numbers as the
numpy expressions they replace (the pinned filtered rollouts depend on them bit for bit), with
fewer calls:

* :func:`any_true`, :func:`all_true`: ``mask.any()``, ``mask.all()`` of a small boolean array;
* :func:`pinv_symmetric`: ``np.linalg.pinv(x, rcond=PINV_RCOND, hermitian=True)`` step for
  step, without the general entry point's argument handling;
* :class:`RowWindow`: the last rows added as contiguous arrays, what stacking a
  ``deque(maxlen=size)`` of them gives, without building the stack on every read.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PINV_RCOND", "RowWindow", "all_true", "any_true", "pinv_symmetric"]

#: The relative cutoff of :func:`pinv_symmetric` (singular values below it count as zero).
PINV_RCOND = 1e-12
#: :func:`pinv_symmetric`'s index arrays for the small sizes (made once).
_DESCENDING = tuple(np.arange(k)[::-1] for k in range(9))
_ROWS = tuple(np.arange(k)[:, None] for k in range(9))


def any_true(mask: np.ndarray) -> bool:
    """``mask.any()`` of a small boolean array (read as a list: a fraction of the method's
    cost at these sizes)."""
    return True in mask.tolist()


def all_true(mask: np.ndarray) -> bool:
    """``mask.all()`` of a small boolean array (as :func:`any_true`)."""
    return False not in mask.tolist()


def pinv_symmetric(x: np.ndarray) -> np.ndarray:
    """``np.linalg.pinv(x, rcond=PINV_RCOND, hermitian=True)`` of a real symmetric ``(k, k)``
    matrix, computed step for step as numpy does (its eigendecomposition, the singular values
    sorted descending, the small ones dropped: the same bytes), without the general entry
    point's argument handling, which costs several times the decomposition at these sizes.

    >>> import numpy as np
    >>> pinv_symmetric(np.diag([4.0, 0.0])).tolist()
    [[0.25, 0.0], [0.0, 0.0]]
    """
    w, v = np.linalg.eigh(x)
    sgn = np.copysign(1.0, w)
    s = np.abs(w)
    k = w.shape[0]
    ascending = s.tolist()
    if all(p < q for p, q in zip(ascending, ascending[1:])):
        # distinct values: the permutation argsort would return, without the sort
        order = _DESCENDING[k] if k < len(_DESCENDING) else np.arange(k)[::-1]
        top = s[-1:]  # the largest
    else:
        order = np.argsort(s)[::-1]
        top = s.max(keepdims=True)
    sgn = sgn[order]
    s = s[order]
    u = v[_ROWS[k] if k < len(_ROWS) else np.arange(k)[:, None], order]  # take_along_axis
    large = s > PINV_RCOND * top
    s = np.divide(1.0, s, where=large, out=s)
    if not all(large.tolist()):
        s[~large] = 0.0
    # numpy's transpose(vt) with vt = transpose(u * sgn): the product itself
    return np.matmul(u * sgn[None, :], np.multiply(s[:, None], u.T))


class RowWindow:
    """The last ``size`` rows added, oldest first, as contiguous arrays (what stacking a
    ``deque(maxlen=size)`` of them gives, without building the stack on every read).

    ``shapes``: one row's shape per array. Each row is written at ``t % size`` and
    ``t % size + size`` of arrays ``2 size`` long, so the window is always one slice of them.

    >>> import numpy as np
    >>> window = RowWindow(2, ())
    >>> for t in range(3):
    ...     window.push(np.float64(t))
    >>> window.arrays()[0].tolist()
    [1.0, 2.0]
    """

    def __init__(self, size: int, *shapes: tuple[int, ...]) -> None:
        self.size = int(size)
        if self.size < 0:  # as deque(maxlen=size); size 0 keeps no row
            raise ValueError(f"size must be non-negative, got {size!r}")
        self._buffers = [np.zeros((2 * self.size,) + tuple(shape)) for shape in shapes]
        self._count = 0     # rows added since the last clear

    def clear(self) -> None:
        """Forget every row."""
        self._count = 0

    def __len__(self) -> int:
        return min(self._count, self.size)

    def push(self, *rows: np.ndarray) -> None:
        """Add one row to each array (the oldest one leaves a full window)."""
        if self.size == 0:
            return
        i = self._count % self.size
        for buffer, row in zip(self._buffers, rows):
            buffer[i] = row
            buffer[i + self.size] = row
        self._count += 1

    def arrays(self) -> list[np.ndarray]:
        """The window of each array, ``(len(self),) + shape``, oldest row first (views: they
        change with the next :meth:`push`, so read them before it)."""
        t = self._count
        if t <= self.size:
            window = slice(0, t)
        else:
            start = t % self.size
            window = slice(start, start + self.size)
        return [buffer[window] for buffer in self._buffers]
