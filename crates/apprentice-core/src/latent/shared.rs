//! Shared GPLVM (Ek et al.; the thesis' human-to-robot model): one latent
//! space X explains several observation spaces ("views", e.g. a human's and a
//! robot's joint values of the same motions), each through its own GPLVM.
//!
//! A weights row is the concatenation of the views' values, split by the
//! `views` setting (their widths, in order). Objective: Σ_v log p(Y_v | X, Φ_v),
//! each term the exact GPLVM likelihood of [`super::gplvm`] with an SE-ARD +
//! white kernel of its own (variance, Q length-scales, noise over a floor).
//!
//! Back constraint (Lawrence & Quiñonero-Candela): with `back_constraint`
//! {view, lengthscale} the latent points are a kernel regression of that view,
//! X = K_bc W + 1 bᵀ with K_bc the fixed RBF matrix of the view's standardized
//! rows (GPy's `Kernel` mapping, without its learned kernel), and W, b are
//! optimized instead of X: dL/dW = K_bcᵀ dL/dX, dL/db = Σ_n dL/dx_n. A new
//! point of that view maps to x = k_bc(y, Y_bc) W + b in closed form; without
//! the constraint (or from another view) a point maps by maximizing the
//! view's predictive density over x, as the GPLVM encodes.
//!
//! Fit: X starts at the PCA of all views' standardized values (the thesis
//! averages each view's PCA solution, whose arbitrary signs can cancel; the
//! joint PCA has no such ambiguity); with a back constraint W starts at the
//! ridge regression of that start on K_bc. A warm phase of `warm_iters` fits
//! the hyperparameters with X fixed, then L-BFGS fits everything jointly for
//! at most `max_iters`. **Transfer** ([`super::LatentModel::transfer`]) keeps X
//! and the other views and fits only a new view's hyperparameters (a GP
//! regression from the fixed X to the new view).

use std::sync::Arc;

use faer::Mat;
use rand::RngCore;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::gplvm::{
    build_kernel, initial_latent, maximize, run_schedule, to_mat, Evaluation, GpLatent, Maximand,
    Objective, INITIAL_NOISE,
};
use super::{
    invalid_data, tagged, untagged, Family, FitShape, FitStep, FittedLatent, KernelStructure,
    KindFit, LatentError, LatentKind, ModelSettings, Training, Transferred, WeightLayout,
};
use crate::budget::{Cost, StepKind};
use crate::gp::kernel::{Ard, Kernel};
use crate::linalg::{cholesky_solve, jittered_cholesky};
use crate::settings::{from_value_strict, SettingError};

/// Ridge on K_bc of the back constraint's initial regression.
const INIT_RIDGE: f64 = 1e-3;
/// Largest accepted `max_iters` and `warm_iters`.
const ITERS_LIMIT: usize = 100_000;

/// The kernel of one view: SE-ARD + white with the white variance above `noise_floor`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ViewKernel {
    /// Floor on the view's noise variance, in standardized units (default 1e-3).
    #[serde(default = "default_noise_floor")]
    pub noise_floor: f64,
}

/// A kernel back constraint: X a kernel regression of one view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackConstraint {
    /// Index of the constrained view in `views`.
    pub view: usize,
    /// RBF length-scale of K_bc on the view's standardized values.
    pub lengthscale: f64,
}

/// Settings of the `shared-gplvm` kind.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SharedSettings {
    /// The kind (always `shared-gplvm`).
    pub kind: LatentKind,
    /// Latent dimension Q.
    pub latent_dim: usize,
    /// Widths of the views, in the order their values sit in a weights row (≥ 2
    /// views, summing to the weight dimension).
    pub views: Vec<usize>,
    /// The kernel of each view (one per view; default all at their defaults).
    #[serde(default)]
    pub kernels: Vec<ViewKernel>,
    /// The back constraint, or `null` for free latent points (the default).
    #[serde(default)]
    pub back_constraint: Option<BackConstraint>,
    /// L-BFGS iterations of the joint fit (default 500).
    #[serde(default = "default_max_iters")]
    pub max_iters: usize,
    /// L-BFGS iterations of the hyperparameters with X fixed before the joint
    /// fit (default 0, as GPy's BCGPLVM).
    #[serde(default)]
    pub warm_iters: usize,
}

fn default_noise_floor() -> f64 {
    1e-3
}

fn default_max_iters() -> usize {
    500
}

impl SharedSettings {
    /// Default settings for views of `views` widths, latent dimension `latent_dim`.
    pub fn new(latent_dim: usize, views: Vec<usize>) -> SharedSettings {
        SharedSettings {
            kind: LatentKind::SharedGplvm,
            latent_dim,
            kernels: vec![
                ViewKernel {
                    noise_floor: default_noise_floor()
                };
                views.len()
            ],
            views,
            back_constraint: None,
            max_iters: default_max_iters(),
            warm_iters: 0,
        }
    }

    /// Checks each option on its own and fills `kernels` when empty; errors
    /// name the field.
    fn validated(mut self) -> Result<SharedSettings, LatentError> {
        let invalid = |field: &'static str, message: String| {
            Err(LatentError::InvalidSetting { field, message })
        };
        if self.views.len() < 2 || self.views.contains(&0) {
            return invalid(
                "views",
                format!(
                    "must list at least 2 positive view widths, got {:?}",
                    self.views
                ),
            );
        }
        if self.kernels.is_empty() {
            self.kernels = vec![
                ViewKernel {
                    noise_floor: default_noise_floor()
                };
                self.views.len()
            ];
        }
        if self.kernels.len() != self.views.len() {
            return invalid(
                "kernels",
                format!(
                    "{} kernels for {} views",
                    self.kernels.len(),
                    self.views.len()
                ),
            );
        }
        if let Some(k) = self
            .kernels
            .iter()
            .find(|k| !(k.noise_floor.is_finite() && k.noise_floor > 0.0 && k.noise_floor < 1.0))
        {
            return invalid(
                "kernels",
                format!("noise_floor must be in (0, 1), got {}", k.noise_floor),
            );
        }
        if let Some(bc) = self.back_constraint {
            if bc.view >= self.views.len() {
                return invalid(
                    "back_constraint",
                    format!("view {} of {} views", bc.view, self.views.len()),
                );
            }
            if !(bc.lengthscale.is_finite() && bc.lengthscale > 0.0) {
                return invalid(
                    "back_constraint",
                    format!("lengthscale must be positive, got {}", bc.lengthscale),
                );
            }
        }
        for (field, iters, least) in [
            ("max_iters", self.max_iters, 1),
            ("warm_iters", self.warm_iters, 0),
        ] {
            if iters < least || iters > ITERS_LIMIT {
                return invalid(
                    field,
                    format!("must be in {least}..={ITERS_LIMIT}, got {iters}"),
                );
            }
        }
        Ok(self)
    }

    /// Checks that the views' widths add up to the weight dimension `d`.
    fn check_width(&self, d: usize) -> Result<(), LatentError> {
        let total: usize = self.views.iter().sum();
        if total != d {
            return Err(LatentError::InvalidSetting {
                field: "views",
                message: format!(
                    "widths {:?} sum to {total}, the weights have {d}",
                    self.views
                ),
            });
        }
        Ok(())
    }

    fn parse(settings: &ModelSettings) -> Result<SharedSettings, LatentError> {
        settings.parse::<SharedSettings>()?.validated()
    }
}

/// Column ranges of views of `widths`.
pub(super) fn view_ranges(widths: &[usize]) -> Vec<std::ops::Range<usize>> {
    let mut start = 0;
    widths
        .iter()
        .map(|w| {
            let r = start..start + w;
            start += w;
            r
        })
        .collect()
}

/// The fixed RBF matrix K_bc of a view's rows (column-major N×N as a faer Mat).
fn bc_kernel(lengthscale: f64, width: usize) -> Kernel {
    Kernel::SeArd(Ard::all(width, lengthscale))
}

/// The shared objective over p = [latent block, (log θ_v, t_v) per view], the
/// latent block X (N·Q, row-major) or, with a back constraint, W (N·Q) then b (Q).
struct SharedObjective<'a> {
    /// Each view's GPLVM objective (its latent block is overwritten by X).
    views: Vec<Objective<'a, Kernel>>,
    /// K_bc, when back-constrained.
    bc: Option<Mat<f64>>,
    n: usize,
    q: usize,
}

impl SharedObjective<'_> {
    fn latent_len(&self) -> usize {
        self.n * self.q + if self.bc.is_some() { self.q } else { 0 }
    }

    /// Hyperparameters per view (its kernel's then its noise's).
    fn view_len(&self, v: usize) -> usize {
        self.views[v].cov.n_params() + 1
    }

    /// X (row-major N·Q) of the latent block.
    fn latent(&self, block: &[f64]) -> Vec<f64> {
        let (n, q) = (self.n, self.q);
        match &self.bc {
            None => block.to_vec(),
            Some(k) => {
                let (w, b) = block.split_at(n * q);
                let mut x = vec![0.0; n * q];
                for i in 0..n {
                    for m in 0..n {
                        let kim = k[(i, m)];
                        for c in 0..q {
                            x[i * q + c] += kim * w[m * q + c];
                        }
                    }
                    for c in 0..q {
                        x[i * q + c] += b[c];
                    }
                }
                x
            }
        }
    }

    /// Packs the latent block and each view's kernel and noise.
    fn pack(&self, block: &[f64], kernels: &[(Kernel, f64)]) -> Vec<f64> {
        let mut p = block.to_vec();
        for (view, (kernel, noise)) in self.views.iter().zip(kernels) {
            p.extend(kernel.log_params());
            p.push((noise - view.noise_floor).max(1e-300).ln());
        }
        p
    }

    /// Each view's parameter vector [X, log θ_v, t_v].
    fn view_params(&self, x: &[f64], p: &[f64]) -> Vec<Vec<f64>> {
        let mut offset = self.latent_len();
        (0..self.views.len())
            .map(|v| {
                let len = self.view_len(v);
                let mut pv = x.to_vec();
                pv.extend_from_slice(&p[offset..offset + len]);
                offset += len;
                pv
            })
            .collect()
    }
}

impl Maximand for SharedObjective<'_> {
    fn observations(&self) -> usize {
        self.views.iter().map(|v| v.observations()).sum()
    }

    fn evaluate_with(
        &self,
        p: &[f64],
        grad: Option<&mut [f64]>,
        latent_gradient: bool,
    ) -> Result<Evaluation, LatentError> {
        let (n, q) = (self.n, self.q);
        let nq = n * q;
        let x = self.latent(&p[..self.latent_len()]);
        let params = self.view_params(&x, p);
        let mut log_likelihood = 0.0;
        let Some(grad) = grad else {
            for (view, pv) in self.views.iter().zip(&params) {
                log_likelihood += view.evaluate_with(pv, None, false)?.log_likelihood;
            }
            return Ok(Evaluation {
                objective: log_likelihood,
                log_likelihood,
            });
        };
        let mut dx = vec![0.0; nq];
        let mut offset = self.latent_len();
        for (view, pv) in self.views.iter().zip(&params) {
            let mut gv = vec![0.0; pv.len()];
            log_likelihood += view
                .evaluate_with(pv, Some(&mut gv), latent_gradient)?
                .log_likelihood;
            dx.iter_mut().zip(&gv[..nq]).for_each(|(a, g)| *a += g);
            let len = pv.len() - nq;
            grad[offset..offset + len].copy_from_slice(&gv[nq..]);
            offset += len;
        }
        let block = &mut grad[..self.latent_len()];
        match &self.bc {
            None => block.copy_from_slice(&dx),
            Some(k) => {
                // dW = K_bcᵀ dX, db = Σ_n dx_n.
                block.iter_mut().for_each(|v| *v = 0.0);
                let (dw, db) = block.split_at_mut(nq);
                for i in 0..n {
                    for m in 0..n {
                        let kim = k[(i, m)];
                        for c in 0..q {
                            dw[m * q + c] += kim * dx[i * q + c];
                        }
                    }
                    for c in 0..q {
                        db[c] += dx[i * q + c];
                    }
                }
            }
        }
        Ok(Evaluation {
            objective: log_likelihood,
            log_likelihood,
        })
    }
}

/// The fitted back constraint: x = k_bc(y, inputs) W + b.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FittedConstraint {
    view: usize,
    lengthscale: f64,
    /// The constrained view's standardized training rows (N).
    inputs: Vec<Vec<f64>>,
    /// W, N rows of Q.
    weights: Vec<Vec<f64>>,
    /// b (Q).
    bias: Vec<f64>,
}

impl FittedConstraint {
    fn map(&self, y: &[f64]) -> Vec<f64> {
        let kernel = bc_kernel(self.lengthscale, y.len());
        let point = Mat::from_fn(1, y.len(), |_, j| y[j]);
        let k = kernel.cross(point.as_ref(), to_mat(&self.inputs, y.len()).as_ref());
        let mut x = self.bias.clone();
        for (m, w) in self.weights.iter().enumerate() {
            x.iter_mut().zip(w).for_each(|(a, b)| *a += k[(0, m)] * b);
        }
        x
    }
}

/// A fitted shared GPLVM (standardized units): one GPLVM per view over the same X.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct SharedLatent {
    /// Each view's width.
    widths: Vec<usize>,
    /// Each view's GPLVM (inputs X, the view's standardized values).
    views: Vec<GpLatent>,
    back_constraint: Option<FittedConstraint>,
}

/// The tag of a shared body in the stored state.
const TAG: &str = "shared";

/// The `shared-gplvm` kind.
pub(super) struct SharedFamily;

/// The options the API accepts (the settings without `kind` and `latent_dim`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Request {
    views: Vec<usize>,
    #[serde(default)]
    kernels: Vec<ViewKernel>,
    #[serde(default)]
    back_constraint: Option<BackConstraint>,
    #[serde(default)]
    max_iters: Option<usize>,
    #[serde(default)]
    warm_iters: Option<usize>,
}

impl Family for SharedFamily {
    fn has_encoder(&self) -> bool {
        true
    }

    fn needs_context(&self) -> bool {
        false
    }

    fn pairs_views(&self) -> bool {
        true
    }

    fn resolve(
        &self,
        _kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        _layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError> {
        let request: Request = from_value_strict(Value::Object(options.clone()))?;
        let mut settings = SharedSettings::new(latent_dim, request.views);
        settings.kernels = request.kernels;
        settings.back_constraint = request.back_constraint;
        settings.max_iters = request.max_iters.unwrap_or(settings.max_iters);
        settings.warm_iters = request.warm_iters.unwrap_or(settings.warm_iters);
        let settings = settings
            .validated()
            .map_err(|e| SettingError::new(e.field(), e.to_string()))?;
        Ok(ModelSettings::from(&settings).options)
    }

    fn check_weights(
        &self,
        settings: &ModelSettings,
        weights: &[Vec<f64>],
    ) -> Result<(), LatentError> {
        SharedSettings::parse(settings)?.check_width(weights.first().map_or(0, Vec::len))
    }

    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError> {
        let settings = SharedSettings::parse(settings)?;
        settings.check_width(shape.weight_dim)?;
        let (n, d, q) = (
            shape.demonstrations as f64,
            shape.weight_dim as f64,
            settings.latent_dim as f64,
        );
        let views = settings.views.len() as f64;
        // One objective and gradient: per view the N × N kernel, its factor and
        // inverse, K⁻¹Y and the gradients (as the GPLVM), plus the back
        // constraint's K_bc W and K_bcᵀ dX; L-BFGS takes about 1.5 per iteration.
        let per_evaluation =
            views * (4.0 / 3.0 * n.powi(3) + 6.0 * n * n * q) + 2.0 * n * n * d + 4.0 * n * n * q;
        let iterations = (settings.warm_iters + settings.max_iters) as f64;
        Ok(Cost {
            subject: format!(
                "a shared-gplvm fit of {n} demonstrations × {d} values in {views} views"
            ),
            field: "max_iters",
            working_numbers: (6.0 * views + 1.0) * n * n + 4.0 * n * (d + q * views),
            stored_numbers: n * (2.0 * d + (q + 1.0) * views + 2.0 * q) + 2.0 * d + 4.0 * views,
            flops: 1.5 * iterations * per_evaluation,
            step: StepKind::Fit,
            way_out: "use fewer max_iters or fewer demonstrations",
        })
    }

    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError> {
        let settings = SharedSettings::parse(settings)?;
        let (weights_scaler, y) = training.standardized_weights(true);
        settings.check_width(y[0].len())?;
        let (n, q) = (y.len(), settings.latent_dim);
        let ranges = view_ranges(&settings.views);
        let mats: Vec<Mat<f64>> = ranges
            .iter()
            .map(|r| Mat::from_fn(n, r.len(), |i, j| y[i][r.start + j]))
            .collect();
        let none = Mat::<f64>::zeros(n, 0);
        let x0 = initial_latent(
            to_mat(&y, y[0].len()).as_ref(),
            none.as_ref(),
            q,
            false,
            rng,
        )?;
        let bc = settings.back_constraint.map(|c| {
            let view = &mats[c.view];
            bc_kernel(c.lengthscale, view.ncols()).matrix(view.as_ref())
        });
        let block = match &bc {
            None => (0..n * q).map(|e| x0[(e / q, e % q)]).collect::<Vec<f64>>(),
            Some(k) => {
                let mut ridged = k.clone();
                for i in 0..n {
                    ridged[(i, i)] += INIT_RIDGE;
                }
                let (l, _) = jittered_cholesky(ridged.as_ref())?;
                let w = cholesky_solve(l.as_ref(), x0.as_ref())?;
                let mut block: Vec<f64> = (0..n * q).map(|e| w[(e / q, e % q)]).collect();
                block.extend(std::iter::repeat_n(0.0, q));
                block
            }
        };
        let objective = SharedObjective {
            views: mats
                .iter()
                .zip(&settings.kernels)
                .map(|(m, k)| Objective {
                    cov: build_kernel(q, 0, KernelStructure::Additive),
                    y: m.as_ref(),
                    fixed: none.as_ref(),
                    q,
                    noise_floor: k.noise_floor,
                    prior: false,
                })
                .collect(),
            bc,
            n,
            q,
        };
        let start: Vec<(Kernel, f64)> = settings
            .kernels
            .iter()
            .map(|k| {
                (
                    build_kernel(q, 0, KernelStructure::Additive),
                    INITIAL_NOISE.max(2.0 * k.noise_floor),
                )
            })
            .collect();
        let p0 = objective.pack(&block, &start);
        let mut watch = |step, objective| {
            progress(FitStep {
                step,
                objective,
                kl: None,
            })
        };
        let (p, log_likelihood, iterations, stopped_early) = run_schedule(
            &objective,
            vec![p0],
            settings.warm_iters,
            settings.max_iters,
            &mut watch,
        )?;
        let x = objective.latent(&p[..objective.latent_len()]);
        let latent: Vec<Vec<f64>> = x.chunks(q).map(<[f64]>::to_vec).collect();
        let mut views = Vec::with_capacity(mats.len());
        for (v, pv) in objective.view_params(&x, &p).iter().enumerate() {
            let (_, kernel, noise) = objective.views[v].unpack(pv)?;
            let outputs = y
                .iter()
                .map(|row| row[ranges[v].clone()].to_vec())
                .collect();
            views.push(GpLatent::from_parts(kernel, noise, latent.clone(), outputs));
        }
        let back_constraint = settings.back_constraint.map(|c| FittedConstraint {
            view: c.view,
            lengthscale: c.lengthscale,
            inputs: y
                .iter()
                .map(|row| row[ranges[c.view].clone()].to_vec())
                .collect(),
            weights: p[..n * q].chunks(q).map(<[f64]>::to_vec).collect(),
            bias: p[n * q..n * q + q].to_vec(),
        });
        Ok(KindFit {
            weights_scaler,
            latent,
            log_likelihood,
            iterations,
            stopped_early,
            body: Arc::new(SharedLatent {
                widths: settings.views,
                views,
                back_constraint,
            }),
        })
    }

    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error> {
        Ok(Arc::new(untagged::<SharedLatent>(TAG, body)?))
    }
}

impl SharedLatent {
    /// The latent point of standardized values `y` of view `view`.
    fn encode_view(&self, view: usize, y: &[f64]) -> Result<Vec<f64>, LatentError> {
        match &self.back_constraint {
            Some(c) if c.view == view => Ok(c.map(y)),
            _ => self.views[view].encode(y, &[]),
        }
    }

    /// The latent points, as every view holds them.
    fn latent(&self) -> Vec<Vec<f64>> {
        self.views[0].latent_points()
    }
}

impl FittedLatent for SharedLatent {
    fn decode(
        &self,
        latent: &[f64],
        _context: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        let mut mean = Vec::new();
        let mut variance = Vec::new();
        for view in &self.views {
            let (m, v) = view.decode(latent, &[])?;
            mean.extend(m);
            variance.extend(v);
        }
        Ok((mean, variance))
    }

    /// Encodes through the back-constrained view, or view 0 without a constraint.
    fn encode(&self, weights: &[f64], _context: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        let view = self.back_constraint.as_ref().map_or(0, |c| c.view);
        let range = view_ranges(&self.widths)[view].clone();
        Some(self.encode_view(view, &weights[range]))
    }

    fn encode_view(&self, view: usize, values: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(SharedLatent::encode_view(self, view, values))
    }

    fn view_widths(&self) -> Option<Vec<usize>> {
        Some(self.widths.clone())
    }

    fn transfer(
        &self,
        settings: &ModelSettings,
        view: usize,
        y: Vec<Vec<f64>>,
        max_iters: usize,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Option<Result<Transferred, LatentError>> {
        Some(self.transfer_view(settings, view, y, max_iters, progress))
    }

    /// The mean ARD relevance 1/ℓ² of each latent dimension over the views.
    fn relevance(&self) -> Vec<f64> {
        let q = self.views[0].latent_points()[0].len();
        let mut out = vec![0.0; q];
        for view in &self.views {
            for (o, l) in out.iter_mut().zip(view.latent_lengthscales()) {
                *o += 1.0 / (l * l * self.views.len() as f64);
            }
        }
        out
    }

    /// The mean of the views' noise variances.
    fn noise_variance(&self) -> f64 {
        self.views
            .iter()
            .map(FittedLatent::noise_variance)
            .sum::<f64>()
            / self.views.len() as f64
    }

    fn ard_relevance(&self) -> Option<Vec<f64>> {
        Some(self.relevance())
    }

    fn to_json(&self) -> Value {
        tagged(TAG, self)
    }
}

impl SharedLatent {
    /// A copy with view `view` replaced by standardized values `y` (N rows of
    /// any width) whose hyperparameters alone are fitted (at most `max_iters`),
    /// X and the other views fixed.
    fn transfer_view(
        &self,
        settings: &ModelSettings,
        view: usize,
        y: Vec<Vec<f64>>,
        max_iters: usize,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<Transferred, LatentError> {
        let mut shared = SharedSettings::parse(settings)?;
        if max_iters == 0 || max_iters > ITERS_LIMIT {
            return Err(LatentError::InvalidSetting {
                field: "max_iters",
                message: format!("must be in 1..={ITERS_LIMIT}, got {max_iters}"),
            });
        }
        if view >= self.views.len() {
            return Err(invalid_data(
                "view",
                format!("view {view} of {} views", self.views.len()),
            ));
        }
        if shared.back_constraint.is_some_and(|c| c.view == view) {
            return Err(invalid_data(
                "view",
                format!("view {view} carries the back constraint and cannot be replaced"),
            ));
        }
        let latent = self.latent();
        let (n, q) = (latent.len(), shared.latent_dim);
        if y.len() != n {
            return Err(invalid_data(
                "weights",
                format!("{} rows for a model of {n} points", y.len()),
            ));
        }
        let width = y[0].len();
        let x = to_mat(&latent, q);
        let ym = to_mat(&y, width);
        let none = Mat::<f64>::zeros(n, 0);
        let objective = Objective {
            cov: build_kernel(q, 0, KernelStructure::Additive),
            y: ym.as_ref(),
            fixed: none.as_ref(),
            q,
            noise_floor: shared.kernels[view].noise_floor,
            prior: false,
        };
        let noise = INITIAL_NOISE.max(2.0 * objective.noise_floor);
        let p0 = objective.pack(x.as_ref(), &objective.cov, noise);
        let mut watch = |step, objective| {
            progress(FitStep {
                step,
                objective,
                kl: None,
            })
        };
        let (p, new_ll, iterations, stopped_early) =
            maximize(&objective, p0, max_iters, true, &mut watch)?;
        let (_, kernel, noise) = objective.unpack(&p)?;
        let mut views = self.views.clone();
        views[view] = GpLatent::from_parts(kernel, noise, latent, y);
        // The kept views' terms at their fitted hyperparameters.
        let mut log_likelihood = new_ll;
        for (v, gp) in views.iter().enumerate().filter(|(v, _)| *v != view) {
            let outputs = to_mat(gp.outputs(), self.widths[v]);
            let term = Objective {
                cov: gp.kernel().clone(),
                y: outputs.as_ref(),
                fixed: none.as_ref(),
                q,
                noise_floor: shared.kernels[v].noise_floor,
                prior: false,
            };
            let p = term.pack(x.as_ref(), gp.kernel(), FittedLatent::noise_variance(gp));
            log_likelihood += term.evaluate(&p, None)?.log_likelihood;
        }
        let mut widths = self.widths.clone();
        widths[view] = width;
        shared.views = widths.clone();
        shared.max_iters = max_iters;
        let outputs = (0..n)
            .map(|i| views.iter().flat_map(|v| v.outputs()[i].clone()).collect())
            .collect();
        Ok(Transferred {
            settings: ModelSettings::from(&shared),
            body: Arc::new(SharedLatent {
                widths,
                views,
                back_constraint: self.back_constraint.clone(),
            }),
            outputs,
            log_likelihood,
            iterations,
            stopped_early,
        })
    }
}

impl From<&SharedSettings> for ModelSettings {
    fn from(settings: &SharedSettings) -> ModelSettings {
        ModelSettings::of_resolved(settings.kind, settings.latent_dim, settings)
    }
}

#[cfg(test)]
mod tests {
    use super::super::LatentModel;
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// N paired rows of two views driven by a 2-D phase: view 0 has 6 values,
    /// view 1 has 4; `other` gives a different second view of the same phases.
    fn paired(n: usize, seed: u64, other: bool) -> Vec<Vec<f64>> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                let t = i as f64 / n as f64 * std::f64::consts::TAU;
                let u = (3.0 * t).sin();
                let mut noise = || 0.02 * rng.sample::<f64, _>(StandardNormal);
                let mut row: Vec<f64> = vec![
                    t.cos() + noise(),
                    t.sin() + noise(),
                    0.5 * u + noise(),
                    (t + u).cos() + noise(),
                    0.3 * t.cos() * u + noise(),
                    (2.0 * t).sin() + noise(),
                ];
                let robot = if other {
                    [1.3 * t.cos() + 0.2, 0.8 * t.sin(), 0.6 * u, (t - 0.3).sin()]
                } else {
                    [0.9 * t.cos(), t.sin() + 0.1 * u, 0.4 * u, (t + 0.5).sin()]
                };
                row.extend(robot.iter().map(|v| v + noise()));
                row
            })
            .collect()
    }

    fn settings(bc: Option<BackConstraint>, max_iters: usize) -> SharedSettings {
        let mut s = SharedSettings::new(2, vec![6, 4]);
        s.back_constraint = bc;
        s.max_iters = max_iters;
        s
    }

    const BC_HUMAN: Option<BackConstraint> = Some(BackConstraint {
        view: 0,
        lengthscale: 2.0,
    });

    fn fit(s: &SharedSettings, data: &[Vec<f64>]) -> LatentModel {
        let contexts = vec![vec![]; data.len()];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        LatentModel::fit(
            ModelSettings::from(s),
            data,
            &contexts,
            &mut rng,
            &mut |_, _| true,
        )
        .unwrap()
    }

    /// max |analytic − central difference| / max(‖fd‖∞, 1e-3) of the objective's gradient.
    fn gradient_error(objective: &SharedObjective<'_>, p: &[f64]) -> f64 {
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
        let scale = numeric.iter().fold(1e-3_f64, |m, v| m.max(v.abs()));
        grad.iter()
            .zip(&numeric)
            .map(|(a, f)| (a - f).abs())
            .fold(0.0, f64::max)
            / scale
    }

    #[test]
    fn gradients_through_the_back_constraint_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let (n, q) = (12, 2);
        let data = paired(n, 1, false);
        let views: Vec<Mat<f64>> = view_ranges(&[6, 4])
            .into_iter()
            .map(|r| Mat::from_fn(n, r.len(), |i, j| data[i][r.start + j]))
            .collect();
        let none = Mat::<f64>::zeros(n, 0);
        for bc_view in [None, Some(0), Some(1)] {
            let objective = SharedObjective {
                views: views
                    .iter()
                    .map(|m| Objective {
                        cov: build_kernel(q, 0, KernelStructure::Additive),
                        y: m.as_ref(),
                        fixed: none.as_ref(),
                        q,
                        noise_floor: 1e-3,
                        prior: false,
                    })
                    .collect(),
                bc: bc_view
                    .map(|v: usize| bc_kernel(1.5, views[v].ncols()).matrix(views[v].as_ref())),
                n,
                q,
            };
            let len = objective.latent_len() + objective.view_len(0) + objective.view_len(1);
            let p: Vec<f64> = (0..len)
                .map(|_| 0.4 * rng.sample::<f64, _>(StandardNormal))
                .collect();
            let e = gradient_error(&objective, &p);
            assert!(
                e < 1e-5,
                "back constraint on {bc_view:?}: gradient error {e}"
            );
            // The warm phase's gradient has a zero latent block and the same rest.
            let mut full = vec![0.0; len];
            let mut warm = vec![0.0; len];
            objective.evaluate_with(&p, Some(&mut full), true).unwrap();
            objective.evaluate_with(&p, Some(&mut warm), false).unwrap();
            let l = objective.latent_len();
            assert!(warm[..l].iter().all(|v| *v == 0.0));
            assert_eq!(warm[l..], full[l..]);
        }
    }

    #[test]
    fn the_objective_is_the_sum_of_the_views_gplvm_likelihoods() {
        let data = paired(30, 2, false);
        let m = fit(&settings(None, 60), &data);
        let body: SharedLatent = serde_json::from_value(m.body.to_json()[TAG].clone()).unwrap();
        let x = to_mat(&m.latent, 2);
        let none = Mat::<f64>::zeros(30, 0);
        let total: f64 = body
            .views
            .iter()
            .map(|gp| {
                let y = to_mat(gp.outputs(), gp.outputs()[0].len());
                let o = Objective {
                    cov: gp.kernel().clone(),
                    y: y.as_ref(),
                    fixed: none.as_ref(),
                    q: 2,
                    noise_floor: 1e-3,
                    prior: false,
                };
                let p = o.pack(x.as_ref(), gp.kernel(), FittedLatent::noise_variance(gp));
                o.evaluate(&p, None).unwrap().log_likelihood
            })
            .sum();
        assert!((total - m.log_likelihood()).abs() < 1e-6 * total.abs());
    }

    #[test]
    fn back_constrained_latent_points_are_the_kernel_map_of_the_view() {
        let data = paired(30, 2, false);
        let m = fit(&settings(BC_HUMAN, 80), &data);
        for (row, x) in data.iter().zip(m.latent_points()).step_by(7) {
            let mapped = m.map_view(0, 1, &row[..6]).unwrap();
            for (a, b) in mapped.latent.iter().zip(x) {
                assert!((a - b).abs() < 1e-8, "{a} vs {b}");
            }
            // The training robot values are predicted closely, with a variance.
            for (p, r) in mapped.mean.iter().zip(&row[6..]) {
                assert!((p - r).abs() < 0.15, "{p} vs {r}");
            }
            assert!(mapped.variance.iter().all(|v| v.is_finite() && *v >= 0.0));
        }
    }

    #[test]
    fn unconstrained_maps_go_through_the_predictive_density() {
        let data = paired(30, 2, false);
        let m = fit(&settings(None, 150), &data);
        let mapped = m.map_view(0, 1, &data[4][..6]).unwrap();
        for (p, r) in mapped.mean.iter().zip(&data[4][6..]) {
            assert!((p - r).abs() < 0.2, "{p} vs {r}");
        }
        let field = |e: LatentError| e.field();
        assert_eq!(field(m.map_view(0, 2, &data[4][..6]).unwrap_err()), "to");
        assert_eq!(
            field(m.map_view(0, 1, &data[4][..5]).unwrap_err()),
            "values"
        );
    }

    #[test]
    fn fits_are_deterministic_and_survive_serde() {
        let data = paired(25, 4, false);
        let a = fit(&settings(BC_HUMAN, 40), &data);
        let b = fit(&settings(BC_HUMAN, 40), &data);
        assert_eq!(a.latent_points(), b.latent_points());
        assert_eq!(a.log_likelihood(), b.log_likelihood());
        let restored: LatentModel =
            serde_json::from_str(&serde_json::to_string(&a).unwrap()).unwrap();
        let x = &a.latent_points()[3];
        assert_eq!(a.decode(x, &[]).unwrap(), restored.decode(x, &[]).unwrap());
        assert_eq!(
            a.map_view(0, 1, &data[3][..6]).unwrap(),
            restored.map_view(0, 1, &data[3][..6]).unwrap()
        );
    }

    #[test]
    fn transfer_fits_only_the_new_view() {
        let data = paired(30, 6, false);
        let base = fit(&settings(BC_HUMAN, 120), &data);
        let other = paired(30, 6, true);
        let robot: Vec<Vec<f64>> = other.iter().map(|r| r[6..].to_vec()).collect();
        let mut steps = 0;
        let t = base
            .transfer(1, &robot, 120, &mut |s| {
                steps = s.step;
                true
            })
            .unwrap();
        assert_eq!(t.latent_points(), base.latent_points());
        assert_eq!(t.iterations(), steps);
        assert!(t.iterations() > 0 && t.iterations() < base.iterations());
        // The human view is untouched: the map to the latent space is the same.
        let h = &data[5][..6];
        assert_eq!(
            t.map_view(0, 1, h).unwrap().latent,
            base.map_view(0, 1, h).unwrap().latent
        );
        // The new robot is predicted from the human pose.
        for (p, r) in t.map_view(0, 1, h).unwrap().mean.iter().zip(&robot[5]) {
            assert!((p - r).abs() < 0.2, "{p} vs {r}");
        }
        // A fully trained model on the new pair reaches at least the transfer's likelihood.
        let full = fit(&settings(BC_HUMAN, 120), &other);
        assert!(full.log_likelihood() >= t.log_likelihood() - 1e-6);
        // Bad transfers name their field; the back-constrained view stays.
        let field = |e: LatentError| e.field();
        assert_eq!(
            field(base.transfer(0, &robot, 120, &mut |_| true).unwrap_err()),
            "view"
        );
        assert_eq!(
            field(
                base.transfer(1, &robot[1..], 120, &mut |_| true)
                    .unwrap_err()
            ),
            "weights"
        );
        assert_eq!(
            field(base.transfer(2, &robot, 120, &mut |_| true).unwrap_err()),
            "view"
        );
    }

    #[test]
    fn progress_reports_and_stops() {
        let data = paired(20, 7, false);
        let contexts = vec![vec![]; 20];
        let mut seen = 0;
        let m = LatentModel::fit(
            ModelSettings::from(&settings(BC_HUMAN, 200)),
            &data,
            &contexts,
            &mut ChaCha8Rng::seed_from_u64(1),
            &mut |step, ll| {
                assert!(ll.is_finite());
                seen = step;
                step < 5
            },
        )
        .unwrap();
        assert!(m.stopped_early());
        assert_eq!(seen, 5);
    }

    #[test]
    fn settings_are_validated_by_field() {
        let resolve = |options: Value| {
            LatentKind::SharedGplvm
                .settings(2, options.as_object().unwrap(), &WeightLayout::Other("raw"))
                .map_err(|e| e.field)
        };
        let ok = resolve(serde_json::json!({"views": [6, 4],
            "back_constraint": {"view": 0, "lengthscale": 2.0}}))
        .unwrap();
        assert_eq!(ok.options["kernels"].as_array().unwrap().len(), 2);
        for (options, field) in [
            (serde_json::json!({}), "views"),
            (serde_json::json!({"views": [6]}), "views"),
            (serde_json::json!({"views": [6, 0]}), "views"),
            (
                serde_json::json!({"views": [6, 4], "kernels": [{}]}),
                "kernels",
            ),
            (
                serde_json::json!({"views": [6, 4], "kernels": [{"noise_floor": 0}, {}]}),
                "kernels",
            ),
            (
                serde_json::json!({"views": [6, 4], "back_constraint": {"view": 2, "lengthscale": 1}}),
                "back_constraint",
            ),
            (
                serde_json::json!({"views": [6, 4], "back_constraint": {"view": 0, "lengthscale": -1}}),
                "back_constraint",
            ),
            (
                serde_json::json!({"views": [6, 4], "max_iters": 0}),
                "max_iters",
            ),
            (serde_json::json!({"views": [6, 4], "bogus": 1}), "bogus"),
        ] {
            assert_eq!(
                resolve(options.clone()),
                Err(field.to_string()),
                "{options}"
            );
        }
        // The views must cover the weights.
        let data = paired(10, 1, false);
        let wrong = ModelSettings::from(&SharedSettings::new(2, vec![6, 3]));
        assert_eq!(wrong.check_weights(&data).unwrap_err().field(), "views");
        let shape = FitShape {
            demonstrations: 10,
            weight_dim: 10,
            context_dim: 0,
            trajectory: None,
        };
        assert_eq!(
            SharedFamily.cost(&wrong, shape).unwrap_err().field(),
            "views"
        );
        assert!(
            SharedFamily
                .cost(&ModelSettings::from(&settings(BC_HUMAN, 10)), shape)
                .unwrap()
                .flops
                > 0.0
        );
    }
}
