//! `apprentice-sim`: the simulated worker that stands in for the robots of the
//! source papers. It talks to the Apprentice server over HTTP only.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use apprentice_sim::adapt;
use apprentice_sim::client::Client;
use apprentice_sim::experiment::{self, LatentSpec};
use apprentice_sim::perceive;
use apprentice_sim::shared_gplvm;
use apprentice_sim::tasks::{self, stream_rng, TaskModel};
use apprentice_sim::worker::{self, WorkOptions, WorkSummary};
use clap::{Args, Parser, Subcommand};

/// Simulated robot worker for Apprentice: task models, demonstrators, and the
/// ask → simulate → tell loop.
#[derive(Parser, Debug)]
#[command(name = "apprentice-sim", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List the task models with their context and parameter dimensions.
    Tasks,
    /// Create a task on the server and upload demonstrations; prints the task id.
    Setup {
        /// Task spec, e.g. `tetherball` or `sphere:8x4`.
        task: String,
        /// Server base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Demonstrations to upload (default: the task's paper count, see
        /// docs/SIM_TASKS.md).
        #[arg(long)]
        demos: Option<usize>,
        /// Seed of the task (benchmark G) and of the demonstrations.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Bearer token.
        #[arg(long)]
        token: Option<String>,
    },
    /// Run episodes of a run: sample a context, ask, simulate, tell.
    Work {
        /// Server base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Run id.
        #[arg(long)]
        run: i64,
        /// Bearer token.
        #[arg(long)]
        token: Option<String>,
        #[command(flatten)]
        work: WorkArgs,
    },
    /// Set up a task, optionally fit a latent model, create a run, work it, and
    /// write the learning curve (CSV + SVG).
    Experiment {
        /// Task spec.
        task: String,
        #[command(flatten)]
        run: RunArgs,
        /// Demonstrations to upload.
        #[arg(long, default_value_t = 10)]
        demos: usize,
        /// Seed of task, demonstrations, run and contexts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Held-out contexts on which the final greedy policy is evaluated.
        #[arg(long, default_value_t = 100)]
        eval: usize,
        /// Episodes per point of the learning curve.
        #[arg(long, default_value_t = 25)]
        bin: usize,
        /// Reuse this task (made by `setup` with the same task spec) instead
        /// of creating one and uploading demonstrations (`--demos` then only
        /// titles the plot).
        #[arg(long)]
        task_id: Option<i64>,
        /// Search the latent space of this ready model of `--task-id` instead
        /// of fitting one (`--latent` then only names the outputs).
        #[arg(long, requires = "task_id")]
        model_id: Option<i64>,
        /// Output directory.
        #[arg(long, default_value = "experiments")]
        out: PathBuf,
        /// Server base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Bearer token.
        #[arg(long)]
        token: Option<String>,
        #[command(flatten)]
        work: WorkArgs,
    },
    /// Adaptation to new contexts (the c-GPLVM paper's protocol): set up a
    /// task, optionally fit a latent model, then for each of K held-out
    /// contexts run T sequential trials at that context in a fresh run; writes
    /// every trial (CSV) and the median best −log10(−R) per trial (SVG).
    Adapt {
        /// Task spec.
        task: String,
        #[command(flatten)]
        run: RunArgs,
        /// Demonstrations to upload (default: the task's paper count, see
        /// docs/SIM_TASKS.md).
        #[arg(long)]
        demos: Option<usize>,
        /// Held-out contexts (one run each).
        #[arg(long, default_value_t = 10)]
        contexts: usize,
        /// Trials per context.
        #[arg(long, default_value_t = 12)]
        trials: usize,
        /// Runs per context, each from its own random start (with
        /// `--random-start`).
        #[arg(long, default_value_t = 1)]
        inits: usize,
        /// Start every run at the search-space point of a random demonstration
        /// with σ = SCALE × the demonstrations' per-coordinate spread (sets the
        /// optimizer's `mean` and `sigma`).
        #[arg(long, value_name = "SCALE")]
        random_start: Option<f64>,
        /// Search the box of the demonstrations' mean ± K standard deviations
        /// of their points (in the latent space, or in weight space without
        /// `--latent`) instead of the server's box (for a latent run, mean ± 1
        /// s.d. of the latent points): sets the optimizer's `search_box` (bo-ucb).
        #[arg(long, value_name = "K", conflicts_with = "model_box")]
        spread_box: Option<f64>,
        /// Search the latent model's `latent_box` (the latent points' bounding
        /// box widened by the model's `margin`; with `"margin": 0` the c-GPLVM
        /// paper's minimum box) instead of the server's default: sets the
        /// optimizer's `search_box` (bo-ucb).
        #[arg(long, requires = "latent")]
        model_box: bool,
        /// Extra latent model options as a JSON object (e.g. an eigenforce
        /// library's `{"structure": "independent"}`).
        #[arg(long)]
        latent_options: Option<String>,
        /// Decode weights locally instead of asking the server for the trajectory.
        #[arg(long)]
        local_decode: bool,
        /// Seed of task, demonstrations, runs (seed + context index) and contexts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory.
        #[arg(long, default_value = "experiments")]
        out: PathBuf,
        /// Server base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Bearer token.
        #[arg(long)]
        token: Option<String>,
    },
    /// The shared-GPLVM experiments on simulated human and robot motions
    /// (core only, no server): test MSE vs L-BFGS iterations for back
    /// constraints on the human, the robot or none, full training vs transfer
    /// vs joint training; prints a markdown table, writes every point as CSV.
    SharedGplvm {
        /// Runs (data seeds `seed..seed + runs`).
        #[arg(long, default_value_t = 10)]
        runs: usize,
        /// First data seed.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Every `stride`-th training frame is kept.
        #[arg(long, default_value_t = 27)]
        stride: usize,
        /// Every `test_stride`-th test frame is kept.
        #[arg(long, default_value_t = 9)]
        test_stride: usize,
        /// Latent dimension.
        #[arg(long, default_value_t = 5)]
        latent_dim: usize,
        /// Iteration caps of the curves, comma-separated.
        #[arg(long, value_delimiter = ',', default_value = "10,30,50,70")]
        checkpoints: Vec<usize>,
        /// Iterations of the fully trained model a transfer starts from.
        #[arg(long, default_value_t = 300)]
        base_iters: usize,
        /// CSV of every point.
        #[arg(long, default_value = "shared_gplvm.csv")]
        out: PathBuf,
        /// Instead of the experiments, write the paired data of `seed` as CSV files here.
        #[arg(long)]
        dump: Option<PathBuf>,
        /// Instead of the experiments, the peer check's fit: write the data of
        /// `seed` here and fit the human-back-constrained model of the human
        /// and the tall robot (result in `ours.json`).
        #[arg(long)]
        peer: Option<PathBuf>,
        /// Iteration cap of the peer check's fit.
        #[arg(long, default_value_t = 1000)]
        peer_iters: usize,
    },
    /// The perception coupling on `strokes` (docs/RESULTS.md): an eigenforce
    /// library, perception models of the demonstrations' images, then PoWER
    /// on held-out target images started from the prediction, a random
    /// demonstration or the demonstrations' mean.
    Perceive {
        /// Task spec (`strokes` or `strokes:B`).
        #[arg(default_value = "strokes")]
        task: String,
        /// Demonstrations to upload (each with its image).
        #[arg(long, default_value_t = 1000)]
        demos: usize,
        /// Components of the joint eigenforce library.
        #[arg(long, default_value_t = 10)]
        library_dim: u32,
        /// Perception settings to fit, each a JSON object (repeatable; default:
        /// fixed and trained features, each with a linear and an mlp head).
        #[arg(long)]
        perception: Vec<String>,
        /// Held-out target strokes.
        #[arg(long, default_value_t = 20)]
        contexts: usize,
        /// PoWER runs per target and start.
        #[arg(long, default_value_t = 2)]
        inits: usize,
        /// PoWER trials per run.
        #[arg(long, default_value_t = 200)]
        trials: usize,
        /// Reward a run must reach.
        #[arg(long, default_value_t = 0.8)]
        target_reward: f64,
        /// Start σ = SCALE × the demonstrations' latent spread, for every start.
        #[arg(long, default_value_t = 0.5)]
        start_scale: f64,
        /// PoWER settings besides `mean` and `sigma` (JSON object).
        #[arg(long, default_value = r#"{"best": 10, "samples_per_update": 1}"#)]
        power: String,
        /// Seed of task, demonstrations, fits, targets and runs.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Output directory (CSV files).
        #[arg(long, default_value = "experiments")]
        out: PathBuf,
        /// Server base URL.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        server: String,
        /// Bearer token.
        #[arg(long)]
        token: Option<String>,
    },
    /// Measure simulated episodes per second on one core, per task model.
    Bench {
        /// Tasks to measure (default: all).
        tasks: Vec<String>,
        /// Seconds of measurement per task.
        #[arg(long, default_value_t = 3.0)]
        seconds: f64,
    },
}

/// The run an `experiment` or `adapt` creates.
#[derive(Args, Debug)]
struct RunArgs {
    /// Optimizer kind (random, creps, creps-cma, cecer, ccmaes, cmore, bo-ucb).
    #[arg(long)]
    optimizer: String,
    /// Latent model to fit and search in, `KIND:Q` (e.g. `cgplvm:2`).
    #[arg(long)]
    latent: Option<LatentSpec>,
    /// Extra optimizer settings as a JSON object.
    #[arg(long)]
    settings: Option<String>,
}

impl RunArgs {
    /// The settings, parsed.
    fn settings(&self) -> anyhow::Result<Option<serde_json::Value>> {
        Ok(self
            .settings
            .as_deref()
            .map(serde_json::from_str)
            .transpose()?)
    }
}

/// Options shared by `work` and `experiment`.
#[derive(Args, Debug)]
struct WorkArgs {
    /// Episodes to run.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Episodes in flight at once.
    #[arg(long, default_value_t = 2)]
    concurrency: usize,
    /// Seed of the sampled contexts.
    #[arg(long = "context-seed", default_value_t = 1)]
    context_seed: u64,
    /// Worker name sent with every ask.
    #[arg(long, default_value = "apprentice-sim")]
    worker: String,
    /// Decode weights locally instead of asking the server for the trajectory.
    #[arg(long)]
    local_decode: bool,
    /// Pace every episode at the task's real duration (like a robot would).
    #[arg(long)]
    realtime: bool,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

impl WorkArgs {
    fn options(&self) -> WorkOptions {
        WorkOptions {
            episodes: self.episodes,
            concurrency: self.concurrency,
            worker: self.worker.clone(),
            seed: self.context_seed,
            include_trajectory: !self.local_decode,
            realtime: self.realtime,
            progress: !self.quiet,
        }
    }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Tasks => list_tasks(),
        Command::Setup {
            task,
            server,
            demos,
            seed,
            token,
        } => {
            let client = Client::new(&server, token)?;
            let model = tasks::from_spec(&task, seed)?;
            let demos = demos.unwrap_or_else(|| model.default_demonstrations());
            let id = experiment::setup(&client, model.as_ref(), demos, seed).await?;
            println!("{id}");
            Ok(())
        }
        Command::Work {
            server,
            run,
            token,
            work,
        } => {
            let client = Arc::new(Client::new(&server, token)?);
            let stop = worker::ctrl_c_flag();
            let summary = worker::work(client.clone(), run, work.options(), stop).await?;
            print_summary(&client, run, &summary).await
        }
        Command::Experiment {
            task,
            run: run_args,
            demos,
            seed,
            eval,
            bin,
            task_id,
            model_id,
            out,
            server,
            token,
            work,
        } => {
            let client = Arc::new(Client::new(&server, token)?);
            let model = tasks::from_spec(&task, seed)?;
            let settings = run_args.settings()?;
            let RunArgs {
                optimizer, latent, ..
            } = run_args;
            let (task_id, model_id) = match task_id {
                Some(task_id) => (task_id, model_id),
                None => {
                    experiment::setup_with_model(
                        &client,
                        model.as_ref(),
                        demos,
                        seed,
                        latent.as_ref(),
                        !work.quiet,
                    )
                    .await?
                }
            };
            let body = experiment::run_body(&optimizer, settings.as_ref(), model_id, seed)?;
            let run = client.create_run(task_id, &body).await?;
            eprintln!("run {run}: {}", body["optimizer"]);
            let stop = worker::ctrl_c_flag();
            let summary = worker::work(client.clone(), run, work.options(), stop).await?;
            print_summary(&client, run, &summary).await?;
            let evaluation =
                experiment::evaluate_policy(&client, run, model.as_ref(), eval, seed).await?;
            let name = experiment::output_name(&model.spec(), &optimizer, latent.as_ref());
            let title = format!(
                "{} — {optimizer}, {} episodes, {demos} demos",
                model.spec(),
                summary.records.len()
            );
            let svg = experiment::write_outputs(&out, &name, &title, &summary.records, bin)?;
            println!(
                "greedy policy on {} held-out contexts: mean reward {:.6}{}",
                evaluation.contexts,
                evaluation.mean_reward,
                evaluation
                    .success_rate
                    .map_or(String::new(), |s| format!(", success {:.1} %", 100.0 * s))
            );
            println!("learning curve: {}", svg.display());
            Ok(())
        }
        Command::Adapt {
            task,
            run: run_args,
            demos,
            contexts,
            trials,
            inits,
            random_start,
            spread_box,
            model_box,
            latent_options,
            local_decode,
            seed,
            out,
            server,
            token,
        } => {
            let client = Client::new(&server, token)?;
            let model = tasks::from_spec(&task, seed)?;
            let demos = demos.unwrap_or_else(|| model.default_demonstrations());
            let mut settings = run_args.settings()?;
            let latent_options: Option<serde_json::Value> = latent_options
                .as_deref()
                .map(serde_json::from_str)
                .transpose()?;
            let RunArgs {
                optimizer, latent, ..
            } = run_args;
            let (task_id, model_id) = experiment::setup_with_model_options(
                &client,
                model.as_ref(),
                demos,
                seed,
                latent.as_ref(),
                latent_options.as_ref(),
                true,
            )
            .await?;
            let search_box = match (spread_box, model_box.then_some(model_id).flatten()) {
                (Some(k), _) => Some(adapt::spread_box(
                    &adapt::demonstration_points(&client, task_id, model_id).await?,
                    k,
                )?),
                (None, Some(model_id)) => Some(
                    client
                        .get(&format!("/v1/tasks/{task_id}/models/{model_id}"))
                        .await?["summary"]["latent_box"]
                        .clone(),
                ),
                (None, None) => None,
            };
            if let Some(search_box) = search_box {
                eprintln!("search box: {search_box}");
                let mut merged = settings.unwrap_or_else(|| serde_json::json!({}));
                merged["search_box"] = search_box;
                settings = Some(merged);
            }
            let start = match random_start {
                Some(scale) => Some(adapt::RandomStart::new(
                    adapt::demonstration_points(&client, task_id, model_id).await?,
                    scale,
                )?),
                None => None,
            };
            let mut adaptations = Vec::new();
            for (i, context) in adapt::contexts(model.as_ref(), contexts, seed)
                .iter()
                .enumerate()
            {
                for init in 0..inits {
                    let index = (i * inits + init) as u64;
                    let run_settings = match &start {
                        Some(start) => Some(start.settings(settings.as_ref(), seed, index)),
                        None => settings.clone(),
                    };
                    let run = adapt::AdaptRun {
                        kind: &optimizer,
                        settings: run_settings.as_ref(),
                        model: model_id,
                        include_trajectory: !local_decode,
                    };
                    let a = adapt::adapt(
                        &client,
                        task_id,
                        model.as_ref(),
                        run,
                        context,
                        trials,
                        seed + index,
                    )
                    .await?;
                    let best = a.best_so_far().last().copied().unwrap_or(f64::NAN);
                    eprintln!(
                        "context {i} {context:?} init {init}: run {}, best reward {best:.3e}, greedy {:?}",
                        a.run, a.greedy
                    );
                    adaptations.push(a);
                }
            }
            let name = experiment::output_name(&model.spec(), &optimizer, latent.as_ref());
            let title = format!(
                "{} — {optimizer}{}, {trials} trials at each of {contexts} new contexts",
                model.spec(),
                latent
                    .as_ref()
                    .map_or(String::new(), |l| format!(" on {}:{}", l.kind, l.dim))
            );
            let svg = adapt::write_outputs(&out, &name, &title, &adaptations)?;
            println!(
                "| trial | best −log10(−R) so far: median [quartiles] | this trial: median [quartiles] | contexts with a success |"
            );
            println!("|---:|---:|---:|---:|");
            for (t, row) in adapt::summary(&adaptations).iter().enumerate() {
                let reached = row
                    .reached
                    .map_or("–".to_owned(), |r| format!("{:.0} %", 100.0 * r));
                let (b, o) = (row.best, row.trial);
                println!(
                    "| {} | {:.2} [{:.2}, {:.2}] | {:.2} [{:.2}, {:.2}] | {reached} |",
                    t + 1,
                    b.median,
                    b.lower,
                    b.upper,
                    o.median,
                    o.lower,
                    o.upper
                );
            }
            println!("plot: {}", svg.display());
            Ok(())
        }
        Command::SharedGplvm {
            runs,
            seed,
            stride,
            test_stride,
            latent_dim,
            checkpoints,
            base_iters,
            out,
            dump,
            peer,
            peer_iters,
        } => {
            let options = shared_gplvm::Options {
                runs,
                seed,
                stride,
                test_stride,
                latent_dim,
                checkpoints,
                base_iters,
            };
            if let Some(dir) = peer {
                let (ll, iterations, seconds) =
                    shared_gplvm::peer_fit(&options, seed, &dir, peer_iters)?;
                println!("ours: log-likelihood {ll:.3}, {iterations} iterations, {seconds:.3} s");
                return Ok(());
            }
            if let Some(dir) = dump {
                shared_gplvm::dump(&options, seed, &dir)?;
                println!("paired data of seed {seed}: {}", dir.display());
                return Ok(());
            }
            let started = Instant::now();
            let points = shared_gplvm::run(&options, |done| {
                eprintln!(
                    "run {done}/{runs} done after {:.0} s",
                    started.elapsed().as_secs_f64()
                )
            })?;
            shared_gplvm::write_csv(&points, &out)?;
            print!("{}", shared_gplvm::table(&points, &options.checkpoints));
            println!("points: {}", out.display());
            Ok(())
        }
        Command::Perceive {
            task,
            demos,
            library_dim,
            perception,
            contexts,
            inits,
            trials,
            target_reward,
            start_scale,
            power,
            seed,
            out,
            server,
            token,
        } => {
            let client = Client::new(&server, token)?;
            let args = task
                .strip_prefix("strokes")
                .and_then(|rest| rest.strip_prefix(':').or(rest.is_empty().then_some("")));
            let Some(args) = args else {
                anyhow::bail!("perceive runs on strokes or strokes:B, not {task}");
            };
            let strokes = tasks::strokes::Strokes::parse(args, seed)?;
            let perception = if perception.is_empty() {
                [
                    ("fixed", "linear"),
                    ("fixed", "mlp"),
                    ("trained", "linear"),
                    ("trained", "mlp"),
                ]
                .iter()
                .map(|(f, h)| serde_json::json!({"features": f, "head": h}))
                .collect()
            } else {
                perception
                    .iter()
                    .map(|p| serde_json::from_str(p))
                    .collect::<Result<Vec<_>, _>>()?
            };
            let config = perceive::PerceiveConfig {
                demos,
                library_dim,
                perception,
                contexts,
                inits,
                trials,
                target_reward,
                start_scale,
                power: serde_json::from_str(&power)?,
                seed,
            };
            perceive::perceive(&client, &strokes, &config, &out).await
        }
        Command::Bench { tasks, seconds } => bench(&tasks, seconds),
    }
}

/// `apprentice-sim tasks`.
fn list_tasks() -> anyhow::Result<()> {
    println!(
        "{:<12} {:>7} {:>6} {:>6}  {:<8} description",
        "task", "context", "params", "demos", "encoding"
    );
    for (name, about) in tasks::TASKS {
        let model = tasks::from_spec(name, 1)?;
        let kind = match model.encoding() {
            tasks::Encoding::Raw { .. } => "raw",
            tasks::Encoding::Promp { .. } => "promp",
            tasks::Encoding::Dmp { .. } => "dmp",
        };
        println!(
            "{:<12} {:>7} {:>6} {:>6}  {:<8} {about}",
            model.spec(),
            model.context().len(),
            model.encoding().parameter_dim(),
            model.default_demonstrations(),
            kind
        );
    }
    Ok(())
}

/// The summary after a work session: ours and the server's view of the run.
async fn print_summary(client: &Client, run: i64, s: &WorkSummary) -> anyhow::Result<()> {
    let best = s
        .records
        .iter()
        .map(|r| r.reward)
        .fold(f64::NEG_INFINITY, f64::max);
    println!(
        "run {run}: {} episodes told{} in {:.1} s ({:.1}/s), {} failed, {} retries",
        s.records.len(),
        if s.interrupted { " (interrupted)" } else { "" },
        s.seconds,
        s.records.len() as f64 / s.seconds.max(1e-9),
        s.failed,
        s.retries
    );
    if !s.records.is_empty() {
        let rate = s
            .success_rate()
            .map_or(String::new(), |r| format!(", success {:.1} %", 100.0 * r));
        println!("  mean reward {:.4}, best {best:.4}{rate}", s.mean_reward());
    }
    let server = client.get(&format!("/v1/runs/{run}")).await?;
    println!(
        "  server: state {}, generation {}, trials {}, best reward {}, success rate {}",
        server["state"],
        server["generation"],
        server["trials"],
        server["best_reward"],
        server["success_rate"]
    );
    Ok(())
}

/// `apprentice-sim bench`: episodes per second on one core per task model,
/// replaying the encoded demonstrations with local decoding.
fn bench(names: &[String], seconds: f64) -> anyhow::Result<()> {
    let names: Vec<String> = match names.is_empty() {
        true => tasks::TASKS.iter().map(|(n, _)| n.to_string()).collect(),
        false => names.to_vec(),
    };
    println!("| task | params | episodes/s (1 core) | µs/episode |");
    println!("|---|---:|---:|---:|");
    for name in names {
        let model: Box<dyn TaskModel> = tasks::from_spec(&name, 1)?;
        let demos = model.demonstrations(4, &mut stream_rng(1, 0));
        let enc = model.encoding();
        let weights: Vec<Vec<f64>> = demos.iter().map(|d| enc.encode(&d.motion)).collect();
        let start = Instant::now();
        let mut n = 0usize;
        let mut sink = 0.0;
        while start.elapsed().as_secs_f64() < seconds {
            let d = n % demos.len();
            sink += model
                .episode(&weights[d], None, &demos[d].context, n as u64)
                .reward;
            n += 1;
        }
        let rate = n as f64 / start.elapsed().as_secs_f64();
        assert!(sink.is_finite(), "{name}: non-finite reward");
        println!(
            "| {} | {} | {rate:.0} | {:.1} |",
            model.spec(),
            enc.parameter_dim(),
            1e6 / rate
        );
    }
    Ok(())
}
