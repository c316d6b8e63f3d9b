//! The axum layer: one module per resource, each with its own `router()`.
//!
//! Every error a client can see is problem+json: handlers return [`Problem`]s,
//! extractors reject with them, and [`problems_only`] rewrites any other error
//! response (axum's 405, a body-limit 413, ...) into one. [`auth::guard`]
//! authenticates and rate-limits `/v1`; [`limits::timeout`] bounds every request.
//! [`ui`] is the dashboard under `/ui`, with its own sign-in.

pub mod auth;
pub mod error;
pub mod extract;
mod faults;
mod health;
pub mod limits;
pub mod openapi;
mod runs;
mod tasks;
mod trials;
pub mod ui;

use std::panic::AssertUnwindSafe;
use std::time::{Duration, Instant};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::Router;
use futures_util::FutureExt;
use tracing::Instrument;

pub use error::Problem;

use crate::service::metrics::PanicSite;
use crate::service::App;

/// Request body limits in bytes.
#[derive(Debug, Clone, Copy)]
pub struct BodyLimits {
    /// Limit of every route but demonstration uploads.
    pub default: usize,
    /// Limit of `POST /v1/tasks/{task_id}/demonstrations`.
    pub demonstrations: usize,
}

/// The whole HTTP application: the routes (with the fault-injection routes when
/// `fault_injection`) behind `guard` (tokens and rate limit of `/v1`), then
/// `timeout` (if any) over each request, and panics caught as 500s.
pub fn router(
    app: App,
    limits: BodyLimits,
    guard: auth::Guard,
    timeout: Option<Duration>,
    fault_injection: bool,
) -> Router {
    let mut routes = Router::new()
        .merge(health::router())
        .merge(tasks::router(limits.demonstrations))
        .merge(runs::router())
        .merge(trials::router())
        .merge(ui::router(app.clone(), guard.clone()));
    if fault_injection {
        routes = routes.merge(faults::router());
    }
    let mut router = routes
        .fallback(|| async { Problem::for_status(StatusCode::NOT_FOUND) })
        .layer(DefaultBodyLimit::max(limits.default))
        .layer(middleware::from_fn_with_state(guard, auth::guard));
    if let Some(timeout) = timeout {
        router = router.layer(middleware::from_fn_with_state(timeout, limits::timeout));
    }
    router
        .layer(middleware::from_fn_with_state(app.clone(), catch_panics))
        .layer(middleware::from_fn(problems_only))
        .layer(middleware::from_fn_with_state(app.clone(), observe))
        .with_state(app)
}

/// Answers 500 problem+json for a request whose handler panicked, and counts
/// it; the cause is logged, never shown to the client.
async fn catch_panics(State(app): State<App>, request: Request, next: Next) -> Response {
    match AssertUnwindSafe(next.run(request)).catch_unwind().await {
        Ok(response) => response,
        Err(panic) => {
            app.metrics().record_panic(PanicSite::Handler);
            let cause = panic
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a non-text panic payload".into());
            tracing::error!(%cause, "request handler panicked");
            Problem::for_status(StatusCode::INTERNAL_SERVER_ERROR).into_response()
        }
    }
}

/// Turns every error response that is not problem+json yet into one; the
/// dashboard's HTML pages (the login form's 401) keep their own body.
async fn problems_only(request: Request, next: Next) -> Response {
    let response = next.run(request).await;
    let status = response.status();
    let is_problem = response
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| {
            v.as_bytes() == error::PROBLEM_JSON.as_bytes() || v.as_bytes().starts_with(b"text/html")
        });
    if (status.is_client_error() || status.is_server_error()) && !is_problem {
        let mut replaced = Problem::for_status(status).into_response();
        if let Some(allow) = response.headers().get(header::ALLOW) {
            replaced.headers_mut().insert(header::ALLOW, allow.clone());
        }
        replaced
    } else {
        response
    }
}

/// Logs each request in a span and counts it in the metrics by matched route.
async fn observe(State(app): State<App>, request: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = request.method().clone();
    let route = request
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_owned(), |p| p.as_str().to_owned());
    let span = tracing::info_span!("request", %method, route = %route);
    let response = next.run(request).instrument(span.clone()).await;
    let status = response.status().as_u16();
    let elapsed = started.elapsed();
    app.metrics()
        .record_request(method.as_str(), &route, status, elapsed);
    span.in_scope(|| tracing::debug!(status, micros = elapsed.as_micros() as u64, "response"));
    response
}
