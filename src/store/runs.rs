//! Runs repository.

use crate::store::sql::{query, query_as, query_scalar, Row};

use super::sql::text_enum;
use crate::api::{RunState, Space, TrialCounts, TrialState};
use crate::store::{from_json, Connection, StoreResult, Timestamp};

/// A run ready to insert.
#[derive(Debug, Clone)]
pub struct NewRunRecord {
    /// Task the run works on.
    pub task_id: i64,
    /// Latent model, for runs in a latent space.
    pub model_id: Option<i64>,
    /// Optimiser kind, e.g. `random`.
    pub optimizer_kind: String,
    /// Resolved optimiser settings as JSON.
    pub settings_json: String,
    /// Search space as JSON.
    pub space_json: String,
    /// Seed of the run.
    pub seed: u64,
    /// Lease length of its trials.
    pub lease_seconds: u32,
}

/// A stored run.
#[derive(Debug, Clone)]
pub struct RunRecord {
    /// Run id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// Optimiser kind.
    pub optimizer_kind: String,
    /// Resolved optimiser settings.
    pub settings: serde_json::Value,
    /// Search space.
    pub space: Space,
    /// Seed.
    pub seed: u64,
    /// Lease length in seconds.
    pub lease_seconds: u32,
    /// Where the run is.
    pub state: RunState,
    /// Current optimiser generation.
    pub generation: i64,
    /// Creation time.
    pub created_at: String,
}

/// Inserts a run and returns its id.
pub async fn insert(conn: &mut Connection, run: &NewRunRecord, now: Timestamp) -> StoreResult<i64> {
    let id = query_scalar::<i64>(
        "INSERT INTO runs (task_id, model_id, optimizer_kind, settings_json, space_json, seed,
                           lease_seconds, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8) RETURNING id",
    )
    .bind(run.task_id)
    .bind(run.model_id)
    .bind(&run.optimizer_kind)
    .bind(&run.settings_json)
    .bind(&run.space_json)
    // Seeds are at most 2^53 (validated), so they fit SQLite's signed INTEGER.
    .bind(run.seed as i64)
    .bind(run.lease_seconds as i64)
    .bind(now.to_text())
    .fetch_one(conn)
    .await?;
    Ok(id)
}

const SELECT_RUN: &str = "SELECT id, task_id, optimizer_kind, settings_json, space_json, seed,
        lease_seconds, state, generation, created_at FROM runs";

fn run_from_row(row: &Row) -> StoreResult<RunRecord> {
    Ok(RunRecord {
        id: row.try_get("id")?,
        task_id: row.try_get("task_id")?,
        optimizer_kind: row.try_get("optimizer_kind")?,
        settings: from_json("runs.settings_json", row.try_get("settings_json")?)?,
        space: from_json("runs.space_json", row.try_get("space_json")?)?,
        seed: row.try_get::<i64, _>("seed")? as u64,
        lease_seconds: row.try_get::<i64, _>("lease_seconds")? as u32,
        state: text_enum(row, "state", "runs.state")?,
        generation: row.try_get("generation")?,
        created_at: row.try_get("created_at")?,
    })
}

/// The run with this id.
pub async fn get(conn: &mut Connection, id: i64) -> StoreResult<Option<RunRecord>> {
    let row = query(&format!("{SELECT_RUN} WHERE id = $1"))
        .bind(id)
        .fetch_optional(conn)
        .await?;
    row.as_ref().map(run_from_row).transpose()
}

/// Up to `limit` runs of a task with ids greater than `after`.
pub async fn list(
    conn: &mut Connection,
    task_id: i64,
    after: i64,
    limit: i64,
) -> StoreResult<Vec<RunRecord>> {
    let rows = query(&format!(
        "{SELECT_RUN} WHERE task_id = $1 AND id > $2 ORDER BY id LIMIT $3"
    ))
    .bind(task_id)
    .bind(after)
    .bind(limit)
    .fetch_all(&mut *conn)
    .await?;
    rows.iter().map(run_from_row).collect()
}

/// Aggregates of a run's trials for its summary.
#[derive(Debug, Clone, Default)]
pub struct RunStats {
    /// Trials per state.
    pub counts: TrialCounts,
    /// Completed trials whose tell was late.
    pub late_tells: i64,
    /// Best reward and the trial that got it.
    pub best: Option<(i64, f64)>,
    /// Mean of `success` over completed trials that carry it.
    pub success_rate: Option<f64>,
}

/// Counts, best reward and success rate of a run's trials.
pub async fn stats(conn: &mut Connection, run_id: i64) -> StoreResult<RunStats> {
    let mut stats = RunStats::default();
    let rows = query("SELECT state, count(*) AS n FROM trials WHERE run_id = $1 GROUP BY state")
        .bind(run_id)
        .fetch_all(&mut *conn)
        .await?;
    for row in rows {
        let n: i64 = row.try_get("n")?;
        let count = match text_enum(&row, "state", "trials.state")? {
            TrialState::Leased => &mut stats.counts.leased,
            TrialState::Completed => &mut stats.counts.completed,
            TrialState::Failed => &mut stats.counts.failed,
            TrialState::Expired => &mut stats.counts.expired,
        };
        *count = n;
    }
    // SQLite: the partial indexes of migration 0007, named: without statistics
    // the planner would scan the `(run_id, state, id)` index and read every row.
    // The cast keeps the mean a double on PostgreSQL (its `avg` of an integer
    // is a numeric).
    let dialect = conn.dialect();
    stats.late_tells = query_scalar(&format!(
        "SELECT count(*) FROM trials {}
         WHERE run_id = $1 AND state = 'completed' AND late = 1",
        dialect.indexed_by("trials_late_by_time")
    ))
    .bind(run_id)
    .fetch_one(&mut *conn)
    .await?;
    let success_sql = format!(
        "SELECT avg(CAST(success AS DOUBLE PRECISION)) FROM trials {}
         WHERE run_id = $1 AND state = 'completed' AND success IS NOT NULL",
        dialect.indexed_by("trials_completed_success")
    );
    stats.success_rate = query_scalar(&success_sql)
        .bind(run_id)
        .fetch_one(&mut *conn)
        .await?;
    stats.best = query_as(
        "SELECT id, reward FROM trials WHERE run_id = $1 AND state = 'completed'
         ORDER BY reward DESC, id LIMIT 1",
    )
    .bind(run_id)
    .fetch_optional(&mut *conn)
    .await?;
    Ok(stats)
}

/// Records a run's generation and state after an optimiser update.
pub async fn set_progress(
    conn: &mut Connection,
    run_id: i64,
    generation: i64,
    state: RunState,
) -> StoreResult<()> {
    query("UPDATE runs SET generation = $1, state = $2 WHERE id = $3")
        .bind(generation)
        .bind(state.as_str())
        .bind(run_id)
        .execute(conn)
        .await?;
    Ok(())
}

/// A run with its trial counts and best reward, as the dashboard lists runs.
#[derive(Debug, Clone)]
pub struct RunOverview {
    /// Run id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// The task's name.
    pub task_name: String,
    /// The latent model it searches, for latent-space runs.
    pub model_id: Option<i64>,
    /// Optimiser kind.
    pub optimizer_kind: String,
    /// Where the run is.
    pub state: RunState,
    /// Current optimiser generation.
    pub generation: i64,
    /// Trials per state.
    pub counts: TrialCounts,
    /// Best reward of its completed trials.
    pub best_reward: Option<f64>,
    /// Creation time.
    pub created_at: String,
}

/// The newest `limit` runs of every task (of `task_id` only, if given), newest
/// first, with their counts and best reward: one query, each count answered
/// from the `(run_id, state, id)` index.
pub async fn overview(
    conn: &mut Connection,
    task_id: Option<i64>,
    limit: i64,
) -> StoreResult<Vec<RunOverview>> {
    let rows = query(
        "SELECT r.id, r.task_id, t.name AS task_name, r.model_id, r.optimizer_kind, r.state, r.generation,
                r.created_at,
                (SELECT count(*) FROM trials WHERE run_id = r.id AND state = 'leased') AS leased,
                (SELECT count(*) FROM trials WHERE run_id = r.id AND state = 'completed')
                    AS completed,
                (SELECT count(*) FROM trials WHERE run_id = r.id AND state = 'failed') AS failed,
                (SELECT count(*) FROM trials WHERE run_id = r.id AND state = 'expired') AS expired,
                (SELECT max(reward) FROM trials WHERE run_id = r.id AND state = 'completed')
                    AS best_reward
         FROM runs r JOIN tasks t ON t.id = r.task_id
         WHERE $1 IS NULL OR r.task_id = $1
         ORDER BY r.id DESC LIMIT $2",
    )
    .bind(task_id)
    .bind(limit)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(RunOverview {
                id: row.try_get("id")?,
                task_id: row.try_get("task_id")?,
                task_name: row.try_get("task_name")?,
                model_id: row.try_get("model_id")?,
                optimizer_kind: row.try_get("optimizer_kind")?,
                state: text_enum(row, "state", "runs.state")?,
                generation: row.try_get("generation")?,
                counts: TrialCounts {
                    leased: row.try_get("leased")?,
                    completed: row.try_get("completed")?,
                    failed: row.try_get("failed")?,
                    expired: row.try_get("expired")?,
                },
                best_reward: row.try_get("best_reward")?,
                created_at: row.try_get("created_at")?,
            })
        })
        .collect()
}
