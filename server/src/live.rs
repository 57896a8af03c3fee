//! Live fan-out of committed batches to physicians' browsers.
//!
//! One `tokio::sync::broadcast` channel per patient with a bounded buffer of
//! [`LIVE_BUFFER`] messages. Publishing never waits: a browser that falls behind loses the
//! oldest messages and is told how many it skipped (`{"type":"skipped","messages":n}`); a
//! browser whose socket does not accept a message within [`SEND_TIMEOUT`] is dropped. So a
//! slow browser can never slow ingestion.
//!
//! Messages (JSON text frames) to the browser:
//! `{"type":"session_started","session_id":..,"side":..,"exercise":..,"sample_rate_hz":..}`,
//! `{"type":"samples","session_id":..,"seq":..,"samples":[Sample...]}`,
//! `{"type":"session_ended","session_id":..}`, `{"type":"skipped","messages":n}`.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::Response;
use telearm_wire::Sample;
use tokio::sync::broadcast;
use uuid::Uuid;

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::{Error, Result};
use crate::patients::authorized_patient;

/// Messages buffered per patient for slow browsers.
pub const LIVE_BUFFER: usize = 64;
/// A browser that does not take a message within this time is dropped.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);

/// Per-patient broadcast channels.
#[derive(Debug, Default)]
pub struct LiveHub {
    channels: Mutex<HashMap<Uuid, broadcast::Sender<Arc<str>>>>,
}

impl LiveHub {
    /// Subscribes to a patient's live messages.
    pub fn subscribe(&self, patient: Uuid) -> broadcast::Receiver<Arc<str>> {
        let mut map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        map.entry(patient)
            .or_insert_with(|| broadcast::channel(LIVE_BUFFER).0)
            .subscribe()
    }

    /// Whether anybody watches this patient (so the caller can skip serialising).
    pub fn has_viewers(&self, patient: Uuid) -> bool {
        let map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        map.get(&patient).is_some_and(|s| s.receiver_count() > 0)
    }

    /// Publishes a message; drops the channel when nobody listens any more.
    pub fn publish(&self, patient: Uuid, message: impl FnOnce() -> String) {
        let mut map = self.channels.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(tx) = map.get(&patient) {
            if tx.receiver_count() == 0 {
                map.remove(&patient);
            } else {
                let _ = tx.send(Arc::from(message()));
            }
        }
    }

    /// Publishes a committed batch.
    pub fn publish_samples(&self, patient: Uuid, session: Uuid, seq: u64, samples: &[Sample]) {
        self.publish(patient, || {
            serde_json::json!({"type": "samples", "session_id": session, "seq": seq, "samples": samples})
                .to_string()
        });
    }
}

/// What a viewer who connects in the middle of a set needs to show it from its start:
/// for the patient's session being recorded (if any), a `session_started`, then for its
/// set in progress a `set_started` (the same shape as the live one) and one `samples`
/// message with the set's stored samples so far (`"catch_up": true`). Sent before the live
/// messages; a viewer drops live samples it already has (by `t_us`).
pub async fn catch_up(db: &crate::store::Db, patient: Uuid) -> Vec<String> {
    let Ok(sessions) = db.sessions_of(patient).await else {
        return Vec::new();
    };
    let Some(s) = sessions.iter().rev().find(|s| s.is_live()) else {
        return Vec::new();
    };
    let mut out = vec![
        serde_json::json!({
            "type": "session_started", "session_id": s.id, "side": s.side,
            "exercise": s.exercise, "sample_rate_hz": s.sample_rate_hz,
            "started_at_unix_ms": s.started_at_ms, "catch_up": true
        })
        .to_string(),
    ];
    let Ok(sets) = db.sets_of(s.id).await else {
        return out;
    };
    let Some(set) = sets.iter().rev().find(|x| x.end_us.is_none()) else {
        return out;
    };
    let plan = set.planned_repetitions.map(|reps| {
        serde_json::json!({
            "prescription_id": set.prescription_id, "item_index": set.item_index,
            "set_number": set.set_number, "sets": set.planned_sets, "repetitions": reps,
            "goal_deg": set.goal_deg, "tolerance_deg": set.tolerance_deg
        })
    });
    out.push(
        serde_json::json!({
            "type": "set_started", "session_id": s.id, "set_index": set.set_index,
            "exercise": set.exercise, "side": set.side, "t_us": set.start_us, "plan": plan,
            "catch_up": true
        })
        .to_string(),
    );
    if let Ok(samples) = db.samples(s.id).await {
        let from = samples.partition_point(|x| x.t_us < set.start_us);
        if from < samples.len() {
            out.push(
                serde_json::json!({
                    "type": "samples", "session_id": s.id, "seq": null,
                    "samples": &samples[from..], "catch_up": true
                })
                .to_string(),
            );
        }
    }
    out
}

/// Refuses a WebSocket upgrade whose `Origin` names another host than `Host`: browsers
/// send cookies with cross-site WebSocket requests (no CORS preflight protects them), so
/// another site's page could otherwise open a logged-in physician's or patient's live
/// stream. Requests without `Origin` (not from a browser) pass; they still need the
/// cookie or link checked after this.
pub fn refuse_cross_origin(headers: &HeaderMap) -> Result<()> {
    if let (Some(origin), Some(host)) = (
        headers.get("origin").and_then(|v| v.to_str().ok()),
        headers.get("host").and_then(|v| v.to_str().ok()),
    ) {
        let origin_host = origin.split("://").nth(1).unwrap_or(origin);
        if origin_host != host {
            return Err(Error::Forbidden("cross-origin live stream refused"));
        }
    }
    Ok(())
}

/// `GET /api/v1/patients/{id}/live` (WebSocket, cookie auth). Cross-site WebSocket
/// hijacking is prevented by the SameSite=Strict cookie and by refusing an `Origin` whose
/// host differs from `Host`.
pub async fn live_ws(
    State(state): State<AppState>,
    me: CurrentUser,
    Path(id): Path<Uuid>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Result<Response> {
    refuse_cross_origin(&headers)?;
    authorized_patient(&state, &me, id).await?;
    state
        .db
        .audit(me.id(), "view_live", Some(id), None, "")
        .await?;
    let rx = state.live.subscribe(id);
    let first = catch_up(&state.db, id).await;
    let shutdown = state.shutdown.clone();
    let token = state.connections.clone();
    Ok(ws.on_upgrade(move |socket| async move {
        relay(socket, first, rx, shutdown).await;
        drop(token);
    }))
}

/// Sends `first`, then every published message, until either side closes.
pub async fn relay(
    mut socket: WebSocket,
    first: Vec<String>,
    mut rx: broadcast::Receiver<Arc<str>>,
    mut shutdown: tokio::sync::watch::Receiver<bool>,
) {
    for text in first {
        match tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Text(text.into()))).await {
            Ok(Ok(())) => {}
            _ => return,
        }
    }
    loop {
        tokio::select! {
            msg = rx.recv() => {
                let text: String = match msg {
                    Ok(t) => t.to_string(),
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        format!(r#"{{"type":"skipped","messages":{n}}}"#)
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                };
                match tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Text(text.into()))).await {
                    Ok(Ok(())) => {}
                    _ => break,
                }
            }
            incoming = socket.recv() => {
                match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                    Some(Ok(_)) => {}
                }
            }
            _ = crate::until_shutdown(&mut shutdown) => break,
        }
    }
    let _ = tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Close(None))).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(origin: Option<&str>, host: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert("host", host.parse().unwrap());
        if let Some(o) = origin {
            h.insert("origin", o.parse().unwrap());
        }
        h
    }

    #[test]
    fn only_same_origin_upgrades_pass() {
        assert!(refuse_cross_origin(&headers(Some("http://clinic:8080"), "clinic:8080")).is_ok());
        assert!(refuse_cross_origin(&headers(Some("https://clinic"), "clinic")).is_ok());
        assert!(refuse_cross_origin(&headers(None, "clinic:8080")).is_ok());
        for other in [
            "https://evil.example",
            "http://clinic:9090",
            "http://clinic.evil:8080",
        ] {
            assert!(
                matches!(
                    refuse_cross_origin(&headers(Some(other), "clinic:8080")),
                    Err(Error::Forbidden(_))
                ),
                "{other}"
            );
        }
    }
}
