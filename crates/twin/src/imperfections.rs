//! The robot's mechanical error sources, each a parameter with a physical meaning, a unit
//! and a source (docs/TWIN.md, "Error sources", has the same table and the physics).
//!
//! - **Gearbox backlash** (arc-min at the gearbox output, per actuator): the play of the
//!   479:1 planetary gearhead, a play operator between the motor-implied and the
//!   transmitted actuator angle.
//! - **Cable slack** (mm of cable, per cable joint q4..q6) and **pretension** (N): the
//!   antagonistic pair is stiff (both cables) up to the load that unloads one cable,
//!   half as stiff beyond; slack from pretension loss (creep) is a play at the joint.
//! - **Friction**: Stribeck (static above Coulomb, decaying with speed) and a
//!   load-proportional share (the cables' wrap over their idlers and sheaths: capstan
//!   friction), which makes the position hysteresis grow with the load.
//! - **Tube bending**: the carbon-fibre tube as an Euler-Bernoulli cantilever carrying the
//!   arm's weight and the needle force (quasi-static: its first bending mode is far above
//!   the control bandwidth).
//! - **DH errors**: the physical robot's DH table differs from the nominal one by
//!   [`DhError`] per row (manufacturing and assembly); the controller only knows the
//!   nominal table.
//!
//! Encoder quantisation and motor-side sensing belong to the drives (the bench and the
//! mock FPGA): the real robot measures the motor shafts, so every play and stretch after
//! the gearbox is invisible to its loops.

use kinematics::{DhRow, ModelParams, N_JOINTS};

/// One DH row's deviation from the nominal table (m, rad).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DhError {
    /// Link length error (m).
    pub a: f64,
    /// Twist error (rad).
    pub alpha: f64,
    /// Offset error along z (m).
    pub d: f64,
    /// Joint angle offset (rad).
    pub theta: f64,
}

/// One cable joint's antagonistic pair.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CablePair {
    /// Radius of the joint's driven pulley (m).
    pub pulley_radius: f64,
    /// Pretension of each cable (N); 0: no pretension (one cable carries from the start).
    pub pretension: f64,
    /// Slack (mm of cable): the play at the joint is `slack / pulley_radius` rad.
    pub slack_mm: f64,
}

impl CablePair {
    /// The play at the joint (rad).
    pub fn play(&self) -> f64 {
        self.slack_mm * 1e-3 / self.pulley_radius
    }

    /// The joint torque at which one cable of the pair goes slack (Nm): `2 T0 r`; 0 once
    /// the pair has slack (its pretension is lost: one cable carries from the start).
    pub fn unloading_torque(&self) -> f64 {
        if self.slack_mm > 0.0 {
            0.0
        } else {
            2.0 * self.pretension * self.pulley_radius
        }
    }
}

/// Friction beyond the Coulomb level of [`Transmission::friction`](crate::params::Transmission).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stribeck {
    /// Static (breakaway) friction as a multiple of the Coulomb level (>= 1).
    pub static_ratio: f64,
    /// Stribeck speed (m/s or rad/s): the friction falls from static to Coulomb over it.
    pub speed: f64,
    /// Load-proportional friction: this share of the transmitted effort (capstan friction
    /// of the cable over its idlers and sheaths).
    pub load_share: f64,
}

impl Stribeck {
    /// The friction bound at joint speed `v` for Coulomb level `coulomb` and transmitted
    /// effort `load`: `(Fc + (Fs - Fc) exp(-(v/vs)^2)) + share |load|`.
    pub fn bound(&self, coulomb: f64, v: f64, load: f64) -> f64 {
        let s = if self.speed > 0.0 {
            (-(v / self.speed).powi(2)).exp()
        } else {
            0.0
        };
        coulomb * (1.0 + (self.static_ratio - 1.0) * s) + self.load_share * load.abs()
    }
}

/// The carbon-fibre tube as a cantilever from the trunnion to the arm.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tube {
    /// Young's modulus along the tube (Pa).
    pub modulus: f64,
    /// Outer radius (m).
    pub outer_radius: f64,
    /// Inner radius (m).
    pub inner_radius: f64,
    /// Free length from the support to the arm (m).
    pub length: f64,
}

impl Tube {
    /// Second moment of area of the section (m^4).
    pub fn second_moment(&self) -> f64 {
        core::f64::consts::FRAC_PI_4 * (self.outer_radius.powi(4) - self.inner_radius.powi(4))
    }

    /// The end's deflection (m) and rotation (rad) under an end force `f` (N) and end
    /// moment `m` (Nm) across the tube: `(F L^3 / 3EI + M L^2 / 2EI, F L^2 / 2EI + M L / EI)`.
    pub fn deflection(&self, f: f64, m: f64) -> (f64, f64) {
        let ei = self.modulus * self.second_moment();
        let l = self.length;
        (
            f * l.powi(3) / (3.0 * ei) + m * l * l / (2.0 * ei),
            f * l * l / (2.0 * ei) + m * l / ei,
        )
    }

    /// Lateral stiffness of the end (N/m): `3 E I / L^3`.
    pub fn stiffness(&self) -> f64 {
        3.0 * self.modulus * self.second_moment() / self.length.powi(3)
    }
}

/// Every mechanical error source of the twin.
#[derive(Clone, Debug, PartialEq)]
pub struct Imperfections {
    /// Backlash of each gearbox at its output (arc-min), actuators m1..m7.
    pub backlash_arcmin: [f64; N_JOINTS],
    /// The cable pairs of q4, q5, q6.
    pub cables: [CablePair; 3],
    /// Friction beyond Coulomb, per joint.
    pub friction: [Stribeck; N_JOINTS],
    /// The tube (`None`: rigid).
    pub tube: Option<Tube>,
    /// DH errors of rows 1..7 and the tool row.
    pub dh: [DhError; N_JOINTS + 1],
}

/// Which error sources a twin or bench models (the error budget switches them one by one).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Source {
    /// Gearbox backlash.
    Backlash,
    /// Cable slack and pretension loss.
    CableSlack,
    /// Stribeck and load-proportional friction.
    Stribeck,
    /// Tube bending.
    TubeBending,
    /// DH errors.
    DhErrors,
}

impl Source {
    /// Every source of this module.
    pub const ALL: [Source; 5] = [
        Source::Backlash,
        Source::CableSlack,
        Source::Stribeck,
        Source::TubeBending,
        Source::DhErrors,
    ];

    /// Its name in reports.
    pub fn name(self) -> &'static str {
        match self {
            Source::Backlash => "gearbox backlash",
            Source::CableSlack => "cable slack and pretension",
            Source::Stribeck => "Stribeck and capstan friction",
            Source::TubeBending => "tube bending",
            Source::DhErrors => "DH and offset errors",
        }
    }
}

/// The arm's driven pulleys (m): 22, 28 and 28 mm diameters of the original host code's
/// pulley list for q4..q6.
pub const ARM_PULLEY_RADII: [f64; 3] = [0.011, 0.014, 0.014];

impl Imperfections {
    /// No error source: the ideal robot.
    pub fn none() -> Self {
        let no_friction = Stribeck {
            static_ratio: 1.0,
            speed: 0.0,
            load_share: 0.0,
        };
        Imperfections {
            backlash_arcmin: [0.0; N_JOINTS],
            cables: ARM_PULLEY_RADII.map(|r| CablePair {
                pulley_radius: r,
                pretension: 0.0,
                slack_mm: 0.0,
            }),
            friction: [no_friction; N_JOINTS],
            tube: None,
            dh: [DhError::default(); N_JOINTS + 1],
        }
    }

    /// The calibrated robot: the data-sheet values and the estimates (docs/TWIN.md, "Error
    /// sources"); the paper's figures fit the measurement (the tracker, the operator's
    /// view), not these (`ctbot experiments fit`).
    pub fn calibrated() -> Self {
        let stage = Stribeck {
            static_ratio: 1.3,
            speed: 0.005,
            load_share: 0.0,
        };
        let cable = Stribeck {
            static_ratio: 1.5,
            speed: 0.02,
            load_share: 0.05,
        };
        Imperfections {
            // Planetary gearheads of this class: about 1 deg no-load backlash at the
            // output (catalogue figure; estimate for the 370805).
            backlash_arcmin: [60.0; N_JOINTS],
            cables: ARM_PULLEY_RADII.map(|r| CablePair {
                pulley_radius: r,
                // 20 N set at assembly, estimate (Dyneema SK99 1 mm, 4.1 GPa strength);
                // no slack while it holds.
                pretension: 20.0,
                slack_mm: 0.0,
            }),
            friction: [stage, stage, stage, cable, cable, cable, cable],
            tube: Some(Tube {
                // Roll-wrapped CFRP: 70 GPa along the tube (data sheet range 70-135).
                modulus: 70e9,
                outer_radius: 0.019,
                inner_radius: 0.017,
                length: 0.60,
            }),
            dh: calibrated_dh_errors(),
        }
    }

    /// The same with `source` switched off.
    pub fn without(mut self, source: Source) -> Self {
        let none = Imperfections::none();
        match source {
            Source::Backlash => self.backlash_arcmin = none.backlash_arcmin,
            Source::CableSlack => {
                for c in &mut self.cables {
                    c.slack_mm = 0.0;
                    c.pretension = 0.0;
                }
            }
            Source::Stribeck => self.friction = none.friction,
            Source::TubeBending => self.tube = None,
            Source::DhErrors => self.dh = none.dh,
        }
        self
    }

    /// The backlash of actuator `i` at its output (rad).
    pub fn backlash(&self, i: usize) -> f64 {
        (self.backlash_arcmin[i] / 60.0).to_radians()
    }

    /// The physical robot's model: `nominal` with the DH errors added.
    pub fn true_model(&self, nominal: &ModelParams) -> ModelParams {
        let mut p = *nominal;
        let add = |row: &mut DhRow, e: &DhError| {
            row.a += e.a;
            row.alpha += e.alpha;
            row.d += e.d;
            row.theta += e.theta;
        };
        for (j, e) in p.joints.iter_mut().zip(&self.dh) {
            add(&mut j.dh, e);
        }
        add(&mut p.tool, &self.dh[N_JOINTS]);
        p
    }

    /// Checks every value's range.
    pub fn check(&self) -> Result<(), String> {
        let finite = |x: f64| x.is_finite();
        if self
            .backlash_arcmin
            .iter()
            .any(|b| !(finite(*b) && *b >= 0.0))
        {
            return Err("backlash must be >= 0 arc-min".into());
        }
        for (i, c) in self.cables.iter().enumerate() {
            let ok = finite(c.pulley_radius)
                && c.pulley_radius > 0.0
                && finite(c.pretension)
                && c.pretension >= 0.0
                && finite(c.slack_mm)
                && c.slack_mm >= 0.0;
            if !ok {
                return Err(format!(
                    "cable of q{}: pulley radius > 0, pretension >= 0 and slack >= 0 required",
                    i + 4
                ));
            }
        }
        for (i, f) in self.friction.iter().enumerate() {
            let ok = finite(f.static_ratio)
                && f.static_ratio >= 1.0
                && finite(f.speed)
                && f.speed >= 0.0
                && finite(f.load_share)
                && (0.0..1.0).contains(&f.load_share);
            if !ok {
                return Err(format!(
                    "friction of q{}: static ratio >= 1, speed >= 0 and 0 <= load share < 1 required",
                    i + 1
                ));
            }
        }
        if let Some(t) = &self.tube
            && !(finite(t.modulus)
                && t.modulus > 0.0
                && t.inner_radius >= 0.0
                && t.inner_radius < t.outer_radius
                && t.length > 0.0)
        {
            return Err("tube: modulus > 0, 0 <= inner < outer radius and length > 0".into());
        }
        let dh_ok = self
            .dh
            .iter()
            .all(|e| finite(e.a) && finite(e.alpha) && finite(e.d) && finite(e.theta));
        if !dh_ok {
            return Err("DH errors must be finite".into());
        }
        Ok(())
    }
}

/// The calibrated twin's DH errors: one fixed draw (seed 0xD4E5) of 0.2 mm and 0.1 deg
/// standard deviation per length and angle, the tolerance of printed and machined parts
/// assembled by hand (estimate). Rows 1 and 2 (the rails) keep their nominal twist.
fn calibrated_dh_errors() -> [DhError; N_JOINTS + 1] {
    let mut rng = kinematics::rng::SplitMix64::new(0xD4E5);
    let mut out = [DhError::default(); N_JOINTS + 1];
    for (i, e) in out.iter_mut().enumerate() {
        let (a, alpha, d, theta) = (rng.normal(), rng.normal(), rng.normal(), rng.normal());
        let deg = 0.1f64.to_radians();
        *e = DhError {
            a: a * 0.2e-3,
            alpha: if i < 2 { 0.0 } else { alpha * deg },
            d: d * 0.2e-3,
            theta: theta * deg,
        };
    }
    out
}

/// The play operator (backlash with a friction-dominated load): the output stays where
/// it was until the input has taken up half the play `width` on either side.
pub fn play(output: f64, input: f64, width: f64) -> f64 {
    let h = 0.5 * width;
    output.clamp(input - h, input + h)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_play_operator_holds_inside_the_band_and_follows_outside() {
        assert_eq!(play(0.0, 0.4, 1.0), 0.0);
        assert!((play(0.0, 0.7, 1.0) - 0.2).abs() < 1e-12);
        assert!((play(0.2, -0.6, 1.0) + 0.1).abs() < 1e-12);
    }

    #[test]
    fn the_tube_deflects_as_a_cantilever() {
        let t = Imperfections::calibrated().tube.expect("a tube");
        // I = pi/4 (19^4 - 17^4) mm^4 = 36 757 mm^4.
        assert!((t.second_moment() * 1e12 - 36_757.0).abs() < 5.0);
        let (d, _) = t.deflection(1.0, 0.0);
        assert!((d * t.stiffness() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn stribeck_decays_from_static_to_coulomb() {
        let s = Stribeck {
            static_ratio: 1.5,
            speed: 0.02,
            load_share: 0.1,
        };
        assert!((s.bound(0.02, 0.0, 0.0) - 0.03).abs() < 1e-12);
        assert!((s.bound(0.02, 1.0, 0.0) - 0.02).abs() < 1e-9);
        assert!((s.bound(0.02, 1.0, -0.5) - 0.07).abs() < 1e-9);
    }

    #[test]
    fn switching_a_source_off_leaves_the_others() {
        let c = Imperfections::calibrated();
        let w = c.clone().without(Source::Backlash);
        assert_eq!(w.backlash_arcmin, [0.0; N_JOINTS]);
        assert_eq!(w.cables, c.cables);
        assert!(c.check().is_ok() && Imperfections::none().check().is_ok());
        let mut bad = c;
        bad.cables[1].slack_mm = -1.0;
        assert!(bad.check().expect_err("refused").contains("q5"));
    }
}
