//! The service side of `bo-ucb`: the surrogate's data comes from the database
//! (rewarded demonstrations, completed trials in tell order, pending trials), the
//! GP is cached per run and extended row by row as tells arrive, and kernel
//! refits run after the tell's commit on the blocking pool.
//!
//! Asks run inside the writer transaction, so two concurrent asks are serialized
//! and the second sees the first's lease as a pending point: concurrent workers
//! get distinct suggestions (kriging believer).

use std::sync::Arc;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::spaces::RunSpace;
use super::{App, RunSpec, ServiceError, ServiceResult};
use crate::api::RunState;
use crate::core::bo_ucb::{AskReport, BoUcbState, Greedy, Observation, Pending};
use crate::core::gp::GaussianProcess;
use crate::core::optimizer::{self, OptimizerState};
use crate::store::{self, Timestamp};

/// Stream of the policy query's RNG (asks use their trial number ≥ 1).
const POLICY_STREAM: u64 = 0;

/// A run's surrogate built on the observations with these keys, for one state.
#[derive(Debug)]
pub(super) struct CachedSurrogate {
    /// The optimiser state (one snapshot) the GP was built with.
    state: Arc<OptimizerState>,
    /// Keys of the observations in order: −id for demonstrations, id for trials.
    keys: Vec<i64>,
    /// The GP on those observations (`None` without observations).
    gp: Option<GaussianProcess>,
}

/// The surrogate's observations and their keys.
struct Data {
    observations: Vec<Observation>,
    keys: Vec<i64>,
    /// Completed trials among them.
    completed: usize,
}

impl App {
    /// Reads a run's observations: rewarded demonstrations (if the settings use
    /// them) in id order, then completed trials in tell order.
    async fn observations(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        run: &RunSpec,
        state: &BoUcbState,
    ) -> ServiceResult<Data> {
        let mut observations = Vec::new();
        let mut keys = Vec::new();
        if state.settings.demonstrations {
            for (id, context, weights, reward) in
                store::demonstrations::rewarded_points(&mut *conn, run.task.id).await?
            {
                // In a latent space a demonstration is its fitted latent point
                // (demonstrations added after the fit are not in the model).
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
        }
        let demonstrations = observations.len();
        for point in store::trials::completed_points(&mut *conn, run_id).await? {
            keys.push(point.id);
            observations.push(Observation {
                x: point.latent.unwrap_or(point.weights),
                context: point.context,
                reward: point.reward,
            });
        }
        Ok(Data {
            completed: observations.len() - demonstrations,
            observations,
            keys,
        })
    }

    /// The GP on `data` for `state`: the cached one when it was built for the same
    /// state on a prefix of the same observations (extended by the new rows), else
    /// a new one. The result replaces the cache entry.
    fn surrogate(
        &self,
        run_id: i64,
        state: &Arc<OptimizerState>,
        bo: &BoUcbState,
        data: &Data,
    ) -> ServiceResult<Option<GaussianProcess>> {
        let cached = self
            .surrogates
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&run_id);
        let reusable = cached.filter(|c| {
            Arc::ptr_eq(&c.state, state)
                && c.keys.len() <= data.keys.len()
                && c.keys[..] == data.keys[..c.keys.len()]
        });
        let gp = match reusable {
            Some(CachedSurrogate {
                gp: Some(mut gp),
                keys,
                ..
            }) => {
                bo.extend(&mut gp, &data.observations[keys.len()..])
                    .map_err(|e| surrogate_error(run_id, e))?;
                Some(gp)
            }
            _ => bo
                .surrogate(&data.observations)
                .map_err(|e| surrogate_error(run_id, e))?,
        };
        self.surrogates
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(
                run_id,
                CachedSurrogate {
                    state: state.clone(),
                    keys: data.keys.clone(),
                    gp: gp.clone(),
                },
            );
        Ok(gp)
    }

    /// The next point of a `bo-ucb` run at `context`, decided inside the ask's
    /// write transaction (`conn`) for trial `number`.
    pub(super) async fn suggest(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        run: &RunSpec,
        state: &Arc<OptimizerState>,
        number: i64,
        context: &[f64],
    ) -> ServiceResult<Vec<f64>> {
        let OptimizerState::BoUcb(bo) = state.as_ref() else {
            return Err(ServiceError::Internal(format!(
                "run {run_id} is not bo-ucb"
            )));
        };
        let data = self.observations(&mut *conn, run_id, run, bo).await?;
        let pending: Vec<Pending> = store::trials::pending_points(&mut *conn, run_id)
            .await?
            .into_iter()
            .map(|p| Pending {
                x: p.latent.unwrap_or(p.weights),
                context: p.context,
            })
            .collect();
        let gp = self.surrogate(run_id, state, bo, &data)?;
        let first = data.completed == 0 && pending.is_empty();
        let mut rng = ChaCha8Rng::seed_from_u64(run.seed);
        rng.set_stream(number as u64);
        let (x, report) = bo
            .suggest(
                gp.as_ref(),
                &data.observations,
                &pending,
                context,
                first,
                &mut rng,
            )
            .map_err(|e| ServiceError::Internal(format!("run {run_id} cannot suggest: {e}")))?;
        tracing::debug!(
            run_id,
            chosen_by = %report.chosen_by,
            milliseconds = report.milliseconds,
            "bo-ucb suggestion"
        );
        self.last_asks
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(run_id, report);
        Ok(x)
    }

    /// How many observations a `bo-ucb` run's surrogate has.
    pub(super) async fn bo_observation_count(
        &self,
        conn: &mut store::Connection,
        run_id: i64,
        run: &RunSpec,
        state: &BoUcbState,
    ) -> ServiceResult<usize> {
        Ok(self
            .observations(conn, run_id, run, state)
            .await?
            .observations
            .len())
    }

    /// Telemetry of the last ask of a run served by this process, if any.
    pub(super) fn last_ask(&self, run_id: i64) -> Option<AskReport> {
        self.last_asks
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&run_id)
            .cloned()
    }

    /// The `bo-ucb` policy at `context`: the posterior mean's argmax.
    pub(super) async fn greedy_bo(
        &self,
        run_id: i64,
        run: &RunSpec,
        state: &Arc<OptimizerState>,
        context: &[f64],
    ) -> ServiceResult<Greedy> {
        let OptimizerState::BoUcb(bo) = state.as_ref() else {
            return Err(ServiceError::Internal(format!(
                "run {run_id} is not bo-ucb"
            )));
        };
        let mut conn = self.store.read().await?;
        let data = self.observations(&mut conn, run_id, run, bo).await?;
        drop(conn);
        let gp = self.surrogate(run_id, state, bo, &data)?;
        let mut rng = ChaCha8Rng::seed_from_u64(run.seed);
        rng.set_stream(POLICY_STREAM);
        bo.greedy(gp.as_ref(), &data.observations, context, &mut rng)
            .map_err(|e| {
                ServiceError::Internal(format!("run {run_id} cannot answer its policy: {e}"))
            })
    }

    /// After a tell of a `bo-ucb` run: refits the kernel when the schedule says so
    /// and snapshots the new state. The tell is already committed; a refit that
    /// fails keeps the previous kernel (logged), and the next tell retries.
    pub(super) async fn refit_if_due(&self, run_id: i64) -> ServiceResult<()> {
        let run = self.run_spec(run_id).await?;
        let _serial = self.refit_lock.lock().await;
        let mut conn = self.store.read().await?;
        let (snapshot, state) = self.optimizer_snapshot(&mut conn, run_id).await?;
        let OptimizerState::BoUcb(bo) = state.as_ref() else {
            return Ok(());
        };
        let data = self.observations(&mut conn, run_id, &run, bo).await?;
        drop(conn);
        if !bo.refit_due(data.observations.len()) {
            return Ok(());
        }
        let mut refitted = bo.clone();
        let seed = run.seed;
        let refitted = tokio::task::spawn_blocking(move || {
            refitted.refit(&data.observations, seed).map(|()| refitted)
        })
        .await
        .map_err(|e| ServiceError::Internal(format!("the refit of run {run_id} panicked: {e}")))?;
        let refitted = match refitted {
            Ok(refitted) => OptimizerState::BoUcb(refitted),
            Err(e) => {
                tracing::warn!(run_id, error = %e, "bo-ucb refit failed; kept the previous kernel");
                return Ok(());
            }
        };
        let Some(json) = super::trials::finite_snapshot(&refitted) else {
            tracing::error!(
                run_id,
                "bo-ucb refit produced a non-finite state; kept the previous one"
            );
            return Ok(());
        };
        let now = Timestamp::now();
        let mut tx = self.store.begin_write().await?;
        if store::optimizer_states::latest_id(&mut tx, run_id).await? != Some(snapshot) {
            // Another refit got there first; its state stands.
            return Ok(());
        }
        let generation = refitted.generation();
        store::optimizer_states::insert(
            &mut tx,
            run_id,
            generation,
            optimizer::STATE_FORMAT_VERSION,
            &json,
            now,
        )
        .await?;
        store::runs::set_progress(&mut tx, run_id, generation, RunState::Active).await?;
        tx.commit().await?;
        tracing::info!(run_id, generation, "bo-ucb kernel refitted");
        Ok(())
    }
}

fn surrogate_error(run_id: i64, error: impl std::fmt::Display) -> ServiceError {
    ServiceError::Internal(format!("run {run_id} cannot build its surrogate: {error}"))
}
