//! The rapier3d multibody of the robot: links with masses and inertias from their parts,
//! joints from the DH table, transmission compliance as implicit joint springs whose rest
//! position is the motor-implied joint position `M m`, joint damping and dry friction,
//! gravity, and the needle-tissue force at the tip.
//!
//! Rapier works in `f32` with glam types; the kinematics crate in `f64` with nalgebra.
//! Conversions happen here only ([`to_pose`], [`from_pose`]); the motor states and every
//! value this module returns are `f64`.

use crate::params::{Part, TwinParams};
use crate::tissue::{Tissue, TissueState};
use kinematics::{
    ActuatorVector, JointKind, JointVector, N_JOINTS, Pose, RobotModel, Vector3, fk_tip,
};
use rapier3d::math::{Pose as RPose, Rotation as RRot, Vector as RVec};
use rapier3d::prelude::*;

/// Why a twin could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TwinError {
    /// The kinematic model was refused.
    #[error("kinematic model: {0}")]
    Model(String),
    /// A part or transmission value is not finite or not positive where it must be.
    #[error("{0}")]
    Param(String),
    /// The physics engine refused a joint.
    #[error("joint {0} could not be inserted into the multibody")]
    Joint(usize),
}

/// The multibody twin.
pub struct Twin {
    world: PhysicsWorld,
    links: [RigidBodyHandle; N_JOINTS],
    joints: [MultibodyJointHandle; N_JOINTS],
    model: RobotModel,
    params: TwinParams,
    motor: ActuatorVector,
    tissue: Option<Tissue>,
    tissue_state: TissueState,
    needle_force: Vector3,
    time: f64,
}

/// Converts a kinematics pose (f64, nalgebra) to a rapier pose (f32, glam).
pub fn to_pose(p: &Pose) -> RPose {
    let q = nalgebra::UnitQuaternion::from_rotation_matrix(&p.rotation);
    let t = p.translation.vector;
    RPose::from_parts(
        RVec::new(t.x as f32, t.y as f32, t.z as f32),
        RRot::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32).normalize(),
    )
}

/// Converts a rapier pose to a kinematics pose.
pub fn from_pose(p: &RPose) -> Pose {
    let r = p.rotation;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        r.w as f64, r.x as f64, r.y as f64, r.z as f64,
    ));
    let t = p.translation;
    Pose::from_parts(
        nalgebra::Translation3::new(t.x as f64, t.y as f64, t.z as f64),
        q.to_rotation_matrix(),
    )
}

fn rvec(v: [f64; 3]) -> RVec {
    RVec::new(v[0] as f32, v[1] as f32, v[2] as f32)
}

fn part_mass(p: &Part) -> MassProperties {
    let solid =
        MassProperties::from_capsule(p.density as f32, rvec(p.a), rvec(p.b), p.radius as f32);
    if p.inner_radius > 0.0 {
        solid
            - MassProperties::from_capsule(
                p.density as f32,
                rvec(p.a),
                rvec(p.b),
                p.inner_radius as f32,
            )
    } else {
        solid
    }
}

/// The rapier axis index of a joint's free DoF: the joint frames map DH z to the joint's
/// local x, so revolute joints turn about `AngX` and prismatic ones slide along `LinX`.
fn axis_index(kind: JointKind) -> usize {
    match kind {
        JointKind::Revolute => 3,
        JointKind::Prismatic => 0,
    }
}

impl Twin {
    /// Builds the twin at `q = 0` with the motors at rest (springs relaxed).
    pub fn new(params: TwinParams) -> Result<Self, TwinError> {
        let model =
            RobotModel::new(params.model).map_err(|e| TwinError::Model(format!("{e:?}")))?;
        check_params(&params)?;
        let mut world = PhysicsWorld::new();
        world.gravity = rvec(params.gravity);
        world.integration_parameters.dt = params.dt as f32;
        let base = world
            .bodies
            .insert(RigidBodyBuilder::fixed().pose(RPose::IDENTITY).build());
        // DH z -> joint x: Ry(-pi/2) maps x onto z.
        let z_from_x = RPose::from_rotation(RRot::from_rotation_y(-core::f32::consts::FRAC_PI_2));
        let mut parent = base;
        let mut parent_pose = Pose::identity();
        let mut links = [base; N_JOINTS];
        let mut joints = Vec::with_capacity(N_JOINTS);
        for (i, slot) in links.iter_mut().enumerate() {
            let j = model.joint(i);
            let dh = j.dh;
            // Fixed part of the row: Rx(alpha) Tx(a) Rz(theta0) Tz(d0).
            let fixed = Pose::rotation(Vector3::x() * dh.alpha)
                * Pose::translation(dh.a, 0.0, 0.0)
                * Pose::rotation(Vector3::z() * dh.theta)
                * Pose::translation(0.0, 0.0, dh.d);
            let pose = parent_pose * fixed;
            let mut mp = MassProperties::default();
            for p in &params.links[i] {
                mp += part_mass(p);
            }
            for &(at, m) in &params.point_masses[i] {
                mp += MassProperties::new(rvec(at), m as f32, RVec::splat(1e-7));
            }
            let body = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(to_pose(&pose))
                    .additional_mass_properties(mp)
                    .can_sleep(false)
                    .build(),
            );
            let mask = match j.kind {
                JointKind::Revolute => JointAxesMask::LOCKED_REVOLUTE_AXES,
                JointKind::Prismatic => JointAxesMask::LOCKED_PRISMATIC_AXES,
            };
            let joint = GenericJointBuilder::new(mask)
                .local_frame1(to_pose(&fixed) * z_from_x)
                .local_frame2(z_from_x)
                .build();
            let h = world
                .multibody_joints
                .insert(parent, body, joint, true)
                .ok_or(TwinError::Joint(i + 1))?;
            joints.push(h);
            *slot = body;
            parent = body;
            parent_pose = pose;
        }
        let joints: [MultibodyJointHandle; N_JOINTS] =
            joints.try_into().map_err(|_| TwinError::Joint(0))?;
        let mut twin = Twin {
            world,
            links,
            joints,
            model,
            params,
            motor: ActuatorVector::zeros(),
            tissue: None,
            tissue_state: TissueState::default(),
            needle_force: Vector3::zeros(),
            time: 0.0,
        };
        twin.set_dof_coefficients();
        twin.reset(&JointVector::zeros());
        Ok(twin)
    }

    fn set_dof_coefficients(&mut self) {
        for i in 0..N_JOINTS {
            let t = self.params.transmission[i];
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(self.joints[i]) {
                let id = mb.link(link).map(|l| l.assembly_id());
                if let Some(id) = id {
                    mb.damping_mut()[id] = t.damping as f32;
                    mb.frictions_mut()[id] = t.friction as f32;
                }
            }
        }
    }

    /// The kinematic model the twin was built from.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The parameters.
    pub fn params(&self) -> &TwinParams {
        &self.params
    }

    /// Simulated time, s.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Places every joint at `q` at rest, with the motors at `M^-1 q` (springs relaxed;
    /// gravity deflects them from the first step on).
    pub fn reset(&mut self, q: &JointVector) {
        let bodies = &self.world.bodies;
        for i in 0..N_JOINTS {
            let axis = axis_index(self.model.joint(i).kind);
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(self.joints[i]) {
                let Some(id) = mb.link(link).map(|l| l.assembly_id()) else {
                    continue;
                };
                let cur = mb.link(link).map(|l| l.joint.coords()[axis]).unwrap_or(0.0);
                let n = mb.ndofs();
                let mut disp = vec![0.0f32; n];
                disp[id] = q[i] as f32 - cur;
                mb.apply_displacements(&disp);
                mb.generalized_velocity_mut()[id] = 0.0;
                mb.forward_kinematics(bodies, false);
            }
        }
        if let Some((mb, _)) = self.world.multibody_joints.get_mut(self.joints[0]) {
            mb.update_rigid_bodies(&mut self.world.bodies, false);
        }
        self.motor = kinematics::mixing::actuators_from_joints(&self.model, q);
        self.tissue_state = TissueState::default();
    }

    /// Puts a tissue at the tip (or removes it): its entry point and axis are in the base
    /// frame.
    pub fn set_tissue(&mut self, tissue: Option<Tissue>) {
        self.tissue = tissue;
        self.tissue_state = TissueState::default();
    }

    /// The tissue state (depth, punctured layers).
    pub fn tissue_state(&self) -> &TissueState {
        &self.tissue_state
    }

    /// Sets the actuator angles (gearbox output, rad): the springs' rest positions.
    pub fn set_motors(&mut self, m: &ActuatorVector) {
        self.motor = *m;
    }

    /// The actuator angles last set.
    pub fn motors(&self) -> &ActuatorVector {
        &self.motor
    }

    /// Joint positions (m, rad) of the multibody.
    pub fn joints(&self) -> JointVector {
        JointVector::from_fn(|i, _| {
            let axis = axis_index(self.model.joint(i).kind);
            self.world
                .multibody_joints
                .get(self.joints[i])
                .and_then(|(mb, link)| mb.link(link))
                .map(|l| l.joint.coords()[axis] as f64)
                .unwrap_or(0.0)
        })
    }

    /// Joint rates (m/s, rad/s).
    pub fn joint_rates(&self) -> JointVector {
        JointVector::from_fn(|i, _| {
            self.world
                .multibody_joints
                .get(self.joints[i])
                .and_then(|(mb, link)| mb.link(link).map(|l| mb.joint_velocity(l)[0] as f64))
                .unwrap_or(0.0)
        })
    }

    /// The transmission efforts on the joints (N, Nm): `k (M m - q)`.
    pub fn transmission_efforts(&self) -> JointVector {
        let rest = kinematics::mixing::joints_from_actuators(&self.model, &self.motor);
        let q = self.joints();
        JointVector::from_fn(|i, _| self.params.transmission[i].stiffness * (rest[i] - q[i]))
    }

    /// The load on each actuator (gearbox output, Nm): `M^T` times the transmission
    /// efforts, the torque the cables and belts pull back with.
    pub fn actuator_loads(&self) -> ActuatorVector {
        -kinematics::mixing::actuator_efforts_from_joint_efforts(
            &self.model,
            &self.transmission_efforts(),
        )
    }

    /// The needle tip pose from the joints (the twin's links follow the same DH model).
    pub fn tip_pose(&self) -> Pose {
        fk_tip(&self.model, &self.joints())
    }

    /// The pose of link `i` (0-based: DH frame `i + 1`) as the physics engine holds it.
    pub fn link_pose(&self, i: usize) -> Option<Pose> {
        self.world
            .bodies
            .get(self.links[i])
            .map(|b| from_pose(b.position()))
    }

    /// The force the tissue exerts on the needle tip (N, base frame), from the last step.
    pub fn needle_force(&self) -> Vector3 {
        self.needle_force
    }

    /// One physics step of `params.dt`.
    pub fn step(&mut self) {
        let rest = kinematics::mixing::joints_from_actuators(&self.model, &self.motor);
        for i in 0..N_JOINTS {
            let axis = axis_index(self.model.joint(i).kind);
            let k = self.params.transmission[i].stiffness as f32;
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(self.joints[i])
                && let Some(l) = mb.link_mut(link)
            {
                l.joint.set_spring(axis, k, rest[i] as f32);
            }
        }
        let tip = self.tip_pose();
        let tip_body = self.links[N_JOINTS - 1];
        self.needle_force = match &self.tissue {
            Some(t) => t.force(&tip, &mut self.tissue_state),
            None => Vector3::zeros(),
        };
        if let Some(b) = self.world.bodies.get_mut(tip_body) {
            b.reset_forces(false);
            if self.needle_force != Vector3::zeros() {
                let f = self.needle_force;
                let p = tip.translation.vector;
                b.add_force_at_point(rvec([f.x, f.y, f.z]), rvec([p.x, p.y, p.z]), true);
            }
        }
        self.world.step();
        self.time += self.params.dt;
    }

    /// Steps until `t` more seconds have passed.
    pub fn run_for(&mut self, t: f64) {
        let n = (t / self.params.dt).round() as usize;
        for _ in 0..n {
            self.step();
        }
    }
}

fn check_params(p: &TwinParams) -> Result<(), TwinError> {
    let bad = |what: String| Err(TwinError::Param(what));
    if !(p.dt.is_finite() && p.dt > 0.0 && p.dt <= 0.01) {
        return bad(format!("dt = {} s: expected 0 < dt <= 0.01", p.dt));
    }
    for (i, t) in p.transmission.iter().enumerate() {
        if !(t.stiffness.is_finite() && t.stiffness > 0.0) {
            return bad(format!(
                "transmission[{i}].stiffness = {} must be > 0",
                t.stiffness
            ));
        }
        if !(t.damping.is_finite()
            && t.damping >= 0.0
            && t.friction.is_finite()
            && t.friction >= 0.0)
        {
            return bad(format!(
                "transmission[{i}]: damping and friction must be >= 0"
            ));
        }
    }
    for (i, parts) in p.links.iter().enumerate() {
        for part in parts {
            let ok = part.density.is_finite()
                && part.density > 0.0
                && part.radius > 0.0
                && part.inner_radius >= 0.0
                && part.inner_radius < part.radius;
            if !ok {
                return bad(format!(
                    "link {}: a part needs density > 0 and 0 <= inner < radius",
                    i + 1
                ));
            }
        }
    }
    if p.gravity.iter().any(|g| !g.is_finite()) {
        return bad("gravity must be finite".into());
    }
    Ok(())
}
