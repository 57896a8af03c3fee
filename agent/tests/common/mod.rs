//! Shared by the end-to-end test and the latency bench: the real `telearm-server` binary
//! on loopback with a fresh SQLite file, a physician's HTTP session, pairing, and the
//! real `telearm-agent` binary as a child process with its output collected.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub const AGENT: &str = env!("CARGO_BIN_EXE_telearm-agent");
pub const PASSWORD: &str = "a long enough test password";

/// The server binary of the same build. Cargo sets `CARGO_BIN_EXE_*` only for the
/// package's own binaries, so it is found next to the agent's (same target dir and
/// profile). `cargo test --workspace` (scripts/test.sh, CI) builds every binary of the
/// workspace before running any test, so it is there and current. With
/// `cargo test -p telearm-agent` alone it is whatever the last build left there: run
/// `cargo build -p telearm-server` first after changing the server. When it is missing it
/// is built here with the cargo that runs the test.
pub fn server_bin() -> PathBuf {
    let dir = Path::new(AGENT).parent().unwrap_or(Path::new("."));
    let bin = dir.join("telearm-server");
    if !bin.exists()
        && let Ok(cargo) = std::env::var("CARGO")
    {
        let mut cmd = Command::new(cargo);
        cmd.args([
            "build",
            "-q",
            "-p",
            "telearm-server",
            "--bin",
            "telearm-server",
        ]);
        if dir.file_name().is_some_and(|n| n == "release") {
            cmd.arg("--release");
        }
        if let Some(target) = dir.parent() {
            cmd.env("CARGO_TARGET_DIR", target);
        }
        let status = cmd.status().unwrap();
        assert!(status.success(), "building telearm-server failed");
    }
    assert!(
        bin.exists(),
        "{} not found: run `cargo build -p telearm-server` first",
        bin.display()
    );
    bin
}

/// One run of the server binary.
pub struct Server {
    pub child: Child,
    pub addr: SocketAddr,
}

impl Server {
    /// Starts the server on `listen` (port 0: any) and waits until it listens.
    pub fn start(bin: &Path, db: &Path, listen: &str) -> Server {
        Server::start_with(bin, db, listen, &[])
    }

    /// [`Server::start`] with more options (e.g. `--nats URL`).
    pub fn start_with(bin: &Path, db: &Path, listen: &str, extra: &[&str]) -> Server {
        let mut child = Command::new(bin)
            .arg("--database")
            .arg(db)
            .args(["--listen", listen, "--log", "warn"])
            .args(extra)
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(child.stdout.take().unwrap())
            .read_line(&mut line)
            .unwrap();
        let addr = line
            .trim()
            .rsplit("://")
            .next()
            .unwrap()
            .parse()
            .unwrap_or_else(|e| panic!("server said {line:?}: {e}"));
        Server { child, addr }
    }

    /// SIGKILL: no shutdown handler runs.
    pub fn kill(mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub fn create_physician(bin: &Path, db: &Path, username: &str) {
    let mut child = Command::new(bin)
        .arg("--database")
        .arg(db)
        .args([
            "--log",
            "warn",
            "create-user",
            "--username",
            username,
            "--display-name",
            "Dr Test",
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(format!("{PASSWORD}\n").as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A logged-in physician.
pub struct Http {
    pub base: String,
    pub cookie: String,
    pub csrf: String,
}

impl Http {
    pub fn login(addr: SocketAddr, username: &str) -> Http {
        let base = format!("http://{addr}/api/v1");
        let mut resp = ureq::post(format!("{base}/auth/login"))
            .send_json(serde_json::json!({"username": username, "password": PASSWORD}))
            .unwrap();
        let cookie = resp
            .headers()
            .get("set-cookie")
            .unwrap()
            .to_str()
            .unwrap()
            .split(';')
            .next()
            .unwrap()
            .to_string();
        let body: serde_json::Value = resp.body_mut().read_json().unwrap();
        Http {
            base,
            cookie,
            csrf: body["csrf_token"].as_str().unwrap().into(),
        }
    }

    pub fn post(&self, path: &str, body: serde_json::Value) -> serde_json::Value {
        let mut resp = ureq::post(format!("{}{path}", self.base))
            .header("Cookie", &self.cookie)
            .header("X-CSRF-Token", &self.csrf)
            .send_json(body)
            .unwrap();
        resp.body_mut().read_json().unwrap()
    }

    pub fn get(&self, path: &str) -> serde_json::Value {
        let mut resp = ureq::get(format!("{}{path}", self.base))
            .header("Cookie", &self.cookie)
            .call()
            .unwrap();
        resp.body_mut().read_json().unwrap()
    }

    /// Creates a patient and returns its id.
    pub fn patient(&self, name: &str) -> String {
        let p = self.post("/patients", serde_json::json!({ "display_name": name }));
        p["id"].as_str().unwrap().to_string()
    }

    pub fn pairing_code(&self, patient: &str) -> String {
        let code = self.post(
            &format!("/patients/{patient}/pairing-codes"),
            serde_json::json!({}),
        );
        code["code"].as_str().unwrap().to_string()
    }
}

/// `telearm-agent pair` against `server_url` into `config_dir`.
pub fn pair_agent(server_url: &str, code: &str, config_dir: &Path) {
    let out = Command::new(AGENT)
        .args([
            "pair",
            "--server",
            server_url,
            "--code",
            code,
            "--config-dir",
        ])
        .arg(config_dir)
        .args(["--device-name", "test laptop"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "pair: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A line of the agent's output and when the test read it.
#[derive(Debug, Clone)]
pub struct Line {
    pub at: Instant,
    pub text: String,
}

/// The agent binary running with its standard output and error collected line by line.
pub struct Agent {
    pub child: Child,
    pub stdout: Arc<Mutex<Vec<Line>>>,
    pub stderr: Arc<Mutex<Vec<Line>>>,
}

fn collect(reader: impl std::io::Read + Send + 'static) -> Arc<Mutex<Vec<Line>>> {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&lines);
    std::thread::spawn(move || {
        for text in BufReader::new(reader).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(Line {
                at: Instant::now(),
                text,
            });
        }
    });
    lines
}

impl Agent {
    pub fn spawn(args: &[&str], config_dir: &Path) -> Agent {
        Agent::spawn_with_env(args, config_dir, &[])
    }

    /// [`Agent::spawn`] with extra environment variables (e.g. libfaketime's).
    pub fn spawn_with_env(args: &[&str], config_dir: &Path, env: &[(&str, &str)]) -> Agent {
        let mut child = Command::new(AGENT)
            .arg("run")
            .args(args)
            .arg("--config-dir")
            .arg(config_dir)
            .env("RUST_LOG", "warn")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stdout = collect(child.stdout.take().unwrap());
        let stderr = collect(child.stderr.take().unwrap());
        Agent {
            child,
            stdout,
            stderr,
        }
    }

    pub fn stdout(&self) -> Vec<Line> {
        self.stdout.lock().unwrap().clone()
    }

    pub fn stderr_text(&self) -> String {
        let lines = self.stderr.lock().unwrap();
        lines
            .iter()
            .map(|l| l.text.as_str())
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// Waits until `pred` holds for some stderr line.
    pub fn wait_stderr(&self, what: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self
                .stderr
                .lock()
                .unwrap()
                .iter()
                .any(|l| l.text.contains(what))
            {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!(
            "agent did not say {what:?} within {timeout:?}; it said:\n{}",
            self.stderr_text()
        );
    }

    /// Ctrl-C (SIGINT): the agent ends the session and drains the queue.
    pub fn interrupt_and_wait(mut self, timeout: Duration) -> Agent {
        let status = Command::new("kill")
            .args(["-INT", &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "agent failed:\n{}", self.stderr_text());
                break;
            }
            assert!(
                Instant::now() < deadline,
                "agent did not stop:\n{}",
                self.stderr_text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        // Let the collectors read the last lines.
        std::thread::sleep(Duration::from_millis(100));
        self
    }

    /// Waits until the agent exits by itself (successfully) within `timeout`.
    #[allow(dead_code)]
    pub fn wait_exit(mut self, timeout: Duration) -> Agent {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                assert!(status.success(), "agent failed:\n{}", self.stderr_text());
                break;
            }
            assert!(
                Instant::now() < deadline,
                "agent did not finish within {timeout:?}:\n{}",
                self.stderr_text()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(100));
        self
    }

    /// SIGKILL: nothing of the agent's shutdown runs.
    pub fn kill(mut self) -> Agent {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
        std::thread::sleep(Duration::from_millis(100));
        self
    }
}

impl Drop for Agent {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A joint-angle line of `telearm-agent run --json`.
#[derive(Debug, Clone, PartialEq)]
pub struct JsonSample {
    pub board_t_us: u32,
    /// Session time as uploaded; None when the sample is not uploaded.
    pub t_us: Option<i64>,
    pub angles_deg: [f64; 7],
    pub read_at: Instant,
}

pub const JOINTS: [&str; 7] = [
    "shoulder_flexion",
    "shoulder_abduction",
    "shoulder_rotation",
    "elbow_flexion",
    "forearm_pronation",
    "wrist_flexion",
    "wrist_deviation",
];

pub fn json_samples(lines: &[Line]) -> Vec<JsonSample> {
    lines
        .iter()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(&l.text).ok()?;
            Some(JsonSample {
                board_t_us: v["board_t_us"].as_u64()? as u32,
                t_us: v["t_us"].as_i64(),
                angles_deg: JOINTS.map(|j| v[j].as_f64().unwrap_or(f64::NAN)),
                read_at: l.at,
            })
        })
        .collect()
}

/// Sample frames the board wrote: (sensor index, board t_us, wall time of the write).
pub fn board_samples(frames: &[telearm_sim::board::WrittenFrame]) -> Vec<(u8, u32, Instant)> {
    let mut out = Vec::new();
    let mut decoder = telearm_protocol::Decoder::new();
    for f in frames {
        decoder.push(&f.bytes, |r| {
            if let Ok(telearm_protocol::Frame::Sample(s)) = r {
                out.push((s.sensor_index, s.t_us, f.at));
            }
        });
    }
    out
}

/// The simulated patient follows the agent's calibration instructions: at each "stand
/// still" it starts the pose (3 s still, then the forward raise) until the agent says
/// `done` (the first attempt may fail while the uncalibrated filters settle). Returns the
/// virtual time at which the successful pose began (the motion's time zero).
pub fn follow_calibration(agent: &Agent, board: &telearm_sim::RunningBoard, done: &str) -> f64 {
    let count = |what: &str| {
        agent
            .stderr
            .lock()
            .unwrap()
            .iter()
            .filter(|l| l.text.contains(what))
            .count()
    };
    let deadline = Instant::now() + Duration::from_secs(40);
    let mut seen = 0;
    let mut origin = f64::NAN;
    while count(done) == 0 {
        assert!(
            Instant::now() < deadline,
            "no {done:?}:\n{}",
            agent.stderr_text()
        );
        let asked = count("stand still");
        if asked > seen {
            seen = asked;
            board.restart_motion();
            origin = board.now_s();
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    origin
}

/// The virtual time (s) at which the board's current motion began (its last
/// `restart_motion`), read from the board itself: exact, where [`follow_calibration`]
/// returns `board.now_s()` read just after its `restart_motion()` (the same within
/// 0.1 ms in every run measured, loaded machine included).
pub fn motion_origin_s(board: &telearm_sim::RunningBoard) -> f64 {
    let now_s = board.now_s();
    now_s - board.motion_time_s(now_s)
}

/// `telearm-agent calibrate` on the simulated board of `seed`: the sensor calibration the
/// patient makes once a month (without it the 6D filters of some seeds do not pass the
/// segment calibration). The board runs at the agent's pace (`--speed 0`: the pty's
/// back-pressure holds it while the agent is slow, nothing is dropped; about 0.3 s). At
/// `--speed 10` a loaded machine (two busy-loops beside the test on 2 cores) lost 20686
/// samples and with them every sensor's +X face: the calibration timed out.
pub fn calibrate_sensors(seed: u64, config_dir: &Path) {
    agent_succeeds(
        &[
            "calibrate",
            "--simulate",
            "--seed",
            &seed.to_string(),
            "--speed",
            "0",
        ],
        config_dir,
    );
}

/// Runs the agent binary with `args` and `--config-dir config_dir` to its end; it must
/// succeed (else its stderr is the failure). Returns its stdout.
pub fn agent_succeeds(args: &[&str], config_dir: &Path) -> String {
    let out = Command::new(AGENT)
        .args(args)
        .arg("--config-dir")
        .arg(config_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// The usual world of a test: the server binary on a fresh database, a logged-in
/// physician, one patient, and an agent config dir paired to that patient with the
/// sensors of simulator seed `seed` calibrated ([`calibrate_sensors`]).
pub struct Clinic {
    pub server: Server,
    pub http: Http,
    pub patient: String,
    pub config: PathBuf,
    /// Holds the database and the agent's config dir.
    pub dir: tempfile::TempDir,
}

impl Clinic {
    pub fn start(seed: u64) -> Clinic {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("server.db");
        Clinic::start_in(dir, &db, seed, &[])
    }

    /// [`Clinic::start`] on database `db` (a SQLite file or an empty PostgreSQL database),
    /// the server started with the options `extra`; `dir` holds the agent's config dir.
    pub fn start_in(dir: tempfile::TempDir, db: &Path, seed: u64, extra: &[&str]) -> Clinic {
        let bin = server_bin();
        create_physician(&bin, db, "dr");
        let server = Server::start_with(&bin, db, "127.0.0.1:0", extra);
        let http = Http::login(server.addr, "dr");
        let patient = http.patient("P");
        let config = dir.path().join("agent");
        pair_agent(
            &format!("http://{}", server.addr),
            &http.pairing_code(&patient),
            &config,
        );
        calibrate_sensors(seed, &config);
        Clinic {
            server,
            http,
            patient,
            config,
            dir,
        }
    }
}

/// The batch files of an agent's spool with the batch each holds (files that are not
/// intact batches are skipped).
pub fn spool_batches(spool_dir: &Path) -> Vec<(PathBuf, telearm_wire::Batch)> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(spool_dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "batch") {
            continue;
        }
        let bytes = std::fs::read(&path).unwrap();
        // MAGIC (8) | length (4) | CRC-32 (4) | payload (spool.rs): a batch's binary frame
        // (telearm-wire), or JSON (other entries, and batches of older agents).
        let payload = &bytes[16..];
        let batch = if payload.starts_with(&telearm_wire::binary::MAGIC) {
            telearm_wire::Batch::from_binary(payload).ok()
        } else {
            match telearm_wire::AgentMessage::parse(&String::from_utf8_lossy(payload)) {
                Ok(telearm_wire::AgentMessage::Batch(b)) => Some(b),
                _ => None,
            }
        };
        if let Some(b) = batch {
            out.push((path, b));
        }
    }
    out
}

/// Session times of one session's samples in the spool's batch files (what an agent had
/// stored durably but the server had not acknowledged yet).
pub fn spooled_times(spool_dir: &Path, session: &str) -> std::collections::BTreeSet<i64> {
    spool_batches(spool_dir)
        .iter()
        .filter(|(_, b)| b.session_id.to_string() == session)
        .flat_map(|(_, b)| b.samples.iter().map(|s| s.t_us))
        .collect()
}

/// CRC-32 of a sequence of sample times: equal iff the same samples in the same order.
pub fn crc_of(times: impl Iterator<Item = i64>) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for t in times {
        h.update(&t.to_le_bytes());
    }
    h.finalize()
}
