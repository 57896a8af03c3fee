//! Fault suite: the agent's queue damaged on disk while the computer was off (one batch
//! file with flipped bytes, one cut in half). The next `run` must say so, set the damaged
//! files aside, send every intact batch, close the damaged session with its gap (not ask
//! the server forever for batches it no longer has), and the server must hold exactly the
//! intact batches' samples (count and checksum). Real agent and server binaries.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

use common::*;

/// Spooled batches of the queue: seq -> (file, sample times).
fn spooled_batches(spool: &Path) -> BTreeMap<u64, (std::path::PathBuf, Vec<i64>)> {
    spool_batches(spool)
        .into_iter()
        .map(|(path, b)| (b.seq, (path, b.samples.iter().map(|s| s.t_us).collect())))
        .collect()
}

/// `telearm-agent run` on the simulated board at the agent's pace (`--speed 0`: the board
/// waits for the reader, so a loaded machine drops no frames). Nothing here depends on
/// real-time pacing: `--duration` counts session (board) time, and an offline batch holds
/// at most 100 samples (1 s at 100 Hz; fewer if it gets 1 s old first), so 30 s of
/// session make at least 30 batches at any pace.
fn run_agent(config: &Path, extra: &[&str]) -> (bool, String) {
    let out = Command::new(AGENT)
        .args([
            "run",
            "--simulate",
            "elbow_flexion",
            "--seed",
            "11",
            "--speed",
            "0",
            "--drain-timeout",
            "30",
        ])
        .args(extra)
        .arg("--config-dir")
        .arg(config)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_damaged_queue_is_reported_the_intact_part_is_sent_and_the_session_closes_with_its_gap() {
    let clinic = Clinic::start(11);
    let (http, patient, config) = (&clinic.http, &clinic.patient, &clinic.config);

    // A session recorded offline (no network that day): it stays in the queue.
    let (ok, said) = run_agent(config, &["--offline", "--duration", "30"]);
    assert!(ok, "{said}");
    let spool = config.join("spool");
    let batches = spooled_batches(&spool);
    assert!(batches.len() >= 20, "{} batches queued", batches.len());

    // The disk damages two of them: flipped bytes in one, the other cut in half.
    let seqs: Vec<u64> = batches.keys().copied().collect();
    let (flipped, cut) = (seqs[3], seqs[7]);
    let path = &batches[&flipped].0;
    let mut bytes = std::fs::read(path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x5a;
    bytes[mid + 1] ^= 0xa5;
    std::fs::write(path, &bytes).unwrap();
    let path = &batches[&cut].0;
    let bytes = std::fs::read(path).unwrap();
    std::fs::write(path, &bytes[..bytes.len() / 2]).unwrap();

    // The next run, online: it says what happened, sends what is intact, and finishes.
    let (ok, said) = run_agent(config, &["--duration", "5"]);
    assert!(ok, "{said}");
    assert!(
        said.contains("2 damaged queued batches were set aside"),
        "the patient is not told: {said}"
    );
    assert!(said.contains("Everything is uploaded"), "{said}");
    assert_eq!(
        std::fs::read_dir(spool.join("corrupt")).unwrap().count(),
        2,
        "both damaged files kept aside for inspection"
    );

    // The server: the damaged session ended, holding exactly the intact batches.
    let sessions = http.get(&format!("/patients/{patient}/sessions"));
    let sessions = sessions.as_array().unwrap();
    assert_eq!(sessions.len(), 2, "{sessions:?}");
    let first = &sessions[0];
    assert!(
        first["ended_at_ms"].is_i64(),
        "the damaged session was closed: {first}"
    );
    let stored: Vec<i64> = http
        .get(&format!(
            "/sessions/{}/samples",
            first["id"].as_str().unwrap()
        ))
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect();
    let intact: Vec<i64> = batches
        .iter()
        .filter(|(seq, _)| **seq != flipped && **seq != cut)
        .flat_map(|(_, (_, t))| t.iter().copied())
        .collect();
    assert_eq!(stored.len(), intact.len(), "count");
    assert_eq!(
        crc_of(stored.iter().copied()),
        crc_of(intact.iter().copied()),
        "checksum of the sample times"
    );
    eprintln!(
        "{} of {} batches intact, {} samples stored (checksum {:08x}); the second session ended too",
        batches.len() - 2,
        batches.len(),
        stored.len(),
        crc_of(stored.iter().copied())
    );
    assert!(sessions[1]["ended_at_ms"].is_i64(), "{}", sessions[1]);
}

/// A queue left by an older agent, which spooled its batches as JSON (this one stores the
/// binary frame it sends): the next run reads those files, sends every batch, and the
/// server holds exactly their samples.
#[test]
fn a_queue_of_json_batches_from_an_older_agent_is_sent_whole() {
    let clinic = Clinic::start(11);
    let (http, patient, config) = (&clinic.http, &clinic.patient, &clinic.config);
    let (ok, said) = run_agent(config, &["--offline", "--duration", "10"]);
    assert!(ok, "{said}");
    let spool = config.join("spool");
    let batches = spool_batches(&spool);
    assert!(batches.len() >= 10, "{} batches queued", batches.len());
    // As the older agent wrote them: MAGIC | length | CRC-32 | the batch's JSON message.
    for (path, b) in &batches {
        let before = std::fs::read(path).unwrap();
        assert!(before[16..].starts_with(b"TB"), "stored as a binary frame");
        let json = telearm_wire::AgentMessage::Batch(b.clone()).to_json();
        let mut bytes = b"TLSPOOL1".to_vec();
        bytes.extend_from_slice(&(json.len() as u32).to_le_bytes());
        bytes.extend_from_slice(&crc32fast::hash(json.as_bytes()).to_le_bytes());
        bytes.extend_from_slice(json.as_bytes());
        std::fs::write(path, bytes).unwrap();
    }
    let session = batches[0].1.session_id.to_string();
    let queued: Vec<i64> = {
        let mut b: Vec<&telearm_wire::Batch> = batches.iter().map(|(_, b)| b).collect();
        b.sort_by_key(|b| b.seq);
        b.iter()
            .flat_map(|b| b.samples.iter().map(|s| s.t_us))
            .collect()
    };

    let (ok, said) = run_agent(config, &["--duration", "3"]);
    assert!(ok, "{said}");
    assert!(!said.contains("damaged"), "{said}");
    assert!(said.contains("Everything is uploaded"), "{said}");
    let sessions = http.get(&format!("/patients/{patient}/sessions"));
    let old = sessions
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["id"] == session.as_str())
        .unwrap_or_else(|| panic!("{session} not on the server: {sessions}"))
        .clone();
    assert!(old["ended_at_ms"].is_i64(), "{old}");
    let stored: Vec<i64> = http
        .get(&format!("/sessions/{session}/samples"))
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["t_us"].as_i64().unwrap())
        .collect();
    assert_eq!(stored.len(), queued.len(), "count");
    assert_eq!(
        crc_of(stored.iter().copied()),
        crc_of(queued.iter().copied()),
        "checksum of the sample times"
    );
}
