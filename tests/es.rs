//! The contextual ES/REPS family over HTTP: learning a linear contextual sphere,
//! generations across a restart, settings validation and telemetry.

mod common;

use common::{create_run, create_task, floats, Server};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

/// θ*(s) = G s for the linear contextual sphere with n = 3 and a 2-D context.
const G: [[f64; 2]; 3] = [[0.5, -0.3], [0.2, 0.8], [-0.6, 0.1]];

fn optimum(s: &[f64]) -> Vec<f64> {
    G.iter().map(|row| row[0] * s[0] + row[1] * s[1]).collect()
}

fn reward(theta: &[f64], s: &[f64]) -> f64 {
    -theta
        .iter()
        .zip(optimum(s))
        .map(|(t, o)| (t - o).powi(2))
        .sum::<f64>()
}

fn sphere_task() -> Value {
    json!({
        "name": "contextual-sphere",
        "context": [{"name": "s1", "lower": -1, "upper": 1}, {"name": "s2", "lower": -1, "upper": 1}],
        "encoding": {"kind": "raw", "dim": 3}
    })
}

/// Mean regret of the run's greedy policy over an 11 × 11 grid of contexts.
async fn greedy_regret(server: &Server, run: i64) -> f64 {
    let mut total = 0.0;
    for i in 0..11 {
        for j in 0..11 {
            let s = [-1.0 + 0.2 * f64::from(i), -1.0 + 0.2 * f64::from(j)];
            let policy = server
                .get_json(&format!("/v1/runs/{run}/policy?context={},{}", s[0], s[1]))
                .await;
            total -= reward(&floats(&policy["weights"]), &s);
        }
    }
    total / 121.0
}

/// Asks and tells `evaluations` trials in rounds of `leases`: each round leases
/// `leases` trials, as that many workers would hold them at once, then tells
/// them. The order of every request is fixed, so the run is the same on every
/// machine and load (concurrent clients would race, and which trials complete
/// a generation would follow the scheduler).
async fn optimize(server: &Server, run: i64, evaluations: usize, leases: usize, seed: u64) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    for _ in 0..evaluations / leases {
        let mut leased = Vec::new();
        for _ in 0..leases {
            let s = [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
            let trial = server.ask(run, json!({ "context": s })).await;
            leased.push((trial, s));
        }
        for (trial, s) in leased {
            let r = reward(&floats(&trial["weights"]), &s);
            server.tell(run, trial["id"].as_i64().unwrap(), r).await;
        }
    }
}

#[tokio::test]
async fn every_es_optimizer_learns_the_linear_contextual_sphere() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let mut report = Vec::new();
    for (kind, bar) in [
        ("ccmaes", None),
        ("creps", Some(100.0)),
        ("creps-cma", Some(100.0)),
        ("cecer", Some(100.0)),
        ("cmore", Some(100.0)),
    ] {
        // C-CMA-ES's final regret spreads over two decades with the context
        // sequence (1e-6 to 3e-4 at 1,000 evaluations), so its bar holds for
        // the median of twelve sequences rather than for one of them.
        let context_seeds = if bar.is_none() { 1..=12 } else { 11..=11 };
        let mut finals = Vec::new();
        for context_seed in context_seeds {
            let run = create_run(
                &server,
                task,
                json!({"optimizer": {"kind": kind, "mean": [0, 0, 0], "sigma": 1.0}, "seed": 3}),
            )
            .await;
            let initial = greedy_regret(&server, run).await;
            optimize(&server, run, 1000, 4, context_seed).await;
            let last = greedy_regret(&server, run).await;
            let summary = server.get_json(&format!("/v1/runs/{run}")).await;
            assert!(
                summary["generation"].as_i64().unwrap() > 5,
                "{kind}: {summary}"
            );
            assert_eq!(
                summary["telemetry"]["generation"], summary["generation"],
                "{kind}"
            );
            report.push(format!(
                "{kind} (contexts {context_seed}): initial {initial:.3e}, final {last:.3e}"
            ));
            if let Some(factor) = bar {
                assert!(
                    last * factor <= initial,
                    "{kind}: greedy regret {last:e} is not {factor}× below the initial {initial:e}"
                );
            }
            finals.push(last);
        }
        if bar.is_none() {
            finals.sort_by(f64::total_cmp);
            let median = (finals[5] + finals[6]) / 2.0;
            // BOLeRo's bar for C-CMA-ES on this benchmark.
            assert!(
                median <= 1e-4,
                "{kind}: median greedy regret {median:e} > 1e-4 ({finals:?})"
            );
        }
    }
    println!("{}", report.join("\n"));
}

/// The same seed and the same tells give the same asks, across a server restart
/// in the middle of the run.
#[tokio::test]
async fn generations_continue_identically_after_a_restart() {
    async fn sequential(server: &Server, run: i64, contexts: &[[f64; 2]]) -> Vec<Value> {
        let mut asked = Vec::new();
        for s in contexts {
            let trial = server.ask(run, json!({"context": s})).await;
            let id = trial["id"].as_i64().unwrap();
            let r = reward(&floats(&trial["weights"]), s);
            server.tell(run, id, r).await;
            asked.push(trial["weights"].clone());
        }
        asked
    }
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let contexts: Vec<[f64; 2]> = (0..60)
        .map(|_| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
        .collect();
    for kind in ["ccmaes", "creps"] {
        let settings = json!({"optimizer": {"kind": kind, "mean": [0, 0, 0]}, "seed": 9});

        let server = Server::start();
        let task = create_task(&server, sphere_task()).await;
        let run = create_run(&server, task, settings.clone()).await;
        let uninterrupted = sequential(&server, run, &contexts).await;
        drop(server);

        let mut server = Server::start();
        let task = create_task(&server, sphere_task()).await;
        let run = create_run(&server, task, settings).await;
        let mut interrupted = sequential(&server, run, &contexts[..30]).await;
        let generation_before = server
            .get(&format!("/v1/runs/{run}"))
            .await
            .expect(200)
            .json["generation"]
            .clone();
        server.kill();
        let server = Server::start_with(server.dir(), &[]);
        assert_eq!(
            server
                .get(&format!("/v1/runs/{run}"))
                .await
                .expect(200)
                .json["generation"],
            generation_before
        );
        interrupted.extend(sequential(&server, run, &contexts[30..]).await);
        assert_eq!(interrupted, uninterrupted, "{kind}");
        let snapshots: i64 =
            sqlx::query_scalar("SELECT count(*) FROM optimizer_states WHERE run_id = ?")
                .bind(run)
                .fetch_one(&server.db_pool().await)
                .await
                .unwrap();
        let generation = server
            .get(&format!("/v1/runs/{run}"))
            .await
            .expect(200)
            .json["generation"]
            .as_i64()
            .unwrap();
        assert!(generation >= 2, "{kind}: {generation}");
        assert_eq!(
            snapshots,
            generation + 1,
            "{kind}: one snapshot at creation and one per update"
        );
    }
}

#[tokio::test]
async fn es_settings_are_validated_with_the_field_named() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let before = server.row_counts().await;
    for (optimizer, field) in [
        (json!({"kind": "creps", "epsilon": 0}), "optimizer.epsilon"),
        (json!({"kind": "creps", "epsilon": -1}), "optimizer.epsilon"),
        (
            json!({"kind": "cecer", "samples_per_update": 1}),
            "optimizer.samples_per_update",
        ),
        (json!({"kind": "creps-cma", "bogus": 1}), "optimizer.bogus"),
        (
            json!({"kind": "ccmaes", "population": 1}),
            "optimizer.population",
        ),
        (json!({"kind": "cmore", "epsilon": 0}), "optimizer.epsilon"),
        (json!({"kind": "cmore", "gamma": 1.5}), "optimizer.gamma"),
        (json!({"kind": "ccmaes", "mean": [0, 0]}), "optimizer.mean"),
        (json!({"kind": "ccmaes", "sigma": -1}), "optimizer.sigma"),
        (
            json!({"kind": "creps", "baseline_features": {"kind": "random-fourier", "count": 0, "lengthscale": 1}}),
            "optimizer.baseline_features",
        ),
    ] {
        let fields = server
            .post(
                &format!("/v1/tasks/{task}/runs"),
                json!({"optimizer": optimizer}),
            )
            .await
            .expect_problem(422);
        assert!(
            fields.iter().any(|f| f.starts_with(field)),
            "{optimizer}: fields {fields:?}, wanted {field}"
        );
    }
    let no_demos = server
        .post(
            &format!("/v1/tasks/{task}/runs"),
            json!({"optimizer": {"kind": "creps"}, "init": "demonstrations"}),
        )
        .await
        .expect_problem(422);
    assert_eq!(no_demos, ["init"]);
    assert_eq!(server.row_counts().await, before);
}

#[tokio::test]
async fn the_summary_reports_the_population_a_ccmaes_run_uses() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let run = create_run(&server, task, json!({"optimizer": {"kind": "ccmaes"}})).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    // BOLeRo's λ = 4 + ⌊3 ln(n + c)⌋·(1 + 2c) with n = 3, c = 2.
    assert_eq!(summary["optimizer"]["population"], 4 + 4 * 5, "{summary}");
}

#[tokio::test]
async fn es_runs_start_from_demonstrations() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let demos: Vec<Value> = [
        [-1.0, -1.0],
        [1.0, -1.0],
        [-1.0, 1.0],
        [1.0, 1.0],
        [0.0, 0.0],
    ]
    .iter()
    .map(|s| json!({"context": s, "weights": optimum(s)}))
    .collect();
    server.add_demonstrations(task, demos).await;
    let run = create_run(&server, task, json!({"optimizer": {"kind": "creps"}})).await;
    // K by ridge regression on the demonstrations: the greedy policy is already optimal.
    let regret = greedy_regret(&server, run).await;
    assert!(regret < 1e-6, "{regret}");
    let trial = server.ask(run, json!({"context": [0.5, 0.5]})).await;
    assert_eq!(trial["generation"], 0);
}

/// C-CMA-ES updates from λ tells of its current generation only: a late tell of
/// an older generation is stored (200) but neither triggers nor joins an update.
#[tokio::test]
async fn late_tells_of_an_older_generation_do_not_count_for_ccmaes() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "ccmaes", "mean": [0, 0, 0], "population": 6}, "seed": 2}),
    )
    .await;
    let generation = |summary: Value| summary["generation"].as_i64().unwrap();
    let s = [0.3, -0.2];
    let mut first: Vec<Value> = Vec::new();
    for _ in 0..7 {
        first.push(server.ask(run, json!({ "context": s })).await);
    }
    assert!(first.iter().all(|t| t["generation"] == 0));
    for trial in &first[..6] {
        let r = reward(&floats(&trial["weights"]), &s);
        server.tell(run, trial["id"].as_i64().unwrap(), r).await;
    }
    assert_eq!(
        generation(server.get_json(&format!("/v1/runs/{run}")).await),
        1
    );
    // The seventh, generation-0 trial is told late: stored, no update.
    let late = &first[6];
    let told = server
        .tell(
            run,
            late["id"].as_i64().unwrap(),
            reward(&floats(&late["weights"]), &s),
        )
        .await;
    assert_eq!(
        (told["state"].as_str(), told["generation"].as_i64()),
        (Some("completed"), Some(0))
    );
    assert_eq!(
        generation(server.get_json(&format!("/v1/runs/{run}")).await),
        1
    );
    // Five tells of generation 1 are not enough (the late one does not count) ...
    for i in 0..6 {
        let trial = server.ask(run, json!({ "context": s })).await;
        assert_eq!(trial["generation"], 1);
        let r = reward(&floats(&trial["weights"]), &s);
        server.tell(run, trial["id"].as_i64().unwrap(), r).await;
        let expected = if i < 5 { 1 } else { 2 };
        assert_eq!(
            generation(server.get_json(&format!("/v1/runs/{run}")).await),
            expected,
            "after {} tells",
            i + 1
        );
    }
}

/// Without context `ccmaes` is plain CMA-ES; on a 2-D sphere it stops by a
/// pycma-style criterion and the run reports `converged` with the reason.
#[tokio::test]
async fn ccmaes_reports_convergence_in_the_run_summary() {
    let server = Server::start();
    let task = create_task(
        &server,
        json!({"name": "sphere-2d", "encoding": {"kind": "raw", "dim": 2}}),
    )
    .await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "ccmaes", "mean": [3, 3], "sigma": 1.0}, "seed": 4}),
    )
    .await;
    let mut summary = Value::Null;
    for _ in 0..3000 {
        let trial = server.ask(run, json!({})).await;
        let theta = floats(&trial["weights"]);
        let f: f64 = theta.iter().map(|t| t * t).sum();
        server.tell(run, trial["id"].as_i64().unwrap(), -f).await;
        summary = server.get_json(&format!("/v1/runs/{run}")).await;
        if summary["state"] == "converged" {
            break;
        }
    }
    assert_eq!(summary["state"], "converged", "{summary}");
    let reason = summary["telemetry"]["converged"]
        .as_str()
        .unwrap_or_default();
    assert!(["tolx", "tolfun"].contains(&reason), "{summary}");
    let greedy = server.get_json(&format!("/v1/runs/{run}/policy")).await;
    let f: f64 = floats(&greedy["weights"]).iter().map(|t| t * t).sum();
    assert!(f < 1e-8, "converged at f = {f:e}");
    // A converged run still answers asks from its final distribution.
    server.ask(run, json!({})).await;
}
