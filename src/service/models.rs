//! Use cases of latent models: create (fit in the background), read, decode.
//! Everything kind-specific — settings, fit, decode, the summary's relevance —
//! is asked of the core's registered kind ([`crate::core::latent::LatentKind`]).
//!
//! `POST .../models` validates, stores a `queued` row carrying everything its fit
//! reads ([`FitPlan`]: margin, seed, the demonstration set as of now) and returns
//! at once; the fit worker of any instance on the database claims the row
//! (`super::fit_queue`), reads the fit's data back from the plan and runs the fit on
//! the blocking pool, off the async runtime. Progress (iterations,
//! log-likelihood) lives in the fitting instance's memory and shows in its `GET`
//! while fitting; the outcome — `ready` with the fitted state, or `failed` with
//! the reason — is one write, made only while the instance holds the fit's lease.
//! A fit whose instance was killed goes back to the queue when its lease lapses
//! (on SQLite at the next start); a graceful shutdown stops the fits in flight
//! after their current iteration or epoch and gives them back ([`App::stop_fits`]).

use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use super::fit_queue::{FitEnd, FitStop};
use super::{motion, page, page_bounds, App, FieldErrors, ServiceError, ServiceResult};
use crate::api::ModelStatus;
use crate::api::{
    Bounds, DecodeRequest, Decoded, EncodeRequest, Encoded, Encoding, Model, ModelSummary,
    NewModel, Page, SpectrumSummary, Task,
};
use crate::core::latent::{
    resample_trajectory, FitShape, FitStep, LatentError, LatentKind, LatentModel, ModelSettings,
    TrajectoryData, STATE_FORMAT_VERSION,
};
use crate::store::{self, models::FittedModel, to_json};

/// Default widening of the summary's latent box: 10 % of the fitted points' extent.
pub const DEFAULT_MARGIN: f64 = 0.10;

/// What a ready model stores: the core's fitted model and its summary.
#[derive(Debug, Serialize, Deserialize)]
pub(super) struct StoredModel {
    /// The fitted latent model.
    pub model: LatentModel,
    /// Fit quality and the latent points' bounding box.
    pub summary: ModelSummary,
    /// Ids of the fitted demonstrations, in the order of the latent points.
    pub demonstration_ids: Vec<i64>,
    /// The source task and demonstrations a `shared-gplvm` model pairs the
    /// fitted demonstrations with (absent for the other kinds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pairing: Option<Pairing>,
}

/// What a `shared-gplvm` model learnt from besides its task's demonstrations.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct Pairing {
    /// The task of the source view (view 0).
    pub source_task: i64,
    /// The source demonstration of each fitted demonstration, in the same order.
    pub source_demonstration_ids: Vec<i64>,
    /// Weights of the source task (the source view's width).
    pub source_dim: usize,
}

impl StoredModel {
    /// The fitted latent point of demonstration `id`, if the model was fitted on it.
    pub fn latent_of(&self, id: i64) -> Option<&[f64]> {
        let index = self.demonstration_ids.iter().position(|d| *d == id)?;
        self.model.latent_points().get(index).map(Vec::as_slice)
    }
}

/// Progress of a fit in flight, as `GET` reports it.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct FitProgress {
    /// Optimiser iterations so far.
    pub iterations: i64,
    /// Current log-likelihood (−loss for `vtae`).
    pub log_likelihood: Option<f64>,
    /// The `vtae` KL term of the last epoch.
    pub kl: Option<f64>,
}

/// What a queued model's fit reads besides its kind's settings, fixed when it
/// was queued (stored in `models.fit_json`), so that any instance fits it to
/// the same result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(super) struct FitPlan {
    /// Widening of the summary's latent box.
    pub margin: f64,
    /// The fit's seed.
    pub seed: u64,
    /// The task's demonstrations with ids up to this one are the fitted set.
    pub demonstrations_through: i64,
    /// The source task of a `shared-gplvm` model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub source_task: Option<i64>,
    /// The ready `shared-gplvm` model a transfer starts from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transfer_from: Option<i64>,
}

impl App {
    /// Stops the fits at shutdown: fits in flight stop after their current
    /// iteration or epoch and go back to the queue, queued ones are left for
    /// another instance or the next start. Returns once every fit slot is free,
    /// so no fit writes after the store closes.
    pub async fn stop_fits(&self) {
        self.stop_fits.cancel();
        self.wake_fit_worker();
        let slots = u32::try_from(self.limits.concurrent_fits.max(1)).unwrap_or(u32::MAX);
        if let Ok(all) = self.fit_slots.acquire_many(slots).await {
            all.forget();
        }
        self.fit_slots.close();
    }

    /// Validates a model request, stores it `queued` and starts fitting it in the background.
    pub async fn create_model(&self, task_id: i64, request: NewModel) -> ServiceResult<Model> {
        let task = self.task(task_id).await?;
        if request.kind.pairs_views() {
            return self.create_shared_model(task, request).await;
        }
        let mut errors = FieldErrors::default();
        let settings = match request.kind.settings(
            request.latent_dim as usize,
            &kind_options(&request),
            &super::motion::weight_layout(&task),
        ) {
            Ok(settings) => Some(settings),
            Err(e) => {
                errors.push(e.field, e.message);
                None
            }
        };
        let margin = request.margin.unwrap_or(DEFAULT_MARGIN);
        if !(margin.is_finite() && margin >= 0.0) {
            errors.push("margin", "must be a finite number ≥ 0");
        }
        errors.into_result()?;
        let settings = settings.expect("settings errors were returned above");
        let seed = request.seed.unwrap_or(0);
        // Checked and read on a reader: the kind's weight checks (an eigenforce
        // library's rank SVDs) must not hold the one writer.
        let mut reader = self.store.read().await?;
        let through = store::demonstrations::last_id(&mut reader, task_id).await?;
        let demonstrations =
            store::demonstrations::all_points(&mut reader, task_id, through).await?;
        let mut errors = FieldErrors::default();
        let mut checked = settings.check_data(
            FitShape {
                demonstrations: demonstrations.len(),
                weight_dim: task.parameter_dim as usize,
                context_dim: task.context.len(),
                trajectory: task
                    .trajectory
                    .as_ref()
                    .map(|shape| (shape.steps as usize, shape.dof as usize)),
            },
            &self.limits.budget,
        );
        if checked.is_ok() {
            // The kind's checks of the weights (an eigenforce library's rank:
            // SVDs, within the step budget just checked) off the async runtime.
            let weights: Vec<Vec<f64>> = demonstrations.iter().map(|d| d.2.clone()).collect();
            let check = settings.clone();
            checked = self
                .on_blocking_pool("the model's weight checks", move || {
                    check.check_weights(&weights)
                })
                .await?;
        }
        if let Err(LatentError::InvalidSetting { field, message }) = checked {
            errors.push(field, message);
        }
        errors.into_result()?;
        if request.kind.needs_trajectories() {
            // Refuses (422) demonstrations without trajectories to fit; the
            // fit reads them again from the same set.
            trajectory_data(&mut reader, &task, through).await?;
        }
        drop(reader);
        let plan = FitPlan {
            margin,
            seed,
            demonstrations_through: through,
            source_task: None,
            transfer_from: None,
        };
        self.queue_fit(task.id, request.latent_dim, settings, plan)
            .await
    }

    /// Stores a checked model request `queued` with what its fit reads, and
    /// wakes the fit worker.
    pub(super) async fn queue_fit(
        &self,
        task_id: i64,
        latent_dim: u32,
        settings: ModelSettings,
        plan: FitPlan,
    ) -> ServiceResult<Model> {
        let kind = settings.kind;
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let record = store::models::NewModel {
            task_id,
            kind,
            latent_dim,
            settings_json: &to_json(&settings),
            fit_json: &to_json(&plan),
        };
        let id = store::models::insert(&mut tx, &record, now).await?;
        tx.commit().await?;
        tracing::info!(task_id, model_id = id, %kind, "latent model queued");
        // Read before the worker is woken, so the answer always shows the
        // model `queued` (a fast fit would otherwise be `ready` already).
        let queued = self.model(task_id, id).await?;
        self.wake_fit_worker();
        Ok(queued)
    }

    /// What the fit of a model with `settings` and `plan` learns from: the
    /// task's demonstrations as of queue time (and their trajectories, or the
    /// pairs of a `shared-gplvm` model).
    async fn fit_data(
        &self,
        task: &Task,
        settings: &ModelSettings,
        plan: &FitPlan,
    ) -> ServiceResult<FitData> {
        if settings.kind.pairs_views() {
            return self.shared_fit_data(task, settings, plan).await;
        }
        let through = plan.demonstrations_through;
        let mut reader = self.store.read().await?;
        let demonstrations =
            store::demonstrations::all_points(&mut reader, task.id, through).await?;
        let trajectories = if settings.kind.needs_trajectories() {
            Some(trajectory_data(&mut reader, task, through).await?)
        } else {
            None
        };
        Ok(FitData {
            demonstrations,
            trajectories,
            pairing: None,
            transfer: None,
            transfer_iters: None,
        })
    }

    /// Fits the claimed model `id` on the blocking pool from what its row
    /// carries, and stores it `ready` while this instance holds its lease.
    pub(super) async fn fit_claimed_model(&self, id: i64, stop: &FitStop) -> Result<(), FitEnd> {
        let (task_id, settings_json, fit_json) =
            store::models::fit_input(&mut *self.store.read().await?, id)
                .await?
                .ok_or_else(|| FitEnd::Failed(format!("model {id} no longer exists")))?;
        let fit_json = fit_json.ok_or_else(|| {
            FitEnd::Failed(format!(
                "model {id} carries no fit plan; create the model again"
            ))
        })?;
        let settings: ModelSettings = store::from_json("models.settings_json", &settings_json)?;
        let plan: FitPlan = store::from_json("models.fit_json", &fit_json)?;
        let task = self.task(task_id).await?;
        let data = self.fit_data(&task, &settings, &plan).await?;
        self.model_progress
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, FitProgress::default());
        let progress = self.model_progress.clone();
        let started = Instant::now();
        let fit = stop
            .run_blocking(move |raised| {
                fit_model(&settings, plan.margin, plan.seed, data, |step| {
                    progress.write().unwrap_or_else(|e| e.into_inner()).insert(
                        id,
                        FitProgress {
                            iterations: step.step as i64,
                            log_likelihood: step.objective.is_finite().then_some(step.objective),
                            kl: step.kl.filter(|kl| kl.is_finite()),
                        },
                    );
                    !raised.is_raised()
                })
            })
            .await?;
        let fit = fit?;
        let mut fitted = fit.stored;
        fitted.summary.trajectory_rmse = self
            .trajectory_rmse(&task, &fit.reconstructed, &fit.original)
            .await?;
        let fit_ms = started.elapsed().as_millis() as i64;
        let state_json = to_json(&fitted);
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let stored = store::models::set_ready(
            &mut tx,
            id,
            &self.instance,
            &FittedModel {
                log_likelihood: fitted.model.log_likelihood(),
                iterations: fitted.model.iterations() as i64,
                fit_ms,
                state_json: &state_json,
                state_format_version: STATE_FORMAT_VERSION,
            },
            now,
        )
        .await?;
        if !stored {
            return Err(FitEnd::LeaseLost);
        }
        tx.commit().await?;
        tracing::info!(model_id = id, fit_ms, "latent model ready");
        Ok(())
    }

    /// RMSE between the trajectories of `reconstructed` and of `original` weights
    /// (`None` for tasks without trajectories).
    pub(super) async fn trajectory_rmse(
        &self,
        task: &Task,
        reconstructed: &[Vec<f64>],
        original: &[Vec<f64>],
    ) -> ServiceResult<Option<f64>> {
        let mut a = Vec::new();
        let mut b = Vec::new();
        for (r, o) in reconstructed.iter().zip(original) {
            match (
                self.trajectory_of(task, r).await?,
                self.trajectory_of(task, o).await?,
            ) {
                (Some(x), Some(y)) => {
                    a.extend(x.into_iter().flatten());
                    b.extend(y.into_iter().flatten());
                }
                _ => return Ok(None),
            }
        }
        Ok(Some(rmse(a.iter(), b.iter())))
    }

    /// A page of a task's latent models.
    pub async fn list_models(
        &self,
        task_id: i64,
        limit: Option<i64>,
        after: Option<i64>,
    ) -> ServiceResult<Page<Model>> {
        let (after, limit) = page_bounds(limit, after)?;
        self.task(task_id).await?;
        let records =
            store::models::list(&mut *self.store.read().await?, task_id, after, limit + 1).await?;
        let mut items = Vec::with_capacity(records.len());
        for record in records {
            items.push(self.complete_model(record).await?);
        }
        Ok(page(items, limit, |m| m.id))
    }

    /// The latent model `model_id` of task `task_id`, with its progress or fit.
    pub async fn model(&self, task_id: i64, model_id: i64) -> ServiceResult<Model> {
        self.task(task_id).await?;
        let record = store::models::get(&mut *self.store.read().await?, task_id, model_id)
            .await?
            .ok_or_else(|| {
                ServiceError::NotFound(format!("no model {model_id} of task {task_id}"))
            })?;
        self.complete_model(record).await
    }

    /// Adds the in-memory progress of a fit in flight, or the fitted points and summary.
    async fn complete_model(&self, mut model: Model) -> ServiceResult<Model> {
        match model.status {
            ModelStatus::Queued | ModelStatus::Fitting => {
                let progress = self
                    .model_progress
                    .read()
                    .unwrap_or_else(|e| e.into_inner())
                    .get(&model.id)
                    .copied();
                if let Some(progress) = progress {
                    model.iterations = progress.iterations;
                    model.log_likelihood = progress.log_likelihood;
                    model.kl = progress.kl;
                    model.loss = progress
                        .kl
                        .and(progress.log_likelihood)
                        .map(|objective| -objective);
                }
            }
            ModelStatus::Ready => {
                let stored = self.stored_model(model.id).await?;
                model.latent = Some(stored.model.latent_points().to_vec());
                model.summary = Some(stored.summary.clone());
            }
            ModelStatus::Failed => {}
        }
        Ok(model)
    }

    /// The fitted state of a ready model, decoded once and cached (it never changes).
    pub(super) async fn stored_model(&self, model_id: i64) -> ServiceResult<Arc<StoredModel>> {
        let cached = self
            .latent_models
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&model_id)
            .cloned();
        if let Some(model) = cached {
            return Ok(model);
        }
        let (version, json) = store::models::state_json(&mut *self.store.read().await?, model_id)
            .await?
            .ok_or_else(|| ServiceError::Conflict(format!("model {model_id} is not ready")))?;
        if version != STATE_FORMAT_VERSION {
            return Err(ServiceError::Internal(format!(
                "model {model_id} has state format {version}, this server reads {STATE_FORMAT_VERSION}"
            )));
        }
        let stored: Arc<StoredModel> = Arc::new(store::from_json("models.state_json", &json)?);
        self.latent_models
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(model_id, stored.clone());
        Ok(stored)
    }

    /// Decodes a latent point at a context into weights (and a trajectory).
    pub async fn decode(
        &self,
        task_id: i64,
        model_id: i64,
        request: DecodeRequest,
    ) -> ServiceResult<Decoded> {
        let model = self.model(task_id, model_id).await?;
        if model.status != ModelStatus::Ready {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is {}, not ready",
                model.status
            )));
        }
        refuse_shared(&model)?;
        let task = self.task(task_id).await?;
        let mut errors = FieldErrors::default();
        errors.vector("latent", &request.latent, model.latent_dim as usize);
        errors.context("context", &request.context, &task.context);
        errors.into_result()?;
        let stored = self.stored_model(model_id).await?;
        let decoded = stored
            .model
            .decode(&request.latent, &request.context)
            .map_err(|e| ServiceError::Internal(format!("model {model_id} cannot decode: {e}")))?;
        let trajectory = self.trajectory_of(&task, &decoded.mean).await?;
        Ok(Decoded {
            weights: decoded.mean,
            variance: Some(decoded.variance),
            trajectory,
        })
    }
}

impl App {
    /// Encodes a trajectory (through the task's encoding) or weights at a
    /// context to the model's latent point. 409 unless the model is ready and
    /// its kind has an encoder; 422 naming the field for a bad body.
    pub async fn encode(
        &self,
        task_id: i64,
        model_id: i64,
        request: EncodeRequest,
    ) -> ServiceResult<Encoded> {
        let model = self.model(task_id, model_id).await?;
        if model.status != ModelStatus::Ready {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is {}, not ready",
                model.status
            )));
        }
        refuse_shared(&model)?;
        if !model.kind.has_encoder() {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is a {} model, which cannot encode (kinds that can: {})",
                model.kind,
                encoding_kinds()
            )));
        }
        let task = self.task(task_id).await?;
        let mut errors = FieldErrors::default();
        errors.context("context", &request.context, &task.context);
        let weights = match (&request.trajectory, &request.weights) {
            (Some(_), Some(_)) | (None, None) => {
                errors.push("trajectory", "needs exactly one of trajectory and weights");
                None
            }
            (None, Some(weights)) => {
                errors.vector("weights", weights, task.parameter_dim as usize);
                Some(weights.clone())
            }
            (Some(trajectory), None) => trajectory_weights(&task, trajectory, &mut errors),
        };
        errors.into_result()?;
        let weights = weights.expect("input errors were returned above");
        let stored = self.stored_model(model_id).await?;
        // Trajectory kinds encode the trajectory itself (μ of the VTAE's
        // encoder); the others, and every weights input, encode the weights.
        let direct = request
            .trajectory
            .as_deref()
            .and_then(|t| stored.model.encode_trajectory(t));
        let latent = match direct {
            Some(latent) => latent,
            None => stored.model.encode(&weights, &request.context),
        }
        .map_err(|e| ServiceError::Internal(format!("model {model_id} cannot encode: {e}")))?;
        Ok(Encoded { latent })
    }
}

/// The task's weights of an encode request's trajectory, checked for the task's
/// shape (`steps` rows of `dof` finite values); `None` with the errors noted.
fn trajectory_weights(
    task: &Task,
    trajectory: &[Vec<f64>],
    errors: &mut FieldErrors,
) -> Option<Vec<f64>> {
    let shape = match (&task.encoding, &task.trajectory) {
        (Encoding::Raw { .. }, _) | (_, None) => {
            errors.push("trajectory", "raw tasks take weights, not trajectories");
            return None;
        }
        (_, Some(shape)) => shape,
    };
    let mut shaped = true;
    if trajectory.len() != shape.steps as usize {
        shaped = false;
        errors.push(
            "trajectory",
            format!(
                "has {} rows, expected steps = {}",
                trajectory.len(),
                shape.steps
            ),
        );
    }
    for (row, values) in trajectory.iter().enumerate() {
        if values.len() != shape.dof as usize || values.iter().any(|v| !v.is_finite()) {
            shaped = false;
            errors.vector(&format!("trajectory[{row}]"), values, shape.dof as usize);
        }
    }
    if !shaped {
        return None;
    }
    match motion::encode(task, trajectory) {
        Ok(encoded) => Some(encoded.weights),
        Err(e) => {
            errors.push("trajectory", e.to_string());
            None
        }
    }
}

/// 409 for a model of paired views (`shared-gplvm`): its points decode to every
/// view at once, so it maps between views (`.../map`) instead of decoding,
/// encoding or serving runs.
pub(super) fn refuse_shared(model: &Model) -> ServiceResult<()> {
    if model.kind.pairs_views() {
        return Err(ServiceError::Conflict(format!(
            "model {} is a {} model: it maps source poses to this task's weights (POST .../models/{}/map), it does not decode, encode or serve runs",
            model.id, model.kind, model.id
        )));
    }
    Ok(())
}

/// The kinds that can encode, for the 409 of a kind that cannot.
fn encoding_kinds() -> String {
    LatentKind::ALL
        .iter()
        .filter(|k| k.has_encoder())
        .map(|k| k.name())
        .collect::<Vec<_>>()
        .join(", ")
}

/// What a fit learns from: the demonstrations (id, context, weights) and, for
/// the kinds that need them, their trajectories.
pub(super) struct FitData {
    /// (id, context, weights); a `shared-gplvm`'s weights are the source
    /// demonstration's followed by the task's.
    pub demonstrations: Vec<(i64, Vec<f64>, Vec<f64>)>,
    /// The trajectories, for the kinds that fit them.
    pub trajectories: Option<TrajectoryData>,
    /// The source demonstrations of a `shared-gplvm` fit.
    pub pairing: Option<Pairing>,
    /// The ready `shared-gplvm` model a transfer starts from (its target view
    /// is replaced by the task's weights, whose hyperparameters alone are fitted).
    pub transfer: Option<Arc<StoredModel>>,
    /// The L-BFGS cap of a transfer.
    pub transfer_iters: Option<usize>,
}

/// A fitted model with its summary, before the trajectory error is added.
struct Fit {
    stored: StoredModel,
    /// The task's weights of each demonstration decoded from its fitted latent point.
    reconstructed: Vec<Vec<f64>>,
    /// The task's weights of each demonstration.
    original: Vec<Vec<f64>>,
}

/// Fits a latent model of the demonstrations and summarizes it: latent box with
/// `margin`, relevance and the reconstruction error of the weights.
fn fit_model(
    settings: &ModelSettings,
    margin: f64,
    seed: u64,
    data: FitData,
    mut progress: impl FnMut(FitStep) -> bool,
) -> Result<Fit, String> {
    let demonstrations = &data.demonstrations;
    let contexts: Vec<Vec<f64>> = demonstrations.iter().map(|d| d.1.clone()).collect();
    let weights: Vec<Vec<f64>> = demonstrations.iter().map(|d| d.2.clone()).collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // A shared model's task weights follow the source view's.
    let own = data.pairing.as_ref().map_or(0, |p| p.source_dim);
    let model = match &data.transfer {
        Some(base) => {
            let target: Vec<Vec<f64>> = weights.iter().map(|w| w[own..].to_vec()).collect();
            let max_iters = data.transfer_iters.unwrap_or(500);
            base.model.transfer(1, &target, max_iters, &mut progress)
        }
        None => LatentModel::fit_with_trajectories(
            settings,
            &weights,
            &contexts,
            data.trajectories.as_ref(),
            &mut rng,
            &mut progress,
        ),
    }
    .map_err(|e| format!("the fit failed: {e}"))?;
    let mut reconstructed = Vec::with_capacity(weights.len());
    for (context, point) in contexts.iter().zip(model.latent_points()) {
        let decoded = model
            .decode(point, context)
            .map_err(|e| format!("cannot decode a fitted point: {e}"))?;
        reconstructed.push(decoded.mean[own..].to_vec());
    }
    let (lower, upper) = model.bounding_box(margin);
    let summary = ModelSummary {
        relevance: model.relevance(),
        spectra: model.spectra().map(|spectra| {
            spectra
                .into_iter()
                .map(|s| SpectrumSummary {
                    dofs: s.dofs,
                    singular_values: s.singular_values,
                    explained_variance_ratio: s.explained_variance_ratio,
                    components: s.components,
                })
                .collect()
        }),
        weights_rmse: model.reconstruction_rmse(),
        trajectory_rmse: None,
        latent_box: Bounds { lower, upper },
        demonstrations: demonstrations.len(),
    };
    Ok(Fit {
        stored: StoredModel {
            model,
            summary,
            demonstration_ids: demonstrations.iter().map(|d| d.0).collect(),
            pairing: data.pairing,
        },
        reconstructed,
        original: weights.iter().map(|w| w[own..].to_vec()).collect(),
    })
}

/// The trajectories of the task's demonstrations with ids up to `through`, for
/// a kind that fits trajectories, in id order: each uploaded trajectory
/// resampled to the task's steps, or the trajectory its weights decode to
/// (weights-only uploads, through the DMP start and goal of the same set). The settings were
/// checked against the task's trajectory shape ([`ModelSettings::check_data`]:
/// a `raw` task is refused naming `kind`).
async fn trajectory_data(
    conn: &mut store::Connection,
    task: &Task,
    through: i64,
) -> ServiceResult<TrajectoryData> {
    let shape = task.trajectory.as_ref().ok_or_else(|| {
        ServiceError::Internal("a trajectory kind passed its checks on a raw task".into())
    })?;
    let (steps, dof) = (shape.steps as usize, shape.dof as usize);
    let reader = &mut *conn;
    let read = move || async move {
        Ok(store::demonstrations::mean_start_goal(reader, task.id, through).await?)
    };
    let Some(codec) = super::motion::trajectory_codec(task, read).await? else {
        let mut errors = FieldErrors::default();
        errors.push(
            "demonstrations",
            "the task's DMP has no start and goal and no demonstration carries them, so weights-only demonstrations have no trajectory",
        );
        return Err(errors.into_result().expect_err("an error was pushed"));
    };
    let mut trajectories = Vec::new();
    let demonstrations = store::demonstrations::list(conn, task.id, 0, i64::MAX, false).await?;
    for demo in demonstrations.into_iter().take_while(|d| d.id <= through) {
        let trajectory = match demo.trajectory {
            Some(uploaded) => resample_trajectory(&uploaded, steps),
            None => codec.trajectory(&demo.weights, dof, steps).map_err(|e| {
                ServiceError::Internal(format!(
                    "stored weights of demonstration {} do not decode: {e}",
                    demo.id
                ))
            })?,
        };
        trajectories.push(trajectory);
    }
    Ok(TrajectoryData {
        trajectories,
        dt: shape.dt,
        codec,
    })
}

/// The options a model request gives its kind: every field it sets besides
/// `kind`, `latent_dim`, `margin` and `seed`.
pub(super) fn kind_options(request: &NewModel) -> Map<String, Value> {
    let Ok(Value::Object(mut options)) = serde_json::to_value(request) else {
        unreachable!("NewModel serializes to an object")
    };
    for common in ["kind", "latent_dim", "margin", "seed"] {
        options.remove(common);
    }
    options
}

/// Root-mean-square difference of two equally long sequences.
fn rmse<'a>(a: impl Iterator<Item = &'a f64>, b: impl Iterator<Item = &'a f64>) -> f64 {
    let (sum, count) = a
        .zip(b)
        .fold((0.0, 0usize), |(s, n), (x, y)| (s + (x - y).powi(2), n + 1));
    (sum / count.max(1) as f64).sqrt()
}
