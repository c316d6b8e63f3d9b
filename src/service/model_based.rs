//! The service side of model-based optimisers (`bo-ucb` today): one interface,
//! [`ModelBasedHooks`], and the machinery every such optimiser shares — reading
//! its observations and pending trials, the per-run ask lock, and background
//! refits.
//!
//! Asks of one run are serialized by the run's ask lock, so the second of two
//! concurrent asks sees the first's lease as a pending point (kriging believer)
//! and concurrent workers get distinct suggestions. The acquisition runs on the
//! blocking pool outside any write transaction; only the insert of the lease is
//! a (short) write transaction, so an ask never stalls the other writers.
//!
//! A tell answers as soon as its transaction commits and then schedules a refit.
//! Refits run in the background, one at a time per run, on the newest data:
//! tells that arrive during a refit coalesce into one more refit afterwards. An
//! ask waits for its run's refit in flight, so with one worker every ask sees a
//! kernel fitted on every tell before it, and a seeded run reproduces its trials.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use super::spaces::RunSpace;
use super::{App, RunSpec, ServiceError, ServiceResult};
use crate::api::RunState;
use crate::core::optimizer::{self, OptimizerState};
use crate::core::space::{Greedy, Observation, Pending};
use crate::store::{self, Timestamp};

/// A run's observations as a model-based optimiser sees them, with their keys.
#[derive(Debug, Clone)]
pub(super) struct Observations {
    /// Rewarded demonstrations (if used) in id order, then completed trials in tell order.
    pub observations: Vec<Observation>,
    /// Key of each observation: −id for demonstrations, id for trials.
    pub keys: Vec<i64>,
    /// Completed trials among them.
    pub completed: usize,
}

/// What an ask gives a model-based optimiser.
pub(super) struct AskInput {
    pub run_id: i64,
    pub seed: u64,
    /// The trial number (the stream of the ask's RNG).
    pub number: i64,
    pub context: Vec<f64>,
    pub state: Arc<OptimizerState>,
    pub data: Observations,
    pub pending: Vec<Pending>,
}

/// The hooks a model-based optimiser gives the service. Every method is CPU work
/// on data the service has read; the service calls them on the blocking pool.
pub(super) trait ModelBasedHooks: std::fmt::Debug + Send + Sync {
    /// Whether rewarded demonstrations join this state's observations.
    fn uses_demonstrations(&self, state: &OptimizerState) -> bool;
    /// The next point to try (in the run's searched space).
    fn suggest(&self, ask: AskInput) -> Result<Vec<f64>, String>;
    /// Whether the state should be refitted on `observations` observations.
    fn refit_due(&self, state: &OptimizerState, observations: usize) -> bool;
    /// The state refitted on `observations`.
    fn refit(
        &self,
        state: &OptimizerState,
        observations: &[Observation],
        seed: u64,
    ) -> Result<OptimizerState, String>;
    /// The run summary's telemetry for this state with `observations` observations.
    fn telemetry(
        &self,
        run_id: i64,
        state: &OptimizerState,
        observations: usize,
    ) -> serde_json::Value;
    /// The policy at `context`: the model's best point.
    fn greedy(
        &self,
        run_id: i64,
        state: &Arc<OptimizerState>,
        data: &Observations,
        context: &[f64],
        seed: u64,
    ) -> Result<Greedy, String>;
}

/// The locks and refit flags of one model-based run.
#[derive(Debug, Default)]
struct RunSlot {
    /// Serializes the asks of the run.
    ask: Arc<tokio::sync::Mutex<()>>,
    /// Held while the run's refits run (asks wait on it).
    refit: Arc<tokio::sync::Mutex<()>>,
    /// Set when new data arrived that a refit has not read yet.
    refit_again: AtomicBool,
    /// The run's completed trials as last read (each read adds the newer ones).
    told: tokio::sync::Mutex<ToldTrials>,
}

/// A run's completed trials as observations, in tell order (completion time,
/// then id): what a full read returns, kept so the next read fetches only the
/// trials told since. A completed trial stays completed, so a read at or after
/// the last completion time, checked against the run's count of completed
/// trials in the same statement, finds everything that is new.
#[derive(Debug, Default)]
struct ToldTrials {
    keys: Vec<i64>,
    observations: Vec<Observation>,
    /// Completion time of the last one (`""` when empty).
    last_at: String,
    /// The trials told at `last_at` (a read from `last_at` returns them again).
    at_last: Vec<i64>,
}

impl ToldTrials {
    /// Adds what a read at or after `last_at` returned; `false` when that does
    /// not extend these trials in tell order to the run's count (a trial told
    /// at an earlier time than the last one here), and a full read must
    /// replace them.
    fn extend(&mut self, read: store::trials::CompletedSince) -> bool {
        for point in read.points {
            let at_last = point.completed_at == self.last_at;
            if at_last && self.at_last.contains(&point.id) {
                continue;
            }
            if let Some(&last_id) = self.keys.last() {
                if (point.completed_at.as_str(), point.id) < (self.last_at.as_str(), last_id) {
                    return false;
                }
            }
            if !at_last {
                self.last_at = point.completed_at;
                self.at_last.clear();
            }
            self.at_last.push(point.id);
            self.keys.push(point.id);
            self.observations.push(Observation {
                x: point.latent.unwrap_or(point.weights),
                context: point.context,
                reward: point.reward,
            });
        }
        self.keys.len() == read.total
    }
}

/// The model-based optimisers the service serves, and their runs' slots.
#[derive(Debug)]
pub(super) struct ModelBasedRuns {
    /// Hooks by optimiser kind: the one registration of a model-based kind here.
    hooks: HashMap<&'static str, Arc<dyn ModelBasedHooks>>,
    slots: Mutex<HashMap<i64, Arc<RunSlot>>>,
}

impl Default for ModelBasedRuns {
    fn default() -> Self {
        let bo_ucb: Arc<dyn ModelBasedHooks> = Arc::new(super::surrogate::BoUcbHooks::default());
        ModelBasedRuns {
            hooks: HashMap::from([("bo-ucb", bo_ucb)]),
            slots: Mutex::default(),
        }
    }
}

impl ModelBasedRuns {
    /// The hooks of a model-based kind; `None` for sampling kinds, an error for a
    /// model-based kind without service hooks.
    pub(super) fn hooks_for(&self, kind: &str) -> ServiceResult<Option<Arc<dyn ModelBasedHooks>>> {
        match optimizer::optimizer_kind(kind).map(|k| k.family) {
            Some(optimizer::Family::ModelBased) => {
                self.hooks.get(kind).cloned().map(Some).ok_or_else(|| {
                    ServiceError::Internal(format!(
                        "model-based optimizer {kind} has no service hooks"
                    ))
                })
            }
            _ => Ok(None),
        }
    }

    fn slot(&self, run_id: i64) -> Arc<RunSlot> {
        self.slots
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(run_id)
            .or_default()
            .clone()
    }

    /// Whether a refit of the run is scheduled or running.
    pub(super) fn refit_pending(&self, run_id: i64) -> bool {
        let slot = self.slot(run_id);
        slot.refit_again.load(Ordering::SeqCst) || slot.refit.try_lock().is_err()
    }
}

/// What a model-based ask decided, with the run's ask lock still held (drop it
/// after the lease is committed).
pub(super) struct ModelProposal {
    pub number: i64,
    pub x: Vec<f64>,
    pub generation: i64,
    pub _ask: tokio::sync::OwnedMutexGuard<()>,
}

impl App {
    /// Reads a run's observations: rewarded demonstrations (if the optimiser uses
    /// them) in id order, then completed trials in tell order. The trials are
    /// kept per run, and each read fetches only those told since the last; the
    /// read connection sees committed trials only, so none is ever undone.
    pub(super) async fn observations(
        &self,
        conn: &mut store::ReadConnection,
        run_id: i64,
        run: &RunSpec,
        uses_demonstrations: bool,
    ) -> ServiceResult<Observations> {
        let (mut keys, mut observations) = if uses_demonstrations {
            demonstration_observations(conn, run).await?
        } else {
            Default::default()
        };
        let demonstrations = observations.len();
        let slot = self.model_based.slot(run_id);
        let mut told = slot.told.lock().await;
        let since = store::trials::completed_points_since(conn, run_id, &told.last_at).await?;
        if !told.extend(since) {
            tracing::debug!(
                run_id,
                "a trial was told out of time order; reading all again"
            );
            *told = ToldTrials::default();
            // From nothing, one read (one snapshot) always reaches its count.
            told.extend(store::trials::completed_points_since(conn, run_id, "").await?);
        }
        keys.extend_from_slice(&told.keys);
        observations.extend_from_slice(&told.observations);
        Ok(Observations {
            completed: observations.len() - demonstrations,
            observations,
            keys,
        })
    }

    /// How many observations [`App::observations`] would read, without reading
    /// the trials.
    async fn observation_count(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        run: &RunSpec,
        uses_demonstrations: bool,
    ) -> ServiceResult<usize> {
        let demonstrations = if uses_demonstrations {
            demonstration_observations(conn, run).await?.0.len()
        } else {
            0
        };
        Ok(demonstrations + store::trials::count_completed(conn, run_id).await?)
    }

    /// The next point of a model-based run at `context`: under the run's ask lock,
    /// after its refit in flight, computed on the blocking pool from data read
    /// outside any write transaction.
    pub(super) async fn model_ask(
        &self,
        run_id: i64,
        run: &RunSpec,
        hooks: &Arc<dyn ModelBasedHooks>,
        context: &[f64],
    ) -> ServiceResult<ModelProposal> {
        let slot = self.model_based.slot(run_id);
        let guard = slot.ask.clone().lock_owned().await;
        drop(slot.refit.lock().await);
        let mut conn = self.store.read().await?;
        let epoch = self.store.rollback_epoch();
        let position = store::trials::ask_position(&mut conn, run_id).await?;
        let (_, state) = self
            .snapshot_state(&mut conn, run_id, position.snapshot, epoch)
            .await?;
        let number = position.number;
        let data = self
            .observations(&mut conn, run_id, run, hooks.uses_demonstrations(&state))
            .await?;
        let pending: Vec<Pending> = store::trials::pending_points(&mut conn, run_id)
            .await?
            .into_iter()
            .map(|p| Pending {
                x: p.latent.unwrap_or(p.weights),
                context: p.context,
            })
            .collect();
        drop(conn);
        let generation = state.generation();
        let input = AskInput {
            run_id,
            seed: run.seed,
            number,
            context: context.to_vec(),
            state,
            data,
            pending,
        };
        let hooks = hooks.clone();
        let x = self
            .on_blocking_pool("an acquisition", move || hooks.suggest(input))
            .await?
            .map_err(|e| ServiceError::Internal(format!("run {run_id} cannot suggest: {e}")))?;
        Ok(ModelProposal {
            number,
            x,
            generation,
            _ask: guard,
        })
    }

    /// The policy of a model-based run at `context`.
    pub(super) async fn model_greedy(
        &self,
        run_id: i64,
        run: &RunSpec,
        hooks: &Arc<dyn ModelBasedHooks>,
        context: &[f64],
    ) -> ServiceResult<Greedy> {
        let mut conn = self.store.read().await?;
        let state = self.optimizer_state(&mut conn, run_id).await?;
        let data = self
            .observations(&mut conn, run_id, run, hooks.uses_demonstrations(&state))
            .await?;
        drop(conn);
        let (hooks, context, seed) = (hooks.clone(), context.to_vec(), run.seed);
        self.on_blocking_pool("a policy query", move || {
            hooks.greedy(run_id, &state, &data, &context, seed)
        })
        .await?
        .map_err(|e| ServiceError::Internal(format!("run {run_id} cannot answer its policy: {e}")))
    }

    /// The run summary's telemetry of a model-based run, with `refit_pending`
    /// (taken before `state` was read).
    pub(super) async fn model_telemetry(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        run: &RunSpec,
        hooks: &Arc<dyn ModelBasedHooks>,
        state: &OptimizerState,
        refit_pending: bool,
    ) -> ServiceResult<serde_json::Value> {
        let observations = self
            .observation_count(conn, run_id, run, hooks.uses_demonstrations(state))
            .await?;
        let mut telemetry = hooks.telemetry(run_id, state, observations);
        telemetry["refit_pending"] = refit_pending.into();
        Ok(telemetry)
    }

    /// Schedules a background refit of a model-based run after a tell: starts one
    /// unless one is running, in which case that one runs once more afterwards.
    pub(super) fn schedule_refit(&self, run_id: i64) {
        let slot = self.model_based.slot(run_id);
        slot.refit_again.store(true, Ordering::SeqCst);
        let Ok(guard) = slot.refit.clone().try_lock_owned() else {
            return;
        };
        let app = self.clone();
        tokio::spawn(async move { app.refit_loop(run_id, slot, guard).await });
    }

    /// Refits while new data keeps arriving, then releases the run's refit lock.
    async fn refit_loop(
        self,
        run_id: i64,
        slot: Arc<RunSlot>,
        mut guard: tokio::sync::OwnedMutexGuard<()>,
    ) {
        loop {
            while slot.refit_again.swap(false, Ordering::SeqCst) {
                if let Err(e) = self.refit_if_due(run_id).await {
                    tracing::warn!(run_id, error = %e, "background refit failed");
                }
            }
            drop(guard);
            // A tell that came in while the lock was being released left the
            // flag set and could not start its own loop: pick it up.
            if !slot.refit_again.load(Ordering::SeqCst) {
                return;
            }
            match slot.refit.clone().try_lock_owned() {
                Ok(next) => guard = next,
                Err(_) => return,
            }
        }
    }

    /// Refits a run now (at creation, on its rewarded demonstrations), under its
    /// refit lock.
    pub(super) async fn refit_now(&self, run_id: i64) -> ServiceResult<()> {
        let slot = self.model_based.slot(run_id);
        let _refit = slot.refit.lock().await;
        self.refit_if_due(run_id).await
    }

    /// Refits the kernel of a model-based run when its schedule says so and
    /// snapshots the new state. A refit that fails keeps the previous state
    /// (logged), and the next tell retries.
    async fn refit_if_due(&self, run_id: i64) -> ServiceResult<()> {
        let run = self.run_spec(run_id).await?;
        let Some(hooks) = run.model.clone() else {
            return Ok(());
        };
        // Whether a refit is due needs the state and a count; the observations
        // are read only when it is. A read connection sees every commit before
        // its read began (the tell that scheduled this refit included); a refit
        // from a state that moved meanwhile is refused below and runs again.
        // (A read on the writer, rolled back, would move the store's rollback
        // epoch on every tell and void the cached states and surrogates.)
        let mut conn = self.store.read().await?;
        let (snapshot, state) = self.optimizer_snapshot(&mut conn, run_id).await?;
        let uses_demonstrations = hooks.uses_demonstrations(&state);
        let count = self
            .observation_count(&mut conn, run_id, &run, uses_demonstrations)
            .await?;
        if !hooks.refit_due(&state, count) {
            return Ok(());
        }
        let data = self
            .observations(&mut conn, run_id, &run, uses_demonstrations)
            .await?;
        drop(conn);
        let seed = run.seed;
        let refitted = self
            .on_blocking_pool("a refit", move || {
                hooks.refit(&state, &data.observations, seed)
            })
            .await?;
        let refitted = match refitted {
            Ok(refitted) => refitted,
            Err(e) => {
                tracing::warn!(run_id, error = %e, "refit failed; kept the previous state");
                return Ok(());
            }
        };
        let now = Timestamp::now();
        let mut tx = self.store.begin_run_write(run_id).await?;
        if store::optimizer_states::latest_id(&mut tx, run_id).await? != Some(snapshot) {
            // The state moved while we fitted: fit again on the newest data.
            self.model_based
                .slot(run_id)
                .refit_again
                .store(true, Ordering::SeqCst);
            return Ok(());
        }
        if super::trials::append_snapshot(&mut tx, run_id, &refitted, RunState::Active, now)
            .await?
            .is_none()
        {
            tracing::error!(
                run_id,
                "refit produced a non-finite state; kept the previous one"
            );
            return Ok(());
        }
        tx.commit().await?;
        tracing::info!(run_id, generation = refitted.generation(), "model refitted");
        Ok(())
    }
}

/// A run's rewarded demonstrations as observations, in id order, with their
/// keys (−id). In a latent space a demonstration is its fitted latent point, and
/// demonstrations added after the fit are not in the model.
async fn demonstration_observations(
    conn: &mut store::Connection,
    run: &RunSpec,
) -> ServiceResult<(Vec<i64>, Vec<Observation>)> {
    let mut keys = Vec::new();
    let mut observations = Vec::new();
    for (id, context, weights, reward) in
        store::demonstrations::rewarded_points(&mut *conn, run.task.id).await?
    {
        let x = match &run.space {
            RunSpace::Weights => weights,
            RunSpace::Latent(stored) => match stored.latent_of(id) {
                Some(x) => x.to_vec(),
                None => continue,
            },
        };
        keys.push(-id);
        observations.push(Observation { x, context, reward });
    }
    Ok((keys, observations))
}

#[cfg(test)]
mod tests {
    use super::*;
    use store::trials::{CompletedPoint, CompletedSince};

    fn point(id: i64, at: &str) -> CompletedPoint {
        CompletedPoint {
            id,
            context: vec![0.0],
            latent: None,
            weights: vec![id as f64],
            reward: -1.0,
            completed_at: at.into(),
        }
    }

    fn read(total: usize, points: &[(i64, &str)]) -> CompletedSince {
        CompletedSince {
            total,
            points: points.iter().map(|&(id, at)| point(id, at)).collect(),
        }
    }

    #[test]
    fn told_trials_grow_by_what_was_told_since_the_last() {
        let mut told = ToldTrials::default();
        assert!(told.extend(read(3, &[(1, "a"), (4, "b"), (2, "c")])));
        // A read from "c" returns trial 2 again, then a trial told at "c" with
        // a larger id and a later one.
        assert!(told.extend(read(5, &[(2, "c"), (7, "c"), (3, "d")])));
        assert_eq!(told.keys, [1, 4, 2, 7, 3]);
        let xs: Vec<f64> = told.observations.iter().map(|o| o.x[0]).collect();
        assert_eq!(xs, [1.0, 4.0, 2.0, 7.0, 3.0]);
        assert_eq!(told.last_at, "d");
        assert!(told.extend(read(5, &[(3, "d")])));
        assert_eq!(told.keys.len(), 5);
    }

    #[test]
    fn a_trial_told_out_of_time_order_asks_for_a_full_read() {
        // Told at the last time but with a smaller id than the last one there:
        // a full read sorts it before that one.
        let mut told = ToldTrials::default();
        assert!(told.extend(read(2, &[(1, "a"), (5, "b")])));
        assert!(!told.extend(read(3, &[(5, "b"), (3, "b")])));
        // Told at an earlier time than the last, it is not even returned: the
        // count shows it is missing.
        let mut told = ToldTrials::default();
        assert!(told.extend(read(2, &[(1, "a"), (5, "b")])));
        assert!(!told.extend(read(3, &[(5, "b")])));
    }
}
