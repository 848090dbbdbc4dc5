"""ctbot.Scene on the known cases of the collision crate (crates/collision/tests/it/scene.rs)."""

import numpy as np
import pytest

import ctbot
from conftest import coarse_scene_kwargs, random_configs


@pytest.fixture(scope="module")
def free_scene() -> ctbot.Scene:
    """Robot, bore and table only."""
    return ctbot.Scene(patient=None)


def test_robot_at_zero_is_free_with_the_documented_clearance(scene):
    q = np.zeros(7)
    assert scene.check(q, margin=0.005) is None
    assert scene.collisions(q, margin=0.005) == []
    md = scene.min_distance(q)
    assert md["nearest"]["distance"] > 0.005
    assert set(md["parts"]) == set(scene.part_names)
    # Link 5 runs 20 cm anterior of the bore axis over the chest (skin at y = -0.10):
    # clearance 0.10 - 0.025 = 0.075 m to the trunk's surface.
    ends, radii = scene.capsules(q)
    link5 = scene.part_names.index("link 5")
    np.testing.assert_allclose(ends[link5, :, 1], -0.2, atol=1e-12)
    assert radii[link5] == 0.025
    skin = scene.structure_distance("skin", ends[link5, 0], ends[link5, 1], radii[link5])
    assert abs(skin["distance"] - 0.075) < 0.002, skin
    assert abs(np.linalg.norm(skin["on_capsule"] - skin["on_structure"]) - skin["distance"]) < 1e-4
    # The nearest thing to link 5 is no farther than the skin.
    assert md["parts"]["link 5"]["distance"] <= skin["distance"] + 1e-6
    # Witness points are consistent with the distances (the Rust test's tolerance).
    for i in (3, 17, 29):
        qi = random_configs(scene.model, np.random.default_rng(i), 1)[0]
        mdi = scene.min_distance(qi)
        for pd in mdi["parts"].values():
            if np.isfinite(pd["distance"]) and pd["distance"] > 0:
                gap = np.linalg.norm(pd["on_part"] - pd["on_other"])
                assert abs(gap - pd["distance"]) < 0.002 + 0.05 * pd["distance"], pd
            assert mdi["nearest"]["distance"] <= pd["distance"]


def test_a_bent_arm_pushed_into_the_bore_wall_collides(free_scene):
    found = None
    for q1 in (-0.15, 0.15):
        for k in range(16):
            q = np.array([q1, 0.0, k * np.pi / 8, 0.872, 0.872, 0.0, 0.0])
            hits = [
                c
                for c in free_scene.collisions(q)
                if c["part"] in ("link 4", "link 5") and c["other"] == "bore"
            ]
            if hits:
                found = (q, hits[0])
                break
        if found:
            break
    assert found is not None, "some bent configuration reaches the bore wall"
    q, c = found
    assert c["distance"] <= 0.0 and c["other_kind"] == "bore"
    assert free_scene.check(q) is not None
    # Independent geometry: the link's surface reaches beyond the bore radius.
    ends, radii = free_scene.capsules(q)
    i = free_scene.part_names.index(c["part"])
    reach = np.hypot(ends[i, :, 0], ends[i, :, 1]).max() + radii[i]
    assert reach >= 0.325 - 1e-4
    # A wider bore clears the same configuration of the bore.
    wide = ctbot.Scene(patient=None, bore_radius=0.6)
    assert not any(c["other"] == "bore" for c in wide.collisions(q))


def test_a_capsule_moved_against_the_bore_wall_collides(free_scene):
    ends, radii = free_scene.capsules(np.zeros(7))
    i = free_scene.part_names.index("link 4")
    # Radially in the scan plane (z = 0.555 m), x from 0.25 m outward; r = 0.025 m.
    for x, collides in ((0.29, False), (0.299, False), (0.31, True)):
        moved = ends.copy()
        moved[i] = [[0.25, 0.0, 0.555], [x, 0.0, 0.555]]
        hit = free_scene.check_capsules(moved, radii)
        if collides:
            assert hit is not None and hit["part"] == "link 4" and hit["other"] == "bore", hit
            assert hit["distance"] <= 0.0
        else:
            assert hit is None


def needle_in_left_lung(scene):
    """A collision-free configuration with the needle tip in the left lung, the needle
    crossing the rib cage between ribs 7 and 8 (the Rust test's construction)."""
    base = scene.base_pose
    inv_r, inv_t = base[:3, :3].T, -base[:3, :3].T @ base[:3, 3]
    model = scene.model
    y_ring = -0.5 * (
        0.098 * np.sqrt(1 - (0.10 / 0.17) ** 2) + 0.092 * np.sqrt(1 - (0.10 / 0.164) ** 2)
    )
    tip_y = -0.045
    for axis in ([0, 1, -0.5], [0, 1, -1.0], [0, 0.5, -1.0], [0, 1, -0.3]):
        a = np.array(axis, dtype=float)
        a /= np.linalg.norm(a)
        tip = np.array([0.10, tip_y, 0.542 + (tip_y - y_ring) * a[2] / a[1]])
        for seed in range(4):
            r = model.ik_needle(
                inv_r @ tip + inv_t,
                inv_r @ a,
                seed=np.array([0, 0, 0, 0.3, 0.3, 0.3, 0.05]),
                tol_position=1e-5,
                tol_orientation=1e-4,
                rng_seed=0xC0FFEE + seed,
            )
            if r.success and scene.check(r.q) is None:
                return r.q, a
    raise AssertionError("no collision-free IK solution with the tip in the lung")


def test_needle_tip_in_the_lung_is_allowed_but_the_driver_at_that_depth_is_not(scene):
    q, axis = needle_in_left_lung(scene)
    ns = scene.needle_state(q)
    assert ns["tip_inside_skin"]
    assert "left lung" in ns["tip_in"] and "skin" in ns["tip_in"], ns["tip_in"]
    np.testing.assert_allclose(ns["direction"], axis, atol=1e-3)
    # Depth along the needle to the analytic trunk surface (x/0.2)^2 + (y/0.1)^2 = 1.
    tip, d = ns["tip"], -axis
    qa = (d[0] / 0.2) ** 2 + (d[1] / 0.1) ** 2
    qb = 2 * (tip[0] * d[0] / 0.04 + tip[1] * d[1] / 0.01)
    qc = (tip[0] / 0.2) ** 2 + (tip[1] / 0.1) ** 2 - 1
    depth = (-qb + np.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)
    assert abs(ns["depth"] - depth) < 0.003, (ns["depth"], depth)
    e = ns["entry"]
    assert abs((e[0] / 0.2) ** 2 + (e[1] / 0.1) ** 2 - 1) < 0.03
    # The needle line: the tip lies inside the left lung.
    path = {h["name"]: h for h in scene.needle_path(q, ahead=0.0)}
    assert path["left lung"]["needle_allowed"] and path["left lung"]["first_hit"] is not None
    # The same depth with the needle driver: a collision with the skin.
    ends, radii = scene.capsules(q)
    names = scene.part_names
    ends[names.index("needle driver")] = ends[names.index("needle")]
    hit = scene.check_capsules(ends, radii)
    assert hit is not None
    assert (hit["part"], hit["other"]) == ("needle driver", "skin")


def test_needle_through_a_rib_is_reported_and_between_ribs_is_free(scene):
    # Rib 5 spans z 46.5..47.9 cm; at x = 0 its ring spans y -9.8..-9.2 cm.
    start = np.array([0.0, -0.15, 0.472])
    hits = {h["name"]: h for h in scene.path_hits(start, [0, 1.0, 0], 0.2)}
    rib = hits["ribs"]
    assert not rib["needle_allowed"] and rib["kind"] == "rib"
    assert abs(rib["first_hit"] - 0.052) < 0.001
    enter, leave = rib["intervals"][0]
    assert abs((leave - enter) - 0.006) < 0.001
    assert abs(hits["skin"]["first_hit"] - 0.05) < 0.0015
    ends, radii = scene.capsules(np.zeros(7))
    n = scene.part_names.index("needle")
    ends[n] = [start, [0.0, -0.085, 0.472]]
    hit = scene.check_capsules(ends, radii)
    assert (hit["part"], hit["other"]) == ("needle", "ribs")
    # Through the intercostal space between ribs 5 and 6: allowed.
    ends[n] = [[0.0, -0.15, 0.486], [0.0, -0.085, 0.486]]
    assert scene.check_capsules(ends, radii) is None


def test_check_many_and_distance_many_equal_the_loop(scene, model, rng):
    qs = random_configs(model, rng, 300)
    qs[:, 6] = 0.0
    many = scene.check_many(qs)
    assert many.dtype == np.bool_ and many.shape == (300,)
    loop = np.array([scene.check(q) is not None for q in qs])
    np.testing.assert_array_equal(many, loop)
    assert 0 < many.sum() < 300
    # A margin never frees a configuration.
    assert np.all(scene.check_many(qs, margin=0.01) >= many)
    d = scene.distance_many(qs[:40])
    np.testing.assert_array_equal(d, [scene.min_distance(q)["nearest"]["distance"] for q in qs[:40]])
    # Where the nearest clearance is clearly positive, the check agrees it is free.
    assert not np.any(loop[:40] & (d > 0.01))


def test_skin_mesh_is_the_closed_mird_trunk(scene):
    v, f = scene.skin_mesh()
    assert v.dtype == np.float64 and v.shape[1] == 3
    assert f.dtype == np.int64 and f.shape[1] == 3
    assert f.min() == 0 and f.max() == len(v) - 1
    # Closed two-manifold: every edge is shared by exactly two triangles.
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
    # Outward orientation and the MIRD trunk volume pi * 0.2 * 0.1 * 0.7 m^3 (within 2 %).
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert abs(volume / (np.pi * 0.2 * 0.1 * 0.7) - 1) < 0.02
    names = [n for n, _ in scene.structures]
    assert {"skin", "left lung", "right lung", "ribs"} <= set(names)
    mv, mf = scene.mesh("skin")
    np.testing.assert_array_equal(mv, v)
    assert scene.contains("skin", [0.0, 0.0, 0.3]) and not scene.contains("skin", [0.0, -0.2, 0.3])


def box_obj(path, lo, hi):
    """A closed, outward box as an OBJ file (1-based faces)."""
    x0, y0, z0 = lo
    x1, y1, z1 = hi
    verts = [(x, y, z) for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    quads = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    with open(path, "w") as fh:
        for p in verts:
            fh.write("v {} {} {}\n".format(*p))
        for q in quads:
            fh.write("f {} {} {} {}\n".format(*q))


def test_a_body_mesh_file_becomes_the_skin(tmp_path):
    path = tmp_path / "body.obj"
    # The MIRD trunk's bounding box, in millimetres.
    box_obj(path, (-200, -100, 0), (200, 100, 700))
    s = ctbot.Scene(patient=path, mesh_units="mm", sdf_step=0.01)
    v, f = s.skin_mesh()
    assert v.shape == (8, 3) and f.shape == (12, 3)
    np.testing.assert_allclose(v.min(axis=0), [-0.2, -0.1, 0.0])
    report = s.repair_report()
    assert report["polygons_triangulated"] == 6
    assert s.check(np.zeros(7)) is None
    ends, radii = s.capsules(np.zeros(7))
    i = s.part_names.index("link 5")
    link5 = s.structure_distance(0, ends[i, 0], ends[i, 1], radii[i])
    assert abs(link5["distance"] - 0.075) < 1e-4, link5
    # The same from a scene TOML file.
    toml = tmp_path / "scene.toml"
    toml.write_text(
        f'[bore]\nradius = 0.35\n[patient]\nkind = "mesh"\npath = "{path}"\n'
        '[patient.options]\nunits = "millimetres"\n[sdf]\nstep = 0.01\n'
    )
    t = ctbot.Scene.from_toml(toml)
    np.testing.assert_array_equal(t.skin_mesh()[0], v)
    assert "radius = 0.35" in t.config_toml()
    # Explicit arguments override the file; the [scene] layout of ctbot-workspace works.
    over = ctbot.Scene(config=toml, bore_radius=0.4, table=False)
    assert "radius = 0.4\n" in over.config_toml() and "enabled = false" in over.config_toml()
    nested = tmp_path / "nested.toml"
    nested.write_text(
        "[scene.bore]\nradius = 0.36\n[scene.patient]\nkind = \"none\"\n[workspace]\nsamples = 5\n"
    )
    n = ctbot.Scene.from_toml(nested, margin=0.002)
    assert n.structures == [] and n.margin == 0.002 and "radius = 0.36" in n.config_toml()


def test_an_implausible_body_mesh_is_warned_about_with_its_numbers(tmp_path):
    wide = tmp_path / "wide.obj"
    box_obj(wide, (-500, -100, 0), (500, 100, 1200))
    s = ctbot.Scene(patient=wide, mesh_units="mm", sdf_step=0.01)
    (warning,) = s.placement_warnings()
    assert "1.000 m wide" in warning and "0.650 m bore" in warning, warning
    standing = tmp_path / "standing.obj"
    box_obj(standing, (-200, -1000, 200), (200, 700, 500))
    text = " | ".join(ctbot.Scene(patient=standing, mesh_units="mm", sdf_step=0.01).placement_warnings())
    assert "passes through the table" in text and "along the bore axis" in text, text
    trunk = tmp_path / "trunk.obj"
    box_obj(trunk, (-200, -100, 0), (200, 100, 700))
    assert ctbot.Scene(patient=trunk, mesh_units="mm", sdf_step=0.01).placement_warnings() == []


def test_unknown_scene_keys_are_refused(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[bore]\nradiu = 0.3\n")
    with pytest.raises(ctbot.CollisionError, match="unknown field `radiu`"):
        ctbot.Scene.from_toml(bad)


def test_bad_mesh_files_raise_collision_error(tmp_path):
    assert issubclass(ctbot.CollisionError, ctbot.CtbotError)
    open_mesh = tmp_path / "open.obj"
    open_mesh.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n")
    with pytest.raises(ctbot.CollisionError, match="(?i)closed"):
        ctbot.Scene(patient=open_mesh, mesh_units="m")
    garbage = tmp_path / "garbage.stl"
    garbage.write_bytes(b"\x00\x01 not a mesh")
    with pytest.raises(ctbot.CollisionError):
        ctbot.Scene(patient=garbage)
    with pytest.raises(ctbot.CollisionError, match="missing.ply"):
        ctbot.Scene(patient=tmp_path / "missing.ply")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[bore]\nradius = 0.35\n[gantry]\ntilt = 1\n")
    with pytest.raises(ctbot.CollisionError, match="gantry"):
        ctbot.Scene.from_toml(bad_toml)
    bad_value = tmp_path / "bad_value.toml"
    bad_value.write_text("[bore]\nradius = 2.0\n[patient]\nkind = \"none\"\n")
    with pytest.raises(ctbot.CollisionError, match="outer_radius"):
        ctbot.Scene(config=bad_value)


@pytest.mark.parametrize(
    "call",
    [
        lambda s: s.check([0, 0, float("nan"), 0, 0, 0, 0]),
        lambda s: s.check(np.zeros(6)),
        lambda s: s.check_many(np.zeros((4, 6))),
        lambda s: s.check_many(np.zeros((4, 7), dtype=np.float32)),
        lambda s: s.check_many(np.zeros(7)),
        lambda s: s.check_many(np.full((2, 7), np.inf)),
        lambda s: s.distance_many(np.zeros((3, 8))),
        lambda s: s.check(np.zeros(7), margin=float("nan")),
        lambda s: s.min_distance(np.zeros((7, 1))),
        lambda s: s.needle_path(np.zeros(7), ahead=-1.0),
        lambda s: s.check_capsules(np.zeros((8, 2, 3)), np.zeros(9)),
        lambda s: s.path_hits([0, 0, 0], [0, 0, 0], 0.1),
        lambda s: s.mesh("liver"),
    ],
)
def test_bad_inputs_raise_invalid_input(free_scene, call):
    with pytest.raises(ctbot.InvalidInputError):
        call(free_scene)


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(bore_radius=float("nan")),
        dict(bore_radius=-0.3),
        dict(mesh_units="furlongs", patient=None),
        dict(patient=42),
        dict(patient=None, resolution=0.01),
    ],
)
def test_bad_scene_arguments_raise_invalid_input(kwargs):
    with pytest.raises(ctbot.InvalidInputError):
        ctbot.Scene(**kwargs)


def test_no_patient_has_no_skin(free_scene):
    assert free_scene.structures == []
    with pytest.raises(ctbot.CollisionError):
        free_scene.skin_mesh()
    with pytest.raises(ctbot.CollisionError):
        ctbot.workspace(free_scene, n=10)
    assert ctbot.Scene(**coarse_scene_kwargs(), bore=False).check(np.zeros(7)) is None
