//! Latent models repository: a model row goes `queued` → `fitting` → `ready`
//! (with its fitted state and the state's format version) or `failed` (with the
//! reason), through the fit queue of [`super::fit_status`]. The kind is stored by its name in the core's table of latent kinds.

use crate::store::sql::{query, query_as, query_scalar, Row};

use super::sql::text_enum;
use crate::api::{LatentKind, Model, ModelStatus};
use crate::store::{Connection, StoreError, StoreResult, Timestamp};

const SELECT_MODEL: &str = "SELECT id, task_id, kind, latent_dim, status, error, log_likelihood,
        iterations, fit_ms, created_at FROM models";

/// The kind named in the `kind` column; a name the table does not know is a
/// decoding error.
fn kind_from_row(row: &Row) -> StoreResult<LatentKind> {
    let name: String = row.try_get("kind")?;
    LatentKind::from_name(&name).ok_or_else(|| StoreError::UnknownValue {
        column: "models.kind",
        value: name.clone(),
    })
}

fn model_from_row(row: &Row) -> StoreResult<Model> {
    Ok(Model {
        id: row.try_get("id")?,
        task_id: row.try_get("task_id")?,
        kind: kind_from_row(row)?,
        latent_dim: row.try_get::<i64, _>("latent_dim")? as u32,
        status: text_enum(row, "status", "models.status")?,
        log_likelihood: row.try_get("log_likelihood")?,
        iterations: row.try_get("iterations")?,
        loss: None,
        kl: None,
        fit_ms: row.try_get("fit_ms")?,
        error: row.try_get("error")?,
        created_at: row.try_get("created_at")?,
        latent: None,
        summary: None,
    })
}

/// A model to queue: what any instance needs to run its fit.
#[derive(Debug, Clone)]
pub struct NewModel<'a> {
    /// The model's task.
    pub task_id: i64,
    /// Its latent kind.
    pub kind: LatentKind,
    /// Its latent dimension.
    pub latent_dim: u32,
    /// The kind's checked settings (JSON).
    pub settings_json: &'a str,
    /// The rest of what the fit reads, fixed at queue time (JSON).
    pub fit_json: &'a str,
}

/// Inserts a `queued` model and returns its id.
pub async fn insert(
    conn: &mut Connection,
    model: &NewModel<'_>,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO models (task_id, kind, latent_dim, settings_json, fit_json, status,
                             created_at, updated_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
    )
    .bind(model.task_id)
    .bind(model.kind.name())
    .bind(i64::from(model.latent_dim))
    .bind(model.settings_json)
    .bind(model.fit_json)
    .bind(ModelStatus::Queued.as_str())
    .bind(now.to_text())
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

/// What a claimed model's fit reads: its task, settings (JSON) and the rest
/// of its fit (JSON; `None` for a row stored before fits carried it).
pub async fn fit_input(
    conn: &mut Connection,
    id: i64,
) -> StoreResult<Option<(i64, String, Option<String>)>> {
    query_as("SELECT task_id, settings_json, fit_json FROM models WHERE id = $1")
        .bind(id)
        .fetch_optional(conn)
        .await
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
    /// The version of the state's format.
    pub state_format_version: i64,
}

/// Stores a finished fit and marks the model ready, if `owner` still holds
/// its fit's lease; `false`, with nothing written, when it does not.
pub async fn set_ready(
    conn: &mut Connection,
    id: i64,
    owner: &str,
    fitted: &FittedModel<'_>,
    now: Timestamp,
) -> StoreResult<bool> {
    let done = query(
        "UPDATE models SET status = $1, log_likelihood = $2, iterations = $3, fit_ms = $4,
                state_json = $5, state_format_version = $6, error = NULL, updated_at = $7,
                lease_owner = NULL, lease_expires_at = NULL
         WHERE id = $8 AND status = $9 AND lease_owner = $10",
    )
    .bind(ModelStatus::Ready.as_str())
    .bind(fitted.log_likelihood)
    .bind(fitted.iterations)
    .bind(fitted.fit_ms)
    .bind(fitted.state_json)
    .bind(fitted.state_format_version)
    .bind(now.to_text())
    .bind(id)
    .bind(ModelStatus::Fitting.as_str())
    .bind(owner)
    .execute(conn)
    .await?;
    Ok(done.rows_affected() == 1)
}

/// The format version and fitted state (JSON) of a ready model.
pub async fn state_json(
    conn: &mut Connection,
    model_id: i64,
) -> StoreResult<Option<(i64, String)>> {
    query_as("SELECT state_format_version, state_json FROM models WHERE id = $1 AND status = $2")
        .bind(model_id)
        .bind(ModelStatus::Ready.as_str())
        .fetch_optional(&mut *conn)
        .await
}

/// The model `model_id` of task `task_id`.
pub async fn get(conn: &mut Connection, task_id: i64, model_id: i64) -> StoreResult<Option<Model>> {
    let row = query(&format!("{SELECT_MODEL} WHERE id = $1 AND task_id = $2"))
        .bind(model_id)
        .bind(task_id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(model_from_row).transpose()
}

/// The model `model_id`, of any task.
pub async fn by_id(conn: &mut Connection, model_id: i64) -> StoreResult<Option<Model>> {
    let row = query(&format!("{SELECT_MODEL} WHERE id = $1"))
        .bind(model_id)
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
    let rows = query(&format!(
        "{SELECT_MODEL} WHERE task_id = $1 AND id > $2 ORDER BY id LIMIT $3"
    ))
    .bind(task_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(model_from_row).collect()
}

#[cfg(test)]
mod tests {
    use sqlx::migrate::Migrator;
    use sqlx::sqlite::{SqliteConnectOptions, SqlitePoolOptions};

    use crate::store::sql::{query, query_as};
    use crate::store::{Durability, Location, Store};

    /// Rows written before migration 4 survive it: a ready model's state becomes
    /// format version 1, an unfitted one has none, the run that uses the model
    /// still references it (and references are still enforced), and the kind
    /// column no longer lists the kinds.
    #[tokio::test]
    async fn models_written_before_format_versions_keep_their_rows_as_version_1() {
        let dir = tempfile::tempdir().unwrap();
        let before = dir.path().join("migrations");
        std::fs::create_dir(&before).unwrap();
        for name in [
            "0001_initial.sql",
            "0002_tokens.sql",
            "0003_trial_sample_indexes.sql",
        ] {
            let source = format!("{}/migrations/{name}", env!("CARGO_MANIFEST_DIR"));
            std::fs::copy(source, before.join(name)).unwrap();
        }
        let path = dir.path().join("test.db");
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(
                SqliteConnectOptions::new()
                    .filename(&path)
                    .create_if_missing(true)
                    .foreign_keys(true),
            )
            .await
            .unwrap();
        Migrator::new(before.as_path())
            .await
            .unwrap()
            .run(&pool)
            .await
            .unwrap();
        let mut conn = pool.acquire().await.unwrap();
        let task_id: i64 = sqlx::query_scalar(
            "INSERT INTO tasks (name, context_json, context_dim, encoding_kind, encoding_json,
                                parameter_dim, created_at)
             VALUES ('t', '[]', 0, 'raw', '{\"kind\":\"raw\",\"dim\":3}', 3, 'then') RETURNING id",
        )
        .fetch_one(&mut *conn)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO models (task_id, kind, latent_dim, settings_json, status, state_json,
                                 created_at, updated_at)
             VALUES ($1, 'pca', 2, '{}', 'ready', '{\"fitted\": true}', 'then', 'then'),
                    ($1, 'gplvm', 2, '{}', 'queued', NULL, 'then', 'then')",
        )
        .bind(task_id)
        .execute(&mut *conn)
        .await
        .unwrap();
        sqlx::query(
            "INSERT INTO runs (task_id, model_id, optimizer_kind, settings_json, space_json, seed,
                               lease_seconds, created_at)
             VALUES ($1, 1, 'random', '{}', '{}', 0, 60, 'then')",
        )
        .bind(task_id)
        .execute(&mut *conn)
        .await
        .unwrap();
        drop(conn);
        pool.close().await;

        let store = Store::open(&Location::Sqlite(path), 1, Durability::Full)
            .await
            .unwrap();
        let mut conn = store.read().await.unwrap();
        let versions: Vec<(i64, Option<i64>)> =
            query_as("SELECT id, state_format_version FROM models ORDER BY id")
                .fetch_all(&mut conn)
                .await
                .unwrap();
        assert_eq!(versions, [(1, Some(1)), (2, None)]);
        assert_eq!(
            super::state_json(&mut conn, 1).await.unwrap(),
            Some((1, "{\"fitted\": true}".to_owned()))
        );
        let mut tx = store.begin_write().await.unwrap();
        let dangling: Vec<(String,)> = query_as("SELECT \"table\" FROM pragma_foreign_key_check")
            .fetch_all(&mut tx)
            .await
            .unwrap();
        assert!(dangling.is_empty(), "{dangling:?}");
        let unknown_model = query(
            "INSERT INTO runs (task_id, model_id, optimizer_kind, settings_json, space_json, seed,
                               lease_seconds, created_at)
             VALUES ($1, 99, 'random', '{}', '{}', 0, 60, 'now')",
        )
        .bind(task_id)
        .execute(&mut tx)
        .await;
        assert!(
            unknown_model.is_err(),
            "runs.model_id must still reference models"
        );
        query(
            "INSERT INTO models (task_id, kind, latent_dim, settings_json, status, created_at, updated_at)
             VALUES ($1, 'a-kind-added-later', 1, '{}', 'queued', 'now', 'now')",
        )
        .bind(task_id)
        .execute(&mut tx)
        .await
        .expect("the schema leaves the list of kinds to the code");
    }
}
