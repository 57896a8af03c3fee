//! Load benchmark: starts the server in this process on loopback (its own tokio runtime,
//! threads named `server-*`), then drives N simulated agents (another runtime, threads
//! `load-*`) for each level of a ramp and prints a table: achieved samples/s, lost batches,
//! acknowledgement latency percentiles, CPU used by the server threads (including SQLite
//! workers) and by the load generator, and finally bytes per sample on disk.
//!
//! Agents send batches as binary frames (protocol version 2) by default; `--json` sends
//! JSON text frames (protocol version 1, the old path) and `--compare` runs every level
//! both ways, JSON first, so one table compares the two on the same machine load.
//!
//! `cargo run --release -p telearm-server --bin telearm-loadgen -- --levels 100,500,1000 --compare`
//!
//! Size: over 800 lines for one benchmark binary (agents, histogram, CPU accounting,
//! table); the next split is the simulated agent into a module of its own.

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use telearm_server::auth::token_hash;
use telearm_server::store::{Db, Role};
use telearm_server::{Config, admin};
use telearm_wire::{AgentMessage, Batch, Sample, ServerMessage, SessionStart, Side};
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use uuid::Uuid;

#[derive(Parser, Debug)]
#[command(about = "telearm ingestion load benchmark (prints a table)")]
struct Args {
    /// Numbers of concurrent agents, one level each.
    #[arg(long, value_delimiter = ',', default_value = "100,250,500,1000")]
    levels: Vec<usize>,
    /// Seconds of streaming per level.
    #[arg(long, default_value_t = 10)]
    seconds: u64,
    /// Samples per second per agent.
    #[arg(long, default_value_t = 100)]
    rate_hz: u32,
    /// Batch interval in milliseconds.
    #[arg(long, default_value_t = 100)]
    batch_ms: u64,
    /// p99 acknowledgement latency goal, ms.
    #[arg(long, default_value_t = 100.0)]
    goal_p99_ms: f64,
    /// Send JSON text batches (protocol version 1) instead of binary frames.
    #[arg(long, conflicts_with = "compare")]
    json: bool,
    /// Run every level twice: JSON batches, then binary batches.
    #[arg(long)]
    compare: bool,
    /// Latencies of batches sent in each agent's first this many seconds are left out of
    /// the "p99 steady" column (connection and session start of all agents at once).
    #[arg(long, default_value_t = 1.0)]
    warmup_s: f64,
    /// Soak reporting: every this many seconds print a row for the interval (acks,
    /// latency percentiles, process memory, server CPU, database size); 0 = off. Use with
    /// one level and a long --seconds, e.g. `--levels 250 --seconds 1800 --report-every-s 60`.
    #[arg(long, default_value_t = 0)]
    report_every_s: u64,
    /// The server's database: a new SQLite file in a temporary folder (the default), or a
    /// PostgreSQL URL (an empty database: scripts/pg-cluster.sh makes a server).
    #[arg(long)]
    database: Option<telearm_server::store::Location>,
    /// Server instances on the database (more than one needs PostgreSQL).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u16).range(1..=8))]
    instances: u16,
    /// Agents connect through HAProxy (deploy/haproxy.cfg with this run's ports) instead of
    /// straight to the first instance.
    #[arg(long)]
    balancer: bool,
}

/// CPU seconds of the other processes named `names` (PostgreSQL's, HAProxy's).
fn process_cpu_seconds(names: &[&str]) -> f64 {
    cpu_seconds_of("/proc", |comm| names.contains(&comm))
}

/// HAProxy in front of `servers` on a free port, with deploy/haproxy.cfg's settings.
fn start_balancer(
    dir: &std::path::Path,
    servers: &[std::net::SocketAddr],
) -> anyhow::Result<(std::process::Child, std::net::SocketAddr)> {
    let example = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/haproxy.cfg"),
    )?;
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let mut cfg = String::new();
    for line in example.lines() {
        let t = line.trim_start();
        if t.starts_with("bind ") {
            cfg.push_str(&format!("    bind 127.0.0.1:{port}\n"));
        } else if t.starts_with("server ") {
            continue;
        } else {
            cfg.push_str(line);
            cfg.push('\n');
            if t.starts_with("# the instances") {
                for (i, a) in servers.iter().enumerate() {
                    cfg.push_str(&format!("    server telearm{} {a} check\n", i + 1));
                }
            }
        }
    }
    let path = dir.join("haproxy.cfg");
    std::fs::write(&path, cfg)?;
    let child = std::process::Command::new("haproxy")
        .arg("-db")
        .arg("-f")
        .arg(&path)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .map_err(|e| anyhow::anyhow!("cannot start haproxy (apt-get install haproxy): {e}"))?;
    // Until its health checks see the instances (2 successes, 500 ms apart).
    std::thread::sleep(Duration::from_millis(1500));
    Ok((child, std::net::SocketAddr::from(([127, 0, 0, 1], port))))
}

/// Acknowledgement latencies of the current soak interval, shared by all agents' readers.
type IntervalLatencies = Arc<std::sync::Mutex<Histogram>>;

/// Smallest latency told apart, ms; each bucket is [`H_RATIO`] times wider than the last.
const H_MIN_MS: f64 = 0.001;
/// Bucket growth: percentiles are exact to within 1 % (half of it at the bucket's middle).
const H_RATIO: f64 = 1.01;
/// Buckets up to 0.001 ms x 1.01^2100, about 20 minutes.
const H_BUCKETS: usize = 2100;

/// A latency histogram of constant size (16.8 KB), so that a soak's memory figure is the
/// server's and not a record of every acknowledgement (16 bytes each, 290 MB after 30
/// minutes at 1000 agents).
#[derive(Clone)]
struct Histogram {
    counts: Vec<u64>,
    n: u64,
    max_ms: f64,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram {
            counts: vec![0; H_BUCKETS],
            n: 0,
            max_ms: 0.0,
        }
    }
}

impl Histogram {
    fn bucket(ms: f64) -> usize {
        if ms <= H_MIN_MS {
            return 0;
        }
        (((ms / H_MIN_MS).ln() / H_RATIO.ln()) as usize).min(H_BUCKETS - 1)
    }

    fn record(&mut self, ms: f64) {
        self.counts[Self::bucket(ms)] += 1;
        self.n += 1;
        self.max_ms = self.max_ms.max(ms);
    }

    fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
        self.n += other.n;
        self.max_ms = self.max_ms.max(other.max_ms);
    }

    /// The nearest-rank percentile `p` (0-100), as its bucket's geometric middle; 100 is
    /// the exact maximum.
    fn percentile(&self, p: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        if p >= 100.0 {
            return self.max_ms;
        }
        let rank = ((p / 100.0) * self.n as f64).ceil().max(1.0) as u64;
        let mut seen = 0u64;
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                let mid = H_MIN_MS * H_RATIO.powf(i as f64 + 0.5);
                return mid.min(self.max_ms);
            }
        }
        self.max_ms
    }
}

/// Resident memory of this process (server and load generator together), MiB.
fn rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmRSS:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Prints one soak row per `every` until `stop` is set.
fn soak_reporter(
    every: Duration,
    interval: IntervalLatencies,
    db_path: PathBuf,
    stop: Arc<std::sync::atomic::AtomicBool>,
) {
    println!(
        "{:>7} {:>10} {:>8} {:>8} {:>8} {:>9} {:>10} {:>8} {:>5}",
        "t s", "acks/s", "p50 ms", "p99 ms", "max ms", "RSS MiB", "server CPU", "DB MiB", "load1"
    );
    let t0 = Instant::now();
    let mut cpu0 = cpu_seconds(&["server-rt", "sqlx-sqlite"]);
    let mut last = Instant::now();
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(200));
        if last.elapsed() < every {
            continue;
        }
        let secs = last.elapsed().as_secs_f64();
        last = Instant::now();
        let v = match interval.lock() {
            Ok(mut g) => std::mem::take(&mut *g),
            Err(_) => Histogram::default(),
        };
        let cpu = cpu_seconds(&["server-rt", "sqlx-sqlite"]);
        let wal = db_path.with_extension("db-wal");
        let db_mib = [db_path.as_path(), wal.as_path()]
            .iter()
            .filter_map(|p| std::fs::metadata(p).ok())
            .map(|m| m.len() as f64)
            .sum::<f64>()
            / (1024.0 * 1024.0);
        println!(
            "{:>7.0} {:>10.0} {:>8.1} {:>8.1} {:>8.1} {:>9.1} {:>9.0}% {:>8.1} {:>5}",
            t0.elapsed().as_secs_f64(),
            v.n as f64 / secs,
            v.percentile(50.0),
            v.percentile(99.0),
            v.percentile(100.0),
            rss_mib(),
            100.0 * (cpu - cpu0) / secs,
            db_mib,
            load_average().split(' ').next().unwrap_or("?")
        );
        cpu0 = cpu;
    }
}

/// How agents encode batches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    /// JSON text frames, protocol version 1.
    Json,
    /// Binary frames, protocol version 2.
    Binary,
}

impl Format {
    fn name(self) -> &'static str {
        match self {
            Format::Json => "json",
            Format::Binary => "binary",
        }
    }
    fn protocol_version(self) -> u32 {
        match self {
            Format::Json => 1,
            Format::Binary => telearm_wire::BINARY_BATCHES_SINCE,
        }
    }
}

/// Client WebSocket settings: the same small read buffer as the server (tungstenite's
/// default zero-fills 128 KiB before every read, which dominated the load generator's
/// profile), and no Nagle delay, as a real agent should have.
fn ws_config() -> tokio_tungstenite::tungstenite::protocol::WebSocketConfig {
    tokio_tungstenite::tungstenite::protocol::WebSocketConfig::default()
        .read_buffer_size(telearm_server::ingest::READ_BUFFER_BYTES)
}

async fn connect(
    addr: std::net::SocketAddr,
    token: &str,
) -> anyhow::Result<
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
> {
    let mut req = format!("ws://{addr}/api/v1/ingest").into_client_request()?;
    req.headers_mut()
        .insert("authorization", format!("Bearer {token}").parse()?);
    let (ws, _) =
        tokio_tungstenite::connect_async_with_config(req, Some(ws_config()), true).await?;
    Ok(ws)
}

/// CPU seconds used by threads whose name starts with one of the prefixes (Linux /proc).
fn cpu_seconds(prefixes: &[&str]) -> f64 {
    cpu_seconds_of("/proc/self/task", |comm| {
        prefixes.iter().any(|x| comm.starts_with(x))
    })
}

/// User + system CPU seconds of the entries of `dir` (`/proc` or `/proc/self/task`) whose
/// command name `matches`; NaN if `dir` cannot be read.
fn cpu_seconds_of(dir: &str, matches: impl Fn(&str) -> bool) -> f64 {
    let ticks = 100.0; // USER_HZ on Linux
    let Ok(entries) = std::fs::read_dir(dir) else {
        return f64::NAN;
    };
    let mut total = 0.0;
    for e in entries.flatten() {
        let p = e.path();
        let comm = std::fs::read_to_string(p.join("comm")).unwrap_or_default();
        if !matches(comm.trim()) {
            continue;
        }
        let stat = std::fs::read_to_string(p.join("stat")).unwrap_or_default();
        // Fields after the ")" of the command: state is field 3, utime 14, stime 15.
        if let Some(rest) = stat.rsplit(')').next() {
            let f: Vec<&str> = rest.split_whitespace().collect();
            let ut: f64 = f.get(11).and_then(|v| v.parse().ok()).unwrap_or(0.0);
            let st: f64 = f.get(12).and_then(|v| v.parse().ok()).unwrap_or(0.0);
            total += (ut + st) / ticks;
        }
    }
    total
}

fn samples_for(agent: usize, first: u64, n: usize, rate_hz: u32) -> Vec<Sample> {
    let phase0 = agent as f32 * 0.37;
    (0..n)
        .map(|k| {
            let i = first + k as u64;
            let t = i as f32 / rate_hz as f32;
            let ph = 2.0 * std::f32::consts::PI * 0.25 * t + phase0;
            let elbow = 60.0 - 60.0 * ph.cos();
            let half = elbow.to_radians() / 2.0;
            let mut a = [0.0f32; 7];
            for (j, v) in a.iter_mut().enumerate() {
                *v = ((elbow * (j as f32 + 1.0) / 8.0) * 100.0).round() / 100.0;
            }
            Sample {
                t_us: (i * 1_000_000 / u64::from(rate_hz)) as i64,
                angles_deg: a,
                orientations: [
                    [1.0, 0.0, 0.0, 0.0],
                    [(half / 2.0).cos(), (half / 2.0).sin(), 0.0, 0.0],
                    [half.cos(), 0.0, half.sin(), 0.0],
                    [half.cos(), 0.0, half.sin() * 0.6, half.sin() * 0.8],
                ],
            }
        })
        .collect()
}

#[derive(Default)]
struct AgentResult {
    sent_batches: u64,
    acked_batches: u64,
    acked_samples: u64,
    latencies_ms: Histogram,
    /// Latencies of batches sent after the warm-up.
    steady_ms: Histogram,
    ended: bool,
    error: Option<String>,
}

async fn run_agent(
    addr: std::net::SocketAddr,
    token: String,
    agent: usize,
    args: Arc<Args>,
    format: Format,
    start_delay: Duration,
    interval: IntervalLatencies,
) -> AgentResult {
    let mut res = AgentResult::default();
    if let Err(e) = agent_inner(
        addr,
        &token,
        agent,
        &args,
        format,
        start_delay,
        interval,
        &mut res,
    )
    .await
    {
        res.error = Some(e.to_string());
    }
    res
}

// One simulated agent's whole life; the parameters are its identity and the run's knobs.
#[allow(clippy::too_many_arguments)]
async fn agent_inner(
    addr: std::net::SocketAddr,
    token: &str,
    agent: usize,
    args: &Args,
    format: Format,
    start_delay: Duration,
    interval: IntervalLatencies,
    res: &mut AgentResult,
) -> anyhow::Result<()> {
    tokio::time::sleep(start_delay).await;
    let ws = connect(addr, token).await?;
    let (mut tx, mut rx) = ws.split();
    let hello = AgentMessage::Hello {
        protocol_version: format.protocol_version(),
        agent_version: "loadgen".into(),
    };
    tx.send(Message::Text(hello.to_json().into())).await?;
    let sid = Uuid::new_v4();
    let start = AgentMessage::SessionStart(SessionStart {
        session_id: sid,
        side: Side::Right,
        exercise: "elbow_flexion".into(),
        started_at_unix_ms: telearm_server::store::now_ms(),
        sample_rate_hz: args.rate_hz as f32,
        calibration_quality: 0.9,
    });
    tx.send(Message::Text(start.to_json().into())).await?;
    let per_batch = (u64::from(args.rate_hz) * args.batch_ms / 1000).max(1) as usize;
    let n_batches = args.seconds * 1000 / args.batch_ms;
    let warmup_batches = (args.warmup_s * 1000.0 / args.batch_ms as f64).ceil() as u64;
    let sent_at: Arc<std::sync::Mutex<HashMap<u64, Instant>>> = Arc::default();
    let sent2 = sent_at.clone();
    let streaming_s = args.seconds;
    // Reader: acks until SessionEnded or timeout.
    let reader = tokio::spawn(async move {
        let mut lat = Histogram::default();
        let mut steady = Histogram::default();
        let mut acked = 0u64;
        let mut ended = false;
        let deadline = Instant::now() + Duration::from_secs(args_timeout(streaming_s));
        while Instant::now() < deadline {
            let m = match tokio::time::timeout(Duration::from_secs(30), rx.next()).await {
                Ok(Some(Ok(Message::Text(t)))) => t,
                Ok(Some(Ok(_))) => continue,
                _ => break,
            };
            match ServerMessage::parse(m.as_str()) {
                Ok(ServerMessage::BatchAck { seq, .. }) => {
                    acked += 1;
                    let t0 = sent2.lock().ok().and_then(|mut m| m.remove(&seq));
                    if let Some(t0) = t0 {
                        let ms = t0.elapsed().as_secs_f64() * 1000.0;
                        lat.record(ms);
                        if let Ok(mut v) = interval.lock() {
                            v.record(ms);
                        }
                        if seq >= warmup_batches {
                            steady.record(ms);
                        }
                    }
                }
                Ok(ServerMessage::SessionEnded { .. }) => {
                    ended = true;
                    break;
                }
                Ok(ServerMessage::Error { message, .. }) => {
                    tracing::warn!(%message, "server error");
                    break;
                }
                _ => {}
            }
        }
        (lat, steady, acked, ended)
    });
    let mut tick = tokio::time::interval(Duration::from_millis(args.batch_ms));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    for seq in 0..n_batches {
        tick.tick().await;
        let samples = samples_for(agent, seq * per_batch as u64, per_batch, args.rate_hz);
        let batch = Batch {
            session_id: sid,
            seq,
            samples,
        };
        // Encoding is part of the agent's cost, so it is done here, not ahead of time.
        let frame = match format {
            Format::Json => Message::Text(AgentMessage::Batch(batch).to_json().into()),
            Format::Binary => Message::Binary(batch.to_binary()?.into()),
        };
        if let Ok(mut m) = sent_at.lock() {
            m.insert(seq, Instant::now());
        }
        tx.send(frame).await?;
        res.sent_batches += 1;
    }
    let end = AgentMessage::SessionEnd {
        session_id: sid,
        ended_at_unix_ms: telearm_server::store::now_ms(),
        last_seq: n_batches.checked_sub(1),
    };
    tx.send(Message::Text(end.to_json().into())).await?;
    let (lat, steady, acked, ended) = reader.await?;
    res.latencies_ms = lat;
    res.steady_ms = steady;
    res.acked_batches = acked;
    res.acked_samples = acked * per_batch as u64;
    res.ended = ended;
    let _ = tx.send(Message::Close(None)).await;
    Ok(())
}

async fn long_session(addr: std::net::SocketAddr, token: String) -> anyhow::Result<Uuid> {
    let mut ws = connect(addr, &token).await?;
    let hello = AgentMessage::Hello {
        protocol_version: telearm_wire::PROTOCOL_VERSION,
        agent_version: "loadgen".into(),
    };
    ws.send(Message::Text(hello.to_json().into())).await?;
    let sid = Uuid::new_v4();
    let start = AgentMessage::SessionStart(SessionStart {
        session_id: sid,
        side: Side::Left,
        exercise: "shoulder_flexion".into(),
        started_at_unix_ms: telearm_server::store::now_ms(),
        sample_rate_hz: 100.0,
        calibration_quality: 0.9,
    });
    ws.send(Message::Text(start.to_json().into())).await?;
    let batches: u64 = 180;
    for seq in 0..batches {
        let samples = samples_for(7, seq * 1000, 1000, 100);
        let b = Batch {
            session_id: sid,
            seq,
            samples,
        };
        ws.send(Message::Binary(b.to_binary()?.into())).await?;
    }
    let end = AgentMessage::SessionEnd {
        session_id: sid,
        ended_at_unix_ms: telearm_server::store::now_ms(),
        last_seq: Some(batches - 1),
    };
    ws.send(Message::Text(end.to_json().into())).await?;
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        match tokio::time::timeout(Duration::from_secs(60), ws.next()).await {
            Ok(Some(Ok(Message::Text(t)))) => {
                if let Ok(ServerMessage::SessionEnded { .. }) = ServerMessage::parse(t.as_str()) {
                    return Ok(sid);
                }
            }
            Ok(Some(Ok(_))) => {}
            _ => break,
        }
    }
    anyhow::bail!("30-minute session did not end cleanly")
}

/// How long an agent's reader waits for acknowledgements: the streaming time plus five
/// minutes for a backlog to drain.
fn args_timeout(streaming_s: u64) -> u64 {
    streaming_s + 300
}

async fn make_devices(db: &Db, n: usize) -> anyhow::Result<Vec<String>> {
    let user = admin::create_account(
        db,
        "loadgen",
        "Load Gen",
        Role::Physician,
        "loadgen-password",
    )
    .await
    .or_else(|_| Ok::<_, anyhow::Error>(Uuid::nil()))?;
    let user = if user.is_nil() {
        db.user_by_username("loadgen")
            .await?
            .context("loadgen user")?
            .id
    } else {
        user
    };
    let mut tokens = Vec::with_capacity(n);
    for i in 0..n {
        let p = db
            .create_patient(user, &format!("load patient {i}"), None, "")
            .await?;
        let code = Uuid::new_v4().to_string();
        db.create_pairing_code(
            &token_hash(&code),
            p.id,
            user,
            telearm_server::store::now_ms() + 60_000,
        )
        .await?;
        let token = Uuid::new_v4().simple().to_string();
        db.redeem_pairing_code(&token_hash(&code), "loadgen", &token_hash(&token))
            .await?
            .context("pairing failed")?;
        tokens.push(token);
    }
    Ok(tokens)
}

/// The 1, 5 and 15 minute load averages (other processes on the machine share the cores).
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// Runs one level (n agents, one format), prints its row, returns the samples acked.
#[allow(clippy::too_many_arguments)]
fn run_level(
    args: &Arc<Args>,
    load_rt: &tokio::runtime::Runtime,
    addr: std::net::SocketAddr,
    tokens: &[String],
    n: usize,
    format: Format,
    best: &mut HashMap<&'static str, usize>,
    db_path: &std::path::Path,
) -> u64 {
    let interval: IntervalLatencies = Arc::default();
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let reporter = (args.report_every_s > 0).then(|| {
        let (every, interval, db, stop) = (
            Duration::from_secs(args.report_every_s),
            interval.clone(),
            db_path.to_path_buf(),
            stop.clone(),
        );
        std::thread::spawn(move || soak_reporter(every, interval, db, stop))
    });
    let server_cpu0 = cpu_seconds(&["server-rt", "sqlx-sqlite"]);
    let load_cpu0 = cpu_seconds(&["load-rt"]);
    let other_cpu0 = process_cpu_seconds(&["postgres", "haproxy"]);
    let t0 = Instant::now();
    let results: Vec<AgentResult> = load_rt.block_on(async {
        let mut handles = Vec::with_capacity(n);
        for (i, tok) in tokens.iter().take(n).enumerate() {
            let delay = Duration::from_micros(args.batch_ms * 1000 * i as u64 / n as u64);
            handles.push(tokio::spawn(run_agent(
                addr,
                tok.clone(),
                i,
                args.clone(),
                format,
                delay,
                interval.clone(),
            )));
        }
        let mut out = Vec::with_capacity(n);
        for h in handles {
            out.push(h.await.unwrap_or_default());
        }
        out
    });
    let wall = t0.elapsed().as_secs_f64();
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    if let Some(r) = reporter {
        let _ = r.join();
    }
    let server_cpu = cpu_seconds(&["server-rt", "sqlx-sqlite"]) - server_cpu0;
    let load_cpu = cpu_seconds(&["load-rt"]) - load_cpu0;
    let other_cpu = process_cpu_seconds(&["postgres", "haproxy"]) - other_cpu0;
    let sent: u64 = results.iter().map(|r| r.sent_batches).sum();
    let acked: u64 = results.iter().map(|r| r.acked_batches).sum();
    let acked_samples: u64 = results.iter().map(|r| r.acked_samples).sum();
    let errors = results
        .iter()
        .filter(|r| r.error.is_some() || !r.ended)
        .count();
    if let Some(e) = results.iter().find_map(|r| r.error.clone()) {
        eprintln!("  first agent error: {e}");
    }
    let unended = results.iter().filter(|r| !r.ended).count();
    if unended > 0 {
        eprintln!("  {unended} of {n} sessions were not acknowledged as ended");
    }
    let merged = |f: fn(&AgentResult) -> &Histogram| {
        let mut h = Histogram::default();
        for r in &results {
            h.merge(f(r));
        }
        h
    };
    let lat = merged(|r| &r.latencies_ms);
    let steady = merged(|r| &r.steady_ms);
    let p99 = lat.percentile(99.0);
    let expected = n as u64 * (args.seconds * 1000 / args.batch_ms);
    let lost = expected
        .saturating_sub(acked)
        .max(sent.saturating_sub(acked));
    let ok = lost == 0 && errors == 0 && p99 <= args.goal_p99_ms;
    if ok {
        let b = best.entry(format.name()).or_insert(n);
        *b = (*b).max(n);
    }
    println!(
        "{:>7} {:>6} {:>12} {:>12.0} {:>6} {:>8.1} {:>8.1} {:>10.1} {:>8.1} {:>9.0}% {:>9.0}% {:>8.0}% {:>5} {:>5}",
        n,
        format.name(),
        n as u64 * u64::from(args.rate_hz),
        acked_samples as f64 / args.seconds as f64,
        lost,
        lat.percentile(50.0),
        p99,
        steady.percentile(99.0),
        lat.percentile(100.0),
        100.0 * server_cpu / wall,
        100.0 * other_cpu / wall,
        100.0 * load_cpu / wall,
        if ok { "yes" } else { "no" },
        load_average().split(' ').next().unwrap_or("?")
    );
    acked_samples
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Arc::new(Args::parse());
    let dir = std::env::temp_dir().join(format!("telearm-loadgen-{}", Uuid::new_v4()));
    std::fs::create_dir_all(&dir)?;
    let db_path: PathBuf = dir.join("load.db");
    let server_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("server-rt")
        .enable_all()
        .build()?;
    let load_rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("load-rt")
        .enable_all()
        .build()?;
    let location = args
        .database
        .clone()
        .unwrap_or_else(|| telearm_server::store::Location::Sqlite(db_path.clone()));
    println!("database: {location}");
    if args.instances > 1 && !matches!(location, telearm_server::store::Location::Postgres(_)) {
        anyhow::bail!(
            "--instances above 1 needs --database postgres://... (one SQLite file serves one instance)"
        );
    }
    let mut config = Config::new(location);
    config.listen = std::net::SocketAddr::from(([127, 0, 0, 1], 0));
    let server = server_rt.block_on(telearm_server::spawn(config.clone()))?;
    let mut others = Vec::new();
    for _ in 1..args.instances {
        others.push(server_rt.block_on(telearm_server::spawn(config.clone()))?);
    }
    let mut balancer = None;
    let addr = if args.balancer {
        let mut all = vec![server.addr];
        all.extend(others.iter().map(|o| o.addr));
        let (child, lb) = start_balancer(&dir, &all)?;
        balancer = Some(child);
        lb
    } else {
        server.addr
    };
    println!(
        "{} instance(s){}",
        args.instances,
        if args.balancer { " behind HAProxy" } else { "" }
    );
    // What the empty schema takes (PostgreSQL's catalogue is several MiB): left out of
    // the bytes per sample.
    let used0 = server_rt.block_on(async {
        let _ = server.db.reclaim_space().await;
        server.db.used_bytes().await.unwrap_or(0)
    });
    let max_agents = args.levels.iter().copied().max().unwrap_or(0);
    let tokens = server_rt.block_on(make_devices(&server.db, max_agents))?;
    let formats: &[Format] = if args.compare {
        &[Format::Json, Format::Binary]
    } else if args.json {
        &[Format::Json]
    } else {
        &[Format::Binary]
    };
    println!(
        "telearm-loadgen: {} s per level, {} samples/s per agent, batches every {} ms; goal p99 <= {} ms, zero loss; load average {}",
        args.seconds,
        args.rate_hz,
        args.batch_ms,
        args.goal_p99_ms,
        load_average()
    );
    println!(
        "{:>7} {:>6} {:>12} {:>12} {:>6} {:>8} {:>8} {:>10} {:>8} {:>10} {:>10} {:>9} {:>5} {:>5}",
        "agents",
        "format",
        "target sps",
        "acked sps",
        "lost",
        "p50 ms",
        "p99 ms",
        "p99 steady",
        "max ms",
        "server CPU",
        "db+lb CPU",
        "load CPU",
        "goal",
        "load1"
    );
    let mut best: HashMap<&'static str, usize> = HashMap::new();
    let mut total_samples: u64 = 0;
    for &n in &args.levels {
        for &format in formats {
            let acked_samples = run_level(
                &args, &load_rt, addr, &tokens, n, format, &mut best, &db_path,
            );
            total_samples += acked_samples;
        }
    }
    let (used, file) = server_rt.block_on(async {
        // Ended sessions are merged in the background: measure after the merges.
        if let Err(e) = server.writer.settle().await {
            eprintln!("warning: storage not settled before measuring: {e}");
        }
        let file = server.db.size_bytes().await.unwrap_or(-1) - used0;
        if let Err(e) = server.db.reclaim_space().await {
            eprintln!("warning: space of deleted rows not reclaimed: {e}");
        }
        let used = server.db.used_bytes().await.unwrap_or(-1) - used0;
        (used, file)
    });
    println!(
        "disk: {:.1} bytes/sample used ({:.1} incl. free space: SQLite's free pages, PostgreSQL's rows deleted by the merges before VACUUM), {} samples stored; the empty schema ({used0} bytes) left out",
        used as f64 / total_samples.max(1) as f64,
        file as f64 / total_samples.max(1) as f64,
        total_samples
    );
    // A 30-minute session at 100 Hz (180 000 samples) streamed in 1000-sample batches,
    // then read back whole (the goal: < 200 ms).
    if let Some(token) = tokens.first() {
        let sid = load_rt.block_on(long_session(addr, token.clone()))?;
        let (best_ms, n, bytes) = server_rt.block_on(async {
            if let Err(e) = server.writer.settle().await {
                eprintln!("warning: storage not settled before reading back: {e}");
            }
            let mut best = f64::INFINITY;
            let mut n = 0;
            for _ in 0..5 {
                let t = Instant::now();
                n = server.db.samples(sid).await.map(|v| v.len()).unwrap_or(0);
                best = best.min(t.elapsed().as_secs_f64() * 1000.0);
            }
            (best, n, server.db.chunk_bytes(sid).await.unwrap_or(0))
        });
        println!(
            "30-min session: {n} samples read back in {best_ms:.1} ms (best of 5); chunk payload {:.1} bytes/sample",
            bytes as f64 / n.max(1) as f64
        );
    }
    for &format in formats {
        match best.get(format.name()) {
            Some(n) => println!(
                "highest level meeting the goal ({}): {n} agents = {} samples/s",
                format.name(),
                *n as u64 * u64::from(args.rate_hz)
            ),
            None => println!("no level met the goal ({})", format.name()),
        }
    }
    println!("load average at the end: {}", load_average());
    println!(
        "CPU: percent of one core over the level's wall time (200% = both cores); db+lb: PostgreSQL's and HAProxy's processes"
    );
    if let Some(mut b) = balancer {
        let _ = b.kill();
        let _ = b.wait();
    }
    for o in others {
        server_rt.block_on(o.shutdown())?;
    }
    server_rt.block_on(server.shutdown())?;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_percentiles_are_within_one_percent_of_the_exact_ones() {
        // 1.00, 1.01, ..., 100.99 ms: nearest rank p50 is the 5000th value (50.99 ms),
        // p99 the 9900th (99.99 ms), the maximum 100.99 ms.
        let values: Vec<f64> = (0..10_000).map(|i| 1.0 + f64::from(i) * 0.01).collect();
        let mut h = Histogram::default();
        for &v in values.iter().rev() {
            h.record(v);
        }
        assert_eq!(h.n, 10_000);
        for (p, exact) in [(50.0, 50.99), (99.0, 99.99), (1.0, 1.99)] {
            let got = h.percentile(p);
            assert!((got / exact - 1.0).abs() < 0.01, "p{p}: {got} vs {exact}");
        }
        assert_eq!(h.percentile(100.0), values[9_999]);
        // Merging two halves gives the same answer as one histogram of all.
        let (mut a, mut b) = (Histogram::default(), Histogram::default());
        for (i, &v) in values.iter().enumerate() {
            if i % 2 == 0 { a.record(v) } else { b.record(v) }
        }
        a.merge(&b);
        assert_eq!(a.percentile(99.0), h.percentile(99.0));
        assert!(Histogram::default().percentile(50.0).is_nan());
        // Out of range values land in the end buckets, never panic.
        let mut e = Histogram::default();
        e.record(0.0);
        e.record(1e12);
        assert_eq!(e.percentile(100.0), 1e12);
    }
}
