//! Who may drive the app (docs/patient-app-api.md, "Security"): only the page this run
//! opened, on this computer.
//!
//! - The listener binds 127.0.0.1 (src/app/mod.rs): nothing on the network reaches it.
//! - Every `/api/...` request but `/api/health` carries the per-run token (32 bytes of the
//!   OS random generator, hex): other local users cannot read it (it is only in the URL
//!   this run opened and printed), web pages cannot guess it.
//! - A request with a foreign `Origin` (a web site the browser is showing, calling
//!   127.0.0.1 from script) is refused, and the WebSocket must carry the app's Origin.
//! - A `Host` other than `127.0.0.1:PORT` / `localhost:PORT` is refused: a DNS-rebinding
//!   site makes the browser send its own name as Host.

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use telearm_exercise::Language;

use super::api::ApiError;
use super::state::App;

/// The header that carries the token on API requests.
pub const TOKEN_HEADER: &str = "x-telearm-token";

/// A new per-run token: 32 bytes from the operating system's random generator
/// (`getrandom`: the `getrandom(2)` system call on Linux), as 64 hex characters.
pub fn new_token() -> anyhow::Result<String> {
    let mut bytes = [0u8; 32];
    getrandom::fill(&mut bytes)
        .map_err(|e| anyhow::anyhow!("the system's random generator failed ({e})"))?;
    Ok(bytes.iter().map(|b| format!("{b:02x}")).collect())
}

/// Equal without returning early, so the time taken does not tell how much of a guessed
/// token was right.
fn same_token(given: &str, token: &str) -> bool {
    let (a, b) = (given.as_bytes(), token.as_bytes());
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The hosts this run answers to.
fn allowed_hosts(port: u16) -> [String; 2] {
    [format!("127.0.0.1:{port}"), format!("localhost:{port}")]
}

/// The `token` query parameter of `uri` (the WebSocket's).
fn query_token(uri: &axum::http::Uri) -> Option<String> {
    let query = uri.query()?;
    query.split('&').find_map(|pair| {
        let (k, v) = pair.split_once('=')?;
        (k == "token").then(|| v.to_string())
    })
}

fn header_str(headers: &HeaderMap, name: header::HeaderName) -> Option<&str> {
    headers.get(name).and_then(|v| v.to_str().ok())
}

/// Why a request is refused (the error code of the doc), or None.
fn refusal(app: &App, req: &Request) -> Option<(StatusCode, &'static str)> {
    let headers = req.headers();
    let hosts = allowed_hosts(app.port);
    match header_str(headers, header::HOST) {
        Some(host) if hosts.iter().any(|h| h == host) => {}
        _ => return Some((StatusCode::FORBIDDEN, "bad_host")),
    }
    let path = req.uri().path();
    let is_events = path == "/api/events";
    match header_str(headers, header::ORIGIN) {
        Some(origin) if !hosts.iter().any(|h| origin == format!("http://{h}")) => {
            return Some((StatusCode::FORBIDDEN, "bad_origin"));
        }
        Some(_) => {}
        // Browsers always send Origin on a WebSocket upgrade: one without it is not the
        // app's page.
        None if is_events => return Some((StatusCode::FORBIDDEN, "bad_origin")),
        None => {}
    }
    if path.starts_with("/api/") && path != "/api/health" {
        let given = if is_events {
            query_token(req.uri())
        } else {
            header_str(headers, header::HeaderName::from_static(TOKEN_HEADER)).map(str::to_owned)
        };
        if !given.is_some_and(|t| same_token(&t, &app.token)) {
            return Some((StatusCode::UNAUTHORIZED, "bad_token"));
        }
    }
    None
}

/// The words of a refusal for the patient.
pub fn refusal_message(code: &str, lang: Language) -> &'static str {
    match (code, lang) {
        ("bad_token", Language::En) => {
            "This page belongs to an earlier start of the app. Close it and open telearm again."
        }
        ("bad_token", Language::Es) => {
            "Esta página es de un inicio anterior de la aplicación. Ciérrela y vuelva a abrir telearm."
        }
        (_, Language::En) => {
            "This page may not control telearm. Open telearm from its icon on this computer."
        }
        (_, Language::Es) => {
            "Esta página no puede controlar telearm. Abra telearm desde su icono en este ordenador."
        }
    }
}

/// The middleware: refuses a foreign Host or Origin and a missing or wrong token (see the
/// module docs), and sets the caching and CSP headers.
pub async fn guard(State(app): State<Arc<App>>, req: Request, next: Next) -> Response {
    if let Some((status, code)) = refusal(&app, &req) {
        tracing::warn!(
            code,
            path = %req.uri().path(),
            host = ?req.headers().get(header::HOST),
            origin = ?req.headers().get(header::ORIGIN),
            "request refused"
        );
        let message = refusal_message(code, app.language());
        return ApiError::new(status, code, message.to_string()).into_response();
    }
    let is_api = req.uri().path().starts_with("/api/");
    let mut response = next.run(req).await;
    let headers = response.headers_mut();
    if is_api {
        headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    }
    let csp = format!(
        "default-src 'self'; connect-src 'self' ws://127.0.0.1:{p} ws://localhost:{p}; \
         img-src 'self' data:; style-src 'self' 'unsafe-inline'",
        p = app.port
    );
    if let Ok(v) = HeaderValue::from_str(&csp) {
        headers.insert(header::CONTENT_SECURITY_POLICY, v);
    }
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    response
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_64_hex_characters_and_differ_every_run() {
        let a = new_token().unwrap();
        let b = new_token().unwrap();
        assert_eq!(a.len(), 64);
        assert!(
            a.chars()
                .all(|c| c.is_ascii_hexdigit() && !c.is_ascii_uppercase())
        );
        assert_ne!(a, b);
    }

    #[test]
    fn token_comparison_needs_every_character() {
        let t = "ab".repeat(32);
        assert!(same_token(&t, &t));
        assert!(!same_token(&t[..63], &t));
        assert!(!same_token(&format!("{}c", &t[..63]), &t));
        assert!(!same_token("", &t));
    }

    #[test]
    fn the_websocket_token_is_read_from_the_query() {
        let uri: axum::http::Uri = "/api/events?x=1&token=abc".parse().unwrap();
        assert_eq!(query_token(&uri).as_deref(), Some("abc"));
        let uri: axum::http::Uri = "/api/events?tokens=abc".parse().unwrap();
        assert_eq!(query_token(&uri), None);
    }
}
