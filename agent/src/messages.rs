//! The agent's words for the patient (and the technician at the terminal), in English and
//! Spanish: one catalogue per language ([`english`], [`spanish`]), keyed by [`Msg`].
//!
//! Every text the live engine says (its `say` and `problem` events, docs/patient-app-api.md)
//! and the `run` command prints comes from here. A message is a [`Msg`] value carrying the
//! numbers and names it needs; [`Msg::key`] is its stable name (what the app keys pictures
//! and tests on), [`Msg::text`] renders it. Both catalogues are exhaustive matches, so a
//! message cannot lack a language; the tests below check that every key has an example,
//! that no Spanish text is an English copy, and that every key is used by the agent.
//!
//! Texts that come from elsewhere stay as they are: an exercise's name and instructions
//! come from telearm-exercise's catalogue (both languages), while an operating-system
//! error or a calibration failure's reason (telearm-motion) is English only.
//!
//! Size: over 800 lines on purpose: the whole catalogue of both languages in one file, so a
//! missing or unused key is one test over one list.

use std::path::PathBuf;

use telearm_exercise::{ExerciseId, Language};

/// Where today's plan came from.
#[derive(Debug, Clone, PartialEq)]
pub enum PlanSource {
    /// The clinic's server, just now.
    Clinic,
    /// The copy kept from the last connection (offline).
    Kept,
    /// A plan file given on the command line.
    File(PathBuf),
}

/// One message of the agent, with what it needs to be said.
#[derive(Debug, Clone, PartialEq)]
pub enum Msg {
    /// Today's plan: where it came from, its sets and its exercises (`list`, e.g.
    /// "Shoulder flexion 2x10, Elbow flexion 1x8", in the same language).
    PlanToday {
        source: PlanSource,
        sets: usize,
        items: Vec<(ExerciseId, u32, u32)>,
    },
    /// The plan has nothing for the arm wearing the sensors.
    PlanNothingForArm { source: PlanSource, side: String },
    /// `--simulate plan` without a plan.
    SimulatePlanNeedsPlan,
    /// The simulated board's port and what its patient does (English exercise ids).
    SimulatedBoard { port: String, exercises: String },
    /// Damaged spool entries were set aside at start.
    SpoolDamaged {
        corrupt: usize,
        dir: String,
        intact: usize,
    },
    /// Entries of earlier sessions are queued.
    SpoolQueuedEarlier { entries: usize },
    /// An unfinished earlier session was closed (too old, another exercise or board).
    UnfinishedClosed { exercise: String, minutes_ago: i64 },
    /// An unfinished earlier session was closed because the clock was set back.
    UnfinishedClosedClockBack { exercise: String, behind_ms: i64 },
    /// Not paired: sessions stay on this computer.
    NotPaired,
    /// The board is connected.
    BoardConnected { port: String },
    /// The board is not there (unplugged, or not plugged yet); retrying.
    BoardUnplugged { port: String, reason: String },
    /// `--port PATH` names no device: the ports that exist instead.
    PortDoesNotExist { port: String, others: Vec<String> },
    /// A 6D board lost its common heading when unplugged: pose and raise again.
    PoseAgainAfterReplug,
    /// An unfinished session of a crashed run will be continued.
    Resuming {
        started_at: String,
        exercise: String,
    },
    /// The board reports fewer than four sensors.
    TooFewSensors { reported: usize },
    /// A sensor stopped answering (1-based).
    SensorLost { sensor: u8 },
    /// A sensor answers again (1-based).
    SensorBack { sensor: u8 },
    /// Waiting for all four sensors before the pose.
    WaitingForSensors,
    /// Hold the calibration pose still.
    HoldPose,
    /// Raise the straight arm forward and lower it.
    RaiseArm,
    /// The segment calibration failed; it starts again.
    CalibrationFailed { reason: String },
    /// The calibration is done and a session started.
    SessionStarted { exercise: String },
    /// The calibration is done and the unfinished session continues.
    SessionResumed {
        exercise: String,
        started_at: String,
        batch: u64,
    },
    /// Something could not be stored in the upload queue.
    CannotQueue { error: String },
    /// The offline queue is close to its limit.
    SpoolNearlyFull { megabytes: u64 },
    /// The board's sensor calibration is old.
    CalibrationOld { days: f64 },
    /// The board has no sensor calibration.
    CalibrationMissing { device: String },
    /// The computer's wall clock jumped (ms, positive: forward).
    ClockJumped { step_ms: i64 },
    /// The upload connection is lost; exercise goes on.
    Offline { queued: usize },
    /// The upload connection is back.
    BackOnline { queued: usize },
    /// Guide: the next set, with the wait before it.
    NextSet {
        exercise: ExerciseId,
        set_number: u32,
        sets: u32,
        repetitions: u32,
        wait_s: f64,
    },
    /// Guide: a set starts.
    StartNow,
    /// A set runs and the trunk leans or turns beyond the set's threshold (engine/trunk.rs).
    KeepBackStraight,
    /// Guide: the live count.
    Count { count: usize, of: u32 },
    /// Guide: a set reached its repetitions.
    SetDone {
        exercise: ExerciseId,
        set_number: u32,
        count: usize,
    },
    /// Guide: a set ended at its timeout.
    SetTimedOut {
        exercise: ExerciseId,
        set_number: u32,
        count: usize,
        of: u32,
    },
    /// Guide: every set of the plan is done.
    PlanDone,
    /// The plan stopped early (the patient asked).
    PlanStopped,
    /// Tell the pain after the session.
    AskPainAfter,
    /// The sets done: "2 of 3 sets: Shoulder flexion 4+4".
    SetsSummary {
        done: usize,
        planned: usize,
        per_exercise: Vec<(ExerciseId, Vec<usize>)>,
    },
    /// The session ended (guided).
    SessionEndedGuided {
        seconds: f64,
        samples: u64,
        summary: Box<Msg>,
    },
    /// The session ended (free session, no plan).
    SessionEndedFree {
        seconds: f64,
        samples: u64,
        repetitions: usize,
        joint: String,
    },
    /// Stopped before a session began.
    StoppedBeforeCalibration,
    /// Entries are still queued after the drain.
    StillQueued { entries: usize, kilobytes: u64 },
    /// Everything is uploaded.
    AllUploaded,
    /// Samples were lost on the serial link.
    SamplesLost { samples: u64, frames: u64 },
    /// The simulated board stopped with an error.
    SimulatedBoardError { error: String },
    /// No board found when detecting.
    NoBoardFound { advice: Box<Msg> },
    /// Advice for `run` without a board.
    AdviceRun,
    /// Advice for `calibrate` without a board.
    AdviceCalibrate,
    /// One board found.
    BoardFound { name: String, port: String },
    /// Several boards found.
    SeveralBoards { ports: Vec<String> },
    /// Status line: not paired.
    StatusNotPaired,
    /// Status line: online.
    StatusOnline { queued: usize },
    /// Status line: connecting.
    StatusConnecting { queued: usize },
    /// Status line: offline.
    StatusOffline { queued: usize, kilobytes: u64 },
    /// Status line: the calibration's progress.
    StatusCalibration { detail: String },
    /// Status line: a free session's count.
    StatusFree {
        exercise: String,
        repetitions: usize,
        joint: String,
        deg: f64,
    },
    /// Status line: a guided set's count.
    StatusSet {
        exercise: ExerciseId,
        set_number: u32,
        sets: u32,
        count: usize,
        of: u32,
    },
    /// Status line: waiting for the next set.
    StatusNextSet {
        exercise: ExerciseId,
        set_number: u32,
        sets: u32,
        seconds_left: f64,
    },
    /// Status line: waiting for the pain after.
    StatusPainAfter,
}

/// Every key, in catalogue order (the tests check it against the examples and the source).
pub const KEYS: &[&str] = &[
    "plan_today",
    "plan_nothing_for_arm",
    "simulate_plan_needs_plan",
    "simulated_board",
    "spool_damaged",
    "spool_queued_earlier",
    "unfinished_closed",
    "unfinished_closed_clock_back",
    "not_paired",
    "board_connected",
    "board_unplugged",
    "port_does_not_exist",
    "pose_again_after_replug",
    "resumed",
    "too_few_sensors",
    "sensor_lost",
    "sensor_back",
    "waiting_for_sensors",
    "hold_pose",
    "raise_arm",
    "calibration_failed",
    "session_started",
    "session_resumed",
    "cannot_queue",
    "spool_nearly_full",
    "calibration_old",
    "calibration_missing",
    "clock_jumped",
    "offline",
    "back_online",
    "next_set",
    "start_now",
    "keep_back_straight",
    "count",
    "set_done",
    "set_timed_out",
    "plan_done",
    "plan_stopped",
    "ask_pain_after",
    "sets_summary",
    "session_ended_guided",
    "session_ended_free",
    "stopped_before_calibration",
    "still_queued",
    "all_uploaded",
    "samples_lost",
    "simulated_board_error",
    "no_board_found",
    "advice_run",
    "advice_calibrate",
    "board_found",
    "several_boards",
    "status_not_paired",
    "status_online",
    "status_connecting",
    "status_offline",
    "status_calibration",
    "status_free",
    "status_set",
    "status_next_set",
    "status_pain_after",
];

impl Msg {
    /// The message's stable name (the app's `say` and `problem` keys).
    pub fn key(&self) -> &'static str {
        match self {
            Msg::PlanToday { .. } => "plan_today",
            Msg::PlanNothingForArm { .. } => "plan_nothing_for_arm",
            Msg::SimulatePlanNeedsPlan => "simulate_plan_needs_plan",
            Msg::SimulatedBoard { .. } => "simulated_board",
            Msg::SpoolDamaged { .. } => "spool_damaged",
            Msg::SpoolQueuedEarlier { .. } => "spool_queued_earlier",
            Msg::UnfinishedClosed { .. } => "unfinished_closed",
            Msg::UnfinishedClosedClockBack { .. } => "unfinished_closed_clock_back",
            Msg::NotPaired => "not_paired",
            Msg::BoardConnected { .. } => "board_connected",
            Msg::BoardUnplugged { .. } => "board_unplugged",
            Msg::PortDoesNotExist { .. } => "port_does_not_exist",
            Msg::PoseAgainAfterReplug => "pose_again_after_replug",
            Msg::Resuming { .. } => "resumed",
            Msg::TooFewSensors { .. } => "too_few_sensors",
            Msg::SensorLost { .. } => "sensor_lost",
            Msg::SensorBack { .. } => "sensor_back",
            Msg::WaitingForSensors => "waiting_for_sensors",
            Msg::HoldPose => "hold_pose",
            Msg::RaiseArm => "raise_arm",
            Msg::CalibrationFailed { .. } => "calibration_failed",
            Msg::SessionStarted { .. } => "session_started",
            Msg::SessionResumed { .. } => "session_resumed",
            Msg::CannotQueue { .. } => "cannot_queue",
            Msg::SpoolNearlyFull { .. } => "spool_nearly_full",
            Msg::CalibrationOld { .. } => "calibration_old",
            Msg::CalibrationMissing { .. } => "calibration_missing",
            Msg::ClockJumped { .. } => "clock_jumped",
            Msg::Offline { .. } => "offline",
            Msg::BackOnline { .. } => "back_online",
            Msg::NextSet { .. } => "next_set",
            Msg::StartNow => "start_now",
            Msg::KeepBackStraight => "keep_back_straight",
            Msg::Count { .. } => "count",
            Msg::SetDone { .. } => "set_done",
            Msg::SetTimedOut { .. } => "set_timed_out",
            Msg::PlanDone => "plan_done",
            Msg::PlanStopped => "plan_stopped",
            Msg::AskPainAfter => "ask_pain_after",
            Msg::SetsSummary { .. } => "sets_summary",
            Msg::SessionEndedGuided { .. } => "session_ended_guided",
            Msg::SessionEndedFree { .. } => "session_ended_free",
            Msg::StoppedBeforeCalibration => "stopped_before_calibration",
            Msg::StillQueued { .. } => "still_queued",
            Msg::AllUploaded => "all_uploaded",
            Msg::SamplesLost { .. } => "samples_lost",
            Msg::SimulatedBoardError { .. } => "simulated_board_error",
            Msg::NoBoardFound { .. } => "no_board_found",
            Msg::AdviceRun => "advice_run",
            Msg::AdviceCalibrate => "advice_calibrate",
            Msg::BoardFound { .. } => "board_found",
            Msg::SeveralBoards { .. } => "several_boards",
            Msg::StatusNotPaired => "status_not_paired",
            Msg::StatusOnline { .. } => "status_online",
            Msg::StatusConnecting { .. } => "status_connecting",
            Msg::StatusOffline { .. } => "status_offline",
            Msg::StatusCalibration { .. } => "status_calibration",
            Msg::StatusFree { .. } => "status_free",
            Msg::StatusSet { .. } => "status_set",
            Msg::StatusNextSet { .. } => "status_next_set",
            Msg::StatusPainAfter => "status_pain_after",
        }
    }

    /// The message in `lang`.
    pub fn text(&self, lang: Language) -> String {
        match lang {
            Language::En => english(self),
            Language::Es => spanish(self),
        }
    }
}

impl std::fmt::Display for Msg {
    /// English (error messages at the command line).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&english(self))
    }
}

/// `1 batch`, `2 batches`.
fn count_en(n: impl Into<u64>, one: &str, many: &str) -> String {
    let n = n.into();
    if n == 1 {
        format!("1 {one}")
    } else {
        format!("{n} {many}")
    }
}

fn count_es(n: impl Into<u64>, one: &str, many: &str) -> String {
    count_en(n, one, many)
}

fn usize_u64(n: usize) -> u64 {
    u64::try_from(n).unwrap_or(u64::MAX)
}

fn exercise_name(e: ExerciseId, lang: Language) -> &'static str {
    e.exercise().name.get(lang)
}

fn plan_items(items: &[(ExerciseId, u32, u32)], lang: Language) -> String {
    items
        .iter()
        .map(|(e, sets, reps)| format!("{} {sets}x{reps}", exercise_name(*e, lang)))
        .collect::<Vec<_>>()
        .join(", ")
}

fn per_exercise(list: &[(ExerciseId, Vec<usize>)], lang: Language) -> String {
    list.iter()
        .map(|(e, counts)| {
            let counts: Vec<String> = counts.iter().map(usize::to_string).collect();
            format!("{} {}", exercise_name(*e, lang), counts.join("+"))
        })
        .collect::<Vec<_>>()
        .join(", ")
}

/// `5 h 03 min`, `12 min`: a duration for the patient, to the nearest minute (a jump
/// measured a millisecond short of 6 h is 6 h; the same in both languages).
pub fn hours_minutes(ms: i64) -> String {
    let minutes = (ms.abs() + 30_000) / 60_000;
    match (minutes / 60, minutes % 60) {
        (0, m) => format!("{m} min"),
        (h, m) => format!("{h} h {m:02} min"),
    }
}

/// The English catalogue.
pub fn english(msg: &Msg) -> String {
    let lang = Language::En;
    match msg {
        Msg::PlanToday {
            source,
            sets,
            items,
        } => format!(
            "Today's plan ({}): {}: {}.",
            source_en(source),
            count_en(usize_u64(*sets), "set", "sets"),
            plan_items(items, lang)
        ),
        Msg::PlanNothingForArm { source, side } => format!(
            "The plan ({}) has no exercise for the {side} arm: recording a free session.",
            source_en(source)
        ),
        Msg::SimulatePlanNeedsPlan => "--simulate plan needs a plan: pair with a clinic that \
            prescribed one, or give --plan FILE"
            .into(),
        Msg::SimulatedBoard { port, exercises } => {
            format!("Simulated board on {port} ({exercises})")
        }
        Msg::SpoolDamaged {
            corrupt,
            dir,
            intact,
        } => format!(
            "Warning: {} {} set aside in {dir}/corrupt (not uploaded); {} will be sent.",
            count_en(
                usize_u64(*corrupt),
                "damaged queued batch",
                "damaged queued batches"
            ),
            if *corrupt == 1 { "was" } else { "were" },
            count_en(usize_u64(*intact), "intact one", "intact ones"),
        ),
        Msg::SpoolQueuedEarlier { entries } => format!(
            "{} from earlier sessions {} queued and will be sent.",
            count_en(usize_u64(*entries), "entry", "entries"),
            if *entries == 1 { "is" } else { "are" }
        ),
        Msg::UnfinishedClosed {
            exercise,
            minutes_ago,
        } => format!(
            "An unfinished earlier session ({exercise}, started {minutes_ago} min ago) was \
             closed; it will be uploaded."
        ),
        Msg::UnfinishedClosedClockBack {
            exercise,
            behind_ms,
        } => format!(
            "An unfinished earlier session ({exercise}) was closed; it will be uploaded. This \
             computer's clock is now {} behind that session's last recorded time: it was set \
             back, so the session cannot be continued and a new one starts. Check the \
             computer's date and time.",
            hours_minutes(*behind_ms)
        ),
        Msg::NotPaired => "Not paired with a server yet: sessions are kept on this computer. \
            Pair with `telearm-agent pair --server URL --code CODE`."
            .into(),
        Msg::BoardConnected { port } => format!("Board connected on {port}"),
        Msg::BoardUnplugged { port, reason } => {
            format!("Board not connected on {port} ({reason}); plug it in, retrying...")
        }
        Msg::PortDoesNotExist { port, others } => match others.as_slice() {
            [] => format!(
                "{port} does not exist, and no serial port is there: plug the board in, \
                 or check the name (without --port the board is found by itself)"
            ),
            list => format!(
                "{port} does not exist; the serial ports that do: {} (without --port the \
                 board is found by itself)",
                list.join(", ")
            ),
        },
        Msg::PoseAgainAfterReplug => "Without a sensor calibration the sensors lose their \
            common direction when the board is unplugged: once it is back, take the \
            calibration pose again and raise the arm forward."
            .into(),
        Msg::Resuming {
            started_at,
            exercise,
        } => format!(
            "Resuming your session started at {started_at} ({exercise}): take the calibration \
             pose again, then go on exercising."
        ),
        Msg::TooFewSensors { reported } => format!(
            "The board reports {}; 4 are needed (thorax, upper arm, forearm, hand): check \
             that every sensor is plugged in",
            count_en(usize_u64(*reported), "sensor", "sensors")
        ),
        Msg::SensorLost { sensor } => {
            format!("Sensor {sensor} stopped answering: check its cable")
        }
        Msg::SensorBack { sensor } => format!("Sensor {sensor} is back"),
        Msg::WaitingForSensors => "waiting for all four sensors".into(),
        Msg::HoldPose => "stand still, arms hanging, palms facing the thighs".into(),
        Msg::RaiseArm => {
            "now raise the straight arm forward to shoulder height and lower it".into()
        }
        Msg::CalibrationFailed { reason } => {
            format!("Calibration failed: {reason}. Starting again.")
        }
        Msg::SessionStarted { exercise } => format!("Calibrated. Session started: {exercise}"),
        Msg::SessionResumed {
            exercise,
            started_at,
            batch,
        } => format!(
            "Calibrated. Session resumed: {exercise} (started at {started_at}, batch {batch} on)"
        ),
        Msg::CannotQueue { error } => format!("Cannot store in the upload queue: {error}"),
        Msg::SpoolNearlyFull { megabytes } => format!(
            "Warning: {megabytes} MB of sessions are waiting to be uploaded, close to the \
             limit; connect to the internet soon or new data will not be kept."
        ),
        Msg::CalibrationOld { days } => format!(
            "The sensor calibration is {days:.0} days old: please run `telearm-agent \
             calibrate` again soon."
        ),
        Msg::CalibrationMissing { device } => format!(
            "This board ({device}) has no sensor calibration yet: run `telearm-agent \
             calibrate`. Until then the magnetometers are not used and several angles are \
             much less accurate; your sessions are marked \"poor calibration\" for your \
             physiotherapist."
        ),
        Msg::ClockJumped { step_ms } => format!(
            "The computer's clock jumped {} by {} (time synchronisation, a changed date or \
             time, or waking from sleep). Recording goes on unaffected: sample times come \
             from the board, nothing is lost.",
            if *step_ms > 0 { "forward" } else { "back" },
            hours_minutes(*step_ms)
        ),
        Msg::Offline { queued } => format!(
            "No connection to the clinic: keep exercising, nothing is lost ({} waiting).",
            count_en(usize_u64(*queued), "entry", "entries")
        ),
        Msg::BackOnline { queued } => format!(
            "Connected to the clinic again; sending {}.",
            count_en(usize_u64(*queued), "waiting entry", "waiting entries")
        ),
        Msg::NextSet {
            exercise,
            set_number,
            sets,
            repetitions,
            wait_s,
        } => {
            let e = exercise.exercise();
            format!(
                "Next: {}, set {set_number} of {sets}, {} (in {wait_s:.0} s). {} {}",
                e.name.en,
                count_en(*repetitions, "repetition", "repetitions"),
                e.start_position.text().en,
                e.instructions.en
            )
        }
        Msg::StartNow => "Start now.".into(),
        Msg::KeepBackStraight => "Keep your back straight.".into(),
        Msg::Count { count, of } => format!("{count} / {of}"),
        Msg::SetDone {
            exercise,
            set_number,
            count,
        } => format!(
            "{}: set {set_number} done, {}.",
            exercise_name(*exercise, lang),
            count_en(usize_u64(*count), "repetition", "repetitions")
        ),
        Msg::SetTimedOut {
            exercise,
            set_number,
            count,
            of,
        } => format!(
            "{}: set {set_number} ended after {count} of {}; that is fine, go on when ready.",
            exercise_name(*exercise, lang),
            count_en(*of, "repetition", "repetitions")
        ),
        Msg::PlanDone => "Well done: every exercise of today's plan is done.".into(),
        Msg::PlanStopped => "The exercises are stopped for today.".into(),
        Msg::AskPainAfter => "How much pain do you feel now, from 0 (none) to 10?".into(),
        Msg::SetsSummary {
            done,
            planned,
            per_exercise: list,
        } => format!("{done} of {planned} sets: {}", per_exercise(list, lang)),
        Msg::SessionEndedGuided {
            seconds,
            samples,
            summary,
        } => format!(
            "Session ended: {seconds:.0} s, {}; {}.",
            count_en(*samples, "sample", "samples"),
            english(summary)
        ),
        Msg::SessionEndedFree {
            seconds,
            samples,
            repetitions,
            joint,
        } => format!(
            "Session ended: {seconds:.0} s, {}, {} of {joint}.",
            count_en(*samples, "sample", "samples"),
            count_en(usize_u64(*repetitions), "repetition", "repetitions")
        ),
        Msg::StoppedBeforeCalibration => {
            "Stopped before the calibration finished: no session recorded.".into()
        }
        Msg::StillQueued { entries, kilobytes } => format!(
            "{} {} still queued ({kilobytes} kB); {} will be sent next time the agent runs \
             online.",
            count_en(usize_u64(*entries), "entry", "entries"),
            if *entries == 1 { "is" } else { "are" },
            if *entries == 1 { "it" } else { "they" }
        ),
        Msg::AllUploaded => "Everything is uploaded.".into(),
        Msg::SamplesLost { samples, frames } => format!(
            "{} lost on the serial link ({}).",
            count_en(*samples, "sample was", "samples were"),
            count_en(*frames, "damaged frame", "damaged frames")
        ),
        Msg::SimulatedBoardError { error } => format!("simulated board: {error}"),
        Msg::NoBoardFound { advice } => {
            format!("no telearm board found: plug the board into a USB port ({advice})")
        }
        Msg::AdviceRun => "or pass --port /dev/ttyACM0, or --simulate shoulder_flexion to \
            try without hardware"
            .into(),
        Msg::AdviceCalibrate => {
            "or pass --port /dev/ttyACM0, or --simulate to try without hardware".into()
        }
        Msg::BoardFound { name, port } => format!("Found {name} on {port}"),
        Msg::SeveralBoards { ports } => format!(
            "several boards found ({}): choose one with --port",
            ports.join(", ")
        ),
        Msg::StatusNotPaired => "not paired (saving locally)".into(),
        Msg::StatusOnline { queued } => format!("online, {queued} queued"),
        Msg::StatusConnecting { queued } => format!("connecting, {queued} queued"),
        Msg::StatusOffline { queued, kilobytes } => {
            format!("OFFLINE, {queued} queued ({kilobytes} kB)")
        }
        Msg::StatusCalibration { detail } => format!("calibration: {detail}"),
        Msg::StatusFree {
            exercise,
            repetitions,
            joint,
            deg,
        } => format!(
            "{exercise}: {}, {joint} {deg:.0} deg",
            count_en(usize_u64(*repetitions), "repetition", "repetitions")
        ),
        Msg::StatusSet {
            exercise,
            set_number,
            sets,
            count,
            of,
        } => format!(
            "{} {set_number}/{sets}: {count} of {of}",
            exercise_name(*exercise, lang)
        ),
        Msg::StatusNextSet {
            exercise,
            set_number,
            sets,
            seconds_left,
        } => format!(
            "next: {} {set_number}/{sets} in {seconds_left:.0} s",
            exercise_name(*exercise, lang)
        ),
        Msg::StatusPainAfter => "waiting for the pain after the session".into(),
    }
}

fn source_en(s: &PlanSource) -> String {
    match s {
        PlanSource::Clinic => "from your clinic".into(),
        PlanSource::Kept => "kept from the last connection".into(),
        PlanSource::File(p) => format!("from {}", p.display()),
    }
}

fn source_es(s: &PlanSource) -> String {
    match s {
        PlanSource::Clinic => "de su clínica".into(),
        PlanSource::Kept => "guardado de la última conexión".into(),
        PlanSource::File(p) => format!("de {}", p.display()),
    }
}

/// The Spanish catalogue (usted, as telearm-exercise's texts).
pub fn spanish(msg: &Msg) -> String {
    let lang = Language::Es;
    match msg {
        Msg::PlanToday {
            source,
            sets,
            items,
        } => format!(
            "El plan de hoy ({}): {}: {}.",
            source_es(source),
            count_es(usize_u64(*sets), "serie", "series"),
            plan_items(items, lang)
        ),
        Msg::PlanNothingForArm { source, side } => format!(
            "El plan ({}) no tiene ejercicios para el brazo {}: se graba una sesión libre.",
            source_es(source),
            match side.as_str() {
                "left" => "izquierdo",
                _ => "derecho",
            }
        ),
        Msg::SimulatePlanNeedsPlan => "--simulate plan necesita un plan: vincule el equipo con \
            una clínica que le haya prescrito uno, o indique --plan ARCHIVO"
            .into(),
        Msg::SimulatedBoard { port, exercises } => {
            format!("Placa simulada en {port} ({exercises})")
        }
        Msg::SpoolDamaged {
            corrupt,
            dir,
            intact,
        } => format!(
            "Atención: {} de la cola se {} en {dir}/corrupt (no se envían); se enviarán {}.",
            count_es(usize_u64(*corrupt), "lote dañado", "lotes dañados"),
            if *corrupt == 1 {
                "apartó"
            } else {
                "apartaron"
            },
            count_es(usize_u64(*intact), "intacto", "intactos"),
        ),
        Msg::SpoolQueuedEarlier { entries } => format!(
            "Hay {} de sesiones anteriores en espera; se enviarán.",
            count_es(usize_u64(*entries), "envío", "envíos")
        ),
        Msg::UnfinishedClosed {
            exercise,
            minutes_ago,
        } => format!(
            "Se cerró una sesión anterior sin terminar ({exercise}, empezada hace \
             {minutes_ago} min); se enviará."
        ),
        Msg::UnfinishedClosedClockBack {
            exercise,
            behind_ms,
        } => format!(
            "Se cerró una sesión anterior sin terminar ({exercise}); se enviará. El reloj de \
             este ordenador está {} antes de la última hora grabada de esa sesión: lo \
             atrasaron, así que la sesión no puede continuar y empieza una nueva. Revise la \
             fecha y la hora del ordenador.",
            hours_minutes(*behind_ms)
        ),
        Msg::NotPaired => "Todavía no está vinculado con un servidor: las sesiones se guardan \
            en este ordenador. Vincúlelo con `telearm-agent pair --server URL --code CÓDIGO`."
            .into(),
        Msg::BoardConnected { port } => format!("Placa conectada en {port}"),
        Msg::BoardUnplugged { port, reason } => format!(
            "La placa no está conectada en {port} ({reason}); conéctela, se vuelve a intentar..."
        ),
        Msg::PortDoesNotExist { port, others } => match others.as_slice() {
            [] => format!(
                "{port} no existe y no hay ningún puerto serie: conecte la placa o revise el \
                 nombre (sin --port la placa se encuentra sola)"
            ),
            list => format!(
                "{port} no existe; los puertos serie que hay: {} (sin --port la placa se \
                 encuentra sola)",
                list.join(", ")
            ),
        },
        Msg::PoseAgainAfterReplug => "Sin calibración de los sensores, los sensores pierden \
            su dirección común al desconectar la placa: cuando vuelva, adopte otra vez la \
            postura de calibración y levante el brazo hacia delante."
            .into(),
        Msg::Resuming {
            started_at,
            exercise,
        } => format!(
            "Se continúa su sesión empezada a las {started_at} ({exercise}): adopte otra vez \
             la postura de calibración y siga con los ejercicios."
        ),
        Msg::TooFewSensors { reported } => format!(
            "La placa indica {}; hacen falta 4 (tórax, brazo, antebrazo, mano): compruebe \
             que todos los sensores estén conectados",
            count_es(usize_u64(*reported), "sensor", "sensores")
        ),
        Msg::SensorLost { sensor } => {
            format!("El sensor {sensor} dejó de responder: revise su cable")
        }
        Msg::SensorBack { sensor } => format!("El sensor {sensor} vuelve a funcionar"),
        Msg::WaitingForSensors => "esperando a los cuatro sensores".into(),
        Msg::HoldPose => {
            "quédese quieto, con los brazos colgando y las palmas hacia los muslos".into()
        }
        Msg::RaiseArm => "ahora levante el brazo estirado hacia delante hasta la altura del \
            hombro y bájelo"
            .into(),
        Msg::CalibrationFailed { reason } => {
            format!("La calibración falló: {reason}. Empezamos de nuevo.")
        }
        Msg::SessionStarted { exercise } => {
            format!("Calibrado. Sesión empezada: {exercise}")
        }
        Msg::SessionResumed {
            exercise,
            started_at,
            batch,
        } => format!(
            "Calibrado. Sesión continuada: {exercise} (empezada a las {started_at}, desde el \
             lote {batch})"
        ),
        Msg::CannotQueue { error } => {
            format!("No se pudo guardar en la cola de envío: {error}")
        }
        Msg::SpoolNearlyFull { megabytes } => format!(
            "Atención: {megabytes} MB de sesiones esperan para enviarse, cerca del límite; \
             conéctese pronto a internet o no se podrán guardar datos nuevos."
        ),
        Msg::CalibrationOld { days } => format!(
            "La calibración de los sensores tiene {days:.0} días: vuelva a ejecutar pronto \
             `telearm-agent calibrate`."
        ),
        Msg::CalibrationMissing { device } => format!(
            "Esta placa ({device}) todavía no tiene calibración de sensores: ejecute \
             `telearm-agent calibrate`. Hasta entonces no se usan los magnetómetros y varios \
             ángulos son mucho menos precisos; sus sesiones se marcan \"calibración pobre\" \
             para su fisioterapeuta."
        ),
        Msg::ClockJumped { step_ms } => format!(
            "El reloj del ordenador {} {} (sincronización de la hora, una fecha u hora \
             cambiada, o la vuelta de la suspensión). La grabación sigue igual: los tiempos \
             vienen de la placa, no se pierde nada.",
            if *step_ms > 0 {
                "se adelantó"
            } else {
                "se atrasó"
            },
            hours_minutes(*step_ms)
        ),
        Msg::Offline { queued } => format!(
            "Sin conexión con la clínica: siga con los ejercicios, no se pierde nada ({} en \
             espera).",
            count_es(usize_u64(*queued), "envío", "envíos")
        ),
        Msg::BackOnline { queued } => format!(
            "Conectado otra vez con la clínica; se envían {}.",
            count_es(usize_u64(*queued), "envío en espera", "envíos en espera")
        ),
        Msg::NextSet {
            exercise,
            set_number,
            sets,
            repetitions,
            wait_s,
        } => {
            let e = exercise.exercise();
            format!(
                "Siguiente: {}, serie {set_number} de {sets}, {} (en {wait_s:.0} s). {} {}",
                e.name.es,
                count_es(*repetitions, "repetición", "repeticiones"),
                e.start_position.text().es,
                e.instructions.es
            )
        }
        Msg::StartNow => "Empiece ahora.".into(),
        Msg::KeepBackStraight => "Mantenga la espalda recta.".into(),
        Msg::Count { count, of } => format!("{count} de {of}"),
        Msg::SetDone {
            exercise,
            set_number,
            count,
        } => format!(
            "{}: serie {set_number} terminada, {}.",
            exercise_name(*exercise, lang),
            count_es(usize_u64(*count), "repetición", "repeticiones")
        ),
        Msg::SetTimedOut {
            exercise,
            set_number,
            count,
            of,
        } => format!(
            "{}: la serie {set_number} terminó con {count} de {}; está bien, siga cuando pueda.",
            exercise_name(*exercise, lang),
            count_es(*of, "repetición", "repeticiones")
        ),
        Msg::PlanDone => "Muy bien: terminó todos los ejercicios de hoy.".into(),
        Msg::PlanStopped => "Los ejercicios de hoy quedan detenidos.".into(),
        Msg::AskPainAfter => "¿Cuánto dolor siente ahora, de 0 (nada) a 10?".into(),
        Msg::SetsSummary {
            done,
            planned,
            per_exercise: list,
        } => format!("{done} de {planned} series: {}", per_exercise(list, lang)),
        Msg::SessionEndedGuided {
            seconds,
            samples,
            summary,
        } => format!(
            "Sesión terminada: {seconds:.0} s, {}; {}.",
            count_es(*samples, "muestra", "muestras"),
            spanish(summary)
        ),
        Msg::SessionEndedFree {
            seconds,
            samples,
            repetitions,
            joint,
        } => format!(
            "Sesión terminada: {seconds:.0} s, {}, {} de {joint}.",
            count_es(*samples, "muestra", "muestras"),
            count_es(usize_u64(*repetitions), "repetición", "repeticiones")
        ),
        Msg::StoppedBeforeCalibration => {
            "Detenido antes de terminar la calibración: no se grabó ninguna sesión.".into()
        }
        Msg::StillQueued { entries, kilobytes } => format!(
            "Quedan {} en la cola ({kilobytes} kB); se enviarán la próxima vez que el agente \
             funcione con conexión.",
            count_es(usize_u64(*entries), "envío", "envíos")
        ),
        Msg::AllUploaded => "Todo está enviado.".into(),
        Msg::SamplesLost { samples, frames } => format!(
            "Se perdieron {} en el enlace serie ({}).",
            count_es(*samples, "muestra", "muestras"),
            count_es(*frames, "trama dañada", "tramas dañadas")
        ),
        Msg::SimulatedBoardError { error } => format!("placa simulada: {error}"),
        Msg::NoBoardFound { advice } => format!(
            "no se encontró ninguna placa telearm: conecte la placa a un puerto USB ({})",
            spanish(advice)
        ),
        Msg::AdviceRun => "o indique --port /dev/ttyACM0, o --simulate shoulder_flexion para \
            probar sin equipo"
            .into(),
        Msg::AdviceCalibrate => {
            "o indique --port /dev/ttyACM0, o --simulate para probar sin equipo".into()
        }
        Msg::BoardFound { name, port } => format!("Se encontró {name} en {port}"),
        Msg::SeveralBoards { ports } => format!(
            "se encontraron varias placas ({}): elija una con --port",
            ports.join(", ")
        ),
        Msg::StatusNotPaired => "sin vincular (se guarda aquí)".into(),
        Msg::StatusOnline { queued } => format!("conectado, {queued} en cola"),
        Msg::StatusConnecting { queued } => format!("conectando, {queued} en cola"),
        Msg::StatusOffline { queued, kilobytes } => {
            format!("SIN CONEXIÓN, {queued} en cola ({kilobytes} kB)")
        }
        Msg::StatusCalibration { detail } => format!("calibración: {detail}"),
        Msg::StatusFree {
            exercise,
            repetitions,
            joint,
            deg,
        } => format!(
            "{exercise}: {}, {joint} {deg:.0} grados",
            count_es(usize_u64(*repetitions), "repetición", "repeticiones")
        ),
        Msg::StatusSet {
            exercise,
            set_number,
            sets,
            count,
            of,
        } => format!(
            "{} {set_number}/{sets}: {count} de {of}",
            exercise_name(*exercise, lang)
        ),
        Msg::StatusNextSet {
            exercise,
            set_number,
            sets,
            seconds_left,
        } => format!(
            "siguiente: {} {set_number}/{sets} en {seconds_left:.0} s",
            exercise_name(*exercise, lang)
        ),
        Msg::StatusPainAfter => "esperando el dolor después de la sesión".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    /// One message of every key.
    fn examples() -> Vec<Msg> {
        let e = ExerciseId::ShoulderFlexion;
        vec![
            Msg::PlanToday {
                source: PlanSource::Clinic,
                sets: 3,
                items: vec![(e, 2, 10)],
            },
            Msg::PlanNothingForArm {
                source: PlanSource::Kept,
                side: "left".into(),
            },
            Msg::SimulatePlanNeedsPlan,
            Msg::SimulatedBoard {
                port: "/dev/pts/3".into(),
                exercises: "elbow_flexion".into(),
            },
            Msg::SpoolDamaged {
                corrupt: 2,
                dir: "/x".into(),
                intact: 1,
            },
            Msg::SpoolQueuedEarlier { entries: 1 },
            Msg::UnfinishedClosed {
                exercise: "reach".into(),
                minutes_ago: 12,
            },
            Msg::UnfinishedClosedClockBack {
                exercise: "reach".into(),
                behind_ms: 3_600_000,
            },
            Msg::NotPaired,
            Msg::BoardConnected {
                port: "/dev/ttyACM0".into(),
            },
            Msg::BoardUnplugged {
                port: "/dev/ttyACM0".into(),
                reason: "end of stream".into(),
            },
            Msg::PortDoesNotExist {
                port: "/dev/ttyUSB9".into(),
                others: vec!["/dev/ttyACM0".into()],
            },
            Msg::PoseAgainAfterReplug,
            Msg::Resuming {
                started_at: "10:05".into(),
                exercise: "reach".into(),
            },
            Msg::TooFewSensors { reported: 1 },
            Msg::SensorLost { sensor: 2 },
            Msg::SensorBack { sensor: 2 },
            Msg::WaitingForSensors,
            Msg::HoldPose,
            Msg::RaiseArm,
            Msg::CalibrationFailed {
                reason: "moved".into(),
            },
            Msg::SessionStarted {
                exercise: "reach".into(),
            },
            Msg::SessionResumed {
                exercise: "reach".into(),
                started_at: "10:05".into(),
                batch: 4,
            },
            Msg::CannotQueue {
                error: "disk full".into(),
            },
            Msg::SpoolNearlyFull { megabytes: 420 },
            Msg::CalibrationOld { days: 95.0 },
            Msg::CalibrationMissing {
                device: "0000000000000001".into(),
            },
            Msg::ClockJumped {
                step_ms: -3_600_000,
            },
            Msg::Offline { queued: 3 },
            Msg::BackOnline { queued: 1 },
            Msg::NextSet {
                exercise: e,
                set_number: 1,
                sets: 2,
                repetitions: 1,
                wait_s: 5.0,
            },
            Msg::StartNow,
            Msg::KeepBackStraight,
            Msg::Count { count: 4, of: 10 },
            Msg::SetDone {
                exercise: e,
                set_number: 1,
                count: 1,
            },
            Msg::SetTimedOut {
                exercise: e,
                set_number: 1,
                count: 2,
                of: 10,
            },
            Msg::PlanDone,
            Msg::PlanStopped,
            Msg::AskPainAfter,
            Msg::SetsSummary {
                done: 2,
                planned: 3,
                per_exercise: vec![(e, vec![4, 4])],
            },
            Msg::SessionEndedGuided {
                seconds: 60.0,
                samples: 6000,
                summary: Box::new(Msg::SetsSummary {
                    done: 1,
                    planned: 1,
                    per_exercise: vec![(e, vec![4])],
                }),
            },
            Msg::SessionEndedFree {
                seconds: 60.0,
                samples: 1,
                repetitions: 1,
                joint: "elbow_flexion".into(),
            },
            Msg::StoppedBeforeCalibration,
            Msg::StillQueued {
                entries: 1,
                kilobytes: 3,
            },
            Msg::AllUploaded,
            Msg::SamplesLost {
                samples: 1,
                frames: 2,
            },
            Msg::SimulatedBoardError {
                error: "stopped".into(),
            },
            Msg::NoBoardFound {
                advice: Box::new(Msg::AdviceRun),
            },
            Msg::AdviceRun,
            Msg::AdviceCalibrate,
            Msg::BoardFound {
                name: "Arduino Nano".into(),
                port: "/dev/ttyUSB0".into(),
            },
            Msg::SeveralBoards {
                ports: vec!["/dev/ttyUSB0".into(), "/dev/ttyUSB1".into()],
            },
            Msg::StatusNotPaired,
            Msg::StatusOnline { queued: 0 },
            Msg::StatusConnecting { queued: 0 },
            Msg::StatusOffline {
                queued: 2,
                kilobytes: 1,
            },
            Msg::StatusCalibration { detail: "x".into() },
            Msg::StatusFree {
                exercise: "reach".into(),
                repetitions: 2,
                joint: "shoulder_flexion".into(),
                deg: 80.0,
            },
            Msg::StatusSet {
                exercise: e,
                set_number: 1,
                sets: 2,
                count: 3,
                of: 10,
            },
            Msg::StatusNextSet {
                exercise: e,
                set_number: 2,
                sets: 2,
                seconds_left: 8.0,
            },
            Msg::StatusPainAfter,
        ]
    }

    /// Every key has exactly one example, the keys are unique, and both catalogues say
    /// something for each, the Spanish one not an English copy (only the status line's
    /// "N / M"-like texts and names may agree).
    #[test]
    fn every_key_is_in_both_catalogues() {
        let keys: BTreeSet<&str> = KEYS.iter().copied().collect();
        assert_eq!(keys.len(), KEYS.len(), "a key is listed twice");
        let examples = examples();
        let example_keys: Vec<&str> = examples.iter().map(Msg::key).collect();
        let example_set: BTreeSet<&str> = example_keys.iter().copied().collect();
        assert_eq!(
            example_set.len(),
            example_keys.len(),
            "an example is repeated"
        );
        assert_eq!(example_set, keys, "KEYS and the messages differ");
        let same_in_both = ["simulated_board", "status_set"];
        for m in &examples {
            let (en, es) = (m.text(Language::En), m.text(Language::Es));
            assert!(
                !en.trim().is_empty() && !es.trim().is_empty(),
                "{}",
                m.key()
            );
            if !same_in_both.contains(&m.key()) {
                assert_ne!(en, es, "{}: the Spanish text is the English one", m.key());
            }
        }
    }

    /// Plurals: one entry, two entries (issue 14: "1 batches").
    #[test]
    fn counts_agree_with_their_nouns() {
        let one = Msg::StillQueued {
            entries: 1,
            kilobytes: 2,
        };
        assert!(
            one.text(Language::En)
                .starts_with("1 entry is still queued")
        );
        let two = Msg::SpoolDamaged {
            corrupt: 2,
            dir: "/q".into(),
            intact: 1,
        };
        assert_eq!(
            two.text(Language::En),
            "Warning: 2 damaged queued batches were set aside in /q/corrupt (not uploaded); \
             1 intact one will be sent."
        );
        assert!(
            Msg::SetDone {
                exercise: ExerciseId::ElbowFlexion,
                set_number: 1,
                count: 1
            }
            .text(Language::Es)
            .ends_with("1 repetición.")
        );
    }

    /// Every message is said somewhere in the agent: its variant appears as `Msg::Name`
    /// in a source file other than this one (a key nobody uses is dead text to translate).
    #[test]
    fn every_key_is_used() {
        let src = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
        let mut text = String::new();
        let mut stack = vec![src.clone()];
        while let Some(dir) = stack.pop() {
            for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{e}")) {
                let path = entry.unwrap_or_else(|e| panic!("{e}")).path();
                if path.is_dir() {
                    stack.push(path);
                } else if path.extension().is_some_and(|x| x == "rs")
                    && path != src.join("messages.rs")
                {
                    text.push_str(&std::fs::read_to_string(&path).unwrap_or_default());
                }
            }
        }
        for m in examples() {
            let variant = format!("{m:?}");
            let name = variant
                .split(|c: char| !c.is_alphanumeric())
                .next()
                .unwrap_or_default();
            assert!(
                text.contains(&format!("Msg::{name}")),
                "Msg::{name} ({}) is never used",
                m.key()
            );
        }
    }
}
