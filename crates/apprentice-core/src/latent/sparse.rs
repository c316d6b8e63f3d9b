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
    /// K_nm (column-major N × M) and the kernel's leaf matrices of K_nm and
    /// K_mm, which the gradient needs.
    pub(super) fn new(
        kernel: &Kernel,
        x: Rows<'_>,
        z: Rows<'_>,
        noise: f64,
        y: MatRef<'_, f64>,
    ) -> Result<(SparseTerms, Vec<f64>, KernelLeaves), LatentError> {
        let m = z.n;
        let (knm, leaves_nm) = kernel.cross_with_leaves(x, z);
        let (mut kmm, leaves_mm) = kernel.cross_with_leaves(z, z);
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
        Ok((
            SparseTerms { lm, a, lb, c },
            knm,
            KernelLeaves {
                nm: leaves_nm,
                mm: leaves_mm,
            },
        ))
    }

    /// The DTC posterior over the inducing inputs at noise variance `noise`:
    /// (α, M × D, the mean's weights; C, M × M, the explained variance's matrix).
    pub(super) fn posterior(&self, noise: f64) -> (Mat<f64>, Mat<f64>) {
        let m = self.lm.nrows();
        let mut alpha = self.c.clone();
        solve_upper_triangular_in_place(self.lb.transpose(), alpha.as_mut(), Par::Seq);
        solve_upper_triangular_in_place(self.lm.transpose(), alpha.as_mut(), Par::Seq);
        let binv = mat_from_col_major(&inverse_from_cholesky(self.lb.as_ref()), m, m);
        let h = Mat::<f64>::identity(m, m) - binv * faer::Scale(noise);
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

/// Each stationary leaf's unscaled k(X, Z) and k(Z, Z), in the kernel's tree
/// order ([`Kernel::cross_with_leaves`]).
pub(super) struct KernelLeaves {
    nm: Vec<Vec<f64>>,
    mm: Vec<Vec<f64>>,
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
        let (t, knm, leaves) = SparseTerms::new(&kernel, x, z, noise, y)?;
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
            Some(&mut leaves.nm.iter()),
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
            Some(&mut leaves.mm.iter()),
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

#[cfg(test)]
mod tests {
    use super::super::gplvm::build_kernel;
    use super::super::gplvm::tests::{gradient_error, random_mat};
    use super::super::{KernelStructure, LatentKind, LatentModel, LatentSettings};
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    fn objective<'a>(
        kernel: Kernel,
        y: &'a Mat<f64>,
        fixed: MatRef<'a, f64>,
        q: usize,
        prior: bool,
        inducing: usize,
    ) -> SparseObjective<'a> {
        SparseObjective {
            base: Objective {
                cov: kernel,
                y: y.as_ref(),
                fixed,
                q,
                noise_floor: 1e-3,
                prior,
            },
            inducing,
        }
    }

    #[test]
    fn bound_gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let (n, d, q, c, m) = (9, 4, 2, 3, 4);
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
                let objective = objective(kernel.clone(), &y, fixed, q, prior, m);
                let dim = n * q + m * (q + fixed.ncols()) + kernel.n_params() + 1;
                let mut p: Vec<f64> = (0..dim)
                    .map(|_| 0.5 * rng.sample::<f64, _>(StandardNormal))
                    .collect();
                *p.last_mut().unwrap() = 0.3f64.ln();
                let error = gradient_error(&objective, &p);
                assert!(
                    error < 1e-6,
                    "{kernel:?} prior {prior}: gradient error {error}"
                );
                let mut grad = vec![0.0; dim];
                objective.evaluate_with(&p, Some(&mut grad), true).unwrap();
                // Without the latent gradient, x and Z have none; the rest is unchanged.
                let mut fixed_grad = vec![1.0; dim];
                objective
                    .evaluate_with(&p, Some(&mut fixed_grad), false)
                    .unwrap();
                let block = n * q + m * (q + c.min(fixed.ncols()));
                assert!(fixed_grad[..block].iter().all(|&g| g == 0.0));
                assert_eq!(fixed_grad[block..], grad[block..]);
            }
        }
    }

    #[test]
    fn bound_is_the_exact_likelihood_when_the_inducing_inputs_are_the_data() {
        // Z = X: Q = K, the trace term vanishes and the bound is log p(Y|X)
        // (up to the jitter on K_mm).
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let (n, d, q, c) = (8, 3, 2, 2);
        let y = random_mat(n, d, &mut rng);
        let s = random_mat(n, c, &mut rng);
        let kernel = build_kernel(q, c, KernelStructure::Additive);
        let sparse = objective(kernel.clone(), &y, s.as_ref(), q, false, n);
        let x = random_mat(n, q, &mut rng);
        let z = Mat::from_fn(
            n,
            q + c,
            |i, j| if j < q { x[(i, j)] } else { s[(i, j - q)] },
        );
        let p = sparse.pack(x.as_ref(), z.as_ref(), &kernel, 0.37);
        let bound = sparse.evaluate_with(&p, None, true).unwrap().log_likelihood;
        let exact_p = sparse.base.pack(x.as_ref(), &kernel, 0.37);
        let exact = sparse.base.evaluate(&exact_p, None).unwrap().log_likelihood;
        assert!(
            (bound - exact).abs() < 1e-4 * exact.abs(),
            "{bound} vs {exact}"
        );
        // Fewer inducing inputs: a strictly lower bound.
        let fewer = objective(kernel.clone(), &y, s.as_ref(), q, false, 3);
        let p = fewer.pack(x.as_ref(), z.subrows(0, 3), &kernel, 0.37);
        let lower = fewer.evaluate_with(&p, None, true).unwrap().log_likelihood;
        assert!(lower < exact, "{lower} vs {exact}");
    }

    /// Weights from a smooth map of 2 latent and 2 context variables, plus noise.
    fn smooth_data(n: usize, rng: &mut ChaCha8Rng) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let mut weights = Vec::new();
        let mut contexts = Vec::new();
        for _ in 0..n {
            let (a, b): (f64, f64) = (rng.sample(StandardNormal), rng.sample(StandardNormal));
            let s = [rng.random_range(-1.0..1.0), rng.random_range(0.0..1.0)];
            weights.push(
                (0..6)
                    .map(|j| {
                        let t = j as f64 / 5.0;
                        (a + t * s[0]).sin()
                            + b * (t - s[1]).cos()
                            + 0.05 * rng.sample::<f64, _>(StandardNormal)
                    })
                    .collect(),
            );
            contexts.push(s.to_vec());
        }
        (weights, contexts)
    }

    #[test]
    fn a_sparse_fit_predicts_its_training_data_and_round_trips() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let (weights, contexts) = smooth_data(60, &mut rng);
        for kernel in [KernelStructure::Additive, KernelStructure::Product] {
            let mut settings = LatentSettings::new(LatentKind::Cgplvm, 2);
            settings.kernel = kernel;
            settings.inducing = Some(15);
            settings.max_iters = 200;
            let mut fit_rng = ChaCha8Rng::seed_from_u64(1);
            let model =
                LatentModel::fit(&settings, &weights, &contexts, &mut fit_rng, &mut |_, _| {
                    true
                })
                .unwrap();
            // The weights' overall sd is about 1; noise sd 0.05.
            let rmse = model.reconstruction_rmse();
            assert!(rmse < 0.15, "{kernel:?}: training RMSE {rmse}");
            let json = serde_json::to_string(&model).unwrap();
            assert!(json.contains("inducing"));
            let restored: LatentModel = serde_json::from_str(&json).unwrap();
            let x = model.latent_points()[3].clone();
            assert_eq!(
                model.decode(&x, &contexts[3]).unwrap(),
                restored.decode(&x, &contexts[3]).unwrap()
            );
            let encoded = model.encode(&weights[3], &contexts[3]).unwrap();
            let back = model.decode(&encoded, &contexts[3]).unwrap().mean;
            let err = back
                .iter()
                .zip(&weights[3])
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>()
                .sqrt();
            assert!(err < 0.5, "{kernel:?}: encode-decode error {err}");
        }
    }

    #[test]
    fn the_inducing_setting_is_checked() {
        let settings = |kind, inducing| {
            let mut s = LatentSettings::new(kind, 2);
            s.inducing = Some(inducing);
            s
        };
        let zero = settings(LatentKind::Cgplvm, 0).validate().unwrap_err();
        assert_eq!(zero.field(), "inducing");
        let mut rng = ChaCha8Rng::seed_from_u64(24);
        let (weights, _) = smooth_data(10, &mut rng);
        let model = super::super::ModelSettings::from(&settings(LatentKind::Gplvm, 11));
        assert_eq!(
            model.check_weights(&weights).unwrap_err().field(),
            "inducing"
        );
        let fits = super::super::ModelSettings::from(&settings(LatentKind::Gplvm, 10));
        fits.check_weights(&weights).unwrap();
    }
}
