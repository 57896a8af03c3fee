//! The magnetic-trust part of a session's results (`rom.field`): the spans the agent
//! reported (protocol version 4, [`telearm_wire::FieldSpan`]), each with the angles it
//! touched, and per angle how long its heading rested on something other than the
//! magnetometers and how uncertain it became.
//!
//! - A span at a segment touches the angles computed from that segment's sensor
//!   ([`telearm_wire::Segment::joints`]): a rejected field at the upper arm the shoulder's
//!   three and the elbow's two; a bent one at the forearm the elbow's, pronation and the
//!   wrist's.
//! - Per angle, `rejected_s` and `bent_s` are the time covered by at least one span of that
//!   kind at one of its two segments (overlapping spans count once), clipped to the
//!   session's samples; `worst_heading_sigma_deg` is the largest 1-sigma heading
//!   uncertainty of those spans.
//! - Quality: a heading 1-sigma above [`FAIR_ABOVE_SIGMA_DEG`] lowers the session to `fair`,
//!   above [`POOR_ABOVE_SIGMA_DEG`] to `poor`, with a reason naming the segment, the time and
//!   the angles. Why these: the accuracy the angles are validated to is 1-3 deg
//!   (docs/joint-angles.md); an angle whose segment's heading is known only to 5 deg can be
//!   off by about that much, to 15 deg by more than a clinically meaningful change. The
//!   spans measured on the simulator's long sessions (a steel table under the forearm and
//!   hand, a magnet at the upper arm for 90 s) peak at 1.6-2.6 deg, and their angles stay
//!   within 3.5 deg RMSE (motion/tests/long_sessions.rs): those sessions stay `good`, and
//!   the spans tell the physician where to look.
//! - A session of an agent older than protocol version 4, or one recorded without the
//!   magnetometer (6D: its calibration quality already says so), has no spans; `measured`
//!   says which ([`FieldMeasured`]), so that "no span" is read as "none happened" only
//!   when the agent could have reported one.

use serde::{Deserialize, Serialize};
use telearm_wire::{FieldKind, FieldSpan, Joint, Segment};

use super::{QualityFlag, SessionRom};

/// A heading 1-sigma above this lowers a session to `fair`, deg.
pub const FAIR_ABOVE_SIGMA_DEG: f64 = 5.0;
/// ... and above this to `poor`, deg.
pub const POOR_ABOVE_SIGMA_DEG: f64 = 15.0;

/// Whether a session's agent could report spans at all.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FieldMeasured {
    /// The agent reports spans (protocol version [`telearm_wire::FIELD_SPANS_SINCE`] or
    /// later, magnetometers in use): no span means no disturbance was detected.
    #[default]
    Reported,
    /// Recorded without the magnetometers: `calibration_quality` below
    /// [`telearm_wire::CALIBRATION_POOR_BELOW`], which the protocol gives a session
    /// recorded without sensor calibration, in 6D
    /// (docs/ingest-protocol.md, session start).
    NoMagnetometer,
    /// The agent's protocol is older than version 4: nothing was measured.
    OlderAgent,
    /// Stored before the server kept the agent's protocol version (schema version 8): a
    /// session without spans may or may not have been watched, and the report must not
    /// tell the physician to update a program that may have been current.
    Unknown,
}

impl FieldMeasured {
    /// From the session's stored agent protocol version and calibration quality.
    pub fn of(agent_protocol: Option<u32>, calibration_quality: f64) -> Self {
        match agent_protocol {
            Some(v) if v >= telearm_wire::FIELD_SPANS_SINCE => {
                if calibration_quality < telearm_wire::CALIBRATION_POOR_BELOW {
                    FieldMeasured::NoMagnetometer
                } else {
                    FieldMeasured::Reported
                }
            }
            Some(_) => FieldMeasured::OlderAgent,
            None => FieldMeasured::Unknown,
        }
    }
}

/// The field part of a session's results.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FieldReport {
    /// Whether the agent could report spans: without it no span says nothing.
    pub measured: FieldMeasured,
    /// The spans in time order.
    pub spans: Vec<SpanReport>,
    /// The angles touched by at least one span, in [`Joint::ALL`] order.
    pub joints: Vec<JointTrust>,
}

/// One span, on the session clock.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpanReport {
    pub segment: Segment,
    pub kind: FieldKind,
    /// Start and end, s.
    pub start_s: f64,
    pub end_s: f64,
    /// The segment's largest heading 1-sigma during the span, deg.
    pub peak_heading_sigma_deg: f64,
    /// Bent: the largest heading correction the joints applied, deg.
    pub peak_correction_deg: Option<f64>,
    /// The angles computed from this segment's sensor.
    pub joints: Vec<Joint>,
}

/// What the spans did to one angle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct JointTrust {
    pub joint: Joint,
    /// Time its heading rested on the gyroscope (a rejected field at one of its segments), s.
    pub rejected_s: f64,
    /// Time it rested on the joints' constraint (a bent field), s.
    pub bent_s: f64,
    /// The largest heading 1-sigma of those spans, deg.
    pub worst_heading_sigma_deg: f64,
}

/// Length of the union of `intervals`, s.
fn union_s(mut intervals: Vec<(f64, f64)>) -> f64 {
    intervals.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut total = 0.0;
    let mut current: Option<(f64, f64)> = None;
    for (a, b) in intervals {
        current = match current {
            Some((ca, cb)) if a <= cb => Some((ca, cb.max(b))),
            Some((ca, cb)) => {
                total += cb - ca;
                Some((a, b))
            }
            None => Some((a, b)),
        };
    }
    if let Some((a, b)) = current {
        total += b - a;
    }
    total
}

/// Fills `r.field` from the session's stored spans, clipped to `[first, last]` sample
/// time (s), and lowers its quality where a heading became too uncertain.
pub fn add_field(
    r: &mut SessionRom,
    measured: FieldMeasured,
    spans: &[FieldSpan],
    samples_s: Option<(f64, f64)>,
) {
    let (first, last) = samples_s.unwrap_or((0.0, 0.0));
    let mut reports: Vec<SpanReport> = spans
        .iter()
        .map(|s| SpanReport {
            segment: s.segment,
            kind: s.kind,
            start_s: s.start_t_us as f64 / 1e6,
            end_s: s.end_t_us as f64 / 1e6,
            peak_heading_sigma_deg: f64::from(s.peak_heading_sigma_deg),
            peak_correction_deg: s.peak_correction_deg.map(f64::from),
            joints: s.segment.joints().collect(),
        })
        .collect();
    reports.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
    let clip = |s: &SpanReport| {
        let (a, b) = (s.start_s.max(first), s.end_s.min(last));
        (a < b).then_some((a, b))
    };
    let mut joints = Vec::new();
    for joint in Joint::ALL {
        let touching: Vec<&SpanReport> = reports.iter().filter(|s| joint.uses(s.segment)).collect();
        if touching.is_empty() {
            continue;
        }
        let of_kind = |kind: FieldKind| {
            union_s(
                touching
                    .iter()
                    .filter(|s| s.kind == kind)
                    .filter_map(|s| clip(s))
                    .collect(),
            )
        };
        joints.push(JointTrust {
            joint,
            rejected_s: of_kind(FieldKind::Rejected),
            bent_s: of_kind(FieldKind::Bent),
            worst_heading_sigma_deg: touching
                .iter()
                .map(|s| s.peak_heading_sigma_deg)
                .fold(0.0, f64::max),
        });
    }
    for s in &reports {
        let flag = if s.peak_heading_sigma_deg > POOR_ABOVE_SIGMA_DEG {
            QualityFlag::Poor
        } else if s.peak_heading_sigma_deg > FAIR_ABOVE_SIGMA_DEG {
            QualityFlag::Fair
        } else {
            continue;
        };
        let what = match s.kind {
            FieldKind::Rejected => "magnetic field rejected",
            FieldKind::Bent => "magnetic field bent",
        };
        r.quality.lower(
            flag,
            format!(
                "{} heading uncertain to {:.1} deg ({what}, {:.0}-{:.0} s): {}",
                s.segment,
                s.peak_heading_sigma_deg,
                s.start_s,
                s.end_s,
                s.joints
                    .iter()
                    .map(|j| j.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        );
    }
    r.field = FieldReport {
        measured,
        spans: reports,
        joints,
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use uuid::Uuid;

    fn span(index: u32, segment: Segment, kind: FieldKind, s: (f64, f64), sigma: f32) -> FieldSpan {
        FieldSpan {
            session_id: Uuid::nil(),
            span_index: index,
            segment,
            kind,
            start_t_us: (s.0 * 1e6) as i64,
            end_t_us: (s.1 * 1e6) as i64,
            peak_heading_sigma_deg: sigma,
            peak_correction_deg: (kind == FieldKind::Bent).then_some(40.0),
        }
    }

    /// Hand-worked: a bent field at the forearm 50-172 s and at the hand 51-170 s, a
    /// rejected one at the upper arm 46-134 s, in a session of samples 0-180 s. The wrist
    /// is touched by both bent spans: 50-172 = 122 s, once. The elbow by the forearm's bent
    /// (122 s) and the upper arm's rejected (88 s). The thorax by nothing, but the
    /// shoulder by the upper arm. Sigmas of 2.4 deg leave the quality good.
    #[test]
    fn angles_touched_and_their_times() {
        let mut r = crate::rom::compute(&[], 100.0, 1.0, &[]);
        let before = r.quality.clone();
        let spans = [
            span(1, Segment::Hand, FieldKind::Bent, (51.0, 170.0), 2.4),
            span(0, Segment::Forearm, FieldKind::Bent, (50.0, 172.0), 2.3),
            span(
                2,
                Segment::UpperArm,
                FieldKind::Rejected,
                (46.0, 134.0),
                1.6,
            ),
        ];
        add_field(&mut r, FieldMeasured::Reported, &spans, Some((0.0, 180.0)));
        assert_eq!(r.quality, before);
        let order: Vec<Segment> = r.field.spans.iter().map(|s| s.segment).collect();
        assert_eq!(order, [Segment::UpperArm, Segment::Forearm, Segment::Hand]);
        let by = |j: Joint| r.field.joints.iter().find(|t| t.joint == j).unwrap();
        let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
        let wrist = by(Joint::WristFlexion);
        assert!(
            close(wrist.bent_s, 122.0) && close(wrist.rejected_s, 0.0),
            "{wrist:?}"
        );
        assert!(close(wrist.worst_heading_sigma_deg, 2.4f32 as f64));
        let elbow = by(Joint::ElbowFlexion);
        assert!(
            close(elbow.bent_s, 122.0) && close(elbow.rejected_s, 88.0),
            "{elbow:?}"
        );
        let shoulder = by(Joint::ShoulderRotation);
        assert!(close(shoulder.rejected_s, 88.0) && close(shoulder.bent_s, 0.0));
        assert_eq!(r.field.joints.len(), 7);
    }

    /// A span running past the samples counts only within them; a heading 1-sigma of 6
    /// deg lowers the session to fair, one of 20 to poor, with the segment and angles named.
    #[test]
    fn clipped_and_the_quality_lowered() {
        let mut r = crate::rom::compute(&[], 100.0, 1.0, &[]);
        r.quality = crate::rom::Quality {
            flag: QualityFlag::Good,
            reasons: vec![],
            ..r.quality
        };
        add_field(
            &mut r,
            FieldMeasured::Reported,
            &[span(
                0,
                Segment::Thorax,
                FieldKind::Rejected,
                (170.0, 200.0),
                6.0,
            )],
            Some((0.0, 180.0)),
        );
        assert_eq!(r.field.joints.len(), 3);
        assert!((r.field.joints[0].rejected_s - 10.0).abs() < 1e-9);
        assert_eq!(r.quality.flag, QualityFlag::Fair);
        assert_eq!(
            r.quality.reasons,
            [
                "thorax heading uncertain to 6.0 deg (magnetic field rejected, 170-200 s): \
              shoulder_flexion, shoulder_abduction, shoulder_rotation"
            ]
        );
        add_field(
            &mut r,
            FieldMeasured::Reported,
            &[span(0, Segment::Hand, FieldKind::Bent, (10.0, 20.0), 20.0)],
            Some((0.0, 180.0)),
        );
        assert_eq!(r.quality.flag, QualityFlag::Poor);
        assert_eq!(r.field.spans.len(), 1, "replaced, not appended");
    }

    /// "No span" means "none detected" only for an agent that could report one: protocol
    /// version 4 or later with the magnetometers in use.
    #[test]
    fn whether_spans_were_measured() {
        use FieldMeasured::*;
        assert_eq!(FieldMeasured::of(Some(4), 1.0), Reported);
        assert_eq!(FieldMeasured::of(Some(5), 0.7), Reported);
        // The agent's quality without sensor calibration (6D).
        assert_eq!(FieldMeasured::of(Some(4), 0.4), NoMagnetometer);
        assert_eq!(FieldMeasured::of(Some(3), 1.0), OlderAgent);
        assert_eq!(FieldMeasured::of(Some(3), 0.4), OlderAgent);
        // Stored before the version was kept: not known, not "older".
        assert_eq!(FieldMeasured::of(None, 1.0), Unknown);
        assert_eq!(FieldMeasured::of(None, 0.4), Unknown);
        assert_eq!(
            serde_json::to_value(NoMagnetometer).unwrap(),
            serde_json::json!("no_magnetometer")
        );
    }
}
