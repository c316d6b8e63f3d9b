//! Latent models of demonstration weights: a low-dimensional space x (and, for the
//! c-GPLVM, the context s) from which full policy weights ω are decoded.
//!
//! Three kinds share one API ([`LatentModel`]):
//!
//! * **PCA**, the linear baseline, in closed form (see [`pca`]);
//! * **GPLVM** (Lawrence): one GP from x to the D standardized weights, latent
//!   points and kernel fitted jointly by L-BFGS on the exact marginal likelihood;
//! * **c-GPLVM**: as the GPLVM, with the inputs (x, s) and the context columns s
//!   fixed to each demonstration's context (see [`gplvm`]).
//!
//! A fitted model is plain serde data (it is stored as JSON and must decode the
//! same numbers after a restart); the GP factor is rebuilt lazily on first use.

mod gplvm;
mod pca;

use rand::Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::gp::kernel::KernelError;
use crate::linalg::LinalgError;

use gplvm::GpLatent;
use pca::PcaLatent;

/// Which latent model to fit (the Model JSON's `kind`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LatentKind {
    /// Principal component analysis (closed form, ignores the contexts).
    Pca,
    /// Lawrence's GPLVM over the weights alone (ignores the contexts).
    Gplvm,
    /// Covariate GPLVM: inputs (x, s) with s fixed to the demonstrations' contexts.
    Cgplvm,
}

/// How the c-GPLVM combines its latent and context kernels (the Model JSON's `kernel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KernelStructure {
    /// σ²_x k_x(x, x') + σ²_s k_s(s, s'), each an SE-ARD kernel (the default).
    #[default]
    Additive,
    /// σ² k_x · k_s: the product of SE-ARD kernels is one SE-ARD kernel over
    /// (x, s) with a single variance, and is fitted as such.
    Product,
}

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_max_iters: usize = 500;
    default_latent_prior: bool = true;
    default_noise_floor: f64 = 1e-3;
    default_standardize: bool = true;
}

/// Largest accepted `max_iters`.
const MAX_ITERS_LIMIT: usize = 100_000;

/// Settings of a latent model: the Model JSON of the API plus optional extras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatentSettings {
    /// The model kind.
    pub kind: LatentKind,
    /// Latent dimension Q (at least 1, below the number of demonstrations and at
    /// most the weight dimension).
    pub latent_dim: usize,
    /// Kernel structure of the c-GPLVM (default additive; unused by the other kinds).
    #[serde(default)]
    pub kernel: KernelStructure,
    /// L-BFGS iterations of the joint fit of each start of the GPLVM fits
    /// (default 500; after a warm phase of at most 100; unused by PCA).
    #[serde(default = "default_max_iters")]
    pub max_iters: usize,
    /// A N(0, I) prior on the latent points of the GPLVM fits (default on). It
    /// pins the latent scale (otherwise traded freely against the length-scales)
    /// and keeps the search box of the latent space near the unit cube. The
    /// reported log-likelihood is log p(Y|X) either way.
    #[serde(default = "default_latent_prior")]
    pub latent_prior: bool,
    /// Floor on the noise variance of the standardized weights (default 1e-3,
    /// i.e. noise sd ≥ 3 % of each weight's spread): without it GPy's GPLVM
    /// drives the noise to ~1e-5 on wiggly data and interpolates the noise.
    /// PCA uses it as the floor of its residual variance.
    #[serde(default = "default_noise_floor")]
    pub noise_floor: f64,
    /// PCA on standardized weights (default on); off, PCA is on centered weights.
    /// The GPLVM kinds always standardize their outputs.
    #[serde(default = "default_standardize")]
    pub standardize: bool,
}

impl LatentSettings {
    /// Default settings for `kind` with latent dimension `latent_dim`.
    pub fn new(kind: LatentKind, latent_dim: usize) -> LatentSettings {
        LatentSettings {
            kind,
            latent_dim,
            kernel: KernelStructure::default(),
            max_iters: default_max_iters(),
            latent_prior: default_latent_prior(),
            noise_floor: default_noise_floor(),
            standardize: default_standardize(),
        }
    }

    /// Checks each field on its own; errors name the field.
    pub fn validate(&self) -> Result<(), LatentError> {
        let invalid = |field: &'static str, message: String| {
            Err(LatentError::InvalidSetting { field, message })
        };
        if self.latent_dim == 0 {
            return invalid("latent_dim", "must be at least 1".into());
        }
        if self.max_iters == 0 || self.max_iters > MAX_ITERS_LIMIT {
            return invalid(
                "max_iters",
                format!("must be in 1..={MAX_ITERS_LIMIT}, got {}", self.max_iters),
            );
        }
        if !(self.noise_floor.is_finite() && self.noise_floor > 0.0 && self.noise_floor < 1.0) {
            return invalid(
                "noise_floor",
                format!("must be in (0, 1), got {}", self.noise_floor),
            );
        }
        Ok(())
    }
}

/// Errors of fitting and using a latent model.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LatentError {
    /// A setting is out of range.
    #[error("{field}: {message}")]
    InvalidSetting {
        /// The settings field.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// The data (weights, contexts or a query) does not fit the model.
    #[error("{field}: {message}")]
    InvalidData {
        /// Which argument.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A linear-algebra failure (e.g. a covariance that stays singular with jitter).
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The kernel rejected its parameters.
    #[error(transparent)]
    Kernel(#[from] KernelError),
    /// The optimizer found no point where the likelihood could be evaluated.
    #[error("fit failed: {0}")]
    FitFailed(String),
}

fn invalid_data(field: &'static str, message: String) -> LatentError {
    LatentError::InvalidData { field, message }
}

/// A decoded point: the weights' predictive mean and variance, in original units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decoded {
    /// Mean of the weights (D).
    pub mean: Vec<f64>,
    /// Variance of each weight (D): for the GP kinds the posterior variance of
    /// the noise-free function (shared across standardized outputs, rescaled per
    /// weight); for PCA the residual (probabilistic PCA) variance.
    pub variance: Vec<f64>,
}

/// Per-column affine map to standardized units: (v − mean) / scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scaler {
    mean: Vec<f64>,
    scale: Vec<f64>,
}

impl Scaler {
    /// Column means and (with `standardize`) population standard deviations;
    /// a column without spread keeps scale 1.
    fn fit(rows: &[Vec<f64>], dim: usize, standardize: bool) -> Scaler {
        let n = rows.len().max(1) as f64;
        let mean: Vec<f64> = (0..dim)
            .map(|c| rows.iter().map(|r| r[c]).sum::<f64>() / n)
            .collect();
        let scale = (0..dim)
            .map(|c| {
                let var = rows.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f64>() / n;
                let sd = var.sqrt();
                if standardize && sd > 1e-12 * mean[c].abs().max(1e-300) {
                    sd
                } else {
                    1.0
                }
            })
            .collect();
        Scaler { mean, scale }
    }

    fn apply(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.scale))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    fn invert(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.scale))
            .map(|(v, (m, s))| v * s + m)
            .collect()
    }
}

/// The fitted model proper, by kind.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
enum Body {
    Pca(PcaLatent),
    Gp(Box<GpLatent>),
}

/// A fitted latent model (serde data; see the module doc).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatentModel {
    settings: LatentSettings,
    weight_dim: usize,
    context_dim: usize,
    /// Standardization of the weights (PCA: centering and optional scaling).
    weights_scaler: Scaler,
    /// One latent point per demonstration, in demonstration order.
    latent: Vec<Vec<f64>>,
    log_likelihood: f64,
    iterations: usize,
    stopped_early: bool,
    reconstruction_rmse: f64,
    body: Body,
}

/// Checks that `rows` are `n` finite rows of length `dim`.
fn check_rows(field: &'static str, rows: &[Vec<f64>], dim: usize) -> Result<(), LatentError> {
    for (i, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(invalid_data(
                field,
                format!("row {i} has {} values, expected {dim}", r.len()),
            ));
        }
        if r.iter().any(|v| !v.is_finite()) {
            return Err(invalid_data(field, format!("row {i} is not finite")));
        }
    }
    Ok(())
}

fn check_vector(field: &'static str, v: &[f64], dim: usize) -> Result<(), LatentError> {
    if v.len() != dim {
        return Err(invalid_data(
            field,
            format!("{} values, expected {dim}", v.len()),
        ));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(invalid_data(field, "must be finite".into()));
    }
    Ok(())
}

impl LatentModel {
    /// Fits a latent model to `weights` (N rows of D) with contexts `contexts`
    /// (N rows of C; C may be 0 except for the c-GPLVM).
    ///
    /// `rng` only fills latent dimensions that the PCA initialization leaves
    /// empty (rank-deficient data), so a fit is a function of the data, the
    /// settings and the seed. `progress(iteration, log_likelihood)` is called
    /// after every L-BFGS iteration of the GPLVM kinds with the best
    /// log-likelihood so far; returning `false` stops the fit, which then returns
    /// the best point reached (see [`LatentModel::stopped_early`]).
    pub fn fit<R: Rng + ?Sized>(
        settings: &LatentSettings,
        weights: &[Vec<f64>],
        contexts: &[Vec<f64>],
        rng: &mut R,
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> Result<LatentModel, LatentError> {
        settings.validate()?;
        let n = weights.len();
        if n < 2 {
            return Err(invalid_data(
                "weights",
                format!("need at least 2 demonstrations, got {n}"),
            ));
        }
        let d = weights[0].len();
        if d == 0 {
            return Err(invalid_data("weights", "rows are empty".into()));
        }
        check_rows("weights", weights, d)?;
        if contexts.len() != n {
            return Err(invalid_data(
                "contexts",
                format!("{} rows for {n} demonstrations", contexts.len()),
            ));
        }
        let c = contexts[0].len();
        check_rows("contexts", contexts, c)?;
        let q = settings.latent_dim;
        if q >= n || q > d {
            return Err(LatentError::InvalidSetting {
                field: "latent_dim",
                message: format!(
                    "must be below the number of demonstrations ({n}) and at most the weight dimension ({d}), got {q}"
                ),
            });
        }
        if settings.kind == LatentKind::Cgplvm && c == 0 {
            return Err(LatentError::InvalidSetting {
                field: "kind",
                message: "cgplvm needs at least one context column".into(),
            });
        }
        let standardize = settings.kind != LatentKind::Pca || settings.standardize;
        let weights_scaler = Scaler::fit(weights, d, standardize);
        let y: Vec<Vec<f64>> = weights.iter().map(|w| weights_scaler.apply(w)).collect();
        let (body, latent, log_likelihood, iterations, stopped_early) = match settings.kind {
            LatentKind::Pca => {
                let p = PcaLatent::fit(&y, q, settings.noise_floor)?;
                let latent = y.iter().map(|row| p.encode(row)).collect();
                let ll = p.log_likelihood(n);
                (Body::Pca(p), latent, ll, 0, false)
            }
            LatentKind::Gplvm | LatentKind::Cgplvm => {
                let used_contexts: &[Vec<f64>] = if settings.kind == LatentKind::Cgplvm {
                    contexts
                } else {
                    &[]
                };
                let fit = GpLatent::fit(settings, y, used_contexts, rng, progress)?;
                let latent = fit.model.latent_points();
                (
                    Body::Gp(Box::new(fit.model)),
                    latent,
                    fit.log_likelihood,
                    fit.iterations,
                    fit.stopped_early,
                )
            }
        };
        let mut model = LatentModel {
            settings: settings.clone(),
            weight_dim: d,
            context_dim: c,
            weights_scaler,
            latent,
            log_likelihood,
            iterations,
            stopped_early,
            reconstruction_rmse: 0.0,
            body,
        };
        let mut sq = 0.0;
        for (i, w) in weights.iter().enumerate() {
            let mean = model.decode(&model.latent[i], &contexts[i])?.mean;
            sq += mean
                .iter()
                .zip(w)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
        }
        model.reconstruction_rmse = (sq / (n * d) as f64).sqrt();
        Ok(model)
    }

    /// The settings the model was fitted with.
    pub fn settings(&self) -> &LatentSettings {
        &self.settings
    }

    /// Latent dimension Q.
    pub fn latent_dim(&self) -> usize {
        self.settings.latent_dim
    }

    /// Weight dimension D.
    pub fn weight_dim(&self) -> usize {
        self.weight_dim
    }

    /// Context dimension C of the training data (decode and encode expect it;
    /// PCA and the plain GPLVM ignore the values).
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// Decodes (latent, context) to weights: mean and variance in original units.
    pub fn decode(&self, latent: &[f64], context: &[f64]) -> Result<Decoded, LatentError> {
        check_vector("latent", latent, self.latent_dim())?;
        check_vector("context", context, self.context_dim)?;
        let (mean_std, var_std) = match &self.body {
            Body::Pca(p) => p.decode(latent),
            Body::Gp(g) => g.decode(latent, context)?,
        };
        let mean = self.weights_scaler.invert(&mean_std);
        let variance = self
            .weights_scaler
            .scale
            .iter()
            .zip(&var_std)
            .map(|(s, v)| v * s * s)
            .collect();
        Ok(Decoded { mean, variance })
    }

    /// Encodes a new demonstration's `weights` at `context` to a latent point:
    /// PCA in closed form; the GP kinds by maximizing the predictive density of
    /// the weights over x with s fixed (plus the prior when enabled), by L-BFGS
    /// from the best of the nearest training demonstrations' latent points.
    pub fn encode(&self, weights: &[f64], context: &[f64]) -> Result<Vec<f64>, LatentError> {
        check_vector("weights", weights, self.weight_dim)?;
        check_vector("context", context, self.context_dim)?;
        let y = self.weights_scaler.apply(weights);
        match &self.body {
            Body::Pca(p) => Ok(p.encode(&y)),
            Body::Gp(g) => g.encode(&y, context),
        }
    }

    /// The fitted latent point of each demonstration, in demonstration order.
    pub fn latent_points(&self) -> &[Vec<f64>] {
        &self.latent
    }

    /// Log-likelihood of the standardized training weights: log p(Y|X) of the
    /// GP kinds at the fitted X (without the latent prior), the probabilistic
    /// PCA log-likelihood for PCA.
    pub fn log_likelihood(&self) -> f64 {
        self.log_likelihood
    }

    /// L-BFGS iterations of the fit over all starts and phases (0 for PCA).
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Whether the progress callback stopped the fit before it converged.
    pub fn stopped_early(&self) -> bool {
        self.stopped_early
    }

    /// RMS error of the decoded training points against the training weights
    /// (original units, over all N·D entries).
    pub fn reconstruction_rmse(&self) -> f64 {
        self.reconstruction_rmse
    }

    /// The axis-aligned box (lower, upper) of the latent points, each side
    /// widened by `margin` times the box's width in that dimension (`margin` ≥ 0).
    pub fn bounding_box(&self, margin: f64) -> (Vec<f64>, Vec<f64>) {
        let q = self.latent_dim();
        let mut lower = vec![f64::INFINITY; q];
        let mut upper = vec![f64::NEG_INFINITY; q];
        for p in &self.latent {
            for k in 0..q {
                lower[k] = lower[k].min(p[k]);
                upper[k] = upper[k].max(p[k]);
            }
        }
        let margin = margin.max(0.0);
        for k in 0..q {
            let pad = margin * (upper[k] - lower[k]);
            lower[k] -= pad;
            upper[k] += pad;
        }
        (lower, upper)
    }

    /// ARD relevance 1/ℓ² of each latent dimension (GP kinds; `None` for PCA).
    pub fn ard_relevance(&self) -> Option<Vec<f64>> {
        match &self.body {
            Body::Pca(_) => None,
            Body::Gp(g) => Some(
                g.latent_lengthscales()
                    .iter()
                    .map(|l| 1.0 / (l * l))
                    .collect(),
            ),
        }
    }

    /// Fraction of the (standardized) variance explained by each principal
    /// component (PCA only; all D components, descending, summing to 1).
    pub fn explained_variance_ratio(&self) -> Option<Vec<f64>> {
        match &self.body {
            Body::Pca(p) => Some(p.explained_variance_ratio()),
            Body::Gp(_) => None,
        }
    }

    /// Noise variance of the standardized weights (GP kinds: the fitted white
    /// noise; PCA: the residual variance).
    pub fn noise_variance(&self) -> f64 {
        match &self.body {
            Body::Pca(p) => p.noise_variance(),
            Body::Gp(g) => g.noise_variance(),
        }
    }
}
