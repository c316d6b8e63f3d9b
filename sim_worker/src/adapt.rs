//! Adaptation to new contexts, the protocol of the c-GPLVM paper: for each of K
//! held-out contexts, a fresh run (on the same demonstrations and latent model)
//! gets T sequential trials at that one context; the result is the best reward
//! after each trial, summarized over contexts as a median.

use std::io::Write;
use std::path::{Path, PathBuf};

use plotters::prelude::*;
use serde_json::Value;

use crate::client::Client;
use crate::experiment::run_body;
use crate::tasks::{stream_rng, TaskModel};

/// Stream of the held-out contexts (apart from demonstrations and evaluation).
const ADAPT_STREAM: u64 = 1 << 42;

/// One context's adaptation: the reward of every trial, in order.
#[derive(Debug, Clone, PartialEq)]
pub struct Adaptation {
    /// The context all trials ran at.
    pub context: Vec<f64>,
    /// The run.
    pub run: i64,
    /// Reward of trial 1..=T.
    pub rewards: Vec<f64>,
    /// Success of trial 1..=T, where the task has a criterion.
    pub successes: Vec<Option<bool>>,
    /// Reward of the run's greedy policy after the last trial, where the
    /// optimizer has one.
    pub greedy: Option<f64>,
}

impl Adaptation {
    /// Best reward after each trial.
    pub fn best_so_far(&self) -> Vec<f64> {
        self.rewards
            .iter()
            .scan(f64::NEG_INFINITY, |best, r| {
                *best = best.max(*r);
                Some(*best)
            })
            .collect()
    }
}

/// The K held-out contexts for `seed`.
pub fn contexts(task: &dyn TaskModel, k: usize, seed: u64) -> Vec<Vec<f64>> {
    (0..k)
        .map(|i| task.sample_context(&mut stream_rng(seed, ADAPT_STREAM + i as u64)))
        .collect()
}

/// Stream of the random start points (apart from the contexts).
const START_STREAM: u64 = 1 << 43;

/// Random initial search distributions: a run's start mean is the search-space
/// point of a random demonstration (its weights, or its latent point) and its
/// start σ is `scale` times the demonstrations' per-coordinate standard
/// deviation there, given to the optimizer as `mean` and `sigma`.
#[derive(Debug, Clone, PartialEq)]
pub struct RandomStart {
    /// The demonstrations' points in the run's search space.
    pub points: Vec<Vec<f64>>,
    /// Start σ per coordinate.
    pub sigma: Vec<f64>,
}

/// Per coordinate, the mean and the (population) standard deviation of `points`.
fn spread(points: &[Vec<f64>]) -> Vec<(f64, f64)> {
    let n = points.len() as f64;
    (0..points.first().map_or(0, Vec::len))
        .map(|j| {
            let m = points.iter().map(|p| p[j]).sum::<f64>() / n;
            let v = points.iter().map(|p| (p[j] - m).powi(2)).sum::<f64>() / n;
            (m, v.sqrt())
        })
        .collect()
}

impl RandomStart {
    /// From the demonstrations' `points`, σ = `scale` × their standard deviation
    /// (at least 1e-6).
    pub fn new(points: Vec<Vec<f64>>, scale: f64) -> anyhow::Result<Self> {
        anyhow::ensure!(
            points.len() >= 2,
            "a random start needs 2 or more demonstrations"
        );
        let sigma = spread(&points)
            .into_iter()
            .map(|(_, sd)| (scale * sd).max(1e-6))
            .collect();
        Ok(RandomStart { points, sigma })
    }

    /// The start of run `index` of `seed`: `settings` with `mean` and `sigma` set.
    pub fn settings(&self, settings: Option<&Value>, seed: u64, index: u64) -> Value {
        let mut rng = stream_rng(seed, START_STREAM + index);
        let pick = rand::Rng::random_range(&mut rng, 0..self.points.len());
        let mut out = settings.cloned().unwrap_or_else(|| serde_json::json!({}));
        out["mean"] = serde_json::json!(self.points[pick]);
        out["sigma"] = serde_json::json!(self.sigma);
        out
    }
}

/// The `search_box` setting of a box centred on the demonstrations' mean
/// point, `k` standard deviations of their points wide on each side per
/// coordinate: unlike the bounding box of the points, it does not grow with
/// the number of demonstrations (their extremes do).
pub fn spread_box(points: &[Vec<f64>], k: f64) -> anyhow::Result<Value> {
    anyhow::ensure!(
        points.len() >= 2 && k > 0.0,
        "a spread box needs 2 or more points and k > 0"
    );
    let (lower, upper): (Vec<f64>, Vec<f64>) = spread(points)
        .into_iter()
        .map(|(m, sd)| {
            let half = (k * sd).max(1e-6);
            (m - half, m + half)
        })
        .unzip();
    Ok(serde_json::json!({"lower": lower, "upper": upper}))
}

/// The search-space points of the task's demonstrations: their stored
/// weights, or the latent points of `model`.
pub async fn demonstration_points(
    client: &Client,
    task_id: i64,
    model: Option<i64>,
) -> anyhow::Result<Vec<Vec<f64>>> {
    if let Some(model) = model {
        let answer = client
            .get(&format!("/v1/tasks/{task_id}/models/{model}"))
            .await?;
        return Ok(serde_json::from_value(answer["latent"].clone())?);
    }
    let mut points = Vec::new();
    let mut after = 0;
    loop {
        let page = client
            .get(&format!(
                "/v1/tasks/{task_id}/demonstrations?limit=1000&after={after}"
            ))
            .await?;
        for item in page["items"].as_array().into_iter().flatten() {
            points.push(serde_json::from_value(item["weights"].clone())?);
        }
        match page["next_after"].as_i64() {
            Some(next) => after = next,
            None => return Ok(points),
        }
    }
}

/// How `adapt` creates and works its run.
#[derive(Debug, Clone, Copy)]
pub struct AdaptRun<'a> {
    /// Optimizer kind.
    pub kind: &'a str,
    /// Extra optimizer settings (a JSON object).
    pub settings: Option<&'a Value>,
    /// Latent model to search in, if any.
    pub model: Option<i64>,
    /// Ask the server for the trajectory (else the task decodes the weights).
    pub include_trajectory: bool,
}

/// Runs `trials` sequential trials of a new run at `context`, then evaluates
/// the run's greedy policy there once (not told).
pub async fn adapt(
    client: &Client,
    task_id: i64,
    task: &dyn TaskModel,
    run: AdaptRun<'_>,
    context: &[f64],
    trials: usize,
    seed: u64,
) -> anyhow::Result<Adaptation> {
    let body = run_body(run.kind, run.settings, run.model, seed)?;
    let run_id = client.create_run(task_id, &body).await?;
    let (run, include_trajectory) = (run_id, run.include_trajectory);
    let mut rewards = Vec::with_capacity(trials);
    let mut successes = Vec::with_capacity(trials);
    for _ in 0..trials {
        let trial = client
            .ask(
                run,
                context,
                "apprentice-sim adapt",
                include_trajectory,
                &|| false,
            )
            .await?;
        let out = task.episode(
            &trial.weights,
            trial.trajectory,
            context,
            trial.number as u64,
        );
        client.tell(run, trial.id, out.reward, out.success).await?;
        rewards.push(out.reward);
        successes.push(out.success);
    }
    let list: Vec<String> = context.iter().map(|c| format!("{c}")).collect();
    let policy = client
        .get(&format!("/v1/runs/{run}/policy?context={}", list.join(",")))
        .await?;
    let greedy = match policy["weights"].as_array() {
        Some(_) => {
            let weights: Vec<f64> = serde_json::from_value(policy["weights"].clone())?;
            let trajectory: Option<Vec<Vec<f64>>> =
                serde_json::from_value(policy["trajectory"].clone())?;
            Some(task.episode(&weights, trajectory, context, 0).reward)
        }
        None => None,
    };
    Ok(Adaptation {
        context: context.to_vec(),
        run,
        rewards,
        successes,
        greedy,
    })
}

/// The `q`-quantile of `values` (0 ≤ q ≤ 1, linear between order statistics;
/// NaN when empty): q = 0.5 is the median, 0.25 and 0.75 the quartiles.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        return f64::NAN;
    }
    let at = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    v[lo] + (at - lo as f64) * (v[hi] - v[lo])
}

/// The median of `values` (NaN when empty).
pub fn median(values: &[f64]) -> f64 {
    quantile(values, 0.5)
}

/// The precision score of the c-GPLVM paper, −log10(−R), for rewards R < 0
/// (capped at 12: a reward within 1e-12 of zero is exact).
pub fn precision(reward: f64) -> f64 {
    -(-reward).max(1e-12).log10()
}

/// Lower quartile, median and upper quartile of some values.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quartiles {
    /// 25 % quantile.
    pub lower: f64,
    /// Median.
    pub median: f64,
    /// 75 % quantile.
    pub upper: f64,
}

impl Quartiles {
    /// The quartiles of `values`.
    pub fn of(values: &[f64]) -> Quartiles {
        Quartiles {
            lower: quantile(values, 0.25),
            median: median(values),
            upper: quantile(values, 0.75),
        }
    }
}

/// One trial of an adaptation study, over its contexts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrialSummary {
    /// −log10(−R) of the best trial so far.
    pub best: Quartiles,
    /// −log10(−R) of this trial alone.
    pub trial: Quartiles,
    /// Fraction of contexts with a success so far, where the task has a criterion.
    pub reached: Option<f64>,
}

/// Per trial t: the quartiles over contexts of the best −log10(−R) so far and
/// of trial t's own, and the fraction of contexts with a success so far.
pub fn summary(adaptations: &[Adaptation]) -> Vec<TrialSummary> {
    let trials = adaptations
        .iter()
        .map(|a| a.rewards.len())
        .min()
        .unwrap_or(0);
    let best: Vec<Vec<f64>> = adaptations.iter().map(Adaptation::best_so_far).collect();
    (0..trials)
        .map(|t| {
            let scores: Vec<f64> = best.iter().map(|b| precision(b[t])).collect();
            let own: Vec<f64> = adaptations
                .iter()
                .map(|a| precision(a.rewards[t]))
                .collect();
            let flagged = adaptations.iter().all(|a| a.successes[t].is_some());
            let reached = adaptations
                .iter()
                .filter(|a| a.successes[..=t].contains(&Some(true)))
                .count();
            TrialSummary {
                best: Quartiles::of(&scores),
                trial: Quartiles::of(&own),
                reached: flagged.then(|| reached as f64 / adaptations.len() as f64),
            }
        })
        .collect()
}

/// Writes `NAME_adapt.csv` (every trial), `NAME_adapt_summary.csv` (per
/// trial, the quartiles over contexts of the best and of the trial's own
/// −log10(−R)) and `NAME_adapt.svg` (both medians with their quartile bands,
/// every context's best-so-far curve behind them) into `dir`; returns the SVG
/// path.
pub fn write_outputs(
    dir: &Path,
    name: &str,
    title: &str,
    adaptations: &[Adaptation],
) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let mut csv = std::fs::File::create(dir.join(format!("{name}_adapt.csv")))?;
    writeln!(
        csv,
        "context_index,run,trial,reward,best_reward,success,context"
    )?;
    let mut greedy = std::fs::File::create(dir.join(format!("{name}_greedy.csv")))?;
    writeln!(greedy, "context_index,run,greedy_reward")?;
    for (i, a) in adaptations.iter().enumerate() {
        let reward = a.greedy.map_or(String::new(), |g| g.to_string());
        writeln!(greedy, "{i},{},{reward}", a.run)?;
        for (t, (reward, best)) in a.rewards.iter().zip(a.best_so_far()).enumerate() {
            let success = a.successes[t].map_or(String::new(), |s| u8::from(s).to_string());
            let context: Vec<String> = a.context.iter().map(|c| format!("{c}")).collect();
            writeln!(
                csv,
                "{i},{},{},{reward},{best},{success},\"{}\"",
                a.run,
                t + 1,
                context.join(" ")
            )?;
        }
    }
    let mut table = std::fs::File::create(dir.join(format!("{name}_adapt_summary.csv")))?;
    writeln!(
        table,
        "trial,best_q1,best_median,best_q3,trial_q1,trial_median,trial_q3,reached"
    )?;
    for (t, s) in summary(adaptations).iter().enumerate() {
        let reached = s.reached.map_or(String::new(), |r| r.to_string());
        let (b, o) = (s.best, s.trial);
        writeln!(
            table,
            "{},{},{},{},{},{},{},{reached}",
            t + 1,
            b.lower,
            b.median,
            b.upper,
            o.lower,
            o.median,
            o.upper
        )?;
    }
    let svg = dir.join(format!("{name}_adapt.svg"));
    plot(&svg, title, adaptations).map_err(|e| anyhow::anyhow!("plot {}: {e}", svg.display()))?;
    Ok(svg)
}

/// Every context's best −log10(−R) so far (grey); over contexts, the median
/// best so far (blue) and the median of each trial's own score (orange), each
/// with its quartile band.
fn plot(
    path: &Path,
    title: &str,
    adaptations: &[Adaptation],
) -> Result<(), Box<dyn std::error::Error>> {
    let curves: Vec<Vec<f64>> = adaptations
        .iter()
        .map(|a| a.best_so_far().into_iter().map(precision).collect())
        .collect();
    let rows = summary(adaptations);
    let trials = rows.len().max(1) as f64;
    let (lo, hi) = curves
        .iter()
        .flatten()
        .chain(rows.iter().map(|r| &r.trial.lower))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        });
    let pad = ((hi - lo) * 0.05).max(1e-3);
    let root = SVGBackend::new(path, (760, 440)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(1.0..trials, (lo - pad)..(hi + pad))?;
    chart
        .configure_mesh()
        .x_desc("trials at the new context")
        .y_desc("−log10(−R): best so far (blue), trial's own (orange)")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()?;
    for curve in &curves {
        chart.draw_series(LineSeries::new(
            curve.iter().enumerate().map(|(t, v)| ((t + 1) as f64, *v)),
            RGBColor(200, 200, 200),
        ))?;
    }
    let orange = RGBColor(230, 120, 0);
    for (own, colour) in [(true, orange), (false, BLUE)] {
        let of = |r: &TrialSummary| if own { r.trial } else { r.best };
        let band: Vec<(f64, f64)> = rows
            .iter()
            .enumerate()
            .map(|(t, r)| ((t + 1) as f64, of(r).upper))
            .chain(
                rows.iter()
                    .enumerate()
                    .rev()
                    .map(|(t, r)| ((t + 1) as f64, of(r).lower)),
            )
            .collect();
        chart.draw_series(std::iter::once(Polygon::new(band, colour.mix(0.15))))?;
        chart.draw_series(LineSeries::new(
            rows.iter()
                .enumerate()
                .map(|(t, r)| ((t + 1) as f64, of(r).median)),
            colour.stroke_width(3),
        ))?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn adaptation(rewards: &[f64], successes: &[bool]) -> Adaptation {
        Adaptation {
            context: vec![0.5],
            run: 1,
            rewards: rewards.to_vec(),
            successes: successes.iter().map(|s| Some(*s)).collect(),
            greedy: None,
        }
    }

    #[test]
    fn medians_and_precision() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), 2.5);
        assert!(median(&[]).is_nan());
        assert_eq!(quantile(&[4.0, 1.0, 2.0, 3.0], 0.25), 1.75);
        assert_eq!(quantile(&[4.0, 1.0, 2.0, 3.0], 1.0), 4.0);
        assert!((precision(-1e-4) - 4.0).abs() < 1e-12);
        assert_eq!(precision(0.0), 12.0);
    }

    #[test]
    fn summary_takes_the_best_so_far_per_context() {
        let a = adaptation(&[-1e-2, -1e-5, -1e-3], &[false, true, false]);
        let b = adaptation(&[-1e-1, -1e-1, -1e-3], &[false, false, false]);
        let c = adaptation(&[-1e-3, -1e-2, -1e-6], &[false, false, true]);
        assert_eq!(a.best_so_far(), vec![-1e-2, -1e-5, -1e-5]);
        let s = summary(&[a.clone(), b, c]);
        assert_eq!(s.len(), 3);
        let close = |x: f64, y: f64| (x - y).abs() < 1e-12;
        assert!(close(s[0].best.median, 2.0));
        assert!(close(s[1].best.median, 3.0));
        assert!(close(s[2].best.median, 5.0));
        // Trial 2 alone scores 5, 1 and 2: quartiles 1.5, 2, 3.5.
        let t = s[1].trial;
        assert!(close(t.lower, 1.5) && close(t.median, 2.0) && close(t.upper, 3.5));
        // The best so far is never below the trial's own score.
        assert!(s.iter().all(|r| r.best.median >= r.trial.median));
        assert_eq!(
            s.iter().map(|r| r.reached.unwrap()).collect::<Vec<_>>(),
            vec![0.0, 1.0 / 3.0, 2.0 / 3.0]
        );

        let dir = tempfile::tempdir().unwrap();
        let svg = write_outputs(dir.path(), "x", "t", &[a]).unwrap();
        assert!(std::fs::read_to_string(svg).unwrap().contains("polyline"));
        let csv = std::fs::read_to_string(dir.path().join("x_adapt.csv")).unwrap();
        assert_eq!(csv.lines().count(), 4);
        let greedy = std::fs::read_to_string(dir.path().join("x_greedy.csv")).unwrap();
        assert_eq!(greedy.lines().count(), 2);
        let table = std::fs::read_to_string(dir.path().join("x_adapt_summary.csv")).unwrap();
        assert_eq!(table.lines().nth(2).unwrap(), "2,5,5,5,5,5,5,1");
    }

    #[test]
    fn random_starts_pick_a_demonstration_and_scale_its_spread() {
        let start = RandomStart::new(vec![vec![0.0, 1.0], vec![2.0, 1.0]], 0.5).unwrap();
        assert_eq!(start.sigma, vec![0.5, 1e-6]);
        let a = start.settings(Some(&serde_json::json!({"best": 3})), 1, 0);
        assert_eq!(a["best"], 3);
        let mean: Vec<f64> = serde_json::from_value(a["mean"].clone()).unwrap();
        assert!(start.points.contains(&mean));
        assert_eq!(
            a,
            start.settings(Some(&serde_json::json!({"best": 3})), 1, 0)
        );
        assert!(RandomStart::new(vec![vec![1.0]], 1.0).is_err());
    }

    #[test]
    fn a_spread_box_is_the_mean_plus_minus_k_standard_deviations() {
        let points = vec![
            vec![0.0, 1.0],
            vec![2.0, 1.0],
            vec![1.0, 1.0],
            vec![1.0, 1.0],
        ];
        // Coordinate 0: mean 1, sd √0.5; coordinate 1 is flat.
        let b = spread_box(&points, 2.0).unwrap();
        let half = 2.0 * 0.5f64.sqrt();
        assert_eq!(b["lower"][0].as_f64().unwrap(), 1.0 - half);
        assert_eq!(b["upper"][0].as_f64().unwrap(), 1.0 + half);
        assert_eq!(b["upper"][1].as_f64().unwrap(), 1.0 + 1e-6);
        assert!(spread_box(&points[..1], 1.0).is_err());
        assert!(spread_box(&points, 0.0).is_err());
    }
}
