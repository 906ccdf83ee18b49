"""Filter settings whose assignment invalidates the cached row constants.

:class:`RowSetting` is the descriptor behind :class:`~ssp_gym.safety.SafetyFilter`'s
``gamma``, ``e_sdot``, ``e_s``, ``gain_max`` (and the other settings the CBF rows depend on).
"""

from __future__ import annotations

import numpy as np

__all__ = ["RowSetting"]


class RowSetting:
    """A :class:`~ssp_gym.safety.SafetyFilter` setting the CBF rows depend on.

    The filter keeps a :class:`~ssp_gym.safety.cbf.SingleRowBuilder` with the constants derived
    from these settings; assigning a new value (``filt.e_sdot = ...``) drops it so the next
    step rebuilds it. An array assigned equal to the current one keeps it.
    """

    # Only __set__: reads find the value in the instance __dict__ under the same name (a data
    # descriptor without __get__ does not shadow it), so they cost a plain attribute lookup.

    def __set_name__(self, owner: type, name: str) -> None:
        self.attr = name

    def __set__(self, obj: object, value) -> None:
        old = obj.__dict__.get(self.attr, _UNSET)
        obj.__dict__[self.attr] = value
        same = (
            isinstance(old, np.ndarray)
            and isinstance(value, np.ndarray)
            and old.shape == value.shape
            and bool(np.array_equal(old, value))
        ) or (old is value and not isinstance(value, np.ndarray))
        if not same:
            obj.__dict__["_row_builders"] = {}
            obj.__dict__["_last_rows"] = None  # rows for refilter() were built with the old value


_UNSET = object()
