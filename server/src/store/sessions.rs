//! Sessions and their streams as the pages read them (the writer, store/writer.rs,
//! stores them): metadata, samples from the chunks, the cached results, and the
//! database's size.

use super::*;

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

const SESSION_COLS: &str = "id, patient_id, device_id, side, exercise, started_at_ms, ended_at_ms, sample_rate_hz, calibration_quality, agent_protocol, pain_before, pain_after";

impl Db {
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
}
