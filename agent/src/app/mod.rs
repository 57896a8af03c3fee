//! `telearm-agent` (no arguments) or `telearm-agent app`: the patient's app, a local web
//! page served by the agent on 127.0.0.1 and opened in the default browser.
//!
//! The contract with the page (`web/app.html`, `web/src/app/`) is
//! docs/patient-app-api.md: the security rules ([`security`]), the API ([`api`]), the
//! State object and the events ([`state`]). The page's files are embedded in the binary
//! ([`assets`]), the plan is kept in the agent's folder (plan.rs): the app works offline.

pub mod api;
pub mod assets;
pub mod instance;
pub mod language;
pub mod security;
pub mod session;
pub mod state;

use std::net::{Ipv4Addr, SocketAddr};
use std::path::PathBuf;
use std::sync::Arc;

use axum::Router;
use axum::routing::{get, post};

use crate::config::{Pairing, config_dir};
use state::{App, Options};

#[derive(clap::Args, Debug, Clone)]
pub struct AppArgs {
    /// Port on 127.0.0.1 to serve the app on (default: a free one)
    #[arg(long, default_value_t = 0)]
    pub listen_port: u16,
    /// Do not open the browser; only print the app's address
    #[arg(long)]
    pub no_browser: bool,
    /// A pairing link from the physician (`telearm://pair?server=URL&code=CODE`): the app
    /// opens with the address and the code filled in
    #[arg(long, value_name = "LINK")]
    pub pair_link: Option<String>,
    /// The same link as a bare argument: what the desktop entry's `telearm-agent app %u`
    /// passes when the system opens a `telearm:` link
    #[arg(value_name = "LINK", hide = true, conflicts_with = "pair_link")]
    pub link: Option<String>,
    /// Serial port of the board (default: found by its USB IDs)
    #[arg(long, conflicts_with = "simulate")]
    pub port: Option<PathBuf>,
    /// Use the simulated board (its patient does the calibration and the plan's sets)
    #[arg(long)]
    pub simulate: bool,
    /// Seed of the simulated board
    #[arg(long, default_value_t = 1, hide = true)]
    pub seed: u64,
    /// Speed of the simulated board: 1 = real time, 0 = as fast as possible
    #[arg(long, default_value_t = 1.0, hide = true)]
    pub speed: f64,
    /// Speed of the simulated board during the calibration (default: --speed)
    #[arg(long, hide = true)]
    pub calibration_speed: Option<f64>,
    /// After each session, write when each of the simulated board's hand-sensor samples
    /// left the board (`board_t_us wall_unix_us` lines) to this file: the benchmark of
    /// the latency from the board to the app's own arm (web/e2e/app.mjs)
    #[arg(long, hide = true, requires = "simulate", value_name = "FILE")]
    pub simulate_frame_log: Option<PathBuf>,
    /// Directory for the agent's files (default: ~/.config/telearm)
    #[arg(long, env = "TELEARM_CONFIG_DIR")]
    pub config_dir: Option<PathBuf>,
}

/// [`AppArgs`] with every default (and `TELEARM_CONFIG_DIR`): `telearm-agent` alone.
pub fn default_args() -> AppArgs {
    #[derive(clap::Parser)]
    struct Only {
        #[command(flatten)]
        app: AppArgs,
    }
    use clap::Parser as _;
    match Only::try_parse_from(["telearm-agent"]) {
        Ok(only) => only.app,
        // Only a malformed environment variable can fail here; clap says which.
        Err(e) => e.exit(),
    }
}

/// Percent-encodes a query value (everything but the unreserved characters).
fn encode(value: &str) -> String {
    value
        .bytes()
        .map(|b| match b {
            b'A'..=b'Z' | b'a'..=b'z' | b'0'..=b'9' | b'-' | b'.' | b'_' | b'~' => {
                char::from(b).to_string()
            }
            _ => format!("%{b:02X}"),
        })
        .collect()
}

/// The router: the page, its assets and the API, behind the security guard.
// clippy.toml sends routes through the server's `Routes` (each declares who may call it);
// this is the agent's own server, where one rule covers every route: the guard layered
// below (token, Origin, Host), applied to all of them.
#[allow(clippy::disallowed_methods)]
pub fn router(app: Arc<App>) -> Router {
    Router::new()
        .route("/", get(assets::index))
        .route("/assets/{*path}", get(assets::asset))
        .route("/api/health", get(api::health))
        .route("/api/state", get(api::get_state))
        .route("/api/language", post(api::set_language))
        .route("/api/pair", post(api::pair))
        .route("/api/calibration/start", post(api::calibration_start))
        .route("/api/calibration/cancel", post(api::calibration_cancel))
        .route("/api/session/start", post(session::start))
        .route("/api/session/skip", post(session::skip))
        .route("/api/session/stop", post(session::stop))
        .route("/api/session/finish", post(session::finish))
        .route("/api/summary/close", post(session::close_summary))
        .route("/api/simulate/cable", post(session::simulated_cable))
        .route("/api/events", get(api::events))
        .layer(axum::middleware::from_fn_with_state(
            Arc::clone(&app),
            security::guard,
        ))
        .with_state(app)
}

/// Opens `url` in the default browser (`xdg-open`), without waiting for it.
fn open_browser(url: &str) {
    let spawned = std::process::Command::new("xdg-open")
        .arg(url)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn();
    match spawned {
        // Reap it in the background: xdg-open returns once the browser has the URL.
        Ok(mut child) => {
            std::thread::spawn(move || child.wait());
        }
        Err(e) => {
            tracing::warn!(error = %e, "cannot start xdg-open");
            eprintln!("Open this address in your web browser: {url}");
        }
    }
}

/// `telearm-agent app`.
pub fn run(args: &AppArgs) -> anyhow::Result<()> {
    let dir = config_dir(args.config_dir.as_deref())?;
    // The app is started from the desktop, where nobody reads standard error: its log
    // goes to agent.log in the agent's folder (as `run`'s), and to standard error too.
    crate::run::init_log(&dir, true);
    let prefill = match args.pair_link.as_ref().or(args.link.as_ref()) {
        Some(link) => Some(crate::pair::parse_link(link)?),
        None => None,
    };
    if !(args.speed.is_finite() && args.speed >= 0.0) {
        anyhow::bail!(
            "--speed must be 0 (as fast as possible) or a positive number, got {}",
            args.speed
        );
    }
    // Asked while the process has one thread (the time crate refuses once others run).
    let local_offset_s = crate::engine::local_offset_s();
    let query = match &prefill {
        Some((server, code)) => format!("&server={}&code={}", encode(server), encode(code)),
        None => String::new(),
    };
    // Before the runtime: finding the running app may wait for it (blocking, up to 10 s).
    let instance = match instance::claim(&dir)? {
        instance::Start::First(instance) => instance,
        instance::Start::Running { url } => {
            // Already open (the icon clicked twice, a pairing link while it runs): its
            // page again, with the link's address and code if there is one.
            let url = format!("{url}{query}");
            println!("telearm app: {url}");
            tracing::info!(dir = %dir.display(), "the app already runs: opening its page");
            if !args.no_browser {
                open_browser(&url);
            }
            return Ok(());
        }
    };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    runtime.block_on(serve(args, dir, instance, query, local_offset_s))
}

/// The app itself, once this process holds the folder (`instance`); `query` is the
/// pairing link's part of the page address (empty without one).
async fn serve(
    args: &AppArgs,
    dir: PathBuf,
    instance: instance::Instance,
    query: String,
    local_offset_s: Option<i32>,
) -> anyhow::Result<()> {
    // 127.0.0.1 only: the app is for this computer's user, never the network.
    let listener =
        tokio::net::TcpListener::bind(SocketAddr::from((Ipv4Addr::LOCALHOST, args.listen_port)))
            .await
            .map_err(|e| {
                anyhow::anyhow!(
                    "cannot listen on 127.0.0.1:{} ({e}): is the app already open? Choose \
                     another --listen-port or leave it out",
                    args.listen_port
                )
            })?;
    let port = listener.local_addr()?.port();
    let options = Options {
        dir: dir.clone(),
        simulate: args.simulate,
        seed: args.seed,
        speed: args.speed,
        calibration_speed: args.calibration_speed.unwrap_or(args.speed),
        port: args.port.clone(),
        frame_log: args.simulate_frame_log.clone(),
        local_offset_s,
    };
    let token = security::new_token()?;
    let app = Arc::new(App::new(options, token.clone(), port));
    let page = format!("http://127.0.0.1:{port}/?token={token}");
    instance.publish(&page)?;
    let url = format!("{page}{query}");
    // The first line of standard output, for whoever started the app (tests, scripts).
    println!("telearm app: {url}");
    tracing::info!(port, dir = %dir.display(), simulate = args.simulate, "app listening on 127.0.0.1");
    if let Ok(Some(pairing)) = Pairing::load(&dir) {
        api::refresh_plan(Arc::clone(&app), pairing);
    }
    if !args.no_browser {
        open_browser(&url);
    }
    let stopping = Arc::clone(&app);
    let shutdown = async move {
        let mut term =
            tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = async {
                match term.as_mut() {
                    Some(t) => { t.recv().await; }
                    None => std::future::pending::<()>().await,
                }
            } => {}
        }
        tracing::info!("stopping the app");
        stopping.stopping.send_replace(true);
    };
    // No Nagle: the angles events are small writes at 100 Hz, which Nagle's algorithm
    // may hold behind a client's delayed ACK (~40 ms), as the server does for its live
    // samples. (Measured: it changed nothing in the own arm's latency, docs/benchmarks.md;
    // the lag once seen in headless Chromium was its software compositor on busy cores.)
    use axum::serve::ListenerExt as _;
    let listener = listener.tap_io(|s| {
        let _ = s.set_nodelay(true);
    });
    axum::serve(listener, router(Arc::clone(&app)))
        .with_graceful_shutdown(shutdown)
        .await?;
    if let Some(cancel) = app.lock().calibration_cancel.take() {
        cancel.store(true, std::sync::atomic::Ordering::Relaxed);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn query_values_are_percent_encoded() {
        assert_eq!(
            encode("https://c.example:8443/a b"),
            "https%3A%2F%2Fc.example%3A8443%2Fa%20b"
        );
        assert_eq!(encode("K7QM-2XPA"), "K7QM-2XPA");
    }
}
