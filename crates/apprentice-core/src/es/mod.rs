//! The contextual ES/REPS family: context features, the linear-Gaussian
//! upper-level policy N(Kφ(s), Σ) they share, and the algorithms.
//!
//! Every algorithm is a serializable state with one shape, [`ContextualEs`]:
//! `sample(context, rng)` and `mean(context)` read the current search
//! distribution; `update(settings, samples)` runs one generation's update from
//! told samples and returns its [`Telemetry`]. Which samples an update gets is
//! the algorithm's [`SamplePool`]; `start` builds the state of a new run.

pub mod ccmaes;
pub mod cmore;
pub mod creps;
pub mod features;
pub mod policy;
pub mod start;

use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::linalg::LinalgError;
use crate::space::StartData;
use ccmaes::{CcmaesSettings, CcmaesState};
use cmore::{MoreSettings, MoreState};
use creps::{CovarianceUpdate, RepsSettings, RepsState};
use start::{start_policy, Sigma, StartSettings};

/// The shape every contextual ES algorithm shares: its state between updates,
/// with the run's settings passed to the operations that read them.
pub trait ContextualEs: Sized {
    /// The algorithm's settings (the run's `optimizer` object minus `kind`,
    /// `mean` and `sigma`).
    type Settings: std::fmt::Debug + Clone + PartialEq + Serialize + DeserializeOwned;
    /// Checks settings parsed from a run's `optimizer` object.
    fn validate(settings: &Self::Settings) -> Result<(), EsSettingError>;
    /// The state of a new run of kind `kind` and the settings resolved against
    /// the task (defaults that depend on the dimensions).
    fn start(
        kind: &str,
        settings: &Self::Settings,
        start: &StartSettings,
        data: &StartData<'_>,
    ) -> Result<(Self, Self::Settings), EsSettingError>;
    /// Tells of the current generation that trigger an update.
    fn samples_needed(&self, settings: &Self::Settings) -> usize;
    /// Which told samples an update reads.
    fn pool(&self, settings: &Self::Settings) -> SamplePool;
    /// A draw θ ~ π(·|s) from the current search distribution.
    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError>;
    /// The greedy parameters (the distribution's mean) at a context.
    fn mean(&self, context: &[f64]) -> Vec<f64>;
    /// One generation's update from told samples.
    fn update(&mut self, settings: &Self::Settings, samples: &[Sample]) -> Telemetry;
    /// Telemetry of the last update, if any.
    fn last_telemetry(&self) -> Option<&Telemetry>;
    /// Updates so far (the generation samples are drawn in).
    fn generation(&self) -> i64;
}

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
    /// The `n` best-rewarded told samples of the run, any generation (PoWER's
    /// importance sampling).
    Best(usize),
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

impl ContextualEs for RepsState {
    type Settings = RepsSettings;

    fn validate(settings: &RepsSettings) -> Result<(), EsSettingError> {
        settings.validate()
    }

    fn start(
        kind: &str,
        settings: &RepsSettings,
        start: &StartSettings,
        data: &StartData<'_>,
    ) -> Result<(Self, RepsSettings), EsSettingError> {
        let variant = match kind {
            "creps-cma" => CovarianceUpdate::CrepsCma,
            "cecer" => CovarianceUpdate::Cecer,
            _ => CovarianceUpdate::Creps,
        };
        let policy = start_policy(&settings.policy_features, start, data)?;
        let state = RepsState::new(variant, settings, policy, data.context_dim, data.seed)?;
        Ok((state, settings.clone()))
    }

    fn samples_needed(&self, settings: &RepsSettings) -> usize {
        settings.samples_per_update
    }

    fn pool(&self, settings: &RepsSettings) -> SamplePool {
        SamplePool::Recent(settings.pool_size)
    }

    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        RepsState::sample(self, context, rng)
    }

    fn mean(&self, context: &[f64]) -> Vec<f64> {
        RepsState::mean(self, context)
    }

    fn update(&mut self, settings: &RepsSettings, samples: &[Sample]) -> Telemetry {
        RepsState::update(self, settings, samples)
    }

    fn last_telemetry(&self) -> Option<&Telemetry> {
        self.last.as_ref()
    }

    fn generation(&self) -> i64 {
        self.generation
    }
}

impl ContextualEs for CcmaesState {
    type Settings = CcmaesSettings;

    fn validate(settings: &CcmaesSettings) -> Result<(), EsSettingError> {
        settings.validate()
    }

    fn start(
        _kind: &str,
        settings: &CcmaesSettings,
        start: &StartSettings,
        data: &StartData<'_>,
    ) -> Result<(Self, CcmaesSettings), EsSettingError> {
        let policy = start_policy(&settings.policy_features, start, data)?;
        let sigma0 = match &start.sigma {
            Some(Sigma::Scalar(s)) => *s,
            _ => {
                let cov = policy.covariance_mat();
                ((0..policy.dim).map(|i| cov[(i, i)]).sum::<f64>() / policy.dim as f64).sqrt()
            }
        };
        // The population depends on the dimensions: resolve it, so the run
        // reports the λ it uses.
        let mut settings = settings.clone();
        settings.population = Some(settings.lambda(policy.dim, data.context_dim));
        let state = CcmaesState::new(&settings, policy, sigma0, data.context_dim, data.seed)?;
        Ok((state, settings))
    }

    fn samples_needed(&self, settings: &CcmaesSettings) -> usize {
        CcmaesState::samples_needed(self, settings)
    }

    fn pool(&self, _settings: &CcmaesSettings) -> SamplePool {
        SamplePool::CurrentGeneration
    }

    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        Ok(CcmaesState::sample(self, context, rng))
    }

    fn mean(&self, context: &[f64]) -> Vec<f64> {
        CcmaesState::mean(self, context)
    }

    fn update(&mut self, settings: &CcmaesSettings, samples: &[Sample]) -> Telemetry {
        CcmaesState::update(self, settings, samples)
    }

    fn last_telemetry(&self) -> Option<&Telemetry> {
        self.last()
    }

    fn generation(&self) -> i64 {
        self.generation
    }
}

impl ContextualEs for MoreState {
    type Settings = MoreSettings;

    fn validate(settings: &MoreSettings) -> Result<(), EsSettingError> {
        settings.validate()
    }

    fn start(
        _kind: &str,
        settings: &MoreSettings,
        start: &StartSettings,
        data: &StartData<'_>,
    ) -> Result<(Self, MoreSettings), EsSettingError> {
        let policy = start_policy(&settings.policy_features, start, data)?;
        let state = MoreState::new(settings, policy, data.context_dim)?;
        Ok((state, settings.clone()))
    }

    fn samples_needed(&self, settings: &MoreSettings) -> usize {
        settings.samples_per_update
    }

    fn pool(&self, settings: &MoreSettings) -> SamplePool {
        SamplePool::Recent(settings.pool_size)
    }

    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        MoreState::sample(self, context, rng)
    }

    fn mean(&self, context: &[f64]) -> Vec<f64> {
        MoreState::mean(self, context)
    }

    fn update(&mut self, settings: &MoreSettings, samples: &[Sample]) -> Telemetry {
        MoreState::update(self, settings, samples)
    }

    fn last_telemetry(&self) -> Option<&Telemetry> {
        self.last.as_ref()
    }

    fn generation(&self) -> i64 {
        self.generation
    }
}
