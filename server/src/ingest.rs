//! The agent WebSocket (`GET /api/v1/ingest`), protocol in docs/ingest-protocol.md.
//!
//! Each connection has a reader (parses, validates, encodes, queues writes) and a sender
//! that answers in message order: it waits for each queued write's commit before sending
//! its ack, so an ack always means "on disk". Reading continues while earlier batches are
//! being committed (pipelining, at most [`MAX_IN_FLIGHT`] messages ahead).

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, header};
use axum::response::Response;
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use telearm_wire::{
    AgentMessage, ErrorCode, PROTOCOL_VERSION, SUPPORTED_VERSIONS, Sample, ServerMessage,
    SessionStart, close_code, limits,
};
use tokio::sync::{mpsc, oneshot};
use uuid::Uuid;

use crate::AppState;
use crate::auth::token_hash;
use crate::error::{Error, Result};
use crate::store::{BatchOutcome, Device, StartOutcome, StoreError};

/// Messages read ahead of their acknowledgement.
pub const MAX_IN_FLIGHT: usize = 256;
/// A connection with no message for this long is closed (agents reconnect on demand).
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(300);

/// Extracts the bearer token.
fn bearer(headers: &HeaderMap) -> Option<&str> {
    headers
        .get(header::AUTHORIZATION)?
        .to_str()
        .ok()?
        .strip_prefix("Bearer ")
        .map(str::trim)
}

/// `GET /api/v1/ingest`: authenticates the device before the upgrade (401 otherwise).
pub async fn ingest_ws(
    State(state): State<AppState>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Result<Response> {
    let token = bearer(&headers).ok_or(Error::DeviceUnauthorized)?;
    let device = state
        .db
        .device_by_token_hash(&token_hash(token))
        .await?
        .ok_or(Error::DeviceUnauthorized)?;
    let conn_token = state.connections.clone();
    Ok(ws
        .max_message_size(limits::MAX_MESSAGE_BYTES)
        .max_frame_size(limits::MAX_MESSAGE_BYTES)
        .on_upgrade(move |socket| async move {
            run(state, device, socket).await;
            drop(conn_token);
        }))
}

enum Out {
    Msg(ServerMessage),
    Start(
        oneshot::Receiver<Result<StartOutcome, StoreError>>,
        SessionStart,
    ),
    Batch(
        oneshot::Receiver<Result<BatchOutcome, StoreError>>,
        Uuid,
        u64,
        Arc<Vec<Sample>>,
    ),
    End {
        session_id: Uuid,
        ended_at_ms: i64,
        last_seq: Option<u64>,
    },
    Close(u16, Option<ServerMessage>),
}

fn error(code: ErrorCode, message: impl Into<String>, seq: Option<u64>) -> ServerMessage {
    ServerMessage::Error {
        code,
        message: message.into(),
        seq,
    }
}

struct Bucket {
    tokens: f64,
    last: Instant,
}

impl Bucket {
    fn take(&mut self) -> bool {
        let now = Instant::now();
        let rate = f64::from(limits::MAX_MESSAGES_PER_SECOND);
        self.tokens = (self.tokens + (now - self.last).as_secs_f64() * rate)
            .min(f64::from(limits::RATE_BURST));
        self.last = now;
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

async fn run(state: AppState, device: Device, socket: WebSocket) {
    let (sink, mut stream) = socket.split();
    let (out_tx, out_rx) = mpsc::channel::<Out>(MAX_IN_FLIGHT);
    let sender = tokio::spawn(send_loop(state.clone(), device.clone(), sink, out_rx));
    read_loop(&state, &device, &mut stream, &out_tx).await;
    drop(out_tx);
    let _ = sender.await;
    // Closing handshake: keep reading (and discarding) until the agent's close frame, so
    // that unread input does not make the kernel reset the connection and destroy the
    // error message just sent. Bounded in time and count.
    let _ = tokio::time::timeout(CLOSE_DRAIN, async {
        for _ in 0..100_000 {
            match stream.next().await {
                Some(Ok(Message::Close(_))) | Some(Err(_)) | None => break,
                Some(Ok(_)) => {}
            }
        }
    })
    .await;
}

/// Longest wait for the agent's close frame after the server closed.
pub const CLOSE_DRAIN: Duration = Duration::from_secs(2);

fn is_too_big(e: &axum::Error) -> bool {
    // axum wraps the tungstenite error; walk the source chain for the capacity error.
    let mut src: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(s) = src {
        if let Some(t) = s.downcast_ref::<tokio_tungstenite::tungstenite::Error>() {
            return matches!(t, tokio_tungstenite::tungstenite::Error::Capacity(_));
        }
        src = s.source();
    }
    let text = e.to_string();
    text.contains("Space limit exceeded") || text.contains("too long") || text.contains("too big")
}

async fn read_loop(
    state: &AppState,
    device: &Device,
    stream: &mut SplitStream<WebSocket>,
    out: &mpsc::Sender<Out>,
) {
    let mut shutdown = state.shutdown.clone();
    let mut hello = false;
    let mut bucket = Bucket {
        tokens: f64::from(limits::RATE_BURST),
        last: Instant::now(),
    };
    loop {
        let next = tokio::select! {
            m = tokio::time::timeout(IDLE_TIMEOUT, stream.next()) => m,
            _ = crate::until_shutdown(&mut shutdown) => {
                let _ = out.send(Out::Close(close_code::GOING_AWAY, None)).await;
                return;
            }
            _ = out.closed() => return,
        };
        let msg = match next {
            Err(_) => {
                let _ = out.send(Out::Close(close_code::NORMAL, None)).await;
                return;
            }
            Ok(None) => return,
            Ok(Some(Err(e))) => {
                if is_too_big(&e) {
                    let m = error(
                        ErrorCode::TooBig,
                        format!(
                            "message larger than {} bytes; send smaller batches",
                            limits::MAX_MESSAGE_BYTES
                        ),
                        None,
                    );
                    let _ = out.send(Out::Close(close_code::TOO_BIG, Some(m))).await;
                }
                return;
            }
            Ok(Some(Ok(m))) => m,
        };
        let text = match msg {
            Message::Text(t) => t,
            Message::Binary(_) => {
                let m = error(
                    ErrorCode::Malformed,
                    "binary frames are not part of the protocol; send JSON text frames",
                    None,
                );
                let _ = out.send(Out::Close(close_code::MALFORMED, Some(m))).await;
                return;
            }
            Message::Close(_) => return,
            Message::Ping(_) | Message::Pong(_) => continue,
        };
        if !bucket.take() {
            let m = error(
                ErrorCode::RateLimited,
                format!(
                    "more than {} messages per second; send larger batches less often",
                    limits::MAX_MESSAGES_PER_SECOND
                ),
                None,
            );
            let _ = out
                .send(Out::Close(close_code::RATE_LIMITED, Some(m)))
                .await;
            return;
        }
        let parsed = match AgentMessage::parse(text.as_str()) {
            Ok(p) => p,
            Err(e) => {
                let m = error(ErrorCode::Malformed, e.to_string(), None);
                let _ = out.send(Out::Close(close_code::MALFORMED, Some(m))).await;
                return;
            }
        };
        let item = match parsed {
            AgentMessage::Hello {
                protocol_version,
                agent_version,
            } => {
                if hello {
                    violation("hello sent twice")
                } else if !SUPPORTED_VERSIONS.contains(&protocol_version) {
                    let m = error(
                        ErrorCode::UnsupportedVersion,
                        format!(
                            "protocol version {protocol_version} is not supported; this server speaks {SUPPORTED_VERSIONS:?}; update the agent or the server"
                        ),
                        None,
                    );
                    Out::Close(close_code::UNSUPPORTED_VERSION, Some(m))
                } else {
                    hello = true;
                    let agent: String = agent_version.chars().take(64).collect();
                    tracing::info!(device = %device.id, agent = %agent, "agent connected");
                    Out::Msg(ServerMessage::Welcome {
                        protocol_version: PROTOCOL_VERSION,
                        device_id: device.id,
                        patient_id: device.patient_id,
                        max_message_bytes: limits::MAX_MESSAGE_BYTES,
                        max_samples_per_batch: limits::MAX_SAMPLES_PER_BATCH,
                    })
                }
            }
            _ if !hello => violation("send hello first"),
            AgentMessage::SessionStart(start) => {
                match state.db.device_active(device.id).await {
                    Ok(true) => {}
                    Ok(false) => {
                        let m = error(
                            ErrorCode::ProtocolViolation,
                            "device revoked; pair it again",
                            None,
                        );
                        let _ = out
                            .send(Out::Close(close_code::UNAUTHORIZED, Some(m)))
                            .await;
                        return;
                    }
                    Err(e) => {
                        let _ = out.send(internal(e)).await;
                        return;
                    }
                }
                match state
                    .writer
                    .start_session(start.clone(), device.id, device.patient_id)
                    .await
                {
                    Ok(rx) => Out::Start(rx, start),
                    Err(e) => internal(e),
                }
            }
            AgentMessage::Batch(b) => {
                let samples = Arc::new(b.samples);
                match state
                    .writer
                    .store_batch(b.session_id, device.id, b.seq, &samples)
                    .await
                {
                    Ok(rx) => Out::Batch(rx, b.session_id, b.seq, samples),
                    Err(e) => internal(e),
                }
            }
            AgentMessage::SessionEnd {
                session_id,
                ended_at_unix_ms,
                last_seq,
            } => Out::End {
                session_id,
                ended_at_ms: ended_at_unix_ms,
                last_seq,
            },
        };
        let closing = matches!(item, Out::Close(..));
        if out.send(item).await.is_err() || closing {
            return;
        }
    }
}

fn violation(what: &str) -> Out {
    Out::Close(
        close_code::PROTOCOL_VIOLATION,
        Some(error(ErrorCode::ProtocolViolation, what, None)),
    )
}

fn internal(e: impl std::fmt::Display) -> Out {
    tracing::error!(error = %e, "ingest failure");
    Out::Close(
        close_code::INTERNAL,
        Some(error(
            ErrorCode::Internal,
            "server failure; nothing was stored for this message; reconnect later and resend",
            None,
        )),
    )
}

type Sink = SplitSink<WebSocket, Message>;

async fn send(sink: &mut Sink, m: &ServerMessage) -> bool {
    sink.send(Message::Text(m.to_json().into())).await.is_ok()
}

async fn close(sink: &mut Sink, code: u16, m: Option<ServerMessage>) {
    if let Some(m) = m {
        let _ = send(sink, &m).await;
    }
    let _ = sink
        .send(Message::Close(Some(CloseFrame {
            code,
            reason: "".into(),
        })))
        .await;
}

async fn send_loop(state: AppState, device: Device, mut sink: Sink, mut rx: mpsc::Receiver<Out>) {
    while let Some(item) = rx.recv().await {
        let reply = match item {
            Out::Msg(m) => m,
            Out::Close(code, m) => {
                close(&mut sink, code, m).await;
                return;
            }
            Out::Start(done, start) => match done.await {
                Ok(Ok(StartOutcome::Open)) => {
                    let sid = start.session_id;
                    state.live.publish(device.patient_id, || {
                        serde_json::json!({
                            "type": "session_started", "session_id": sid, "side": start.side,
                            "exercise": start.exercise, "sample_rate_hz": start.sample_rate_hz
                        })
                        .to_string()
                    });
                    ServerMessage::SessionStarted { session_id: sid }
                }
                Ok(Ok(StartOutcome::Foreign)) => {
                    let Out::Close(c, m) = violation("this session id belongs to another device")
                    else {
                        return;
                    };
                    close(&mut sink, c, m).await;
                    return;
                }
                _ => {
                    let Out::Close(c, m) = internal("session start not committed") else {
                        return;
                    };
                    close(&mut sink, c, m).await;
                    return;
                }
            },
            Out::Batch(done, session_id, seq, samples) => match done.await {
                Ok(Ok(BatchOutcome::Stored)) => {
                    if state.live.has_viewers(device.patient_id) {
                        state
                            .live
                            .publish_samples(device.patient_id, session_id, seq, &samples);
                    }
                    ServerMessage::BatchAck {
                        session_id,
                        seq,
                        duplicate: false,
                    }
                }
                Ok(Ok(BatchOutcome::Duplicate)) => ServerMessage::BatchAck {
                    session_id,
                    seq,
                    duplicate: true,
                },
                Ok(Ok(BatchOutcome::Conflict)) => error(
                    ErrorCode::ConflictingBatch,
                    format!(
                        "batch {seq} is already stored with different samples; it was not stored again"
                    ),
                    Some(seq),
                ),
                Ok(Ok(BatchOutcome::NotWritable)) => {
                    let m = error(
                        ErrorCode::ProtocolViolation,
                        format!("session {session_id} was not started by this device or has ended"),
                        Some(seq),
                    );
                    close(&mut sink, close_code::PROTOCOL_VIOLATION, Some(m)).await;
                    return;
                }
                _ => {
                    let Out::Close(c, m) = internal("batch not committed") else {
                        return;
                    };
                    close(&mut sink, c, m).await;
                    return;
                }
            },
            Out::End {
                session_id,
                ended_at_ms,
                last_seq,
            } => match end_session(&state, &device, session_id, ended_at_ms, last_seq).await {
                Ok(m) => m,
                Err(EndError::NotYours) => {
                    let Out::Close(c, m) = violation("session was not started by this device")
                    else {
                        return;
                    };
                    close(&mut sink, c, m).await;
                    return;
                }
                Err(EndError::Store(e)) => {
                    let Out::Close(c, m) = internal(e) else {
                        return;
                    };
                    close(&mut sink, c, m).await;
                    return;
                }
            },
        };
        if !send(&mut sink, &reply).await {
            return;
        }
    }
}

enum EndError {
    NotYours,
    Store(StoreError),
}

async fn end_session(
    state: &AppState,
    device: &Device,
    session_id: Uuid,
    ended_at_ms: i64,
    last_seq: Option<u64>,
) -> Result<ServerMessage, EndError> {
    let s = state
        .db
        .session(session_id)
        .await
        .map_err(EndError::Store)?
        .ok_or(EndError::NotYours)?;
    if s.device_id != device.id {
        return Err(EndError::NotYours);
    }
    if let Some(last) = last_seq {
        let missing = state
            .db
            .missing_seqs(session_id, last, 1000)
            .await
            .map_err(EndError::Store)?;
        if !missing.is_empty() {
            return Ok(ServerMessage::SessionIncomplete {
                session_id,
                missing,
            });
        }
    }
    state
        .db
        .finish_session(session_id, ended_at_ms)
        .await
        .map_err(EndError::Store)?;
    if let Ok(Some(s)) = state.db.session(session_id).await
        && let Err(e) = crate::sessions::session_rom(&state.db, &s).await
    {
        tracing::warn!(session = %session_id, error = %e, "ROM not computed at session end");
    }
    state.live.publish(device.patient_id, || {
        serde_json::json!({"type": "session_ended", "session_id": session_id}).to_string()
    });
    Ok(ServerMessage::SessionEnded { session_id })
}
