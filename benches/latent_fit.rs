//! Fit time of the c-GPLVM (Q = 2, product and additive kernels) and the plain
//! GPLVM on the data sets written by `bench/latent_fit.py data` (the generator
//! of the GPy fixture at several N). Settings as in the GPy comparison: no
//! latent prior, default iterations. Reads the data from env `LATENT_DATA`,
//! prints a markdown table and, with env `BENCH_JSON` set, writes
//! `{"variant/N": {"seconds", "log_likelihood", "iterations", "trace"}}` to that
//! file, where `trace` holds (seconds, best log-likelihood so far) at every
//! iteration, so the script can tell when we reached the peer's final value.
//! With env `LATENT_INDUCING` = M the fits are sparse (`inducing: M`); data sets
//! with held-out demonstrations (`bench/sparse_gplvm.py data`) also get
//! `held_out_rmse`: each held-out demonstration encoded (its weights at its
//! context), decoded, against its noise-free weights (original units).
//! Run: `bench/latent_fit.sh` (generates the data and runs GPy on it too) or
//! `bench/sparse_gplvm.sh`.

use std::collections::BTreeMap;
use std::time::Instant;

use apprentice::core::latent::{KernelStructure, LatentKind, LatentModel, LatentSettings};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use serde_json::json;

/// One data set of the generator.
#[derive(Deserialize)]
struct DataSet {
    weights: Vec<Vec<f64>>,
    contexts: Vec<Vec<f64>>,
    #[serde(default)]
    held_out_weights: Vec<Vec<f64>>,
    #[serde(default)]
    held_out_contexts: Vec<Vec<f64>>,
    #[serde(default)]
    held_out_clean: Vec<Vec<f64>>,
}

/// CPU seconds this thread has run (/proc/thread-self/schedstat, nanoseconds):
/// the fit is single-threaded, and on a loaded machine its wall time is not
/// its cost.
fn thread_cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap_or_default();
    let ns: f64 = stat
        .split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    ns * 1e-9
}

/// RMSE of the held-out demonstrations encoded and decoded, against their
/// noise-free weights (None without held-out data).
fn held_out_rmse(model: &LatentModel, set: &DataSet) -> Option<f64> {
    if set.held_out_weights.is_empty() {
        return None;
    }
    let mut sq = 0.0;
    let mut count = 0;
    for ((w, s), clean) in set
        .held_out_weights
        .iter()
        .zip(&set.held_out_contexts)
        .zip(&set.held_out_clean)
    {
        let x = model.encode(w, s).expect("encode");
        let mean = model.decode(&x, s).expect("decode").mean;
        sq += mean
            .iter()
            .zip(clean)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>();
        count += clean.len();
    }
    Some((sq / count as f64).sqrt())
}

fn main() {
    let path = std::env::var("LATENT_DATA").expect("LATENT_DATA: data file of bench/latent_fit.py");
    let text = std::fs::read_to_string(&path).expect("readable data file");
    let data: BTreeMap<String, DataSet> = serde_json::from_str(&text).expect("data JSON");
    // Keys are N (bench/latent_fit.py) or any name (bench/latent_suite.py).
    let mut sets: Vec<(&String, &DataSet)> = data.iter().collect();
    sets.sort_by_key(|(key, set)| (set.weights.len(), key.as_str()));
    let variants = [
        ("product", LatentKind::Cgplvm, KernelStructure::Product),
        ("additive", LatentKind::Cgplvm, KernelStructure::Additive),
        ("gplvm", LatentKind::Gplvm, KernelStructure::Additive),
    ];
    let only = std::env::var("LATENT_VARIANTS").unwrap_or_else(|_| "product,additive,gplvm".into());
    let inducing: Option<usize> = std::env::var("LATENT_INDUCING")
        .ok()
        .map(|m| m.parse().expect("LATENT_INDUCING: a count"));
    let mut out = serde_json::Map::new();
    println!("| variant | N | seconds | log-likelihood | iterations |");
    println!("|---|---:|---:|---:|---:|");
    for (name, kind, kernel) in variants {
        if !only.split(',').any(|v| v == name) {
            continue;
        }
        for &(n, set) in &sets {
            let mut settings = LatentSettings::new(kind, 2);
            settings.kernel = kernel;
            settings.latent_prior = false;
            settings.inducing = inducing;
            let mut rng = ChaCha8Rng::seed_from_u64(7);
            let mut trace: Vec<(f64, f64)> = Vec::new();
            let (start, cpu_start) = (Instant::now(), thread_cpu_seconds());
            let m = LatentModel::fit(
                &settings,
                &set.weights,
                &set.contexts,
                &mut rng,
                &mut |_, ll| {
                    let best = trace.last().map_or(ll, |&(_, b)| b.max(ll));
                    trace.push((start.elapsed().as_secs_f64(), best));
                    true
                },
            )
            .expect("fit");
            let seconds = start.elapsed().as_secs_f64();
            let cpu_seconds = thread_cpu_seconds() - cpu_start;
            println!(
                "| {name} | {n} | {seconds:.3} | {:.2} | {} |",
                m.log_likelihood(),
                m.iterations()
            );
            out.insert(
                format!("{name}/{n}"),
                json!({
                    "seconds": seconds,
                    "cpu_seconds": cpu_seconds,
                    "log_likelihood": m.log_likelihood(),
                    "rmse": m.reconstruction_rmse(),
                    "iterations": m.iterations(),
                    "held_out_rmse": held_out_rmse(&m, set),
                    "trace": trace,
                }),
            );
        }
    }
    if let Ok(file) = std::env::var("BENCH_JSON") {
        std::fs::write(file, serde_json::Value::Object(out).to_string())
            .expect("writable BENCH_JSON");
    }
}
