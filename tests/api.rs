//! Black-box tests of the HTTP API against a real server process.

mod common;

use common::{create_run, create_task, min_jerk, promp_task, raw_task, Server};
use serde_json::{json, Value};

#[tokio::test]
async fn health_readiness_and_metrics() {
    let server = Server::start();
    assert_eq!(server.get("/livez").await.expect(200).text, "ok");
    assert_eq!(server.get("/readyz").await.expect(200).text, "ready");
    server.get("/v1/tasks").await.expect(200);
    let metrics = server.get("/metrics").await.expect(200);
    assert!(metrics.content_type.starts_with("text/plain"));
    assert!(
        metrics.text.contains(
            r#"apprentice_http_requests_total{method="GET",route="/v1/tasks",status="200"} 1"#
        ),
        "{}",
        metrics.text
    );
}

#[tokio::test]
async fn tasks_are_created_read_and_paginated() {
    let server = Server::start();
    let created = server
        .post("/v1/tasks", promp_task())
        .await
        .expect(201)
        .json;
    assert_eq!(created["parameter_dim"], 10);
    assert_eq!(created["metadata"]["robot"], "ur5");
    assert_eq!(created["demonstrations"], 0);
    assert!(created["created_at"].as_str().unwrap().ends_with('Z'));
    let id = created["id"].as_i64().unwrap();
    let fetched = server.get_json(&format!("/v1/tasks/{id}")).await;
    assert_eq!(fetched, created);

    let dmp = server
        .post(
            "/v1/tasks",
            json!({"name": "tetherball", "trajectory": {"dof": 3, "steps": 50, "dt": 0.02},
                   "encoding": {"kind": "dmp", "basis": 5, "alpha_z": 0.5}}),
        )
        .await
        .expect(201)
        .json;
    assert_eq!(dmp["parameter_dim"], 15);
    assert_eq!(dmp["encoding"]["beta"], 6.25);
    create_task(&server, raw_task()).await;

    let first = server.get_json("/v1/tasks?limit=2").await;
    assert_eq!(first["items"].as_array().unwrap().len(), 2);
    let after = first["next_after"].as_i64().expect("a next page");
    let second = server
        .get_json(&format!("/v1/tasks?limit=2&after={after}"))
        .await;
    assert_eq!(second["items"].as_array().unwrap().len(), 1);
    assert_eq!(second["items"][0]["name"], "sphere");
    assert_eq!(second["next_after"], Value::Null);
}

#[tokio::test]
async fn demonstrations_are_encoded_on_upload() {
    let server = Server::start();
    let task = create_task(&server, promp_task()).await;
    let trajectory = min_jerk(&[0.0, 1.0], &[1.0, -1.0], 20);
    let ids = server
        .post(
            &format!("/v1/tasks/{task}/demonstrations"),
            json!({"demonstrations": [
                {"context": [0.5], "trajectory": trajectory, "reward": -0.1, "label": "expert-a"},
                {"context": [0.2], "weights": [0.0, 0.1, 0.2, 0.3, 0.4, 1.0, 0.9, 0.8, 0.7, 0.6]}
            ]}),
        )
        .await
        .expect(201)
        .json;
    assert_eq!(ids["ids"].as_array().unwrap().len(), 2);
    let list = server
        .get_json(&format!("/v1/tasks/{task}/demonstrations"))
        .await;
    let items = list["items"].as_array().unwrap();
    assert_eq!(items.len(), 2);
    let weights: Vec<f64> = serde_json::from_value(items[0]["weights"].clone()).unwrap();
    assert_eq!(weights.len(), 10);
    // ProMP weights of a smooth path lie near the path's values: dof 0 rises 0 → 1.
    assert!(weights[0] < 0.2 && weights[4] > 0.8, "{weights:?}");
    assert_eq!(items[0]["label"], "expert-a");
    assert_eq!(items[1]["weights"][5], 1.0);
    let task_json = server.get_json(&format!("/v1/tasks/{task}")).await;
    assert_eq!(task_json["demonstrations"], 2);
}

#[tokio::test]
async fn ask_tell_loop_with_idempotent_tells() {
    let server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 7}),
    )
    .await;

    let trial = server
        .ask(run, json!({"context": [1.5], "worker": "w1"}))
        .await;
    assert_eq!(trial["state"], "leased");
    assert_eq!(trial["number"], 1);
    assert_eq!(trial["worker"], "w1");
    let weights: Vec<f64> = serde_json::from_value(trial["weights"].clone()).unwrap();
    assert_eq!(weights.len(), 3);
    assert!(weights.iter().all(|w| (-5.0..=5.0).contains(w)));
    let id = trial["id"].as_i64().unwrap();
    assert_eq!(
        server
            .get_json(&format!("/v1/runs/{run}/trials/{id}"))
            .await,
        trial,
        "the ask's answer is what was stored"
    );

    let tell = json!({"reward": -2.5, "success": true, "metadata": {"steps": 3}});
    let told = server
        .post(&format!("/v1/runs/{run}/trials/{id}/tell"), tell.clone())
        .await
        .expect(200)
        .json;
    assert_eq!(told["state"], "completed");
    assert_eq!(told["reward"], -2.5);
    assert_eq!(told["late"], false);
    let again = server
        .post(&format!("/v1/runs/{run}/trials/{id}/tell"), tell)
        .await
        .expect(200)
        .json;
    assert_eq!(again, told, "a repeated tell returns the stored trial");
    server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/tell"),
            json!({"reward": 1.0}),
        )
        .await
        .expect_problem(409);
    server
        .post(
            &format!("/v1/runs/{run}/trials/{id}/fail"),
            json!({"reason": "x"}),
        )
        .await
        .expect_problem(409);

    // A second trial: heartbeat, then fail (idempotent too).
    let second = server.ask(run, json!({"context": [1.0]})).await;
    let second_id = second["id"].as_i64().unwrap();
    assert_eq!(second["number"], 2);
    let lease = server
        .post(
            &format!("/v1/runs/{run}/trials/{second_id}/heartbeat"),
            json!({}),
        )
        .await
        .expect(200)
        .json;
    assert!(
        lease["lease_expires_at"].as_str().unwrap() >= second["lease_expires_at"].as_str().unwrap()
    );
    let failed = server
        .post(
            &format!("/v1/runs/{run}/trials/{second_id}/fail"),
            json!({"reason": "arm fault"}),
        )
        .await
        .expect(200)
        .json;
    assert_eq!(failed["state"], "failed");
    assert_eq!(failed["fail_reason"], "arm fault");
    server
        .post(
            &format!("/v1/runs/{run}/trials/{second_id}/fail"),
            json!({"reason": "arm fault"}),
        )
        .await
        .expect(200);
    server
        .post(
            &format!("/v1/runs/{run}/trials/{second_id}/tell"),
            json!({"reward": 0.0}),
        )
        .await
        .expect_problem(409);
    server
        .post(
            &format!("/v1/runs/{run}/trials/{second_id}/heartbeat"),
            json!({}),
        )
        .await
        .expect_problem(409);

    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(
        summary["trials"],
        json!({"leased": 0, "completed": 1, "failed": 1, "expired": 0})
    );
    assert_eq!(summary["best_reward"], -2.5);
    assert_eq!(summary["best_trial_id"], id);
    assert_eq!(summary["success_rate"], 1.0);
    assert_eq!(summary["seed"], 7);
    assert_eq!(summary["optimizer"]["kind"], "random");

    let completed = server
        .get_json(&format!("/v1/runs/{run}/trials?state=completed"))
        .await;
    assert_eq!(completed["items"].as_array().unwrap().len(), 1);
    let one = server
        .get_json(&format!("/v1/runs/{run}/trials/{id}"))
        .await;
    assert_eq!(one, told);

    // Every transition wrote exactly one event row.
    let pool = server.db_pool().await;
    let events: Vec<(Option<String>, String)> =
        sqlx::query_as("SELECT from_state, to_state FROM trial_events ORDER BY id")
            .fetch_all(&pool)
            .await
            .unwrap();
    let leased = || (None, "leased".to_owned());
    assert_eq!(
        events,
        vec![
            leased(),
            (Some("leased".into()), "completed".into()),
            leased(),
            (Some("leased".into()), "failed".into()),
        ]
    );
}

#[tokio::test]
async fn the_same_seed_gives_the_same_asks() {
    let server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let mut sequences = Vec::new();
    for seed in [11, 11, 12] {
        let run = create_run(
            &server,
            task,
            json!({"optimizer": {"kind": "random"}, "seed": seed}),
        )
        .await;
        let mut weights = Vec::new();
        for _ in 0..3 {
            let trial = server.ask(run, json!({"context": [1.2]})).await;
            weights.push(trial["weights"].clone());
        }
        sequences.push(weights);
    }
    assert_eq!(sequences[0], sequences[1]);
    assert_ne!(sequences[0], sequences[2]);
}

#[tokio::test]
async fn random_without_bounds_samples_the_widened_demonstration_box() {
    let server = Server::start();
    let task = create_task(&server, promp_task()).await;
    // No bounds and no demonstrations: the run cannot know where to sample.
    let fields = server
        .post(
            &format!("/v1/tasks/{task}/runs"),
            json!({"optimizer": {"kind": "random"}}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["optimizer"]);
    let low = vec![0.0; 10];
    let high = vec![1.0; 10];
    server
        .post(
            &format!("/v1/tasks/{task}/demonstrations"),
            json!({"demonstrations": [{"context": [0.1], "weights": low}, {"context": [0.9], "weights": high}]}),
        )
        .await
        .expect(201);
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 3}),
    )
    .await;
    for _ in 0..20 {
        let trial = server
            .ask(run, json!({"context": [0.5], "include_trajectory": true}))
            .await;
        let weights: Vec<f64> = serde_json::from_value(trial["weights"].clone()).unwrap();
        assert!(
            weights.iter().all(|w| (-0.05..=1.05).contains(w)),
            "{weights:?}"
        );
        let trajectory = trial["trajectory"].as_array().expect("trajectory");
        assert_eq!(trajectory.len(), 20);
        assert_eq!(trajectory[0].as_array().unwrap().len(), 2);
    }
}

#[tokio::test]
async fn policy_returns_the_best_trial_at_the_nearest_context() {
    let server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "random"}, "seed": 1}),
    )
    .await;
    server
        .get(&format!("/v1/runs/{run}/policy?context=1.5"))
        .await
        .expect_problem(409);
    let mut trials = Vec::new();
    for (context, reward) in [(1.0, -3.0), (1.0, -1.0), (2.0, -0.5)] {
        let trial = server.ask(run, json!({"context": [context]})).await;
        let id = trial["id"].as_i64().unwrap();
        server.tell(run, id, reward).await;
        trials.push(trial);
    }
    let near_one = server
        .get_json(&format!("/v1/runs/{run}/policy?context=1.1"))
        .await;
    assert_eq!(near_one["trial_id"], trials[1]["id"]);
    assert_eq!(near_one["weights"], trials[1]["weights"]);
    assert_eq!(near_one["observed_reward"], -1.0);
    let near_two = server
        .get_json(&format!("/v1/runs/{run}/policy?context=1.9"))
        .await;
    assert_eq!(near_two["trial_id"], trials[2]["id"]);
    assert_eq!(
        server
            .get(&format!("/v1/runs/{run}/policy?context=nan"))
            .await
            .expect_problem(422),
        ["context[0]"]
    );
    assert_eq!(
        server
            .get(&format!("/v1/runs/{run}/policy?context=3"))
            .await
            .expect_problem(422),
        ["context[0]"]
    );
}

/// Every bad request gets a problem+json with the right status and field, and
/// changes nothing stored.
#[tokio::test]
async fn bad_requests_are_problems_and_change_nothing() {
    let server = Server::start();
    let task = create_task(&server, promp_task()).await;
    let raw = create_task(&server, raw_task()).await;
    let run = create_run(&server, raw, json!({"optimizer": {"kind": "random"}})).await;
    let trial = server
        .post(&format!("/v1/runs/{run}/ask"), json!({"context": [1.5]}))
        .await
        .expect(200)
        .json["id"]
        .as_i64()
        .unwrap();
    let before = server.row_counts().await;

    let demos = format!("/v1/tasks/{task}/demonstrations");
    let tell = format!("/v1/runs/{run}/trials/{trial}/tell");
    let ask = format!("/v1/runs/{run}/ask");
    let runs = format!("/v1/tasks/{raw}/runs");
    let cases: Vec<(&str, String, &str, u16, Option<&str>)> = vec![
        // (method, path, raw JSON body, status, offending field)
        (
            "POST",
            tell.clone(),
            r#"{"reward": NaN}"#,
            422,
            Some("reward"),
        ),
        (
            "POST",
            tell.clone(),
            r#"{"reward": Infinity}"#,
            422,
            Some("reward"),
        ),
        (
            "POST",
            tell.clone(),
            r#"{"reward": -Infinity}"#,
            422,
            Some("reward"),
        ),
        (
            "POST",
            tell.clone(),
            r#"{"reward": 1e999}"#,
            422,
            Some("reward"),
        ),
        (
            "POST",
            tell.clone(),
            r#"{"reward": 1, "extra": true}"#,
            422,
            Some("extra"),
        ),
        ("POST", tell.clone(), r#"{}"#, 422, Some("reward")),
        (
            "POST",
            tell.clone(),
            r#"{"reward": "-1"}"#,
            422,
            Some("reward"),
        ),
        ("POST", tell.clone(), r#"{"reward": 1"#, 400, None),
        ("POST", tell.clone(), r#"not json"#, 400, None),
        (
            "POST",
            format!("/v1/runs/{run}/trials/999999/tell"),
            r#"{"reward": 1}"#,
            404,
            None,
        ),
        (
            "POST",
            "/v1/runs/999999/ask".into(),
            r#"{"context": [1.5]}"#,
            404,
            None,
        ),
        (
            "POST",
            ask.clone(),
            r#"{"context": [1.5, 1.5]}"#,
            422,
            Some("context"),
        ),
        (
            "POST",
            ask.clone(),
            r#"{"context": [2.5]}"#,
            422,
            Some("context[0]"),
        ),
        (
            "POST",
            ask.clone(),
            r#"{"context": []}"#,
            422,
            Some("context"),
        ),
        (
            "POST",
            ask.clone(),
            r#"{"context": [NaN]}"#,
            422,
            Some("context[0]"),
        ),
        (
            "POST",
            demos.clone(),
            r#"{"demonstrations": []}"#,
            422,
            Some("demonstrations"),
        ),
        (
            "POST",
            demos.clone(),
            r#"{"demonstrations": [{"context": [0.5], "weights": [0,0,0,0,0,0,0,0,0,0]},
                                   {"context": [0.5], "weights": [0,0,0]}]}"#,
            422,
            Some("demonstrations[1].weights"),
        ),
        (
            "POST",
            demos.clone(),
            r#"{"demonstrations": [{"context": [0.5], "trajectory": [[0, 0], [1]]}]}"#,
            422,
            Some("demonstrations[0].trajectory[1]"),
        ),
        (
            "POST",
            demos.clone(),
            r#"{"demonstrations": [{"context": [7], "weights": [0,0,0,0,0,0,0,0,0,0]}]}"#,
            422,
            Some("demonstrations[0].context[0]"),
        ),
        (
            "POST",
            demos.clone(),
            r#"{"demonstrations": [{"context": [0.5]}]}"#,
            422,
            Some("demonstrations[0]"),
        ),
        (
            "POST",
            "/v1/tasks/999999/demonstrations".into(),
            r#"{"demonstrations": []}"#,
            404,
            None,
        ),
        (
            "POST",
            "/v1/tasks".into(),
            r#"{"name": "x", "encoding": {"kind": "promp", "basis": 3}}"#,
            422,
            Some("trajectory"),
        ),
        (
            "POST",
            "/v1/tasks".into(),
            r#"{"name": "x", "encoding": {"kind": "spline"}}"#,
            422,
            Some("encoding.kind"),
        ),
        (
            "POST",
            "/v1/tasks".into(),
            r#"{"name": "x", "encoding": {"kind": "raw", "dim": 2}, "bounds": {"lower": [0, 0], "upper": [1]}}"#,
            422,
            Some("bounds.upper"),
        ),
        (
            "POST",
            runs.clone(),
            r#"{"optimizer": {"kind": "random", "sigma": 1}}"#,
            422,
            Some("optimizer.sigma"),
        ),
        (
            "POST",
            runs.clone(),
            r#"{"optimizer": {"kind": "simulated-annealing"}}"#,
            422,
            Some("optimizer.kind"),
        ),
        (
            "POST",
            runs.clone(),
            r#"{"optimizer": {"kind": "random"}, "lease_seconds": 0}"#,
            422,
            Some("lease_seconds"),
        ),
        (
            "POST",
            runs.clone(),
            r#"{"optimizer": {"kind": "random"}, "seed": -1}"#,
            422,
            Some("seed"),
        ),
        (
            "POST",
            runs.clone(),
            r#"{"optimizer": {"kind": "random"}, "space": {"kind": "latent", "model_id": 5}}"#,
            422,
            Some("space.model_id"),
        ),
        (
            "POST",
            format!("/v1/runs/{run}/trials/{trial}/fail"),
            r#"{"reason": ""}"#,
            422,
            Some("reason"),
        ),
        (
            "POST",
            format!("/v1/tasks/{task}/models"),
            r#"{"kind": "pca", "latent_dim": 2}"#,
            422,
            Some("latent_dim"),
        ),
        (
            "POST",
            format!("/v1/tasks/{task}/models"),
            r#"{"kind": "vae", "latent_dim": 2}"#,
            422,
            Some("kind"),
        ),
        (
            "POST",
            format!("/v1/tasks/{task}/models/1/decode"),
            r#"{"latent": [0, 0]}"#,
            404,
            None,
        ),
        ("GET", format!("/v1/tasks/{task}/models/1"), "", 404, None),
        ("GET", "/v1/tasks/abc".into(), "", 400, None),
        ("GET", "/v1/tasks?limit=0".into(), "", 422, Some("limit")),
        ("GET", "/v1/tasks?limit=1001".into(), "", 422, Some("limit")),
        (
            "GET",
            format!("/v1/runs/{run}/trials?state=done"),
            "",
            422,
            Some("state"),
        ),
        ("GET", "/v1/nothing-here".into(), "", 404, None),
        ("DELETE", "/v1/tasks".into(), "", 405, None),
        ("PUT", format!("/v1/runs/{run}/ask"), "", 405, None),
    ];
    for (method, path, body, status, field) in cases {
        let mut request = server
            .http
            .request(method.parse().unwrap(), format!("{}{}", server.base, path));
        if !body.is_empty() {
            request = request
                .header("content-type", "application/json")
                .body(body);
        }
        let response = request.send().await.unwrap();
        let got_status = response.status().as_u16();
        let content_type = response.headers()["content-type"]
            .to_str()
            .unwrap()
            .to_owned();
        let problem: Value = response.json().await.unwrap();
        let case = format!("{method} {path} {body}");
        assert_eq!(got_status, status, "{case}: {problem}");
        assert_eq!(content_type, "application/problem+json", "{case}");
        assert_eq!(problem["status"], status, "{case}");
        assert!(
            problem["type"].as_str().unwrap().starts_with("/problems/"),
            "{case}"
        );
        assert!(!problem["detail"].as_str().unwrap().is_empty(), "{case}");
        if let Some(field) = field {
            let fields: Vec<&str> = problem["errors"]
                .as_array()
                .unwrap_or_else(|| panic!("{case}: no errors in {problem}"))
                .iter()
                .map(|e| e["field"].as_str().unwrap())
                .collect();
            assert!(
                fields.contains(&field),
                "{case}: fields {fields:?}, wanted {field}"
            );
        }
    }

    // Wrong content type and an over-limit body.
    server
        .post_raw(&tell, "text/plain", r#"{"reward": 1}"#)
        .await
        .expect_problem(415);
    let huge = format!(
        r#"{{"reward": 1, "metadata": {{"blob": "{}"}}}}"#,
        "x".repeat(2 << 20)
    );
    server
        .post_raw(&tell, "application/json", huge)
        .await
        .expect_problem(413);

    assert_eq!(
        server.row_counts().await,
        before,
        "a rejected request changed the database"
    );
    // The trial is still leased and can be told normally.
    server.post(&tell, json!({"reward": 0.5})).await.expect(200);
}
