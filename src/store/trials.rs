//! Trials repository and the trial event log.
//!
//! Every state transition goes through [`transition`] or [`insert_leased`], which
//! write the trial row and exactly one `trial_events` row in the caller's transaction.

use sqlx::{Row, SqliteConnection};

use super::{from_json, from_json_opt, to_json, StoreResult, Timestamp};
use crate::api::Trial;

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

const SELECT_TRIAL: &str = "SELECT id, run_id, number, state, context_json, latent_json,
        weights_json, generation, worker, lease_expires_at, reward, success, late,
        metadata_json, fail_reason, created_at, completed_at FROM trials";

fn trial_from_row(row: &sqlx::sqlite::SqliteRow) -> StoreResult<Trial> {
    Ok(Trial {
        id: row.get("id"),
        run_id: row.get("run_id"),
        number: row.get("number"),
        state: row.get("state"),
        context: from_json("trials.context_json", row.get("context_json"))?,
        latent: from_json_opt("trials.latent_json", row.get("latent_json"))?,
        weights: from_json("trials.weights_json", row.get("weights_json"))?,
        trajectory: None,
        generation: row.get("generation"),
        worker: row.get("worker"),
        lease_expires_at: row.get("lease_expires_at"),
        reward: row.get("reward"),
        success: row.get::<Option<i64>, _>("success").map(|s| s == 1),
        metadata: from_json_opt("trials.metadata_json", row.get("metadata_json"))?,
        late: row.get::<i64, _>("late") == 1,
        fail_reason: row.get("fail_reason"),
        created_at: row.get("created_at"),
        completed_at: row.get("completed_at"),
    })
}

/// The next ask number of a run (1 for the first trial).
pub async fn next_number(conn: &mut SqliteConnection, run_id: i64) -> StoreResult<i64> {
    Ok(
        sqlx::query_scalar("SELECT coalesce(max(number), 0) + 1 FROM trials WHERE run_id = ?")
            .bind(run_id)
            .fetch_one(conn)
            .await?,
    )
}

/// Inserts a leased trial and its creation event; returns the trial id.
pub async fn insert_leased(
    conn: &mut SqliteConnection,
    trial: &NewTrialRecord,
    now: Timestamp,
) -> StoreResult<i64> {
    let id = sqlx::query(
        "INSERT INTO trials (run_id, number, state, context_json, latent_json, weights_json,
                             generation, worker, lease_expires_at, created_at)
         VALUES (?, ?, 'leased', ?, ?, ?, ?, ?, ?, ?)",
    )
    .bind(trial.run_id)
    .bind(trial.number)
    .bind(to_json(&trial.context))
    .bind(trial.latent.as_ref().map(to_json))
    .bind(to_json(&trial.weights))
    .bind(trial.generation)
    .bind(&trial.worker)
    .bind(trial.lease_expires_at.to_text())
    .bind(now.to_text())
    .execute(&mut *conn)
    .await?
    .last_insert_rowid();
    insert_event(conn, id, None, "leased", now, trial.worker.as_deref(), None).await?;
    Ok(id)
}

/// Appends one row to the event log.
async fn insert_event(
    conn: &mut SqliteConnection,
    trial_id: i64,
    from_state: Option<&str>,
    to_state: &str,
    at: Timestamp,
    worker: Option<&str>,
    detail: Option<&str>,
) -> StoreResult<()> {
    sqlx::query(
        "INSERT INTO trial_events (trial_id, from_state, to_state, at, worker, detail)
         VALUES (?, ?, ?, ?, ?, ?)",
    )
    .bind(trial_id)
    .bind(from_state)
    .bind(to_state)
    .bind(at.to_text())
    .bind(worker)
    .bind(detail)
    .execute(conn)
    .await?;
    Ok(())
}

/// The trial `trial_id` of run `run_id`.
pub async fn get<'e, E>(executor: E, run_id: i64, trial_id: i64) -> StoreResult<Option<Trial>>
where
    E: sqlx::Executor<'e, Database = sqlx::Sqlite>,
{
    let row = sqlx::query(&format!("{SELECT_TRIAL} WHERE id = ? AND run_id = ?"))
        .bind(trial_id)
        .bind(run_id)
        .fetch_optional(executor)
        .await?;
    row.as_ref().map(trial_from_row).transpose()
}

/// Up to `limit` trials of a run with ids greater than `after`, optionally of one state.
pub async fn list(
    pool: &sqlx::SqlitePool,
    run_id: i64,
    state: Option<&str>,
    after: i64,
    limit: i64,
) -> StoreResult<Vec<Trial>> {
    let rows = sqlx::query(&format!(
        "{SELECT_TRIAL} WHERE run_id = ?1 AND (?2 IS NULL OR state = ?2) AND id > ?3
         ORDER BY id LIMIT ?4"
    ))
    .bind(run_id)
    .bind(state)
    .bind(after)
    .bind(limit)
    .fetch_all(pool)
    .await?;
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

/// Moves a trial from `from_state` to completed or failed, with its event row.
pub async fn transition(
    conn: &mut SqliteConnection,
    trial_id: i64,
    from_state: &str,
    outcome: &Outcome<'_>,
    now: Timestamp,
) -> StoreResult<()> {
    let to_state = match outcome {
        Outcome::Completed {
            reward,
            success,
            metadata,
            late,
        } => {
            sqlx::query(
                "UPDATE trials SET state = 'completed', reward = ?, success = ?, metadata_json = ?,
                        late = ?, completed_at = ? WHERE id = ?",
            )
            .bind(reward)
            .bind(success.map(i64::from))
            .bind(metadata.map(to_json))
            .bind(i64::from(*late))
            .bind(now.to_text())
            .bind(trial_id)
            .execute(&mut *conn)
            .await?;
            "completed"
        }
        Outcome::Failed { reason } => {
            sqlx::query(
                "UPDATE trials SET state = 'failed', fail_reason = ?, completed_at = ? WHERE id = ?",
            )
            .bind(reason)
            .bind(now.to_text())
            .bind(trial_id)
            .execute(&mut *conn)
            .await?;
            "failed"
        }
    };
    let detail = match outcome {
        Outcome::Completed { late: true, .. } => Some("late"),
        Outcome::Failed { reason } => Some(*reason),
        Outcome::Completed { .. } => None,
    };
    insert_event(
        conn,
        trial_id,
        Some(from_state),
        to_state,
        now,
        None,
        detail,
    )
    .await
}

/// Extends the lease of a leased trial.
pub async fn extend_lease(
    conn: &mut SqliteConnection,
    trial_id: i64,
    until: Timestamp,
) -> StoreResult<()> {
    sqlx::query("UPDATE trials SET lease_expires_at = ? WHERE id = ? AND state = 'leased'")
        .bind(until.to_text())
        .bind(trial_id)
        .execute(conn)
        .await?;
    Ok(())
}

/// Marks every leased trial whose lease ended before `now` as expired; returns how many.
pub async fn expire_lapsed(conn: &mut SqliteConnection, now: Timestamp) -> StoreResult<u64> {
    let ids: Vec<i64> = sqlx::query_scalar(
        "SELECT id FROM trials WHERE state = 'leased' AND lease_expires_at < ? ORDER BY id",
    )
    .bind(now.to_text())
    .fetch_all(&mut *conn)
    .await?;
    for &id in &ids {
        sqlx::query("UPDATE trials SET state = 'expired' WHERE id = ?")
            .bind(id)
            .execute(&mut *conn)
            .await?;
        insert_event(conn, id, Some("leased"), "expired", now, None, None).await?;
    }
    Ok(ids.len() as u64)
}

/// Completed trials of a run as (id, context, latent, weights, reward), in tell
/// order (completion time, then id), so a surrogate sees them in the order they came.
pub async fn completed_points<'e, E>(executor: E, run_id: i64) -> StoreResult<Vec<CompletedPoint>>
where
    E: sqlx::Executor<'e, Database = sqlx::Sqlite>,
{
    let rows = sqlx::query(
        "SELECT id, context_json, latent_json, weights_json, reward FROM trials
         WHERE run_id = ? AND state = 'completed' ORDER BY completed_at, id",
    )
    .bind(run_id)
    .fetch_all(executor)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(CompletedPoint {
                id: row.get("id"),
                context: from_json("trials.context_json", row.get("context_json"))?,
                latent: from_json_opt("trials.latent_json", row.get("latent_json"))?,
                weights: from_json("trials.weights_json", row.get("weights_json"))?,
                reward: row.get("reward"),
            })
        })
        .collect()
}

/// Trials of a run that are leased and not yet told, as (context, latent, weights)
/// in ask order: the pending points a surrogate must not suggest again.
pub async fn pending_points(
    conn: &mut SqliteConnection,
    run_id: i64,
) -> StoreResult<Vec<PendingPoint>> {
    let rows = sqlx::query(
        "SELECT context_json, latent_json, weights_json FROM trials
         WHERE run_id = ? AND state = 'leased' ORDER BY id",
    )
    .bind(run_id)
    .fetch_all(conn)
    .await?;
    rows.iter()
        .map(|row| {
            Ok(PendingPoint {
                context: from_json("trials.context_json", row.get("context_json"))?,
                latent: from_json_opt("trials.latent_json", row.get("latent_json"))?,
                weights: from_json("trials.weights_json", row.get("weights_json"))?,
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

/// Number of completed trials of a run sampled in `generation`.
pub async fn count_completed_in_generation(
    conn: &mut SqliteConnection,
    run_id: i64,
    generation: i64,
) -> StoreResult<usize> {
    let n: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM trials WHERE run_id = ? AND state = 'completed' AND generation = ?",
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
}

/// Completed trials of a run as optimiser samples: (context, searched point,
/// reward, generation) — the searched point is the latent point of latent-space
/// runs, the weights otherwise.
pub async fn samples(
    conn: &mut SqliteConnection,
    run_id: i64,
    selection: SampleSelection,
) -> StoreResult<Vec<(Vec<f64>, Vec<f64>, f64, i64)>> {
    let rows = match selection {
        SampleSelection::Generation { generation, limit } => {
            sqlx::query(
                "SELECT context_json, coalesce(latent_json, weights_json) AS searched_json, reward, generation FROM trials
                 WHERE run_id = ? AND state = 'completed' AND generation = ?
                 ORDER BY completed_at, id LIMIT ?",
            )
            .bind(run_id)
            .bind(generation)
            .bind(limit as i64)
            .fetch_all(conn)
            .await?
        }
        SampleSelection::Recent { limit } => {
            let mut rows = sqlx::query(
                "SELECT context_json, coalesce(latent_json, weights_json) AS searched_json, reward, generation FROM trials
                 WHERE run_id = ? AND state = 'completed'
                 ORDER BY completed_at DESC, id DESC LIMIT ?",
            )
            .bind(run_id)
            .bind(limit as i64)
            .fetch_all(conn)
            .await?;
            rows.reverse();
            rows
        }
    };
    rows.iter()
        .map(|row| {
            Ok((
                from_json("trials.context_json", row.get("context_json"))?,
                from_json("trials.latent_json", row.get("searched_json"))?,
                row.get("reward"),
                row.get("generation"),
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::test_support::{fresh_store, insert_raw_task};
    use crate::store::{runs, Store};

    async fn run_fixture(store: &Store) -> i64 {
        let mut tx = store.begin_write().await.unwrap();
        let now = Timestamp::now();
        let task_id = insert_raw_task(&mut tx, 2).await;
        let run_id = runs::insert(
            &mut tx,
            &runs::NewRunRecord {
                task_id,
                model_id: None,
                optimizer_kind: "random".into(),
                settings_json: r#"{"kind":"random"}"#.into(),
                space_json: r#"{"kind":"weights"}"#.into(),
                seed: 1,
                lease_seconds: 60,
            },
            now,
        )
        .await
        .unwrap();
        tx.commit().await.unwrap();
        run_id
    }

    async fn lease(store: &Store, run_id: i64, lease_end: Timestamp) -> i64 {
        let mut tx = store.begin_write().await.unwrap();
        let number = next_number(&mut tx, run_id).await.unwrap();
        let record = NewTrialRecord {
            run_id,
            number,
            context: vec![],
            latent: None,
            weights: vec![0.5, -0.5],
            generation: 0,
            worker: Some("w".into()),
            lease_expires_at: lease_end,
        };
        let id = insert_leased(&mut tx, &record, Timestamp::now())
            .await
            .unwrap();
        tx.commit().await.unwrap();
        id
    }

    async fn event_count(store: &Store) -> i64 {
        sqlx::query_scalar("SELECT count(*) FROM trial_events")
            .fetch_one(store.reader())
            .await
            .unwrap()
    }

    #[tokio::test]
    async fn numbers_transitions_and_events() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        let later = Timestamp::now().plus_seconds(60);
        let a = lease(&store, run_id, later).await;
        let b = lease(&store, run_id, later).await;
        let trial_b = get(store.reader(), run_id, b).await.unwrap().unwrap();
        assert_eq!(trial_b.number, 2);
        assert_eq!(trial_b.weights, vec![0.5, -0.5]);
        assert_eq!(event_count(&store).await, 2);

        let mut tx = store.begin_write().await.unwrap();
        let metadata = serde_json::Map::from_iter([("k".to_owned(), serde_json::json!(1))]);
        let told = Outcome::Completed {
            reward: -1.5,
            success: Some(true),
            metadata: Some(&metadata),
            late: false,
        };
        transition(&mut tx, a, "leased", &told, Timestamp::now())
            .await
            .unwrap();
        transition(
            &mut tx,
            b,
            "leased",
            &Outcome::Failed { reason: "fault" },
            Timestamp::now(),
        )
        .await
        .unwrap();
        tx.commit().await.unwrap();
        let trial_a = get(store.reader(), run_id, a).await.unwrap().unwrap();
        assert_eq!(
            (trial_a.state.as_str(), trial_a.reward),
            ("completed", Some(-1.5))
        );
        assert_eq!(trial_a.success, Some(true));
        assert_eq!(trial_a.metadata, Some(metadata));
        assert!(trial_a.completed_at.is_some());
        assert_eq!(event_count(&store).await, 4);

        let completed = list(store.reader(), run_id, Some("completed"), 0, 10)
            .await
            .unwrap();
        assert_eq!(completed.iter().map(|t| t.id).collect::<Vec<_>>(), vec![a]);
        let all = list(store.reader(), run_id, None, 0, 10).await.unwrap();
        assert_eq!(all.len(), 2);
        let after_a = list(store.reader(), run_id, None, a, 10).await.unwrap();
        assert_eq!(after_a.iter().map(|t| t.id).collect::<Vec<_>>(), vec![b]);
        let stats = runs::stats(store.reader(), run_id).await.unwrap();
        assert_eq!((stats.counts.completed, stats.counts.failed), (1, 1));
        assert_eq!(stats.best, Some((a, -1.5)));
        assert_eq!(stats.success_rate, Some(1.0));
        let points = completed_points(store.reader(), run_id).await.unwrap();
        assert_eq!(points.len(), 1);
        assert_eq!(points[0].reward, -1.5);
    }

    #[tokio::test]
    async fn only_lapsed_leases_expire() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        let lapsed = lease(&store, run_id, Timestamp::now().plus_seconds(-1)).await;
        let live = lease(&store, run_id, Timestamp::now().plus_seconds(60)).await;
        let mut tx = store.begin_write().await.unwrap();
        assert_eq!(expire_lapsed(&mut tx, Timestamp::now()).await.unwrap(), 1);
        assert_eq!(expire_lapsed(&mut tx, Timestamp::now()).await.unwrap(), 0);
        tx.commit().await.unwrap();
        let state = |id| {
            let store = store.clone();
            async move {
                get(store.reader(), run_id, id)
                    .await
                    .unwrap()
                    .unwrap()
                    .state
            }
        };
        assert_eq!(state(lapsed).await, "expired");
        assert_eq!(state(live).await, "leased");
        assert_eq!(event_count(&store).await, 3);
    }

    #[tokio::test]
    async fn a_completed_trial_needs_a_reward() {
        let (store, _dir) = fresh_store().await;
        let run_id = run_fixture(&store).await;
        let id = lease(&store, run_id, Timestamp::now().plus_seconds(60)).await;
        let mut tx = store.begin_write().await.unwrap();
        let result = sqlx::query("UPDATE trials SET state = 'completed' WHERE id = ?")
            .bind(id)
            .execute(&mut *tx)
            .await;
        let message = result.expect_err("the schema refuses a completed trial without reward");
        assert!(message.to_string().contains("CHECK"), "{message}");
        let with_reward =
            sqlx::query("UPDATE trials SET state = 'completed', reward = 1 WHERE id = ?")
                .bind(id)
                .execute(&mut *tx)
                .await;
        assert!(with_reward.is_ok(), "{with_reward:?}");
    }
}
