//! Uploading spooled sessions to the server over the ingest WebSocket
//! (docs/ingest-protocol.md), with reconnects and acknowledged deletion.
//!
//! The spool on disk is the truth: on every (re)connection the uploader reads it and
//! sends everything in it, in order; an entry leaves the spool only when the server's
//! acknowledgement says it is durably stored (`BatchAck` for a batch, `SessionEnded` for a
//! session's start and end entries). The server recognises re-sent batches, so sending
//! too much is harmless and sending too little cannot happen.

use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use telearm_wire::{AgentMessage, PROTOCOL_VERSION, ServerMessage};
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use uuid::Uuid;

use crate::spool::{Spool, SpooledBatch};

/// Messages sent but not yet acknowledged on one connection, at most.
const WINDOW: usize = 32;
/// Reconnect delay: doubles from the first to the last value, with full jitter.
const BACKOFF_FIRST: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(15);

/// Label of a spool entry: start and end sort around the batches of their session.
pub fn entry_label(msg: &AgentMessage) -> String {
    match msg {
        AgentMessage::SessionStart(s) => format!("{}-a-start", s.session_id),
        AgentMessage::Batch(b) => format!("{}-b{:010}", b.session_id, b.seq),
        AgentMessage::SessionEnd { session_id, .. } => format!("{session_id}-z-end"),
        AgentMessage::Hello { .. } => "hello".into(),
    }
}

/// Where to upload.
#[derive(Debug, Clone)]
pub struct UploadTarget {
    /// `ws://HOST:PORT/api/v1/ingest` (or `wss://`).
    pub ingest_url: String,
    pub device_token: String,
}

#[derive(Debug, Clone, PartialEq)]
pub enum LinkState {
    Connecting,
    Online,
    Offline { reason: String },
}

/// What the patient's status line shows about the upload.
#[derive(Debug, Clone, PartialEq)]
pub struct UploadStatus {
    pub state: LinkState,
    /// Entries in the spool (batches, starts and ends not yet acknowledged).
    pub queued: usize,
    pub queued_bytes: u64,
    /// Batches acknowledged since the agent started.
    pub acked_batches: u64,
}

/// Stores a message durably, then tells the uploader. Returns once it is on disk.
pub fn enqueue(
    spool: &Mutex<Spool>,
    notify: &mpsc::UnboundedSender<SpooledBatch>,
    msg: &AgentMessage,
) -> Result<(), crate::spool::SpoolError> {
    let entry = {
        let mut spool = spool.lock().unwrap_or_else(|e| e.into_inner());
        spool.push(&entry_label(msg), msg.to_json().as_bytes())?
    };
    // The uploader may have stopped (shutting down); the entry is on disk for next time.
    let _ = notify.send(entry);
    Ok(())
}

/// Runs until `stop` turns true and (if `drain` was requested by then) the spool is
/// empty, or until `stop` turns true while offline.
pub async fn run(
    target: UploadTarget,
    spool: Arc<Mutex<Spool>>,
    mut new_entries: mpsc::UnboundedReceiver<SpooledBatch>,
    status: watch::Sender<UploadStatus>,
    mut stop: watch::Receiver<bool>,
) {
    let mut attempt: u32 = 0;
    let mut acked_batches = 0u64;
    loop {
        if *stop.borrow() && queued(&spool).0 == 0 {
            return;
        }
        publish(&status, &spool, LinkState::Connecting, acked_batches);
        let result = connection(
            &target,
            &spool,
            &mut new_entries,
            &status,
            &mut stop,
            &mut acked_batches,
        )
        .await;
        let reason = match result {
            Ok(()) => return, // stopped with an empty spool
            Err(ConnectionEnd::Failed { reason, was_online }) => {
                if was_online {
                    attempt = 0;
                }
                reason
            }
        };
        tracing::warn!(%reason, "upload connection lost; will retry");
        publish(
            &status,
            &spool,
            LinkState::Offline { reason },
            acked_batches,
        );
        let delay = backoff(attempt);
        attempt = attempt.saturating_add(1);
        tokio::select! {
            _ = tokio::time::sleep(delay) => {}
            _ = stop.changed() => {
                if queued(&spool).0 > 0 {
                    // Stopping while offline: what is queued stays on disk for next time.
                    return;
                }
            }
        }
    }
}

enum ConnectionEnd {
    Failed { reason: String, was_online: bool },
}

fn failed(reason: impl std::fmt::Display, was_online: bool) -> ConnectionEnd {
    ConnectionEnd::Failed {
        reason: reason.to_string(),
        was_online,
    }
}

async fn connection(
    target: &UploadTarget,
    spool: &Mutex<Spool>,
    new_entries: &mut mpsc::UnboundedReceiver<SpooledBatch>,
    status: &watch::Sender<UploadStatus>,
    stop: &mut watch::Receiver<bool>,
    acked_batches: &mut u64,
) -> Result<(), ConnectionEnd> {
    let mut request = target
        .ingest_url
        .as_str()
        .into_client_request()
        .map_err(|e| failed(e, false))?;
    let bearer = format!("Bearer {}", target.device_token)
        .parse()
        .map_err(|_| {
            failed(
                "device token is not valid in an HTTP header: pair again",
                false,
            )
        })?;
    request.headers_mut().insert("authorization", bearer);
    let connect = tokio_tungstenite::connect_async(request);
    let (mut ws, _) = tokio::time::timeout(Duration::from_secs(10), connect)
        .await
        .map_err(|_| failed("connecting timed out", false))?
        .map_err(|e| {
            failed(
                format!("cannot connect to {}: {e}", target.ingest_url),
                false,
            )
        })?;

    let hello = AgentMessage::Hello {
        protocol_version: PROTOCOL_VERSION,
        agent_version: concat!("telearm-agent ", env!("CARGO_PKG_VERSION")).into(),
    };
    ws.send(Message::Text(hello.to_json().into()))
        .await
        .map_err(|e| failed(e, false))?;
    match tokio::time::timeout(Duration::from_secs(10), next_server_message(&mut ws)).await {
        Ok(Ok(ServerMessage::Welcome { .. })) => {}
        Ok(Ok(ServerMessage::Error { message, .. })) => {
            return Err(failed(
                format!("server refused the agent: {message}"),
                false,
            ));
        }
        Ok(Ok(other)) => return Err(failed(format!("expected welcome, got {other:?}"), false)),
        Ok(Err(e)) => return Err(failed(e, false)),
        Err(_) => return Err(failed("no welcome from the server within 10 s", false)),
    }
    publish(status, spool, LinkState::Online, *acked_batches);

    // Disk is authoritative: forget what was announced before this point, then read it.
    while new_entries.try_recv().is_ok() {}
    let mut queue: VecDeque<SpooledBatch> = {
        let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
        spool.pending().map_err(|e| failed(e, true))?.into()
    };
    let mut known: HashSet<String> = queue.iter().map(|e| e.label.clone()).collect();
    let mut in_flight: HashMap<String, SpooledBatch> = HashMap::new();
    // Start and end entries wait for SessionEnded.
    let mut session_entries: HashMap<Uuid, Vec<SpooledBatch>> = HashMap::new();

    loop {
        while in_flight.len() < WINDOW {
            let Some(entry) = queue.pop_front() else {
                break;
            };
            let text = String::from_utf8_lossy(&entry.payload).into_owned();
            match AgentMessage::parse(&text) {
                Ok(AgentMessage::SessionStart(s)) => {
                    session_entries
                        .entry(s.session_id)
                        .or_default()
                        .push(entry.clone());
                }
                Ok(AgentMessage::SessionEnd { session_id, .. }) => {
                    session_entries
                        .entry(session_id)
                        .or_default()
                        .push(entry.clone());
                }
                Ok(AgentMessage::Batch(_)) => {
                    in_flight.insert(entry.label.clone(), entry.clone());
                }
                Ok(AgentMessage::Hello { .. }) | Err(_) => {
                    tracing::error!(label = %entry.label, "unreadable spool entry set aside");
                    remove(spool, &entry);
                    continue;
                }
            }
            ws.send(Message::Text(text.into()))
                .await
                .map_err(|e| failed(e, true))?;
        }
        publish(status, spool, LinkState::Online, *acked_batches);
        if *stop.borrow() && queue.is_empty() && in_flight.is_empty() && session_entries.is_empty()
        {
            let _ = ws.close(None).await;
            return Ok(());
        }
        tokio::select! {
            msg = next_server_message(&mut ws) => {
                match msg.map_err(|e| failed(e, true))? {
                    ServerMessage::BatchAck { session_id, seq, .. } => {
                        let label = format!("{session_id}-b{seq:010}");
                        if let Some(entry) = in_flight.remove(&label) {
                            remove(spool, &entry);
                            known.remove(&label);
                            *acked_batches += 1;
                        }
                    }
                    ServerMessage::SessionEnded { session_id } => {
                        for entry in session_entries.remove(&session_id).unwrap_or_default() {
                            known.remove(&entry.label);
                            remove(spool, &entry);
                        }
                    }
                    ServerMessage::SessionIncomplete { session_id, missing } => {
                        // Cannot happen while we only delete acknowledged batches; keep the
                        // end queued for the next connection and say so loudly.
                        tracing::error!(%session_id, ?missing, "server reports missing batches");
                        session_entries.remove(&session_id);
                    }
                    ServerMessage::Error { code, message, seq } => {
                        tracing::error!(?code, %message, ?seq, "server error");
                        if let Some(seq) = seq {
                            // A batch the server will never take (conflicting content):
                            // set it aside so the queue is not stuck on it forever.
                            let found = in_flight.keys().find(|l| l.ends_with(&format!("-b{seq:010}"))).cloned();
                            if let Some(label) = found && let Some(entry) = in_flight.remove(&label) {
                                remove(spool, &entry);
                            }
                        }
                    }
                    ServerMessage::SessionStarted { .. } | ServerMessage::Welcome { .. } => {}
                }
            }
            entry = new_entries.recv() => {
                if let Some(entry) = entry && known.insert(entry.label.clone()) {
                    queue.push_back(entry);
                }
            }
            _ = stop.changed() => {}
        }
    }
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next_server_message(ws: &mut Ws) -> Result<ServerMessage, String> {
    loop {
        match ws.next().await {
            Some(Ok(Message::Text(text))) => {
                return ServerMessage::parse(&text).map_err(|e| format!("bad server message: {e}"));
            }
            Some(Ok(Message::Close(frame))) => {
                return Err(match frame {
                    Some(f) => format!("server closed the connection ({}: {})", f.code, f.reason),
                    None => "server closed the connection".into(),
                });
            }
            Some(Ok(_)) => {} // ping/pong/binary: nothing for us
            Some(Err(e)) => return Err(e.to_string()),
            None => return Err("connection closed".into()),
        }
    }
}

fn remove(spool: &Mutex<Spool>, entry: &SpooledBatch) {
    let mut spool = spool.lock().unwrap_or_else(|e| e.into_inner());
    if let Err(e) = spool.remove(entry) {
        tracing::error!(label = %entry.label, error = %e, "cannot remove acknowledged entry");
    }
}

fn queued(spool: &Mutex<Spool>) -> (usize, u64) {
    let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
    (spool.len(), spool.used_bytes())
}

fn publish(
    status: &watch::Sender<UploadStatus>,
    spool: &Mutex<Spool>,
    state: LinkState,
    acked: u64,
) {
    let (queued, queued_bytes) = queued(spool);
    status.send_replace(UploadStatus {
        state,
        queued,
        queued_bytes,
        acked_batches: acked,
    });
}

/// Exponential backoff with full jitter (delay uniform in [d/2, d], d doubling).
fn backoff(attempt: u32) -> Duration {
    let d = BACKOFF_FIRST
        .saturating_mul(1u32 << attempt.min(16))
        .min(BACKOFF_MAX);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|t| t.subsec_nanos())
        .unwrap_or(0);
    let frac = 0.5 + 0.5 * f64::from(nanos % 1000) / 1000.0;
    d.mul_f64(frac)
}
