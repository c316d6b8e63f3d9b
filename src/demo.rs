//! `apprentice demo`: an embedded server on a free port with a fresh database,
//! an `apprentice-sim experiment` against it, then where to find the results;
//! the dashboard (`/ui`) is live meanwhile, and with `--keep-serving` afterwards.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{SystemTime, UNIX_EPOCH};

use tokio::sync::oneshot;

use crate::config::{DemoConfig, ServeConfig};

/// What the demo runs on a task: optimizer, latent model, demonstrations and
/// episodes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DemoPlan {
    /// The simulated task spec.
    pub task: String,
    /// Optimizer kind.
    pub optimizer: String,
    /// Latent model `KIND:Q`, or none for weight space.
    pub latent: Option<String>,
    /// Demonstrations uploaded before the run.
    pub demos: usize,
    /// Episodes worked.
    pub episodes: usize,
}

impl DemoPlan {
    /// The plan for `config`: the task's defaults, overridden by the flags.
    pub fn new(config: &DemoConfig) -> DemoPlan {
        let name = config.task.split(':').next().unwrap_or_default();
        let (optimizer, latent, demos) = match name {
            "feeding" | "shoe" => ("bo-ucb", Some("cgplvm:2"), 40),
            "reaching" => ("bo-ucb", Some("cgplvm:2"), 20),
            "tetherball" => ("creps", None, 10),
            _ => ("ccmaes", None, 0),
        };
        let optimizer = config.optimizer.clone().unwrap_or(optimizer.to_owned());
        let latent = match config.latent.as_deref() {
            Some("none") => None,
            Some(spec) => Some(spec.to_owned()),
            None => latent.map(str::to_owned),
        };
        let episodes = match optimizer.as_str() {
            "bo-ucb" => 60,
            _ => 400,
        };
        DemoPlan {
            task: config.task.clone(),
            optimizer,
            latent,
            demos: config.demos.unwrap_or(demos),
            episodes: config.episodes.unwrap_or(episodes),
        }
    }

    /// The `apprentice-sim` arguments that run this plan against `server`,
    /// writing into `out`.
    pub fn experiment_args(&self, server: &str, out: &Path, seed: u64) -> Vec<String> {
        let mut args = vec![
            "experiment".to_owned(),
            self.task.clone(),
            "--optimizer".to_owned(),
            self.optimizer.clone(),
        ];
        if let Some(latent) = &self.latent {
            args.extend(["--latent".to_owned(), latent.clone()]);
        }
        let bin = (self.episodes / 12).clamp(1, 25);
        for (flag, value) in [
            ("--demos", self.demos.to_string()),
            ("--episodes", self.episodes.to_string()),
            ("--bin", bin.to_string()),
            ("--seed", seed.to_string()),
            ("--server", server.to_owned()),
            ("--out", out.display().to_string()),
        ] {
            args.extend([flag.to_owned(), value]);
        }
        args
    }
}

/// Runs the demo: serve a fresh database in `config.dir`, run the experiment,
/// print the paths and a query, keep serving until Ctrl-C with `--keep-serving`,
/// and shut down cleanly (checkpointed WAL).
pub async fn demo(config: DemoConfig) -> anyhow::Result<()> {
    let plan = DemoPlan::new(&config);
    let sim = locate_sim(config.sim.as_deref())?;
    let dir = config
        .dir
        .clone()
        .unwrap_or_else(|| default_dir(&plan.task));
    let db = dir.join("apprentice.db");
    anyhow::ensure!(
        !db.exists(),
        "{} already holds a database; the demo starts from a fresh one (pass another --dir)",
        dir.display()
    );
    std::fs::create_dir_all(&dir)?;
    let dir = dir.canonicalize()?;
    let db = dir.join("apprentice.db");
    let plots = dir.join("plots");

    let (stop, stopped) = oneshot::channel::<()>();
    let (bound, address) = oneshot::channel();
    let server = tokio::spawn(crate::server::serve_until(
        ServeConfig::for_database("127.0.0.1:0", &db)?,
        async move {
            let _ = stopped.await;
        },
        move |address| {
            let _ = bound.send(address);
            Ok(())
        },
    ));
    let Ok(address) = address.await else {
        // The server stopped before it listened: report why.
        server.await??;
        anyhow::bail!("the embedded server stopped before it listened");
    };
    let url = format!("http://{address}");
    eprintln!(
        "apprentice demo: {} with {}{}, {} demonstrations, {} episodes",
        plan.task,
        plan.optimizer,
        plan.latent
            .as_ref()
            .map_or(String::new(), |l| format!(" in a {l} latent space")),
        plan.demos,
        plan.episodes
    );
    eprintln!("server {url}, database {}", db.display());
    eprintln!("dashboard {url}/ui (live while the experiment runs)");

    // Ctrl-C reaches the experiment too (one process group): it finishes its
    // in-flight episodes and exits, and then the server stops here.
    let interrupts = tokio::spawn(async {
        while tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("interrupt: letting the experiment finish its in-flight episodes");
        }
    });
    let args = plan.experiment_args(&url, &plots, config.seed);
    let status = tokio::task::spawn_blocking(move || Command::new(&sim).args(&args).status())
        .await?
        .map_err(|e| anyhow::anyhow!("cannot start apprentice-sim: {e}"));
    interrupts.abort();
    let outcome = status.and_then(|status| {
        anyhow::ensure!(
            status.success(),
            "apprentice-sim experiment failed ({status}); the database so far is {}",
            db.display()
        );
        print_results(&db, &plots)
    });
    if config.keep_serving && outcome.is_ok() {
        println!("dashboard:      {url}/ui (still serving; Ctrl-C to stop)");
        tokio::signal::ctrl_c().await?;
    }
    let _ = stop.send(());
    server.await??;
    outcome
}

/// Prints where the demo's database and plots are and how to query them.
fn print_results(db: &Path, plots: &Path) -> anyhow::Result<()> {
    println!();
    println!("database:       {}", db.display());
    for svg in files_with_extension(plots, "svg")? {
        println!("learning curve: {}", svg.display());
    }
    println!(
        "query it:       sqlite3 {} 'select * from learning_curve'",
        db.display()
    );
    println!(
        "                sqlite3 {} 'select * from trial_summary'",
        db.display()
    );
    Ok(())
}

/// `apprentice-demo-TASK-UNIXTIME` in the working directory.
fn default_dir(task: &str) -> PathBuf {
    let seconds = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    PathBuf::from(format!(
        "apprentice-demo-{}-{seconds}",
        task.replace(':', "_")
    ))
}

/// The `apprentice-sim` binary: `explicit`, else beside this executable, else
/// on PATH.
fn locate_sim(explicit: Option<&Path>) -> anyhow::Result<PathBuf> {
    const NAME: &str = "apprentice-sim";
    if let Some(path) = explicit {
        anyhow::ensure!(path.is_file(), "--sim {} is not a file", path.display());
        return Ok(path.to_owned());
    }
    let beside = std::env::current_exe()?.with_file_name(NAME);
    if beside.is_file() {
        return Ok(beside);
    }
    std::env::var_os("PATH")
        .iter()
        .flat_map(std::env::split_paths)
        .map(|dir| dir.join(NAME))
        .find(|path| path.is_file())
        .ok_or_else(|| {
            anyhow::anyhow!(
                "cannot find {NAME}: build it with `cargo build --release -p apprentice-sim` \
                 (it lands beside apprentice), put it on PATH or pass --sim"
            )
        })
}

/// The files in `dir` ending in `.extension`, sorted.
fn files_with_extension(dir: &Path, extension: &str) -> anyhow::Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)?
        .filter_map(|entry| entry.ok().map(|e| e.path()))
        .filter(|path| path.extension().is_some_and(|e| e == extension))
        .collect();
    files.sort();
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    /// `apprentice demo ARGS` parsed into its config.
    fn config(args: &[&str]) -> DemoConfig {
        #[derive(Parser)]
        struct Demo {
            #[command(flatten)]
            config: DemoConfig,
        }
        Demo::parse_from(std::iter::once("demo").chain(args.iter().copied())).config
    }

    #[test]
    fn feeding_defaults_to_bo_ucb_on_a_cgplvm() {
        let plan = DemoPlan::new(&config(&[]));
        assert_eq!(plan.task, "feeding");
        assert_eq!(plan.optimizer, "bo-ucb");
        assert_eq!(plan.latent.as_deref(), Some("cgplvm:2"));
        let args = plan.experiment_args("http://127.0.0.1:1", Path::new("/x"), 3);
        let line = args.join(" ");
        assert!(line.starts_with("experiment feeding --optimizer bo-ucb --latent cgplvm:2"));
        assert!(line.contains("--episodes 60 --bin 5 --seed 3 --server http://127.0.0.1:1"));
    }

    #[test]
    fn flags_override_the_task_defaults() {
        let plan = DemoPlan::new(&config(&[
            "sphere:4x1",
            "--optimizer",
            "random",
            "--episodes",
            "20",
        ]));
        assert_eq!(
            plan,
            DemoPlan {
                task: "sphere:4x1".into(),
                optimizer: "random".into(),
                latent: None,
                demos: 0,
                episodes: 20
            }
        );
        let plan = DemoPlan::new(&config(&["shoe", "--latent", "none", "--demos", "5"]));
        assert_eq!((plan.latent.as_deref(), plan.demos), (None, 5));
        assert!(!plan
            .experiment_args("u", Path::new("o"), 1)
            .contains(&"--latent".to_owned()));
    }
}
