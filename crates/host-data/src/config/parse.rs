//! Parsing: the defaults merged with the file, `key.path=value` overrides on top, the
//! robot model's key check, then the typed configuration, validated.

use super::ConfigError;
use super::invalid;
use super::types::Config;
use std::path::Path;

/// Sets `path = value` in `table`, creating intermediate tables. `value` is parsed as a TOML
/// value (`0.2`, `true`, `[1, -1, 1, 1, 1, 1]`, `"text"`); anything that does not parse
/// is taken as a string (so `devices.spacenav.socket=/tmp/s.sock` works unquoted).
pub fn apply_override(table: &mut toml::Table, text: &str) -> Result<(), ConfigError> {
    let err = |message: &str| ConfigError::Override {
        text: text.to_string(),
        message: message.to_string(),
    };
    let (path, raw) = text
        .split_once('=')
        .ok_or_else(|| err("expected key.path=value"))?;
    let path = path.trim();
    if path.is_empty() || path.split('.').any(|p| p.trim().is_empty()) {
        return Err(err("empty key in the path"));
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    let parts: Vec<&str> = path.split('.').map(str::trim).collect();
    let (last, parents) = parts.split_last().ok_or_else(|| err("empty key"))?;
    let mut cur = table;
    for (i, p) in parents.iter().enumerate() {
        let entry = cur
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(err(&format!("{} is not a table", parts[..=i].join("."))));
            }
        };
    }
    cur.insert(last.to_string(), value);
    Ok(())
}

const ROBOT_KEYS: [&str; 4] = ["joints", "tool", "mixing", "drives"];
const JOINT_KEYS: [&str; 4] = ["kind", "dh", "lower", "upper"];
const DH_KEYS: [&str; 4] = ["a", "alpha", "d", "theta"];
const DRIVE_KEYS: [&str; 2] = ["counts_per_motor_rev", "gear_ratio"];

fn check_keys(t: &toml::Table, allowed: &[&str], at: &str) -> Result<(), ConfigError> {
    for k in t.keys() {
        if !allowed.contains(&k.as_str()) {
            return Err(invalid(
                &format!("{at}.{k}"),
                format!("unknown key (expected one of {})", allowed.join(", ")),
            ));
        }
    }
    Ok(())
}

/// The kinematics crate's model types accept unknown keys; the host does not.
fn check_robot_keys(root: &toml::Table) -> Result<(), ConfigError> {
    let Some(robot) = root.get("robot") else {
        return Ok(());
    };
    let Some(robot) = robot.as_table() else {
        return Err(invalid("robot", "must be a table"));
    };
    check_keys(robot, &ROBOT_KEYS, "robot")?;
    let arrays = [("joints", &JOINT_KEYS[..]), ("drives", &DRIVE_KEYS[..])];
    for (name, keys) in arrays {
        if let Some(toml::Value::Array(items)) = robot.get(name) {
            for (i, item) in items.iter().enumerate() {
                if let Some(t) = item.as_table() {
                    let at = format!("robot.{name}[{i}]");
                    check_keys(t, keys, &at)?;
                    if let Some(toml::Value::Table(dh)) = t.get("dh") {
                        check_keys(dh, &DH_KEYS, &format!("{at}.dh"))?;
                    }
                }
            }
        }
    }
    if let Some(toml::Value::Table(tool)) = robot.get("tool") {
        check_keys(tool, &DH_KEYS, "robot.tool")?;
    }
    Ok(())
}

/// Merges `over` into `base`: tables merge key by key, every other value (arrays too)
/// replaces the base value, and so does a table that names another `kind` (a tagged
/// table such as `[scene.patient]` keeps none of the other kind's keys).
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o))
                if o.get("kind").is_none_or(|kind| b.get("kind") == Some(kind)) =>
            {
                merge(b, o)
            }
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Parses and validates a configuration from TOML text with `key.path=value` overrides
/// applied on top. `origin` prefixes parse errors (e.g. the file name).
pub fn parse_config(text: &str, overrides: &[String], origin: &str) -> Result<Config, ConfigError> {
    let user: toml::Table = text
        .parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    check_robot_keys(&user)?;
    let mut table: toml::Table =
        Config::default()
            .to_toml()
            .parse()
            .map_err(|e: toml::de::Error| ConfigError::Parse {
                origin: "defaults: ".to_string(),
                message: e.to_string(),
            })?;
    merge(&mut table, user);
    for o in overrides {
        apply_override(&mut table, o)?;
    }
    check_robot_keys(&table)?;
    let cfg: Config = table
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
    cfg.validate()?;
    Ok(cfg)
}

/// Loads a configuration file (or the defaults when `path` is `None`) with overrides.
pub fn load_config(path: Option<&Path>, overrides: &[String]) -> Result<Config, ConfigError> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| ConfigError::Read {
                path: p.display().to_string(),
                message: e.to_string(),
            })?;
            parse_config(&text, overrides, &format!("{}: ", p.display()))
        }
        None => parse_config("", overrides, ""),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::*;
    use std::path::PathBuf;

    #[test]
    fn round_trip_through_to_toml() {
        let mut cfg = Config::default();
        cfg.devices.spacenav.deadzone = 0.12;
        cfg.link.port = 9000;
        cfg.robot.joints[6].upper = 0.08;
        let back = parse_config(&cfg.to_toml(), &[], "").expect("round trip");
        assert_eq!(back, cfg);
    }

    #[test]
    fn empty_file_is_default() {
        assert_eq!(parse_config("", &[], "").expect("empty"), Config::default());
    }

    #[test]
    fn overrides_apply_and_parse_values() {
        let cfg = parse_config(
            "",
            &[
                "devices.spacenav.deadzone=0.2".into(),
                "devices.spacenav.socket=/tmp/x.sock".into(),
                "devices.spacenav.sign=[1, -1, -1, 1, 1, 1]".into(),
                "recording.enabled=false".into(),
                "devices.deadman.source=none".into(),
            ],
            "",
        )
        .expect("overrides");
        assert_eq!(cfg.devices.spacenav.deadzone, 0.2);
        assert_eq!(cfg.devices.spacenav.socket, PathBuf::from("/tmp/x.sock"));
        assert_eq!(cfg.devices.spacenav.sign[1], -1.0);
        assert!(!cfg.recording.enabled);
        assert_eq!(cfg.devices.deadman.source, DeadmanKind::None);
        let e = parse_config("", &["nokey".into()], "").expect_err("malformed");
        assert!(matches!(e, ConfigError::Override { .. }));
        let e = parse_config("", &["limits.gamma_min.x=1".into()], "").expect_err("not a table");
        assert!(
            e.to_string().contains("limits.gamma_min is not a table"),
            "{e}"
        );
        let e = parse_config("", &["=1".into()], "").expect_err("empty key");
        assert!(matches!(e, ConfigError::Override { .. }));
    }

    #[test]
    fn unknown_keys_are_errors() {
        let e = parse_config("[limits]\nspeed = 1\n", &[], "f.toml: ").expect_err("unknown");
        let s = e.to_string();
        assert!(s.starts_with("f.toml: "), "{s}");
        assert!(s.contains("unknown field `speed`"), "{s}");
        let e = parse_config("[bogus]\n", &[], "").expect_err("unknown section");
        assert!(e.to_string().contains("bogus"));
        let mut t: toml::Table = default_toml().parse().expect("toml");
        t["robot"]["joints"][0]["dh"]
            .as_table_mut()
            .expect("dh")
            .insert("offset".into(), toml::Value::Float(1.0));
        let e = parse_config(&toml::to_string(&t).expect("ser"), &[], "").expect_err("robot key");
        assert_eq!(
            e,
            ConfigError::Invalid {
                key: "robot.joints[0].dh.offset".into(),
                message: "unknown key (expected one of a, alpha, d, theta)".into()
            }
        );
        let e = parse_config("[robot]\ncolour = 1\n", &[], "").expect_err("robot key");
        assert!(
            e.to_string().starts_with("robot.colour: unknown key"),
            "{e}"
        );
        let e = parse_config("[devices]\ninput = \"mouse\"\n", &[], "").expect_err("enum");
        assert!(e.to_string().contains("mouse"), "{e}");
    }

    #[test]
    fn load_config_reports_missing_file() {
        let e = load_config(Some(Path::new("/nonexistent/ctbot.toml")), &[]).expect_err("missing");
        assert!(
            e.to_string()
                .starts_with("/nonexistent/ctbot.toml: cannot read"),
            "{e}"
        );
        assert_eq!(load_config(None, &[]).expect("defaults"), Config::default());
    }
}
