//! `/v1/tasks`: tasks, demonstrations, latent models and their perception models.

use axum::extract::{DefaultBodyLimit, State};
use axum::http::StatusCode;
use axum::routing::{get, post};
use axum::{Json, Router};

use super::extract::{JsonBody, PathIds, QueryParams};
use super::Problem;
use crate::api::{
    CreatedIds, DecodeRequest, Decoded, Demonstration, DemonstrationQuery, EncodeRequest, Encoded,
    MapRequest, MappedPoses, Model, NewDemonstrations, NewModel, NewPerception, NewTask, Page,
    PageQuery, Perception, PredictRequest, Prediction, ProblemDetails, Task,
};
use crate::service::App;

pub(super) fn router(demonstration_body_limit: usize) -> Router<App> {
    Router::new()
        .route("/v1/tasks", post(create_task).get(list_tasks))
        .route("/v1/tasks/{task_id}", get(get_task))
        .route(
            "/v1/tasks/{task_id}/demonstrations",
            post(add_demonstrations)
                .layer(DefaultBodyLimit::max(demonstration_body_limit))
                .get(list_demonstrations),
        )
        .route(
            "/v1/tasks/{task_id}/models",
            post(create_model).get(list_models),
        )
        .route("/v1/tasks/{task_id}/models/{model_id}", get(get_model))
        .route("/v1/tasks/{task_id}/models/{model_id}/decode", post(decode))
        .route("/v1/tasks/{task_id}/models/{model_id}/encode", post(encode))
        .route("/v1/tasks/{task_id}/models/{model_id}/map", post(map_poses))
        .route(
            "/v1/tasks/{task_id}/models/{model_id}/perception",
            post(create_perception).get(list_perception),
        )
        .route(
            "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}",
            get(get_perception),
        )
        .route(
            "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}/predict",
            post(predict).layer(DefaultBodyLimit::max(demonstration_body_limit)),
        )
}

/// Create a task.
#[utoipa::path(post, path = "/v1/tasks", tag = "tasks", request_body = NewTask,
    responses(
        (status = 201, body = Task),
        (status = 400, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn create_task(
    State(app): State<App>,
    JsonBody(task): JsonBody<NewTask>,
) -> Result<(StatusCode, Json<Task>), Problem> {
    Ok((StatusCode::CREATED, Json(app.create_task(task).await?)))
}

/// List tasks.
#[utoipa::path(get, path = "/v1/tasks", tag = "tasks", params(PageQuery),
    responses(
        (status = 200, body = Page<Task>),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn list_tasks(
    State(app): State<App>,
    QueryParams(query): QueryParams<PageQuery>,
) -> Result<Json<Page<Task>>, Problem> {
    Ok(Json(app.list_tasks(query.limit, query.after).await?))
}

/// A task with its counts of demonstrations, models and runs.
#[utoipa::path(get, path = "/v1/tasks/{task_id}", tag = "tasks",
    params(("task_id" = i64, Path, description = "Task id")),
    responses(
        (status = 200, body = Task),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn get_task(
    State(app): State<App>,
    PathIds(task_id): PathIds<i64>,
) -> Result<Json<Task>, Problem> {
    Ok(Json(app.task(task_id).await?))
}

/// Upload demonstrations (all or nothing); trajectories are encoded on upload.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/demonstrations", tag = "tasks",
    params(("task_id" = i64, Path, description = "Task id")),
    request_body = NewDemonstrations,
    responses(
        (status = 201, body = CreatedIds),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn add_demonstrations(
    State(app): State<App>,
    PathIds(task_id): PathIds<i64>,
    JsonBody(upload): JsonBody<NewDemonstrations>,
) -> Result<(StatusCode, Json<CreatedIds>), Problem> {
    Ok((
        StatusCode::CREATED,
        Json(app.add_demonstrations(task_id, upload).await?),
    ))
}

/// List a task's demonstrations with their encoded weights (and, with
/// `include_images`, their images: at most 20 per page).
#[utoipa::path(get, path = "/v1/tasks/{task_id}/demonstrations", tag = "tasks",
    params(("task_id" = i64, Path, description = "Task id"), DemonstrationQuery),
    responses(
        (status = 200, body = Page<Demonstration>),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn list_demonstrations(
    State(app): State<App>,
    PathIds(task_id): PathIds<i64>,
    QueryParams(query): QueryParams<DemonstrationQuery>,
) -> Result<Json<Page<Demonstration>>, Problem> {
    Ok(Json(
        app.list_demonstrations(
            task_id,
            query.limit,
            query.after,
            query.include_images.unwrap_or(false),
        )
        .await?,
    ))
}

/// Start fitting a latent model in the background (202; poll the model for its status).
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models", tag = "models",
    params(("task_id" = i64, Path, description = "Task id")),
    request_body = NewModel,
    responses(
        (status = 202, body = Model),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn create_model(
    State(app): State<App>,
    PathIds(task_id): PathIds<i64>,
    JsonBody(request): JsonBody<NewModel>,
) -> Result<(StatusCode, Json<Model>), Problem> {
    Ok((
        StatusCode::ACCEPTED,
        Json(app.create_model(task_id, request).await?),
    ))
}

/// List a task's latent models.
#[utoipa::path(get, path = "/v1/tasks/{task_id}/models", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"), PageQuery),
    responses(
        (status = 200, body = Page<Model>),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn list_models(
    State(app): State<App>,
    PathIds(task_id): PathIds<i64>,
    QueryParams(query): QueryParams<PageQuery>,
) -> Result<Json<Page<Model>>, Problem> {
    Ok(Json(
        app.list_models(task_id, query.limit, query.after).await?,
    ))
}

/// A latent model and its fitting status.
#[utoipa::path(get, path = "/v1/tasks/{task_id}/models/{model_id}", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Model id")),
    responses(
        (status = 200, body = Model),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn get_model(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
) -> Result<Json<Model>, Problem> {
    Ok(Json(app.model(task_id, model_id).await?))
}

/// Decode a latent point at a context into weights and a trajectory.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models/{model_id}/decode", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Model id")),
    request_body = DecodeRequest,
    responses(
        (status = 200, body = Decoded),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn decode(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<DecodeRequest>,
) -> Result<Json<Decoded>, Problem> {
    Ok(Json(app.decode(task_id, model_id, request).await?))
}

/// Encode a trajectory (or weights) at a context to a latent point of the model;
/// 409 unless the model is `ready` and its kind can encode.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models/{model_id}/encode", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Model id")),
    request_body = EncodeRequest,
    responses(
        (status = 200, body = Encoded),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn encode(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<EncodeRequest>,
) -> Result<Json<Encoded>, Problem> {
    Ok(Json(app.encode(task_id, model_id, request).await?))
}

/// Map poses of a `shared-gplvm` model's source task (e.g. a human's joint
/// values, one row per time step) to this task's weights with their predictive
/// variance; 409 unless the model is a ready `shared-gplvm` model.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models/{model_id}/map", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Model id")),
    request_body = MapRequest,
    responses(
        (status = 200, body = MappedPoses),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn map_poses(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<MapRequest>,
) -> Result<Json<MappedPoses>, Problem> {
    Ok(Json(app.map_poses(task_id, model_id, request).await?))
}

/// Start fitting a perception model of a ready latent model in the background
/// (202; poll it for its status): the task's images to the model's latent points.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models/{model_id}/perception", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Latent model id")),
    request_body = NewPerception,
    responses(
        (status = 202, body = Perception),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn create_perception(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
    JsonBody(request): JsonBody<NewPerception>,
) -> Result<(StatusCode, Json<Perception>), Problem> {
    Ok((
        StatusCode::ACCEPTED,
        Json(app.create_perception(task_id, model_id, request).await?),
    ))
}

/// List a latent model's perception models.
#[utoipa::path(get, path = "/v1/tasks/{task_id}/models/{model_id}/perception", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Latent model id"), PageQuery),
    responses(
        (status = 200, body = Page<Perception>),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn list_perception(
    State(app): State<App>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
    QueryParams(query): QueryParams<PageQuery>,
) -> Result<Json<Page<Perception>>, Problem> {
    Ok(Json(
        app.list_perception(task_id, model_id, query.limit, query.after)
            .await?,
    ))
}

/// A perception model: its status, progress and, once ready, its errors.
#[utoipa::path(get, path = "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Latent model id"),
           ("perception_id" = i64, Path, description = "Perception model id")),
    responses(
        (status = 200, body = Perception),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn get_perception(
    State(app): State<App>,
    PathIds((task_id, model_id, id)): PathIds<(i64, i64, i64)>,
) -> Result<Json<Perception>, Problem> {
    Ok(Json(app.perception(task_id, model_id, id).await?))
}

/// Predict the library weights of an image, with the decoded weights,
/// trajectory and a confidence; 409 unless the perception model is `ready`.
#[utoipa::path(post, path = "/v1/tasks/{task_id}/models/{model_id}/perception/{perception_id}/predict", tag = "models",
    params(("task_id" = i64, Path, description = "Task id"),
           ("model_id" = i64, Path, description = "Latent model id"),
           ("perception_id" = i64, Path, description = "Perception model id")),
    request_body = PredictRequest,
    responses(
        (status = 200, body = Prediction),
        (status = 404, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 409, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 413, body = ProblemDetails, content_type = "application/problem+json"),
        (status = 422, body = ProblemDetails, content_type = "application/problem+json")))]
pub async fn predict(
    State(app): State<App>,
    PathIds((task_id, model_id, id)): PathIds<(i64, i64, i64)>,
    JsonBody(request): JsonBody<PredictRequest>,
) -> Result<Json<Prediction>, Problem> {
    Ok(Json(app.predict(task_id, model_id, id, request).await?))
}
