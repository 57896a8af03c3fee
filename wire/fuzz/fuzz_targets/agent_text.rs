//! Fuzzes the server's parse of agent text frames (`AgentMessage::parse`): any input must
//! be accepted or refused without a panic; what is accepted must be valid, re-serialise
//! and parse again to the same message; and the fast path for batches must agree with the
//! general serde path (two parsers of one format must never disagree).
//!
//!     cd wire/fuzz && cargo +nightly fuzz run agent_text
#![no_main]

use libfuzzer_sys::fuzz_target;
use telearm_wire::AgentMessage;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let parsed = AgentMessage::parse(text);
    // The general path: serde's tagged enum, then the same validation.
    let general = serde_json::from_str::<AgentMessage>(text).ok().filter(|m| match m {
        AgentMessage::Batch(b) => b.validate().is_ok(),
        AgentMessage::SessionStart(s) => s.validate().is_ok(),
        AgentMessage::Hello { .. } | AgentMessage::SessionEnd { .. } => true,
    });
    match (&parsed, &general) {
        (Ok(a), Some(b)) => assert_eq!(a, b, "fast and general paths disagree"),
        (Ok(a), None) => panic!("fast path accepted what the general path refuses: {a:?}"),
        (Err(_), Some(b)) => panic!("general path accepted what parse refuses: {b:?}"),
        (Err(_), None) => {}
    }
    if let Ok(msg) = parsed {
        let again = AgentMessage::parse(&msg.to_json());
        assert_eq!(again.as_ref(), Ok(&msg), "re-serialised message must parse the same");
    }
});
