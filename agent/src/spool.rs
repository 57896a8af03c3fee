//! Durable store-and-forward spool for upload batches.
//!
//! Every batch is written here (and fsync'ed) before it is sent, and removed only after
//! the server has acknowledged it, so a crash, a reboot or a dropped connection loses
//! nothing: on restart the agent resends whatever is still here, in order.
//!
//! Layout: one file per entry in the spool directory, named `{order:016}-{label}.batch`;
//! `order` is a spool-wide counter, so sorting the names gives the sending order across
//! sessions, and `label` is an [`EntryKey`] written out (`SESSION-a-start`,
//! `SESSION-b0000000042`, `SESSION-m00003-a-set-start`, ..., `SESSION-z-end`): the spool's
//! readers (the uploader, resume.rs) use the typed key, never the label's characters. A
//! file is `MAGIC (8 bytes) | payload length (u32 LE) | CRC-32 of the payload (u32 LE) |
//! payload`. The payload is what is sent ([`encode_entry`]): a batch as its binary frame
//! (telearm-wire, docs/ingest-protocol.md "Binary batch frames"), everything else as its
//! JSON message; batches spooled as JSON by earlier versions stay readable
//! ([`decode_entry`]).
//! Files are written to a `.tmp` name, fsync'ed, renamed, and the directory fsync'ed, so a
//! file either exists whole or not at all; a `.tmp` left by a crash is deleted on open.

use std::fs::{self, File};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use telearm_wire::{AgentMessage, Batch, PainPhase, WireError};
use uuid::Uuid;

const MAGIC: &[u8; 8] = b"TLSPOOL1";
const HEADER_LEN: usize = 16;

#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    #[error("spool directory {path}: {source} (check that the disk is mounted and writable)")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "spool is full ({used_bytes} of {limit_bytes} bytes queued): this batch was not stored; \
         connect to the internet so the queue can drain, or raise --spool-limit-mb"
    )]
    Full { used_bytes: u64, limit_bytes: u64 },
    #[error(
        "a message could not be encoded for the queue ({0}); it was not stored (this is a bug \
         in the agent: please report it with agent.log)"
    )]
    Encode(#[from] WireError),
}

/// What a spool entry is: its session and kind (and its place among the session's
/// entries). The label of its file is this key written out ([`EntryKey::label`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum EntryKey {
    SessionStart(Uuid),
    Batch { session: Uuid, seq: u64 },
    SetStart { session: Uuid, set_index: u32 },
    SetEnd { session: Uuid, set_index: u32 },
    Pain { session: Uuid, phase: PainPhase },
    Field { session: Uuid, span_index: u32 },
    SessionEnd(Uuid),
}

impl EntryKey {
    /// The key of a message to spool (`None` for the hello, which is never spooled).
    pub fn of(msg: &AgentMessage) -> Option<EntryKey> {
        Some(match msg {
            AgentMessage::SessionStart(s) => EntryKey::SessionStart(s.session_id),
            AgentMessage::Batch(b) => EntryKey::Batch {
                session: b.session_id,
                seq: b.seq,
            },
            AgentMessage::SetStart(m) => EntryKey::SetStart {
                session: m.session_id,
                set_index: m.set_index,
            },
            AgentMessage::SetEnd(m) => EntryKey::SetEnd {
                session: m.session_id,
                set_index: m.set_index,
            },
            AgentMessage::Pain(p) => EntryKey::Pain {
                session: p.session_id,
                phase: p.phase,
            },
            AgentMessage::Field(f) => EntryKey::Field {
                session: f.session_id,
                span_index: f.span_index,
            },
            AgentMessage::SessionEnd { session_id, .. } => EntryKey::SessionEnd(*session_id),
            AgentMessage::Hello { .. } => return None,
        })
    }

    /// The session the entry belongs to.
    pub fn session(&self) -> Uuid {
        match *self {
            EntryKey::SessionStart(s) | EntryKey::SessionEnd(s) => s,
            EntryKey::Batch { session, .. }
            | EntryKey::SetStart { session, .. }
            | EntryKey::SetEnd { session, .. }
            | EntryKey::Pain { session, .. }
            | EntryKey::Field { session, .. } => session,
        }
    }

    /// The file-name label: start and end sort around the batches of their session, set
    /// marks in set order, field spans in span order (the format of every agent version,
    /// so old spools read).
    pub fn label(&self) -> String {
        match *self {
            EntryKey::SessionStart(s) => format!("{s}-a-start"),
            EntryKey::Batch { session, seq } => format!("{session}-b{seq:010}"),
            EntryKey::SetStart { session, set_index } => {
                format!("{session}-m{set_index:05}-a-set-start")
            }
            EntryKey::SetEnd { session, set_index } => {
                format!("{session}-m{set_index:05}-b-set-end")
            }
            EntryKey::Pain { session, phase } => format!("{session}-p-pain-{}", phase.name()),
            EntryKey::Field {
                session,
                span_index,
            } => format!("{session}-f{span_index:05}"),
            EntryKey::SessionEnd(s) => format!("{s}-z-end"),
        }
    }

    /// The key a label names, if it is one ([`EntryKey::label`]'s inverse).
    pub fn parse(label: &str) -> Option<EntryKey> {
        let session = Uuid::parse_str(label.get(..36)?).ok()?;
        let kind = label.get(36..)?.strip_prefix('-')?;
        Some(match kind {
            "a-start" => EntryKey::SessionStart(session),
            "z-end" => EntryKey::SessionEnd(session),
            "p-pain-before" => EntryKey::Pain {
                session,
                phase: PainPhase::Before,
            },
            "p-pain-after" => EntryKey::Pain {
                session,
                phase: PainPhase::After,
            },
            _ => {
                if let Some(index) = kind.strip_prefix('f') {
                    if index.len() != 5 || !index.bytes().all(|b| b.is_ascii_digit()) {
                        return None;
                    }
                    EntryKey::Field {
                        session,
                        span_index: index.parse().ok()?,
                    }
                } else if let Some(seq) = kind.strip_prefix('b') {
                    if seq.len() != 10 || !seq.bytes().all(|b| b.is_ascii_digit()) {
                        return None;
                    }
                    EntryKey::Batch {
                        session,
                        seq: seq.parse().ok()?,
                    }
                } else {
                    let rest = kind.strip_prefix('m')?;
                    let (index, mark) = rest.split_at_checked(5)?;
                    if !index.bytes().all(|b| b.is_ascii_digit()) {
                        return None;
                    }
                    let set_index = index.parse().ok()?;
                    match mark {
                        "-a-set-start" => EntryKey::SetStart { session, set_index },
                        "-b-set-end" => EntryKey::SetEnd { session, set_index },
                        _ => return None,
                    }
                }
            }
        })
    }
}

/// A spooled message as stored: a batch as the binary frame it is sent as, anything else
/// as its JSON text.
pub fn encode_entry(msg: &AgentMessage) -> Result<Vec<u8>, WireError> {
    match msg {
        AgentMessage::Batch(b) => b.to_binary(),
        other => Ok(other.to_json().into_bytes()),
    }
}

/// True for a payload holding a binary batch frame (it starts with the frame's magic,
/// which no JSON text does).
pub fn is_binary_batch(payload: &[u8]) -> bool {
    payload.starts_with(&telearm_wire::binary::MAGIC)
}

/// The message of a payload, binary batch or JSON (older agents spooled batches as JSON).
pub fn decode_entry(payload: &[u8]) -> Result<AgentMessage, WireError> {
    if is_binary_batch(payload) {
        return Batch::from_binary(payload).map(AgentMessage::Batch);
    }
    AgentMessage::parse(&String::from_utf8_lossy(payload))
}

/// A batch waiting in the spool.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpooledBatch {
    pub label: String,
    /// What the entry is, from its label (`None`: a file this agent did not name).
    pub key: Option<EntryKey>,
    pub payload: Vec<u8>,
    file: PathBuf,
}

/// What [`Spool::open`] found on disk.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct OpenReport {
    /// Batches found intact (resent before anything new).
    pub intact: usize,
    /// Files that failed their checksum or were cut short; moved to `corrupt/`.
    pub corrupt: Vec<PathBuf>,
}

pub struct Spool {
    dir: PathBuf,
    limit_bytes: u64,
    used_bytes: u64,
    entries: usize,
    next_order: u64,
}

impl Spool {
    /// Opens (creating if needed) the spool in `dir`, removing half-written temp files and
    /// setting aside corrupt batches (reported, never sent, never silently deleted).
    pub fn open(dir: &Path, limit_bytes: u64) -> Result<(Self, OpenReport), SpoolError> {
        let io = |source| SpoolError::Io {
            path: dir.to_path_buf(),
            source,
        };
        fs::create_dir_all(dir).map_err(io)?;
        let mut report = OpenReport::default();
        let mut spool = Spool {
            dir: dir.to_path_buf(),
            limit_bytes,
            used_bytes: 0,
            entries: 0,
            next_order: 0,
        };
        for name in spool.file_names()? {
            let path = dir.join(&name);
            if name.ends_with(".tmp") {
                fs::remove_file(&path).map_err(io)?;
                continue;
            }
            let Some((order, _)) = parse_name(&name) else {
                continue;
            };
            spool.next_order = spool.next_order.max(order + 1);
            match read_batch_file(&path) {
                Ok(payload) => {
                    report.intact += 1;
                    spool.entries += 1;
                    spool.used_bytes += (payload.len() + HEADER_LEN) as u64;
                }
                Err(_) => {
                    let corrupt_dir = dir.join("corrupt");
                    fs::create_dir_all(&corrupt_dir).map_err(io)?;
                    let dest = corrupt_dir.join(&name);
                    fs::rename(&path, &dest).map_err(io)?;
                    report.corrupt.push(dest);
                }
            }
        }
        Ok((spool, report))
    }

    /// Bytes currently queued (headers included).
    pub fn used_bytes(&self) -> u64 {
        self.used_bytes
    }

    /// Entries currently queued.
    pub fn len(&self) -> usize {
        self.entries
    }

    /// True when nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.entries == 0
    }

    /// True when the queue holds more than 80 % of its limit: time to warn the patient.
    pub fn nearly_full(&self) -> bool {
        self.used_bytes.saturating_mul(5) > self.limit_bytes.saturating_mul(4)
    }

    /// Stores a batch durably. Returns only after the batch is on disk.
    pub fn push(&mut self, label: &str, payload: &[u8]) -> Result<SpooledBatch, SpoolError> {
        let size = (payload.len() + HEADER_LEN) as u64;
        if self.used_bytes + size > self.limit_bytes {
            return Err(SpoolError::Full {
                used_bytes: self.used_bytes,
                limit_bytes: self.limit_bytes,
            });
        }
        let name = format!("{:016}-{}.batch", self.next_order, sanitize(label));
        let path = self.dir.join(&name);
        let tmp = self.dir.join(format!("{name}.tmp"));
        let io = |source| SpoolError::Io {
            path: path.clone(),
            source,
        };
        let mut file = File::create(&tmp).map_err(io)?;
        let mut header = [0u8; HEADER_LEN];
        header[..8].copy_from_slice(MAGIC);
        header[8..12].copy_from_slice(&(payload.len() as u32).to_le_bytes());
        header[12..16].copy_from_slice(&crc32fast::hash(payload).to_le_bytes());
        file.write_all(&header).map_err(io)?;
        file.write_all(payload).map_err(io)?;
        file.sync_all().map_err(io)?;
        drop(file);
        fs::rename(&tmp, &path).map_err(io)?;
        sync_dir(&self.dir).map_err(io)?;
        self.next_order += 1;
        self.used_bytes += size;
        self.entries += 1;
        let label = sanitize(label);
        Ok(SpooledBatch {
            key: EntryKey::parse(&label),
            label,
            payload: payload.to_vec(),
            file: path,
        })
    }

    /// All queued batches in sending order.
    pub fn pending(&self) -> Result<Vec<SpooledBatch>, SpoolError> {
        let mut out = Vec::new();
        for name in self.file_names()? {
            let Some((_, label)) = parse_name(&name) else {
                continue;
            };
            let file = self.dir.join(&name);
            // A file that went bad since open() is skipped here and set aside at next open.
            if let Ok(payload) = read_batch_file(&file) {
                out.push(SpooledBatch {
                    key: EntryKey::parse(&label),
                    label,
                    payload,
                    file,
                });
            }
        }
        Ok(out)
    }

    /// Removes a batch after the server acknowledged it.
    pub fn remove(&mut self, batch: &SpooledBatch) -> Result<(), SpoolError> {
        let io = |source| SpoolError::Io {
            path: batch.file.clone(),
            source,
        };
        match fs::remove_file(&batch.file) {
            Ok(()) => {
                self.entries = self.entries.saturating_sub(1);
                self.used_bytes = self
                    .used_bytes
                    .saturating_sub((batch.payload.len() + HEADER_LEN) as u64);
                sync_dir(&self.dir).map_err(io)
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(e) => Err(io(e)),
        }
    }

    fn file_names(&self) -> Result<Vec<String>, SpoolError> {
        let io = |source| SpoolError::Io {
            path: self.dir.clone(),
            source,
        };
        let mut names: Vec<String> = fs::read_dir(&self.dir)
            .map_err(io)?
            .filter_map(Result::ok)
            .filter(|e| e.file_type().map(|t| t.is_file()).unwrap_or(false))
            .filter_map(|e| e.file_name().into_string().ok())
            .collect();
        names.sort();
        Ok(names)
    }
}

/// Session ids are UUIDs; anything else is made file-name safe (and still unique enough
/// together with the order counter).
fn sanitize(session: &str) -> String {
    session
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// `{order}-{label}.batch` -> (order, label).
fn parse_name(name: &str) -> Option<(u64, String)> {
    let stem = name.strip_suffix(".batch")?;
    let (order, label) = stem.split_once('-')?;
    Some((order.parse().ok()?, label.to_string()))
}

fn read_batch_file(path: &Path) -> std::io::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    File::open(path)?.read_to_end(&mut bytes)?;
    let bad = |what: &str| std::io::Error::new(std::io::ErrorKind::InvalidData, what.to_string());
    let header = bytes.get(..HEADER_LEN).ok_or_else(|| bad("cut short"))?;
    if &header[..8] != MAGIC {
        return Err(bad("bad magic"));
    }
    let len = u32::from_le_bytes([header[8], header[9], header[10], header[11]]) as usize;
    let crc = u32::from_le_bytes([header[12], header[13], header[14], header[15]]);
    let payload = bytes.get(HEADER_LEN..).ok_or_else(|| bad("cut short"))?;
    if payload.len() != len {
        return Err(bad("length mismatch"));
    }
    if crc32fast::hash(payload) != crc {
        return Err(bad("checksum mismatch"));
    }
    Ok(payload.to_vec())
}

fn sync_dir(dir: &Path) -> std::io::Result<()> {
    File::open(dir)?.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    const SESSION: &str = "6f1c2a52-9d4e-4c59-8f41-3a0f0d3e2b11";

    fn label(seq: u64) -> String {
        format!("{SESSION}-b{seq}")
    }

    #[test]
    fn batches_survive_reopen_in_order_and_leave_after_ack() {
        let tmp = tempfile::tempdir().unwrap();
        {
            let (mut spool, report) = Spool::open(tmp.path(), 1 << 20).unwrap();
            assert_eq!(report, OpenReport::default());
            for seq in 0..12u64 {
                spool
                    .push(&label(seq), format!("batch {seq}").as_bytes())
                    .unwrap();
            }
            spool.push("second-session-b0", b"other").unwrap();
        } // dropped as a crash would: nothing flushed after push returned
        let (mut spool, report) = Spool::open(tmp.path(), 1 << 20).unwrap();
        assert_eq!(report.intact, 13);
        let pending = spool.pending().unwrap();
        let labels: Vec<String> = pending.iter().map(|b| b.label.clone()).collect();
        let mut expected: Vec<String> = (0..12).map(label).collect();
        expected.push("second-session-b0".into());
        assert_eq!(labels, expected);
        assert_eq!(pending[3].payload, b"batch 3");
        for b in &pending[..5] {
            spool.remove(b).unwrap();
        }
        spool.push(&label(12), b"batch 12").unwrap();
        let after = Spool::open(tmp.path(), 1 << 20)
            .unwrap()
            .0
            .pending()
            .unwrap();
        assert_eq!(after.len(), 13 - 5 + 1);
        assert_eq!(after[0].payload, b"batch 5");
        assert_eq!(
            after.last().unwrap().payload,
            b"batch 12",
            "new entries queue last"
        );
    }

    #[test]
    fn corrupt_and_half_written_files_are_set_aside_and_the_rest_is_kept() {
        let tmp = tempfile::tempdir().unwrap();
        let (mut spool, _) = Spool::open(tmp.path(), 1 << 20).unwrap();
        for seq in 0..4u64 {
            spool.push(&label(seq), &[seq as u8; 100]).unwrap();
        }
        let pending = spool.pending().unwrap();
        // Flip one payload byte of batch 1, cut batch 2 short, leave a crash's temp file.
        let mut bytes = fs::read(&pending[1].file).unwrap();
        bytes[HEADER_LEN + 10] ^= 0x40;
        fs::write(&pending[1].file, bytes).unwrap();
        let bytes = fs::read(&pending[2].file).unwrap();
        fs::write(&pending[2].file, &bytes[..50]).unwrap();
        let tmp_file = tmp.path().join("0000000000000009-x.batch.tmp");
        fs::write(&tmp_file, b"half").unwrap();

        let (spool, report) = Spool::open(tmp.path(), 1 << 20).unwrap();
        assert_eq!(report.intact, 2);
        assert_eq!(report.corrupt.len(), 2);
        let kept: Vec<u8> = spool
            .pending()
            .unwrap()
            .iter()
            .map(|b| b.payload[0])
            .collect();
        assert_eq!(kept, vec![0, 3]);
        assert!(!tmp_file.exists());
        assert_eq!(spool.used_bytes(), 2 * (100 + HEADER_LEN as u64));
    }

    /// Every kind of entry's key survives its label; labels that are not keys are not.
    #[test]
    fn entry_keys_round_trip_through_their_labels() {
        let session = Uuid::parse_str(SESSION).unwrap();
        let keys = [
            EntryKey::SessionStart(session),
            EntryKey::Batch { session, seq: 42 },
            EntryKey::SetStart {
                session,
                set_index: 3,
            },
            EntryKey::SetEnd {
                session,
                set_index: 3,
            },
            EntryKey::Pain {
                session,
                phase: PainPhase::After,
            },
            EntryKey::Field {
                session,
                span_index: 7,
            },
            EntryKey::SessionEnd(session),
        ];
        for k in keys {
            assert_eq!(EntryKey::parse(&k.label()), Some(k), "{}", k.label());
            assert_eq!(k.session(), session);
        }
        assert_eq!(
            EntryKey::Batch { session, seq: 42 }.label(),
            format!("{SESSION}-b0000000042")
        );
        assert_eq!(
            EntryKey::Field {
                session,
                span_index: 7
            }
            .label(),
            format!("{SESSION}-f00007")
        );
        for bad in [
            "second-session-b0",
            &format!("{SESSION}-b42"),
            &format!("{SESSION}-m3-a-set-start"),
            &format!("{SESSION}-f7"),
            &format!("{SESSION}-q"),
            SESSION,
        ] {
            assert_eq!(EntryKey::parse(bad), None, "{bad}");
        }
    }

    /// A batch is stored as its binary frame (smaller than its JSON: 10032 against 15434
    /// bytes here, more with real angles; and sent as is); a batch
    /// spooled as JSON by an older agent decodes the same.
    #[test]
    fn batches_are_stored_binary_and_old_json_ones_still_read() {
        let batch = Batch {
            session_id: Uuid::parse_str(SESSION).unwrap(),
            seq: 7,
            samples: (0..100)
                .map(|i| telearm_wire::Sample {
                    t_us: i * 10_000,
                    angles_deg: [i as f32 * 0.5; 7],
                    orientations: [[1.0, 0.0, 0.0, 0.0]; 4],
                })
                .collect(),
        };
        let msg = AgentMessage::Batch(batch.clone());
        let stored = encode_entry(&msg).unwrap();
        assert!(is_binary_batch(&stored));
        let json = msg.to_json().into_bytes();
        assert!(
            stored.len() < json.len(),
            "{} vs {}",
            stored.len(),
            json.len()
        );
        assert_eq!(decode_entry(&stored).unwrap(), msg);
        assert_eq!(decode_entry(&json).unwrap(), msg);
        let end = AgentMessage::SessionEnd {
            session_id: batch.session_id,
            ended_at_unix_ms: 5,
            last_seq: Some(7),
        };
        let stored_end = encode_entry(&end).unwrap();
        assert!(!is_binary_batch(&stored_end));
        assert_eq!(decode_entry(&stored_end).unwrap(), end);
        assert!(decode_entry(b"TB garbage").is_err());
    }

    #[test]
    fn full_spool_refuses_with_a_clear_reason() {
        let tmp = tempfile::tempdir().unwrap();
        let (mut spool, _) = Spool::open(tmp.path(), 1000).unwrap();
        for seq in 0..7u64 {
            spool.push(&label(seq), &[0u8; 100]).unwrap();
        }
        assert!(spool.nearly_full());
        let err = spool.push(&label(7), &[0u8; 200]).unwrap_err();
        assert!(err.to_string().contains("spool is full"), "{err}");
        assert_eq!(spool.pending().unwrap().len(), 7);
    }
}
