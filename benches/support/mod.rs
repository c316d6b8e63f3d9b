//! What the benchmarks share: the server binary, starting it on a free port
//! with a temporary database, JSON calls and percentiles; a context-free
//! optimiser start for the update benchmarks.

// Each benchmark includes this module and uses a part of it.
#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::Duration;

use apprentice::core::optimizer::{OptimizerSettings, OptimizerState, SearchBox, StartData};
use serde_json::Value;

/// The server binary: `APPRENTICE_BIN`, cargo's bench-time path, `target/release`, or built.
pub fn server_binary() -> PathBuf {
    if let Ok(path) = std::env::var("APPRENTICE_BIN") {
        return PathBuf::from(path);
    }
    if let Some(path) = option_env!("CARGO_BIN_EXE_apprentice").map(PathBuf::from) {
        if path.exists() {
            return path;
        }
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let target =
        std::env::var("CARGO_TARGET_DIR").map_or_else(|_| root.join("target"), PathBuf::from);
    let path = target.join("release").join("apprentice");
    if !path.exists() {
        let status = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
            .args(["build", "--release", "--bin", "apprentice"])
            .current_dir(&root)
            .status()
            .expect("run cargo build");
        assert!(status.success(), "cargo build --release failed");
    }
    path
}

/// A server started by [`ServerProcess::start`]: the child, its temporary
/// directory (database and `server.log`), its base URL and its pid.
pub struct ServerProcess {
    /// The server process.
    pub child: Child,
    /// Holds `bench.db` and `server.log`; removed on drop.
    pub dir: tempfile::TempDir,
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// The child's pid, as text for `kill` and `/proc`.
    pub pid: String,
}

impl ServerProcess {
    /// Starts the server binary on a free loopback port with a fresh database
    /// and waits for its "listening" line.
    pub fn start() -> ServerProcess {
        ServerProcess::start_on(None)
    }

    /// Starts the server binary on a free loopback port with the database `db`
    /// (a `postgres://` URL or a file), or a fresh SQLite file when `None`, and
    /// waits for its "listening" line.
    pub fn start_on(db: Option<&str>) -> ServerProcess {
        let binary = server_binary();
        let dir = tempfile::tempdir().expect("temp dir");
        let log = std::fs::File::create(dir.path().join("server.log")).expect("log file");
        let db = db.map_or_else(
            || dir.path().join("bench.db").into(),
            std::ffi::OsString::from,
        );
        let mut child = Command::new(&binary)
            .args(["serve", "--bind", "127.0.0.1:0", "--db"])
            .arg(db)
            .env("APPRENTICE_LOG", "warn")
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {}: {e}", binary.display()));
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if let Some(base) = line.strip_prefix("apprentice listening on ") {
                    let _ = tx.send(base.to_owned());
                }
            }
        });
        let base = rx
            .recv_timeout(Duration::from_secs(60))
            .expect("server did not start");
        let pid = child.id().to_string();
        ServerProcess {
            child,
            dir,
            base,
            pid,
        }
    }
}

impl ServerProcess {
    /// Stops the server with SIGTERM, waits for it, prints the first lines of a
    /// non-empty server log and returns its exit status.
    pub fn stop(mut self) -> ExitStatus {
        let status = Command::new("kill")
            .args(["-TERM", &self.pid])
            .status()
            .expect("kill");
        assert!(status.success(), "kill -TERM failed");
        let exit = self.child.wait().expect("wait for server");
        let log = std::fs::read_to_string(self.dir.path().join("server.log")).unwrap_or_default();
        if !log.trim().is_empty() {
            println!("server log ({} lines), first lines:", log.lines().count());
            for line in log.lines().take(5) {
                println!("  {line}");
            }
        }
        exit
    }
}

/// The `p` quantile (0..=1) of sorted values, NaN when empty.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = (sorted.len().saturating_sub(1) as f64 * p).round() as usize;
    sorted.get(rank).copied().unwrap_or(f64::NAN)
}

/// POSTs JSON; the parsed body on success, else a description of the failure.
pub async fn call(http: &reqwest::Client, url: &str, body: Value) -> Result<Value, String> {
    let r = http
        .post(url)
        .json(&body)
        .send()
        .await
        .map_err(|e| e.to_string())?;
    let status = r.status();
    let text = r.text().await.map_err(|e| e.to_string())?;
    match status.is_success() {
        true => serde_json::from_str(&text).map_err(|e| e.to_string()),
        false => Err(format!("{status}: {text}")),
    }
}

/// An environment variable as a number, or `default`.
pub fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

/// Creates a raw task with `dim` parameters in [−1, 1] and one context variable
/// `s` in [0, 1]; returns the created task.
pub async fn create_raw_task(http: &reqwest::Client, base: &str, name: &str, dim: usize) -> Value {
    let body = serde_json::json!({"name": name, "context": [{"name": "s", "lower": 0.0, "upper": 1.0}],
        "encoding": {"kind": "raw", "dim": dim},
        "bounds": {"lower": vec![-1.0; dim], "upper": vec![1.0; dim]}});
    call(http, &format!("{base}/v1/tasks"), body)
        .await
        .expect("create task")
}

/// The start of a context-free run of `settings` on `n` parameters, without
/// bounds or demonstrations (seed 1).
pub fn context_free_start(settings: &OptimizerSettings, n: usize) -> OptimizerState {
    let context_box = SearchBox {
        lower: Vec::new(),
        upper: Vec::new(),
    };
    OptimizerState::start(
        settings,
        &StartData {
            parameter_dim: n,
            context_dim: 0,
            bounds: None,
            context_box: &context_box,
            demonstrations: &[],
            start_from: None,
            seed: 1,
        },
    )
    .expect("start")
}
