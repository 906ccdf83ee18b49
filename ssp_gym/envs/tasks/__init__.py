"""The five SSP tasks (entry points of the registered ids, see :mod:`ssp_gym.envs.registration`).

=========================  ==============================================================
``SSP/NeedleReach-v0``     :class:`NeedleReachEnv` -- tool tip just above a needle on the tray
``SSP/NeedlePick-v0``      :class:`NeedlePickEnv` -- grasp the needle, carry it to a goal in the air
``SSP/GauzeRetrieve-v0``   :class:`GauzeRetrieveEnv` -- grasp the gauze, carry it to a goal
``SSP/PegTransfer-v0``     :class:`PegTransferEnv` -- move a block from one peg to another
``SSP/PathFollow-v0``      :class:`PathFollowEnv` -- follow a straight, circular or triangular path
=========================  ==============================================================
"""

from ssp_gym.envs.tasks.path_follow import PATH_NAMES, PathFollowEnv
from ssp_gym.envs.tasks.peg_transfer import PegTransferEnv
from ssp_gym.envs.tasks.pick import GauzeRetrieveEnv, NeedlePickEnv
from ssp_gym.envs.tasks.reach import NeedleReachEnv

__all__ = [
    "PATH_NAMES",
    "GauzeRetrieveEnv",
    "NeedlePickEnv",
    "NeedleReachEnv",
    "PathFollowEnv",
    "PegTransferEnv",
]
