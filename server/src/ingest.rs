//! The agent WebSocket (`GET /api/v1/ingest`), protocol in docs/ingest-protocol.md.
//!
//! Each connection has a reader (parses JSON text or binary batch frames, validates,
//! encodes, queues writes) and a sender
//! that answers in message order: it waits for each queued write's commit before sending
//! its ack, so an ack always means "on disk". Reading continues while earlier batches are
//! being committed (pipelining, at most [`MAX_IN_FLIGHT`] messages ahead).
//!
//! The upgrade is done here rather than by axum's `WebSocketUpgrade`, whose socket hides
//! the connection under it: after a frame the WebSocket layer refuses (too big, broken
//! RFC 6455 framing) that layer reads no more, and the rest of the agent's input must be
//! drained from the connection itself, or closing it with unread input would reset it and
//! destroy the error and the close frame just sent (`drain_connection`, after at most
//! [`CLOSE_DRAIN`]).
//!
//! Layout: this file reads and validates (the protocol); `upgrade.rs` is the connection
//! under it (upgrade, refused frames, drain); `reply.rs` the sending half; `tests.rs`
//! the socket end to end on a real server.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::extract::{FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use futures_util::stream::{SplitSink, SplitStream};
use futures_util::{SinkExt, StreamExt};
use hyper_util::rt::TokioIo;
use telearm_wire::{
    AgentMessage, BINARY_BATCHES_SINCE, ErrorCode, SUPPORTED_VERSIONS, Sample, ServerMessage,
    SessionStart, binary_batches_allowed, close_code, limits,
};
use tokio::io::AsyncReadExt;
use tokio::sync::{mpsc, oneshot};
use tokio_tungstenite::WebSocketStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::error::{Error as WsError, ProtocolError};
use tokio_tungstenite::tungstenite::handshake::derive_accept_key;
use tokio_tungstenite::tungstenite::protocol::{CloseFrame, Role, WebSocketConfig};
use uuid::Uuid;

use crate::AppState;
use crate::auth::bearer_device;
use crate::error::{Error, Result};
use crate::store::writer::{BatchOutcome, EndOutcome, StartOutcome};
use crate::store::{Device, MarkOutcome, StoreError};

mod reply;
#[cfg(test)]
mod tests;
mod upgrade;

use reply::send_loop;
pub use upgrade::{CLOSE_DRAIN, DRAIN_QUIET, Upgrade};
use upgrade::{Socket, drain_connection, frame_refusal, is_frame_error};

/// Messages read ahead of their acknowledgement.
pub const MAX_IN_FLIGHT: usize = 256;
/// A connection with no message for this long is closed (agents reconnect on demand).
pub const IDLE_TIMEOUT: Duration = Duration::from_secs(300);
/// Bytes the WebSocket reader asks the socket for per read. tungstenite's default (128 KiB)
/// zero-fills that much before every read: measured with perf at 500 agents, that memset
/// (and the page faults of the fresh 128 KiB buffers) was about 10 % of the server's CPU.
/// A live batch is 1-3 KiB; larger messages still arrive whole (the buffer grows to the
/// frame's length once its header is read), in more reads.
pub const READ_BUFFER_BYTES: usize = 8 * 1024;

/// `GET /api/v1/ingest`: authenticates the device before the upgrade (401 otherwise).
pub async fn ingest_ws(
    State(state): State<AppState>,
    headers: HeaderMap,
    upgrade: Upgrade,
) -> Result<Response> {
    let device = bearer_device(&state, &headers).await?;
    let conn_token = state.connections.clone();
    Ok(upgrade.on_upgrade(move |socket| async move {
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
    /// A set mark, pain rating or field span: stored in the send loop, after everything before it on
    /// the connection is committed (so its session exists and its set's samples are in).
    Mark(AgentMessage),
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

async fn run(state: AppState, device: Device, socket: Socket) {
    let (mut sink, mut stream) = socket.split();
    let (out_tx, out_rx) = mpsc::channel::<Out>(MAX_IN_FLIGHT);
    let (s, d) = (state.clone(), device.clone());
    let sender = tokio::spawn(async move {
        send_loop(s, d, &mut sink, out_rx).await;
        sink
    });
    let mut failed = read_loop(&state, &device, &mut stream, &out_tx).await;
    drop(out_tx);
    let Ok(sink) = sender.await else {
        return;
    };
    // Closing handshake: keep reading (and discarding) until the agent's close frame, so
    // that unread input does not make the kernel reset the connection and destroy the
    // error message just sent. Bounded in time and count.
    let deadline = tokio::time::Instant::now() + CLOSE_DRAIN;
    if !failed {
        let _ = tokio::time::timeout_at(deadline, async {
            for _ in 0..100_000 {
                match stream.next().await {
                    Some(Ok(Message::Close(_))) | None => break,
                    Some(Err(e)) => {
                        failed = is_frame_error(&e);
                        break;
                    }
                    Some(Ok(_)) => {}
                }
            }
        })
        .await;
    }
    // After a frame error the WebSocket layer reads no more: drain the connection itself.
    if failed && let Ok(mut socket) = stream.reunite(sink) {
        drain_connection(socket.get_mut(), deadline).await;
    }
}

/// Reads the agent's messages until the connection ends or a refusal is queued. True when
/// it ended with a frame the WebSocket layer refused ([`frame_refusal`]).
async fn read_loop(
    state: &AppState,
    device: &Device,
    stream: &mut SplitStream<Socket>,
    out: &mpsc::Sender<Out>,
) -> bool {
    let mut shutdown = state.shutdown.clone();
    // Protocol version of this connection's hello (None before the hello).
    let mut version: Option<u32> = None;
    let mut bucket = Bucket {
        tokens: f64::from(limits::RATE_BURST),
        last: Instant::now(),
    };
    loop {
        let next = tokio::select! {
            m = tokio::time::timeout(IDLE_TIMEOUT, stream.next()) => m,
            _ = crate::until_shutdown(&mut shutdown) => {
                let _ = out.send(Out::Close(close_code::GOING_AWAY, None)).await;
                return false;
            }
            _ = out.closed() => return false,
        };
        let msg = match next {
            Err(_) => {
                let _ = out.send(Out::Close(close_code::NORMAL, None)).await;
                return false;
            }
            Ok(None) => return false,
            Ok(Some(Err(e))) => {
                tracing::debug!(device = %device.id, error = %e, "ingest read ended");
                let Some(refusal) = frame_refusal(&e) else {
                    return false;
                };
                let _ = out.send(refusal).await;
                return true;
            }
            Ok(Some(Ok(m))) => m,
        };
        let frame = match msg {
            // tungstenite answers the close frame itself (with 1002 if its code is invalid).
            Message::Close(_) => return false,
            Message::Ping(_) | Message::Pong(_) | Message::Frame(_) => continue,
            data => data,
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
            return false;
        }
        let parsed = match frame {
            Message::Text(t) => AgentMessage::parse(t.as_str()),
            Message::Binary(b) => match version {
                Some(v) if binary_batches_allowed(v) => AgentMessage::parse_binary(&b),
                None => {
                    let _ = out.send(violation("send hello first")).await;
                    return false;
                }
                Some(v) => {
                    let m = error(
                        ErrorCode::Malformed,
                        format!(
                            "binary batch frames need protocol version {BINARY_BATCHES_SINCE} or later in hello; this connection said {v}: send JSON text frames"
                        ),
                        None,
                    );
                    let _ = out.send(Out::Close(close_code::MALFORMED, Some(m))).await;
                    return false;
                }
            },
            // Control frames were handled above.
            _ => continue,
        };
        let parsed = match parsed {
            Ok(p) => p,
            Err(e) => {
                let m = error(ErrorCode::Malformed, e.to_string(), None);
                let _ = out.send(Out::Close(close_code::MALFORMED, Some(m))).await;
                return false;
            }
        };
        let item = match parsed {
            AgentMessage::Hello {
                protocol_version,
                agent_version,
            } => {
                if version.is_some() {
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
                    version = Some(protocol_version);
                    let agent: String = agent_version.chars().take(64).collect();
                    tracing::info!(device = %device.id, agent = %agent, protocol_version, "agent connected");
                    Out::Msg(ServerMessage::Welcome {
                        // The server speaks the agent's version (every supported one).
                        protocol_version,
                        device_id: device.id,
                        patient_id: device.patient_id,
                        max_message_bytes: limits::MAX_MESSAGE_BYTES,
                        max_samples_per_batch: limits::MAX_SAMPLES_PER_BATCH,
                    })
                }
            }
            _ if version.is_none() => violation("send hello first"),
            // A device revoked since the connection was authenticated: the writer refuses
            // the start (StartOutcome::Revoked) in the transaction that would store it.
            AgentMessage::SessionStart(start) => {
                match state
                    .writer
                    .start_session(
                        start.clone(),
                        device.id,
                        device.patient_id,
                        version.unwrap_or(telearm_wire::PROTOCOL_VERSION),
                    )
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
            m @ (AgentMessage::SetStart(_) | AgentMessage::SetEnd(_) | AgentMessage::Pain(_)) => {
                if version.is_some_and(|v| v < telearm_wire::SET_MARKS_SINCE) {
                    violation("set marks and pain ratings need protocol version 3")
                } else {
                    Out::Mark(m)
                }
            }
            m @ AgentMessage::Field(_) => {
                if version.is_some_and(|v| v < telearm_wire::FIELD_SPANS_SINCE) {
                    violation("magnetic-trust spans need protocol version 4")
                } else {
                    Out::Mark(m)
                }
            }
        };
        let closing = matches!(item, Out::Close(..));
        if out.send(item).await.is_err() || closing {
            return false;
        }
    }
}

fn violation(what: &str) -> Out {
    Out::Close(
        close_code::PROTOCOL_VIOLATION,
        Some(error(ErrorCode::ProtocolViolation, what, None)),
    )
}

/// The answer when the database is full: nothing of the message was stored.
fn storage_full(seq: Option<u64>) -> (u16, ServerMessage) {
    tracing::error!("ingest refused: database storage full");
    (
        close_code::STORAGE_FULL,
        error(
            ErrorCode::StorageFull,
            "the server's storage is full; nothing was stored for this message; keep it and \
             resend later (the clinic must free disk space)",
            seq,
        ),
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
