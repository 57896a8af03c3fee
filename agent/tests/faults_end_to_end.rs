//! End to end with faults: the real `telearm-server` and `telearm-agent` binaries on
//! loopback, the simulated board in this process (on a pseudo-terminal, passed to the
//! agent with `--port`, so it outlives agent kills and this test knows every frame it
//! wrote). During one session the server is SIGKILLed and restarted on the same port and
//! database, the connection is cut by a proxy between agent and server, and the agent is
//! SIGKILLed and restarted (it resumes the same session). Afterwards the server holds
//! every sample of the session exactly once, except the samples of the agent-kill window:
//! the board rounds from the killed agent's last spooled sample to the restarted agent's
//! first sample (read but not yet spooled by the killed agent, written while no agent
//! read, and the calibration pose the restarted agent asks for).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::{BTreeSet, HashMap};
use std::io::{Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use telearm_sim::{BoardConfig, Exercise, Pace, SimBoard};

/// The hand sensor: the pipeline's step (one uploaded sample) completes with its reading,
/// so its frames' board times are the samples' board times.
const HAND_SENSOR: u8 = 3;
/// One batch at most (100 samples or 1 s) is between reading and spooling.
const BATCH_S: f64 = 1.0;

/// A TCP proxy the test can cut: closes every connection and refuses new ones until
/// re-opened (Wi-Fi gone), then forwards again.
struct Proxy {
    addr: SocketAddr,
    refusing: Arc<AtomicBool>,
    streams: Arc<Mutex<Vec<TcpStream>>>,
}

impl Proxy {
    fn start(upstream: SocketAddr) -> Proxy {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let refusing = Arc::new(AtomicBool::new(false));
        let streams: Arc<Mutex<Vec<TcpStream>>> = Arc::default();
        {
            let (refusing, streams) = (Arc::clone(&refusing), Arc::clone(&streams));
            std::thread::spawn(move || {
                for client in listener.incoming() {
                    let Ok(client) = client else { continue };
                    if refusing.load(Ordering::SeqCst) {
                        let _ = client.shutdown(Shutdown::Both);
                        continue;
                    }
                    let Ok(server) = TcpStream::connect(upstream) else {
                        let _ = client.shutdown(Shutdown::Both);
                        continue;
                    };
                    let _ = client.set_nodelay(true);
                    let _ = server.set_nodelay(true);
                    for (mut from, mut to) in [
                        (client.try_clone().unwrap(), server.try_clone().unwrap()),
                        (server.try_clone().unwrap(), client.try_clone().unwrap()),
                    ] {
                        std::thread::spawn(move || {
                            let mut buf = [0u8; 16384];
                            while let Ok(n) = from.read(&mut buf) {
                                if n == 0 || to.write_all(&buf[..n]).is_err() {
                                    break;
                                }
                            }
                            let _ = to.shutdown(Shutdown::Both);
                            let _ = from.shutdown(Shutdown::Both);
                        });
                    }
                    streams.lock().unwrap().extend([client, server]);
                }
            });
        }
        Proxy {
            addr,
            refusing,
            streams,
        }
    }

    fn cut(&self) {
        self.refusing.store(true, Ordering::SeqCst);
        for s in self.streams.lock().unwrap().drain(..) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }

    fn reopen(&self) {
        self.refusing.store(false, Ordering::SeqCst);
    }
}

fn server_samples(http: &Http, session: &str) -> Vec<(i64, [f64; 7])> {
    http.get(&format!("/sessions/{session}/samples"))
        .as_array()
        .unwrap()
        .iter()
        .map(|s| {
            let a = s["angles_deg"].as_array().unwrap();
            (
                s["t_us"].as_i64().unwrap(),
                std::array::from_fn(|i| a[i].as_f64().unwrap()),
            )
        })
        .collect()
}

/// The single per-run constant `t_us - board_t_us` (session time = board time + offset).
fn offset(samples: &[JsonSample]) -> i64 {
    let offsets: BTreeSet<i64> = samples
        .iter()
        .filter_map(|s| s.t_us.map(|t| t - i64::from(s.board_t_us)))
        .collect();
    assert_eq!(
        offsets.len(),
        1,
        "session time is the board time plus one constant: {offsets:?}"
    );
    *offsets.first().unwrap()
}

#[test]
fn every_sample_once_across_server_kill_connection_cut_and_agent_kill() {
    let test_start = Instant::now();
    let bin = server_bin();
    let tmp = tempfile::tempdir().unwrap();
    let db = tmp.path().join("server.db");
    create_physician(&bin, &db, "dr");
    let server = Server::start(&bin, &db, "127.0.0.1:0");
    let server_addr = server.addr;
    let proxy = Proxy::start(server_addr);
    let http = Http::login(server_addr, "dr");
    let patient = http.patient("P");
    let config = tmp.path().join("agent");
    pair_agent(
        &format!("http://{}", proxy.addr),
        &http.pairing_code(&patient),
        &config,
    );

    // The patient calibrated the sensors before (the simulated board of the same seed).
    calibrate_sensors(11, &config);

    // The board, in real time: the patient stands still until the agent asks for the
    // calibration pose, then holds it, raises the arm forward, and does elbow flexions.
    let mut cfg = BoardConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, 11);
    cfg.pace = Pace::RealTime;
    cfg.motion_delay_s = 1e6;
    cfg.log_frames = true;
    let board = SimBoard::spawn(cfg).unwrap();
    let mut motion_origins_s = Vec::new();
    let args = [
        "--port",
        board.port_path(),
        "--exercise",
        "elbow_flexion",
        "--json",
        "--drain-timeout",
        "20",
    ];

    // The truth's time zero for each run: the board's own motion origin (the value
    // follow_calibration returns is read just after the restart: `origin_lag_ms`, 0.0 ms
    // in every run measured).
    let mut origin_lag_ms = Vec::new();
    let agent1 = Agent::spawn(&args, &config);
    let seen_s = follow_calibration(&agent1, &board, "Session started");
    motion_origins_s.push(motion_origin_s(&board));
    origin_lag_ms.push((seen_s - motion_origins_s[0]) * 1e3);
    std::thread::sleep(Duration::from_secs(2));

    // 1. The server dies (SIGKILL) and comes back on the same port and database.
    server.kill();
    std::thread::sleep(Duration::from_millis(1500));
    let server = Server::start(&bin, &db, &server_addr.to_string());
    let http = Http::login(server_addr, "dr");
    std::thread::sleep(Duration::from_secs(3));

    // 2. The connection goes away for 1.5 s.
    proxy.cut();
    std::thread::sleep(Duration::from_millis(1500));
    proxy.reopen();
    std::thread::sleep(Duration::from_secs(3));

    // 3. The agent dies (SIGKILL). What the server and the spool hold at that moment is
    // what was acknowledged or stored durably: none of it may be lost.
    let killed_at = Instant::now();
    let agent1 = agent1.kill();
    let sessions = http.get(&format!("/patients/{patient}/sessions"));
    assert_eq!(sessions.as_array().unwrap().len(), 1, "{sessions}");
    let session = sessions[0]["id"].as_str().unwrap().to_string();
    let acked_at_kill: BTreeSet<i64> = server_samples(&http, &session)
        .iter()
        .map(|s| s.0)
        .collect();
    let spooled_at_kill = spooled_times(&config.join("spool"), &session);
    std::thread::sleep(Duration::from_secs(1));

    // The restarted agent asks for the calibration pose again; the simulated patient does
    // it (once the agent has read what the pty held from before: its hello comes first).
    let restarted_at = Instant::now();
    let agent2 = Agent::spawn(&args, &config);
    agent2.wait_stderr("Resuming your session started at", Duration::from_secs(10));
    let seen_s = follow_calibration(&agent2, &board, "Session resumed");
    motion_origins_s.push(motion_origin_s(&board));
    origin_lag_ms.push((seen_s - motion_origins_s[1]) * 1e3);
    let resumed_at = Instant::now();
    std::thread::sleep(Duration::from_secs(4));
    let agent2 = agent2.interrupt_and_wait(Duration::from_secs(30));
    assert!(
        agent2.stderr_text().contains("Everything is uploaded"),
        "{}",
        agent2.stderr_text()
    );

    // The server: one session, ended, every sample once.
    let sessions = http.get(&format!("/patients/{patient}/sessions"));
    assert_eq!(
        sessions.as_array().unwrap().len(),
        1,
        "the restart resumed the session instead of opening another: {sessions}"
    );
    assert_eq!(sessions[0]["id"].as_str().unwrap(), session);
    assert!(sessions[0]["ended_at_ms"].is_i64(), "{sessions}");
    let stored = server_samples(&http, &session);
    let stored_t: BTreeSet<i64> = stored.iter().map(|s| s.0).collect();
    assert_eq!(stored_t.len(), stored.len(), "no sample stored twice");
    assert!(
        stored.windows(2).all(|w| w[0].0 < w[1].0),
        "returned in time order"
    );
    assert!(
        acked_at_kill.is_subset(&stored_t),
        "acknowledged samples kept"
    );
    assert!(
        spooled_at_kill.is_subset(&stored_t),
        "samples spooled by the killed agent were uploaded by the restarted one"
    );

    // What the agents computed: session time = board time + one offset, the same in both
    // runs (the resumed session continues on the board's clock).
    let run1 = json_samples(&agent1.stdout());
    let run2 = json_samples(&agent2.stdout());
    let offset1 = offset(&run1);
    assert_eq!(offset(&run2), offset1, "resumed on the same time axis");
    let board_t = |t_us: i64| t_us - offset1;

    // What the board emitted (its own log of the pty writes).
    let frames = board_samples(&board.written_frames());
    let hand: Vec<(i64, Instant)> = frames
        .iter()
        .filter(|f| f.0 == HAND_SENSOR)
        .map(|f| (i64::from(f.1), f.2))
        .collect();
    let written_at: HashMap<i64, Instant> = hand.iter().copied().collect();
    let stored_b: Vec<i64> = stored.iter().map(|s| board_t(s.0)).collect();
    for b in &stored_b {
        assert!(
            written_at.contains_key(b),
            "stored sample at board time {b} us was emitted by the board"
        );
    }

    // The kill window: from the last sample of run 1 on the server to the first of run 2.
    let run1_b: BTreeSet<i64> = run1
        .iter()
        .filter_map(|s| s.t_us)
        .map(board_t)
        .filter(|b| stored_b.contains(b))
        .collect();
    let (&last1, &first2) = (
        run1_b.last().unwrap(),
        stored_b
            .iter()
            .find(|&&b| b > *run1_b.last().unwrap())
            .unwrap(),
    );
    let (first, last) = (stored_b[0], *stored_b.last().unwrap());
    let emitted: Vec<i64> = hand
        .iter()
        .map(|h| h.0)
        .filter(|&b| b >= first && b <= last)
        .collect();
    let stored_set: BTreeSet<i64> = stored_b.iter().copied().collect();
    let missing: Vec<i64> = emitted
        .iter()
        .copied()
        .filter(|b| !stored_set.contains(b))
        .collect();
    let outside: Vec<i64> = missing
        .iter()
        .copied()
        .filter(|&b| b <= last1 || b >= first2)
        .collect();
    assert!(
        outside.is_empty(),
        "samples lost outside the agent-kill window (server kill or connection cut): {outside:?}"
    );
    // Count and checksum of the sorted board times: the board's log over the session
    // minus the kill window, against the server's store.
    let expected: Vec<i64> = emitted
        .iter()
        .copied()
        .filter(|&b| b <= last1 || b >= first2)
        .collect();
    assert_eq!(stored_b.len(), expected.len());
    assert_eq!(
        crc_of(stored_b.iter().copied()),
        crc_of(expected.iter().copied())
    );

    // The window is bounded by the kill: it opens at most one batch (plus the time to
    // write it) before the SIGKILL, and closes when the restarted agent's calibration is
    // done.
    let window_open = written_at[&last1];
    let unspooled_s = killed_at.duration_since(window_open).as_secs_f64();
    assert!(
        unspooled_s <= BATCH_S + 0.5,
        "the killed agent's unspooled tail is {unspooled_s:.2} s, more than one batch"
    );
    let window_close = written_at[&first2];
    assert!(window_close > restarted_at && window_close <= resumed_at);
    // Of the window: samples run 1 had computed (printed) but not spooled, and the rest.
    let read_not_spooled = run1
        .iter()
        .filter_map(|s| s.t_us)
        .map(board_t)
        .filter(|b| *b > last1)
        .count();
    assert!(read_not_spooled <= 110, "{read_not_spooled}");

    // Values: the server's angles are the agent's (stored to 0.01 deg), and they follow
    // the simulated patient's true elbow angle at those board times. The restarted agent
    // started reading while the patient was mid-exercise; its angles must be as accurate
    // as the first agent's (its filters realign when the patient holds the pose again).
    let computed: HashMap<i64, [f64; 7]> = run1
        .iter()
        .chain(&run2)
        .filter_map(|s| s.t_us.map(|t| (t, s.angles_deg)))
        .collect();
    let mut worst_quantisation = 0.0f64;
    let mut sq = [0.0f64; 2];
    let mut n = [0usize; 2];
    // Run 2 per whole second of motion time: (sum of squares, count).
    let mut run2_per_s: std::collections::BTreeMap<i64, (f64, usize)> = Default::default();
    for (t, angles) in &stored {
        let mine = computed[t];
        for j in 0..7 {
            worst_quantisation = worst_quantisation.max((angles[j] - mine[j]).abs());
        }
        let b = board_t(*t);
        let run = usize::from(b >= first2);
        let motion_t = board.board_us_to_s(b as u32) - motion_origins_s[run];
        let truth = board.arm().pose(motion_t).angles.deg[3];
        sq[run] += (angles[3] - truth).powi(2);
        n[run] += 1;
        if run == 1 {
            let e = run2_per_s.entry(motion_t.floor() as i64).or_default();
            e.0 += (angles[3] - truth).powi(2);
            e.1 += 1;
        }
    }
    assert!(worst_quantisation <= 0.006, "{worst_quantisation}");
    let rmse = [(sq[0] / n[0] as f64).sqrt(), (sq[1] / n[1] as f64).sqrt()];
    let run2_per_s: Vec<String> = run2_per_s
        .iter()
        .map(|(s, (sq, n))| format!("{s} s {:.2}", (sq / *n as f64).sqrt()))
        .collect();
    let failed_calibrations = |a: &Agent| a.stderr_text().matches("Calibration failed").count();
    let summary = board.stop();

    eprintln!(
        "end to end: {} samples stored once (crc32 of sorted board times {:08x}); board emitted \
         {} rounds from the session's first to last sample; kill window {} rounds ({:.2} s of \
         board time: {} computed but not spooled by the killed agent, {} emitted while no \
         agent read or during the restarted agent's calibration); unspooled tail {:.2} s \
         before SIGKILL; acked at kill {}, spooled at kill {}; elbow RMSE vs truth run1 \
         {:.2} deg run2 {:.2} deg (run2 per second of motion: {}); failed calibration \
         attempts run1 {} run2 {}; restart_motion to now_s {:.1?} ms; firmware dropped {} \
         frames on a full pty; {:.1} s wall",
        stored.len(),
        crc_of(stored_b.iter().copied()),
        emitted.len(),
        missing.len(),
        (first2 - last1) as f64 * 1e-6,
        read_not_spooled,
        missing.len() - read_not_spooled,
        unspooled_s,
        acked_at_kill.len(),
        spooled_at_kill.len(),
        rmse[0],
        rmse[1],
        run2_per_s.join(", "),
        failed_calibrations(&agent1),
        failed_calibrations(&agent2),
        origin_lag_ms,
        summary.firmware.dropped_samples,
        test_start.elapsed().as_secs_f64(),
    );
    assert!(rmse[0] < 8.0 && rmse[1] < 8.0, "{rmse:?}");
    // Both runs logged to the agent's log file, the server kill and the cut among it.
    let log = std::fs::read_to_string(config.join("agent.log")).unwrap();
    assert_eq!(log.matches("telearm-agent run started").count(), 2, "{log}");
    assert!(log.contains("upload connection lost; will retry"), "{log}");
    drop(server);
}
