//! Magnetic trust through the whole agent: the simulated board (the real firmware core)
//! with a steel table under the forearm and hand for 70 s of the patient's motion, the
//! sensor calibration the patient makes first (9D), the engine's live chain (one filter
//! per sensor, the joints' heading, telearm-motion's trust), and the spool the uploader
//! sends from. The session must carry bent-field spans at the forearm and hand only,
//! covering most of the table's time; the same patient without the table none at all.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::{Duration, Instant};

use common::calibrate_sensors;
use telearm_agent::engine::{
    Activity, BoardSource, Command, Engine, EngineConfig, EngineEvent, PlanChoice, SessionPhase,
    SimulatedBoardConfig, SimulatedPatient,
};
use telearm_wire::{AgentMessage, FieldKind, FieldSpan, Segment};
use tokio::sync::broadcast::error::TryRecvError;

const SEED: u64 = 4;
/// The table, in s of the patient's motion (which begins with the ~10 s calibration).
const TABLE_S: (f64, f64) = (40.0, 110.0);
/// How long the session records, s of session time.
const SESSION_S: f64 = 150.0;

/// Records a free session of `SESSION_S` and returns the field spans it spooled.
fn record(steel_table_s: Option<(f64, f64)>) -> Vec<FieldSpan> {
    let dir = tempfile::tempdir().unwrap();
    calibrate_sensors(SEED, dir.path());
    let mut c = EngineConfig::new(
        dir.path().to_path_buf(),
        BoardSource::Simulated(SimulatedBoardConfig {
            patient: SimulatedPatient::Exercises(
                "elbow_flexion,forearm_pronation,wrist_flexion,shoulder_flexion".into(),
            ),
            seed: SEED,
            speed: 0.0,
            rom_scale: 1.0,
            trunk_lean_deg: 0.0,
            frame_log: None,
            steel_table_s,
        }),
    );
    c.plan = PlanChoice::Free;
    c.offline = true;
    let engine = Engine::start(c).unwrap();
    let mut events = engine.subscribe();
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut last_t_us = 0;
    let mut recording = false;
    loop {
        assert!(Instant::now() < deadline, "recorded only {last_t_us} us");
        match events.try_recv() {
            Ok(EngineEvent::Angles { t_us, .. }) if recording => last_t_us = t_us,
            Ok(_) | Err(TryRecvError::Lagged(_)) => {}
            Err(TryRecvError::Empty) => {
                recording = matches!(engine.activity(), Some(Activity::Session(a))
                    if matches!(a.phase, SessionPhase::Recording { .. }));
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(TryRecvError::Closed) => panic!("the engine ended"),
        }
        if last_t_us as f64 >= SESSION_S * 1e6 {
            break;
        }
    }
    engine.send(Command::Stop);
    engine.send(Command::Finish { pain_after: None });
    let outcome = engine.wait().unwrap();
    eprintln!("recorded {} samples", outcome.samples);
    assert!(outcome.samples > 10_000, "{outcome:?}");
    let mut spans = Vec::new();
    for entry in std::fs::read_dir(dir.path().join("spool")).unwrap() {
        let path = entry.unwrap().path();
        if !path.is_file() {
            continue;
        }
        let bytes = std::fs::read(path).unwrap();
        // MAGIC (8) | length (4) | CRC-32 (4) | payload (spool.rs); field spans are JSON.
        if let Some(payload) = bytes.get(16..)
            && let Ok(AgentMessage::Field(f)) =
                AgentMessage::parse(&String::from_utf8_lossy(payload))
        {
            spans.push(f);
        }
    }
    spans.sort_by_key(|f| f.span_index);
    spans
}

#[test]
fn a_steel_table_is_reported_at_the_forearm_and_hand_and_nothing_without_it() {
    let with_table = record(Some(TABLE_S));
    eprintln!("with the table: {with_table:#?}");
    let table_s = TABLE_S.1 - TABLE_S.0;
    for segment in [Segment::Forearm, Segment::Hand] {
        let covered: f64 = with_table
            .iter()
            .filter(|f| f.segment == segment && f.kind == FieldKind::Bent)
            .map(|f| (f.end_t_us - f.start_t_us) as f64 / 1e6)
            .sum();
        assert!(
            covered >= 0.6 * table_s,
            "{segment:?}: bent for {covered:.1} s of a {table_s} s table"
        );
    }
    assert!(
        with_table
            .iter()
            .all(|f| matches!(f.segment, Segment::Forearm | Segment::Hand)
                && f.kind == FieldKind::Bent),
        "spans elsewhere: {with_table:?}"
    );
    // Indices 0, 1, 2, ... in the order closed.
    for (i, f) in with_table.iter().enumerate() {
        assert_eq!(f.span_index as usize, i);
    }
    let without = record(None);
    assert!(without.is_empty(), "spans without a table: {without:?}");
}
