//! Live latency: from a sample leaving the simulated board (the pty write of the frame
//! that completes the sample) to its arrival at a physician's live-view WebSocket client
//! of the real server, all on loopback. Prints p50/p95/p99/max per configuration of the
//! agent's live batch interval, with the breakdown board -> agent (serial, filters,
//! joint angles), batching (waiting for the batch to be flushed) and the rest (spool
//! fsync, upload, the server's commit, fan-out).
//!
//! `cargo bench -p telearm-agent --bench latency -- [--seconds 60] [--batch-ms 1000,20]`
//! (the server binary is built by the bench if needed, as in the tests). Goal: p99 <= 50 ms
//! (the thesis' cited peer, Wittmann et al. 2019, reported 61 ms).
//!
//! `-- --across postgres://.../EMPTY_DB` measures the path across instances instead: two
//! server processes on that (empty) PostgreSQL database relaying through a `nats-server`
//! the bench starts on a free loopback port, the agent uploading to instance A, one live
//! viewer logged in on A and one on B. The row of B is board -> a viewer on the other
//! instance (issue 17's goal: p99 <= 50 ms); the row of A, in the same run, is the path
//! without the relay.
#![allow(clippy::unwrap_used, clippy::expect_used)]

#[path = "../tests/common/mod.rs"]
mod common;
// The server tests' `nats-server` starter (std only).
#[path = "../../server/tests/common/nats.rs"]
mod nats;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::*;
use futures_util::StreamExt;
use nats::NatsServer;
use telearm_sim::{BoardConfig, Exercise, Pace, SimBoard};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

const HAND_SENSOR: u8 = 3;

/// Live messages as received: (arrival, text).
type Received = Arc<Mutex<Vec<(Instant, String)>>>;

/// Subscribes to the patient's live stream like the browser does (cookie, same origin).
fn live_client(addr: std::net::SocketAddr, patient: &str, cookie: &str) -> Received {
    let received: Received = Arc::default();
    let sink = Arc::clone(&received);
    let mut request = format!("ws://{addr}/api/v1/patients/{patient}/live")
        .into_client_request()
        .unwrap();
    request
        .headers_mut()
        .insert("cookie", cookie.parse().unwrap());
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async move {
            let (mut ws, _) = tokio_tungstenite::connect_async(request).await.unwrap();
            ready_tx.send(()).unwrap();
            while let Some(Ok(msg)) = ws.next().await {
                if let Message::Text(text) = msg {
                    sink.lock()
                        .unwrap()
                        .push((Instant::now(), text.to_string()));
                }
            }
        });
    });
    ready_rx.recv_timeout(Duration::from_secs(10)).unwrap();
    received
}

struct Figures {
    batch_ms: u64,
    samples: usize,
    total: Vec<f64>,
    to_agent: Vec<f64>,
    batching: Vec<f64>,
    after_flush: Vec<f64>,
    batches: usize,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i]
}

/// What the agent uploads to and who watches: one server on SQLite, or (`across`) two
/// instances on one PostgreSQL database with the NATS relay, the agent paired to the first.
struct World {
    clinic: Clinic,
    /// The second instance and the relay (`across` only).
    _across: Option<(Server, NatsServer)>,
    /// (label, live viewer).
    viewers: Vec<(&'static str, Received)>,
}

fn world(seed: u64, across: Option<&str>) -> World {
    let Some(postgres) = across else {
        let clinic = Clinic::start(seed);
        let live = live_client(clinic.server.addr, &clinic.patient, &clinic.http.cookie);
        return World {
            clinic,
            _across: None,
            viewers: vec![("viewer", live)],
        };
    };
    let nats = NatsServer::start();
    let url = nats.url();
    let extra = ["--nats", url.as_str()];
    let db = std::path::Path::new(postgres);
    let clinic = Clinic::start_in(tempfile::tempdir().unwrap(), db, seed, &extra);
    let b = Server::start_with(&server_bin(), db, "127.0.0.1:0", &extra);
    let http_b = Http::login(b.addr, "dr");
    let on_a = live_client(clinic.server.addr, &clinic.patient, &clinic.http.cookie);
    let on_b = live_client(b.addr, &clinic.patient, &http_b.cookie);
    World {
        clinic,
        _across: Some((b, nats)),
        viewers: vec![("on A", on_a), ("on B", on_b)],
    }
}

fn measure(
    batch_ms: u64,
    seconds: f64,
    seed: u64,
    across: Option<&str>,
) -> Vec<(&'static str, Figures)> {
    let world = world(seed, across);
    let config = &world.clinic.config;

    let mut cfg = BoardConfig::new(Exercise::ElbowFlexion, telearm_sim::Side::Right, seed);
    cfg.pace = Pace::RealTime;
    cfg.motion_delay_s = 1e6; // still until the agent asks for the pose
    cfg.log_frames = true;
    let board = SimBoard::spawn(cfg).unwrap();
    let batch = batch_ms.to_string();
    let agent = Agent::spawn(
        &[
            "--port",
            board.port_path(),
            "--exercise",
            "elbow_flexion",
            "--json",
            "--live-batch-ms",
            &batch,
        ],
        config,
    );
    follow_calibration(&agent, &board, "Session started");
    std::thread::sleep(Duration::from_secs_f64(seconds));
    let agent = agent.interrupt_and_wait(Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(300));

    let written: HashMap<u32, Instant> = board_samples(&board.written_frames())
        .into_iter()
        .filter(|f| f.0 == HAND_SENSOR)
        .map(|f| (f.1, f.2))
        .collect();
    // The agent's own record: session time <-> board time, and when it had the sample.
    let computed: HashMap<i64, (u32, Instant)> = json_samples(&agent.stdout())
        .into_iter()
        .filter_map(|s| s.t_us.map(|t| (t, (s.board_t_us, s.read_at))))
        .collect();
    let figures = world
        .viewers
        .iter()
        .map(|(label, live)| (*label, figures(batch_ms, live, &written, &computed)))
        .collect();
    drop(board);
    drop(world);
    figures
}

/// The latencies of the samples one viewer received.
fn figures(
    batch_ms: u64,
    live: &Received,
    written: &HashMap<u32, Instant>,
    computed: &HashMap<i64, (u32, Instant)>,
) -> Figures {
    let mut f = Figures {
        batch_ms,
        samples: 0,
        total: Vec::new(),
        to_agent: Vec::new(),
        batching: Vec::new(),
        after_flush: Vec::new(),
        batches: 0,
    };
    for (arrived, text) in live.lock().unwrap().iter() {
        let v: serde_json::Value = serde_json::from_str(text).unwrap();
        if v["type"] != "samples" {
            continue;
        }
        let times: Vec<i64> = v["samples"]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["t_us"].as_i64().unwrap())
            .collect();
        // The batch left the agent after its last sample was computed.
        let Some(flushed) = times.last().and_then(|t| computed.get(t)).map(|c| c.1) else {
            continue;
        };
        f.batches += 1;
        for t in times {
            let Some(&(board_t, had_at)) = computed.get(&t) else {
                continue;
            };
            let Some(&left_board) = written.get(&board_t) else {
                continue;
            };
            let ms = |d: Duration| d.as_secs_f64() * 1e3;
            f.total.push(ms(arrived.duration_since(left_board)));
            f.to_agent.push(ms(had_at.duration_since(left_board)));
            f.batching.push(ms(flushed.duration_since(had_at)));
            f.after_flush.push(ms(arrived.duration_since(flushed)));
            f.samples += 1;
        }
    }
    for v in [
        &mut f.total,
        &mut f.to_agent,
        &mut f.batching,
        &mut f.after_flush,
    ] {
        v.sort_by(f64::total_cmp);
    }
    f
}

fn main() {
    let mut seconds = 60.0;
    let mut batches: Vec<u64> = vec![1000, 20];
    let mut across: Option<String> = None;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        match a.as_str() {
            "--seconds" => seconds = args.next().and_then(|s| s.parse().ok()).unwrap_or(60.0),
            "--batch-ms" => {
                batches = args
                    .next()
                    .unwrap_or_default()
                    .split(',')
                    .filter_map(|s| s.parse().ok())
                    .collect()
            }
            "--across" => across = args.next(),
            _ => {} // cargo bench passes --bench
        }
    }
    if across.is_some() && batches.len() > 1 {
        // One database per run: the second configuration would find the first's physician.
        batches.truncate(1);
        eprintln!(
            "--across: one --batch-ms per run (the database must be empty); using {}",
            batches[0]
        );
    }
    let setup = match across {
        Some(_) => "two instances on PostgreSQL relaying through NATS, agent -> A",
        None => "one instance on SQLite",
    };
    println!(
        "live latency, board pty write -> live WebSocket client, {seconds:.0} s of elbow flexion at 100 Hz per row (ms); {setup}"
    );
    println!(
        "{:>9} {:>7} {:>7} {:>8} | {:>6} {:>6} {:>6} {:>6} | {:>12} {:>12} {:>12}",
        "viewer",
        "batch_ms",
        "samples",
        "batches",
        "p50",
        "p95",
        "p99",
        "max",
        "to_agent p50",
        "batching p50",
        "after p50"
    );
    for (i, &b) in batches.iter().enumerate() {
        for (label, f) in measure(b, seconds, 21 + i as u64, across.as_deref()) {
            println!(
                "{:>9} {:>7} {:>7} {:>8} | {:>6.1} {:>6.1} {:>6.1} {:>6.1} | {:>12.1} {:>12.1} {:>12.1}",
                label,
                f.batch_ms,
                f.samples,
                f.batches,
                percentile(&f.total, 0.5),
                percentile(&f.total, 0.95),
                percentile(&f.total, 0.99),
                f.total.last().copied().unwrap_or(f64::NAN),
                percentile(&f.to_agent, 0.5),
                percentile(&f.batching, 0.5),
                percentile(&f.after_flush, 0.5),
            );
            println!(
                "{:>9} {:>7} {:>7} {:>8} | p99 parts: to_agent {:.1}, batching {:.1}, after flush {:.1}",
                "",
                "",
                "",
                "",
                percentile(&f.to_agent, 0.99),
                percentile(&f.batching, 0.99),
                percentile(&f.after_flush, 0.99),
            );
        }
    }
}
