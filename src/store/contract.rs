//! The store contract: what every backend's repositories must do, written over
//! the store interface alone (no SQL, no backend type), so the same checks run
//! against each backend.
//!
//! Each check is an `async fn(&Store)` on an empty, migrated database;
//! [`contract_suite!`] turns every check into a `#[tokio::test]` for one backend
//! factory. A second backend adds one `contract_suite!` line with its factory.

use super::fit_status::{self, Claim, FitTable, Lapsed, Reaped};
use super::{
    demonstrations, models, optimizer_states, perception, runs, tasks, tokens, trials, Connection,
    Store, Timestamp,
};
use crate::api::{LatentKind, ModelStatus, RunState, Space, TrialState};
use crate::store::test_support::insert_raw_task;
use trials::{NewTrialRecord, Outcome, SampleSelection};

/// Instantiates every contract check as a test against the backend that
/// `$factory().await` opens (it returns the store and a guard that keeps the
/// database alive, or `None`, after saying why, when the backend is not
/// available: the test then passes without checking anything).
macro_rules! contract_suite {
    ($backend:ident, $factory:path) => {
        contract_suite!(@tests $backend, $factory;
            tasks_are_stored_counted_and_paged,
            demonstrations_are_stored_and_aggregated,
            models_move_through_their_statuses,
            perception_models_move_through_their_statuses,
            runs_are_stored_and_record_progress,
            trials_are_numbered_transitioned_and_listed,
            optimizer_samples_follow_the_selection,
            completed_points_since_a_time_come_with_the_run_count,
            only_lapsed_leases_expire_and_live_ones_extend,
            optimizer_state_snapshots_are_append_only,
            tokens_are_listed_and_revoked_once,
            an_uncommitted_write_rolls_back,
            dashboard_reads_follow_tells_and_thin_history,
            concurrent_fit_claims_take_the_oldest_rows_once_each,
            fit_leases_extend_lapse_and_run_out_of_attempts,
            write_times_come_from_the_store_clock,
        );
    };
    (@tests $backend:ident, $factory:path; $($check:ident,)+) => {
        mod $backend {
            $(
                #[tokio::test]
                async fn $check() {
                    let Some((store, _guard)) = $factory().await else {
                        return;
                    };
                    super::$check(&store).await;
                    store.close().await;
                }
            )+
        }
    };
}

contract_suite!(sqlite, crate::store::test_support::fresh_sqlite_store);
contract_suite!(postgres, crate::store::test_support::fresh_postgres_store);

/// Inserts a context-free raw task with two parameters and a random-search run
/// on it; returns the run id.
pub(crate) async fn run_fixture(store: &Store) -> i64 {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let run_id = runs::insert(&mut tx, &run_record(task_id), Timestamp::now())
        .await
        .unwrap();
    tx.commit().await.unwrap();
    run_id
}

fn run_record(task_id: i64) -> runs::NewRunRecord {
    runs::NewRunRecord {
        task_id,
        model_id: None,
        optimizer_kind: "random".into(),
        settings_json: r#"{"kind":"random"}"#.into(),
        space_json: r#"{"kind":"weights"}"#.into(),
        seed: 1,
        lease_seconds: 60,
    }
}

/// Leases a trial of `run_id` with weights `[0.5, -0.5]` until `lease_end`;
/// returns its id.
pub(crate) async fn lease(store: &Store, run_id: i64, lease_end: Timestamp) -> i64 {
    lease_at(store, run_id, lease_end, vec![0.5, -0.5], 0).await
}

async fn lease_at(
    store: &Store,
    run_id: i64,
    lease_end: Timestamp,
    weights: Vec<f64>,
    generation: i64,
) -> i64 {
    let mut tx = store.begin_write().await.unwrap();
    let number = trials::ask_position(&mut tx, run_id).await.unwrap().number;
    let record = NewTrialRecord {
        run_id,
        number,
        context: vec![],
        latent: None,
        weights,
        generation,
        worker: Some("w".into()),
        lease_expires_at: lease_end,
    };
    let id = trials::insert_leased(&mut tx, &record, Timestamp::now())
        .await
        .unwrap();
    tx.commit().await.unwrap();
    id
}

/// Completes trial `trial_id` at `completed_at`.
async fn tell(
    store: &Store,
    trial_id: i64,
    reward: f64,
    success: Option<bool>,
    completed_at: Timestamp,
) {
    let mut tx = store.begin_write().await.unwrap();
    let outcome = Outcome::Completed {
        reward,
        success,
        metadata: None,
        late: false,
    };
    trials::transition(
        &mut tx,
        trial_id,
        TrialState::Leased,
        &outcome,
        completed_at,
    )
    .await
    .unwrap();
    tx.commit().await.unwrap();
}

fn task_record(name: &str) -> tasks::NewTaskRecord {
    tasks::NewTaskRecord {
        name: name.into(),
        context_json: r#"[{"name":"x","lower":0.0,"upper":1.0}]"#.into(),
        context_dim: 1,
        trajectory_json: None,
        encoding_kind: "raw",
        encoding_json: r#"{"kind":"raw","dim":3}"#.into(),
        parameter_dim: 3,
        bounds_json: None,
        metadata_json: r#"{"robot":"arm"}"#.into(),
    }
}

async fn tasks_are_stored_counted_and_paged(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let a = tasks::insert(&mut tx, &task_record("a"), Timestamp::now())
        .await
        .unwrap();
    let b = tasks::insert(&mut tx, &task_record("b"), Timestamp::now())
        .await
        .unwrap();
    runs::insert(&mut tx, &run_record(a), Timestamp::now())
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let task = tasks::get(&mut conn, a).await.unwrap().unwrap();
    assert_eq!((task.name.as_str(), task.parameter_dim), ("a", 3));
    assert_eq!(task.context[0].name, "x");
    assert_eq!(task.metadata["robot"], "arm");
    assert_eq!((task.demonstrations, task.models, task.runs), (0, 0, 1));
    assert!(tasks::get(&mut conn, b + 1).await.unwrap().is_none());
    let ids = |page: Vec<crate::api::Task>| page.iter().map(|t| t.id).collect::<Vec<_>>();
    assert_eq!(
        ids(tasks::list(&mut conn, 0, 10).await.unwrap()),
        vec![a, b]
    );
    assert_eq!(ids(tasks::list(&mut conn, 0, 1).await.unwrap()), vec![a]);
    assert_eq!(ids(tasks::list(&mut conn, a, 10).await.unwrap()), vec![b]);
}

async fn demonstrations_are_stored_and_aggregated(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let image = crate::api::Image {
        height: 1,
        width: 2,
        channels: 1,
        pixels: vec![0.25, 1.0],
    };
    let demo = |reward: Option<f64>, start: f64| demonstrations::NewDemonstrationRecord {
        context: vec![],
        weights: vec![start, 1.0],
        trajectory: None,
        start: Some(vec![start]),
        goal: Some(vec![start + 1.0]),
        reward,
        label: Some("l".into()),
        source_demonstration: None,
        image: (start > 1.0).then(|| image.clone()),
    };
    let first = demonstrations::insert(&mut tx, task_id, &demo(None, 0.0), Timestamp::now())
        .await
        .unwrap();
    let second = demonstrations::insert(&mut tx, task_id, &demo(Some(2.5), 2.0), Timestamp::now())
        .await
        .unwrap();
    assert_eq!(
        demonstrations::all_points(&mut tx, task_id, i64::MAX)
            .await
            .unwrap(),
        vec![
            (first, vec![], vec![0.0, 1.0]),
            (second, vec![], vec![2.0, 1.0])
        ]
    );
    assert_eq!(
        demonstrations::rewarded_points(&mut tx, task_id)
            .await
            .unwrap(),
        vec![(second, vec![], vec![2.0, 1.0], 2.5)]
    );
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let listed = demonstrations::list(&mut conn, task_id, first, 10, true)
        .await
        .unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!((listed[0].id, listed[0].reward), (second, Some(2.5)));
    assert_eq!(listed[0].label.as_deref(), Some("l"));
    assert_eq!(listed[0].image.as_ref(), Some(&image));
    let without = demonstrations::list(&mut conn, task_id, first, 10, false)
        .await
        .unwrap();
    assert_eq!((without[0].id, without[0].image.as_ref()), (second, None));
    assert_eq!(
        demonstrations::images(&mut conn, task_id).await.unwrap(),
        vec![(second, image.clone())]
    );
    assert_eq!(
        demonstrations::mean_start_goal(&mut conn, task_id, i64::MAX)
            .await
            .unwrap(),
        Some((vec![1.0], vec![2.0]))
    );
    let task = tasks::get(&mut conn, task_id).await.unwrap().unwrap();
    assert_eq!(task.demonstrations, 2);
    drop(conn);
    demonstrations_pair_with_their_sources(store, task_id, [first, second]).await;
}

/// A task whose demonstrations name sources of `source_task`: one paired,
/// one unpaired, one naming a demonstration of a third task.
async fn demonstrations_pair_with_their_sources(
    store: &Store,
    source_task: i64,
    sources: [i64; 2],
) {
    let mut tx = store.begin_write().await.unwrap();
    let target = insert_raw_task(&mut tx, 1).await;
    let other = insert_raw_task(&mut tx, 1).await;
    let record = |source: Option<i64>| demonstrations::NewDemonstrationRecord {
        context: vec![],
        weights: vec![7.0],
        trajectory: None,
        start: None,
        goal: None,
        reward: None,
        label: None,
        source_demonstration: source,
        image: None,
    };
    let now = Timestamp::now();
    let foreign = demonstrations::insert(&mut tx, other, &record(None), now)
        .await
        .unwrap();
    let paired = demonstrations::insert(&mut tx, target, &record(Some(sources[1])), now)
        .await
        .unwrap();
    let unpaired = demonstrations::insert(&mut tx, target, &record(None), now)
        .await
        .unwrap();
    let elsewhere = demonstrations::insert(&mut tx, target, &record(Some(foreign)), now)
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    assert_eq!(
        demonstrations::source_weights(&mut conn, target, source_task, i64::MAX)
            .await
            .unwrap(),
        vec![
            (paired, Some((sources[1], vec![2.0, 1.0]))),
            (unpaired, None),
            (elsewhere, None)
        ]
    );
    assert_eq!(
        demonstrations::tasks_of(&mut conn, &[foreign, sources[0], 1 << 40])
            .await
            .unwrap(),
        vec![(foreign, other), (sources[0], source_task)]
    );
    let listed = demonstrations::list(&mut conn, target, 0, 10, false)
        .await
        .unwrap();
    assert_eq!(listed[0].source_demonstration, Some(sources[1]));
    assert_eq!(listed[1].source_demonstration, None);
}

/// Queues a model of `task_id` (a PCA of latent dimension 1).
async fn queue_model(conn: &mut Connection, task_id: i64) -> i64 {
    let record = models::NewModel {
        task_id,
        kind: LatentKind::Pca,
        latent_dim: 1,
        settings_json: "{}",
        fit_json: r#"{"margin":0.1,"seed":0,"demonstrations_through":0}"#,
    };
    models::insert(conn, &record, Timestamp::now())
        .await
        .unwrap()
}

/// Claims the oldest queued row of `table` for `owner`, with a lease ending
/// `lease` seconds from now (negative: already lapsed).
async fn claim_for(store: &Store, table: FitTable, owner: &str, lease: i64) -> Option<Claim> {
    let mut tx = store.begin_row_locked().await.unwrap();
    let now = tx.now();
    let claim = fit_status::claim(&mut tx, table, owner, now, now.plus_seconds(lease))
        .await
        .unwrap();
    tx.commit().await.unwrap();
    claim
}

async fn models_move_through_their_statuses(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let now = tx.now();
    let fitted = queue_model(&mut tx, task_id).await;
    let failed = queue_model(&mut tx, task_id).await;
    let queued = queue_model(&mut tx, task_id).await;
    tx.commit().await.unwrap();
    for id in [fitted, failed] {
        let claim = claim_for(store, FitTable::Models, "me", 60).await;
        assert_eq!(claim, Some(Claim { id, attempt: 1 }));
    }
    let fit = models::FittedModel {
        log_likelihood: -3.5,
        iterations: 7,
        fit_ms: 12,
        state_json: r#"{"fitted":true}"#,
        state_format_version: 1,
    };
    let mut tx = store.begin_write().await.unwrap();
    // Only the lease owner records the outcome.
    assert!(!models::set_ready(&mut tx, fitted, "another", &fit, now)
        .await
        .unwrap());
    assert!(models::set_ready(&mut tx, fitted, "me", &fit, now)
        .await
        .unwrap());
    assert!(!models::set_ready(&mut tx, queued, "me", &fit, now)
        .await
        .unwrap());
    assert!(
        !fit_status::set_failed(&mut tx, FitTable::Models, failed, "another", "x", now)
            .await
            .unwrap()
    );
    assert!(
        fit_status::set_failed(&mut tx, FitTable::Models, failed, "me", "diverged", now)
            .await
            .unwrap()
    );
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    assert_eq!(
        models::fit_input(&mut conn, queued).await.unwrap(),
        Some((
            task_id,
            "{}".to_owned(),
            Some(r#"{"margin":0.1,"seed":0,"demonstrations_through":0}"#.to_owned())
        ))
    );
    drop(conn);

    let mut conn = store.read().await.unwrap();
    let ready = models::get(&mut conn, task_id, fitted)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(ready.status, ModelStatus::Ready);
    assert_eq!(
        (ready.log_likelihood, ready.iterations, ready.fit_ms),
        (Some(-3.5), 7, Some(12))
    );
    assert_eq!(
        models::state_json(&mut conn, fitted).await.unwrap(),
        Some((1, r#"{"fitted":true}"#.to_owned()))
    );
    assert_eq!(models::state_json(&mut conn, failed).await.unwrap(), None);
    let failures: Vec<(i64, ModelStatus, Option<String>)> =
        models::list(&mut conn, task_id, fitted, 10)
            .await
            .unwrap()
            .into_iter()
            .map(|m| (m.id, m.status, m.error))
            .collect();
    assert_eq!(
        failures,
        vec![
            (failed, ModelStatus::Failed, Some("diverged".into())),
            (queued, ModelStatus::Queued, None),
        ]
    );
    assert!(models::get(&mut conn, task_id + 1, fitted)
        .await
        .unwrap()
        .is_none());
}

async fn perception_models_move_through_their_statuses(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let now = Timestamp::now();
    let model = queue_model(&mut tx, task_id).await;
    let ready = perception::insert(&mut tx, task_id, model, r#"{"head":"linear"}"#, 7, now)
        .await
        .unwrap();
    let failed = perception::insert(&mut tx, task_id, model, "{}", 1, now)
        .await
        .unwrap();
    let queued = perception::insert(&mut tx, task_id, model, "{}", 2, now)
        .await
        .unwrap();
    tx.commit().await.unwrap();
    for id in [ready, failed] {
        let claim = claim_for(store, FitTable::PerceptionModels, "me", 60).await;
        assert_eq!(claim, Some(Claim { id, attempt: 1 }));
    }
    let mut tx = store.begin_write().await.unwrap();
    let mse = crate::api::SetMse {
        train: 0.1,
        validation: 0.2,
        test: 0.3,
    };
    let summary = crate::api::PerceptionSummary {
        image_shape: crate::api::ImageShape {
            height: 8,
            width: 8,
            channels: 1,
        },
        train: 18,
        validation: 1,
        test: 1,
        mse,
        mean_baseline_mse: mse,
        test_trajectory_rmse: Some(0.5),
        mean_baseline_test_trajectory_rmse: None,
        test_demonstrations: vec![4],
        ridge: Some(0.1),
    };
    let summary_json = serde_json::to_string(&summary).unwrap();
    assert!(
        perception::set_ready(&mut tx, ready, "me", &summary_json, r#"{"m":2}"#, 5, now)
            .await
            .unwrap()
    );
    assert!(fit_status::set_failed(
        &mut tx,
        FitTable::PerceptionModels,
        failed,
        "me",
        "too few images",
        now
    )
    .await
    .unwrap());
    tx.commit().await.unwrap();

    let mut conn = store.read().await.unwrap();
    let got = perception::get(&mut conn, task_id, model, ready)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        (got.status, got.seed, got.fit_ms),
        (ModelStatus::Ready, 7, Some(5))
    );
    assert_eq!(got.settings, serde_json::json!({"head": "linear"}));
    assert_eq!(got.summary, Some(summary));
    assert_eq!(
        perception::state_json(&mut conn, ready).await.unwrap(),
        Some(r#"{"m":2}"#.to_owned())
    );
    assert_eq!(
        perception::state_json(&mut conn, failed).await.unwrap(),
        None
    );
    let listed: Vec<(i64, ModelStatus, Option<String>)> =
        perception::list(&mut conn, task_id, model, ready, 10)
            .await
            .unwrap()
            .into_iter()
            .map(|p| (p.id, p.status, p.error))
            .collect();
    assert_eq!(
        listed,
        vec![
            (failed, ModelStatus::Failed, Some("too few images".into())),
            (queued, ModelStatus::Queued, None),
        ]
    );
    assert!(perception::get(&mut conn, task_id, model + 1, ready)
        .await
        .unwrap()
        .is_none());
    assert_eq!(
        perception::by_id(&mut conn, queued)
            .await
            .unwrap()
            .map(|p| p.seed),
        Some(2)
    );
}

async fn concurrent_fit_claims_take_the_oldest_rows_once_each(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let ids = [
        queue_model(&mut tx, task_id).await,
        queue_model(&mut tx, task_id).await,
        queue_model(&mut tx, task_id).await,
    ];
    tx.commit().await.unwrap();
    let mut first = store.begin_row_locked().await.unwrap();
    let now = first.now();
    let until = now.plus_seconds(60);
    let a = fit_status::claim(&mut first, FitTable::Models, "a", now, until)
        .await
        .unwrap();
    // On PostgreSQL the second claim runs while the first one's transaction
    // still holds its row (SKIP LOCKED passes over it); SQLite's one writer
    // runs them one after the other.
    let b = if store.is_shared() {
        let mut second = store.begin_row_locked().await.unwrap();
        let b = fit_status::claim(&mut second, FitTable::Models, "b", now, until)
            .await
            .unwrap();
        second.commit().await.unwrap();
        first.commit().await.unwrap();
        b
    } else {
        first.commit().await.unwrap();
        claim_for(store, FitTable::Models, "b", 60).await
    };
    assert_eq!(
        a,
        Some(Claim {
            id: ids[0],
            attempt: 1
        })
    );
    assert_eq!(
        b,
        Some(Claim {
            id: ids[1],
            attempt: 1
        })
    );
    let mut conn = store.read().await.unwrap();
    for (id, owner) in [(ids[0], Some("a")), (ids[1], Some("b")), (ids[2], None)] {
        let (attempts, held_by) = fit_status::attempts(&mut conn, FitTable::Models, id)
            .await
            .unwrap()
            .unwrap();
        assert_eq!(
            (attempts, held_by.as_deref()),
            (i64::from(owner.is_some()), owner)
        );
    }
    drop(conn);
    assert_eq!(
        claim_for(store, FitTable::Models, "c", 60).await,
        Some(Claim {
            id: ids[2],
            attempt: 1
        })
    );
    assert_eq!(claim_for(store, FitTable::Models, "c", 60).await, None);
    assert_eq!(
        claim_for(store, FitTable::PerceptionModels, "c", 60).await,
        None
    );
}

async fn fit_leases_extend_lapse_and_run_out_of_attempts(store: &Store) {
    const MAX: i64 = 3;
    let mut tx = store.begin_write().await.unwrap();
    let task_id = insert_raw_task(&mut tx, 2).await;
    let id = queue_model(&mut tx, task_id).await;
    let live = queue_model(&mut tx, task_id).await;
    tx.commit().await.unwrap();
    let reap = |lapsed: Option<()>| async move {
        let mut tx = store.begin_write().await.unwrap();
        let now = tx.now();
        let lapsed = lapsed.map_or(Lapsed::All, |()| Lapsed::Before(now));
        let reaped = fit_status::reap(&mut tx, FitTable::Models, lapsed, MAX, now)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        reaped
    };
    let beat = |owner: &'static str, row: i64| async move {
        let mut tx = store.begin_row_locked().await.unwrap();
        let until = tx.now().plus_seconds(60);
        let held = fit_status::heartbeat(&mut tx, FitTable::Models, row, owner, until)
            .await
            .unwrap();
        tx.commit().await.unwrap();
        held
    };
    // A claim whose lease already lapsed (its instance stopped heartbeating).
    assert_eq!(
        claim_for(store, FitTable::Models, "a", -1).await,
        Some(Claim { id, attempt: 1 })
    );
    assert_eq!(
        claim_for(store, FitTable::Models, "b", 60).await,
        Some(Claim {
            id: live,
            attempt: 1
        })
    );
    assert!(!beat("b", id).await, "only the owner extends a lease");
    assert!(beat("b", live).await);
    assert_eq!(
        reap(Some(())).await,
        Reaped {
            requeued: 1,
            failed: 0
        },
        "only the lapsed lease is taken back"
    );
    assert!(!beat("a", id).await, "a reaped lease is lost");
    assert_eq!(
        claim_for(store, FitTable::Models, "c", -1).await,
        Some(Claim { id, attempt: 2 })
    );
    // A claim given back at shutdown does not count as an attempt.
    let mut tx = store.begin_row_locked().await.unwrap();
    let now = tx.now();
    assert!(
        !fit_status::release(&mut tx, FitTable::Models, id, "a", now)
            .await
            .unwrap()
    );
    assert!(fit_status::release(&mut tx, FitTable::Models, id, "c", now)
        .await
        .unwrap());
    tx.commit().await.unwrap();
    assert_eq!(
        claim_for(store, FitTable::Models, "d", -1).await,
        Some(Claim { id, attempt: 2 })
    );
    assert_eq!(reap(Some(())).await.requeued, 1);
    assert_eq!(
        claim_for(store, FitTable::Models, "e", -1).await,
        Some(Claim { id, attempt: MAX })
    );
    // The last attempt lapsed: the fit fails, naming how often it was tried.
    assert_eq!(
        reap(Some(())).await,
        Reaped {
            requeued: 0,
            failed: 1
        }
    );
    let mut conn = store.read().await.unwrap();
    let model = models::get(&mut conn, task_id, id).await.unwrap().unwrap();
    assert_eq!(model.status, ModelStatus::Failed);
    assert_eq!(model.error, Some(fit_status::interrupted(MAX)));
    drop(conn);
    // A restart of the one process of a SQLite database takes back every
    // lease, live or not.
    assert_eq!(
        reap(None).await,
        Reaped {
            requeued: 1,
            failed: 0
        }
    );
    assert_eq!(
        claim_for(store, FitTable::Models, "f", 60).await,
        Some(Claim {
            id: live,
            attempt: 2
        })
    );
}

async fn write_times_come_from_the_store_clock(store: &Store) {
    let before = Timestamp::now();
    let tx = store.begin_write().await.unwrap();
    let locked = tx.now();
    drop(tx);
    let row_locked = store.begin_row_locked().await.unwrap().now();
    let after = Timestamp::now();
    // Both clocks are this machine's here, so the store's times fall between
    // the process's (to the millisecond the store's text keeps).
    for t in [locked, row_locked] {
        assert!(
            before.plus_seconds(-1) <= t && t <= after.plus_seconds(1),
            "{t:?}"
        );
    }
    assert!(locked <= row_locked);
}

async fn runs_are_stored_and_record_progress(store: &Store) {
    let run_id = run_fixture(store).await;
    let mut conn = store.read().await.unwrap();
    let run = runs::get(&mut conn, run_id).await.unwrap().unwrap();
    assert_eq!(
        (run.state, run.generation, run.seed),
        (RunState::Active, 0, 1)
    );
    assert_eq!(
        (run.optimizer_kind.as_str(), run.lease_seconds),
        ("random", 60)
    );
    assert_eq!(run.space, Space::Weights);
    assert_eq!(run.settings["kind"], "random");
    drop(conn);
    let mut tx = store.begin_write().await.unwrap();
    runs::set_progress(&mut tx, run_id, 3, RunState::Converged)
        .await
        .unwrap();
    let second = runs::insert(&mut tx, &run_record(run.task_id), Timestamp::now())
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let run = runs::get(&mut conn, run_id).await.unwrap().unwrap();
    assert_eq!((run.state, run.generation), (RunState::Converged, 3));
    let listed: Vec<i64> = runs::list(&mut conn, run.task_id, run_id, 10)
        .await
        .unwrap()
        .iter()
        .map(|r| r.id)
        .collect();
    assert_eq!(listed, vec![second]);
    assert!(runs::get(&mut conn, second + 1).await.unwrap().is_none());
    let stats = runs::stats(&mut conn, second).await.unwrap();
    assert_eq!(
        (stats.counts.leased, stats.best, stats.success_rate),
        (0, None, None)
    );
}

async fn trials_are_numbered_transitioned_and_listed(store: &Store) {
    let run_id = run_fixture(store).await;
    let later = Timestamp::now().plus_seconds(60);
    let a = lease(store, run_id, later).await;
    let b = lease(store, run_id, later).await;
    let c = lease(store, run_id, later).await;
    let mut conn = store.read().await.unwrap();
    let trial_b = trials::get(&mut conn, run_id, b).await.unwrap().unwrap();
    assert_eq!((trial_b.number, trial_b.state), (2, TrialState::Leased));
    assert_eq!(trial_b.weights, vec![0.5, -0.5]);
    assert_eq!(trial_b.worker.as_deref(), Some("w"));
    assert!(trials::get(&mut conn, run_id + 1, b)
        .await
        .unwrap()
        .is_none());
    drop(conn);

    let mut tx = store.begin_write().await.unwrap();
    assert_eq!(
        trials::ask_position(&mut tx, run_id).await.unwrap(),
        trials::AskPosition {
            number: 4,
            snapshot: None
        }
    );
    let metadata = serde_json::Map::from_iter([("k".to_owned(), serde_json::json!(1))]);
    let told = Outcome::Completed {
        reward: -1.5,
        success: Some(true),
        metadata: Some(&metadata),
        late: true,
    };
    trials::transition(&mut tx, a, TrialState::Leased, &told, Timestamp::now())
        .await
        .unwrap();
    let failed = Outcome::Failed { reason: "fault" };
    trials::transition(&mut tx, b, TrialState::Leased, &failed, Timestamp::now())
        .await
        .unwrap();
    let pending = trials::pending_points(&mut tx, run_id).await.unwrap();
    assert_eq!(pending.len(), 1);
    assert_eq!(pending[0].weights, vec![0.5, -0.5]);
    tx.commit().await.unwrap();

    let mut conn = store.read().await.unwrap();
    let trial_a = trials::get(&mut conn, run_id, a).await.unwrap().unwrap();
    assert_eq!(
        (trial_a.state, trial_a.reward, trial_a.success, trial_a.late),
        (TrialState::Completed, Some(-1.5), Some(true), true)
    );
    assert_eq!(trial_a.metadata, Some(metadata));
    assert!(trial_a.completed_at.is_some());
    let trial_b = trials::get(&mut conn, run_id, b).await.unwrap().unwrap();
    assert_eq!(trial_b.state, TrialState::Failed);
    assert_eq!(trial_b.fail_reason.as_deref(), Some("fault"));

    let ids = |page: Vec<crate::api::Trial>| page.iter().map(|t| t.id).collect::<Vec<_>>();
    for (state, expected) in [
        (Some(TrialState::Completed), vec![a]),
        (Some(TrialState::Failed), vec![b]),
        (Some(TrialState::Leased), vec![c]),
        (Some(TrialState::Expired), vec![]),
        (None, vec![a, b, c]),
    ] {
        let page = trials::list(&mut conn, run_id, state, 0, 10).await.unwrap();
        assert_eq!(ids(page), expected, "{state:?}");
    }
    let after_a = trials::list(&mut conn, run_id, None, a, 1).await.unwrap();
    assert_eq!(ids(after_a), vec![b]);

    let stats = runs::stats(&mut conn, run_id).await.unwrap();
    let counts = &stats.counts;
    assert_eq!(
        (
            counts.leased,
            counts.completed,
            counts.failed,
            counts.expired
        ),
        (1, 1, 1, 0)
    );
    assert_eq!(stats.late_tells, 1);
    assert_eq!(stats.best, Some((a, -1.5)));
    assert_eq!(stats.success_rate, Some(1.0));
    let points = trials::completed_points(&mut conn, run_id).await.unwrap();
    assert_eq!(points.len(), 1);
    assert_eq!((points[0].id, points[0].reward), (a, -1.5));
}

async fn optimizer_samples_follow_the_selection(store: &Store) {
    let run_id = run_fixture(store).await;
    let later = Timestamp::now().plus_seconds(60);
    let mut told = Vec::new();
    for (i, generation) in [0, 0, 1, 1, 1].into_iter().enumerate() {
        let id = lease_at(store, run_id, later, vec![i as f64, 0.0], generation).await;
        tell(store, id, i as f64, None, Timestamp::now()).await;
        told.push(id);
    }
    let untold = lease_at(store, run_id, later, vec![9.0, 0.0], 1).await;
    let mut tx = store.begin_write().await.unwrap();
    for (generation, told_in_it) in [(0, 2), (1, 3), (2, 0)] {
        let count = trials::count_completed_in_generation(&mut tx, run_id, generation)
            .await
            .unwrap();
        assert_eq!(count, told_in_it, "generation {generation}");
    }
    let rewards = |samples: Vec<(Vec<f64>, Vec<f64>, f64, i64)>| {
        samples
            .into_iter()
            .map(|(_, theta, reward, generation)| (theta[0], reward, generation))
            .collect::<Vec<_>>()
    };
    let generation = SampleSelection::Generation {
        generation: 1,
        limit: 2,
    };
    let first_two = trials::samples(&mut tx, run_id, generation).await.unwrap();
    assert_eq!(rewards(first_two), vec![(2.0, 2.0, 1), (3.0, 3.0, 1)]);
    let recent = SampleSelection::Recent { limit: 3 };
    let last_three = trials::samples(&mut tx, run_id, recent).await.unwrap();
    assert_eq!(
        rewards(last_three),
        vec![(2.0, 2.0, 1), (3.0, 3.0, 1), (4.0, 4.0, 1)]
    );
    let best = SampleSelection::Best { limit: 2 };
    let best_two = trials::samples(&mut tx, run_id, best).await.unwrap();
    assert_eq!(rewards(best_two), vec![(4.0, 4.0, 1), (3.0, 3.0, 1)]);
    let points = trials::completed_points(&mut tx, run_id).await.unwrap();
    assert_eq!(points.iter().map(|p| p.id).collect::<Vec<_>>(), told);
    assert!(!points.iter().any(|p| p.id == untold));
}

async fn completed_points_since_a_time_come_with_the_run_count(store: &Store) {
    let run_id = run_fixture(store).await;
    let mut conn = store.read().await.unwrap();
    let empty = trials::completed_points_since(&mut conn, run_id, "")
        .await
        .unwrap();
    assert_eq!((empty.total, empty.points.len()), (0, 0));
    drop(conn);
    let later = Timestamp::now().plus_seconds(60);
    let start = Timestamp::now();
    let mut told = Vec::new();
    for seconds in [0, 1, 1, 2] {
        let id = lease_at(store, run_id, later, vec![seconds as f64, 0.0], 0).await;
        tell(store, id, -1.0, None, start.plus_seconds(seconds)).await;
        told.push(id);
    }
    lease_at(store, run_id, later, vec![9.0, 0.0], 0).await;
    let mut conn = store.read().await.unwrap();
    let all = trials::completed_points_since(&mut conn, run_id, "")
        .await
        .unwrap();
    assert_eq!(all.total, 4);
    assert_eq!(all.points.iter().map(|p| p.id).collect::<Vec<_>>(), told);
    assert_eq!(all.points[1].completed_at, all.points[2].completed_at);
    // From a time on: the trials told at it again, and every later one.
    let since = trials::completed_points_since(&mut conn, run_id, &all.points[1].completed_at)
        .await
        .unwrap();
    assert_eq!(since.total, 4);
    assert_eq!(
        since.points.iter().map(|p| p.id).collect::<Vec<_>>(),
        told[1..]
    );
    let after_last = start.plus_seconds(3).to_text();
    let none = trials::completed_points_since(&mut conn, run_id, &after_last)
        .await
        .unwrap();
    assert_eq!((none.total, none.points.len()), (4, 0));
}

async fn only_lapsed_leases_expire_and_live_ones_extend(store: &Store) {
    let run_id = run_fixture(store).await;
    let lapsed = lease(store, run_id, Timestamp::now().plus_seconds(-1)).await;
    let live = lease(store, run_id, Timestamp::now().plus_seconds(60)).await;
    let until = Timestamp::now().plus_seconds(600);
    let mut tx = store.begin_write().await.unwrap();
    assert_eq!(
        trials::expire_lapsed(&mut tx, Timestamp::now())
            .await
            .unwrap(),
        1
    );
    assert_eq!(
        trials::expire_lapsed(&mut tx, Timestamp::now())
            .await
            .unwrap(),
        0
    );
    trials::extend_lease(&mut tx, live, until).await.unwrap();
    // An expired trial's lease is not extended.
    trials::extend_lease(&mut tx, lapsed, until).await.unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let expired = trials::get(&mut conn, run_id, lapsed)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(expired.state, TrialState::Expired);
    assert_ne!(expired.lease_expires_at, until.to_text());
    let leased = trials::get(&mut conn, run_id, live).await.unwrap().unwrap();
    assert_eq!(leased.state, TrialState::Leased);
    assert_eq!(leased.lease_expires_at, until.to_text());
    assert_eq!(
        runs::stats(&mut conn, run_id).await.unwrap().counts.expired,
        1
    );
}

async fn optimizer_state_snapshots_are_append_only(store: &Store) {
    let run_id = run_fixture(store).await;
    let mut tx = store.begin_write().await.unwrap();
    assert_eq!(
        optimizer_states::latest_id(&mut tx, run_id).await.unwrap(),
        None
    );
    let now = Timestamp::now();
    optimizer_states::insert(&mut tx, run_id, 0, 1, r#"{"g":0}"#, now)
        .await
        .unwrap();
    let first = optimizer_states::latest_id(&mut tx, run_id)
        .await
        .unwrap()
        .unwrap();
    optimizer_states::insert(&mut tx, run_id, 1, 2, r#"{"g":1}"#, now)
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let latest = optimizer_states::latest_id(&mut conn, run_id)
        .await
        .unwrap()
        .unwrap();
    assert_ne!(latest, first);
    assert_eq!(
        trials::ask_position(&mut conn, run_id).await.unwrap(),
        trials::AskPosition {
            number: 1,
            snapshot: Some(latest)
        }
    );
    drop(conn);
    let trial_id = lease(store, run_id, Timestamp::now()).await;
    let mut conn = store.read().await.unwrap();
    let (trial, snapshot) = trials::get_with_snapshot(&mut conn, run_id, trial_id)
        .await
        .unwrap()
        .unwrap();
    assert_eq!((trial.id, snapshot), (trial_id, Some(latest)));
    assert!(trials::get_with_snapshot(&mut conn, run_id + 1, trial_id)
        .await
        .unwrap()
        .is_none());
    assert_eq!(
        optimizer_states::get(&mut conn, first).await.unwrap(),
        Some((1, r#"{"g":0}"#.to_owned()))
    );
    assert_eq!(
        optimizer_states::get(&mut conn, latest).await.unwrap(),
        Some((2, r#"{"g":1}"#.to_owned()))
    );
    assert_eq!(
        optimizer_states::get(&mut conn, latest + 1).await.unwrap(),
        None
    );
}

async fn tokens_are_listed_and_revoked_once(store: &Store) {
    let run_id = run_fixture(store).await;
    let mut tx = store.begin_write().await.unwrap();
    let now = Timestamp::now();
    let admin_hash = "a".repeat(64);
    let worker_hash = "b".repeat(64);
    let admin = tokens::NewTokenRecord {
        hash: &admin_hash,
        role: "admin",
        run_id: None,
        name: Some("ops"),
    };
    let worker = tokens::NewTokenRecord {
        hash: &worker_hash,
        role: "worker",
        run_id: Some(run_id),
        name: None,
    };
    let admin = tokens::insert(&mut tx, &admin, now).await.unwrap();
    let worker = tokens::insert(&mut tx, &worker, now).await.unwrap();
    assert_eq!(
        tokens::revoke(&mut tx, admin, now).await.unwrap(),
        Some(true)
    );
    assert_eq!(
        tokens::revoke(&mut tx, admin, now).await.unwrap(),
        Some(false)
    );
    assert_eq!(
        tokens::revoke(&mut tx, worker + 1, now).await.unwrap(),
        None
    );
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let listed = tokens::list(&mut conn).await.unwrap();
    assert_eq!(listed.len(), 2);
    assert_eq!(listed[0].name.as_deref(), Some("ops"));
    assert_eq!(listed[0].revoked_at, Some(now.to_text()));
    assert_eq!(
        (listed[1].role.as_str(), listed[1].run_id),
        ("worker", Some(run_id))
    );
    let active = tokens::active(&mut conn).await.unwrap();
    assert_eq!(active.len(), 1);
    let run = runs::get(&mut conn, run_id).await.unwrap().unwrap();
    assert_eq!(
        (active[0].id, active[0].hash.as_str(), active[0].task_id),
        (worker, worker_hash.as_str(), Some(run.task_id))
    );
}

async fn an_uncommitted_write_rolls_back(store: &Store) {
    let mut tx = store.begin_write().await.unwrap();
    let task_id = tasks::insert(&mut tx, &task_record("gone"), Timestamp::now())
        .await
        .unwrap();
    drop(tx);
    let mut conn = store.read().await.unwrap();
    assert!(tasks::get(&mut conn, task_id).await.unwrap().is_none());
    drop(conn);
    let mut tx = store.begin_write().await.unwrap();
    let task_id = tasks::insert(&mut tx, &task_record("kept"), Timestamp::now())
        .await
        .unwrap();
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    assert!(tasks::get(&mut conn, task_id).await.unwrap().is_some());
}

async fn dashboard_reads_follow_tells_and_thin_history(store: &Store) {
    let run_id = run_fixture(store).await;
    let later = Timestamp::now().plus_seconds(60);
    let a = lease(store, run_id, later).await;
    let b = lease(store, run_id, later).await;
    lease(store, run_id, later).await; // stays leased
                                       // Told b first, then a a second later: the curve follows completion
                                       // time, not trial id (two tells within one millisecond would tie).
    let told_at = Timestamp::now();
    tell(store, b, -2.0, Some(false), told_at).await;
    tell(store, a, -1.0, Some(true), told_at.plus_seconds(1)).await;
    let mut conn = store.read().await.unwrap();
    let curve = trials::curve(&mut conn, run_id, None, 10).await.unwrap();
    let told: Vec<_> = curve.iter().map(|p| (p.id, p.reward, p.success)).collect();
    assert_eq!(told, vec![(b, -2.0, Some(false)), (a, -1.0, Some(true))]);
    let last = &curve[1];
    let after = Some((last.completed_at.as_str(), last.id));
    assert!(trials::curve(&mut conn, run_id, after, 10)
        .await
        .unwrap()
        .is_empty());
    let first = Some((curve[0].completed_at.as_str(), curve[0].id));
    let rest = trials::curve(&mut conn, run_id, first, 10).await.unwrap();
    assert_eq!(rest.iter().map(|p| p.id).collect::<Vec<_>>(), vec![a]);
    assert!(trials::late_tells(&mut conn, run_id, 5)
        .await
        .unwrap()
        .is_empty());

    let overview = runs::overview(&mut conn, None, 10).await.unwrap();
    assert_eq!(overview.len(), 1);
    let run = &overview[0];
    assert_eq!(run.id, run_id);
    assert_eq!(
        (run.counts.leased, run.counts.completed, run.best_reward),
        (1, 2, Some(-1.0))
    );
    assert!(runs::overview(&mut conn, Some(run.task_id + 1), 10)
        .await
        .unwrap()
        .is_empty());
    drop(conn);

    let mut tx = store.begin_write().await.unwrap();
    for generation in 0..10 {
        optimizer_states::insert(&mut tx, run_id, generation, 1, "{}", Timestamp::now())
            .await
            .unwrap();
    }
    tx.commit().await.unwrap();
    let mut conn = store.read().await.unwrap();
    let generations = |h: Vec<(i64, i64, String)>| h.iter().map(|s| s.0).collect::<Vec<_>>();
    let all = optimizer_states::history(&mut conn, run_id, 20)
        .await
        .unwrap();
    assert_eq!(generations(all), (0..10).collect::<Vec<_>>());
    let thinned = optimizer_states::history(&mut conn, run_id, 4)
        .await
        .unwrap();
    assert_eq!(generations(thinned), vec![0, 3, 6, 9]);
}
