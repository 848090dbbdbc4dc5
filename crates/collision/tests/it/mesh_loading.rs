//! Loading user meshes: good and bad files of each format.

use crate::common::temp_dir;
use collision::mesh::{MeshError, MeshLoadOptions, MeshUnits, RawMesh, load_mesh};
use collision::{Obstacle, Other, PartId, Scene, SceneConfig, Structure, StructureKind};
use kinematics::{JointVector, Pose};

/// Cube corners of side `s` at the origin corner, plus one unreferenced vertex.
fn cube(s: f64) -> (Vec<[f64; 3]>, Vec<Vec<usize>>) {
    let raw = RawMesh::cuboid([0.0; 3], [s; 3]);
    let mut v = raw.vertices;
    v.push([9.0 * s, 9.0 * s, 9.0 * s]);
    let f = raw
        .polygons
        .iter()
        .map(|p| p.iter().map(|&i| i as usize).collect())
        .collect();
    (v, f)
}

fn tris(f: &[Vec<usize>]) -> Vec<[usize; 3]> {
    f.iter()
        .flat_map(|p| (1..p.len() - 1).map(move |k| [p[0], p[k], p[k + 1]]))
        .collect()
}

fn write_obj(path: &std::path::Path, v: &[[f64; 3]], f: &[Vec<usize>]) {
    let mut s = String::from("# test\no cube\n");
    for p in v {
        s += &format!("v {} {} {}\n", p[0], p[1], p[2]);
    }
    for p in f {
        s += "f";
        for i in p {
            s += &format!(" {}", i + 1);
        }
        s += "\n";
    }
    std::fs::write(path, s).expect("write obj");
}

fn write_ply_ascii(path: &std::path::Path, v: &[[f64; 3]], f: &[Vec<usize>]) {
    let mut s = format!(
        "ply\nformat ascii 1.0\ncomment test\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        v.len(),
        f.len()
    );
    for p in v {
        s += &format!("{} {} {}\n", p[0], p[1], p[2]);
    }
    for p in f {
        s += &format!("{}", p.len());
        for i in p {
            s += &format!(" {i}");
        }
        s += "\n";
    }
    std::fs::write(path, s).expect("write ply");
}

fn write_ply_binary(path: &std::path::Path, v: &[[f64; 3]], f: &[Vec<usize>]) {
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face {}\nproperty list uchar uint vertex_indices\nend_header\n",
        v.len(),
        f.len()
    )
    .into_bytes();
    for p in v {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
        b.push(200);
    }
    for p in f {
        b.push(p.len() as u8);
        for &i in p {
            b.extend_from_slice(&(i as u32).to_le_bytes());
        }
    }
    std::fs::write(path, b).expect("write ply");
}

fn write_stl(path: &std::path::Path, v: &[[f64; 3]], f: &[Vec<usize>], binary: bool) {
    let t = tris(f);
    if binary {
        let tri: Vec<stl_io::Triangle> = t
            .iter()
            .map(|t| stl_io::Triangle {
                normal: stl_io::Normal::new([0.0; 3]),
                vertices: t
                    .map(|i| stl_io::Vertex::new([v[i][0] as f32, v[i][1] as f32, v[i][2] as f32])),
            })
            .collect();
        let mut file = std::fs::File::create(path).expect("stl");
        stl_io::write_stl(&mut file, tri.iter()).expect("write stl");
    } else {
        let mut s = String::from("solid cube\n");
        for t in &t {
            s += " facet normal 0 0 0\n  outer loop\n";
            for &i in t {
                s += &format!("   vertex {} {} {}\n", v[i][0], v[i][1], v[i][2]);
            }
            s += "  endloop\n endfacet\n";
        }
        s += "endsolid cube\n";
        std::fs::write(path, s).expect("write stl");
    }
}

fn metres() -> MeshLoadOptions {
    MeshLoadOptions {
        units: MeshUnits::Metres,
        ..Default::default()
    }
}

#[test]
fn good_files_of_every_format_load_with_a_repair_report() {
    let d = temp_dir("good");
    let (v, f) = cube(0.2);
    write_obj(&d.join("cube.obj"), &v, &f);
    write_ply_ascii(&d.join("cube.ply"), &v, &f);
    write_ply_binary(&d.join("cube_bin.PLY"), &v, &f);
    write_stl(&d.join("cube.stl"), &v, &f, false);
    write_stl(&d.join("cube_bin.stl"), &v, &f, true);
    for name in [
        "cube.obj",
        "cube.ply",
        "cube_bin.PLY",
        "cube.stl",
        "cube_bin.stl",
    ] {
        let (m, r) = load_mesh(&d.join(name), &metres()).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(
            (m.signed_volume() - 0.008).abs() < 1e-6,
            "{name}: {}",
            m.signed_volume()
        );
        assert_eq!(m.vertices.len(), 8, "{name}");
        assert_eq!(m.triangles.len(), 12, "{name}");
        assert_eq!(r.components, 1);
        if !name.ends_with("stl") {
            assert_eq!(r.polygons_triangulated, 6, "{name}: quads");
            assert!(r.changed());
        }
        if name.ends_with("ply") || name.ends_with("PLY") {
            // (tobj already drops unreferenced OBJ vertices.)
            assert_eq!(r.unreferenced_vertices_removed, 1, "{name}: {r:?}");
        }
    }
}

#[test]
fn bad_files_give_clear_errors() {
    let d = temp_dir("bad");
    let (mut v, f) = cube(0.2);
    // Empty.
    std::fs::write(d.join("empty.obj"), "# nothing\n").expect("write");
    assert!(matches!(
        load_mesh(&d.join("empty.obj"), &metres()),
        Err(MeshError::Empty) | Err(MeshError::Parse { .. })
    ));
    write_ply_ascii(&d.join("empty.ply"), &[], &[]);
    assert!(matches!(
        load_mesh(&d.join("empty.ply"), &metres()),
        Err(MeshError::Empty)
    ));
    // NaN.
    let mut vn = v.clone();
    vn[2][1] = f64::NAN;
    write_ply_ascii(&d.join("nan.ply"), &vn, &f);
    assert!(matches!(
        load_mesh(&d.join("nan.ply"), &metres()),
        Err(MeshError::NonFinite { vertex: 2 })
    ));
    // Open (one face missing).
    write_obj(&d.join("open.obj"), &v, &f[1..]);
    assert!(matches!(
        load_mesh(&d.join("open.obj"), &metres()),
        Err(MeshError::NotClosed { boundary_edges: 4 })
    ));
    write_stl(&d.join("open.stl"), &v, &f[1..], false);
    assert!(matches!(
        load_mesh(&d.join("open.stl"), &metres()),
        Err(MeshError::NotClosed { .. })
    ));
    // Non-manifold: an extra triangle on an existing edge.
    let mut fnm = f.clone();
    fnm.push(vec![0, 1, 8]);
    write_obj(&d.join("nm.obj"), &v, &fnm);
    assert!(matches!(
        load_mesh(&d.join("nm.obj"), &metres()),
        Err(MeshError::NonManifold { .. })
    ));
    // Bad index.
    let mut fb = f.clone();
    fb[0][0] = 42;
    write_ply_ascii(&d.join("index.ply"), &v, &fb);
    assert!(matches!(
        load_mesh(&d.join("index.ply"), &metres()),
        Err(MeshError::BadIndex { index: 42, .. })
    ));
    // Wrong units: a 200 mm cube read as metres is 200 m.
    let (vmm, _) = cube(200.0);
    write_stl(&d.join("mm.stl"), &vmm, &f, true);
    assert!(matches!(
        load_mesh(&d.join("mm.stl"), &metres()),
        Err(MeshError::WrongUnits { .. })
    ));
    // Truncated binary PLY and garbage.
    std::fs::write(d.join("trunc.ply"), b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\x00\x00").expect("w");
    assert!(matches!(
        load_mesh(&d.join("trunc.ply"), &metres()),
        Err(MeshError::Parse { .. })
    ));
    std::fs::write(d.join("junk.ply"), "not a mesh").expect("w");
    assert!(matches!(
        load_mesh(&d.join("junk.ply"), &metres()),
        Err(MeshError::Parse { .. })
    ));
    assert!(matches!(
        load_mesh(&d.join("x.dae"), &metres()),
        Err(MeshError::UnknownFormat(_))
    ));
    assert!(matches!(
        load_mesh(&d.join("missing.obj"), &metres()),
        Err(MeshError::Parse { .. }) | Err(MeshError::Io { .. })
    ));
    // The error messages say what is wrong.
    let e = load_mesh(&d.join("open.obj"), &metres())
        .expect_err("open")
        .to_string();
    assert!(e.contains("not closed"), "{e}");
    v.truncate(8);
}

#[test]
fn repairs_are_reported() {
    let d = temp_dir("repair");
    let (v, mut f) = cube(0.2);
    // Degenerate triangles (repeated corner, zero area) and a duplicate.
    f.push(vec![0, 0, 1]);
    f.push(vec![0, 1, 1]);
    f.push(vec![4, 5, 6]);
    f.push(vec![4, 6, 7]);
    // One face flipped.
    f[2].reverse();
    write_obj(&d.join("repair.obj"), &v, &f);
    let (m, r) = load_mesh(&d.join("repair.obj"), &metres()).expect("repaired");
    assert_eq!(r.degenerate_triangles_removed, 2, "{r:?}");
    assert!(r.duplicate_triangles_removed >= 1, "{r:?}");
    assert_eq!(r.triangles_reoriented, 2, "{r:?}");
    assert!((m.signed_volume() - 0.008).abs() < 1e-6);
    // For people: one line, no Debug struct.
    let text = r.to_string();
    assert!(text.contains("2 degenerate triangles removed"), "{text}");
    assert!(text.contains("2 triangles reoriented"), "{text}");
    assert!(text.ends_with("units as given, scale 1; 1 shell"), "{text}");
    assert!(
        !text.contains('{') && !text.contains("RepairReport"),
        "{text}"
    );
    // Inside-out mesh: flipped.
    let (v2, mut f2) = cube(0.2);
    for p in &mut f2 {
        p.reverse();
    }
    write_ply_ascii(&d.join("inv.ply"), &v2, &f2);
    let (m, r) = load_mesh(&d.join("inv.ply"), &metres()).expect("flipped");
    assert!(r.flipped_inside_out);
    assert!(m.signed_volume() > 0.0);
    // Millimetres guessed.
    let (vmm, fmm) = cube(200.0);
    write_stl(&d.join("mm.stl"), &vmm, &fmm, false);
    let (m, r) = load_mesh(&d.join("mm.stl"), &MeshLoadOptions::default()).expect("auto units");
    assert_eq!(r.units_guessed, Some(MeshUnits::Millimetres));
    assert!(
        r.to_string()
            .contains("units millimetres (guessed), scale 0.001"),
        "{r}"
    );
    assert!((m.signed_volume() - 0.008).abs() < 1e-6);
    // Explicit millimetres with a translation.
    let opts = MeshLoadOptions {
        units: MeshUnits::Millimetres,
        translation: [1.0, 0.0, 0.0],
        ..Default::default()
    };
    let (m, _) = load_mesh(&d.join("mm.stl"), &opts).expect("mm");
    assert!((m.bbox().0.x - 1.0).abs() < 1e-9);
}

#[test]
fn a_user_mesh_is_a_closed_patient() {
    let d = temp_dir("user");
    // A 0.4 x 0.2 x 0.7 m box "dummy" standing in for the trunk.
    let (mut v, f) = cube(1.0);
    for p in &mut v {
        *p = [p[0] * 0.4 - 0.2, p[1] * 0.2 - 0.1, p[2] * 0.7];
    }
    v.truncate(8);
    write_ply_ascii(&d.join("dummy.ply"), &v, &f);
    let (mesh, _) = load_mesh(&d.join("dummy.ply"), &metres()).expect("dummy");
    let cfg = SceneConfig {
        sdf: collision::SdfConfig {
            step: 0.01,
            pad: 0.04,
            exact_band: 0.045,
        },
        ..Default::default()
    };
    let s = Scene::from_structures(
        &cfg,
        vec![Structure {
            name: "dummy".into(),
            kind: StructureKind::Skin,
            mesh,
        }],
    )
    .expect("scene");
    assert_eq!(s.check(&JointVector::zeros(), 0.005), Ok(()));
    let base = Pose::from_parts(
        nalgebra::Translation3::new(0.0, 0.0, 0.45),
        s.base_pose().rotation,
    );
    let (caps, _) = s.robot().place(&base, &JointVector::zeros());
    let all = s.collisions_placed(&caps, 0.0);
    assert!(
        all.iter()
            .any(|c| c.part == PartId::Link4 && c.other == Other::Obstacle(Obstacle::Structure(0)))
    );
    // The fast check agrees.
    assert!(s.check_placed(&caps, 0.0).is_err());
    // Through the config (file path + units): the repair report is kept.
    let cfg = SceneConfig {
        patient: collision::PatientConfig::Mesh {
            path: d.join("dummy.ply").display().to_string(),
            options: metres(),
        },
        sdf: cfg.sdf,
        ..Default::default()
    };
    let s = Scene::new(&cfg).expect("scene from file");
    assert_eq!(
        s.patient_repair_report().map(|r| r.polygons_triangulated),
        Some(6)
    );
    assert_eq!(s.check(&JointVector::zeros(), 0.005), Ok(()));
}
