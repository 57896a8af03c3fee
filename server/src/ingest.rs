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
//! Size: over 800 lines because it does its own WebSocket upgrade and frame reading (wire
//! conformance) beside the protocol; the frame layer is the next split.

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

/// The ingest WebSocket over the upgraded HTTP/1.1 connection.
type Socket = WebSocketStream<TokioIo<hyper::upgrade::Upgraded>>;

/// A valid WebSocket upgrade request (RFC 6455 section 4.2.1), checked as axum's
/// `WebSocketUpgrade` checks it and refused with the same statuses (400, or 426 on a
/// connection that cannot be upgraded).
pub struct Upgrade {
    key: HeaderValue,
    on_upgrade: hyper::upgrade::OnUpgrade,
}

fn header_has(headers: &HeaderMap, name: header::HeaderName, token: &str) -> bool {
    headers
        .get(name)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.split(',')
                .any(|part| part.trim().eq_ignore_ascii_case(token))
        })
}

impl<S: Send + Sync> FromRequestParts<S> for Upgrade {
    type Rejection = Response;

    async fn from_request_parts(parts: &mut Parts, _state: &S) -> Result<Self, Response> {
        let bad = |what: &str| Error::BadRequest(what.to_owned()).into_response();
        if !header_has(&parts.headers, header::CONNECTION, "upgrade") {
            return Err(bad(
                "the Connection header does not include 'upgrade': open a WebSocket",
            ));
        }
        if !header_has(&parts.headers, header::UPGRADE, "websocket") {
            return Err(bad(
                "the Upgrade header is not 'websocket': open a WebSocket",
            ));
        }
        if !header_has(&parts.headers, header::SEC_WEBSOCKET_VERSION, "13") {
            return Err(bad("Sec-WebSocket-Version must be 13 (RFC 6455)"));
        }
        let key = parts
            .headers
            .get(header::SEC_WEBSOCKET_KEY)
            .cloned()
            .ok_or_else(|| bad("the Sec-WebSocket-Key header is missing"))?;
        let on_upgrade = parts
            .extensions
            .remove::<hyper::upgrade::OnUpgrade>()
            .ok_or_else(|| {
                (
                    StatusCode::UPGRADE_REQUIRED,
                    axum::Json(serde_json::json!({
                        "error": "this connection cannot be upgraded: use HTTP/1.1"
                    })),
                )
                    .into_response()
            })?;
        Ok(Upgrade { key, on_upgrade })
    }
}

impl Upgrade {
    /// The `101 Switching Protocols` answer; `run` gets the socket once the client has
    /// read it. Messages and frames are limited to [`limits::MAX_MESSAGE_BYTES`].
    fn on_upgrade<F, Fut>(self, run: F) -> Response
    where
        F: FnOnce(Socket) -> Fut + Send + 'static,
        Fut: Future<Output = ()> + Send + 'static,
    {
        let on_upgrade = self.on_upgrade;
        tokio::spawn(async move {
            let upgraded = match on_upgrade.await {
                Ok(u) => u,
                Err(e) => {
                    tracing::debug!(error = %e, "ingest upgrade failed");
                    return;
                }
            };
            let config = WebSocketConfig::default()
                .read_buffer_size(READ_BUFFER_BYTES)
                .max_message_size(Some(limits::MAX_MESSAGE_BYTES))
                .max_frame_size(Some(limits::MAX_MESSAGE_BYTES));
            let socket = WebSocketStream::from_raw_socket(
                TokioIo::new(upgraded),
                Role::Server,
                Some(config),
            )
            .await;
            run(socket).await;
        });
        let mut response = StatusCode::SWITCHING_PROTOCOLS.into_response();
        let headers = response.headers_mut();
        headers.insert(header::CONNECTION, HeaderValue::from_static("upgrade"));
        headers.insert(header::UPGRADE, HeaderValue::from_static("websocket"));
        if let Ok(accept) = HeaderValue::from_str(&derive_accept_key(self.key.as_bytes())) {
            headers.insert(header::SEC_WEBSOCKET_ACCEPT, accept);
        }
        response
    }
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

/// Longest wait for the agent's close frame after the server closed.
pub const CLOSE_DRAIN: Duration = Duration::from_secs(2);

/// After a frame error, the connection is closed once the agent has sent nothing for this
/// long (its close frame, if it sends one, has then arrived and been read), or at its end.
pub const DRAIN_QUIET: Duration = Duration::from_millis(500);

/// Reads and discards the agent's bytes until the end of its stream, [`DRAIN_QUIET`] of
/// silence or `deadline`, so that closing the connection sends a FIN after the error and
/// the close frame, not a reset that destroys them before the agent reads them.
async fn drain_connection<R: tokio::io::AsyncRead + Unpin>(
    io: &mut R,
    deadline: tokio::time::Instant,
) {
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let quiet = tokio::time::Instant::now() + DRAIN_QUIET;
        match tokio::time::timeout_at(quiet.min(deadline), io.read(&mut buf)).await {
            Ok(Ok(n)) if n > 0 => {}
            _ => return,
        }
    }
}

/// Whether the WebSocket layer refused a frame (after which it reads no more), as opposed
/// to the agent being gone.
fn is_frame_error(e: &WsError) -> bool {
    frame_refusal(e).is_some()
}

/// The answer to a frame the WebSocket layer refused: a message over the limit (1009), a
/// text frame that is not UTF-8 (1007), or framing that breaks RFC 6455 (1002). None when
/// the agent is gone (reset, end of stream) and there is no one to answer.
fn frame_refusal(e: &WsError) -> Option<Out> {
    match e {
        WsError::Capacity(_) => Some(Out::Close(
            close_code::TOO_BIG,
            Some(error(
                ErrorCode::TooBig,
                format!(
                    "message larger than {} bytes; send smaller batches",
                    limits::MAX_MESSAGE_BYTES
                ),
                None,
            )),
        )),
        WsError::Utf8(_) => Some(Out::Close(
            close_code::MALFORMED,
            Some(error(
                ErrorCode::Malformed,
                "a text frame is not valid UTF-8; send JSON text in UTF-8",
                None,
            )),
        )),
        WsError::Protocol(p) => match p {
            ProtocolError::ResetWithoutClosingHandshake
            | ProtocolError::SendAfterClosing
            | ProtocolError::ReceivedAfterClosing => None,
            p => Some(Out::Close(
                close_code::WEBSOCKET_PROTOCOL_ERROR,
                Some(error(
                    ErrorCode::ProtocolViolation,
                    format!(
                        "WebSocket protocol error (RFC 6455): {p}; use a conforming WebSocket client"
                    ),
                    None,
                )),
            )),
        },
        _ => None,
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

type Sink = SplitSink<Socket, Message>;

async fn send(sink: &mut Sink, m: &ServerMessage) -> bool {
    sink.send(Message::Text(m.to_json().into())).await.is_ok()
}

async fn close(sink: &mut Sink, code: u16, m: Option<ServerMessage>) {
    if let Some(m) = m {
        let _ = send(sink, &m).await;
    }
    let _ = sink
        .send(Message::Close(Some(CloseFrame {
            code: code.into(),
            reason: close_reason(code).into(),
        })))
        .await;
}

/// The close frame's reason: a few words for clients that show it (the error message
/// before the close frame says what to do).
fn close_reason(code: u16) -> &'static str {
    match code {
        close_code::GOING_AWAY => "server shutting down",
        close_code::WEBSOCKET_PROTOCOL_ERROR => "WebSocket protocol error",
        close_code::MALFORMED => "malformed message",
        close_code::TOO_BIG => "message too big",
        close_code::INTERNAL => "server failure",
        close_code::UNSUPPORTED_VERSION => "unsupported protocol version",
        close_code::PROTOCOL_VIOLATION => "protocol violation",
        close_code::UNAUTHORIZED => "device revoked",
        close_code::RATE_LIMITED => "rate limited",
        close_code::STORAGE_FULL => "storage full",
        _ => "",
    }
}

async fn send_loop(state: AppState, device: Device, sink: &mut Sink, mut rx: mpsc::Receiver<Out>) {
    while let Some(item) = rx.recv().await {
        let reply = match item {
            Out::Msg(m) => m,
            Out::Close(code, m) => {
                close(sink, code, m).await;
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
                Ok(Ok(StartOutcome::Revoked)) => {
                    let m = error(
                        ErrorCode::ProtocolViolation,
                        "device revoked; pair it again",
                        None,
                    );
                    close(sink, close_code::UNAUTHORIZED, Some(m)).await;
                    return;
                }
                Ok(Ok(StartOutcome::Foreign)) => {
                    let Out::Close(c, m) = violation("this session id belongs to another device")
                    else {
                        return;
                    };
                    close(sink, c, m).await;
                    return;
                }
                Ok(Err(e)) if e.is_storage_full() => {
                    let (c, m) = storage_full(None);
                    close(sink, c, Some(m)).await;
                    return;
                }
                _ => {
                    let Out::Close(c, m) = internal("session start not committed") else {
                        return;
                    };
                    close(sink, c, m).await;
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
                    close(sink, close_code::PROTOCOL_VIOLATION, Some(m)).await;
                    return;
                }
                Ok(Err(e)) if e.is_storage_full() => {
                    let (c, m) = storage_full(Some(seq));
                    close(sink, c, Some(m)).await;
                    return;
                }
                _ => {
                    let Out::Close(c, m) = internal("batch not committed") else {
                        return;
                    };
                    close(sink, c, m).await;
                    return;
                }
            },
            Out::Mark(m) => match store_mark(&state, &device, &m).await {
                Ok(MarkOutcome::Stored | MarkOutcome::Duplicate) => continue,
                Ok(MarkOutcome::Conflict) => error(
                    ErrorCode::Malformed,
                    "a different set mark, pain rating or field span is already stored for \
                     this session; this one was not stored",
                    None,
                ),
                Ok(MarkOutcome::NotYours) => {
                    let Out::Close(c, m) = violation(
                        "set mark, pain rating or field span for a session (or set) this device \
                         has not started",
                    ) else {
                        return;
                    };
                    close(sink, c, m).await;
                    return;
                }
                Err(e) if e.is_storage_full() => {
                    let (c, m) = storage_full(None);
                    close(sink, c, Some(m)).await;
                    return;
                }
                Err(e) => {
                    let Out::Close(c, m) = internal(e) else {
                        return;
                    };
                    close(sink, c, m).await;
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
                    close(sink, c, m).await;
                    return;
                }
                Err(EndError::Store(e)) if e.is_storage_full() => {
                    let (c, m) = storage_full(None);
                    close(sink, c, Some(m)).await;
                    return;
                }
                Err(EndError::Store(e)) => {
                    let Out::Close(c, m) = internal(e) else {
                        return;
                    };
                    close(sink, c, m).await;
                    return;
                }
            },
        };
        if !send(sink, &reply).await {
            return;
        }
    }
}

enum EndError {
    NotYours,
    Store(StoreError),
}

/// Stores a set mark, pain rating or field span and tells the live viewers: a set's start with its
/// exercise and plan, a set's end with the server's count of its stored samples (the
/// number every page shows for the set).
async fn store_mark(
    state: &AppState,
    device: &Device,
    m: &AgentMessage,
) -> Result<MarkOutcome, StoreError> {
    match m {
        AgentMessage::SetStart(start) => {
            let outcome = state.db.put_set_start(device.id, start).await?;
            if outcome == MarkOutcome::Stored {
                state.live.publish(device.patient_id, || {
                    serde_json::json!({
                        "type": "set_started", "session_id": start.session_id,
                        "set_index": start.set_index, "exercise": start.exercise,
                        "side": start.side, "t_us": start.t_us, "plan": start.plan
                    })
                    .to_string()
                });
            }
            Ok(outcome)
        }
        AgentMessage::SetEnd(end) => {
            let outcome = state.db.put_set_end(device.id, end).await?;
            if outcome == MarkOutcome::Stored && state.live.has_viewers(device.patient_id) {
                let count = crate::results::set_count(&state.db, end.session_id, end.set_index)
                    .await
                    .ok()
                    .flatten();
                state.live.publish(device.patient_id, || {
                    serde_json::json!({
                        "type": "set_ended", "session_id": end.session_id,
                        "set_index": end.set_index, "t_us": end.t_us,
                        "repetitions": count, "agent_repetitions": end.repetitions
                    })
                    .to_string()
                });
            }
            Ok(outcome)
        }
        AgentMessage::Pain(p) => state.db.put_pain(device.id, p).await,
        AgentMessage::Field(f) => state.db.put_field_span(device.id, f).await,
        AgentMessage::Hello { .. }
        | AgentMessage::SessionStart(_)
        | AgentMessage::Batch(_)
        | AgentMessage::SessionEnd { .. } => Ok(MarkOutcome::Duplicate),
    }
}

async fn end_session(
    state: &AppState,
    device: &Device,
    session_id: Uuid,
    ended_at_ms: i64,
    last_seq: Option<u64>,
) -> Result<ServerMessage, EndError> {
    // The writer answers from its own record of what is stored (no read of the session's
    // chunks) and commits the end; merging the chunks and the ROM follow in the background.
    let done = state
        .writer
        .end_session(session_id, device.id, ended_at_ms, last_seq)
        .await
        .map_err(EndError::Store)?;
    let outcome = done
        .await
        .map_err(|_| EndError::Store(StoreError::WriterStopped))?
        .map_err(EndError::Store)?;
    match outcome {
        EndOutcome::NotYours => Err(EndError::NotYours),
        EndOutcome::Incomplete(missing) => Ok(ServerMessage::SessionIncomplete {
            session_id,
            missing,
        }),
        EndOutcome::Ended => {
            state.live.publish(device.patient_id, || {
                serde_json::json!({"type": "session_ended", "session_id": session_id}).to_string()
            });
            Ok(ServerMessage::SessionEnded { session_id })
        }
    }
}

#[cfg(test)]
mod tests {
    //! The ingest socket end to end on a real server (loopback, fresh database): binary
    //! batch frames next to JSON ones, and the version negotiation that allows them.
    use super::*;
    use crate::auth::token_hash;
    use crate::store::{Role, now_ms};
    use telearm_wire::{Batch, Side};
    use tokio_tungstenite::tungstenite::{self, client::IntoClientRequest};

    type Ws = tokio_tungstenite::WebSocketStream<
        tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>,
    >;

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

    async fn start(ws: &mut Ws) -> Uuid {
        let session_id = Uuid::new_v4();
        let m = AgentMessage::SessionStart(SessionStart {
            session_id,
            side: Side::Right,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: now_ms(),
            sample_rate_hz: 100.0,
            calibration_quality: 0.9,
        });
        send(ws, &m).await;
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
        let m = AgentMessage::SessionStart(SessionStart {
            session_id,
            side: Side::Right,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: now_ms(),
            sample_rate_hz: 100.0,
            calibration_quality: 0.9,
        });
        send(&mut ws, &m).await;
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
}
