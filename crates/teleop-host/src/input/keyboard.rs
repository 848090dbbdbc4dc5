//! The terminal keyboard (raw mode, crossterm) as a source of command keys.
//!
//! The mapping is pure and tested without a terminal: [`KeySpec`] names a key
//! (`"i"`, `"+"`, `"up"`, `"space"`, `"ctrl+c"`...), [`KeyMap`] maps keys to
//! [`KeyAction`]s from the configuration, and [`KeyMapper`] turns key presses into
//! [`InputEvent`]s. Stop is always available: Esc, Space and Ctrl-C are stop keys whatever
//! the map says, and mapping them to anything else is refused.
//!
//! Held keys: most terminals report only presses and auto-repeats, never releases. For the
//! held action (`deadman`) the mapper emits `KeyDown` on the first press and `KeyUp` when no
//! repeat came for `hold_s` seconds (set it above the terminal's repeat delay, ~0.5 s), or
//! when the terminal does report the release (kitty keyboard protocol).

use super::{InputError, InputEvent, InputReading, InputSource, KeyAction};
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

/// What the terminal said about a key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KeyKind {
    /// First press.
    Press,
    /// Auto-repeat while held.
    Repeat,
    /// Release (only with terminals that report it).
    Release,
}

/// Turns key presses into events; tracks held actions. Pure (time is passed in).
#[derive(Clone, Debug)]
pub struct KeyMapper {
    map: KeyMap,
    hold_s: f64,
    /// Held actions and the time of their last press/repeat.
    held: BTreeMap<KeyAction, f64>,
}

/// Actions that are held (KeyUp matters) rather than momentary.
pub fn is_held_action(a: KeyAction) -> bool {
    a == KeyAction::Deadman
}

impl KeyMapper {
    /// A mapper with a key map and the hold timeout (s) for synthesising releases.
    pub fn new(map: KeyMap, hold_s: f64) -> Self {
        Self {
            map,
            hold_s,
            held: BTreeMap::new(),
        }
    }

    /// One key from the terminal at time `now`.
    pub fn on_key(&mut self, key: KeySpec, kind: KeyKind, now: f64, out: &mut Vec<InputEvent>) {
        let Some(action) = self.map.action(&key) else {
            return;
        };
        if is_held_action(action) {
            match kind {
                KeyKind::Press | KeyKind::Repeat => {
                    if self.held.insert(action, now).is_none() {
                        out.push(InputEvent::KeyDown(action));
                    }
                }
                KeyKind::Release => {
                    if self.held.remove(&action).is_some() {
                        out.push(InputEvent::KeyUp(action));
                    }
                }
            }
        } else if kind == KeyKind::Press || (kind == KeyKind::Repeat && action != KeyAction::Clutch)
        {
            // Repeats step insertion and gamma like presses; a held clutch key toggles once.
            out.push(InputEvent::KeyDown(action));
        }
    }

    /// Releases held actions whose key has not repeated for `hold_s`.
    pub fn tick(&mut self, now: f64, out: &mut Vec<InputEvent>) {
        let hold = self.hold_s;
        let expired: Vec<KeyAction> = self
            .held
            .iter()
            .filter(|(_, t)| now - **t > hold)
            .map(|(a, _)| *a)
            .collect();
        for a in expired {
            self.held.remove(&a);
            out.push(InputEvent::KeyUp(a));
        }
    }
}

/// Converts a crossterm key event to a [`KeySpec`] and [`KeyKind`]; `None` for keys this
/// host does not use.
pub fn from_crossterm(ev: &crossterm::event::KeyEvent) -> Option<(KeySpec, KeyKind)> {
    use crossterm::event::{KeyCode, KeyEventKind, KeyModifiers};
    let key = match ev.code {
        KeyCode::Char(c) => KeyName::Char(c.to_ascii_lowercase()),
        KeyCode::Esc => KeyName::Esc,
        KeyCode::Enter => KeyName::Enter,
        KeyCode::Tab => KeyName::Tab,
        KeyCode::Backspace => KeyName::Backspace,
        KeyCode::Up => KeyName::Up,
        KeyCode::Down => KeyName::Down,
        KeyCode::Left => KeyName::Left,
        KeyCode::Right => KeyName::Right,
        KeyCode::PageUp => KeyName::PageUp,
        KeyCode::PageDown => KeyName::PageDown,
        KeyCode::Home => KeyName::Home,
        KeyCode::End => KeyName::End,
        KeyCode::F(n) => KeyName::F(n),
        _ => return None,
    };
    let kind = match ev.kind {
        KeyEventKind::Press => KeyKind::Press,
        KeyEventKind::Repeat => KeyKind::Repeat,
        KeyEventKind::Release => KeyKind::Release,
    };
    Some((
        KeySpec {
            key,
            ctrl: ev.modifiers.contains(KeyModifiers::CONTROL),
        },
        kind,
    ))
}

/// The terminal keyboard in raw mode; an [`InputSource`] with no axes. Raw mode is left
/// when the source is dropped.
#[derive(Debug)]
pub struct KeyboardSource {
    mapper: KeyMapper,
    reading: InputReading,
    /// Time of the last key press; presses of the same key within one poll are separate
    /// events.
    last_press: Option<f64>,
}

impl KeyboardSource {
    /// Enters raw mode on the terminal.
    pub fn open(map: KeyMap, hold_s: f64) -> Result<Self, InputError> {
        crossterm::terminal::enable_raw_mode().map_err(|source| InputError::Open {
            what: "terminal (raw mode)".into(),
            source,
        })?;
        Ok(Self {
            mapper: KeyMapper::new(map, hold_s),
            reading: InputReading::default(),
            last_press: None,
        })
    }

    /// Time of the last key seen.
    pub fn last_key_time(&self) -> Option<f64> {
        self.last_press
    }
}

impl Drop for KeyboardSource {
    fn drop(&mut self) {
        // Leaving raw mode can only fail if the terminal is gone; nothing to do then.
        let _ = crossterm::terminal::disable_raw_mode();
    }
}

impl InputSource for KeyboardSource {
    fn name(&self) -> &str {
        "keyboard"
    }

    fn poll(&mut self, now: f64, events: &mut Vec<InputEvent>) -> Result<InputReading, InputError> {
        use crossterm::event::{Event, poll, read};
        let io = |source| InputError::Io {
            what: "terminal".into(),
            source,
        };
        while poll(std::time::Duration::ZERO).map_err(io)? {
            if let Event::Key(k) = read().map_err(io)?
                && let Some((spec, kind)) = from_crossterm(&k)
            {
                self.last_press = Some(now);
                self.mapper.on_key(spec, kind, now, events);
            }
        }
        self.mapper.tick(now, events);
        Ok(self.reading)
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

    #[test]
    fn mapper_emits_steps_and_synthesises_deadman_release() {
        let mut m = KeyMapper::new(KeyMap::default(), 0.6);
        let mut out = Vec::new();
        let i = KeySpec::parse("i").expect("i");
        m.on_key(i, KeyKind::Press, 0.0, &mut out);
        m.on_key(i, KeyKind::Repeat, 0.5, &mut out);
        assert_eq!(out, vec![InputEvent::KeyDown(KeyAction::Insert); 2]);
        out.clear();

        let dm = KeySpec::parse("m").expect("m");
        m.on_key(dm, KeyKind::Press, 1.0, &mut out);
        m.on_key(dm, KeyKind::Press, 1.5, &mut out); // terminal repeat as press
        m.tick(2.0, &mut out);
        assert_eq!(out, vec![InputEvent::KeyDown(KeyAction::Deadman)]);
        m.tick(2.2, &mut out);
        assert_eq!(
            out,
            vec![
                InputEvent::KeyDown(KeyAction::Deadman),
                InputEvent::KeyUp(KeyAction::Deadman)
            ]
        );
        out.clear();
        // Real release reported by the terminal.
        m.on_key(dm, KeyKind::Press, 3.0, &mut out);
        m.on_key(dm, KeyKind::Release, 3.1, &mut out);
        assert_eq!(
            out,
            vec![
                InputEvent::KeyDown(KeyAction::Deadman),
                InputEvent::KeyUp(KeyAction::Deadman)
            ]
        );
        out.clear();
        // Unmapped keys do nothing; stop keys always stop.
        m.on_key(
            KeySpec::parse("z").expect("z"),
            KeyKind::Press,
            4.0,
            &mut out,
        );
        assert!(out.is_empty());
        m.on_key(
            KeySpec::parse("ctrl+c").expect("ctrl+c"),
            KeyKind::Press,
            4.0,
            &mut out,
        );
        assert_eq!(out, vec![InputEvent::KeyDown(KeyAction::Stop)]);
    }

    #[test]
    fn crossterm_conversion() {
        use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
        let ev = KeyEvent::new(KeyCode::Char('C'), KeyModifiers::CONTROL);
        let (spec, kind) = from_crossterm(&ev).expect("mapped");
        assert_eq!(spec, STOP_KEYS[2]);
        assert_eq!(kind, KeyKind::Press);
        assert!(from_crossterm(&KeyEvent::new(KeyCode::Insert, KeyModifiers::NONE)).is_none());
    }
}
