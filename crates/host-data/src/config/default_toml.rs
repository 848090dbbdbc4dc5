//! The documented default configuration (`ctbot config`): the default values written
//! as TOML, each key and section with its comment.

use super::types::Config;

/// The comments of the printed default configuration, by key path (a section's comment
/// goes above its header). The values come from [`Config::default`] alone.
const COMMENTS: &[(&str, &str)] = &[
    (
        "",
        "ctbot host configuration (TOML). Every section and key is optional; the values\n\
         below are the defaults. Unknown keys are errors. Any key can be overridden on the\n\
         command line with --set key.path=value (e.g. --set devices.spacenav.deadzone=0.1).",
    ),
    ("limits", "Motion limits of the 400 Hz loop."),
    (
        "limits.cartesian_speed_max_m_s",
        "Cartesian speed limit of frame 6 (m/s).",
    ),
    (
        "limits.angular_speed_max_rad_s",
        "Angular speed limit of frame 6 (rad/s).",
    ),
    (
        "limits.gamma_default",
        "gamma scales the input as in the paper: p += gamma * v, R = euler2mat(gamma * r) * R.\n\
         It starts at gamma_default and steps by gamma_step within [gamma_min, 1] with the two\n\
         side buttons of the SpaceMouse (or the gamma keys).",
    ),
    ("limits.gamma_step", "Gamma change per button or key press."),
    ("limits.gamma_min", "Smallest gamma, > 0."),
    (
        "limits.insertion_step_m",
        "Needle insertion / retraction per key press (m): 0.1 mm as in the paper.",
    ),
    (
        "limits.joint_move_speed",
        "Per-joint speed of joint-space moves (pre-positioning) [q1..q7]: m/s for the\n\
         prismatic joints, rad/s for the revolute ones.",
    ),
    (
        "limits.mirror_divergence_m",
        "Mirror mode: a tip divergence between command and measurement above this (m) is\n\
         reported.",
    ),
    (
        "limits.singularity",
        "Jacobian condition number: slow down above decelerate_condition, stop motion towards\n\
         the singularity at halt_condition (moving away is always allowed). MoveIt Servo: 17/30.",
    ),
    ("limits.singularity.decelerate_condition", ""),
    ("limits.singularity.halt_condition", ""),
    (
        "limits.collision",
        "The collision gate never commands a configuration closer than margin_m (m) to the\n\
         bore, table, patient or the robot itself. Below slow_distance_m of clearance, motion\n\
         toward the obstacle is scaled by 1 - exp(-rate_per_m (d - stop_distance_m)): zero at\n\
         stop_distance_m (moving away is always allowed).",
    ),
    ("limits.collision.margin_m", ""),
    ("limits.collision.slow_distance_m", ""),
    ("limits.collision.stop_distance_m", ""),
    ("limits.collision.rate_per_m", ""),
    (
        "motion",
        "The loop's step (see docs/TELEOP.md, \"The QP step\").",
    ),
    (
        "motion.solver",
        "\"qp\" (the default): the constrained QP with collision dampers; a push into an obstacle\n\
         slides along it, and the binding constraint is reported. \"dls\": damped least squares\n\
         toward the frame-6 target with singularity and collision scaling of the whole step (the\n\
         paper's loop; docs/TELEOP.md).",
    ),
    (
        "motion.frame",
        "Frame of the device's twist: \"base\" (robot base, about frame 6), \"tool\" (needle tip\n\
         axes, about the tip) or \"patient\" (the CT's axes through the [registration] rotation\n\
         (base <- LPS) when one is configured, else the scene frame).",
    ),
    (
        "motion.pivot",
        "Pivot mode (virtual RCM): the needle line keeps passing through the point\n\
         pivot_offset_m ahead of the tip, fixed when the loop is armed.",
    ),
    ("motion.pivot_offset_m", ""),
    (
        "motion.qp",
        "The QP: minimise |W (T qdot - u)|^2 + damping |qdot - qdot_sec|^2 under the joint,\n\
         damper and insertion-lock constraints; no scale of the whole twist: what the constraints\n\
         allow of the command is executed, so a push into an obstacle slides along it.",
    ),
    (
        "motion.qp.task",
        "\"needle\": tip position and axis (5-D, roll free); \"frame6\": the frame-6 pose (6-D).",
    ),
    (
        "motion.qp.backend",
        "\"active_set\": the dense dual active-set solver (exact, warm-started); \"clarabel\": the\n\
         interior-point reference.",
    ),
    (
        "motion.qp.angular_length_m",
        "Length (m/rad) weighing the angular task rows against the linear ones.",
    ),
    (
        "motion.qp.insertion_weight",
        "Weight of the insertion row (q7 follows the key steps) against the linear rows.",
    ),
    (
        "motion.qp.damping",
        "Damping of the joint velocities against the tracking ((m/s)^2 per (rad/s)^2).",
    ),
    (
        "motion.qp.safety_distance_m",
        "Velocity dampers: for every pair nearer than influence_distance_m the approach speed is\n\
         at most damper_speed_m_s (d - safety_distance_m) / (influence_distance_m - safety_distance_m).",
    ),
    ("motion.qp.influence_distance_m", ""),
    ("motion.qp.damper_speed_m_s", ""),
    (
        "motion.qp.clearance_gain_m_s",
        "Null space: escape speed from a pair at the safety distance (m/s).",
    ),
    (
        "motion.qp.joint_limit_gain",
        "Null space: speed toward mid-range at a joint limit (fraction of the joint's speed limit).",
    ),
    (
        "motion.qp.manipulability_gain",
        "Null space: rate of increase of ln |det J6| asked for (1/s).",
    ),
    (
        "motion.qp.joint_speed_max",
        "Joint speed limits [q1..q7]: m/s for the prismatic joints, rad/s for the revolute ones.",
    ),
    (
        "motion.qp.joint_acceleration_max",
        "Acceleration limits [q1..q6] (m/s^2, rad/s^2); q7 moves by the insertion key steps.",
    ),
    (
        "motion.qp.motor_speed_max_counts_s",
        "Speed limits of the seven motors (counts/s) through the mixing: the board's velocity\n\
         limits (a faster command is refused by the board's step limit).",
    ),
    ("devices", "Input devices and input safety."),
    (
        "devices.input",
        "Default input: \"spacenav\" (spacenavd socket), \"hid\" (direct USB HID) or \"keyboard\".",
    ),
    (
        "devices.spacenav",
        "The 6-DoF device through spacenavd (the shaping also applies to direct HID).",
    ),
    ("devices.spacenav.socket", "spacenavd's UNIX socket."),
    (
        "devices.spacenav.negotiate",
        "Negotiate protocol 1 (device name, axes, buttons).",
    ),
    (
        "devices.spacenav.timeout_ms",
        "Timeout of the negotiation and of each request (ms).",
    ),
    (
        "devices.spacenav.full_scale",
        "Raw value of a full deflection; readings are raw / full_scale (about [-1, 1]).",
    ),
    (
        "devices.spacenav.deadzone",
        "Deadzone in normalised units, [0, 1).",
    ),
    (
        "devices.spacenav.scale",
        "Full-deflection rate per axis [x, y, z, rx, ry, rz] in m/s and rad/s.",
    ),
    ("devices.spacenav.sign", "Sign per axis (1 or -1)."),
    (
        "devices.spacenav.stuck_timeout_s",
        "spacenavd sends events only when the reading changes: no event means \"unchanged\". An\n\
         axis outside the deadzone that keeps exactly one value longer than this (s) is treated\n\
         as stuck and stops motion until the device is centred and re-armed.",
    ),
    (
        "devices.spacenav.gamma_down_button",
        "The side button that steps gamma down.",
    ),
    (
        "devices.spacenav.gamma_up_button",
        "The side button that steps gamma up.",
    ),
    (
        "devices.hid",
        "USB ids of the device to open directly; 0/0 = the first known 3Dconnexion device.",
    ),
    ("devices.hid.vendor_id", ""),
    ("devices.hid.product_id", ""),
    ("devices.keyboard", "The terminal keyboard."),
    (
        "devices.keyboard.hold_s",
        "A held key counts as released after hold_s without a key repeat (terminals do not\n\
         report releases); keep it above the terminal's repeat delay.",
    ),
    (
        "devices.keyboard.map",
        "Action = [key names]. Names: a character, or esc enter tab backspace space up down left\n\
         right pageup pagedown home end f1..f12, optionally \"ctrl+\". Esc, Space and Ctrl-C\n\
         always mean stop and cannot be bound to anything else.",
    ),
    (
        "devices.deadman",
        "Motion passes only while the deadman is held: \"key\" (the deadman key), \"button\" (a\n\
         device button, `button`), or \"none\" (scripted input and simulation only).",
    ),
    ("devices.deadman.source", ""),
    ("devices.deadman.button", ""),
    ("link", "The board daemon."),
    ("link.address", "Host name or IP address of the board."),
    ("link.port", "TCP port."),
    (
        "link.key_file",
        "Shared authentication key: a file holding hex, or the hex itself (not both).",
    ),
    ("link.key", ""),
    ("link.heartbeat_ms", "Heartbeat period (ms)."),
    (
        "link.timeout_ms",
        "The link counts as lost after this long without traffic (ms); > heartbeat_ms.",
    ),
    (
        "link.reconnect_initial_ms",
        "Reconnect backoff (ms): starts here and doubles up to reconnect_max_ms.",
    ),
    ("link.reconnect_max_ms", ""),
    (
        "recording",
        "Every session is recorded to an MCAP file in `directory`. Chunks are flushed at least\n\
         every flush_period_s seconds (in (0, 1]) so that a crash loses at most that much.",
    ),
    ("recording.enabled", ""),
    ("recording.directory", ""),
    ("recording.flush_period_s", ""),
    ("recording.compression", "\"zstd\", \"lz4\" or \"none\"."),
    (
        "dicom",
        "The DICOM storage node a `ctbot teleop` session runs (when enabled) for the scanner's\n\
         series: C-ECHO and C-STORE of CT images; each series is written owner-only under\n\
         directory/<SeriesInstanceUID>/ and announced when its association is released.",
    ),
    ("dicom.enabled", ""),
    (
        "dicom.address",
        "IP:PORT to listen on (11112 is DICOM's registered port).",
    ),
    (
        "dicom.ae_title",
        "The node's AE title: the scanner's called AE title.",
    ),
    (
        "dicom.allowed_calling",
        "Calling AE titles allowed to send; empty: any.",
    ),
    ("dicom.directory", ""),
    (
        "robot",
        "The robot model: modified-DH rows (Craig), joint kinds and limits (m, rad), the fixed\n\
         tool row, the actuator-to-joint mixing matrix q = M m (rows = joints, lower-triangular)\n\
         and the drives. Default: the paper's Tables I and II. Arrays replace the default whole.",
    ),
    (
        "scene",
        "The collision scene (bore, table, patient, robot geometry and base pose in the bore\n\
         frame); see docs/COLLISION.md for every key.",
    ),
];

fn comment(out: &mut String, path: &str) {
    if let Some((_, c)) = COMMENTS.iter().find(|(p, _)| *p == path) {
        for line in c.lines().filter(|l| !l.is_empty()) {
            out.push_str("# ");
            out.push_str(line.trim_start());
            out.push('\n');
        }
    }
}

fn is_table_array(v: &toml::Value) -> bool {
    matches!(v, toml::Value::Array(a) if !a.is_empty() && a.iter().all(toml::Value::is_table))
}

/// A value as TOML; an array of arrays (a matrix) is written a row per line.
fn value_text(v: &toml::Value) -> String {
    match v {
        toml::Value::Array(rows) if !rows.is_empty() && rows.iter().all(toml::Value::is_array) => {
            let mut s = String::from("[\n");
            for r in rows {
                s.push_str("    ");
                s.push_str(&r.to_string());
                s.push_str(",\n");
            }
            s.push(']');
            s
        }
        other => other.to_string(),
    }
}

/// Writes the keys of `t` (at `path`), then its sub-tables and arrays of tables.
fn emit_table(out: &mut String, path: &str, t: &toml::Table) {
    let key = |k: &str| {
        if path.is_empty() {
            k.to_string()
        } else {
            format!("{path}.{k}")
        }
    };
    for (k, v) in t {
        if v.is_table() || is_table_array(v) {
            continue;
        }
        comment(out, &key(k));
        out.push_str(&format!("{k} = {}\n", value_text(v)));
    }
    for (k, v) in t {
        let p = key(k);
        match v {
            toml::Value::Table(sub) => {
                out.push('\n');
                comment(out, &p);
                out.push_str(&format!("[{p}]\n"));
                emit_table(out, &p, sub);
            }
            toml::Value::Array(items) if is_table_array(v) => {
                if !path.is_empty() {
                    comment(out, &p);
                }
                for item in items {
                    if let toml::Value::Table(sub) = item {
                        out.push_str(&format!("\n[[{p}]]\n"));
                        emit_table(out, &p, sub);
                    }
                }
            }
            _ => {}
        }
    }
}

/// The documented default configuration (what `ctbot config` prints): every value from
/// [`Config::default`], commented from one table of key paths. Parsing it gives
/// [`Config::default`].
pub fn default_toml() -> String {
    let table = toml::Table::try_from(Config::default()).unwrap_or_default();
    let mut out = String::new();
    comment(&mut out, "");
    emit_table(&mut out, "", &table);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_config;

    #[test]
    fn default_toml_parses_to_default() {
        let text = default_toml();
        let cfg = parse_config(&text, &[], "default: ").expect("default TOML parses");
        assert_eq!(cfg, Config::default());
        assert!(text.contains("# ctbot host configuration"));
    }

    fn key_paths(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let p = format!("{prefix}{k}");
            if let toml::Value::Table(sub) = v {
                key_paths(&format!("{p}."), sub, out);
            }
            out.push(p);
        }
    }

    #[test]
    fn every_host_key_is_documented_and_every_comment_has_its_key() {
        let table = toml::Table::try_from(Config::default()).expect("table");
        let mut paths = Vec::new();
        key_paths("", &table, &mut paths);
        for p in &paths {
            let host = ["limits", "motion", "devices", "link", "recording"]
                .iter()
                .any(|s| p == s || p.starts_with(&format!("{s}.")));
            if host && !p.starts_with("devices.keyboard.map.") {
                assert!(
                    COMMENTS.iter().any(|(c, _)| c == p),
                    "{p} has no comment in COMMENTS"
                );
            }
        }
        for (c, _) in COMMENTS {
            assert!(
                c.is_empty() || paths.contains(&c.to_string()),
                "stale comment {c}"
            );
        }
    }

    #[test]
    fn printed_matrices_have_a_row_per_line() {
        let text = default_toml();
        let start = text.find("mixing = [\n").expect("mixing is multi-line");
        let rows: Vec<&str> = text[start..].lines().skip(1).take(7).collect();
        for (i, r) in rows.iter().enumerate() {
            let r = r.trim().trim_end_matches(',');
            let v: Vec<f64> = r
                .trim_matches(|c| c == '[' || c == ']')
                .split(',')
                .map(|x| x.trim().parse().expect("number"))
                .collect();
            assert_eq!(v.len(), 7, "row {i}: {r}");
            assert_eq!(v[i], Config::default().robot.mixing[i][i]);
        }
    }
}
