//! Scripted input: a text file of timed device readings and key events, its player (an
//! [`InputSource`]) and a recorder that writes live input in the same format.
//!
//! # Format (version 1)
//!
//! One event per line: `T KIND VALUES...`, where `T` is seconds from the start of the
//! script (finite, >= 0, never decreasing). `#` starts a comment; blank lines are ignored.
//!
//! | kind | values | meaning |
//! |---|---|---|
//! | `motion` | `x y z rx ry rz [period_ms]` | new axis values, normalised (full deflection = 1) |
//! | `press` | `N` | device button N (0-based) pressed |
//! | `release` | `N` | device button N released |
//! | `key` | `ACTION` | command key down (`insert retract gamma_up gamma_down arm disarm stop clutch deadman`) |
//! | `keyup` | `ACTION` | command key up (matters for `deadman`) |
//! | `disconnect` | `REASON...` | the device went away (rest of the line is the reason) |
//! | `end` | | end of the script (optional; nothing may follow) |
//!
//! Example:
//! ```text
//! # ctbot input script v1
//! 0.0   key deadman
//! 0.0   motion 0 0 0 0 0 0
//! 0.5   motion 0.3 0 0 0 0 0
//! 2.5   motion 0 0 0 0 0 0
//! 3.0   key insert
//! 3.0   keyup deadman
//! 4.0   end
//! ```
//!
//! Readings hold between events ("no event means unchanged"), exactly like spacenavd.

use super::{
    InputError, InputEvent, InputReading, InputSource, KeyAction, N_AXES, TimedEvent, apply_event,
};
use std::io::Write;
use std::path::Path;

/// First line the recorder writes.
pub const HEADER: &str = "# ctbot input script v1: T_SECONDS KIND VALUES... (see docs/TELEOP.md)";

/// A parse error naming the 1-based line.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{origin}line {line}: {message}")]
pub struct ScriptError {
    /// `"FILE: "` or empty.
    pub origin: String,
    /// 1-based line number (0 when the file could not be read).
    pub line: usize,
    /// What is wrong.
    pub message: String,
}

/// A parsed script.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Script {
    /// Events in time order.
    pub events: Vec<TimedEvent>,
    /// Time of the `end` line, if any.
    pub end: Option<f64>,
}

impl Script {
    /// Duration: the `end` time, else the time of the last event.
    pub fn duration(&self) -> f64 {
        self.end
            .or_else(|| self.events.last().map(|e| e.t))
            .unwrap_or(0.0)
    }
}

fn parse_f64(tok: &str, what: &str) -> Result<f64, String> {
    let v: f64 = tok
        .parse()
        .map_err(|_| format!("{what}: expected a number, got {tok:?}"))?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(format!("{what}: must be finite, got {tok}"))
    }
}

fn parse_line(kind: &str, vals: &[&str], rest: &str) -> Result<InputEvent, String> {
    let want = |n: std::ops::RangeInclusive<usize>| {
        if n.contains(&vals.len()) {
            Ok(())
        } else if n.start() == n.end() {
            Err(format!(
                "{kind}: expected {} value(s), got {}",
                n.start(),
                vals.len()
            ))
        } else {
            Err(format!(
                "{kind}: expected {} to {} values, got {}",
                n.start(),
                n.end(),
                vals.len()
            ))
        }
    };
    match kind {
        "motion" => {
            want(N_AXES..=N_AXES + 1)?;
            let mut axes = [0.0; N_AXES];
            for (i, a) in axes.iter_mut().enumerate() {
                *a = parse_f64(vals[i], super::AXIS_NAMES[i])?;
            }
            let period_ms = match vals.get(N_AXES) {
                Some(p) => Some(p.parse::<u32>().map_err(|_| {
                    format!("period_ms: expected a non-negative integer, got {p:?}")
                })?),
                None => None,
            };
            Ok(InputEvent::Motion { axes, period_ms })
        }
        "press" | "release" => {
            want(1..=1)?;
            let n: u8 = vals[0].parse().ok().filter(|n| *n < 32).ok_or_else(|| {
                format!("{kind}: button must be an integer 0..31, got {:?}", vals[0])
            })?;
            Ok(if kind == "press" {
                InputEvent::ButtonPress(n)
            } else {
                InputEvent::ButtonRelease(n)
            })
        }
        "key" | "keyup" => {
            want(1..=1)?;
            let a = KeyAction::from_name(vals[0]).ok_or_else(|| {
                format!(
                    "{kind}: unknown action {:?} (expected insert, retract, gamma_up, gamma_down, arm, disarm, stop, clutch or deadman)",
                    vals[0]
                )
            })?;
            Ok(if kind == "key" {
                InputEvent::KeyDown(a)
            } else {
                InputEvent::KeyUp(a)
            })
        }
        "disconnect" => Ok(InputEvent::Disconnected {
            reason: if rest.is_empty() {
                "scripted disconnect".into()
            } else {
                rest.to_string()
            },
        }),
        other => Err(format!(
            "unknown kind {other:?} (expected motion, press, release, key, keyup, disconnect or end)"
        )),
    }
}

/// Parses a script. Errors name the line.
pub fn parse_script(text: &str) -> Result<Script, ScriptError> {
    let mut script = Script::default();
    let mut last_t = 0.0f64;
    for (idx, raw) in text.lines().enumerate() {
        let line_no = idx + 1;
        let err = |message: String| ScriptError {
            origin: String::new(),
            line: line_no,
            message,
        };
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        if let Some(end) = script.end {
            return Err(err(format!("nothing may follow `end` (at t = {end})")));
        }
        let mut toks = line.split_whitespace();
        let t_tok = toks.next().unwrap_or("");
        let t = parse_f64(t_tok, "time").map_err(err)?;
        if t < 0.0 {
            return Err(err(format!("time must be >= 0, got {t}")));
        }
        if t < last_t {
            return Err(err(format!(
                "time {t} is before the previous line's time {last_t}"
            )));
        }
        last_t = t;
        let kind = toks
            .next()
            .ok_or_else(|| err("missing kind after the time".into()))?;
        let vals: Vec<&str> = toks.collect();
        if kind == "end" {
            if !vals.is_empty() {
                return Err(err("end: takes no values".into()));
            }
            script.end = Some(t);
            continue;
        }
        let rest = vals.join(" ");
        let event = parse_line(kind, &vals, &rest).map_err(err)?;
        script.events.push(TimedEvent { t, event });
    }
    Ok(script)
}

/// Reads and parses a script file; errors name the file and line.
pub fn load_script(path: &Path) -> Result<Script, ScriptError> {
    let origin = format!("{}: ", path.display());
    let text = std::fs::read_to_string(path).map_err(|e| ScriptError {
        origin: origin.clone(),
        line: 0,
        message: format!("cannot read: {e}"),
    })?;
    parse_script(&text).map_err(|mut e| {
        e.origin = origin;
        e
    })
}

/// Formats one event as a script line.
pub fn format_event(t: f64, ev: &InputEvent) -> String {
    match ev {
        InputEvent::Motion { axes, period_ms } => {
            let mut s = format!("{t} motion");
            for a in axes {
                s.push_str(&format!(" {a}"));
            }
            if let Some(p) = period_ms {
                s.push_str(&format!(" {p}"));
            }
            s
        }
        InputEvent::ButtonPress(n) => format!("{t} press {n}"),
        InputEvent::ButtonRelease(n) => format!("{t} release {n}"),
        InputEvent::KeyDown(a) => format!("{t} key {a}"),
        InputEvent::KeyUp(a) => format!("{t} keyup {a}"),
        InputEvent::Disconnected { reason } => {
            let clean: String = reason
                .chars()
                .map(|c| if c == '#' || c.is_control() { ' ' } else { c })
                .collect();
            let clean = clean.split_whitespace().collect::<Vec<_>>().join(" ");
            format!("{t} disconnect {clean}")
        }
    }
}

/// Plays a script as an [`InputSource`]: the first `poll` is time 0 of the script; every
/// later poll delivers the events whose time has come.
#[derive(Clone, Debug)]
pub struct ScriptPlayer {
    script: Script,
    next: usize,
    start: Option<f64>,
    reading: InputReading,
}

impl ScriptPlayer {
    /// A player at the start of `script`.
    pub fn new(script: Script) -> Self {
        Self {
            script,
            next: 0,
            start: None,
            reading: InputReading::default(),
        }
    }

    /// Delivers the events with script time `<= t` (seconds from the script start) not
    /// delivered yet, and returns the reading at `t`. For replays that drive time
    /// themselves.
    pub fn advance_to(&mut self, t: f64, events: &mut Vec<InputEvent>) -> InputReading {
        while let Some(te) = self.script.events.get(self.next) {
            if te.t > t {
                break;
            }
            apply_event(&mut self.reading, &te.event, te.t);
            events.push(te.event.clone());
            self.next += 1;
        }
        self.reading
    }

    /// Whether every event was delivered and the end time (if any) has passed.
    pub fn finished(&self, t: f64) -> bool {
        self.next >= self.script.events.len() && t >= self.script.duration()
    }

    /// The script.
    pub fn script(&self) -> &Script {
        &self.script
    }
}

impl InputSource for ScriptPlayer {
    fn name(&self) -> &str {
        "script"
    }

    fn poll(&mut self, now: f64, events: &mut Vec<InputEvent>) -> Result<InputReading, InputError> {
        let start = *self.start.get_or_insert(now);
        Ok(self.advance_to(now - start, events))
    }
}

/// Writes live input as a script (same format), times relative to `t0`.
#[derive(Debug)]
pub struct ScriptRecorder<W: Write> {
    out: W,
    t0: f64,
    last: f64,
}

impl<W: Write> ScriptRecorder<W> {
    /// Starts a recording at time `t0` (caller's clock); writes the header.
    pub fn new(mut out: W, t0: f64) -> std::io::Result<Self> {
        writeln!(out, "{HEADER}")?;
        Ok(Self { out, t0, last: 0.0 })
    }

    /// Records one event seen at `t` (caller's clock). Times are made non-decreasing.
    pub fn record(&mut self, t: f64, ev: &InputEvent) -> std::io::Result<()> {
        let rel = (t - self.t0).max(self.last);
        self.last = rel;
        writeln!(self.out, "{}", format_event(rel, ev))
    }

    /// Flushes the writer.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    /// Writes the `end` line at `t` and returns the writer.
    pub fn finish(mut self, t: f64) -> std::io::Result<W> {
        let rel = (t - self.t0).max(self.last);
        writeln!(self.out, "{rel} end")?;
        self.out.flush()?;
        Ok(self.out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_the_documented_example() {
        let s = parse_script(
            "# ctbot input script v1\n0.0 key deadman\n0.0 motion 0 0 0 0 0 0\n0.5 motion 0.3 0 0 0 0 0 # push\n\n3.0 key insert\n3.0 keyup deadman\n4.0 end\n",
        )
        .expect("parse");
        assert_eq!(s.events.len(), 5);
        assert_eq!(s.end, Some(4.0));
        assert_eq!(s.events[0].event, InputEvent::KeyDown(KeyAction::Deadman));
        assert_eq!(
            s.events[2].event,
            InputEvent::Motion {
                axes: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],
                period_ms: None
            }
        );
        assert_eq!(s.duration(), 4.0);
    }

    fn err_of(text: &str) -> ScriptError {
        parse_script(text).expect_err("should fail")
    }

    #[test]
    fn errors_name_the_line() {
        let e = err_of("0 motion 0 0 0\n");
        assert_eq!(e.line, 1);
        assert!(e.message.contains("expected 6 to 7 values, got 3"), "{e}");
        let e = err_of("# c\n0 press 0\n1 fly\n");
        assert_eq!(e.line, 3);
        assert!(e.message.contains("unknown kind \"fly\""), "{e}");
        let e = err_of("1 press 0\n0.5 release 0\n");
        assert_eq!(e.line, 2);
        assert!(e.message.contains("before the previous"), "{e}");
        assert_eq!(err_of("x press 0\n").line, 1);
        assert!(err_of("-1 press 0\n").message.contains(">= 0"));
        assert!(err_of("1 press 40\n").message.contains("0..31"));
        assert!(err_of("1 key jump\n").message.contains("unknown action"));
        assert!(
            err_of("1 motion 0 0 nan 0 0 0\n")
                .message
                .contains("z: must be finite")
        );
        assert!(
            err_of("1 motion 0 0 0 0 0 0 -3\n")
                .message
                .contains("period_ms")
        );
        assert!(
            err_of("1 end\n2 press 1\n")
                .message
                .contains("nothing may follow")
        );
        assert!(err_of("1 end now\n").message.contains("no values"));
        assert!(err_of("1\n").message.contains("missing kind"));
        let e = err_of("0 press 0\n1 press\n");
        assert_eq!(e.to_string(), "line 2: press: expected 1 value(s), got 0");
    }

    #[test]
    fn player_delivers_by_time_and_holds_readings() {
        let s = parse_script("0 motion 0.5 0 0 0 0 0\n1 press 1\n2 motion 0 0 0 0 0 0\n3 end\n")
            .expect("parse");
        let mut p = ScriptPlayer::new(s);
        let mut ev = Vec::new();
        let r = p.poll(100.0, &mut ev).expect("poll");
        assert_eq!(ev.len(), 1);
        assert_eq!(r.axes[0], 0.5);
        ev.clear();
        let r = p.poll(100.9, &mut ev).expect("poll");
        assert!(ev.is_empty());
        assert_eq!(r.axes[0], 0.5, "no event means unchanged");
        let r = p.poll(101.0, &mut ev).expect("poll");
        assert_eq!(ev, vec![InputEvent::ButtonPress(1)]);
        assert!(r.button(1));
        assert!(!p.finished(1.0));
        ev.clear();
        let r = p.poll(102.5, &mut ev).expect("poll");
        assert_eq!(r.axes[0], 0.0);
        assert!(!p.finished(2.5));
        assert!(p.finished(3.0));
    }
}
