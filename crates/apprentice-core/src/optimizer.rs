//! One enum over all optimisers: settings, serializable state, ask, update.
//!
//! An ask is a pure function of (state, run seed, trial number, context): the
//! random numbers of trial `n` come from `ChaCha8Rng` seeded with the run's seed
//! on stream `n`, so concurrent asks need no shared mutable RNG and a restarted
//! server reproduces the same sequence. Optimisers that learn from tells declare
//! an [`UpdateRule`]; the service runs [`OptimizerState::update`] in the
//! transaction of the tell that completes a generation and snapshots the state.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::bo_ucb::{BoUcbSettings, BoUcbState};
use crate::es::ccmaes::{CcmaesSettings, CcmaesState};
use crate::es::cmore::{MoreSettings, MoreState};
use crate::es::creps::{CovarianceUpdate, RepsSettings, RepsState};
use crate::es::features::{FeatureMap, FeatureSpec};
use crate::es::policy::LinearGaussianPolicy;
use crate::es::{Sample, SamplePool, Telemetry};
use crate::linalg::LinalgError;
use crate::settings::from_value_strict;
pub use crate::settings::SettingError;

/// Version of the serialized [`OptimizerState`] format, stored with every snapshot.
pub const STATE_FORMAT_VERSION: i64 = 1;

/// Relative widening of the demonstrations' bounding box for `random` (10 % in all:
/// 5 % of the width on each side).
pub const DEMONSTRATION_BOX_WIDENING: f64 = 0.10;

/// Floor of the start variances fitted to demonstrations, relative to the mean
/// per-parameter variance of the demonstrations (absolute 1e-12 when they agree).
pub const DEMONSTRATION_VARIANCE_FLOOR: f64 = 1e-3;

/// Start standard deviation of ES runs without bounds, demonstrations or `sigma`.
pub const DEFAULT_SIGMA: f64 = 1.0;

/// Start standard deviation of ES runs on bounded tasks, as a fraction of each
/// parameter's range (the box is then ±2σ around its centre).
pub const BOUNDS_SIGMA_FRACTION: f64 = 0.25;

/// Names of the optimisers this version serves.
pub const OPTIMIZER_KINDS: [&str; 7] = [
    "random",
    "bo-ucb",
    "creps",
    "creps-cma",
    "cecer",
    "ccmaes",
    "cmore",
];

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

/// Settings of `random`: none besides the run's seed; unknown keys are refused.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomSettings {}

/// Settings of a run's optimiser, parsed from the run's `optimizer` object.
#[derive(Debug, Clone, PartialEq)]
pub enum OptimizerSettings {
    /// Uniform sampling inside the search box.
    Random,
    /// C-REPS and its covariance variants CREPS-CMA and CECER.
    Reps {
        /// Which covariance update.
        variant: CovarianceUpdate,
        /// Algorithm settings.
        settings: RepsSettings,
        /// Explicit start distribution.
        start: StartSettings,
    },
    /// Contextual CMA-ES.
    Ccmaes {
        /// Algorithm settings.
        settings: CcmaesSettings,
        /// Explicit start distribution.
        start: StartSettings,
    },
    /// Contextual MORE.
    Cmore {
        /// Algorithm settings.
        settings: MoreSettings,
        /// Explicit start distribution.
        start: StartSettings,
    },
    /// Bayesian optimisation with UCB on a GP surrogate.
    BoUcb(BoUcbSettings),
}

impl OptimizerSettings {
    /// Parses an `optimizer` object: `kind` plus that optimiser's settings, every
    /// unknown key and out-of-range value refused with its field named.
    pub fn parse(value: &Value) -> Result<OptimizerSettings, SettingError> {
        let Value::Object(object) = value else {
            return Err(SettingError::new("", "must be an object with a kind"));
        };
        let mut object = object.clone();
        let kind = match object.remove("kind") {
            Some(Value::String(kind)) => kind,
            Some(_) => return Err(SettingError::new("kind", "must be a string")),
            None => return Err(SettingError::new("kind", "is required")),
        };
        let mut start = || -> Result<StartSettings, SettingError> {
            let mut fields = Map::new();
            for key in ["mean", "sigma"] {
                if let Some(v) = object.remove(key) {
                    fields.insert(key.to_owned(), v);
                }
            }
            from_value_strict(Value::Object(fields))
        };
        let settings = match kind.as_str() {
            "random" => {
                from_value_strict::<RandomSettings>(Value::Object(object))?;
                OptimizerSettings::Random
            }
            "bo-ucb" => OptimizerSettings::BoUcb(BoUcbSettings::parse(object)?),
            "creps" | "creps-cma" | "cecer" => {
                let start = start()?;
                let settings: RepsSettings = from_value_strict(Value::Object(object))?;
                settings.validate()?;
                let variant = match kind.as_str() {
                    "creps" => CovarianceUpdate::Creps,
                    "creps-cma" => CovarianceUpdate::CrepsCma,
                    _ => CovarianceUpdate::Cecer,
                };
                OptimizerSettings::Reps {
                    variant,
                    settings,
                    start,
                }
            }
            "ccmaes" => {
                let start = start()?;
                let settings: CcmaesSettings = from_value_strict(Value::Object(object))?;
                settings.validate()?;
                OptimizerSettings::Ccmaes { settings, start }
            }
            "cmore" => {
                let start = start()?;
                let settings: MoreSettings = from_value_strict(Value::Object(object))?;
                settings.validate()?;
                OptimizerSettings::Cmore { settings, start }
            }
            other => {
                return Err(SettingError::new(
                    "kind",
                    format!(
                        "unknown optimizer {other:?}; this version serves {}",
                        OPTIMIZER_KINDS.join(", ")
                    ),
                ))
            }
        };
        Ok(settings)
    }

    /// The `kind` string of these settings.
    pub fn kind(&self) -> &'static str {
        match self {
            OptimizerSettings::Random => "random",
            OptimizerSettings::Reps { variant, .. } => match variant {
                CovarianceUpdate::Creps => "creps",
                CovarianceUpdate::CrepsCma => "creps-cma",
                CovarianceUpdate::Cecer => "cecer",
            },
            OptimizerSettings::Ccmaes { .. } => "ccmaes",
            OptimizerSettings::Cmore { .. } => "cmore",
            OptimizerSettings::BoUcb(_) => "bo-ucb",
        }
    }

    /// These settings with the defaults that depend on the task (C-CMA-ES's
    /// population) taken from the run's initial `state`.
    pub fn resolved_by(self, state: &OptimizerState) -> OptimizerSettings {
        match (self, state) {
            (OptimizerSettings::Ccmaes { start, .. }, OptimizerState::Ccmaes { settings, .. }) => {
                OptimizerSettings::Ccmaes {
                    settings: settings.clone(),
                    start,
                }
            }
            (settings, _) => settings,
        }
    }

    /// The settings with every default resolved, as the run summary reports them.
    pub fn to_json(&self) -> Value {
        let (settings, start) = match self {
            OptimizerSettings::Random => (Value::Object(Map::new()), None),
            OptimizerSettings::Reps {
                settings, start, ..
            } => (to_value(settings), Some(start)),
            OptimizerSettings::Ccmaes { settings, start } => (to_value(settings), Some(start)),
            OptimizerSettings::Cmore { settings, start } => (to_value(settings), Some(start)),
            OptimizerSettings::BoUcb(settings) => (to_value(settings), None),
        };
        let mut object = Map::new();
        object.insert("kind".into(), Value::String(self.kind().into()));
        if let Value::Object(fields) = settings {
            object.extend(fields);
        }
        if let Some(Value::Object(fields)) = start.map(to_value) {
            object.extend(fields);
        }
        Value::Object(object)
    }
}

fn to_value<T: Serialize>(value: &T) -> Value {
    serde_json::to_value(value).expect("settings serialize to JSON")
}

/// Where a run's start distribution comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StartFrom {
    /// The task's demonstrations.
    Demonstrations,
    /// The task's parameter bounds.
    Bounds,
}

/// An axis-aligned box in parameter space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SearchBox {
    /// Lower corner.
    pub lower: Vec<f64>,
    /// Upper corner.
    pub upper: Vec<f64>,
}

impl SearchBox {
    /// The bounding box of `points`, widened by `widening` of its width in all
    /// (half on each side). A flat dimension gets a half-width of
    /// `widening / 2 · max(|value|, 1)` so the box never degenerates.
    pub fn around_points(points: &[Vec<f64>], widening: f64) -> Option<SearchBox> {
        let first = points.first()?;
        let mut lower = first.clone();
        let mut upper = first.clone();
        for point in &points[1..] {
            for (i, &v) in point.iter().enumerate() {
                lower[i] = lower[i].min(v);
                upper[i] = upper[i].max(v);
            }
        }
        for (lo, hi) in lower.iter_mut().zip(upper.iter_mut()) {
            let width = *hi - *lo;
            let half_extra = if width > 0.0 {
                widening / 2.0 * width
            } else {
                widening / 2.0 * lo.abs().max(1.0)
            };
            *lo -= half_extra;
            *hi += half_extra;
        }
        Some(SearchBox { lower, upper })
    }

    /// The centre of the box.
    pub fn centre(&self) -> Vec<f64> {
        self.lower
            .iter()
            .zip(&self.upper)
            .map(|(l, u)| (l + u) / 2.0)
            .collect()
    }
}

/// What a run may start from.
#[derive(Debug, Clone, Copy)]
pub struct StartData<'a> {
    /// Parameter dimension D.
    pub parameter_dim: usize,
    /// Context dimension C.
    pub context_dim: usize,
    /// The task's parameter bounds, if any.
    pub bounds: Option<&'a SearchBox>,
    /// The task's context bounds (empty boxes for C = 0).
    pub context_box: &'a SearchBox,
    /// The task's demonstrations as (context, weights).
    pub demonstrations: &'a [(Vec<f64>, Vec<f64>)],
    /// The requested start, if any (otherwise: explicit mean, demonstrations, bounds, zero).
    pub start_from: Option<StartFrom>,
    /// The run's seed (random features are drawn from it).
    pub seed: u64,
}

impl StartData<'_> {
    /// The box of optimisers that search one (`random`, `bo-ucb`): the task's
    /// bounds, else the demonstrations' bounding box widened by
    /// [`DEMONSTRATION_BOX_WIDENING`] (a requested `init` picks one).
    fn search_box(&self) -> Result<SearchBox, SettingError> {
        let weights: Vec<Vec<f64>> = self.demonstrations.iter().map(|(_, w)| w.clone()).collect();
        let from_demonstrations = || SearchBox::around_points(&weights, DEMONSTRATION_BOX_WIDENING);
        let search_box = match self.start_from {
                    Some(StartFrom::Bounds) => self
                        .bounds
                        .cloned()
                        .ok_or_else(|| SettingError::new("init", "the task has no parameter bounds"))?,
                    Some(StartFrom::Demonstrations) => from_demonstrations()
                        .ok_or_else(|| SettingError::new("init", "the task has no demonstrations"))?,
                    None => self.bounds.cloned().or_else(from_demonstrations).ok_or_else(|| {
                        SettingError::new(
                            "",
                            "this optimiser searches a box: it needs parameter bounds on the task or at least one demonstration",
                        )
                    })?,
                };
        Ok(search_box)
    }
}

/// State of `random`: the box it samples from, fixed at run creation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomState {
    /// The sampling box.
    pub search_box: SearchBox,
}

/// Serializable state of a run's optimiser (stored as JSON with [`STATE_FORMAT_VERSION`]);
/// learning optimisers carry their settings so an update needs nothing else.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum OptimizerState {
    /// State of `random`.
    Random(RandomState),
    /// State of `creps`, `creps-cma` and `cecer`.
    Reps {
        /// Settings of the run.
        settings: RepsSettings,
        /// Algorithm state.
        state: RepsState,
    },
    /// State of `ccmaes`.
    Ccmaes {
        /// Settings of the run.
        settings: CcmaesSettings,
        /// Algorithm state.
        state: CcmaesState,
    },
    /// State of `cmore`.
    Cmore {
        /// Settings of the run.
        settings: MoreSettings,
        /// Algorithm state.
        state: MoreState,
    },
    /// State of `bo-ucb` (its settings inside).
    BoUcb(BoUcbState),
}

/// Why an ask could not sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AskError {
    /// The search distribution could not be factored.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The optimiser proposes from its observations, through [`BoUcbState::suggest`].
    #[error("{0} asks from its observations, not by sampling")]
    ModelBased(&'static str),
}

/// What an ask proposes.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    /// Parameters to execute.
    pub weights: Vec<f64>,
    /// Generation of the optimiser the proposal was sampled in.
    pub generation: i64,
}

/// When a learning optimiser updates: after `samples_needed` tells of its
/// current generation, from the samples of `pool`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UpdateRule {
    /// Tells of the current generation that trigger an update.
    pub samples_needed: usize,
    /// Which told samples the update reads.
    pub pool: SamplePool,
}

/// The start policy of an ES run, in the order: explicit mean, demonstrations,
/// bounds, zero (a requested `init` overrides the order).
fn start_policy(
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
        return Ok(LinearGaussianPolicy::isotropic(features, mean, &sigma));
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
    Ok(LinearGaussianPolicy::isotropic(
        features,
        &mean,
        &sigma.unwrap_or(default_sigma),
    ))
}

impl OptimizerState {
    /// The initial state of a run with these settings.
    pub fn start(
        settings: &OptimizerSettings,
        data: &StartData<'_>,
    ) -> Result<OptimizerState, SettingError> {
        match settings {
            OptimizerSettings::Random => {
                let search_box = data.search_box()?;
                Ok(OptimizerState::Random(RandomState { search_box }))
            }
            OptimizerSettings::BoUcb(settings) => {
                let search_box = data.search_box()?;
                Ok(OptimizerState::BoUcb(BoUcbState::new(
                    settings.clone(),
                    search_box,
                    data.context_box.clone(),
                )))
            }
            OptimizerSettings::Reps {
                variant,
                settings,
                start,
            } => {
                let policy = start_policy(&settings.policy_features, start, data)?;
                let state =
                    RepsState::new(*variant, settings, policy, data.context_dim, data.seed)?;
                Ok(OptimizerState::Reps {
                    settings: settings.clone(),
                    state,
                })
            }
            OptimizerSettings::Ccmaes { settings, start } => {
                let policy = start_policy(&settings.policy_features, start, data)?;
                let sigma0 = match &start.sigma {
                    Some(Sigma::Scalar(s)) => *s,
                    _ => {
                        let cov = policy.covariance_mat();
                        ((0..policy.dim).map(|i| cov[(i, i)]).sum::<f64>() / policy.dim as f64)
                            .sqrt()
                    }
                };
                // The population depends on the dimensions: resolve it, so the run
                // reports the λ it uses.
                let mut settings = settings.clone();
                settings.population = Some(settings.lambda(policy.dim, data.context_dim));
                let state =
                    CcmaesState::new(&settings, policy, sigma0, data.context_dim, data.seed)?;
                Ok(OptimizerState::Ccmaes { settings, state })
            }
            OptimizerSettings::Cmore { settings, start } => {
                let policy = start_policy(&settings.policy_features, start, data)?;
                let state = MoreState::new(settings, policy, data.context_dim)?;
                Ok(OptimizerState::Cmore {
                    settings: settings.clone(),
                    state,
                })
            }
        }
    }

    /// The proposal for trial `number` (1-based) of a run seeded with `seed`.
    pub fn ask(&self, seed: u64, number: u64, context: &[f64]) -> Result<Proposal, AskError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(number);
        let weights = match self {
            OptimizerState::Random(state) => state
                .search_box
                .lower
                .iter()
                .zip(&state.search_box.upper)
                .map(|(&lo, &hi)| lo + (hi - lo) * rng.random::<f64>())
                .collect(),
            OptimizerState::Reps { state, .. } => state.sample(context, &mut rng)?,
            OptimizerState::Ccmaes { state, .. } => state.sample(context, &mut rng),
            OptimizerState::Cmore { state, .. } => state.sample(context, &mut rng)?,
            OptimizerState::BoUcb(_) => return Err(AskError::ModelBased("bo-ucb")),
        };
        Ok(Proposal {
            weights,
            generation: self.generation(),
        })
    }

    /// The optimiser's current generation.
    pub fn generation(&self) -> i64 {
        match self {
            OptimizerState::Random(_) => 0,
            OptimizerState::Reps { state, .. } => state.generation,
            OptimizerState::Ccmaes { state, .. } => state.generation,
            OptimizerState::Cmore { state, .. } => state.generation,
            OptimizerState::BoUcb(state) => state.generation,
        }
    }

    /// When this optimiser updates; `None` for optimisers that do not learn from
    /// generations of tells (`random`; `bo-ucb` refits on its own schedule).
    pub fn update_rule(&self) -> Option<UpdateRule> {
        match self {
            OptimizerState::Random(_) | OptimizerState::BoUcb(_) => None,
            OptimizerState::Reps { settings, .. } => Some(UpdateRule {
                samples_needed: RepsState::samples_needed(settings),
                pool: RepsState::pool(settings),
            }),
            OptimizerState::Ccmaes { settings, state } => Some(UpdateRule {
                samples_needed: state.samples_needed(settings),
                pool: CcmaesState::pool(settings),
            }),
            OptimizerState::Cmore { settings, .. } => Some(UpdateRule {
                samples_needed: MoreState::samples_needed(settings),
                pool: MoreState::pool(settings),
            }),
        }
    }

    /// Runs one update from told samples and returns its telemetry.
    pub fn update(&mut self, samples: &[Sample]) -> Option<Telemetry> {
        match self {
            OptimizerState::Random(_) | OptimizerState::BoUcb(_) => None,
            OptimizerState::Reps { settings, state } => Some(state.update(settings, samples)),
            OptimizerState::Ccmaes { settings, state } => Some(state.update(settings, samples)),
            OptimizerState::Cmore { settings, state } => Some(state.update(settings, samples)),
        }
    }

    /// Telemetry of the last update, if any.
    pub fn telemetry(&self) -> Option<&Telemetry> {
        match self {
            OptimizerState::Random(_) | OptimizerState::BoUcb(_) => None,
            OptimizerState::Reps { state, .. } => state.last.as_ref(),
            OptimizerState::Ccmaes { state, .. } => state.last(),
            OptimizerState::Cmore { state, .. } => state.last.as_ref(),
        }
    }

    /// The greedy motion (the search distribution's mean) at a context; `None`
    /// for optimisers without a distribution.
    pub fn greedy(&self, context: &[f64]) -> Option<Vec<f64>> {
        match self {
            OptimizerState::Random(_) | OptimizerState::BoUcb(_) => None,
            OptimizerState::Reps { state, .. } => Some(state.mean(context)),
            OptimizerState::Ccmaes { state, .. } => Some(state.mean(context)),
            OptimizerState::Cmore { state, .. } => Some(state.mean(context)),
        }
    }
}

/// Index of the best-rewarded point among those whose context is nearest to
/// `context`; distances are per dimension scaled by `scale` (the context ranges).
/// Points are `(context, reward)`; ties within 1e-12 count as equally near.
pub fn best_at_nearest_context(
    points: &[(&[f64], f64)],
    context: &[f64],
    scale: &[f64],
) -> Option<usize> {
    let distance = |c: &[f64]| -> f64 {
        c.iter()
            .zip(context)
            .zip(scale)
            .map(|((a, b), s)| ((a - b) / s).powi(2))
            .sum::<f64>()
    };
    let nearest = points
        .iter()
        .map(|(c, _)| distance(c))
        .fold(f64::INFINITY, f64::min);
    points
        .iter()
        .enumerate()
        .filter(|(_, (c, _))| distance(c) <= nearest + 1e-12)
        .max_by(|(_, (_, a)), (_, (_, b))| a.total_cmp(b))
        .map(|(i, _)| i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    static NO_CONTEXT: SearchBox = SearchBox {
        lower: Vec::new(),
        upper: Vec::new(),
    };

    fn unit_box(d: usize) -> SearchBox {
        SearchBox {
            lower: vec![-1.0; d],
            upper: vec![2.0; d],
        }
    }

    fn data<'a>(
        bounds: Option<&'a SearchBox>,
        demonstrations: &'a [(Vec<f64>, Vec<f64>)],
        start_from: Option<StartFrom>,
    ) -> StartData<'a> {
        StartData {
            parameter_dim: bounds.map_or_else(
                || demonstrations.first().map_or(2, |d| d.1.len()),
                |b| b.lower.len(),
            ),
            context_dim: demonstrations.first().map_or(0, |d| d.0.len()),
            bounds,
            context_box: &NO_CONTEXT,
            demonstrations,
            start_from,
            seed: 1,
        }
    }

    fn weights(state: &OptimizerState, seed: u64, number: u64) -> Vec<f64> {
        state.ask(seed, number, &[]).unwrap().weights
    }

    #[test]
    fn random_is_deterministic_per_seed_and_number_and_stays_in_the_box() {
        let bounds = unit_box(4);
        let state =
            OptimizerState::start(&OptimizerSettings::Random, &data(Some(&bounds), &[], None))
                .unwrap();
        let a = weights(&state, 7, 1);
        assert_eq!(a, weights(&state, 7, 1));
        assert_ne!(a, weights(&state, 7, 2));
        assert_ne!(a, weights(&state, 8, 1));
        for n in 1..200 {
            for w in weights(&state, 3, n) {
                assert!((-1.0..2.0).contains(&w));
            }
        }
        assert!(state.update_rule().is_none() && state.greedy(&[]).is_none());
    }

    #[test]
    fn random_samples_cover_the_box_uniformly() {
        let state = OptimizerState::Random(RandomState {
            search_box: unit_box(1),
        });
        let n = 20_000;
        let mean = (1..=n).map(|i| weights(&state, 11, i)[0]).sum::<f64>() / n as f64;
        // Uniform on [-1, 2]: mean 0.5, sd of the mean sqrt(0.75/n) ≈ 0.006.
        assert!((mean - 0.5).abs() < 0.03, "mean {mean}");
    }

    #[test]
    fn demonstration_box_is_widened_by_ten_percent() {
        let demos = vec![(vec![], vec![0.0, 5.0]), (vec![], vec![10.0, 5.0])];
        let points: Vec<Vec<f64>> = demos.iter().map(|d| d.1.clone()).collect();
        let b = SearchBox::around_points(&points, DEMONSTRATION_BOX_WIDENING).unwrap();
        assert_eq!(b.lower, vec![-0.5, 5.0 - 0.25]);
        assert_eq!(b.upper, vec![10.5, 5.0 + 0.25]);
        let state =
            OptimizerState::start(&OptimizerSettings::Random, &data(None, &demos, None)).unwrap();
        assert_eq!(state, OptimizerState::Random(RandomState { search_box: b }));
    }

    #[test]
    fn random_without_bounds_or_demonstrations_names_the_field() {
        let err =
            OptimizerState::start(&OptimizerSettings::Random, &data(None, &[], None)).unwrap_err();
        assert_eq!(err.field, "");
        let err = OptimizerState::start(
            &OptimizerSettings::Random,
            &data(None, &[], Some(StartFrom::Bounds)),
        )
        .unwrap_err();
        assert_eq!(err.field, "init");
    }

    #[test]
    fn settings_reject_unknown_kinds_and_keys() {
        let ok = OptimizerSettings::parse(&json!({"kind": "random"})).unwrap();
        assert_eq!(ok.kind(), "random");
        assert_eq!(ok.to_json(), json!({"kind": "random"}));
        let err = OptimizerSettings::parse(&json!({"kind": "random", "x": 1})).unwrap_err();
        assert_eq!(err.field, "x");
        let err = OptimizerSettings::parse(&json!({"kind": "nope"})).unwrap_err();
        assert_eq!(err.field, "kind");
        let err = OptimizerSettings::parse(&json!({"epsilon": 1})).unwrap_err();
        assert_eq!(err.field, "kind");
        let err =
            OptimizerSettings::parse(&json!({"kind": "ccmaes", "sigma": "wide"})).unwrap_err();
        assert_eq!(err.field, "sigma");
    }

    #[test]
    fn es_settings_round_trip_through_their_json_form() {
        for kind in ["creps", "creps-cma", "cecer", "ccmaes", "cmore"] {
            let parsed =
                OptimizerSettings::parse(&json!({"kind": kind, "mean": [0.0, 1.0], "sigma": 0.5}))
                    .unwrap();
            assert_eq!(parsed.kind(), kind);
            let resolved = parsed.to_json();
            assert_eq!(resolved["mean"], json!([0.0, 1.0]));
            assert_eq!(
                OptimizerSettings::parse(&resolved).unwrap(),
                parsed,
                "{kind}"
            );
        }
    }

    #[test]
    fn es_start_prefers_mean_then_demonstrations_then_bounds() {
        let settings = OptimizerSettings::parse(&json!({"kind": "creps"})).unwrap();
        let bounds = unit_box(2);
        let from_bounds =
            OptimizerState::start(&settings, &data(Some(&bounds), &[], None)).unwrap();
        assert_eq!(from_bounds.greedy(&[]).unwrap(), vec![0.5, 0.5]);
        let demos = vec![
            (vec![0.0], vec![1.0, 1.0]),
            (vec![1.0], vec![3.0, 1.0]),
            (vec![0.5], vec![2.0, 1.0]),
        ];
        let from_demos =
            OptimizerState::start(&settings, &data(Some(&bounds), &demos, None)).unwrap();
        let mean = from_demos.greedy(&[0.5]).unwrap();
        assert!(
            (mean[0] - 2.0).abs() < 1e-3 && (mean[1] - 1.0).abs() < 1e-3,
            "{mean:?}"
        );
        let forced = OptimizerState::start(
            &settings,
            &data(Some(&bounds), &demos, Some(StartFrom::Bounds)),
        )
        .unwrap();
        assert_eq!(forced.greedy(&[0.5]).unwrap(), vec![0.5, 0.5]);
        let explicit =
            OptimizerSettings::parse(&json!({"kind": "creps", "mean": [9.0, 9.0]})).unwrap();
        let from_mean =
            OptimizerState::start(&explicit, &data(Some(&bounds), &demos, None)).unwrap();
        assert_eq!(from_mean.greedy(&[0.5]).unwrap(), vec![9.0, 9.0]);
        let wrong = OptimizerSettings::parse(&json!({"kind": "creps", "mean": [9.0]})).unwrap();
        assert_eq!(
            OptimizerState::start(&wrong, &data(Some(&bounds), &[], None))
                .unwrap_err()
                .field,
            "mean"
        );
    }

    #[test]
    fn state_round_trips_through_json() {
        let state = OptimizerState::Random(RandomState {
            search_box: unit_box(3),
        });
        let text = serde_json::to_string(&state).unwrap();
        assert_eq!(
            serde_json::from_str::<OptimizerState>(&text).unwrap(),
            state
        );
        let settings =
            OptimizerSettings::parse(&json!({"kind": "ccmaes", "mean": [0.0, 0.0]})).unwrap();
        let es = OptimizerState::start(&settings, &data(None, &[], None)).unwrap();
        let text = serde_json::to_string(&es).unwrap();
        assert_eq!(serde_json::from_str::<OptimizerState>(&text).unwrap(), es);
    }

    #[test]
    fn policy_picks_the_best_among_the_nearest_contexts() {
        let a = [0.0, 0.0];
        let b = [1.0, 1.0];
        let points: Vec<(&[f64], f64)> = vec![(&a, 1.0), (&b, 5.0), (&a, 3.0)];
        assert_eq!(
            best_at_nearest_context(&points, &[0.1, 0.0], &[1.0, 1.0]),
            Some(2)
        );
        assert_eq!(
            best_at_nearest_context(&points, &[0.9, 1.0], &[1.0, 1.0]),
            Some(1)
        );
        let none: Vec<(&[f64], f64)> = vec![];
        assert_eq!(best_at_nearest_context(&none, &[0.0], &[1.0]), None);
        let flat: Vec<(&[f64], f64)> = vec![(&[], 1.0), (&[], 4.0)];
        assert_eq!(best_at_nearest_context(&flat, &[], &[]), Some(1));
    }
}
