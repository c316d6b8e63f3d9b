//! The dashboard's reads (`/ui`): overviews, learning curves by cursor, the
//! optimiser's telemetry over generations, demonstrations as motions and the
//! trials as CSV. Each is a bounded number of queries, whatever the run's size.

use serde::Serialize;

use super::{App, ServiceError, ServiceResult};
use crate::api::{Demonstration, Trial, TrialState};
use crate::core::optimizer::{self, OptimizerState};
use crate::store::{self, runs::RunOverview, trials::CurvePoint};

/// Runs the dashboard lists at most (newest first).
pub const RUN_OVERVIEW_LIMIT: i64 = 500;
/// Tells one curve read returns at most; the client reads on from the cursor.
pub const CURVE_CHUNK: i64 = 50_000;
/// Snapshots the telemetry history is thinned to.
pub const TELEMETRY_POINTS: i64 = 200;
/// Demonstrations the dashboard reads at most (the model page's latent points).
pub const DEMONSTRATION_LIMIT: usize = 2_000;
/// Demonstrations the task page plots (and decodes) at most.
pub const PLOTTED_DEMONSTRATIONS: usize = 200;

/// Completed trials after a cursor, in tell order, and the cursor to read on from.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    /// Trial ids.
    pub id: Vec<i64>,
    /// Ask numbers.
    pub number: Vec<i64>,
    /// Rewards.
    pub reward: Vec<f64>,
    /// Success flags (`null` when the tell carried none).
    pub success: Vec<Option<bool>>,
    /// Where the next read starts (`completed_at/id` of the last tell), or the
    /// cursor given when nothing is new.
    pub cursor: String,
    /// True when more tells follow right away (the read was capped).
    pub more: bool,
}

/// The optimiser's numeric telemetry per stored snapshot, oldest first.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TelemetryHistory {
    /// Generation of each snapshot.
    pub generation: Vec<i64>,
    /// Each numeric telemetry field (nested fields joined with `.`, array
    /// entries with `[i]`) per snapshot, `null` where a snapshot lacks it.
    pub series: std::collections::BTreeMap<String, Vec<Option<f64>>>,
}

/// A demonstration with its motion: the uploaded or decoded trajectory.
#[derive(Debug, Clone, Serialize)]
pub struct DemonstrationMotion {
    /// Demonstration id.
    pub id: i64,
    /// Its context.
    pub context: Vec<f64>,
    /// Its weights.
    pub weights: Vec<f64>,
    /// Rows of dof values (absent for `raw` tasks).
    pub trajectory: Option<Vec<Vec<f64>>>,
}

impl App {
    /// The newest runs (of one task, if given) with counts and best reward.
    pub async fn run_overview(&self, task_id: Option<i64>) -> ServiceResult<Vec<RunOverview>> {
        Ok(
            store::runs::overview(&mut *self.store.read().await?, task_id, RUN_OVERVIEW_LIMIT)
                .await?,
        )
    }

    /// The run's tells after `cursor` (from the start when `None`), at most
    /// [`CURVE_CHUNK`].
    pub async fn curve(&self, run_id: i64, cursor: Option<&str>) -> ServiceResult<Curve> {
        self.run_spec(run_id).await?;
        let after = cursor.map(parse_cursor).transpose()?;
        let points =
            store::trials::curve(&mut *self.store.read().await?, run_id, after, CURVE_CHUNK)
                .await?;
        let cursor = points
            .last()
            .map(|p| format!("{}/{}", p.completed_at, p.id))
            .unwrap_or_else(|| cursor.unwrap_or_default().to_owned());
        let more = points.len() as i64 == CURVE_CHUNK;
        let column = |f: fn(&CurvePoint) -> i64| points.iter().map(f).collect();
        Ok(Curve {
            id: column(|p| p.id),
            number: column(|p| p.number),
            reward: points.iter().map(|p| p.reward).collect(),
            success: points.iter().map(|p| p.success).collect(),
            cursor,
            more,
        })
    }

    /// The `limit` most recent late tells of a run.
    pub async fn late_tells(&self, run_id: i64, limit: i64) -> ServiceResult<Vec<Trial>> {
        self.run_spec(run_id).await?;
        Ok(store::trials::late_tells(&mut *self.store.read().await?, run_id, limit).await?)
    }

    /// The optimiser's telemetry over its stored snapshots, thinned to
    /// [`TELEMETRY_POINTS`]: the sampling family's own telemetry, or the
    /// model-based optimiser's (its kernel, LML and N as of each refit).
    pub async fn telemetry_history(&self, run_id: i64) -> ServiceResult<TelemetryHistory> {
        let run = self.run_spec(run_id).await?;
        let snapshots = store::optimizer_states::history(
            &mut *self.store.read().await?,
            run_id,
            TELEMETRY_POINTS,
        )
        .await?;
        let mut history = TelemetryHistory::default();
        for (index, (generation, version, json)) in snapshots.iter().enumerate() {
            if *version != optimizer::STATE_FORMAT_VERSION {
                return Err(ServiceError::Internal(format!(
                    "run {run_id} has optimiser state format {version}, this server reads {}",
                    optimizer::STATE_FORMAT_VERSION
                )));
            }
            let state: OptimizerState = store::from_json("optimizer_states.state_json", json)?;
            let telemetry = match (&run.model, state.telemetry()) {
                (Some(hooks), _) => {
                    let mut telemetry = hooks.telemetry(run_id, &state, 0);
                    if let Some(fields) = telemetry.as_object_mut() {
                        // Values of now, not of the snapshot.
                        for now in ["observations", "last_ask", "refit_pending"] {
                            fields.remove(now);
                        }
                    }
                    telemetry
                }
                (None, Some(telemetry)) => serde_json::to_value(telemetry).unwrap_or_default(),
                (None, None) => serde_json::Value::Null,
            };
            history.generation.push(*generation);
            let mut fields = Vec::new();
            numeric_fields(&telemetry, String::new(), &mut fields);
            for (name, value) in fields {
                if name == "generation" {
                    continue;
                }
                let series = history.series.entry(name).or_default();
                series.resize(index, None);
                series.push(Some(value));
            }
        }
        for series in history.series.values_mut() {
            series.resize(history.generation.len(), None);
        }
        Ok(history)
    }

    /// How many demonstrations a task has (counted up to
    /// [`DEMONSTRATION_LIMIT`]) and the first [`PLOTTED_DEMONSTRATIONS`] with
    /// their trajectories (decoded from the weights when none was uploaded).
    pub async fn demonstration_motions(
        &self,
        task_id: i64,
    ) -> ServiceResult<(usize, Vec<DemonstrationMotion>)> {
        let task = self.task(task_id).await?;
        let mut demonstrations = self.all_demonstrations(task_id).await?;
        let count = demonstrations.len();
        demonstrations.truncate(PLOTTED_DEMONSTRATIONS);
        // One codec for the page (a DMP task's mean start/goal is one read).
        let codec = if demonstrations.iter().any(|d| d.trajectory.is_none()) {
            self.codec_of(&task).await?
        } else {
            None
        };
        let mut motions = Vec::with_capacity(demonstrations.len());
        for demonstration in demonstrations {
            let trajectory = match (demonstration.trajectory, &codec) {
                (Some(trajectory), _) => Some(trajectory),
                (None, Some(codec)) => Some(super::motion::decode_trajectory(
                    &task,
                    codec,
                    &demonstration.weights,
                )?),
                (None, None) => None,
            };
            motions.push(DemonstrationMotion {
                id: demonstration.id,
                context: demonstration.context,
                weights: demonstration.weights,
                trajectory,
            });
        }
        Ok((count, motions))
    }

    /// Up to [`DEMONSTRATION_LIMIT`] demonstrations of a task, in id order (the
    /// order latent models fit them in).
    pub async fn all_demonstrations(&self, task_id: i64) -> ServiceResult<Vec<Demonstration>> {
        let mut all = Vec::new();
        let mut after = None;
        loop {
            let page = self
                .list_demonstrations(task_id, Some(1000), after, false)
                .await?;
            all.extend(page.items);
            match page.next_after {
                Some(next) if all.len() < DEMONSTRATION_LIMIT => after = Some(next),
                _ => break,
            }
        }
        all.truncate(DEMONSTRATION_LIMIT);
        Ok(all)
    }

    /// Every trial of a run (of one state, if given) as CSV, in id order, read
    /// a page of 1000 at a time.
    pub async fn trials_csv(
        &self,
        run_id: i64,
        state: Option<TrialState>,
    ) -> ServiceResult<String> {
        let mut csv = String::from(
            "id,number,state,generation,worker,reward,success,late,context,latent,\
             created_at,completed_at,fail_reason\n",
        );
        let mut after = None;
        loop {
            let page = self.list_trials(run_id, state, Some(1000), after).await?;
            for trial in &page.items {
                csv_row(&mut csv, trial);
            }
            match page.next_after {
                Some(next) => after = Some(next),
                None => break,
            }
        }
        Ok(csv)
    }
}

/// `completed_at/id` back into its parts.
fn parse_cursor(cursor: &str) -> ServiceResult<(&str, i64)> {
    cursor
        .rsplit_once('/')
        .and_then(|(at, id)| Some((at, id.parse().ok()?)))
        .ok_or_else(|| {
            ServiceError::Validation(vec![crate::api::FieldError {
                field: "cursor".into(),
                message: "must be a cursor returned by an earlier read".into(),
            }])
        })
}

/// Every finite number in `value`, named by its path.
fn numeric_fields(value: &serde_json::Value, path: String, out: &mut Vec<(String, f64)>) {
    match value {
        serde_json::Value::Number(n) => {
            if let Some(x) = n.as_f64().filter(|x| x.is_finite()) {
                out.push((path, x));
            }
        }
        serde_json::Value::Object(fields) => {
            for (key, value) in fields {
                let name = if path.is_empty() {
                    key.clone()
                } else {
                    format!("{path}.{key}")
                };
                numeric_fields(value, name, out);
            }
        }
        serde_json::Value::Array(items) => {
            for (i, item) in items.iter().enumerate() {
                numeric_fields(item, format!("{path}[{i}]"), out);
            }
        }
        _ => {}
    }
}

/// Appends one CSV row: vectors as `;`-separated numbers, text fields quoted.
fn csv_row(csv: &mut String, trial: &Trial) {
    use std::fmt::Write;
    let vector = |v: &[f64]| v.iter().map(f64::to_string).collect::<Vec<_>>().join(";");
    let optional = |v: Option<String>| v.unwrap_or_default();
    let _ = writeln!(
        csv,
        "{},{},{},{},{},{},{},{},{},{},{},{},{}",
        trial.id,
        trial.number,
        trial.state,
        trial.generation,
        csv_text(trial.worker.as_deref().unwrap_or_default()),
        optional(trial.reward.map(|r| r.to_string())),
        optional(trial.success.map(|s| s.to_string())),
        trial.late,
        vector(&trial.context),
        trial.latent.as_deref().map(vector).unwrap_or_default(),
        trial.created_at,
        optional(trial.completed_at.clone()),
        csv_text(trial.fail_reason.as_deref().unwrap_or_default()),
    );
}

/// A CSV field: quoted, with inner quotes doubled, when it needs quoting; a
/// leading `=`, `+`, `-` or `@` is prefixed with `'` so spreadsheets do not
/// run it as a formula.
fn csv_text(text: &str) -> String {
    let text = if text.starts_with(['=', '+', '-', '@']) {
        format!("'{text}")
    } else {
        text.to_owned()
    };
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numeric_fields_are_flattened_by_path() {
        let mut out = Vec::new();
        let value = serde_json::json!({"kl": 0.5, "name": "x", "h": {"ls": [1.0, 2.0]}, "n": null});
        numeric_fields(&value, String::new(), &mut out);
        assert_eq!(
            out,
            vec![
                ("h.ls[0]".to_owned(), 1.0),
                ("h.ls[1]".to_owned(), 2.0),
                ("kl".to_owned(), 0.5)
            ]
        );
    }

    #[test]
    fn csv_text_is_quoted_and_defused() {
        assert_eq!(csv_text("w1"), "w1");
        assert_eq!(csv_text("a,b"), "\"a,b\"");
        assert_eq!(csv_text("say \"hi\""), "\"say \"\"hi\"\"\"");
        assert_eq!(csv_text("=SUM(A1)"), "'=SUM(A1)");
    }

    #[test]
    fn cursors_round_trip_and_garbage_is_refused() {
        assert_eq!(
            parse_cursor("2026-12-13T14:00:00.000Z/42").unwrap(),
            ("2026-12-13T14:00:00.000Z", 42)
        );
        assert!(parse_cursor("nonsense").is_err());
        assert!(parse_cursor("a/b").is_err());
    }
}
