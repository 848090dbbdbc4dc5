"""The URDF export (chain, limits, collision capsules) against Pinocchio, and
Model.from_toml on the host's configuration file."""

import xml.etree.ElementTree as ET

import numpy as np
import pinocchio as pin
import pytest

import ctbot
from conftest import random_configs

LINKS = ["base_link"] + [f"link{i}" for i in range(1, 8)] + ["needle_tip"]


def test_urdf_structure_with_collision_shapes(model):
    root = ET.fromstring(model.urdf())
    assert root.get("name") == "ctbot"
    assert [link.get("name") for link in root.findall("link")] == LINKS
    per_link = {link.get("name"): link.findall("collision") for link in root.findall("link")}
    # A cylinder and two end spheres per part: carriage on link2, trunnion and tube on
    # link3, link 4 / link 5 on link4 / link5, bracket, driver, endoscope on link6,
    # the needle on needle_tip.
    counts = {name: len(c) for name, c in per_link.items()}
    assert counts == {
        "base_link": 0,
        "link1": 0,
        "link2": 3,
        "link3": 6,
        "link4": 3,
        "link5": 3,
        "link6": 9,
        "link7": 0,
        "needle_tip": 3,
    }
    cylinders = root.findall("link/collision/geometry/cylinder")
    assert len(cylinders) == 9
    radii = sorted(float(c.get("radius")) for c in cylinders)
    assert radii[0] == pytest.approx(1.27e-3 / 2) and radii[-1] == pytest.approx(0.05)
    needle = per_link["needle_tip"][0].find("geometry/cylinder")
    assert float(needle.get("length")) == pytest.approx(0.15)
    bare = ET.fromstring(model.urdf(name="bare", collision=False))
    assert bare.get("name") == "bare" and bare.findall("link/collision") == []


def test_pinocchio_fk_of_the_needle_tip_equals_model_fk(model, rng):
    pm = pin.buildModelFromXML(model.urdf())
    assert pm.nq == 7 and pm.nv == 7
    np.testing.assert_allclose(pm.lowerPositionLimit, model.lower)
    np.testing.assert_allclose(pm.upperPositionLimit, model.upper)
    data = pm.createData()
    tip = pm.getFrameId("needle_tip")
    for q in random_configs(model, rng, 200):
        pin.framesForwardKinematics(pm, data, q)
        np.testing.assert_allclose(data.oMf[tip].homogeneous, model.fk(q), atol=1e-12)
        # Every joint frame as well (URDF link i = kinematics frame i).
        frames = model.fk_all(q)
        for i in range(1, 8):
            np.testing.assert_allclose(
                data.oMf[pm.getFrameId(f"link{i}")].homogeneous, frames[i - 1], atol=1e-12
            )


def test_pinocchio_collision_cylinders_coincide_with_the_scene_capsules(scene, rng):
    model = scene.model
    urdf = scene.urdf()
    pm = pin.buildModelFromXML(urdf)
    geom = pin.buildGeomFromUrdfString(pm, urdf, pin.GeometryType.COLLISION)
    assert geom.ngeoms == 27
    data, gdata = pm.createData(), pin.GeometryData(geom)
    base = scene.base_pose
    inv = np.linalg.inv(base)
    for q in random_configs(model, rng, 20):
        pin.updateGeometryPlacements(pm, data, geom, gdata, q)
        ends, radii = scene.capsules(q)
        # The scene's capsules in the DH base frame (the URDF's world).
        ends_b = ends @ inv[:3, :3].T + inv[:3, 3]
        matched = set()
        spheres = []
        for k, obj in enumerate(geom.geometryObjects):
            m = gdata.oMg[k].homogeneous
            shape = obj.geometry
            if isinstance(shape, pin.coal.Cylinder):
                a = m @ [0, 0, -shape.halfLength, 1]
                b = m @ [0, 0, shape.halfLength, 1]
                err = np.linalg.norm(ends_b[:, 0] - a[:3], axis=1) + np.linalg.norm(
                    ends_b[:, 1] - b[:3], axis=1
                )
                i = int(np.argmin(err))
                assert err[i] < 1e-9 and shape.radius == pytest.approx(radii[i], abs=1e-15)
                matched.add(i)
            else:
                assert isinstance(shape, pin.coal.Sphere)
                spheres.append((m[:3, 3], shape.radius))
        assert matched == set(range(9))
        # Each sphere caps an end of a capsule of its radius (ends of adjacent parts
        # may coincide, so match on both); every capsule end is capped.
        capped = set()
        for c, r in spheres:
            for i in range(9):
                for e in range(2):
                    if np.linalg.norm(ends_b[i, e] - c) < 1e-9 and abs(r - radii[i]) < 1e-15:
                        capped.add((i, e))
        assert capped == {(i, e) for i in range(9) for e in range(2)}
        assert len(spheres) == 18


def test_model_from_toml_reads_the_robot_section(model, tmp_path, rng):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    paper = ctbot.Model.from_toml(empty)
    q = random_configs(model, rng, 1)[0]
    np.testing.assert_array_equal(paper.fk(q), model.fk(q))
    longer = tmp_path / "tool.toml"
    longer.write_text("[robot.tool]\nd = 0.2\n")
    m = ctbot.Model.from_toml(longer)
    assert m.dh[7, 2] == 0.2
    shift = np.eye(4)
    shift[2, 3] = 0.2 - 0.115
    np.testing.assert_allclose(m.fk(q), model.fk(q) @ shift, atol=1e-12)
    # Its URDF carries the longer tool too.
    pm = pin.buildModelFromXML(m.urdf())
    data = pm.createData()
    pin.framesForwardKinematics(pm, data, q)
    np.testing.assert_allclose(data.oMf[pm.getFrameId("needle_tip")].homogeneous, m.fk(q), atol=1e-12)


@pytest.mark.parametrize(
    "text, key",
    [
        ("[robot]\ncolour = 1\n", "robot.colour"),
        ("[robot.tool]\noffset = 0.1\n", "robot.tool.offset"),
        ("[robot.tool]\nd = \"long\"\n", "d"),
        ("[limits]\ngamma_default = 7.0\n", "limits.gamma_default"),
    ],
)
def test_model_from_toml_errors_name_the_key(tmp_path, text, key):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(ctbot.ModelError, match=key.replace(".", r"\.")):
        ctbot.Model.from_toml(p)


def test_model_from_toml_missing_file(tmp_path):
    with pytest.raises(ctbot.ModelError, match="cannot read"):
        ctbot.Model.from_toml(tmp_path / "nope.toml")
