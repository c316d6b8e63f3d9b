//! A `bo-ucb` tell at N = 500 observations while refits run: the tell answers
//! on commit, the refit runs in the background. Against the real release server
//! on a free port with a temporary database: a task with `BENCH_DEMOS` (default
//! 450) rewarded demonstrations seeds the surrogate, then `BENCH_CLIENTS`
//! (default 4) concurrent clients ask and tell until the run has
//! `BENCH_OBSERVATIONS` (default 500) observations. Reports ask and tell latency
//! p50/p99/max, and how many tells arrived while a refit was pending.
//! `APPRENTICE_BIN` names a server binary; `BENCH_JSON` a file for the results.
//! Run by bench/bo_tell.sh.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Instant;

use serde_json::{json, Value};

#[path = "support/mod.rs"]
mod support;

use support::{call, create_raw_task, env_usize, percentile, ServerProcess};

/// Searched parameters and context of the task.
const DIM: usize = 4;

async fn get(http: &reqwest::Client, url: &str) -> Result<Value, String> {
    let r = http.get(url).send().await.map_err(|e| e.to_string())?;
    r.json().await.map_err(|e| e.to_string())
}

/// The benchmark's reward: a contextual sphere, optimum θ* = −0.5 s per parameter.
fn reward(theta: &[f64], s: f64) -> f64 {
    -theta.iter().map(|t| (t + 0.5 * s).powi(2)).sum::<f64>()
}

#[derive(Default)]
struct Tally {
    ask_ms: Vec<f64>,
    tell_ms: Vec<f64>,
    tells_during_refit: usize,
    errors: Vec<String>,
}

/// One client: ask, check whether a refit is pending, tell; until `budget` tells.
async fn client(
    http: reqwest::Client,
    base: String,
    run: i64,
    budget: Arc<AtomicUsize>,
    seed: u64,
) -> Tally {
    let mut tally = Tally::default();
    let mut s = (seed as f64 * 0.37).fract();
    while budget
        .fetch_update(Ordering::SeqCst, Ordering::SeqCst, |n| n.checked_sub(1))
        .is_ok()
    {
        s = (s + 0.618_033_988_75).fract();
        let t0 = Instant::now();
        let trial = match call(
            &http,
            &format!("{base}/v1/runs/{run}/ask"),
            json!({"context": [s]}),
        )
        .await
        {
            Ok(trial) => trial,
            Err(e) => {
                tally.errors.push(format!("ask {e}"));
                continue;
            }
        };
        tally.ask_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        let summary = get(&http, &format!("{base}/v1/runs/{run}"))
            .await
            .unwrap_or_default();
        if summary["telemetry"]["refit_pending"] == true {
            tally.tells_during_refit += 1;
        }
        let weights: Vec<f64> =
            serde_json::from_value(trial["weights"].clone()).unwrap_or_default();
        let url = format!("{base}/v1/runs/{run}/trials/{}/tell", trial["id"]);
        let t1 = Instant::now();
        match call(&http, &url, json!({"reward": reward(&weights, s)})).await {
            Ok(_) => tally.tell_ms.push(t1.elapsed().as_secs_f64() * 1e3),
            Err(e) => tally.errors.push(format!("tell {e}")),
        }
    }
    tally
}

#[tokio::main]
async fn main() {
    let demos = env_usize("BENCH_DEMOS", 450);
    let target = env_usize("BENCH_OBSERVATIONS", 500);
    let clients = env_usize("BENCH_CLIENTS", 4);
    let server = ServerProcess::start();
    let base = server.base.clone();

    let http = reqwest::Client::new();
    let task = create_raw_task(&http, &base, "bo-tell", DIM).await;
    let task_id = task["id"].as_i64().expect("task id");
    // Rewarded demonstrations on a low-discrepancy grid: the surrogate's first N.
    let demonstrations: Vec<Value> = (0..demos)
        .map(|i| {
            let u = |k: usize| ((i * (2 * k + 3)) as f64 * 0.754_877_666).fract();
            let s = u(0);
            let w: Vec<f64> = (1..=DIM).map(|k| 2.0 * u(k) - 1.0).collect();
            json!({"context": [s], "weights": w, "reward": reward(&w, s)})
        })
        .collect();
    call(
        &http,
        &format!("{base}/v1/tasks/{task_id}/demonstrations"),
        json!({ "demonstrations": demonstrations }),
    )
    .await
    .expect("upload demonstrations");
    // Refits kept short (no restarts, 30 iterations) so the run reaches N in
    // minutes; they still run on every 10th observation beyond 50.
    let settings = json!({"kind": "bo-ucb", "restarts": 0, "fit_iterations": 30});
    let created = Instant::now();
    let run = call(
        &http,
        &format!("{base}/v1/tasks/{task_id}/runs"),
        json!({"optimizer": settings, "seed": 1}),
    )
    .await
    .expect("create run");
    let create_ms = created.elapsed().as_secs_f64() * 1e3;
    let run_id = run["id"].as_i64().expect("run id");
    let budget = Arc::new(AtomicUsize::new(target.saturating_sub(demos)));
    let started = Instant::now();
    let handles: Vec<_> = (0..clients)
        .map(|c| {
            tokio::spawn(client(
                http.clone(),
                base.clone(),
                run_id,
                budget.clone(),
                c as u64 + 1,
            ))
        })
        .collect();
    let mut total = Tally::default();
    for handle in handles {
        let t = handle.await.expect("client task");
        total.ask_ms.extend(t.ask_ms);
        total.tell_ms.extend(t.tell_ms);
        total.tells_during_refit += t.tells_during_refit;
        total.errors.extend(t.errors);
    }
    let wall = started.elapsed().as_secs_f64();
    let summary = get(&http, &format!("{base}/v1/runs/{run_id}"))
        .await
        .expect("summary");
    total.ask_ms.sort_by(f64::total_cmp);
    total.tell_ms.sort_by(f64::total_cmp);
    let (ask, tell) = (&total.ask_ms, &total.tell_ms);
    let q = [(ask, 0.5), (ask, 0.99), (tell, 0.5), (tell, 0.99)].map(|(v, p)| percentile(v, p));
    println!(
        "bo-ucb tell latency while refits run: D={DIM}, C=1, {demos} rewarded demonstrations, \
              {clients} clients asking and telling up to N = {target} observations"
    );
    println!("server: {}", support::server_binary().display());
    println!("run creation (one synchronous refit on {demos} observations): {create_ms:.0} ms");
    println!("| tells | tells during a refit | tell p50 ms | tell p99 ms | tell max ms | ask p50 ms | ask p99 ms | ask max ms | errors | wall s |");
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    println!(
        "| {} | {} | {:.2} | {:.2} | {:.2} | {:.0} | {:.0} | {:.0} | {} | {wall:.0} |",
        tell.len(),
        total.tells_during_refit,
        q[2],
        q[3],
        tell.last().copied().unwrap_or(f64::NAN),
        q[0],
        q[1],
        ask.last().copied().unwrap_or(f64::NAN),
        total.errors.len()
    );
    println!(
        "final telemetry: observations {}, fitted_on {}, generation {}",
        summary["telemetry"]["observations"],
        summary["telemetry"]["fitted_on"],
        summary["generation"]
    );
    for error in total.errors.iter().take(5) {
        println!("error: {error}");
    }
    let exit = server.stop();
    println!("server exit: {exit}");
    if let Ok(path) = std::env::var("BENCH_JSON") {
        let doc = json!({"demos": demos, "observations": target, "clients": clients,
            "tells": tell.len(), "tells_during_refit": total.tells_during_refit,
            "tell_p50_ms": q[2], "tell_p99_ms": q[3], "ask_p50_ms": q[0], "ask_p99_ms": q[1],
            "create_ms": create_ms, "errors": total.errors.len()});
        std::fs::write(&path, serde_json::to_string_pretty(&doc).expect("json"))
            .expect("write BENCH_JSON");
    }
}
