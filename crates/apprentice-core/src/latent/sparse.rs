//! The sparse (inducing-point) GPLVM and c-GPLVM objective: the collapsed
//! variational bound of Titsias (2009), which GPy's `SparseGPLVM` maximizes
//! (its `SparseGPRegression` base with the `VarDTC` inference of a Gaussian
//! likelihood):
//!
//! F = log N(Y | 0, Q + σ²I) − D/(2σ²) tr(K − Q),  Q = K_nm K_mm⁻¹ K_mn,
//!
//! over the latent points x, M inducing inputs Z in the joint input space
//! [x, s] (all of their columns free, also the context ones) and the log
//! kernel parameters and noise, as the exact objective of the gplvm module.
//! F ≤ log p(Y|X) (the trace term is the price of the low-rank Q), so a
//! sparse fit reports the bound as its log-likelihood.
//!
//! With L_m L_mᵀ = K_mm + εI (ε = [`INDUCING_JITTER`], fixed, as GPy's
//! constant jitter), A = L_m⁻¹K_mn and L_B L_Bᵀ = B = σ²I + AAᵀ, c = L_B⁻¹AY:
//! F = −½(ND ln 2π + D(N−M) ln σ² + D ln|B| + (tr YᵀY − ‖c‖²)/σ²) − D(N k(0) − ‖A‖²)/(2σ²).
//! One evaluation costs O(N M² + N M D + N M (Q+C) + M³) flops (no N × N
//! matrix anywhere). The gradient goes through
//! dF/dK_nm = 2 K_nm L_m⁻ᵀ H_S L_m⁻¹ + Y Vᵀ/σ², dF/dK_mm = L_m⁻ᵀ H_K L_m⁻¹ with
//! G_B = −D/2 B⁻¹ − EEᵀ/(2σ²), E = B⁻¹AY, V = L_m⁻ᵀE,
//! H_S = G_B + D/(2σ²) I and H_K = σ²G_B + D/2 I − D/(2σ²) AAᵀ, and the
//! kernel's cross-covariance backward pass.
//!
//! The fitted model predicts with the same (DTC) posterior, as GPy's sparse
//! GP does: mean k_*mᵀα with α = L_m⁻ᵀB⁻¹AY, and noise-free variance
//! k(0) − k_*mᵀ C k_*m with C = K_mm⁻¹ − (K_mm + K_mnK_nm/σ²)⁻¹ = L_m⁻ᵀ(I − σ²B⁻¹)L_m⁻¹.

use faer::linalg::matmul::matmul;
use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Accum, Mat, MatRef, Par};

use super::gplvm::{Evaluation, Maximand, Objective};
use super::LatentError;
use crate::gp::dense::{col_major, inverse_from_cholesky, mat_from_col_major, Rows};
use crate::gp::kernel::Kernel;
use crate::linalg::{jittered_cholesky, log_det_from_cholesky};

/// Jitter added to K_mm (standardized outputs; GPy's `VarDTC` adds 1e-6 too).
pub(super) const INDUCING_JITTER: f64 = 1e-6;
/// ln 2π.
const LN_2PI: f64 = 1.837_877_066_409_345_3;

/// The factors of the collapsed bound at (X, Z, kernel, σ²), shared by the
/// objective and the fitted model's predictions.
pub(super) struct SparseTerms {
    /// Lower Cholesky factor of K_mm + εI.
    lm: Mat<f64>,
    /// A = L_m⁻¹ K_mn (M × N).
    a: Mat<f64>,
    /// Lower Cholesky factor of B = σ²I + AAᵀ.
    lb: Mat<f64>,
    /// c = L_B⁻¹ A Y (M × D).
    c: Mat<f64>,
}

impl SparseTerms {
    /// The factors for inputs `x` (N rows), inducing inputs `z` (M rows),
    /// `kernel`, noise variance `noise` and outputs `y` (N × D); also returns
    /// K_nm (column-major N × M), which the gradient needs.
    pub(super) fn new(
        kernel: &Kernel,
        x: Rows<'_>,
        z: Rows<'_>,
        noise: f64,
        y: MatRef<'_, f64>,
    ) -> Result<(SparseTerms, Vec<f64>), LatentError> {
        let m = z.n;
        let knm = kernel.cross_raw(x, z);
        let mut kmm = kernel.cross_raw(z, z);
        for i in 0..m {
            kmm[i + i * m] += INDUCING_JITTER;
        }
        let (lm, _) = jittered_cholesky(MatRef::from_column_major_slice(&kmm, m, m))?;
        let mut a = MatRef::from_column_major_slice(&knm, x.n, m)
            .transpose()
            .to_owned();
        solve_lower_triangular_in_place(lm.as_ref(), a.as_mut(), Par::Seq);
        let mut b = Mat::<f64>::identity(m, m) * faer::Scale(noise);
        matmul(
            b.as_mut(),
            Accum::Add,
            a.as_ref(),
            a.transpose(),
            1.0,
            Par::Seq,
        );
        let (lb, _) = jittered_cholesky(b.as_ref())?;
        let mut c = &a * y;
        solve_lower_triangular_in_place(lb.as_ref(), c.as_mut(), Par::Seq);
        Ok((SparseTerms { lm, a, lb, c }, knm))
    }

    /// The DTC posterior over the inducing inputs at noise variance `noise`:
    /// (α, M × D, the mean's weights; C, M × M, the explained variance's matrix).
    pub(super) fn posterior(&self, noise: f64) -> (Mat<f64>, Mat<f64>) {
        let m = self.lm.nrows();
        let mut alpha = self.c.clone();
        solve_upper_triangular_in_place(self.lb.transpose(), alpha.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(self.lm.transpose(), alpha.as_mut(), Par::Seq);
        let binv = inverse_from_cholesky(self.lb.as_ref());
        let h = Mat::from_fn(m, m, |i, j| {
            f64::from(u8::from(i == j)) - noise * binv[i + j * m]
        });
        (alpha, self.sandwich(h.as_ref()))
    }

    /// L_m⁻ᵀ H L_m⁻¹ for a symmetric M × M matrix H.
    fn sandwich(&self, h: MatRef<'_, f64>) -> Mat<f64> {
        let mut left = h.to_owned();
        solve_upper_triangular_in_place(self.lm.transpose(), left.as_mut(), Par::Seq);
        let mut out = left.transpose().to_owned();
        solve_upper_triangular_in_place(self.lm.transpose(), out.as_mut(), Par::Seq);
        out
    }
}

/// The sparse objective over p = [x (N·Q, row-major), Z (M·(Q+C), row-major),
/// log θ, t] with σ² = floor + eᵗ: the exact objective's data and settings
/// (its `cov` must be a [`Kernel`]) plus the inducing inputs.
pub(super) struct SparseObjective<'a> {
    /// Kernel template, outputs, fixed columns, Q, noise floor and prior.
    pub base: Objective<'a, Kernel>,
    /// Number of inducing inputs M.
    pub inducing: usize,
}

impl SparseObjective<'_> {
    /// Columns of an input row (Q + C).
    fn width(&self) -> usize {
        self.base.q + self.base.fixed.ncols()
    }

    /// Packs latent points (N × Q), inducing inputs (M × (Q+C)), kernel and noise.
    pub fn pack(
        &self,
        latent: MatRef<'_, f64>,
        z: MatRef<'_, f64>,
        kernel: &Kernel,
        noise: f64,
    ) -> Vec<f64> {
        let mut p = self.base.pack(latent, kernel, noise);
        let nq = self.base.y.nrows() * self.base.q;
        let rows: Vec<f64> = (0..z.nrows())
            .flat_map(|i| (0..z.ncols()).map(move |j| z[(i, j)]))
            .collect();
        p.splice(nq..nq, rows);
        p
    }

    /// Inputs [x, fixed] (N × (Q+C)), inducing inputs, kernel and noise at `p`.
    pub fn unpack(&self, p: &[f64]) -> Result<(Mat<f64>, Mat<f64>, Kernel, f64), LatentError> {
        let (n, w) = (self.base.y.nrows(), self.width());
        let nq = n * self.base.q;
        let zs = &p[nq..nq + self.inducing * w];
        let x = crate::gp::dense::mat_from_row_major(&self.base.inputs(p), n, w);
        let z = crate::gp::dense::mat_from_row_major(zs, self.inducing, w);
        let (kernel, noise) = self.base.hyperparameters_from(&p[nq + zs.len()..])?;
        Ok((x, z, kernel, noise))
    }
}

impl Maximand for SparseObjective<'_> {
    fn observations(&self) -> usize {
        self.base.y.nrows() * self.base.y.ncols()
    }

    fn evaluate_with(
        &self,
        p: &[f64],
        grad: Option<&mut [f64]>,
        latent_gradient: bool,
    ) -> Result<Evaluation, LatentError> {
        let y = self.base.y;
        let (n, d, q, m, w) = (
            y.nrows(),
            y.ncols(),
            self.base.q,
            self.inducing,
            self.width(),
        );
        let (nf, df, mf) = (n as f64, d as f64, m as f64);
        let nq = n * q;
        let z_end = nq + m * w;
        let (kernel, noise) = self.base.hyperparameters_from(&p[z_end..])?;
        let inputs = self.base.inputs(p);
        let x = Rows {
            data: &inputs,
            n,
            d: w,
        };
        let z = Rows {
            data: &p[nq..z_end],
            n: m,
            d: w,
        };
        let (t, knm) = SparseTerms::new(&kernel, x, z, noise, y)?;
        let prior_variance = kernel.prior_variance(false);
        let yy: f64 = (0..d).map(|j| y.col(j).squared_norm_l2()).sum();
        let cc = t.c.squared_norm_l2();
        let aa = t.a.squared_norm_l2();
        let log_det_b = log_det_from_cholesky(t.lb.as_ref());
        let log_likelihood = -0.5
            * (nf * df * LN_2PI + df * (nf - mf) * noise.ln() + df * log_det_b + (yy - cc) / noise)
            - df * (nf * prior_variance - aa) / (2.0 * noise);
        let objective = if self.base.prior {
            let sq: f64 = p[..nq].iter().map(|v| v * v).sum();
            log_likelihood - 0.5 * sq - 0.5 * nq as f64 * LN_2PI
        } else {
            log_likelihood
        };
        let Some(grad) = grad else {
            return Ok(Evaluation {
                objective,
                log_likelihood,
            });
        };
        // E = B⁻¹AY, G_B = −D/2 B⁻¹ − EEᵀ/(2σ²).
        let mut e = t.c.clone();
        solve_upper_triangular_in_place(t.lb.transpose(), e.as_mut(), Par::Seq);
        let binv = inverse_from_cholesky(t.lb.as_ref());
        let mut gb = mat_from_col_major(&binv, m, m) * faer::Scale(-0.5 * df);
        matmul(
            gb.as_mut(),
            Accum::Add,
            e.as_ref(),
            e.transpose(),
            -0.5 / noise,
            Par::Seq,
        );
        let mut hs = gb.clone();
        let mut hk = &gb * faer::Scale(noise);
        matmul(
            hk.as_mut(),
            Accum::Add,
            t.a.as_ref(),
            t.a.transpose(),
            -0.5 * df / noise,
            Par::Seq,
        );
        for i in 0..m {
            hs[(i, i)] += 0.5 * df / noise;
            hk[(i, i)] += 0.5 * df;
        }
        let ts = t.sandwich(hs.as_ref());
        let tk = t.sandwich(hk.as_ref());
        // V = L_m⁻ᵀE; dF/dK_nm = 2 K_nm T_S + Y Vᵀ/σ².
        let mut v = e.clone();
        solve_upper_triangular_in_place(t.lm.transpose(), v.as_mut(), Par::Seq);
        let knm_mat = MatRef::from_column_major_slice(&knm, n, m);
        let mut dknm = knm_mat * &ts * faer::Scale(2.0);
        matmul(
            dknm.as_mut(),
            Accum::Add,
            y,
            v.transpose(),
            1.0 / noise,
            Par::Seq,
        );
        let mut dx = latent_gradient.then(|| vec![0.0; n * w]);
        let mut dz = latent_gradient.then(|| vec![0.0; m * w]);
        let mut dz_right = latent_gradient.then(|| vec![0.0; m * w]);
        let mut dtheta = Vec::new();
        kernel.backprop_cross_raw(
            x,
            z,
            &col_major(dknm.as_ref()),
            1.0,
            &mut dtheta,
            dx.as_deref_mut(),
            dz.as_deref_mut(),
        );
        let mut dtheta_mm = Vec::new();
        kernel.backprop_cross_raw(
            z,
            z,
            &col_major(tk.as_ref()),
            1.0,
            &mut dtheta_mm,
            dz.as_deref_mut(),
            dz_right.as_deref_mut(),
        );
        // The trace term's −D N k(0)/(2σ²): k(0) from one point (stationary kernels).
        let first = Rows {
            data: &inputs[..w],
            n: 1,
            d: w,
        };
        let mut dtheta_diag = Vec::new();
        kernel.backprop_cross_raw(
            first,
            first,
            &[-0.5 * df * nf / noise],
            1.0,
            &mut dtheta_diag,
            None,
            None,
        );
        for (i, g) in grad[..nq].iter_mut().enumerate() {
            let (row, col) = (i / q, i % q);
            *g = match &dx {
                Some(dx) if self.base.prior => dx[row * w + col] - p[i],
                Some(dx) => dx[row * w + col],
                None => 0.0,
            };
        }
        for (k, g) in grad[nq..z_end].iter_mut().enumerate() {
            *g = match (&dz, &dz_right) {
                (Some(l), Some(r)) => l[k] + r[k],
                _ => 0.0,
            };
        }
        let np = dtheta.len();
        for k in 0..np {
            grad[z_end + k] = dtheta[k] + dtheta_mm[k] + dtheta_diag[k];
        }
        let e_sq = e.squared_norm_l2();
        let trace_binv: f64 = (0..m).map(|i| binv[i + i * m]).sum();
        let dnoise = -0.5 * df * (nf - mf) / noise - 0.5 * df * trace_binv
            + 0.5 * (yy - cc) / (noise * noise)
            - 0.5 * e_sq / noise
            + 0.5 * df * (nf * prior_variance - aa) / (noise * noise);
        grad[z_end + np] = dnoise * (noise - self.base.noise_floor);
        Ok(Evaluation {
            objective,
            log_likelihood,
        })
    }
}
