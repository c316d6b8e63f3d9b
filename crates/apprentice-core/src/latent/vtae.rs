//! The variational trajectory autoencoder (VTAE) of Fabisch et al. as a latent
//! kind, and its `vae` ablation (the same network without the trajectory layer).
//!
//! A demonstration is a trajectory X ∈ R^{T×D} (the task's trajectory shape),
//! flattened dof-major to F = T·D features (`x[d·T + t]`).
//!
//! * Encoder: dense F → F/2 → F/4 → F/8, each followed by a learnable scalar
//!   scale (init 0.1) and a leaky ReLU (slope 0.01); linear heads μ and log σ²
//!   (F/8 → Q).
//! * Decoder: an ε-path Q → F/8 → F/4 (scale, leaky ReLU each) → F with a fixed
//!   factor 1/dt, and (VTAE only) an x₀-path Q → D → D (scale, leaky ReLU each)
//!   → D (linear).
//! * Trajectory layer (no parameters): X[:, d] = x₀[d] + L ε[:, d], L the
//!   Cholesky factor of the leading T×T block of (AᵀA)⁻¹, A the second-difference
//!   matrix (x_t − 2x_{t−1} + x_{t−2})/Δt² of 2T steps ((2T + 2) × 2T). The `vae`
//!   variant takes ε as the trajectory.
//! * Loss of a batch: Σ (X̂ − X)² + β·KL(N(μ, σ²) ‖ N(0, I)), z = μ + σ·ξ with ξ
//!   from the fit's ChaCha8 stream; Adam over mini-batches of a seeded
//!   permutation of the demonstrations every epoch (the last batch of an epoch
//!   may be smaller, so every demonstration is used every epoch).
//!
//! The fitted body decodes a latent point to a trajectory and that trajectory to
//! the task's weights ([`TrajectoryCodec`]); it encodes weights by decoding them
//! to a trajectory and taking μ. Trajectories are in the task's units (no
//! standardization, as in the paper's code: the trajectory layer needs them).

use std::sync::{Arc, OnceLock};

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::DenseSolveCore;
use faer::{Accum, Mat, MatRef, Par, Side};
use rand::seq::SliceRandom;
use rand::{Rng, RngCore};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::{
    tagged, untagged, Family, FitShape, FitStep, FittedLatent, KindFit, LatentError, LatentKind,
    ModelSettings, Scaler, Training, TrajectoryCodec, WeightLayout,
};
use crate::budget::{Cost, StepKind};
use crate::nn::{backward_chain, forward_chain, Activation, Adam, Dense};
use crate::settings::{from_value_strict, SettingError};

/// The `vtae` kind.
pub(super) struct VtaeFamily;

/// The tag of a VTAE body in the stored state.
const TAG: &str = "vtae";

/// Initial value of every learnable scale.
const INIT_SCALE: f64 = 0.1;
/// Largest accepted `epochs`.
const MAX_EPOCHS: usize = 100_000;
/// Smallest trajectory (T·D features) the encoder's F/8 layer can have.
pub(super) const MIN_FEATURES: usize = 8;

/// Which network: the VTAE, or the VAE ablation without the trajectory layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// With the trajectory layer and the x₀-path (the default).
    #[default]
    Vtae,
    /// Without: the ε-path's output is the trajectory.
    Vae,
}

impl Variant {
    /// The setting's value, `vtae` or `vae`.
    pub fn name(self) -> &'static str {
        match self {
            Variant::Vtae => "vtae",
            Variant::Vae => "vae",
        }
    }
}

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_beta: f64 = 0.1;
    default_epochs: usize = 500;
    default_batch_size: usize = 16;
    default_learning_rate: f64 = 1e-3;
    default_adam_beta1: f64 = 0.5;
    default_adam_beta2: f64 = 0.999;
}

/// Settings of a `vtae` model (the Model JSON's options).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VtaeSettings {
    /// The model kind (`vtae`).
    pub kind: LatentKind,
    /// Latent dimension Q (1 ≤ Q < N, Q ≤ F).
    pub latent_dim: usize,
    /// `vtae` (default) or `vae` (no trajectory layer).
    #[serde(default)]
    pub variant: Variant,
    /// Weight β of the KL term (default 0.1, ≥ 0, finite).
    #[serde(default = "default_beta")]
    pub beta: f64,
    /// Passes over the demonstrations (default 500, 1..=100000).
    #[serde(default = "default_epochs")]
    pub epochs: usize,
    /// Demonstrations per Adam step (default 16, at least 1 and at most N).
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// Adam step size (default 1e-3, in (0, 1]).
    #[serde(default = "default_learning_rate")]
    pub learning_rate: f64,
    /// Adam's first-moment decay (default 0.5, in [0, 1)).
    #[serde(default = "default_adam_beta1")]
    pub adam_beta1: f64,
    /// Adam's second-moment decay (default 0.999, in [0, 1)).
    #[serde(default = "default_adam_beta2")]
    pub adam_beta2: f64,
}

impl VtaeSettings {
    /// Default settings with latent dimension `latent_dim`.
    pub fn new(latent_dim: usize) -> VtaeSettings {
        VtaeSettings {
            kind: LatentKind::Vtae,
            latent_dim,
            variant: Variant::Vtae,
            beta: default_beta(),
            epochs: default_epochs(),
            batch_size: default_batch_size(),
            learning_rate: default_learning_rate(),
            adam_beta1: default_adam_beta1(),
            adam_beta2: default_adam_beta2(),
        }
    }

    /// Checks each option on its own; errors name the field.
    pub fn validate(&self) -> Result<(), SettingError> {
        let bad = |field: &str, message: String| Err(SettingError::new(field, message));
        if !(self.beta.is_finite() && self.beta >= 0.0) {
            return bad(
                "beta",
                format!("must be a finite number ≥ 0, got {}", self.beta),
            );
        }
        if self.epochs == 0 || self.epochs > MAX_EPOCHS {
            return bad(
                "epochs",
                format!("must be in 1..={MAX_EPOCHS}, got {}", self.epochs),
            );
        }
        if self.batch_size == 0 {
            return bad("batch_size", "must be at least 1".into());
        }
        if !(self.learning_rate.is_finite()
            && self.learning_rate > 0.0
            && self.learning_rate <= 1.0)
        {
            return bad(
                "learning_rate",
                format!("must be in (0, 1], got {}", self.learning_rate),
            );
        }
        for (field, v) in [
            ("adam_beta1", self.adam_beta1),
            ("adam_beta2", self.adam_beta2),
        ] {
            if !(v.is_finite() && (0.0..1.0).contains(&v)) {
                return bad(field, format!("must be in [0, 1), got {v}"));
            }
        }
        Ok(())
    }
}

impl Family for VtaeFamily {
    fn has_encoder(&self) -> bool {
        true
    }

    fn needs_context(&self) -> bool {
        false
    }

    fn needs_trajectories(&self) -> bool {
        true
    }

    fn resolve(
        &self,
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        _layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError> {
        let mut all = options.clone();
        all.insert("kind".into(), Value::String(kind.name().into()));
        all.insert("latent_dim".into(), Value::from(latent_dim));
        let settings: VtaeSettings = from_value_strict(Value::Object(all))?;
        settings.validate()?;
        let Ok(Value::Object(mut resolved)) = serde_json::to_value(&settings) else {
            unreachable!("VtaeSettings serializes to an object")
        };
        resolved.remove("kind");
        resolved.remove("latent_dim");
        Ok(resolved)
    }

    fn check_trajectories(
        &self,
        settings: &ModelSettings,
        demonstrations: usize,
        steps: usize,
        dof: usize,
    ) -> Result<(), LatentError> {
        let s: VtaeSettings = settings.parse()?;
        let features = steps * dof;
        if features < MIN_FEATURES {
            return Err(LatentError::InvalidSetting {
                field: "kind",
                message: format!(
                    "vtae needs trajectories of at least {MIN_FEATURES} values (steps × dof), the task's have {features}"
                ),
            });
        }
        if s.latent_dim > features {
            return Err(LatentError::InvalidSetting {
                field: "latent_dim",
                message: format!(
                    "must be at most the trajectory size steps × dof = {features}, got {}",
                    s.latent_dim
                ),
            });
        }
        if s.batch_size > demonstrations {
            return Err(LatentError::InvalidSetting {
                field: "batch_size",
                message: format!(
                    "must be at most the number of demonstrations ({demonstrations}), got {}",
                    s.batch_size
                ),
            });
        }
        Ok(())
    }

    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError> {
        let s: VtaeSettings = settings.parse()?;
        let (steps, dof) = shape.trajectory.unwrap_or((0, 0));
        let net = Shape {
            steps,
            dof,
            latent_dim: s.latent_dim,
            variant: s.variant,
            dt: 1.0,
        };
        let (groups, parameters) = Prepared::layout(&net);
        let p = parameters as f64;
        let (n, t, f) = (
            shape.demonstrations as f64,
            steps as f64,
            (steps * dof) as f64,
        );
        let batch = s.batch_size.min(shape.demonstrations) as f64;
        // Every layer's output, its pre-activation and its gradient for one batch.
        let widths: f64 = groups.iter().flatten().map(|l| l.n_out as f64).sum();
        // Parameters, gradient and Adam's two moments; the trajectories and a
        // batch copy; one batch's activations; (AᵀA)⁻¹ of 2T steps and L.
        let working = 4.0 * p + (n + batch) * f + 3.0 * widths * batch + 9.0 * t * t;
        // A sample's forward and backward pass through the dense layers is about
        // 6 flops per parameter; the trajectory layer 6·T·F; the (2T)³ factorizations
        // once.
        let per_sample = 6.0 * p + 6.0 * t * f + 10.0 * widths;
        Ok(Cost {
            subject: format!(
                "a {} fit of {} trajectories of {steps} × {dof} ({parameters} parameters)",
                s.variant.name(),
                shape.demonstrations
            ),
            field: "epochs",
            working_numbers: working,
            stored_numbers: p + n * s.latent_dim as f64 + shape.weight_dim as f64 + 16.0,
            flops: s.epochs as f64 * n * per_sample + 30.0 * t.powi(3),
            step: StepKind::Fit,
            way_out: "use fewer epochs, fewer demonstrations or a task with fewer steps",
        })
    }

    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError> {
        let settings: VtaeSettings = settings.parse()?;
        settings
            .validate()
            .map_err(|e| LatentError::InvalidSetting {
                field: "settings",
                message: e.to_string(),
            })?;
        let data = training
            .trajectories
            .ok_or_else(|| LatentError::InvalidSetting {
                field: "kind",
                message: "vtae models need the demonstrations' trajectories (a promp or dmp task)"
                    .into(),
            })?;
        let steps = data.trajectories[0].len();
        let dof = data.trajectories[0][0].len();
        let shape = Shape {
            steps,
            dof,
            latent_dim: settings.latent_dim,
            variant: settings.variant,
            dt: data.dt,
        };
        let x = flatten(&data.trajectories, steps, dof)?;
        let trained = train(&shape, &settings, x.as_ref(), rng, &mut |epoch, loss| {
            progress(FitStep {
                step: epoch,
                objective: -loss.total,
                kl: Some(loss.kl),
            })
        })?;
        let net = Prepared::new(&shape)?;
        let (mu, log_var) = net.encode(&trained.params, x.as_ref());
        let latent: Vec<Vec<f64>> = (0..mu.ncols())
            .map(|j| (0..mu.nrows()).map(|k| mu[(k, j)]).collect())
            .collect();
        // Mean KL per latent dimension over the demonstrations: which dimensions
        // the model uses.
        let n = mu.ncols() as f64;
        let relevance = (0..mu.nrows())
            .map(|k| {
                (0..mu.ncols())
                    .map(|j| kl_term(mu[(k, j)], log_var[(k, j)]))
                    .sum::<f64>()
                    / n
            })
            .collect();
        let mut body = VtaeBody {
            shape,
            params: trained.params,
            codec: data.codec.clone(),
            noise_variance: 0.0,
            relevance,
            final_reconstruction: trained.last.reconstruction,
            final_kl: trained.last.kl,
            prepared: OnceLock::new(),
        };
        // The residual variance of the weights the decoded demonstrations give.
        let mut sq = 0.0;
        let mut count = 0usize;
        for (point, w) in latent.iter().zip(training.weights) {
            let decoded = body.decode_weights(point)?;
            sq += decoded
                .iter()
                .zip(w)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
            count += w.len();
        }
        body.noise_variance = (sq / count.max(1) as f64).max(1e-12);
        let d = training.weights[0].len();
        Ok(KindFit {
            weights_scaler: Scaler {
                mean: vec![0.0; d],
                scale: vec![1.0; d],
            },
            latent,
            log_likelihood: -trained.last.total,
            iterations: trained.epochs,
            stopped_early: trained.stopped_early,
            body: Arc::new(body),
        })
    }

    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error> {
        let body: VtaeBody = untagged(TAG, body)?;
        if body.params.len() != Prepared::layout(&body.shape).1 {
            use serde::de::Error;
            return Err(serde_json::Error::custom(
                "vtae parameters do not match the network's shape",
            ));
        }
        Ok(Arc::new(body))
    }
}

/// ½(μ² + σ² − 1 − log σ²): one dimension's KL(N(μ, σ²) ‖ N(0, 1)).
fn kl_term(mu: f64, log_var: f64) -> f64 {
    0.5 * (mu * mu + log_var.exp() - 1.0 - log_var)
}

/// The N trajectories (T × D each) as an F × N matrix, one dof-major column each.
fn flatten(
    trajectories: &[Vec<Vec<f64>>],
    steps: usize,
    dof: usize,
) -> Result<Mat<f64>, LatentError> {
    for (i, t) in trajectories.iter().enumerate() {
        if t.len() != steps || t.iter().any(|r| r.len() != dof) {
            return Err(LatentError::InvalidData {
                field: "trajectories",
                message: format!("trajectory {i} is not {steps} × {dof}"),
            });
        }
        if t.iter().flatten().any(|v| !v.is_finite()) {
            return Err(LatentError::InvalidData {
                field: "trajectories",
                message: format!("trajectory {i} is not finite"),
            });
        }
    }
    Ok(Mat::from_fn(steps * dof, trajectories.len(), |f, j| {
        trajectories[j][f % steps][f / steps]
    }))
}

/// The network's shape: everything its layers and trajectory layer follow from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub(super) struct Shape {
    /// Time steps T.
    pub steps: usize,
    /// Degrees of freedom D.
    pub dof: usize,
    /// Latent dimension Q.
    pub latent_dim: usize,
    /// VTAE or VAE.
    pub variant: Variant,
    /// Time step Δt of the trajectories (seconds).
    pub dt: f64,
}

/// The layers of a network of one [`Shape`] and its trajectory layer's factor L.
#[derive(Debug, Clone)]
pub(super) struct Prepared {
    shape: Shape,
    encoder: Vec<Dense>,
    mu: Dense,
    log_var: Dense,
    eps_path: Vec<Dense>,
    start_path: Vec<Dense>,
    /// L (T × T, lower triangular); `None` for the VAE.
    l: Option<Mat<f64>>,
}

/// Losses of a batch or an epoch.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub(super) struct Loss {
    /// Σ (X̂ − X)².
    pub reconstruction: f64,
    /// Σ KL over samples and latent dimensions.
    pub kl: f64,
    /// reconstruction + β·kl.
    pub total: f64,
}

impl Prepared {
    /// The layer list (in parameter order) and the parameter count of `shape`.
    fn layout(shape: &Shape) -> (Vec<Vec<Dense>>, usize) {
        let f = shape.steps * shape.dof;
        let (q, d) = (shape.latent_dim, shape.dof);
        let leaky = Activation::ScaledLeaky { init: INIT_SCALE };
        let mut off = 0;
        let encoder = vec![
            Dense::new(f, f / 2, leaky, &mut off),
            Dense::new(f / 2, f / 4, leaky, &mut off),
            Dense::new(f / 4, f / 8, leaky, &mut off),
        ];
        let heads = vec![
            Dense::new(f / 8, q, Activation::Fixed(1.0), &mut off),
            Dense::new(f / 8, q, Activation::Fixed(1.0), &mut off),
        ];
        let eps_path = vec![
            Dense::new(q, f / 8, leaky, &mut off),
            Dense::new(f / 8, f / 4, leaky, &mut off),
            Dense::new(f / 4, f, Activation::Fixed(1.0 / shape.dt), &mut off),
        ];
        let start_path = match shape.variant {
            Variant::Vtae => vec![
                Dense::new(q, d, leaky, &mut off),
                Dense::new(d, d, leaky, &mut off),
                Dense::new(d, d, Activation::Fixed(1.0), &mut off),
            ],
            Variant::Vae => Vec::new(),
        };
        (vec![encoder, heads, eps_path, start_path], off)
    }

    fn new(shape: &Shape) -> Result<Prepared, LatentError> {
        let (mut groups, _) = Prepared::layout(shape);
        let start_path = groups.pop().expect("four groups");
        let eps_path = groups.pop().expect("four groups");
        let mut heads = groups.pop().expect("four groups");
        let encoder = groups.pop().expect("four groups");
        let log_var = heads.pop().expect("two heads");
        let mu = heads.pop().expect("two heads");
        let l = match shape.variant {
            Variant::Vtae => Some(trajectory_factor(shape.steps, shape.dt)?),
            Variant::Vae => None,
        };
        Ok(Prepared {
            shape: *shape,
            encoder,
            mu,
            log_var,
            eps_path,
            start_path,
            l,
        })
    }

    fn layers(&self) -> impl Iterator<Item = &Dense> {
        self.encoder
            .iter()
            .chain([&self.mu, &self.log_var])
            .chain(&self.eps_path)
            .chain(&self.start_path)
    }

    /// Fresh parameters from `rng`, layer by layer.
    fn init(&self, rng: &mut dyn RngCore) -> Vec<f64> {
        let mut params = vec![0.0; Prepared::layout(&self.shape).1];
        for layer in self.layers() {
            layer.init(&mut params, rng);
        }
        params
    }

    /// μ and log σ² (Q × B) of trajectories `x` (F × B).
    fn encode(&self, params: &[f64], x: MatRef<'_, f64>) -> (Mat<f64>, Mat<f64>) {
        let trace = forward_chain(&self.encoder, params, x.to_owned());
        let h = trace.output().as_ref();
        (
            self.mu.forward(params, h).1,
            self.log_var.forward(params, h).1,
        )
    }

    /// The trajectories (F × B) of latent points `z` (Q × B).
    fn decode(&self, params: &[f64], z: MatRef<'_, f64>) -> Mat<f64> {
        let eps = forward_chain(&self.eps_path, params, z.to_owned());
        let start = (!self.start_path.is_empty())
            .then(|| forward_chain(&self.start_path, params, z.to_owned()));
        self.trajectory_layer(eps.output(), start.as_ref().map(|s| s.output()))
    }

    /// X[:, d] = x₀[d] + L ε[:, d] per sample (VTAE), or ε (VAE).
    fn trajectory_layer(&self, eps: &Mat<f64>, start: Option<&Mat<f64>>) -> Mat<f64> {
        let (Some(l), Some(start)) = (&self.l, start) else {
            return eps.clone();
        };
        let t = self.shape.steps;
        let b = eps.ncols();
        let mut x = Mat::from_fn(eps.nrows(), b, |f, j| start[(f / t, j)]);
        for d in 0..self.shape.dof {
            matmul(
                x.as_mut().subrows_mut(d * t, t),
                Accum::Add,
                l.as_ref(),
                eps.as_ref().subrows(d * t, t),
                1.0,
                Par::Seq,
            );
        }
        x
    }

    /// Loss of a batch `x` (F × B) with reparameterization noise `noise` (Q × B),
    /// and, with `grad`, its gradient added to `grad`.
    fn loss(
        &self,
        params: &[f64],
        x: MatRef<'_, f64>,
        noise: MatRef<'_, f64>,
        beta: f64,
        grad: Option<&mut [f64]>,
    ) -> Loss {
        let enc = forward_chain(&self.encoder, params, x.to_owned());
        let h = enc.output().as_ref();
        let (mu_pre, mu) = self.mu.forward(params, h);
        let (lv_pre, lv) = self.log_var.forward(params, h);
        let (q, b) = (mu.nrows(), mu.ncols());
        let sd = Mat::from_fn(q, b, |k, j| (0.5 * lv[(k, j)]).exp());
        let z = Mat::from_fn(q, b, |k, j| mu[(k, j)] + sd[(k, j)] * noise[(k, j)]);
        let eps = forward_chain(&self.eps_path, params, z.clone());
        let start = (!self.start_path.is_empty())
            .then(|| forward_chain(&self.start_path, params, z.clone()));
        let out = self.trajectory_layer(eps.output(), start.as_ref().map(|s| s.output()));
        let resid = Mat::from_fn(out.nrows(), b, |f, j| out[(f, j)] - x[(f, j)]);
        let reconstruction: f64 = resid.col_iter().flat_map(|c| c.iter()).map(|r| r * r).sum();
        let mut kl = 0.0;
        for j in 0..b {
            for k in 0..q {
                kl += kl_term(mu[(k, j)], lv[(k, j)]);
            }
        }
        let loss = Loss {
            reconstruction,
            kl,
            total: reconstruction + beta * kl,
        };
        let Some(grad) = grad else {
            return loss;
        };
        let d_out = Mat::from_fn(resid.nrows(), b, |f, j| 2.0 * resid[(f, j)]);
        let t = self.shape.steps;
        let mut dz = match (&self.l, &start) {
            (Some(l), Some(start)) => {
                let mut d_eps = Mat::zeros(d_out.nrows(), b);
                for d in 0..self.shape.dof {
                    matmul(
                        d_eps.as_mut().subrows_mut(d * t, t),
                        Accum::Replace,
                        l.transpose(),
                        d_out.as_ref().subrows(d * t, t),
                        1.0,
                        Par::Seq,
                    );
                }
                let d_start = Mat::from_fn(self.shape.dof, b, |d, j| {
                    (0..t).map(|s| d_out[(d * t + s, j)]).sum()
                });
                let mut dz = backward_chain(&self.eps_path, params, &eps, d_eps, grad, true)
                    .expect("input gradient asked");
                let dz_start = backward_chain(&self.start_path, params, start, d_start, grad, true)
                    .expect("input gradient asked");
                dz += dz_start;
                dz
            }
            _ => backward_chain(&self.eps_path, params, &eps, d_out, grad, true)
                .expect("input gradient asked"),
        };
        // Through the reparameterization and the KL term.
        let d_mu = Mat::from_fn(q, b, |k, j| dz[(k, j)] + beta * mu[(k, j)]);
        for j in 0..b {
            for k in 0..q {
                let e = lv[(k, j)].exp();
                dz[(k, j)] = dz[(k, j)] * noise[(k, j)] * 0.5 * sd[(k, j)] + 0.5 * beta * (e - 1.0);
            }
        }
        let d_lv = dz;
        let mut dh = self
            .mu
            .backward(params, h, mu_pre.as_ref(), d_mu, grad, true)
            .expect("input gradient asked");
        dh += self
            .log_var
            .backward(params, h, lv_pre.as_ref(), d_lv, grad, true)
            .expect("input gradient asked");
        backward_chain(&self.encoder, params, &enc, dh, grad, false);
        loss
    }
}

/// L: the Cholesky factor of the leading T×T block of (AᵀA)⁻¹, A the
/// second-difference matrix of 2T steps divided by Δt².
pub(super) fn trajectory_factor(steps: usize, dt: f64) -> Result<Mat<f64>, LatentError> {
    let n = 2 * steps;
    let scale = 1.0 / (dt * dt);
    // A is (n + 2) × n with columns (1, −2, 1)/Δt² starting at row i; AᵀA is
    // the banded Gram matrix of those columns.
    let coef = [1.0, -2.0, 1.0];
    let ata = Mat::from_fn(n, n, |i, j| {
        let lag = i.abs_diff(j);
        if lag > 2 {
            return 0.0;
        }
        (0..3 - lag).map(|k| coef[k] * coef[k + lag]).sum::<f64>() * scale * scale
    });
    let fail = |what: &str| LatentError::FitFailed(format!("trajectory layer: {what}"));
    let llt = ata
        .llt(Side::Lower)
        .map_err(|_| fail("AᵀA is not positive definite"))?;
    let cov = llt.inverse();
    let block = cov.as_ref().submatrix(0, 0, steps, steps).to_owned();
    let factor = block
        .llt(Side::Lower)
        .map_err(|_| fail("the covariance block is not positive definite"))?;
    Ok(factor.L().to_owned())
}

/// What [`train`] returns.
pub(super) struct Trained {
    pub params: Vec<f64>,
    /// The last epoch's summed loss.
    pub last: Loss,
    pub epochs: usize,
    pub stopped_early: bool,
}

/// Trains a network of `shape` on `x` (F × N) with `settings`; `progress(epoch,
/// loss)` after every epoch (the epoch's summed batch losses), `false` stops.
pub(super) fn train(
    shape: &Shape,
    settings: &VtaeSettings,
    x: MatRef<'_, f64>,
    rng: &mut dyn RngCore,
    progress: &mut dyn FnMut(usize, Loss) -> bool,
) -> Result<Trained, LatentError> {
    let net = Prepared::new(shape)?;
    let mut params = net.init(rng);
    let mut adam = Adam::new(
        params.len(),
        settings.learning_rate,
        settings.adam_beta1,
        settings.adam_beta2,
    );
    let n = x.ncols();
    let q = shape.latent_dim;
    let mut order: Vec<usize> = (0..n).collect();
    let mut grad = vec![0.0; params.len()];
    let mut last = Loss::default();
    for epoch in 1..=settings.epochs {
        order.shuffle(rng);
        let mut sum = Loss::default();
        for batch in order.chunks(settings.batch_size) {
            let xb = Mat::from_fn(x.nrows(), batch.len(), |f, j| x[(f, batch[j])]);
            let noise = Mat::from_fn(q, batch.len(), |_, _| rng.sample::<f64, _>(StandardNormal));
            grad.iter_mut().for_each(|g| *g = 0.0);
            let l = net.loss(
                &params,
                xb.as_ref(),
                noise.as_ref(),
                settings.beta,
                Some(&mut grad),
            );
            if !l.total.is_finite() || grad.iter().any(|g| !g.is_finite()) {
                return Err(LatentError::FitFailed(format!(
                    "the loss diverged in epoch {epoch} (try a smaller learning_rate)"
                )));
            }
            adam.step(&mut params, &grad);
            sum.reconstruction += l.reconstruction;
            sum.kl += l.kl;
            sum.total += l.total;
        }
        last = sum;
        if !progress(epoch, sum) {
            return Ok(Trained {
                params,
                last,
                epochs: epoch,
                stopped_early: true,
            });
        }
    }
    Ok(Trained {
        params,
        last,
        epochs: settings.epochs,
        stopped_early: false,
    })
}

/// A fitted VTAE: the network's shape and parameters, the codec to the task's
/// weights, and the fit's summary numbers.
#[derive(Debug, Serialize, Deserialize)]
pub(super) struct VtaeBody {
    shape: Shape,
    /// Every parameter, in layer order (see [`Prepared::layout`]).
    params: Vec<f64>,
    codec: TrajectoryCodec,
    /// Mean squared error of the weights of the decoded demonstrations.
    noise_variance: f64,
    /// Mean KL per latent dimension over the demonstrations.
    relevance: Vec<f64>,
    /// Last epoch's summed reconstruction error and KL.
    final_reconstruction: f64,
    final_kl: f64,
    #[serde(skip)]
    prepared: OnceLock<Prepared>,
}

impl VtaeBody {
    fn net(&self) -> Result<&Prepared, LatentError> {
        if let Some(p) = self.prepared.get() {
            return Ok(p);
        }
        let p = Prepared::new(&self.shape)?;
        Ok(self.prepared.get_or_init(|| p))
    }

    /// The trajectory (T rows of D) of a latent point.
    fn decode_trajectory(&self, latent: &[f64]) -> Result<Vec<Vec<f64>>, LatentError> {
        let z = Mat::from_fn(latent.len(), 1, |k, _| latent[k]);
        let x = self.net()?.decode(&self.params, z.as_ref());
        let (t, d) = (self.shape.steps, self.shape.dof);
        Ok((0..t)
            .map(|s| (0..d).map(|k| x[(k * t + s, 0)]).collect())
            .collect())
    }

    fn decode_weights(&self, latent: &[f64]) -> Result<Vec<f64>, LatentError> {
        self.codec.weights(&self.decode_trajectory(latent)?)
    }

    fn encode_trajectory(&self, trajectory: &[Vec<f64>]) -> Result<Vec<f64>, LatentError> {
        let x = flatten(&[trajectory.to_vec()], self.shape.steps, self.shape.dof).map_err(|e| {
            LatentError::InvalidData {
                field: "trajectory",
                message: e.to_string(),
            }
        })?;
        let (mu, _) = self.net()?.encode(&self.params, x.as_ref());
        Ok((0..mu.nrows()).map(|k| mu[(k, 0)]).collect())
    }
}

impl FittedLatent for VtaeBody {
    fn decode(
        &self,
        latent: &[f64],
        _context: &[f64],
    ) -> Result<(Vec<f64>, Vec<f64>), LatentError> {
        let w = self.decode_weights(latent)?;
        let var = vec![self.noise_variance; w.len()];
        Ok((w, var))
    }

    fn encode(&self, weights: &[f64], _context: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(
            self.codec
                .trajectory(weights, self.shape.dof, self.shape.steps)
                .and_then(|t| self.encode_trajectory(&t)),
        )
    }

    fn decode_trajectory(&self, latent: &[f64]) -> Option<Result<Vec<Vec<f64>>, LatentError>> {
        Some(VtaeBody::decode_trajectory(self, latent))
    }

    fn encode_trajectory(&self, trajectory: &[Vec<f64>]) -> Option<Result<Vec<f64>, LatentError>> {
        Some(VtaeBody::encode_trajectory(self, trajectory))
    }

    fn relevance(&self) -> Vec<f64> {
        self.relevance.clone()
    }

    fn noise_variance(&self) -> f64 {
        self.noise_variance
    }

    fn to_json(&self) -> Value {
        tagged(TAG, self)
    }
}

#[cfg(test)]
mod tests {
    use super::super::{LatentKind, LatentModel, TrajectoryCodec, TrajectoryData};
    use super::*;

    /// The layout of a ProMP task's weights (the VTAE does not read it).
    const PROMP: WeightLayout = WeightLayout::Other("promp");
    use crate::primitives::Promp;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// `n` smooth 2-D reaching trajectories of `steps` rows: minimum-jerk moves
    /// from a start near the origin to goals spread over a quarter circle.
    fn reaches(n: usize, steps: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<Vec<f64>>> {
        (0..n)
            .map(|_| {
                let angle: f64 = rng.random_range(0.0..std::f64::consts::FRAC_PI_2);
                let x0 = [rng.random_range(-0.05..0.05), rng.random_range(-0.05..0.05)];
                let goal = [angle.cos(), angle.sin()];
                (0..steps)
                    .map(|j| {
                        let s = j as f64 / (steps - 1) as f64;
                        let b = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
                        (0..2).map(|d| x0[d] + (goal[d] - x0[d]) * b).collect()
                    })
                    .collect()
            })
            .collect()
    }

    fn shape(variant: Variant) -> Shape {
        Shape {
            steps: 8,
            dof: 2,
            latent_dim: 2,
            variant,
            dt: 0.1,
        }
    }

    #[test]
    fn gradient_matches_finite_differences_for_every_parameter() {
        for variant in [Variant::Vtae, Variant::Vae] {
            let shape = shape(variant);
            let net = Prepared::new(&shape).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let mut params = net.init(&mut rng);
            // Move the scales off their common initial value so that a gradient
            // routed to the wrong scale shows.
            for layer in net.layers() {
                if let Some(k) = layer.scale_index() {
                    params[k] = rng.random_range(0.2..1.5);
                }
            }
            let x = flatten(&reaches(3, 8, &mut rng), 8, 2).unwrap();
            let noise = Mat::from_fn(2, 3, |_, _| rng.sample::<f64, _>(StandardNormal));
            let beta = 0.3;
            let mut grad = vec![0.0; params.len()];
            net.loss(&params, x.as_ref(), noise.as_ref(), beta, Some(&mut grad));
            let groups: Vec<(&str, &Dense)> = ["enc1", "enc2", "enc3", "mu", "log_var"]
                .into_iter()
                .zip(net.encoder.iter().chain([&net.mu, &net.log_var]))
                .chain(["eps1", "eps2", "eps3"].into_iter().zip(&net.eps_path))
                .chain(["x0_1", "x0_2", "x0_3"].into_iter().zip(&net.start_path))
                .collect();
            assert_eq!(groups.len(), if variant == Variant::Vtae { 11 } else { 8 });
            let mut checked = 0;
            for (name, layer) in groups {
                let range = layer.param_range();
                let mut group_norm = 0.0;
                for k in range {
                    let h = 1e-6;
                    let mut p = params.clone();
                    p[k] += h;
                    let up = net.loss(&p, x.as_ref(), noise.as_ref(), beta, None).total;
                    p[k] -= 2.0 * h;
                    let down = net.loss(&p, x.as_ref(), noise.as_ref(), beta, None).total;
                    let fd = (up - down) / (2.0 * h);
                    assert!(
                        (fd - grad[k]).abs() <= 1e-5 * (1.0 + fd.abs()),
                        "{variant:?} {name} parameter {k}: analytic {} vs finite difference {fd}",
                        grad[k]
                    );
                    group_norm += grad[k].abs();
                    checked += 1;
                }
                assert!(group_norm > 0.0, "{variant:?} {name} gets no gradient");
            }
            assert_eq!(checked, params.len(), "every parameter is checked");
        }
    }

    #[test]
    fn trajectory_factor_matches_an_explicit_construction() {
        let (t, dt) = (6, 0.05);
        let l = trajectory_factor(t, dt).unwrap();
        // A built row by row, (AᵀA)⁻¹ by LU, its leading block against L Lᵀ.
        let n = 2 * t;
        let a = Mat::from_fn(n + 2, n, |i, j| match i.wrapping_sub(j) {
            0 => 1.0,
            1 => -2.0,
            2 => 1.0,
            _ => 0.0,
        } / (dt * dt));
        let ata = a.transpose() * &a;
        let cov = ata.partial_piv_lu().inverse();
        let llt = &l * l.transpose();
        for i in 0..t {
            for j in 0..t {
                assert!(
                    (llt[(i, j)] - cov[(i, j)]).abs() <= 1e-9 * cov[(i, i)].abs(),
                    "({i}, {j}): {} vs {}",
                    llt[(i, j)],
                    cov[(i, j)]
                );
                if j > i {
                    assert_eq!(l[(i, j)], 0.0);
                }
            }
        }
    }

    fn data(n: usize, steps: usize, seed: u64) -> (TrajectoryData, Vec<Vec<f64>>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let trajectories = reaches(n, steps, &mut rng);
        let codec = TrajectoryCodec::Promp {
            promp: Promp { n_basis: 6 },
        };
        let weights = trajectories
            .iter()
            .map(|t| codec.weights(t).unwrap())
            .collect();
        (
            TrajectoryData {
                trajectories,
                dt: 0.05,
                codec,
            },
            weights,
        )
    }

    fn fit(
        settings: &VtaeSettings,
        data: &TrajectoryData,
        weights: &[Vec<f64>],
        seed: u64,
    ) -> LatentModel {
        let settings = LatentKind::Vtae
            .settings(
                settings.latent_dim,
                &{
                    let Ok(Value::Object(mut m)) = serde_json::to_value(settings) else {
                        unreachable!()
                    };
                    m.remove("kind");
                    m.remove("latent_dim");
                    m
                },
                &PROMP,
            )
            .unwrap();
        LatentModel::fit_with_trajectories(
            settings,
            weights,
            &vec![vec![]; weights.len()],
            Some(data),
            &mut ChaCha8Rng::seed_from_u64(seed),
            &mut |_| true,
        )
        .unwrap()
    }

    #[test]
    fn training_reduces_the_loss_on_smooth_data() {
        let (data, _) = data(48, 16, 1);
        let x = flatten(&data.trajectories, 16, 2).unwrap();
        for variant in [Variant::Vtae, Variant::Vae] {
            let mut settings = VtaeSettings::new(2);
            settings.variant = variant;
            settings.epochs = 300;
            let mut losses = Vec::new();
            let trained = train(
                &Shape {
                    steps: 16,
                    dof: 2,
                    latent_dim: 2,
                    variant,
                    dt: 0.05,
                },
                &settings,
                x.as_ref(),
                &mut ChaCha8Rng::seed_from_u64(2),
                &mut |_, l| {
                    losses.push(l);
                    true
                },
            )
            .unwrap();
            assert_eq!(losses.len(), 300);
            let first = losses[0].reconstruction;
            let last = trained.last.reconstruction;
            // Summed squared error over 48 trajectories of 32 values: a broken
            // gradient leaves it near its start (or makes it diverge).
            assert!(
                last < 0.05 * first,
                "{variant:?}: reconstruction {first} → {last}"
            );
        }
    }

    #[test]
    fn fits_are_bit_reproducible_and_round_trip_through_json() {
        let (data, weights) = data(20, 12, 3);
        let mut settings = VtaeSettings::new(2);
        settings.epochs = 20;
        let a = fit(&settings, &data, &weights, 9);
        let b = fit(&settings, &data, &weights, 9);
        let json = serde_json::to_value(&a).unwrap();
        assert_eq!(
            json,
            serde_json::to_value(&b).unwrap(),
            "same seed, same weights"
        );
        let c = fit(&settings, &data, &weights, 10);
        assert_ne!(json, serde_json::to_value(&c).unwrap(), "the seed matters");
        let restored: LatentModel = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(serde_json::to_value(&restored).unwrap(), json);
        let z = [0.3, -0.7];
        assert_eq!(
            restored.decode(&z, &[]).unwrap(),
            a.decode(&z, &[]).unwrap()
        );
        // The latent points are μ of the demonstrations' trajectories, and the
        // decoded weights are the task encoding of the decoded trajectory.
        for (i, t) in data.trajectories.iter().enumerate() {
            // (One column against the batch of all: the products may round
            // differently in the last bit.)
            let mu = restored.encode_trajectory(t).unwrap().unwrap();
            for (m, p) in mu.iter().zip(&a.latent_points()[i]) {
                assert!(
                    (m - p).abs() <= 1e-12 * (1.0 + p.abs()),
                    "{mu:?} vs {:?}",
                    a.latent_points()[i]
                );
            }
        }
        let traj = a.decode_trajectory(&z).unwrap().unwrap();
        assert_eq!(traj.len(), 12);
        assert_eq!(
            a.decode(&z, &[]).unwrap().mean,
            data.codec.weights(&traj).unwrap()
        );
        assert_eq!(a.iterations(), 20);
        assert_eq!(a.relevance().len(), 2);
    }

    #[test]
    fn encoding_weights_goes_through_their_trajectory() {
        let (data, weights) = data(20, 12, 4);
        let mut settings = VtaeSettings::new(2);
        settings.epochs = 5;
        settings.variant = Variant::Vae;
        let m = fit(&settings, &data, &weights, 1);
        let via_weights = m.encode(&weights[0], &[]).unwrap();
        let traj = data.codec.trajectory(&weights[0], 2, 12).unwrap();
        assert_eq!(via_weights, m.encode_trajectory(&traj).unwrap().unwrap());
    }

    #[test]
    fn settings_and_data_errors_name_their_field() {
        let field = |options: Value| {
            let Value::Object(map) = options else {
                unreachable!()
            };
            LatentKind::Vtae
                .settings(2, &map, &PROMP)
                .unwrap_err()
                .field
        };
        assert_eq!(field(serde_json::json!({"beta": -0.1})), "beta");
        assert_eq!(field(serde_json::json!({"epochs": 0})), "epochs");
        assert_eq!(field(serde_json::json!({"batch_size": 0})), "batch_size");
        assert_eq!(
            field(serde_json::json!({"learning_rate": 0.0})),
            "learning_rate"
        );
        assert_eq!(
            field(serde_json::json!({"learning_rate": 2.0})),
            "learning_rate"
        );
        assert_eq!(field(serde_json::json!({"adam_beta1": 1.0})), "adam_beta1");
        assert_eq!(field(serde_json::json!({"adam_beta2": -0.5})), "adam_beta2");
        assert_eq!(field(serde_json::json!({"variant": "gan"})), "variant");
        assert_eq!(field(serde_json::json!({"max_iters": 10})), "max_iters");
        let Value::Object(empty) = serde_json::json!({}) else {
            unreachable!()
        };
        let resolved = LatentKind::Vtae.settings(2, &empty, &PROMP).unwrap();
        assert_eq!(resolved.options["beta"], 0.1);
        assert_eq!(resolved.options["epochs"], 500);
        assert_eq!(resolved.options["batch_size"], 16);
        assert_eq!(resolved.options["variant"], "vtae");
        // Against the data: batch larger than N, latent_dim beyond F, tiny F.
        let Value::Object(big_batch) = serde_json::json!({"batch_size": 30}) else {
            unreachable!()
        };
        let s = LatentKind::Vtae.settings(2, &big_batch, &PROMP).unwrap();
        assert_eq!(
            s.check_trajectories(20, 12, 2).unwrap_err().field(),
            "batch_size"
        );
        let s = LatentKind::Vtae.settings(30, &empty, &PROMP).unwrap();
        assert_eq!(
            s.check_trajectories(40, 12, 2).unwrap_err().field(),
            "latent_dim"
        );
        let s = LatentKind::Vtae.settings(1, &empty, &PROMP).unwrap();
        assert_eq!(s.check_trajectories(40, 3, 2).unwrap_err().field(), "kind");
        // A vtae fit without trajectories is refused, naming the kind.
        let (_, weights) = data(20, 12, 4);
        let err = LatentModel::fit(
            LatentKind::Vtae.settings(2, &empty, &PROMP).unwrap(),
            &weights,
            &vec![vec![]; 20],
            &mut ChaCha8Rng::seed_from_u64(0),
            &mut |_, _| true,
        )
        .unwrap_err();
        assert_eq!(err.field(), "kind");
    }

    #[test]
    fn the_paper_sized_fit_is_within_the_default_budget_and_epochs_drive_the_cost() {
        let shape = |trajectory| FitShape {
            demonstrations: 249,
            weight_dim: 30,
            context_dim: 1,
            trajectory,
        };
        let paper = shape(Some((76, 3)));
        let settings = |epochs: usize| {
            LatentKind::Vtae
                .settings(
                    2,
                    serde_json::json!({"epochs": epochs}).as_object().unwrap(),
                    &PROMP,
                )
                .unwrap()
        };
        let budget = crate::budget::Budget::default();
        let cost = VtaeFamily.cost(&settings(500), paper).unwrap();
        assert_eq!(cost.field, "epochs");
        // F = 228: about 0.94 F² parameters (15F²/16), stored with the model.
        assert!(
            (0.9 * 228.0f64.powi(2)..228.0f64.powi(2))
                .contains(&(cost.stored_numbers - 249.0 * 2.0)),
            "{cost:?}"
        );
        settings(500).check_data(paper, &budget).unwrap();
        let long = settings(100_000).check_data(paper, &budget).unwrap_err();
        assert_eq!(long.field(), "epochs", "{long}");
        // Ten times the epochs, about ten times the operations.
        let ratio = VtaeFamily.cost(&settings(5000), paper).unwrap().flops / cost.flops;
        assert!((9.0..10.1).contains(&ratio), "{ratio}");
        // Data without trajectories (a raw task) is refused naming the kind.
        let raw = settings(500).check_data(shape(None), &budget).unwrap_err();
        assert_eq!(raw.field(), "kind");
    }
}
