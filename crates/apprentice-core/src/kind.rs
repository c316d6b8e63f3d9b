//! The optimiser seam: what one kind of optimiser provides so that the registry
//! ([`crate::optimizer`]) can parse, start, ask and update it without knowing it.
//!
//! A kind is a settings type ([`KindSettings`]) and a serializable state type
//! ([`KindState`]). A state of the [`Family::Sampling`] family also implements
//! [`SamplingOptimizer`]: the service asks it by sampling and updates it from
//! generations of tells. A [`Family::ModelBased`] state proposes from a model of
//! its observations; the service drives it through its own model-based hooks.

use rand_chacha::ChaCha8Rng;
use serde_json::{Map, Value};

use crate::budget::{Cancel, Cancelled, Cost};
use crate::es::{Sample, SamplePool, Telemetry};
use crate::linalg::LinalgError;
use crate::settings::SettingError;
use crate::space::StartData;

/// How an optimiser proposes trials.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// Samples from a search distribution (or a box) and learns from tells.
    Sampling,
    /// Proposes from a model of its observations (acquisition on a surrogate).
    ModelBased,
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

/// The operations of a sampling optimiser's state, one shape for all.
pub trait SamplingOptimizer {
    /// A draw from the search distribution at `context`.
    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError>;
    /// When the optimiser updates; `None` if it never learns.
    fn update_rule(&self) -> Option<UpdateRule>;
    /// One update from told samples, with its telemetry (`None` if it never
    /// learns); `Err(Cancelled)` when `cancel` was raised during it (the state
    /// must then be dropped).
    fn update(
        &mut self,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Option<Telemetry>, Cancelled>;
    /// Telemetry of the last update, if any.
    fn telemetry(&self) -> Option<&Telemetry>;
    /// The greedy motion (the search distribution's mean) at `context`, if the
    /// optimiser has a distribution.
    fn greedy(&self, context: &[f64]) -> Option<Vec<f64>>;
}

/// The serializable state of one kind.
pub trait KindState {
    /// The family of the kind.
    const FAMILY: Family;
    /// Updates (or refits) so far.
    fn generation(&self) -> i64;
    /// The sampling operations; `Some` exactly for [`Family::Sampling`].
    fn sampling(&self) -> Option<&dyn SamplingOptimizer>;
    /// The sampling operations, mutably; `Some` exactly for [`Family::Sampling`].
    fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer>;
}

/// The settings of one kind, parsed from the run's `optimizer` object.
pub trait KindSettings: Sized {
    /// The state a run of this kind starts in.
    type State: KindState;
    /// Parses the `optimizer` object without its `kind` (`kind` names which of the
    /// names registered for this type was asked for); unknown keys are refused.
    fn parse(kind: &'static str, object: Map<String, Value>) -> Result<Self, SettingError>;
    /// The kind name.
    fn kind(&self) -> &'static str;
    /// The settings' fields (without `kind`) with every default resolved.
    fn fields(&self) -> Map<String, Value>;
    /// The estimated costs of a run of these settings on data of this shape (its
    /// start, asks, updates or refits; see [`crate::budget`]), checked against
    /// the budget before anything is allocated.
    fn costs(&self, data: &StartData<'_>) -> Vec<Cost>;
    /// The initial state of a run.
    fn start(&self, data: &StartData<'_>) -> Result<Self::State, SettingError>;
    /// These settings with the defaults that depend on the task taken from the
    /// run's initial `state`.
    fn resolved_by(self, state: &Self::State) -> Self {
        let _ = state;
        self
    }
}

/// A serializable value as a JSON object's fields (empty if it is no object).
pub fn fields_of<T: serde::Serialize>(value: &T) -> Map<String, Value> {
    match serde_json::to_value(value).expect("settings serialize to JSON") {
        Value::Object(fields) => fields,
        _ => Map::new(),
    }
}
