//! Use cases of perception models: images of a task's demonstrations to the
//! latent points (library weights) of one of its ready latent models; fitted
//! through the fit queue like a latent model (queued → fitting → ready |
//! failed, by any instance, progress in its memory, a fitting slot, given back
//! at shutdown), then used to predict from an image. Every numeric step is [`crate::core::perception`].

use std::sync::Arc;
use std::time::Instant;

use serde_json::Value;

use super::fit_queue::{FitEnd, FitStop};
use super::{page, page_bounds, App, FieldErrors, ServiceError, ServiceResult};
use crate::api::{
    Image, ImageShape, ModelStatus, NewPerception, Page, Perception, PerceptionProgress,
    PerceptionSummary, PredictRequest, Prediction, SetMse, Task,
};
use crate::core::perception::{
    self, PerceptionModel, PerceptionSettings, SetErrors, Split, MAX_IMAGE_SIDE, MIN_IMAGE_SIDE,
};
use crate::core::settings::from_value_strict;
use crate::store::{self, to_json};

/// Largest number of values of one image (128 × 128 × 3).
pub const MAX_IMAGE_VALUES: usize = MAX_IMAGE_SIDE * MAX_IMAGE_SIDE * 3;

/// Checks an image's shape and values under `field`: sides over 128 or more
/// than 128 × 128 × 3 values are too large (413); small sides, a channel count
/// other than 1 or 3, a length that does not match the shape and values
/// outside [0, 1] are invalid (422).
pub(super) fn check_image(errors: &mut FieldErrors, field: &str, image: &Image) {
    let mut shaped = true;
    for (name, side) in [("height", image.height), ("width", image.width)] {
        let side = side as usize;
        if side > MAX_IMAGE_SIDE {
            shaped = false;
            errors.too_large(
                format!("{field}.{name}"),
                format!("is {side}, over the limit of {MAX_IMAGE_SIDE} pixels"),
            );
        } else if side < MIN_IMAGE_SIDE {
            shaped = false;
            errors.push(
                format!("{field}.{name}"),
                format!("must be at least {MIN_IMAGE_SIDE} pixels"),
            );
        }
    }
    if !matches!(image.channels, 1 | 3) {
        shaped = false;
        errors.push(
            format!("{field}.channels"),
            "must be 1 (grayscale) or 3 (RGB)",
        );
    }
    if image.pixels.len() > MAX_IMAGE_VALUES {
        errors.too_large(
            format!("{field}.pixels"),
            format!(
                "has {} values, over the limit of {MAX_IMAGE_VALUES}",
                image.pixels.len()
            ),
        );
        return;
    }
    if shaped {
        if let Err(message) = perception::check_image(core_shape(image), &image.pixels) {
            errors.push(format!("{field}.pixels"), message);
        }
    }
}

/// The core's shape of an image.
fn core_shape(image: &Image) -> perception::ImageShape {
    perception::ImageShape {
        height: image.height as usize,
        width: image.width as usize,
        channels: image.channels as usize,
    }
}

fn api_shape(shape: perception::ImageShape) -> ImageShape {
    ImageShape {
        height: shape.height as u32,
        width: shape.width as u32,
        channels: shape.channels as u32,
    }
}

fn set_mse(errors: SetErrors) -> SetMse {
    SetMse {
        train: errors.train,
        validation: errors.validation,
        test: errors.test,
    }
}

/// What a perception fit learns from, in demonstration order.
struct PerceptionData {
    /// The latent model whose points are the targets.
    model_id: i64,
    shape: perception::ImageShape,
    ids: Vec<i64>,
    images: Vec<Vec<f64>>,
    /// The library model's latent point of each demonstration.
    latents: Vec<Vec<f64>>,
    contexts: Vec<Vec<f64>>,
    weights: Vec<Vec<f64>>,
}

impl App {
    /// Validates a perception request against the ready latent model and the
    /// task's images, states its cost, stores it `queued` and fits it in the
    /// background. 409 unless the model is ready; 422 naming the field.
    pub async fn create_perception(
        &self,
        task_id: i64,
        model_id: i64,
        request: NewPerception,
    ) -> ServiceResult<Perception> {
        let model = self.model(task_id, model_id).await?;
        if model.status != ModelStatus::Ready {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is {}, not ready",
                model.status
            )));
        }
        super::models::refuse_shared(&model)?;
        let task = self.task(task_id).await?;
        let seed = request.seed.unwrap_or(0);
        let mut options = serde_json::to_value(&request).expect("NewPerception serializes");
        if let Value::Object(map) = &mut options {
            map.remove("seed");
        }
        let settings = from_value_strict::<PerceptionSettings>(options)
            .and_then(|s| s.validate().map(|()| s))
            .map_err(|e| {
                let mut errors = FieldErrors::default();
                errors.push(e.field, e.message);
                errors.into_result().expect_err("an error was pushed")
            })?;
        let data = self.perception_data(&task, model_id).await?;
        let mut errors = FieldErrors::default();
        if seed > super::runs::MAX_SEED {
            errors.push("seed", format!("must be at most {}", super::runs::MAX_SEED));
        }
        let (train, _, _) = settings.split_sizes(data.images.len());
        if train < 2 {
            errors.push(
                "demonstrations",
                format!(
                    "{} demonstrations with images are too few for the split (at least 2 must train)",
                    data.images.len()
                ),
            );
        } else {
            let cost = settings.cost(data.images.len(), data.shape, data.latents[0].len());
            if let Err(e) = self.limits.budget.check(&cost) {
                errors.push(e.field, e.message);
            }
        }
        errors.into_result()?;
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let id =
            store::perception::insert(&mut tx, task_id, model_id, &to_json(&settings), seed, now)
                .await?;
        tx.commit().await?;
        tracing::info!(
            task_id,
            model_id,
            perception_id = id,
            "perception model queued"
        );
        let queued = self.perception(task_id, model_id, id).await?;
        self.wake_fit_worker();
        Ok(queued)
    }

    /// The demonstrations the latent model was fitted on that carry an image,
    /// with their latent points; 422 naming `demonstrations` when there are
    /// none or their images differ in shape.
    async fn perception_data(&self, task: &Task, model_id: i64) -> ServiceResult<PerceptionData> {
        let stored = self.stored_model(model_id).await?;
        let mut reader = self.store.read().await?;
        let images = store::demonstrations::images(&mut reader, task.id).await?;
        // By id, so each image finds its row in one lookup (not a scan per image).
        let mut points: std::collections::HashMap<i64, (Vec<f64>, Vec<f64>)> =
            store::demonstrations::all_points(&mut reader, task.id, i64::MAX)
                .await?
                .into_iter()
                .map(|(id, context, weights)| (id, (context, weights)))
                .collect();
        drop(reader);
        let mut data = PerceptionData {
            model_id,
            shape: perception::ImageShape {
                height: 0,
                width: 0,
                channels: 0,
            },
            ids: Vec::new(),
            images: Vec::new(),
            latents: Vec::new(),
            contexts: Vec::new(),
            weights: Vec::new(),
        };
        let mut errors = FieldErrors::default();
        for (id, image) in images {
            let Some(latent) = stored.latent_of(id) else {
                continue;
            };
            let shape = core_shape(&image);
            if data.ids.is_empty() {
                data.shape = shape;
            } else if shape != data.shape {
                errors.push(
                    "demonstrations",
                    format!(
                        "demonstration {id} has a {}×{}×{} image, demonstration {} a {}×{}×{} one: a perception model needs one shape",
                        shape.height, shape.width, shape.channels, data.ids[0],
                        data.shape.height, data.shape.width, data.shape.channels
                    ),
                );
                return Err(errors.into_result().expect_err("an error was pushed"));
            }
            let (context, weights) = points
                .remove(&id)
                .ok_or_else(|| ServiceError::Internal(format!("demonstration {id} has no row")))?;
            data.ids.push(id);
            data.images.push(image.pixels);
            data.latents.push(latent.to_vec());
            data.contexts.push(context);
            data.weights.push(weights);
        }
        if data.ids.is_empty() {
            errors.push(
                "demonstrations",
                format!("no demonstration model {model_id} was fitted on carries an image"),
            );
        }
        errors.into_result()?;
        Ok(data)
    }

    /// Fits the claimed perception model `id` on the blocking pool (its data
    /// is fixed by its ready latent model: the images of the demonstrations
    /// that model was fitted on), and stores it `ready` while this instance
    /// holds its lease.
    pub(super) async fn fit_claimed_perception(
        &self,
        id: i64,
        stop: &FitStop,
    ) -> Result<(), FitEnd> {
        let record = store::perception::by_id(&mut *self.store.read().await?, id)
            .await?
            .ok_or_else(|| FitEnd::Failed(format!("perception model {id} no longer exists")))?;
        let settings: PerceptionSettings = serde_json::from_value(record.settings)?;
        let task = self.task(record.task_id).await?;
        let data = self.perception_data(&task, record.model_id).await?;
        let seed = record.seed;
        let started = Instant::now();
        let progress = self.perception_progress.clone();
        let (shape, images, latents) = (data.shape, data.images.clone(), data.latents.clone());
        let fitted = stop
            .run_blocking(move |raised| {
                perception::fit(&settings, shape, &images, &latents, seed, |step| {
                    progress.write().unwrap_or_else(|e| e.into_inner()).insert(
                        id,
                        PerceptionProgress {
                            phase: step.phase.to_owned(),
                            epoch: step.epoch as u64,
                            epochs: step.epochs as u64,
                            loss: step.loss.filter(|l| l.is_finite()),
                        },
                    );
                    !raised.is_raised()
                })
            })
            .await?;
        let (model, report) = fitted.map_err(|e| format!("the fit failed: {e}"))?;
        let summary = self.perception_summary(&task, &data, &report).await?;
        let fit_ms = started.elapsed().as_millis() as i64;
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let stored = store::perception::set_ready(
            &mut tx,
            id,
            &self.instance,
            &to_json(&summary),
            &to_json(&model),
            fit_ms,
            now,
        )
        .await?;
        if !stored {
            return Err(FitEnd::LeaseLost);
        }
        tx.commit().await?;
        tracing::info!(
            perception_id = id,
            fit_ms,
            test_mse = summary.mse.test,
            "perception model ready"
        );
        Ok(())
    }

    /// The summary of a fit: the report's errors and the trajectory RMSE of the
    /// test images' predictions (and of the training set's mean latent point)
    /// against the demonstrations' own trajectories.
    async fn perception_summary(
        &self,
        task: &Task,
        data: &PerceptionData,
        report: &perception::PerceptionReport,
    ) -> ServiceResult<PerceptionSummary> {
        let library = self.stored_model(data.model_id).await?;
        let members = |set: Split| -> Vec<usize> {
            (0..data.ids.len())
                .filter(|&i| report.splits[i] == set)
                .collect()
        };
        let (train, validation, test) = (
            members(Split::Train),
            members(Split::Validation),
            members(Split::Test),
        );
        let k = data.latents[0].len();
        let mean: Vec<f64> = (0..k)
            .map(|j| train.iter().map(|&i| data.latents[i][j]).sum::<f64>() / train.len() as f64)
            .collect();
        let decode = |latent: &[f64], i: usize| {
            library
                .model
                .decode(latent, &data.contexts[i])
                .map(|d| d.mean)
                .map_err(|e| {
                    ServiceError::Internal(format!("a predicted point does not decode: {e}"))
                })
        };
        let mut predicted = Vec::with_capacity(test.len());
        let mut baseline = Vec::with_capacity(test.len());
        let mut original = Vec::with_capacity(test.len());
        for &i in &test {
            predicted.push(decode(&report.predictions[i], i)?);
            baseline.push(decode(&mean, i)?);
            original.push(data.weights[i].clone());
        }
        Ok(PerceptionSummary {
            image_shape: api_shape(data.shape),
            train: train.len(),
            validation: validation.len(),
            test: test.len(),
            mse: set_mse(report.mse),
            mean_baseline_mse: set_mse(report.mean_baseline_mse),
            test_trajectory_rmse: self.trajectory_rmse(task, &predicted, &original).await?,
            mean_baseline_test_trajectory_rmse: self
                .trajectory_rmse(task, &baseline, &original)
                .await?,
            test_demonstrations: test.iter().map(|&i| data.ids[i]).collect(),
            ridge: report.ridge,
        })
    }

    /// The perception model `id` of latent model `model_id` of task `task_id`,
    /// with the progress of a fit in flight.
    pub async fn perception(
        &self,
        task_id: i64,
        model_id: i64,
        id: i64,
    ) -> ServiceResult<Perception> {
        let record = store::perception::get(&mut *self.store.read().await?, task_id, model_id, id)
            .await?
            .ok_or_else(|| {
                ServiceError::NotFound(format!(
                    "no perception model {id} of model {model_id} of task {task_id}"
                ))
            })?;
        Ok(self.with_progress(record))
    }

    fn with_progress(&self, mut record: Perception) -> Perception {
        if matches!(record.status, ModelStatus::Queued | ModelStatus::Fitting) {
            record.progress = self
                .perception_progress
                .read()
                .unwrap_or_else(|e| e.into_inner())
                .get(&record.id)
                .cloned();
        }
        record
    }

    /// A page of a latent model's perception models.
    pub async fn list_perception(
        &self,
        task_id: i64,
        model_id: i64,
        limit: Option<i64>,
        after: Option<i64>,
    ) -> ServiceResult<Page<Perception>> {
        let (after, limit) = page_bounds(limit, after)?;
        self.model(task_id, model_id).await?;
        let records = store::perception::list(
            &mut *self.store.read().await?,
            task_id,
            model_id,
            after,
            limit + 1,
        )
        .await?;
        let items = records.into_iter().map(|r| self.with_progress(r)).collect();
        Ok(page(items, limit, |p| p.id))
    }

    /// The fitted state of a ready perception model, decoded once and cached.
    async fn stored_perception(&self, id: i64) -> ServiceResult<Arc<PerceptionModel>> {
        let cached = self
            .perception_models
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(&id)
            .cloned();
        if let Some(model) = cached {
            return Ok(model);
        }
        let json = store::perception::state_json(&mut *self.store.read().await?, id)
            .await?
            .ok_or_else(|| ServiceError::Conflict(format!("perception model {id} is not ready")))?;
        let model: Arc<PerceptionModel> =
            Arc::new(store::from_json("perception_models.state_json", &json)?);
        self.perception_models
            .write()
            .unwrap_or_else(|e| e.into_inner())
            .insert(id, model.clone());
        Ok(model)
    }

    /// Predicts the library weights of an image, decodes them through the
    /// latent model and the task's encoding. 409 unless the perception model
    /// is ready; 413/422 naming the field for a bad image or context.
    pub async fn predict(
        &self,
        task_id: i64,
        model_id: i64,
        id: i64,
        request: PredictRequest,
    ) -> ServiceResult<Prediction> {
        let record = self.perception(task_id, model_id, id).await?;
        if record.status != ModelStatus::Ready {
            return Err(ServiceError::Conflict(format!(
                "perception model {id} is {}, not ready",
                record.status
            )));
        }
        let task = self.task(task_id).await?;
        let model = self.stored_perception(id).await?;
        let mut errors = FieldErrors::default();
        check_image(&mut errors, "image", &request.image);
        let want = model.shape();
        if errors.is_empty() && core_shape(&request.image) != want {
            errors.push(
                "image",
                format!(
                    "is {}×{}×{}, the model takes {}×{}×{} images",
                    request.image.height,
                    request.image.width,
                    request.image.channels,
                    want.height,
                    want.width,
                    want.channels
                ),
            );
        }
        errors.context("context", &request.context, &task.context);
        errors.into_result()?;
        let pixels = request.image.pixels;
        let predicted = self
            .on_blocking_pool("a perception prediction", move || model.predict(&pixels))
            .await?
            .map_err(|e| {
                ServiceError::Internal(format!("perception model {id} cannot predict: {e}"))
            })?;
        let library = self.stored_model(model_id).await?;
        let decoded = library
            .model
            .decode(&predicted.weights, &request.context)
            .map_err(|e| ServiceError::Internal(format!("model {model_id} cannot decode: {e}")))?;
        let trajectory = self.trajectory_of(&task, &decoded.mean).await?;
        Ok(Prediction {
            latent: predicted.weights,
            variance: predicted.variance,
            confidence: predicted.confidence,
            weights: decoded.mean,
            trajectory,
        })
    }
}
