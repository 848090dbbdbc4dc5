//! The rapier3d multibody of the robot: links with masses and inertias from their parts,
//! joints from the physical DH table (the nominal one with its errors), transmission
//! compliance as implicit joint springs whose rest position is the motor-implied joint
//! position `M m` after the gearboxes' backlash and the cables' slack, cable pairs that
//! soften when one cable unloads, joint damping and Stribeck friction with a load share,
//! gravity, the needle-tissue force at the tip, and the tube's bending in the tip pose.
//!
//! Rapier works in `f32` with glam types; the kinematics crate in `f64` with nalgebra.
//! Conversions happen here only ([`to_pose`], [`from_pose`]); the motor states and every
//! value this module returns are `f64`.

use crate::imperfections::play;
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
    nominal: RobotModel,
    params: TwinParams,
    motor: ActuatorVector,
    /// The gearbox outputs after the backlash.
    gear: ActuatorVector,
    /// The cable joints' rest positions after the slack.
    cable: [f64; 3],
    efforts: JointVector,
    tissue: Option<Tissue>,
    tissue_state: TissueState,
    needle_force: Vector3,
    tip_force: Vector3,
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
        check_params(&params)?;
        let nominal =
            RobotModel::new(params.model).map_err(|e| TwinError::Model(format!("{e:?}")))?;
        let model = RobotModel::new(params.errors.true_model(&params.model))
            .map_err(|e| TwinError::Model(format!("with its DH errors: {e:?}")))?;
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
            nominal,
            params,
            motor: ActuatorVector::zeros(),
            gear: ActuatorVector::zeros(),
            cable: [0.0; 3],
            efforts: JointVector::zeros(),
            tissue: None,
            tissue_state: TissueState::default(),
            needle_force: Vector3::zeros(),
            tip_force: Vector3::zeros(),
            time: 0.0,
        };
        twin.set_dof_coefficients();
        twin.reset(&JointVector::zeros());
        Ok(twin)
    }

    /// The joints' damping (the friction bound is set at every step, [`Twin::step`]).
    fn set_dof_coefficients(&mut self) {
        for i in 0..N_JOINTS {
            let t = self.params.transmission[i];
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(self.joints[i]) {
                let id = mb.link(link).map(|l| l.assembly_id());
                if let Some(id) = id {
                    mb.damping_mut()[id] = t.damping as f32;
                }
            }
        }
    }

    /// The physical robot's kinematic model (the nominal one with its DH errors): the
    /// twin's links follow it.
    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The nominal model: what a controller commanding the twin knows.
    pub fn nominal_model(&self) -> &RobotModel {
        &self.nominal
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
        self.gear = self.motor;
        self.cable = [q[3], q[4], q[5]];
        self.efforts = JointVector::zeros();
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

    /// The transmission efforts on the joints (N, Nm) of the last step: the springs'
    /// pull from the rest positions (after backlash and slack) to the joints.
    pub fn transmission_efforts(&self) -> JointVector {
        self.efforts
    }

    /// The rest positions of the joint springs for the motors now: `M m` through the
    /// gearboxes' and the cables' play, which this updates (called once per step).
    fn update_rest(&mut self) -> JointVector {
        let e = &self.params.errors;
        for i in 0..N_JOINTS {
            self.gear[i] = play(self.gear[i], self.motor[i], e.backlash(i));
        }
        let mut rest = kinematics::mixing::joints_from_actuators(&self.model, &self.gear);
        for (c, pair) in e.cables.iter().enumerate() {
            self.cable[c] = play(self.cable[c], rest[3 + c], pair.play());
            rest[3 + c] = self.cable[c];
        }
        rest
    }

    /// The linear spring `(stiffness, rest)` equal to joint `i`'s transmission at `q`:
    /// one stiffness on the belts; on a cable pair twice one cable's while both carry,
    /// one cable's beyond the unloading torque (none after a slack: one cable only).
    fn spring(&self, i: usize, rest: f64, q: f64) -> (f64, f64) {
        let k = self.params.transmission[i].stiffness;
        if !(3..6).contains(&i) {
            return (k, rest);
        }
        let tau_u = self.params.errors.cables[i - 3].unloading_torque();
        let x = rest - q;
        if 2.0 * k * x.abs() <= tau_u {
            (2.0 * k, rest)
        } else {
            (k, rest + x.signum() * tau_u / (2.0 * k))
        }
    }

    /// The load on each actuator (gearbox output, Nm): `M^T` times the transmission
    /// efforts, the torque the cables and belts pull back with.
    pub fn actuator_loads(&self) -> ActuatorVector {
        -kinematics::mixing::actuator_efforts_from_joint_efforts(
            &self.model,
            &self.transmission_efforts(),
        )
    }

    /// The needle tip pose: the physical model's FK at the joints, with the tube's
    /// bending under the arm's weight and the needle force inserted after frame 3.
    pub fn tip_pose(&self) -> Pose {
        let q = self.joints();
        let Some(tube) = self.params.errors.tube else {
            return fk_tip(&self.model, &q);
        };
        let frames = kinematics::fk_all(&self.model, &q);
        let f3 = frames[2];
        let tip = frames[N_JOINTS];
        let p3 = f3.translation.vector;
        // The load on the tube's end: the arm's weight (links 4..7) and the needle force.
        let g = Vector3::from(self.params.gravity);
        let (mut force, mut moment) = (
            self.needle_force,
            (tip.translation.vector - p3).cross(&self.needle_force),
        );
        for &h in &self.links[3..] {
            if let Some(b) = self.world.bodies.get(h) {
                let w = g * b.mass() as f64;
                let c = b.center_of_mass();
                let c = Vector3::new(c.x as f64, c.y as f64, c.z as f64);
                force += w;
                moment += (c - p3).cross(&w);
            }
        }
        let r3 = f3.rotation.inverse();
        let (f, m) = (r3 * force, r3 * moment);
        // The tube lies along z3 and is held at z3 = -length.
        let (dx, ry) = tube.deflection(f.x, m.y);
        let (dy, rx) = tube.deflection(f.y, -m.x);
        let bend = Pose::from_parts(
            nalgebra::Translation3::new(dx, dy, 0.0),
            nalgebra::Rotation3::new(Vector3::new(-rx, ry, 0.0)),
        );
        f3 * bend * (f3.inverse() * tip)
    }

    /// The pose of link `i` (0-based: DH frame `i + 1`) as the physics engine holds it.
    pub fn link_pose(&self, i: usize) -> Option<Pose> {
        self.world
            .bodies
            .get(self.links[i])
            .map(|b| from_pose(b.position()))
    }

    /// The force on the needle tip (N, base frame) from the last step: the tissue's and
    /// the external one ([`Twin::set_tip_force`]).
    pub fn needle_force(&self) -> Vector3 {
        self.needle_force
    }

    /// A constant external force on the needle tip (N, base frame), e.g. a stiffness
    /// test's load; added to the tissue's.
    pub fn set_tip_force(&mut self, f: Vector3) {
        self.tip_force = f;
    }

    /// One physics step of `params.dt`.
    pub fn step(&mut self) {
        let rest = self.update_rest();
        let q = self.joints();
        let v = self.joint_rates();
        for i in 0..N_JOINTS {
            let axis = axis_index(self.model.joint(i).kind);
            let (k, r) = self.spring(i, rest[i], q[i]);
            self.efforts[i] = k * (r - q[i]);
            let t = self.params.transmission[i];
            let friction = self.params.errors.friction[i].bound(t.friction, v[i], self.efforts[i]);
            if let Some((mb, link)) = self.world.multibody_joints.get_mut(self.joints[i]) {
                if let Some(l) = mb.link_mut(link) {
                    l.joint.set_spring(axis, k as f32, r as f32);
                }
                if let Some(id) = mb.link(link).map(|l| l.assembly_id()) {
                    mb.frictions_mut()[id] = friction as f32;
                }
            }
        }
        // The tip pose only where a force acts on the tip (a tissue, an external load).
        let tip =
            (self.tissue.is_some() || self.tip_force != Vector3::zeros()).then(|| self.tip_pose());
        let tissue_force = match (&self.tissue, &tip) {
            (Some(t), Some(tip)) => t.force(tip, &mut self.tissue_state),
            _ => Vector3::zeros(),
        };
        self.needle_force = self.tip_force + tissue_force;
        let tip_body = self.links[N_JOINTS - 1];
        if let Some(b) = self.world.bodies.get_mut(tip_body) {
            // The force at the tip point adds a torque about the body's centre: both
            // are user inputs that persist across steps until reset.
            b.reset_forces(false);
            b.reset_torques(false);
            if let Some(tip) = tip
                && self.needle_force != Vector3::zeros()
            {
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
    p.errors.check().map_err(TwinError::Param)
}
