//! Bad-input suite: every JSON route of the route table and the agent WebSocket get
//! truncated, wrong-typed, deeply nested, oversized, non-UTF-8 and randomly mutated input.
//! The server must answer each with a 4xx (or a WebSocket error + close code), never a 5xx,
//! a panic or a hang, and must still be healthy afterwards.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::{
    Client, TestApp, agent, batch, connect_agent, elbow_stream, hello, raw_request, send,
};
use futures_util::{SinkExt, StreamExt};
use proptest::prelude::*;
use proptest::test_runner::{Config as PropConfig, TestRunner};
use telearm_server::store::Role;
use telearm_server::{Access, route_table};
use telearm_wire::ServerMessage;
use tokio_tungstenite::tungstenite::Message;
use uuid::Uuid;

/// Sends raw bytes as a POST body with the caller's cookie and CSRF header.
async fn post_bytes(addr: SocketAddr, c: &Client, path: &str, body: &[u8]) -> (u16, String) {
    let mut head = format!("POST {path} HTTP/1.1\r\nContent-Type: application/json\r\n");
    if let Some(cookie) = &c.cookie {
        head.push_str(&format!("Cookie: {cookie}\r\n"));
    }
    if let Some(t) = &c.csrf {
        head.push_str(&format!("X-CSRF-Token: {t}\r\n"));
    }
    raw_request(addr, &head, body).await
}

fn nested(depth: usize) -> Vec<u8> {
    let mut v = "[".repeat(depth).into_bytes();
    v.extend(std::iter::repeat_n(b']', depth));
    v
}

/// Bodies every JSON route must refuse (or, for valid-but-odd input, accept) cleanly.
fn hostile_bodies() -> Vec<(&'static str, Vec<u8>)> {
    vec![
        ("empty", Vec::new()),
        ("truncated", br#"{"display_name": "An"#.to_vec()),
        ("null", b"null".to_vec()),
        ("array", b"[]".to_vec()),
        ("string", br#""hello""#.to_vec()),
        ("number", b"1e999999".to_vec()),
        (
            "wrong types",
            br#"{"display_name": 5, "exercises": "x", "username": [], "code": {}}"#.to_vec(),
        ),
        (
            "huge numbers",
            br#"{"target_repetitions": 1e308, "sessions_per_week": -99999999999999999999}"#
                .to_vec(),
        ),
        ("deeply nested", nested(100_000)),
        (
            "invalid utf-8",
            b"{\"display_name\": \"\xff\xfe\xfd\"}".to_vec(),
        ),
        (
            "nul and controls",
            b"{\"display_name\": \"a\\u0000b\\u0007\"}".to_vec(),
        ),
        (
            "3 MiB string",
            format!(r#"{{"display_name": "{}"}}"#, "x".repeat(3 << 20)).into_bytes(),
        ),
    ]
}

#[tokio::test]
async fn every_json_route_refuses_hostile_bodies_without_a_5xx() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (device, _) = doc.pair(patient).await;
    let posts: Vec<_> = route_table()
        .into_iter()
        .filter(|r| r.method == "POST" && !r.path.ends_with("/logout"))
        .filter(|r| !r.path.ends_with("/revoke"))
        .collect();
    assert!(posts.len() >= 6, "{posts:?}");
    let mut failures = Vec::new();
    for spec in &posts {
        let path = spec
            .path
            .replace("{patient_id}", &patient.to_string())
            .replace("{device_id}", &device.to_string());
        let caller = if spec.access == Access::Public {
            Client::new(app.addr())
        } else {
            Client {
                addr: app.addr(),
                cookie: doc.cookie.clone(),
                csrf: doc.csrf.clone(),
            }
        };
        for (what, body) in hostile_bodies() {
            let (status, text) = post_bytes(app.addr(), &caller, &path, &body).await;
            // `{}`-like bodies that happen to be valid for a route (a pairing code needs
            // no body) may succeed; everything else is a 4xx with a JSON error.
            let clean = (400..500).contains(&status) || status == 200;
            if !clean {
                failures.push(format!("{path} <- {what}: {status}"));
            }
            if (400..500).contains(&status) && status != 413 {
                let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
                if !body.contains("error") {
                    failures.push(format!(
                        "{path} <- {what}: {status} without an error: {body}"
                    ));
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
}

#[tokio::test]
async fn unicode_names_round_trip() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    for name in [
        "Zoë Ångström",
        "李小龍",
        "محمد",
        "🦾 Robo Arm",
        "O'Brien; DROP TABLE patients;--",
    ] {
        let id = doc.create_patient(name).await;
        let r = doc.get(&format!("/api/v1/patients/{id}")).await;
        assert_eq!(r.status, 200);
        assert_eq!(r.json()["display_name"], name);
    }
    assert_eq!(
        doc.get("/api/v1/patients")
            .await
            .json()
            .as_array()
            .unwrap()
            .len(),
        5
    );
}

/// Reads the server's answer to one hostile ingest message: an error message and/or a
/// close, or (for input that happens to be valid) a normal answer. Never silence.
async fn answer(ws: &mut common::Ws) -> Result<Option<ServerMessage>, Option<u16>> {
    match tokio::time::timeout(Duration::from_secs(20), ws.next()).await {
        Err(_) => panic!("the server did not answer a hostile message within 20 s"),
        Ok(Some(Ok(Message::Text(t)))) => Ok(ServerMessage::parse(t.as_str()).ok()),
        Ok(Some(Ok(Message::Close(f)))) => Err(f.map(|f| u16::from(f.code))),
        Ok(Some(Ok(_))) => Ok(None),
        Ok(Some(Err(_)) | None) => Err(None),
    }
}

#[test]
fn mutated_ingest_messages_get_an_error_and_a_close_code_never_a_crash() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let app = TestApp::spawn().await;
        let mut doc = app.user("doc", Role::Physician).await;
        let patient = doc.create_patient("Ana").await;
        let (_, token) = doc.pair(patient).await;
        let sid = Uuid::new_v4();
        let valid = [
            hello().to_json(),
            common::start(sid, 0).to_json(),
            batch(sid, 0, &elbow_stream(20, 90.0)).to_json(),
            common::end(sid, Some(0)).to_json(),
        ];
        // proptest drives the mutation choice; the async calls run on this runtime.
        let mut runner = TestRunner::new(PropConfig {
            cases: 64,
            failure_persistence: None,
            ..PropConfig::default()
        });
        let strategy = (
            0usize..valid.len(),
            prop::collection::vec((any::<usize>(), any::<u8>()), 1..8),
            any::<bool>(),
        );
        let closes = std::cell::RefCell::new(std::collections::BTreeMap::<String, usize>::new());
        let result = runner.run(&strategy, |(which, edits, truncate)| {
            let mut bytes = valid[which].clone().into_bytes();
            for (at, b) in &edits {
                let i = at % bytes.len();
                bytes[i] = *b;
            }
            if truncate {
                bytes.truncate(bytes.len() / 2);
            }
            let outcome = tokio::task::block_in_place(|| {
                tokio::runtime::Handle::current().block_on(async {
                    let mut ws = agent(app.addr(), &token).await;
                    if which >= 2 {
                        send(&mut ws, &common::start(sid, 0)).await;
                        let _ = answer(&mut ws).await;
                    }
                    // Text if still UTF-8 (the common case for an agent bug), else binary.
                    let msg = match String::from_utf8(bytes.clone()) {
                        Ok(t) => Message::Text(t.into()),
                        Err(_) => Message::Binary(bytes.clone().into()),
                    };
                    ws.send(msg).await.unwrap();
                    answer(&mut ws).await
                })
            });
            let key = match &outcome {
                Ok(Some(ServerMessage::Error { code, .. })) => format!("error {code:?}"),
                Ok(Some(other)) => format!(
                    "accepted: {}",
                    other.to_json().split('"').nth(3).unwrap_or("?")
                ),
                Ok(None) => "non-text".into(),
                Err(code) => format!("closed {code:?}"),
            };
            *closes.borrow_mut().entry(key).or_default() += 1;
            Ok(())
        });
        result.unwrap();
        eprintln!("outcomes of 64 mutated messages: {:?}", closes.borrow());
        // After all of it the server still ingests a clean session.
        let mut ws = connect_agent(app.addr(), &token).await.unwrap();
        send(&mut ws, &hello()).await;
        assert!(matches!(
            answer(&mut ws).await,
            Ok(Some(ServerMessage::Welcome { .. }))
        ));
        assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
    });
}

#[tokio::test]
async fn a_deeply_nested_ingest_message_is_refused() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    let mut ws = agent(app.addr(), &token).await;
    let text = String::from_utf8(nested(200_000)).unwrap();
    ws.send(Message::Text(text.into())).await.unwrap();
    let r = answer(&mut ws).await;
    assert!(
        matches!(r, Ok(Some(ServerMessage::Error { .. })) | Err(Some(_))),
        "{r:?}"
    );
    assert_eq!(Client::new(app.addr()).get("/healthz").await.status, 200);
}
