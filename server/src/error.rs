//! One error type for every HTTP handler; `?` converts storage errors into it.

use axum::Json as Json_;
use axum::extract::FromRequest;
use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::store::StoreError;

/// Errors a handler can return; each maps to one status code and a JSON body
/// `{"error": "..."}` that says what to do.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// 401: not logged in (or the session expired).
    #[error("not logged in or session expired; log in again")]
    Unauthorized,
    /// 401 on the agent endpoints: bad device token.
    #[error("device token missing, unknown or revoked; pair the device again")]
    DeviceUnauthorized,
    /// 401 on login: deliberately the same text whether the user exists or not.
    #[error("invalid user name or password")]
    BadCredentials,
    /// 403: logged in but not allowed (admin-only routes, missing CSRF token).
    #[error("{0}")]
    Forbidden(&'static str),
    /// 404: missing, or belongs to another physician (never revealed which).
    #[error("not found")]
    NotFound,
    /// 400: invalid input.
    #[error("{0}")]
    BadRequest(String),
    /// A request body that is not the JSON the route takes (status 400, 413, 415 or 422
    /// as axum decides; the message says what is wrong).
    #[error("{message}")]
    BadBody {
        /// Status chosen by axum's JSON extractor.
        status: StatusCode,
        /// What was wrong.
        message: String,
    },
    /// 409: conflicts with existing data.
    #[error("{0}")]
    Conflict(String),
    /// 429: too many attempts; retry after the given seconds.
    #[error("too many attempts; try again in {0} s")]
    TooManyRequests(u64),
    /// 500: storage failure (details logged, not sent).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// 500: other internal failure.
    #[error("internal error: {0}")]
    Internal(String),
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let status = match &self {
            Error::Unauthorized | Error::BadCredentials | Error::DeviceUnauthorized => {
                StatusCode::UNAUTHORIZED
            }
            Error::Forbidden(_) => StatusCode::FORBIDDEN,
            Error::NotFound => StatusCode::NOT_FOUND,
            Error::BadRequest(_) => StatusCode::BAD_REQUEST,
            Error::BadBody { status, .. } => *status,
            Error::Conflict(_) => StatusCode::CONFLICT,
            Error::TooManyRequests(_) => StatusCode::TOO_MANY_REQUESTS,
            Error::Store(StoreError::Conflict(_)) => StatusCode::CONFLICT,
            Error::Store(_) | Error::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let message = if status == StatusCode::INTERNAL_SERVER_ERROR {
            tracing::error!(error = %self, "request failed");
            "internal server error; see the server log".to_owned()
        } else {
            self.to_string()
        };
        let mut resp = (status, Json_(serde_json::json!({ "error": message }))).into_response();
        if let Error::TooManyRequests(s) = self
            && let Ok(v) = HeaderValue::from_str(&s.to_string())
        {
            resp.headers_mut().insert(header::RETRY_AFTER, v);
        }
        resp
    }
}

/// Handler result.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// JSON request body and response, like `axum::Json`, except that a body that does not
/// parse is answered in the API's error format (`{"error": "..."}`) instead of axum's
/// plain-text rejection, so clients can rely on one error shape; and that text holding the
/// NUL character is refused (400) on every route: no field means it, and PostgreSQL cannot
/// store it in text (SQLite can: both backends answer the same).
#[derive(Debug, Clone, Copy, Default)]
pub struct Json<T>(pub T);

impl<T, S> axum::extract::FromRequest<S> for Json<T>
where
    T: serde::de::DeserializeOwned,
    S: Send + Sync,
{
    type Rejection = Error;

    async fn from_request(req: axum::extract::Request, state: &S) -> Result<Self> {
        let value =
            match <Json_<serde_json::Value> as FromRequest<S>>::from_request(req, state).await {
                Ok(Json_(v)) => v,
                Err(rejection) => {
                    return Err(Error::BadBody {
                        status: rejection.status(),
                        message: format!(
                            "{}; send a JSON body as described in docs/api.md",
                            rejection.body_text()
                        ),
                    });
                }
            };
        if holds_nul(&value) {
            return Err(Error::BadRequest(
                "text may not contain the NUL character (\\u0000); remove it and send again"
                    .to_owned(),
            ));
        }
        // What axum's own extractor answers for a body of the wrong shape: 422.
        serde_json::from_value(value)
            .map(Json)
            .map_err(|e| Error::BadBody {
                status: StatusCode::UNPROCESSABLE_ENTITY,
                message: format!(
                    "Failed to deserialize the JSON body into the target type: {e}; send a JSON \
                 body as described in docs/api.md"
                ),
            })
    }
}

/// Whether any string (or object key) in `v` holds U+0000.
fn holds_nul(v: &serde_json::Value) -> bool {
    match v {
        serde_json::Value::String(s) => s.contains('\0'),
        serde_json::Value::Array(items) => items.iter().any(holds_nul),
        serde_json::Value::Object(map) => map.iter().any(|(k, v)| k.contains('\0') || holds_nul(v)),
        _ => false,
    }
}

impl<T: serde::Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        Json_(self.0).into_response()
    }
}
