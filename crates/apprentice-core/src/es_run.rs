//! The contextual ES family behind the optimiser seam: one generic settings type
//! and one generic state type over any [`ContextualEs`] algorithm, so each ES
//! kind is one line in the registry ([`crate::optimizer`]).

use rand_chacha::ChaCha8Rng;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::budget::{Cancel, Cancelled, Cost};
use crate::es::start::StartSettings;
use crate::es::{ContextualEs, Sample, Telemetry};
use crate::kind::{fields_of, Family, KindSettings, KindState, SamplingOptimizer, UpdateRule};
use crate::linalg::LinalgError;
use crate::settings::{from_value_strict, SettingError};
use crate::space::StartData;

/// Settings of an ES run: the algorithm's settings and an explicit start
/// distribution (`mean`, `sigma`).
#[derive(Debug, Clone, PartialEq)]
pub struct EsSettings<S: ContextualEs> {
    /// The kind name (an algorithm may serve several, e.g. the REPS variants).
    pub kind: &'static str,
    /// Algorithm settings.
    pub settings: S::Settings,
    /// Explicit start distribution.
    pub start: StartSettings,
}

/// State of an ES run: the run's settings (so an update needs nothing else) and
/// the algorithm state. Serialized as `{"settings": …, "state": …}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(bound(serialize = "S: Serialize", deserialize = "S: DeserializeOwned"))]
pub struct EsRun<S: ContextualEs> {
    /// Settings of the run.
    pub settings: S::Settings,
    /// Algorithm state.
    pub state: S,
}

impl<S: ContextualEs> KindSettings for EsSettings<S>
where
    S: std::fmt::Debug + Clone + PartialEq + Serialize + DeserializeOwned,
{
    type State = EsRun<S>;

    fn parse(kind: &'static str, mut object: Map<String, Value>) -> Result<Self, SettingError> {
        let mut fields = Map::new();
        for key in ["mean", "sigma"] {
            if let Some(v) = object.remove(key) {
                fields.insert(key.to_owned(), v);
            }
        }
        let start = from_value_strict(Value::Object(fields))?;
        let settings: S::Settings = from_value_strict(Value::Object(object))?;
        S::validate(&settings)?;
        Ok(EsSettings {
            kind,
            settings,
            start,
        })
    }

    fn kind(&self) -> &'static str {
        self.kind
    }

    fn fields(&self) -> Map<String, Value> {
        let mut fields = fields_of(&self.settings);
        fields.extend(fields_of(&self.start));
        fields
    }

    fn costs(&self, data: &StartData<'_>) -> Vec<Cost> {
        vec![S::cost(self.kind, &self.settings, data)]
    }

    fn start(&self, data: &StartData<'_>) -> Result<EsRun<S>, SettingError> {
        let (state, settings) = S::start(self.kind, &self.settings, &self.start, data)?;
        Ok(EsRun { settings, state })
    }

    fn resolved_by(self, state: &EsRun<S>) -> Self {
        EsSettings {
            settings: state.settings.clone(),
            ..self
        }
    }
}

impl<S: ContextualEs> KindState for EsRun<S> {
    const FAMILY: Family = Family::Sampling;

    fn generation(&self) -> i64 {
        self.state.generation()
    }

    fn sampling(&self) -> Option<&dyn SamplingOptimizer> {
        Some(self)
    }

    fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer> {
        Some(self)
    }
}

impl<S: ContextualEs> SamplingOptimizer for EsRun<S> {
    fn sample(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        self.state.sample(context, rng)
    }

    fn update_rule(&self) -> Option<UpdateRule> {
        Some(UpdateRule {
            samples_needed: self.state.samples_needed(&self.settings),
            pool: self.state.pool(&self.settings),
        })
    }

    fn update(
        &mut self,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Option<Telemetry>, Cancelled> {
        self.state.update(&self.settings, samples, cancel).map(Some)
    }

    fn telemetry(&self) -> Option<&Telemetry> {
        self.state.last_telemetry()
    }

    fn greedy(&self, context: &[f64]) -> Option<Vec<f64>> {
        Some(self.state.mean(context))
    }
}
