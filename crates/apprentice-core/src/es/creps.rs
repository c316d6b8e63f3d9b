//! The REPS family: C-REPS, CREPS-CMA and CECER.
//!
//! All three solve the contextual REPS dual over a sliding pool of the most
//! recent samples and fit the new mean gain K by weighted ridge regression; they
//! differ only in the covariance: C-REPS takes the weighted ML estimate S,
//! CREPS-CMA blends it with the old covariance by λ = min(1, φ_eff/p²), CECER
//! blends so that the entropy drops by at most ΔH = α·φ_eff. Every update then
//! checks the achieved mean KL against 1.1 ε (see [`RepsState::update`]).

use std::cell::RefCell;
use std::sync::OnceLock;

use faer::{Mat, MatRef, Side};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::features::{FeatureMap, FeatureSpec};
use super::policy::{KlReference, LinearGaussianPolicy};
use super::{condition_number, EsSettingError, Sample, Telemetry};
use crate::budget::{Cancel, Cancelled};
use crate::lbfgs::{self, CostTolerance, Lbfgs};
use crate::linalg::{self, LinalgError};

/// Lower bound of the temperature η, in units of the pool's reward standard deviation.
const ETA_MIN: f64 = 1e-6;
/// η = ETA_MIN + exp(min(t, LOG_ETA_CAP)): caps η at about 1e6 reward std.
const LOG_ETA_CAP: f64 = 13.8;
/// A warm-start η is clamped into this range so that L-BFGS never starts on a flat slope.
const WARM_ETA: (f64, f64) = (1e-2, 1e2);
/// L-BFGS memory, iteration limit and gradient tolerance of the dual solve.
const LBFGS_MEMORY: usize = 10;
const DUAL_MAX_ITERS: u64 = 200;
const DUAL_TOL_GRAD: f64 = 1e-9;
/// The dual value (normalized rewards, O(1)) stops L-BFGS when it changes by less.
const DUAL_TOL_COST: f64 = 1e-12;
/// Hard bound on dual evaluations (argmin's line search has no iteration limit).
const DUAL_MAX_EVALUATIONS: usize = 2000;
/// Relative ridge of the weighted regression of θ on φ(s) (as `from_demonstrations`).
const RIDGE: f64 = 1e-6;
/// An update is accepted as is when its mean KL is at most KL_SLACK · ε.
const KL_SLACK: f64 = 1.1;
/// Bisection steps of the 1-D searches (interpolation τ, CECER λ).
const BISECTION_STEPS: usize = 60;

/// Which covariance update a REPS-family optimizer uses (chosen by the optimizer kind).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CovarianceUpdate {
    /// C-REPS: Σ = S, the weighted ML covariance.
    Creps,
    /// CREPS-CMA: Σ = (1 − λ)Σ_old + λS with λ = min(1, φ_eff / p²).
    CrepsCma,
    /// CECER: Σ = λΣ_old + (1 − λ)S with the entropy drop capped at ΔH = α·φ_eff.
    Cecer,
}

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_epsilon: f64 = 0.5;
    default_samples_per_update: usize = 25;
    default_pool_size: usize = 250;
    default_policy_features: FeatureSpec = FeatureSpec::Linear;
    default_baseline_features: FeatureSpec = FeatureSpec::Quadratic;
    default_variance_floor: f64 = 1e-8;
    default_cecer_alpha: f64 = 0.01;
}

/// Settings of the REPS family (the optimizer object minus its `kind`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RepsSettings {
    /// KL bound ε of one update (default 0.5, the tetherball study).
    #[serde(default = "default_epsilon")]
    pub epsilon: f64,
    /// Tells per generation, i.e. per update (default 25).
    #[serde(default = "default_samples_per_update")]
    pub samples_per_update: usize,
    /// Most recent samples an update uses (default 250).
    #[serde(default = "default_pool_size")]
    pub pool_size: usize,
    /// Features φ(s) of the policy mean Kφ(s) (default linear, [1, s]).
    #[serde(default = "default_policy_features")]
    pub policy_features: FeatureSpec,
    /// Features of the baseline V(s) = νᵀφ(s) (default quadratic).
    #[serde(default = "default_baseline_features")]
    pub baseline_features: FeatureSpec,
    /// Floor of every variance (diagonal of Σ) after an update (default 1e-8).
    #[serde(default = "default_variance_floor")]
    pub variance_floor: f64,
    /// CECER only: entropy drop per effective sample, ΔH = α·φ_eff (default 0.01, so
    /// the default pool with φ_eff ≈ 25–100 may lose 0.25–1 nat per update, about what
    /// a KL of ε = 0.5 allows for a covariance shrink in a few dimensions).
    #[serde(default = "default_cecer_alpha")]
    pub cecer_alpha: f64,
}

impl Default for RepsSettings {
    fn default() -> Self {
        RepsSettings {
            epsilon: default_epsilon(),
            samples_per_update: default_samples_per_update(),
            pool_size: default_pool_size(),
            policy_features: default_policy_features(),
            baseline_features: default_baseline_features(),
            variance_floor: default_variance_floor(),
            cecer_alpha: default_cecer_alpha(),
        }
    }
}

fn positive(field: &str, value: f64) -> Result<(), EsSettingError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(EsSettingError::new(field, "must be a positive number"))
    }
}

fn check_features(field: &str, spec: &FeatureSpec) -> Result<(), EsSettingError> {
    if let FeatureSpec::RandomFourier { count, lengthscale } = *spec {
        if count == 0 {
            return Err(EsSettingError::new(
                format!("{field}.count"),
                "must be at least 1",
            ));
        }
        positive(&format!("{field}.lengthscale"), lengthscale)?;
    }
    Ok(())
}

impl RepsSettings {
    /// Checks every setting; the error names the offending field.
    pub fn validate(&self) -> Result<(), EsSettingError> {
        positive("epsilon", self.epsilon)?;
        if self.samples_per_update < 2 {
            return Err(EsSettingError::new(
                "samples_per_update",
                "must be at least 2",
            ));
        }
        if self.pool_size < self.samples_per_update {
            return Err(EsSettingError::new(
                "pool_size",
                "must be at least samples_per_update",
            ));
        }
        check_features("policy_features", &self.policy_features)?;
        check_features("baseline_features", &self.baseline_features)?;
        positive("variance_floor", self.variance_floor)?;
        positive("cecer_alpha", self.cecer_alpha)
    }
}

/// The Cholesky factor of the current Σ, derived from the policy: skipped by serde,
/// rebuilt on first use, and ignored by `==`.
#[derive(Debug, Clone, Default)]
struct CholeskyCache(OnceLock<Result<Mat<f64>, LinalgError>>);

impl PartialEq for CholeskyCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// A REPS-family optimizer between updates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RepsState {
    /// The current search distribution π(θ|s) = N(Kφ(s), Σ).
    pub policy: LinearGaussianPolicy,
    /// Features of the baseline V(s) = νᵀφ(s).
    pub baseline: FeatureMap,
    /// Warm start of the dual temperature η (in units of the pool's reward std).
    pub eta: f64,
    /// Warm start of the dual baseline parameters ν (one per baseline feature).
    pub nu: Vec<f64>,
    /// Updates done so far.
    pub generation: i64,
    /// Which covariance update runs.
    pub kind: CovarianceUpdate,
    /// Telemetry of the last update.
    pub last: Option<Telemetry>,
    #[serde(skip)]
    cholesky: CholeskyCache,
}

/// The contextual REPS dual over normalized rewards; φ is N × F row-major.
struct Dual<'a> {
    phi: &'a [f64],
    rewards: &'a [f64],
    phi_bar: &'a [f64],
    epsilon: f64,
    /// Scratch of the advantages R_i − νᵀφ_i (no allocation per evaluation).
    advantages: RefCell<Vec<f64>>,
}

impl<'a> Dual<'a> {
    fn new(phi: &'a [f64], rewards: &'a [f64], phi_bar: &'a [f64], epsilon: f64) -> Self {
        Dual {
            phi,
            rewards,
            phi_bar,
            epsilon,
            advantages: RefCell::new(vec![0.0; rewards.len()]),
        }
    }

    /// g(η, ν) and ∂g/∂η, with ∂g/∂ν written into `grad_nu`; `a` receives R_i − νᵀφ_i.
    fn eval_into(&self, eta: f64, nu: &[f64], grad_nu: &mut [f64], a: &mut [f64]) -> (f64, f64) {
        let f = self.phi_bar.len();
        let mut max = f64::NEG_INFINITY;
        for (i, a) in a.iter_mut().enumerate() {
            let row = &self.phi[i * f..(i + 1) * f];
            *a = self.rewards[i] - row.iter().zip(nu).map(|(p, v)| p * v).sum::<f64>();
            max = max.max(*a);
        }
        grad_nu.fill(0.0);
        let (mut sum, mut sum_shifted) = (0.0, 0.0);
        for (i, a) in a.iter().enumerate() {
            let shifted = a - max;
            let w = (shifted / eta).exp();
            sum += w;
            sum_shifted += w * shifted;
            let row = &self.phi[i * f..(i + 1) * f];
            grad_nu.iter_mut().zip(row).for_each(|(g, p)| *g += w * p);
        }
        grad_nu
            .iter_mut()
            .zip(self.phi_bar)
            .for_each(|(g, pb)| *g = pb - *g / sum);
        let log_mean = sum.ln() - (a.len() as f64).ln();
        let nu_phi_bar: f64 = nu.iter().zip(self.phi_bar).map(|(v, p)| v * p).sum();
        let value = eta * self.epsilon + nu_phi_bar + max + eta * log_mean;
        (value, self.epsilon + log_mean - sum_shifted / (sum * eta))
    }

    /// Normalized weights d_i ∝ exp((R_i − νᵀφ_i)/η).
    fn weights(&self, eta: f64, nu: &[f64]) -> Vec<f64> {
        let mut a = vec![0.0; self.rewards.len()];
        self.eval_into(eta, nu, &mut vec![0.0; nu.len()], &mut a);
        let max = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        a.iter_mut().for_each(|a| *a = ((*a - max) / eta).exp());
        let sum: f64 = a.iter().sum();
        a.into_iter().map(|w| w / sum).collect()
    }

    /// g at x = (t, ν), writing its gradient in (t, ν) into `grad`.
    fn value_at(&self, x: &[f64], grad: &mut [f64]) -> f64 {
        let (eta, deta) = eta_of(x[0]);
        let advantages = &mut *self.advantages.borrow_mut();
        let (value, d_eta) = self.eval_into(eta, &x[1..], &mut grad[1..], advantages);
        grad[0] = d_eta * deta;
        value
    }

    /// Minimizes g by L-BFGS over x = (t, ν) with η = ETA_MIN + exp(t), from (η0, ν0),
    /// and returns (η, ν, weights). The best point any evaluation saw is taken (also
    /// when argmin stops with an error, e.g. its line search stalling at machine
    /// precision) if its weights keep KL(d ‖ uniform) ≤ 1.1 ε.
    fn solve(&self, eta0: f64, nu0: &[f64]) -> Result<(f64, Vec<f64>, Vec<f64>), String> {
        let t0 = (eta0.clamp(WARM_ETA.0, WARM_ETA.1) - ETA_MIN).ln();
        let x0: Vec<f64> = std::iter::once(t0).chain(nu0.iter().copied()).collect();
        let settings = Lbfgs {
            memory: LBFGS_MEMORY,
            max_iters: DUAL_MAX_ITERS,
            max_evaluations: DUAL_MAX_EVALUATIONS,
            deadline: None,
            tol_grad: DUAL_TOL_GRAD,
            tol_cost: CostTolerance::Absolute(DUAL_TOL_COST),
            stall: None,
        };
        let objective = |x: &[f64], grad: &mut [f64]| Some((self.value_at(x, grad), ()));
        let found = lbfgs::minimize(objective, x0, &settings, &mut |_, _| true);
        let why =
            |error: &Option<String>| error.as_ref().map_or(String::new(), |e| format!(" ({e})"));
        let found = found.ok_or_else(|| "dual solve failed (no finite evaluation)".to_owned())?;
        let (eta, nu) = (eta_of(found.x[0]).0, found.x[1..].to_vec());
        let weights = self.weights(eta, &nu);
        let n = weights.len() as f64;
        let kl: f64 = weights
            .iter()
            .filter(|&&w| w > 0.0)
            .map(|w| w * (w * n).ln())
            .sum();
        if kl > KL_SLACK * self.epsilon {
            return Err(format!(
                "dual solve failed: weight KL {kl:.4}{}",
                why(&found.error)
            ));
        }
        Ok((eta, nu, weights))
    }
}

/// η and dη/dt of the unconstrained parameter t.
fn eta_of(t: f64) -> (f64, f64) {
    if t > LOG_ETA_CAP {
        (ETA_MIN + LOG_ETA_CAP.exp(), 0.0)
    } else {
        (ETA_MIN + t.exp(), t.exp())
    }
}

/// The old policy's pieces every candidate is compared with.
struct Reference {
    /// Its Cholesky factor, gain and the pool's feature moment, for the mean KL.
    old: KlReference,
    covariance: Mat<f64>,
}

impl Reference {
    /// Eigenvalues of L_old⁻¹ Σ L_old⁻ᵀ (Σ relative to the old covariance).
    fn relative_eigenvalues(&self, sigma: MatRef<'_, f64>) -> Result<Vec<f64>, String> {
        let half = linalg::solve_lower(self.old.chol.as_ref(), sigma);
        let whitened = linalg::solve_lower(self.old.chol.as_ref(), half.transpose());
        whitened
            .self_adjoint_eigenvalues(Side::Lower)
            .map_err(|e| format!("eigenvalues failed: {e:?}"))
    }
}

/// Smallest λ ∈ [0, 1] with `ok(λ)`, given `ok` is monotone and `ok(1)`.
fn bisect(ok: impl Fn(f64) -> bool) -> f64 {
    let (mut lo, mut hi) = (0.0, 1.0);
    if ok(lo) {
        return lo;
    }
    for _ in 0..BISECTION_STEPS {
        let mid = 0.5 * (lo + hi);
        if ok(mid) {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// CECER's λ: with μ_j the eigenvalues of S relative to Σ_old, the entropy change
/// of λΣ_old + (1 − λ)S is ½ Σ ln(λ + (1 − λ)μ_j), concave in λ and 0 at λ = 1.
/// Returns the smallest λ whose drop is at most `max_drop`, i.e. λ = 0 (plain S)
/// when S itself drops less than `max_drop` (the target drop is then unreachable
/// without shrinking beyond the ML estimate, and S is used as in C-REPS).
fn cecer_lambda(mu: &[f64], max_drop: f64) -> f64 {
    let change = |l: f64| {
        0.5 * mu
            .iter()
            .map(|m| (l + (1.0 - l) * m).max(f64::MIN_POSITIVE).ln())
            .sum::<f64>()
    };
    bisect(|l| change(l) >= -max_drop)
}

fn floored(mut sigma: Mat<f64>, floor: f64) -> Mat<f64> {
    for i in 0..sigma.nrows() {
        sigma[(i, i)] = sigma[(i, i)].max(floor);
    }
    sigma
}

fn cholesky(sigma: MatRef<'_, f64>) -> Result<Mat<f64>, String> {
    linalg::jittered_cholesky(sigma)
        .map(|(l, _)| l)
        .map_err(|e| e.to_string())
}

impl RepsState {
    /// A fresh optimizer from a start policy; `seed` draws the random Fourier features
    /// of the baseline. The policy must use `settings.policy_features` on contexts of
    /// dimension `context_dim`.
    pub fn new(
        kind: CovarianceUpdate,
        settings: &RepsSettings,
        policy: LinearGaussianPolicy,
        context_dim: usize,
        seed: u64,
    ) -> Result<Self, EsSettingError> {
        settings.validate()?;
        policy.check_features(&settings.policy_features, context_dim)?;
        let baseline = FeatureMap::new(settings.baseline_features.clone(), context_dim, seed)
            .map_err(|e| EsSettingError::new("baseline_features", e.0))?;
        Ok(RepsState {
            nu: vec![0.0; baseline.dim()],
            policy,
            baseline,
            eta: 1.0,
            generation: 0,
            kind,
            last: None,
            cholesky: CholeskyCache::default(),
        })
    }

    fn chol(&self) -> Result<&Mat<f64>, LinalgError> {
        self.cholesky
            .0
            .get_or_init(|| {
                linalg::jittered_cholesky(self.policy.covariance_mat().as_ref()).map(|(l, _)| l)
            })
            .as_ref()
            .map_err(Clone::clone)
    }

    /// A draw θ ~ N(Kφ(s), Σ), reusing the cached Cholesky factor of Σ (same draws
    /// as [`LinearGaussianPolicy::sample`]).
    pub fn sample<R: Rng>(&self, context: &[f64], rng: &mut R) -> Result<Vec<f64>, LinalgError> {
        let chol = self.chol()?;
        let z: Vec<f64> = (0..self.policy.dim)
            .map(|_| rng.sample(StandardNormal))
            .collect();
        let mut theta = self.policy.mean(context);
        for (i, t) in theta.iter_mut().enumerate() {
            *t += (0..=i).map(|j| chol[(i, j)] * z[j]).sum::<f64>();
        }
        Ok(theta)
    }

    /// The greedy motion Kφ(s).
    pub fn mean(&self, context: &[f64]) -> Vec<f64> {
        self.policy.mean(context)
    }

    /// One update from the told samples (the last `pool_size` are used). On a failure
    /// (bad samples, dual or factorization failure) the old policy is kept and
    /// `kept_old_policy` says why. A candidate whose mean KL exceeds 1.1 ε is not
    /// dropped: K and Σ are interpolated toward the old policy, (1 − τ)·old + τ·new,
    /// with the largest τ whose KL is at most ε (the KL is convex in τ), and
    /// `kept_old_policy` reports τ. The generation advances in every case.
    pub fn update(
        &mut self,
        settings: &RepsSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        let pool = &samples[samples.len().saturating_sub(settings.pool_size)..];
        self.generation += 1;
        let outcome = self.try_update(settings, pool, cancel);
        cancel.check()?;
        let telemetry = outcome.unwrap_or_else(|reason| {
            let chol = self.chol().ok();
            Telemetry {
                generation: self.generation,
                kl: Some(0.0),
                entropy: chol.map(|l| linalg::gaussian_entropy(l.as_ref())),
                eta: Some(self.eta),
                condition_number: condition_number(self.policy.covariance_mat().as_ref()),
                kept_old_policy: Some(reason),
                ..Telemetry::default()
            }
        });
        self.last = Some(telemetry.clone());
        Ok(telemetry)
    }

    /// The update, or why the old policy is kept; stops early (with an error the
    /// caller drops) once `cancel` is raised.
    fn try_update(
        &mut self,
        settings: &RepsSettings,
        pool: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, String> {
        let stop = || cancel.check().map_err(|e| e.to_string());
        let (n, d, c) = (
            pool.len(),
            self.policy.dim,
            self.policy.features.context_dim,
        );
        if n < 2 {
            return Err(format!("{n} samples in the pool, at least 2 needed"));
        }
        let bad = |s: &Sample| {
            s.theta.len() != d
                || s.context.len() != c
                || !s.reward.is_finite()
                || s.theta.iter().chain(&s.context).any(|v| !v.is_finite())
        };
        if pool.iter().any(bad) {
            return Err("a sample has a wrong dimension or a non-finite value".into());
        }
        // Normalized rewards (all zero when they are all equal) and the baseline design.
        let mean_r = pool.iter().map(|s| s.reward).sum::<f64>() / n as f64;
        let var_r = pool
            .iter()
            .map(|s| (s.reward - mean_r).powi(2))
            .sum::<f64>()
            / n as f64;
        let scale_r = if var_r > 0.0 {
            var_r.sqrt().recip()
        } else {
            0.0
        };
        let rewards: Vec<f64> = pool.iter().map(|s| (s.reward - mean_r) * scale_r).collect();
        let fb = self.baseline.dim();
        let phi: Vec<f64> = pool
            .iter()
            .flat_map(|s| self.baseline.eval(&s.context))
            .collect();
        let phi_bar: Vec<f64> = (0..fb)
            .map(|j| (0..n).map(|i| phi[i * fb + j]).sum::<f64>() / n as f64)
            .collect();
        let dual = Dual::new(&phi, &rewards, &phi_bar, settings.epsilon);
        let nu0 = if self.nu.len() == fb {
            self.nu.clone()
        } else {
            vec![0.0; fb]
        };
        let (eta, nu, weights) = dual.solve(self.eta, &nu0)?;
        stop()?;
        // Weighted ML: K by weighted ridge regression, S around the new mean.
        let phi_p = self
            .policy
            .features
            .design(&pool.iter().map(|s| s.context.clone()).collect::<Vec<_>>());
        let fp = phi_p.ncols();
        let root: Vec<f64> = weights.iter().map(|w| w.sqrt()).collect();
        let x = Mat::from_fn(n, fp, |i, j| root[i] * phi_p[(i, j)]);
        let y = Mat::from_fn(n, d, |i, j| root[i] * pool[i].theta[j]);
        let gain_t = linalg::ridge_least_squares(x.as_ref(), y.as_ref(), RIDGE)
            .map_err(|e| e.to_string())?;
        let residual = &y - &x * &gain_t;
        let sum_sq: f64 = weights.iter().map(|w| w * w).sum();
        let z = 1.0 - sum_sq;
        let raw = residual.transpose() * &residual;
        let scale = if z > 1e-12 { 1.0 / z } else { 0.0 };
        let s = floored(
            Mat::from_fn(d, d, |i, j| 0.5 * (raw[(i, j)] + raw[(j, i)]) * scale),
            settings.variance_floor,
        );
        stop()?;
        let old_chol = self.chol().map_err(|e| e.to_string())?.clone();
        let reference = Reference {
            old: KlReference::new(
                &self.policy,
                old_chol,
                phi_p.transpose() * &phi_p * (1.0 / n as f64),
            ),
            covariance: self.policy.covariance_mat(),
        };
        let phi_eff = 1.0 / sum_sq;
        let old = &reference.covariance;
        let sigma = match self.kind {
            CovarianceUpdate::Creps => s,
            CovarianceUpdate::CrepsCma => {
                let lambda = (phi_eff / (d * d) as f64).min(1.0);
                old * (1.0 - lambda) + &s * lambda
            }
            CovarianceUpdate::Cecer => {
                let mu = reference.relative_eigenvalues(s.as_ref())?;
                let lambda = cecer_lambda(&mu, settings.cecer_alpha * phi_eff);
                old * lambda + &s * (1.0 - lambda)
            }
        };
        stop()?;
        let mut sigma = floored(sigma, settings.variance_floor);
        let mut gain = gain_t.transpose().to_owned();
        let mut chol = cholesky(sigma.as_ref())?;
        let mut kl = reference.old.kl(gain.as_ref(), chol.as_ref());
        let mut note = None;
        if !kl.is_finite() {
            return Err(format!("the new policy's KL is {kl}"));
        }
        if kl > KL_SLACK * settings.epsilon {
            let mu = reference.relative_eigenvalues(sigma.as_ref())?;
            let m0 = reference.old.mahalanobis(gain.as_ref());
            let kl_at = |tau: f64| {
                0.5 * (tau * tau * m0
                    + mu.iter()
                        .map(|m| {
                            let x = (1.0 - tau + tau * m).max(f64::MIN_POSITIVE);
                            x - 1.0 - x.ln()
                        })
                        .sum::<f64>())
            };
            // Largest τ with KL(τ) ≤ ε = 1 − smallest (1 − τ) with it.
            let tau = 1.0 - bisect(|u| kl_at(1.0 - u) <= settings.epsilon);
            gain = &reference.old.gain * (1.0 - tau) + &gain * tau;
            sigma = old * (1.0 - tau) + &sigma * tau;
            chol = cholesky(sigma.as_ref())?;
            note = Some(format!(
                "kl {kl:.4} > 1.1·epsilon: moved {tau:.4} of the way from the old policy"
            ));
            kl = reference.old.kl(gain.as_ref(), chol.as_ref());
        }
        stop()?;
        self.policy =
            LinearGaussianPolicy::new(self.policy.features.clone(), gain.as_ref(), sigma.as_ref());
        let entropy = linalg::gaussian_entropy(chol.as_ref());
        self.cholesky = CholeskyCache(OnceLock::from(Ok(chol)));
        self.eta = eta;
        self.nu = nu;
        Ok(Telemetry {
            generation: self.generation,
            kl: Some(kl),
            entropy: Some(entropy),
            eta: Some(eta),
            condition_number: condition_number(sigma.as_ref()),
            kept_old_policy: note,
            ..Telemetry::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::es::{ContextualEs, SamplePool};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const KINDS: [CovarianceUpdate; 3] = [
        CovarianceUpdate::Creps,
        CovarianceUpdate::CrepsCma,
        CovarianceUpdate::Cecer,
    ];

    fn linear(c: usize) -> FeatureMap {
        FeatureMap::new(FeatureSpec::Linear, c, 0).unwrap()
    }

    fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
        a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
    }

    /// g(η, ν), ∂g/∂η and ∂g/∂ν.
    fn eval(dual: &Dual, eta: f64, nu: &[f64]) -> (f64, f64, Vec<f64>) {
        let (mut grad, mut a) = (vec![0.0; nu.len()], vec![0.0; dual.rewards.len()]);
        let (value, d_eta) = dual.eval_into(eta, nu, &mut grad, &mut a);
        (value, d_eta, grad)
    }

    /// `n` draws of `state` at contexts uniform in [lo, hi]^c, rewarded −‖θ − θ*(s)‖².
    fn draw(
        state: &RepsState,
        rng: &mut ChaCha8Rng,
        n: usize,
        target: impl Fn(&[f64]) -> Vec<f64>,
    ) -> Vec<Sample> {
        let c = state.policy.features.context_dim;
        (0..n)
            .map(|_| {
                let context: Vec<f64> = (0..c).map(|_| rng.random_range(-1.0..1.0)).collect();
                let theta = state.sample(&context, rng).unwrap();
                let reward = -sq_dist(&theta, &target(&context));
                let generation = state.generation;
                Sample {
                    context,
                    theta,
                    reward,
                    generation,
                }
            })
            .collect()
    }

    /// A random dual problem with quadratic baseline features of a 2-D context.
    fn random_dual(n: usize, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let map = FeatureMap::new(FeatureSpec::Quadratic, 2, 0).unwrap();
        let contexts: Vec<Vec<f64>> = (0..n)
            .map(|_| vec![rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)])
            .collect();
        let rewards: Vec<f64> = contexts
            .iter()
            .map(|s| s[0] - 2.0 * s[1] * s[1] + rng.sample::<f64, _>(StandardNormal))
            .collect();
        let phi: Vec<f64> = contexts.iter().flat_map(|s| map.eval(s)).collect();
        let f = map.dim();
        let phi_bar = (0..f)
            .map(|j| (0..n).map(|i| phi[i * f + j]).sum::<f64>() / n as f64)
            .collect();
        (phi, rewards, phi_bar)
    }

    #[test]
    fn dual_value_and_gradients_match_finite_differences() {
        let (phi, rewards, phi_bar) = random_dual(60, 1);
        let dual = Dual::new(&phi, &rewards, &phi_bar, 0.5);
        let advantage =
            |nu: &[f64], i: usize| rewards[i] - (0..6).map(|j| phi[i * 6 + j] * nu[j]).sum::<f64>();
        let (eta, nu) = (0.7, vec![0.3, -0.2, 0.1, 0.4, -0.5, 0.2]);
        // Value against the formula without max-subtraction.
        let naive = eta * 0.5
            + nu.iter().zip(&phi_bar).map(|(v, p)| v * p).sum::<f64>()
            + eta
                * ((0..60)
                    .map(|i| (advantage(&nu, i) / eta).exp())
                    .sum::<f64>()
                    / 60.0)
                    .ln();
        let (value, d_eta, grad) = eval(&dual, eta, &nu);
        assert!(
            (value - naive).abs() < 1e-12 * naive.abs().max(1.0),
            "{value} vs {naive}"
        );
        let h = 1e-5;
        let fd_eta = (eval(&dual, eta + h, &nu).0 - eval(&dual, eta - h, &nu).0) / (2.0 * h);
        let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs()).max(1e-3);
        assert!(rel(d_eta, fd_eta) < 1e-6, "η: {d_eta} vs {fd_eta}");
        for j in 0..6 {
            let (mut up, mut down) = (nu.clone(), nu.clone());
            up[j] += h;
            down[j] -= h;
            let fd = (eval(&dual, eta, &up).0 - eval(&dual, eta, &down).0) / (2.0 * h);
            assert!(rel(grad[j], fd) < 1e-6, "ν{j}: {} vs {fd}", grad[j]);
        }
        // Far from the data scale the max-subtraction keeps it finite.
        assert!(eval(&dual, 1e-6, &nu).0.is_finite());
    }

    #[test]
    fn weights_are_a_distribution_and_the_hard_baseline_bounds_rewards() {
        let (phi, rewards, phi_bar) = random_dual(80, 2);
        // ε = 0.3 < ln N: the constraint is active and the weights meet the bound.
        let dual = Dual::new(&phi, &rewards, &phi_bar, 0.3);
        let (eta, _, w) = dual.solve(1.0, &[0.0; 6]).unwrap();
        assert!(
            eta > 1e-3,
            "active constraint: η = {eta} is off its minimum"
        );
        assert!(w.iter().all(|&w| w >= 0.0) && (w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        let kl: f64 = w
            .iter()
            .filter(|&&w| w > 0.0)
            .map(|w| w * (w * 80.0).ln())
            .sum();
        assert!((kl - 0.3).abs() < 1e-4, "weight KL {kl}");
        // ε = 10 > ln N: g grows with η, so η ends at its minimum, where g is
        // νᵀφ̄ + max_i(R_i − νᵀφ_i): V*(s) = νᵀφ(s) + max_i(R_i − νᵀφ_i) bounds every
        // reward from above, touches it where the weight sits, and ν minimizes mean V*.
        let dual = Dual::new(&phi, &rewards, &phi_bar, 10.0);
        let advantage =
            |nu: &[f64], i: usize| rewards[i] - (0..6).map(|j| phi[i * 6 + j] * nu[j]).sum::<f64>();
        let (eta, nu, w) = dual.solve(1.0, &[0.0; 6]).unwrap();
        assert!(eta < 1e-4, "η = {eta}");
        let hard = |nu: &[f64]| {
            let shift = (0..80)
                .map(|i| advantage(nu, i))
                .fold(f64::NEG_INFINITY, f64::max);
            (0..80)
                .map(|i| rewards[i] - advantage(nu, i) + shift)
                .collect::<Vec<_>>()
        };
        let v = hard(&nu);
        assert!((0..80).all(|i| v[i] >= rewards[i] - 1e-12));
        for i in 0..80 {
            assert!(
                w[i] < 1e-3 || v[i] - rewards[i] < 1e-3,
                "weight off the envelope"
            );
        }
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let best = mean(&v);
        let max_r = rewards.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        assert!(best < max_r - 0.5, "{best} vs constant envelope {max_r}");
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let other: Vec<f64> = nu
                .iter()
                .map(|v| v + 0.05 * rng.sample::<f64, _>(StandardNormal))
                .collect();
            assert!(mean(&hard(&other)) >= best - 1e-4);
        }
    }

    /// The contextual quadratic R = −‖θ − θ*(s)‖², θ*(s) = (1 + s/2, 2s − 1): D = 2, C = 1.
    fn quadratic_pool(state: &RepsState, n: usize, seed: u64) -> Vec<Sample> {
        let target = |s: &[f64]| vec![1.0 + 0.5 * s[0], -1.0 + 2.0 * s[0]];
        draw(state, &mut ChaCha8Rng::seed_from_u64(seed), n, target)
    }

    #[test]
    fn one_update_meets_the_kl_bound_within_ten_percent() {
        for kind in KINDS {
            let settings = RepsSettings {
                pool_size: 4000,
                ..RepsSettings::default()
            };
            let start =
                LinearGaussianPolicy::isotropic(linear(1), &[0.0, 0.0], &[1.0, 1.0]).unwrap();
            let mut state = RepsState::new(kind, &settings, start.clone(), 1, 0).unwrap();
            let pool = quadratic_pool(&state, 4000, 5);
            let t = state.update(&settings, &pool, &Cancel::new()).unwrap();
            let kl = t.kl.unwrap();
            let contexts: Vec<Vec<f64>> = pool.iter().map(|s| s.context.clone()).collect();
            let exact = state.policy.mean_kl_from(&start, &contexts).unwrap();
            assert!(
                (kl - exact).abs() < 1e-9 * exact,
                "{kl} vs mean_kl_from {exact}"
            );
            assert!((t.entropy.unwrap() - state.policy.entropy().unwrap()).abs() < 1e-12);
            println!(
                "{kind:?}: kl {kl:.4}, eta {:.4}, {:?}",
                t.eta.unwrap(),
                t.kept_old_policy
            );
            assert!(t.eta.unwrap() > 1e-3, "the constraint is active");
            if kind == CovarianceUpdate::Creps {
                assert!(t.kept_old_policy.is_none());
                assert!((0.9 * 0.5..=1.1 * 0.5).contains(&kl), "KL {kl}");
            }
            assert!(kl <= 1.1 * 0.5, "KL {kl}");
        }
    }

    #[test]
    fn state_round_trips_and_continues_bit_identically() {
        let settings = RepsSettings {
            baseline_features: FeatureSpec::RandomFourier {
                count: 20,
                lengthscale: 0.8,
            },
            ..RepsSettings::default()
        };
        let start = LinearGaussianPolicy::isotropic(linear(1), &[0.0, 0.0], &[1.0, 1.0]).unwrap();
        let mut state = RepsState::new(CovarianceUpdate::Cecer, &settings, start, 1, 11).unwrap();
        let first = quadratic_pool(&state, 50, 1);
        state.update(&settings, &first, &Cancel::new()).unwrap();
        let json = serde_json::to_string(&state).unwrap();
        let mut copy: RepsState = serde_json::from_str(&json).unwrap();
        assert_eq!(copy, state);
        assert_eq!(serde_json::to_string(&copy).unwrap(), json);
        let second = quadratic_pool(&state, 50, 2);
        assert_eq!(
            second,
            quadratic_pool(&copy, 50, 2),
            "same draws after a round trip"
        );
        let (a, b) = (
            state.update(&settings, &second, &Cancel::new()).unwrap(),
            copy.update(&settings, &second, &Cancel::new()).unwrap(),
        );
        assert_eq!(a, b);
        assert_eq!(
            serde_json::to_string(&copy).unwrap(),
            serde_json::to_string(&state).unwrap()
        );
    }

    #[test]
    fn settings_defaults_and_validation() {
        let parsed: RepsSettings = serde_json::from_str("{}").unwrap();
        assert_eq!(parsed, RepsSettings::default());
        assert!(serde_json::from_str::<RepsSettings>(r#"{"epsilon_":1}"#).is_err());
        let rff = FeatureSpec::RandomFourier {
            count: 0,
            lengthscale: 1.0,
        };
        type Edit = fn(&mut RepsSettings);
        let cases: [(Edit, &str); 6] = [
            (|s| s.epsilon = f64::NAN, "epsilon"),
            (|s| s.samples_per_update = 1, "samples_per_update"),
            (|s| s.pool_size = 10, "pool_size"),
            (
                |s| {
                    s.policy_features = FeatureSpec::RandomFourier {
                        count: 0,
                        lengthscale: 1.0,
                    }
                },
                "policy_features.count",
            ),
            (|s| s.variance_floor = 0.0, "variance_floor"),
            (|s| s.cecer_alpha = -1.0, "cecer_alpha"),
        ];
        for (edit, field) in cases {
            let mut settings = RepsSettings::default();
            edit(&mut settings);
            assert_eq!(settings.validate().unwrap_err().field, field);
        }
        let d = RepsSettings::default;
        let bad = RepsSettings {
            baseline_features: rff,
            ..d()
        };
        assert_eq!(bad.validate().unwrap_err().field, "baseline_features.count");
        let quad = LinearGaussianPolicy::isotropic(
            FeatureMap::new(FeatureSpec::Quadratic, 1, 0).unwrap(),
            &[0.0],
            &[1.0],
        )
        .unwrap();
        let err = RepsState::new(CovarianceUpdate::Creps, &d(), quad, 1, 0).unwrap_err();
        assert_eq!(err.field, "policy_features");
    }

    #[test]
    fn cecer_caps_the_entropy_drop() {
        // S relative to Σ_old: μ = (0.1, 0.1, 0.1) drops ½·3·ln 10 ≈ 3.45 nats.
        let mu = [0.1; 3];
        let lambda = cecer_lambda(&mu, 1.0);
        let change = 0.5 * 3.0 * (lambda + (1.0 - lambda) * 0.1).ln();
        assert!((change + 1.0).abs() < 1e-9, "{change}");
        assert_eq!(cecer_lambda(&mu, 5.0), 0.0, "unreachable drop: plain S");
        assert_eq!(cecer_lambda(&[2.0, 3.0], 0.1), 0.0, "S grows: plain S");
    }

    /// 40 generations of 25 samples on the linear contextual sphere (D = 3, C = 2);
    /// returns (initial regret, final regret) of the greedy policy on an 11 × 11 grid.
    fn sphere_run(kind: CovarianceUpdate) -> (f64, f64) {
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let g: Vec<f64> = (0..6).map(|_| rng.sample(StandardNormal)).collect();
        let target = |s: &[f64]| -> Vec<f64> {
            (0..3)
                .map(|i| g[2 * i] * s[0] + g[2 * i + 1] * s[1])
                .collect()
        };
        let grid: Vec<Vec<f64>> = (0..121)
            .map(|k| vec![-1.0 + 0.2 * (k / 11) as f64, -1.0 + 0.2 * (k % 11) as f64])
            .collect();
        let settings = RepsSettings::default();
        let start = LinearGaussianPolicy::isotropic(linear(2), &[0.0; 3], &[1.0; 3]).unwrap();
        let mut state = RepsState::new(kind, &settings, start, 2, 7).unwrap();
        let regret = |state: &RepsState| {
            let total: f64 = grid
                .iter()
                .map(|s| sq_dist(&state.mean(s), &target(s)))
                .sum();
            total / grid.len() as f64
        };
        let initial = regret(&state);
        let mut told = Vec::new();
        for _ in 0..40 {
            told.extend(draw(
                &state,
                &mut rng,
                ContextualEs::samples_needed(&state, &settings),
                target,
            ));
            let SamplePool::Recent(size) = ContextualEs::pool(&state, &settings) else {
                unreachable!()
            };
            let t = state
                .update(
                    &settings,
                    &told[told.len().saturating_sub(size)..],
                    &Cancel::new(),
                )
                .unwrap();
            assert!(t.kl.unwrap() <= 1.1 * settings.epsilon + 1e-9, "{t:?}");
        }
        (initial, regret(&state))
    }

    #[test]
    fn the_family_solves_the_contextual_sphere() {
        for kind in KINDS {
            let (initial, last) = sphere_run(kind);
            println!(
                "{kind:?}: regret {initial:.4} -> {last:.3e} ({:.0}x)",
                initial / last
            );
            assert!(initial / last >= 100.0, "{kind:?}: {initial} -> {last}");
        }
    }
}
