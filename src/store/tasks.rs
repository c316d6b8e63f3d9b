//! Tasks repository.

use crate::store::sql::{query, query_scalar, Row};

use crate::api::Task;
use crate::store::{from_json, from_json_opt, Connection, StoreResult, Timestamp};

/// A task ready to insert, its JSON columns already encoded.
#[derive(Debug, Clone)]
pub struct NewTaskRecord {
    /// Task name.
    pub name: String,
    /// Context dimensions as JSON.
    pub context_json: String,
    /// Number of context dimensions C.
    pub context_dim: i64,
    /// Trajectory shape as JSON, if any.
    pub trajectory_json: Option<String>,
    /// `promp`, `dmp` or `raw`.
    pub encoding_kind: &'static str,
    /// The resolved encoding as JSON.
    pub encoding_json: String,
    /// Parameter dimension D.
    pub parameter_dim: i64,
    /// Bounds as JSON, if any.
    pub bounds_json: Option<String>,
    /// Metadata object as JSON.
    pub metadata_json: String,
}

/// Inserts a task and returns its id.
pub async fn insert(
    conn: &mut Connection,
    task: &NewTaskRecord,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO tasks (name, context_json, context_dim, trajectory_json, encoding_kind,
                            encoding_json, parameter_dim, bounds_json, metadata_json, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) RETURNING id",
    )
    .bind(&task.name)
    .bind(&task.context_json)
    .bind(task.context_dim)
    .bind(&task.trajectory_json)
    .bind(task.encoding_kind)
    .bind(&task.encoding_json)
    .bind(task.parameter_dim)
    .bind(&task.bounds_json)
    .bind(&task.metadata_json)
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

const SELECT_TASK: &str = "SELECT t.id, t.name, t.context_json, t.trajectory_json, t.encoding_json,
        t.parameter_dim, t.bounds_json, t.metadata_json, t.created_at,
        (SELECT count(*) FROM demonstrations d WHERE d.task_id = t.id) AS demonstrations,
        (SELECT count(*) FROM models m WHERE m.task_id = t.id) AS models,
        (SELECT count(*) FROM runs r WHERE r.task_id = t.id) AS runs
    FROM tasks t";

fn task_from_row(row: &Row) -> StoreResult<Task> {
    Ok(Task {
        id: row.try_get("id")?,
        name: row.try_get("name")?,
        context: from_json("tasks.context_json", row.try_get("context_json")?)?,
        trajectory: from_json_opt("tasks.trajectory_json", row.try_get("trajectory_json")?)?,
        encoding: from_json("tasks.encoding_json", row.try_get("encoding_json")?)?,
        bounds: from_json_opt("tasks.bounds_json", row.try_get("bounds_json")?)?,
        metadata: from_json("tasks.metadata_json", row.try_get("metadata_json")?)?,
        parameter_dim: row.try_get::<i64, _>("parameter_dim")? as u32,
        demonstrations: row.try_get("demonstrations")?,
        models: row.try_get("models")?,
        runs: row.try_get("runs")?,
        created_at: row.try_get("created_at")?,
    })
}

/// The task with this id, with its counts.
pub async fn get(conn: &mut Connection, id: i64) -> StoreResult<Option<Task>> {
    let row = query(&format!("{SELECT_TASK} WHERE t.id = $1"))
        .bind(id)
        .fetch_optional(&mut *conn)
        .await?;
    row.as_ref().map(task_from_row).transpose()
}

/// Up to `limit` tasks with ids greater than `after`, in id order.
pub async fn list(conn: &mut Connection, after: i64, limit: i64) -> StoreResult<Vec<Task>> {
    let rows = query(&format!(
        "{SELECT_TASK} WHERE t.id > $1 ORDER BY t.id LIMIT $2"
    ))
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(task_from_row).collect()
}
