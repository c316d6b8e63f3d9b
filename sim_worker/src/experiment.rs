//! Set-up of a task on the server, latent-model fitting, run creation, greedy
//! policy evaluation and the learning curve as CSV and SVG.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use plotters::prelude::*;
use serde_json::{json, Value};

use crate::client::{id_of, Client};
use crate::tasks::{stream_rng, TaskModel};
use crate::worker::{success_rate, EpisodeRecord};

/// Stream of the demonstrations drawn at set-up.
const DEMO_STREAM: u64 = 1 << 40;
/// Stream of the held-out contexts of the policy evaluation.
const EVAL_STREAM: u64 = 1 << 41;
/// How often a model fit is polled.
const POLL_INTERVAL: Duration = Duration::from_millis(500);
/// Longest wait for a model fit.
const FIT_TIMEOUT: Duration = Duration::from_secs(3600);

/// Demonstrations per upload request (images make them large; each request
/// stays far below the server's default 64 MiB demonstration body limit).
const UPLOAD_CHUNK: usize = 1000;

/// Creates the task on the server and uploads `demos` demonstrations (in
/// requests of at most [`UPLOAD_CHUNK`]); returns the task id.
pub async fn setup(
    client: &Client,
    task: &dyn TaskModel,
    demos: usize,
    seed: u64,
) -> anyhow::Result<i64> {
    let id = client.create_task(&task.definition(seed)).await?;
    if demos > 0 {
        let mut rng = stream_rng(seed, DEMO_STREAM);
        let mut stored = 0;
        for chunk in task.demonstrations(demos, &mut rng).chunks(UPLOAD_CHUNK) {
            let bodies = chunk.iter().map(|d| d.to_json()).collect();
            stored += client.upload_demonstrations(id, bodies).await?;
        }
        anyhow::ensure!(
            stored == demos,
            "server stored {stored} of {demos} demonstrations"
        );
    }
    Ok(id)
}

/// A latent model to fit: kind and latent dimension, written `kind:Q`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LatentSpec {
    /// `pca`, `gplvm`, `cgplvm`, `eigenforce` or `vtae`.
    pub kind: String,
    /// Latent dimension Q.
    pub dim: u32,
}

/// The latent kinds a [`LatentSpec`] may name.
const LATENT_KINDS: [&str; 5] = ["pca", "gplvm", "cgplvm", "eigenforce", "vtae"];

impl std::str::FromStr for LatentSpec {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (kind, dim) = s.split_once(':').ok_or("expected KIND:Q, e.g. cgplvm:2")?;
        if !LATENT_KINDS.contains(&kind) {
            return Err(format!(
                "unknown model kind {kind:?} ({})",
                LATENT_KINDS.join(", ")
            ));
        }
        let dim = dim
            .parse()
            .map_err(|e| format!("latent dimension {dim:?}: {e}"))?;
        Ok(Self {
            kind: kind.to_owned(),
            dim,
        })
    }
}

/// [`setup`], then the fit of the `latent` model if one is asked for; returns
/// the task id and the model id.
pub async fn setup_with_model(
    client: &Client,
    task: &dyn TaskModel,
    demos: usize,
    seed: u64,
    latent: Option<&LatentSpec>,
    progress: bool,
) -> anyhow::Result<(i64, Option<i64>)> {
    setup_with_model_options(client, task, demos, seed, latent, None, progress).await
}

/// [`setup_with_model`] with extra model `options` (a JSON object merged into
/// the model's body, e.g. an eigenforce library's `structure`).
pub async fn setup_with_model_options(
    client: &Client,
    task: &dyn TaskModel,
    demos: usize,
    seed: u64,
    latent: Option<&LatentSpec>,
    options: Option<&Value>,
    progress: bool,
) -> anyhow::Result<(i64, Option<i64>)> {
    let task_id = setup(client, task, demos, seed).await?;
    eprintln!(
        "task {task_id}: {} with {demos} demonstrations",
        task.spec()
    );
    let model_id = match latent {
        Some(spec) => Some(fit_model(client, task_id, spec, options, progress).await?),
        None => None,
    };
    Ok((task_id, model_id))
}

/// The stem of an experiment's output files: `TASK_OPTIMIZER[_KINDQ]`.
pub fn output_name(spec: &str, optimizer: &str, latent: Option<&LatentSpec>) -> String {
    let latent = latent.map_or(String::new(), |l| format!("_{}{}", l.kind, l.dim));
    format!("{}_{optimizer}{latent}", spec.replace(':', "_"))
}

/// Starts a model fit and polls it until it is `ready`; returns the model id.
pub async fn fit_model(
    client: &Client,
    task: i64,
    spec: &LatentSpec,
    options: Option<&Value>,
    progress: bool,
) -> anyhow::Result<i64> {
    let mut body = json!({"kind": spec.kind, "latent_dim": spec.dim});
    if let Some(options) = options {
        let map = options
            .as_object()
            .ok_or_else(|| anyhow::anyhow!("model options must be a JSON object"))?;
        for (k, v) in map {
            body[k] = v.clone();
        }
    }
    let model = client
        .post(&format!("/v1/tasks/{task}/models"), &body)
        .await?;
    let id = id_of(&model)?;
    let spinner = match progress {
        true => ProgressBar::new_spinner(),
        false => ProgressBar::hidden(),
    };
    spinner.set_style(
        ProgressStyle::with_template("{spinner} fitting {msg} [{elapsed}]")
            .expect("valid template"),
    );
    let start = Instant::now();
    let mut status = model;
    loop {
        let state = status["status"].as_str().unwrap_or("unknown");
        spinner.set_message(format!(
            "{} model {id}: {state}, {} iterations, log-likelihood {}",
            spec.kind, status["iterations"], status["log_likelihood"]
        ));
        match state {
            "ready" => break,
            "failed" => anyhow::bail!("model {id} failed: {}", status["error"]),
            _ if start.elapsed() > FIT_TIMEOUT => {
                anyhow::bail!("model {id} not ready after {FIT_TIMEOUT:?}")
            }
            _ => {}
        }
        spinner.tick();
        tokio::time::sleep(POLL_INTERVAL).await;
        status = client.get(&format!("/v1/tasks/{task}/models/{id}")).await?;
    }
    spinner.finish_with_message(format!("model {id} ready in {} ms", status["fit_ms"]));
    Ok(id)
}

/// The body of `POST /v1/tasks/{id}/runs`: optimizer `kind` with extra
/// `settings` (a JSON object), weight space or a model's latent space.
pub fn run_body(
    kind: &str,
    settings: Option<&Value>,
    model: Option<i64>,
    seed: u64,
) -> anyhow::Result<Value> {
    let mut optimizer = json!({ "kind": kind });
    if let Some(settings) = settings {
        let map = settings
            .as_object()
            .ok_or_else(|| anyhow::anyhow!("--settings must be a JSON object"))?;
        for (k, v) in map {
            optimizer[k] = v.clone();
        }
    }
    let space = match model {
        Some(id) => json!({"kind": "latent", "model_id": id}),
        None => json!({"kind": "weights"}),
    };
    Ok(json!({"optimizer": optimizer, "space": space, "seed": seed}))
}

/// Mean reward and success rate of the run's greedy policy on held-out contexts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evaluation {
    /// Contexts evaluated.
    pub contexts: usize,
    /// Mean reward.
    pub mean_reward: f64,
    /// Success rate, where the task has a criterion.
    pub success_rate: Option<f64>,
}

/// Evaluates `GET /v1/runs/{run}/policy` on `n` contexts drawn from `seed`
/// (simulated here, not told).
pub async fn evaluate_policy(
    client: &Client,
    run: i64,
    task: &dyn TaskModel,
    n: usize,
    seed: u64,
) -> anyhow::Result<Evaluation> {
    let mut records = Vec::with_capacity(n);
    for i in 0..n {
        let context = task.sample_context(&mut stream_rng(seed, EVAL_STREAM + i as u64));
        let list: Vec<String> = context.iter().map(|c| format!("{c}")).collect();
        let policy = client
            .get(&format!("/v1/runs/{run}/policy?context={}", list.join(",")))
            .await?;
        let weights: Vec<f64> = serde_json::from_value(policy["weights"].clone())?;
        let trajectory: Option<Vec<Vec<f64>>> =
            serde_json::from_value(policy["trajectory"].clone())?;
        let out = task.episode(&weights, trajectory, &context, i as u64);
        records.push(EpisodeRecord {
            number: i as i64,
            generation: 0,
            reward: out.reward,
            success: out.success,
        });
    }
    Ok(Evaluation {
        contexts: n,
        mean_reward: records.iter().map(|r| r.reward).sum::<f64>() / n.max(1) as f64,
        success_rate: success_rate(&records),
    })
}

/// One point of a learning curve: a bin of consecutive episodes.
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    /// Episodes told up to the end of the bin.
    pub episodes: usize,
    /// Mean reward in the bin.
    pub mean_reward: f64,
    /// Success rate in the bin.
    pub success_rate: Option<f64>,
}

/// Bins the records (in ask order) into groups of `bin` episodes.
pub fn learning_curve(records: &[EpisodeRecord], bin: usize) -> Vec<CurvePoint> {
    let bin = bin.max(1);
    records
        .chunks(bin)
        .enumerate()
        .map(|(i, chunk)| CurvePoint {
            episodes: i * bin + chunk.len(),
            mean_reward: chunk.iter().map(|r| r.reward).sum::<f64>() / chunk.len() as f64,
            success_rate: success_rate(chunk),
        })
        .collect()
}

/// Writes `NAME_episodes.csv`, `NAME_curve.csv` and `NAME.svg` into `dir`;
/// returns the SVG path.
pub fn write_outputs(
    dir: &Path,
    name: &str,
    title: &str,
    records: &[EpisodeRecord],
    bin: usize,
) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let mut episodes = std::fs::File::create(dir.join(format!("{name}_episodes.csv")))?;
    writeln!(episodes, "number,generation,reward,success")?;
    for r in records {
        let success = r.success.map_or(String::new(), |s| u8::from(s).to_string());
        writeln!(
            episodes,
            "{},{},{},{success}",
            r.number, r.generation, r.reward
        )?;
    }
    let curve = learning_curve(records, bin);
    let mut file = std::fs::File::create(dir.join(format!("{name}_curve.csv")))?;
    writeln!(file, "episodes,mean_reward,success_rate")?;
    for p in &curve {
        let rate = p.success_rate.map_or(String::new(), |s| format!("{s}"));
        writeln!(file, "{},{},{rate}", p.episodes, p.mean_reward)?;
    }
    let svg = dir.join(format!("{name}.svg"));
    plot(&svg, title, &curve, bin).map_err(|e| anyhow::anyhow!("plot {}: {e}", svg.display()))?;
    Ok(svg)
}

/// Draws the mean reward (and the success rate, where there is one) per bin.
fn plot(
    path: &Path,
    title: &str,
    curve: &[CurvePoint],
    bin: usize,
) -> Result<(), Box<dyn std::error::Error>> {
    let with_success = curve.iter().any(|p| p.success_rate.is_some());
    let height = if with_success { 640 } else { 400 };
    let root = SVGBackend::new(path, (760, height)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = match with_success {
        true => root.split_evenly((2, 1)),
        false => vec![root.clone()],
    };
    let x_max = curve.last().map_or(1, |p| p.episodes) as f64;
    let (lo, hi) = curve
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            (lo.min(p.mean_reward), hi.max(p.mean_reward))
        });
    let pad = ((hi - lo) * 0.05).max(1e-9);
    let mut chart = ChartBuilder::on(&panels[0])
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..x_max, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("episodes")
        .y_desc(format!("mean reward per {bin} episodes"))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()?;
    chart.draw_series(LineSeries::new(
        curve.iter().map(|p| (p.episodes as f64, p.mean_reward)),
        &BLUE,
    ))?;
    if with_success {
        let mut chart = ChartBuilder::on(&panels[1])
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..x_max, 0.0..100.0)?;
        chart
            .configure_mesh()
            .x_desc("episodes")
            .y_desc(format!("success % per {bin} episodes"))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .draw()?;
        let points = curve
            .iter()
            .filter_map(|p| p.success_rate.map(|s| (p.episodes as f64, 100.0 * s)));
        chart.draw_series(LineSeries::new(points, &RED))?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(number: i64, reward: f64, success: Option<bool>) -> EpisodeRecord {
        EpisodeRecord {
            number,
            generation: 0,
            reward,
            success,
        }
    }

    #[test]
    fn curve_bins_consecutive_episodes() {
        let records: Vec<EpisodeRecord> = (0..5)
            .map(|i| record(i, i as f64, Some(i % 2 == 0)))
            .collect();
        let curve = learning_curve(&records, 2);
        assert_eq!(curve.len(), 3);
        assert_eq!(
            (
                curve[0].episodes,
                curve[0].mean_reward,
                curve[0].success_rate
            ),
            (2, 0.5, Some(0.5))
        );
        assert_eq!(
            (
                curve[2].episodes,
                curve[2].mean_reward,
                curve[2].success_rate
            ),
            (5, 4.0, Some(1.0))
        );
    }

    #[test]
    fn outputs_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let records: Vec<EpisodeRecord> =
            (0..30).map(|i| record(i, -(30 - i) as f64, None)).collect();
        let svg = write_outputs(dir.path(), "x", "test", &records, 5).unwrap();
        let text = std::fs::read_to_string(svg).unwrap();
        assert!(text.starts_with("<svg") && text.contains("polyline"));
        let csv = std::fs::read_to_string(dir.path().join("x_curve.csv")).unwrap();
        assert_eq!(csv.lines().count(), 7);
    }

    #[test]
    fn latent_specs_and_run_bodies() {
        let spec: LatentSpec = "cgplvm:2".parse().unwrap();
        assert_eq!(
            spec,
            LatentSpec {
                kind: "cgplvm".into(),
                dim: 2
            }
        );
        assert!("vae:2".parse::<LatentSpec>().is_err());
        assert_eq!("eigenforce:10".parse::<LatentSpec>().unwrap().dim, 10);
        assert!("cgplvm".parse::<LatentSpec>().is_err());
        let body = run_body("creps", Some(&json!({"epsilon": 1.0})), Some(4), 3).unwrap();
        assert_eq!(body["optimizer"], json!({"kind": "creps", "epsilon": 1.0}));
        assert_eq!(body["space"], json!({"kind": "latent", "model_id": 4}));
        assert!(run_body("creps", Some(&json!([1])), None, 3).is_err());
        assert_eq!(
            output_name("sphere:4x1", "bo-ucb", Some(&spec)),
            "sphere_4x1_bo-ucb_cgplvm2"
        );
        assert_eq!(output_name("shoe", "creps", None), "shoe_creps");
    }
}
