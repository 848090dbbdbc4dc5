//! Every number of the twin, with its source (docs/TWIN.md has the same table).
//!
//! Sources: "paper" (the robot's publication), "data sheet" (Maxon, Dyneema), "estimate"
//! (our own, with the reasoning in the field's doc).

use crate::imperfections::Imperfections;
use kinematics::{ModelParams, N_JOINTS};

/// Gravitational acceleration, m/s^2.
pub const G: f64 = 9.81;

/// A solid (or hollow) capsule of one material in a link's DH frame: the link's mass and
/// inertia are the sum of its parts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Part {
    /// Segment start in the link frame (m).
    pub a: [f64; 3],
    /// Segment end in the link frame (m).
    pub b: [f64; 3],
    /// Outer radius (m).
    pub radius: f64,
    /// Inner radius (m); 0 for a solid part.
    pub inner_radius: f64,
    /// Effective density (kg/m^3): the material's density times its fill fraction.
    pub density: f64,
}

/// Materials (kg/m^3).
pub mod material {
    /// Aluminium 6061 (data sheet).
    pub const ALUMINIUM: f64 = 2700.0;
    /// Carbon-fibre tube, CFRP (data sheet range 1500-1600).
    pub const CFRP: f64 = 1550.0;
    /// 3D-printed PLA at 20 % infill with walls (1240 kg/m^3 x 0.2; estimate).
    pub const PRINTED: f64 = 1240.0 * 0.2;
    /// Stainless steel (needle).
    pub const STEEL: f64 = 7900.0;
}

/// The transmission between one actuator and its joint, in joint units.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transmission {
    /// Stiffness of the belt or cable between the motor-implied joint position
    /// `(M m)_j` and the joint, N/m or Nm/rad. For the cable joints q4..q6 it is one
    /// cable's: a pretensioned pair is twice as stiff until one cable unloads
    /// ([`CablePair`](crate::imperfections::CablePair)).
    pub stiffness: f64,
    /// Viscous damping of the joint, N s/m or Nm s/rad.
    pub damping: f64,
    /// Dry (Coulomb) friction of the joint: the kinetic friction force or torque, N or
    /// Nm (the static level and the load share are [`Imperfections::friction`]).
    pub friction: f64,
}

/// Everything the twin is built from.
#[derive(Clone, Debug, PartialEq)]
pub struct TwinParams {
    /// The nominal kinematic model (DH, mixing, drives): what the controller knows. The
    /// physical robot is this model with [`Imperfections::dh`] added.
    pub model: ModelParams,
    /// The mechanical error sources (backlash, cable slack, friction, tube bending, DH
    /// errors).
    pub errors: Imperfections,
    /// Parts of links 1..7 (link i is DH frame i; the tip frame 8 is fixed on link 7).
    pub links: [Vec<Part>; N_JOINTS],
    /// Extra point masses per link (motors, bearings), kg at a point of the link frame.
    pub point_masses: [Vec<([f64; 3], f64)>; N_JOINTS],
    /// Transmission of each joint.
    pub transmission: [Transmission; N_JOINTS],
    /// Gravity in the DH base frame, m/s^2. Default `+x0 * 9.81`: with the collision
    /// scene's default base pose, x0 points posterior, i.e. down for a supine patient.
    pub gravity: [f64; 3],
    /// Physics time step, s (1 kHz: the control rate).
    pub dt: f64,
}

/// End-effector stiffness of the cable arm, worst case (paper, Linkage Analysis), N/m.
pub const PAPER_TIP_STIFFNESS: f64 = 1550.0;

/// Levers of the cable joints q4, q5, q6 to the tip for a force perpendicular to the
/// outstretched arm (m): 0.16 and 0.08 (paper), 0.0557 (the needle offset, DH a7).
pub const CABLE_LEVERS: [f64; 3] = [0.16, 0.08, 0.0557];

impl TwinParams {
    /// The transmission stiffness of a cable joint (Nm/rad) such that the three cable
    /// joints in series give the paper's worst-case tip stiffness: each contributes a
    /// third of the compliance, `k_j = 3 * 1.55 N/mm * L_j^2` (one cable: the paper's
    /// figure comes from one cable's stretch).
    pub fn cable_stiffness(lever: f64) -> f64 {
        3.0 * PAPER_TIP_STIFFNESS * lever * lever
    }

    /// The same twin with every transmission stiffness divided by `factor` (more
    /// compliance for `factor > 1`).
    pub fn with_compliance_scale(mut self, factor: f64) -> Self {
        for t in &mut self.transmission {
            t.stiffness /= factor;
        }
        self
    }

    /// The same twin without dry friction (Coulomb, Stribeck and load share).
    pub fn without_friction(mut self) -> Self {
        for t in &mut self.transmission {
            t.friction = 0.0;
        }
        self.errors = self.errors.without(crate::imperfections::Source::Stribeck);
        self
    }

    /// The ideal twin: the default masses and transmission, no mechanical error source.
    pub fn ideal() -> Self {
        TwinParams {
            errors: Imperfections::none(),
            ..TwinParams::default()
        }
    }
}

fn solid(a: [f64; 3], b: [f64; 3], radius: f64, density: f64) -> Part {
    Part {
        a,
        b,
        radius,
        inner_radius: 0.0,
        density,
    }
}

impl Default for TwinParams {
    fn default() -> Self {
        use material::*;
        let k4 = Self::cable_stiffness(CABLE_LEVERS[0]);
        let k5 = Self::cable_stiffness(CABLE_LEVERS[1]);
        let k6 = Self::cable_stiffness(CABLE_LEVERS[2]);
        TwinParams {
            model: ModelParams::PAPER,
            errors: Imperfections::calibrated(),
            links: [
                // Link 1: the x carriage, an aluminium plate 0.20 x 0.10 x 0.02 m as a
                // capsule of equal mass (estimate).
                vec![solid([0.0, -0.07, 0.0], [0.0, 0.07, 0.0], 0.026, ALUMINIUM)],
                // Link 2: the y carriage (estimate, as link 1).
                vec![solid([0.0, -0.07, 0.0], [0.0, 0.07, 0.0], 0.026, ALUMINIUM)],
                // Link 3: the trunnion roll with the carbon tube (38/34 mm, 0.60 m back
                // from the in-bore end: paper CAD and the collision model) and the
                // printed cable-arm base.
                vec![
                    Part {
                        a: [0.0, 0.0, -0.60],
                        b: [0.0, 0.0, 0.0],
                        radius: 0.019,
                        inner_radius: 0.017,
                        density: CFRP,
                    },
                    solid([0.0, 0.0, -0.03], [0.0, 0.0, 0.03], 0.04, PRINTED),
                ],
                // Links 4..6: printed links of the 50 mm envelope along their DH a.
                vec![solid([0.0, 0.0, 0.0], [0.08, 0.0, 0.0], 0.02, PRINTED)],
                vec![solid([0.0, 0.0, 0.0], [0.08, 0.0, 0.0], 0.02, PRINTED)],
                vec![solid([0.0, 0.0, 0.0], [0.0557, 0.0, 0.0], 0.015, PRINTED)],
                // Link 7: the needle carriage (printed) and an 18G steel needle of
                // 0.15 m ending at the tip (frame 8 is z7 + 0.115 m).
                vec![
                    solid([0.0, 0.0, -0.02], [0.0, 0.0, 0.02], 0.012, PRINTED),
                    solid([0.0, 0.0, -0.035], [0.0, 0.0, 0.115], 0.0006, STEEL),
                ],
            ],
            point_masses: [
                vec![],
                vec![],
                // Four arm drives (RE motor + 479:1 gearbox + encoder, ~0.12 kg each,
                // estimate) at the back of the tube, on the trunnion.
                vec![([0.0, 0.0, -0.62], 0.48)],
                vec![],
                vec![],
                vec![],
                vec![],
            ],
            transmission: [
                // Belt-driven rails: a 6 mm glass-fibre timing belt, k = EA / L with
                // EA ~ 6e4 N over 0.3 m (estimate); rail friction 2 N (estimate).
                Transmission {
                    stiffness: 2.0e5,
                    damping: 20.0,
                    friction: 2.0,
                },
                Transmission {
                    stiffness: 2.0e5,
                    damping: 20.0,
                    friction: 2.0,
                },
                // Trunnion roll belt (estimate).
                Transmission {
                    stiffness: 500.0,
                    damping: 0.5,
                    friction: 0.05,
                },
                // Cable joints: stiffness from the paper's 1.55 N/mm; friction of the
                // cable over its idlers, 0.02 Nm (estimate).
                Transmission {
                    stiffness: k4,
                    damping: 0.05,
                    friction: 0.02,
                },
                Transmission {
                    stiffness: k5,
                    damping: 0.03,
                    friction: 0.02,
                },
                Transmission {
                    stiffness: k6,
                    damping: 0.02,
                    friction: 0.02,
                },
                // Needle insertion (cable-driven carriage): 20 N/mm and 1 N (estimates).
                Transmission {
                    stiffness: 2.0e4,
                    damping: 5.0,
                    friction: 1.0,
                },
            ],
            gravity: [G, 0.0, 0.0],
            dt: 1e-3,
        }
    }
}
