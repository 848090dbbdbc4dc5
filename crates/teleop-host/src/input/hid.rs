//! SpaceMouse over raw HID, for when no spacenavd runs.
//!
//! The report parser ([`HidParser`]) is a pure function of the report bytes (always built);
//! the device I/O ([`HidSource`], hidapi's hidraw backend) needs the `hid` cargo feature.
//!
//! Report formats (first byte is the report id, values are little-endian i16, about
//! +-350 at full deflection):
//! - Older devices (SpaceNavigator, SpaceExplorer, SpaceMouse Compact...): report 1 =
//!   translation `x y z` (7 bytes), report 2 = rotation `rx ry rz` (7 bytes).
//! - Newer devices (SpaceMouse Wireless, Pro Wireless, Universal Receiver): report 1 =
//!   all six axes `x y z rx ry rz` (13 bytes).
//! - Report 3 = buttons, a bitmask over the following bytes (bit n = button n).
//!
//! Report 1 is decoded by its length, so a device that switched format is still read
//! correctly. Values are kept in the device's own sign convention (what the Linux kernel's
//! evdev axes report, which spacenavd forwards); the configuration's per-axis signs apply
//! in the guard.

#[cfg(feature = "hid")]
use super::{InputError, InputReading, InputSource, apply_event};
use super::{InputEvent, N_AXES};

/// Report layout family of a device.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ReportFormat {
    /// Translation in report 1, rotation in report 2.
    Split,
    /// All six axes in report 1.
    Combined,
}

/// A supported device.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct HidDeviceSpec {
    /// USB vendor id.
    pub vendor: u16,
    /// USB product id.
    pub product: u16,
    /// Product name.
    pub name: &'static str,
    /// Report family.
    pub format: ReportFormat,
    /// Raw value of a full deflection.
    pub full_scale: f64,
}

/// Devices the HID source recognises (3Dconnexion's two vendor ids, 0x046d and 0x256f).
pub const KNOWN_DEVICES: &[HidDeviceSpec] = &[
    spec(0x046d, 0xc626, "SpaceNavigator", ReportFormat::Split),
    spec(0x046d, 0xc627, "SpaceExplorer", ReportFormat::Split),
    spec(
        0x046d,
        0xc628,
        "SpaceNavigator for Notebooks",
        ReportFormat::Split,
    ),
    spec(0x046d, 0xc62b, "SpaceMouse Pro", ReportFormat::Split),
    spec(
        0x256f,
        0xc62e,
        "SpaceMouse Wireless (cable)",
        ReportFormat::Combined,
    ),
    spec(
        0x256f,
        0xc62f,
        "SpaceMouse Wireless (receiver)",
        ReportFormat::Combined,
    ),
    spec(
        0x256f,
        0xc631,
        "SpaceMouse Pro Wireless (cable)",
        ReportFormat::Combined,
    ),
    spec(
        0x256f,
        0xc632,
        "SpaceMouse Pro Wireless (receiver)",
        ReportFormat::Combined,
    ),
    spec(0x256f, 0xc635, "SpaceMouse Compact", ReportFormat::Split),
    spec(
        0x256f,
        0xc652,
        "3Dconnexion Universal Receiver",
        ReportFormat::Combined,
    ),
];

const fn spec(
    vendor: u16,
    product: u16,
    name: &'static str,
    format: ReportFormat,
) -> HidDeviceSpec {
    HidDeviceSpec {
        vendor,
        product,
        name,
        format,
        full_scale: 350.0,
    }
}

/// Looks up a device by USB id.
pub fn find_device(vendor: u16, product: u16) -> Option<&'static HidDeviceSpec> {
    KNOWN_DEVICES
        .iter()
        .find(|d| d.vendor == vendor && d.product == product)
}

/// One decoded report.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HidReport {
    /// Report 1, short form: `x y z`.
    Translation([i16; 3]),
    /// Report 2: `rx ry rz`.
    Rotation([i16; 3]),
    /// Report 1, long form: `x y z rx ry rz`.
    Axes([i16; N_AXES]),
    /// Report 3: button bitmask.
    Buttons(u32),
    /// A report id this parser does not use (LEDs, battery...).
    Other(u8),
}

/// Why a report could not be decoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum HidParseError {
    /// Nothing to parse.
    #[error("empty HID report")]
    Empty,
    /// A report shorter than its id requires.
    #[error("HID report {id} too short: {len} bytes, need at least {need}")]
    TooShort {
        /// Report id.
        id: u8,
        /// Length received.
        len: usize,
        /// Length needed.
        need: usize,
    },
}

fn i16_at(b: &[u8], i: usize) -> i16 {
    i16::from_le_bytes([b[i], b[i + 1]])
}

/// Decodes one report (first byte = report id). Pure.
pub fn parse_report(bytes: &[u8]) -> Result<HidReport, HidParseError> {
    let (&id, _) = bytes.split_first().ok_or(HidParseError::Empty)?;
    let need = |n: usize| {
        if bytes.len() < n {
            Err(HidParseError::TooShort {
                id,
                len: bytes.len(),
                need: n,
            })
        } else {
            Ok(())
        }
    };
    match id {
        1 if bytes.len() >= 13 => Ok(HidReport::Axes([
            i16_at(bytes, 1),
            i16_at(bytes, 3),
            i16_at(bytes, 5),
            i16_at(bytes, 7),
            i16_at(bytes, 9),
            i16_at(bytes, 11),
        ])),
        1 => {
            need(7)?;
            Ok(HidReport::Translation([
                i16_at(bytes, 1),
                i16_at(bytes, 3),
                i16_at(bytes, 5),
            ]))
        }
        2 => {
            need(7)?;
            Ok(HidReport::Rotation([
                i16_at(bytes, 1),
                i16_at(bytes, 3),
                i16_at(bytes, 5),
            ]))
        }
        3 => {
            need(2)?;
            let mut mask = 0u32;
            for (i, b) in bytes[1..].iter().take(4).enumerate() {
                mask |= u32::from(*b) << (8 * i);
            }
            Ok(HidReport::Buttons(mask))
        }
        other => Ok(HidReport::Other(other)),
    }
}

/// Keeps the device state across reports and turns reports into [`InputEvent`]s.
#[derive(Clone, Debug, PartialEq)]
pub struct HidParser {
    full_scale: f64,
    raw: [i16; N_AXES],
    buttons: u32,
}

impl HidParser {
    /// A parser for a device whose full deflection reads `full_scale`.
    pub fn new(full_scale: f64) -> Self {
        Self {
            full_scale,
            raw: [0; N_AXES],
            buttons: 0,
        }
    }

    /// Raw axis values seen so far.
    pub fn raw_axes(&self) -> [i16; N_AXES] {
        self.raw
    }

    /// Normalised axes (`raw / full_scale`).
    pub fn axes(&self) -> [f64; N_AXES] {
        self.raw.map(|v| f64::from(v) / self.full_scale)
    }

    /// Buttons held.
    pub fn buttons(&self) -> u32 {
        self.buttons
    }

    /// Feeds one report, appending the resulting events: a `Motion` when any axis changed
    /// (HID devices repeat reports; unchanged ones produce no event, like spacenavd), and
    /// one press/release per button whose bit changed.
    pub fn feed(
        &mut self,
        bytes: &[u8],
        events: &mut Vec<InputEvent>,
    ) -> Result<HidReport, HidParseError> {
        let rep = parse_report(bytes)?;
        let before = self.raw;
        match rep {
            HidReport::Translation(t) => self.raw[..3].copy_from_slice(&t),
            HidReport::Rotation(r) => self.raw[3..].copy_from_slice(&r),
            HidReport::Axes(a) => self.raw = a,
            HidReport::Buttons(mask) => {
                let changed = mask ^ self.buttons;
                for n in 0..32u8 {
                    if changed & (1 << n) != 0 {
                        events.push(if mask & (1 << n) != 0 {
                            InputEvent::ButtonPress(n)
                        } else {
                            InputEvent::ButtonRelease(n)
                        });
                    }
                }
                self.buttons = mask;
            }
            HidReport::Other(_) => {}
        }
        if self.raw != before {
            events.push(InputEvent::Motion {
                axes: self.axes(),
                period_ms: None,
            });
        }
        Ok(rep)
    }
}

/// Which device to open.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct HidOptions {
    /// USB vendor/product id; `None` opens the first device of [`KNOWN_DEVICES`].
    pub usb_id: Option<(u16, u16)>,
}

/// A SpaceMouse read directly over HID; an [`crate::input::InputSource`].
#[cfg(feature = "hid")]
pub struct HidSource {
    device: hidapi::HidDevice,
    spec: HidDeviceSpec,
    parser: HidParser,
    reading: InputReading,
    gone: bool,
}

#[cfg(feature = "hid")]
impl std::fmt::Debug for HidSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("HidSource")
            .field("spec", &self.spec)
            .finish_non_exhaustive()
    }
}

#[cfg(feature = "hid")]
impl HidSource {
    /// Opens the device (non-blocking reads).
    pub fn open(opts: &HidOptions) -> Result<Self, InputError> {
        let other = |e: hidapi::HidError| std::io::Error::other(e.to_string());
        let api = hidapi::HidApi::new().map_err(|e| InputError::Open {
            what: "hidapi".into(),
            source: other(e),
        })?;
        let found = api.device_list().find_map(|d| {
            let (v, p) = (d.vendor_id(), d.product_id());
            let wanted = match opts.usb_id {
                Some(id) => id == (v, p),
                None => true,
            };
            if !wanted {
                return None;
            }
            let spec = find_device(v, p).copied().or_else(|| {
                opts.usb_id.map(|_| HidDeviceSpec {
                    vendor: v,
                    product: p,
                    name: "configured HID device",
                    format: ReportFormat::Combined,
                    full_scale: 350.0,
                })
            })?;
            Some((d.clone(), spec))
        });
        let Some((info, spec)) = found else {
            return Err(InputError::NotFound(
                "no 3Dconnexion HID device connected".into(),
            ));
        };
        let what = format!("{} ({:04x}:{:04x})", spec.name, spec.vendor, spec.product);
        let device = info.open_device(&api).map_err(|e| InputError::Open {
            what: what.clone(),
            source: other(e),
        })?;
        device
            .set_blocking_mode(false)
            .map_err(|e| InputError::Io {
                what,
                source: other(e),
            })?;
        Ok(Self {
            device,
            spec,
            parser: HidParser::new(spec.full_scale),
            reading: InputReading::default(),
            gone: false,
        })
    }

    /// The device opened.
    pub fn spec(&self) -> &HidDeviceSpec {
        &self.spec
    }
}

#[cfg(feature = "hid")]
impl InputSource for HidSource {
    fn name(&self) -> &str {
        "hid"
    }

    fn poll(&mut self, now: f64, events: &mut Vec<InputEvent>) -> Result<InputReading, InputError> {
        if self.gone {
            return Ok(self.reading);
        }
        let mut buf = [0u8; 64];
        loop {
            match self.device.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    let start = events.len();
                    // A malformed report is skipped; the next one carries the full state.
                    let _ = self.parser.feed(&buf[..n], events);
                    for ev in &events[start..] {
                        apply_event(&mut self.reading, ev, now);
                    }
                }
                Err(e) => {
                    self.gone = true;
                    let ev = InputEvent::Disconnected {
                        reason: format!("HID read failed (device unplugged?): {e}"),
                    };
                    apply_event(&mut self.reading, &ev, now);
                    events.push(ev);
                    break;
                }
            }
        }
        Ok(self.reading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_rejects_short_and_empty() {
        assert_eq!(parse_report(&[]), Err(HidParseError::Empty));
        assert_eq!(
            parse_report(&[2, 1, 0]),
            Err(HidParseError::TooShort {
                id: 2,
                len: 3,
                need: 7
            })
        );
        assert_eq!(parse_report(&[0x17, 100]), Ok(HidReport::Other(0x17)));
    }

    #[test]
    fn known_devices_lookup() {
        assert_eq!(
            find_device(0x046d, 0xc626).map(|d| d.format),
            Some(ReportFormat::Split)
        );
        assert_eq!(
            find_device(0x256f, 0xc62e).map(|d| d.format),
            Some(ReportFormat::Combined)
        );
        assert!(find_device(0x1234, 0x5678).is_none());
    }
}
