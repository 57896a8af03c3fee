//! End-to-end flow against the real server on a random port with a fresh database.
//!
//! Size: over 800 lines: ten flows (login, pairing and ingestion, malformed input,
//! authorisation, progress and exports, unfinished sessions, live stream, language,
//! deletion), each a script against its own server. Not split yet: the next split is one
//! file per flow, sharing `common`.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
use telearm_wire::ExerciseId;

use common::*;
use telearm_server::store::Role;
use telearm_wire::{ErrorCode, ServerMessage, close_code};
use uuid::Uuid;

#[tokio::test]
async fn accounts_login_csrf_logout_and_rate_limit() {
    let app = TestApp::spawn().await;
    let health = Client::new(app.addr()).get("/healthz").await;
    assert_eq!(health.status, 200);

    let mut alice = app.user("alice", Role::Physician).await;
    let cookie = alice.cookie.clone().unwrap();
    assert!(cookie.starts_with("telearm_session="));
    let me = alice.get("/api/v1/auth/me").await;
    assert_eq!(me.json()["user"]["username"], "alice");
    assert!(me.json()["user"].get("password_hash").is_none());

    // No user enumeration: unknown user and wrong password get the same answer.
    let mut anon = Client::new(app.addr());
    let wrong_pw = anon
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "alice", "password": "nope-nope-nope"}),
        )
        .await;
    let no_user = anon
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "mallory", "password": "nope-nope-nope"}),
        )
        .await;
    assert_eq!((wrong_pw.status, no_user.status), (401, 401));
    assert_eq!(wrong_pw.body, no_user.body);

    // CSRF: a state-changing request with the cookie but without the token is refused.
    let token = alice.csrf.take();
    let r = alice
        .post_json(
            "/api/v1/patients",
            &serde_json::json!({"display_name": "P"}),
        )
        .await;
    assert_eq!(r.status, 403, "{}", r.body);
    alice.csrf = Some("wrong".into());
    let r = alice
        .post_json(
            "/api/v1/patients",
            &serde_json::json!({"display_name": "P"}),
        )
        .await;
    assert_eq!(r.status, 403);
    alice.csrf = token;
    assert_eq!(alice.create_patient("P").await.to_string().len(), 36);

    // Logout ends the session server-side: the old cookie no longer works.
    let r = alice
        .post_json("/api/v1/auth/logout", &serde_json::json!({}))
        .await;
    assert_eq!(r.status, 200);
    let mut replay = Client::new(app.addr());
    replay.cookie = Some(cookie);
    assert_eq!(replay.get("/api/v1/auth/me").await.status, 401);

    // Rate limit: after 5 failures for a user even the right password is refused (429).
    let mut c = Client::new(app.addr());
    for _ in 0..4 {
        let r = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": "alice", "password": "bad-password-x"}),
            )
            .await;
        assert_eq!(r.status, 401);
    }
    let r = c
        .post_json(
            "/api/v1/auth/login",
            &serde_json::json!({"username": "alice", "password": PASSWORD}),
        )
        .await;
    assert_eq!(r.status, 429, "{}", r.body);
    assert!(r.header("retry-after").is_some());
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn pairing_ingestion_duplicates_out_of_order_and_rom() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    // Prescription with a target for the elbow: time in target is computed against it.
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            &serde_json::json!({"exercises": ["elbow_flexion"], "target_repetitions": 10, "sessions_per_week": 3,
                "targets": [{"joint": "elbow_flexion", "min_deg": 45.0, "max_deg": 180.0}]}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);

    // Pairing: a code works once.
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/pairing-codes"),
            &serde_json::json!({}),
        )
        .await;
    let code = r.json()["code"].as_str().unwrap().to_owned();
    let mut anon = Client::new(app.addr());
    let ok = anon
        .post_json(
            "/api/v1/pair",
            &serde_json::json!({"code": code, "device_name": "pc"}),
        )
        .await;
    assert_eq!(ok.status, 200);
    let token = ok.json()["device_token"].as_str().unwrap().to_owned();
    let again = anon
        .post_json(
            "/api/v1/pair",
            &serde_json::json!({"code": code, "device_name": "pc"}),
        )
        .await;
    assert_eq!(again.status, 400);

    // Bad token: refused before the upgrade.
    assert!(connect_agent(app.addr(), "not-a-token").await.is_err());

    // Unknown protocol version: clear error then close 4001.
    let mut ws = connect_agent(app.addr(), &token).await.unwrap();
    send_raw(
        &mut ws,
        r#"{"type":"hello","protocol_version":99,"agent_version":"x"}"#,
    )
    .await;
    match recv(&mut ws).await {
        Ok(ServerMessage::Error { code, message, .. }) => {
            assert_eq!(code, ErrorCode::UnsupportedVersion);
            assert!(message.contains("99"), "{message}");
        }
        other => panic!("{other:?}"),
    }
    assert_eq!(
        recv(&mut ws).await.unwrap_err(),
        Some(close_code::UNSUPPORTED_VERSION)
    );

    // A session of 50 s (5000 samples, 10 repetitions of 0..90 deg) in batches of 100 sent
    // out of order, with duplicates.
    let samples = elbow_stream(5000, 90.0);
    let sid = Uuid::new_v4();
    let mut ws = agent(app.addr(), &token).await;
    // Started after the prescription was written, so its targets apply.
    send(&mut ws, &start(sid, telearm_server::store::now_ms() + 1000)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    let chunks: Vec<_> = samples.chunks(100).collect();
    let mut order: Vec<u64> = (0..50).collect();
    order.swap(3, 7);
    order.swap(10, 30);
    order.retain(|s| *s != 42); // held back: the end must report it missing
    for s in &order {
        send(&mut ws, &batch(sid, *s, chunks[*s as usize])).await;
    }
    // Duplicates of already sent batches.
    send(&mut ws, &batch(sid, 7, chunks[7])).await;
    send(&mut ws, &batch(sid, 0, chunks[0])).await;
    let mut acks = Vec::new();
    for _ in 0..order.len() + 2 {
        match recv(&mut ws).await {
            Ok(ServerMessage::BatchAck { seq, duplicate, .. }) => acks.push((seq, duplicate)),
            other => panic!("{other:?}"),
        }
    }
    assert_eq!(acks.iter().filter(|a| a.1).count(), 2);
    assert_eq!(acks[acks.len() - 2..], [(7, true), (0, true)]);
    // Same seq with other content: refused, connection stays open.
    send(&mut ws, &batch(sid, 5, chunks[6])).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ConflictingBatch,
            seq: Some(5),
            ..
        })
    ));
    send(&mut ws, &end(sid, Some(49))).await;
    match recv(&mut ws).await {
        Ok(ServerMessage::SessionIncomplete { missing, .. }) => assert_eq!(missing, vec![42]),
        other => panic!("{other:?}"),
    }
    send(&mut ws, &batch(sid, 42, chunks[42])).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::BatchAck {
            seq: 42,
            duplicate: false,
            ..
        })
    ));
    send(&mut ws, &end(sid, Some(49))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    // After the merge, a resent batch is still recognised.
    send(&mut ws, &batch(sid, 13, chunks[13])).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::BatchAck {
            seq: 13,
            duplicate: true,
            ..
        })
    ));

    // The stream reads back complete, in order, within the stored precision.
    let r = doc.get(&format!("/api/v1/sessions/{sid}/samples")).await;
    let back: Vec<telearm_wire::Sample> = serde_json::from_str(&r.body).unwrap();
    assert_eq!(back.len(), 5000);
    for (a, b) in samples.iter().zip(&back) {
        assert_eq!(a.t_us, b.t_us);
        assert!((a.angles_deg[3] - b.angles_deg[3]).abs() <= 0.006);
    }

    // ROM with known answers: p98 of 45 (1 - cos) is 45 (1 + cos(0.02 pi)) = 89.91 deg.
    let r = doc.get(&format!("/api/v1/sessions/{sid}/rom")).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let elbow = &r.json()["rom"]["joints"][3];
    assert_eq!(elbow["joint"], "elbow_flexion");
    assert!(
        (elbow["max_deg"].as_f64().unwrap() - 89.911).abs() < 0.05,
        "{elbow}"
    );
    assert_eq!(elbow["repetitions"], 10);
    // Each repetition's span and peak: the tops of 45 (1 - cos(2 pi 0.2 t)) are at
    // t = 2.5 + 5k s on the session clock.
    let list = elbow["repetition_list"].as_array().unwrap();
    assert_eq!(list.len(), 10);
    for (k, rep) in list.iter().enumerate() {
        let at = |key: &str| rep[key].as_f64().unwrap();
        assert!(
            (at("peak_s") - (2.5 + 5.0 * k as f64)).abs() < 0.015,
            "{rep}"
        );
        assert!(
            at("start_s") < at("peak_s") && at("peak_s") < at("end_s"),
            "{rep}"
        );
        assert_eq!(rep["peak_deg"], elbow["repetition_peaks_deg"][k]);
        assert!((at("peak_deg") - 89.87).abs() < 0.02, "{rep}");
    }
    let tit = elbow["time_in_target_s"].as_f64().unwrap();
    assert!((tit - 25.0).abs() <= 0.2, "{tit}");
    assert_eq!(r.json()["rom"]["quality"]["flag"], "good");
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn malformed_oversized_and_out_of_sequence_messages_close_cleanly() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;

    let mut ws = connect_agent(app.addr(), &token).await.unwrap();
    send_raw(&mut ws, "{not json").await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::Malformed,
            ..
        })
    ));
    assert_eq!(
        recv(&mut ws).await.unwrap_err(),
        Some(close_code::MALFORMED)
    );

    let mut ws = connect_agent(app.addr(), &token).await.unwrap();
    send(&mut ws, &start(Uuid::new_v4(), 0)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));

    // Batch for a session never started.
    let mut ws = agent(app.addr(), &token).await;
    send(&mut ws, &batch(Uuid::new_v4(), 0, &elbow_stream(10, 90.0))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));
    assert_eq!(
        recv(&mut ws).await.unwrap_err(),
        Some(close_code::PROTOCOL_VIOLATION)
    );

    // Larger than the message limit.
    let mut ws = agent(app.addr(), &token).await;
    let big = format!(
        r#"{{"type":"hello","protocol_version":1,"agent_version":"{}"}}"#,
        "x".repeat(telearm_wire::limits::MAX_MESSAGE_BYTES + 10)
    );
    let _ = futures_util::SinkExt::send(
        &mut ws,
        tokio_tungstenite::tungstenite::Message::Text(big.into()),
    )
    .await;
    let r = recv(&mut ws).await;
    assert!(
        matches!(
            r,
            Ok(ServerMessage::Error {
                code: ErrorCode::TooBig,
                ..
            }) | Err(_)
        ),
        "{r:?}"
    );
    // Message rate: a burst beyond limits::RATE_BURST is refused with 4008. Re-sending the
    // same session start is idempotent, so every message before the limit is answered.
    let mut ws = agent(app.addr(), &token).await;
    let sid = Uuid::new_v4();
    // Far more than the bucket refills in the seconds reading them may take on a loaded
    // machine (200/s), so the limit is hit however slowly the server reads.
    let burst = telearm_wire::limits::RATE_BURST as usize + 1600;
    for _ in 0..burst {
        send(&mut ws, &start(sid, 0)).await;
    }
    let mut started = 0;
    let outcome = loop {
        match recv(&mut ws).await {
            Ok(ServerMessage::SessionStarted { .. }) => started += 1,
            other => break other,
        }
    };
    assert!(
        matches!(
            outcome,
            Ok(ServerMessage::Error {
                code: ErrorCode::RateLimited,
                ..
            })
        ),
        "{outcome:?}"
    );
    assert!(
        started >= telearm_wire::limits::RATE_BURST as usize - 2 && started < burst,
        "{started}"
    );
    assert_eq!(
        recv(&mut ws).await.unwrap_err(),
        Some(close_code::RATE_LIMITED)
    );
    // The server is still healthy.
    assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn another_physicians_data_is_refused_everywhere() {
    let app = TestApp::spawn().await;
    let mut alice = app.user("alice", Role::Physician).await;
    let mut bob = app.user("bob", Role::Physician).await;
    let mut admin = app.user("root", Role::Admin).await;
    let pa = alice.create_patient("Alice's patient").await;
    let pb = bob.create_patient("Bob's patient").await;
    let (_, token_a) = alice.pair(pa).await;
    let (_, token_b) = bob.pair(pb).await;
    let sid = stream_session(
        app.addr(),
        &token_a,
        &elbow_stream(1000, 60.0),
        1_700_000_000_000,
    )
    .await;

    // Bob sees only his own patient.
    let list = bob.get("/api/v1/patients").await.json();
    assert_eq!(list.as_array().unwrap().len(), 1);
    assert_eq!(list[0]["id"], pb.to_string());
    for path in [
        format!("/api/v1/patients/{pa}"),
        format!("/api/v1/patients/{pa}/sessions"),
        format!("/api/v1/patients/{pa}/progress"),
        format!("/api/v1/patients/{pa}/devices"),
        format!("/api/v1/patients/{pa}/prescriptions"),
        format!("/api/v1/patients/{pa}/rom.csv"),
        format!("/api/v1/patients/{pa}/fhir"),
        format!("/api/v1/sessions/{sid}"),
        format!("/api/v1/sessions/{sid}/rom"),
        format!("/api/v1/sessions/{sid}/samples"),
        format!("/api/v1/sessions/{sid}/stream.csv"),
        format!("/api/v1/sessions/{sid}/rom.csv"),
    ] {
        let r = bob.get(&path).await;
        assert_eq!(r.status, 404, "{path}: {}", r.body);
        assert_eq!(alice.get(&path).await.status, 200, "{path}");
    }
    for (path, body) in [
        (
            format!("/api/v1/patients/{pa}/pairing-codes"),
            serde_json::json!({}),
        ),
        (
            format!("/api/v1/patients/{pa}/prescriptions"),
            serde_json::json!({"exercises": [], "target_repetitions": 1, "sessions_per_week": 1}),
        ),
        (
            format!("/api/v1/patients/{pa}/care-team"),
            serde_json::json!({"username": "bob"}),
        ),
    ] {
        let r = bob.post_json(&path, &body).await;
        assert_eq!(r.status, 404, "{path}: {}", r.body);
    }
    // Live stream of another physician's patient: refused at the handshake.
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{}/api/v1/patients/{pa}/live", app.addr()),
    )
    .unwrap();
    req.headers_mut()
        .insert("cookie", bob.cookie.clone().unwrap().parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_err());
    // Not logged in at all.
    assert_eq!(
        Client::new(app.addr())
            .get(&format!("/api/v1/patients/{pa}"))
            .await
            .status,
        401
    );

    // Bob's device cannot write into Alice's patient's session, nor claim its id.
    let mut ws = agent(app.addr(), &token_b).await;
    send(&mut ws, &batch(sid, 999, &elbow_stream(10, 10.0))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));
    let mut ws = agent(app.addr(), &token_b).await;
    send(&mut ws, &start(sid, 0)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));
    // Alice's session still has exactly its 1000 samples.
    let back: Vec<serde_json::Value> = serde_json::from_str(
        &alice
            .get(&format!("/api/v1/sessions/{sid}/samples"))
            .await
            .body,
    )
    .unwrap();
    assert_eq!(back.len(), 1000);

    // A revoked device can no longer connect, and one still connected cannot start a
    // session (close 4003, nothing stored: checked in the writer's transaction).
    let mut still_connected = agent(app.addr(), &token_a).await;
    let devices = alice
        .get(&format!("/api/v1/patients/{pa}/devices"))
        .await
        .json();
    let dev = devices[0]["id"].as_str().unwrap().to_owned();
    let r = alice
        .post_json(
            &format!("/api/v1/patients/{pa}/devices/{dev}/revoke"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200);
    assert!(connect_agent(app.addr(), &token_a).await.is_err());
    let refused = Uuid::new_v4();
    send(&mut still_connected, &start(refused, 0)).await;
    assert!(matches!(
        recv(&mut still_connected).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));
    assert_eq!(
        recv(&mut still_connected).await,
        Err(Some(close_code::UNAUTHORIZED))
    );
    assert_eq!(
        alice
            .get(&format!("/api/v1/sessions/{refused}/samples"))
            .await
            .status,
        404
    );

    // Audit log: admins only; it shows Alice's views and exports of her patient.
    assert_eq!(alice.get("/api/v1/admin/audit").await.status, 403);
    let log = admin.get("/api/v1/admin/audit?limit=1000").await.json();
    let actions: Vec<String> = log
        .as_array()
        .unwrap()
        .iter()
        .filter(|e| e["username"] == "alice" && e["patient_id"] == pa.to_string())
        .map(|e| e["action"].as_str().unwrap().to_owned())
        .collect();
    for a in [
        "view_patient",
        "view_session_stream",
        "export_stream_csv",
        "export_fhir",
        "export_rom_csv",
        "view_progress",
    ] {
        assert!(actions.iter().any(|x| x == a), "{a} missing in {actions:?}");
    }
    // Refused requests are not logged as views by bob.
    assert!(
        !log.as_array()
            .unwrap()
            .iter()
            .any(|e| e["username"] == "bob" && e["patient_id"] == pa.to_string())
    );
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn progress_adherence_and_exports() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            &serde_json::json!({"exercises": ["elbow_flexion"], "target_repetitions": 10, "sessions_per_week": 3,
                "targets": [{"joint": "elbow_flexion", "min_deg": 0.0, "max_deg": 120.0}]}),
        )
        .await;
    assert_eq!(r.status, 200);
    let (_, token) = doc.pair(patient).await;
    // Three sessions one week apart with elbow amplitude 60, 75, 90 deg (ranges grow
    // 15 deg per week on the true signal; the robust range is 0.9990 of amplitude).
    let now = telearm_server::store::now_ms();
    let week = 7 * 86_400_000;
    let mut sids = Vec::new();
    for (i, amp) in [60.0f32, 75.0, 90.0].iter().enumerate() {
        let t0 = now - (2 - i as i64) * week;
        sids.push(
            stream_guided_session(
                app.addr(),
                &token,
                &elbow_stream(1000, *amp),
                t0,
                ExerciseId::ElbowFlexion,
                Some((78.0, 5.0)),
                Some((4, 2)),
                true,
            )
            .await,
        );
    }
    let p = doc
        .get(&format!("/api/v1/patients/{patient}/progress"))
        .await;
    assert_eq!(p.status, 200, "{}", p.body);
    let p = p.json();
    let elbow = &p["joints"][3];
    let k = 0.5 * (1.0 + (std::f64::consts::PI * 0.02).cos())
        - 0.5 * (1.0 - (std::f64::consts::PI * 0.02).cos());
    assert!(
        (elbow["first_range_deg"].as_f64().unwrap() - 60.0 * k).abs() < 0.05,
        "{elbow}"
    );
    assert!((elbow["latest_range_deg"].as_f64().unwrap() - 90.0 * k).abs() < 0.05);
    assert!((elbow["best_range_deg"].as_f64().unwrap() - 90.0 * k).abs() < 0.05);
    assert!((elbow["change_since_baseline_deg"].as_f64().unwrap() - 30.0 * k).abs() < 0.05);
    assert!((elbow["slope_deg_per_week"].as_f64().unwrap() - 15.0 * k).abs() < 0.05);
    assert_eq!(elbow["normal"]["positive_deg"], 150.0);
    let pct = elbow["latest_positive_percent_of_normal"].as_f64().unwrap();
    assert!(
        (pct - 100.0 * 90.0 * (0.5 + 0.5 * (std::f64::consts::PI * 0.02).cos()) / 150.0).abs()
            < 0.1,
        "{pct}"
    );
    assert_eq!(elbow["target_reached"], false);
    // Per exercise: one completed set per session, 2 repetitions each; the set's peak is
    // the median smoothed top (amplitude x 0.9987, the 0.2 s average of a 0.2 Hz cosine).
    let ex = &p["exercises"][0];
    assert_eq!(ex["exercise"], "elbow_flexion");
    assert_eq!(ex["prescribed"], true);
    assert_eq!(ex["sessions"].as_array().unwrap().len(), 3);
    let smooth = (-10..=10)
        .map(|k| (2.0 * std::f64::consts::PI * 0.2 * f64::from(k) / 100.0).cos())
        .sum::<f64>()
        / 21.0;
    let top = |amp: f64| amp / 2.0 + amp / 2.0 * smooth;
    let t = &ex["trend"];
    assert!(
        (t["first_deg"].as_f64().unwrap() - top(60.0)).abs() < 0.05,
        "{t}"
    );
    assert!(
        (t["latest_deg"].as_f64().unwrap() - top(90.0)).abs() < 0.05,
        "{t}"
    );
    assert!(
        (t["trend_deg_per_week"].as_f64().unwrap() - (top(90.0) - top(60.0)) / 2.0).abs() < 0.05
    );
    // Goal 78 +- 5: 60 misses, 75 reaches (within tolerance), 90 reaches: 2 of 3 sets.
    assert_eq!(
        (
            ex["sets_completed"].as_u64(),
            ex["sets_reaching_goal"].as_u64()
        ),
        (Some(3), Some(2))
    );
    assert_eq!(ex["latest_reached_goal"], true);
    assert_eq!(p["latest_session_id"], sids[2].to_string());
    assert!(p["live_session"].is_null());
    let pain = p["pain"].as_array().unwrap();
    assert_eq!(pain.len(), 3);
    assert_eq!(
        (pain[0]["before"].as_i64(), pain[0]["after"].as_i64()),
        (Some(4), Some(2))
    );
    // The session's sets over HTTP: the marked set, its repetitions and goal.
    let r = doc
        .get(&format!("/api/v1/sessions/{}/rom", sids[1]))
        .await
        .json();
    let set = &r["rom"]["sets"][0];
    assert_eq!(
        (set["source"].as_str(), set["completed"].as_bool()),
        (Some("marked"), Some(true))
    );
    assert_eq!(set["repetition_count"], 2);
    assert_eq!(set["analysis"]["goal"]["reached"], true);
    assert_eq!(r["session"]["pain_before"], 4);
    // Adherence: the prescription was written now, so only this week counts: the last
    // session is in it (the other two predate the prescription's week).
    let weeks = p["adherence"]["weeks"].as_array().unwrap();
    assert_eq!(weeks.len(), 1);
    assert_eq!(weeks[0]["done"], 1);
    assert_eq!(weeks[0]["prescribed"], 3);

    // Stream CSV: header + one row per sample.
    let csv = doc
        .get(&format!("/api/v1/sessions/{}/stream.csv", sids[0]))
        .await;
    assert_eq!(csv.status, 200);
    assert!(csv.header("content-type").unwrap().starts_with("text/csv"));
    let lines: Vec<&str> = csv.body.lines().collect();
    assert_eq!(lines.len(), 1001);
    assert!(lines[0].starts_with("t_s,shoulder_flexion,"));
    assert!(lines[1].starts_with("0.000000,0.00,0.00,0.00,0.00,"));
    // ROM CSV: one row per set and measured joint: 3 sessions, one elbow set each.
    let rom = doc
        .get(&format!("/api/v1/patients/{patient}/rom.csv"))
        .await;
    assert_eq!(rom.body.lines().count(), 1 + 3, "{}", rom.body);
    let row = rom.body.lines().nth(3).unwrap();
    assert!(
        row.contains(",ended,0,elbow_flexion,right,1,1,completed,2,10,"),
        "{row}"
    );
    assert!(row.contains(",true,elbow_flexion,positive,"), "{row}");
    // The movement-quality columns: as many as the header has, SPARC filled (negative).
    let header: Vec<&str> = rom.body.lines().next().unwrap().split(',').collect();
    let cells: Vec<&str> = row.split(',').collect();
    assert_eq!(cells.len(), header.len(), "{row}");
    let col = |name: &str| cells[header.iter().position(|h| *h == name).unwrap()];
    assert!(col("median_sparc").parse::<f64>().unwrap() < -1.0, "{row}");
    assert!(!col("median_peak_velocity_deg_s").is_empty(), "{row}");
    // FHIR bundle: Patient, Device, one Observation per set and measured joint (degrees),
    // and 2 pain Observations per session.
    let fhir = doc.get(&format!("/api/v1/patients/{patient}/fhir")).await;
    assert_eq!(fhir.header("content-type"), Some("application/fhir+json"));
    let b = fhir.json();
    assert_eq!(b["resourceType"], "Bundle");
    let entries = b["entry"].as_array().unwrap();
    // and one movement-quality Observation per set (each set has repetitions).
    assert_eq!(entries.len(), 2 + 3 + 3 + 6);
    assert_eq!(entries[0]["resource"]["resourceType"], "Patient");
    assert_eq!(entries[1]["resource"]["resourceType"], "Device");
    let obs = &entries[2]["resource"];
    assert_eq!(obs["resourceType"], "Observation");
    assert_eq!(obs["status"], "final");
    assert_eq!(obs["subject"]["reference"], format!("urn:uuid:{patient}"));
    assert_eq!(obs["valueQuantity"]["code"], "deg");
    assert_eq!(obs["id"], format!("{}-s0-elbow-flexion", sids[0]));
    let quality = &entries[3]["resource"];
    assert_eq!(quality["code"]["coding"][0]["code"], "movement_quality");
    assert_eq!(quality["id"], format!("{}-s0-quality", sids[0]));
    let sparc = quality["component"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["code"]["coding"][0]["code"] == "sparc")
        .expect("a SPARC component");
    assert_eq!(sparc["valueQuantity"]["code"], "{score}");
    // SPARC of a real movement is negative (-1.41 for the smoothest, a minimum-jerk one).
    assert!(sparc["valueQuantity"]["value"].as_f64().unwrap() < -1.0);
    assert_eq!(
        entries[4]["resource"]["code"]["coding"][0]["code"],
        "72514-3"
    );
    assert_fhir_r4_valid(&fhir.body);
    app.server.shutdown().await.unwrap();
}

/// Validates a FHIR JSON Bundle with the `fhir.resources` Python package (R4B's Bundle and
/// Observation are R4's); scripts/setup.sh installs it.
fn assert_fhir_r4_valid(json: &str) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bundle.json");
    std::fs::write(&path, json).unwrap();
    let out = std::process::Command::new("python3")
        .arg("-c")
        .arg(
            "import sys, json\n\
             from fhir.resources.R4B.bundle import Bundle\n\
             b = Bundle.model_validate(json.load(open(sys.argv[1])))\n\
             print(len(b.entry or []))",
        )
        .arg(&path)
        .output()
        .expect("python3 runs (scripts/setup.sh installs fhir.resources)");
    assert!(
        out.status.success(),
        "FHIR R4 validation failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The issue's story: completed sessions of elbow flexion, then an unfinished session of
/// shoulder abduction. No page, export or the patient view reports shoulder abduction's
/// progress, "latest" is the last completed session, and the live one is live.
#[tokio::test]
async fn an_unfinished_session_of_another_exercise_is_progress_nowhere() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            // In force from yesterday: the sessions below start hours ago.
            &serde_json::json!({"sessions_per_week": 3,
                "start_date": telearm_server::progress::date_string(
                    telearm_server::store::now_ms() - 86_400_000),
                "items": [
                {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 2,
                 "goal_deg": 80.0, "tolerance_deg": 5.0, "rest_s": 30.0,
                 "trunk_threshold_deg": 20.0}]}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.json()["items"][0]["exercise"], "elbow_flexion");
    assert_eq!(r.json()["items"][0]["trunk_threshold_deg"], 20.0);
    // Out of range: refused in words.
    let bad = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            &serde_json::json!({"sessions_per_week": 3, "items": [
                {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 2,
                 "goal_deg": 80.0, "tolerance_deg": 5.0, "rest_s": 30.0,
                 "trunk_threshold_deg": 60.0}]}),
        )
        .await;
    assert_eq!(bad.status, 400, "{}", bad.body);
    assert!(bad.body.contains("trunk_threshold_deg"), "{}", bad.body);
    let (_, token) = doc.pair(patient).await;
    let now = telearm_server::store::now_ms();
    let mut done = Vec::new();
    for (k, amp) in [70.0f32, 85.0].iter().enumerate() {
        done.push(
            stream_guided_session(
                app.addr(),
                &token,
                &elbow_stream(1000, *amp),
                now - (3 - k as i64) * 3_600_000,
                ExerciseId::ElbowFlexion,
                Some((80.0, 5.0)),
                None,
                true,
            )
            .await,
        );
    }
    // The physician's threshold is the one the sets' movement quality used.
    let r = doc
        .get(&format!("/api/v1/sessions/{}/rom", done[0]))
        .await
        .json();
    assert_eq!(
        r["rom"]["sets"][0]["movement"]["summary"]["trunk_threshold_deg"],
        20.0
    );
    let live = stream_guided_session(
        app.addr(),
        &token,
        &abduction_stream(1000, 90.0),
        now - 60_000,
        ExerciseId::ShoulderAbduction,
        None,
        None,
        false,
    )
    .await;
    let p = doc
        .get(&format!("/api/v1/patients/{patient}/progress"))
        .await
        .json();
    assert_eq!(p["session_count"], 2);
    assert_eq!(p["latest_session_id"], done[1].to_string());
    assert_eq!(p["live_session"]["session_id"], live.to_string());
    let exercises: Vec<&str> = p["exercises"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["exercise"].as_str().unwrap())
        .collect();
    assert_eq!(exercises, ["elbow_flexion"]);
    let abduction = &p["joints"][1];
    assert_eq!(abduction["joint"], "shoulder_abduction");
    assert!(
        abduction["points"].as_array().unwrap().is_empty(),
        "{abduction}"
    );
    assert!(abduction["latest_range_deg"].is_null() && abduction["slope_deg_per_week"].is_null());
    // Every joint with numbers is the elbow.
    for j in p["joints"].as_array().unwrap() {
        if !j["points"].as_array().unwrap().is_empty() {
            assert_eq!(j["joint"], "elbow_flexion");
        }
    }
    // The live session's set is there, live, not completed.
    let r = doc
        .get(&format!("/api/v1/sessions/{live}/rom"))
        .await
        .json();
    assert_eq!(r["rom"]["sets"][0]["exercise"], "shoulder_abduction");
    assert_eq!(r["rom"]["sets"][0]["completed"], false);
    // CSV: the live set is marked live and not completed.
    let csv = doc
        .get(&format!("/api/v1/patients/{patient}/rom.csv"))
        .await
        .body;
    for line in csv.lines().filter(|l| l.contains("shoulder_abduction")) {
        assert!(
            line.contains(",live,") && line.contains(",not_completed,"),
            "{line}"
        );
    }
    // FHIR: the abduction Observation exists only as preliminary.
    let fhir = doc.get(&format!("/api/v1/patients/{patient}/fhir")).await;
    for e in fhir.json()["entry"].as_array().unwrap() {
        let o = &e["resource"];
        if o["code"]["coding"][0]["code"] == "shoulder_abduction" {
            assert_eq!(o["status"], "preliminary");
        }
    }
    assert_fhir_r4_valid(&fhir.body);
    // The patient view: elbow only, last time = the last completed session.
    let link = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/patient-view-links"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(link.status, 200, "{}", link.body);
    let mut viewer = Client::new(app.addr());
    let o = viewer
        .post_json(
            "/api/v1/patient-view/open",
            &serde_json::json!({"token": link.json()["token"]}),
        )
        .await;
    assert_eq!(o.status, 200, "{}", o.body);
    let v = viewer.get("/api/v1/patient-view/summary").await.json();
    assert_eq!(v["live"], true);
    assert_eq!(v["session_count"], 2);
    let names: Vec<&str> = v["exercises"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["exercise"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["elbow_flexion"]);
    // Last time: the last completed session's one set of 2 repetitions.
    assert_eq!(
        v["exercises"][0]["last_time_repetitions"],
        serde_json::json!([2])
    );
    let joints: Vec<&str> = v["joints"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["joint"].as_str().unwrap())
        .collect();
    assert_eq!(joints, ["elbow_flexion"]);
    app.server.shutdown().await.unwrap();
}

/// A session without set marks (an older agent) counts only through sets attributed to a
/// prescribed exercise with certainty; a joint that merely moved counts nowhere.
#[tokio::test]
async fn unmarked_sessions_count_only_through_prescribed_exercises() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            &serde_json::json!({"sessions_per_week": 3, "items": [
                {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 5,
                 "goal_deg": 80.0, "tolerance_deg": 5.0, "rest_s": 30.0}]}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let (_, token) = doc.pair(patient).await;
    let now = telearm_server::store::now_ms();
    // After the plan was written (its exercises are looked for): 30 s of elbow flexion (6
    // repetitions), then a session of 30 s of shoulder abduction.
    let elbow = stream_session(app.addr(), &token, &elbow_stream(3000, 90.0), now + 1).await;
    let abd = stream_session(app.addr(), &token, &abduction_stream(3000, 90.0), now + 2).await;
    let r = doc
        .get(&format!("/api/v1/sessions/{elbow}/rom"))
        .await
        .json();
    let sets = r["rom"]["sets"].as_array().unwrap();
    let pres = doc
        .get(&format!("/api/v1/patients/{patient}/prescriptions"))
        .await
        .body;
    assert_eq!(sets.len(), 1, "{sets:?} {pres} {}", r["session"]);
    assert_eq!(
        (sets[0]["source"].as_str(), sets[0]["exercise"].as_str()),
        (Some("attributed"), Some("elbow_flexion"))
    );
    assert_eq!(sets[0]["repetition_count"], 6);
    let r = doc.get(&format!("/api/v1/sessions/{abd}/rom")).await.json();
    assert!(r["rom"]["sets"].as_array().unwrap().is_empty());
    let p = doc
        .get(&format!("/api/v1/patients/{patient}/progress"))
        .await
        .json();
    assert_eq!(p["session_count"], 1);
    assert!(p["joints"][1]["points"].as_array().unwrap().is_empty());
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn live_stream_reaches_the_physician() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        format!("ws://{}/api/v1/patients/{patient}/live", app.addr()),
    )
    .unwrap();
    req.headers_mut()
        .insert("cookie", doc.cookie.clone().unwrap().parse().unwrap());
    let (mut live, _) = tokio_tungstenite::connect_async(req).await.unwrap();
    let sid = Uuid::new_v4();
    let mut ws = agent(app.addr(), &token).await;
    send(&mut ws, &start(sid, 0)).await;
    recv(&mut ws).await.unwrap();
    let samples = elbow_stream(20, 90.0);
    send(&mut ws, &batch(sid, 0, &samples)).await;
    recv(&mut ws).await.unwrap();
    let mut got = Vec::new();
    while got.len() < 2 {
        let m = tokio::time::timeout(
            std::time::Duration::from_secs(10),
            futures_util::StreamExt::next(&mut live),
        )
        .await
        .unwrap()
        .unwrap()
        .unwrap();
        if let tokio_tungstenite::tungstenite::Message::Text(t) = m {
            got.push(serde_json::from_str::<serde_json::Value>(t.as_str()).unwrap());
        }
    }
    assert_eq!(got[0]["type"], "session_started");
    assert_eq!(got[1]["type"], "samples");
    assert_eq!(got[1]["samples"].as_array().unwrap().len(), 20);
    assert_eq!(got[1]["session_id"], sid.to_string());
    app.server.shutdown().await.unwrap();
}

/// The patient's language: the physician sets it in the clinical context, the patient's
/// app reads it with its device token and may change it; a revoked device may do neither.
#[tokio::test]
async fn the_patients_language_reaches_the_device_and_back() {
    let app = TestApp::spawn().await;
    let mut alice = app.user("alice", Role::Physician).await;
    let patient = alice.create_patient("Ana").await;
    let (device, token) = alice.pair(patient).await;
    let addr = app.addr();
    let device_get = |token: String| async move {
        let (status, text) = raw_request(
            addr,
            &format!("GET /api/v1/device/language HTTP/1.1\r\nAuthorization: Bearer {token}\r\n"),
            b"",
        )
        .await;
        (
            status,
            text.split("\r\n\r\n").nth(1).unwrap_or("").to_owned(),
        )
    };
    let device_post = |token: String, body: &'static str| async move {
        raw_request(
            addr,
            &format!(
                "POST /api/v1/device/language HTTP/1.1\r\nAuthorization: Bearer {token}\r\nContent-Type: application/json\r\n"
            ),
            body.as_bytes(),
        )
        .await
        .0
    };
    // English until someone says otherwise
    let (status, body) = device_get(token.clone()).await;
    assert_eq!(status, 200, "{body}");
    assert!(body.contains(r#""language":"en""#), "{body}");

    // the physician sets Spanish in the clinical context: the device reads it
    let r = alice
        .post_json(
            &format!("/api/v1/patients/{patient}/clinical"),
            &serde_json::json!({"diagnosis": "stroke", "icd10": null, "affected_side": "left",
                                "dominant_side": "right", "language": "es"}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let (_, body) = device_get(token.clone()).await;
    assert!(body.contains(r#""language":"es""#), "{body}");

    // the patient switches back to English in the app: the physician's page shows it
    assert_eq!(
        device_post(token.clone(), r#"{"language":"en"}"#).await,
        200
    );
    let p = alice.get(&format!("/api/v1/patients/{patient}")).await;
    assert_eq!(p.json()["language"], "en", "{}", p.body);
    // not a language, or not the body's shape: 400, nothing changed
    assert_eq!(
        device_post(token.clone(), r#"{"language":"fr"}"#).await,
        400
    );
    assert_eq!(device_post(token.clone(), r#"{"lang":"es"}"#).await, 400);
    let p = alice.get(&format!("/api/v1/patients/{patient}")).await;
    assert_eq!(p.json()["language"], "en");

    // without a token, with a wrong one or after revocation: 401
    assert_eq!(device_get("nope".into()).await.0, 401);
    assert_eq!(
        device_post("nope".into(), r#"{"language":"es"}"#).await,
        401
    );
    let r = alice
        .post_json(
            &format!("/api/v1/patients/{patient}/devices/{device}/revoke"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(device_get(token.clone()).await.0, 401);
    assert_eq!(device_post(token, r#"{"language":"es"}"#).await, 401);
}

/// Deleting a session by hand (an operator's `DELETE FROM sessions`) deletes its stored
/// chunks with it on both backends: SQLite through the foreign key's ON DELETE CASCADE,
/// PostgreSQL (schema 9, no foreign key on `session_chunks`) through the
/// `sessions_delete_chunks` trigger. Another session's chunks stay.
#[tokio::test]
async fn deleting_a_session_deletes_its_chunks_and_only_its() {
    use sqlx::Connection;
    let app = TestApp::spawn().await;
    let mut doc = app.user("dora", Role::Physician).await;
    let patient = doc.create_patient("Chunk Owner").await;
    let (_, token) = doc.pair(patient).await;
    let samples = elbow_stream(1000, 60.0);
    let gone = stream_session(app.addr(), &token, &samples, 1_700_000_000_000).await;
    let kept = stream_session(app.addr(), &token, &samples, 1_700_000_100_000).await;

    async fn chunks_of(conn: &mut sqlx::AnyConnection, sid: Uuid) -> i64 {
        sqlx::query_scalar::<_, i64>(
            "SELECT CAST(COUNT(*) AS BIGINT) FROM session_chunks WHERE session_id = $1",
        )
        .bind(sid.to_string())
        .fetch_one(conn)
        .await
        .unwrap()
    }
    sqlx::any::install_default_drivers();
    let url = match &app.server.database {
        telearm_server::store::Location::Sqlite(p) => format!("sqlite://{}", p.display()),
        telearm_server::store::Location::Postgres(u) => u.clone(),
    };
    let mut conn = sqlx::AnyConnection::connect(&url).await.unwrap();
    // SQLite checks foreign keys only when asked to, per connection.
    if url.starts_with("sqlite:") {
        sqlx::query("PRAGMA foreign_keys = ON")
            .execute(&mut conn)
            .await
            .unwrap();
    }
    // The end is acknowledged before the session's batches are merged (in the background):
    // wait until both sessions are merged, so that the delete does not meet a merge.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let unmerged = sqlx::query_scalar::<_, i64>(
            "SELECT CAST(COUNT(*) AS BIGINT) FROM sessions WHERE chunks_merged_at_ms IS NULL",
        )
        .fetch_one(&mut conn)
        .await
        .unwrap();
        if unmerged == 0 {
            break;
        }
        assert!(std::time::Instant::now() < deadline, "sessions not merged");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    assert!(chunks_of(&mut conn, gone).await > 0, "no chunks stored");
    assert!(chunks_of(&mut conn, kept).await > 0, "no chunks stored");
    sqlx::query("DELETE FROM sessions WHERE id = $1")
        .bind(gone.to_string())
        .execute(&mut conn)
        .await
        .unwrap();
    assert_eq!(chunks_of(&mut conn, gone).await, 0);
    assert!(chunks_of(&mut conn, kept).await > 0);
}
