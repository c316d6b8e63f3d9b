//! Restarts, crashes, lease expiry and the SQL views, against real server processes.

mod common;

use std::time::Duration;

use common::{create_run, create_task, raw_task, Server};
use serde_json::json;

#[tokio::test]
async fn everything_survives_a_graceful_restart() {
    let mut server = Server::start();
    let task = create_task(&server, raw_task()).await;
    server
        .post(
            &format!("/v1/tasks/{task}/demonstrations"),
            json!({"demonstrations": [{"context": [1.5], "weights": [0.1, 0.2, 0.3], "reward": -1.0}]}),
        )
        .await
        .expect(201);
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 5}),
    )
    .await;
    let first = server.ask(run, json!({"context": [1.5]})).await;
    let id = first["id"].as_i64().unwrap();
    let told = server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            json!({"reward": -0.25}),
        )
        .await
        .expect(200)
        .json;
    let task_before = server.get_json(&format!("/v1/tasks/{task}")).await;
    let run_before = server.get_json(&format!("/v1/runs/{run}")).await;
    let demos_before = server
        .get_json(&format!("/v1/tasks/{task}/demonstrations"))
        .await;

    let status = server.stop();
    assert!(
        status.success(),
        "SIGTERM must exit cleanly: {status:?}\n{}",
        server.log()
    );
    assert!(server.log().contains("database closed"), "{}", server.log());

    let server = Server::start_with(server.dir(), &[]);
    assert_eq!(
        server.get_json(&format!("/v1/tasks/{task}")).await,
        task_before
    );
    assert_eq!(
        server.get_json(&format!("/v1/runs/{run}")).await,
        run_before
    );
    assert_eq!(
        server
            .get_json(&format!("/v1/tasks/{task}/demonstrations"))
            .await,
        demos_before
    );
    assert_eq!(
        server
            .get_json(&format!("/v1/runs/{run}/trials/{id}"))
            .await,
        told
    );
    // The run continues where it was: trial 2, the same weights as an
    // uninterrupted run with the same seed would give.
    let second = server.ask(run, json!({"context": [1.5]})).await;
    assert_eq!(second["number"], 2);
    let twin = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 5}),
    )
    .await;
    let mut twin_weights = Vec::new();
    for _ in 0..2 {
        twin_weights.push(
            server
                .post(&format!("/v1/runs/{twin}/ask"), json!({"context": [1.5]}))
                .await
                .expect(200)
                .json["weights"]
                .clone(),
        );
    }
    assert_eq!(
        twin_weights,
        vec![first["weights"].clone(), second["weights"].clone()]
    );
}

#[tokio::test]
async fn an_acknowledged_tell_survives_a_crash() {
    let mut server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let run = create_run(&server, task, json!({"optimizer": {"kind": "random"}})).await;
    let mut told = Vec::new();
    for i in 0..20 {
        let trial = server.ask(run, json!({"context": [1.0]})).await;
        let id = trial["id"].as_i64().unwrap();
        server.tell(run, id, f64::from(i)).await;
        told.push(id);
    }
    server.kill();
    let server = Server::start_with(server.dir(), &[]);
    let completed = server
        .get_json(&format!("/v1/runs/{run}/trials?state=completed&limit=1000"))
        .await;
    let ids: Vec<i64> = completed["items"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["id"].as_i64().unwrap())
        .collect();
    assert_eq!(ids, told);
    assert_eq!(
        server
            .get(&format!("/v1/runs/{run}"))
            .await
            .expect(200)
            .json["best_reward"],
        19.0
    );
}

#[tokio::test]
async fn lapsed_leases_expire_and_late_tells_are_flagged() {
    let server = Server::start_with(
        std::sync::Arc::new(tempfile::tempdir().unwrap()),
        &["--reaper-interval-ms", "50"],
    );
    let task = create_task(&server, raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "lease_seconds": 1}),
    )
    .await;
    let trial = server
        .ask(run, json!({"context": [1.0], "worker": "slow"}))
        .await;
    let id = trial["id"].as_i64().unwrap();
    let kept = server
        .post(&format!("/v1/runs/{run}/ask"), json!({"context": [1.0]}))
        .await
        .expect(200)
        .json["id"]
        .as_i64()
        .unwrap();
    // Keep the second trial alive with heartbeats while the first lapses.
    let mut state = String::new();
    for _ in 0..60 {
        tokio::time::sleep(Duration::from_millis(100)).await;
        server
            .post(
                &format!("/v1/runs/{run}/trials/{kept}/heartbeat"),
                json!({}),
            )
            .await
            .expect(200);
        state = server
            .get(&format!("/v1/runs/{run}/trials/{id}"))
            .await
            .expect(200)
            .json["state"]
            .as_str()
            .unwrap()
            .to_owned();
        if state == "expired" {
            break;
        }
    }
    assert_eq!(state, "expired");
    assert_eq!(
        server
            .get(&format!("/v1/runs/{run}/trials/{kept}"))
            .await
            .expect(200)
            .json["state"],
        "leased"
    );
    server
        .post(&format!("/v1/runs/{run}/trials/{id}/heartbeat"), json!({}))
        .await
        .expect_problem(409);
    let late = server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            json!({"reward": 1.0}),
        )
        .await
        .expect(200)
        .json;
    assert_eq!(late["state"], "completed");
    assert_eq!(late["late"], true);
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["late_tells"], 1);
    let pool = server.db_pool().await;
    let events: Vec<(Option<String>, String)> = sqlx::query_as(
        "SELECT from_state, to_state FROM trial_events WHERE trial_id = ? ORDER BY id",
    )
    .bind(id)
    .fetch_all(&pool)
    .await
    .unwrap();
    assert_eq!(
        events,
        vec![
            (None, "leased".to_owned()),
            (Some("leased".into()), "expired".into()),
            (Some("expired".into()), "completed".into()),
        ]
    );
    let metrics = server.get("/metrics").await.expect(200).text;
    assert!(
        metrics.contains(r#"apprentice_trial_events_total{event="expired"} 1"#),
        "{metrics}"
    );
    assert!(
        metrics.contains(r#"apprentice_trial_events_total{event="told_late"} 1"#),
        "{metrics}"
    );
}

#[tokio::test]
async fn views_summarize_trials_and_learning_curves() {
    let server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let run = create_run(&server, task, json!({"optimizer": {"kind": "random"}})).await;
    for reward in [-3.0, -1.0, -2.0, 0.5, -4.0] {
        let trial = server.ask(run, json!({"context": [1.0]})).await;
        let id = trial["id"].as_i64().unwrap();
        server.tell(run, id, reward).await;
    }
    server
        .post(&format!("/v1/runs/{run}/ask"), json!({"context": [1.0]}))
        .await
        .expect(200);
    let pool = server.db_pool().await;
    let curve: Vec<(i64, f64, f64)> = sqlx::query_as(
        "SELECT trial_number, reward, best_so_far FROM learning_curve WHERE run_id = ? ORDER BY trial_number",
    )
    .bind(run)
    .fetch_all(&pool)
    .await
    .unwrap();
    assert_eq!(
        curve,
        vec![
            (1, -3.0, -3.0),
            (2, -1.0, -1.0),
            (3, -2.0, -1.0),
            (4, 0.5, 0.5),
            (5, -4.0, 0.5)
        ]
    );
    let summary: Vec<(String, String, i64)> = sqlx::query_as(
        "SELECT task_name, state, count(*) FROM trial_summary WHERE run_id = ? GROUP BY state ORDER BY state",
    )
    .bind(run)
    .fetch_all(&pool)
    .await
    .unwrap();
    assert_eq!(
        summary,
        vec![
            ("sphere".into(), "completed".into(), 5),
            ("sphere".into(), "leased".into(), 1)
        ]
    );
}

#[tokio::test]
async fn migrate_prepares_a_database_file() {
    let dir = tempfile::tempdir().unwrap();
    let db = dir.path().join("fresh.db");
    let output = std::process::Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(["migrate", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    assert!(output.status.success(), "{output:?}");
    // One per file of migrations/ (so a branch adding one needs no edit here).
    let migrations = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/migrations"))
        .unwrap()
        .filter(|e| e.as_ref().unwrap().path().extension() == Some("sql".as_ref()))
        .count();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains(&format!("{migrations} migrations applied")),
        "{stdout}"
    );
    let again = std::process::Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(["migrate", "--db"])
        .arg(&db)
        .output()
        .unwrap();
    assert!(again.status.success(), "migrate is idempotent: {again:?}");
}
