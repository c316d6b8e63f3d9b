//! The ask/tell worker of the SIGKILL tests (tests/crash.rs on one SQLite
//! server, tests/postgres.rs on several PostgreSQL instances): the two runs it
//! drives, and one episode (ask, a short "episode", maybe give up, tell) against
//! whichever server is up, retrying until one answers.

use std::time::{Duration, Instant};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

/// The share of episodes a worker abandons after its ask (the lease must lapse).
pub const ABANDONED: f64 = 0.03;

/// The bodies of the two runs the workers alternate between: `random`, and
/// `ccmaes` with `population`, both with leases of `lease_seconds`.
pub fn load_runs(lease_seconds: i64, population: usize) -> [Value; 2] {
    [
        json!({"optimizer": {"kind": "random"}, "seed": 3, "lease_seconds": lease_seconds}),
        json!({
            "optimizer": {"kind": "ccmaes", "mean": [0, 0, 0], "sigma": 1.0, "population": population},
            "seed": 4,
            "lease_seconds": lease_seconds
        }),
    ]
}

/// A worker's HTTP client: short timeouts, so a killed server is noticed quickly.
pub fn worker_client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(5))
        .connect_timeout(Duration::from_secs(1))
        .build()
        .expect("client")
}

/// What one episode was acknowledged: the trial, and the reward its tell
/// stored (`None` when the worker gave up after the ask).
pub struct Episode {
    /// The trial the ask leased.
    pub trial: i64,
    /// The reward told, if the worker told one.
    pub reward: Option<f64>,
}

/// One episode of worker `index` on `run`: asks with a context in [1, 2) from
/// `rng`, works up to `work_ms`, gives up with probability [`ABANDONED`] or
/// tells the sphere reward, each request sent to the server `next_base` names.
pub async fn episode(
    client: &reqwest::Client,
    next_base: &mut impl FnMut() -> String,
    index: usize,
    run: i64,
    rng: &mut ChaCha8Rng,
    work_ms: u64,
) -> Episode {
    let context = 1.0 + rng.random::<f64>();
    let ask = json!({"context": [context], "worker": format!("w{index}")});
    let path = format!("/v1/runs/{run}/ask");
    let trial = post_until_answered(client, next_base, &path, &ask).await;
    let id = trial["id"].as_i64().expect("trial id");
    tokio::time::sleep(Duration::from_millis(rng.random_range(0..=work_ms))).await;
    if rng.random::<f64>() < ABANDONED {
        return Episode {
            trial: id,
            reward: None,
        };
    }
    let reward = -context
        * trial["weights"]
            .as_array()
            .expect("weights")
            .iter()
            .map(|w| (w.as_f64().unwrap() - 0.5).powi(2))
            .sum::<f64>();
    let path = format!("/v1/runs/{run}/trials/{id}/tell");
    let told = post_until_answered(client, next_base, &path, &json!({"reward": reward})).await;
    assert_eq!(told["state"], "completed");
    assert_eq!(told["reward"].as_f64(), Some(reward));
    Episode {
        trial: id,
        reward: Some(reward),
    }
}

/// POSTs `body` to `path` on the server `next_base` names, asking it again
/// after every connection error or cut-off answer until one answers (a 60 s
/// deadline); the answer must be 200.
pub async fn post_until_answered(
    client: &reqwest::Client,
    next_base: &mut impl FnMut() -> String,
    path: &str,
    body: &Value,
) -> Value {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        assert!(Instant::now() < deadline, "no server answered for 60 s");
        let base = next_base();
        let Ok(response) = client.post(format!("{base}{path}")).json(body).send().await else {
            tokio::time::sleep(Duration::from_millis(20)).await; // retry back-off
            continue;
        };
        let status = response.status().as_u16();
        let Ok(text) = response.text().await else {
            continue; // killed mid-response
        };
        assert_eq!(status, 200, "{path}: {text}");
        return serde_json::from_str(&text).expect("json");
    }
}
