//! Magnetic-trust spans end to end (protocol version 4): an agent reports where the field
//! was not trusted, the server stores each span once, and the session's results name the
//! angles it touched, their times (hand-computed below) and the quality they leave.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::*;
use telearm_server::store::Role;
use telearm_wire::{
    AgentMessage, ErrorCode, FieldKind, FieldSpan, Sample, Segment, ServerMessage, close_code,
};
use uuid::Uuid;

fn span(
    sid: Uuid,
    index: u32,
    segment: Segment,
    kind: FieldKind,
    s: (i64, i64),
    sigma: f32,
) -> AgentMessage {
    AgentMessage::Field(FieldSpan {
        session_id: sid,
        span_index: index,
        segment,
        kind,
        start_t_us: s.0 * 1_000_000,
        end_t_us: s.1 * 1_000_000,
        peak_heading_sigma_deg: sigma,
        peak_correction_deg: (kind == FieldKind::Bent).then_some(30.0),
    })
}

/// Sends `samples` as batches of 100 (seq 0, 1, ...), each acknowledged before the next.
async fn send_acked(ws: &mut Ws, sid: Uuid, samples: &[Sample]) {
    for (i, c) in samples.chunks(100).enumerate() {
        send(ws, &batch(sid, i as u64, c)).await;
        assert!(matches!(recv(ws).await, Ok(ServerMessage::BatchAck { .. })));
    }
}

#[tokio::test]
async fn field_spans_are_stored_once_and_reported_per_angle() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("P").await;
    let (_, token) = doc.pair(patient).await;
    let sid = Uuid::new_v4();
    let samples = elbow_stream(3000, 90.0); // 0-29.99 s
    let mut ws = agent(app.addr(), &token).await;
    send(&mut ws, &start(sid, 1_700_000_000_000)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    send_acked(&mut ws, sid, &samples).await;
    // A bent field at the forearm 5-20 s, a rejected one at the upper arm 10-15 s whose
    // heading 1-sigma reached 7 deg (above the 5 deg that make a session fair).
    let bent = span(sid, 0, Segment::Forearm, FieldKind::Bent, (5, 20), 2.3);
    send(&mut ws, &bent).await;
    send(
        &mut ws,
        &span(
            sid,
            1,
            Segment::UpperArm,
            FieldKind::Rejected,
            (10, 15),
            7.0,
        ),
    )
    .await;
    // The same span again is a duplicate (no answer); a different one with its index a
    // conflict, answered without closing.
    send(&mut ws, &bent).await;
    send(
        &mut ws,
        &span(sid, 0, Segment::Hand, FieldKind::Bent, (5, 20), 2.3),
    )
    .await;
    match recv(&mut ws).await {
        Ok(ServerMessage::Error {
            code: ErrorCode::Malformed,
            message,
            ..
        }) => assert!(message.contains("field span"), "{message}"),
        other => panic!("expected the conflict, got {other:?}"),
    }
    send(&mut ws, &end(sid, Some(29))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));

    let rom = doc.get(&format!("/api/v1/sessions/{sid}/rom")).await;
    assert_eq!(rom.status, 200, "{}", rom.body);
    let field = &rom.json()["rom"]["field"];
    let spans = field["spans"].as_array().unwrap();
    assert_eq!(spans.len(), 2, "{field}");
    assert_eq!(spans[0]["segment"], "forearm");
    assert_eq!(spans[0]["kind"], "bent");
    assert_eq!(spans[0]["start_s"], 5.0);
    assert_eq!(spans[0]["peak_correction_deg"], 30.0);
    assert_eq!(
        spans[0]["joints"],
        serde_json::json!([
            "elbow_flexion",
            "forearm_pronation",
            "wrist_flexion",
            "wrist_deviation"
        ])
    );
    let joint = |name: &str| {
        field["joints"]
            .as_array()
            .unwrap()
            .iter()
            .find(|j| j["joint"] == name)
            .cloned()
    };
    // Elbow: both segments touched, 15 s bent and 5 s rejected; the shoulder only by the
    // upper arm; the wrist only by the forearm's bent field.
    let elbow = joint("elbow_flexion").unwrap();
    assert_eq!(
        (elbow["bent_s"].as_f64(), elbow["rejected_s"].as_f64()),
        (Some(15.0), Some(5.0))
    );
    assert_eq!(elbow["worst_heading_sigma_deg"], 7.0);
    let shoulder = joint("shoulder_flexion").unwrap();
    assert_eq!(
        (shoulder["bent_s"].as_f64(), shoulder["rejected_s"].as_f64()),
        (Some(0.0), Some(5.0))
    );
    let wrist = joint("wrist_deviation").unwrap();
    assert_eq!(
        (wrist["bent_s"].as_f64(), wrist["rejected_s"].as_f64()),
        (Some(15.0), Some(0.0))
    );
    let quality = &rom.json()["rom"]["quality"];
    assert_eq!(quality["flag"], "fair", "{quality}");
    assert!(
        quality["reasons"].as_array().unwrap().iter().any(|r| r
            .as_str()
            .unwrap()
            .starts_with("upper_arm heading uncertain to 7.0 deg")),
        "{quality}"
    );

    // A span arriving after the end (an agent that resent it late) is stored and the
    // results are computed again.
    let mut ws = agent(app.addr(), &token).await;
    send(
        &mut ws,
        &span(sid, 2, Segment::Hand, FieldKind::Rejected, (25, 28), 1.0),
    )
    .await;
    send(&mut ws, &end(sid, Some(29))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    let rom = doc.get(&format!("/api/v1/sessions/{sid}/rom")).await;
    assert_eq!(
        rom.json()["rom"]["field"]["spans"]
            .as_array()
            .unwrap()
            .len(),
        3
    );
    let wrist = rom.json()["rom"]["field"]["joints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|j| j["joint"] == "wrist_flexion")
        .cloned()
        .unwrap();
    assert_eq!(wrist["rejected_s"].as_f64(), Some(3.0));
}

/// A protocol-3 agent has no field spans: one sent anyway is a protocol violation.
#[tokio::test]
async fn field_spans_need_protocol_version_4() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("P").await;
    let (_, token) = doc.pair(patient).await;
    let mut ws = connect_agent(app.addr(), &token).await.unwrap();
    send(
        &mut ws,
        &AgentMessage::Hello {
            protocol_version: 3,
            agent_version: "old".into(),
        },
    )
    .await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Welcome {
            protocol_version: 3,
            ..
        })
    ));
    let sid = Uuid::new_v4();
    send(&mut ws, &start(sid, 1_700_000_000_000)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    send(
        &mut ws,
        &span(sid, 0, Segment::Hand, FieldKind::Rejected, (1, 4), 1.0),
    )
    .await;
    match recv(&mut ws).await {
        Ok(ServerMessage::Error {
            code: ErrorCode::ProtocolViolation,
            message,
            ..
        }) => assert!(message.contains("protocol version 4"), "{message}"),
        other => panic!("expected a protocol violation, got {other:?}"),
    }
    assert_eq!(
        recv(&mut ws).await,
        Err(Some(close_code::PROTOCOL_VIOLATION))
    );
}

/// Whether "no span" means "no disturbance": the field report says what the agent could
/// measure, from the protocol version its hello announced (stored with the session) and
/// the calibration quality it sent (below 0.5: no sensor calibration, 6D).
#[tokio::test]
async fn the_report_says_whether_the_field_was_measured() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("P").await;
    let (_, token) = doc.pair(patient).await;
    let samples = elbow_stream(500, 90.0);
    let mut cases = Vec::new();
    for (protocol_version, quality, want) in [
        (telearm_wire::PROTOCOL_VERSION, 0.95, "reported"),
        (telearm_wire::PROTOCOL_VERSION, 0.4, "no_magnetometer"),
        (3, 0.95, "older_agent"),
    ] {
        let mut ws = connect_agent(app.addr(), &token).await.unwrap();
        send(
            &mut ws,
            &AgentMessage::Hello {
                protocol_version,
                agent_version: "test".into(),
            },
        )
        .await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::Welcome { .. })
        ));
        let sid = Uuid::new_v4();
        let AgentMessage::SessionStart(mut s) = start(sid, 1_700_000_000_000) else {
            unreachable!()
        };
        s.calibration_quality = quality;
        send(&mut ws, &AgentMessage::SessionStart(s)).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionStarted { .. })
        ));
        send_acked(&mut ws, sid, &samples).await;
        send(&mut ws, &end(sid, Some(4))).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionEnded { .. })
        ));
        cases.push((sid, want));
    }
    for (sid, want) in cases {
        let rom = doc.get(&format!("/api/v1/sessions/{sid}/rom")).await;
        let field = &rom.json()["rom"]["field"];
        assert_eq!(field["measured"], want, "{field}");
        assert_eq!(field["spans"].as_array().map(Vec::len), Some(0));
    }
}
