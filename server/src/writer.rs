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
//! [`MERGED_CHUNK_SAMPLES`] and computing its ROM happen afterwards in a background task,
//! so that many sessions ending in the same second cost the agents nothing; the column
//! `sessions.chunks_merged_at_ms` says which sessions are done, and a restart resumes the
//! rest.
//!
//! Size: over 800 lines holding five concerns (group commit, duplicate cache, compaction,
//! ends, merges); splitting them is issue 17 part 1, still open.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use sqlx::Row;
use telearm_wire::{Sample, SessionStart};
use tokio::sync::{mpsc, oneshot};
use uuid::Uuid;

use crate::chunk;
use crate::store::{Backend, Db, Result, StoreError, now_ms};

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
    /// ended sessions whose merge had not happened.
    pub fn start(db: Db) -> (IngestWriter, tokio::task::JoinHandle<()>) {
        IngestWriter::start_with(db, COMPACT_EVERY)
    }

    /// [`IngestWriter::start`] compacting every `compact_every` instead of
    /// [`COMPACT_EVERY`] (tests keep batches staged with a long interval).
    pub fn start_with(
        db: Db,
        compact_every: Duration,
    ) -> (IngestWriter, tokio::task::JoinHandle<()>) {
        let (tx, rx) = mpsc::channel(4 * MAX_GROUP);
        let handle = tokio::spawn(writer_task(db, rx, compact_every));
        (IngestWriter { tx }, handle)
    }

    async fn send(&self, op: WriteOp) -> Result<()> {
        self.tx
            .send(op)
            .await
            .map_err(|_| StoreError::WriterStopped)
    }

    /// Opens a session (idempotent for the same device).
    pub async fn start_session(
        &self,
        start: SessionStart,
        device: Uuid,
        patient: Uuid,
    ) -> Result<oneshot::Receiver<Result<StartOutcome>>> {
        let (reply, rx) = oneshot::channel();
        self.send(WriteOp::Start {
            start,
            device,
            patient,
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

// ----- stored sequence numbers -----

/// A set of sequence numbers as sorted, disjoint, non-adjacent inclusive ranges: a session
/// streamed without loss is one range whatever its length.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
struct SeqRanges(Vec<(u64, u64)>);

impl SeqRanges {
    /// Index of the first range whose end is >= `seq`.
    fn find(&self, seq: u64) -> usize {
        self.0.partition_point(|&(_, last)| last < seq)
    }

    fn contains(&self, seq: u64) -> bool {
        self.0.get(self.find(seq)).is_some_and(|&(f, _)| f <= seq)
    }

    /// Adds `first..=last` (may overlap or touch existing ranges).
    fn insert_range(&mut self, first: u64, last: u64) {
        // Fast path: appending right after (or beyond) the last range.
        if let Some(end) = self.0.last_mut() {
            if end.1.checked_add(1) == Some(first) {
                end.1 = last.max(end.1);
                return;
            }
            if end.1 < first {
                self.0.push((first, last));
                return;
            }
        } else {
            self.0.push((first, last));
            return;
        }
        // General case: merge every range that overlaps or touches [first, last].
        let lo = self
            .0
            .partition_point(|&(_, l)| l.saturating_add(1) < first);
        let hi = self
            .0
            .partition_point(|&(f, _)| f <= last.saturating_add(1));
        let (mut f, mut l) = (first, last);
        for &(a, b) in &self.0[lo..hi] {
            f = f.min(a);
            l = l.max(b);
        }
        self.0.splice(lo..hi, [(f, l)]);
    }

    fn insert(&mut self, seq: u64) {
        self.insert_range(seq, seq);
    }

    /// The numbers of `0..=last_seq` not in the set, lowest first, at most `limit`.
    fn missing(&self, last_seq: u64, limit: usize) -> Vec<u64> {
        let mut out = Vec::new();
        let mut next: u64 = 0;
        for &(f, l) in &self.0 {
            while next < f && next <= last_seq {
                if out.len() == limit {
                    return out;
                }
                out.push(next);
                next += 1;
            }
            if next > last_seq {
                return out;
            }
            next = next.max(l.saturating_add(1));
        }
        while next <= last_seq && out.len() < limit {
            out.push(next);
            next += 1;
        }
        out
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

async fn writer_task(db: Db, mut rx: mpsc::Receiver<WriteOp>, compact_every: Duration) {
    let (merge_tx, merge_rx) = mpsc::unbounded_channel();
    let stop_merging = Arc::new(AtomicBool::new(false));
    let merger = tokio::spawn(merge_task(db.clone(), merge_rx, stop_merging.clone()));
    let checkpointer = tokio::spawn(checkpoint_task(db.clone()));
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
        let mut ops = starts.into_iter().chain(batches).chain(ends);
        let mut rows: Vec<StagedRow> = Vec::new();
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

    async fn apply_one(
        &mut self,
        tx: &mut Tx,
        op: WriteOp,
        replies: &mut Vec<Reply>,
        rows: &mut Vec<StagedRow>,
        ended_now: &mut Vec<Uuid>,
    ) -> Result<()> {
        match op {
            WriteOp::Start {
                start,
                device,
                patient,
                reply,
            } => match apply_start(tx, &start, device, patient).await {
                Ok((o, created)) => {
                    // A session started again is an agent that reconnected, perhaps after
                    // sending to another instance meanwhile: what this one cached of it may
                    // be behind the database; it is loaded afresh at its next batch (unless
                    // this group already holds batches of it, which the cache then knows).
                    if !created {
                        let sid = start.session_id.to_string();
                        if !rows.iter().any(|r| r.session == sid) {
                            self.sessions.remove(&start.session_id);
                        }
                    }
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
                    }
                    replies.push(Reply::Start(reply, o));
                    Ok(())
                }
                Err(e) => {
                    replies.push(Reply::Start(reply, StartOutcome::Foreign));
                    Err(e)
                }
            },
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

    /// Starts preparing a compaction unless one is in flight: the active staging table is
    /// switched (new batches go to the other, which is empty) and the previous one is read
    /// and encoded into per-session chunks in a task of its own. A table whose compaction
    /// failed is retried before switching again.
    fn start_compaction(&mut self) {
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
    async fn finish_compaction(&mut self, prepared: Result<Prepared>) {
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
    async fn compact_all(&mut self) {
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
    fn after_compaction(&mut self) {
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

struct StagedRow {
    session: String,
    seq: i64,
    meta: BatchMeta,
    data: Vec<u8>,
}

/// Rows per multi-row insert (6 bound values each, far below SQLite's 32766 limit).
const INSERT_ROWS: usize = 1000;

/// `head VALUES (?, ..), (?, ..), ...` (SQLite) or `head VALUES ($1, ..), ($k, ..), ...`
/// (PostgreSQL, which has no `?`): `rows` rows of `columns` placeholders. SQLite is given
/// anonymous `?`: binding a numbered `$N` makes sqlx ask SQLite for each parameter's name,
/// a linear search, so a 6000-parameter insert cost O(n^2) (a third of the server's CPU at
/// 1000 agents, measured with perf).
fn multi_row_insert(head: &str, columns: usize, rows: usize, backend: Backend) -> String {
    use std::fmt::Write;
    let mut sql = format!("{head} VALUES ");
    for r in 0..rows {
        sql.push_str(if r == 0 { "(" } else { ", (" });
        for c in 0..columns {
            let sep = if c == 0 { "" } else { ", " };
            // Writing to a String cannot fail.
            let _ = match backend {
                Backend::Sqlite => write!(sql, "{sep}?"),
                Backend::Postgres => write!(sql, "{sep}${}", r * columns + c + 1),
            };
        }
        sql.push(')');
    }
    sql
}

/// Inserts chunk rows into `session_chunks`, [`INSERT_ROWS`] per statement (the
/// compaction's chunks and an ended session's merged ones).
async fn insert_chunks(tx: &mut Tx, chunks: &[ChunkRow], backend: Backend) -> Result<()> {
    insert_chunks_with(tx, chunks, "", backend).await
}

/// [`insert_chunks`] with `tail` after the values (a constant `ON CONFLICT` clause).
async fn insert_chunks_with(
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

async fn insert_staged(tx: &mut Tx, table: usize, rows: &[StagedRow]) -> Result<()> {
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
struct Prepared {
    table: usize,
    rows: u64,
    chunks: Vec<ChunkRow>,
}

/// One row of `session_chunks`.
struct ChunkRow {
    session: String,
    seq_first: i64,
    seq_last: i64,
    t_first_us: i64,
    t_last_us: i64,
    n: i64,
    data: Vec<u8>,
    /// [`chunk::encode_batch_sizes`] of the batches it holds (`None`: one batch).
    batch_sizes: Option<Vec<u8>>,
}

/// Consecutive batches of one session gathered into one chunk. The compaction (staged
/// batches -> per-second chunks) and the merge of an ended session (those chunks ->
/// chunks of [`MERGED_CHUNK_SAMPLES`]) build their chunks by the same rule: a part joins
/// the run before it when it is the same session's next seq and the run stays within
/// [`MERGED_CHUNK_SAMPLES`]; a gap in the seqs always starts a new run, so a missing batch
/// can never be mistaken for stored.
struct Run {
    session: String,
    seq_first: i64,
    seq_last: i64,
    /// Parts (staged batches or stored chunks) gathered.
    parts: u64,
    samples: Vec<Sample>,
    /// Sample count per batch; `None` once a part without that record joined.
    sizes: Option<Vec<u64>>,
    /// Whether every part was already deflated.
    deflated: bool,
}

/// One part of a run: a staged batch, or a stored chunk of several batches.
struct Part {
    seq_first: i64,
    seq_last: i64,
    samples: Vec<Sample>,
    sizes: Option<Vec<u64>>,
    deflated: bool,
}

/// Appends `part` of `session` (parts come in (session, seq) order) to the last run, or
/// starts a new one (see [`Run`]).
fn push_part(runs: &mut Vec<Run>, session: &str, part: Part) {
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
    fn from_run(run: &Run) -> Option<ChunkRow> {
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
async fn prepare_compaction(db: Db, table: usize) -> Result<Prepared> {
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
async fn apply_compaction(db: &Db, p: &Prepared) -> Result<()> {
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

async fn load_session(tx: &mut Tx, session: Uuid) -> Result<Option<LiveSession>> {
    let sid = session.to_string();
    let Some(row) = sqlx::query("SELECT device_id, ended_at_ms FROM sessions WHERE id = $1")
        .bind(&sid)
        .fetch_optional(&mut **tx)
        .await?
    else {
        return Ok(None);
    };
    let device: String = row.try_get("device_id")?;
    let device = Uuid::parse_str(&device).map_err(|_| StoreError::Corrupt("sessions.device_id"))?;
    let ended: Option<i64> = row.try_get("ended_at_ms")?;
    let mut stored = SeqRanges::default();
    let chunks = sqlx::query(
        "SELECT seq_first, seq_last FROM session_chunks WHERE session_id = $1 ORDER BY seq_first",
    )
    .bind(&sid)
    .fetch_all(&mut **tx)
    .await?;
    for r in &chunks {
        let (f, l) = (
            r.try_get::<i64, _>("seq_first")?,
            r.try_get::<i64, _>("seq_last")?,
        );
        let (Ok(f), Ok(l)) = (u64::try_from(f), u64::try_from(l)) else {
            return Err(StoreError::Corrupt("session_chunks.seq_first"));
        };
        stored.insert_range(f, l);
    }
    let mut staged = HashMap::new();
    for (table, name) in STAGE.iter().enumerate() {
        // A full scan, but of a table holding about a second of batches.
        let sql = format!(
            "SELECT seq, n_samples, t_first_us, t_last_us FROM {name} WHERE session_id = $1"
        );
        let rows = sqlx::query(sqlx::AssertSqlSafe(sql))
            .bind(&sid)
            .fetch_all(&mut **tx)
            .await?;
        for r in &rows {
            let seq = u64::try_from(r.try_get::<i64, _>("seq")?)
                .map_err(|_| StoreError::Corrupt("staged seq"))?;
            stored.insert(seq);
            let meta = BatchMeta {
                n: r.try_get("n_samples")?,
                t_first_us: r.try_get("t_first_us")?,
                t_last_us: r.try_get("t_last_us")?,
            };
            staged.insert(seq, (meta, table));
        }
    }
    Ok(Some(LiveSession {
        device,
        ended: ended.is_some(),
        stored,
        staged,
        touched: Instant::now(),
    }))
}

/// Duplicate or conflict for a batch whose seq lies in a stored chunk: the same sample
/// count and first and last time as the batch stored under that seq.
async fn stored_outcome(
    tx: &mut Tx,
    session: Uuid,
    seq: i64,
    meta: BatchMeta,
) -> Result<BatchOutcome> {
    let existing = sqlx::query(
        "SELECT seq_first, seq_last, n_samples, t_first_us, t_last_us, data, batch_sizes
         FROM session_chunks WHERE session_id = $1 AND seq_first <= $2 ORDER BY seq_first DESC LIMIT 1",
    )
    .bind(session.to_string())
    .bind(seq)
    .fetch_optional(&mut **tx)
    .await?;
    let Some(e) = existing else {
        return Err(StoreError::Corrupt(
            "session_chunks (a stored seq has no chunk)",
        ));
    };
    let first: i64 = e.try_get("seq_first")?;
    let last: i64 = e.try_get("seq_last")?;
    let cf: i64 = e.try_get("t_first_us")?;
    let cl: i64 = e.try_get("t_last_us")?;
    if seq > last {
        return Err(StoreError::Corrupt(
            "session_chunks (a stored seq has no chunk)",
        ));
    }
    let stored = if first == last {
        Some(BatchMeta {
            n: e.try_get("n_samples")?,
            t_first_us: cf,
            t_last_us: cl,
        })
    } else if let Some(sizes) = e.try_get::<Option<Vec<u8>>, _>("batch_sizes")? {
        // The batch's slice of the chunk: after the samples of the batches before it.
        let sizes = chunk::decode_batch_sizes(&sizes)?;
        let k = usize::try_from(seq - first).map_err(|_| StoreError::Corrupt("seq"))?;
        let (Some(&n), Some(before)) = (sizes.get(k), sizes.get(..k)) else {
            return Err(StoreError::Corrupt("session_chunks.batch_sizes"));
        };
        let from = usize::try_from(before.iter().sum::<u64>())
            .map_err(|_| StoreError::Corrupt("session_chunks.batch_sizes"))?;
        let n = usize::try_from(n).map_err(|_| StoreError::Corrupt("batch_sizes"))?;
        let data: Vec<u8> = e.try_get("data")?;
        let samples = chunk::decode(&data)?;
        match (samples.get(from), samples.get(from + n.max(1) - 1)) {
            (Some(a), Some(b)) if n > 0 => Some(BatchMeta {
                n: n as i64,
                t_first_us: a.t_us,
                t_last_us: b.t_us,
            }),
            _ => return Err(StoreError::Corrupt("session_chunks.batch_sizes")),
        }
    } else {
        None
    };
    let same = match stored {
        Some(m) => m == meta,
        // A chunk merged before schema version 3 (no batch sizes): the batch was stored
        // before merging when its time range lies within the chunk's.
        None => meta.t_first_us >= cf && meta.t_last_us <= cl,
    };
    Ok(if same {
        BatchOutcome::Duplicate
    } else {
        BatchOutcome::Conflict
    })
}

/// Inserts the session row; `(outcome, created)`.
async fn apply_start(
    tx: &mut Tx,
    s: &SessionStart,
    device: Uuid,
    patient: Uuid,
) -> Result<(StartOutcome, bool)> {
    let row = sqlx::query("SELECT device_id, patient_id FROM sessions WHERE id = $1")
        .bind(s.session_id.to_string())
        .fetch_optional(&mut **tx)
        .await?;
    if let Some(r) = row {
        let d: String = r.try_get("device_id")?;
        let p: String = r.try_get("patient_id")?;
        let same = d == device.to_string() && p == patient.to_string();
        return Ok((
            if same {
                StartOutcome::Open
            } else {
                StartOutcome::Foreign
            },
            false,
        ));
    }
    sqlx::query(
        "INSERT INTO sessions (id, patient_id, device_id, side, exercise, started_at_ms, sample_rate_hz, calibration_quality)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
    )
    .bind(s.session_id.to_string())
    .bind(patient.to_string())
    .bind(device.to_string())
    .bind(s.side.name())
    .bind(&s.exercise)
    .bind(s.started_at_unix_ms)
    .bind(f64::from(s.sample_rate_hz))
    .bind(f64::from(s.calibration_quality))
    .execute(&mut **tx)
    .await?;
    Ok((StartOutcome::Open, true))
}

// ----- the checkpoint task -----

/// How often the checkpoint task copies the WAL back into the database file.
const CHECKPOINT_EVERY: Duration = Duration::from_millis(250);

/// Copies the WAL back beside the writer, so that the checkpoint the writer runs itself
/// (which restarts the WAL) finds little left to copy (see `Db::open_with_limit`).
async fn checkpoint_task(db: Db) {
    let mut tick = tokio::time::interval(CHECKPOINT_EVERY);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        match db.checkpoint().await {
            Ok((frames, done)) => {
                tracing::trace!(frames, done, "WAL checkpoint");
            }
            Err(e) => tracing::warn!(error = %e, "WAL checkpoint failed; retrying"),
        }
    }
}

// ----- the merge task -----

async fn merge_task(db: Db, mut rx: mpsc::UnboundedReceiver<MergeMsg>, stop: Arc<AtomicBool>) {
    while let Some(msg) = rx.recv().await {
        match msg {
            MergeMsg::Settle(reply) => {
                let _ = reply.send(());
            }
            MergeMsg::Session(id) => {
                if stop.load(Ordering::Relaxed) {
                    // Left for the next start (`chunks_merged_at_ms` is still NULL).
                    continue;
                }
                let t = Instant::now();
                match merge_session(&db, id).await {
                    Ok(chunks) => {
                        tracing::debug!(session = %id, chunks, ms = t.elapsed().as_millis() as u64, "session merged");
                    }
                    Err(e) => {
                        tracing::error!(session = %id, error = %e, "merging an ended session failed; it stays stored as batches and is retried at the next start");
                        continue;
                    }
                }
                // The ROM report is a cache (recomputed on demand); computing it here
                // makes the physician's first look at the session immediate.
                match db.session(id).await {
                    Ok(Some(s)) => {
                        if let Err(e) = crate::sessions::session_rom(&db, &s).await {
                            tracing::warn!(session = %id, error = %e, "ROM not computed after session end");
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        tracing::warn!(session = %id, error = %e, "ROM not computed after session end")
                    }
                }
            }
        }
    }
}

/// Merges runs of consecutive batch chunks of an ended session into deflated chunks of at
/// most [`MERGED_CHUNK_SAMPLES`] samples (a gap stays a gap, so a batch missing at the end
/// can never be mistaken for stored), then marks the session merged. Returns the number of
/// merged chunks written.
async fn merge_session(db: &Db, session: Uuid) -> Result<usize> {
    let sid = session.to_string();
    // Read and encode outside the write transaction (a 30-minute session takes tens of
    // milliseconds to re-encode; ingestion must not wait for that).
    let rows = sqlx::query(
        "SELECT seq_first, seq_last, n_samples, data, batch_sizes FROM session_chunks
         WHERE session_id = $1 ORDER BY seq_first",
    )
    .bind(&sid)
    .fetch_all(&db.read)
    .await?;
    let mut runs: Vec<Run> = Vec::new();
    for r in &rows {
        let seq_first: i64 = r.try_get("seq_first")?;
        let seq_last: i64 = r.try_get("seq_last")?;
        let n: i64 = r.try_get("n_samples")?;
        let data: &[u8] = r.try_get("data")?;
        let sizes = match r.try_get::<Option<Vec<u8>>, _>("batch_sizes")? {
            Some(b) => Some(chunk::decode_batch_sizes(&b)?),
            None if seq_first == seq_last => Some(vec![u64::try_from(n).unwrap_or(0)]),
            None => None,
        };
        let part = Part {
            seq_first,
            seq_last,
            samples: chunk::decode(data)?,
            sizes,
            deflated: chunk::is_compressed(data),
        };
        push_part(&mut runs, &sid, part);
    }
    drop(rows);
    // Runs of several chunks are merged; a lone chunk only if it is not deflated yet (a
    // compaction chunk of a session sent in large batches).
    let (parts, merged): (Vec<u64>, Vec<ChunkRow>) = tokio::task::spawn_blocking(move || {
        runs.iter()
            .filter(|m| m.parts > 1 || !m.deflated)
            .filter_map(|m| Some((m.parts, ChunkRow::from_run(m)?)))
            .unzip()
    })
    .await
    .map_err(|_| StoreError::Corrupt("chunk encoding panicked"))?;
    let mut tx = db.begin_write().await?;
    for (m, parts) in merged.iter().zip(parts) {
        let deleted = sqlx::query(
            "DELETE FROM session_chunks WHERE session_id = $1 AND seq_first >= $2 AND seq_first <= $3",
        )
        .bind(&sid)
        .bind(m.seq_first)
        .bind(m.seq_last)
        .execute(&mut *tx)
        .await?
        .rows_affected();
        if deleted != parts {
            // Only the writer adds chunks, and not to an ended session; if that ever
            // changes, refuse rather than lose the rows merged meanwhile.
            let _ = tx.rollback().await;
            return Err(StoreError::Corrupt(
                "session_chunks changed while the session was being merged",
            ));
        }
    }
    insert_chunks(&mut tx, &merged, db.backend()).await?;
    sqlx::query("UPDATE sessions SET chunks_merged_at_ms = $1 WHERE id = $2")
        .bind(now_ms())
        .bind(&sid)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(merged.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ranges(v: &[(u64, u64)]) -> SeqRanges {
        SeqRanges(v.to_vec())
    }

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

    #[test]
    fn seq_ranges_merge_inserts_in_any_order() {
        let mut r = SeqRanges::default();
        for s in [0, 1, 2, 5, 7, 6, 3] {
            r.insert(s);
        }
        assert_eq!(r, ranges(&[(0, 3), (5, 7)]));
        r.insert(4);
        assert_eq!(r, ranges(&[(0, 7)]));
        r.insert(7);
        assert_eq!(r, ranges(&[(0, 7)]));
        r.insert_range(20, 30);
        r.insert_range(10, 12);
        r.insert_range(11, 21);
        assert_eq!(r, ranges(&[(0, 7), (10, 30)]));
        r.insert_range(8, 9);
        assert_eq!(r, ranges(&[(0, 30)]));
        r.insert(u64::MAX);
        assert_eq!(r, ranges(&[(0, 30), (u64::MAX, u64::MAX)]));
    }

    #[test]
    fn seq_ranges_contains_and_missing() {
        let r = ranges(&[(0, 3), (5, 7), (10, 10)]);
        let inside: Vec<u64> = (0..12).filter(|&s| r.contains(s)).collect();
        assert_eq!(inside, vec![0, 1, 2, 3, 5, 6, 7, 10]);
        assert_eq!(r.missing(11, 100), vec![4, 8, 9, 11]);
        assert_eq!(r.missing(11, 2), vec![4, 8]);
        assert_eq!(r.missing(7, 100), vec![4]);
        assert_eq!(r.missing(3, 100), Vec::<u64>::new());
        assert_eq!(SeqRanges::default().missing(2, 100), vec![0, 1, 2]);
        assert_eq!(ranges(&[(2, 4)]).missing(6, 100), vec![0, 1, 5, 6]);
    }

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
        let o = w.start_session(s, f.device, f.patient).await.unwrap();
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
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG);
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
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG);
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
        // One deflated chunk of 70 samples, the same samples, the ROM cached. (The staged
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
        assert!(f.db.session_result(sid).await.unwrap().is_some());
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
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG);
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

        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG);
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
        let (w, task) = IngestWriter::start_with(f.db.clone(), LONG);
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
