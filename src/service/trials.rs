//! Use cases of the trial lifecycle: ask, tell, fail, heartbeat, expiry.
//!
//! States: `leased` → `completed` | `failed` | `expired`, and `expired` →
//! `completed` (a late tell, flagged) | `failed`. Every transition is one
//! transaction that writes the trial and one `trial_events` row.

use std::sync::Arc;

use super::metrics::TrialEvent;
use super::{page, page_bounds, App, FieldErrors, ServiceError, ServiceResult};
use crate::api::{AskRequest, FailRequest, Lease, Page, TellRequest, Trial};
use crate::api::{RunState, TrialState};
use crate::core::es::{Sample, SamplePool};
use crate::core::optimizer::{self, OptimizerState};
use crate::store::trials::SampleSelection;
use crate::store::{self, trials::Outcome, Timestamp};

use super::RunSpec;

/// Longest worker name.
pub const MAX_WORKER_CHARS: usize = 200;
/// Longest fail reason.
pub const MAX_REASON_CHARS: usize = 2000;

impl App {
    /// Leases a new trial of a run for a context.
    pub async fn ask(&self, run_id: i64, request: AskRequest) -> ServiceResult<Trial> {
        let run = self.run_spec(run_id).await?;
        let task = &run.task;
        let mut errors = FieldErrors::default();
        errors.context("context", &request.context, &task.context);
        errors.text("worker", request.worker.as_deref(), MAX_WORKER_CHARS);
        errors.into_result()?;

        // A model-based ask decides outside the write transaction, holding its
        // run's ask lock until the lease is committed; a sampling ask draws inside
        // it (a draw is a few microseconds). The ask lock is per process: on a
        // database several instances share, another instance may lease a trial of
        // the run while this one computes, so the proposal is checked against the
        // run's next trial number under the writer and computed again on the newer
        // pending trials when that number was taken. Every round has a winner, and
        // the request timeout bounds how long one ask keeps losing.
        let (now, trial_id, record) = loop {
            let model_proposal = match &run.model {
                Some(hooks) => Some(
                    self.model_ask(run_id, &run, hooks, &request.context)
                        .await?,
                ),
                None => None,
            };
            let mut tx = self.store.begin_run_write(run_id).await?;
            let now = tx.now();
            // Under the writer, which every rollback holds: none can come
            // between this and the snapshot id's read (see `snapshot_state`).
            let epoch = self.store.rollback_epoch();
            // A sampling ask first draws at the position this process's last
            // ask of the run left, if it still has that snapshot's state, and
            // its insert checks that position; when it moved, nothing is
            // written and the ask reads the position.
            let mut guess = match model_proposal {
                None => self.guessed_ask(run_id, epoch),
                Some(_) => None,
            };
            let leased = loop {
                let guessed = guess.take();
                let (position, proposal) = match &guessed {
                    Some((position, state)) => (
                        *position,
                        sample(state, run_id, &run, position.number, &request)?,
                    ),
                    None => {
                        let read = store::trials::ask_position(&mut tx, run_id).await?;
                        match &model_proposal {
                            Some(model) if model.number != read.number => break None,
                            Some(model) => {
                                let proposal = optimizer::Proposal {
                                    weights: model.x.clone(),
                                    generation: model.generation,
                                };
                                (read, proposal)
                            }
                            None => {
                                let (_, state) = self
                                    .snapshot_state(&mut tx, run_id, read.snapshot, epoch)
                                    .await?;
                                (read, sample(&state, run_id, &run, read.number, &request)?)
                            }
                        }
                    }
                };
                let record = trial_record(run_id, &run, &request, position.number, proposal, now)?;
                let trial_id = match (guessed, position.snapshot) {
                    (Some(_), Some(snapshot)) => {
                        match store::trials::insert_leased_at(&mut tx, &record, snapshot, now)
                            .await?
                        {
                            Some(trial_id) => trial_id,
                            None => {
                                self.missed_ask_guess(run_id);
                                continue;
                            }
                        }
                    }
                    _ => store::trials::insert_leased(&mut tx, &record, now).await?,
                };
                break Some((trial_id, record, position));
            };
            let Some((trial_id, record, position)) = leased else {
                tracing::debug!(run_id, "another instance leased first; asking again");
                continue;
            };
            // Before the commit, so the next ask of this group sees it too; a
            // rollback leaves it stale, and the next insert's check then fails.
            self.expect_number(run_id, position.number + 1, epoch);
            tx.commit().await?;
            drop(model_proposal);
            break (now, trial_id, record);
        };
        let number = record.number;
        let mut trial = Trial {
            id: trial_id,
            run_id,
            number,
            state: TrialState::Leased,
            context: record.context,
            latent: record.latent,
            weights: record.weights,
            trajectory: None,
            generation: record.generation,
            worker: record.worker,
            lease_expires_at: record.lease_expires_at.to_text(),
            reward: None,
            success: None,
            metadata: None,
            late: false,
            fail_reason: None,
            created_at: now.to_text(),
            completed_at: None,
        };
        self.metrics.record_trials(TrialEvent::Asked, 1);
        tracing::debug!(run_id, trial_id, number, "trial leased");
        if request.include_trajectory {
            trial.trajectory = self.trajectory_of(task, &trial.weights).await?;
        }
        Ok(trial)
    }

    /// Records the reward of a trial. Repeating the same tell returns the stored
    /// trial; a different tell of a finished trial is a conflict.
    pub async fn tell(
        &self,
        run_id: i64,
        trial_id: i64,
        request: TellRequest,
    ) -> ServiceResult<Trial> {
        if !request.reward.is_finite() {
            let mut errors = FieldErrors::default();
            errors.push("reward", "must be a finite number");
            errors.into_result()?;
        }
        let run = self.run_spec(run_id).await?;
        let mut tx = self.store.begin_run_write(run_id).await?;
        // Taken under the writer (on PostgreSQL the database's clock as the
        // write lock was taken), so completion times follow commit order to
        // the millisecond. Two commits in one millisecond stamp the same time,
        // and a reader's (completed_at, id) cursor can then skip the later
        // trial when its id is the smaller: the told-trials cache of
        // model-based runs checks a count for that; the learning curve does not.
        let now = tx.now();
        let epoch = self.store.rollback_epoch();
        if let Some(told) = self
            .tell_live_lease(&mut tx, run_id, trial_id, &request, now, epoch)
            .await?
        {
            tx.commit().await?;
            return Ok(self.told(run_id, &run, told));
        }
        let (trial, snapshot) = store::trials::get_with_snapshot(&mut tx, run_id, trial_id)
            .await?
            .ok_or_else(|| no_trial(run_id, trial_id))?;
        let (_, state) = self
            .snapshot_state(&mut tx, run_id, snapshot, epoch)
            .await?;
        if let Some(message) = state.reward_error(request.reward) {
            let mut errors = FieldErrors::default();
            errors.push("reward", message);
            errors.into_result()?;
        }
        match trial.state {
            TrialState::Completed => {
                let same = trial.reward == Some(request.reward)
                    && trial.success == request.success
                    && trial.metadata == request.metadata;
                return if same {
                    Ok(trial)
                } else {
                    Err(ServiceError::Conflict(format!(
                        "trial {trial_id} was already told a different result"
                    )))
                };
            }
            TrialState::Failed => {
                return Err(ServiceError::Conflict(format!(
                    "trial {trial_id} was failed and cannot be told"
                )))
            }
            TrialState::Leased | TrialState::Expired => {}
        }
        let late = trial.state == TrialState::Expired || lease_lapsed(&trial, now);
        let outcome = Outcome::Completed {
            reward: request.reward,
            success: request.success,
            metadata: request.metadata.as_ref(),
            late,
        };
        store::trials::transition(&mut tx, trial_id, trial.state, &outcome, now).await?;
        update_if_due(self, &mut tx, run_id, &state, None, now).await?;
        tx.commit().await?;
        let told = Trial {
            state: TrialState::Completed,
            reward: Some(request.reward),
            success: request.success,
            metadata: request.metadata,
            late,
            completed_at: Some(now.to_text()),
            ..trial
        };
        Ok(self.told(run_id, &run, told))
    }

    /// A tell of a trial whose lease is live at `now`, written in the statement
    /// that checks it ([`store::trials::complete_leased`]), on the run's
    /// snapshot this process cached (whose state judges the reward); the
    /// completed trial, with the run's update done if due. `None`, with
    /// nothing written, when this process has no such snapshot, its state
    /// refuses the reward, or a check fails: the caller then reads the trial.
    async fn tell_live_lease(
        &self,
        tx: &mut store::Connection,
        run_id: i64,
        trial_id: i64,
        request: &TellRequest,
        now: Timestamp,
        epoch: u64,
    ) -> ServiceResult<Option<Trial>> {
        let Some((snapshot, state)) = self.newest_cached_state(run_id, epoch) else {
            return Ok(None);
        };
        if state.reward_error(request.reward).is_some() {
            return Ok(None);
        }
        let tell = store::trials::LeasedTell {
            run_id,
            trial_id,
            snapshot,
            // Counted only where an update waits for the generation's tells.
            generation: state.update_rule().map(|_| state.generation()),
            reward: request.reward,
            success: request.success,
            metadata: request.metadata.as_ref(),
        };
        let Some(completion) = store::trials::complete_leased(tx, &tell, now).await? else {
            return Ok(None);
        };
        let told = completion.completed_in_generation;
        update_if_due(self, tx, run_id, &state, told, now).await?;
        Ok(Some(completion.trial))
    }

    /// What follows a committed tell: the refit of a model-based run, the
    /// metrics and the log; returns the told trial.
    fn told(&self, run_id: i64, run: &RunSpec, told: Trial) -> Trial {
        if run.model.is_some() {
            self.schedule_refit(run_id);
        }
        self.metrics.record_trials(
            if told.late {
                TrialEvent::ToldLate
            } else {
                TrialEvent::Told
            },
            1,
        );
        tracing::debug!(
            run_id,
            trial_id = told.id,
            reward = told.reward,
            late = told.late,
            "trial told"
        );
        told
    }

    /// Marks a trial failed; the optimiser skips it.
    pub async fn fail(
        &self,
        run_id: i64,
        trial_id: i64,
        request: FailRequest,
    ) -> ServiceResult<Trial> {
        let mut errors = FieldErrors::default();
        if request.reason.trim().is_empty() {
            errors.push("reason", "must not be empty");
        }
        errors.text("reason", Some(&request.reason), MAX_REASON_CHARS);
        errors.into_result()?;
        self.run_spec(run_id).await?;
        let mut tx = self.store.begin_run_write(run_id).await?;
        let now = tx.now();
        let trial = self.trial_in(&mut tx, run_id, trial_id).await?;
        match trial.state {
            TrialState::Failed if trial.fail_reason.as_deref() == Some(request.reason.as_str()) => {
                return Ok(trial)
            }
            TrialState::Failed | TrialState::Completed => {
                return Err(ServiceError::Conflict(format!(
                    "trial {trial_id} is already {}",
                    trial.state
                )))
            }
            TrialState::Leased | TrialState::Expired => {}
        }
        let outcome = Outcome::Failed {
            reason: &request.reason,
        };
        store::trials::transition(&mut tx, trial_id, trial.state, &outcome, now).await?;
        let failed = self.trial_in(&mut tx, run_id, trial_id).await?;
        tx.commit().await?;
        self.metrics.record_trials(TrialEvent::Failed, 1);
        Ok(failed)
    }

    /// Extends the lease of a leased trial by the run's lease length.
    pub async fn heartbeat(&self, run_id: i64, trial_id: i64) -> ServiceResult<Lease> {
        let run = self.run_spec(run_id).await?;
        let mut tx = self.store.begin_run_write(run_id).await?;
        let now = tx.now();
        let trial = self.trial_in(&mut tx, run_id, trial_id).await?;
        if trial.state != TrialState::Leased || lease_lapsed(&trial, now) {
            return Err(ServiceError::Conflict(format!(
                "trial {trial_id} holds no live lease (it is {}); a tell is still accepted and flagged late",
                if trial.state == TrialState::Leased { TrialState::Expired } else { trial.state }
            )));
        }
        let until = now.plus_seconds(i64::from(run.lease_seconds));
        store::trials::extend_lease(&mut tx, trial_id, until).await?;
        tx.commit().await?;
        Ok(Lease {
            lease_expires_at: until.to_text(),
        })
    }

    /// One trial, optionally with its decoded trajectory.
    pub async fn trial(
        &self,
        run_id: i64,
        trial_id: i64,
        include_trajectory: bool,
    ) -> ServiceResult<Trial> {
        let run = self.run_spec(run_id).await?;
        let mut trial = store::trials::get(&mut *self.store.read().await?, run_id, trial_id)
            .await?
            .ok_or_else(|| no_trial(run_id, trial_id))?;
        if include_trajectory {
            trial.trajectory = self.trajectory_of(&run.task, &trial.weights).await?;
        }
        Ok(trial)
    }

    /// A page of a run's trials, optionally of one state.
    pub async fn list_trials(
        &self,
        run_id: i64,
        state: Option<TrialState>,
        limit: Option<i64>,
        after: Option<i64>,
    ) -> ServiceResult<Page<Trial>> {
        let (after, limit) = page_bounds(limit, after)?;
        self.run_spec(run_id).await?;
        let items = store::trials::list(
            &mut *self.store.read().await?,
            run_id,
            state,
            after,
            limit + 1,
        )
        .await?;
        Ok(page(items, limit, |t| t.id))
    }

    /// Expires every lapsed lease (the reaper calls this periodically); returns how many.
    pub async fn expire_lapsed_leases(&self) -> ServiceResult<u64> {
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let expired = store::trials::expire_lapsed(&mut tx, now).await?;
        tx.commit().await?;
        self.metrics.record_reaper_pass();
        if expired > 0 {
            self.metrics.record_trials(TrialEvent::Expired, expired);
            tracing::info!(expired, "lapsed leases expired");
        }
        Ok(expired)
    }

    /// Refreshes the database's planner statistics of the trials table when
    /// enough of it changed (the reaper calls this; see
    /// [`store::Store::refresh_statistics`]).
    pub async fn refresh_statistics(&self) -> ServiceResult<()> {
        self.store.refresh_statistics().await?;
        Ok(())
    }

    async fn trial_in(
        &self,
        tx: &mut store::Connection,
        run_id: i64,
        trial_id: i64,
    ) -> ServiceResult<Trial> {
        store::trials::get(tx, run_id, trial_id)
            .await?
            .ok_or_else(|| no_trial(run_id, trial_id))
    }
}

/// The error for a trial id the run does not have.
fn no_trial(run_id: i64, trial_id: i64) -> ServiceError {
    ServiceError::NotFound(format!("no trial {trial_id} in run {run_id}"))
}

/// True when the trial's lease ended before `now`.
/// A sampling optimiser's proposal for ask `number` of the run, from `state`.
fn sample(
    state: &OptimizerState,
    run_id: i64,
    run: &RunSpec,
    number: i64,
    request: &AskRequest,
) -> ServiceResult<optimizer::Proposal> {
    state
        .ask(run.seed, number as u64, &request.context)
        .map_err(|e| ServiceError::Internal(format!("run {run_id} cannot sample: {e}")))
}

/// The leased trial of ask `number` for `proposal`, in the run's space;
/// non-finite weights are an internal error.
fn trial_record(
    run_id: i64,
    run: &RunSpec,
    request: &AskRequest,
    number: i64,
    proposal: optimizer::Proposal,
    now: Timestamp,
) -> ServiceResult<store::trials::NewTrialRecord> {
    let (latent, weights) = run.space.weights_of(proposal.weights, &request.context)?;
    if weights
        .iter()
        .chain(latent.iter().flatten())
        .any(|w| !w.is_finite())
    {
        return Err(ServiceError::Internal(format!(
            "run {run_id} proposed non-finite weights"
        )));
    }
    Ok(store::trials::NewTrialRecord {
        run_id,
        number,
        context: request.context.clone(),
        latent,
        weights,
        generation: proposal.generation,
        worker: request.worker.clone(),
        lease_expires_at: now.plus_seconds(i64::from(run.lease_seconds)),
    })
}

fn lease_lapsed(trial: &Trial, now: Timestamp) -> bool {
    Timestamp::parse(&trial.lease_expires_at).is_some_and(|end| end < now)
}

/// Appends `state` as the run's newest snapshot and records its generation and
/// `run_state`; returns the snapshot's id, or `None`, with nothing written,
/// when the state holds a non-finite number (see [`finite_snapshot`]).
pub(super) async fn append_snapshot(
    tx: &mut store::Connection,
    run_id: i64,
    state: &OptimizerState,
    run_state: RunState,
    now: Timestamp,
) -> ServiceResult<Option<i64>> {
    let Some(json) = finite_snapshot(state) else {
        return Ok(None);
    };
    let generation = state.generation();
    let snapshot = store::optimizer_states::insert(
        tx,
        run_id,
        generation,
        optimizer::STATE_FORMAT_VERSION,
        &json,
        now,
    )
    .await?;
    store::runs::set_progress(tx, run_id, generation, run_state).await?;
    Ok(Some(snapshot))
}

/// The state as JSON, or `None` when it holds a non-finite number: serde_json
/// writes NaN and ±inf as `null`, which no number field reads back, so a state
/// that does not survive the round trip is refused instead of stored.
fn finite_snapshot(state: &OptimizerState) -> Option<String> {
    let json = store::to_json(state);
    serde_json::from_str::<OptimizerState>(&json)
        .ok()
        .map(|_| json)
}

/// Runs the optimiser's update when the current generation has enough tells,
/// in the caller's transaction, and snapshots the new state. `current` is the
/// run's newest state, read in that transaction; `told`, the run's completed
/// trials of its generation when the caller counted them already. The samples come from the
/// trials table, the source of truth, so a crash between tell and update
/// cannot lose or double-count one.
async fn update_if_due(
    app: &App,
    tx: &mut store::Connection,
    run_id: i64,
    current: &OptimizerState,
    told: Option<usize>,
    now: Timestamp,
) -> ServiceResult<()> {
    let Some(rule) = current.update_rule() else {
        return Ok(());
    };
    let generation = current.generation();
    let told = match told {
        Some(told) => told,
        None => store::trials::count_completed_in_generation(tx, run_id, generation).await?,
    };
    if told < rule.samples_needed {
        return Ok(());
    }
    let selection = match rule.pool {
        SamplePool::CurrentGeneration => SampleSelection::Generation {
            generation,
            limit: rule.samples_needed,
        },
        SamplePool::Recent(limit) => SampleSelection::Recent { limit },
        SamplePool::Best(limit) => SampleSelection::Best { limit },
    };
    let samples: Vec<Sample> = store::trials::samples(tx, run_id, selection)
        .await?
        .into_iter()
        .map(|(context, theta, reward, generation)| Sample {
            context,
            theta,
            reward,
            generation,
        })
        .collect();
    let mut state = current.clone();
    let (state, telemetry) = app
        .cancellable_on_blocking_pool("an update", move |cancel| {
            let telemetry = state.update(&samples, cancel)?.unwrap_or_default();
            Ok((state, telemetry))
        })
        .await?;
    let run_state = if telemetry.converged.is_some() {
        RunState::Converged
    } else {
        RunState::Active
    };
    let Some(snapshot) = append_snapshot(tx, run_id, &state, run_state, now).await? else {
        // Keep the previous snapshot: the tell itself is still committed, and the
        // next tell of this generation retries the update.
        tracing::error!(
            run_id,
            generation,
            "optimiser update produced non-finite state; kept the previous state"
        );
        return Ok(());
    };
    tracing::info!(
        run_id,
        generation = state.generation(),
        kl = telemetry.kl,
        converged = telemetry.converged.as_deref(),
        kept_old_policy = telemetry.kept_old_policy.as_deref(),
        "optimiser updated"
    );
    // Under the writer: a rollback of this group moves the epoch after this.
    let epoch = app.store.rollback_epoch();
    app.cache_state(run_id, snapshot, epoch, Arc::new(state));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::optimizer::{RandomState, SearchBox};

    #[test]
    fn non_finite_states_are_not_snapshotted() {
        let state = |upper: f64| {
            OptimizerState::Random(RandomState {
                search_box: SearchBox {
                    lower: vec![0.0],
                    upper: vec![upper],
                },
            })
        };
        assert!(finite_snapshot(&state(1.0)).is_some());
        assert!(finite_snapshot(&state(f64::NAN)).is_none());
        assert!(finite_snapshot(&state(f64::INFINITY)).is_none());
    }
}
