//! Fault suite: clock jumps on the patient's computer (NTP step, a changed date, waking
//! from sleep). The real `telearm-agent` binary runs under libfaketime: its wall clock is
//! the real one plus an offset read from a file on every call, which this test rewrites
//! to make the clock jump at once; the monotonic clock (Rust's `Instant`, the agent's
//! timers) stays real. The board is simulated in this process on a pseudo-terminal (its
//! own clock, unaffected, and a log of every frame it wrote); the real `telearm-server`
//! stores what the agent uploads.
//!
//! 1. The clock jumps forward 6 h during a session (the agent started on a clock a day
//!    behind: the session's stored start shows that the faked time reaches the binary).
//! 2. The clock jumps back 5 h during a session.
//!    Both: the patient is told, the session goes on and ends complete, its samples are
//!    exactly the board's rounds on the board's time axis, its end is its start plus its
//!    last sample's time.
//! 3. The agent is SIGKILLed mid-session and restarted (a) with the clock set back to
//!    before the session's start, (b) with the clock 6 h forward. The rule (resume.rs):
//!    the wall clock can no longer measure the pause, so the session is closed, not
//!    resumed, and everything it had stored (acknowledged or spooled) reaches the server
//!    and the session ends on board time; a clock set back is told to the patient.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use telearm_sim::{BoardConfig, Exercise, Pace, RunningBoard, SimBoard};

/// Debian's libfaketime (package `faketime`, installed by scripts/setup.sh).
const LIBFAKETIME: &str = "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1";
/// The simulated board runs this many times faster than real time (a cheap test).
const SPEED: f64 = 4.0;
const HOUR_S: i64 = 3600;

/// The agent's wall clock, `offset_s` from the real one (libfaketime, relative offset in
/// FAKETIME_TIMESTAMP_FILE, re-read on every call with FAKETIME_NO_CACHE=1).
struct FakeClock {
    file: PathBuf,
    offset_s: std::cell::Cell<i64>,
    /// The agents run on this clock.
    pids: std::cell::RefCell<Vec<u32>>,
}

/// Fails (never skips) without libfaketime: CI installs it.
fn require_libfaketime() {
    assert!(
        Path::new(LIBFAKETIME).exists(),
        "{LIBFAKETIME} not found: the clock-jump tests need libfaketime, \
         `apt-get install faketime` (scripts/setup.sh installs it)"
    );
}

impl FakeClock {
    fn new(dir: &Path) -> FakeClock {
        require_libfaketime();
        let clock = FakeClock {
            file: dir.join("faketime.rc"),
            offset_s: std::cell::Cell::new(0),
            pids: std::cell::RefCell::default(),
        };
        clock.set_offset_s(0);
        clock
    }

    /// Written whole and renamed: the agent reads the old offset or the new one.
    fn set_offset_s(&self, offset_s: i64) {
        let tmp = self.file.with_extension("tmp");
        std::fs::write(&tmp, format!("{offset_s:+}\n")).unwrap();
        std::fs::rename(&tmp, &self.file).unwrap();
        self.offset_s.set(offset_s);
    }

    /// The agent's clock now, as it reads it.
    fn agent_unix_ms(&self) -> i64 {
        real_unix_ms() + self.offset_s.get() * 1000
    }

    /// Starts the agent with the patient standing still (the calibration pose), as after
    /// putting the sensors on: orientation filters that start during an exercise take
    /// many calibration attempts to settle (seen: 20 s instead of 1.5 s).
    fn spawn_agent(&self, board: &RunningBoard, config: &Path, extra: &[&str]) -> Agent {
        board.restart_motion();
        let mut args = vec![
            "--port",
            board.port_path(),
            "--exercise",
            "elbow_flexion",
            "--json",
            "--drain-timeout",
            "20",
        ];
        args.extend_from_slice(extra);
        let file = self.file.to_str().unwrap();
        let agent = Agent::spawn_with_env(
            &args,
            config,
            &[
                ("LD_PRELOAD", LIBFAKETIME),
                ("FAKETIME_TIMESTAMP_FILE", file),
                ("FAKETIME_NO_CACHE", "1"),
                ("FAKETIME_DONT_FAKE_MONOTONIC", "1"),
            ],
        );
        self.pids.borrow_mut().push(agent.child.id());
        agent
    }
}

/// libfaketime keeps a shared-memory segment per process and removes it at a normal exit;
/// a SIGKILLed agent leaves its segment behind. (The agents, declared after the clock,
/// are killed and reaped before it drops, also when a test fails.)
impl Drop for FakeClock {
    fn drop(&mut self) {
        for pid in self.pids.borrow().iter() {
            let _ = std::fs::remove_file(format!("/dev/shm/faketime_shm_{pid}"));
            let _ = std::fs::remove_file(format!("/dev/shm/sem.faketime_sem_{pid}"));
        }
    }
}

fn real_unix_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

fn spawn_board() -> RunningBoard {
    let mut cfg = BoardConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, 11);
    cfg.pace = Pace::Speed(SPEED);
    cfg.motion_delay_s = 1e6;
    cfg.log_frames = true;
    SimBoard::spawn(cfg).unwrap()
}

/// The simulated patient takes the calibration pose the agent asks for, until the
/// session starts.
fn calibrate(agent: &Agent, board: &RunningBoard) {
    let t = Instant::now();
    follow_calibration(agent, board, "Session started");
    eprintln!(
        "calibration pose done, session started after {:.1} s",
        t.elapsed().as_secs_f64()
    );
}

fn sessions(http: &Http, patient: &str) -> Vec<serde_json::Value> {
    http.get(&format!("/patients/{patient}/sessions"))
        .as_array()
        .unwrap()
        .clone()
}

fn session(http: &Http, patient: &str, id: &str) -> serde_json::Value {
    sessions(http, patient)
        .into_iter()
        .find(|s| s["id"] == id)
        .unwrap_or_else(|| panic!("session {id} not on the server"))
}

fn server_times(http: &Http, session: &str) -> Vec<i64> {
    http.get(&format!("/sessions/{session}/samples"))
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect()
}

/// The session the server holds that is not in `known`.
fn new_session(http: &Http, patient: &str, known: &[&str]) -> String {
    let fresh: Vec<String> = sessions(http, patient)
        .iter()
        .map(|s| s["id"].as_str().unwrap().to_string())
        .filter(|id| !known.contains(&id.as_str()))
        .collect();
    assert_eq!(fresh.len(), 1, "one new session: {fresh:?}");
    fresh[0].clone()
}

/// Waits until the server holds `session` ended with `samples` samples.
fn wait_ended(http: &Http, patient: &str, session_id: &str, samples: usize, agent: &Agent) {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let ended = sessions(http, patient)
            .iter()
            .any(|s| s["id"] == session_id && s["ended_at_ms"].is_i64());
        if ended && server_times(http, session_id).len() == samples {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "session {session_id} not ended with {samples} samples on the server; the agent \
             said:\n{}",
            agent.stderr_text()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Session times the agent uploaded (or would have), in order.
fn uploaded(samples: &[JsonSample]) -> Vec<i64> {
    samples.iter().filter_map(|s| s.t_us).collect()
}

/// Session time = board time + one constant for the whole run (the wall clock never
/// enters a sample's time); returns the constant.
fn board_offset(samples: &[JsonSample], what: &str) -> i64 {
    let offsets: BTreeSet<i64> = samples
        .iter()
        .filter_map(|s| s.t_us.map(|t| t - i64::from(s.board_t_us)))
        .collect();
    assert_eq!(
        offsets.len(),
        1,
        "{what}: session time is board time plus one constant: {offsets:?}"
    );
    *offsets.first().unwrap()
}

/// A session that ended normally: the server holds exactly what the agent uploaded, which
/// is exactly the samples the board's frames make from the first to the last (count and
/// checksum), and its end is its start plus its last sample's session time.
fn assert_complete(
    http: &Http,
    patient: &str,
    session_id: &str,
    run: &[JsonSample],
    board: &RunningBoard,
    what: &str,
) -> usize {
    let stored = server_times(http, session_id);
    let unique: BTreeSet<i64> = stored.iter().copied().collect();
    assert_eq!(unique.len(), stored.len(), "{what}: a sample stored twice");
    let sent = uploaded(run);
    assert!(sent.len() > 200, "{what}: {} samples", sent.len());
    assert_eq!(stored.len(), sent.len(), "{what}: count");
    assert_eq!(
        crc_of(stored.iter().copied()),
        crc_of(sent.iter().copied()),
        "{what}: checksum of the sample times"
    );
    let offset = board_offset(run, what);
    let (first, last) = (stored[0] - offset, stored[stored.len() - 1] - offset);
    let emitted = board_steps(&board_samples(&board.written_frames()), first, last);
    let stored_board: Vec<i64> = stored.iter().map(|t| t - offset).collect();
    assert_eq!(
        stored_board.len(),
        emitted.len(),
        "{what}: every board round from the first to the last sample is stored"
    );
    assert_eq!(
        crc_of(stored_board.iter().copied()),
        crc_of(emitted.iter().copied()),
        "{what}: the stored samples are the board's rounds"
    );
    let s = session(http, patient, session_id);
    assert_eq!(
        s["ended_at_ms"].as_i64().unwrap() - s["started_at_ms"].as_i64().unwrap(),
        last_ms(&stored),
        "{what}: ended at its start plus its last sample's time: {s}"
    );
    stored.len()
}

/// The board times of the joint-angle samples the board's written frames make, from the
/// sample at `first` to `last`: a sample is complete at the reading that gives each of the
/// four sensors a reading since the previous sample (agent/src/pipeline.rs, no sensor
/// out). Normally that is each round's hand reading; a frame the firmware dropped on a
/// full pty (the agent slowed by a loaded machine) costs that round, and the next samples
/// complete on another sensor's reading.
fn board_steps(frames: &[(u8, u32, Instant)], first: i64, last: i64) -> Vec<i64> {
    let start = frames
        .iter()
        .position(|f| i64::from(f.1) == first)
        .expect("the first stored sample is a frame the board wrote");
    let mut steps = vec![first];
    let mut fresh = [false; 4];
    for &(sensor, t_us, _) in &frames[start + 1..] {
        let t = i64::from(t_us);
        if t > last {
            break;
        }
        fresh[usize::from(sensor)] = true;
        if fresh.iter().all(|f| *f) {
            steps.push(t);
            fresh = [false; 4];
        }
    }
    steps
}

fn last_ms(times: &[i64]) -> i64 {
    times.iter().max().unwrap() / 1000
}

/// The stored start of a session lies between the agent clock's readings around it.
fn assert_started_between(s: &serde_json::Value, from_ms: i64, to_ms: i64, what: &str) {
    let started = s["started_at_ms"].as_i64().unwrap();
    assert!(
        (from_ms - 5..=to_ms + 5).contains(&started),
        "{what}: started at {started}, the agent's clock read {from_ms}..{to_ms} \
         (is libfaketime reaching the agent?)"
    );
}

#[test]
fn a_wall_clock_jump_during_a_session_changes_nothing_in_its_data() {
    require_libfaketime();
    let test_start = Instant::now();
    let clinic = Clinic::start(11);
    eprintln!(
        "clinic ready after {:.1} s",
        test_start.elapsed().as_secs_f64()
    );
    let (http, patient, config) = (&clinic.http, clinic.patient.as_str(), &clinic.config);
    let clock = FakeClock::new(clinic.dir.path());
    let board = spawn_board();

    // 1. A computer whose clock is a day behind; 6 h forward mid-session.
    clock.set_offset_s(-24 * HOUR_S);
    let before = clock.agent_unix_ms();
    let agent = clock.spawn_agent(&board, config, &[]);
    calibrate(&agent, &board);
    let after = clock.agent_unix_ms();
    std::thread::sleep(Duration::from_millis(1500));
    clock.set_offset_s(-18 * HOUR_S);
    agent.wait_stderr(
        "The computer's clock jumped forward by 6 h 00 min",
        Duration::from_secs(5),
    );
    std::thread::sleep(Duration::from_millis(1500));
    let agent = agent.interrupt_and_wait(Duration::from_secs(30));
    let said = agent.stderr_text();
    assert!(said.contains("Everything is uploaded"), "{said}");
    let forward = new_session(http, patient, &[]);
    assert_started_between(&session(http, patient, &forward), before, after, "forward");
    let n_forward = assert_complete(
        http,
        patient,
        &forward,
        &json_samples(&agent.stdout()),
        &board,
        "clock forward",
    );

    // 2. The clock right again, then 5 h back mid-session.
    clock.set_offset_s(0);
    let before = clock.agent_unix_ms();
    let agent = clock.spawn_agent(&board, config, &[]);
    calibrate(&agent, &board);
    let after = clock.agent_unix_ms();
    std::thread::sleep(Duration::from_millis(1500));
    clock.set_offset_s(-5 * HOUR_S);
    agent.wait_stderr(
        "The computer's clock jumped back by 5 h 00 min",
        Duration::from_secs(5),
    );
    std::thread::sleep(Duration::from_millis(1500));
    let agent = agent.interrupt_and_wait(Duration::from_secs(30));
    let said = agent.stderr_text();
    assert!(said.contains("Everything is uploaded"), "{said}");
    let back = new_session(http, patient, &[&forward]);
    assert_started_between(&session(http, patient, &back), before, after, "back");
    let n_back = assert_complete(
        http,
        patient,
        &back,
        &json_samples(&agent.stdout()),
        &board,
        "clock back",
    );
    let summary = board.stop();
    eprintln!(
        "clock jumps mid-session: +6 h session {n_forward} samples, -5 h session {n_back} \
         samples, each exactly the board's rounds on board time, ended on board time; firmware \
         dropped {} frames on a full pty; {:.1} s wall",
        summary.firmware.dropped_samples,
        test_start.elapsed().as_secs_f64()
    );
}

#[test]
fn a_restart_on_a_clock_set_back_or_forward_closes_the_session_and_uploads_all_of_it() {
    require_libfaketime();
    let test_start = Instant::now();
    let clinic = Clinic::start(11);
    eprintln!(
        "clinic ready after {:.1} s",
        test_start.elapsed().as_secs_f64()
    );
    let (http, patient, config) = (&clinic.http, clinic.patient.as_str(), &clinic.config);
    let spool = config.join("spool");
    let clock = FakeClock::new(clinic.dir.path());
    let board = spawn_board();

    // A session recorded offline (everything stays in the local queue), then SIGKILL.
    let agent = clock.spawn_agent(&board, config, &["--offline"]);
    calibrate(&agent, &board);
    std::thread::sleep(Duration::from_secs(3));
    let agent = agent.kill();
    // (A kill in the middle of a journal rewrite leaves a `.json.tmp` beside it.)
    let journals: Vec<PathBuf> = std::fs::read_dir(spool.join("open"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    assert_eq!(journals.len(), 1, "one unfinished session: {journals:?}");
    let offline = journals[0]
        .file_stem()
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    let spooled_offline = spooled_times(&spool, &offline);
    let run_offline = json_samples(&agent.stdout());
    board_offset(&run_offline, "offline run");
    assert!(spooled_offline.len() > 200, "{}", spooled_offline.len());

    // (a) Restarted with the clock 3 h back, before the session's start: closed (the
    // patient is told the clock was set back), uploaded whole, and a new session starts.
    clock.set_offset_s(-3 * HOUR_S);
    let before = clock.agent_unix_ms();
    let agent = clock.spawn_agent(&board, config, &[]);
    agent.wait_stderr(
        "An unfinished earlier session (elbow_flexion) was closed; it will be uploaded.",
        Duration::from_secs(10),
    );
    agent.wait_stderr(
        "clock is now 3 h 00 min behind that session's last recorded time: it was set back",
        Duration::from_secs(1),
    );
    wait_ended(http, patient, &offline, spooled_offline.len(), &agent);
    calibrate(&agent, &board);
    let after = clock.agent_unix_ms();
    std::thread::sleep(Duration::from_secs(2));
    let agent = agent.kill();
    let said_a = agent.stderr_text();
    assert!(!said_a.contains("Resuming"), "{said_a}");
    let online = new_session(http, patient, &[&offline]);
    let acked_online: BTreeSet<i64> = server_times(http, &online).into_iter().collect();
    let spooled_online = spooled_times(&spool, &online);
    let run_online = json_samples(&agent.stdout());
    board_offset(&run_online, "online run");
    assert_started_between(
        &session(http, patient, &online),
        before,
        after,
        "session on the clock set back",
    );

    // (b) Restarted with the clock 6 h forward of that session's: closed, uploaded.
    clock.set_offset_s(3 * HOUR_S);
    let agent = clock.spawn_agent(&board, config, &[]);
    agent.wait_stderr(
        "An unfinished earlier session (elbow_flexion, started 360 min ago) was closed; it \
         will be uploaded.",
        Duration::from_secs(10),
    );
    let durable_online: BTreeSet<i64> = acked_online.union(&spooled_online).copied().collect();
    wait_ended(http, patient, &online, durable_online.len(), &agent);
    let agent = agent.interrupt_and_wait(Duration::from_secs(30));
    let said_b = agent.stderr_text();
    assert!(
        !said_b.contains("set back") && !said_b.contains("Resuming"),
        "{said_b}"
    );

    // Nothing durable was lost: each session holds exactly what its killed agent had
    // stored (acknowledged or spooled), which is the start of what it computed without a
    // sample skipped, and it ended at its start plus its last sample's session time.
    for (id, durable, run, what) in [
        (
            &offline,
            &spooled_offline,
            &run_offline,
            "offline, restart 3 h back",
        ),
        (
            &online,
            &durable_online,
            &run_online,
            "online, restart 6 h forward",
        ),
    ] {
        let stored = server_times(http, id);
        assert_eq!(stored.len(), durable.len(), "{what}: count");
        assert_eq!(
            crc_of(stored.iter().copied()),
            crc_of(durable.iter().copied()),
            "{what}: checksum of the sample times"
        );
        let computed = uploaded(run);
        assert_eq!(
            stored,
            computed[..stored.len()],
            "{what}: the stored samples are the first ones the agent computed"
        );
        let s = session(http, patient, id);
        assert_eq!(
            s["ended_at_ms"].as_i64().unwrap() - s["started_at_ms"].as_i64().unwrap(),
            last_ms(&stored),
            "{what}: {s}"
        );
    }
    assert_eq!(
        sessions(http, patient).len(),
        2,
        "no session resumed or added"
    );
    let summary = board.stop();
    eprintln!(
        "restart after a clock jump: offline session {} spooled samples all stored; online \
         session {} acked + {} spooled at the kill, {} stored; both closed on board time; \
         firmware dropped {} frames on a full pty; {:.1} s wall",
        spooled_offline.len(),
        acked_online.len(),
        spooled_online.difference(&acked_online).count(),
        durable_online.len(),
        summary.firmware.dropped_samples,
        test_start.elapsed().as_secs_f64()
    );
}
