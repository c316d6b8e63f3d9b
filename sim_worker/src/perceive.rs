//! The motion-library thesis' perception coupling on `strokes`, through the
//! HTTP API: an eigenforce library of the demonstrations, perception models
//! (each extractor × head) fitted on the demonstrations' images, their
//! train/validation/test errors against predicting the mean; then, for new
//! images of held-out target strokes, PoWER in the library's space started
//! from the perception model's prediction, from a random demonstration's point
//! (the thesis' start) and from the demonstrations' mean, counting the trials
//! to a target reward.

use std::io::Write;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::adapt::{self, AdaptRun, RandomStart};
use crate::client::{id_of, Client};
use crate::experiment::{fit_model, setup, LatentSpec};
use crate::tasks::strokes::Strokes;
use crate::tasks::{stream_rng, TaskModel};

/// Stream of the held-out target images' pen and position jitter.
const TARGET_IMAGE_STREAM: u64 = 1 << 44;
/// How often a perception fit is polled.
const POLL_INTERVAL: Duration = Duration::from_millis(500);
/// Longest wait for a perception fit.
const FIT_TIMEOUT: Duration = Duration::from_secs(3600);

/// What `perceive` does.
#[derive(Debug, Clone)]
pub struct PerceiveConfig {
    /// Demonstrations (each with its image).
    pub demos: usize,
    /// Components of the eigenforce library (joint).
    pub library_dim: u32,
    /// Perception settings to fit, each a JSON object.
    pub perception: Vec<Value>,
    /// Held-out target strokes.
    pub contexts: usize,
    /// PoWER runs per target and start.
    pub inits: usize,
    /// PoWER trials per run.
    pub trials: usize,
    /// Reward a run must reach.
    pub target_reward: f64,
    /// Start σ = scale × the demonstrations' latent spread (every start).
    pub start_scale: f64,
    /// PoWER settings (a JSON object) besides `mean` and `sigma`.
    pub power: Value,
    /// Seed of everything.
    pub seed: u64,
}

/// One fitted perception model.
#[derive(Debug, Clone)]
pub struct PerceptionFit {
    /// The settings asked for.
    pub request: Value,
    /// Its id.
    pub id: i64,
    /// The server's summary.
    pub summary: Value,
    /// Fit time (ms).
    pub fit_ms: i64,
}

/// The trial at which a run's best reward first reached `target` (1-based).
pub fn trials_to(rewards: &[f64], target: f64) -> Option<usize> {
    rewards.iter().position(|r| *r >= target).map(|i| i + 1)
}

/// Posts a perception model and polls it until it is ready.
async fn fit_perception(
    client: &Client,
    task: i64,
    model: i64,
    request: &Value,
    seed: u64,
) -> anyhow::Result<PerceptionFit> {
    let mut body = request.clone();
    body["seed"] = json!(seed);
    let base = format!("/v1/tasks/{task}/models/{model}/perception");
    let id = id_of(&client.post(&base, &body).await?)?;
    let started = Instant::now();
    loop {
        let p = client.get(&format!("{base}/{id}")).await?;
        match p["status"].as_str() {
            Some("ready") => {
                return Ok(PerceptionFit {
                    request: request.clone(),
                    id,
                    summary: p["summary"].clone(),
                    fit_ms: p["fit_ms"].as_i64().unwrap_or(0),
                })
            }
            Some("failed") => anyhow::bail!("perception fit {request} failed: {}", p["error"]),
            _ => {}
        }
        anyhow::ensure!(
            started.elapsed() < FIT_TIMEOUT,
            "perception fit {request} still {} after {FIT_TIMEOUT:?}",
            p["status"]
        );
        tokio::time::sleep(POLL_INTERVAL).await; // poll interval
    }
}

/// One start of the refinement comparison.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Start {
    Perception,
    RandomDemonstration,
    MeanDemonstration,
}

impl Start {
    const ALL: [Start; 3] = [
        Start::Perception,
        Start::RandomDemonstration,
        Start::MeanDemonstration,
    ];

    fn name(self) -> &'static str {
        match self {
            Start::Perception => "perception",
            Start::RandomDemonstration => "random demonstration",
            Start::MeanDemonstration => "demonstrations' mean",
        }
    }
}

/// Runs the experiment; prints markdown tables and writes CSVs into `out`.
pub async fn perceive(
    client: &Client,
    task: &Strokes,
    config: &PerceiveConfig,
    out: &Path,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(out)?;
    let task_id = setup(client, task, config.demos, config.seed).await?;
    let spec = LatentSpec {
        kind: "eigenforce".into(),
        dim: config.library_dim,
    };
    let model = fit_model(client, task_id, &spec, None, false).await?;
    eprintln!(
        "task {task_id}: {} demonstrations with images, eigenforce library {model} of {} components",
        config.demos, config.library_dim
    );
    let mut fits = Vec::new();
    for request in &config.perception {
        let fit = fit_perception(client, task_id, model, request, config.seed).await?;
        eprintln!("perception {} {request}: {}", fit.id, fit.summary["mse"]);
        fits.push(fit);
    }
    print_fits(&fits, out)?;
    // The refinement uses the model with the lowest validation MSE (never the test).
    let best = fits
        .iter()
        .min_by(|a, b| {
            let v = |f: &PerceptionFit| f.summary["mse"]["validation"].as_f64().unwrap_or(f64::MAX);
            v(a).total_cmp(&v(b))
        })
        .ok_or_else(|| anyhow::anyhow!("no perception settings to fit"))?;
    println!(
        "\nrefinement with perception model {} ({}, lowest validation MSE)\n",
        best.id, best.request
    );
    let points = adapt::demonstration_points(client, task_id, Some(model)).await?;
    let random = RandomStart::new(points.clone(), config.start_scale)?;
    let n = points.len() as f64;
    let mean: Vec<f64> = (0..points[0].len())
        .map(|j| points.iter().map(|p| p[j]).sum::<f64>() / n)
        .collect();
    let mut rows = Vec::new();
    let mut csv = std::fs::File::create(out.join("perception_refinement.csv"))?;
    writeln!(
        csv,
        "context,template,writer,confidence,open_loop_reward,start,init,run,trials_to_target,best_reward"
    )?;
    for (i, context) in adapt::contexts(task, config.contexts, config.seed)
        .iter()
        .enumerate()
    {
        let image = task.target_image(
            context,
            &mut stream_rng(config.seed, TARGET_IMAGE_STREAM + i as u64),
        );
        let prediction = client
            .post(
                &format!(
                    "/v1/tasks/{task_id}/models/{model}/perception/{}/predict",
                    best.id
                ),
                &json!({"image": image.to_json(), "context": context}),
            )
            .await?;
        let predicted: Vec<f64> = serde_json::from_value(prediction["latent"].clone())?;
        let weights: Vec<f64> = serde_json::from_value(prediction["weights"].clone())?;
        let open_loop = task.episode(&weights, None, context, 0).reward;
        let confidence = prediction["confidence"].as_f64().unwrap_or(f64::NAN);
        for start in Start::ALL {
            for init in 0..config.inits {
                let index = (i * config.inits + init) as u64;
                let settings = match start {
                    Start::RandomDemonstration => {
                        random.settings(Some(&config.power), config.seed, index)
                    }
                    Start::Perception | Start::MeanDemonstration => {
                        let mut s = config.power.clone();
                        s["mean"] = json!(if start == Start::Perception {
                            &predicted
                        } else {
                            &mean
                        });
                        s["sigma"] = json!(random.sigma);
                        s
                    }
                };
                let run = AdaptRun {
                    kind: "power",
                    settings: Some(&settings),
                    model: Some(model),
                    include_trajectory: false,
                };
                let a = adapt::adapt(
                    client,
                    task_id,
                    task,
                    run,
                    context,
                    config.trials,
                    config.seed + index,
                )
                .await?;
                let best_reward = a.best_so_far().last().copied().unwrap_or(f64::NAN);
                let reached = trials_to(&a.best_so_far(), config.target_reward);
                writeln!(
                    csv,
                    "{i},{},{},{confidence},{open_loop},{},{init},{},{},{best_reward}",
                    context[0],
                    context[1],
                    start.name(),
                    a.run,
                    reached.map_or(String::new(), |t| t.to_string())
                )?;
                rows.push((start, reached, best_reward, open_loop));
            }
        }
        eprintln!(
            "target {i} {context:?}: open-loop reward {open_loop:.3}, confidence {confidence:.2}"
        );
    }
    print_refinement(config, &rows);
    Ok(())
}

/// The perception fits as a markdown table and a CSV.
fn print_fits(fits: &[PerceptionFit], out: &Path) -> anyhow::Result<()> {
    let mut csv = std::fs::File::create(out.join("perception_fits.csv"))?;
    writeln!(
        csv,
        "features,head,train_mse,validation_mse,test_mse,mean_train_mse,mean_test_mse,test_trajectory_rmse,mean_test_trajectory_rmse,fit_ms"
    )?;
    println!("| features | head | train MSE | val MSE | test MSE | mean-weights test MSE | test trajectory RMSE | mean-weights trajectory RMSE | fit s |");
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for fit in fits {
        let s = &fit.summary;
        let f = |v: &Value| v.as_f64().unwrap_or(f64::NAN);
        let features = fit.request["features"].as_str().unwrap_or("trained");
        let head = fit.request["head"].as_str().unwrap_or("linear");
        println!(
            "| {features} | {head} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.4} | {:.1} |",
            f(&s["mse"]["train"]),
            f(&s["mse"]["validation"]),
            f(&s["mse"]["test"]),
            f(&s["mean_baseline_mse"]["test"]),
            f(&s["test_trajectory_rmse"]),
            f(&s["mean_baseline_test_trajectory_rmse"]),
            fit.fit_ms as f64 / 1000.0
        );
        writeln!(
            csv,
            "{features},{head},{},{},{},{},{},{},{},{}",
            f(&s["mse"]["train"]),
            f(&s["mse"]["validation"]),
            f(&s["mse"]["test"]),
            f(&s["mean_baseline_mse"]["train"]),
            f(&s["mean_baseline_mse"]["test"]),
            f(&s["test_trajectory_rmse"]),
            f(&s["mean_baseline_test_trajectory_rmse"]),
            fit.fit_ms
        )?;
    }
    Ok(())
}

/// The refinement summary per start: runs reaching the target, the median
/// trials to it (runs that never reach it count as "more than T"), the median
/// best reward.
fn print_refinement(config: &PerceiveConfig, rows: &[(Start, Option<usize>, f64, f64)]) {
    let open_loop: Vec<f64> = rows
        .iter()
        .filter(|r| r.0 == Start::Perception)
        .map(|r| r.3)
        .collect();
    println!(
        "open-loop reward of the perception prediction: median {:.3} over {} targets",
        adapt::median(&open_loop),
        open_loop.len() / config.inits.max(1)
    );
    println!(
        "\n| start | runs reaching R ≥ {} | median trials to it | median best reward after {} trials |",
        config.target_reward, config.trials
    );
    println!("|---|---:|---:|---:|");
    for start in Start::ALL {
        let runs: Vec<&(Start, Option<usize>, f64, f64)> =
            rows.iter().filter(|r| r.0 == start).collect();
        let reached = runs.iter().filter(|r| r.1.is_some()).count();
        // Unreached runs sort after every reached one.
        let censored: Vec<f64> = runs
            .iter()
            .map(|r| r.1.map_or((config.trials + 1) as f64, |t| t as f64))
            .collect();
        let median = adapt::median(&censored);
        let median = if median > config.trials as f64 {
            format!("> {}", config.trials)
        } else {
            format!("{median:.0}")
        };
        let best: Vec<f64> = runs.iter().map(|r| r.2).collect();
        println!(
            "| {} | {reached} / {} | {median} | {:.3} |",
            start.name(),
            runs.len(),
            adapt::median(&best)
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trials_to_target_counts_from_one() {
        assert_eq!(trials_to(&[0.1, 0.5, 0.9, 0.95], 0.9), Some(3));
        assert_eq!(trials_to(&[0.1, 0.5], 0.9), None);
        assert_eq!(trials_to(&[0.9], 0.9), Some(1));
    }
}
