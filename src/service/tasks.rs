//! Use cases of tasks and demonstrations.

use std::collections::HashSet;

use super::motion;
use super::{page, page_bounds, App, FieldErrors, ServiceError, ServiceResult};
use crate::api::{CreatedIds, Demonstration, Encoding, NewDemonstrations, NewTask, Page, Task};
use crate::core::budget::Budget;
use crate::core::primitives::{self, Dmp};
use crate::store::{self, demonstrations::NewDemonstrationRecord, to_json, Timestamp};

/// Largest parameter dimension D a task may have.
pub const MAX_PARAMETER_DIM: u64 = 100_000;
/// Largest number of context dimensions.
pub const MAX_CONTEXT_DIM: usize = 100;
/// Largest number of demonstrations in one upload.
pub const MAX_DEMONSTRATIONS_PER_UPLOAD: usize = 10_000;
/// Longest name or label.
pub const MAX_NAME_CHARS: usize = 200;

/// Validates a new task and returns (encoding with defaults resolved, D).
fn validate_task(task: &NewTask, budget: &Budget) -> ServiceResult<(Encoding, u64)> {
    let mut errors = FieldErrors::default();
    if task.name.trim().is_empty() {
        errors.push("name", "must not be empty");
    }
    errors.text("name", Some(&task.name), MAX_NAME_CHARS);
    if task.context.len() > MAX_CONTEXT_DIM {
        errors.push(
            "context",
            format!("has more than {MAX_CONTEXT_DIM} dimensions"),
        );
    }
    let mut names = HashSet::new();
    for (i, dim) in task.context.iter().enumerate() {
        if dim.name.trim().is_empty() {
            errors.push(format!("context[{i}].name"), "must not be empty");
        }
        errors.text(
            &format!("context[{i}].name"),
            Some(&dim.name),
            MAX_NAME_CHARS,
        );
        if !names.insert(dim.name.as_str()) {
            errors.push(format!("context[{i}].name"), "is used twice");
        }
        if !dim.lower.is_finite() || !dim.upper.is_finite() || dim.lower >= dim.upper {
            errors.push(
                format!("context[{i}]"),
                "needs finite bounds with lower < upper",
            );
        }
    }
    let dof = match (&task.encoding, &task.trajectory) {
        (Encoding::Raw { .. }, Some(_)) => {
            errors.push("trajectory", "must be absent for encoding kind raw");
            0
        }
        (Encoding::Raw { .. }, None) => 0,
        (_, None) => {
            errors.push("trajectory", "is required for encodings promp and dmp");
            0
        }
        (_, Some(shape)) => {
            if !(1..=100).contains(&shape.dof) {
                errors.push("trajectory.dof", "must be between 1 and 100");
            }
            if !(2..=100_000).contains(&shape.steps) {
                errors.push("trajectory.steps", "must be between 2 and 100000");
            }
            if !(shape.dt.is_finite() && shape.dt > 0.0) {
                errors.push("trajectory.dt", "must be a positive number");
            }
            shape.dof as u64
        }
    };
    let (encoding, parameter_dim) = match &task.encoding {
        Encoding::Promp { basis } => {
            if !(1..=1000).contains(basis) {
                errors.push("encoding.basis", "must be between 1 and 1000");
            }
            (task.encoding.clone(), dof * *basis as u64)
        }
        Encoding::Dmp {
            basis,
            alpha,
            beta,
            alpha_z,
            scale_amplitude,
            start,
            goal,
        } => {
            if !(1..=1000).contains(basis) {
                errors.push("encoding.basis", "must be between 1 and 1000");
            }
            let beta = beta.unwrap_or(Dmp::default_beta(*alpha));
            let alpha_z = alpha_z.unwrap_or(Dmp::default_alpha_z(*alpha));
            for (field, value) in [
                ("encoding.alpha", *alpha),
                ("encoding.beta", beta),
                ("encoding.alpha_z", alpha_z),
            ] {
                if !(value.is_finite() && value > 0.0) {
                    errors.push(field, "must be a positive number");
                }
            }
            for (field, point) in [("encoding.start", start), ("encoding.goal", goal)] {
                if let Some(point) = point {
                    errors.vector(field, point, dof as usize);
                }
            }
            let resolved = Encoding::Dmp {
                basis: *basis,
                alpha: *alpha,
                beta: Some(beta),
                alpha_z: Some(alpha_z),
                scale_amplitude: *scale_amplitude,
                start: start.clone(),
                goal: goal.clone(),
            };
            (resolved, dof * *basis as u64)
        }
        Encoding::Raw { dim } => {
            if *dim == 0 {
                errors.push("encoding.dim", "must be at least 1");
            }
            (task.encoding.clone(), *dim as u64)
        }
    };
    if parameter_dim > MAX_PARAMETER_DIM {
        errors.push(
            "encoding",
            format!("gives {parameter_dim} parameters, more than {MAX_PARAMETER_DIM}"),
        );
    }
    if let Some(bounds) = &task.bounds {
        if errors.is_empty() {
            errors.vector("bounds.lower", &bounds.lower, parameter_dim as usize);
            errors.vector("bounds.upper", &bounds.upper, parameter_dim as usize);
        }
        for (i, (lo, hi)) in bounds.lower.iter().zip(&bounds.upper).enumerate() {
            if lo >= hi {
                errors.push(format!("bounds.lower[{i}]"), "must be below bounds.upper");
            }
        }
    }
    if let (true, Some(shape), Encoding::Promp { basis } | Encoding::Dmp { basis, .. }) =
        (errors.is_empty(), &task.trajectory, &encoding)
    {
        let cost =
            primitives::decode_cost(shape.steps as usize, shape.dof as usize, *basis as usize);
        if let Err(e) = budget.check(&cost) {
            errors.push(cost.field, e.message);
        }
    }
    errors.into_result()?;
    Ok((encoding, parameter_dim))
}

/// Demonstrations a page holds at most when it carries their images.
pub const MAX_IMAGE_PAGE: i64 = 20;

impl App {
    /// Creates a task.
    pub async fn create_task(&self, task: NewTask) -> ServiceResult<Task> {
        let (encoding, parameter_dim) = validate_task(&task, &self.limits.budget)?;
        let record = store::tasks::NewTaskRecord {
            name: task.name.clone(),
            context_json: to_json(&task.context),
            context_dim: task.context.len() as i64,
            trajectory_json: task.trajectory.as_ref().map(to_json),
            encoding_kind: match encoding {
                Encoding::Promp { .. } => "promp",
                Encoding::Dmp { .. } => "dmp",
                Encoding::Raw { .. } => "raw",
            },
            encoding_json: to_json(&encoding),
            parameter_dim: parameter_dim as i64,
            bounds_json: task.bounds.as_ref().map(to_json),
            metadata_json: to_json(&task.metadata.unwrap_or_default()),
        };
        let mut tx = self.store.begin_write().await?;
        let id = store::tasks::insert(&mut tx, &record, Timestamp::now()).await?;
        tx.commit().await?;
        tracing::info!(task_id = id, name = %task.name, parameter_dim, "task created");
        self.task(id).await
    }

    /// The task with this id.
    pub async fn task(&self, task_id: i64) -> ServiceResult<Task> {
        store::tasks::get(&mut *self.store.read().await?, task_id)
            .await?
            .ok_or_else(|| ServiceError::NotFound(format!("no task {task_id}")))
    }

    /// A page of tasks.
    pub async fn list_tasks(
        &self,
        limit: Option<i64>,
        after: Option<i64>,
    ) -> ServiceResult<Page<Task>> {
        let (after, limit) = page_bounds(limit, after)?;
        let items = store::tasks::list(&mut *self.store.read().await?, after, limit + 1).await?;
        Ok(page(items, limit, |t| t.id))
    }

    /// Validates, encodes and stores demonstrations, all or nothing.
    pub async fn add_demonstrations(
        &self,
        task_id: i64,
        upload: NewDemonstrations,
    ) -> ServiceResult<CreatedIds> {
        let task = self.task(task_id).await?;
        let d = task.parameter_dim as usize;
        let mut errors = FieldErrors::default();
        if upload.demonstrations.is_empty() {
            errors.push("demonstrations", "must contain at least one demonstration");
        }
        if upload.demonstrations.len() > MAX_DEMONSTRATIONS_PER_UPLOAD {
            errors.push(
                "demonstrations",
                format!("has more than {MAX_DEMONSTRATIONS_PER_UPLOAD} entries"),
            );
        }
        let mut records = Vec::with_capacity(upload.demonstrations.len());
        // (upload index, source id): checked below, also for items refused earlier.
        let mut sources: Vec<(usize, i64)> = Vec::new();
        for (i, demo) in upload.demonstrations.into_iter().enumerate() {
            let field = format!("demonstrations[{i}]");
            sources.extend(demo.source_demonstration.map(|s| (i, s)));
            errors.context(&format!("{field}.context"), &demo.context, &task.context);
            errors.text(
                &format!("{field}.label"),
                demo.label.as_deref(),
                MAX_NAME_CHARS,
            );
            if demo.reward.is_some_and(|r| !r.is_finite()) {
                errors.push(format!("{field}.reward"), "must be a finite number");
            }
            if let Some(image) = &demo.image {
                super::perception::check_image(&mut errors, &format!("{field}.image"), image);
            }
            let encoded = match (&demo.trajectory, &demo.weights, &task.encoding) {
                (Some(_), Some(_), _) | (None, None, _) => {
                    errors.push(&field, "needs exactly one of trajectory and weights");
                    continue;
                }
                (Some(_), None, Encoding::Raw { .. }) => {
                    errors.push(
                        format!("{field}.trajectory"),
                        "raw tasks take weights, not trajectories",
                    );
                    continue;
                }
                (None, Some(weights), _) => {
                    errors.vector(&format!("{field}.weights"), weights, d);
                    motion::Encoded {
                        weights: weights.clone(),
                        start: None,
                        goal: None,
                    }
                }
                (Some(trajectory), None, _) => {
                    let dof = task.trajectory.as_ref().map_or(0, |t| t.dof as usize);
                    if let Some((row, values)) =
                        trajectory.iter().enumerate().find(|(_, r)| r.len() != dof)
                    {
                        errors.push(
                            format!("{field}.trajectory[{row}]"),
                            format!("has {} values, expected dof = {dof}", values.len()),
                        );
                        continue;
                    }
                    match motion::encode(&task, trajectory) {
                        Ok(encoded) => encoded,
                        Err(e) => {
                            errors.push(format!("{field}.trajectory"), e.to_string());
                            continue;
                        }
                    }
                }
            };
            records.push(NewDemonstrationRecord {
                context: demo.context,
                weights: encoded.weights,
                trajectory: demo.trajectory,
                start: encoded.start,
                goal: encoded.goal,
                reward: demo.reward,
                label: demo.label,
                source_demonstration: demo.source_demonstration,
                image: demo.image,
            });
        }
        // A source must be a demonstration of another task.
        if !sources.is_empty() {
            let ids: Vec<i64> = sources.iter().map(|s| s.1).collect();
            let found =
                store::demonstrations::tasks_of(&mut *self.store.read().await?, &ids).await?;
            for (i, source) in sources {
                let field = format!("demonstrations[{i}].source_demonstration");
                match found.iter().find(|f| f.0 == source) {
                    None => errors.push(field, format!("no demonstration {source}")),
                    Some(&(_, task)) if task == task_id => errors.push(
                        field,
                        format!("demonstration {source} is of this task; a source is of another"),
                    ),
                    Some(_) => {}
                }
            }
        }
        errors.into_result()?;
        let mut tx = self.store.begin_write().await?;
        let now = tx.now();
        let mut ids = Vec::with_capacity(records.len());
        for record in &records {
            ids.push(store::demonstrations::insert(&mut tx, task_id, record, now).await?);
        }
        tx.commit().await?;
        tracing::info!(task_id, count = ids.len(), "demonstrations added");
        Ok(CreatedIds { ids })
    }

    /// A page of a task's demonstrations.
    pub async fn list_demonstrations(
        &self,
        task_id: i64,
        limit: Option<i64>,
        after: Option<i64>,
        include_images: bool,
    ) -> ServiceResult<Page<Demonstration>> {
        let (after, limit) = page_bounds(limit, after)?;
        if include_images && limit > MAX_IMAGE_PAGE {
            let mut errors = FieldErrors::default();
            errors.push(
                "limit",
                format!("must be at most {MAX_IMAGE_PAGE} with include_images (an image may hold 49,152 numbers)"),
            );
            errors.into_result()?;
        }
        self.task(task_id).await?;
        let items = store::demonstrations::list(
            &mut *self.store.read().await?,
            task_id,
            after,
            limit + 1,
            include_images,
        )
        .await?;
        Ok(page(items, limit, |d| d.id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::{ContextDim, TrajectoryShape};

    fn promp_task() -> NewTask {
        NewTask {
            name: "reach".into(),
            context: vec![ContextDim {
                name: "y".into(),
                lower: -1.0,
                upper: 1.0,
            }],
            trajectory: Some(TrajectoryShape {
                dof: 3,
                steps: 30,
                dt: 0.1,
            }),
            encoding: Encoding::Promp { basis: 15 },
            bounds: None,
            metadata: None,
        }
    }

    fn fields(result: ServiceResult<(Encoding, u64)>) -> Vec<String> {
        match result {
            Err(ServiceError::Validation(errors)) => errors.into_iter().map(|e| e.field).collect(),
            other => panic!("expected a validation error, got {other:?}"),
        }
    }

    #[test]
    fn parameter_dim_follows_the_encoding() {
        assert_eq!(
            validate_task(&promp_task(), &Budget::default()).unwrap().1,
            45
        );
        let mut raw = promp_task();
        raw.trajectory = None;
        raw.encoding = Encoding::Raw { dim: 7 };
        assert_eq!(validate_task(&raw, &Budget::default()).unwrap().1, 7);
    }

    #[test]
    fn dmp_defaults_are_resolved() {
        let mut task = promp_task();
        task.encoding = serde_json::from_str(r#"{"kind":"dmp","basis":5}"#).unwrap();
        let (encoding, d) = validate_task(&task, &Budget::default()).unwrap();
        assert_eq!(d, 15);
        let Encoding::Dmp { beta, alpha_z, .. } = encoding else {
            panic!("dmp expected")
        };
        assert_eq!(beta, Some(25.0 / 4.0));
        assert_eq!(alpha_z, Some(25.0 / 3.0));
    }

    #[test]
    fn bad_tasks_name_their_fields() {
        let mut task = promp_task();
        task.context[0].lower = 2.0;
        task.trajectory.as_mut().unwrap().dt = 0.0;
        task.name = " ".into();
        assert_eq!(
            fields(validate_task(&task, &Budget::default())),
            ["name", "context[0]", "trajectory.dt"]
        );
        let mut task = promp_task();
        task.trajectory = None;
        assert_eq!(
            fields(validate_task(&task, &Budget::default())),
            ["trajectory"]
        );
        let mut task = promp_task();
        task.bounds = Some(crate::api::Bounds {
            lower: vec![0.0; 44],
            upper: vec![1.0; 45],
        });
        assert_eq!(
            fields(validate_task(&task, &Budget::default())),
            ["bounds.lower"]
        );
    }
}
