//! The ingest socket end to end on a real server (loopback, fresh database): binary
//! batch frames next to JSON ones, and the version negotiation that allows them.
use super::*;
use crate::auth::token_hash;
use crate::store::{Role, now_ms};
use telearm_wire::{Batch, Side};
use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

struct App {
    server: crate::RunningServer,
    token: String,
    _dir: tempfile::TempDir,
}

async fn app() -> App {
    let dir = tempfile::tempdir().unwrap();
    let mut config = crate::Config::new(dir.path().join("ingest.db"));
    config.listen = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let server = crate::spawn(config).await.unwrap();
    let db = &server.db;
    let user = crate::admin::create_account(db, "doc", "Doc", Role::Physician, "password-1234")
        .await
        .unwrap();
    let patient = db.create_patient(user, "Ana", None, "").await.unwrap();
    db.create_pairing_code(&token_hash("code"), patient.id, user, now_ms() + 60_000)
        .await
        .unwrap();
    let token = "a-device-token".to_owned();
    db.redeem_pairing_code(&token_hash("code"), "test", &token_hash(&token))
        .await
        .unwrap()
        .unwrap();
    App {
        server,
        token,
        _dir: dir,
    }
}

async fn connect(app: &App) -> Ws {
    let mut req = format!("ws://{}/api/v1/ingest", app.server.addr)
        .into_client_request()
        .unwrap();
    req.headers_mut().insert(
        "authorization",
        format!("Bearer {}", app.token).parse().unwrap(),
    );
    tokio_tungstenite::connect_async(req).await.unwrap().0
}

async fn send(ws: &mut Ws, m: &AgentMessage) {
    ws.send(tungstenite::Message::Text(m.to_json().into()))
        .await
        .unwrap();
}

async fn send_binary(ws: &mut Ws, frame: Vec<u8>) {
    ws.send(tungstenite::Message::Binary(frame.into()))
        .await
        .unwrap();
}

/// Next server message, or the close code.
async fn recv(ws: &mut Ws) -> Result<ServerMessage, Option<u16>> {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(20), ws.next())
            .await
            .unwrap();
        match m {
            Some(Ok(tungstenite::Message::Text(t))) => {
                return Ok(ServerMessage::parse(t.as_str()).unwrap());
            }
            Some(Ok(tungstenite::Message::Close(f))) => {
                return Err(f.map(|f| u16::from(f.code)));
            }
            Some(Ok(_)) => continue,
            Some(Err(_)) | None => return Err(None),
        }
    }
}

async fn hello(ws: &mut Ws, protocol_version: u32) -> Result<ServerMessage, Option<u16>> {
    let m = AgentMessage::Hello {
        protocol_version,
        agent_version: "ingest test".into(),
    };
    send(ws, &m).await;
    recv(ws).await
}

/// The session start of a right-arm elbow flexion at 100 Hz.
fn start_message(session_id: Uuid) -> AgentMessage {
    AgentMessage::SessionStart(SessionStart {
        session_id,
        side: Side::Right,
        exercise: "elbow_flexion".into(),
        started_at_unix_ms: now_ms(),
        sample_rate_hz: 100.0,
        calibration_quality: 0.9,
    })
}

async fn start(ws: &mut Ws) -> Uuid {
    let session_id = Uuid::new_v4();
    send(ws, &start_message(session_id)).await;
    assert_eq!(
        recv(ws).await,
        Ok(ServerMessage::SessionStarted { session_id })
    );
    session_id
}

/// 100 Hz elbow flexion with values that are not exact in binary floating point.
fn samples(first: usize, n: usize) -> Vec<Sample> {
    (first..first + n)
        .map(|i| {
            let elbow = 0.13 * i as f32;
            let half = elbow.to_radians() / 2.0;
            Sample {
                t_us: i as i64 * 10_000,
                angles_deg: [0.1, -0.2, 0.3, elbow, 1.7, -3.3, 2.9],
                orientations: [
                    [1.0, 0.0, 0.0, 0.0],
                    [half.cos(), half.sin(), 0.0, 0.0],
                    [half.cos(), 0.0, half.sin(), 0.0],
                    [half.cos(), 0.0, 0.0, half.sin()],
                ],
            }
        })
        .collect()
}

fn ack(session_id: Uuid, seq: u64, duplicate: bool) -> Result<ServerMessage, Option<u16>> {
    Ok(ServerMessage::BatchAck {
        session_id,
        seq,
        duplicate,
    })
}

/// A device revoked while connected: its next session start gets the reason and close
/// 4003, and nothing of that session is stored (the writer checks the device in the
/// transaction that would store it); a batch sent right behind the start is not
/// acknowledged.
#[tokio::test]
async fn a_device_revoked_while_connected_cannot_start_a_session() {
    let app = app().await;
    let mut ws = connect(&app).await;
    hello(&mut ws, 2).await.unwrap();
    let first = start(&mut ws).await;
    let db = &app.server.db;
    let device = db
        .device_by_token_hash(&token_hash(&app.token))
        .await
        .unwrap()
        .unwrap();
    assert!(
        db.revoke_device(device.patient_id, device.id)
            .await
            .unwrap()
    );
    let session_id = Uuid::new_v4();
    send(&mut ws, &start_message(session_id)).await;
    let batch = Batch {
        session_id,
        seq: 0,
        samples: samples(0, 10),
    };
    send_binary(&mut ws, batch.to_binary().unwrap()).await;
    match recv(&mut ws).await {
        Ok(ServerMessage::Error { message, .. }) => {
            assert!(message.contains("revoked"), "{message}");
        }
        other => panic!("expected the reason, got {other:?}"),
    }
    assert_eq!(recv(&mut ws).await, Err(Some(close_code::UNAUTHORIZED)));
    assert!(db.session(session_id).await.unwrap().is_none());
    assert!(db.session(first).await.unwrap().is_some());
}

#[tokio::test]
async fn binary_and_json_batches_store_the_same_samples() {
    let app = app().await;
    let mut ws = connect(&app).await;
    let welcome = hello(&mut ws, 2).await.unwrap();
    assert!(matches!(
        welcome,
        ServerMessage::Welcome {
            protocol_version: 2,
            ..
        }
    ));
    // Session A: binary, JSON, binary; session B: the same samples all in JSON.
    let a = start(&mut ws).await;
    let b = start(&mut ws).await;
    let parts = [samples(0, 10), samples(10, 10), samples(20, 1000)];
    for (seq, s) in parts.iter().enumerate() {
        let batch = |session_id| Batch {
            session_id,
            seq: seq as u64,
            samples: s.clone(),
        };
        if seq == 1 {
            send(&mut ws, &AgentMessage::Batch(batch(a))).await;
        } else {
            send_binary(&mut ws, batch(a).to_binary().unwrap()).await;
        }
        send(&mut ws, &AgentMessage::Batch(batch(b))).await;
    }
    for seq in 0..3 {
        assert_eq!(recv(&mut ws).await, ack(a, seq, false));
        assert_eq!(recv(&mut ws).await, ack(b, seq, false));
    }
    // A binary resend is recognised as a duplicate of the stored batch.
    let again = Batch {
        session_id: a,
        seq: 0,
        samples: parts[0].clone(),
    };
    send_binary(&mut ws, again.to_binary().unwrap()).await;
    assert_eq!(recv(&mut ws).await, ack(a, 0, true));
    let from_binary = app.server.db.samples(a).await.unwrap();
    let from_json = app.server.db.samples(b).await.unwrap();
    assert_eq!(from_binary.len(), 1020);
    assert_eq!(from_binary, from_json);
    // Stored values are the sent ones within the documented quantisation (0.01 deg).
    let sent: Vec<Sample> = parts.concat();
    for (got, want) in from_binary.iter().zip(&sent) {
        assert_eq!(got.t_us, want.t_us);
        assert!((got.angles_deg[3] - want.angles_deg[3]).abs() <= 0.005 + 1e-4);
    }
    for sid in [a, b] {
        let end = AgentMessage::SessionEnd {
            session_id: sid,
            ended_at_unix_ms: now_ms(),
            last_seq: Some(2),
        };
        send(&mut ws, &end).await;
        assert_eq!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionEnded { session_id: sid })
        );
    }
    assert_eq!(app.server.db.samples(a).await.unwrap(), from_json);
    // The server's merge hook cached each ended session's ROM report.
    app.server.writer.settle().await.unwrap();
    for sid in [a, b] {
        assert!(app.server.db.session_result(sid).await.unwrap().is_some());
    }
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn version_1_gets_version_1_and_no_binary_frames() {
    let app = app().await;
    let mut ws = connect(&app).await;
    assert!(matches!(
        hello(&mut ws, 1).await,
        Ok(ServerMessage::Welcome {
            protocol_version: 1,
            ..
        })
    ));
    let sid = start(&mut ws).await;
    // JSON batches work as before.
    let batch = Batch {
        session_id: sid,
        seq: 0,
        samples: samples(0, 10),
    };
    send(&mut ws, &AgentMessage::Batch(batch.clone())).await;
    assert_eq!(recv(&mut ws).await, ack(sid, 0, false));
    let mut binary = batch;
    binary.seq = 1;
    send_binary(&mut ws, binary.to_binary().unwrap()).await;
    match recv(&mut ws).await {
        Ok(ServerMessage::Error {
            code: ErrorCode::Malformed,
            message,
            ..
        }) => assert!(message.contains("protocol version 2"), "{message}"),
        other => panic!("expected a malformed error, got {other:?}"),
    }
    assert_eq!(recv(&mut ws).await, Err(Some(close_code::MALFORMED)));
    // Nothing of the refused binary batch was stored.
    assert_eq!(app.server.db.samples(sid).await.unwrap().len(), 10);

    // Versions this server does not speak are refused with 4001 as before.
    let mut ws = connect(&app).await;
    match hello(&mut ws, 5).await {
        Ok(ServerMessage::Error {
            code: ErrorCode::UnsupportedVersion,
            message,
            ..
        }) => assert!(message.contains("[1, 2, 3, 4]"), "{message}"),
        other => panic!("expected unsupported_version, got {other:?}"),
    }
    assert_eq!(
        recv(&mut ws).await,
        Err(Some(close_code::UNSUPPORTED_VERSION))
    );
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn bad_binary_frames_close_with_a_clear_error() {
    let app = app().await;
    // Binary before hello: out of sequence like any other message.
    let mut ws = connect(&app).await;
    send_binary(&mut ws, vec![b'T', b'B', 1, 0]).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            ..
        })
    ));
    assert_eq!(
        recv(&mut ws).await,
        Err(Some(close_code::PROTOCOL_VIOLATION))
    );

    let mut good = None;
    for (what, mutate) in [
        (
            "truncated",
            &(|f: &mut Vec<u8>| f.truncate(f.len() - 1)) as &dyn Fn(&mut Vec<u8>),
        ),
        ("NaN", &|f: &mut Vec<u8>| {
            f[52..56].copy_from_slice(&f32::NAN.to_le_bytes());
        }),
        ("layout version", &|f: &mut Vec<u8>| f[2] = 9),
    ] {
        let mut ws = connect(&app).await;
        hello(&mut ws, 2).await.unwrap();
        let sid = start(&mut ws).await;
        let mut frame = Batch {
            session_id: sid,
            seq: 0,
            samples: samples(0, 10),
        }
        .to_binary()
        .unwrap();
        mutate(&mut frame);
        send_binary(&mut ws, frame).await;
        match recv(&mut ws).await {
            Ok(ServerMessage::Error {
                code: ErrorCode::Malformed,
                message,
                ..
            }) => assert!(!message.is_empty(), "{what}"),
            other => panic!("{what}: expected a malformed error, got {other:?}"),
        }
        assert_eq!(
            recv(&mut ws).await,
            Err(Some(close_code::MALFORMED)),
            "{what}"
        );
        assert!(
            app.server.db.samples(sid).await.unwrap().is_empty(),
            "{what}"
        );
        good = Some(sid);
    }
    assert!(good.is_some());
    app.server.shutdown().await.unwrap();
}
