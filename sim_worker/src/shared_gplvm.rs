//! The thesis' shared-GPLVM experiments on the simulated embodiments
//! ([`crate::sim::embodiment`]), fitted with the core's `shared-gplvm` kind
//! directly (no server): test MSE (rad²) of the robots' joint targets
//! predicted from human poses against L-BFGS iterations, for
//!
//! * back constraints on the human, on the robot, or none (full training);
//! * full training vs transfer (a model fully trained on the *other* robot
//!   with a back constraint on the human, transferred: only the new robot's
//!   hyperparameters fitted) vs joint training of the human and both robots;
//!
//! over runs that differ in the human recording's noise and the training
//! subsample (the data seed); a run's curve fits once per iteration cap.

use std::fmt::Write as _;
use std::path::Path;
use std::time::Instant;

use apprentice_core::latent::{BackConstraint, LatentModel, ModelSettings, SharedSettings};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::sim::embodiment::{paired_data, Frames, PairedData, Robot};

/// What to run.
#[derive(Debug, Clone)]
pub struct Options {
    /// Runs (data seeds `seed..seed + runs`).
    pub runs: usize,
    /// First data seed.
    pub seed: u64,
    /// Every `stride`-th training frame is kept.
    pub stride: usize,
    /// Every `test_stride`-th test frame is kept.
    pub test_stride: usize,
    /// Latent dimension (the thesis: 5).
    pub latent_dim: usize,
    /// The L-BFGS iteration caps of a curve.
    pub checkpoints: Vec<usize>,
    /// Iterations of the fully trained model a transfer starts from.
    pub base_iters: usize,
}

/// One point of a curve in one run.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    /// The model, e.g. `bc-human`.
    pub model: String,
    /// The robot predicted.
    pub robot: &'static str,
    /// The iteration cap.
    pub cap: usize,
    /// L-BFGS iterations used.
    pub iterations: usize,
    /// Fit (or transfer) time (s).
    pub seconds: f64,
    /// Test MSE of the robot's joint targets (rad²).
    pub mse: f64,
    /// The fit's log-likelihood.
    pub log_likelihood: f64,
}

/// Settings of a shared model over `views` with a back constraint on view
/// `bc` (length-scale √D of the view: a fixed heuristic, not tuned) or none.
fn settings(
    latent_dim: usize,
    views: &[usize],
    bc: Option<usize>,
    max_iters: usize,
) -> ModelSettings {
    let mut s = SharedSettings::new(latent_dim, views.to_vec());
    s.back_constraint = bc.map(|view| BackConstraint {
        view,
        lengthscale: (views[view] as f64).sqrt(),
    });
    s.max_iters = max_iters;
    ModelSettings::from(&s)
}

/// Rows `[human | robots…]` of the frames, for the robots `which`.
fn rows(frames: &Frames, which: &[usize]) -> Vec<Vec<f64>> {
    (0..frames.human.len())
        .map(|i| {
            let mut row = frames.human[i].clone();
            for &r in which {
                row.extend_from_slice(&frames.robots[r][i]);
            }
            row
        })
        .collect()
}

/// Test MSE (rad²) of view `view`'s prediction of robot `robot` from the human poses.
fn test_mse(model: &LatentModel, test: &Frames, view: usize, robot: usize) -> anyhow::Result<f64> {
    let mut sq = 0.0;
    let mut count = 0;
    for (h, r) in test.human.iter().zip(&test.robots[robot]) {
        let mapped = model.map_view(0, view, h)?;
        sq += mapped
            .mean
            .iter()
            .zip(r)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>();
        count += r.len();
    }
    Ok(sq / count as f64)
}

fn fit(settings: ModelSettings, rows: &[Vec<f64>]) -> anyhow::Result<(LatentModel, f64)> {
    let contexts = vec![vec![]; rows.len()];
    let started = Instant::now();
    let model = LatentModel::fit(
        settings,
        rows,
        &contexts,
        &mut ChaCha8Rng::seed_from_u64(0),
        &mut |_, _| true,
    )?;
    Ok((model, started.elapsed().as_secs_f64()))
}

/// Every curve of one run on `data` (robots in the order of [`robots`]).
fn run_once(options: &Options, data: &PairedData, robots: &[Robot]) -> anyhow::Result<Vec<Point>> {
    let q = options.latent_dim;
    let (dh, dr) = (data.train.human[0].len(), data.train.robots[0][0].len());
    let mut points = Vec::new();
    let mut record =
        |model: &str, robot: usize, cap, m: &LatentModel, seconds, view| -> anyhow::Result<()> {
            points.push(Point {
                model: model.to_owned(),
                robot: robots[robot].name,
                cap,
                iterations: m.iterations(),
                seconds,
                mse: test_mse(m, &data.test, view, robot)?,
                log_likelihood: m.log_likelihood(),
            });
            Ok(())
        };
    for robot in 0..robots.len() {
        let pair = rows(&data.train, &[robot]);
        // The fully trained base of the transfer to `robot`: the other robot, BC on the human.
        let other = 1 - robot;
        let (base, _) = fit(
            settings(q, &[dh, dr], Some(0), options.base_iters),
            &rows(&data.train, &[other]),
        )?;
        let target: Vec<Vec<f64>> = data.train.robots[robot].clone();
        for &cap in &options.checkpoints {
            for (name, bc) in [("none", None), ("bc-human", Some(0)), ("bc-robot", Some(1))] {
                let (m, seconds) = fit(settings(q, &[dh, dr], bc, cap), &pair)?;
                record(name, robot, cap, &m, seconds, 1)?;
            }
            let started = Instant::now();
            let t = base.transfer(1, &target, cap, &mut |_| true)?;
            let seconds = started.elapsed().as_secs_f64();
            record(
                &format!("transfer from {}", robots[other].name),
                robot,
                cap,
                &t,
                seconds,
                1,
            )?;
            if robot == 0 {
                let (joint, seconds) = fit(
                    settings(q, &[dh, dr, dr], Some(0), cap),
                    &rows(&data.train, &[0, 1]),
                )?;
                for r in 0..robots.len() {
                    record("joint, both robots", r, cap, &joint, seconds, 1 + r)?;
                }
            }
        }
    }
    Ok(points)
}

/// Runs every curve `options.runs` times; returns the points of all runs.
pub fn run(options: &Options, mut progress: impl FnMut(usize)) -> anyhow::Result<Vec<Point>> {
    let robots = [Robot::tall(), Robot::compact()];
    let mut all = Vec::new();
    for r in 0..options.runs {
        let data = paired_data(
            &robots,
            options.stride,
            options.test_stride,
            options.seed + r as u64,
        );
        all.extend(run_once(options, &data, &robots)?);
        progress(r + 1);
    }
    Ok(all)
}

/// Mean and standard error.
fn mean_se(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, (var / n).sqrt())
}

/// The markdown table of mean ± s.e. over runs: one row per model and robot,
/// one MSE column per cap, then the iterations and seconds at the last cap.
pub fn table(points: &[Point], checkpoints: &[usize]) -> String {
    let mut keys: Vec<(String, &'static str)> = Vec::new();
    for p in points {
        if !keys.iter().any(|k| k.0 == p.model && k.1 == p.robot) {
            keys.push((p.model.clone(), p.robot));
        }
    }
    keys.sort_by(|a, b| a.1.cmp(b.1).then(a.0.cmp(&b.0)));
    let last = *checkpoints.last().unwrap_or(&0);
    let mut out = String::from("| robot | model |");
    for c in checkpoints {
        let _ = write!(out, " MSE @{c} |");
    }
    out.push_str(" iterations @last | seconds @last |\n|---|---|");
    out.push_str(&"---:|".repeat(checkpoints.len() + 2));
    out.push('\n');
    for (model, robot) in keys {
        let _ = write!(out, "| {robot} | {model} |");
        let of = |cap: usize, f: &dyn Fn(&Point) -> f64| {
            let v: Vec<f64> = points
                .iter()
                .filter(|p| p.model == model && p.robot == robot && p.cap == cap)
                .map(f)
                .collect();
            mean_se(&v)
        };
        for &c in checkpoints {
            let (m, se) = of(c, &|p| p.mse);
            let _ = write!(out, " {m:.4} ± {se:.4} |");
        }
        let (it, it_se) = of(last, &|p| p.iterations as f64);
        let (s, s_se) = of(last, &|p| p.seconds);
        let _ = writeln!(out, " {it:.1} ± {it_se:.1} | {s:.3} ± {s_se:.3} |");
    }
    out
}

/// Writes every point as CSV.
pub fn write_csv(points: &[Point], path: &Path) -> anyhow::Result<()> {
    let mut out = String::from("model,robot,cap,iterations,seconds,mse,log_likelihood\n");
    for p in points {
        let _ = writeln!(
            out,
            "{},{},{},{},{:.6},{:.8},{:.6}",
            p.model, p.robot, p.cap, p.iterations, p.seconds, p.mse, p.log_likelihood
        );
    }
    std::fs::write(path, out)?;
    Ok(())
}

/// Writes the paired data of `seed` as CSV files in `dir` (train/test ×
/// human/tall/compact), one frame per line, for peers such as GPy.
pub fn dump(options: &Options, seed: u64, dir: &Path) -> anyhow::Result<()> {
    let robots = [Robot::tall(), Robot::compact()];
    let data = paired_data(&robots, options.stride, options.test_stride, seed);
    std::fs::create_dir_all(dir)?;
    for (split, frames) in [("train", &data.train), ("test", &data.test)] {
        let mut sets = vec![("human".to_owned(), &frames.human)];
        for (robot, rows) in robots.iter().zip(&frames.robots) {
            sets.push((robot.name.to_owned(), rows));
        }
        for (name, rows) in sets {
            let text: String = rows
                .iter()
                .map(|r| {
                    r.iter()
                        .map(|v| format!("{v:.17e}"))
                        .collect::<Vec<_>>()
                        .join(",")
                        + "\n"
                })
                .collect();
            std::fs::write(dir.join(format!("{split}_{name}.csv")), text)?;
        }
    }
    Ok(())
}

/// The peer check's fit: the paired data of `seed` written to `dir` (as
/// [`dump`]) and the human-back-constrained shared model of the human and the
/// `tall` robot fitted on it (at most `max_iters`); returns (log-likelihood,
/// iterations, seconds), also written to `dir/ours.json`.
pub fn peer_fit(
    options: &Options,
    seed: u64,
    dir: &Path,
    max_iters: usize,
) -> anyhow::Result<(f64, usize, f64)> {
    dump(options, seed, dir)?;
    let robots = [Robot::tall(), Robot::compact()];
    let data = paired_data(&robots, options.stride, options.test_stride, seed);
    let (dh, dr) = (data.train.human[0].len(), data.train.robots[0][0].len());
    let (model, seconds) = fit(
        settings(options.latent_dim, &[dh, dr], Some(0), max_iters),
        &rows(&data.train, &[0]),
    )?;
    let result = serde_json::json!({
        "log_likelihood": model.log_likelihood(),
        "iterations": model.iterations(),
        "seconds": seconds,
        "latent_dim": options.latent_dim,
        "iterations_cap": max_iters,
        "lengthscale": (dh as f64).sqrt(),
        "test_mse": test_mse(&model, &data.test, 1, 0)?,
    });
    std::fs::write(
        dir.join("ours.json"),
        serde_json::to_string_pretty(&result)?,
    )?;
    Ok((model.log_likelihood(), model.iterations(), seconds))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_small_run_has_every_curve_and_back_constraints_on_the_human_beat_none() {
        let options = Options {
            runs: 1,
            seed: 1,
            stride: 60,
            test_stride: 40,
            latent_dim: 3,
            checkpoints: vec![40],
            base_iters: 60,
        };
        let points = run(&options, |_| {}).unwrap();
        // 2 robots × (3 full + 1 transfer + joint) at one cap.
        assert_eq!(points.len(), 10);
        assert!(points.iter().all(|p| p.mse.is_finite() && p.mse >= 0.0));
        let mse = |model: &str, robot: &str| {
            points
                .iter()
                .find(|p| p.model == model && p.robot == robot)
                .unwrap()
                .mse
        };
        assert!(mse("bc-human", "tall") < mse("none", "tall"));
        let t = table(&points, &options.checkpoints);
        assert!(t.contains("| compact | transfer from tall |"), "{t}");
    }
}
