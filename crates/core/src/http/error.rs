//! JSON errors: every failure the API reports is
//! `{"error": {"code": "...", "message": "..."}}` ([`ErrorBody`], the
//! document's `ErrorBody` schema) with a 4xx status for anything the client
//! can fix and a 5xx only for faults of the service.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use utoipa::ToSchema;

#[derive(Debug, Clone, PartialEq)]
pub struct ApiError {
    pub status: StatusCode,
    /// Stable, machine-readable: `invalid_json`, `invalid_field`, `not_found`, ...
    pub code: &'static str,
    pub message: String,
}

/// The body of every error response. The response and its schema in
/// `/openapi.json` are both this type, so they cannot disagree.
#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable and machine-readable (`docs/http-api.md` lists them).
    pub code: String,
    /// For a person: what is wrong, naming the field or path.
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
        }
    }

    pub fn bad_request(code: &'static str, message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::BAD_REQUEST, code, message)
    }

    pub fn invalid_field(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, "invalid_field", message)
    }

    pub fn not_found(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::NOT_FOUND, "not_found", message)
    }

    pub fn internal(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::INTERNAL_SERVER_ERROR, "internal", message)
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        if self.status.is_server_error() {
            tracing::error!(code = self.code, message = %self.message, "request failed");
        }
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code.to_string(),
                message: self.message,
            },
        };
        (self.status, Json(body)).into_response()
    }
}

impl From<crate::engine::ServiceError> for ApiError {
    fn from(e: crate::engine::ServiceError) -> Self {
        use crate::engine::ServiceError as E;
        let message = e.to_string();
        match e {
            E::Busy { .. } | E::CameraBusy(_) => {
                ApiError::new(StatusCode::CONFLICT, "busy", message)
            }
            E::NoReference => ApiError::new(StatusCode::CONFLICT, "no_reference", message),
            E::NotFinished { .. } => ApiError::new(StatusCode::CONFLICT, "not_finished", message),
            E::NotResumable { .. } => ApiError::new(StatusCode::CONFLICT, "not_resumable", message),
            E::Incompatible { .. } => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "incompatible_reference",
                message,
            ),
            E::Invalid(_) => ApiError::invalid_field(message),
            // 422, not 507: the request is well formed and the client can
            // change it to one that fits (a smaller ROI, no estimate, the
            // separated input); 507 is about storing a representation.
            E::TooLarge { .. } => ApiError::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "estimate_too_large",
                message,
            ),
            E::NotFound { .. } => ApiError::not_found(message),
            E::Internal(_) => ApiError::internal(message),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::EstimatorInput;
    use crate::engine::ServiceError;
    use crate::image::Rect;

    #[test]
    fn an_estimate_too_large_for_memory_is_a_422_naming_the_need() {
        let e = ServiceError::TooLarge {
            roi: Rect::new(0, 0, 2048, 2048),
            input: EstimatorInput::Total,
            patterns: 128,
            directions: 56,
            channels: 1,
            needed_gib: 40.0,
            limit_gib: 12.8,
            advice: "capture a smaller ROI".into(),
        };
        let api = ApiError::from(e);
        assert_eq!(api.status, StatusCode::UNPROCESSABLE_ENTITY);
        assert_eq!(api.code, "estimate_too_large");
        for part in [
            "the 2048x2048 ROI at (0, 0)",
            "128 patterns of the total input",
            "40.0 GiB",
            "12.8 GiB",
            "capture a smaller ROI",
        ] {
            assert!(
                api.message.contains(part),
                "{part:?} not in {}",
                api.message
            );
        }
    }
}
