//! HTTPS and WSS: the real server with `--tls-cert`/`--tls-key` on a random loopback port,
//! checked with an independent rustls client that trusts only the test CA.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
#[path = "common/pki.rs"]
mod pki;

use std::net::SocketAddr;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use common::{PASSWORD, Resp, Ws, batch, elbow_stream, end, hello, recv, send, start};
use telearm_server::store::Role;
use telearm_server::{Config, RunningServer, admin};
use telearm_wire::ServerMessage;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_rustls::rustls;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use uuid::Uuid;

async fn spawn_tls(db: &Path, cert: &Path, key: &Path) -> anyhow::Result<RunningServer> {
    let mut config = Config::new(db.to_path_buf());
    config.listen = SocketAddr::from(([127, 0, 0, 1], 0));
    config.tls = Some((cert.to_path_buf(), key.to_path_buf()));
    telearm_server::spawn(config).await
}

/// A client that trusts only `ca_pem` (not the system's roots).
#[allow(deprecated)] // ring's provider: see server/src/tls.rs
fn client_config(ca_pem: &str) -> Arc<rustls::ClientConfig> {
    use rustls::pki_types::CertificateDer;
    use rustls::pki_types::pem::PemObject;
    let mut roots = rustls::RootCertStore::empty();
    for cert in CertificateDer::pem_slice_iter(ca_pem.as_bytes()) {
        roots.add(cert.unwrap()).unwrap();
    }
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    Arc::new(config)
}

/// One HTTP/1.1 request over TLS (server name `localhost`, as in the certificate).
async fn https(
    addr: SocketAddr,
    tls: &Arc<rustls::ClientConfig>,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Resp {
    let tcp = TcpStream::connect(addr).await.unwrap();
    let name = rustls::pki_types::ServerName::try_from("localhost").unwrap();
    let mut s = tokio_rustls::TlsConnector::from(Arc::clone(tls))
        .connect(name, tcp)
        .await
        .unwrap();
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    if method != "GET" {
        req.push_str("Content-Type: application/json\r\n");
    }
    req.push_str(&format!("Content-Length: {}\r\n\r\n{body}", body.len()));
    s.write_all(req.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    let read = tokio::time::timeout(Duration::from_secs(20), s.read_to_end(&mut raw)).await;
    // A peer that closes without TLS close_notify is reported as UnexpectedEof after the
    // data; the response is complete either way (Connection: close).
    if let Ok(Err(e)) = read {
        assert_eq!(e.kind(), std::io::ErrorKind::UnexpectedEof, "{e}");
    }
    Resp::parse(&raw)
}

async fn wss_agent(addr: SocketAddr, tls: &Arc<rustls::ClientConfig>, token: &str) -> Ws {
    let mut req = format!("wss://localhost:{}/api/v1/ingest", addr.port())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse().unwrap());
    let tcp = TcpStream::connect(addr).await.unwrap();
    let connector = tokio_tungstenite::Connector::Rustls(Arc::clone(tls));
    let (mut ws, _) =
        tokio_tungstenite::client_async_tls_with_config(req, tcp, None, Some(connector))
            .await
            .unwrap();
    send(&mut ws, &hello()).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::Welcome { .. })
    ));
    ws
}

fn cookie_pair(resp: &Resp) -> String {
    resp.header("set-cookie")
        .unwrap()
        .split(';')
        .next()
        .unwrap()
        .to_owned()
}

fn attributes(set_cookie: &str) -> Vec<String> {
    set_cookie
        .split(';')
        .skip(1)
        .map(|a| a.trim().to_ascii_lowercase())
        .collect()
}

#[tokio::test]
async fn https_login_cookie_is_secure_and_wss_ingest_survives_graceful_shutdown() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki::make(dir.path(), "clinic");
    let db = dir.path().join("tls.db");
    let server = spawn_tls(&db, &pki.server_cert, &pki.server_key)
        .await
        .unwrap();
    let addr = server.addr;
    let tls = client_config(&pki.ca_pem);

    let r = https(addr, &tls, "GET", "/healthz", &[], "").await;
    assert_eq!(r.status, 200, "{}", r.body);
    assert_eq!(r.json()["status"], "ok");

    // Login: the session cookie carries Secure (TLS on, no --public-url given).
    admin::create_account(&server.db, "doc", "Doc", Role::Physician, PASSWORD)
        .await
        .unwrap();
    let login = https(
        addr,
        &tls,
        "POST",
        "/api/v1/auth/login",
        &[],
        &serde_json::json!({"username": "doc", "password": PASSWORD}).to_string(),
    )
    .await;
    assert_eq!(login.status, 200, "{}", login.body);
    let attrs = attributes(login.header("set-cookie").unwrap());
    for want in ["secure", "httponly", "samesite=strict"] {
        assert!(attrs.iter().any(|a| a == want), "{want} missing: {attrs:?}");
    }
    // Under HTTPS browsers are told to stay on HTTPS.
    assert_eq!(
        login.header("strict-transport-security"),
        Some(telearm_server::headers::HSTS)
    );
    let cookie = cookie_pair(&login);
    let csrf = login.json()["csrf_token"].as_str().unwrap().to_owned();
    let auth: [(&str, &str); 2] = [("Cookie", &cookie), ("X-CSRF-Token", &csrf)];
    let me = https(addr, &tls, "GET", "/api/v1/auth/me", &auth, "").await;
    assert_eq!(me.status, 200, "{}", me.body);

    // Pair a device over HTTPS, then stream over WSS.
    let patient = https(
        addr,
        &tls,
        "POST",
        "/api/v1/patients",
        &auth,
        r#"{"display_name": "Ana"}"#,
    )
    .await
    .json()["id"]
        .as_str()
        .unwrap()
        .to_owned();
    let code = https(
        addr,
        &tls,
        "POST",
        &format!("/api/v1/patients/{patient}/pairing-codes"),
        &auth,
        "{}",
    )
    .await
    .json()["code"]
        .as_str()
        .unwrap()
        .to_owned();
    let paired = https(
        addr,
        &tls,
        "POST",
        "/api/v1/pair",
        &[],
        &serde_json::json!({"code": code, "device_name": "pc"}).to_string(),
    )
    .await;
    assert_eq!(paired.status, 200, "{}", paired.body);
    let token = paired.json()["device_token"].as_str().unwrap().to_owned();

    // 20 batches of 100 samples; the first is acknowledged before the shutdown starts, the
    // rest are in flight when it does.
    let samples = elbow_stream(2000, 90.0);
    let chunks: Vec<_> = samples.chunks(100).collect();
    let sid = Uuid::new_v4();
    let mut ws = wss_agent(addr, &tls, &token).await;
    send(&mut ws, &start(sid, 1_700_000_000_000)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    send(&mut ws, &batch(sid, 0, chunks[0])).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::BatchAck { seq: 0, .. })
    ));
    for (seq, c) in chunks.iter().enumerate().skip(1) {
        send(&mut ws, &batch(sid, seq as u64, c)).await;
    }
    let shutdown = tokio::spawn(server.shutdown());
    let mut acked = vec![0u64];
    while let Ok(m) = recv(&mut ws).await {
        if let ServerMessage::BatchAck { seq, .. } = m {
            acked.push(seq);
        }
    }
    shutdown.await.unwrap().unwrap();

    // Restarted (TLS again): every acknowledged batch is there; resending everything
    // completes the session with each sample once.
    let server = spawn_tls(&db, &pki.server_cert, &pki.server_key)
        .await
        .unwrap();
    let addr = server.addr;
    // The login session survives the restart (stored in the database).
    let stored = https(
        addr,
        &tls,
        "GET",
        &format!("/api/v1/sessions/{sid}/samples"),
        &auth,
        "",
    )
    .await;
    assert_eq!(stored.status, 200, "{}", stored.body);
    let stored_t: Vec<i64> = stored
        .json()
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect();
    for seq in &acked {
        let first_t_us = *seq as i64 * 100 * 10_000;
        assert!(
            stored_t.contains(&first_t_us),
            "acknowledged batch {seq} lost"
        );
    }
    let mut ws = wss_agent(addr, &tls, &token).await;
    send(&mut ws, &start(sid, 1_700_000_000_000)).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionStarted { .. })
    ));
    for (seq, c) in chunks.iter().enumerate() {
        send(&mut ws, &batch(sid, seq as u64, c)).await;
        assert!(matches!(
            recv(&mut ws).await,
            Ok(ServerMessage::BatchAck { .. })
        ));
    }
    send(&mut ws, &end(sid, Some(chunks.len() as u64 - 1))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Ok(ServerMessage::SessionEnded { .. })
    ));
    let stored = https(
        addr,
        &tls,
        "GET",
        &format!("/api/v1/sessions/{sid}/samples"),
        &auth,
        "",
    )
    .await
    .json();
    let t: Vec<i64> = stored
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect();
    let want: Vec<i64> = samples.iter().map(|s| s.t_us).collect();
    assert_eq!(t, want, "each sample exactly once, in order");

    // Logout clears the cookie with the same attributes, Secure included.
    let out = https(addr, &tls, "POST", "/api/v1/auth/logout", &auth, "").await;
    assert_eq!(out.status, 200, "{}", out.body);
    let attrs = attributes(out.header("set-cookie").unwrap());
    assert!(attrs.iter().any(|a| a == "secure"), "{attrs:?}");
    assert!(attrs.iter().any(|a| a == "max-age=0"), "{attrs:?}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn plain_http_on_the_tls_port_gets_a_400_that_says_https() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki::make(dir.path(), "clinic");
    let server = spawn_tls(
        &dir.path().join("tls.db"),
        &pki.server_cert,
        &pki.server_key,
    )
    .await
    .unwrap();
    let resp = common::Client::new(server.addr).get("/healthz").await;
    assert_eq!(resp.status, 400, "{}", resp.body);
    assert!(resp.body.contains("https://"), "{}", resp.body);
    // The refusal did not disturb the server.
    let tls = client_config(&pki.ca_pem);
    assert_eq!(
        https(server.addr, &tls, "GET", "/healthz", &[], "")
            .await
            .status,
        200
    );
    // A client that does not trust the clinic's CA cannot connect at all.
    let other = pki::make(dir.path(), "other");
    let tcp = TcpStream::connect(server.addr).await.unwrap();
    let refused = tokio_rustls::TlsConnector::from(client_config(&other.ca_pem))
        .connect(
            rustls::pki_types::ServerName::try_from("localhost").unwrap(),
            tcp,
        )
        .await
        .unwrap_err();
    assert!(refused.to_string().contains("UnknownIssuer"), "{refused}");
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn unusable_certificate_or_key_is_refused_at_start_with_the_file_named() {
    let dir = tempfile::tempdir().unwrap();
    let pki = pki::make(dir.path(), "clinic");
    let other = pki::make(dir.path(), "other");
    let db = dir.path().join("tls.db");
    let missing = dir.path().join("missing.pem");
    let garbage = dir.path().join("garbage.pem");
    std::fs::write(&garbage, "not a certificate\n").unwrap();

    let cases: [(&Path, &Path, &[&str]); 5] = [
        (&missing, &pki.server_key, &["missing.pem", "--tls-cert"]),
        (&pki.server_cert, &missing, &["missing.pem", "--tls-key"]),
        (
            &garbage,
            &pki.server_key,
            &["garbage.pem", "BEGIN CERTIFICATE"],
        ),
        // Flags swapped: the key file holds a certificate.
        (&pki.server_key, &pki.server_cert, &["swapped"]),
        // A key from another certificate.
        (
            &pki.server_cert,
            &other.server_key,
            &["does not belong", "other-key.pem", "clinic-cert.pem"],
        ),
    ];
    for (cert, key, wanted) in cases {
        let err = match spawn_tls(&db, cert, key).await {
            Ok(_) => panic!("{} + {} accepted", cert.display(), key.display()),
            Err(e) => e.to_string(),
        };
        for w in wanted {
            assert!(err.contains(w), "{w:?} not in: {err}");
        }
    }
    // Nothing was opened: the refused starts did not create the database.
    assert!(!db.exists());

    // The binary prints the same one-line error and exits non-zero.
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_telearm-server"))
        .args(["--database"])
        .arg(&db)
        .args(["--listen", "127.0.0.1:0", "--tls-cert"])
        .arg(&missing)
        .arg("--tls-key")
        .arg(&pki.server_key)
        .env_remove("TELEARM_TLS_CERT")
        .env_remove("TELEARM_TLS_KEY")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("cannot read the TLS certificate") && stderr.contains("missing.pem"),
        "{stderr}"
    );
}
