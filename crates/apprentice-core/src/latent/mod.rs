//! Latent models of demonstration weights: a low-dimensional space x (and, for the
//! c-GPLVM, the context s) from which full policy weights ω are decoded.
//!
//! Every kind shares one API ([`LatentModel`]) and registers in one place, the
//! `latent_kinds!` table below: its name, its description and the module that
//! implements it. A kind module provides a [`Family`] (strict settings parsing,
//! the fit with progress, restoring a stored body) and a fitted body
//! ([`FittedLatent`]: decode, encode where the kind can, the summary's relevance,
//! serialization). The built-in kinds:
//!
//! * **PCA**, the linear baseline, in closed form (see [`pca`]); has an encoder;
//! * **GPLVM** (Lawrence): one GP from x to the D standardized weights, latent
//!   points and kernel fitted jointly by L-BFGS on the exact marginal likelihood;
//!   has an encoder (L-BFGS on the predictive density);
//! * **c-GPLVM**: as the GPLVM, with the inputs (x, s) and the context columns s
//!   fixed to each demonstration's context (see [`gplvm`]); has an encoder;
//!   both GPLVM kinds fit sparse with `inducing` set (see [`sparse`]);
//! * **VTAE** (Fabisch et al.): a variational autoencoder of the demonstration
//!   *trajectories* whose decoder ends in a smoothing trajectory layer, trained
//!   by Adam (see [`vtae`]); decodes through the task's encoding
//!   ([`TrajectoryCodec`]); has an encoder (μ of a trajectory);
//! * **shared GPLVM**: one latent space for several views of the same motions
//!   (e.g. a human's and a robot's joint values, concatenated per row), one
//!   GPLVM per view, optionally back-constrained to a kernel regression of one
//!   view (see [`shared`]); maps one view to another
//!   ([`LatentModel::map_view`]) and transfers to a new view with X fixed
//!   ([`LatentModel::transfer`]).
//!
//! A fitted model is plain serde data (it is stored as JSON and must decode the
//! same numbers after a restart; [`STATE_FORMAT_VERSION`] names its layout); the
//! GP factor is rebuilt lazily on first use.

mod eigenforce;
mod gplvm;
mod pca;
mod shared;
mod sparse;
mod vtae;

pub use shared::{BackConstraint, SharedSettings, ViewKernel};
pub use vtae::{Variant as VtaeVariant, VtaeSettings};

use std::fmt::Debug;
use std::sync::Arc;

use rand::RngCore;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use thiserror::Error;

use crate::budget::{Budget, Cost};
use crate::gp::kernel::KernelError;
use crate::linalg::LinalgError;
use crate::primitives::{Dmp, Promp};
use crate::settings::{from_value_strict, SettingError};

/// Version of the serialized form of [`LatentModel`]; bump it when the stored
/// JSON of existing models changes. Models stored before versions existed are
/// version 1.
pub const STATE_FORMAT_VERSION: i64 = 1;

/// The one table of latent kinds: each row is a variant, its API name, the
/// [`Family`] that implements it and its description. Parsing (serde), the
/// names the API and the OpenAPI document list, and the docs all read it.
macro_rules! latent_kinds {
    ($($variant:ident => $name:literal, $family:expr, $doc:literal;)*) => {
        /// Which latent model to fit (the Model JSON's `kind`).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        pub enum LatentKind {
            $(
                #[doc = $doc]
                #[serde(rename = $name)]
                $variant,
            )*
        }

        impl LatentKind {
            /// Every kind, in table order.
            pub const ALL: &'static [LatentKind] = &[$(LatentKind::$variant),*];

            /// The kind's name in the API and the database.
            pub fn name(self) -> &'static str {
                match self {
                    $(LatentKind::$variant => $name,)*
                }
            }

            /// One sentence about the kind (for the API documentation).
            pub fn description(self) -> &'static str {
                match self {
                    $(LatentKind::$variant => $doc,)*
                }
            }

            fn family(self) -> &'static dyn Family {
                match self {
                    $(LatentKind::$variant => &$family,)*
                }
            }
        }
    };
}

latent_kinds! {
    Pca => "pca", pca::PcaFamily,
        "Principal component analysis (closed form, ignores the contexts; has an encoder).";
    Gplvm => "gplvm", gplvm::GpFamily { contexts: false },
        "Lawrence's GPLVM over the weights alone (ignores the contexts; has an encoder).";
    Cgplvm => "cgplvm", gplvm::GpFamily { contexts: true },
        "Covariate GPLVM: inputs (x, s) with s fixed to the demonstrations' contexts (needs a context; has an encoder).";
    Eigenforce => "eigenforce", eigenforce::EigenforceFamily,
        "Dynamic motion library: SVD of the demonstrations' DMP forcing terms, joint, per dof or per group of dofs (dmp tasks only; has an encoder).";
    Vtae => "vtae", vtae::VtaeFamily,
        "Variational trajectory autoencoder of the demonstration trajectories, with the smoothing trajectory layer or (`variant: vae`) without (trajectory tasks only; ignores the contexts; has an encoder).";
    SharedGplvm => "shared-gplvm", shared::SharedFamily,
        "Shared GPLVM: one latent space for several views of paired demonstrations (weights rows concatenate the views), one SE-ARD GPLVM per view, optionally back-constrained to a kernel regression of one view (ignores the contexts; has an encoder; maps between views; transfers to a new view).";
}

/// What a task's weights parameterize, as the kinds that depend on it see it
/// (the eigenforce library needs the DMP; the other kinds ignore it).
#[derive(Debug, Clone, PartialEq)]
pub enum WeightLayout {
    /// DMP forcing weights, dof-major (`dof × dmp.n_basis`).
    Dmp {
        /// The task's DMP, defaults resolved.
        dmp: Dmp,
        /// Degrees of freedom.
        dof: usize,
    },
    /// Any other encoding, by its name (`promp`, `raw`).
    Other(&'static str),
}

impl LatentKind {
    /// The kind of API name `name`, if there is one.
    pub fn from_name(name: &str) -> Option<LatentKind> {
        LatentKind::ALL.iter().copied().find(|k| k.name() == name)
    }

    /// Whether the kind can encode new weights to a latent point.
    pub fn has_encoder(self) -> bool {
        self.family().has_encoder()
    }

    /// Whether the kind needs at least one context column.
    pub fn needs_context(self) -> bool {
        self.family().needs_context()
    }

    /// Whether the kind learns from paired views (a weights row concatenates
    /// a source demonstration's weights and the task's), maps between them
    /// ([`LatentModel::map_view`]) and transfers ([`LatentModel::transfer`]),
    /// instead of decoding to the task's weights.
    pub fn pairs_views(self) -> bool {
        self.family().pairs_views()
    }

    /// Whether the kind learns from the demonstrations' trajectories
    /// ([`LatentModel::fit_with_trajectories`]) rather than their weights.
    pub fn needs_trajectories(self) -> bool {
        self.family().needs_trajectories()
    }

    /// Resolves a model request: `options` are the request's keys besides `kind`
    /// and `latent_dim`, parsed strictly by the kind (unknown keys are refused
    /// with the key named) and completed with its defaults; `layout` is what the
    /// task's weights encode (kinds that depend on it refuse other encodings).
    pub fn settings(
        self,
        latent_dim: usize,
        options: &Map<String, Value>,
        layout: &WeightLayout,
    ) -> Result<ModelSettings, SettingError> {
        Ok(ModelSettings {
            kind: self,
            latent_dim,
            options: self.family().resolve(self, latent_dim, options, layout)?,
        })
    }
}

impl std::fmt::Display for LatentKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// What a latent kind implements: one value per row of the `latent_kinds!` table.
trait Family: Sync {
    /// Whether fitted models can encode weights to a latent point.
    fn has_encoder(&self) -> bool;
    /// Whether the kind needs at least one context column.
    fn needs_context(&self) -> bool;
    /// Whether the kind fits paired views (see [`LatentKind::pairs_views`]).
    fn pairs_views(&self) -> bool {
        false
    }
    /// Whether the kind fits the demonstrations' trajectories (given in
    /// [`Training::trajectories`]) rather than their weights.
    fn needs_trajectories(&self) -> bool {
        false
    }
    /// Checks the resolved settings against the trajectory data's shape (N
    /// demonstrations of `steps` × `dof`), for the kinds that need trajectories.
    fn check_trajectories(
        &self,
        _settings: &ModelSettings,
        _demonstrations: usize,
        _steps: usize,
        _dof: usize,
    ) -> Result<(), LatentError> {
        Ok(())
    }
    /// Strictly parses the request options of `kind` into the kind's resolved
    /// options (defaults filled in, each checked with its field named) for a
    /// task whose weights have `layout`.
    fn resolve(
        &self,
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        layout: &WeightLayout,
    ) -> Result<Map<String, Value>, SettingError>;
    /// Checks the settings against the training weights beyond their shape
    /// (finite rows of one length, checked before), e.g. `latent_dim` against
    /// the data's rank; errors are [`LatentError::InvalidSetting`]s.
    fn check_weights(
        &self,
        _settings: &ModelSettings,
        _weights: &[Vec<f64>],
    ) -> Result<(), LatentError> {
        Ok(())
    }
    /// The estimated cost of a fit of `settings` to data of this shape and of
    /// the model it stores (see [`crate::budget`]), checked before the fit is queued.
    fn cost(&self, settings: &ModelSettings, shape: FitShape) -> Result<Cost, LatentError>;
    /// The estimated cost of [`Family::check_weights`], which runs on the
    /// request path (a [`crate::budget::StepKind::Request`] cost), if it does
    /// more than read the weights.
    fn check_weights_cost(
        &self,
        _settings: &ModelSettings,
        _shape: FitShape,
    ) -> Result<Option<Cost>, LatentError> {
        Ok(None)
    }
    /// Fits to checked training data (N ≥ 2 finite rows, latent_dim < N and ≤ D,
    /// a context when the kind needs one). `progress` after every optimiser
    /// step or epoch; `false` stops the fit early.
    fn fit(
        &self,
        settings: &ModelSettings,
        training: Training<'_>,
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<KindFit, LatentError>;
    /// Restores a fitted body from its [`FittedLatent::to_json`] form.
    fn restore(&self, body: Value) -> Result<Arc<dyn FittedLatent>, serde_json::Error>;
}

/// A fitted latent model of one kind, working in standardized weight units.
trait FittedLatent: Debug + Send + Sync {
    /// Standardized weights' mean and variance (D each) at (latent, context),
    /// both checked for length and finiteness.
    fn decode(&self, latent: &[f64], context: &[f64]) -> Result<(Vec<f64>, Vec<f64>), LatentError>;
    /// The latent point of standardized weights at a context; `None` when the
    /// kind has no encoder.
    fn encode(&self, weights: &[f64], context: &[f64]) -> Option<Result<Vec<f64>, LatentError>>;
    /// The trajectory a latent point decodes to directly, for kinds that model
    /// trajectories (`None` otherwise).
    fn decode_trajectory(&self, _latent: &[f64]) -> Option<Result<Vec<Vec<f64>>, LatentError>> {
        None
    }
    /// The latent point of a trajectory of the model's shape, for kinds that
    /// model trajectories (`None` otherwise).
    fn encode_trajectory(&self, _trajectory: &[Vec<f64>]) -> Option<Result<Vec<f64>, LatentError>> {
        None
    }
    /// Relevance of each latent dimension, as the model summary shows it.
    fn relevance(&self) -> Vec<f64>;
    /// Noise variance of the standardized weights.
    fn noise_variance(&self) -> f64;
    /// ARD relevance 1/ℓ² of each latent dimension, for kernel kinds.
    fn ard_relevance(&self) -> Option<Vec<f64>> {
        None
    }
    /// Explained variance ratio of every component, for PCA-like kinds.
    fn explained_variance_ratio(&self) -> Option<Vec<f64>> {
        None
    }
    /// The singular spectrum of each group of a library kind.
    fn spectra(&self) -> Option<Vec<Spectrum>> {
        None
    }
    /// The stored form (restored by the kind's [`Family::restore`]).
    fn to_json(&self) -> Value;
    /// The widths of the views, for multi-view kinds (`None` otherwise).
    fn view_widths(&self) -> Option<Vec<usize>> {
        None
    }
    /// The latent point of standardized values of one view, for multi-view kinds.
    fn encode_view(&self, _view: usize, _values: &[f64]) -> Option<Result<Vec<f64>, LatentError>> {
        None
    }
    /// The model with view `view` replaced by standardized values `values` (N
    /// rows) and only that view's hyperparameters fitted (at most `max_iters`
    /// L-BFGS iterations), for multi-view kinds.
    fn transfer(
        &self,
        _settings: &ModelSettings,
        _view: usize,
        _values: Vec<Vec<f64>>,
        _max_iters: usize,
        _progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Option<Result<Transferred, LatentError>> {
        None
    }
}

/// What a multi-view body's [`FittedLatent::transfer`] returns.
struct Transferred {
    /// The settings with the new view's width.
    settings: ModelSettings,
    /// The new body.
    body: Arc<dyn FittedLatent>,
    /// The standardized training rows of all views, concatenated.
    outputs: Vec<Vec<f64>>,
    /// The objective (all views) at the end.
    log_likelihood: f64,
    /// L-BFGS iterations of the transfer.
    iterations: usize,
    /// Whether the progress callback stopped it.
    stopped_early: bool,
}

/// A point of one view mapped to another ([`LatentModel::map_view`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mapped {
    /// The latent point of the source values.
    pub latent: Vec<f64>,
    /// The target view's predictive mean (original units).
    pub mean: Vec<f64>,
    /// The target view's predictive variance of the noise-free function (original units).
    pub variance: Vec<f64>,
}

/// The singular spectrum of one SVD of a library kind (one group of dofs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Spectrum {
    /// The degrees of freedom of the group, ascending.
    pub dofs: Vec<usize>,
    /// Every singular value of the group's matrix, descending.
    pub singular_values: Vec<f64>,
    /// Each component's share of the group's total variance (σᵢ² / Σσ²).
    pub explained_variance_ratio: Vec<f64>,
    /// Components the model keeps of this group (its share of `latent_dim`).
    pub components: usize,
}

/// One step of a fit, as its progress callback sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FitStep {
    /// Optimiser iterations (GPLVM kinds) or epochs (VTAE) so far.
    pub step: usize,
    /// The objective so far: the log-likelihood of the GPLVM kinds, −loss of the VTAE.
    pub objective: f64,
    /// The VTAE's KL term of the last epoch (summed over demonstrations and latent
    /// dimensions); `None` for the other kinds.
    pub kl: Option<f64>,
}

/// The sizes of a fit's training data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FitShape {
    /// Demonstrations N.
    pub demonstrations: usize,
    /// Weights per demonstration D.
    pub weight_dim: usize,
    /// Context dimension C.
    pub context_dim: usize,
    /// Steps × dof of the demonstrations' trajectories, for the kinds that fit
    /// trajectories (`None` for a task without trajectories, or when not needed).
    pub trajectory: Option<(usize, usize)>,
}

/// The checked training data a kind fits.
#[derive(Debug, Clone, Copy)]
struct Training<'a> {
    /// N rows of D weights.
    weights: &'a [Vec<f64>],
    /// N rows of C contexts (C may be 0 unless the kind needs a context).
    contexts: &'a [Vec<f64>],
    /// The N demonstrations' trajectories, for the kinds that need them.
    trajectories: Option<&'a TrajectoryData>,
}

/// How a task's trajectories and weights map to each other, for kinds that
/// model trajectories: decoding a latent point gives a trajectory, which the
/// codec encodes to the task's weights (so optimisers and workers see weights
/// as with every kind); encoding weights decodes them to a trajectory first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "encoding", rename_all = "lowercase", deny_unknown_fields)]
pub enum TrajectoryCodec {
    /// A ProMP task: ridge least squares on the basis, evaluation of the basis.
    Promp {
        /// The task's basis.
        promp: Promp,
    },
    /// A DMP task: imitation at `dt`; rollouts from `start` to `goal` (the
    /// task's fixed ones or the demonstrations' mean, as its decoding uses).
    Dmp {
        /// The task's DMP.
        dmp: Dmp,
        /// Time step (seconds).
        dt: f64,
        /// Start of decoded weights' rollouts.
        start: Vec<f64>,
        /// Goal of decoded weights' rollouts.
        goal: Vec<f64>,
    },
}

impl TrajectoryCodec {
    /// The task's weights of a trajectory (T rows of D).
    pub fn weights(&self, trajectory: &[Vec<f64>]) -> Result<Vec<f64>, LatentError> {
        let encoded = match self {
            TrajectoryCodec::Promp { promp } => promp.encode(trajectory),
            TrajectoryCodec::Dmp { dmp, dt, .. } => dmp.encode(trajectory, *dt).map(|e| e.weights),
        };
        encoded.map_err(|e| invalid_data("trajectory", e.to_string()))
    }

    /// The trajectory (`steps` rows of `dof`) of the task's weights.
    pub fn trajectory(
        &self,
        weights: &[f64],
        dof: usize,
        steps: usize,
    ) -> Result<Vec<Vec<f64>>, LatentError> {
        let decoded = match self {
            TrajectoryCodec::Promp { promp } => promp.decode(weights, dof, steps),
            TrajectoryCodec::Dmp {
                dmp,
                dt,
                start,
                goal,
            } => dmp.decode(weights, start, goal, steps, *dt),
        };
        decoded.map_err(|e| invalid_data("weights", e.to_string()))
    }
}

/// The demonstrations' trajectories a trajectory kind fits: N trajectories of
/// the task's shape (T rows of D; see [`resample_trajectory`]), their time step
/// and the task's codec.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryData {
    /// N trajectories, each `steps` rows of `dof` values.
    pub trajectories: Vec<Vec<Vec<f64>>>,
    /// Time step Δt (seconds).
    pub dt: f64,
    /// The map to the task's weights.
    pub codec: TrajectoryCodec,
}

/// A trajectory of ≥ 1 rows resampled to `steps` ≥ 2 rows, linearly
/// interpolated at evenly spaced normalized times (the rows are taken to be
/// evenly spaced over [0, 1], as the task encodings take them).
pub fn resample_trajectory(trajectory: &[Vec<f64>], steps: usize) -> Vec<Vec<f64>> {
    let n = trajectory.len();
    if n == steps || n < 2 {
        return (0..steps)
            .map(|j| trajectory[j.min(n.saturating_sub(1))].clone())
            .collect();
    }
    (0..steps)
        .map(|j| {
            let pos = j as f64 * (n - 1) as f64 / (steps - 1).max(1) as f64;
            let i = (pos.floor() as usize).min(n - 2);
            let w = pos - i as f64;
            trajectory[i]
                .iter()
                .zip(&trajectory[i + 1])
                .map(|(a, b)| a + w * (b - a))
                .collect()
        })
        .collect()
}

impl Training<'_> {
    /// The weights' scaler (centring, and unit variance when `standardize`) and
    /// the weights in its units, as a kind's fit starts from them.
    fn standardized_weights(&self, standardize: bool) -> (Scaler, Vec<Vec<f64>>) {
        let scaler = Scaler::fit(self.weights, self.weights[0].len(), standardize);
        let rows = self.weights.iter().map(|w| scaler.apply(w)).collect();
        (scaler, rows)
    }
}

/// What a kind's fit returns.
struct KindFit {
    /// The map from weights to the units the body works in.
    weights_scaler: Scaler,
    /// One latent point per demonstration, in demonstration order.
    latent: Vec<Vec<f64>>,
    /// The kind's fit objective at the end (a log-likelihood or its bound).
    log_likelihood: f64,
    /// Optimiser steps (iterations or epochs) over the whole fit.
    iterations: usize,
    /// Whether the progress callback stopped the fit.
    stopped_early: bool,
    /// The fitted body.
    body: Arc<dyn FittedLatent>,
}

/// `{tag: value}`, the stored form of a body.
fn tagged(tag: &str, value: &impl Serialize) -> Value {
    let mut map = Map::new();
    map.insert(
        tag.to_owned(),
        serde_json::to_value(value).expect("latent bodies serialize to JSON"),
    );
    Value::Object(map)
}

/// The value of a `{tag: value}` body, refusing any other shape.
fn untagged<T: serde::de::DeserializeOwned>(
    tag: &str,
    body: Value,
) -> Result<T, serde_json::Error> {
    use serde::de::Error;
    match body {
        Value::Object(mut map) if map.len() == 1 && map.contains_key(tag) => {
            serde_json::from_value(map.remove(tag).expect("checked key"))
        }
        _ => Err(serde_json::Error::custom(format!(
            "expected a `{tag}` body"
        ))),
    }
}

/// The resolved settings of one model: its kind, its latent dimension and the
/// kind's own options with every default filled in. Stored (in `settings_json`
/// and in the fitted state) as `{"kind", "latent_dim", ...options}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelSettings {
    /// The model kind.
    pub kind: LatentKind,
    /// Latent dimension Q (at least 1, below the number of demonstrations and at
    /// most the weight dimension; see [`ModelSettings::check_shape`]).
    pub latent_dim: usize,
    /// The kind's options.
    #[serde(flatten)]
    pub options: Map<String, Value>,
}

impl ModelSettings {
    /// Checks the settings against the training data's shape: the one place
    /// `latent_dim` is validated (1 ≤ Q < N demonstrations, Q ≤ D weights), a
    /// context is required of the kinds that need one and trajectories (checked
    /// by [`ModelSettings::check_trajectories`]) of the kinds that fit them.
    /// Errors name the field.
    pub fn check_shape(&self, shape: FitShape) -> Result<(), LatentError> {
        let FitShape {
            demonstrations,
            weight_dim,
            context_dim,
            trajectory,
        } = shape;
        let q = self.latent_dim;
        if q == 0 || q >= demonstrations || q > weight_dim {
            return Err(LatentError::InvalidSetting {
                field: "latent_dim",
                message: format!(
                    "must be at least 1, below the number of demonstrations ({demonstrations}) and at most the weight dimension ({weight_dim}), got {q}"
                ),
            });
        }
        if self.kind.needs_context() && context_dim == 0 {
            return Err(LatentError::InvalidSetting {
                field: "kind",
                message: format!("{} needs at least one context column", self.kind),
            });
        }
        if self.kind.needs_trajectories() {
            let Some((steps, dof)) = trajectory else {
                return Err(LatentError::InvalidSetting {
                    field: "kind",
                    message: format!(
                        "{} models fit the demonstrations' trajectories (a promp or dmp task)",
                        self.kind
                    ),
                });
            };
            self.check_trajectories(demonstrations, steps, dof)?;
        }
        Ok(())
    }

    /// The kind's checks of the training weights (N finite rows of D) beyond
    /// [`ModelSettings::check_shape`], e.g. `latent_dim` against their rank.
    pub fn check_weights(&self, weights: &[Vec<f64>]) -> Result<(), LatentError> {
        self.kind.family().check_weights(self, weights)
    }

    /// Checks the settings against the trajectories of a trajectory kind (N
    /// demonstrations of `steps` × `dof`): e.g. the VTAE's `latent_dim` ≤ F and
    /// `batch_size` ≤ N. No check for the other kinds. Errors name the field.
    pub fn check_trajectories(
        &self,
        demonstrations: usize,
        steps: usize,
        dof: usize,
    ) -> Result<(), LatentError> {
        self.kind
            .family()
            .check_trajectories(self, demonstrations, steps, dof)
    }

    /// [`ModelSettings::check_shape`], then the estimated costs of the fit
    /// (memory, stored size, the whole fit's time) and of the kind's
    /// [`ModelSettings::check_weights`] (a request step) held against `budget`.
    pub fn check_data(&self, shape: FitShape, budget: &Budget) -> Result<(), LatentError> {
        self.check_shape(shape)?;
        let family = self.kind.family();
        let fit = family.cost(self, shape)?;
        let check = family.check_weights_cost(self, shape)?;
        [Some(fit), check]
            .into_iter()
            .flatten()
            .try_for_each(|cost| {
                budget
                    .check(&cost)
                    .map_err(|e| LatentError::InvalidSetting {
                        field: cost.field,
                        message: e.message,
                    })
            })
    }

    /// The options as the kind's settings type `T`, which sees `kind` and
    /// `latent_dim` beside them.
    fn parse<T: serde::de::DeserializeOwned>(&self) -> Result<T, LatentError> {
        let mut all = self.options.clone();
        all.insert("kind".into(), Value::String(self.kind.name().into()));
        all.insert("latent_dim".into(), Value::from(self.latent_dim));
        from_value_strict(Value::Object(all)).map_err(|e| LatentError::InvalidSetting {
            field: "settings",
            message: e.to_string(),
        })
    }
}

impl From<&ModelSettings> for ModelSettings {
    fn from(settings: &ModelSettings) -> ModelSettings {
        settings.clone()
    }
}

impl From<&LatentSettings> for ModelSettings {
    fn from(settings: &LatentSettings) -> ModelSettings {
        ModelSettings::of_resolved(settings.kind, settings.latent_dim, settings)
    }
}

impl ModelSettings {
    /// The settings of a kind's resolved settings struct: its serialized
    /// fields but `kind` and `latent_dim` as the options.
    pub(super) fn of_resolved(
        kind: LatentKind,
        latent_dim: usize,
        resolved: &impl Serialize,
    ) -> ModelSettings {
        let Ok(Value::Object(mut options)) = serde_json::to_value(resolved) else {
            unreachable!("resolved latent settings serialize to an object")
        };
        options.remove("kind");
        options.remove("latent_dim");
        ModelSettings {
            kind,
            latent_dim,
            options,
        }
    }
}

/// How the c-GPLVM combines its latent and context kernels (the Model JSON's `kernel`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum KernelStructure {
    /// σ²_x k_x(x, x') + σ²_s k_s(s, s'), each an SE-ARD kernel (the default).
    #[default]
    Additive,
    /// σ² k_x · k_s: the product of SE-ARD kernels is one SE-ARD kernel over
    /// (x, s) with a single variance, and is fitted as such.
    Product,
}

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_max_iters: usize = 500;
    default_latent_prior: bool = true;
    default_noise_floor: f64 = 1e-3;
    default_standardize: bool = true;
}

/// Largest accepted `max_iters`.
const MAX_ITERS_LIMIT: usize = 100_000;

/// Settings of the built-in kinds (PCA, GPLVM, c-GPLVM): the Model JSON of the
/// API plus optional extras. Other kinds bring their own settings type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatentSettings {
    /// The model kind.
    pub kind: LatentKind,
    /// Latent dimension Q (at least 1, below the number of demonstrations and at
    /// most the weight dimension).
    pub latent_dim: usize,
    /// Kernel structure of the c-GPLVM (default additive; unused by the other kinds).
    #[serde(default)]
    pub kernel: KernelStructure,
    /// L-BFGS iterations of the joint fit of each start of the GPLVM fits
    /// (default 500; after a warm phase of at most 100; unused by PCA).
    #[serde(default = "default_max_iters")]
    pub max_iters: usize,
    /// A N(0, I) prior on the latent points of the GPLVM fits (default on). It
    /// pins the latent scale (otherwise traded freely against the length-scales)
    /// and keeps the search box of the latent space near the unit cube. The
    /// reported log-likelihood is log p(Y|X) either way.
    #[serde(default = "default_latent_prior")]
    pub latent_prior: bool,
    /// Floor on the noise variance of the standardized weights (default 1e-3,
    /// i.e. noise sd ≥ 3 % of each weight's spread): without it GPy's GPLVM
    /// drives the noise to ~1e-5 on wiggly data and interpolates the noise.
    /// PCA uses it as the floor of its residual variance.
    #[serde(default = "default_noise_floor")]
    pub noise_floor: f64,
    /// PCA on standardized weights (default on); off, PCA is on centered weights.
    /// The GPLVM kinds always standardize their outputs.
    #[serde(default = "default_standardize")]
    pub standardize: bool,
    /// Inducing inputs M of a sparse GPLVM or c-GPLVM fit (GPLVM kinds only;
    /// absent: the exact fit). The sparse fit maximizes Titsias's collapsed
    /// bound, as GPy's `SparseGPLVM`, in O(N M²) per evaluation instead of
    /// O(N³); 1 ≤ M ≤ N.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inducing: Option<usize>,
}

impl LatentSettings {
    /// Default settings for `kind` with latent dimension `latent_dim`.
    pub fn new(kind: LatentKind, latent_dim: usize) -> LatentSettings {
        LatentSettings {
            kind,
            latent_dim,
            kernel: KernelStructure::default(),
            max_iters: default_max_iters(),
            latent_prior: default_latent_prior(),
            noise_floor: default_noise_floor(),
            standardize: default_standardize(),
            inducing: None,
        }
    }

    /// Checks each option on its own; errors name the field (`latent_dim` is
    /// checked against the data by [`ModelSettings::check_shape`]).
    pub fn validate(&self) -> Result<(), LatentError> {
        let invalid = |field: &'static str, message: String| {
            Err(LatentError::InvalidSetting { field, message })
        };
        if self.max_iters == 0 || self.max_iters > MAX_ITERS_LIMIT {
            return invalid(
                "max_iters",
                format!("must be in 1..={MAX_ITERS_LIMIT}, got {}", self.max_iters),
            );
        }
        if self.inducing == Some(0) {
            return invalid("inducing", "must be at least 1, got 0".into());
        }
        if !(self.noise_floor.is_finite() && self.noise_floor > 0.0 && self.noise_floor < 1.0) {
            return invalid(
                "noise_floor",
                format!("must be in (0, 1), got {}", self.noise_floor),
            );
        }
        Ok(())
    }

    /// Resolves the API options of a built-in kind: `max_iters` (every kind;
    /// PCA ignores it), `kernel` (only where `takes_kernel`) and `inducing`
    /// (only where `takes_inducing`), the rest at their defaults.
    fn resolve_request(
        kind: LatentKind,
        latent_dim: usize,
        options: &Map<String, Value>,
        takes_kernel: bool,
        takes_inducing: bool,
    ) -> Result<Map<String, Value>, SettingError> {
        /// The options the API accepts for the built-in kinds.
        #[derive(Deserialize)]
        #[serde(deny_unknown_fields)]
        struct Request {
            #[serde(default)]
            max_iters: Option<usize>,
            #[serde(default)]
            kernel: Option<KernelStructure>,
            #[serde(default)]
            inducing: Option<usize>,
        }
        let request: Request = from_value_strict(Value::Object(options.clone()))?;
        let mut settings = LatentSettings::new(kind, latent_dim);
        if let Some(kernel) = request.kernel {
            if !takes_kernel {
                return Err(SettingError::new(
                    "kernel",
                    format!("applies to {} models only", LatentKind::Cgplvm),
                ));
            }
            settings.kernel = kernel;
        }
        if let Some(max_iters) = request.max_iters {
            settings.max_iters = max_iters;
        }
        if request.inducing.is_some() && !takes_inducing {
            return Err(SettingError::new(
                "inducing",
                format!(
                    "applies to {} and {} models only",
                    LatentKind::Gplvm,
                    LatentKind::Cgplvm
                ),
            ));
        }
        settings.inducing = request.inducing;
        settings
            .validate()
            .map_err(|e| SettingError::new(e.field(), e.to_string()))?;
        Ok(ModelSettings::from(&settings).options)
    }
}

/// Errors of fitting and using a latent model.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LatentError {
    /// A setting is out of range.
    #[error("{field}: {message}")]
    InvalidSetting {
        /// The settings field.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// The data (weights, contexts or a query) does not fit the model.
    #[error("{field}: {message}")]
    InvalidData {
        /// Which argument.
        field: &'static str,
        /// What is wrong with it.
        message: String,
    },
    /// A linear-algebra failure (e.g. a covariance that stays singular with jitter).
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The kernel rejected its parameters.
    #[error(transparent)]
    Kernel(#[from] KernelError),
    /// The optimizer found no point where the likelihood could be evaluated.
    #[error("fit failed: {0}")]
    FitFailed(String),
    /// The kind has no encoder.
    #[error("weights: {kind} models cannot encode")]
    NoEncoder {
        /// The model kind.
        kind: LatentKind,
    },
}

impl LatentError {
    /// The field the error concerns (`model` for failures of the model itself).
    pub fn field(&self) -> &'static str {
        match self {
            LatentError::InvalidSetting { field, .. } | LatentError::InvalidData { field, .. } => {
                field
            }
            LatentError::NoEncoder { .. } => "weights",
            LatentError::Linalg(_) | LatentError::Kernel(_) | LatentError::FitFailed(_) => "model",
        }
    }
}

fn invalid_data(field: &'static str, message: String) -> LatentError {
    LatentError::InvalidData { field, message }
}

/// A decoded point: the weights' predictive mean and variance, in original units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decoded {
    /// Mean of the weights (D).
    pub mean: Vec<f64>,
    /// Variance of each weight (D): for the GP kinds the posterior variance of
    /// the noise-free function (shared across standardized outputs, rescaled per
    /// weight); for PCA the residual (probabilistic PCA) variance.
    pub variance: Vec<f64>,
}

/// Per-column affine map to standardized units: (v − mean) / scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Scaler {
    mean: Vec<f64>,
    scale: Vec<f64>,
}

impl Scaler {
    /// Column means and (with `standardize`) population standard deviations;
    /// a column without spread keeps scale 1.
    fn fit(rows: &[Vec<f64>], dim: usize, standardize: bool) -> Scaler {
        let n = rows.len().max(1) as f64;
        let mean: Vec<f64> = (0..dim)
            .map(|c| rows.iter().map(|r| r[c]).sum::<f64>() / n)
            .collect();
        let scale = (0..dim)
            .map(|c| {
                let var = rows.iter().map(|r| (r[c] - mean[c]).powi(2)).sum::<f64>() / n;
                let sd = var.sqrt();
                if standardize && sd > 1e-12 * mean[c].abs().max(1e-300) {
                    sd
                } else {
                    1.0
                }
            })
            .collect();
        Scaler { mean, scale }
    }

    fn apply(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.scale))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    /// The scaler of the columns `range`.
    fn slice(&self, range: std::ops::Range<usize>) -> Scaler {
        Scaler {
            mean: self.mean[range.clone()].to_vec(),
            scale: self.scale[range].to_vec(),
        }
    }

    fn invert(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.scale))
            .map(|(v, (m, s))| v * s + m)
            .collect()
    }
}

/// A fitted latent model (serde data; see the module doc).
#[derive(Debug, Clone)]
pub struct LatentModel {
    settings: ModelSettings,
    weight_dim: usize,
    context_dim: usize,
    /// Standardization of the weights (PCA: centering and optional scaling).
    weights_scaler: Scaler,
    /// One latent point per demonstration, in demonstration order.
    latent: Vec<Vec<f64>>,
    log_likelihood: f64,
    iterations: usize,
    stopped_early: bool,
    reconstruction_rmse: f64,
    body: Arc<dyn FittedLatent>,
}

/// The stored form of a [`LatentModel`] (format [`STATE_FORMAT_VERSION`]): the
/// body as its kind writes it.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct StoredForm {
    settings: ModelSettings,
    weight_dim: usize,
    context_dim: usize,
    weights_scaler: Scaler,
    latent: Vec<Vec<f64>>,
    log_likelihood: f64,
    iterations: usize,
    stopped_early: bool,
    reconstruction_rmse: f64,
    body: Value,
}

impl Serialize for LatentModel {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        StoredForm {
            settings: self.settings.clone(),
            weight_dim: self.weight_dim,
            context_dim: self.context_dim,
            weights_scaler: self.weights_scaler.clone(),
            latent: self.latent.clone(),
            log_likelihood: self.log_likelihood,
            iterations: self.iterations,
            stopped_early: self.stopped_early,
            reconstruction_rmse: self.reconstruction_rmse,
            body: self.body.to_json(),
        }
        .serialize(serializer)
    }
}

impl<'de> Deserialize<'de> for LatentModel {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let stored = StoredForm::deserialize(deserializer)?;
        let body = stored
            .settings
            .kind
            .family()
            .restore(stored.body)
            .map_err(serde::de::Error::custom)?;
        Ok(LatentModel {
            settings: stored.settings,
            weight_dim: stored.weight_dim,
            context_dim: stored.context_dim,
            weights_scaler: stored.weights_scaler,
            latent: stored.latent,
            log_likelihood: stored.log_likelihood,
            iterations: stored.iterations,
            stopped_early: stored.stopped_early,
            reconstruction_rmse: stored.reconstruction_rmse,
            body,
        })
    }
}

/// Checks that `rows` are `n` finite rows of length `dim`.
fn check_rows(field: &'static str, rows: &[Vec<f64>], dim: usize) -> Result<(), LatentError> {
    for (i, r) in rows.iter().enumerate() {
        if r.len() != dim {
            return Err(invalid_data(
                field,
                format!("row {i} has {} values, expected {dim}", r.len()),
            ));
        }
        if r.iter().any(|v| !v.is_finite()) {
            return Err(invalid_data(field, format!("row {i} is not finite")));
        }
    }
    Ok(())
}

fn check_vector(field: &'static str, v: &[f64], dim: usize) -> Result<(), LatentError> {
    if v.len() != dim {
        return Err(invalid_data(
            field,
            format!("{} values, expected {dim}", v.len()),
        ));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(invalid_data(field, "must be finite".into()));
    }
    Ok(())
}

impl LatentModel {
    /// Fits a latent model to `weights` (N rows of D) with contexts `contexts`
    /// (N rows of C; C may be 0 unless the kind needs a context). `settings` are
    /// a [`ModelSettings`] or, for the built-in kinds, a [`LatentSettings`].
    ///
    /// `rng` only fills latent dimensions that the PCA initialization leaves
    /// empty (rank-deficient data), so a fit is a function of the data, the
    /// settings and the seed. `progress(iteration, log_likelihood)` is called
    /// after every L-BFGS iteration of the GPLVM kinds with the best
    /// log-likelihood so far; returning `false` stops the fit, which then returns
    /// the best point reached (see [`LatentModel::stopped_early`]).
    pub fn fit(
        settings: impl Into<ModelSettings>,
        weights: &[Vec<f64>],
        contexts: &[Vec<f64>],
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(usize, f64) -> bool,
    ) -> Result<LatentModel, LatentError> {
        LatentModel::fit_with_trajectories(settings, weights, contexts, None, rng, &mut |step| {
            progress(step.step, step.objective)
        })
    }

    /// [`LatentModel::fit`] with the demonstrations' trajectories, which the
    /// kinds that need trajectories ([`LatentKind::needs_trajectories`]) fit
    /// (in demonstration order, one per weights row; checked against the
    /// settings by [`ModelSettings::check_trajectories`]). Other kinds ignore
    /// them. `progress` sees every [`FitStep`]: a VTAE fit reports every epoch
    /// with −loss as the objective and the epoch's KL term.
    pub fn fit_with_trajectories(
        settings: impl Into<ModelSettings>,
        weights: &[Vec<f64>],
        contexts: &[Vec<f64>],
        trajectories: Option<&TrajectoryData>,
        rng: &mut dyn RngCore,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<LatentModel, LatentError> {
        let settings = settings.into();
        let n = weights.len();
        if n < 2 {
            return Err(invalid_data(
                "weights",
                format!("need at least 2 demonstrations, got {n}"),
            ));
        }
        let d = weights[0].len();
        if d == 0 {
            return Err(invalid_data("weights", "rows are empty".into()));
        }
        check_rows("weights", weights, d)?;
        if contexts.len() != n {
            return Err(invalid_data(
                "contexts",
                format!("{} rows for {n} demonstrations", contexts.len()),
            ));
        }
        let c = contexts[0].len();
        check_rows("contexts", contexts, c)?;
        let trajectories = match trajectories {
            Some(data) if settings.kind.needs_trajectories() => {
                if data.trajectories.len() != n {
                    return Err(invalid_data(
                        "trajectories",
                        format!("{} for {n} demonstrations", data.trajectories.len()),
                    ));
                }
                Some(data)
            }
            _ => None,
        };
        settings.check_shape(FitShape {
            demonstrations: n,
            weight_dim: d,
            context_dim: c,
            trajectory: trajectories.map(|data| {
                let steps = data.trajectories[0].len();
                (steps, data.trajectories[0].first().map_or(0, Vec::len))
            }),
        })?;
        settings.check_weights(weights)?;
        let training = Training {
            weights,
            contexts,
            trajectories,
        };
        let fit = settings
            .kind
            .family()
            .fit(&settings, training, rng, progress)?;
        let mut model = LatentModel {
            settings,
            weight_dim: d,
            context_dim: c,
            weights_scaler: fit.weights_scaler,
            latent: fit.latent,
            log_likelihood: fit.log_likelihood,
            iterations: fit.iterations,
            stopped_early: fit.stopped_early,
            reconstruction_rmse: 0.0,
            body: fit.body,
        };
        model.reconstruction_rmse = model.training_rmse(weights, contexts)?;
        Ok(model)
    }

    /// RMS error of the decoded latent points against their `weights` (original units).
    fn training_rmse(
        &self,
        weights: &[Vec<f64>],
        contexts: &[Vec<f64>],
    ) -> Result<f64, LatentError> {
        let mut sq = 0.0;
        for (i, w) in weights.iter().enumerate() {
            let mean = self.decode(&self.latent[i], &contexts[i])?.mean;
            sq += mean
                .iter()
                .zip(w)
                .map(|(a, b)| (a - b).powi(2))
                .sum::<f64>();
        }
        Ok((sq / (weights.len() * self.weight_dim) as f64).sqrt())
    }

    /// The widths of the views of a multi-view kind (`shared-gplvm`), in the
    /// order their values sit in a weights row; `None` for the other kinds.
    pub fn view_widths(&self) -> Option<Vec<usize>> {
        self.body.view_widths()
    }

    /// The views' widths and column ranges, or an error naming `field` for
    /// kinds with a single view.
    fn views(&self, field: &'static str) -> Result<Vec<std::ops::Range<usize>>, LatentError> {
        self.body
            .view_widths()
            .map(|w| shared::view_ranges(&w))
            .ok_or_else(|| {
                invalid_data(field, format!("{} models have a single view", self.kind()))
            })
    }

    /// Maps `values` of view `from` to view `to`: the latent point (through the
    /// back constraint when it is on `from`, else by maximizing `from`'s
    /// predictive density), then `to`'s predictive mean and variance, in
    /// original units. Multi-view kinds only.
    pub fn map_view(&self, from: usize, to: usize, values: &[f64]) -> Result<Mapped, LatentError> {
        let ranges = self.views("from")?;
        for (field, view) in [("from", from), ("to", to)] {
            if view >= ranges.len() {
                return Err(invalid_data(
                    field,
                    format!("view {view} of {} views", ranges.len()),
                ));
            }
        }
        check_vector("values", values, ranges[from].len())?;
        let y = self
            .weights_scaler
            .slice(ranges[from].clone())
            .apply(values);
        let latent = self
            .body
            .encode_view(from, &y)
            .expect("multi-view kinds encode views")?;
        let decoded = self.decode(&latent, &vec![0.0; self.context_dim])?;
        Ok(Mapped {
            latent,
            mean: decoded.mean[ranges[to].clone()].to_vec(),
            variance: decoded.variance[ranges[to].clone()].to_vec(),
        })
    }

    /// Transfers a multi-view model to new values of view `view` (N rows, one
    /// per training point, in order, of any width): the latent points, the
    /// back constraint and the other views are kept, and only the new view's
    /// kernel and noise are fitted by L-BFGS (at most `max_iters` iterations,
    /// 1..=100000; `progress` as in a fit). The result's iterations are the
    /// transfer's; its settings are the model's with the new view's width.
    pub fn transfer(
        &self,
        view: usize,
        values: &[Vec<f64>],
        max_iters: usize,
        progress: &mut dyn FnMut(FitStep) -> bool,
    ) -> Result<LatentModel, LatentError> {
        let ranges = self.views("view")?;
        if view >= ranges.len() {
            return Err(invalid_data(
                "view",
                format!("view {view} of {} views", ranges.len()),
            ));
        }
        let n = self.latent.len();
        if values.len() != n {
            return Err(invalid_data(
                "weights",
                format!("{} rows for a model of {n} points", values.len()),
            ));
        }
        let width = values[0].len();
        if width == 0 {
            return Err(invalid_data("weights", "rows are empty".into()));
        }
        check_rows("weights", values, width)?;
        let scaler = Scaler::fit(values, width, true);
        let y = values.iter().map(|r| scaler.apply(r)).collect();
        let t = self
            .body
            .transfer(&self.settings, view, y, max_iters, progress)
            .expect("multi-view kinds transfer")?;
        let mut weights_scaler = Scaler {
            mean: Vec::new(),
            scale: Vec::new(),
        };
        for (v, range) in ranges.iter().enumerate() {
            let part = if v == view {
                scaler.clone()
            } else {
                self.weights_scaler.slice(range.clone())
            };
            weights_scaler.mean.extend(part.mean);
            weights_scaler.scale.extend(part.scale);
        }
        let weights: Vec<Vec<f64>> = t.outputs.iter().map(|r| weights_scaler.invert(r)).collect();
        let mut model = LatentModel {
            settings: t.settings,
            weight_dim: weights_scaler.mean.len(),
            context_dim: self.context_dim,
            weights_scaler,
            latent: self.latent.clone(),
            log_likelihood: t.log_likelihood,
            iterations: t.iterations,
            stopped_early: t.stopped_early,
            reconstruction_rmse: 0.0,
            body: t.body,
        };
        let contexts = vec![vec![0.0; self.context_dim]; n];
        model.reconstruction_rmse = model.training_rmse(&weights, &contexts)?;
        Ok(model)
    }

    /// The settings the model was fitted with.
    pub fn settings(&self) -> &ModelSettings {
        &self.settings
    }

    /// The model kind.
    pub fn kind(&self) -> LatentKind {
        self.settings.kind
    }

    /// Latent dimension Q.
    pub fn latent_dim(&self) -> usize {
        self.settings.latent_dim
    }

    /// Weight dimension D.
    pub fn weight_dim(&self) -> usize {
        self.weight_dim
    }

    /// Context dimension C of the training data (decode and encode expect it;
    /// PCA and the plain GPLVM ignore the values).
    pub fn context_dim(&self) -> usize {
        self.context_dim
    }

    /// Decodes (latent, context) to weights: mean and variance in original units.
    pub fn decode(&self, latent: &[f64], context: &[f64]) -> Result<Decoded, LatentError> {
        check_vector("latent", latent, self.latent_dim())?;
        check_vector("context", context, self.context_dim)?;
        let (mean_std, var_std) = self.body.decode(latent, context)?;
        let mean = self.weights_scaler.invert(&mean_std);
        let variance = self
            .weights_scaler
            .scale
            .iter()
            .zip(&var_std)
            .map(|(s, v)| v * s * s)
            .collect();
        Ok(Decoded { mean, variance })
    }

    /// Encodes a new demonstration's `weights` at `context` to a latent point:
    /// PCA in closed form; the GP kinds by maximizing the predictive density of
    /// the weights over x with s fixed (plus the prior when enabled), by L-BFGS
    /// from the best of the nearest training demonstrations' latent points.
    /// [`LatentError::NoEncoder`] for kinds without an encoder.
    pub fn encode(&self, weights: &[f64], context: &[f64]) -> Result<Vec<f64>, LatentError> {
        check_vector("weights", weights, self.weight_dim)?;
        check_vector("context", context, self.context_dim)?;
        let y = self.weights_scaler.apply(weights);
        self.body
            .encode(&y, context)
            .unwrap_or(Err(LatentError::NoEncoder {
                kind: self.settings.kind,
            }))
    }

    /// The trajectory a latent point decodes to directly (trajectory kinds:
    /// the network's output, before the task's encoding), or `None` for kinds
    /// that model weights.
    pub fn decode_trajectory(&self, latent: &[f64]) -> Option<Result<Vec<Vec<f64>>, LatentError>> {
        if let Err(e) = check_vector("latent", latent, self.latent_dim()) {
            return Some(Err(e));
        }
        self.body.decode_trajectory(latent)
    }

    /// The latent point (μ) of a trajectory of the model's shape (trajectory
    /// kinds), or `None` for kinds that model weights (encode the trajectory's
    /// weights with [`LatentModel::encode`] instead).
    pub fn encode_trajectory(
        &self,
        trajectory: &[Vec<f64>],
    ) -> Option<Result<Vec<f64>, LatentError>> {
        self.body.encode_trajectory(trajectory)
    }

    /// The fitted latent point of each demonstration, in demonstration order.
    pub fn latent_points(&self) -> &[Vec<f64>] {
        &self.latent
    }

    /// Log-likelihood of the standardized training weights: log p(Y|X) of the
    /// GP kinds at the fitted X (without the latent prior), the probabilistic
    /// PCA log-likelihood for PCA.
    pub fn log_likelihood(&self) -> f64 {
        self.log_likelihood
    }

    /// L-BFGS iterations of the fit over all starts and phases (0 for PCA).
    pub fn iterations(&self) -> usize {
        self.iterations
    }

    /// Whether the progress callback stopped the fit before it converged.
    pub fn stopped_early(&self) -> bool {
        self.stopped_early
    }

    /// RMS error of the decoded training points against the training weights
    /// (original units, over all N·D entries).
    pub fn reconstruction_rmse(&self) -> f64 {
        self.reconstruction_rmse
    }

    /// The axis-aligned box (lower, upper) of the latent points, each side
    /// widened by `margin` times the box's width in that dimension (`margin` ≥ 0).
    pub fn bounding_box(&self, margin: f64) -> (Vec<f64>, Vec<f64>) {
        let q = self.latent_dim();
        let mut lower = vec![f64::INFINITY; q];
        let mut upper = vec![f64::NEG_INFINITY; q];
        for p in &self.latent {
            for k in 0..q {
                lower[k] = lower[k].min(p[k]);
                upper[k] = upper[k].max(p[k]);
            }
        }
        let margin = margin.max(0.0);
        for k in 0..q {
            let pad = margin * (upper[k] - lower[k]);
            lower[k] -= pad;
            upper[k] += pad;
        }
        (lower, upper)
    }

    /// The axis-aligned box (lower, upper) of the latent points' mean ± `k`
    /// standard deviations per dimension (population s.d., at least 1e-6;
    /// `k` > 0): unlike [`Self::bounding_box`] it does not grow with the number
    /// of points, whose extremes do.
    pub fn spread_box(&self, k: f64) -> (Vec<f64>, Vec<f64>) {
        let n = self.latent.len().max(1) as f64;
        (0..self.latent_dim())
            .map(|j| {
                let mean = self.latent.iter().map(|p| p[j]).sum::<f64>() / n;
                let var = self
                    .latent
                    .iter()
                    .map(|p| (p[j] - mean).powi(2))
                    .sum::<f64>()
                    / n;
                let half = (k * var.sqrt()).max(1e-6);
                (mean - half, mean + half)
            })
            .unzip()
    }

    /// Relevance of each latent dimension as the model summary shows it: the
    /// ARD inverse squared length-scale (GP kinds), the explained variance
    /// ratio of the kept components (PCA).
    pub fn relevance(&self) -> Vec<f64> {
        self.body.relevance()
    }

    /// ARD relevance 1/ℓ² of each latent dimension (GP kinds; `None` for PCA).
    pub fn ard_relevance(&self) -> Option<Vec<f64>> {
        self.body.ard_relevance()
    }

    /// Fraction of the (standardized) variance explained by each principal
    /// component (PCA only; all D components, descending, summing to 1).
    pub fn explained_variance_ratio(&self) -> Option<Vec<f64>> {
        self.body.explained_variance_ratio()
    }

    /// Noise variance of the standardized weights (GP kinds: the fitted white
    /// noise; PCA: the residual variance; eigenforce: the mean residual
    /// variance of the training weights).
    pub fn noise_variance(&self) -> f64 {
        self.body.noise_variance()
    }

    /// The singular spectrum of each SVD (eigenforce libraries: one per group
    /// of dofs, in the order of the latent dimensions; `None` for other kinds).
    pub fn spectra(&self) -> Option<Vec<Spectrum>> {
        self.body.spectra()
    }
}
