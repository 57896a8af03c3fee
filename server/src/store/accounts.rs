//! Accounts: physicians and administrators, their login sessions, the failed-login
//! record the rate limit reads (migrations/0006, auth::LoginLimiter), and the audit log.

use super::*;

/// User roles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Sees own patients.
    Physician,
    /// Manages users, reads the audit log.
    Admin,
}

impl Role {
    /// Stored name.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Physician => "physician",
            Role::Admin => "admin",
        }
    }
    fn parse(s: &str) -> Result<Role> {
        match s {
            "physician" => Ok(Role::Physician),
            "admin" => Ok(Role::Admin),
            _ => Err(StoreError::Corrupt("users.role")),
        }
    }
}

/// A user account.
#[derive(Debug, Clone, Serialize)]
pub struct User {
    /// Id.
    pub id: Uuid,
    /// Login name.
    pub username: String,
    /// Shown name.
    pub display_name: String,
    /// Role.
    pub role: Role,
    /// Argon2id PHC string (never serialised to clients).
    #[serde(skip)]
    pub password_hash: String,
    /// Creation time.
    pub created_at_ms: i64,
}

fn user_from_row(r: &AnyRow) -> Result<User> {
    Ok(User {
        id: parse_uuid(r.try_get("id")?, "users.id")?,
        username: r.try_get("username")?,
        display_name: r.try_get("display_name")?,
        role: Role::parse(r.try_get("role")?)?,
        password_hash: r.try_get("password_hash")?,
        created_at_ms: r.try_get("created_at_ms")?,
    })
}

/// An audit log entry.
#[derive(Debug, Clone, Serialize)]
pub struct AuditEntry {
    /// Sequence.
    pub id: i64,
    /// When.
    pub at_ms: i64,
    /// Who.
    pub user_id: String,
    /// User name at read time (None if the user was deleted).
    pub username: Option<String>,
    /// What ("view_patient", "export_session_csv", ...).
    pub action: String,
    /// Whose data.
    pub patient_id: Option<String>,
    /// Which session.
    pub session_id: Option<String>,
    /// Extra detail.
    pub detail: String,
}

impl Db {
    // ----- users -----

    /// Creates a user; `Conflict` if the name is taken.
    pub async fn create_user(
        &self,
        username: &str,
        display_name: &str,
        role: Role,
        password_hash: &str,
    ) -> Result<Uuid> {
        let id = Uuid::new_v4();
        let res = sqlx::query(
            "INSERT INTO users (id, username, display_name, role, password_hash, created_at_ms)
             VALUES ($1, $2, $3, $4, $5, $6) ON CONFLICT (username) DO NOTHING",
        )
        .bind(id.to_string())
        .bind(username)
        .bind(display_name)
        .bind(role.as_str())
        .bind(password_hash)
        .bind(now_ms())
        .execute(&self.write)
        .await?;
        if res.rows_affected() == 0 {
            return Err(StoreError::Conflict("user name"));
        }
        Ok(id)
    }

    /// Looks a user up by login name.
    pub async fn user_by_username(&self, username: &str) -> Result<Option<User>> {
        let row = sqlx::query("SELECT * FROM users WHERE username = $1")
            .bind(username)
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(user_from_row).transpose()
    }

    /// All users by name.
    pub async fn list_users(&self) -> Result<Vec<User>> {
        let rows = sqlx::query("SELECT * FROM users ORDER BY username")
            .fetch_all(&self.read)
            .await?;
        rows.iter().map(user_from_row).collect()
    }

    /// Replaces a password hash and ends all the user's login sessions. False if no such user.
    pub async fn set_password_hash(&self, username: &str, hash: &str) -> Result<bool> {
        let mut tx = self.write.begin().await?;
        let res = sqlx::query("UPDATE users SET password_hash = $1 WHERE username = $2")
            .bind(hash)
            .bind(username)
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "DELETE FROM web_sessions WHERE user_id IN (SELECT id FROM users WHERE username = $1)",
        )
        .bind(username)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(res.rows_affected() == 1)
    }

    // ----- login sessions -----

    /// Stores a login session.
    pub async fn create_web_session(
        &self,
        token_hash: &str,
        user_id: Uuid,
        csrf_token: &str,
        expires_at_ms: i64,
    ) -> Result<()> {
        let now = now_ms();
        sqlx::query("DELETE FROM web_sessions WHERE expires_at_ms < $1")
            .bind(now)
            .execute(&self.write)
            .await?;
        sqlx::query(
            "INSERT INTO web_sessions (token_hash, user_id, csrf_token, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(token_hash)
        .bind(user_id.to_string())
        .bind(csrf_token)
        .bind(now)
        .bind(expires_at_ms)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// The user and CSRF token of an unexpired login session.
    pub async fn web_session(&self, token_hash: &str) -> Result<Option<(User, String)>> {
        let row = sqlx::query(
            "SELECT u.*, s.csrf_token FROM web_sessions s JOIN users u ON u.id = s.user_id
             WHERE s.token_hash = $1 AND s.expires_at_ms > $2",
        )
        .bind(token_hash)
        .bind(now_ms())
        .fetch_optional(&self.read)
        .await?;
        match row {
            None => Ok(None),
            Some(r) => Ok(Some((user_from_row(&r)?, r.try_get("csrf_token")?))),
        }
    }

    /// Ends a login session.
    pub async fn delete_web_session(&self, token_hash: &str) -> Result<()> {
        sqlx::query("DELETE FROM web_sessions WHERE token_hash = $1")
            .bind(token_hash)
            .execute(&self.write)
            .await?;
        Ok(())
    }

    // ----- failed logins (migrations/0006, auth::LoginLimiter) -----

    /// Times of the latest `max` failures of `key` after `since_ms`, newest first.
    pub async fn login_failures(&self, key: &str, since_ms: i64, max: usize) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(
            "SELECT at_ms FROM login_failures WHERE key = $1 AND at_ms > $2 ORDER BY at_ms DESC LIMIT $3",
        )
        .bind(key)
        .bind(since_ms)
        .bind(i64::try_from(max).unwrap_or(i64::MAX))
        .fetch_all(&self.read)
        .await?)
    }

    /// Records a failure of each of `keys` at `at_ms` and forgets every failure at or
    /// before `forget_until_ms` (they are outside every window).
    pub async fn record_login_failure(
        &self,
        keys: &[&str],
        at_ms: i64,
        forget_until_ms: i64,
    ) -> Result<()> {
        let mut tx = self.write.begin().await?;
        sqlx::query("DELETE FROM login_failures WHERE at_ms <= $1")
            .bind(forget_until_ms)
            .execute(&mut *tx)
            .await?;
        for key in keys {
            sqlx::query("INSERT INTO login_failures (key, at_ms) VALUES ($1, $2)")
                .bind(*key)
                .bind(at_ms)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Forgets the failures of `key`.
    pub async fn clear_login_failures(&self, key: &str) -> Result<()> {
        sqlx::query("DELETE FROM login_failures WHERE key = $1")
            .bind(key)
            .execute(&self.write)
            .await?;
        Ok(())
    }

    // ----- audit -----

    /// Appends to the audit log.
    pub async fn audit(
        &self,
        user: Uuid,
        action: &str,
        patient: Option<Uuid>,
        session: Option<Uuid>,
        detail: &str,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO audit_log (at_ms, user_id, action, patient_id, session_id, detail) VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(now_ms())
        .bind(user.to_string())
        .bind(action)
        .bind(patient.map(|p| p.to_string()))
        .bind(session.map(|s| s.to_string()))
        .bind(detail)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// Latest audit entries, newest first.
    pub async fn audit_log(&self, limit: i64) -> Result<Vec<AuditEntry>> {
        let rows = sqlx::query(
            "SELECT a.*, u.username FROM audit_log a LEFT JOIN users u ON u.id = a.user_id
             ORDER BY a.id DESC LIMIT $1",
        )
        .bind(limit)
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| {
                Ok(AuditEntry {
                    id: r.try_get("id")?,
                    at_ms: r.try_get("at_ms")?,
                    user_id: r.try_get("user_id")?,
                    username: r.try_get("username")?,
                    action: r.try_get("action")?,
                    patient_id: r.try_get("patient_id")?,
                    session_id: r.try_get("session_id")?,
                    detail: r.try_get("detail")?,
                })
            })
            .collect()
    }
}
