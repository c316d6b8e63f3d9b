//! Use cases of `shared-gplvm` models: paired demonstrations across
//! embodiments (a task's demonstrations name their `source_demonstration` in a
//! source task), the fit or transfer of a shared model on the target task, and
//! the map from source poses to the task's weights.
//!
//! A shared model's training rows are the source demonstration's weights
//! followed by the task's (view 0 = source, view 1 = target); the core's
//! `shared-gplvm` kind fits them ([`crate::core::latent::LatentModel::map_view`],
//! [`crate::core::latent::LatentModel::transfer`]).

use std::sync::Arc;

use serde_json::{json, Map, Value};

use super::models::{kind_options, FitData, FitPlan, Pairing, StoredModel, DEFAULT_MARGIN};
use super::{App, FieldErrors, ServiceError, ServiceResult};
use crate::api::{
    BackConstraintRequest, MapRequest, MappedPoses, Model, ModelStatus, NewModel, Task, View,
};
use crate::core::latent::{FitShape, LatentError, ModelSettings};
use crate::store;

/// Most poses of one map request.
pub const MAX_MAP_POSES: usize = 1000;

/// The core's index of a view.
fn view_index(view: View) -> usize {
    match view {
        View::Source => 0,
        View::Target => 1,
    }
}

/// The core options of a shared request: views from the two tasks, the back
/// constraint by view index, the kernels in view order, the iteration caps.
fn core_options(request: &NewModel, source_dim: usize, target_dim: usize) -> Map<String, Value> {
    let mut options = Map::new();
    options.insert("views".into(), json!([source_dim, target_dim]));
    if let Some(BackConstraintRequest { view, lengthscale }) = &request.back_constraint {
        options.insert(
            "back_constraint".into(),
            json!({"view": view_index(*view), "lengthscale": lengthscale}),
        );
    }
    if let Some(kernels) = &request.kernels {
        let view = |k: &Option<crate::api::ViewKernel>| match k.as_ref().and_then(|k| k.noise_floor)
        {
            Some(floor) => json!({"noise_floor": floor}),
            None => json!({}),
        };
        options.insert(
            "kernels".into(),
            json!([view(&kernels.source), view(&kernels.target)]),
        );
    }
    if let Some(max_iters) = request.max_iters {
        options.insert("max_iters".into(), json!(max_iters));
    }
    if let Some(warm_iters) = request.warm_iters {
        options.insert("warm_iters".into(), json!(warm_iters));
    }
    options
}

/// The fields of a request that only the shared kind reads, besides those the
/// core options carry.
const SHARED_ONLY: [&str; 6] = [
    "source_task",
    "back_constraint",
    "kernels",
    "warm_iters",
    "transfer_from",
    "max_iters",
];

impl App {
    /// Validates a `shared-gplvm` request on `task` (a fit, or a transfer with
    /// `transfer_from`), stores it `queued` and fits it in the background.
    /// 422 naming the field for bad settings, a missing or unknown source task
    /// and unpaired demonstrations; 409 for a transfer from a model that is
    /// not ready. Nothing is stored on an error.
    pub(super) async fn create_shared_model(
        &self,
        task: Task,
        request: NewModel,
    ) -> ServiceResult<Model> {
        let mut errors = FieldErrors::default();
        // Options of the other kinds are refused by name.
        for field in kind_options(&request).keys() {
            if !SHARED_ONLY.contains(&field.as_str()) {
                errors.push(field.clone(), "does not apply to shared-gplvm models");
            }
        }
        let margin = request.margin.unwrap_or(DEFAULT_MARGIN);
        if !(margin.is_finite() && margin >= 0.0) {
            errors.push("margin", "must be a finite number ≥ 0");
        }
        // The base's row on a reader of its own, dropped before the fitted base
        // is read (`stored_model` takes a connection too).
        let base_row = match request.transfer_from {
            None => None,
            Some(id) => Some((
                id,
                store::models::by_id(&mut *self.store.read().await?, id).await?,
            )),
        };
        let base = match base_row {
            None => None,
            Some((id, row)) => match row {
                None => {
                    errors.push("transfer_from", format!("no model {id}"));
                    None
                }
                Some(model) if !model.kind.pairs_views() => {
                    errors.push(
                        "transfer_from",
                        format!(
                            "model {id} is a {} model, whose views cannot be transferred",
                            model.kind
                        ),
                    );
                    None
                }
                Some(model) if model.status != ModelStatus::Ready => {
                    return Err(ServiceError::Conflict(format!(
                        "model {id} is {}, not ready: a transfer starts from a ready model",
                        model.status
                    )));
                }
                Some(model) => Some((model, self.stored_model(id).await?)),
            },
        };
        let mut reader = self.store.read().await?;
        if base.is_some() {
            for (field, given) in [
                ("back_constraint", request.back_constraint.is_some()),
                ("kernels", request.kernels.is_some()),
                ("warm_iters", request.warm_iters.is_some()),
            ] {
                if given {
                    errors.push(field, "a transfer keeps the base model's settings");
                }
            }
        }
        let base_pairing = base.as_ref().and_then(|(_, b)| b.pairing.clone());
        let source_task = match (request.source_task, &base_pairing) {
            (Some(id), Some(p)) if id != p.source_task => {
                errors.push(
                    "source_task",
                    format!("the base model pairs with task {}, not {id}", p.source_task),
                );
                None
            }
            (Some(id), _) => Some(id),
            (None, Some(p)) => Some(p.source_task),
            (None, None) => {
                errors.push(
                    "source_task",
                    "a shared-gplvm model needs the task of the paired source demonstrations",
                );
                None
            }
        };
        let source = match source_task {
            Some(id) if id == task.id => {
                errors.push("source_task", "must be another task");
                None
            }
            Some(id) => match store::tasks::get(&mut reader, id).await? {
                None => {
                    errors.push("source_task", format!("no task {id}"));
                    None
                }
                some => some,
            },
            None => None,
        };
        // A transfer's cap: the request's max_iters, or the base model's.
        let transfer_iters = match (request.max_iters, &base) {
            (Some(n), _) => n as usize,
            (None, Some((_, stored))) => stored
                .model
                .settings()
                .options
                .get("max_iters")
                .and_then(Value::as_u64)
                .unwrap_or(500) as usize,
            (None, None) => 0,
        };
        if base.is_some() && !(1..=100_000).contains(&transfer_iters) {
            errors.push("max_iters", "must be in 1..=100000");
        }
        std::mem::take(&mut errors).into_result()?;
        let source = source.expect("source errors were returned above");
        let (source_dim, target_dim) = (source.parameter_dim as usize, task.parameter_dim as usize);
        let settings = match &base {
            Some((model, stored)) => {
                if model.latent_dim != request.latent_dim {
                    errors.push(
                        "latent_dim",
                        format!("the base model's is {}", model.latent_dim),
                    );
                }
                let bc_view = stored.model.settings().options.get("back_constraint");
                if bc_view.and_then(|c| c.get("view")) == Some(&json!(1)) {
                    errors.push(
                        "transfer_from",
                        "the base model is back-constrained on its target view, which a transfer replaces",
                    );
                }
                // The base's settings with this task's view width and the transfer's cap.
                let mut settings = stored.model.settings().clone();
                settings
                    .options
                    .insert("views".into(), json!([source_dim, target_dim]));
                settings
                    .options
                    .insert("max_iters".into(), json!(transfer_iters));
                settings
            }
            None => match request.kind.settings(
                request.latent_dim as usize,
                &core_options(&request, source_dim, target_dim),
                &super::motion::weight_layout(&task),
            ) {
                Ok(settings) => settings,
                Err(e) => {
                    let mut refused = FieldErrors::default();
                    refused.push(e.field, e.message);
                    return Err(refused.into_result().expect_err("an error was pushed"));
                }
            },
        };
        std::mem::take(&mut errors).into_result()?;
        // The pairs, in the base model's order for a transfer.
        let through = store::demonstrations::last_id(&mut reader, task.id).await?;
        let rows = shared_rows(
            &mut reader,
            task.id,
            source.id,
            base_pairing.as_ref(),
            through,
        )
        .await?;
        drop(reader);
        let shape = FitShape {
            demonstrations: rows.len(),
            weight_dim: source_dim + target_dim,
            context_dim: task.context.len(),
            trajectory: None,
        };
        if let Err(LatentError::InvalidSetting { field, message }) =
            settings.check_data(shape, &self.limits.budget)
        {
            errors.push(field, message);
        }
        std::mem::take(&mut errors).into_result()?;
        let plan = FitPlan {
            margin,
            seed: request.seed.unwrap_or(0),
            demonstrations_through: through,
            source_task: Some(source.id),
            transfer_from: base.map(|(model, _)| model.id),
        };
        self.queue_fit(task.id, request.latent_dim, settings, plan)
            .await
    }

    /// What the fit of a queued `shared-gplvm` model learns from: the pairs of
    /// its plan's demonstration set (in the base model's order for a
    /// transfer), the source view's width and, for a transfer, the base model
    /// and the L-BFGS cap its settings carry.
    pub(super) async fn shared_fit_data(
        &self,
        task: &Task,
        settings: &ModelSettings,
        plan: &FitPlan,
    ) -> ServiceResult<FitData> {
        let source_id = plan.source_task.ok_or_else(|| {
            ServiceError::Internal("a shared-gplvm model was queued without its source task".into())
        })?;
        let source = self.task(source_id).await?;
        let base = match plan.transfer_from {
            Some(id) => Some(self.stored_model(id).await?),
            None => None,
        };
        let mut reader = self.store.read().await?;
        let rows = shared_rows(
            &mut reader,
            task.id,
            source_id,
            base.as_ref().and_then(|b| b.pairing.as_ref()),
            plan.demonstrations_through,
        )
        .await?;
        drop(reader);
        // A transfer's cap is the `max_iters` its settings were given at creation.
        let transfer_iters = match base {
            Some(_) => Some(
                settings
                    .options
                    .get("max_iters")
                    .and_then(Value::as_u64)
                    .ok_or_else(|| {
                        ServiceError::Internal(
                            "a shared-gplvm transfer was queued without its max_iters".into(),
                        )
                    })? as usize,
            ),
            None => None,
        };
        Ok(FitData {
            pairing: Some(Pairing {
                source_task: source_id,
                source_demonstration_ids: rows.iter().map(|r| r.1).collect(),
                source_dim: source.parameter_dim as usize,
            }),
            demonstrations: rows.into_iter().map(|(id, _, c, w)| (id, c, w)).collect(),
            trajectories: None,
            transfer_iters,
            transfer: base,
        })
    }

    /// Maps poses of a `shared-gplvm` model's source task to this task's
    /// weights with their predictive variance. 409 unless the model is a ready
    /// shared model; 422 naming `poses[i]` for a pose of the wrong length.
    pub async fn map_poses(
        &self,
        task_id: i64,
        model_id: i64,
        request: MapRequest,
    ) -> ServiceResult<MappedPoses> {
        let model = self.model(task_id, model_id).await?;
        if !model.kind.pairs_views() {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is a {} model; only models of paired views (shared-gplvm) map poses",
                model.kind
            )));
        }
        if model.status != ModelStatus::Ready {
            return Err(ServiceError::Conflict(format!(
                "model {model_id} is {}, not ready",
                model.status
            )));
        }
        let stored: Arc<StoredModel> = self.stored_model(model_id).await?;
        let source_dim = stored
            .pairing
            .as_ref()
            .map(|p| p.source_dim)
            .ok_or_else(|| {
                ServiceError::Internal(format!("shared model {model_id} has no pairing"))
            })?;
        let mut errors = FieldErrors::default();
        if request.poses.is_empty() || request.poses.len() > MAX_MAP_POSES {
            errors.push(
                "poses",
                format!(
                    "needs 1 to {MAX_MAP_POSES} poses, got {}",
                    request.poses.len()
                ),
            );
        }
        for (i, pose) in request.poses.iter().enumerate() {
            errors.vector(&format!("poses[{i}]"), pose, source_dim);
        }
        std::mem::take(&mut errors).into_result()?;
        let mapped = self
            .on_blocking_pool("the map of the poses", move || {
                request
                    .poses
                    .iter()
                    .map(|pose| stored.model.map_view(0, 1, pose))
                    .collect::<Result<Vec<_>, _>>()
            })
            .await?
            .map_err(|e| ServiceError::Internal(format!("model {model_id} cannot map: {e}")))?;
        let mut out = MappedPoses {
            latent: Vec::with_capacity(mapped.len()),
            weights: Vec::with_capacity(mapped.len()),
            variance: Vec::with_capacity(mapped.len()),
        };
        for m in mapped {
            out.latent.push(m.latent);
            out.weights.push(m.mean);
            out.variance.push(m.variance);
        }
        Ok(out)
    }
}

/// The training rows of a `shared-gplvm` fit on task `task_id` from its
/// demonstrations with ids up to `through`: (id, source demonstration id,
/// context, source weights followed by the task's), in id order or, for a
/// transfer, in the order of the base model's `pairing`. 422 naming
/// `demonstrations` for unpaired demonstrations or pairs the base model was not
/// fitted on.
async fn shared_rows(
    reader: &mut store::Connection,
    task_id: i64,
    source_id: i64,
    base_pairing: Option<&Pairing>,
    through: i64,
) -> ServiceResult<Vec<(i64, i64, Vec<f64>, Vec<f64>)>> {
    let mut errors = FieldErrors::default();
    let points = store::demonstrations::all_points(reader, task_id, through).await?;
    let sources =
        store::demonstrations::source_weights(reader, task_id, source_id, through).await?;
    let unpaired: Vec<i64> = sources
        .iter()
        .filter(|(_, s)| s.is_none())
        .map(|(id, _)| *id)
        .collect();
    if !unpaired.is_empty() {
        errors.push(
            "demonstrations",
            format!("demonstrations {unpaired:?} have no source_demonstration in task {source_id}"),
        );
        return Err(errors.into_result().expect_err("an error was pushed"));
    }
    let mut rows: Vec<(i64, i64, Vec<f64>, Vec<f64>)> = points
        .into_iter()
        .zip(sources)
        .map(|((id, context, weights), (_, pair))| {
            let (source_id, source_weights) = pair.expect("unpaired were refused");
            let mut row = source_weights;
            row.extend(weights);
            (id, source_id, context, row)
        })
        .collect();
    let Some(pairing) = base_pairing else {
        return Ok(rows);
    };
    let mut ordered = Vec::with_capacity(rows.len());
    for source_id in &pairing.source_demonstration_ids {
        match rows.iter().position(|r| r.1 == *source_id) {
            Some(i) => ordered.push(rows.swap_remove(i)),
            None => {
                errors.push(
                    "demonstrations",
                    format!("no demonstration pairs with source demonstration {source_id}, which the base model was fitted on"),
                );
                break;
            }
        }
    }
    if errors.is_empty() && !rows.is_empty() {
        errors.push(
            "demonstrations",
            format!(
                "demonstrations {:?} pair with sources the base model was not fitted on",
                rows.iter().map(|r| r.0).collect::<Vec<_>>()
            ),
        );
    }
    errors.into_result()?;
    Ok(ordered)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::latent::{LatentKind, ModelSettings};

    #[test]
    fn core_options_name_views_by_index() {
        let request: NewModel = serde_json::from_value(json!({
            "kind": "shared-gplvm", "latent_dim": 2, "source_task": 1,
            "back_constraint": {"view": "target", "lengthscale": 2.5},
            "kernels": {"target": {"noise_floor": 0.01}}, "warm_iters": 3
        }))
        .unwrap();
        let options = core_options(&request, 18, 14);
        assert_eq!(options["views"], json!([18, 14]));
        assert_eq!(
            options["back_constraint"],
            json!({"view": 1, "lengthscale": 2.5})
        );
        assert_eq!(options["kernels"], json!([{}, {"noise_floor": 0.01}]));
        assert_eq!(options["warm_iters"], json!(3));
        let settings: ModelSettings = LatentKind::SharedGplvm
            .settings(
                2,
                &options,
                &crate::core::latent::WeightLayout::Other("raw"),
            )
            .unwrap();
        assert_eq!(settings.options["kernels"][1]["noise_floor"], json!(0.01));
    }
}
