//! `/ui`: the read-only dashboard, server-rendered HTML on the same port.
//!
//! Pages are built by plain functions ([`html`]) from the service's reads; the
//! charts are drawn in the browser by the vendored uPlot and `dashboard.js`,
//! both embedded in the binary (`assets/`). Pages fetch what changes from the
//! JSON routes under `/ui/api/` — UI-only and not part of the public API (not
//! in OpenAPI; they may change with the pages): a run's new tells after a
//! cursor, its leases, the optimiser's telemetry, the greedy policy, a model's
//! fit progress and the latent points of a run's trials.
//!
//! Every route but the login form and the assets needs a viewer
//! ([`session::require_viewer`]); nothing here writes to the database.

mod html;
mod pages;
pub mod session;

use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use serde::Deserialize;

use super::auth::Guard;
use super::extract::{PathIds, QueryParams};
use super::Problem;
use crate::api::{Policy, PolicyQuery, TrialState};
use crate::service::App;

/// What the dashboard's handlers share.
#[derive(Debug, Clone)]
pub struct UiState {
    app: App,
    guard: Guard,
    sessions: Arc<session::Sessions>,
}

/// The dashboard's routes, with the viewer check and the security headers.
pub fn router(app: App, guard: Guard) -> Router<App> {
    let ui = UiState {
        app,
        guard,
        sessions: Arc::default(),
    };
    Router::new()
        .route("/ui", get(pages::tasks))
        .route("/ui/login", get(session::login_form).post(session::login))
        .route("/ui/logout", post(session::logout))
        .route("/ui/assets/{name}", get(asset))
        .route("/ui/tasks/{task_id}", get(pages::task))
        .route("/ui/tasks/{task_id}/models/{model_id}", get(pages::model))
        .route("/ui/runs", get(pages::runs))
        .route("/ui/runs/{run_id}", get(pages::run))
        .route("/ui/runs/{run_id}/trials.csv", get(trials_csv))
        .route("/ui/compare", get(pages::compare))
        .route("/ui/api/runs", get(pages::runs_json))
        .route("/ui/api/runs/{run_id}/live", get(pages::live))
        .route("/ui/api/runs/{run_id}/telemetry", get(telemetry))
        .route("/ui/api/runs/{run_id}/policy", get(policy))
        .route("/ui/api/runs/{run_id}/latent", get(pages::trial_latents))
        .route(
            "/ui/api/tasks/{task_id}/models/{model_id}",
            get(pages::model_json),
        )
        .route_layer(middleware::from_fn_with_state(
            ui.clone(),
            session::require_viewer,
        ))
        .layer(middleware::from_fn(security_headers))
        .with_state(ui)
}

/// An HTML response.
fn page_response(status: StatusCode, body: String) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        body,
    )
        .into_response()
}

/// Headers of every dashboard response: scripts only from this server (the
/// page data is JSON, never inline script), no framing, no sniffing, and no
/// caching of anything but the assets.
async fn security_headers(request: Request, next: Next) -> Response {
    let is_asset = request.uri().path().starts_with("/ui/assets/");
    let mut response = next.run(request).await;
    let headers = response.headers_mut();
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(
            "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
             img-src 'self' data:; frame-ancestors 'none'; form-action 'self'",
        ),
    );
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(header::X_FRAME_OPTIONS, HeaderValue::from_static("DENY"));
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("same-origin"),
    );
    if !headers.contains_key(header::CACHE_CONTROL) {
        headers.insert(
            header::CACHE_CONTROL,
            HeaderValue::from_static(if is_asset { "max-age=3600" } else { "no-store" }),
        );
    }
    response
}

/// The embedded assets: the vendored uPlot (pinned, see `assets/README.md`)
/// and the dashboard's own script and style.
const ASSETS: &[(&str, &str, &str)] = &[
    (
        "uPlot.iife.min.js",
        "text/javascript; charset=utf-8",
        include_str!("assets/uPlot.iife.min.js"),
    ),
    (
        "uPlot.min.css",
        "text/css; charset=utf-8",
        include_str!("assets/uPlot.min.css"),
    ),
    (
        "dashboard.js",
        "text/javascript; charset=utf-8",
        include_str!("assets/dashboard.js"),
    ),
    (
        "dashboard.css",
        "text/css; charset=utf-8",
        include_str!("assets/dashboard.css"),
    ),
];

async fn asset(PathIds(name): PathIds<String>) -> Response {
    match ASSETS.iter().find(|(n, _, _)| *n == name) {
        Some((_, content_type, body)) => {
            ([(header::CONTENT_TYPE, *content_type)], *body).into_response()
        }
        None => Problem::for_status(StatusCode::NOT_FOUND).into_response(),
    }
}

/// `?state=` of the trial table and the CSV: empty or absent for every state.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrialFilter {
    state: Option<String>,
    after: Option<i64>,
}

impl TrialFilter {
    fn state(&self) -> Result<Option<TrialState>, Problem> {
        self.state
            .as_deref()
            .filter(|s| !s.is_empty())
            .map(str::parse::<TrialState>)
            .transpose()
            .map_err(|e| Problem::invalid_field("state", e.to_string()))
    }
}

/// `GET /ui/runs/{run_id}/trials.csv[?state=]`: every trial as CSV.
async fn trials_csv(
    State(ui): State<UiState>,
    PathIds(run_id): PathIds<i64>,
    QueryParams(filter): QueryParams<TrialFilter>,
) -> Result<Response, Problem> {
    let state = filter.state()?;
    let csv = ui.app.trials_csv(run_id, state).await?;
    let name = match state {
        Some(state) => format!("run-{run_id}-trials-{state}.csv"),
        None => format!("run-{run_id}-trials.csv"),
    };
    Ok((
        [
            (header::CONTENT_TYPE, "text/csv; charset=utf-8".to_owned()),
            (
                header::CONTENT_DISPOSITION,
                format!("attachment; filename=\"{name}\""),
            ),
        ],
        csv,
    )
        .into_response())
}

/// `GET /ui/api/runs/{run_id}/telemetry`.
async fn telemetry(
    State(ui): State<UiState>,
    PathIds(run_id): PathIds<i64>,
) -> Result<Json<crate::service::dashboard::TelemetryHistory>, Problem> {
    Ok(Json(ui.app.telemetry_history(run_id).await?))
}

/// `GET /ui/api/runs/{run_id}/policy?context=`: the greedy policy, as
/// `GET /v1/runs/{run_id}/policy` answers it.
async fn policy(
    State(ui): State<UiState>,
    PathIds(run_id): PathIds<i64>,
    QueryParams(query): QueryParams<PolicyQuery>,
) -> Result<Json<Policy>, Problem> {
    Ok(Json(ui.app.policy(run_id, query.context.as_deref()).await?))
}
