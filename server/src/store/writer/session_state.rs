//! A session as the writer needs it: its state loaded from the database into the
//! duplicate cache, the outcome of a batch already stored, and session starts.

use std::collections::{HashMap, HashSet};
use std::time::Instant;

use sqlx::Row;
use telearm_wire::SessionStart;
use uuid::Uuid;

use super::compaction::{INSERT_ROWS, multi_row_insert, push_placeholders};
use super::seq_ranges::SeqRanges;
use super::{BatchMeta, BatchOutcome, LiveSession, STAGE, StartOutcome, Tx};
use crate::chunk;
use crate::store::{Backend, Result, StoreError};

pub(super) async fn load_session(tx: &mut Tx, session: Uuid) -> Result<Option<LiveSession>> {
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
pub(super) async fn stored_outcome(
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

/// One session start of a group: the agent's message and who sent it.
pub(super) struct StartRequest<'a> {
    pub(super) start: &'a SessionStart,
    pub(super) device: Uuid,
    pub(super) patient: Uuid,
    pub(super) protocol_version: u32,
}

/// Applies a group's session starts in three statements per [`INSERT_ROWS`] of them (a
/// look-up of their devices, of their ids, a multi-row insert of the new ones) rather
/// than three per start: on PostgreSQL every statement is a round trip, and a thousand
/// agents starting at once (a restart, a failover) queued their first batches behind
/// 3000 of them. Returns `(outcome, created)` per request, in order: a start of a revoked
/// device is `Revoked`; an id already stored (or started earlier in the same group) is
/// `Open` for the same device and patient, `Foreign` otherwise.
pub(super) async fn apply_starts(
    tx: &mut Tx,
    reqs: &[StartRequest<'_>],
    backend: Backend,
) -> Result<Vec<(StartOutcome, bool)>> {
    // The devices still paired. Checked here, in the transaction that stores the
    // session, rather than by a query per start before it is queued: at a clinic's
    // start-up burst (1000 agents connecting at once) those queries were half of the
    // first batch's acknowledgement time (docs/server.md "Start-up burst").
    let mut devices: Vec<String> = reqs.iter().map(|r| r.device.to_string()).collect();
    devices.sort_unstable();
    devices.dedup();
    let mut active: HashSet<String> = HashSet::new();
    for row in select_in(
        tx,
        "SELECT id FROM devices WHERE revoked_at_ms IS NULL AND id IN",
        &devices,
        backend,
    )
    .await?
    {
        active.insert(row.try_get("id")?);
    }
    let ids: Vec<String> = reqs
        .iter()
        .map(|r| r.start.session_id.to_string())
        .collect();
    let mut known: HashMap<String, (String, String)> = HashMap::new();
    for row in select_in(
        tx,
        "SELECT id, device_id, patient_id FROM sessions WHERE id IN",
        &ids,
        backend,
    )
    .await?
    {
        known.insert(
            row.try_get("id")?,
            (row.try_get("device_id")?, row.try_get("patient_id")?),
        );
    }
    let mut out = Vec::with_capacity(reqs.len());
    let mut new = Vec::new();
    for r in reqs {
        let id = r.start.session_id.to_string();
        let (device, patient) = (r.device.to_string(), r.patient.to_string());
        if !active.contains(&device) {
            out.push((StartOutcome::Revoked, false));
            continue;
        }
        match known.get(&id) {
            Some((d, p)) => {
                let same = *d == device && *p == patient;
                out.push((
                    if same {
                        StartOutcome::Open
                    } else {
                        StartOutcome::Foreign
                    },
                    false,
                ));
            }
            None => {
                known.insert(id, (device, patient));
                new.push(r);
                out.push((StartOutcome::Open, true));
            }
        }
    }
    for part in new.chunks(INSERT_ROWS) {
        let sql = multi_row_insert(
            "INSERT INTO sessions (id, patient_id, device_id, side, exercise, started_at_ms, sample_rate_hz, calibration_quality, agent_protocol)",
            9,
            part.len(),
            backend,
        );
        // The SQL text contains only placeholders generated here.
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for r in part {
            let s = r.start;
            q = q
                .bind(s.session_id.to_string())
                .bind(r.patient.to_string())
                .bind(r.device.to_string())
                .bind(s.side.name())
                .bind(s.exercise.as_str())
                .bind(s.started_at_unix_ms)
                .bind(f64::from(s.sample_rate_hz))
                .bind(f64::from(s.calibration_quality))
                .bind(i64::from(r.protocol_version));
        }
        q.execute(&mut **tx).await?;
    }
    Ok(out)
}

/// The rows of `head (?, ?, ...)` for every value of `values`, [`INSERT_ROWS`] values per
/// statement (`head` ends with `IN`).
async fn select_in(
    tx: &mut Tx,
    head: &str,
    values: &[String],
    backend: Backend,
) -> Result<Vec<sqlx::any::AnyRow>> {
    let mut rows = Vec::new();
    for part in values.chunks(INSERT_ROWS) {
        let mut sql = format!("{head} (");
        push_placeholders(&mut sql, 0, part.len(), backend);
        sql.push(')');
        // The SQL text contains only `head` (a constant of this module) and placeholders.
        let mut q = sqlx::query(sqlx::AssertSqlSafe(sql));
        for v in part {
            q = q.bind(v.as_str());
        }
        rows.extend(q.fetch_all(&mut **tx).await?);
    }
    Ok(rows)
}
