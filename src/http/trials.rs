//! The ask/tell loop: ask, tell, fail, heartbeat, and reading trials.

use axum::extract::State;
use axum::routing::{get, post};
use axum::{Json, Router};

use super::extract::{JsonBody, PathIds, QueryParams};
use super::Problem;
use crate::api::{
    AskRequest, FailRequest, Lease, Page, ProblemDetails, TellRequest, Trial, TrialListQuery,
    TrialQuery, TrialState,
};
use crate::service::App;

pub(super) fn router() -> Router<App> {
    Router::new()
        .route("/v1/runs/{run_id}/ask", post(ask))
        .route("/v1/runs/{run_id}/trials", get(list_trials))
        .route("/v1/runs/{run_id}/trials/{trial_id}", get(get_trial))
        .route("/v1/runs/{run_id}/trials/{trial_id}/tell", post(tell))
        .route("/v1/runs/{run_id}/trials/{trial_id}/fail", post(fail))
        .route(
            "/v1/runs/{run_id}/trials/{trial_id}/heartbeat",
            post(heartbeat),
        )
}

/// Lease a new trial for a context.
#[utoipa::path(post, path = "/v1/runs/{run_id}/ask", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id")),
    request_body = AskRequest,
    responses(
        (status = 200, body = Trial),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn ask(
    State(app): State<App>,
    PathIds(run_id): PathIds<i64>,
    JsonBody(request): JsonBody<AskRequest>,
) -> Result<Json<Trial>, Problem> {
    Ok(Json(app.ask(run_id, request).await?))
}

/// Report the reward of a trial (idempotent).
#[utoipa::path(post, path = "/v1/runs/{run_id}/trials/{trial_id}/tell", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id"),
           ("trial_id" = i64, Path, description = "Trial id")),
    request_body = TellRequest,
    responses(
        (status = 200, body = Trial),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn tell(
    State(app): State<App>,
    PathIds((run_id, trial_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<TellRequest>,
) -> Result<Json<Trial>, Problem> {
    Ok(Json(app.tell(run_id, trial_id, request).await?))
}

/// Mark a trial failed; the optimiser skips it.
#[utoipa::path(post, path = "/v1/runs/{run_id}/trials/{trial_id}/fail", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id"),
           ("trial_id" = i64, Path, description = "Trial id")),
    request_body = FailRequest,
    responses(
        (status = 200, body = Trial),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn fail(
    State(app): State<App>,
    PathIds((run_id, trial_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<FailRequest>,
) -> Result<Json<Trial>, Problem> {
    Ok(Json(app.fail(run_id, trial_id, request).await?))
}

/// Extend a trial's lease.
#[utoipa::path(post, path = "/v1/runs/{run_id}/trials/{trial_id}/heartbeat", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id"),
           ("trial_id" = i64, Path, description = "Trial id")),
    responses(
        (status = 200, body = Lease),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn heartbeat(
    State(app): State<App>,
    PathIds((run_id, trial_id)): PathIds<(i64, i64)>,
) -> Result<Json<Lease>, Problem> {
    Ok(Json(app.heartbeat(run_id, trial_id).await?))
}

/// List a run's trials, optionally of one state.
#[utoipa::path(get, path = "/v1/runs/{run_id}/trials", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id"), TrialListQuery),
    responses(
        (status = 200, body = Page<Trial>),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn list_trials(
    State(app): State<App>,
    PathIds(run_id): PathIds<i64>,
    QueryParams(query): QueryParams<TrialListQuery>,
) -> Result<Json<Page<Trial>>, Problem> {
    let state = query
        .state
        .as_deref()
        .map(str::parse::<TrialState>)
        .transpose()
        .map_err(|e| Problem::invalid_field("state", e.to_string()))?;
    Ok(Json(
        app.list_trials(run_id, state, query.limit, query.after)
            .await?,
    ))
}

/// One trial.
#[utoipa::path(get, path = "/v1/runs/{run_id}/trials/{trial_id}", tag = "trials",
    params(("run_id" = i64, Path, description = "Run id"),
           ("trial_id" = i64, Path, description = "Trial id"), TrialQuery),
    responses(
        (status = 200, body = Trial),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn get_trial(
    State(app): State<App>,
    PathIds((run_id, trial_id)): PathIds<(i64, i64)>,
    QueryParams(query): QueryParams<TrialQuery>,
) -> Result<Json<Trial>, Problem> {
    Ok(Json(
        app.trial(run_id, trial_id, query.include_trajectory.unwrap_or(false))
            .await?,
    ))
}
