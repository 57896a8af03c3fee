//! Storage of magnetic-trust spans (schema: `migrations/0007_field_spans.sql`): the rows
//! are the wire's [`FieldSpan`]s as the agent sent them.

use std::str::FromStr;

use sqlx::Row;
use sqlx::any::AnyRow;
use telearm_wire::{FieldKind, FieldSpan, Segment};
use uuid::Uuid;

use super::{Db, MarkOutcome, Result, StoreError, parse_uuid};

fn span_from_row(r: &AnyRow) -> Result<FieldSpan> {
    let segment: String = r.try_get("segment")?;
    let kind: String = r.try_get("kind")?;
    let index: i64 = r.try_get("span_index")?;
    let sigma: f64 = r.try_get("peak_heading_sigma_deg")?;
    let correction: Option<f64> = r.try_get("peak_correction_deg")?;
    Ok(FieldSpan {
        session_id: parse_uuid(
            &r.try_get::<String, _>("session_id")?,
            "session_field_spans.session_id",
        )?,
        span_index: u32::try_from(index)
            .map_err(|_| StoreError::Corrupt("session_field_spans.span_index"))?,
        segment: Segment::from_str(&segment)
            .map_err(|_| StoreError::Corrupt("session_field_spans.segment"))?,
        kind: FieldKind::from_name(&kind).ok_or(StoreError::Corrupt("session_field_spans.kind"))?,
        start_t_us: r.try_get("start_us")?,
        end_t_us: r.try_get("end_us")?,
        peak_heading_sigma_deg: sigma as f32,
        peak_correction_deg: correction.map(|c| c as f32),
    })
}

impl Db {
    /// The magnetic-trust spans of a session, in span order.
    pub async fn field_spans_of(&self, session: Uuid) -> Result<Vec<FieldSpan>> {
        let rows = sqlx::query(
            "SELECT * FROM session_field_spans WHERE session_id = $1 ORDER BY span_index",
        )
        .bind(session.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(span_from_row).collect()
    }

    /// Stores a span of `device`'s session (idempotent: the same span again is a
    /// duplicate, a different one with the same index a conflict). A span arriving after
    /// the session's results were computed makes them be computed again.
    pub async fn put_field_span(&self, device: Uuid, f: &FieldSpan) -> Result<MarkOutcome> {
        let Some(ended) = self.session_of_device(device, f.session_id).await? else {
            return Ok(MarkOutcome::NotYours);
        };
        let done = sqlx::query(
            "INSERT INTO session_field_spans (session_id, span_index, segment, kind, start_us, end_us, peak_heading_sigma_deg, peak_correction_deg)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT DO NOTHING",
        )
        .bind(f.session_id.to_string())
        .bind(i64::from(f.span_index))
        .bind(f.segment.name())
        .bind(f.kind.name())
        .bind(f.start_t_us)
        .bind(f.end_t_us)
        .bind(f64::from(f.peak_heading_sigma_deg))
        .bind(f.peak_correction_deg.map(f64::from))
        .execute(&self.write)
        .await?;
        if done.rows_affected() == 1 {
            if ended {
                self.invalidate_results(f.session_id).await?;
            }
            return Ok(MarkOutcome::Stored);
        }
        let stored = sqlx::query(
            "SELECT * FROM session_field_spans WHERE session_id = $1 AND span_index = $2",
        )
        .bind(f.session_id.to_string())
        .bind(i64::from(f.span_index))
        .fetch_optional(&self.write)
        .await?;
        let same = match stored {
            Some(row) => span_from_row(&row)? == *f,
            None => false,
        };
        Ok(if same {
            MarkOutcome::Duplicate
        } else {
            MarkOutcome::Conflict
        })
    }
}
