//! The API handlers (docs/patient-app-api.md, "Endpoints"): each answers the State object
//! or an error in the patient's words.

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use axum::Json;
use axum::extract::ws::{Message, WebSocket, WebSocketUpgrade};
use axum::extract::{FromRequest, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use telearm_exercise::Language;
use tokio::sync::broadcast::error::RecvError;

use super::state::{Activity, App, AppSettings, CalibrationActivity, KnownPlan};
use crate::calibrate::{BoardSource, Notice};

/// An error answer: `{"error":{"code":CODE,"message":TEXT}}`.
#[derive(Debug)]
pub struct ApiError {
    pub status: StatusCode,
    pub code: &'static str,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: String) -> ApiError {
        ApiError {
            status,
            code,
            message,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = serde_json::json!({"error": {"code": self.code, "message": self.message}});
        (self.status, Json(body)).into_response()
    }
}

/// The app's own errors in the patient's words.
fn message(code: &str, lang: Language) -> &'static str {
    use Language::{En, Es};
    match (code, lang) {
        ("bad_request", En) => {
            "The app sent something the agent does not understand. Reload the page."
        }
        ("bad_request", Es) => {
            "La aplicación envió algo que el agente no entiende. Recargue la página."
        }
        ("busy", En) => "Something else is running. Finish or stop it first.",
        ("busy", Es) => "Hay otra cosa en marcha. Termínela o deténgala primero.",
        ("no_board", En) => "The sensor board is not connected. Plug its cable into this computer.",
        ("no_board", Es) => {
            "La placa de los sensores no está conectada. Enchufe su cable a este ordenador."
        }
        ("not_paired", En) => "This computer is not paired with your clinic yet.",
        ("not_paired", Es) => "Este ordenador aún no está vinculado con su clínica.",
        ("no_plan", En) => "Your clinic has not prescribed exercises yet. Ask your physician.",
        ("no_plan", Es) => "Su clínica aún no le ha indicado ejercicios. Pregunte a su médico.",
        ("no_session", En) => "No session is running.",
        ("no_session", Es) => "No hay ninguna sesión en marcha.",
        ("bad_pain", En) => "Choose a number from 0 (no pain) to 10 (worst pain).",
        ("bad_pain", Es) => "Elija un número de 0 (sin dolor) a 10 (el peor dolor).",
        ("not_simulated", En) => "This is not a simulated board.",
        ("not_simulated", Es) => "Esta no es una placa simulada.",
        (_, En) => "Something went wrong in the agent. Close the app and open it again.",
        (_, Es) => "Algo falló en el agente. Cierre la aplicación y vuelva a abrirla.",
    }
}

/// An error of `code` in the app's language.
pub fn error(app: &App, status: StatusCode, code: &'static str) -> ApiError {
    ApiError::new(status, code, message(code, app.language()).to_string())
}

fn internal(app: &App, what: &anyhow::Error) -> ApiError {
    tracing::error!(error = %format!("{what:#}"), "internal error");
    error(app, StatusCode::INTERNAL_SERVER_ERROR, "internal")
}

/// A JSON body, with `bad_request` in the patient's words when it is not one.
pub struct Body<T>(pub T);

impl<T, S> FromRequest<S> for Body<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
    Arc<App>: axum::extract::FromRef<S>,
{
    type Rejection = ApiError;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self, ApiError> {
        let app: Arc<App> = axum::extract::FromRef::from_ref(state);
        match Json::<T>::from_request(req, state).await {
            Ok(Json(v)) => Ok(Body(v)),
            Err(rejection) => {
                tracing::warn!(%rejection, "bad request body");
                Err(error(&app, StatusCode::BAD_REQUEST, "bad_request"))
            }
        }
    }
}

pub type Answer = Result<Json<super::state::State>, ApiError>;

fn state(app: &App) -> Answer {
    Ok(Json(app.state()))
}

pub async fn health() -> Json<serde_json::Value> {
    Json(serde_json::json!({"ok": true}))
}

pub async fn get_state(State(app): State<Arc<App>>) -> Answer {
    state(&app)
}

#[derive(Deserialize)]
pub struct LanguageBody {
    language: String,
}

/// `POST /api/language`: saved in `app.json`; cues and messages use it from now on.
pub async fn set_language(State(app): State<Arc<App>>, Body(body): Body<LanguageBody>) -> Answer {
    let language: Language = body
        .language
        .parse()
        .map_err(|_| error(&app, StatusCode::BAD_REQUEST, "bad_request"))?;
    let pairing = crate::config::Pairing::load(&app.options.dir)
        .ok()
        .flatten();
    AppSettings {
        language,
        language_unsent: pairing.is_some(),
    }
    .save(&app.options.dir)
    .map_err(|e| internal(&app, &e))?;
    app.use_language(language);
    tracing::info!(language = language.code(), "language set");
    // The clinic keeps the patient's language too (the physician sees it, the patient
    // view follows it): told in the background; offline, the next start tells it
    // (`language_unsent`) instead of taking the clinic's older value.
    if let Some(pairing) = pairing {
        let dir = app.options.dir.clone();
        tokio::task::spawn_blocking(move || send_language(&dir, &pairing, language));
    }
    app.changed();
    state(&app)
}

#[derive(Deserialize)]
pub struct PairBody {
    server: String,
    code: String,
}

/// `POST /api/pair`.
pub async fn pair(State(app): State<Arc<App>>, Body(body): Body<PairBody>) -> Answer {
    let busy = app.lock().busy();
    if busy {
        return Err(error(&app, StatusCode::CONFLICT, "busy"));
    }
    let dir = app.options.dir.clone();
    let result = tokio::task::spawn_blocking(move || {
        crate::pair::pair(crate::pair::PairInput {
            server: &body.server,
            code: &body.code,
            device_name: crate::pair::host_name(),
            ca_cert_pem: None,
            dir: &dir,
        })
    })
    .await
    .map_err(|e| internal(&app, &anyhow::anyhow!("pairing task: {e}")))?;
    match result {
        Ok(pairing) => {
            refresh_plan(Arc::clone(&app), pairing);
            app.changed();
            state(&app)
        }
        Err(e) => {
            tracing::info!(code = e.code(), error = %e, "pairing refused");
            let status = match e.code() {
                "wrong_code" | "bad_address" | "bad_request" => StatusCode::BAD_REQUEST,
                "internal" => StatusCode::INTERNAL_SERVER_ERROR,
                _ => StatusCode::BAD_GATEWAY,
            };
            Err(ApiError::new(status, e.code(), e.message(app.language())))
        }
    }
}

/// Tells the clinic the patient's choice of `language`; once it has it, `app.json` says so.
fn send_language(dir: &std::path::Path, pairing: &crate::config::Pairing, language: Language) {
    match super::language::send(pairing, language) {
        Ok(()) => {
            if let Err(e) = AppSettings::language_sent(dir, language) {
                tracing::warn!(error = %format!("{e:#}"), "cannot save the language");
            }
            tracing::info!(language = language.code(), "language sent to the clinic");
        }
        Err(e) => tracing::warn!(
            error = %format!("{e:#}"),
            "language not sent to the clinic; the next start sends it"
        ),
    }
}

/// Fetches the patient's language and the plan from the clinic in the background (kept in `plan.json` for offline
/// sessions by plan.rs) and tells the pages when it is known.
pub fn refresh_plan(app: Arc<App>, pairing: crate::config::Pairing) {
    tokio::task::spawn_blocking(move || {
        // The patient's language as the clinic has it (set by the physician or by the
        // patient last time): it wins over the copy saved here, unless the patient's
        // own choice here has not reached the clinic yet (chosen offline).
        let saved = AppSettings::load(&app.options.dir);
        let fetched = if saved.language_unsent {
            send_language(&app.options.dir, &pairing, saved.language);
            Ok(saved.language)
        } else {
            super::language::fetch(&pairing)
        };
        match fetched {
            Ok(language) if language != app.language() => {
                let settings = AppSettings {
                    language,
                    language_unsent: false,
                };
                if let Err(e) = settings.save(&app.options.dir) {
                    tracing::warn!(error = %format!("{e:#}"), "cannot save the language");
                }
                app.use_language(language);
                tracing::info!(language = language.code(), "language from the clinic");
            }
            Ok(_) => {}
            Err(e) => tracing::warn!(error = %format!("{e:#}"), "language not fetched"),
        }
        let fetched = crate::plan::fetch(&pairing);
        {
            let mut inner = app.lock();
            match fetched {
                Ok(Some(plan)) => {
                    let cache = crate::plan::cache_path(&app.options.dir);
                    match serde_json::to_string_pretty(&plan) {
                        Ok(text) => {
                            if let Err(e) = std::fs::write(&cache, text) {
                                tracing::warn!(error = %e, "cannot keep the plan in {}", cache.display());
                            }
                        }
                        Err(e) => tracing::warn!(error = %e, "plan not serialisable"),
                    }
                    inner.plan = Some(KnownPlan {
                        plan,
                        from_clinic: true,
                    });
                    inner.server_reachable = Some(true);
                }
                Ok(None) => {
                    inner.plan = None;
                    let _ = std::fs::remove_file(crate::plan::cache_path(&app.options.dir));
                    inner.server_reachable = Some(true);
                }
                Err(e) => {
                    tracing::warn!(error = %format!("{e:#}"), "plan not fetched; the kept copy (if any) is used");
                    inner.server_reachable = Some(false);
                }
            }
        }
        app.changed();
    });
}

/// `POST /api/calibration/start`: runs the two-step calibration on a thread of its own;
/// its progress goes out as `state` events.
pub async fn calibration_start(State(app): State<Arc<App>>) -> Answer {
    let source = if app.options.simulate {
        BoardSource::Simulated {
            seed: app.options.seed,
            speed: app.options.calibration_speed,
        }
    } else {
        let port = match &app.options.port {
            Some(p) => Some(p.clone()),
            None => crate::ports::detect_boards(
                std::path::Path::new("/sys/class/tty"),
                std::path::Path::new("/dev"),
            )
            .first()
            .map(|b| b.path.clone()),
        };
        match port {
            Some(p) => BoardSource::Port(p),
            None => return Err(error(&app, StatusCode::CONFLICT, "no_board")),
        }
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let started = {
        let mut inner = app.lock();
        let busy = inner.busy();
        if !busy {
            inner.activity = Some(Activity::Calibration(CalibrationActivity::Starting));
            inner.calibration_cancel = Some(Arc::clone(&cancel));
        }
        !busy
    };
    // (The error's words need the lock: taken again after it is released.)
    if !started {
        return Err(error(&app, StatusCode::CONFLICT, "busy"));
    }
    tracing::info!(?source, "calibration started");
    let runner = Arc::clone(&app);
    let spawned = std::thread::Builder::new()
        .name("calibration".into())
        .spawn(move || run_calibration(&runner, &source, &cancel));
    if let Err(e) = spawned {
        app.lock().activity = None;
        return Err(internal(
            &app,
            &anyhow::anyhow!("cannot start the calibration: {e}"),
        ));
    }
    app.changed();
    state(&app)
}

/// The calibration thread: progress into the activity, the result stored.
fn run_calibration(app: &Arc<App>, source: &BoardSource, cancel: &AtomicBool) {
    let update = |activity: CalibrationActivity| {
        app.lock().activity = Some(Activity::Calibration(activity));
        app.changed();
    };
    let outcome =
        crate::calibrate::run_procedure(source, 600.0, cancel, &mut |notice| match notice {
            Notice::Progress(p) => {
                app.lock().sensors = vec![true; p.sensors.len()];
                update(CalibrationActivity::Running {
                    phase: p.phase,
                    sensors: p.sensors,
                });
            }
            Notice::StartTurning => tracing::info!("calibration: six sides done, turning"),
            Notice::BoardLost(reason) => {
                tracing::warn!(%reason, "calibration: board lost");
                app.lock().sensors.clear();
                app.changed();
            }
        });
    app.lock().calibration_cancel = None;
    match outcome {
        Ok(finished) => match finished.save(&app.options.dir) {
            Ok(path) => {
                tracing::info!(path = %path.display(), lost = finished.lost, "calibration saved");
                app.lock().device_id = Some(finished.device_id);
                update(CalibrationActivity::Done);
            }
            Err(e) => {
                tracing::error!(error = %format!("{e:#}"), "calibration not saved");
                update(CalibrationActivity::Failed(Arc::new(
                    crate::calibrate::CalibrationFailure::Board(format!("{e:#}")),
                )));
            }
        },
        Err(crate::calibrate::CalibrationFailure::Cancelled) => {
            tracing::info!("calibration cancelled");
            app.lock().activity = None;
            app.changed();
        }
        Err(failure) => {
            tracing::warn!(error = %failure, "calibration failed");
            update(CalibrationActivity::Failed(Arc::new(failure)));
        }
    }
}

/// `POST /api/calibration/cancel`: stops a running calibration, or clears a finished or
/// failed one from the screen.
pub async fn calibration_cancel(State(app): State<Arc<App>>) -> Answer {
    {
        let mut inner = app.lock();
        match (&inner.activity, &inner.calibration_cancel) {
            (Some(Activity::Calibration(_)), Some(cancel)) => {
                cancel.store(true, std::sync::atomic::Ordering::Relaxed);
                // The thread clears the activity when it has let go of the board.
            }
            (Some(Activity::Calibration(_)), None) => inner.activity = None,
            _ => {}
        }
    }
    app.changed();
    state(&app)
}

/// `GET /api/events`: the WebSocket of events, the State first.
pub async fn events(State(app): State<Arc<App>>, ws: WebSocketUpgrade) -> Response {
    ws.on_upgrade(move |socket| forward_events(app, socket))
}

async fn forward_events(app: Arc<App>, mut socket: WebSocket) {
    let mut rx = app.events.subscribe();
    let mut stopping = app.stopping.subscribe();
    if socket
        .send(Message::Text(app.state_event().as_ref().into()))
        .await
        .is_err()
    {
        return;
    }
    loop {
        tokio::select! {
            event = rx.recv() => {
                let text = match event {
                    Ok(text) => text,
                    // A slow page missed events: a fresh State catches it up.
                    Err(RecvError::Lagged(n)) => {
                        tracing::debug!(missed = n, "event stream lagged");
                        app.state_event()
                    }
                    Err(RecvError::Closed) => break,
                };
                if socket.send(Message::Text(text.as_ref().into())).await.is_err() {
                    break;
                }
            }
            _ = async { let _ = stopping.wait_for(|s| *s).await; } => {
                let _ = socket.send(Message::Close(None)).await;
                break;
            }
            incoming = socket.recv() => match incoming {
                // The page sends nothing but pings (answered by axum) and the close.
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
        }
    }
}
