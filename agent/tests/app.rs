//! The patient's app end to end: the real `telearm-agent app --simulate --no-browser`
//! binary with a fresh folder, the real `telearm-server` binary on loopback, and plain
//! HTTP and WebSocket clients doing what the page does (docs/patient-app-api.md).
//!
//! Checked: the address printed on the first line; the listener on 127.0.0.1 only; the
//! token, Origin and Host rules; pairing errors in words (a wrong code, a closed port, in
//! English and in Spanish) and a pairing that works; the calibration with the simulated
//! board reaching "done" with per-sensor progress on the event stream and the file stored;
//! a clean stop with an event stream open.
//!
//! Size: over 800 lines; the harness (starting the app and server binaries, the HTTP and
//! WebSocket clients) belongs in tests/common, which is the next split.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use futures_util::StreamExt;
use serde_json::{Value, json};
use tokio_tungstenite::tungstenite;

/// The app binary running, with its address and token.
struct App {
    child: Child,
    port: u16,
    token: String,
    stderr: std::sync::Arc<std::sync::Mutex<String>>,
}

impl App {
    fn start(dir: &std::path::Path, extra: &[&str]) -> App {
        let mut child = Command::new(AGENT)
            .args(["app", "--simulate", "--no-browser", "--seed", "5"])
            .args(extra)
            .arg("--config-dir")
            .arg(dir)
            .env("TELEARM_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let url = line
            .trim()
            .strip_prefix("telearm app: ")
            .unwrap_or_else(|| panic!("first line {line:?}"))
            .to_string();
        let rest = url.strip_prefix("http://127.0.0.1:").unwrap();
        let (port, query) = rest.split_once("/?token=").unwrap();
        let token = query.split('&').next().unwrap().to_string();
        let stderr = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let sink = std::sync::Arc::clone(&stderr);
        let mut err = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = err.read(&mut buf) {
                if n == 0 {
                    break;
                }
                sink.lock()
                    .unwrap()
                    .push_str(&String::from_utf8_lossy(&buf[..n]));
            }
        });
        App {
            child,
            port: port.parse().unwrap(),
            token,
            stderr,
        }
    }

    fn base(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn http() -> ureq::Agent {
        ureq::Agent::config_builder()
            .http_status_as_error(false)
            .timeout_global(Some(Duration::from_secs(60)))
            .build()
            .new_agent()
    }

    /// `(status, JSON body)` of a request with the token.
    fn get(&self, path: &str) -> (u16, Value) {
        let mut r = App::http()
            .get(format!("{}{path}", self.base()))
            .header("X-Telearm-Token", &self.token)
            .call()
            .unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap())
    }

    fn post(&self, path: &str, body: Value) -> (u16, Value) {
        let mut r = App::http()
            .post(format!("{}{path}", self.base()))
            .header("X-Telearm-Token", &self.token)
            .send_json(body)
            .unwrap();
        (r.status().as_u16(), r.body_mut().read_json().unwrap())
    }

    fn ws_request(&self, token: &str, origin: Option<&str>) -> tungstenite::http::Request<()> {
        use tungstenite::client::IntoClientRequest;
        let mut req = format!("ws://127.0.0.1:{}/api/events?token={token}", self.port)
            .into_client_request()
            .unwrap();
        if let Some(origin) = origin {
            req.headers_mut().insert("Origin", origin.parse().unwrap());
        }
        req
    }

    fn origin(&self) -> String {
        format!("http://127.0.0.1:{}", self.port)
    }

    fn stderr(&self) -> String {
        self.stderr.lock().unwrap().clone()
    }
}

impl Drop for App {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A raw HTTP/1.1 request (to send any Host header): `(status, body)`.
fn raw_get(port: u16, path: &str, headers: &[(&str, &str)]) -> (u16, String) {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let mut req = format!("GET {path} HTTP/1.1\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    s.write_all(req.as_bytes()).unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    let status = out
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = out
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (status, body)
}

fn error_code(body: &Value) -> &str {
    body["error"]["code"].as_str().unwrap_or("")
}

/// A port nothing listens on (free a moment ago).
fn closed_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A non-loopback IPv4 address of this machine, if it has one (no packet is sent: a UDP
/// "connect" only picks the route).
fn other_local_address() -> Option<std::net::IpAddr> {
    let s = std::net::UdpSocket::bind("0.0.0.0:0").ok()?;
    s.connect("10.255.255.255:9").ok()?;
    let ip = s.local_addr().ok()?.ip();
    (!ip.is_loopback() && !ip.is_unspecified()).then_some(ip)
}

#[test]
fn the_app_is_private_pairs_in_plain_words_and_calibrates() {
    let bin = server_bin();
    let tmp = tempfile::tempdir().unwrap();
    let db = tmp.path().join("server.db");
    create_physician(&bin, &db, "dr");
    let server = Server::start(&bin, &db, "127.0.0.1:0");
    let http = Http::login(server.addr, "dr");
    let patient = http.patient("P");
    let dir = tmp.path().join("agent");
    let app = App::start(&dir, &["--calibration-speed", "0"]);
    assert_eq!(app.token.len(), 64, "{}", app.token);
    assert!(app.token.chars().all(|c| c.is_ascii_hexdigit()));

    // Health needs no token; everything else does.
    let (status, body) = raw_get(
        app.port,
        "/api/health",
        &[("Host", &format!("127.0.0.1:{}", app.port))],
    );
    assert_eq!((status, body.as_str()), (200, r#"{"ok":true}"#));
    let mut r = App::http()
        .get(format!("{}/api/state", app.base()))
        .call()
        .unwrap();
    assert_eq!(r.status(), 401);
    let body: Value = r.body_mut().read_json().unwrap();
    assert_eq!(error_code(&body), "bad_token");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("open telearm again"),
        "{body}"
    );
    let wrong = "0".repeat(64);
    let mut r = App::http()
        .get(format!("{}/api/state", app.base()))
        .header("X-Telearm-Token", &wrong)
        .call()
        .unwrap();
    assert_eq!(r.status(), 401);
    assert_eq!(error_code(&r.body_mut().read_json().unwrap()), "bad_token");

    // A web site's script (foreign Origin) and a rebinding name (foreign Host): 403, even
    // with the right token.
    let mut r = App::http()
        .get(format!("{}/api/state", app.base()))
        .header("X-Telearm-Token", &app.token)
        .header("Origin", "http://evil.example")
        .call()
        .unwrap();
    assert_eq!(r.status(), 403);
    assert_eq!(error_code(&r.body_mut().read_json().unwrap()), "bad_origin");
    let (status, body) = raw_get(
        app.port,
        "/api/state",
        &[
            ("Host", &format!("evil.example:{}", app.port)),
            ("X-Telearm-Token", &app.token),
        ],
    );
    assert_eq!(status, 403, "{body}");
    assert!(body.contains("bad_host"), "{body}");
    let (status, _) = raw_get(app.port, "/", &[("Host", "evil.example")]);
    assert_eq!(status, 403);
    // localhost is the same app.
    let (status, _) = raw_get(
        app.port,
        "/api/health",
        &[
            ("Host", &format!("localhost:{}", app.port)),
            ("Origin", &format!("http://localhost:{}", app.port)),
        ],
    );
    assert_eq!(status, 200);
    // The page itself (the built app, or the page saying how to build it), no token.
    let (status, page) = raw_get(
        app.port,
        "/",
        &[("Host", &format!("127.0.0.1:{}", app.port))],
    );
    assert_eq!(status, 200);
    assert!(page.contains("<html"), "{page}");

    // 127.0.0.1 only: not on 127.0.0.2 (also this machine) nor on its network address.
    assert!(TcpStream::connect(("127.0.0.2", app.port)).is_err());
    if let Some(ip) = other_local_address() {
        assert!(
            TcpStream::connect_timeout(&(ip, app.port).into(), Duration::from_secs(2)).is_err(),
            "the app answers on {ip}"
        );
    }

    let (status, state) = app.get("/api/state");
    assert_eq!(status, 200);
    assert_eq!(state["paired"], Value::Null);
    assert_eq!(state["upload"]["state"], "not_paired");
    assert_eq!(state["calibration"]["status"], "missing");
    assert_eq!(state["board"]["simulated"], true);
    assert_eq!(state["language"], "en");

    // Pairing: a wrong code, in words, said once.
    let server_url = format!("http://{}", server.addr);
    let (status, body) = app.post(
        "/api/pair",
        json!({"server": server_url, "code": "AAAA-AAAA"}),
    );
    assert_eq!((status, error_code(&body)), (400, "wrong_code"), "{body}");
    let text = body["error"]["message"].as_str().unwrap();
    assert!(text.contains("ask your physician for a new one"), "{text}");
    assert_eq!(text.matches("new one").count(), 1, "{text}");
    // Nothing listens: no connection, without "os error".
    let (status, body) = app.post(
        "/api/pair",
        json!({"server": format!("http://127.0.0.1:{}", closed_port()), "code": "AAAA-AAAA"}),
    );
    assert_eq!(error_code(&body), "no_connection", "{body}");
    assert_eq!(status, 502);
    let text = body["error"]["message"].as_str().unwrap();
    assert!(
        text.contains("connected to the internet") && !text.contains("os error"),
        "{text}"
    );
    let (_, body) = app.post(
        "/api/pair",
        json!({"server": "clinic.example", "code": "AAAA-AAAA"}),
    );
    assert_eq!(error_code(&body), "bad_address", "{body}");
    let (_, body) = app.post("/api/pair", json!({"server": 3}));
    assert_eq!(error_code(&body), "bad_request", "{body}");

    // Spanish: saved in the folder, and the errors follow.
    let (status, state) = app.post("/api/language", json!({"language": "es"}));
    assert_eq!((status, state["language"].as_str()), (200, Some("es")));
    let saved: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("app.json")).unwrap()).unwrap();
    assert_eq!(saved["language"], "es");
    let (_, body) = app.post(
        "/api/pair",
        json!({"server": server_url, "code": "AAAA-AAAA"}),
    );
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("pida uno nuevo a su médico"),
        "{body}"
    );
    let (_, body) = app.post("/api/language", json!({"language": "fr"}));
    assert_eq!(error_code(&body), "bad_request");
    app.post("/api/language", json!({"language": "en"}));

    // The right code: paired, and the server knows the device.
    let code = http.pairing_code(&patient);
    let (status, state) = app.post("/api/pair", json!({"server": server_url, "code": code}));
    assert_eq!(status, 200, "{state}");
    assert_eq!(state["paired"]["server"], server_url.as_str());
    let stored: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("agent.json")).unwrap()).unwrap();
    let devices = http.get(&format!("/patients/{patient}/devices"));
    assert!(
        devices
            .as_array()
            .unwrap()
            .iter()
            .any(|d| d["id"] == stored["device_id"]),
        "{devices}"
    );
    // The same code again: used.
    let (_, body) = app.post("/api/pair", json!({"server": server_url, "code": code}));
    assert_eq!(error_code(&body), "wrong_code");

    // Calibration, watched on the event stream as the page does.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let states: Vec<Value> = rt.block_on(async {
        // Without the app's Origin, or with a wrong token: refused.
        for (token, origin) in [
            (app.token.as_str(), None),
            (app.token.as_str(), Some("http://evil.example")),
            (wrong.as_str(), Some(app.origin().as_str())),
        ] {
            match tokio_tungstenite::connect_async(app.ws_request(token, origin)).await {
                Err(tungstenite::Error::Http(r)) => {
                    assert!(r.status() == 401 || r.status() == 403, "{}", r.status())
                }
                other => panic!("{origin:?}: {:?}", other.map(|_| ())),
            }
        }
        let (mut ws, _) =
            tokio_tungstenite::connect_async(app.ws_request(&app.token, Some(&app.origin())))
                .await
                .unwrap();
        let first = next_json(&mut ws).await;
        assert_eq!(first["type"], "state");
        assert_eq!(first["state"]["activity"], Value::Null);
        let (status, state) = app.post("/api/calibration/start", json!({}));
        assert_eq!(status, 200, "{state}");
        assert_eq!(state["activity"]["kind"], "calibration");
        // Only one activity at a time.
        let (status, body) = app.post("/api/calibration/start", json!({}));
        assert_eq!((status, error_code(&body)), (409, "busy"));
        let deadline = Instant::now() + Duration::from_secs(120);
        let mut seen = Vec::new();
        loop {
            assert!(Instant::now() < deadline, "no done: {seen:?}");
            let event = tokio::time::timeout(Duration::from_secs(60), next_json(&mut ws))
                .await
                .unwrap_or_else(|_| panic!("no event; the app said:\n{}", app.stderr()));
            if event["type"] != "state" {
                continue;
            }
            let activity = event["state"]["activity"].clone();
            seen.push(event["state"].clone());
            match activity["phase"].as_str() {
                Some("done") => break,
                Some("failed") => panic!("calibration failed: {activity}"),
                _ => {}
            }
        }
        ws.close(None).await.ok();
        seen
    });
    // Progress per sensor: four sensors, six sides each, then the turning.
    let running: Vec<&Value> = states
        .iter()
        .map(|s| &s["activity"])
        .filter(|a| a["sensors"].as_array().is_some_and(|s| !s.is_empty()))
        .collect();
    assert!(!running.is_empty(), "{states:?}");
    for a in &running {
        let sensors = a["sensors"].as_array().unwrap();
        assert_eq!(sensors.len(), 4, "{a}");
        for s in sensors {
            assert_eq!(s["faces"].as_array().unwrap().len(), 6, "{s}");
            let pct = s["coverage_pct"].as_f64().unwrap();
            assert!((0.0..=100.0).contains(&pct), "{s}");
        }
    }
    // Once turning, every sensor has held all six sides.
    for a in running.iter().filter(|a| a["phase"] == "turning") {
        for s in a["sensors"].as_array().unwrap() {
            assert!(
                s["faces"].as_array().unwrap().iter().all(|f| f == true),
                "{a}"
            );
        }
    }
    let last = states.last().unwrap();
    assert_eq!(last["calibration"]["status"], "fresh", "{last}");
    assert_eq!(last["board"]["sensors"], json!([true, true, true, true]));
    // Stored as `telearm-agent calibrate` stores it: one file per board, four sensors.
    let files: Vec<_> = std::fs::read_dir(dir.join("calibration"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    assert_eq!(files.len(), 1, "{files:?}");
    let cal: Value = serde_json::from_str(&std::fs::read_to_string(&files[0]).unwrap()).unwrap();
    assert_eq!(cal["sensors"].as_array().unwrap().len(), 4);
    // Closing the result clears the screen.
    let (_, state) = app.post("/api/calibration/cancel", json!({}));
    assert_eq!(state["activity"], Value::Null);

    // Ctrl-C stops the app promptly, with an event stream open.
    let rt2 = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let ws = rt2.block_on(async {
        tokio_tungstenite::connect_async(app.ws_request(&app.token, Some(&app.origin())))
            .await
            .unwrap()
            .0
    });
    let mut app = app;
    let t0 = Instant::now();
    let status = Command::new("kill")
        .args(["-INT", &app.child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    loop {
        if let Some(status) = app.child.try_wait().unwrap() {
            assert!(status.success(), "{}", app.stderr());
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the app did not stop:\n{}",
            app.stderr()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    drop(ws);
    // Started from the desktop, nobody reads standard error: the log is in the agent's
    // folder too, beside what it printed.
    let log = std::fs::read_to_string(dir.join("agent.log")).unwrap_or_default();
    for line in ["pairing refused", "calibration started"] {
        assert!(log.contains(line), "agent.log has no {line:?}:\n{log}");
        assert!(app.stderr().contains(line), "stderr has no {line:?}");
    }
}

async fn next_json<S>(ws: &mut S) -> Value
where
    S: futures_util::Stream<Item = Result<tungstenite::Message, tungstenite::Error>> + Unpin,
{
    loop {
        match ws.next().await {
            Some(Ok(tungstenite::Message::Text(t))) => return serde_json::from_str(&t).unwrap(),
            Some(Ok(_)) => continue,
            other => panic!("event stream ended: {other:?}"),
        }
    }
}

/// A pairing link opens the app with the address and the code for the page to fill in.
#[test]
fn a_pairing_link_prefills_the_page_address() {
    let tmp = tempfile::tempdir().unwrap();
    let mut child = Command::new(AGENT)
        .args([
            "app",
            "--no-browser",
            "--simulate",
            "--pair-link",
            "telearm://pair?server=https%3A%2F%2Fclinic.example&code=K7QM-2XPA",
            "--config-dir",
        ])
        .arg(tmp.path())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    let _ = child.kill();
    let _ = child.wait();
    assert!(
        line.trim()
            .ends_with("&server=https%3A%2F%2Fclinic.example&code=K7QM-2XPA"),
        "{line}"
    );
    // A malformed link: a one-line error, no app.
    let out = Command::new(AGENT)
        .args([
            "app",
            "--no-browser",
            "--pair-link",
            "https://x",
            "--config-dir",
        ])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("not a telearm pairing link"), "{err}");
}

/// A whole guided session driven as the page drives it: HTTP for the patient's answers,
/// the event stream for everything shown. The simulated patient does a prescribed
/// two-exercise plan; the set marks and both pain ratings arrive at the server.
#[test]
fn a_guided_session_over_http_and_the_event_stream() {
    let clinic = Clinic::start(5);
    let plan = clinic.http.post(
        &format!("/patients/{}/prescriptions", clinic.patient),
        json!({"sessions_per_week": 3, "items": [
            {"exercise": "shoulder_flexion", "side": "right", "sets": 2, "repetitions": 3,
             "goal_deg": 85.0, "tolerance_deg": 5.0, "rest_s": 4.0},
            {"exercise": "elbow_flexion", "side": "right", "sets": 1, "repetitions": 3,
             "goal_deg": 130.0, "tolerance_deg": 5.0, "rest_s": 4.0}
        ]}),
    );
    assert_eq!(plan["items"].as_array().unwrap().len(), 2, "{plan}");
    let app = App::start(&clinic.config, &["--speed", "4"]);

    // The plan arrives from the clinic in the background.
    let deadline = Instant::now() + Duration::from_secs(30);
    let state = loop {
        let (_, state) = app.get("/api/state");
        if !state["plan"].is_null() {
            break state;
        }
        assert!(Instant::now() < deadline, "no plan: {state}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(state["plan"]["source"], "the clinic");
    let items = state["plan"]["items"].as_array().unwrap();
    assert_eq!(items.len(), 2);
    assert_eq!(items[0]["name"], "Shoulder flexion");
    assert_eq!(items[1]["exercise"], "elbow_flexion");
    assert_eq!(state["calibration"]["status"], "fresh");
    assert_eq!(state["upload"]["state"], "online");

    let (status, body) = app.post("/api/session/skip", json!({}));
    assert_eq!((status, error_code(&body)), (409, "no_session"));
    let (status, body) = app.post("/api/session/start", json!({"pain_before": 11}));
    assert_eq!((status, error_code(&body)), (400, "bad_pain"));

    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    struct Seen {
        phases: Vec<String>,
        counts: Vec<(String, u64, u64)>,
        said: Vec<String>,
        angles: usize,
        summary: Value,
    }
    let seen = rt.block_on(async {
        let (mut ws, _) =
            tokio_tungstenite::connect_async(app.ws_request(&app.token, Some(&app.origin())))
                .await
                .unwrap();
        let first = next_json(&mut ws).await;
        assert_eq!(first["type"], "state");
        let (status, state) = app.post("/api/session/start", json!({"pain_before": 3}));
        assert_eq!(status, 200, "{state}");
        assert_eq!(state["activity"]["kind"], "session", "{state}");
        let (status, body) = app.post("/api/calibration/start", json!({}));
        assert_eq!((status, error_code(&body)), (409, "busy"));
        let mut seen = Seen {
            phases: Vec::new(),
            counts: Vec::new(),
            said: Vec::new(),
            angles: 0,
            summary: Value::Null,
        };
        let deadline = Instant::now() + Duration::from_secs(300);
        let mut finished = false;
        loop {
            assert!(
                Instant::now() < deadline,
                "no summary: {:?} {:?}\n{}",
                seen.phases,
                seen.said,
                app.stderr()
            );
            let event = tokio::time::timeout(Duration::from_secs(60), next_json(&mut ws))
                .await
                .unwrap_or_else(|_| panic!("no event; the app said:\n{}", app.stderr()));
            match event["type"].as_str().unwrap() {
                "angles" => {
                    assert_eq!(event["angles_deg"].as_array().unwrap().len(), 7);
                    assert_eq!(event["segments"].as_array().unwrap().len(), 4);
                    seen.angles += 1;
                }
                "say" | "problem" => seen.said.push(event["key"].as_str().unwrap().into()),
                "state" => {
                    let a = &event["state"]["activity"];
                    if a["kind"] == "summary" {
                        seen.summary = a.clone();
                        break;
                    }
                    let Some(phase) = a["phase"].as_str() else {
                        continue;
                    };
                    if seen.phases.last().map(String::as_str) != Some(phase) {
                        seen.phases.push(phase.to_string());
                    }
                    if phase == "set" {
                        let c = (
                            a["set"]["exercise"].as_str().unwrap().to_string(),
                            a["set"]["set_number"].as_u64().unwrap(),
                            a["count"].as_u64().unwrap(),
                        );
                        if seen.counts.last() != Some(&c) {
                            seen.counts.push(c);
                        }
                    }
                    if phase == "pain_after" && !finished {
                        finished = true;
                        let (status, body) =
                            app.post("/api/session/finish", json!({"pain_after": 12}));
                        assert_eq!((status, error_code(&body)), (400, "bad_pain"));
                        let (status, state) =
                            app.post("/api/session/finish", json!({"pain_after": 2}));
                        assert_eq!(status, 200, "{state}");
                    }
                }
                other => panic!("unknown event type {other}"),
            }
        }
        seen
    });
    // The phases in order (the raise may show or not between pose and get_ready).
    let from_pose: Vec<&str> = seen
        .phases
        .iter()
        .map(String::as_str)
        .skip_while(|p| *p != "pose")
        .filter(|p| *p != "raise")
        .collect();
    assert_eq!(
        &from_pose[..8],
        &[
            "pose",
            "get_ready",
            "set",
            "rest",
            "set",
            "rest",
            "set",
            "pain_after"
        ],
        "{:?}",
        seen.phases
    );
    // Each set's count rises to its 3 repetitions ("1 of 3", "2 of 3", ...).
    for (exercise, n) in [
        ("shoulder_flexion", 1),
        ("shoulder_flexion", 2),
        ("elbow_flexion", 1),
    ] {
        let counts: Vec<u64> = seen
            .counts
            .iter()
            .filter(|(e, s, _)| e == exercise && *s == n)
            .map(|(_, _, c)| *c)
            .collect();
        assert_eq!(counts.first(), Some(&0), "{exercise} {n}: {counts:?}");
        assert!(counts.windows(2).all(|w| w[1] >= w[0]), "{counts:?}");
        assert!(
            counts.last().is_some_and(|c| *c >= 2),
            "{exercise} {n}: {counts:?}"
        );
    }
    for key in [
        "plan_today",
        "hold_pose",
        "start_now",
        "set_done",
        "ask_pain_after",
    ] {
        assert!(seen.said.iter().any(|k| k == key), "{key}: {:?}", seen.said);
    }
    assert!(seen.angles > 1000, "{} angle events", seen.angles);
    let s = &seen.summary;
    assert_eq!(
        (s["planned_sets"].as_u64(), s["done_sets"].as_u64()),
        (Some(3), Some(3)),
        "{s}"
    );
    assert_eq!(s["uploaded"], true, "{s}");
    // A reload shows the summary too, until it is closed.
    let (_, state) = app.get("/api/state");
    assert_eq!(state["activity"]["kind"], "summary");
    let (_, state) = app.post("/api/summary/close", json!({}));
    assert_eq!(state["activity"], Value::Null);

    // At the server: the session with both pains and its three marked sets.
    let sessions = clinic
        .http
        .get(&format!("/patients/{}/sessions", clinic.patient));
    let sessions = sessions.as_array().unwrap();
    assert_eq!(sessions.len(), 1, "{sessions:?}");
    assert_eq!(
        (
            sessions[0]["pain_before"].as_i64(),
            sessions[0]["pain_after"].as_i64()
        ),
        (Some(3), Some(2))
    );
    let rom = clinic.http.get(&format!(
        "/sessions/{}/rom",
        sessions[0]["id"].as_str().unwrap()
    ));
    let sets = rom["rom"]["sets"].as_array().unwrap();
    let names: Vec<&str> = sets
        .iter()
        .map(|x| x["exercise"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        ["shoulder_flexion", "shoulder_flexion", "elbow_flexion"]
    );
    for set in sets {
        assert_eq!(set["source"], "marked", "{set}");
        assert_eq!(set["agent_repetitions"], 3, "{set}");
        assert_eq!(set["repetition_count"], 3, "{set}");
    }
}

/// Offline: the clinic's server cannot be reached, so the app shows the plan kept from the
/// last connection and says it is offline.
#[test]
fn offline_the_app_shows_the_kept_plan() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let pairing = json!({
        "server_url": format!("http://127.0.0.1:{}", closed_port()),
        "device_id": "00000000-0000-4000-8000-000000000001",
        "patient_id": "00000000-0000-4000-8000-000000000002",
        "device_token": "t",
    });
    std::fs::write(dir.join("agent.json"), pairing.to_string()).unwrap();
    let plan = json!({
        "prescription_id": "00000000-0000-4000-8000-000000000003",
        "created_at_ms": 1_760_000_000_000_i64,
        "sessions_per_week": 3,
        "items": [{"exercise": "elbow_flexion", "side": "left", "sets": 2, "repetitions": 8,
                   "goal_deg": 120.0, "tolerance_deg": 5.0, "rest_s": 30.0}],
    });
    std::fs::write(dir.join("plan.json"), plan.to_string()).unwrap();
    std::fs::write(dir.join("app.json"), r#"{"language":"es"}"#).unwrap();
    let app = App::start(dir, &[]);
    let deadline = Instant::now() + Duration::from_secs(30);
    let state = loop {
        let (_, state) = app.get("/api/state");
        if state["upload"]["state"] == "offline" {
            break state;
        }
        assert_eq!(state["upload"]["state"], "connecting", "{state}");
        assert!(Instant::now() < deadline, "{state}");
        std::thread::sleep(Duration::from_millis(100));
    };
    assert_eq!(state["language"], "es");
    assert!(
        state["paired"]["server"]
            .as_str()
            .unwrap()
            .starts_with("http://127.0.0.1:")
    );
    assert_eq!(state["plan"]["source"], "the copy kept offline", "{state}");
    let item = &state["plan"]["items"][0];
    assert_eq!(item["exercise"], "elbow_flexion");
    assert_eq!(item["name"], "Flexión de codo", "{item}");
    assert_eq!(item["side"], "left");
    assert_eq!(
        (item["sets"].as_u64(), item["repetitions"].as_u64()),
        (Some(2), Some(8))
    );
    // The kept copy stays (it is what the next offline session follows).
    assert!(dir.join("plan.json").exists());
}

/// The patient's language goes between the clinic and the app: the physician's choice
/// (the clinical context) is what the app starts in, and the patient's own choice in the
/// app reaches the clinic.
#[test]
fn the_patients_language_follows_the_physician_and_goes_back() {
    let clinic = Clinic::start(6);
    let set = clinic.http.post(
        &format!("/patients/{}/clinical", clinic.patient),
        json!({"diagnosis": "", "language": "es"}),
    );
    assert_eq!(set["language"], "es", "{set}");
    let app = App::start(&clinic.config, &[]);
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let (_, state) = app.get("/api/state");
        if state["language"] == "es" {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "the app did not take the physician's language: {state}"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
    let (status, _) = app.post("/api/language", json!({"language": "en"}));
    assert_eq!(status, 200);
    clinic_gets_language(&clinic, &app, "en", "the patient's choice");
    drop(app);

    // Offline (the clinic's address answers nothing), the patient switches to Spanish;
    // back online, the next start tells the clinic instead of taking its older "en".
    let pairing_file = clinic.config.join("agent.json");
    let online = std::fs::read_to_string(&pairing_file).unwrap();
    let mut offline: Value = serde_json::from_str(&online).unwrap();
    offline["server_url"] = json!(format!("http://127.0.0.1:{}", closed_port()));
    std::fs::write(&pairing_file, offline.to_string()).unwrap();
    let app = App::start(&clinic.config, &[]);
    let (status, state) = app.post("/api/language", json!({"language": "es"}));
    assert_eq!((status, &state["language"]), (200, &json!("es")), "{state}");
    std::thread::sleep(Duration::from_millis(500));
    drop(app);
    std::fs::write(&pairing_file, online).unwrap();
    let app = App::start(&clinic.config, &[]);
    clinic_gets_language(&clinic, &app, "es", "the choice made offline");
    std::thread::sleep(Duration::from_millis(500));
    let (_, state) = app.get("/api/state");
    assert_eq!(
        state["language"], "es",
        "the clinic's older value won: {state}"
    );
    let saved = std::fs::read_to_string(clinic.config.join("app.json")).unwrap();
    assert!(!saved.contains("language_unsent"), "{saved}");
}

/// Waits (30 s at most) until the clinic has `language` for the patient.
fn clinic_gets_language(clinic: &Clinic, app: &App, language: &str, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let p = clinic.http.get(&format!("/patients/{}", clinic.patient));
        if p["language"] == language {
            return;
        }
        assert!(
            Instant::now() < deadline,
            "{what} ({language}) did not reach the clinic: {p}\n{}",
            app.stderr()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// Started twice for one folder (the desktop icon clicked twice, a pairing link opened
/// while the app runs), the second start gives the running app's page and exits; once
/// the app is gone, even killed, the next start is a new app.
#[test]
fn a_second_start_opens_the_running_app() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let first = App::start(dir, &[]);
    let second = |extra: &[&str]| {
        let t0 = Instant::now();
        let args: Vec<&str> = ["app", "--simulate", "--no-browser"]
            .into_iter()
            .chain(extra.iter().copied())
            .collect();
        let stdout = agent_succeeds(&args, dir);
        assert!(t0.elapsed() < Duration::from_secs(15));
        stdout
    };
    let line = second(&[]);
    let want = format!("telearm app: {}/?token={}\n", first.base(), first.token);
    assert_eq!(line, want);
    // A pairing link opened meanwhile: the running app's page with its address and code.
    let line = second(&[
        "--pair-link",
        "telearm://pair?server=https%3A%2F%2Fc.example&code=K7QM-2XPA",
    ]);
    assert_eq!(
        line,
        format!(
            "telearm app: {}/?token={}&server=https%3A%2F%2Fc.example&code=K7QM-2XPA\n",
            first.base(),
            first.token
        )
    );
    let (status, _) = first.get("/api/state");
    assert_eq!(status, 200, "the first app stopped answering");
    let first_token = first.token.clone();
    drop(first); // SIGKILL: no clean exit, the lock goes with the process
    assert!(
        dir.join("app.url").exists(),
        "a killed app leaves its address"
    );
    let next = App::start(dir, &[]);
    let (status, _) = next.get("/api/state");
    assert_eq!(status, 200);
    assert_ne!(
        next.token, first_token,
        "the killed app's stale address was followed instead of starting a new app"
    );
}
