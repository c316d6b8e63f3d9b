//! Black-box tests: the real `apprentice` server on 127.0.0.1 with a temporary
//! database, and the real `apprentice-sim` binary working runs against it.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

/// The server binary in this profile's directory. `cargo test --workspace`
/// (the test command) has just built it with the same features as everything
/// else; run alone, this crate's tests build it when it is missing.
fn server_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("test binary path");
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>");
    let server = profile_dir.join("apprentice");
    if !server.is_file() {
        let mut build = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()));
        build.args(["build", "-q", "-p", "apprentice", "--bin", "apprentice"]);
        if profile_dir.ends_with("release") {
            build.arg("--release");
        }
        let status = build.status().expect("run cargo build");
        assert!(status.success(), "cargo build -p apprentice failed");
    }
    server
}

/// A running server.
struct Server {
    child: Child,
    base: String,
    dir: tempfile::TempDir,
}

impl Server {
    /// Starts a server on a fresh database at `bind` (port 0: any free port).
    fn start(bind: &str) -> Server {
        Self::start_in(tempfile::tempdir().expect("temp dir"), bind)
    }

    /// Starts a server on the database in `dir`.
    fn start_in(dir: tempfile::TempDir, bind: &str) -> Server {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.path().join("server.log"))
            .expect("log file");
        let mut child = Command::new(server_binary())
            .args(["serve", "--durability", "normal", "--bind", bind, "--db"])
            .arg(dir.path().join("apprentice.db"))
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("spawn apprentice");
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
        Server { child, base, dir }
    }

    /// Kills the server and hands back its database directory.
    fn crash(mut self) -> tempfile::TempDir {
        self.child.kill().expect("kill");
        self.child.wait().expect("reap");
        let dir = tempfile::tempdir().expect("temp dir");
        std::mem::replace(&mut self.dir, dir)
    }

    fn get(&self, path: &str) -> Value {
        let url = format!("{}{path}", self.base);
        block(async move { reqwest::get(url).await.unwrap().json().await.unwrap() })
    }

    fn post(&self, path: &str, body: Value) -> Value {
        let url = format!("{}{path}", self.base);
        block(async move {
            let resp = reqwest::Client::new()
                .post(url)
                .json(&body)
                .send()
                .await
                .unwrap();
            assert!(resp.status().is_success(), "{}", resp.status());
            resp.json().await.unwrap()
        })
    }
}

/// The trial counts of a run summary.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct TrialCounts {
    leased: i64,
    completed: i64,
    failed: i64,
    expired: i64,
}

impl TrialCounts {
    fn of(summary: &Value) -> TrialCounts {
        let count = |state: &str| summary["trials"][state].as_i64().expect("trial count");
        TrialCounts {
            leased: count("leased"),
            completed: count("completed"),
            failed: count("failed"),
            expired: count("expired"),
        }
    }
}

impl Server {
    /// Polls run `run` until its trial counts satisfy `done`, for at most a minute;
    /// returns the counts that did.
    fn wait_for_trials(&self, run: i64, done: impl Fn(&TrialCounts) -> bool) -> TrialCounts {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let summary = self.get(&format!("/v1/runs/{run}"));
            let counts = TrialCounts::of(&summary);
            if done(&counts) {
                return counts;
            }
            assert!(
                Instant::now() < deadline,
                "run {run} never got there: {summary}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn block<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
        .block_on(f)
}

/// The worker binary with arguments.
fn sim(args: &[&str]) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_apprentice-sim"));
    cmd.args(args);
    cmd
}

fn run_ok(mut cmd: Command) -> Output {
    let out = cmd.output().expect("run apprentice-sim");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// `setup` prints the id of a task carrying its demonstrations.
fn setup(server: &Server, task: &str, demos: usize) -> i64 {
    let out = run_ok(sim(&[
        "setup",
        task,
        "--server",
        &server.base,
        "--demos",
        &demos.to_string(),
        "--seed",
        "3",
    ]));
    stdout(&out).trim().parse().expect("task id on stdout")
}

/// Without `--demos`, `setup` uploads the paper's count: feeding's 100, two
/// instructors with 50 each.
#[test]
fn setup_uploads_the_papers_demonstrations_by_default() {
    let server = Server::start("127.0.0.1:0");
    let out = run_ok(sim(&["setup", "feeding", "--server", &server.base]));
    let task: i64 = stdout(&out).trim().parse().expect("task id on stdout");
    let page = server.get(&format!("/v1/tasks/{task}/demonstrations?limit=1000"));
    let labels: Vec<&str> = page["items"]
        .as_array()
        .expect("demonstration list")
        .iter()
        .map(|d| d["label"].as_str().expect("label"))
        .collect();
    assert_eq!(labels.len(), 100);
    assert_eq!(labels.iter().filter(|l| **l == "vertical-dip").count(), 50);
}

#[test]
fn setup_and_work_a_tetherball_run_with_ccmaes() {
    let server = Server::start("127.0.0.1:0");
    let task = setup(&server, "tetherball", 4);
    let t = server.get(&format!("/v1/tasks/{task}"));
    assert_eq!(
        (t["demonstrations"].as_i64(), t["parameter_dim"].as_i64()),
        (Some(4), Some(20))
    );
    let run = server.post(
        &format!("/v1/tasks/{task}/runs"),
        json!({"optimizer": {"kind": "ccmaes"}, "seed": 5}),
    )["id"]
        .as_i64()
        .unwrap();
    let out = run_ok(sim(&[
        "work",
        "--server",
        &server.base,
        "--run",
        &run.to_string(),
        "--episodes",
        "12",
        "--concurrency",
        "2",
        "--quiet",
    ]));
    assert!(
        stdout(&out).contains("12 episodes told"),
        "{}",
        stdout(&out)
    );
    let summary = server.get(&format!("/v1/runs/{run}"));
    assert_eq!(summary["trials"]["completed"], 12, "{summary}");
    assert_eq!(summary["trials"]["leased"], 0);
    // Every tell carried `success` (hit or miss).
    assert!(summary["success_rate"].is_number(), "{summary}");
}

#[test]
fn tetherball_variants_set_up_their_own_dmp_and_start_at_the_goal() {
    let server = Server::start("127.0.0.1:0");
    let task = setup(&server, "tetherball:4", 2);
    let t = server.get(&format!("/v1/tasks/{task}"));
    assert_eq!(t["parameter_dim"].as_i64(), Some(16), "{t}");
    let encoding = &t["encoding"];
    assert_eq!(encoding["basis"], 4, "{t}");
    assert_eq!(
        encoding["start"], encoding["goal"],
        "start pose = goal pose: {t}"
    );
}

#[test]
fn random_search_on_feeding_with_local_decoding() {
    let server = Server::start("127.0.0.1:0");
    let task = setup(&server, "feeding", 6);
    let run = server.post(
        &format!("/v1/tasks/{task}/runs"),
        json!({"optimizer": {"kind": "random"}, "seed": 2}),
    )["id"]
        .as_i64()
        .unwrap();
    run_ok(sim(&[
        "work",
        "--server",
        &server.base,
        "--run",
        &run.to_string(),
        "--episodes",
        "8",
        "--local-decode",
        "--quiet",
    ]));
    assert_eq!(
        server.get(&format!("/v1/runs/{run}"))["trials"]["completed"],
        8
    );
}

#[test]
fn ctrl_c_finishes_in_flight_episodes_and_heartbeats_keep_leases() {
    let server = Server::start("127.0.0.1:0");
    let task = setup(&server, "feeding", 2);
    // Lease of 1 s, episodes paced at 2.9 s: only heartbeats keep them alive.
    let body = json!({"optimizer": {"kind": "random"}, "seed": 1, "lease_seconds": 1});
    let run = server.post(&format!("/v1/tasks/{task}/runs"), body)["id"]
        .as_i64()
        .unwrap();
    let child = sim(&[
        "work",
        "--server",
        &server.base,
        "--run",
        &run.to_string(),
        "--episodes",
        "100",
        "--concurrency",
        "2",
        "--realtime",
        "--quiet",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .expect("spawn worker");
    // Interrupt once the first two episodes were told (each outlived its 1 s lease
    // on heartbeats alone) and the next two are in flight.
    let at_signal = server.wait_for_trials(run, |t| t.completed >= 2 && t.leased == 2);
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let start = Instant::now();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        start.elapsed() < Duration::from_secs(6),
        "stop took {:?}",
        start.elapsed()
    );
    let text = stdout(&out);
    assert!(text.contains("(interrupted)"), "{text}");
    let told: i64 = text
        .split(" episodes told")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("count");
    let summary = server.get(&format!("/v1/runs/{run}"));
    let trials = TrialCounts::of(&summary);
    // The episodes in flight at the interrupt were finished and told, and nothing
    // else was asked: every trial of the run is completed, none late.
    assert!(
        told >= at_signal.completed + at_signal.leased,
        "{text} after {at_signal:?}"
    );
    assert_eq!(
        trials,
        TrialCounts {
            completed: told,
            ..TrialCounts::default()
        },
        "{summary}"
    );
    assert_eq!(summary["late_tells"], 0, "{summary}");
}

#[test]
fn worker_retries_until_the_server_is_back() {
    // A fixed port, so the restarted server answers on the same address.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let bind = format!("127.0.0.1:{port}");
    let server = Server::start(&bind);
    let task = setup(&server, "sphere:2x2", 0);
    let run = server.post(
        &format!("/v1/tasks/{task}/runs"),
        json!({"optimizer": {"kind": "random"}, "seed": 4}),
    )["id"]
        .as_i64()
        .unwrap();
    let base = server.base.clone();
    let dir = server.crash();
    // While the server is down, a stand-in on its port answers 503 twice; then the
    // port is closed (refused connections) until the server is back.
    let stand_in = std::net::TcpListener::bind(&bind).expect("bind the stand-in");
    let worker = sim(&[
        "work",
        "--server",
        &base,
        "--run",
        &run.to_string(),
        "--episodes",
        "5",
        "--quiet",
    ])
    .stdout(Stdio::piped())
    .stderr(Stdio::piped())
    .spawn()
    .unwrap();
    for _ in 0..2 {
        let (connection, _) = stand_in.accept().expect("the worker connects");
        answer_unavailable(connection);
    }
    drop(stand_in);
    let server = Server::start_in(dir, &bind);
    let out = worker.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = stdout(&out);
    let retries: u64 = text
        .split(" retries")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|n| n.parse().ok())
        .expect("retry count in the summary");
    // The two 503s, at least, were retried.
    assert!(retries >= 2, "{text}");
    assert_eq!(
        server.get(&format!("/v1/runs/{run}"))["trials"]["completed"],
        5
    );
}

/// Reads one HTTP request from `connection` and answers 503 (retried by the worker).
fn answer_unavailable(connection: std::net::TcpStream) {
    use std::io::{Read, Write};
    let mut reader = BufReader::new(connection);
    let mut content_length = 0;
    loop {
        let mut line = String::new();
        reader.read_line(&mut line).expect("request line");
        if line.trim().is_empty() {
            break;
        }
        if let Some((name, value)) = line.split_once(':') {
            if name.eq_ignore_ascii_case("content-length") {
                content_length = value.trim().parse().expect("content length");
            }
        }
    }
    let mut body = vec![0; content_length];
    reader.read_exact(&mut body).expect("request body");
    reader
        .get_mut()
        .write_all(
            b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
        )
        .expect("answer");
}

#[test]
fn adapt_runs_bo_ucb_in_a_cgplvm_at_each_new_context() {
    let server = Server::start("127.0.0.1:0");
    let out_dir = tempfile::tempdir().unwrap();
    let out = run_ok(sim(&[
        "adapt",
        "feeding",
        "--optimizer",
        "bo-ucb",
        "--latent",
        "cgplvm:2",
        "--latent-options",
        r#"{"margin": 0}"#,
        "--model-box",
        "--demos",
        "20",
        "--contexts",
        "2",
        "--trials",
        "4",
        "--server",
        &server.base,
        "--out",
        out_dir.path().to_str().unwrap(),
    ]));
    let table = stdout(&out);
    assert!(table.contains("| 4 |"), "{table}");
    // `--model-box`: every run searches the model's (here minimum) latent box.
    let model = server.get("/v1/tasks/1/models/1");
    assert!(
        model["summary"]["latent_box"]["lower"].is_array(),
        "{model}"
    );
    let csv = std::fs::read_to_string(out_dir.path().join("feeding_bo-ucb_cgplvm2_adapt.csv"))
        .expect("adapt CSV");
    let rows: Vec<Vec<&str>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').collect())
        .collect();
    assert_eq!(rows.len(), 8);
    // One run per context, each with four trials at that one context, all
    // told in the model's latent space; the best reward never decreases.
    for run in ["1", "2"] {
        let trials = server.get(&format!("/v1/runs/{run}"));
        assert_eq!(trials["trials"]["completed"], 4, "{trials}");
        assert_eq!(trials["space"]["kind"], "latent", "{trials}");
        assert_eq!(
            trials["optimizer"]["search_box"], model["summary"]["latent_box"],
            "{trials}"
        );
        let best: Vec<f64> = rows
            .iter()
            .filter(|r| r[1] == run)
            .map(|r| r[4].parse().unwrap())
            .collect();
        assert!(best.windows(2).all(|w| w[1] >= w[0]), "{best:?}");
    }
    let listed = server.get("/v1/runs/1/trials?limit=10");
    let contexts: Vec<&Value> = listed["items"]
        .as_array()
        .expect("trial list")
        .iter()
        .map(|t| &t["context"])
        .collect();
    assert!(contexts.windows(2).all(|w| w[0] == w[1]), "{contexts:?}");
}
