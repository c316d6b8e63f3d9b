//! Perception models over HTTP: demonstrations with images, a perception model
//! of a ready eigenforce library fitted in the background, predictions decoded
//! through the library, a PoWER run started from a prediction; bad images and
//! settings are 413/422 naming the field with nothing stored, a model that is
//! not ready 409.

mod common;

use std::time::{Duration, Instant};

use common::{create_run, create_task, Server};
use serde_json::{json, Value};

/// Image side of the test task.
const SIDE: usize = 12;

/// A 2-dof DMP task (6 kernels, D = 12), 30 steps, no context.
fn perceive_task() -> Value {
    json!({
        "name": "perceive",
        "context": [],
        "trajectory": {"dof": 2, "steps": 30, "dt": 0.02},
        "encoding": {"kind": "dmp", "basis": 6}
    })
}

/// Demonstration `i`: one bump of amplitude `a` and a wave of amplitude `b`
/// (each from −0.5 to 0.5) across the page, and a 12 × 12 image whose bright
/// 3 × 3 square sits at a row set by `a` and a column set by `b`.
fn demonstration(i: usize) -> Value {
    let a = ((i * 7) % 10) as f64 / 9.0 - 0.5;
    let b = ((i / 10) % 10) as f64 / 9.0 - 0.5;
    let trajectory: Vec<Vec<f64>> = (0..30)
        .map(|t| {
            let u = t as f64 / 29.0;
            let pi = std::f64::consts::PI;
            vec![u, a * (pi * u).sin() + b * (2.0 * pi * u).sin()]
        })
        .collect();
    let (row, col) = ((a + 0.5) * 9.0, (b + 0.5) * 9.0);
    json!({"trajectory": trajectory, "image": square(row.round() as usize, col.round() as usize)})
}

/// A grayscale image with a lit 3 × 3 square at (row, col).
fn square(row: usize, col: usize) -> Value {
    let mut pixels = vec![0.0; SIDE * SIDE];
    for y in row..row + 3 {
        for x in col..col + 3 {
            pixels[y * SIDE + x] = 1.0;
        }
    }
    json!({"height": SIDE, "width": SIDE, "channels": 1, "pixels": pixels})
}

async fn library(server: &Server, demos: usize) -> (i64, i64) {
    library_of(server, (0..demos).map(demonstration).collect()).await
}

/// A new task with `demonstrations` and its ready 2-component eigenforce
/// library: (task id, model id).
async fn library_of(server: &Server, demonstrations: Vec<Value>) -> (i64, i64) {
    let task = create_task(server, perceive_task()).await;
    server.add_demonstrations(task, demonstrations).await;
    let created = server
        .post(
            &format!("/v1/tasks/{task}/models"),
            json!({"kind": "eigenforce", "latent_dim": 2}),
        )
        .await
        .expect(202)
        .json;
    let model = server
        .finished_model(task, created["id"].as_i64().unwrap())
        .await;
    assert_eq!(model["status"], "ready", "{model}");
    (task, model["id"].as_i64().unwrap())
}

/// Polls a perception model until its fit has ended (300 s deadline).
async fn finished(server: &Server, path: &str) -> Value {
    let deadline = Instant::now() + Duration::from_secs(300);
    loop {
        let p = server.get_json(path).await;
        if !matches!(p["status"].as_str(), Some("queued" | "fitting")) {
            return p;
        }
        assert!(Instant::now() < deadline, "perception fit too slow: {p}");
        tokio::time::sleep(Duration::from_millis(50)).await; // poll interval
    }
}

fn vector(v: &Value) -> Vec<f64> {
    serde_json::from_value(v.clone()).unwrap()
}

#[tokio::test]
async fn perception_predicts_library_weights_and_starts_a_run() {
    let server = Server::start();
    let (task, model) = library(&server, 100).await;
    let base = format!("/v1/tasks/{task}/models/{model}/perception");
    let library = server
        .get_json(&format!("/v1/tasks/{task}/models/{model}"))
        .await;
    let latents: Vec<Vec<f64>> = serde_json::from_value(library["latent"].clone()).unwrap();
    // Listings leave images out unless asked, and then hold at most 20.
    let demos = format!("/v1/tasks/{task}/demonstrations");
    let plain = server.get_json(&format!("{demos}?limit=2")).await;
    assert!(plain["items"][0].get("image").is_none(), "{plain}");
    let with = server
        .get_json(&format!("{demos}?limit=20&include_images=true"))
        .await;
    assert_eq!(with["items"].as_array().unwrap().len(), 20);
    assert_eq!(
        with["items"][0]["image"]["height"], SIDE,
        "{}",
        with["items"][0]
    );
    let fields = server
        .get(&format!("{demos}?limit=21&include_images=true"))
        .await
        .expect_problem(422);
    assert_eq!(fields, ["limit"]);
    for body in [
        json!({"features": "fixed", "head": "linear", "seed": 3}),
        json!({"features": "trained", "head": "linear", "feature_epochs": 10, "seed": 3}),
        json!({"features": "fixed", "head": "mlp", "epochs": 100, "seed": 3}),
    ] {
        let created = server.post(&base, body.clone()).await.expect(202).json;
        assert_eq!(created["status"], "queued", "{created}");
        let id = created["id"].as_i64().unwrap();
        let path = format!("{base}/{id}");
        let p = finished(&server, &path).await;
        assert_eq!(p["status"], "ready", "{body}: {p}");
        assert_eq!(p["settings"]["head"], body["head"]);
        assert_eq!(p["settings"]["batch_size"], 32);
        let s = &p["summary"];
        assert_eq!(
            (
                s["train"].as_u64(),
                s["validation"].as_u64(),
                s["test"].as_u64()
            ),
            (Some(90), Some(5), Some(5)),
            "{s}"
        );
        // The linear head reports the ridge validation chose; the mlp none.
        assert_eq!(s["ridge"].is_f64(), body["head"] == "linear", "{s}");
        let (mse, mean) = (&s["mse"], &s["mean_baseline_mse"]);
        assert!(
            mse["test"].as_f64().unwrap() < 0.5 * mean["test"].as_f64().unwrap(),
            "{body}: {s}"
        );
        assert!(
            s["test_trajectory_rmse"].as_f64().unwrap()
                < s["mean_baseline_test_trajectory_rmse"].as_f64().unwrap(),
            "{s}"
        );
        // A test image (never fitted on) predicts near its demonstration's latent point.
        let test_demo = s["test_demonstrations"][0].as_i64().unwrap();
        let index = (test_demo - 1) as usize; // the task's demonstrations are ids 1..=100
        let prediction = server
            .post(
                &format!("{path}/predict"),
                json!({"image": demonstration(index)["image"]}),
            )
            .await
            .expect(200)
            .json;
        let latent = vector(&prediction["latent"]);
        assert_eq!(latent.len(), 2);
        for k in 0..2 {
            let spread = latents.iter().map(|l| l[k].abs()).fold(0.0, f64::max);
            assert!(
                (latent[k] - latents[index][k]).abs() < 0.3 * spread,
                "{prediction} vs {:?}",
                latents[index]
            );
        }
        assert_eq!(prediction["weights"].as_array().unwrap().len(), 12);
        assert_eq!(prediction["trajectory"].as_array().unwrap().len(), 30);
        assert_eq!(prediction["variance"].as_array().unwrap().len(), 2);
        let confidence = prediction["confidence"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&confidence), "{prediction}");
        // The same image predicts the same point; the list shows the model.
        let again = server
            .post(
                &format!("{path}/predict"),
                json!({"image": demonstration(index)["image"]}),
            )
            .await
            .expect(200)
            .json;
        assert_eq!(again, prediction);
        let listed = server.get_json(&base).await;
        assert!(listed["items"]
            .as_array()
            .unwrap()
            .iter()
            .any(|i| i["id"] == id));
        // A PoWER run in the library's space starts from the prediction.
        let run = create_run(
            &server,
            task,
            json!({"optimizer": {"kind": "power", "mean": latent, "sigma": 1e-9},
                   "space": {"kind": "latent", "model_id": model}, "seed": 1}),
        )
        .await;
        let trial = server.ask(run, json!({"context": []})).await;
        let asked = vector(&trial["latent"]);
        assert!(
            asked.iter().zip(&latent).all(|(a, b)| (a - b).abs() < 1e-6),
            "{trial} vs {latent:?}"
        );
        let weights = vector(&trial["weights"]);
        let predicted = vector(&prediction["weights"]);
        assert!(weights
            .iter()
            .zip(&predicted)
            .all(|(a, b)| (a - b).abs() < 1e-6));
    }
}

#[tokio::test]
async fn bad_images_are_refused_and_store_nothing() {
    let server = Server::start();
    let task = create_task(&server, perceive_task()).await;
    let before = server.row_counts().await;
    let upload = |image: Value| {
        let mut demo = demonstration(0);
        demo["image"] = image;
        json!({"demonstrations": [demonstration(1), demo]})
    };
    let path = format!("/v1/tasks/{task}/demonstrations");
    let mut wrong_length = square(0, 0);
    wrong_length["pixels"].as_array_mut().unwrap().pop();
    let mut too_bright = square(0, 0);
    too_bright["pixels"][5] = json!(1.5);
    let mut channels = square(0, 0);
    channels["channels"] = json!(2);
    let mut small = square(0, 0);
    small["height"] = json!(2);
    for (image, field) in [
        (wrong_length, "demonstrations[1].image.pixels"),
        (too_bright, "demonstrations[1].image.pixels"),
        (channels, "demonstrations[1].image.channels"),
        (small, "demonstrations[1].image.height"),
        (
            json!({"height": 12, "width": 12, "channels": 1}),
            "demonstrations[1].image.pixels",
        ),
        (
            json!({"height": 12, "width": 12, "channels": 1, "pixels": [], "png": ""}),
            "demonstrations[1].image.png",
        ),
    ] {
        let fields = server.post(&path, upload(image)).await.expect_problem(422);
        assert_eq!(fields, [field]);
    }
    // Over the size limit: 413 naming the field.
    let big = json!({"height": 200, "width": 12, "channels": 1, "pixels": vec![0.0; 2400]});
    let fields = server.post(&path, upload(big)).await.expect_problem(413);
    assert_eq!(fields, ["demonstrations[1].image.height"]);
    let huge = json!({"height": 12, "width": 12, "channels": 1, "pixels": vec![0.0; 50_000]});
    let fields = server.post(&path, upload(huge)).await.expect_problem(413);
    assert_eq!(fields, ["demonstrations[1].image.pixels"]);
    // A bare NaN token is malformed for the strict parser: 422 naming the pixels.
    let body = serde_json::to_string(&upload(square(0, 0)))
        .unwrap()
        .replacen("1.0", "NaN", 1);
    let response = server.post_raw(&path, "application/json", body).await;
    assert_eq!(response.status, 422, "{}", response.text);
    assert!(response.text.contains("pixels"), "{}", response.text);
    assert_eq!(server.row_counts().await, before);
}

#[tokio::test]
async fn bad_perception_requests_are_refused_and_store_nothing() {
    // A fit budget of 20 s at the reference rate, so a long fit is refused.
    let dir = std::sync::Arc::new(tempfile::tempdir().unwrap());
    let server = Server::start_with(dir, &["--max-fit-seconds", "20"]);
    let (task, model) = library(&server, 40).await;
    // A library of a task whose demonstrations carry no image.
    let demos: Vec<Value> = (0..20)
        .map(|i| {
            let mut d = demonstration(i);
            d.as_object_mut().unwrap().remove("image");
            d
        })
        .collect();
    let (bare, bare_model) = library_of(&server, demos).await;
    let before = server.row_counts().await;
    let base = format!("/v1/tasks/{task}/models/{model}/perception");
    for (body, field) in [
        (json!({"head": "cnn"}), "head"),
        (json!({"features": "vgg"}), "features"),
        (json!({"epochs": 0}), "epochs"),
        (json!({"ridge": -1.0}), "ridge"),
        (json!({"test_fraction": 0.7}), "test_fraction"),
        (json!({"bogus": 1}), "bogus"),
        (json!({"seed": 9007199254740992_u64}), "seed"),
        (
            json!({"feature_epochs": 10000, "features": "trained", "batch_size": 1}),
            "feature_epochs",
        ),
    ] {
        let fields = server.post(&base, body.clone()).await.expect_problem(422);
        assert_eq!(fields, [field], "{body}");
    }
    let fields = server
        .post(
            &format!("/v1/tasks/{bare}/models/{bare_model}/perception"),
            json!({}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["demonstrations"]);
    server
        .post(
            &format!("/v1/tasks/{task}/models/999/perception"),
            json!({}),
        )
        .await
        .expect_problem(404);
    assert_eq!(server.row_counts().await, before);

    // A perception model that is still fitting cannot predict (409), and bad
    // predict bodies name their field once it is ready.
    let slow = server
        .post(&base, json!({"features": "trained", "feature_epochs": 500}))
        .await
        .expect(202)
        .json;
    let slow_path = format!("{base}/{}", slow["id"]);
    server
        .post(
            &format!("{slow_path}/predict"),
            json!({"image": square(0, 0)}),
        )
        .await
        .expect_problem(409);
    // Its progress shows the extractor's epochs while it trains.
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let p = server.get_json(&slow_path).await;
        if p["progress"]["phase"] == "features" {
            assert_eq!(p["status"], "fitting", "{p}");
            assert_eq!(p["progress"]["epochs"], 500, "{p}");
            assert!(p["progress"]["loss"].as_f64().unwrap() >= 0.0, "{p}");
            break;
        }
        assert!(
            matches!(p["status"].as_str(), Some("queued" | "fitting")),
            "ended before any progress was seen: {p}"
        );
        assert!(Instant::now() < deadline, "no progress within 120 s: {p}");
        tokio::time::sleep(Duration::from_millis(10)).await; // poll interval
    }
    let ready = server
        .post(&base, json!({"features": "fixed"}))
        .await
        .expect(202)
        .json;
    let path = format!("{base}/{}", ready["id"]);
    let p = finished(&server, &path).await;
    assert_eq!(p["status"], "ready", "{p}");
    let predict = format!("{path}/predict");
    let rgb =
        json!({"height": SIDE, "width": SIDE, "channels": 3, "pixels": vec![0.5; SIDE * SIDE * 3]});
    assert_eq!(
        server
            .post(&predict, json!({"image": rgb}))
            .await
            .expect_problem(422),
        ["image"]
    );
    assert_eq!(
        server
            .post(&predict, json!({"image": square(0, 0), "context": [0.5]}))
            .await
            .expect_problem(422),
        ["context"]
    );
    let big = json!({"height": 129, "width": 12, "channels": 1, "pixels": vec![0.0; 129 * 12]});
    assert_eq!(
        server
            .post(&predict, json!({"image": big}))
            .await
            .expect_problem(413),
        ["image.height"]
    );
    // Unlike every training image: the least confidence.
    let white =
        json!({"height": SIDE, "width": SIDE, "channels": 1, "pixels": vec![1.0; SIDE * SIDE]});
    let odd = server
        .post(&predict, json!({"image": white}))
        .await
        .expect(200)
        .json;
    assert_eq!(odd["confidence"], 0.0, "{odd}");
}
