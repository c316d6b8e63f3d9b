//! Time of one PoWER update (`power`, adaptive variance, `exp` reward
//! transform) at n = 10, 100 and 1000 parameters, from a fixed pool of 100
//! rollouts (the best 10 move the mean, the best 100 set the variance) — the
//! update `bench/power_update.py` times in NumPy on the same kind of pool.
//! Prints a markdown table; with env `BENCH_JSON` set, also writes
//! `{"n": milliseconds}` to that file.
//! Run: `cargo bench --bench power_update` (or `bench/power_update.sh`).

use std::time::Instant;

mod support;

use apprentice::core::es::Sample;
use apprentice::core::optimizer::{Cancel, OptimizerSettings, OptimizerState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::json;

/// Rollouts in the pool of every update.
const POOL: usize = 100;

fn start(n: usize) -> OptimizerState {
    let settings = OptimizerSettings::parse(&json!({
        "kind": "power", "mean": vec![0.0; n], "sigma": 1.0, "best": 10,
        "adapt_variance": true, "variance_best": POOL,
        "reward_transform": {"kind": "exp", "scale": 1.0},
    }))
    .expect("valid settings");
    support::context_free_start(&settings, n)
}

/// Mean milliseconds per update over `updates` updates from one random pool.
fn time_updates(n: usize, updates: usize) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let pool: Vec<Sample> = (0..POOL)
        .map(|_| Sample {
            context: vec![],
            theta: (0..n).map(|_| rng.random::<f64>() * 2.0 - 1.0).collect(),
            reward: -rng.random::<f64>(),
            generation: 0,
        })
        .collect();
    let mut state = start(n);
    let cancel = Cancel::new();
    let started = Instant::now();
    for _ in 0..updates {
        std::hint::black_box(
            state
                .update(std::hint::black_box(&pool), &cancel)
                .expect("not cancelled"),
        );
    }
    started.elapsed().as_secs_f64() * 1e3 / updates as f64
}

fn main() {
    let mut results = serde_json::Map::new();
    println!("| n | pool | ms per update |");
    println!("|---|---|---|");
    for (n, updates) in [(10, 20_000), (100, 5_000), (1000, 500)] {
        let ms = time_updates(n, updates);
        println!("| {n} | {POOL} | {ms:.5} |");
        results.insert(n.to_string(), json!(ms));
    }
    if let Ok(path) = std::env::var("BENCH_JSON") {
        std::fs::write(path, serde_json::to_string_pretty(&results).expect("json"))
            .expect("write results");
    }
}
