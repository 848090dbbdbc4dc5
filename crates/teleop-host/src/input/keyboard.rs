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

pub use host_data::keys::*;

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
