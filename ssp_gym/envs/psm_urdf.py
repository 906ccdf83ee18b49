"""Generate the URDF of the PSM from its modified-DH parameters (primitive shapes only).

Each URDF link frame *is* the DH frame of the same number, so the simulator's joint values are
exactly the DH joint values of :mod:`ssp_gym.envs.kinematics`. The shipped file
``assets/psm.urdf`` is this module's output; regenerate it with
``python -m ssp_gym.envs.psm_urdf``. The arm has *no collision shapes*: it is a servoed tool that
never touches the scene physically (held objects are rigidly attached to the wrist, as SurRoL
does with a fixed constraint),
and the no-go zones are checked geometrically, so collision geometry would only cost time.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ssp_gym.envs import kinematics as kin

#: Path of the shipped URDF.
URDF_PATH = Path(__file__).resolve().parent / "assets" / "psm.urdf"

#: URDF joint names in simulator order: the six arm joints, then the two jaws.
JOINT_NAMES = (
    "outer_yaw",
    "outer_pitch",
    "insertion",
    "outer_roll",
    "wrist_pitch",
    "wrist_yaw",
    "jaw_left",
    "jaw_right",
)

#: Extra range of the URDF jaw limits beyond the real jaw range, rad.
JAW_LIMIT_SLACK = 0.2

_GREY = "0.75 0.75 0.78 1"
_DARK = "0.25 0.25 0.28 1"
_BLUE = "0.2 0.35 0.8 1"


def _fmt(v: np.ndarray) -> str:
    return " ".join(f"{x:.9g}" for x in np.where(np.abs(v) < 1e-12, 0.0, v))


def _origin(rot: np.ndarray, trans: np.ndarray) -> str:
    with warnings.catch_warnings():  # gimbal lock is harmless: the angles still give ``rot``
        warnings.simplefilter("ignore", UserWarning)
        rpy = Rotation.from_matrix(rot).as_euler("xyz")
    return f'<origin xyz="{_fmt(trans)}" rpy="{_fmt(rpy)}"/>'


def _inertial(mass: float, inertia: float) -> str:
    return (
        f'<inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass}"/>'
        f'<inertia ixx="{inertia}" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/>'
        "</inertial>"
    )


def _visual(geometry: str, xyz: str, rpy: str, rgba: str, name: str) -> str:
    return (
        f'<visual><origin xyz="{xyz}" rpy="{rpy}"/><geometry>{geometry}</geometry>'
        f'<material name="{name}"><color rgba="{rgba}"/></material></visual>'
    )


def build_urdf() -> str:
    """Return the URDF text of the PSM."""
    links: list[str] = []
    joints: list[str] = []
    # Base: the RCM, drawn as a short cannula above it and a small marker sphere.
    links.append(
        '<link name="rcm">'
        + _inertial(0.0, 0.0)
        + _visual('<sphere radius="0.003"/>', "0 0 0", "0 0 0", _DARK, "dark")
        + _visual('<cylinder radius="0.0045" length="0.04"/>', "0 0 0.02", "0 0 0", _BLUE, "blue")
        + "</link>"
    )
    shaft_len = float(kin.DH_D[3])
    visuals = {
        1: "",
        2: "",
        # Shaft: from frame 3's origin to the wrist, along z3.
        3: _visual(
            f'<cylinder radius="0.0042" length="{shaft_len}"/>',
            f"0 0 {shaft_len / 2}",
            "0 0 0",
            _GREY,
            "grey",
        ),
        4: _visual(
            '<cylinder radius="0.0042" length="0.004"/>', "0 0 -0.002", "0 0 0", _DARK, "dark"
        ),
        # Wrist clevis: from the pitch axis to the yaw axis along x5.
        5: _visual(
            f'<box size="{kin.WRIST_LINK} 0.005 0.004"/>',
            f"{kin.WRIST_LINK / 2} 0 0",
            "0 0 0",
            _DARK,
            "dark",
        ),
        6: _visual('<cylinder radius="0.0015" length="0.005"/>', "0 0 0", "0 0 0", _DARK, "dark"),
    }
    parent = "rcm"
    for i in range(6):
        name = f"link{i + 1}"
        mass, inertia = (0.1, 1e-3) if i == 2 else (0.02, 1e-6)
        links.append(f'<link name="{name}">{_inertial(mass, inertia)}{visuals[i + 1]}</link>')
        rot, trans = kin.joint_frame_fixed_transform(i)
        lo, hi = kin.JOINT_LOWER[i], kin.JOINT_UPPER[i]
        jtype = "prismatic" if i == kin.PRISMATIC_JOINT else "revolute"
        joints.append(
            f'<joint name="{JOINT_NAMES[i]}" type="{jtype}"><parent link="{parent}"/>'
            f'<child link="{name}"/>{_origin(rot, trans)}<axis xyz="0 0 1"/>'
            f'<limit lower="{lo:.9g}" upper="{hi:.9g}" effort="100" velocity="10"/></joint>'
        )
        parent = name
    # Jaws rotate about the wrist-yaw axis (z6); they extend along the tip direction, which in
    # frame 6 is +y (third column of R_6_TIP). Each jaw turns by half the opening angle.
    tip_dir = kin.R_6_TIP[:, 2]
    assert np.allclose(tip_dir, [0.0, 1.0, 0.0])
    half = kin.TOOL_TIP_OFFSET / 2
    for side, sign in (("left", 1.0), ("right", -1.0)):
        name = f"jaw_{side}"
        links.append(
            f'<link name="{name}">{_inertial(0.005, 1e-7)}'
            + _visual(
                f'<box size="0.0012 {kin.TOOL_TIP_OFFSET} 0.003"/>',
                f"{sign * 0.0006} {half} 0",
                "0 0 0",
                _GREY,
                "grey",
            )
            + "</link>"
        )
        # Each jaw turns by half the opening; the URDF limits leave JAW_LIMIT_SLACK on both
        # sides so that PyBullet's joint-limit constraints never fight the jaw motors (their
        # reaction on the wrist disturbed the wrist-yaw servo); the env clips jaw targets to the
        # real range.
        lo = kin.JAW_LOWER / 2 - JAW_LIMIT_SLACK
        hi = kin.JAW_UPPER / 2 + JAW_LIMIT_SLACK
        if sign < 0:
            lo, hi = -hi, -lo
        joints.append(
            f'<joint name="{name}" type="revolute"><parent link="link6"/><child link="{name}"/>'
            '<origin xyz="0 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/>'
            f'<limit lower="{lo:.9g}" upper="{hi:.9g}" effort="10" velocity="10"/></joint>'
        )
    body = "\n  ".join(links + joints)
    return f'<?xml version="1.0"?>\n<robot name="psm">\n  {body}\n</robot>\n'


def write_urdf(path: Path = URDF_PATH) -> Path:
    """Write :func:`build_urdf` to ``path`` and return it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(build_urdf())
    return path


if __name__ == "__main__":
    print(write_urdf())
