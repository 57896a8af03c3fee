//! Fuzzes the binary batch frame (`AgentMessage::parse_binary`, protocol version 2): no
//! panic on any input; an accepted frame re-encodes to the same bytes (one encoding per
//! batch) and its JSON form parses to the same batch.
//!
//! Random bytes rarely get past the frame header, so the input is read as edits of a
//! valid frame: the first byte picks the number of samples of the base batch (1..=8),
//! then (offset low, offset high, value) byte triples overwrite it; one or two bytes
//! left over truncate it.
//!
//!     cd wire/fuzz && cargo +nightly fuzz run agent_binary
#![no_main]

use libfuzzer_sys::fuzz_target;
use telearm_wire::{AgentMessage, Batch, Sample};

fn base(n: usize) -> Vec<u8> {
    let samples = (0..n)
        .map(|i| Sample {
            t_us: i as i64 * 10_000,
            angles_deg: [i as f32, -2.5, 30.0, 90.0, -45.0, 10.0, 0.0],
            orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
        })
        .collect();
    let batch = Batch {
        session_id: uuid::Uuid::from_u128(0x0123_4567_89ab_cdef_0123_4567_89ab_cdef),
        seq: 7,
        samples,
    };
    batch.to_binary().expect("the base batch is valid")
}

fn check(frame: &[u8]) {
    let Ok(AgentMessage::Batch(batch)) = AgentMessage::parse_binary(frame) else {
        return;
    };
    let bytes = batch.to_binary().expect("an accepted batch re-encodes");
    assert_eq!(bytes, frame, "one encoding per batch");
    let json = AgentMessage::Batch(batch.clone()).to_json();
    assert_eq!(
        AgentMessage::parse(&json),
        Ok(AgentMessage::Batch(batch)),
        "binary and JSON forms of a batch agree"
    );
}

fuzz_target!(|data: &[u8]| {
    // Raw input as a frame too (headers, lengths, empty input).
    check(data);
    let Some((&n, edits)) = data.split_first() else {
        return;
    };
    let mut frame = base(usize::from(n % 8) + 1);
    let mut triples = edits.chunks_exact(3);
    for t in &mut triples {
        let at = usize::from(u16::from_le_bytes([t[0], t[1]])) % frame.len();
        frame[at] = t[2];
    }
    if let Some(&cut) = triples.remainder().first() {
        frame.truncate(usize::from(cut) * frame.len() / 256);
    }
    check(&frame);
});
