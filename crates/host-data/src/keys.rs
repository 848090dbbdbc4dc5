//! The host's key names and key map: [`KeySpec`] names a key (`"i"`, `"+"`, `"up"`,
//! `"space"`, `"ctrl+c"`...), [`KeyMap`] maps keys to [`KeyAction`]s from the
//! configuration. Stop is always available: Esc, Space and Ctrl-C are stop keys whatever
//! the map says, and mapping them to anything else is refused.

use crate::input::KeyAction;
use std::collections::BTreeMap;
use std::fmt;

/// A key without modifiers other than Ctrl.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum KeyName {
    /// A printable character (lower case for letters).
    Char(char),
    /// Escape.
    Esc,
    /// Enter / Return.
    Enter,
    /// Tab.
    Tab,
    /// Backspace.
    Backspace,
    /// Arrow up.
    Up,
    /// Arrow down.
    Down,
    /// Arrow left.
    Left,
    /// Arrow right.
    Right,
    /// Page up.
    PageUp,
    /// Page down.
    PageDown,
    /// Home.
    Home,
    /// End.
    End,
    /// Function key F1..F12.
    F(u8),
}

/// A key with its Ctrl modifier.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct KeySpec {
    /// The key.
    pub key: KeyName,
    /// Ctrl held.
    pub ctrl: bool,
}

impl KeySpec {
    /// A plain key.
    pub const fn plain(key: KeyName) -> Self {
        Self { key, ctrl: false }
    }

    /// Parses a key name: a single character, or one of `esc enter tab backspace space up
    /// down left right pageup pagedown home end f1..f12`, optionally prefixed `ctrl+`.
    /// Case-insensitive for names and letters.
    pub fn parse(s: &str) -> Result<KeySpec, String> {
        let t = s.trim();
        let lower = t.to_ascii_lowercase();
        let (ctrl, rest) = match lower.strip_prefix("ctrl+") {
            Some(r) if !r.is_empty() => (true, r.to_string()),
            _ => (false, lower.clone()),
        };
        let mut chars = rest.chars();
        let key = match (chars.next(), chars.next()) {
            (Some(c), None) => KeyName::Char(c),
            _ => match rest.as_str() {
                "esc" | "escape" => KeyName::Esc,
                "enter" | "return" => KeyName::Enter,
                "tab" => KeyName::Tab,
                "backspace" => KeyName::Backspace,
                "space" => KeyName::Char(' '),
                "up" => KeyName::Up,
                "down" => KeyName::Down,
                "left" => KeyName::Left,
                "right" => KeyName::Right,
                "pageup" => KeyName::PageUp,
                "pagedown" => KeyName::PageDown,
                "home" => KeyName::Home,
                "end" => KeyName::End,
                f if f.starts_with('f') => match f[1..].parse::<u8>() {
                    Ok(n @ 1..=12) => KeyName::F(n),
                    _ => return Err(format!("unknown key name {t:?}")),
                },
                _ => return Err(format!("unknown key name {t:?}")),
            },
        };
        Ok(KeySpec { key, ctrl })
    }
}

impl fmt::Display for KeySpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.ctrl {
            f.write_str("ctrl+")?;
        }
        match self.key {
            KeyName::Char(' ') => f.write_str("space"),
            KeyName::Char(c) => write!(f, "{c}"),
            KeyName::Esc => f.write_str("esc"),
            KeyName::Enter => f.write_str("enter"),
            KeyName::Tab => f.write_str("tab"),
            KeyName::Backspace => f.write_str("backspace"),
            KeyName::Up => f.write_str("up"),
            KeyName::Down => f.write_str("down"),
            KeyName::Left => f.write_str("left"),
            KeyName::Right => f.write_str("right"),
            KeyName::PageUp => f.write_str("pageup"),
            KeyName::PageDown => f.write_str("pagedown"),
            KeyName::Home => f.write_str("home"),
            KeyName::End => f.write_str("end"),
            KeyName::F(n) => write!(f, "f{n}"),
        }
    }
}

/// Keys that always mean stop.
pub const STOP_KEYS: [KeySpec; 3] = [
    KeySpec::plain(KeyName::Esc),
    KeySpec::plain(KeyName::Char(' ')),
    KeySpec {
        key: KeyName::Char('c'),
        ctrl: true,
    },
];

/// Why a key map was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyMapError {
    /// An action name that does not exist.
    #[error(
        "unknown action {0:?} (expected one of insert, retract, gamma_up, gamma_down, arm, disarm, stop, clutch, deadman)"
    )]
    UnknownAction(String),
    /// A key name that does not parse.
    #[error("{action}: {detail}")]
    BadKey {
        /// The action whose list holds the key.
        action: String,
        /// The parse error.
        detail: String,
    },
    /// One key bound to two actions.
    #[error("key {key} is bound to both {first} and {second}")]
    Conflict {
        /// The key.
        key: String,
        /// First action.
        first: KeyAction,
        /// Second action.
        second: KeyAction,
    },
    /// A stop key bound to another action.
    #[error("key {key} is reserved for stop and cannot be bound to {action}")]
    StopKeyRebound {
        /// The key.
        key: String,
        /// The action it was bound to.
        action: KeyAction,
    },
}

/// Key -> action map.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct KeyMap {
    map: BTreeMap<KeySpec, KeyAction>,
}

/// The default bindings, as written in the default configuration.
pub fn default_bindings() -> BTreeMap<String, Vec<String>> {
    let b: [(&str, &[&str]); 9] = [
        ("insert", &["i", "up"]),
        ("retract", &["r", "down"]),
        ("gamma_up", &["+", "="]),
        ("gamma_down", &["-"]),
        ("arm", &["a"]),
        ("disarm", &["d"]),
        ("stop", &["s"]),
        ("clutch", &["c"]),
        ("deadman", &["m"]),
    ];
    b.iter()
        .map(|(a, ks)| (a.to_string(), ks.iter().map(|k| k.to_string()).collect()))
        .collect()
}

impl KeyMap {
    /// Builds the map from `action -> [key names]` (the configuration's form). The stop
    /// keys are always added.
    pub fn from_bindings(bindings: &BTreeMap<String, Vec<String>>) -> Result<KeyMap, KeyMapError> {
        let mut map = BTreeMap::new();
        for k in STOP_KEYS {
            map.insert(k, KeyAction::Stop);
        }
        for (name, keys) in bindings {
            let action = KeyAction::from_name(name)
                .ok_or_else(|| KeyMapError::UnknownAction(name.clone()))?;
            for k in keys {
                let spec = KeySpec::parse(k).map_err(|detail| KeyMapError::BadKey {
                    action: name.clone(),
                    detail,
                })?;
                match map.get(&spec) {
                    Some(KeyAction::Stop)
                        if STOP_KEYS.contains(&spec) && action != KeyAction::Stop =>
                    {
                        return Err(KeyMapError::StopKeyRebound {
                            key: spec.to_string(),
                            action,
                        });
                    }
                    Some(&first) if first != action => {
                        return Err(KeyMapError::Conflict {
                            key: spec.to_string(),
                            first,
                            second: action,
                        });
                    }
                    _ => {
                        map.insert(spec, action);
                    }
                }
            }
        }
        Ok(KeyMap { map })
    }

    /// The action of a key, if any. Letters match regardless of case (Shift is ignored).
    pub fn action(&self, key: &KeySpec) -> Option<KeyAction> {
        let norm = match key.key {
            KeyName::Char(c) => KeySpec {
                key: KeyName::Char(c.to_ascii_lowercase()),
                ctrl: key.ctrl,
            },
            _ => *key,
        };
        self.map.get(&norm).copied()
    }
}

impl Default for KeyMap {
    fn default() -> Self {
        match KeyMap::from_bindings(&default_bindings()) {
            Ok(m) => m,
            // The default bindings are checked by a unit test; fall back to stop keys only.
            Err(_) => KeyMap {
                map: STOP_KEYS.iter().map(|k| (*k, KeyAction::Stop)).collect(),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_and_display_key_names() {
        for s in [
            "i", "+", "up", "space", "esc", "ctrl+c", "f5", "pagedown", "enter",
        ] {
            let k = KeySpec::parse(s).expect(s);
            assert_eq!(k.to_string(), s);
        }
        assert_eq!(KeySpec::parse("I").map(|k| k.key), Ok(KeyName::Char('i')));
        assert!(KeySpec::parse("f13").is_err());
        assert!(KeySpec::parse("hyper").is_err());
    }

    #[test]
    fn default_map_is_valid_and_stop_always_present() {
        let m = KeyMap::from_bindings(&default_bindings()).expect("default bindings");
        assert_eq!(
            m.action(&KeySpec::parse("i").expect("i")),
            Some(KeyAction::Insert)
        );
        assert_eq!(
            m.action(&KeySpec::parse("I").expect("I")),
            Some(KeyAction::Insert)
        );
        for k in STOP_KEYS {
            assert_eq!(m.action(&k), Some(KeyAction::Stop));
        }
        // Even with an empty map.
        let empty = KeyMap::from_bindings(&BTreeMap::new()).expect("empty");
        assert_eq!(empty.action(&STOP_KEYS[0]), Some(KeyAction::Stop));
        assert_eq!(empty.action(&KeySpec::parse("i").expect("i")), None);
    }

    #[test]
    fn bad_maps_are_refused() {
        let mut b = BTreeMap::new();
        b.insert("fly".to_string(), vec!["f".to_string()]);
        assert_eq!(
            KeyMap::from_bindings(&b),
            Err(KeyMapError::UnknownAction("fly".into()))
        );

        let mut b = BTreeMap::new();
        b.insert("arm".to_string(), vec!["space".to_string()]);
        assert!(matches!(
            KeyMap::from_bindings(&b),
            Err(KeyMapError::StopKeyRebound {
                action: KeyAction::Arm,
                ..
            })
        ));

        let mut b = BTreeMap::new();
        b.insert("arm".to_string(), vec!["x".to_string()]);
        b.insert("disarm".to_string(), vec!["x".to_string()]);
        assert!(matches!(
            KeyMap::from_bindings(&b),
            Err(KeyMapError::Conflict { .. })
        ));

        let mut b = BTreeMap::new();
        b.insert("arm".to_string(), vec!["nope".to_string()]);
        assert!(matches!(
            KeyMap::from_bindings(&b),
            Err(KeyMapError::BadKey { .. })
        ));
    }
}
