//! `bo-ucb` over HTTP: learning BOLeRo's contextual sphere, distinct suggestions
//! for concurrent asks, determinism, telemetry, the policy and settings validation.

mod common;

use common::sphere::{optimize_sequentially, reward, sphere_task};
use common::{create_run, create_task, floats, Server};
use serde_json::{json, Value};

/// Mean regret of the run's greedy policy over 20 evenly spaced test contexts.
async fn greedy_regret(server: &Server, run: i64) -> f64 {
    let mut total = 0.0;
    for i in 0..20 {
        let s = 1.0 + f64::from(i) / 19.0;
        let policy = server
            .get_json(&format!("/v1/runs/{run}/policy?context={s}"))
            .await;
        total -= reward(&floats(&policy["weights"]), s);
    }
    total / 20.0
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

#[tokio::test]
async fn bo_ucb_beats_random_tenfold_on_the_contextual_sphere() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let mut bo = Vec::new();
    let mut random = Vec::new();
    for seed in 1..=5 {
        for (kind, regrets) in [("bo-ucb", &mut bo), ("random", &mut random)] {
            let run = create_run(
                &server,
                task,
                json!({"optimizer": {"kind": kind}, "seed": seed}),
            )
            .await;
            optimize_sequentially(&[&server], run, 60, 100 + seed).await;
            regrets.push(greedy_regret(&server, run).await);
        }
    }
    let (bo, random) = (median(bo.clone()), median(random.clone()));
    eprintln!(
        "greedy regret after 60 trials, median of 5 seeds: bo-ucb {bo:.3e}, random {random:.3e}"
    );
    assert!(
        bo * 10.0 <= random,
        "bo-ucb {bo:.3e} is not 10x below random {random:.3e}"
    );
}

#[tokio::test]
async fn eight_concurrent_asks_at_one_context_get_distinct_points() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    for (label, told_first) in [("no data yet", 0), ("after 6 tells", 6)] {
        let run = create_run(
            &server,
            task,
            json!({"optimizer": {"kind": "bo-ucb"}, "seed": 4}),
        )
        .await;
        optimize_sequentially(&[&server], run, told_first, 9).await;
        let asks = (0..8).map(|_| {
            let http = server.http.clone();
            let url = format!("{}/v1/runs/{run}/ask", server.base);
            async move {
                let trial: Value = http
                    .post(url)
                    .json(&json!({"context": [1.5]}))
                    .send()
                    .await
                    .unwrap()
                    .json()
                    .await
                    .unwrap();
                floats(&trial["weights"])
            }
        });
        let points = futures_join_all(asks.collect()).await;
        for (i, a) in points.iter().enumerate() {
            for b in &points[..i] {
                let distance = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0.0, f64::max);
                assert!(distance > 1e-3, "{label}: two asks got {a:?} and {b:?}");
            }
        }
    }
}

/// Awaits every future (tokio tasks, so the requests really run concurrently).
async fn futures_join_all<F>(futures: Vec<F>) -> Vec<F::Output>
where
    F: std::future::Future + Send + 'static,
    F::Output: Send + 'static,
{
    let handles: Vec<_> = futures.into_iter().map(tokio::spawn).collect();
    let mut outputs = Vec::new();
    for handle in handles {
        outputs.push(handle.await.unwrap());
    }
    outputs
}

#[tokio::test]
async fn same_seed_same_tells_give_the_same_suggestions() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let mut sequences = Vec::new();
    for _ in 0..2 {
        let run = create_run(
            &server,
            task,
            json!({"optimizer": {"kind": "bo-ucb"}, "seed": 21}),
        )
        .await;
        sequences.push(optimize_sequentially(&[&server], run, 15, 5).await);
    }
    assert_eq!(sequences[0], sequences[1]);
}

/// Between refits an ask extends the cached surrogate by the trials told since
/// it was built; after a refit (a new kernel) it factors the surrogate anew.
#[tokio::test]
async fn asks_between_refits_extend_the_cached_surrogate() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    // `last_ask` of the summary after 8 trials and one more ask of a new run.
    let last_ask_after_eight = |optimizer: Value| {
        let server = &server;
        async move {
            let run = create_run(server, task, json!({"optimizer": optimizer, "seed": 4})).await;
            optimize_sequentially(&[server], run, 8, 6).await;
            server.ask(run, json!({"context": [1.4]})).await;
            let summary = server.get_json(&format!("/v1/runs/{run}")).await;
            summary["telemetry"]["last_ask"].clone()
        }
    };
    // No refit before 100 observations: the kernel of the run's creation stays.
    let steady = json!({"kind": "bo-ucb", "refit_every_tell_below": 1, "refit_every": 100});
    let ask = last_ask_after_eight(steady).await;
    assert_eq!(ask["observations"], 8, "{ask}");
    assert_eq!(ask["surrogate"], "extended", "{ask}");
    // The default schedule refits after every tell below 50 observations.
    let ask = last_ask_after_eight(json!({"kind": "bo-ucb"})).await;
    assert_eq!(ask["observations"], 8, "{ask}");
    assert_eq!(ask["surrogate"], "built", "{ask}");
}

#[tokio::test]
async fn summary_reports_the_surrogate_and_the_policy_predicts_its_reward() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "bo-ucb", "preset": "bo-cps"}, "seed": 2}),
    )
    .await;
    optimize_sequentially(&[&server], run, 12, 3).await;
    server.ask(run, json!({"context": [1.2]})).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    let optimizer = &summary["optimizer"];
    assert_eq!(optimizer["kind"], "bo-ucb");
    assert_eq!(optimizer["kernel"], "matern32");
    assert_eq!(optimizer["kappa"], 2.0);
    let telemetry = &summary["telemetry"];
    assert_eq!(telemetry["observations"], 12, "{telemetry}");
    assert!(telemetry["log_marginal_likelihood"].is_f64(), "{telemetry}");
    assert!(telemetry["hyperparameters"].is_object(), "{telemetry}");
    assert_eq!(telemetry["last_ask"]["pending"], 0, "{telemetry}");
    assert!(telemetry["last_ask"]["acquisition"].is_f64(), "{telemetry}");
    assert_eq!(telemetry["last_ask"]["surrogate"], "built", "{telemetry}");
    // The ask waited for the refit after the 12th tell, and asked on that kernel.
    assert_eq!(telemetry["fitted_on"], 12, "{telemetry}");
    assert_eq!(telemetry["refit_pending"], false, "{telemetry}");
    assert_eq!(telemetry["last_ask"]["observations"], 12, "{telemetry}");
    let milliseconds = telemetry["last_ask"]["milliseconds"].as_f64();
    assert!(
        milliseconds.is_some_and(|ms| ms > 0.0 && ms.is_finite()),
        "{telemetry}"
    );

    let policy = server
        .get_json(&format!("/v1/runs/{run}/policy?context=1.5"))
        .await;
    let predicted = policy["predicted_reward"]
        .as_f64()
        .expect("predicted_reward");
    let std = policy["predicted_std"].as_f64().expect("predicted_std");
    assert!(std >= 0.0 && std.is_finite(), "{policy}");
    let actual = reward(&floats(&policy["weights"]), 1.5);
    assert!(
        (predicted - actual).abs() < 3.0 * std + 0.5,
        "predicted {predicted} ± {std}, actual {actual}"
    );
}

#[tokio::test]
async fn bad_settings_and_unusable_spaces_are_refused_with_the_field_named() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    for (optimizer, field) in [
        (json!({"kind": "bo-ucb", "kappa": -1}), "optimizer.kappa"),
        (
            json!({"kind": "bo-ucb", "kernel": "rbf"}),
            "optimizer.kernel",
        ),
        (
            json!({"kind": "bo-ucb", "preset": "fast"}),
            "optimizer.preset",
        ),
        (json!({"kind": "bo-ucb", "delta": 1.5}), "optimizer.delta"),
        (
            json!({"kind": "bo-ucb", "candidates": 0}),
            "optimizer.candidates",
        ),
        (
            json!({"kind": "bo-ucb", "epsilon": 0.5}),
            "optimizer.epsilon",
        ),
    ] {
        let fields = server
            .post(
                &format!("/v1/tasks/{task}/runs"),
                json!({ "optimizer": optimizer }),
            )
            .await
            .expect_problem(422);
        assert!(fields.iter().any(|f| f == field), "{optimizer}: {fields:?}");
    }
    let unbounded = create_task(
        &server,
        json!({"name": "unbounded", "context": [], "encoding": {"kind": "raw", "dim": 2}}),
    )
    .await;
    let fields = server
        .post(
            &format!("/v1/tasks/{unbounded}/runs"),
            json!({"optimizer": {"kind": "bo-ucb"}}),
        )
        .await
        .expect_problem(422);
    assert_eq!(fields, ["optimizer"]);
    let counts = server.row_counts().await;
    assert!(counts.contains(&("runs".to_owned(), 0)), "{counts:?}");
}

#[tokio::test]
async fn rewarded_demonstrations_seed_the_surrogate_and_the_first_ask() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let demonstrations: Vec<Value> = [(1.0, [-0.5, 0.3]), (2.0, [-1.0, 0.9]), (1.5, [0.5, 0.5])]
        .iter()
        .map(|(s, w)| json!({"context": [s], "weights": w, "reward": reward(w, *s)}))
        .collect();
    server.add_demonstrations(task, demonstrations).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "bo-ucb"}, "seed": 8}),
    )
    .await;
    let first = server.ask(run, json!({"context": [1.0]})).await;
    assert_eq!(
        floats(&first["weights"]),
        [-0.5, 0.3],
        "best demonstration at the nearest context"
    );
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(summary["telemetry"]["observations"], 3, "{summary}");
    let without = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "bo-ucb", "demonstrations": false, "start": "centre"}, "seed": 8}),
    )
    .await;
    let first = server.ask(without, json!({"context": [1.0]})).await;
    assert_eq!(
        floats(&first["weights"]),
        [0.0, 0.0],
        "centre of the bounds"
    );
}

/// Polls the run summary until no refit is pending (deadline 60 s) and returns it.
async fn summary_after_refits(server: &Server, run: i64) -> Value {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    loop {
        let summary = server.get_json(&format!("/v1/runs/{run}")).await;
        if summary["telemetry"]["refit_pending"] == false {
            return summary;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "refit still pending: {summary}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(10)).await; // poll interval
    }
}

#[tokio::test]
async fn tells_answer_before_their_refit_which_lands_in_the_background() {
    let server = Server::start();
    let task = create_task(&server, sphere_task()).await;
    let run = create_run(
        &server,
        task,
        json!({"optimizer": {"kind": "bo-ucb"}, "seed": 6}),
    )
    .await;
    // Lease five trials, then tell them back to back: each tell schedules a
    // refit and answers without waiting for it; refits of one run coalesce.
    let mut trials = Vec::new();
    for i in 0..5 {
        let s = 1.0 + 0.2 * f64::from(i);
        trials.push((server.ask(run, json!({ "context": [s] })).await, s));
    }
    for (trial, s) in &trials {
        let r = reward(&floats(&trial["weights"]), *s);
        server.tell(run, trial["id"].as_i64().unwrap(), r).await;
    }
    let summary = summary_after_refits(&server, run).await;
    let telemetry = &summary["telemetry"];
    assert_eq!(telemetry["observations"], 5, "{telemetry}");
    assert_eq!(telemetry["fitted_on"], 5, "newest data wins: {telemetry}");
    let generation = summary["generation"].as_i64().unwrap();
    assert!((1..=5).contains(&generation), "{summary}");
    // The next ask uses that kernel.
    server.ask(run, json!({"context": [1.5]})).await;
    let summary = server.get_json(&format!("/v1/runs/{run}")).await;
    assert_eq!(
        summary["telemetry"]["last_ask"]["observations"], 5,
        "{summary}"
    );
}
