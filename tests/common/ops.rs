//! Operator-side helpers: the `apprentice` CLI (tokens), a new database on the
//! test PostgreSQL server, requests with a bearer token and their headers, and
//! signals without waiting.

use std::path::Path;
use std::process::{Command, ExitStatus, Output};

use serde_json::Value;

use super::{Response, Server};

/// Runs `apprentice ARGS...` to completion.
pub fn cli(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_apprentice"))
        .args(args)
        .env("APPRENTICE_LOG", "warn")
        .output()
        .expect("run apprentice")
}

/// `apprentice token create --db DB ARGS...`; returns the token's id and the token.
pub fn create_token(db: &Path, args: &[&str]) -> (i64, String) {
    let db = db.to_str().expect("utf-8 path");
    let mut all = vec!["token", "create", "--db", db];
    all.extend_from_slice(args);
    let output = cli(&all);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "token create failed: {stderr}");
    let stdout = String::from_utf8(output.stdout).expect("utf-8 token");
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), 1, "stdout is the token alone: {stdout:?}");
    let id = stderr
        .split("token ")
        .nth(1)
        .and_then(|rest| rest.split(' ').next())
        .and_then(|id| id.parse().ok())
        .unwrap_or_else(|| panic!("no token id in {stderr:?}"));
    (id, lines[0].to_owned())
}

/// The environment variable naming the test PostgreSQL server: a URL of a
/// role that may create databases (scripts/lib/postgres.sh sets it).
pub const TEST_POSTGRES: &str = "APPRENTICE_TEST_POSTGRES";

/// A new empty database on the test PostgreSQL server: its URL, or `None`
/// (said on stderr) without a test server.
pub async fn fresh_postgres_database() -> Option<String> {
    use sqlx::Connection as _;
    let Ok(admin) = std::env::var(TEST_POSTGRES) else {
        eprintln!("SKIPPED: needs {TEST_POSTGRES}=postgres://… (scripts/test.sh starts a server)");
        return None;
    };
    let name = format!(
        "apprentice_bb_{:016x}",
        getrandom::u64().expect("OS randomness")
    );
    let mut conn = sqlx::PgConnection::connect(&admin).await.expect("admin");
    sqlx::raw_sql(&format!("CREATE DATABASE {name}"))
        .execute(&mut conn)
        .await
        .expect("create database");
    let base = admin.split('?').next().unwrap();
    Some(format!("{}/{name}", base.rsplit_once('/').unwrap().0))
}

impl Server {
    /// A request with an optional bearer token and JSON body; returns the
    /// response and its headers.
    pub async fn send_as(
        &self,
        token: Option<&str>,
        method: &str,
        path: &str,
        body: Option<&Value>,
    ) -> (Response, reqwest::header::HeaderMap) {
        let method = reqwest::Method::from_bytes(method.as_bytes()).expect("method");
        let mut request = self.http.request(method, format!("{}{}", self.base, path));
        if let Some(token) = token {
            request = request.bearer_auth(token);
        }
        if let Some(body) = body {
            request = request.json(body);
        }
        let response = request.send().await.expect("request");
        let headers = response.headers().clone();
        (Response::from(response).await, headers)
    }

    /// Sends SIGTERM without waiting for the exit (see [`Server::wait`]).
    pub fn terminate(&self) {
        let child = self.child.as_ref().expect("server running");
        let status = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .expect("kill");
        assert!(status.success());
    }

    /// Waits for the server process to exit; returns its status.
    pub fn wait(&mut self) -> ExitStatus {
        self.child
            .take()
            .expect("server running")
            .wait()
            .expect("wait for server")
    }
}
