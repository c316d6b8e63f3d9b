//! Time of one optimiser update of the ES/REPS family at n = 20 and n = 105
//! parameters without context, the setting pycma is timed in by
//! `bench/es_update.sh`, and of a whole generation (its λ asks and the update).
//! Each is the mean over 200 generations of a fresh run, the fastest of
//! [`ROUNDS`] runs (as Python's `timeit` reports; the shared machine's stalls
//! only ever add time). Prints a markdown table; with env `BENCH_JSON` set,
//! also writes `{"kind/n": update ms, "kind/n/generation": generation ms}` to
//! that file.
//! Run: `cargo bench --bench es_update`.

use std::time::Instant;

mod support;

/// Generations per timed run.
const GENERATIONS: usize = 200;
/// Timed runs per optimiser and dimension; the fastest counts.
const ROUNDS: usize = 5;

use apprentice::core::es::{Sample, SamplePool};
use apprentice::core::optimizer::{Cancel, OptimizerSettings, OptimizerState};
use serde_json::json;

/// A context-free run of `kind` on `n` parameters starting at 3·1 with σ = 1.
fn start(kind: &str, n: usize) -> OptimizerState {
    let settings =
        OptimizerSettings::parse(&json!({"kind": kind, "mean": vec![3.0; n], "sigma": 1.0}))
            .expect("valid settings");
    support::context_free_start(&settings, n)
}

/// Mean milliseconds per update and per generation (asks and update, not the
/// objective) over `generations` generations on the sphere.
fn time_updates(kind: &str, n: usize, generations: usize) -> (f64, f64) {
    let mut state = start(kind, n);
    let rule = state.update_rule().expect("ES optimisers update");
    let mut history: Vec<Sample> = Vec::new();
    let mut number = 0;
    let (mut spent, mut asking) = (0.0, 0.0);
    for _ in 0..generations {
        for _ in 0..rule.samples_needed {
            number += 1;
            let started = Instant::now();
            let theta = state.ask(7, number, &[]).expect("ask").weights;
            asking += started.elapsed().as_secs_f64();
            let reward = -theta.iter().map(|t| t * t).sum::<f64>();
            history.push(Sample {
                context: vec![],
                theta,
                reward,
                generation: state.generation(),
            });
        }
        let recent = |n: usize| history[history.len().saturating_sub(n)..].to_vec();
        let samples = &match rule.pool {
            SamplePool::CurrentGeneration => recent(rule.samples_needed),
            SamplePool::Recent(n) => recent(n),
            SamplePool::Best(n) => {
                let mut best = history.clone();
                best.sort_by(|a, b| b.reward.total_cmp(&a.reward));
                best.truncate(n);
                best
            }
        };
        let started = Instant::now();
        std::hint::black_box(
            state
                .update(samples, &Cancel::new())
                .expect("not cancelled"),
        );
        spent += started.elapsed().as_secs_f64();
    }
    let per_generation = |seconds: f64| seconds * 1e3 / generations as f64;
    (per_generation(spent), per_generation(spent + asking))
}

fn main() {
    let mut results = serde_json::Map::new();
    println!("| optimiser | n | samples per update | ms per update | ms per generation |");
    println!("|---|---|---|---|---|");
    for n in [20, 105] {
        for kind in ["ccmaes", "creps", "creps-cma", "cecer", "cmore"] {
            let (ms, generation_ms) = (0..ROUNDS)
                .map(|_| time_updates(kind, n, GENERATIONS))
                .fold((f64::INFINITY, f64::INFINITY), |(u, g), (ru, rg)| {
                    (u.min(ru), g.min(rg))
                });
            let probe = start(kind, n);
            let per_update = probe.update_rule().map_or(0, |r| r.samples_needed);
            println!("| {kind} | {n} | {per_update} | {ms:.4} | {generation_ms:.4} |");
            results.insert(format!("{kind}/{n}"), json!(ms));
            results.insert(format!("{kind}/{n}/generation"), json!(generation_ms));
        }
    }
    if let Ok(path) = std::env::var("BENCH_JSON") {
        std::fs::write(path, serde_json::to_string_pretty(&results).expect("json"))
            .expect("write results");
    }
}
