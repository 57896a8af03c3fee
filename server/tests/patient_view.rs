//! The patient view (server/src/patient_view.rs) against the real server: a physician makes
//! a link, the patient opens it and sees their own summary and live stream; everything else
//! is refused (physician routes, other patients, write routes, revoked and expired links,
//! another physician's attempts).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::time::Duration;

use common::*;
use futures_util::StreamExt;
use telearm_server::patient_view::{CLOSE_ACCESS_ENDED, LINK_INVALID};
use telearm_server::store::{PatientViewLink, Role, now_ms};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use uuid::Uuid;

const NOTES: &str = "physician-only note: hemiparesis after left MCA stroke";

/// A patient of `doc` with a prescription (elbow 10..120, 12 repetitions, 3 a week) and
/// one recorded session of elbow cycles 0..90 deg after it, without set marks (counted
/// through the prescribed exercise's repetitions); returns (patient, device token).
async fn patient_with_history(doc: &mut Client, app: &TestApp, name: &str) -> (Uuid, String) {
    let r = doc
        .post_json(
            "/api/v1/patients",
            &serde_json::json!({"display_name": name, "notes": NOTES}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let patient: Uuid = r.json()["id"].as_str().unwrap().parse().unwrap();
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/prescriptions"),
            &serde_json::json!({"exercises": ["elbow_flexion"], "target_repetitions": 12,
                "sessions_per_week": 3,
                "targets": [{"joint": "elbow_flexion", "min_deg": 10.0, "max_deg": 120.0}]}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let (_, token) = doc.pair(patient).await;
    // 30 s of 0.2 Hz cycles 0..90 deg: 6 repetitions, robust range about 89.8 deg
    stream_session(app.addr(), &token, &elbow_stream(3000, 90.0), now_ms() + 1).await;
    (patient, token)
}

/// Creates a link as `doc`; returns (link id, token).
async fn make_link(doc: &mut Client, patient: Uuid) -> (Uuid, String) {
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{patient}/patient-view-links"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let j = r.json();
    let token = j["token"].as_str().unwrap().to_owned();
    assert_eq!(j["path"], format!("/#/me?link={token}"));
    (j["id"].as_str().unwrap().parse().unwrap(), token)
}

/// Opens a link in a fresh browser-like client.
async fn open(app: &TestApp, token: &str) -> (Client, Resp) {
    let mut c = Client::new(app.addr());
    let r = c
        .post_json(
            "/api/v1/patient-view/open",
            &serde_json::json!({ "token": token }),
        )
        .await;
    (c, r)
}

async fn live_socket(app: &TestApp, cookie: &str) -> Ws {
    let mut req = format!("ws://{}/api/v1/patient-view/live", app.addr())
        .into_client_request()
        .unwrap();
    req.headers_mut().insert("cookie", cookie.parse().unwrap());
    tokio_tungstenite::connect_async(req).await.unwrap().0
}

/// Next text frame as JSON, or Err(close code).
async fn next_json(ws: &mut Ws) -> Result<serde_json::Value, Option<u16>> {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("nothing from the live socket within 10 s");
        match m {
            Some(Ok(Message::Text(t))) => return Ok(serde_json::from_str(t.as_str()).unwrap()),
            Some(Ok(Message::Close(f))) => return Err(f.map(|f| u16::from(f.code))),
            Some(Ok(_)) => continue,
            Some(Err(_)) | None => return Err(None),
        }
    }
}

#[tokio::test]
async fn link_shows_only_the_patients_own_summary() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let (ana, _) = patient_with_history(&mut doc, &app, "Ana Lima").await;
    let (ben, _) = patient_with_history(&mut doc, &app, "Ben Ortiz").await;
    let (link_id, token) = make_link(&mut doc, ana).await;

    // the physician's list shows the link without its token
    let list = doc
        .get(&format!("/api/v1/patients/{ana}/patient-view-links"))
        .await;
    assert_eq!(list.status, 200);
    assert_eq!(list.json()[0]["id"], link_id.to_string());
    assert!(!list.body.contains(&token), "token leaked in the list");

    let (mut pat, r) = open(&app, &token).await;
    assert_eq!(r.status, 200, "{}", r.body);
    let set_cookie = r.header("set-cookie").unwrap();
    assert!(
        set_cookie.starts_with("telearm_patient_view="),
        "{set_cookie}"
    );
    for attr in ["HttpOnly", "SameSite=Strict", "Path=/"] {
        assert!(set_cookie.contains(attr), "{set_cookie} lacks {attr}");
    }
    assert_eq!(r.json()["display_name"], "Ana Lima");

    let me = pat.get("/api/v1/patient-view/me").await;
    assert_eq!(me.status, 200);
    assert_eq!(me.json()["display_name"], "Ana Lima");

    let s = pat.get("/api/v1/patient-view/summary").await;
    assert_eq!(s.status, 200, "{}", s.body);
    let j = s.json();
    assert_eq!(j["display_name"], "Ana Lima");
    assert_eq!(j["side"], "right");
    assert_eq!(j["exercise"]["exercise"], "elbow_flexion");
    assert_eq!(j["exercise"]["joint"], "elbow_flexion");
    // The older prescription's target 10..120 became the plan's goal: 120.
    assert_eq!(j["exercise"]["goal_deg"], 120.0);
    assert_eq!(j["exercise"]["direction"], "positive");
    let ex = &j["exercises"][0];
    assert_eq!(
        (ex["exercise"].as_str(), ex["sessions"].as_u64()),
        (Some("elbow_flexion"), Some(1))
    );
    assert_eq!(ex["latest_reached_goal"], false); // about 90 does not reach 120 - 5
    assert_eq!(j["pain_after_missing"], true);
    assert_eq!(j["target_repetitions"], 12);
    assert_eq!(j["sessions_per_week"], 3);
    assert_eq!(j["session_count"], 1);
    let elbow = j["joints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["joint"] == "elbow_flexion")
        .unwrap();
    // the same numbers as the physician's progress for this patient
    let prog = doc
        .get(&format!("/api/v1/patients/{ana}/progress"))
        .await
        .json();
    let pe = prog["joints"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["joint"] == "elbow_flexion")
        .unwrap()
        .clone();
    assert_eq!(elbow["latest_range_deg"], pe["latest_range_deg"]);
    assert_eq!(elbow["target_reached"], false); // 0..90 does not reach 120
    assert_eq!(elbow["sessions"], 1);
    // nothing the patient should not see: notes, physician or device ids, session ids
    let doc_id = doc.get("/api/v1/auth/me").await.json()["user"]["id"].clone();
    for secret in [
        NOTES.to_owned(),
        doc_id.as_str().unwrap().to_owned(),
        prog["joints"][3]["points"][0]["session_id"]
            .as_str()
            .unwrap()
            .to_owned(),
        ben.to_string(),
        "Ben Ortiz".to_owned(),
    ] {
        assert!(
            !s.body.contains(&secret),
            "summary leaks {secret}: {}",
            s.body
        );
    }

    // the patient-view cookie opens no physician route, no other patient, no write route
    for path in [
        "/api/v1/auth/me".to_owned(),
        "/api/v1/patients".to_owned(),
        format!("/api/v1/patients/{ana}"),
        format!("/api/v1/patients/{ana}/progress"),
        format!("/api/v1/patients/{ben}/progress"),
        format!("/api/v1/patients/{ben}/sessions"),
        format!("/api/v1/patients/{ana}/patient-view-links"),
        "/api/v1/admin/audit".to_owned(),
    ] {
        let r = pat.get(&path).await;
        assert_eq!(
            r.status, 401,
            "GET {path} with the patient-view cookie: {}",
            r.body
        );
    }
    for path in [
        format!("/api/v1/patients/{ana}/prescriptions"),
        format!("/api/v1/patients/{ana}/pairing-codes"),
        format!("/api/v1/patients/{ana}/patient-view-links"),
        format!("/api/v1/patients/{ana}/patient-view-links/{link_id}/revoke"),
        "/api/v1/patients".to_owned(),
    ] {
        let r = pat.post_json(&path, &serde_json::json!({})).await;
        assert_eq!(
            r.status, 401,
            "POST {path} with the patient-view cookie: {}",
            r.body
        );
    }
    // the patient-view token under the physicians' cookie name is not a login either
    let value = pat.cookie.clone().unwrap();
    let mut forged = Client::new(app.addr());
    forged.cookie = Some(value.replacen("telearm_patient_view=", "telearm_session=", 1));
    assert_eq!(forged.get("/api/v1/patients").await.status, 401);
    // nor does a physician's cookie open the patient view
    assert_eq!(doc.get("/api/v1/patient-view/summary").await.status, 401);

    // logout ends this browser's session; the link still opens a new one
    let r = pat
        .post_json("/api/v1/patient-view/logout", &serde_json::json!({}))
        .await;
    assert_eq!(r.status, 200);
    pat.cookie = Some(value);
    assert_eq!(pat.get("/api/v1/patient-view/summary").await.status, 401);
    assert_eq!(open(&app, &token).await.1.status, 200);

    // audited: creation by the physician, opening and viewing by the link
    let mut admin = app.user("root", Role::Admin).await;
    let audit = admin.get("/api/v1/admin/audit?limit=50").await.json();
    let actions: Vec<&str> = audit
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["action"].as_str().unwrap())
        .collect();
    for a in [
        "create_patient_view_link",
        "patient_view_open",
        "patient_view_summary",
    ] {
        assert!(actions.contains(&a), "{a} not audited: {actions:?}");
    }
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn live_stream_of_the_own_patient_only_and_stops_on_revocation() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let ana = doc.create_patient("Ana").await;
    let ben = doc.create_patient("Ben").await;
    let (_, ana_token) = doc.pair(ana).await;
    let (_, ben_token) = doc.pair(ben).await;
    let (link_id, token) = make_link(&mut doc, ana).await;
    let (pat, r) = open(&app, &token).await;
    assert_eq!(r.status, 200);
    let mut live = live_socket(&app, pat.cookie.as_deref().unwrap()).await;

    // a cross-origin upgrade is refused
    let mut req = format!("ws://{}/api/v1/patient-view/live", app.addr())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("cookie", pat.cookie.clone().unwrap().parse().unwrap());
    req.headers_mut()
        .insert("origin", "http://evil.example".parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_err());

    // Ben's session first, then Ana's: the patient's socket must see Ana's only
    let (ben_sid, ana_sid) = (Uuid::new_v4(), Uuid::new_v4());
    let mut ben_agent = agent(app.addr(), &ben_token).await;
    send(&mut ben_agent, &start(ben_sid, now_ms())).await;
    recv(&mut ben_agent).await.unwrap();
    send(&mut ben_agent, &batch(ben_sid, 0, &elbow_stream(10, 90.0))).await;
    recv(&mut ben_agent).await.unwrap();
    let mut ana_agent = agent(app.addr(), &ana_token).await;
    send(&mut ana_agent, &start(ana_sid, now_ms())).await;
    recv(&mut ana_agent).await.unwrap();
    send(&mut ana_agent, &batch(ana_sid, 0, &elbow_stream(10, 90.0))).await;
    recv(&mut ana_agent).await.unwrap();
    let first = next_json(&mut live).await.unwrap();
    assert_eq!(first["type"], "session_started");
    assert_eq!(first["session_id"], ana_sid.to_string());
    let second = next_json(&mut live).await.unwrap();
    assert_eq!(second["type"], "samples");
    assert_eq!(second["session_id"], ana_sid.to_string());
    assert_eq!(second["samples"].as_array().unwrap().len(), 10);

    // revoking the link closes the open socket (code 4401) and refuses everything after
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{ana}/patient-view-links/{link_id}/revoke"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 200, "{}", r.body);
    let closed = loop {
        match next_json(&mut live).await {
            Ok(_) => continue,
            Err(code) => break code,
        }
    };
    assert_eq!(closed, Some(CLOSE_ACCESS_ENDED));
    let mut pat = pat;
    assert_eq!(pat.get("/api/v1/patient-view/summary").await.status, 401);
    let r = open(&app, &token).await.1;
    assert_eq!(r.status, 401);
    assert_eq!(r.json()["error"], LINK_INVALID);
    let mut req = format!("ws://{}/api/v1/patient-view/live", app.addr())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("cookie", pat.cookie.clone().unwrap().parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_err());
    // revoking twice: 404
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{ana}/patient-view-links/{link_id}/revoke"),
            &serde_json::json!({}),
        )
        .await;
    assert_eq!(r.status, 404);
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn expired_wrong_and_foreign_links_are_refused() {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let mut other = app.user("other", Role::Physician).await;
    let ana = doc.create_patient("Ana").await;
    let ben = doc.create_patient("Ben").await;
    let doc_id: Uuid = doc.get("/api/v1/auth/me").await.json()["user"]["id"]
        .as_str()
        .unwrap()
        .parse()
        .unwrap();

    // lifetime bounds
    for days in [0, 91, -3] {
        let r = doc
            .post_json(
                &format!("/api/v1/patients/{ana}/patient-view-links"),
                &serde_json::json!({ "valid_days": days }),
            )
            .await;
        assert_eq!(r.status, 400, "valid_days {days}: {}", r.body);
    }
    let r = doc
        .post_json(
            &format!("/api/v1/patients/{ana}/patient-view-links"),
            &serde_json::json!({ "valid_days": 7 }),
        )
        .await;
    let j = r.json();
    let span = j["expires_at_ms"].as_i64().unwrap() - j["created_at_ms"].as_i64().unwrap();
    assert_eq!(span, 7 * 86_400_000);

    // an expired link (made through the store, as if 31 days had passed)
    let insert = |expires_at_ms: i64, token: &str| {
        let link = PatientViewLink {
            id: Uuid::new_v4(),
            patient_id: ana,
            created_by: doc_id,
            created_at_ms: now_ms() - 31 * 86_400_000,
            expires_at_ms,
            revoked_at_ms: None,
            last_used_at_ms: None,
        };
        let db = app.server.db.clone();
        let hash = telearm_server::auth::token_hash(token);
        async move { db.create_patient_view_link(&link, &hash).await.unwrap() }
    };
    let expired = "ab".repeat(32);
    insert(now_ms() - 1, &expired).await;
    let r = open(&app, &expired).await.1;
    assert_eq!(r.status, 401);
    assert_eq!(r.json()["error"], LINK_INVALID);
    // wrong and malformed tokens: the same answer
    for bad in ["cd".repeat(32), "not a token".to_owned(), String::new()] {
        let r = open(&app, &bad).await.1;
        assert_eq!(
            (r.status, r.json()["error"].clone()),
            (401, LINK_INVALID.into()),
            "{bad}"
        );
    }
    // a session ends when its link expires, even if the session itself would live on
    let short = "ef".repeat(32);
    insert(now_ms() + 1500, &short).await;
    let (mut pat, r) = open(&app, &short).await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert!(r.json()["expires_at_ms"].as_i64().unwrap() <= now_ms() + 1500);
    assert_eq!(pat.get("/api/v1/patient-view/me").await.status, 200);
    tokio::time::sleep(Duration::from_millis(1700)).await;
    assert_eq!(pat.get("/api/v1/patient-view/me").await.status, 401);

    // another physician can neither make, list nor revoke links of doc's patient
    let (link_id, _) = make_link(&mut doc, ana).await;
    let base = format!("/api/v1/patients/{ana}/patient-view-links");
    assert_eq!(
        other.post_json(&base, &serde_json::json!({})).await.status,
        404
    );
    assert_eq!(other.get(&base).await.status, 404);
    let revoke = format!("{base}/{link_id}/revoke");
    assert_eq!(
        other
            .post_json(&revoke, &serde_json::json!({}))
            .await
            .status,
        404
    );
    // nor can doc revoke Ana's link through Ben's path
    let wrong_path = format!("/api/v1/patients/{ben}/patient-view-links/{link_id}/revoke");
    assert_eq!(
        doc.post_json(&wrong_path, &serde_json::json!({}))
            .await
            .status,
        404
    );
    // CSRF: making a link needs the header like every physician write
    doc.csrf = None;
    assert_eq!(
        doc.post_json(&base, &serde_json::json!({})).await.status,
        403
    );
    app.server.shutdown().await.unwrap();
}
