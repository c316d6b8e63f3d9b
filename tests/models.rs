//! Latent models over HTTP: background fits with status and progress, the
//! fitted points and summary, decode, latent-space runs end to end, validation,
//! and a restart during a fit.

mod common;

use std::time::{Duration, Instant};

use common::{create_run, create_task, Server};
use serde_json::{json, Value};

/// A 3-dof ProMP task with 8 basis functions (D = 24) and two context values.
fn reaching_task() -> Value {
    json!({
        "name": "reach-2d-context",
        "context": [{"name": "goal_x", "lower": 0.0, "upper": 1.0},
                    {"name": "goal_y", "lower": 0.0, "upper": 1.0}],
        "trajectory": {"dof": 3, "steps": 30, "dt": 0.02},
        "encoding": {"kind": "promp", "basis": 8}
    })
}

/// `n` demonstrations: smooth reaches whose shape depends on the context and on
/// a hidden style variable (so a latent dimension has something to find).
fn demonstrations(n: usize) -> Vec<Value> {
    (0..n)
        .map(|i| {
            let gx = (i % 7) as f64 / 6.0;
            let gy = (i % 5) as f64 / 4.0;
            let style = ((i * 37) % 11) as f64 / 10.0 - 0.5;
            let trajectory: Vec<Vec<f64>> = (0..30)
                .map(|t| {
                    let u = t as f64 / 29.0;
                    let bump = (std::f64::consts::PI * u).sin();
                    vec![gx * u + 0.2 * style * bump, gy * u, 0.3 * bump * (1.0 + style)]
                })
                .collect();
            json!({"context": [gx, gy], "trajectory": trajectory, "reward": -((gx - 0.5).powi(2) + style * style)})
        })
        .collect()
}

async fn upload(server: &Server, task: i64, n: usize) {
    server.add_demonstrations(task, demonstrations(n)).await;
}

#[tokio::test]
async fn models_fit_in_the_background_and_latent_runs_work_end_to_end() {
    let server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 30).await;
    for (kind, body) in [
        ("pca", json!({"kind": "pca", "latent_dim": 2})),
        (
            "gplvm",
            json!({"kind": "gplvm", "latent_dim": 2, "max_iters": 60}),
        ),
        (
            "cgplvm",
            json!({"kind": "cgplvm", "latent_dim": 2, "kernel": "product", "max_iters": 60}),
        ),
        (
            "sparse cgplvm",
            json!({"kind": "cgplvm", "latent_dim": 2, "inducing": 12, "max_iters": 60}),
        ),
    ] {
        let created = server
            .post(&format!("/v1/tasks/{task}/models"), body)
            .await
            .expect(202)
            .json;
        assert!(created["status"] == "queued", "{created}");
        let model = server
            .finished_model(task, created["id"].as_i64().unwrap())
            .await;
        assert_eq!(model["status"], "ready", "{kind}: {model}");
        assert!(model["log_likelihood"].is_f64(), "{kind}: {model}");
        let latent = model["latent"].as_array().expect("latent points");
        assert_eq!(latent.len(), 30, "{kind}");
        assert!(latent.iter().all(|p| p.as_array().unwrap().len() == 2));
        let summary = &model["summary"];
        assert_eq!(
            summary["relevance"].as_array().unwrap().len(),
            2,
            "{kind}: {summary}"
        );
        assert!(
            summary["weights_rmse"].as_f64().unwrap() < 0.5,
            "{kind}: {summary}"
        );
        assert!(
            summary["trajectory_rmse"].as_f64().unwrap() < 0.2,
            "{kind}: {summary}"
        );
        let id = model["id"].as_i64().unwrap();

        let decoded = server
            .post(
                &format!("/v1/tasks/{task}/models/{id}/decode"),
                json!({"latent": latent[0], "context": [0.0, 0.0]}),
            )
            .await
            .expect(200)
            .json;
        assert_eq!(decoded["weights"].as_array().unwrap().len(), 24, "{kind}");
        assert_eq!(
            decoded["trajectory"].as_array().unwrap().len(),
            30,
            "{kind}"
        );
        let fields = server
            .post(
                &format!("/v1/tasks/{task}/models/{id}/decode"),
                json!({"latent": [0.0], "context": [0.0, 0.0]}),
            )
            .await
            .expect_problem(422);
        assert_eq!(fields, ["latent"], "{kind}");

        for optimizer in ["bo-ucb", "ccmaes"] {
            let run = create_run(
                &server,
                task,
                json!({"optimizer": {"kind": optimizer}, "space": {"kind": "latent", "model_id": id}, "seed": 3}),
            )
            .await;
            for i in 0..6 {
                let trial = server
                    .ask(
                        run,
                        json!({"context": [0.5, 0.1 * f64::from(i)], "include_trajectory": true}),
                    )
                    .await;
                assert_eq!(
                    trial["latent"].as_array().unwrap().len(),
                    2,
                    "{kind}/{optimizer}: {trial}"
                );
                assert_eq!(trial["weights"].as_array().unwrap().len(), 24);
                let trajectory = trial["trajectory"].as_array().unwrap();
                assert_eq!(trajectory.len(), 30);
                assert_eq!(trajectory[0].as_array().unwrap().len(), 3);
                server
                    .tell(run, trial["id"].as_i64().unwrap(), -(i as f64))
                    .await;
            }
            let policy = server
                .get_json(&format!("/v1/runs/{run}/policy?context=0.5,0.5"))
                .await;
            assert_eq!(policy["latent"].as_array().unwrap().len(), 2, "{policy}");
            assert_eq!(policy["weights"].as_array().unwrap().len(), 24);
        }
    }
}

#[tokio::test]
async fn bad_model_requests_are_refused_and_change_nothing() {
    let server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 4).await;
    let before = server.row_counts().await;
    for (body, field) in [
        (json!({"kind": "tsne", "latent_dim": 2}), "kind"),
        (json!({"kind": "pca", "latent_dim": 0}), "latent_dim"),
        (json!({"kind": "pca", "latent_dim": 4}), "latent_dim"),
        (
            json!({"kind": "pca", "latent_dim": 2, "kernel": "product"}),
            "kernel",
        ),
        (
            json!({"kind": "cgplvm", "latent_dim": 2, "kernel": "sum"}),
            "kernel",
        ),
        (
            json!({"kind": "gplvm", "latent_dim": 2, "max_iters": 0}),
            "max_iters",
        ),
        (
            json!({"kind": "gplvm", "latent_dim": 2, "inducing": 0}),
            "inducing",
        ),
        (
            json!({"kind": "cgplvm", "latent_dim": 2, "inducing": 5}),
            "inducing",
        ),
        (
            json!({"kind": "pca", "latent_dim": 2, "inducing": 2}),
            "inducing",
        ),
        (
            json!({"kind": "pca", "latent_dim": 2, "margin": -1}),
            "margin",
        ),
    ] {
        let fields = server
            .post(&format!("/v1/tasks/{task}/models"), body.clone())
            .await
            .expect_problem(422);
        assert!(fields.iter().any(|f| f == field), "{body}: {fields:?}");
    }
    assert_eq!(server.row_counts().await, before);
    server
        .post(
            &format!("/v1/tasks/{task}/models/99/decode"),
            json!({"latent": [0.0], "context": [0.0, 0.0]}),
        )
        .await
        .expect_problem(404);
}

/// A model whose fit is under way: polls until its fit has made iterations
/// (a 120 s deadline) and returns the model.
async fn fitting_model(server: &Server, task: i64, id: i64) -> Value {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let model = server
            .get_json(&format!("/v1/tasks/{task}/models/{id}"))
            .await;
        if model["status"] == "fitting" && model["iterations"].as_i64().unwrap() > 0 {
            return model;
        }
        assert!(
            matches!(model["status"].as_str(), Some("queued" | "fitting")),
            "the fit ended before it could be interrupted: {model}"
        );
        assert!(Instant::now() < deadline, "the fit did not start: {model}");
        tokio::time::sleep(Duration::from_millis(20)).await; // poll interval
    }
}

// Before the fit queue a restart failed the interrupted fit; now the queued row
// carries its fit, so the restarted server fits it again and it finishes.
#[tokio::test]
async fn a_fit_killed_mid_way_is_fitted_again_after_the_restart_on_its_demonstrations() {
    let mut server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 120).await;
    let created = server
        .post(
            &format!("/v1/tasks/{task}/models"),
            json!({"kind": "cgplvm", "latent_dim": 3, "max_iters": KILLED_FIT_ITERS}),
        )
        .await
        .expect(202)
        .json;
    let id = created["id"].as_i64().unwrap();
    // A run on a model that is not ready is a conflict.
    server
        .post(
            &format!("/v1/tasks/{task}/runs"),
            json!({"optimizer": {"kind": "bo-ucb"}, "space": {"kind": "latent", "model_id": id}}),
        )
        .await
        .expect_problem(409);
    fitting_model(&server, task, id).await;
    server.kill();
    let server = Server::start_with(server.dir(), &[]);
    // Demonstrations added after the model was queued are not in its fit.
    upload(&server, task, 5).await;
    let model = server.finished_model(task, id).await;
    assert_eq!(model["status"], "ready", "{model}");
    assert_eq!(model["summary"]["demonstrations"], 120, "{model}");
    assert!(
        server
            .log()
            .contains("fits whose server stopped went back to the queue"),
        "{}",
        server.log()
    );
}

/// The L-BFGS cap of the fit the restart test kills: long enough to be caught
/// mid-fit, short enough to finish after the restart.
const KILLED_FIT_ITERS: u32 = 150;

#[tokio::test]
async fn a_stored_state_of_an_unknown_format_version_is_refused_as_an_internal_error() {
    let mut server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 10).await;
    let created = server
        .post(
            &format!("/v1/tasks/{task}/models"),
            json!({"kind": "pca", "latent_dim": 2}),
        )
        .await
        .expect(202)
        .json;
    let id = created["id"].as_i64().unwrap();
    assert_eq!(server.finished_model(task, id).await["status"], "ready");
    server.stop();
    let db = server.db.clone();
    let pool =
        sqlx::SqlitePool::connect_with(sqlx::sqlite::SqliteConnectOptions::new().filename(&db))
            .await
            .unwrap();
    let version: i64 = sqlx::query_scalar("SELECT state_format_version FROM models WHERE id = ?")
        .bind(id)
        .fetch_one(&pool)
        .await
        .unwrap();
    assert_eq!(version, 1);
    sqlx::query("UPDATE models SET state_format_version = 99 WHERE id = ?")
        .bind(id)
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let server = Server::start_with(server.dir(), &[]);
    server
        .get(&format!("/v1/tasks/{task}/models/{id}"))
        .await
        .expect_problem(500);
    assert!(
        server.log().contains("state format 99"),
        "the log names the version: {}",
        server.log()
    );
}

/// A 4-dof DMP task with 6 basis functions (D = 24): the reaching
/// demonstrations plus a fourth dof that mirrors the first.
fn dmp_task() -> Value {
    json!({
        "name": "reach-dmp",
        "context": [{"name": "goal_x", "lower": 0.0, "upper": 1.0},
                    {"name": "goal_y", "lower": 0.0, "upper": 1.0}],
        "trajectory": {"dof": 4, "steps": 30, "dt": 0.02},
        "encoding": {"kind": "dmp", "basis": 6}
    })
}

fn dmp_demonstrations(n: usize) -> Vec<Value> {
    demonstrations(n)
        .into_iter()
        .map(|mut d| {
            let trajectory: Vec<Value> = d["trajectory"]
                .as_array()
                .unwrap()
                .iter()
                .map(|row| {
                    let x = row[0].as_f64().unwrap();
                    json!([row[0], row[1], row[2], -x])
                })
                .collect();
            d["trajectory"] = json!(trajectory);
            d
        })
        .collect()
}

#[tokio::test]
async fn eigenforce_libraries_fit_summarize_decode_and_run() {
    let server = Server::start();
    let task = create_task(&server, dmp_task()).await;
    server
        .add_demonstrations(task, dmp_demonstrations(30))
        .await;
    for (body, groups) in [
        (json!({"kind": "eigenforce", "latent_dim": 3}), 1),
        (
            json!({"kind": "eigenforce", "latent_dim": 4, "structure": "independent", "samples": 50, "center": false}),
            4,
        ),
        (
            json!({"kind": "eigenforce", "latent_dim": 4, "structure": {"groups": [[0, 3], [1, 2]]}}),
            2,
        ),
    ] {
        let created = server
            .post(&format!("/v1/tasks/{task}/models"), body.clone())
            .await
            .expect(202)
            .json;
        let id = created["id"].as_i64().unwrap();
        let model = server.finished_model(task, id).await;
        assert_eq!(model["status"], "ready", "{body}: {model}");
        let q = body["latent_dim"].as_u64().unwrap() as usize;
        let summary = &model["summary"];
        let spectra = summary["spectra"].as_array().expect("spectra");
        assert_eq!(spectra.len(), groups, "{summary}");
        for s in spectra {
            assert_eq!(s["components"], q / groups);
            let ratios: Vec<f64> =
                serde_json::from_value(s["explained_variance_ratio"].clone()).unwrap();
            assert!((ratios.iter().sum::<f64>() - 1.0).abs() < 1e-9, "{s}");
            assert_eq!(ratios.len(), s["singular_values"].as_array().unwrap().len());
        }
        assert_eq!(summary["relevance"].as_array().unwrap().len(), q);
        assert!(
            summary["trajectory_rmse"].as_f64().unwrap() < 0.1,
            "{body}: {summary}"
        );
        let latent = model["latent"].as_array().unwrap();
        let decoded = server
            .post(
                &format!("/v1/tasks/{task}/models/{id}/decode"),
                json!({"latent": latent[0], "context": [0.0, 0.0]}),
            )
            .await
            .expect(200)
            .json;
        assert_eq!(decoded["weights"].as_array().unwrap().len(), 24);
        assert_eq!(decoded["trajectory"].as_array().unwrap().len(), 30);
        let run = create_run(
            &server,
            task,
            json!({"optimizer": {"kind": "bo-ucb"}, "space": {"kind": "latent", "model_id": id}, "seed": 5}),
        )
        .await;
        for i in 0..4 {
            let trial = server
                .ask(
                    run,
                    json!({"context": [0.5, 0.2], "include_trajectory": true}),
                )
                .await;
            assert_eq!(trial["latent"].as_array().unwrap().len(), q, "{trial}");
            assert_eq!(trial["weights"].as_array().unwrap().len(), 24);
            let trajectory = trial["trajectory"].as_array().unwrap();
            assert_eq!(trajectory[0].as_array().unwrap().len(), 4);
            server
                .tell(run, trial["id"].as_i64().unwrap(), -(i as f64))
                .await;
        }
    }
}

#[tokio::test]
async fn bad_eigenforce_requests_are_refused_and_change_nothing() {
    let server = Server::start();
    let promp = create_task(&server, reaching_task()).await;
    upload(&server, promp, 6).await;
    let dmp = create_task(&server, dmp_task()).await;
    // Six demonstrations that are two distinct ones: centred rank 1.
    let two = dmp_demonstrations(2);
    let six: Vec<Value> = (0..6).map(|i| two[i % 2].clone()).collect();
    server.add_demonstrations(dmp, six).await;
    let before = server.row_counts().await;
    for (task, body, field) in [
        (
            promp,
            json!({"kind": "eigenforce", "latent_dim": 2}),
            "kind",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 2}),
            "latent_dim",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 3, "center": false}),
            "latent_dim",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 3, "structure": "independent"}),
            "latent_dim",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 2, "structure": {"groups": [[0, 1], []]}}),
            "structure.groups[1]",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 2, "structure": {"groups": [[0, 1], [1, 2, 3]]}}),
            "structure.groups[1][0]",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 2, "structure": {"groups": [[0, 1], [2, 7]]}}),
            "structure.groups[1][1]",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 2, "structure": {"groups": [[0, 1], [2]]}}),
            "structure.groups",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 1, "structure": "pairs"}),
            "structure",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 1, "samples": 3}),
            "samples",
        ),
        (
            dmp,
            json!({"kind": "eigenforce", "latent_dim": 1, "max_iters": 3}),
            "max_iters",
        ),
        (
            dmp,
            json!({"kind": "pca", "latent_dim": 1, "center": true}),
            "center",
        ),
    ] {
        let fields = server
            .post(&format!("/v1/tasks/{task}/models"), body.clone())
            .await
            .expect_problem(422);
        assert!(fields.iter().any(|f| f == field), "{body}: {fields:?}");
    }
    assert_eq!(server.row_counts().await, before);
    // Within the rank the same data fit.
    server
        .post(
            &format!("/v1/tasks/{dmp}/models"),
            json!({"kind": "eigenforce", "latent_dim": 2, "center": false}),
        )
        .await
        .expect(202);
}

#[tokio::test]
async fn eigenforce_fits_over_the_budget_are_refused_with_nothing_stored() {
    let server = Server::start_with(
        std::sync::Arc::new(tempfile::tempdir().unwrap()),
        &["--max-fit-seconds", "0.01"],
    );
    let task = create_task(&server, dmp_task()).await;
    server.add_demonstrations(task, dmp_demonstrations(6)).await;
    let path = format!("/v1/tasks/{task}/models");
    // T = 100 forcing samples: a few hundred thousand operations. T = 10,000:
    // Φ⁺ and the eigenforces cost ~10⁹, over 0.01 s at 1 GFLOP/s.
    server
        .post(&path, json!({"kind": "eigenforce", "latent_dim": 2}))
        .await
        .expect(202);
    let before = server.row_counts().await;
    let refused = server
        .post(
            &path,
            json!({"kind": "eigenforce", "latent_dim": 2, "samples": 10_000}),
        )
        .await;
    let detail = refused.json["detail"]
        .as_str()
        .unwrap_or_default()
        .to_owned();
    assert_eq!(refused.expect_problem(422), ["samples"]);
    assert!(detail.contains("--max-fit-seconds"), "{detail}");
    assert_eq!(server.row_counts().await, before);
}

/// The `vtae` options for a short fit on the 30 demonstrations of the
/// reaching task (F = 30 steps × 3 dof = 90).
fn vtae_request(variant: &str, epochs: u32) -> Value {
    json!({"kind": "vtae", "latent_dim": 2, "variant": variant, "epochs": epochs,
           "batch_size": 8, "learning_rate": 0.003, "seed": 4})
}

#[tokio::test]
async fn vtae_models_fit_trajectories_decode_through_the_encoding_and_host_runs() {
    let mut server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 30).await;
    for variant in ["vtae", "vae"] {
        let created = server
            .post(
                &format!("/v1/tasks/{task}/models"),
                vtae_request(variant, 150),
            )
            .await
            .expect(202)
            .json;
        let model = server
            .finished_model(task, created["id"].as_i64().unwrap())
            .await;
        assert_eq!(model["status"], "ready", "{variant}: {model}");
        assert_eq!(model["kind"], "vtae");
        assert_eq!(model["iterations"], 150, "one step per epoch: {model}");
        assert!(
            model["log_likelihood"].as_f64().unwrap() < 0.0,
            "−loss: {model}"
        );
        let latent = model["latent"].as_array().expect("latent points");
        assert_eq!(latent.len(), 30);
        let summary = &model["summary"];
        assert!(
            summary["trajectory_rmse"].as_f64().unwrap() < 0.2,
            "{variant}: {summary}"
        );
        let id = model["id"].as_i64().unwrap();
        let decoded = server
            .post(
                &format!("/v1/tasks/{task}/models/{id}/decode"),
                json!({"latent": latent[3], "context": [0.0, 0.0]}),
            )
            .await
            .expect(200)
            .json;
        assert_eq!(decoded["weights"].as_array().unwrap().len(), 24);
        assert_eq!(decoded["trajectory"].as_array().unwrap().len(), 30);
        for optimizer in ["bo-ucb", "creps"] {
            let run = create_run(
                &server,
                task,
                json!({"optimizer": {"kind": optimizer}, "space": {"kind": "latent", "model_id": id}, "seed": 3}),
            )
            .await;
            for i in 0..4 {
                let trial = server
                    .ask(run, json!({"context": [0.5, 0.2 * f64::from(i)]}))
                    .await;
                assert_eq!(trial["latent"].as_array().unwrap().len(), 2, "{trial}");
                assert_eq!(trial["weights"].as_array().unwrap().len(), 24);
                server
                    .tell(run, trial["id"].as_i64().unwrap(), -(i as f64))
                    .await;
            }
        }
    }
    // Progress while fitting: epochs and −loss before the fit is done.
    let created = server
        .post(
            &format!("/v1/tasks/{task}/models"),
            vtae_request("vtae", 100_000),
        )
        .await
        .expect(202)
        .json;
    let id = created["id"].as_i64().unwrap();
    let started = Instant::now();
    loop {
        let model = server
            .get_json(&format!("/v1/tasks/{task}/models/{id}"))
            .await;
        assert!(
            model["status"] == "fitting" || model["status"] == "queued",
            "{model}"
        );
        if model["iterations"].as_i64().unwrap() > 0 {
            let loss = model["loss"].as_f64().unwrap();
            assert!(loss > 0.0, "{model}");
            assert_eq!(model["log_likelihood"].as_f64().unwrap(), -loss, "{model}");
            let kl = model["kl"].as_f64().unwrap();
            assert!(kl.is_finite() && kl >= 0.0 && kl < loss / 0.1, "{model}");
            break;
        }
        assert!(started.elapsed() < Duration::from_secs(60), "{model}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // A graceful shutdown stops the fit (100000 epochs would take many
    // minutes) and gives it back to the queue (before the fit queue it was
    // recorded failed): the next start fits it again.
    let status = server.stop();
    assert!(status.success(), "{status:?}: {}", server.log());
    assert!(
        server
            .log()
            .contains("shutdown: the fit went back to the queue"),
        "{}",
        server.log()
    );
    let server = Server::start_with(server.dir(), &[]);
    let model = server
        .get_json(&format!("/v1/tasks/{task}/models/{id}"))
        .await;
    assert!(
        model["status"] == "queued" || model["status"] == "fitting",
        "{model}"
    );
    assert_eq!(model["error"], Value::Null, "{model}");
}

#[tokio::test]
async fn vtae_fits_are_bit_reproducible_given_their_seed() {
    let server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 30).await;
    let mut fits = Vec::new();
    for seed in [4, 4, 5] {
        let mut body = vtae_request("vtae", 30);
        body["seed"] = json!(seed);
        let created = server
            .post(&format!("/v1/tasks/{task}/models"), body)
            .await
            .expect(202)
            .json;
        let model = server
            .finished_model(task, created["id"].as_i64().unwrap())
            .await;
        assert_eq!(model["status"], "ready", "{model}");
        let decoded = server
            .post(
                &format!("/v1/tasks/{task}/models/{}/decode", model["id"]),
                json!({"latent": [0.3, -0.2], "context": [0.0, 0.0]}),
            )
            .await
            .expect(200)
            .json;
        fits.push((
            model["latent"].clone(),
            model["log_likelihood"].clone(),
            decoded["weights"].clone(),
        ));
    }
    // Same seed: the same bits (JSON numbers round-trip f64 exactly).
    assert_eq!(fits[0], fits[1]);
    // Another seed: another network.
    assert_ne!(fits[0].0, fits[2].0);
    assert_ne!(fits[0].2, fits[2].2);
}

#[tokio::test]
async fn bad_vtae_requests_are_refused_and_change_nothing() {
    let server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 12).await;
    let raw = create_task(
        &server,
        json!({"name": "raw", "encoding": {"kind": "raw", "dim": 24}}),
    )
    .await;
    server
        .post(
            &format!("/v1/tasks/{raw}/demonstrations"),
            json!({"demonstrations": (0..20).map(|i| json!({"weights": vec![f64::from(i) * 0.1; 24]})).collect::<Vec<_>>()}),
        )
        .await
        .expect(201);
    let before = server.row_counts().await;
    let vtae = |extra: Value| {
        let mut body = json!({"kind": "vtae", "latent_dim": 2, "batch_size": 8});
        for (k, v) in extra.as_object().unwrap() {
            body[k] = v.clone();
        }
        body
    };
    for (t, body, field) in [
        (task, vtae(json!({"beta": -0.5})), "beta"),
        (task, vtae(json!({"epochs": 0})), "epochs"),
        (task, vtae(json!({"batch_size": 13})), "batch_size"),
        (task, vtae(json!({"batch_size": 0})), "batch_size"),
        (task, vtae(json!({"learning_rate": 0.0})), "learning_rate"),
        (task, vtae(json!({"adam_beta1": 1.5})), "adam_beta1"),
        (task, vtae(json!({"variant": "gan"})), "variant"),
        (task, vtae(json!({"max_iters": 50})), "max_iters"),
        (task, json!({"kind": "vtae", "latent_dim": 2}), "batch_size"),
        (task, vtae(json!({"latent_dim": 91})), "latent_dim"),
        (
            task,
            json!({"kind": "pca", "latent_dim": 2, "beta": 0.1}),
            "beta",
        ),
        (raw, vtae(json!({})), "kind"),
    ] {
        let fields = server
            .post(&format!("/v1/tasks/{t}/models"), body.clone())
            .await
            .expect_problem(422);
        assert!(fields.iter().any(|f| f == field), "{body}: {fields:?}");
    }
    // A trajectory with a value that is not a finite f64 never reaches a fit.
    let mut bad = demonstrations(1);
    bad[0]["trajectory"][3][1] = json!("__NONFINITE__");
    let body = serde_json::to_string(&json!({ "demonstrations": bad }))
        .unwrap()
        .replace("\"__NONFINITE__\"", "1e999");
    let fields = server
        .post_raw(
            &format!("/v1/tasks/{task}/demonstrations"),
            "application/json",
            body,
        )
        .await
        .expect_problem(422);
    assert!(
        fields.iter().any(|f| f.starts_with("demonstrations")),
        "{fields:?}"
    );
    assert_eq!(server.row_counts().await, before);
}

/// Per latent dimension, the (lower, upper) of the points' mean ± 1 s.d.
fn spread_box(points: &[Value]) -> Vec<(f64, f64)> {
    let n = points.len() as f64;
    (0..points[0].as_array().unwrap().len())
        .map(|k| {
            let x: Vec<f64> = points.iter().map(|p| p[k].as_f64().unwrap()).collect();
            let mean = x.iter().sum::<f64>() / n;
            let sd = (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt();
            (mean - sd, mean + sd)
        })
        .collect()
}

#[tokio::test]
async fn a_latent_run_searches_the_latent_points_spread_unless_given_a_box() {
    let server = Server::start();
    let task = create_task(&server, reaching_task()).await;
    upload(&server, task, 30).await;
    let model = server
        .ready_model(
            task,
            json!({"kind": "cgplvm", "latent_dim": 2, "max_iters": 60, "margin": 0}),
        )
        .await;
    let id = model["id"].as_i64().unwrap();
    let spread = spread_box(model["latent"].as_array().unwrap());
    let minimum = &model["summary"]["latent_box"];
    let bounding: Vec<(f64, f64)> = (0..2)
        .map(|k| {
            (
                minimum["lower"][k].as_f64().unwrap(),
                minimum["upper"][k].as_f64().unwrap(),
            )
        })
        .collect();
    // The default box is strictly inside the bounding box of the points, so
    // asks outside it show the run searched the bounding box.
    for ((lo, hi), (blo, bhi)) in spread.iter().zip(&bounding) {
        assert!(blo < lo && hi < bhi, "{spread:?} inside {bounding:?}");
    }
    for (settings, region) in [
        (json!({"kind": "bo-ucb", "candidates": 64}), &spread),
        (
            json!({"kind": "bo-ucb", "candidates": 64, "search_box": minimum}),
            &bounding,
        ),
    ] {
        let run = create_run(
            &server,
            task,
            json!({"optimizer": settings, "space": {"kind": "latent", "model_id": id}, "seed": 2}),
        )
        .await;
        let mut outside_spread = 0;
        for i in 0..8 {
            let trial = server.ask(run, json!({"context": [0.3, 0.7]})).await;
            let x: Vec<f64> = serde_json::from_value(trial["latent"].clone()).unwrap();
            for (v, (lo, hi)) in x.iter().zip(region.iter()) {
                assert!(
                    lo - 1e-9 <= *v && *v <= hi + 1e-9,
                    "{x:?} outside {region:?}"
                );
            }
            if x.iter().zip(&spread).any(|(v, (lo, hi))| v < lo || v > hi) {
                outside_spread += 1;
            }
            // Rising towards the upper corner, which UCB then seeks.
            let reward = x.iter().sum::<f64>() - f64::from(i) * 1e-3;
            server
                .tell(run, trial["id"].as_i64().unwrap(), reward)
                .await;
        }
        if std::ptr::eq(region, &bounding) {
            assert!(
                outside_spread > 0,
                "an explicit box is searched beyond the default"
            );
        }
    }
}
