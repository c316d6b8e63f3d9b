//! PCA latent model in closed form, on centered (optionally standardized) weights.
//!
//! Latent coordinates are *whitened*: x_q = v_qᵀ y / √λ_q, so the demonstrations'
//! latent points have unit variance in every dimension (a search box of the same
//! scale as the GPLVM's). Decoding is y = Σ_q v_q √λ_q x_q. The reported
//! log-likelihood and decode variance are those of probabilistic PCA (Tipping &
//! Bishop) with the residual variance σ² = mean of the discarded eigenvalues,
//! floored by the noise-floor setting.

use std::sync::Arc;

use faer::{Mat, Side};
use rand::RngCore;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::{
    tagged, untagged, Family, FitShape, FitStep, FittedLatent, KindFit, LatentError, LatentKind,
    LatentSettings, ModelSettings, Training, WeightLayout,
};
use crate::budget::{Cost, StepKind};
use crate::settings::SettingError;

/// The `pca` kind: settings of [`LatentSettings`] (`max_iters` accepted and
/// unused), a closed-form fit, an encoder.
pub(super) struct PcaFamily;

/// The tag of a PCA body in the stored state.
const TAG: &str = "pca";

impl Family for PcaFamily {
    fn has_encoder(&self) -> bool {
        true
    }

    fn needs_context(&self) -> bool {
        false
    }

    fn resolve(
        &self,
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        _layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError> {
        LatentSettings::resolve_request(kind, latent_dim, options, false, false)
    }

    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError> {
        let (n, d) = (shape.demonstrations as f64, shape.weight_dim as f64);
        let q = settings.latent_dim as f64;
        // YᵀY and its full eigen-decomposition (D × D covariance, vectors, workspace).
        Ok(Cost {
            subject: format!("a pca fit of {n} demonstrations × {d} weights"),
            field: "latent_dim",
            working_numbers: 3.0 * d * d + 2.0 * n * d,
            stored_numbers: q * d + d + n * q + 2.0 * d,
            flops: n * d * d + 10.0 * d.powi(3),
            step: StepKind::Fit,
            way_out: "use fewer basis functions (a smaller weight dimension)",
        })
    }

    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        _rng: &mut dyn RngCore,
        _progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError> {
        let settings: LatentSettings = settings.parse()?;
        settings.validate()?;
        let (weights_scaler, y) = training.standardized_weights(settings.standardize);
        let p = PcaLatent::fit(&y, settings.latent_dim, settings.noise_floor)?;
        Ok(KindFit {
            weights_scaler,
            latent: y.iter().map(|row| p.encode(row)).collect(),
            log_likelihood: p.log_likelihood(y.len()),
            iterations: 0,
            stopped_early: false,
            body: Arc::new(p),
        })
    }

    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error> {
        Ok(Arc::new(untagged::<PcaLatent>(TAG, body)?))
    }
}

impl FittedLatent for PcaLatent {
    fn decode(
        &self,
        latent: &[f64],
        _context: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        Ok(PcaLatent::decode(self, latent))
    }

    fn encode(&self, weights: &[f64], _context: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(Ok(PcaLatent::encode(self, weights)))
    }

    fn relevance(&self) -> Vec<f64> {
        let mut ratios = PcaLatent::explained_variance_ratio(self);
        ratios.truncate(self.components.len());
        ratios
    }

    fn noise_variance(&self) -> f64 {
        self.noise_variance
    }

    fn explained_variance_ratio(&self) -> Option<Vec<f64>> {
        Some(PcaLatent::explained_variance_ratio(self))
    }

    fn to_json(&self) -> Value {
        tagged(TAG, self)
    }
}

/// Principal axes and spectrum of the (standardized) weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct PcaLatent {
    /// Q unit principal axes (each of length D), by decreasing eigenvalue.
    components: Vec<Vec<f64>>,
    /// All D eigenvalues of the covariance (1/N normalization), descending, ≥ 0.
    eigenvalues: Vec<f64>,
    /// Residual variance σ² of probabilistic PCA.
    noise_variance: f64,
}

/// Eigen-decomposition of the covariance (1/N) YᵀY of centered rows `y`: the
/// eigenvalues (descending, clamped at 0) and unit eigenvectors as rows, each
/// signed so that its largest-magnitude entry is positive (deterministic).
pub(super) fn principal_axes(y: &[Vec<f64>]) -> Result<(Vec<f64>, Vec<Vec<f64>>), LatentError> {
    let (n, d) = (y.len(), y[0].len());
    let ym = Mat::from_fn(n, d, |i, j| y[i][j]);
    let cov = (ym.transpose() * &ym) * faer::Scale(1.0 / n as f64);
    let eig = cov
        .self_adjoint_eigen(Side::Lower)
        .map_err(|e| LatentError::FitFailed(format!("PCA eigen-decomposition: {e:?}")))?;
    let values = eig.S().column_vector();
    let vectors = eig.U();
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| values[b].total_cmp(&values[a]));
    let eigenvalues = order.iter().map(|&k| values[k].max(0.0)).collect();
    let axes = order
        .iter()
        .map(|&k| {
            let mut v: Vec<f64> = (0..d).map(|i| vectors[(i, k)]).collect();
            let big = v
                .iter()
                .copied()
                .fold(0.0_f64, |m, x| if x.abs() > m.abs() { x } else { m });
            if big < 0.0 {
                v.iter_mut().for_each(|x| *x = -*x);
            }
            v
        })
        .collect();
    Ok((eigenvalues, axes))
}

impl PcaLatent {
    /// PCA of the centered rows `y` with `q` components; `floor` bounds the
    /// residual variance (and the whitening scales) from below.
    pub(super) fn fit(y: &[Vec<f64>], q: usize, floor: f64) -> Result<PcaLatent, LatentError> {
        let (eigenvalues, axes) = principal_axes(y)?;
        let d = eigenvalues.len();
        let rest = &eigenvalues[q..];
        let noise = if rest.is_empty() {
            floor
        } else {
            (rest.iter().sum::<f64>() / rest.len() as f64).max(floor)
        };
        debug_assert!(d >= q);
        Ok(PcaLatent {
            components: axes.into_iter().take(q).collect(),
            eigenvalues,
            noise_variance: noise,
        })
    }

    /// The whitening scale √λ_q of component q (λ floored by the residual variance).
    fn scale(&self, k: usize) -> f64 {
        self.eigenvalues[k].max(self.noise_variance).sqrt()
    }

    /// Whitened coordinates of a standardized weight vector.
    pub(super) fn encode(&self, y: &[f64]) -> Vec<f64> {
        self.components
            .iter()
            .enumerate()
            .map(|(k, v)| v.iter().zip(y).map(|(a, b)| a * b).sum::<f64>() / self.scale(k))
            .collect()
    }

    /// Standardized weights and their residual variance at a latent point.
    pub(super) fn decode(&self, x: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let d = self.eigenvalues.len();
        let mut y = vec![0.0; d];
        for (k, v) in self.components.iter().enumerate() {
            let c = x[k] * self.scale(k);
            y.iter_mut().zip(v).for_each(|(a, b)| *a += c * b);
        }
        (y, vec![self.noise_variance; d])
    }

    /// Probabilistic-PCA log-likelihood of the N training rows:
    /// −N/2 (D ln 2π + Σ_{q} ln λ_q + (D−Q) ln σ² + Q + Σ_{j>Q} λ_j / σ²).
    pub(super) fn log_likelihood(&self, n: usize) -> f64 {
        let (d, q) = (self.eigenvalues.len(), self.components.len());
        let kept: f64 = (0..q).map(|k| self.scale(k).powi(2).ln()).sum();
        let rest: f64 = self.eigenvalues[q..].iter().sum::<f64>() / self.noise_variance;
        let trace: f64 = (0..q)
            .map(|k| self.eigenvalues[k] / self.scale(k).powi(2))
            .sum();
        -0.5 * n as f64
            * (d as f64 * (2.0 * std::f64::consts::PI).ln()
                + kept
                + (d - q) as f64 * self.noise_variance.ln()
                + trace
                + rest)
    }

    /// Share of the total variance of each of the D components.
    pub(super) fn explained_variance_ratio(&self) -> Vec<f64> {
        let total: f64 = self.eigenvalues.iter().sum();
        self.eigenvalues
            .iter()
            .map(|l| if total > 0.0 { l / total } else { 0.0 })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::super::{LatentKind, LatentModel, LatentSettings, Scaler};
    use super::PcaLatent;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// N points on a rank-2 linear map of D = 6 plus small isotropic noise.
    fn rank_two(n: usize, noise: f64, rng: &mut ChaCha8Rng) -> Vec<Vec<f64>> {
        let a = [
            [1.0, 0.5, -0.3, 2.0, 0.0, 1.0],
            [0.0, 1.0, 1.0, -0.5, 0.7, 0.2],
        ];
        (0..n)
            .map(|_| {
                let z: [f64; 2] = [
                    3.0 * rng.sample::<f64, _>(StandardNormal),
                    rng.sample(StandardNormal),
                ];
                (0..6)
                    .map(|j| {
                        5.0 + z[0] * a[0][j]
                            + z[1] * a[1][j]
                            + noise * rng.sample::<f64, _>(StandardNormal)
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn explained_variance_and_round_trip() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let w = rank_two(200, 1e-3, &mut rng);
        let ctx = vec![vec![]; 200];
        for standardize in [true, false] {
            let mut s = LatentSettings::new(LatentKind::Pca, 2);
            s.standardize = standardize;
            s.noise_floor = 1e-9;
            let m = LatentModel::fit(&s, &w, &ctx, &mut rng, &mut |_, _| true).unwrap();
            let r = m.explained_variance_ratio().unwrap();
            assert_eq!(r.len(), 6);
            assert!((r.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!(r.windows(2).all(|p| p[0] >= p[1]));
            assert!(r[0] + r[1] > 1.0 - 1e-5, "{r:?}");
            assert!(
                r[0] > 0.5,
                "the first axis carries the larger spread: {r:?}"
            );
            // Latent points are whitened.
            let pts = m.latent_points();
            for k in 0..2 {
                let var = pts.iter().map(|p| p[k] * p[k]).sum::<f64>() / 200.0;
                assert!((var - 1.0).abs() < 1e-6, "{var}");
            }
            // Decode(encode(w)) ≈ w (noise 1e-3), encode(decode(x)) = x exactly.
            assert!(
                m.reconstruction_rmse() < 3e-3,
                "{}",
                m.reconstruction_rmse()
            );
            let back = m
                .encode(&m.decode(&[0.3, -1.2], &[]).unwrap().mean, &[])
                .unwrap();
            assert!((back[0] - 0.3).abs() < 1e-10 && (back[1] + 1.2).abs() < 1e-10);
            assert_eq!(m.iterations(), 0);
            assert!(m.ard_relevance().is_none());
        }
    }

    #[test]
    fn log_likelihood_matches_direct_gaussian_density() {
        // PPCA: rows ~ N(0, C), C = V (Λ_Q − σ²) Vᵀ + σ² I in standardized units.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let w = rank_two(50, 0.3, &mut rng);
        let m = LatentModel::fit(
            &LatentSettings::new(LatentKind::Pca, 2),
            &w,
            &vec![vec![]; 50],
            &mut rng,
            &mut |_, _| true,
        )
        .unwrap();
        let d = 6;
        let scaler = Scaler::fit(&w, d, true);
        let y: Vec<Vec<f64>> = w.iter().map(|row| scaler.apply(row)).collect();
        let p = PcaLatent::fit(&y, 2, 1e-3).unwrap();
        let s2 = p.noise_variance;
        let c = faer::Mat::from_fn(d, d, |i, j| {
            let mut v = if i == j { s2 } else { 0.0 };
            for (k, comp) in p.components.iter().enumerate() {
                v += (p.eigenvalues[k] - s2) * comp[i] * comp[j];
            }
            v
        });
        let (l, _) = crate::linalg::jittered_cholesky(c.as_ref()).unwrap();
        let logdet = crate::linalg::log_det_from_cholesky(l.as_ref());
        let mut ll = 0.0;
        for row in &w {
            let y = faer::Mat::from_fn(d, 1, |i, _| scaler.apply(row)[i]);
            let sol = crate::linalg::cholesky_solve(l.as_ref(), y.as_ref()).unwrap();
            let quad: f64 = (0..d).map(|i| y[(i, 0)] * sol[(i, 0)]).sum();
            ll += -0.5 * (d as f64 * (2.0 * std::f64::consts::PI).ln() + logdet + quad);
        }
        assert!(
            (ll - m.log_likelihood()).abs() < 1e-8 * ll.abs(),
            "{ll} vs {}",
            m.log_likelihood()
        );
    }
}
