//! The upper-level policy π(θ|s) = N(Kφ(s), Σ) shared by the ES/REPS family.

use faer::{Mat, MatRef};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::features::{FeatureMap, FeatureSpec};
use crate::linalg::{self, LinalgError};
use crate::settings::SettingError;

/// A linear-Gaussian upper-level policy. Matrices are stored row-major so the
/// state serializes as plain JSON.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearGaussianPolicy {
    /// Parameter dimension D.
    pub dim: usize,
    /// Context features φ.
    pub features: FeatureMap,
    /// Gain K, D × F row-major.
    pub gain: Vec<f64>,
    /// Covariance Σ, D × D row-major.
    pub covariance: Vec<f64>,
}

fn to_row_major(m: MatRef<'_, f64>) -> Vec<f64> {
    (0..m.nrows())
        .flat_map(|i| (0..m.ncols()).map(move |j| m[(i, j)]))
        .collect()
}

impl LinearGaussianPolicy {
    /// A policy from its gain (D × F) and covariance (D × D).
    pub fn new(features: FeatureMap, gain: MatRef<'_, f64>, covariance: MatRef<'_, f64>) -> Self {
        LinearGaussianPolicy {
            dim: gain.nrows(),
            features,
            gain: to_row_major(gain),
            covariance: to_row_major(covariance),
        }
    }

    /// A context-independent start: mean `mean` for every context, Σ = diag(σ²).
    /// Its D × D covariance is allocated fallibly: D comes from the client.
    pub fn isotropic(
        features: FeatureMap,
        mean: &[f64],
        sigma: &[f64],
    ) -> Result<Self, LinalgError> {
        let d = mean.len();
        let f = features.dim();
        let numbers = d.saturating_mul(d);
        let mut covariance = Vec::new();
        covariance
            .try_reserve_exact(numbers)
            .map_err(|_| LinalgError::OutOfMemory {
                what: "covariance",
                numbers,
            })?;
        covariance.extend((0..numbers).map(|k| {
            let (i, j) = (k / d, k % d);
            if i == j {
                sigma[i] * sigma[i]
            } else {
                0.0
            }
        }));
        let gain = (0..d * f)
            .map(|k| if k % f == 0 { mean[k / f] } else { 0.0 })
            .collect();
        Ok(LinearGaussianPolicy {
            dim: d,
            features,
            gain,
            covariance,
        })
    }

    /// Fits K by ridge regression of `weights` on φ(`contexts`) and Σ from the
    /// residuals, with every variance at least `variance_floor`.
    pub fn from_demonstrations(
        features: FeatureMap,
        weights: &[Vec<f64>],
        contexts: &[Vec<f64>],
        variance_floor: f64,
    ) -> Result<Self, LinalgError> {
        let n = weights.len();
        let d = weights.first().map_or(0, Vec::len);
        let phi = features.design(contexts);
        let y = Mat::from_fn(n, d, |i, j| weights[i][j]);
        let gain_t = linalg::ridge_least_squares(phi.as_ref(), y.as_ref(), 1e-6)?;
        let residual = &y - &phi * &gain_t;
        let mut cov = residual.transpose() * &residual * (1.0 / n.max(1) as f64);
        for i in 0..d {
            cov[(i, i)] = cov[(i, i)].max(variance_floor);
        }
        Ok(LinearGaussianPolicy::new(
            features,
            gain_t.transpose(),
            cov.as_ref(),
        ))
    }

    /// Checks that this policy's features are `spec` over `context_dim` contexts,
    /// as an algorithm's settings require (the error names `policy_features`).
    pub fn check_features(
        &self,
        spec: &FeatureSpec,
        context_dim: usize,
    ) -> Result<(), SettingError> {
        if self.features.spec == *spec && self.features.context_dim == context_dim {
            return Ok(());
        }
        Err(SettingError::new(
            "policy_features",
            format!(
                "the start policy uses {:?} over {} context dimensions, expected {spec:?} over {context_dim}",
                self.features.spec, self.features.context_dim
            ),
        ))
    }

    /// K as a D × F matrix.
    pub fn gain_mat(&self) -> Mat<f64> {
        let f = self.features.dim();
        Mat::from_fn(self.dim, f, |i, j| self.gain[i * f + j])
    }

    /// Σ as a D × D matrix.
    pub fn covariance_mat(&self) -> Mat<f64> {
        Mat::from_fn(self.dim, self.dim, |i, j| self.covariance[i * self.dim + j])
    }

    /// The mean Kφ(s) at a context.
    pub fn mean(&self, context: &[f64]) -> Vec<f64> {
        let phi = self.features.eval(context);
        let f = phi.len();
        (0..self.dim)
            .map(|i| (0..f).map(|j| self.gain[i * f + j] * phi[j]).sum())
            .collect()
    }

    /// A draw θ ~ N(Kφ(s), Σ).
    pub fn sample<R: Rng>(&self, context: &[f64], rng: &mut R) -> Result<Vec<f64>, LinalgError> {
        let (chol, _) = linalg::jittered_cholesky(self.covariance_mat().as_ref())?;
        let z: Vec<f64> = (0..self.dim).map(|_| rng.sample(StandardNormal)).collect();
        let mut theta = self.mean(context);
        for (i, t) in theta.iter_mut().enumerate() {
            *t += (0..=i).map(|j| chol[(i, j)] * z[j]).sum::<f64>();
        }
        Ok(theta)
    }

    /// Differential entropy ½ ln det(2πe Σ).
    pub fn entropy(&self) -> Result<f64, LinalgError> {
        let (chol, _) = linalg::jittered_cholesky(self.covariance_mat().as_ref())?;
        Ok(linalg::gaussian_entropy(chol.as_ref()))
    }
}

/// An old policy that candidates' mean KL(new ‖ old) over a set of contexts is
/// measured against: its Cholesky factor and gain, with the contexts summarized by
/// their feature second moment (the KL of every ES/REPS update).
pub(crate) struct KlReference {
    /// Cholesky factor L of the old covariance.
    pub chol: Mat<f64>,
    /// ln det of the old covariance.
    pub log_det: f64,
    /// The old gain K (D × F).
    pub gain: Mat<f64>,
    /// (1/N) Σ φ(s_i)φ(s_i)ᵀ over the contexts.
    pub moment: Mat<f64>,
}

impl KlReference {
    /// The reference of `old`, whose covariance has the Cholesky factor `chol`,
    /// over contexts with feature second moment `moment`.
    pub fn new(old: &LinearGaussianPolicy, chol: Mat<f64>, moment: Mat<f64>) -> Self {
        KlReference {
            log_det: linalg::log_det_from_cholesky(chol.as_ref()),
            chol,
            gain: old.gain_mat(),
            moment,
        }
    }

    /// (1/N) Σ_i (ΔKφ_i)ᵀ Σ_old⁻¹ (ΔKφ_i) = tr(WᵀW M) with W = L_old⁻¹ΔK.
    pub fn mahalanobis(&self, gain: MatRef<'_, f64>) -> f64 {
        let w = linalg::solve_lower(self.chol.as_ref(), (gain - &self.gain).as_ref());
        let wtw = w.transpose() * &w;
        let f = wtw.nrows();
        (0..f)
            .flat_map(|a| (0..f).map(move |b| (a, b)))
            .map(|(a, b)| wtw[(a, b)] * self.moment[(a, b)])
            .sum()
    }

    /// Mean KL(new ‖ old) of the policy with gain `gain` and covariance factor `chol`:
    /// ½(tr(Σ_old⁻¹Σ) + mahalanobis − D + ln det Σ_old − ln det Σ).
    pub fn kl(&self, gain: MatRef<'_, f64>, chol: MatRef<'_, f64>) -> f64 {
        let w = linalg::solve_lower(self.chol.as_ref(), chol);
        let trace = w.squared_norm_l2();
        let d = chol.nrows() as f64;
        0.5 * (trace + self.mahalanobis(gain) - d + self.log_det
            - linalg::log_det_from_cholesky(chol))
    }
}

/// The reference computation of the mean KL for the tests: per-context means and
/// full solves, independent of [`KlReference`].
#[cfg(test)]
impl LinearGaussianPolicy {
    /// Mean over `contexts` of KL(self(·|s) ‖ old(·|s)).
    pub(crate) fn mean_kl_from(
        &self,
        old: &LinearGaussianPolicy,
        contexts: &[Vec<f64>],
    ) -> Result<f64, LinalgError> {
        let d = self.dim;
        let (old_chol, _) = linalg::jittered_cholesky(old.covariance_mat().as_ref())?;
        let (new_chol, _) = linalg::jittered_cholesky(self.covariance_mat().as_ref())?;
        let trace_term = linalg::cholesky_solve(old_chol.as_ref(), self.covariance_mat().as_ref())?;
        let trace: f64 = (0..d).map(|i| trace_term[(i, i)]).sum();
        let log_det_ratio = linalg::log_det_from_cholesky(old_chol.as_ref())
            - linalg::log_det_from_cholesky(new_chol.as_ref());
        // Without contexts (C = 0 or none given) the means are compared at s = 0.
        let origin = [vec![0.0; self.features.context_dim]];
        let contexts = if contexts.is_empty() {
            &origin[..]
        } else {
            contexts
        };
        let mut mahalanobis = 0.0;
        for s in contexts {
            let (old_mean, new_mean) = (old.mean(s), self.mean(s));
            let diff = Mat::from_fn(d, 1, |i, _| old_mean[i] - new_mean[i]);
            let solved = linalg::cholesky_solve(old_chol.as_ref(), diff.as_ref())?;
            mahalanobis += (0..d).map(|i| diff[(i, 0)] * solved[(i, 0)]).sum::<f64>();
        }
        let mahalanobis = mahalanobis / contexts.len() as f64;
        Ok(0.5 * (trace + mahalanobis - d as f64 + log_det_ratio))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn linear(c: usize) -> FeatureMap {
        FeatureMap::new(FeatureSpec::Linear, c, 0).unwrap()
    }

    #[test]
    fn demonstrations_give_the_regression_gain_and_floored_covariance() {
        // θ = [1 + 2s, −s] exactly: K = [[1, 2], [0, −1]], zero residuals → floor.
        let contexts: Vec<Vec<f64>> = (0..10).map(|i| vec![i as f64 / 10.0]).collect();
        let weights: Vec<Vec<f64>> = contexts
            .iter()
            .map(|s| vec![1.0 + 2.0 * s[0], -s[0]])
            .collect();
        let policy =
            LinearGaussianPolicy::from_demonstrations(linear(1), &weights, &contexts, 1e-4)
                .unwrap();
        let mean = policy.mean(&[0.5]);
        assert!(
            (mean[0] - 2.0).abs() < 1e-4 && (mean[1] + 0.5).abs() < 1e-4,
            "{mean:?}"
        );
        let cov = policy.covariance_mat();
        assert!((cov[(0, 0)] - 1e-4).abs() < 1e-12 && (cov[(1, 1)] - 1e-4).abs() < 1e-12);
    }

    #[test]
    fn samples_have_the_policy_moments() {
        let policy = LinearGaussianPolicy::isotropic(linear(1), &[1.0, -2.0], &[0.5, 2.0]).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let n = 20_000;
        let draws: Vec<Vec<f64>> = (0..n)
            .map(|_| policy.sample(&[0.3], &mut rng).unwrap())
            .collect();
        let mean1 = draws.iter().map(|d| d[1]).sum::<f64>() / n as f64;
        let var1 = draws.iter().map(|d| (d[1] - mean1).powi(2)).sum::<f64>() / n as f64;
        assert!((mean1 + 2.0).abs() < 0.05, "{mean1}");
        assert!((var1 - 4.0).abs() < 0.15, "{var1}");
    }

    #[test]
    fn kl_and_entropy_match_closed_forms() {
        let old = LinearGaussianPolicy::isotropic(linear(1), &[0.0], &[1.0]).unwrap();
        let new = LinearGaussianPolicy::isotropic(linear(1), &[1.0], &[2.0]).unwrap();
        // KL(N(1, 4) ‖ N(0, 1)) = ½(4 + 1 − 1 + ln(1/4)).
        let expected = 0.5 * (4.0 + 1.0 - 1.0 + (0.25f64).ln());
        let kl = new.mean_kl_from(&old, &[vec![0.2], vec![0.9]]).unwrap();
        assert!((kl - expected).abs() < 1e-12, "{kl} vs {expected}");
        assert!(old.mean_kl_from(&old, &[]).unwrap().abs() < 1e-12);
        let h = new.entropy().unwrap();
        let expected_h = 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E * 4.0).ln();
        assert!((h - expected_h).abs() < 1e-12);
    }

    #[test]
    fn a_covariance_too_large_to_allocate_is_an_error_not_a_panic() {
        // 2^20 parameters: an 8 TiB covariance, far beyond any machine's memory.
        let d = 1 << 20;
        let err =
            LinearGaussianPolicy::isotropic(linear(0), &vec![0.0; d], &vec![1.0; d]).unwrap_err();
        assert_eq!(
            err,
            LinalgError::OutOfMemory {
                what: "covariance",
                numbers: d * d
            }
        );
    }
}
