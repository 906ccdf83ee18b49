"""Exact zone geometry, nogo parsing and validation (ssp_gym.envs.zones)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ssp_gym.envs.zones import (
    CylinderZone,
    SphereZone,
    default_zone,
    draw_zones,
    min_signed_distance,
    parse_nogo,
    validate_zones,
)

START = np.array([0.03, 0.0, 0.0])
TARGET = np.array([-0.03, 0.0, -0.02])


def test_sphere_hand_points() -> None:
    s = SphereZone(center=[0.0, 0.0, 0.0], radius=0.01)
    pts = np.array([[0.02, 0, 0], [0, 0, 0], [0, 0.005, 0], [0, 0, -0.01]])
    np.testing.assert_allclose(s.signed_distance(pts), [0.01, -0.01, -0.005, 0.0], atol=1e-15)
    assert s.contains(pts).tolist() == [False, True, True, False]


def test_cylinder_hand_points() -> None:
    c = CylinderZone(center=[0, 0, 0], axis=[0, 0, 2.0], radius=0.01, length=0.04)
    np.testing.assert_allclose(c.axis, [0, 0, 1])
    pts = np.array(
        [
            [0.02, 0, 0],  # radially outside by 1 cm
            [0, 0, 0.03],  # above the cap by 1 cm
            [0.013, 0, 0.024],  # outside the rim: hypot(3 mm, 4 mm) = 5 mm
            [0.0, 0.0, 0.0],  # centre: 1 cm from the side wall
            [0.008, 0.0, 0.019],  # inside, 1 mm from the cap
        ]
    )
    expected = [0.01, 0.01, 0.005, -0.01, -0.001]
    np.testing.assert_allclose(c.signed_distance(pts), expected, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1),
    st.floats(0.002, 0.03),
    st.floats(0.002, 0.08),
    st.lists(st.floats(-0.06, 0.06), min_size=3, max_size=3),
)
def test_cylinder_distance_matches_brute_force(axis, radius, length, point) -> None:
    """The closed form equals a dense sampling of the cylinder surface (outside) and its sign."""
    c = CylinderZone(center=[0.0, 0.0, 0.0], axis=axis, radius=radius, length=length)
    p = np.asarray(point)
    d = float(c.signed_distance(p)[0])
    # Inside test from first principles.
    z = p @ c.axis
    rho = np.linalg.norm(p - z * c.axis)
    inside = (abs(z) < length / 2) and (rho < radius)
    assert (d < 0) == inside or abs(d) < 1e-12
    # Distance to a sampled surface bounds |d| from above (sampling only overestimates).
    a = c.axis
    u = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    zz = np.linspace(-length / 2, length / 2, 40)
    rr = np.linspace(0, radius, 20)
    side = (radius * (np.cos(th)[:, None, None] * u + np.sin(th)[:, None, None] * v)
            + zz[None, :, None] * a).reshape(-1, 3)
    caps = np.concatenate(
        [
            (rr[:, None, None] * (np.cos(th)[None, :, None] * u + np.sin(th)[None, :, None] * v)
             + s * length / 2 * a).reshape(-1, 3)
            for s in (-1, 1)
        ]
    )
    surf = np.concatenate([side, caps])
    sampled = float(np.min(np.linalg.norm(surf - p, axis=1)))
    assert abs(d) <= sampled + 1e-12
    assert sampled - abs(d) < 2.5 * radius * (1 - math.cos(math.pi / 90)) + length / 39 + 1e-3


def test_default_zones_block_route_and_leave_margin() -> None:
    for shape in ("sphere", "cylinder"):
        zone = default_zone(shape, START, TARGET)
        mid = 0.5 * (START + TARGET)
        assert zone.contains(mid)[0], shape
        seg = START + np.linspace(0, 1, 101)[:, None] * (TARGET - START)
        assert zone.contains(seg).sum() > 20, shape
        dist = np.linalg.norm(TARGET - START)
        for p in (START, TARGET):
            assert zone.signed_distance(p)[0] >= 0.1 * dist - 1e-12
    cyl = default_zone("cylinder", START, TARGET)
    assert abs(cyl.axis @ (TARGET - START)) < 1e-9  # route crosses the axis at right angles


def test_parse_forms() -> None:
    assert parse_nogo(None, START, TARGET) == []
    assert parse_nogo([], START, TARGET) == []
    (s,) = parse_nogo("sphere", START, TARGET)
    assert isinstance(s, SphereZone)
    spec = [
        {"type": "sphere", "center": [0, 0, 0.1], "radius": 0.01},
        {"type": "cylinder", "center": [0, 0, 0], "axis": [1, 0, 0], "radius": 0.01,
         "length": 0.02},
        "cylinder",
    ]
    zones = parse_nogo(spec, START, TARGET)
    assert [type(z).__name__ for z in zones] == ["SphereZone", "CylinderZone", "CylinderZone"]
    rebuilt = parse_nogo([z.to_dict() for z in zones], START, TARGET)
    for a, b in zip(zones, rebuilt):
        da, db = a.to_dict(), b.to_dict()
        assert da.keys() == db.keys()
        for key, value in da.items():  # (normalising a unit axis again may move its last bit)
            want = pytest.approx(value, rel=0, abs=1e-15) if isinstance(value, list) else value
            assert db[key] == want, key
    p = np.array([[0.0, 0.0, 0.105]])
    assert min_signed_distance(zones, p) == pytest.approx(-0.005)
    assert min_signed_distance([], p) == math.inf


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("cube", "unknown no-go zone shape"),
        ({"type": "cone", "center": [0, 0, 0]}, "unknown no-go zone type"),
        ({"type": "sphere", "center": [0, 0, 0], "radius": 0.0}, "positive"),
        ({"type": "sphere", "center": [0, 0, 0], "radius": -1}, "positive"),
        ({"type": "sphere", "center": [0, 0], "radius": 0.01}, "3 entries"),
        ({"type": "sphere", "center": [0, 0, float("nan")], "radius": 0.01}, "finite"),
        ({"type": "sphere", "center": [0, 0, 0]}, "missing"),
        ({"type": "sphere", "center": [0, 0, 0], "radius": 0.01, "axis": [0, 0, 1]},
         "unknown keys"),
        ({"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 0], "radius": 0.01,
          "length": 0.02}, "non-zero"),
        ({"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1], "radius": 0.01,
          "length": 0}, "positive"),
        (42, "nogo must be"),
        ([["sphere"]], "nested"),
    ],
)
def test_bad_specs(spec, match) -> None:
    with pytest.raises(ValueError, match=match):
        parse_nogo(spec, START, TARGET)


def test_validate_zones_protects_points() -> None:
    zone = SphereZone(center=START, radius=0.005)
    with pytest.raises(ValueError, match="contains the start"):
        validate_zones([zone], {"start": START, "goal": TARGET})
    near = SphereZone(center=START + [0.006, 0, 0], radius=0.005)
    with pytest.raises(ValueError, match="too close to the start"):
        validate_zones([near], {"start": START}, margin=0.002)
    validate_zones([near], {"start": START}, margin=0.0005)


def test_draw_zones_headless() -> None:
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        zones = parse_nogo(["sphere", "cylinder"], START, TARGET)
        bodies = draw_zones(zones, cid)
        assert len(bodies) == 2
        for body, zone in zip(bodies, zones):
            pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=cid)
            np.testing.assert_allclose(pos, zone.center, atol=1e-9)
            assert p.getNumJoints(body, physicsClientId=cid) == 0
        # The drawn cylinder's z axis is the zone axis.
        rot = np.array(p.getMatrixFromQuaternion(p.getBasePositionAndOrientation(
            bodies[1], physicsClientId=cid)[1])).reshape(3, 3)
        np.testing.assert_allclose(rot[:, 2], zones[1].axis, atol=1e-9)
    finally:
        p.disconnect(cid)
