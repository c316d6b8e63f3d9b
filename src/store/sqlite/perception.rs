//! Perception models repository: a row goes `queued` → `fitting` → `ready`
//! (with its summary and fitted state) or `failed` (with the reason), like a
//! latent model's.

use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use super::fit_status::{self, FitTable};
use super::text_enum;
use crate::api::{ModelStatus, Perception};
use crate::store::{from_json, from_json_opt, Connection, StoreResult, Timestamp};

const SELECT_PERCEPTION: &str = "SELECT id, task_id, model_id, settings_json, seed, status,
        error, fit_ms, summary_json, created_at FROM perception_models";

fn perception_from_row(row: &SqliteRow) -> StoreResult<Perception> {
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
    let id = sqlx::query(
        "INSERT INTO perception_models (task_id, model_id, settings_json, seed, status,
                                        created_at, updated_at)
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(task_id)
    .bind(model_id)
    .bind(settings_json)
    .bind(seed as i64)
    .bind(ModelStatus::Queued.as_str())
    .bind(now.to_text())
    .bind(now.to_text())
    .execute(conn)
    .await?
    .last_insert_rowid();
    Ok(id)
}

/// Marks a queued perception model as fitting.
pub async fn set_fitting(conn: &mut Connection, id: i64, now: Timestamp) -> StoreResult<()> {
    fit_status::set_fitting(conn, FitTable::PerceptionModels, id, now).await
}

/// Stores a finished fit (summary and state, JSON) and marks it ready.
pub async fn set_ready(
    conn: &mut Connection,
    id: i64,
    summary_json: &str,
    state_json: &str,
    fit_ms: i64,
    now: Timestamp,
) -> StoreResult<()> {
    sqlx::query(
        "UPDATE perception_models SET status = ?, summary_json = ?, state_json = ?, fit_ms = ?,
                error = NULL, updated_at = ?
         WHERE id = ?",
    )
    .bind(ModelStatus::Ready.as_str())
    .bind(summary_json)
    .bind(state_json)
    .bind(fit_ms)
    .bind(now.to_text())
    .bind(id)
    .execute(conn)
    .await?;
    Ok(())
}

/// Marks a perception model failed with the reason.
pub async fn set_failed(
    conn: &mut Connection,
    id: i64,
    error: &str,
    now: Timestamp,
) -> StoreResult<()> {
    fit_status::set_failed(conn, FitTable::PerceptionModels, id, error, now).await
}

/// Fails every perception model left `queued` or `fitting` (by a server that stopped
/// mid-fit); returns how many.
pub async fn fail_unfinished(conn: &mut Connection, now: Timestamp) -> StoreResult<u64> {
    fit_status::fail_unfinished(conn, FitTable::PerceptionModels, now).await
}

/// The fitted state (JSON) of a ready perception model.
pub async fn state_json(conn: &mut Connection, id: i64) -> StoreResult<Option<String>> {
    Ok(
        sqlx::query_scalar("SELECT state_json FROM perception_models WHERE id = ? AND status = ?")
            .bind(id)
            .bind(ModelStatus::Ready.as_str())
            .fetch_optional(&mut *conn)
            .await?,
    )
}

/// The perception model `id` of latent model `model_id` of task `task_id`.
pub async fn get(
    conn: &mut Connection,
    task_id: i64,
    model_id: i64,
    id: i64,
) -> StoreResult<Option<Perception>> {
    let row = sqlx::query(&format!(
        "{SELECT_PERCEPTION} WHERE id = ? AND model_id = ? AND task_id = ?"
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
    let rows = sqlx::query(&format!(
        "{SELECT_PERCEPTION} WHERE task_id = ? AND model_id = ? AND id > ? ORDER BY id LIMIT ?"
    ))
    .bind(task_id)
    .bind(model_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(perception_from_row).collect()
}
