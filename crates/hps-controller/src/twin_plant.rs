//! The robot's dynamic twin (crate `twin`, rapier3d) as the mock FPGA's plant (feature
//! `rapier`): `hps-controller --fpga mock --plant rapier`. Axes 1..7 drive actuators
//! m1..m7 of the twin through its belts and cables; axis 8 (the spare) has no load.

use crate::N_AXES;
use crate::mock::{MockConfig, MotorParams, Plant};
use kinematics::JointVector;
use kinematics::N_JOINTS;
use std::sync::{Arc, Mutex};
use twin::drive::DriveLoad;
use twin::{TwinError, TwinParams};

/// The twin behind the motors.
pub struct TwinPlant {
    load: DriveLoad,
    monitor: Arc<Mutex<JointVector>>,
}

impl TwinPlant {
    /// The default twin, its joints where the mock's initial counts put the motors.
    pub fn new(cfg: &MockConfig) -> Result<Self, TwinError> {
        Self::with_params(TwinParams::default(), cfg)
    }

    /// A twin with `params`.
    pub fn with_params(params: TwinParams, cfg: &MockConfig) -> Result<Self, TwinError> {
        let theta = crate::mock::initial_angles(cfg);
        let theta0: [f64; N_JOINTS] = core::array::from_fn(|i| theta[i]);
        Ok(TwinPlant {
            load: DriveLoad::new(params, cfg.motor.gear_ratio, &theta0)?,
            monitor: Arc::default(),
        })
    }

    /// The twin's joints (m, rad).
    pub fn joints(&self) -> JointVector {
        self.load.joints()
    }

    /// A view of the twin's joints for another owner (a test, the daemon's caller): the
    /// plant updates it after each advance unless it is being read.
    pub fn monitor(&self) -> Arc<Mutex<JointVector>> {
        self.monitor.clone()
    }
}

impl Plant for TwinPlant {
    fn load_inertia(&self, _motor: &MotorParams) -> f64 {
        // The links' inertia is in the twin, behind the compliant transmission.
        0.0
    }

    fn load_torque(&mut self, dt: f64, theta: &[f64; N_AXES], out: &mut [f64; N_AXES]) {
        let th: [f64; N_JOINTS] = core::array::from_fn(|i| theta[i]);
        let load = self.load.advance(dt, &th);
        for (o, l) in out
            .iter_mut()
            .zip(load.iter().chain(core::iter::repeat(&0.0)))
        {
            *o = *l;
        }
        if let Ok(mut m) = self.monitor.try_lock() {
            *m = self.load.joints();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::shared::Action;
    use crate::sim::Sim;
    use protocol::{FaultCode, State};

    #[test]
    fn the_pid_drives_the_twin_through_the_cables() {
        let cfg = Config::default();
        let plant = TwinPlant::new(&cfg.mock).expect("twin");
        let joints = plant.monitor();
        let mut sim = Sim::with_plant(&cfg, Box::new(plant));
        sim.action(Action::Arm);
        sim.run(10);
        // Actuator 4 by 0.1 rad at its output: q4 +0.045, q5 -0.035, q6 +0.094 rad
        // (mixing column 4) and q7 -0.53 mm.
        let counts = (0.1 * 958_000.0 / (2.0 * std::f64::consts::PI)) as i64;
        let mut targets = [0; N_AXES];
        targets[3] = counts;
        // q7 must stay >= 0: raise m7 so that q7 = 5 mm.
        targets[6] = (0.005 / 6.35e-3 * 958_000.0 / (2.0 * std::f64::consts::PI)) as i64;
        sim.targets(targets, 0x7f);
        sim.run(3000);
        assert_eq!(sim.state(), (State::Active, FaultCode::None));
        let q = *joints.lock().expect("joints");
        let model = kinematics::RobotModel::paper();
        // The calibrated twin's gearboxes have play: a motor driven up leaves its output
        // half the play behind.
        let errors = twin::Imperfections::calibrated();
        let m = kinematics::ActuatorVector::from_fn(|i, _| {
            let m = targets[i] as f64 * 2.0 * std::f64::consts::PI / 958_000.0;
            if targets[i] > 0 {
                m - 0.5 * errors.backlash(i)
            } else {
                m
            }
        });
        let want = kinematics::mixing::joints_from_actuators(&model, &m);
        for i in 3..7 {
            assert!(
                (q[i] - want[i]).abs() < 2e-3,
                "q{}: {} vs {}",
                i + 1,
                q[i],
                want[i]
            );
        }
        assert!(q[3] > 0.04, "the arm moved: {q:?}");
    }

    /// The fault-injection table on the twin plant (docs/CONTROLLER.md): the same
    /// injections as the mock plant's table, the motors driving the rapier twin through
    /// its belts and cables; time from injection to detection and from detection to PWM
    /// zero with the drives off. `cargo test -p hps-controller --features rapier --lib
    /// twin_fault_table -- --nocapture` prints the rows.
    #[test]
    fn twin_fault_table() {
        let rows = crate::sim::board_fault_injections();
        println!(
            "| fault (twin plant) | latched as | injection -> detection | detection -> PWM 0, drives off |"
        );
        println!("|---|---|---|---|");
        for (name, code, setup) in rows {
            let cfg = Config::default();
            let plant = TwinPlant::new(&cfg.mock).expect("twin");
            let mut sim = Sim::with_plant(&cfg, Box::new(plant));
            sim.action(Action::Arm);
            let mut targets = [0; N_AXES];
            // q7 at 5 mm (it must stay >= 0), the rest at the zero pose.
            targets[6] = (0.005 / 6.35e-3 * 958_000.0 / (2.0 * std::f64::consts::PI)) as i64;
            sim.targets(targets, 0x7f);
            sim.run(500);
            assert_eq!(sim.state(), (State::Active, FaultCode::None), "{name}");
            setup(&mut sim);
            let (detect, safe) = sim.time_to_safe(2_000).expect(name);
            assert_eq!(sim.last().status.fault, code, "{name}");
            assert!(safe <= 20, "{name}: {safe} ms");
            println!("| {name} | {code:?} | {detect} ms | {safe} ms |");
        }
    }
}
