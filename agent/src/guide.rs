//! Guiding a session through its plan, set by set: what to say to the patient, and the set
//! marks for the server (protocol 3: `set_start`, `set_end`).
//!
//! For each item of the plan and each of its sets: announce the exercise (its name and
//! instructions in the patient's language), wait ([`GET_READY_S`] before the first set,
//! the item's rest between sets; [`Guide::skip_rest`] ends the wait early), start the set,
//! count its repetitions live and end it when the planned number is reached or after
//! [`set_timeout_s`]. The plan done (or [`Guide::finish`]), the guide is done. All times
//! are on the session clock (the samples' `t_us`), so a simulated board running faster
//! than real time rests faster too.
//!
//! The count is telearm-exercise's [`count_repetitions`] on the set's samples as the
//! server stores them (the angles sent, rounded to 0.01 deg: [`telearm_wire::stored_angle`],
//! from the set start's sample to the set end's), the same values and the same function
//! the server counts with, so the patient's count and the stored one agree.
//!
//! What the guide says is a [`Msg`] (messages.rs), rendered in the patient's language by
//! whoever says it, so the language can change mid-session.

use telearm_exercise::sets::count_repetitions;
use telearm_exercise::{Direction, ExerciseId};
use telearm_wire::{AgentMessage, DevicePlan, SetEnd, SetPlan, SetStart, Side};
use uuid::Uuid;

use crate::messages::Msg;

/// Seconds between the session's start (the calibration done) and the first set.
pub const GET_READY_S: f64 = 5.0;

/// Longest a set of `repetitions` waits for them, seconds: 10 s a repetition plus 20 s.
pub fn set_timeout_s(repetitions: u32) -> f64 {
    10.0 * f64::from(repetitions) + 20.0
}

/// Samples between two live recounts (0.25 s at 100 Hz).
const RECOUNT_EVERY: usize = 25;

/// One set to do.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedSet {
    /// Index of the plan item (in the whole plan, both arms).
    pub item_index: u32,
    /// 1-based number of the set within its item.
    pub set_number: u32,
    /// Sets of the item.
    pub sets: u32,
    pub exercise: ExerciseId,
    pub repetitions: u32,
    pub goal_deg: f64,
    pub tolerance_deg: f64,
    pub rest_s: f64,
    /// Trunk angle from which a repetition counts as compensated, degrees (the plan
    /// item's, else telearm-exercise's default).
    pub trunk_threshold_deg: f64,
}

/// A set that ended: what was planned and what was done.
#[derive(Debug, Clone, PartialEq)]
pub struct DoneSet {
    pub set: PlannedSet,
    /// Repetitions counted.
    pub count: usize,
    /// The set's amplitude in the exercise's direction, degrees (the highest angle; minus
    /// the lowest for a negative-direction exercise; the arc for a two-sided one), as
    /// stored; `None` for a set without samples.
    pub peak_deg: Option<f64>,
}

#[derive(Debug, Clone, PartialEq)]
enum State {
    /// Waiting until this session time (us) to start the next set; `rest`: after a set
    /// (else: getting ready for the first).
    Waiting { until_us: i64, rest: bool },
    /// A set runs.
    InSet {
        set_index: u32,
        start_us: i64,
        t_s: Vec<f64>,
        values: Vec<f64>,
        count: usize,
        counted_len: usize,
    },
    /// Every set is done (or the plan was stopped).
    Done,
}

/// What the guide wants done.
#[derive(Debug, Clone, PartialEq)]
pub enum GuideEvent {
    /// Tell the patient.
    Say(Msg),
    /// Spool this mark (after the batch holding the samples before it).
    Mark(AgentMessage),
    /// The plan is done.
    Finished,
}

/// Where the guide stands, for the patient's screen.
#[derive(Debug, Clone, PartialEq)]
pub enum GuidePhase {
    /// Before the first sample.
    NotStarted,
    /// Waiting before the first set (`rest` false) or between sets.
    Waiting {
        rest: bool,
        seconds_left: f64,
        next: PlannedSet,
    },
    /// A set runs, with its count so far.
    InSet { set: PlannedSet, count: usize },
    /// Every set is done or the plan was stopped.
    Done,
}

/// The guide of one session.
#[derive(Debug, Clone)]
pub struct Guide {
    session_id: Uuid,
    prescription_id: Uuid,
    side: Side,
    sets: Vec<PlannedSet>,
    /// Index into `sets` of the next or current set.
    pos: usize,
    next_set_index: u32,
    state: Option<State>,
    finished_said: bool,
    /// Session time of the last sample pushed.
    last_t_us: i64,
    done: Vec<DoneSet>,
}

impl Guide {
    /// A guide for `plan`'s items on `side` (items for the other arm are skipped); set
    /// indices start at `first_set_index` (after the sets of a resumed session).
    pub fn new(plan: &DevicePlan, side: Side, session_id: Uuid, first_set_index: u32) -> Guide {
        let mut sets = Vec::new();
        for (k, item) in plan.items.iter().enumerate() {
            if item.side != side {
                continue;
            }
            for n in 1..=item.sets {
                sets.push(PlannedSet {
                    item_index: k as u32,
                    set_number: n,
                    sets: item.sets,
                    exercise: item.exercise,
                    repetitions: item.repetitions,
                    goal_deg: item.goal_deg,
                    tolerance_deg: item.tolerance_deg,
                    rest_s: item.rest_s,
                    trunk_threshold_deg: item.trunk_threshold_deg.unwrap_or(
                        telearm_exercise::quality::QualityConfig::default().trunk_threshold_deg,
                    ),
                });
            }
        }
        Guide {
            session_id,
            prescription_id: plan.prescription_id,
            side,
            sets,
            pos: 0,
            next_set_index: first_set_index,
            state: None,
            finished_said: false,
            last_t_us: 0,
            done: Vec::new(),
        }
    }

    /// Sets this guide will run for the plan (0: nothing for this arm).
    pub fn planned_sets(&self) -> usize {
        self.sets.len()
    }

    /// The sets ended so far, in order.
    pub fn done_sets(&self) -> &[DoneSet] {
        &self.done
    }

    /// Every planned set, in order.
    pub fn sets(&self) -> &[PlannedSet] {
        &self.sets
    }

    fn announce(set: &PlannedSet, wait_s: f64) -> Msg {
        Msg::NextSet {
            exercise: set.exercise,
            set_number: set.set_number,
            sets: set.sets,
            repetitions: set.repetitions,
            wait_s,
        }
    }

    /// Ends the wait before the next set ("I'm ready"): the set starts with the next
    /// sample. Nothing happens outside a wait.
    pub fn skip_rest(&mut self) {
        if let Some(State::Waiting { until_us, .. }) = &mut self.state {
            *until_us = i64::MIN;
        }
    }

    /// Feeds one sample as sent (session time `t_us`, the seven angles as `f32`).
    pub fn push(&mut self, t_us: i64, angles_deg: &[f32; 7]) -> Vec<GuideEvent> {
        let mut out = Vec::new();
        self.last_t_us = t_us;
        let state = match self.state.take() {
            Some(s) => s,
            None => {
                // The session's first sample: get ready for the first set.
                match self.sets.first() {
                    Some(first) => {
                        out.push(GuideEvent::Say(Self::announce(first, GET_READY_S)));
                        State::Waiting {
                            until_us: t_us + (GET_READY_S * 1e6) as i64,
                            rest: false,
                        }
                    }
                    None => State::Done,
                }
            }
        };
        let state = match state {
            State::Waiting { until_us, .. } if t_us >= until_us => {
                let set = self.sets[self.pos].clone();
                let set_index = self.next_set_index;
                self.next_set_index += 1;
                out.push(GuideEvent::Mark(AgentMessage::SetStart(SetStart {
                    session_id: self.session_id,
                    set_index,
                    exercise: set.exercise,
                    side: self.side,
                    t_us,
                    plan: Some(SetPlan {
                        prescription_id: self.prescription_id,
                        item_index: set.item_index,
                        set_number: set.set_number,
                        sets: set.sets,
                        repetitions: set.repetitions,
                        goal_deg: set.goal_deg as f32,
                        tolerance_deg: set.tolerance_deg as f32,
                    }),
                })));
                out.push(GuideEvent::Say(Msg::StartNow));
                State::InSet {
                    set_index,
                    start_us: t_us,
                    t_s: Vec::new(),
                    values: Vec::new(),
                    count: 0,
                    counted_len: 0,
                }
            }
            other => other,
        };
        let state = match state {
            State::InSet {
                set_index,
                start_us,
                mut t_s,
                mut values,
                mut count,
                mut counted_len,
            } => {
                let set = self.sets[self.pos].clone();
                let primary = set.exercise.exercise().primary();
                t_s.push(t_us as f64 * 1e-6);
                // As the server stores it (0.01 deg), so both count the same values.
                values.push(f64::from(telearm_wire::stored_angle(
                    angles_deg[primary.joint.index()],
                )));
                let timed_out = (t_us - start_us) as f64 * 1e-6 >= set_timeout_s(set.repetitions);
                if t_s.len() >= counted_len + RECOUNT_EVERY || timed_out {
                    let before = count;
                    count = count_repetitions(primary.direction, &t_s, &values).len();
                    counted_len = t_s.len();
                    // Every new count, the last one too ("3 / 3" before "set done"), so the
                    // app's counter and voice reach the planned number.
                    if count > before {
                        out.push(GuideEvent::Say(Msg::Count {
                            count,
                            of: set.repetitions,
                        }));
                    }
                }
                if count >= set.repetitions as usize || timed_out {
                    out.push(GuideEvent::Mark(AgentMessage::SetEnd(SetEnd {
                        session_id: self.session_id,
                        set_index,
                        t_us,
                        repetitions: count as u32,
                    })));
                    out.push(GuideEvent::Say(if timed_out {
                        Msg::SetTimedOut {
                            exercise: set.exercise,
                            set_number: set.set_number,
                            count,
                            of: set.repetitions,
                        }
                    } else {
                        Msg::SetDone {
                            exercise: set.exercise,
                            set_number: set.set_number,
                            count,
                        }
                    }));
                    self.done.push(DoneSet {
                        peak_deg: amplitude(primary.direction, &values),
                        set: set.clone(),
                        count,
                    });
                    self.pos += 1;
                    match self.sets.get(self.pos) {
                        Some(next) => {
                            out.push(GuideEvent::Say(Self::announce(next, set.rest_s)));
                            State::Waiting {
                                until_us: t_us + (set.rest_s * 1e6) as i64,
                                rest: true,
                            }
                        }
                        None => State::Done,
                    }
                } else {
                    State::InSet {
                        set_index,
                        start_us,
                        t_s,
                        values,
                        count,
                        counted_len,
                    }
                }
            }
            other => other,
        };
        if state == State::Done && !self.finished_said {
            self.finished_said = true;
            out.push(GuideEvent::Say(Msg::PlanDone));
            out.push(GuideEvent::Finished);
        }
        self.state = Some(state);
        out
    }

    /// The session ends or the plan is stopped (Ctrl-C, `--duration`, the patient's
    /// "stop"): a set that runs is ended where it is, with its count so far (it happened;
    /// the server stores it with that count), and no further set starts.
    pub fn finish(&mut self, last_t_us: i64) -> Vec<GuideEvent> {
        self.finished_said = true;
        match self.state.replace(State::Done) {
            Some(State::InSet {
                set_index,
                values,
                t_s,
                ..
            }) => {
                let set = self.sets[self.pos].clone();
                let p = set.exercise.exercise().primary();
                let count = count_repetitions(p.direction, &t_s, &values).len();
                self.done.push(DoneSet {
                    peak_deg: amplitude(p.direction, &values),
                    set,
                    count,
                });
                self.pos += 1;
                vec![GuideEvent::Mark(AgentMessage::SetEnd(SetEnd {
                    session_id: self.session_id,
                    set_index,
                    t_us: last_t_us,
                    repetitions: count as u32,
                }))]
            }
            _ => Vec::new(),
        }
    }

    /// The sets done, per exercise in order ("Shoulder flexion 5+5, Elbow flexion 5+4":
    /// repetitions of each set), and how many of the planned sets that is.
    pub fn summary(&self) -> Msg {
        let mut parts: Vec<(ExerciseId, Vec<usize>)> = Vec::new();
        for d in &self.done {
            match parts.last_mut() {
                Some((last, counts)) if *last == d.set.exercise => counts.push(d.count),
                _ => parts.push((d.set.exercise, vec![d.count])),
            }
        }
        Msg::SetsSummary {
            done: self.done.len(),
            planned: self.sets.len(),
            per_exercise: parts,
        }
    }

    /// Where the guide stands now.
    pub fn phase(&self) -> GuidePhase {
        match (&self.state, self.sets.get(self.pos)) {
            (None, _) => GuidePhase::NotStarted,
            (Some(State::InSet { count, .. }), Some(s)) => GuidePhase::InSet {
                set: s.clone(),
                count: *count,
            },
            (Some(State::Waiting { until_us, rest }), Some(s)) => GuidePhase::Waiting {
                rest: *rest,
                seconds_left: (until_us.saturating_sub(self.last_t_us)).max(0) as f64 * 1e-6,
                next: s.clone(),
            },
            _ => GuidePhase::Done,
        }
    }

    /// One line for the status: the set in progress and its count, or what comes next.
    pub fn status(&self) -> Option<Msg> {
        match self.phase() {
            GuidePhase::InSet { set, count } => Some(Msg::StatusSet {
                exercise: set.exercise,
                set_number: set.set_number,
                sets: set.sets,
                count,
                of: set.repetitions,
            }),
            GuidePhase::Waiting {
                seconds_left, next, ..
            } => Some(Msg::StatusNextSet {
                exercise: next.exercise,
                set_number: next.set_number,
                sets: next.sets,
                seconds_left,
            }),
            GuidePhase::NotStarted | GuidePhase::Done => None,
        }
    }
}

/// A set's amplitude in `direction` over its stored values (see [`DoneSet::peak_deg`]).
fn amplitude(direction: Direction, values: &[f64]) -> Option<f64> {
    let finite = values.iter().copied().filter(|v| v.is_finite());
    let (lo, hi) = finite.fold(None, |acc: Option<(f64, f64)>, v| match acc {
        None => Some((v, v)),
        Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
    })?;
    Some(match direction {
        Direction::Positive => hi,
        Direction::Negative => -lo,
        Direction::Both => hi - lo,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use telearm_exercise::Language;
    use telearm_wire::PlanItem;

    fn plan() -> DevicePlan {
        DevicePlan {
            prescription_id: Uuid::nil(),
            created_at_ms: 0,
            sessions_per_week: 3,
            items: vec![
                PlanItem {
                    exercise: ExerciseId::ElbowFlexion,
                    side: Side::Right,
                    sets: 2,
                    repetitions: 3,
                    goal_deg: 120.0,
                    tolerance_deg: 5.0,
                    hold_s: None,
                    rest_s: 10.0,
                    trunk_threshold_deg: None,
                },
                PlanItem {
                    exercise: ExerciseId::ShoulderFlexion,
                    side: Side::Left,
                    sets: 1,
                    repetitions: 3,
                    goal_deg: 90.0,
                    tolerance_deg: 5.0,
                    hold_s: None,
                    rest_s: 10.0,
                    trunk_threshold_deg: None,
                },
            ],
        }
    }

    /// A patient who waits, then does elbow bumps of 100 deg (3 s each) whenever a set
    /// runs: the guide starts sets after the get-ready time and the rest, counts 3 in each,
    /// ends them at the third repetition, skips the other arm's item and finishes.
    #[test]
    fn runs_the_plan_set_by_set_with_marks() {
        let mut g = Guide::new(&plan(), Side::Right, Uuid::nil(), 0);
        assert_eq!(g.planned_sets(), 2);
        let mut marks = Vec::new();
        let mut finished_at = None;
        let mut set_start: Option<f64> = None;
        for i in 0..12_000i64 {
            let t = i as f64 / 100.0;
            let mut a = [0.0f32; 7];
            if let Some(s) = set_start {
                let u = (t - s - 1.0).rem_euclid(3.0);
                if t - s > 1.0 && u < 2.0 {
                    a[3] = (50.0 - 50.0 * (std::f64::consts::PI * u).cos()) as f32;
                }
            }
            for e in g.push(i * 10_000, &a) {
                match e {
                    GuideEvent::Mark(m @ AgentMessage::SetStart(_)) => {
                        set_start = Some(t);
                        marks.push(m);
                    }
                    GuideEvent::Mark(m) => {
                        set_start = None;
                        marks.push(m);
                    }
                    GuideEvent::Finished => finished_at = Some(t),
                    GuideEvent::Say(_) => {}
                }
            }
        }
        assert_eq!(marks.len(), 4, "{marks:?}");
        let AgentMessage::SetStart(s0) = &marks[0] else {
            panic!()
        };
        assert_eq!((s0.set_index, s0.t_us), (0, 5_000_000));
        let plan0 = s0.plan.as_ref().unwrap();
        assert_eq!((plan0.set_number, plan0.sets, plan0.repetitions), (1, 2, 3));
        let AgentMessage::SetEnd(e0) = &marks[1] else {
            panic!()
        };
        assert_eq!((e0.set_index, e0.repetitions), (0, 3));
        // The third bump tops at 1 + 6 + 1 = 8 s into the set and falls through the low
        // level (30 % of the 100 deg range) at 8 + acos(-0.4)/pi = 8.63 s; the low excursion
        // counts after 0.2 s (8.83 s), at the next recount (every 0.25 s).
        let dur = (e0.t_us - s0.t_us) as f64 * 1e-6;
        assert!((8.83..=9.1).contains(&dur), "{dur}");
        let AgentMessage::SetStart(s1) = &marks[2] else {
            panic!()
        };
        assert_eq!(s1.set_index, 1);
        assert_eq!(s1.t_us - e0.t_us, 10_000_000, "the item's 10 s rest");
        let AgentMessage::SetEnd(e1) = &marks[3] else {
            panic!()
        };
        assert_eq!(e1.repetitions, 3);
        assert!(finished_at.is_some_and(|t| (t - e1.t_us as f64 * 1e-6).abs() < 0.02));
        assert_eq!(g.phase(), GuidePhase::Done);
        assert_eq!(
            g.summary().text(Language::En),
            "2 of 2 sets: Elbow flexion 3+3"
        );
        let peaks: Vec<f64> = g.done_sets().iter().filter_map(|d| d.peak_deg).collect();
        // The bumps top at 100 deg (stored to 0.01 deg, sampled at 100 Hz).
        assert!(
            peaks.len() == 2 && peaks.iter().all(|p| (99.9..=100.0).contains(p)),
            "{peaks:?}"
        );
    }

    /// "I'm ready": a skipped wait starts the set at the next sample; the phases say
    /// where the guide is (get ready, the set and its count, rest, done).
    #[test]
    fn a_skipped_rest_starts_the_set_at_once() {
        let mut g = Guide::new(&plan(), Side::Right, Uuid::nil(), 0);
        assert_eq!(g.phase(), GuidePhase::NotStarted);
        let _ = g.push(0, &[0.0; 7]);
        let _ = g.push(1_000_000, &[0.0; 7]);
        match g.phase() {
            GuidePhase::Waiting {
                rest,
                seconds_left,
                next,
            } => {
                assert!(!rest);
                assert!((seconds_left - 4.0).abs() < 1e-9, "{seconds_left}");
                assert_eq!((next.set_number, next.repetitions), (1, 3));
            }
            other => panic!("{other:?}"),
        }
        g.skip_rest();
        let events = g.push(1_010_000, &[0.0; 7]);
        assert!(
            matches!(&events[0], GuideEvent::Mark(AgentMessage::SetStart(s)) if s.t_us == 1_010_000),
            "{events:?}"
        );
        assert!(matches!(g.phase(), GuidePhase::InSet { count: 0, .. }));
        // Stopped in the set: it ends with its count, no other set starts.
        let end = g.finish(1_020_000);
        assert!(matches!(
            &end[..],
            [GuideEvent::Mark(AgentMessage::SetEnd(_))]
        ));
        assert_eq!(g.phase(), GuidePhase::Done);
        assert!(g.push(60_000_000, &[0.0; 7]).is_empty());
        assert_eq!(g.done_sets().len(), 1);
        assert_eq!(g.done_sets()[0].peak_deg, Some(0.0));
    }

    /// A patient who cannot do the repetitions: the set ends at its timeout with what was
    /// counted; Ctrl-C inside a set ends it with its count so far.
    #[test]
    fn a_set_times_out_and_an_interrupted_set_is_ended() {
        let mut g = Guide::new(&plan(), Side::Right, Uuid::nil(), 4);
        let mut ends = Vec::new();
        let n = ((GET_READY_S + set_timeout_s(3) + 1.0) * 100.0) as i64;
        for i in 0..n {
            for e in g.push(i * 10_000, &[0.0; 7]) {
                if let GuideEvent::Mark(AgentMessage::SetEnd(e)) = e {
                    ends.push(e);
                }
            }
        }
        assert_eq!(ends.len(), 1);
        assert_eq!((ends[0].set_index, ends[0].repetitions), (4, 0));
        let t = (ends[0].t_us as f64) * 1e-6 - GET_READY_S;
        assert!((t - set_timeout_s(3)).abs() < 0.02, "{t}");
        // The next set starts after the rest; Ctrl-C in it ends it.
        for i in n..n + 1200 {
            let _ = g.push(i * 10_000, &[0.0; 7]);
        }
        assert_eq!(
            g.status().map(|m| m.text(Language::Es)).as_deref(),
            Some("Flexión de codo 2/2: 0 de 3")
        );
        let last = g.finish((n + 1199) * 10_000);
        assert!(
            matches!(
                &last[..],
                [GuideEvent::Mark(AgentMessage::SetEnd(SetEnd {
                    set_index: 5,
                    ..
                }))]
            ),
            "{last:?}"
        );
    }
}
