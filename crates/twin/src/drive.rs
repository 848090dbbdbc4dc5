//! The twin as the load of the board's motors: the mock FPGA integrates the motors
//! (electrics, rotor, gearbox friction) and asks this load for the torque the belts and
//! cables pull back with, at each motor shaft.
//!
//! The motor sub-steps (100 us) set the springs' rest positions; the multibody steps
//! once per `params.dt` (1 ms). Between two physics steps the load torque follows the
//! motor angles with the joints held (the springs' motor end moves, the link end waits
//! for the next step); the gear's efficiency is taken as 1.

use crate::{Twin, TwinError, TwinParams};
use kinematics::{ActuatorVector, JointVector, N_JOINTS};

/// The twin driven by motor shaft angles.
pub struct DriveLoad {
    twin: Twin,
    gear_ratio: f64,
    pending: f64,
}

impl DriveLoad {
    /// A load whose joints start where the motors `theta0` (motor shaft rad, the
    /// mock's plant frame) put them, springs relaxed; `gear_ratio` is the motors'.
    pub fn new(
        params: TwinParams,
        gear_ratio: f64,
        theta0: &[f64; N_JOINTS],
    ) -> Result<Self, TwinError> {
        if !(gear_ratio.is_finite() && gear_ratio > 0.0) {
            return Err(TwinError::Param(format!(
                "gear ratio {gear_ratio} must be > 0"
            )));
        }
        let mut twin = Twin::new(params)?;
        let m = ActuatorVector::from_fn(|i, _| theta0[i] / gear_ratio);
        let q = kinematics::mixing::joints_from_actuators(twin.model(), &m);
        twin.reset(&q);
        Ok(DriveLoad {
            twin,
            gear_ratio,
            pending: 0.0,
        })
    }

    /// Advances by `dt` s with the motors at `theta` (motor shaft rad) and returns the
    /// load torque at each motor shaft (Nm, opposing positive drive when positive).
    pub fn advance(&mut self, dt: f64, theta: &[f64; N_JOINTS]) -> [f64; N_JOINTS] {
        let m = ActuatorVector::from_fn(|i, _| theta[i] / self.gear_ratio);
        self.twin.set_motors(&m);
        self.pending += dt;
        let step = self.twin.params().dt;
        while self.pending >= step * (1.0 - 1e-9) {
            self.twin.step();
            self.pending -= step;
        }
        let load = self.twin.actuator_loads();
        core::array::from_fn(|i| load[i] / self.gear_ratio)
    }

    /// The joints of the twin (m, rad).
    pub fn joints(&self) -> JointVector {
        self.twin.joints()
    }

    /// The twin.
    pub fn twin(&self) -> &Twin {
        &self.twin
    }

    /// The twin, mutable (to place a tissue at the tip).
    pub fn twin_mut(&mut self) -> &mut Twin {
        &mut self.twin
    }
}
