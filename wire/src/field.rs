//! Magnetic trust on the wire (protocol version 4): the agent reports each period in
//! which a sensor's magnetic field could not be taken as the Earth's
//! ([`super::AgentMessage::Field`]), so the physician sees when and where the field was
//! disturbed and which angles' heading rested on something else meanwhile
//! (telearm-motion's `trust` module computes them; docs/joint-angles.md, "Magnetic trust").

use serde::{Deserialize, Serialize};
use uuid::Uuid;

use super::{FieldKind, Segment, WireError, limits};

/// One period of an untrusted field at one sensor.
///
/// Spans of a session are numbered 0, 1, 2, ... (`span_index`) in the order the agent
/// closed them; sending the same span again is accepted, a different one for the same
/// index is a conflict answered `malformed` (as for set marks).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldSpan {
    /// Session (must have been started on this device).
    pub session_id: Uuid,
    /// 0-based, below [`limits::MAX_FIELD_SPANS_PER_SESSION`].
    pub span_index: u32,
    /// The sensor's segment.
    pub segment: Segment,
    /// What was wrong.
    pub kind: FieldKind,
    /// Session time of the span's first and last step, microseconds (the samples' clock).
    pub start_t_us: i64,
    pub end_t_us: i64,
    /// The largest 1-sigma uncertainty of the segment's heading during the span, degrees:
    /// its filter's for a rejected field, the joint constraint's for a bent one.
    pub peak_heading_sigma_deg: f32,
    /// Bent only: the largest heading correction the joints applied, degrees.
    pub peak_correction_deg: Option<f32>,
}

impl FieldSpan {
    /// Checks the index, the times and the figures.
    pub fn validate(&self) -> Result<(), WireError> {
        let bad = |what: String| WireError::BadFieldSpan {
            span_index: self.span_index,
            what,
        };
        if self.span_index >= limits::MAX_FIELD_SPANS_PER_SESSION {
            return Err(bad(format!(
                "span_index must be below {}",
                limits::MAX_FIELD_SPANS_PER_SESSION
            )));
        }
        if self.start_t_us < 0 || self.end_t_us < self.start_t_us {
            return Err(bad(format!(
                "needs 0 <= start_t_us <= end_t_us (got {} and {})",
                self.start_t_us, self.end_t_us
            )));
        }
        if !(self.peak_heading_sigma_deg.is_finite()
            && (0.0..=180.0).contains(&self.peak_heading_sigma_deg))
        {
            return Err(bad(format!(
                "peak_heading_sigma_deg {} outside 0..=180",
                self.peak_heading_sigma_deg
            )));
        }
        match (self.kind, self.peak_correction_deg) {
            (FieldKind::Rejected, None) => {}
            (FieldKind::Rejected, Some(_)) => {
                return Err(bad("peak_correction_deg is for bent spans only".into()));
            }
            (FieldKind::Bent, Some(c)) if c.is_finite() && (0.0..=180.0).contains(&c) => {}
            (FieldKind::Bent, c) => {
                return Err(bad(format!(
                    "a bent span needs peak_correction_deg within 0..=180 (got {c:?})"
                )));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::AgentMessage;

    /// The message as docs/ingest-protocol.md shows it, written by hand.
    #[test]
    fn parses_the_documented_message_and_refuses_bad_ones() {
        let text = r#"{"type":"field","session_id":"6f1c1a3e-8a3b-4c5d-9e7f-1a2b3c4d5e6f","span_index":0,"segment":"forearm","kind":"bent","start_t_us":50000000,"end_t_us":172000000,"peak_heading_sigma_deg":2.3,"peak_correction_deg":40.7}"#;
        let AgentMessage::Field(f) = AgentMessage::parse(text).unwrap() else {
            panic!("not a field span");
        };
        assert_eq!((f.segment, f.kind), (Segment::Forearm, FieldKind::Bent));
        assert_eq!((f.start_t_us, f.end_t_us), (50_000_000, 172_000_000));
        assert_eq!(f.peak_correction_deg, Some(40.7));
        assert_eq!(
            AgentMessage::parse(&AgentMessage::Field(f.clone()).to_json()).unwrap(),
            AgentMessage::Field(f)
        );
        for bad in [
            text.replace(r#""end_t_us":172000000"#, r#""end_t_us":1"#),
            text.replace(r#","peak_correction_deg":40.7"#, ""),
            text.replace(r#""kind":"bent""#, r#""kind":"rejected""#),
            text.replace(r#""span_index":0"#, r#""span_index":100000"#),
            text.replace(r#""segment":"forearm""#, r#""segment":"elbow""#),
            text.replace(
                r#""peak_heading_sigma_deg":2.3"#,
                r#""peak_heading_sigma_deg":-1"#,
            ),
            text.replace('}', r#","extra":1}"#),
        ] {
            assert!(AgentMessage::parse(&bad).is_err(), "accepted {bad}");
        }
    }
}
