//! Trials repository and the trial event log.
//!
//! Every state transition goes through [`transition`] or [`insert_leased`], which
//! write the trial row and exactly one `trial_events` row in the caller's transaction.
//! States are written from [`TrialState`]; filters spell them as SQL literals
//! (`state = 'completed'`), because SQLite uses a partial index only for a query
//! whose WHERE clause names the index's literal.

use std::borrow::Cow;

use crate::store::sql::{query, query_scalar, Row};

use super::sql::{text_enum, Dialect};
use crate::api::{Trial, TrialState};
use crate::store::{
    from_json, from_json_opt, to_json, Connection, StoreError, StoreResult, Timestamp,
};

/// A freshly asked trial.
#[derive(Debug, Clone)]
pub struct NewTrialRecord {
    /// Run id.
    pub run_id: i64,
    /// 1-based ask number within the run.
    pub number: i64,
    /// Context asked for.
    pub context: Vec<f64>,
    /// Latent point, for latent-space runs.
    pub latent: Option<Vec<f64>>,
    /// Parameters to execute.
    pub weights: Vec<f64>,
    /// Optimiser generation.
    pub generation: i64,
    /// Asking worker.
    pub worker: Option<String>,
    /// End of the lease.
    pub lease_expires_at: Timestamp,
}

/// The columns [`trial_from_row`] reads.
macro_rules! trial_columns {
    () => {
        "id, run_id, number, state, context_json, latent_json,
        weights_json, generation, worker, lease_expires_at, reward, success, late,
        metadata_json, fail_reason, created_at, completed_at"
    };
}
const SELECT_TRIAL_COLUMNS: &str = concat!("SELECT ", trial_columns!());
const SELECT_TRIAL: &str = concat!("SELECT ", trial_columns!(), " FROM trials");

fn trial_from_row(row: &Row) -> StoreResult<Trial> {
    Ok(Trial {
        id: row.try_get("id")?,
        run_id: row.try_get("run_id")?,
        number: row.try_get("number")?,
        state: text_enum(row, "state", "trials.state")?,
        context: from_json("trials.context_json", row.try_get("context_json")?)?,
        latent: from_json_opt("trials.latent_json", row.try_get("latent_json")?)?,
        weights: from_json("trials.weights_json", row.try_get("weights_json")?)?,
        trajectory: None,
        generation: row.try_get("generation")?,
        worker: row.try_get("worker")?,
        lease_expires_at: row.try_get("lease_expires_at")?,
        reward: row.try_get("reward")?,
        success: row.try_get::<Option<i64>, _>("success")?.map(|s| s == 1),
        metadata: from_json_opt("trials.metadata_json", row.try_get("metadata_json")?)?,
        late: row.try_get::<i64, _>("late")? == 1,
        fail_reason: row.try_get("fail_reason")?,
        created_at: row.try_get("created_at")?,
        completed_at: row.try_get("completed_at")?,
    })
}

/// Where a run's next ask starts, read in one statement.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AskPosition {
    /// The next ask number (1 for the first trial).
    pub number: i64,
    /// Id of the run's newest optimiser snapshot, if it has one.
    pub snapshot: Option<i64>,
}

/// The next ask number of a run and its newest optimiser snapshot.
pub async fn ask_position(conn: &mut Connection, run_id: i64) -> StoreResult<AskPosition> {
    let row = query(
        // `ORDER BY number DESC LIMIT 1`, not `max(number)`: this form reads one
        // entry of the `(run_id, number)` index (a plan over another index must
        // read and sort every trial of the run, so it never costs less), where
        // PostgreSQL planned the aggregate over `trials_by_run_state` (every
        // trial of the run) while a new database had no statistics.
        "SELECT coalesce((SELECT number FROM trials WHERE run_id = $1
                          ORDER BY number DESC LIMIT 1), 0) + 1 AS number,
                (SELECT id FROM optimizer_states WHERE run_id = $1 ORDER BY id DESC LIMIT 1)
                    AS snapshot",
    )
    .bind(run_id)
    .fetch_one(conn)
    .await?;
    Ok(AskPosition {
        number: row.try_get("number")?,
        snapshot: row.try_get("snapshot")?,
    })
}

/// Inserts a leased trial and its creation event; returns the trial id. On
/// PostgreSQL both rows are written by one statement (one round trip under the
/// write lock); SQLite, which has no writing `WITH`, runs two.
pub async fn insert_leased(
    conn: &mut Connection,
    trial: &NewTrialRecord,
    now: Timestamp,
) -> StoreResult<i64> {
    write_leased(conn, trial, None, now)
        .await?
        .ok_or(StoreError::Database(sqlx::Error::RowNotFound))
}

/// [`insert_leased`] in the same statement as the check that `trial.number` is
/// still the run's next ask number and `snapshot` still its newest optimiser
/// snapshot: `None`, with nothing written, when either moved (a write of
/// another instance, or one rolled back, came between the caller's reading of
/// them and this). Saves the ask the statement that reads its position.
pub async fn insert_leased_at(
    conn: &mut Connection,
    trial: &NewTrialRecord,
    snapshot: i64,
    now: Timestamp,
) -> StoreResult<Option<i64>> {
    write_leased(conn, trial, Some(snapshot), now).await
}

/// [`insert_leased`], or with `snapshot` [`insert_leased_at`].
async fn write_leased(
    conn: &mut Connection,
    trial: &NewTrialRecord,
    snapshot: Option<i64>,
    now: Timestamp,
) -> StoreResult<Option<i64>> {
    const INSERT_TRIAL: &str =
        "INSERT INTO trials (run_id, number, state, context_json, latent_json, weights_json,
                             generation, worker, lease_expires_at, created_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) RETURNING id";
    // The position's reads are [`ask_position`]'s.
    const INSERT_TRIAL_AT: &str =
        "INSERT INTO trials (run_id, number, state, context_json, latent_json, weights_json,
                             generation, worker, lease_expires_at, created_at)
         SELECT $1, $2, $3, $4, $5, $6, $7, $8, $9, $10
         WHERE coalesce((SELECT number FROM trials WHERE run_id = $1
                         ORDER BY number DESC LIMIT 1), 0) = $2 - 1
           AND (SELECT id FROM optimizer_states WHERE run_id = $1 ORDER BY id DESC LIMIT 1) = $11
         RETURNING id";
    let dialect = conn.dialect();
    let insert = match snapshot {
        Some(_) => INSERT_TRIAL_AT,
        None => INSERT_TRIAL,
    };
    let sql = with_event_row(dialect, insert, "NULL, $3, $10, $8, NULL");
    let statement = query_scalar::<i64>(&sql)
        .bind(trial.run_id)
        .bind(trial.number)
        .bind(TrialState::Leased.as_str())
        .bind(to_json(&trial.context))
        .bind(trial.latent.as_ref().map(to_json))
        .bind(to_json(&trial.weights))
        .bind(trial.generation)
        .bind(&trial.worker)
        .bind(trial.lease_expires_at.to_text())
        .bind(now.to_text());
    let statement = match snapshot {
        Some(snapshot) => statement.bind(snapshot),
        None => statement,
    };
    let id = statement.fetch_optional(&mut *conn).await?;
    if let (Some(id), Dialect::Sqlite) = (id, dialect) {
        insert_event(
            conn,
            id,
            None,
            TrialState::Leased,
            now,
            trial.worker.as_deref(),
            None,
        )
        .await?;
    }
    Ok(id)
}

/// A tell of a live lease, written by [`complete_leased`].
#[derive(Debug, Clone)]
pub struct Completion {
    /// The trial as completed.
    pub trial: Trial,
    /// The run's completed trials of the generation the caller named, this one
    /// included (what [`count_completed_in_generation`] reads after the tell);
    /// `None` when it named none.
    pub completed_in_generation: Option<usize>,
}

/// A tell that [`complete_leased`] writes if its trial's lease is live.
#[derive(Debug, Clone, Copy)]
pub struct LeasedTell<'a> {
    /// The run.
    pub run_id: i64,
    /// The trial told.
    pub trial_id: i64,
    /// The run's newest optimiser snapshot as the caller knows it.
    pub snapshot: i64,
    /// The generation whose completed trials are counted, if any.
    pub generation: Option<i64>,
    /// Reward (finite).
    pub reward: f64,
    /// Success flag.
    pub success: Option<bool>,
    /// Metadata object.
    pub metadata: Option<&'a serde_json::Map<String, serde_json::Value>>,
}

/// Completes the trial of `tell` (not late), with its event row, in the same
/// statement as the checks that it is a leased trial of the run, that its
/// lease has not lapsed at `now` and that the tell's snapshot is still the
/// run's newest; `None`, with nothing written, when any check fails (the
/// caller then reads the trial and decides as before). Saves the tell the
/// statement that reads the trial, and an ES tell the count of its
/// generation's tells (returned with it; only when the tell names a
/// generation: the count reads every told trial of it).
pub async fn complete_leased(
    conn: &mut Connection,
    tell: &LeasedTell<'_>,
    now: Timestamp,
) -> StoreResult<Option<Completion>> {
    // A lease lapses when its end is before `now`; the texts are all of
    // `Timestamp::to_text`'s one width, so they compare as the times do.
    // The count leaves this trial out by id and adds it by its generation, so
    // it is the same whether or not the statement sees its own update.
    const UPDATE: &str = "UPDATE trials SET state = 'completed', reward = $1, success = $2,
                metadata_json = $3, late = 0, completed_at = $4
         WHERE id = $5 AND run_id = $6 AND state = 'leased' AND lease_expires_at >= $4
           AND (SELECT id FROM optimizer_states WHERE run_id = $6 ORDER BY id DESC LIMIT 1) = $7";
    const COUNT: &str = "(SELECT count(*) FROM trials WHERE run_id = $6 AND state = 'completed'
                           AND generation = $8 AND id <> $5)
                + CASE WHEN generation = $8 THEN 1 ELSE 0 END AS completed_in_generation";
    // Without a generation: $8 is NULL and unused but for its type.
    const NO_COUNT: &str = "CAST($8 AS BIGINT) AS completed_in_generation";
    let count = if tell.generation.is_some() {
        COUNT
    } else {
        NO_COUNT
    };
    let dialect = conn.dialect();
    let sql = match dialect {
        Dialect::Sqlite => format!("{UPDATE} RETURNING {}, {count}", trial_columns!()),
        Dialect::Postgres => format!(
            "WITH written AS ({UPDATE} RETURNING {}),
             event AS (INSERT INTO trial_events (trial_id, from_state, to_state, at, worker, detail)
                       SELECT id, 'leased', 'completed', $4, NULL, NULL FROM written)
             SELECT *, {count} FROM written",
            trial_columns!()
        ),
    };
    let row = query(&sql)
        .bind(tell.reward)
        .bind(tell.success.map(i64::from))
        .bind(tell.metadata.map(to_json))
        .bind(now.to_text())
        .bind(tell.trial_id)
        .bind(tell.run_id)
        .bind(tell.snapshot)
        .bind(tell.generation)
        .fetch_optional(&mut *conn)
        .await?;
    let Some(row) = row else {
        return Ok(None);
    };
    let trial = trial_from_row(&row)?;
    let completed: Option<i64> = row.try_get("completed_in_generation")?;
    if dialect == Dialect::Sqlite {
        insert_event(
            conn,
            tell.trial_id,
            Some(TrialState::Leased),
            TrialState::Completed,
            now,
            None,
            None,
        )
        .await?;
    }
    Ok(Some(Completion {
        trial,
        completed_in_generation: completed.map(|n| n as usize),
    }))
}

/// `statement`, which writes one trial and ends in `RETURNING id`, as it runs
/// on `dialect`: on PostgreSQL the same statement also appends the trial's
/// event row, whose `from_state, to_state, at, worker, detail` are the SQL
/// expressions `event` (in the statement's parameters), and returns the
/// trial's id; SQLite has no writing `WITH`, so there the caller appends the
/// event with [`insert_event`].
fn with_event_row(dialect: Dialect, statement: &'static str, event: &str) -> Cow<'static, str> {
    match dialect {
        Dialect::Sqlite => Cow::Borrowed(statement),
        Dialect::Postgres => Cow::Owned(format!(
            "WITH written AS ({statement})
             INSERT INTO trial_events (trial_id, from_state, to_state, at, worker, detail)
             SELECT id, {event} FROM written RETURNING trial_id"
        )),
    }
}

/// Appends one row to the event log.
async fn insert_event(
    conn: &mut Connection,
    trial_id: i64,
    from_state: Option<TrialState>,
    to_state: TrialState,
    at: Timestamp,
    worker: Option<&str>,
    detail: Option<&str>,
) -> StoreResult<()> {
    query(
        "INSERT INTO trial_events (trial_id, from_state, to_state, at, worker, detail)
         VALUES ($1, $2, $3, $4, $5, $6)",
    )
    .bind(trial_id)
    .bind(from_state.map(TrialState::as_str))
    .bind(to_state.as_str())
    .bind(at.to_text())
    .bind(worker)
    .bind(detail)
    .execute(conn)
    .await?;
    Ok(())
}

/// The trial `trial_id` of run `run_id`.
pub async fn get(conn: &mut Connection, run_id: i64, trial_id: i64) -> StoreResult<Option<Trial>> {
    // By id alone, the run checked here: with `run_id` in the WHERE clause
    // PostgreSQL may find `trials_by_run_state` as cheap as the primary key
    // while the table has no statistics yet (a new database), and a plan
    // cached then scans every trial of the run on each call.
    let row = query(&format!("{SELECT_TRIAL} WHERE id = $1"))
        .bind(trial_id)
        .fetch_optional(conn)
        .await?;
    let trial = row.as_ref().map(trial_from_row).transpose()?;
    Ok(trial.filter(|trial| trial.run_id == run_id))
}

/// The trial `trial_id` of run `run_id` with the id of the run's newest
/// optimiser snapshot, in one statement (what a tell reads first).
pub async fn get_with_snapshot(
    conn: &mut Connection,
    run_id: i64,
    trial_id: i64,
) -> StoreResult<Option<(Trial, Option<i64>)>> {
    // By id alone, as [`get`].
    let row = query(&format!(
        "{SELECT_TRIAL_COLUMNS},
                (SELECT s.id FROM optimizer_states s WHERE s.run_id = $2 ORDER BY s.id DESC LIMIT 1)
                    AS snapshot
         FROM trials WHERE id = $1"
    ))
    .bind(trial_id)
    .bind(run_id)
    .fetch_optional(conn)
    .await?;
    let Some(row) = row else {
        return Ok(None);
    };
    let trial = trial_from_row(&row)?;
    let snapshot: Option<i64> = row.try_get("snapshot")?;
    Ok((trial.run_id == run_id).then_some((trial, snapshot)))
}

/// Up to `limit` trials of a run with ids greater than `after`, optionally of one state.
pub async fn list(
    conn: &mut Connection,
    run_id: i64,
    state: Option<TrialState>,
    after: i64,
    limit: i64,
) -> StoreResult<Vec<Trial>> {
    // Two statements, not `(?2 IS NULL OR state = ?2)`: with a state the
    // `(run_id, state, id)` index yields the page in id order, without one the
    // primary key does; the combined form sorted every trial of the run.
    let by_state =
        format!("{SELECT_TRIAL} WHERE run_id = $1 AND state = $2 AND id > $3 ORDER BY id LIMIT $4");
    let any_state = format!("{SELECT_TRIAL} WHERE run_id = $1 AND id > $2 ORDER BY id LIMIT $3");
    let query = match state {
        Some(state) => query(&by_state).bind(run_id).bind(state.as_str()),
        None => query(&any_state).bind(run_id),
    };
    let rows = query.bind(after).bind(limit).fetch_all(&mut *conn).await?;
    rows.iter().map(trial_from_row).collect()
}

/// The outcome written by a state transition.
#[derive(Debug, Clone)]
pub enum Outcome<'a> {
    /// A tell: reward, success, metadata, and whether the lease had lapsed.
    Completed {
        /// Reward (finite).
        reward: f64,
        /// Success flag.
        success: Option<bool>,
        /// Metadata object.
        metadata: Option<&'a serde_json::Map<String, serde_json::Value>>,
        /// True when told after the lease lapsed.
        late: bool,
    },
    /// A fail with its reason.
    Failed {
        /// Why the worker gave up.
        reason: &'a str,
    },
}

/// Moves a trial from `from_state` to completed or failed, with its event row:
/// one statement on PostgreSQL, two on SQLite (as [`insert_leased`]).
pub async fn transition(
    conn: &mut Connection,
    trial_id: i64,
    from_state: TrialState,
    outcome: &Outcome<'_>,
    now: Timestamp,
) -> StoreResult<()> {
    const COMPLETE: &str = "UPDATE trials SET state = $1, reward = $2, success = $3,
                metadata_json = $4, late = $5, completed_at = $6 WHERE id = $7 RETURNING id";
    // The event of a completion: $8 its from_state, $9 its detail.
    const COMPLETE_EVENT: &str = "$8, $1, $6, NULL, $9";
    const FAIL: &str = "UPDATE trials SET state = $1, fail_reason = $2, completed_at = $3
                WHERE id = $4 RETURNING id";
    // The event of a fail: $5 its from_state, the reason its detail.
    const FAIL_EVENT: &str = "$5, $1, $3, NULL, $2";
    let (to_state, detail, update, event) = match outcome {
        Outcome::Completed { late, .. } => (
            TrialState::Completed,
            late.then_some("late"),
            COMPLETE,
            COMPLETE_EVENT,
        ),
        Outcome::Failed { reason } => (TrialState::Failed, Some(*reason), FAIL, FAIL_EVENT),
    };
    let dialect = conn.dialect();
    let sql = with_event_row(dialect, update, event);
    let sql = sql.as_ref();
    let statement = match outcome {
        Outcome::Completed {
            reward,
            success,
            metadata,
            late,
        } => {
            let statement = query(sql)
                .bind(to_state.as_str())
                .bind(reward)
                .bind(success.map(i64::from))
                .bind(metadata.map(to_json))
                .bind(i64::from(*late))
                .bind(now.to_text())
                .bind(trial_id);
            match dialect {
                Dialect::Sqlite => statement,
                Dialect::Postgres => statement.bind(from_state.as_str()).bind(detail),
            }
        }
        Outcome::Failed { reason } => {
            let statement = query(sql)
                .bind(to_state.as_str())
                .bind(reason)
                .bind(now.to_text())
                .bind(trial_id);
            match dialect {
                Dialect::Sqlite => statement,
                Dialect::Postgres => statement.bind(from_state.as_str()),
            }
        }
    };
    statement.execute(&mut *conn).await?;
    if dialect == Dialect::Sqlite {
        insert_event(
            conn,
            trial_id,
            Some(from_state),
            to_state,
            now,
            None,
            detail,
        )
        .await?;
    }
    Ok(())
}

/// Extends the lease of a leased trial.
pub async fn extend_lease(
    conn: &mut Connection,
    trial_id: i64,
    until: Timestamp,
) -> StoreResult<()> {
    query("UPDATE trials SET lease_expires_at = $1 WHERE id = $2 AND state = 'leased'")
        .bind(until.to_text())
        .bind(trial_id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Marks every leased trial whose lease ended before `now` as expired; returns how many.
pub async fn expire_lapsed(conn: &mut Connection, now: Timestamp) -> StoreResult<u64> {
    let ids: Vec<i64> = query_scalar(
        "SELECT id FROM trials WHERE state = 'leased' AND lease_expires_at < $1 ORDER BY id",
    )
    .bind(now.to_text())
    .fetch_all(&mut *conn)
    .await?;
    for &id in &ids {
        query("UPDATE trials SET state = $1 WHERE id = $2")
            .bind(TrialState::Expired.as_str())
            .bind(id)
            .execute(&mut *conn)
            .await?;
        insert_event(
            conn,
            id,
            Some(TrialState::Leased),
            TrialState::Expired,
            now,
            None,
            None,
        )
        .await?;
    }
    Ok(ids.len() as u64)
}

/// Completed trials of a run as (id, context, latent, weights, reward), in tell
/// order (completion time, then id), so a surrogate sees them in the order they came.
pub async fn completed_points(
    conn: &mut Connection,
    run_id: i64,
) -> StoreResult<Vec<CompletedPoint>> {
    Ok(completed_points_since(conn, run_id, "").await?.points)
}

/// The completed trials of a run told at or after `since` (a completion time;
/// `""` for all), in tell order, and how many completed trials the run has,
/// read in one statement (one snapshot), from the partial index of completed
/// trials by completion time.
pub async fn completed_points_since(
    conn: &mut Connection,
    run_id: i64,
    since: &str,
) -> StoreResult<CompletedSince> {
    let rows = query(
        "SELECT total.n AS total, t.id, t.context_json, t.latent_json, t.weights_json,
                t.reward, t.completed_at
         FROM (SELECT count(*) AS n FROM trials WHERE run_id = $1 AND state = 'completed')
              AS total
         LEFT JOIN trials AS t
                ON t.run_id = $1 AND t.state = 'completed' AND t.completed_at >= $2
         ORDER BY t.completed_at, t.id",
    )
    .bind(run_id)
    .bind(since)
    .fetch_all(conn)
    .await?;
    let total: i64 = match rows.first() {
        Some(row) => row.try_get("total")?,
        None => 0,
    };
    let mut points = Vec::with_capacity(rows.len());
    for row in &rows {
        // The one row of a run with nothing told since carries only the total.
        let Some(id) = row.try_get::<Option<i64>, _>("id")? else {
            continue;
        };
        points.push(CompletedPoint {
            id,
            context: from_json("trials.context_json", row.try_get("context_json")?)?,
            latent: from_json_opt("trials.latent_json", row.try_get("latent_json")?)?,
            weights: from_json("trials.weights_json", row.try_get("weights_json")?)?,
            reward: row.try_get("reward")?,
            completed_at: row.try_get("completed_at")?,
        });
    }
    Ok(CompletedSince {
        total: total as usize,
        points,
    })
}

/// What [`completed_points_since`] read.
#[derive(Debug, Clone)]
pub struct CompletedSince {
    /// Completed trials of the run, all of them.
    pub total: usize,
    /// Those told at or after the time asked for, in tell order.
    pub points: Vec<CompletedPoint>,
}

/// Trials of a run that are leased and not yet told, as (context, latent, weights)
/// in ask order: the pending points a surrogate must not suggest again.
pub async fn pending_points(conn: &mut Connection, run_id: i64) -> StoreResult<Vec<PendingPoint>> {
    let rows = query(
        "SELECT context_json, latent_json, weights_json FROM trials
         WHERE run_id = $1 AND state = 'leased' ORDER BY id",
    )
    .bind(run_id)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(PendingPoint {
                context: from_json("trials.context_json", row.try_get("context_json")?)?,
                latent: from_json_opt("trials.latent_json", row.try_get("latent_json")?)?,
                weights: from_json("trials.weights_json", row.try_get("weights_json")?)?,
            })
        })
        .collect()
}

/// One leased, untold trial.
#[derive(Debug, Clone)]
pub struct PendingPoint {
    /// Context.
    pub context: Vec<f64>,
    /// Latent point, if any.
    pub latent: Option<Vec<f64>>,
    /// Parameters.
    pub weights: Vec<f64>,
}

/// Number of completed trials of a run.
pub async fn count_completed(conn: &mut Connection, run_id: i64) -> StoreResult<usize> {
    let n: i64 =
        query_scalar("SELECT count(*) FROM trials WHERE run_id = $1 AND state = 'completed'")
            .bind(run_id)
            .fetch_one(conn)
            .await?;
    Ok(n as usize)
}

/// Number of completed trials of a run sampled in `generation`.
pub async fn count_completed_in_generation(
    conn: &mut Connection,
    run_id: i64,
    generation: i64,
) -> StoreResult<usize> {
    let n: i64 = query_scalar(
        "SELECT count(*) FROM trials WHERE run_id = $1 AND state = 'completed' AND generation = $2",
    )
    .bind(run_id)
    .bind(generation)
    .fetch_one(conn)
    .await?;
    Ok(n as usize)
}

/// Which completed trials an optimiser update reads.
#[derive(Debug, Clone, Copy)]
pub enum SampleSelection {
    /// The first `limit` told trials of one generation, in tell order.
    Generation {
        /// The generation.
        generation: i64,
        /// How many.
        limit: usize,
    },
    /// The `limit` most recently told trials of any generation, oldest first.
    Recent {
        /// How many.
        limit: usize,
    },
    /// The `limit` best-rewarded told trials of any generation, best first
    /// (ties: told first).
    Best {
        /// How many.
        limit: usize,
    },
}

/// Completed trials of a run as optimiser samples: (context, searched point,
/// reward, generation) — the searched point is the latent point of latent-space
/// runs, the weights otherwise.
pub async fn samples(
    conn: &mut Connection,
    run_id: i64,
    selection: SampleSelection,
) -> StoreResult<Vec<(Vec<f64>, Vec<f64>, f64, i64)>> {
    let rows = match selection {
        SampleSelection::Generation { generation, limit } => {
            query(
                "SELECT context_json, coalesce(latent_json, weights_json) AS searched_json, reward, generation FROM trials
                 WHERE run_id = $1 AND state = 'completed' AND generation = $2
                 ORDER BY completed_at, id LIMIT $3",
            )
            .bind(run_id)
            .bind(generation)
            .bind(limit as i64)
            .fetch_all(conn)
            .await?
        }
        SampleSelection::Recent { limit } => {
            let mut rows = query(
                "SELECT context_json, coalesce(latent_json, weights_json) AS searched_json, reward, generation FROM trials
                 WHERE run_id = $1 AND state = 'completed'
                 ORDER BY completed_at DESC, id DESC LIMIT $2",
            )
            .bind(run_id)
            .bind(limit as i64)
            .fetch_all(conn)
            .await?;
            rows.reverse();
            rows
        }
        SampleSelection::Best { limit } => {
            query(
                "SELECT context_json, coalesce(latent_json, weights_json) AS searched_json, reward, generation FROM trials
                 WHERE run_id = $1 AND state = 'completed'
                 ORDER BY reward DESC, completed_at, id LIMIT $2",
            )
            .bind(run_id)
            .bind(limit as i64)
            .fetch_all(conn)
            .await?
        }
    };
    rows.iter()
        .map(|row| {
            Ok((
                from_json("trials.context_json", row.try_get("context_json")?)?,
                from_json("trials.latent_json", row.try_get("searched_json")?)?,
                row.try_get("reward")?,
                row.try_get("generation")?,
            ))
        })
        .collect()
}

/// One completed trial, as optimisers and policies see it.
#[derive(Debug, Clone)]
pub struct CompletedPoint {
    /// Trial id.
    pub id: i64,
    /// Context.
    pub context: Vec<f64>,
    /// Latent point, if any.
    pub latent: Option<Vec<f64>>,
    /// Parameters.
    pub weights: Vec<f64>,
    /// Reward.
    pub reward: f64,
    /// Tell time.
    pub completed_at: String,
}

/// One completed trial on a learning curve.
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    /// Trial id.
    pub id: i64,
    /// Ask number.
    pub number: i64,
    /// Reward.
    pub reward: f64,
    /// Success flag of the tell, if it carried one.
    pub success: Option<bool>,
    /// Whether the tell came after the lease lapsed.
    pub late: bool,
    /// Tell time.
    pub completed_at: String,
}

/// Up to `limit` completed trials of a run in tell order (completion time, then
/// id) after the tell `after` (its completion time and id; `None` from the
/// start), read from the partial index of completed trials by completion time.
pub async fn curve(
    conn: &mut Connection,
    run_id: i64,
    after: Option<(&str, i64)>,
    limit: i64,
) -> StoreResult<Vec<CurvePoint>> {
    let (at, id) = after.unwrap_or(("", 0));
    let rows = query(
        "SELECT id, number, reward, success, late, completed_at FROM trials
         WHERE run_id = $1 AND state = 'completed' AND (completed_at, id) > ($2, $3)
         ORDER BY completed_at, id LIMIT $4",
    )
    .bind(run_id)
    .bind(at)
    .bind(id)
    .bind(limit)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(CurvePoint {
                id: row.try_get("id")?,
                number: row.try_get("number")?,
                reward: row.try_get("reward")?,
                success: row.try_get::<Option<i64>, _>("success")?.map(|s| s == 1),
                late: row.try_get::<i64, _>("late")? == 1,
                completed_at: row.try_get("completed_at")?,
            })
        })
        .collect()
}

/// The `limit` most recent late tells of a run, newest first.
pub async fn late_tells(conn: &mut Connection, run_id: i64, limit: i64) -> StoreResult<Vec<Trial>> {
    let rows = query(&format!(
        "{SELECT_TRIAL} {}
         WHERE run_id = $1 AND state = 'completed' AND late = 1
         ORDER BY completed_at DESC, id DESC LIMIT $2",
        conn.dialect().indexed_by("trials_late_by_time")
    ))
    .bind(run_id)
    .bind(limit)
    .fetch_all(conn)
    .await?;
    rows.iter().map(trial_from_row).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::contract::{lease, run_fixture};
    use crate::store::sql::query_as;
    use crate::store::test_support::{fresh_postgres_store, fresh_store};
    use crate::store::{Store, StoreError};

    /// Every event row: (trial, from, to, at, worker, detail).
    type Event = (
        i64,
        Option<String>,
        String,
        String,
        Option<String>,
        Option<String>,
    );

    async fn events(conn: &mut Connection) -> Vec<Event> {
        let rows = query(
            "SELECT trial_id, from_state, to_state, at, worker, detail FROM trial_events ORDER BY id",
        )
        .fetch_all(conn)
        .await
        .unwrap();
        let event = |row: &Row| -> StoreResult<Event> {
            Ok((
                row.try_get("trial_id")?,
                row.try_get("from_state")?,
                row.try_get("to_state")?,
                row.try_get("at")?,
                row.try_get("worker")?,
                row.try_get("detail")?,
            ))
        };
        rows.iter().map(|row| event(row).unwrap()).collect()
    }

    /// Each transition writes its trial row and one event row with the
    /// transition's time, worker and detail (one statement on PostgreSQL, two
    /// on SQLite).
    async fn every_transition_writes_one_event(store: &Store) {
        let run_id = run_fixture(store).await;
        let later = Timestamp::now().plus_seconds(60);
        let a = lease(store, run_id, later).await;
        let b = lease(store, run_id, later).await;
        let c = lease(store, run_id, Timestamp::now().plus_seconds(-1)).await;
        let mut tx = store.begin_write().await.unwrap();
        let told = Outcome::Completed {
            reward: 1.0,
            success: None,
            metadata: None,
            late: true,
        };
        let told_at = Timestamp::now();
        transition(&mut tx, a, TrialState::Leased, &told, told_at)
            .await
            .unwrap();
        let failed = Outcome::Failed { reason: "fault" };
        let failed_at = told_at.plus_seconds(1);
        transition(&mut tx, b, TrialState::Leased, &failed, failed_at)
            .await
            .unwrap();
        let expired_at = told_at.plus_seconds(2);
        assert_eq!(expire_lapsed(&mut tx, expired_at).await.unwrap(), 1);
        tx.commit().await.unwrap();
        let mut conn = store.read().await.unwrap();
        let created = |id| async move {
            let trial = get(&mut store.read().await.unwrap(), run_id, id)
                .await
                .unwrap()
                .unwrap();
            (
                id,
                None,
                "leased".into(),
                trial.created_at,
                Some("w".into()),
                None,
            )
        };
        let text = |s: &str| Some(s.to_owned());
        let ended = |id, to: &str, at: Timestamp, detail: Option<&str>| {
            (
                id,
                text("leased"),
                to.into(),
                at.to_text(),
                None,
                detail.map(str::to_owned),
            )
        };
        assert_eq!(
            events(&mut conn).await,
            vec![
                created(a).await,
                created(b).await,
                created(c).await,
                ended(a, "completed", told_at, Some("late")),
                ended(b, "failed", failed_at, Some("fault")),
                ended(c, "expired", expired_at, None),
            ]
        );
        let trial_a = get(&mut conn, run_id, a).await.unwrap().unwrap();
        assert_eq!((trial_a.reward, trial_a.late), (Some(1.0), true));
        assert!(get(&mut conn, run_id, c)
            .await
            .unwrap()
            .is_some_and(|t| t.state == TrialState::Expired));
    }

    #[tokio::test]
    async fn every_transition_writes_one_event_on_both_backends() {
        let (store, _dir) = fresh_store().await;
        every_transition_writes_one_event(&store).await;
        if let Some((store, _guard)) = fresh_postgres_store().await {
            every_transition_writes_one_event(&store).await;
            store.close().await;
        }
    }

    /// The checked ask and tell write only where their checks hold, each with
    /// one event row, and count the generation's tells with the new one.
    async fn checked_writes_hold_to_their_checks(store: &Store) {
        let run_id = run_fixture(store).await;
        let now = Timestamp::now();
        let later = now.plus_seconds(60);
        let mut tx = store.begin_run_write(run_id).await.unwrap();
        crate::store::optimizer_states::insert(&mut tx, run_id, 0, 1, "{}", now)
            .await
            .unwrap();
        let snapshot = crate::store::optimizer_states::latest_id(&mut tx, run_id)
            .await
            .unwrap()
            .unwrap();
        let record = |number, generation, lease_expires_at| NewTrialRecord {
            run_id,
            number,
            context: vec![],
            latent: None,
            weights: vec![0.5, -0.5],
            generation,
            worker: Some("w".into()),
            lease_expires_at,
        };
        // No trial yet: the next number is 1.
        for (number, expected) in [(2, snapshot), (0, snapshot), (1, snapshot + 1)] {
            let ask = record(number, 0, later);
            let written = insert_leased_at(&mut tx, &ask, expected, now)
                .await
                .unwrap();
            assert_eq!(written, None, "ask {number} on {expected}");
        }
        let mut leased = Vec::new();
        for (number, generation, end) in [(1, 0, later), (2, 1, later), (3, 0, now), (4, 0, now)] {
            let ask = record(number, generation, end);
            let written = insert_leased_at(&mut tx, &ask, snapshot, now)
                .await
                .unwrap();
            leased.push(written.expect("at the expected position"));
        }
        let [first, second, ends_now, lapsed] = leased[..] else {
            unreachable!("four asks")
        };
        let tell = |trial_id, snapshot| LeasedTell {
            run_id,
            trial_id,
            snapshot,
            generation: Some(0),
            reward: -1.0,
            success: Some(true),
            metadata: None,
        };
        let after_the_end = now.plus_seconds(1);
        let refused = [
            (
                LeasedTell {
                    run_id: run_id + 1,
                    ..tell(first, snapshot)
                },
                now,
            ),
            (tell(first, snapshot + 1), now),
            (tell(lapsed, snapshot), after_the_end),
        ];
        for (refused, at) in refused {
            let written = complete_leased(&mut tx, &refused, at).await.unwrap();
            assert!(written.is_none(), "{refused:?} at {at:?}");
        }
        let mut counts = Vec::new();
        let uncounted = LeasedTell {
            generation: None,
            ..tell(ends_now, snapshot)
        };
        for told in [tell(first, snapshot), tell(second, snapshot), uncounted] {
            let trial_id = told.trial_id;
            let done = complete_leased(&mut tx, &told, now)
                .await
                .unwrap()
                .expect("a live lease");
            assert_eq!(
                (
                    done.trial.id,
                    done.trial.state,
                    done.trial.reward,
                    done.trial.late
                ),
                (trial_id, TrialState::Completed, Some(-1.0), false)
            );
            assert_eq!(done.trial.completed_at, Some(now.to_text()));
            counts.push(done.completed_in_generation);
        }
        assert_eq!(
            counts,
            [Some(1), Some(1), None],
            "trials of generation 0 told"
        );
        assert_eq!(
            count_completed_in_generation(&mut tx, run_id, 0)
                .await
                .unwrap(),
            2
        );
        let again = complete_leased(&mut tx, &tell(first, snapshot), now)
            .await
            .unwrap();
        assert!(again.is_none(), "a told trial is told once");
        tx.commit().await.unwrap();

        let events: Vec<(i64, i64)> = query_as(
            "SELECT trial_id, count(*) FROM trial_events GROUP BY trial_id ORDER BY trial_id",
        )
        .fetch_all(&mut store.read().await.unwrap())
        .await
        .unwrap();
        let expected = [(first, 2), (second, 2), (ends_now, 2), (lapsed, 1)];
        assert_eq!(events, expected, "(trial, events)");
        let mut conn = store.read().await.unwrap();
        let lapsed = get(&mut conn, run_id, lapsed).await.unwrap().unwrap();
        assert_eq!(lapsed.state, TrialState::Leased);
    }

    #[tokio::test]
    async fn checked_writes_hold_to_their_checks_on_both_backends() {
        let (store, _dir) = fresh_store().await;
        checked_writes_hold_to_their_checks(&store).await;
        if let Some((store, _guard)) = fresh_postgres_store().await {
            checked_writes_hold_to_their_checks(&store).await;
            store.close().await;
        }
    }

    #[tokio::test]
    async fn a_missing_column_is_an_error_not_a_panic() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        lease(&store, run_id, Timestamp::now().plus_seconds(60)).await;
        let mut conn = store.read().await.unwrap();
        let row = query("SELECT id, run_id, number FROM trials")
            .fetch_one(&mut conn)
            .await
            .unwrap();
        let error = trial_from_row(&row).expect_err("the row lacks most columns");
        assert!(
            matches!(&error, StoreError::Database(sqlx::Error::ColumnNotFound(c)) if c == "state"),
            "{error}"
        );
    }

    #[tokio::test]
    async fn an_unknown_stored_state_is_an_error() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        let id = lease(&store, run_id, Timestamp::now().plus_seconds(60)).await;
        let mut conn = store.read().await.unwrap();
        // The schema's CHECK keeps unknown states out of the table, so the query
        // puts one in the row it reads.
        let row = query(
            "SELECT id, run_id, number, 'done' AS state, context_json, latent_json,
                    weights_json, generation, worker, lease_expires_at, reward, success, late,
                    metadata_json, fail_reason, created_at, completed_at FROM trials WHERE id = $1",
        )
        .bind(id)
        .fetch_one(&mut conn)
        .await
        .unwrap();
        let error = trial_from_row(&row).expect_err("`done` is no trial state");
        assert!(
            matches!(&error, StoreError::UnknownValue { column: "trials.state", value } if value == "done"),
            "{error}"
        );
    }

    #[tokio::test]
    async fn a_completed_trial_needs_a_reward() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        let id = lease(&store, run_id, Timestamp::now().plus_seconds(60)).await;
        let mut tx = store.begin_write().await.unwrap();
        let result = query("UPDATE trials SET state = 'completed' WHERE id = $1")
            .bind(id)
            .execute(&mut tx)
            .await;
        let message = result.expect_err("the schema refuses a completed trial without reward");
        assert!(message.to_string().contains("CHECK"), "{message}");
        let with_reward = query("UPDATE trials SET state = 'completed', reward = 1 WHERE id = $1")
            .bind(id)
            .execute(&mut tx)
            .await;
        assert!(with_reward.is_ok(), "{with_reward:?}");
    }
}
