//! Use cases of runs: create, summarize, list, policy.

use std::time::{SystemTime, UNIX_EPOCH};

use super::{page, page_bounds, App, FieldErrors, ServiceError, ServiceResult};
use crate::api::ModelStatus;
use crate::api::{Init, NewRun, Page, Policy, Run, Space};
use crate::core::optimizer::{
    self, OptimizerSettings, OptimizerState, SearchBox, SettingError, StartData, StartFrom,
};
use crate::store::{self, runs::RunRecord, to_json};

/// Largest seed: 2^53 − 1, so every client's JSON numbers represent it exactly.
pub const MAX_SEED: u64 = (1 << 53) - 1;
/// Longest lease a run may set, in seconds (one week).
pub const MAX_LEASE_SECONDS: u32 = 7 * 24 * 3600;
/// Half-width, in standard deviations of the fitted latent points per
/// dimension, of a latent run's default search box (mean ± 1 s.d.): a box that
/// does not grow with the number of demonstrations, unlike the points'
/// bounding box (the model summary's `latent_box`), whose extremes do.
pub const LATENT_SEARCH_SPREAD: f64 = 1.0;

/// Parses the `optimizer` object of a run, naming the offending field on error.
fn parse_settings(value: &serde_json::Value) -> ServiceResult<OptimizerSettings> {
    OptimizerSettings::parse(value).map_err(|e| setting_error(&e))
}

/// A core setting error as a validation error on the run's `optimizer` object
/// (or on `init`, which is a field of the run itself).
fn setting_error(error: &SettingError) -> ServiceError {
    let field = match error.field.as_str() {
        "" => "optimizer".to_owned(),
        "init" => "init".to_owned(),
        field => format!("optimizer.{field}"),
    };
    ServiceError::Validation(vec![crate::api::FieldError {
        field,
        message: error.message.clone(),
    }])
}

/// A seed for runs that do not set one: the clock's nanoseconds, within [`MAX_SEED`].
fn fresh_seed() -> u64 {
    let nanos = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64);
    nanos & MAX_SEED
}

impl App {
    /// Creates a run on a task and stores its optimiser's initial state.
    pub async fn create_run(&self, task_id: i64, request: NewRun) -> ServiceResult<Run> {
        let task = self.task(task_id).await?;
        let settings = parse_settings(&request.optimizer)?;
        let mut errors = FieldErrors::default();
        let space = request.space.unwrap_or(Space::Weights);
        let mut latent_model = None;
        if let Space::Latent { model_id } = space {
            match store::models::get(&mut *self.store.read().await?, task_id, model_id).await? {
                None => errors.push(
                    "space.model_id",
                    format!("no model {model_id} of task {task_id}"),
                ),
                Some(model) if model.status != ModelStatus::Ready => {
                    return Err(ServiceError::Conflict(format!(
                        "model {model_id} is {}, not ready",
                        model.status
                    )))
                }
                Some(model) => {
                    super::models::refuse_shared(&model)?;
                    latent_model = Some((model_id, self.stored_model(model_id).await?))
                }
            }
        }
        let seed = request.seed.unwrap_or_else(fresh_seed);
        if seed > MAX_SEED {
            errors.push("seed", format!("must be at most {MAX_SEED}"));
        }
        let lease_seconds = request
            .lease_seconds
            .unwrap_or(self.limits.default_lease_seconds);
        if !(1..=MAX_LEASE_SECONDS).contains(&lease_seconds) {
            errors.push(
                "lease_seconds",
                format!("must be between 1 and {MAX_LEASE_SECONDS}"),
            );
        }
        errors.into_result()?;

        // A latent run searches the latent points' spread box (an explicit
        // `search_box` setting overrides it), starting from the demonstrations'
        // latent points; a weight-space run the task's bounds.
        let bounds = match &latent_model {
            Some((_, stored)) => {
                let (lower, upper) = stored.model.spread_box(LATENT_SEARCH_SPREAD);
                Some(SearchBox { lower, upper })
            }
            None => task.bounds.as_ref().map(|b| SearchBox {
                lower: b.lower.clone(),
                upper: b.upper.clone(),
            }),
        };
        let start_from = request.init.map(|init| match init {
            Init::Demonstrations => StartFrom::Demonstrations,
            Init::Bounds => StartFrom::Bounds,
        });
        let context_box = SearchBox {
            lower: task.context.iter().map(|c| c.lower).collect(),
            upper: task.context.iter().map(|c| c.upper).collect(),
        };
        let demonstrations: Vec<(Vec<f64>, Vec<f64>)> =
            store::demonstrations::all_points(&mut *self.store.read().await?, task_id, i64::MAX)
                .await?
                .into_iter()
                .filter_map(|(id, context, weights)| match &latent_model {
                    Some((_, stored)) => stored.latent_of(id).map(|x| (context, x.to_vec())),
                    None => Some((context, weights)),
                })
                .collect();
        // Refused before anything of the size is allocated; then the start (which
        // may fit the demonstrations) runs on the blocking pool, outside the writer.
        let inputs = StartInputs {
            parameter_dim: match &latent_model {
                Some((_, stored)) => stored.model.latent_dim(),
                None => task.parameter_dim as usize,
            },
            context_dim: task.context.len(),
            bounds,
            context_box,
            demonstrations,
            start_from,
            seed,
        };
        settings
            .check_budget(&inputs.data(), &self.limits.budget)
            .map_err(|e| setting_error(&e))?;
        let start_settings = settings.clone();
        let state = self
            .cancellable_on_blocking_pool("a run's start", move |cancel| {
                let state = OptimizerState::start(&start_settings, &inputs.data());
                cancel.check()?;
                Ok(state)
            })
            .await?
            .map_err(|e| setting_error(&e))?;
        let settings = settings.resolved_by(&state);
        let record = store::runs::NewRunRecord {
            task_id,
            model_id: latent_model.as_ref().map(|(id, _)| *id),
            optimizer_kind: settings.kind().to_owned(),
            settings_json: to_json(&settings.to_json()),
            space_json: to_json(&space),
            seed,
            lease_seconds,
        };
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let run_id = store::runs::insert(&mut tx, &record, now).await?;
        store::optimizer_states::insert(
            &mut tx,
            run_id,
            state.generation(),
            optimizer::STATE_FORMAT_VERSION,
            &to_json(&state),
            now,
        )
        .await?;
        tx.commit().await?;
        tracing::info!(
            task_id,
            run_id,
            optimizer = settings.kind(),
            seed,
            "run created"
        );
        if settings.family() == optimizer::Family::ModelBased {
            // Rewarded demonstrations are observations: fit the model to them
            // before the run is answered, so its first ask uses the fitted one.
            self.refit_now(run_id).await?;
        }
        self.run(run_id).await
    }

    /// The stored run record, or 404.
    pub(super) async fn run_record(&self, run_id: i64) -> ServiceResult<RunRecord> {
        store::runs::get(&mut *self.store.read().await?, run_id)
            .await?
            .ok_or_else(|| ServiceError::NotFound(format!("no run {run_id}")))
    }

    /// The summary of a run.
    pub async fn run(&self, run_id: i64) -> ServiceResult<Run> {
        let record = self.run_record(run_id).await?;
        self.summarize(record).await
    }

    async fn summarize(&self, record: RunRecord) -> ServiceResult<Run> {
        let stats = store::runs::stats(&mut *self.store.read().await?, record.id).await?;
        // Before the state is read: `refit_pending: false` then promises that
        // the state shown is at least as new as every refit that was due.
        let refit_pending = self.model_based.refit_pending(record.id);
        let mut conn = self.store.read().await?;
        let state = self.optimizer_state(&mut conn, record.id).await?;
        let serialize = |value: Result<serde_json::Value, serde_json::Error>| {
            value.map_err(|e| ServiceError::Internal(format!("telemetry does not serialize: {e}")))
        };
        let run = self.run_spec(record.id).await?;
        let telemetry = match (&run.model, state.telemetry()) {
            (Some(hooks), _) => {
                self.model_telemetry(&mut conn, record.id, &run, hooks, &state, refit_pending)
                    .await?
            }
            (None, Some(telemetry)) => serialize(serde_json::to_value(telemetry))?,
            (None, None) => serde_json::json!({}),
        };
        Ok(Run {
            id: record.id,
            task_id: record.task_id,
            optimizer: record.settings,
            space: record.space,
            seed: record.seed,
            lease_seconds: record.lease_seconds,
            state: record.state,
            generation: record.generation,
            trials: stats.counts,
            late_tells: stats.late_tells,
            best_reward: stats.best.map(|b| b.1),
            best_trial_id: stats.best.map(|b| b.0),
            success_rate: stats.success_rate,
            telemetry,
            created_at: record.created_at,
        })
    }

    /// A page of a task's runs.
    pub async fn list_runs(
        &self,
        task_id: i64,
        limit: Option<i64>,
        after: Option<i64>,
    ) -> ServiceResult<Page<Run>> {
        let (after, limit) = page_bounds(limit, after)?;
        self.task(task_id).await?;
        let records =
            store::runs::list(&mut *self.store.read().await?, task_id, after, limit + 1).await?;
        let mut runs = Vec::with_capacity(records.len());
        for record in records {
            runs.push(self.summarize(record).await?);
        }
        Ok(page(runs, limit, |r| r.id))
    }

    /// The run's best motion for `context` (comma-separated values, empty for C = 0):
    /// for `random`, the best completed trial among those nearest to the context.
    pub async fn policy(&self, run_id: i64, context: Option<&str>) -> ServiceResult<Policy> {
        let run = self.run_spec(run_id).await?;
        let task = &run.task;
        let context = parse_context_list(context)?;
        let mut errors = FieldErrors::default();
        errors.context("context", &context, &task.context);
        errors.into_result()?;
        if let Some(hooks) = &run.model {
            let greedy = self.model_greedy(run_id, &run, hooks, &context).await?;
            let (latent, weights) = run.space.weights_of(greedy.x, &context)?;
            let trajectory = self.trajectory_of(task, &weights).await?;
            return Ok(Policy {
                context,
                latent,
                weights,
                trajectory,
                predicted_reward: greedy.mean,
                predicted_std: greedy.std,
                trial_id: None,
                observed_reward: None,
            });
        }
        let mut conn = self.store.read().await?;
        let state = self.optimizer_state(&mut conn, run_id).await?;
        drop(conn);
        if let Some(mean) = state.greedy(&context) {
            let (latent, weights) = run.space.weights_of(mean, &context)?;
            let trajectory = self.trajectory_of(task, &weights).await?;
            return Ok(Policy {
                context,
                latent,
                weights,
                trajectory,
                predicted_reward: None,
                predicted_std: None,
                trial_id: None,
                observed_reward: None,
            });
        }
        let points =
            store::trials::completed_points(&mut *self.store.read().await?, run_id).await?;
        let scale: Vec<f64> = task.context.iter().map(|c| c.upper - c.lower).collect();
        let candidates: Vec<(&[f64], f64)> = points
            .iter()
            .map(|p| (p.context.as_slice(), p.reward))
            .collect();
        let best = optimizer::best_at_nearest_context(&candidates, &context, &scale)
            .map(|i| &points[i])
            .ok_or_else(|| {
                ServiceError::Conflict(format!("run {run_id} has no completed trials yet"))
            })?;
        let trajectory = self.trajectory_of(task, &best.weights).await?;
        Ok(Policy {
            context,
            latent: best.latent.clone(),
            weights: best.weights.clone(),
            trajectory,
            predicted_reward: None,
            predicted_std: None,
            trial_id: Some(best.id),
            observed_reward: Some(best.reward),
        })
    }
}

/// Parses `c1,c2,...` into finite numbers (`None` or empty text is the empty context).
fn parse_context_list(text: Option<&str>) -> ServiceResult<Vec<f64>> {
    let text = text.unwrap_or("").trim();
    if text.is_empty() {
        return Ok(Vec::new());
    }
    let mut errors = FieldErrors::default();
    let values: Vec<f64> = text
        .split(',')
        .enumerate()
        .map(|(i, part)| match part.trim().parse::<f64>() {
            Ok(v) if v.is_finite() => v,
            _ => {
                errors.push(
                    format!("context[{i}]"),
                    format!("{part:?} is not a finite number"),
                );
                0.0
            }
        })
        .collect();
    errors.into_result()?;
    Ok(values)
}

/// What a run's start reads, owned so that the start can move to the blocking pool.
struct StartInputs {
    parameter_dim: usize,
    context_dim: usize,
    bounds: Option<SearchBox>,
    context_box: SearchBox,
    demonstrations: Vec<(Vec<f64>, Vec<f64>)>,
    start_from: Option<StartFrom>,
    seed: u64,
}

impl StartInputs {
    fn data(&self) -> StartData<'_> {
        StartData {
            parameter_dim: self.parameter_dim,
            context_dim: self.context_dim,
            bounds: self.bounds.as_ref(),
            context_box: &self.context_box,
            demonstrations: &self.demonstrations,
            start_from: self.start_from,
            seed: self.seed,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn context_lists_parse_and_reject_non_finite_values() {
        assert_eq!(parse_context_list(None).unwrap(), Vec::<f64>::new());
        assert_eq!(
            parse_context_list(Some("0.5, -1e-3")).unwrap(),
            vec![0.5, -1e-3]
        );
        for bad in ["nan", "1,inf", "x", "1,,2"] {
            assert!(parse_context_list(Some(bad)).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_optimizers_doc_names_every_kind() {
        let doc = include_str!("../../docs/OPTIMIZERS.md");
        for name in optimizer::optimizer_kind_names() {
            assert!(
                doc.contains(&format!("`{name}`")),
                "docs/OPTIMIZERS.md omits {name}"
            );
        }
    }

    #[test]
    fn settings_errors_name_the_optimizer_field() {
        let err = parse_settings(&serde_json::json!({"kind": "random", "epsilon": 1})).unwrap_err();
        let ServiceError::Validation(errors) = err else {
            panic!("validation error expected")
        };
        assert_eq!(errors[0].field, "optimizer.epsilon", "{errors:?}");
        assert!(errors[0].message.contains("epsilon"), "{errors:?}");
    }
}
