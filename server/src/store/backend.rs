//! The two storage backends behind one interface: a SQLite file (the embedded default) and
//! a PostgreSQL database (clinics that scale out to several server instances).
//!
//! Every statement of the server is written once, in SQL both read: `$1`-style numbered
//! parameters (sqlx's SQLite driver reads `$N` as `?N`), `ON CONFLICT`, `RETURNING`,
//! `COALESCE`, no backend functions. The connections go through sqlx's `Any` driver; what
//! differs per backend is here: how a connection is set up, how a write transaction begins,
//! the migrations' column types (`migrations/sqlite`, `migrations/postgres`: the same
//! versions, tables, columns and constraints), storage figures, backup and "disk full".

use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use sqlx::any::AnyPoolOptions;
use sqlx::{AnyConnection, AnyPool, Executor};

use super::{Result, StoreError};

/// Where the data lives, as `--database` names it.
#[derive(Clone, PartialEq, Eq)]
pub enum Location {
    /// A SQLite file (created if missing): a path, or `sqlite://PATH`.
    Sqlite(PathBuf),
    /// A PostgreSQL database: `postgres://USER:PASSWORD@HOST:PORT/DATABASE` (or
    /// `postgresql://`). The database must exist; the server creates its tables.
    Postgres(String),
}

impl Location {
    /// Which backend.
    pub fn backend(&self) -> Backend {
        match self {
            Location::Sqlite(_) => Backend::Sqlite,
            Location::Postgres(_) => Backend::Postgres,
        }
    }
}

impl FromStr for Location {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> std::result::Result<Location, Self::Err> {
        Ok(
            if s.starts_with("postgres://") || s.starts_with("postgresql://") {
                Location::Postgres(s.to_owned())
            } else if let Some(path) = s.strip_prefix("sqlite://") {
                Location::Sqlite(PathBuf::from(path))
            } else {
                Location::Sqlite(PathBuf::from(s))
            },
        )
    }
}

impl From<PathBuf> for Location {
    fn from(path: PathBuf) -> Location {
        Location::Sqlite(path)
    }
}

impl From<&Path> for Location {
    fn from(path: &Path) -> Location {
        Location::Sqlite(path.to_path_buf())
    }
}

impl From<&PathBuf> for Location {
    fn from(path: &PathBuf) -> Location {
        Location::Sqlite(path.clone())
    }
}

/// Shown in logs and errors: a PostgreSQL URL without its password.
impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Sqlite(path) => write!(f, "{}", path.display()),
            Location::Postgres(url) => f.write_str(&redact_password(url)),
        }
    }
}

impl fmt::Debug for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Location({self})")
    }
}

/// `postgres://user:secret@host/db` -> `postgres://user:***@host/db`.
fn redact_password(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        return url.to_owned();
    };
    let Some((userinfo, host)) = rest.split_once('@') else {
        return url.to_owned();
    };
    match userinfo.split_once(':') {
        Some((user, _)) => format!("{scheme}://{user}:***@{host}"),
        None => url.to_owned(),
    }
}

/// The database behind a [`Db`](super::Db).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// SQLite, WAL mode, one writer connection.
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

/// Embedded migrations, one set per backend (top-level `migrations/`).
pub static SQLITE_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/sqlite");
/// PostgreSQL's set: the same versions; BIGINT, DOUBLE PRECISION and BYTEA where SQLite's
/// INTEGER, REAL and BLOB are (SQLite's INTEGER is 64-bit, PostgreSQL's 32-bit).
pub static POSTGRES_MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations/postgres");

impl Backend {
    /// The migrations of this backend.
    pub fn migrator(self) -> &'static sqlx::migrate::Migrator {
        match self {
            Backend::Sqlite => &SQLITE_MIGRATOR,
            Backend::Postgres => &POSTGRES_MIGRATOR,
        }
    }

    /// The statement that begins a write transaction. SQLite: `BEGIN IMMEDIATE` takes the
    /// write lock at once, so a transaction never fails half-way with SQLITE_BUSY when it
    /// first writes. PostgreSQL locks rows, not the database: a plain `BEGIN`.
    pub fn begin_write(self) -> &'static str {
        match self {
            Backend::Sqlite => "BEGIN IMMEDIATE",
            Backend::Postgres => "BEGIN",
        }
    }

    /// Whether `e` says the storage is full: SQLite's `SQLITE_FULL` (result code 13, also
    /// the low byte of its extended codes: the disk or `max_page_count`), PostgreSQL's
    /// `disk_full` (SQLSTATE 53100).
    pub fn is_storage_full(self, e: &sqlx::Error) -> bool {
        let sqlx::Error::Database(e) = e else {
            return false;
        };
        let Some(code) = e.code() else {
            return false;
        };
        match self {
            Backend::Sqlite => code.parse::<i32>().is_ok_and(|c| c & 0xff == 13),
            Backend::Postgres => code == "53100",
        }
    }
}

/// The pools of an open database.
pub(super) struct Pools {
    pub read: AnyPool,
    pub write: AnyPool,
    /// SQLite only: one connection for WAL checkpoints.
    pub checkpointer: Option<AnyPool>,
}

/// `sqlite:///ABSOLUTE/PATH?mode=..`: absolute, because the URL parser would take a
/// relative path's first folder for a host name (and lower-case it); percent-encoded where
/// a URL's path may not hold a byte as is (sqlx decodes it back).
fn sqlite_url(path: &Path, mode: &str) -> String {
    let path = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let mut url = String::from("sqlite://");
    for b in path.to_string_lossy().bytes() {
        match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'/' | b'.' | b'-' | b'_' | b'~' => {
                url.push(char::from(b))
            }
            _ => url.push_str(&format!("%{b:02X}")),
        }
    }
    url.push_str("?mode=");
    url.push_str(mode);
    url
}

/// SQLite's settings of every connection. WAL with `synchronous = FULL` (a commit is on
/// disk before it returns: "acknowledged only after it is durably committed"), foreign keys
/// (sqlx's default, said again), a busy timeout so writers queue, a 64 MiB page cache
/// (negative = KiB: the default 2 MiB makes the ingest writer re-read index pages from the
/// OS on every group). Checkpoints copy WAL pages back into the database file (with an
/// fsync); the server's checkpoint task (`Db::checkpoint`, a connection of its own,
/// PASSIVE) does most of that beside the writer, several times a second. The writer's own
/// automatic checkpoint at 10 000 WAL pages (about 40 MiB) is still needed: only a writer
/// that finds the WAL fully copied when it begins can restart it from the top. (Measured at
/// 1000 agents: with the automatic checkpoint alone, a commit that ran it took 70 ms more;
/// with the task alone the WAL never restarted and grew by 300 MiB in 10 s.)
fn sqlite_pragmas(max_pages: Option<u64>) -> String {
    let mut sql = String::from(
        "PRAGMA foreign_keys = ON; PRAGMA busy_timeout = 10000; PRAGMA synchronous = FULL; \
         PRAGMA cache_size = -65536; PRAGMA wal_autocheckpoint = 10000;",
    );
    if let Some(pages) = max_pages {
        sql.push_str(&format!(" PRAGMA max_page_count = {pages};"));
    }
    sql
}

async fn sqlite_pool(
    path: &Path,
    mode: &'static str,
    connections: u32,
    pragmas: String,
) -> Result<AnyPool> {
    Ok(AnyPoolOptions::new()
        .max_connections(connections)
        // A file's connection does not go stale as a network one does: no ping through
        // the connection's worker thread before every use.
        .test_before_acquire(false)
        .after_connect(move |conn: &mut AnyConnection, _| {
            let pragmas = pragmas.clone();
            Box::pin(async move {
                conn.execute(sqlx::AssertSqlSafe(pragmas)).await?;
                Ok(())
            })
        })
        .connect(&sqlite_url(path, mode))
        .await?)
}

/// Opens the pools of `location` and applies its migrations.
pub(super) async fn open(location: &Location, max_bytes: Option<u64>) -> Result<Pools> {
    sqlx::any::install_default_drivers();
    match location {
        Location::Sqlite(path) => {
            // 4096-byte pages (the SQLite default, never changed by the migrations).
            let max_pages = max_bytes.map(|b| (b / 4096).max(16));
            let write = sqlite_pool(path, "rwc", 1, sqlite_pragmas(max_pages)).await?;
            // WAL is a property of the file: set once, by the writer, before the read-only
            // connections open it.
            sqlx::query("PRAGMA journal_mode = WAL")
                .execute(&write)
                .await?;
            SQLITE_MIGRATOR.run(&write).await?;
            let checkpointer = sqlite_pool(path, "rw", 1, sqlite_pragmas(max_pages)).await?;
            let read = sqlite_pool(path, "ro", 8, sqlite_pragmas(None)).await?;
            Ok(Pools {
                read,
                write,
                checkpointer: Some(checkpointer),
            })
        }
        Location::Postgres(url) => {
            if max_bytes.is_some() {
                return Err(StoreError::Unsupported(
                    "--max-db-mib limits a SQLite file; limit a PostgreSQL database with its \
                     own quotas or tablespace",
                ));
            }
            // One connection for the ingest writer (its group commit is one transaction at
            // a time, as on SQLite), several for readers: PostgreSQL's MVCC lets them run
            // beside it.
            let write = AnyPoolOptions::new()
                .max_connections(2)
                .connect(url)
                .await?;
            // Several instances may start at once: the migrations' own advisory lock
            // (sqlx takes one on PostgreSQL) makes them wait for each other.
            POSTGRES_MIGRATOR.run(&write).await?;
            let read = AnyPoolOptions::new()
                .max_connections(8)
                .connect(url)
                .await?;
            Ok(Pools {
                read,
                write,
                checkpointer: None,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqlx::Row;

    #[test]
    fn locations_parse_from_what_users_type() {
        assert_eq!(
            "telearm.db".parse::<Location>().ok(),
            Some(Location::Sqlite("telearm.db".into()))
        );
        assert_eq!(
            "sqlite:///var/lib/telearm/t.db".parse::<Location>().ok(),
            Some(Location::Sqlite("/var/lib/telearm/t.db".into()))
        );
        let pg = "postgres://telearm:s3cret@db.clinic:5432/telearm"
            .parse::<Location>()
            .ok();
        assert_eq!(pg.as_ref().map(Location::backend), Some(Backend::Postgres));
        assert_eq!(
            pg.map(|l| l.to_string()),
            Some("postgres://telearm:***@db.clinic:5432/telearm".to_owned())
        );
        assert_eq!(
            Location::Postgres("postgresql://h/db".into()).to_string(),
            "postgresql://h/db"
        );
    }

    /// The durability and locking settings are what every connection runs with (they are
    /// sent as one multi-statement string at connect: each must have taken effect).
    #[tokio::test]
    async fn every_sqlite_connection_has_the_settings() {
        let dir = tempfile::tempdir().unwrap();
        let pools = open(&Location::Sqlite(dir.path().join("a b.db")), Some(1 << 20))
            .await
            .unwrap();
        let checkpointer = pools.checkpointer.clone().unwrap();
        for (pool, writes) in [
            (&pools.write, true),
            (&checkpointer, true),
            (&pools.read, false),
        ] {
            let pragma = |name: &'static str| async move {
                let row = sqlx::query(sqlx::AssertSqlSafe(format!("PRAGMA {name}")))
                    .fetch_one(pool)
                    .await
                    .unwrap();
                row.try_get::<i64, _>(0)
                    .map(|v| v.to_string())
                    .or_else(|_| row.try_get::<String, _>(0))
                    .unwrap()
            };
            assert_eq!(pragma("journal_mode").await, "wal");
            assert_eq!(pragma("synchronous").await, "2", "FULL");
            assert_eq!(pragma("foreign_keys").await, "1");
            assert_eq!(pragma("busy_timeout").await, "10000");
            assert_eq!(pragma("cache_size").await, "-65536");
            if writes {
                assert_eq!(pragma("max_page_count").await, "256");
                assert_eq!(pragma("wal_autocheckpoint").await, "10000");
            }
        }
    }

    #[test]
    fn sqlite_urls_keep_odd_paths() {
        assert_eq!(
            sqlite_url(Path::new("/tmp/a b?#%.db"), "ro"),
            "sqlite:///tmp/a%20b%3F%23%25.db?mode=ro"
        );
    }
}
