//! Physician login: argon2id password hashes, session cookies, CSRF, login rate limiting.
//!
//! - The cookie `telearm_session` holds 32 random bytes (hex); the database stores only its
//!   SHA-256. Attributes: `HttpOnly; SameSite=Strict; Path=/; Max-Age=...`, plus `Secure`
//!   when the server is served over HTTPS (TLS configured or an https public URL).
//! - CSRF: every request that changes state (any method but GET/HEAD/OPTIONS) made with the
//!   cookie must carry the header `X-CSRF-Token` equal to the per-session token returned by
//!   login and `GET /api/v1/auth/me`. Login itself requires `Content-Type: application/json`,
//!   which a cross-site form cannot send without a CORS preflight (which the server never
//!   grants).
//! - Login failures are counted per user name and per client address in a sliding window;
//!   over the limit the answer is 429 with Retry-After even for the right password. The
//!   error text never says whether the user exists, and an unknown user still costs one
//!   argon2 verification so timing does not tell either.

use std::collections::HashMap;
use std::net::{IpAddr, SocketAddr};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::error::Json;
use argon2::{Argon2, PasswordHasher, PasswordVerifier};
use axum::extract::{ConnectInfo, FromRequestParts, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, Method, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use uuid::Uuid;

use crate::AppState;
use crate::error::{Error, Result};
use crate::store::{Role, User, now_ms};

/// Name of the session cookie.
pub const COOKIE_NAME: &str = "telearm_session";
/// Header carrying the CSRF token.
pub const CSRF_HEADER: &str = "x-csrf-token";

/// Hashes a password with argon2id (default parameters of the argon2 crate: m = 19 MiB,
/// t = 2, p = 1, the OWASP minimum).
pub fn hash_password(password: &str) -> anyhow::Result<String> {
    let hash = Argon2::default()
        .hash_password(password.as_bytes())
        .map_err(|e| anyhow::anyhow!("cannot hash password: {e}"))?;
    Ok(hash.to_string())
}

/// Checks a password against a stored PHC string.
pub fn verify_password(password: &str, phc: &str) -> bool {
    Argon2::default()
        .verify_password(password.as_bytes(), phc)
        .is_ok()
}

/// Minimum password length accepted by account creation.
pub const MIN_PASSWORD_LEN: usize = 10;

/// `n` random bytes from the OS, hex encoded.
pub fn random_hex(n: usize) -> Result<String> {
    let mut buf = vec![0u8; n];
    getrandom::fill(&mut buf).map_err(|e| Error::Internal(format!("OS random: {e}")))?;
    Ok(hex(&buf))
}

/// Lower-case hex.
pub fn hex(bytes: &[u8]) -> String {
    const DIGITS: &[u8; 16] = b"0123456789abcdef";
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push(DIGITS[usize::from(b >> 4)] as char);
        s.push(DIGITS[usize::from(b & 15)] as char);
    }
    s
}

/// SHA-256 hex of a token (session cookie, device token, pairing code). Tokens have at
/// least 40 bits of entropy and a short life (pairing codes) or 256 bits (the others), so a
/// fast hash is enough; passwords use argon2id.
pub fn token_hash(token: &str) -> String {
    hex(&Sha256::digest(token.as_bytes()))
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// A logged-in user, extracted from the cookie. For state-changing methods the CSRF header
/// is checked here, so every handler taking `CurrentUser` is protected.
#[derive(Debug, Clone)]
pub struct CurrentUser {
    /// The account.
    pub user: User,
    /// CSRF token of this login session.
    pub csrf_token: String,
    token_hash: String,
}

impl CurrentUser {
    /// The user's id.
    pub fn id(&self) -> Uuid {
        self.user.id
    }

    /// Refuses non-admins.
    pub fn require_admin(&self) -> Result<()> {
        if self.user.role == Role::Admin {
            Ok(())
        } else {
            Err(Error::Forbidden("this needs an admin account"))
        }
    }
}

/// The value of cookie `name` in the request headers.
pub fn cookie(headers: &HeaderMap, name: &str) -> Option<String> {
    headers
        .get_all(header::COOKIE)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(';'))
        .filter_map(|kv| kv.trim().split_once('='))
        .find(|(k, _)| *k == name)
        .map(|(_, v)| v.to_owned())
}

impl FromRequestParts<AppState> for CurrentUser {
    type Rejection = Error;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self> {
        let token = cookie(&parts.headers, COOKIE_NAME).ok_or(Error::Unauthorized)?;
        let hash = token_hash(&token);
        let (user, csrf_token) = state
            .db
            .web_session(&hash)
            .await?
            .ok_or(Error::Unauthorized)?;
        let safe = matches!(parts.method, Method::GET | Method::HEAD | Method::OPTIONS);
        if !safe {
            let sent = parts
                .headers
                .get(CSRF_HEADER)
                .and_then(|v| v.to_str().ok())
                .unwrap_or("");
            if !constant_time_eq(sent.as_bytes(), csrf_token.as_bytes()) {
                return Err(Error::Forbidden(
                    "missing or wrong X-CSRF-Token header; use the token from /api/v1/auth/me",
                ));
            }
        }
        Ok(CurrentUser {
            user,
            csrf_token,
            token_hash: hash,
        })
    }
}

/// Sliding-window counter of failed logins.
#[derive(Debug, Default)]
pub struct LoginLimiter {
    failures: Mutex<HashMap<String, Vec<Instant>>>,
}

/// Failed logins allowed per user name per window.
pub const MAX_FAILURES_PER_USER: usize = 5;
/// Failed logins allowed per client address per window.
pub const MAX_FAILURES_PER_ADDR: usize = 20;
/// Window length.
pub const FAILURE_WINDOW: Duration = Duration::from_secs(15 * 60);
/// Most keys tracked (memory bound); the oldest half is dropped beyond it.
const MAX_TRACKED: usize = 100_000;

impl LoginLimiter {
    fn keys(username: &str, addr: IpAddr) -> [(String, usize); 2] {
        [
            (
                format!("u:{}", username.to_lowercase()),
                MAX_FAILURES_PER_USER,
            ),
            (format!("a:{addr}"), MAX_FAILURES_PER_ADDR),
        ]
    }

    /// Seconds to wait if blocked.
    pub fn blocked(&self, username: &str, addr: IpAddr) -> Option<u64> {
        let now = Instant::now();
        let map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        let mut wait = None;
        for (key, max) in Self::keys(username, addr) {
            if let Some(v) = map.get(&key) {
                let recent: Vec<&Instant> =
                    v.iter().filter(|t| now - **t < FAILURE_WINDOW).collect();
                if recent.len() >= max
                    && let Some(oldest) = recent.first()
                {
                    let s = (FAILURE_WINDOW - (now - **oldest)).as_secs().max(1);
                    wait = Some(wait.map_or(s, |w: u64| w.max(s)));
                }
            }
        }
        wait
    }

    /// Records a failure.
    pub fn fail(&self, username: &str, addr: IpAddr) {
        let now = Instant::now();
        let mut map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        if map.len() > MAX_TRACKED {
            map.retain(|_, v| v.last().is_some_and(|t| now - *t < FAILURE_WINDOW));
        }
        for (key, max) in Self::keys(username, addr) {
            let v = map.entry(key).or_default();
            v.retain(|t| now - *t < FAILURE_WINDOW);
            v.push(now);
            if v.len() > max {
                v.remove(0);
            }
        }
    }

    /// Forgets a user's failures after a successful login.
    pub fn succeed(&self, username: &str) {
        let mut map = self.failures.lock().unwrap_or_else(|p| p.into_inner());
        map.remove(&format!("u:{}", username.to_lowercase()));
    }
}

/// Login request body.
#[derive(Debug, Deserialize)]
pub struct LoginRequest {
    /// User name.
    pub username: String,
    /// Password.
    pub password: String,
}

/// What login and `me` return.
#[derive(Debug, Serialize)]
pub struct Me {
    /// The account.
    pub user: User,
    /// Send this as `X-CSRF-Token` on state-changing requests.
    pub csrf_token: String,
}

/// A valid argon2id hash of a random password, verified against when the user does not
/// exist so that both paths cost the same.
fn dummy_hash() -> &'static str {
    static DUMMY: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    DUMMY.get_or_init(|| {
        hash_password(&random_hex(16).unwrap_or_else(|_| "fallback-dummy".into()))
            .unwrap_or_default()
    })
}

/// `POST /api/v1/auth/login`.
pub async fn login(
    State(state): State<AppState>,
    ConnectInfo(addr): ConnectInfo<SocketAddr>,
    Json(req): Json<LoginRequest>,
) -> Result<Response> {
    let ip = addr.ip();
    if let Some(wait) = state.login_limiter.blocked(&req.username, ip) {
        return Err(Error::TooManyRequests(wait));
    }
    let user = state.db.user_by_username(&req.username).await?;
    let password = req.password.clone();
    let phc = user
        .as_ref()
        .map(|u| u.password_hash.clone())
        .unwrap_or_else(|| dummy_hash().to_owned());
    let ok = tokio::task::spawn_blocking(move || verify_password(&password, &phc))
        .await
        .map_err(|e| Error::Internal(e.to_string()))?;
    let user = match (ok, user) {
        (true, Some(u)) => u,
        _ => {
            state.login_limiter.fail(&req.username, ip);
            tracing::info!(username = %req.username, %ip, "login failed");
            return Err(Error::BadCredentials);
        }
    };
    state.login_limiter.succeed(&req.username);
    let token = random_hex(32)?;
    let csrf_token = random_hex(32)?;
    let ttl = state.config.session_ttl;
    state
        .db
        .create_web_session(
            &token_hash(&token),
            user.id,
            &csrf_token,
            now_ms() + ttl.as_millis() as i64,
        )
        .await?;
    tracing::info!(username = %user.username, "login");
    let cookie = session_cookie(&state.config, &token, ttl.as_secs());
    let mut resp = Json(Me { user, csrf_token }).into_response();
    let v = HeaderValue::from_str(&cookie).map_err(|e| Error::Internal(e.to_string()))?;
    resp.headers_mut().insert(header::SET_COOKIE, v);
    Ok(resp)
}

/// `Set-Cookie` value of the session cookie; logout clears it with the same attributes
/// (an empty value and `Max-Age=0`), `Secure` included when the server is reached over HTTPS.
fn session_cookie(config: &crate::Config, value: &str, max_age_s: u64) -> String {
    let secure = if config.secure_cookies() {
        "; Secure"
    } else {
        ""
    };
    format!("{COOKIE_NAME}={value}; HttpOnly; SameSite=Strict; Path=/; Max-Age={max_age_s}{secure}")
}

/// `POST /api/v1/auth/logout` (needs the CSRF header).
pub async fn logout(State(state): State<AppState>, me: CurrentUser) -> Result<Response> {
    state.db.delete_web_session(&me.token_hash).await?;
    let mut resp = Json(serde_json::json!({"logged_out": true})).into_response();
    let v = HeaderValue::from_str(&session_cookie(&state.config, "", 0))
        .map_err(|e| Error::Internal(e.to_string()))?;
    resp.headers_mut().insert(header::SET_COOKIE, v);
    Ok(resp)
}

/// `GET /api/v1/auth/me`.
pub async fn me(me: CurrentUser) -> Json<Me> {
    Json(Me {
        user: me.user,
        csrf_token: me.csrf_token,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn password_hash_is_argon2id_and_verifies() {
        let h = hash_password("correct horse battery").unwrap();
        assert!(h.starts_with("$argon2id$"), "{h}");
        assert!(verify_password("correct horse battery", &h));
        assert!(!verify_password("correct horse batterz", &h));
        assert!(!verify_password("x", "not a hash"));
    }

    #[test]
    fn hex_and_sha256_known_vector() {
        assert_eq!(hex(&[0, 15, 255]), "000fff");
        // SHA-256("abc"), FIPS 180-2 appendix B.1.
        assert_eq!(
            token_hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn cookie_parsing() {
        let mut h = HeaderMap::new();
        h.insert(
            header::COOKIE,
            HeaderValue::from_static("a=1; telearm_session=abc; b=2"),
        );
        assert_eq!(cookie(&h, COOKIE_NAME).as_deref(), Some("abc"));
        assert_eq!(cookie(&h, "c"), None);
    }

    #[test]
    fn limiter_blocks_after_limit_per_user() {
        let l = LoginLimiter::default();
        let ip: IpAddr = [127, 0, 0, 1].into();
        for _ in 0..MAX_FAILURES_PER_USER - 1 {
            l.fail("Alice", ip);
        }
        assert_eq!(l.blocked("alice", ip), None);
        l.fail("alice", ip);
        assert!(l.blocked("ALICE", ip).is_some());
        assert_eq!(l.blocked("bob", ip), None);
        l.succeed("alice");
        assert_eq!(l.blocked("alice", ip), None);
    }
}
