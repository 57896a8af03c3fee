//! Decoder robustness: round trips of every frame type with random fields, random byte
//! streams, and mutated valid streams (bit flips, truncations, insertions, deletions, cuts,
//! random chunking), checked against a reference built here from first principles: split
//! the stream at 0x00, COBS-decode each run block by block, compare with the frames that
//! were sent. Together over 10^6 mutated frames, in a few seconds.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use proptest::prelude::*;
use telearm_protocol::{
    BoardKind, DecodeError, Decoder, Frame, Hello, HelloHeader, MAX_FRAME_LEN, MAX_RAW_FRAME_LEN,
    MAX_SENSORS, SAMPLE_WIRE_LEN, STATUS_WIRE_LEN, Sample, SensorSlot, Status, StatusEvent, crc16,
    decode_one, encode, encode_hello, encode_sample, encode_status, hello_wire_len_max,
};

// ---------------------------------------------------------------- reference model

/// What the reference expects of one delimiter-terminated run.
#[derive(Debug, PartialEq)]
enum Expect {
    Truncated,
    TooShort,
    Oversize,
    Crc,
    /// CRC valid: the decoder must return this raw content's frame (checked against the
    /// sent frame when it is one, else only counted).
    CrcOk(Vec<u8>),
}

/// COBS-decodes one run (no 0x00 in it), block by block (Cheshire & Baker 1999).
fn reference_run(run: &[u8]) -> Expect {
    let mut raw = Vec::new();
    let mut i = 0;
    while i < run.len() {
        let code = run[i] as usize;
        i += 1;
        let data_end = i + code - 1;
        if data_end > run.len() {
            raw.extend_from_slice(&run[i..]);
            return if raw.len() > MAX_RAW_FRAME_LEN {
                Expect::Oversize
            } else {
                Expect::Truncated
            };
        }
        raw.extend_from_slice(&run[i..data_end]);
        i = data_end;
        if code != 0xFF && i < run.len() {
            raw.push(0);
        }
    }
    if raw.len() > MAX_RAW_FRAME_LEN {
        Expect::Oversize
    } else if raw.len() < 4 {
        Expect::TooShort
    } else {
        let (body, crc) = raw.split_at(raw.len() - 2);
        if crc16(body) == u16::from_le_bytes([crc[0], crc[1]]) {
            Expect::CrcOk(raw)
        } else {
            Expect::Crc
        }
    }
}

/// Raw (pre-COBS) bytes of a frame, via the reference COBS decoder of its encoding.
fn raw_of(wire: &[u8]) -> Vec<u8> {
    match reference_run(&wire[..wire.len() - 1]) {
        Expect::CrcOk(raw) => raw,
        other => panic!("encoder produced an invalid frame: {other:?}"),
    }
}

/// Feeds `stream` in chunks of random sizes and checks every outcome against the
/// reference. `sent` maps raw frame bytes to the frame that was encoded. Returns
/// (intact frames recovered, CRC-valid runs that were not sent frames).
fn check_stream(
    stream: &[u8],
    chunk_sizes: &mut impl FnMut() -> usize,
    sent: &[(Vec<u8>, Frame)],
) -> (u64, u64) {
    let mut decoder = Decoder::new();
    let mut results = Vec::new();
    let mut at = 0;
    while at < stream.len() {
        let n = chunk_sizes().min(stream.len() - at);
        decoder.push(&stream[at..at + n], |r| results.push(r));
        at += n;
    }

    let mut runs: Vec<&[u8]> = stream.split(|&b| b == 0).collect();
    let pending = runs.pop().unwrap(); // after the last delimiter: not ended yet
    runs.retain(|r| !r.is_empty());
    assert_eq!(results.len(), runs.len(), "one outcome per non-empty run");
    assert_eq!(decoder.pending_len(), pending.len());

    let (mut recovered, mut lucky) = (0, 0);
    let mut discarded = 0u64;
    for (run, got) in runs.iter().zip(&results) {
        let expect = reference_run(run);
        match (&expect, got) {
            (Expect::Truncated, Err(DecodeError::Truncated))
            | (Expect::TooShort, Err(DecodeError::TooShort { .. }))
            | (Expect::Oversize, Err(DecodeError::Oversize))
            | (Expect::Crc, Err(DecodeError::Crc { .. })) => discarded += run.len() as u64,
            (Expect::CrcOk(raw), got) => match sent.iter().find(|(r, _)| r == raw) {
                Some((_, frame)) => {
                    assert_eq!(got.as_ref(), Ok(frame), "intact frame must be recovered");
                    recovered += 1;
                }
                None => {
                    // A mutation that happens to carry a valid CRC (1 in 65536 for random
                    // runs): the decoder judged its content; only count it.
                    lucky += 1;
                    if got.is_err() {
                        discarded += run.len() as u64;
                    }
                }
            },
            (expect, got) => panic!("run {run:02x?}: reference says {expect:?}, got {got:?}"),
        }
    }
    let stats = decoder.stats();
    assert_eq!(stats.bytes_in, stream.len() as u64);
    assert_eq!(stats.frames + stats.rejected(), runs.len() as u64);
    assert_eq!(
        stats.frames,
        results.iter().filter(|r| r.is_ok()).count() as u64
    );
    assert_eq!(stats.bytes_discarded, discarded);
    (recovered, lucky)
}

// ---------------------------------------------------------------- fast PRNG loop

/// SplitMix64 (Steele, Lea, Flood 2014): tiny and fast; the seed is fixed so a failure
/// reproduces.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    fn u8(&mut self) -> u8 {
        self.next() as u8
    }
    fn i16(&mut self) -> i16 {
        self.next() as i16
    }
}

fn random_sample(rng: &mut Rng) -> Sample {
    Sample {
        seq: rng.next() as u32,
        t_us: rng.next() as u32,
        sensor_index: rng.below(MAX_SENSORS) as u8,
        gyro: [rng.i16(), rng.i16(), rng.i16()],
        accel: [rng.i16(), rng.i16(), rng.i16()],
        mag: [rng.i16(), rng.i16(), rng.i16()],
        flags: rng.u8() & 7,
    }
}

fn random_header(rng: &mut Rng) -> HelloHeader {
    HelloHeader {
        firmware_version: [rng.u8(), rng.u8(), rng.u8()],
        board: BoardKind::from_u8(rng.u8() & 3),
        device_id: rng.next(),
        gyro_full_scale_dps: rng.next() as u16,
        accel_full_scale_g: rng.u8(),
        mag_bits: rng.u8(),
        sample_rate_hz: rng.next() as u16,
        mag_rate_hz: rng.u8(),
        dlpf_cfg: rng.u8(),
    }
}

fn random_frame(rng: &mut Rng) -> Frame {
    match rng.below(16) {
        0 => {
            let n = rng.below(MAX_SENSORS + 1);
            let slots: Vec<SensorSlot> = (0..n)
                .map(|_| SensorSlot {
                    sensor_index: rng.u8(),
                    mux_address: rng.u8(),
                    mux_channel: rng.u8(),
                    imu_address: rng.u8(),
                    mag_asa: [rng.u8(), rng.u8(), rng.u8()],
                })
                .collect();
            Frame::Hello(Hello::from_parts(&random_header(rng), &slots).unwrap())
        }
        1 => Frame::Status(Status {
            t_us: rng.next() as u32,
            event: StatusEvent::from_u8(rng.u8() % 3).unwrap(),
            sensor_index: rng.u8(),
            present_mask: rng.next(),
            i2c_errors: rng.next() as u32,
            dropped_samples: rng.next() as u32,
        }),
        _ => Frame::Sample(random_sample(rng)),
    }
}

fn wire_of(frame: &Frame) -> Vec<u8> {
    let mut out = [0u8; MAX_FRAME_LEN];
    let n = encode(frame, &mut out).unwrap();
    out[..n].to_vec()
}

/// Applies one random mutation to a frame's wire bytes.
fn mutate(rng: &mut Rng, wire: &mut Vec<u8>) {
    match rng.below(6) {
        0 => {
            // bit flip anywhere (may hit the delimiter or a COBS code byte)
            let i = rng.below(wire.len());
            wire[i] ^= 1 << rng.below(8);
        }
        1 => {
            // truncation: the tail is lost, delimiter included
            let keep = rng.below(wire.len());
            wire.truncate(keep);
        }
        2 => {
            // insertion of random bytes (may include 0x00)
            let at = rng.below(wire.len() + 1);
            let n = 1 + rng.below(8);
            for _ in 0..n {
                let b = rng.u8();
                wire.insert(at, b);
            }
        }
        3 => {
            // one byte lost
            let i = rng.below(wire.len());
            wire.remove(i);
        }
        4 => {
            // cut: the head is lost (port opened mid-frame)
            let from = rng.below(wire.len());
            wire.drain(..from);
        }
        _ => {
            // a burst of garbage before the frame
            let n = 1 + rng.below(40);
            let garbage: Vec<u8> = (0..n).map(|_| rng.u8()).collect();
            wire.splice(0..0, garbage);
        }
    }
}

#[test]
fn million_mutated_frames_against_reference() {
    const ROUNDS: usize = 20_000;
    const FRAMES_PER_ROUND: usize = 100;
    let mut rng = Rng(0x7E1E_A4A1);
    let (mut mutated, mut recovered, mut lucky, mut intact) = (0u64, 0u64, 0u64, 0u64);
    for _ in 0..ROUNDS {
        let mut stream = Vec::with_capacity(FRAMES_PER_ROUND * 40);
        let mut sent = Vec::with_capacity(FRAMES_PER_ROUND);
        let mut prev_intact = true;
        for _ in 0..FRAMES_PER_ROUND {
            let frame = random_frame(&mut rng);
            let mut wire = wire_of(&frame);
            sent.push((raw_of(&wire), frame));
            // Half the frames are mutated.
            if rng.below(2) == 0 {
                mutate(&mut rng, &mut wire);
                mutated += 1;
                prev_intact = false;
            } else {
                // Intact and preceded by a delimiter (the previous frame's, if it
                // survived): must be recovered.
                let starts_clean = prev_intact || stream.last() == Some(&0);
                intact += u64::from(starts_clean);
                prev_intact = true;
            }
            stream.extend_from_slice(&wire);
        }
        stream.push(0);
        let mut chunk = || 1 + rng_chunk();
        let (r, l) = check_stream(&stream, &mut chunk, &sent);
        recovered += r;
        lucky += l;
    }
    assert!(mutated >= 1_000_000, "{mutated} mutated frames");
    // Every intact frame that starts after a delimiter is recovered (check_stream asserts
    // each one); mutated frames can only add recoveries (e.g. a flip in a trailing
    // delimiter of the previous frame), never remove them.
    assert!(
        recovered >= intact,
        "recovered {recovered} < intact {intact}"
    );
    // Runs with a valid CRC that were not sent: the CRC's 1/65536 chance, on at most a few
    // hundred thousand corrupted runs.
    assert!(lucky < 100, "{lucky} corrupted runs passed the CRC");
}

/// Chunk sizes for the loop: mostly small, sometimes a whole USB packet or more. A
/// thread-local generator keeps `check_stream`'s closure independent of the frame RNG.
fn rng_chunk() -> usize {
    use std::cell::Cell;
    thread_local!(static CHUNK_RNG: Cell<u64> = const { Cell::new(12345) });
    CHUNK_RNG.with(|c| {
        let mut r = Rng(c.get());
        let v = r.next();
        c.set(r.0);
        match v % 4 {
            0 => 1,
            1 => (v >> 8) as usize % 8,
            2 => (v >> 8) as usize % 64,
            _ => (v >> 8) as usize % 1024,
        }
    })
}

#[test]
fn random_bytes_never_panic_and_counters_add_up() {
    let mut rng = Rng(42);
    for _ in 0..2_000 {
        let len = rng.below(2_000);
        // Bias towards few zeros so long runs (oversize) occur too.
        let zero_every = 1 + rng.below(600);
        let stream: Vec<u8> = (0..len)
            .map(|_| {
                if rng.below(zero_every) == 0 {
                    0
                } else {
                    rng.u8() | 1
                }
            })
            .collect();
        let mut chunk = || 1 + rng_chunk();
        check_stream(&stream, &mut chunk, &[]);
    }
}

#[test]
fn oversize_run_is_rejected_once_and_next_frame_decodes() {
    let mut rng = Rng(7);
    let mut stream = vec![0x55u8; MAX_FRAME_LEN * 3];
    stream.push(0);
    let frame = Frame::Sample(random_sample(&mut rng));
    stream.extend(wire_of(&frame));
    let mut decoder = Decoder::new();
    let mut results = Vec::new();
    decoder.push(&stream, |r| results.push(r));
    assert_eq!(results, vec![Err(DecodeError::Oversize), Ok(frame)]);
    assert_eq!(decoder.stats().oversize, 1);
    assert_eq!(decoder.stats().bytes_discarded, (MAX_FRAME_LEN * 3) as u64);
}

#[test]
fn idle_delimiters_are_not_errors() {
    let mut decoder = Decoder::new();
    let mut n = 0;
    decoder.push(&[0, 0, 0, 0], |_| n += 1);
    assert_eq!(n, 0);
    assert_eq!(decoder.stats().rejected(), 0);
}

#[test]
fn feed_and_push_agree() {
    let mut rng = Rng(99);
    let mut stream = Vec::new();
    for _ in 0..200 {
        let mut w = wire_of(&random_frame(&mut rng));
        if rng.below(3) == 0 {
            mutate(&mut rng, &mut w);
        }
        stream.extend(w);
    }
    let mut a = Decoder::new();
    let mut from_push = Vec::new();
    a.push(&stream, |r| from_push.push(r));
    let mut b = Decoder::new();
    let from_feed: Vec<_> = stream.iter().filter_map(|&x| b.feed(x)).collect();
    assert_eq!(from_push, from_feed);
    assert_eq!(a.stats(), b.stats());
}

#[test]
fn encoders_reject_small_buffers_and_too_many_sensors() {
    let mut rng = Rng(3);
    let s = random_sample(&mut rng);
    let mut small = [0u8; SAMPLE_WIRE_LEN - 1];
    assert!(encode_sample(&s, &mut small).is_err());
    let mut exact = [0u8; SAMPLE_WIRE_LEN];
    assert_eq!(encode_sample(&s, &mut exact), Ok(SAMPLE_WIRE_LEN));
    let slots = [SensorSlot::default(); MAX_SENSORS + 1];
    let mut big = [0u8; 1024];
    assert!(encode_hello(&random_header(&mut rng), &slots, &mut big).is_err());
    // A hello with a corrupted sensor_count is refused, not sent short.
    let mut h = Hello::from_parts(&random_header(&mut rng), &slots[..3]).unwrap();
    h.sensor_count = 65;
    assert!(encode(&Frame::Hello(h), &mut big).is_err());
}

// ---------------------------------------------------------------- proptest

fn arb_sample() -> impl Strategy<Value = Sample> {
    (
        any::<u32>(),
        any::<u32>(),
        any::<u8>(),
        any::<[i16; 3]>(),
        any::<[i16; 3]>(),
        any::<[i16; 3]>(),
        any::<u8>(),
    )
        .prop_map(
            |(seq, t_us, sensor_index, gyro, accel, mag, flags)| Sample {
                seq,
                t_us,
                sensor_index,
                gyro,
                accel,
                mag,
                flags,
            },
        )
}

fn arb_status() -> impl Strategy<Value = Status> {
    (
        any::<u32>(),
        0u8..3,
        any::<u8>(),
        any::<u64>(),
        any::<u32>(),
        any::<u32>(),
    )
        .prop_map(
            |(t_us, ev, sensor_index, present_mask, i2c, dropped)| Status {
                t_us,
                event: StatusEvent::from_u8(ev).unwrap(),
                sensor_index,
                present_mask,
                i2c_errors: i2c,
                dropped_samples: dropped,
            },
        )
}

fn arb_hello() -> impl Strategy<Value = Hello> {
    (
        any::<[u8; 3]>(),
        0u8..4,
        any::<u64>(),
        any::<(u16, u8, u8, u16, u8, u8)>(),
        prop::collection::vec(any::<(u8, u8, u8, u8, [u8; 3])>(), 0..=MAX_SENSORS),
    )
        .prop_map(|(fw, board, device_id, (g, a, m, r, mr, d), slots)| {
            let header = HelloHeader {
                firmware_version: fw,
                board: BoardKind::from_u8(board),
                device_id,
                gyro_full_scale_dps: g,
                accel_full_scale_g: a,
                mag_bits: m,
                sample_rate_hz: r,
                mag_rate_hz: mr,
                dlpf_cfg: d,
            };
            let slots: Vec<SensorSlot> = slots
                .into_iter()
                .map(|(i, mux, ch, imu, asa)| SensorSlot {
                    sensor_index: i,
                    mux_address: mux,
                    mux_channel: ch,
                    imu_address: imu,
                    mag_asa: asa,
                })
                .collect();
            Hello::from_parts(&header, &slots).unwrap()
        })
}

fn arb_frame() -> impl Strategy<Value = Frame> {
    prop_oneof![
        arb_sample().prop_map(Frame::Sample),
        arb_status().prop_map(Frame::Status),
        arb_hello().prop_map(Frame::Hello),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2_000))]

    #[test]
    fn sample_round_trips(s in arb_sample()) {
        let mut out = [0u8; SAMPLE_WIRE_LEN];
        let n = encode_sample(&s, &mut out).unwrap();
        prop_assert_eq!(n, SAMPLE_WIRE_LEN);
        prop_assert!(!out[..n - 1].contains(&0), "COBS body has no zero");
        prop_assert_eq!(decode_one(&out[..n]), Ok(Frame::Sample(s)));
    }

    #[test]
    fn status_round_trips(s in arb_status()) {
        let mut out = [0u8; STATUS_WIRE_LEN];
        let n = encode_status(&s, &mut out).unwrap();
        prop_assert_eq!(n, STATUS_WIRE_LEN);
        prop_assert_eq!(decode_one(&out[..n]), Ok(Frame::Status(s)));
    }

    #[test]
    fn hello_round_trips(h in arb_hello()) {
        let mut out = [0u8; MAX_FRAME_LEN];
        let n = encode_hello(&h.header(), h.sensors(), &mut out).unwrap();
        prop_assert!(n <= hello_wire_len_max(h.sensors().len()));
        if h.sensors().len() <= 32 {
            prop_assert_eq!(n, hello_wire_len_max(h.sensors().len()), "exact below 254 raw bytes");
        }
        prop_assert!(!out[..n - 1].contains(&0));
        prop_assert_eq!(decode_one(&out[..n]), Ok(Frame::Hello(h)));
    }

    /// Garbage, a delimiter, then frames in random chunks: every frame is recovered.
    #[test]
    fn frames_after_garbage_are_all_recovered(
        garbage in prop::collection::vec(any::<u8>(), 0..600),
        frames in prop::collection::vec(arb_frame(), 1..20),
        chunk_seed in any::<u64>(),
    ) {
        let mut stream = garbage.clone();
        stream.push(0);
        for f in &frames {
            stream.extend(wire_of(f));
        }
        let mut rng = Rng(chunk_seed);
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        let mut at = 0;
        while at < stream.len() {
            let n = (1 + rng.below(100)).min(stream.len() - at);
            decoder.push(&stream[at..at + n], |r| if let Ok(f) = r { got.push(f) });
            at += n;
        }
        // All sent frames arrive, in order, after whatever the garbage happened to hold.
        prop_assert!(got.len() >= frames.len());
        prop_assert_eq!(&got[got.len() - frames.len()..], &frames[..]);
    }

    /// Garbage without a delimiter merges with the first frame only: every later frame is
    /// recovered (resynchronisation within one frame).
    #[test]
    fn garbage_costs_at_most_one_frame(
        garbage in prop::collection::vec(1u8..=255, 1..300),
        frames in prop::collection::vec(arb_frame(), 2..10),
    ) {
        let mut stream = garbage.clone();
        for f in &frames {
            stream.extend(wire_of(f));
        }
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        decoder.push(&stream, |r| if let Ok(f) = r { got.push(f) });
        prop_assert!(got.len() >= frames.len() - 1);
        prop_assert_eq!(&got[got.len() - (frames.len() - 1)..], &frames[1..]);
    }
}
