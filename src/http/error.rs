//! RFC 9457 problem+json: the one error body of the API.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

use crate::api::{FieldError, ProblemDetails};
use crate::service::ServiceError;

/// Media type of every error response.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An error response: status, stable type slug, detail and offending fields.
#[derive(Debug, Clone)]
pub struct Problem {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable slug of the problem type; the `type` member is `/problems/{slug}`.
    pub slug: &'static str,
    /// Human explanation of this occurrence.
    pub detail: String,
    /// Offending fields, for validation errors.
    pub errors: Vec<FieldError>,
}

impl Problem {
    /// A problem without field errors.
    pub fn new(status: StatusCode, slug: &'static str, detail: impl Into<String>) -> Problem {
        Problem {
            status,
            slug,
            detail: detail.into(),
            errors: Vec::new(),
        }
    }

    /// A 422 naming one field.
    pub fn invalid_field(field: impl Into<String>, message: impl Into<String>) -> Problem {
        let message = message.into();
        let field = field.into();
        Problem {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            slug: "validation",
            detail: format!("{field}: {message}"),
            errors: vec![FieldError { field, message }],
        }
    }

    /// The problem for a bare status code (used for errors raised below the handlers).
    pub fn for_status(status: StatusCode) -> Problem {
        let (slug, detail) = match status {
            StatusCode::NOT_FOUND => ("not-found", "no such route"),
            StatusCode::METHOD_NOT_ALLOWED => {
                ("method-not-allowed", "method not allowed on this route")
            }
            StatusCode::PAYLOAD_TOO_LARGE => ("payload-too-large", "request body over the limit"),
            StatusCode::UNSUPPORTED_MEDIA_TYPE => (
                "unsupported-media-type",
                "send the body as application/json",
            ),
            StatusCode::REQUEST_TIMEOUT => ("timeout", "the request took too long"),
            s if s.is_server_error() => ("internal", "internal server error"),
            _ => ("bad-request", "the request could not be processed"),
        };
        Problem::new(status, slug, detail)
    }

    fn body(&self) -> ProblemDetails {
        ProblemDetails {
            problem_type: format!("/problems/{}", self.slug),
            title: self.status.canonical_reason().unwrap_or("Error").to_owned(),
            status: self.status.as_u16(),
            detail: self.detail.clone(),
            errors: self.errors.clone(),
        }
    }
}

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let body = serde_json::to_vec(&self.body()).expect("problem details serialize");
        let mut response = (self.status, body).into_response();
        response
            .headers_mut()
            .insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        response
    }
}

impl From<ServiceError> for Problem {
    fn from(error: ServiceError) -> Problem {
        match error {
            ServiceError::NotFound(detail) => {
                Problem::new(StatusCode::NOT_FOUND, "not-found", detail)
            }
            ServiceError::Validation(errors) => Problem {
                status: StatusCode::UNPROCESSABLE_ENTITY,
                slug: "validation",
                detail: errors
                    .iter()
                    .map(|e| format!("{}: {}", e.field, e.message))
                    .collect::<Vec<_>>()
                    .join("; "),
                errors,
            },
            ServiceError::TooLarge(errors) => Problem {
                status: StatusCode::PAYLOAD_TOO_LARGE,
                slug: "payload-too-large",
                detail: errors
                    .iter()
                    .map(|e| format!("{}: {}", e.field, e.message))
                    .collect::<Vec<_>>()
                    .join("; "),
                errors,
            },
            ServiceError::Conflict(detail) => {
                Problem::new(StatusCode::CONFLICT, "conflict", detail)
            }
            ServiceError::Internal(_) | ServiceError::Store(_) => {
                tracing::error!(%error, "request failed");
                Problem::for_status(StatusCode::INTERNAL_SERVER_ERROR)
            }
        }
    }
}
