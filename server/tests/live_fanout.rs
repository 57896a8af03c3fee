//! Live fan-out across server instances through NATS (`--nats`, server/src/relay.rs)
//! against a real `nats-server` on a free loopback port.
//!
//! Two instances need one database: the cross-instance tests run only when
//! `TELEARM_TEST_POSTGRES` names a PostgreSQL server (scripts/test.sh's PostgreSQL pass),
//! and say so and pass without it. The one-instance tests run on either backend.
//!
//! The latency table: `TELEARM_TEST_POSTGRES=... cargo test -p telearm-server --test
//! live_fanout latency -- --nocapture`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::nats::{NatsServer, free_port};
use common::*;
use futures_util::{SinkExt, StreamExt};
use telearm_server::Config;
use telearm_server::store::Role;
use telearm_wire::ServerMessage;
use tokio_tungstenite::tungstenite::Message;
use uuid::Uuid;

/// One instance with `--nats url` on a fresh database.
async fn instance(nats: &str) -> TestApp {
    let dir = tempfile::tempdir().unwrap();
    let location = fresh_database(dir.path(), "test.db").await;
    let mut config = Config::new(location);
    config.nats = Some(nats.to_owned());
    TestApp::spawn_with(dir, config).await
}

/// Two instances on one PostgreSQL database, both with `--nats url`; `None` (and a note
/// on stderr) without `TELEARM_TEST_POSTGRES`.
async fn two_instances(test: &str, nats: &str) -> Option<(TestApp, TestApp)> {
    if postgres_server().is_none() {
        eprintln!(
            "{test}: skipped: two instances need one shared database (set TELEARM_TEST_POSTGRES; scripts/test.sh does)"
        );
        return None;
    }
    let a = instance(nats).await;
    let mut config = Config::new(a.server.database.clone());
    config.nats = Some(nats.to_owned());
    let b = TestApp::spawn_with(tempfile::tempdir().unwrap(), config).await;
    Some((a, b))
}

/// The physician "doc" (made on `a`), logged in on `addr`.
async fn login(addr: SocketAddr) -> Client {
    let mut c = Client::new(addr);
    let r = c
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "doc", "password": PASSWORD}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    c
}

async fn live_socket(addr: SocketAddr, doc: &Client, patient: Uuid) -> Ws {
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{addr}/api/v1/patients/{patient}/live"),
    )
    .unwrap();
    req.headers_mut()
        .insert("cookie", doc.cookie.clone().unwrap().parse().unwrap());
    tokio_tungstenite::connect_async(req).await.unwrap().0
}

/// The next live message within `limit`, or `None`.
async fn next_json(ws: &mut Ws, limit: Duration) -> Option<serde_json::Value> {
    let deadline = tokio::time::Instant::now() + limit;
    loop {
        match tokio::time::timeout_at(deadline, ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => return Some(serde_json::from_str(&t).unwrap()),
            Ok(Some(Ok(Message::Close(f)))) => panic!("live socket closed: {f:?}"),
            Ok(Some(Ok(_))) => continue,
            Ok(Some(Err(e))) => panic!("live socket: {e}"),
            Ok(None) => panic!("live socket ended"),
            Err(_) => return None,
        }
    }
}

async fn health(addr: SocketAddr) -> serde_json::Value {
    let r = Client::new(addr).get("/healthz").await;
    assert_eq!(r.status, 200, "{}", r.body);
    r.json()
}

/// Waits until `addr`'s relay knows that another instance watches a patient.
async fn until_watched_elsewhere(addr: SocketAddr) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while health(addr).await["relay"]["watched_elsewhere"] != 1 {
        assert!(
            Instant::now() < deadline,
            "no instance's interest reached {addr}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A plain NATS subscriber on every live subject, counting what the instances publish.
async fn spy(nats: &NatsServer) -> async_nats::Subscriber {
    let client = async_nats::connect(nats.url()).await.unwrap();
    let sub = client.subscribe("telearm.live.>").await.unwrap();
    client.flush().await.unwrap();
    sub
}

/// Messages the spy got so far (without waiting for more).
async fn drain(sub: &mut async_nats::Subscriber) -> Vec<serde_json::Value> {
    let mut out = Vec::new();
    while let Ok(Some(m)) = tokio::time::timeout(Duration::from_millis(50), sub.next()).await {
        out.push(serde_json::from_slice(&m.payload).unwrap());
    }
    out
}

/// Reads a viewer's messages until `session_ended`: their types and the samples' seqs.
async fn read_session(mut ws: Ws) -> (Vec<String>, Vec<u64>) {
    let mut types = Vec::new();
    let mut seqs = Vec::new();
    loop {
        let m = next_json(&mut ws, Duration::from_secs(20))
            .await
            .expect("the live stream stalled");
        let t = m["type"].as_str().unwrap().to_owned();
        if t == "samples" {
            seqs.push(m["seq"].as_u64().unwrap());
        }
        types.push(t.clone());
        if t == "session_ended" {
            return (types, seqs);
        }
    }
}

struct Setup {
    doc_a: Client,
    patient: Uuid,
    token: String,
}

async fn setup(a: &TestApp) -> Setup {
    let mut doc_a = a.user("doc", Role::Physician).await;
    let patient = doc_a.create_patient("Ana").await;
    let (_, token) = doc_a.pair(patient).await;
    Setup {
        doc_a,
        patient,
        token,
    }
}

/// Streams `n` batches of 10 samples, each acknowledged before the next, then ends.
async fn upload(addr: SocketAddr, token: &str, n: u64) -> Uuid {
    let sid = Uuid::new_v4();
    let mut ws = agent(addr, token).await;
    send(&mut ws, &start(sid, 0)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    let samples = elbow_stream(n as usize * 10, 90.0);
    for (seq, c) in samples.chunks(10).enumerate() {
        send(&mut ws, &batch(sid, seq as u64, c)).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::BatchAck {
                duplicate: false,
                ..
            })
        ));
    }
    send(&mut ws, &end(sid, Some(n - 1))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    sid
}

#[tokio::test]
async fn one_instance_with_nats_delivers_locally_once_and_publishes_nothing() {
    let nats = NatsServer::start();
    let a = instance(&nats.url()).await;
    let s = setup(&a).await;
    let mut spy = spy(&nats).await;
    let h = health(a.addr()).await;
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut h = h;
    while h["relay"]["state"] != "connected" {
        assert!(Instant::now() < deadline, "{h}");
        tokio::time::sleep(Duration::from_millis(20)).await;
        h = health(a.addr()).await;
    }
    assert_eq!(h["status"], "ok");
    let viewer = live_socket(a.addr(), &s.doc_a, s.patient).await;
    let reader = tokio::spawn(read_session(viewer));
    upload(a.addr(), &s.token, 50).await;
    let (types, seqs) = reader.await.unwrap();
    assert_eq!(types.first().map(String::as_str), Some("session_started"));
    assert_eq!(seqs, (0..50).collect::<Vec<_>>(), "{types:?}");
    assert!(!types.iter().any(|t| t == "skipped" || t == "relay"));
    // Nobody watches elsewhere: nothing went to NATS (the local viewer needs no round trip).
    assert_eq!(drain(&mut spy).await.len(), 0);
    let h = health(a.addr()).await;
    assert_eq!(h["relay"]["published"], 0, "{h}");
    assert_eq!(h["relay"]["watched_elsewhere"], 0, "{h}");
}

#[tokio::test]
async fn server_starts_without_nats_and_tells_viewers_when_it_comes() {
    // Nothing listens on the port yet: the server still starts and ingests.
    let port = free_port();
    let url = format!("nats://127.0.0.1:{port}");
    let a = instance(&url).await;
    let s = setup(&a).await;
    let h = health(a.addr()).await;
    assert_eq!(h["status"], "ok");
    assert_eq!(h["relay"]["state"], "connecting", "{h}");
    let mut viewer = live_socket(a.addr(), &s.doc_a, s.patient).await;
    let m = next_json(&mut viewer, Duration::from_secs(5))
        .await
        .unwrap();
    assert_eq!(
        m,
        serde_json::json!({"type": "relay", "state": "reconnecting"})
    );
    upload(a.addr(), &s.token, 5).await;
    let mut seqs = Vec::new();
    loop {
        let m = next_json(&mut viewer, Duration::from_secs(10))
            .await
            .unwrap();
        match m["type"].as_str().unwrap() {
            "samples" => seqs.push(m["seq"].as_u64().unwrap()),
            "session_ended" => break,
            _ => {}
        }
    }
    assert_eq!(seqs, (0..5).collect::<Vec<_>>());
    let _nats = NatsServer::start_on(port);
    let m = next_json(&mut viewer, Duration::from_secs(10))
        .await
        .unwrap();
    assert_eq!(
        m,
        serde_json::json!({"type": "relay", "state": "connected"})
    );
    assert_eq!(health(a.addr()).await["relay"]["state"], "connected");
}

#[tokio::test]
async fn agent_on_a_viewers_on_b_and_a_get_every_message_once_in_order() {
    let nats = NatsServer::start();
    let Some((a, b)) = two_instances("cross_instance_fanout", &nats.url()).await else {
        return;
    };
    let s = setup(&a).await;
    let doc_b = login(b.addr()).await;
    let mut spy = spy(&nats).await;
    let on_b = live_socket(b.addr(), &doc_b, s.patient).await;
    let on_a = live_socket(a.addr(), &s.doc_a, s.patient).await;
    until_watched_elsewhere(a.addr()).await;
    let read_b = tokio::spawn(read_session(on_b));
    let read_a = tokio::spawn(read_session(on_a));
    upload(a.addr(), &s.token, 200).await;
    for (name, reader) in [("B", read_b), ("A", read_a)] {
        let (types, seqs) = reader.await.unwrap();
        assert_eq!(
            types.first().map(String::as_str),
            Some("session_started"),
            "viewer on {name}: {types:?}"
        );
        assert_eq!(
            seqs,
            (0..200).collect::<Vec<_>>(),
            "viewer on {name}: every batch once, in order"
        );
        assert_eq!(types.len(), 202, "viewer on {name}: {types:?}");
    }
    // Each message went to NATS once (for B); A's own viewer got it in process.
    let published = drain(&mut spy).await;
    assert_eq!(published.len(), 202);
    assert_eq!(health(b.addr()).await["relay"]["published"], 0);
}

#[tokio::test]
async fn nothing_is_published_until_someone_watches() {
    let nats = NatsServer::start();
    let Some((a, b)) = two_instances("publish_only_while_watched", &nats.url()).await else {
        return;
    };
    let s = setup(&a).await;
    let doc_b = login(b.addr()).await;
    let mut spy = spy(&nats).await;
    // Both instances are connected (B's announcements would reach A).
    for app in [&a, &b] {
        let deadline = Instant::now() + Duration::from_secs(10);
        while health(app.addr()).await["relay"]["state"] != "connected" {
            assert!(Instant::now() < deadline);
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // An agent uploading to A every 20 ms, nobody watching anywhere.
    let sid = Uuid::new_v4();
    let mut ws = agent(a.addr(), &s.token).await;
    send(&mut ws, &start(sid, 0)).await;
    recv(&mut ws).await.unwrap();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let stop2 = stop.clone();
    let uploader = tokio::spawn(async move {
        let samples = elbow_stream(10_000, 90.0);
        let mut seq = 0u64;
        while !stop2.load(std::sync::atomic::Ordering::Relaxed) {
            let i = seq as usize % 1000;
            send(&mut ws, &batch(sid, seq, &samples[i * 10..i * 10 + 10])).await;
            assert!(matches!(
                recv(&mut ws).await,
                Ok(ServerMessage::BatchAck { .. })
            ));
            seq += 1;
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        seq
    });
    tokio::time::sleep(Duration::from_millis(1500)).await;
    assert_eq!(
        drain(&mut spy).await.len(),
        0,
        "A published while nobody watched"
    );
    assert_eq!(health(a.addr()).await["relay"]["published"], 0);

    // A viewer joins on B: live samples from A start flowing within the bound.
    let joined = Instant::now();
    let mut viewer = live_socket(b.addr(), &doc_b, s.patient).await;
    let first_live = loop {
        let m = next_json(&mut viewer, Duration::from_secs(5))
            .await
            .expect("no live samples on B within 5 s of joining");
        if m["type"] == "samples" && !m["seq"].is_null() {
            break joined.elapsed();
        }
    };
    eprintln!("viewer on B joined: first live samples from A after {first_live:?}");
    assert!(
        first_live < Duration::from_secs(2),
        "first live samples after {first_live:?}"
    );
    assert!(!drain(&mut spy).await.is_empty());
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    uploader.await.unwrap();
}

#[tokio::test]
async fn nats_down_ingestion_goes_on_and_the_stream_resumes() {
    let mut nats = NatsServer::start();
    let port = nats.port;
    let Some((a, b)) = two_instances("nats_down", &nats.url()).await else {
        return;
    };
    let s = setup(&a).await;
    let doc_b = login(b.addr()).await;
    let mut viewer = live_socket(b.addr(), &doc_b, s.patient).await;
    until_watched_elsewhere(a.addr()).await;

    // The agent uploads to A every 10 ms throughout, each batch acknowledged.
    const BATCHES: u64 = 600;
    let sid = Uuid::new_v4();
    let token = s.token.clone();
    let addr = a.addr();
    let acked = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let acked2 = acked.clone();
    let uploader = tokio::spawn(async move {
        let mut ws = agent(addr, &token).await;
        send(&mut ws, &start(sid, 0)).await;
        recv(&mut ws).await.unwrap();
        let samples = elbow_stream(BATCHES as usize * 10, 90.0);
        for (seq, c) in samples.chunks(10).enumerate() {
            send(&mut ws, &batch(sid, seq as u64, c)).await;
            let m = recv(&mut ws).await;
            assert!(
                matches!(
                    m,
                    Ok(ServerMessage::BatchAck {
                        duplicate: false,
                        ..
                    })
                ),
                "{m:?}"
            );
            acked2.store(seq as u64 + 1, std::sync::atomic::Ordering::Relaxed);
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        send(&mut ws, &end(sid, Some(BATCHES - 1))).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionEnded { .. })
        ));
    });

    // Samples arrive on B; then NATS dies.
    let mut last_seq = None;
    while last_seq.is_none_or(|s| s < 20) {
        let m = next_json(&mut viewer, Duration::from_secs(10))
            .await
            .unwrap();
        if m["type"] == "samples" {
            last_seq = m["seq"].as_u64();
        }
    }
    nats.stop();
    let killed_at_ack = acked.load(std::sync::atomic::Ordering::Relaxed);
    let t_kill = Instant::now();
    loop {
        let m = next_json(&mut viewer, Duration::from_secs(10))
            .await
            .expect("no relay reconnecting message within 10 s");
        if m["type"] == "relay" {
            assert_eq!(m["state"], "reconnecting");
            break;
        }
    }
    eprintln!(
        "relay reconnecting on B {:?} after NATS died",
        t_kill.elapsed()
    );
    assert_eq!(health(a.addr()).await["status"], "ok");
    // Ingestion goes on without NATS.
    tokio::time::sleep(Duration::from_millis(1500)).await;
    let during = acked.load(std::sync::atomic::Ordering::Relaxed);
    assert!(
        during > killed_at_ack + 20,
        "acknowledgements stalled without NATS: {killed_at_ack} -> {during}"
    );

    // NATS is back on the same port: "connected", then live samples, on the same socket.
    let _nats = NatsServer::start_on(port);
    let t_back = Instant::now();
    loop {
        let m = next_json(&mut viewer, Duration::from_secs(10))
            .await
            .expect("no relay connected message within 10 s");
        if m["type"] == "relay" {
            assert_eq!(m["state"], "connected");
            break;
        }
    }
    let connected_after = t_back.elapsed();
    let resumed_from = loop {
        let m = next_json(&mut viewer, Duration::from_secs(10))
            .await
            .expect("live samples did not resume within 10 s");
        if m["type"] == "samples" && m["seq"].as_u64().unwrap() > during {
            break m["seq"].as_u64().unwrap();
        }
    };
    eprintln!(
        "NATS back: relay connected on B after {connected_after:?}, live samples (seq {resumed_from}) after {:?}",
        t_back.elapsed()
    );
    uploader.await.unwrap();
    // Every batch was stored (the session ended complete), whatever NATS did.
    let stored = a.server.db.samples(sid).await.unwrap();
    assert_eq!(stored.len(), BATCHES as usize * 10);
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i]
}

#[tokio::test]
async fn latency_across_instances() {
    let nats = NatsServer::start();
    let Some((a, b)) = two_instances("latency_across_instances", &nats.url()).await else {
        return;
    };
    let s = setup(&a).await;
    let doc_b = login(b.addr()).await;
    let on_b = live_socket(b.addr(), &doc_b, s.patient).await;
    let on_a = live_socket(a.addr(), &s.doc_a, s.patient).await;
    until_watched_elsewhere(a.addr()).await;
    let spy_client = async_nats::connect(nats.url()).await.unwrap();
    let mut spy = spy_client
        .subscribe(format!("telearm.live.{}", s.patient))
        .await
        .unwrap();
    spy_client.flush().await.unwrap();

    const N: usize = 1000;
    let t0 = Instant::now();
    let ms = move || t0.elapsed().as_secs_f64() * 1000.0;
    let sent = Arc::new(Mutex::new(vec![f64::NAN; N]));
    let acked = Arc::new(Mutex::new(vec![f64::NAN; N]));

    fn samples_seq(text: &str) -> Option<usize> {
        let v: serde_json::Value = serde_json::from_str(text).ok()?;
        (v["type"] == "samples")
            .then(|| v["seq"].as_u64())
            .flatten()
            .map(|s| s as usize)
    }
    async fn collect(mut ws: Ws, ms: impl Fn() -> f64) -> Vec<f64> {
        let mut at = vec![f64::NAN; N];
        let mut n = 0;
        while n < N {
            match tokio::time::timeout(Duration::from_secs(20), ws.next()).await {
                Ok(Some(Ok(Message::Text(t)))) => {
                    if let Some(seq) = samples_seq(&t) {
                        at[seq] = ms();
                        n += 1;
                    }
                }
                Ok(Some(Ok(_))) => {}
                other => panic!("live socket: {other:?} after {n} batches"),
            }
        }
        at
    }
    let got_b = tokio::spawn(collect(on_b, ms));
    let got_a = tokio::spawn(collect(on_a, ms));
    let got_spy = tokio::spawn(async move {
        let mut at = vec![f64::NAN; N];
        let mut n = 0;
        while n < N {
            let m = tokio::time::timeout(Duration::from_secs(20), spy.next())
                .await
                .unwrap()
                .unwrap();
            if let Some(seq) = std::str::from_utf8(&m.payload).ok().and_then(samples_seq) {
                at[seq] = ms();
                n += 1;
            }
        }
        at
    });

    // The agent: 2 samples (20 ms at 100 Hz) every 20 ms, acks read on their own task.
    let sid = Uuid::new_v4();
    let ws = agent(a.addr(), &s.token).await;
    let (mut sink, mut stream) = ws.split();
    sink.send(Message::Text(start(sid, 0).to_json().into()))
        .await
        .unwrap();
    let acked2 = acked.clone();
    let acks = tokio::spawn(async move {
        let mut n = 0;
        while n < N {
            let m = tokio::time::timeout(Duration::from_secs(20), stream.next())
                .await
                .unwrap()
                .unwrap()
                .unwrap();
            if let Message::Text(t) = m
                && let Ok(ServerMessage::BatchAck { seq, .. }) = ServerMessage::parse(t.as_str())
            {
                acked2.lock().unwrap()[seq as usize] = ms();
                n += 1;
            }
        }
    });
    let samples = elbow_stream(N * 2, 90.0);
    let mut tick = tokio::time::interval(Duration::from_millis(20));
    for (seq, c) in samples.chunks(2).enumerate() {
        tick.tick().await;
        let text = batch(sid, seq as u64, c).to_json();
        sent.lock().unwrap()[seq] = ms();
        sink.send(Message::Text(text.into())).await.unwrap();
    }
    acks.await.unwrap();
    let (at_b, at_a, at_spy) = (
        got_b.await.unwrap(),
        got_a.await.unwrap(),
        got_spy.await.unwrap(),
    );
    let sent = sent.lock().unwrap().clone();
    let acked = acked.lock().unwrap().clone();

    let rows: [(&str, Vec<f64>); 5] = [
        (
            "agent send -> ack from A",
            (0..N).map(|i| acked[i] - sent[i]).collect(),
        ),
        (
            "agent send -> live viewer on A (in process)",
            (0..N).map(|i| at_a[i] - sent[i]).collect(),
        ),
        (
            "agent send -> NATS subscriber (A published)",
            (0..N).map(|i| at_spy[i] - sent[i]).collect(),
        ),
        (
            "agent send -> live viewer on B (through NATS)",
            (0..N).map(|i| at_b[i] - sent[i]).collect(),
        ),
        (
            "viewer on B - viewer on A (the relay's cost)",
            (0..N).map(|i| at_b[i] - at_a[i]).collect(),
        ),
    ];
    println!("\ncross-instance live latency, {N} batches of 2 samples every 20 ms (ms)");
    println!(
        "| {:<46} | {:>7} | {:>7} | {:>7} | {:>7} |",
        "path", "p50", "p95", "p99", "max"
    );
    println!("|{:-<48}|{:->9}|{:->9}|{:->9}|{:->9}|", "", "", "", "", "");
    let mut p99_b = 0.0;
    for (name, mut v) in rows {
        assert!(v.iter().all(|x| x.is_finite()), "{name}: missing batches");
        v.sort_by(f64::total_cmp);
        let p99 = percentile(&v, 0.99);
        if name.starts_with("agent send -> live viewer on B") {
            p99_b = p99;
        }
        println!(
            "| {:<46} | {:>7.2} | {:>7.2} | {:>7.2} | {:>7.2} |",
            name,
            percentile(&v, 0.5),
            percentile(&v, 0.95),
            p99,
            v[v.len() - 1]
        );
    }
    // A sanity bound only (machines differ); the measured numbers are in docs/server.md.
    assert!(p99_b < 500.0, "p99 {p99_b} ms to the viewer on B");
}
