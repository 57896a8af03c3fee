//! Security headers on every response (HTML, API, errors alike).
//!
//! The web app is built by Vite into same-origin files with no inline script or style
//! (`web/index.html` loads one module and one stylesheet), so the policy can be strict:
//! nothing from other origins, no inline code, no framing (clickjacking), no MIME sniffing,
//! no referrer leaking patient ids in URLs to other sites.

use axum::extract::State;
use axum::http::{HeaderName, HeaderValue, header};
use axum::response::Response;

use crate::AppState;

/// Content-Security-Policy of every response. `connect-src 'self'` covers the same-origin
/// WebSocket (`ws:`/`wss:` to the page's own host, CSP Level 3 §6.7.2.8).
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; \
     style-src 'self'; img-src 'self' data: blob:; connect-src 'self'; object-src 'none'; \
     base-uri 'none'; form-action 'self'; frame-ancestors 'none'";

/// The fixed headers, in the order they are set.
pub const SECURITY_HEADERS: [(HeaderName, &str); 5] = [
    (header::CONTENT_SECURITY_POLICY, CONTENT_SECURITY_POLICY),
    (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
    (header::X_FRAME_OPTIONS, "DENY"),
    (header::REFERRER_POLICY, "no-referrer"),
    (
        HeaderName::from_static("cross-origin-opener-policy"),
        "same-origin",
    ),
];

/// `Strict-Transport-Security` when the server is reached over HTTPS (its own TLS or an
/// `https://` public URL behind a proxy): browsers then refuse plain HTTP to it for a year
/// (RFC 6797; sent over plain HTTP it would be ignored, §8.1, so it is left out there).
pub const HSTS: &str = "max-age=31536000";

/// Response middleware (`axum::middleware::map_response_with_state`): adds
/// [`SECURITY_HEADERS`] (and [`HSTS`] under HTTPS) unless a handler set one itself.
pub async fn security_headers(State(state): State<AppState>, mut resp: Response) -> Response {
    let headers = resp.headers_mut();
    if state.config.secure_cookies() && !headers.contains_key(header::STRICT_TRANSPORT_SECURITY) {
        headers.insert(
            header::STRICT_TRANSPORT_SECURITY,
            HeaderValue::from_static(HSTS),
        );
    }
    for (name, value) in SECURITY_HEADERS {
        if !headers.contains_key(&name) {
            headers.insert(name, HeaderValue::from_static(value));
        }
    }
    resp
}
