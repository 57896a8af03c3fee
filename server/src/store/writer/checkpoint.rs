//! The checkpoint task: copies SQLite's WAL back into the database file beside the writer.

use std::time::Duration;

use crate::store::Db;

/// How often the checkpoint task copies the WAL back into the database file.
pub(super) const CHECKPOINT_EVERY: Duration = Duration::from_millis(250);

/// Copies the WAL back beside the writer, so that the checkpoint the writer runs itself
/// (which restarts the WAL) finds little left to copy (see `Db::open_with_limit`).
pub(super) async fn checkpoint_task(db: Db) {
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
