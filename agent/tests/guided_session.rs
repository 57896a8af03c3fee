//! A guided session end to end: the real server and agent binaries on loopback, a plan
//! prescribed by the physician, the agent fetching it, the simulated patient doing its
//! sets, and the agent marking each set (protocol 3). Afterwards the server holds one
//! session of three completed sets, in the plan's order, each with the repetition count
//! the simulated patient did, equal to the agent's live count; pain before and after are
//! stored; the physician's progress speaks of the two exercises only.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::Duration;

use common::*;

#[test]
fn the_agent_follows_the_plan_and_every_count_agrees() {
    let clinic = Clinic::start(5);
    let plan = clinic.http.post(
        &format!("/patients/{}/prescriptions", clinic.patient),
        serde_json::json!({"sessions_per_week": 3, "items": [
            {"exercise": "shoulder_flexion", "side": "right", "sets": 2, "repetitions": 4,
             "goal_deg": 85.0, "tolerance_deg": 5.0, "rest_s": 5.0},
            {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 4,
             "goal_deg": 130.0, "tolerance_deg": 5.0, "rest_s": 5.0}
        ]}),
    );
    assert_eq!(plan["items"].as_array().unwrap().len(), 2, "{plan}");
    let agent = Agent::spawn(
        &[
            "--simulate",
            "plan",
            "--seed",
            "5",
            "--speed",
            "4",
            "--pain-before",
            "3",
            "--pain-after",
            "2",
        ],
        &clinic.config,
    )
    .wait_exit(Duration::from_secs(240));
    let said = agent.stderr_text();
    assert!(
        said.contains("Today's plan (from your clinic): 3 sets"),
        "{said}"
    );
    assert!(
        said.contains("Shoulder flexion: set 1 done, 4 repetitions."),
        "{said}"
    );
    assert!(
        said.contains("Shoulder flexion: set 2 done, 4 repetitions."),
        "{said}"
    );
    assert!(
        said.contains("Elbow flexion: set 1 done, 4 repetitions."),
        "{said}"
    );
    assert!(
        said.contains("every exercise of today's plan is done"),
        "{said}"
    );
    assert!(said.contains("Everything is uploaded."), "{said}");
    // The kept copy of the plan, for offline sessions.
    assert!(clinic.config.join("plan.json").exists());

    let sessions = clinic
        .http
        .get(&format!("/patients/{}/sessions", clinic.patient));
    let sessions = sessions.as_array().unwrap();
    assert_eq!(sessions.len(), 1);
    let s = &sessions[0];
    assert!(!s["ended_at_ms"].is_null());
    assert_eq!(
        (s["pain_before"].as_i64(), s["pain_after"].as_i64()),
        (Some(3), Some(2))
    );
    let rom = clinic
        .http
        .get(&format!("/sessions/{}/rom", s["id"].as_str().unwrap()));
    let sets = rom["rom"]["sets"].as_array().unwrap();
    let names: Vec<&str> = sets
        .iter()
        .map(|x| x["exercise"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["shoulder_flexion", "shoulder_flexion", "elbow_flexion"]
    );
    for (k, set) in sets.iter().enumerate() {
        assert_eq!(set["source"], "marked");
        assert_eq!(set["completed"], true);
        assert_eq!(set["set_index"], k);
        // The simulated patient did 4; the agent counted 4 live; the server 4 on the
        // stored samples.
        assert_eq!(set["agent_repetitions"], 4, "{set}");
        assert_eq!(set["repetition_count"], 4, "{set}");
        assert_eq!(set["planned_repetitions"], 4);
    }
    assert_eq!(
        (
            sets[1]["set_number"].as_u64(),
            sets[1]["planned_sets"].as_u64()
        ),
        (Some(2), Some(2))
    );
    // The simulated arm goes to 90 deg of shoulder flexion (goal 85 +- 5) and 140 deg of
    // elbow flexion (goal 130 +- 5): every set reaches its goal.
    for set in sets {
        assert_eq!(set["analysis"]["goal"]["reached"], true, "{set}");
    }
    let p = clinic
        .http
        .get(&format!("/patients/{}/progress", clinic.patient));
    let ex: Vec<&str> = p["exercises"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["exercise"].as_str().unwrap())
        .collect();
    assert_eq!(ex, ["shoulder_flexion", "elbow_flexion"]);
    assert_eq!(p["exercises"][0]["sets_completed"], 2);
    assert_eq!(p["session_count"], 1);
}
