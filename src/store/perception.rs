//! Perception models repository: a row goes `queued` → `fitting` → `ready`
//! (with its summary and fitted state) or `failed` (with the reason), through
//! the fit queue of [`super::fit_status`] like a latent model's.

use crate::store::sql::{query, query_scalar, Row};

use super::sql::text_enum;
use crate::api::{ModelStatus, Perception};
use crate::store::{from_json, from_json_opt, Connection, StoreResult, Timestamp};

const SELECT_PERCEPTION: &str = "SELECT id, task_id, model_id, settings_json, seed, status,
        error, fit_ms, summary_json, created_at FROM perception_models";

fn perception_from_row(row: &Row) -> StoreResult<Perception> {
    Ok(Perception {
        id: row.try_get("id")?,
        task_id: row.try_get("task_id")?,
        model_id: row.try_get("model_id")?,
        status: text_enum(row, "status", "perception_models.status")?,
        settings: from_json(
            "perception_models.settings_json",
            row.try_get("settings_json")?,
        )?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        progress: None,
        fit_ms: row.try_get("fit_ms")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        summary: from_json_opt(
            "perception_models.summary_json",
            row.try_get("summary_json")?,
        )?,
    })
}

/// Inserts a `queued` perception model of latent model `model_id` and returns its id.
pub async fn insert(
    conn: &mut Connection,
    task_id: i64,
    model_id: i64,
    settings_json: &str,
    seed: u64,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO perception_models (task_id, model_id, settings_json, seed, status,
                                        created_at, updated_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7) RETURNING id",
    )
    .bind(task_id)
    .bind(model_id)
    .bind(settings_json)
    .bind(seed as i64)
    .bind(ModelStatus::Queued.as_str())
    .bind(now.to_text())
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

/// Stores a finished fit (summary and state, JSON) and marks it ready, if
/// `owner` still holds its fit's lease; `false`, with nothing written, when it
/// does not.
pub async fn set_ready(
    conn: &mut Connection,
    id: i64,
    owner: &str,
    summary_json: &str,
    state_json: &str,
    fit_ms: i64,
    now: Timestamp,
) -> StoreResult<bool> {
    let done = query(
        "UPDATE perception_models SET status = $1, summary_json = $2, state_json = $3, fit_ms = $4,
                error = NULL, updated_at = $5, lease_owner = NULL, lease_expires_at = NULL
         WHERE id = $6 AND status = $7 AND lease_owner = $8",
    )
    .bind(ModelStatus::Ready.as_str())
    .bind(summary_json)
    .bind(state_json)
    .bind(fit_ms)
    .bind(now.to_text())
    .bind(id)
    .bind(ModelStatus::Fitting.as_str())
    .bind(owner)
    .execute(conn)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// The perception model `id`, of any latent model.
pub async fn by_id(conn: &mut Connection, id: i64) -> StoreResult<Option<Perception>> {
    let row = query(&format!("{SELECT_PERCEPTION} WHERE id = $1"))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(perception_from_row).transpose()
}

/// The fitted state (JSON) of a ready perception model.
pub async fn state_json(conn: &mut Connection, id: i64) -> StoreResult<Option<String>> {
    query_scalar("SELECT state_json FROM perception_models WHERE id = $1 AND status = $2")
        .bind(id)
        .bind(ModelStatus::Ready.as_str())
        .fetch_optional(&mut *conn)
        .await
}

/// The perception model `id` of latent model `model_id` of task `task_id`.
pub async fn get(
    conn: &mut Connection,
    task_id: i64,
    model_id: i64,
    id: i64,
) -> StoreResult<Option<Perception>> {
    let row = query(&format!(
        "{SELECT_PERCEPTION} WHERE id = $1 AND model_id = $2 AND task_id = $3"
    ))
    .bind(id)
    .bind(model_id)
    .bind(task_id)
    .fetch_optional(&mut *conn)
    .await?;
    row.as_ref().map(perception_from_row).transpose()
}

/// Up to `limit` perception models of a latent model with ids greater than `after`.
pub async fn list(
    conn: &mut Connection,
    task_id: i64,
    model_id: i64,
    after: i64,
    limit: i64,
) -> StoreResult<Vec<Perception>> {
    let rows = query(&format!(
        "{SELECT_PERCEPTION} WHERE task_id = $1 AND model_id = $2 AND id > $3 ORDER BY id LIMIT $4"
    ))
    .bind(task_id)
    .bind(model_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(perception_from_row).collect()
}
