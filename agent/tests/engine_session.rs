//! The session engine as the patient's app drives it (the library, not the binary): the
//! real server on loopback, a prescribed two-exercise plan, the simulated patient doing
//! its sets. The activity goes connecting -> pose -> get_ready -> set (the count rising to
//! the planned repetitions) -> rest -> ... -> pain_after and waits there; Finish gives
//! the summary with every set done, the set marks and the pain ratings are at the server,
//! and a second session's summary compares with the first one's peaks.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::{Duration, Instant};

use common::*;
use telearm_agent::engine::{
    Activity, BoardSource, Command, Engine, EngineConfig, EngineEvent, SessionPhase,
    SimulatedBoardConfig, SimulatedPatient,
};
use telearm_exercise::Language;
use telearm_wire::PainScore;
use tokio::sync::broadcast::error::TryRecvError;

/// A compact record of what the engine showed: each phase change, and in a set each count.
#[derive(Debug, Clone, PartialEq)]
enum Seen {
    Phase(&'static str),
    Count(String, u32, usize),
}

fn phase_name(p: &SessionPhase) -> &'static str {
    match p {
        SessionPhase::Connecting => "connecting",
        SessionPhase::Pose { .. } => "pose",
        SessionPhase::Raise { .. } => "raise",
        SessionPhase::GetReady { .. } => "get_ready",
        SessionPhase::Rest { .. } => "rest",
        SessionPhase::Set { .. } => "set",
        SessionPhase::Recording { .. } => "recording",
        SessionPhase::PainAfter => "pain_after",
        SessionPhase::Finishing => "finishing",
    }
}

struct Run {
    seen: Vec<Seen>,
    said: Vec<(String, String)>,
    angles: usize,
    pose_angles: usize,
}

/// Drives one session: follows the activity until `pain_after`, checks that the engine
/// waits there, then finishes with pain 2.
fn drive(engine: &Engine, timeout: Duration) -> Run {
    let mut events = engine.subscribe();
    let mut run = Run {
        seen: Vec::new(),
        said: Vec::new(),
        angles: 0,
        pose_angles: 0,
    };
    let deadline = Instant::now() + timeout;
    let mut pain_after_since: Option<Instant> = None;
    loop {
        assert!(
            Instant::now() < deadline,
            "no pain_after: {:?}\n{:?}",
            run.seen,
            run.said
        );
        match events.try_recv() {
            Ok(EngineEvent::Say { key, text, .. }) => run.said.push((key.to_string(), text)),
            Ok(EngineEvent::Problem { key, text, .. }) => {
                run.said.push((format!("problem {key:?}"), text))
            }
            Ok(EngineEvent::Angles { angles_deg, .. }) => {
                run.angles += 1;
                if angles_deg.iter().all(Option::is_none) {
                    run.pose_angles += 1;
                }
            }
            Ok(EngineEvent::StateChanged) => {
                let Some(Activity::Session(a)) = engine.activity() else {
                    panic!("not a session: {:?}", engine.activity());
                };
                let name = phase_name(&a.phase);
                if run.seen.iter().rev().find_map(|s| match s {
                    Seen::Phase(p) => Some(*p),
                    _ => None,
                }) != Some(name)
                {
                    run.seen.push(Seen::Phase(name));
                }
                if let SessionPhase::Set { set, count } = &a.phase {
                    let c = Seen::Count(set.exercise.name().to_string(), set.set_number, *count);
                    if run.seen.last() != Some(&c) {
                        run.seen.push(c);
                    }
                }
                if name == "pain_after" && pain_after_since.is_none() {
                    pain_after_since = Some(Instant::now());
                }
            }
            Err(TryRecvError::Lagged(_)) => {}
            Err(TryRecvError::Closed) => panic!("the engine ended by itself: {:?}", run.seen),
            Err(TryRecvError::Empty) => {
                // In pain_after the engine waits for the patient: 1.5 s later it still
                // does, then the app finishes.
                if let Some(since) = pain_after_since
                    && since.elapsed() > Duration::from_millis(1500)
                {
                    assert!(!engine.is_finished());
                    assert!(matches!(
                        engine.activity(),
                        Some(Activity::Session(ref a)) if a.phase == SessionPhase::PainAfter
                    ));
                    engine.send(Command::Finish {
                        pain_after: Some(PainScore::new(2).unwrap()),
                    });
                    return run;
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

fn config(clinic: &Clinic, seed: u64) -> EngineConfig {
    let mut c = EngineConfig::new(
        clinic.config.clone(),
        BoardSource::Simulated(SimulatedBoardConfig {
            patient: SimulatedPatient::Plan,
            seed,
            speed: 4.0,
            rom_scale: 1.0,
            trunk_lean_deg: 0.0,
            frame_log: None,
            steel_table_s: None,
        }),
    );
    c.pain_before = Some(PainScore::new(3).unwrap());
    c.language = Language::En;
    c
}

#[test]
fn the_engine_runs_the_plan_waits_for_the_pain_after_and_summarises() {
    let clinic = Clinic::start(5);
    let plan = clinic.http.post(
        &format!("/patients/{}/prescriptions", clinic.patient),
        serde_json::json!({"sessions_per_week": 3, "items": [
            {"exercise": "shoulder_flexion", "side": "right", "sets": 2, "repetitions": 3,
             "goal_deg": 85.0, "tolerance_deg": 5.0, "rest_s": 4.0},
            {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 3,
             "goal_deg": 130.0, "tolerance_deg": 5.0, "rest_s": 4.0}
        ]}),
    );
    assert_eq!(plan["items"].as_array().unwrap().len(), 2, "{plan}");

    let engine = Engine::start(config(&clinic, 5)).unwrap();
    let run = drive(&engine, Duration::from_secs(240));
    // The summary becomes the activity (what a reload shows) once the upload drained.
    let deadline = Instant::now() + Duration::from_secs(30);
    let shown = loop {
        match engine.activity() {
            Some(Activity::Summary(s)) => break s,
            other => assert!(Instant::now() < deadline, "{other:?}"),
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let outcome = engine.wait().unwrap();
    assert_eq!(shown, outcome.summary);
    // Upright (only the natural sway): never told to straighten up.
    assert!(
        !run.said.iter().any(|(k, _)| k == "keep_back_straight"),
        "{:?}",
        run.said
    );

    // The phases in order, with the counts rising to 3 in each set.
    let phases: Vec<&str> = run
        .seen
        .iter()
        .filter_map(|s| match s {
            Seen::Phase(p) => Some(*p),
            _ => None,
        })
        .collect();
    let pose_at = phases.iter().position(|p| *p == "pose").unwrap();
    assert_eq!(
        &phases[pose_at..]
            .iter()
            .copied()
            .filter(|p| *p != "raise")
            .collect::<Vec<_>>(),
        &[
            "pose",
            "get_ready",
            "set",
            "rest",
            "set",
            "rest",
            "set",
            "pain_after"
        ],
        "{:?}",
        run.seen
    );
    for (exercise, set_number) in [
        ("shoulder_flexion", 1),
        ("shoulder_flexion", 2),
        ("elbow_flexion", 1),
    ] {
        let counts: Vec<usize> = run
            .seen
            .iter()
            .filter_map(|s| match s {
                Seen::Count(e, n, c) if e == exercise && *n == set_number => Some(*c),
                _ => None,
            })
            .collect();
        assert_eq!(
            counts.first(),
            Some(&0),
            "{exercise} {set_number}: {counts:?}"
        );
        assert!(counts.windows(2).all(|w| w[1] >= w[0]), "{counts:?}");
        // The count the screen showed last before the set ended (the set ends at 3).
        assert!(
            counts.last().is_some_and(|c| *c >= 2),
            "{exercise}: {counts:?}"
        );
    }
    let keys: Vec<&str> = run.said.iter().map(|(k, _)| k.as_str()).collect();
    for key in [
        "plan_today",
        "hold_pose",
        "session_started",
        "start_now",
        "set_done",
        "plan_done",
        "ask_pain_after",
    ] {
        assert!(keys.contains(&key), "{key} not said: {:?}", run.said);
    }
    assert!(
        run.pose_angles > 100,
        "{} angle events in the pose",
        run.pose_angles
    );
    assert!(run.angles > 2000, "{} angle events", run.angles);

    // The summary: every planned set done with its repetitions, everything uploaded.
    let s = &outcome.summary;
    assert_eq!((s.planned_sets, s.done_sets), (3, 3), "{s:?}");
    for set in &s.sets {
        assert_eq!((set.planned, set.done), (3, 3), "{set:?}");
        let peak = set.peak_deg.unwrap();
        // The simulated arm goes to about 90 deg of shoulder flexion, 140 of elbow flexion.
        let expected = if set.exercise.name() == "elbow_flexion" {
            140.0
        } else {
            90.0
        };
        assert!((peak - expected).abs() < 12.0, "{set:?}");
    }
    assert!(s.last_time.is_empty(), "a first session has no last time");
    assert!(s.uploaded && s.queued == 0, "{s:?}");

    // At the server: one session, its three marked sets with the counts, both pains.
    let sessions = clinic
        .http
        .get(&format!("/patients/{}/sessions", clinic.patient));
    let sessions = sessions.as_array().unwrap();
    assert_eq!(sessions.len(), 1);
    assert_eq!(
        sessions[0]["id"].as_str().unwrap(),
        outcome.session_id.unwrap().to_string()
    );
    assert_eq!(
        (
            sessions[0]["pain_before"].as_i64(),
            sessions[0]["pain_after"].as_i64()
        ),
        (Some(3), Some(2))
    );
    let rom = clinic.http.get(&format!(
        "/sessions/{}/rom",
        sessions[0]["id"].as_str().unwrap()
    ));
    let sets = rom["rom"]["sets"].as_array().unwrap();
    assert_eq!(sets.len(), 3, "{rom}");
    for (k, set) in sets.iter().enumerate() {
        assert_eq!(set["source"], "marked");
        assert_eq!(set["set_index"], k);
        assert_eq!(set["agent_repetitions"], 3, "{set}");
        assert_eq!(set["repetition_count"], 3, "{set}");
    }

    // A second session, stopped by the patient during its first set, in Spanish: the set
    // ends with its count so far, the summary compares with the first session's peaks.
    let engine = Engine::start(config(&clinic, 5)).unwrap();
    engine.send(Command::SetLanguage(Language::Es));
    let mut events = engine.subscribe();
    let deadline = Instant::now() + Duration::from_secs(120);
    let mut said_es = Vec::new();
    loop {
        assert!(Instant::now() < deadline, "no set: {said_es:?}");
        match events.try_recv() {
            Ok(EngineEvent::Say { key, text, .. }) => said_es.push((key, text)),
            Ok(_) | Err(TryRecvError::Lagged(_)) => {}
            Err(TryRecvError::Empty) => std::thread::sleep(Duration::from_millis(5)),
            Err(TryRecvError::Closed) => panic!("the engine ended: {said_es:?}"),
        }
        if let Some(Activity::Session(a)) = engine.activity()
            && let SessionPhase::Set { count, .. } = a.phase
            && count >= 1
        {
            break;
        }
    }
    engine.send(Command::Stop);
    let deadline = Instant::now() + Duration::from_secs(10);
    while !matches!(engine.activity(), Some(Activity::Session(ref a)) if a.phase == SessionPhase::PainAfter)
    {
        assert!(Instant::now() < deadline, "{:?}", engine.activity());
        std::thread::sleep(Duration::from_millis(10));
    }
    engine.send(Command::Finish { pain_after: None });
    let second = engine.wait().unwrap();
    assert!(
        said_es
            .iter()
            .any(|(k, t)| *k == "start_now" && t == "Empiece ahora."),
        "{said_es:?}"
    );
    let s = &second.summary;
    assert_eq!((s.planned_sets, s.done_sets), (3, 1), "{s:?}");
    assert!(s.sets[0].done >= 1 && s.sets[0].done < 3, "{s:?}");
    assert_eq!(s.sets[0].name, "Flexión de hombro");
    let last = s.last_time.get("shoulder_flexion").unwrap().peak_deg;
    assert!((last - 90.0).abs() < 12.0, "{s:?}");
    let sessions = clinic
        .http
        .get(&format!("/patients/{}/sessions", clinic.patient));
    assert_eq!(sessions.as_array().unwrap().len(), 2);
}

/// The live trunk cue: the simulated patient leans back 15 deg in every repetition of a
/// two-set plan, and the engine tells them to keep their back straight during the sets
/// (at least once a set: a lean that lasts is repeated every 4 s at most); the upright
/// patient of the other tests never hears it.
#[test]
fn a_patient_who_leans_back_is_told_to_keep_the_back_straight() {
    let clinic = Clinic::start(7);
    let plan = clinic.http.post(
        &format!("/patients/{}/prescriptions", clinic.patient),
        serde_json::json!({"sessions_per_week": 3, "items": [
            {"exercise": "shoulder_flexion", "side": "right", "sets": 2, "repetitions": 3,
             "goal_deg": 85.0, "tolerance_deg": 5.0, "rest_s": 4.0}
        ]}),
    );
    assert_eq!(plan["items"].as_array().unwrap().len(), 1, "{plan}");
    let mut c = config(&clinic, 7);
    if let BoardSource::Simulated(sim) = &mut c.board {
        sim.trunk_lean_deg = 15.0;
    }
    let engine = Engine::start(c).unwrap();
    let run = drive(&engine, Duration::from_secs(240));
    engine.wait().unwrap();
    let cues = run
        .said
        .iter()
        .filter(|(k, _)| k == "keep_back_straight")
        .count();
    eprintln!("keep_back_straight said {cues} times in 2 sets of 3 leaning repetitions");
    assert!(cues >= 2, "{:?}", run.said);
    assert!(
        run.said
            .iter()
            .any(|(k, t)| k == "keep_back_straight" && t == "Keep your back straight."),
        "{:?}",
        run.said
    );
}
