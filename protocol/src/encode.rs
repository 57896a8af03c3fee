//! Frame encoder: writes `COBS(version, type, payload, crc16_le) 0x00` straight into the
//! caller's buffer in one pass (COBS and CRC computed on the fly, no intermediate buffer),
//! so the firmware needs only one transmit buffer of the frame's wire length.

use core::fmt;

use crate::{CRC_INIT, Frame};
use crate::{
    FrameType, HelloHeader, MAX_SENSORS, PROTOCOL_VERSION, SAMPLE_PAYLOAD_LEN, SAMPLE_WIRE_LEN,
    STATUS_PAYLOAD_LEN, STATUS_WIRE_LEN, Sample, SensorSlot, Status, crc16_update,
    hello_payload_len, wire_len_max,
};

/// Why a frame could not be encoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    /// The output buffer is shorter than the frame's largest wire length.
    BufferTooSmall {
        /// Bytes the frame may need (its worst-case wire length).
        needed: usize,
        /// Bytes the buffer has.
        available: usize,
    },
    /// A hello cannot announce more than [`MAX_SENSORS`] sensors.
    TooManySensors {
        /// Sensors that were passed.
        count: usize,
    },
}

impl fmt::Display for EncodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EncodeError::BufferTooSmall { needed, available } => write!(
                f,
                "output buffer holds {available} bytes but the frame may need {needed}: \
                 size it with telearm_protocol::MAX_FRAME_LEN"
            ),
            EncodeError::TooManySensors { count } => write!(
                f,
                "hello lists {count} sensors but at most {MAX_SENSORS} fit \
                 (8 multiplexers x 8 channels)"
            ),
        }
    }
}

impl core::error::Error for EncodeError {}

/// One-pass COBS + CRC writer. The caller checks the buffer length up front against the
/// frame's worst-case wire length; writes past the end are dropped (never a panic).
struct FrameWriter<'a> {
    out: &'a mut [u8],
    /// Next free byte.
    pos: usize,
    /// Where the code byte of the open COBS block goes.
    code_idx: usize,
    /// Code of the open block: 1 + data bytes in it.
    code: u8,
    /// The block before the open one was a full 0xFF block and the open one is still empty:
    /// if the frame ends here, the empty block is not emitted (minimal COBS).
    after_full_block: bool,
    crc: u16,
}

impl<'a> FrameWriter<'a> {
    #[inline]
    fn new(out: &'a mut [u8], frame_type: FrameType) -> Self {
        let mut w = FrameWriter {
            out,
            pos: 1,
            code_idx: 0,
            code: 1,
            after_full_block: false,
            crc: CRC_INIT,
        };
        w.u8(PROTOCOL_VERSION);
        w.u8(frame_type as u8);
        w
    }

    #[inline]
    fn set(&mut self, idx: usize, value: u8) {
        if let Some(slot) = self.out.get_mut(idx) {
            *slot = value;
        }
    }

    /// COBS-stuffs one raw byte (no CRC).
    #[inline]
    fn stuff(&mut self, byte: u8) {
        self.after_full_block = false;
        if byte == 0 {
            self.set(self.code_idx, self.code);
            self.code_idx = self.pos;
            self.pos += 1;
            self.code = 1;
        } else {
            self.set(self.pos, byte);
            self.pos += 1;
            self.code += 1;
            if self.code == 0xFF {
                self.set(self.code_idx, 0xFF);
                self.code_idx = self.pos;
                self.pos += 1;
                self.code = 1;
                self.after_full_block = true;
            }
        }
    }

    /// One byte of the CRC-protected part (version, type, payload).
    #[inline]
    fn u8(&mut self, byte: u8) {
        self.crc = crc16_update(self.crc, byte);
        self.stuff(byte);
    }

    #[inline]
    fn bytes(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.u8(b);
        }
    }

    #[inline]
    fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    #[inline]
    fn i16x3(&mut self, v: &[i16; 3]) {
        for &x in v {
            self.bytes(&x.to_le_bytes());
        }
    }

    #[inline]
    fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    #[inline]
    fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends the CRC, closes the last block and writes the delimiter; returns the length.
    #[inline]
    fn finish(mut self) -> usize {
        let [lo, hi] = self.crc.to_le_bytes();
        self.stuff(lo);
        self.stuff(hi);
        if self.after_full_block {
            // The frame ended exactly on a full block: its reserved code byte is not needed.
            self.pos -= 1;
        } else {
            self.set(self.code_idx, self.code);
        }
        self.set(self.pos, 0x00);
        self.pos + 1
    }
}

#[inline]
fn check_len(out: &[u8], needed: usize) -> Result<(), EncodeError> {
    if out.len() < needed {
        Err(EncodeError::BufferTooSmall {
            needed,
            available: out.len(),
        })
    } else {
        Ok(())
    }
}

/// Encodes a sample frame; always writes [`SAMPLE_WIRE_LEN`] bytes.
pub fn encode_sample(sample: &Sample, out: &mut [u8]) -> Result<usize, EncodeError> {
    check_len(out, SAMPLE_WIRE_LEN)?;
    let mut w = FrameWriter::new(out, FrameType::Sample);
    w.u32(sample.seq);
    w.u32(sample.t_us);
    w.u8(sample.sensor_index);
    w.i16x3(&sample.gyro);
    w.i16x3(&sample.accel);
    w.i16x3(&sample.mag);
    w.u8(sample.flags);
    debug_assert_eq!(SAMPLE_PAYLOAD_LEN, 28);
    Ok(w.finish())
}

/// Encodes a status frame; always writes [`STATUS_WIRE_LEN`] bytes.
pub fn encode_status(status: &Status, out: &mut [u8]) -> Result<usize, EncodeError> {
    check_len(out, STATUS_WIRE_LEN)?;
    let mut w = FrameWriter::new(out, FrameType::Status);
    w.u32(status.t_us);
    w.u8(status.event as u8);
    w.u8(status.sensor_index);
    w.u64(status.present_mask);
    w.u32(status.i2c_errors);
    w.u32(status.dropped_samples);
    debug_assert_eq!(STATUS_PAYLOAD_LEN, 22);
    Ok(w.finish())
}

/// Encodes a hello frame from its fixed fields and the active sensor map (`sensors.len()`
/// becomes `sensor_count`). `out` must hold [`crate::hello_wire_len_max`]`(sensors.len())`
/// bytes (27 + 7 n for n <= 32 sensors).
pub fn encode_hello(
    header: &HelloHeader,
    sensors: &[SensorSlot],
    out: &mut [u8],
) -> Result<usize, EncodeError> {
    if sensors.len() > MAX_SENSORS {
        return Err(EncodeError::TooManySensors {
            count: sensors.len(),
        });
    }
    check_len(out, wire_len_max(hello_payload_len(sensors.len())))?;
    let mut w = FrameWriter::new(out, FrameType::Hello);
    w.bytes(&header.firmware_version);
    w.u8(header.board as u8);
    w.u64(header.device_id);
    w.u16(header.gyro_full_scale_dps);
    w.u8(header.accel_full_scale_g);
    w.u8(header.mag_bits);
    w.u16(header.sample_rate_hz);
    w.u8(header.mag_rate_hz);
    w.u8(header.dlpf_cfg);
    // Cannot truncate: checked against MAX_SENSORS (64) above.
    w.u8(sensors.len() as u8);
    for slot in sensors {
        w.u8(slot.sensor_index);
        w.u8(slot.mux_address);
        w.u8(slot.mux_channel);
        w.u8(slot.imu_address);
        w.bytes(&slot.mag_asa);
    }
    Ok(w.finish())
}

/// Encodes any frame into `out` (at least [`crate::MAX_FRAME_LEN`] bytes always suffice);
/// returns the number of bytes written, delimiter included.
pub fn encode(frame: &Frame, out: &mut [u8]) -> Result<usize, EncodeError> {
    match frame {
        Frame::Sample(s) => encode_sample(s, out),
        Frame::Status(s) => encode_status(s, out),
        Frame::Hello(h) => {
            let count = usize::from(h.sensor_count);
            match h.sensors.get(..count) {
                Some(active) => encode_hello(&h.header(), active, out),
                None => Err(EncodeError::TooManySensors { count }),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// COBS as written in Cheshire & Baker (1999), minimal form: a frame that ends exactly
    /// on a full 254-byte block gets no trailing empty block.
    fn reference_cobs(raw: &[u8], out: &mut [u8]) -> usize {
        let mut n = 0;
        let mut block: [u8; 254] = [0; 254];
        let mut blen = 0;
        let mut ended_full = false;
        for &b in raw {
            ended_full = false;
            if b == 0 {
                out[n] = blen as u8 + 1;
                out[n + 1..n + 1 + blen].copy_from_slice(&block[..blen]);
                n += 1 + blen;
                blen = 0;
            } else {
                block[blen] = b;
                blen += 1;
                if blen == 254 {
                    out[n] = 0xFF;
                    out[n + 1..n + 255].copy_from_slice(&block);
                    n += 255;
                    blen = 0;
                    ended_full = true;
                }
            }
        }
        if !ended_full {
            out[n] = blen as u8 + 1;
            out[n + 1..n + 1 + blen].copy_from_slice(&block[..blen]);
            n += 1 + blen;
        }
        out[n] = 0;
        n + 1
    }

    fn writer_cobs(raw: &[u8], out: &mut [u8]) -> usize {
        let mut w = FrameWriter {
            out,
            pos: 1,
            code_idx: 0,
            code: 1,
            after_full_block: false,
            crc: CRC_INIT,
        };
        for &b in raw {
            w.stuff(b);
        }
        // finish() stuffs the CRC first; close the blocks the same way without it.
        if w.after_full_block {
            w.pos -= 1;
        } else {
            w.set(w.code_idx, w.code);
        }
        w.set(w.pos, 0);
        w.pos + 1
    }

    #[test]
    fn stuffing_matches_reference_around_block_boundaries() {
        let mut a = [0u8; 2048];
        let mut b = [0u8; 2048];
        for len in 1..=800usize {
            // All non-zero (full blocks at 254, 508, 762), a zero at the end, a zero
            // right after each full block, and every 7th byte zero.
            let patterns: [&dyn Fn(usize) -> u8; 4] = [
                &|i| (i % 255 + 1) as u8,
                &|i| if i + 1 == len { 0 } else { 0x42 },
                &|i| if i % 255 == 254 { 0 } else { 0x42 },
                &|i| if i % 7 == 0 { 0 } else { i as u8 | 1 },
            ];
            for p in patterns {
                let raw: [u8; 800] = core::array::from_fn(p);
                let raw = &raw[..len];
                let na = reference_cobs(raw, &mut a);
                let nb = writer_cobs(raw, &mut b);
                assert_eq!(&a[..na], &b[..nb], "len {len}");
                assert!(nb <= crate::cobs_max_len(len) + 1);
            }
        }
    }
}
