//! The host's one TOML configuration file.
//!
//! Sections: `robot` (the kinematic model, `kinematics::ModelParams`), `limits`,
//! `devices`, `link`, `recording`, `scene` (the collision crate's scene, whose patient
//! may be a CT scan: `ct`) and `registration` (robot-to-CT). Every key is optional and
//! defaults to the values printed by [`default_toml`] (`ctbot config`); unknown keys are
//! errors.
//!
//! Loading goes: defaults (as a TOML table) <- the file, merged table by table (a value,
//! including an array such as `robot.joints` or a key list of `devices.keyboard.map`,
//! replaces the default value; the keyboard map therefore keeps the default bindings of
//! the actions the file does not mention) <- `key.path=value` overrides (CLI flags) ->
//! typed [`Config`] -> [`Config::validate`]. Validation errors name the key path, e.g.
//! `devices.spacenav.deadzone: must be in [0, 1), got 1.5`.
//!
//! One file per concern: `types` (the sections and their defaults), `validate` (the
//! range checks), `parse` (merging, overrides, key checks, loading) and `default_toml`
//! (the commented default file), `motion` (the loop law's tuning resolved); everything is re-exported here.

mod ct;
mod default_toml;
mod motion;
mod parse;
mod types;
mod validate;

pub use ct::{CT_KIND, CtScan, RegistrationSection, SceneSection};
pub use default_toml::default_toml;
pub use motion::{MotionSettings, motion_settings};
pub use parse::{apply_override, load_config, merge, parse_config};
pub use types::*;

/// Why a configuration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read: {message}")]
    Read {
        /// File path.
        path: String,
        /// OS error text.
        message: String,
    },
    /// The TOML does not parse or does not match the expected shape.
    #[error("{origin}{message}")]
    Parse {
        /// `"FILE: "` or empty.
        origin: String,
        /// The parser's message (names the line and the key).
        message: String,
    },
    /// A value is out of range; names the key path.
    #[error("{key}: {message}")]
    Invalid {
        /// Dotted key path, e.g. `devices.spacenav.deadzone`.
        key: String,
        /// What is wrong, with the value.
        message: String,
    },
    /// A `key.path=value` override is malformed.
    #[error("override {text:?}: {message}")]
    Override {
        /// The override as given.
        text: String,
        /// What is wrong.
        message: String,
    },
}

fn invalid(key: &str, message: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        key: key.to_string(),
        message: message.into(),
    }
}
