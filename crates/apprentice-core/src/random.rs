//! `random`: uniform sampling inside the search box, fixed at run creation.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::budget::{Cancel, Cancelled, Cost, StepKind};
use crate::es::{Sample, Telemetry};
use crate::kind::{Family, KindSettings, KindState, SamplingOptimizer, UpdateRule};
use crate::linalg::LinalgError;
use crate::settings::{from_value_strict, SettingError};
use crate::space::{SearchBox, StartData};

/// Settings of `random`: none besides the run's seed; unknown keys are refused.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RandomSettings {}

/// State of `random`: the box it samples from, fixed at run creation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RandomState {
    /// The sampling box.
    pub search_box: SearchBox,
}

impl KindSettings for RandomSettings {
    type State = RandomState;

    fn parse(_kind: &'static str, object: Map<String, Value>) -> Result<Self, SettingError> {
        from_value_strict(Value::Object(object))
    }

    fn kind(&self) -> &'static str {
        "random"
    }

    fn fields(&self) -> Map<String, Value> {
        Map::new()
    }

    fn costs(&self, data: &StartData<'_>) -> Vec<Cost> {
        let d = data.parameter_dim as f64;
        vec![Cost {
            subject: format!("a random run on {d} parameters"),
            field: "",
            working_numbers: 2.0 * d,
            stored_numbers: 2.0 * d,
            flops: d,
            step: StepKind::Request,
            way_out: "use fewer parameters",
        }]
    }

    fn start(&self, data: &StartData<'_>) -> Result<RandomState, SettingError> {
        Ok(RandomState {
            search_box: data.search_box()?,
        })
    }
}

impl KindState for RandomState {
    const FAMILY: Family = Family::Sampling;

    fn generation(&self) -> i64 {
        0
    }

    fn sampling(&self) -> Option<&dyn SamplingOptimizer> {
        Some(self)
    }

    fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer> {
        Some(self)
    }
}

impl SamplingOptimizer for RandomState {
    fn sample(&self, _context: &[f64], rng: &mut ChaCha8Rng) -> Result<Vec<f64>, LinalgError> {
        Ok(self
            .search_box
            .lower
            .iter()
            .zip(&self.search_box.upper)
            .map(|(&lo, &hi)| lo + (hi - lo) * rng.random::<f64>())
            .collect())
    }

    fn update_rule(&self) -> Option<UpdateRule> {
        None
    }

    fn update(
        &mut self,
        _samples: &[Sample],
        _cancel: &Cancel,
    ) -> Result<Option<Telemetry>, Cancelled> {
        Ok(None)
    }

    fn telemetry(&self) -> Option<&Telemetry> {
        None
    }

    fn greedy(&self, _context: &[f64]) -> Option<Vec<f64>> {
        None
    }
}
