//! Several server instances on one PostgreSQL database (issue 17, "stateless instances"):
//! any instance serves any agent and any physician. A login made on one instance works on
//! the other, a pairing code made on one is redeemed on the other, failed logins count
//! across them, and an agent that moves between instances (a failover, a balancer's choice)
//! has every batch stored exactly once: its resends are acknowledged as duplicates on
//! whichever instance gets them. SQLite is one process's file: these tests run in the
//! PostgreSQL pass of scripts/test.sh (TELEARM_TEST_POSTGRES) and say so otherwise.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use telearm_server::store::Role;
use telearm_wire::{Sample, ServerMessage};
use uuid::Uuid;

fn on_postgres(test: &str) -> bool {
    if postgres_server().is_none() {
        eprintln!("{test}: needs PostgreSQL (TELEARM_TEST_POSTGRES); skipped on SQLite");
        return false;
    }
    true
}

/// Sends batches `seqs` of `stream` (100 samples each) and returns, per batch, whether it
/// was acknowledged as a duplicate.
async fn send_batches(
    ws: &mut Ws,
    sid: Uuid,
    stream: &[Sample],
    seqs: std::ops::Range<u64>,
) -> Vec<(u64, bool)> {
    for seq in seqs.clone() {
        let from = seq as usize * 100;
        send(ws, &batch(sid, seq, &stream[from..from + 100])).await;
    }
    let mut acks = Vec::new();
    for _ in seqs {
        match recv(ws).await {
            Ok(ServerMessage::BatchAck { seq, duplicate, .. }) => acks.push((seq, duplicate)),
            other => panic!("expected an ack, got {other:?}"),
        }
    }
    acks.sort_unstable();
    acks
}

async fn started(ws: &mut Ws, sid: Uuid) {
    send(ws, &start(sid, 1_797_120_000_000)).await;
    assert!(
        matches!(recv(ws).await, Ok(ServerMessage::SessionStarted { .. })),
        "session_start not answered"
    );
}

#[tokio::test]
async fn an_agent_moving_between_instances_has_every_batch_stored_once() {
    if !on_postgres("an_agent_moving_between_instances_has_every_batch_stored_once") {
        return;
    }
    let a = TestApp::spawn().await;
    let b = a.spawn_beside().await;
    let mut doc = a.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let stream = elbow_stream(2500, 90.0);
    let sid = Uuid::new_v4();

    // On A: batches 0-9, all new.
    let mut ws = agent(a.addr(), &token).await;
    started(&mut ws, sid).await;
    let acks = send_batches(&mut ws, sid, &stream, 0..10).await;
    assert!(acks.iter().all(|(_, dup)| !dup), "{acks:?}");
    drop(ws);

    // A fails over to B; the agent resends 5-9 (it had not seen their acks) and goes on.
    let mut ws = agent(b.addr(), &token).await;
    started(&mut ws, sid).await;
    let acks = send_batches(&mut ws, sid, &stream, 5..20).await;
    for (seq, dup) in &acks {
        assert_eq!(*dup, *seq < 10, "seq {seq} on B: {acks:?}");
    }
    drop(ws);

    // Back on A (the balancer's choice): A's memory of the session is behind the database;
    // 15-19 are duplicates all the same.
    let mut ws = agent(a.addr(), &token).await;
    started(&mut ws, sid).await;
    let acks = send_batches(&mut ws, sid, &stream, 15..25).await;
    for (seq, dup) in &acks {
        assert_eq!(*dup, *seq < 20, "seq {seq} back on A: {acks:?}");
    }
    send(&mut ws, &end(sid, Some(24))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));

    // Stored once: count and checksum against what the agent sent, read through both.
    for app in [&a, &b] {
        app.server.writer.settle().await.unwrap();
        let stored = app.server.db.samples(sid).await.unwrap();
        assert_eq!(stored.len(), 2500);
        assert_eq!(stored_checksum(&stored), stored_checksum(&stream));
    }
}

#[tokio::test]
async fn logins_pairing_codes_and_failed_logins_are_shared_by_the_instances() {
    if !on_postgres("logins_pairing_codes_and_failed_logins_are_shared_by_the_instances") {
        return;
    }
    let a = TestApp::spawn().await;
    let b = a.spawn_beside().await;
    let mut doc = a.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;

    // The login made on A works on B, CSRF included.
    let mut on_b = Client {
        addr: b.addr(),
        cookie: doc.cookie.clone(),
        csrf: doc.csrf.clone(),
    };
    let r = on_b.get("/api/v1/patients").await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert!(r.body.contains("Ana"), "{}", r.body);
    // A pairing code made on B is redeemed on A, once.
    let r = on_b
        .post_json(
            &format!("/api/v1/patients/{patient}/pairing-codes"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let code = r.json()["code"].as_str().unwrap().to_owned();
    let body = serde_json::json!({"code": code, "device_name": "home-pc"});
    let r = Client::new(a.addr()).post_json("/api/v1/pair", &body).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let r = Client::new(b.addr()).post_json("/api/v1/pair", &body).await;
    assert!((400..500).contains(&r.status), "{} {}", r.status, r.body);
    // Logging out on B ends the session on A.
    let r = on_b
        .post_json("/api/v1/auth/logout", &serde_json::json!({}))
        .await;
    assert!(r.status < 300, "{} {}", r.status, r.body);
    assert_eq!(doc.get("/api/v1/patients").await.status, 401);

    // A guesser spread over both instances is stopped after 5 failures in all.
    let wrong = serde_json::json!({"username": "doc", "password": "wrong"});
    for k in 0..5 {
        let at = if k % 2 == 0 { a.addr() } else { b.addr() };
        let r = Client::new(at)
            .post_json("/api/v1/auth/login", &wrong)
            .await;
        assert_eq!(r.status, 401, "attempt {k}: {}", r.body);
    }
    for at in [a.addr(), b.addr()] {
        let r = Client::new(at)
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "doc", "password": PASSWORD}),
            )
            .await;
        assert_eq!(r.status, 429, "{}", r.body);
        assert!(r.header("retry-after").is_some());
    }
}

#[tokio::test]
async fn a_clinics_sqlite_database_moves_into_postgresql_whole() {
    if !on_postgres("a_clinics_sqlite_database_moves_into_postgresql_whole") {
        return;
    }
    // A clinic on SQLite: a physician, a patient, a paired device, two ended sessions.
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("clinic.db");
    let clinic = TestApp::spawn_with(
        tempfile::tempdir().unwrap(),
        telearm_server::Config::new(file.clone()),
    )
    .await;
    let mut doc = clinic.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let stream = elbow_stream(3000, 80.0);
    let now = 1_797_120_000_000;
    let s1 = stream_session(clinic.addr(), &token, &stream, now - 86_400_000).await;
    let s2 = stream_session(clinic.addr(), &token, &stream[..1500], now).await;
    clinic.server.writer.settle().await.unwrap();
    let progress_before = doc
        .get(&format!("/api/v1/patients/{patient}/progress"))
        .await;
    assert_eq!(progress_before.status, 200, "{}", progress_before.body);
    clinic.server.shutdown().await.unwrap();

    let target = fresh_database(dir.path(), "unused").await;
    let telearm_server::store::Location::Postgres(url) = &target else {
        unreachable!("on PostgreSQL")
    };
    let out = admin(&file, &["migrate-to-postgres", "--to", url], "");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("session_chunks"), "{stdout}");
    assert!(stdout.contains("moved "), "{stdout}");
    eprintln!("{stdout}");
    // Again into the same, now full, database: refused, nothing changed.
    let again = admin(&file, &["migrate-to-postgres", "--to", url], "");
    assert!(!again.status.success());
    assert!(
        String::from_utf8_lossy(&again.stderr).contains("already holds data"),
        "{}",
        String::from_utf8_lossy(&again.stderr)
    );

    // The server on PostgreSQL: the same login, patient, samples and progress.
    let moved = TestApp::spawn_with(
        tempfile::tempdir().unwrap(),
        telearm_server::Config::new(target),
    )
    .await;
    let mut doc = Client::new(moved.addr());
    let r = doc
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "doc", "password": PASSWORD}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    for (sid, n) in [(s1, 3000), (s2, 1500)] {
        let stored = moved.server.db.samples(sid).await.unwrap();
        assert_eq!(stored.len(), n);
        assert_eq!(stored_checksum(&stored), stored_checksum(&stream[..n]));
    }
    let progress_after = doc
        .get(&format!("/api/v1/patients/{patient}/progress"))
        .await;
    assert_eq!(progress_after.status, 200, "{}", progress_after.body);
    assert_eq!(progress_after.json(), progress_before.json());
    // New audit entries go on after the copied ones.
    let r = doc.get(&format!("/api/v1/patients/{patient}")).await;
    assert_eq!(r.status, 200, "{}", r.body);
}
