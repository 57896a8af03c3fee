//! The session engine without a clinic: a mistyped port is refused with the ports that
//! exist; a free session (no plan, not paired) on the simulated board records, and
//! stopping it asks for the pain after, then finishes with the session queued on this
//! computer; stopping before the calibration records nothing.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::{Duration, Instant};

// The sensor calibration the patient makes first (`calibrate --simulate`, the same
// simulated sensors): without it the 6D filters of some seeds never pass the pose.
use common::calibrate_sensors;

use telearm_agent::engine::{
    Activity, BoardSource, Command, Engine, EngineConfig, EngineError, EngineEvent, PlanChoice,
    ProblemKey, SessionPhase, SimulatedBoardConfig, SimulatedPatient,
};
use telearm_agent::ports::PortError;
use tokio::sync::broadcast::error::TryRecvError;

fn simulated(dir: &std::path::Path) -> EngineConfig {
    let mut c = EngineConfig::new(
        dir.to_path_buf(),
        BoardSource::Simulated(SimulatedBoardConfig {
            patient: SimulatedPatient::Exercises("elbow_flexion".into()),
            seed: 3,
            speed: 4.0,
            rom_scale: 1.0,
            trunk_lean_deg: 0.0,
            frame_log: None,
            steel_table_s: None,
        }),
    );
    c.plan = PlanChoice::Free;
    c
}

#[test]
fn a_port_that_does_not_exist_is_refused_at_start() {
    let dir = tempfile::tempdir().unwrap();
    let config = EngineConfig::new(
        dir.path().to_path_buf(),
        BoardSource::Port("/dev/ttyUSB9-no-such-port".into()),
    );
    match Engine::start(config) {
        Err(EngineError::Port(PortError::DoesNotExist { port, .. })) => {
            assert_eq!(port, "/dev/ttyUSB9-no-such-port")
        }
        Err(e) => panic!("{e}"),
        Ok(_) => panic!("started on a port that does not exist"),
    }
}

#[test]
fn a_free_session_records_and_a_stop_finishes_it() {
    let dir = tempfile::tempdir().unwrap();
    calibrate_sensors(3, dir.path());
    let engine = Engine::start(simulated(dir.path())).unwrap();
    let mut words = engine.subscribe_messages();
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut problems = Vec::new();
    let mut said = Vec::new();
    // Recording, with repetitions of the elbow counted.
    loop {
        assert!(Instant::now() < deadline, "{said:?} {problems:?}");
        match words.try_recv() {
            Ok(EngineEvent::Problem { key, .. }) => problems.push(key),
            Ok(EngineEvent::Say { key, .. }) => said.push(key),
            Ok(_) | Err(TryRecvError::Lagged(_)) => {}
            Err(TryRecvError::Empty) => std::thread::sleep(Duration::from_millis(10)),
            Err(TryRecvError::Closed) => panic!("ended: {said:?}"),
        }
        if let Some(Activity::Session(a)) = engine.activity()
            && let SessionPhase::Recording {
                repetitions, joint, ..
            } = &a.phase
            && *repetitions >= 2
        {
            assert_eq!(joint, "elbow_flexion");
            assert!(a.session_id.is_some());
            break;
        }
    }
    assert!(
        !problems.contains(&ProblemKey::CalibrationMissing)
            && !problems.contains(&ProblemKey::CalibrationOld),
        "{problems:?}"
    );
    assert!(said.contains(&"session_started"), "{said:?}");
    assert!(said.contains(&"not_paired"), "{said:?}");
    assert_eq!(engine.upload_status().state, "not_paired");
    assert!(engine.board_status().connected && engine.board_status().simulated);
    assert_eq!(engine.board_status().sensors, [true; 4]);
    // The command line's behaviour would be the same with wait_for_pain_after false; with
    // it (the default) a free session also asks for the pain after.
    engine.send(Command::Stop);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !matches!(engine.activity(), Some(Activity::Session(ref a)) if a.phase == SessionPhase::PainAfter)
    {
        assert!(Instant::now() < deadline, "{:?}", engine.activity());
        std::thread::sleep(Duration::from_millis(10));
    }
    engine.send(Command::Finish { pain_after: None });
    let outcome = engine.wait().unwrap();
    assert!(outcome.session_id.is_some());
    assert!(outcome.samples > 500, "{outcome:?}");
    // Not paired: nothing uploaded, the session (start, batches, end) queued here.
    assert!(
        !outcome.summary.uploaded && outcome.summary.queued > 3,
        "{outcome:?}"
    );
    assert!(outcome.summary.sets.is_empty());
}

#[test]
fn a_stop_before_the_calibration_records_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = simulated(dir.path());
    config.offline = true;
    let engine = Engine::start(config).unwrap();
    engine.send(Command::Stop);
    let outcome = engine.wait().unwrap();
    assert_eq!((outcome.session_id, outcome.samples), (None, 0));
    assert_eq!(outcome.summary.queued, 0);
}
