//! The sending half of a connection: answers in message order, each write's
//! acknowledgement only after its commit (so an ack always means "on disk"); set marks,
//! pain ratings and field spans stored here, after everything before them on the
//! connection; the session end and its answer.

use super::*;

pub(super) type Sink = SplitSink<Socket, Message>;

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

pub(super) async fn send_loop(
    state: AppState,
    device: Device,
    sink: &mut Sink,
    mut rx: mpsc::Receiver<Out>,
) {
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
