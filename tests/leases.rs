//! Leases under faults: a worker process killed mid-episode, a revived worker's
//! late tell, the server's clock as the only clock, and leases across a
//! server crash. (Plain expiry, heartbeats and the late flag are in
//! `tests/durability.rs`.)

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use common::{create_run, create_task, raw_task, Server};
use serde_json::json;
use time::format_description::well_known::Rfc3339;
use time::OffsetDateTime;

/// Set (to the server's base URL and a run id, `BASE RUN`) in the environment
/// of a worker process that asks one trial, prints its id and then hangs.
const LEASE_WORKER_ENV: &str = "APPRENTICE_LEASE_WORKER";
/// What the worker process prints before the id of its trial.
const LEASED_MARK: &str = "leased trial ";
const REAPER_INTERVAL_MS: i64 = 50;
/// Time a reaper pass may take on a loaded machine, on top of its interval.
const WRITE_SLACK_MS: i64 = 400;

fn at(text: &str) -> OffsetDateTime {
    OffsetDateTime::parse(text, &Rfc3339).unwrap_or_else(|e| panic!("{text}: {e}"))
}

fn millis(d: time::Duration) -> i64 {
    d.whole_milliseconds() as i64
}

fn start(dir: Arc<tempfile::TempDir>) -> Server {
    let reaper = REAPER_INTERVAL_MS.to_string();
    Server::start_with(dir, &["--reaper-interval-ms", &reaper])
}

async fn trial_state(server: &Server, run: i64, trial: i64) -> String {
    server
        .get_json(&format!("/v1/runs/{run}/trials/{trial}"))
        .await["state"]
        .as_str()
        .unwrap()
        .to_owned()
}

/// The `at` of the trial's event into `to_state` (server clock).
async fn event_at(server: &Server, trial: i64, to_state: &str) -> Option<String> {
    sqlx::query_scalar("SELECT at FROM trial_events WHERE trial_id = ? AND to_state = ?")
        .bind(trial)
        .bind(to_state)
        .fetch_optional(&server.db_pool().await)
        .await
        .unwrap()
}

/// A worker process (SIGKILLed mid-episode) leaves a trial that expires on
/// time, within its lease plus one reaper interval; the other workers finish
/// the C-CMA-ES generation without it; the revived worker's late tell is
/// accepted and flagged.
#[tokio::test]
async fn a_killed_workers_trial_expires_on_time_and_the_run_carries_on() {
    if let Ok(spec) = std::env::var(LEASE_WORKER_ENV) {
        let (base, run) = spec.split_once(' ').expect("BASE RUN");
        let trial: serde_json::Value = reqwest::Client::new()
            .post(format!("{base}/v1/runs/{run}/ask"))
            .json(&json!({"context": [1.5], "worker": "doomed"}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        // The test harness may have printed part of a line already.
        println!("\n{LEASED_MARK}{}", trial["id"]);
        tokio::time::sleep(Duration::from_secs(120)).await; // "running the episode"
        return;
    }
    let server = start(Arc::new(tempfile::tempdir().unwrap()));
    let worker_log = server.dir().path().join("doomed.err");
    let task = create_task(&server, raw_task()).await;
    let population = 4;
    let run = create_run(
        &server,
        task,
        json!({
            "optimizer": {"kind": "ccmaes", "mean": [0, 0, 0], "population": population},
            "seed": 2, "lease_seconds": 1
        }),
    )
    .await;

    let mut doomed = Command::new(std::env::current_exe().unwrap())
        .args([
            "--exact",
            "a_killed_workers_trial_expires_on_time_and_the_run_carries_on",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(LEASE_WORKER_ENV, format!("{} {run}", server.base))
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(std::fs::File::create(&worker_log).unwrap())
        .spawn()
        .unwrap();
    let stdout = doomed.stdout.take().unwrap();
    let line = BufReader::new(stdout)
        .lines()
        .map_while(Result::ok)
        .find_map(|l| l.strip_prefix(LEASED_MARK).map(str::to_owned))
        .unwrap_or_else(|| {
            let log = std::fs::read_to_string(&worker_log).unwrap_or_default();
            panic!("the worker leased no trial: {log}")
        });
    let lost: i64 = line.parse().unwrap();
    doomed.kill().unwrap();
    doomed.wait().unwrap();

    // The other workers complete generation 0 without the lost trial.
    for i in 0..population {
        let trial = server
            .ask(run, json!({"context": [1.5], "worker": format!("w{i}")}))
            .await;
        server
            .tell(run, trial["id"].as_i64().unwrap(), -f64::from(i))
            .await;
    }
    assert_eq!(
        server.get_json(&format!("/v1/runs/{run}")).await["generation"],
        1
    );

    let mut state = trial_state(&server, run, lost).await;
    for _ in 0..100 {
        if state == "expired" {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
        state = trial_state(&server, run, lost).await;
    }
    assert_eq!(state, "expired");
    let trial = server
        .get_json(&format!("/v1/runs/{run}/trials/{lost}"))
        .await;
    let lease_end = at(trial["lease_expires_at"].as_str().unwrap());
    let expired_at = at(&event_at(&server, lost, "expired").await.unwrap());
    let overshoot = millis(expired_at - lease_end);
    assert!(
        (0..=REAPER_INTERVAL_MS + WRITE_SLACK_MS).contains(&overshoot),
        "expired {overshoot} ms after the lease ended"
    );
    assert_eq!(
        millis(lease_end - at(trial["created_at"].as_str().unwrap())),
        1000
    );

    // The worker comes back and tells: accepted, flagged late, counted once.
    let late = server
        .post(
            &format!("/v1/runs/{run}/trials/{lost}/tell"),
            json!({"reward": -9.0}),
        )
        .await
        .expect(200)
        .json;
    assert_eq!(
        (late["state"].as_str(), late["late"].as_bool()),
        (Some("completed"), Some(true))
    );
    assert_eq!(late["generation"], 0);
    let again = server
        .post(
            &format!("/v1/runs/{run}/trials/{lost}/tell"),
            json!({"reward": -9.0}),
        )
        .await
        .expect(200)
        .json;
    assert_eq!(again, late, "a repeated late tell is idempotent");
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["late_tells"], 1);
    assert_eq!(summary["generation"], 1);
    let detail: Option<Option<String>> = sqlx::query_scalar(
        "SELECT detail FROM trial_events WHERE trial_id = ? AND to_state = 'completed'",
    )
    .bind(lost)
    .fetch_optional(&server.db_pool().await)
    .await
    .unwrap();
    assert_eq!(detail, Some(Some("late".to_owned())));
}

/// No request can set a time: lease ends and event times come from the
/// server's clock, whatever the client sends.
#[tokio::test]
async fn only_the_servers_clock_sets_times() {
    let server = start(Arc::new(tempfile::tempdir().unwrap()));
    let task = create_task(&server, raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "lease_seconds": 30}),
    )
    .await;
    let future = "2099-01-01T00:00:00.000Z";
    for field in ["lease_expires_at", "created_at", "at", "now"] {
        let fields = server
            .post(
                &format!("/v1/runs/{run}/ask"),
                json!({"context": [1.5], field: future}),
            )
            .await
            .expect_problem(422);
        assert_eq!(fields, vec![field.to_owned()]);
    }
    let before = OffsetDateTime::now_utc();
    // A client whose clock (Date header) is far off changes nothing.
    let response = server
        .http
        .post(format!("{}/v1/runs/{run}/ask", server.base))
        .header("date", "Fri, 01 Jan 2099 00:00:00 GMT")
        .json(&json!({"context": [1.5]}))
        .send()
        .await
        .unwrap();
    assert_eq!(response.status(), 200);
    let trial: serde_json::Value = response.json().await.unwrap();
    let after = OffsetDateTime::now_utc();
    let created = at(trial["created_at"].as_str().unwrap());
    assert!(
        created >= before - time::Duration::milliseconds(5)
            && created <= after + time::Duration::milliseconds(5),
        "{created} not between {before} and {after}"
    );
    let lease_end = at(trial["lease_expires_at"].as_str().unwrap());
    assert_eq!(millis(lease_end - created), 30_000);
    let id = trial["id"].as_i64().unwrap();
    for (path, body) in [
        ("tell", json!({"reward": 1.0, "completed_at": future})),
        ("fail", json!({"reason": "x", "completed_at": future})),
    ] {
        server
            .post(&format!("/v1/runs/{run}/trials/{id}/{path}"), body)
            .await
            .expect_problem(422);
    }
    // A heartbeat reads no body: a proposed lease end is ignored.
    let lease = server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/heartbeat"),
            json!({"lease_expires_at": future}),
        )
        .await
        .expect(200)
        .json;
    let extended = at(lease["lease_expires_at"].as_str().unwrap());
    assert!(
        extended < OffsetDateTime::now_utc() + time::Duration::seconds(31),
        "{extended}"
    );
    assert_eq!(trial_state(&server, run, id).await, "leased");
}

/// Outstanding leases survive a crash: after the restart they are still leased
/// (no mass expiry on start-up), heartbeats work, and each expires at its own
/// time.
#[tokio::test]
async fn leases_survive_a_server_crash_and_expire_at_their_own_time() {
    let mut server = start(Arc::new(tempfile::tempdir().unwrap()));
    let task = create_task(&server, raw_task()).await;
    let short = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "lease_seconds": 2}),
    )
    .await;
    let long = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "lease_seconds": 600}),
    )
    .await;
    let mut short_trials = Vec::new();
    for _ in 0..3 {
        let trial = server.ask(short, json!({"context": [1.5]})).await;
        short_trials.push(trial["id"].as_i64().unwrap());
    }
    let kept = server.ask(long, json!({"context": [1.5]})).await["id"]
        .as_i64()
        .unwrap();
    let beaten = server.ask(long, json!({"context": [1.5]})).await["id"]
        .as_i64()
        .unwrap();

    server.kill();
    let server = start(server.dir());
    // Several reaper passes after start-up (counted by the server): nothing has expired.
    server
        .wait_for_metric("apprentice_reaper_passes_total", 6.0)
        .await;
    let pool = server.db_pool().await;
    let leased: i64 = sqlx::query_scalar("SELECT count(*) FROM trials WHERE state = 'leased'")
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(leased, 5, "a restart must not expire live leases");
    let expired_events: i64 =
        sqlx::query_scalar("SELECT count(*) FROM trial_events WHERE to_state = 'expired'")
            .fetch_one(&pool)
            .await
            .unwrap();
    assert_eq!(expired_events, 0);
    server
        .post(
            &format!("/v1/runs/{long}/trials/{beaten}/heartbeat"),
            json!({}),
        )
        .await
        .expect(200);

    // The short leases expire at their own end, not before.
    for &id in &short_trials {
        let mut state = trial_state(&server, short, id).await;
        for _ in 0..200 {
            if state == "expired" {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
            state = trial_state(&server, short, id).await;
        }
        assert_eq!(state, "expired", "trial {id}");
        let trial = server
            .get_json(&format!("/v1/runs/{short}/trials/{id}"))
            .await;
        let lease_end = at(trial["lease_expires_at"].as_str().unwrap());
        let expired_at = at(&event_at(&server, id, "expired").await.unwrap());
        let overshoot = millis(expired_at - lease_end);
        assert!(
            (0..=REAPER_INTERVAL_MS + WRITE_SLACK_MS).contains(&overshoot),
            "trial {id} expired {overshoot} ms after its lease ended"
        );
    }
    for id in [kept, beaten] {
        assert_eq!(trial_state(&server, long, id).await, "leased");
    }
    // Telling a still-leased trial after the restart is on time.
    let told = server.tell(long, kept, 1.0).await;
    assert_eq!(told["late"], false);
}
