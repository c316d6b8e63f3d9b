//! The contextual ES/REPS family: context features, the linear-Gaussian
//! upper-level policy N(Kφ(s), Σ) they share, and the algorithms.
//!
//! Every algorithm is a serializable state with the same shape:
//! `sample(context, rng)` and `mean(context)` read the current search
//! distribution; `update(settings, samples)` runs one generation's update from
//! told samples and returns its [`Telemetry`]. Which samples an update gets is
//! the algorithm's [`SamplePool`].

pub mod ccmaes;
pub mod cmore;
pub mod creps;
pub mod features;
pub mod policy;

use serde::{Deserialize, Serialize};

/// One told trial as an update sees it.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Context s the trial ran in.
    pub context: Vec<f64>,
    /// Parameters θ it executed.
    pub theta: Vec<f64>,
    /// Reward R (higher is better).
    pub reward: f64,
    /// Generation the sample was drawn in.
    pub generation: i64,
}

/// Which told samples an update uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SamplePool {
    /// Only the samples drawn in the current generation (C-CMA-ES).
    CurrentGeneration,
    /// The most recent `n` told samples of any generation (REPS family, C-MORE).
    Recent(usize),
}

/// What one update did, reported in the run summary.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Telemetry {
    /// Generation after the update.
    pub generation: i64,
    /// Achieved mean KL(new ‖ old) over the update's contexts.
    pub kl: Option<f64>,
    /// Entropy of the new search distribution.
    pub entropy: Option<f64>,
    /// Temperature η of the REPS/MORE dual.
    pub eta: Option<f64>,
    /// Entropy multiplier ω of the MORE dual.
    pub omega: Option<f64>,
    /// Step size σ (C-CMA-ES).
    pub step_size: Option<f64>,
    /// Condition number of the covariance.
    pub condition_number: Option<f64>,
    /// Set when a stopping criterion fired, with its name (e.g. `tolfun`).
    pub converged: Option<String>,
    /// Set when the update was rejected and the old policy kept, with the reason.
    pub kept_old_policy: Option<String>,
}

/// A setting that cannot be used, with the field it concerns (relative to the optimizer object).
pub type EsSettingError = crate::settings::SettingError;

/// Condition number of a symmetric positive-definite matrix (largest / smallest eigenvalue).
pub fn condition_number(matrix: faer::MatRef<'_, f64>) -> Option<f64> {
    let eigenvalues = matrix.self_adjoint_eigenvalues(faer::Side::Lower).ok()?;
    let (min, max) = eigenvalues
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    (min > 0.0).then(|| max / min)
}
