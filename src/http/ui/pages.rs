//! The dashboard's pages and the JSON they poll.

use axum::extract::{Extension, RawQuery, State};
use axum::http::StatusCode;
use axum::response::Response;
use axum::Json;
use serde::Deserialize;
use serde_json::{json, Value};

use super::html::{esc, number, Html, Viewer};
use super::{page_response, TrialFilter, UiState};
use crate::api::{Run, Task, Trial, TrialState};
use crate::http::extract::{PathIds, QueryParams};
use crate::http::Problem;
use crate::store::runs::RunOverview;

/// Rows of the trials table per page.
const TRIAL_PAGE: i64 = 50;
/// Leases a run page lists (and `live` returns) at most.
const LEASES_SHOWN: i64 = 100;
/// Late tells a run page lists at most.
const LATE_SHOWN: i64 = 20;
/// Runs a comparison takes.
const COMPARE_RUNS: std::ops::RangeInclusive<usize> = 2..=6;

fn html_page(title: &str, viewer: &Viewer, body: Html, data: Value) -> Response {
    page_response(StatusCode::OK, body.finish(title, viewer, data))
}

fn link(href: &str, text: &str) -> String {
    format!("<a href=\"{}\">{}</a>", esc(href), esc(text))
}

fn kind_of<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_value(value)
        .ok()
        .and_then(|v| match v {
            Value::String(s) => Some(s),
            Value::Object(o) => o.get("kind").and_then(Value::as_str).map(str::to_owned),
            _ => None,
        })
        .unwrap_or_default()
}

fn context_label(task: &Task) -> String {
    if task.context.is_empty() {
        return "none".into();
    }
    task.context
        .iter()
        .map(|c| {
            format!(
                "{} ∈ [{}, {}]",
                c.name,
                number(Some(c.lower)),
                number(Some(c.upper))
            )
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn vector(values: &[f64]) -> String {
    values
        .iter()
        .map(|v| number(Some(*v)))
        .collect::<Vec<_>>()
        .join(", ")
}

/// What the charts need of a task.
fn task_data(task: &Task) -> Value {
    json!({
        "id": task.id,
        "name": task.name,
        "context": task.context,
        "trajectory": task.trajectory,
        "parameter_dim": task.parameter_dim,
    })
}

/// `GET /ui`: every task with its counts.
pub async fn tasks(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
) -> Result<Response, Problem> {
    let tasks = ui.app.list_tasks(Some(1000), None).await?;
    let rows: Vec<Vec<String>> = tasks
        .items
        .iter()
        .map(|t| {
            vec![
                link(&format!("/ui/tasks/{}", t.id), &t.id.to_string()),
                link(&format!("/ui/tasks/{}", t.id), &t.name),
                esc(&kind_of(&t.encoding)),
                esc(&context_label(t)),
                t.parameter_dim.to_string(),
                format!("<span class=\"demonstrations\">{}</span>", t.demonstrations),
                format!("<span class=\"models\">{}</span>", t.models),
                format!("<span class=\"runs\">{}</span>", t.runs),
            ]
        })
        .collect();
    let mut body = Html::default();
    body.table(
        "tasks",
        &[
            "id",
            "name",
            "encoding",
            "context",
            "D",
            "demonstrations",
            "models",
            "runs",
        ],
        &rows,
    );
    if tasks.next_after.is_some() {
        body.push("<p>Showing the first 1000 tasks.</p>");
    }
    Ok(html_page("tasks", &viewer, body, json!({"page": "tasks"})))
}

fn run_rows(runs: &[RunOverview], with_task: bool, compare: bool) -> Vec<Vec<String>> {
    runs.iter()
        .map(|r| {
            let mut row = Vec::new();
            if compare {
                row.push(format!(
                    "<input type=\"checkbox\" name=\"run\" value=\"{}\" class=\"compare-pick\">",
                    r.id
                ));
            }
            row.push(link(&format!("/ui/runs/{}", r.id), &r.id.to_string()));
            if with_task {
                row.push(link(&format!("/ui/tasks/{}", r.task_id), &r.task_name));
            }
            let cell = |field: &str, value: String| {
                format!(
                    "<span data-run=\"{}\" data-field=\"{field}\">{value}</span>",
                    r.id
                )
            };
            row.extend([
                esc(&r.optimizer_kind),
                match r.model_id {
                    Some(m) => link(
                        &format!("/ui/tasks/{}/models/{m}", r.task_id),
                        &format!("latent of model {m}"),
                    ),
                    None => "weights".into(),
                },
                cell("state", esc(r.state.as_str())),
                cell("generation", r.generation.to_string()),
                cell("leased", r.counts.leased.to_string()),
                cell("completed", r.counts.completed.to_string()),
                cell("failed", r.counts.failed.to_string()),
                cell("expired", r.counts.expired.to_string()),
                cell("best", number(r.best_reward)),
            ]);
            row
        })
        .collect()
}

const RUN_COLUMNS: &[&str] = &[
    "optimizer",
    "space",
    "state",
    "generation",
    "leased",
    "completed",
    "failed",
    "expired",
    "best reward",
];

/// `GET /ui/tasks/{task_id}`: the task, its demonstrations plotted, its models and runs.
pub async fn task(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
    PathIds(task_id): PathIds<i64>,
) -> Result<Response, Problem> {
    let task = ui.app.task(task_id).await?;
    let (demonstration_count, demonstrations) = ui.app.demonstration_motions(task_id).await?;
    let models = ui.app.list_models(task_id, Some(1000), None).await?;
    let runs = ui.app.run_overview(Some(task_id)).await?;
    let mut body = Html::default();
    body.fmt(format_args!(
        "<p class=\"facts\">encoding <b>{}</b> · D = {} · context {} · {}</p>",
        esc(&kind_of(&task.encoding)),
        task.parameter_dim,
        esc(&context_label(&task)),
        match &task.trajectory {
            Some(t) => format!(
                "{} dof × {} steps, dt = {}",
                t.dof,
                t.steps,
                number(Some(t.dt))
            ),
            None => "no trajectory (raw weights)".into(),
        }
    ));
    body.fmt(format_args!(
        "<h2>demonstrations (<span id=\"demo-count\">{}</span>)</h2>\
         <p class=\"hint\">the first 200 plotted, coloured by the first context dimension (blue: lower bound, red: upper)</p>\
         <label>dof <select id=\"demo-dof\"></select></label><div id=\"demo-plot\" class=\"chart\"></div>",
        demonstration_count
    ));
    body.push("<h2>latent models</h2>");
    let model_rows: Vec<Vec<String>> = models
        .items
        .iter()
        .map(|m| {
            vec![
                link(
                    &format!("/ui/tasks/{task_id}/models/{}", m.id),
                    &m.id.to_string(),
                ),
                esc(&kind_of(&m.kind)),
                m.latent_dim.to_string(),
                esc(m.status.as_str()),
                m.iterations.to_string(),
                number(m.log_likelihood),
            ]
        })
        .collect();
    body.table(
        "models",
        &["id", "kind", "Q", "status", "iterations", "log-likelihood"],
        &model_rows,
    );
    body.push("<h2>runs</h2><form method=\"get\" action=\"/ui/compare\" id=\"compare-form\">");
    let mut columns = vec!["compare", "id"];
    columns.extend_from_slice(RUN_COLUMNS);
    body.table("runs", &columns, &run_rows(&runs, false, true));
    body.push("<button type=\"submit\" id=\"compare\">compare 2–6 selected runs</button></form>");
    let data = json!({
        "page": "task",
        "task": task_data(&task),
        "demonstrations": demonstrations,
    });
    Ok(html_page(
        &format!("task {}: {}", task.id, task.name),
        &viewer,
        body,
        data,
    ))
}

/// `GET /ui/runs`: the newest runs of every task, their state kept live.
pub async fn runs(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
) -> Result<Response, Problem> {
    let runs = ui.app.run_overview(None).await?;
    let mut body = Html::default();
    let mut columns = vec!["id", "task"];
    columns.extend_from_slice(RUN_COLUMNS);
    body.table("runs", &columns, &run_rows(&runs, true, false));
    body.fmt(format_args!(
        "<p class=\"hint\">the newest {} runs; counts refresh every 2 s</p>",
        crate::service::dashboard::RUN_OVERVIEW_LIMIT
    ));
    Ok(html_page("runs", &viewer, body, json!({"page": "runs"})))
}

/// `GET /ui/api/runs`: the run overview as JSON, for the runs page's refresh.
pub async fn runs_json(State(ui): State<UiState>) -> Result<Json<Value>, Problem> {
    let runs = ui.app.run_overview(None).await?;
    Ok(Json(Value::Array(
        runs.iter()
            .map(|r| {
                json!({
                    "id": r.id, "state": r.state, "generation": r.generation,
                    "leased": r.counts.leased, "completed": r.counts.completed,
                    "failed": r.counts.failed, "expired": r.counts.expired,
                    "best": r.best_reward.map(|b| number(Some(b))),
                })
            })
            .collect(),
    )))
}

fn summary(run: &Run) -> Value {
    json!({
        "state": run.state,
        "generation": run.generation,
        "trials": run.trials,
        "late_tells": run.late_tells,
        "best_reward": run.best_reward,
        "best_trial_id": run.best_trial_id,
        "success_rate": run.success_rate,
    })
}

fn trial_rows(trials: &[Trial]) -> Vec<Vec<String>> {
    trials
        .iter()
        .map(|t| {
            vec![
                t.id.to_string(),
                t.number.to_string(),
                format!("<span class=\"state-{0}\">{0}</span>", t.state.as_str()),
                t.generation.to_string(),
                esc(t.worker.as_deref().unwrap_or("")),
                number(t.reward),
                t.success.map_or(String::new(), |s| s.to_string()),
                if t.late { "late".into() } else { String::new() },
                esc(&vector(&t.context)),
            ]
        })
        .collect()
}

const TRIAL_COLUMNS: &[&str] = &[
    "id",
    "number",
    "state",
    "generation",
    "worker",
    "reward",
    "success",
    "late",
    "context",
];

fn lease_rows(leases: &[Trial]) -> Vec<Vec<String>> {
    leases
        .iter()
        .map(|t| {
            vec![
                t.id.to_string(),
                t.number.to_string(),
                esc(t.worker.as_deref().unwrap_or("")),
                t.generation.to_string(),
                esc(&t.lease_expires_at),
            ]
        })
        .collect()
}

/// `GET /ui/runs/{run_id}[?state=&after=]`: the run's summary, curves, trials,
/// leases, telemetry and greedy policy.
pub async fn run(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
    PathIds(run_id): PathIds<i64>,
    QueryParams(filter): QueryParams<TrialFilter>,
) -> Result<Response, Problem> {
    let state = filter.state()?;
    let run = ui.app.run(run_id).await?;
    let task = ui.app.task(run.task_id).await?;
    let trials = ui
        .app
        .list_trials(run_id, state, Some(TRIAL_PAGE), filter.after)
        .await?;
    let leases = ui
        .app
        .list_trials(run_id, Some(TrialState::Leased), Some(LEASES_SHOWN), None)
        .await?;
    let late = ui.app.late_tells(run_id, LATE_SHOWN).await?;
    let optimizer = kind_of(&run.optimizer);

    let mut body = Html::default();
    body.fmt(format_args!(
        "<p class=\"facts\">task {} · optimizer <b>{}</b> · {} · seed {} · lease {} s</p>",
        link(&format!("/ui/tasks/{}", task.id), &task.name),
        esc(&optimizer),
        match run.space {
            crate::api::Space::Weights => "weight space".to_owned(),
            crate::api::Space::Latent { model_id } => link(
                &format!("/ui/tasks/{}/models/{model_id}", task.id),
                &format!("latent space of model {model_id}"),
            ),
        },
        run.seed,
        run.lease_seconds
    ));
    let c = &run.trials;
    body.fmt(format_args!(
        "<dl class=\"summary\">\
         <dt>state</dt><dd id=\"run-state\">{}</dd>\
         <dt>generation</dt><dd id=\"run-generation\">{}</dd>\
         <dt>completed</dt><dd id=\"count-completed\">{}</dd>\
         <dt>leased</dt><dd id=\"count-leased\">{}</dd>\
         <dt>failed</dt><dd id=\"count-failed\">{}</dd>\
         <dt>expired</dt><dd id=\"count-expired\">{}</dd>\
         <dt>late tells</dt><dd id=\"late-tells\">{}</dd>\
         <dt>best reward</dt><dd id=\"best-reward\">{}</dd>\
         <dt>success rate</dt><dd id=\"success-rate\">{}</dd></dl>",
        esc(run.state.as_str()),
        run.generation,
        c.completed,
        c.leased,
        c.failed,
        c.expired,
        run.late_tells,
        number(run.best_reward),
        number(run.success_rate),
    ));
    body.push(
        "<h2>learning curve</h2>\
         <p class=\"hint\">reward of each tell and the best so far, in tell order; drag to zoom, \
         double-click to reset; new tells are appended every 2 s without resetting the zoom</p>\
         <label><input type=\"checkbox\" id=\"neglog\"> −log10(−R) axis (rewards &lt; 0 only)</label>\
         <span id=\"curve-points\" class=\"hint\"></span>\
         <div id=\"curve\" class=\"chart\"></div>\
         <h2>success rate per bin</h2><div id=\"success\" class=\"chart\"></div>\
         <h2>optimiser telemetry over generations</h2><div id=\"telemetry\" class=\"charts\"></div>\
         <h2>greedy policy</h2><div id=\"policy-controls\"></div>\
         <p id=\"policy-info\" class=\"hint\"></p><div id=\"policy\" class=\"chart\"></div>",
    );
    body.fmt(format_args!(
        "<h2>leases in flight (<span id=\"lease-count\">{}</span>)</h2>",
        c.leased
    ));
    body.table(
        "leases",
        &["trial", "number", "worker", "generation", "lease expires"],
        &lease_rows(&leases.items),
    );
    body.push("<h2>late tells (most recent)</h2>");
    body.table("late", TRIAL_COLUMNS, &trial_rows(&late));

    body.push("<h2>trials</h2><form method=\"get\" id=\"trial-filter\"><label>state <select name=\"state\" id=\"state-filter\">");
    body.fmt(format_args!(
        "<option value=\"\"{}>all</option>",
        if state.is_none() { " selected" } else { "" }
    ));
    for option in [
        TrialState::Leased,
        TrialState::Completed,
        TrialState::Failed,
        TrialState::Expired,
    ] {
        body.fmt(format_args!(
            "<option value=\"{0}\"{1}>{0}</option>",
            option.as_str(),
            if state == Some(option) {
                " selected"
            } else {
                ""
            }
        ));
    }
    let state_query = state.map_or(String::new(), |s| format!("state={s}"));
    body.push("</select></label> <button type=\"submit\">filter</button></form>");
    body.table("trials", TRIAL_COLUMNS, &trial_rows(&trials.items));
    body.push("<p class=\"pager\">");
    if filter.after.is_some() {
        body.push(&link(
            &format!("/ui/runs/{run_id}?{state_query}"),
            "« first page",
        ));
    }
    if let Some(next) = trials.next_after {
        let sep = if state_query.is_empty() { "" } else { "&" };
        body.fmt(format_args!(
            " <a id=\"next-page\" href=\"/ui/runs/{run_id}?{}{sep}after={next}\">next page »</a>",
            esc(&state_query)
        ));
    }
    body.fmt(format_args!(
        " <a id=\"csv\" href=\"/ui/runs/{run_id}/trials.csv{}{}\" download>download CSV</a></p>",
        if state_query.is_empty() { "" } else { "?" },
        esc(&state_query)
    ));
    let data = json!({
        "page": "run",
        "run_id": run_id,
        "optimizer": optimizer,
        "task": task_data(&task),
        "summary": summary(&run),
    });
    Ok(html_page(&format!("run {run_id}"), &viewer, body, data))
}

/// `?cursor=` of `live`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LiveQuery {
    cursor: Option<String>,
}

/// `GET /ui/api/runs/{run_id}/live[?cursor=]`: the run's summary, its leases,
/// and the tells after the cursor (every tell without one).
pub async fn live(
    State(ui): State<UiState>,
    PathIds(run_id): PathIds<i64>,
    QueryParams(query): QueryParams<LiveQuery>,
) -> Result<Json<Value>, Problem> {
    let cursor = query.cursor.as_deref().filter(|c| !c.is_empty());
    let curve = ui.app.curve(run_id, cursor).await?;
    let run = ui.app.run(run_id).await?;
    let leases = ui
        .app
        .list_trials(run_id, Some(TrialState::Leased), Some(LEASES_SHOWN), None)
        .await?;
    let leases: Vec<Value> = leases
        .items
        .iter()
        .map(|t| {
            json!({"id": t.id, "number": t.number, "worker": t.worker,
                   "generation": t.generation, "lease_expires_at": t.lease_expires_at})
        })
        .collect();
    Ok(Json(json!({
        "summary": summary(&run),
        "curve": curve,
        "leases": leases,
    })))
}

/// `GET /ui/tasks/{task_id}/models/{model_id}`: fit progress, the latent
/// points of the demonstrations, the trials of a run overlaid, and relevance.
pub async fn model(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
) -> Result<Response, Problem> {
    let task = ui.app.task(task_id).await?;
    let model = ui.app.model(task_id, model_id).await?;
    let contexts: Vec<Vec<f64>> = ui
        .app
        .all_demonstrations(task_id)
        .await?
        .into_iter()
        .map(|d| d.context)
        .collect();
    let runs: Vec<i64> = ui
        .app
        .run_overview(Some(task_id))
        .await?
        .iter()
        .filter(|r| r.model_id == Some(model_id))
        .map(|r| r.id)
        .collect();
    let mut body = Html::default();
    body.fmt(format_args!(
        "<p class=\"facts\">task {} · kind <b>{}</b> · Q = {}</p>\
         <dl class=\"summary\"><dt>status</dt><dd id=\"model-status\">{}</dd>\
         <dt>iterations</dt><dd id=\"model-iterations\">{}</dd>\
         <dt>log-likelihood</dt><dd id=\"model-ll\">{}</dd>\
         <dt>loss</dt><dd id=\"model-loss\">{}</dd>\
         <dt>fit time</dt><dd>{}</dd></dl>",
        link(&format!("/ui/tasks/{task_id}"), &task.name),
        esc(&kind_of(&model.kind)),
        model.latent_dim,
        esc(model.status.as_str()),
        model.iterations,
        number(model.log_likelihood),
        number(model.loss),
        model.fit_ms.map_or("—".into(), |ms| format!("{ms} ms")),
    ));
    if let Some(error) = &model.error {
        body.fmt(format_args!(
            "<p class=\"warn\">fit failed: {}</p>",
            esc(error)
        ));
    }
    body.push(
        "<h2>fit progress</h2><div id=\"fit-progress\" class=\"chart\"></div>\
         <h2>latent space</h2><p class=\"hint\">demonstrations (circles, coloured by the first \
         context dimension) and, if chosen, a run's completed trials (squares, coloured by reward)</p>",
    );
    body.push("<label>trials of run <select id=\"latent-run\"><option value=\"\">none</option>");
    for run in &runs {
        body.fmt(format_args!("<option value=\"{run}\">run {run}</option>"));
    }
    body.push("</select></label><canvas id=\"latent\" width=\"640\" height=\"420\"></canvas>");
    if let Some(summary) = &model.summary {
        body.fmt(format_args!(
            "<h2>relevance of the latent dimensions</h2>\
             <p class=\"hint\">ARD inverse squared length-scale (GPLVM, c-GPLVM) or explained \
             variance ratio (PCA, eigenforce); weights RMSE {}, trajectory RMSE {}, {} demonstrations</p>",
            number(Some(summary.weights_rmse)),
            number(summary.trajectory_rmse),
            summary.demonstrations
        ));
        let top = summary.relevance.iter().cloned().fold(0.0_f64, f64::max);
        let rows: Vec<Vec<String>> = summary
            .relevance
            .iter()
            .enumerate()
            .map(|(i, r)| {
                vec![
                    format!("z{}", i + 1),
                    number(Some(*r)),
                    format!("<meter min=\"0\" max=\"{top}\" value=\"{r}\"></meter>"),
                ]
            })
            .collect();
        body.table("relevance", &["dimension", "relevance", ""], &rows);
    }
    let data = json!({
        "page": "model",
        "task": task_data(&task),
        "model_id": model_id,
        "status": model.status,
        "latent": model.latent,
        "contexts": contexts,
    });
    Ok(html_page(
        &format!("model {model_id} of task {task_id}"),
        &viewer,
        body,
        data,
    ))
}

/// `GET /ui/api/tasks/{task_id}/models/{model_id}`: the model's status and progress.
pub async fn model_json(
    State(ui): State<UiState>,
    PathIds((task_id, model_id)): PathIds<(i64, i64)>,
) -> Result<Json<Value>, Problem> {
    let model = ui.app.model(task_id, model_id).await?;
    Ok(Json(json!({
        "status": model.status,
        "iterations": model.iterations,
        "log_likelihood": model.log_likelihood,
        "loss": model.loss,
    })))
}

/// `GET /ui/api/runs/{run_id}/latent`: latent point, context and reward of the
/// run's first 1000 completed trials.
pub async fn trial_latents(
    State(ui): State<UiState>,
    PathIds(run_id): PathIds<i64>,
) -> Result<Json<Value>, Problem> {
    let trials = ui
        .app
        .list_trials(run_id, Some(TrialState::Completed), Some(1000), None)
        .await?;
    Ok(Json(Value::Array(
        trials
            .items
            .iter()
            .filter_map(|t| {
                Some(
                    json!({"latent": t.latent.as_ref()?, "context": t.context, "reward": t.reward}),
                )
            })
            .collect(),
    )))
}

/// `GET /ui/compare?run=1&run=2...`: 2–6 runs side by side.
pub async fn compare(
    State(ui): State<UiState>,
    Extension(viewer): Extension<Viewer>,
    RawQuery(query): RawQuery,
) -> Result<Response, Problem> {
    let mut ids = Vec::new();
    for pair in query
        .as_deref()
        .unwrap_or("")
        .split('&')
        .filter(|p| !p.is_empty())
    {
        let id = pair
            .strip_prefix("run=")
            .and_then(|v| v.parse::<i64>().ok())
            .ok_or_else(|| Problem::invalid_field("run", "give run=ID for each run to compare"))?;
        if !ids.contains(&id) {
            ids.push(id);
        }
    }
    if !COMPARE_RUNS.contains(&ids.len()) {
        return Err(Problem::invalid_field(
            "run",
            "compare 2 to 6 distinct runs",
        ));
    }
    let mut rows = Vec::new();
    for &id in &ids {
        let run = ui.app.run(id).await?;
        let task = ui.app.task(run.task_id).await?;
        let centre: Vec<String> = task
            .context
            .iter()
            .map(|c| ((c.lower + c.upper) / 2.0).to_string())
            .collect();
        // A run without a policy yet (no completed trial) shows "—", as one
        // whose optimiser predicts nothing.
        let greedy = ui.app.policy(id, Some(&centre.join(","))).await.ok();
        let greedy_reward = greedy
            .as_ref()
            .and_then(|p| p.predicted_reward.or(p.observed_reward));
        rows.push(vec![
            link(&format!("/ui/runs/{id}"), &id.to_string()),
            link(&format!("/ui/tasks/{}", task.id), &task.name),
            esc(&kind_of(&run.optimizer)),
            run.trials.completed.to_string(),
            number(run.best_reward),
            number(greedy_reward),
        ]);
    }
    let mut body = Html::default();
    body.table(
        "compare",
        &[
            "run",
            "task",
            "optimizer",
            "completed",
            "best reward",
            "greedy reward at the context centre",
        ],
        &rows,
    );
    body.push(
        "<p class=\"hint\">greedy reward: the surrogate's prediction (bo-ucb) or the observed \
         reward of the trial the policy returns (random); — where the optimiser has neither</p>\
         <h2>best so far</h2><label><input type=\"checkbox\" id=\"neglog\"> −log10(−R) axis</label>\
         <div id=\"compare-plot\" class=\"chart\"></div>",
    );
    Ok(html_page(
        "compare runs",
        &viewer,
        body,
        json!({"page": "compare", "runs": ids}),
    ))
}
