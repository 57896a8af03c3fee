//! Compact storage of sample streams: many samples per database row.
//!
//! Format (version 1), all integers little-endian varints (LEB128), signed ones zig-zag:
//!
//! ```text
//! byte 0        format: 1 = plain columns, 2 = the same columns deflated (RFC 1951)
//! varint        n, samples in the chunk
//! columns       1 + 7 + 4 * 4 = 24 columns of n values each, column after column:
//!               t_us, 7 angles (centidegrees), then per segment: smallest-three index,
//!               three components
//! ```
//!
//! Quantisation (the stated precision of replay and exports):
//! - angles: round(deg * 100), i.e. 0.01 deg steps (max error 0.005 deg);
//! - quaternions: "smallest three": the largest-magnitude component is dropped (its index
//!   0..=3 is stored, its sign made positive by negating q, which is the same rotation) and
//!   the other three, each in [-1/sqrt 2, 1/sqrt 2], are stored as round(c * 16384). The
//!   dropped one is sqrt(1 - sum of squares) >= 1/2, so it is well conditioned. The error
//!   per component is <= 1/32768 and the rotation error <= about 0.01 deg.
//!
//! Numeric columns are stored as second differences (`v[i] - 2 v[i-1] + v[i-2]`; the first
//! two values as value and first difference): sampled smooth motion and a uniform clock
//! give second differences near zero, which fit one varint byte. Index columns are stored
//! as raw bytes. Ingestion writes plain chunks per batch (cheap to encode); when a session
//! ends its batches are merged and deflated ([`encode`] with `compress = true`).

use std::io::{Read, Write};

use telearm_wire::{JOINT_COUNT, SEGMENT_COUNT, Sample};

/// Scale of stored quaternion components.
pub const QUAT_SCALE: f32 = 16384.0;
/// Scale of stored angles (centidegrees).
pub const ANGLE_SCALE: f32 = telearm_wire::STORED_ANGLE_SCALE;

const FORMAT_PLAIN: u8 = 1;
const FORMAT_DEFLATE: u8 = 2;
/// Columns that are second-difference coded integers.
const NUMERIC_COLUMNS: usize = 1 + JOINT_COUNT + SEGMENT_COUNT * 3;
/// Refuse to decode chunks claiming more samples than this (corruption guard).
const MAX_CHUNK_SAMPLES: usize = 1 << 22;

/// A chunk that cannot be decoded (database corruption or a bug): never a panic.
#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    /// Unknown leading format byte.
    #[error("stored chunk has unknown format byte {0}")]
    Format(u8),
    /// Ran out of bytes or a varint was too long.
    #[error("stored chunk is truncated or corrupt")]
    Truncated,
    /// Deflate stream error.
    #[error("stored chunk does not inflate: {0}")]
    Inflate(std::io::Error),
}

fn put_uvarint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn put_ivarint(out: &mut Vec<u8>, v: i64) {
    put_uvarint(out, ((v << 1) ^ (v >> 63)) as u64);
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn byte(&mut self) -> Result<u8, ChunkError> {
        let b = *self.buf.get(self.pos).ok_or(ChunkError::Truncated)?;
        self.pos += 1;
        Ok(b)
    }
    fn uvarint(&mut self) -> Result<u64, ChunkError> {
        let mut v: u64 = 0;
        for shift in (0..64).step_by(7) {
            let b = self.byte()?;
            v |= u64::from(b & 0x7f) << shift;
            if b < 0x80 {
                return Ok(v);
            }
        }
        Err(ChunkError::Truncated)
    }
    fn ivarint(&mut self) -> Result<i64, ChunkError> {
        let u = self.uvarint()?;
        Ok(((u >> 1) as i64) ^ -((u & 1) as i64))
    }
}

/// Quantises a quaternion to (index of dropped component, three stored components).
pub fn quantise_quat(q: [f32; 4]) -> (u8, [i16; 3]) {
    let mut largest = 0;
    for i in 1..4 {
        if q[i].abs() > q[largest].abs() {
            largest = i;
        }
    }
    let sign = if q[largest] < 0.0 { -1.0 } else { 1.0 };
    let norm = q
        .iter()
        .map(|c| c * c)
        .sum::<f32>()
        .sqrt()
        .max(f32::MIN_POSITIVE);
    let mut out = [0i16; 3];
    let mut k = 0;
    for (i, c) in q.iter().enumerate() {
        if i != largest {
            let v = (sign * c / norm * QUAT_SCALE).round();
            out[k] = v.clamp(f32::from(i16::MIN), f32::from(i16::MAX)) as i16;
            k += 1;
        }
    }
    (largest as u8, out)
}

/// Inverse of [`quantise_quat`]: a unit quaternion `[w, x, y, z]` with the dropped
/// component non-negative.
pub fn dequantise_quat(index: u8, comps: [i16; 3]) -> [f32; 4] {
    let small = comps.map(|c| f32::from(c) / QUAT_SCALE);
    let rest = 1.0 - small.iter().map(|c| c * c).sum::<f32>();
    let largest = rest.max(0.0).sqrt();
    let index = usize::from(index & 3);
    let mut q = [0.0f32; 4];
    let mut k = 0;
    for (i, slot) in q.iter_mut().enumerate() {
        if i == index {
            *slot = largest;
        } else {
            *slot = small[k];
            k += 1;
        }
    }
    q
}

fn put_column(out: &mut Vec<u8>, values: &[i64]) {
    let mut prev = 0i64;
    let mut prev_d = 0i64;
    for (i, &v) in values.iter().enumerate() {
        match i {
            0 => put_ivarint(out, v),
            1 => {
                prev_d = v - prev;
                put_ivarint(out, prev_d);
            }
            _ => {
                let d = v - prev;
                put_ivarint(out, d - prev_d);
                prev_d = d;
            }
        }
        prev = v;
    }
}

fn get_column(r: &mut Reader<'_>, n: usize) -> Result<Vec<i64>, ChunkError> {
    let mut values = Vec::with_capacity(n);
    let mut prev = 0i64;
    let mut prev_d = 0i64;
    for i in 0..n {
        let x = r.ivarint()?;
        let v = match i {
            0 => x,
            1 => {
                prev_d = x;
                prev.wrapping_add(x)
            }
            _ => {
                prev_d = prev_d.wrapping_add(x);
                prev.wrapping_add(prev_d)
            }
        };
        values.push(v);
        prev = v;
    }
    Ok(values)
}

/// Whether a chunk made by [`encode`] is deflated (false for plain or empty input).
pub fn is_compressed(chunk: &[u8]) -> bool {
    chunk.first() == Some(&FORMAT_DEFLATE)
}

/// Encodes the sample counts of the consecutive batches a chunk holds (the
/// `session_chunks.batch_sizes` column): unsigned LEB128 varints, one per batch.
pub fn encode_batch_sizes(sizes: &[u64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(sizes.len());
    for &n in sizes {
        put_uvarint(&mut out, n);
    }
    out
}

/// Decodes [`encode_batch_sizes`].
pub fn decode_batch_sizes(bytes: &[u8]) -> Result<Vec<u64>, ChunkError> {
    let mut r = Reader { buf: bytes, pos: 0 };
    let mut out = Vec::new();
    while r.pos < bytes.len() {
        out.push(r.uvarint()?);
    }
    Ok(out)
}

/// Encodes samples into one chunk; `compress` deflates it (used when merging a session).
pub fn encode(samples: &[Sample], compress: bool) -> Vec<u8> {
    let n = samples.len();
    let mut numeric: Vec<Vec<i64>> = (0..NUMERIC_COLUMNS)
        .map(|_| Vec::with_capacity(n))
        .collect();
    let mut indices: Vec<Vec<u8>> = (0..SEGMENT_COUNT).map(|_| Vec::with_capacity(n)).collect();
    for s in samples {
        numeric[0].push(s.t_us);
        for j in 0..JOINT_COUNT {
            numeric[1 + j].push((s.angles_deg[j] * ANGLE_SCALE).round() as i64);
        }
        for (k, q) in s.orientations.iter().enumerate() {
            let (idx, comps) = quantise_quat(*q);
            indices[k].push(idx);
            for (c, v) in comps.iter().enumerate() {
                numeric[1 + JOINT_COUNT + 3 * k + c].push(i64::from(*v));
            }
        }
    }
    let mut body = Vec::with_capacity(n * 26 + 8);
    put_uvarint(&mut body, n as u64);
    for col in &numeric[..1 + JOINT_COUNT] {
        put_column(&mut body, col);
    }
    for k in 0..SEGMENT_COUNT {
        body.extend_from_slice(&indices[k]);
        for c in 0..3 {
            put_column(&mut body, &numeric[1 + JOINT_COUNT + 3 * k + c]);
        }
    }
    if compress {
        let mut enc = flate2::write::DeflateEncoder::new(
            Vec::with_capacity(body.len() / 2 + 16),
            flate2::Compression::default(),
        );
        // Writing into a Vec cannot fail.
        if enc.write_all(&body).is_ok()
            && let Ok(mut z) = enc.finish()
        {
            z.insert(0, FORMAT_DEFLATE);
            return z;
        }
    }
    body.insert(0, FORMAT_PLAIN);
    body
}

/// Decodes a chunk made by [`encode`].
pub fn decode(chunk: &[u8]) -> Result<Vec<Sample>, ChunkError> {
    let (&format, rest) = chunk.split_first().ok_or(ChunkError::Truncated)?;
    let inflated;
    let body = match format {
        FORMAT_PLAIN => rest,
        FORMAT_DEFLATE => {
            let mut out = Vec::with_capacity(rest.len() * 3);
            flate2::read::DeflateDecoder::new(rest)
                .take((MAX_CHUNK_SAMPLES * 200) as u64)
                .read_to_end(&mut out)
                .map_err(ChunkError::Inflate)?;
            inflated = out;
            &inflated[..]
        }
        other => return Err(ChunkError::Format(other)),
    };
    let mut r = Reader { buf: body, pos: 0 };
    let n = usize::try_from(r.uvarint()?).map_err(|_| ChunkError::Truncated)?;
    // Every sample takes at least one byte per column, so n is bounded by the body size.
    if n > MAX_CHUNK_SAMPLES || n > body.len() {
        return Err(ChunkError::Truncated);
    }
    let t = get_column(&mut r, n)?;
    let mut angles = Vec::with_capacity(JOINT_COUNT);
    for _ in 0..JOINT_COUNT {
        angles.push(get_column(&mut r, n)?);
    }
    let mut quats = Vec::with_capacity(SEGMENT_COUNT);
    for _ in 0..SEGMENT_COUNT {
        let end = r.pos.checked_add(n).ok_or(ChunkError::Truncated)?;
        let idx = body.get(r.pos..end).ok_or(ChunkError::Truncated)?.to_vec();
        r.pos = end;
        let c0 = get_column(&mut r, n)?;
        let c1 = get_column(&mut r, n)?;
        let c2 = get_column(&mut r, n)?;
        quats.push((idx, c0, c1, c2));
    }
    let clamp16 = |v: i64| v.clamp(i64::from(i16::MIN), i64::from(i16::MAX)) as i16;
    let mut out = Vec::with_capacity(n);
    for i in 0..n {
        let mut s = Sample {
            t_us: t[i],
            angles_deg: [0.0; JOINT_COUNT],
            orientations: [[1.0, 0.0, 0.0, 0.0]; SEGMENT_COUNT],
        };
        for (a, col) in s.angles_deg.iter_mut().zip(&angles) {
            *a = col[i] as f32 / ANGLE_SCALE;
        }
        for (k, (idx, c0, c1, c2)) in quats.iter().enumerate() {
            s.orientations[k] =
                dequantise_quat(idx[i], [clamp16(c0[i]), clamp16(c1[i]), clamp16(c2[i])]);
        }
        out.push(s);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Rotation about an axis by `angle` radians.
    fn axis_angle(axis: [f32; 3], angle: f32) -> [f32; 4] {
        let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
        let (s, c) = (angle / 2.0).sin_cos();
        [c, s * axis[0] / n, s * axis[1] / n, s * axis[2] / n]
    }

    /// Angle of the rotation between two unit quaternions, degrees.
    /// Rotation angle of conj(a) * b as 2 atan2(|vector|, |scalar|), in f64: acos of the
    /// dot product would turn the f32 norm error (~1e-7) into a fake 0.03 deg.
    fn angle_between_deg(a: [f32; 4], b: [f32; 4]) -> f64 {
        let [aw, ax, ay, az] = a.map(f64::from);
        let [bw, bx, by, bz] = b.map(f64::from);
        let w = aw * bw + ax * bx + ay * by + az * bz;
        let x = aw * bx - ax * bw - ay * bz + az * by;
        let y = aw * by + ax * bz - ay * bw - az * bx;
        let z = aw * bz - ax * by + ay * bx - az * bw;
        2.0 * (x * x + y * y + z * z).sqrt().atan2(w.abs()).to_degrees()
    }

    /// 100 Hz smooth arm motion: 0.25 Hz elbow flexion 0..120 deg and slowly turning segments.
    pub(crate) fn smooth_session(n: usize) -> Vec<Sample> {
        (0..n)
            .map(|i| {
                let t = i as f32 / 100.0;
                let phase = 2.0 * std::f32::consts::PI * 0.25 * t;
                let elbow = 60.0 - 60.0 * phase.cos();
                let mut angles = [0.0f32; 7];
                for (j, a) in angles.iter_mut().enumerate() {
                    *a = (elbow * (j as f32 + 1.0) / 7.0 * 100.0).round() / 100.0;
                }
                Sample {
                    t_us: i as i64 * 10_000,
                    angles_deg: angles,
                    orientations: [
                        axis_angle([0.0, 0.0, 1.0], 0.1 * t),
                        axis_angle([1.0, 0.2, 0.0], phase.sin()),
                        axis_angle([0.3, 1.0, 0.1], elbow.to_radians()),
                        axis_angle([0.0, 1.0, 1.0], 3.0 + 0.5 * phase.cos()),
                    ],
                }
            })
            .collect()
    }

    #[test]
    fn quaternion_quantisation_error_is_below_stated_bound() {
        // Worst cases include components near 1/sqrt 2 and rotations near 180 deg.
        let axes = [
            [1.0, 0.0, 0.0],
            [1.0, 1.0, 0.0],
            [1.0, 1.0, 1.0],
            [0.2, -0.9, 0.4],
        ];
        for axis in axes {
            for step in 0..=72 {
                let q = axis_angle(axis, step as f32 * 5.0f32.to_radians());
                let (i, c) = quantise_quat(q);
                let back = dequantise_quat(i, c);
                let err = angle_between_deg(q, back);
                assert!(err < 0.012, "axis {axis:?} step {step}: {err} deg");
            }
        }
    }

    #[test]
    fn round_trip_within_quantisation() {
        let samples = smooth_session(1234);
        for compress in [false, true] {
            let back = decode(&encode(&samples, compress)).unwrap();
            assert_eq!(back.len(), samples.len());
            for (a, b) in samples.iter().zip(&back) {
                assert_eq!(a.t_us, b.t_us);
                for j in 0..7 {
                    assert!((a.angles_deg[j] - b.angles_deg[j]).abs() <= 0.0051);
                }
                for k in 0..4 {
                    assert!(angle_between_deg(a.orientations[k], b.orientations[k]) < 0.012);
                }
            }
        }
    }

    #[test]
    fn merged_chunks_meet_the_24_byte_budget() {
        // 30 s of smooth motion; the budget (issue) is 24 bytes/sample on disk including
        // orientations; the chunk payload must leave room for the row overhead.
        let samples = smooth_session(3000);
        let bytes = encode(&samples, true).len() as f64 / samples.len() as f64;
        assert!(bytes < 16.0, "{bytes} bytes/sample");
    }

    #[test]
    fn corrupt_chunks_are_errors() {
        let good = encode(&smooth_session(50), false);
        assert!(decode(&[]).is_err());
        assert!(matches!(decode(&[9, 1, 2]), Err(ChunkError::Format(9))));
        for cut in [1, 2, 10, good.len() / 2, good.len() - 1] {
            assert!(decode(&good[..cut]).is_err(), "cut {cut}");
        }
        assert!(decode(&[FORMAT_DEFLATE, 0xff, 0xff, 0xff]).is_err());
        assert!(decode(&[FORMAT_PLAIN, 0xff, 0xff, 0xff, 0xff, 0x0f]).is_err());
    }

    #[test]
    fn batch_sizes_round_trip_and_truncation_is_an_error() {
        let sizes = [10, 1, 127, 128, 300, 1 << 40];
        let bytes = encode_batch_sizes(&sizes);
        // 10, 1, 127: one byte each; 128, 300: two; 2^40: six.
        assert_eq!(bytes.len(), 3 + 2 + 2 + 6);
        assert_eq!(&bytes[3..5], &[0x80, 0x01]);
        assert_eq!(decode_batch_sizes(&bytes).unwrap(), sizes);
        assert!(decode_batch_sizes(&bytes[..bytes.len() - 1]).is_err());
        assert!(decode_batch_sizes(&[]).unwrap().is_empty());
        let samples = smooth_session(20);
        assert!(is_compressed(&encode(&samples, true)));
        assert!(!is_compressed(&encode(&samples, false)));
        assert!(!is_compressed(&[]));
    }
}
