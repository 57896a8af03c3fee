//! Test harness: the real server on a random loopback port against a fresh database (a
//! SQLite file, or a new PostgreSQL database when `TELEARM_TEST_POSTGRES` names a server:
//! scripts/test.sh runs the server's suites a second time so), a minimal HTTP/1.1 client (no
//! extra dependency) and a WebSocket agent.
#![allow(clippy::unwrap_used, clippy::expect_used, dead_code)]

use std::net::SocketAddr;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use telearm_server::store::{Location, Role};
use telearm_server::{Config, RunningServer, admin};
use telearm_wire::{AgentMessage, Batch, Sample, ServerMessage, SessionStart, Side};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use uuid::Uuid;

pub mod nats;

pub const PASSWORD: &str = "correct horse battery staple";

pub struct TestApp {
    pub server: RunningServer,
    pub dir: tempfile::TempDir,
}

/// The PostgreSQL server the suites run against instead of SQLite (a URL of a database on
/// it that the tests may connect to, to create their own), if any.
pub fn postgres_server() -> Option<String> {
    std::env::var("TELEARM_TEST_POSTGRES")
        .ok()
        .filter(|u| !u.is_empty())
}

/// A fresh database for one test: a new, empty PostgreSQL database when
/// [`postgres_server`] names one, else `name` in `dir` (SQLite).
pub async fn fresh_database(dir: &std::path::Path, name: &str) -> Location {
    use sqlx::Connection;
    let Some(server) = postgres_server() else {
        return Location::Sqlite(dir.join(name));
    };
    let db = format!("t_{}", Uuid::new_v4().simple());
    let mut admin = sqlx::postgres::PgConnection::connect(&server)
        .await
        .unwrap_or_else(|e| panic!("TELEARM_TEST_POSTGRES={server}: {e}"));
    // The name is made here from a UUID.
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {db}")))
        .execute(&mut admin)
        .await
        .unwrap();
    admin.close().await.ok();
    let (prefix, _) = server.rsplit_once('/').unwrap();
    Location::Postgres(format!("{prefix}/{db}"))
}

impl TestApp {
    pub async fn spawn() -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        let location = fresh_database(dir.path(), "test.db").await;
        TestApp::spawn_with(dir, Config::new(location)).await
    }

    /// Another instance on the same database as `self` (PostgreSQL: several instances).
    pub async fn spawn_beside(&self) -> TestApp {
        let dir = tempfile::tempdir().unwrap();
        TestApp::spawn_with(dir, Config::new(self.server.database.clone())).await
    }

    /// The server with `config`, listening on a free loopback port.
    pub async fn spawn_with(dir: tempfile::TempDir, mut config: Config) -> TestApp {
        config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
        let server = telearm_server::spawn(config).await.unwrap();
        TestApp { server, dir }
    }

    pub fn addr(&self) -> SocketAddr {
        self.server.addr
    }

    pub async fn user(&self, name: &str, role: Role) -> Client {
        admin::create_account(&self.server.db, name, name, role, PASSWORD)
            .await
            .unwrap();
        let mut c = Client::new(self.addr());
        let r = c
            .post_json(
                "/api/v1/auth/login",
                &serde_json::json!({"username": name, "password": PASSWORD}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        c.csrf = Some(r.json()["csrf_token"].as_str().unwrap().to_owned());
        c
    }
}

#[derive(Debug)]
pub struct Resp {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: String,
}

impl Resp {
    /// Parses a whole HTTP/1.1 response (status line, headers, body; chunked or not).
    pub fn parse(raw: &[u8]) -> Resp {
        let text = String::from_utf8_lossy(raw).into_owned();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        let mut lines = head.split("\r\n");
        let status: u16 = lines
            .next()
            .unwrap()
            .split(' ')
            .nth(1)
            .unwrap()
            .parse()
            .unwrap();
        let headers: Vec<(String, String)> = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
            .collect();
        let chunked = headers
            .iter()
            .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"));
        let body = if chunked {
            dechunk(body)
        } else {
            body.to_owned()
        };
        Resp {
            status,
            headers,
            body,
        }
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_str(&self.body).unwrap_or_else(|e| panic!("{e}: {}", self.body))
    }
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
}

/// A browser-like client: keeps the session cookie, sends the CSRF header when it has one.
pub struct Client {
    pub addr: SocketAddr,
    pub cookie: Option<String>,
    pub csrf: Option<String>,
}

impl Client {
    pub fn new(addr: SocketAddr) -> Client {
        Client {
            addr,
            cookie: None,
            csrf: None,
        }
    }

    pub async fn request(&mut self, method: &str, path: &str, body: Option<&str>) -> Resp {
        let mut s = TcpStream::connect(self.addr).await.unwrap();
        let mut req = format!(
            "{method} {path} HTTP/1.1\r\nHost: {}\r\nConnection: close\r\n",
            self.addr
        );
        if let Some(c) = &self.cookie {
            req.push_str(&format!("Cookie: {c}\r\n"));
        }
        if let Some(t) = &self.csrf {
            req.push_str(&format!("X-CSRF-Token: {t}\r\n"));
        }
        let body = body.unwrap_or("");
        if method != "GET" {
            req.push_str("Content-Type: application/json\r\n");
        }
        req.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
        s.write_all(req.as_bytes()).await.unwrap();
        let mut raw = Vec::new();
        tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut raw))
            .await
            .unwrap()
            .unwrap();
        let resp = Resp::parse(&raw);
        if let Some(sc) = resp.header("set-cookie") {
            let kv = sc.split(';').next().unwrap().to_owned();
            self.cookie = if kv.ends_with('=') { None } else { Some(kv) };
        }
        resp
    }

    pub async fn get(&mut self, path: &str) -> Resp {
        self.request("GET", path, None).await
    }

    pub async fn post_json(&mut self, path: &str, v: &serde_json::Value) -> Resp {
        self.request("POST", path, Some(&v.to_string())).await
    }

    pub async fn create_patient(&mut self, name: &str) -> Uuid {
        let r = self
            .post_json(
                "/api/v1/patients",
                &serde_json::json!({"display_name": name}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        r.json()["id"].as_str().unwrap().parse().unwrap()
    }

    /// Generates a pairing code and redeems it like the agent: returns the device token.
    pub async fn pair(&mut self, patient: Uuid) -> (Uuid, String) {
        let r = self
            .post_json(
                &format!("/api/v1/patients/{patient}/pairing-codes"),
                &serde_json::json!({}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        let code = r.json()["code"].as_str().unwrap().to_owned();
        let mut anon = Client::new(self.addr);
        let r = anon
            .post_json(
                "/api/v1/pair",
                &serde_json::json!({"code": code, "device_name": "test-pc"}),
            )
            .await;
        assert_eq!(r.status, 200, "{}", r.body);
        let j = r.json();
        (
            j["device_id"].as_str().unwrap().parse().unwrap(),
            j["device_token"].as_str().unwrap().to_owned(),
        )
    }
}

fn dechunk(body: &str) -> String {
    let mut out = String::new();
    let mut rest = body;
    while let Some((size, after)) = rest.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 {
            break;
        }
        out.push_str(&after[..n]);
        rest = &after[n + 2..];
    }
    out
}

pub type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<TcpStream>>;

/// Opens the ingest socket with a device token (no Hello yet).
pub async fn connect_agent(
    addr: SocketAddr,
    token: &str,
) -> Result<Ws, tokio_tungstenite::tungstenite::Error> {
    let mut req = format!("ws://{addr}/api/v1/ingest")
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    tokio_tungstenite::connect_async(req)
        .await
        .map(|(ws, _)| ws)
}

pub async fn send(ws: &mut Ws, m: &AgentMessage) {
    ws.send(Message::Text(m.to_json().into())).await.unwrap();
}

pub async fn send_raw(ws: &mut Ws, text: &str) {
    ws.send(Message::Text(text.to_owned().into()))
        .await
        .unwrap();
}

/// Next server message, or the close code if the server closed.
pub async fn recv(ws: &mut Ws) -> Result<ServerMessage, Option<u16>> {
    loop {
        let m = tokio::time::timeout(Duration::from_secs(20), ws.next())
            .await
            .expect("no answer from server within 20 s");
        match m {
            Some(Ok(Message::Text(t))) => return Ok(ServerMessage::parse(t.as_str()).unwrap()),
            Some(Ok(Message::Close(f))) => return Err(f.map(|f| u16::from(f.code))),
            Some(Ok(_)) => continue,
            Some(Err(_)) | None => return Err(None),
        }
    }
}

/// Connects and says hello.
pub async fn agent(addr: SocketAddr, token: &str) -> Ws {
    let mut ws = connect_agent(addr, token).await.unwrap();
    send(&mut ws, &hello()).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Welcome { .. })
    ));
    ws
}

pub fn hello() -> AgentMessage {
    AgentMessage::Hello {
        protocol_version: telearm_wire::PROTOCOL_VERSION,
        agent_version: "test".into(),
    }
}

pub fn start(session_id: Uuid, started_at_unix_ms: i64) -> AgentMessage {
    AgentMessage::SessionStart(SessionStart {
        session_id,
        side: Side::Right,
        exercise: "elbow_flexion".into(),
        started_at_unix_ms,
        sample_rate_hz: 100.0,
        calibration_quality: 0.95,
    })
}

/// Elbow flexion 0..amplitude with one repetition every 5 s (0.2 Hz), 100 Hz, n samples.
pub fn elbow_stream(n: usize, amplitude: f32) -> Vec<Sample> {
    (0..n)
        .map(|i| {
            let t = i as f32 / 100.0;
            let ph = 2.0 * std::f32::consts::PI * 0.2 * t;
            let mut a = [0.0f32; 7];
            a[3] = amplitude / 2.0 - amplitude / 2.0 * ph.cos();
            let half = (a[3].to_radians()) / 2.0;
            Sample {
                t_us: i as i64 * 10_000,
                angles_deg: a,
                orientations: [
                    [1.0, 0.0, 0.0, 0.0],
                    [1.0, 0.0, 0.0, 0.0],
                    [half.cos(), 0.0, half.sin(), 0.0],
                    [half.cos(), 0.0, half.sin(), 0.0],
                ],
            }
        })
        .collect()
}

pub fn batch(session_id: Uuid, seq: u64, samples: &[Sample]) -> AgentMessage {
    AgentMessage::Batch(Batch {
        session_id,
        seq,
        samples: samples.to_vec(),
    })
}

pub fn end(session_id: Uuid, last_seq: Option<u64>) -> AgentMessage {
    AgentMessage::SessionEnd {
        session_id,
        ended_at_unix_ms: 0,
        last_seq,
    }
}

/// Streams a whole session (batches of 100) and ends it; returns the session id.
pub async fn stream_session(
    addr: SocketAddr,
    token: &str,
    samples: &[Sample],
    started_at_ms: i64,
) -> Uuid {
    let sid = Uuid::new_v4();
    let mut ws = agent(addr, token).await;
    send(&mut ws, &start(sid, started_at_ms)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    let chunks: Vec<&[Sample]> = samples.chunks(100).collect();
    for (i, c) in chunks.iter().enumerate() {
        send(&mut ws, &batch(sid, i as u64, c)).await;
    }
    for _ in 0..chunks.len() {
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::BatchAck {
                duplicate: false,
                ..
            })
        ));
    }
    send(&mut ws, &end(sid, Some(chunks.len() as u64 - 1))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    sid
}

/// Streams a whole session as a protocol-3 agent does: start, one set of `exercise`
/// marked from the first to the last sample (with the given goal), pain before and after,
/// the batches, the end (unless `end` is false: the session stays live). Returns its id.
#[allow(dead_code)]
#[allow(clippy::too_many_arguments)]
pub async fn stream_guided_session(
    addr: SocketAddr,
    token: &str,
    samples: &[Sample],
    started_at_ms: i64,
    exercise: telearm_wire::ExerciseId,
    goal: Option<(f32, f32)>,
    pain: Option<(u8, u8)>,
    end_it: bool,
) -> Uuid {
    let sid = Uuid::new_v4();
    let mut ws = agent(addr, token).await;
    send(&mut ws, &start(sid, started_at_ms)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    let first = samples.first().map_or(0, |s| s.t_us);
    let last = samples.last().map_or(0, |s| s.t_us);
    send(
        &mut ws,
        &AgentMessage::SetStart(telearm_wire::SetStart {
            session_id: sid,
            set_index: 0,
            exercise,
            side: Side::Right,
            t_us: first,
            plan: goal.map(|(goal_deg, tolerance_deg)| telearm_wire::SetPlan {
                prescription_id: Uuid::nil(),
                item_index: 0,
                set_number: 1,
                sets: 1,
                repetitions: 10,
                goal_deg,
                tolerance_deg,
            }),
        }),
    )
    .await;
    if let Some((before, _)) = pain {
        let m =
            format!(r#"{{"type":"pain","session_id":"{sid}","phase":"before","score":{before}}}"#);
        ws.send(Message::Text(m.into())).await.unwrap();
    }
    let chunks: Vec<&[Sample]> = samples.chunks(100).collect();
    for (i, c) in chunks.iter().enumerate() {
        send(&mut ws, &batch(sid, i as u64, c)).await;
    }
    for _ in 0..chunks.len() {
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::BatchAck {
                duplicate: false,
                ..
            })
        ));
    }
    if end_it {
        send(
            &mut ws,
            &AgentMessage::SetEnd(telearm_wire::SetEnd {
                session_id: sid,
                set_index: 0,
                t_us: last,
                repetitions: 0,
            }),
        )
        .await;
        if let Some((_, after)) = pain {
            let m = format!(
                r#"{{"type":"pain","session_id":"{sid}","phase":"after","score":{after}}}"#
            );
            ws.send(Message::Text(m.into())).await.unwrap();
        }
        send(&mut ws, &end(sid, Some(chunks.len() as u64 - 1))).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::SessionEnded { .. })
        ));
    }
    sid
}

/// Shoulder abduction 0..amplitude, one repetition every 5 s, 100 Hz, n samples.
#[allow(dead_code)]
pub fn abduction_stream(n: usize, amplitude: f32) -> Vec<Sample> {
    let mut s = elbow_stream(n, amplitude);
    for x in &mut s {
        x.angles_deg[1] = x.angles_deg[3];
        x.angles_deg[3] = 0.0;
    }
    s
}

/// The `telearm-server` binary of this build.
pub const SERVER_BIN: &str = env!("CARGO_BIN_EXE_telearm-server");

/// Runs an admin subcommand of the binary on `db` with `stdin` (passwords are read there).
pub fn admin(db: &std::path::Path, args: &[&str], stdin: &str) -> std::process::Output {
    use std::io::Write as _;
    let mut child = std::process::Command::new(SERVER_BIN)
        .arg("--database")
        .arg(db)
        .args(args)
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(stdin.as_bytes())
        .unwrap();
    child.wait_with_output().unwrap()
}

/// The server binary running as a child process, killed when dropped (also when an
/// assertion fails, so a failing test leaves no server behind).
pub struct ServerProc(pub std::process::Child);

impl ServerProc {
    /// SIGKILL.
    pub fn kill(&mut self) -> std::io::Result<()> {
        self.0.kill()
    }
    pub fn wait(&mut self) -> std::io::Result<std::process::ExitStatus> {
        self.0.wait()
    }
    pub fn id(&self) -> u32 {
        self.0.id()
    }
}

impl Drop for ServerProc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Starts the binary on `db`, listening on 127.0.0.1:`port` (0 = a free port), and
/// returns it with its address (read from its first line of stdout).
pub fn start_server(db: &std::path::Path, port: u16) -> (ServerProc, SocketAddr) {
    start_server_with(db, port, &[])
}

/// [`start_server`] with more command-line options (e.g. `["--nats", url]`).
pub fn start_server_with(
    db: &std::path::Path,
    port: u16,
    options: &[&str],
) -> (ServerProc, SocketAddr) {
    use std::io::BufRead as _;
    let mut child = std::process::Command::new(SERVER_BIN)
        .arg("--database")
        .arg(db)
        .args(["--listen", &format!("127.0.0.1:{port}"), "--log", "warn"])
        .args(options)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let addr = line
        .trim()
        .rsplit("http://")
        .next()
        .unwrap()
        .parse()
        .unwrap();
    (ServerProc(child), addr)
}

/// One raw HTTP/1.1 request for tests that need what [`Client`] cannot send (arbitrary
/// headers, WebSocket upgrades, bytes that are not UTF-8). `head` is the request line and
/// any headers, each ending in CRLF; Host, Connection and Content-Length are added. A
/// write error is ignored (a server may answer 413 and close before reading an oversized
/// body); the answer is read until the server closes or, for a 101, until its head is
/// complete. Returns the status and the whole answer as text.
pub async fn raw_request(addr: SocketAddr, head: &str, body: &[u8]) -> (u16, String) {
    let mut s = TcpStream::connect(addr).await.unwrap();
    let mut req = format!(
        "{head}Host: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n\r\n",
        body.len()
    )
    .into_bytes();
    req.extend_from_slice(body);
    let _ = s.write_all(&req).await;
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    loop {
        let n = match tokio::time::timeout(Duration::from_secs(20), s.read(&mut chunk))
            .await
            .expect("server did not answer within 20 s")
        {
            Ok(n) => n,
            Err(_) => break,
        };
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf);
        if n == 0 || (text.starts_with("HTTP/1.1 101") && text.contains("\r\n\r\n")) {
            break;
        }
    }
    let text = String::from_utf8_lossy(&buf).into_owned();
    let status = text
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no status line in {text:?}"));
    (status, text)
}

/// SHA-256 over every sample's time and angles at the stored precision (centidegrees,
/// server/src/chunk.rs), in order: what an agent sent against what was stored.
pub fn stored_checksum(samples: &[Sample]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    for s in samples {
        h.update(s.t_us.to_le_bytes());
        for a in s.angles_deg {
            h.update(((a * telearm_wire::STORED_ANGLE_SCALE).round() as i64).to_le_bytes());
        }
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}
