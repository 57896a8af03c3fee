//! Binary batch frames (protocol version 2 and later): the same [`Batch`] as the JSON
//! `batch` message, as one WebSocket **binary** message of fixed-size little-endian fields.
//!
//! Why: a JSON batch costs about 250 bytes and 23 float parses per sample; this frame is
//! 100 bytes per sample and decodes with plain loads, bit-exact (every `f32` and `i64`
//! arrives unchanged, so the server stores exactly what a JSON batch of the same values
//! would give). Layout (docs/ingest-protocol.md, section "Binary batch frames"):
//!
//! ```text
//! offset  size  field
//!      0     2  magic "TB" (0x54 0x42)
//!      2     1  layout version, 1 (LAYOUT_VERSION)
//!      3     1  flags, 0 (reserved)
//!      4     2  n: samples in the frame, u16, 1..=1000 (limits::MAX_SAMPLES_PER_BATCH)
//!      6     2  reserved, 0
//!      8    16  session_id, UUID bytes in RFC 4122 order (as `Uuid::as_bytes`)
//!     24     8  seq, u64
//!     32 100*n  samples, each:
//!                 +0   8  t_us, i64
//!                 +8  28  angles_deg, 7 x f32, Joint::ALL order
//!                +36  64  orientations, 4 x [w, x, y, z] f32, Segment::ALL order
//! ```
//!
//! The frame length must be exactly `32 + 100 n` ([`frame_len`]). Decoding checks the
//! header and length first, then runs [`Batch::validate`] (finite angles within +-360,
//! unit quaternions, increasing `t_us`), so a binary batch is refused for exactly the
//! reasons a JSON one is.

use uuid::Uuid;

use crate::{Batch, JOINT_COUNT, SEGMENT_COUNT, Sample, WireError, limits};

/// First two bytes of every binary batch frame ("TB", telearm batch).
pub const MAGIC: [u8; 2] = *b"TB";
/// Layout version of the frame described here (byte 2).
pub const LAYOUT_VERSION: u8 = 1;
/// Bytes before the first sample.
pub const HEADER_BYTES: usize = 32;
/// Bytes per sample: t_us (8) + 7 angles (28) + 16 quaternion components (64).
pub const SAMPLE_BYTES: usize = 8 + 4 * JOINT_COUNT + 16 * SEGMENT_COUNT;
/// Largest valid frame (a batch of [`limits::MAX_SAMPLES_PER_BATCH`] samples).
pub const MAX_FRAME_BYTES: usize = HEADER_BYTES + SAMPLE_BYTES * limits::MAX_SAMPLES_PER_BATCH;

// The largest frame must pass the server's message size limit.
const _: () = assert!(MAX_FRAME_BYTES <= limits::MAX_MESSAGE_BYTES);

/// Length in bytes of a frame holding `samples` samples.
pub const fn frame_len(samples: usize) -> usize {
    HEADER_BYTES + SAMPLE_BYTES * samples
}

/// Why a binary frame was refused before its samples were looked at.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BinaryError {
    /// Fewer bytes than the 32-byte header.
    #[error("binary frame of {len} bytes is shorter than the {HEADER_BYTES}-byte header")]
    TooShort {
        /// Bytes received.
        len: usize,
    },
    /// The first two bytes are not "TB".
    #[error("binary frame starts with {found:02x?}, not the batch magic \"TB\"")]
    Magic {
        /// The first two bytes.
        found: [u8; 2],
    },
    /// A layout version this build does not know.
    #[error(
        "binary frame layout version {found} is not supported (this build reads {LAYOUT_VERSION}); update the agent or the server"
    )]
    LayoutVersion {
        /// Byte 2 of the frame.
        found: u8,
    },
    /// Flags (byte 3) or reserved bytes (6..8) are not zero.
    #[error("binary frame has non-zero reserved bytes (flags {flags}, reserved {reserved})")]
    Reserved {
        /// Byte 3.
        flags: u8,
        /// Bytes 6..8 as a little-endian u16.
        reserved: u16,
    },
    /// The frame length is not `32 + 100 n` for the `n` in its header (truncated or with
    /// trailing bytes).
    #[error(
        "binary batch frame declares {count} samples, so {expected} bytes, but has {found} bytes"
    )]
    Length {
        /// `n` from the header.
        count: usize,
        /// `32 + 100 n`.
        expected: usize,
        /// Bytes received.
        found: usize,
    },
}

/// Little-endian reader over a frame whose length was checked; an out-of-range read is an
/// error instead of a panic (it cannot happen after the length check, but costs nothing).
struct Cursor<'a> {
    rest: &'a [u8],
}

impl<'a> Cursor<'a> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], WireError> {
        let len = self.rest.len();
        let (head, rest) = self
            .rest
            .split_first_chunk::<N>()
            .ok_or(WireError::Binary(BinaryError::TooShort { len }))?;
        self.rest = rest;
        Ok(*head)
    }
    fn f32(&mut self) -> Result<f32, WireError> {
        Ok(f32::from_le_bytes(self.take::<4>()?))
    }
}

impl Batch {
    /// Appends this batch as a binary frame to `out` (see the module documentation).
    ///
    /// Refuses (with [`WireError::BatchSize`]) a batch of 0 or more than
    /// [`limits::MAX_SAMPLES_PER_BATCH`] samples, which the server would refuse anyway and
    /// whose count may not fit the 16-bit field. Values are written as they are; the
    /// receiver validates them.
    pub fn write_binary(&self, out: &mut Vec<u8>) -> Result<(), WireError> {
        let count = self.samples.len();
        let n = match u16::try_from(count) {
            Ok(n) if (1..=limits::MAX_SAMPLES_PER_BATCH).contains(&count) => n,
            _ => {
                return Err(WireError::BatchSize {
                    seq: self.seq,
                    count,
                    max: limits::MAX_SAMPLES_PER_BATCH,
                });
            }
        };
        out.reserve(frame_len(count));
        out.extend_from_slice(&MAGIC);
        out.push(LAYOUT_VERSION);
        out.push(0);
        out.extend_from_slice(&n.to_le_bytes());
        out.extend_from_slice(&[0, 0]);
        out.extend_from_slice(self.session_id.as_bytes());
        out.extend_from_slice(&self.seq.to_le_bytes());
        for s in &self.samples {
            out.extend_from_slice(&s.t_us.to_le_bytes());
            for a in s.angles_deg {
                out.extend_from_slice(&a.to_le_bytes());
            }
            for q in s.orientations {
                for c in q {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        Ok(())
    }

    /// This batch as a binary frame, to send as one WebSocket binary message on a
    /// connection whose hello announced protocol version 2 or later
    /// ([`crate::binary_batches_allowed`]).
    pub fn to_binary(&self) -> Result<Vec<u8>, WireError> {
        let mut out = Vec::with_capacity(frame_len(self.samples.len()));
        self.write_binary(&mut out)?;
        Ok(out)
    }

    /// Decodes and validates one binary frame. Never panics on any input: a wrong header
    /// or length is a [`WireError::Binary`], a bad count a [`WireError::BatchSize`], bad
    /// values a [`WireError::BadSample`] (the same checks as [`Batch::validate`]).
    pub fn from_binary(frame: &[u8]) -> Result<Batch, WireError> {
        let (header, body) = frame
            .split_first_chunk::<HEADER_BYTES>()
            .ok_or(WireError::Binary(BinaryError::TooShort {
                len: frame.len(),
            }))?;
        let mut h = Cursor { rest: header };
        let magic = h.take::<2>()?;
        if magic != MAGIC {
            return Err(BinaryError::Magic { found: magic }.into());
        }
        let [version, flags] = h.take::<2>()?;
        if version != LAYOUT_VERSION {
            return Err(BinaryError::LayoutVersion { found: version }.into());
        }
        let count = usize::from(u16::from_le_bytes(h.take::<2>()?));
        let reserved = u16::from_le_bytes(h.take::<2>()?);
        if flags != 0 || reserved != 0 {
            return Err(BinaryError::Reserved { flags, reserved }.into());
        }
        let session_id = Uuid::from_bytes(h.take::<16>()?);
        let seq = u64::from_le_bytes(h.take::<8>()?);
        if count == 0 || count > limits::MAX_SAMPLES_PER_BATCH {
            return Err(WireError::BatchSize {
                seq,
                count,
                max: limits::MAX_SAMPLES_PER_BATCH,
            });
        }
        if body.len() != SAMPLE_BYTES * count {
            return Err(BinaryError::Length {
                count,
                expected: frame_len(count),
                found: frame.len(),
            }
            .into());
        }
        let mut c = Cursor { rest: body };
        let mut samples = Vec::with_capacity(count);
        for _ in 0..count {
            let t_us = i64::from_le_bytes(c.take::<8>()?);
            let mut angles_deg = [0.0f32; JOINT_COUNT];
            for a in &mut angles_deg {
                *a = c.f32()?;
            }
            let mut orientations = [[0.0f32; 4]; SEGMENT_COUNT];
            for q in &mut orientations {
                for v in q.iter_mut() {
                    *v = c.f32()?;
                }
            }
            samples.push(Sample {
                t_us,
                angles_deg,
                orientations,
            });
        }
        let batch = Batch {
            session_id,
            seq,
            samples,
        };
        batch.validate()?;
        Ok(batch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Two samples whose frame is written out byte by byte below.
    fn two_samples() -> Batch {
        Batch {
            session_id: Uuid::from_bytes([
                0x01, 0x23, 0x45, 0x67, 0x89, 0xab, 0xcd, 0xef, 0x10, 0x32, 0x54, 0x76, 0x98, 0xba,
                0xdc, 0xfe,
            ]),
            seq: 0x0102,
            samples: vec![
                Sample {
                    t_us: 0,
                    angles_deg: [1.0, -2.0, 0.5, 90.0, 0.0, -0.25, 360.0],
                    orientations: [
                        [1.0, 0.0, 0.0, 0.0],
                        [0.0, 1.0, 0.0, 0.0],
                        [0.0, 0.0, -1.0, 0.0],
                        [0.5, 0.5, 0.5, 0.5],
                    ],
                },
                Sample {
                    t_us: 10_000,
                    angles_deg: [0.0; 7],
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                },
            ],
        }
    }

    /// IEEE 754 single precision, little-endian, worked out by hand:
    /// 1.0 = 0x3f800000, -2.0 = 0xc0000000, 0.5 = 0x3f000000, 90.0 = 0x42b40000
    /// (1.40625 * 2^6), -0.25 = 0xbe800000, 360.0 = 0x43b40000 (1.40625 * 2^8),
    /// -1.0 = 0xbf800000.
    fn two_samples_bytes() -> Vec<u8> {
        const ONE: [u8; 4] = [0x00, 0x00, 0x80, 0x3f];
        const ZERO: [u8; 4] = [0; 4];
        const HALF: [u8; 4] = [0x00, 0x00, 0x00, 0x3f];
        let mut v = vec![
            b'T', b'B', 1, 0, // magic, layout version, flags
            2, 0, // n = 2
            0, 0, // reserved
            0x01, 0x23, 0x45, 0x67, 0x89, 0xab, 0xcd, 0xef, 0x10, 0x32, 0x54, 0x76, 0x98, 0xba,
            0xdc, 0xfe, // session id
            0x02, 0x01, 0, 0, 0, 0, 0, 0, // seq 0x0102
        ];
        // Sample 0: t_us = 0.
        v.extend_from_slice(&[0; 8]);
        for a in [
            ONE,
            [0x00, 0x00, 0x00, 0xc0],
            HALF,
            [0x00, 0x00, 0xb4, 0x42],
            ZERO,
            [0x00, 0x00, 0x80, 0xbe],
            [0x00, 0x00, 0xb4, 0x43],
        ] {
            v.extend_from_slice(&a);
        }
        for c in [
            ONE,
            ZERO,
            ZERO,
            ZERO,
            ZERO,
            ONE,
            ZERO,
            ZERO,
            ZERO,
            ZERO,
            [0x00, 0x00, 0x80, 0xbf],
            ZERO,
            HALF,
            HALF,
            HALF,
            HALF,
        ] {
            v.extend_from_slice(&c);
        }
        // Sample 1: t_us = 10000 = 0x2710.
        v.extend_from_slice(&[0x10, 0x27, 0, 0, 0, 0, 0, 0]);
        v.extend_from_slice(&[0; 28]);
        for _ in 0..4 {
            v.extend_from_slice(&ONE);
            v.extend_from_slice(&[0; 12]);
        }
        v
    }

    #[test]
    fn frame_matches_hand_computed_bytes() {
        let bytes = two_samples_bytes();
        assert_eq!(bytes.len(), 232);
        assert_eq!(frame_len(2), 232);
        assert_eq!(SAMPLE_BYTES, 100);
        assert_eq!(two_samples().to_binary().unwrap(), bytes);
        assert_eq!(Batch::from_binary(&bytes), Ok(two_samples()));
    }

    #[test]
    fn largest_batch_fits_the_message_limit() {
        assert_eq!(MAX_FRAME_BYTES, 100_032);
        let mut b = two_samples();
        b.samples = (0..limits::MAX_SAMPLES_PER_BATCH as i64)
            .map(|i| Sample {
                t_us: i * 10_000,
                ..b.samples[1]
            })
            .collect();
        let bytes = b.to_binary().unwrap();
        assert_eq!(bytes.len(), MAX_FRAME_BYTES);
        assert_eq!(Batch::from_binary(&bytes), Ok(b));
    }

    #[test]
    fn encoder_refuses_empty_and_oversized_batches() {
        let mut b = two_samples();
        b.samples.clear();
        assert_eq!(
            b.to_binary(),
            Err(WireError::BatchSize {
                seq: 0x0102,
                count: 0,
                max: 1000
            })
        );
        b.samples = vec![two_samples().samples[1]; 1001];
        assert!(matches!(
            b.to_binary(),
            Err(WireError::BatchSize { count: 1001, .. })
        ));
        // 65536 samples would wrap the 16-bit count to 0 if it were not checked.
        b.samples = vec![two_samples().samples[1]; 65_536];
        assert!(matches!(
            b.to_binary(),
            Err(WireError::BatchSize { count: 65_536, .. })
        ));
    }

    #[test]
    fn truncated_and_padded_frames_are_length_errors() {
        let good = two_samples_bytes();
        for len in [0, 1, 2, 31] {
            assert_eq!(
                Batch::from_binary(&good[..len]),
                Err(WireError::Binary(BinaryError::TooShort { len }))
            );
        }
        for len in [32, 33, 131, 132, 231] {
            assert_eq!(
                Batch::from_binary(&good[..len]),
                Err(WireError::Binary(BinaryError::Length {
                    count: 2,
                    expected: 232,
                    found: len
                })),
                "cut at {len}"
            );
        }
        let mut padded = good.clone();
        padded.push(0);
        assert_eq!(
            Batch::from_binary(&padded),
            Err(WireError::Binary(BinaryError::Length {
                count: 2,
                expected: 232,
                found: 233
            }))
        );
    }

    #[test]
    fn header_errors_are_typed() {
        let good = two_samples_bytes();
        let mut bad = good.clone();
        bad[0] = b'{';
        assert_eq!(
            Batch::from_binary(&bad),
            Err(WireError::Binary(BinaryError::Magic {
                found: [b'{', b'B']
            }))
        );
        let mut bad = good.clone();
        bad[2] = 2;
        assert_eq!(
            Batch::from_binary(&bad),
            Err(WireError::Binary(BinaryError::LayoutVersion { found: 2 }))
        );
        let mut bad = good.clone();
        bad[3] = 0x80;
        assert_eq!(
            Batch::from_binary(&bad),
            Err(WireError::Binary(BinaryError::Reserved {
                flags: 0x80,
                reserved: 0
            }))
        );
        let mut bad = good.clone();
        bad[7] = 1;
        assert_eq!(
            Batch::from_binary(&bad),
            Err(WireError::Binary(BinaryError::Reserved {
                flags: 0,
                reserved: 0x0100
            }))
        );
        // Count 0 and count 1001 (0x03e9) are batch size errors, checked before length.
        let mut bad = good.clone();
        bad[4] = 0;
        assert_eq!(
            Batch::from_binary(&bad),
            Err(WireError::BatchSize {
                seq: 0x0102,
                count: 0,
                max: 1000
            })
        );
        bad[4] = 0xe9;
        bad[5] = 0x03;
        assert!(matches!(
            Batch::from_binary(&bad),
            Err(WireError::BatchSize { count: 1001, .. })
        ));
    }

    #[test]
    fn invalid_values_are_refused_like_json() {
        let good = two_samples_bytes();
        // seq (offset 24) 2^53, one above limits::MAX_SEQ, and 2^63: refused by name.
        for seq in [limits::MAX_SEQ + 1, 1 << 63] {
            let mut big = good.clone();
            big[24..32].copy_from_slice(&seq.to_le_bytes());
            assert_eq!(
                Batch::from_binary(&big),
                Err(WireError::SeqTooLarge {
                    field: "batch seq",
                    seq
                })
            );
        }
        // Sample 1's elbow angle (offset 32 + 100 + 8 + 3 * 4) set to a quiet NaN 0x7fc00000.
        let mut nan = good.clone();
        nan[152..156].copy_from_slice(&[0x00, 0x00, 0xc0, 0x7f]);
        assert!(matches!(
            Batch::from_binary(&nan),
            Err(WireError::BadSample {
                index: 1,
                seq: 0x0102,
                ..
            })
        ));
        // +infinity (0x7f800000) in sample 0's first angle.
        let mut inf = good.clone();
        inf[40..44].copy_from_slice(&[0x00, 0x00, 0x80, 0x7f]);
        assert!(matches!(
            Batch::from_binary(&inf),
            Err(WireError::BadSample { index: 0, .. })
        ));
        // 361 deg = 0x43b48000 is beyond the +-360 limit.
        let mut far = good.clone();
        far[40..44].copy_from_slice(&[0x00, 0x80, 0xb4, 0x43]);
        assert!(matches!(
            Batch::from_binary(&far),
            Err(WireError::BadSample { index: 0, .. })
        ));
        // Sample 1's thorax w (offset 32 + 100 + 36) zeroed: not a unit quaternion.
        let mut q = good.clone();
        q[168..172].copy_from_slice(&[0; 4]);
        assert!(matches!(
            Batch::from_binary(&q),
            Err(WireError::BadSample { index: 1, .. })
        ));
        // Sample 1's t_us equal to sample 0's: time must increase.
        let mut t = good;
        t[132..140].copy_from_slice(&[0; 8]);
        assert!(matches!(
            Batch::from_binary(&t),
            Err(WireError::BadSample { index: 1, .. })
        ));
    }

    fn unit_quat() -> impl Strategy<Value = [f32; 4]> {
        (-1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0, -1.0f32..1.0).prop_filter_map(
            "not normalisable",
            |(w, x, y, z)| {
                let n = (w * w + x * x + y * y + z * z).sqrt();
                (n > 0.1).then(|| [w / n, x / n, y / n, z / n])
            },
        )
    }

    fn valid_batch() -> impl Strategy<Value = Batch> {
        let sample = (
            1i64..1_000_000,
            prop::array::uniform7(-360.0f32..=360.0),
            prop::array::uniform4(unit_quat()),
        );
        (
            any::<[u8; 16]>(),
            0..=limits::MAX_SEQ,
            0i64..i64::MAX / 2,
            prop::collection::vec(sample, 1..=40),
        )
            .prop_map(|(id, seq, t0, raw)| {
                let mut t = t0;
                let samples = raw
                    .into_iter()
                    .map(|(dt, angles_deg, orientations)| {
                        t += dt;
                        Sample {
                            t_us: t,
                            angles_deg,
                            orientations,
                        }
                    })
                    .collect();
                Batch {
                    session_id: Uuid::from_bytes(id),
                    seq,
                    samples,
                }
            })
    }

    proptest! {
        #[test]
        fn valid_batches_round_trip_bit_exactly(b in valid_batch()) {
            let bytes = b.to_binary().unwrap();
            prop_assert_eq!(bytes.len(), frame_len(b.samples.len()));
            let back = Batch::from_binary(&bytes).unwrap();
            // Bit-exact: compare the encodings of both (PartialEq on f32 would also accept
            // -0.0 for 0.0).
            prop_assert_eq!(back.to_binary().unwrap(), bytes);
            prop_assert_eq!(back, b);
        }

        #[test]
        fn binary_and_json_decode_to_the_same_batch(b in valid_batch()) {
            let json = crate::AgentMessage::Batch(b.clone()).to_json();
            let from_json = crate::AgentMessage::parse(&json).unwrap();
            let from_bin = crate::AgentMessage::parse_binary(&b.to_binary().unwrap()).unwrap();
            prop_assert_eq!(from_json, from_bin);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..400)) {
            let _ = Batch::from_binary(&bytes);
        }

        #[test]
        fn any_header_on_a_valid_body_never_panics(
            header in any::<[u8; 8]>(),
            b in valid_batch(),
        ) {
            let mut bytes = b.to_binary().unwrap();
            bytes[..2].copy_from_slice(&MAGIC);
            bytes[2..8].copy_from_slice(&header[2..8]);
            match Batch::from_binary(&bytes) {
                Ok(back) => prop_assert_eq!(back, b),
                Err(WireError::Binary(_) | WireError::BatchSize { .. }) => {}
                Err(e) => prop_assert!(false, "unexpected error {e}"),
            }
        }
    }
}
