//! Fuzzes the streaming decoder: arbitrary bytes, pushed in chunks whose sizes come from
//! the input, must never panic; counters must add up; and every frame the decoder accepts
//! must re-encode, and decode again to the same frame.
//!
//!     cd protocol/fuzz && cargo +nightly fuzz run decode
#![no_main]

use libfuzzer_sys::fuzz_target;
use telearm_protocol::{Decoder, MAX_FRAME_LEN, decode_one, encode};

fuzz_target!(|data: &[u8]| {
    // First byte: chunk size (1..=256); the rest is the stream.
    let Some((&chunk, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk) + 1;
    let mut decoder = Decoder::new();
    let mut runs = 0u64;
    for part in stream.chunks(chunk) {
        decoder.push(part, |result| {
            runs += 1;
            if let Ok(frame) = result {
                let mut out = [0u8; MAX_FRAME_LEN];
                let n = encode(&frame, &mut out).unwrap_or(0);
                assert!(n > 0, "a decoded frame must re-encode");
                assert_eq!(decode_one(&out[..n]), Ok(frame), "re-encoding round-trips");
            }
        });
    }
    let stats = decoder.stats();
    assert_eq!(stats.frames + stats.rejected(), runs);
    assert_eq!(stats.bytes_in, stream.len() as u64);
});
