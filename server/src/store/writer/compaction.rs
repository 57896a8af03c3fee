//! Compaction: the staging table the writer filled since the last one, read and encoded
//! into one chunk per run of consecutive batches of a session, inserted into
//! `session_chunks` while the table is emptied, in one short transaction.

use std::time::Instant;

use sqlx::Row;

use telearm_wire::Sample;

use super::{BatchMeta, IDLE_EVICT, MERGED_CHUNK_SAMPLES, MergeMsg, STAGE, Tx, Writer, in_flight};
use crate::chunk;
use crate::store::{Backend, Db, Result, StoreError};

impl Writer {
    /// Starts preparing a compaction unless one is in flight: the active staging table is
    /// switched (new batches go to the other, which is empty) and the previous one is read
    /// and encoded into per-session chunks in a task of its own. A table whose compaction
    /// failed is retried before switching again.
    pub(super) fn start_compaction(&mut self) {
        self.last_compaction = Instant::now();
        if self.in_flight.is_some() {
            return;
        }
        let inactive = 1 - self.active;
        let table = if self.staged_rows[inactive] > 0 {
            inactive
        } else if self.staged_rows[self.active] > 0 {
            self.active = inactive;
            1 - inactive
        } else {
            // Both tables are empty: everything ever staged is in session_chunks (on
            // PostgreSQL, where batches go there directly, what the cache holds as staged
            // was committed there by now).
            for s in self.sessions.values_mut() {
                s.staged.clear();
            }
            for (_, done) in &mut self.ended {
                *done = 2;
            }
            self.after_compaction();
            return;
        };
        self.in_flight = Some(tokio::spawn(prepare_compaction(self.db.clone(), table)));
    }

    /// Applies a prepared compaction: its chunks into `session_chunks` and its staging
    /// table emptied, in one transaction. On failure the rows stay staged (durable, found by
    /// reads and by duplicate checks) and the next compaction tries again.
    pub(super) async fn finish_compaction(&mut self, prepared: Result<Prepared>) {
        let t = Instant::now();
        let applied = match prepared {
            Ok(p) => apply_compaction(&self.db, &p).await.map(|()| p),
            Err(e) => Err(e),
        };
        match applied {
            Ok(p) => {
                tracing::debug!(
                    table = STAGE[p.table],
                    rows = p.rows,
                    chunks = p.chunks.len(),
                    ms = t.elapsed().as_secs_f64() * 1e3,
                    "staged batches compacted"
                );
                self.staged_rows[p.table] = 0;
                for s in self.sessions.values_mut() {
                    s.staged.retain(|_, (_, table)| *table != p.table);
                }
                for (_, done) in &mut self.ended {
                    *done = done.saturating_add(1);
                }
                self.after_compaction();
            }
            Err(e) => {
                tracing::error!(error = %e, "compaction of staged batches failed; will retry");
            }
        }
    }

    /// Compacts both staging tables now (at start, and for [`IngestWriter::settle`]).
    pub(super) async fn compact_all(&mut self) {
        if let Some(h) = self.in_flight.take() {
            let r = in_flight(&mut Some(h)).await;
            self.finish_compaction(r).await;
        }
        for _ in 0..2 {
            self.start_compaction();
            if let Some(h) = self.in_flight.take() {
                let r = in_flight(&mut Some(h)).await;
                self.finish_compaction(r).await;
            }
        }
    }

    /// Drops ended and idle sessions with nothing staged from the cache and hands the ended
    /// ones whose batches are all in `session_chunks` to the merge task.
    pub(super) fn after_compaction(&mut self) {
        let now = Instant::now();
        let sessions = &self.sessions;
        let merge = &self.merge;
        self.ended.retain(|(id, done)| {
            // The cache says so for a cached session; for one dropped from the cache (after
            // a failed commit) two compactions say so.
            let compacted = match sessions.get(id) {
                Some(s) => s.staged.is_empty(),
                None => *done >= 2,
            };
            if compacted {
                let _ = merge.send(MergeMsg::Session(*id));
            }
            !compacted
        });
        self.sessions.retain(|_, s| {
            !s.staged.is_empty() || (!s.ended && now.duration_since(s.touched) < IDLE_EVICT)
        });
    }
}

pub(super) struct StagedRow {
    pub(super) session: String,
    pub(super) seq: i64,
    pub(super) meta: BatchMeta,
    pub(super) data: Vec<u8>,
}

/// Rows per multi-row insert (at most 9 bound values each: 9000 per statement, below
/// SQLite's limit of 32 766 and PostgreSQL's of 65 535).
pub(super) const INSERT_ROWS: usize = 1000;

/// `head VALUES (?, ..), (?, ..), ...` (SQLite) or `head VALUES ($1, ..), ($k, ..), ...`
/// (PostgreSQL, which has no `?`): `rows` rows of `columns` placeholders. SQLite is given
/// anonymous `?`: binding a numbered `$N` makes sqlx ask SQLite for each parameter's name,
/// a linear search, so a 6000-parameter insert cost O(n^2) (a third of the server's CPU at
/// 1000 agents, measured with perf).
pub(super) fn multi_row_insert(
    head: &str,
    columns: usize,
    rows: usize,
    backend: Backend,
) -> String {
    let mut sql = format!("{head} VALUES ");
    for r in 0..rows {
        sql.push_str(if r == 0 { "(" } else { ", (" });
        push_placeholders(&mut sql, r * columns, columns, backend);
        sql.push(')');
    }
    sql
}

/// Appends `n` comma-separated placeholders for the parameters after the first `before`
/// of a statement: `?` on SQLite (see [`multi_row_insert`]), `$before+1 ..` on PostgreSQL.
pub(super) fn push_placeholders(sql: &mut String, before: usize, n: usize, backend: Backend) {
    use std::fmt::Write;
    for c in 0..n {
        let sep = if c == 0 { "" } else { ", " };
        // Writing to a String cannot fail.
        let _ = match backend {
            Backend::Sqlite => write!(sql, "{sep}?"),
            Backend::Postgres => write!(sql, "{sep}${}", before + c + 1),
        };
    }
}

/// Inserts chunk rows into `session_chunks`, [`INSERT_ROWS`] per statement (the
/// compaction's chunks and an ended session's merged ones).
pub(super) async fn insert_chunks(
    tx: &mut Tx,
    chunks: &[ChunkRow],
    backend: Backend,
) -> Result<()> {
    insert_chunks_with(tx, chunks, "", backend).await
}

/// [`insert_chunks`] with `tail` after the values (a constant `ON CONFLICT` clause).
pub(super) async fn insert_chunks_with(
    tx: &mut Tx,
    chunks: &[ChunkRow],
    tail: &'static str,
    backend: Backend,
) -> Result<()> {
    for part in chunks.chunks(INSERT_ROWS) {
        let mut sql = multi_row_insert(
            "INSERT INTO session_chunks (session_id, seq_first, seq_last, t_first_us, t_last_us, n_samples, data, batch_sizes)",
            8,
            part.len(),
            backend,
        );
        sql.push_str(tail);
        // The SQL text contains only placeholders generated here.
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for c in part {
            q = q
                .bind(c.session.as_str())
                .bind(c.seq_first)
                .bind(c.seq_last)
                .bind(c.t_first_us)
                .bind(c.t_last_us)
                .bind(c.n)
                .bind(c.data.as_slice())
                .bind(c.batch_sizes.as_deref());
        }
        q.execute(&mut **tx).await?;
    }
    Ok(())
}

pub(super) async fn insert_staged(tx: &mut Tx, table: usize, rows: &[StagedRow]) -> Result<()> {
    for part in rows.chunks(INSERT_ROWS) {
        let sql = multi_row_insert(
            &format!(
                "INSERT INTO {} (session_id, seq, t_first_us, t_last_us, n_samples, data)",
                STAGE[table]
            ),
            6,
            part.len(),
            // The staging tables are SQLite's only.
            Backend::Sqlite,
        );
        // The SQL text contains only a constant table name and placeholders made here.
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for r in part {
            q = q
                .bind(r.session.as_str())
                .bind(r.seq)
                .bind(r.meta.t_first_us)
                .bind(r.meta.t_last_us)
                .bind(r.meta.n)
                .bind(r.data.as_slice());
        }
        q.execute(&mut **tx).await?;
    }
    Ok(())
}

/// A staging table read and encoded, ready to apply.
pub(super) struct Prepared {
    pub(super) table: usize,
    pub(super) rows: u64,
    pub(super) chunks: Vec<ChunkRow>,
}

/// One row of `session_chunks`.
pub(super) struct ChunkRow {
    pub(super) session: String,
    pub(super) seq_first: i64,
    pub(super) seq_last: i64,
    pub(super) t_first_us: i64,
    pub(super) t_last_us: i64,
    pub(super) n: i64,
    pub(super) data: Vec<u8>,
    /// [`chunk::encode_batch_sizes`] of the batches it holds (`None`: one batch).
    pub(super) batch_sizes: Option<Vec<u8>>,
}

/// Consecutive batches of one session gathered into one chunk. The compaction (staged
/// batches -> per-second chunks) and the merge of an ended session (those chunks ->
/// chunks of [`MERGED_CHUNK_SAMPLES`]) build their chunks by the same rule: a part joins
/// the run before it when it is the same session's next seq and the run stays within
/// [`MERGED_CHUNK_SAMPLES`]; a gap in the seqs always starts a new run, so a missing batch
/// can never be mistaken for stored.
pub(super) struct Run {
    pub(super) session: String,
    pub(super) seq_first: i64,
    pub(super) seq_last: i64,
    /// Parts (staged batches or stored chunks) gathered.
    pub(super) parts: u64,
    pub(super) samples: Vec<Sample>,
    /// Sample count per batch; `None` once a part without that record joined.
    pub(super) sizes: Option<Vec<u64>>,
    /// Whether every part was already deflated.
    pub(super) deflated: bool,
}

/// One part of a run: a staged batch, or a stored chunk of several batches.
pub(super) struct Part {
    pub(super) seq_first: i64,
    pub(super) seq_last: i64,
    pub(super) samples: Vec<Sample>,
    pub(super) sizes: Option<Vec<u64>>,
    pub(super) deflated: bool,
}

/// Appends `part` of `session` (parts come in (session, seq) order) to the last run, or
/// starts a new one (see [`Run`]).
pub(super) fn push_part(runs: &mut Vec<Run>, session: &str, part: Part) {
    if let Some(run) = runs.last_mut()
        && run.session == session
        && run.seq_last + 1 == part.seq_first
        && run.samples.len() + part.samples.len() <= MERGED_CHUNK_SAMPLES
    {
        run.seq_last = part.seq_last;
        run.parts += 1;
        run.deflated &= part.deflated;
        run.samples.extend(part.samples);
        run.sizes = match (run.sizes.take(), part.sizes) {
            (Some(mut a), Some(b)) => {
                a.extend(b);
                Some(a)
            }
            _ => None,
        };
        return;
    }
    runs.push(Run {
        session: session.to_owned(),
        seq_first: part.seq_first,
        seq_last: part.seq_last,
        parts: 1,
        samples: part.samples,
        sizes: part.sizes,
        deflated: part.deflated,
    });
}

impl ChunkRow {
    /// The run as one deflated chunk (deflated even for the compaction, which runs beside
    /// the writer: at 1000 agents the database grew by 5 bytes per sample instead of 40
    /// with plain chunks), with its batches' sample counts when it holds more than one.
    pub(super) fn from_run(run: &Run) -> Option<ChunkRow> {
        let (first, last) = (run.samples.first()?, run.samples.last()?);
        Some(ChunkRow {
            session: run.session.clone(),
            seq_first: run.seq_first,
            seq_last: run.seq_last,
            t_first_us: first.t_us,
            t_last_us: last.t_us,
            n: run.samples.len() as i64,
            data: chunk::encode(&run.samples, true),
            batch_sizes: run
                .sizes
                .as_deref()
                .filter(|s| s.len() > 1)
                .map(chunk::encode_batch_sizes),
        })
    }
}

/// Reads staging table `table` (no batch is added to it any more) and encodes each run of
/// consecutive batches of a session into one plain chunk: a second of 10 batches becomes
/// one row, so `session_chunks` grows by one index entry per session per compaction.
pub(super) async fn prepare_compaction(db: Db, table: usize) -> Result<Prepared> {
    struct Staged {
        session: String,
        seq: i64,
        data: Vec<u8>,
    }
    // The table name is a constant.
    let sql = format!("SELECT session_id, seq, data FROM {}", STAGE[table]);
    let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
        .fetch_all(&db.read)
        .await?;
    let mut staged = Vec::with_capacity(rows.len());
    for r in &rows {
        staged.push(Staged {
            session: r.try_get("session_id")?,
            seq: r.try_get("seq")?,
            data: r.try_get("data")?,
        });
    }
    drop(rows);
    let n_rows = staged.len() as u64;
    let chunks = tokio::task::spawn_blocking(move || -> Result<Vec<ChunkRow>> {
        staged.sort_unstable_by(|a, b| (&a.session, a.seq).cmp(&(&b.session, b.seq)));
        let mut runs: Vec<Run> = Vec::new();
        for b in staged {
            let samples = chunk::decode(&b.data)?;
            let part = Part {
                seq_first: b.seq,
                seq_last: b.seq,
                sizes: Some(vec![samples.len() as u64]),
                samples,
                deflated: false,
            };
            push_part(&mut runs, &b.session, part);
        }
        Ok(runs.iter().filter_map(ChunkRow::from_run).collect())
    })
    .await
    .map_err(|_| StoreError::Corrupt("chunk encoding panicked"))??;
    Ok(Prepared {
        table,
        rows: n_rows,
        chunks,
    })
}

/// One transaction: the prepared chunks into `session_chunks`, their staging table
/// emptied (all of it is what was read: nothing was added to it since).
pub(super) async fn apply_compaction(db: &Db, p: &Prepared) -> Result<()> {
    let mut tx = db.begin_write().await?;
    insert_chunks(&mut tx, &p.chunks, db.backend()).await?;
    let sql = format!("DELETE FROM {}", STAGE[p.table]);
    let deleted = sqlx::query(sqlx::AssertSqlSafe(sql))
        .execute(&mut *tx)
        .await?
        .rows_affected();
    if deleted != p.rows {
        let _ = tx.rollback().await;
        return Err(StoreError::Corrupt(
            "a staging table changed while it was being compacted",
        ));
    }
    tx.commit().await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_row_insert_has_one_placeholder_per_value() {
        assert_eq!(
            multi_row_insert("INSERT INTO t (a, b)", 2, 3, Backend::Postgres),
            "INSERT INTO t (a, b) VALUES ($1, $2), ($3, $4), ($5, $6)"
        );
        assert_eq!(
            multi_row_insert("INSERT INTO t (a, b)", 2, 3, Backend::Sqlite),
            "INSERT INTO t (a, b) VALUES (?, ?), (?, ?), (?, ?)"
        );
    }
}
