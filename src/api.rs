//! The JSON types of the HTTP API v1 (the contract of `docs/API.md`).
//!
//! Plain serde data shared by `http` (bodies, OpenAPI schemas) and `service`
//! (use-case inputs and outputs). No logic lives here beyond serde defaults.

use serde::{Deserialize, Serialize};
use serde_json::Value;
use utoipa::{IntoParams, ToSchema};

/// Declares a closed set of values spelled as text, with one spelling per variant
/// shared by serde (JSON), the OpenAPI enum, `as_str`/`Display` and `FromStr`
/// (query strings, the database).
macro_rules! text_enum {
    ($(#[$meta:meta])* $name:ident { $($(#[$variant_meta:meta])* $variant:ident = $text:tt,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, ToSchema)]
        pub enum $name {
            $($(#[$variant_meta])* #[serde(rename = $text)] $variant,)+
        }

        impl $name {
            /// Every value, in declaration order.
            pub const ALL: &'static [$name] = &[$($name::$variant,)+];

            /// The text form.
            pub fn as_str(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)+
                }
            }

            /// The text forms joined by `, `, for messages that list the choices.
            pub fn choices() -> String {
                $name::ALL.iter().map(|v| v.as_str()).collect::<Vec<_>>().join(", ")
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = UnknownValue;
            fn from_str(text: &str) -> Result<$name, UnknownValue> {
                $name::ALL
                    .iter()
                    .copied()
                    .find(|v| v.as_str() == text)
                    .ok_or_else(|| UnknownValue(format!("must be one of {}", $name::choices())))
            }
        }
    };
}

/// A text that names no value of a closed set; the message lists the choices.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct UnknownValue(pub String);

text_enum! {
    /// Where a trial is in its lifecycle: `leased` → `completed` | `failed` |
    /// `expired`, and `expired` → `completed` (a late tell) | `failed`.
    TrialState {
        /// Leased to a worker, not yet told.
        Leased = "leased",
        /// Told its reward.
        Completed = "completed",
        /// Failed by the worker.
        Failed = "failed",
        /// Its lease lapsed without a tell.
        Expired = "expired",
    }
}

text_enum! {
    /// Where a run is: `active` until its optimiser converges.
    RunState {
        /// The optimiser is searching.
        Active = "active",
        /// The optimiser reported convergence.
        Converged = "converged",
        /// Stopped (reserved; no use case sets it yet).
        Stopped = "stopped",
    }
}

text_enum! {
    /// Where a latent model's fit is: `queued` → `fitting` → `ready` | `failed`.
    ModelStatus {
        /// Waiting for a fit slot.
        Queued = "queued",
        /// Being fitted.
        Fitting = "fitting",
        /// Fitted; usable as a search space.
        Ready = "ready",
        /// The fit failed (see `error`).
        Failed = "failed",
    }
}
pub use crate::core::latent::LatentKind;

/// One named context dimension with its bounds (`lower < upper`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ContextDim {
    /// Name of the context variable, unique within the task.
    pub name: String,
    /// Smallest allowed value.
    pub lower: f64,
    /// Largest allowed value.
    pub upper: f64,
}

/// Shape of the trajectories of a task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TrajectoryShape {
    /// Degrees of freedom (values per time step).
    pub dof: u32,
    /// Number of time steps of a decoded trajectory.
    pub steps: u32,
    /// Time step in seconds.
    pub dt: f64,
}

fn default_dmp_alpha() -> f64 {
    crate::core::primitives::Dmp::DEFAULT_ALPHA
}

/// How a task's motions are parameterized.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Encoding {
    /// ProMP-style normalized Gaussian basis over normalized time; D = dof × basis.
    Promp {
        /// Basis functions per degree of freedom.
        basis: u32,
    },
    /// Discrete dynamic movement primitive per degree of freedom; D = dof × basis.
    Dmp {
        /// Basis functions per degree of freedom.
        basis: u32,
        /// Spring gain α (default 25).
        #[serde(default = "default_dmp_alpha")]
        alpha: f64,
        /// Damping gain β (default α/4).
        #[serde(default)]
        beta: Option<f64>,
        /// Canonical system decay α_z (default α/3).
        #[serde(default)]
        alpha_z: Option<f64>,
        /// Scale the forcing term by (goal − start); off by default.
        #[serde(default)]
        scale_amplitude: bool,
        /// Fixed start position; otherwise each demonstration's first point.
        #[serde(default)]
        start: Option<Vec<f64>>,
        /// Fixed goal position; otherwise each demonstration's last point.
        #[serde(default)]
        goal: Option<Vec<f64>>,
    },
    /// The parameters are the policy itself (benchmark functions, black boxes).
    Raw {
        /// Parameter dimension D.
        dim: u32,
    },
}

/// Box bounds on the D parameters.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Bounds {
    /// Lower bound per parameter.
    pub lower: Vec<f64>,
    /// Upper bound per parameter.
    pub upper: Vec<f64>,
}

/// Body of `POST /v1/tasks`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewTask {
    /// Human name of the skill.
    pub name: String,
    /// Context dimensions (may be empty).
    #[serde(default)]
    pub context: Vec<ContextDim>,
    /// Trajectory shape; required for `promp` and `dmp`, absent for `raw`.
    #[serde(default)]
    pub trajectory: Option<TrajectoryShape>,
    /// Parameterization of the motions.
    pub encoding: Encoding,
    /// Optional bounds on the parameters.
    #[serde(default)]
    pub bounds: Option<Bounds>,
    /// Free-form metadata object.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub metadata: Option<serde_json::Map<String, Value>>,
}

/// A stored task.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Task {
    /// Task id.
    pub id: i64,
    /// Human name of the skill.
    pub name: String,
    /// Context dimensions.
    pub context: Vec<ContextDim>,
    /// Trajectory shape (absent for `raw`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<TrajectoryShape>,
    /// Parameterization, with every default filled in.
    pub encoding: Encoding,
    /// Parameter bounds, if given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bounds: Option<Bounds>,
    /// Free-form metadata.
    #[schema(value_type = Object)]
    pub metadata: serde_json::Map<String, Value>,
    /// Parameter dimension D.
    pub parameter_dim: u32,
    /// Number of demonstrations.
    pub demonstrations: i64,
    /// Number of latent models.
    pub models: i64,
    /// Number of runs.
    pub runs: i64,
    /// Creation time (RFC 3339 UTC).
    pub created_at: String,
}

/// One demonstration in an upload: a trajectory or weights, with its context.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDemonstration {
    /// Context of the demonstration (length C).
    #[serde(default)]
    pub context: Vec<f64>,
    /// Trajectory, rows of `dof` values (encoded on upload).
    #[serde(default)]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Parameters directly (length D).
    #[serde(default)]
    pub weights: Option<Vec<f64>>,
    /// Reward the demonstration achieved, if known.
    #[serde(default)]
    pub reward: Option<f64>,
    /// Free label, e.g. the instructor.
    #[serde(default)]
    pub label: Option<String>,
    /// Id of the demonstration of another task (another embodiment, e.g. the
    /// human's) that shows the same motion: the pair a `shared-gplvm` model
    /// of this task learns from.
    #[serde(default)]
    pub source_demonstration: Option<i64>,
    /// An image of the motion (for perception models), at most 128 × 128 × 3.
    #[serde(default)]
    pub image: Option<Image>,
}

/// A small image: `height × width × channels` values in [0, 1], row-major with
/// the channels innermost (`pixels[(y·width + x)·channels + c]`). Sides
/// 4..=128 pixels, 1 (grayscale) or 3 (RGB) channels; a larger image is 413,
/// a wrong length, channel count or a value outside [0, 1] is 422.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Image {
    /// Rows, 4..=128.
    #[schema(minimum = 4, maximum = 128)]
    pub height: u32,
    /// Columns, 4..=128.
    #[schema(minimum = 4, maximum = 128)]
    pub width: u32,
    /// 1 (grayscale) or 3 (RGB).
    #[schema(minimum = 1, maximum = 3)]
    pub channels: u32,
    /// The `height · width · channels` values, each in [0, 1].
    pub pixels: Vec<f64>,
}

/// Body of `POST /v1/tasks/{task_id}/demonstrations` (all or nothing).
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewDemonstrations {
    /// The demonstrations; at least one.
    #[schema(min_items = 1)]
    pub demonstrations: Vec<NewDemonstration>,
}

/// Ids of created records, in request order.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct CreatedIds {
    /// The new ids.
    pub ids: Vec<i64>,
}

/// A stored demonstration.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Demonstration {
    /// Demonstration id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// Context (length C).
    pub context: Vec<f64>,
    /// Encoded parameters (length D).
    pub weights: Vec<f64>,
    /// The uploaded trajectory, if it came as one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Reward, if given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward: Option<f64>,
    /// Label, if given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub label: Option<String>,
    /// The paired demonstration of another task, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub source_demonstration: Option<i64>,
    /// The uploaded image, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image: Option<Image>,
    /// Creation time (RFC 3339 UTC).
    pub created_at: String,
}

/// Body of `POST /v1/tasks/{task_id}/models/{model_id}/perception`: the
/// perception model's settings (each optional, defaults in docs/MODELS.md) and seed.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewPerception {
    /// Feature extractor: `trained` (a small CNN trained on the task's images,
    /// then frozen; default) or `fixed` (the same CNN at its seeded random
    /// initialization).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(pattern = "^(trained|fixed)$")]
    pub features: Option<String>,
    /// Head: `linear` (closed-form ridge; default) or `mlp` (one hidden layer, Adam).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(pattern = "^(linear|mlp)$")]
    pub head: Option<String>,
    /// Relative ridge λ ≥ 0 of the linear head (default: the one of 1e-3,
    /// 1e-2, 0.1, 1, 10, 100 with the lowest validation MSE).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ridge: Option<f64>,
    /// Epochs of the mlp head, 1..=10000 (default 100).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<u32>,
    /// Epochs of the trained extractor, 1..=10000 (default 30).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub feature_epochs: Option<u32>,
    /// Hidden units of the mlp head, 1..=4096 (default 64).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub hidden: Option<u32>,
    /// Adam step size of the trained extractor and the mlp head (default 1e-3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Images per Adam step, 1..=4096 (default 32).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<u32>,
    /// Fraction of the images held out for validation, in (0, 0.5) (default 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub validation_fraction: Option<f64>,
    /// Fraction held out for the test, in (0, 0.5) (default 0.05).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_fraction: Option<f64>,
    /// Seed of the split, the initialization and the batches (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(minimum = 0, maximum = 9007199254740991_u64)]
    pub seed: Option<u64>,
}

/// A perception model: images of a task to the latent points (library weights)
/// of one of its latent models.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Perception {
    /// Perception model id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// The latent model whose weights it predicts.
    pub model_id: i64,
    /// Where the fit is.
    pub status: ModelStatus,
    /// Every setting, defaults resolved.
    #[schema(value_type = Object)]
    pub settings: Value,
    /// Seed.
    pub seed: u64,
    /// The phase and epoch of a fit in flight.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub progress: Option<PerceptionProgress>,
    /// Fit time in milliseconds, once ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_ms: Option<i64>,
    /// Why the fit failed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Creation time (RFC 3339 UTC).
    pub created_at: String,
    /// Errors of the fit, once ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub summary: Option<PerceptionSummary>,
}

/// Progress of a perception fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PerceptionProgress {
    /// `features` (training the extractor), `extract` (computing features) or
    /// `head` (training the mlp head).
    pub phase: String,
    /// Epochs done in the phase.
    pub epoch: u64,
    /// Epochs of the phase (0 for closed-form phases).
    pub epochs: u64,
    /// Mean squared standardized training error of the last epoch.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
}

/// Mean squared error of the predicted latent weights on each set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SetMse {
    /// Training set.
    pub train: f64,
    /// Validation set.
    pub validation: f64,
    /// Test set.
    pub test: f64,
}

/// How well a ready perception model predicts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PerceptionSummary {
    /// The shape every image has.
    pub image_shape: ImageShape,
    /// Images in the training, validation and test sets.
    pub train: usize,
    /// Validation images.
    pub validation: usize,
    /// Test images.
    pub test: usize,
    /// MSE of the predicted latent weights (mean over images and weights).
    pub mse: SetMse,
    /// MSE of predicting the training set's mean latent weights for every image.
    pub mean_baseline_mse: SetMse,
    /// RMSE between the trajectories decoded from the test images' predicted
    /// weights and the demonstrations' own (absent for `raw` tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_trajectory_rmse: Option<f64>,
    /// The same for the mean latent weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_baseline_test_trajectory_rmse: Option<f64>,
    /// The demonstrations of the test set (never fitted on).
    pub test_demonstrations: Vec<i64>,
    /// The relative ridge the linear head used (the given `ridge`, or the one
    /// validation chose); absent for `mlp`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ridge: Option<f64>,
}

/// The shape of an image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ImageShape {
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Channels.
    pub channels: u32,
}

/// Body of `POST .../perception/{perception_id}/predict`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    /// The image, of the model's shape.
    pub image: Image,
    /// Context (length C) the weights are decoded at.
    #[serde(default)]
    pub context: Vec<f64>,
}

/// Answer of `POST .../perception/{perception_id}/predict`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Prediction {
    /// Predicted latent point (library weights, length Q): the mean to start a
    /// run of `space: {kind: latent, model_id}` from (`optimizer.mean`).
    pub latent: Vec<f64>,
    /// Expected squared error of each latent weight (its validation MSE).
    pub variance: Vec<f64>,
    /// In [0, 1]: the fraction of validation images whose features are at
    /// least as far from the training images' as this image's.
    pub confidence: f64,
    /// The task's parameters the latent point decodes to (length D).
    pub weights: Vec<f64>,
    /// The decoded trajectory (absent for `raw` tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<Vec<f64>>>,
}

/// Body of `POST /v1/tasks/{task_id}/models` (latent model fitting).
///
/// Every field besides `kind`, `latent_dim`, `margin` and `seed` is an option of
/// the kind, which parses it (a kind refuses the options it does not take).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewModel {
    /// The latent model kind.
    #[schema(schema_with = latent_kind_schema)]
    pub kind: LatentKind,
    /// Latent dimension Q.
    pub latent_dim: u32,
    /// `additive` or `product` (c-GPLVM only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(pattern = "^(additive|product)$")]
    pub kernel: Option<String>,
    /// Iteration cap of the fit (GPLVM kinds; for a `shared-gplvm` transfer,
    /// its cap, default the base model's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_iters: Option<u32>,
    /// Inducing inputs M of a sparse fit (GPLVM kinds; 1 <= M <= the number of
    /// demonstrations): Titsias's collapsed bound, as GPy's `SparseGPLVM`, in
    /// O(N M^2) per evaluation. Absent: the exact fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inducing: Option<u32>,
    /// How an `eigenforce` library splits the dofs: `"joint"` (one SVD over
    /// all dofs, the default), `"independent"` (one per dof) or
    /// `{"groups": [[0, 1], [2, 3]]}` (one per group; every dof in exactly one
    /// group). `latent_dim` is the total, split equally between the groups.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(schema_with = structure_schema)]
    pub structure: Option<Value>,
    /// Forcing-term samples per dof of an `eigenforce` library (default 100; at
    /// least the task's basis count).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub samples: Option<u32>,
    /// Subtract the mean forcing term before the SVD (`eigenforce`; default true).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center: Option<bool>,
    /// `vtae` (default) or `vae`: the VTAE with or without its trajectory layer
    /// (vtae only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schema(pattern = "^(vtae|vae)$")]
    pub variant: Option<String>,
    /// Weight β ≥ 0 of the KL term (vtae only; default 0.1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub beta: Option<f64>,
    /// Training epochs, 1..=100000 (vtae only; default 500).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub epochs: Option<u32>,
    /// Demonstrations per Adam step, at most the number of demonstrations
    /// (vtae only; default 16).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub batch_size: Option<u32>,
    /// Adam step size in (0, 1] (vtae only; default 1e-3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learning_rate: Option<f64>,
    /// Adam's first-moment decay in [0, 1) (vtae only; default 0.5).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adam_beta1: Option<f64>,
    /// Adam's second-moment decay in [0, 1) (vtae only; default 0.999).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub adam_beta2: Option<f64>,
    /// The task whose paired demonstrations are the source view of a
    /// `shared-gplvm` model (e.g. the human's); every demonstration of this
    /// task must name its `source_demonstration` in that task (shared-gplvm only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_task: Option<i64>,
    /// Back constraint of a `shared-gplvm` model: the latent points are an RBF
    /// kernel regression of the `source` or `target` view's standardized
    /// values with this `lengthscale`; absent or null for free latent points.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub back_constraint: Option<BackConstraintRequest>,
    /// Kernel settings of each view of a `shared-gplvm` model (SE-ARD + white;
    /// each view's noise floor, default 1e-3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kernels: Option<ViewKernels>,
    /// L-BFGS iterations of the hyperparameters with the latent points fixed
    /// before the joint fit (shared-gplvm only; default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub warm_iters: Option<u32>,
    /// Transfer (shared-gplvm only): a ready `shared-gplvm` model of another
    /// task with the same source task; its latent points, back constraint and
    /// source view are kept and only this task's view's hyperparameters are
    /// fitted. This task's demonstrations must pair with the same source
    /// demonstrations; `latent_dim` must be the base model's, and the base's
    /// settings apply (`back_constraint`, `kernels`, `warm_iters` are refused).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfer_from: Option<i64>,
    /// Widening of each side of the summary's `latent_box` (the fitted points'
    /// bounding box), as a fraction of its extent (default 0.1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub margin: Option<f64>,
    /// Seed of the fit (default 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seed: Option<u64>,
}

/// One view of a `shared-gplvm` model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum View {
    /// The source task's demonstrations (e.g. the human's).
    Source,
    /// This task's demonstrations (e.g. the robot's).
    Target,
}

/// A kernel back constraint of a `shared-gplvm` model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BackConstraintRequest {
    /// The view the latent points are a function of.
    pub view: View,
    /// RBF length-scale on the view's standardized values (positive).
    pub lengthscale: f64,
}

/// The kernel settings of the two views of a `shared-gplvm` model.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ViewKernels {
    /// The source view's kernel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source: Option<ViewKernel>,
    /// The target view's kernel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target: Option<ViewKernel>,
}

/// One view's SE-ARD + white kernel.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ViewKernel {
    /// Floor on the white noise variance of the view's standardized values, in
    /// (0, 1) (default 1e-3).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_floor: Option<f64>,
}

/// Body of `POST .../models/{model_id}/map`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MapRequest {
    /// Poses of the model's source task: rows of its weights (for a `raw`
    /// task, its joint values), one per time step of a trajectory; 1 to 1000 rows.
    #[schema(min_items = 1, max_items = 1000)]
    pub poses: Vec<Vec<f64>>,
}

/// Answer of `POST .../models/{model_id}/map`: one row per pose.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct MappedPoses {
    /// The latent point of each pose (length Q).
    pub latent: Vec<Vec<f64>>,
    /// This task's weights of each pose: the predictive mean (length D).
    pub weights: Vec<Vec<f64>>,
    /// The predictive variance of each weight (length D).
    pub variance: Vec<Vec<f64>>,
}

/// The OpenAPI schema of a latent kind: the names of the core's table of kinds,
/// described one by one.
fn latent_kind_schema() -> utoipa::openapi::Object {
    let described: Vec<String> = LatentKind::ALL
        .iter()
        .map(|k| format!("`{}`: {}", k.name(), k.description()))
        .collect();
    utoipa::openapi::ObjectBuilder::new()
        .schema_type(utoipa::openapi::schema::Type::String)
        .enum_values(Some(LatentKind::ALL.iter().map(|k| k.name())))
        .description(Some(format!(
            "The latent model kind. {}",
            described.join(" ")
        )))
        .build()
}

/// The OpenAPI schema of an eigenforce `structure`: a name or explicit groups.
fn structure_schema() -> utoipa::openapi::schema::Schema {
    use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, OneOfBuilder, Type};
    let dofs = ArrayBuilder::new().items(
        ObjectBuilder::new()
            .schema_type(Type::Integer)
            .minimum(Some(0)),
    );
    let one_of = OneOfBuilder::new()
        .item(
            ObjectBuilder::new()
                .schema_type(Type::String)
                .enum_values(Some(["joint", "independent"])),
        )
        .item(
            ObjectBuilder::new()
                .property("groups", ArrayBuilder::new().items(dofs))
                .required("groups"),
        )
        .description(Some("Eigenforce library structure: `joint`, `independent` or `{\"groups\": [[dof, ...], ...]}`."))
        .build();
    utoipa::openapi::schema::Schema::OneOf(one_of)
}

/// A latent model of a task's demonstrations.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Model {
    /// Model id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// The latent model kind.
    #[schema(schema_with = latent_kind_schema)]
    pub kind: LatentKind,
    /// Latent dimension Q.
    pub latent_dim: u32,
    /// Where the fit is.
    pub status: ModelStatus,
    /// Log-likelihood of the fit so far.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub log_likelihood: Option<f64>,
    /// Optimiser iterations so far (epochs for `vtae`).
    pub iterations: i64,
    /// The `vtae` loss of the last epoch (reconstruction + β·KL, summed over the
    /// demonstrations; −`log_likelihood`), while fitting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss: Option<f64>,
    /// The `vtae` KL term of the last epoch (summed over the demonstrations and
    /// latent dimensions), while fitting.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kl: Option<f64>,
    /// Fit time in milliseconds, once ready.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fit_ms: Option<i64>,
    /// Why the fit failed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// Creation time (RFC 3339 UTC).
    pub created_at: String,
    /// Fitted latent point of each demonstration (in demonstration order), once ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latent: Option<Vec<Vec<f64>>>,
    /// Quality of the fit, once ready.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub summary: Option<ModelSummary>,
}

/// How well a ready latent model fits its demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ModelSummary {
    /// Relevance of each latent dimension: the ARD inverse squared length-scale
    /// (GPLVM, c-GPLVM) or the explained variance ratio (PCA; eigenforce: each
    /// kept component's share of the variance over all groups).
    pub relevance: Vec<f64>,
    /// The singular spectrum of each SVD of an `eigenforce` library (one per
    /// group of dofs, in latent order); absent for other kinds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub spectra: Option<Vec<SpectrumSummary>>,
    /// Root-mean-square error of the demonstrations' weights decoded from their latent points.
    pub weights_rmse: f64,
    /// The same for their trajectories (absent for `raw` tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory_rmse: Option<f64>,
    /// The fitted points' bounding box, each side widened by the margin times its
    /// width (with margin 0 the c-GPLVM paper's search box; a latent run searches
    /// the points' mean ± 1 s.d. unless given a `search_box`).
    pub latent_box: Bounds,
    /// Number of demonstrations fitted.
    pub demonstrations: usize,
}

/// The singular spectrum of one group of an `eigenforce` library.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SpectrumSummary {
    /// The group's dofs.
    pub dofs: Vec<usize>,
    /// Every singular value of the group's forcing matrix, descending.
    pub singular_values: Vec<f64>,
    /// Each component's share of the group's variance (σᵢ² / Σσ²).
    pub explained_variance_ratio: Vec<f64>,
    /// Components the model keeps of the group.
    pub components: usize,
}

/// Body of `POST .../models/{model_id}/decode`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DecodeRequest {
    /// Latent point (length Q).
    pub latent: Vec<f64>,
    /// Context (length C).
    #[serde(default)]
    pub context: Vec<f64>,
}

/// Answer of `POST .../models/{model_id}/decode`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Decoded {
    /// Decoded parameters (length D): the model's posterior mean.
    pub weights: Vec<f64>,
    /// Predictive variance of each parameter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub variance: Option<Vec<f64>>,
    /// Decoded trajectory (absent for `raw` tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<Vec<f64>>>,
}

/// Body of `POST .../models/{model_id}/encode`: exactly one of `trajectory` and
/// `weights`, and the context.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct EncodeRequest {
    /// A trajectory of the task's shape (`steps` rows of `dof` values); encoded
    /// to weights by the task's encoding first (not for `raw` tasks).
    #[serde(default)]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Parameters (length D).
    #[serde(default)]
    pub weights: Option<Vec<f64>>,
    /// Context (length C).
    #[serde(default)]
    pub context: Vec<f64>,
}

/// Answer of `POST .../models/{model_id}/encode`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Encoded {
    /// The latent point (length Q) the model assigns to the input.
    pub latent: Vec<f64>,
}

/// Where a run searches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Space {
    /// Directly in the D movement-primitive parameters.
    Weights,
    /// In the latent space of a fitted model.
    Latent {
        /// The model (of the same task) whose latent space is searched.
        model_id: i64,
    },
}

/// Where a run's start distribution comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Init {
    /// From the task's demonstrations (default when there are any and no bounds).
    Demonstrations,
    /// From the task's parameter bounds.
    Bounds,
}

/// The schema of a run's `optimizer` object: `kind` from the core's table of
/// kinds, the settings of that kind beside it.
fn optimizer_schema() -> utoipa::openapi::Object {
    use crate::core::optimizer::{optimizer_kind_names, OptimizerSettings};
    use utoipa::openapi::schema::{AdditionalProperties, ObjectBuilder, Type};
    let mut builder = ObjectBuilder::new()
        .description(Some(
            "Optimiser: `{\"kind\": K, ...settings}`; settings and defaults in docs/OPTIMIZERS.md. The properties listed are the settings of every kind, typed by their defaults (each kind refuses the keys it does not have).",
        ))
        .property(
            "kind",
            ObjectBuilder::new()
                .schema_type(Type::String)
                .enum_values(Some(optimizer_kind_names())),
        );
    // Every kind's settings, typed by their defaults, so that clients and API
    // fuzzers see (and vary) them.
    let mut seen = std::collections::BTreeMap::new();
    for kind in optimizer_kind_names() {
        let defaults = OptimizerSettings::parse(&serde_json::json!({ "kind": kind }))
            .map(|settings| settings.to_json());
        if let Ok(Value::Object(fields)) = defaults {
            for (key, value) in fields {
                let json_type = match value {
                    Value::Bool(_) => Type::Boolean,
                    Value::Number(n) if n.is_u64() || n.is_i64() => Type::Integer,
                    Value::Number(_) => Type::Number,
                    Value::String(_) => Type::String,
                    Value::Array(_) => Type::Array,
                    Value::Object(_) => Type::Object,
                    // A default that depends on the task: its type is not known here.
                    Value::Null => continue,
                };
                if key != "kind" {
                    seen.entry(key).or_insert(json_type);
                }
            }
        }
    }
    for (key, json_type) in seen {
        builder = builder.property(key, ObjectBuilder::new().schema_type(json_type));
    }
    builder
        .required("kind")
        .additional_properties(Some(
            AdditionalProperties::<utoipa::openapi::Schema>::FreeForm(true),
        ))
        .build()
}

/// Body of `POST /v1/tasks/{task_id}/runs`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewRun {
    /// Optimiser: `{"kind": K, ...settings}` with K one of `random`, `bo-ucb`,
    /// `creps`, `creps-cma`, `cecer`, `ccmaes`, `cmore` (the core's table of kinds);
    /// settings and defaults in docs/OPTIMIZERS.md.
    #[schema(schema_with = optimizer_schema)]
    pub optimizer: Value,
    /// Search space (default: weights).
    #[serde(default)]
    pub space: Option<Space>,
    /// Seed of the run's random numbers (default: drawn and reported).
    #[serde(default)]
    #[schema(minimum = 0, maximum = 9007199254740991_u64)]
    pub seed: Option<u64>,
    /// Lease length of a trial in seconds (default 300).
    #[serde(default)]
    #[schema(minimum = 1, maximum = 604800)]
    pub lease_seconds: Option<u32>,
    /// Where the start distribution comes from.
    #[serde(default)]
    pub init: Option<Init>,
}

/// Number of trials per state.
#[derive(Debug, Clone, Default, Serialize, Deserialize, ToSchema)]
pub struct TrialCounts {
    /// Leased, not yet told.
    pub leased: i64,
    /// Told.
    pub completed: i64,
    /// Failed by the worker.
    pub failed: i64,
    /// Lease lapsed without a tell.
    pub expired: i64,
}

/// A run summary (`GET /v1/runs/{run_id}`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Run {
    /// Run id.
    pub id: i64,
    /// Task id.
    pub task_id: i64,
    /// The optimiser with every setting resolved.
    #[schema(value_type = Object)]
    pub optimizer: Value,
    /// Search space.
    pub space: Space,
    /// Seed.
    pub seed: u64,
    /// Lease length in seconds.
    pub lease_seconds: u32,
    /// Where the run is.
    pub state: RunState,
    /// Current generation of the optimiser.
    pub generation: i64,
    /// Trials per state.
    pub trials: TrialCounts,
    /// Completed trials told after their lease had lapsed.
    pub late_tells: i64,
    /// Best reward so far.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub best_reward: Option<f64>,
    /// Trial with the best reward.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub best_trial_id: Option<i64>,
    /// Fraction of successes among completed trials whose tell carried `success`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success_rate: Option<f64>,
    /// Optimiser-specific telemetry of the last update.
    #[schema(value_type = Object)]
    pub telemetry: Value,
    /// Creation time (RFC 3339 UTC).
    pub created_at: String,
}

/// Body of `POST /v1/runs/{run_id}/ask`.
#[derive(Debug, Clone, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AskRequest {
    /// The context to act in (length C; omit when C = 0).
    #[serde(default)]
    pub context: Vec<f64>,
    /// Name of the asking worker.
    #[serde(default)]
    pub worker: Option<String>,
    /// Also return the decoded trajectory.
    #[serde(default)]
    pub include_trajectory: bool,
}

/// Body of `POST .../tell`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TellRequest {
    /// Reward of the episode (finite; higher is better).
    pub reward: f64,
    /// Whether the episode met the task's success criterion.
    #[serde(default)]
    pub success: Option<bool>,
    /// Free-form metadata object.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub metadata: Option<serde_json::Map<String, Value>>,
}

/// Body of `POST .../fail`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FailRequest {
    /// Why the episode could not be run.
    #[schema(min_length = 1, max_length = 2000, pattern = "\\S")]
    pub reason: String,
}

/// Response of `POST .../heartbeat`.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Lease {
    /// New end of the lease (RFC 3339 UTC).
    pub lease_expires_at: String,
}

/// One trial: an ask and, later, its outcome.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Trial {
    /// Trial id.
    pub id: i64,
    /// Run id.
    pub run_id: i64,
    /// 1-based ask number within the run.
    pub number: i64,
    /// Where the trial is in its lifecycle.
    pub state: TrialState,
    /// Context the trial was asked for.
    pub context: Vec<f64>,
    /// Latent point, for runs in a latent space.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latent: Option<Vec<f64>>,
    /// Parameters to execute (length D).
    pub weights: Vec<f64>,
    /// Decoded trajectory, when asked for.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Optimiser generation the trial was sampled in.
    pub generation: i64,
    /// Worker that asked.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub worker: Option<String>,
    /// End of the lease (RFC 3339 UTC).
    pub lease_expires_at: String,
    /// Reward, once completed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward: Option<f64>,
    /// Success flag of the tell.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub success: Option<bool>,
    /// Metadata of the tell.
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub metadata: Option<serde_json::Map<String, Value>>,
    /// True when the tell arrived after the lease had lapsed.
    pub late: bool,
    /// Reason given by `fail`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fail_reason: Option<String>,
    /// Ask time (RFC 3339 UTC).
    pub created_at: String,
    /// Tell or fail time (RFC 3339 UTC).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub completed_at: Option<String>,
}

/// The run's current best motion for a context.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Policy {
    /// The context asked about.
    pub context: Vec<f64>,
    /// Latent point, for runs in a latent space.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub latent: Option<Vec<f64>>,
    /// Parameters (length D).
    pub weights: Vec<f64>,
    /// Decoded trajectory (absent for `raw` tasks).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Reward the optimiser's model predicts, where it has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted_reward: Option<f64>,
    /// Standard deviation of that prediction.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predicted_std: Option<f64>,
    /// The completed trial the policy comes from, where it is one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub trial_id: Option<i64>,
    /// The reward that trial observed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub observed_reward: Option<f64>,
}

/// A page of a list: `next_after` is the id to pass as `?after=` for the next page.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct Page<T> {
    /// The items, in id order.
    pub items: Vec<T>,
    /// Cursor of the next page, or null on the last page.
    pub next_after: Option<i64>,
}

/// Pagination query (`?limit=` 1..=1000, default 100; `?after=` an id).
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PageQuery {
    /// Items per page (1..=1000, default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Return items with ids greater than this.
    #[param(minimum = 0)]
    pub after: Option<i64>,
}

/// Query of `GET /v1/tasks/{task_id}/demonstrations`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct DemonstrationQuery {
    /// Items per page (1..=1000, default 100; at most 20 with `include_images`).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Return items with ids greater than this.
    #[param(minimum = 0)]
    pub after: Option<i64>,
    /// Include each demonstration's image (default false: listings leave them out).
    pub include_images: Option<bool>,
}

/// Query of `GET /v1/runs/{run_id}/trials`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TrialListQuery {
    /// Items per page (1..=1000, default 100).
    #[param(minimum = 1, maximum = 1000)]
    pub limit: Option<i64>,
    /// Return items with ids greater than this.
    #[param(minimum = 0)]
    pub after: Option<i64>,
    /// Only trials in this state.
    #[param(value_type = Option<TrialState>)]
    pub state: Option<String>,
}

/// Query of `GET /v1/runs/{run_id}/trials/{trial_id}`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct TrialQuery {
    /// Also return the decoded trajectory.
    pub include_trajectory: Option<bool>,
}

/// Query of `GET /v1/runs/{run_id}/policy`.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct PolicyQuery {
    /// Comma-separated context values (`c1,c2,...`); omit when C = 0.
    pub context: Option<String>,
}

/// One offending field of a rejected request.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FieldError {
    /// Path of the field, e.g. `demonstrations[0].context[1]`.
    pub field: String,
    /// What is wrong with it.
    pub message: String,
}

/// RFC 9457 problem details, the body of every error response.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct ProblemDetails {
    /// Stable problem type (a URI reference).
    #[serde(rename = "type")]
    pub problem_type: String,
    /// Short summary of the problem type.
    pub title: String,
    /// HTTP status code.
    pub status: u16,
    /// Human explanation of this occurrence.
    pub detail: String,
    /// Offending fields, for validation errors.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub errors: Vec<FieldError>,
}

#[cfg(test)]
mod tests {
    use super::{ModelStatus, RunState, TrialState};
    use serde::Serialize;

    fn spelled_alike<T>(values: &[T])
    where
        T: Copy + PartialEq + std::fmt::Debug + Serialize + std::str::FromStr + std::fmt::Display,
        T::Err: std::fmt::Debug,
    {
        for &value in values {
            let json = serde_json::to_value(value).unwrap();
            assert_eq!(json, serde_json::Value::String(value.to_string()));
            assert_eq!(value.to_string().parse::<T>().unwrap(), value);
        }
    }

    #[test]
    fn states_have_one_spelling_in_json_text_and_parsing() {
        spelled_alike(TrialState::ALL);
        spelled_alike(RunState::ALL);
        spelled_alike(ModelStatus::ALL);
        assert_eq!(TrialState::Expired.as_str(), "expired");
        assert_eq!(RunState::Converged.as_str(), "converged");
        assert_eq!(ModelStatus::Fitting.as_str(), "fitting");
        assert_eq!(
            "done".parse::<TrialState>().unwrap_err().to_string(),
            "must be one of leased, completed, failed, expired"
        );
        let parsed: TrialState = serde_json::from_str(r#""leased""#).unwrap();
        assert_eq!(parsed, TrialState::Leased);
        assert!(serde_json::from_str::<TrialState>(r#""Leased""#).is_err());
    }
}
