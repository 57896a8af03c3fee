//! The exercise catalogue over HTTP: `GET /api/v1/exercises` (public: names and
//! instructions, no patient data), so that the web app shows what agent and server use
//! (telearm-exercise's [`telearm_exercise::CATALOGUE`]).

use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use telearm_exercise::ExerciseId;
use telearm_exercise::catalogue::{CATALOGUE, Kind, Measure, StartPosition, Text};

/// One exercise as served.
#[derive(Debug, Serialize)]
pub struct ExerciseJson {
    /// Id.
    pub id: ExerciseId,
    /// Single joint or functional.
    pub kind: Kind,
    /// Name, en/es.
    pub name: Text,
    /// Instructions, en/es.
    pub instructions: Text,
    /// Start position id.
    pub start_position: StartPosition,
    /// Start position in words, en/es.
    pub start_position_text: Text,
    /// Measured joint angles and directions, primary first.
    pub measures: &'static [Measure],
    /// Default goal, degrees.
    pub default_goal_deg: f64,
    /// Default tolerance, degrees.
    pub default_tolerance_deg: f64,
}

/// The catalogue in order.
pub fn catalogue_json() -> Vec<ExerciseJson> {
    CATALOGUE
        .iter()
        .map(|e| ExerciseJson {
            id: e.id,
            kind: e.kind,
            name: e.name,
            instructions: e.instructions,
            start_position: e.start_position,
            start_position_text: e.start_position.text(),
            measures: e.measures,
            default_goal_deg: e.default_goal_deg,
            default_tolerance_deg: e.default_tolerance_deg,
        })
        .collect()
}

/// `GET /api/v1/exercises`.
pub async fn catalogue() -> Response {
    let mut resp = axum::Json(catalogue_json()).into_response();
    resp.headers_mut().insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("public, max-age=3600"),
    );
    resp
}
