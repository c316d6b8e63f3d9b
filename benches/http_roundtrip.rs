//! Ask+tell round trips per second over HTTP on loopback, against the real
//! release server, with 1, 8 and 32 concurrent clients (`BENCH_LEVELS`), for a
//! `random` and a `ccmaes` run (`BENCH_OPTIMIZERS`, default `random,ccmaes`).
//! `BENCH_SECONDS` (default 5) per level after a 1 s warm-up; `BENCH_JSON` names
//! a file for the results; `APPRENTICE_BIN` a server binary. `BENCH_INSTANCES`
//! (default 1) servers share the database `BENCH_DB` (default: a fresh SQLite
//! file per server, so more than one instance needs it), client i talking to
//! instance i mod N; server CPU is the instances' sum.

use std::process::ExitStatus;
use std::time::{Duration, Instant};

use serde_json::json;

#[path = "support/mod.rs"]
mod support;

use support::{call, create_raw_task, percentile, ServerProcess};

const DIM: usize = 10;
/// USER_HZ, the unit of /proc/<pid>/stat CPU times (100 on every Linux ABI).
const CLK_TCK: f64 = 100.0;

/// CPU seconds (user + system) a process has used so far, from /proc.
fn cpu_seconds(pid: &str) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map_or(vec![], |(_, rest)| rest.split_whitespace().collect());
    let ticks = |i: usize| fields.get(i).and_then(|f| f.parse().ok()).unwrap_or(0.0);
    (ticks(11) + ticks(12)) / CLK_TCK // utime, stime (fields 14, 15 of stat)
}

#[derive(Default)]
struct Tally {
    trials: u64,
    ask_ms: Vec<f64>,
    tell_ms: Vec<f64>,
    errors: Vec<String>,
}

/// One client: ask then tell until `end`; counts the trials told within `from..=end`.
async fn client(
    http: reqwest::Client,
    base: String,
    run: i64,
    from: Instant,
    end: Instant,
) -> Tally {
    let mut tally = Tally::default();
    let ask_url = format!("{base}/v1/runs/{run}/ask");
    while Instant::now() < end {
        let t0 = Instant::now();
        let trial = match call(&http, &ask_url, json!({"context": [0.5]})).await {
            Ok(trial) => trial,
            Err(e) => {
                tally.errors.push(format!("ask {e}"));
                continue;
            }
        };
        let t1 = Instant::now();
        let weights = trial["weights"].as_array().expect("weights");
        let reward: f64 = -weights
            .iter()
            .map(|w| w.as_f64().unwrap_or(0.0).powi(2))
            .sum::<f64>();
        let tell_url = format!("{base}/v1/runs/{run}/trials/{}/tell", trial["id"]);
        if let Err(e) = call(&http, &tell_url, json!({"reward": reward})).await {
            tally.errors.push(format!("tell {e}"));
            continue;
        }
        let t2 = Instant::now();
        if (from..=end).contains(&t2) {
            tally.trials += 1;
            tally.ask_ms.push((t1 - t0).as_secs_f64() * 1e3);
            tally.tell_ms.push((t2 - t1).as_secs_f64() * 1e3);
        }
    }
    tally
}

#[tokio::main]
async fn main() {
    let seconds: f64 = std::env::var("BENCH_SECONDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5.0);
    let levels: Vec<usize> = std::env::var("BENCH_LEVELS")
        .unwrap_or_else(|_| "1,8,32".into())
        .split(',')
        .map(|k| k.trim().parse().expect("BENCH_LEVELS: numbers"))
        .collect();
    let db = std::env::var("BENCH_DB").ok();
    let servers: Vec<ServerProcess> = (0..support::env_usize("BENCH_INSTANCES", 1))
        .map(|_| ServerProcess::start_on(db.as_deref()))
        .collect();
    let bases: Vec<String> = servers.iter().map(|s| s.base.clone()).collect();
    let servers_cpu = || servers.iter().map(|s| cpu_seconds(&s.pid)).sum::<f64>();
    let base = &bases[0];

    let http = reqwest::Client::new();
    let task = create_raw_task(&http, base, "bench", DIM).await;
    let runs_url = format!("{base}/v1/tasks/{}/runs", task["id"]);
    let optimizers = std::env::var("BENCH_OPTIMIZERS").unwrap_or_else(|_| "random,ccmaes".into());

    println!("Apprentice ask+tell over HTTP, D={DIM}, {seconds} s per level after 1 s warm-up");
    println!(
        "{} x server {} on {}\n",
        bases.len(),
        support::server_binary().display(),
        db.as_deref().map_or("SQLite", |_| "BENCH_DB")
    );
    println!("| optimizer | clients | trials/s | ask p50 ms | ask p99 ms | tell p50 ms | tell p99 ms | errors | server CPU % | bench CPU % |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let (mut results, mut errors) = (Vec::new(), Vec::new());
    for optimizer in optimizers.split(',').map(str::trim) {
        let new_run = json!({"optimizer": {"kind": optimizer}, "seed": 1});
        let run = call(&http, &runs_url, new_run).await.expect("create run");
        let run_id = run["id"].as_i64().expect("run id");
        for &k in &levels {
            let from = Instant::now() + Duration::from_secs(1);
            let end = from + Duration::from_secs_f64(seconds);
            let handles: Vec<_> = (0..k)
                .map(|i| {
                    let base = bases[i % bases.len()].clone();
                    tokio::spawn(client(http.clone(), base, run_id, from, end))
                })
                .collect();
            tokio::time::sleep_until(from.into()).await;
            let (server0, self0, wall0) = (servers_cpu(), cpu_seconds("self"), Instant::now());
            let mut total = Tally::default();
            for handle in handles {
                let t = handle.await.expect("client task");
                total.trials += t.trials;
                total.ask_ms.extend(t.ask_ms);
                total.tell_ms.extend(t.tell_ms);
                total.errors.extend(t.errors);
            }
            let wall = wall0.elapsed().as_secs_f64();
            let server_cpu = 100.0 * (servers_cpu() - server0) / wall;
            let self_cpu = 100.0 * (cpu_seconds("self") - self0) / wall;
            total.ask_ms.sort_by(f64::total_cmp);
            total.tell_ms.sort_by(f64::total_cmp);
            let rate = total.trials as f64 / seconds;
            let (ask, tell) = (&total.ask_ms, &total.tell_ms);
            let q =
                [(ask, 0.5), (ask, 0.99), (tell, 0.5), (tell, 0.99)].map(|(v, p)| percentile(v, p));
            println!(
                "| {optimizer} | {k} | {rate:.0} | {:.2} | {:.2} | {:.2} | {:.2} | {} | {server_cpu:.0} | {self_cpu:.0} |",
                q[0], q[1], q[2], q[3], total.errors.len()
            );
            results.push(json!({
                "optimizer": optimizer, "instances": bases.len(), "clients": k, "trials": total.trials, "trials_per_s": rate,
                "ask_p50_ms": q[0], "ask_p99_ms": q[1], "ask_max_ms": ask.last(),
                "tell_p50_ms": q[2], "tell_p99_ms": q[3], "tell_max_ms": tell.last(),
                "errors": total.errors.len(), "server_cpu_percent": server_cpu, "bench_cpu_percent": self_cpu,
            }));
            errors.extend(total.errors);
        }
    }
    let cores = std::thread::available_parallelism().map_or(0, |n| n.get());
    println!("\n(CPU % = CPU seconds / wall seconds in the measured window, 100 = one core; {cores} cores)");
    for error in errors.iter().take(5) {
        println!("error: {error}");
    }

    let exits: Vec<_> = servers.into_iter().map(ServerProcess::stop).collect();
    let exit_ok = exits.iter().all(ExitStatus::success);
    println!("server exits: {exits:?}");

    if let Ok(path) = std::env::var("BENCH_JSON") {
        let doc = json!({"seconds": seconds, "dim": DIM, "results": results,
                         "server_exit_ok": exit_ok});
        std::fs::write(&path, serde_json::to_string_pretty(&doc).expect("json"))
            .expect("write BENCH_JSON");
    }
}
