//! The resolved runtime settings of the host, built in one place from a validated
//! [`Config`] (the file layer).
//!
//! Two layers, as ripgrep's low-level and high-level arguments: [`crate::config`] holds what
//! the TOML file says (one source of defaults, unknown keys refused, validation naming the
//! key path); [`Settings::resolve`] turns it into the types the loop, the guard, the
//! devices, the link and the recorder take (durations, the robot model, the key map), so
//! no other module reads the file types or converts units.

use crate::config::{Config, ConfigError, DeadmanKind, motion_settings};
use crate::input::guard::{DeadmanSource, GuardConfig};
use crate::input::keyboard::KeyMap;
use crate::input::spacenav::SpacenavOptions;
use crate::link::LinkOptions;
use crate::recording::RecorderOptions;
use kinematics::{JointVector, RobotModel};
use std::time::Duration;
use teleop_core::teleop::TeleopParams;

/// The link's timing (address and key come from the command line or the key file).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LinkTiming {
    /// Heartbeat period.
    pub heartbeat: Duration,
    /// The link is lost after this long without traffic.
    pub timeout: Duration,
    /// First reconnect delay.
    pub reconnect_initial: Duration,
    /// Largest reconnect delay.
    pub reconnect_max: Duration,
    /// Board status rate asked for (Hz).
    pub status_rate_hz: u16,
}

/// Everything the host's jobs take from the configuration, resolved.
#[derive(Clone, Debug)]
pub struct Settings {
    /// The robot model.
    pub model: RobotModel,
    /// The loop law's tuning.
    pub teleop: TeleopParams,
    /// The input guard.
    pub guard: GuardConfig,
    /// The spacenavd client.
    pub spacenav: SpacenavOptions,
    /// The keyboard's key map.
    pub key_map: KeyMap,
    /// A held key counts as released after this long without a repeat (s).
    pub keyboard_hold_s: f64,
    /// The link's timing.
    pub link: LinkTiming,
    /// The recorder.
    pub recorder: RecorderOptions,
    /// The collision gate's margin (m).
    pub margin: f64,
    /// Mirror mode: reported tip divergence (m).
    pub divergence_threshold: f64,
    /// Speed of joint-space moves per joint (m/s, rad/s).
    pub joint_speed: JointVector,
}

impl Settings {
    /// Resolves a validated configuration.
    pub fn resolve(cfg: &Config) -> Result<Self, ConfigError> {
        let motion = motion_settings(cfg)?;
        let key_map =
            KeyMap::from_bindings(&cfg.devices.keyboard.map).map_err(|e| ConfigError::Invalid {
                key: "devices.keyboard.map".into(),
                message: e.to_string(),
            })?;
        let l = &cfg.limits;
        let sn = &cfg.devices.spacenav;
        let k = &cfg.link;
        Ok(Self {
            model: motion.model,
            teleop: motion.teleop,
            guard: GuardConfig {
                deadzone: sn.deadzone,
                scale: sn.scale,
                sign: sn.sign,
                deadman: match cfg.devices.deadman.source {
                    DeadmanKind::Key => DeadmanSource::Key,
                    DeadmanKind::Button => DeadmanSource::Button(cfg.devices.deadman.button),
                    DeadmanKind::None => DeadmanSource::None,
                },
                stuck_timeout_s: sn.stuck_timeout_s,
                gamma_default: l.gamma_default,
                gamma_step: l.gamma_step,
                gamma_min: l.gamma_min,
                gamma_down_button: Some(sn.gamma_down_button),
                gamma_up_button: Some(sn.gamma_up_button),
            },
            spacenav: SpacenavOptions {
                path: sn.socket.clone(),
                full_scale: sn.full_scale,
                timeout: Duration::from_millis(sn.timeout_ms),
                negotiate: sn.negotiate,
                client_name: "ctbot".into(),
            },
            key_map,
            keyboard_hold_s: cfg.devices.keyboard.hold_s,
            // Validation guarantees heartbeat > 0, timeout > heartbeat and
            // 0 < reconnect_initial <= reconnect_max: the values are taken as written.
            link: LinkTiming {
                heartbeat: Duration::from_millis(k.heartbeat_ms),
                timeout: Duration::from_millis(k.timeout_ms),
                reconnect_initial: Duration::from_millis(k.reconnect_initial_ms),
                reconnect_max: Duration::from_millis(k.reconnect_max_ms),
                status_rate_hz: 250,
            },
            recorder: RecorderOptions {
                flush_period_s: cfg.recording.flush_period_s,
                compression: cfg.recording.compression,
            },
            margin: motion.margin,
            divergence_threshold: l.mirror_divergence_m,
            joint_speed: JointVector::from_column_slice(&l.joint_move_speed),
        })
    }

    /// The link options for a board at `address` with the pre-shared `key`.
    pub fn link_options(&self, address: String, key: Vec<u8>) -> LinkOptions {
        let t = self.link;
        LinkOptions {
            address,
            key,
            heartbeat: t.heartbeat,
            timeout: t.timeout,
            reconnect_initial: t.reconnect_initial,
            reconnect_max: t.reconnect_max,
            status_rate_hz: t.status_rate_hz,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::parse_config;
    use crate::input::spacenav::DEFAULT_SOCKET;
    use std::path::PathBuf;

    #[test]
    fn defaults_resolve_to_the_runtime_defaults() {
        let s = Settings::resolve(&Config::default()).expect("defaults");
        assert_eq!(
            s.guard,
            GuardConfig::default(),
            "the guard's defaults are the file's defaults"
        );
        assert_eq!(s.guard.deadman, DeadmanSource::Key);
        assert_eq!(s.guard.gamma_up_button, Some(1));
        assert_eq!(s.spacenav.path, PathBuf::from(DEFAULT_SOCKET));
        assert_eq!(s.spacenav.timeout, Duration::from_millis(300));
        assert_eq!(
            s.teleop,
            TeleopParams {
                patient_rotation: s.teleop.patient_rotation,
                ..TeleopParams::default()
            },
            "the loop's defaults are the file's defaults"
        );
        // Without a registration the patient frame is the scene frame.
        let base = Config::default().scene.base.pose().expect("base");
        let r = base.rotation * s.teleop.patient_rotation;
        assert!((r.matrix() - nalgebra::Matrix3::identity()).abs().max() < 1e-12);
        assert_eq!(s.margin, 0.002);
        assert_eq!(s.joint_speed[2], 0.1);
    }

    #[test]
    fn the_configured_link_timeout_is_the_one_used() {
        let cfg = parse_config(
            "",
            &["link.timeout_ms=250".into(), "link.heartbeat_ms=20".into()],
            "",
        )
        .expect("config");
        let o = Settings::resolve(&cfg)
            .expect("settings")
            .link_options("127.0.0.1:1".into(), vec![0; 16]);
        assert_eq!(o.timeout, Duration::from_millis(250));
        assert_eq!(o.heartbeat, Duration::from_millis(20));
    }

    #[test]
    fn session_limits_come_from_the_file() {
        let cfg = parse_config(
            "[limits]\njoint_move_speed = [0.02, 0.02, 0.2, 0.2, 0.2, 0.2, 0.005]\n\
             mirror_divergence_m = 0.004\n[limits.collision]\nmargin_m = 0.003\n",
            &[],
            "",
        )
        .expect("config");
        let s = Settings::resolve(&cfg).expect("settings");
        assert_eq!(s.margin, 0.003);
        assert_eq!(s.divergence_threshold, 0.004);
        assert_eq!(s.joint_speed[6], 0.005);
    }

    /// With a `[registration]`, the patient frame is its rotation (base <- LPS).
    #[test]
    fn the_patient_frame_is_the_registration_rotation() {
        let cfg = parse_config(
            "[scene.patient]\nkind = \"ct\"\npath = \"chest.nrrd\"\n\
             [registration]\nrotation = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]\n\
             translation_m = [0.1, 0.0, 0.2]\nfre_mm = 0.3\npoints = 4\n",
            &[],
            "",
        )
        .expect("config");
        let s = Settings::resolve(&cfg).expect("settings");
        let want = nalgebra::Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        assert!((s.teleop.patient_rotation.matrix() - want).abs().max() < 1e-12);
    }
}
