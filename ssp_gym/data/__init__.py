"""Demonstration data: numpy episodes and the Minari format.

* :class:`Episode`, :class:`Transitions`, :func:`make_segments`: plain arrays (no minari).
* :func:`collect_demonstrations`, :func:`load_episodes`, :func:`load_transitions`: Minari I/O
  (``minari`` is imported only inside these calls).
"""

from ssp_gym.data.episodes import (
    Episode,
    Transitions,
    episodes_to_transitions,
    make_segments,
    validate_episodes,
)
from ssp_gym.data.minari_io import (
    collect_demonstrations,
    dataset_root,
    default_dataset_id,
    load_episodes,
    load_transitions,
)

__all__ = [
    "Episode",
    "Transitions",
    "collect_demonstrations",
    "dataset_root",
    "default_dataset_id",
    "episodes_to_transitions",
    "load_episodes",
    "load_transitions",
    "make_segments",
    "validate_episodes",
]
