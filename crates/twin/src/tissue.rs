//! A needle-tissue model at the tip: layers along the insertion axis, each tenting
//! elastically until its puncture force, then cutting at a lower force; shaft friction
//! grows with the inserted length; a lateral spring holds the needle at its entry point.
//!
//! ```text
//! d        = (tip - entry) . axis                 depth of the tip
//! F_tip    = C_(l-1) + k_l (d - d_l)   layer l intact (tenting) -> punctured when > P_l
//!          = C_l                after l's puncture, until the next layer's surface
//! F_axial  = -(F_tip + mu * d) axis               (d > 0, else no contact)
//! F_lat    = -k_lat * (offset of the needle line at the entry plane)
//! ```
//!
//! Default numbers (docs/TWIN.md): skin at 0 mm, 500 N/m, puncture 4 N, cutting 1 N
//! (literature range for skin: 2-5 N); pleura behind a 30 mm chest wall, 700 N/m,
//! puncture 6.5 N, cutting 0.5 N; shaft friction 40 N/m; lateral 2 N/mm. The peak
//! (pleura puncture plus friction) is about 7.7 N: inside the paper's 4-10 N.

use kinematics::{Pose, Vector3};

/// Most layers a tissue may have.
pub const MAX_LAYERS: usize = 4;

/// One tissue layer.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Layer {
    /// Name for reports ("skin", "pleura").
    pub name: &'static str,
    /// Depth of its unloaded surface below the entry point (m).
    pub depth: f64,
    /// Tenting stiffness before puncture (N/m).
    pub stiffness: f64,
    /// Axial force at which it punctures (N).
    pub puncture_force: f64,
    /// Tip force while cutting through it after the puncture (N).
    pub cutting_force: f64,
}

/// A tissue site in the robot's base frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Tissue {
    /// Entry point on the skin (m).
    pub entry: Vector3,
    /// Unit insertion direction (into the body).
    pub axis: Vector3,
    /// Layers, by increasing depth (at most [`MAX_LAYERS`]).
    pub layers: Vec<Layer>,
    /// Friction along the inserted shaft (N per m of depth).
    pub shaft_friction: f64,
    /// Lateral stiffness at the entry point (N/m).
    pub lateral_stiffness: f64,
}

/// A puncture event.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Puncture {
    /// The layer's index.
    pub layer: usize,
    /// Tip depth at the puncture (m).
    pub depth: f64,
    /// Axial force just before it (N).
    pub force: f64,
}

/// What the tissue remembers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct TissueState {
    /// Tip depth at the last evaluation (m; negative outside).
    pub depth: f64,
    /// Axial force magnitude at the last evaluation (N).
    pub axial_force: f64,
    /// Punctures in order.
    pub punctures: [Option<Puncture>; MAX_LAYERS],
}

impl TissueState {
    /// Number of layers punctured.
    pub fn punctured(&self) -> usize {
        self.punctures.iter().flatten().count()
    }
}

/// Skin (estimate within the literature's 2-5 N).
pub const SKIN: Layer = Layer {
    name: "skin",
    depth: 0.0,
    stiffness: 500.0,
    puncture_force: 4.0,
    cutting_force: 1.0,
};

/// Parietal pleura behind a 30 mm chest wall (estimate).
pub const PLEURA: Layer = Layer {
    name: "pleura",
    depth: 0.030,
    stiffness: 700.0,
    puncture_force: 6.5,
    cutting_force: 0.5,
};

impl Tissue {
    /// The default chest wall (skin, pleura) at `entry`, inserted along `axis`.
    pub fn chest_wall(entry: Vector3, axis: Vector3) -> Self {
        Tissue {
            entry,
            axis: axis.normalize(),
            layers: vec![SKIN, PLEURA],
            shaft_friction: 40.0,
            lateral_stiffness: 2000.0,
        }
    }

    /// The force on the needle at `tip` (N, base frame), updating the punctures.
    pub fn force(&self, tip: &Pose, state: &mut TissueState) -> Vector3 {
        let p = tip.translation.vector;
        let d = (p - self.entry).dot(&self.axis);
        state.depth = d;
        if d <= 0.0 {
            // Out of the body: the holes stay, the tenting is gone.
            state.axial_force = 0.0;
            return Vector3::zeros();
        }
        let n = self.layers.len().min(MAX_LAYERS);
        let mut f_tip = 0.0;
        for l in 0..n {
            let layer = &self.layers[l];
            if d < layer.depth {
                break;
            }
            if state.punctures[l].is_some() {
                f_tip = layer.cutting_force;
                continue;
            }
            // Tenting starts from the cutting force of the layer above.
            let tent = f_tip + layer.stiffness * (d - layer.depth);
            let shaft = self.shaft_friction * d;
            if tent > layer.puncture_force {
                state.punctures[l] = Some(Puncture {
                    layer: l,
                    depth: d,
                    force: tent + shaft,
                });
                f_tip = layer.cutting_force;
            } else {
                f_tip = tent;
            }
            break;
        }
        let axial = f_tip + self.shaft_friction * d;
        state.axial_force = axial;
        // Where the needle line crosses the entry plane.
        let dir = tip.rotation.matrix().column(2).into_owned();
        let c = dir.dot(&self.axis);
        let lateral = if c.abs() > 1e-6 {
            let at_plane = p - dir * (d / c);
            let off = at_plane - self.entry;
            off - self.axis * off.dot(&self.axis)
        } else {
            Vector3::zeros()
        };
        -self.axis * axial - lateral * self.lateral_stiffness
    }

    /// The axial force profile of a straight insertion along the axis from 0 to `depth`
    /// in `n` steps: (depth m, force N) pairs, punctures included.
    pub fn profile(&self, depth: f64, n: usize) -> Vec<(f64, f64)> {
        let mut st = TissueState::default();
        let rot = nalgebra::Rotation3::rotation_between(&Vector3::z(), &self.axis)
            .unwrap_or_else(nalgebra::Rotation3::identity);
        (1..=n)
            .map(|k| {
                let d = depth * k as f64 / n as f64;
                let tip = Pose::from_parts((self.entry + self.axis * d).into(), rot);
                let f = self.force(&tip, &mut st);
                (d, f.norm())
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn profile_punctures_skin_then_pleura_within_the_papers_range() {
        let t = Tissue::chest_wall(Vector3::zeros(), Vector3::z());
        let prof = t.profile(0.06, 600);
        let peak = prof.iter().map(|p| p.1).fold(0.0, f64::max);
        assert!((4.0..=10.0).contains(&peak), "peak {peak} N");
        // Two drops: the punctures.
        let drops = prof.windows(2).filter(|w| w[1].1 < w[0].1 - 0.5).count();
        assert_eq!(drops, 2, "one drop per layer");
    }

    #[test]
    fn no_force_outside_and_lateral_spring_resists_offset() {
        let t = Tissue::chest_wall(Vector3::zeros(), Vector3::z());
        let mut st = TissueState::default();
        let out = Pose::translation(0.0, 0.0, -0.01);
        assert_eq!(t.force(&out, &mut st), Vector3::zeros());
        let off = Pose::translation(0.002, 0.0, 0.005);
        let f = t.force(&off, &mut st);
        assert!(f.x < -3.9 && f.x > -4.1, "2 N/mm x 2 mm = 4 N back: {f:?}");
        assert!(f.z < 0.0, "axial force resists insertion");
    }
}
