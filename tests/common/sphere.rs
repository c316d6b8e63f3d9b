//! BOLeRo's contextual sphere in its 2-D form, the `bo-ucb` tests' objective.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use super::{floats, Server};

/// G of BOLeRo's contextual benchmark form: x = θ + G s, reward −‖x‖², so the
/// optimal parameters for context s are θ*(s) = −G s.
pub const G: [f64; 2] = [0.6, -0.4];

/// The reward of parameters `theta` at context `s`.
pub fn reward(theta: &[f64], s: f64) -> f64 {
    -theta
        .iter()
        .zip(G)
        .map(|(t, g)| (t + g * s).powi(2))
        .sum::<f64>()
}

/// The 2-D quadratic contextual sphere with a 1-D context in [1, 2] (docs/SIM_TASKS.md).
pub fn sphere_task() -> Value {
    json!({
        "name": "contextual-sphere-2d",
        "context": [{"name": "s", "lower": 1.0, "upper": 2.0}],
        "encoding": {"kind": "raw", "dim": 2},
        "bounds": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0]}
    })
}

/// Asks and tells `trials` trials one after the other at random contexts,
/// sending trial k to `servers[k % len]`; returns the asked weights.
pub async fn optimize_sequentially(
    servers: &[&Server],
    run: i64,
    trials: usize,
    seed: u64,
) -> Vec<Value> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut asked = Vec::new();
    for k in 0..trials {
        let server = servers[k % servers.len()];
        let s: f64 = rng.random_range(1.0..2.0);
        let trial = server.ask(run, json!({ "context": [s] })).await;
        let r = reward(&floats(&trial["weights"]), s);
        server.tell(run, trial["id"].as_i64().unwrap(), r).await;
        asked.push(trial["weights"].clone());
    }
    asked
}
