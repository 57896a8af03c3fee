//! telearm server: patients, sessions, range of motion and progress behind authentication.
//!
//! The router is built in one place ([`router`]) from per-resource modules; every handler
//! shares [`AppState`] and returns [`error::Result`]. See `docs/server.md` for running it,
//! `docs/api.md` for the HTTP API and `docs/ingest-protocol.md` for the agent protocol.

pub mod admin;
pub mod auth;
pub mod chunk;
pub mod error;
pub mod ingest;
pub mod live;
pub mod patient_view;
pub mod patients;
pub mod progress;
pub mod reports;
pub mod rom;
pub mod sessions;
pub mod store;
pub mod tls;
pub mod web;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::routing::{get, post};
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};

use crate::store::{Db, IngestWriter};

/// Runtime configuration (from CLI flags and environment in `main.rs`).
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// SQLite database file.
    pub database: PathBuf,
    /// URL under which browsers reach the server (decides `Secure` cookies when https).
    pub public_url: Option<String>,
    /// TLS certificate chain (PEM) and private key (PEM), both or neither.
    pub tls: Option<(PathBuf, PathBuf)>,
    /// Directory with the built web app, served at `/` (optional).
    pub web_dir: Option<PathBuf>,
    /// Lifetime of a login session.
    pub session_ttl: Duration,
    /// Lifetime of a pairing code.
    pub pairing_ttl: Duration,
}

impl Config {
    /// Defaults: 127.0.0.1:8080, `telearm.db` in the working directory.
    pub fn new(database: PathBuf) -> Config {
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            database,
            public_url: None,
            tls: None,
            web_dir: None,
            session_ttl: Duration::from_secs(12 * 3600),
            pairing_ttl: Duration::from_secs(15 * 60),
        }
    }

    /// Whether cookies get the `Secure` attribute.
    pub fn secure_cookies(&self) -> bool {
        self.tls.is_some()
            || self
                .public_url
                .as_deref()
                .is_some_and(|u| u.starts_with("https://"))
    }
}

/// State shared by all handlers (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    /// Storage.
    pub db: Db,
    /// Group-commit writer for ingestion.
    pub writer: IngestWriter,
    /// Live fan-out to browsers.
    pub live: Arc<live::LiveHub>,
    /// Configuration.
    pub config: Arc<Config>,
    /// Failed-login counter.
    pub login_limiter: Arc<auth::LoginLimiter>,
    /// Becomes true when the server shuts down (WebSocket tasks watch it).
    pub shutdown: watch::Receiver<bool>,
    /// Every WebSocket task holds a clone; shutdown waits until all are dropped.
    pub connections: mpsc::Sender<()>,
}

/// Builds the router.
pub fn router(state: AppState) -> Router {
    let api = Router::new()
        .route("/auth/login", post(auth::login))
        .route("/auth/logout", post(auth::logout))
        .route("/auth/me", get(auth::me))
        .route(
            "/patients",
            get(patients::list_patients).post(patients::create_patient),
        )
        .route("/patients/{patient_id}", get(patients::get_patient))
        .route(
            "/patients/{patient_id}/care-team",
            post(patients::add_physician),
        )
        .route(
            "/patients/{patient_id}/pairing-codes",
            post(patients::create_pairing_code),
        )
        .route(
            "/patients/{patient_id}/devices",
            get(patients::list_devices),
        )
        .route(
            "/patients/{patient_id}/devices/{device_id}/revoke",
            post(patients::revoke_device),
        )
        .route(
            "/patients/{patient_id}/prescriptions",
            get(patients::list_prescriptions).post(patients::create_prescription),
        )
        .route(
            "/patients/{patient_id}/sessions",
            get(sessions::list_sessions),
        )
        .route(
            "/patients/{patient_id}/progress",
            get(progress::get_progress),
        )
        .route(
            "/patients/{patient_id}/rom.csv",
            get(reports::patient_rom_csv),
        )
        .route(
            "/patients/{patient_id}/fhir",
            get(reports::patient_fhir_bundle),
        )
        .route("/patients/{patient_id}/live", get(live::live_ws))
        .route("/sessions/{session_id}", get(sessions::get_session))
        .route("/sessions/{session_id}/rom", get(sessions::get_session_rom))
        .route("/sessions/{session_id}/samples", get(sessions::get_samples))
        .route(
            "/sessions/{session_id}/stream.csv",
            get(reports::session_stream_csv),
        )
        .route(
            "/sessions/{session_id}/rom.csv",
            get(reports::session_rom_csv),
        )
        .route("/pair", post(patients::pair_device))
        .route("/ingest", get(ingest::ingest_ws))
        .route("/admin/audit", get(admin::audit_log))
        .route("/admin/users", get(admin::list_users));
    Router::new()
        .route("/healthz", get(healthz))
        .nest("/api/v1", api)
        .fallback(web::serve_static)
        .with_state(state)
}

async fn healthz(
    axum::extract::State(state): axum::extract::State<AppState>,
) -> error::Result<axum::Json<serde_json::Value>> {
    state.db.size_bytes().await?;
    Ok(axum::Json(serde_json::json!({"status": "ok"})))
}

/// Resolves once shutdown has been requested (the watch value became true).
pub async fn until_shutdown(rx: &mut watch::Receiver<bool>) {
    let _ = rx.wait_for(|v| *v).await;
}

/// A running server (for tests and the load generator).
pub struct RunningServer {
    /// Bound address.
    pub addr: SocketAddr,
    /// Storage handle (for direct inspection).
    pub db: Db,
    shutdown: watch::Sender<bool>,
    join: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl RunningServer {
    /// Graceful shutdown: stop accepting, let WebSocket tasks finish acknowledging what
    /// they have read, commit the queued writes, close the database.
    pub async fn shutdown(self) -> anyhow::Result<()> {
        let _ = self.shutdown.send(true);
        self.join
            .await
            .map_err(|e| anyhow::anyhow!("server task failed: {e}"))?
    }
}

/// Opens the database and starts serving on `config.listen` (port 0 = any free port).
pub async fn spawn(config: Config) -> anyhow::Result<RunningServer> {
    // A bad certificate or key is reported before anything is opened.
    let tls_config = match &config.tls {
        Some((cert, key)) => Some(tls::load_server_config(cert, key)?),
        None => None,
    };
    let db = Db::open(&config.database)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open database {}: {e}", config.database.display()))?;
    let listener = TcpListener::bind(config.listen)
        .await
        .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.listen))?;
    let addr = listener.local_addr()?;
    let incoming = tls::Incoming::new(listener, tls_config)?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    let (writer, writer_task) = IngestWriter::start(db.clone());
    let (conn_tx, mut conn_rx) = mpsc::channel::<()>(1);
    let state = AppState {
        db: db.clone(),
        writer: writer.clone(),
        live: Arc::new(live::LiveHub::default()),
        config: Arc::new(config),
        login_limiter: Arc::new(auth::LoginLimiter::default()),
        shutdown: shutdown_rx.clone(),
        connections: conn_tx,
    };
    let app = router(state);
    let db2 = db.clone();
    let join = tokio::spawn(async move {
        let mut rx = shutdown_rx;
        let signal = async move { until_shutdown(&mut rx).await };
        incoming.serve(app, signal).await?;
        // WebSocket tasks outlive the HTTP connection: wait (bounded) until they have sent
        // their last acknowledgements and dropped their connection tokens.
        let _ = tokio::time::timeout(Duration::from_secs(10), conn_rx.recv()).await;
        writer.stop().await;
        let _ = tokio::time::timeout(Duration::from_secs(10), writer_task).await;
        db2.close().await;
        tracing::info!("shut down cleanly");
        Ok(())
    });
    tracing::info!(%addr, "listening");
    Ok(RunningServer {
        addr,
        db,
        shutdown: shutdown_tx,
        join,
    })
}
