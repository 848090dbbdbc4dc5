//! The board's capabilities as a trait (like embedded-hal: one small interface, an error
//! that reports a kind). Nothing above this trait knows register names or offsets; the
//! implementations are [`crate::fpga::FpgaBoard`] (over `/dev/mem` or a register file)
//! and [`crate::mock::MockBoard`] (a motor-plant simulation).

use crate::{N_AUX, N_AXES};

/// Number of ADC channels.
pub const N_ADC: usize = 8;

/// Largest PWM duty (11-bit counter).
pub const MAX_DUTY: u16 = 2047;

/// The FPGA watchdog's timeout: 150 ticks of its 10 kHz clock without a heartbeat
/// toggle force PWM off and zero every encoder counter.
pub const FPGA_WATCHDOG_NS: u64 = 15_000_000;

/// What went wrong in a backend.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BoardErrorKind {
    /// Mapping or accessing the registers failed.
    Io,
    /// The hardware did not answer (ADC conversion never completed).
    Timeout,
    /// The hardware identified itself as something else (bad system id).
    WrongHardware,
}

/// A backend error.
pub trait BoardError: core::fmt::Debug + core::fmt::Display {
    /// The kind of failure.
    fn kind(&self) -> BoardErrorKind;
}

/// One snapshot of the board's inputs, read once per cycle.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Inputs {
    /// Motor encoders, raw signed 32-bit x4 quadrature counts (wrap around).
    pub encoders: [i32; N_AXES],
    /// Auxiliary (joint-side) encoders, raw counts.
    pub aux: [i32; N_AUX],
    /// Limit switch input lines as wired (decode with the configured wiring).
    pub limit_lines: u8,
    /// Emergency stop input active.
    pub estop: bool,
    /// ADC channels, 12-bit counts (1 mV per count; INA169: 1 V per A).
    pub adc: [u16; N_ADC],
}

/// The capabilities of the motor board.
pub trait Board {
    /// Backend error.
    type Error: BoardError;

    /// Reads encoders, aux encoders, limit switches, e-stop and the ADC in one go.
    fn read_inputs(&mut self, out: &mut Inputs) -> Result<(), Self::Error>;

    /// Writes the signed duty of all 8 axes in one go (|duty| <= [`MAX_DUTY`]; the sign
    /// selects the H-bridge direction, the backend applies the board's polarity).
    fn write_pwm(&mut self, duty: &[i16; N_AXES]) -> Result<(), Self::Error>;

    /// Applies (`true`) or clears the disable mask: all PWM forced low and the FPGA PIDs
    /// held in reset, encoder counters kept.
    fn set_disabled(&mut self, disabled: bool) -> Result<(), Self::Error>;

    /// Pets the FPGA watchdog (must happen at least every 15 ms or the FPGA forces
    /// the full reset: PWM off and encoder counters zeroed).
    fn pet_watchdog(&mut self) -> Result<(), Self::Error>;

    /// Sets the board LEDs (state indication).
    fn set_leds(&mut self, leds: u8) -> Result<(), Self::Error>;
}

/// Limit switch wiring: which input line carries the switch of each axis and whether it
/// is active-high (board-specific).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitWiring {
    /// Input bit of the switch of axis i.
    pub bit: [u8; N_AXES],
    /// Whether the switch of axis i reads 1 when active.
    pub active_high: [bool; N_AXES],
}

impl Default for LimitWiring {
    /// The DE0-Nano-SoC board: switches 0,1,2,3,6,7 active-low on bits 0,3,2,1,5,4;
    /// switches 4 and 5 active-high on bits 7 and 6.
    fn default() -> Self {
        LimitWiring {
            bit: [0, 3, 2, 1, 7, 6, 5, 4],
            active_high: [false, false, false, false, true, true, false, false],
        }
    }
}

impl LimitWiring {
    /// Active switches (bit i = axis i) from the input lines.
    pub fn decode(&self, lines: u8) -> u8 {
        let mut active = 0;
        for i in 0..N_AXES {
            let level = lines & (1 << (self.bit[i] & 7)) != 0;
            if level == self.active_high[i] {
                active |= 1 << i;
            }
        }
        active
    }
    /// Input lines from active switches (what the hardware shows; used by the mock).
    pub fn encode(&self, active: u8) -> u8 {
        let mut lines = 0;
        for i in 0..N_AXES {
            let a = active & (1 << i) != 0;
            if a == self.active_high[i] {
                lines |= 1 << (self.bit[i] & 7);
            }
        }
        lines
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wiring_decode_inverts_encode_and_matches_board() {
        let w = LimitWiring::default();
        for a in 0..=255u8 {
            assert_eq!(w.decode(w.encode(a)), a);
        }
        // Nothing active: active-low lines high, active-high lines (bits 7, 6) low.
        assert_eq!(w.encode(0), 0b0011_1111);
    }
}
