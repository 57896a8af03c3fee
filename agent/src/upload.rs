//! Uploading spooled sessions to the server over the ingest WebSocket
//! (docs/ingest-protocol.md), with reconnects and acknowledged deletion.
//!
//! The spool on disk is the truth: on every (re)connection the uploader reads it and
//! sends everything in it, in order; an entry leaves the spool only when the server's
//! acknowledgement says it is durably stored (`BatchAck` for a batch, `SessionEnded` for a
//! session's start, set marks, pain ratings and end entries). The server recognises re-sent batches, so sending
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

use crate::spool::{EntryKey, Spool, SpooledBatch, decode_entry, encode_entry, is_binary_batch};

/// Messages sent but not yet acknowledged on one connection, at most.
const WINDOW: usize = 32;
/// Reconnect delay: doubles from the first to the last value, with "equal jitter"
/// ([`backoff`]).
const BACKOFF_FIRST: Duration = Duration::from_millis(250);
const BACKOFF_MAX: Duration = Duration::from_secs(15);

/// Label of a spool entry ([`EntryKey::label`]): start and end sort around the batches of
/// their session.
pub fn entry_label(msg: &AgentMessage) -> String {
    EntryKey::of(msg).map_or_else(|| "hello".into(), |k| k.label())
}

/// Where to upload.
#[derive(Debug, Clone)]
pub struct UploadTarget {
    /// `ws://HOST:PORT/api/v1/ingest` (or `wss://`).
    pub ingest_url: String,
    pub device_token: String,
    /// PEM of the only CAs trusted for `wss://` (from `pair --ca-cert`); `None` = the
    /// computer's trusted roots.
    pub ca_cert_pem: Option<String>,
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
    let payload = encode_entry(msg)?;
    let entry = {
        let mut spool = spool.lock().unwrap_or_else(|e| e.into_inner());
        spool.push(&entry_label(msg), &payload)?
    };
    // The uploader may have stopped (shutting down); the entry is on disk for next time.
    let _ = notify.send(entry);
    Ok(())
}

/// Runs until `stop` is true and the spool is empty (everything acknowledged). The
/// caller decides how long to wait for that after asking to stop.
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
        // A stop request does not cut the retries short: the caller bounds how long it
        // waits for the queue to drain, and whatever is left stays on disk for next time.
        tokio::select! {
            _ = tokio::time::sleep(delay) => {}
            _ = stop.changed() => {}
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
    let tls = crate::tls::connector_for(&target.ingest_url, target.ca_cert_pem.as_deref())
        .map_err(|e| failed(e, false))?;
    let connect = tokio_tungstenite::connect_async_tls_with_config(request, None, false, tls);
    let (mut ws, _) = tokio::time::timeout(Duration::from_secs(10), connect)
        .await
        .map_err(|_| failed("connecting timed out", false))?
        .map_err(|e| {
            let why = crate::tls::explain(&e);
            failed(
                format!("cannot connect to {}: {why}", target.ingest_url),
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
    // Batches go as binary frames (protocol version 2, docs/ingest-protocol.md §3a) when
    // the server's welcome allows it: 20x cheaper to parse than JSON on the server.
    let binary_batches =
        match tokio::time::timeout(Duration::from_secs(10), next_server_message(&mut ws)).await {
            Ok(Ok(ServerMessage::Welcome {
                protocol_version, ..
            })) => telearm_wire::binary_batches_allowed(protocol_version),
            Ok(Ok(ServerMessage::Error { message, .. })) => {
                return Err(failed(
                    format!("server refused the agent: {message}"),
                    false,
                ));
            }
            Ok(Ok(other)) => return Err(failed(format!("expected welcome, got {other:?}"), false)),
            Ok(Err(e)) => return Err(failed(e, false)),
            Err(_) => return Err(failed("no welcome from the server within 10 s", false)),
        };
    publish(status, spool, LinkState::Online, *acked_batches);

    // Disk is authoritative: forget what was announced before this point, then read it.
    while new_entries.try_recv().is_ok() {}
    let mut queue: VecDeque<SpooledBatch> = {
        let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
        spool.pending().map_err(|e| failed(e, true))?.into()
    };
    // Entries by their key (spool.rs): what is queued or in flight, so that one announced
    // again is not sent twice.
    let key_of = |e: &SpooledBatch| {
        e.key.or_else(|| {
            decode_entry(&e.payload)
                .ok()
                .as_ref()
                .and_then(EntryKey::of)
        })
    };
    let mut known: HashSet<EntryKey> = queue.iter().filter_map(key_of).collect();
    let mut in_flight: HashMap<EntryKey, SpooledBatch> = HashMap::new();
    // Start, set mark, pain and end entries wait for SessionEnded.
    let mut session_entries: HashMap<Uuid, Vec<SpooledBatch>> = HashMap::new();

    loop {
        while in_flight.len() < WINDOW {
            let Some(entry) = queue.pop_front() else {
                break;
            };
            let decoded = decode_entry(&entry.payload);
            let key = match &decoded {
                Ok(msg) => EntryKey::of(msg),
                Err(_) => None,
            };
            let text = match (decoded, key) {
                (Ok(AgentMessage::Batch(b)), Some(key)) => {
                    in_flight.insert(key, entry.clone());
                    if binary_batches {
                        // Stored as the frame it is sent as; a JSON one of an older agent
                        // parsed and validated, so it encodes.
                        let frame = if is_binary_batch(&entry.payload) {
                            entry.payload.clone()
                        } else {
                            b.to_binary().map_err(|e| failed(e, true))?
                        };
                        ws.send(Message::Binary(frame.into()))
                            .await
                            .map_err(|e| failed(e, true))?;
                        continue;
                    }
                    AgentMessage::Batch(b).to_json()
                }
                (Ok(msg), Some(key)) => {
                    session_entries
                        .entry(key.session())
                        .or_default()
                        .push(entry.clone());
                    msg.to_json()
                }
                (Ok(_) | Err(_), _) => {
                    tracing::error!(label = %entry.label, "unreadable spool entry set aside");
                    remove(spool, &entry);
                    continue;
                }
            };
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
                        let key = EntryKey::Batch { session: session_id, seq };
                        if let Some(entry) = in_flight.remove(&key) {
                            remove(spool, &entry);
                            known.remove(&key);
                            *acked_batches += 1;
                        }
                    }
                    ServerMessage::SessionEnded { session_id } => {
                        for entry in session_entries.remove(&session_id).unwrap_or_default() {
                            if let Some(key) = key_of(&entry) {
                                known.remove(&key);
                            }
                            remove(spool, &entry);
                        }
                    }
                    ServerMessage::SessionIncomplete { session_id, missing } => {
                        // Batches we still hold are on their way (or go at the next
                        // connection): keep the end queued. Batches we no longer hold were
                        // damaged on this disk and set aside at start-up (spool.rs): they can
                        // never come, so end the session with that gap (`last_seq: null`
                        // skips the server's completeness check; its quality flags count
                        // the gap) instead of asking forever.
                        let held = |seq: &u64| {
                            let key = EntryKey::Batch { session: session_id, seq: *seq };
                            in_flight.contains_key(&key) || queue.iter().any(|e| key_of(e) == Some(key))
                        };
                        let end_at = session_entries.get(&session_id).and_then(|entries| {
                            entries.iter().find_map(|e| {
                                match decode_entry(&e.payload) {
                                    Ok(AgentMessage::SessionEnd { ended_at_unix_ms, .. }) => {
                                        Some(ended_at_unix_ms)
                                    }
                                    _ => None,
                                }
                            })
                        });
                        match end_at {
                            Some(ended_at_unix_ms) if !missing.iter().any(held) => {
                                tracing::warn!(
                                    %session_id,
                                    lost = missing.len(),
                                    "batches damaged on this computer are missing on the server; \
                                     ending the session with that gap"
                                );
                                let end = AgentMessage::SessionEnd {
                                    session_id,
                                    ended_at_unix_ms,
                                    last_seq: None,
                                };
                                ws.send(Message::Text(end.to_json().into()))
                                    .await
                                    .map_err(|e| failed(e, true))?;
                            }
                            _ => {
                                tracing::warn!(%session_id, ?missing, "server is missing batches still queued here; ending later");
                                session_entries.remove(&session_id);
                            }
                        }
                    }
                    ServerMessage::Error { code, message, seq } => {
                        tracing::error!(?code, %message, ?seq, "server error");
                        if let Some(seq) = seq {
                            // A batch the server will never take (conflicting content):
                            // set it aside so the queue is not stuck on it forever.
                            let found = in_flight
                                .keys()
                                .find(|k| matches!(k, EntryKey::Batch { seq: s, .. } if *s == seq))
                                .copied();
                            if let Some(key) = found && let Some(entry) = in_flight.remove(&key) {
                                remove(spool, &entry);
                            }
                        }
                    }
                    ServerMessage::SessionStarted { .. } | ServerMessage::Welcome { .. } => {}
                }
            }
            entry = new_entries.recv() => {
                if let Some(entry) = entry {
                    match key_of(&entry) {
                        Some(key) if !known.insert(key) => {}
                        _ => queue.push_back(entry),
                    }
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

/// Exponential backoff with "equal jitter": the delay is uniform in [d/2, d], d doubling; the
/// agents of a failed instance come back spread over d/2 (125 ms at the first attempt).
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

/// The uploader against the real server (spawned on a random loopback port with a fresh
/// SQLite file): everything queued reaches the server exactly once and leaves the spool,
/// also across a server restart in the middle.
#[cfg(test)]
pub(crate) mod server_tests {
    use super::*;
    use std::net::SocketAddr;
    use telearm_server::store::Role;
    use telearm_wire::{Batch, Sample, SessionStart, Side};

    const PASSWORD: &str = "a long enough test password";

    struct Http {
        base: String,
        cookie: String,
        csrf: String,
    }

    impl Http {
        fn post(&self, path: &str, body: serde_json::Value) -> serde_json::Value {
            let mut resp = ureq::post(format!("{}{path}", self.base))
                .header("Cookie", &self.cookie)
                .header("X-CSRF-Token", &self.csrf)
                .send_json(body)
                .unwrap();
            resp.body_mut().read_json().unwrap()
        }
        fn get(&self, path: &str) -> serde_json::Value {
            let mut resp = ureq::get(format!("{}{path}", self.base))
                .header("Cookie", &self.cookie)
                .call()
                .unwrap();
            resp.body_mut().read_json().unwrap()
        }
    }

    async fn start_server(
        db: &std::path::Path,
        listen: SocketAddr,
    ) -> telearm_server::RunningServer {
        let mut config = telearm_server::Config::new(db.to_path_buf());
        config.listen = listen;
        telearm_server::spawn(config).await.unwrap()
    }

    /// A status channel as `run` starts it.
    pub(crate) fn new_status() -> (watch::Sender<UploadStatus>, watch::Receiver<UploadStatus>) {
        watch::channel(UploadStatus {
            state: LinkState::Connecting,
            queued: 0,
            queued_bytes: 0,
            acked_batches: 0,
        })
    }

    /// A whole session (start, `batches` batches of 100 samples at 100 Hz, end) as the
    /// agent spools it; also used by the TLS tests.
    pub(crate) fn messages(session_id: Uuid, batches: u64) -> Vec<AgentMessage> {
        let mut out = vec![AgentMessage::SessionStart(SessionStart {
            session_id,
            side: Side::Right,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: 1_765_000_000_000,
            sample_rate_hz: 100.0,
            calibration_quality: 1.0,
        })];
        for seq in 0..batches {
            let samples = (0..100)
                .map(|i| {
                    let n = seq * 100 + i;
                    Sample {
                        t_us: n as i64 * 10_000,
                        angles_deg: [0.0, 0.0, 0.0, (n % 140) as f32, 0.0, 0.0, 0.0],
                        orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                    }
                })
                .collect();
            out.push(AgentMessage::Batch(Batch {
                session_id,
                seq,
                samples,
            }));
        }
        out.push(AgentMessage::SessionEnd {
            session_id,
            ended_at_unix_ms: 1_765_000_000_000 + batches as i64 * 1000,
            last_seq: batches.checked_sub(1),
        });
        out
    }

    #[test]
    fn queued_sessions_reach_the_server_once_across_a_restart() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let tmp = tempfile::tempdir().unwrap();
        let db = tmp.path().join("server.db");
        let server = rt.block_on(start_server(&db, SocketAddr::from(([127, 0, 0, 1], 0))));
        let addr = server.addr;
        rt.block_on(telearm_server::admin::create_account(
            &server.db,
            "dr",
            "Dr",
            Role::Physician,
            PASSWORD,
        ))
        .unwrap();
        let base = format!("http://{addr}/api/v1");
        let mut login = ureq::post(format!("{base}/auth/login"))
            .send_json(serde_json::json!({"username": "dr", "password": PASSWORD}))
            .unwrap();
        let cookie = login
            .headers()
            .get("set-cookie")
            .unwrap()
            .to_str()
            .unwrap()
            .split(';')
            .next()
            .unwrap()
            .to_string();
        let body: serde_json::Value = login.body_mut().read_json().unwrap();
        let http = Http {
            base: base.clone(),
            cookie,
            csrf: body["csrf_token"].as_str().unwrap().into(),
        };
        let patient = http.post("/patients", serde_json::json!({"display_name": "P"}));
        let patient_id = patient["id"].as_str().unwrap().to_string();
        let code = http.post(
            &format!("/patients/{patient_id}/pairing-codes"),
            serde_json::json!({}),
        );
        let mut paired = ureq::post(format!("{base}/pair"))
            .send_json(serde_json::json!({"code": code["code"], "device_name": "test"}))
            .unwrap();
        let paired: serde_json::Value = paired.body_mut().read_json().unwrap();
        let target = UploadTarget {
            ingest_url: format!("ws://{addr}/api/v1/ingest"),
            device_token: paired["device_token"].as_str().unwrap().into(),
            ca_cert_pem: None,
        };

        // Two sessions queued while offline (as after a day without internet).
        let (spool, _) = Spool::open(&tmp.path().join("spool"), 64 << 20).unwrap();
        let spool = Arc::new(Mutex::new(spool));
        let (tx, rx) = mpsc::unbounded_channel();
        let first = Uuid::new_v4();
        let second = Uuid::new_v4();
        for msg in messages(first, 30)
            .iter()
            .chain(messages(second, 20).iter())
        {
            enqueue(&spool, &tx, msg).unwrap();
        }
        let (status_tx, status_rx) = new_status();
        let (stop_tx, stop_rx) = watch::channel(false);
        // Restart the server after the first acknowledgements arrived.
        let uploader = rt.spawn(run(target, Arc::clone(&spool), rx, status_tx, stop_rx));
        let mut status = status_rx.clone();
        rt.block_on(async {
            tokio::time::timeout(
                Duration::from_secs(30),
                status.wait_for(|s| s.acked_batches >= 5),
            )
            .await
            .unwrap()
            .unwrap();
        });
        rt.block_on(server.shutdown()).unwrap();
        let server = rt.block_on(start_server(&db, addr));
        let _ = stop_tx.send(true); // drain what is left, then stop
        rt.block_on(async { tokio::time::timeout(Duration::from_secs(60), uploader).await })
            .unwrap()
            .unwrap();
        assert_eq!(
            spool.lock().unwrap().len(),
            0,
            "everything acknowledged left the spool"
        );

        for (session, batches) in [(first, 30), (second, 20)] {
            let samples = http.get(&format!("/sessions/{session}/samples"));
            let samples = samples.as_array().unwrap();
            assert_eq!(
                samples.len(),
                batches * 100,
                "session {session}: each sample once"
            );
            let times: Vec<i64> = samples
                .iter()
                .map(|s| s["t_us"].as_i64().unwrap())
                .collect();
            assert!(times.windows(2).all(|w| w[0] < w[1]));
        }
        rt.block_on(server.shutdown()).unwrap();
    }
}
