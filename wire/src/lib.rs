//! Agent <-> server messages: the one definition both sides compile against.
//!
//! The protocol is described for humans in `docs/ingest-protocol.md`; this crate is its
//! executable form. Summary:
//!
//! 1. The agent pairs once over HTTP: `POST /api/v1/pair` with a [`PairRequest`] holding the
//!    [`PairingCode`] a physician generated; the answer is a [`PairResponse`] with a device
//!    token. The token is shown to the agent once and stored only hashed on the server.
//! 2. The agent opens the WebSocket `GET /api/v1/ingest` with `Authorization: Bearer TOKEN`
//!    and sends [`AgentMessage::Hello`] carrying [`PROTOCOL_VERSION`]. The server answers
//!    [`ServerMessage::Welcome`] or an error and closes with [`close_code::UNSUPPORTED_VERSION`].
//! 3. Per session: [`AgentMessage::SessionStart`], any number of [`AgentMessage::Batch`]
//!    (each acknowledged by [`ServerMessage::BatchAck`] only after it is durably committed),
//!    then [`AgentMessage::SessionEnd`]. From protocol version 3 on, the agent also marks
//!    where each set of an exercise starts and ends ([`AgentMessage::SetStart`],
//!    [`AgentMessage::SetEnd`]) and sends the patient's pain before and after the session
//!    ([`AgentMessage::Pain`]); from version 4 on, each period in which a sensor's
//!    magnetic field was not trusted ([`AgentMessage::Field`]). These are kept by the
//!    agent until the session's end is acknowledged and are idempotent like everything
//!    else.
//!
//! Identity and idempotency: a session is a UUID made by the agent, a batch is
//! `(session_id, seq)`. Re-sending a batch that is already stored gets an ack with
//! `duplicate: true` and stores nothing, so the agent may resend anything not yet
//! acknowledged after any failure (reconnect, server restart) without loss or duplication.
//!
//! All messages are JSON text frames, internally tagged by `"type"` (snake_case). From
//! protocol version 2 on, a batch may instead be sent as one binary frame ([`binary`]:
//! [`Batch::to_binary`], [`AgentMessage::parse_binary`]), about 2.5 times smaller and
//! several times cheaper to decode; JSON batches stay valid in every version.
//!
//! Size: over 800 lines: every message type of the protocol in one place on purpose (the
//! one definition both sides compile against); binary frames are already apart (binary.rs).

pub mod binary;
pub mod field;
pub mod sets;

pub use field::FieldSpan;
pub use sets::{DevicePlan, PainPhase, PainReport, PlanItem, SetEnd, SetPlan, SetStart};

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// Version of the ingest protocol described by this crate (the newest one). Bumped on any
/// incompatible change.
///
/// - 1: JSON text frames only.
/// - 2: as 1, plus batches as binary frames ([`binary`]), in any mix with JSON batches.
/// - 3: as 2, plus set marks ([`AgentMessage::SetStart`], [`AgentMessage::SetEnd`]) and
///   pain ratings ([`AgentMessage::Pain`]). Sessions of version 1 and 2 agents have no set
///   marks: the server stores them as unguided (docs/server.md, "Sets").
/// - 4: as 3, plus magnetic-trust spans ([`AgentMessage::Field`]). Sessions of older
///   agents have none: their reports say that the field was not tracked.
pub const PROTOCOL_VERSION: u32 = 4;

/// First protocol version with set marks and pain ratings.
pub const SET_MARKS_SINCE: u32 = 3;

/// First protocol version with magnetic-trust spans.
pub const FIELD_SPANS_SINCE: u32 = 4;

/// A session's `calibration_quality` below this is flagged `fair` by the server
/// (docs/ingest-protocol.md, session start).
pub const CALIBRATION_FAIR_BELOW: f64 = 0.8;

/// ... and below this `poor`: the quality an agent sends for a session recorded without
/// sensor calibration, whose filters ran 6D (no magnetometer, so no field spans either).
pub const CALIBRATION_POOR_BELOW: f64 = 0.5;

/// First protocol version in which batches may be sent as binary frames.
pub const BINARY_BATCHES_SINCE: u32 = 2;

/// Versions this build of the server accepts (it answers in the version of the hello).
pub const SUPPORTED_VERSIONS: &[u32] = &[1, 2, 3, 4];

/// Whether a connection whose hello announced `protocol_version` may send binary batch
/// frames ([`Batch::to_binary`]). An agent should also check the welcome's
/// `protocol_version`, which is the one the server will speak.
pub fn binary_batches_allowed(protocol_version: u32) -> bool {
    protocol_version >= BINARY_BATCHES_SINCE && SUPPORTED_VERSIONS.contains(&protocol_version)
}

/// Limits both sides obey. The server enforces them and closes the connection with the
/// matching [`close_code`] when they are exceeded; the agent should size its batches so it
/// never reaches them.
pub mod limits {
    /// Largest WebSocket message (frame payload) the server reads, in bytes. A full batch of
    /// [`MAX_SAMPLES_PER_BATCH`] samples is about 250 bytes/sample in JSON, so 1 MiB is ample.
    pub const MAX_MESSAGE_BYTES: usize = 1 << 20;
    /// Most samples in one batch (10 s at 100 Hz).
    pub const MAX_SAMPLES_PER_BATCH: usize = 1000;
    /// Largest batch `seq` (and `session_end` `last_seq`): 2^53 - 1, the largest integer a
    /// JSON number carries exactly in every parser (JavaScript's `Number.MAX_SAFE_INTEGER`;
    /// many tools read JSON numbers as doubles), and within the server's signed 64-bit
    /// database integers. At 50 batches a second it lasts 5.7 million years.
    pub const MAX_SEQ: u64 = (1 << 53) - 1;
    /// Most messages per second per connection, averaged over a token bucket of
    /// [`RATE_BURST`] messages. 100 Hz sampling in 100 ms batches needs 10/s.
    pub const MAX_MESSAGES_PER_SECOND: u32 = 200;
    /// Burst size of the per-connection token bucket.
    pub const RATE_BURST: u32 = 400;
    /// Sample rates the server accepts in a session start, in Hz.
    pub const MIN_SAMPLE_RATE_HZ: f32 = 1.0;
    /// See [`MIN_SAMPLE_RATE_HZ`].
    pub const MAX_SAMPLE_RATE_HZ: f32 = 1000.0;
    /// Longest exercise name in bytes.
    pub const MAX_EXERCISE_BYTES: usize = 64;
    /// Most sets in one session.
    pub const MAX_SETS_PER_SESSION: u32 = 1000;
    /// Magnetic-trust spans per session (`span_index` below this); a session reports a
    /// few (each lasts at least 2 s).
    pub const MAX_FIELD_SPANS_PER_SESSION: u32 = 10_000;
    /// Joint angles outside +-this many degrees are rejected as malformed.
    pub const MAX_ABS_ANGLE_DEG: f32 = 360.0;
    /// Quaternions whose norm differs from 1 by more than this are rejected.
    pub const QUATERNION_NORM_TOLERANCE: f32 = 0.01;
}

/// WebSocket close codes the server uses (4000-4999 is the private-use range of RFC 6455).
pub mod close_code {
    /// Normal end (agent said goodbye).
    pub const NORMAL: u16 = 1000;
    /// Server is shutting down; reconnect later and resend unacknowledged batches.
    pub const GOING_AWAY: u16 = 1001;
    /// A frame broke RFC 6455 (unmasked, reserved bits set, unknown opcode, a bad control
    /// frame, a continuation of nothing): the standard protocol-error code.
    pub const WEBSOCKET_PROTOCOL_ERROR: u16 = 1002;
    /// A message was not valid JSON or not a valid message ([`super::ErrorCode::Malformed`]),
    /// or a text frame was not UTF-8.
    pub const MALFORMED: u16 = 1007;
    /// A message was larger than [`super::limits::MAX_MESSAGE_BYTES`].
    pub const TOO_BIG: u16 = 1009;
    /// Server-side failure (database unavailable); reconnect later and resend.
    pub const INTERNAL: u16 = 1011;
    /// The Hello carried a protocol version this server does not speak.
    pub const UNSUPPORTED_VERSION: u16 = 4001;
    /// The device token is missing, unknown or revoked (also sent as HTTP 401 before upgrade).
    pub const UNAUTHORIZED: u16 = 4003;
    /// The message broke the protocol sequence (batch before session start, foreign session).
    pub const PROTOCOL_VIOLATION: u16 = 4002;
    /// The connection sent more than [`super::limits::MAX_MESSAGES_PER_SECOND`].
    pub const RATE_LIMITED: u16 = 4008;
    /// The server's storage is full; nothing of the refused message was stored. Keep the
    /// data and resend later (with backoff): the clinic has to free space first.
    pub const STORAGE_FULL: u16 = 4009;
}

/// The joints, sides and segments named in these messages: one definition for the whole
/// project (the `telearm-body` crate), re-exported so both sides of the wire name them here.
pub use telearm_body::{FieldKind, JOINT_COUNT, Joint, SEGMENT_COUNT, Segment, Side, UnknownName};
/// The exercises and the pain scale: one definition (the `telearm-exercise` crate).
pub use telearm_exercise::{ExerciseId, clinical::PainScore};

/// Steps per degree in which the server stores joint angles (0.01 deg;
/// docs/ingest-protocol.md, "Storage and precision").
pub const STORED_ANGLE_SCALE: f32 = 100.0;

/// A joint angle as the server stores and returns it: rounded to 0.01 deg. A count that
/// must agree with the server's (the agent's live set count) runs on these values.
pub fn stored_angle(deg: f32) -> f32 {
    (deg * STORED_ANGLE_SCALE).round() as i64 as f32 / STORED_ANGLE_SCALE
}

/// One time step of a session.
///
/// `t_us` is microseconds since the session's `started_at_unix_ms`, from the board clock as
/// mapped by the agent (the server never invents timestamps); strictly increasing within a
/// session. `angles_deg` are the seven joint angles in [`Joint::ALL`] order.
/// `orientations` are the four segment orientations in [`Segment::ALL`] order as unit
/// quaternions `[w, x, y, z]` (Hamilton, scalar first, segment frame -> world frame), used
/// for 3D replay.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sample {
    /// Microseconds since session start.
    pub t_us: i64,
    /// Joint angles in degrees, [`Joint::ALL`] order.
    pub angles_deg: [f32; JOINT_COUNT],
    /// Segment orientations `[w, x, y, z]`, [`Segment::ALL`] order.
    pub orientations: [[f32; 4]; SEGMENT_COUNT],
}

/// Messages from the agent to the server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum AgentMessage {
    /// First message on every connection.
    Hello {
        /// The protocol version the agent speaks ([`PROTOCOL_VERSION`]).
        protocol_version: u32,
        /// Free-form agent build identification, for logs (at most 64 bytes used).
        agent_version: String,
    },
    /// Opens (or re-opens after a reconnect) a session. Sending it again for a session the
    /// server already knows, with the same fields, is accepted (idempotent).
    SessionStart(SessionStart),
    /// Samples with a per-session sequence number.
    Batch(Batch),
    /// Closes a session after its last batch.
    SessionEnd {
        /// Session being closed.
        session_id: Uuid,
        /// Wall-clock end, Unix milliseconds.
        ended_at_unix_ms: i64,
        /// Highest sequence number the agent sent; all of `0..=last_seq` must be stored
        /// before the server accepts the end (else it answers [`ServerMessage::SessionIncomplete`]).
        /// `None` for a session without any batch.
        last_seq: Option<u64>,
    },
    /// A set of an exercise begins (protocol version 3 on).
    SetStart(SetStart),
    /// The set ends (protocol version 3 on).
    SetEnd(SetEnd),
    /// The patient's pain before or after the session (protocol version 3 on).
    Pain(PainReport),
    /// A period of an untrusted magnetic field at one sensor (protocol version 4 on).
    Field(FieldSpan),
}

/// Session metadata sent once at the beginning.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SessionStart {
    /// Made by the agent (UUID v4).
    pub session_id: Uuid,
    /// Arm measured.
    pub side: Side,
    /// Exercise name as in the prescription (e.g. "shoulder_flexion"), at most
    /// [`limits::MAX_EXERCISE_BYTES`].
    pub exercise: String,
    /// Wall-clock start, Unix milliseconds; sample `t_us` counts from here.
    pub started_at_unix_ms: i64,
    /// Nominal sample rate in Hz.
    pub sample_rate_hz: f32,
    /// Calibration quality in 0..=1 reported by the agent's segment calibration (1 = ideal).
    pub calibration_quality: f32,
}

/// A run of consecutive samples.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Batch {
    /// Session the samples belong to (must have been started on this device).
    pub session_id: Uuid,
    /// Sequence number, 0, 1, 2, ... per session, at most [`limits::MAX_SEQ`]. Batches may
    /// arrive out of order.
    pub seq: u64,
    /// 1..=[`limits::MAX_SAMPLES_PER_BATCH`] samples with strictly increasing `t_us`.
    pub samples: Vec<Sample>,
}

/// `{"type":"batch",...}` as a plain struct (see [`AgentMessage::parse`]).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TaggedBatch {
    #[serde(rename = "type")]
    _type: BatchTag,
    session_id: Uuid,
    seq: u64,
    samples: Vec<Sample>,
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum BatchTag {
    Batch,
}

/// Messages from the server to the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum ServerMessage {
    /// Answer to a valid Hello.
    Welcome {
        /// Version the server will speak (equal to the Hello's; binary batch frames are
        /// allowed when [`binary_batches_allowed`] says so for it).
        protocol_version: u32,
        /// The device this token belongs to.
        device_id: Uuid,
        /// The patient the device is paired to.
        patient_id: Uuid,
        /// Limits in force on this connection.
        max_message_bytes: usize,
        /// See [`limits::MAX_SAMPLES_PER_BATCH`].
        max_samples_per_batch: usize,
    },
    /// The session is known and open for batches.
    SessionStarted {
        /// The session.
        session_id: Uuid,
    },
    /// The batch is durably committed (or was already: `duplicate`).
    BatchAck {
        /// The session.
        session_id: Uuid,
        /// The batch acknowledged.
        seq: u64,
        /// True when this exact batch was already stored; nothing was stored twice.
        duplicate: bool,
    },
    /// The session is closed and its results are computed.
    SessionEnded {
        /// The session.
        session_id: Uuid,
    },
    /// The end was refused because these sequence numbers are missing; resend them and
    /// send `SessionEnd` again.
    SessionIncomplete {
        /// The session.
        session_id: Uuid,
        /// Missing sequence numbers (at most 1000 listed).
        missing: Vec<u64>,
    },
    /// Something was wrong. Errors with a close code are followed by a WebSocket close.
    Error {
        /// Machine-readable category.
        code: ErrorCode,
        /// Human-readable explanation saying what to do.
        message: String,
        /// The batch concerned, if any (the batch was not stored).
        seq: Option<u64>,
    },
}

/// Error categories of [`ServerMessage::Error`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// Not JSON, unknown type, missing field, or invalid values. Connection closed (1007).
    Malformed,
    /// Hello version not supported. Connection closed (4001).
    UnsupportedVersion,
    /// Message out of sequence or about another device's session. Connection closed (4002;
    /// 1002 when the WebSocket framing itself broke RFC 6455).
    ProtocolViolation,
    /// A batch with this `(session, seq)` is stored with different content. Not closed.
    ConflictingBatch,
    /// Too many messages. Connection closed (4008).
    RateLimited,
    /// Message larger than the limit. Connection closed (1009).
    TooBig,
    /// Server failure; nothing was stored for this message. Connection closed (1011).
    Internal,
    /// The server's disk (or its configured database size limit) is full; nothing was
    /// stored for this message. Connection closed (4009). Resend later.
    StorageFull,
}

/// Why a message is invalid (each says what is wrong and where).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// JSON parse or shape error.
    #[error("malformed message: {0}")]
    Json(String),
    /// A batch without samples or with too many.
    #[error("batch {seq} has {count} samples; allowed 1..={max}")]
    BatchSize {
        /// Batch seq.
        seq: u64,
        /// Samples in it.
        count: usize,
        /// Limit.
        max: usize,
    },
    /// A non-finite or out-of-range number.
    #[error("batch {seq} sample {index}: {what}")]
    BadSample {
        /// Batch seq.
        seq: u64,
        /// Index in the batch.
        index: usize,
        /// Description of the problem.
        what: String,
    },
    /// Invalid session metadata.
    #[error("session start: {0}")]
    BadSessionStart(String),
    /// An invalid magnetic-trust span.
    #[error("field span {span_index}: {what}")]
    BadFieldSpan {
        /// The span.
        span_index: u32,
        /// What is wrong.
        what: String,
    },
    /// An invalid set mark.
    #[error("set {set_index}: {what}")]
    BadSetMark {
        /// The set.
        set_index: u32,
        /// What is wrong.
        what: String,
    },
    /// A `seq` or `last_seq` above [`limits::MAX_SEQ`].
    #[error(
        "{field} {seq} is above the largest allowed, {max} (2^53 - 1): number batches 0, 1, 2, ... per session",
        max = limits::MAX_SEQ
    )]
    SeqTooLarge {
        /// Which number: `batch seq` or `session_end last_seq`.
        field: &'static str,
        /// The number sent.
        seq: u64,
    },
    /// A binary frame with a wrong header or length ([`binary::BinaryError`]).
    #[error("malformed binary batch: {0}")]
    Binary(#[from] binary::BinaryError),
}

impl AgentMessage {
    /// Parses and validates one text frame. Never panics on any input.
    pub fn parse(text: &str) -> Result<AgentMessage, WireError> {
        // Fast path for the hot message: serde's internally tagged enums buffer the whole
        // message into an intermediate tree first (about half of the parse time of a
        // batch); a plain struct with the tag as a field parses in one pass. Same format;
        // anything it rejects goes through the general path for the error message.
        if text
            .get(..64)
            .is_some_and(|head| head.contains(r#""type":"batch""#))
            && let Ok(t) = serde_json::from_str::<TaggedBatch>(text)
        {
            let b = Batch {
                session_id: t.session_id,
                seq: t.seq,
                samples: t.samples,
            };
            b.validate()?;
            return Ok(AgentMessage::Batch(b));
        }
        let msg: AgentMessage =
            serde_json::from_str(text).map_err(|e| WireError::Json(e.to_string()))?;
        match &msg {
            AgentMessage::Batch(b) => b.validate()?,
            AgentMessage::SessionStart(s) => s.validate()?,
            AgentMessage::SetStart(s) => s.validate()?,
            AgentMessage::SetEnd(e) => e.validate()?,
            AgentMessage::Field(f) => f.validate()?,
            AgentMessage::SessionEnd {
                last_seq: Some(seq),
                ..
            } if *seq > limits::MAX_SEQ => {
                return Err(WireError::SeqTooLarge {
                    field: "session_end last_seq",
                    seq: *seq,
                });
            }
            AgentMessage::Hello { .. }
            | AgentMessage::SessionEnd { .. }
            | AgentMessage::Pain(_) => {}
        }
        Ok(msg)
    }

    /// Parses and validates one binary frame: the only binary message is a batch
    /// ([`Batch::from_binary`]). Never panics on any input.
    pub fn parse_binary(frame: &[u8]) -> Result<AgentMessage, WireError> {
        Batch::from_binary(frame).map(AgentMessage::Batch)
    }

    /// Serialises to a JSON text frame.
    pub fn to_json(&self) -> String {
        // Serialising these plain structs cannot fail (no maps with non-string keys).
        serde_json::to_string(self).unwrap_or_default()
    }
}

impl ServerMessage {
    /// Parses a server frame (agent side).
    pub fn parse(text: &str) -> Result<ServerMessage, WireError> {
        serde_json::from_str(text).map_err(|e| WireError::Json(e.to_string()))
    }

    /// Serialises to a JSON text frame.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_default()
    }
}

impl SessionStart {
    /// Checks ranges: sample rate, calibration quality in 0..=1, exercise length.
    pub fn validate(&self) -> Result<(), WireError> {
        let rate = self.sample_rate_hz;
        if !(limits::MIN_SAMPLE_RATE_HZ..=limits::MAX_SAMPLE_RATE_HZ).contains(&rate) {
            return Err(WireError::BadSessionStart(format!(
                "sample_rate_hz {rate} outside {}..={}",
                limits::MIN_SAMPLE_RATE_HZ,
                limits::MAX_SAMPLE_RATE_HZ
            )));
        }
        if !(0.0..=1.0).contains(&self.calibration_quality) {
            return Err(WireError::BadSessionStart(format!(
                "calibration_quality {} outside 0..=1",
                self.calibration_quality
            )));
        }
        if self.exercise.is_empty() || self.exercise.len() > limits::MAX_EXERCISE_BYTES {
            return Err(WireError::BadSessionStart(format!(
                "exercise name must be 1..={} bytes",
                limits::MAX_EXERCISE_BYTES
            )));
        }
        // A name is text to show: control characters (NUL among them, which PostgreSQL
        // cannot store) mean a broken or hostile agent.
        if self.exercise.chars().any(char::is_control) {
            return Err(WireError::BadSessionStart(
                "exercise name must not contain control characters".to_owned(),
            ));
        }
        Ok(())
    }
}

impl Batch {
    /// Checks the seq bound, size, finiteness, angle range, quaternion norms and increasing
    /// time.
    pub fn validate(&self) -> Result<(), WireError> {
        let seq = self.seq;
        if seq > limits::MAX_SEQ {
            return Err(WireError::SeqTooLarge {
                field: "batch seq",
                seq,
            });
        }
        let count = self.samples.len();
        if count == 0 || count > limits::MAX_SAMPLES_PER_BATCH {
            return Err(WireError::BatchSize {
                seq,
                count,
                max: limits::MAX_SAMPLES_PER_BATCH,
            });
        }
        let mut prev_t: Option<i64> = None;
        for (index, s) in self.samples.iter().enumerate() {
            let bad = |what: String| WireError::BadSample { seq, index, what };
            if s.t_us < 0 {
                return Err(bad(format!("t_us {} is negative", s.t_us)));
            }
            if let Some(p) = prev_t
                && s.t_us <= p
            {
                return Err(bad(format!("t_us {} not after previous {p}", s.t_us)));
            }
            prev_t = Some(s.t_us);
            for (j, a) in s.angles_deg.iter().enumerate() {
                if !a.is_finite() || a.abs() > limits::MAX_ABS_ANGLE_DEG {
                    return Err(bad(format!(
                        "{} = {a} is not a finite angle within +-{}",
                        Joint::ALL[j],
                        limits::MAX_ABS_ANGLE_DEG
                    )));
                }
            }
            for (k, q) in s.orientations.iter().enumerate() {
                let n2: f32 = q.iter().map(|c| c * c).sum();
                if !n2.is_finite() || (n2.sqrt() - 1.0).abs() > limits::QUATERNION_NORM_TOLERANCE {
                    return Err(bad(format!(
                        "{} orientation {q:?} is not a unit quaternion",
                        Segment::ALL[k].name()
                    )));
                }
            }
        }
        Ok(())
    }
}

/// A one-time pairing code: 8 characters of Crockford base32 (no I, L, O, U), shown to
/// humans as `XXXX-XXXX`. Parsing is case-insensitive, ignores one hyphen and spaces, and
/// maps the look-alikes `I`/`L` to `1` and `O` to `0` (Crockford's rule).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub struct PairingCode(String);

/// Crockford base32 alphabet.
pub const PAIRING_ALPHABET: &[u8; 32] = b"0123456789ABCDEFGHJKMNPQRSTVWXYZ";

/// Length of a pairing code without the hyphen (8 x 5 bits = 40 bits).
pub const PAIRING_CODE_LEN: usize = 8;

/// Input that is not a pairing code.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("not a pairing code: expected 8 letters/digits like ABCD-1234 (as shown to the physician)")]
pub struct BadPairingCode;

impl PairingCode {
    /// Builds a code from 8 random bytes (only the low 5 bits of each are used).
    pub fn from_random(bytes: [u8; PAIRING_CODE_LEN]) -> PairingCode {
        PairingCode(
            bytes
                .iter()
                .map(|b| PAIRING_ALPHABET[(b & 31) as usize] as char)
                .collect(),
        )
    }

    /// The canonical 8 characters without hyphen (what is hashed and stored).
    pub fn as_canonical(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for PairingCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (a, b) = self.0.split_at(4);
        write!(f, "{a}-{b}")
    }
}

impl FromStr for PairingCode {
    type Err = BadPairingCode;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let mut out = String::with_capacity(PAIRING_CODE_LEN);
        let mut hyphens = 0;
        for c in s.trim().chars() {
            let c = match c.to_ascii_uppercase() {
                '-' => {
                    hyphens += 1;
                    continue;
                }
                ' ' => continue,
                'I' | 'L' => '1',
                'O' => '0',
                c => c,
            };
            if !c.is_ascii() || !PAIRING_ALPHABET.contains(&(c as u8)) {
                return Err(BadPairingCode);
            }
            out.push(c);
        }
        if hyphens > 1 || out.len() != PAIRING_CODE_LEN {
            return Err(BadPairingCode);
        }
        Ok(PairingCode(out))
    }
}

impl Serialize for PairingCode {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for PairingCode {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

/// Body of `POST /api/v1/pair`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PairRequest {
    /// The code the physician generated.
    pub code: PairingCode,
    /// A name for the device shown to physicians (e.g. host name), at most 64 bytes.
    pub device_name: String,
}

/// Answer of `POST /api/v1/pair` (HTTP 200). A wrong, used or expired code gets HTTP 400
/// with `{"error": "..."}` and no hint which of the three it was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairResponse {
    /// The new device.
    pub device_id: Uuid,
    /// The patient it is paired to.
    pub patient_id: Uuid,
    /// Bearer token for the ingest WebSocket. Shown once; keep it secret.
    pub device_token: String,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(t_us: i64) -> Sample {
        Sample {
            t_us,
            angles_deg: [10.0, -5.0, 0.0, 90.0, 45.0, -20.0, 15.0],
            orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
        }
    }

    #[test]
    fn batch_json_shape_is_documented_form() {
        let msg = AgentMessage::Batch(Batch {
            session_id: Uuid::nil(),
            seq: 3,
            samples: vec![sample(0)],
        });
        let json = msg.to_json();
        assert_eq!(
            json,
            r#"{"type":"batch","session_id":"00000000-0000-0000-0000-000000000000","seq":3,"samples":[{"t_us":0,"angles_deg":[10.0,-5.0,0.0,90.0,45.0,-20.0,15.0],"orientations":[[1.0,0.0,0.0,0.0],[1.0,0.0,0.0,0.0],[1.0,0.0,0.0,0.0],[1.0,0.0,0.0,0.0]]}]}"#
        );
        assert_eq!(AgentMessage::parse(&json), Ok(msg));
    }

    #[test]
    fn fast_and_general_batch_parsing_agree() {
        let samples = vec![sample(0), sample(10_000)];
        let a = AgentMessage::Batch(Batch {
            session_id: Uuid::nil(),
            seq: 9,
            samples: samples.clone(),
        });
        // Tag first (fast path) and tag last (general path) give the same message.
        let fast = a.to_json();
        let body = serde_json::to_string(&samples).unwrap();
        let late = format!(
            r#"{{"session_id":"00000000-0000-0000-0000-000000000000","seq":9,"samples":{body},"type":"batch"}}"#
        );
        assert_eq!(AgentMessage::parse(&fast), Ok(a.clone()));
        assert_eq!(AgentMessage::parse(&late), Ok(a));
        // Invalid batches are refused by both paths.
        let bad = fast.replace("10000", "0");
        assert!(matches!(
            AgentMessage::parse(&bad),
            Err(WireError::BadSample { .. })
        ));
        let extra = fast.replacen(r#""seq":9"#, r#""seq":9,"x":1"#, 1);
        assert!(matches!(
            AgentMessage::parse(&extra),
            Err(WireError::Json(_))
        ));
        // An unknown field inside a sample too, by both paths.
        for json in [&fast, &late] {
            let extra = json.replacen(r#""t_us":0,"#, r#""t_us":0,"extra":1,"#, 1);
            assert_ne!(&extra, json);
            match AgentMessage::parse(&extra) {
                Err(WireError::Json(m)) => assert!(m.contains("unknown field `extra`"), "{m}"),
                other => panic!("{extra}: {other:?}"),
            }
        }
    }

    #[test]
    fn seq_is_bounded_by_max_seq() {
        let batch = |seq| {
            AgentMessage::Batch(Batch {
                session_id: Uuid::nil(),
                seq,
                samples: vec![sample(0)],
            })
        };
        assert_eq!(limits::MAX_SEQ, 9_007_199_254_740_991);
        let ok = batch(limits::MAX_SEQ);
        assert_eq!(AgentMessage::parse(&ok.to_json()), Ok(ok));
        for seq in [limits::MAX_SEQ + 1, 1 << 63, u64::MAX] {
            let err = AgentMessage::parse(&batch(seq).to_json()).unwrap_err();
            assert_eq!(
                err,
                WireError::SeqTooLarge {
                    field: "batch seq",
                    seq
                }
            );
            assert!(err.to_string().contains("9007199254740991"), "{err}");
        }
        let end = |last_seq| AgentMessage::SessionEnd {
            session_id: Uuid::nil(),
            ended_at_unix_ms: 0,
            last_seq: Some(last_seq),
        };
        assert!(AgentMessage::parse(&end(limits::MAX_SEQ).to_json()).is_ok());
        assert!(matches!(
            AgentMessage::parse(&end(limits::MAX_SEQ + 1).to_json()),
            Err(WireError::SeqTooLarge { .. })
        ));
    }

    #[test]
    fn malformed_inputs_are_errors_not_panics() {
        for bad in [
            "",
            "null",
            "{}",
            r#"{"type":"nope"}"#,
            r#"{"type":"hello"}"#,
            r#"{"type":"hello","protocol_version":-1,"agent_version":"x"}"#,
            r#"{"type":"batch","session_id":"x","seq":0,"samples":[]}"#,
            "\u{0}\u{ffff}",
            // Multi-byte characters around the 64-byte fast-path window.
            "{\"type\":\"batch\",\"session_id\":\"xééééééééééééééééééééééééééééééééééééééé\"}",
        ] {
            assert!(
                matches!(AgentMessage::parse(bad), Err(WireError::Json(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn batch_validation_rejects_bad_samples() {
        let mk = |samples: Vec<Sample>| Batch {
            session_id: Uuid::nil(),
            seq: 7,
            samples,
        };
        assert!(mk(vec![sample(0), sample(10_000)]).validate().is_ok());
        assert!(matches!(
            mk(vec![]).validate(),
            Err(WireError::BatchSize { count: 0, .. })
        ));
        assert!(matches!(
            mk(vec![sample(0); limits::MAX_SAMPLES_PER_BATCH + 1]).validate(),
            Err(WireError::BatchSize { .. })
        ));
        assert!(matches!(
            mk(vec![sample(5), sample(5)]).validate(),
            Err(WireError::BadSample { index: 1, .. })
        ));
        let mut nan = sample(0);
        nan.angles_deg[3] = f32::NAN;
        assert!(mk(vec![nan]).validate().is_err());
        let mut q = sample(0);
        q.orientations[2] = [0.5, 0.0, 0.0, 0.0];
        assert!(mk(vec![q]).validate().is_err());
    }

    #[test]
    fn set_marks_and_pain_parse_and_validate() {
        let sid = Uuid::nil();
        let start = AgentMessage::SetStart(SetStart {
            session_id: sid,
            set_index: 2,
            exercise: ExerciseId::ElbowFlexion,
            side: Side::Left,
            t_us: 61_000_000,
            plan: Some(SetPlan {
                prescription_id: sid,
                item_index: 1,
                set_number: 1,
                sets: 3,
                repetitions: 10,
                goal_deg: 120.0,
                tolerance_deg: 5.0,
            }),
        });
        let json = start.to_json();
        assert!(
            json.starts_with(r#"{"type":"set_start","session_id":"#),
            "{json}"
        );
        assert!(json.contains(r#""exercise":"elbow_flexion""#), "{json}");
        assert_eq!(AgentMessage::parse(&json).unwrap(), start);
        let end = AgentMessage::SetEnd(SetEnd {
            session_id: sid,
            set_index: 2,
            t_us: 90_000_000,
            repetitions: 10,
        });
        assert_eq!(AgentMessage::parse(&end.to_json()).unwrap(), end);
        let pain = format!(r#"{{"type":"pain","session_id":"{sid}","phase":"after","score":3}}"#);
        match AgentMessage::parse(&pain).unwrap() {
            AgentMessage::Pain(p) => assert_eq!((p.phase, p.score.value()), (PainPhase::After, 3)),
            other => panic!("{other:?}"),
        }
        // Out of range, unknown exercise, set_number 0: malformed, never a panic.
        for bad in [
            pain.replace(r#""score":3"#, r#""score":11"#),
            json.replace("elbow_flexion", "elbow_wiggle"),
            json.replace(r#""set_number":1"#, r#""set_number":0"#),
            json.replace(r#""t_us":61000000"#, r#""t_us":-1"#),
        ] {
            assert!(AgentMessage::parse(&bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn versions_and_binary_negotiation() {
        assert_eq!(PROTOCOL_VERSION, 4);
        assert_eq!(SUPPORTED_VERSIONS, &[1, 2, 3, 4]);
        assert!(!binary_batches_allowed(0));
        assert!(!binary_batches_allowed(1));
        assert!(binary_batches_allowed(2));
        assert!(binary_batches_allowed(3));
        assert!(binary_batches_allowed(4));
        assert!(!binary_batches_allowed(5));
        // A binary frame that is not a batch at all gets a typed error, not a JSON one.
        assert_eq!(
            AgentMessage::parse_binary(br#"{"type":"hello"}"#),
            Err(WireError::Binary(binary::BinaryError::TooShort { len: 16 }))
        );
        assert_eq!(
            AgentMessage::parse_binary(br#"{"type":"hello","protocol_version":2}"#),
            Err(WireError::Binary(binary::BinaryError::Magic {
                found: [b'{', b'"']
            }))
        );
    }

    #[test]
    fn pairing_code_parses_human_forms() {
        let code = PairingCode::from_random([0, 1, 2, 3, 28, 29, 30, 31]);
        assert_eq!(code.to_string(), "0123-WXYZ");
        assert_eq!("0123-wxyz".parse::<PairingCode>(), Ok(code.clone()));
        assert_eq!(" 0123wxyz ".parse::<PairingCode>(), Ok(code.clone()));
        // Crockford look-alikes: O -> 0, I and L -> 1.
        assert_eq!("OI23-WXYZ".parse::<PairingCode>(), Ok(code.clone()));
        assert_eq!("OL23-WXYZ".parse::<PairingCode>(), Ok(code));
        for bad in [
            "",
            "0123-WXY",
            "0123-WXYZZ",
            "0123-WXYU",
            "01-23-WXYZ",
            "0123-WXY!",
        ] {
            assert!(bad.parse::<PairingCode>().is_err(), "{bad}");
        }
    }

    #[test]
    fn session_start_validation() {
        let ok = SessionStart {
            session_id: Uuid::nil(),
            side: Side::Left,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: 0,
            sample_rate_hz: 100.0,
            calibration_quality: 0.9,
        };
        assert!(ok.validate().is_ok());
        let mut bad = ok.clone();
        bad.sample_rate_hz = 0.0;
        assert!(bad.validate().is_err());
        let mut bad = ok.clone();
        bad.calibration_quality = 1.5;
        assert!(bad.validate().is_err());
        let mut bad = ok.clone();
        bad.exercise = String::new();
        assert!(bad.validate().is_err());
        let mut bad = ok;
        bad.exercise = "elbow\u{0}flexion".into();
        assert!(
            matches!(bad.validate(), Err(WireError::BadSessionStart(m)) if m.contains("control"))
        );
    }
}
