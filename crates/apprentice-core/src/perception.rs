//! Perception coupled to a motion library (the motion-library thesis, §3.4.4):
//! an image goes through a frozen convolutional feature extractor, giving
//! features `E`; a head `o(E; W_NN)` predicts the library weights `W_X` of the
//! motion it shows, trained on ‖W_X − o(E; W_NN)‖².
//!
//! The thesis' extractor is an ImageNet-pretrained VGG without its three fully
//! connected layers. Pretrained weights cannot be downloaded here (and code
//! must not fetch weights), so the extractor is one of two substitutes with the
//! same architecture — two blocks of 3 × 3 convolution, leaky ReLU and 2 × 2 max
//! pooling (8 then 16 channels), flattened:
//! - `fixed`: the blocks at their seeded random initialization, never trained
//!   (random convolutional features);
//! - `trained`: the blocks trained here, with a linear read-out, on the
//!   training split's images and weights (Adam, batch `batch_size`,
//!   `feature_epochs`), then frozen.
//!
//! The head is `linear` (closed-form ridge on the standardized features,
//! `W_NN = (EᵀE + λI)⁻¹EᵀW_X` with an intercept, λ given or chosen from
//! [`RIDGE_GRID`] by validation MSE) or `mlp` (one hidden
//! leaky-ReLU layer, Adam, batch `batch_size`, `epochs`; the epoch with the
//! lowest validation MSE is kept). The data are split at random (seeded) into
//! training, validation and test sets, by default 90/5/5 as in the thesis.
//!
//! A prediction's `confidence` is the fraction of validation images whose
//! features lie at least as far from the training features' mean (mean squared
//! standardized feature) as the image's: 1 for a typical image, towards 0 for
//! one unlike every validation image. Its `variance` is the validation MSE of
//! each weight.

use faer::Mat;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::budget::{Cost, StepKind};
use crate::linalg::ridge_least_squares;
use crate::nn::{backward_chain, forward_chain, Activation, Adam, Conv2d, Dense, MaxPool2};
use crate::settings::SettingError;

/// Largest image side (pixels).
pub const MAX_IMAGE_SIDE: usize = 128;
/// Smallest image side (pixels): two 2 × 2 poolings need four.
pub const MIN_IMAGE_SIDE: usize = 4;
/// Channels of the convolution blocks.
const CHANNELS: [usize; 2] = [8, 16];
/// Kernel side of the convolutions.
const KERNEL: usize = 3;
/// The relative ridges a linear head without `ridge` chooses from by
/// validation MSE.
pub const RIDGE_GRID: [f64; 6] = [1e-3, 1e-2, 0.1, 1.0, 10.0, 100.0];

/// The shape of a task's images: `height × width × channels` values, row-major
/// with the channels innermost, each in [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ImageShape {
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// 1 (grayscale) or 3 (RGB).
    pub channels: usize,
}

impl ImageShape {
    /// Values of one image.
    pub fn len(&self) -> usize {
        self.height * self.width * self.channels
    }

    /// Whether the image has no values (never, for a checked shape).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The image's values in the convolutions' layout (channel-major planes).
    fn planes<'a>(&self, pixels: &'a [f64]) -> impl Iterator<Item = f64> + 'a {
        let (h, w, c) = (self.height, self.width, self.channels);
        (0..c * h * w).map(move |k| {
            let (ch, rest) = (k / (h * w), k % (h * w));
            pixels[rest * c + ch]
        })
    }
}

/// The feature extractor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Features {
    /// Random convolution blocks, never trained.
    Fixed,
    /// Convolution blocks trained on the task's images, then frozen.
    Trained,
}

/// The head from features to library weights.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum HeadKind {
    /// Closed-form ridge regression.
    Linear,
    /// One hidden layer, trained with Adam.
    Mlp,
}

/// Settings of a perception model (every field has a default).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PerceptionSettings {
    /// The feature extractor (default `trained`).
    #[serde(default = "default_features")]
    pub features: Features,
    /// The head (default `linear`).
    #[serde(default = "default_head")]
    pub head: HeadKind,
    /// Relative ridge λ of the linear head (λ = ridge · trace(EᵀE)/p); by
    /// default (`None`) the one of [`RIDGE_GRID`] with the lowest validation MSE.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ridge: Option<f64>,
    /// Epochs of the `mlp` head (the thesis: 100).
    #[serde(default = "default_epochs")]
    pub epochs: usize,
    /// Epochs of the `trained` extractor.
    #[serde(default = "default_feature_epochs")]
    pub feature_epochs: usize,
    /// Hidden units of the `mlp` head.
    #[serde(default = "default_hidden")]
    pub hidden: usize,
    /// Adam step size of the `trained` extractor and the `mlp` head.
    #[serde(default = "default_learning_rate")]
    pub learning_rate: f64,
    /// Images per Adam step (the thesis: 32).
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
    /// Fraction of the images held out for validation (the thesis: 0.05).
    #[serde(default = "default_fraction")]
    pub validation_fraction: f64,
    /// Fraction of the images held out for the test (the thesis: 0.05).
    #[serde(default = "default_fraction")]
    pub test_fraction: f64,
}

fn default_features() -> Features {
    Features::Trained
}
fn default_head() -> HeadKind {
    HeadKind::Linear
}
fn default_epochs() -> usize {
    100
}
fn default_feature_epochs() -> usize {
    30
}
fn default_hidden() -> usize {
    64
}
fn default_learning_rate() -> f64 {
    1e-3
}
fn default_batch_size() -> usize {
    32
}
fn default_fraction() -> f64 {
    0.05
}

impl Default for PerceptionSettings {
    fn default() -> Self {
        serde_json::from_str("{}").expect("every setting has a default")
    }
}

impl PerceptionSettings {
    /// Checks every setting, naming the first offending field.
    pub fn validate(&self) -> Result<(), SettingError> {
        if self.ridge.is_some_and(|r| !(r.is_finite() && r >= 0.0)) {
            return Err(SettingError::new("ridge", "must be a finite number ≥ 0"));
        }
        for (field, value, max) in [
            ("epochs", self.epochs, 10_000),
            ("feature_epochs", self.feature_epochs, 10_000),
            ("hidden", self.hidden, 4096),
            ("batch_size", self.batch_size, 4096),
        ] {
            if !(1..=max).contains(&value) {
                return Err(SettingError::new(
                    field,
                    format!("must be between 1 and {max}"),
                ));
            }
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err(SettingError::new(
                "learning_rate",
                "must be a positive number",
            ));
        }
        for (field, value) in [
            ("validation_fraction", self.validation_fraction),
            ("test_fraction", self.test_fraction),
        ] {
            if !(value.is_finite() && value > 0.0 && value < 0.5) {
                return Err(SettingError::new(field, "must be in (0, 0.5)"));
            }
        }
        Ok(())
    }

    /// The sizes of the split of `n` images: (training, validation, test), each
    /// held-out set at least one image.
    pub fn split_sizes(&self, n: usize) -> (usize, usize, usize) {
        let held = |f: f64| ((n as f64 * f).round() as usize).max(1);
        let (val, test) = (held(self.validation_fraction), held(self.test_fraction));
        (n.saturating_sub(val + test), val, test)
    }

    /// The cost of a fit on `n` images of `shape` to `k` weights: the
    /// extractor's forward passes (and, trained, `feature_epochs` passes with
    /// backward at 3× the forward), the head (ridge: per λ tried 2p²n + p³/3; mlp:
    /// `epochs`·n·6·(p·hidden + hidden·k)); memory: the features of every image
    /// and one batch's activations; stored: the extractor, the head, the
    /// feature statistics.
    pub fn cost(&self, n: usize, shape: ImageShape, k: usize) -> Cost {
        let arch = Architecture::new(shape);
        let p = arch.n_features() as f64;
        let (n, k) = (n as f64, k as f64);
        let conv_macs = arch.macs_per_sample() as f64;
        let extractor_passes = match self.features {
            Features::Fixed => 1.0,
            Features::Trained => 1.0 + 3.0 * self.feature_epochs as f64,
        };
        let readout = match self.features {
            Features::Fixed => 0.0,
            Features::Trained => 6.0 * p * k * n * self.feature_epochs as f64,
        };
        let hidden = self.hidden as f64;
        let head_flops = match self.head {
            HeadKind::Linear => {
                let solves = if self.ridge.is_some() {
                    1.0
                } else {
                    RIDGE_GRID.len() as f64
                };
                solves * (2.0 * p * p * n + p * p * p / 3.0 + 2.0 * p * n * k)
            }
            HeadKind::Mlp => 6.0 * self.epochs as f64 * n * (p * hidden + hidden * k),
        };
        let head_params = match self.head {
            HeadKind::Linear => p * k + k,
            HeadKind::Mlp => p * hidden + hidden + hidden * k + k,
        };
        let batch = self.batch_size as f64;
        let activations = batch * (arch.activation_values() as f64) * 3.0;
        let ridge_memory = match self.head {
            HeadKind::Linear => 2.0 * p * p,
            HeadKind::Mlp => 0.0,
        };
        Cost {
            subject: format!(
                "a perception fit on {n} images of {}×{}×{} to {k} weights",
                shape.height, shape.width, shape.channels
            ),
            field: match (self.head, self.features) {
                (HeadKind::Mlp, _) => "epochs",
                (HeadKind::Linear, Features::Trained) => "feature_epochs",
                (HeadKind::Linear, Features::Fixed) => "features",
            },
            working_numbers: n * (p + shape.len() as f64 + k) + activations + ridge_memory,
            stored_numbers: arch.n_params() as f64 + head_params + 2.0 * p + n,
            flops: 2.0 * conv_macs * n * extractor_passes + readout + head_flops,
            step: StepKind::Fit,
            way_out: "use fewer epochs, smaller images or fewer demonstrations",
        }
    }
}

/// Why a perception fit or prediction failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PerceptionError {
    /// Too few images for the split.
    #[error("{found} images are too few: the split needs at least {needed}")]
    TooFewImages {
        /// Images given.
        found: usize,
        /// Images needed.
        needed: usize,
    },
    /// An image or target of the wrong length, or a non-finite value.
    #[error("{0}")]
    BadData(String),
    /// The numerics failed.
    #[error("{0}")]
    Numerics(String),
    /// The caller stopped the fit.
    #[error("the fit was stopped")]
    Cancelled,
}

/// The convolution blocks for one image shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Architecture {
    shape: ImageShape,
    convs: [Conv2d; 2],
    pools: [MaxPool2; 2],
}

impl Architecture {
    fn new(shape: ImageShape) -> Architecture {
        let mut offset = 0;
        let (h, w) = (shape.height, shape.width);
        let c1 = Conv2d::new(shape.channels, CHANNELS[0], (h, w), KERNEL, &mut offset);
        let p1 = MaxPool2 {
            channels: CHANNELS[0],
            height: h,
            width: w,
        };
        let c2 = Conv2d::new(
            CHANNELS[0],
            CHANNELS[1],
            (h / 2, w / 2),
            KERNEL,
            &mut offset,
        );
        let p2 = MaxPool2 {
            channels: CHANNELS[1],
            height: h / 2,
            width: w / 2,
        };
        Architecture {
            shape,
            convs: [c1, c2],
            pools: [p1, p2],
        }
    }

    fn n_params(&self) -> usize {
        self.convs.iter().map(Conv2d::n_params).sum()
    }

    fn n_features(&self) -> usize {
        self.pools[1].n_out()
    }

    fn macs_per_sample(&self) -> usize {
        self.convs.iter().map(Conv2d::macs_per_sample).sum()
    }

    fn activation_values(&self) -> usize {
        self.convs[0].n_in()
            + 2 * self.convs[0].n_out()
            + self.pools[0].n_out()
            + 2 * self.convs[1].n_out()
            + self.pools[1].n_out()
    }

    /// The batch of images as columns in the convolutions' layout.
    fn batch(&self, images: &[&[f64]]) -> Mat<f64> {
        let n_in = self.convs[0].n_in();
        let mut x = Mat::zeros(n_in, images.len());
        for (j, image) in images.iter().enumerate() {
            for (dst, v) in x
                .col_as_slice_mut(j)
                .iter_mut()
                .zip(self.shape.planes(image))
            {
                *dst = v;
            }
        }
        x
    }

    /// Features of a batch, with what the backward pass needs.
    fn forward(&self, params: &[f64], x: Mat<f64>) -> ConvTrace {
        let (pre1, out1) = self.convs[0].forward(params, x.as_ref());
        let (pooled1, taken1) = self.pools[0].forward(out1.as_ref());
        let (pre2, out2) = self.convs[1].forward(params, pooled1.as_ref());
        let (features, taken2) = self.pools[1].forward(out2.as_ref());
        ConvTrace {
            x,
            pre: [pre1, pre2],
            pooled1,
            taken: [taken1, taken2],
            features,
        }
    }

    /// Adds the parameter gradients of the loss whose gradient by the features is `d`.
    fn backward(&self, params: &[f64], trace: &ConvTrace, d: Mat<f64>, grad: &mut [f64]) {
        let d2 = self.pools[1].backward(&trace.taken[1], d.as_ref());
        let dp1 = self.convs[1]
            .backward(
                params,
                trace.pooled1.as_ref(),
                trace.pre[1].as_ref(),
                d2,
                grad,
                true,
            )
            .expect("the input gradient was asked for");
        let d1 = self.pools[0].backward(&trace.taken[0], dp1.as_ref());
        self.convs[0].backward(
            params,
            trace.x.as_ref(),
            trace.pre[0].as_ref(),
            d1,
            grad,
            false,
        );
    }
}

/// One forward pass of the convolution blocks.
struct ConvTrace {
    x: Mat<f64>,
    pre: [Mat<f64>; 2],
    pooled1: Mat<f64>,
    taken: [Vec<usize>; 2],
    features: Mat<f64>,
}

/// Per-column mean and standard deviation (floored at 1e-8) of `n × p` rows.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Standardizer {
    mean: Vec<f64>,
    std: Vec<f64>,
}

impl Standardizer {
    fn fit(rows: &[Vec<f64>]) -> Standardizer {
        let p = rows[0].len();
        let n = rows.len() as f64;
        let mut mean = vec![0.0; p];
        for r in rows {
            mean.iter_mut().zip(r).for_each(|(m, v)| *m += v / n);
        }
        let mut var = vec![0.0; p];
        for r in rows {
            var.iter_mut()
                .zip(r.iter().zip(&mean))
                .for_each(|(s, (v, m))| *s += (v - m).powi(2) / n);
        }
        let std = var.into_iter().map(|v| v.sqrt().max(1e-8)).collect();
        Standardizer { mean, std }
    }

    fn apply(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| (v - m) / s)
            .collect()
    }

    fn invert(&self, row: &[f64]) -> Vec<f64> {
        row.iter()
            .zip(self.mean.iter().zip(&self.std))
            .map(|(v, (m, s))| v * s + m)
            .collect()
    }
}

/// The fitted head, on standardized features and standardized targets.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
enum Head {
    /// `ŷ = Wᵀ e` (p × k, column-major); the intercept is the targets' mean.
    Linear { p: usize, k: usize, w: Vec<f64> },
    /// Two dense layers: p → hidden (scaled leaky ReLU) → k.
    Mlp {
        p: usize,
        hidden: usize,
        k: usize,
        params: Vec<f64>,
    },
}

/// The `mlp` head's layers and their parameter count.
fn mlp_layers(p: usize, hidden: usize, k: usize) -> (Vec<Dense>, usize) {
    let mut offset = 0;
    let layers = vec![
        Dense::new(
            p,
            hidden,
            Activation::ScaledLeaky { init: 1.0 },
            &mut offset,
        ),
        Dense::new(hidden, k, Activation::Fixed(1.0), &mut offset),
    ];
    (layers, offset)
}

impl Head {
    fn predict(&self, e: &[f64]) -> Vec<f64> {
        match self {
            Head::Linear { p, k, w } => (0..*k)
                .map(|j| (0..*p).map(|i| w[j * p + i] * e[i]).sum())
                .collect(),
            Head::Mlp {
                p,
                hidden,
                k,
                params,
            } => {
                let (layers, _) = mlp_layers(*p, *hidden, *k);
                let x = Mat::from_fn(e.len(), 1, |i, _| e[i]);
                let trace = forward_chain(&layers, params, x);
                let out = trace.output();
                (0..out.nrows()).map(|i| out[(i, 0)]).collect()
            }
        }
    }
}

/// Which set an image fell in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Fitted on.
    Train,
    /// Chose the head's epoch; calibrates the confidence.
    Validation,
    /// Held out.
    Test,
}

/// Mean squared error of the weights on each set.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SetErrors {
    /// Training set.
    pub train: f64,
    /// Validation set.
    pub validation: f64,
    /// Test set.
    pub test: f64,
}

/// A fitted perception model: extractor, feature statistics, head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerceptionModel {
    settings: PerceptionSettings,
    arch: Architecture,
    conv_params: Vec<f64>,
    features: Standardizer,
    targets: Standardizer,
    head: Head,
    /// Validation novelties, ascending (the confidence's calibration).
    validation_novelty: Vec<f64>,
    /// Validation MSE of each weight.
    validation_variance: Vec<f64>,
}

/// What a fit reports besides the model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PerceptionReport {
    /// MSE of the predicted weights, mean over images and weights.
    pub mse: SetErrors,
    /// MSE of predicting the training set's mean weights for every image.
    pub mean_baseline_mse: SetErrors,
    /// The set of each image, in input order.
    pub splits: Vec<Split>,
    /// The prediction of each image, in input order.
    pub predictions: Vec<Vec<f64>>,
    /// The relative ridge the linear head used (given or chosen); `None` for `mlp`.
    pub ridge: Option<f64>,
}

/// One step of a fit, for progress.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerceptionStep {
    /// "features" (training the extractor), "extract", or "head".
    pub phase: &'static str,
    /// Epoch within the phase (0 for closed-form phases).
    pub epoch: usize,
    /// Epochs of the phase.
    pub epochs: usize,
    /// Training loss of the epoch (mean squared standardized error), if any.
    pub loss: Option<f64>,
}

/// A prediction for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Prediction {
    /// Predicted library weights.
    pub weights: Vec<f64>,
    /// Expected squared error of each weight (its validation MSE).
    pub variance: Vec<f64>,
    /// In [0, 1]: the fraction of validation images at least as novel.
    pub confidence: f64,
}

/// Checks an image's length and values.
pub fn check_image(shape: ImageShape, pixels: &[f64]) -> Result<(), String> {
    if pixels.len() != shape.len() {
        return Err(format!(
            "has {} values, expected height × width × channels = {}",
            pixels.len(),
            shape.len()
        ));
    }
    if let Some(i) = pixels
        .iter()
        .position(|v| !(v.is_finite() && (0.0..=1.0).contains(v)))
    {
        return Err(format!("value {i} is not a number in [0, 1]"));
    }
    Ok(())
}

/// Fits a perception model of `images` (each of `shape`) to `targets` (library
/// weights, all of one length), seeded; `progress` returns false to stop.
pub fn fit(
    settings: &PerceptionSettings,
    shape: ImageShape,
    images: &[Vec<f64>],
    targets: &[Vec<f64>],
    seed: u64,
    mut progress: impl FnMut(PerceptionStep) -> bool,
) -> Result<(PerceptionModel, PerceptionReport), PerceptionError> {
    let n = images.len();
    let (n_train, n_val, n_test) = settings.split_sizes(n);
    if n_train < 2 {
        return Err(PerceptionError::TooFewImages {
            found: n,
            needed: n_val + n_test + 2,
        });
    }
    if targets.len() != n || targets.is_empty() {
        return Err(PerceptionError::BadData(format!(
            "{} targets for {n} images",
            targets.len()
        )));
    }
    let k = targets[0].len();
    for (i, image) in images.iter().enumerate() {
        check_image(shape, image)
            .map_err(|e| PerceptionError::BadData(format!("image {i} {e}")))?;
    }
    if targets
        .iter()
        .any(|t| t.len() != k || t.iter().any(|v| !v.is_finite()))
    {
        return Err(PerceptionError::BadData(
            "targets of unequal length or with non-finite values".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rng);
    let mut splits = vec![Split::Train; n];
    for &i in &order[n_train..n_train + n_val] {
        splits[i] = Split::Validation;
    }
    for &i in &order[n_train + n_val..] {
        splits[i] = Split::Test;
    }
    let train: Vec<usize> = (0..n).filter(|&i| splits[i] == Split::Train).collect();
    let validation: Vec<usize> = (0..n).filter(|&i| splits[i] == Split::Validation).collect();
    let target_stats = Standardizer::fit(&pick(targets, &train));
    let z_targets: Vec<Vec<f64>> = targets.iter().map(|t| target_stats.apply(t)).collect();

    let arch = Architecture::new(shape);
    let mut conv_params = vec![0.0; arch.n_params()];
    arch.convs
        .iter()
        .for_each(|c| c.init(&mut conv_params, &mut rng));
    if settings.features == Features::Trained {
        train_extractor(
            settings,
            &arch,
            &mut conv_params,
            images,
            &z_targets,
            &train,
            &mut rng,
            &mut progress,
        )?;
    }
    if !progress(PerceptionStep {
        phase: "extract",
        epoch: 0,
        epochs: 0,
        loss: None,
    }) {
        return Err(PerceptionError::Cancelled);
    }
    let raw_features = extract(&arch, &conv_params, images, settings.batch_size);
    let feature_stats = Standardizer::fit(&pick(&raw_features, &train));
    let features: Vec<Vec<f64>> = raw_features
        .iter()
        .map(|f| feature_stats.apply(f))
        .collect();
    let (head, ridge) = match settings.head {
        HeadKind::Linear => {
            let (head, ridge) =
                fit_linear(settings.ridge, &features, &z_targets, &train, &validation)?;
            (head, Some(ridge))
        }
        HeadKind::Mlp => (
            fit_mlp(
                settings,
                &features,
                &z_targets,
                &train,
                &validation,
                &mut rng,
                &mut progress,
            )?,
            None,
        ),
    };
    let predictions: Vec<Vec<f64>> = features
        .iter()
        .map(|e| target_stats.invert(&head.predict(e)))
        .collect();
    let mse_of = |set: Split, guess: &dyn Fn(usize) -> Vec<f64>| {
        let members: Vec<usize> = (0..n).filter(|&i| splits[i] == set).collect();
        let total: f64 = members
            .iter()
            .map(|&i| squared_error(&guess(i), &targets[i]))
            .sum();
        total / (members.len() * k) as f64
    };
    let errors = |guess: &dyn Fn(usize) -> Vec<f64>| SetErrors {
        train: mse_of(Split::Train, guess),
        validation: mse_of(Split::Validation, guess),
        test: mse_of(Split::Test, guess),
    };
    let mse = errors(&|i| predictions[i].clone());
    let mean_baseline_mse = errors(&|_| target_stats.mean.clone());
    let mut validation_novelty: Vec<f64> =
        validation.iter().map(|&i| novelty(&features[i])).collect();
    validation_novelty.sort_by(f64::total_cmp);
    let validation_variance = (0..k)
        .map(|j| {
            validation
                .iter()
                .map(|&i| (predictions[i][j] - targets[i][j]).powi(2))
                .sum::<f64>()
                / validation.len() as f64
        })
        .collect();
    let model = PerceptionModel {
        settings: settings.clone(),
        arch,
        conv_params,
        features: feature_stats,
        targets: target_stats,
        head,
        validation_novelty,
        validation_variance,
    };
    Ok((
        model,
        PerceptionReport {
            mse,
            mean_baseline_mse,
            splits,
            predictions,
            ridge,
        },
    ))
}

impl PerceptionModel {
    /// The image shape the model takes.
    pub fn shape(&self) -> ImageShape {
        self.arch.shape
    }

    /// The settings it was fitted with.
    pub fn settings(&self) -> &PerceptionSettings {
        &self.settings
    }

    /// Predicts the library weights of one image (checked with [`check_image`]).
    pub fn predict(&self, pixels: &[f64]) -> Result<Prediction, PerceptionError> {
        check_image(self.shape(), pixels).map_err(PerceptionError::BadData)?;
        let raw = extract(&self.arch, &self.conv_params, &[pixels.to_vec()], 1);
        let e = self.features.apply(&raw[0]);
        let weights = self.targets.invert(&self.head.predict(&e));
        let score = novelty(&e);
        let at_least = self
            .validation_novelty
            .iter()
            .filter(|&&v| v >= score)
            .count();
        Ok(Prediction {
            weights,
            variance: self.validation_variance.clone(),
            confidence: at_least as f64 / self.validation_novelty.len().max(1) as f64,
        })
    }
}

/// Mean squared standardized feature: how far an image's features lie from
/// the training features' mean.
fn novelty(e: &[f64]) -> f64 {
    e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64
}

fn squared_error(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum()
}

fn pick(rows: &[Vec<f64>], indices: &[usize]) -> Vec<Vec<f64>> {
    indices.iter().map(|&i| rows[i].clone()).collect()
}

/// Features of every image, in batches.
fn extract(
    arch: &Architecture,
    params: &[f64],
    images: &[Vec<f64>],
    batch: usize,
) -> Vec<Vec<f64>> {
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(batch.max(1)) {
        let refs: Vec<&[f64]> = chunk.iter().map(Vec::as_slice).collect();
        let trace = arch.forward(params, arch.batch(&refs));
        for j in 0..chunk.len() {
            out.push(trace.features.col_as_slice(j).to_vec());
        }
    }
    out
}

/// Batches of `indices` in a fresh random order.
fn batches(indices: &[usize], size: usize, rng: &mut ChaCha8Rng) -> Vec<Vec<usize>> {
    let mut order = indices.to_vec();
    order.shuffle(rng);
    order.chunks(size).map(<[usize]>::to_vec).collect()
}

/// The batch's targets minus the predictions, as the gradient of the mean
/// squared error by the predictions (`2/(B·k)·(ŷ − y)`), and the loss.
fn mse_gradient(out: &Mat<f64>, targets: &[Vec<f64>], batch: &[usize]) -> (Mat<f64>, f64) {
    let k = out.nrows();
    let scale = 1.0 / (batch.len() * k) as f64;
    let mut loss = 0.0;
    let d = Mat::from_fn(k, batch.len(), |i, j| {
        let r = out[(i, j)] - targets[batch[j]][i];
        loss += r * r * scale;
        2.0 * r * scale
    });
    (d, loss)
}

/// Trains the convolution blocks with a linear read-out on the training set.
#[allow(clippy::too_many_arguments)]
fn train_extractor(
    settings: &PerceptionSettings,
    arch: &Architecture,
    conv_params: &mut [f64],
    images: &[Vec<f64>],
    z_targets: &[Vec<f64>],
    train: &[usize],
    rng: &mut ChaCha8Rng,
    progress: &mut impl FnMut(PerceptionStep) -> bool,
) -> Result<(), PerceptionError> {
    let k = z_targets[0].len();
    let n_conv = conv_params.len();
    let mut offset = n_conv;
    let readout = Dense::new(arch.n_features(), k, Activation::Fixed(1.0), &mut offset);
    let mut params = conv_params.to_vec();
    params.resize(offset, 0.0);
    readout.init(&mut params, rng);
    let mut adam = Adam::new(offset, settings.learning_rate, 0.9, 0.999);
    let layers = [readout];
    for epoch in 0..settings.feature_epochs {
        let mut epoch_loss = 0.0;
        let batches = batches(train, settings.batch_size, rng);
        for batch in &batches {
            let refs: Vec<&[f64]> = batch.iter().map(|&i| images[i].as_slice()).collect();
            let conv = arch.forward(&params, arch.batch(&refs));
            let head = forward_chain(&layers, &params, conv.features.clone());
            let (d, loss) = mse_gradient(head.output(), z_targets, batch);
            epoch_loss += loss / batches.len() as f64;
            let mut grad = vec![0.0; offset];
            let d_features = backward_chain(&layers, &params, &head, d, &mut grad, true)
                .expect("the input gradient was asked for");
            arch.backward(&params, &conv, d_features, &mut grad);
            adam.step(&mut params, &grad);
        }
        if !epoch_loss.is_finite() {
            return Err(PerceptionError::Numerics(format!(
                "the extractor's loss diverged at epoch {epoch}"
            )));
        }
        if !progress(PerceptionStep {
            phase: "features",
            epoch: epoch + 1,
            epochs: settings.feature_epochs,
            loss: Some(epoch_loss),
        }) {
            return Err(PerceptionError::Cancelled);
        }
    }
    conv_params.copy_from_slice(&params[..n_conv]);
    Ok(())
}

/// Ridge regression of the standardized targets on the standardized features
/// (both centred on the training set, so no intercept column is needed), with
/// `ridge`, or the one of [`RIDGE_GRID`] with the lowest validation MSE; the
/// head and the ridge it used.
fn fit_linear(
    ridge: Option<f64>,
    features: &[Vec<f64>],
    z_targets: &[Vec<f64>],
    train: &[usize],
    validation: &[usize],
) -> Result<(Head, f64), PerceptionError> {
    let p = features[0].len();
    let k = z_targets[0].len();
    let x = Mat::from_fn(train.len(), p, |i, j| features[train[i]][j]);
    let y = Mat::from_fn(train.len(), k, |i, j| z_targets[train[i]][j]);
    let candidates = match ridge {
        Some(r) => vec![r],
        None => RIDGE_GRID.to_vec(),
    };
    let mut best: Option<(f64, Head, f64)> = None;
    for lambda in candidates {
        let w = ridge_least_squares(x.as_ref(), y.as_ref(), lambda)
            .map_err(|e| PerceptionError::Numerics(format!("the ridge fit failed: {e}")))?;
        let head = Head::Linear {
            p,
            k,
            w: (0..k)
                .flat_map(|j| (0..p).map(move |i| (i, j)))
                .map(|(i, j)| w[(i, j)])
                .collect(),
        };
        let error: f64 = validation
            .iter()
            .map(|&i| squared_error(&head.predict(&features[i]), &z_targets[i]))
            .sum();
        if best.as_ref().is_none_or(|(e, _, _)| error < *e) {
            best = Some((error, head, lambda));
        }
    }
    let (_, head, lambda) = best.expect("at least one ridge");
    Ok((head, lambda))
}

/// The MLP head: Adam on the training set, the epoch with the lowest
/// validation MSE kept.
fn fit_mlp(
    settings: &PerceptionSettings,
    features: &[Vec<f64>],
    z_targets: &[Vec<f64>],
    train: &[usize],
    validation: &[usize],
    rng: &mut ChaCha8Rng,
    progress: &mut impl FnMut(PerceptionStep) -> bool,
) -> Result<Head, PerceptionError> {
    let p = features[0].len();
    let k = z_targets[0].len();
    let (layers, offset) = mlp_layers(p, settings.hidden, k);
    let mut params = vec![0.0; offset];
    layers.iter().for_each(|l| l.init(&mut params, rng));
    let mut adam = Adam::new(offset, settings.learning_rate, 0.9, 0.999);
    let columns =
        |indices: &[usize]| Mat::from_fn(p, indices.len(), |i, j| features[indices[j]][i]);
    let val_x = columns(validation);
    let mut best = (f64::INFINITY, params.clone());
    for epoch in 0..settings.epochs {
        let mut epoch_loss = 0.0;
        let batches = batches(train, settings.batch_size, rng);
        for batch in &batches {
            let trace = forward_chain(&layers, &params, columns(batch));
            let (d, loss) = mse_gradient(trace.output(), z_targets, batch);
            epoch_loss += loss / batches.len() as f64;
            let mut grad = vec![0.0; offset];
            backward_chain(&layers, &params, &trace, d, &mut grad, false);
            adam.step(&mut params, &grad);
        }
        let val_trace = forward_chain(&layers, &params, val_x.clone());
        let (_, val_loss) = mse_gradient(val_trace.output(), z_targets, validation);
        if !epoch_loss.is_finite() {
            return Err(PerceptionError::Numerics(format!(
                "the head's loss diverged at epoch {epoch}"
            )));
        }
        if val_loss < best.0 {
            best = (val_loss, params.clone());
        }
        if !progress(PerceptionStep {
            phase: "head",
            epoch: epoch + 1,
            epochs: settings.epochs,
            loss: Some(epoch_loss),
        }) {
            return Err(PerceptionError::Cancelled);
        }
    }
    Ok(Head::Mlp {
        p,
        hidden: settings.hidden,
        k,
        params: best.1,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    /// Images of a bright square whose position is the target: the weights are
    /// a linear function of what the image shows.
    fn squares(n: usize, seed: u64) -> (ImageShape, Vec<Vec<f64>>, Vec<Vec<f64>>) {
        let shape = ImageShape {
            height: 12,
            width: 12,
            channels: 1,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut images = Vec::new();
        let mut targets = Vec::new();
        for _ in 0..n {
            let (r, c) = (rng.random_range(0..9usize), rng.random_range(0..9usize));
            let mut img = vec![0.0; shape.len()];
            for y in r..r + 3 {
                for x in c..c + 3 {
                    img[y * 12 + x] = 1.0;
                }
            }
            images.push(img);
            targets.push(vec![r as f64 / 8.0, c as f64 / 8.0 - 0.5]);
        }
        (shape, images, targets)
    }

    fn settings(features: Features, head: HeadKind) -> PerceptionSettings {
        PerceptionSettings {
            features,
            head,
            epochs: 40,
            feature_epochs: 15,
            validation_fraction: 0.1,
            test_fraction: 0.1,
            ..PerceptionSettings::default()
        }
    }

    #[test]
    fn every_extractor_and_head_beats_the_mean_on_held_out_images() {
        let (shape, images, targets) = squares(200, 1);
        for features in [Features::Fixed, Features::Trained] {
            for head in [HeadKind::Linear, HeadKind::Mlp] {
                let (model, report) = fit(
                    &settings(features, head),
                    shape,
                    &images,
                    &targets,
                    7,
                    |_| true,
                )
                .unwrap();
                assert!(
                    report.mse.test < 0.5 * report.mean_baseline_mse.test,
                    "{features:?}/{head:?}: {:?} vs mean {:?}",
                    report.mse,
                    report.mean_baseline_mse
                );
                let test = report
                    .splits
                    .iter()
                    .position(|s| *s == Split::Test)
                    .unwrap();
                let p = model.predict(&images[test]).unwrap();
                assert_eq!(p.weights, report.predictions[test]);
                assert!((0.0..=1.0).contains(&p.confidence));
            }
        }
    }

    #[test]
    fn the_split_and_the_fit_follow_the_seed() {
        let (shape, images, targets) = squares(60, 2);
        let s = settings(Features::Trained, HeadKind::Mlp);
        let a = fit(&s, shape, &images, &targets, 3, |_| true).unwrap();
        let b = fit(&s, shape, &images, &targets, 3, |_| true).unwrap();
        assert_eq!(a, b);
        let c = fit(&s, shape, &images, &targets, 4, |_| true).unwrap();
        assert_ne!(a.1.splits, c.1.splits);
        let counts = |split| a.1.splits.iter().filter(|s| **s == split).count();
        assert_eq!(
            (
                counts(Split::Train),
                counts(Split::Validation),
                counts(Split::Test)
            ),
            (48, 6, 6)
        );
    }

    #[test]
    fn an_unlike_image_has_less_confidence_than_a_training_image() {
        let (shape, images, targets) = squares(150, 3);
        let (model, report) = fit(
            &settings(Features::Fixed, HeadKind::Linear),
            shape,
            &images,
            &targets,
            1,
            |_| true,
        )
        .unwrap();
        let train = report
            .splits
            .iter()
            .position(|s| *s == Split::Train)
            .unwrap();
        let typical = model.predict(&images[train]).unwrap().confidence;
        // A white image: every pixel lit, unlike any square.
        let odd = model.predict(&vec![1.0; shape.len()]).unwrap().confidence;
        assert!(odd < typical, "white {odd} vs training image {typical}");
        assert_eq!(odd, 0.0);
    }

    #[test]
    fn a_stopped_fit_and_bad_data_are_errors() {
        let (shape, images, targets) = squares(40, 4);
        let s = settings(Features::Trained, HeadKind::Linear);
        assert_eq!(
            fit(&s, shape, &images, &targets, 0, |_| false).unwrap_err(),
            PerceptionError::Cancelled
        );
        let mut bad = images.clone();
        bad[3][5] = f64::NAN;
        assert!(matches!(
            fit(&s, shape, &bad, &targets, 0, |_| true),
            Err(PerceptionError::BadData(m)) if m.starts_with("image 3")
        ));
        assert!(matches!(
            fit(&s, shape, &images[..3], &targets[..3], 0, |_| true),
            Err(PerceptionError::TooFewImages { .. })
        ));
        assert!(check_image(shape, &[0.5; 10]).is_err());
    }

    #[test]
    fn settings_name_their_bad_field() {
        let bad = |json: &str| {
            let s: PerceptionSettings = serde_json::from_str(json).unwrap();
            s.validate().unwrap_err().field
        };
        assert_eq!(bad(r#"{"ridge": -1}"#), "ridge");
        assert_eq!(bad(r#"{"epochs": 0}"#), "epochs");
        assert_eq!(bad(r#"{"test_fraction": 0.6}"#), "test_fraction");
        assert_eq!(PerceptionSettings::default().split_sizes(100), (90, 5, 5));
    }

    #[test]
    fn rgb_planes_are_channel_major() {
        let shape = ImageShape {
            height: 1,
            width: 2,
            channels: 3,
        };
        let pixels = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6];
        let planes: Vec<f64> = shape.planes(&pixels).collect();
        assert_eq!(planes, [0.1, 0.4, 0.2, 0.5, 0.3, 0.6]);
    }
}
