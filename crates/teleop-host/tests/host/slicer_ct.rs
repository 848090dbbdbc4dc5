//! 3D Slicer's TARGETING on a CT session: a synthetic chest CT written as NRRD, the
//! session's scene built from it, and a client speaking OpenIGTLink to the Slicer
//! driver. The imaging planner answers (its numbers in the reply, the plan to fly the
//! same as the planner's own), and an organ at risk in the way makes it refuse with that
//! reason.

use crate::common::{temp_dir, write_chest_ct as write_ct};
use igtl::{Body, DeviceName, Message, Timestamp};
use imaging::volume::Volume;
use kinematics::{JointVector, RobotModel, Vector3};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::time::{Duration, Instant};
use teleop_host::config::parse_config;
use teleop_host::cycle::{Driver, MultiDriver, View};
use teleop_host::slicer::{Phase, SlicerDriver, SlicerOptions, Targeted};

/// The lung target between ribs 8 and 9 (LPS mm, the phantom's frame).
const TARGET: [f64; 3] = [-85.0, -30.0, 570.0];

/// An organ-at-risk label map on the CT's grid: a slab of the trunk 10 to 25 mm in front
/// of the target (anterior, toward the robot), 20 cm wide, which every needle path to
/// the target must cross.
fn write_slab(dir: &Path, ct: &Volume) -> std::path::PathBuf {
    let mut labels = Volume::filled(ct.grid.clone(), 0.0);
    let t = Vector3::from(TARGET);
    for idx in 0..labels.data.len() {
        let [i, j, k] = ct.grid.ijk(idx);
        let p = ct.grid.to_lps(&Vector3::new(i as f64, j as f64, k as f64));
        let front = t.y - p.y;
        if (10.0..=25.0).contains(&front)
            && (p.x - t.x).abs() <= 100.0
            && collision::phantom::inside_trunk(&(p * 1e-3))
        {
            labels.data[idx] = 1.0;
        }
    }
    let p = dir.join("slab.nrrd");
    imaging::io::nrrd::write_nrrd(&labels, &p, false).expect("write labels");
    p
}

fn ct_config(scan: &Path, organ: Option<&Path>) -> teleop_host::config::Config {
    let organ = organ
        .map(|o| {
            format!(
                "[[scene.patient.organs_at_risk]]\npath = \"{}\"\nlabel = 1\nname = \"vessel\"\n",
                o.display()
            )
        })
        .unwrap_or_default();
    parse_config(
        &format!(
            "[scene.patient]\nkind = \"ct\"\npath = \"{}\"\ntarget_lps_mm = {TARGET:?}\n{organ}",
            scan.display()
        ),
        &[],
        "",
    )
    .expect("CT config")
}

fn view(t: f64) -> View {
    View::at_rest(t, JointVector::zeros(), true, 0.5)
}

/// Slicer's side: sends messages and collects what comes back.
struct Client {
    sock: TcpStream,
    buf: Vec<u8>,
    got: Vec<Message>,
}

impl Client {
    fn connect(addr: std::net::SocketAddr) -> Self {
        let sock = TcpStream::connect(addr).expect("connect");
        sock.set_nonblocking(true).expect("nonblocking");
        Self {
            sock,
            buf: Vec::new(),
            got: Vec::new(),
        }
    }

    fn send(&mut self, device: &str, body: Body) {
        let mut b = Vec::new();
        igtl::codec::encode(
            &Message {
                device: DeviceName::new(device),
                timestamp: Timestamp::default(),
                body,
            },
            &mut b,
        );
        self.sock.set_nonblocking(false).expect("blocking");
        self.sock.write_all(&b).expect("send");
        self.sock.set_nonblocking(true).expect("nonblocking");
    }

    fn read(&mut self) {
        let mut tmp = [0u8; 65536];
        while let Ok(n) = self.sock.read(&mut tmp) {
            if n == 0 {
                break;
            }
            self.buf.extend_from_slice(&tmp[..n]);
        }
        let mut pos = 0;
        loop {
            // The scan is larger than the codec reads (1 MiB): its body is decoded here.
            if let Some(h) = igtl::codec::parse_header(&self.buf[pos..])
                && h.type_name.as_str() == "IMAGE"
            {
                let end = pos + igtl::codec::HEADER_SIZE + h.body_size as usize;
                if self.buf.len() < end {
                    break;
                }
                let body = &self.buf[pos + igtl::codec::HEADER_SIZE..end];
                assert_eq!(igtl::codec::crc64(body), h.crc, "IMAGE CRC-64");
                let img = igtl::image::decode_image(body).expect("IMAGE body");
                self.got.push(Message {
                    device: h.device,
                    timestamp: h.timestamp,
                    body: Body::Image(img),
                });
                pos = end;
                continue;
            }
            match igtl::codec::decode(&self.buf[pos..]) {
                Ok(Some((m, used))) => {
                    pos += used;
                    self.got.push(m);
                }
                _ => break,
            }
        }
        self.buf.drain(..pos);
    }

    /// The STATUS `device` with `name` that arrived, if any: (code, message).
    fn status(&self, device: &str, name: &str) -> Option<(u16, String)> {
        self.got.iter().find_map(|m| match &m.body {
            Body::Status {
                code,
                error_name,
                message,
                ..
            } if m.device.as_str() == device && error_name.as_str() == name => {
                Some((*code, message.clone()))
            }
            _ => None,
        })
    }
}

/// Polls the driver until the STATUS `TARGET` arrives; returns it and the seconds from
/// the target's sending to its arrival.
fn target_reply(
    d: &mut SlicerDriver<'_>,
    c: &mut Client,
    k: &mut u64,
    target: [f32; 3],
) -> ((u16, String, String), f64) {
    let mut t = [[0.0f32; 4]; 3];
    for (i, row) in t.iter_mut().enumerate() {
        row[i] = 1.0;
        row[3] = target[i];
    }
    c.send("TGT_2", Body::Transform(t));
    let sent = Instant::now();
    let until = sent + Duration::from_secs(300);
    loop {
        assert!(Instant::now() < until, "no TARGET reply: {:?}", c.got);
        *k += 1;
        d.poll(&view(*k as f64 * 0.0025), &mut Vec::new())
            .expect("poll");
        c.read();
        for name in ["REACHABLE", "UNREACHABLE"] {
            if let Some((code, text)) = c.status("TARGET", name) {
                return ((code, name.to_string(), text), sent.elapsed().as_secs_f64());
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Starts the Slicer driver on the CT session of `cfg`, sends TARGETING (no calibration:
/// the CT frame is the session's placement of the scan) and the target; returns the
/// TARGET reply, its time and the driver's targeted state; then asks for the scan
/// (GET_IMAGE) and returns it.
fn targeting(
    cfg: &teleop_host::config::Config,
    target: [f32; 3],
) -> ((u16, String, String), f64, Option<Targeted>, igtl::Image) {
    let model = RobotModel::new(cfg.robot).expect("model");
    let session = teleop_host::app::build_session(cfg).expect("CT session scene");
    assert_eq!(session.planner.name(), "ct");
    let mut inner = MultiDriver::new(Vec::new(), None);
    let mut d = SlicerDriver::start(
        &mut inner as &mut dyn Driver,
        session.planner,
        model,
        SlicerOptions::new("127.0.0.1:0"),
    )
    .expect("server");
    assert_eq!(d.workflow().frames().calibration_source(), "nominal");
    let mut c = Client::connect(d.local_addr());
    c.send("CMD_1", Body::string("TARGETING"));
    let mut k = 0;
    let until = Instant::now() + Duration::from_secs(30);
    while d.workflow().phase() != Phase::Targeting {
        assert!(Instant::now() < until, "TARGETING refused: {:?}", c.got);
        k += 1;
        d.poll(&view(k as f64 * 0.0025), &mut Vec::new())
            .expect("poll");
        c.read();
        std::thread::sleep(Duration::from_millis(2));
    }
    let (reply, secs) = target_reply(&mut d, &mut c, &mut k, target);
    c.send("CT", Body::GetImage);
    let until = Instant::now() + Duration::from_secs(60);
    let image = loop {
        assert!(Instant::now() < until, "no IMAGE: {:?}", c.got.len());
        k += 1;
        d.poll(&view(k as f64 * 0.0025), &mut Vec::new())
            .expect("poll");
        c.read();
        if let Some(img) = c.got.iter().find_map(|m| match &m.body {
            Body::Image(img) if m.device.as_str() == "CT" => Some(img.clone()),
            _ => None,
        }) {
            break img;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    (reply, secs, d.workflow().target().cloned(), image)
}

fn number(text: &str, key: &str) -> f64 {
    text.split("; ")
        .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
        .unwrap_or_else(|| panic!("no {key} in {text}"))
        .parse()
        .unwrap_or_else(|e| panic!("{key} in {text}: {e}"))
}

#[test]
fn targeting_on_a_ct_session_answers_with_the_imaging_planner() {
    let dir = temp_dir("slicer-ct");
    let (scan, ct) = write_ct(&dir);
    let cfg = ct_config(&scan, None);
    let target = TARGET.map(|x| x as f32);
    let ((code, name, text), secs, targeted, image) = targeting(&cfg, target);
    eprintln!("TARGETING -> reply on the synthetic CT: {secs:.2} s: {text}");
    assert_eq!((code, name.as_str()), (1, "REACHABLE"), "{text}");
    assert!(text.starts_with("reachable; planner=ct; "), "{text}");
    // The imaging planner's own answer on the same scan and scene.
    let model = RobotModel::new(cfg.robot).expect("model");
    let built = teleop_host::ct::build(&cfg, &indicatif::ProgressBar::hidden()).expect("CT");
    let mut o = teleop_host::slicer::planner::ct_plan_options();
    o.reach.margin = teleop_host::app::settings(&cfg).expect("settings").margin;
    let p = &built.patient;
    let r = imaging::plan::plan(
        &imaging::plan::PlanImage::of(p),
        &built.scene,
        &model,
        &Vector3::from(TARGET),
        &o,
    )
    .expect("the imaging planner plans the target");
    let best = &r.plans[0];
    assert_eq!(number(&text, "directions_tried") as usize, r.candidates);
    assert_eq!(
        number(&text, "directions_feasible") as usize,
        r.cone.directions
    );
    assert!(
        (number(&text, "depth_mm") - best.depth_mm).abs() < 0.06,
        "{text}"
    );
    assert!(
        (number(&text, "robot_clearance_mm") - best.robot_clearance_mm).abs() < 0.06,
        "{text}"
    );
    assert!(text.contains(&format!(
        "entry_lps_mm=[{:.1}, {:.1}, {:.1}]",
        best.entry_lps_mm[0], best.entry_lps_mm[1], best.entry_lps_mm[2]
    )));
    // Uncalibrated, the CT frame is the nominal placement: the entry comes back in LPS.
    assert!(text.contains("placement=nominal"), "{text}");
    assert!(text.contains(&format!(
        "entry_mm=[{:.1}, {:.1}, {:.1}]",
        best.entry_lps_mm[0], best.entry_lps_mm[1], best.entry_lps_mm[2]
    )));
    // MOVE_TO_TARGET would fly the imaging plan (demo::biopsy_plan of the best).
    let Some(Targeted::Reachable(plan)) = targeted else {
        panic!("not reachable: {targeted:?}");
    };
    let want = teleop_host::demo::biopsy_plan(best, &p.placement, o.reach.standoff);
    assert!((plan.q_pre - want.q_pre).amax() < 1e-9);
    assert!((plan.entry - want.entry).norm() < 1e-9);
    // GET_IMAGE: the scan as written, in LPS, its voxels in HU.
    let g = &ct.grid;
    assert_eq!(image.size.map(usize::from), g.dims);
    assert!(image.lps);
    let (a, m) = (g.affine(), image.ijk_to_world());
    for (r, row) in m.iter().enumerate() {
        for (c, x) in row.iter().enumerate() {
            assert!((x - a[(r, c)]).abs() < 1e-3, "{m:?}");
        }
    }
    for idx in (0..g.len()).step_by(997) {
        assert_eq!(
            f32::from(image.voxels[idx]),
            ct.data[idx].round(),
            "voxel {idx}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_organ_at_risk_in_the_way_makes_targeting_refuse() {
    let dir = temp_dir("slicer-ct-oar");
    let (scan, ct) = write_ct(&dir);
    let slab = write_slab(&dir, &ct);
    let cfg = ct_config(&scan, Some(&slab));
    let ((code, name, text), secs, targeted, _) = targeting(&cfg, TARGET.map(|x| x as f32));
    eprintln!("TARGETING -> refusal on the synthetic CT: {secs:.2} s: {text}");
    assert_eq!((code, name.as_str()), (4, "UNREACHABLE"), "{text}");
    assert!(
        text.starts_with("planner=ct; no feasible needle path among"),
        "{text}"
    );
    // The count names the organ ("structures in the way N (..., vessel M)").
    let blocked: usize = text
        .split("vessel ")
        .nth(1)
        .and_then(|s| s.split([',', ')']).next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no count for the organ at risk in {text}"));
    assert!(blocked > 0, "{text}");
    assert!(text.contains("structures in the way "), "{text}");
    assert!(matches!(targeted, Some(Targeted::Unreachable(_))));
    let _ = std::fs::remove_dir_all(&dir);
}
