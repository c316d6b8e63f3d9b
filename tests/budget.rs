//! Resource bounds against the real server: work over the budget is refused
//! with 422 before anything is allocated or stored, work just under it is
//! accepted; a panic in a handler or in blocking work answers 500 problem+json
//! and the server keeps serving; blocking work whose request timed out stops.

mod common;

use std::sync::Arc;

use common::{create_task, min_jerk, promp_task, Server};
use serde_json::{json, Value};

fn start(extra: &[&str]) -> Server {
    Server::start_with(Arc::new(tempfile::tempdir().unwrap()), extra)
}

/// A raw task of `dim` parameters without bounds and with a 1-D context.
fn raw_task(dim: usize) -> Value {
    json!({
        "name": format!("raw-{dim}"),
        "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
        "encoding": {"kind": "raw", "dim": dim},
    })
}

/// Asserts a 422 naming only `field` whose detail names the budget `flag`;
/// returns the detail.
fn over_budget(refused: common::Response, field: &str, flag: &str) -> String {
    let detail = refused.json["detail"]
        .as_str()
        .unwrap_or_default()
        .to_owned();
    assert_eq!(refused.expect_problem(422), [field]);
    assert!(detail.contains(flag), "{detail}");
    detail
}

#[tokio::test]
async fn a_full_covariance_run_just_under_the_state_budget_starts_and_just_over_is_refused() {
    // 1,000,000 bytes at 24 per stored number: 41,666 numbers. A C-CMA-ES state
    // on D parameters with one context holds C and its factor (2D²), the gain
    // (2D), two paths and two eigenvector warm starts (4D) and the quadratic
    // baseline's coefficients (3): D = 142 stores 41,183 numbers, D = 143 41,759.
    let server = start(&["--max-state-bytes", "1000000"]);
    let under = create_task(&server, raw_task(142)).await;
    let over = create_task(&server, raw_task(143)).await;
    let run = server
        .post(
            &format!("/v1/tasks/{under}/runs"),
            json!({"optimizer": {"kind": "ccmaes"}, "seed": 1}),
        )
        .await
        .expect(201)
        .json;
    let asked = server
        .ask(run["id"].as_i64().unwrap(), json!({"context": [0.5]}))
        .await;
    assert_eq!(asked["weights"].as_array().unwrap().len(), 142);

    let before = server.row_counts().await;
    let refused = server
        .post(
            &format!("/v1/tasks/{over}/runs"),
            json!({"optimizer": {"kind": "ccmaes"}, "seed": 1}),
        )
        .await;
    let detail = over_budget(refused, "optimizer.kind", "--max-state-bytes");
    assert!(detail.contains("latent space"), "{detail}");
    assert_eq!(
        server.row_counts().await,
        before,
        "a refused run stores nothing"
    );
}

#[tokio::test]
async fn the_issue_examples_are_refused_under_the_default_budget() {
    // 100,000 parameters once tried an 80 GB covariance and dropped the
    // connection; 8,000 timed out after 30 s while the server grew to 2 GB.
    let server = start(&[]);
    let before = server.row_counts().await;
    for dim in [100_000, 8_000] {
        let task = create_task(&server, raw_task(dim)).await;
        for kind in ["ccmaes", "creps", "cmore"] {
            let refused = server
                .post(
                    &format!("/v1/tasks/{task}/runs"),
                    json!({"optimizer": {"kind": kind}}),
                )
                .await;
            assert_eq!(
                refused.expect_problem(422),
                ["optimizer.kind"],
                "{kind} on {dim}"
            );
        }
    }
    let after = server.row_counts().await;
    let runs = |counts: &[(String, i64)]| counts.iter().find(|(t, _)| t == "runs").unwrap().1;
    assert_eq!(runs(&after), runs(&before));
}

#[tokio::test]
async fn bo_ucb_candidates_are_held_to_the_memory_budget() {
    // 1,000,000 bytes: 125,000 numbers; each candidate of a 4-input problem
    // holds its 4 inputs and 2 more.
    let server = start(&["--max-memory-bytes", "1000000"]);
    let task = create_task(&server, raw_task(3)).await;
    let path = format!("/v1/tasks/{task}/runs");
    let bounds = json!({"lower": [-1.0, -1.0, -1.0], "upper": [1.0, 1.0, 1.0]});
    let bounded = create_task(
        &server,
        json!({
            "name": "bounded",
            "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
            "encoding": {"kind": "raw", "dim": 3},
            "bounds": bounds,
        }),
    )
    .await;
    let bounded_path = format!("/v1/tasks/{bounded}/runs");
    server
        .post(
            &bounded_path,
            json!({"optimizer": {"kind": "bo-ucb", "candidates": 20_000}}),
        )
        .await
        .expect(201);
    let refused = server
        .post(
            &bounded_path,
            json!({"optimizer": {"kind": "bo-ucb", "candidates": 21_000}}),
        )
        .await;
    assert_eq!(refused.expect_problem(422), ["optimizer.candidates"]);
    // The budget is checked before the search box is: an unbounded task gets
    // the same answer for the candidates.
    let refused = server
        .post(
            &path,
            json!({"optimizer": {"kind": "bo-ucb", "candidates": 21_000}}),
        )
        .await;
    assert_eq!(refused.expect_problem(422), ["optimizer.candidates"]);
}

#[tokio::test]
async fn decoded_trajectories_are_held_to_the_state_budget() {
    // 64 MiB at 24 bytes per number: 2,796,202 numbers per decoded trajectory.
    let server = start(&[]);
    let task = |steps: u32| {
        json!({
            "name": format!("long-{steps}"),
            "context": [],
            "trajectory": {"dof": 100, "steps": steps, "dt": 0.001},
            "encoding": {"kind": "promp", "basis": 5},
        })
    };
    server.post("/v1/tasks", task(27_962)).await.expect(201);
    let before = server.row_counts().await;
    let refused = server.post("/v1/tasks", task(27_963)).await;
    over_budget(refused, "trajectory.steps", "--max-state-bytes");
    assert_eq!(server.row_counts().await, before);
}

#[tokio::test]
async fn latent_fits_are_held_to_the_fit_time_budget() {
    let server = start(&["--max-fit-seconds", "0.01"]);
    let task = create_task(&server, promp_task()).await;
    let demonstrations: Vec<Value> = (0..6)
        .map(|i| {
            let y = i as f64 / 5.0;
            json!({"context": [y], "trajectory": min_jerk(&[0.0, 0.0], &[1.0, y], 20)})
        })
        .collect();
    server.add_demonstrations(task, demonstrations).await;
    let path = format!("/v1/tasks/{task}/models");
    // A GPLVM on 6 demonstrations: about 4 starts × 600 iterations of a few
    // thousand operations each, within 0.01 s at 1 GFLOP/s; 100,000 iterations are not.
    server
        .post(&path, json!({"kind": "gplvm", "latent_dim": 2}))
        .await
        .expect(202);
    let before = server.row_counts().await;
    let refused = server
        .post(
            &path,
            json!({"kind": "gplvm", "latent_dim": 2, "max_iters": 100_000}),
        )
        .await;
    over_budget(refused, "max_iters", "--max-fit-seconds");
    assert_eq!(server.row_counts().await, before);
}

#[tokio::test]
async fn a_panic_in_a_handler_or_in_blocking_work_answers_500_and_the_server_keeps_serving() {
    let server = start(&["--fault-injection"]);
    for site in ["handler", "blocking"] {
        let response = server
            .send("POST", &format!("/v1/faults/panic/{site}"), None)
            .await;
        let detail = response.json["detail"]
            .as_str()
            .unwrap_or_default()
            .to_owned();
        response.expect_problem(500);
        assert!(
            !detail.contains("injected"),
            "the cause is not shown: {detail}"
        );
    }
    server
        .wait_for_metric("apprentice_panics_total{site=\"handler\"}", 1.0)
        .await;
    server
        .wait_for_metric("apprentice_panics_total{site=\"blocking\"}", 1.0)
        .await;
    server.get("/livez").await.expect(200);
    create_task(&server, raw_task(2)).await;
    server.get("/v1/tasks").await.expect(200);
    // The panics were logged with their cause.
    assert!(server.log().contains("injected fault in a handler"));
}

#[tokio::test]
async fn fault_injection_is_off_by_default() {
    let server = start(&[]);
    server
        .send("POST", "/v1/faults/panic/handler", None)
        .await
        .expect_problem(404);
    server
        .send("POST", "/v1/faults/stall", None)
        .await
        .expect_problem(404);
}

#[tokio::test]
async fn blocking_work_stops_when_its_request_times_out() {
    let server = start(&["--fault-injection", "--request-timeout-ms", "200"]);
    assert_eq!(server.metric("apprentice_cancelled_steps_total").await, 0.0);
    // The stall runs until its request is gone (else a minute): the request
    // answers 503 at its timeout, and the work sees the flag and stops.
    server
        .send("POST", "/v1/faults/stall", None)
        .await
        .expect_problem(503);
    server
        .wait_for_metric("apprentice_cancelled_steps_total", 1.0)
        .await;
    server.get("/v1/tasks").await.expect(200);
}
