//! The simulator's side of a run: the scanner, the patient and the robot, holding the
//! truth ([`crate::sim`] draws its errors and carries the needle). The host sees it only
//! through the check scans it sends over DICOM.

use crate::breath::{Breath, Embedded};
use crate::error::{ProcedureError, Result};
use crate::host::Line;
use crate::options::Options;
use crate::robot::GuideRobot;
use crate::scanner::{ScanContents, check_scan};
use crate::setup::Setup;
use crate::sim::{Draw, NeedleTruth, pushed_target, rotation_between};
use imaging::volume::Volume;
use nalgebra::{Point3, Rotation3, Vector3};

/// The simulator: scanner, patient and robot truth.
pub struct Simulator<'a> {
    setup: &'a Setup,
    o: &'a Options,
    draw: Draw,
    robot: Option<GuideRobot>,
    /// The guide's last commanded line.
    command: Option<Line>,
    /// The line the guide really holds (true frame).
    held: Option<(Vector3<f64>, Vector3<f64>)>,
    needle: Option<NeedleTruth>,
    target: Vector3<f64>,
    scans: usize,
    seed: u64,
}

impl<'a> Simulator<'a> {
    /// A patient and robot with the errors of `seed`: the twin places the guide unless
    /// the error model draws its errors instead ([`crate::sim::ErrorModel::twin`]).
    pub fn new(setup: &'a Setup, o: &'a Options, seed: u64) -> Result<Self> {
        let robot = if o.errors.twin {
            Some(GuideRobot::new(setup.robot.clone(), seed).map_err(ProcedureError::Robot)?)
        } else {
            None
        };
        Ok(Self {
            setup,
            o,
            draw: Draw::new(&o.errors, seed, &setup.plan.e(), &setup.plan.d()),
            robot,
            command: None,
            held: None,
            needle: None,
            target: setup.target,
            scans: 0,
            seed,
        })
    }

    /// Sends the guide to a commanded line and returns the line it really holds in the
    /// patient: the twin's (or the drawn compliance's) line, through the registration
    /// error.
    fn real(&mut self, cmd: &Line) -> (Vector3<f64>, Vector3<f64>) {
        let iso = self.draw.registration;
        let (e, d) = match &mut self.robot {
            Some(r) => r.place(&cmd.e(), &cmd.d()),
            None => (
                cmd.e() + self.draw.compliance_offset,
                self.draw.compliance_tilt * cmd.d(),
            ),
        };
        let e = (iso * Point3::from(e)).coords;
        let d = (iso.rotation * d).normalize();
        self.command = Some(*cmd);
        self.held = Some((e, d));
        (e, d)
    }

    /// Aligns the guide to `cmd` with the needle tip at the skin.
    pub fn align(&mut self, cmd: &Line) {
        let (e, d) = self.real(cmd);
        // The needle meets the skin at the real guide line's entry point.
        self.needle = Some(NeedleTruth::at_skin(e, d, self.draw.bevel_angle));
    }

    /// Inserts to the commanded depth. On a breathing patient the part inserted into the
    /// lung lands where the lung was, relative to the needle driver, when the insertion
    /// ended: shifted by the driver's follow less the lung's displacement, ramped over
    /// the part inserted; the tip then sits in the lung ([`Breath::embed`]).
    pub fn insert_to(&mut self, depth_mm: f64, breath: Option<&mut Breath>) {
        let real = (depth_mm - self.o.errors.depth_shortfall_mm).max(0.0);
        let k = self.draw.curvature;
        let pleura = self.setup.pleura_depth_mm;
        if let Some(n) = &mut self.needle {
            let now = n.depth();
            if real > now {
                n.insert(real - now, k);
            }
            if let (Some(b), Some(pl)) = (breath, pleura) {
                let d = n.depth();
                if d > pl {
                    let rel = b.relative(&n.tip());
                    if real > now {
                        let from = now.max(pl);
                        n.shift_from(from, &(-rel));
                    }
                    b.embed(Some(Embedded {
                        tip: n.tip(),
                        dir: n.tip_dir,
                        lung_mm: d - pl,
                        rest: b.relative(&n.tip()),
                    }));
                } else {
                    b.embed(None);
                }
            }
            let (tip, dir) = (n.tip(), n.tip_dir);
            if self.setup.rendered_nodule {
                self.target = pushed_target(
                    &self.setup.target,
                    self.setup.target_radius_mm,
                    self.draw.push_mm,
                    &tip,
                    &dir,
                );
            }
        }
    }

    /// Re-aims the guide by `r` with the needle in tissue.
    pub fn steer(&mut self, r: &Rotation3<f64>) {
        let eff = self.draw.steering;
        if self.robot.is_some()
            && let (Some(cmd), Some((_, d0))) = (self.command, self.held)
        {
            // The twin turns the guide about the skin hole; the tip turns by the share
            // the tissue lets through of the turn the guide really made.
            let (_, d1) = self.real(&Line::new(cmd.e(), r * cmd.d()));
            let turned = rotation_between(&d0, &d1);
            let part = Rotation3::from_scaled_axis(turned.scaled_axis() * eff);
            if let Some(n) = &mut self.needle {
                n.steer(&part, &turned);
            }
            return;
        }
        let part = Rotation3::from_scaled_axis(r.scaled_axis() * eff);
        let dir = self
            .needle
            .as_ref()
            .map(|n| n.tip_dir)
            .unwrap_or(Vector3::z());
        let bl = self.draw.backlash(&self.o.errors, &dir);
        if let Some(n) = &mut self.needle {
            // Backlash: a lateral slip of the guide, felt at the tip as a tilt over the depth.
            let tilt = Rotation3::from_scaled_axis(dir.cross(&bl) / n.depth().max(10.0));
            n.steer(&(tilt * part), r);
        }
    }

    /// Pulls back to the commanded depth and re-aims the guide to `cmd` through the hole
    /// (on a breathing patient the tip leaves the lung when pulled back past the pleura).
    pub fn retract_and_realign(&mut self, depth_mm: f64, cmd: &Line, breath: Option<&mut Breath>) {
        if let (Some(b), Some(pl)) = (breath, self.setup.pleura_depth_mm)
            && depth_mm - self.o.errors.depth_shortfall_mm <= pl
        {
            b.embed(None);
        }
        let real = (depth_mm - self.o.errors.depth_shortfall_mm).max(0.0);
        let (_, d) = self.real(cmd);
        let d = if self.robot.is_some() {
            d
        } else {
            let bl = self.draw.backlash(&self.o.errors, &d);
            (d + bl / 100.0).normalize()
        };
        if let Some(n) = &mut self.needle {
            n.retract_to(real);
            n.realign(d);
        }
    }

    /// A check scan of z range `z` (mm), rendered and written as a series. On a breathing
    /// patient (`motion`: the breath and its internal values over the X-ray time) the
    /// nodule is rendered over the positions it passes (blurred) and the needle at the
    /// mean breath: its part in the lung with the lung, the rest with the chest wall.
    pub fn scan(&mut self, z: [f64; 2], motion: Option<(&Breath, &[f64])>) -> (Volume, String) {
        self.scans += 1;
        let g = &self.setup.anatomy.volume.grid;
        let k = |z: f64| {
            ((z - g.origin.z) / g.spacing[2])
                .round()
                .clamp(0.0, (g.dims[2] - 1) as f64) as usize
        };
        let (k0, k1) = (k(z[0].min(z[1])), k(z[0].max(z[1])) + 1);
        let mut contents = ScanContents {
            nodule: self
                .setup
                .rendered_nodule
                .then(|| (self.target.into(), self.setup.target_radius_mm)),
            metal: self.needle.as_ref().map(|n| n.metal()).unwrap_or_default(),
            ..ScanContents::default()
        };
        if let Some((b, svals)) = motion {
            let mean = svals.iter().sum::<f64>() / svals.len().max(1) as f64;
            if self.setup.rendered_nodule {
                contents.nodule_path = svals
                    .iter()
                    .map(|&sv| (self.target + b.lung(&self.target, sv)).into())
                    .collect();
            }
            // The needle runs from the skin hole, which moves with the chest wall, to
            // its tip, which sits in the lung and moves with it once past the pleura:
            // the displacement ramps linearly between them (the needle stays straight
            // and turns). The outside shaft moves with the skin hole.
            let pleura = self.setup.pleura_depth_mm.unwrap_or(f64::INFINITY);
            let (entry, dir, tip, depth_tip) = match &self.needle {
                Some(n) => (n.path[0], n.shaft_dir, n.tip(), n.depth()),
                None => Default::default(),
            };
            let wall = b.wall(mean);
            let at_tip = if depth_tip > pleura {
                b.lung(&tip, mean)
            } else {
                wall
            };
            let moved = |p: [f64; 3]| -> [f64; 3] {
                let p = Vector3::from(p);
                let u = ((p - entry).dot(&dir) / depth_tip.max(1e-9)).clamp(0.0, 1.0);
                (p + wall + (at_tip - wall) * u).into()
            };
            for m in &mut contents.metal {
                m.a = moved(m.a);
                m.b = moved(m.b);
            }
        }
        let vol = check_scan(
            &self.setup.anatomy,
            &self.o.scanner,
            &contents,
            k0..k1,
            self.seed.wrapping_mul(1000).wrapping_add(self.scans as u64),
        );
        let uid = format!("1.2.826.0.1.3680043.10.1291.4.{}.{}", self.seed, self.scans);
        (vol, uid)
    }

    /// The model scan at a breath-hold of internal value `s`: the nodule where the lung
    /// holds it, no needle yet.
    pub fn scan_held(
        &mut self,
        z: [f64; 2],
        b: &Breath,
        s: f64,
        seed: u64,
        i: usize,
    ) -> (Volume, String) {
        let (vol, _) = self.scan(z, Some((b, &[s])));
        (vol, format!("1.2.826.0.1.3680043.10.1291.5.{seed}.{i}"))
    }

    /// Truth: the tip's distance from the target centre (mm).
    pub fn tip_to_target(&self) -> f64 {
        self.needle
            .as_ref()
            .map(|n| (n.tip() - self.target).norm())
            .unwrap_or(f64::INFINITY)
    }

    /// Guide moves that stopped at a joint limit (the twin's robot; 0 for the drawn one).
    pub fn moves_at_limit(&self) -> usize {
        self.robot
            .as_ref()
            .map(GuideRobot::moves_at_limit)
            .unwrap_or(0)
    }

    /// Truth: where the target is (the nodule, pushed by the approaching tip).
    pub fn target(&self) -> Vector3<f64> {
        self.target
    }

    /// Truth: the tip.
    pub fn tip(&self) -> Vector3<f64> {
        self.needle.as_ref().map(|n| n.tip()).unwrap_or_default()
    }
}
