//! GPLVM and c-GPLVM: one GP from the inputs (x, s) to the D standardized
//! weights, with a kernel shared by all outputs.
//!
//! Objective (Lawrence): log p(Y|X) = −½(ND ln 2π + D ln|K| + tr(K⁻¹YYᵀ)), with
//! K = k(X, X) + σ²I, maximized jointly over the latent columns x of the inputs
//! and the log kernel parameters by L-BFGS with analytic gradients through
//! dL/dK = ½(K⁻¹YYᵀK⁻¹ − D K⁻¹) (one Cholesky and one explicit K⁻¹ per
//! evaluation, then the kernel's O(N² d) backward pass, which reads the
//! kernel values of the forward pass instead of evaluating them again). The
//! context columns s (c-GPLVM only, standardized per column) are fixed to the
//! demonstrations' contexts and never optimized. This is the exact
//! likelihood: no variational bound, so there is no 1/σ factor to lose when
//! σ² ≠ 1 (a public c-GPLVM code drops one in its bound; the test
//! `likelihood_is_the_exact_gaussian_density` checks the value against a
//! direct evaluation with σ² ≠ 1).
//!
//! Choices made here:
//! * noise σ² = floor + exp(t), t optimized: the floor (a setting) keeps the
//!   model from interpolating the noise;
//! * the latent points are initialized by PCA: for the c-GPLVM of the
//!   residuals of a linear regression of the weights on the contexts, whitened
//!   per dimension (GPy's init), so that x starts on what the contexts do not
//!   explain; for the plain GPLVM of the weights, keeping the components'
//!   relative spread, from several rotations of the PCA plane (the best fit
//!   wins): its latent space also has to absorb the contexts' variation and
//!   its likelihood has more local optima (on the fixture a single start
//!   ends below GPy's optimum);
//! * every start first fits the kernel and noise with the latent points fixed
//!   (a warm phase), then everything jointly: from the PCA start a joint fit
//!   moves the latent points before the length-scales and noise have adapted
//!   and ends at a worse optimum (on the fixture −1743 instead of −1375 for the
//!   additive c-GPLVM);
//! * each phase stops when its log-likelihood gained less than 10⁻³ nats over
//!   10 iterations (or at its iteration cap): the last few hundredths of a nat
//!   took a third of the iterations;
//! * kernels (SE-ARD leaves of the GP module, length-scales 1 on standardized
//!   inputs): GPLVM σ² k_x; c-GPLVM additive σ²_x k_x + σ²_s k_s; product σ² k_xs
//!   (one SE-ARD over (x, s): a product of SE-ARDs with one variance);
//! * an optional N(0, I) prior on x adds −½‖x‖² to the objective;
//! * against GPy on the fixture (bench/cgplvm_fixture.py, same kernels, noise,
//!   exact likelihood, no prior) all three models reach a higher
//!   log-likelihood than GPy's L-BFGS-B; the additive c-GPLVM and the plain
//!   GPLVM at a slightly higher training RMSE;
//! * categorical context columns (e.g. an instructor style 0/1) go through the
//!   same SE-ARD: with two levels, exp(−1/(2ℓ²)) spans every correlation in (0, 1).

use std::sync::{Arc, OnceLock};

use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rand::{Rng, RngCore};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::pca::principal_axes;
use super::sparse::{SparseObjective, SparseTerms};
use super::{
    tagged, untagged, Family, FitShape, FitStep, FittedLatent, KernelStructure, KindFit,
    LatentError, LatentKind, LatentSettings, ModelSettings, Scaler, Training, WeightLayout,
};
use crate::budget::{Cost, StepKind};
use crate::gp::dense::{self, inverse_from_cholesky, mat_from_row_major, Rows};
use crate::gp::kernel::{Ard, Kernel};
use crate::lbfgs::{minimize, CostTolerance, Lbfgs, Stall};
use crate::linalg::{
    cholesky_solve, jittered_cholesky, log_det_from_cholesky, ridge_least_squares,
};
use crate::settings::SettingError;

/// Initial noise variance of the standardized weights (above the floor).
pub(super) const INITIAL_NOISE: f64 = 0.1;
/// Starts of the plain GPLVM fit (rotations of the PCA plane by k·90°/starts).
const GPLVM_STARTS: usize = 4;
/// L-BFGS iterations of the warm phase (kernel and noise, latent points fixed).
pub(super) const WARM_ITERS: usize = 100;
/// A fit phase stops when its log-likelihood gained less than this (nats) over
/// the last [`STALL_WINDOW`] iterations.
const STALL_LOG_LIKELIHOOD: f64 = 1e-3;
/// Iterations over which a stalled fit phase is judged.
const STALL_WINDOW: usize = 10;
/// L-BFGS memory of the fits and encodings.
const LBFGS_MEMORY: usize = 10;
/// Gradient-norm tolerance of L-BFGS.
const LBFGS_TOL_GRAD: f64 = 1e-8;
/// An iteration changing the cost by less than this, relative to max(1, |f(x0)|), stops.
const LBFGS_REL_TOL_COST: f64 = 1e-11;
/// Evaluations allowed per L-BFGS iteration (the line search has no limit of its own).
const EVALUATIONS_PER_ITER: usize = 20;
/// L-BFGS iterations of an encoding.
const ENCODE_MAX_ITERS: usize = 200;
/// Encoding starts from the best of this many nearest training demonstrations.
const ENCODE_CANDIDATES: usize = 5;
/// Relative ridge of the regression of the weights on the contexts (c-GPLVM init).
const INIT_RIDGE: f64 = 1e-8;
/// A PCA direction with less than this share of the top eigenvalue is empty.
const EMPTY_DIRECTION: f64 = 1e-10;
/// ln 2π.
const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// What the objective needs of a covariance function (the GP kernel; the tests
/// add a linear kernel). Buffers as in the GP module: inputs row-major, n×n
/// matrices column-major.
pub(super) trait Covariance: Clone {
    /// Number of hyperparameters.
    fn n_params(&self) -> usize;
    /// Natural logarithms of the hyperparameters.
    fn log_params(&self) -> Vec<f64>;
    /// Sets the hyperparameters from their logarithms.
    fn set_log_params(&mut self, log_params: &[f64]) -> Result<(), LatentError>;
    /// What [`Covariance::matrix`] keeps for [`Covariance::gradients`] at the same X.
    type Cache;
    /// k(X, X).
    fn matrix(&self, x: Rows<'_>) -> (Vec<f64>, Self::Cache);
    /// dL/d log θ given G = dL/dK; adds dL/dX (row-major, like `x`) to `dx` when given.
    fn gradients(
        &self,
        x: Rows<'_>,
        cache: &Self::Cache,
        g: &[f64],
        dx: Option<&mut [f64]>,
    ) -> Vec<f64>;
}

impl Covariance for Kernel {
    fn n_params(&self) -> usize {
        Kernel::n_params(self)
    }
    fn log_params(&self) -> Vec<f64> {
        Kernel::log_params(self)
    }
    fn set_log_params(&mut self, log_params: &[f64]) -> Result<(), LatentError> {
        Ok(Kernel::set_log_params(self, log_params)?)
    }
    /// The leaf matrices: the backward pass then needs no exponentials.
    type Cache = Vec<Vec<f64>>;
    fn matrix(&self, x: Rows<'_>) -> (Vec<f64>, Self::Cache) {
        self.matrix_with_leaves(x)
    }
    fn gradients(
        &self,
        x: Rows<'_>,
        cache: &Self::Cache,
        g: &[f64],
        dx: Option<&mut [f64]>,
    ) -> Vec<f64> {
        let mut dtheta = Vec::with_capacity(self.n_params());
        self.backprop_raw(x, g, 1.0, &mut dtheta, dx, Some(&mut cache.iter()));
        dtheta
    }
}

/// The GPLVM objective over p = [x (N·Q, row-major), log θ, t] with σ² = floor + eᵗ.
pub(super) struct Objective<'a, K> {
    /// The covariance (its parameters are a template; `p` overrides them).
    pub cov: K,
    /// Standardized outputs, N×D.
    pub y: MatRef<'a, f64>,
    /// Fixed input columns (standardized contexts), N×C (C may be 0).
    pub fixed: MatRef<'a, f64>,
    /// Latent dimension Q.
    pub q: usize,
    /// Noise-variance floor.
    pub noise_floor: f64,
    /// N(0, I) prior on the latent points.
    pub prior: bool,
}

/// The objective's value at one point.
pub(super) struct Evaluation {
    /// log p(Y|X) + log p(X) (the latter only with the prior).
    pub objective: f64,
    /// log p(Y|X).
    pub log_likelihood: f64,
}

impl<K: Covariance> Objective<'_, K> {
    /// Length of the parameter vector.
    pub fn dim(&self) -> usize {
        self.y.nrows() * self.q + self.cov.n_params() + 1
    }

    /// Packs latent points (N×Q), the covariance's parameters and the noise variance.
    pub fn pack(&self, latent: MatRef<'_, f64>, cov: &K, noise: f64) -> Vec<f64> {
        let n = self.y.nrows();
        let mut p = Vec::with_capacity(self.dim());
        for i in 0..n {
            p.extend((0..self.q).map(|c| latent[(i, c)]));
        }
        p.extend(cov.log_params());
        p.push((noise - self.noise_floor).max(1e-300).ln());
        p
    }

    /// Inputs [x, fixed] (N×(Q+C)), covariance and noise variance at `p`.
    pub fn unpack(&self, p: &[f64]) -> Result<(Mat<f64>, K, f64), LatentError> {
        let (n, width) = (self.y.nrows(), self.q + self.fixed.ncols());
        let x = mat_from_row_major(&self.inputs(p), n, width);
        let (cov, noise) = self.hyperparameters(p)?;
        Ok((x, cov, noise))
    }

    /// The covariance and the noise variance at `p`.
    fn hyperparameters(&self, p: &[f64]) -> Result<(K, f64), LatentError> {
        self.hyperparameters_from(&p[self.y.nrows() * self.q..])
    }

    /// The covariance and the noise variance from `tail` = [log θ, t].
    pub(super) fn hyperparameters_from(&self, tail: &[f64]) -> Result<(K, f64), LatentError> {
        let mut cov = self.cov.clone();
        let np = cov.n_params();
        cov.set_log_params(&tail[..np])?;
        Ok((cov, self.noise_floor + tail[np].exp()))
    }

    /// Inputs [x, fixed] at `p` (x first in `p`), row-major N×(Q+C).
    pub(super) fn inputs(&self, p: &[f64]) -> Vec<f64> {
        let (n, q, c) = (self.y.nrows(), self.q, self.fixed.ncols());
        let mut out = Vec::with_capacity(n * (q + c));
        for i in 0..n {
            out.extend_from_slice(&p[i * q..(i + 1) * q]);
            out.extend((0..c).map(|j| self.fixed[(i, j)]));
        }
        out
    }

    /// Value at `p`, and its full gradient into `grad` when given.
    pub fn evaluate(&self, p: &[f64], grad: Option<&mut [f64]>) -> Result<Evaluation, LatentError> {
        self.evaluate_with(p, grad, true)
    }

    /// As [`Objective::evaluate`]; without `latent_gradient` the latent points'
    /// entries of `grad` are set to zero and their (costly) gradient is skipped.
    pub fn evaluate_with(
        &self,
        p: &[f64],
        grad: Option<&mut [f64]>,
        latent_gradient: bool,
    ) -> Result<Evaluation, LatentError> {
        let (n, d, q) = (self.y.nrows(), self.y.ncols(), self.q);
        let width = q + self.fixed.ncols();
        let (cov, noise) = self.hyperparameters(p)?;
        let np = cov.n_params();
        let inputs = self.inputs(p);
        let x = Rows {
            data: &inputs,
            n,
            d: width,
        };
        let (mut k, cache) = cov.matrix(x);
        for i in 0..n {
            k[i + i * n] += noise;
        }
        let (l, _) = jittered_cholesky(MatRef::from_column_major_slice(&k, n, n))?;
        // K⁻¹ by the triangular inverse (a third of the flops of solving
        // against the identity); the gradient needs all of it.
        let mut kinv = inverse_from_cholesky(l.as_ref());
        let alpha = MatRef::from_column_major_slice(&kinv, n, n) * self.y;
        let mut quad = 0.0;
        for j in 0..d {
            for i in 0..n {
                quad += alpha[(i, j)] * self.y[(i, j)];
            }
        }
        let log_likelihood =
            -0.5 * ((n * d) as f64 * LN_2PI + d as f64 * log_det_from_cholesky(l.as_ref()) + quad);
        let latent_sq: f64 = p[..n * q].iter().map(|v| v * v).sum();
        let objective = if self.prior {
            log_likelihood - 0.5 * latent_sq - 0.5 * (n * q) as f64 * LN_2PI
        } else {
            log_likelihood
        };
        if let Some(grad) = grad {
            // G = dL/dK = ½(ααᵀ − D K⁻¹), built in K⁻¹'s buffer.
            kinv.iter_mut().for_each(|v| *v *= -0.5 * d as f64);
            matmul(
                MatMut::from_column_major_slice_mut(&mut kinv, n, n),
                Accum::Add,
                alpha.as_ref(),
                alpha.transpose(),
                0.5,
                Par::Seq,
            );
            let g = kinv;
            let trace: f64 = (0..n).map(|i| g[i + i * n]).sum();
            let mut dx = latent_gradient.then(|| vec![0.0; n * width]);
            let dtheta = cov.gradients(x, &cache, &g, dx.as_deref_mut());
            for i in 0..n {
                for c in 0..q {
                    grad[i * q + c] = match &dx {
                        Some(dx) if self.prior => dx[i * width + c] - p[i * q + c],
                        Some(dx) => dx[i * width + c],
                        None => 0.0,
                    };
                }
            }
            grad[n * q..n * q + np].copy_from_slice(&dtheta);
            grad[n * q + np] = trace * (noise - self.noise_floor);
        }
        Ok(Evaluation {
            objective,
            log_likelihood,
        })
    }
}

/// What [`maximize`] and [`run_schedule`] need of an objective over
/// p = [latent block, hyperparameters]: the GPLVM's [`Objective`] and the
/// shared GPLVM's sum over views.
pub(super) trait Maximand {
    /// Number of observed values (N·D), the scale of the minimized cost.
    fn observations(&self) -> usize;
    /// Value at `p` and its gradient into `grad` when given; without
    /// `latent_gradient` the latent block's entries are zero (the warm phase).
    fn evaluate_with(
        &self,
        p: &[f64],
        grad: Option<&mut [f64]>,
        latent_gradient: bool,
    ) -> Result<Evaluation, LatentError>;
}

impl<K: Covariance> Maximand for Objective<'_, K> {
    fn observations(&self) -> usize {
        self.y.nrows() * self.y.ncols()
    }
    fn evaluate_with(
        &self,
        p: &[f64],
        grad: Option<&mut [f64]>,
        latent_gradient: bool,
    ) -> Result<Evaluation, LatentError> {
        Objective::evaluate_with(self, p, grad, latent_gradient)
    }
}

/// Maximizes the objective from `p0`; returns (best p, its log-likelihood,
/// iterations, stopped by the callback). With `fix_latent` the latent
/// block's gradient is zeroed, so it stays at `p0`'s and only the
/// kernel and noise move.
pub(super) fn maximize(
    objective: &dyn Maximand,
    p0: Vec<f64>,
    max_iters: usize,
    fix_latent: bool,
    progress: &mut dyn FnMut(usize, f64) -> bool,
) -> Result<(Vec<f64>, f64, usize, bool), LatentError> {
    // Minimize −objective / (N·D): O(1) values and small first steps (L-BFGS's
    // first step is the raw gradient, and its line search starts at step 1).
    let scale = 1.0 / objective.observations() as f64;
    let f = |p: &[f64], g: &mut [f64]| {
        let e = objective.evaluate_with(p, Some(g), !fix_latent).ok()?;
        g.iter_mut().for_each(|v| *v *= -scale);
        Some((-e.objective * scale, e.log_likelihood))
    };
    let budget = lbfgs_settings(max_iters, STALL_LOG_LIKELIHOOD * scale);
    let m = minimize(f, p0, &budget, progress).ok_or_else(|| {
        LatentError::FitFailed("the likelihood could not be evaluated at the start".into())
    })?;
    Ok((m.x, m.report, m.iterations, m.stopped))
}

/// The GP's posterior at the fitted parameters, rebuilt on first use: over a
/// basis of points (the training inputs of an exact fit, the inducing inputs
/// of a sparse one), mean k_*ᵀα and noise-free variance k(0) − k_*ᵀ C k_*.
#[derive(Debug, Clone)]
struct Factor {
    /// Basis points, B×(Q+C).
    inputs: Mat<f64>,
    /// The mean's weights, B×D: (K + σ²I)⁻¹Y for an exact fit.
    alpha: Mat<f64>,
    /// The explained variance's matrix, B×B: (K + σ²I)⁻¹ for an exact fit.
    explained: Mat<f64>,
}

/// The `gplvm` (`contexts: false`) and `cgplvm` (`contexts: true`) kinds:
/// settings of [`LatentSettings`] (`kernel` for the c-GPLVM only), the L-BFGS
/// fit with progress, an encoder.
pub(super) struct GpFamily {
    /// Whether the contexts are inputs (c-GPLVM).
    pub contexts: bool,
}

/// The tag of a GP body in the stored state.
const TAG: &str = "gp";

impl Family for GpFamily {
    fn has_encoder(&self) -> bool {
        true
    }

    fn needs_context(&self) -> bool {
        self.contexts
    }

    fn resolve(
        &self,
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        _layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError> {
        LatentSettings::resolve_request(kind, latent_dim, options, self.contexts, true)
    }

    fn check_weights(
        &self,
        settings: &ModelSettings,
        weights: &[Vec<f64>],
    ) -> Result<(), LatentError> {
        let settings: LatentSettings = settings.parse()?;
        match settings.inducing {
            Some(m) if m > weights.len() => Err(LatentError::InvalidSetting {
                field: "inducing",
                message: format!(
                    "must be at most the number of demonstrations ({}), got {m}",
                    weights.len()
                ),
            }),
            _ => Ok(()),
        }
    }

    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError> {
        let settings: LatentSettings = settings.parse()?;
        let (n, d) = (shape.demonstrations as f64, shape.weight_dim as f64);
        let c = if self.contexts { shape.context_dim } else { 0 } as f64;
        let inputs = settings.latent_dim as f64 + c;
        let starts = if self.contexts { 1 } else { GPLVM_STARTS } as f64;
        // One objective and gradient; L-BFGS takes about 1.5 of them per iteration.
        let (per_evaluation, working_numbers) = match settings.inducing {
            // Exact: the N × N kernel, its factor and inverse, K⁻¹Y and the
            // gradients of the latent points and length-scales.
            None => (
                4.0 / 3.0 * n.powi(3) + 2.0 * n * n * d + 6.0 * n * n * inputs,
                6.0 * n * n + 4.0 * n * (d + inputs),
            ),
            // Sparse (M inducing inputs): K_nm, A = L_m⁻¹K_mn, AAᵀ and the
            // gradient's K_nm T_S (N M² each), AY and YVᵀ (N M D each), the
            // cross-covariance forward and backward passes (N M (Q+C)), the
            // M × M factors and inverses.
            Some(m) => {
                let m = m as f64;
                (
                    3.0 * n * m * m + 2.0 * n * m * d + 8.0 * n * m * inputs + 4.0 * m.powi(3),
                    4.0 * n * m + 6.0 * m * m + 4.0 * n * (d + inputs),
                )
            }
        };
        let iterations = starts * (WARM_ITERS + settings.max_iters) as f64;
        Ok(Cost {
            subject: format!(
                "a {} fit of {n} demonstrations × {d} weights",
                settings.kind
            ),
            field: "max_iters",
            working_numbers,
            stored_numbers: n * (d + inputs)
                + settings.inducing.unwrap_or(0) as f64 * inputs
                + 2.0 * d
                + inputs
                + 4.0,
            flops: 1.5 * iterations * per_evaluation,
            step: StepKind::Fit,
            way_out: "use fewer max_iters or fewer demonstrations, or fit pca",
        })
    }

    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError> {
        let settings: LatentSettings = settings.parse()?;
        settings.validate()?;
        let (weights_scaler, y) = training.standardized_weights(true);
        let contexts: &[Vec<f64>] = if self.contexts {
            training.contexts
        } else {
            &[]
        };
        let fit = GpLatent::fit(&settings, y, contexts, rng, &mut |step, objective| {
            progress(FitStep {
                step,
                objective,
                kl: None,
            })
        })?;
        Ok(KindFit {
            weights_scaler,
            latent: fit.model.latent_points(),
            log_likelihood: fit.log_likelihood,
            iterations: fit.iterations,
            stopped_early: fit.stopped_early,
            body: Arc::new(fit.model),
        })
    }

    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error> {
        Ok(Arc::new(untagged::<GpLatent>(TAG, body)?))
    }
}

impl FittedLatent for GpLatent {
    fn decode(&self, latent: &[f64], context: &[f64]) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        GpLatent::decode(self, latent, context)
    }

    fn encode(&self, weights: &[f64], context: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(GpLatent::encode(self, weights, context))
    }

    fn relevance(&self) -> Vec<f64> {
        self.latent_lengthscales()
            .iter()
            .map(|l| 1.0 / (l * l))
            .collect()
    }

    fn noise_variance(&self) -> f64 {
        self.noise_variance
    }

    fn ard_relevance(&self) -> Option<Vec<f64>> {
        Some(self.relevance())
    }

    fn to_json(&self) -> Value {
        tagged(TAG, self)
    }
}

/// A fitted GPLVM or c-GPLVM (in standardized output units).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(super) struct GpLatent {
    /// The signal kernel over the inputs [x, s] (no white noise term).
    kernel: Kernel,
    /// Noise variance σ².
    noise_variance: f64,
    /// Latent dimension Q.
    latent_dim: usize,
    /// Whether encodings use the N(0, I) prior.
    latent_prior: bool,
    /// Standardization of the context columns (empty for the plain GPLVM).
    context_scaler: Scaler,
    /// Training inputs [x, standardized s], one row per demonstration.
    inputs: Vec<Vec<f64>>,
    /// Standardized training weights, one row per demonstration.
    outputs: Vec<Vec<f64>>,
    /// Inducing inputs of a sparse fit, one row of [x, standardized s] each
    /// (absent for an exact fit): predictions use the sparse posterior.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    inducing: Option<Vec<Vec<f64>>>,
    #[serde(skip)]
    factor: OnceLock<Result<Factor, LatentError>>,
}

/// Result of [`GpLatent::fit`].
pub(super) struct GpFit {
    /// The model.
    pub model: GpLatent,
    /// log p(Y|X) at the fitted point.
    pub log_likelihood: f64,
    /// L-BFGS iterations.
    pub iterations: usize,
    /// Whether the callback stopped the fit.
    pub stopped_early: bool,
}

/// L-BFGS settings of a fit phase or an encoding: `max_iters` iterations, and a
/// stop once the best value gained less than `stall_tolerance` over [`STALL_WINDOW`].
fn lbfgs_settings(max_iters: usize, stall_tolerance: f64) -> Lbfgs {
    Lbfgs {
        memory: LBFGS_MEMORY,
        max_iters: max_iters as u64,
        max_evaluations: EVALUATIONS_PER_ITER * max_iters + 10,
        deadline: None,
        tol_grad: LBFGS_TOL_GRAD,
        tol_cost: CostTolerance::RelativeToStart(LBFGS_REL_TOL_COST),
        stall: Some(Stall {
            window: STALL_WINDOW,
            tolerance: stall_tolerance,
        }),
    }
}

pub(super) fn to_mat(rows: &[Vec<f64>], cols: usize) -> Mat<f64> {
    Mat::from_fn(rows.len(), cols, |i, j| rows[i][j])
}

/// The signal kernel for `q` latent and `c` context columns.
pub(super) fn build_kernel(q: usize, c: usize, structure: KernelStructure) -> Kernel {
    let se = |cols: std::ops::Range<usize>| {
        let len = cols.len();
        Kernel::SeArd(Ard {
            columns: cols.collect(),
            lengthscales: vec![1.0; len],
        })
    };
    let scaled = |variance: f64, k: Kernel| Kernel::Product {
        factors: vec![Kernel::Constant { variance }, k],
    };
    match (c, structure) {
        (0, _) => scaled(1.0, se(0..q)),
        (_, KernelStructure::Product) => scaled(1.0, se(0..q + c)),
        (_, KernelStructure::Additive) => Kernel::Sum {
            terms: vec![scaled(0.5, se(0..q)), scaled(0.5, se(q..q + c))],
        },
    }
}

/// PCA coordinates (N×Q) of the rows of `y`, after regressing out the columns
/// of `s` (with an intercept) when there are any, centred. `whiten`: each
/// dimension scaled to unit sd (GPy's init); otherwise all are divided by the
/// first one's sd, keeping the principal components' relative spread.
/// Directions the data leaves empty are filled with N(0, 1) draws from `rng`.
pub(super) fn initial_latent<R: Rng + ?Sized>(
    y: MatRef<'_, f64>,
    s: MatRef<'_, f64>,
    q: usize,
    whiten: bool,
    rng: &mut R,
) -> Result<Mat<f64>, LatentError> {
    let (n, d, c) = (y.nrows(), y.ncols(), s.ncols());
    let residual = if c == 0 {
        y.to_owned()
    } else {
        let design = Mat::from_fn(n, c + 1, |i, j| if j == 0 { 1.0 } else { s[(i, j - 1)] });
        let b = ridge_least_squares(design.as_ref(), y, INIT_RIDGE)?;
        y - &design * &b
    };
    let rows: Vec<Vec<f64>> = (0..n)
        .map(|i| (0..d).map(|j| residual[(i, j)]).collect())
        .collect();
    let (values, axes) = principal_axes(&rows)?;
    let top = values[0].max(f64::MIN_POSITIVE);
    let mut x = Mat::zeros(n, q);
    let mut first_sd = None;
    for k in 0..q {
        let mut col: Vec<f64> = if values[k] > EMPTY_DIRECTION * top {
            rows.iter()
                .map(|r| r.iter().zip(&axes[k]).map(|(a, b)| a * b).sum())
                .collect()
        } else {
            (0..n).map(|_| rng.sample(StandardNormal)).collect()
        };
        let mean = col.iter().sum::<f64>() / n as f64;
        let sd = (col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64)
            .sqrt()
            .max(f64::MIN_POSITIVE);
        let divisor = if whiten {
            sd
        } else {
            *first_sd.get_or_insert(sd)
        };
        col.iter_mut().for_each(|v| *v = (*v - mean) / divisor);
        for i in 0..n {
            x[(i, k)] = col[i];
        }
    }
    Ok(x)
}

/// `x` with its first two columns rotated by `angle` radians (unchanged for Q = 1).
fn rotate_plane(x: MatRef<'_, f64>, angle: f64) -> Mat<f64> {
    let (sin, cos) = angle.sin_cos();
    Mat::from_fn(x.nrows(), x.ncols(), |i, k| match k {
        0 if x.ncols() > 1 => cos * x[(i, 0)] - sin * x[(i, 1)],
        1 => sin * x[(i, 0)] + cos * x[(i, 1)],
        _ => x[(i, k)],
    })
}

/// Runs the fit schedule: for each start, a warm phase (kernel and noise with
/// the latent points fixed) then the joint fit from the warm phase's best
/// point. Returns the best start's p (by the objective) and log-likelihood,
/// and the iterations and stop flag over all phases. `progress` sees the
/// iterations counted across phases, and the log-likelihood at the current
/// start's best point or the best finished start's if higher.
pub(super) fn run_schedule(
    objective: &dyn Maximand,
    starts: Vec<Vec<f64>>,
    warm_iters: usize,
    max_iters: usize,
    progress: &mut dyn FnMut(usize, f64) -> bool,
) -> Result<(Vec<f64>, f64, usize, bool), LatentError> {
    let mut best: Option<(f64, Vec<f64>, f64)> = None;
    let mut iterations = 0;
    for p0 in starts {
        let finished = best.as_ref().map_or(f64::NEG_INFINITY, |b| b.2);
        let mut stopped = false;
        let mut p = p0;
        for (budget, fix_latent) in [(warm_iters, true), (max_iters, false)] {
            let base = iterations;
            let mut watch = |i: usize, ll: f64| progress(base + i, ll.max(finished));
            let (next, _, its, stop) = maximize(objective, p, budget, fix_latent, &mut watch)?;
            p = next;
            iterations += its;
            if stop {
                stopped = true;
                break;
            }
        }
        let e = objective.evaluate_with(&p, None, true)?;
        if best.as_ref().is_none_or(|b| e.objective > b.0) {
            best = Some((e.objective, p, e.log_likelihood));
        }
        if stopped {
            let (_, p, ll) = best.expect("set above");
            return Ok((p, ll, iterations, true));
        }
    }
    let (_, p, ll) = best.ok_or_else(|| LatentError::FitFailed("no start".into()))?;
    Ok((p, ll, iterations, false))
}

impl GpLatent {
    /// Fits to the standardized weights `y` with raw `contexts` (empty slice for
    /// the plain GPLVM).
    pub(super) fn fit<R: Rng + ?Sized>(
        settings: &LatentSettings,
        y: Vec<Vec<f64>>,
        contexts: &[Vec<f64>],
        rng: &mut R,
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> Result<GpFit, LatentError> {
        let (n, d, q) = (y.len(), y[0].len(), settings.latent_dim);
        let c = contexts.first().map_or(0, Vec::len);
        let context_scaler = Scaler::fit(contexts, c, true);
        let s_rows: Vec<Vec<f64>> = contexts.iter().map(|r| context_scaler.apply(r)).collect();
        let s = Mat::from_fn(n, c, |i, j| s_rows[i][j]);
        let ym = to_mat(&y, d);
        // The plain GPLVM starts from the (unwhitened) PCA plane at several
        // rotations; the c-GPLVM from the whitened PCA of the context residuals.
        let (whiten, n_starts) = if c == 0 {
            (false, GPLVM_STARTS)
        } else {
            (true, 1)
        };
        let x0 = initial_latent(ym.as_ref(), s.as_ref(), q, whiten, rng)?;
        let kernel = build_kernel(q, c, settings.kernel);
        let objective = Objective {
            cov: kernel,
            y: ym.as_ref(),
            fixed: s.as_ref(),
            q,
            noise_floor: settings.noise_floor,
            prior: settings.latent_prior,
        };
        let initial_noise = INITIAL_NOISE.max(2.0 * settings.noise_floor);
        let start_points: Vec<Mat<f64>> = (0..n_starts)
            .map(|k| {
                let angle = std::f64::consts::FRAC_PI_2 * k as f64 / n_starts as f64;
                rotate_plane(x0.as_ref(), angle)
            })
            .collect();
        let rows = |m: MatRef<'_, f64>| -> Vec<Vec<f64>> {
            (0..m.nrows())
                .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect())
                .collect()
        };
        let (inputs, inducing, kernel, noise_variance, fitted) = match settings.inducing {
            None => {
                let starts = start_points
                    .iter()
                    .map(|x| objective.pack(x.as_ref(), &objective.cov, initial_noise))
                    .collect();
                let fitted =
                    run_schedule(&objective, starts, WARM_ITERS, settings.max_iters, progress)?;
                let (x, kernel, noise) = objective.unpack(&fitted.0)?;
                (rows(x.as_ref()), None, kernel, noise, fitted)
            }
            Some(m) => {
                // GPy's SparseGPLVM init: Z = M distinct rows of the initial inputs.
                let chosen = rand::seq::index::sample(rng, n, m.min(n)).into_vec();
                let sparse = SparseObjective {
                    base: objective,
                    inducing: chosen.len(),
                };
                let starts = start_points
                    .iter()
                    .map(|x| {
                        let z = Mat::from_fn(chosen.len(), q + c, |r, j| {
                            let i = chosen[r];
                            if j < q {
                                x[(i, j)]
                            } else {
                                s[(i, j - q)]
                            }
                        });
                        let base = &sparse.base;
                        sparse.pack(x.as_ref(), z.as_ref(), &base.cov, initial_noise)
                    })
                    .collect();
                let fitted =
                    run_schedule(&sparse, starts, WARM_ITERS, settings.max_iters, progress)?;
                let (x, z, kernel, noise) = sparse.unpack(&fitted.0)?;
                (
                    rows(x.as_ref()),
                    Some(rows(z.as_ref())),
                    kernel,
                    noise,
                    fitted,
                )
            }
        };
        let (_, log_likelihood, iterations, stopped_early) = fitted;
        let model = GpLatent {
            kernel,
            noise_variance,
            latent_dim: q,
            latent_prior: settings.latent_prior,
            context_scaler,
            inputs,
            outputs: y,
            inducing,
            factor: OnceLock::new(),
        };
        Ok(GpFit {
            model,
            log_likelihood,
            iterations,
            stopped_early,
        })
    }

    /// A GPLVM body without contexts or prior from fitted parts: the signal
    /// kernel, the noise variance, the latent points and the standardized
    /// outputs (one row per point each), as the shared GPLVM keeps each view.
    pub(super) fn from_parts(
        kernel: Kernel,
        noise_variance: f64,
        latent: Vec<Vec<f64>>,
        outputs: Vec<Vec<f64>>,
    ) -> GpLatent {
        GpLatent {
            kernel,
            noise_variance,
            latent_dim: latent.first().map_or(0, Vec::len),
            latent_prior: false,
            context_scaler: Scaler::fit(&[], 0, false),
            inputs: latent,
            outputs,
            inducing: None,
            factor: OnceLock::new(),
        }
    }

    /// The signal kernel.
    pub(super) fn kernel(&self) -> &Kernel {
        &self.kernel
    }

    /// The standardized training outputs, one row per point.
    pub(super) fn outputs(&self) -> &[Vec<f64>] {
        &self.outputs
    }

    fn factor(&self) -> Result<&Factor, LatentError> {
        self.factor
            .get_or_init(|| {
                let p = self.inputs[0].len();
                let inputs = to_mat(&self.inputs, p);
                let y = to_mat(&self.outputs, self.outputs[0].len());
                if let Some(z) = &self.inducing {
                    let (x, z) = (dense::row_major(inputs.as_ref()), z.concat());
                    let (terms, _, _) = SparseTerms::new(
                        &self.kernel,
                        Rows {
                            data: &x,
                            n: self.inputs.len(),
                            d: p,
                        },
                        Rows {
                            data: &z,
                            n: z.len() / p,
                            d: p,
                        },
                        self.noise_variance,
                        y.as_ref(),
                    )?;
                    let (alpha, explained) = terms.posterior(self.noise_variance);
                    return Ok(Factor {
                        inputs: mat_from_row_major(&z, z.len() / p, p),
                        alpha,
                        explained,
                    });
                }
                let mut k = self.kernel.matrix(inputs.as_ref());
                for i in 0..k.nrows() {
                    k[(i, i)] += self.noise_variance;
                }
                let (chol, _) = jittered_cholesky(k.as_ref())?;
                let alpha = cholesky_solve(chol.as_ref(), y.as_ref())?;
                let n = k.nrows();
                let explained =
                    dense::mat_from_col_major(&inverse_from_cholesky(chol.as_ref()), n, n);
                Ok(Factor {
                    inputs,
                    alpha,
                    explained,
                })
            })
            .as_ref()
            .map_err(Clone::clone)
    }

    /// The fitted latent points (the latent columns of the inputs).
    pub(super) fn latent_points(&self) -> Vec<Vec<f64>> {
        self.inputs
            .iter()
            .map(|r| r[..self.latent_dim].to_vec())
            .collect()
    }

    /// The model input [x, standardized s] (s dropped by the plain GPLVM).
    fn input(&self, latent: &[f64], context: &[f64]) -> Vec<f64> {
        let mut row = latent.to_vec();
        if !self.context_scaler.mean.is_empty() {
            row.extend(self.context_scaler.apply(context));
        }
        row
    }

    /// Posterior mean (D) and the variance of the noise-free function (D copies)
    /// at (latent, context), in standardized units.
    pub(super) fn decode(
        &self,
        latent: &[f64],
        context: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        let f = self.factor()?;
        let row = self.input(latent, context);
        let xs = Mat::from_fn(1, row.len(), |_, j| row[j]);
        let ks = self.kernel.cross(xs.as_ref(), f.inputs.as_ref());
        let mean = (&ks * &f.alpha).row(0).iter().copied().collect();
        let explained = (&ks * &f.explained * ks.transpose())[(0, 0)];
        let var = (self.kernel.prior_variance(false) - explained).max(0.0);
        Ok((mean, vec![var; f.alpha.ncols()]))
    }

    /// −log N(y | μ(x), v(x) I) (− log N(x | 0, I) with the prior) and its
    /// gradient in x, with v the predictive variance of a noisy observation.
    fn encode_cost(
        &self,
        f: &Factor,
        y: &[f64],
        s: &[f64],
        x: &[f64],
        grad: &mut [f64],
    ) -> Option<f64> {
        let q = self.latent_dim;
        let mut row = x.to_vec();
        row.extend_from_slice(s);
        let (k, jac) = self.kernel.cross_point_grad(&row, f.inputs.as_ref());
        let n = k.len();
        let d = y.len();
        let kcol = Mat::from_fn(n, 1, |i, _| k[i]);
        let w = &f.explained * &kcol;
        let v = self.kernel.prior_variance(false) + self.noise_variance
            - (0..n).map(|i| k[i] * w[(i, 0)]).sum::<f64>();
        let v = v.max(self.noise_variance);
        let mean = kcol.transpose() * &f.alpha;
        let resid: Vec<f64> = (0..d).map(|j| y[j] - mean[(0, j)]).collect();
        let sq: f64 = resid.iter().map(|r| r * r).sum();
        let mut cost = 0.5 * d as f64 * (LN_2PI + v.ln()) + 0.5 * sq / v;
        if self.latent_prior {
            cost += 0.5 * x.iter().map(|t| t * t).sum::<f64>();
        }
        // dμ_j/dx_c = Σ_i jac_ic α_ij; dv/dx_c = −2 Σ_i jac_ic w_i.
        let jr = (0..n)
            .map(|i| (0..d).map(|j| f.alpha[(i, j)] * resid[j]).sum::<f64>())
            .collect::<Vec<f64>>();
        let dcost_dv = 0.5 * d as f64 / v - 0.5 * sq / (v * v);
        for (c, g) in grad.iter_mut().enumerate().take(q) {
            let mut dmu_r = 0.0;
            let mut dv = 0.0;
            for i in 0..n {
                dmu_r += jac[(i, c)] * jr[i];
                dv -= 2.0 * jac[(i, c)] * w[(i, 0)];
            }
            *g = -dmu_r / v + dcost_dv * dv + if self.latent_prior { x[c] } else { 0.0 };
        }
        Some(cost)
    }

    /// The latent point that best explains the standardized weights `y` at `context`.
    pub(super) fn encode(&self, y: &[f64], context: &[f64]) -> Result<Vec<f64>, LatentError> {
        let f = self.factor()?;
        let q = self.latent_dim;
        let row = self.input(&vec![0.0; q], context);
        let s = row[q..].to_vec();
        let mut order: Vec<(f64, usize)> = self
            .outputs
            .iter()
            .enumerate()
            .map(|(i, o)| (o.iter().zip(y).map(|(a, b)| (a - b).powi(2)).sum(), i))
            .collect();
        order.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        let mut scratch = vec![0.0; q];
        let start = order
            .iter()
            .take(ENCODE_CANDIDATES)
            .filter_map(|&(_, i)| {
                let x = &self.inputs[i][..q];
                self.encode_cost(f, y, &s, x, &mut scratch)
                    .map(|cost| (cost, x.to_vec()))
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, x)| x)
            .ok_or_else(|| LatentError::FitFailed("encoding could not start".into()))?;
        let cost = |x: &[f64], g: &mut [f64]| self.encode_cost(f, y, &s, x, g).map(|c| (c, c));
        let budget = lbfgs_settings(ENCODE_MAX_ITERS, 0.0);
        let m = minimize(cost, start, &budget, &mut |_, _| true)
            .ok_or_else(|| LatentError::FitFailed("encoding failed".into()))?;
        Ok(m.x)
    }

    /// Length-scales of the latent columns 0..Q, read from the kernel's SE leaves.
    pub(super) fn latent_lengthscales(&self) -> Vec<f64> {
        fn walk(k: &Kernel, out: &mut [f64]) {
            match k {
                Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => {
                    for (&c, &l) in a.columns.iter().zip(&a.lengthscales) {
                        if c < out.len() {
                            out[c] = l;
                        }
                    }
                }
                Kernel::Sum { terms: parts } | Kernel::Product { factors: parts } => {
                    parts.iter().for_each(|p| walk(p, out))
                }
                Kernel::White { .. } | Kernel::Constant { .. } => {}
            }
        }
        let mut out = vec![f64::INFINITY; self.latent_dim];
        walk(&self.kernel, &mut out);
        out
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::super::{KernelStructure, LatentKind, LatentModel, LatentSettings};
    use super::*;
    use faer::Side;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    pub(in crate::latent) fn random_mat(
        rows: usize,
        cols: usize,
        rng: &mut ChaCha8Rng,
    ) -> Mat<f64> {
        Mat::from_fn(rows, cols, |_, _| rng.sample(StandardNormal))
    }

    /// max |a − f| / max(‖f‖∞, 1e-3).
    fn rel_err(analytic: &[f64], numeric: &[f64]) -> f64 {
        let scale = numeric.iter().fold(1e-3_f64, |m, v| m.max(v.abs()));
        analytic
            .iter()
            .zip(numeric)
            .map(|(a, f)| (a - f).abs())
            .fold(0.0, f64::max)
            / scale
    }

    /// Analytic gradient of `objective` at `p` against central differences.
    pub(in crate::latent) fn gradient_error(objective: &dyn Maximand, p: &[f64]) -> f64 {
        let mut grad = vec![0.0; p.len()];
        objective.evaluate_with(p, Some(&mut grad), true).unwrap();
        let h = 1e-5;
        let numeric: Vec<f64> = (0..p.len())
            .map(|k| {
                let at = |delta: f64| {
                    let mut q = p.to_vec();
                    q[k] += delta;
                    objective.evaluate_with(&q, None, true).unwrap().objective
                };
                (at(h) - at(-h)) / (2.0 * h)
            })
            .collect();
        rel_err(&grad, &numeric)
    }

    /// A linear kernel v·XXᵀ (test only: the GP module has none).
    #[derive(Clone)]
    struct Linear {
        variance: f64,
    }

    impl Covariance for Linear {
        fn n_params(&self) -> usize {
            1
        }
        fn log_params(&self) -> Vec<f64> {
            vec![self.variance.ln()]
        }
        fn set_log_params(&mut self, p: &[f64]) -> Result<(), LatentError> {
            self.variance = p[0].exp();
            Ok(())
        }
        type Cache = ();
        fn matrix(&self, x: Rows<'_>) -> (Vec<f64>, ()) {
            let (n, dot) = (x.n, |i: usize, j: usize| -> f64 {
                x.row(i).iter().zip(x.row(j)).map(|(a, b)| a * b).sum()
            });
            let k = (0..n * n)
                .map(|e| self.variance * dot(e % n, e / n))
                .collect();
            (k, ())
        }
        fn gradients(&self, x: Rows<'_>, _: &(), g: &[f64], dx: Option<&mut [f64]>) -> Vec<f64> {
            let k = self.matrix(x).0;
            let dlog: f64 = g.iter().zip(&k).map(|(g, k)| g * k).sum();
            if let Some(dx) = dx {
                // dL/dx_i = v Σ_j (G_ij + G_ji) x_j.
                let n = x.n;
                for i in 0..n {
                    for j in 0..n {
                        let gs = self.variance * (g[i + j * n] + g[j + i * n]);
                        for (o, v) in dx[i * x.d..(i + 1) * x.d].iter_mut().zip(x.row(j)) {
                            *o += gs * v;
                        }
                    }
                }
            }
            vec![dlog]
        }
    }

    #[test]
    fn likelihood_gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (n, d, q, c) = (9, 4, 2, 3);
        let y = random_mat(n, d, &mut rng);
        let s = random_mat(n, c, &mut rng);
        let none = Mat::<f64>::zeros(n, 0);
        let cases = [
            (build_kernel(q, 0, KernelStructure::Additive), none.as_ref()),
            (build_kernel(q, c, KernelStructure::Additive), s.as_ref()),
            (build_kernel(q, c, KernelStructure::Product), s.as_ref()),
        ];
        for (kernel, fixed) in cases {
            for prior in [false, true] {
                let objective = Objective {
                    cov: kernel.clone(),
                    y: y.as_ref(),
                    fixed,
                    q,
                    noise_floor: 1e-3,
                    prior,
                };
                // Random latent points and parameters around 1, noise ≠ 1.
                let mut p: Vec<f64> = (0..objective.dim())
                    .map(|_| 0.5 * rng.sample::<f64, _>(StandardNormal))
                    .collect();
                *p.last_mut().unwrap() = 0.3f64.ln();
                let e = gradient_error(&objective, &p);
                assert!(e < 1e-5, "{kernel:?} prior {prior}: gradient error {e}");
            }
        }
        // And for the test-only linear kernel used below.
        let objective = Objective {
            cov: Linear { variance: 0.7 },
            y: y.as_ref(),
            fixed: none.as_ref(),
            q,
            noise_floor: 1e-3,
            prior: false,
        };
        let p: Vec<f64> = (0..objective.dim())
            .map(|_| rng.sample::<f64, _>(StandardNormal))
            .collect();
        assert!(gradient_error(&objective, &p) < 1e-5);
    }

    #[test]
    fn likelihood_is_the_exact_gaussian_density() {
        // Σ_d log N(y_d | 0, K + σ²I) by eigen-decomposition, with σ² = 0.37 ≠ 1 and
        // a signal variance ≠ 1 (a dropped 1/σ, or σ² taken as 1, would show).
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let (n, d, q, c) = (8, 3, 2, 2);
        let y = random_mat(n, d, &mut rng);
        let s = random_mat(n, c, &mut rng);
        let objective = Objective {
            cov: build_kernel(q, c, KernelStructure::Product),
            y: y.as_ref(),
            fixed: s.as_ref(),
            q,
            noise_floor: 1e-3,
            prior: false,
        };
        let mut p: Vec<f64> = (0..objective.dim())
            .map(|_| 0.3 * rng.sample::<f64, _>(StandardNormal))
            .collect();
        let last = p.len() - 1;
        p[last] = (0.37f64 - 1e-3).ln();
        p[last - 1 - q - c] = 2.5f64.ln(); // the constant (signal variance)
        let (x, cov, noise) = objective.unpack(&p).unwrap();
        assert!((noise - 0.37).abs() < 1e-14);
        let mut k = cov.matrix(x.as_ref());
        for i in 0..n {
            k[(i, i)] += noise;
        }
        let eig = k.self_adjoint_eigen(Side::Lower).unwrap();
        let (u, lam) = (eig.U(), eig.S().column_vector());
        let mut direct = 0.0;
        for j in 0..d {
            let mut quad = 0.0;
            for m in 0..n {
                let proj: f64 = (0..n).map(|i| u[(i, m)] * y[(i, j)]).sum();
                quad += proj * proj / lam[m];
            }
            let logdet: f64 = (0..n).map(|m| lam[m].ln()).sum();
            direct += -0.5 * (n as f64 * LN_2PI + logdet + quad);
        }
        let ours = objective.evaluate(&p, None).unwrap().log_likelihood;
        assert!(
            (ours - direct).abs() < 1e-10 * direct.abs(),
            "{ours} vs {direct}"
        );
    }

    #[test]
    fn product_kernel_is_one_se_ard_over_latent_and_context() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let x = random_mat(6, 5, &mut rng);
        let mut joint = build_kernel(2, 3, KernelStructure::Product);
        joint
            .set_log_params(&[0.4, 0.1, -0.2, 0.3, 0.5, -0.1])
            .unwrap();
        let ls = |cols: Vec<usize>, l: Vec<f64>| {
            Kernel::SeArd(Ard {
                columns: cols,
                lengthscales: l.into_iter().map(f64::exp).collect(),
            })
        };
        let factored = Kernel::Product {
            factors: vec![
                Kernel::Constant {
                    variance: 0.4f64.exp(),
                },
                ls(vec![0, 1], vec![0.1, -0.2]),
                ls(vec![2, 3, 4], vec![0.3, 0.5, -0.1]),
            ],
        };
        let (a, b) = (joint.matrix(x.as_ref()), factored.matrix(x.as_ref()));
        for i in 0..6 {
            for j in 0..6 {
                assert!((a[(i, j)] - b[(i, j)]).abs() < 1e-14);
            }
        }
    }

    /// Principal angles (radians) between the column spans of `a` and `b` (N×Q each).
    fn principal_angles(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Vec<f64> {
        let qa = a.qr().compute_thin_Q();
        let qb = b.qr().compute_thin_Q();
        let m = qa.transpose() * &qb;
        m.singular_values()
            .unwrap()
            .into_iter()
            .map(|s| s.clamp(-1.0, 1.0).acos())
            .collect()
    }

    #[test]
    fn linear_gplvm_recovers_the_pca_subspace() {
        // With K = v XXᵀ + σ²I the maximum-likelihood X spans the top-Q
        // eigenvectors of YYᵀ (Lawrence 2005). Start from random latent points.
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let (n, d, q) = (30, 6, 2);
        let z = random_mat(n, q, &mut rng);
        let a = random_mat(q, d, &mut rng);
        let mut y = &z * &a + random_mat(n, d, &mut rng) * faer::Scale(0.3);
        for j in 0..d {
            let mean = (0..n).map(|i| y[(i, j)]).sum::<f64>() / n as f64;
            (0..n).for_each(|i| y[(i, j)] -= mean);
        }
        let none = Mat::<f64>::zeros(n, 0);
        let objective = Objective {
            cov: Linear { variance: 1.0 },
            y: y.as_ref(),
            fixed: none.as_ref(),
            q,
            noise_floor: 1e-6,
            prior: false,
        };
        let x0 = random_mat(n, q, &mut rng);
        let p0 = objective.pack(x0.as_ref(), &objective.cov, 0.5);
        let (p, _, _, _) = maximize(&objective, p0, 2000, false, &mut |_, _| true).unwrap();
        let x = Mat::from_fn(n, q, |i, c| p[i * q + c]);
        let yyt = &y * y.transpose();
        let eig = yyt.self_adjoint_eigen(Side::Lower).unwrap();
        let values = eig.S().column_vector();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&i, &j| values[j].total_cmp(&values[i]));
        let top = Mat::from_fn(n, q, |i, c| eig.U()[(i, order[c])]);
        let angles = principal_angles(x.as_ref(), top.as_ref());
        assert!(
            angles.iter().all(|t| *t < 1e-3),
            "principal angles {angles:?}"
        );
        // The random start itself is far from the subspace.
        let start = principal_angles(x0.as_ref(), top.as_ref());
        assert!(start.iter().any(|t| *t > 0.3), "{start:?}");
    }

    /// Weights from a smooth map of 2 latent and 2 context variables plus noise.
    pub(crate) fn synthetic(n: usize, seed: u64) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let d = 12;
        let mut weights = Vec::with_capacity(n);
        let mut contexts = Vec::with_capacity(n);
        for _ in 0..n {
            let z: [f64; 2] = [rng.sample(StandardNormal), rng.sample(StandardNormal)];
            let s = [
                f64::from(rng.random_range(0..2u8)),
                rng.random_range(0.0..1.0),
            ];
            weights.push(
                (0..d)
                    .map(|j| {
                        let t = j as f64 / d as f64;
                        (z[0] + 2.0 * t).sin()
                            + 0.5 * z[1] * (3.0 * t).cos()
                            + s[0] * t
                            + (s[1] * 2.0 - z[0] * t).tanh()
                            + 0.05 * rng.sample::<f64, _>(StandardNormal)
                    })
                    .collect(),
            );
            contexts.push(s.to_vec());
        }
        (weights, contexts)
    }

    fn fit(kind: LatentKind, kernel: KernelStructure, n: usize) -> LatentModel {
        let (w, s) = synthetic(n, 21);
        let mut settings = LatentSettings::new(kind, 2);
        settings.kernel = kernel;
        settings.max_iters = 200;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        LatentModel::fit(&settings, &w, &s, &mut rng, &mut |_, _| true).unwrap()
    }

    #[test]
    fn encode_decode_round_trip() {
        for (kind, kernel) in [
            (LatentKind::Gplvm, KernelStructure::Additive),
            (LatentKind::Cgplvm, KernelStructure::Additive),
            (LatentKind::Cgplvm, KernelStructure::Product),
        ] {
            let m = fit(kind, kernel, 40);
            let (_, s) = synthetic(40, 21);
            assert!(m.iterations() > 10, "{}", m.iterations());
            assert!(m.log_likelihood().is_finite());
            for i in [0, 7, 19] {
                let xi = &m.latent_points()[i];
                let decoded = m.decode(xi, &s[i]).unwrap();
                assert!(decoded.variance.iter().all(|v| *v >= 0.0));
                let x = m.encode(&decoded.mean, &s[i]).unwrap();
                let again = m.decode(&x, &s[i]).unwrap().mean;
                let err = again
                    .iter()
                    .zip(&decoded.mean)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    .sqrt();
                let rms = err / (again.len() as f64).sqrt();
                assert!(
                    rms < 5e-3,
                    "{kind:?} {kernel:?} point {i}: decode error {rms}"
                );
                let dist = x.iter().zip(xi).map(|(a, b)| (a - b).powi(2)).sum::<f64>();
                assert!(
                    dist.sqrt() < 0.05,
                    "{kind:?} {kernel:?}: encode moved {x:?} vs {xi:?}"
                );
            }
            // Far from the data the variance returns to the prior's.
            let far = m.decode(&[50.0, -50.0], &s[0]).unwrap();
            let near = m.decode(&m.latent_points()[0], &s[0]).unwrap();
            assert!(far.variance[0] > 10.0 * near.variance[0]);
            let relevance = m.ard_relevance().unwrap();
            assert!(relevance.len() == 2 && relevance.iter().all(|r| r.is_finite() && *r > 0.0));
            let (lo, hi) = m.bounding_box(0.1);
            for p in m.latent_points() {
                for k in 0..2 {
                    assert!(lo[k] < p[k] && p[k] < hi[k]);
                }
            }
            // The spread box: centred on the points' mean, 2·k s.d. wide.
            let (slo, shi) = m.spread_box(1.5);
            let points = m.latent_points();
            for k in 0..2 {
                let n = points.len() as f64;
                let mean = points.iter().map(|p| p[k]).sum::<f64>() / n;
                let sd = (points.iter().map(|p| (p[k] - mean).powi(2)).sum::<f64>() / n).sqrt();
                assert!((0.5 * (slo[k] + shi[k]) - mean).abs() < 1e-12);
                assert!((shi[k] - slo[k] - 3.0 * sd).abs() < 1e-12);
                assert!(lo[k] < slo[k] && shi[k] < hi[k], "inside the bounding box");
            }
        }
    }

    #[test]
    fn serde_round_trip_decodes_identically_and_fits_are_deterministic() {
        let m = fit(LatentKind::Cgplvm, KernelStructure::Product, 30);
        let text = serde_json::to_string(&m).unwrap();
        let back: LatentModel = serde_json::from_str(&text).unwrap();
        let (w, s) = synthetic(30, 21);
        let probe = [0.3, -0.4];
        assert_eq!(
            m.decode(&probe, &s[3]).unwrap(),
            back.decode(&probe, &s[3]).unwrap()
        );
        assert_eq!(
            m.encode(&w[3], &s[3]).unwrap(),
            back.encode(&w[3], &s[3]).unwrap()
        );
        assert_eq!(serde_json::to_string(&back).unwrap(), text);
        let again = fit(LatentKind::Cgplvm, KernelStructure::Product, 30);
        assert_eq!(serde_json::to_string(&again).unwrap(), text);
    }

    #[test]
    fn progress_reports_and_stops() {
        let (w, s) = synthetic(25, 3);
        let settings = LatentSettings::new(LatentKind::Cgplvm, 2);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut seen = Vec::new();
        let m = LatentModel::fit(&settings, &w, &s, &mut rng, &mut |i, ll| {
            seen.push((i, ll));
            i < 5
        })
        .unwrap();
        assert!(m.stopped_early());
        assert_eq!(m.iterations(), 5);
        assert_eq!(seen.len(), 5);
        assert!(seen
            .windows(2)
            .all(|p| p[1].1 >= p[0].1 - 1e-9 * p[0].1.abs()));
        assert_eq!(seen[4].1, m.log_likelihood());
    }

    #[test]
    fn settings_are_validated_by_field() {
        let (w, s) = synthetic(10, 3);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let field_of = |settings: &LatentSettings, s: &[Vec<f64>], rng: &mut ChaCha8Rng| {
            match LatentModel::fit(settings, &w, s, rng, &mut |_, _| true) {
                Err(LatentError::InvalidSetting { field, .. }) => field,
                other => panic!("expected a setting error, got {other:?}"),
            }
        };
        let mut bad = LatentSettings::new(LatentKind::Gplvm, 0);
        assert_eq!(field_of(&bad, &s, &mut rng), "latent_dim");
        bad.latent_dim = 10;
        assert_eq!(field_of(&bad, &s, &mut rng), "latent_dim");
        bad.latent_dim = 2;
        bad.max_iters = 0;
        assert_eq!(field_of(&bad, &s, &mut rng), "max_iters");
        bad.max_iters = 10;
        bad.noise_floor = 0.0;
        assert_eq!(field_of(&bad, &s, &mut rng), "noise_floor");
        let empty = vec![vec![]; 10];
        assert_eq!(
            field_of(
                &LatentSettings::new(LatentKind::Cgplvm, 2),
                &empty,
                &mut rng
            ),
            "kind"
        );
        // The API's Model body parses, with defaults; unknown fields are rejected.
        let parsed: LatentSettings = serde_json::from_str(
            r#"{"kind": "cgplvm", "latent_dim": 2, "kernel": "product", "max_iters": 50}"#,
        )
        .unwrap();
        assert_eq!(parsed.kernel, KernelStructure::Product);
        assert!(parsed.latent_prior && parsed.noise_floor == 1e-3);
        assert!(serde_json::from_str::<LatentSettings>(
            r#"{"kind": "pca", "latent_dim": 2, "x": 1}"#
        )
        .is_err());
        let m = fit(LatentKind::Gplvm, KernelStructure::Additive, 12);
        assert!(matches!(
            m.decode(&[0.0], &s[0]),
            Err(LatentError::InvalidData {
                field: "latent",
                ..
            })
        ));
        assert!(matches!(
            m.decode(&[0.0, f64::NAN], &s[0]),
            Err(LatentError::InvalidData {
                field: "latent",
                ..
            })
        ));
        assert!(matches!(
            m.encode(&w[0][..3], &s[0]),
            Err(LatentError::InvalidData {
                field: "weights",
                ..
            })
        ));
    }

    #[derive(Deserialize)]
    struct GpyVariant {
        log_likelihood: f64,
        rmse_train: f64,
        rmse_clean: f64,
    }

    #[derive(Deserialize)]
    struct Fixture {
        weights: Vec<Vec<f64>>,
        contexts: Vec<Vec<f64>>,
        clean_weights: Vec<Vec<f64>>,
        gpy: std::collections::HashMap<String, GpyVariant>,
    }

    fn fixture() -> Fixture {
        serde_json::from_str(include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/cgplvm_gpy.json"
        )))
        .unwrap()
    }

    /// RMSE of the decoded training points against `target`.
    fn rmse_against(m: &LatentModel, contexts: &[Vec<f64>], target: &[Vec<f64>]) -> f64 {
        let mut sq = 0.0;
        for (i, t) in target.iter().enumerate() {
            let mean = m.decode(&m.latent_points()[i], &contexts[i]).unwrap().mean;
            sq += mean
                .iter()
                .zip(t)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
        }
        (sq / (target.len() * target[0].len()) as f64).sqrt()
    }

    /// Fits the fixture like GPy does: standardized weights, no latent prior.
    fn fit_fixture(f: &Fixture, kind: LatentKind, kernel: KernelStructure) -> LatentModel {
        let mut settings = LatentSettings::new(kind, 2);
        settings.kernel = kernel;
        settings.latent_prior = false;
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        LatentModel::fit(&settings, &f.weights, &f.contexts, &mut rng, &mut |_, _| {
            true
        })
        .unwrap()
    }

    #[test]
    fn matches_or_beats_gpy_on_the_fixture() {
        let f = fixture();
        let mut failures = Vec::new();
        for (name, kind, kernel) in [
            ("product", LatentKind::Cgplvm, KernelStructure::Product),
            ("additive", LatentKind::Cgplvm, KernelStructure::Additive),
            ("gplvm", LatentKind::Gplvm, KernelStructure::Additive),
        ] {
            let gpy = &f.gpy[name];
            let m = fit_fixture(&f, kind, kernel);
            let clean = rmse_against(&m, &f.contexts, &f.clean_weights);
            println!(
                "{name}: LL ours {:.3} GPy {:.3}; RMSE ours {:.5} GPy {:.5}; vs clean ours {clean:.5} GPy {:.5}; {} iterations, noise {:.4}",
                m.log_likelihood(),
                gpy.log_likelihood,
                m.reconstruction_rmse(),
                gpy.rmse_train,
                gpy.rmse_clean,
                m.iterations(),
                m.noise_variance(),
            );
            // The log-likelihood is asserted for all three models. The RMSE
            // only for the product kernel: the additive c-GPLVM and the plain
            // GPLVM reach higher likelihoods than GPy at slightly higher
            // training RMSE (a smoother fit), reported above.
            if m.log_likelihood() < gpy.log_likelihood - 1e-6 * gpy.log_likelihood.abs() {
                failures.push(format!("{name}: log-likelihood below GPy's"));
            }
            if name == "product" {
                if m.reconstruction_rmse() > gpy.rmse_train * (1.0 + 1e-6) {
                    failures.push(format!("{name}: RMSE above GPy's"));
                }
                if clean > gpy.rmse_clean * (1.0 + 1e-6) {
                    failures.push(format!("{name}: clean RMSE above GPy's"));
                }
            }
        }
        assert!(failures.is_empty(), "{failures:?}");
    }
}
