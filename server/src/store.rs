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
//! One module per resource, each an `impl Db` with its rows: `accounts.rs` (users, login
//! sessions, failed logins, audit), `patients.rs` (patients, devices, prescriptions,
//! patient-view links), `sessions.rs` (sessions and samples as read), `exercise.rs`
//! (plans, sets, notes), `field.rs` (magnetic-trust spans); this file has the errors, the
//! handle and its pools.

use std::path::Path;
use std::str::FromStr;

use serde::Serialize;
use sqlx::any::AnyRow;
use sqlx::{AnyPool, Row};
use telearm_wire::{Joint, Sample, Side};
use uuid::Uuid;

use crate::chunk;

mod accounts;
pub mod backend;
pub mod copy;
mod exercise;
mod field;
mod patients;
mod sessions;
pub mod writer;
pub use accounts::{AuditEntry, Role, User};
pub use backend::{Backend, Location};
pub use exercise::{ClinicalContext, MarkOutcome, Note, PlanItem, QuickDashRow, SetRow, SetSource};
pub use patients::{Device, JointTarget, Patient, PatientViewLink, Prescription, date_ms};
pub use sessions::SessionRow;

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
}
