//! The start distribution of a contextual ES run: an explicit mean and σ, the
//! demonstrations, the task's bounds, or the origin.

use serde::{Deserialize, Serialize};

use super::features::{FeatureMap, FeatureSpec};
use super::policy::LinearGaussianPolicy;
use crate::linalg::LinalgError;
use crate::settings::SettingError;
use crate::space::{StartData, StartFrom};

/// Floor of the start variances fitted to demonstrations, relative to the mean
/// per-parameter variance of the demonstrations (absolute 1e-12 when they agree).
pub const DEMONSTRATION_VARIANCE_FLOOR: f64 = 1e-3;

/// Start standard deviation of ES runs without bounds, demonstrations or `sigma`.
pub const DEFAULT_SIGMA: f64 = 1.0;

/// Start standard deviation of ES runs on bounded tasks, as a fraction of each
/// parameter's range (the box is then ±2σ around its centre).
pub const BOUNDS_SIGMA_FRACTION: f64 = 0.25;

/// The start standard deviation: one number or one per parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Sigma {
    /// The same σ for every parameter.
    Scalar(f64),
    /// One σ per parameter.
    PerParameter(Vec<f64>),
}

/// An explicit start distribution of an ES run (`mean`, `sigma` in its settings).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StartSettings {
    /// Start mean (length D); otherwise from demonstrations, bounds or zero.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<Vec<f64>>,
    /// Start σ; otherwise from demonstrations, bounds or [`DEFAULT_SIGMA`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Sigma>,
}

/// The start policy of an ES run, in the order: explicit mean, demonstrations,
/// bounds, zero (a requested `init` overrides the order).
pub fn start_policy(
    spec: &FeatureSpec,
    start: &StartSettings,
    data: &StartData<'_>,
) -> Result<LinearGaussianPolicy, SettingError> {
    let d = data.parameter_dim;
    let features = FeatureMap::new(spec.clone(), data.context_dim, data.seed)
        .map_err(|e| SettingError::new("policy_features", e.0))?;
    let sigma = match &start.sigma {
        None => None,
        Some(Sigma::Scalar(s)) => Some(vec![*s; d]),
        Some(Sigma::PerParameter(s)) if s.len() == d => Some(s.clone()),
        Some(Sigma::PerParameter(s)) => {
            return Err(SettingError::new(
                "sigma",
                format!("has {} values, expected {d}", s.len()),
            ))
        }
    };
    if let Some(sigma) = &sigma {
        if sigma.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(SettingError::new("sigma", "must be positive and finite"));
        }
    }
    if let Some(mean) = &start.mean {
        if mean.len() != d {
            return Err(SettingError::new(
                "mean",
                format!("has {} values, expected {d}", mean.len()),
            ));
        }
        let sigma = sigma.unwrap_or_else(|| vec![DEFAULT_SIGMA; d]);
        return LinearGaussianPolicy::isotropic(features, mean, &sigma).map_err(too_large);
    }
    let use_demonstrations = match data.start_from {
        Some(StartFrom::Demonstrations) if data.demonstrations.is_empty() => {
            return Err(SettingError::new("init", "the task has no demonstrations"))
        }
        Some(StartFrom::Demonstrations) => true,
        Some(StartFrom::Bounds) if data.bounds.is_none() => {
            return Err(SettingError::new(
                "init",
                "the task has no parameter bounds",
            ))
        }
        Some(StartFrom::Bounds) => false,
        None => !data.demonstrations.is_empty(),
    };
    if use_demonstrations {
        let (contexts, weights): (Vec<Vec<f64>>, Vec<Vec<f64>>) =
            data.demonstrations.iter().cloned().unzip();
        let n = weights.len() as f64;
        let mean_variance = (0..d)
            .map(|j| {
                let m = weights.iter().map(|w| w[j]).sum::<f64>() / n;
                weights.iter().map(|w| (w[j] - m).powi(2)).sum::<f64>() / n
            })
            .sum::<f64>()
            / d as f64;
        let floor = (DEMONSTRATION_VARIANCE_FLOOR * mean_variance).max(1e-12);
        let fitted =
            LinearGaussianPolicy::from_demonstrations(features.clone(), &weights, &contexts, floor)
                .map_err(|e| {
                    SettingError::new("init", format!("cannot fit the demonstrations: {e}"))
                })?;
        return Ok(match sigma {
            // An explicit σ replaces the residual covariance of the demonstrations.
            Some(sigma) => {
                let gain = fitted.gain_mat();
                let cov =
                    faer::Mat::from_fn(d, d, |i, j| if i == j { sigma[i] * sigma[i] } else { 0.0 });
                LinearGaussianPolicy::new(features, gain.as_ref(), cov.as_ref())
            }
            None => fitted,
        });
    }
    let (mean, default_sigma) = match data.bounds {
        Some(bounds) => (
            bounds.centre(),
            bounds
                .lower
                .iter()
                .zip(&bounds.upper)
                .map(|(l, u)| BOUNDS_SIGMA_FRACTION * (u - l))
                .collect(),
        ),
        None => (vec![0.0; d], vec![DEFAULT_SIGMA; d]),
    };
    LinearGaussianPolicy::isotropic(features, &mean, &sigma.unwrap_or(default_sigma))
        .map_err(too_large)
}

/// An allocation that failed at the start as a setting error on the kind (a
/// full covariance of the task's parameters).
fn too_large(error: LinalgError) -> SettingError {
    SettingError::new(
        "kind",
        format!("{error}: the task has too many parameters for a full covariance"),
    )
}
