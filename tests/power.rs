//! `power` (episodic PoWER) over HTTP: a run learns a raw 2-parameter task,
//! updates happen on tells, the settings and the rewards its transform cannot
//! make positive are refused with their field named and nothing stored.

mod common;

use common::{create_run, create_task, Server};
use serde_json::{json, Value};

fn task() -> Value {
    json!({"name": "power-target", "encoding": {"kind": "raw", "dim": 2}})
}

/// Negative squared distance to (1, −2).
fn reward(weights: &Value) -> f64 {
    let w: Vec<f64> = serde_json::from_value(weights.clone()).expect("numbers");
    -((w[0] - 1.0).powi(2) + (w[1] + 2.0).powi(2))
}

fn distance_to_target(weights: &Value) -> f64 {
    (-reward(weights)).sqrt()
}

#[tokio::test]
async fn a_power_run_updates_on_tells_and_approaches_the_target() {
    let server = Server::start();
    let task = create_task(&server, task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "power", "mean": [0, 0], "sigma": 1.0,
                             "samples_per_update": 2, "adapt_variance": true,
                             "reward_transform": {"kind": "exp", "scale": 2.0}},
               "seed": 5}),
    )
    .await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["optimizer"]["kind"], "power");
    assert_eq!(summary["optimizer"]["best"], 10);
    assert_eq!(summary["optimizer"]["reward_transform"]["kind"], "exp");
    assert_eq!(summary["generation"], 0);
    let start =
        distance_to_target(&server.get_json(&format!("/v1/runs/{run}/policy")).await["weights"]);
    // One tell of a generation of two does not update; the second does.
    for told in 1..=2 {
        let trial = server.ask(run, json!({})).await;
        server
            .tell(
                run,
                trial["id"].as_i64().unwrap(),
                reward(&trial["weights"]),
            )
            .await;
        let summary = server.get_json(&format!("/v1/runs/{run}")).await;
        assert_eq!(summary["generation"], told / 2, "{summary}");
    }
    for _ in 0..148 {
        let trial = server.ask(run, json!({})).await;
        server
            .tell(
                run,
                trial["id"].as_i64().unwrap(),
                reward(&trial["weights"]),
            )
            .await;
    }
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["generation"], 75, "{summary}");
    assert_eq!(summary["telemetry"]["generation"], 75);
    assert!(summary["telemetry"]["kl"].as_f64().is_some(), "{summary}");
    let end =
        distance_to_target(&server.get_json(&format!("/v1/runs/{run}/policy")).await["weights"]);
    assert!(end < 0.2 * start, "distance {start} -> {end}");
}

#[tokio::test]
async fn power_settings_and_unusable_rewards_are_refused_with_nothing_stored() {
    let server = Server::start();
    let task = create_task(&server, task()).await;
    let before = server.row_counts().await;
    for (optimizer, field) in [
        (json!({"kind": "power", "best": 0}), "optimizer.best"),
        (
            json!({"kind": "power", "samples_per_update": 0}),
            "optimizer.samples_per_update",
        ),
        (
            json!({"kind": "power", "variance_best": 1}),
            "optimizer.variance_best",
        ),
        (
            json!({"kind": "power", "variance_bounds": [0.5, 0.9]}),
            "optimizer.variance_bounds",
        ),
        (
            json!({"kind": "power", "reward_transform": {"kind": "exp", "scale": 0}}),
            "optimizer.reward_transform.scale",
        ),
        (
            json!({"kind": "power", "reward_transform": {"kind": "log"}}),
            "optimizer.reward_transform.kind",
        ),
        (
            json!({"kind": "power", "mean": [0, 0, 0]}),
            "optimizer.mean",
        ),
        (json!({"kind": "power", "sigma": 0}), "optimizer.sigma"),
        (json!({"kind": "power", "epsilon": 1}), "optimizer.epsilon"),
    ] {
        let fields = server
            .post(
                &format!("/v1/tasks/{task}/runs"),
                json!({"optimizer": optimizer}),
            )
            .await
            .expect_problem(422);
        assert!(
            fields.iter().any(|f| f == field),
            "{optimizer}: fields {fields:?}, wanted {field}"
        );
    }
    assert_eq!(server.row_counts().await, before);
    // Without a transform, PoWER needs positive rewards: a tell of r ≤ 0 is
    // refused and the trial stays leased.
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "power", "mean": [0, 0]}, "seed": 1}),
    )
    .await;
    let trial = server.ask(run, json!({})).await;
    let id = trial["id"].as_i64().unwrap();
    let before = server.row_counts().await;
    let fields = server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            json!({"reward": -1.0}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["reward"]);
    assert_eq!(server.row_counts().await, before);
    // Zero is not positive either.
    let fields = server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            json!({"reward": 0.0}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["reward"]);
    assert_eq!(server.row_counts().await, before);
    let trial = server
        .get_json(&format!("/v1/runs/{run}/trials/{id}"))
        .await;
    assert_eq!(trial["state"], "leased", "{trial}");
    server.tell(run, id, 0.5).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["generation"], 1);
}
