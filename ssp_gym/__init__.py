"""ssp-gym: safety-guaranteed surgical policy learning on simulated da Vinci PSM tasks.

Importing the package registers the Gymnasium environments ``SSP/NeedleReach-v0``,
``SSP/NeedlePick-v0``, ``SSP/GauzeRetrieve-v0``, ``SSP/PegTransfer-v0``,
``SSP/PathFollow-v0`` and the two-arm ``SSP/NeedleRegrasp-v0`` and ``SSP/BiPegTransfer-v0``
(see :mod:`ssp_gym.envs`).
"""

from ssp_gym.envs.registration import register_envs
from ssp_gym.version import __version__

register_envs()

from ssp_gym.wrappers.registration import register_safe_envs  # noqa: E402

register_safe_envs()

__all__ = ["__version__", "register_envs"]
