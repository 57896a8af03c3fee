//! `telearm-server migrate-to-postgres`: a clinic's SQLite database moved into PostgreSQL,
//! table by table in one PostgreSQL transaction (all or nothing), with a row count and a
//! checksum per table computed on both sides.
//!
//! The target's own schema (its migrations, applied when it is opened) says which columns
//! each table has and their types; a table of the source the copy does not know is an
//! error, so a newer schema can never be copied in part. The checksum of a table is the
//! wrapping sum of the first 8 bytes of SHA-256 over each row's values (type tag, then the
//! value: i64 and f64 bits little-endian, text and blobs with their length), so it does not
//! depend on row order, which the two databases need not share.

use futures_util::TryStreamExt;
use sha2::{Digest, Sha256};
use sqlx::Row;
use sqlx::any::AnyRow;

use super::{Backend, Db, Result, StoreError};

/// Tables in the order their foreign keys need (parents first).
pub const TABLES: [&str; 22] = [
    "users",
    "patients",
    "web_sessions",
    "care_team",
    "pairing_codes",
    "devices",
    "prescriptions",
    "prescription_targets",
    "prescription_items",
    "sessions",
    "session_chunks",
    "live_batches_a",
    "live_batches_b",
    "session_results",
    "session_sets",
    "session_field_spans",
    "audit_log",
    "patient_view_links",
    "patient_view_sessions",
    "patient_notes",
    "quickdash_responses",
    "login_failures",
];

/// What was copied of one table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TableCopy {
    /// Table.
    pub table: &'static str,
    /// Rows in the source, and in the target after the copy.
    pub rows: u64,
    /// The checksum of the source's rows as they were copied (equal to the target's read
    /// back after the commit, or the copy failed).
    pub checksum: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Int,
    Float,
    Text,
    Blob,
}

#[derive(Debug, Clone, PartialEq)]
enum Value {
    Null,
    Int(i64),
    Float(f64),
    Text(String),
    Blob(Vec<u8>),
}

fn kind_of(pg_type: &str) -> Option<Kind> {
    match pg_type {
        "bigint" | "integer" | "smallint" => Some(Kind::Int),
        "double precision" | "real" => Some(Kind::Float),
        "text" => Some(Kind::Text),
        "bytea" => Some(Kind::Blob),
        _ => None,
    }
}

fn read(row: &AnyRow, i: usize, kind: Kind) -> Result<Value> {
    Ok(match kind {
        Kind::Int => row
            .try_get::<Option<i64>, _>(i)?
            .map_or(Value::Null, Value::Int),
        // A REAL column of SQLite holds floats (its affinity converts integers on store);
        // an integer there all the same is read as one.
        Kind::Float => match row.try_get::<Option<f64>, _>(i) {
            Ok(v) => v.map_or(Value::Null, Value::Float),
            Err(_) => row
                .try_get::<Option<i64>, _>(i)?
                .map_or(Value::Null, |v| Value::Float(v as f64)),
        },
        Kind::Text => row
            .try_get::<Option<String>, _>(i)?
            .map_or(Value::Null, Value::Text),
        Kind::Blob => row
            .try_get::<Option<Vec<u8>>, _>(i)?
            .map_or(Value::Null, Value::Blob),
    })
}

fn row_hash(values: &[Value]) -> u64 {
    let mut h = Sha256::new();
    for v in values {
        match v {
            Value::Null => h.update([0u8]),
            Value::Int(i) => {
                h.update([1u8]);
                h.update(i.to_le_bytes());
            }
            Value::Float(f) => {
                h.update([2u8]);
                h.update(f.to_bits().to_le_bytes());
            }
            Value::Text(t) => {
                h.update([3u8]);
                h.update((t.len() as u64).to_le_bytes());
                h.update(t.as_bytes());
            }
            Value::Blob(b) => {
                h.update([4u8]);
                h.update((b.len() as u64).to_le_bytes());
                h.update(b);
            }
        }
    }
    let d = h.finalize();
    let mut first = [0u8; 8];
    first.copy_from_slice(&d[..8]);
    u64::from_le_bytes(first)
}

/// The columns of `table` in the target, in order, with their kinds.
async fn columns(to: &Db, table: &str) -> Result<Vec<(String, Kind)>> {
    let rows = sqlx::query(
        "SELECT column_name::text, data_type::text FROM information_schema.columns
         WHERE table_schema = current_schema() AND table_name = $1 ORDER BY ordinal_position",
    )
    .bind(table)
    .fetch_all(&to.read)
    .await?;
    let mut out = Vec::with_capacity(rows.len());
    for r in &rows {
        let name: String = r.try_get(0)?;
        let ty: String = r.try_get(1)?;
        let kind = kind_of(&ty).ok_or(StoreError::Unsupported(
            "a column type the copy does not know; update telearm-server",
        ))?;
        out.push((name, kind));
    }
    if out.is_empty() {
        return Err(StoreError::Unsupported(
            "the PostgreSQL database lacks a table the copy needs",
        ));
    }
    Ok(out)
}

fn select_sql(table: &str, cols: &[(String, Kind)]) -> String {
    let names: Vec<&str> = cols.iter().map(|(n, _)| n.as_str()).collect();
    format!("SELECT {} FROM {table}", names.join(", "))
}

/// Count and checksum of `table` in `db` (the target, read back after the commit).
async fn summarise(db: &Db, table: &str, cols: &[(String, Kind)]) -> Result<(u64, u64)> {
    // Table and column names come from the fixed list and the target's own schema.
    let sql = select_sql(table, cols);
    let mut rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch(&db.read);
    let (mut n, mut sum) = (0u64, 0u64);
    while let Some(row) = rows.try_next().await? {
        let values = cols
            .iter()
            .enumerate()
            .map(|(i, (_, k))| read(&row, i, *k))
            .collect::<Result<Vec<_>>>()?;
        sum = sum.wrapping_add(row_hash(&values));
        n += 1;
    }
    Ok((n, sum))
}

/// Rows per multi-row insert: below PostgreSQL's 65 535 parameters.
fn rows_per_insert(columns: usize) -> usize {
    (60_000 / columns.max(1)).clamp(1, 500)
}

async fn insert_rows(
    tx: &mut sqlx::Transaction<'static, sqlx::Any>,
    table: &str,
    cols: &[(String, Kind)],
    rows: &[Vec<Value>],
) -> Result<()> {
    if rows.is_empty() {
        return Ok(());
    }
    let names: Vec<&str> = cols.iter().map(|(n, _)| n.as_str()).collect();
    let mut sql = format!("INSERT INTO {table} ({}) VALUES ", names.join(", "));
    let mut k = 0;
    for (r, _) in rows.iter().enumerate() {
        sql.push_str(if r == 0 { "(" } else { ", (" });
        for c in 0..cols.len() {
            k += 1;
            if c > 0 {
                sql.push_str(", ");
            }
            sql.push('$');
            sql.push_str(&k.to_string());
        }
        sql.push(')');
    }
    // Names from the fixed list and the target's schema; values are bound.
    let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
    for row in rows {
        for (v, (_, kind)) in row.iter().zip(cols) {
            q = match (v, kind) {
                (Value::Null, Kind::Int) => q.bind(None::<i64>),
                (Value::Null, Kind::Float) => q.bind(None::<f64>),
                (Value::Null, Kind::Text) => q.bind(None::<String>),
                (Value::Null, Kind::Blob) => q.bind(None::<Vec<u8>>),
                (Value::Int(i), _) => q.bind(*i),
                (Value::Float(f), _) => q.bind(*f),
                (Value::Text(t), _) => q.bind(t.clone()),
                (Value::Blob(b), _) => q.bind(b.clone()),
            };
        }
    }
    q.execute(&mut **tx).await?;
    Ok(())
}

/// Copies every table of `from` (SQLite) into `to` (PostgreSQL, empty), then checks each
/// table's count and checksum on both sides. `progress(table, rows copied of the table,
/// rows of the table)` is called as it goes. Nothing is committed unless every table
/// copied; the check runs on what was committed.
pub async fn sqlite_to_postgres(
    from: &Db,
    to: &Db,
    progress: &mut dyn FnMut(&str, u64, u64),
) -> Result<Vec<TableCopy>> {
    if from.backend() != Backend::Sqlite || to.backend() != Backend::Postgres {
        return Err(StoreError::Unsupported(
            "the copy goes from a SQLite file to a PostgreSQL database",
        ));
    }
    let source_tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table'
         AND name NOT LIKE 'sqlite_%' AND name <> '_sqlx_migrations' ORDER BY name",
    )
    .fetch_all(&from.read)
    .await?;
    if let Some(unknown) = source_tables.iter().find(|t| !TABLES.contains(&t.as_str())) {
        tracing::error!(table = %unknown, "source table unknown to the copy");
        return Err(StoreError::Unsupported(
            "the SQLite database has a table this telearm-server does not know (is it from a newer release?)",
        ));
    }
    let mut plan = Vec::new();
    for table in TABLES {
        let cols = columns(to, table).await?;
        let in_target: i64 =
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
                .fetch_one(&to.read)
                .await?;
        if in_target > 0 {
            return Err(StoreError::Unsupported(
                "the PostgreSQL database already holds data; copy into a new, empty database",
            ));
        }
        // The count is the progress bar's length; the checksum is taken as the rows
        // are copied (the source is read once).
        let rows: i64 =
            sqlx::query_scalar(sqlx::AssertSqlSafe(format!("SELECT COUNT(*) FROM {table}")))
                .fetch_one(&from.read)
                .await?;
        plan.push((table, cols, u64::try_from(rows).unwrap_or(0)));
    }
    let mut copied = Vec::with_capacity(plan.len());
    let mut tx = to.write.begin().await?;
    for (table, cols, total) in &plan {
        progress(table, 0, *total);
        let sql = select_sql(table, cols);
        let mut rows = sqlx::query(sqlx::AssertSqlSafe(sql)).fetch(&from.read);
        let per = rows_per_insert(cols.len());
        let mut pending = Vec::with_capacity(per);
        let (mut done, mut checksum) = (0u64, 0u64);
        while let Some(row) = rows.try_next().await? {
            let values = cols
                .iter()
                .enumerate()
                .map(|(i, (_, k))| read(&row, i, *k))
                .collect::<Result<Vec<_>>>()?;
            checksum = checksum.wrapping_add(row_hash(&values));
            pending.push(values);
            if pending.len() == per {
                insert_rows(&mut tx, table, cols, &pending).await?;
                done += pending.len() as u64;
                pending.clear();
                progress(table, done, *total);
            }
        }
        insert_rows(&mut tx, table, cols, &pending).await?;
        done += pending.len() as u64;
        progress(table, done, *total);
        copied.push((done, checksum));
    }
    // The audit log's ids were copied: its identity goes on after the largest.
    sqlx::query(
        "SELECT setval(pg_get_serial_sequence('audit_log', 'id'),
                       (SELECT COALESCE(MAX(id), 0) + 1 FROM audit_log), false)",
    )
    .execute(&mut *tx)
    .await?;
    tx.commit().await?;
    let mut report = Vec::with_capacity(plan.len());
    for ((table, cols, _), (rows, checksum)) in plan.into_iter().zip(copied) {
        let (n, sum) = summarise(to, table, &cols).await?;
        if (n, sum) != (rows, checksum) {
            tracing::error!(
                table,
                source_rows = rows,
                target_rows = n,
                "copy differs from its source"
            );
            return Err(StoreError::Corrupt(
                "a copied table differs from its source (count or checksum)",
            ));
        }
        report.push(TableCopy {
            table,
            rows,
            checksum,
        });
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_hashes_tell_types_and_values_apart() {
        let a = row_hash(&[Value::Int(1), Value::Text("x".into())]);
        assert_eq!(a, row_hash(&[Value::Int(1), Value::Text("x".into())]));
        assert_ne!(a, row_hash(&[Value::Float(1.0), Value::Text("x".into())]));
        assert_ne!(a, row_hash(&[Value::Int(1), Value::Blob(b"x".to_vec())]));
        assert_ne!(
            row_hash(&[Value::Text("ab".into()), Value::Text("c".into())]),
            row_hash(&[Value::Text("a".into()), Value::Text("bc".into())])
        );
        assert_ne!(row_hash(&[Value::Null]), row_hash(&[Value::Int(0)]));
    }

    #[test]
    fn inserts_stay_below_the_parameter_limit() {
        for cols in 1..40 {
            assert!(rows_per_insert(cols) * cols <= 65_535);
        }
    }
}
