//! Latent models repository: a model row goes `queued` → `fitting` → `ready`
//! (with its fitted state) or `failed` (with the reason).

use sqlx::{Row, SqliteConnection, SqlitePool};

use super::{StoreResult, Timestamp};
use crate::api::Model;

const SELECT_MODEL: &str = "SELECT id, task_id, kind, latent_dim, status, error, log_likelihood,
        iterations, fit_ms, created_at FROM models";

/// Why unfinished fits are failed when the server starts.
pub const INTERRUPTED: &str = "the server stopped during the fit; create the model again";

fn model_from_row(row: &sqlx::sqlite::SqliteRow) -> Model {
    Model {
        id: row.get("id"),
        task_id: row.get("task_id"),
        kind: row.get("kind"),
        latent_dim: row.get::<i64, _>("latent_dim") as u32,
        status: row.get("status"),
        log_likelihood: row.get("log_likelihood"),
        iterations: row.get("iterations"),
        fit_ms: row.get("fit_ms"),
        error: row.get("error"),
        created_at: row.get("created_at"),
        latent: None,
        summary: None,
    }
}

/// Inserts a `queued` model of `task_id` and returns its id.
pub async fn insert(
    conn: &mut SqliteConnection,
    task_id: i64,
    kind: &str,
    latent_dim: u32,
    settings_json: &str,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = sqlx::query(
        "INSERT INTO models (task_id, kind, latent_dim, settings_json, status, created_at, updated_at)
         VALUES (?, ?, ?, ?, 'queued', ?, ?)",
    )
    .bind(task_id)
    .bind(kind)
    .bind(i64::from(latent_dim))
    .bind(settings_json)
    .bind(now.to_text())
    .bind(now.to_text())
    .execute(conn)
    .await?
    .last_insert_rowid();
    Ok(id)
}

/// Marks a queued model as fitting.
pub async fn set_fitting(conn: &mut SqliteConnection, id: i64, now: Timestamp) -> StoreResult<()> {
    sqlx::query(
        "UPDATE models SET status = 'fitting', updated_at = ? WHERE id = ? AND status = 'queued'",
    )
    .bind(now.to_text())
    .bind(id)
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
    conn: &mut SqliteConnection,
    id: i64,
    fitted: &FittedModel<'_>,
    now: Timestamp,
) -> StoreResult<()> {
    sqlx::query(
        "UPDATE models SET status = 'ready', log_likelihood = ?, iterations = ?, fit_ms = ?,
                state_json = ?, error = NULL, updated_at = ?
         WHERE id = ?",
    )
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
    conn: &mut SqliteConnection,
    id: i64,
    error: &str,
    now: Timestamp,
) -> StoreResult<()> {
    sqlx::query("UPDATE models SET status = 'failed', error = ?, updated_at = ? WHERE id = ?")
        .bind(error)
        .bind(now.to_text())
        .bind(id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Fails every model left `queued` or `fitting` (by a server that stopped mid-fit);
/// returns how many.
pub async fn fail_unfinished(conn: &mut SqliteConnection, now: Timestamp) -> StoreResult<u64> {
    let done = sqlx::query(
        "UPDATE models SET status = 'failed', error = ?, updated_at = ?
         WHERE status IN ('queued', 'fitting')",
    )
    .bind(INTERRUPTED)
    .bind(now.to_text())
    .execute(conn)
    .await?;
    Ok(done.rows_affected())
}

/// The fitted state (JSON) of a ready model.
pub async fn state_json(pool: &SqlitePool, model_id: i64) -> StoreResult<Option<String>> {
    Ok(
        sqlx::query_scalar("SELECT state_json FROM models WHERE id = ? AND status = 'ready'")
            .bind(model_id)
            .fetch_optional(pool)
            .await?
            .flatten(),
    )
}

/// The model `model_id` of task `task_id`.
pub async fn get(pool: &SqlitePool, task_id: i64, model_id: i64) -> StoreResult<Option<Model>> {
    let row = sqlx::query(&format!("{SELECT_MODEL} WHERE id = ? AND task_id = ?"))
        .bind(model_id)
        .bind(task_id)
        .fetch_optional(pool)
        .await?;
    Ok(row.as_ref().map(model_from_row))
}

/// Up to `limit` models of a task with ids greater than `after`.
pub async fn list(
    pool: &SqlitePool,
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
    .fetch_all(pool)
    .await?;
    Ok(rows.iter().map(model_from_row).collect())
}
