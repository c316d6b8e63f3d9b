//! HTTP client of the Apprentice API v1 with retries: connection errors and 5xx
//! answers are retried with exponential backoff.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use serde::Deserialize;
use serde_json::{json, Value};

/// Backoff of the first retry.
const FIRST_BACKOFF: Duration = Duration::from_millis(100);
/// Longest backoff between two attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(5);
/// Attempts of one request before giving up (about a minute of backoff).
const MAX_ATTEMPTS: u32 = 16;
/// Timeout of one request.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(120);

/// An HTTP answer outside 2xx.
#[derive(Debug, Clone, PartialEq)]
pub struct HttpError {
    /// Method and path of the request.
    pub request: String,
    /// HTTP status.
    pub status: u16,
    /// Body of the answer (problem+json, as text).
    pub body: String,
}

impl std::fmt::Display for HttpError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} answered {}: {}",
            self.request, self.status, self.body
        )
    }
}

impl std::error::Error for HttpError {}

/// A trial as the server sends it (the fields the worker uses).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Trial {
    /// Trial id.
    pub id: i64,
    /// 1-based ask number within the run.
    pub number: i64,
    /// Context the trial was asked for.
    pub context: Vec<f64>,
    /// Parameters to execute.
    pub weights: Vec<f64>,
    /// Decoded trajectory, when asked for.
    #[serde(default)]
    pub trajectory: Option<Vec<Vec<f64>>>,
    /// Optimiser generation.
    pub generation: i64,
}

/// The Apprentice API over HTTP.
#[derive(Debug)]
pub struct Client {
    http: reqwest::Client,
    base: String,
    token: Option<String>,
    retries: AtomicU64,
}

/// Whether a transport error is worth retrying (the request may not have arrived).
fn transient(err: &reqwest::Error) -> bool {
    err.is_connect() || err.is_timeout() || err.is_request() || err.is_body() || err.is_decode()
}

impl Client {
    /// A client of the server at `base` (e.g. `http://127.0.0.1:8080`), with an
    /// optional bearer token.
    pub fn new(base: &str, token: Option<String>) -> anyhow::Result<Self> {
        let http = reqwest::Client::builder()
            .timeout(REQUEST_TIMEOUT)
            .build()?;
        Ok(Self {
            http,
            base: base.trim_end_matches('/').to_owned(),
            token,
            retries: AtomicU64::new(0),
        })
    }

    /// Retries made so far (all requests).
    pub fn retries(&self) -> u64 {
        self.retries.load(Ordering::Relaxed)
    }

    /// One request, retried on transport errors and 5xx; non-2xx answers below
    /// 500 are returned as [`HttpError`] at once. `give_up` is checked before
    /// every retry.
    async fn request_with(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&Value>,
        give_up: &(dyn Fn() -> bool + Sync),
    ) -> anyhow::Result<Value> {
        let url = format!("{}{}", self.base, path);
        let what = format!("{method} {path}");
        let mut backoff = FIRST_BACKOFF;
        let mut attempt = 1;
        loop {
            let mut req = self.http.request(method.clone(), &url);
            if let Some(token) = &self.token {
                req = req.bearer_auth(token);
            }
            if let Some(body) = body {
                req = req.json(body);
            }
            let failure = match req.send().await {
                Ok(resp) => {
                    let status = resp.status();
                    match resp.text().await {
                        Ok(text) if status.is_success() => {
                            return Ok(serde_json::from_str(&text).unwrap_or(Value::Null));
                        }
                        Ok(text) => {
                            let err = HttpError {
                                request: what.clone(),
                                status: status.as_u16(),
                                body: text,
                            };
                            match status.is_server_error() {
                                true => anyhow::Error::new(err),
                                false => return Err(err.into()),
                            }
                        }
                        Err(e) if transient(&e) => anyhow::Error::new(e),
                        Err(e) => return Err(e.into()),
                    }
                }
                Err(e) if transient(&e) => anyhow::Error::new(e),
                Err(e) => return Err(e.into()),
            };
            if attempt >= MAX_ATTEMPTS || give_up() {
                return Err(failure.context(format!("{what}: giving up after {attempt} attempts")));
            }
            self.retries.fetch_add(1, Ordering::Relaxed);
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(MAX_BACKOFF);
            attempt += 1;
        }
    }

    /// A request that retries until it succeeds or the attempts run out.
    async fn request(
        &self,
        method: reqwest::Method,
        path: &str,
        body: Option<&Value>,
    ) -> anyhow::Result<Value> {
        self.request_with(method, path, body, &|| false).await
    }

    /// GET a JSON document.
    pub async fn get(&self, path: &str) -> anyhow::Result<Value> {
        self.request(reqwest::Method::GET, path, None).await
    }

    /// POST a JSON body.
    pub async fn post(&self, path: &str, body: &Value) -> anyhow::Result<Value> {
        self.request(reqwest::Method::POST, path, Some(body)).await
    }

    /// Creates a task; returns its id.
    pub async fn create_task(&self, definition: &Value) -> anyhow::Result<i64> {
        id_of(&self.post("/v1/tasks", definition).await?)
    }

    /// Uploads demonstrations (all or nothing); returns how many were stored.
    pub async fn upload_demonstrations(
        &self,
        task: i64,
        demos: Vec<Value>,
    ) -> anyhow::Result<usize> {
        let body = json!({ "demonstrations": demos });
        let answer = self
            .post(&format!("/v1/tasks/{task}/demonstrations"), &body)
            .await?;
        Ok(answer["ids"].as_array().map_or(0, Vec::len))
    }

    /// Creates a run on a task; returns its id.
    pub async fn create_run(&self, task: i64, body: &Value) -> anyhow::Result<i64> {
        id_of(&self.post(&format!("/v1/tasks/{task}/runs"), body).await?)
    }

    /// Asks for a trial. A failed ask is simply asked again (the server lets an
    /// orphaned lease expire); `give_up` stops the retries, e.g. on Ctrl-C.
    pub async fn ask(
        &self,
        run: i64,
        context: &[f64],
        worker: &str,
        include_trajectory: bool,
        give_up: &(dyn Fn() -> bool + Sync),
    ) -> anyhow::Result<Trial> {
        let body =
            json!({"context": context, "worker": worker, "include_trajectory": include_trajectory});
        let path = format!("/v1/runs/{run}/ask");
        let answer = self
            .request_with(reqwest::Method::POST, &path, Some(&body), give_up)
            .await?;
        Ok(serde_json::from_value(answer)?)
    }

    /// Tells a trial's reward; re-sending after a lost answer is safe (tells are
    /// idempotent on the server).
    pub async fn tell(
        &self,
        run: i64,
        trial: i64,
        reward: f64,
        success: Option<bool>,
    ) -> anyhow::Result<Value> {
        let mut body = json!({ "reward": reward });
        if let Some(s) = success {
            body["success"] = json!(s);
        }
        self.post(&format!("/v1/runs/{run}/trials/{trial}/tell"), &body)
            .await
    }

    /// Fails a trial with a reason.
    pub async fn fail(&self, run: i64, trial: i64, reason: &str) -> anyhow::Result<Value> {
        let body = json!({ "reason": reason });
        self.post(&format!("/v1/runs/{run}/trials/{trial}/fail"), &body)
            .await
    }

    /// Extends a trial's lease.
    pub async fn heartbeat(&self, run: i64, trial: i64) -> anyhow::Result<Value> {
        self.post(
            &format!("/v1/runs/{run}/trials/{trial}/heartbeat"),
            &json!({}),
        )
        .await
    }
}

/// The `id` of a created resource.
pub fn id_of(answer: &Value) -> anyhow::Result<i64> {
    answer["id"]
        .as_i64()
        .ok_or_else(|| anyhow::anyhow!("answer without an id: {answer}"))
}
