//! Fit time of the eigenforce library at N = 6000 demonstrations with T = 100
//! forcing samples per dof: 2 dofs (X is 6000 × 200) and 12 dofs (6000 × 1200),
//! 10 DMP kernels per dof, a joint centred library of 10 components. Times the
//! whole `LatentModel::fit` and the bare faer thin SVD of the same matrix, and
//! writes each matrix (raw little-endian f64, row-major) to env `EIGEN_DIR` so
//! that `bench/eigenforce_fit.sh` times `numpy.linalg.svd` on the same numbers.
//! Prints `{"dof": {"fit_s", "svd_s", "rows", "cols"}}` as JSON (best of 3).
//! Run: `bench/eigenforce_fit.sh`.

use std::collections::BTreeMap;
use std::io::Write;
use std::time::Instant;

use apprentice::core::latent::{LatentKind, LatentModel, WeightLayout};
use apprentice::core::primitives::Dmp;
use faer::Mat;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde_json::{json, Value};

const N: usize = 6000;
const SAMPLES: usize = 100;
const BASIS: usize = 10;
const REPEATS: usize = 3;

fn best_of(mut f: impl FnMut()) -> f64 {
    (0..REPEATS)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let dir = std::env::var("EIGEN_DIR").expect("EIGEN_DIR: where to write the matrices");
    let mut out = BTreeMap::new();
    for dof in [2usize, 12] {
        let mut rng = ChaCha8Rng::seed_from_u64(dof as u64);
        // Smooth-ish random weights: a random walk over the kernels per dof.
        let weights: Vec<Vec<f64>> = (0..N)
            .map(|_| {
                let mut w = Vec::with_capacity(dof * BASIS);
                for _ in 0..dof {
                    let mut x = 0.0;
                    for _ in 0..BASIS {
                        x += 10.0 * rng.sample::<f64, _>(StandardNormal);
                        w.push(x);
                    }
                }
                w
            })
            .collect();
        let dmp = Dmp::new(BASIS);
        let layout = WeightLayout::Dmp { dmp, dof };
        let Value::Object(options) = json!({"samples": SAMPLES}) else {
            unreachable!()
        };
        let settings = LatentKind::Eigenforce
            .settings(10, &options, &layout)
            .expect("valid settings");
        let contexts = vec![vec![]; N];
        let fit_s = best_of(|| {
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            LatentModel::fit(&settings, &weights, &contexts, &mut rng, &mut |_, _| true)
                .expect("the library fits");
        });
        // The centred forcing matrix the fit decomposes.
        let phi = dmp.forcing_basis(SAMPLES).expect("basis");
        let cols = dof * SAMPLES;
        let mut x = Mat::from_fn(N, cols, |i, c| {
            let (d, t) = (c / SAMPLES, c % SAMPLES);
            (0..BASIS)
                .map(|k| phi[(t, k)] * weights[i][d * BASIS + k])
                .sum::<f64>()
        });
        for c in 0..cols {
            let mean = (0..N).map(|i| x[(i, c)]).sum::<f64>() / N as f64;
            for i in 0..N {
                x[(i, c)] -= mean;
            }
        }
        let svd_s = best_of(|| {
            x.thin_svd().expect("svd");
        });
        let mut file = std::io::BufWriter::new(
            std::fs::File::create(format!("{dir}/x_{dof}.f64")).expect("writable EIGEN_DIR"),
        );
        for i in 0..N {
            for c in 0..cols {
                file.write_all(&x[(i, c)].to_le_bytes()).expect("write");
            }
        }
        out.insert(
            dof.to_string(),
            json!({"fit_s": fit_s, "svd_s": svd_s, "rows": N, "cols": cols}),
        );
    }
    println!("{}", serde_json::to_string(&out).expect("json"));
}
