//! The tetherball thesis's function benchmarks for the contextual ES/REPS family:
//! contextual sphere and Rosenbrock (x = θ + G s, s ~ U[1, 2]^C, reward −f(x)),
//! 8-D with a 4-D context and 15-D with a 1-D context, 200 samples per update for
//! the REPS family and C-MORE, default population for C-CMA-ES.
//!
//! Regret is that of the greedy policy (the upper-level mean) on a fixed sample
//! of 50 test contexts. Writes `docs/es_<problem>.svg` learning curves and prints
//! a markdown table. Run: `cargo bench --bench es_functions` (env `ES_EVALUATIONS`
//! sets the budget per run, default 40000).
//!
//! `ES_PROTOCOL=thesis` runs the thesis' own settings instead (its §5.1.6, the
//! "optimum performance" experiment): 200 samples per iteration for every method
//! (C-CMA-ES λ = 200), ε = 0.5, quadratic value features, Σ₀ = 1000 I for C-REPS
//! and CREPS-CMA, Σ₀ = I with H₀ = −150 and γ = 0.8 for C-MORE (quadratic policy
//! features, φ(s) = ϕ(s)), σ₀ = 1 for C-CMA-ES, mean 0, 5 trials; the table gives
//! the mean (what the thesis plots) and the median, curves go to
//! `docs/es_thesis_<problem>.svg`.

use apprentice::core::es::Sample;
use apprentice::core::optimizer::{
    Cancel, OptimizerSettings, OptimizerState, SearchBox, StartData,
};
use plotters::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde_json::json;

#[derive(Clone, Copy)]
enum Function {
    Sphere,
    Rosenbrock,
}

struct Problem {
    name: String,
    function: Function,
    n: usize,
    c: usize,
    g: Vec<f64>,
}

impl Problem {
    fn new(function: Function, n: usize, c: usize, seed: u64) -> Problem {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let g = (0..n * c).map(|_| rng.sample(StandardNormal)).collect();
        let label = match function {
            Function::Sphere => "sphere",
            Function::Rosenbrock => "rosenbrock",
        };
        Problem {
            name: format!("{label}-{n}d-{c}c"),
            function,
            n,
            c,
            g,
        }
    }

    fn cost(&self, theta: &[f64], s: &[f64]) -> f64 {
        let x: Vec<f64> = (0..self.n)
            .map(|i| {
                theta[i]
                    + (0..self.c)
                        .map(|j| self.g[i * self.c + j] * s[j])
                        .sum::<f64>()
            })
            .collect();
        match self.function {
            Function::Sphere => x.iter().map(|v| v * v).sum(),
            Function::Rosenbrock => x
                .windows(2)
                .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
                .sum(),
        }
    }
}

/// Whose settings a benchmark run uses.
#[derive(Clone, Copy, PartialEq)]
enum Protocol {
    /// Ours: σ = 1 for every method, C-CMA-ES at its default population.
    Ours,
    /// The thesis' §5.1.6 settings.
    Thesis,
}

impl Protocol {
    fn kinds(self) -> &'static [&'static str] {
        match self {
            Protocol::Ours => &["creps", "creps-cma", "cecer", "ccmaes", "cmore"],
            Protocol::Thesis => &["creps", "creps-cma", "ccmaes", "cmore"],
        }
    }

    fn trials(self) -> u64 {
        match self {
            Protocol::Ours => 3,
            Protocol::Thesis => 5,
        }
    }
}

fn settings(kind: &str, n: usize, protocol: Protocol) -> OptimizerSettings {
    let mut object = json!({"kind": kind, "mean": vec![0.0; n], "sigma": 1.0});
    if kind != "ccmaes" {
        object["samples_per_update"] = json!(200);
        object["pool_size"] = json!(200);
    }
    if protocol == Protocol::Thesis {
        let quadratic = json!({"kind": "quadratic"});
        match kind {
            "creps" | "creps-cma" => {
                object["sigma"] = json!(1000f64.sqrt());
                object["epsilon"] = json!(0.5);
                object["baseline_features"] = quadratic;
            }
            "cmore" => {
                object["epsilon"] = json!(0.5);
                object["gamma"] = json!(0.8);
                object["min_entropy"] = json!(-150.0);
                object["policy_features"] = quadratic;
            }
            _ => {
                object["population"] = json!(200);
                object["baseline_features"] = quadratic;
            }
        }
    }
    OptimizerSettings::parse(&object).expect("benchmark settings are valid")
}

/// Runs one optimiser for `evaluations` episodes; returns (evaluations, greedy regret) points.
fn run(
    problem: &Problem,
    kind: &str,
    evaluations: usize,
    seed: u64,
    protocol: Protocol,
) -> Vec<(f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let test_contexts: Vec<Vec<f64>> = (0..50)
        .map(|_| (0..problem.c).map(|_| rng.random_range(1.0..2.0)).collect())
        .collect();
    let context_box = SearchBox {
        lower: vec![1.0; problem.c],
        upper: vec![2.0; problem.c],
    };
    let mut state = OptimizerState::start(
        &settings(kind, problem.n, protocol),
        &StartData {
            parameter_dim: problem.n,
            context_dim: problem.c,
            bounds: None,
            context_box: &context_box,
            demonstrations: &[],
            start_from: None,
            seed,
        },
    )
    .expect("start");
    let regret = |state: &OptimizerState| {
        test_contexts
            .iter()
            .map(|s| problem.cost(&state.greedy(s).expect("a distribution"), s))
            .sum::<f64>()
            / test_contexts.len() as f64
    };
    let rule = state.update_rule().expect("ES optimisers update");
    let mut curve = vec![(0.0, regret(&state))];
    let mut told: Vec<Sample> = Vec::new();
    let mut generation_samples = 0;
    for number in 1..=evaluations as u64 {
        let s: Vec<f64> = (0..problem.c).map(|_| rng.random_range(1.0..2.0)).collect();
        let proposal = state.ask(seed, number, &s).expect("ask");
        told.push(Sample {
            reward: -problem.cost(&proposal.weights, &s),
            context: s,
            theta: proposal.weights,
            generation: proposal.generation,
        });
        generation_samples += 1;
        if generation_samples == rule.samples_needed {
            let recent = |n: usize| told[told.len().saturating_sub(n)..].to_vec();
            let samples = match rule.pool {
                apprentice::core::es::SamplePool::CurrentGeneration => recent(rule.samples_needed),
                apprentice::core::es::SamplePool::Recent(n) => recent(n),
                apprentice::core::es::SamplePool::Best(n) => {
                    let mut best = told.clone();
                    best.sort_by(|a, b| b.reward.total_cmp(&a.reward));
                    best.truncate(n);
                    best
                }
            };
            state
                .update(&samples, &Cancel::new())
                .expect("not cancelled");
            generation_samples = 0;
            curve.push((number as f64, regret(&state).max(1e-300)));
        }
    }
    curve
}

fn plot(
    problem: &Problem,
    curves: &[(&str, Vec<(f64, f64)>)],
    protocol: Protocol,
) -> Result<(), Box<dyn std::error::Error>> {
    let prefix = match protocol {
        Protocol::Ours => "es",
        Protocol::Thesis => "es_thesis",
    };
    let path = format!(
        "{}/docs/{prefix}_{}.svg",
        env!("CARGO_MANIFEST_DIR"),
        problem.name
    );
    let root = SVGBackend::new(&path, (720, 440)).into_drawing_area();
    root.fill(&WHITE)?;
    let x_max = curves
        .iter()
        .flat_map(|(_, c)| c.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let (lo, hi) = curves
        .iter()
        .flat_map(|(_, c)| c.iter().map(|p| p.1))
        .fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!("greedy regret, {} (floored at 1e-12)", problem.name),
            ("sans-serif", 18),
        )
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..x_max, (lo.max(1e-12) / 2.0..hi * 2.0).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("evaluations")
        .y_desc("regret")
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0e}"))
        .draw()?;
    let colors = [RED, BLUE, GREEN, MAGENTA, BLACK];
    for ((name, curve), color) in curves.iter().zip(colors) {
        chart
            .draw_series(LineSeries::new(
                curve.iter().map(|p| (p.0, p.1.max(lo.max(1e-12)))),
                color,
            ))?
            .label(*name)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn main() {
    let evaluations: usize = std::env::var("ES_EVALUATIONS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40_000);
    let problems = [
        Problem::new(Function::Sphere, 8, 4, 1),
        Problem::new(Function::Rosenbrock, 8, 4, 2),
        Problem::new(Function::Sphere, 15, 1, 3),
        Problem::new(Function::Rosenbrock, 15, 1, 4),
    ];
    let protocol = match std::env::var("ES_PROTOCOL").as_deref() {
        Ok("thesis") => Protocol::Thesis,
        Ok("ours") | Err(_) => Protocol::Ours,
        Ok(other) => panic!("ES_PROTOCOL is `ours` or `thesis`, not {other:?}"),
    };
    let kinds = protocol.kinds();
    let trials = protocol.trials();
    println!(
        "greedy regret after {evaluations} evaluations, {trials} trials: {}\n",
        match protocol {
            Protocol::Ours => "median",
            Protocol::Thesis => "mean (median)",
        }
    );
    println!("| problem | {} |", kinds.join(" | "));
    println!("|---|{}", "---|".repeat(kinds.len()));
    for problem in &problems {
        let mut row = Vec::new();
        let mut curves = Vec::new();
        for &kind in kinds {
            let mut finals: Vec<(f64, Vec<(f64, f64)>)> = (0..trials)
                .map(|seed| {
                    let curve = run(problem, kind, evaluations, 10 + seed, protocol);
                    (curve.last().map_or(f64::NAN, |p| p.1), curve)
                })
                .collect();
            finals.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mean = finals.iter().map(|f| f.0).sum::<f64>() / finals.len() as f64;
            let (median, curve) = finals.swap_remove(finals.len() / 2);
            row.push(match protocol {
                Protocol::Ours => format!("{median:.2e}"),
                Protocol::Thesis => format!("{mean:.2e} ({median:.2e})"),
            });
            curves.push((kind, curve));
        }
        println!("| {} | {} |", problem.name, row.join(" | "));
        if let Err(error) = plot(problem, &curves, protocol) {
            eprintln!("plot of {} failed: {error}", problem.name);
        }
    }
}
