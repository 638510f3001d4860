//! Every refusal is a JSON [`app::wire::ApiError`] naming the field at fault.

use app::wire::ApiError;
use axum::body::Bytes;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::StatusCode;
use axum::http::request::Parts;
use axum::response::{IntoResponse, Response};
use scoopnet_cells::RunError;
use scoopnet_cells::runtime::CommandError;
use serde::de::DeserializeOwned;

/// The largest request body the API accepts (a goal grid is about 40 KB of JSON).
pub const MAX_BODY_BYTES: usize = 1 << 20;

/// A refused or failed request.
#[derive(Debug)]
pub struct ApiFailure {
    pub status: StatusCode,
    pub body: ApiError,
}

impl ApiFailure {
    pub fn new(status: StatusCode, field: Option<&str>, error: impl Into<String>) -> Self {
        Self {
            status,
            body: ApiError {
                error: error.into(),
                field: field.map(str::to_owned),
            },
        }
    }

    /// 422: the request parsed but a value is out of range.
    /// The same failure for a field inside `prefix` (`arms[2]` + `model` → `arms[2].model`),
    /// its message saying so.
    pub fn within(mut self, prefix: &str) -> Self {
        self.body.field = Some(match self.body.field.take() {
            Some(field) => format!("{prefix}.{field}"),
            None => prefix.to_owned(),
        });
        self.body.error = format!("{prefix}: {}", self.body.error);
        self
    }

    pub fn invalid(field: &str, error: impl Into<String>) -> Self {
        Self::new(StatusCode::UNPROCESSABLE_ENTITY, Some(field), error)
    }

    pub fn not_found(field: &str, error: impl Into<String>) -> Self {
        Self::new(StatusCode::NOT_FOUND, Some(field), error)
    }

    pub fn conflict(field: &str, error: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, Some(field), error)
    }

    pub fn internal(error: impl Into<String>) -> Self {
        let error = error.into();
        tracing::error!("request failed: {error}");
        Self::new(StatusCode::INTERNAL_SERVER_ERROR, None, error)
    }
}

impl IntoResponse for ApiFailure {
    fn into_response(self) -> Response {
        (self.status, axum::Json(self.body)).into_response()
    }
}

impl From<CommandError> for ApiFailure {
    fn from(error: CommandError) -> Self {
        let message = error.to_string();
        match error {
            CommandError::Transition(_) => Self::conflict("state", message),
            CommandError::Cem(e) => Self::invalid(&format!("cem.{}", e.field), message),
            CommandError::Invalid { field, .. } => Self::invalid(&field, message),
            CommandError::NoGoal => Self::conflict("goal", message),
            CommandError::Stale { .. } => Self::conflict("planned_for", message),
            CommandError::CannotAct(_) => Self::conflict("cell", message),
            CommandError::UnknownModel(_) => Self::invalid("model", message),
            CommandError::Run(e) => e.into(),
            CommandError::Failed(_) => Self::internal(message),
            CommandError::NotRecording(_) => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, Some("recording"), message)
            }
            CommandError::Gone | CommandError::Cancelled | CommandError::Disconnected(_) => {
                Self::new(StatusCode::SERVICE_UNAVAILABLE, Some("cell"), message)
            }
        }
    }
}

impl From<RunError> for ApiFailure {
    fn from(error: RunError) -> Self {
        let message = error.to_string();
        match error {
            RunError::NotFound(_) => Self::not_found("run", message),
            RunError::Refused { .. } => Self::conflict("state", message),
            RunError::Storage { .. } | RunError::ComparisonStorage { .. } => {
                Self::internal(message)
            }
            RunError::NoComparison(_) => Self::not_found("comparison", message),
            RunError::Comparison { .. } => Self::invalid("arms", message),
        }
    }
}

/// A path parameter (`/api/cells/{cell}`). A value that does not parse is a 400 JSON refusal
/// naming `path`, like every other refusal (axum's own is plain text).
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = ApiFailure;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Self::Rejection> {
        axum::extract::Path::<T>::from_request_parts(parts, state)
            .await
            .map(|axum::extract::Path(value)| ApiPath(value))
            .map_err(|rejection| {
                ApiFailure::new(StatusCode::BAD_REQUEST, Some("path"), rejection.body_text())
            })
    }
}

/// A JSON request body. Too large a body is a 413, malformed JSON a 400 naming the path of
/// the offending field (`cem.candidates`, `heights_mm[12]`).
pub struct Body<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for Body<T> {
    type Rejection = ApiFailure;

    async fn from_request(request: Request, state: &S) -> Result<Self, Self::Rejection> {
        let bytes = Bytes::from_request(request, state)
            .await
            .map_err(|rejection| {
                let status = rejection.status();
                let message = if status == StatusCode::PAYLOAD_TOO_LARGE {
                    format!("request body is larger than {MAX_BODY_BYTES} bytes")
                } else {
                    rejection.body_text()
                };
                ApiFailure::new(status, Some("body"), message)
            })?;
        parse_json(&bytes).map(Body)
    }
}

/// Parses JSON, naming the path of the first bad field.
pub fn parse_json<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, ApiFailure> {
    let mut deserializer = serde_json::Deserializer::from_slice(bytes);
    serde_path_to_error::deserialize(&mut deserializer).map_err(|error| {
        let path = error.path().to_string();
        let field = if path == "." { "body".to_owned() } else { path };
        ApiFailure::new(
            StatusCode::BAD_REQUEST,
            Some(&field),
            format!("{field}: {}", error.inner()),
        )
    })
}
