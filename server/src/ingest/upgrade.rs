//! The connection under the protocol: the WebSocket upgrade (done here rather than by
//! axum's `WebSocketUpgrade`, whose socket hides the connection under it), the frames the
//! WebSocket layer refuses and their RFC 6455 close codes, and the drain of the agent's
//! remaining input after such a refusal (closing with unread input would reset the
//! connection and destroy the error and the close frame just sent).

use super::*;

/// The ingest WebSocket over the upgraded HTTP/1.1 connection.
pub(super) type Socket = WebSocketStream<TokioIo<hyper::upgrade::Upgraded>>;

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
    pub(super) fn on_upgrade<F, Fut>(self, run: F) -> Response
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

/// Longest wait for the agent's close frame after the server closed.
pub const CLOSE_DRAIN: Duration = Duration::from_secs(2);

/// After a frame error, the connection is closed once the agent has sent nothing for this
/// long (its close frame, if it sends one, has then arrived and been read), or at its end.
pub const DRAIN_QUIET: Duration = Duration::from_millis(500);

/// Reads and discards the agent's bytes until the end of its stream, [`DRAIN_QUIET`] of
/// silence or `deadline`, so that closing the connection sends a FIN after the error and
/// the close frame, not a reset that destroys them before the agent reads them.
pub(super) async fn drain_connection<R: tokio::io::AsyncRead + Unpin>(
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
pub(super) fn is_frame_error(e: &WsError) -> bool {
    frame_refusal(e).is_some()
}

/// The answer to a frame the WebSocket layer refused: a message over the limit (1009), a
/// text frame that is not UTF-8 (1007), or framing that breaks RFC 6455 (1002). None when
/// the agent is gone (reset, end of stream) and there is no one to answer.
pub(super) fn frame_refusal(e: &WsError) -> Option<Out> {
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
