//! Fault suite, board side, with the real agent binary on a real pseudo-terminal and the
//! real server binary: the board floods garbage between its frames, then one sensor flaps
//! (unplugged for 0.3 s, back for 1 s, four times), then the board is clean again. The session
//! must go on through all of it, leave out exactly the samples it cannot make (a gap, no
//! invented values), recover fully, and the server must hold exactly what the agent
//! uploaded (count and checksum).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeSet;
use std::time::Duration;

use common::*;
use telearm_sim::{BoardConfig, Exercise, Pace, SimBoard};

/// The hand sensor (index 3: thorax, upper arm, forearm, hand).
const HAND: usize = 3;

fn server_times(http: &Http, session: &str) -> Vec<i64> {
    http.get(&format!("/sessions/{session}/samples"))
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect()
}

#[test]
fn garbage_flood_and_a_flapping_sensor_leave_a_gap_and_nothing_else() {
    let clinic = Clinic::start(11);
    let (http, patient, config) = (&clinic.http, &clinic.patient, &clinic.config);

    let mut cfg = BoardConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, 11);
    cfg.pace = Pace::RealTime;
    cfg.motion_delay_s = 1e6;
    cfg.log_frames = true;
    let board = SimBoard::spawn(cfg).unwrap();
    let agent = Agent::spawn(
        &[
            "--port",
            board.port_path(),
            "--exercise",
            "elbow_flexion",
            "--json",
            "--drain-timeout",
            "20",
        ],
        config,
    );
    follow_calibration(&agent, &board, "Session started");
    std::thread::sleep(Duration::from_secs(1));

    // 1. Garbage: 2000 random bytes between frames every 100 ms, for 3 s (20 kB/s on top
    //    of the board's 14 kB/s).
    let flood_from = board.now_s();
    for _ in 0..30 {
        board.inject_garbage(2000);
        std::thread::sleep(Duration::from_millis(100));
    }
    let flood_to = board.now_s();

    // 2. The hand sensor's cable is loose: out for 300 ms, back for 1 s, four times.
    let mut out_windows = Vec::new();
    let mut back_windows = Vec::new();
    for _ in 0..4 {
        let from = board.now_s();
        board.unplug(HAND);
        std::thread::sleep(Duration::from_millis(300));
        board.replug(HAND);
        let back = board.now_s();
        out_windows.push((from, back));
        std::thread::sleep(Duration::from_millis(1000));
        back_windows.push((back, board.now_s()));
    }
    let flap_to = board.now_s();

    // 3. Clean again.
    std::thread::sleep(Duration::from_secs(4));
    let clean_to = board.now_s();
    let agent = agent.interrupt_and_wait(Duration::from_secs(30));
    let said = agent.stderr_text();
    assert!(said.contains("Everything is uploaded"), "{said}");

    let json = json_samples(&agent.stdout());
    let frames = board_samples(&board.written_frames());
    let rounds_in = |from: f64, to: f64| {
        frames
            .iter()
            .filter(|(k, t, _)| *k == 0 && (from..to).contains(&board.board_us_to_s(*t)))
            .count()
    };
    let uploaded_in = |from: f64, to: f64| {
        json.iter()
            .filter(|s| s.t_us.is_some() && (from..to).contains(&board.board_us_to_s(s.board_t_us)))
            .count()
    };

    // Through the flood most rounds still arrive; the rest are frames the garbage ran
    // into (their CRC fails, the decoder resynchronises at the next delimiter).
    let flood_rounds = rounds_in(flood_from, flood_to);
    let flood_uploaded = uploaded_in(flood_from, flood_to);
    eprintln!("flood: {flood_uploaded} of {flood_rounds} board rounds uploaded");
    assert!(flood_rounds > 250, "{flood_rounds}");
    assert!(
        flood_uploaded * 10 >= flood_rounds * 7,
        "garbage cost more than 30 % of the rounds: {flood_uploaded} of {flood_rounds}"
    );

    // While the hand is out, no sample is uploaded (the wrist angles do not exist):
    // nothing is invented. The 50 ms after each unplug are allowed for the board to notice.
    for (from, to) in &out_windows {
        let during = uploaded_in(from + 0.05, *to);
        assert_eq!(
            during, 0,
            "samples uploaded while the hand was unplugged ({from:.2}..{to:.2} s)"
        );
    }
    // Each time the hand is back, the firmware re-probes it and the samples return.
    for (from, to) in &back_windows {
        let first = json
            .iter()
            .filter(|s| s.t_us.is_some())
            .map(|s| board.board_us_to_s(s.board_t_us))
            .filter(|t| (*from..*to).contains(t))
            .fold(f64::INFINITY, f64::min);
        assert!(
            first.is_finite(),
            "no sample in the 1 s after the hand came back at {from:.2} s"
        );
        eprintln!(
            "hand back at {from:.2} s: samples again after {:.0} ms",
            (first - from) * 1000.0
        );
    }
    let flap_uploaded = uploaded_in(out_windows[0].0, flap_to);
    eprintln!(
        "flapping: {flap_uploaded} of {} rounds uploaded",
        rounds_in(out_windows[0].0, flap_to)
    );

    // Clean again: after a second to re-probe, every round arrives.
    let tail_from = flap_to + 1.0;
    let tail_rounds = rounds_in(tail_from, clean_to - 0.2);
    let tail_uploaded = uploaded_in(tail_from, clean_to - 0.2);
    eprintln!("after the faults: {tail_uploaded} of {tail_rounds} rounds uploaded");
    assert!(tail_rounds > 200, "{tail_rounds}");
    assert!(
        tail_uploaded + 2 >= tail_rounds,
        "not recovered: {tail_uploaded} of {tail_rounds}"
    );

    // The server holds exactly what the agent uploaded.
    let sessions = http.get(&format!("/patients/{patient}/sessions"));
    assert_eq!(sessions.as_array().unwrap().len(), 1, "{sessions}");
    let session = sessions[0]["id"].as_str().unwrap().to_string();
    let stored = server_times(http, &session);
    let mut sent: Vec<i64> = json.iter().filter_map(|s| s.t_us).collect();
    sent.sort_unstable();
    let unique: BTreeSet<i64> = stored.iter().copied().collect();
    assert_eq!(unique.len(), stored.len(), "a sample stored twice");
    assert_eq!(stored.len(), sent.len(), "count");
    assert_eq!(
        crc_of(stored.iter().copied()),
        crc_of(sent.iter().copied()),
        "checksum of the sample times"
    );
    eprintln!(
        "server: {} samples, checksum {:08x}, equal to what the agent uploaded",
        stored.len(),
        crc_of(stored.iter().copied())
    );
}
