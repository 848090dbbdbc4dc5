//! What the operator sees of the loop: in 3D Slicer over OpenIGTLink ([`IgtlDisplay`],
//! `ctbot procedure --igtl ADDR`) and in Foxglove ([`LiveDisplay`], `--live ADDR`).
//!
//! To 3D Slicer, after each check scan, in the scan's LPS millimetres:
//!
//! | device | message | what |
//! |---|---|---|
//! | `CheckScan` | IMAGE | the check scan as the host received it (`int16` HU, LPS flag) |
//! | `Needle` | TRANSFORM | the needle found: origin at its tip, z axis along it (toward the tip) |
//! | `Path` | POINT | `entry` and `tip` of the needle found, `target` as found again, `aim`: where the corrected path ends |
//! | `Decision` | STRING | the deviation and the decision, as the terminal shows them |

use crate::host::{Decision, Deviation, Host};
use crate::sim::perpendiculars;
use host_data::recording::{
    Color, CubePrimitive, CylinderPrimitive, FoxPose, JsonSchema, Message as _,
    Quaternion as FoxQuaternion, SceneEntity, SceneUpdate, Time, Vector3 as FoxVector3,
};
use igtl::{
    Body, DeviceName, Image, Message, Name, Point, Server, ServerOptions, Target, Timestamp,
};
use imaging::needle::NeedleDetection;
use imaging::volume::Volume;
use nalgebra::Vector3;
use std::time::{Duration, Instant};

/// The displays a procedure shows its checkpoints on (none, one or both).
#[derive(Default)]
pub struct Displays {
    /// 3D Slicer over OpenIGTLink.
    pub igtl: Option<IgtlDisplay>,
    /// The Foxglove live view.
    pub live: Option<LiveDisplay>,
}

impl Displays {
    /// Waits up to `wait` for the clients of every display to disconnect, so that they
    /// get everything sent (dropping a server closes its sockets at once).
    pub fn linger(&self, wait: Duration) {
        if let Some(d) = &self.igtl
            && d.clients() > 0
        {
            d.linger(wait);
        }
        if let Some(d) = &self.live
            && d.clients() > 0
        {
            d.linger(wait);
        }
    }
}

/// An OpenIGTLink server showing the loop to 3D Slicer.
pub struct IgtlDisplay {
    server: Server,
}

fn message(device: &str, body: Body) -> Message {
    Message {
        device: DeviceName::new(device),
        timestamp: Timestamp::from_nanos(
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0),
        ),
        body,
    }
}

fn point(name: &str, p: &Vector3<f64>, rgba: [u8; 4]) -> Point {
    Point {
        name: Name::new(name),
        group: Name::new("Procedure"),
        rgba,
        xyz: [p.x as f32, p.y as f32, p.z as f32],
        diameter: 2.0,
        owner: Name::new(""),
    }
}

impl IgtlDisplay {
    /// Listens on `addr`; with `wait`, waits up to that long for a first client.
    pub fn start(addr: &str, wait: Option<Duration>) -> std::io::Result<Self> {
        let opts = ServerOptions {
            // A check scan is some 20 MB on the wire; a client takes it at its pace.
            max_pending_bytes: 256 << 20,
            stall: Duration::from_secs(20),
            ..ServerOptions::default()
        };
        let server = Server::start(addr, opts)?;
        if let Some(w) = wait {
            let end = Instant::now() + w;
            while server.stats().clients == 0 && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
                while server.try_recv().is_some() {}
            }
        }
        Ok(Self { server })
    }

    /// Waits up to `wait` for every client to disconnect (what was sent is then
    /// delivered: dropping the server closes its sockets at once).
    pub fn linger(&self, wait: Duration) {
        let end = Instant::now() + wait;
        while self.server.stats().clients > 0 && Instant::now() < end {
            std::thread::sleep(Duration::from_millis(20));
            while self.server.try_recv().is_some() {}
        }
    }

    /// The address listened on.
    pub fn addr(&self) -> std::net::SocketAddr {
        self.server.local_addr()
    }

    /// Clients connected.
    pub fn clients(&self) -> u64 {
        self.server.stats().clients
    }

    /// Sends one checkpoint: the scan, the needle, the points, the decision.
    pub fn show(
        &self,
        scan: &Volume,
        d: &NeedleDetection,
        host: &Host,
        dev: &Deviation,
        decision: &Decision,
    ) {
        // Messages from clients (START_UP, GET_IMAGE, ...) are not served here.
        while self.server.try_recv().is_some() {}
        let a = scan.grid.affine();
        let m = std::array::from_fn(|r| std::array::from_fn(|c| a[(r, c)]));
        if let Ok(img) = Image::from_hu(scan.grid.dims, true, &m, &scan.data) {
            self.server
                .send(Target::All, message("CheckScan", Body::Image(img)));
        }
        let (tip, axis) = (Vector3::from(d.tip_lps_mm), Vector3::from(d.axis));
        let (b1, b2) = perpendiculars(&axis);
        let t =
            std::array::from_fn(|r| [b1[r] as f32, b2[r] as f32, axis[r] as f32, tip[r] as f32]);
        self.server
            .send(Target::All, message("Needle", Body::Transform(t)));
        let path = host.command.moved(&host.correction);
        let aim = host.anchor + host.anchor_dir * (host.final_depth_mm - host.anchor_depth_mm);
        let pts = vec![
            point("entry", &Vector3::from(d.entry_lps_mm), [255, 255, 0, 255]),
            point("tip", &tip, [255, 0, 0, 255]),
            point("target", &host.target, [0, 255, 0, 255]),
            point("aim", &aim, [0, 128, 255, 255]),
            point("path entry", &path.e(), [0, 128, 255, 255]),
        ];
        self.server
            .send(Target::All, message("Path", Body::Point(pts)));
        let text = format!(
            "tip {:.2} mm off the line, {:.1} deg, predicted miss {:.2} mm, remaining {:.1} mm -> {decision}",
            dev.lateral_offset_mm, dev.angle_deg, dev.predicted_miss_mm, dev.remaining_mm
        );
        self.server
            .send(Target::All, message("Decision", Body::string(text)));
    }
}

/// Topic of the procedure's scene (needle, plan, target, corrected path) in the live view.
pub const LIVE_SCENE: &str = "/procedure/scene";
/// Topic of each checkpoint (deviation, decision, detection) in the live view.
pub const LIVE_CHECKPOINT: &str = "/procedure/checkpoint";

/// A Foxglove live view of the loop (`ctbot procedure --live ADDR`): after each check
/// scan, a `foxglove.SceneUpdate` on [`LIVE_SCENE`] in the frame `ct` (the scan's LPS, in
/// metres) with the needle found (red), the planned path (green), the target as found
/// (yellow) and the corrected path from the tip (blue), and the checkpoint as JSON on
/// [`LIVE_CHECKPOINT`].
pub struct LiveDisplay {
    server: live::LiveServer,
    published: std::sync::atomic::AtomicU64,
}

fn cylinder(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    diameter_m: f64,
    rgba: [f64; 4],
) -> CylinderPrimitive {
    let (a, b) = (a * 1e-3, b * 1e-3);
    let d = b - a;
    let len = d.norm().max(1e-6);
    let q = nalgebra::UnitQuaternion::rotation_between(&Vector3::z(), &(d / len)).unwrap_or_else(
        || nalgebra::UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    );
    let c = (a + b) / 2.0;
    CylinderPrimitive {
        pose: FoxPose {
            position: FoxVector3 {
                x: c.x,
                y: c.y,
                z: c.z,
            },
            orientation: FoxQuaternion {
                x: q.i,
                y: q.j,
                z: q.k,
                w: q.w,
            },
        },
        size: FoxVector3 {
            x: diameter_m,
            y: diameter_m,
            z: len,
        },
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: Color {
            r: rgba[0],
            g: rgba[1],
            b: rgba[2],
            a: rgba[3],
        },
    }
}

impl LiveDisplay {
    /// Listens on `addr`; with `wait`, waits up to that long for a first client.
    pub fn start(addr: &str, wait: Option<Duration>) -> std::io::Result<Self> {
        let channels = vec![
            live::Channel {
                topic: LIVE_SCENE.into(),
                schema_name: SceneUpdate::SCHEMA_NAME.into(),
                schema: SceneUpdate::schema().to_string(),
            },
            live::Channel {
                topic: LIVE_CHECKPOINT.into(),
                schema_name: "ctbot.ProcedureCheckpoint".into(),
                schema: serde_json::json!({
                    "title": "ctbot.ProcedureCheckpoint",
                    "description": "A check scan of a procedure: its geometry and dose, the needle found, the deviation and the decision (docs/PROCEDURE.md)",
                    "type": "object"
                })
                .to_string(),
            },
        ];
        let server = live::LiveServer::start(
            addr,
            channels,
            live::LiveOptions {
                latched: vec![0, 1],
                ..live::LiveOptions::default()
            },
        )?;
        if let Some(w) = wait {
            let end = Instant::now() + w;
            while server.stats().clients == 0 && Instant::now() < end {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        Ok(Self {
            server,
            published: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// The address listened on.
    pub fn addr(&self) -> std::net::SocketAddr {
        self.server.local_addr()
    }

    /// Clients connected.
    pub fn clients(&self) -> u64 {
        self.server.stats().clients
    }

    /// Waits up to `wait` until every message published has gone to every client (or
    /// the clients left): a Foxglove client stays until the server closes.
    pub fn linger(&self, wait: Duration) {
        let end = Instant::now() + wait;
        let n = self.published.load(std::sync::atomic::Ordering::Relaxed);
        loop {
            let st = self.server.stats();
            if st.clients == 0 || st.sent >= n * st.clients || Instant::now() >= end {
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Publishes one checkpoint (`checkpoint`: its record as JSON).
    pub fn show(&self, d: &NeedleDetection, host: &Host, checkpoint: &serde_json::Value) {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos() as u64)
            .unwrap_or(0);
        let t = Time::from_ns(now);
        let (tip, entry) = (Vector3::from(d.tip_lps_mm), Vector3::from(d.entry_lps_mm));
        let outside = entry - Vector3::from(d.shaft_axis) * 40.0;
        let aim = host.anchor + host.anchor_dir * (host.final_depth_mm - host.anchor_depth_mm);
        let plan_end = host.plan.e()
            + host.plan.d() * (host.planned_target - host.plan.e()).dot(&host.plan.d());
        let mut needle = SceneEntity::new(t, "ct", "needle");
        needle.cylinders = vec![
            cylinder(&outside, &entry, 0.0013, [1.0, 0.2, 0.2, 1.0]),
            cylinder(&entry, &tip, 0.0013, [1.0, 0.0, 0.0, 1.0]),
        ];
        let mut plan = SceneEntity::new(t, "ct", "plan");
        plan.cylinders = vec![cylinder(
            &host.plan.e(),
            &plan_end,
            0.0008,
            [0.0, 0.8, 0.0, 0.5],
        )];
        let mut path = SceneEntity::new(t, "ct", "corrected_path");
        path.cylinders = vec![cylinder(&tip, &aim, 0.0008, [0.2, 0.5, 1.0, 0.8])];
        let mut target = SceneEntity::new(t, "ct", "target");
        let g = host.target * 1e-3;
        let s = 2.0 * host.target_radius_mm * 1e-3;
        target.cubes = vec![CubePrimitive {
            pose: FoxPose {
                position: FoxVector3 {
                    x: g.x,
                    y: g.y,
                    z: g.z,
                },
                orientation: FoxQuaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
            size: FoxVector3 { x: s, y: s, z: s },
            color: Color {
                r: 1.0,
                g: 0.9,
                b: 0.0,
                a: 0.6,
            },
        }];
        let update = SceneUpdate {
            deletions: Vec::new(),
            entities: vec![needle, plan, path, target],
        };
        for (ch, b) in [
            (0, serde_json::to_vec(&update)),
            (1, serde_json::to_vec(checkpoint)),
        ] {
            if let Ok(b) = b
                && self.server.publish(ch, now, &b)
            {
                self.published
                    .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            }
        }
    }
}
