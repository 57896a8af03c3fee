//! One session being recorded: the joint-angle steps become wire samples on the session
//! clock, grouped into batches for the spool, with what a restarted agent needs to continue
//! the session (the journal, resume.rs).

use std::time::{Duration, Instant};

use telearm_motion::joints::{Joint, Side};
use telearm_motion::repetitions::{RepetitionConfig, detect_repetitions};
use telearm_motion::trust::{self, FieldTrust, TrustInput};
use telearm_wire::{AgentMessage, Batch, FieldSpan, SessionStart};
use uuid::Uuid;

use crate::pipeline::{Step, StepOutput};
use crate::resume::{self, Anchor, OpenSession, Unfinished};

/// Samples per upload batch: one second at 100 Hz.
pub const BATCH_SAMPLES: usize = 100;
/// Longest a partial batch waits before it is spooled anyway while offline: few, large
/// spool files for a queue that may grow for days.
pub const BATCH_MAX_AGE: Duration = Duration::from_secs(1);

/// Now on the computer's wall clock, ms since the Unix epoch (0 before 1970).
pub fn unix_ms_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

/// The joint whose repetitions are counted for an exercise name.
pub fn counted_joint(exercise: &str) -> Joint {
    match exercise {
        "shoulder_extension" => Joint::ShoulderFlexion,
        "reach" => Joint::ShoulderFlexion,
        "drink" => Joint::ElbowFlexion,
        "comb_hair" => Joint::ShoulderAbduction,
        name => Joint::from_name(name).unwrap_or(Joint::ShoulderFlexion),
    }
}

/// The board's counter at session time `t_us` (the resumed session's last sample), from a
/// journal: its own if the journal reaches that sample, else (a batch spooled after the
/// journal was written, by a crash between the two writes) derived along the board clock,
/// which within one connection advances exactly as the session time does
/// ([`SessionRecorder::push`]), unless the board was re-plugged since the journal's sample.
fn board_counter_at(j: &OpenSession, t_us: i64) -> Option<u32> {
    let board = j.last_board_t_us?;
    if j.last_t_us >= t_us {
        return Some(board);
    }
    if !j.board_clock_continues {
        return None;
    }
    let ahead = u32::try_from(t_us - j.last_t_us).ok()?;
    Some(board.wrapping_add(ahead))
}

/// One session being recorded: batches of wire samples with session-relative times.
pub struct SessionRecorder {
    pub(crate) id: Uuid,
    pub(crate) side: Side,
    /// Sent in the session start ([`super::quality::CALIBRATION_QUALITY_FRESH`] and the others).
    pub(crate) calibration_quality: f32,
    pub(crate) exercise: String,
    pub(crate) sample_rate_hz: f32,
    pub(crate) started_at_unix_ms: i64,
    pub(crate) board_device_id: u64,
    /// The session clock (wall time since the session's time zero, us) is
    /// `clock_offset_us + clock_origin.elapsed()`: it measures pauses in the stream.
    pub(crate) clock_origin: Instant,
    pub(crate) clock_offset_us: i64,
    /// Board time of the first step since the board (re)connected, and the session time
    /// (us) it corresponds to: the board clock restarts when it is re-plugged.
    pub(crate) board_t0_s: Option<f64>,
    pub(crate) session_t0_us: i64,
    /// Where the stream stopped, for placing the first sample after a pause
    /// (re-plug, resume); `None` for a new session (its first sample is at 0).
    pub(crate) pending_anchor: Option<Anchor>,
    pub(crate) last_t_us: i64,
    /// The angles of the last sample sent (as sent, f32).
    pub(crate) last_angles: [f32; 7],
    pub(crate) last_board_t_us: Option<u32>,
    /// The board was re-plugged after the last sample (its clock may have restarted).
    pub(crate) replugged_since_last: bool,
    pub(crate) last_clock_us: i64,
    pub(crate) next_seq: u64,
    pub(crate) batch: Vec<telearm_wire::Sample>,
    pub(crate) batch_started: Instant,
    pub(crate) samples: u64,
    pub(crate) joint: Joint,
    pub(crate) series_t: Vec<f64>,
    pub(crate) series_deg: Vec<f64>,
    pub(crate) reps_cache: (usize, usize),
    /// The magnetic trust of the session's steps (on the session clock).
    pub(crate) trust: FieldTrust,
    /// Index of the next field span: after those of an earlier run still in the spool
    /// ([`resume::next_field_span_index`]).
    pub(crate) next_span_index: u32,
    /// Field spans ended and not yet taken ([`SessionRecorder::take_field_spans`]).
    pub(crate) ended_spans: Vec<AgentMessage>,
}

impl SessionRecorder {
    pub fn start(
        side: Side,
        exercise: &str,
        sample_rate_hz: f32,
        backdate_ms: i64,
        board_device_id: u64,
        calibration_quality: f32,
    ) -> Self {
        SessionRecorder {
            id: Uuid::new_v4(),
            side,
            calibration_quality,
            exercise: exercise.to_string(),
            sample_rate_hz,
            started_at_unix_ms: unix_ms_now() - backdate_ms,
            board_device_id,
            clock_origin: Instant::now(),
            clock_offset_us: 0,
            board_t0_s: None,
            session_t0_us: 0,
            pending_anchor: None,
            last_t_us: -1,
            last_angles: [0.0; 7],
            last_board_t_us: None,
            replugged_since_last: false,
            last_clock_us: 0,
            next_seq: 0,
            batch: Vec::new(),
            batch_started: Instant::now(),
            samples: 0,
            joint: counted_joint(exercise),
            series_t: Vec::new(),
            series_deg: Vec::new(),
            reps_cache: (0, 0),
            trust: FieldTrust::default(),
            next_span_index: 0,
            ended_spans: Vec::new(),
        }
    }

    /// Continues an unfinished session of an earlier run: same id and start, seq after
    /// the last spooled batch, time after its last sample (resume.rs).
    pub fn resume(u: &Unfinished, side: Side, board_device_id: u64) -> Self {
        let mut s = Self::start(
            side,
            &u.start.exercise,
            u.start.sample_rate_hz,
            0,
            board_device_id,
            // As first sent: a session start is re-sent with the same fields.
            u.start.calibration_quality,
        );
        s.id = u.start.session_id;
        s.started_at_unix_ms = u.start.started_at_unix_ms;
        s.next_seq = u.next_seq();
        s.last_t_us = u.last_t_us();
        let journal = u.journal.as_ref();
        let board_anchor = journal.and_then(|j| board_counter_at(j, s.last_t_us));
        // The session clock now: the journal's sample was sent at its session time, and
        // the wall clock has run since.
        let paused_ms = journal.map_or(0, |j| (unix_ms_now() - j.last_sample_unix_ms).max(0));
        let journal_t_us = journal.map_or(s.last_t_us, |j| j.last_t_us).max(0);
        s.last_clock_us = s.last_t_us.max(0);
        s.clock_offset_us = journal_t_us + paused_ms * 1000;
        s.pending_anchor = Some(Anchor {
            last_t_us: s.last_t_us,
            last_board_t_us: board_anchor,
            clock_us: s.last_clock_us,
        });
        s
    }

    pub fn clock_us(&self) -> i64 {
        self.clock_offset_us + self.clock_origin.elapsed().as_micros() as i64
    }

    /// What a restarted agent needs to continue this session.
    pub fn journal(&self) -> OpenSession {
        OpenSession {
            session_id: self.id,
            board_device_id: self.board_device_id,
            side: self.side.name().into(),
            exercise: self.exercise.clone(),
            started_at_unix_ms: self.started_at_unix_ms,
            sample_rate_hz: self.sample_rate_hz,
            next_seq: self.next_seq,
            last_t_us: self.last_t_us,
            last_board_t_us: self.last_board_t_us,
            board_clock_continues: self.last_board_t_us.is_some() && !self.replugged_since_last,
            // The last sample's emit time on the wall clock (it was spooled just now, but
            // may have been read late).
            last_sample_unix_ms: unix_ms_now() - (self.clock_us() - self.last_clock_us) / 1000,
        }
    }

    pub fn start_message(&self) -> AgentMessage {
        AgentMessage::SessionStart(SessionStart {
            session_id: self.id,
            side: self.side,
            exercise: self.exercise.clone(),
            started_at_unix_ms: self.started_at_unix_ms,
            sample_rate_hz: self.sample_rate_hz,
            calibration_quality: self.calibration_quality,
        })
    }

    pub fn end_message(&self) -> AgentMessage {
        AgentMessage::SessionEnd {
            session_id: self.id,
            ended_at_unix_ms: self.started_at_unix_ms + (self.last_t_us.max(0) / 1000),
            last_seq: self.next_seq.checked_sub(1),
        }
    }

    pub fn duration_s(&self) -> f64 {
        self.last_t_us.max(0) as f64 * 1e-6
    }

    pub fn board_reconnected(&mut self) {
        // The filters restart: their fields' spans end where the board went.
        self.finish_field();
        self.board_t0_s = None;
        self.replugged_since_last = true;
        if self.last_t_us >= 0 {
            self.pending_anchor = Some(Anchor {
                last_t_us: self.last_t_us,
                last_board_t_us: self.last_board_t_us,
                clock_us: self.last_clock_us,
            });
        }
    }

    /// Adds a step (`board_t_us`: the board's counter of the reading that completed it,
    /// `lag_us`: how late that reading was read, [`resume::ReadLag`]); returns a full
    /// batch to spool.
    pub fn push(&mut self, step: &Step, board_t_us: u32, lag_us: i64) -> Option<AgentMessage> {
        let StepOutput::Angles { pose, segments } = &step.output else {
            return None;
        };
        let angles = pose.angles.to_array();
        let t0 = match self.board_t0_s {
            Some(t0) => t0,
            None => {
                self.session_t0_us = match self.pending_anchor.take() {
                    Some(anchor) => {
                        resume::continuation_t_us(&anchor, board_t_us, self.clock_us() - lag_us)
                    }
                    None => (self.last_t_us + 1).max(0),
                };
                self.board_t0_s = Some(step.t_s);
                step.t_s
            }
        };
        let t_us = self.session_t0_us + ((step.t_s - t0) * 1e6).round() as i64;
        self.series_t.push(t_us as f64 * 1e-6);
        self.series_deg.push(angles[self.joint.index()]);
        // Samples with a joint missing (a sensor out) are not sent: the gap in time marks
        // them, and the server flags the session's data quality.
        if t_us <= self.last_t_us || angles.iter().any(|a| !a.is_finite()) {
            return None;
        }
        if let Some(input) = &step.trust {
            let ended = self.trust.step(&TrustInput {
                t_s: t_us as f64 * 1e-6,
                ..*input
            });
            self.keep_spans(ended);
        }
        self.last_t_us = t_us;
        self.last_angles = angles.map(|a| a as f32);
        self.last_board_t_us = Some(board_t_us);
        self.replugged_since_last = false;
        // When the board sent it, on the session clock.
        self.last_clock_us = self.clock_us() - lag_us;
        if self.batch.is_empty() {
            self.batch_started = Instant::now();
        }
        let q =
            |q: &nalgebra::UnitQuaternion<f64>| [q.w as f32, q.i as f32, q.j as f32, q.k as f32];
        self.batch.push(telearm_wire::Sample {
            t_us,
            angles_deg: angles.map(|a| a as f32),
            orientations: [
                q(&segments[0]),
                q(&segments[1]),
                q(&segments[2]),
                q(&segments[3]),
            ],
        });
        self.samples += 1;
        if self.batch.len() >= BATCH_SAMPLES {
            self.flush()
        } else {
            None
        }
    }

    pub fn flush_if_old(&mut self, max_age: Duration) -> Option<AgentMessage> {
        if !self.batch.is_empty() && self.batch_started.elapsed() >= max_age {
            self.flush()
        } else {
            None
        }
    }

    pub fn flush(&mut self) -> Option<AgentMessage> {
        if self.batch.is_empty() {
            return None;
        }
        let samples = std::mem::take(&mut self.batch);
        let seq = self.next_seq;
        self.next_seq += 1;
        Some(AgentMessage::Batch(Batch {
            session_id: self.id,
            seq,
            samples,
        }))
    }

    /// Closes the field spans still open (the session or the board's stream ended).
    pub fn finish_field(&mut self) {
        let ended = self.trust.finish();
        self.keep_spans(ended);
    }

    /// The field spans ended since the last call, as messages to spool.
    pub fn take_field_spans(&mut self) -> Vec<AgentMessage> {
        std::mem::take(&mut self.ended_spans)
    }

    fn keep_spans(&mut self, spans: Vec<trust::FieldSpan>) {
        for span in spans {
            if self.next_span_index >= telearm_wire::limits::MAX_FIELD_SPANS_PER_SESSION {
                return; // more than a session can mean: the first ones tell the story
            }
            let to_us = |s: f64| (s * 1e6).round() as i64;
            self.ended_spans.push(AgentMessage::Field(FieldSpan {
                session_id: self.id,
                span_index: self.next_span_index,
                segment: span.segment,
                kind: span.kind,
                start_t_us: to_us(span.start_s),
                end_t_us: to_us(span.end_s),
                peak_heading_sigma_deg: span.peak_sigma_deg.clamp(0.0, 180.0) as f32,
                peak_correction_deg: span.peak_offset_deg.map(|c| c.clamp(0.0, 180.0) as f32),
            }));
            self.next_span_index += 1;
        }
    }

    /// Repetitions of the counted joint so far (recomputed at most every second).
    pub fn repetitions(&mut self) -> usize {
        let n = self.series_t.len();
        if n >= self.reps_cache.0 + 100 || (n > 0 && self.reps_cache.0 == 0) {
            let reps = detect_repetitions(
                &self.series_t,
                &self.series_deg,
                &RepetitionConfig::default(),
            );
            self.reps_cache = (n, reps.len());
        }
        self.reps_cache.1
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;
    use telearm_motion::joints::ArmPose;
    use telearm_wire::FieldKind;
    use telearm_wire::Segment;

    /// A 9D step at board time `t_s` whose forearm joint offset is `offset_deg`.
    fn step(t_s: f64, offset_deg: f64) -> Step {
        let id = UnitQuaternion::identity();
        Step {
            t_s,
            sensors: [id; 4],
            output: StepOutput::Angles {
                pose: ArmPose::default(),
                segments: [id; 4],
            },
            trust: Some(TrustInput {
                t_s,
                rejected: [false; 4],
                heading_sigma_deg: [0.5; 4],
                joint_offsets_deg: (offset_deg, 0.0),
                joint_offset_sigmas_deg: (1.2, 0.5),
            }),
        }
    }

    /// The board's clock starts at 1000 s; the session's at 0. A forearm offset of 12 deg
    /// from 3 s to 9 s of the session gives a bent span at the forearm and the hand (whose
    /// heading the joints correct by both offsets) on the session clock, numbered from
    /// the index the spool said; a second one still open when the board is unplugged is
    /// closed there, with the next index.
    #[test]
    fn field_spans_on_the_session_clock_with_their_indices() {
        let mut r = SessionRecorder::start(Side::Right, "elbow_flexion", 100.0, 0, 7, 1.0);
        r.next_span_index = 4;
        for i in 0..1200 {
            let t = f64::from(i) * 0.01;
            let offset = if (3.0..9.0).contains(&t) { 12.0 } else { 0.0 };
            r.push(&step(1000.0 + t, offset), i, 0);
        }
        let spans = r.take_field_spans();
        let got: Vec<(Segment, u32, i64, i64)> = spans
            .iter()
            .map(|m| match m {
                AgentMessage::Field(f) => {
                    assert_eq!(f.session_id, r.id);
                    assert_eq!(f.kind, FieldKind::Bent);
                    assert_eq!(f.peak_correction_deg, Some(12.0));
                    (f.segment, f.span_index, f.start_t_us, f.end_t_us)
                }
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(
            got,
            [
                (Segment::Forearm, 4, 3_000_000, 8_990_000),
                (Segment::Hand, 5, 3_000_000, 8_990_000)
            ]
        );
        assert!(r.take_field_spans().is_empty());
        for i in 1200..1500 {
            r.push(&step(1000.0 + f64::from(i) * 0.01, 20.0), i, 0);
        }
        r.board_reconnected();
        let spans = r.take_field_spans();
        assert_eq!(spans.len(), 2);
        match &spans[0] {
            AgentMessage::Field(f) => {
                assert_eq!(
                    (f.span_index, f.start_t_us, f.end_t_us),
                    (6, 12_000_000, 14_990_000)
                );
            }
            other => panic!("{other:?}"),
        }
    }

    /// 200 samples at 100 Hz from board time 5 s: two full batches (seq 0 and 1), the
    /// journal as written after batch 0, and the session start.
    fn two_batches(replug_after_first: bool) -> (SessionRecorder, OpenSession, SessionStart) {
        let mut r = SessionRecorder::start(Side::Right, "elbow_flexion", 100.0, 0, 7, 1.0);
        let mut journal = None;
        for i in 0..200u32 {
            let board_us = 5_000_000 + i * 10_000;
            if let Some(AgentMessage::Batch(b)) =
                r.push(&step(f64::from(board_us) * 1e-6, 0.0), board_us, 0)
                && b.seq == 0
            {
                if replug_after_first {
                    r.board_reconnected();
                }
                journal = Some(r.journal());
            }
        }
        let AgentMessage::SessionStart(start) = r.start_message() else {
            panic!("a session start");
        };
        (r, journal.expect("batch 0"), start)
    }

    /// Killed between spooling batch 1 and writing its journal: the spool is one batch
    /// ahead of the journal. The restarted agent still continues on the board's time axis
    /// (the CI failure of 25 Dec: the resumed run was 31.8 ms off the first run's).
    #[test]
    fn a_batch_spooled_after_the_journal_keeps_the_board_time_axis() {
        let (r, journal, start) = two_batches(false);
        assert!(journal.board_clock_continues);
        assert_eq!(journal.last_t_us, 990_000);
        assert_eq!(r.last_t_us, 1_990_000);
        let u = Unfinished {
            start,
            journal: Some(journal),
            spooled_last: Some((1, r.last_t_us)),
        };
        let mut resumed = SessionRecorder::resume(&u, Side::Right, 7);
        assert_eq!(resumed.next_seq, 2);
        assert_eq!(
            resumed.pending_anchor.and_then(|a| a.last_board_t_us),
            Some(5_000_000 + 199 * 10_000),
            "the board counter of the spool's last sample"
        );
        // The board ran on for half a second while the agent was down.
        let board_us = 5_000_000 + 250 * 10_000;
        resumed.push(&step(f64::from(board_us) * 1e-6, 0.0), board_us, 0);
        let offset = |t_us: i64, board_us: u32| t_us - i64::from(board_us);
        assert_eq!(
            offset(resumed.last_t_us, board_us),
            offset(r.last_t_us, 5_000_000 + 199 * 10_000),
            "session time = board time + the first run's offset"
        );
    }

    /// A re-plug after the journal's sample (the journal rewritten then): the board's clock
    /// may have restarted, so a batch spooled after the journal says nothing about it and
    /// the wall clock measures the pause.
    #[test]
    fn after_a_replug_the_journal_does_not_vouch_for_the_board_clock() {
        let (r, journal, start) = two_batches(true);
        assert!(!journal.board_clock_continues);
        let u = Unfinished {
            start,
            journal: Some(journal),
            spooled_last: Some((1, r.last_t_us)),
        };
        let resumed = SessionRecorder::resume(&u, Side::Right, 7);
        assert_eq!(resumed.pending_anchor.and_then(|a| a.last_board_t_us), None);
        // With the journal at the last sample the counter is its own, re-plug or not.
        let mut at_last = u.clone();
        if let Some(j) = &mut at_last.journal {
            j.last_t_us = r.last_t_us;
        }
        let resumed = SessionRecorder::resume(&at_last, Side::Right, 7);
        assert_eq!(
            resumed.pending_anchor.and_then(|a| a.last_board_t_us),
            Some(5_000_000 + 99 * 10_000)
        );
    }
}
