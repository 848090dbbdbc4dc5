//! Message types and their payload encodings.

use crate::{DecodeError, N_AUX, N_AXES};

mod payload;

/// Declares a `u8`-backed enum with checked conversion from the wire.
macro_rules! wire_enum {
    ($(#[$m:meta])* $name:ident, $field:literal { $($(#[$vm:meta])* $v:ident = $n:literal),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
        #[repr(u8)]
        pub enum $name { $($(#[$vm])* $v = $n),+ }
        impl $name {
            /// Every variant, in wire order.
            pub const ALL: &'static [$name] = &[$($name::$v),+];
            /// Decodes the wire byte.
            pub fn from_u8(value: u8) -> Result<Self, DecodeError> {
                match value {
                    $($n => Ok($name::$v),)+
                    _ => Err(DecodeError::InvalidEnum { field: $field, value }),
                }
            }
            /// The wire byte.
            pub fn as_u8(self) -> u8 { self as u8 }
            /// The variant's name, as people read it (`Active`, `CommTimeout`).
            pub fn name(self) -> &'static str {
                match self { $($name::$v => stringify!($v)),+ }
            }
        }
    };
}

/// Display as the variant's name, for the enums whose name is what people read.
macro_rules! display_name {
    ($($name:ident),+) => {$(
        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(self.name())
            }
        }
    )+};
}

wire_enum!(
    /// Message type byte of a frame.
    MsgType, "msg_type" {
        /// Host -> board: open a session.
        Hello = 0x01,
        /// Host -> board: proof of the pre-shared key (the host's Finished tag).
        Auth = 0x02,
        /// Host -> board: enable the drives and hold the measured position.
        Arm = 0x10,
        /// Host -> board: disable the drives.
        Disarm = 0x11,
        /// Host -> board: clear a latched fault (-> Disabled).
        ResetFault = 0x12,
        /// Host -> board: run the homing procedure on a set of axes.
        Home = 0x13,
        /// Host -> board: position setpoints for the 8 axes.
        Setpoints = 0x14,
        /// Host -> board: keep the communication watchdog alive.
        Heartbeat = 0x15,
        /// Host -> board: read a parameter.
        GetParam = 0x16,
        /// Host -> board: write a parameter.
        SetParam = 0x17,
        /// Board -> host: handshake accepted, carries the challenge.
        Welcome = 0x81,
        /// Board -> host: handshake refused.
        Reject = 0x82,
        /// Board -> host: result of authentication.
        AuthResult = 0x83,
        /// Board -> host: a request succeeded.
        Ack = 0x90,
        /// Board -> host: a request was refused.
        Nack = 0x91,
        /// Board -> host: a parameter value.
        ParamValue = 0x92,
        /// Board -> host: the periodic status.
        Status = 0xA0,
    }
);

wire_enum!(
    /// Role a client asks for or is granted.
    Role, "role" {
        /// Receives status only.
        Observer = 0,
        /// Holds the single command lease.
        Commander = 1,
    }
);

wire_enum!(
    /// Units of [`Setpoints::values`].
    Units, "units" {
        /// Motor encoder counts for all 8 axes.
        Counts = 0,
        /// Joint units q1..q7 (m for prismatic, rad for revolute); the 8th (spare) axis
        /// stays in counts.
        Joint = 1,
    }
);

wire_enum!(
    /// Operating state of the board.
    State, "state" {
        /// Drives disabled (disable mask applied, PWM zero). Initial state.
        Disabled = 0,
        /// Drives enabled, holding the position measured at arming.
        Enabled = 1,
        /// Homing procedure running.
        Homing = 2,
        /// Following host setpoints.
        Active = 3,
        /// A latched fault; drives disabled until `ResetFault`.
        Fault = 4,
    }
);

wire_enum!(
    /// Reason code of a latched fault.
    FaultCode, "fault" {
        /// No fault.
        None = 0,
        /// Emergency-stop input active.
        EStop = 1,
        /// Filtered motor current above its limit for too many consecutive cycles.
        OverCurrent = 2,
        /// |setpoint - position| above the axis limit.
        FollowingError = 3,
        /// Measured position outside the soft limits.
        SoftLimit = 4,
        /// Encoder count changed by more than physically possible in one cycle.
        EncoderJump = 5,
        /// The FPGA watchdog fired (encoder counters reset observed, or the loop stalled
        /// beyond the watchdog period).
        Watchdog = 6,
        /// No valid command or heartbeat within the timeout plus grace period, or the
        /// commanding host disconnected.
        CommTimeout = 7,
        /// Too many consecutive control-loop overruns.
        LoopOverrun = 8,
        /// Homing did not find a limit switch in time.
        HomingTimeout = 9,
        /// A limit switch tripped outside homing.
        LimitSwitch = 10,
        /// The register backend reported an error.
        BoardIo = 11,
        /// The daemon is shutting down.
        Shutdown = 12,
        /// A joint (through the mixing) went beyond its limit where no setpoint could take
        /// it: while homing (a coupled joint driven out by one motor's search).
        JointLimit = 13,
    }
);

wire_enum!(
    /// Why the board refused a handshake.
    RejectReason, "reject_reason" {
        /// Major protocol versions differ.
        VersionMismatch = 1,
        /// Too many sessions are open.
        TooManyClients = 2,
        /// The first frame was not a `Hello`.
        ExpectedHello = 3,
        /// Too many failed authentications from this address recently: retry later.
        Backoff = 4,
        /// Too many unauthenticated connections are open (from this address or in total).
        Busy = 5,
    }
);

impl core::fmt::Display for RejectReason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            RejectReason::VersionMismatch => "incompatible protocol version",
            RejectReason::TooManyClients => "too many sessions open",
            RejectReason::ExpectedHello => "the first frame was not a Hello",
            RejectReason::Backoff => {
                "too many failed authentications from this address; retry in a few seconds"
            }
            RejectReason::Busy => "too many unauthenticated connections; retry shortly",
        })
    }
}

wire_enum!(
    /// Why the board refused a request.
    NackCode, "nack_code" {
        /// The session is not authenticated.
        NotAuthenticated = 1,
        /// Another client holds the command lease.
        NotLeaseHolder = 2,
        /// The request is not allowed in the current state.
        InvalidState = 3,
        /// A setpoint lies outside the soft limits or cannot be converted.
        OutOfRange = 4,
        /// A parameter value is invalid.
        InvalidValue = 5,
        /// A fault condition is still present (e.g. e-stop pressed).
        FaultActive = 6,
        /// The frame could not be decoded.
        Malformed = 7,
        /// The control loop did not answer in time.
        Timeout = 8,
        /// The message type is not accepted from a host.
        Unsupported = 9,
        /// Homing required before following setpoints.
        NotHomed = 10,
        /// The setpoint, converted to joints with the board's kinematic model, lies
        /// outside a joint limit.
        JointLimit = 11,
        /// The setpoint is too far from the previous one (per-setpoint step limit).
        StepLimit = 12,
        /// A parameter value lies beyond the ceiling of the board's configuration file.
        BeyondCeiling = 13,
    }
);

wire_enum!(
    /// Parameter identifiers for [`ParamRef`] / [`ParamValue`]. Per-axis parameters use
    /// [`ParamRef::axis`]; global ones ignore it.
    ParamId, "param_id" {
        /// Proportional gain, PWM duty per count.
        Kp = 0,
        /// Integral gain, duty per (count * s).
        Ki = 1,
        /// Derivative gain, duty per (count / s).
        Kd = 2,
        /// Derivative filter time constant, s.
        DerivativeFilter = 3,
        /// Velocity feed-forward, duty per (count / s).
        Kff = 4,
        /// Integrator clamp, duty.
        IntegratorLimit = 5,
        /// Largest PWM duty magnitude (<= 2047).
        MaxDuty = 6,
        /// Setpoint velocity limit, counts/s.
        VelocityLimit = 7,
        /// Setpoint acceleration limit, counts/s^2.
        AccelerationLimit = 8,
        /// Lower soft limit, counts.
        SoftMin = 9,
        /// Upper soft limit, counts.
        SoftMax = 10,
        /// Following-error limit, counts.
        FollowingErrorLimit = 11,
        /// Current limit, A.
        CurrentLimit = 12,
        /// Global: communication timeout before holding, s.
        CommTimeout = 13,
        /// Global: grace period after the timeout before disabling, s.
        CommGrace = 14,
    }
);

/// A protocol version.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Version {
    /// Incompatible changes.
    pub major: u16,
    /// Compatible additions.
    pub minor: u16,
}

/// Host -> board: open a session.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Hello {
    /// The host's protocol version.
    pub version: Version,
    /// Requested role.
    pub role: Role,
    /// Requested status rate, Hz (0: no stream; the board caps it at 1000).
    pub status_rate_hz: u16,
    /// Host nonce (random per session), mixed into the session keys.
    pub client_nonce: [u8; 32],
}

/// Board -> host: handshake accepted.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Welcome {
    /// The board's protocol version.
    pub version: Version,
    /// Board challenge (random per session), mixed into the session keys.
    pub challenge: [u8; 32],
    /// Number of axes on the board.
    pub n_axes: u8,
    /// Bit mask of the axes in use.
    pub enabled_mask: u8,
}

/// Board -> host: handshake refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Reject {
    /// Why.
    pub reason: RejectReason,
    /// The board's protocol version.
    pub version: Version,
}

/// Host -> board: the authentication proof (see [`crate::session`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Auth {
    /// The host's Finished tag (HMAC-SHA256).
    pub mac: [u8; 32],
}

/// Board -> host: result of [`Auth`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AuthResult {
    /// Whether the proof was valid. On `false` the board closes the connection.
    pub ok: bool,
    /// The role granted (Observer if the lease is taken).
    pub granted: Role,
    /// The board's Finished tag (see [`crate::session`]; zero when `ok` is false).
    pub board_mac: [u8; 32],
}

/// Host -> board: run homing on the axes of `axis_mask`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Home {
    /// Bit i = axis i.
    pub axis_mask: u8,
}

/// Host -> board: position setpoints.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Setpoints {
    /// Host's setpoint sequence number (echoed in [`Status::last_setpoint_seq`]).
    pub seq: u32,
    /// Host time stamp, ns (for latency measurement; the board does not interpret it).
    pub host_time_ns: u64,
    /// Units of `values`.
    pub units: Units,
    /// Axes to command (bit i = axis i); the others keep their previous target.
    pub axis_mask: u8,
    /// Targets; finite, |counts| <= 2^53, |joint| <= 1000.
    pub values: [f64; N_AXES],
}

/// Host -> board: heartbeat.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Heartbeat {
    /// Host time stamp, ns.
    pub host_time_ns: u64,
}

/// Which parameter.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ParamRef {
    /// Axis 0..7 (ignored by global parameters).
    pub axis: u8,
    /// Parameter.
    pub id: ParamId,
}

/// A parameter and its value (SetParam request, or the reply to GetParam/SetParam).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamValue {
    /// Which parameter.
    pub param: ParamRef,
    /// Value in the unit documented on [`ParamId`]; finite.
    pub value: f64,
}

/// Board -> host: request `request_seq` succeeded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ack {
    /// Frame counter of the request.
    pub request_seq: u64,
    /// Message type of the request.
    pub request: MsgType,
}

/// Board -> host: request `request_seq` was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Nack {
    /// Frame counter of the request.
    pub request_seq: u64,
    /// Message type of the request (Nack itself when unknown).
    pub request: MsgType,
    /// Why.
    pub code: NackCode,
}

/// Number of lateness histogram bins in [`LoopTiming`]; bin edges in
/// [`LATENESS_BIN_EDGES_NS`].
pub const N_HIST_BINS: usize = 8;

/// Upper edges of the lateness histogram bins (ns); the last bin is open-ended.
pub const LATENESS_BIN_EDGES_NS: [u32; N_HIST_BINS - 1] =
    [10_000, 20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000];

/// Real-time loop timing statistics since start-up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LoopTiming {
    /// Completed cycles.
    pub cycles: u64,
    /// Cycles whose wake-up was later than one period after the deadline.
    pub overruns: u32,
    /// Mean period between wake-ups, ns.
    pub period_mean_ns: u32,
    /// Largest wake-up lateness, ns.
    pub lateness_max_ns: u32,
    /// 99th percentile of lateness (upper bin edge of the histogram), ns.
    pub lateness_p99_ns: u32,
    /// Largest cycle computation time, ns.
    pub compute_max_ns: u32,
    /// Histogram of lateness (see [`LATENESS_BIN_EDGES_NS`]).
    pub histogram: [u32; N_HIST_BINS],
}

/// Board -> host: the periodic status.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Status {
    /// Board monotonic time, ns.
    pub board_time_ns: u64,
    /// Operating state.
    pub state: State,
    /// Latched fault (None unless state is Fault).
    pub fault: FaultCode,
    /// Axis of the fault, 0xFF when not axis-specific.
    pub fault_axis: u8,
    /// The value that tripped the fault (counts, A, ns... per code).
    pub fault_value: f64,
    /// Axes in use.
    pub enabled_mask: u8,
    /// Axes homed (positions referenced to their switches).
    pub homed_mask: u8,
    /// Limit switches active (decoded: bit i = switch of axis i).
    pub limit_switches: u8,
    /// Emergency stop input active.
    pub estop: bool,
    /// Drives powered (disable mask cleared).
    pub outputs_enabled: bool,
    /// A commander holds the lease.
    pub lease_held: bool,
    /// Last accepted [`Setpoints::seq`].
    pub last_setpoint_seq: u32,
    /// FPGA counter resets observed (watchdog or e-stop), positions re-established.
    pub encoder_resets: u32,
    /// Measured motor positions (extended to 64 bit), counts.
    pub position: [i64; N_AXES],
    /// Shaped (rate-limited) setpoint, counts.
    pub setpoint: [i64; N_AXES],
    /// Host target, counts.
    pub target: [i64; N_AXES],
    /// Signed PWM duty written, -2047..2047.
    pub pwm: [i16; N_AXES],
    /// Filtered motor current, A.
    pub current: [f32; N_AXES],
    /// Auxiliary encoders (raw 32-bit counts).
    pub aux: [i32; N_AUX],
    /// Loop timing.
    pub timing: LoopTiming,
}

impl Default for Status {
    fn default() -> Self {
        Status {
            board_time_ns: 0,
            state: State::Disabled,
            fault: FaultCode::None,
            fault_axis: 0xFF,
            fault_value: 0.0,
            enabled_mask: 0,
            homed_mask: 0,
            limit_switches: 0,
            estop: false,
            outputs_enabled: false,
            lease_held: false,
            last_setpoint_seq: 0,
            encoder_resets: 0,
            position: [0; N_AXES],
            setpoint: [0; N_AXES],
            target: [0; N_AXES],
            pwm: [0; N_AXES],
            current: [0.0; N_AXES],
            aux: [0; N_AUX],
            timing: LoopTiming::default(),
        }
    }
}

/// Every message of the protocol.
// Status is large, but boxing needs alloc; messages live on the stack for one frame.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Message {
    /// See [`Hello`].
    Hello(Hello),
    /// See [`Auth`].
    Auth(Auth),
    /// Enable drives (Disabled -> Enabled).
    Arm,
    /// Disable drives (-> Disabled).
    Disarm,
    /// Clear a latched fault (Fault -> Disabled).
    ResetFault,
    /// See [`Home`].
    Home(Home),
    /// See [`Setpoints`].
    Setpoints(Setpoints),
    /// See [`Heartbeat`].
    Heartbeat(Heartbeat),
    /// Read a parameter.
    GetParam(ParamRef),
    /// Write a parameter.
    SetParam(ParamValue),
    /// See [`Welcome`].
    Welcome(Welcome),
    /// See [`Reject`].
    Reject(Reject),
    /// See [`AuthResult`].
    AuthResult(AuthResult),
    /// See [`Ack`].
    Ack(Ack),
    /// See [`Nack`].
    Nack(Nack),
    /// A parameter value.
    ParamValue(ParamValue),
    /// See [`Status`].
    Status(Status),
}

const STATUS_LEN: usize = 8
    + 1
    + 1
    + 1
    + 8
    + 1
    + 1
    + 1
    + 1
    + 1
    + 1
    + 4
    + 4
    + 8 * 8 * 3
    + 2 * 8
    + 4 * 8
    + 4 * 4
    + (8 + 4 * 5 + 4 * N_HIST_BINS);

impl MsgType {
    /// Whether this message belongs to the handshake (travels in plain frames); every
    /// other message travels only in sealed frames of an established session.
    pub fn is_handshake(self) -> bool {
        matches!(
            self,
            MsgType::Hello
                | MsgType::Welcome
                | MsgType::Reject
                | MsgType::Auth
                | MsgType::AuthResult
        )
    }

    /// Exact payload length of this message type.
    pub fn payload_len(self) -> usize {
        match self {
            MsgType::Hello => 4 + 1 + 2 + 32,
            MsgType::Auth => 32,
            MsgType::Arm | MsgType::Disarm | MsgType::ResetFault => 0,
            MsgType::Home => 1,
            MsgType::Setpoints => 4 + 8 + 1 + 1 + 8 * N_AXES,
            MsgType::Heartbeat => 8,
            MsgType::GetParam => 2,
            MsgType::SetParam | MsgType::ParamValue => 2 + 8,
            MsgType::Welcome => 4 + 32 + 1 + 1,
            MsgType::Reject => 1 + 4,
            MsgType::AuthResult => 1 + 1 + 32,
            MsgType::Ack => 8 + 1,
            MsgType::Nack => 8 + 1 + 1,
            MsgType::Status => STATUS_LEN,
        }
    }
}

impl Message {
    /// The type byte of this message.
    pub fn msg_type(&self) -> MsgType {
        match self {
            Message::Hello(_) => MsgType::Hello,
            Message::Auth(_) => MsgType::Auth,
            Message::Arm => MsgType::Arm,
            Message::Disarm => MsgType::Disarm,
            Message::ResetFault => MsgType::ResetFault,
            Message::Home(_) => MsgType::Home,
            Message::Setpoints(_) => MsgType::Setpoints,
            Message::Heartbeat(_) => MsgType::Heartbeat,
            Message::GetParam(_) => MsgType::GetParam,
            Message::SetParam(_) => MsgType::SetParam,
            Message::Welcome(_) => MsgType::Welcome,
            Message::Reject(_) => MsgType::Reject,
            Message::AuthResult(_) => MsgType::AuthResult,
            Message::Ack(_) => MsgType::Ack,
            Message::Nack(_) => MsgType::Nack,
            Message::ParamValue(_) => MsgType::ParamValue,
            Message::Status(_) => MsgType::Status,
        }
    }
}

display_name!(MsgType, State, FaultCode);
