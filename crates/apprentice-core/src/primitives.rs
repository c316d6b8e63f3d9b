//! Movement primitives: a ProMP-style normalized Gaussian basis and a discrete
//! dynamic movement primitive (DMP).
//!
//! Trajectories are `steps` rows of `dof` values each (row-major). Weights are
//! flat and dof-major: `w[d * n_basis + k]` is basis `k` of degree of freedom `d`.

use faer::Mat;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::budget::{Cost, StepKind};
use crate::linalg::{ridge_least_squares, LinalgError};

/// Relative ridge strength used to fit primitive weights.
const RIDGE_LAMBDA: f64 = 1e-8;
/// `|g − y0|` below this counts as zero amplitude when scaling is on.
const MIN_AMPLITUDE: f64 = 1e-12;

/// The estimated cost of decoding one trajectory of `steps` × `dof` from
/// `basis` functions per degree of freedom (ProMP product or DMP integration),
/// and of the response that carries it, checked when a task is created.
pub fn decode_cost(steps: usize, dof: usize, basis: usize) -> Cost {
    let (t, d, k) = (steps as f64, dof as f64, basis as f64);
    Cost {
        subject: format!("a decoded trajectory of {steps} steps × {dof} degrees of freedom from {basis} basis functions each"),
        field: "trajectory.steps",
        working_numbers: t * (d + k) + d * k,
        stored_numbers: t * d,
        flops: 4.0 * t * k * d + 10.0 * t * k,
        step: StepKind::Request,
        way_out: "use fewer steps (a larger dt), fewer degrees of freedom or fewer basis functions",
    }
}

/// Errors of the movement primitives.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PrimitiveError {
    /// A count (rows, steps, dof, n_basis) is below its minimum.
    #[error("{what} is {found}, need at least {min}")]
    TooFew {
        /// What was counted.
        what: &'static str,
        /// Count found.
        found: usize,
        /// Minimum allowed.
        min: usize,
    },
    /// A trajectory row has a different number of values than row 0.
    #[error("trajectory row {row} has {found} values, expected {expected}")]
    RaggedRow {
        /// Row index.
        row: usize,
        /// Values found.
        found: usize,
        /// Values expected.
        expected: usize,
    },
    /// A vector argument has the wrong length.
    #[error("{what} has {found} values, expected {expected}")]
    WrongLength {
        /// Which argument.
        what: &'static str,
        /// Length found.
        found: usize,
        /// Length expected.
        expected: usize,
    },
    /// An input value is NaN or infinite; names where, e.g. "trajectory row 3, value 1".
    #[error("{0} is not finite")]
    NonFinite(String),
    /// A scalar parameter is not finite and positive.
    #[error("{name} must be finite and > 0, got {value}")]
    InvalidParameter {
        /// Parameter name.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// The DMP phase centres are too close for f64 (α_z far too large).
    #[error("alpha_z = {alpha_z} is too large for {n_basis} basis functions")]
    DegenerateKernels {
        /// Canonical decay.
        alpha_z: f64,
        /// Number of kernels.
        n_basis: usize,
    },
    /// The weight fit failed.
    #[error("weight fit failed: {0}")]
    Linalg(#[from] LinalgError),
}

/// Errors unless `found >= min`.
fn at_least(what: &'static str, found: usize, min: usize) -> Result<(), PrimitiveError> {
    match found >= min {
        true => Ok(()),
        false => Err(PrimitiveError::TooFew { what, found, min }),
    }
}

/// Checks a trajectory: ≥ `min_rows` rows of one length ≥ 1, all finite.
/// Returns `(steps, dof)`.
fn check_trajectory(
    trajectory: &[Vec<f64>],
    min_rows: usize,
) -> Result<(usize, usize), PrimitiveError> {
    at_least("trajectory rows", trajectory.len(), min_rows)?;
    let dof = trajectory[0].len();
    at_least("dof", dof, 1)?;
    for (row, values) in trajectory.iter().enumerate() {
        if values.len() != dof {
            return Err(PrimitiveError::RaggedRow {
                row,
                found: values.len(),
                expected: dof,
            });
        }
        if let Some(col) = values.iter().position(|v| !v.is_finite()) {
            let at = format!("trajectory row {row}, value {col}");
            return Err(PrimitiveError::NonFinite(at));
        }
    }
    Ok((trajectory.len(), dof))
}

/// Checks that `values` has `expected` finite entries.
fn check_vector(what: &'static str, values: &[f64], expected: usize) -> Result<(), PrimitiveError> {
    if values.len() != expected {
        let found = values.len();
        return Err(PrimitiveError::WrongLength {
            what,
            found,
            expected,
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(PrimitiveError::NonFinite(format!("{what}[{i}]"))),
        None => Ok(()),
    }
}

/// Checks that a scalar parameter is finite and positive.
fn check_positive(name: &'static str, value: f64) -> Result<(), PrimitiveError> {
    match value.is_finite() && value > 0.0 {
        true => Ok(()),
        false => Err(PrimitiveError::InvalidParameter { name, value }),
    }
}

/// Dot product of two equally long slices.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Flattens a `n_basis × dof` weight matrix dof-major.
fn flatten_dof_major(w: &Mat<f64>) -> Vec<f64> {
    (0..w.ncols())
        .flat_map(|d| (0..w.nrows()).map(move |k| w[(k, d)]))
        .collect()
}

/// ProMP-style primitive: normalized Gaussian kernels over time normalized to [0, 1].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Promp {
    /// Basis functions per degree of freedom (N_f).
    pub n_basis: usize,
}

impl Promp {
    /// The `steps × n_basis` normalized basis Φ at `t_j = j / (steps − 1)`
    /// (a single step sits at t = 0).
    pub fn basis_matrix(&self, steps: usize) -> Mat<f64> {
        let n = self.n_basis;
        let h = -1.0 / (8.0 * (n * n) as f64 * 0.7_f64.ln());
        let mut phi = Mat::from_fn(steps, n, |j, k| {
            let t = j as f64 / (steps.max(2) - 1) as f64;
            let c = if n == 1 {
                0.5
            } else {
                k as f64 / (n - 1) as f64
            };
            (-(t - c).powi(2) / (2.0 * h)).exp()
        });
        for j in 0..steps {
            let sum: f64 = (0..n).map(|k| phi[(j, k)]).sum();
            for k in 0..n {
                phi[(j, k)] /= sum;
            }
        }
        phi
    }

    /// Fits dof-major weights (`dof × n_basis`) to a trajectory of ≥ 2 rows by
    /// ridge least squares (λ = 1e-8 relative).
    pub fn encode(&self, trajectory: &[Vec<f64>]) -> Result<Vec<f64>, PrimitiveError> {
        at_least("n_basis", self.n_basis, 1)?;
        let (steps, dof) = check_trajectory(trajectory, 2)?;
        let y = Mat::from_fn(steps, dof, |j, d| trajectory[j][d]);
        let w = ridge_least_squares(self.basis_matrix(steps).as_ref(), y.as_ref(), RIDGE_LAMBDA)?;
        Ok(flatten_dof_major(&w))
    }

    /// Evaluates dof-major weights at `steps ≥ 2` evenly spaced normalized times.
    pub fn decode(
        &self,
        weights: &[f64],
        dof: usize,
        steps: usize,
    ) -> Result<Vec<Vec<f64>>, PrimitiveError> {
        let n = self.n_basis;
        at_least("n_basis", n, 1)?;
        at_least("dof", dof, 1)?;
        at_least("steps", steps, 2)?;
        check_vector("weights", weights, dof * n)?;
        let phi = self.basis_matrix(steps);
        Ok((0..steps)
            .map(|j| {
                let row: Vec<f64> = (0..n).map(|k| phi[(j, k)]).collect();
                (0..dof)
                    .map(|d| dot(&row, &weights[d * n..][..n]))
                    .collect()
            })
            .collect())
    }
}

/// Weights, start and goal of a demonstration encoded as a DMP.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DmpEncoding {
    /// Dof-major forcing weights (`dof × n_basis`).
    pub weights: Vec<f64>,
    /// Start position y0 (first row of the demonstration).
    pub start: Vec<f64>,
    /// Goal position g (last row of the demonstration).
    pub goal: Vec<f64>,
}

/// Discrete DMP, one transformation system per dof sharing one canonical phase.
///
/// `τ v̇ = α(β(g − y) − v) + f(z)`, `τ ẏ = v`, `z = exp(−α_z t / τ)` with
/// τ = (steps − 1)·dt and `f(z) = z Σψ_i w_i / Σψ_i`. With `scale_amplitude`
/// on, f is multiplied by `(g − y0)`; a dof whose start equals its goal
/// (|g − y0| < 1e-12) then has no forcing term and stays put.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Dmp {
    /// Kernels per degree of freedom.
    pub n_basis: usize,
    /// Spring gain α.
    pub alpha: f64,
    /// Damping gain β.
    pub beta: f64,
    /// Canonical decay α_z.
    pub alpha_z: f64,
    /// Scale the forcing term by `(g − y0)`.
    pub scale_amplitude: bool,
}

impl Dmp {
    /// Default spring gain α.
    pub const DEFAULT_ALPHA: f64 = 25.0;

    /// Default damping gain for a spring gain α: β = α/4 (critical damping).
    pub fn default_beta(alpha: f64) -> f64 {
        alpha / 4.0
    }

    /// Default canonical decay for a spring gain α: α_z = α/3.
    pub fn default_alpha_z(alpha: f64) -> f64 {
        alpha / 3.0
    }

    /// A DMP with α = 25, β = α/4, α_z = α/3 and no amplitude scaling.
    pub fn new(n_basis: usize) -> Self {
        let alpha = Self::DEFAULT_ALPHA;
        Self {
            n_basis,
            alpha,
            beta: Self::default_beta(alpha),
            alpha_z: Self::default_alpha_z(alpha),
            scale_amplitude: false,
        }
    }

    /// Validates the gains and returns the kernel centres and widths.
    fn kernels(&self) -> Result<(Vec<f64>, Vec<f64>), PrimitiveError> {
        let n = self.n_basis;
        at_least("n_basis", n, 1)?;
        check_positive("alpha", self.alpha)?;
        check_positive("beta", self.beta)?;
        check_positive("alpha_z", self.alpha_z)?;
        if n == 1 {
            // A lone normalized kernel is identically 1; its width is irrelevant.
            return Ok((vec![(-self.alpha_z / 2.0).exp()], vec![1.0]));
        }
        let centres: Vec<f64> = (0..n)
            .map(|i| (-self.alpha_z * i as f64 / (n - 1) as f64).exp())
            .collect();
        let widths: Vec<f64> = (0..n)
            .map(|i| {
                let gap = if i + 1 < n {
                    centres[i + 1] - centres[i]
                } else {
                    centres[i] - centres[i - 1]
                };
                // exp(−h (gap/2)²) = 0.5
                std::f64::consts::LN_2 / (gap / 2.0).powi(2)
            })
            .collect();
        if widths.iter().any(|h| !h.is_finite()) {
            return Err(PrimitiveError::DegenerateKernels {
                alpha_z: self.alpha_z,
                n_basis: n,
            });
        }
        Ok((centres, widths))
    }

    /// Phase z of step `j` out of `steps` (τ = (steps − 1)·dt, t = j·dt).
    fn phase(&self, j: usize, steps: usize) -> f64 {
        (-self.alpha_z * j as f64 / (steps - 1) as f64).exp()
    }

    /// Forcing features `z ψ_i(z) / Σψ` at phase z.
    fn features(z: f64, centres: &[f64], widths: &[f64]) -> Vec<f64> {
        let psi: Vec<f64> = centres
            .iter()
            .zip(widths)
            .map(|(c, h)| (-h * (z - c).powi(2)).exp())
            .collect();
        let sum: f64 = psi.iter().sum();
        psi.iter().map(|p| z * p / sum).collect()
    }

    /// Amplitude factor of one dof: `g − y0` when scaling (0 below 1e-12), else 1.
    fn amplitude(&self, start: f64, goal: f64) -> f64 {
        match self.scale_amplitude {
            false => 1.0,
            true if (goal - start).abs() < MIN_AMPLITUDE => 0.0,
            true => goal - start,
        }
    }

    /// Imitates a demonstration of ≥ 3 rows sampled every `dt` seconds.
    ///
    /// Derivatives by central differences (one-sided at the ends), target force
    /// `F = τ² ÿ − α(β(g − y) − τ ẏ)` (divided by `g − y0` when scaling), then
    /// ridge regression (λ = 1e-8 relative) on the forcing features.
    pub fn encode(&self, trajectory: &[Vec<f64>], dt: f64) -> Result<DmpEncoding, PrimitiveError> {
        let (centres, widths) = self.kernels()?;
        check_positive("dt", dt)?;
        let (steps, dof) = check_trajectory(trajectory, 3)?;
        let tau = (steps - 1) as f64 * dt;
        let start = trajectory[0].clone();
        let goal = trajectory[steps - 1].clone();
        let y = Mat::from_fn(steps, dof, |j, d| trajectory[j][d]);
        let yd = gradient(&y, dt);
        let ydd = gradient(&yd, dt);
        let target = Mat::from_fn(steps, dof, |j, d| {
            let amp = self.amplitude(start[d], goal[d]);
            if amp == 0.0 {
                return 0.0;
            }
            let force = tau * tau * ydd[(j, d)]
                - self.alpha * (self.beta * (goal[d] - y[(j, d)]) - tau * yd[(j, d)]);
            force / amp
        });
        let rows: Vec<Vec<f64>> = (0..steps)
            .map(|j| Self::features(self.phase(j, steps), &centres, &widths))
            .collect();
        let design = Mat::from_fn(steps, self.n_basis, |j, i| rows[j][i]);
        let w = ridge_least_squares(design.as_ref(), target.as_ref(), RIDGE_LAMBDA)?;
        Ok(DmpEncoding {
            weights: flatten_dof_major(&w),
            start,
            goal,
        })
    }

    /// Rolls out `steps ≥ 2` rows (row 0 = start, v = 0) by semi-implicit Euler at `dt`.
    pub fn decode(
        &self,
        weights: &[f64],
        start: &[f64],
        goal: &[f64],
        steps: usize,
        dt: f64,
    ) -> Result<Vec<Vec<f64>>, PrimitiveError> {
        let (centres, widths) = self.kernels()?;
        check_positive("dt", dt)?;
        at_least("steps", steps, 2)?;
        let dof = start.len();
        at_least("dof", dof, 1)?;
        check_vector("start", start, dof)?;
        check_vector("goal", goal, dof)?;
        let n = self.n_basis;
        check_vector("weights", weights, dof * n)?;
        // dt / τ with τ = (steps − 1)·dt.
        let ratio = 1.0 / (steps - 1) as f64;
        let mut y = start.to_vec();
        let mut v = vec![0.0; dof];
        let mut out = Vec::with_capacity(steps);
        out.push(y.clone());
        for j in 0..steps - 1 {
            let phi = Self::features(self.phase(j, steps), &centres, &widths);
            for d in 0..dof {
                let f = self.amplitude(start[d], goal[d]) * dot(&phi, &weights[d * n..][..n]);
                v[d] += ratio * (self.alpha * (self.beta * (goal[d] - y[d]) - v[d]) + f);
                y[d] += ratio * v[d];
            }
            out.push(y.clone());
        }
        Ok(out)
    }
}

/// Column-wise derivative by central differences, one-sided at the ends (≥ 2 rows).
fn gradient(y: &Mat<f64>, dt: f64) -> Mat<f64> {
    let last = y.nrows() - 1;
    Mat::from_fn(y.nrows(), y.ncols(), |j, d| {
        let (lo, hi) = (j.saturating_sub(1), (j + 1).min(last));
        (y[(hi, d)] - y[(lo, d)]) / ((hi - lo) as f64 * dt)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Minimum-jerk trajectory from `x0` to `x1` over `steps` rows.
    fn min_jerk(x0: &[f64], x1: &[f64], steps: usize) -> Vec<Vec<f64>> {
        (0..steps)
            .map(|j| {
                let s = j as f64 / (steps - 1) as f64;
                let b = 10.0 * s.powi(3) - 15.0 * s.powi(4) + 6.0 * s.powi(5);
                x0.iter().zip(x1).map(|(a, c)| a + (c - a) * b).collect()
            })
            .collect()
    }

    /// Largest error of each dof divided by that dof's amplitude |x1 − x0|.
    fn max_rel_err(a: &[Vec<f64>], b: &[Vec<f64>]) -> f64 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .flat_map(|(r, s)| {
                r.iter()
                    .zip(s)
                    .enumerate()
                    .map(|(d, (x, y))| (x - y).abs() / (X1[d] - X0[d]).abs())
            })
            .fold(0.0, f64::max)
    }

    /// Decodes an encoding, panicking on error.
    fn roll(dmp: &Dmp, enc: &DmpEncoding, steps: usize, dt: f64) -> Vec<Vec<f64>> {
        let out = dmp.decode(&enc.weights, &enc.start, &enc.goal, steps, dt);
        out.unwrap()
    }

    const X0: [f64; 3] = [0.0, 1.0, -0.5];
    const X1: [f64; 3] = [1.0, -1.0, 0.5];

    #[test]
    fn promp_basis_is_normalized() {
        let phi = Promp { n_basis: 7 }.basis_matrix(50);
        for j in 0..50 {
            let s: f64 = (0..7).map(|k| phi[(j, k)]).sum();
            assert!((s - 1.0).abs() < 1e-14);
        }
        // Two kernels at t = 0: the far one is exp(−1/(2h)) = 0.7^16.
        let two = Promp { n_basis: 2 }.basis_matrix(3);
        assert!((two[(0, 0)] - 1.0 / (1.0 + 0.7_f64.powi(16))).abs() < 1e-14);
        assert!((two[(1, 0)] - 0.5).abs() < 1e-14);
        let single = Promp { n_basis: 1 }.basis_matrix(3);
        assert!((0..3).all(|j| single[(j, 0)] == 1.0));
    }

    #[test]
    fn promp_round_trip_min_jerk() {
        let promp = Promp { n_basis: 15 };
        let demo = min_jerk(&X0, &X1, 100);
        let w = promp.encode(&demo).unwrap();
        assert_eq!(w.len(), 3 * 15);
        let back = promp.decode(&w, 3, 100).unwrap();
        // Measured 1.265e-3 of the amplitude (the basis's own approximation
        // error; λ = 0 gives the same) → bound 1.5e-3.
        let err = max_rel_err(&back, &demo);
        assert!(err < 1.5e-3, "{err}");
        // Decoding at another resolution stays on the same curve (measured 1.291e-3).
        let fine = promp.decode(&w, 3, 257).unwrap();
        let fine_err = max_rel_err(&fine, &min_jerk(&X0, &X1, 257));
        assert!(fine_err < 1.5e-3, "{fine_err}");
    }

    #[test]
    fn dmp_kernels_follow_the_phase() {
        let dmp = Dmp::new(5);
        let (c, h) = dmp.kernels().unwrap();
        assert_eq!(c[0], 1.0);
        assert!((c[4] - (-dmp.alpha_z).exp()).abs() < 1e-15);
        assert!((c[2] - dmp.phase(50, 101)).abs() < 1e-15);
        for i in 0..4 {
            let mid = (c[i] + c[i + 1]) / 2.0;
            assert!(((-h[i] * (mid - c[i]).powi(2)).exp() - 0.5).abs() < 1e-12);
        }
        // The last kernel reuses the previous gap, so it matches its neighbour.
        assert_eq!(h[4], h[3]);
    }

    #[test]
    fn dmp_zero_weights_reach_goal() {
        let dmp = Dmp::new(10);
        let (start, goal) = ([0.0, 2.0], [1.0, -3.0]);
        let out = dmp.decode(&[0.0; 20], &start, &goal, 200, 0.01).unwrap();
        assert_eq!(out.len(), 200);
        assert_eq!(out[0], start.to_vec());
        // Critically damped, ω τ = 12.5: measured residual 1.12e-4 of the distance
        // (5.6e-4 absolute for the 5-unit move) → bound 1e-3.
        for d in 0..2 {
            assert!((out[199][d] - goal[d]).abs() < 1e-3);
        }
    }

    #[test]
    fn dmp_imitates_min_jerk() {
        for scale in [false, true] {
            let dmp = Dmp {
                scale_amplitude: scale,
                ..Dmp::new(30)
            };
            let demo = min_jerk(&X0, &X1, 200);
            let enc = dmp.encode(&demo, 0.01).unwrap();
            assert_eq!(enc.start, X0.to_vec());
            assert_eq!(enc.goal, X1.to_vec());
            let out = roll(&dmp, &enc, 200, 0.01);
            // Measured 2.33e-3 of the amplitude (both switch settings) → bound 3e-3.
            let err = max_rel_err(&out, &demo);
            assert!(err < 3e-3, "scale={scale}: {err}");
        }
    }

    #[test]
    fn dmp_scaled_dof_with_equal_start_and_goal_stays_put() {
        let dmp = Dmp {
            scale_amplitude: true,
            ..Dmp::new(10)
        };
        // dof 1 moves away and back; its start equals its goal.
        let demo: Vec<Vec<f64>> = (0..100)
            .map(|j| {
                let s = j as f64 / 99.0;
                vec![s, 0.3 + (std::f64::consts::PI * s).sin()]
            })
            .collect();
        let enc = dmp.encode(&demo, 0.02).unwrap();
        assert!(enc.weights[10..].iter().all(|w| *w == 0.0));
        let out = roll(&dmp, &enc, 100, 0.02);
        // The goal is 0.3 + sin(π) ≈ 0.3 + 1e-16: no forcing, no motion.
        assert!(out.iter().all(|r| (r[1] - 0.3).abs() < 1e-12));
        // Without scaling the same dof keeps its bump.
        let plain = Dmp::new(10);
        let enc = plain.encode(&demo, 0.02).unwrap();
        let out = roll(&plain, &enc, 100, 0.02);
        assert!(out.iter().map(|r| r[1]).fold(0.0, f64::max) > 1.0);
    }

    #[test]
    fn caller_data_is_not_mutated() {
        let demo = min_jerk(&X0, &X1, 50);
        let demo_before = demo.clone();
        let promp = Promp { n_basis: 8 };
        let w = promp.encode(&demo).unwrap();
        let w_before = w.clone();
        promp.decode(&w, 3, 50).unwrap();
        assert_eq!((&demo, &w), (&demo_before, &w_before));
        let dmp = Dmp::new(8);
        let enc = dmp.encode(&demo, 0.01).unwrap();
        let enc_before = enc.clone();
        roll(&dmp, &enc, 50, 0.01);
        assert_eq!((&demo, &enc), (&demo_before, &enc_before));
    }

    #[test]
    fn bad_input_is_rejected() {
        let promp = Promp { n_basis: 4 };
        let dmp = Dmp::new(4);
        let ragged = vec![vec![0.0, 1.0], vec![0.0], vec![1.0, 1.0]];
        assert_eq!(
            promp.encode(&ragged).unwrap_err().to_string(),
            "trajectory row 1 has 1 values, expected 2"
        );
        assert!(dmp.encode(&ragged, 0.1).is_err());
        let nan = vec![vec![0.0], vec![f64::NAN], vec![1.0]];
        assert!(matches!(
            promp.encode(&nan),
            Err(PrimitiveError::NonFinite(at)) if at == "trajectory row 1, value 0"
        ));
        assert!(dmp.encode(&nan, 0.1).is_err());
        assert!(promp.encode(&[vec![0.0]]).is_err());
        assert!(dmp.encode(&[vec![0.0], vec![1.0]], 0.1).is_err());
        assert!(promp.decode(&[0.0; 7], 2, 10).is_err());
        assert!(promp.decode(&[0.0; 8], 2, 1).is_err());
        assert!(Promp { n_basis: 0 }.encode(&ragged[2..]).is_err());
        assert!(dmp
            .decode(&[0.0; 7], &[0.0, 0.0], &[1.0, 1.0], 10, 0.1)
            .is_err());
        assert!(dmp.decode(&[0.0; 8], &[0.0, 0.0], &[1.0], 10, 0.1).is_err());
        assert!(dmp
            .decode(&[0.0; 8], &[0.0, 0.0], &[1.0, f64::INFINITY], 10, 0.1)
            .is_err());
        let good = min_jerk(&X0, &X1, 20);
        for dt in [0.0, -0.1, f64::NAN] {
            assert!(dmp.encode(&good, dt).is_err());
            assert!(dmp.decode(&[0.0; 12], &X0, &X1, 20, dt).is_err());
        }
        let bad_gain = Dmp {
            alpha_z: -1.0,
            ..dmp
        };
        assert!(bad_gain.encode(&good, 0.1).is_err());
        let degenerate = Dmp {
            alpha_z: 800.0,
            ..Dmp::new(4)
        };
        assert!(matches!(
            degenerate.encode(&good, 0.1),
            Err(PrimitiveError::DegenerateKernels { .. })
        ));
    }
}
