//! Per-sensor magnetic trust: when, and at which segment, the magnetic field could not be
//! taken as the Earth's during a session, and how well the heading was known meanwhile.
//!
//! The heading of each sensor comes from its magnetometer; nothing else in the chain
//! observes it, except the elbow and wrist, whose missing degrees of freedom tell the
//! forearm's heading relative to the upper arm and the hand's relative to the forearm
//! ([`crate::heading`]). Two things can go wrong with a sensor's field, and each is seen
//! by a different part:
//!
//! * [`FieldKind::Rejected`]: the field's norm or dip left the learned reference (a magnet,
//!   a loudspeaker, a steel frame close by): the orientation filter stops trusting it
//!   ([`crate::ekf::MagState::Disturbed`] / `DisturbedLong`) and the heading runs on the
//!   gyroscope, whose bias uncertainty makes its 1-sigma error grow
//!   ([`crate::ekf::OrientationFilter::heading_sigma_rad`]).
//! * [`FieldKind::Bent`]: the field's direction turned with norm and dip unchanged (a
//!   soft-iron table under the forearm and hand). No filter can tell; it follows the wrong
//!   north, and the joint constraint's heading offset grows to what it followed
//!   ([`crate::heading::JointHeading::offsets_deg`]; the hand's correction relative to
//!   the upper arm is the sum of both offsets). The angles then hold on the joints' word,
//!   known to the offset's 1-sigma ([`crate::heading::JointHeading::offset_sigmas_deg`]).
//!   The span lasts as long as the correction does: after the field is straight again
//!   the filter takes tens of seconds to return to the true north, and the joints hold
//!   the heading until it has.
//!
//! A span starts when a segment's state enters a kind and ends when it leaves it; spans
//! shorter than `min_span_s` are dropped (a passing glitch says nothing to a physician).
//! Each reports its peak heading uncertainty and, for a bent field, the largest
//! correction the joints applied. Which angles a span touches is the segment's
//! ([`telearm_body::Segment::joints`]).

pub use telearm_body::FieldKind;
use telearm_body::{SEGMENT_COUNT, Segment};

/// Thresholds of [`FieldTrust`]. The defaults were chosen on the simulator's long
/// sessions with seeds 1 and 2 and checked on seeds 3-5 (motion/tests/field_trust.rs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrustSettings {
    /// A joint heading offset (the elbow's for the forearm, the wrist's for the hand) of
    /// at least this magnitude starts a [`FieldKind::Bent`] span, deg. Default 8: the
    /// undisturbed long sessions' offsets stay below 4 (the constraint's own noise).
    pub bent_from_deg: f64,
    /// The span ends when the offset's magnitude falls below this, deg (hysteresis, so
    /// that an offset hovering at the threshold makes one span). Default 5.
    pub bent_until_deg: f64,
    /// Spans shorter than this are not reported, s. Default 2: the filter's own
    /// disturbance detector rejects single fast movements for fractions of a second.
    pub min_span_s: f64,
}

impl Default for TrustSettings {
    fn default() -> Self {
        TrustSettings {
            bent_from_deg: 8.0,
            bent_until_deg: 5.0,
            min_span_s: 2.0,
        }
    }
}

/// One period during which a segment's field was not trusted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FieldSpan {
    pub segment: Segment,
    pub kind: FieldKind,
    /// First and last step of the span, s (the session's clock as given to [`FieldTrust::step`]).
    pub start_s: f64,
    pub end_s: f64,
    /// Largest 1-sigma heading uncertainty during the span, deg: the filter's for a
    /// rejected field, the joint offset's for a bent one.
    pub peak_sigma_deg: f64,
    /// Bent only: largest heading correction the joints applied, deg (magnitude).
    pub peak_offset_deg: Option<f64>,
}

/// What [`FieldTrust::step`] needs of one step of the chain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrustInput {
    pub t_s: f64,
    /// Per sensor (segment order): whether its filter rejects the field now
    /// ([`crate::ekf::MagState::Disturbed`] or `DisturbedLong`).
    pub rejected: [bool; SEGMENT_COUNT],
    /// Per sensor: the filter's heading 1-sigma, deg.
    pub heading_sigma_deg: [f64; SEGMENT_COUNT],
    /// The joint constraint's offsets (forearm, hand), deg.
    pub joint_offsets_deg: (f64, f64),
    /// Their 1-sigma, deg.
    pub joint_offset_sigmas_deg: (f64, f64),
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Open {
    start_s: f64,
    last_s: f64,
    peak_sigma_deg: f64,
    peak_offset_deg: f64,
}

/// Tracks the spans of a session, step by step.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldTrust {
    settings: TrustSettings,
    /// Open span per segment and kind ([`FieldKind::index`]).
    open: [[Option<Open>; 2]; SEGMENT_COUNT],
}

impl Default for FieldTrust {
    fn default() -> Self {
        Self::new(TrustSettings::default())
    }
}

impl FieldTrust {
    pub fn new(settings: TrustSettings) -> Self {
        FieldTrust {
            settings,
            open: [[None; 2]; SEGMENT_COUNT],
        }
    }

    /// One step; returns the spans that ended with it (at most one per segment and kind).
    pub fn step(&mut self, input: &TrustInput) -> Vec<FieldSpan> {
        let mut ended = Vec::new();
        for segment in Segment::ALL {
            let k = segment.index();
            // Rejected: as the filter says.
            let rejected = input.rejected[k];
            self.advance(
                segment,
                FieldKind::Rejected,
                rejected,
                input.t_s,
                input.heading_sigma_deg[k],
                0.0,
                &mut ended,
            );
            // Bent: the forearm's and hand's joint offsets, with hysteresis.
            let joint = match segment {
                Segment::Forearm => {
                    Some((input.joint_offsets_deg.0, input.joint_offset_sigmas_deg.0))
                }
                // The hand's heading is corrected by both offsets (relative to the upper
                // arm: `Rz(-delta_fa - delta_h)`, crate::heading), so a field bent at the
                // forearm and hand alike shows at both.
                Segment::Hand => Some((
                    input.joint_offsets_deg.0 + input.joint_offsets_deg.1,
                    input
                        .joint_offset_sigmas_deg
                        .0
                        .hypot(input.joint_offset_sigmas_deg.1),
                )),
                Segment::Thorax | Segment::UpperArm => None,
            };
            if let Some((offset, sigma)) = joint {
                let magnitude = offset.abs();
                let bent = if self.open[k][1].is_some() {
                    magnitude >= self.settings.bent_until_deg
                } else {
                    magnitude >= self.settings.bent_from_deg
                };
                self.advance(
                    segment,
                    FieldKind::Bent,
                    bent && magnitude.is_finite(),
                    input.t_s,
                    sigma,
                    magnitude,
                    &mut ended,
                );
            }
        }
        ended
    }

    /// The session ended: closes the spans still open, at their last step.
    pub fn finish(&mut self) -> Vec<FieldSpan> {
        let mut ended = Vec::new();
        for segment in Segment::ALL {
            for kind in FieldKind::ALL {
                if let Some(open) = self.open[segment.index()][kind.index()].take() {
                    self.emit(segment, kind, open, &mut ended);
                }
            }
        }
        ended
    }

    #[allow(clippy::too_many_arguments)]
    fn advance(
        &mut self,
        segment: Segment,
        kind: FieldKind,
        active: bool,
        t_s: f64,
        sigma_deg: f64,
        offset_deg: f64,
        ended: &mut Vec<FieldSpan>,
    ) {
        let open = &mut self.open[segment.index()][kind.index()];
        match (active, open.as_mut()) {
            (true, Some(o)) => {
                o.last_s = t_s;
                o.peak_sigma_deg = o.peak_sigma_deg.max(finite_or_zero(sigma_deg));
                o.peak_offset_deg = o.peak_offset_deg.max(finite_or_zero(offset_deg));
            }
            (true, None) => {
                *open = Some(Open {
                    start_s: t_s,
                    last_s: t_s,
                    peak_sigma_deg: finite_or_zero(sigma_deg),
                    peak_offset_deg: finite_or_zero(offset_deg),
                });
            }
            (false, Some(_)) => {
                if let Some(o) = open.take() {
                    self.emit(segment, kind, o, ended);
                }
            }
            (false, None) => {}
        }
    }

    fn emit(&self, segment: Segment, kind: FieldKind, o: Open, ended: &mut Vec<FieldSpan>) {
        if o.last_s - o.start_s < self.settings.min_span_s {
            return;
        }
        ended.push(FieldSpan {
            segment,
            kind,
            start_s: o.start_s,
            end_s: o.last_s,
            peak_sigma_deg: o.peak_sigma_deg,
            peak_offset_deg: (kind == FieldKind::Bent).then_some(o.peak_offset_deg),
        });
    }
}

fn finite_or_zero(x: f64) -> f64 {
    if x.is_finite() { x } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(t_s: f64, rejected_forearm: bool, hand_offset_deg: f64) -> TrustInput {
        TrustInput {
            t_s,
            rejected: [false, false, rejected_forearm, false],
            heading_sigma_deg: [0.5, 0.5, 0.5 + t_s / 10.0, 0.5],
            joint_offsets_deg: (0.0, hand_offset_deg),
            joint_offset_sigmas_deg: (1.5, 2.0),
        }
    }

    /// Hand-made sequences: a rejection from 1 s to 4 s at the forearm (its filter's sigma
    /// rising 0.1 deg/s), a bent field at the hand whose offset rises to 12 deg and falls
    /// through the hysteresis band, a 1 s glitch that is dropped.
    #[test]
    fn spans_start_and_end_with_the_states() {
        let mut trust = FieldTrust::default();
        let mut spans = Vec::new();
        for i in 0..=1000 {
            let t = f64::from(i) * 0.01;
            let rejected = (1.0..=4.0).contains(&t) || (6.0..=7.0).contains(&t);
            // 0 until 2 s, up to 12 deg at 5 s, down to 0 at 8 s.
            let offset = if t < 2.0 {
                0.0
            } else if t < 5.0 {
                (t - 2.0) * 4.0
            } else {
                (12.0 - (t - 5.0) * 4.0).max(0.0)
            };
            spans.extend(trust.step(&input(t, rejected, -offset)));
        }
        spans.extend(trust.finish());
        assert_eq!(spans.len(), 2, "{spans:?}");
        let r = spans[0];
        assert_eq!((r.segment, r.kind), (Segment::Forearm, FieldKind::Rejected));
        assert!((r.start_s - 1.0).abs() < 0.011 && (r.end_s - 4.0).abs() < 0.011);
        assert!((r.peak_sigma_deg - 0.9).abs() < 0.01, "{r:?}");
        assert_eq!(r.peak_offset_deg, None);
        let b = spans[1];
        assert_eq!((b.segment, b.kind), (Segment::Hand, FieldKind::Bent));
        // Starts at 8 deg (t = 4 s), ends below 5 deg (t = 6.75 s).
        assert!((b.start_s - 4.0).abs() < 0.011, "{b:?}");
        assert!((b.end_s - 6.74).abs() < 0.011, "{b:?}");
        assert!((b.peak_offset_deg.unwrap() - 12.0).abs() < 0.05);
        assert!((b.peak_sigma_deg - 2.5).abs() < 1e-9, "{b:?}");
    }

    /// A span still open when the session ends is reported, up to its last step.
    #[test]
    fn open_spans_close_at_the_end() {
        let mut trust = FieldTrust::default();
        for i in 0..=300 {
            let t = f64::from(i) * 0.01;
            assert!(trust.step(&input(t, true, 0.0)).is_empty());
        }
        let spans = trust.finish();
        assert_eq!(spans.len(), 1);
        assert_eq!(spans[0].start_s, 0.0);
        assert!((spans[0].end_s - 3.0).abs() < 1e-9);
    }
}
