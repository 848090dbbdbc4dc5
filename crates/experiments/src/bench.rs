//! The simulated test bench: the twin with its error sources switched on or off, a
//! position-servoed drive, and an OptiTrack-class tracker.
//!
//! The drives are modelled at the encoder: the board's PID holds a motor within its
//! commanded count (the closed loop behind the mock FPGA is covered by
//! `hps-controller --plant rapier`), so with quantisation on, a motor lands uniformly
//! anywhere within the count it was sent to. The commands come from the nominal model;
//! the joints follow through the gearboxes' backlash, the cables' slack and the compliant
//! transmission with friction and gravity, and the tip is the physical model's (DH
//! errors, tube bending). A rigid transmission (`compliance = 0`) skips the physics: the
//! joints sit exactly at `M m` and only the DH errors remain.
//!
//! Sensing: the real robot's encoders are on the motor shafts ([`Sensing::Motor`]), so
//! nothing after the gearbox is seen by its loops. [`Sensing::Joint`] is the what-if of
//! encoders at the joints: the drive then corrects the motors until the joint encoders
//! read the target (three passes).

use kinematics::{ActuatorVector, JointVector, Pose, Vector3, rng::SplitMix64};
use twin::{Imperfections, Twin, TwinError, TwinParams};

/// Where the drives measure position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sensing {
    /// Encoders on the motor shafts (the robot as built).
    Motor,
    /// Encoders at the joints, with the motor-side resolution mapped through the mixing's
    /// diagonal (a what-if).
    Joint,
}

/// Which error sources are modelled.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ErrorSources {
    /// Transmission compliance as a multiple of the default (0: rigid, 1: the twin's
    /// numbers, > 1 softer).
    pub compliance: f64,
    /// Joint dry friction on.
    pub friction: bool,
    /// Encoder quantisation on.
    pub quantisation: bool,
    /// Tracker noise.
    pub tracker: TrackerNoise,
    /// The twin's mechanical error sources ([`TwinParams::errors`]) on; off: none.
    pub mechanics: bool,
    /// Where the drives measure.
    pub sensing: Sensing,
}

impl ErrorSources {
    /// Every source off: an ideal robot measured by an ideal tracker.
    pub const NONE: ErrorSources = ErrorSources {
        compliance: 0.0,
        friction: false,
        quantisation: false,
        tracker: TrackerNoise::NONE,
        mechanics: false,
        sensing: Sensing::Motor,
    };
    /// Every source on with the default numbers.
    pub const ALL: ErrorSources = ErrorSources {
        compliance: 1.0,
        friction: true,
        quantisation: true,
        tracker: TrackerNoise::OPTITRACK,
        mechanics: true,
        sensing: Sensing::Motor,
    };
}

/// Gaussian noise of a marker-based tracker on a rigid body.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerNoise {
    /// Position noise per axis, sd (m).
    pub position_sd: f64,
    /// Orientation noise per axis, sd (rad).
    pub rotation_sd: f64,
}

impl TrackerNoise {
    /// No noise.
    pub const NONE: TrackerNoise = TrackerNoise {
        position_sd: 0.0,
        rotation_sd: 0.0,
    };
    /// The paper's OptiTrack V120:Trio on the end-effector's rigid body, with the noise
    /// fitted to the paper's repeatability ([`FITTED_TRACKER_POSITION_MM`],
    /// [`FITTED_TRACKER_ROTATION_DEG`]): under a repeated sequence the robot's own spread
    /// is small, so the tracker carries the paper's figures.
    pub const OPTITRACK: TrackerNoise = TrackerNoise {
        position_sd: FITTED_TRACKER_POSITION_MM * 1e-3,
        rotation_sd: FITTED_TRACKER_ROTATION_DEG * core::f64::consts::PI / 180.0,
    };
}

/// The tracker's position noise per axis (mm) fitted to the paper's position spread
/// (`ctbot experiments fit`, docs/TWIN.md "The fit").
pub const FITTED_TRACKER_POSITION_MM: f64 = 1.40;

/// The tracker's rotation noise per axis (deg) fitted to the paper's orientation spread
/// (`ctbot experiments fit`, docs/TWIN.md "The fit").
pub const FITTED_TRACKER_ROTATION_DEG: f64 = 1.70;

/// Timing of one move.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MoveTiming {
    /// Duration of the smooth motor ramp (s).
    pub move_s: f64,
    /// Settling time before the measurement (s).
    pub settle_s: f64,
}

impl Default for MoveTiming {
    fn default() -> Self {
        MoveTiming {
            move_s: 0.4,
            settle_s: 0.4,
        }
    }
}

/// The twin on the bench.
pub struct Bench {
    twin: Twin,
    sources: ErrorSources,
    timing: MoveTiming,
    /// The encoders' draws.
    rng: SplitMix64,
    /// The tracker's draws (a stream of its own: switching another source off leaves
    /// the tracker's noise as it was, so an error budget compares like with like).
    tracker_rng: SplitMix64,
    rigid_q: JointVector,
}

impl Bench {
    /// A bench with `sources`, starting at `q0`.
    pub fn new(
        params: TwinParams,
        sources: ErrorSources,
        timing: MoveTiming,
        q0: &JointVector,
        seed: u64,
    ) -> Result<Self, TwinError> {
        if !(sources.compliance.is_finite() && sources.compliance >= 0.0) {
            return Err(TwinError::Param(format!(
                "compliance scale {} must be >= 0",
                sources.compliance
            )));
        }
        let mut p = if sources.compliance > 0.0 {
            params.with_compliance_scale(sources.compliance)
        } else {
            params
        };
        if !sources.mechanics {
            p.errors = Imperfections::none();
        }
        if !sources.friction {
            p = p.without_friction();
        }
        let mut twin = Twin::new(p)?;
        twin.reset(q0);
        let mut b = Bench {
            twin,
            sources,
            timing,
            rng: SplitMix64::new(seed),
            tracker_rng: SplitMix64::new(seed ^ 0x7AC4_E200_0000_0001),
            rigid_q: *q0,
        };
        if sources.compliance > 0.0 {
            b.twin.run_for(timing.settle_s);
        }
        Ok(b)
    }

    /// The twin.
    pub fn twin(&self) -> &Twin {
        &self.twin
    }

    /// The joints now.
    pub fn joints(&self) -> JointVector {
        if self.sources.compliance > 0.0 {
            self.twin.joints()
        } else {
            self.rigid_q
        }
    }

    /// The true tip pose now (the physical model, the tube's bending included).
    pub fn tip(&self) -> Pose {
        if self.sources.compliance > 0.0 {
            self.twin.tip_pose()
        } else {
            kinematics::fk_tip(self.twin.model(), &self.rigid_q)
        }
    }

    /// Sends the drives to joint target `q` (through the nominal mixing inverse and the
    /// encoder) and waits until settled; with [`Sensing::Joint`], corrects the motors
    /// from the joint encoders.
    pub fn move_to(&mut self, q: &JointVector) {
        let m = kinematics::mixing::actuators_from_joints(self.twin.nominal_model(), q);
        self.drive_to(&m);
        if self.sources.sensing == Sensing::Joint && self.sources.compliance > 0.0 {
            let mut m = m;
            for _ in 0..3 {
                let read = self.joint_encoders();
                m += kinematics::mixing::actuators_from_joints(
                    self.twin.nominal_model(),
                    &(q - read),
                );
                self.drive_to(&m);
            }
        }
    }

    /// The joints as joint-side encoders of the motor-side resolution would read them.
    fn joint_encoders(&self) -> JointVector {
        let q = self.joints();
        if !self.sources.quantisation {
            return q;
        }
        let nominal = self.twin.nominal_model();
        let mix = nominal.params().mixing;
        JointVector::from_fn(|i, _| {
            let per = nominal.params().drives[i].rad_per_count() * mix[i][i].abs();
            (q[i] / per).round() * per
        })
    }

    fn drive_to(&mut self, m: &ActuatorVector) {
        let model = *self.twin.nominal_model();
        let mut m = *m;
        if self.sources.quantisation {
            for i in 0..m.len() {
                let per = model.params().drives[i].rad_per_count();
                m[i] = ((m[i] / per).round() + self.rng.next_f64() - 0.5) * per;
            }
        }
        if self.sources.compliance == 0.0 {
            self.rigid_q = kinematics::mixing::joints_from_actuators(&model, &m);
            return;
        }
        let m0: ActuatorVector = *self.twin.motors();
        let dt = self.twin.params().dt;
        let n = (self.timing.move_s / dt).ceil().max(1.0) as usize;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let w = s * s * (3.0 - 2.0 * s);
            self.twin.set_motors(&(m0 + (m - m0) * w));
            self.twin.step();
        }
        self.twin.run_for(self.timing.settle_s);
    }

    /// What the tracker reports for the tip.
    pub fn measure(&mut self) -> Pose {
        let t = self.tip();
        let n = self.sources.tracker;
        if n.position_sd == 0.0 && n.rotation_sd == 0.0 {
            return t;
        }
        let r = &mut self.tracker_rng;
        let dp = Vector3::new(r.normal(), r.normal(), r.normal()) * n.position_sd;
        let dr = Vector3::new(r.normal(), r.normal(), r.normal()) * n.rotation_sd;
        let rot = nalgebra::Rotation3::new(dr) * t.rotation;
        Pose::from_parts((t.translation.vector + dp).into(), rot)
    }
}
