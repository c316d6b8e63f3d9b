//! Exact GP regression on standardized targets: Cholesky of K (+ jitter), α = K⁻¹ỹ,
//! posterior mean and variance in the original units with their input gradients,
//! batched prediction, the log marginal likelihood and its gradient, one-row
//! updates of the factor and kriging-believer fantasies.
//!
//! Conditioning: a GP may carry a relative nugget ρ, factoring K + ρ·k₀·I with
//! k₀ the noise-free prior variance. A fit with the noise at its floor and a
//! large signal variance has cond(K) ≈ N·k₀ / noise, past what a Cholesky
//! survives; the nugget caps it at about N / ρ, so the factorization succeeds
//! the first time instead of retrying with ever larger jitter. The fit
//! maximizes the likelihood of the same conditioned matrix (its gradient
//! includes the nugget's), so fit and asks see one model.

use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{MatMut, MatRef, Par};
use thiserror::Error;

use super::dense::{self, Rows};
use super::kernel::{Kernel, KernelError};
use crate::linalg::{self, LinalgError};

/// Targets whose std is at most this, relative to 1 + |mean|, are constant: they
/// get scale 1 (scikit-learn's `normalize_y` does the same for a zero std).
const STD_FLOOR: f64 = 1e-12;
/// A pushed row whose squared pivot is at most this fraction of its diagonal
/// entry triggers a full (jittered) refactorization instead.
const PIVOT_FLOOR: f64 = 1e-12;
/// From this many training points on, [`GaussianProcess::best_rows`] screens the
/// query points by a variance bound instead of solving for all of them.
const SCREEN_FROM: usize = 400;
/// Training points the screening bound conditions on.
const SCREEN_SUBSET: usize = 128;
/// Rows of headroom a factor is stored with beyond its size, as a fraction of
/// it (at least [`MIN_HEADROOM`]), so pushes append in place.
const HEADROOM: usize = 4;
/// Fewest rows of headroom.
const MIN_HEADROOM: usize = 16;

/// Errors of the Gaussian-process code.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GpError {
    /// The kernel does not fit the inputs.
    #[error("kernel: {0}")]
    Kernel(#[from] KernelError),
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
    /// No training points.
    #[error("a GP needs at least one training point")]
    Empty,
    /// An argument contains NaN or an infinity.
    #[error("{0} contains a non-finite value")]
    NonFinite(&'static str),
    /// A fit setting cannot be used.
    #[error("{field}: {message}")]
    Setting {
        /// The offending field.
        field: &'static str,
        /// What is wrong with it.
        message: &'static str,
    },
    /// The covariance could not be factored.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
}

/// The affine map between original and standardized targets: ỹ = (y − mean) / scale.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Standardization {
    /// Mean of the targets.
    pub mean: f64,
    /// Their population standard deviation (1 for constant targets).
    pub scale: f64,
}

impl Standardization {
    /// Mean and population std of `y` (as numpy's `std`, i.e. scikit-learn's
    /// `normalize_y`); a std ≤ 1e-12·(1 + |mean|) becomes 1.
    pub fn of(y: &[f64]) -> Standardization {
        let n = y.len().max(1) as f64;
        let mean = y.iter().sum::<f64>() / n;
        let std = (y.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n).sqrt();
        let scale = if std > STD_FLOOR * (1.0 + mean.abs()) {
            std
        } else {
            1.0
        };
        Standardization { mean, scale }
    }
}

/// Posterior of the latent function at one point, in original units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Prediction {
    /// Posterior mean.
    pub mean: f64,
    /// Posterior variance of the latent function (without white noise; add
    /// [`GaussianProcess::noise_variance`] for a new observation's variance).
    pub variance: f64,
}

/// A [`Prediction`] with its gradients in the query point.
#[derive(Debug, Clone, PartialEq)]
pub struct PredictionGrad {
    /// Posterior mean.
    pub mean: f64,
    /// Posterior latent variance (clamped at 0).
    pub variance: f64,
    /// dmean/dx (one entry per input column).
    pub mean_grad: Vec<f64>,
    /// dvariance/dx (zero where the variance is clamped).
    pub variance_grad: Vec<f64>,
}

/// A query point ranked by [`GaussianProcess::best_rows`]: (index, score,
/// posterior mean, latent variance).
pub(crate) type Ranked = (usize, f64, f64, f64);

/// An exact GP regressor: kernel, training data, the Cholesky factor of the
/// training covariance and α = K⁻¹ỹ on the standardized targets.
#[derive(Debug, Clone)]
pub struct GaussianProcess {
    pub(super) kernel: Kernel,
    /// Training inputs, row-major n × d.
    pub(super) x: Vec<f64>,
    pub(super) d: usize,
    /// Training targets in original units.
    pub(super) y: Vec<f64>,
    pub(super) standardization: Standardization,
    /// Lower Cholesky factor of K(X, X) + jitter·I, column-major n × n with
    /// column stride `stride` ≥ n (rows n.. are zero: room to push into).
    chol: Vec<f64>,
    stride: usize,
    /// The relative nugget ρ (see the module doc).
    nugget: f64,
    /// ρ·k₀ plus any jitter a failed factorization needed.
    jitter: f64,
    alpha: Vec<f64>,
}

impl GaussianProcess {
    /// A GP on inputs `x` (n×d) and targets `y` (n), standardized by their own mean
    /// and std.
    pub fn new(kernel: Kernel, x: MatRef<'_, f64>, y: &[f64]) -> Result<Self, GpError> {
        Self::with_standardization(kernel, x, y, Standardization::of(y))
    }

    /// A GP whose targets are standardized by the given map (e.g. that of another
    /// GP, to reproduce the state [`GaussianProcess::push`] leads to).
    pub fn with_standardization(
        kernel: Kernel,
        x: MatRef<'_, f64>,
        y: &[f64],
        standardization: Standardization,
    ) -> Result<Self, GpError> {
        Self::conditioned(kernel, x, y, standardization, 0.0)
    }

    /// [`GaussianProcess::with_standardization`] factoring K + ρ·k₀·I, ρ =
    /// `nugget` (finite, ≥ 0; see the module doc). Pushes, fantasies and fits
    /// keep the nugget.
    pub fn conditioned(
        kernel: Kernel,
        x: MatRef<'_, f64>,
        y: &[f64],
        standardization: Standardization,
        nugget: f64,
    ) -> Result<Self, GpError> {
        if !(nugget.is_finite() && nugget >= 0.0) {
            return Err(GpError::Setting {
                field: "nugget",
                message: "must be finite and >= 0",
            });
        }
        if x.nrows() == 0 {
            return Err(GpError::Empty);
        }
        if y.len() != x.nrows() {
            return Err(GpError::Shape {
                what: "targets",
                expected: x.nrows(),
                found: y.len(),
            });
        }
        if !x.is_all_finite() {
            return Err(GpError::NonFinite("inputs"));
        }
        if y.iter().any(|v| !v.is_finite()) {
            return Err(GpError::NonFinite("targets"));
        }
        kernel.validate(x.ncols())?;
        let mut gp = GaussianProcess {
            kernel,
            x: dense::row_major(x),
            d: x.ncols(),
            y: y.to_vec(),
            standardization,
            chol: Vec::new(),
            stride: 0,
            nugget,
            jitter: 0.0,
            alpha: Vec::new(),
        };
        gp.refactor()?;
        Ok(gp)
    }

    pub(super) fn rows(&self) -> Rows<'_> {
        Rows {
            data: &self.x,
            n: self.y.len(),
            d: self.d,
        }
    }

    /// Factors K(X, X) + ρ·k₀·I with [`linalg::jittered_cholesky`] (which adds
    /// jitter only if that fails) and solves for α.
    pub(super) fn refactor(&mut self) -> Result<(), GpError> {
        let n = self.n_points();
        let mut k = self.kernel.matrix_raw(self.rows());
        let nugget = conditioning(&self.kernel, self.nugget);
        (0..n).for_each(|i| k[i + i * n] += nugget);
        let (chol, jitter) = linalg::jittered_cholesky(MatRef::from_column_major_slice(&k, n, n))?;
        self.stride = n + (n / HEADROOM).max(MIN_HEADROOM);
        self.chol = vec![0.0; self.stride * self.stride];
        for j in 0..n {
            let col = &mut self.chol[j * self.stride + j..j * self.stride + n];
            col.iter_mut()
                .zip(chol.col(j).iter().skip(j))
                .for_each(|(o, v)| *o = *v);
        }
        self.jitter = nugget + jitter;
        self.solve_alpha();
        Ok(())
    }

    fn solve_alpha(&mut self) {
        let mut alpha = self.standardized_targets();
        self.solve(&mut alpha);
        self.alpha = alpha;
    }

    /// b ← (K + jitter·I)⁻¹ b.
    fn solve(&self, b: &mut [f64]) {
        linalg::forward_solve_strided(&self.chol, self.stride, b);
        linalg::backward_solve_strided(&self.chol, self.stride, b);
    }

    /// b ← L⁻¹ b.
    fn forward(&self, b: &mut [f64]) {
        linalg::forward_solve_strided(&self.chol, self.stride, b);
    }

    /// The standardized targets ỹ = (y − mean) / scale.
    pub fn standardized_targets(&self) -> Vec<f64> {
        let s = self.standardization;
        self.y.iter().map(|v| (v - s.mean) / s.scale).collect()
    }

    /// The kernel.
    pub fn kernel(&self) -> &Kernel {
        &self.kernel
    }

    /// Training inputs (n × d).
    pub fn inputs(&self) -> MatRef<'_, f64> {
        MatRef::from_row_major_slice(&self.x, self.n_points(), self.d)
    }

    /// Training targets in original units.
    pub fn targets(&self) -> &[f64] {
        &self.y
    }

    /// The target standardization in force.
    pub fn standardization(&self) -> Standardization {
        self.standardization
    }

    /// Number of training points.
    pub fn n_points(&self) -> usize {
        self.y.len()
    }

    /// Input dimension d.
    pub fn dim(&self) -> usize {
        self.d
    }

    /// Lower Cholesky factor of K(X, X) + jitter·I.
    pub fn cholesky(&self) -> MatRef<'_, f64> {
        let n = self.n_points();
        MatRef::from_column_major_slice_with_stride(
            &self.chol[..self.stride * n],
            n,
            n,
            self.stride,
        )
    }

    /// What the factorization added to the diagonal: the nugget's ρ·k₀ plus the
    /// jitter a failed factorization needed (0 for neither).
    pub fn jitter(&self) -> f64 {
        self.jitter
    }

    /// The relative nugget ρ.
    pub fn nugget(&self) -> f64 {
        self.nugget
    }

    /// α = (K + jitter·I)⁻¹ ỹ.
    pub fn alpha(&self) -> &[f64] {
        &self.alpha
    }

    /// Variance of the white-noise terms in original units (what a new noisy
    /// observation adds to [`Prediction::variance`]).
    pub fn noise_variance(&self) -> f64 {
        let k = &self.kernel;
        self.standardization.scale.powi(2) * (k.prior_variance(true) - k.prior_variance(false))
    }

    fn check_point(&self, x: &[f64]) {
        assert_eq!(x.len(), self.dim(), "query point has the wrong dimension");
    }

    /// Posterior at one point.
    ///
    /// # Panics
    /// If `x.len()` is not [`GaussianProcess::dim`].
    pub fn predict(&self, x: &[f64]) -> Prediction {
        self.check_point(x);
        let s = self.standardization;
        let mut v = self.kernel.cross_raw(
            self.rows(),
            Rows {
                data: x,
                n: 1,
                d: self.d,
            },
        );
        let mean = s.mean + s.scale * linalg::dot(&v, &self.alpha);
        self.forward(&mut v);
        let latent = self.kernel.prior_variance(false) - linalg::dot(&v, &v);
        Prediction {
            mean,
            variance: s.scale * s.scale * latent.max(0.0),
        }
    }

    /// Posterior at the row-major points `xs`, with one triangular solve for all
    /// of them: (means, latent variances).
    pub(crate) fn predict_rows(&self, xs: Rows<'_>) -> (Vec<f64>, Vec<f64>) {
        let (n, m) = (self.n_points(), xs.n);
        let s = self.standardization;
        // N × m, column j = k(X, x_j).
        let v = self.kernel.cross_raw(self.rows(), xs);
        let means = (0..m)
            .map(|j| s.mean + s.scale * linalg::dot(&v[j * n..(j + 1) * n], &self.alpha))
            .collect();
        (means, self.solved_variances(v, m))
    }

    /// The `keep` row-major points of `xs` with the highest `score(mean, latent
    /// variance)`, best first, as (index, score, mean, variance), exact. `score`
    /// must not decrease with the variance (UCB, the mean). Ties keep the order of
    /// `xs`.
    ///
    /// Up to [`SCREEN_FROM`] training points every point is solved for at once
    /// (N²·m/2). Beyond, the posterior variance given the [`SCREEN_SUBSET`]
    /// training points most correlated with the queries bounds the exact one from
    /// above (conditioning on fewer points never shrinks a variance), so
    /// `score(mean, bound)` bounds each score: the `keep` points with the best
    /// bounds are solved for, then, in one blocked solve, every other point whose
    /// bound reaches the `keep`-th best exact score among them (up to rounding,
    /// the same answer as solving for all; never more work than that).
    ///
    /// Also returns the screening GP (see [`GaussianProcess::nearest_subset`]),
    /// when there was one.
    pub(crate) fn best_rows(
        &self,
        xs: Rows<'_>,
        keep: usize,
        score: impl Fn(f64, f64) -> f64,
    ) -> (Vec<Ranked>, Option<GaussianProcess>) {
        let by_score = |a: &Ranked, b: &Ranked| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0));
        let (n, m) = (self.n_points(), xs.n);
        let keep = keep.clamp(1, m.max(1));
        let solve_all = || {
            let (means, variances) = self.predict_rows(xs);
            let mut all: Vec<_> = (0..m)
                .map(|j| (j, score(means[j], variances[j]), means[j], variances[j]))
                .collect();
            all.sort_by(by_score);
            all.truncate(keep);
            all
        };
        if n < SCREEN_FROM {
            return (solve_all(), None);
        }
        let s = self.standardization;
        let cross = self.kernel.cross_raw(self.rows(), xs);
        let Some(local) = self.nearest_subset(&cross, m) else {
            return (solve_all(), None);
        };
        let means: Vec<f64> = (0..m)
            .map(|j| s.mean + s.scale * linalg::dot(&cross[j * n..(j + 1) * n], &self.alpha))
            .collect();
        let (_, bounds) = local.predict_rows(xs);
        let bound_scores: Vec<f64> = (0..m).map(|j| score(means[j], bounds[j])).collect();
        let mut order: Vec<usize> = (0..m).collect();
        order.sort_by(|&a, &b| bound_scores[b].total_cmp(&bound_scores[a]).then(a.cmp(&b)));
        // Exact scores of the columns `which` of `cross`, in one blocked solve.
        let exact = |which: &[usize]| {
            let mut v = Vec::with_capacity(n * which.len());
            which
                .iter()
                .for_each(|&j| v.extend_from_slice(&cross[j * n..(j + 1) * n]));
            let variances = self.solved_variances(v, which.len());
            which
                .iter()
                .zip(variances)
                .map(|(&j, variance)| (j, score(means[j], variance), means[j], variance))
                .collect::<Vec<_>>()
        };
        // The `keep` best bounds first; then every point whose bound reaches the
        // `keep`-th best exact score among them.
        let mut best = exact(&order[..keep]);
        best.sort_by(by_score);
        let threshold = best[keep - 1].1;
        let rest: Vec<usize> = order[keep..]
            .iter()
            .copied()
            .take_while(|&j| bound_scores[j] >= threshold)
            .collect();
        best.extend(exact(&rest));
        best.sort_by(by_score);
        best.truncate(keep);
        (best, Some(local))
    }

    /// Latent variances from `v` = K(X, queries) (N × m, column-major),
    /// solved in place by one blocked triangular solve.
    fn solved_variances(&self, mut v: Vec<f64>, m: usize) -> Vec<f64> {
        let n = self.n_points();
        solve_lower_triangular_in_place(
            self.cholesky(),
            MatMut::from_column_major_slice_mut(&mut v, n, m),
            Par::Seq,
        );
        let s2 = self.standardization.scale.powi(2);
        let prior = self.kernel.prior_variance(false);
        (0..m)
            .map(|j| {
                let col = &v[j * n..(j + 1) * n];
                s2 * (prior - linalg::dot(col, col)).max(0.0)
            })
            .collect()
    }

    /// A GP on the [`SCREEN_SUBSET`] training points with the largest prior
    /// covariance to any of m query points, `cross` = K(X, queries) (N × m,
    /// column-major); same kernel, nugget and standardization. Its posterior
    /// variance bounds this GP's from above, closely near the queries. `None` if
    /// it cannot be factored with this GP's diagonal.
    fn nearest_subset(&self, cross: &[f64], m: usize) -> Option<GaussianProcess> {
        let n = self.n_points();
        // Column by column (contiguous) rather than row by row (stride N).
        let mut reach = vec![f64::NEG_INFINITY; n];
        for column in cross.chunks_exact(n).take(m) {
            reach
                .iter_mut()
                .zip(column)
                .for_each(|(r, v)| *r = r.max(*v));
        }
        let mut subset: Vec<usize> = (0..n).collect();
        subset.sort_by(|&a, &b| reach[b].total_cmp(&reach[a]).then(a.cmp(&b)));
        subset.truncate(SCREEN_SUBSET.min(n));
        let points: Vec<f64> = subset
            .iter()
            .flat_map(|&i| self.rows().row(i).to_vec())
            .collect();
        let mut local = GaussianProcess {
            kernel: self.kernel.clone(),
            x: points,
            d: self.d,
            y: subset.iter().map(|&i| self.y[i]).collect(),
            standardization: self.standardization,
            chol: Vec::new(),
            stride: 0,
            nugget: self.nugget,
            jitter: 0.0,
            alpha: Vec::new(),
        };
        local.refactor().ok()?;
        // The bound needs the same diagonal as this GP's.
        (local.jitter == self.jitter).then_some(local)
    }

    /// The posterior mean at one point and its gradient in the point, in O(N·d).
    ///
    /// # Panics
    /// If `x.len()` is not [`GaussianProcess::dim`].
    pub fn mean_with_grad(&self, x: &[f64]) -> (f64, Vec<f64>) {
        self.check_point(x);
        let s = self.standardization;
        let (k, jac) = self.kernel.cross_point_grad_raw(x, self.rows());
        let d = x.len();
        let mut grad = vec![0.0; d];
        for (i, a) in self.alpha.iter().enumerate() {
            for (o, j) in grad.iter_mut().zip(&jac[i * d..(i + 1) * d]) {
                *o += j * a;
            }
        }
        (
            s.mean + s.scale * linalg::dot(&k, &self.alpha),
            grad.into_iter().map(|g| s.scale * g).collect(),
        )
    }

    /// Posterior at one point with its gradients in the point.
    ///
    /// # Panics
    /// If `x.len()` is not [`GaussianProcess::dim`].
    pub fn predict_with_grad(&self, x: &[f64]) -> PredictionGrad {
        self.check_point(x);
        let s = self.standardization;
        let (k, jac) = self.kernel.cross_point_grad_raw(x, self.rows());
        let d = x.len();
        let mean = s.mean + s.scale * linalg::dot(&k, &self.alpha);
        // Jacobian-transpose products: Σ_i jac[i, c] · w_i.
        let jt = |w: &[f64]| -> Vec<f64> {
            let mut out = vec![0.0; d];
            for (i, wi) in w.iter().enumerate() {
                for (o, j) in out.iter_mut().zip(&jac[i * d..(i + 1) * d]) {
                    *o += j * wi;
                }
            }
            out
        };
        let mean_grad = jt(&self.alpha).into_iter().map(|g| s.scale * g).collect();
        let mut w = k;
        self.forward(&mut w);
        let latent = self.kernel.prior_variance(false) - linalg::dot(&w, &w);
        let s2 = s.scale * s.scale;
        let variance_grad = if latent > 0.0 {
            // w ← K⁻¹k; dvar/dx = −2 Jᵀ K⁻¹ k (k(x, x) is constant).
            linalg::backward_solve_strided(&self.chol, self.stride, &mut w);
            jt(&w).into_iter().map(|g| -2.0 * s2 * g).collect()
        } else {
            vec![0.0; d]
        };
        PredictionGrad {
            mean,
            variance: s2 * latent.max(0.0),
            mean_grad,
            variance_grad,
        }
    }

    /// Log marginal likelihood of the standardized targets at the current
    /// hyperparameters: −½ ỹᵀα − ½ ln|K| − (n/2) ln 2π (scikit-learn's
    /// `log_marginal_likelihood_value_` with `normalize_y=True`).
    pub fn log_marginal_likelihood(&self) -> f64 {
        lml_value(&self.standardized_targets(), &self.alpha, self.cholesky())
    }

    /// Adds the observation (`x`, `y`) keeping the standardization and the
    /// hyperparameters: the factor gains one row in O(n²) (solve Lℓ = k(X, x),
    /// pivot √(k(x, x) + jitter − ℓᵀℓ)) and α is re-solved. A pivot that is not
    /// clearly positive (a duplicate point without noise) falls back to a full
    /// jittered refactorization.
    pub fn push(&mut self, x: &[f64], y: f64) -> Result<(), GpError> {
        if x.len() != self.dim() {
            return Err(GpError::Shape {
                what: "pushed point",
                expected: self.dim(),
                found: x.len(),
            });
        }
        if x.iter().any(|v| !v.is_finite()) || !y.is_finite() {
            return Err(GpError::NonFinite("pushed observation"));
        }
        let n = self.n_points();
        let mut l = self.kernel.cross_raw(
            self.rows(),
            Rows {
                data: x,
                n: 1,
                d: self.d,
            },
        );
        self.forward(&mut l);
        let diag = self.kernel.prior_variance(true) + self.jitter;
        let pivot2 = diag - linalg::dot(&l, &l);
        self.x.extend_from_slice(x);
        self.y.push(y);
        if pivot2 > PIVOT_FLOOR * diag {
            if n + 1 > self.stride {
                self.grow(n);
            }
            let stride = self.stride;
            for (j, lj) in l.iter().enumerate() {
                self.chol[j * stride + n] = *lj;
            }
            self.chol[n * stride + n] = pivot2.sqrt();
            self.solve_alpha();
            Ok(())
        } else {
            self.refactor()
        }
    }

    /// Moves the n × n factor into a buffer with room for about twice the rows.
    fn grow(&mut self, n: usize) {
        let stride = 2 * n + MIN_HEADROOM;
        let mut chol = vec![0.0; stride * stride];
        for j in 0..n {
            chol[j * stride..j * stride + n]
                .copy_from_slice(&self.chol[j * self.stride..j * self.stride + n]);
        }
        self.chol = chol;
        self.stride = stride;
    }

    /// A copy with every row of `points` (p × d) added as an observation whose
    /// target is the posterior mean there (kriging believer), via
    /// [`GaussianProcess::push`]. The posterior mean is unchanged everywhere;
    /// the variance shrinks around the pending points.
    pub fn with_fantasies(&self, points: MatRef<'_, f64>) -> Result<GaussianProcess, GpError> {
        if points.ncols() != self.dim() {
            return Err(GpError::Shape {
                what: "fantasy points' columns",
                expected: self.dim(),
                found: points.ncols(),
            });
        }
        let rows = dense::row_major(points);
        let mut gp = self.clone();
        for x in rows.chunks(self.d.max(1)).take(points.nrows()) {
            if x.iter().any(|v| !v.is_finite()) {
                return Err(GpError::NonFinite("fantasy point"));
            }
            let mean = gp.predict(x).mean;
            gp.push(x, mean)?;
        }
        Ok(gp)
    }
}

/// The diagonal the relative nugget `nugget` adds for `kernel`: ρ·k₀.
pub(super) fn conditioning(kernel: &Kernel, nugget: f64) -> f64 {
    nugget * kernel.prior_variance(false)
}

/// −½ ỹᵀα − ½ ln|K| − (n/2) ln 2π.
pub(super) fn lml_value(yt: &[f64], alpha: &[f64], chol: MatRef<'_, f64>) -> f64 {
    -0.5 * linalg::dot(yt, alpha)
        - 0.5 * linalg::log_det_from_cholesky(chol)
        - 0.5 * yt.len() as f64 * (2.0 * std::f64::consts::PI).ln()
}

/// dLML/dK = ½(ααᵀ − K⁻¹) (column-major n×n) from the Cholesky factor of K and
/// α = K⁻¹ỹ.
pub(super) fn lml_dk(chol: MatRef<'_, f64>, alpha: &[f64]) -> Vec<f64> {
    let n = alpha.len();
    let mut g = dense::inverse_from_cholesky(chol);
    for j in 0..n {
        for i in 0..n {
            g[i + j * n] = 0.5 * (alpha[i] * alpha[j] - g[i + j * n]);
        }
    }
    g
}

/// Queries only the tests use: batched prediction on a `faer` matrix and the
/// LML gradient (the fits read it through their own objective).
#[cfg(test)]
impl GaussianProcess {
    /// Posterior at the rows of `xs` (m × d), with one triangular solve for all
    /// m right-hand sides: (means, latent variances).
    ///
    /// # Panics
    /// If `xs` does not have [`GaussianProcess::dim`] columns.
    pub fn predict_batch(&self, xs: MatRef<'_, f64>) -> (Vec<f64>, Vec<f64>) {
        assert_eq!(
            xs.ncols(),
            self.dim(),
            "query points have the wrong dimension"
        );
        let query = dense::row_major(xs);
        let m = xs.nrows();
        self.predict_rows(Rows {
            data: &query,
            n: m,
            d: self.d,
        })
    }

    /// dLML/d(log θ) = ½ tr((ααᵀ − K⁻¹) dK/d log θ), order of [`Kernel::log_params`].
    pub fn log_marginal_likelihood_gradient(&self) -> Vec<f64> {
        let g = lml_dk(self.cholesky(), &self.alpha);
        let mut dtheta = Vec::with_capacity(self.kernel.n_params());
        self.kernel
            .backprop_raw(self.rows(), &g, 1.0, &mut dtheta, None, None);
        dtheta
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::gp::kernel::{Ard, Kernel};
    use faer::Mat;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// n points in [−1, 1]^d and a smooth noisy target.
    pub(crate) fn data(n: usize, d: usize, seed: u64) -> (Mat<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = Mat::from_fn(n, d, |_, _| rng.random_range(-1.0..1.0));
        let y = (0..n)
            .map(|i| {
                let s: f64 = (0..d).map(|c| x[(i, c)] * (c as f64 + 1.0)).sum();
                (2.0 * s).sin() + 3.0 * x[(i, 0)] + 10.0 + 0.05 * rng.random_range(-1.0..1.0)
            })
            .collect();
        (x, y)
    }

    fn kernels() -> Vec<Kernel> {
        let latent = Kernel::SeArd(Ard {
            columns: vec![0, 1],
            lengthscales: vec![0.8, 1.4],
        });
        let context = Kernel::Matern52Ard(Ard {
            columns: vec![2],
            lengthscales: vec![0.9],
        });
        vec![
            Kernel::default_se(3),
            Kernel::bo_cps(3),
            Kernel::Sum {
                terms: vec![
                    Kernel::Product {
                        factors: vec![
                            Kernel::Constant { variance: 1.3 },
                            latent.clone(),
                            context.clone(),
                        ],
                    },
                    Kernel::White { variance: 0.05 },
                ],
            },
            Kernel::Sum {
                terms: vec![
                    latent,
                    Kernel::Product {
                        factors: vec![Kernel::Constant { variance: 0.4 }, context],
                    },
                    Kernel::Matern32Ard(Ard {
                        columns: vec![1, 2],
                        lengthscales: vec![0.5, 2.0],
                    }),
                    Kernel::White { variance: 0.02 },
                ],
            },
        ]
    }

    fn rel_err(a: &[f64], f: &[f64]) -> f64 {
        let scale = f.iter().fold(1e-3_f64, |m, v| m.max(v.abs()));
        a.iter()
            .zip(f)
            .map(|(a, f)| (a - f).abs())
            .fold(0.0, f64::max)
            / scale
    }

    #[test]
    fn lml_gradient_matches_finite_differences() {
        let (x, y) = data(15, 3, 1);
        let h = 1e-6;
        for kernel in kernels() {
            let gp = GaussianProcess::new(kernel.clone(), x.as_ref(), &y).unwrap();
            assert_eq!(gp.jitter(), 0.0);
            let analytic = gp.log_marginal_likelihood_gradient();
            let numeric = crate::gp::kernel::tests::log_param_differences(&kernel, h, |k| {
                GaussianProcess::new(k.clone(), x.as_ref(), &y)
                    .unwrap()
                    .log_marginal_likelihood()
            });
            let e = rel_err(&analytic, &numeric);
            assert!(e < 1e-5, "{kernel:?}: LML gradient error {e}");
        }
    }

    #[test]
    fn prediction_gradients_match_finite_differences() {
        let (x, y) = data(12, 3, 2);
        let h = 1e-6;
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for kernel in kernels() {
            let gp = GaussianProcess::new(kernel, x.as_ref(), &y).unwrap();
            for _ in 0..3 {
                let q: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
                let p = gp.predict_with_grad(&q);
                let plain = gp.predict(&q);
                assert!((plain.mean - p.mean).abs() < 1e-12);
                assert!((plain.variance - p.variance).abs() < 1e-12);
                let mut dm = Vec::new();
                let mut dv = Vec::new();
                for c in 0..3 {
                    let at = |delta: f64| {
                        let mut qq = q.clone();
                        qq[c] += delta;
                        gp.predict(&qq)
                    };
                    let (a, b) = (at(h), at(-h));
                    dm.push((a.mean - b.mean) / (2.0 * h));
                    dv.push((a.variance - b.variance) / (2.0 * h));
                }
                let e = rel_err(&p.mean_grad, &dm);
                assert!(e < 1e-5, "mean gradient error {e}");
                let e = rel_err(&p.variance_grad, &dv);
                assert!(e < 1e-5, "variance gradient error {e}");
            }
        }
    }

    #[test]
    fn batch_prediction_equals_pointwise() {
        let (x, y) = data(20, 3, 4);
        let gp = GaussianProcess::new(Kernel::bo_cps(3), x.as_ref(), &y).unwrap();
        let (xs, _) = data(9, 3, 5);
        let (means, vars) = gp.predict_batch(xs.as_ref());
        for r in 0..9 {
            let q: Vec<f64> = xs.row(r).iter().copied().collect();
            let p = gp.predict_with_grad(&q);
            assert!((means[r] - p.mean).abs() < 1e-12 * (1.0 + p.mean.abs()));
            assert!((vars[r] - p.variance).abs() < 1e-12);
        }
        // At a training point the latent variance is below the noise.
        let q: Vec<f64> = x.row(0).iter().copied().collect();
        assert!(gp.predict(&q).variance < gp.noise_variance());
    }

    #[test]
    fn push_matches_the_full_factorization() {
        let (x, y) = data(30, 3, 6);
        for kernel in kernels() {
            // 5 points, then 25 pushes: past the factor's headroom, so it grows.
            let first = x.subrows(0, 5);
            let mut gp = GaussianProcess::new(kernel.clone(), first, &y[..5]).unwrap();
            let st = gp.standardization();
            for (r, &target) in y.iter().enumerate().skip(5) {
                let q: Vec<f64> = x.row(r).iter().copied().collect();
                gp.push(&q, target).unwrap();
            }
            let k = kernel.matrix(x.as_ref());
            let (full, jitter) = linalg::jittered_cholesky(k.as_ref()).unwrap();
            assert_eq!(jitter, 0.0);
            let mut diff = 0.0_f64;
            for j in 0..30 {
                for i in 0..30 {
                    diff = diff.max((gp.cholesky()[(i, j)] - full[(i, j)]).abs());
                }
            }
            assert!(diff < 1e-10, "factor differs by {diff}");
            let reference =
                GaussianProcess::with_standardization(kernel, x.as_ref(), &y, st).unwrap();
            let (xs, _) = data(10, 3, 7);
            let (m1, v1) = gp.predict_batch(xs.as_ref());
            let (m2, v2) = reference.predict_batch(xs.as_ref());
            for i in 0..10 {
                assert!((m1[i] - m2[i]).abs() < 1e-9 * (1.0 + m2[i].abs()));
                assert!((v1[i] - v2[i]).abs() < 1e-9 * (1.0 + v2[i]));
            }
            assert!(
                (gp.log_marginal_likelihood() - reference.log_marginal_likelihood()).abs() < 1e-9
            );
        }
    }

    /// Smooth noise-free data under a degenerate fit like the (signal
    /// variance at its bound 1e5, long length-scales), with the noise at 1e-10
    /// rather than the fit's floor 1e-6 so that 100 points already break a plain
    /// Cholesky.
    fn degenerate(n: usize) -> (Mat<f64>, Vec<f64>, Kernel) {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let x = Mat::from_fn(n, 3, |_, _| rng.random_range(0.0..1.0));
        let y = (0..n)
            .map(|i| -(x[(i, 0)] - 0.5_f64).powi(2) - 0.3 * x[(i, 1)] * x[(i, 2)])
            .collect();
        let kernel = Kernel::Sum {
            terms: vec![
                Kernel::Product {
                    factors: vec![
                        Kernel::Constant { variance: 1e5 },
                        Kernel::SeArd(Ard::all(3, 3.0)),
                    ],
                },
                Kernel::White { variance: 1e-10 },
            ],
        };
        (x, y, kernel)
    }

    #[test]
    fn the_nugget_conditions_a_degenerate_fit_without_jitter_retries() {
        let (x, y, kernel) = degenerate(120);
        let plain = GaussianProcess::new(kernel.clone(), x.subrows(0, 100), &y[..100]).unwrap();
        assert!(
            plain.jitter() > 0.0,
            "the plain factorization needed no jitter"
        );
        let st = Standardization::of(&y[..100]);
        let mut gp =
            GaussianProcess::conditioned(kernel, x.subrows(0, 100), &y[..100], st, 1e-8).unwrap();
        // Exactly the nugget's diagonal: the first factorization succeeded.
        assert_eq!(gp.jitter(), 1e-8 * 1e5);
        for (r, &target) in y.iter().enumerate().skip(100) {
            let q: Vec<f64> = x.row(r).iter().copied().collect();
            gp.push(&q, target).unwrap();
            assert_eq!(gp.jitter(), 1e-3, "push {r} refactored");
        }
        let p = gp.predict(&[0.5, 0.5, 0.5]);
        assert!((p.mean - (-0.075)).abs() < 1e-2, "{p:?}");
        assert!(
            GaussianProcess::conditioned(Kernel::default_se(3), x.as_ref(), &y, st, f64::NAN)
                .is_err()
        );
    }

    #[test]
    fn screened_best_rows_equal_solving_for_every_row() {
        let (x, y, mut kernel) = degenerate(SCREEN_FROM + 20);
        kernel
            .set_log_params(&[
                0.0,
                (0.3f64).ln(),
                (0.3f64).ln(),
                (0.3f64).ln(),
                (1e-4f64).ln(),
            ])
            .unwrap();
        let st = Standardization::of(&y);
        let gp = GaussianProcess::conditioned(kernel, x.as_ref(), &y, st, 1e-8).unwrap();
        // 200 queries on the slice x₂ = 0.4.
        let queries: Vec<f64> = (0..200)
            .flat_map(|i| [(i % 20) as f64 / 19.0, (i / 20) as f64 / 9.0, 0.4])
            .collect();
        let rows = Rows {
            data: &queries,
            n: 200,
            d: 3,
        };
        let ucb = |mean: f64, variance: f64| mean + 3.0 * variance.sqrt();
        let (best, local) = gp.best_rows(rows, 4, ucb);
        let local = local.expect("a GP this large screens");
        let (means, variances) = gp.predict_rows(rows);
        let mut all: Vec<(usize, f64)> =
            (0..200).map(|j| (j, ucb(means[j], variances[j]))).collect();
        all.sort_by(|a, b| b.1.total_cmp(&a.1));
        assert_eq!(best.len(), 4);
        for ((j, score, mean, variance), (k, reference)) in best.iter().zip(&all) {
            assert_eq!(j, k);
            assert!((score - reference).abs() < 1e-9, "{score} vs {reference}");
            assert!((mean - means[*j]).abs() < 1e-12 && (variance - variances[*j]).abs() < 1e-12);
        }
        // The screening GP's variance bounds the exact one.
        let (_, bounds) = local.predict_rows(rows);
        assert!(bounds.iter().zip(&variances).all(|(b, v)| *b >= v - 1e-12));
        // The exact mean and its gradient in O(N·d) agree with the full prediction.
        let q = [0.3, 0.7, 0.4];
        let (mean, grad) = gp.mean_with_grad(&q);
        let p = gp.predict_with_grad(&q);
        assert_eq!((mean, grad), (p.mean, p.mean_grad));
    }

    #[test]
    fn push_of_a_duplicate_without_noise_refactors() {
        let (x, y) = data(6, 1, 8);
        let kernel = Kernel::SeArd(Ard::all(1, 0.5));
        let mut gp = GaussianProcess::new(kernel, x.as_ref(), &y).unwrap();
        let q = [x[(0, 0)]];
        gp.push(&q, y[0]).unwrap();
        assert_eq!(gp.n_points(), 7);
        assert!(gp.jitter() > 0.0);
        assert!(gp.alpha().iter().all(|a| a.is_finite()));
        assert!(gp.push(&[0.0, 1.0], 1.0).is_err());
        assert!(gp.push(&[f64::NAN], 1.0).is_err());
    }

    #[test]
    fn fantasies_keep_the_mean_and_shrink_the_variance() {
        let (x, y) = data(20, 3, 9);
        let gp = GaussianProcess::new(Kernel::default_se(3), x.as_ref(), &y).unwrap();
        let pending = Mat::from_fn(2, 3, |i, c| 0.3 * (i as f64) - 0.2 * c as f64);
        let f = gp.with_fantasies(pending.as_ref()).unwrap();
        assert_eq!(f.n_points(), 22);
        assert_eq!(gp.n_points(), 20);
        for r in 0..2 {
            let q: Vec<f64> = pending.row(r).iter().copied().collect();
            let (a, b) = (gp.predict(&q), f.predict(&q));
            assert!((a.mean - b.mean).abs() < 1e-9);
            assert!(b.variance < 0.5 * a.variance);
        }
        assert!(gp.with_fantasies(Mat::<f64>::zeros(1, 2).as_ref()).is_err());
    }

    #[test]
    fn standardization_and_bad_input() {
        let st = Standardization::of(&[1.0, 3.0]);
        assert_eq!((st.mean, st.scale), (2.0, 1.0));
        let st = Standardization::of(&[1.0, 5.0]);
        assert_eq!((st.mean, st.scale), (3.0, 2.0));
        let st = Standardization::of(&[7.0, 7.0, 7.0]);
        assert_eq!((st.mean, st.scale), (7.0, 1.0));
        let x = Mat::from_fn(3, 1, |i, _| i as f64);
        let gp = GaussianProcess::new(Kernel::default_se(1), x.as_ref(), &[7.0; 3]).unwrap();
        assert!((gp.predict(&[10.0]).mean - 7.0).abs() < 1e-12);
        let k = Kernel::default_se(1);
        assert!(GaussianProcess::new(k.clone(), x.as_ref(), &[1.0]).is_err());
        assert!(GaussianProcess::new(k.clone(), x.subrows(0, 0), &[]).is_err());
        assert!(GaussianProcess::new(k.clone(), x.as_ref(), &[1.0, f64::NAN, 2.0]).is_err());
        assert!(GaussianProcess::new(Kernel::default_se(2), x.as_ref(), &[1.0; 3]).is_err());
    }
}
