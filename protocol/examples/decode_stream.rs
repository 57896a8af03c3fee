//! Decodes a captured board byte stream (a file of raw serial bytes) and prints one line
//! per frame or rejected run, then the decoder's counters.
//!
//!     cargo run -p telearm-protocol --example decode_stream -- uart.bin [--expect-board nano|pico|sim]
//!
//! Exits 1 if any run was rejected, if no hello was decoded, or if a hello names another
//! board than `--expect-board`: firmware/boards/build.sh uses it as the simavr smoke test.
use std::process::ExitCode;

use telearm_protocol::{BoardKind, Decoder, Frame};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        eprintln!("usage: decode_stream FILE [--expect-board nano|pico|sim]");
        return ExitCode::from(2);
    };
    let expect_board = match args.get(1).map(String::as_str) {
        None => None,
        Some("--expect-board") => match args.get(2).map(String::as_str) {
            Some("nano") => Some(BoardKind::Nano),
            Some("pico") => Some(BoardKind::Pico),
            Some("sim") => Some(BoardKind::Simulator),
            other => {
                eprintln!("--expect-board takes nano, pico or sim, not {other:?}");
                return ExitCode::from(2);
            }
        },
        Some(other) => {
            eprintln!("unknown argument {other}");
            return ExitCode::from(2);
        }
    };
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("cannot read {path}: {e}");
            return ExitCode::from(2);
        }
    };
    let mut decoder = Decoder::new();
    let (mut hellos, mut wrong_board) = (0u32, false);
    decoder.push(&bytes, |result| match result {
        Ok(Frame::Hello(h)) => {
            hellos += 1;
            wrong_board |= expect_board.is_some_and(|b| b != h.board);
            println!(
                "hello  board={:?} fw={}.{}.{} device_id={:#018x} sensors={} rate={} Hz",
                h.board,
                h.firmware_version[0],
                h.firmware_version[1],
                h.firmware_version[2],
                h.device_id,
                h.sensor_count,
                h.sample_rate_hz
            );
        }
        Ok(Frame::Status(s)) => println!(
            "status t_us={} event={:?} present={:#x} i2c_errors={} dropped={}",
            s.t_us, s.event, s.present_mask, s.i2c_errors, s.dropped_samples
        ),
        Ok(Frame::Sample(s)) => println!(
            "sample seq={} t_us={} sensor={} gyro={:?} accel={:?} mag={:?} flags={:#04x}",
            s.seq, s.t_us, s.sensor_index, s.gyro, s.accel, s.mag, s.flags
        ),
        Err(e) => println!("error  {e}"),
    });
    let stats = decoder.stats();
    println!(
        "{} bytes, {} frames, {} rejected, {} pending",
        stats.bytes_in,
        stats.frames,
        stats.rejected(),
        decoder.pending_len()
    );
    if stats.rejected() > 0 || hellos == 0 || wrong_board {
        eprintln!(
            "stream check failed: need >= 1 hello of the expected board and no rejected runs"
        );
        return ExitCode::from(1);
    }
    ExitCode::SUCCESS
}
