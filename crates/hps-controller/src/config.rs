//! Daemon configuration: validated structs parsed from TOML (`hps-controller
//! print-default-config` prints the defaults with every field).

use crate::hal::LimitWiring;
use crate::mock::MockConfig;
use crate::{N_AXES, ParamError};
use kinematics::{JointVector, N_JOINTS, RobotModel, mixing};
use protocol::ParamId;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// Errors of configuration loading and validation.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// File.
        path: PathBuf,
        /// OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown fields.
    #[error("parsing config: {0}")]
    Parse(#[from] toml::de::Error),
    /// A value is out of its range.
    #[error("config: {0}")]
    Invalid(String),
    /// The pre-shared key is missing, malformed or too short.
    #[error("config: auth key: {0}")]
    Key(String),
}

/// Real-time scheduling policy (like libfranka's enforce / ignore).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum RtPolicy {
    /// SCHED_FIFO and mlockall must succeed, else the daemon refuses to start.
    Enforce,
    /// Try them; run without (and say so) when not permitted.
    BestEffort,
    /// Do not try (simulation on a shared machine, tests).
    Off,
}

/// What to do when the FPGA watchdog (or e-stop) zeroed the encoder counters.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CounterResetPolicy {
    /// Keep the last known positions (the motors were unpowered and braked, so they
    /// barely moved); homed flags are kept.
    Preserve,
    /// Keep the last known positions but clear the homed flags (re-home required).
    Unhome,
}

/// Environment variable that may hold the pre-shared key (hex) instead of a key file.
pub const KEY_ENV: &str = "HPS_CONTROLLER_KEY";

/// Network server.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ServerConfig {
    /// Listen address (loopback by default; the daemon never binds everywhere unless
    /// told to).
    pub bind: String,
    /// File holding the pre-shared key as hex (at least 32 bytes; mode 0600 or
    /// stricter). The environment variable `HPS_CONTROLLER_KEY` takes precedence.
    pub key_file: Option<PathBuf>,
    /// Most authenticated sessions (commander + observers) at once.
    pub max_clients: usize,
    /// Most connections in the handshake at once (their own pool: they never take a
    /// session slot).
    pub max_pending: usize,
    /// Most connections in the handshake from one address.
    pub max_pending_per_peer: usize,
    /// Most open sockets of any kind; beyond, connections are closed at accept.
    pub max_connections: usize,
    /// Highest status rate a client may ask for, Hz.
    pub max_status_rate_hz: u16,
    /// Time allowed for the handshake, ms (at most 500).
    pub handshake_timeout_ms: u64,
    /// The commander loses the lease after this many communication timeouts without a
    /// valid frame (and at once when the loop latches CommTimeout during its lease).
    pub lease_silence_factor: f64,
    /// Back-off after the first failed authentication from an address, ms; it doubles
    /// with each further failure.
    pub auth_backoff_base_ms: u64,
    /// Longest back-off, ms.
    pub auth_backoff_max_ms: u64,
    /// The host's address (an IP, e.g. `"10.0.0.2"`): its handshakes always find room in
    /// the handshake pool (the oldest handshake of another address is evicted, even one
    /// that sent its Hello), so a few keyless addresses holding half-open handshakes
    /// cannot lock the configured host out. None: no reservation.
    pub host_address: Option<String>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: "127.0.0.1:1125".into(),
            key_file: Some(PathBuf::from("/etc/ctbot/psk.hex")),
            max_clients: 8,
            max_pending: 4,
            max_pending_per_peer: 1,
            max_connections: 16,
            max_status_rate_hz: 1000,
            handshake_timeout_ms: 500,
            lease_silence_factor: 20.0,
            auth_backoff_base_ms: 200,
            auth_backoff_max_ms: 30_000,
            host_address: None,
        }
    }
}

/// Real-time loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RtConfig {
    /// Control period, us (1000 = 1 kHz).
    pub period_us: u32,
    /// Scheduling policy.
    pub policy: RtPolicy,
    /// SCHED_FIFO priority (1..99).
    pub priority: i32,
    /// Pin the loop thread to this CPU.
    pub cpu: Option<usize>,
    /// Consecutive overruns that latch a LoopOverrun fault.
    pub overrun_streak_limit: u32,
}

impl Default for RtConfig {
    fn default() -> Self {
        RtConfig {
            period_us: 1000,
            policy: RtPolicy::BestEffort,
            priority: 80,
            cpu: Some(1),
            overrun_streak_limit: 5,
        }
    }
}

/// One axis: controller gains, setpoint shaping, limits and homing. All positions in
/// motor encoder counts, duty in PWM counts (0..2047).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AxisConfig {
    /// Proportional gain, duty per count.
    pub kp: f64,
    /// Integral gain, duty per (count s).
    pub ki: f64,
    /// Derivative gain, duty per (count/s).
    pub kd: f64,
    /// Derivative low-pass time constant, s.
    pub derivative_filter_s: f64,
    /// Velocity feed-forward, duty per (count/s).
    pub kff: f64,
    /// Integrator clamp, duty.
    pub integrator_limit: f64,
    /// Largest duty magnitude, <= 2047.
    pub max_duty: f64,
    /// Setpoint velocity limit, counts/s.
    pub velocity_limit: f64,
    /// Setpoint acceleration limit, counts/s^2.
    pub acceleration_limit: f64,
    /// Lower soft limit, counts.
    pub soft_min: f64,
    /// Upper soft limit, counts.
    pub soft_max: f64,
    /// Tolerance beyond a soft limit before the SoftLimit fault, counts.
    pub soft_limit_margin: f64,
    /// Following-error limit, counts.
    pub following_error_limit: f64,
    /// Largest plausible change of the counter in one cycle, counts.
    pub encoder_jump_limit: f64,
    /// Over-current threshold of the filtered current, A.
    pub current_limit: f64,
    /// Consecutive cycles above the threshold that trip the fault.
    pub overcurrent_cycles: u32,
    /// ADC channel of this axis' current sense.
    pub adc_channel: u8,
    /// Homing direction towards the switch (+1 or -1).
    pub homing_direction: i8,
    /// Homing approach speed, counts/s.
    pub homing_speed: f64,
    /// Speed of backing off the switch until it releases, counts/s.
    pub homing_release_speed: f64,
    /// Speed of the final approach whose switch edge defines home, counts/s (the
    /// reference error is at most this speed times the period).
    pub homing_slow_speed: f64,
    /// Position assigned at the switch's activation edge, counts.
    pub home_position: f64,
}

/// Global control settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Axes in use (bit i = axis i); the others get zero PWM and no supervision.
    pub enabled_mask: u8,
    /// Hold position when no valid command or heartbeat arrived for this long, ms.
    pub comm_timeout_ms: f64,
    /// Then disable (CommTimeout fault) after this much longer, ms.
    pub comm_grace_ms: f64,
    /// Handling of an FPGA counter reset.
    pub on_counter_reset: CounterResetPolicy,
    /// Refuse setpoints for un-homed axes.
    pub require_homing: bool,
    /// A cycle that wakes up this late (ms) latches a Watchdog fault: the FPGA watchdog
    /// (15 ms) has fired, or is about to.
    pub stall_fault_ms: f64,
    /// Homing must finish within this time, s.
    pub homing_timeout_s: f64,
    /// ADC samples averaged at start-up for the current offsets.
    pub current_calibration_samples: u32,
    /// Amps per ADC count (INA169 1 V/A into 1 mV/LSB).
    pub amps_per_count: f64,
    /// Period of the host's setpoints, ms (the step limit: no motor may move further
    /// between two setpoints than its velocity limit times the time between them,
    /// clamped to 1..40 periods, times `step_margin`).
    pub setpoint_period_ms: f64,
    /// Margin of the step limit (late or bunched setpoints).
    pub step_margin: f64,
    /// SetParam may raise a gain (kp, ki, kd, kff, integrator limit) to at most this
    /// factor times its value in this file.
    pub gain_ceiling_factor: f64,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig {
            enabled_mask: 0x7F,
            comm_timeout_ms: 50.0,
            comm_grace_ms: 450.0,
            on_counter_reset: CounterResetPolicy::Preserve,
            require_homing: false,
            stall_fault_ms: 15.0,
            homing_timeout_s: 60.0,
            current_calibration_samples: 300,
            amps_per_count: 0.001,
            setpoint_period_ms: 2.5,
            step_margin: 4.0,
            gain_ceiling_factor: 4.0,
        }
    }
}

/// The whole configuration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Network server.
    pub server: ServerConfig,
    /// Real-time loop.
    pub rt: RtConfig,
    /// Control settings.
    pub control: ControlConfig,
    /// Limit switch wiring.
    pub limit_wiring: LimitWiring,
    /// The eight axes.
    pub axes: [AxisConfig; N_AXES],
    /// The simulated board (used with `--fpga mock`).
    pub mock: MockConfig,
}

/// Default per-motor soft limits (counts) from the model's joint limits: the interval
/// hull of `m = M^-1 q` over the box of joint limits, divided by each drive's radians
/// per count. Every joint position inside the box maps inside these motor limits (so
/// they never forbid a valid pose); for the decoupled stage axes they are exact, for
/// the cable-coupled arm axes they are the tightest per-motor box containing the
/// image (joint limits proper are the host's job).
pub fn soft_limits_from_model(model: &RobotModel) -> [(f64, f64); N_JOINTS] {
    let lo = model.lower_limits();
    let hi = model.upper_limits();
    let mut out = [(0.0, 0.0); N_JOINTS];
    for j in 0..N_JOINTS {
        let mut e = JointVector::zeros();
        e[j] = 1.0;
        let col = mixing::actuators_from_joints(model, &e);
        for (i, o) in out.iter_mut().enumerate() {
            let rpc = model.params().drives[i].rad_per_count();
            let (a, b) = (col[i] * lo[j] / rpc, col[i] * hi[j] / rpc);
            o.0 += a.min(b);
            o.1 += a.max(b);
        }
    }
    out
}

impl Default for Config {
    fn default() -> Self {
        let limits = soft_limits_from_model(&RobotModel::paper());
        let axis = |i: usize| {
            let (soft_min, soft_max) = if i < N_JOINTS {
                limits[i]
            } else {
                (-1.0e6, 1.0e6)
            };
            let (soft_min, soft_max) = (soft_min.round(), soft_max.round());
            AxisConfig {
                kp: 1.0,
                ki: 20.0,
                kd: 0.005,
                derivative_filter_s: 0.002,
                kff: 1.0 / 177.0,
                integrator_limit: 25.0,
                max_duty: 2047.0,
                velocity_limit: 250_000.0,
                acceleration_limit: 2_500_000.0,
                soft_min,
                soft_max,
                soft_limit_margin: 2_000.0,
                following_error_limit: 10_000.0,
                encoder_jump_limit: 2_000.0,
                current_limit: 2.5,
                overcurrent_cycles: 20,
                adc_channel: i as u8,
                homing_direction: 1,
                homing_speed: 200_000.0,
                homing_release_speed: 50_000.0,
                homing_slow_speed: 2_000.0,
                home_position: soft_max + 20_000.0,
            }
        };
        let axes: [AxisConfig; N_AXES] = core::array::from_fn(axis);
        let mock = MockConfig {
            switch_position: core::array::from_fn(|i| axes[i].home_position as i64),
            ..MockConfig::default()
        };
        Config {
            server: ServerConfig::default(),
            rt: RtConfig::default(),
            control: ControlConfig::default(),
            limit_wiring: LimitWiring::default(),
            axes,
            mock,
        }
    }
}

impl Config {
    /// Defaults for running the daemon in simulation on a desktop or a shared CI
    /// machine ([`crate::daemon::start_sim`]): no real-time scheduling, and the
    /// scheduling-dependent checks (a wake-up >= 15 ms late, overrun streaks) relaxed to
    /// 250 ms / off, since a non-RT host deschedules threads for tens of ms. Every other
    /// check (currents, following error, limits, communication timeout) is unchanged.
    pub fn simulation() -> Config {
        let mut c = Config::default();
        c.rt.policy = RtPolicy::Off;
        c.rt.overrun_streak_limit = 0;
        c.control.stall_fault_ms = 250.0;
        c.mock.watchdog_timeout_ms = 250.0;
        c
    }

    /// Parses and validates TOML; missing sections take their defaults.
    pub fn from_toml(s: &str) -> Result<Config, ConfigError> {
        let c: Config = toml::from_str(s)?;
        c.validate()?;
        Ok(c)
    }

    /// Reads, parses and validates a file.
    pub fn load(path: &std::path::Path) -> Result<Config, ConfigError> {
        let s = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.into(),
            source,
        })?;
        Self::from_toml(&s)
    }

    /// The default configuration as TOML.
    pub fn default_toml() -> String {
        toml::to_string_pretty(&Config::default()).unwrap_or_default()
    }

    /// Checks every value.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |m: String| Err(ConfigError::Invalid(m));
        if !(100..=100_000).contains(&self.rt.period_us) {
            return bad(format!(
                "rt.period_us {} not in 100..=100000",
                self.rt.period_us
            ));
        }
        if !(1..=99).contains(&self.rt.priority) {
            return bad(format!("rt.priority {} not in 1..=99", self.rt.priority));
        }
        let c = &self.control;
        if !(c.comm_timeout_ms > 0.0
            && c.comm_grace_ms >= 0.0
            && c.stall_fault_ms > 0.0
            && c.homing_timeout_s > 0.0
            && c.amps_per_count > 0.0)
        {
            return bad("control timeouts and amps_per_count must be positive".into());
        }
        if !(c.setpoint_period_ms > 0.0 && c.step_margin >= 1.0 && c.gain_ceiling_factor >= 1.0) {
            return bad(
                "control.setpoint_period_ms > 0, step_margin >= 1 and gain_ceiling_factor >= 1 required"
                    .into(),
            );
        }
        let sv = &self.server;
        if sv.max_clients == 0 || sv.max_pending == 0 || sv.max_pending_per_peer == 0 {
            return bad(
                "server.max_clients, max_pending and max_pending_per_peer must be >= 1".into(),
            );
        }
        if sv.max_connections < sv.max_clients + sv.max_pending {
            return bad(format!(
                "server.max_connections {} must be >= max_clients + max_pending ({})",
                sv.max_connections,
                sv.max_clients + sv.max_pending
            ));
        }
        if let Some(a) = &sv.host_address
            && a.parse::<std::net::IpAddr>().is_err()
        {
            return bad(format!(
                "server.host_address {a:?} is not an IP address (e.g. \"10.0.0.2\")"
            ));
        }
        if !(1..=500).contains(&sv.handshake_timeout_ms) {
            return bad(format!(
                "server.handshake_timeout_ms {} not in 1..=500",
                sv.handshake_timeout_ms
            ));
        }
        if !(sv.lease_silence_factor >= 1.0 && sv.lease_silence_factor.is_finite()) {
            return bad("server.lease_silence_factor must be >= 1".into());
        }
        if sv.auth_backoff_base_ms == 0 || sv.auth_backoff_max_ms < sv.auth_backoff_base_ms {
            return bad(
                "server.auth_backoff_base_ms must be >= 1 and <= auth_backoff_max_ms".into(),
            );
        }
        for (i, a) in self.axes.iter().enumerate() {
            for (id, v) in [
                (ParamId::Kp, a.kp),
                (ParamId::Ki, a.ki),
                (ParamId::Kd, a.kd),
                (ParamId::DerivativeFilter, a.derivative_filter_s),
                (ParamId::Kff, a.kff),
                (ParamId::IntegratorLimit, a.integrator_limit),
                (ParamId::MaxDuty, a.max_duty),
                (ParamId::VelocityLimit, a.velocity_limit),
                (ParamId::AccelerationLimit, a.acceleration_limit),
                (ParamId::FollowingErrorLimit, a.following_error_limit),
                (ParamId::CurrentLimit, a.current_limit),
            ] {
                if let Err(e) = check_axis_param(id, v) {
                    return bad(format!("axes[{i}]: {e}"));
                }
            }
            if !(a.soft_min.is_finite() && a.soft_max.is_finite() && a.soft_min < a.soft_max) {
                return bad(format!("axes[{i}]: soft_min must be < soft_max"));
            }
            if !(a.encoder_jump_limit > 0.0 && a.soft_limit_margin >= 0.0) {
                return bad(format!(
                    "axes[{i}]: encoder_jump_limit > 0 and soft_limit_margin >= 0 required"
                ));
            }
            if a.adc_channel as usize >= crate::hal::N_ADC
                || !(a.homing_direction == 1 || a.homing_direction == -1)
            {
                return bad(format!(
                    "axes[{i}]: adc_channel < 8 and homing_direction +-1 required"
                ));
            }
            if !(a.homing_speed > 0.0
                && a.homing_release_speed > 0.0
                && a.homing_slow_speed > 0.0
                && a.home_position.is_finite())
            {
                return bad(format!("axes[{i}]: homing speeds must be positive"));
            }
        }
        if self.limit_wiring.bit.iter().any(|&b| b > 7) {
            return bad("limit_wiring.bit must be 0..7".into());
        }
        Ok(())
    }

    /// The pre-shared key: from the environment variable [`KEY_ENV`] if set, else
    /// from `server.key_file` (refused if the group or others may read it). Never from
    /// the command line, where `/proc/PID/cmdline` would show it to every user.
    pub fn load_key(&self) -> Result<Vec<u8>, ConfigError> {
        if let Some(k) = protocol::auth::key_from_env(KEY_ENV) {
            return k.map_err(|e| ConfigError::Key(e.to_string()));
        }
        match &self.server.key_file {
            Some(p) => {
                protocol::auth::load_key_file(p).map_err(|e| ConfigError::Key(e.to_string()))
            }
            None => Err(ConfigError::Key(format!(
                "set server.key_file or the environment variable {KEY_ENV}"
            ))),
        }
    }
}

/// Range check of a per-axis parameter value (shared by the config and SetParam).
pub fn check_axis_param(id: ParamId, v: f64) -> Result<(), ParamError> {
    let ok = v.is_finite()
        && match id {
            ParamId::Kp | ParamId::Ki | ParamId::Kd | ParamId::Kff | ParamId::IntegratorLimit => {
                v >= 0.0
            }
            ParamId::DerivativeFilter => v > 0.0 && v < 1.0,
            ParamId::MaxDuty => v > 0.0 && v <= 2047.0,
            ParamId::VelocityLimit | ParamId::AccelerationLimit => v > 0.0,
            ParamId::FollowingErrorLimit | ParamId::CurrentLimit => v > 0.0,
            ParamId::SoftMin | ParamId::SoftMax => v.abs() <= protocol::MAX_SETPOINT_COUNTS,
            ParamId::CommTimeout => v > 0.0 && v <= 10.0,
            ParamId::CommGrace => (0.0..=60.0).contains(&v),
        };
    if ok {
        Ok(())
    } else {
        Err(ParamError { id, value: v })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_config_roundtrips_through_toml_and_validates() {
        let s = Config::default_toml();
        assert!(s.contains("[server]") && s.contains("[[axes]]"), "{s}");
        let c = Config::from_toml(&s).expect("parses");
        assert_eq!(c, Config::default());
        assert!(
            Config::from_toml("[server]\nbogus = 1\n").is_err(),
            "unknown fields are rejected"
        );
        assert!(Config::from_toml("[rt]\nperiod_us = 5\n").is_err());
    }

    #[test]
    fn model_soft_limits_cover_the_joint_box() {
        let l = soft_limits_from_model(&RobotModel::paper());
        // q1 = 5.73e-3 m1: 0.15 m -> 26.18 rad -> 26.18 * 958000 / 2 pi counts.
        let q1 = 0.15 / 5.73e-3 * 958_000.0 / (2.0 * std::f64::consts::PI);
        assert!((l[0].1 - q1).abs() < 1.0 && (l[0].0 + q1).abs() < 1.0);
        for (lo, hi) in l {
            assert!(lo < hi);
        }
        let dir = std::env::temp_dir().join(format!("hps-config-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("psk.hex");
        std::fs::write(&path, "0f".repeat(32)).expect("key");
        let mut k = Config::default();
        k.server.key_file = Some(path.clone());
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o640)).expect("chmod");
        let e = k.load_key().expect_err("group-readable key refused");
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        assert_eq!(k.load_key().expect("key").len(), 32);
        std::fs::write(&path, "0f".repeat(16)).expect("short key");
        assert!(matches!(k.load_key(), Err(ConfigError::Key(_))));
        let _ = std::fs::remove_dir_all(&dir);
        let mut slow = Config::default();
        slow.server.handshake_timeout_ms = 2000;
        assert!(
            slow.validate().is_err(),
            "handshake deadline above 500 ms refused"
        );
    }
}
