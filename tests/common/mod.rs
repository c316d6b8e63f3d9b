//! Black-box test harness: the real `apprentice` binary on 127.0.0.1:0 with a
//! SQLite file in a temporary directory, driven over HTTP with reqwest.
#![allow(dead_code)] // each test binary uses a different part of the harness

pub mod load;
pub mod ops;
pub mod sphere;

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use serde_json::{json, Value};

/// A running server process.
pub struct Server {
    child: Option<Child>,
    /// Base URL, e.g. `http://127.0.0.1:40123`.
    pub base: String,
    /// The database file.
    pub db: PathBuf,
    dir: Arc<tempfile::TempDir>,
    /// HTTP client.
    pub http: reqwest::Client,
}

impl Server {
    /// Starts a server on a fresh database.
    pub fn start() -> Server {
        Server::start_with(Arc::new(tempfile::tempdir().expect("temp dir")), &[])
    }

    /// Starts a server on the database of `dir` with extra flags.
    pub fn start_with(dir: Arc<tempfile::TempDir>, extra: &[&str]) -> Server {
        Server::start_on(dir, "127.0.0.1:0", extra)
    }

    /// Starts a server on the database of `dir`, listening on `bind` (e.g. the
    /// address of a killed predecessor, to restart on the same port).
    pub fn start_on(dir: Arc<tempfile::TempDir>, bind: &str, extra: &[&str]) -> Server {
        Server::try_start_on(dir, bind, extra)
            .unwrap_or_else(|log| panic!("server did not start; log: {log}"))
    }

    /// Like [`Server::start_on`], but a server that does not come up (e.g. the
    /// port is taken) is an error carrying the server's log.
    pub fn try_start_on(
        dir: Arc<tempfile::TempDir>,
        bind: &str,
        extra: &[&str],
    ) -> Result<Server, String> {
        let db = dir.path().join("apprentice.db");
        Server::try_start_db(dir, db.as_os_str(), bind, extra)
    }

    /// Starts a server on the database `db` (a file or a `postgres://` URL),
    /// logging to `dir`; `db` must be UTF-8.
    pub fn start_db(dir: Arc<tempfile::TempDir>, db: &str, extra: &[&str]) -> Server {
        Server::try_start_db(dir, db.as_ref(), "127.0.0.1:0", extra)
            .unwrap_or_else(|log| panic!("server did not start; log: {log}"))
    }

    /// Like [`Server::start_db`] on `bind`; a server that does not come up is an
    /// error carrying the server's log.
    pub fn try_start_db(
        dir: Arc<tempfile::TempDir>,
        db: &std::ffi::OsStr,
        bind: &str,
        extra: &[&str],
    ) -> Result<Server, String> {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(dir.path().join("server.log"))
            .expect("log file");
        let mut child = Command::new(env!("CARGO_BIN_EXE_apprentice"))
            .arg("serve")
            .args(["--bind", bind, "--db"])
            .arg(db)
            .args(extra)
            .env("APPRENTICE_LOG", "info")
            .stdout(Stdio::piped())
            .stderr(log)
            .spawn()
            .expect("spawn apprentice");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(stdout).lines();
            for line in lines.by_ref().map_while(Result::ok) {
                if let Some(base) = line.strip_prefix("apprentice listening on ") {
                    let _ = tx.send(base.to_owned());
                }
            }
        });
        let Ok(base) = rx.recv_timeout(Duration::from_secs(60)) else {
            let _ = child.kill();
            let _ = child.wait();
            return Err(read_log(dir.path()));
        };
        Ok(Server {
            child: Some(child),
            base,
            db: PathBuf::from(db),
            dir,
            http: reqwest::Client::new(),
        })
    }

    /// The temporary directory holding the database (to restart on it).
    pub fn dir(&self) -> Arc<tempfile::TempDir> {
        self.dir.clone()
    }

    /// The server process's id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("server running").id()
    }

    /// The server's log so far.
    pub fn log(&self) -> String {
        read_log(self.dir.path())
    }

    /// Sends SIGTERM and waits for a clean exit; returns the exit status.
    pub fn stop(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().expect("server running");
        let status = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
        child.wait().expect("wait for server")
    }

    /// Sends SIGKILL (a crash) and reaps the process.
    pub fn kill(&mut self) {
        let mut child = self.child.take().expect("server running");
        child.kill().expect("kill -9");
        child.wait().expect("reap");
    }

    /// A request with a JSON body; returns status, content type and the parsed body.
    pub async fn send(&self, method: &str, path: &str, body: Option<&Value>) -> Response {
        let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
        let mut request = self.http.request(method, format!("{}{}", self.base, path));
        if let Some(body) = body {
            request = request.json(body);
        }
        Response::from(request.send().await.expect("request")).await
    }

    /// POST with a raw body and content type.
    pub async fn post_raw(
        &self,
        path: &str,
        content_type: &str,
        body: impl Into<reqwest::Body>,
    ) -> Response {
        let response = self
            .http
            .post(format!("{}{}", self.base, path))
            .header("content-type", content_type)
            .body(body)
            .send()
            .await
            .expect("request");
        Response::from(response).await
    }

    /// GET.
    pub async fn get(&self, path: &str) -> Response {
        self.send("GET", path, None).await
    }

    /// POST with a JSON body.
    pub async fn post(&self, path: &str, body: Value) -> Response {
        self.send("POST", path, Some(&body)).await
    }

    /// Uploads demonstrations to a task (must answer 201); returns the answer.
    pub async fn add_demonstrations(
        &self,
        task: i64,
        demonstrations: impl serde::Serialize,
    ) -> Value {
        let body = json!({ "demonstrations": demonstrations });
        self.post(&format!("/v1/tasks/{task}/demonstrations"), body)
            .await
            .expect(201)
            .json
    }

    /// GET that must answer 200; returns the JSON body.
    pub async fn get_json(&self, path: &str) -> Value {
        self.get(path).await.expect(200).json
    }

    /// Asks run `run` for a trial (the body holds the context); must answer 200.
    pub async fn ask(&self, run: i64, body: Value) -> Value {
        self.post(&format!("/v1/runs/{run}/ask"), body)
            .await
            .expect(200)
            .json
    }

    /// Tells trial `trial` of run `run` a reward; must answer 200.
    pub async fn tell(&self, run: i64, trial: i64, reward: f64) -> Value {
        self.post(
            &format!("/v1/runs/{run}/trials/{trial}/tell"),
            json!({ "reward": reward }),
        )
        .await
        .expect(200)
        .json
    }

    /// The value of one metric series (its name with any labels, e.g.
    /// `apprentice_panics_total{site="handler"}`) in `/metrics`.
    pub async fn metric(&self, series: &str) -> f64 {
        let metrics = self.get("/metrics").await.expect(200).text;
        metrics
            .lines()
            .find_map(|line| line.strip_prefix(series)?.strip_prefix(' '))
            .and_then(|value| value.parse().ok())
            .unwrap_or_else(|| panic!("no series {series} in /metrics:\n{metrics}"))
    }

    /// Waits until the metric series `series` reaches `at_least` (a 30 s deadline).
    pub async fn wait_for_metric(&self, series: &str, at_least: f64) {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
        loop {
            let value = self.metric(series).await;
            if value >= at_least {
                return;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "{series} is {value} after 30 s, expected {at_least}"
            );
            tokio::time::sleep(std::time::Duration::from_millis(10)).await; // poll interval
        }
    }

    /// Polls a model until its fit has ended (ready or failed; a 300 s deadline)
    /// and returns it.
    pub async fn finished_model(&self, task: i64, model: i64) -> Value {
        let deadline = std::time::Instant::now() + Duration::from_secs(300);
        loop {
            let model = self
                .get_json(&format!("/v1/tasks/{task}/models/{model}"))
                .await;
            if !matches!(model["status"].as_str(), Some("queued" | "fitting")) {
                return model;
            }
            assert!(
                std::time::Instant::now() < deadline,
                "fit too slow: {model}"
            );
            tokio::time::sleep(Duration::from_millis(50)).await; // poll interval
        }
    }

    /// Creates a model of `task` from `body` and returns it once its fit has
    /// ended, asserting that it is ready.
    pub async fn ready_model(&self, task: i64, body: Value) -> Value {
        let created = self
            .post(&format!("/v1/tasks/{task}/models"), body)
            .await
            .expect(202)
            .json;
        let model = self
            .finished_model(task, created["id"].as_i64().unwrap())
            .await;
        assert_eq!(model["status"], "ready", "fit failed: {model}");
        model
    }

    /// Row counts of every table, to check that a rejected request stored nothing.
    pub async fn row_counts(&self) -> Vec<(String, i64)> {
        let options = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&self.db)
            .read_only(true);
        let pool = sqlx::SqlitePool::connect_with(options)
            .await
            .expect("open db");
        let mut counts = Vec::new();
        for table in apprentice::store::copy::TABLES {
            let n: i64 = sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
                .fetch_one(&pool)
                .await
                .expect("count");
            counts.push((table.to_owned(), n));
        }
        pool.close().await;
        counts
    }

    /// Opens the database read-only for assertions.
    pub async fn db_pool(&self) -> sqlx::SqlitePool {
        let options = sqlx::sqlite::SqliteConnectOptions::new()
            .filename(&self.db)
            .read_only(true);
        sqlx::SqlitePool::connect_with(options)
            .await
            .expect("open db")
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

fn read_log(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("server.log")).unwrap_or_default()
}

/// A response, read whole.
#[derive(Debug)]
pub struct Response {
    /// HTTP status.
    pub status: u16,
    /// Content type header.
    pub content_type: String,
    /// Body parsed as JSON (`Value::Null` when it is not JSON).
    pub json: Value,
    /// Raw body text.
    pub text: String,
}

impl Response {
    async fn from(response: reqwest::Response) -> Response {
        let status = response.status().as_u16();
        let content_type = response
            .headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_owned();
        let text = response.text().await.expect("body");
        let json = serde_json::from_str(&text).unwrap_or(Value::Null);
        Response {
            status,
            content_type,
            json,
            text,
        }
    }

    /// Asserts the status, printing the body on mismatch.
    pub fn expect(self, status: u16) -> Response {
        assert_eq!(
            self.status, status,
            "unexpected status; body: {}",
            self.text
        );
        self
    }

    /// Asserts a problem+json response with this status; returns the offending fields.
    pub fn expect_problem(self, status: u16) -> Vec<String> {
        assert_eq!(
            self.status, status,
            "unexpected status; body: {}",
            self.text
        );
        assert_eq!(
            self.content_type, "application/problem+json",
            "body: {}",
            self.text
        );
        for key in ["type", "title", "status", "detail"] {
            assert!(
                self.json.get(key).is_some(),
                "problem without {key}: {}",
                self.text
            );
        }
        assert_eq!(self.json["status"], status);
        self.json["errors"]
            .as_array()
            .map(|errors| {
                errors
                    .iter()
                    .map(|e| e["field"].as_str().unwrap_or_default().to_owned())
                    .collect()
            })
            .unwrap_or_default()
    }
}

/// A 2-dof ProMP task with one context dimension in [0, 1] and 5 basis functions.
pub fn promp_task() -> Value {
    json!({
        "name": "reach",
        "context": [{"name": "goal_y", "lower": 0.0, "upper": 1.0}],
        "trajectory": {"dof": 2, "steps": 20, "dt": 0.05},
        "encoding": {"kind": "promp", "basis": 5},
        "metadata": {"robot": "ur5"}
    })
}

/// A 3-parameter raw task with bounds and a 1-D context.
pub fn raw_task() -> Value {
    json!({
        "name": "sphere",
        "context": [{"name": "s", "lower": 1.0, "upper": 2.0}],
        "encoding": {"kind": "raw", "dim": 3},
        "bounds": {"lower": [-5.0, -5.0, -5.0], "upper": [5.0, 5.0, 5.0]}
    })
}

/// A minimum-jerk trajectory of `steps` rows from `from` to `to`.
pub fn min_jerk(from: &[f64], to: &[f64], steps: usize) -> Vec<Vec<f64>> {
    (0..steps)
        .map(|j| {
            let t = j as f64 / (steps - 1) as f64;
            let s = 10.0 * t.powi(3) - 15.0 * t.powi(4) + 6.0 * t.powi(5);
            from.iter().zip(to).map(|(a, b)| a + (b - a) * s).collect()
        })
        .collect()
}

/// The numbers of a JSON array.
pub fn floats(value: &Value) -> Vec<f64> {
    serde_json::from_value(value.clone()).unwrap_or_else(|_| panic!("numbers: {value}"))
}

/// Creates a task and returns its id.
pub async fn create_task(server: &Server, task: Value) -> i64 {
    server.post("/v1/tasks", task).await.expect(201).json["id"]
        .as_i64()
        .expect("task id")
}

/// Creates a run and returns its id.
pub async fn create_run(server: &Server, task_id: i64, run: Value) -> i64 {
    server
        .post(&format!("/v1/tasks/{task_id}/runs"), run)
        .await
        .expect(201)
        .json["id"]
        .as_i64()
        .expect("run id")
}
