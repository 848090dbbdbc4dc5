//! What the operator sees of the loop in 3D Slicer, over OpenIGTLink (`ctbot procedure
//! --igtl ADDR`), after each check scan, in the scan's LPS millimetres:
//!
//! | device | message | what |
//! |---|---|---|
//! | `CheckScan` | IMAGE | the check scan as the host received it (`int16` HU, LPS flag) |
//! | `Needle` | TRANSFORM | the needle found: origin at its tip, z axis along it (toward the tip) |
//! | `Path` | POINT | `entry` and `tip` of the needle found, `target` as found again, `aim`: where the corrected path ends |
//! | `Decision` | STRING | the deviation and the decision, as the terminal shows them |

use crate::host::{Decision, Deviation, Host};
use crate::sim::perpendiculars;
use igtl::{
    Body, DeviceName, Image, Message, Name, Point, Server, ServerOptions, Target, Timestamp,
};
use imaging::needle::NeedleDetection;
use imaging::volume::Volume;
use nalgebra::Vector3;
use std::time::{Duration, Instant};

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
