//! The storage layer: every SQL statement of the server lives in this module.
//!
//! Two backends behind the same functions ([`backend`]): a SQLite file (the embedded
//! default: WAL, `synchronous = FULL`, so a commit is on disk before it returns, which is
//! what "acknowledged only after it is durably committed" needs) and PostgreSQL (clinics
//! with several server instances). Two pools: readers, and the writer (on SQLite exactly
//! one connection, so that writers queue in the pool instead of failing with SQLITE_BUSY).
//! The SQL is written once, in the dialect both read.
//!
//! Ingestion's statements are in [`writer`]: one task that groups the batches of all
//! connections into one transaction ("group commit") through a staging table.
//!
//! Size: over 800 lines, one section per table group; issue 17's layering (http -> domain
//! -> storage) is where it splits, per resource, as store/exercise.rs already is.

use std::path::Path;
use std::str::FromStr;

use serde::Serialize;
use sqlx::any::AnyRow;
use sqlx::{AnyPool, Row};
use telearm_wire::{Joint, Sample, Side};
use uuid::Uuid;

use crate::chunk;

pub mod backend;
pub mod copy;
mod exercise;
mod field;
pub mod writer;
pub use backend::{Backend, Location};
pub use exercise::{ClinicalContext, MarkOutcome, Note, PlanItem, QuickDashRow, SetRow, SetSource};

/// Storage failures.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Database error.
    #[error("database error: {0}")]
    Db(#[from] sqlx::Error),
    /// Migration failed (the database is from a newer or modified version).
    #[error("database migration failed: {0}; is this database from a newer telearm-server?")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    /// A stored chunk does not decode.
    #[error(transparent)]
    Chunk(#[from] chunk::ChunkError),
    /// A stored value is not what the schema says.
    #[error("corrupt stored value in {0}")]
    Corrupt(&'static str),
    /// Unique constraint (e.g. user name taken).
    #[error("{0} already exists")]
    Conflict(&'static str),
    /// The ingest writer has stopped (server shutting down).
    #[error("ingest writer stopped")]
    WriterStopped,
    /// The disk or the configured size limit (`--max-db-mib`) is full (SQLITE_FULL).
    #[error("the database storage is full; free disk space or raise --max-db-mib")]
    Full,
    /// Asked of a backend that does not do it.
    #[error("not with this database: {0}")]
    Unsupported(&'static str),
}

impl StoreError {
    /// Whether the backend refused the write for lack of space: the disk, SQLite's
    /// `max_page_count` or PostgreSQL's `disk_full` ([`Backend::is_storage_full`]).
    pub fn is_storage_full(&self) -> bool {
        match self {
            StoreError::Full => true,
            StoreError::Db(e) => {
                Backend::Sqlite.is_storage_full(e) || Backend::Postgres.is_storage_full(e)
            }
            _ => false,
        }
    }
}

pub(crate) type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Current wall-clock time in Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_millis() as i64)
        .unwrap_or(0)
}

fn parse_uuid(s: &str, what: &'static str) -> Result<Uuid> {
    Uuid::parse_str(s).map_err(|_| StoreError::Corrupt(what))
}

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

/// A patient.
#[derive(Debug, Clone, Serialize)]
pub struct Patient {
    /// Id.
    pub id: Uuid,
    /// Name shown to physicians.
    pub display_name: String,
    /// Optional year of birth.
    pub birth_year: Option<i64>,
    /// Free text.
    pub notes: String,
    /// Creation time.
    pub created_at_ms: i64,
    /// Diagnosis, affected and dominant side, language.
    #[serde(flatten)]
    pub clinical: ClinicalContext,
}

fn patient_from_row(r: &AnyRow) -> Result<Patient> {
    let side = |col: &'static str| -> Result<Option<Side>> {
        let v: Option<String> = r.try_get(col)?;
        v.map(|v| Side::from_str(&v).map_err(|_| StoreError::Corrupt(col)))
            .transpose()
    };
    let language: String = r.try_get("language")?;
    Ok(Patient {
        id: parse_uuid(r.try_get("id")?, "patients.id")?,
        display_name: r.try_get("display_name")?,
        birth_year: r.try_get("birth_year")?,
        notes: r.try_get("notes")?,
        created_at_ms: r.try_get("created_at_ms")?,
        clinical: ClinicalContext {
            diagnosis: r.try_get("diagnosis")?,
            icd10: r.try_get("icd10")?,
            affected_side: side("affected_side")?,
            dominant_side: side("dominant_side")?,
            language: language
                .parse()
                .map_err(|_| StoreError::Corrupt("patients.language"))?,
        },
    })
}

/// A paired device.
#[derive(Debug, Clone, Serialize)]
pub struct Device {
    /// Id.
    pub id: Uuid,
    /// Patient it writes for.
    pub patient_id: Uuid,
    /// Name given at pairing.
    pub name: String,
    /// Pairing time.
    pub created_at_ms: i64,
    /// Revocation time, if revoked.
    pub revoked_at_ms: Option<i64>,
}

fn device_from_row(r: &AnyRow) -> Result<Device> {
    Ok(Device {
        id: parse_uuid(r.try_get("id")?, "devices.id")?,
        patient_id: parse_uuid(r.try_get("patient_id")?, "devices.patient_id")?,
        name: r.try_get("name")?,
        created_at_ms: r.try_get("created_at_ms")?,
        revoked_at_ms: r.try_get("revoked_at_ms")?,
    })
}

/// Target range for one joint in a prescription.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct JointTarget {
    /// Joint.
    pub joint: Joint,
    /// Lower end, degrees.
    pub min_deg: f64,
    /// Upper end, degrees.
    pub max_deg: f64,
}

/// An exercise prescription (the latest one is in force).
#[derive(Debug, Clone, Serialize)]
pub struct Prescription {
    /// Id.
    pub id: Uuid,
    /// Patient.
    pub patient_id: Uuid,
    /// Prescribing physician.
    pub created_by: Uuid,
    /// When it was written (it applies from then on).
    pub created_at_ms: i64,
    /// First day of the plan (YYYY-MM-DD, UTC); None = the day it was written.
    pub start_date: Option<String>,
    /// The plan: exercises in order, with sets, repetitions and goals.
    pub items: Vec<PlanItem>,
    /// Exercise names (the items' exercises in order; what prescriptions before plans held).
    pub exercises: Vec<String>,
    /// Repetitions per set of the first item (what prescriptions before plans held).
    pub target_repetitions: i64,
    /// Sessions per week.
    pub sessions_per_week: i64,
    /// Target range per joint of prescriptions written before plans (empty for plans).
    pub targets: Vec<JointTarget>,
}

/// Session metadata.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRow {
    /// Id (made by the agent).
    pub id: Uuid,
    /// Patient.
    pub patient_id: Uuid,
    /// Device that recorded it.
    pub device_id: Uuid,
    /// Arm.
    pub side: Side,
    /// Exercise.
    pub exercise: String,
    /// Wall-clock start.
    pub started_at_ms: i64,
    /// Wall-clock end (None while live).
    pub ended_at_ms: Option<i64>,
    /// Nominal rate.
    pub sample_rate_hz: f64,
    /// Agent's calibration quality 0..1.
    pub calibration_quality: f64,
    /// The protocol version of the agent that started it (None: stored before schema
    /// version 8 kept it).
    pub agent_protocol: Option<u32>,
    /// Pain before the session (0-10), as the patient rated it.
    pub pain_before: Option<i64>,
    /// Pain after the session (0-10).
    pub pain_after: Option<i64>,
}

impl Prescription {
    /// When the plan version applies from: its start date (00:00 UTC) when that is
    /// earlier than the day it was written (a plan entered after the patient began), else
    /// when it was written.
    pub fn in_force_from_ms(&self) -> i64 {
        self.start_date
            .as_deref()
            .and_then(date_ms)
            .map_or(self.created_at_ms, |d| d.min(self.created_at_ms))
    }
}

/// Unix ms of 00:00 UTC of a `YYYY-MM-DD` date (H. Hinnant's `days_from_civil`).
pub fn date_ms(date: &str) -> Option<i64> {
    let mut it = date.splitn(3, '-');
    let y: i64 = it.next()?.parse().ok()?;
    let m: i64 = it.next()?.parse().ok()?;
    let d: i64 = it.next()?.parse().ok()?;
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return None;
    }
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    Some((era * 146_097 + doe - 719_468) * 86_400_000)
}

impl SessionRow {
    /// Whether the session is still being recorded (no end yet): its numbers are live,
    /// never "latest".
    pub fn is_live(&self) -> bool {
        self.ended_at_ms.is_none()
    }
}

fn session_from_row(r: &AnyRow) -> Result<SessionRow> {
    let side: String = r.try_get("side")?;
    Ok(SessionRow {
        id: parse_uuid(r.try_get("id")?, "sessions.id")?,
        patient_id: parse_uuid(r.try_get("patient_id")?, "sessions.patient_id")?,
        device_id: parse_uuid(r.try_get("device_id")?, "sessions.device_id")?,
        side: Side::from_str(&side).map_err(|_| StoreError::Corrupt("sessions.side"))?,
        exercise: r.try_get("exercise")?,
        started_at_ms: r.try_get("started_at_ms")?,
        ended_at_ms: r.try_get("ended_at_ms")?,
        sample_rate_hz: r.try_get("sample_rate_hz")?,
        calibration_quality: r.try_get("calibration_quality")?,
        agent_protocol: r
            .try_get::<Option<i64>, _>("agent_protocol")?
            .map(|v| u32::try_from(v).map_err(|_| StoreError::Corrupt("sessions.agent_protocol")))
            .transpose()?,
        pain_before: r.try_get("pain_before")?,
        pain_after: r.try_get("pain_after")?,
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

const SESSION_COLS: &str = "id, patient_id, device_id, side, exercise, started_at_ms, ended_at_ms, sample_rate_hz, calibration_quality, agent_protocol, pain_before, pain_after";

/// Handle to the database (cheap to clone).
#[derive(Clone, Debug)]
pub struct Db {
    pub(crate) backend: Backend,
    pub(crate) read: AnyPool,
    pub(crate) write: AnyPool,
    /// SQLite only: one connection for WAL checkpoints.
    checkpointer: Option<AnyPool>,
}

impl Db {
    /// Opens the database (a SQLite file is created if missing; a PostgreSQL database must
    /// exist) and applies the migrations.
    pub async fn open(location: impl Into<Location>) -> Result<Db> {
        Db::open_with_limit(location, None).await
    }

    /// [`Db::open`] with a size limit (SQLite only): SQLite then fails writes with
    /// `SQLITE_FULL` exactly as on a full disk, which is how the fault suite tests "disk
    /// full".
    pub async fn open_with_limit(
        location: impl Into<Location>,
        max_bytes: Option<u64>,
    ) -> Result<Db> {
        let location = location.into();
        let pools = backend::open(&location, max_bytes).await?;
        exercise::carry_forward_prescriptions(&pools.write).await?;
        Ok(Db {
            backend: location.backend(),
            read: pools.read,
            write: pools.write,
            checkpointer: pools.checkpointer,
        })
    }

    /// Which backend this is.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// Begins a write transaction the way the backend wants ([`Backend::begin_write`]).
    pub(crate) async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Any>> {
        Ok(self.write.begin_with(self.backend.begin_write()).await?)
    }

    /// Copies what it can of the WAL back into the database file without waiting for the
    /// writer or readers (`PRAGMA wal_checkpoint(PASSIVE)`); returns the WAL's frames and
    /// the frames now checkpointed. PostgreSQL checkpoints by itself: `(0, 0)`.
    pub async fn checkpoint(&self) -> Result<(i64, i64)> {
        let Some(checkpointer) = &self.checkpointer else {
            return Ok((0, 0));
        };
        let row = sqlx::query("PRAGMA wal_checkpoint(PASSIVE)")
            .fetch_one(checkpointer)
            .await?;
        Ok((row.try_get(1)?, row.try_get(2)?))
    }

    /// Closes both pools (waits for connections to be returned).
    pub async fn close(&self) {
        if let Some(c) = &self.checkpointer {
            c.close().await;
        }
        self.write.close().await;
        self.read.close().await;
    }

    /// Online backup into a new file (`VACUUM INTO`): consistent while the server runs.
    /// SQLite only: a PostgreSQL database is backed up with `pg_dump` (docs/operations.md).
    pub async fn backup(&self, dest: &Path) -> Result<()> {
        if self.backend == Backend::Postgres {
            return Err(StoreError::Unsupported(
                "`backup` copies a SQLite file; back up PostgreSQL with pg_dump",
            ));
        }
        let dest = dest.to_string_lossy().into_owned();
        sqlx::query("VACUUM INTO $1")
            .bind(dest)
            .execute(&self.read)
            .await?;
        Ok(())
    }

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

    // ----- patients -----

    /// Creates a patient cared for by `physician`.
    pub async fn create_patient(
        &self,
        physician: Uuid,
        display_name: &str,
        birth_year: Option<i64>,
        notes: &str,
    ) -> Result<Patient> {
        let p = Patient {
            id: Uuid::new_v4(),
            display_name: display_name.to_owned(),
            birth_year,
            notes: notes.to_owned(),
            created_at_ms: now_ms(),
            clinical: ClinicalContext::default(),
        };
        let mut tx = self.write.begin().await?;
        sqlx::query(
            "INSERT INTO patients (id, display_name, birth_year, notes, created_at_ms) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(p.id.to_string())
        .bind(&p.display_name)
        .bind(p.birth_year)
        .bind(&p.notes)
        .bind(p.created_at_ms)
        .execute(&mut *tx)
        .await?;
        sqlx::query("INSERT INTO care_team (patient_id, user_id) VALUES ($1, $2)")
            .bind(p.id.to_string())
            .bind(physician.to_string())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(p)
    }

    /// Patients in the care of `user`.
    pub async fn patients_of(&self, user: Uuid) -> Result<Vec<Patient>> {
        let rows = sqlx::query(
            "SELECT p.* FROM patients p JOIN care_team c ON c.patient_id = p.id
             WHERE c.user_id = $1 ORDER BY p.display_name",
        )
        .bind(user.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(patient_from_row).collect()
    }

    /// The patient if `user` cares for them (the authorisation check for patient data).
    pub async fn patient_of(&self, user: Uuid, patient: Uuid) -> Result<Option<Patient>> {
        let row = sqlx::query(
            "SELECT p.* FROM patients p JOIN care_team c ON c.patient_id = p.id
             WHERE c.user_id = $1 AND p.id = $2",
        )
        .bind(user.to_string())
        .bind(patient.to_string())
        .fetch_optional(&self.read)
        .await?;
        row.as_ref().map(patient_from_row).transpose()
    }

    /// Adds a physician to a patient's care team (idempotent).
    pub async fn add_to_care_team(&self, patient: Uuid, user: Uuid) -> Result<()> {
        sqlx::query(
            "INSERT INTO care_team (patient_id, user_id) VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(patient.to_string())
        .bind(user.to_string())
        .execute(&self.write)
        .await?;
        Ok(())
    }

    // ----- pairing and devices -----

    /// Stores a pairing code hash.
    pub async fn create_pairing_code(
        &self,
        code_hash: &str,
        patient: Uuid,
        created_by: Uuid,
        expires_at_ms: i64,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO pairing_codes (code_hash, patient_id, created_by, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(code_hash)
        .bind(patient.to_string())
        .bind(created_by.to_string())
        .bind(now_ms())
        .bind(expires_at_ms)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// Redeems an unused, unexpired code and creates the device, atomically. None if the
    /// code is unknown, used or expired.
    pub async fn redeem_pairing_code(
        &self,
        code_hash: &str,
        device_name: &str,
        token_hash: &str,
    ) -> Result<Option<Device>> {
        let now = now_ms();
        let mut tx = self.write.begin().await?;
        let row = sqlx::query(
            "UPDATE pairing_codes SET used_at_ms = $1
             WHERE code_hash = $2 AND used_at_ms IS NULL AND expires_at_ms > $3
             RETURNING patient_id",
        )
        .bind(now)
        .bind(code_hash)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let patient_id = parse_uuid(row.try_get("patient_id")?, "pairing_codes.patient_id")?;
        let dev = Device {
            id: Uuid::new_v4(),
            patient_id,
            name: device_name.to_owned(),
            created_at_ms: now,
            revoked_at_ms: None,
        };
        sqlx::query(
            "INSERT INTO devices (id, patient_id, name, token_hash, created_at_ms) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(dev.id.to_string())
        .bind(patient_id.to_string())
        .bind(device_name)
        .bind(token_hash)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some(dev))
    }

    /// The unrevoked device holding this token.
    pub async fn device_by_token_hash(&self, token_hash: &str) -> Result<Option<Device>> {
        let row =
            sqlx::query("SELECT * FROM devices WHERE token_hash = $1 AND revoked_at_ms IS NULL")
                .bind(token_hash)
                .fetch_optional(&self.read)
                .await?;
        row.as_ref().map(device_from_row).transpose()
    }

    /// Devices of a patient.
    pub async fn devices_of(&self, patient: Uuid) -> Result<Vec<Device>> {
        let rows =
            sqlx::query("SELECT * FROM devices WHERE patient_id = $1 ORDER BY created_at_ms")
                .bind(patient.to_string())
                .fetch_all(&self.read)
                .await?;
        rows.iter().map(device_from_row).collect()
    }

    /// Revokes a device of this patient. False if no such device.
    pub async fn revoke_device(&self, patient: Uuid, device: Uuid) -> Result<bool> {
        let res = sqlx::query(
            "UPDATE devices SET revoked_at_ms = $1 WHERE id = $2 AND patient_id = $3 AND revoked_at_ms IS NULL",
        )
        .bind(now_ms())
        .bind(device.to_string())
        .bind(patient.to_string())
        .execute(&self.write)
        .await?;
        Ok(res.rows_affected() == 1)
    }

    // ----- prescriptions -----

    /// Stores a new prescription (it replaces the previous one from now on).
    pub async fn create_prescription(&self, p: &Prescription) -> Result<()> {
        let exercises =
            serde_json::to_string(&p.exercises).map_err(|_| StoreError::Corrupt("exercises"))?;
        let mut tx = self.write.begin().await?;
        sqlx::query(
            "INSERT INTO prescriptions (id, patient_id, created_by, created_at_ms, exercises, target_repetitions, sessions_per_week, start_date)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(p.id.to_string())
        .bind(p.patient_id.to_string())
        .bind(p.created_by.to_string())
        .bind(p.created_at_ms)
        .bind(exercises)
        .bind(p.target_repetitions)
        .bind(p.sessions_per_week)
        .bind(&p.start_date)
        .execute(&mut *tx)
        .await?;
        exercise::insert_items(&mut tx, p.id, &p.items).await?;
        for t in &p.targets {
            sqlx::query(
                "INSERT INTO prescription_targets (prescription_id, joint, min_deg, max_deg) VALUES ($1, $2, $3, $4)",
            )
            .bind(p.id.to_string())
            .bind(t.joint.name())
            .bind(t.min_deg)
            .bind(t.max_deg)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// All prescriptions of a patient, oldest first.
    pub async fn prescriptions_of(&self, patient: Uuid) -> Result<Vec<Prescription>> {
        let rows = sqlx::query(
            "SELECT * FROM prescriptions WHERE patient_id = $1 ORDER BY created_at_ms, id",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in &rows {
            let id: String = r.try_get("id")?;
            let exercises: String = r.try_get("exercises")?;
            let targets = sqlx::query(
                "SELECT joint, min_deg, max_deg FROM prescription_targets WHERE prescription_id = $1 ORDER BY joint",
            )
            .bind(&id)
            .fetch_all(&self.read)
            .await?
            .iter()
            .map(|t| {
                let joint: String = t.try_get("joint")?;
                Ok(JointTarget {
                    joint: joint
                        .parse()
                        .map_err(|_| StoreError::Corrupt("prescription_targets.joint"))?,
                    min_deg: t.try_get("min_deg")?,
                    max_deg: t.try_get("max_deg")?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
            out.push(Prescription {
                id: parse_uuid(&id, "prescriptions.id")?,
                patient_id: patient,
                created_by: parse_uuid(r.try_get("created_by")?, "prescriptions.created_by")?,
                created_at_ms: r.try_get("created_at_ms")?,
                exercises: serde_json::from_str(&exercises)
                    .map_err(|_| StoreError::Corrupt("prescriptions.exercises"))?,
                target_repetitions: r.try_get("target_repetitions")?,
                sessions_per_week: r.try_get("sessions_per_week")?,
                start_date: r.try_get("start_date")?,
                items: self.items_of(&id).await?,
                targets,
            });
        }
        Ok(out)
    }

    // ----- sessions and streams -----

    /// Sessions of a patient, oldest first.
    pub async fn sessions_of(&self, patient: Uuid) -> Result<Vec<SessionRow>> {
        let sql = format!(
            "SELECT {SESSION_COLS} FROM sessions WHERE patient_id = $1 ORDER BY started_at_ms, id"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(patient.to_string())
            .fetch_all(&self.read)
            .await?;
        rows.iter().map(session_from_row).collect()
    }

    /// The session if `user` cares for its patient.
    pub async fn session_of(&self, user: Uuid, session: Uuid) -> Result<Option<SessionRow>> {
        let sql = format!(
            "SELECT {SESSION_COLS} FROM sessions s WHERE s.id = $1 AND EXISTS
             (SELECT 1 FROM care_team c WHERE c.patient_id = s.patient_id AND c.user_id = $2)"
        );
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(session.to_string())
            .bind(user.to_string())
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(session_from_row).transpose()
    }

    /// A session by id (no authorisation; internal use).
    pub async fn session(&self, session: Uuid) -> Result<Option<SessionRow>> {
        let sql = format!("SELECT {SESSION_COLS} FROM sessions WHERE id = $1");
        let row = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(session.to_string())
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(session_from_row).transpose()
    }

    /// The whole stream of a session in time order.
    pub async fn samples(&self, session: Uuid) -> Result<Vec<Sample>> {
        let sid = session.to_string();
        // One read transaction: a compaction moving rows from a staging table into
        // `session_chunks` between the queries would otherwise hide or double them.
        let mut tx = self.read.begin().await?;
        let chunks = sqlx::query(
            "SELECT seq_first, data, n_samples FROM session_chunks WHERE session_id = $1 ORDER BY seq_first",
        )
        .bind(&sid)
        .fetch_all(&mut *tx)
        .await?;
        // Batches of the last second or two, not yet compacted (scans of small tables).
        let mut rows = chunks;
        for table in writer::STAGE {
            // The table name is a constant.
            let sql = format!(
                "SELECT seq AS seq_first, data, n_samples FROM {table} WHERE session_id = $1"
            );
            rows.extend(
                sqlx::query(sqlx::AssertSqlSafe(sql))
                    .bind(&sid)
                    .fetch_all(&mut *tx)
                    .await?,
            );
        }
        tx.commit().await?;
        // The chunks' sequence ranges are disjoint: order by the first.
        let mut keyed = Vec::with_capacity(rows.len());
        for r in rows {
            keyed.push((r.try_get::<i64, _>("seq_first")?, r));
        }
        keyed.sort_by_key(|(seq, _)| *seq);
        let total: i64 = keyed
            .iter()
            .map(|(_, r)| r.try_get::<i64, _>("n_samples").unwrap_or(0))
            .sum();
        let mut out = Vec::with_capacity(usize::try_from(total).unwrap_or(0));
        for (_, r) in &keyed {
            let data: &[u8] = r.try_get("data")?;
            out.extend(chunk::decode(data)?);
        }
        Ok(out)
    }

    /// Ended sessions whose batch chunks are not merged yet (oldest first).
    pub async fn unmerged_sessions(&self) -> Result<Vec<Uuid>> {
        let rows = sqlx::query(
            "SELECT id FROM sessions WHERE ended_at_ms IS NOT NULL AND chunks_merged_at_ms IS NULL
             ORDER BY ended_at_ms",
        )
        .fetch_all(&self.read)
        .await?;
        rows.iter()
            .map(|r| parse_uuid(&r.try_get::<String, _>("id")?, "sessions.id"))
            .collect()
    }

    /// Cached results JSON of a session.
    pub async fn session_result(&self, session: Uuid) -> Result<Option<String>> {
        let row = sqlx::query("SELECT result_json FROM session_results WHERE session_id = $1")
            .bind(session.to_string())
            .fetch_optional(&self.read)
            .await?;
        Ok(row.map(|r| r.try_get("result_json")).transpose()?)
    }

    /// Stores (replaces) a session's results JSON.
    pub async fn put_session_result(&self, session: Uuid, json: &str) -> Result<()> {
        sqlx::query(
            "INSERT INTO session_results (session_id, computed_at_ms, result_json) VALUES ($1, $2, $3)
             ON CONFLICT (session_id) DO UPDATE SET computed_at_ms = excluded.computed_at_ms, result_json = excluded.result_json",
        )
        .bind(session.to_string())
        .bind(now_ms())
        .bind(json)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// Bytes the database uses (SQLite: page_count * page_size; PostgreSQL:
    /// `pg_database_size`), for the load benchmark.
    pub async fn size_bytes(&self) -> Result<i64> {
        if self.backend == Backend::Postgres {
            return Ok(
                sqlx::query_scalar("SELECT pg_database_size(current_database())")
                    .fetch_one(&self.read)
                    .await?,
            );
        }
        let pages: i64 = sqlx::query_scalar("PRAGMA page_count")
            .fetch_one(&self.read)
            .await?;
        let size: i64 = sqlx::query_scalar("PRAGMA page_size")
            .fetch_one(&self.read)
            .await?;
        Ok(pages * size)
    }

    /// Bytes of chunk payload of one session (for the benchmark's bytes/sample).
    pub async fn chunk_bytes(&self, session: Uuid) -> Result<i64> {
        let n: Option<i64> =
            sqlx::query_scalar("SELECT (SELECT COALESCE(SUM(LENGTH(data)), 0) FROM session_chunks WHERE session_id = $1)
                + (SELECT COALESCE(SUM(LENGTH(data)), 0) FROM live_batches_a WHERE session_id = $2)
                + (SELECT COALESCE(SUM(LENGTH(data)), 0) FROM live_batches_b WHERE session_id = $3)")
                .bind(session.to_string())
                .bind(session.to_string())
                .bind(session.to_string())
                .fetch_one(&self.read)
                .await?;
        Ok(n.unwrap_or(0))
    }

    /// Gives back the space of deleted rows now (PostgreSQL: `VACUUM FULL`, which rewrites
    /// every table; its autovacuum otherwise marks that space for reuse in time). SQLite's
    /// free pages are reused as they are and [`Db::used_bytes`] leaves them out: nothing to
    /// do. For measurements (the load benchmark), not for a serving clinic.
    pub async fn reclaim_space(&self) -> Result<()> {
        if self.backend == Backend::Postgres {
            sqlx::query("VACUUM FULL").execute(&self.write).await?;
        }
        Ok(())
    }

    /// Bytes in use (SQLite: file size minus free pages; PostgreSQL: the database's size,
    /// which counts the space its autovacuum will reuse; see [`Db::reclaim_space`]).
    pub async fn used_bytes(&self) -> Result<i64> {
        if self.backend == Backend::Postgres {
            return self.size_bytes().await;
        }
        let free: i64 = sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(&self.read)
            .await?;
        let size: i64 = sqlx::query_scalar("PRAGMA page_size")
            .fetch_one(&self.read)
            .await?;
        Ok(self.size_bytes().await? - free * size)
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

// ----- patient view links (server/src/patient_view.rs, migrations/0002) -----

/// A patient-view link (its token is never stored, only the token's SHA-256).
#[derive(Debug, Clone, Serialize)]
pub struct PatientViewLink {
    /// Id.
    pub id: Uuid,
    /// The one patient the link shows.
    pub patient_id: Uuid,
    /// Physician who created it.
    pub created_by: Uuid,
    /// Creation time.
    pub created_at_ms: i64,
    /// Expiry.
    pub expires_at_ms: i64,
    /// Revocation time, if revoked.
    pub revoked_at_ms: Option<i64>,
    /// Last time it was opened (exchanged for a session).
    pub last_used_at_ms: Option<i64>,
}

fn patient_view_link_from_row(r: &AnyRow) -> Result<PatientViewLink> {
    Ok(PatientViewLink {
        id: parse_uuid(r.try_get("id")?, "patient_view_links.id")?,
        patient_id: parse_uuid(r.try_get("patient_id")?, "patient_view_links.patient_id")?,
        created_by: parse_uuid(r.try_get("created_by")?, "patient_view_links.created_by")?,
        created_at_ms: r.try_get("created_at_ms")?,
        expires_at_ms: r.try_get("expires_at_ms")?,
        revoked_at_ms: r.try_get("revoked_at_ms")?,
        last_used_at_ms: r.try_get("last_used_at_ms")?,
    })
}

impl Db {
    /// A patient by id, without any authorisation check (callers have done it).
    pub async fn patient_by_id(&self, patient: Uuid) -> Result<Option<Patient>> {
        let row = sqlx::query("SELECT * FROM patients WHERE id = $1")
            .bind(patient.to_string())
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(patient_from_row).transpose()
    }

    /// Stores a new patient-view link.
    pub async fn create_patient_view_link(
        &self,
        link: &PatientViewLink,
        token_hash: &str,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO patient_view_links (id, patient_id, token_hash, created_by, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(link.id.to_string())
        .bind(link.patient_id.to_string())
        .bind(token_hash)
        .bind(link.created_by.to_string())
        .bind(link.created_at_ms)
        .bind(link.expires_at_ms)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// All links of a patient, newest first.
    pub async fn patient_view_links_of(&self, patient: Uuid) -> Result<Vec<PatientViewLink>> {
        let rows = sqlx::query(
            "SELECT * FROM patient_view_links WHERE patient_id = $1 ORDER BY created_at_ms DESC",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(patient_view_link_from_row).collect()
    }

    /// Revokes a link of this patient and deletes its sessions. False if there is no
    /// such link of this patient or it was already revoked.
    pub async fn revoke_patient_view_link(&self, patient: Uuid, link: Uuid) -> Result<bool> {
        let mut tx = self.write.begin().await?;
        let res = sqlx::query(
            "UPDATE patient_view_links SET revoked_at_ms = $1
             WHERE id = $2 AND patient_id = $3 AND revoked_at_ms IS NULL",
        )
        .bind(now_ms())
        .bind(link.to_string())
        .bind(patient.to_string())
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM patient_view_sessions WHERE link_id = $1")
            .bind(link.to_string())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(res.rows_affected() == 1)
    }

    /// Exchanges a valid (unrevoked, unexpired) link token for a session, atomically:
    /// records the use and stores the session hash. The session expires at the earlier of
    /// `session_expires_at_ms` and the link's expiry. None if the token is not valid.
    pub async fn open_patient_view_session(
        &self,
        link_token_hash: &str,
        session_token_hash: &str,
        session_expires_at_ms: i64,
    ) -> Result<Option<(PatientViewLink, i64)>> {
        let now = now_ms();
        let mut tx = self.write.begin().await?;
        let row = sqlx::query(
            "UPDATE patient_view_links SET last_used_at_ms = $1
             WHERE token_hash = $2 AND revoked_at_ms IS NULL AND expires_at_ms > $3
             RETURNING *",
        )
        .bind(now)
        .bind(link_token_hash)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let link = patient_view_link_from_row(&row)?;
        let expires = session_expires_at_ms.min(link.expires_at_ms);
        sqlx::query("DELETE FROM patient_view_sessions WHERE expires_at_ms < $1")
            .bind(now)
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "INSERT INTO patient_view_sessions (token_hash, link_id, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4)",
        )
        .bind(session_token_hash)
        .bind(link.id.to_string())
        .bind(now)
        .bind(expires)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some((link, expires)))
    }

    /// The link behind an unexpired patient-view session whose link is itself unexpired
    /// and unrevoked (the check every patient-view request makes).
    pub async fn patient_view_session(
        &self,
        session_token_hash: &str,
    ) -> Result<Option<(PatientViewLink, i64)>> {
        let now = now_ms();
        let row = sqlx::query(
            "SELECT l.*, s.expires_at_ms AS session_expires_at_ms
             FROM patient_view_sessions s JOIN patient_view_links l ON l.id = s.link_id
             WHERE s.token_hash = $1 AND s.expires_at_ms > $2 AND l.revoked_at_ms IS NULL
               AND l.expires_at_ms > $3",
        )
        .bind(session_token_hash)
        .bind(now)
        .bind(now)
        .fetch_optional(&self.read)
        .await?;
        match row {
            None => Ok(None),
            Some(r) => Ok(Some((
                patient_view_link_from_row(&r)?,
                r.try_get("session_expires_at_ms")?,
            ))),
        }
    }

    /// Ends a patient-view session.
    pub async fn delete_patient_view_session(&self, session_token_hash: &str) -> Result<()> {
        sqlx::query("DELETE FROM patient_view_sessions WHERE token_hash = $1")
            .bind(session_token_hash)
            .execute(&self.write)
            .await?;
        Ok(())
    }
}
