"""The seven SSP tasks (entry points of the registered ids, see :mod:`ssp_gym.envs.registration`).

=========================  ==============================================================
``SSP/NeedleReach-v0``     :class:`NeedleReachEnv` -- tool tip just above a needle on the tray
``SSP/NeedlePick-v0``      :class:`NeedlePickEnv` -- grasp the needle, carry it to a goal in the air
``SSP/GauzeRetrieve-v0``   :class:`GauzeRetrieveEnv` -- grasp the gauze, carry it to a goal
``SSP/PegTransfer-v0``     :class:`PegTransferEnv` -- move a block from one peg to another
``SSP/PathFollow-v0``      :class:`PathFollowEnv` -- follow a straight, circular or triangular path
``SSP/NeedleRegrasp-v0``   :class:`NeedleRegraspEnv` -- two arms: hand a held needle over, carry it
``SSP/BiPegTransfer-v0``   :class:`BiPegTransferEnv` -- two arms: peg transfer with a handover
=========================  ==============================================================

The two-arm tasks build on :class:`~ssp_gym.envs.bimanual.BimanualPSMEnv`.
"""

from ssp_gym.envs.tasks.bi_peg_transfer import BiPegTransferEnv
from ssp_gym.envs.tasks.needle_regrasp import NeedleRegraspEnv
from ssp_gym.envs.tasks.path_follow import PATH_NAMES, PathFollowEnv
from ssp_gym.envs.tasks.peg_transfer import PegTransferEnv
from ssp_gym.envs.tasks.pick import GauzeRetrieveEnv, NeedlePickEnv
from ssp_gym.envs.tasks.reach import NeedleReachEnv

__all__ = [
    "PATH_NAMES",
    "BiPegTransferEnv",
    "GauzeRetrieveEnv",
    "NeedlePickEnv",
    "NeedleReachEnv",
    "NeedleRegraspEnv",
    "PathFollowEnv",
    "PegTransferEnv",
]
