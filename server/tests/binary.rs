//! Tests that run the real `telearm-server` binary: admin subcommands, and a server
//! killed (SIGKILL) in the middle of a session losing no acknowledged sample.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::process::Command;

use common::*;
use telearm_wire::ServerMessage;
use uuid::Uuid;

#[test]
fn admin_subcommands_create_list_reset_backup() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let out = admin(
        &db,
        &[
            "create-user",
            "--username",
            "dr.who",
            "--display-name",
            "Dr Who",
        ],
        "tardis-blue-box\n",
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The password is never taken from argv: there is no such flag.
    let out = admin(
        &db,
        &["create-user", "--username", "x", "--password", "p"],
        "",
    );
    assert!(!out.status.success());
    let out = admin(&db, &["create-user", "--username", "short"], "abc\n");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("at least 10"));
    let out = admin(
        &db,
        &["create-user", "--username", "dr.who"],
        "another-password\n",
    );
    assert!(!out.status.success(), "duplicate user must fail");
    let out = admin(
        &db,
        &["create-user", "--username", "it", "--admin"],
        "admin-password-1\n",
    );
    assert!(out.status.success());
    let out = admin(&db, &["list-users"], "");
    let list = String::from_utf8_lossy(&out.stdout);
    assert!(
        list.contains("dr.who") && list.contains("physician") && list.contains("admin"),
        "{list}"
    );
    let out = admin(
        &db,
        &["reset-password", "--username", "dr.who"],
        "new-password-22\n",
    );
    assert!(out.status.success());
    let out = admin(
        &db,
        &["reset-password", "--username", "nobody"],
        "new-password-22\n",
    );
    assert!(!out.status.success());
    let backup = dir.path().join("backup.db");
    let out = admin(&db, &["backup", "--output", backup.to_str().unwrap()], "");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The backup is a working database with the same users.
    let out = admin(&backup, &["list-users"], "");
    assert!(String::from_utf8_lossy(&out.stdout).contains("dr.who"));
    // New password works against the server, old does not.
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (mut child, addr) = start_server(&db, 0);
    rt.block_on(async {
        let mut c = Client::new(addr);
        let old = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "dr.who", "password": "tardis-blue-box"}),
            )
            .await;
        assert_eq!(old.status, 401);
        let new = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "dr.who", "password": "new-password-22"}),
            )
            .await;
        assert_eq!(new.status, 200);
    });
    child.kill().unwrap();
    child.wait().unwrap();
}

#[test]
fn killed_server_loses_no_acknowledged_sample() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("t.db");
    let out = admin(
        &db,
        &["create-user", "--username", "doc"],
        "doc-password-1\n",
    );
    assert!(out.status.success());
    let rt = tokio::runtime::Runtime::new().unwrap();
    let (mut child, addr) = start_server(&db, 0);
    let samples = elbow_stream(6000, 90.0);
    let batches: Vec<&[telearm_wire::Sample]> = samples.chunks(50).collect();
    let sid = Uuid::new_v4();
    let (token, mut client, acked) = rt.block_on(async {
        let mut c = Client::new(addr);
        let r = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "doc", "password": "doc-password-1"}),
            )
            .await;
        c.csrf = Some(r.json()["csrf_token"].as_str().unwrap().to_owned());
        let patient = c.create_patient("Ana").await;
        let (_, token) = c.pair(patient).await;
        let mut ws = agent(addr, &token).await;
        send(&mut ws, &start(sid, 0)).await;
        recv(&mut ws).await.unwrap();
        // Send the first 80 batches, read 40 acks, then the server dies.
        for (i, b) in batches.iter().take(80).enumerate() {
            send(&mut ws, &batch(sid, i as u64, b)).await;
        }
        let mut acked = Vec::new();
        for _ in 0..40 {
            if let Ok(ServerMessage::BatchAck { seq, .. }) = recv(&mut ws).await {
                acked.push(seq);
            }
        }
        (token, c, acked)
    });
    child.kill().unwrap(); // SIGKILL: no graceful shutdown
    child.wait().unwrap();
    assert_eq!(acked.len(), 40);

    let (mut child, addr) = start_server(&db, 0);
    client.addr = addr;
    rt.block_on(async {
        // The agent resends everything it has no ack for (and, to be sure, one it has).
        let mut ws = agent(addr, &token).await;
        send(&mut ws, &start(sid, 0)).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionStarted { .. })
        ));
        let mut resend: Vec<u64> = (0..batches.len() as u64)
            .filter(|s| !acked.contains(s))
            .collect();
        resend.push(acked[0]);
        for s in &resend {
            send(&mut ws, &batch(sid, *s, batches[*s as usize])).await;
        }
        let mut dups = 0;
        for _ in 0..resend.len() {
            match recv(&mut ws).await {
                Ok(ServerMessage::BatchAck { duplicate, .. }) => dups += usize::from(duplicate),
                other => panic!("{other:?}"),
            }
        }
        assert!(
            dups >= 1,
            "the re-sent acknowledged batch must be a duplicate"
        );
        send(&mut ws, &end(sid, Some(batches.len() as u64 - 1))).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionEnded { .. })
        ));
        let r = client.get(&format!("/api/v1/sessions/{sid}/samples")).await;
        assert_eq!(r.status, 200, "{}", r.body);
        let back: Vec<telearm_wire::Sample> = serde_json::from_str(&r.body).unwrap();
        assert_eq!(back.len(), samples.len());
        assert!(back.windows(2).all(|w| w[0].t_us < w[1].t_us));
    });
    // Graceful stop via SIGTERM exits 0.
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    assert!(child.wait().unwrap().success());
}
