//! Fault suite (server side): the server killed during heavy ingestion from many agents,
//! the database full (SQLite `SQLITE_FULL`, as on a full disk), and the database locked
//! by another process. Each case asserts that every acknowledged sample is stored exactly
//! once, that what was refused gets a clear answer, and that resending after recovery
//! completes the sessions with nothing lost or duplicated.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use common::*;
use futures_util::StreamExt;
use telearm_server::Config;
use telearm_server::store::Role;
use telearm_wire::{Sample, ServerMessage};
use uuid::Uuid;

/// Deterministic, poorly compressible samples (so a size limit is reached quickly):
/// angles from an LCG, unit quaternions from normalised LCG vectors.
fn noisy_stream(n: usize, seed: u64) -> Vec<Sample> {
    let mut x = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = move || {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((x >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
    };
    (0..n)
        .map(|i| {
            let angles_deg = std::array::from_fn(|_| next() * 170.0);
            let orientations = std::array::from_fn(|_| {
                let q = [next() + 1.5, next(), next(), next()];
                let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
                q.map(|v| v / norm)
            });
            Sample {
                t_us: i as i64 * 10_000,
                angles_deg,
                orientations,
            }
        })
        .collect()
}

/// FNV-1a over the sample clock: equal iff the same samples, each once, in the same order.
fn checksum(samples: &[Sample]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for s in samples {
        for b in s.t_us.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    h
}

/// The stored stream is the sent one: same count, same clock (checksum), and every value
/// within the storage precision stated in server/src/chunk.rs (angles 0.01 deg steps,
/// quaternion components 1/16384 steps, i.e. about 0.01 deg of rotation).
fn assert_same_stream(stored: &[Sample], sent: &[Sample], what: &str) {
    assert_eq!(stored.len(), sent.len(), "{what}: count");
    assert_eq!(checksum(stored), checksum(sent), "{what}: clock checksum");
    for (a, b) in stored.iter().zip(sent) {
        for (x, y) in a.angles_deg.iter().zip(b.angles_deg) {
            assert!(
                (x - y).abs() <= 0.0051,
                "{what}: angle {x} vs {y} at {}",
                a.t_us
            );
        }
        for (p, q) in a.orientations.iter().zip(b.orientations) {
            // Chord distance on the unit 3-sphere (q and -q are the same rotation):
            // |p - q| = 2 sin(phi / 2) with rotation angle 2 phi. Unlike acos of the dot
            // product it stays accurate for nearly equal f32 quaternions.
            let chord = |sign: f64| {
                p.iter()
                    .zip(q)
                    .map(|(u, v)| (f64::from(*u) - sign * f64::from(v)).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            let d = chord(1.0).min(chord(-1.0));
            let angle_deg = 4.0 * (d / 2.0).min(1.0).asin().to_degrees();
            assert!(
                angle_deg < 0.02,
                "{what}: orientation off by {angle_deg} deg at {}",
                a.t_us
            );
        }
    }
}

/// Streams `batches` of session `sid` without waiting, then collects acknowledgements
/// until the connection ends or all are acknowledged; returns the acknowledged seqs.
async fn stream_until_failure(
    addr: SocketAddr,
    token: &str,
    sid: Uuid,
    batches: &[Vec<Sample>],
    seqs: &[u64],
    acks_seen: Option<&AtomicUsize>,
) -> (BTreeSet<u64>, Vec<String>) {
    let mut acked = BTreeSet::new();
    let mut errors = Vec::new();
    let Ok(mut ws) = connect_agent(addr, token).await else {
        return (acked, vec!["connect failed".into()]);
    };
    // The server may die at any point, even before this agent has said hello: every
    // send here may fail, which ends this agent's attempt.
    for m in [hello(), start(sid, 0)] {
        let text = tokio_tungstenite::tungstenite::Message::Text(m.to_json().into());
        if futures_util::SinkExt::send(&mut ws, text).await.is_err() {
            return (acked, vec!["connection lost before streaming".into()]);
        }
        if recv(&mut ws).await.is_err() {
            return (acked, vec!["connection lost before streaming".into()]);
        }
    }
    for s in seqs {
        if futures_util::SinkExt::send(
            &mut ws,
            tokio_tungstenite::tungstenite::Message::Text(
                batch(sid, *s, &batches[*s as usize]).to_json().into(),
            ),
        )
        .await
        .is_err()
        {
            break;
        }
    }
    while acked.len() < seqs.len() {
        match tokio::time::timeout(Duration::from_secs(30), ws.next()).await {
            Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Text(t)))) => {
                match ServerMessage::parse(t.as_str()) {
                    Ok(ServerMessage::BatchAck { seq, .. }) => {
                        acked.insert(seq);
                        if let Some(n) = acks_seen {
                            n.fetch_add(1, Ordering::SeqCst);
                        }
                    }
                    Ok(other) => errors.push(other.to_json()),
                    Err(e) => errors.push(e.to_string()),
                }
            }
            Ok(Some(Ok(tokio_tungstenite::tungstenite::Message::Close(f)))) => {
                errors.push(format!("close {:?}", f.map(|f| u16::from(f.code))));
                break;
            }
            Ok(Some(Ok(_))) => {}
            Ok(Some(Err(_)) | None) => break,
            Err(_) => panic!("no answer within 30 s"),
        }
    }
    (acked, errors)
}

/// Resends every batch not in `acked` (plus one that is, to check deduplication), ends
/// the session and returns how many acknowledgements said "duplicate".
async fn complete(
    addr: SocketAddr,
    token: &str,
    sid: Uuid,
    batches: &[Vec<Sample>],
    acked: &BTreeSet<u64>,
) -> usize {
    let mut ws = agent(addr, token).await;
    send(&mut ws, &start(sid, 0)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    let mut resend: Vec<u64> = (0..batches.len() as u64)
        .filter(|s| !acked.contains(s))
        .collect();
    resend.extend(acked.iter().next());
    for s in &resend {
        send(&mut ws, &batch(sid, *s, &batches[*s as usize])).await;
    }
    let mut dups = 0;
    for _ in 0..resend.len() {
        match recv(&mut ws).await {
            Ok(ServerMessage::BatchAck { duplicate, .. }) => dups += usize::from(duplicate),
            other => panic!("resend: {other:?}"),
        }
    }
    send(&mut ws, &end(sid, Some(batches.len() as u64 - 1))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    dups
}

#[test]
fn server_killed_during_heavy_ingestion_from_many_agents_loses_nothing_acknowledged() {
    const AGENTS: usize = 16;
    const BATCHES: usize = 150;
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let out = admin(
        &db,
        &["create-user", "--username", "doc"],
        "doc-password-1\n",
    );
    assert!(out.status.success(), "{out:?}");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (mut server, addr) = start_server(&db, 0);
    let port = addr.port();
    // Each agent: its own patient, device and session; 60 batches of 100 samples.
    let agents: Vec<(String, Uuid, Vec<Vec<Sample>>)> = rt.block_on(async {
        let mut c = Client::new(addr);
        let r = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "doc", "password": "doc-password-1"}),
            )
            .await;
        c.csrf = Some(r.json()["csrf_token"].as_str().unwrap().to_owned());
        let mut out = Vec::new();
        for k in 0..AGENTS {
            let patient = c.create_patient(&format!("P{k}")).await;
            let (_, token) = c.pair(patient).await;
            let batches = noisy_stream(BATCHES * 100, k as u64)
                .chunks(100)
                .map(<[Sample]>::to_vec)
                .collect();
            out.push((token, Uuid::new_v4(), batches));
        }
        out
    });
    // All agents stream at once; the server is SIGKILLed while they are mid-stream: once
    // a fifth of all batches is acknowledged (by progress, not by a timer, so a fast or a
    // slow machine both kill in the middle).
    let acks_seen = Arc::new(AtomicUsize::new(0));
    let handles: Vec<_> = agents
        .iter()
        .cloned()
        .map(|(token, sid, batches)| {
            let acks_seen = acks_seen.clone();
            rt.spawn(async move {
                let seqs: Vec<u64> = (0..BATCHES as u64).collect();
                stream_until_failure(addr, &token, sid, &batches, &seqs, Some(&acks_seen)).await
            })
        })
        .collect();
    let deadline = Instant::now() + Duration::from_secs(60);
    while acks_seen.load(Ordering::SeqCst) < AGENTS * BATCHES / 5 {
        assert!(Instant::now() < deadline, "no progress within 60 s");
        std::thread::sleep(Duration::from_millis(1));
    }
    server.kill().unwrap();
    server.wait().unwrap();
    let results: Vec<BTreeSet<u64>> = handles
        .into_iter()
        .map(|h| rt.block_on(h).unwrap().0)
        .collect();
    let acked_total: usize = results.iter().map(BTreeSet::len).sum();
    eprintln!(
        "acknowledged before the kill: {acked_total} of {} batches",
        AGENTS * BATCHES
    );
    assert!(
        acked_total < AGENTS * BATCHES,
        "the kill came too late to test anything"
    );

    let (mut server, addr) = start_server(&db, port);
    rt.block_on(async {
        for ((token, sid, batches), acked) in agents.iter().zip(&results) {
            let dups = complete(addr, token, *sid, batches, acked).await;
            // The resent acknowledged batch is recognised (if there was one); batches
            // committed whose acks the kill swallowed are recognised too.
            assert!(
                dups >= usize::from(!acked.is_empty()),
                "session {sid}: {dups}"
            );
        }
        let mut c = Client::new(addr);
        let r = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "doc", "password": "doc-password-1"}),
            )
            .await;
        assert_eq!(r.status, 200);
        for (_, sid, batches) in &agents {
            let r = c.get(&format!("/api/v1/sessions/{sid}/samples")).await;
            assert_eq!(r.status, 200, "{}", r.body);
            let back: Vec<Sample> = serde_json::from_str(&r.body).unwrap();
            let sent: Vec<Sample> = batches.concat();
            assert_same_stream(&back, &sent, &format!("session {sid}"));
        }
    });
    server.kill().unwrap();
    server.wait().unwrap();
}

#[tokio::test]
async fn a_full_database_refuses_batches_without_acknowledging_and_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let db_path = dir.path().join("t.db");
    let mut config = Config::new(db_path.clone());
    config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    // Room for the schema, the accounts and a few batches only.
    config.max_db_bytes = Some(512 * 1024);
    let server = telearm_server::spawn(config).await.unwrap();
    let app = TestApp {
        server,
        dir: tempfile::tempdir().unwrap(),
    };
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let sid = Uuid::new_v4();
    // 40 batches x 1000 noisy samples: about 3.7 MB raw, far beyond the 512 KiB limit.
    let batches: Vec<Vec<Sample>> = noisy_stream(40_000, 7)
        .chunks(1000)
        .map(<[Sample]>::to_vec)
        .collect();
    let seqs: Vec<u64> = (0..batches.len() as u64).collect();
    let (acked, errors) =
        stream_until_failure(app.addr(), &token, sid, &batches, &seqs, None).await;
    eprintln!(
        "full database: {} of {} batches acknowledged; answers: {errors:?}",
        acked.len(),
        batches.len()
    );
    assert!(acked.len() < batches.len(), "the limit was never reached");
    assert!(
        errors
            .iter()
            .any(|e| e.contains("full") || e.contains("storage")),
        "the refusal must say the storage is full: {errors:?}"
    );
    // Every acknowledged batch is stored. Batches after the refused one may have been
    // committed without their ack being sent (the connection closed first): stored but
    // unacknowledged is harmless (the resend below is recognised), the reverse never.
    let stored = app.server.db.samples(sid).await.unwrap();
    assert!(
        stored.windows(2).all(|w| w[0].t_us < w[1].t_us),
        "a sample is stored twice or out of order"
    );
    let stored_batches: BTreeSet<u64> = stored
        .iter()
        .map(|s| (s.t_us / 10_000 / 1000) as u64)
        .collect();
    assert!(
        acked.is_subset(&stored_batches),
        "acknowledged {acked:?} but stored {stored_batches:?}"
    );
    let want: Vec<Sample> = stored_batches
        .iter()
        .flat_map(|s| batches[*s as usize].clone())
        .collect();
    assert_same_stream(&stored, &want, "stored while full");
    eprintln!("stored while full: batches {stored_batches:?}");
    // Reads still work while full.
    assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
    assert_eq!(doc.get("/api/v1/patients").await.status, 200);
    app.server.shutdown().await.unwrap();

    // Space returns (the limit is lifted): the agent's resend completes the session.
    let mut config = Config::new(db_path);
    config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    let server = telearm_server::spawn(config).await.unwrap();
    complete(server.addr, &token, sid, &batches, &acked).await;
    let stored = server.db.samples(sid).await.unwrap();
    let all: Vec<Sample> = batches.concat();
    assert_same_stream(&stored, &all, "after space returned");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_database_locked_by_another_process_delays_acknowledgements_but_loses_nothing() {
    use sqlx::{ConnectOptions, Connection};
    if common::postgres_server().is_some() {
        // A file lock is SQLite's; PostgreSQL locks rows and its restart is tested apart.
        eprintln!("SQLite only: skipped on PostgreSQL");
        return;
    }
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let sid = Uuid::new_v4();
    let batches: Vec<Vec<Sample>> = noisy_stream(2000, 3)
        .chunks(100)
        .map(<[Sample]>::to_vec)
        .collect();
    let mut ws = agent(app.addr(), &token).await;
    send(&mut ws, &start(sid, 0)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));

    // Another process (a backup tool, a curious admin with sqlite3) takes the write lock.
    let mut other = sqlx::sqlite::SqliteConnectOptions::new()
        .filename(app.dir.path().join("test.db"))
        .connect()
        .await
        .unwrap();
    sqlx::query("BEGIN EXCLUSIVE")
        .execute(&mut other)
        .await
        .unwrap();
    let locked_at = Instant::now();
    for (i, b) in batches.iter().enumerate() {
        send(&mut ws, &batch(sid, i as u64, b)).await;
    }
    // While it holds the lock nothing is acknowledged (an ack means "on disk").
    let early = tokio::time::timeout(Duration::from_millis(1500), recv(&mut ws)).await;
    assert!(
        early.is_err(),
        "acknowledged while the database was locked: {early:?}"
    );
    // Reads go on (WAL readers are not blocked by a writer).
    assert_eq!(doc.get("/api/v1/patients").await.status, 200);
    tokio::time::sleep(Duration::from_millis(1500)).await;
    sqlx::query("ROLLBACK").execute(&mut other).await.unwrap();
    other.close().await.unwrap();
    let held = locked_at.elapsed();
    // Within the server's busy timeout (10 s) the writer waits and then commits everything.
    for _ in 0..batches.len() {
        match recv(&mut ws).await {
            Ok(ServerMessage::BatchAck {
                duplicate: false, ..
            }) => {}
            other => panic!("after the lock: {other:?}"),
        }
    }
    eprintln!(
        "lock held {held:?}; all {} batches acknowledged after it",
        batches.len()
    );
    send(&mut ws, &end(sid, Some(batches.len() as u64 - 1))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    let stored = app.server.db.samples(sid).await.unwrap();
    assert_same_stream(&stored, &batches.concat(), "after the lock");
    app.server.shutdown().await.unwrap();
}
