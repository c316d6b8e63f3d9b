//! The PostgreSQL backend, black-box: bad database URLs fail fast, a database
//! migrated by a newer binary is refused (on both backends), the token CLI
//! works on PostgreSQL, and three server instances share one database while 8
//! workers spread over them ask and tell and the instances are SIGKILLed and
//! restarted at seeded random moments: every acknowledged tell is stored once,
//! no trial is leased twice, trial numbers have no duplicates, and every ES
//! generation is built from a full population exactly once; fits queued
//! on three instances all finish, once each, while the instances fitting them
//! are SIGKILLed; and concurrent `bo-ucb` asks spread over three instances get
//! distinct points.
//!
//! The tests that need a server read its URL from `APPRENTICE_TEST_POSTGRES`
//! (scripts/test.sh starts a throwaway cluster with scripts/lib/postgres.sh);
//! without it they say so on stderr and pass without checking.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use common::load::{episode, load_runs, worker_client};
use common::ops::{cli, fresh_postgres_database};
use common::sphere::{optimize_sequentially, sphere_task};
use common::{create_run, create_task, floats, raw_task, Server};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};
use sqlx::Connection as _;

#[test]
fn a_malformed_or_unreachable_database_url_fails_fast_with_a_message() {
    // Nothing listens on port 1: the connection is refused.
    let started = Instant::now();
    let unreachable = cli(&["migrate", "--db", "postgres://app@127.0.0.1:1/apprentice"]);
    let stderr = String::from_utf8_lossy(&unreachable.stderr);
    assert!(!unreachable.status.success());
    assert!(
        started.elapsed() < Duration::from_secs(20),
        "{:?}",
        started.elapsed()
    );
    assert!(stderr.contains("database error"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let malformed = cli(&["serve", "--db", "postgres://app@127.0.0.1:port/apprentice"]);
    let stderr = String::from_utf8_lossy(&malformed.stderr);
    assert!(!malformed.status.success());
    assert!(stderr.contains("not a usable PostgreSQL URL"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");

    let password = cli(&["migrate", "--db", "postgres://app:hunter2@127.0.0.1:1/x"]);
    assert!(!String::from_utf8_lossy(&password.stderr).contains("hunter2"));
}

/// Adds a migration this binary does not know to the database's migration
/// table; `success` and `checksum` are the dialect's literals.
async fn add_future_migration<C: sqlx::Connection>(conn: &mut C, success: &str, checksum: &str)
where
    for<'c> &'c mut C: sqlx::Executor<'c, Database = C::Database>,
{
    let sql = format!(
        "INSERT INTO _sqlx_migrations (version, description, success, checksum, execution_time)
         VALUES (9999, 'from the future', {success}, {checksum}, 0)"
    );
    sqlx::raw_sql(&sql)
        .execute(conn)
        .await
        .expect("future migration");
}

fn assert_refused_as_newer(db: &str) {
    let output = cli(&["migrate", "--db", db]);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{stderr}");
    assert!(stderr.contains("migration 9999"), "{stderr}");
    assert!(stderr.contains("newer apprentice"), "{stderr}");
}

#[tokio::test]
async fn a_database_migrated_by_a_newer_binary_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("apprentice.db");
    let file = file.to_str().unwrap();
    assert!(cli(&["migrate", "--db", file]).status.success());
    let mut sqlite = sqlx::SqliteConnection::connect(&format!("sqlite:{file}"))
        .await
        .unwrap();
    add_future_migration(&mut sqlite, "1", "x'00'").await;
    sqlite.close().await.unwrap();
    assert_refused_as_newer(file);

    let Some(url) = fresh_postgres_database().await else {
        return;
    };
    let migrated = cli(&["migrate", "--db", &url]);
    assert!(migrated.status.success(), "{migrated:?}");
    let mut pg = sqlx::PgConnection::connect(&url).await.unwrap();
    add_future_migration(&mut pg, "true", "'\\x00'::bytea").await;
    pg.close().await.unwrap();
    assert_refused_as_newer(&url);
}

#[tokio::test]
async fn the_token_cli_works_on_postgres() {
    let Some(url) = fresh_postgres_database().await else {
        return;
    };
    let created = cli(&[
        "token", "create", "--role", "admin", "--name", "lab", "--db", &url,
    ]);
    assert!(created.status.success(), "{created:?}");
    let token = String::from_utf8(created.stdout).unwrap().trim().to_owned();
    let listed = cli(&["token", "list", "--db", &url]);
    let listed = String::from_utf8(listed.stdout).unwrap();
    assert!(listed.contains("admin\t-\tlab"), "{listed}");

    let server = Server::start_db(Arc::new(tempfile::tempdir().unwrap()), &url, &[]);
    assert_eq!(server.get("/v1/tasks").await.status, 401);
    let authorized = server
        .http
        .get(format!("{}/v1/tasks", server.base))
        .bearer_auth(&token)
        .send()
        .await
        .unwrap();
    assert_eq!(authorized.status(), 200);
    let revoked = cli(&["token", "revoke", "1", "--db", &url]);
    assert!(revoked.status.success(), "{revoked:?}");
}

const INSTANCES: usize = 3;
const WORKERS: usize = 8;
const KILLS: usize = 12;
const POPULATION: usize = 6;
const LEASE_SECONDS: i64 = 2;

/// What the workers were acknowledged: asks (run, trial) and tells (trial → reward).
#[derive(Default)]
struct Acknowledged {
    asks: Vec<(i64, i64)>,
    tells: BTreeMap<i64, f64>,
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn three_instances_share_one_database_through_sigkills() {
    let Some(url) = fresh_postgres_database().await else {
        return;
    };
    let started = Instant::now();
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let flags = ["--reaper-interval-ms", "100"];
    let mut servers: Vec<Server> = (0..INSTANCES)
        .map(|_| Server::start_db(dir.clone(), &url, &flags))
        .collect();
    let bases: Arc<Mutex<Vec<String>>> =
        Arc::new(Mutex::new(servers.iter().map(|s| s.base.clone()).collect()));

    let task = create_task(&servers[0], raw_task()).await;
    let [random_run, ccmaes_run] = load_runs(LEASE_SECONDS, POPULATION);
    let random = create_run(&servers[1], task, random_run).await;
    let ccmaes = create_run(&servers[2], task, ccmaes_run).await;

    let acknowledged = Arc::new(Mutex::new(Acknowledged::default()));
    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let workers: Vec<_> = (0..WORKERS)
        .map(|index| {
            let (bases, acknowledged, stop) = (bases.clone(), acknowledged.clone(), stop.clone());
            tokio::spawn(worker(index, [random, ccmaes], bases, acknowledged, stop))
        })
        .collect();

    // SIGKILL one instance at a time at seeded random moments and restart it.
    let mut schedule = ChaCha8Rng::seed_from_u64(18);
    for _ in 0..KILLS {
        tokio::time::sleep(Duration::from_millis(schedule.random_range(100..500))).await;
        let victim = schedule.random_range(0..INSTANCES);
        servers[victim].kill();
        servers[victim] = Server::start_db(dir.clone(), &url, &flags);
        bases.lock().unwrap()[victim] = servers[victim].base.clone();
    }
    stop.store(true, std::sync::atomic::Ordering::SeqCst);
    for worker in workers {
        worker.await.expect("worker");
    }

    let mut db = sqlx::PgConnection::connect(&url).await.unwrap();
    // Wait out the leases the workers abandoned (any instance reaps them).
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let leased: i64 = sqlx::query_scalar("SELECT count(*) FROM trials WHERE state = 'leased'")
            .fetch_one(&mut db)
            .await
            .unwrap();
        if leased == 0 {
            break;
        }
        assert!(Instant::now() < deadline, "{leased} leases never expired");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }

    let acknowledged = std::mem::take(&mut *acknowledged.lock().unwrap());
    // Every acknowledged ask is a stored trial, each leased exactly once.
    let rows: Vec<(i64, i64, i64, String, Option<f64>)> =
        sqlx::query_as("SELECT id, run_id, number, state, reward FROM trials ORDER BY id")
            .fetch_all(&mut db)
            .await
            .unwrap();
    let stored: BTreeMap<i64, (i64, i64, String, Option<f64>)> = rows
        .into_iter()
        .map(|(id, run, number, state, reward)| (id, (run, number, state, reward)))
        .collect();
    let asked: BTreeSet<(i64, i64)> = acknowledged.asks.iter().copied().collect();
    assert_eq!(
        asked.len(),
        acknowledged.asks.len(),
        "a trial was handed out twice"
    );
    for (run, id) in &asked {
        assert_eq!(stored.get(id).map(|t| t.0), Some(*run), "ask {id} lost");
    }
    let leases: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM trial_events WHERE to_state = 'leased' GROUP BY trial_id
         ORDER BY count(*) DESC LIMIT 1",
    )
    .fetch_one(&mut db)
    .await
    .unwrap();
    assert_eq!(leases, 1, "a trial was leased twice");
    // Trial numbers are 1..=n per run, without duplicates or gaps.
    for run in [random, ccmaes] {
        let numbers: Vec<i64> = stored
            .values()
            .filter(|t| t.0 == run)
            .map(|t| t.1)
            .collect();
        assert_eq!(numbers, (1..=numbers.len() as i64).collect::<Vec<_>>());
    }
    // Every acknowledged tell is stored with its reward.
    for (id, reward) in &acknowledged.tells {
        let trial = &stored[id];
        assert_eq!(trial.2, "completed", "tell of {id} lost");
        assert_eq!(trial.3, Some(*reward));
    }
    // ES: one snapshot per generation 0..=G in order, each update from a full
    // population, and the run's generation is the newest snapshot's.
    let snapshots: Vec<i64> =
        sqlx::query_scalar("SELECT generation FROM optimizer_states WHERE run_id = $1 ORDER BY id")
            .bind(ccmaes)
            .fetch_all(&mut db)
            .await
            .unwrap();
    let generation: i64 = sqlx::query_scalar("SELECT generation FROM runs WHERE id = $1")
        .bind(ccmaes)
        .fetch_one(&mut db)
        .await
        .unwrap();
    assert_eq!(snapshots, (0..=generation).collect::<Vec<_>>());
    assert!(generation >= 3, "too few updates to test: {generation}");
    let per_generation: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT generation, count(*) FROM trials WHERE run_id = $1 AND state = 'completed'
         GROUP BY generation ORDER BY generation",
    )
    .bind(ccmaes)
    .fetch_all(&mut db)
    .await
    .unwrap();
    for (g, n) in &per_generation {
        if *g < generation {
            assert!(
                *n >= POPULATION as i64,
                "generation {g} updated from {n} tells"
            );
        }
    }
    eprintln!(
        "{} asks, {} tells acknowledged over {INSTANCES} instances, {KILLS} SIGKILLs, \
         ccmaes generation {generation}, {:.1} s",
        acknowledged.asks.len(),
        acknowledged.tells.len(),
        started.elapsed().as_secs_f64()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bo_ucb_asks_spread_over_three_instances_get_distinct_points() {
    let Some(url) = fresh_postgres_database().await else {
        return;
    };
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let servers: Vec<Server> = (0..INSTANCES)
        .map(|_| Server::start_db(dir.clone(), &url, &[]))
        .collect();
    let task = create_task(&servers[0], sphere_task()).await;
    let run = create_run(
        &servers[0],
        task,
        json!({"optimizer": {"kind": "bo-ucb"}, "seed": 4}),
    )
    .await;
    const TOLD_FIRST: usize = 9;
    let all: Vec<&Server> = servers.iter().collect();
    optimize_sequentially(&all, run, TOLD_FIRST, 9).await;
    // Eight asks at once spread over the instances, all at one context: each
    // instance's ask lock orders its own, nothing but the database orders the
    // instances (tests/bo.rs asks the same of one instance).
    let asks: Vec<_> = (0..8)
        .map(|i| {
            let (http, base) = (
                servers[i % INSTANCES].http.clone(),
                servers[i % INSTANCES].base.clone(),
            );
            tokio::spawn(async move {
                let response = http
                    .post(format!("{base}/v1/runs/{run}/ask"))
                    .json(&json!({"context": [1.5]}))
                    .send()
                    .await
                    .unwrap();
                let status = response.status().as_u16();
                let text = response.text().await.unwrap();
                assert_eq!(status, 200, "ask: {text}");
                serde_json::from_str::<Value>(&text).unwrap()
            })
        })
        .collect();
    let mut trials = Vec::new();
    for ask in asks {
        trials.push(ask.await.unwrap());
    }
    let numbers: BTreeSet<i64> = trials
        .iter()
        .map(|t| t["number"].as_i64().unwrap())
        .collect();
    let expected = (TOLD_FIRST as i64 + 1..=(TOLD_FIRST + trials.len()) as i64).collect();
    assert_eq!(numbers, expected, "trial numbers");
    // Two asks that computed for the same trial number on two instances would
    // suggest the same point bit for bit (the number is the stream of the ask's
    // RNG and both saw the same pending trials), and the second insert would
    // break the run's unique trial numbers. How far apart kriging-believer
    // points land is the surrogate's business (tests/bo.rs), so only equality
    // is checked here.
    let points: Vec<Vec<f64>> = trials.iter().map(|t| floats(&t["weights"])).collect();
    for (i, a) in points.iter().enumerate() {
        for b in &points[..i] {
            assert_ne!(a, b, "two asks got the same point: {trials:#?}");
        }
    }
}

const FITS: usize = 4;
const FIT_KILLS: usize = 3;
const FIT_DEMONSTRATIONS: usize = 100;

/// `n` demonstrations of `common::promp_task`: minimum-jerk reaches to the
/// context's goal with a hidden style (the second dof's end).
fn reaches(n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let goal = (i % 10) as f64 / 9.0;
            let style = ((i * 37) % 11) as f64 / 10.0 - 0.5;
            let trajectory = common::min_jerk(&[0.0, 0.0], &[goal, 1.0 + style], 20);
            json!({"context": [goal], "trajectory": trajectory})
        })
        .collect()
}

/// The model rows the database holds: id → (status, attempts, lease owner).
async fn fit_rows(db: &mut sqlx::PgConnection) -> BTreeMap<i64, (String, i64, Option<String>)> {
    let rows: Vec<(i64, String, i64, Option<String>)> =
        sqlx::query_as("SELECT id, status, attempts, lease_owner FROM models ORDER BY id")
            .fetch_all(db)
            .await
            .unwrap();
    rows.into_iter()
        .map(|(id, status, attempts, owner)| (id, (status, attempts, owner)))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn queued_fits_finish_once_through_sigkills_of_the_instances_fitting_them() {
    let Some(url) = fresh_postgres_database().await else {
        return;
    };
    let started = Instant::now();
    let dir = Arc::new(tempfile::tempdir().unwrap());
    let flags = ["--fit-lease-seconds", "3"];
    let mut servers: Vec<Server> = (0..INSTANCES)
        .map(|_| Server::start_db(dir.clone(), &url, &flags))
        .collect();
    let task = create_task(&servers[0], common::promp_task()).await;
    servers[1]
        .add_demonstrations(task, reaches(FIT_DEMONSTRATIONS))
        .await;
    // The same request queued on every instance in turn: every fit must end
    // with the same result, wherever and however often it ran.
    let request = json!({"kind": "cgplvm", "latent_dim": 2, "max_iters": 200, "seed": 5});
    let mut ids = Vec::new();
    for i in 0..FITS {
        let created = servers[i % INSTANCES]
            .post(&format!("/v1/tasks/{task}/models"), request.clone())
            .await
            .expect(202)
            .json;
        ids.push(created["id"].as_i64().unwrap());
    }
    // Demonstrations added after the fits were queued are not in them.
    servers[2].add_demonstrations(task, reaches(5)).await;

    let mut db = sqlx::PgConnection::connect(&url).await.unwrap();
    let mut interrupted = BTreeSet::new();
    for _ in 0..FIT_KILLS {
        // Wait until some instance is fitting a model and has made progress
        // on it (the progress is in the fitting instance's memory), then kill it.
        let deadline = Instant::now() + Duration::from_secs(120);
        let (victim, model) = 'found: loop {
            assert!(
                Instant::now() < deadline,
                "no fit in progress: {:?}",
                fit_rows(&mut db).await
            );
            for (id, (status, _, owner)) in fit_rows(&mut db).await {
                let Some(owner) = owner.filter(|_| status == "fitting") else {
                    continue;
                };
                let pid = owner.split('-').next().unwrap().to_owned();
                let Some(victim) = servers.iter().position(|s| s.pid().to_string() == pid) else {
                    continue;
                };
                let progress = servers[victim]
                    .get_json(&format!("/v1/tasks/{task}/models/{id}"))
                    .await;
                if progress["status"] == "fitting" && progress["iterations"].as_i64().unwrap() > 0 {
                    break 'found (victim, id);
                }
            }
            tokio::time::sleep(Duration::from_millis(20)).await; // poll interval
        };
        servers[victim].kill();
        interrupted.insert(model);
        servers[victim] = Server::start_db(dir.clone(), &url, &flags);
    }

    // Every fit ends ready: the killed instances' fits once their lease lapsed,
    // on whichever instance claimed them next.
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let rows = fit_rows(&mut db).await;
        if rows
            .values()
            .all(|(status, _, _)| status != "queued" && status != "fitting")
        {
            break;
        }
        assert!(Instant::now() < deadline, "fits never finished: {rows:?}");
        tokio::time::sleep(Duration::from_millis(100)).await; // poll interval
    }
    let rows = fit_rows(&mut db).await;
    let mut results = BTreeSet::new();
    for id in &ids {
        let (status, attempts, owner) = &rows[id];
        assert_eq!((status.as_str(), owner), ("ready", &None), "model {id}");
        let expected = if interrupted.contains(id) { 2 } else { 1 };
        assert!(*attempts >= expected, "model {id}: {attempts} attempts");
        let model = servers[0]
            .get_json(&format!("/v1/tasks/{task}/models/{id}"))
            .await;
        assert_eq!(
            model["summary"]["demonstrations"], FIT_DEMONSTRATIONS,
            "{model}"
        );
        results.insert(model["log_likelihood"].to_string());
    }
    assert_eq!(results.len(), 1, "the fits differ: {results:?}");
    // Written ready once each: one "ready" line per model over every
    // instance's log (an instance that lost its lease writes nothing).
    let log = servers[0].log();
    for id in &ids {
        let field = format!("model_id={id}");
        let ready = log
            .lines()
            .filter(|line| line.contains("latent model ready"))
            .filter(|line| line.split_whitespace().any(|word| word == field))
            .count();
        assert_eq!(ready, 1, "model {id} was stored ready {ready} times");
    }
    eprintln!(
        "{FITS} fits, {FIT_KILLS} SIGKILLs of fitting instances (models {interrupted:?}), attempts {:?}, {:.1} s",
        ids.iter().map(|id| rows[id].1).collect::<Vec<_>>(),
        started.elapsed().as_secs_f64()
    );
}

/// One worker: episodes on the runs in turn until `stop`, sending each request
/// to the next instance (round robin) and moving on to the next one when an
/// instance does not answer; records what was acknowledged.
async fn worker(
    index: usize,
    runs: [i64; 2],
    bases: Arc<Mutex<Vec<String>>>,
    acknowledged: Arc<Mutex<Acknowledged>>,
    stop: Arc<std::sync::atomic::AtomicBool>,
) {
    let client = worker_client();
    let mut rng = ChaCha8Rng::seed_from_u64(100 + index as u64);
    let mut turn = index;
    let mut round_robin = || {
        let bases = bases.lock().unwrap();
        turn = (turn + 1) % bases.len();
        bases[turn].clone()
    };
    let mut iteration = 0;
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        let run = runs[iteration % runs.len()];
        iteration += 1;
        let done = episode(&client, &mut round_robin, index, run, &mut rng, 0).await;
        let mut acknowledged = acknowledged.lock().unwrap();
        acknowledged.asks.push((run, done.trial));
        if let Some(reward) = done.reward {
            acknowledged.tells.insert(done.trial, reward);
        }
    }
}
