//! The merge task: an ended session's batch chunks merged into deflated chunks, then the
//! server's hook (its ROM computed and cached) called.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use sqlx::Row;
use tokio::sync::mpsc;
use uuid::Uuid;

use super::MergeMsg;
use super::compaction::{ChunkRow, Part, Run, insert_chunks, push_part};
use crate::chunk;
use crate::store::{Db, Result, StoreError, now_ms};

/// What the merge task calls once an ended session is merged, with the session's id. The
/// server computes and caches the session's ROM report there (`results::after_merge`): a
/// cache, recomputed on demand, that makes the physician's first look immediate. A hook,
/// so that storage does not call up into the results it stores.
pub type OnMerged = Arc<dyn Fn(Db, Uuid) -> BoxFuture + Send + Sync>;

/// The future an [`OnMerged`] hook returns.
pub type BoxFuture = std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>>;

pub(super) async fn merge_task(
    db: Db,
    mut rx: mpsc::UnboundedReceiver<MergeMsg>,
    stop: Arc<AtomicBool>,
    on_merged: Option<OnMerged>,
) {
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
                if let Some(hook) = &on_merged {
                    hook(db.clone(), id).await;
                }
            }
        }
    }
}

/// Merges runs of consecutive batch chunks of an ended session into deflated chunks of at
/// most [`MERGED_CHUNK_SAMPLES`] samples (a gap stays a gap, so a batch missing at the end
/// can never be mistaken for stored), then marks the session merged. Returns the number of
/// merged chunks written.
pub(super) async fn merge_session(db: &Db, session: Uuid) -> Result<usize> {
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
