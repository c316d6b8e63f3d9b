//! Contextual Bayesian optimisation (`bo-ucb`): the UCB acquisition
//! μ(x, s) + κσ(x, s) of a GP on inputs concat(x, s), maximized over x in a box at
//! a **given** context s, and the policy query argmax_x μ(x, s).
//!
//! The optimiser: `candidates` points of a randomly shifted Halton sequence
//! (Cranley–Patterson rotation, shift drawn from the caller's RNG) in the box,
//! evaluated in one batched prediction (screened by a variance bound once the GP
//! is large, see [`GaussianProcess::best_rows`]); the best `refine` of them are refined by
//! L-BFGS with analytic gradients on the box reparametrisation x = c + h·sin z
//! (smooth, every iterate feasible; see `core::gp::optim`), each within
//! `max_iters` iterations, all within `time_budget_ms`; a refinement whose best
//! point comes within [`MERGE_RADIUS`] of where an earlier one ended stops there
//! (the best candidates usually share one basin). Deterministic given the
//! RNG unless the time budget cuts a refinement short (it is a safety net, far
//! above the usual cost).

use std::time::{Duration, Instant};

use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::gp::dense::Rows;
use crate::gp::GaussianProcess;
use crate::lbfgs::{minimize_in_box, CostTolerance, Lbfgs};

/// σ below this counts as zero for the gradient of the UCB (dσ = dvar / 2σ).
const SIGMA_FLOOR: f64 = 1e-12;
/// Refinement stops at this gradient norm (in the box coordinates)...
const ACQ_TOL_GRAD: f64 = 1e-8;
/// ...or when the acquisition changes by less than this in an iteration; both in
/// units of the targets' std (the refinement works on acquisition / scale).
const ACQ_TOL_COST: f64 = 1e-10;
/// A refinement stops once its best point is within this fraction of the box
/// width (in every coordinate) of the end of an earlier refinement: it is
/// climbing to the same maximum, which is already found. The starts are the
/// best candidates, which usually lie in one basin.
const MERGE_RADIUS: f64 = 1e-3;

/// Errors of the acquisition optimiser.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BoError {
    /// An argument has the wrong size.
    #[error("{what}: expected {expected}, got {found}")]
    Shape {
        /// Which argument.
        what: &'static str,
        /// Size expected.
        expected: usize,
        /// Size found.
        found: usize,
    },
    /// The search box or the context cannot be used.
    #[error("{0}")]
    InvalidBox(&'static str),
    /// A setting cannot be used.
    #[error("{field}: {message}")]
    Setting {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        message: &'static str,
    },
}

/// The exploration weight κ of the UCB; serialized tagged by `kind`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Kappa {
    /// A fixed κ (default 1, the c-GPLVM paper; `bo-cps` uses 2).
    Fixed {
        /// κ ≥ 0.
        value: f64,
    },
    /// The GP-UCB schedule κ_t = sqrt(2 ln(t^{d/2+2} π² / (3δ))).
    GpUcb {
        /// Confidence parameter δ in (0, 1).
        delta: f64,
    },
}

impl Default for Kappa {
    fn default() -> Self {
        Kappa::Fixed { value: 1.0 }
    }
}

impl Kappa {
    /// κ at step `t` (≥ 1; 0 counts as 1) for a search space of dimension `dim`
    /// (the optimized columns x).
    pub fn at(&self, t: usize, dim: usize) -> f64 {
        match *self {
            Kappa::Fixed { value } => value,
            Kappa::GpUcb { delta } => {
                let t = t.max(1) as f64;
                let log_arg = (dim as f64 / 2.0 + 2.0) * t.ln()
                    + (std::f64::consts::PI.powi(2) / (3.0 * delta)).ln();
                (2.0 * log_arg).sqrt()
            }
        }
    }

    /// Checks the parameter (κ finite and ≥ 0; δ in (0, 1)).
    pub fn validate(&self) -> Result<(), BoError> {
        match *self {
            Kappa::Fixed { value } if !(value.is_finite() && value >= 0.0) => {
                Err(BoError::Setting {
                    field: "kappa.value",
                    message: "must be finite and >= 0",
                })
            }
            Kappa::GpUcb { delta } if !(delta > 0.0 && delta < 1.0) => Err(BoError::Setting {
                field: "kappa.delta",
                message: "must be in (0, 1)",
            }),
            _ => Ok(()),
        }
    }
}

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_candidates: usize = 128;
    default_refine: usize = 2;
    default_max_iters: u64 = 20;
    default_time_budget_ms: f64 = 50.0;
}

/// Settings of the acquisition optimiser.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AcquisitionSettings {
    /// Quasi-random candidates evaluated in one batch (default 128).
    #[serde(default = "default_candidates")]
    pub candidates: usize,
    /// Best candidates refined by L-BFGS (default 2; 0 keeps the best candidate).
    #[serde(default = "default_refine")]
    pub refine: usize,
    /// L-BFGS iterations per refinement (default 20).
    #[serde(default = "default_max_iters")]
    pub max_iters: u64,
    /// Wall-clock bound of the whole optimisation in ms (default 50); no
    /// refinement starts or evaluates after it.
    #[serde(default = "default_time_budget_ms")]
    pub time_budget_ms: f64,
}

impl Default for AcquisitionSettings {
    fn default() -> Self {
        AcquisitionSettings {
            candidates: default_candidates(),
            refine: default_refine(),
            max_iters: default_max_iters(),
            time_budget_ms: default_time_budget_ms(),
        }
    }
}

impl AcquisitionSettings {
    /// Checks every setting; the error names the offending field.
    pub fn validate(&self) -> Result<(), BoError> {
        if self.candidates == 0 {
            return Err(BoError::Setting {
                field: "candidates",
                message: "must be at least 1",
            });
        }
        if self.max_iters == 0 {
            return Err(BoError::Setting {
                field: "max_iters",
                message: "must be at least 1",
            });
        }
        if !(self.time_budget_ms.is_finite() && self.time_budget_ms > 0.0) {
            return Err(BoError::Setting {
                field: "time_budget_ms",
                message: "must be a positive number",
            });
        }
        Ok(())
    }
}

/// What is maximized over x.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Acquisition {
    /// μ + κσ (σ the latent posterior std).
    Ucb {
        /// Exploration weight κ (see [`Kappa::at`]).
        kappa: f64,
    },
    /// μ alone (the policy query).
    Mean,
}

impl Acquisition {
    /// The acquisition value from a posterior mean and latent variance.
    pub fn value(&self, mean: f64, variance: f64) -> f64 {
        match *self {
            Acquisition::Ucb { kappa } => mean + kappa * variance.max(0.0).sqrt(),
            Acquisition::Mean => mean,
        }
    }
}

/// The maximizer found.
#[derive(Debug, Clone, PartialEq)]
pub struct Suggestion {
    /// The optimized columns x (inside the box).
    pub x: Vec<f64>,
    /// Acquisition value there.
    pub value: f64,
    /// Posterior mean there (original units).
    pub mean: f64,
    /// Posterior latent std there (original units).
    pub std: f64,
    /// Acquisition evaluations: the candidates plus the refinements' evaluations.
    pub evaluations: usize,
    /// Wall-clock time of the optimisation.
    pub elapsed: Duration,
}

/// Radical inverse of `i` in `base` (the Halton coordinate).
fn radical_inverse(mut i: u64, base: u64) -> f64 {
    let (mut f, mut r) = (1.0, 0.0);
    while i > 0 {
        f /= base as f64;
        r += f * (i % base) as f64;
        i /= base;
    }
    r
}

/// The first `n` primes (the Halton bases).
fn first_primes(n: usize) -> Vec<u64> {
    let mut primes: Vec<u64> = Vec::with_capacity(n);
    let mut candidate = 2;
    while primes.len() < n {
        if primes.iter().all(|p| candidate % p != 0) {
            primes.push(candidate);
        }
        candidate += 1;
    }
    primes
}

/// UCB at context s: maximizes μ(x, s) + κσ(x, s) over x in [`lower`, `upper`].
pub fn maximize_ucb<R: Rng>(
    gp: &GaussianProcess,
    context: &[f64],
    lower: &[f64],
    upper: &[f64],
    kappa: f64,
    settings: &AcquisitionSettings,
    rng: &mut R,
) -> Result<Suggestion, BoError> {
    maximize(
        gp,
        Acquisition::Ucb { kappa },
        context,
        lower,
        upper,
        settings,
        rng,
    )
}

/// The policy query: maximizes the posterior mean μ(x, s) over x in the box.
pub fn maximize_mean<R: Rng>(
    gp: &GaussianProcess,
    context: &[f64],
    lower: &[f64],
    upper: &[f64],
    settings: &AcquisitionSettings,
    rng: &mut R,
) -> Result<Suggestion, BoError> {
    maximize(gp, Acquisition::Mean, context, lower, upper, settings, rng)
}

/// Maximizes `acquisition` over x in [`lower`, `upper`] with the GP input
/// concat(x, `context`) (see the module doc for the method). The box has one
/// entry per optimized column; `context` fills the remaining GP columns.
pub fn maximize<R: Rng>(
    gp: &GaussianProcess,
    acquisition: Acquisition,
    context: &[f64],
    lower: &[f64],
    upper: &[f64],
    settings: &AcquisitionSettings,
    rng: &mut R,
) -> Result<Suggestion, BoError> {
    maximize_merging(
        gp,
        acquisition,
        context,
        (lower, upper),
        settings,
        MERGE_RADIUS,
        rng,
    )
}

/// [`maximize`] with refinements merged at `merge_radius` (see [`MERGE_RADIUS`];
/// a negative radius never merges).
fn maximize_merging<R: Rng>(
    gp: &GaussianProcess,
    acquisition: Acquisition,
    context: &[f64],
    (lower, upper): (&[f64], &[f64]),
    settings: &AcquisitionSettings,
    merge_radius: f64,
    rng: &mut R,
) -> Result<Suggestion, BoError> {
    let started = Instant::now();
    settings.validate()?;
    let nx = lower.len();
    if upper.len() != nx {
        return Err(BoError::Shape {
            what: "upper bounds",
            expected: nx,
            found: upper.len(),
        });
    }
    if nx == 0 {
        return Err(BoError::InvalidBox("the search box has no dimension"));
    }
    if nx + context.len() != gp.dim() {
        return Err(BoError::Shape {
            what: "box plus context dimensions",
            expected: gp.dim(),
            found: nx + context.len(),
        });
    }
    if (0..nx).any(|c| !(lower[c].is_finite() && upper[c].is_finite() && lower[c] <= upper[c])) {
        return Err(BoError::InvalidBox(
            "bounds must be finite with lower <= upper",
        ));
    }
    if context.iter().any(|v| !v.is_finite()) {
        return Err(BoError::InvalidBox("the context must be finite"));
    }
    let deadline = started + Duration::from_secs_f64(settings.time_budget_ms / 1000.0);
    let d = gp.dim();
    let full = |x: &[f64]| -> Vec<f64> { x.iter().chain(context).copied().collect() };

    let bases = first_primes(nx);
    let shift: Vec<f64> = (0..nx).map(|_| rng.random::<f64>()).collect();
    let m = settings.candidates;
    let mut candidates = Vec::with_capacity(m * d);
    for i in 0..m {
        candidates.extend((0..nx).map(|c| {
            let u = (radical_inverse(i as u64 + 1, bases[c]) + shift[c]).fract();
            lower[c] + (upper[c] - lower[c]) * u
        }));
        candidates.extend_from_slice(context);
    }
    // The best `refine` candidates (at least the best one), exact.
    let (best, local) = gp.best_rows(
        Rows {
            data: &candidates,
            n: m,
            d,
        },
        settings.refine.max(1),
        |mean, variance| acquisition.value(mean, variance),
    );
    let row = |i: usize| -> Vec<f64> { candidates[i * d..i * d + nx].to_vec() };
    let (mut best_value, mut best_x) = (best[0].1, row(best[0].0));
    let mut evaluations = m;

    let scale = gp.standardization().scale;
    // On a large GP the refinements climb μ + κσ_local, with σ_local the
    // screening GP's (an upper bound of σ in O(M²) per step, not O(N²)); each
    // refined point then counts with its exact UCB.
    let variance_gp = local.as_ref().unwrap_or(gp);
    let objective = |x: &[f64], grad: &mut [f64]| {
        let (value, dvalue): (f64, Vec<f64>) = match acquisition {
            Acquisition::Mean => {
                let (mean, mean_grad) = gp.mean_with_grad(&full(x));
                (mean, mean_grad[..nx].to_vec())
            }
            Acquisition::Ucb { kappa } => {
                let mut p = variance_gp.predict_with_grad(&full(x));
                if local.is_some() {
                    (p.mean, p.mean_grad) = gp.mean_with_grad(&full(x));
                }
                let sigma = p.variance.sqrt();
                let dsigma = |c: usize| {
                    if sigma > SIGMA_FLOOR {
                        p.variance_grad[c] / (2.0 * sigma)
                    } else {
                        0.0
                    }
                };
                (
                    p.mean + kappa * sigma,
                    (0..nx)
                        .map(|c| p.mean_grad[c] + kappa * dsigma(c))
                        .collect(),
                )
            }
        };
        grad.iter_mut()
            .zip(&dvalue)
            .for_each(|(g, v)| *g = -v / scale);
        Some(-value / scale)
    };
    let budget = Lbfgs {
        memory: crate::gp::fit::BOX_MEMORY,
        max_iters: settings.max_iters,
        max_evaluations: 3 * settings.max_iters as usize + 10,
        deadline: Some(deadline),
        tol_grad: ACQ_TOL_GRAD,
        tol_cost: CostTolerance::Absolute(ACQ_TOL_COST),
        stall: None,
    };
    // Where the refinements so far ended.
    let mut ends: Vec<Vec<f64>> = Vec::new();
    for &(i, ..) in best.iter().take(settings.refine) {
        if Instant::now() > deadline {
            break;
        }
        let at_an_end = |x: &[f64]| {
            ends.iter().any(|end| {
                (0..nx).all(|c| (x[c] - end[c]).abs() <= merge_radius * (upper[c] - lower[c]))
            })
        };
        let found = minimize_in_box(objective, &row(i), lower, upper, &budget, &at_an_end);
        if let Some(found) = found {
            ends.push(found.x.clone());
            evaluations += found.evaluations;
            let value = match local {
                Some(_) => {
                    let p = gp.predict(&full(&found.x));
                    acquisition.value(p.mean, p.variance)
                }
                None => -found.value * scale,
            };
            if value > best_value {
                best_value = value;
                best_x = found.x;
            }
        }
    }
    let p = gp.predict(&full(&best_x));
    Ok(Suggestion {
        value: acquisition.value(p.mean, p.variance),
        mean: p.mean,
        std: p.variance.sqrt(),
        x: best_x,
        evaluations,
        elapsed: started.elapsed(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::{FitSettings, Kernel};
    use faer::Mat;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// The contextual quadratic: optimum x* = (0.5 s, −0.3 s), value 0.
    fn quadratic(x: &[f64], s: f64) -> f64 {
        -((x[0] - 0.5 * s).powi(2) + (x[1] + 0.3 * s).powi(2))
    }

    fn regret(x: &[f64], s: f64) -> f64 {
        -quadratic(x, s)
    }

    /// Default settings with a time budget that never binds (deterministic tests in
    /// unoptimized builds).
    fn settings() -> AcquisitionSettings {
        AcquisitionSettings {
            time_budget_ms: 60_000.0,
            ..AcquisitionSettings::default()
        }
    }

    const LOWER: [f64; 2] = [-1.0, -1.0];
    const UPPER: [f64; 2] = [1.0, 1.0];

    /// A GP on `n` seeded samples of the quadratic, with fitted hyperparameters.
    fn quadratic_gp(n: usize, seed: u64) -> GaussianProcess {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(n, 3, |_, _| rng.random_range(-1.0..1.0));
        let y: Vec<f64> = (0..n)
            .map(|i| quadratic(&[x[(i, 0)], x[(i, 1)]], x[(i, 2)]))
            .collect();
        let mut gp = GaussianProcess::new(Kernel::default_se(3), x.as_ref(), &y).unwrap();
        gp.fit(&FitSettings::default(), &mut rng).unwrap();
        gp
    }

    #[test]
    fn kappa_schedule_and_validation() {
        assert_eq!(Kappa::default().at(7, 3), 1.0);
        let k = Kappa::GpUcb { delta: 0.1 };
        let formula = |t: f64, d: f64| {
            (2.0 * (t.powf(d / 2.0 + 2.0) * std::f64::consts::PI.powi(2) / 0.3).ln()).sqrt()
        };
        for (t, d) in [(1, 2), (10, 2), (50, 6)] {
            assert!((k.at(t, d) - formula(t as f64, d as f64)).abs() < 1e-12);
        }
        assert!((k.at(1, 2) - 2.643).abs() < 1e-3);
        assert!(k.at(20, 2) > k.at(10, 2));
        assert_eq!(k.at(0, 2), k.at(1, 2));
        assert!(Kappa::GpUcb { delta: 1.0 }.validate().is_err());
        assert!(Kappa::Fixed { value: -1.0 }.validate().is_err());
        assert!(k.validate().is_ok());
        let parsed: Kappa =
            serde_json::from_value(serde_json::json!({"kind": "gp-ucb", "delta": 0.1})).unwrap();
        assert_eq!(parsed, k);
        let parsed: Kappa =
            serde_json::from_value(serde_json::json!({"kind": "fixed", "value": 2})).unwrap();
        assert_eq!(parsed, Kappa::Fixed { value: 2.0 });
    }

    #[test]
    fn settings_defaults_and_validation() {
        let parsed: AcquisitionSettings = serde_json::from_value(serde_json::json!({})).unwrap();
        assert_eq!(parsed, AcquisitionSettings::default());
        assert!(
            serde_json::from_value::<AcquisitionSettings>(serde_json::json!({"x": 1})).is_err()
        );
        let bad = AcquisitionSettings {
            candidates: 0,
            ..AcquisitionSettings::default()
        };
        assert!(bad.validate().is_err());
        let gp = quadratic_gp(10, 1);
        let s = AcquisitionSettings::default();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert!(maximize_ucb(&gp, &[0.0, 0.0], &LOWER, &UPPER, 1.0, &s, &mut rng).is_err());
        assert!(maximize_ucb(&gp, &[0.0], &LOWER, &[1.0], 1.0, &s, &mut rng).is_err());
        assert!(maximize_ucb(&gp, &[0.0], &[1.5, 0.0], &UPPER, 1.0, &s, &mut rng).is_err());
        assert!(maximize_ucb(&gp, &[f64::NAN], &LOWER, &UPPER, 1.0, &s, &mut rng).is_err());
    }

    #[test]
    fn halton_is_a_low_discrepancy_sequence() {
        assert_eq!(first_primes(5), vec![2, 3, 5, 7, 11]);
        assert_eq!(radical_inverse(1, 2), 0.5);
        assert_eq!(radical_inverse(6, 2), 0.375);
        assert!((radical_inverse(5, 3) - 7.0 / 9.0).abs() < 1e-15);
    }

    #[test]
    fn policy_query_finds_the_mean_maximum_and_refinement_helps() {
        let gp = quadratic_gp(60, 2);
        let s = 0.6;
        let refined = settings();
        let coarse = AcquisitionSettings {
            candidates: 16,
            refine: 0,
            ..settings()
        };
        let run = |settings: &AcquisitionSettings, seed: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            maximize_mean(&gp, &[s], &LOWER, &UPPER, settings, &mut rng).unwrap()
        };
        let best = run(&refined, 3);
        let rough = run(&coarse, 3);
        assert!(best.value >= rough.value);
        assert_eq!(rough.evaluations, 16);
        assert!(best.evaluations > refined.candidates);
        // An interior maximum: the gradient of μ in x vanishes there.
        let p = gp.predict_with_grad(&[best.x[0], best.x[1], s]);
        assert!(p.mean_grad[..2].iter().all(|g| g.abs() < 1e-4), "{p:?}");
        let distance = ((best.x[0] - 0.3).powi(2) + (best.x[1] + 0.18).powi(2)).sqrt();
        assert!(distance < 0.05, "{:?}", best.x);
        assert_eq!(best.value, best.mean);
        // Deterministic given the seed.
        assert_eq!(run(&refined, 3).x, best.x);
    }

    #[test]
    fn refinements_that_reach_an_earlier_maximum_stop_there() {
        let gp = quadratic_gp(60, 2);
        let settings = AcquisitionSettings {
            refine: 4,
            ..settings()
        };
        let run = |radius: f64| {
            let mut rng = ChaCha8Rng::seed_from_u64(3);
            let ucb = Acquisition::Ucb { kappa: 1.0 };
            maximize_merging(
                &gp,
                ucb,
                &[0.6],
                (&LOWER, &UPPER),
                &settings,
                radius,
                &mut rng,
            )
            .unwrap()
        };
        let (merged, every) = (run(MERGE_RADIUS), run(-1.0));
        assert!(
            merged.evaluations < every.evaluations,
            "{} vs {}",
            merged.evaluations,
            every.evaluations
        );
        // The same maximum: within 1e-6 of the targets' std in value and the
        // merge radius in x (the unmerged run polishes it a little further).
        let scale = gp.standardization().scale;
        assert!(
            (merged.value - every.value).abs() < 1e-6 * scale,
            "{merged:?} vs {every:?}"
        );
        let width = UPPER[0] - LOWER[0];
        assert!(merged
            .x
            .iter()
            .zip(&every.x)
            .all(|(a, b)| (a - b).abs() <= MERGE_RADIUS * width));
    }

    #[test]
    fn kriging_believer_gives_distinct_suggestions() {
        // Fixed hyperparameters: length-scales 0.5, noise 1e-3 of the targets' variance.
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let x = Mat::from_fn(10, 3, |_, _| rng.random_range(-1.0..1.0));
        let y: Vec<f64> = (0..10)
            .map(|i| quadratic(&[x[(i, 0)], x[(i, 1)]], x[(i, 2)]))
            .collect();
        let mut kernel = Kernel::default_se(3);
        kernel
            .set_log_params(&[0.0, 0.5f64.ln(), 0.5f64.ln(), 0.5f64.ln(), 1e-3f64.ln()])
            .unwrap();
        let gp = GaussianProcess::new(kernel, x.as_ref(), &y).unwrap();
        let settings = settings();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let context = [0.2];
        let mut pending: Vec<Vec<f64>> = Vec::new();
        for _ in 0..8 {
            let rows = Mat::from_fn(pending.len(), 3, |i, c| pending[i][c]);
            let fantasized = gp.with_fantasies(rows.as_ref()).unwrap();
            let s = maximize_ucb(
                &fantasized,
                &context,
                &LOWER,
                &UPPER,
                1.0,
                &settings,
                &mut rng,
            )
            .unwrap();
            pending.push(vec![s.x[0], s.x[1], context[0]]);
        }
        for i in 0..8 {
            for j in 0..i {
                let d = ((pending[i][0] - pending[j][0]).powi(2)
                    + (pending[i][1] - pending[j][1]).powi(2))
                .sqrt();
                assert!(d > 1e-2, "suggestions {i} and {j} coincide: {pending:?}");
            }
        }
    }

    #[test]
    fn sequential_bo_beats_random_search() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut random = ChaCha8Rng::seed_from_u64(13);
        let settings = settings();
        let fit = FitSettings {
            restarts: 1,
            ..FitSettings::default()
        };
        let point =
            |rng: &mut ChaCha8Rng| [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)];
        let mut gp: Option<GaussianProcess> = None;
        let (mut bo_regret, mut random_regret) = (Vec::new(), Vec::new());
        for t in 0..30 {
            let s = rng.random_range(-1.0..1.0);
            let x = match &gp {
                Some(gp) if t >= 3 => {
                    maximize_ucb(gp, &[s], &LOWER, &UPPER, 1.0, &settings, &mut rng)
                        .unwrap()
                        .x
                }
                _ => point(&mut rng).to_vec(),
            };
            let y = quadratic(&x, s);
            match gp.as_mut() {
                None => {
                    let row = Mat::from_fn(1, 3, |_, c| [x[0], x[1], s][c]);
                    gp = Some(
                        GaussianProcess::new(Kernel::default_se(3), row.as_ref(), &[y]).unwrap(),
                    );
                }
                Some(gp) => {
                    gp.push(&[x[0], x[1], s], y).unwrap();
                    gp.fit(&fit, &mut rng).unwrap();
                }
            }
            bo_regret.push(regret(&x, s));
            random_regret.push(regret(&point(&mut random), s));
        }
        let last = |v: &[f64]| v[20..].iter().sum::<f64>() / 10.0;
        let (bo, rs) = (last(&bo_regret), last(&random_regret));
        assert!(bo < 0.1 * rs, "BO regret {bo} vs random {rs}");
        let gp = gp.unwrap();
        for s in [-0.8, 0.0, 0.8] {
            let p = maximize_mean(&gp, &[s], &LOWER, &UPPER, &settings, &mut rng).unwrap();
            assert!(regret(&p.x, s) < 0.01, "policy at {s}: {:?}", p.x);
        }
    }
}
