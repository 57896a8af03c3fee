//! telearm server: patients, sessions, range of motion and progress behind authentication.
//!
//! The router is built in one place ([`router`]) from per-resource modules; every handler
//! shares [`AppState`] and returns [`error::Result`]. See `docs/server.md` for running it,
//! `docs/api.md` for the HTTP API and `docs/ingest-protocol.md` for the agent protocol.

pub mod admin;
pub mod auth;
pub mod chunk;
pub mod error;
pub mod exercises;
pub mod headers;
pub mod ingest;
pub mod live;
pub mod patient_view;
pub mod patients;
pub mod progress;
pub mod relay;
pub mod reports;
pub mod results;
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

use crate::store::Db;
use crate::store::writer::{IngestWriter, OnMerged};

/// Runtime configuration (from CLI flags and environment in `main.rs`).
#[derive(Debug, Clone)]
pub struct Config {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// The database: a SQLite file (the default) or a PostgreSQL URL.
    pub database: store::Location,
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
    /// Largest size the database file may grow to (SQLite `max_page_count`), or no limit.
    /// When it is reached, ingestion refuses new batches with `storage_full` (nothing is
    /// acknowledged that is not stored) and agents keep them until there is room.
    pub max_db_bytes: Option<u64>,
    /// NATS server for the live relay between instances (`nats://host:port`), or none: a
    /// single instance, live fan-out in process only (see [`relay`]).
    pub nats: Option<String>,
}

impl Config {
    /// Defaults: 127.0.0.1:8080; `database` a SQLite path or a [`store::Location`].
    pub fn new(database: impl Into<store::Location>) -> Config {
        Config {
            listen: SocketAddr::from(([127, 0, 0, 1], 8080)),
            database: database.into(),
            public_url: None,
            tls: None,
            web_dir: None,
            session_ttl: Duration::from_secs(12 * 3600),
            pairing_ttl: Duration::from_secs(15 * 60),
            max_db_bytes: None,
            nats: None,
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

/// Who may call a route. Every route is registered with one (see [`Routes`]); the security
/// suite (server/tests/security.rs) calls every route of [`route_table`] as every role and
/// checks the answer against this, so a new route cannot ship without a declared check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Anyone (health, login, pairing-code redemption, the web app's files).
    Public,
    /// Any logged-in user (physician or admin).
    User,
    /// A physician in the care team of the patient named in the path (`{patient_id}`, or the
    /// patient of `{session_id}`); others get 404 so ids cannot be probed.
    CareTeam,
    /// Admins only (403 for physicians).
    Admin,
    /// A paired, unrevoked device (`Authorization: Bearer <device token>`).
    Device,
    /// A browser session opened with a patient-view link (cookie `telearm_patient_view`,
    /// server/src/patient_view.rs): only that link's patient, whose id is never in the path.
    PatientView,
}

/// One row of the route table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RouteSpec {
    /// HTTP method (`GET`, `POST`).
    pub method: &'static str,
    /// Path with `{param}` placeholders, as registered.
    pub path: &'static str,
    /// Who may call it.
    pub access: Access,
    /// Whether it is a WebSocket upgrade.
    pub websocket: bool,
}

/// Builds the router and its route table together: the only way to add a route
/// (`Router::route` is a disallowed method elsewhere in this crate, see clippy.toml).
pub struct Routes {
    router: Router<AppState>,
    table: Vec<RouteSpec>,
}

impl Routes {
    fn new() -> Routes {
        Routes {
            router: Router::new(),
            table: Vec::new(),
        }
    }

    #[allow(clippy::disallowed_methods)]
    fn add(
        mut self,
        method: &'static str,
        path: &'static str,
        access: Access,
        websocket: bool,
        handler: axum::routing::MethodRouter<AppState>,
    ) -> Routes {
        self.router = self.router.route(path, handler);
        self.table.push(RouteSpec {
            method,
            path,
            access,
            websocket,
        });
        self
    }

    fn get<H, T>(self, path: &'static str, access: Access, handler: H) -> Routes
    where
        H: axum::handler::Handler<T, AppState>,
        T: 'static,
    {
        self.add("GET", path, access, false, get(handler))
    }

    fn post<H, T>(self, path: &'static str, access: Access, handler: H) -> Routes
    where
        H: axum::handler::Handler<T, AppState>,
        T: 'static,
    {
        self.add("POST", path, access, false, post(handler))
    }

    fn websocket<H, T>(self, path: &'static str, access: Access, handler: H) -> Routes
    where
        H: axum::handler::Handler<T, AppState>,
        T: 'static,
    {
        self.add("GET", path, access, true, get(handler))
    }
}

/// Every route of the server, with its access rule (paths as served, `/api/v1` included).
fn routes() -> Routes {
    use Access::*;
    Routes::new()
        .get("/healthz", Public, healthz)
        .post("/api/v1/auth/login", Public, auth::login)
        .post("/api/v1/auth/logout", User, auth::logout)
        .get("/api/v1/auth/me", User, auth::me)
        .get("/api/v1/exercises", Public, exercises::catalogue)
        .get("/api/v1/patients", User, patients::list_patients)
        .post("/api/v1/patients", User, patients::create_patient)
        .get(
            "/api/v1/patients/{patient_id}",
            CareTeam,
            patients::get_patient,
        )
        .post(
            "/api/v1/patients/{patient_id}/care-team",
            CareTeam,
            patients::add_physician,
        )
        .post(
            "/api/v1/patients/{patient_id}/pairing-codes",
            CareTeam,
            patients::create_pairing_code,
        )
        .get(
            "/api/v1/patients/{patient_id}/devices",
            CareTeam,
            patients::list_devices,
        )
        .post(
            "/api/v1/patients/{patient_id}/devices/{device_id}/revoke",
            CareTeam,
            patients::revoke_device,
        )
        .post(
            "/api/v1/patients/{patient_id}/clinical",
            CareTeam,
            patients::set_clinical,
        )
        .get(
            "/api/v1/patients/{patient_id}/notes",
            CareTeam,
            patients::list_notes,
        )
        .post(
            "/api/v1/patients/{patient_id}/notes",
            CareTeam,
            patients::add_note,
        )
        .get(
            "/api/v1/patients/{patient_id}/prescriptions",
            CareTeam,
            patients::list_prescriptions,
        )
        .post(
            "/api/v1/patients/{patient_id}/prescriptions",
            CareTeam,
            patients::create_prescription,
        )
        .get(
            "/api/v1/patients/{patient_id}/sessions",
            CareTeam,
            sessions::list_sessions,
        )
        .get(
            "/api/v1/patients/{patient_id}/progress",
            CareTeam,
            progress::get_progress,
        )
        .get(
            "/api/v1/patients/{patient_id}/rom.csv",
            CareTeam,
            reports::patient_rom_csv,
        )
        .get(
            "/api/v1/patients/{patient_id}/fhir",
            CareTeam,
            reports::patient_fhir_bundle,
        )
        .websocket(
            "/api/v1/patients/{patient_id}/live",
            CareTeam,
            live::live_ws,
        )
        .get(
            "/api/v1/sessions/{session_id}",
            CareTeam,
            sessions::get_session,
        )
        .get(
            "/api/v1/sessions/{session_id}/rom",
            CareTeam,
            sessions::get_session_rom,
        )
        .get(
            "/api/v1/sessions/{session_id}/samples",
            CareTeam,
            sessions::get_samples,
        )
        .get(
            "/api/v1/sessions/{session_id}/stream.csv",
            CareTeam,
            reports::session_stream_csv,
        )
        .get(
            "/api/v1/sessions/{session_id}/rom.csv",
            CareTeam,
            reports::session_rom_csv,
        )
        .get(
            "/api/v1/patients/{patient_id}/patient-view-links",
            CareTeam,
            patient_view::list_links,
        )
        .post(
            "/api/v1/patients/{patient_id}/patient-view-links",
            CareTeam,
            patient_view::create_link,
        )
        .post(
            "/api/v1/patients/{patient_id}/patient-view-links/{link_id}/revoke",
            CareTeam,
            patient_view::revoke_link,
        )
        .post("/api/v1/patient-view/open", Public, patient_view::open)
        .get("/api/v1/patient-view/me", PatientView, patient_view::me)
        .post(
            "/api/v1/patient-view/logout",
            PatientView,
            patient_view::logout,
        )
        .get(
            "/api/v1/patient-view/summary",
            PatientView,
            patient_view::summary,
        )
        .post(
            "/api/v1/patient-view/quickdash",
            PatientView,
            patient_view::answer_quickdash,
        )
        .post(
            "/api/v1/patient-view/pain",
            PatientView,
            patient_view::rate_pain,
        )
        .post(
            "/api/v1/patient-view/language",
            PatientView,
            patient_view::set_language,
        )
        .websocket(
            "/api/v1/patient-view/live",
            PatientView,
            patient_view::live_ws,
        )
        .post("/api/v1/pair", Public, patients::pair_device)
        .websocket("/api/v1/ingest", Device, ingest::ingest_ws)
        .get("/api/v1/device/plan", Device, patients::device_plan)
        .get("/api/v1/device/language", Device, patients::device_language)
        .post(
            "/api/v1/device/language",
            Device,
            patients::set_device_language,
        )
        .get("/api/v1/admin/audit", Admin, admin::audit_log)
        .get("/api/v1/admin/users", Admin, admin::list_users)
}

/// The route table (for the security suite and docs/api.md).
pub fn route_table() -> Vec<RouteSpec> {
    routes().table
}

/// Builds the router: every route of `routes`, the web app as the fallback, and the
/// security headers on every response.
pub fn router(state: AppState) -> Router {
    routes()
        .router
        .fallback(web::serve_static)
        .layer(axum::middleware::map_response_with_state(
            state.clone(),
            headers::security_headers,
        ))
        .with_state(state)
}

async fn healthz(
    axum::extract::State(state): axum::extract::State<AppState>,
) -> error::Result<axum::Json<serde_json::Value>> {
    state.db.size_bytes().await?;
    // The relay's state is reported, never a failure: ingestion works without NATS.
    let body = match state.live.relay() {
        Some(relay) => serde_json::json!({"status": "ok", "relay": relay.health()}),
        None => serde_json::json!({"status": "ok"}),
    };
    Ok(axum::Json(body))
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
    /// Where the storage is (another instance can be started on the same).
    pub database: store::Location,
    /// The ingest writer (tests and the load benchmark call [`IngestWriter::settle`]).
    pub writer: IngestWriter,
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
    let db = Db::open_with_limit(config.database.clone(), config.max_db_bytes)
        .await
        .map_err(|e| anyhow::anyhow!("cannot open database {}: {e}", config.database))?;
    let listener = TcpListener::bind(config.listen)
        .await
        .map_err(|e| anyhow::anyhow!("cannot listen on {}: {e}", config.listen))?;
    let addr = listener.local_addr()?;
    let incoming = tls::Incoming::new(listener, tls_config)?;
    let (shutdown_tx, shutdown_rx) = watch::channel(false);
    // Connects in the background: the server starts whether NATS is up or not.
    let relay = match &config.nats {
        Some(url) => Some(relay::Relay::start(url, shutdown_rx.clone()).await?),
        None => None,
    };
    let on_merged: OnMerged = Arc::new(|db, id| Box::pin(results::after_merge(db, id)));
    let (writer, writer_task) = IngestWriter::start(db.clone(), Some(on_merged));
    let state_writer = writer.clone();
    let database = config.database.clone();
    let (conn_tx, mut conn_rx) = mpsc::channel::<()>(1);
    let state = AppState {
        db: db.clone(),
        writer: writer.clone(),
        live: Arc::new(live::LiveHub::new(relay)),
        config: Arc::new(config),
        login_limiter: Arc::new(auth::LoginLimiter),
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
        database,
        writer: state_writer,
        shutdown: shutdown_tx,
        join,
    })
}
