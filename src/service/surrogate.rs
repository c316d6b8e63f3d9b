//! `bo-ucb` behind the service's model-based hooks: the GP surrogate is cached
//! per run and extended row by row as tells arrive; the telemetry of each run's
//! last ask is kept for the run summary.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::model_based::{AskInput, ModelBasedHooks, Observations};
use crate::core::bo_ucb::{AskReport, BoUcbState, Greedy, Observation};
use crate::core::gp::GaussianProcess;
use crate::core::optimizer::OptimizerState;

/// Stream of the policy query's RNG (asks use their trial number ≥ 1).
const POLICY_STREAM: u64 = 0;

/// A run's surrogate built on the observations with these keys, for one state
/// (any snapshot holding an equal state may reuse it).
#[derive(Debug)]
struct CachedSurrogate {
    /// The optimiser state (one snapshot) the GP was built with.
    state: Arc<OptimizerState>,
    /// Keys of the observations in order: −id for demonstrations, id for trials.
    keys: Vec<i64>,
    /// The GP on those observations (`None` without observations).
    gp: Option<GaussianProcess>,
}

/// The service state of `bo-ucb`: surrogates and last asks by run id.
#[derive(Debug, Default)]
pub(super) struct BoUcbHooks {
    surrogates: Mutex<HashMap<i64, CachedSurrogate>>,
    last_asks: Mutex<HashMap<i64, (AskReport, SurrogateUse)>>,
}

/// How an ask got its surrogate, for the run's telemetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum SurrogateUse {
    /// Factored anew (a refit changed the kernel, or the data is not an
    /// extension of the cached GP's).
    Built,
    /// The cached GP, extended by the observations told since.
    Extended,
}

impl SurrogateUse {
    fn name(self) -> &'static str {
        match self {
            SurrogateUse::Built => "built",
            SurrogateUse::Extended => "extended",
        }
    }
}

fn bo_ucb(state: &OptimizerState) -> Result<&BoUcbState, String> {
    match state {
        OptimizerState::BoUcb(bo) => Ok(bo),
        _ => Err("the run's state is not bo-ucb".into()),
    }
}

impl BoUcbHooks {
    /// Calls `use_gp` with the GP on `data` for `state`: the cached one when it was
    /// built for the same state on a prefix of the same observations (extended in
    /// place by the new rows), else a new one, which then replaces the cache
    /// entry. The GP is lent, never copied (its factor is N² numbers).
    fn with_surrogate<T>(
        &self,
        run_id: i64,
        state: &Arc<OptimizerState>,
        bo: &BoUcbState,
        data: &Observations,
        use_gp: impl FnOnce(Option<&GaussianProcess>) -> T,
    ) -> Result<(T, SurrogateUse), String> {
        let cached = self
            .surrogates
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&run_id);
        // The same state by value: a state read again (another snapshot id,
        // or after a rollback elsewhere) that the GP was built for.
        let reusable = cached.filter(|c| {
            (Arc::ptr_eq(&c.state, state) || c.state == *state)
                && c.keys.len() <= data.keys.len()
                && c.keys[..] == data.keys[..c.keys.len()]
        });
        let (mut gp, used) = match reusable {
            Some(CachedSurrogate {
                gp: Some(mut gp),
                keys,
                ..
            }) => {
                bo.extend(&mut gp, &data.observations[keys.len()..])
                    .map_err(|e| format!("surrogate: {e}"))?;
                (Some(gp), SurrogateUse::Extended)
            }
            _ => (
                bo.surrogate(&data.observations)
                    .map_err(|e| format!("surrogate: {e}"))?,
                SurrogateUse::Built,
            ),
        };
        let answer = use_gp(gp.as_ref());
        self.surrogates
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(
                run_id,
                CachedSurrogate {
                    state: state.clone(),
                    keys: data.keys.clone(),
                    gp: gp.take(),
                },
            );
        Ok((answer, used))
    }
}

impl ModelBasedHooks for BoUcbHooks {
    fn uses_demonstrations(&self, state: &OptimizerState) -> bool {
        bo_ucb(state).is_ok_and(|bo| bo.settings.demonstrations)
    }

    fn suggest(&self, ask: AskInput) -> Result<Vec<f64>, String> {
        let bo = bo_ucb(&ask.state)?;
        let first = ask.data.completed == 0 && ask.pending.is_empty();
        let mut rng = ChaCha8Rng::seed_from_u64(ask.seed);
        rng.set_stream(ask.number as u64);
        let (suggestion, used) =
            self.with_surrogate(ask.run_id, &ask.state, bo, &ask.data, |gp| {
                bo.suggest(
                    gp,
                    &ask.data.observations,
                    &ask.pending,
                    &ask.context,
                    first,
                    &mut rng,
                )
            })?;
        let (x, report) = suggestion.map_err(|e| e.to_string())?;
        tracing::debug!(
            run_id = ask.run_id,
            chosen_by = %report.chosen_by,
            surrogate = used.name(),
            milliseconds = report.milliseconds,
            "bo-ucb suggestion"
        );
        self.last_asks
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(ask.run_id, (report, used));
        Ok(x)
    }

    fn refit_due(&self, state: &OptimizerState, observations: usize) -> bool {
        bo_ucb(state).is_ok_and(|bo| bo.refit_due(observations))
    }

    fn refit(
        &self,
        state: &OptimizerState,
        observations: &[Observation],
        seed: u64,
    ) -> Result<OptimizerState, String> {
        let mut refitted = bo_ucb(state)?.clone();
        refitted
            .refit(observations, seed)
            .map_err(|e| e.to_string())?;
        Ok(OptimizerState::BoUcb(refitted))
    }

    fn telemetry(
        &self,
        run_id: i64,
        state: &OptimizerState,
        observations: usize,
    ) -> serde_json::Value {
        let Ok(bo) = bo_ucb(state) else {
            return serde_json::json!({});
        };
        let mut telemetry = match &bo.last_refit {
            Some(refit) => serde_json::to_value(refit).unwrap_or_default(),
            None => serde_json::json!({"generation": 0}),
        };
        telemetry["observations"] = observations.into();
        telemetry["fitted_on"] = bo.fitted_on.into();
        let last_ask = self
            .last_asks
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&run_id)
            .cloned();
        if let Some((ask, used)) = last_ask {
            telemetry["last_ask"] = serde_json::to_value(ask).unwrap_or_default();
            telemetry["last_ask"]["surrogate"] = used.name().into();
        }
        telemetry
    }

    fn greedy(
        &self,
        run_id: i64,
        state: &Arc<OptimizerState>,
        data: &Observations,
        context: &[f64],
        seed: u64,
    ) -> Result<Greedy, String> {
        let bo = bo_ucb(state)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(POLICY_STREAM);
        self.with_surrogate(run_id, state, bo, data, |gp| {
            bo.greedy(gp, &data.observations, context, &mut rng)
        })?
        .0
        .map_err(|e| e.to_string())
    }
}
