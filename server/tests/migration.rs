//! Migration 0004 carries a database written by the release before it forward: the schema
//! of migrations 0001-0003 and rows as that release wrote them (a prescription of exercise
//! names with joint targets, sessions labelled by one exercise, their sample chunks and a
//! cached result of the old shape). After `Db::open` (0004 and the prescription
//! carry-forward) every prescription is a plan, every labelled session is one set of its
//! exercise, and progress counts them per exercise.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::elbow_stream;
use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};
use telearm_server::store::{Db, SetSource};
use telearm_wire::ExerciseId;
use uuid::Uuid;

#[tokio::test]
async fn a_database_of_the_previous_release_is_carried_forward() {
    let dir = tempfile::tempdir().unwrap();
    // The previous release's migrations, byte for byte (the migrator checks them by
    // checksum when the new release opens the file).
    let migs = dir.path().join("migrations");
    std::fs::create_dir(&migs).unwrap();
    for name in [
        "0001_initial.sql",
        "0002_patient_view.sql",
        "0003_live_batches.sql",
    ] {
        std::fs::copy(
            std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../migrations/sqlite")
                .join(name),
            migs.join(name),
        )
        .unwrap();
    }
    let path = dir.path().join("old.db");
    let pool = SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(
            SqliteConnectOptions::new()
                .filename(&path)
                .create_if_missing(true)
                .foreign_keys(true),
        )
        .await
        .unwrap();
    sqlx::migrate::Migrator::new(migs.as_path())
        .await
        .unwrap()
        .run(&pool)
        .await
        .unwrap();
    let (user, patient, device, rx) = (
        Uuid::new_v4(),
        Uuid::new_v4(),
        Uuid::new_v4(),
        Uuid::new_v4(),
    );
    let day = 86_400_000i64;
    let t0 = 1_790_000_000_000i64;
    for sql in [
        format!("INSERT INTO users VALUES ('{user}', 'doc', 'Doc', 'physician', 'x', {t0})"),
        format!("INSERT INTO patients VALUES ('{patient}', 'Ana', NULL, '', {t0})"),
        format!("INSERT INTO care_team VALUES ('{patient}', '{user}')"),
        format!("INSERT INTO devices VALUES ('{device}', '{patient}', 'pc', 'h', {t0}, NULL)"),
        format!(
            "INSERT INTO prescriptions VALUES ('{rx}', '{patient}', '{user}', {t0}, \
             '[\"elbow_flexion\",\"drink\",\"free\"]', 8, 3)"
        ),
        format!("INSERT INTO prescription_targets VALUES ('{rx}', 'elbow_flexion', 10.0, 120.0)"),
    ] {
        sqlx::query(sqlx::AssertSqlSafe(sql))
            .execute(&pool)
            .await
            .unwrap();
    }
    // Three ended, merged sessions labelled elbow_flexion, drink and free, each 30 s of
    // 0.2 Hz elbow cycles 0..90 deg (6 repetitions), with an old-shape cached result.
    let samples = elbow_stream(3000, 90.0);
    let data = telearm_server::chunk::encode(&samples, true);
    let mut ids = Vec::new();
    for (k, label) in ["elbow_flexion", "drink", "free"].iter().enumerate() {
        let sid = Uuid::new_v4();
        let start = t0 + (k as i64 + 1) * day;
        sqlx::query(
            "INSERT INTO sessions (id, patient_id, device_id, side, exercise, started_at_ms, ended_at_ms, sample_rate_hz, calibration_quality, chunks_merged_at_ms)
             VALUES (?, ?, ?, 'right', ?, ?, ?, 100.0, 0.95, ?)",
        )
        .bind(sid.to_string())
        .bind(patient.to_string())
        .bind(device.to_string())
        .bind(label)
        .bind(start)
        .bind(start + 30_000)
        .bind(start + 31_000)
        .execute(&pool)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO session_chunks (session_id, seq_first, seq_last, t_first_us, t_last_us, n_samples, data, batch_sizes)
             VALUES (?, 0, 29, ?, ?, ?, ?, NULL)",
        )
        .bind(sid.to_string())
        .bind(samples[0].t_us)
        .bind(samples[samples.len() - 1].t_us)
        .bind(samples.len() as i64)
        .bind(&data)
        .execute(&pool)
        .await
        .unwrap();
        sqlx::query("INSERT INTO session_results VALUES (?, ?, '{\"sample_count\":3000}')")
            .bind(sid.to_string())
            .bind(start + 31_000)
            .execute(&pool)
            .await
            .unwrap();
        ids.push(sid);
    }
    pool.close().await;

    let db = Db::open(&path).await.unwrap();
    // The prescription is a plan: elbow flexion (goal = the old target's 120), hand to
    // mouth (the old "drink", also counted on the elbow), "free" dropped; one set of the old 8 repetitions each, on
    // the side the patient's sessions were recorded on.
    let plans = db.prescriptions_of(patient).await.unwrap();
    assert_eq!(plans.len(), 1);
    let items = &plans[0].items;
    assert_eq!(items.len(), 2, "{items:?}");
    assert_eq!(
        (
            items[0].exercise,
            items[0].goal_deg,
            items[0].repetitions,
            items[0].sets
        ),
        (ExerciseId::ElbowFlexion, 120.0, 8, 1)
    );
    // Hand to mouth is counted on the elbow too: the old elbow target is its goal.
    assert_eq!(
        (items[1].exercise, items[1].goal_deg),
        (ExerciseId::HandToMouth, 120.0)
    );
    // Opening again changes nothing (idempotent).
    db.close().await;
    let db = Db::open(&path).await.unwrap();
    assert_eq!(
        db.prescriptions_of(patient).await.unwrap()[0].items.len(),
        2
    );
    // Each labelled session is one migrated set of its exercise; "free" has none.
    let sets = db.sets_of(ids[0]).await.unwrap();
    assert_eq!(sets.len(), 1);
    assert_eq!(
        (sets[0].exercise, sets[0].source, sets[0].end_us),
        (ExerciseId::ElbowFlexion, SetSource::Migrated, None)
    );
    assert_eq!(
        db.sets_of(ids[1]).await.unwrap()[0].exercise,
        ExerciseId::HandToMouth
    );
    assert!(db.sets_of(ids[2]).await.unwrap().is_empty());
    // The old cached result is gone; the session's results are computed with sets.
    let s = db.session(ids[0]).await.unwrap().unwrap();
    let rom = telearm_server::results::session_rom(&db, &s).await.unwrap();
    assert_eq!(rom.sets.len(), 1);
    assert!(rom.sets[0].completed);
    assert_eq!(rom.sets[0].repetition_count, 6);
    assert_eq!(rom.sets[0].analysis.goal.unwrap().goal_deg, 120.0);
    // The unlabelled ("free") session is not attributed: its elbow repetitions could be
    // elbow flexion or hand to mouth (both prescribed, both counted on the elbow).
    let s = db.session(ids[2]).await.unwrap().unwrap();
    let rom = telearm_server::results::session_rom(&db, &s).await.unwrap();
    assert!(rom.sets.is_empty(), "{:?}", rom.sets);
}
