//! Latent models repository: a model row goes `queued` → `fitting` → `ready`
//! (with its fitted state) or `failed` (with the reason).

use sqlx::sqlite::SqliteRow;
use sqlx::Row;

use super::text_enum;
use crate::api::{Model, ModelStatus};
use crate::store::{Connection, StoreResult, Timestamp};

const SELECT_MODEL: &str = "SELECT id, task_id, kind, latent_dim, status, error, log_likelihood,
        iterations, fit_ms, created_at FROM models";

/// Why unfinished fits are failed when the server starts.
pub const INTERRUPTED: &str = "the server stopped during the fit; create the model again";

fn model_from_row(row: &SqliteRow) -> StoreResult<Model> {
    Ok(Model {
        id: row.try_get("id")?,
        task_id: row.try_get("task_id")?,
        kind: row.try_get("kind")?,
        latent_dim: row.try_get::<i64, _>("latent_dim")? as u32,
        status: text_enum(row, "status", "models.status")?,
        log_likelihood: row.try_get("log_likelihood")?,
        iterations: row.try_get("iterations")?,
        fit_ms: row.try_get("fit_ms")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        latent: None,
        summary: None,
    })
}

/// Inserts a `queued` model of `task_id` and returns its id.
pub async fn insert(
    conn: &mut Connection,
    task_id: i64,
    kind: &str,
    latent_dim: u32,
    settings_json: &str,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = sqlx::query(
        "INSERT INTO models (task_id, kind, latent_dim, settings_json, status, created_at, updated_at)
         VALUES (?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(task_id)
    .bind(kind)
    .bind(i64::from(latent_dim))
    .bind(settings_json)
    .bind(ModelStatus::Queued.as_str())
    .bind(now.to_text())
    .bind(now.to_text())
    .execute(conn)
    .await?
    .last_insert_rowid();
    Ok(id)
}

/// Marks a queued model as fitting.
pub async fn set_fitting(conn: &mut Connection, id: i64, now: Timestamp) -> StoreResult<()> {
    sqlx::query("UPDATE models SET status = ?, updated_at = ? WHERE id = ? AND status = ?")
        .bind(ModelStatus::Fitting.as_str())
        .bind(now.to_text())
        .bind(id)
        .bind(ModelStatus::Queued.as_str())
        .execute(conn)
        .await?;
    Ok(())
}

/// What a finished fit stores.
#[derive(Debug, Clone)]
pub struct FittedModel<'a> {
    /// Final log-likelihood.
    pub log_likelihood: f64,
    /// Optimiser iterations.
    pub iterations: i64,
    /// Fit time in milliseconds.
    pub fit_ms: i64,
    /// The fitted state (JSON).
    pub state_json: &'a str,
}

/// Stores a finished fit and marks the model ready.
pub async fn set_ready(
    conn: &mut Connection,
    id: i64,
    fitted: &FittedModel<'_>,
    now: Timestamp,
) -> StoreResult<()> {
    sqlx::query(
        "UPDATE models SET status = ?, log_likelihood = ?, iterations = ?, fit_ms = ?,
                state_json = ?, error = NULL, updated_at = ?
         WHERE id = ?",
    )
    .bind(ModelStatus::Ready.as_str())
    .bind(fitted.log_likelihood)
    .bind(fitted.iterations)
    .bind(fitted.fit_ms)
    .bind(fitted.state_json)
    .bind(now.to_text())
    .bind(id)
    .execute(conn)
    .await?;
    Ok(())
}

/// Marks a model failed with the reason.
pub async fn set_failed(
    conn: &mut Connection,
    id: i64,
    error: &str,
    now: Timestamp,
) -> StoreResult<()> {
    sqlx::query("UPDATE models SET status = ?, error = ?, updated_at = ? WHERE id = ?")
        .bind(ModelStatus::Failed.as_str())
        .bind(error)
        .bind(now.to_text())
        .bind(id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Fails every model left `queued` or `fitting` (by a server that stopped mid-fit);
/// returns how many.
pub async fn fail_unfinished(conn: &mut Connection, now: Timestamp) -> StoreResult<u64> {
    let done = sqlx::query(
        "UPDATE models SET status = ?, error = ?, updated_at = ? WHERE status IN (?, ?)",
    )
    .bind(ModelStatus::Failed.as_str())
    .bind(INTERRUPTED)
    .bind(now.to_text())
    .bind(ModelStatus::Queued.as_str())
    .bind(ModelStatus::Fitting.as_str())
    .execute(conn)
    .await?;
    Ok(done.rows_affected())
}

/// The fitted state (JSON) of a ready model.
pub async fn state_json(conn: &mut Connection, model_id: i64) -> StoreResult<Option<String>> {
    Ok(
        sqlx::query_scalar("SELECT state_json FROM models WHERE id = ? AND status = ?")
            .bind(model_id)
            .bind(ModelStatus::Ready.as_str())
            .fetch_optional(&mut *conn)
            .await?
            .flatten(),
    )
}

/// The model `model_id` of task `task_id`.
pub async fn get(conn: &mut Connection, task_id: i64, model_id: i64) -> StoreResult<Option<Model>> {
    let row = sqlx::query(&format!("{SELECT_MODEL} WHERE id = ? AND task_id = ?"))
        .bind(model_id)
        .bind(task_id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(model_from_row).transpose()
}

/// Up to `limit` models of a task with ids greater than `after`.
pub async fn list(
    conn: &mut Connection,
    task_id: i64,
    after: i64,
    limit: i64,
) -> StoreResult<Vec<Model>> {
    let rows = sqlx::query(&format!(
        "{SELECT_MODEL} WHERE task_id = ? AND id > ? ORDER BY id LIMIT ?"
    ))
    .bind(task_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(model_from_row).collect()
}
