//! Admin routes (audit log, users) and the functions behind the admin subcommands.

use crate::error::Json;
use axum::extract::{Query, State};
use serde::Deserialize;

use crate::AppState;
use crate::auth::{CurrentUser, MIN_PASSWORD_LEN, hash_password};
use crate::error::Result;
use crate::store::{AuditEntry, Db, Role, StoreError, User};

/// Query of `GET /api/v1/admin/audit`.
#[derive(Debug, Deserialize)]
pub struct AuditQuery {
    /// Most entries (default 200, at most 10000).
    pub limit: Option<i64>,
}

/// `GET /api/v1/admin/audit` (admins only), newest first.
pub async fn audit_log(
    State(state): State<AppState>,
    me: CurrentUser,
    Query(q): Query<AuditQuery>,
) -> Result<Json<Vec<AuditEntry>>> {
    me.require_admin()?;
    let limit = q.limit.unwrap_or(200).clamp(1, 10_000);
    Ok(Json(state.db.audit_log(limit).await?))
}

/// `GET /api/v1/admin/users` (admins only).
pub async fn list_users(State(state): State<AppState>, me: CurrentUser) -> Result<Json<Vec<User>>> {
    me.require_admin()?;
    Ok(Json(state.db.list_users().await?))
}

/// Why an account operation was refused.
#[derive(Debug, thiserror::Error)]
pub enum AccountError {
    /// Password too short.
    #[error("password must have at least {MIN_PASSWORD_LEN} characters")]
    WeakPassword,
    /// Bad user name.
    #[error("user name must be 1..=64 characters of letters, digits, '.', '_', '-', '@'")]
    BadUsername,
    /// No such user.
    #[error("no user named {0:?}")]
    NoSuchUser(String),
    /// Storage.
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Hashing.
    #[error(transparent)]
    Hash(#[from] anyhow::Error),
}

fn check_username(u: &str) -> Result<(), AccountError> {
    let ok = !u.is_empty()
        && u.len() <= 64
        && u.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-' | '@'));
    if ok {
        Ok(())
    } else {
        Err(AccountError::BadUsername)
    }
}

/// Creates an account (admin CLI, tests, demo).
pub async fn create_account(
    db: &Db,
    username: &str,
    display_name: &str,
    role: Role,
    password: &str,
) -> Result<uuid::Uuid, AccountError> {
    check_username(username)?;
    if password.chars().count() < MIN_PASSWORD_LEN {
        return Err(AccountError::WeakPassword);
    }
    let hash = hash_password(password)?;
    Ok(db.create_user(username, display_name, role, &hash).await?)
}

/// Sets a new password (and logs the user out everywhere).
pub async fn reset_password(db: &Db, username: &str, password: &str) -> Result<(), AccountError> {
    if password.chars().count() < MIN_PASSWORD_LEN {
        return Err(AccountError::WeakPassword);
    }
    let hash = hash_password(password)?;
    if db.set_password_hash(username, &hash).await? {
        Ok(())
    } else {
        Err(AccountError::NoSuchUser(username.to_owned()))
    }
}
