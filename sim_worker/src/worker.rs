//! The work loop: K concurrent episodes, each sampling a context, asking,
//! simulating, telling; heartbeats on long episodes; clean stop on Ctrl-C.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use crate::client::{Client, Trial};
use crate::tasks::{from_spec, stream_rng, Outcome, TaskModel};

/// Stream offset of the contexts a worker samples.
const CONTEXT_STREAM: u64 = 1 << 32;
/// Number of recent episodes behind the progress bar's moving numbers.
const WINDOW: usize = 50;

/// Settings of a work session.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkOptions {
    /// Episodes to run in all.
    pub episodes: usize,
    /// Episodes in flight at once.
    pub concurrency: usize,
    /// Worker name sent with every ask.
    pub worker: String,
    /// Seed of the context stream.
    pub seed: u64,
    /// Ask the server for the decoded trajectory (otherwise decode locally).
    pub include_trajectory: bool,
    /// Pace episodes at the task's real duration.
    pub realtime: bool,
    /// Show a progress bar.
    pub progress: bool,
}

/// One told episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// Ask number within the run.
    pub number: i64,
    /// Optimiser generation of the trial.
    pub generation: i64,
    /// Reward told.
    pub reward: f64,
    /// Success told.
    pub success: Option<bool>,
}

/// What a work session did.
#[derive(Debug, Clone, PartialEq)]
pub struct WorkSummary {
    /// Told episodes, in ask order.
    pub records: Vec<EpisodeRecord>,
    /// Trials failed because the simulation broke.
    pub failed: usize,
    /// Whether Ctrl-C stopped the session early.
    pub interrupted: bool,
    /// HTTP retries made.
    pub retries: u64,
    /// Wall time (s).
    pub seconds: f64,
}

impl WorkSummary {
    /// Mean reward of the told episodes.
    pub fn mean_reward(&self) -> f64 {
        mean(self.records.iter().map(|r| r.reward))
    }

    /// Success rate among episodes with a success flag.
    pub fn success_rate(&self) -> Option<f64> {
        success_rate(&self.records)
    }
}

/// Mean of an iterator (NaN when empty).
fn mean(values: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = values.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    sum / n as f64
}

/// Success rate of records that carry a flag.
pub fn success_rate(records: &[EpisodeRecord]) -> Option<f64> {
    let flags: Vec<bool> = records.iter().filter_map(|r| r.success).collect();
    (!flags.is_empty()).then(|| flags.iter().filter(|s| **s).count() as f64 / flags.len() as f64)
}

/// A stop flag raised by Ctrl-C; a second Ctrl-C exits at once.
pub fn ctrl_c_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let raised = flag.clone();
    tokio::spawn(async move {
        while tokio::signal::ctrl_c().await.is_ok() {
            if raised.swap(true, Ordering::SeqCst) {
                eprintln!("second interrupt: exiting without finishing in-flight episodes");
                std::process::exit(130);
            }
            eprintln!("interrupt: finishing in-flight episodes (Ctrl-C again to abort)");
        }
    });
    flag
}

/// The task model of a run, rebuilt from the task's metadata; also returns the
/// run's seed and lease length.
pub async fn run_task(client: &Client, run: i64) -> anyhow::Result<(Arc<dyn TaskModel>, u64, u64)> {
    let summary = client.get(&format!("/v1/runs/{run}")).await?;
    let task_id = summary["task_id"]
        .as_i64()
        .ok_or_else(|| anyhow::anyhow!("run without task_id"))?;
    let task = client.get(&format!("/v1/tasks/{task_id}")).await?;
    let spec = task["metadata"]["sim_task"].as_str().ok_or_else(|| {
        anyhow::anyhow!("task {task_id} was not set up by apprentice-sim (no metadata.sim_task)")
    })?;
    let seed = task["metadata"]["sim_seed"].as_u64().unwrap_or(0);
    let model: Arc<dyn TaskModel> = Arc::from(from_spec(spec, seed)?);
    let dim = task["parameter_dim"].as_u64().unwrap_or(0) as usize;
    anyhow::ensure!(
        dim == model.encoding().parameter_dim(),
        "task {task_id} has {dim} parameters, the model {spec} has {}",
        model.encoding().parameter_dim()
    );
    let run_seed = summary["seed"].as_u64().unwrap_or(0);
    let lease = summary["lease_seconds"].as_u64().unwrap_or(300);
    Ok((model, run_seed, lease))
}

/// Shared state of the concurrent episode loops.
struct Shared {
    client: Arc<Client>,
    task: Arc<dyn TaskModel>,
    run: i64,
    run_seed: u64,
    heartbeat: Duration,
    opts: WorkOptions,
    stop: Arc<AtomicBool>,
    next: AtomicUsize,
    records: Mutex<Vec<EpisodeRecord>>,
    failed: AtomicUsize,
    bar: ProgressBar,
}

/// Runs episodes of `run` until `opts.episodes` are told or `stop` is raised;
/// in-flight episodes are always finished and told.
pub async fn work(
    client: Arc<Client>,
    run: i64,
    opts: WorkOptions,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<WorkSummary> {
    let (task, run_seed, lease) = run_task(&client, run).await?;
    let bar = match opts.progress {
        true => ProgressBar::new(opts.episodes as u64),
        false => ProgressBar::hidden(),
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} ETA {eta} {msg}")
            .expect("valid template"),
    );
    let shared = Arc::new(Shared {
        client,
        task,
        run,
        run_seed,
        heartbeat: Duration::from_secs_f64((lease as f64 / 3.0).max(0.2)),
        opts: opts.clone(),
        stop,
        next: AtomicUsize::new(0),
        records: Mutex::new(Vec::new()),
        failed: AtomicUsize::new(0),
        bar,
    });
    let start = Instant::now();
    let mut loops = Vec::new();
    for _ in 0..opts.concurrency.max(1) {
        let shared = shared.clone();
        loops.push(tokio::spawn(async move { episode_loop(&shared).await }));
    }
    let mut first_error = None;
    for handle in loops {
        if let Err(e) = handle.await? {
            first_error.get_or_insert(e);
        }
    }
    shared.bar.finish();
    if let Some(e) = first_error {
        return Err(e);
    }
    let mut records = std::mem::take(&mut *shared.records.lock().expect("records lock"));
    records.sort_by_key(|r| r.number);
    Ok(WorkSummary {
        records,
        failed: shared.failed.load(Ordering::Relaxed),
        interrupted: shared.stop.load(Ordering::SeqCst),
        retries: shared.client.retries(),
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// One of the K loops: claims episode indices until none are left or stop.
async fn episode_loop(shared: &Shared) -> anyhow::Result<()> {
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Ok(());
        }
        let index = shared.next.fetch_add(1, Ordering::SeqCst);
        if index >= shared.opts.episodes {
            return Ok(());
        }
        let mut rng = stream_rng(shared.opts.seed, CONTEXT_STREAM + index as u64);
        let context = shared.task.sample_context(&mut rng);
        let stop = shared.stop.clone();
        let give_up = move || stop.load(Ordering::SeqCst);
        let trial = match shared
            .client
            .ask(
                shared.run,
                &context,
                &shared.opts.worker,
                shared.opts.include_trajectory,
                &give_up,
            )
            .await
        {
            Ok(trial) => trial,
            // Interrupted while the server was away: nothing was leased for us to lose.
            Err(_) if shared.stop.load(Ordering::SeqCst) => return Ok(()),
            Err(e) => return Err(e),
        };
        let number = trial.number;
        let generation = trial.generation;
        match run_episode(shared, trial).await {
            Ok(outcome) => {
                let record = EpisodeRecord {
                    number,
                    generation,
                    reward: outcome.reward,
                    success: outcome.success,
                };
                let mut records = shared.records.lock().expect("records lock");
                records.push(record);
                shared.bar.set_message(progress_message(&records));
                shared.bar.inc(1);
            }
            Err(e) => {
                shared.failed.fetch_add(1, Ordering::Relaxed);
                shared
                    .bar
                    .println(format!("episode {number} failed: {e:#}"));
            }
        }
    }
}

/// The moving numbers of the progress bar.
fn progress_message(records: &[EpisodeRecord]) -> String {
    let recent = &records[records.len().saturating_sub(WINDOW)..];
    let reward = mean(recent.iter().map(|r| r.reward));
    match success_rate(recent) {
        Some(rate) => format!(
            "reward {reward:.4} success {:.0}% (last {})",
            rate * 100.0,
            recent.len()
        ),
        None => format!("reward {reward:.4} (last {})", recent.len()),
    }
}

/// Simulates a trial (heartbeating while it runs) and tells the outcome; a
/// simulation that breaks fails the trial instead.
async fn run_episode(shared: &Shared, trial: Trial) -> anyhow::Result<Outcome> {
    let task = shared.task.clone();
    let episode_seed =
        rand::RngCore::next_u64(&mut stream_rng(shared.run_seed, trial.number as u64));
    let (id, context) = (trial.id, trial.context.clone());
    let pace = match shared.opts.realtime {
        true => Duration::from_secs_f64(task.duration()),
        false => Duration::ZERO,
    };
    let started = Instant::now();
    let sim = tokio::task::spawn_blocking(move || {
        let out = task.episode(
            &trial.weights,
            trial.trajectory,
            &trial.context,
            episode_seed,
        );
        (out, started.elapsed())
    });
    let paced = async move {
        let (out, took) = sim.await?;
        tokio::time::sleep(pace.saturating_sub(took)).await;
        Ok::<_, tokio::task::JoinError>(out)
    };
    tokio::pin!(paced);
    let mut ticker = tokio::time::interval(shared.heartbeat);
    ticker.tick().await;
    let outcome = loop {
        tokio::select! {
            out = &mut paced => break out,
            _ = ticker.tick() => {
                if let Err(e) = shared.client.heartbeat(shared.run, id).await {
                    shared.bar.println(format!("heartbeat of trial {id} failed: {e:#}"));
                }
            }
        }
    };
    match outcome {
        Ok(out) if out.reward.is_finite() => {
            shared
                .client
                .tell(shared.run, id, out.reward, out.success)
                .await?;
            Ok(out)
        }
        Ok(out) => {
            let reason = format!("non-finite reward {} in context {context:?}", out.reward);
            shared.client.fail(shared.run, id, &reason).await?;
            anyhow::bail!(reason)
        }
        Err(e) => {
            let reason = format!("simulation panicked: {e}");
            shared.client.fail(shared.run, id, &reason).await?;
            anyhow::bail!(reason)
        }
    }
}
