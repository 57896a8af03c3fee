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

use std::net::{IpAddr, SocketAddr};
use std::time::Duration;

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
use crate::store::{Db, Device, Role, User, now_ms};

/// The token of `Authorization: Bearer <token>`, if the header has that form.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    headers
        .get(header::AUTHORIZATION)?
        .to_str()
        .ok()?
        .strip_prefix("Bearer ")
        .map(str::trim)
}

/// The paired, unrevoked device of `Authorization: Bearer <device token>`, else 401
/// (the agents' WebSocket and their device routes).
pub async fn bearer_device(state: &AppState, headers: &HeaderMap) -> Result<Device> {
    let token = bearer(headers).ok_or(Error::DeviceUnauthorized)?;
    state
        .db
        .device_by_token_hash(&token_hash(token))
        .await?
        .ok_or(Error::DeviceUnauthorized)
}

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

/// Sliding-window limit of failed logins, counted in the database (`login_failures`) so
/// that every instance of a clinic sees the same count: a guesser who is spread over
/// several instances by the load balancer is stopped as soon as on one.
#[derive(Debug, Default)]
pub struct LoginLimiter;

/// Failed logins allowed per user name per window.
pub const MAX_FAILURES_PER_USER: usize = 5;
/// Failed logins allowed per client address per window.
pub const MAX_FAILURES_PER_ADDR: usize = 20;
/// Window length.
pub const FAILURE_WINDOW: Duration = Duration::from_secs(15 * 60);

fn window_ms() -> i64 {
    FAILURE_WINDOW.as_millis() as i64
}

impl LoginLimiter {
    fn user_key(username: &str) -> String {
        format!("u:{}", username.to_lowercase())
    }

    fn keys(username: &str, addr: IpAddr) -> [(String, usize); 2] {
        [
            (Self::user_key(username), MAX_FAILURES_PER_USER),
            (format!("a:{addr}"), MAX_FAILURES_PER_ADDR),
        ]
    }

    /// Seconds to wait if blocked: the `max`-th most recent failure of a key leaves the
    /// window then.
    pub async fn blocked(
        &self,
        db: &Db,
        username: &str,
        addr: IpAddr,
    ) -> crate::store::Result<Option<u64>> {
        let now = now_ms();
        let mut wait = None;
        for (key, max) in Self::keys(username, addr) {
            let recent = db.login_failures(&key, now - window_ms(), max).await?;
            if recent.len() >= max
                && let Some(oldest) = recent.iter().min()
            {
                let s = ((window_ms() - (now - oldest)).max(0) as u64)
                    .div_ceil(1000)
                    .max(1);
                wait = Some(wait.map_or(s, |w: u64| w.max(s)));
            }
        }
        Ok(wait)
    }

    /// Records a failure (and forgets those older than the window).
    pub async fn fail(&self, db: &Db, username: &str, addr: IpAddr) -> crate::store::Result<()> {
        let keys = Self::keys(username, addr);
        let now = now_ms();
        db.record_login_failure(&[&keys[0].0, &keys[1].0], now, now - window_ms())
            .await
    }

    /// Forgets a user's failures after a successful login.
    pub async fn succeed(&self, db: &Db, username: &str) -> crate::store::Result<()> {
        db.clear_login_failures(&Self::user_key(username)).await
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
    if let Some(wait) = state
        .login_limiter
        .blocked(&state.db, &req.username, ip)
        .await?
    {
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
            state
                .login_limiter
                .fail(&state.db, &req.username, ip)
                .await?;
            tracing::info!(username = %req.username, %ip, "login failed");
            return Err(Error::BadCredentials);
        }
    };
    state
        .login_limiter
        .succeed(&state.db, &req.username)
        .await?;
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

    #[tokio::test]
    async fn limiter_blocks_after_limit_per_user() {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open(dir.path().join("l.db")).await.unwrap();
        let l = LoginLimiter;
        let ip: IpAddr = [127, 0, 0, 1].into();
        for _ in 0..MAX_FAILURES_PER_USER - 1 {
            l.fail(&db, "Alice", ip).await.unwrap();
        }
        assert_eq!(l.blocked(&db, "alice", ip).await.unwrap(), None);
        l.fail(&db, "alice", ip).await.unwrap();
        let wait = l.blocked(&db, "ALICE", ip).await.unwrap();
        // The window is 15 minutes and the failures are a moment old.
        assert!(wait.is_some_and(|w| (890..=900).contains(&w)), "{wait:?}");
        assert_eq!(l.blocked(&db, "bob", ip).await.unwrap(), None);
        l.succeed(&db, "alice").await.unwrap();
        assert_eq!(l.blocked(&db, "alice", ip).await.unwrap(), None);
        // The address still counts its failures: 20 in all block every name from it.
        for k in 0..MAX_FAILURES_PER_ADDR - MAX_FAILURES_PER_USER {
            l.fail(&db, &format!("user{k}"), ip).await.unwrap();
        }
        assert!(l.blocked(&db, "carol", ip).await.unwrap().is_some());
        let other: IpAddr = [127, 0, 0, 2].into();
        assert_eq!(l.blocked(&db, "carol", other).await.unwrap(), None);
    }
}
