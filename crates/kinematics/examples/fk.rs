//! Prints the needle tip pose and the needle axis for a configuration given on the
//! command line.
//!
//! ```text
//! cargo run -p kinematics --example fk -- [q1_mm q2_mm q3_deg q4_deg q5_deg q6_deg q7_mm]
//! ```
//! With no arguments it uses q = 0. Prismatic joints are in millimetres, revolute joints
//! in degrees; each is checked against the model's limits.

use kinematics::{JointKind, JointVector, RobotModel, fk_frame6, fk_tip, mixing, rotation_vector};
use std::process::ExitCode;

fn parse(args: &[String], model: &RobotModel) -> Result<JointVector, String> {
    if args.is_empty() {
        return Ok(JointVector::zeros());
    }
    if args.len() != 7 {
        return Err(format!(
            "expected 7 joint values (q1..q7), got {}",
            args.len()
        ));
    }
    let mut q = JointVector::zeros();
    for (i, a) in args.iter().enumerate() {
        let v: f64 = a
            .parse()
            .map_err(|_| format!("q{}: '{a}' is not a number", i + 1))?;
        if !v.is_finite() {
            return Err(format!("q{}: '{a}' is not a finite number", i + 1));
        }
        let j = model.joint(i);
        let (si, unit, scale) = match j.kind {
            JointKind::Prismatic => (v * 1e-3, "mm", 1e3),
            JointKind::Revolute => (v.to_radians(), "deg", 180.0 / std::f64::consts::PI),
        };
        if si < j.lower || si > j.upper {
            return Err(format!(
                "q{}: {v} {unit} is outside the joint limits [{:.3}, {:.3}] {unit}",
                i + 1,
                j.lower * scale,
                j.upper * scale
            ));
        }
        q[i] = si;
    }
    Ok(q)
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let model = RobotModel::paper();
    if args.iter().any(|a| a == "-h" || a == "--help") {
        println!(
            "usage: fk [q1_mm q2_mm q3_deg q4_deg q5_deg q6_deg q7_mm]   (no arguments: q = 0)"
        );
        return ExitCode::SUCCESS;
    }
    let q = match parse(&args, &model) {
        Ok(q) => q,
        Err(e) => {
            eprintln!("error: {e}");
            eprintln!(
                "usage: fk [q1_mm q2_mm q3_deg q4_deg q5_deg q6_deg q7_mm]   (no arguments: q = 0)"
            );
            return ExitCode::from(2);
        }
    };
    let tip = fk_tip(&model, &q);
    let f6 = fk_frame6(&model, &q);
    let p = tip.translation.vector * 1e3;
    let r = tip.rotation.matrix();
    let axis = r.column(2);
    let rv = rotation_vector(r);
    println!(
        "configuration   q1 {:.3} mm, q2 {:.3} mm, q3 {:.3} deg, q4 {:.3} deg, q5 {:.3} deg, q6 {:.3} deg, q7 {:.3} mm",
        q[0] * 1e3,
        q[1] * 1e3,
        q[2].to_degrees(),
        q[3].to_degrees(),
        q[4].to_degrees(),
        q[5].to_degrees(),
        q[6] * 1e3
    );
    println!(
        "needle tip      x {:9.3} mm   y {:9.3} mm   z {:9.3} mm",
        p.x, p.y, p.z
    );
    println!(
        "needle axis     ({:+.5}, {:+.5}, {:+.5})",
        axis[0], axis[1], axis[2]
    );
    println!(
        "tip rotation    rows [{:+.4} {:+.4} {:+.4}; {:+.4} {:+.4} {:+.4}; {:+.4} {:+.4} {:+.4}]",
        r[(0, 0)],
        r[(0, 1)],
        r[(0, 2)],
        r[(1, 0)],
        r[(1, 1)],
        r[(1, 2)],
        r[(2, 0)],
        r[(2, 1)],
        r[(2, 2)]
    );
    println!(
        "                rotation vector {:.3} deg about ({:+.4}, {:+.4}, {:+.4})",
        rv.norm().to_degrees(),
        if rv.norm() > 0.0 {
            rv.x / rv.norm()
        } else {
            0.0
        },
        if rv.norm() > 0.0 {
            rv.y / rv.norm()
        } else {
            0.0
        },
        if rv.norm() > 0.0 {
            rv.z / rv.norm()
        } else {
            1.0
        }
    );
    let f6p = f6.translation.vector * 1e3;
    println!(
        "frame 6         x {:9.3} mm   y {:9.3} mm   z {:9.3} mm",
        f6p.x, f6p.y, f6p.z
    );
    match mixing::counts_from_joints(&model, &q) {
        Ok(c) => println!("motor counts    {c:?}"),
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    }
    ExitCode::SUCCESS
}
