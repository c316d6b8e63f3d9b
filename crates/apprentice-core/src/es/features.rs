//! Context features φ(s): affine/linear, quadratic and random Fourier features.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use faer::Mat;

/// Which features of the context a policy or value function uses.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum FeatureSpec {
    /// φ(s) = [1, s] (also accepted as `affine`).
    #[serde(alias = "affine")]
    Linear,
    /// φ(s) = [1, s, s_i s_j for i ≤ j].
    Quadratic,
    /// φ(s) = [1, √(2/M) cos(ω_m·s + b_m)], ω_m ~ N(0, I/ℓ²), b_m ~ U(0, 2π).
    RandomFourier {
        /// Number of random features M (≥ 1).
        count: usize,
        /// Length-scale ℓ of the approximated squared-exponential kernel (> 0).
        lengthscale: f64,
    },
}

impl FeatureSpec {
    /// Number of features F for contexts of dimension `context_dim`.
    pub fn dim(&self, context_dim: usize) -> usize {
        let c = context_dim;
        match self {
            FeatureSpec::Linear => 1 + c,
            FeatureSpec::Quadratic => 1 + c + c * (c + 1) / 2,
            FeatureSpec::RandomFourier { count, .. } => 1 + count,
        }
    }
}

/// A feature setting that cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct FeatureError(pub String);

/// A resolved feature map: the spec, the context dimension and, for random
/// Fourier features, the frequencies and phases drawn from the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FeatureMap {
    /// The feature kind.
    pub spec: FeatureSpec,
    /// Context dimension C.
    pub context_dim: usize,
    /// Random Fourier frequencies, M × C row-major (empty otherwise).
    pub frequencies: Vec<f64>,
    /// Random Fourier phases, M (empty otherwise).
    pub phases: Vec<f64>,
}

impl FeatureMap {
    /// Resolves `spec` for contexts of dimension `context_dim`; `seed` draws the
    /// random Fourier frequencies.
    pub fn new(
        spec: FeatureSpec,
        context_dim: usize,
        seed: u64,
    ) -> Result<FeatureMap, FeatureError> {
        let (mut frequencies, mut phases) = (Vec::new(), Vec::new());
        if let FeatureSpec::RandomFourier { count, lengthscale } = spec {
            if count == 0 {
                return Err(FeatureError("count must be at least 1".into()));
            }
            if !(lengthscale.is_finite() && lengthscale > 0.0) {
                return Err(FeatureError("lengthscale must be a positive number".into()));
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            frequencies = (0..count * context_dim)
                .map(|_| rng.sample::<f64, _>(StandardNormal) / lengthscale)
                .collect();
            phases = (0..count)
                .map(|_| rng.random::<f64>() * std::f64::consts::TAU)
                .collect();
        }
        Ok(FeatureMap {
            spec,
            context_dim,
            frequencies,
            phases,
        })
    }

    /// Number of features F.
    pub fn dim(&self) -> usize {
        self.spec.dim(self.context_dim)
    }

    /// φ(s); `context` must have `context_dim` entries.
    pub fn eval(&self, context: &[f64]) -> Vec<f64> {
        debug_assert_eq!(context.len(), self.context_dim);
        let mut phi = Vec::with_capacity(self.dim());
        phi.push(1.0);
        match self.spec {
            FeatureSpec::Linear => phi.extend_from_slice(context),
            FeatureSpec::Quadratic => {
                phi.extend_from_slice(context);
                for i in 0..context.len() {
                    for j in i..context.len() {
                        phi.push(context[i] * context[j]);
                    }
                }
            }
            FeatureSpec::RandomFourier { count, .. } => {
                let scale = (2.0 / count as f64).sqrt();
                for m in 0..count {
                    let omega = &self.frequencies[m * self.context_dim..(m + 1) * self.context_dim];
                    let dot: f64 = omega.iter().zip(context).map(|(w, s)| w * s).sum();
                    phi.push(scale * (dot + self.phases[m]).cos());
                }
            }
        }
        phi
    }

    /// The N × F design matrix of φ over `contexts`.
    pub fn design(&self, contexts: &[Vec<f64>]) -> Mat<f64> {
        let rows: Vec<Vec<f64>> = contexts.iter().map(|s| self.eval(s)).collect();
        Mat::from_fn(rows.len(), self.dim(), |i, j| rows[i][j])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dimensions_and_values() {
        let linear = FeatureMap::new(FeatureSpec::Linear, 2, 0).unwrap();
        assert_eq!(linear.eval(&[2.0, 3.0]), vec![1.0, 2.0, 3.0]);
        let quadratic = FeatureMap::new(FeatureSpec::Quadratic, 2, 0).unwrap();
        assert_eq!(quadratic.dim(), 6);
        assert_eq!(
            quadratic.eval(&[2.0, 3.0]),
            vec![1.0, 2.0, 3.0, 4.0, 6.0, 9.0]
        );
        let none = FeatureMap::new(FeatureSpec::Quadratic, 0, 0).unwrap();
        assert_eq!(none.eval(&[]), vec![1.0]);
        let affine: FeatureSpec = serde_json::from_str(r#"{"kind":"affine"}"#).unwrap();
        assert_eq!(affine, FeatureSpec::Linear);
    }

    #[test]
    fn random_fourier_features_approximate_the_se_kernel() {
        let spec = FeatureSpec::RandomFourier {
            count: 4000,
            lengthscale: 0.7,
        };
        let map = FeatureMap::new(spec.clone(), 2, 9).unwrap();
        assert_eq!(map, FeatureMap::new(spec, 2, 9).unwrap(), "seeded");
        let (a, b) = ([0.1, -0.2], [0.5, 0.3]);
        let (fa, fb) = (map.eval(&a), map.eval(&b));
        let approx: f64 = fa[1..].iter().zip(&fb[1..]).map(|(x, y)| x * y).sum();
        let d2 = (0.4f64).powi(2) + (0.5f64).powi(2);
        let exact = (-d2 / (2.0 * 0.49)).exp();
        // Monte-Carlo error of M = 4000 features is about 1/sqrt(M) ≈ 0.016.
        assert!((approx - exact).abs() < 0.05, "{approx} vs {exact}");
    }

    #[test]
    fn bad_random_fourier_settings_are_refused() {
        let zero = FeatureSpec::RandomFourier {
            count: 0,
            lengthscale: 1.0,
        };
        assert!(FeatureMap::new(zero, 1, 0).is_err());
        let flat = FeatureSpec::RandomFourier {
            count: 3,
            lengthscale: 0.0,
        };
        assert!(FeatureMap::new(flat, 1, 0).is_err());
    }
}
