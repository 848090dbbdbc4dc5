//! Validation of a typed configuration: every range check, each error naming its key
//! path.

use super::ConfigError;
use super::invalid;
use super::types::{
    CollisionLimits, Config, DeadmanKind, Devices, Limits, Link, Recording, Singularity, Spacenav,
};
use crate::keys::KeyMap;
use kinematics::RobotModel;

fn finite(key: &str, v: f64) -> Result<f64, ConfigError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(invalid(key, format!("must be a finite number, got {v}")))
    }
}

fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if finite(key, v)? > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be > 0, got {v}")))
    }
}

fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if finite(key, v)? >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be >= 0, got {v}")))
    }
}

fn in_unit_interval(key: &str, v: f64) -> Result<(), ConfigError> {
    let v = finite(key, v)?;
    if v > 0.0 && v <= 1.0 {
        Ok(())
    } else {
        Err(invalid(key, format!("must be in (0, 1], got {v}")))
    }
}

impl Config {
    /// Checks every value, section by section; the first problem is returned with its key
    /// path.
    pub fn validate(&self) -> Result<(), ConfigError> {
        RobotModel::new(self.robot).map_err(|e| invalid("robot", e.to_string()))?;
        super::ct::validate(&self.scene, self.registration.as_ref())?;
        limits(&self.limits)?;
        self.motion.validate()?;
        devices(&self.devices)?;
        link(&self.link)?;
        recording(&self.recording)?;
        dicom(&self.dicom)
    }
}

/// `[dicom]`: the address, the AE titles (1-16 printable characters, no backslash) and
/// the directory.
fn dicom(d: &super::types::Dicom) -> Result<(), ConfigError> {
    if d.address.parse::<std::net::SocketAddr>().is_err() {
        return Err(invalid(
            "dicom.address",
            format!("must be IP:PORT, got {:?}", d.address),
        ));
    }
    dicom_node::check_ae_title(&d.ae_title)
        .map_err(|e| invalid("dicom.ae_title", e.to_string()))?;
    for t in &d.allowed_calling {
        dicom_node::check_ae_title(t)
            .map_err(|e| invalid("dicom.allowed_calling", e.to_string()))?;
    }
    if d.directory.as_os_str().is_empty() {
        return Err(invalid("dicom.directory", "must not be empty"));
    }
    Ok(())
}

/// `[limits]`: speeds, gamma, the insertion step and the subsections.
fn limits(l: &Limits) -> Result<(), ConfigError> {
    positive("limits.cartesian_speed_max_m_s", l.cartesian_speed_max_m_s)?;
    positive("limits.angular_speed_max_rad_s", l.angular_speed_max_rad_s)?;
    in_unit_interval("limits.gamma_min", l.gamma_min)?;
    in_unit_interval("limits.gamma_step", l.gamma_step)?;
    in_unit_interval("limits.gamma_default", l.gamma_default)?;
    if l.gamma_default < l.gamma_min {
        return Err(invalid(
            "limits.gamma_default",
            format!(
                "must be >= limits.gamma_min ({}), got {}",
                l.gamma_min, l.gamma_default
            ),
        ));
    }
    positive("limits.insertion_step_m", l.insertion_step_m)?;
    if l.insertion_step_m > 0.005 {
        return Err(invalid(
            "limits.insertion_step_m",
            format!(
                "must be at most 0.005 m (5 mm) per key press, got {}",
                l.insertion_step_m
            ),
        ));
    }
    singularity(&l.singularity)?;
    for (i, v) in l.joint_move_speed.iter().enumerate() {
        positive(&format!("limits.joint_move_speed[{i}]"), *v)?;
    }
    positive("limits.mirror_divergence_m", l.mirror_divergence_m)?;
    collision(&l.collision)
}

/// `[limits.singularity]`: two condition numbers, in order.
fn singularity(s: &Singularity) -> Result<(), ConfigError> {
    // finite() refuses NaN, so `<=` is the exact negation of `>` here.
    if finite(
        "limits.singularity.decelerate_condition",
        s.decelerate_condition,
    )? <= 1.0
    {
        return Err(invalid(
            "limits.singularity.decelerate_condition",
            format!(
                "must be > 1 (a condition number), got {}",
                s.decelerate_condition
            ),
        ));
    }
    if finite("limits.singularity.halt_condition", s.halt_condition)? <= s.decelerate_condition {
        return Err(invalid(
            "limits.singularity.halt_condition",
            format!(
                "must be > limits.singularity.decelerate_condition ({}), got {}",
                s.decelerate_condition, s.halt_condition
            ),
        ));
    }
    Ok(())
}

/// `[limits.collision]`: the margin and the scaling distances.
fn collision(c: &CollisionLimits) -> Result<(), ConfigError> {
    non_negative("limits.collision.margin_m", c.margin_m)?;
    non_negative("limits.collision.stop_distance_m", c.stop_distance_m)?;
    if finite("limits.collision.slow_distance_m", c.slow_distance_m)? <= c.stop_distance_m {
        return Err(invalid(
            "limits.collision.slow_distance_m",
            format!(
                "must be > limits.collision.stop_distance_m ({}), got {}",
                c.stop_distance_m, c.slow_distance_m
            ),
        ));
    }
    positive("limits.collision.rate_per_m", c.rate_per_m)?;
    Ok(())
}

/// `[devices]`: the spacenavd options, the buttons, HID ids and the key map.
fn devices(d: &Devices) -> Result<(), ConfigError> {
    let sn = &d.spacenav;
    spacenav(sn)?;
    for (key, b) in [
        ("devices.spacenav.gamma_down_button", sn.gamma_down_button),
        ("devices.spacenav.gamma_up_button", sn.gamma_up_button),
        ("devices.deadman.button", d.deadman.button),
    ] {
        if b >= 32 {
            return Err(invalid(
                key,
                format!("must be a button number 0..31, got {b}"),
            ));
        }
    }
    if sn.gamma_down_button == sn.gamma_up_button {
        return Err(invalid(
            "devices.spacenav.gamma_up_button",
            format!(
                "must differ from devices.spacenav.gamma_down_button ({})",
                sn.gamma_down_button
            ),
        ));
    }
    if d.deadman.source == DeadmanKind::Button
        && (d.deadman.button == sn.gamma_down_button || d.deadman.button == sn.gamma_up_button)
    {
        return Err(invalid(
            "devices.deadman.button",
            format!("button {} is already a gamma button", d.deadman.button),
        ));
    }
    if (d.hid.vendor_id == 0) != (d.hid.product_id == 0) {
        return Err(invalid(
            "devices.hid.product_id",
            "set both devices.hid.vendor_id and devices.hid.product_id, or neither",
        ));
    }
    KeyMap::from_bindings(&d.keyboard.map)
        .map_err(|e| invalid("devices.keyboard.map", e.to_string()))?;
    positive("devices.keyboard.hold_s", d.keyboard.hold_s)?;
    Ok(())
}

/// `[devices.spacenav]`: socket, timeout and the axis shaping.
fn spacenav(sn: &Spacenav) -> Result<(), ConfigError> {
    if sn.socket.as_os_str().is_empty() {
        return Err(invalid("devices.spacenav.socket", "must not be empty"));
    }
    if sn.timeout_ms == 0 {
        return Err(invalid("devices.spacenav.timeout_ms", "must be > 0, got 0"));
    }
    positive("devices.spacenav.full_scale", sn.full_scale)?;
    let dz = finite("devices.spacenav.deadzone", sn.deadzone)?;
    if !(0.0..1.0).contains(&dz) {
        return Err(invalid(
            "devices.spacenav.deadzone",
            format!("must be in [0, 1), got {dz}"),
        ));
    }
    for (i, v) in sn.scale.iter().enumerate() {
        let key = format!("devices.spacenav.scale[{i}]");
        if finite(&key, *v)? < 0.0 {
            return Err(invalid(&key, format!("must be >= 0, got {v}")));
        }
    }
    for (i, v) in sn.sign.iter().enumerate() {
        if *v != 1.0 && *v != -1.0 {
            return Err(invalid(
                &format!("devices.spacenav.sign[{i}]"),
                format!("must be 1 or -1, got {v}"),
            ));
        }
    }
    positive("devices.spacenav.stuck_timeout_s", sn.stuck_timeout_s)?;
    Ok(())
}

/// `[link]`: address, key and the durations, in order.
fn link(k: &Link) -> Result<(), ConfigError> {
    if k.address.trim().is_empty() {
        return Err(invalid("link.address", "must not be empty"));
    }
    if k.port == 0 {
        return Err(invalid("link.port", "must be 1..65535, got 0"));
    }
    if !k.key.is_empty() && !k.key_file.is_empty() {
        return Err(invalid(
            "link.key",
            "set link.key or link.key_file, not both",
        ));
    }
    if !k.key.is_empty()
        && (k.key.len() < 32
            || !k.key.len().is_multiple_of(2)
            || !k.key.bytes().all(|b| b.is_ascii_hexdigit()))
    {
        return Err(invalid(
            "link.key",
            format!(
                "must be an even number (>= 32) of hex digits, got {} characters",
                k.key.len()
            ),
        ));
    }
    if k.heartbeat_ms == 0 {
        return Err(invalid("link.heartbeat_ms", "must be > 0, got 0"));
    }
    if k.timeout_ms <= k.heartbeat_ms {
        return Err(invalid(
            "link.timeout_ms",
            format!(
                "must be > link.heartbeat_ms ({}), got {}",
                k.heartbeat_ms, k.timeout_ms
            ),
        ));
    }
    if k.reconnect_initial_ms == 0 {
        return Err(invalid("link.reconnect_initial_ms", "must be > 0, got 0"));
    }
    if k.reconnect_max_ms < k.reconnect_initial_ms {
        return Err(invalid(
            "link.reconnect_max_ms",
            format!(
                "must be >= link.reconnect_initial_ms ({}), got {}",
                k.reconnect_initial_ms, k.reconnect_max_ms
            ),
        ));
    }
    Ok(())
}

/// `[recording]`: the directory and the flush period.
fn recording(r: &Recording) -> Result<(), ConfigError> {
    if r.directory.as_os_str().is_empty() {
        return Err(invalid("recording.directory", "must not be empty"));
    }
    in_unit_interval("recording.flush_period_s", r.flush_period_s)?;
    Ok(())
}

impl super::types::Motion {
    /// Checks the `[motion]` section.
    fn validate(&self) -> Result<(), ConfigError> {
        finite("motion.pivot_offset_m", self.pivot_offset_m)?;
        let q = &self.qp;
        positive("motion.qp.angular_length_m", q.angular_length_m)?;
        positive("motion.qp.insertion_weight", q.insertion_weight)?;
        positive("motion.qp.damping", q.damping)?;
        non_negative("motion.qp.safety_distance_m", q.safety_distance_m)?;
        if finite("motion.qp.influence_distance_m", q.influence_distance_m)? <= q.safety_distance_m
        {
            return Err(invalid(
                "motion.qp.influence_distance_m",
                format!(
                    "must be > motion.qp.safety_distance_m ({}), got {}",
                    q.safety_distance_m, q.influence_distance_m
                ),
            ));
        }
        positive("motion.qp.damper_speed_m_s", q.damper_speed_m_s)?;
        non_negative("motion.qp.clearance_gain_m_s", q.clearance_gain_m_s)?;
        non_negative("motion.qp.joint_limit_gain", q.joint_limit_gain)?;
        non_negative("motion.qp.manipulability_gain", q.manipulability_gain)?;
        for (i, v) in q.joint_speed_max.iter().enumerate() {
            positive(&format!("motion.qp.joint_speed_max[{i}]"), *v)?;
        }
        for (i, v) in q.joint_acceleration_max.iter().enumerate() {
            positive(&format!("motion.qp.joint_acceleration_max[{i}]"), *v)?;
        }
        for (i, v) in q.motor_speed_max_counts_s.iter().enumerate() {
            positive(&format!("motion.qp.motor_speed_max_counts_s[{i}]"), *v)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_config;

    fn invalid_key(overrides: &[&str]) -> (String, String) {
        let o: Vec<String> = overrides.iter().map(|s| s.to_string()).collect();
        match parse_config("", &o, "") {
            Err(ConfigError::Invalid { key, message }) => (key, message),
            other => panic!("{overrides:?}: expected an Invalid error, got {other:?}"),
        }
    }

    #[test]
    fn every_validation_error_names_its_key() {
        let cases: &[(&[&str], &str, &str)] = &[
            (
                &["limits.cartesian_speed_max_m_s=0"],
                "limits.cartesian_speed_max_m_s",
                "must be > 0, got 0",
            ),
            (
                &["limits.angular_speed_max_rad_s=-1"],
                "limits.angular_speed_max_rad_s",
                "must be > 0",
            ),
            (
                &["limits.collision.margin_m=-0.001"],
                "limits.collision.margin_m",
                "must be >= 0, got -0.001",
            ),
            (
                &["motion.qp.influence_distance_m=0.002"],
                "motion.qp.influence_distance_m",
                "must be > motion.qp.safety_distance_m (0.0025), got 0.002",
            ),
            (
                &["motion.qp.joint_acceleration_max=[0.5, 0.5, 5, 0, 5, 5]"],
                "motion.qp.joint_acceleration_max[3]",
                "must be > 0",
            ),
            (
                &["limits.collision.slow_distance_m=0.001"],
                "limits.collision.slow_distance_m",
                "must be > limits.collision.stop_distance_m (0.002), got 0.001",
            ),
            (
                &["limits.joint_move_speed=[0.01, 0.01, 0.1, 0, 0.1, 0.1, 0.01]"],
                "limits.joint_move_speed[3]",
                "must be > 0, got 0",
            ),
            (
                &["limits.mirror_divergence_m=0"],
                "limits.mirror_divergence_m",
                "must be > 0, got 0",
            ),
            (
                &["limits.gamma_min=0"],
                "limits.gamma_min",
                "must be in (0, 1], got 0",
            ),
            (
                &["limits.gamma_step=2"],
                "limits.gamma_step",
                "must be in (0, 1]",
            ),
            (
                &["limits.gamma_default=1.5"],
                "limits.gamma_default",
                "must be in (0, 1]",
            ),
            (
                &["limits.gamma_default=0.05"],
                "limits.gamma_default",
                "must be >= limits.gamma_min",
            ),
            (
                &["limits.insertion_step_m=0"],
                "limits.insertion_step_m",
                "must be > 0",
            ),
            (
                &["limits.insertion_step_m=0.01"],
                "limits.insertion_step_m",
                "at most 0.005",
            ),
            (
                &["limits.cartesian_speed_max_m_s=nan"],
                "limits.cartesian_speed_max_m_s",
                "finite",
            ),
            (
                &["limits.singularity.decelerate_condition=1"],
                "limits.singularity.decelerate_condition",
                "must be > 1",
            ),
            (
                &["limits.singularity.halt_condition=10"],
                "limits.singularity.halt_condition",
                "must be > limits.singularity.decelerate_condition (17)",
            ),
            (
                &["devices.spacenav.socket=\"\""],
                "devices.spacenav.socket",
                "must not be empty",
            ),
            (
                &["devices.spacenav.timeout_ms=0"],
                "devices.spacenav.timeout_ms",
                "must be > 0",
            ),
            (
                &["devices.spacenav.full_scale=0"],
                "devices.spacenav.full_scale",
                "must be > 0",
            ),
            (
                &["devices.spacenav.deadzone=1.5"],
                "devices.spacenav.deadzone",
                "must be in [0, 1), got 1.5",
            ),
            (
                &["devices.spacenav.deadzone=-0.1"],
                "devices.spacenav.deadzone",
                "must be in [0, 1)",
            ),
            (
                &["devices.spacenav.scale=[1, 1, 1, 1, -2, 1]"],
                "devices.spacenav.scale[4]",
                "must be >= 0, got -2",
            ),
            (
                &["devices.spacenav.sign=[1, 1, 0.5, 1, 1, 1]"],
                "devices.spacenav.sign[2]",
                "must be 1 or -1, got 0.5",
            ),
            (
                &["devices.spacenav.stuck_timeout_s=0"],
                "devices.spacenav.stuck_timeout_s",
                "must be > 0",
            ),
            (
                &["devices.spacenav.gamma_down_button=40"],
                "devices.spacenav.gamma_down_button",
                "0..31",
            ),
            (
                &["devices.spacenav.gamma_up_button=32"],
                "devices.spacenav.gamma_up_button",
                "0..31",
            ),
            (
                &["devices.deadman.button=99"],
                "devices.deadman.button",
                "0..31",
            ),
            (
                &["devices.spacenav.gamma_up_button=0"],
                "devices.spacenav.gamma_up_button",
                "must differ",
            ),
            (
                &["devices.deadman.source=button", "devices.deadman.button=1"],
                "devices.deadman.button",
                "already a gamma button",
            ),
            (
                &["devices.hid.vendor_id=1133"],
                "devices.hid.product_id",
                "set both",
            ),
            (
                &["devices.keyboard.map.arm=[\"space\"]"],
                "devices.keyboard.map",
                "reserved for stop",
            ),
            (
                &["devices.keyboard.map.jump=[\"j\"]"],
                "devices.keyboard.map",
                "unknown action",
            ),
            (
                &["devices.keyboard.map.arm=[\"i\"]"],
                "devices.keyboard.map",
                "bound to both",
            ),
            (
                &["devices.keyboard.hold_s=0"],
                "devices.keyboard.hold_s",
                "must be > 0",
            ),
            (&["link.address=\" \""], "link.address", "must not be empty"),
            (&["link.port=0"], "link.port", "1..65535"),
            (
                &[
                    "link.key=00112233445566778899aabbccddeeff",
                    "link.key_file=k.hex",
                ],
                "link.key",
                "not both",
            ),
            (&["link.key=abc"], "link.key", "hex digits"),
            (
                &["link.key=zz112233445566778899aabbccddeeff"],
                "link.key",
                "hex digits",
            ),
            (&["link.heartbeat_ms=0"], "link.heartbeat_ms", "must be > 0"),
            (
                &["link.timeout_ms=50"],
                "link.timeout_ms",
                "must be > link.heartbeat_ms (50)",
            ),
            (
                &["link.reconnect_initial_ms=0"],
                "link.reconnect_initial_ms",
                "must be > 0",
            ),
            (
                &["link.reconnect_max_ms=10"],
                "link.reconnect_max_ms",
                "must be >= link.reconnect_initial_ms",
            ),
            (
                &["recording.directory=\"\""],
                "recording.directory",
                "must not be empty",
            ),
            (
                &["recording.flush_period_s=2"],
                "recording.flush_period_s",
                "must be in (0, 1], got 2",
            ),
            (
                &["recording.flush_period_s=0"],
                "recording.flush_period_s",
                "must be in (0, 1]",
            ),
            (&["dicom.address=\"localhost\""], "dicom.address", "IP:PORT"),
            (
                &["dicom.ae_title=\"A_TITLE_LONGER_THAN_16\""],
                "dicom.ae_title",
                "1-16 printable",
            ),
            (
                &["dicom.allowed_calling=[\"BAD\\\\TITLE\"]"],
                "dicom.allowed_calling",
                "backslash",
            ),
            (
                &["dicom.directory=\"\""],
                "dicom.directory",
                "must not be empty",
            ),
        ];
        for (ov, key, msg) in cases {
            let (k, m) = invalid_key(ov);
            assert_eq!(&k, key, "{ov:?}");
            assert!(m.contains(msg), "{ov:?}: {m:?} should contain {msg:?}");
        }
        // A valid key passes.
        parse_config(
            "",
            &["link.key=00112233445566778899aabbccddeeff".into()],
            "",
        )
        .expect("valid key");
    }

    #[test]
    fn robot_model_errors_are_reported_under_robot() {
        let mut cfg = Config::default();
        cfg.robot.joints[2].lower = 4.0;
        let e = parse_config(&cfg.to_toml(), &[], "").expect_err("reversed limits");
        match e {
            ConfigError::Invalid { key, message } => {
                assert_eq!(key, "robot");
                assert!(message.contains("q3"), "{message}");
            }
            other => panic!("{other:?}"),
        }
        let mut cfg = Config::default();
        cfg.robot.mixing[0][3] = 1.0;
        assert!(parse_config(&cfg.to_toml(), &[], "").is_err());
    }
}
