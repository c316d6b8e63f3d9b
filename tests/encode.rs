//! The encode endpoint over HTTP: a trajectory (through the task's encoding) or
//! weights at a context to a model's latent point, for every kind that can
//! encode; bad bodies are 422 naming the field, a model that is not ready 409.

mod common;

use common::{create_task, raw_task, Server};
use serde_json::{json, Value};

/// A 2-dof ProMP task with 6 basis functions (D = 12), 20 steps, one context.
fn task() -> Value {
    json!({
        "name": "encode",
        "context": [{"name": "goal", "lower": 0.0, "upper": 1.0}],
        "trajectory": {"dof": 2, "steps": 20, "dt": 0.05},
        "encoding": {"kind": "promp", "basis": 6}
    })
}

/// Demonstration `i`: a reach to the context with a style-dependent bump.
fn trajectory(i: usize) -> (f64, Vec<Vec<f64>>) {
    let goal = (i % 9) as f64 / 8.0;
    let style = ((i * 7) % 5) as f64 / 4.0 - 0.5;
    let rows = (0..20)
        .map(|t| {
            let u = t as f64 / 19.0;
            let bump = (std::f64::consts::PI * u).sin();
            vec![goal * u, 0.2 * style * bump + 0.1 * goal * bump]
        })
        .collect();
    (goal, rows)
}

fn vector(v: &Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap()
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

async fn setup(server: &Server, n: usize) -> i64 {
    let id = create_task(server, task()).await;
    let demonstrations: Vec<Value> = (0..n)
        .map(|i| {
            let (goal, rows) = trajectory(i);
            json!({"context": [goal], "trajectory": rows})
        })
        .collect();
    server.add_demonstrations(id, demonstrations).await;
    id
}

#[tokio::test]
async fn every_kind_that_can_encode_maps_a_demonstration_back_to_its_latent_point() {
    let server = Server::start();
    let task = setup(&server, 24).await;
    let stored = server
        .get_json(&format!("/v1/tasks/{task}/demonstrations"))
        .await;
    let weights0 = vector(&stored["items"][0]["weights"]);
    let weights1 = vector(&stored["items"][1]["weights"]);
    let (goal0, rows0) = trajectory(0);
    for body in [
        json!({"kind": "pca", "latent_dim": 2}),
        json!({"kind": "gplvm", "latent_dim": 2, "max_iters": 60}),
        json!({"kind": "cgplvm", "latent_dim": 2, "max_iters": 60}),
        json!({"kind": "vtae", "latent_dim": 2, "epochs": 30}),
    ] {
        let kind = body["kind"].clone();
        let model = server.ready_model(task, body).await;
        let id = model["id"].as_i64().unwrap();
        let path = format!("/v1/tasks/{task}/models/{id}/encode");
        let from_trajectory = server
            .post(&path, json!({"trajectory": rows0, "context": [goal0]}))
            .await
            .expect(200)
            .json;
        let from_weights = server
            .post(&path, json!({"weights": weights0, "context": [goal0]}))
            .await
            .expect(200)
            .json;
        let latent = vector(&from_trajectory["latent"]);
        assert_eq!(latent.len(), 2, "{kind}: {from_trajectory}");
        let other = vector(&from_weights["latent"]);
        assert_eq!(other.len(), 2, "{kind}: {from_weights}");
        let fitted = vector(&model["latent"][0]);
        if kind == "vtae" {
            // μ of the encoder for the demonstration's own trajectory: its fitted point.
            assert!(distance(&latent, &fitted) < 1e-9, "{latent:?} {fitted:?}");
            continue;
        }
        // The trajectory is encoded to the stored weights first: the same point.
        assert!(
            distance(&latent, &other) < 1e-9,
            "{kind}: {latent:?} {other:?}"
        );
        let spread = vector(&model["summary"]["latent_box"]["upper"])
            .iter()
            .zip(vector(&model["summary"]["latent_box"]["lower"]))
            .map(|(u, l)| u - l)
            .fold(0.0, f64::max);
        match kind.as_str() {
            // PCA encodes in closed form: exactly the fitted point.
            Some("pca") => assert!(distance(&latent, &fitted) < 1e-9, "{latent:?} {fitted:?}"),
            // The GP kinds maximize the predictive density: the decoded point
            // reconstructs the demonstration about as well as the fitted one, and
            // far better than its neighbour in the data.
            _ => {
                let decode = |x: Vec<f64>| {
                    let path = format!("/v1/tasks/{task}/models/{id}/decode");
                    let server = &server;
                    async move {
                        let d = server
                            .post(&path, json!({"latent": x, "context": [goal0]}))
                            .await
                            .expect(200)
                            .json;
                        vector(&d["weights"])
                    }
                };
                let encoded_error = distance(&decode(latent.clone()).await, &weights0);
                let fitted_error = distance(&decode(fitted.clone()).await, &weights0);
                let apart = distance(&weights0, &weights1);
                assert!(
                    encoded_error < 0.1 * apart && encoded_error < 3.0 * fitted_error + 1e-6,
                    "{kind}: encoded {encoded_error}, fitted {fitted_error}, demonstrations {apart} apart"
                );
                assert!(distance(&latent, &fitted) < spread, "{kind}");
            }
        }
    }
}

#[tokio::test]
async fn bad_encode_requests_are_422_naming_the_field() {
    let server = Server::start();
    let task = setup(&server, 12).await;
    let model = server
        .ready_model(task, json!({"kind": "pca", "latent_dim": 2}))
        .await;
    let id = model["id"].as_i64().unwrap();
    let path = format!("/v1/tasks/{task}/models/{id}/encode");
    let (goal, rows) = trajectory(1);
    let short: Vec<Vec<f64>> = rows[..19].to_vec();
    let mut narrow = rows.clone();
    narrow[3] = vec![0.1];
    for (body, field) in [
        (json!({"context": [goal]}), "trajectory"),
        (
            json!({"trajectory": rows, "weights": vec![0.0; 12], "context": [goal]}),
            "trajectory",
        ),
        (
            json!({"trajectory": short, "context": [goal]}),
            "trajectory",
        ),
        (
            json!({"trajectory": narrow, "context": [goal]}),
            "trajectory[3]",
        ),
        (
            json!({"weights": vec![0.0; 11], "context": [goal]}),
            "weights",
        ),
        (json!({"weights": vec![0.0; 12], "context": []}), "context"),
        (
            json!({"weights": vec![0.0; 12], "context": [2.0]}),
            "context[0]",
        ),
        (
            json!({"weights": vec![0.0; 12], "context": [goal], "extra": 1}),
            "extra",
        ),
    ] {
        let fields = server.post(&path, body.clone()).await.expect_problem(422);
        assert!(
            fields.iter().any(|f| f == field),
            "{body}: expected {field}, got {fields:?}"
        );
    }
    // Non-finite numbers never reach the model.
    let mut weights = vec!["0".to_owned(); 12];
    weights[4] = "1e999".into();
    let text = format!(
        r#"{{"weights": [{}], "context": [0.5]}}"#,
        weights.join(",")
    );
    let fields = server
        .post_raw(&path, "application/json", text)
        .await
        .expect_problem(422);
    assert_eq!(fields, ["weights[4]"]);
    let text = r#"{"trajectory": [[0, NaN]], "context": [0.5]}"#;
    let fields = server
        .post_raw(&path, "application/json", text)
        .await
        .expect_problem(422);
    assert_eq!(fields, ["trajectory[0][1]"]);
    // An unknown model is 404.
    server
        .post(
            &format!("/v1/tasks/{task}/models/999/encode"),
            json!({"weights": vec![0.0; 12], "context": [goal]}),
        )
        .await
        .expect_problem(404);
}

#[tokio::test]
async fn a_raw_task_encodes_weights_only_and_a_model_in_fitting_is_409() {
    let server = Server::start();
    let task = create_task(&server, raw_task()).await;
    let definition = server.get_json(&format!("/v1/tasks/{task}")).await;
    let d = definition["parameter_dim"].as_u64().unwrap() as usize;
    let c = definition["context"].as_array().unwrap().len();
    let demonstrations: Vec<Value> = (0..10)
        .map(|i| {
            let w: Vec<f64> = (0..d).map(|k| ((i * 3 + k) % 7) as f64 / 7.0).collect();
            json!({"context": vec![1.5; c], "weights": w})
        })
        .collect();
    server.add_demonstrations(task, demonstrations).await;
    let model = server
        .ready_model(task, json!({"kind": "pca", "latent_dim": 1}))
        .await;
    let id = model["id"].as_i64().unwrap();
    let path = format!("/v1/tasks/{task}/models/{id}/encode");
    let fields = server
        .post(
            &path,
            json!({"trajectory": [[0.0]], "context": vec![1.5; c]}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["trajectory"]);
    let encoded = server
        .post(
            &path,
            json!({"weights": vec![0.1; d], "context": vec![1.5; c]}),
        )
        .await
        .expect(200)
        .json;
    assert_eq!(encoded["latent"].as_array().unwrap().len(), 1, "{encoded}");

    // A model still fitting cannot encode yet.
    let big = setup(&server, 120).await;
    let created = server
        .post(
            &format!("/v1/tasks/{big}/models"),
            json!({"kind": "cgplvm", "latent_dim": 3, "max_iters": 100000}),
        )
        .await
        .expect(202)
        .json;
    let slow = created["id"].as_i64().unwrap();
    let (goal, rows) = trajectory(0);
    server
        .post(
            &format!("/v1/tasks/{big}/models/{slow}/encode"),
            json!({"trajectory": rows, "context": [goal]}),
        )
        .await
        .expect_problem(409);
}
