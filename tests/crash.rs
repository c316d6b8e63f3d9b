//! Crash safety: 8 worker processes run ask/tell loops on a `random` and a
//! `ccmaes` run while the server is SIGKILLed and restarted on the same database
//! at seeded random moments. Afterwards the database must hold every
//! acknowledged tell exactly once, no trial may have been leased twice, no lease
//! may outlive its end, and the ES run's generations must match its snapshots.
//!
//! The workers are this test binary again: started with `CRASH_WORKER_ENV`
//! set, the same test function runs one worker loop instead of the harness.
//! Each worker appends every acknowledged ask and tell to its own log file
//! (written and flushed after the 200 arrived), which the harness compares
//! with the database.

mod common;

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use common::load::{episode, load_runs, worker_client};
use common::{create_run, create_task, raw_task, Server};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// Set (to the worker's index) in the environment of a worker process.
const CRASH_WORKER_ENV: &str = "APPRENTICE_CRASH_WORKER";
/// The shared directory: `base_url`, `stop`, and the workers' logs.
const CRASH_DIR_ENV: &str = "APPRENTICE_CRASH_DIR";
/// Comma-separated run ids the workers alternate between.
const CRASH_RUNS_ENV: &str = "APPRENTICE_CRASH_RUNS";
/// Seed of the kill schedule (default 8); set it to replay another schedule.
const CRASH_SEED_ENV: &str = "APPRENTICE_CRASH_SEED";

const WORKERS: usize = 8;
const KILLS: usize = 22;
const LEASE_SECONDS: i64 = 2;
const REAPER_INTERVAL_MS: u64 = 100;
const POPULATION: usize = 6;
const THIS_TEST: &str = "acknowledged_tells_survive_repeated_sigkills";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn acknowledged_tells_survive_repeated_sigkills() {
    if let Ok(index) = std::env::var(CRASH_WORKER_ENV) {
        worker(index.parse().expect("worker index")).await;
        return;
    }
    let started = Instant::now();
    let seed = std::env::var(CRASH_SEED_ENV)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(8);
    let mut schedule = ChaCha8Rng::seed_from_u64(seed);
    let dir = Arc::new(tempfile::tempdir().expect("temp dir"));
    let reaper = REAPER_INTERVAL_MS.to_string();
    let flags = ["--reaper-interval-ms", reaper.as_str()];
    let mut server = Server::start_with(dir.clone(), &flags);
    publish_base(dir.path(), &server.base);

    let task = create_task(&server, raw_task()).await;
    let [random_run, ccmaes_run] = load_runs(LEASE_SECONDS, POPULATION);
    let random = create_run(&server, task, random_run).await;
    let ccmaes = create_run(&server, task, ccmaes_run).await;

    let mut workers: Vec<Child> = (0..WORKERS)
        .map(|i| spawn_worker(i, dir.path(), &[random, ccmaes]))
        .collect();

    // Kill and restart at seeded random moments, on the same port when it is free.
    let mut kills = 0;
    let mut port_changes = 0;
    for _ in 0..KILLS {
        tokio::time::sleep(Duration::from_millis(schedule.random_range(100..600))).await;
        let bind = server.base.trim_start_matches("http://").to_owned();
        server.kill();
        kills += 1;
        tokio::time::sleep(Duration::from_millis(schedule.random_range(0..150))).await;
        server = match Server::try_start_on(dir.clone(), &bind, &flags) {
            Ok(server) => server,
            Err(_) => {
                port_changes += 1;
                Server::start_with(dir.clone(), &flags)
            }
        };
        publish_base(dir.path(), &server.base);
    }
    tokio::time::sleep(Duration::from_millis(300)).await;
    std::fs::write(dir.path().join("stop"), b"").expect("stop file");
    for (i, child) in workers.iter_mut().enumerate() {
        let status = wait_for(child, Duration::from_secs(30));
        assert!(
            status.is_some_and(|s| s.success()),
            "worker {i} failed ({status:?}):\n{}",
            std::fs::read_to_string(dir.path().join(format!("worker-{i}.out"))).unwrap_or_default()
        );
    }

    // The final restart, then wait out every lease and a few reaper passes.
    let bind = server.base.trim_start_matches("http://").to_owned();
    server.kill();
    kills += 1;
    let server = Server::try_start_on(dir.clone(), &bind, &flags)
        .unwrap_or_else(|_| Server::start_with(dir.clone(), &flags));
    let pool = server.db_pool().await;
    let last_lease: Option<String> =
        sqlx::query_scalar("SELECT max(lease_expires_at) FROM trials WHERE state = 'leased'")
            .fetch_one(&pool)
            .await
            .unwrap();
    if last_lease.is_some() {
        let wait = Duration::from_secs(LEASE_SECONDS as u64 + 1)
            + Duration::from_millis(3 * REAPER_INTERVAL_MS);
        tokio::time::sleep(wait).await;
    }

    // Every acknowledged ask is stored, for the worker that got it, once.
    let asks = read_logs(dir.path(), "asks");
    let mut asked_by: BTreeMap<i64, usize> = BTreeMap::new();
    for (worker, fields) in &asks {
        let trial: i64 = fields[1].parse().unwrap();
        if let Some(other) = asked_by.insert(trial, *worker) {
            panic!("trial {trial} was handed to worker {other} and worker {worker}");
        }
    }
    let trials: Vec<TrialRow> =
        sqlx::query_as("SELECT id, run_id, state, worker, reward, late FROM trials ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap();
    let stored: BTreeMap<i64, _> = trials.iter().map(|t| (t.0, t)).collect();
    for (trial, worker) in &asked_by {
        let row = stored
            .get(trial)
            .unwrap_or_else(|| panic!("acknowledged ask of trial {trial} was lost"));
        assert_eq!(row.3.as_deref(), Some(format!("w{worker}").as_str()));
    }

    // Exactly one 'leased' event per trial: no trial was leased twice.
    let leased_twice: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT t.id, (SELECT count(*) FROM trial_events e WHERE e.trial_id = t.id AND e.to_state = 'leased')
         AS n FROM trials t WHERE n != 1",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    assert!(leased_twice.is_empty(), "leased events: {leased_twice:?}");

    // Every acknowledged tell is stored exactly once with its reward, and every
    // completed trial was acknowledged to the worker that asked for it.
    let tells = read_logs(dir.path(), "tells");
    let mut told: BTreeMap<i64, f64> = BTreeMap::new();
    for (worker, fields) in &tells {
        let trial: i64 = fields[1].parse().unwrap();
        let reward = f64::from_bits(u64::from_str_radix(&fields[2], 16).unwrap());
        assert_eq!(asked_by.get(&trial), Some(worker), "trial {trial}");
        assert!(
            told.insert(trial, reward).is_none(),
            "trial {trial} told twice"
        );
        let row = stored[&trial];
        assert_eq!(
            (row.2.as_str(), row.4),
            ("completed", Some(reward)),
            "trial {trial}"
        );
    }
    let completed_events: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT trial_id, count(*) FROM trial_events WHERE to_state = 'completed' GROUP BY trial_id",
    )
    .fetch_all(&pool)
    .await
    .unwrap();
    for (trial, n) in &completed_events {
        assert_eq!(*n, 1, "trial {trial} completed {n} times");
    }
    let completed: BTreeSet<i64> = trials
        .iter()
        .filter(|t| t.2 == "completed")
        .map(|t| t.0)
        .collect();
    assert_eq!(
        completed,
        told.keys().copied().collect::<BTreeSet<_>>(),
        "completed trials that no worker saw acknowledged, or acknowledged ones missing"
    );

    // No lease outlives its end after the final restart and reaper passes.
    let lapsed: i64 = sqlx::query_scalar(
        "SELECT count(*) FROM trials WHERE state = 'leased'
         AND lease_expires_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
    )
    .fetch_one(&pool)
    .await
    .unwrap();
    assert_eq!(lapsed, 0, "leases left past their end");
    let leased = trials.iter().filter(|t| t.2 == "leased").count();
    assert_eq!(leased, 0, "every worker stopped, so every lease lapsed");

    // The ES run: one snapshot per update, generations 0..=G in order, each
    // update from a full population, and the newest state decodes.
    let snapshots: Vec<(i64, String)> = sqlx::query_as(
        "SELECT generation, state_json FROM optimizer_states WHERE run_id = ? ORDER BY id",
    )
    .bind(ccmaes)
    .fetch_all(&pool)
    .await
    .unwrap();
    let generation: i64 = sqlx::query_scalar("SELECT generation FROM runs WHERE id = ?")
        .bind(ccmaes)
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(generation, snapshots.len() as i64 - 1);
    assert!(generation >= 3, "too few updates to test: {generation}");
    assert_eq!(
        snapshots.iter().map(|s| s.0).collect::<Vec<_>>(),
        (0..=generation).collect::<Vec<_>>()
    );
    let per_generation: Vec<(i64, i64)> = sqlx::query_as(
        "SELECT generation, count(*) FROM trials WHERE run_id = ? AND state = 'completed'
         GROUP BY generation ORDER BY generation",
    )
    .bind(ccmaes)
    .fetch_all(&pool)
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
    let newest: apprentice::core::optimizer::OptimizerState =
        serde_json::from_str(&snapshots.last().unwrap().1).expect("newest state decodes");
    assert_eq!(newest.generation(), generation);
    let summary = server.get_json(&format!("/v1/runs/{ccmaes}")).await;
    assert_eq!(summary["generation"], generation);
    for run in [random, ccmaes] {
        server.get(&format!("/v1/runs/{run}")).await.expect(200);
        let trial = server.ask(run, json!({"context": [1.5]})).await;
        server.tell(run, trial["id"].as_i64().unwrap(), -1.0).await;
    }

    let late = trials.iter().filter(|t| t.5 == 1).count();
    let expired_events: i64 =
        sqlx::query_scalar("SELECT count(*) FROM trial_events WHERE to_state = 'expired'")
            .fetch_one(&pool)
            .await
            .unwrap();
    eprintln!(
        "crash test (seed {seed}): {kills} SIGKILLs ({port_changes} port changes), {} workers, \
         {} trials, {} asks and {} tells acknowledged ({late} late), {} asks unacknowledged, \
         {expired_events} leases expired, ccmaes generation {generation}, {:.1} s",
        WORKERS,
        trials.len(),
        asked_by.len(),
        told.len(),
        trials.len() - asked_by.len(),
        started.elapsed().as_secs_f64()
    );
}

/// A trial row as the checks read it: id, run, state, worker, reward, late.
type TrialRow = (i64, i64, String, Option<String>, Option<f64>, i64);

/// Writes the server's base URL for the workers, atomically.
fn publish_base(dir: &Path, base: &str) {
    let tmp = dir.join("base_url.tmp");
    std::fs::write(&tmp, base).expect("write base url");
    std::fs::rename(tmp, dir.join("base_url")).expect("publish base url");
}

/// Starts worker `index` as a child process of this test binary.
fn spawn_worker(index: usize, dir: &Path, runs: &[i64]) -> Child {
    let out = std::fs::File::create(dir.join(format!("worker-{index}.out"))).expect("out");
    let runs: Vec<String> = runs.iter().map(i64::to_string).collect();
    Command::new(std::env::current_exe().expect("test binary"))
        .args(["--exact", THIS_TEST, "--nocapture", "--test-threads=1"])
        .env(CRASH_WORKER_ENV, index.to_string())
        .env(CRASH_DIR_ENV, dir)
        .env(CRASH_RUNS_ENV, runs.join(","))
        .stdin(Stdio::null())
        .stdout(out.try_clone().expect("out"))
        .stderr(out)
        .spawn()
        .expect("spawn worker")
}

/// Waits up to `limit` for a child; kills it when it does not exit in time.
fn wait_for(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let deadline = Instant::now() + limit;
    while Instant::now() < deadline {
        if let Some(status) = child.try_wait().expect("wait") {
            return Some(status);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// The lines of every worker's `{kind}-{i}.log`, split on spaces, with the worker index.
fn read_logs(dir: &Path, kind: &str) -> Vec<(usize, Vec<String>)> {
    let mut lines = Vec::new();
    for worker in 0..WORKERS {
        let text =
            std::fs::read_to_string(dir.join(format!("{kind}-{worker}.log"))).unwrap_or_default();
        for line in text.lines() {
            lines.push((worker, line.split(' ').map(str::to_owned).collect()));
        }
    }
    lines
}

/// One worker process: episodes until the stop file appears, logging each
/// acknowledged ask and tell.
async fn worker(index: usize) {
    let dir = PathBuf::from(std::env::var(CRASH_DIR_ENV).expect("crash dir"));
    let runs: Vec<i64> = std::env::var(CRASH_RUNS_ENV)
        .expect("runs")
        .split(',')
        .map(|r| r.parse().expect("run id"))
        .collect();
    let client = worker_client();
    let mut asks_log = append(&dir.join(format!("asks-{index}.log")));
    let mut tells_log = append(&dir.join(format!("tells-{index}.log")));
    let mut rng = ChaCha8Rng::seed_from_u64(100 + index as u64);
    let mut base = || std::fs::read_to_string(dir.join("base_url")).expect("base url");
    let mut iteration = 0;
    while !dir.join("stop").exists() {
        let run = runs[iteration % runs.len()];
        iteration += 1;
        let done = episode(&client, &mut base, index, run, &mut rng, 10).await;
        writeln!(asks_log, "{run} {}", done.trial).expect("log ask");
        asks_log.flush().expect("flush");
        if let Some(reward) = done.reward {
            writeln!(tells_log, "{run} {} {:016x}", done.trial, reward.to_bits())
                .expect("log tell");
            tells_log.flush().expect("flush");
        }
    }
}

fn append(path: &Path) -> std::fs::File {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)
        .expect("log file")
}
