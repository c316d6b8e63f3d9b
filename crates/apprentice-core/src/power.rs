//! `power`: episodic PoWER (Kober & Peters, "Policy search for motor primitives
//! in robotics"), a reward-weighted exploration optimiser.
//!
//! Trials are drawn θ_k = θ + ε_k, ε_k ~ N(0, diag σ²). Every
//! `samples_per_update` tells the mean moves to the return-weighted average of
//! the exploration of the `best` best rollouts of the whole run (PoWER's
//! importance sampling: the service hands the update the best completed trials
//! by reward, whatever generation drew them):
//!
//! θ ← θ + Σ_k R_k (θ_k − θ) / Σ_k R_k, per coordinate,
//!
//! with ε relative to the *current* mean. With `adapt_variance` the variance
//! becomes σ²_i ← Σ_k R_k (θ_ki − θ_i)² / Σ_k R_k over the `variance_best` best
//! rollouts (ε again relative to the mean before the update, as in Kober's
//! sample code), clamped to `variance_bounds` times the start variance.
//!
//! PoWER needs positive returns R. `reward_transform` maps the told rewards r:
//! `none` uses them as they are (a tell of r ≤ 0 is refused), `exp` uses
//! R = exp(scale · r) — exp(−λ·cost) for a reward that is a negative cost —
//! and `min-max` uses R = (r − min r) / (max r − min r) over the rollouts of the
//! update. Both transforms are computed from the rollouts the update reads, so
//! `exp` is evaluated as exp(scale · (r − max r)), which changes every R by the
//! same factor and so leaves the update unchanged while never overflowing.
//!
//! Context: the search distribution is context-free. The thesis runs one PoWER
//! per target motion; a run is the same here: one run per context (target), and
//! the contexts of its trials are recorded but not used by the update.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::budget::{Cancel, Cancelled, Cost, StepKind};
use crate::es::start::{start_diagonal, Sigma, StartSettings};
use crate::es::{Sample, SamplePool, Telemetry};
use crate::kind::{fields_of, Family, KindSettings, KindState, SamplingOptimizer, UpdateRule};
use crate::linalg::LinalgError;
use crate::settings::{from_value_strict, SettingError};
use crate::space::StartData;

/// Default number of best rollouts the mean update reads (Kober's sample code).
pub const DEFAULT_BEST: usize = 10;
/// Default number of best rollouts the adaptive variance reads (Kober's sample code).
pub const DEFAULT_VARIANCE_BEST: usize = 100;
/// Default clamp of the adaptive variance, relative to the start variance
/// (Kober's sample code: between 0.1 and 10 times the start variance).
pub const DEFAULT_VARIANCE_BOUNDS: [f64; 2] = [0.1, 10.0];
/// Largest `best`, `variance_best` and `samples_per_update` accepted: an update
/// reads at most this many trials.
pub const MAX_ROLLOUTS: usize = 10_000;

/// How told rewards become the positive returns PoWER weights with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum RewardTransform {
    /// R = r; every told reward must be positive. (Struct variants, so that
    /// unknown keys beside `kind` are refused.)
    None {},
    /// R = exp(scale · r), i.e. exp(−scale · cost) for r = −cost.
    Exp {
        /// The scale λ (> 0).
        #[serde(default = "default_scale")]
        scale: f64,
    },
    /// R = (r − min r) / (max r − min r) over the rollouts of the update (all 1
    /// when they are equal).
    MinMax {},
}

impl Default for RewardTransform {
    fn default() -> Self {
        RewardTransform::None {}
    }
}

fn default_scale() -> f64 {
    1.0
}

impl RewardTransform {
    /// The returns of `rewards` (all finite); `None` when they cannot weight an
    /// update (a non-positive reward without a transform, or all zero weight).
    pub fn returns(&self, rewards: &[f64]) -> Option<Vec<f64>> {
        let max = rewards.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let min = rewards.iter().copied().fold(f64::INFINITY, f64::min);
        let returns: Vec<f64> = match self {
            RewardTransform::None {} if min <= 0.0 => return None,
            RewardTransform::None {} => rewards.to_vec(),
            RewardTransform::Exp { scale } => {
                rewards.iter().map(|r| (scale * (r - max)).exp()).collect()
            }
            RewardTransform::MinMax {} if max > min => {
                rewards.iter().map(|r| (r - min) / (max - min)).collect()
            }
            RewardTransform::MinMax {} => vec![1.0; rewards.len()],
        };
        let total: f64 = returns.iter().sum();
        (total > 0.0 && total.is_finite()).then_some(returns)
    }
}

fn default_best() -> usize {
    DEFAULT_BEST
}

fn default_samples_per_update() -> usize {
    1
}

fn default_variance_best() -> usize {
    DEFAULT_VARIANCE_BEST
}

fn default_variance_bounds() -> [f64; 2] {
    DEFAULT_VARIANCE_BOUNDS
}

/// Settings of `power`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PowerSettings {
    /// Best rollouts of the run the mean update reads (L, ≥ 1).
    #[serde(default = "default_best")]
    pub best: usize,
    /// Tells between updates (1 = the original algorithm).
    #[serde(default = "default_samples_per_update")]
    pub samples_per_update: usize,
    /// How rewards become positive returns.
    #[serde(default)]
    pub reward_transform: RewardTransform,
    /// Adapt the per-coordinate exploration variance from the best rollouts.
    #[serde(default)]
    pub adapt_variance: bool,
    /// Best rollouts the adaptive variance reads (≥ 2).
    #[serde(default = "default_variance_best")]
    pub variance_best: usize,
    /// Clamp [lo, hi] of the adaptive variance relative to the start variance
    /// (0 < lo ≤ 1 ≤ hi).
    #[serde(default = "default_variance_bounds")]
    pub variance_bounds: [f64; 2],
    /// Start mean (length D); otherwise the demonstrations' mean, the bounds'
    /// centre or zero.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean: Option<Vec<f64>>,
    /// Start σ, one number or one per parameter; otherwise from the
    /// demonstrations, a quarter of the bounds' range, or 1.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sigma: Option<Sigma>,
}

impl PowerSettings {
    /// Checks every setting, naming the first offending field.
    pub fn validate(&self) -> Result<(), SettingError> {
        let in_range = |field: &str, value: usize, min: usize| {
            if (min..=MAX_ROLLOUTS).contains(&value) {
                Ok(())
            } else {
                Err(SettingError::new(
                    field,
                    format!("must be between {min} and {MAX_ROLLOUTS}"),
                ))
            }
        };
        in_range("best", self.best, 1)?;
        in_range("samples_per_update", self.samples_per_update, 1)?;
        in_range("variance_best", self.variance_best, 2)?;
        if let RewardTransform::Exp { scale } = self.reward_transform {
            if !(scale.is_finite() && scale > 0.0) {
                return Err(SettingError::new(
                    "reward_transform.scale",
                    "must be positive and finite",
                ));
            }
        }
        let [lo, hi] = self.variance_bounds;
        if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= 1.0 && hi >= 1.0) {
            return Err(SettingError::new(
                "variance_bounds",
                "must be [lo, hi] with 0 < lo <= 1 <= hi, both finite",
            ));
        }
        if let Some(mean) = &self.mean {
            if mean.iter().any(|m| !m.is_finite()) {
                return Err(SettingError::new("mean", "must be finite"));
            }
        }
        Ok(())
    }

    /// The trials an update reads: the best `best` (or `variance_best` when the
    /// variance adapts) of the run.
    fn pool_size(&self) -> usize {
        match self.adapt_variance {
            true => self.best.max(self.variance_best),
            false => self.best,
        }
    }
}

/// State of a `power` run: its settings, the search distribution
/// N(mean, diag variance) and the start variance the adaptive variance is
/// clamped relative to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PowerState {
    /// Settings of the run.
    pub settings: PowerSettings,
    /// Current mean θ.
    pub mean: Vec<f64>,
    /// Current per-coordinate exploration variance σ².
    pub variance: Vec<f64>,
    /// Start variance.
    pub start_variance: Vec<f64>,
    /// Updates so far.
    pub generation: i64,
    /// Telemetry of the last update.
    pub last: Option<Telemetry>,
}

impl KindSettings for PowerSettings {
    type State = PowerState;

    fn parse(_kind: &'static str, object: Map<String, Value>) -> Result<Self, SettingError> {
        let settings: PowerSettings = from_value_strict(Value::Object(object))?;
        settings.validate()?;
        Ok(settings)
    }

    fn kind(&self) -> &'static str {
        "power"
    }

    fn fields(&self) -> Map<String, Value> {
        fields_of(self)
    }

    fn costs(&self, data: &StartData<'_>) -> Vec<Cost> {
        let d = data.parameter_dim as f64;
        let n = data.demonstrations.len() as f64;
        let pool = self.pool_size() as f64;
        // Start: the demonstrations' column means and variances (N·D). Update:
        // the pool's rows, their ranking and two weighted passes over them.
        vec![Cost {
            subject: format!("a power run on {d} parameters"),
            field: "",
            working_numbers: n * d + pool * d + 6.0 * d,
            stored_numbers: 5.0 * d,
            flops: (4.0 * n * d).max(pool * (4.0 * d + pool.log2().max(1.0))),
            step: StepKind::Request,
            way_out: "use fewer parameters, or smaller best and variance_best",
        }]
    }

    fn start(&self, data: &StartData<'_>) -> Result<PowerState, SettingError> {
        // Context-free and diagonal: the ES start's mean and variances without
        // a D × D covariance (explicit mean and σ, the demonstrations, the
        // bounds, or the origin).
        let start = StartSettings {
            mean: self.mean.clone(),
            sigma: self.sigma.clone(),
        };
        let (mean, variance) = start_diagonal(&start, data)?;
        Ok(PowerState {
            settings: self.clone(),
            mean,
            start_variance: variance.clone(),
            variance,
            generation: 0,
            last: None,
        })
    }
}

/// The return-weighted average of the exploration per coordinate:
/// Σ_k R_k g(θ_ki − mean_i) / Σ_k R_k with g = identity or square.
fn weighted_average(samples: &[&Sample], returns: &[f64], mean: &[f64], square: bool) -> Vec<f64> {
    let total: f64 = returns.iter().sum();
    (0..mean.len())
        .map(|i| {
            samples
                .iter()
                .zip(returns)
                .map(|(s, r)| {
                    let e = s.theta[i] - mean[i];
                    r * if square { e * e } else { e }
                })
                .sum::<f64>()
                / total
        })
        .collect()
}

/// KL(N(m1, diag v1) ‖ N(m0, diag v0)).
fn diagonal_kl(m1: &[f64], v1: &[f64], m0: &[f64], v0: &[f64]) -> f64 {
    (0..m1.len())
        .map(|i| {
            0.5 * (v1[i] / v0[i] + (m1[i] - m0[i]).powi(2) / v0[i] - 1.0 + (v0[i] / v1[i]).ln())
        })
        .sum()
}

impl PowerState {
    /// One PoWER update from told samples (any order; the best are picked here).
    pub fn update(&mut self, samples: &[Sample]) -> Telemetry {
        let mut ranked: Vec<&Sample> = samples
            .iter()
            .filter(|s| s.theta.len() == self.mean.len())
            .collect();
        ranked.sort_by(|a, b| b.reward.total_cmp(&a.reward));
        let best = &ranked[..ranked.len().min(self.settings.best)];
        let kept = |reason: &str| Telemetry {
            generation: self.generation,
            kept_old_policy: Some(reason.to_owned()),
            ..self.telemetry_of(&self.variance, None)
        };
        let rewards = |set: &[&Sample]| set.iter().map(|s| s.reward).collect::<Vec<f64>>();
        let Some(returns) = (!best.is_empty())
            .then(|| self.settings.reward_transform.returns(&rewards(best)))
            .flatten()
        else {
            let telemetry = kept("the rewards give no positive return");
            self.last = Some(telemetry.clone());
            return telemetry;
        };
        let step = weighted_average(best, &returns, &self.mean, false);
        let mean: Vec<f64> = self.mean.iter().zip(&step).map(|(m, s)| m + s).collect();
        let mut variance = self.variance.clone();
        if self.settings.adapt_variance {
            let pool = &ranked[..ranked.len().min(self.settings.variance_best)];
            if pool.len() >= 2 {
                if let Some(returns) = self.settings.reward_transform.returns(&rewards(pool)) {
                    let [lo, hi] = self.settings.variance_bounds;
                    variance = weighted_average(pool, &returns, &self.mean, true)
                        .iter()
                        .zip(&self.start_variance)
                        .map(|(v, v0)| v.clamp(lo * v0, hi * v0))
                        .collect();
                }
            }
        }
        if mean.iter().chain(&variance).any(|v| !v.is_finite()) {
            let telemetry = kept("the update is not finite");
            self.last = Some(telemetry.clone());
            return telemetry;
        }
        let kl = diagonal_kl(&mean, &variance, &self.mean, &self.variance);
        self.generation += 1;
        let telemetry = self.telemetry_of(&variance, Some(kl));
        self.mean = mean;
        self.variance = variance;
        self.last = Some(telemetry.clone());
        telemetry
    }

    /// Telemetry of a distribution with `variance` at the current generation.
    fn telemetry_of(&self, variance: &[f64], kl: Option<f64>) -> Telemetry {
        let entropy = variance
            .iter()
            .map(|v| 0.5 * (2.0 * std::f64::consts::PI * std::f64::consts::E * v).ln())
            .sum();
        let (lo, hi) = variance
            .iter()
            .fold((f64::INFINITY, 0.0_f64), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        Telemetry {
            generation: self.generation,
            kl,
            entropy: Some(entropy),
            condition_number: (lo > 0.0).then(|| hi / lo),
            ..Telemetry::default()
        }
    }
}

impl KindState for PowerState {
    const FAMILY: Family = Family::Sampling;

    fn generation(&self) -> i64 {
        self.generation
    }

    fn sampling(&self) -> Option<&dyn SamplingOptimizer> {
        Some(self)
    }

    fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer> {
        Some(self)
    }
}

impl SamplingOptimizer for PowerState {
    fn sample(&self, _context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        Ok(self
            .mean
            .iter()
            .zip(&self.variance)
            .map(|(m, v)| m + v.sqrt() * rng.sample::<f64, _>(StandardNormal))
            .collect())
    }

    fn update_rule(&self) -> Option<UpdateRule> {
        Some(UpdateRule {
            samples_needed: self.settings.samples_per_update,
            pool: SamplePool::Best(self.settings.pool_size()),
        })
    }

    fn update(
        &mut self,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Option<Telemetry>, Cancelled> {
        // One pass over at most `MAX_ROLLOUTS` rows: nothing to interrupt
        // within it, but a request already gone is not worth the update.
        cancel.check()?;
        Ok(Some(PowerState::update(self, samples)))
    }

    fn telemetry(&self) -> Option<&Telemetry> {
        self.last.as_ref()
    }

    fn greedy(&self, _context: &[f64]) -> Option<Vec<f64>> {
        Some(self.mean.clone())
    }

    fn reward_error(&self, reward: f64) -> Option<String> {
        (matches!(self.settings.reward_transform, RewardTransform::None {}) && reward <= 0.0).then(
            || {
                "must be positive for a power run with reward_transform none (use exp or min-max)"
                    .to_owned()
            },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optimizer::{OptimizerSettings, OptimizerState};
    use crate::space::SearchBox;
    use serde_json::json;

    fn told(state: &mut OptimizerState, samples: &[Sample]) -> Option<Telemetry> {
        state
            .update(samples, &Cancel::new())
            .expect("not cancelled")
    }

    static NO_CONTEXT: SearchBox = SearchBox {
        lower: Vec::new(),
        upper: Vec::new(),
    };

    fn data(parameter_dim: usize) -> StartData<'static> {
        StartData {
            parameter_dim,
            context_dim: 0,
            bounds: None,
            context_box: &NO_CONTEXT,
            demonstrations: &[],
            start_from: None,
            seed: 1,
        }
    }

    fn start(settings: Value, parameter_dim: usize) -> OptimizerState {
        let settings = OptimizerSettings::parse(&settings).unwrap();
        OptimizerState::start(&settings, &data(parameter_dim)).unwrap()
    }

    fn power(state: &OptimizerState) -> &PowerState {
        match state {
            OptimizerState::Power(p) => p,
            other => panic!("not power: {other:?}"),
        }
    }

    fn sample(theta: Vec<f64>, reward: f64) -> Sample {
        Sample {
            context: Vec::new(),
            theta,
            reward,
            generation: 0,
        }
    }

    #[test]
    fn the_update_matches_a_hand_computed_case() {
        // Mean (1, −1); rollouts θ = (2, −1) R = 3, (0, 1) R = 1, (5, 5) R = 0.5
        // (dropped: best = 2). ε = (1, 0) and (−1, 2):
        // Δ = (3·1 + 1·(−1), 3·0 + 1·2) / 4 = (0.5, 0.5) → mean (1.5, −0.5).
        // Adaptive variance over all three (variance_best = 3), ε relative to
        // the old mean: ε² = (1, 0), (1, 4), (16, 36);
        // σ² = (3·1 + 1·1 + 0.5·16, 3·0 + 1·4 + 0.5·36) / 4.5 = (12/4.5, 22/4.5),
        // clamped to [0.1, 10] × start σ² = 0.25 → (2.5, 2.5).
        let mut state = start(
            json!({"kind": "power", "best": 2, "mean": [1.0, -1.0], "sigma": 0.5,
                   "adapt_variance": true, "variance_best": 3}),
            2,
        );
        let samples = vec![
            sample(vec![0.0, 1.0], 1.0),
            sample(vec![5.0, 5.0], 0.5),
            sample(vec![2.0, -1.0], 3.0),
        ];
        let telemetry = told(&mut state, &samples).unwrap();
        let p = power(&state);
        assert_eq!(p.mean, vec![1.5, -0.5]);
        assert_eq!(p.variance, vec![2.5, 2.5]);
        assert_eq!(p.generation, 1);
        assert_eq!(telemetry.generation, 1);
        // Unclamped with wide bounds: exactly 12/4.5 and 22/4.5.
        let mut wide = start(
            json!({"kind": "power", "best": 2, "mean": [1.0, -1.0], "sigma": 1.0,
                   "adapt_variance": true, "variance_best": 3, "variance_bounds": [0.01, 100.0]}),
            2,
        );
        told(&mut wide, &samples);
        let v = &power(&wide).variance;
        assert!((v[0] - 12.0 / 4.5).abs() < 1e-12 && (v[1] - 22.0 / 4.5).abs() < 1e-12);
        // KL(new ‖ old) of the first update, by hand: 0.5 Σ (v1/v0 + Δ²/v0 − 1 + ln(v0/v1)).
        let kl = 2.0 * 0.5 * (2.5 / 0.25 + 0.25 / 0.25 - 1.0 + (0.25_f64 / 2.5).ln());
        assert!((telemetry.kl.unwrap() - kl).abs() < 1e-12);
    }

    #[test]
    fn reward_transforms_make_returns_positive() {
        let rewards = [-3.0, -1.0, -2.0];
        assert_eq!(RewardTransform::None {}.returns(&rewards), None);
        assert_eq!(
            RewardTransform::None {}.returns(&[2.0, 1.0]),
            Some(vec![2.0, 1.0])
        );
        let exp = RewardTransform::Exp { scale: 2.0 }
            .returns(&rewards)
            .unwrap();
        // exp(2 r) up to the common factor exp(−2 max r).
        for (r, e) in rewards.iter().zip(&exp) {
            assert!((e - (2.0 * (r + 1.0)).exp()).abs() < 1e-15);
        }
        assert_eq!(
            RewardTransform::MinMax {}.returns(&rewards),
            Some(vec![0.0, 1.0, 0.5])
        );
        assert_eq!(
            RewardTransform::MinMax {}.returns(&[4.0, 4.0]),
            Some(vec![1.0, 1.0])
        );
        // The shift keeps huge rewards finite: the update equals exp(λr)
        // weighting, which would overflow here.
        let big = RewardTransform::Exp { scale: 1.0 }
            .returns(&[1000.0, 999.0])
            .unwrap();
        assert_eq!(big[0], 1.0);
        assert!((big[1] - (-1.0_f64).exp()).abs() < 1e-15);
    }

    #[test]
    fn a_transform_moves_the_mean_towards_the_best_of_negative_rewards() {
        let mut state = start(
            json!({"kind": "power", "mean": [0.0], "reward_transform": {"kind": "exp", "scale": 1.0}}),
            1,
        );
        told(
            &mut state,
            &[sample(vec![1.0], -0.0), sample(vec![-1.0], -1.0)],
        );
        // (1·1 + e⁻¹·(−1)) / (1 + e⁻¹)
        let e = (-1.0_f64).exp();
        assert!((power(&state).mean[0] - (1.0 - e) / (1.0 + e)).abs() < 1e-15);
        assert_eq!(state.reward_error(-5.0), None);
        let plain = start(json!({"kind": "power", "mean": [0.0]}), 1);
        assert!(plain.reward_error(0.0).is_some());
        assert!(plain.reward_error(1e-9).is_none());
        // Non-positive rewards reaching an untransformed update keep the policy.
        let mut plain = plain;
        let t = told(&mut plain, &[sample(vec![1.0], -1.0)]).unwrap();
        assert!(t.kept_old_policy.is_some());
        assert_eq!(power(&plain).mean, vec![0.0]);
        assert_eq!(power(&plain).generation, 0);
    }

    #[test]
    fn every_setting_is_validated_with_its_field() {
        for (settings, field) in [
            (json!({"kind": "power", "best": 0}), "best"),
            (json!({"kind": "power", "best": 10001}), "best"),
            (json!({"kind": "power", "best": -1}), "best"),
            (
                json!({"kind": "power", "samples_per_update": 0}),
                "samples_per_update",
            ),
            (
                json!({"kind": "power", "variance_best": 1}),
                "variance_best",
            ),
            (
                json!({"kind": "power", "variance_bounds": [0.0, 10.0]}),
                "variance_bounds",
            ),
            (
                json!({"kind": "power", "variance_bounds": [2.0, 10.0]}),
                "variance_bounds",
            ),
            (
                json!({"kind": "power", "variance_bounds": [0.1, 0.5]}),
                "variance_bounds",
            ),
            (
                json!({"kind": "power", "variance_bounds": [0.1]}),
                "variance_bounds",
            ),
            (
                json!({"kind": "power", "adapt_variance": "yes"}),
                "adapt_variance",
            ),
            (
                json!({"kind": "power", "reward_transform": {"kind": "exp", "scale": 0.0}}),
                "reward_transform.scale",
            ),
            (
                json!({"kind": "power", "reward_transform": {"kind": "exp", "scale": -1.0}}),
                "reward_transform.scale",
            ),
            (
                json!({"kind": "power", "reward_transform": {"kind": "square"}}),
                "reward_transform.kind",
            ),
            (
                json!({"kind": "power", "reward_transform": {"kind": "min-max", "scale": 1}}),
                "reward_transform.scale",
            ),
            (json!({"kind": "power", "mean": [1.0, "a"]}), "mean[1]"),
            (json!({"kind": "power", "sigma": "wide"}), "sigma"),
            (json!({"kind": "power", "pool_size": 3}), "pool_size"),
        ] {
            let err = OptimizerSettings::parse(&settings).unwrap_err();
            assert_eq!(err.field, field, "{settings}: {err:?}");
        }
        // Dimension checks happen at start, against the task.
        for (settings, field) in [
            (json!({"kind": "power", "mean": [1.0]}), "mean"),
            (json!({"kind": "power", "sigma": [1.0, 2.0, 3.0]}), "sigma"),
            (json!({"kind": "power", "sigma": [1.0, -2.0]}), "sigma"),
        ] {
            let parsed = OptimizerSettings::parse(&settings).unwrap();
            let err = OptimizerState::start(&parsed, &data(2)).unwrap_err();
            assert_eq!(err.field, field, "{settings}");
        }
    }

    #[test]
    fn settings_and_state_round_trip_and_asks_are_deterministic() {
        let parsed = OptimizerSettings::parse(&json!({"kind": "power"})).unwrap();
        let resolved = parsed.to_json();
        assert_eq!(
            resolved,
            json!({"kind": "power", "best": 10, "samples_per_update": 1,
                   "reward_transform": {"kind": "none"}, "adapt_variance": false,
                   "variance_best": 100, "variance_bounds": [0.1, 10.0]})
        );
        assert_eq!(OptimizerSettings::parse(&resolved).unwrap(), parsed);
        let mut state = start(
            json!({"kind": "power", "adapt_variance": true, "variance_best": 3,
                   "reward_transform": {"kind": "min-max"}}),
            3,
        );
        let samples: Vec<Sample> = (1..=4)
            .map(|n| sample(state.ask(9, n, &[]).unwrap().weights, -(n as f64)))
            .collect();
        assert_eq!(state.ask(9, 1, &[]), state.ask(9, 1, &[]));
        assert_ne!(state.ask(9, 1, &[]), state.ask(9, 2, &[]));
        told(&mut state, &samples);
        let text = serde_json::to_string(&state).unwrap();
        assert_eq!(
            serde_json::from_str::<OptimizerState>(&text).unwrap(),
            state
        );
        assert_eq!(serde_json::to_value(&state).unwrap()["kind"], "power");
        assert_eq!(
            state.update_rule().unwrap().pool,
            SamplePool::Best(DEFAULT_BEST.max(3))
        );
        assert_eq!(state.greedy(&[0.3]), Some(power(&state).mean.clone()));
    }

    #[test]
    fn starts_from_the_demonstrations_mean_ignoring_their_contexts() {
        let demonstrations = vec![(vec![0.0], vec![1.0, 4.0]), (vec![1.0], vec![3.0, 4.0])];
        let data = StartData {
            context_dim: 1,
            demonstrations: &demonstrations,
            ..data(2)
        };
        let settings = OptimizerSettings::parse(&json!({"kind": "power"})).unwrap();
        let state = OptimizerState::start(&settings, &data).unwrap();
        let p = power(&state);
        // Up to the ES start fit's relative ridge of 1e-6.
        assert!((p.mean[0] - 2.0).abs() < 1e-5 && (p.mean[1] - 4.0).abs() < 1e-5);
        assert!(p.variance[0] > 0.5 && p.variance[1] > 0.0);
        assert_eq!(state.greedy(&[0.0]), state.greedy(&[1.0]));
    }

    /// Kober's 1-D toy (his PoWER sample code): a DMP in the form of Schaal's
    /// `dcp.m` (α_z = 25, β_z = α_z/4, α_x = α_z/3, 10 kernels, τ = 0.5 for a
    /// 1 s episode, Euler steps of 5 ms, 201 steps) from 0 to the goal 1; the
    /// return is the mean of exp(−|1 − y|) over the steps.
    fn kober_return(w: &[f64]) -> f64 {
        let (alpha_z, beta_z, alpha_x, tau, dt, steps) =
            (25.0, 25.0 / 4.0, 25.0 / 3.0, 0.5, 0.005, 201);
        let n = w.len();
        let centres: Vec<f64> = (0..n)
            .map(|i| (-alpha_x * 0.5 * i as f64 / (n - 1) as f64).exp())
            .collect();
        let mut widths: Vec<f64> = centres
            .windows(2)
            .map(|c| 1.0 / ((c[1] - c[0]) * 0.55).powi(2))
            .collect();
        widths.push(widths[n - 2]);
        let (mut x, mut y, mut z, mut total) = (1.0_f64, 0.0_f64, 0.0_f64, 0.0);
        for _ in 0..steps {
            let psi: Vec<f64> = centres
                .iter()
                .zip(&widths)
                .map(|(c, h)| (-0.5 * (x - c).powi(2) * h).exp())
                .collect();
            let f = x * psi.iter().zip(w).map(|(p, w)| p * w).sum::<f64>()
                / psi.iter().map(|p| p + 1e-10).sum::<f64>();
            let xd = -alpha_x * x * tau;
            let zd = (alpha_z * (beta_z * (1.0 - y) - z) + f) * tau;
            let yd = z * tau;
            x += xd * dt;
            z += zd * dt;
            y += yd * dt;
            total += (-(1.0 - y).abs()).exp();
        }
        total / steps as f64
    }

    /// Runs Kober's protocol: start at zero weights with variance 4000, one
    /// rollout per update, importance sampling from the 10 best; returns the
    /// greedy return after `iterations` updates and after 100.
    fn kober_run(adapt_variance: bool, seed: u64, iterations: u64) -> (f64, f64) {
        let mut state = start(
            json!({"kind": "power", "mean": vec![0.0; 10], "sigma": 4000.0_f64.sqrt(),
                   "adapt_variance": adapt_variance}),
            10,
        );
        let pool = match state.update_rule().unwrap().pool {
            SamplePool::Best(n) => n,
            other => panic!("{other:?}"),
        };
        let mut history: Vec<Sample> = Vec::new();
        let mut at_100 = 0.0;
        for number in 1..=iterations {
            let theta = state.ask(seed, number, &[]).unwrap().weights;
            let reward = kober_return(&theta);
            history.push(sample(theta, reward));
            history.sort_by(|a, b| b.reward.total_cmp(&a.reward));
            history.truncate(pool);
            told(&mut state, &history);
            if number == 100 {
                at_100 = kober_return(&state.greedy(&[]).unwrap());
            }
        }
        (kober_return(&state.greedy(&[]).unwrap()), at_100)
    }

    #[test]
    fn kober_toy_converges_as_his_sample_code_does() {
        // The zero-weight DMP (the start) scores 0.766 on this return.
        let zero = kober_return(&[0.0; 10]);
        assert!((zero - 0.766).abs() < 1e-3, "{zero}");
        // Kober's sample code (adaptive variance, 1000 iterations), run as a
        // NumPy transliteration over 4 seeds for this check, ends at greedy
        // returns 0.910 – 0.944 (mean 0.931); ours must reach the same band
        // (seeds 10 – 19 give 0.910 – 0.945, mean 0.930; fixed variance
        // 0.923 – 0.932), having climbed clearly within 100 rollouts.
        for (adapt, seed) in [(true, 1), (true, 2), (false, 3)] {
            let (last, at_100) = kober_run(adapt, seed, 1000);
            assert!(
                at_100 > zero + 0.05,
                "adapt {adapt} seed {seed}: {at_100} at 100"
            );
            assert!(
                (0.905..0.95).contains(&last),
                "adapt {adapt} seed {seed}: {last}"
            );
        }
    }

    #[test]
    fn the_diagonal_start_is_the_es_start_without_its_covariance() {
        use crate::es::features::FeatureSpec;
        use crate::es::start::{start_policy, StartSettings};
        let demonstrations: Vec<(Vec<f64>, Vec<f64>)> = vec![
            (vec![], vec![1.0, 5.0, 2.0]),
            (vec![], vec![3.0, 5.0, -2.0]),
            (vec![], vec![2.0, 5.0, 0.0]),
        ];
        let bounds = SearchBox {
            lower: vec![-1.0, 0.0, 2.0],
            upper: vec![1.0, 4.0, 6.0],
        };
        let with = |demonstrations, bounds| StartData {
            demonstrations,
            bounds,
            ..data(3)
        };
        for data in [
            with(&demonstrations[..], None),
            with(&[], Some(&bounds)),
            with(&[], None),
        ] {
            for sigma in [None, Some(Sigma::Scalar(0.5))] {
                let start = StartSettings { mean: None, sigma };
                let policy = start_policy(&FeatureSpec::Linear, &start, &data).unwrap();
                let (mean, variance) = start_diagonal(&start, &data).unwrap();
                let cov = policy.covariance_mat();
                // Up to the ES fit's ridge of 1e-6 on the constant feature.
                for i in 0..3 {
                    let (m, v) = (policy.mean(&[])[i], cov[(i, i)]);
                    assert!((m - mean[i]).abs() < 1e-5, "{m} vs {}", mean[i]);
                    assert!((v - variance[i]).abs() < 1e-5, "{v} vs {}", variance[i]);
                }
            }
        }
    }

    #[test]
    fn costs_grow_linearly_and_a_raised_flag_stops_the_update() {
        let settings = OptimizerSettings::parse(&json!({"kind": "power"})).unwrap();
        let cost = |d| settings.costs(&data(d))[0].clone();
        let (small, large) = (cost(1_000), cost(100_000));
        assert!((large.working_numbers / small.working_numbers - 100.0).abs() < 1.0);
        assert!((large.stored_numbers / small.stored_numbers - 100.0).abs() < 1e-9);
        // 100,000 parameters fit the default budget: no D × D anywhere.
        assert!(settings
            .check_budget(&data(100_000), &crate::budget::Budget::default())
            .is_ok());
        let mut state = start(json!({"kind": "power", "mean": [0.0]}), 1);
        let before = state.clone();
        let raised = Cancel::new();
        raised.cancel();
        assert_eq!(
            state.update(&[sample(vec![1.0], 1.0)], &raised),
            Err(Cancelled)
        );
        assert_eq!(state, before);
    }
}
