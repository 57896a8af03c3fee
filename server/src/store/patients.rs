//! Patients and what belongs to them before any session: care teams, pairing codes and
//! devices, prescriptions, and the patient-view links (server/src/patient_view.rs,
//! migrations/0002).

use super::*;

/// A patient.
#[derive(Debug, Clone, Serialize)]
pub struct Patient {
    /// Id.
    pub id: Uuid,
    /// Name shown to physicians.
    pub display_name: String,
    /// Optional year of birth.
    pub birth_year: Option<i64>,
    /// Free text.
    pub notes: String,
    /// Creation time.
    pub created_at_ms: i64,
    /// Diagnosis, affected and dominant side, language.
    #[serde(flatten)]
    pub clinical: ClinicalContext,
}

fn patient_from_row(r: &AnyRow) -> Result<Patient> {
    let side = |col: &'static str| -> Result<Option<Side>> {
        let v: Option<String> = r.try_get(col)?;
        v.map(|v| Side::from_str(&v).map_err(|_| StoreError::Corrupt(col)))
            .transpose()
    };
    let language: String = r.try_get("language")?;
    Ok(Patient {
        id: parse_uuid(r.try_get("id")?, "patients.id")?,
        display_name: r.try_get("display_name")?,
        birth_year: r.try_get("birth_year")?,
        notes: r.try_get("notes")?,
        created_at_ms: r.try_get("created_at_ms")?,
        clinical: ClinicalContext {
            diagnosis: r.try_get("diagnosis")?,
            icd10: r.try_get("icd10")?,
            affected_side: side("affected_side")?,
            dominant_side: side("dominant_side")?,
            language: language
                .parse()
                .map_err(|_| StoreError::Corrupt("patients.language"))?,
        },
    })
}

/// A paired device.
#[derive(Debug, Clone, Serialize)]
pub struct Device {
    /// Id.
    pub id: Uuid,
    /// Patient it writes for.
    pub patient_id: Uuid,
    /// Name given at pairing.
    pub name: String,
    /// Pairing time.
    pub created_at_ms: i64,
    /// Revocation time, if revoked.
    pub revoked_at_ms: Option<i64>,
}

fn device_from_row(r: &AnyRow) -> Result<Device> {
    Ok(Device {
        id: parse_uuid(r.try_get("id")?, "devices.id")?,
        patient_id: parse_uuid(r.try_get("patient_id")?, "devices.patient_id")?,
        name: r.try_get("name")?,
        created_at_ms: r.try_get("created_at_ms")?,
        revoked_at_ms: r.try_get("revoked_at_ms")?,
    })
}

/// Target range for one joint in a prescription.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct JointTarget {
    /// Joint.
    pub joint: Joint,
    /// Lower end, degrees.
    pub min_deg: f64,
    /// Upper end, degrees.
    pub max_deg: f64,
}

/// An exercise prescription (the latest one is in force).
#[derive(Debug, Clone, Serialize)]
pub struct Prescription {
    /// Id.
    pub id: Uuid,
    /// Patient.
    pub patient_id: Uuid,
    /// Prescribing physician.
    pub created_by: Uuid,
    /// When it was written (it applies from then on).
    pub created_at_ms: i64,
    /// First day of the plan (YYYY-MM-DD, UTC); None = the day it was written.
    pub start_date: Option<String>,
    /// The plan: exercises in order, with sets, repetitions and goals.
    pub items: Vec<PlanItem>,
    /// Exercise names (the items' exercises in order; what prescriptions before plans held).
    pub exercises: Vec<String>,
    /// Repetitions per set of the first item (what prescriptions before plans held).
    pub target_repetitions: i64,
    /// Sessions per week.
    pub sessions_per_week: i64,
    /// Target range per joint of prescriptions written before plans (empty for plans).
    pub targets: Vec<JointTarget>,
}

impl Prescription {
    /// When the plan version applies from: its start date (00:00 UTC) when that is
    /// earlier than the day it was written (a plan entered after the patient began), else
    /// when it was written.
    pub fn in_force_from_ms(&self) -> i64 {
        self.start_date
            .as_deref()
            .and_then(date_ms)
            .map_or(self.created_at_ms, |d| d.min(self.created_at_ms))
    }
}

/// Unix ms of 00:00 UTC of a `YYYY-MM-DD` date (H. Hinnant's `days_from_civil`).
pub fn date_ms(date: &str) -> Option<i64> {
    let mut it = date.splitn(3, '-');
    let y: i64 = it.next()?.parse().ok()?;
    let m: i64 = it.next()?.parse().ok()?;
    let d: i64 = it.next()?.parse().ok()?;
    if !(1..=12).contains(&m) || !(1..=31).contains(&d) {
        return None;
    }
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let mp = (m + 9) % 12;
    let doy = (153 * mp + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    Some((era * 146_097 + doe - 719_468) * 86_400_000)
}

/// A patient-view link (its token is never stored, only the token's SHA-256).
#[derive(Debug, Clone, Serialize)]
pub struct PatientViewLink {
    /// Id.
    pub id: Uuid,
    /// The one patient the link shows.
    pub patient_id: Uuid,
    /// Physician who created it.
    pub created_by: Uuid,
    /// Creation time.
    pub created_at_ms: i64,
    /// Expiry.
    pub expires_at_ms: i64,
    /// Revocation time, if revoked.
    pub revoked_at_ms: Option<i64>,
    /// Last time it was opened (exchanged for a session).
    pub last_used_at_ms: Option<i64>,
}

fn patient_view_link_from_row(r: &AnyRow) -> Result<PatientViewLink> {
    Ok(PatientViewLink {
        id: parse_uuid(r.try_get("id")?, "patient_view_links.id")?,
        patient_id: parse_uuid(r.try_get("patient_id")?, "patient_view_links.patient_id")?,
        created_by: parse_uuid(r.try_get("created_by")?, "patient_view_links.created_by")?,
        created_at_ms: r.try_get("created_at_ms")?,
        expires_at_ms: r.try_get("expires_at_ms")?,
        revoked_at_ms: r.try_get("revoked_at_ms")?,
        last_used_at_ms: r.try_get("last_used_at_ms")?,
    })
}

impl Db {
    // ----- patients -----

    /// Creates a patient cared for by `physician`.
    pub async fn create_patient(
        &self,
        physician: Uuid,
        display_name: &str,
        birth_year: Option<i64>,
        notes: &str,
    ) -> Result<Patient> {
        let p = Patient {
            id: Uuid::new_v4(),
            display_name: display_name.to_owned(),
            birth_year,
            notes: notes.to_owned(),
            created_at_ms: now_ms(),
            clinical: ClinicalContext::default(),
        };
        let mut tx = self.write.begin().await?;
        sqlx::query(
            "INSERT INTO patients (id, display_name, birth_year, notes, created_at_ms) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(p.id.to_string())
        .bind(&p.display_name)
        .bind(p.birth_year)
        .bind(&p.notes)
        .bind(p.created_at_ms)
        .execute(&mut *tx)
        .await?;
        sqlx::query("INSERT INTO care_team (patient_id, user_id) VALUES ($1, $2)")
            .bind(p.id.to_string())
            .bind(physician.to_string())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(p)
    }

    /// Patients in the care of `user`.
    pub async fn patients_of(&self, user: Uuid) -> Result<Vec<Patient>> {
        let rows = sqlx::query(
            "SELECT p.* FROM patients p JOIN care_team c ON c.patient_id = p.id
             WHERE c.user_id = $1 ORDER BY p.display_name",
        )
        .bind(user.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(patient_from_row).collect()
    }

    /// The patient if `user` cares for them (the authorisation check for patient data).
    pub async fn patient_of(&self, user: Uuid, patient: Uuid) -> Result<Option<Patient>> {
        let row = sqlx::query(
            "SELECT p.* FROM patients p JOIN care_team c ON c.patient_id = p.id
             WHERE c.user_id = $1 AND p.id = $2",
        )
        .bind(user.to_string())
        .bind(patient.to_string())
        .fetch_optional(&self.read)
        .await?;
        row.as_ref().map(patient_from_row).transpose()
    }

    /// Adds a physician to a patient's care team (idempotent).
    pub async fn add_to_care_team(&self, patient: Uuid, user: Uuid) -> Result<()> {
        sqlx::query(
            "INSERT INTO care_team (patient_id, user_id) VALUES ($1, $2) ON CONFLICT DO NOTHING",
        )
        .bind(patient.to_string())
        .bind(user.to_string())
        .execute(&self.write)
        .await?;
        Ok(())
    }

    // ----- pairing and devices -----

    /// Stores a pairing code hash.
    pub async fn create_pairing_code(
        &self,
        code_hash: &str,
        patient: Uuid,
        created_by: Uuid,
        expires_at_ms: i64,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO pairing_codes (code_hash, patient_id, created_by, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(code_hash)
        .bind(patient.to_string())
        .bind(created_by.to_string())
        .bind(now_ms())
        .bind(expires_at_ms)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// Redeems an unused, unexpired code and creates the device, atomically. None if the
    /// code is unknown, used or expired.
    pub async fn redeem_pairing_code(
        &self,
        code_hash: &str,
        device_name: &str,
        token_hash: &str,
    ) -> Result<Option<Device>> {
        let now = now_ms();
        let mut tx = self.write.begin().await?;
        let row = sqlx::query(
            "UPDATE pairing_codes SET used_at_ms = $1
             WHERE code_hash = $2 AND used_at_ms IS NULL AND expires_at_ms > $3
             RETURNING patient_id",
        )
        .bind(now)
        .bind(code_hash)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let patient_id = parse_uuid(row.try_get("patient_id")?, "pairing_codes.patient_id")?;
        let dev = Device {
            id: Uuid::new_v4(),
            patient_id,
            name: device_name.to_owned(),
            created_at_ms: now,
            revoked_at_ms: None,
        };
        sqlx::query(
            "INSERT INTO devices (id, patient_id, name, token_hash, created_at_ms) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(dev.id.to_string())
        .bind(patient_id.to_string())
        .bind(device_name)
        .bind(token_hash)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some(dev))
    }

    /// The unrevoked device holding this token.
    pub async fn device_by_token_hash(&self, token_hash: &str) -> Result<Option<Device>> {
        let row =
            sqlx::query("SELECT * FROM devices WHERE token_hash = $1 AND revoked_at_ms IS NULL")
                .bind(token_hash)
                .fetch_optional(&self.read)
                .await?;
        row.as_ref().map(device_from_row).transpose()
    }

    /// Devices of a patient.
    pub async fn devices_of(&self, patient: Uuid) -> Result<Vec<Device>> {
        let rows =
            sqlx::query("SELECT * FROM devices WHERE patient_id = $1 ORDER BY created_at_ms")
                .bind(patient.to_string())
                .fetch_all(&self.read)
                .await?;
        rows.iter().map(device_from_row).collect()
    }

    /// Revokes a device of this patient. False if no such device.
    pub async fn revoke_device(&self, patient: Uuid, device: Uuid) -> Result<bool> {
        let res = sqlx::query(
            "UPDATE devices SET revoked_at_ms = $1 WHERE id = $2 AND patient_id = $3 AND revoked_at_ms IS NULL",
        )
        .bind(now_ms())
        .bind(device.to_string())
        .bind(patient.to_string())
        .execute(&self.write)
        .await?;
        Ok(res.rows_affected() == 1)
    }

    // ----- prescriptions -----

    /// Stores a new prescription (it replaces the previous one from now on).
    pub async fn create_prescription(&self, p: &Prescription) -> Result<()> {
        let exercises =
            serde_json::to_string(&p.exercises).map_err(|_| StoreError::Corrupt("exercises"))?;
        let mut tx = self.write.begin().await?;
        sqlx::query(
            "INSERT INTO prescriptions (id, patient_id, created_by, created_at_ms, exercises, target_repetitions, sessions_per_week, start_date)
             VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
        )
        .bind(p.id.to_string())
        .bind(p.patient_id.to_string())
        .bind(p.created_by.to_string())
        .bind(p.created_at_ms)
        .bind(exercises)
        .bind(p.target_repetitions)
        .bind(p.sessions_per_week)
        .bind(&p.start_date)
        .execute(&mut *tx)
        .await?;
        exercise::insert_items(&mut tx, p.id, &p.items).await?;
        for t in &p.targets {
            sqlx::query(
                "INSERT INTO prescription_targets (prescription_id, joint, min_deg, max_deg) VALUES ($1, $2, $3, $4)",
            )
            .bind(p.id.to_string())
            .bind(t.joint.name())
            .bind(t.min_deg)
            .bind(t.max_deg)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// All prescriptions of a patient, oldest first.
    pub async fn prescriptions_of(&self, patient: Uuid) -> Result<Vec<Prescription>> {
        let rows = sqlx::query(
            "SELECT * FROM prescriptions WHERE patient_id = $1 ORDER BY created_at_ms, id",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in &rows {
            let id: String = r.try_get("id")?;
            let exercises: String = r.try_get("exercises")?;
            let targets = sqlx::query(
                "SELECT joint, min_deg, max_deg FROM prescription_targets WHERE prescription_id = $1 ORDER BY joint",
            )
            .bind(&id)
            .fetch_all(&self.read)
            .await?
            .iter()
            .map(|t| {
                let joint: String = t.try_get("joint")?;
                Ok(JointTarget {
                    joint: joint
                        .parse()
                        .map_err(|_| StoreError::Corrupt("prescription_targets.joint"))?,
                    min_deg: t.try_get("min_deg")?,
                    max_deg: t.try_get("max_deg")?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
            out.push(Prescription {
                id: parse_uuid(&id, "prescriptions.id")?,
                patient_id: patient,
                created_by: parse_uuid(r.try_get("created_by")?, "prescriptions.created_by")?,
                created_at_ms: r.try_get("created_at_ms")?,
                exercises: serde_json::from_str(&exercises)
                    .map_err(|_| StoreError::Corrupt("prescriptions.exercises"))?,
                target_repetitions: r.try_get("target_repetitions")?,
                sessions_per_week: r.try_get("sessions_per_week")?,
                start_date: r.try_get("start_date")?,
                items: self.items_of(&id).await?,
                targets,
            });
        }
        Ok(out)
    }
}

impl Db {
    /// A patient by id, without any authorisation check (callers have done it).
    pub async fn patient_by_id(&self, patient: Uuid) -> Result<Option<Patient>> {
        let row = sqlx::query("SELECT * FROM patients WHERE id = $1")
            .bind(patient.to_string())
            .fetch_optional(&self.read)
            .await?;
        row.as_ref().map(patient_from_row).transpose()
    }

    /// Stores a new patient-view link.
    pub async fn create_patient_view_link(
        &self,
        link: &PatientViewLink,
        token_hash: &str,
    ) -> Result<()> {
        sqlx::query(
            "INSERT INTO patient_view_links (id, patient_id, token_hash, created_by, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4, $5, $6)",
        )
        .bind(link.id.to_string())
        .bind(link.patient_id.to_string())
        .bind(token_hash)
        .bind(link.created_by.to_string())
        .bind(link.created_at_ms)
        .bind(link.expires_at_ms)
        .execute(&self.write)
        .await?;
        Ok(())
    }

    /// All links of a patient, newest first.
    pub async fn patient_view_links_of(&self, patient: Uuid) -> Result<Vec<PatientViewLink>> {
        let rows = sqlx::query(
            "SELECT * FROM patient_view_links WHERE patient_id = $1 ORDER BY created_at_ms DESC",
        )
        .bind(patient.to_string())
        .fetch_all(&self.read)
        .await?;
        rows.iter().map(patient_view_link_from_row).collect()
    }

    /// Revokes a link of this patient and deletes its sessions. False if there is no
    /// such link of this patient or it was already revoked.
    pub async fn revoke_patient_view_link(&self, patient: Uuid, link: Uuid) -> Result<bool> {
        let mut tx = self.write.begin().await?;
        let res = sqlx::query(
            "UPDATE patient_view_links SET revoked_at_ms = $1
             WHERE id = $2 AND patient_id = $3 AND revoked_at_ms IS NULL",
        )
        .bind(now_ms())
        .bind(link.to_string())
        .bind(patient.to_string())
        .execute(&mut *tx)
        .await?;
        sqlx::query("DELETE FROM patient_view_sessions WHERE link_id = $1")
            .bind(link.to_string())
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(res.rows_affected() == 1)
    }

    /// Exchanges a valid (unrevoked, unexpired) link token for a session, atomically:
    /// records the use and stores the session hash. The session expires at the earlier of
    /// `session_expires_at_ms` and the link's expiry. None if the token is not valid.
    pub async fn open_patient_view_session(
        &self,
        link_token_hash: &str,
        session_token_hash: &str,
        session_expires_at_ms: i64,
    ) -> Result<Option<(PatientViewLink, i64)>> {
        let now = now_ms();
        let mut tx = self.write.begin().await?;
        let row = sqlx::query(
            "UPDATE patient_view_links SET last_used_at_ms = $1
             WHERE token_hash = $2 AND revoked_at_ms IS NULL AND expires_at_ms > $3
             RETURNING *",
        )
        .bind(now)
        .bind(link_token_hash)
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(row) = row else {
            return Ok(None);
        };
        let link = patient_view_link_from_row(&row)?;
        let expires = session_expires_at_ms.min(link.expires_at_ms);
        sqlx::query("DELETE FROM patient_view_sessions WHERE expires_at_ms < $1")
            .bind(now)
            .execute(&mut *tx)
            .await?;
        sqlx::query(
            "INSERT INTO patient_view_sessions (token_hash, link_id, created_at_ms, expires_at_ms)
             VALUES ($1, $2, $3, $4)",
        )
        .bind(session_token_hash)
        .bind(link.id.to_string())
        .bind(now)
        .bind(expires)
        .execute(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some((link, expires)))
    }

    /// The link behind an unexpired patient-view session whose link is itself unexpired
    /// and unrevoked (the check every patient-view request makes).
    pub async fn patient_view_session(
        &self,
        session_token_hash: &str,
    ) -> Result<Option<(PatientViewLink, i64)>> {
        let now = now_ms();
        let row = sqlx::query(
            "SELECT l.*, s.expires_at_ms AS session_expires_at_ms
             FROM patient_view_sessions s JOIN patient_view_links l ON l.id = s.link_id
             WHERE s.token_hash = $1 AND s.expires_at_ms > $2 AND l.revoked_at_ms IS NULL
               AND l.expires_at_ms > $3",
        )
        .bind(session_token_hash)
        .bind(now)
        .bind(now)
        .fetch_optional(&self.read)
        .await?;
        match row {
            None => Ok(None),
            Some(r) => Ok(Some((
                patient_view_link_from_row(&r)?,
                r.try_get("session_expires_at_ms")?,
            ))),
        }
    }

    /// Ends a patient-view session.
    pub async fn delete_patient_view_session(&self, session_token_hash: &str) -> Result<()> {
        sqlx::query("DELETE FROM patient_view_sessions WHERE token_hash = $1")
            .bind(session_token_hash)
            .execute(&self.write)
            .await?;
        Ok(())
    }
}
