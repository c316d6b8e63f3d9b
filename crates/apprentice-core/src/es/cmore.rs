//! C-MORE: contextual model-based relative entropy stochastic search
//! (Abdolmaleki et al., NIPS 2015; contextual form as in Tangkaratt et al., AAAI 2017).
//!
//! # Update
//!
//! Let the old policy be q(θ|s) = N(K_q φ(s), Σ_q) with Σ_q = L Lᵀ. Every told
//! sample is whitened against it, z = L⁻¹(θ − K_q φ(s)), and its reward is
//! standardized (zero mean, unit variance). The reward model, fitted by ridge
//! regression on the monomials of (z, φ), is
//!
//! R(z, s) ≈ zᵀ Ã z + zᵀ W̃ φ(s) + φ(s)ᵀ E φ(s)
//!
//! (Ã symmetric D × D, W̃ D × F, E upper-triangular F × F; because φ₀ = 1 this
//! contains the linear term aᵀz, the constant and, for linear features, every
//! context-only monomial up to degree two). In θ the model is the same
//! quadratic: A = L⁻ᵀ Ã L⁻¹ and W = L⁻ᵀ W̃ − 2 A K_q. The fit runs twice: first all
//! coefficients, then Ã = U diag(a) Uᵀ is clipped to a_i ≤ −δ with
//! δ = 10⁻⁶·max(1, maxᵢ|aᵢ|) (negative definite), and W̃, E are refit on R − zᵀÃz.
//! The ridge solve uses the kernel (dual) form when there are fewer samples than
//! coefficients, with the quadratic kernel evaluated in O(N² D).
//!
//! The new policy maximizes E_s E_π[R] subject to E_s KL(π‖q) ≤ ε and
//! H(π) ≥ β = γ(H(q) − H₀) + H₀. With d_i = −2 aᵢ > 0 and F̃ = U diag(1/(η + dᵢ)) Uᵀ
//! = (η I − 2Ã)⁻¹ the Lagrangian solution is, for every context,
//!
//! K = K_q + L F̃ W̃ (i.e. K = F (η Σ_q⁻¹ K_q + W) with F = (η Σ_q⁻¹ − 2A)⁻¹),
//! Σ = (η + ω) L F̃ Lᵀ (= (η + ω) F).
//!
//! With pᵢ = (H Φ̂ Hᵀ)ᵢᵢ, H = Uᵀ W̃, Φ̂ = mean φφᵀ over the samples' contexts, the dual is
//!
//! g(η, ω) = ηε − ωβ_z + mean r(s) + ½ Σ pᵢ/(η+dᵢ) + ½ ω D ln 2π
//! + ½ (η+ω)(D ln(η+ω) − Σ ln(η+dᵢ)),
//!
//! where β_z = β − ½ ln|Σ_q| is the bound in whitened coordinates, with
//! ∂g/∂η = ε − KL(η, ω) and ∂g/∂ω = H(η, ω) − β. It is minimized exactly over
//! ω ≥ 0 in closed form (H is increasing in ω), and the resulting convex function
//! of η by bracketed bisection on ln η of its derivative ε − KL. If the new policy
//! fails a check, η is doubled (up to 8 times); the policy is accepted only if
//! its mean KL ≤ 1.1 ε and its entropy ≥ β, else the old one is kept.

use faer::linalg::triangular_solve::solve_lower_triangular_in_place;
use faer::{Mat, MatRef, Par, Side};
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::features::{FeatureMap, FeatureSpec};
use super::policy::{KlReference, LinearGaussianPolicy};
use super::{condition_number, EsSettingError, Sample, Telemetry};
use crate::budget::{Cancel, Cancelled};
use crate::linalg::{self, LinalgError};

/// Smallest η the dual solver returns (the KL bound is then inactive).
const ETA_MIN: f64 = 1e-10;
/// Largest η the dual solver tries.
const ETA_MAX: f64 = 1e15;
/// Retries with doubled η when a candidate policy fails its checks.
const RETRIES: usize = 8;
/// Default H₀ lies this many nats per dimension below the initial entropy (σ / 10⁶).
const MIN_ENTROPY_NATS_PER_DIM: f64 = 13.815_510_557_964_274; // ln 10⁶

/// Settings of C-MORE. Missing fields take their defaults.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MoreSettings {
    /// Bound ε on the mean KL(new ‖ old) per update (default 0.5).
    pub epsilon: f64,
    /// Entropy decay γ in β = γ(H(q) − H₀) + H₀, in (0, 1] (default 0.99; 1 forbids shrinking).
    pub gamma: f64,
    /// Fresh samples per update (default 50).
    pub samples_per_update: usize,
    /// Most recent samples the model is fitted on (default 250 = 5 generations). The
    /// quadratic model has D(D+1)/2 + DF + F(F+1)/2 coefficients; below that many
    /// samples it is determined only by the ridge, so raise this for large D.
    pub pool_size: usize,
    /// Context features φ of the policy (default linear, φ(s) = [1, s]).
    pub policy_features: FeatureSpec,
    /// Relative ridge λ of the model fit: λ = ridge · trace(XᵀX)/p on the whitened,
    /// standardized design (default 1e-6).
    pub ridge: f64,
    /// Minimum entropy H₀. Default (`None`): the initial entropy minus D ln 10⁶, i.e.
    /// the entropy of the initial covariance with every standard deviation divided by
    /// 10⁶ (the MORE paper and reference code use fixed values such as −75 or −25 D).
    pub min_entropy: Option<f64>,
}

impl Default for MoreSettings {
    fn default() -> Self {
        MoreSettings {
            epsilon: 0.5,
            gamma: 0.99,
            samples_per_update: 50,
            pool_size: 250,
            policy_features: FeatureSpec::Linear,
            ridge: 1e-6,
            min_entropy: None,
        }
    }
}

/// `Err` naming `field` unless `ok`.
fn require(ok: bool, field: &str, message: &str) -> Result<(), EsSettingError> {
    ok.then_some(())
        .ok_or_else(|| EsSettingError::new(field, message))
}

impl MoreSettings {
    /// Checks every field; the error names the first offending one.
    pub fn validate(&self) -> Result<(), EsSettingError> {
        let (eps, gamma, ridge) = (self.epsilon, self.gamma, self.ridge);
        require(eps.is_finite() && eps > 0.0, "epsilon", "must be > 0")?;
        require(gamma > 0.0 && gamma <= 1.0, "gamma", "must be in (0, 1]")?;
        let n = self.samples_per_update;
        require(n >= 2, "samples_per_update", "must be at least 2")?;
        let pool_ok = self.pool_size >= n;
        require(pool_ok, "pool_size", "must be at least samples_per_update")?;
        require(
            ridge.is_finite() && ridge >= 0.0,
            "ridge",
            "must be finite and >= 0",
        )?;
        let h0_ok = self.min_entropy.is_none_or(f64::is_finite);
        require(h0_ok, "min_entropy", "must be a finite number")?;
        let spec = self.policy_features.clone();
        FeatureMap::new(spec, 1, 0).map_err(|e| EsSettingError::new("policy_features", &e.0))?;
        Ok(())
    }
}

/// The serializable state of a C-MORE run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MoreState {
    /// The current search distribution π(θ|s) = N(Kφ(s), Σ).
    pub policy: LinearGaussianPolicy,
    /// Warm start for η: the last accepted temperature.
    pub eta: f64,
    /// Entropy multiplier ω of the last accepted update.
    pub omega: f64,
    /// Number of updates run.
    pub generation: i64,
    /// Resolved minimum entropy H₀.
    pub min_entropy: f64,
    /// Telemetry of the last update.
    pub last: Option<Telemetry>,
}

/// The reward model in whitened coordinates, Ã = −½ U diag(d) Uᵀ.
struct QuadModel {
    /// Eigenvectors U of Ã.
    u: Mat<f64>,
    /// Curvatures dᵢ = −2 aᵢ > 0.
    curv: Vec<f64>,
    /// Cross/linear coefficients W̃ (D × F).
    w: Mat<f64>,
    /// Fitted context-only part φᵀEφ at each sample.
    baseline: Vec<f64>,
}

/// The C-MORE dual in whitened coordinates, diagonalized by U.
struct Dual {
    /// Second moment Φ̂ = mean φφᵀ of the samples' features.
    phi2: Mat<f64>,
    curv: Vec<f64>,
    p: Vec<f64>,
    epsilon: f64,
    beta_z: f64,
    baseline: f64,
}

/// Appends v_i v_j for i ≤ j.
fn push_products(out: &mut Vec<f64>, v: &[f64]) {
    for i in 0..v.len() {
        for j in i..v.len() {
            out.push(v[i] * v[j]);
        }
    }
}

/// Design matrix with rows [z_i z_j (i ≤ j, if `quadratic`) | z_i φ_j | φ_i φ_j (i ≤ j)].
fn design(z: MatRef<'_, f64>, phi: MatRef<'_, f64>, quadratic: bool) -> Mat<f64> {
    let (n, d, f) = (z.nrows(), z.ncols(), phi.ncols());
    let p = if quadratic { d * (d + 1) / 2 } else { 0 } + d * f + f * (f + 1) / 2;
    let mut x = Mat::zeros(n, p);
    let mut row = Vec::with_capacity(p);
    for k in 0..n {
        row.clear();
        let zk: Vec<f64> = (0..d).map(|i| z[(k, i)]).collect();
        let fk: Vec<f64> = (0..f).map(|j| phi[(k, j)]).collect();
        if quadratic {
            push_products(&mut row, &zk);
        }
        row.extend(zk.iter().flat_map(|zi| fk.iter().map(move |fj| zi * fj)));
        push_products(&mut row, &fk);
        for (c, v) in row.iter().enumerate() {
            x[(k, c)] = *v;
        }
    }
    x
}

/// Dual ridge: α = (K + λI)⁻¹ y with λ = ridge · trace(K)/p (K = XXᵀ, p coefficients).
fn ridge_kernel(
    mut kernel: Mat<f64>,
    y: MatRef<'_, f64>,
    p: usize,
    ridge: f64,
) -> Result<Mat<f64>, LinalgError> {
    let n = kernel.nrows();
    let lambda = ridge * (0..n).map(|i| kernel[(i, i)]).sum::<f64>() / p as f64;
    for i in 0..n {
        kernel[(i, i)] += lambda;
    }
    let (l, _) = linalg::jittered_cholesky(kernel.as_ref())?;
    linalg::cholesky_solve(l.as_ref(), y)
}

/// Ridge coefficients of y on x: primal when n ≥ p, else the equivalent dual form.
fn ridge_any(x: MatRef<'_, f64>, y: MatRef<'_, f64>, ridge: f64) -> Result<Mat<f64>, LinalgError> {
    if x.nrows() >= x.ncols() {
        linalg::ridge_least_squares(x, y, ridge)
    } else {
        let alpha = ridge_kernel(x * x.transpose(), y, x.ncols(), ridge)?;
        Ok(x.transpose() * alpha)
    }
}

/// Fits the quadratic model (see the module docs) to whitened parameters `z` (N × D),
/// features `phi` (N × F) and standardized rewards `y` (N × 1).
fn fit_model(
    z: MatRef<'_, f64>,
    phi: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    ridge: f64,
) -> Result<QuadModel, LinalgError> {
    let (n, d, f) = (z.nrows(), z.ncols(), phi.ncols());
    let p1 = d * (d + 1) / 2 + d * f + f * (f + 1) / 2;
    // s_ij = s_ji: coefficient of z_i z_j (i ≤ j); Ã = ½(S + diag S).
    let s = if n >= p1 {
        let coef = ridge_any(design(z, phi, true).as_ref(), y, ridge)?;
        let mut s = Mat::zeros(d, d);
        let pairs = (0..d).flat_map(|i| (i..d).map(move |j| (i, j)));
        for (c, (i, j)) in pairs.enumerate() {
            (s[(i, j)], s[(j, i)]) = (coef[(c, 0)], coef[(c, 0)]);
        }
        s
    } else {
        // Kernel of the monomial features: ½((z·z')² + Σ zᵢ²z'ᵢ²) + (z·z')(φ·φ') + same for φ.
        let sq = |m: MatRef<'_, f64>| Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)].powi(2));
        let (gz, gp) = (z * z.transpose(), phi * phi.transpose());
        let (z2, p2) = (sq(z), sq(phi));
        let (qz, qp) = (&z2 * z2.transpose(), &p2 * p2.transpose());
        let kernel = Mat::from_fn(n, n, |i, j| {
            let (g, h) = (gz[(i, j)], gp[(i, j)]);
            0.5 * (g * g + qz[(i, j)]) + g * h + 0.5 * (h * h + qp[(i, j)])
        });
        let alpha = ridge_kernel(kernel, y, p1, ridge)?;
        z.transpose() * Mat::from_fn(n, d, |k, i| alpha[(k, 0)] * z[(k, i)])
    };
    let a = Mat::from_fn(
        d,
        d,
        |i, j| if i == j { s[(i, i)] } else { 0.5 * s[(i, j)] },
    );
    let eig = a
        .self_adjoint_eigen(Side::Lower)
        .map_err(|_| LinalgError::NonFinite { what: "model" })?;
    let raw: Vec<f64> = (0..d).map(|i| eig.S().column_vector()[i]).collect();
    let delta = 1e-6 * raw.iter().fold(1.0_f64, |m, v| m.max(v.abs()));
    let clipped: Vec<f64> = raw.iter().map(|v| v.min(-delta)).collect();
    let u = eig.U().to_owned();
    // Refit W̃ and E on y − zᵀÃz with Ã fixed.
    let zu = z * &u;
    let target = Mat::from_fn(n, 1, |k, _| {
        y[(k, 0)] - (0..d).map(|i| clipped[i] * zu[(k, i)].powi(2)).sum::<f64>()
    });
    let x2 = design(z, phi, false);
    let coef = ridge_any(x2.as_ref(), target.as_ref(), ridge)?;
    let w = Mat::from_fn(d, f, |i, j| coef[(i * f + j, 0)]);
    let baseline = (0..n)
        .map(|k| (d * f..x2.ncols()).map(|c| x2[(k, c)] * coef[(c, 0)]).sum())
        .collect();
    Ok(QuadModel {
        u,
        curv: clipped.iter().map(|v| -2.0 * v).collect(),
        w,
        baseline,
    })
}

impl Dual {
    fn new(model: &QuadModel, phi: MatRef<'_, f64>, epsilon: f64, beta_z: f64) -> Dual {
        let n = phi.nrows() as f64;
        let h = model.u.transpose() * &model.w;
        let phi2 = phi.transpose() * phi * (1.0 / n);
        let hphi = &h * &phi2;
        let p = (0..h.nrows())
            .map(|i| (0..h.ncols()).map(|j| hphi[(i, j)] * h[(i, j)]).sum())
            .collect();
        Dual {
            phi2,
            curv: model.curv.clone(),
            p,
            epsilon,
            beta_z,
            baseline: model.baseline.iter().sum::<f64>() / n,
        }
    }

    /// g(η, ω) and its gradient (ε − KL, H − β).
    fn dual(&self, eta: f64, omega: f64) -> (f64, [f64; 2]) {
        let dim = self.curv.len() as f64;
        let (mut log_sum, mut inv_sum, mut p1, mut p2) = (0.0, 0.0, 0.0, 0.0);
        for (d, p) in self.curv.iter().zip(&self.p) {
            let e = eta + d;
            log_sum += e.ln();
            inv_sum += 1.0 / e;
            p1 += p / e;
            p2 += p / (e * e);
        }
        let total = eta + omega;
        let two_pi = 2.0 * std::f64::consts::PI;
        let log_det_term = dim * total.ln() - log_sum;
        let value = eta * self.epsilon - omega * self.beta_z
            + self.baseline
            + 0.5 * p1
            + 0.5 * omega * dim * two_pi.ln()
            + 0.5 * total * log_det_term;
        let kl = 0.5 * (total * inv_sum + p2 - dim - log_det_term);
        let entropy = 0.5 * (dim * (two_pi.ln() + 1.0) + log_det_term);
        (value, [self.epsilon - kl, entropy - self.beta_z])
    }

    /// The minimizing ω ≥ 0 for this η: the entropy just above β.
    fn omega_for(&self, eta: f64) -> f64 {
        let dim = self.curv.len() as f64;
        let log_sum: f64 = self.curv.iter().map(|d| (eta + d).ln()).sum();
        let target = self.beta_z + 1e-9 * (1.0 + self.beta_z.abs());
        let two_pi_e = 2.0 * std::f64::consts::PI * std::f64::consts::E;
        let log_total = (2.0 * target - dim * two_pi_e.ln() + log_sum) / dim;
        (log_total.exp() - eta).max(0.0)
    }

    /// η minimizing g(η, ω*(η)), from the warm start `eta0`.
    fn solve(&self, eta0: f64) -> f64 {
        // KL above the bound (NaN counts as above).
        let above = |t: f64| {
            let eta = t.exp();
            let slack = self.dual(eta, self.omega_for(eta)).1[0];
            slack.is_nan() || slack < 0.0
        };
        let (t_min, t_max, step) = (ETA_MIN.ln(), ETA_MAX.ln(), 4f64.ln());
        let t0 = eta0.clamp(ETA_MIN, ETA_MAX).ln();
        let (mut lo, mut hi) = (t0, t0);
        if above(t0) {
            while above(hi) {
                if hi >= t_max {
                    return ETA_MAX;
                }
                lo = hi;
                hi = (hi + step).min(t_max);
            }
        } else {
            loop {
                if lo <= t_min {
                    return ETA_MIN;
                }
                hi = lo;
                lo = (lo - step).max(t_min);
                if above(lo) {
                    break;
                }
            }
        }
        while hi - lo > 1e-11 {
            let mid = 0.5 * (lo + hi);
            if above(mid) {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        hi.exp()
    }
}

/// Inputs of an update: whitened z (N × D), φ (N × F), standardized rewards (N × 1)
/// and the old Cholesky factor L.
type Inputs = (Mat<f64>, Mat<f64>, Mat<f64>, Mat<f64>);

/// An accepted candidate: policy, η, ω, KL, entropy.
type Candidate = (LinearGaussianPolicy, f64, f64, f64, f64);

impl MoreState {
    /// A run starting from `policy` for contexts of dimension `context_dim`.
    pub fn new(
        settings: &MoreSettings,
        policy: LinearGaussianPolicy,
        context_dim: usize,
    ) -> Result<Self, EsSettingError> {
        settings.validate()?;
        let features = &policy.features;
        policy.check_features(&settings.policy_features, context_dim)?;
        let (d, (gain, cov)) = (policy.dim, (&policy.gain, &policy.covariance));
        let shapes = d > 0 && gain.len() == d * features.dim() && cov.len() == d * d;
        let finite = gain.iter().chain(cov).all(|v| v.is_finite());
        require(
            shapes && finite,
            "policy",
            "gain or covariance has a bad shape or value",
        )?;
        let entropy = (policy.entropy())
            .map_err(|e| EsSettingError::new("policy", format!("covariance: {e}")))?;
        let min_entropy = settings
            .min_entropy
            .unwrap_or(entropy - d as f64 * MIN_ENTROPY_NATS_PER_DIM);
        Ok(MoreState {
            policy,
            eta: 1.0,
            omega: 0.0,
            generation: 0,
            min_entropy,
            last: None,
        })
    }

    /// A draw θ ~ π(·|s).
    pub fn sample<R: Rng>(&self, context: &[f64], rng: &mut R) -> Result<Vec<f64>, LinalgError> {
        self.policy.sample(context, rng)
    }

    /// The greedy parameters Kφ(s).
    pub fn mean(&self, context: &[f64]) -> Vec<f64> {
        self.policy.mean(context)
    }

    /// One C-MORE update from `samples` (see the module docs). On failure the old
    /// policy is kept and `kept_old_policy` says why; the generation advances either way.
    pub fn update(
        &mut self,
        settings: &MoreSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Telemetry, Cancelled> {
        self.generation += 1;
        let mut telemetry = Telemetry {
            generation: self.generation,
            ..Telemetry::default()
        };
        let outcome = self.try_update(settings, samples, cancel);
        cancel.check()?;
        match outcome {
            Ok((policy, eta, omega, kl, entropy)) => {
                self.policy = policy;
                (self.eta, self.omega) = (eta, omega);
                telemetry.kl = Some(kl);
                telemetry.entropy = Some(entropy);
            }
            Err(reason) => {
                telemetry.kl = Some(0.0);
                telemetry.entropy = self.policy.entropy().ok();
                telemetry.kept_old_policy = Some(reason);
            }
        }
        telemetry.eta = Some(self.eta);
        telemetry.omega = Some(self.omega);
        telemetry.condition_number = condition_number(self.policy.covariance_mat().as_ref());
        self.last = Some(telemetry.clone());
        Ok(telemetry)
    }

    /// Checked, whitened and standardized inputs of an update.
    fn inputs(&self, samples: &[Sample]) -> Result<Inputs, String> {
        let old = &self.policy;
        let (n, d, c) = (samples.len(), old.dim, old.features.context_dim);
        if n < 2 {
            return Err(format!("need at least 2 samples, got {n}"));
        }
        if let Some(bad) = samples.iter().position(|s| {
            s.theta.len() != d
                || s.context.len() != c
                || !s.reward.is_finite()
                || s.theta.iter().chain(&s.context).any(|v| !v.is_finite())
        }) {
            return Err(format!(
                "sample {bad} has a wrong shape or a non-finite value"
            ));
        }
        let mean = samples.iter().map(|s| s.reward).sum::<f64>() / n as f64;
        let var = samples
            .iter()
            .map(|s| (s.reward - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        let sd = var.sqrt();
        if sd <= 1e-12 * (1.0 + mean.abs()) {
            return Err("rewards are constant".into());
        }
        let y = Mat::from_fn(n, 1, |k, _| (samples[k].reward - mean) / sd);
        let contexts: Vec<Vec<f64>> = samples.iter().map(|s| s.context.clone()).collect();
        let phi = old.features.design(&contexts);
        let (chol, _) =
            linalg::jittered_cholesky(old.covariance_mat().as_ref()).map_err(|e| e.to_string())?;
        let mut zt =
            Mat::from_fn(d, n, |i, k| samples[k].theta[i]) - old.gain_mat() * phi.transpose();
        solve_lower_triangular_in_place(chol.as_ref(), zt.as_mut(), Par::Seq);
        Ok((zt.transpose().to_owned(), phi, y, chol))
    }

    /// The entropy bound β = γ(H(q) − H₀) + H₀ of the next update.
    fn entropy_bound(&self, settings: &MoreSettings) -> Result<f64, LinalgError> {
        let h = self.policy.entropy()?;
        Ok(settings.gamma * (h - self.min_entropy) + self.min_entropy)
    }

    /// The candidate policy, or why the old one is kept; stops early (with an
    /// error the caller drops) once `cancel` is raised.
    fn try_update(
        &self,
        settings: &MoreSettings,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Candidate, String> {
        let old = &self.policy;
        let err = |e: LinalgError| e.to_string();
        let stop = || cancel.check().map_err(|e| e.to_string());
        let (z, phi, y, chol) = self.inputs(samples)?;
        stop()?;
        let model = fit_model(z.as_ref(), phi.as_ref(), y.as_ref(), settings.ridge).map_err(err)?;
        let beta = self.entropy_bound(settings).map_err(err)?;
        let beta_z = beta - 0.5 * linalg::log_det_from_cholesky(chol.as_ref());
        let dual = Dual::new(&model, phi.as_ref(), settings.epsilon, beta_z);
        let mut eta = dual.solve(self.eta);
        let mut reason = String::new();
        for _ in 0..=RETRIES {
            stop()?;
            let omega = dual.omega_for(eta);
            let policy = candidate(old, &model, chol.as_ref(), eta, omega);
            match kl_and_entropy(&policy, old, chol.as_ref(), dual.phi2.as_ref()) {
                Ok((kl, h)) if kl <= 1.1 * settings.epsilon && h >= beta => {
                    return Ok((policy, eta, omega, kl, h));
                }
                Ok((kl, h)) => {
                    let eps = settings.epsilon;
                    reason = format!("KL {kl:.4} (bound {eps}), entropy {h:.4} (bound {beta:.4})")
                }
                Err(e) => reason = format!("candidate covariance: {e}"),
            }
            eta *= 2.0;
        }
        Err(reason)
    }
}

/// Mean KL(new ‖ old) over contexts with feature second moment `phi2` = mean φφᵀ,
/// and the entropy of `new`, evaluated from the policies' matrices (`old_chol` = L).
fn kl_and_entropy(
    new: &LinearGaussianPolicy,
    old: &LinearGaussianPolicy,
    old_chol: MatRef<'_, f64>,
    phi2: MatRef<'_, f64>,
) -> Result<(f64, f64), LinalgError> {
    let (new_chol, _) = linalg::jittered_cholesky(new.covariance_mat().as_ref())?;
    let reference = KlReference::new(old, old_chol.to_owned(), phi2.to_owned());
    let kl = reference.kl(new.gain_mat().as_ref(), new_chol.as_ref());
    Ok((kl, linalg::gaussian_entropy(new_chol.as_ref())))
}

/// The closed-form policy for (η, ω): K = K_q + L F̃ W̃, Σ = (η+ω) L F̃ Lᵀ.
fn candidate(
    old: &LinearGaussianPolicy,
    model: &QuadModel,
    chol: MatRef<'_, f64>,
    eta: f64,
    omega: f64,
) -> LinearGaussianPolicy {
    let d = old.dim;
    let lu = chol * &model.u;
    let scaled = Mat::from_fn(d, d, |i, j| lu[(i, j)] / (eta + model.curv[j]));
    let gain = old.gain_mat() + &scaled * (model.u.transpose() * &model.w);
    let cov = &scaled * lu.transpose() * (eta + omega);
    let sym = Mat::from_fn(d, d, |i, j| 0.5 * (cov[(i, j)] + cov[(j, i)]));
    LinearGaussianPolicy::new(old.features.clone(), gain.as_ref(), sym.as_ref())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::es::{ContextualEs, SamplePool};
    use faer::linalg::solvers::DenseSolveCore;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    type Reward<'a> = Box<dyn Fn(&[f64], &[f64]) -> f64 + 'a>;

    fn normal(rng: &mut ChaCha8Rng, r: usize, c: usize, scale: f64) -> Mat<f64> {
        Mat::from_fn(r, c, |_, _| scale * rng.sample::<f64, _>(StandardNormal))
    }

    fn start(gain: Mat<f64>, cov: Mat<f64>, c: usize, s: &MoreSettings) -> MoreState {
        let features = FeatureMap::new(FeatureSpec::Linear, c, 0).unwrap();
        let policy = LinearGaussianPolicy::new(features, gain.as_ref(), cov.as_ref());
        MoreState::new(s, policy, c).unwrap()
    }

    /// A state with a random gain and covariance, and a reward −Σ wᵢ(θᵢ − (Gs)ᵢ)² + extra.
    fn random_problem(
        seed: u64,
        d: usize,
        c: usize,
        convex0: bool,
    ) -> (MoreState, Reward<'static>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let m = normal(&mut rng, d, d, 0.4);
        let cov = &m * m.transpose() + Mat::<f64>::identity(d, d) * 0.3;
        let state = start(
            normal(&mut rng, d, c + 1, 0.5),
            cov,
            c,
            &MoreSettings::default(),
        );
        let g = normal(&mut rng, d, c, 1.0);
        let reward = move |t: &[f64], s: &[f64]| {
            let gs = |i: usize| (0..c).map(|j| g[(i, j)] * s[j]).sum::<f64>();
            let w = |i: usize| {
                if convex0 && i == 0 {
                    -1.0
                } else {
                    1.0 + i as f64
                }
            };
            0.2 * t[0] * t[1]
                - (0..d)
                    .map(|i| w(i) * (t[i] - gs(i) - 0.3).powi(2))
                    .sum::<f64>()
        };
        (state, Box::new(reward))
    }

    fn draw(state: &MoreState, rng: &mut ChaCha8Rng, n: usize, r: &Reward<'_>) -> Vec<Sample> {
        let c = state.policy.features.context_dim;
        let mut one = || {
            let context: Vec<f64> = (0..c).map(|_| rng.random_range(-1.0..1.0)).collect();
            let theta = state.sample(&context, rng).unwrap();
            let reward = r(&theta, &context);
            Sample {
                context,
                theta,
                reward,
                generation: state.generation,
            }
        };
        (0..n).map(|_| one()).collect()
    }

    /// Inputs, model, dual and β of an update as `try_update` builds them.
    fn prepare(state: &MoreState, samples: &[Sample]) -> (Inputs, QuadModel, Dual, f64) {
        let inputs = state.inputs(samples).unwrap();
        let (z, phi, y, chol) = (&inputs.0, &inputs.1, &inputs.2, &inputs.3);
        let model = fit_model(z.as_ref(), phi.as_ref(), y.as_ref(), 1e-6).unwrap();
        let beta = state.entropy_bound(&MoreSettings::default()).unwrap();
        let beta_z = beta - 0.5 * linalg::log_det_from_cholesky(chol.as_ref());
        let dual = Dual::new(&model, phi.as_ref(), 0.5, beta_z);
        (inputs, model, dual, beta)
    }

    /// Ã = −½ U diag(d) Uᵀ and A = L⁻ᵀ Ã L⁻¹ with L⁻¹.
    fn model_matrices(model: &QuadModel, chol: &Mat<f64>) -> (Mat<f64>, Mat<f64>, Mat<f64>) {
        let d = model.curv.len();
        let at =
            Mat::from_fn(d, d, |i, j| -0.5 * model.curv[j] * model.u[(i, j)]) * model.u.transpose();
        let mut li = Mat::identity(d, d);
        solve_lower_triangular_in_place(chol.as_ref(), li.as_mut(), Par::Seq);
        (li.transpose() * &at * &li, at, li)
    }

    /// Mean over samples of φᵀ M φ, and ln det.
    fn mean_form(phi: &Mat<f64>, m: &Mat<f64>) -> f64 {
        (phi * m * phi.transpose()).diagonal().column_vector().sum() / phi.nrows() as f64
    }
    fn ln_det(m: Mat<f64>) -> f64 {
        linalg::log_det_from_cholesky(linalg::jittered_cholesky(m.as_ref()).unwrap().0.as_ref())
    }

    #[test]
    fn dual_matches_the_matrix_form_kl_entropy_and_finite_differences() {
        let (state, reward) = random_problem(1, 4, 2, false);
        let samples = draw(&state, &mut ChaCha8Rng::seed_from_u64(2), 60, &reward);
        let ((_, phi, _, chol), model, dual, beta) = prepare(&state, &samples);
        let contexts: Vec<Vec<f64>> = samples.iter().map(|s| s.context.clone()).collect();
        let (d, eps, two_pi) = (4, 0.5, std::f64::consts::TAU);
        // θ-space model: A, W = L⁻ᵀW̃ − 2AK_q, r_θ = r + φᵀ(K_qᵀAK_q − K_qᵀL⁻ᵀW̃)φ.
        let (kq, sigma) = (state.policy.gain_mat(), state.policy.covariance_mat());
        let (a, _, li) = model_matrices(&model, &chol);
        let lw = li.transpose() * &model.w;
        let w = &lw - &a * &kq * 2.0;
        let si = li.transpose() * &li;
        let r_theta = kq.transpose() * &a * &kq - kq.transpose() * &lw;
        let base = dual.baseline + mean_form(&phi, &r_theta);
        for (eta, omega) in [(0.3, 0.7), (2.0, 0.05), (10.0, 3.0)] {
            let (value, grad) = dual.dual(eta, omega);
            let lambda = &si * eta - &a * 2.0;
            let f = lambda.as_ref().llt(Side::Lower).unwrap().inverse();
            let m = &si * &kq * eta + &w;
            let inner = m.transpose() * &f * &m - kq.transpose() * &si * &kq * eta;
            let expected = eta * eps - omega * beta + base + 0.5 * mean_form(&phi, &inner)
                - 0.5 * eta * (d as f64 * two_pi.ln() + ln_det(sigma.clone()))
                + 0.5 * (eta + omega) * ln_det(&f * (two_pi * (eta + omega)));
            assert!(
                (value - expected).abs() < 1e-9 * (1.0 + expected.abs()),
                "{value} {expected}"
            );
            // The gradient is (ε − KL, H − β) of the closed-form policy.
            let policy = candidate(&state.policy, &model, chol.as_ref(), eta, omega);
            let kl = policy.mean_kl_from(&state.policy, &contexts).unwrap();
            let h = policy.entropy().unwrap();
            assert!(
                (grad[0] - (eps - kl)).abs() < 1e-9 * (1.0 + kl),
                "{grad:?} {kl}"
            );
            assert!((grad[1] - (h - beta)).abs() < 1e-9 * (1.0 + beta.abs()));
            let own = kl_and_entropy(&policy, &state.policy, chol.as_ref(), dual.phi2.as_ref());
            let (kl2, h2) = own.unwrap();
            assert!(
                (kl2 - kl).abs() < 1e-10 * (1.0 + kl) && (h2 - h).abs() < 1e-10 * (1.0 + h.abs())
            );
            // Central finite differences.
            let (he, hw) = (1e-5 * eta, 1e-5 * omega);
            let fd_eta = (dual.dual(eta + he, omega).0 - dual.dual(eta - he, omega).0) / (2.0 * he);
            let fd_omega =
                (dual.dual(eta, omega + hw).0 - dual.dual(eta, omega - hw).0) / (2.0 * hw);
            for (fd, an) in [(fd_eta, grad[0]), (fd_omega, grad[1])] {
                assert!(
                    (fd - an).abs() < 1e-6 * an.abs(),
                    "fd {fd} vs analytic {an}"
                );
            }
        }
    }

    #[test]
    fn clipped_model_is_negative_definite_and_the_refit_helps() {
        // Convex along θ₀: the raw fit is indefinite and gets clipped.
        let (state, reward) = random_problem(3, 3, 1, true);
        let samples = draw(&state, &mut ChaCha8Rng::seed_from_u64(4), 80, &reward);
        let ((z, phi, y, chol), model, _, _) = prepare(&state, &samples);
        assert!(model.curv.iter().any(|&c| c < 1e-5), "{:?}", model.curv);
        let (a, at, _) = model_matrices(&model, &chol);
        let eig = a.self_adjoint_eigenvalues(Side::Lower).unwrap();
        assert!(eig.iter().all(|&e| e < 0.0), "{eig:?}");
        let n = samples.len();
        let quad = (&z * &at * z.transpose())
            .diagonal()
            .column_vector()
            .to_owned();
        let lin = (&z * &model.w * phi.transpose())
            .diagonal()
            .column_vector()
            .to_owned();
        let residual = |k: usize| y[(k, 0)] - quad[k] - lin[k] - model.baseline[k];
        let rss_refit: f64 = (0..n).map(|k| residual(k).powi(2)).sum();
        // Ã kept, linear/cross terms dropped: only the context terms refit.
        let target = Mat::from_fn(n, 1, |k, _| y[(k, 0)] - quad[k]);
        let x = design(Mat::<f64>::zeros(n, 0).as_ref(), phi.as_ref(), false);
        let coef = ridge_any(x.as_ref(), target.as_ref(), 1e-6).unwrap();
        let rss_drop = (&target - &x * &coef).squared_norm_l2();
        assert!(rss_refit < 0.5 * rss_drop, "{rss_refit} vs {rss_drop}");
    }

    /// Contextual sphere in [−1, 1]^C: θ* = G s, reward −‖θ − G s‖², start N(0, I).
    fn sphere(d: usize, c: usize, seed: u64, s: &MoreSettings) -> (MoreState, Reward<'static>) {
        let g = normal(&mut ChaCha8Rng::seed_from_u64(seed), d, c, 1.0);
        let state = start(Mat::zeros(d, c + 1), Mat::identity(d, d), c, s);
        let reward = move |t: &[f64], s: &[f64]| {
            let gs = |i: usize| (0..s.len()).map(|j| g[(i, j)] * s[j]).sum::<f64>();
            -(0..t.len()).map(|i| (t[i] - gs(i)).powi(2)).sum::<f64>()
        };
        (state, Box::new(reward))
    }

    #[test]
    fn accepted_updates_respect_the_kl_and_entropy_bounds() {
        for gamma in [0.99, 1.0] {
            let settings = MoreSettings {
                gamma,
                ..MoreSettings::default()
            };
            let (mut state, reward) = sphere(3, 2, 5, &settings);
            let (h_old, beta) = (
                state.policy.entropy().unwrap(),
                state.entropy_bound(&settings),
            );
            let samples = draw(&state, &mut ChaCha8Rng::seed_from_u64(6), 50, &reward);
            let t = state.update(&settings, &samples, &Cancel::new()).unwrap();
            let (kl, h) = (t.kl.unwrap(), t.entropy.unwrap());
            assert!(t.kept_old_policy.is_none() && t.generation == 1, "{t:?}");
            assert!(
                kl <= 0.55 && (kl - 0.5).abs() < 0.05 && h >= beta.unwrap(),
                "{t:?}"
            );
            assert!(
                gamma < 1.0 || (h >= h_old && t.omega.unwrap() > 0.0),
                "{t:?}"
            );
            assert!(t.condition_number.unwrap() >= 1.0);
        }
    }

    #[test]
    fn bad_samples_keep_the_old_policy() {
        let settings = MoreSettings::default();
        let (mut state, _) = sphere(2, 1, 1, &settings);
        let before = state.policy.clone();
        let flat = |i: usize| Sample {
            context: vec![0.1 * i as f64],
            theta: vec![i as f64, 1.0],
            reward: 3.0,
            generation: 0,
        };
        let samples: Vec<Sample> = (0..5).map(flat).collect();
        let t = state.update(&settings, &samples, &Cancel::new()).unwrap();
        assert_eq!(t.kept_old_policy.as_deref(), Some("rewards are constant"));
        assert_eq!(
            (&state.policy, state.generation, t.kl),
            (&before, 1, Some(0.0))
        );
        let t = state
            .update(&settings, &samples[..1], &Cancel::new())
            .unwrap();
        assert!(t.kept_old_policy.unwrap().contains("at least 2"));
    }

    #[test]
    fn serde_round_trip_continues_bit_identically() {
        let settings = MoreSettings::default();
        let (mut state, reward) = sphere(3, 2, 7, &settings);
        let (mut rng, mut pool) = (ChaCha8Rng::seed_from_u64(8), Vec::new());
        for _ in 0..4 {
            pool.extend(draw(&state, &mut rng, 50, &reward));
            state.update(&settings, &pool, &Cancel::new()).unwrap();
        }
        let json = serde_json::to_string(&state).unwrap();
        let mut restored: MoreState = serde_json::from_str(&json).unwrap();
        assert_eq!(restored, state);
        let (mut rng2, mut pool2) = (rng.clone(), pool.clone());
        for _ in 0..3 {
            pool.extend(draw(&state, &mut rng, 50, &reward));
            state.update(&settings, &pool, &Cancel::new()).unwrap();
            pool2.extend(draw(&restored, &mut rng2, 50, &reward));
            restored.update(&settings, &pool2, &Cancel::new()).unwrap();
        }
        assert_eq!(restored, state);
    }

    #[test]
    fn contextual_sphere_regret_improves_a_hundredfold() {
        let settings = MoreSettings::default();
        let (mut state, reward) = sphere(3, 2, 11, &settings);
        let grid: Vec<Vec<f64>> = (0..121)
            .map(|k| vec![-1.0 + 0.2 * (k / 11) as f64, -1.0 + 0.2 * (k % 11) as f64])
            .collect();
        let regret =
            |st: &MoreState| grid.iter().map(|s| -reward(&st.mean(s), s)).sum::<f64>() / 121.0;
        let (initial, n) = (
            regret(&state),
            ContextualEs::samples_needed(&state, &settings),
        );
        let SamplePool::Recent(keep) = ContextualEs::pool(&state, &settings) else {
            panic!()
        };
        let (mut rng, mut pool, mut kept) = (ChaCha8Rng::seed_from_u64(12), Vec::new(), 0);
        for _ in 0..1000 / n {
            pool.extend(draw(&state, &mut rng, n, &reward));
            let t = state
                .update(
                    &settings,
                    &pool[pool.len().saturating_sub(keep)..],
                    &Cancel::new(),
                )
                .unwrap();
            kept += usize::from(t.kept_old_policy.is_some());
        }
        let last = regret(&state);
        println!(
            "sphere regret {initial:.4e} -> {last:.4e} ({:.2e}x), kept {kept}",
            initial / last
        );
        assert!(initial / last >= 100.0);
    }

    #[test]
    fn settings_defaults_and_validation() {
        let defaults: MoreSettings = serde_json::from_str("{}").unwrap();
        assert_eq!(defaults, MoreSettings::default());
        assert!(defaults.validate().is_ok());
        assert!(serde_json::from_str::<MoreSettings>(r#"{"epsilom": 1}"#).is_err());
        let with = |f: fn(&mut MoreSettings)| {
            let mut s = defaults.clone();
            f(&mut s);
            s.validate().unwrap_err().field
        };
        assert_eq!(with(|s| s.epsilon = 0.0), "epsilon");
        assert_eq!(with(|s| s.gamma = 1.5), "gamma");
        assert_eq!(with(|s| s.samples_per_update = 1), "samples_per_update");
        assert_eq!(with(|s| s.pool_size = 10), "pool_size");
        assert_eq!(with(|s| s.ridge = -1.0), "ridge");
        assert_eq!(with(|s| s.min_entropy = Some(f64::NAN)), "min_entropy");
        let rff = |s: &mut MoreSettings| {
            s.policy_features = FeatureSpec::RandomFourier {
                count: 0,
                lengthscale: 1.0,
            }
        };
        assert_eq!(with(rff), "policy_features");
        let (state, _) = sphere(2, 1, 0, &defaults);
        let quadratic = MoreSettings {
            policy_features: FeatureSpec::Quadratic,
            ..defaults.clone()
        };
        let err = |s: &MoreSettings, c| {
            MoreState::new(s, state.policy.clone(), c)
                .unwrap_err()
                .field
        };
        assert_eq!(
            (err(&quadratic, 1), err(&defaults, 2)),
            ("policy_features".into(), "policy_features".into())
        );
        let h0 = state.policy.entropy().unwrap() - 2.0 * 1e6f64.ln();
        assert!((state.min_entropy - h0).abs() < 1e-9);
    }
}
