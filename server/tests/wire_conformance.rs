//! Wire conformance of the ingest socket (docs/ingest-protocol.md, "Errors and close
//! codes"), spoken in raw WebSocket frames to the real server: a hand-made upgrade on a
//! plain TCP stream, then frames whose bytes are written here, so that the broken ones a
//! WebSocket library would refuse to send (unmasked, RSV1, orphan continuation, bad
//! control frames, unknown opcodes, invalid UTF-8) can be sent too.
//!
//! Every refusal must end in an error message, a close frame with the documented code, and
//! a clean end of the TCP stream after the client's close reply (no reset, which would
//! destroy the error text before the client reads it).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::net::SocketAddr;
use std::time::Duration;

use common::TestApp;
use telearm_server::store::Role;
use telearm_wire::{AgentMessage, Batch, ErrorCode, Sample, ServerMessage, close_code, limits};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use uuid::Uuid;

/// RFC 6455 close code for a protocol error (section 7.4.1).
const PROTOCOL_ERROR: u16 = 1002;

const TEXT: u8 = 0x1;
const BINARY: u8 = 0x2;
const CONTINUATION: u8 = 0x0;
const CLOSE: u8 = 0x8;
const PING: u8 = 0x9;
const PONG: u8 = 0xA;

/// The masking key of every client frame here (any key is valid).
const MASK: [u8; 4] = [0x1f, 0x2e, 0x3d, 0x4c];

/// One frame's bytes as RFC 6455 section 5.2 lays them out.
fn frame(fin: bool, rsv1: bool, opcode: u8, masked: bool, payload: &[u8]) -> Vec<u8> {
    let mut out = vec![(u8::from(fin) << 7) | (u8::from(rsv1) << 6) | opcode];
    let mask_bit = if masked { 0x80 } else { 0 };
    let n = payload.len();
    if n < 126 {
        out.push(mask_bit | n as u8);
    } else if n <= 0xffff {
        out.push(mask_bit | 126);
        out.extend_from_slice(&(n as u16).to_be_bytes());
    } else {
        out.push(mask_bit | 127);
        out.extend_from_slice(&(n as u64).to_be_bytes());
    }
    if masked {
        out.extend_from_slice(&MASK);
        out.extend(payload.iter().enumerate().map(|(i, b)| b ^ MASK[i % 4]));
    } else {
        out.extend_from_slice(payload);
    }
    out
}

/// A well-formed client frame: final, masked.
fn client(opcode: u8, payload: &[u8]) -> Vec<u8> {
    frame(true, false, opcode, true, payload)
}

fn text(m: &AgentMessage) -> Vec<u8> {
    client(TEXT, m.to_json().as_bytes())
}

/// How the server ended a connection, as the client saw it.
#[derive(Debug)]
struct Ending {
    /// The server's messages before its close frame.
    messages: Vec<ServerMessage>,
    /// The close frame's code and reason (None: no close frame before the end).
    close: Option<(u16, String)>,
    /// How the TCP stream ended after the client's close reply: Ok for a clean end of
    /// stream, else the error (a reset) or a timeout.
    tcp_end: Result<(), std::io::ErrorKind>,
}

impl Ending {
    /// Asserts the documented refusal: an error with `code` (if any), then a close frame
    /// with `close`, then a clean end of the stream. Returns the error's message.
    fn assert_refused(&self, what: &str, code: Option<ErrorCode>, close: u16) -> String {
        let mut message = String::new();
        if let Some(code) = code {
            match self.messages.last() {
                Some(ServerMessage::Error {
                    code: got,
                    message: m,
                    ..
                }) if *got == code => message = m.clone(),
                other => panic!("{what}: expected an error {code:?}, got {other:?} ({self:?})"),
            }
        }
        assert_eq!(
            self.close.as_ref().map(|c| c.0),
            Some(close),
            "{what}: close frame ({self:?})"
        );
        assert_eq!(self.tcp_end, Ok(()), "{what}: end of TCP stream ({self:?})");
        message
    }
}

/// A WebSocket client that writes and reads raw frames on a TCP stream.
struct RawWs {
    tcp: TcpStream,
    /// Bytes read but not yet parsed.
    buf: Vec<u8>,
}

impl RawWs {
    /// Opens the ingest socket with a hand-made HTTP/1.1 upgrade.
    async fn open(addr: SocketAddr, token: &str) -> RawWs {
        let mut tcp = TcpStream::connect(addr).await.unwrap();
        // The key and its accept value are the example of RFC 6455 section 1.3.
        let req = format!(
            "GET /api/v1/ingest HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\n\
             Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nAuthorization: Bearer {token}\r\n\r\n"
        );
        tcp.write_all(req.as_bytes()).await.unwrap();
        let mut buf = Vec::new();
        let head_end = loop {
            if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                break i + 4;
            }
            let mut chunk = [0u8; 1024];
            let n = tokio::time::timeout(Duration::from_secs(20), tcp.read(&mut chunk))
                .await
                .expect("no upgrade answer within 20 s")
                .unwrap();
            assert!(n > 0, "server closed during the upgrade: {buf:?}");
            buf.extend_from_slice(&chunk[..n]);
        };
        let head = String::from_utf8_lossy(&buf[..head_end]).to_lowercase();
        assert!(head.starts_with("http/1.1 101"), "{head}");
        assert!(
            head.contains("sec-websocket-accept: s3pplmbitxaq9kygzzhzrbk+xoo="),
            "{head}"
        );
        buf.drain(..head_end);
        RawWs { tcp, buf }
    }

    async fn send(&mut self, bytes: &[u8]) {
        self.tcp.write_all(bytes).await.unwrap();
    }

    /// Reads until at least `n` bytes are buffered; false at the end of the stream.
    async fn fill(&mut self, n: usize) -> std::io::Result<bool> {
        while self.buf.len() < n {
            let mut chunk = [0u8; 16 * 1024];
            let got = self.tcp.read(&mut chunk).await?;
            if got == 0 {
                return Ok(false);
            }
            self.buf.extend_from_slice(&chunk[..got]);
        }
        Ok(true)
    }

    /// The server's next frame: (fin, opcode, payload), None at the end of the stream.
    async fn next_frame(&mut self) -> std::io::Result<Option<(bool, u8, Vec<u8>)>> {
        if !self.fill(2).await? {
            return Ok(None);
        }
        let fin = self.buf[0] & 0x80 != 0;
        assert_eq!(self.buf[0] & 0x70, 0, "server set RSV bits");
        let opcode = self.buf[0] & 0x0f;
        assert_eq!(self.buf[1] & 0x80, 0, "server frames are never masked");
        let (len, head) = match self.buf[1] & 0x7f {
            126 => {
                if !self.fill(4).await? {
                    return Ok(None);
                }
                (u64::from(u16::from_be_bytes([self.buf[2], self.buf[3]])), 4)
            }
            127 => {
                if !self.fill(10).await? {
                    return Ok(None);
                }
                let b: [u8; 8] = self.buf[2..10].try_into().unwrap();
                (u64::from_be_bytes(b), 10)
            }
            n => (u64::from(n), 2),
        };
        let total = head + usize::try_from(len).unwrap();
        if !self.fill(total).await? {
            return Ok(None);
        }
        let payload = self.buf[head..total].to_vec();
        self.buf.drain(..total);
        Ok(Some((fin, opcode, payload)))
    }

    /// The next server message (a text frame), answering nothing else.
    async fn recv(&mut self) -> ServerMessage {
        loop {
            let f = tokio::time::timeout(Duration::from_secs(20), self.next_frame())
                .await
                .expect("no frame within 20 s")
                .unwrap();
            match f {
                Some((true, TEXT, p)) => {
                    return ServerMessage::parse(std::str::from_utf8(&p).unwrap()).unwrap();
                }
                Some((_, PONG, _)) => continue,
                other => panic!("expected a text frame, got {other:?}"),
            }
        }
    }

    /// Reads to the server's close frame, replies with a close frame as RFC 6455 section
    /// 5.5.1 asks, then reads to the end of the TCP stream.
    async fn ending(self) -> Ending {
        self.ending_after(true).await
    }

    /// As [`RawWs::ending`], for a client that sent its own close frame first (so it
    /// does not send another).
    async fn ending_after_own_close(self) -> Ending {
        self.ending_after(false).await
    }

    async fn ending_after(mut self, reply: bool) -> Ending {
        let mut messages = Vec::new();
        let mut close = None;
        let read = async {
            loop {
                match self.next_frame().await {
                    Ok(Some((true, TEXT, p))) => {
                        let t = String::from_utf8(p).unwrap();
                        messages.push(ServerMessage::parse(&t).unwrap());
                    }
                    Ok(Some((true, CLOSE, p))) => {
                        assert!(p.len() >= 2, "close frame without a code: {p:?}");
                        let code = u16::from_be_bytes([p[0], p[1]]);
                        let reason = String::from_utf8(p[2..].to_vec()).unwrap();
                        close = Some((code, reason));
                        // The reply must reach an open connection: a reset before it
                        // (the server closed with unread input) fails it, and then the
                        // read below would only see the end of the stream.
                        if reply && let Err(e) = self.tcp.write_all(&client(CLOSE, &p[..2])).await {
                            return Err(e.kind());
                        }
                        break;
                    }
                    Ok(Some((_, PONG, _))) => {}
                    Ok(Some(other)) => panic!("unexpected frame {other:?}"),
                    Ok(None) => return Ok(()),
                    Err(e) => return Err(e.kind()),
                }
            }
            let mut rest = Vec::new();
            match self.tcp.read_to_end(&mut rest).await {
                Ok(_) => {
                    assert!(rest.is_empty(), "bytes after the close frame: {rest:?}");
                    Ok(())
                }
                Err(e) => Err(e.kind()),
            }
        };
        let tcp_end = tokio::time::timeout(Duration::from_secs(20), read)
            .await
            .unwrap_or(Err(std::io::ErrorKind::TimedOut));
        Ending {
            messages,
            close,
            tcp_end,
        }
    }
}

/// A server with one paired device: (server, device token).
async fn device() -> (TestApp, String) {
    let app = TestApp::spawn().await;
    let mut doc = app.user("doc", Role::Physician).await;
    let patient = doc.create_patient("Ana").await;
    let (_, token) = doc.pair(patient).await;
    (app, token)
}

/// A connection after hello and welcome (protocol version 3).
async fn hello(addr: SocketAddr, token: &str) -> RawWs {
    let mut ws = RawWs::open(addr, token).await;
    ws.send(&text(&common::hello())).await;
    assert!(
        matches!(ws.recv().await, ServerMessage::Welcome { .. }),
        "no welcome"
    );
    ws
}

/// A connection with a started session.
async fn started(addr: SocketAddr, token: &str) -> (RawWs, Uuid) {
    let mut ws = hello(addr, token).await;
    let sid = Uuid::new_v4();
    ws.send(&text(&common::start(sid, 1_797_120_000_000))).await;
    assert_eq!(
        ws.recv().await,
        ServerMessage::SessionStarted { session_id: sid }
    );
    (ws, sid)
}

fn samples(n: usize) -> Vec<Sample> {
    common::elbow_stream(n, 90.0)
}

fn batch_json(sid: Uuid, seq: &str) -> String {
    let body = serde_json::to_string(&samples(2)).unwrap();
    format!(r#"{{"type":"batch","session_id":"{sid}","seq":{seq},"samples":{body}}}"#)
}

/// A JSON object with one more field after `"type":...`.
fn with_extra(json: &str) -> String {
    let (head, tail) = json.split_once(',').unwrap();
    format!(r#"{head},"extra":1,{tail}"#)
}

#[tokio::test]
async fn unknown_fields_are_malformed_in_every_message() {
    let (app, token) = device().await;
    let addr = app.addr();
    let sid = Uuid::new_v4();
    let sample = r#"{"t_us":0,"angles_deg":[0,0,0,90,0,0,0],"extra":1,"orientations":[[1,0,0,0],[1,0,0,0],[1,0,0,0],[1,0,0,0]]}"#;
    let set_start = AgentMessage::SetStart(telearm_wire::SetStart {
        session_id: sid,
        set_index: 0,
        exercise: telearm_wire::ExerciseId::ElbowFlexion,
        side: telearm_wire::Side::Right,
        t_us: 0,
        plan: Some(telearm_wire::SetPlan {
            prescription_id: Uuid::nil(),
            item_index: 0,
            set_number: 1,
            sets: 1,
            repetitions: 10,
            goal_deg: 120.0,
            tolerance_deg: 5.0,
        }),
    })
    .to_json();
    let cases: Vec<(&str, String)> = vec![
        // The defect found: an unknown field inside a sample was ignored.
        (
            "sample, tag first",
            format!(r#"{{"type":"batch","session_id":"{sid}","seq":0,"samples":[{sample}]}}"#),
        ),
        (
            "sample, tag last",
            format!(r#"{{"session_id":"{sid}","seq":0,"samples":[{sample}],"type":"batch"}}"#),
        ),
        ("batch", with_extra(&batch_json(sid, "0"))),
        (
            "session_start",
            with_extra(&common::start(sid, 1_797_120_000_000).to_json()),
        ),
        (
            "session_end",
            with_extra(&common::end(sid, Some(0)).to_json()),
        ),
        ("set_start", with_extra(&set_start)),
        (
            "set_start plan",
            set_start.replace(r#""item_index":0"#, r#""item_index":0,"extra":1"#),
        ),
        (
            "set_end",
            with_extra(
                &AgentMessage::SetEnd(telearm_wire::SetEnd {
                    session_id: sid,
                    set_index: 0,
                    t_us: 10,
                    repetitions: 1,
                })
                .to_json(),
            ),
        ),
        (
            "pain",
            format!(
                r#"{{"type":"pain","extra":1,"session_id":"{sid}","phase":"before","score":3}}"#
            ),
        ),
    ];
    for (what, json) in &cases {
        let (mut ws, session) = started(addr, &token).await;
        let json = json.replace(&sid.to_string(), &session.to_string());
        ws.send(&client(TEXT, json.as_bytes())).await;
        let message = ws.ending().await.assert_refused(
            what,
            Some(ErrorCode::Malformed),
            close_code::MALFORMED,
        );
        assert!(message.contains("extra"), "{what}: {message}");
        assert!(
            app.server.db.samples(session).await.unwrap().is_empty(),
            "{what}: stored"
        );
    }
    // Even before the hello: the hello itself with an unknown field.
    let mut ws = RawWs::open(addr, &token).await;
    ws.send(&client(
        TEXT,
        with_extra(&common::hello().to_json()).as_bytes(),
    ))
    .await;
    ws.ending()
        .await
        .assert_refused("hello", Some(ErrorCode::Malformed), close_code::MALFORMED);
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn seq_above_the_documented_bound_is_refused_by_name() {
    let (app, token) = device().await;
    let addr = app.addr();
    let bound = limits::MAX_SEQ;
    assert_eq!(
        bound,
        (1 << 53) - 1,
        "docs/ingest-protocol.md states 2^53 - 1"
    );
    // The largest allowed seq is stored like any other.
    let (mut ws, sid) = started(addr, &token).await;
    ws.send(&client(
        TEXT,
        batch_json(sid, &bound.to_string()).as_bytes(),
    ))
    .await;
    assert_eq!(
        ws.recv().await,
        ServerMessage::BatchAck {
            session_id: sid,
            seq: bound,
            duplicate: false
        }
    );
    assert_eq!(app.server.db.samples(sid).await.unwrap().len(), 2);
    drop(ws);

    let over = [bound + 1, 1 << 63, u64::MAX];
    for seq in over {
        for binary in [false, true] {
            let what = format!("seq {seq} as {}", if binary { "binary" } else { "JSON" });
            let (mut ws, sid) = started(addr, &token).await;
            if binary {
                let b = Batch {
                    session_id: sid,
                    seq,
                    samples: samples(2),
                };
                ws.send(&client(BINARY, &b.to_binary().unwrap())).await;
            } else {
                ws.send(&client(TEXT, batch_json(sid, &seq.to_string()).as_bytes()))
                    .await;
            }
            let message = ws.ending().await.assert_refused(
                &what,
                Some(ErrorCode::Malformed),
                close_code::MALFORMED,
            );
            assert!(
                message.contains(&bound.to_string()) && !message.contains("not started"),
                "{what}: {message}"
            );
            assert!(
                app.server.db.samples(sid).await.unwrap().is_empty(),
                "{what}"
            );
        }
    }
    // Beyond u64 in JSON: malformed too (the number does not fit).
    let (mut ws, sid) = started(addr, &token).await;
    ws.send(&client(
        TEXT,
        batch_json(sid, "18446744073709551616").as_bytes(),
    ))
    .await;
    ws.ending().await.assert_refused(
        "seq 2^64",
        Some(ErrorCode::Malformed),
        close_code::MALFORMED,
    );
    // And the same bound for session_end's last_seq.
    let (mut ws, sid) = started(addr, &token).await;
    ws.send(&text(&common::end(sid, Some(bound + 1)))).await;
    let message = ws.ending().await.assert_refused(
        "last_seq",
        Some(ErrorCode::Malformed),
        close_code::MALFORMED,
    );
    assert!(message.contains(&bound.to_string()), "last_seq: {message}");
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn oversized_messages_get_too_big_and_a_drained_close() {
    let (app, token) = device().await;
    let addr = app.addr();
    let max = limits::MAX_MESSAGE_BYTES;
    let big = vec![b' '; max + 1];
    let half = vec![b' '; max / 2 + 1];
    let cases: Vec<(&str, Vec<Vec<u8>>)> = vec![
        ("one text frame", vec![client(TEXT, &big)]),
        ("one binary frame", vec![client(BINARY, &big)]),
        // Two fragments, each within the frame limit, together over the message limit.
        (
            "two fragments",
            vec![
                frame(false, false, TEXT, true, &half),
                frame(true, false, CONTINUATION, true, &half),
            ],
        ),
        // Far beyond: 8 MiB, so that most of it is still unread when the server refuses.
        ("8 MiB", vec![client(BINARY, &vec![0u8; 8 << 20])]),
    ];
    for (what, frames) in cases {
        let mut ws = hello(addr, &token).await;
        // The server stops reading the frame at its header: the rest must still be
        // accepted (drained), not refused with a reset.
        let mut written = Ok(());
        for f in &frames {
            written = tokio::time::timeout(Duration::from_secs(20), ws.tcp.write_all(f))
                .await
                .map_err(|_| std::io::ErrorKind::TimedOut)
                .and_then(|r| r.map_err(|e| e.kind()));
            if written.is_err() {
                break;
            }
        }
        let ending = ws.ending().await;
        assert_eq!(written, Ok(()), "{what}: writing the message ({ending:?})");
        let message = ending.assert_refused(what, Some(ErrorCode::TooBig), close_code::TOO_BIG);
        assert!(message.contains(&max.to_string()), "{what}: {message}");
    }
    // A message of exactly the limit is read (and judged on its content).
    let mut ws = hello(addr, &token).await;
    ws.send(&client(TEXT, &vec![b' '; max])).await;
    ws.ending().await.assert_refused(
        "exactly the limit",
        Some(ErrorCode::Malformed),
        close_code::MALFORMED,
    );
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn invalid_utf8_in_a_text_frame_is_1007() {
    let (app, token) = device().await;
    let addr = app.addr();
    let hello_json = common::hello().to_json();
    let mut bad = hello_json.clone().into_bytes();
    // 0xff never occurs in UTF-8.
    bad.insert(bad.len() - 2, 0xff);
    // A truncated two-byte sequence, split over two fragments.
    let (a, b) = hello_json.split_at(hello_json.len() - 2);
    let mut first = a.as_bytes().to_vec();
    first.push(0xc3);
    let cases: Vec<(&str, Vec<Vec<u8>>)> = vec![
        ("one frame", vec![client(TEXT, &bad)]),
        (
            "fragments",
            vec![
                frame(false, false, TEXT, true, &first),
                frame(true, false, CONTINUATION, true, b.as_bytes()),
            ],
        ),
    ];
    for (what, frames) in cases {
        for before_hello in [true, false] {
            let mut ws = if before_hello {
                RawWs::open(addr, &token).await
            } else {
                hello(addr, &token).await
            };
            for f in &frames {
                ws.send(f).await;
            }
            let message = ws.ending().await.assert_refused(
                what,
                Some(ErrorCode::Malformed),
                close_code::MALFORMED,
            );
            assert!(message.contains("UTF-8"), "{what}: {message}");
        }
    }
    // A character split over two fragments is valid.
    let (a, b) = (
        "{\"type\":\"hello\",\"protocol_version\":3,\"agent_version\":\"caf\u{e9}".as_bytes(),
        "\"}",
    );
    let cut = a.len() - 1;
    let mut ws = RawWs::open(addr, &token).await;
    ws.send(&frame(false, false, TEXT, true, &a[..cut])).await;
    let mut rest = a[cut..].to_vec();
    rest.extend_from_slice(b.as_bytes());
    ws.send(&frame(true, false, CONTINUATION, true, &rest))
        .await;
    assert!(matches!(ws.recv().await, ServerMessage::Welcome { .. }));
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn frames_that_break_rfc_6455_get_a_1002_close() {
    let (app, token) = device().await;
    let addr = app.addr();
    let hello_json = common::hello().to_json();
    let hello_bytes = hello_json.as_bytes();
    let cases: Vec<(&str, Vec<Vec<u8>>)> = vec![
        (
            "unmasked frame",
            vec![frame(true, false, TEXT, false, hello_bytes)],
        ),
        (
            "RSV1 without an extension",
            vec![frame(true, true, TEXT, true, hello_bytes)],
        ),
        (
            "orphan continuation",
            vec![frame(true, false, CONTINUATION, true, hello_bytes)],
        ),
        (
            "new message inside a fragmented one",
            vec![
                frame(false, false, TEXT, true, &hello_bytes[..10]),
                frame(true, false, TEXT, true, hello_bytes),
            ],
        ),
        (
            "fragmented ping",
            vec![frame(false, false, PING, true, b"x")],
        ),
        ("ping over 125 bytes", vec![client(PING, &[b'p'; 126])]),
        ("unknown data opcode 0x3", vec![client(0x3, hello_bytes)]),
        ("unknown control opcode 0xB", vec![client(0xB, b"")]),
        ("close frame of one byte", vec![client(CLOSE, &[0x03])]),
        // 1005 is reserved: it must never be sent in a close frame (section 7.4.1).
        (
            "close code 1005",
            vec![client(CLOSE, &1005u16.to_be_bytes())],
        ),
    ];
    for (what, frames) in cases {
        for before_hello in [true, false] {
            let what = format!("{what}{}", if before_hello { " before hello" } else { "" });
            let mut ws = if before_hello {
                RawWs::open(addr, &token).await
            } else {
                hello(addr, &token).await
            };
            for f in &frames {
                ws.send(f).await;
            }
            // A close frame from the client ends the conversation: no error message then,
            // and no second close frame from the client.
            let own_close = what.starts_with("close");
            let ending = if own_close {
                ws.ending_after_own_close().await
            } else {
                ws.ending().await
            };
            let code = (!own_close).then_some(ErrorCode::ProtocolViolation);
            ending.assert_refused(&what, code, PROTOCOL_ERROR);
            let reason = &ending.close.as_ref().unwrap().1;
            assert!(!reason.is_empty(), "{what}: close without a reason");
        }
    }
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn valid_control_frames_keep_the_connection() {
    let (app, token) = device().await;
    let mut ws = RawWs::open(app.addr(), &token).await;
    // A ping of the largest allowed size is answered by a pong with the same payload.
    let payload = [b'p'; 125];
    ws.send(&client(PING, &payload)).await;
    let pong = tokio::time::timeout(Duration::from_secs(20), ws.next_frame())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(pong, Some((true, PONG, payload.to_vec())));
    // An unsolicited pong is ignored; a fragmented hello with a ping between its
    // fragments (allowed: section 5.4) is answered.
    ws.send(&client(PONG, b"x")).await;
    let h = common::hello().to_json();
    let (a, b) = h.split_at(10);
    ws.send(&frame(false, false, TEXT, true, a.as_bytes()))
        .await;
    ws.send(&client(PING, b"between")).await;
    ws.send(&frame(true, false, CONTINUATION, true, b.as_bytes()))
        .await;
    assert!(matches!(ws.recv().await, ServerMessage::Welcome { .. }));
    // A normal close by the client: the server answers with the same code and ends.
    ws.send(&client(CLOSE, &1000u16.to_be_bytes())).await;
    let ending = ws.ending_after_own_close().await;
    ending.assert_refused("client close", None, 1000);
    assert!(ending.messages.is_empty(), "{ending:?}");
    app.server.shutdown().await.unwrap();
}

#[tokio::test]
async fn upgrade_requests_are_checked_before_the_socket_opens() {
    let (app, token) = device().await;
    let addr = app.addr();
    let auth = format!("Authorization: Bearer {token}\r\n");
    let key = "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n";
    let upgrade = "Upgrade: websocket\r\nConnection: keep-alive, Upgrade\r\n";
    let version = "Sec-WebSocket-Version: 13\r\n";
    for (what, headers, status) in [
        ("a plain GET", auth.clone(), 400),
        ("no key", format!("{auth}{upgrade}{version}"), 400),
        (
            "version 8",
            format!("{auth}{upgrade}Sec-WebSocket-Version: 8\r\n{key}"),
            400,
        ),
        ("no token", format!("{upgrade}{version}{key}"), 401),
        (
            "an unknown token",
            format!("Authorization: Bearer nope\r\n{upgrade}{version}{key}"),
            401,
        ),
        // A Connection header listing more than "upgrade" is a valid upgrade.
        ("valid", format!("{auth}{upgrade}{version}{key}"), 101),
    ] {
        let head = format!("GET /api/v1/ingest HTTP/1.1\r\n{headers}");
        let (got, text) = common::raw_request(addr, &head, b"").await;
        assert_eq!(got, status, "{what}: {text}");
        if status == 101 {
            assert!(
                text.to_lowercase()
                    .contains("sec-websocket-accept: s3pplmbitxaq9kygzzhzrbk+xoo="),
                "{text}"
            );
        }
    }
    app.server.shutdown().await.unwrap();
}
