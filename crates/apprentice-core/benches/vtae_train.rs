//! Training time of the `vtae` latent kind on the data set written by
//! `bench/vtae_train.py data` (reaching trajectories, N × T × 3 at 60 Hz), with
//! the kind's defaults besides `epochs` (env `VTAE_EPOCHS`, default 500): β =
//! 0.1, batch 16, Adam lr 1e-3, betas 0.5/0.999. Single-threaded. Writes
//! `{"trace": [[seconds, epoch loss], ...], "seconds"}` to env `BENCH_JSON`, so
//! the script can tell when each side reached a loss.
//! Run: `bench/vtae_train.sh` (generates the data and runs PyTorch on it too).

use std::time::Instant;

use apprentice_core::latent::{
    LatentKind, LatentModel, TrajectoryCodec, TrajectoryData, WeightLayout,
};
use apprentice_core::primitives::Promp;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;
use serde_json::json;

#[derive(Deserialize)]
struct DataSet {
    dt: f64,
    trajectories: Vec<Vec<Vec<f64>>>,
}

fn main() {
    let path = std::env::var("VTAE_DATA").expect("VTAE_DATA: data file of bench/vtae_train.py");
    let data: DataSet =
        serde_json::from_str(&std::fs::read_to_string(&path).expect("readable data file"))
            .expect("data JSON");
    let epochs: u64 = std::env::var("VTAE_EPOCHS")
        .map(|e| e.parse().expect("VTAE_EPOCHS is a number"))
        .unwrap_or(500);
    let codec = TrajectoryCodec::Promp {
        promp: Promp { n_basis: 10 },
    };
    let weights: Vec<Vec<f64>> = data
        .trajectories
        .iter()
        .map(|t| codec.weights(t).expect("encodable"))
        .collect();
    let n = weights.len();
    let options = json!({"epochs": epochs});
    let settings = LatentKind::Vtae
        .settings(
            2,
            options.as_object().expect("object"),
            &WeightLayout::Other("promp"),
        )
        .expect("settings");
    let training = TrajectoryData {
        trajectories: data.trajectories,
        dt: data.dt,
        codec,
    };
    let mut trace: Vec<(f64, f64)> = Vec::new();
    let start = Instant::now();
    let model = LatentModel::fit_with_trajectories(
        settings,
        &weights,
        &vec![vec![]; n],
        Some(&training),
        &mut ChaCha8Rng::seed_from_u64(7),
        &mut |step| {
            trace.push((start.elapsed().as_secs_f64(), -step.objective));
            true
        },
    )
    .expect("fit");
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "apprentice vtae: N = {n}, {epochs} epochs in {seconds:.2} s (training {:.2} s), final epoch loss {:.3}",
        trace.last().map_or(0.0, |t| t.0),
        -model.log_likelihood()
    );
    if let Ok(file) = std::env::var("BENCH_JSON") {
        std::fs::write(
            file,
            json!({"trace": trace, "seconds": seconds}).to_string(),
        )
        .expect("writable BENCH_JSON");
    }
}
