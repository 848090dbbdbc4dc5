//! The patient mesh's placement: warnings for a body that cannot be where a patient lies.

use crate::common::scene;
use collision::mesh::{MeshLoadOptions, MeshUnits, RawMesh, TriMesh};
use collision::{
    BoreConfig, PlacementIssue, Scene, SceneConfig, Structure, StructureKind, TableConfig,
};

/// The placement issues of a box-shaped body in the default scene (or `cfg`).
fn issues_in(cfg: &SceneConfig, lo: [f64; 3], hi: [f64; 3]) -> Vec<PlacementIssue> {
    let opts = MeshLoadOptions {
        units: MeshUnits::Metres,
        ..Default::default()
    };
    let (mesh, _) = TriMesh::from_raw(&RawMesh::cuboid(lo, hi), &opts).expect("box");
    let body = Structure {
        name: "skin".into(),
        kind: StructureKind::Skin,
        mesh,
    };
    let s = Scene::from_structures(cfg, vec![body]).expect("scene");
    s.placement_warnings().to_vec()
}

fn issues(lo: [f64; 3], hi: [f64; 3]) -> Vec<PlacementIssue> {
    issues_in(&SceneConfig::default(), lo, hi)
}

#[test]
fn the_phantom_and_a_trunk_sized_box_on_the_table_are_plausible() {
    assert_eq!(scene().placement_warnings(), &[]);
    assert_eq!(issues([-0.2, -0.1, 0.0], [0.2, 0.1, 0.7]), vec![]);
}

#[test]
fn a_body_wider_than_the_bore_is_named_with_its_width() {
    let found = issues([-0.5, -0.1, 0.0], [0.5, 0.1, 1.2]);
    assert_eq!(found.len(), 1, "{found:?}");
    let PlacementIssue::WiderThanBore {
        width,
        bore_diameter,
        ..
    } = found[0]
    else {
        panic!("{found:?}");
    };
    assert!((width - 1.0).abs() < 1e-9 && (bore_diameter - 0.65).abs() < 1e-12);
    let text = found[0].to_string();
    assert!(
        text.contains("1.000 m wide") && text.contains("0.650 m bore"),
        "{text}"
    );
}

#[test]
fn a_body_off_the_bore_axis_pokes_out_of_the_bore() {
    let found = issues([0.05, -0.1, 0.0], [0.45, 0.1, 0.7]);
    assert_eq!(found.len(), 1, "{found:?}");
    let PlacementIssue::OutOfBore { reach, z, .. } = found[0] else {
        panic!("{found:?}");
    };
    assert!((reach - 0.45f64.hypot(0.1)).abs() < 1e-9, "{reach}");
    assert!((0.055..=0.7).contains(&z));
    assert!(found[0].to_string().contains("0.461 m from the bore axis"));
}

#[test]
fn a_body_standing_through_the_table_is_refused_by_name() {
    let found = issues([-0.2, -1.0, 0.2], [0.2, 0.7, 0.5]);
    assert!(found.iter().any(|i| matches!(i, PlacementIssue::NotAlongBore { length, depth, .. } if (length - 0.3).abs() < 1e-9 && (depth - 1.7).abs() < 1e-9)), "{found:?}");
    assert!(
        found.iter().any(|i| matches!(i, PlacementIssue::ThroughTable { back, table_bottom } if (back - 0.7).abs() < 1e-9 && (table_bottom - 0.17).abs() < 1e-12)),
        "{found:?}"
    );
    let text: Vec<String> = found.iter().map(|i| i.to_string()).collect();
    assert!(
        text.iter()
            .any(|t| t.contains("passes through the table") && t.contains("y = 0.700 m")),
        "{text:?}"
    );
}

#[test]
fn a_body_sinking_into_or_floating_above_the_table_is_named() {
    let sunk = issues([-0.2, -0.08, 0.0], [0.2, 0.13, 0.7]);
    assert!(
        matches!(sunk[..], [PlacementIssue::IntoTable { depth, .. }] if (depth - 0.03).abs() < 1e-9),
        "{sunk:?}"
    );
    let floating = issues([-0.1, -0.3, 0.0], [0.1, -0.1, 0.7]);
    assert!(
        matches!(floating[..], [PlacementIssue::AboveTable { gap, .. }] if (gap - 0.2).abs() < 1e-9),
        "{floating:?}"
    );
    assert!(floating[0].to_string().contains("floats 0.200 m above"));
}

#[test]
fn a_body_beside_the_gantry_or_off_the_table_is_named() {
    let feet_end = issues([-0.2, -0.1, -1.2], [0.2, 0.1, -0.5]);
    assert!(
        matches!(feet_end[..], [PlacementIssue::ClearOfGantry { z_range, .. }] if z_range == [-1.2, -0.5]),
        "{feet_end:?}"
    );
    let beyond = issues([-0.2, -0.1, 1.0], [0.2, 0.1, 1.7]);
    assert!(
        beyond
            .iter()
            .any(|i| matches!(i, PlacementIssue::OffTable { .. })),
        "{beyond:?}"
    );
}

#[test]
fn without_gantry_and_table_only_the_orientation_is_checked() {
    let cfg = SceneConfig {
        bore: BoreConfig {
            enabled: false,
            ..Default::default()
        },
        table: TableConfig {
            enabled: false,
            ..Default::default()
        },
        ..Default::default()
    };
    assert_eq!(issues_in(&cfg, [-0.5, -0.1, 0.0], [0.5, 0.1, 1.2]), vec![]);
    assert!(matches!(
        issues_in(&cfg, [-0.2, -1.0, 0.2], [0.2, 0.7, 0.5])[..],
        [PlacementIssue::NotAlongBore { .. }]
    ));
}
