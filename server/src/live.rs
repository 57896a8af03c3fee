//! Live fan-out of committed batches to physicians' browsers and the patient view.
//!
//! One `tokio::sync::broadcast` channel per watched patient with a bounded buffer of
//! [`LIVE_BUFFER`] messages. Publishing never waits: a browser that falls behind loses the
//! oldest messages and is told how many it skipped (`{"type":"skipped","messages":n}`); a
//! browser whose socket does not accept a message within [`SEND_TIMEOUT`] is dropped. So a
//! slow browser can never slow ingestion. Both live sockets (`/patients/{id}/live` here and
//! `/patient-view/live` in [`crate::patient_view`]) are served by one loop, [`forward`].
//!
//! With `--nats` (several instances), the channel of a patient watched here is also fed by
//! a NATS subscription to the instances that ingest that patient's agent, and a message
//! published here goes to NATS only while another instance watches the patient; a viewer
//! on the agent's own instance still gets it straight from the channel (see
//! [`crate::relay`] and docs/server.md "Several instances: live relay through NATS").
//!
//! Messages (JSON text frames) to the browser:
//! `{"type":"session_started","session_id":..,"side":..,"exercise":..,"sample_rate_hz":..}`,
//! `{"type":"samples","session_id":..,"seq":..,"samples":[Sample...]}`,
//! `{"type":"set_started",..}`, `{"type":"set_ended",..}`,
//! `{"type":"session_ended","session_id":..}`, `{"type":"skipped","messages":n}`, and with
//! `--nats` `{"type":"relay","state":"reconnecting"}` when the connection to NATS is lost
//! (or not made yet when the viewer connects: messages from other instances cannot arrive)
//! and `{"type":"relay","state":"connected"}` when it is back (the stream resumes by itself).

use std::collections::HashMap;
use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{Path, State};
use axum::http::HeaderMap;
use axum::response::Response;
use telearm_wire::Sample;
use tokio::sync::{broadcast, watch};
use uuid::Uuid;

use crate::AppState;
use crate::auth::CurrentUser;
use crate::error::{Error, Result};
use crate::patients::authorized_patient;
use crate::relay::{Relay, RelayState};

/// Messages buffered per patient for slow browsers.
pub const LIVE_BUFFER: usize = 64;
/// A browser that does not take a message within this time is dropped.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(2);
/// How long a new viewer waits for its NATS subscription to be in place before its
/// catch-up is read (only while NATS is connected; normally one round trip to NATS).
pub const READY_WAIT: Duration = Duration::from_secs(1);

/// Per-patient broadcast channels, and the NATS relay when there is one.
#[derive(Debug, Default)]
pub struct LiveHub {
    channels: Mutex<HashMap<Uuid, Channel>>,
    relay: Option<Arc<Relay>>,
}

#[derive(Debug)]
struct Channel {
    tx: broadcast::Sender<Arc<str>>,
    /// Live [`Viewer`]s of this patient here.
    viewers: usize,
    /// The patient's NATS subscription (with `--nats`), ended with the last viewer.
    remote: Option<crate::relay::Subscription>,
}

impl LiveHub {
    /// A hub for one instance (`relay`: the NATS relay, with `--nats`).
    pub fn new(relay: Option<Arc<Relay>>) -> LiveHub {
        LiveHub {
            channels: Mutex::new(HashMap::new()),
            relay,
        }
    }

    /// The NATS relay, if the server has one.
    pub fn relay(&self) -> Option<&Arc<Relay>> {
        self.relay.as_ref()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<Uuid, Channel>> {
        self.channels.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Subscribes to a patient's live messages (with NATS, the first viewer of a patient
    /// here also subscribes to the patient's subject; the last one to leave unsubscribes).
    pub fn subscribe(self: &Arc<Self>, patient: Uuid) -> Viewer {
        let mut map = self.lock();
        let ch = map.entry(patient).or_insert_with(|| Channel {
            tx: broadcast::channel(LIVE_BUFFER).0,
            viewers: 0,
            remote: None,
        });
        ch.viewers += 1;
        if ch.remote.is_none()
            && let Some(relay) = &self.relay
        {
            ch.remote = Some(relay.watch(patient, ch.tx.clone()));
        }
        Viewer {
            hub: self.clone(),
            patient,
            rx: ch.tx.subscribe(),
            ready: ch.remote.as_ref().map(|r| r.ready()),
            relay_state: self.relay.as_ref().map(|r| r.state()),
        }
    }

    /// Whether anybody watches this patient, here or (with NATS) on another instance, so
    /// the caller can skip serialising.
    pub fn has_viewers(&self, patient: Uuid) -> bool {
        self.local_viewers(patient) || self.relay.as_ref().is_some_and(|r| r.wanted(patient))
    }

    fn local_viewers(&self, patient: Uuid) -> bool {
        self.lock().get(&patient).is_some_and(|c| c.viewers > 0)
    }

    /// Publishes a message to this instance's viewers of the patient and, while another
    /// instance watches the patient, to NATS; serialises nothing when nobody watches.
    pub fn publish(&self, patient: Uuid, message: impl FnOnce() -> String) {
        let remote = self.relay.as_ref().filter(|r| r.wanted(patient));
        let map = self.lock();
        let local = map.get(&patient).filter(|c| c.viewers > 0);
        if local.is_none() && remote.is_none() {
            return;
        }
        let text = message();
        if let Some(ch) = local {
            // Straight to the viewers here first: no NATS round trip on the local path.
            let _ = ch.tx.send(Arc::from(text.as_str()));
        }
        drop(map);
        if let Some(relay) = remote {
            relay.offer(patient, text);
        }
    }

    /// Publishes a committed batch.
    pub fn publish_samples(&self, patient: Uuid, session: Uuid, seq: u64, samples: &[Sample]) {
        self.publish(patient, || {
            serde_json::json!({"type": "samples", "session_id": session, "seq": seq, "samples": samples})
                .to_string()
        });
    }

    fn leave(&self, patient: Uuid) {
        let removed = {
            let mut map = self.lock();
            match map.get_mut(&patient) {
                Some(ch) if ch.viewers <= 1 => map.remove(&patient),
                Some(ch) => {
                    ch.viewers -= 1;
                    None
                }
                None => None,
            }
        };
        // The NATS subscription (if any) ends here, outside the lock.
        drop(removed);
    }
}

/// One viewer's subscription to a patient's live messages (see [`LiveHub::subscribe`]);
/// leaves when dropped.
#[derive(Debug)]
pub struct Viewer {
    hub: Arc<LiveHub>,
    patient: Uuid,
    rx: broadcast::Receiver<Arc<str>>,
    ready: Option<watch::Receiver<bool>>,
    relay_state: Option<watch::Receiver<RelayState>>,
}

impl Viewer {
    /// With NATS connected, waits (at most `limit`) until the patient's subscription and
    /// its announcement reached NATS, so that what is read from the database after this
    /// (the catch-up) and what other instances publish after it leave no gap.
    pub async fn ready(&mut self, limit: Duration) {
        let connected = self
            .relay_state
            .as_ref()
            .is_some_and(|s| *s.borrow() == RelayState::Connected);
        if let (true, Some(ready)) = (connected, &mut self.ready) {
            let _ = tokio::time::timeout(limit, ready.wait_for(|r| *r)).await;
        }
    }

    /// The next message (as `broadcast::Receiver::recv`).
    pub async fn recv(&mut self) -> std::result::Result<Arc<str>, broadcast::error::RecvError> {
        self.rx.recv().await
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        self.hub.leave(self.patient);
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
    let mut viewer = state.live.subscribe(id);
    viewer.ready(READY_WAIT).await;
    let first = catch_up(&state.db, id).await;
    let shutdown = state.shutdown.clone();
    let token = state.connections.clone();
    Ok(ws.on_upgrade(move |socket| async move {
        forward(socket, first, viewer, shutdown, None).await;
        drop(token);
    }))
}

/// What a [`Recheck`] returns.
pub type CheckFuture = Pin<Box<dyn Future<Output = Option<CloseFrame>> + Send>>;

/// A periodic check that a live socket's viewer may still watch: `None` = yes, `Some` =
/// close with this frame (the patient view re-checks its link).
pub struct Recheck {
    /// How often.
    pub every: Duration,
    /// The check.
    pub check: Box<dyn FnMut() -> CheckFuture + Send>,
}

fn relay_text(state: RelayState) -> String {
    let s = if state == RelayState::Connected {
        "connected"
    } else {
        "reconnecting"
    };
    format!(r#"{{"type":"relay","state":"{s}"}}"#)
}

async fn send(socket: &mut WebSocket, text: String) -> bool {
    matches!(
        tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Text(text.into()))).await,
        Ok(Ok(()))
    )
}

/// Resolves when the relay's state changes (never without a relay, or once it is gone).
async fn relay_changed(state: &mut Option<watch::Receiver<RelayState>>) -> RelayState {
    if let Some(rx) = state {
        if rx.changed().await.is_ok() {
            return *rx.borrow_and_update();
        }
        *state = None;
    }
    std::future::pending().await
}

/// The one relay loop of both live sockets: sends `first` (the catch-up), then every
/// message of `viewer` (`skipped` when the browser fell more than [`LIVE_BUFFER`] behind,
/// `relay` when the NATS connection is lost or back), until either side closes, the
/// server shuts down or `recheck` says so. A send that takes longer than [`SEND_TIMEOUT`]
/// drops the browser.
pub async fn forward(
    mut socket: WebSocket,
    first: Vec<String>,
    mut viewer: Viewer,
    mut shutdown: watch::Receiver<bool>,
    mut recheck: Option<Recheck>,
) {
    for text in first {
        if !send(&mut socket, text).await {
            return;
        }
    }
    // What the browser was last told about the relay: connected unless told otherwise.
    let mut shown_connected = true;
    let now = viewer.relay_state.as_mut().map(|s| *s.borrow_and_update());
    if let Some(state) = now
        && state != RelayState::Connected
    {
        shown_connected = false;
        if !send(&mut socket, relay_text(state)).await {
            return;
        }
    }
    let mut interval = tokio::time::interval(
        recheck
            .as_ref()
            .map_or(Duration::from_secs(3600), |r| r.every),
    );
    interval.tick().await; // the first tick is immediate; the caller has just checked
    let mut close = None;
    loop {
        tokio::select! {
            msg = viewer.rx.recv() => {
                let text: String = match msg {
                    Ok(t) => t.to_string(),
                    Err(broadcast::error::RecvError::Lagged(n)) => {
                        format!(r#"{{"type":"skipped","messages":{n}}}"#)
                    }
                    Err(broadcast::error::RecvError::Closed) => break,
                };
                if !send(&mut socket, text).await {
                    break;
                }
            }
            state = relay_changed(&mut viewer.relay_state) => {
                let connected = state == RelayState::Connected;
                if connected != shown_connected {
                    shown_connected = connected;
                    if !send(&mut socket, relay_text(state)).await {
                        break;
                    }
                }
            }
            incoming = socket.recv() => {
                match incoming {
                    Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                    Some(Ok(_)) => {}
                }
            }
            _ = interval.tick(), if recheck.is_some() => {
                if let Some(r) = recheck.as_mut()
                    && let Some(frame) = (r.check)().await
                {
                    close = Some(frame);
                    break;
                }
            }
            _ = crate::until_shutdown(&mut shutdown) => break,
        }
    }
    let _ = tokio::time::timeout(SEND_TIMEOUT, socket.send(Message::Close(close))).await;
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
