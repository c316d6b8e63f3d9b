//! C-CMA-ES, contextual CMA-ES (Abdolmaleki et al. 2017).
//!
//! The search distribution is θ ~ N(Kφ(s), σ²C). Each generation of λ samples is
//! ranked by its advantage A = R − V(s), V a ridge regression of the rewards on
//! the baseline features; the μ = ⌊λ/2⌋ best get the CMA weights
//! w_j ∝ ln(μ + ½) − ln j. The new gain K is the weighted ridge regression of θ
//! on φ(s) (intercept unregularized, slopes shrunk towards the old gain), the
//! evolution paths follow the shift of K at the weighted mean feature φ̄, and C
//! gets the rank-one and rank-μ updates, σ cumulative step-size adaptation.
//! All constants are Hansen's tutorial ones with n = parameter dimension
//! (`Strategy`). With zero context dimensions this is plain CMA-ES.
//!
//! C is kept with its lower Cholesky factor A (C = AAᵀ), carried through each
//! update by μ + 1 rank-one updates and factored anew every n generations:
//! samples are Kφ(s) + σAz and the σ path whitens the mean shift with
//! A⁻¹ instead of the symmetric C^{-1/2} (same distribution under random
//! selection, Krause et al. 2016). A Cholesky costs far less than the
//! eigendecomposition pycma uses (n = 105: 0.06 ms against 1.7 ms with faer).
//! The condition number comes from warm-started power and inverse iteration.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::features::{FeatureMap, FeatureSpec};
use super::policy::LinearGaussianPolicy;
use super::{EsSettingError, Sample, Telemetry};
use crate::budget::{Cancel, Cancelled};
use crate::linalg;

/// Relative ridge of the baseline regression V(s) (see [`linalg::ridge_least_squares`]).
const BASELINE_RIDGE: f64 = 1e-6;
/// Relative ridge shrinking the gain's slopes towards the old gain.
const MEAN_RIDGE: f64 = 1e-6;
/// Power/inverse iterations per update for the condition number.
const CONDITION_ITERATIONS: usize = 1;
/// pycma's tolfun history: 10 + ⌈30 n / λ⌉ generations.
const HISTORY_BASE: usize = 10;
/// Multiplier of n / λ in the tolfun history length.
const HISTORY_PER_DIM: usize = 30;

fn default_policy_features() -> FeatureSpec {
    FeatureSpec::Linear
}
fn default_baseline_features() -> FeatureSpec {
    FeatureSpec::Quadratic
}
fn default_tolx() -> f64 {
    1e-11
}
fn default_tolfun() -> f64 {
    1e-11
}
fn default_max_condition() -> f64 {
    1e14
}

/// Settings of C-CMA-ES.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CcmaesSettings {
    /// Samples per generation λ (≥ 2); default 4 + ⌊3 ln(n + c)⌋·(1 + 2c) for n
    /// parameters and c context dimensions, i.e. CMA-ES's 4 + ⌊3 ln n⌋ without contexts.
    #[serde(default)]
    pub population: Option<usize>,
    /// Features φ(s) of the gain K; default linear φ(s) = [1, s].
    #[serde(default = "default_policy_features")]
    pub policy_features: FeatureSpec,
    /// Features of the baseline V(s) the advantages subtract; default quadratic.
    #[serde(default = "default_baseline_features")]
    pub baseline_features: FeatureSpec,
    /// Stop (`tolx`) when every σ√C_ii and every |σ p_c,i| is below tolx·σ0; default 1e-11.
    #[serde(default = "default_tolx")]
    pub tolx: f64,
    /// Stop (`tolfun`) when the generation's advantage range and the range of the
    /// best rewards of the last 10 + ⌈30n/λ⌉ generations are below this; default 1e-11.
    #[serde(default = "default_tolfun")]
    pub tolfun: f64,
    /// Stop (`max_condition`) when the condition number of C exceeds this; default 1e14.
    #[serde(default = "default_max_condition")]
    pub max_condition: f64,
}

impl Default for CcmaesSettings {
    fn default() -> Self {
        CcmaesSettings {
            population: None,
            policy_features: default_policy_features(),
            baseline_features: default_baseline_features(),
            tolx: default_tolx(),
            tolfun: default_tolfun(),
            max_condition: default_max_condition(),
        }
    }
}

impl CcmaesSettings {
    /// Checks every field, naming the first bad one.
    pub fn validate(&self) -> Result<(), EsSettingError> {
        if matches!(self.population, Some(p) if p < 2) {
            return Err(EsSettingError::new("population", "must be at least 2"));
        }
        for (field, spec) in [
            ("policy_features", &self.policy_features),
            ("baseline_features", &self.baseline_features),
        ] {
            FeatureMap::new(spec.clone(), 1, 0).map_err(|e| EsSettingError::new(field, e.0))?;
        }
        for (field, value) in [("tolx", self.tolx), ("tolfun", self.tolfun)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(EsSettingError::new(field, "must be a finite number >= 0"));
            }
        }
        if self.max_condition.is_nan() || self.max_condition <= 1.0 {
            return Err(EsSettingError::new(
                "max_condition",
                "must be greater than 1",
            ));
        }
        Ok(())
    }

    /// λ for parameter dimension `n` and context dimension `c`.
    pub fn lambda(&self, n: usize, c: usize) -> usize {
        self.population
            .unwrap_or_else(|| 4 + (3.0 * ((n + c) as f64).ln()).floor() as usize * (1 + 2 * c))
    }
}

/// The CMA constants for dimension n and population λ (Hansen, "The CMA
/// Evolution Strategy: A Tutorial", 2016), each defined here only.
#[derive(Debug, Clone)]
struct Strategy {
    /// μ = ⌊λ/2⌋ selected samples.
    mu: usize,
    /// w_j = ln(μ + ½) − ln j, normalized to sum 1.
    weights: Vec<f64>,
    /// μ_eff = 1 / Σ w_j².
    mu_eff: f64,
    /// c_σ = (μ_eff + 2) / (n + μ_eff + 5).
    c_sigma: f64,
    /// d_σ = 1 + 2 max(0, √((μ_eff − 1)/(n + 1)) − 1) + c_σ.
    d_sigma: f64,
    /// c_c = (4 + μ_eff/n) / (n + 4 + 2μ_eff/n).
    c_c: f64,
    /// c_1 = 2 / ((n + 1.3)² + μ_eff).
    c_1: f64,
    /// c_μ = min(1 − c_1, 2(μ_eff − 2 + 1/μ_eff) / ((n + 2)² + μ_eff)).
    c_mu: f64,
    /// E‖N(0, I)‖ ≈ √n (1 − 1/(4n) + 1/(21n²)).
    chi_n: f64,
    /// h_σ threshold factor 1.4 + 2/(n + 1).
    h_sigma_factor: f64,
}

impl Strategy {
    fn new(n: usize, lambda: usize) -> Strategy {
        let nf = n as f64;
        let mu = lambda / 2;
        let raw: Vec<f64> = (1..=mu)
            .map(|j| (mu as f64 + 0.5).ln() - (j as f64).ln())
            .collect();
        let total: f64 = raw.iter().sum();
        let weights: Vec<f64> = raw.iter().map(|w| w / total).collect();
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
        let c_sigma = (mu_eff + 2.0) / (nf + mu_eff + 5.0);
        let c_1 = 2.0 / ((nf + 1.3).powi(2) + mu_eff);
        Strategy {
            mu,
            weights,
            mu_eff,
            c_sigma,
            d_sigma: 1.0 + 2.0 * (((mu_eff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0) + c_sigma,
            c_c: (4.0 + mu_eff / nf) / (nf + 4.0 + 2.0 * mu_eff / nf),
            c_1,
            c_mu: (1.0 - c_1)
                .min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((nf + 2.0).powi(2) + mu_eff)),
            chi_n: nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf)),
            h_sigma_factor: 1.4 + 2.0 / (nf + 1.0),
        }
    }
}

/// The serializable C-CMA-ES state: search distribution N(Kφ(s), σ²C), evolution
/// paths, Cholesky cache and stopping history. Matrices are row-major.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CcmaesState {
    dim: usize,
    features: FeatureMap,
    baseline: FeatureMap,
    /// Gain K, n × F.
    gain: Vec<f64>,
    /// Covariance shape C (n × n); the search covariance is σ²C.
    cov: Vec<f64>,
    /// Lower Cholesky factor A of C (column-major), recomputed whenever C changes.
    chol: Vec<f64>,
    sigma: f64,
    sigma0: f64,
    path_sigma: Vec<f64>,
    path_c: Vec<f64>,
    /// Generation counter: updates applied so far (the generation samples are drawn in).
    pub generation: i64,
    /// Best rewards of recent generations, newest last (tolfun).
    best_history: Vec<f64>,
    /// Warm starts of the power (largest) and inverse (smallest) eigenvector iterations.
    top_eigvec: Vec<f64>,
    bottom_eigvec: Vec<f64>,
    last: Option<Telemetry>,
}

fn normalize(v: &mut [f64]) -> f64 {
    let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.iter_mut().for_each(|x| *x /= norm);
    norm
}

/// Lower Cholesky factor (column-major, zero upper triangle) of the symmetric
/// `cov` into `out`, factored in place; jittered if needed.
fn cholesky_into(cov: &[f64], n: usize, out: &mut [f64]) -> Result<(), linalg::LinalgError> {
    out.copy_from_slice(cov);
    let mut scratch = MemBuffer::new(cholesky_in_place_scratch::<f64>(
        n,
        Par::Seq,
        Default::default(),
    ));
    let factored = cholesky_in_place(
        MatMut::from_column_major_slice_mut(out, n, n),
        Default::default(),
        Par::Seq,
        MemStack::new(&mut scratch),
        Default::default(),
    );
    if factored.is_err() {
        let (factor, _) = linalg::jittered_cholesky(MatRef::from_column_major_slice(cov, n, n))?;
        for j in 0..n {
            for i in j..n {
                out[j * n + i] = factor[(i, j)];
            }
        }
    }
    for j in 1..n {
        out[j * n..j * n + j].fill(0.0);
    }
    Ok(())
}

impl CcmaesState {
    /// Starts from `policy`: its gain is the initial K and its covariance Σ0 the
    /// initial search covariance, split as σ = `sigma0`, C = Σ0/σ0² (so the first
    /// generation samples exactly N(Kφ(s), Σ0)). `seed` resolves random Fourier
    /// baseline features. The policy's features must be `settings.policy_features`
    /// over `context_dim` contexts.
    pub fn new(
        settings: &CcmaesSettings,
        policy: LinearGaussianPolicy,
        sigma0: f64,
        context_dim: usize,
        seed: u64,
    ) -> Result<Self, EsSettingError> {
        settings.validate()?;
        policy.check_features(&settings.policy_features, context_dim)?;
        let n = policy.dim;
        if n == 0
            || policy.gain.len() != n * policy.features.dim()
            || policy.covariance.len() != n * n
        {
            return Err(EsSettingError::new(
                "policy",
                "needs n >= 1 parameters with an n x F gain and an n x n covariance",
            ));
        }
        if !(sigma0.is_finite() && sigma0 > 0.0) {
            return Err(EsSettingError::new("sigma0", "must be a positive number"));
        }
        let baseline = FeatureMap::new(settings.baseline_features.clone(), context_dim, seed)
            .map_err(|e| EsSettingError::new("baseline_features", e.0))?;
        let cov: Vec<f64> = policy
            .covariance
            .iter()
            .map(|c| c / (sigma0 * sigma0))
            .collect();
        let mut chol = vec![0.0; n * n];
        cholesky_into(&cov, n, &mut chol)
            .map_err(|e| EsSettingError::new("policy", format!("covariance: {e}")))?;
        let unit = vec![1.0 / (n as f64).sqrt(); n];
        Ok(CcmaesState {
            dim: n,
            features: policy.features,
            baseline,
            gain: policy.gain,
            cov,
            chol,
            sigma: sigma0,
            sigma0,
            path_sigma: vec![0.0; n],
            path_c: vec![0.0; n],
            generation: 0,
            best_history: Vec::new(),
            top_eigvec: unit.clone(),
            bottom_eigvec: unit,
            last: None,
        })
    }

    /// λ, the samples one update needs.
    pub fn samples_needed(&self, settings: &CcmaesSettings) -> usize {
        settings.lambda(self.dim, self.features.context_dim)
    }

    /// Step size σ.
    pub fn step_size(&self) -> f64 {
        self.sigma
    }

    /// Telemetry of the last update, if any.
    pub fn last(&self) -> Option<&Telemetry> {
        self.last.as_ref()
    }

    /// The current search distribution as a policy N(Kφ(s), σ²C).
    pub fn policy(&self) -> LinearGaussianPolicy {
        let s2 = self.sigma * self.sigma;
        LinearGaussianPolicy {
            dim: self.dim,
            features: self.features.clone(),
            gain: self.gain.clone(),
            covariance: self.cov.iter().map(|c| c * s2).collect(),
        }
    }

    /// The greedy action Kφ(s). Panics if `context` has the wrong length.
    pub fn mean(&self, context: &[f64]) -> Vec<f64> {
        assert_eq!(context.len(), self.features.context_dim, "context length");
        let phi = self.features.eval(context);
        let f = phi.len();
        (0..self.dim)
            .map(|i| {
                let row = &self.gain[i * f..(i + 1) * f];
                row.iter().zip(&phi).map(|(k, p)| k * p).sum()
            })
            .collect()
    }

    /// A draw θ = Kφ(s) + σAz, z ~ N(0, I). Panics if `context` has the wrong length.
    pub fn sample<R: Rng>(&self, context: &[f64], rng: &mut R) -> Vec<f64> {
        let n = self.dim;
        let z: Vec<f64> = (0..n).map(|_| rng.sample(StandardNormal)).collect();
        let mut theta = self.mean(context);
        linalg::lower_matvec_add(&self.chol, self.sigma, &z, &mut theta);
        theta
    }

    fn refuse(&mut self, reason: String) -> Telemetry {
        let telemetry = Telemetry {
            generation: self.generation,
            step_size: Some(self.sigma),
            kept_old_policy: Some(reason),
            ..Telemetry::default()
        };
        self.last = Some(telemetry.clone());
        telemetry
    }

    /// One generation's update from its λ samples (the first λ of `samples` if
    /// more are given). Refuses, keeping the state, when fewer than λ samples,
    /// wrong dimensions or non-finite values arrive.
    pub fn update(
        &mut self,
        settings: &CcmaesSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        let telemetry = self.step(settings, samples, cancel);
        cancel.check()?;
        Ok(telemetry)
    }

    /// The update of [`CcmaesState::update`]; once `cancel` is raised it stops
    /// before the covariance update (the caller drops the state).
    fn step(
        &mut self,
        settings: &CcmaesSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Telemetry {
        let (n, lambda) = (self.dim, self.samples_needed(settings));
        if samples.len() < lambda {
            return self.refuse(format!("need {lambda} samples, got {}", samples.len()));
        }
        let samples = &samples[..lambda];
        let c_dim = self.features.context_dim;
        if let Some(bad) = samples.iter().position(|s| {
            s.context.len() != c_dim
                || s.theta.len() != n
                || !s.reward.is_finite()
                || !s.theta.iter().chain(&s.context).all(|v| v.is_finite())
        }) {
            return self.refuse(format!(
                "sample {bad} has wrong dimensions or non-finite values"
            ));
        }
        let st = Strategy::new(n, lambda);

        // Advantages A = R − V(s) and the ranking.
        let contexts: Vec<Vec<f64>> = samples.iter().map(|s| s.context.clone()).collect();
        let phi_v = self.baseline.design(&contexts);
        let rewards = Mat::from_fn(lambda, 1, |i, _| samples[i].reward);
        let beta =
            match linalg::ridge_least_squares(phi_v.as_ref(), rewards.as_ref(), BASELINE_RIDGE) {
                Ok(beta) => beta,
                Err(e) => return self.refuse(format!("baseline regression failed: {e}")),
            };
        let values = &phi_v * &beta;
        let advantage: Vec<f64> = (0..lambda)
            .map(|i| samples[i].reward - values[(i, 0)])
            .collect();
        let mut order: Vec<usize> = (0..lambda).collect();
        order.sort_by(|&a, &b| advantage[b].total_cmp(&advantage[a]));

        // Steps y_j = (θ_j − K φ_j)/σ of the μ best and the weighted regression of
        // the gain change ΔK: (Σ w φφᵀ + ρP) ΔKᵀ = Σ w φ (σ y)ᵀ, P = diag(0, 1, …, 1).
        let f = self.features.dim();
        let phis: Vec<Vec<f64>> = order[..st.mu]
            .iter()
            .map(|&i| self.features.eval(&samples[i].context))
            .collect();
        // Column j (contiguous) is the step y_j.
        let mut steps = vec![0.0; n * st.mu];
        let mut gram = Mat::<f64>::zeros(f, f);
        let mut rhs = Mat::<f64>::zeros(f, n);
        for (j, (&i, phi)) in order[..st.mu].iter().zip(&phis).enumerate() {
            let w = st.weights[j];
            for r in 0..n {
                let row = &self.gain[r * f..(r + 1) * f];
                let mean: f64 = row.iter().zip(phi).map(|(k, p)| k * p).sum();
                let delta = samples[i].theta[r] - mean;
                steps[j * n + r] = delta / self.sigma;
                for a in 0..f {
                    rhs[(a, r)] += w * phi[a] * delta;
                }
            }
            for a in 0..f {
                for b in 0..f {
                    gram[(a, b)] += w * phi[a] * phi[b];
                }
            }
        }
        let ridge = MEAN_RIDGE * (0..f).map(|a| gram[(a, a)]).sum::<f64>() / f as f64;
        for a in 1..f {
            gram[(a, a)] += ridge;
        }
        let delta_gain_t = match linalg::jittered_cholesky(gram.as_ref())
            .and_then(|(l, _)| linalg::cholesky_solve(l.as_ref(), rhs.as_ref()))
        {
            Ok(d) => d,
            Err(e) => return self.refuse(format!("mean regression failed: {e}")),
        };
        // Shift of the mean at the weighted mean feature φ̄ = Σ w_j φ_j (equals
        // σ Σ w_j y_j, as the intercept is unregularized), in units of σ.
        let phi_bar: Vec<f64> = (0..f)
            .map(|a| phis.iter().zip(&st.weights).map(|(p, w)| w * p[a]).sum())
            .collect();
        let mut shift: Vec<f64> = (0..n)
            .map(|r| {
                (0..f)
                    .map(|a| delta_gain_t[(a, r)] * phi_bar[a])
                    .sum::<f64>()
                    / self.sigma
            })
            .collect();

        // Evolution paths; h_σ without a square root on the threshold side.
        let mut whitened = shift.clone();
        linalg::forward_solve(&self.chol, &mut whitened);
        let cs = (st.c_sigma * (2.0 - st.c_sigma) * st.mu_eff).sqrt();
        for (p, z) in self.path_sigma.iter_mut().zip(&whitened) {
            *p = (1.0 - st.c_sigma) * *p + cs * z;
        }
        let ps_norm = self.path_sigma.iter().map(|p| p * p).sum::<f64>().sqrt();
        let g = (self.generation + 1) as f64;
        let h_sigma = ps_norm / (1.0 - (1.0 - st.c_sigma).powf(2.0 * g)).sqrt()
            < st.h_sigma_factor * st.chi_n;
        let cc = (st.c_c * (2.0 - st.c_c) * st.mu_eff).sqrt();
        let h = if h_sigma { 1.0 } else { 0.0 };
        for (p, y) in self.path_c.iter_mut().zip(&shift) {
            *p = (1.0 - st.c_c) * *p + h * cc * y;
        }

        if cancel.is_cancelled() {
            return self.refuse("cancelled".into());
        }
        // Covariance: (1 − c1 − cμ + c1 δ(h_σ)) C + c1 p_c p_cᵀ + cμ Σ w_j y_j y_jᵀ,
        // i.e. decay·C + R Rᵀ for R = [√c1 p_c, √(cμ w_1) y_1 … √(cμ w_μ) y_μ],
        // as one product on the lower triangle, then mirrored: C is symmetric,
        // so its row-major and column-major layouts are the same array.
        let delta_h = (1.0 - h) * st.c_c * (2.0 - st.c_c);
        let decay = 1.0 - st.c_1 - st.c_mu + st.c_1 * delta_h;
        for col in 0..n {
            self.cov[col * n + col..(col + 1) * n]
                .iter_mut()
                .for_each(|c| *c *= decay);
        }
        let terms = st.mu + 1;
        let mut roots = Vec::with_capacity(terms * n);
        let root = st.c_1.sqrt();
        roots.extend(self.path_c.iter().map(|p| root * p));
        for (w, y) in st.weights.iter().zip(steps.chunks_exact(n)) {
            let root = (st.c_mu * w).sqrt();
            roots.extend(y.iter().map(|y| root * y));
        }
        let r = MatRef::from_column_major_slice(&roots, n, terms);
        triangular::matmul(
            MatMut::from_column_major_slice_mut(&mut self.cov, n, n),
            BlockStructure::TriangularLower,
            Accum::Add,
            r,
            BlockStructure::Rectangular,
            r.transpose(),
            BlockStructure::Rectangular,
            1.0,
            Par::Seq,
        );
        for col in 0..n {
            for row in col + 1..n {
                self.cov[row * n + col] = self.cov[col * n + row];
            }
        }
        // Its factor: √decay·A through the same columns of R as rank-one
        // updates (O(μn²)); factored anew from C every n generations, so that
        // their rounding never builds up, and whenever an update fails.
        let carried = (self.generation + 1) % n as i64 != 0 && {
            let root = decay.sqrt();
            self.chol.iter_mut().for_each(|a| *a *= root);
            linalg::cholesky_rank_update(&mut self.chol, &mut roots)
        };
        if !carried {
            if let Err(e) = cholesky_into(&self.cov, n, &mut self.chol) {
                return self.refuse(format!("covariance lost positive definiteness: {e}"));
            }
        }

        // Gain and step size.
        for r in 0..n {
            for a in 0..f {
                self.gain[r * f + a] += delta_gain_t[(a, r)];
            }
        }
        self.sigma *= ((st.c_sigma / st.d_sigma) * (ps_norm / st.chi_n - 1.0)).exp();
        self.generation += 1;

        // Condition number, entropy and the pycma-style stops.
        let condition = self.condition_estimate(&mut shift);
        let log_det: f64 = (0..n).map(|i| self.chol[i * n + i].ln()).sum::<f64>() * 2.0; // diagonal: same in either layout
        let entropy = 0.5
            * (n as f64 * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
                + 2.0 * n as f64 * self.sigma.ln()
                + log_det);
        let history_len = HISTORY_BASE + (HISTORY_PER_DIM * n).div_ceil(lambda);
        self.best_history.push(samples[order[0]].reward);
        if self.best_history.len() > history_len {
            let excess = self.best_history.len() - history_len;
            self.best_history.drain(..excess);
        }
        let range = |v: &mut dyn Iterator<Item = f64>| {
            let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
                (lo.min(x), hi.max(x))
            });
            hi - lo
        };
        let tolx = settings.tolx * self.sigma0;
        let converged = if (0..n).all(|i| {
            self.sigma * self.cov[i * n + i].sqrt() < tolx
                && (self.sigma * self.path_c[i]).abs() < tolx
        }) {
            Some("tolx")
        } else if range(&mut advantage.iter().copied()) < settings.tolfun
            && range(&mut self.best_history.iter().copied()) < settings.tolfun
        {
            Some("tolfun")
        } else if condition > settings.max_condition {
            Some("max_condition")
        } else {
            None
        };
        let telemetry = Telemetry {
            generation: self.generation,
            entropy: Some(entropy),
            step_size: Some(self.sigma),
            condition_number: Some(condition),
            converged: converged.map(String::from),
            ..Telemetry::default()
        };
        self.last = Some(telemetry.clone());
        telemetry
    }

    /// λ_max/λ_min of C by power and inverse iteration, warm-started from the
    /// previous update's eigenvectors; `buf` is scratch of length n.
    fn condition_estimate(&mut self, buf: &mut [f64]) -> f64 {
        let n = self.dim;
        let c = &self.cov;
        let mut top = 0.0;
        for _ in 0..CONDITION_ITERATIONS {
            for (b, row) in buf.iter_mut().zip(c.chunks_exact(n)) {
                *b = linalg::dot(row, &self.top_eigvec);
            }
            top = linalg::dot(buf, &self.top_eigvec);
            self.top_eigvec.copy_from_slice(buf);
            normalize(&mut self.top_eigvec);
        }
        let mut bottom_inv = 0.0;
        for _ in 0..CONDITION_ITERATIONS {
            buf.copy_from_slice(&self.bottom_eigvec);
            linalg::forward_solve(&self.chol, buf);
            bottom_inv = buf.iter().map(|x| x * x).sum();
            linalg::backward_solve(&self.chol, buf);
            self.bottom_eigvec.copy_from_slice(buf);
            normalize(&mut self.bottom_eigvec);
        }
        top * bottom_inv
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::es::{ContextualEs, SamplePool};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    const PYCMA: &str = include_str!("../../tests/fixtures/pycma_sphere.json");

    fn plain(settings: &CcmaesSettings, x0: &[f64], sigma0: f64) -> CcmaesState {
        let features = FeatureMap::new(FeatureSpec::Linear, 0, 0).unwrap();
        let policy =
            LinearGaussianPolicy::isotropic(features, x0, &vec![sigma0; x0.len()]).unwrap();
        CcmaesState::new(settings, policy, sigma0, 0, 0).unwrap()
    }

    /// One generation: λ samples at the given contexts, rewards from `reward`.
    fn generation<R: Rng>(
        state: &CcmaesState,
        settings: &CcmaesSettings,
        rng: &mut R,
        mut context: impl FnMut(&mut R) -> Vec<f64>,
        reward: impl Fn(&[f64], &[f64]) -> f64,
    ) -> Vec<Sample> {
        (0..state.samples_needed(settings))
            .map(|_| {
                let s = context(rng);
                let theta = state.sample(&s, rng);
                Sample {
                    reward: reward(&s, &theta),
                    context: s,
                    theta,
                    generation: state.generation,
                }
            })
            .collect()
    }

    /// Evaluations until f < 1e-8 from x0 = 3·1, σ0 = 1 (None if a stop fired first).
    fn evaluations(f: fn(&[f64]) -> f64, n: usize, seed: u64) -> Option<usize> {
        let settings = CcmaesSettings::default();
        let mut state = plain(&settings, &vec![3.0; n], 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut evals = 0;
        while evals < 100_000 {
            let samples = generation(&state, &settings, &mut rng, |_| vec![], |_, x| -f(x));
            evals += samples.len();
            if samples.iter().any(|s| -s.reward < 1e-8) {
                return Some(evals);
            }
            if state
                .update(&settings, &samples, &Cancel::new())
                .unwrap()
                .converged
                .is_some()
            {
                return None;
            }
        }
        None
    }

    fn sphere(x: &[f64]) -> f64 {
        x.iter().map(|v| v * v).sum()
    }

    fn rosenbrock(x: &[f64]) -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
            .sum()
    }

    fn median(mut v: Vec<usize>) -> f64 {
        v.sort_unstable();
        let m = v.len() / 2;
        if v.len() % 2 == 1 {
            v[m] as f64
        } else {
            (v[m - 1] + v[m]) as f64 / 2.0
        }
    }

    fn compare_with_pycma(name: &str, f: fn(&[f64]) -> f64, dims: &[usize], tolerance: f64) {
        let reference: serde_json::Value = serde_json::from_str(PYCMA).unwrap();
        for &n in dims {
            let theirs = reference["functions"][name][n.to_string()]["median"]
                .as_f64()
                .unwrap();
            let runs: Vec<Option<usize>> = (1..=21).map(|seed| evaluations(f, n, seed)).collect();
            let reached: Vec<usize> = runs.iter().flatten().copied().collect();
            let ours = median(reached.clone());
            eprintln!(
                "{name} n={n}: ours {ours} ({} of 21 reached) vs pycma {theirs}",
                reached.len()
            );
            assert!(
                reached.len() >= 15,
                "{name} n={n}: only {} runs reached 1e-8",
                reached.len()
            );
            assert!(
                (ours / theirs - 1.0).abs() <= tolerance,
                "{name} n={n}: {ours} vs pycma {theirs}"
            );
        }
    }

    #[test]
    fn sphere_matches_pycma_evaluation_counts() {
        compare_with_pycma("sphere", sphere, &[2, 8, 15], 0.15);
    }

    #[test]
    fn rosenbrock_matches_pycma_evaluation_counts() {
        compare_with_pycma("rosenbrock", rosenbrock, &[2, 8], 0.25);
    }

    /// θ* = G s for a fixed 3 × 2 gain G; reward −‖θ − G s‖².
    const G: [[f64; 2]; 3] = [[1.0, -0.5], [0.3, 0.8], [-0.7, 0.2]];

    fn contextual_reward(s: &[f64], theta: &[f64]) -> f64 {
        -(0..3)
            .map(|i| (theta[i] - G[i][0] * s[0] - G[i][1] * s[1]).powi(2))
            .sum::<f64>()
    }

    fn uniform_context(rng: &mut ChaCha8Rng) -> Vec<f64> {
        vec![rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]
    }

    fn contextual_start(settings: &CcmaesSettings) -> CcmaesState {
        let features = FeatureMap::new(FeatureSpec::Linear, 2, 0).unwrap();
        let policy = LinearGaussianPolicy::isotropic(features, &[0.0; 3], &[1.0; 3]).unwrap();
        CcmaesState::new(settings, policy, 1.0, 2, 0).unwrap()
    }

    /// Mean regret of the greedy policy Kφ(s) over an 11 × 11 grid of [−1, 1]².
    fn grid_regret(state: &CcmaesState) -> f64 {
        let grid: Vec<f64> = (0..11).map(|i| -1.0 + 0.2 * i as f64).collect();
        let mut total = 0.0;
        for &a in &grid {
            for &b in &grid {
                total -= contextual_reward(&[a, b], &state.mean(&[a, b]));
            }
        }
        total / 121.0
    }

    fn run_contextual(settings: &CcmaesSettings, seed: u64, budget: usize) -> CcmaesState {
        let mut state = contextual_start(settings);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut evals = 0;
        while evals + state.samples_needed(settings) <= budget {
            let samples = generation(
                &state,
                settings,
                &mut rng,
                uniform_context,
                contextual_reward,
            );
            evals += samples.len();
            let t = state.update(settings, &samples, &Cancel::new()).unwrap();
            assert!(t.kept_old_policy.is_none(), "{t:?}");
        }
        state
    }

    #[test]
    fn contextual_sphere_reaches_bolero_regret() {
        // Default λ = 24 here (41 generations in 1,000 evaluations), and λ = 40.
        for (population, median_bar, max_bar) in [(None, 1e-4, 1e-3), (Some(40), 1e-4, 1e-4)] {
            let settings = CcmaesSettings {
                population,
                ..CcmaesSettings::default()
            };
            let mut regrets: Vec<f64> = (0..12)
                .map(|seed| grid_regret(&run_contextual(&settings, seed, 1000)))
                .collect();
            regrets.sort_by(f64::total_cmp);
            let median = (regrets[5] + regrets[6]) / 2.0;
            eprintln!("population {population:?}: median regret {median:.2e}, sorted {regrets:?}");
            assert!(
                median <= median_bar && regrets[11] <= max_bar,
                "{population:?}: {regrets:?}"
            );
        }
    }

    #[test]
    fn serde_round_trip_continues_bit_identically() {
        let settings = CcmaesSettings::default();
        let mut state = run_contextual(&settings, 3, 200);
        let json = serde_json::to_string(&state).unwrap();
        let mut restored: CcmaesState = serde_json::from_str(&json).unwrap();
        assert_eq!(restored, state);
        let mut rng = ChaCha8Rng::seed_from_u64(99);
        for _ in 0..5 {
            let samples = generation(
                &state,
                &settings,
                &mut rng,
                uniform_context,
                contextual_reward,
            );
            let mut rng_copy = rng.clone();
            assert_eq!(
                restored.sample(&[0.1, 0.2], &mut rng_copy),
                state.sample(&[0.1, 0.2], &mut rng.clone())
            );
            assert_eq!(
                restored
                    .update(&settings, &samples, &Cancel::new())
                    .unwrap(),
                state.update(&settings, &samples, &Cancel::new()).unwrap()
            );
            assert_eq!(restored, state);
        }
        let text = r#"{"population": 12, "baseline_features": {"kind": "linear"}}"#;
        let parsed: CcmaesSettings = serde_json::from_str(text).unwrap();
        assert_eq!(parsed.population, Some(12));
        assert_eq!(parsed.tolfun, 1e-11);
        assert_eq!(parsed.policy_features, FeatureSpec::Linear);
        assert_eq!(
            serde_json::from_str::<CcmaesSettings>("{}").unwrap(),
            CcmaesSettings::default()
        );
        assert!(serde_json::from_str::<CcmaesSettings>(r#"{"popsize": 3}"#).is_err());
    }

    #[test]
    fn bad_settings_and_inputs_are_refused() {
        let field = |s: CcmaesSettings| s.validate().unwrap_err().field;
        let base = CcmaesSettings::default;
        assert_eq!(
            field(CcmaesSettings {
                population: Some(1),
                ..base()
            }),
            "population"
        );
        assert_eq!(
            field(CcmaesSettings {
                tolx: -1.0,
                ..base()
            }),
            "tolx"
        );
        assert_eq!(
            field(CcmaesSettings {
                tolfun: f64::NAN,
                ..base()
            }),
            "tolfun"
        );
        assert_eq!(
            field(CcmaesSettings {
                max_condition: 1.0,
                ..base()
            }),
            "max_condition"
        );
        let rff = FeatureSpec::RandomFourier {
            count: 0,
            lengthscale: 1.0,
        };
        assert_eq!(
            field(CcmaesSettings {
                baseline_features: rff,
                ..base()
            }),
            "baseline_features"
        );
        let settings = base();
        let features = FeatureMap::new(FeatureSpec::Quadratic, 1, 0).unwrap();
        let policy = LinearGaussianPolicy::isotropic(features, &[0.0], &[1.0]).unwrap();
        let err = CcmaesState::new(&settings, policy.clone(), 1.0, 1, 0).unwrap_err();
        assert_eq!(err.field, "policy_features");
        let linear = LinearGaussianPolicy::isotropic(
            FeatureMap::new(FeatureSpec::Linear, 0, 0).unwrap(),
            &[0.0],
            &[1.0],
        )
        .unwrap();
        assert_eq!(
            CcmaesState::new(&settings, linear, 0.0, 0, 0)
                .unwrap_err()
                .field,
            "sigma0"
        );
        let mut state = plain(&settings, &[1.0, 2.0], 0.5);
        assert_eq!(
            ContextualEs::pool(&state, &settings),
            SamplePool::CurrentGeneration
        );
        assert_eq!(state.samples_needed(&settings), 6);
        let before = state.clone();
        let t = state.update(&settings, &[], &Cancel::new()).unwrap();
        assert!(t.kept_old_policy.unwrap().contains("need 6"));
        let nan = Sample {
            context: vec![],
            theta: vec![0.0, 0.0],
            reward: f64::NAN,
            generation: 0,
        };
        assert!(state
            .update(&settings, &vec![nan; 6], &Cancel::new())
            .unwrap()
            .kept_old_policy
            .is_some());
        assert_eq!(state.generation, before.generation);
        assert_eq!(state.policy(), before.policy());
    }

    #[test]
    fn initial_distribution_is_the_given_policy_and_constants_are_hansens() {
        let settings = CcmaesSettings::default();
        let features = FeatureMap::new(FeatureSpec::Linear, 1, 0).unwrap();
        let policy = LinearGaussianPolicy::isotropic(features, &[1.0, -1.0], &[0.5, 2.0]).unwrap();
        let state = CcmaesState::new(&settings, policy.clone(), 0.5, 1, 0).unwrap();
        assert_eq!(state.policy(), policy);
        assert_eq!(state.mean(&[0.3]), vec![1.0, -1.0]);
        // n = 10, λ = 10 (μ = 5): values from the tutorial's formulas.
        let st = Strategy::new(10, 10);
        assert!((st.mu_eff - 3.1672).abs() < 1e-3, "{}", st.mu_eff);
        assert!(
            (st.c_mu - 2.0 * (st.mu_eff - 2.0 + 1.0 / st.mu_eff) / (144.0 + st.mu_eff)).abs()
                < 1e-15
        );
        assert!((st.c_1 - 2.0 / (11.3f64.powi(2) + st.mu_eff)).abs() < 1e-15);
        assert!((st.chi_n - 3.0847).abs() < 1e-3, "{}", st.chi_n);
    }

    /// Reward of the 6-D ellipsoid f = Σ 10^(3i/5) x_i², rotated by nothing:
    /// C learns κ ≈ 1e3.
    fn ellipsoid(_: &[f64], x: &[f64]) -> f64 {
        -x.iter()
            .enumerate()
            .map(|(i, v)| 10f64.powf(3.0 * i as f64 / 5.0) * v * v)
            .sum::<f64>()
    }

    #[test]
    fn condition_estimate_tracks_the_exact_condition_number() {
        let settings = CcmaesSettings::default();
        let mut state = plain(&settings, &[3.0; 6], 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut telemetry = Telemetry::default();
        for _ in 0..400 {
            let samples = generation(&state, &settings, &mut rng, |_| vec![], ellipsoid);
            telemetry = state.update(&settings, &samples, &Cancel::new()).unwrap();
        }
        let exact =
            crate::es::condition_number(MatRef::from_row_major_slice(&state.cov, 6, 6)).unwrap();
        let estimate = telemetry.condition_number.unwrap();
        eprintln!(
            "condition estimate {estimate:.4e}, exact {exact:.4e}, {:?}",
            telemetry.converged
        );
        assert!(
            exact > 100.0 && (estimate / exact - 1.0).abs() < 0.01,
            "{estimate} vs {exact}"
        );
    }

    #[test]
    fn the_carried_factor_stays_the_factor_of_c() {
        // An ill-conditioned run (`ellipsoid`, κ → 1e3) for 3n
        // generations: the rank-one updates' factor against a fresh Cholesky
        // factorization of the updated C, generation by generation.
        let n = 6;
        let settings = CcmaesSettings::default();
        let mut state = plain(&settings, &[3.0; 6], 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut carried = 0;
        for _ in 0..3 * n {
            let samples = generation(&state, &settings, &mut rng, |_| vec![], ellipsoid);
            state.update(&settings, &samples, &Cancel::new()).unwrap();
            let mut fresh = vec![0.0; n * n];
            cholesky_into(&state.cov, n, &mut fresh).unwrap();
            let scale = fresh.iter().fold(0.0f64, |m, a| m.max(a.abs()));
            let gap = fresh
                .iter()
                .zip(&state.chol)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                gap <= 1e-12 * scale,
                "generation {}: {gap}",
                state.generation
            );
            carried += usize::from(fresh != state.chol);
        }
        // Every generation but each n-th carried its factor by rank-one updates
        // (which round differently from a factorization).
        assert!(carried >= 2 * n, "{carried} carried factors");
    }

    #[test]
    fn stops_fire_like_pycma() {
        let settings = CcmaesSettings::default();
        let mut state = plain(&settings, &[3.0; 4], 1.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut fired = None;
        for _ in 0..5000 {
            let samples = generation(&state, &settings, &mut rng, |_| vec![], |_, x| -sphere(x));
            fired = state
                .update(&settings, &samples, &Cancel::new())
                .unwrap()
                .converged;
            if fired.is_some() {
                break;
            }
        }
        // The sphere ends by tolfun (rewards ~1e-12) before σ reaches 1e-11.
        assert_eq!(fired.as_deref(), Some("tolfun"), "{:?}", state.last());
        let tight = CcmaesSettings {
            tolfun: 0.0,
            ..settings.clone()
        };
        let mut state = plain(&tight, &[3.0; 4], 1.0);
        let mut fired = None;
        for _ in 0..5000 {
            let samples = generation(&state, &tight, &mut rng, |_| vec![], |_, x| -sphere(x));
            fired = state
                .update(&tight, &samples, &Cancel::new())
                .unwrap()
                .converged;
            if fired.is_some() {
                break;
            }
        }
        assert_eq!(fired.as_deref(), Some("tolx"));
        let low = CcmaesSettings {
            max_condition: 1.0001,
            ..settings
        };
        let mut state = plain(&low, &[3.0; 4], 1.0);
        let samples = generation(&state, &low, &mut rng, |_| vec![], |_, x| -sphere(x));
        assert_eq!(
            state
                .update(&low, &samples, &Cancel::new())
                .unwrap()
                .converged
                .as_deref(),
            Some("max_condition")
        );
    }
}
