//! The simulated board as a serial device: the unchanged firmware core
//! (`telearm_firmware::Scheduler`) runs on the simulated bus with a virtual clock and
//! writes its frames to a pseudo-terminal whose slave end opens by path like a real port.
//!
//! Sensor index = discovery order = multiplexer address, then channel: sensor k is on
//! multiplexer 0x70 + k / 8, channel k % 8, MPU-9250 at 0x68, and on segment k % 4
//! (0 thorax, 1 upper arm, 2 forearm, 3 hand; sensors 4.. repeat the cycle with their own
//! mounts).
//!
//! Size: over 800 lines because the board's three threads (firmware loop, pty writer, the
//! cable's control) share `Control` and `RunningBoard`'s fields; the next split is the
//! serial side (`PtySink`, `writer_loop`, the port link and the cable pull / plug) into a
//! module of its own.

use crate::arm::Arm;
use crate::bus::{BusStats, Fault, SimBus, SimClock};
use crate::exercise::{Exercise, Trajectory};
use crate::imu::{Environment, ErrorModel, SensorErrors};
use crate::kinematics::Side;
use crate::record::Truth;
use crate::rng::SimRng;
use crate::signals::{ArmSignals, PhysicalLog, PhysicalRecord};
use nalgebra::UnitQuaternion;
use serialport::{SerialPort, TTYPort};
use std::io::{Read, Write};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use telearm_firmware::{
    BoardKind, Config as FirmwareConfig, Counters, FrameSink, MicrosClock, Scheduler,
};

/// How fast virtual time runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Virtual time follows the wall clock (a real board).
    RealTime,
    /// Virtual time runs this many times faster than the wall clock.
    Speed(f64),
    /// As fast as the reader takes the bytes (the pty applies back-pressure, nothing is
    /// dropped for a slow reader).
    AsFastAsPossible,
}

/// What to simulate. Build with [`BoardConfig::new`] and adjust the public fields.
#[derive(Debug, Clone)]
pub struct BoardConfig {
    pub exercise: Exercise,
    /// Exercises after `exercise`: the list repeats for `motion_s` (a demo session).
    pub more_exercises: Vec<Exercise>,
    pub side: Side,
    pub seed: u64,
    /// Sensors on the bus (1..=64). 4 = the thesis board.
    pub sensors: usize,
    pub repetitions: Option<u32>,
    /// Share of the exercises' range of motion the patient reaches (1 = the full
    /// amplitudes; see [`Trajectory::with_amplitude_scale`]).
    pub amplitude_scale: f64,
    /// A trunk compensation in every repetition ([`crate::exercise::TrunkLean`]; None:
    /// the trunk only sways).
    pub trunk_lean: Option<crate::exercise::TrunkLean>,
    /// Length of the motion (s); after it the patient stands still. Default 1 h.
    pub motion_s: f64,
    /// The motion (calibration prefix, then the exercises) starts at this virtual time;
    /// until then the patient stands in the calibration pose. See also
    /// [`RunningBoard::restart_motion`].
    pub motion_delay_s: f64,
    pub errors: ErrorModel,
    pub environment: Environment,
    pub pace: Pace,
    /// The firmware's configuration (board kind Simulator, device id from the seed).
    pub firmware: FirmwareConfig,
    /// I2C clock for transaction durations (None: transactions take no time).
    pub i2c_hz: Option<u32>,
    /// Serial link rate in baud (10 bits per byte) with a `link_buffer_bytes` transmit
    /// buffer; None = USB CDC, no limit.
    pub link_baud: Option<u32>,
    pub link_buffer_bytes: usize,
    /// Faults applied at virtual times (seconds).
    pub faults: Vec<(f64, Fault)>,
    /// Each MPU-9250's sample clock is off by a uniform random amount within +-this many
    /// ppm (0 = exact). With an error the chip's 100 Hz and the firmware's 100 Hz drift
    /// apart: a sample is read twice (identical values) or skipped every
    /// 1 / (rate x error) seconds, as on real hardware.
    pub mpu_clock_error_ppm: f64,
    /// Keep every value handed to a chip (see [`RunningBoard::physical_log`]).
    pub log_physical: bool,
    /// Keep every frame written to the pseudo-terminal with the wall time of the write
    /// (see [`RunningBoard::written_frames`]): what the board emitted, for end-to-end
    /// checks and latency measurements.
    pub log_frames: bool,
    /// The firmware's microsecond clock = virtual time + this (to exercise wrapping).
    pub clock_offset_us: u32,
    /// Stop by itself at this virtual time (s).
    pub stop_after_s: Option<f64>,
    /// Follow a plan instead of `exercise`/`more_exercises` ([`Trajectory::planned`]).
    pub planned: Option<Vec<crate::exercise::PlannedBlock>>,
    /// Reach the pseudo-terminal through this symbolic link (created, replaced if it
    /// exists) instead of its `/dev/pts/N` name, as a real board is reached through
    /// `/dev/serial/by-id/...`: [`RunningBoard::port_path`] is then the link, and the
    /// USB cable can be pulled and plugged back ([`RunningBoard::pull_cable`]), the link
    /// following the new pseudo-terminal.
    pub port_link: Option<std::path::PathBuf>,
}

impl BoardConfig {
    pub fn new(exercise: Exercise, side: Side, seed: u64) -> Self {
        Self {
            exercise,
            more_exercises: Vec::new(),
            side,
            seed,
            sensors: 4,
            repetitions: None,
            amplitude_scale: 1.0,
            trunk_lean: None,
            motion_s: 3600.0,
            motion_delay_s: 0.0,
            errors: ErrorModel::mpu9250(),
            environment: Environment::default(),
            pace: Pace::RealTime,
            firmware: FirmwareConfig::new(BoardKind::Simulator, device_id(seed)),
            i2c_hz: Some(400_000),
            link_baud: None,
            link_buffer_bytes: 256,
            faults: Vec::new(),
            mpu_clock_error_ppm: 0.0,
            log_physical: false,
            log_frames: false,
            clock_offset_us: 0,
            stop_after_s: None,
            port_link: None,
            planned: None,
        }
    }
}

/// Device id the simulator announces for a seed ("SIM" + seed).
pub fn device_id(seed: u64) -> u64 {
    0x5349_4D00_0000_0000 | (seed & 0x00FF_FFFF_FFFF)
}

/// Why the board could not start.
#[derive(Debug, thiserror::Error)]
pub enum BoardError {
    #[error("cannot create a pseudo-terminal: {0} (the simulator needs /dev/ptmx)")]
    Pty(#[from] serialport::Error),
    #[error("firmware configuration refused: {0}")]
    Firmware(String),
    #[error("{0} sensors requested: use 1..=64")]
    SensorCount(usize),
    #[error("cannot start the board thread: {0}")]
    Thread(#[from] std::io::Error),
    #[error("cannot point {link} at the pseudo-terminal: {error}")]
    PortLink {
        link: std::path::PathBuf,
        error: std::io::Error,
    },
    #[error("the board has no cable to pull: start it with BoardConfig::port_link")]
    NoPortLink,
}

/// The firmware's clock: virtual time plus an offset, wrapping at 2^32 us.
struct FirmwareClock {
    clock: SimClock,
    offset_us: u32,
}

impl MicrosClock for FirmwareClock {
    fn now_us(&mut self) -> u32 {
        (self.clock.now_us() as u32).wrapping_add(self.offset_us)
    }
}

/// Serial link model: a transmit buffer drained at the baud rate (virtual time).
struct Link {
    bytes_per_s: f64,
    capacity: usize,
    level: f64,
    last_us: u64,
}

struct PtySink {
    tx: SyncSender<Vec<u8>>,
    blocking: bool,
    link: Option<Link>,
    clock: SimClock,
    frames: Arc<AtomicU64>,
}

impl FrameSink for PtySink {
    fn send(&mut self, frame: &[u8]) -> bool {
        if let Some(l) = &mut self.link {
            let now = self.clock.now_us();
            let dt = now.saturating_sub(l.last_us) as f64 * 1e-6;
            l.last_us = now;
            l.level = (l.level - dt * l.bytes_per_s).max(0.0);
            if l.level + frame.len() as f64 > l.capacity as f64 {
                return false;
            }
            l.level += frame.len() as f64;
        }
        let ok = if self.blocking {
            self.tx.send(frame.to_vec()).is_ok()
        } else {
            match self.tx.try_send(frame.to_vec()) {
                Ok(()) => true,
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => false,
            }
        };
        if ok {
            self.frames.fetch_add(1, Ordering::Relaxed);
        }
        ok
    }
}

/// A frame as it went into the pseudo-terminal.
#[derive(Debug, Clone, PartialEq)]
pub struct WrittenFrame {
    /// When the write into the pty returned (the frame left the board).
    pub at: Instant,
    /// The frame's bytes (decode with `telearm_protocol::Decoder`).
    pub bytes: Vec<u8>,
}

/// Shared between the caller and the board's threads.
struct Control {
    frame_log: Option<Mutex<Vec<WrittenFrame>>>,
    /// The board's end of the pseudo-terminal, written by the writer thread; `None`
    /// while the cable is pulled (frames then go nowhere). Held here until the board is
    /// dropped so that a reader still gets the tail of the stream after the firmware
    /// stopped (a closed master hangs the slave up at once).
    master: Mutex<Option<TTYPort>>,
    stop: AtomicBool,
    finished: AtomicBool,
    writer_done: AtomicBool,
    garbage_bytes: AtomicUsize,
    bytes_written: AtomicU64,
    frames_sent: Arc<AtomicU64>,
    counters: Mutex<Counters>,
    error: Mutex<Option<String>>,
}

/// What a stopped board did.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardSummary {
    pub virtual_s: f64,
    pub firmware: Counters,
    pub bus: BusStats,
    pub frames_sent: u64,
    pub bytes_written: u64,
    /// An I/O error that ended the writer, if any.
    pub error: Option<String>,
}

/// Entry point: `SimBoard::spawn(config)`.
pub struct SimBoard;

impl SimBoard {
    /// Starts the board: creates the pseudo-terminal and runs the firmware in a thread.
    /// Open [`RunningBoard::port_path`] with `serialport` (any baud rate) to read frames.
    pub fn spawn(config: BoardConfig) -> Result<RunningBoard, BoardError> {
        if config.sensors == 0 || config.sensors > 64 {
            return Err(BoardError::SensorCount(config.sensors));
        }
        config
            .firmware
            .validate()
            .map_err(|e| BoardError::Firmware(e.to_string()))?;
        let (master, slave) = TTYPort::pair()?;
        let port_path = match &config.port_link {
            Some(link) => {
                point_link(link, &slave)?;
                link.display().to_string()
            }
            None => slave.name().unwrap_or_default(),
        };
        let mut exercises = vec![config.exercise];
        exercises.extend_from_slice(&config.more_exercises);
        let trajectory = match &config.planned {
            Some(blocks) => Trajectory::planned(blocks, config.seed, config.motion_s),
            None => Trajectory::session(
                &exercises,
                config.seed,
                config.repetitions,
                Some(config.motion_s),
            ),
        }
        .with_amplitude_scale(config.amplitude_scale);
        let trajectory = match config.trunk_lean {
            Some(lean) => trajectory.with_trunk_lean(lean),
            None => trajectory,
        };
        let arm = Arm::with_trajectory(trajectory, config.side, config.seed, config.sensors);
        let log: Option<PhysicalLog> = config
            .log_physical
            .then(|| Arc::new(Mutex::new(Vec::new())));
        let motion_origin_us = Arc::new(AtomicU64::new(
            (config.motion_delay_s.max(0.0) * 1e6) as u64,
        ));
        let mut signals = ArmSignals::new(
            arm.clone(),
            config.environment.clone(),
            &config.errors,
            config.seed,
            log.clone(),
        );
        signals.set_motion_origin(motion_origin_us.clone());
        let sensor_errors = signals.sensor_errors();
        let asa: Vec<[u8; 3]> = sensor_errors.iter().map(|e| e.mag_asa).collect();
        let clock = SimClock::new();
        let bus = SimBus::board(clock.clone(), Box::new(signals), &asa);
        bus.with_state(|s| s.i2c_hz = config.i2c_hz);
        if config.mpu_clock_error_ppm != 0.0 {
            let mut rng = SimRng::new(config.seed, 0x636c_6f63);
            for k in 0..config.sensors {
                bus.set_clock_error_ppm(k, rng.symmetric(config.mpu_clock_error_ppm.abs()));
            }
        }
        for &(at_s, fault) in &config.faults {
            bus.schedule((at_s.max(0.0) * 1e6) as u64, fault);
        }
        let control = Arc::new(Control {
            frame_log: config.log_frames.then(|| Mutex::new(Vec::new())),
            master: Mutex::new(Some(master)),
            stop: AtomicBool::new(false),
            finished: AtomicBool::new(false),
            writer_done: AtomicBool::new(false),
            garbage_bytes: AtomicUsize::new(0),
            bytes_written: AtomicU64::new(0),
            frames_sent: Arc::new(AtomicU64::new(0)),
            counters: Mutex::new(Counters::default()),
            error: Mutex::new(None),
        });
        let blocking = config.pace == Pace::AsFastAsPossible;
        let (tx, rx) = sync_channel::<Vec<u8>>(if blocking { 1024 } else { 64 });
        let writer = {
            let control = control.clone();
            let seed = config.seed;
            std::thread::Builder::new()
                .name("telearm-sim-pty".into())
                .spawn(move || {
                    writer_loop(rx, &control, seed);
                    control.writer_done.store(true, Ordering::SeqCst);
                })?
        };
        let sink = PtySink {
            tx,
            blocking,
            link: config.link_baud.map(|b| Link {
                bytes_per_s: f64::from(b) / 10.0,
                capacity: config.link_buffer_bytes.max(64),
                level: 0.0,
                last_us: 0,
            }),
            clock: clock.clone(),
            frames: control.frames_sent.clone(),
        };
        let scheduler: Scheduler<SimBus, FirmwareClock, 64> = Scheduler::new(
            bus.clone(),
            FirmwareClock {
                clock: clock.clone(),
                offset_us: config.clock_offset_us,
            },
            config.firmware,
        )
        .map_err(|e| BoardError::Firmware(e.to_string()))?;
        let board = {
            let control = control.clone();
            let clock = clock.clone();
            let pace = config.pace;
            let stop_after_us = config.stop_after_s.map(|s| (s.max(0.0) * 1e6) as u64);
            std::thread::Builder::new()
                .name("telearm-sim-board".into())
                .spawn(move || board_loop(scheduler, sink, &clock, pace, stop_after_us, &control))?
        };
        Ok(RunningBoard {
            port_path,
            clock,
            bus,
            arm,
            env: config.environment.clone(),
            sensor_errors,
            clock_offset_us: config.clock_offset_us,
            control,
            board: Some(board),
            writer: Some(writer),
            slave: Mutex::new(Some(slave)),
            port_link: config.port_link.clone(),
            motion_origin_us,
            log,
        })
    }
}

fn board_loop(
    mut scheduler: Scheduler<SimBus, FirmwareClock, 64>,
    mut sink: PtySink,
    clock: &SimClock,
    pace: Pace,
    stop_after_us: Option<u64>,
    control: &Control,
) {
    let wall0 = Instant::now();
    let speed = match pace {
        Pace::RealTime => Some(1.0),
        Pace::Speed(s) if s > 0.0 => Some(s),
        _ => None,
    };
    let mut idle_polls = 0u32;
    let mut polls = 0u64;
    while !control.stop.load(Ordering::Relaxed) {
        if stop_after_us.is_some_and(|end| clock.now_us() >= end) {
            break;
        }
        let next_due = scheduler.poll(&mut sink);
        polls += 1;
        if polls.is_multiple_of(64) {
            *control.counters.lock().unwrap_or_else(|e| e.into_inner()) = scheduler.counters();
        }
        let now32 = scheduler.clock_mut().now_us();
        let wait = next_due.wrapping_sub(now32) as i32;
        if wait <= 0 {
            // Work was due at once; if polls stop moving time, nudge it (a poll that did
            // bus work already advanced the clock by the transactions' duration).
            idle_polls += 1;
            if idle_polls > 100 {
                clock.advance_by(10);
                idle_polls = 0;
            }
            continue;
        }
        idle_polls = 0;
        let mut target = clock.now_us() + wait as u64;
        if let Some(end) = stop_after_us {
            target = target.min(end);
        }
        if let Some(speed) = speed {
            // Sleep until the wall clock catches up, in short steps to notice `stop`.
            loop {
                let due = Duration::from_secs_f64(target as f64 * 1e-6 / speed);
                let elapsed = wall0.elapsed();
                if elapsed >= due || control.stop.load(Ordering::Relaxed) {
                    break;
                }
                std::thread::sleep((due - elapsed).min(Duration::from_millis(20)));
            }
        }
        clock.advance_to(target);
    }
    *control.counters.lock().unwrap_or_else(|e| e.into_inner()) = scheduler.counters();
    control.finished.store(true, Ordering::SeqCst);
}

/// Points `link` at the slave end of a new pseudo-terminal (replacing what it pointed at
/// in one rename, as udev does).
fn point_link(link: &std::path::Path, slave: &TTYPort) -> Result<(), BoardError> {
    let fail = |error| BoardError::PortLink {
        link: link.to_path_buf(),
        error,
    };
    let target = slave
        .name()
        .ok_or_else(|| fail(std::io::Error::other("the pseudo-terminal has no name")))?;
    let tmp = link.with_extension("new");
    let _ = std::fs::remove_file(&tmp);
    std::os::unix::fs::symlink(&target, &tmp).map_err(fail)?;
    std::fs::rename(&tmp, link).map_err(fail)
}

/// What a write into the pty did.
enum Written {
    /// Into the pseudo-terminal: the frame left the board.
    Yes,
    /// Nowhere: the cable is pulled.
    NoCable,
    /// The board is stopping, or the pty failed (recorded in `Control::error`).
    Stop,
}

fn writer_loop(rx: Receiver<Vec<u8>>, control: &Control, seed: u64) {
    let mut rng = SimRng::new(seed, 0x6761_7262);
    // A full pty (nobody reading) makes the write time out: keep trying until stopped,
    // like a USB device whose host is not polling. The lock is taken per attempt, so a
    // cable pull does not wait for a reader.
    let write = |bytes: &[u8]| -> Written {
        let mut off = 0;
        while off < bytes.len() {
            let result = {
                let mut master = control.master.lock().unwrap_or_else(|e| e.into_inner());
                match master.as_mut() {
                    None => return Written::NoCable,
                    Some(m) => m.write(&bytes[off..]),
                }
            };
            match result {
                Ok(n) => {
                    off += n;
                    control.bytes_written.fetch_add(n as u64, Ordering::Relaxed);
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::TimedOut
                            | std::io::ErrorKind::WouldBlock
                            | std::io::ErrorKind::Interrupted
                    ) =>
                {
                    if control.stop.load(Ordering::SeqCst) {
                        return Written::Stop;
                    }
                }
                Err(e) => {
                    *control.error.lock().unwrap_or_else(|e| e.into_inner()) =
                        Some(format!("writing to the pseudo-terminal failed: {e}"));
                    return Written::Stop;
                }
            }
        }
        Written::Yes
    };
    loop {
        let garbage = control.garbage_bytes.swap(0, Ordering::SeqCst);
        if garbage > 0 {
            let junk: Vec<u8> = (0..garbage)
                .map(|_| (rng.next_u64() & 0xFF) as u8)
                .collect();
            if matches!(write(&junk), Written::Stop) {
                return;
            }
        }
        match rx.recv_timeout(Duration::from_millis(20)) {
            Ok(frame) => match write(&frame) {
                Written::Stop => return,
                Written::NoCable => {}
                Written::Yes => {
                    if let Some(log) = &control.frame_log {
                        let at = Instant::now();
                        log.lock()
                            .unwrap_or_else(|e| e.into_inner())
                            .push(WrittenFrame { at, bytes: frame });
                    }
                }
            },
            Err(RecvTimeoutError::Timeout) => {
                if control.finished.load(Ordering::SeqCst) {
                    return;
                }
            }
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}

/// A running simulated board. Dropping it stops it.
pub struct RunningBoard {
    port_path: String,
    clock: SimClock,
    bus: SimBus,
    arm: Arm,
    env: Environment,
    sensor_errors: Vec<SensorErrors>,
    clock_offset_us: u32,
    control: Arc<Control>,
    board: Option<JoinHandle<()>>,
    writer: Option<JoinHandle<()>>,
    /// Kept open so the pty stays usable while no client has it open; `None` while the
    /// cable is pulled.
    slave: Mutex<Option<TTYPort>>,
    port_link: Option<std::path::PathBuf>,
    motion_origin_us: Arc<AtomicU64>,
    log: Option<PhysicalLog>,
}

impl RunningBoard {
    /// Path of the pseudo-terminal's slave end (e.g. `/dev/pts/3`).
    pub fn port_path(&self) -> &str {
        &self.port_path
    }

    /// Virtual time since start, seconds (the truth's time axis).
    pub fn now_s(&self) -> f64 {
        self.clock.now_s()
    }

    /// Virtual time of a board timestamp `t_us` (as in sample frames) in seconds, taking
    /// the clock offset and wrap-around into account (the latest such time not after now).
    pub fn board_us_to_s(&self, t_us: u32) -> f64 {
        let now = self.clock.now_us();
        let now_board = (now as u32).wrapping_add(self.clock_offset_us);
        let back = u64::from(now_board.wrapping_sub(t_us));
        now.saturating_sub(back) as f64 * 1e-6
    }

    /// The simulated patient (mounts, trajectory, facing direction).
    pub fn arm(&self) -> &Arm {
        &self.arm
    }

    pub fn environment(&self) -> &Environment {
        &self.env
    }

    /// Each sensor's drawn errors (index = sensor index).
    pub fn sensor_errors(&self) -> &[SensorErrors] {
        &self.sensor_errors
    }

    /// Motion time (the trajectory's and the truth's `t`) of a virtual time.
    pub fn motion_time_s(&self, virtual_s: f64) -> f64 {
        virtual_s - self.motion_origin_us.load(Ordering::SeqCst) as f64 * 1e-6
    }

    /// Starts the motion again now: the calibration prefix (3 s still, forward raise)
    /// then the exercises, as if the patient had just put the sensors on. For a test that
    /// starts the agent after the board.
    pub fn restart_motion(&self) {
        self.motion_origin_us
            .store(self.clock.now_us(), Ordering::SeqCst);
    }

    /// Ground truth at virtual time `t_s` (as from [`RunningBoard::board_us_to_s`]):
    /// joint angles, segment orientations, and the orientations of sensors 0..4 (one per
    /// segment). `Truth::t_s` is the motion time.
    pub fn truth_at(&self, t_s: f64) -> Truth {
        let t_s = self.motion_time_s(t_s);
        let pose = self.arm.pose(t_s);
        let mut q_w_sensor = [UnitQuaternion::identity(); 4];
        for (k, q) in q_w_sensor
            .iter_mut()
            .enumerate()
            .take(self.arm.mounts.len())
        {
            *q = self.arm.sensor_orientation(t_s, k);
        }
        Truth {
            t_s,
            angles: pose.angles,
            q_w_segment: pose.q_w_seg,
            q_w_sensor,
        }
    }

    /// Orientation q_W,S of sensor k at virtual time t_s.
    pub fn sensor_orientation(&self, t_s: f64, k: usize) -> UnitQuaternion<f64> {
        self.arm.sensor_orientation(self.motion_time_s(t_s), k)
    }

    /// Unplugs sensor k now.
    pub fn unplug(&self, k: usize) {
        self.bus.inject(Fault::Unplug { sensor: k });
    }

    /// Plugs sensor k back in (a fresh power-up).
    pub fn replug(&self, k: usize) {
        self.bus.inject(Fault::Replug { sensor: k });
    }

    /// Any fault, now.
    pub fn inject(&self, fault: Fault) {
        self.bus.inject(fault);
    }

    /// A fault at virtual time `at_s`.
    pub fn schedule(&self, at_s: f64, fault: Fault) {
        self.bus.schedule((at_s.max(0.0) * 1e6) as u64, fault);
    }

    /// Writes `n` random bytes into the serial stream between two frames.
    pub fn inject_garbage(&self, n: usize) {
        self.control.garbage_bytes.fetch_add(n, Ordering::SeqCst);
    }

    /// The simulated bus (inspect chips, more faults).
    pub fn bus(&self) -> &SimBus {
        &self.bus
    }

    /// Firmware counters (updated every few polls).
    pub fn firmware_counters(&self) -> Counters {
        *self
            .control
            .counters
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// The board stopped by itself (`stop_after_s` reached).
    pub fn finished(&self) -> bool {
        self.control.finished.load(Ordering::SeqCst)
    }

    /// The board has stopped by itself and every frame it made is in the pty (a reader
    /// that then finds the port empty has read everything).
    pub fn all_written(&self) -> bool {
        self.control.finished.load(Ordering::SeqCst)
            && self.control.writer_done.load(Ordering::SeqCst)
    }

    /// Everything handed to the chips so far (empty unless `log_physical`).
    pub fn physical_log(&self) -> Vec<PhysicalRecord> {
        match &self.log {
            Some(l) => l.lock().unwrap_or_else(|e| e.into_inner()).clone(),
            None => Vec::new(),
        }
    }

    /// Every frame written so far, in order (empty unless `log_frames`).
    pub fn written_frames(&self) -> Vec<WrittenFrame> {
        match &self.control.frame_log {
            Some(l) => l.lock().unwrap_or_else(|e| e.into_inner()).clone(),
            None => Vec::new(),
        }
    }

    /// Pulls the USB cable: the pseudo-terminal closes (a reader gets an I/O error, as
    /// from an unplugged board) and its link disappears. The firmware goes on (its
    /// frames go nowhere, the simulated patient keeps moving): on [`Self::plug_cable`]
    /// the host sees the next hello within [`telearm_protocol::HELLO_PERIOD_US`].
    /// Needs [`BoardConfig::port_link`]. Pulling a pulled cable does nothing.
    pub fn pull_cable(&self) -> Result<(), BoardError> {
        let link = self.port_link.as_ref().ok_or(BoardError::NoPortLink)?;
        match std::fs::remove_file(link) {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(error) => {
                return Err(BoardError::PortLink {
                    link: link.clone(),
                    error,
                });
            }
        }
        drop(
            self.control
                .master
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .take(),
        );
        drop(self.slave.lock().unwrap_or_else(|e| e.into_inner()).take());
        Ok(())
    }

    /// Plugs the cable back in: a new pseudo-terminal behind [`Self::port_path`]. Plugging
    /// a plugged cable does nothing.
    pub fn plug_cable(&self) -> Result<(), BoardError> {
        let link = self.port_link.as_ref().ok_or(BoardError::NoPortLink)?;
        let mut slave_slot = self.slave.lock().unwrap_or_else(|e| e.into_inner());
        if slave_slot.is_some() {
            return Ok(());
        }
        let (master, slave) = TTYPort::pair()?;
        point_link(link, &slave)?;
        *self
            .control
            .master
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some(master);
        *slave_slot = Some(slave);
        Ok(())
    }

    /// The cable is plugged in (always, for a board without [`BoardConfig::port_link`]).
    pub fn cable_plugged(&self) -> bool {
        self.slave
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_some()
    }

    /// Stops the firmware and the writer and returns what they did.
    pub fn stop(mut self) -> BoardSummary {
        self.shutdown()
    }

    fn shutdown(&mut self) -> BoardSummary {
        self.control.stop.store(true, Ordering::SeqCst);
        // The writer may be blocked on a full pty nobody reads: drain it through our own
        // slave handle until both threads are done.
        let mut buf = [0u8; 4096];
        let mut slave = self.slave.lock().unwrap_or_else(|e| e.into_inner()).take();
        if let Some(s) = slave.as_mut() {
            let _ = s.set_timeout(Duration::from_millis(10));
        }
        while self.board.as_ref().is_some_and(|h| !h.is_finished())
            || self.writer.as_ref().is_some_and(|h| !h.is_finished())
        {
            match slave.as_mut() {
                Some(s) => {
                    let _ = s.read(&mut buf);
                }
                // cable pulled: the writer drops its frames, nothing blocks
                None => std::thread::sleep(Duration::from_millis(5)),
            }
        }
        if let Some(link) = &self.port_link {
            let _ = std::fs::remove_file(link);
        }
        if let Some(h) = self.board.take() {
            let _ = h.join();
        }
        if let Some(h) = self.writer.take() {
            let _ = h.join();
        }
        BoardSummary {
            virtual_s: self.clock.now_s(),
            firmware: self.firmware_counters(),
            bus: self.bus.stats(),
            frames_sent: self.control.frames_sent.load(Ordering::SeqCst),
            bytes_written: self.control.bytes_written.load(Ordering::SeqCst),
            error: self
                .control
                .error
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone(),
        }
    }
}

impl Drop for RunningBoard {
    fn drop(&mut self) {
        if self.board.is_some() || self.writer.is_some() {
            self.shutdown();
        }
    }
}
