//! The collision scene as Foxglove `SceneUpdate`s, so a session recording shows the bore,
//! the table, the patient and the moving robot in Foxglove's 3D panel.
//!
//! Frames: the scene (bore/patient) frame is `bore`; a `bore -> base` transform places
//! the robot base; the robot's capsules are drawn as cylinders in `bore`.

use crate::recording::{
    Color, CubePrimitive, CylinderPrimitive, FoxPose, FrameTransform, SceneEntity, SceneUpdate,
    Time, TriangleListPrimitive, Vector3 as FVec,
};
use collision::phantom::StructureKind;
use collision::scene::Scene;
use kinematics::{JointVector, Pose, Rotation3, Vector3};

/// Name of the scene frame in recordings.
pub const SCENE_FRAME: &str = "bore";

fn colour(kind: StructureKind) -> Color {
    let (r, g, b, a) = match kind {
        StructureKind::Skin => (0.95, 0.8, 0.7, 0.25),
        StructureKind::Lung => (0.9, 0.5, 0.6, 0.5),
        StructureKind::Rib | StructureKind::Spine | StructureKind::Scapula => {
            (0.95, 0.95, 0.9, 1.0)
        }
        StructureKind::Heart => (0.8, 0.1, 0.1, 0.8),
        StructureKind::Other => (0.6, 0.6, 0.6, 0.5),
    };
    Color { r, g, b, a }
}

fn fv(v: &Vector3) -> FVec {
    FVec {
        x: v.x,
        y: v.y,
        z: v.z,
    }
}

/// A cylinder from `a` to `b` of radius `r`.
fn cylinder(a: &Vector3, b: &Vector3, r: f64, color: Color) -> CylinderPrimitive {
    let d = b - a;
    let len = d.norm();
    let rot = if len > 1e-12 {
        Rotation3::rotation_between(&Vector3::z(), &d)
            .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI))
    } else {
        Rotation3::identity()
    };
    let centre = (a + b) * 0.5;
    CylinderPrimitive {
        pose: FoxPose::from_pose(&Pose::from_parts(centre.into(), rot)),
        size: FVec {
            x: 2.0 * r,
            y: 2.0 * r,
            z: len,
        },
        bottom_scale: 1.0,
        top_scale: 1.0,
        color,
    }
}

/// The static scene: bore, table and every patient structure.
pub fn static_scene(scene: &Scene, t: Time) -> SceneUpdate {
    let cfg = scene.config();
    let mut bore = SceneEntity::new(t, SCENE_FRAME, "bore");
    if cfg.bore.enabled {
        let c = Vector3::new(cfg.bore.axis_xy[0], cfg.bore.axis_xy[1], cfg.bore.center_z);
        let h = Vector3::new(0.0, 0.0, cfg.bore.depth / 2.0);
        bore.cylinders.push(cylinder(
            &(c - h),
            &(c + h),
            cfg.bore.radius,
            Color {
                r: 0.7,
                g: 0.75,
                b: 0.8,
                a: 0.12,
            },
        ));
    }
    let mut table = SceneEntity::new(t, SCENE_FRAME, "table");
    if cfg.table.enabled {
        let tb = &cfg.table;
        let centre = Vector3::new(
            0.0,
            0.5 * (tb.y_top + tb.y_bottom),
            0.5 * (tb.z_min + tb.z_max),
        );
        table.cubes.push(CubePrimitive {
            pose: FoxPose::from_pose(&Pose::from_parts(centre.into(), Rotation3::identity())),
            size: FVec {
                x: 2.0 * tb.half_width,
                y: (tb.y_bottom - tb.y_top).abs(),
                z: tb.z_max - tb.z_min,
            },
            color: Color {
                r: 0.3,
                g: 0.3,
                b: 0.35,
                a: 1.0,
            },
        });
    }
    let mut patient = SceneEntity::new(t, SCENE_FRAME, "patient");
    for s in scene.structures() {
        patient.triangles.push(TriangleListPrimitive {
            pose: FoxPose::from_pose(&Pose::identity()),
            points: s.mesh.vertices.iter().map(fv).collect(),
            color: colour(s.kind),
            colors: Vec::new(),
            indices: s.mesh.triangles.iter().flatten().copied().collect(),
        });
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![bore, table, patient],
    }
}

/// The robot's collision capsules at `q`, as cylinders in the scene frame.
pub fn robot_scene(scene: &Scene, q: &JointVector, t: Time) -> SceneUpdate {
    let (caps, _) = scene.place(q);
    let mut robot = SceneEntity::new(t, SCENE_FRAME, "robot");
    for c in caps.iter() {
        robot.cylinders.push(cylinder(
            &c.a,
            &c.b,
            c.radius,
            Color {
                r: 0.2,
                g: 0.4,
                b: 0.9,
                a: 0.9,
            },
        ));
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![robot],
    }
}

/// The `bore -> base` transform (the robot base in the scene).
pub fn base_transform(scene: &Scene, t: Time) -> FrameTransform {
    let p = FoxPose::from_pose(scene.base_pose());
    FrameTransform {
        timestamp: t,
        parent_frame_id: SCENE_FRAME.into(),
        child_frame_id: "base".into(),
        translation: p.position,
        rotation: p.orientation,
    }
}
