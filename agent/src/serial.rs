//! The serial link to the board: a reader thread that owns the port, reconnects when the
//! board is unplugged and plugged back, and hands decoded events to the pipeline.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, Sender, channel};
use std::thread::JoinHandle;
use std::time::Duration;

use crate::board::{BoardEvent, BoardStream};

/// Baud rate for UART boards (Arduino Nano: 500 kbaud, 0 % error at 16 MHz); USB CDC
/// boards and pseudo-terminals ignore it.
pub const BOARD_BAUD: u32 = 500_000;

/// What the reader thread tells the pipeline.
#[derive(Debug)]
pub enum LinkEvent {
    Connected {
        path: PathBuf,
    },
    /// The port went away (unplugged, board reset, simulator stopped); retrying.
    Disconnected {
        path: PathBuf,
        reason: String,
    },
    Board(BoardEvent),
    /// Decoder counters, about once a second while connected.
    Stats(telearm_protocol::DecoderStats),
}

/// Handle of the reader thread; stops it when dropped.
pub struct SerialLink {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl SerialLink {
    /// Starts reading `path`. Events arrive on the returned channel; the thread retries
    /// opening the port every `retry` until stopped.
    pub fn spawn(path: PathBuf, retry: Duration) -> (Self, Receiver<LinkEvent>) {
        let (tx, rx) = channel();
        let stop = Arc::new(AtomicBool::new(false));
        let stop_thread = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("serial-reader".into())
            .spawn(move || reader_loop(&path, retry, &stop_thread, &tx))
            .ok();
        (SerialLink { stop, thread }, rx)
    }
}

impl Drop for SerialLink {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(thread) = self.thread.take() {
            // The read timeout bounds how long this takes.
            let _ = thread.join();
        }
    }
}

fn reader_loop(path: &Path, retry: Duration, stop: &AtomicBool, tx: &Sender<LinkEvent>) {
    let mut announced_failure = false;
    while !stop.load(Ordering::Relaxed) {
        let port = serialport::new(path.to_string_lossy(), BOARD_BAUD)
            .timeout(Duration::from_millis(100))
            .open();
        let mut port = match port {
            Ok(port) => port,
            Err(err) => {
                if !announced_failure {
                    let reason = format!("cannot open {}: {err}", path.display());
                    if tx
                        .send(LinkEvent::Disconnected {
                            path: path.to_path_buf(),
                            reason,
                        })
                        .is_err()
                    {
                        return;
                    }
                    announced_failure = true;
                }
                std::thread::sleep(retry);
                continue;
            }
        };
        announced_failure = false;
        if tx
            .send(LinkEvent::Connected {
                path: path.to_path_buf(),
            })
            .is_err()
        {
            return;
        }
        // A fresh stream per connection: a re-plugged board restarts its clock and counters.
        let mut stream = BoardStream::new();
        let mut buf = [0u8; 4096];
        let mut events = Vec::new();
        let mut last_stats = std::time::Instant::now();
        let reason = loop {
            if last_stats.elapsed() >= Duration::from_secs(1) {
                last_stats = std::time::Instant::now();
                if tx.send(LinkEvent::Stats(*stream.decoder_stats())).is_err() {
                    return;
                }
            }
            if stop.load(Ordering::Relaxed) {
                return;
            }
            match port.read(&mut buf) {
                Ok(0) => break "end of stream".to_string(),
                Ok(n) => {
                    stream.push_bytes(&buf[..n], &mut events);
                    for event in events.drain(..) {
                        if tx.send(LinkEvent::Board(event)).is_err() {
                            return;
                        }
                    }
                }
                Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => break e.to_string(),
            }
        };
        if tx
            .send(LinkEvent::Disconnected {
                path: path.to_path_buf(),
                reason,
            })
            .is_err()
        {
            return;
        }
        std::thread::sleep(retry);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;
    use telearm_protocol::{Sample, encode_sample};

    fn frames() -> Vec<u8> {
        let mut bytes = crate::board::test_hello_frame(7, &[]);
        let mut buf = [0u8; telearm_protocol::MAX_FRAME_LEN];
        for seq in 0..50u32 {
            let s = Sample {
                seq,
                t_us: seq * 10_000,
                ..Sample::default()
            };
            let n = encode_sample(&s, &mut buf).unwrap();
            bytes.extend_from_slice(&buf[..n]);
        }
        bytes
    }

    /// A real pseudo-terminal: the agent opens the slave by path, as it would a board.
    #[test]
    fn reads_a_pseudo_terminal_and_reports_when_it_goes_away() {
        let (mut master, slave) = serialport::TTYPort::pair().unwrap();
        let path = PathBuf::from(serialport::SerialPort::name(&slave).unwrap());
        let (link, rx) = SerialLink::spawn(path.clone(), Duration::from_millis(50));
        let first = rx.recv_timeout(Duration::from_secs(5)).unwrap();
        assert!(matches!(first, LinkEvent::Connected { .. }), "{first:?}");
        master.write_all(&frames()).unwrap();
        let mut readings = 0;
        while readings < 50 {
            match rx.recv_timeout(Duration::from_secs(5)).unwrap() {
                LinkEvent::Board(BoardEvent::Reading(r)) => {
                    assert_eq!(r.raw.seq, readings);
                    readings += 1;
                }
                LinkEvent::Board(_) | LinkEvent::Stats(_) => {}
                other => panic!("unexpected {other:?}"),
            }
        }
        drop(slave);
        drop(master);
        let gone = loop {
            match rx.recv_timeout(Duration::from_secs(5)).unwrap() {
                LinkEvent::Stats(_) | LinkEvent::Board(_) => {}
                other => break other,
            }
        };
        assert!(matches!(gone, LinkEvent::Disconnected { .. }), "{gone:?}");
        drop(link);
    }
}

#[cfg(test)]
mod sim_link_tests {
    use super::*;
    use telearm_sim::{BoardConfig, Exercise, Pace, SimBoard};

    /// The simulated board as fast as the agent reads: every sample arrives, in order.
    #[test]
    fn simulated_board_loses_nothing_on_the_pseudo_terminal() {
        let mut config = BoardConfig::new(Exercise::SensorSixFace, telearm_sim::Side::Right, 1);
        config.more_exercises = vec![Exercise::SensorTumble];
        config.pace = Pace::AsFastAsPossible;
        config.stop_after_s = Some(10.0);
        let board = SimBoard::spawn(config).unwrap();
        let (link, events) = SerialLink::spawn(board.port_path().into(), Duration::from_millis(50));
        let mut readings = 0u64;
        let mut lost = 0u64;
        let mut last_seq = None;
        let mut last_reading = std::time::Instant::now();
        let deadline = std::time::Instant::now() + Duration::from_secs(120);
        while std::time::Instant::now() < deadline {
            // Done when the board has finished and nothing came for a second (the link
            // itself keeps sending decoder statistics).
            if board.finished() && last_reading.elapsed() > Duration::from_secs(1) {
                break;
            }
            match events.recv_timeout(Duration::from_millis(200)) {
                Ok(LinkEvent::Board(BoardEvent::Reading(r))) => {
                    if let Some(l) = last_seq {
                        assert_eq!(r.raw.seq, l + 1);
                    }
                    last_seq = Some(r.raw.seq);
                    last_reading = std::time::Instant::now();
                    readings += 1;
                    if readings.is_multiple_of(50) {
                        std::thread::sleep(Duration::from_millis(5));
                    }
                }
                Ok(LinkEvent::Board(BoardEvent::SamplesLost { count })) => lost += count,
                Ok(_) | Err(_) => {}
            }
        }
        drop(link);
        let summary = board.stop();
        eprintln!("readings {readings}, lost {lost}, board {summary:?}");
        assert_eq!(lost, 0);
        assert!(readings >= 3900, "{readings}");
    }
}
