//! Failover, end to end (issue 17): two `telearm-server` processes on one PostgreSQL behind a
//! real HAProxy (Debian's, WebSocket-aware, health-checked on `/healthz`), 100 agents
//! uploading through it at 100 Hz; one instance is killed with SIGKILL half-way. Every
//! agent reconnects through the balancer within 5 s, resends what it had not seen
//! acknowledged, and at the end the database holds exactly what each agent sent: count and
//! checksum against the agent's own record (nothing acknowledged lost, nothing stored
//! twice). A physician watches one of the patients live through the balancer the whole
//! time, the instances relaying through a real `nats-server`; the instance killed is the one
//! holding the physician's socket, and the view reconnects as the web app's does
//! (web/src/live-connection.js) and must show the stream again within 5 s, to its end.
//! Runs in the PostgreSQL pass of scripts/test.sh; says it is skipped otherwise.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use common::nats::{NatsServer, free_port};
use common::*;
use futures_util::{SinkExt, StreamExt};
use telearm_server::store::{Db, Location, Role};
use telearm_wire::{AgentMessage, Sample, ServerMessage};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest as _;
use uuid::Uuid;

const AGENTS: usize = 100;
/// Batches per agent: 100 ms each, so 8 s of 100 Hz.
const BATCHES: u64 = 80;
const KILL_AFTER: Duration = Duration::from_secs(3);

/// HAProxy as a child process (foreground), killed when dropped.
struct Haproxy(std::process::Child);

impl Drop for Haproxy {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The example configuration of deploy/haproxy.cfg with this test's ports.
fn start_haproxy(dir: &std::path::Path, port: u16, servers: &[SocketAddr]) -> Haproxy {
    let example = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/haproxy.cfg"),
    )
    .unwrap();
    let backends: Vec<String> = servers
        .iter()
        .enumerate()
        .map(|(i, a)| format!("    server telearm{} {a} check", i + 1))
        .collect();
    let mut cfg = String::new();
    for line in example.lines() {
        if line.trim_start().starts_with("bind ") {
            cfg.push_str(&format!("    bind 127.0.0.1:{port}\n"));
        } else if line.trim_start().starts_with("server ") {
            continue;
        } else if line.trim_start().starts_with("# the instances") {
            cfg.push_str(line);
            cfg.push('\n');
            for b in &backends {
                cfg.push_str(b);
                cfg.push('\n');
            }
        } else {
            cfg.push_str(line);
            cfg.push('\n');
        }
    }
    let path = dir.join("haproxy.cfg");
    std::fs::write(&path, cfg).unwrap();
    let child = std::process::Command::new("haproxy")
        .arg("-db")
        .arg("-f")
        .arg(&path)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("haproxy (Debian package haproxy, scripts/setup.sh): {e}"));
    Haproxy(child)
}

/// What one agent saw.
#[derive(Debug, Default)]
struct Record {
    sid: Uuid,
    acked: u64,
    duplicates: u64,
    reconnects: u32,
    /// Longest time from a failure to the session being started again.
    worst_outage: Duration,
    ack_ms: Vec<f64>,
}

async fn next_server_message(ws: &mut Ws, within: Duration) -> Option<ServerMessage> {
    loop {
        match tokio::time::timeout(within, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return ServerMessage::parse(t.as_str()).ok(),
            Ok(Some(Ok(Message::Close(_)))) | Ok(Some(Err(_))) | Ok(None) | Err(_) => {
                return None;
            }
            Ok(Some(Ok(_))) => continue,
        }
    }
}

/// Connects through the balancer, says hello and (re)starts the session; retries until it
/// works or `deadline`.
async fn connect(lb: SocketAddr, token: &str, sid: Uuid, deadline: Instant) -> Ws {
    loop {
        assert!(
            Instant::now() < deadline,
            "agent could not reconnect in time"
        );
        if let Ok(mut ws) = connect_agent(lb, token).await {
            let ok = ws
                .send(Message::Text(hello().to_json().into()))
                .await
                .is_ok()
                && matches!(
                    next_server_message(&mut ws, Duration::from_secs(2)).await,
                    Some(ServerMessage::Welcome { .. })
                )
                && ws
                    .send(Message::Text(
                        start(sid, 1_797_120_000_000).to_json().into(),
                    ))
                    .await
                    .is_ok()
                && matches!(
                    next_server_message(&mut ws, Duration::from_secs(2)).await,
                    Some(ServerMessage::SessionStarted { .. })
                );
            if ok {
                return ws;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// One agent: a batch every 100 ms, one in flight; on any failure it reconnects and resends
/// the batch it had not seen acknowledged; then it ends the session.
async fn run_agent(lb: SocketAddr, token: String, stream: Vec<Sample>, t0: Instant) -> Record {
    let sid = Uuid::new_v4();
    let deadline = t0 + Duration::from_secs(120);
    let mut rec = Record {
        sid,
        ..Record::default()
    };
    let mut ws = connect(lb, &token, sid, deadline).await;
    for seq in 0..BATCHES {
        let due = t0 + Duration::from_millis(seq * 100);
        tokio::time::sleep_until(due.into()).await;
        let from = seq as usize * 10;
        let msg = AgentMessage::Batch(telearm_wire::Batch {
            session_id: sid,
            seq,
            samples: stream[from..from + 10].to_vec(),
        })
        .to_json();
        let mut failed_at: Option<Instant> = None;
        loop {
            let sent = Instant::now();
            let acked = ws.send(Message::Text(msg.clone().into())).await.is_ok()
                && match next_server_message(&mut ws, Duration::from_secs(3)).await {
                    Some(ServerMessage::BatchAck {
                        seq: s, duplicate, ..
                    }) if s == seq => {
                        rec.duplicates += u64::from(duplicate);
                        true
                    }
                    _ => false,
                };
            if acked {
                rec.acked += 1;
                rec.ack_ms.push(sent.elapsed().as_secs_f64() * 1e3);
                if let Some(at) = failed_at {
                    rec.worst_outage = rec.worst_outage.max(at.elapsed());
                }
                break;
            }
            let at = *failed_at.get_or_insert_with(Instant::now);
            rec.reconnects += 1;
            ws = connect(lb, &token, sid, deadline).await;
            rec.worst_outage = rec.worst_outage.max(at.elapsed());
        }
    }
    loop {
        let ended = ws
            .send(Message::Text(end(sid, Some(BATCHES - 1)).to_json().into()))
            .await
            .is_ok()
            && matches!(
                next_server_message(&mut ws, Duration::from_secs(3)).await,
                Some(ServerMessage::SessionEnded { .. })
            );
        if ended {
            break;
        }
        ws = connect(lb, &token, sid, deadline).await;
    }
    rec
}

/// What the physician's live view saw.
#[derive(Debug, Default)]
struct View {
    /// Arrival and seq of every `samples` message.
    samples: Vec<(Instant, u64)>,
    /// When a live socket was lost.
    losses: Vec<Instant>,
    ended: bool,
}

/// Reconnect delay after the n-th failed attempt, as web/src/live-connection.js
/// `backoffMs`: 0.5 s doubling, capped at 5 s.
fn backoff(attempt: u32) -> Duration {
    Duration::from_millis((500u64 << attempt.min(4)).min(5000))
}

/// A physician's live view of `patient` through the balancer, reconnecting by itself the
/// way the web app's live connection does, until the session ends or `until`.
async fn watch(lb: SocketAddr, cookie: String, patient: Uuid, until: Instant) -> View {
    let mut view = View::default();
    let mut attempt = 0;
    while Instant::now() < until {
        let mut req = format!("ws://{lb}/api/v1/patients/{patient}/live")
            .into_client_request()
            .unwrap();
        req.headers_mut().insert("cookie", cookie.parse().unwrap());
        let connected = tokio::time::timeout(
            Duration::from_secs(2),
            tokio_tungstenite::connect_async(req),
        )
        .await;
        if let Ok(Ok((mut ws, _))) = connected {
            attempt = 0;
            loop {
                match tokio::time::timeout_at(until.into(), ws.next()).await {
                    Ok(Some(Ok(Message::Text(t)))) => {
                        let m: serde_json::Value = serde_json::from_str(&t).unwrap();
                        match m["type"].as_str() {
                            Some("samples") => view
                                .samples
                                .push((Instant::now(), m["seq"].as_u64().unwrap())),
                            Some("session_ended") => {
                                view.ended = true;
                                return view;
                            }
                            _ => {}
                        }
                    }
                    Ok(Some(Ok(Message::Close(_)) | Err(_)) | None) => {
                        view.losses.push(Instant::now());
                        break;
                    }
                    Ok(Some(Ok(_))) => {}
                    Err(_) => return view,
                }
            }
        }
        tokio::time::sleep(backoff(attempt)).await;
        attempt += 1;
    }
    view
}

/// The instance whose relay has the physician's socket (`watched_here`), waiting for it.
async fn watching_instance(instances: &[SocketAddr]) -> usize {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        for (i, addr) in instances.iter().enumerate() {
            let h = Client::new(*addr).get("/healthz").await;
            if h.status == 200 && h.json()["relay"]["watched_here"] == 1 {
                return i;
            }
        }
        assert!(
            Instant::now() < deadline,
            "neither instance reports the live viewer"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killing_an_instance_under_load_loses_nothing_and_stores_nothing_twice() {
    if postgres_server().is_none() {
        eprintln!("failover: needs PostgreSQL (TELEARM_TEST_POSTGRES); skipped on SQLite");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let location = fresh_database(dir.path(), "unused").await;
    let Location::Postgres(url) = &location else {
        unreachable!()
    };
    // Accounts and devices through one instance started in-process.
    let setup = TestApp::spawn_with(
        tempfile::tempdir().unwrap(),
        telearm_server::Config::new(location.clone()),
    )
    .await;
    let mut doc = setup.user("doc", Role::Physician).await;
    let mut tokens = Vec::new();
    let mut watched = None;
    for k in 0..AGENTS {
        let patient = doc.create_patient(&format!("P{k}")).await;
        watched.get_or_insert(patient);
        tokens.push(doc.pair(patient).await.1);
    }
    let cookie = doc.cookie.clone().unwrap();
    setup.server.shutdown().await.unwrap();

    let nats = NatsServer::start();
    let db_arg = std::path::PathBuf::from(url);
    let nats_url = nats.url();
    let mut instances = [
        start_server_with(&db_arg, 0, &["--nats", &nats_url]),
        start_server_with(&db_arg, 0, &["--nats", &nats_url]),
    ];
    let (addr_a, addr_b) = (instances[0].1, instances[1].1);
    let lb_port = free_port();
    let _lb = start_haproxy(dir.path(), lb_port, &[addr_a, addr_b]);
    let lb = SocketAddr::from(([127, 0, 0, 1], lb_port));
    // Until the balancer answers (its health checks mark the instances up).
    let t = Instant::now();
    loop {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "haproxy did not come up"
        );
        if let Ok(s) = tokio::net::TcpStream::connect(lb).await {
            drop(s);
            if Client::new(lb).get("/healthz").await.status == 200 {
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    // The physician watches the first patient; the instance with that socket is killed.
    let viewer = tokio::spawn(watch(
        lb,
        cookie,
        watched.unwrap(),
        Instant::now() + Duration::from_secs(60),
    ));
    let victim = watching_instance(&[addr_a, addr_b]).await;

    let stream = elbow_stream(BATCHES as usize * 10, 90.0);
    let t0 = Instant::now() + Duration::from_millis(500);
    let agents: Vec<_> = tokens
        .iter()
        .map(|token| tokio::spawn(run_agent(lb, token.clone(), stream.clone(), t0)))
        .collect();
    tokio::time::sleep_until((t0 + KILL_AFTER).into()).await;
    instances[victim].0.kill().unwrap();
    let killed_at = Instant::now();
    let mut records = Vec::new();
    for h in agents {
        records.push(h.await.unwrap());
    }
    eprintln!(
        "all agents done {:.1} s after the kill",
        killed_at.elapsed().as_secs_f64()
    );

    let moved = records.iter().filter(|r| r.reconnects > 0).count();
    let worst = records
        .iter()
        .map(|r| r.worst_outage)
        .max()
        .unwrap_or_default();
    let duplicates: u64 = records.iter().map(|r| r.duplicates).sum();
    let mut acks: Vec<f64> = records.iter().flat_map(|r| r.ack_ms.clone()).collect();
    acks.sort_by(f64::total_cmp);
    let p99 = acks[(acks.len() * 99 / 100).min(acks.len() - 1)];
    eprintln!(
        "{AGENTS} agents, {} batches acknowledged, {moved} moved to the other instance, worst outage {:.2} s, {duplicates} resends acknowledged as duplicates, ack p50 {:.1} ms p99 {p99:.1} ms (through HAProxy, the kill included)",
        acks.len(),
        worst.as_secs_f64(),
        acks[acks.len() / 2],
    );
    assert!(moved > 0, "no agent was on the killed instance");
    assert!(worst <= Duration::from_secs(5), "worst outage {worst:?}");
    assert!(records.iter().all(|r| r.acked == BATCHES));

    // The live view: lost with its instance, back by itself through the balancer and the
    // relay, to the session's end.
    let view = viewer.await.unwrap();
    let before = view.samples.iter().filter(|(t, _)| *t < killed_at).count();
    let resumed = view
        .samples
        .iter()
        .find(|(t, _)| *t > killed_at)
        .map(|(t, _)| *t - killed_at);
    let seqs: std::collections::BTreeSet<u64> = view.samples.iter().map(|(_, s)| *s).collect();
    eprintln!(
        "live view: {} sample messages ({before} before the kill), socket lost {} time(s), samples again {:.2} s after the kill, {} of {BATCHES} batches shown (not shown: {:?}), session end shown: {}",
        view.samples.len(),
        view.losses.len(),
        resumed.map_or(f64::NAN, |d| d.as_secs_f64()),
        seqs.len(),
        (0..BATCHES)
            .filter(|s| !seqs.contains(s))
            .collect::<Vec<_>>(),
        view.ended,
    );
    assert!(before > 0, "the live view showed nothing before the kill");
    assert!(
        view.losses.first().is_some_and(|t| *t >= killed_at),
        "the killed instance held the live view, so its socket must be lost at the kill: {:?}",
        view.losses
    );
    let resumed = resumed.expect("the live view never showed samples again after the kill");
    assert!(
        resumed <= Duration::from_secs(5),
        "the live view resumed {resumed:?} after the kill"
    );
    assert!(view.ended, "the live view did not show the session's end");
    assert_eq!(
        seqs.last(),
        Some(&(BATCHES - 1)),
        "the live view did not reach the last batch"
    );

    // What each agent sent, against what is stored: count and checksum.
    let db = Db::open(location).await.unwrap();
    let sent = stored_checksum(&stream);
    for r in &records {
        let stored = db.samples(r.sid).await.unwrap();
        assert_eq!(stored.len(), stream.len(), "session {}", r.sid);
        assert_eq!(stored_checksum(&stored), sent, "session {}", r.sid);
    }
    db.close().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_postgresql_restart_holds_ingestion_up_and_loses_nothing() {
    let Some(cluster) = std::env::var_os("TELEARM_TEST_PG_DIR") else {
        eprintln!(
            "postgres restart: needs the test cluster's folder (TELEARM_TEST_PG_DIR, set by scripts/test.sh); skipped"
        );
        return;
    };
    if postgres_server().is_none() {
        eprintln!("postgres restart: needs TELEARM_TEST_POSTGRES; skipped");
        return;
    }
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let mut tokens = Vec::new();
    for k in 0..10 {
        let patient = doc.create_patient(&format!("P{k}")).await;
        tokens.push(doc.pair(patient).await.1);
    }
    let stream = elbow_stream(BATCHES as usize * 10, 90.0);
    let t0 = Instant::now() + Duration::from_millis(300);
    let agents: Vec<_> = tokens
        .iter()
        .map(|token| tokio::spawn(run_agent(app.addr(), token.clone(), stream.clone(), t0)))
        .collect();
    tokio::time::sleep_until((t0 + KILL_AFTER).into()).await;
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scripts/pg-cluster.sh");
    let restart_began = Instant::now();
    let restart = tokio::task::spawn_blocking(move || {
        std::process::Command::new("bash")
            .arg(script)
            .arg("restart")
            .arg(cluster)
            .status()
    })
    .await
    .unwrap()
    .unwrap();
    assert!(restart.success(), "pg-cluster.sh restart failed");
    let restart_s = restart_began.elapsed().as_secs_f64();
    let mut records = Vec::new();
    for h in agents {
        records.push(h.await.unwrap());
    }
    let worst = records
        .iter()
        .map(|r| r.worst_outage)
        .max()
        .unwrap_or_default();
    let reconnects: u32 = records.iter().map(|r| r.reconnects).sum();
    let slowest_ack = records
        .iter()
        .flat_map(|r| r.ack_ms.iter().copied())
        .fold(0.0, f64::max);
    eprintln!(
        "postgres restart: took {restart_s:.2} s; {} agents, {reconnects} reconnects, worst outage {:.2} s, slowest acknowledgement {slowest_ack:.0} ms (ingestion waited for the database)",
        records.len(),
        worst.as_secs_f64()
    );
    assert!(records.iter().all(|r| r.acked == BATCHES));
    app.server.writer.settle().await.unwrap();
    let sent = stored_checksum(&stream);
    for r in &records {
        let stored = app.server.db.samples(r.sid).await.unwrap();
        assert_eq!(stored.len(), stream.len(), "session {}", r.sid);
        assert_eq!(stored_checksum(&stored), sent, "session {}", r.sid);
    }
    // The server answers again as before.
    assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
}
