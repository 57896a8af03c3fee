//! The ingest writer: every session start, batch and session end of every agent connection
//! goes through one task that owns the database's write connection.
//!
//! Why one task: group commit. The task takes everything queued, applies it in one
//! transaction and acknowledges all of it with one fsync.
//!
//! Why staging tables: SQLite writes every page a transaction dirtied to the WAL whole.
//! Inserting each batch straight into `session_chunks` dirtied the primary-key index leaf of
//! its session, so a commit holding one batch from each of 500 sessions wrote ~500 pages
//! (2 MB) for ~50 KB of samples: 60 % of the server's CPU at 500 agents was SQLite and the
//! process wrote ~1.5 KB per 5-byte sample (docs/server.md, "Where the CPU goes"). Batches
//! now go to a staging table with no index at all (migrations/0003): an insert appends to
//! its last pages, so a commit writes about as many pages as the batches fill.
//!
//! Compaction, about once a second ([`COMPACT_EVERY`]): new batches switch to the other
//! staging table (`STAGE`); a separate task reads the previous one and encodes each run
//! of consecutive batches of a session into one chunk (with the batches' sample counts, so
//! that duplicate checks stay exact), while groups keep committing; the writer then inserts
//! those chunks and empties that table in one short transaction. Each session thus gains one
//! `session_chunks` row and one index entry per second instead of one per batch.
//!
//! Without a unique index, duplicate detection (an agent resends what it did not see
//! acknowledged) is the task's own: it keeps, per live session, the set of stored sequence
//! numbers as ranges and the metadata of the batches staged since the last compaction. The
//! state is a cache of the database: it is loaded on first use (also after a restart) and
//! dropped whole if a transaction fails, so it can never disagree with what is committed.
//!
//! Ending a session is a commit of its own here (the end is answered once `ended_at_ms` is
//! durable). Merging an ended session's batch chunks into deflated chunks of
//! [`MERGED_CHUNK_SAMPLES`] and the server's hook after it (its ROM computed and cached)
//! happen afterwards in a background task, so that many sessions ending in the same second
//! cost the agents nothing; the column
//! `sessions.chunks_merged_at_ms` says which sessions are done, and a restart resumes the
//! rest.
//!
//! This module is the group-commit task and the duplicate decisions; the other concerns
//! are its private submodules: `seq_ranges` (the stored sequence numbers), `session_state`
//! (a session loaded into the cache, starts), `compaction`, `merge` (and the hook the
//! server gives it, [`OnMerged`]), `checkpoint`.
//!
//! Size: over 800 lines, of which 330 are the tests (from `mod tests`); the group commit
//! and its duplicate decisions are one loop over one transaction, its other concerns are in
//! `writer/`.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use telearm_wire::{Sample, SessionStart};
use tokio::sync::{mpsc, oneshot};
use uuid::Uuid;

use crate::chunk;
use crate::store::{Backend, Db, Result, StoreError};

mod checkpoint;
mod compaction;
mod merge;
mod seq_ranges;
mod session_state;

use compaction::{ChunkRow, Prepared, StagedRow, insert_chunks_with, insert_staged};
pub use merge::OnMerged;
use seq_ranges::SeqRanges;
use session_state::{StartRequest, apply_starts, load_session, stored_outcome};

/// Samples per merged chunk (30 s at 100 Hz): large enough that per-row overhead is small,
/// small enough that a live read of part of a session stays cheap.
pub const MERGED_CHUNK_SAMPLES: usize = 3000;

/// How often staged batches move into `session_chunks` (also when the writer is idle).
pub const COMPACT_EVERY: Duration = Duration::from_secs(1);

/// Staged rows that trigger a compaction before [`COMPACT_EVERY`] has passed.
const COMPACT_ROWS: usize = 50_000;

/// The two staging tables (migrations/0003): batches go to one while the other is being
/// compacted, so a compaction's reading and encoding never hold up acknowledgements.
pub(crate) const STAGE: [&str; 2] = ["live_batches_a", "live_batches_b"];

/// A loaded session untouched this long is dropped from the writer's cache.
const IDLE_EVICT: Duration = Duration::from_secs(600);

/// Most operations committed in one transaction.
const MAX_GROUP: usize = 1024;

/// Missing sequence numbers listed at most in one `session_incomplete`.
pub const MAX_MISSING_LISTED: usize = 1000;

/// Result of storing a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BatchOutcome {
    /// Newly committed.
    Stored,
    /// Already stored earlier; nothing written.
    Duplicate,
    /// A different batch with the same `(session, seq)` is stored.
    Conflict,
    /// The session does not exist, is another device's, or has ended.
    NotWritable,
}

/// Result of a session start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartOutcome {
    /// Created or already existing for this device.
    Open,
    /// The id belongs to another device's session (or differs in patient).
    Foreign,
    /// The device was revoked (after its connection was authenticated): nothing stored.
    Revoked,
}

/// Result of a session end.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EndOutcome {
    /// Ended (now or before): `ended_at_ms` is committed.
    Ended,
    /// Not ended: these sequence numbers up to the announced last one are not stored
    /// (at most [`MAX_MISSING_LISTED`], lowest first).
    Incomplete(Vec<u64>),
    /// No such session, or another device's.
    NotYours,
}

/// Batch metadata kept for duplicate checks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct BatchMeta {
    n: i64,
    t_first_us: i64,
    t_last_us: i64,
}

enum WriteOp {
    Start {
        start: SessionStart,
        device: Uuid,
        patient: Uuid,
        protocol_version: u32,
        reply: oneshot::Sender<Result<StartOutcome>>,
    },
    Batch {
        session: Uuid,
        device: Uuid,
        seq: u64,
        meta: BatchMeta,
        data: Vec<u8>,
        reply: oneshot::Sender<Result<BatchOutcome>>,
    },
    End {
        session: Uuid,
        device: Uuid,
        ended_at_ms: i64,
        last_seq: Option<u64>,
        reply: oneshot::Sender<Result<EndOutcome>>,
    },
    Settle(oneshot::Sender<()>),
    Stop,
}

/// Group-commit writer for ingestion (cheap to clone).
#[derive(Clone, Debug)]
pub struct IngestWriter {
    tx: mpsc::Sender<WriteOp>,
}

impl IngestWriter {
    /// Starts the writer task (and its merge task) on `db`'s write connection. The task
    /// first moves batches staged before a crash into `session_chunks` and queues the
    /// ended sessions whose merge had not happened. `on_merged` is called after each merge
    /// (the server caches the session's ROM there; `None`: nothing).
    pub fn start(
        db: Db,
        on_merged: Option<OnMerged>,
    ) -> (IngestWriter, tokio::task::JoinHandle<()>) {
        IngestWriter::start_with(db, COMPACT_EVERY, on_merged)
    }

    /// [`IngestWriter::start`] compacting every `compact_every` instead of
    /// [`COMPACT_EVERY`] (tests keep batches staged with a long interval).
    pub fn start_with(
        db: Db,
        compact_every: Duration,
        on_merged: Option<OnMerged>,
    ) -> (IngestWriter, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(4 * MAX_GROUP);
        let handle = tokio::spawn(writer_task(db, rx, compact_every, on_merged));
        (IngestWriter { tx }, handle)
    }

    async fn send(&self, op: WriteOp) -> Result<()> {
        self.tx
            .send(op)
            .await
            .map_err(|_| StoreError::WriterStopped)
    }

    /// Opens a session (idempotent for the same device); `protocol_version` is the one
    /// the agent's hello announced (stored with a new session).
    pub async fn start_session(
        &self,
        start: SessionStart,
        device: Uuid,
        patient: Uuid,
        protocol_version: u32,
    ) -> Result<oneshot::Receiver<Result<StartOutcome>>> {
        let (reply, rx) = oneshot::channel();
        self.send(WriteOp::Start {
            start,
            device,
            patient,
            protocol_version,
            reply,
        })
        .await?;
        Ok(rx)
    }

    /// Queues a batch; the receiver resolves after the commit.
    pub async fn store_batch(
        &self,
        session: Uuid,
        device: Uuid,
        seq: u64,
        samples: &[Sample],
    ) -> Result<oneshot::Receiver<Result<BatchOutcome>>> {
        let (reply, rx) = oneshot::channel();
        let (Some(first), Some(last)) = (samples.first(), samples.last()) else {
            let _ = reply.send(Ok(BatchOutcome::NotWritable));
            return Ok(rx);
        };
        self.send(WriteOp::Batch {
            session,
            device,
            seq,
            meta: BatchMeta {
                n: samples.len() as i64,
                t_first_us: first.t_us,
                t_last_us: last.t_us,
            },
            data: chunk::encode(samples, false),
            reply,
        })
        .await?;
        Ok(rx)
    }

    /// Ends a session if every batch up to `last_seq` is stored (no check when `None`:
    /// the agent lost batches itself). Idempotent.
    pub async fn end_session(
        &self,
        session: Uuid,
        device: Uuid,
        ended_at_ms: i64,
        last_seq: Option<u64>,
    ) -> Result<oneshot::Receiver<Result<EndOutcome>>> {
        let (reply, rx) = oneshot::channel();
        self.send(WriteOp::End {
            session,
            device,
            ended_at_ms,
            last_seq,
            reply,
        })
        .await?;
        Ok(rx)
    }

    /// Resolves once everything queued before it is committed, every staged batch is in
    /// `session_chunks`, and every ended session is merged (tests and the load benchmark
    /// measure storage after it).
    pub async fn settle(&self) -> Result<()> {
        let (reply, rx) = oneshot::channel();
        self.send(WriteOp::Settle(reply)).await?;
        rx.await.map_err(|_| StoreError::WriterStopped)
    }

    /// Asks the writer to finish what is queued and stop (merges still pending resume at
    /// the next start).
    pub async fn stop(&self) {
        let _ = self.tx.send(WriteOp::Stop).await;
    }
}

// ----- the writer task -----

/// What the writer knows of one session (a cache of the database).
#[derive(Debug)]
struct LiveSession {
    device: Uuid,
    ended: bool,
    /// Sequence numbers stored, in `session_chunks` or a staging table.
    stored: SeqRanges,
    /// Batches in a staging table (since its last compaction), with the table's index.
    staged: HashMap<u64, (BatchMeta, usize)>,
    touched: Instant,
}

type Tx = sqlx::Transaction<'static, sqlx::Any>;

enum Reply {
    Start(oneshot::Sender<Result<StartOutcome>>, StartOutcome),
    Batch(oneshot::Sender<Result<BatchOutcome>>, BatchOutcome),
    End(oneshot::Sender<Result<EndOutcome>>, EndOutcome),
}

impl Reply {
    fn send(self) {
        match self {
            Reply::Start(tx, o) => {
                let _ = tx.send(Ok(o));
            }
            Reply::Batch(tx, o) => {
                let _ = tx.send(Ok(o));
            }
            Reply::End(tx, o) => {
                let _ = tx.send(Ok(o));
            }
        }
    }

    fn fail(self, full: bool) {
        let why = || {
            if full {
                StoreError::Full
            } else {
                StoreError::WriterStopped
            }
        };
        match self {
            Reply::Start(tx, _) => {
                let _ = tx.send(Err(why()));
            }
            Reply::Batch(tx, _) => {
                let _ = tx.send(Err(why()));
            }
            Reply::End(tx, _) => {
                let _ = tx.send(Err(why()));
            }
        }
    }
}

enum MergeMsg {
    Session(Uuid),
    Settle(oneshot::Sender<()>),
}

struct Writer {
    db: Db,
    sessions: HashMap<Uuid, LiveSession>,
    /// The staging table new batches go to (index into [`STAGE`]).
    active: usize,
    /// Rows in each staging table as far as this task committed them (unknown at start:
    /// the start-up compaction empties both).
    staged_rows: [usize; 2],
    /// The compaction being prepared (reads and encodes while groups keep committing).
    in_flight: Option<tokio::task::JoinHandle<Result<Prepared>>>,
    /// Sessions ended whose staged batches may not all be compacted yet, with the number
    /// of compactions completed since (after two, both staging tables have been emptied
    /// once: nothing staged before the end is left, whatever the cache knows).
    ended: Vec<(Uuid, u8)>,
    last_compaction: Instant,
    merge: mpsc::UnboundedSender<MergeMsg>,
}

/// Resolves with the in-flight compaction's result; never while there is none.
async fn in_flight(h: &mut Option<tokio::task::JoinHandle<Result<Prepared>>>) -> Result<Prepared> {
    match h {
        Some(h) => h
            .await
            .map_err(|_| StoreError::Corrupt("compaction task panicked"))?,
        None => std::future::pending().await,
    }
}

async fn writer_task(
    db: Db,
    mut rx: mpsc::Receiver<WriteOp>,
    compact_every: Duration,
    on_merged: Option<OnMerged>,
) {
    let (merge_tx, merge_rx) = mpsc::unbounded_channel();
    let stop_merging = Arc::new(AtomicBool::new(false));
    let merger = tokio::spawn(merge::merge_task(
        db.clone(),
        merge_rx,
        stop_merging.clone(),
        on_merged,
    ));
    let checkpointer = tokio::spawn(checkpoint::checkpoint_task(db.clone()));
    let mut w = Writer {
        db,
        sessions: HashMap::new(),
        active: 0,
        staged_rows: [1, 1],
        in_flight: None,
        ended: Vec::new(),
        last_compaction: Instant::now(),
        merge: merge_tx,
    };
    // What a previous run staged goes into session_chunks before anything new is taken.
    w.compact_all().await;
    w.queue_unmerged().await;
    let mut ops: Vec<WriteOp> = Vec::with_capacity(MAX_GROUP);
    let mut stopping = false;
    while !stopping {
        let due = w.last_compaction + compact_every;
        tokio::select! {
            // A prepared compaction is applied before the next group (it frees the
            // staging table it read).
            biased;
            prepared = in_flight(&mut w.in_flight) => {
                w.in_flight = None;
                w.finish_compaction(prepared).await;
            }
            op = rx.recv() => match op {
                None => break,
                Some(op) => ops.push(op),
            },
            _ = tokio::time::sleep_until(due.into()) => {}
        }
        while ops.len() < MAX_GROUP {
            match rx.try_recv() {
                Ok(op) => ops.push(op),
                Err(_) => break,
            }
        }
        if let Some(pos) = ops.iter().position(|o| matches!(o, WriteOp::Stop)) {
            stopping = true;
            ops.truncate(pos);
        }
        let mut settles = Vec::new();
        let group: Vec<WriteOp> = std::mem::take(&mut ops)
            .into_iter()
            .filter_map(|op| match op {
                WriteOp::Settle(reply) => {
                    settles.push(reply);
                    None
                }
                op => Some(op),
            })
            .collect();
        if !group.is_empty() {
            w.commit_group(group).await;
        }
        if !settles.is_empty() {
            w.compact_all().await;
            for reply in settles {
                let _ = w.merge.send(MergeMsg::Settle(reply));
            }
        } else if w.staged_rows[w.active] >= COMPACT_ROWS
            || w.last_compaction.elapsed() >= compact_every
        {
            w.start_compaction();
        }
    }
    // Ops queued after Stop are dropped: their senders see a closed channel (not acked).
    rx.close();
    if let Some(h) = w.in_flight.take() {
        h.abort();
    }
    checkpointer.abort();
    stop_merging.store(true, Ordering::Relaxed);
    drop(w);
    let _ = merger.await;
}

impl Writer {
    async fn commit_group(&mut self, group: Vec<WriteOp>) {
        let mut replies = Vec::with_capacity(group.len());
        let (t, ops) = (Instant::now(), group.len());
        let mut tx = match self.db.begin_write().await {
            Ok(tx) => tx,
            Err(e) => {
                tracing::error!(error = %e, "ingest transaction not started; nothing acknowledged");
                for op in group {
                    if let Some(r) = unanswered(op) {
                        r.fail(e.is_storage_full());
                    }
                }
                return;
            }
        };
        let mut staged_now = 0usize;
        let mut ended_now = Vec::new();
        let result = self
            .apply(
                &mut tx,
                group,
                &mut replies,
                &mut staged_now,
                &mut ended_now,
            )
            .await;
        let result = match result {
            Ok(()) => tx.commit().await.map_err(StoreError::from),
            Err(e) => {
                let _ = tx.rollback().await;
                Err(e)
            }
        };
        match result {
            Ok(()) => {
                tracing::trace!(
                    ops,
                    staged = staged_now,
                    ms = t.elapsed().as_secs_f64() * 1e3,
                    "group committed"
                );
                self.staged_rows[self.active] += staged_now;
                self.ended.extend(ended_now.into_iter().map(|id| (id, 0)));
                for r in replies {
                    r.send();
                }
            }
            Err(e) => {
                tracing::error!(error = %e, "ingest commit failed; nothing of it acknowledged");
                // The cache was updated as the group was applied; what it says may now be
                // ahead of the database. Drop it: it reloads from what is committed.
                self.sessions.clear();
                let full = e.is_storage_full();
                for r in replies {
                    r.fail(full);
                }
            }
        }
    }

    /// Applies a group inside `tx`; on error the rest of the group gets failing replies.
    async fn apply(
        &mut self,
        tx: &mut Tx,
        group: Vec<WriteOp>,
        replies: &mut Vec<Reply>,
        staged_now: &mut usize,
        ended_now: &mut Vec<Uuid>,
    ) -> Result<()> {
        // Starts first (a batch in the group may belong to a session started in it), ends
        // last (an agent sends its end only after its batches were acknowledged, but a
        // second connection of the same session could race).
        let mut starts = Vec::new();
        let mut batches = Vec::new();
        let mut ends = Vec::new();
        for op in group {
            match op {
                WriteOp::Start { .. } => starts.push(op),
                WriteOp::Batch { .. } => batches.push(op),
                WriteOp::End { .. } => ends.push(op),
                WriteOp::Settle(_) | WriteOp::Stop => {}
            }
        }
        let mut rows: Vec<StagedRow> = Vec::new();
        if !starts.is_empty()
            && let Err(e) = self.apply_starts(tx, starts, replies).await
        {
            for op in batches.into_iter().chain(ends) {
                if let Some(r) = unanswered(op) {
                    replies.push(r);
                }
            }
            return Err(e);
        }
        let mut ops = batches.into_iter().chain(ends);
        while let Some(op) = ops.next() {
            let step = self.apply_one(tx, op, replies, &mut rows, ended_now).await;
            if let Err(e) = step {
                // Give every op not yet answered a reply so its sender hears the failure.
                for op in ops {
                    if let Some(r) = unanswered(op) {
                        replies.push(r);
                    }
                }
                return Err(e);
            }
        }
        match self.db.backend() {
            Backend::Sqlite => {
                insert_staged(tx, self.active, &rows).await?;
                *staged_now += rows.len();
            }
            // PostgreSQL: straight into `session_chunks`, one chunk per batch. Its B-tree
            // costs no page rewrite per session as SQLite's does, and the primary key is a
            // duplicate record every instance shares: a batch that another instance stored
            // (an agent that moved there and back) stays stored once. The staging tables
            // stay empty, so compactions find nothing; merges at a session's end still run.
            Backend::Postgres => {
                let chunks: Vec<ChunkRow> = rows
                    .into_iter()
                    .map(|r| ChunkRow {
                        session: r.session,
                        seq_first: r.seq,
                        seq_last: r.seq,
                        t_first_us: r.meta.t_first_us,
                        t_last_us: r.meta.t_last_us,
                        n: r.meta.n,
                        data: r.data,
                        batch_sizes: None,
                    })
                    .collect();
                insert_chunks_with(
                    tx,
                    &chunks,
                    " ON CONFLICT (session_id, seq_first) DO NOTHING",
                    Backend::Postgres,
                )
                .await?;
            }
        }
        Ok(())
    }

    /// A group's session starts (all of its `Start` ops), in three statements
    /// ([`apply_starts`]); every op gets its reply, also on error.
    async fn apply_starts(
        &mut self,
        tx: &mut Tx,
        starts: Vec<WriteOp>,
        replies: &mut Vec<Reply>,
    ) -> Result<()> {
        let starts: Vec<_> = starts
            .into_iter()
            .filter_map(|op| match op {
                WriteOp::Start {
                    start,
                    device,
                    patient,
                    protocol_version,
                    reply,
                } => Some((start, device, patient, protocol_version, reply)),
                _ => None,
            })
            .collect();
        let reqs: Vec<StartRequest<'_>> = starts
            .iter()
            .map(
                |(start, device, patient, protocol_version, _)| StartRequest {
                    start,
                    device: *device,
                    patient: *patient,
                    protocol_version: *protocol_version,
                },
            )
            .collect();
        let outcomes = apply_starts(tx, &reqs, self.db.backend()).await;
        drop(reqs);
        let outcomes = match outcomes {
            Ok(o) => o,
            Err(e) => {
                replies.extend(
                    starts
                        .into_iter()
                        .map(|(.., reply)| Reply::Start(reply, StartOutcome::Foreign)),
                );
                return Err(e);
            }
        };
        for ((start, device, _, _, reply), (o, created)) in starts.into_iter().zip(outcomes) {
            if created {
                self.sessions.insert(
                    start.session_id,
                    LiveSession {
                        device,
                        ended: false,
                        stored: SeqRanges::default(),
                        staged: HashMap::new(),
                        touched: Instant::now(),
                    },
                );
            } else {
                // A session started again is an agent that reconnected, perhaps after
                // sending to another instance meanwhile: what this one cached of it may
                // be behind the database; it is loaded afresh at its next batch. (The
                // starts of a group are applied before its batches, so no batch of it is
                // in the group's rows yet.)
                self.sessions.remove(&start.session_id);
            }
            replies.push(Reply::Start(reply, o));
        }
        Ok(())
    }

    async fn apply_one(
        &mut self,
        tx: &mut Tx,
        op: WriteOp,
        replies: &mut Vec<Reply>,
        rows: &mut Vec<StagedRow>,
        ended_now: &mut Vec<Uuid>,
    ) -> Result<()> {
        match op {
            WriteOp::Start { .. } => self.apply_starts(tx, vec![op], replies).await,
            WriteOp::Batch {
                session,
                device,
                seq,
                meta,
                data,
                reply,
            } => match self.decide_batch(tx, session, device, seq, meta).await {
                Ok(o) => {
                    if o == BatchOutcome::Stored
                        && let Ok(seq_i) = i64::try_from(seq)
                    {
                        rows.push(StagedRow {
                            session: session.to_string(),
                            seq: seq_i,
                            meta,
                            data,
                        });
                    }
                    replies.push(Reply::Batch(reply, o));
                    Ok(())
                }
                Err(e) => {
                    replies.push(Reply::Batch(reply, BatchOutcome::NotWritable));
                    Err(e)
                }
            },
            WriteOp::End {
                session,
                device,
                ended_at_ms,
                last_seq,
                reply,
            } => match self
                .decide_end(tx, session, device, ended_at_ms, last_seq)
                .await
            {
                Ok((o, newly)) => {
                    if newly {
                        ended_now.push(session);
                    }
                    replies.push(Reply::End(reply, o));
                    Ok(())
                }
                Err(e) => {
                    replies.push(Reply::End(reply, EndOutcome::NotYours));
                    Err(e)
                }
            },
            WriteOp::Settle(_) | WriteOp::Stop => Ok(()),
        }
    }

    /// The cached state of `session`, loaded from the database if needed; `None` if there
    /// is no such session.
    async fn load(&mut self, tx: &mut Tx, session: Uuid) -> Result<Option<&mut LiveSession>> {
        use std::collections::hash_map::Entry;
        let s = match self.sessions.entry(session) {
            Entry::Occupied(e) => e.into_mut(),
            Entry::Vacant(v) => {
                let Some(s) = load_session(tx, session).await? else {
                    return Ok(None);
                };
                v.insert(s)
            }
        };
        s.touched = Instant::now();
        Ok(Some(s))
    }

    async fn decide_batch(
        &mut self,
        tx: &mut Tx,
        session: Uuid,
        device: Uuid,
        seq: u64,
        meta: BatchMeta,
    ) -> Result<BatchOutcome> {
        let Ok(seq_i) = i64::try_from(seq) else {
            return Ok(BatchOutcome::NotWritable);
        };
        let active = self.active;
        let Some(s) = self.load(tx, session).await? else {
            return Ok(BatchOutcome::NotWritable);
        };
        if s.device != device {
            return Ok(BatchOutcome::NotWritable);
        }
        if s.stored.contains(seq) {
            if let Some((staged, _)) = s.staged.get(&seq) {
                return Ok(if *staged == meta {
                    BatchOutcome::Duplicate
                } else {
                    BatchOutcome::Conflict
                });
            }
            // Stored before the last compaction: compare with its chunk.
            return stored_outcome(tx, session, seq_i, meta).await;
        }
        if s.ended {
            return Ok(BatchOutcome::NotWritable);
        }
        s.stored.insert(seq);
        s.staged.insert(seq, (meta, active));
        Ok(BatchOutcome::Stored)
    }

    async fn decide_end(
        &mut self,
        tx: &mut Tx,
        session: Uuid,
        device: Uuid,
        ended_at_ms: i64,
        last_seq: Option<u64>,
    ) -> Result<(EndOutcome, bool)> {
        let Some(s) = self.load(tx, session).await? else {
            return Ok((EndOutcome::NotYours, false));
        };
        if s.device != device {
            return Ok((EndOutcome::NotYours, false));
        }
        if let Some(last) = last_seq {
            let missing = s.stored.missing(last, MAX_MISSING_LISTED);
            if !missing.is_empty() {
                return Ok((EndOutcome::Incomplete(missing), false));
            }
        }
        if s.ended {
            return Ok((EndOutcome::Ended, false));
        }
        sqlx::query("UPDATE sessions SET ended_at_ms = $1 WHERE id = $2 AND ended_at_ms IS NULL")
            .bind(ended_at_ms)
            .bind(session.to_string())
            .execute(&mut **tx)
            .await?;
        s.ended = true;
        Ok((EndOutcome::Ended, true))
    }

    /// Queues the ended sessions whose chunks were never merged (the server stopped first).
    async fn queue_unmerged(&mut self) {
        match self.db.unmerged_sessions().await {
            Ok(ids) => {
                if !ids.is_empty() {
                    tracing::info!(sessions = ids.len(), "resuming merges of ended sessions");
                }
                for id in ids {
                    let _ = self.merge.send(MergeMsg::Session(id));
                }
            }
            Err(e) => tracing::error!(error = %e, "cannot list sessions awaiting merge"),
        }
    }
}

/// The reply of an op that was not applied (its group failed before reaching it).
fn unanswered(op: WriteOp) -> Option<Reply> {
    match op {
        WriteOp::Start { reply, .. } => Some(Reply::Start(reply, StartOutcome::Foreign)),
        WriteOp::Batch { reply, .. } => Some(Reply::Batch(reply, BatchOutcome::NotWritable)),
        WriteOp::End { reply, .. } => Some(Reply::End(reply, EndOutcome::NotYours)),
        WriteOp::Settle(_) | WriteOp::Stop => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::now_ms;

    // ----- the writer on a real SQLite file -----

    use telearm_wire::Side;

    const LONG: Duration = Duration::from_secs(3600);

    struct Fixture {
        db: Db,
        device: Uuid,
        patient: Uuid,
        _dir: tempfile::TempDir,
    }

    async fn fixture(max_bytes: Option<u64>) -> Fixture {
        let dir = tempfile::tempdir().unwrap();
        let db = Db::open_with_limit(&dir.path().join("w.db"), max_bytes)
            .await
            .unwrap();
        let user = db
            .create_user("doc", "Doc", crate::store::Role::Physician, "x")
            .await
            .unwrap();
        let patient = db.create_patient(user, "Ana", None, "").await.unwrap().id;
        db.create_pairing_code("code", patient, user, now_ms() + 60_000)
            .await
            .unwrap();
        let device = db
            .redeem_pairing_code("code", "board", "token")
            .await
            .unwrap()
            .unwrap()
            .id;
        Fixture {
            db,
            device,
            patient,
            _dir: dir,
        }
    }

    fn batch(seq: u64) -> Vec<Sample> {
        (0..10)
            .map(|i| {
                let k = seq as i64 * 10 + i;
                Sample {
                    t_us: k * 10_000,
                    angles_deg: [0.5 * k as f32, 0.0, 0.0, 90.0, 0.0, 0.0, 0.0],
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                }
            })
            .collect()
    }

    async fn start(w: &IngestWriter, f: &Fixture) -> Uuid {
        let id = Uuid::new_v4();
        let s = SessionStart {
            session_id: id,
            side: Side::Right,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: now_ms(),
            sample_rate_hz: 100.0,
            calibration_quality: 0.9,
        };
        let o = w
            .start_session(s, f.device, f.patient, telearm_wire::PROTOCOL_VERSION)
            .await
            .unwrap();
        assert_eq!(o.await.unwrap().unwrap(), StartOutcome::Open);
        id
    }

    async fn put(
        w: &IngestWriter,
        f: &Fixture,
        sid: Uuid,
        seq: u64,
        s: &[Sample],
    ) -> Result<BatchOutcome> {
        w.store_batch(sid, f.device, seq, s).await?.await.unwrap()
    }

    async fn end(w: &IngestWriter, f: &Fixture, sid: Uuid, last: Option<u64>) -> EndOutcome {
        w.end_session(sid, f.device, now_ms(), last)
            .await
            .unwrap()
            .await
            .unwrap()
            .unwrap()
    }

    async fn count(db: &Db, sql: &'static str, sid: Uuid) -> i64 {
        sqlx::query_scalar(sql)
            .bind(sid.to_string())
            .fetch_one(&db.read)
            .await
            .unwrap()
    }

    const STAGED: &str = "SELECT (SELECT COUNT(*) FROM live_batches_a WHERE session_id = $1) + (SELECT COUNT(*) FROM live_batches_b WHERE session_id = $1)";
    const CHUNKS: &str = "SELECT COUNT(*) FROM session_chunks WHERE session_id = $1";

    #[tokio::test]
    async fn duplicates_and_conflicts_are_told_apart_staged_and_compacted() {
        let f = fixture(None).await;
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG, None);
        let sid = start(&w, &f).await;
        for seq in 0..3 {
            assert_eq!(
                put(&w, &f, sid, seq, &batch(seq)).await.unwrap(),
                BatchOutcome::Stored
            );
        }
        // Staged, not compacted (the interval is an hour): reads see them all the same.
        assert_eq!(count(&f.db, STAGED, sid).await, 3);
        let staged_read = f.db.samples(sid).await.unwrap();
        assert_eq!(staged_read.len(), 30);
        let mut shorter = batch(1);
        shorter.pop();
        let mut shifted = batch(2);
        shifted[0].t_us += 1;
        let check = async |expect_dup, expect_conflict| {
            assert_eq!(put(&w, &f, sid, 1, &batch(1)).await.unwrap(), expect_dup);
            assert_eq!(
                put(&w, &f, sid, 1, &shorter).await.unwrap(),
                expect_conflict
            );
            assert_eq!(
                put(&w, &f, sid, 2, &shifted).await.unwrap(),
                expect_conflict
            );
        };
        check(BatchOutcome::Duplicate, BatchOutcome::Conflict).await;
        // Another device's batch for this session is refused.
        let o = w
            .store_batch(sid, Uuid::new_v4(), 3, &batch(3))
            .await
            .unwrap();
        assert_eq!(o.await.unwrap().unwrap(), BatchOutcome::NotWritable);
        w.settle().await.unwrap();
        assert_eq!(count(&f.db, STAGED, sid).await, 0);
        // The three consecutive batches became one chunk that records their sizes.
        assert_eq!(count(&f.db, CHUNKS, sid).await, 1);
        let sizes: Vec<u8> =
            sqlx::query_scalar("SELECT batch_sizes FROM session_chunks WHERE session_id = $1")
                .bind(sid.to_string())
                .fetch_one(&f.db.read)
                .await
                .unwrap();
        assert_eq!(chunk::decode_batch_sizes(&sizes).unwrap(), vec![10, 10, 10]);
        // Same answers once the batches live in session_chunks (the shorter batch 1 and
        // the shifted batch 2 lie within the chunk's time range: only the sizes tell).
        check(BatchOutcome::Duplicate, BatchOutcome::Conflict).await;
        assert_eq!(f.db.samples(sid).await.unwrap(), staged_read);
        assert_eq!(
            staged_read.iter().map(|s| s.t_us).collect::<Vec<_>>(),
            (0..30).map(|k| k * 10_000).collect::<Vec<_>>()
        );
        w.stop().await;
        task.await.unwrap();
    }

    #[tokio::test]
    async fn an_end_lists_the_gaps_then_ends_and_the_session_is_merged() {
        let f = fixture(None).await;
        // The hook records the sessions it is called with, after their merge.
        let merged = Arc::new(std::sync::Mutex::new(Vec::new()));
        let seen = merged.clone();
        let hook: OnMerged = Arc::new(move |db: Db, id| {
            let seen = seen.clone();
            Box::pin(async move {
                let unmerged = db.unmerged_sessions().await.unwrap();
                seen.lock().unwrap().push((id, unmerged.contains(&id)));
            })
        });
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG, Some(hook));
        let sid = start(&w, &f).await;
        for seq in [0, 1, 3, 5] {
            put(&w, &f, sid, seq, &batch(seq)).await.unwrap();
        }
        assert_eq!(
            end(&w, &f, sid, Some(6)).await,
            EndOutcome::Incomplete(vec![2, 4, 6])
        );
        let o = w
            .end_session(sid, Uuid::new_v4(), now_ms(), None)
            .await
            .unwrap();
        assert_eq!(o.await.unwrap().unwrap(), EndOutcome::NotYours);
        for seq in [2, 4, 6] {
            put(&w, &f, sid, seq, &batch(seq)).await.unwrap();
        }
        let before = f.db.samples(sid).await.unwrap();
        assert_eq!(end(&w, &f, sid, Some(6)).await, EndOutcome::Ended);
        assert!(
            f.db.session(sid)
                .await
                .unwrap()
                .unwrap()
                .ended_at_ms
                .is_some()
        );
        // Ended: again is fine, new batches are not.
        assert_eq!(end(&w, &f, sid, Some(6)).await, EndOutcome::Ended);
        assert_eq!(
            put(&w, &f, sid, 7, &batch(7)).await.unwrap(),
            BatchOutcome::NotWritable
        );
        w.settle().await.unwrap();
        // One deflated chunk of 70 samples, the same samples, the hook called. (The staged
        // batches became one plain chunk at the compaction; the merge deflates it.)
        assert_eq!(count(&f.db, CHUNKS, sid).await, 1);
        let data: Vec<u8> =
            sqlx::query_scalar("SELECT data FROM session_chunks WHERE session_id = $1")
                .bind(sid.to_string())
                .fetch_one(&f.db.read)
                .await
                .unwrap();
        assert!(chunk::is_compressed(&data));
        assert_eq!(f.db.samples(sid).await.unwrap(), before);
        assert!(f.db.unmerged_sessions().await.unwrap().is_empty());
        // The hook ran once, after the merge, and before settle returned.
        assert_eq!(*merged.lock().unwrap(), [(sid, false)]);
        // A resend of an acknowledged batch is still a duplicate inside the merged chunk.
        assert_eq!(
            put(&w, &f, sid, 4, &batch(4)).await.unwrap(),
            BatchOutcome::Duplicate
        );
        let mut late = batch(4);
        late[9].t_us = 1_000_000_000;
        assert_eq!(
            put(&w, &f, sid, 4, &late).await.unwrap(),
            BatchOutcome::Conflict
        );
        w.stop().await;
        task.await.unwrap();
    }

    #[tokio::test]
    async fn a_restarted_writer_compacts_what_was_staged_and_resumes_merges() {
        let f = fixture(None).await;
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG, None);
        let sid = start(&w, &f).await;
        for seq in 0..4 {
            put(&w, &f, sid, seq, &batch(seq)).await.unwrap();
        }
        let open = start(&w, &f).await;
        put(&w, &f, open, 0, &batch(0)).await.unwrap();
        assert_eq!(end(&w, &f, sid, Some(3)).await, EndOutcome::Ended);
        let before = f.db.samples(sid).await.unwrap();
        // Stopped before any compaction or merge (as after a crash: all of it is durable).
        w.stop().await;
        task.await.unwrap();
        assert_eq!(count(&f.db, STAGED, sid).await, 4);
        assert_eq!(f.db.unmerged_sessions().await.unwrap(), vec![sid]);

        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG, None);
        w.settle().await.unwrap();
        assert_eq!(count(&f.db, STAGED, sid).await, 0);
        assert_eq!(count(&f.db, CHUNKS, sid).await, 1);
        assert_eq!(f.db.samples(sid).await.unwrap(), before);
        assert!(f.db.unmerged_sessions().await.unwrap().is_empty());
        // The open session goes on where it was, its stored batch known as stored.
        assert_eq!(
            put(&w, &f, open, 0, &batch(0)).await.unwrap(),
            BatchOutcome::Duplicate
        );
        assert_eq!(
            put(&w, &f, open, 1, &batch(1)).await.unwrap(),
            BatchOutcome::Stored
        );
        assert_eq!(end(&w, &f, open, Some(1)).await, EndOutcome::Ended);
        w.stop().await;
        task.await.unwrap();
    }

    #[tokio::test]
    async fn a_failed_commit_acknowledges_nothing_and_the_writer_still_knows_what_is_stored() {
        // A database limited to 256 KiB fills after a few hundred batches (SQLITE_FULL).
        let f = fixture(Some(256 * 1024)).await;
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG, None);
        let sid = start(&w, &f).await;
        let mut acked = Vec::new();
        let mut full_at = None;
        for seq in 0..10_000u64 {
            match put(&w, &f, sid, seq, &batch(seq)).await {
                Ok(BatchOutcome::Stored) => acked.push(seq),
                Ok(o) => panic!("batch {seq}: {o:?}"),
                Err(e) => {
                    assert!(e.is_storage_full(), "{e}");
                    full_at = Some(seq);
                    break;
                }
            }
        }
        let full_at = full_at.expect("the size limit was never reached");
        // The failed group dropped the writer's cache; what it reloads says the same as
        // before: acknowledged batches are duplicates (from the staging table), the refused one
        // is still not stored.
        assert_eq!(
            put(&w, &f, sid, 0, &batch(0)).await.unwrap(),
            BatchOutcome::Duplicate
        );
        let last = *acked.last().unwrap();
        assert_eq!(
            put(&w, &f, sid, last, &batch(last)).await.unwrap(),
            BatchOutcome::Duplicate
        );
        assert!(
            put(&w, &f, sid, full_at, &batch(full_at))
                .await
                .unwrap_err()
                .is_storage_full()
        );
        assert_eq!(
            end(&w, &f, sid, Some(full_at)).await,
            EndOutcome::Incomplete(vec![full_at])
        );
        assert_eq!(f.db.samples(sid).await.unwrap().len(), acked.len() * 10);
        w.stop().await;
        task.await.unwrap();
    }
}
