//! Incremental frame decoder: COBS-decodes bytes as they arrive into a fixed buffer and
//! checks the frame at each 0x00 delimiter. Garbage or a cut frame costs at most the frame
//! it is in: decoding restarts at the next delimiter.

use core::fmt;

use crate::{
    BoardKind, FRAME_CRC_LEN, FRAME_HEADER_LEN, Frame, FrameType, HELLO_HEADER_PAYLOAD_LEN, Hello,
    MAX_RAW_FRAME_LEN, MAX_SENSORS, MIN_RAW_FRAME_LEN, PROTOCOL_VERSION, SAMPLE_PAYLOAD_LEN,
    STATUS_PAYLOAD_LEN, Sample, SensorSlot, Status, StatusEvent, crc16, hello_payload_len,
};

/// Why the bytes between two delimiters did not make a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeError {
    /// A delimiter arrived inside a COBS block: the frame was cut (port opened mid-frame,
    /// lost bytes, board reset).
    Truncated,
    /// Fewer decoded bytes than version + type + CRC.
    TooShort {
        /// Decoded bytes.
        len: usize,
    },
    /// The CRC does not match: bytes were corrupted on the link.
    Crc {
        /// CRC carried by the frame.
        received: u16,
        /// CRC computed over the frame's bytes.
        computed: u16,
    },
    /// Intact frame of another protocol version.
    UnknownVersion {
        /// The frame's version byte.
        version: u8,
    },
    /// Intact frame of a type this version does not define.
    UnknownType {
        /// The frame's type byte.
        frame_type: u8,
    },
    /// More bytes than the largest frame before a delimiter (garbage, or no delimiters).
    Oversize,
    /// Intact frame whose payload length does not match its type.
    Length {
        /// The frame's type.
        frame_type: FrameType,
        /// Payload bytes received.
        len: usize,
        /// Payload bytes this type (and, for a hello, its sensor count) needs.
        expected: usize,
    },
    /// Intact frame with a field value outside its range.
    InvalidField {
        /// The frame's type.
        frame_type: FrameType,
        /// Offset of the field in the payload.
        offset: usize,
        /// The offending byte.
        value: u8,
    },
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DecodeError::Truncated => write!(
                f,
                "frame cut short (normal right after opening the port or a board reset; \
                 if frequent, check the cable and baud rate)"
            ),
            DecodeError::TooShort { len } => {
                write!(
                    f,
                    "frame of {len} bytes is shorter than any valid frame (line noise)"
                )
            }
            DecodeError::Crc { received, computed } => write!(
                f,
                "CRC mismatch (frame says {received:#06x}, bytes give {computed:#06x}): \
                 corrupted on the link; if frequent, check the cable and baud rate"
            ),
            DecodeError::UnknownVersion { version } => write!(
                f,
                "frame of protocol version {version}, this side speaks version \
                 {PROTOCOL_VERSION}: update the agent or the firmware so both match"
            ),
            DecodeError::UnknownType { frame_type } => write!(
                f,
                "unknown frame type {frame_type} in protocol version {PROTOCOL_VERSION}: \
                 the firmware is newer or broken; update the agent"
            ),
            DecodeError::Oversize => write!(
                f,
                "more than {MAX_RAW_FRAME_LEN} bytes without a frame delimiter: \
                 not a telearm board, or the wrong baud rate"
            ),
            DecodeError::Length {
                frame_type,
                len,
                expected,
            } => write!(
                f,
                "{frame_type:?} frame with a {len}-byte payload, expected {expected}: \
                 firmware and agent disagree on the format; update both"
            ),
            DecodeError::InvalidField {
                frame_type,
                offset,
                value,
            } => write!(
                f,
                "{frame_type:?} frame has invalid value {value} at payload offset {offset}: \
                 firmware and agent disagree on the format; update both"
            ),
        }
    }
}

impl core::error::Error for DecodeError {}

/// What a [`Decoder`] saw since it was created. Every non-empty run of bytes between two
/// delimiters ends in exactly one of `frames` or the error counters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct DecoderStats {
    /// Frames decoded.
    pub frames: u64,
    /// Frames rejected for a CRC mismatch.
    pub crc_errors: u64,
    /// Cut frames and frames shorter than version + type + CRC ([`DecodeError::Truncated`],
    /// [`DecodeError::TooShort`]).
    pub framing_errors: u64,
    /// Intact frames of another protocol version.
    pub unknown_versions: u64,
    /// Intact frames of an unknown type.
    pub unknown_types: u64,
    /// Runs longer than the largest frame.
    pub oversize: u64,
    /// Intact frames with a payload length that does not fit their type.
    pub length_errors: u64,
    /// Intact frames with an out-of-range field.
    pub invalid_fields: u64,
    /// All bytes pushed in.
    pub bytes_in: u64,
    /// Bytes (delimiters excluded) of all rejected runs.
    pub bytes_discarded: u64,
}

impl DecoderStats {
    /// Runs rejected for any reason.
    pub const fn rejected(&self) -> u64 {
        self.crc_errors
            + self.framing_errors
            + self.unknown_versions
            + self.unknown_types
            + self.oversize
            + self.length_errors
            + self.invalid_fields
    }

    fn count(&mut self, result: &Result<Frame, DecodeError>, run_len: usize) {
        let counter = match result {
            Ok(_) => {
                self.frames += 1;
                return;
            }
            Err(DecodeError::Truncated | DecodeError::TooShort { .. }) => &mut self.framing_errors,
            Err(DecodeError::Crc { .. }) => &mut self.crc_errors,
            Err(DecodeError::UnknownVersion { .. }) => &mut self.unknown_versions,
            Err(DecodeError::UnknownType { .. }) => &mut self.unknown_types,
            Err(DecodeError::Oversize) => &mut self.oversize,
            Err(DecodeError::Length { .. }) => &mut self.length_errors,
            Err(DecodeError::InvalidField { .. }) => &mut self.invalid_fields,
        };
        *counter += 1;
        self.bytes_discarded += run_len as u64;
    }
}

/// Streaming decoder. Feed it the serial byte stream in chunks of any size; it calls back
/// once per delimiter-terminated run with the frame or the reason it was rejected. Holds one
/// [`MAX_RAW_FRAME_LEN`]-byte buffer; never allocates, never panics.
#[derive(Clone)]
pub struct Decoder {
    buf: [u8; MAX_RAW_FRAME_LEN],
    /// Decoded bytes in `buf`.
    len: usize,
    /// Data bytes left in the current COBS block; 0 = the next byte is a code byte.
    block_left: u8,
    /// Code byte of the current block, 0 before the first block of a run.
    block_code: u8,
    /// Encoded bytes of the current run (for `bytes_discarded`).
    run_len: usize,
    /// The current run exceeded the buffer: skip to the next delimiter.
    overflow: bool,
    stats: DecoderStats,
}

impl Default for Decoder {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for Decoder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Decoder")
            .field("pending_bytes", &self.run_len)
            .field("stats", &self.stats)
            .finish()
    }
}

impl Decoder {
    /// A decoder waiting for the start of a frame. A stream picked up mid-frame yields one
    /// error for the partial frame, then frames.
    pub const fn new() -> Self {
        Decoder {
            buf: [0; MAX_RAW_FRAME_LEN],
            len: 0,
            block_left: 0,
            block_code: 0,
            run_len: 0,
            overflow: false,
            stats: DecoderStats {
                frames: 0,
                crc_errors: 0,
                framing_errors: 0,
                unknown_versions: 0,
                unknown_types: 0,
                oversize: 0,
                length_errors: 0,
                invalid_fields: 0,
                bytes_in: 0,
                bytes_discarded: 0,
            },
        }
    }

    /// Counters since creation.
    pub const fn stats(&self) -> &DecoderStats {
        &self.stats
    }

    /// Bytes of an unfinished run (received since the last delimiter).
    pub const fn pending_len(&self) -> usize {
        self.run_len
    }

    /// Drops any unfinished run (e.g. after reopening the port); counters are kept.
    pub fn reset(&mut self) {
        self.clear_run();
    }

    fn clear_run(&mut self) {
        self.len = 0;
        self.block_left = 0;
        self.block_code = 0;
        self.run_len = 0;
        self.overflow = false;
    }

    #[inline]
    fn append(&mut self, byte: u8) {
        match self.buf.get_mut(self.len) {
            Some(slot) => {
                *slot = byte;
                self.len += 1;
            }
            None => self.overflow = true,
        }
    }

    /// COBS-decodes one non-delimiter byte of the current run.
    #[inline]
    fn absorb(&mut self, byte: u8) {
        self.run_len += 1;
        if self.overflow {
            return;
        }
        if self.block_left == 0 {
            // A code byte. The block before it (if any) ended in an implicit zero unless it
            // was a full 0xFF block; the last block of a run never does.
            if self.block_code != 0 && self.block_code != 0xFF {
                self.append(0);
            }
            self.block_code = byte;
            self.block_left = byte - 1;
        } else {
            self.append(byte);
            self.block_left -= 1;
        }
    }

    /// Ends the current run at a delimiter: `None` for an empty run (back-to-back
    /// delimiters are allowed as idle filler).
    fn end_run(&mut self) -> Option<Result<Frame, DecodeError>> {
        if self.run_len == 0 {
            return None;
        }
        let result = if self.overflow {
            Err(DecodeError::Oversize)
        } else if self.block_left != 0 {
            Err(DecodeError::Truncated)
        } else {
            parse_raw(self.buf.get(..self.len).unwrap_or(&[]))
        };
        self.stats.count(&result, self.run_len);
        self.clear_run();
        Some(result)
    }

    /// Feeds one byte; returns the outcome of the run it ends, if it is a delimiter.
    pub fn feed(&mut self, byte: u8) -> Option<Result<Frame, DecodeError>> {
        self.stats.bytes_in += 1;
        if byte == 0 {
            self.end_run()
        } else {
            self.absorb(byte);
            None
        }
    }

    /// Feeds a chunk of the stream (any size, frames may straddle chunks) and calls
    /// `on_frame` for every run it completes, in order.
    pub fn push(&mut self, bytes: &[u8], mut on_frame: impl FnMut(Result<Frame, DecodeError>)) {
        self.stats.bytes_in += bytes.len() as u64;
        for &byte in bytes {
            if byte == 0 {
                if let Some(result) = self.end_run() {
                    on_frame(result);
                }
            } else {
                self.absorb(byte);
            }
        }
    }
}

/// Decodes one frame from its wire bytes: the COBS body, with or without the trailing
/// delimiter; bytes after a first delimiter are ignored.
pub fn decode_one(wire: &[u8]) -> Result<Frame, DecodeError> {
    let mut decoder = Decoder::new();
    let body = match wire.iter().position(|&b| b == 0) {
        Some(end) => wire.get(..end).unwrap_or(wire),
        None => wire,
    };
    if body.is_empty() {
        return Err(DecodeError::TooShort { len: 0 });
    }
    for &b in body {
        decoder.absorb(b);
    }
    decoder
        .end_run()
        .unwrap_or(Err(DecodeError::TooShort { len: 0 }))
}

/// Little-endian field reader over a payload whose length was checked; out-of-range reads
/// give zeros instead of panicking.
struct Fields<'a> {
    p: &'a [u8],
    at: usize,
}

impl Fields<'_> {
    #[inline]
    fn array<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        if let Some(src) = self.p.get(self.at..self.at + N) {
            out.copy_from_slice(src);
        }
        self.at += N;
        out
    }
    #[inline]
    fn u8(&mut self) -> u8 {
        let [b] = self.array::<1>();
        b
    }
    #[inline]
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.array())
    }
    #[inline]
    fn i16x3(&mut self) -> [i16; 3] {
        [
            i16::from_le_bytes(self.array()),
            i16::from_le_bytes(self.array()),
            i16::from_le_bytes(self.array()),
        ]
    }
    #[inline]
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.array())
    }
    #[inline]
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.array())
    }
}

/// Checks and parses one decoded frame (version .. CRC). CRC first, so that version and
/// type errors are only reported for intact frames.
fn parse_raw(raw: &[u8]) -> Result<Frame, DecodeError> {
    if raw.len() < MIN_RAW_FRAME_LEN {
        return Err(DecodeError::TooShort { len: raw.len() });
    }
    let (body, crc_bytes) = raw.split_at(raw.len() - FRAME_CRC_LEN);
    let received = match crc_bytes {
        [lo, hi] => u16::from_le_bytes([*lo, *hi]),
        _ => 0,
    };
    let computed = crc16(body);
    if received != computed {
        return Err(DecodeError::Crc { received, computed });
    }
    let (header, payload) = body.split_at(FRAME_HEADER_LEN);
    let (version, type_byte) = match header {
        [v, t] => (*v, *t),
        _ => (0, 0),
    };
    if version != PROTOCOL_VERSION {
        return Err(DecodeError::UnknownVersion { version });
    }
    let frame_type = FrameType::from_u8(type_byte).ok_or(DecodeError::UnknownType {
        frame_type: type_byte,
    })?;
    let expect_len = |expected: usize| {
        if payload.len() == expected {
            Ok(())
        } else {
            Err(DecodeError::Length {
                frame_type,
                len: payload.len(),
                expected,
            })
        }
    };
    let mut f = Fields { p: payload, at: 0 };
    match frame_type {
        FrameType::Sample => {
            expect_len(SAMPLE_PAYLOAD_LEN)?;
            Ok(Frame::Sample(Sample {
                seq: f.u32(),
                t_us: f.u32(),
                sensor_index: f.u8(),
                gyro: f.i16x3(),
                accel: f.i16x3(),
                mag: f.i16x3(),
                flags: f.u8(),
            }))
        }
        FrameType::Status => {
            expect_len(STATUS_PAYLOAD_LEN)?;
            let t_us = f.u32();
            let event_byte = f.u8();
            let event = StatusEvent::from_u8(event_byte).ok_or(DecodeError::InvalidField {
                frame_type,
                offset: 4,
                value: event_byte,
            })?;
            Ok(Frame::Status(Status {
                t_us,
                event,
                sensor_index: f.u8(),
                present_mask: f.u64(),
                i2c_errors: f.u32(),
                dropped_samples: f.u32(),
            }))
        }
        FrameType::Hello => parse_hello(payload, expect_len),
    }
}

fn parse_hello(
    payload: &[u8],
    expect_len: impl Fn(usize) -> Result<(), DecodeError>,
) -> Result<Frame, DecodeError> {
    if payload.len() < HELLO_HEADER_PAYLOAD_LEN {
        expect_len(HELLO_HEADER_PAYLOAD_LEN)?;
    }
    let count_offset = HELLO_HEADER_PAYLOAD_LEN - 1;
    let sensor_count = payload.get(count_offset).copied().unwrap_or(0);
    if usize::from(sensor_count) > MAX_SENSORS {
        return Err(DecodeError::InvalidField {
            frame_type: FrameType::Hello,
            offset: count_offset,
            value: sensor_count,
        });
    }
    expect_len(hello_payload_len(usize::from(sensor_count)))?;
    let mut f = Fields { p: payload, at: 0 };
    let mut hello = Hello {
        firmware_version: f.array(),
        board: BoardKind::from_u8(f.u8()),
        device_id: f.u64(),
        gyro_full_scale_dps: f.u16(),
        accel_full_scale_g: f.u8(),
        mag_bits: f.u8(),
        sample_rate_hz: f.u16(),
        mag_rate_hz: f.u8(),
        dlpf_cfg: f.u8(),
        sensor_count: f.u8(),
        sensors: [SensorSlot::default(); MAX_SENSORS],
    };
    for slot in hello.sensors.iter_mut().take(usize::from(sensor_count)) {
        *slot = SensorSlot {
            sensor_index: f.u8(),
            mux_address: f.u8(),
            mux_channel: f.u8(),
            imu_address: f.u8(),
            mag_asa: f.array(),
        };
    }
    debug_assert_eq!(f.at, payload.len());
    Ok(Frame::Hello(hello))
}
