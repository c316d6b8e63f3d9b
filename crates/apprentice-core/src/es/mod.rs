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

use crate::budget::{Cancel, Cancelled, Cost, StepKind};
use crate::linalg::LinalgError;
use crate::space::StartData;
use ccmaes::{CcmaesSettings, CcmaesState};
use cmore::{MoreSettings, MoreState};
use creps::{CovarianceUpdate, RepsSettings, RepsState};
use features::FeatureSpec;
use start::{start_policy, Sigma, StartSettings};

/// The shape every contextual ES algorithm shares: its state between updates,
/// with the run's settings passed to the operations that read them.
pub trait ContextualEs: Sized {
    /// The algorithm's settings (the run's `optimizer` object minus `kind`,
    /// `mean` and `sigma`).
    type Settings: std::fmt::Debug + Clone + PartialEq + Serialize + DeserializeOwned;
    /// Checks settings parsed from a run's `optimizer` object.
    fn validate(settings: &Self::Settings) -> Result<(), EsSettingError>;
    /// The estimated cost of a run of kind `kind` on data of this shape (its
    /// start, asks and updates), checked against the budget before it starts.
    fn cost(kind: &str, settings: &Self::Settings, data: &StartData<'_>) -> Cost;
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
    /// One generation's update from told samples; `Err(Cancelled)` when
    /// `cancel` was raised during it (the state must then be dropped).
    fn update(
        &mut self,
        settings: &Self::Settings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled>;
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

    fn cost(kind: &str, settings: &RepsSettings, data: &StartData<'_>) -> Cost {
        let shape = EsShape::new(
            data,
            &settings.policy_features,
            Some(&settings.baseline_features),
        );
        let (d, n) = (shape.d, settings.pool_size as f64);
        // The weighted covariance estimate, its factor, the condition number's
        // eigenvalues and their temporaries: about a dozen D × D matrices.
        Cost {
            working_numbers: 12.0 * d * d + n * shape.row() + shape.demonstrations(),
            stored_numbers: d * d + d * shape.f + shape.b,
            flops: 2.0 * d.powi(3) + 4.0 * n * d * d + n * shape.f * shape.f,
            ..shape.cost(kind)
        }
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

    fn update(
        &mut self,
        settings: &RepsSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        RepsState::update(self, settings, samples, cancel)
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

    fn cost(kind: &str, settings: &CcmaesSettings, data: &StartData<'_>) -> Cost {
        let shape = EsShape::new(
            data,
            &settings.policy_features,
            Some(&settings.baseline_features),
        );
        let d = shape.d;
        let lambda = settings.lambda(data.parameter_dim, data.context_dim) as f64;
        // C and its Cholesky factor are stored; an update holds a few more D × D
        // matrices (rank-μ sum, the new factor) and the power iterations.
        Cost {
            working_numbers: 8.0 * d * d + lambda * shape.row() + shape.demonstrations(),
            stored_numbers: 2.0 * d * d + d * shape.f + 4.0 * d + shape.b,
            flops: d.powi(3) / 3.0 + 2.0 * (lambda + 40.0) * d * d,
            ..shape.cost(kind)
        }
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

    fn update(
        &mut self,
        settings: &CcmaesSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        CcmaesState::update(self, settings, samples, cancel)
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

    fn cost(kind: &str, settings: &MoreSettings, data: &StartData<'_>) -> Cost {
        let shape = EsShape::new(data, &settings.policy_features, None);
        let (d, f, n) = (shape.d, shape.f, settings.pool_size as f64);
        // The quadratic model has D(D+1)/2 + DF + F(F+1)/2 coefficients: fitted by
        // least squares when the pool has that many samples, else in its kernel form.
        let coefficients = d * (d + 1.0) / 2.0 + d * f + f * (f + 1.0) / 2.0;
        let (model_numbers, model_flops) = if n >= coefficients {
            (
                n * coefficients + coefficients * coefficients,
                n * coefficients * coefficients + coefficients.powi(3) / 3.0,
            )
        } else {
            (6.0 * n * n + n * d, 2.0 * n * n * (d + f) + n.powi(3) / 3.0)
        };
        Cost {
            working_numbers: 24.0 * d * d
                + model_numbers
                + n * shape.row()
                + shape.demonstrations(),
            stored_numbers: d * d + d * f,
            flops: 4.0 * d.powi(3) + model_flops,
            ..shape.cost(kind)
        }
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

    fn update(
        &mut self,
        settings: &MoreSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        MoreState::update(self, settings, samples, cancel)
    }

    fn last_telemetry(&self) -> Option<&Telemetry> {
        self.last.as_ref()
    }

    fn generation(&self) -> i64 {
        self.generation
    }
}

/// The sizes every ES kind's cost is made of, as floats.
struct EsShape {
    /// Parameters D.
    d: f64,
    /// Policy features F.
    f: f64,
    /// Baseline (value-function) features B; 0 for kinds without a baseline.
    b: f64,
    /// Context dimension C.
    c: f64,
    /// Demonstrations N.
    n_demonstrations: f64,
}

impl EsShape {
    fn new(data: &StartData<'_>, policy: &FeatureSpec, baseline: Option<&FeatureSpec>) -> EsShape {
        EsShape {
            d: data.parameter_dim as f64,
            f: policy.dim(data.context_dim) as f64,
            b: baseline.map_or(0, |spec| spec.dim(data.context_dim)) as f64,
            c: data.context_dim as f64,
            n_demonstrations: data.demonstrations.len() as f64,
        }
    }

    /// Numbers of one told sample held by an update: θ, the context and both
    /// feature vectors.
    fn row(&self) -> f64 {
        self.d + self.c + self.f + self.b
    }

    /// Numbers of the demonstrations a start fits (rows of θ and context).
    fn demonstrations(&self) -> f64 {
        self.n_demonstrations * (self.d + self.c + self.f)
    }

    /// A cost with the subject, the field (`kind`: a full covariance is what
    /// grows) and the way out filled in; the sizes are the caller's.
    fn cost(&self, kind: &str) -> Cost {
        Cost {
            subject: format!(
                "a {kind} run on {} parameters (a full {0} × {0} covariance)",
                self.d
            ),
            field: "kind",
            working_numbers: 0.0,
            stored_numbers: 0.0,
            flops: 0.0,
            step: StepKind::Request,
            way_out: "search a latent space of the task (POST /v1/tasks/{task_id}/models), use fewer basis functions, a smaller pool, or a kind without a full covariance (random)",
        }
    }
}
