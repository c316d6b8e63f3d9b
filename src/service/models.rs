//! Use cases of latent models: create (fit in the background), read, decode.
//! Everything kind-specific — settings, fit, decode, the summary's relevance —
//! is asked of the core's registered kind ([`crate::core::latent::LatentKind`]).
//!
//! `POST .../models` validates, stores a `queued` row and returns at once; a tokio
//! task waits for a fitting slot, marks the row `fitting` and runs the fit on the
//! blocking pool, off the async runtime. Progress (iterations, log-likelihood)
//! lives in memory and shows in `GET` while fitting; the outcome — `ready` with the
//! fitted state, or `failed` with the reason — is one write. A server that stops
//! mid-fit leaves the row unfinished; the next start fails it ([`App::recover_models`]).
//! A graceful shutdown stops the fits in flight after their current iteration or
//! epoch and records them `failed` ([`App::stop_fits`]).

use std::sync::Arc;
use std::time::Instant;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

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
use crate::store::{self, models::FittedModel, to_json, Timestamp};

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

impl App {
    /// Fails the fits (latent and perception models) a previous server left
    /// `queued` or `fitting`; called at start-up. On a database several
    /// instances share (PostgreSQL) the unfinished fits may be running on
    /// another instance, so none is failed (see docs/RELIABILITY.md).
    pub async fn recover_models(&self) -> ServiceResult<u64> {
        if self.store.is_shared() {
            tracing::info!(
                "shared database: unfinished fits are left to the instances running them"
            );
            return Ok(0);
        }
        let mut tx = self.store.begin_write().await?;
        let failed = store::models::fail_unfinished(&mut tx, Timestamp::now()).await?;
        tx.commit().await?;
        if failed > 0 {
            tracing::warn!(failed, "failed latent-model fits interrupted by a restart");
        }
        Ok(failed + self.recover_perception().await?)
    }

    /// Stops the latent-model fits at shutdown: fits in flight stop after their
    /// current iteration or epoch and are recorded `failed`, queued ones fail
    /// without starting. Returns once every fit slot is free, so no fit writes
    /// after the store closes.
    pub async fn stop_fits(&self) {
        self.stop_fits.cancel();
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
        let demonstrations = store::demonstrations::all_points(&mut reader, task_id).await?;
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
        let trajectories = if request.kind.needs_trajectories() {
            Some(trajectory_data(&mut reader, &task, demonstrations.len()).await?)
        } else {
            None
        };
        drop(reader);
        let data = FitData {
            demonstrations,
            trajectories,
            pairing: None,
            transfer: None,
            transfer_iters: None,
        };
        self.queue_fit(task, request.latent_dim, settings, margin, seed, data)
            .await
    }

    /// Stores a checked model request `queued` and fits it in the background.
    pub(super) async fn queue_fit(
        &self,
        task: Task,
        latent_dim: u32,
        settings: ModelSettings,
        margin: f64,
        seed: u64,
        data: FitData,
    ) -> ServiceResult<Model> {
        let (task_id, kind) = (task.id, settings.kind);
        let now = Timestamp::now();
        let mut tx = self.store.begin_write().await?;
        let id =
            store::models::insert(&mut tx, task_id, kind, latent_dim, &to_json(&settings), now)
                .await?;
        tx.commit().await?;
        self.model_progress
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, FitProgress::default());
        tracing::info!(task_id, model_id = id, %kind, "latent model queued");
        // Read before the fit starts, so the answer always shows the model
        // `queued` (a fast fit would otherwise be `ready` already).
        let queued = self.model(task_id, id).await?;
        let app = self.clone();
        tokio::spawn(async move {
            app.fit_in_background(id, task, settings, margin, seed, data)
                .await
        });
        Ok(queued)
    }

    /// Waits for a fitting slot, fits on the blocking pool, stores the outcome.
    async fn fit_in_background(
        self,
        id: i64,
        task: Task,
        settings: ModelSettings,
        margin: f64,
        seed: u64,
        data: FitData,
    ) {
        // The slot is held until the outcome is recorded, so a shutdown waiting
        // for every slot ([`App::stop_fits`]) waits for that write too.
        let slot = self.fit_slots.clone().acquire_owned().await;
        let outcome = async {
            if slot.is_err() || self.stop_fits.is_cancelled() {
                return Err("the server is shutting down".to_owned());
            }
            let mut tx = self.store.begin_write().await.map_err(|e| e.to_string())?;
            store::models::set_fitting(&mut tx, id, Timestamp::now())
                .await
                .map_err(|e| e.to_string())?;
            tx.commit().await.map_err(|e| e.to_string())?;
            let progress = self.model_progress.clone();
            let stop = self.stop_fits.clone();
            let started = Instant::now();
            let fit = tokio::task::spawn_blocking(move || {
                fit_model(&settings, margin, seed, data, |step| {
                    progress.write().unwrap_or_else(|e| e.into_inner()).insert(
                        id,
                        FitProgress {
                            iterations: step.step as i64,
                            log_likelihood: step.objective.is_finite().then_some(step.objective),
                            kl: step.kl.filter(|kl| kl.is_finite()),
                        },
                    );
                    !stop.is_cancelled()
                })
            })
            .await
            .map_err(|e| format!("the fit panicked: {e}"))??;
            if self.stop_fits.is_cancelled() {
                return Err("the server shut down during the fit".to_owned());
            }
            let mut fitted = fit.stored;
            fitted.summary.trajectory_rmse = self
                .trajectory_rmse(&task, &fit.reconstructed, &fit.original)
                .await
                .map_err(|e| e.to_string())?;
            let fit_ms = started.elapsed().as_millis() as i64;
            let state_json = to_json(&fitted);
            let mut tx = self.store.begin_write().await.map_err(|e| e.to_string())?;
            store::models::set_ready(
                &mut tx,
                id,
                &FittedModel {
                    log_likelihood: fitted.model.log_likelihood(),
                    iterations: fitted.model.iterations() as i64,
                    fit_ms,
                    state_json: &state_json,
                    state_format_version: STATE_FORMAT_VERSION,
                },
                Timestamp::now(),
            )
            .await
            .map_err(|e| e.to_string())?;
            tx.commit().await.map_err(|e| e.to_string())?;
            tracing::info!(model_id = id, fit_ms, "latent model ready");
            Ok::<(), String>(())
        }
        .await;
        if let Err(reason) = outcome {
            tracing::warn!(model_id = id, %reason, "latent model fit failed");
            match self.store.begin_write().await {
                Ok(mut tx) => {
                    let stored = store::models::set_failed(&mut tx, id, &reason, Timestamp::now())
                        .await
                        .is_ok();
                    if !(stored && tx.commit().await.is_ok()) {
                        tracing::error!(model_id = id, "could not record the failed fit");
                    }
                }
                Err(e) => {
                    tracing::error!(model_id = id, error = %e, "could not record the failed fit")
                }
            }
        }
        self.model_progress
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&id);
        drop(slot);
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

/// The demonstrations' trajectories for a kind that fits trajectories, in id
/// order: each uploaded trajectory resampled to the task's steps, or the
/// trajectory its weights decode to (weights-only uploads). The settings were
/// checked against the task's trajectory shape ([`ModelSettings::check_data`]:
/// a `raw` task is refused naming `kind`).
async fn trajectory_data(
    conn: &mut store::Connection,
    task: &Task,
    count: usize,
) -> ServiceResult<TrajectoryData> {
    let shape = task.trajectory.as_ref().ok_or_else(|| {
        ServiceError::Internal("a trajectory kind passed its checks on a raw task".into())
    })?;
    let (steps, dof) = (shape.steps as usize, shape.dof as usize);
    let reader = &mut *conn;
    let read =
        move || async move { Ok(store::demonstrations::mean_start_goal(reader, task.id).await?) };
    let Some(codec) = super::motion::trajectory_codec(task, read).await? else {
        let mut errors = FieldErrors::default();
        errors.push(
            "demonstrations",
            "the task's DMP has no start and goal and no demonstration carries them, so weights-only demonstrations have no trajectory",
        );
        return Err(errors.into_result().expect_err("an error was pushed"));
    };
    let mut trajectories = Vec::with_capacity(count);
    for demo in store::demonstrations::list(conn, task.id, 0, i64::MAX, false).await? {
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
