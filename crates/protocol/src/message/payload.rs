//! The payload encoding of each message: what is written, what is read back and the
//! checks that keep an unreadable or out-of-range value off the wire.

use super::*;
use crate::wire::{Reader, Writer};
use crate::{DecodeError, EncodeError, MAX_SETPOINT_COUNTS, MAX_SETPOINT_JOINT, N_AXES};

fn check_setpoints(sp: &Setpoints) -> Result<(), DecodeError> {
    let max = match sp.units {
        Units::Counts => MAX_SETPOINT_COUNTS,
        Units::Joint => MAX_SETPOINT_JOINT,
    };
    for (i, v) in sp.values.iter().enumerate() {
        if !v.is_finite() {
            return Err(DecodeError::NotFinite { field: "setpoint" });
        }
        // The spare axis (index 7) is always in counts.
        let lim = if i == N_AXES - 1 {
            MAX_SETPOINT_COUNTS
        } else {
            max
        };
        if v.abs() > lim {
            return Err(DecodeError::OutOfRange { field: "setpoint" });
        }
    }
    Ok(())
}

impl Message {
    /// Checks the fields the decoder would reject, so that no unreadable frame is sent.
    pub(crate) fn validate(&self) -> Result<(), EncodeError> {
        match self {
            Message::Setpoints(sp) => {
                check_setpoints(sp).map_err(|_| EncodeError::InvalidField("setpoint"))
            }
            Message::SetParam(p) | Message::ParamValue(p) if !p.value.is_finite() => {
                Err(EncodeError::InvalidField("param value"))
            }
            Message::Status(s) => {
                if !s.fault_value.is_finite() {
                    return Err(EncodeError::InvalidField("fault_value"));
                }
                if s.current.iter().any(|c| !c.is_finite()) {
                    return Err(EncodeError::InvalidField("current"));
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// Writes the payload (exactly `msg_type().payload_len()` bytes).
    pub(crate) fn write_payload(&self, w: &mut Writer<'_>) {
        match self {
            Message::Hello(h) => {
                w.u16(h.version.major);
                w.u16(h.version.minor);
                w.u8(h.role.as_u8());
                w.u16(h.status_rate_hz);
                w.bytes(&h.client_nonce);
            }
            Message::Auth(a) => w.bytes(&a.mac),
            Message::Arm | Message::Disarm | Message::ResetFault => {}
            Message::Home(h) => w.u8(h.axis_mask),
            Message::Setpoints(sp) => {
                w.u32(sp.seq);
                w.u64(sp.host_time_ns);
                w.u8(sp.units.as_u8());
                w.u8(sp.axis_mask);
                for v in sp.values {
                    w.f64(v);
                }
            }
            Message::Heartbeat(h) => w.u64(h.host_time_ns),
            Message::GetParam(p) => {
                w.u8(p.axis);
                w.u8(p.id.as_u8());
            }
            Message::SetParam(p) | Message::ParamValue(p) => {
                w.u8(p.param.axis);
                w.u8(p.param.id.as_u8());
                w.f64(p.value);
            }
            Message::Welcome(m) => {
                w.u16(m.version.major);
                w.u16(m.version.minor);
                w.bytes(&m.challenge);
                w.u8(m.n_axes);
                w.u8(m.enabled_mask);
            }
            Message::Reject(r) => {
                w.u8(r.reason.as_u8());
                w.u16(r.version.major);
                w.u16(r.version.minor);
            }
            Message::AuthResult(a) => {
                w.bool(a.ok);
                w.u8(a.granted.as_u8());
                w.bytes(&a.board_mac);
            }
            Message::Ack(a) => {
                w.u64(a.request_seq);
                w.u8(a.request.as_u8());
            }
            Message::Nack(n) => {
                w.u64(n.request_seq);
                w.u8(n.request.as_u8());
                w.u8(n.code.as_u8());
            }
            Message::Status(s) => write_status(w, s),
        }
    }

    /// Parses a payload of the given type (its length already checked).
    pub(crate) fn read_payload(t: MsgType, r: &mut Reader<'_>) -> Result<Message, DecodeError> {
        Ok(match t {
            MsgType::Hello => Message::Hello(Hello {
                version: Version {
                    major: r.u16()?,
                    minor: r.u16()?,
                },
                role: Role::from_u8(r.u8()?)?,
                status_rate_hz: r.u16()?,
                client_nonce: r.array()?,
            }),
            MsgType::Auth => Message::Auth(Auth { mac: r.array()? }),
            MsgType::Arm => Message::Arm,
            MsgType::Disarm => Message::Disarm,
            MsgType::ResetFault => Message::ResetFault,
            MsgType::Home => Message::Home(Home { axis_mask: r.u8()? }),
            MsgType::Setpoints => {
                let seq = r.u32()?;
                let host_time_ns = r.u64()?;
                let units = Units::from_u8(r.u8()?)?;
                let axis_mask = r.u8()?;
                let mut values = [0.0; N_AXES];
                for v in &mut values {
                    *v = r.f64("setpoint")?;
                }
                let sp = Setpoints {
                    seq,
                    host_time_ns,
                    units,
                    axis_mask,
                    values,
                };
                check_setpoints(&sp)?;
                Message::Setpoints(sp)
            }
            MsgType::Heartbeat => Message::Heartbeat(Heartbeat {
                host_time_ns: r.u64()?,
            }),
            MsgType::GetParam => Message::GetParam(read_param_ref(r)?),
            MsgType::SetParam | MsgType::ParamValue => {
                let p = ParamValue {
                    param: read_param_ref(r)?,
                    value: r.f64("param value")?,
                };
                if t == MsgType::SetParam {
                    Message::SetParam(p)
                } else {
                    Message::ParamValue(p)
                }
            }
            MsgType::Welcome => Message::Welcome(Welcome {
                version: Version {
                    major: r.u16()?,
                    minor: r.u16()?,
                },
                challenge: r.array()?,
                n_axes: r.u8()?,
                enabled_mask: r.u8()?,
            }),
            MsgType::Reject => Message::Reject(Reject {
                reason: RejectReason::from_u8(r.u8()?)?,
                version: Version {
                    major: r.u16()?,
                    minor: r.u16()?,
                },
            }),
            MsgType::AuthResult => Message::AuthResult(AuthResult {
                ok: r.bool("ok")?,
                granted: Role::from_u8(r.u8()?)?,
                board_mac: r.array()?,
            }),
            MsgType::Ack => Message::Ack(Ack {
                request_seq: r.u64()?,
                request: MsgType::from_u8(r.u8()?)?,
            }),
            MsgType::Nack => Message::Nack(Nack {
                request_seq: r.u64()?,
                request: MsgType::from_u8(r.u8()?)?,
                code: NackCode::from_u8(r.u8()?)?,
            }),
            MsgType::Status => Message::Status(read_status(r)?),
        })
    }
}

fn read_param_ref(r: &mut Reader<'_>) -> Result<ParamRef, DecodeError> {
    let axis = r.u8()?;
    if axis as usize >= N_AXES {
        return Err(DecodeError::OutOfRange { field: "axis" });
    }
    Ok(ParamRef {
        axis,
        id: ParamId::from_u8(r.u8()?)?,
    })
}

fn write_status(w: &mut Writer<'_>, s: &Status) {
    w.u64(s.board_time_ns);
    w.u8(s.state.as_u8());
    w.u8(s.fault.as_u8());
    w.u8(s.fault_axis);
    w.f64(s.fault_value);
    w.u8(s.enabled_mask);
    w.u8(s.homed_mask);
    w.u8(s.limit_switches);
    w.bool(s.estop);
    w.bool(s.outputs_enabled);
    w.bool(s.lease_held);
    w.u32(s.last_setpoint_seq);
    w.u32(s.encoder_resets);
    for a in [&s.position, &s.setpoint, &s.target] {
        for v in a {
            w.i64(*v);
        }
    }
    for v in s.pwm {
        w.i16(v);
    }
    for v in s.current {
        w.f32(v);
    }
    for v in s.aux {
        w.i32(v);
    }
    let t = &s.timing;
    w.u64(t.cycles);
    w.u32(t.overruns);
    w.u32(t.period_mean_ns);
    w.u32(t.lateness_max_ns);
    w.u32(t.lateness_p99_ns);
    w.u32(t.compute_max_ns);
    for v in t.histogram {
        w.u32(v);
    }
}

fn read_i64s(r: &mut Reader<'_>) -> Result<[i64; N_AXES], DecodeError> {
    let mut a = [0; N_AXES];
    for v in &mut a {
        *v = r.i64()?;
    }
    Ok(a)
}

fn read_status(r: &mut Reader<'_>) -> Result<Status, DecodeError> {
    let board_time_ns = r.u64()?;
    let state = State::from_u8(r.u8()?)?;
    let fault = FaultCode::from_u8(r.u8()?)?;
    let fault_axis = r.u8()?;
    if fault_axis as usize >= N_AXES && fault_axis != 0xFF {
        return Err(DecodeError::OutOfRange {
            field: "fault_axis",
        });
    }
    let fault_value = r.f64("fault_value")?;
    let enabled_mask = r.u8()?;
    let homed_mask = r.u8()?;
    let limit_switches = r.u8()?;
    let estop = r.bool("estop")?;
    let outputs_enabled = r.bool("outputs_enabled")?;
    let lease_held = r.bool("lease_held")?;
    let last_setpoint_seq = r.u32()?;
    let encoder_resets = r.u32()?;
    let position = read_i64s(r)?;
    let setpoint = read_i64s(r)?;
    let target = read_i64s(r)?;
    let mut pwm = [0i16; N_AXES];
    for v in &mut pwm {
        *v = r.i16()?;
        if !(-2047..=2047).contains(v) {
            return Err(DecodeError::OutOfRange { field: "pwm" });
        }
    }
    let mut current = [0f32; N_AXES];
    for v in &mut current {
        *v = r.f32("current")?;
    }
    let mut aux = [0i32; N_AUX];
    for v in &mut aux {
        *v = r.i32()?;
    }
    let mut timing = LoopTiming {
        cycles: r.u64()?,
        overruns: r.u32()?,
        period_mean_ns: r.u32()?,
        lateness_max_ns: r.u32()?,
        lateness_p99_ns: r.u32()?,
        compute_max_ns: r.u32()?,
        histogram: [0; N_HIST_BINS],
    };
    for v in &mut timing.histogram {
        *v = r.u32()?;
    }
    Ok(Status {
        board_time_ns,
        state,
        fault,
        fault_axis,
        fault_value,
        enabled_mask,
        homed_mask,
        limit_switches,
        estop,
        outputs_enabled,
        lease_held,
        last_setpoint_seq,
        encoder_resets,
        position,
        setpoint,
        target,
        pwm,
        current,
        aux,
        timing,
    })
}
