//! Shared GPLVMs over HTTP: paired demonstrations of a human (source) task and
//! robot (target) tasks, a back-constrained shared model, the map from human
//! poses to robot weights, the transfer to a second robot, and the refusals
//! (unpaired or mismatched demonstrations, bad settings, a pose of the wrong
//! length, a transfer from a model that is not ready) with nothing stored.

mod common;

use common::{create_task, min_jerk, promp_task, Server};
use serde_json::{json, Value};

/// Points of the paired data.
const N: usize = 24;

/// A raw task of `dim` weights without context.
fn raw(name: &str, dim: usize) -> Value {
    json!({"name": name, "encoding": {"kind": "raw", "dim": dim}})
}

/// The human's 6 values of motion phase `i`.
fn human(i: usize) -> Vec<f64> {
    let t = i as f64 / N as f64 * std::f64::consts::TAU;
    let u = (3.0 * t).sin();
    vec![
        t.cos(),
        t.sin(),
        0.5 * u,
        (t + u).cos(),
        0.3 * t.cos() * u,
        (2.0 * t).sin(),
    ]
}

/// Robot `which`'s 4 joint values of motion phase `i`.
fn robot(which: usize, i: usize) -> Vec<f64> {
    let t = i as f64 / N as f64 * std::f64::consts::TAU;
    let u = (3.0 * t).sin();
    if which == 0 {
        vec![0.9 * t.cos(), t.sin() + 0.1 * u, 0.4 * u, (t + 0.5).sin()]
    } else {
        vec![1.3 * t.cos() + 0.2, 0.8 * t.sin(), 0.6 * u, (t - 0.3).sin()]
    }
}

async fn upload(server: &Server, task: i64, demos: Vec<Value>) -> Vec<i64> {
    let created = server
        .post(
            &format!("/v1/tasks/{task}/demonstrations"),
            json!({ "demonstrations": demos }),
        )
        .await
        .expect(201)
        .json;
    serde_json::from_value(created["ids"].clone()).unwrap()
}

/// A human task and two robot tasks whose demonstrations pair with the human's.
async fn paired(server: &Server) -> (i64, Vec<i64>, i64, i64) {
    let h = create_task(server, raw("human", 6)).await;
    let human_ids = upload(
        server,
        h,
        (0..N).map(|i| json!({"weights": human(i)})).collect(),
    )
    .await;
    let mut robots = Vec::new();
    for which in 0..2 {
        let r = create_task(server, raw(&format!("robot {which}"), 4)).await;
        // Uploaded in reverse: pairs are by reference, not by order.
        let demos = (0..N)
            .rev()
            .map(|i| json!({"weights": robot(which, i), "source_demonstration": human_ids[i]}))
            .collect();
        upload(server, r, demos).await;
        robots.push(r);
    }
    (h, human_ids, robots[0], robots[1])
}

async fn ready(server: &Server, task: i64, body: Value) -> Value {
    let created = server
        .post(&format!("/v1/tasks/{task}/models"), body)
        .await
        .expect(202)
        .json;
    assert_eq!(created["status"], "queued", "{created}");
    let model = server
        .finished_model(task, created["id"].as_i64().unwrap())
        .await;
    assert_eq!(model["status"], "ready", "fit failed: {model}");
    model
}

async fn map(server: &Server, task: i64, model: i64, poses: Vec<Vec<f64>>) -> Value {
    server
        .post(
            &format!("/v1/tasks/{task}/models/{model}/map"),
            json!({ "poses": poses }),
        )
        .await
        .expect(200)
        .json
}

fn rows(v: &Value) -> Vec<Vec<f64>> {
    serde_json::from_value(v.clone()).unwrap()
}

/// Largest |a − b| over the rows.
fn max_error(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

#[tokio::test]
async fn shared_models_map_human_poses_to_robots_and_transfer() {
    let server = Server::start();
    let (h, human_ids, a, b) = paired(&server).await;
    let listed = server
        .get_json(&format!("/v1/tasks/{a}/demonstrations?limit=1"))
        .await;
    assert_eq!(
        listed["items"][0]["source_demonstration"],
        human_ids[N - 1],
        "{listed}"
    );
    let body = json!({
        "kind": "shared-gplvm", "latent_dim": 2, "source_task": h,
        "back_constraint": {"view": "source", "lengthscale": 2.0},
        "max_iters": 150
    });
    let full = ready(&server, a, body.clone()).await;
    let full_id = full["id"].as_i64().unwrap();
    assert!(
        full["log_likelihood"].as_f64().unwrap().is_finite(),
        "{full}"
    );
    assert_eq!(full["latent"].as_array().unwrap().len(), N);

    // Human poses map to robot 0's joint values, with a variance.
    let poses: Vec<Vec<f64>> = [3, 10, 17].iter().map(|&i| human(i)).collect();
    let truth: Vec<Vec<f64>> = [3, 10, 17].iter().map(|&i| robot(0, i)).collect();
    let mapped = map(&server, a, full_id, poses.clone()).await;
    let weights = rows(&mapped["weights"]);
    assert!(max_error(&weights, &truth) < 0.1, "{mapped}");
    assert!(rows(&mapped["variance"])
        .iter()
        .flatten()
        .all(|v| *v >= 0.0));
    assert_eq!(rows(&mapped["latent"])[0].len(), 2);
    // A pose between training phases maps between their robot values.
    let between: Vec<f64> = human(3)
        .iter()
        .zip(human(4))
        .map(|(x, y)| 0.5 * (x + y))
        .collect();
    let mid = rows(&map(&server, a, full_id, vec![between]).await["weights"]);
    let expected: Vec<f64> = robot(0, 3)
        .iter()
        .zip(robot(0, 4))
        .map(|(x, y)| 0.5 * (x + y))
        .collect();
    assert!(max_error(&mid, &[expected]) < 0.15, "{mid:?}");

    // Transfer to robot 1: the latent points stay, fewer iterations than the full fit.
    let transfer = ready(
        &server,
        b,
        json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id}),
    )
    .await;
    let transfer_id = transfer["id"].as_i64().unwrap();
    assert_eq!(transfer["latent"], full["latent"]);
    assert!(
        transfer["iterations"].as_i64().unwrap() < full["iterations"].as_i64().unwrap(),
        "{transfer} vs {full}"
    );
    assert!(transfer["fit_ms"].as_i64().is_some());
    let truth1: Vec<Vec<f64>> = [3, 10, 17].iter().map(|&i| robot(1, i)).collect();
    let mapped1 = map(&server, b, transfer_id, poses.clone()).await;
    assert!(
        max_error(&rows(&mapped1["weights"]), &truth1) < 0.1,
        "{mapped1}"
    );
    assert_eq!(mapped1["latent"], mapped["latent"]);

    // A transfer's cap is the request's max_iters.
    let capped = ready(
        &server,
        b,
        json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id, "max_iters": 3}),
    )
    .await;
    assert!(capped["iterations"].as_i64().unwrap() <= 3, "{capped}");

    // A robot of another width transfers too.
    let narrow = create_task(&server, raw("robot of 3 joints", 3)).await;
    let demos = (0..N)
        .map(|i| json!({"weights": &robot(1, i)[..3], "source_demonstration": human_ids[i]}))
        .collect();
    upload(&server, narrow, demos).await;
    let narrowed = ready(
        &server,
        narrow,
        json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id}),
    )
    .await;
    let mapped3 = map(
        &server,
        narrow,
        narrowed["id"].as_i64().unwrap(),
        vec![human(5)],
    )
    .await;
    assert_eq!(rows(&mapped3["weights"])[0].len(), 3, "{mapped3}");

    // The mapped robot motion seeds the robot task: it uploads as demonstrations.
    let seeds: Vec<Value> = rows(&mapped1["weights"])
        .into_iter()
        .map(|w| json!({"weights": w, "label": "mapped from the human"}))
        .collect();
    let robot_only = create_task(&server, raw("robot 1 seeded", 4)).await;
    assert_eq!(upload(&server, robot_only, seeds).await.len(), 3);

    // Bad requests are refused naming the field, and store nothing.
    let before = server.row_counts().await;
    let models = format!("/v1/tasks/{a}/models");
    for (request, field, status) in [
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2}),
            "source_task",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": 1_000_000}),
            "source_task",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": a}),
            "source_task",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": h, "structure": "joint"}),
            "structure",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": h,
                "back_constraint": {"view": "source", "lengthscale": -1.0}}),
            "back_constraint",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": h,
                "kernels": {"target": {"noise_floor": 2.0}}}),
            "kernels",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 30, "source_task": h}),
            "latent_dim",
            422,
        ),
        (
            json!({"kind": "pca", "latent_dim": 2, "source_task": h}),
            "source_task",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 3, "transfer_from": full_id}),
            "latent_dim",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id,
                "back_constraint": {"view": "source", "lengthscale": 1.0}}),
            "back_constraint",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": 1_000_000}),
            "transfer_from",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id, "max_iters": 0}),
            "max_iters",
            422,
        ),
        (
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id, "source_task": b}),
            "source_task",
            422,
        ),
    ] {
        let fields = server
            .post(&models, request.clone())
            .await
            .expect_problem(status);
        assert!(fields.iter().any(|f| f == field), "{request}: {fields:?}");
    }
    // Wrong pose length, no poses.
    let map_path = format!("/v1/tasks/{a}/models/{full_id}/map");
    let fields = server
        .post(&map_path, json!({"poses": [human(1), vec![1.0, 2.0]]}))
        .await
        .expect_problem(422);
    assert_eq!(fields, ["poses[1]"]);
    let fields = server
        .post(&map_path, json!({"poses": []}))
        .await
        .expect_problem(422);
    assert_eq!(fields, ["poses"]);
    // A shared model maps; it does not decode, encode, serve runs or carry
    // perception models (they predict points to decode).
    server
        .post(
            &format!("/v1/tasks/{a}/models/{full_id}/perception"),
            json!({}),
        )
        .await
        .expect_problem(409);
    server
        .post(
            &format!("/v1/tasks/{a}/models/{full_id}/decode"),
            json!({"latent": [0.0, 0.0]}),
        )
        .await
        .expect_problem(409);
    server
        .post(
            &format!("/v1/tasks/{a}/runs"),
            json!({"optimizer": {"kind": "random"}, "space": {"kind": "latent", "model_id": full_id}}),
        )
        .await
        .expect_problem(409);
    // Unpaired or mismatched demonstrations: a source of the task itself or a
    // missing one is refused at upload; an unpaired one at the model.
    let demos = format!("/v1/tasks/{a}/demonstrations");
    let own: i64 = server.get_json(&demos).await["items"][0]["id"]
        .as_i64()
        .unwrap();
    for (source, _) in [(own, "own"), (1_000_000, "missing")] {
        let fields = server
            .post(
                &demos,
                json!({"demonstrations": [{"weights": [0.0, 0.0, 0.0, 0.0]}, {"weights": [0.0, 0.0, 0.0, 0.0], "source_demonstration": source}]}),
            )
            .await
            .expect_problem(422);
        assert_eq!(fields, ["demonstrations[1].source_demonstration"]);
    }
    // The field names the upload's index, also behind a refused item.
    let fields = server
        .post(
            &demos,
            json!({"demonstrations": [{"weights": [0.0]}, {"weights": [0.0, 0.0, 0.0, 0.0], "source_demonstration": own}]}),
        )
        .await
        .expect_problem(422);
    assert_eq!(
        fields,
        [
            "demonstrations[0].weights",
            "demonstrations[1].source_demonstration"
        ]
    );
    assert_eq!(server.row_counts().await, before);
    upload(&server, a, vec![json!({"weights": [0.0, 0.0, 0.0, 0.0]})]).await;
    let fields = server.post(&models, body).await.expect_problem(422);
    assert_eq!(fields, ["demonstrations"]);
    // A transfer onto a task whose pairs differ from the base model's is refused.
    let c = create_task(&server, raw("robot 2", 4)).await;
    let half: Vec<Value> = (0..N / 2)
        .map(|i| json!({"weights": robot(1, i), "source_demonstration": human_ids[i]}))
        .collect();
    upload(&server, c, half).await;
    let fields = server
        .post(
            &format!("/v1/tasks/{c}/models"),
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": full_id}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["demonstrations"]);
    // Map on a model of another kind is a conflict.
    let pca = ready(&server, h, json!({"kind": "pca", "latent_dim": 2})).await;
    server
        .post(
            &format!("/v1/tasks/{h}/models/{}/map", pca["id"]),
            json!({"poses": [human(0)]}),
        )
        .await
        .expect_problem(409);
}

#[tokio::test]
async fn transfer_from_a_model_that_is_not_ready_is_a_conflict() {
    let server = Server::start();
    let (h, _, a, b) = paired(&server).await;
    // A long VTAE fit holds the one fitting slot, so the shared model stays queued.
    let long = create_task(&server, promp_task()).await;
    let demos = (0..6)
        .map(|i| {
            let goal = f64::from(i) / 5.0;
            json!({"context": [goal], "trajectory": min_jerk(&[0.0, 0.0], &[1.0, goal], 20)})
        })
        .collect();
    upload(&server, long, demos).await;
    server
        .post(
            &format!("/v1/tasks/{long}/models"),
            json!({"kind": "vtae", "latent_dim": 2, "epochs": 100_000, "batch_size": 2}),
        )
        .await
        .expect(202);
    let queued = server
        .post(
            &format!("/v1/tasks/{a}/models"),
            json!({"kind": "shared-gplvm", "latent_dim": 2, "source_task": h}),
        )
        .await
        .expect(202)
        .json;
    let before = server.row_counts().await;
    server
        .post(
            &format!("/v1/tasks/{b}/models"),
            json!({"kind": "shared-gplvm", "latent_dim": 2, "transfer_from": queued["id"]}),
        )
        .await
        .expect_problem(409);
    // Map on the queued model is a conflict too.
    server
        .post(
            &format!("/v1/tasks/{a}/models/{}/map", queued["id"]),
            json!({"poses": [human(0)]}),
        )
        .await
        .expect_problem(409);
    assert_eq!(server.row_counts().await, before);
}
