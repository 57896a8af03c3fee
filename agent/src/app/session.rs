//! The app's sessions: `POST /api/session/...` drive the live session engine
//! (src/engine/), whose events go out on the app's event stream.
//!
//! One engine at a time. While it runs, the State's `activity`, `board` and `upload` are
//! the engine's snapshots, its `angles`, `say` and `problem` events are forwarded as they
//! are, and its "state changed" becomes a fresh `state` message. When its thread ends the
//! summary stays on screen until `POST /api/summary/close`.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::Deserialize;
use telearm_wire::PainScore;
use tokio::sync::broadcast::error::RecvError;

use super::api::{ApiError, Body, error};
use super::state::{Activity, App};
use crate::engine::{
    BoardSource, Command, Engine, EngineConfig, EngineError, EngineEvent, PlanChoice,
    SimulatedBoardConfig, SimulatedPatient,
};

use super::api::Answer;

#[derive(Deserialize)]
pub struct StartBody {
    #[serde(default)]
    pain_before: Option<i64>,
}

#[derive(Deserialize)]
pub struct FinishBody {
    #[serde(default)]
    pain_after: Option<i64>,
}

fn pain(app: &App, value: Option<i64>) -> Result<Option<PainScore>, ApiError> {
    value
        .map(|v| PainScore::new(v).map_err(|_| error(app, StatusCode::BAD_REQUEST, "bad_pain")))
        .transpose()
}

/// The engine's configuration for a session of this app.
fn engine_config(app: &App, pain_before: Option<PainScore>) -> EngineConfig {
    let o = &app.options;
    let board = if o.simulate {
        BoardSource::Simulated(SimulatedBoardConfig {
            patient: SimulatedPatient::Plan,
            seed: o.seed,
            speed: o.speed,
            rom_scale: 1.0,
            trunk_lean_deg: 0.0,
            frame_log: o.frame_log.clone(),
            steel_table_s: None,
        })
    } else {
        match &o.port {
            Some(p) => BoardSource::Port(p.clone()),
            None => BoardSource::Detect,
        }
    };
    let mut config = EngineConfig::new(o.dir.clone(), board);
    let inner = app.lock();
    config.language = inner.language;
    // The arm of the plan (a plan is for one arm; the engine checks it has sets for it).
    if let Some(side) = inner.plan.as_ref().and_then(|p| p.plan.items.first()) {
        config.side = side.side;
    }
    config.plan = PlanChoice::Prescribed;
    config.pain_before = pain_before;
    config.wait_for_pain_after = true;
    config.local_offset_s = o.local_offset_s;
    config
}

/// `POST /api/session/start`.
pub async fn start(State(app): State<Arc<App>>, Body(body): Body<StartBody>) -> Answer {
    let pain_before = pain(&app, body.pain_before)?;
    let busy = app.lock().busy();
    if busy {
        return Err(error(&app, StatusCode::CONFLICT, "busy"));
    }
    let (paired, has_plan) = {
        let paired = crate::config::Pairing::load(&app.options.dir)
            .ok()
            .flatten()
            .is_some();
        (paired, app.lock().plan.is_some())
    };
    if !has_plan {
        let code = if paired { "no_plan" } else { "not_paired" };
        return Err(error(&app, StatusCode::CONFLICT, code));
    }
    let config = engine_config(&app, pain_before);
    tracing::info!(board = ?config.board, side = config.side.name(), "session starting");
    let started = tokio::task::spawn_blocking(move || Engine::start(config))
        .await
        .map_err(|e| {
            tracing::error!(error = %e, "session start task");
            error(&app, StatusCode::INTERNAL_SERVER_ERROR, "internal")
        })?;
    let engine = match started {
        Ok(engine) => engine,
        Err(e) => {
            tracing::warn!(error = %e, "session not started");
            let (status, code) = match &e {
                EngineError::Port(_) => (StatusCode::CONFLICT, "no_board"),
                EngineError::NoPlan => (StatusCode::CONFLICT, "no_plan"),
                EngineError::Failed(_) => (StatusCode::INTERNAL_SERVER_ERROR, "internal"),
            };
            // The engine's own words say what to do (messages.rs).
            return Err(ApiError::new(status, code, e.to_string()));
        }
    };
    let events = engine.subscribe();
    {
        let mut inner = app.lock();
        inner.engine = Some(engine.handle());
        inner.activity = None;
    }
    tokio::spawn(forward(Arc::clone(&app), events));
    let waiter = Arc::clone(&app);
    tokio::task::spawn_blocking(move || ended(&waiter, engine.wait()));
    app.changed();
    Ok(Json(app.state()))
}

/// The engine's events onto the app's stream, until the engine ends.
async fn forward(app: Arc<App>, mut events: tokio::sync::broadcast::Receiver<EngineEvent>) {
    loop {
        match events.recv().await {
            Ok(EngineEvent::StateChanged) => app.changed(),
            Ok(event) => match serde_json::to_string(&event) {
                Ok(text) => {
                    let _ = app.events.send(Arc::from(text));
                }
                Err(e) => tracing::warn!(error = %e, "event not serialisable"),
            },
            // Behind by more than the engine keeps (a stalled runtime): go on with what
            // comes next; a fresh State says where the session is.
            Err(RecvError::Lagged(n)) => {
                tracing::debug!(missed = n, "engine events lagged");
                app.changed();
            }
            Err(RecvError::Closed) => break,
        }
    }
}

/// The engine's thread ended: its summary stays on screen.
fn ended(app: &App, outcome: Result<crate::engine::SessionOutcome, EngineError>) {
    let summary = {
        let mut inner = app.lock();
        let last = inner.engine.take().and_then(|h| h.activity());
        inner.activity = match (&outcome, last) {
            (Ok(o), _) => serde_json::to_value(&o.summary).ok().map(Activity::Summary),
            (Err(_), Some(crate::engine::Activity::Summary(s))) => {
                serde_json::to_value(&s).ok().map(Activity::Summary)
            }
            (Err(_), _) => None,
        };
        inner.activity.is_some()
    };
    match outcome {
        Ok(o) => tracing::info!(
            session = ?o.session_id,
            samples = o.samples,
            done_sets = o.summary.done_sets,
            uploaded = o.summary.uploaded,
            "session ended"
        ),
        Err(e) => {
            tracing::error!(error = %format!("{e:#}"), "session failed");
            app.send_event(&serde_json::json!({
                "type": "say", "key": "session_failed", "cue": "warning",
                "text": e.to_string(),
            }));
        }
    }
    if !summary {
        tracing::warn!("no summary after the session");
    }
    app.changed();
}

fn command(app: &App, command: Command) -> Answer {
    let handle = app.lock().engine.clone();
    match handle {
        Some(h) => {
            tracing::info!(?command, "session command");
            h.send(command);
            Ok(Json(app.state()))
        }
        None => Err(error(app, StatusCode::CONFLICT, "no_session")),
    }
}

/// `POST /api/session/skip`: "I'm ready" (ends the rest early).
pub async fn skip(State(app): State<Arc<App>>) -> Answer {
    command(&app, Command::SkipRest)
}

/// `POST /api/session/stop`: ends the set and the plan early; the pain after follows.
pub async fn stop(State(app): State<Arc<App>>) -> Answer {
    command(&app, Command::Stop)
}

/// `POST /api/session/finish`: the pain after; the engine queues the end, drains the
/// upload (up to 10 s) and shows the summary (a `state` event).
pub async fn finish(State(app): State<Arc<App>>, Body(body): Body<FinishBody>) -> Answer {
    let pain_after = pain(&app, body.pain_after)?;
    command(&app, Command::Finish { pain_after })
}

#[derive(Deserialize)]
pub struct CableBody {
    plugged: bool,
}

/// `POST /api/simulate/cable` (`--simulate` only): pulls the simulated board's cable or
/// plugs it back in, as a patient would with a real one.
pub async fn simulated_cable(State(app): State<Arc<App>>, Body(body): Body<CableBody>) -> Answer {
    if !app.options.simulate {
        return Err(error(&app, StatusCode::NOT_FOUND, "not_simulated"));
    }
    command(
        &app,
        Command::SimulatedCable {
            plugged: body.plugged,
        },
    )
}

/// `POST /api/summary/close`.
pub async fn close_summary(State(app): State<Arc<App>>) -> Answer {
    {
        let mut inner = app.lock();
        if matches!(inner.activity, Some(Activity::Summary(_))) {
            inner.activity = None;
        }
    }
    app.changed();
    Ok(Json(app.state()))
}
