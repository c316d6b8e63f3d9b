//! The measurement behind the eigenforce default `center = true`
//! (docs/MODELS.md): libraries of n = 1..10 joint components fitted with and
//! without centring on 1000 `strokes` demonstrations, scored on 200 held-out
//! ones by the RMSE of their encoded-then-decoded weights' rollouts (with each
//! demonstration's own start and goal) against the demonstrated strokes.
//!
//! `cargo run --release -p apprentice-sim --example eigenforce_centring`

use apprentice_core::latent::{LatentKind, LatentModel, WeightLayout};
use apprentice_sim::tasks::{stream_rng, strokes::Strokes, Encoding, Motion, TaskModel};
use rand::SeedableRng;
use serde_json::{json, Value};

fn main() -> anyhow::Result<()> {
    let task = Strokes::new(25, 1);
    let Encoding::Dmp { dmp, steps, dt, .. } = task.encoding() else {
        unreachable!("strokes are DMP-encoded")
    };
    let demos = task.demonstrations(1200, &mut stream_rng(1, 1));
    let encoded: Vec<_> = demos
        .iter()
        .map(|d| {
            let Motion::Trajectory(t) = &d.motion else {
                unreachable!()
            };
            (t.clone(), dmp.encode(t, dt).expect("strokes fit the DMP"))
        })
        .collect();
    let (train, test) = encoded.split_at(1000);
    let weights: Vec<Vec<f64>> = train.iter().map(|(_, e)| e.weights.clone()).collect();
    let layout = WeightLayout::Dmp { dmp, dof: 2 };
    println!("n\tcentred_rmse\tuncentred_rmse\tcentred_ev\tuncentred_ev");
    for n in 1..=10 {
        let mut row = vec![n.to_string()];
        let mut ev = Vec::new();
        for center in [true, false] {
            let Value::Object(options) = json!({"center": center}) else {
                unreachable!()
            };
            let settings = LatentKind::Eigenforce.settings(n, &options, &layout)?;
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
            let model = LatentModel::fit(
                settings,
                &weights,
                &vec![vec![]; weights.len()],
                &mut rng,
                &mut |_, _| true,
            )?;
            let mut sq = 0.0;
            let mut count = 0;
            for (stroke, e) in test {
                let latent = model.encode(&e.weights, &[])?;
                let back = model.decode(&latent, &[])?.mean;
                let path = dmp.decode(&back, &e.start, &e.goal, steps, dt)?;
                for (a, b) in path.iter().zip(stroke) {
                    for (x, y) in a.iter().zip(b) {
                        sq += (x - y).powi(2);
                        count += 1;
                    }
                }
            }
            row.push(format!("{:.4}", (sq / count as f64).sqrt()));
            let spectra = model.spectra().expect("eigenforce spectra");
            ev.push(format!(
                "{:.4}",
                spectra[0].explained_variance_ratio[..n].iter().sum::<f64>()
            ));
        }
        row.extend(ev);
        println!("{}", row.join("\t"));
    }
    Ok(())
}
