//! Resuming a session after the agent stopped without ending it (crash, reboot, kill,
//! laptop battery): the next `telearm-agent run` continues the same session instead of
//! opening a new one, and closes older unfinished sessions cleanly.
//!
//! What survives a crash is on disk: the spool holds the session's start entry until the
//! server acknowledged the session's end (docs/ingest-protocol.md section 3), so "a start
//! entry without an end entry" marks an unfinished session. The batches themselves leave
//! the spool once acknowledged, so the state needed to continue (next seq, last sample
//! time, the board and its clock) is kept in a small journal file per open session,
//! `spool/open/{session_id}.json`, rewritten atomically after every spooled batch and at a
//! re-plug of the board.
//!
//! The rule (documented for patients in docs/patient-guide.md):
//! - an unfinished session is **resumed** when the same board (device id from its hello)
//!   on the same side doing the same exercise starts a session at most
//!   [`RESUME_WITHIN_MS`] (10 minutes) after the session's last spooled sample;
//! - every other unfinished session is **closed**: its end entry is spooled with the last
//!   seq and time it reached (at start-up for those already too old or without a
//!   journal, at the first session start for the others).
//!
//! Clock jumps (NTP step, a changed date, waking from sleep): the pause is measured on the
//! computer's wall clock, which a jump moves. A clock set forward makes the pause look
//! long, a clock set back makes it negative; either way the session is **closed**, not
//! resumed (a wall clock set back by more than [`CLOCK_SET_BACK_TOLERANCE_MS`] can no
//! longer say how long the pause was, and a negative age must not keep a session resumable
//! until the clock catches up). Closing loses nothing: the end entry goes after the
//! session's spooled batches, and its end time is the start plus the last sample's session
//! time (board time), not the wall clock. At worst one session is split in two. Sample
//! times never come from the wall clock, so a jump during a session changes nothing in its
//! data; the patient is told about the jump ([`WallClockWatch`]).
//!
//! Size: over 800 lines, of which 400 are the tests (from `mod tests`); the rule above and
//! its clock arithmetic are one concept, not split further.

use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use telearm_wire::{AgentMessage, SessionStart};
use uuid::Uuid;

use crate::spool::{EntryKey, SpooledBatch, decode_entry};

/// Longest pause (from the last spooled sample to the next session start) after which a
/// session is resumed rather than closed and a new one started.
pub const RESUME_WITHIN_MS: i64 = 10 * 60 * 1000;

/// A wall clock this far behind an unfinished session's last sample (an NTP correction
/// of a clock that ran fast) still lets the session be resumed; further back, it is closed.
pub const CLOCK_SET_BACK_TOLERANCE_MS: i64 = 60_000;

/// A step of the wall clock against the monotonic clock larger than this is a clock jump
/// to tell the patient about (NTP slews small corrections; it steps only large ones).
pub const CLOCK_JUMP_MS: i64 = 60_000;

/// A board clock is taken to have run on without a restart when its advance agrees with
/// the wall clock's within this much plus [`CLOCK_AGREEMENT_FRACTION`] of the pause.
const CLOCK_AGREEMENT_US: i64 = 1_000_000;
const CLOCK_AGREEMENT_FRACTION: f64 = 0.1;

/// The journal of an open session (what a restarted agent needs to continue it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OpenSession {
    pub session_id: Uuid,
    /// Device id from the board's hello.
    pub board_device_id: u64,
    /// `right` or `left`.
    pub side: String,
    pub exercise: String,
    pub started_at_unix_ms: i64,
    pub sample_rate_hz: f32,
    /// Seq of the next batch (every seq below it is spooled or acknowledged).
    pub next_seq: u64,
    /// Session time of the last spooled sample (-1: none yet).
    pub last_t_us: i64,
    /// The board's own microsecond counter at that sample (wraps at 2^32).
    pub last_board_t_us: Option<u32>,
    /// No re-plug since that sample: any later sample of the session is on the same board
    /// clock, its counter `last_board_t_us` plus the session time since. A batch spooled
    /// after this journal (a crash between the spool write and the journal's) is then
    /// still placed on the board's time axis on resume. False after a re-plug until the
    /// next batch is journaled, and in journals written before this field existed (the
    /// pause is then measured by the wall clock).
    #[serde(default)]
    pub board_clock_continues: bool,
    /// Wall clock (real, not backdated) when that sample was spooled.
    pub last_sample_unix_ms: i64,
}

#[derive(Debug, thiserror::Error)]
#[error("session journal {path}: {source} (check that the disk is writable)")]
pub struct JournalError {
    path: PathBuf,
    source: std::io::Error,
}

/// The journal directory of a spool.
pub struct Journal {
    dir: PathBuf,
}

impl Journal {
    pub fn new(spool_dir: &Path) -> Self {
        Journal {
            dir: spool_dir.join("open"),
        }
    }

    fn path(&self, id: Uuid) -> PathBuf {
        self.dir.join(format!("{id}.json"))
    }

    /// Writes the journal atomically (temp file, fsync, rename, directory fsync): a
    /// crash leaves the previous version or this one, never a mix.
    pub fn save(&self, s: &OpenSession) -> Result<(), JournalError> {
        let path = self.path(s.session_id);
        let err = |source| JournalError {
            path: path.clone(),
            source,
        };
        fs::create_dir_all(&self.dir).map_err(err)?;
        let tmp = path.with_extension("json.tmp");
        let bytes = serde_json::to_vec(s).map_err(|e| err(std::io::Error::other(e)))?;
        let mut file = File::create(&tmp).map_err(err)?;
        file.write_all(&bytes).map_err(err)?;
        file.sync_all().map_err(err)?;
        drop(file);
        fs::rename(&tmp, &path).map_err(err)?;
        File::open(&self.dir)
            .and_then(|d| d.sync_all())
            .map_err(err)
    }

    pub fn remove(&self, id: Uuid) -> Result<(), JournalError> {
        let path = self.path(id);
        match fs::remove_file(&path) {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(source) => Err(JournalError { path, source }),
        }
    }

    /// Every readable journal (a damaged one is ignored: its session is then closed from
    /// what the spool holds).
    pub fn load_all(&self) -> Vec<OpenSession> {
        let Ok(entries) = fs::read_dir(&self.dir) else {
            return Vec::new();
        };
        let mut out: Vec<OpenSession> = entries
            .filter_map(Result::ok)
            .map(|e| e.path())
            .filter(|p| p.extension().is_some_and(|x| x == "json"))
            .filter_map(|p| fs::read(p).ok())
            .filter_map(|b| serde_json::from_slice(&b).ok())
            .collect();
        out.sort_by_key(|s| s.last_sample_unix_ms);
        out
    }
}

/// A session with a start entry and no end entry in the spool.
#[derive(Debug, Clone, PartialEq)]
pub struct Unfinished {
    pub start: SessionStart,
    pub journal: Option<OpenSession>,
    /// Highest batch seq still in the spool, and the time of its last sample.
    pub spooled_last: Option<(u64, i64)>,
}

impl Unfinished {
    /// Seq of the next batch: after the journal's and after anything spooled (the journal
    /// is written just after its batch, so a crash in between leaves the batch ahead).
    pub fn next_seq(&self) -> u64 {
        let journal = self.journal.as_ref().map_or(0, |j| j.next_seq);
        let spooled = self.spooled_last.map_or(0, |(seq, _)| seq + 1);
        journal.max(spooled)
    }

    pub fn last_t_us(&self) -> i64 {
        let journal = self.journal.as_ref().map_or(-1, |j| j.last_t_us);
        let spooled = self.spooled_last.map_or(-1, |(_, t)| t);
        journal.max(spooled)
    }

    /// The end entry that closes it where it stopped.
    pub fn end_message(&self) -> AgentMessage {
        AgentMessage::SessionEnd {
            session_id: self.start.session_id,
            ended_at_unix_ms: self.start.started_at_unix_ms + self.last_t_us().max(0) / 1000,
            last_seq: self.next_seq().checked_sub(1),
        }
    }
}

/// The next set index of a session: one past the highest set mark of it still in the
/// spool (a session's marks stay there until its end is acknowledged, upload.rs), else 0.
pub fn next_set_index(spool: &std::sync::Mutex<crate::spool::Spool>, session: Uuid) -> u32 {
    let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
    spool
        .pending()
        .unwrap_or_default()
        .iter()
        .filter_map(|e| match e.key? {
            EntryKey::SetStart {
                session: s,
                set_index,
            }
            | EntryKey::SetEnd {
                session: s,
                set_index,
            } if s == session => Some(set_index),
            _ => None,
        })
        .max()
        .map_or(0, |m| m + 1)
}

/// The next field span index of a session: one past the highest of it still in the
/// spool (kept there until the session's end is acknowledged, like set marks), else 0.
pub fn next_field_span_index(spool: &std::sync::Mutex<crate::spool::Spool>, session: Uuid) -> u32 {
    let spool = spool.lock().unwrap_or_else(|e| e.into_inner());
    spool
        .pending()
        .unwrap_or_default()
        .iter()
        .filter_map(|e| match e.key? {
            EntryKey::Field {
                session: s,
                span_index,
            } if s == session => Some(span_index),
            _ => None,
        })
        .max()
        .map_or(0, |m| m + 1)
}

/// Finds the unfinished sessions among the spool's entries (in sending order).
pub fn unfinished_sessions(pending: &[SpooledBatch], journals: &[OpenSession]) -> Vec<Unfinished> {
    let mut starts: Vec<SessionStart> = Vec::new();
    let mut ended: Vec<Uuid> = Vec::new();
    let mut last_batch: Vec<(Uuid, u64, &SpooledBatch)> = Vec::new();
    for entry in pending {
        match entry.key {
            Some(EntryKey::SessionStart(_)) => {
                if let Ok(AgentMessage::SessionStart(s)) = decode_entry(&entry.payload) {
                    starts.push(s);
                }
            }
            Some(EntryKey::SessionEnd(id)) => ended.push(id),
            Some(EntryKey::Batch { session: id, seq }) => {
                match last_batch.iter_mut().find(|(i, _, _)| *i == id) {
                    Some(slot) if slot.1 < seq => *slot = (id, seq, entry),
                    Some(_) => {}
                    None => last_batch.push((id, seq, entry)),
                }
            }
            _ => {}
        }
    }
    starts
        .into_iter()
        .filter(|s| !ended.contains(&s.session_id))
        .map(|start| {
            let spooled_last = last_batch
                .iter()
                .find(|(i, _, _)| *i == start.session_id)
                .and_then(|(_, seq, entry)| match decode_entry(&entry.payload) {
                    Ok(AgentMessage::Batch(b)) => b.samples.last().map(|last| (*seq, last.t_us)),
                    _ => None,
                });
            Unfinished {
                journal: journals
                    .iter()
                    .find(|j| j.session_id == start.session_id)
                    .cloned(),
                start,
                spooled_last,
            }
        })
        .collect()
}

/// The board and session about to start.
#[derive(Debug, Clone, PartialEq)]
pub struct Wanted<'a> {
    pub board_device_id: u64,
    pub side: &'a str,
    pub exercise: &'a str,
}

/// What to do with the unfinished sessions.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Decision {
    /// The session to continue.
    pub resume: Option<Unfinished>,
    /// Sessions to close now (spool their end entries).
    pub close: Vec<Unfinished>,
    /// Sessions left for the moment a session starts (recent, board not yet known).
    pub keep: Vec<Unfinished>,
}

fn resumable(u: &Unfinished, now_unix_ms: i64) -> bool {
    u.journal.as_ref().is_some_and(|j| {
        let age = now_unix_ms - j.last_sample_unix_ms;
        // A wall clock set back a little (NTP) is no reason to split the session; one set
        // back further cannot measure the pause (module documentation).
        (-CLOCK_SET_BACK_TOLERANCE_MS..=RESUME_WITHIN_MS).contains(&age)
    })
}

/// How far (ms) the wall clock is behind the latest time an unfinished session recorded
/// (its last spooled sample, else its start), when that is more than the tolerance: the
/// computer's clock was set back since, and the patient should check it.
pub fn clock_set_back_ms(u: &Unfinished, now_unix_ms: i64) -> Option<i64> {
    let latest = u.journal.as_ref().map_or(u.start.started_at_unix_ms, |j| {
        j.last_sample_unix_ms.max(u.start.started_at_unix_ms)
    });
    let behind = latest - now_unix_ms;
    (behind > CLOCK_SET_BACK_TOLERANCE_MS).then_some(behind)
}

/// Applies the rule in the module documentation. `wanted` is `None` at start-up (the
/// board is not known yet): then only sessions that can no longer be resumed are closed.
pub fn decide(unfinished: Vec<Unfinished>, now_unix_ms: i64, wanted: Option<&Wanted>) -> Decision {
    let mut d = Decision::default();
    for u in unfinished {
        if !resumable(&u, now_unix_ms) {
            d.close.push(u);
            continue;
        }
        let Some(w) = wanted else {
            d.keep.push(u);
            continue;
        };
        let matches = u.journal.as_ref().is_some_and(|j| {
            j.board_device_id == w.board_device_id && j.side == w.side && j.exercise == w.exercise
        });
        let newer = |r: &Unfinished| {
            let t = |x: &Unfinished| {
                x.journal
                    .as_ref()
                    .map_or(i64::MIN, |j| j.last_sample_unix_ms)
            };
            t(&u) > t(r)
        };
        if matches && d.resume.as_ref().is_none_or(newer) {
            if let Some(older) = d.resume.replace(u) {
                d.close.push(older);
            }
        } else {
            d.close.push(u);
        }
    }
    d
}

/// Where a recorder left off: the last sample's session time, the board's counter at it,
/// and the session clock (wall time since the session's time zero) at it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Anchor {
    pub last_t_us: i64,
    pub last_board_t_us: Option<u32>,
    pub clock_us: i64,
}

/// Session time of the first sample after a pause in the stream (board re-plugged, agent
/// restarted): if the board's counter advanced as much as the wall clock did, the board
/// ran on and its clock keeps the exact spacing; otherwise (board restarted, or a board
/// clock running at another pace such as a sped-up simulator) the wall clock measures the
/// pause. Always after the last sample.
pub fn continuation_t_us(anchor: &Anchor, board_t_us: u32, clock_now_us: i64) -> i64 {
    let wall_us = (clock_now_us - anchor.clock_us).max(0);
    let board_us = anchor
        .last_board_t_us
        .map(|last| i64::from(board_t_us.wrapping_sub(last)));
    let tolerance = CLOCK_AGREEMENT_US + (wall_us as f64 * CLOCK_AGREEMENT_FRACTION) as i64;
    let pause_us = match board_us {
        Some(b) if (b - wall_us).abs() <= tolerance => b,
        _ => wall_us,
    };
    (anchor.last_t_us + pause_us).max(anchor.last_t_us + 1)
}

/// How far behind the board the agent reads: the board stamps every sample, the agent
/// sees it later by the serial latency plus any backlog (a restarted agent first reads what
/// the board sent while nobody read; a loaded computer falls behind). The least
/// `arrival - board time` since the board connected is the latency alone; a sample's lag
/// is its excess over that. Pauses are measured between the samples' estimated emit times
/// (arrival minus lag), so a backlog read after a restart does not make the board's clock
/// look as if it had not run on ([`continuation_t_us`]).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ReadLag {
    min_arrival_minus_board_us: Option<i64>,
}

impl ReadLag {
    /// Forgets the board's clock (re-plugged: it restarts).
    pub fn reset(&mut self) {
        self.min_arrival_minus_board_us = None;
    }

    /// Records a reading stamped `board_us` (board time, unwrapped) that arrived at
    /// `arrival_us` (any monotonic clock); returns its lag, us (0 for the least lagged).
    pub fn observe(&mut self, board_us: i64, arrival_us: i64) -> i64 {
        let d = arrival_us - board_us;
        let least = self.min_arrival_minus_board_us.map_or(d, |m| m.min(d));
        self.min_arrival_minus_board_us = Some(least);
        d - least
    }
}

/// Watches the computer's wall clock against the monotonic clock (which no clock setting,
/// NTP step or suspend moves: Linux CLOCK_MONOTONIC stops while the computer sleeps), to
/// notice a wall-clock jump while the agent runs. Compares consecutive readings, so a slow
/// NTP slew never adds up to a jump.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WallClockWatch {
    wall_ms: i64,
    monotonic_ms: i64,
}

impl WallClockWatch {
    pub fn new(wall_ms: i64, monotonic_ms: i64) -> Self {
        WallClockWatch {
            wall_ms,
            monotonic_ms,
        }
    }

    /// The jump (ms, positive: forward) when the wall clock moved more than
    /// [`CLOCK_JUMP_MS`] away from the monotonic clock since the previous reading.
    pub fn observe(&mut self, wall_ms: i64, monotonic_ms: i64) -> Option<i64> {
        let step_ms = (wall_ms - self.wall_ms) - (monotonic_ms - self.monotonic_ms);
        *self = WallClockWatch::new(wall_ms, monotonic_ms);
        (step_ms.abs() > CLOCK_JUMP_MS).then_some(step_ms)
    }
}

pub use crate::messages::hours_minutes;

/// `HH:MM` of a Unix time in the local time zone (UTC, marked, when it is not known).
pub fn clock_time(unix_ms: i64, local_offset_s: Option<i32>) -> String {
    let offset = i64::from(local_offset_s.unwrap_or(0));
    let minutes = (unix_ms.div_euclid(1000) + offset).div_euclid(60);
    let (h, m) = (
        minutes.div_euclid(60).rem_euclid(24),
        minutes.rem_euclid(60),
    );
    match local_offset_s {
        Some(_) => format!("{h:02}:{m:02}"),
        None => format!("{h:02}:{m:02} UTC"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spool::Spool;
    use telearm_wire::{Batch, Sample, Side};

    const NOW: i64 = 1_797_120_000_000;
    const DEVICE: u64 = 0x5349_4D00_0000_0001;

    fn start(id: Uuid) -> SessionStart {
        SessionStart {
            session_id: id,
            side: Side::Right,
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: NOW - 120_000,
            sample_rate_hz: 100.0,
            calibration_quality: 1.0,
        }
    }

    fn journal(id: Uuid, age_ms: i64) -> OpenSession {
        OpenSession {
            session_id: id,
            board_device_id: DEVICE,
            side: "right".into(),
            exercise: "elbow_flexion".into(),
            started_at_unix_ms: NOW - 120_000,
            sample_rate_hz: 100.0,
            next_seq: 7,
            last_t_us: 69_990_000,
            last_board_t_us: Some(80_000_000),
            board_clock_continues: true,
            last_sample_unix_ms: NOW - age_ms,
        }
    }

    fn unfinished(id: Uuid, age_ms: i64) -> Unfinished {
        Unfinished {
            start: start(id),
            journal: Some(journal(id, age_ms)),
            spooled_last: None,
        }
    }

    fn wanted() -> Wanted<'static> {
        Wanted {
            board_device_id: DEVICE,
            side: "right",
            exercise: "elbow_flexion",
        }
    }

    #[test]
    fn spool_entries_tell_which_sessions_are_unfinished_and_where_they_stopped() {
        let tmp = tempfile::tempdir().unwrap();
        let (mut spool, _) = Spool::open(tmp.path(), 1 << 20).unwrap();
        let (open, closed) = (Uuid::new_v4(), Uuid::new_v4());
        let batch = |id, seq: u64| {
            AgentMessage::Batch(Batch {
                session_id: id,
                seq,
                samples: (0..3)
                    .map(|i| Sample {
                        t_us: (seq as i64 * 3 + i) * 10_000,
                        angles_deg: [0.0; 7],
                        orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                    })
                    .collect(),
            })
        };
        let end = AgentMessage::SessionEnd {
            session_id: closed,
            ended_at_unix_ms: NOW,
            last_seq: Some(0),
        };
        for msg in [
            AgentMessage::SessionStart(start(closed)),
            AgentMessage::SessionStart(start(open)),
            batch(closed, 0),
            batch(open, 4),
            batch(open, 5),
            end,
        ] {
            spool
                .push(&crate::upload::entry_label(&msg), msg.to_json().as_bytes())
                .unwrap();
        }
        let found = unfinished_sessions(&spool.pending().unwrap(), &[]);
        assert_eq!(found.len(), 1);
        assert_eq!(found[0].start.session_id, open);
        // Batch 5 holds samples 15..17: the next seq is 6, the last time 170 ms.
        assert_eq!(found[0].spooled_last, Some((5, 170_000)));
        assert_eq!(found[0].next_seq(), 6);
        assert_eq!(
            found[0].end_message(),
            AgentMessage::SessionEnd {
                session_id: open,
                ended_at_unix_ms: NOW - 120_000 + 170,
                last_seq: Some(5),
            }
        );
        // The journal is ahead of the spool once batches are acknowledged and removed.
        let j = journal(open, 1000);
        let found = unfinished_sessions(&spool.pending().unwrap(), std::slice::from_ref(&j));
        assert_eq!(found[0].next_seq(), 7);
        assert_eq!(found[0].last_t_us(), 69_990_000);
    }

    #[test]
    fn journal_round_trips_and_is_removed() {
        let tmp = tempfile::tempdir().unwrap();
        let journal_dir = Journal::new(tmp.path());
        let a = journal(Uuid::new_v4(), 5000);
        let b = journal(Uuid::new_v4(), 1000);
        journal_dir.save(&a).unwrap();
        journal_dir.save(&b).unwrap();
        let mut a2 = a.clone();
        a2.next_seq = 8;
        journal_dir.save(&a2).unwrap();
        assert_eq!(journal_dir.load_all(), vec![a2, b.clone()]);
        journal_dir.remove(b.session_id).unwrap();
        journal_dir.remove(b.session_id).unwrap();
        assert_eq!(journal_dir.load_all().len(), 1);
    }

    #[test]
    fn a_recent_session_of_the_same_board_side_and_exercise_is_resumed() {
        let id = Uuid::new_v4();
        let d = decide(vec![unfinished(id, 30_000)], NOW, Some(&wanted()));
        assert_eq!(d.resume.map(|u| u.start.session_id), Some(id));
        assert!(d.close.is_empty() && d.keep.is_empty());
        // Exactly at the limit still resumes; one millisecond later it does not.
        let d = decide(vec![unfinished(id, RESUME_WITHIN_MS)], NOW, Some(&wanted()));
        assert!(d.resume.is_some());
        let d = decide(
            vec![unfinished(id, RESUME_WITHIN_MS + 1)],
            NOW,
            Some(&wanted()),
        );
        assert!(d.resume.is_none());
        assert_eq!(d.close.len(), 1);
    }

    #[test]
    fn another_board_side_or_exercise_closes_the_old_session() {
        let id = Uuid::new_v4();
        for w in [
            Wanted {
                board_device_id: DEVICE + 1,
                ..wanted()
            },
            Wanted {
                side: "left",
                ..wanted()
            },
            Wanted {
                exercise: "shoulder_flexion",
                ..wanted()
            },
        ] {
            let d = decide(vec![unfinished(id, 1000)], NOW, Some(&w));
            assert!(d.resume.is_none(), "{w:?}");
            assert_eq!(d.close.len(), 1, "{w:?}");
        }
    }

    #[test]
    fn at_start_up_only_sessions_too_old_or_without_journal_are_closed() {
        let (recent, old, bare) = (Uuid::new_v4(), Uuid::new_v4(), Uuid::new_v4());
        let mut no_journal = unfinished(bare, 0);
        no_journal.journal = None;
        let d = decide(
            vec![
                unfinished(recent, 1000),
                unfinished(old, 3_600_000),
                no_journal,
            ],
            NOW,
            None,
        );
        assert!(d.resume.is_none());
        let ids = |v: &[Unfinished]| v.iter().map(|u| u.start.session_id).collect::<Vec<_>>();
        assert_eq!(ids(&d.keep), vec![recent]);
        assert_eq!(ids(&d.close), vec![old, bare]);
    }

    #[test]
    fn of_two_matching_sessions_the_newer_is_resumed_and_the_other_closed() {
        let (older, newer) = (Uuid::new_v4(), Uuid::new_v4());
        let d = decide(
            vec![unfinished(newer, 2000), unfinished(older, 9000)],
            NOW,
            Some(&wanted()),
        );
        assert_eq!(d.resume.map(|u| u.start.session_id), Some(newer));
        assert_eq!(d.close[0].start.session_id, older);
    }

    #[test]
    fn a_wall_clock_set_back_or_forward_by_hours_closes_the_session_and_ends_it_on_board_time() {
        const HOUR_MS: i64 = 3_600_000;
        // Age = now - last sample: -3 h (clock set back to before the session's start,
        // which was 2 min before its last sample) and +5 h (clock set forward).
        for age_ms in [-3 * HOUR_MS, 5 * HOUR_MS] {
            let id = Uuid::new_v4();
            // At start-up it is closed at once, not kept for a resume that could only
            // become possible once the clock caught up.
            let d = decide(vec![unfinished(id, age_ms)], NOW, None);
            assert!(d.keep.is_empty() && d.resume.is_none(), "{age_ms}");
            assert_eq!(d.close.len(), 1, "{age_ms}");
            // Its end: the start plus the last sample's session time (69.99 s), whatever
            // the clock says now; last seq 6 (the journal's next seq is 7).
            assert_eq!(
                d.close[0].end_message(),
                AgentMessage::SessionEnd {
                    session_id: id,
                    ended_at_unix_ms: NOW - 120_000 + 69_990,
                    last_seq: Some(6),
                },
                "{age_ms}"
            );
            // Nor is it resumed at a session start of the same board.
            let d = decide(vec![unfinished(id, age_ms)], NOW, Some(&wanted()));
            assert!(d.resume.is_none(), "{age_ms}");
            assert_eq!(d.close.len(), 1, "{age_ms}");
        }
        // Set back by up to a minute (an NTP correction) it still resumes; 1 ms more
        // does not.
        let id = Uuid::new_v4();
        for (age_ms, resumed) in [
            (-30_000, true),
            (-CLOCK_SET_BACK_TOLERANCE_MS, true),
            (-CLOCK_SET_BACK_TOLERANCE_MS - 1, false),
        ] {
            let d = decide(vec![unfinished(id, age_ms)], NOW, Some(&wanted()));
            assert_eq!(d.resume.is_some(), resumed, "{age_ms}");
        }
    }

    #[test]
    fn a_clock_behind_the_sessions_last_record_is_reported_with_how_far() {
        let id = Uuid::new_v4();
        // Journal: last sample 3 h after now.
        assert_eq!(
            clock_set_back_ms(&unfinished(id, -10_800_000), NOW),
            Some(10_800_000)
        );
        // Within the tolerance, or a clock ahead: nothing to report.
        assert_eq!(clock_set_back_ms(&unfinished(id, -60_000), NOW), None);
        assert_eq!(clock_set_back_ms(&unfinished(id, 18_000_000), NOW), None);
        // Without a journal the session's start tells (2 min before NOW here).
        let mut bare = unfinished(id, 0);
        bare.journal = None;
        assert_eq!(clock_set_back_ms(&bare, NOW - 3_720_000), Some(3_600_000));
        assert_eq!(clock_set_back_ms(&bare, NOW), None);
    }

    #[test]
    fn the_wall_clock_watch_reports_steps_and_not_slew() {
        let wall0 = NOW;
        let mut watch = WallClockWatch::new(wall0, 0);
        // 100 ms readings, the wall clock slewed by NTP (+0.5 ms per reading, 60 s of
        // readings: 300 ms in all): never a jump.
        for i in 1..=600 {
            assert_eq!(watch.observe(wall0 + i * 100 + i / 2, i * 100), None, "{i}");
        }
        // Set forward by 6 h between two readings 100 ms apart.
        let (wall, mono) = (wall0 + 60_300, 60_000);
        assert_eq!(
            watch.observe(wall + 100 + 21_600_000, mono + 100),
            Some(21_600_000)
        );
        // Reported once: the next reading is normal again.
        assert_eq!(watch.observe(wall + 200 + 21_600_000, mono + 200), None);
        // Set back by 5 h; a 61 s step counts, a 59 s one does not.
        assert_eq!(
            watch.observe(wall + 300 + 21_600_000 - 18_000_000, mono + 300),
            Some(-18_000_000)
        );
        let mut watch = WallClockWatch::new(0, 0);
        assert_eq!(watch.observe(61_100, 100), Some(61_000));
        assert_eq!(watch.observe(120_200, 200), None);
    }

    #[test]
    fn clock_jumps_are_described_in_hours_and_minutes() {
        assert_eq!(hours_minutes(21_600_000), "6 h 00 min");
        assert_eq!(hours_minutes(21_600_000 - 1), "6 h 00 min");
        assert_eq!(
            hours_minutes(-(5 * 3_600_000 + 3 * 60_000 + 29_999)),
            "5 h 03 min"
        );
        assert_eq!(
            hours_minutes(5 * 3_600_000 + 3 * 60_000 + 30_000),
            "5 h 04 min"
        );
        assert_eq!(hours_minutes(12 * 60_000), "12 min");
        assert_eq!(hours_minutes(59 * 60_000 + 45_000), "1 h 00 min");
        let jump = |step_ms| crate::messages::Msg::ClockJumped { step_ms }.to_string();
        assert!(jump(21_600_000).starts_with("The computer's clock jumped forward by 6 h 00 min"));
        assert!(jump(-18_000_000).starts_with("The computer's clock jumped back by 5 h 00 min"));
    }

    #[test]
    fn time_continues_on_the_board_clock_when_it_ran_on() {
        // Last sample at session 69.99 s, board counter 80 s; the agent comes back 12.5 s
        // (wall) later and the board counter says 12.5 s passed too: exact spacing.
        let anchor = Anchor {
            last_t_us: 69_990_000,
            last_board_t_us: Some(80_000_000),
            clock_us: 69_990_000,
        };
        assert_eq!(
            continuation_t_us(&anchor, 92_500_000, 69_990_000 + 12_480_000),
            69_990_000 + 12_500_000
        );
        // Across the counter's wrap at 2^32 us.
        let wrapping = Anchor {
            last_board_t_us: Some(u32::MAX - 4_999_999),
            ..anchor
        };
        assert_eq!(
            continuation_t_us(&wrapping, 5_000_000, 69_990_000 + 10_000_000),
            69_990_000 + 10_000_000
        );
    }

    #[test]
    fn time_continues_on_the_wall_clock_when_the_board_restarted() {
        let anchor = Anchor {
            last_t_us: 69_990_000,
            last_board_t_us: Some(80_000_000),
            clock_us: 69_990_000,
        };
        // Re-plugged board: its counter restarted near zero.
        assert_eq!(
            continuation_t_us(&anchor, 150_000, 69_990_000 + 30_000_000),
            69_990_000 + 30_000_000
        );
        // No board time known (journal from a board without one) and no pause measured:
        // still strictly after the last sample.
        let unknown = Anchor {
            last_board_t_us: None,
            ..anchor
        };
        assert_eq!(
            continuation_t_us(&unknown, 0, 69_990_000 - 5),
            69_990_000 + 1
        );
    }

    #[test]
    fn clock_time_formats_local_and_utc() {
        // 1797120000000 ms = 2026-12-12 00:00:00 UTC (1797120000 / 86400 = 20800 days).
        assert_eq!(clock_time(NOW + (14 * 60 + 5) * 60_000, None), "14:05 UTC");
        assert_eq!(
            clock_time(NOW + (14 * 60 + 5) * 60_000, Some(3600)),
            "15:05"
        );
        assert_eq!(clock_time(NOW + 30 * 60_000, Some(-3600)), "23:30");
    }

    #[test]
    fn read_lag_is_the_excess_over_the_least_latency() {
        let mut lag = ReadLag::default();
        // A restarted agent reads 2 s of backlog in 0.1 s, then keeps up with 3 ms latency.
        assert_eq!(lag.observe(0, 2_003_000), 0);
        assert_eq!(lag.observe(1_000_000, 2_050_000), 0);
        assert_eq!(lag.observe(2_000_000, 2_103_000), 0);
        assert_eq!(lag.observe(3_000_000, 3_003_000), 0);
        // Looking back, the first reading was 2 s late; a later one 0.5 s behind.
        assert_eq!(lag.observe(4_000_000, 4_503_000), 500_000);
        lag.reset();
        assert_eq!(lag.observe(0, 10_000_000), 0);
    }

    /// The agent killed while the board runs on; the restarted agent reads a backlog and,
    /// loaded, is still 2.5 s behind at its first resumed sample. Measured on arrival
    /// times, the board's 10 s advance against 12.5 s of wall clock is outside the
    /// tolerance (1 s + 10 %) and the wall clock would place the sample; on emit times the
    /// board's spacing holds exactly.
    #[test]
    fn a_lagging_restart_keeps_the_board_spacing() {
        let anchor = Anchor {
            last_t_us: 60_000_000,
            last_board_t_us: Some(100_000_000),
            clock_us: 60_000_000,
        };
        let board_now = 110_000_000u32;
        let arrival_clock = 60_000_000 + 12_500_000;
        assert_eq!(
            continuation_t_us(&anchor, board_now, arrival_clock),
            72_500_000
        );
        let lag_us = 2_500_000;
        assert_eq!(
            continuation_t_us(&anchor, board_now, arrival_clock - lag_us),
            70_000_000
        );
    }
}
