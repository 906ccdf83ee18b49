"""Where a benchmark's units run: the record each unit keeps of its host and device, and the
counts ``ssp-gym benchmark --status`` prints.

A training's ``unit.json`` and each cell file hold ``ran_on`` (:func:`ran_on`): the host name,
the device (with the GPU's name, :func:`~ssp_gym.devices.describe_device`) and, in a Ray task,
the node's address and the GPU ids Ray assigned to it. Units finished before the record existed
count as ``"not recorded"``.
"""

from __future__ import annotations

import socket
import sys
from collections import Counter
from collections.abc import Iterable
from typing import Any

__all__ = ["NOT_RECORDED", "count_places", "place_label", "ran_on"]

#: The place of a unit whose record predates ``ran_on``.
NOT_RECORDED = "not recorded"


def ran_on(device: Any = "cpu") -> dict[str, Any]:
    """Where the calling unit runs: ``{"host", "device"}``, and inside a Ray task also
    ``"node_ip"`` and ``"gpu_ids"`` (the GPUs Ray gave it, as strings)."""
    # (here, not at the top: start-up time of the command line, which imports this module)
    from ssp_gym.devices import describe_device

    where: dict[str, Any] = {"host": socket.gethostname(), "device": describe_device(device)}
    ray = sys.modules.get("ray")  # imported in a Ray worker; not imported here otherwise
    if ray is not None and ray.is_initialized():
        where["node_ip"] = ray.util.get_node_ip_address()
        where["gpu_ids"] = [str(i) for i in ray.get_gpu_ids()]
    return where


def place_label(record: Any) -> str:
    """``"host (device)"`` of a :func:`ran_on` record, with Ray's GPU ids when it was given
    some (``"host (cuda:0 (NVIDIA H100), Ray GPU 3)"``); :data:`NOT_RECORDED` without one."""
    if not isinstance(record, dict) or "host" not in record:
        return NOT_RECORDED
    label = f"{record['host']} ({record.get('device', '?')}"
    if record.get("gpu_ids"):
        label += f", Ray GPU {','.join(map(str, record['gpu_ids']))}"
    return label + ")"


def count_places(records: Iterable[Any]) -> dict[str, int]:
    """How many units ran at each :func:`place_label`, most first."""
    return dict(Counter(place_label(r) for r in records).most_common())
