//! The registry of optimiser kinds: one enum over all optimisers' settings and
//! serializable states, generated from one table, and the ask/update facade the
//! service calls.
//!
//! Each kind registers once, in [`optimizers!`]: its settings type
//! ([`KindSettings`]), its state type ([`KindState`]) and the kind names it
//! serves. The table feeds parsing, the kind names the error messages and the
//! OpenAPI document list ([`OPTIMIZER_KINDS`]), the family of each kind, and the
//! dispatch below, so no per-kind match is written by hand.
//!
//! An ask is a pure function of (state, run seed, trial number, context): the
//! random numbers of trial `n` come from `ChaCha8Rng` seeded with the run's seed
//! on stream `n`, so concurrent asks need no shared mutable RNG and a restarted
//! server reproduces the same sequence. Sampling optimisers that learn from tells
//! declare an [`UpdateRule`]; the service runs [`OptimizerState::update`] with the
//! tell that completes a generation and snapshots the state.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::bo_ucb::{BoUcbSettings, BoUcbState};
pub use crate::budget::{Budget, Cancel, Cancelled, Cost};
use crate::es::ccmaes::CcmaesState;
use crate::es::cmore::MoreState;
use crate::es::creps::RepsState;
pub use crate::es::start::{
    Sigma, StartSettings, BOUNDS_SIGMA_FRACTION, DEFAULT_SIGMA, DEMONSTRATION_VARIANCE_FLOOR,
};
use crate::es::{Sample, Telemetry};
pub use crate::es_run::{EsRun, EsSettings};
pub use crate::kind::{Family, KindSettings, KindState, SamplingOptimizer, UpdateRule};
use crate::linalg::LinalgError;
pub use crate::random::{RandomSettings, RandomState};
pub use crate::settings::SettingError;
pub use crate::space::{
    best_at_nearest_context, SearchBox, StartData, StartFrom, DEMONSTRATION_BOX_WIDENING,
};

/// Version of the serialized [`OptimizerState`] format, stored with every snapshot.
pub const STATE_FORMAT_VERSION: i64 = 1;

/// One optimiser kind this version serves.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct OptimizerKind {
    /// The `kind` of a run's `optimizer` object.
    pub name: &'static str,
    /// How it proposes trials.
    pub family: Family,
}

/// The kind named `name`, if this version serves it.
pub fn optimizer_kind(name: &str) -> Option<OptimizerKind> {
    OPTIMIZER_KINDS.iter().copied().find(|k| k.name == name)
}

/// The names of [`OPTIMIZER_KINDS`], in registration order.
pub fn optimizer_kind_names() -> Vec<&'static str> {
    OPTIMIZER_KINDS.iter().map(|k| k.name).collect()
}

/// Generates [`OptimizerSettings`], [`OptimizerState`], [`OPTIMIZER_KINDS`] and
/// the per-kind dispatch from one line per settings/state pair.
macro_rules! optimizers {
    ($(
        $(#[$doc:meta])*
        $variant:ident($settings:ty => $state:ty) [$($kind:literal),+]
    ),+ $(,)?) => {
        /// Settings of a run's optimiser, parsed from the run's `optimizer` object.
        #[derive(Debug, Clone, PartialEq)]
        pub enum OptimizerSettings {
            $( $(#[$doc])* $variant($settings), )+
        }

        /// Serializable state of a run's optimiser (stored as JSON with
        /// [`STATE_FORMAT_VERSION`]); learning optimisers carry their settings so an
        /// update needs nothing else.
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(tag = "kind", rename_all = "kebab-case")]
        pub enum OptimizerState {
            $( $(#[$doc])* $variant($state), )+
        }

        /// Every optimiser kind this version serves, in registration order.
        pub const OPTIMIZER_KINDS: &[OptimizerKind] = &[
            $( $( OptimizerKind {
                name: $kind,
                family: <$state as KindState>::FAMILY,
            }, )+ )+
        ];

        impl OptimizerSettings {
            /// The settings of kind `kind` from the rest of the object, or `None`
            /// for a kind this version does not serve.
            fn parse_kind(
                kind: &str,
                object: Map<String, Value>,
            ) -> Option<Result<OptimizerSettings, SettingError>> {
                match kind {
                    $( $( $kind => Some(
                        <$settings as KindSettings>::parse($kind, object)
                            .map(OptimizerSettings::$variant),
                    ), )+ )+
                    _ => None,
                }
            }

            /// The `kind` string of these settings.
            pub fn kind(&self) -> &'static str {
                match self {
                    $( OptimizerSettings::$variant(s) => s.kind(), )+
                }
            }

            fn fields(&self) -> Map<String, Value> {
                match self {
                    $( OptimizerSettings::$variant(s) => s.fields(), )+
                }
            }

            /// The estimated costs of a run of these settings on data of this shape.
            pub fn costs(&self, data: &StartData<'_>) -> Vec<Cost> {
                match self {
                    $( OptimizerSettings::$variant(s) => s.costs(data), )+
                }
            }

            /// These settings with the defaults that depend on the task (C-CMA-ES's
            /// population) taken from the run's initial `state`.
            pub fn resolved_by(self, state: &OptimizerState) -> OptimizerSettings {
                match (self, state) {
                    $( (OptimizerSettings::$variant(s), OptimizerState::$variant(state)) => {
                        OptimizerSettings::$variant(s.resolved_by(state))
                    } )+
                    (settings, _) => settings,
                }
            }
        }

        impl OptimizerState {
            /// The initial state of a run with these settings.
            pub fn start(
                settings: &OptimizerSettings,
                data: &StartData<'_>,
            ) -> Result<OptimizerState, SettingError> {
                match settings {
                    $( OptimizerSettings::$variant(s) => s.start(data).map(OptimizerState::$variant), )+
                }
            }

            /// The optimiser's current generation.
            pub fn generation(&self) -> i64 {
                match self {
                    $( OptimizerState::$variant(s) => s.generation(), )+
                }
            }

            /// How this optimiser proposes trials.
            pub fn family(&self) -> Family {
                match self {
                    $( OptimizerState::$variant(_) => <$state as KindState>::FAMILY, )+
                }
            }

            /// The sampling operations; `None` for model-based optimisers.
            pub fn sampling(&self) -> Option<&dyn SamplingOptimizer> {
                match self {
                    $( OptimizerState::$variant(s) => s.sampling(), )+
                }
            }

            fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer> {
                match self {
                    $( OptimizerState::$variant(s) => s.sampling_mut(), )+
                }
            }
        }
    };
}

optimizers! {
    /// Uniform sampling inside the search box.
    Random(RandomSettings => RandomState) ["random"],
    /// Bayesian optimisation with UCB on a GP surrogate.
    BoUcb(BoUcbSettings => BoUcbState) ["bo-ucb"],
    /// C-REPS and its covariance variants CREPS-CMA and CECER.
    Reps(EsSettings<RepsState> => EsRun<RepsState>) ["creps", "creps-cma", "cecer"],
    /// Contextual CMA-ES.
    Ccmaes(EsSettings<CcmaesState> => EsRun<CcmaesState>) ["ccmaes"],
    /// Contextual MORE.
    Cmore(EsSettings<MoreState> => EsRun<MoreState>) ["cmore"],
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
        OptimizerSettings::parse_kind(&kind, object).unwrap_or_else(|| {
            Err(SettingError::new(
                "kind",
                format!(
                    "unknown optimizer {kind:?}; this version serves {}",
                    optimizer_kind_names().join(", ")
                ),
            ))
        })
    }

    /// `Ok` when every cost of a run of these settings on `data` fits `budget`;
    /// otherwise the first cost over it, with its field, the limit and a way out.
    pub fn check_budget(&self, data: &StartData<'_>, budget: &Budget) -> Result<(), SettingError> {
        self.costs(data)
            .iter()
            .try_for_each(|cost| budget.check(cost))
    }

    /// How optimisers of these settings propose trials.
    pub fn family(&self) -> Family {
        optimizer_kind(self.kind()).map_or(Family::Sampling, |k| k.family)
    }

    /// The settings with every default resolved, as the run summary reports them.
    pub fn to_json(&self) -> Value {
        let mut object = Map::new();
        object.insert("kind".into(), Value::String(self.kind().into()));
        object.extend(self.fields());
        Value::Object(object)
    }
}

/// Why an ask could not sample.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AskError {
    /// The search distribution could not be factored.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The optimiser proposes from its observations (the service's model-based hooks).
    #[error("a model-based optimiser asks from its observations, not by sampling")]
    ModelBased,
}

/// What an ask proposes.
#[derive(Debug, Clone, PartialEq)]
pub struct Proposal {
    /// Parameters to execute.
    pub weights: Vec<f64>,
    /// Generation of the optimiser the proposal was sampled in.
    pub generation: i64,
}

impl OptimizerState {
    /// The proposal for trial `number` (1-based) of a run seeded with `seed`.
    pub fn ask(&self, seed: u64, number: u64, context: &[f64]) -> Result<Proposal, AskError> {
        let sampler = self.sampling().ok_or(AskError::ModelBased)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(number);
        Ok(Proposal {
            weights: sampler.sample(context, &mut rng)?,
            generation: self.generation(),
        })
    }

    /// When this optimiser updates; `None` for optimisers that do not learn from
    /// generations of tells (`random`; model-based ones refit on their own schedule).
    pub fn update_rule(&self) -> Option<UpdateRule> {
        self.sampling().and_then(SamplingOptimizer::update_rule)
    }

    /// Runs one update from told samples and returns its telemetry;
    /// `Err(Cancelled)` when `cancel` was raised during it (drop the state then).
    pub fn update(
        &mut self,
        samples: &[Sample],
        cancel: &Cancel,
    ) -> Result<Option<Telemetry>, Cancelled> {
        match self.sampling_mut() {
            Some(sampler) => sampler.update(samples, cancel),
            None => Ok(None),
        }
    }

    /// Telemetry of the last update, if any.
    pub fn telemetry(&self) -> Option<&Telemetry> {
        self.sampling().and_then(SamplingOptimizer::telemetry)
    }

    /// The greedy motion (the search distribution's mean) at a context; `None`
    /// for optimisers without a distribution.
    pub fn greedy(&self, context: &[f64]) -> Option<Vec<f64>> {
        self.sampling().and_then(|s| s.greedy(context))
    }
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
        let state = OptimizerState::start(
            &OptimizerSettings::Random(RandomSettings {}),
            &data(Some(&bounds), &[], None),
        )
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
        let state = OptimizerState::start(
            &OptimizerSettings::Random(RandomSettings {}),
            &data(None, &demos, None),
        )
        .unwrap();
        assert_eq!(state, OptimizerState::Random(RandomState { search_box: b }));
    }

    #[test]
    fn random_without_bounds_or_demonstrations_names_the_field() {
        let err = OptimizerState::start(
            &OptimizerSettings::Random(RandomSettings {}),
            &data(None, &[], None),
        )
        .unwrap_err();
        assert_eq!(err.field, "");
        let err = OptimizerState::start(
            &OptimizerSettings::Random(RandomSettings {}),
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
    fn the_kind_table_drives_parsing_families_and_the_error_message() {
        assert_eq!(
            optimizer_kind_names(),
            [
                "random",
                "bo-ucb",
                "creps",
                "creps-cma",
                "cecer",
                "ccmaes",
                "cmore"
            ]
        );
        for kind in OPTIMIZER_KINDS {
            let parsed = OptimizerSettings::parse(&json!({"kind": kind.name})).unwrap();
            assert_eq!(parsed.kind(), kind.name);
            assert_eq!(parsed.family(), kind.family, "{}", kind.name);
        }
        assert_eq!(optimizer_kind("bo-ucb").unwrap().family, Family::ModelBased);
        assert_eq!(optimizer_kind("cmore").unwrap().family, Family::Sampling);
        assert!(optimizer_kind("nope").is_none());
        let err = OptimizerSettings::parse(&json!({"kind": "nope"})).unwrap_err();
        assert!(
            err.message.ends_with(&optimizer_kind_names().join(", ")),
            "{err:?}"
        );
    }

    #[test]
    fn states_keep_their_stored_json_shape() {
        let settings = OptimizerSettings::parse(&json!({"kind": "creps-cma"})).unwrap();
        let bounds = unit_box(2);
        let state = OptimizerState::start(&settings, &data(Some(&bounds), &[], None)).unwrap();
        assert_eq!(state.family(), Family::Sampling);
        let value = serde_json::to_value(&state).unwrap();
        let keys: Vec<&str> = value
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        assert_eq!(keys, ["kind", "settings", "state"]);
        assert_eq!(value["kind"], "reps");
        assert_eq!(value["state"]["kind"], "creps-cma");
        let bo = OptimizerSettings::parse(&json!({"kind": "bo-ucb"})).unwrap();
        let bo = OptimizerState::start(&bo, &data(Some(&bounds), &[], None)).unwrap();
        assert_eq!(bo.family(), Family::ModelBased);
        assert_eq!(serde_json::to_value(&bo).unwrap()["kind"], "bo-ucb");
        assert_eq!(bo.ask(1, 1, &[]), Err(AskError::ModelBased));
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

    /// Start data of a weight-space run on `d` parameters with one context.
    fn sized(d: usize) -> StartData<'static> {
        static ONE_CONTEXT: std::sync::LazyLock<SearchBox> =
            std::sync::LazyLock::new(|| SearchBox {
                lower: vec![0.0],
                upper: vec![1.0],
            });
        StartData {
            parameter_dim: d,
            context_dim: 1,
            bounds: None,
            context_box: &ONE_CONTEXT,
            demonstrations: &[],
            start_from: None,
            seed: 1,
        }
    }

    /// The largest parameter count the budget admits for `settings`.
    fn largest_admitted(settings: &OptimizerSettings, budget: &Budget) -> usize {
        let (mut ok, mut over) = (1, 1_000_000);
        while over - ok > 1 {
            let mid = (ok + over) / 2;
            match settings.check_budget(&sized(mid), budget) {
                Ok(()) => ok = mid,
                Err(_) => over = mid,
            }
        }
        ok
    }

    #[test]
    fn a_full_covariance_run_past_the_budget_is_refused_before_it_starts() {
        // The 100,000-parameter C-CMA-ES run that once tried to allocate 80 GB.
        let settings = OptimizerSettings::parse(&json!({"kind": "ccmaes"})).unwrap();
        let err = settings
            .check_budget(&sized(100_000), &Budget::default())
            .unwrap_err();
        assert_eq!(err.field, "kind");
        assert!(
            err.message.contains("--max-memory-bytes"),
            "{}",
            err.message
        );
        assert!(err.message.contains("latent space"), "{}", err.message);
        // Over the stored-state limit only: the message names that flag.
        let roomy = Budget {
            memory_bytes: u64::MAX,
            ..Budget::default()
        };
        let err = settings.check_budget(&sized(3_000), &roomy).unwrap_err();
        assert!(err.message.contains("--max-state-bytes"), "{}", err.message);
    }

    #[test]
    fn the_default_budget_admits_full_covariance_runs_of_over_a_thousand_parameters() {
        // The papers' weight-space runs have tens to hundreds of parameters; the
        // limits sit where a state is 64 MiB or an update ~10 s at 1 GFLOP/s.
        let budget = Budget::default();
        for (kind, low, high) in [
            ("ccmaes", 1_100, 1_400),
            ("creps", 1_100, 1_700),
            ("creps-cma", 1_100, 1_700),
            ("cecer", 1_100, 1_700),
            ("cmore", 1_000, 1_700),
        ] {
            let settings = OptimizerSettings::parse(&json!({"kind": kind})).unwrap();
            let largest = largest_admitted(&settings, &budget);
            assert!((low..=high).contains(&largest), "{kind}: {largest}");
        }
        // Without a covariance, random takes any task the API accepts.
        let random = OptimizerSettings::parse(&json!({"kind": "random"})).unwrap();
        assert_eq!(random.check_budget(&sized(100_000), &budget), Ok(()));
    }

    #[test]
    fn bo_ucb_candidates_are_bounded_by_memory() {
        let budget = Budget::default();
        let ok = OptimizerSettings::parse(&json!({"kind": "bo-ucb"})).unwrap();
        assert_eq!(ok.check_budget(&sized(100), &budget), Ok(()));
        let many =
            OptimizerSettings::parse(&json!({"kind": "bo-ucb", "candidates": 100_000})).unwrap();
        let err = many.check_budget(&sized(100_000), &budget).unwrap_err();
        assert_eq!(err.field, "candidates");
        assert!(err.message.contains("fewer candidates"), "{}", err.message);
    }

    #[test]
    fn an_update_whose_flag_is_raised_stops_with_cancelled() {
        let bounds = unit_box(3);
        for kind in ["creps", "creps-cma", "cecer", "ccmaes", "cmore"] {
            let settings = OptimizerSettings::parse(&json!({"kind": kind})).unwrap();
            let state = OptimizerState::start(&settings, &data(Some(&bounds), &[], None)).unwrap();
            let rule = state.update_rule().unwrap();
            let samples: Vec<Sample> = (0..rule.samples_needed)
                .map(|k| {
                    let theta = weights(&state, 3, k as u64 + 1);
                    let reward = -theta.iter().map(|x| x * x).sum::<f64>();
                    Sample {
                        context: vec![],
                        theta,
                        reward,
                        generation: 0,
                    }
                })
                .collect();
            let raised = Cancel::new();
            raised.cancel();
            assert_eq!(
                state.clone().update(&samples, &raised),
                Err(Cancelled),
                "{kind}"
            );
            let updated = state.clone().update(&samples, &Cancel::new()).unwrap();
            assert!(updated.is_some(), "{kind}");
        }
    }
}
