//! The server's movement primitives, re-implemented on nalgebra so the worker can
//! decode weights itself when a trial carries no trajectory, and encode
//! demonstrations for its own checks. The formulas follow the server's
//! `core::primitives` exactly (same basis, same Euler rollout, same ridge).
//!
//! Weights are dof-major: `w[d * n_basis + k]` is basis `k` of dof `d`.

use nalgebra::DMatrix;

/// Relative ridge strength of the weight fits (the server's value).
const RIDGE_LAMBDA: f64 = 1e-8;
/// `|g − y0|` below this counts as zero amplitude when scaling is on.
const MIN_AMPLITUDE: f64 = 1e-12;

/// Ridge least squares `(XᵀX + λ tr(XᵀX)/p I)⁻¹ Xᵀ Y`.
fn ridge(x: &DMatrix<f64>, y: &DMatrix<f64>) -> DMatrix<f64> {
    let p = x.ncols();
    let mut gram = x.transpose() * x;
    let lambda = RIDGE_LAMBDA * gram.trace() / p as f64;
    for i in 0..p {
        gram[(i, i)] += lambda;
    }
    let rhs = x.transpose() * y;
    gram.cholesky()
        .expect("a ridge-regularized Gram matrix is positive definite")
        .solve(&rhs)
}

/// Flattens an `n_basis × dof` weight matrix dof-major.
fn flatten(w: &DMatrix<f64>) -> Vec<f64> {
    (0..w.ncols())
        .flat_map(|d| (0..w.nrows()).map(move |k| w[(k, d)]))
        .collect()
}

/// Rows of a trajectory as a `steps × dof` matrix.
fn to_matrix(trajectory: &[Vec<f64>]) -> DMatrix<f64> {
    DMatrix::from_fn(trajectory.len(), trajectory[0].len(), |j, d| {
        trajectory[j][d]
    })
}

/// ProMP-style normalized Gaussian basis over normalized time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Promp {
    /// Kernels per degree of freedom.
    pub n_basis: usize,
}

impl Promp {
    /// The `steps × n_basis` normalized basis at `t_j = j/(steps − 1)`.
    pub fn basis_matrix(&self, steps: usize) -> DMatrix<f64> {
        let n = self.n_basis;
        let h = -1.0 / (8.0 * (n * n) as f64 * 0.7_f64.ln());
        let mut phi = DMatrix::from_fn(steps, n, |j, k| {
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

    /// Dof-major weights fitted to a trajectory (≥ 2 rows).
    pub fn encode(&self, trajectory: &[Vec<f64>]) -> Vec<f64> {
        let phi = self.basis_matrix(trajectory.len());
        flatten(&ridge(&phi, &to_matrix(trajectory)))
    }

    /// The trajectory of dof-major `weights` at `steps` evenly spaced times.
    pub fn decode(&self, weights: &[f64], dof: usize, steps: usize) -> Vec<Vec<f64>> {
        let n = self.n_basis;
        let phi = self.basis_matrix(steps);
        (0..steps)
            .map(|j| {
                (0..dof)
                    .map(|d| (0..n).map(|k| phi[(j, k)] * weights[d * n + k]).sum())
                    .collect()
            })
            .collect()
    }
}

/// Discrete DMP with the server's conventions: τ = (steps − 1)·dt, phase
/// `z = exp(−α_z t/τ)`, forcing `z Σψ_i w_i / Σψ_i`, semi-implicit Euler rollout.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dmp {
    /// Kernels per dof.
    pub n_basis: usize,
    /// Spring gain α.
    pub alpha: f64,
    /// Damping gain β.
    pub beta: f64,
    /// Canonical decay α_z.
    pub alpha_z: f64,
    /// Scale the forcing term by `g − y0`.
    pub scale_amplitude: bool,
}

impl Dmp {
    /// Kernel centres and widths (half height between neighbours).
    fn kernels(&self) -> (Vec<f64>, Vec<f64>) {
        let n = self.n_basis;
        if n == 1 {
            return (vec![(-self.alpha_z / 2.0).exp()], vec![1.0]);
        }
        let centres: Vec<f64> = (0..n)
            .map(|i| (-self.alpha_z * i as f64 / (n - 1) as f64).exp())
            .collect();
        let widths = (0..n)
            .map(|i| {
                let gap = match i + 1 < n {
                    true => centres[i + 1] - centres[i],
                    false => centres[i] - centres[i - 1],
                };
                std::f64::consts::LN_2 / (gap / 2.0).powi(2)
            })
            .collect();
        (centres, widths)
    }

    /// Forcing features `z ψ_i / Σψ` at phase z.
    fn features(z: f64, centres: &[f64], widths: &[f64]) -> Vec<f64> {
        let psi: Vec<f64> = centres
            .iter()
            .zip(widths)
            .map(|(c, h)| (-h * (z - c).powi(2)).exp())
            .collect();
        let sum: f64 = psi.iter().sum();
        psi.iter().map(|p| z * p / sum).collect()
    }

    /// Phase of step `j` of `steps`.
    fn phase(&self, j: usize, steps: usize) -> f64 {
        (-self.alpha_z * j as f64 / (steps - 1) as f64).exp()
    }

    /// Amplitude factor of one dof.
    fn amplitude(&self, start: f64, goal: f64) -> f64 {
        match self.scale_amplitude {
            false => 1.0,
            true if (goal - start).abs() < MIN_AMPLITUDE => 0.0,
            true => goal - start,
        }
    }

    /// Dof-major forcing weights imitating a trajectory (≥ 3 rows, sampled every
    /// `dt`), with its first row as start and its last as goal.
    pub fn encode(&self, trajectory: &[Vec<f64>], dt: f64) -> Vec<f64> {
        let (centres, widths) = self.kernels();
        let steps = trajectory.len();
        let tau = (steps - 1) as f64 * dt;
        let y = to_matrix(trajectory);
        let (start, goal) = (y.row(0).into_owned(), y.row(steps - 1).into_owned());
        let yd = gradient(&y, dt);
        let ydd = gradient(&yd, dt);
        let target = DMatrix::from_fn(steps, y.ncols(), |j, d| {
            let amp = self.amplitude(start[d], goal[d]);
            if amp == 0.0 {
                return 0.0;
            }
            let force = tau * tau * ydd[(j, d)]
                - self.alpha * (self.beta * (goal[d] - y[(j, d)]) - tau * yd[(j, d)]);
            force / amp
        });
        let design = DMatrix::from_fn(steps, self.n_basis, |j, i| {
            Self::features(self.phase(j, steps), &centres, &widths)[i]
        });
        flatten(&ridge(&design, &target))
    }

    /// Rolls out `steps` rows from `start` (at rest) toward `goal`.
    pub fn decode(
        &self,
        weights: &[f64],
        start: &[f64],
        goal: &[f64],
        steps: usize,
    ) -> Vec<Vec<f64>> {
        let (centres, widths) = self.kernels();
        let n = self.n_basis;
        let dof = start.len();
        let ratio = 1.0 / (steps - 1) as f64;
        let mut y = start.to_vec();
        let mut v = vec![0.0; dof];
        let mut out = Vec::with_capacity(steps);
        out.push(y.clone());
        for j in 0..steps - 1 {
            let phi = Self::features(self.phase(j, steps), &centres, &widths);
            for d in 0..dof {
                let w = &weights[d * n..][..n];
                let f = self.amplitude(start[d], goal[d])
                    * phi.iter().zip(w).map(|(a, b)| a * b).sum::<f64>();
                v[d] += ratio * (self.alpha * (self.beta * (goal[d] - y[d]) - v[d]) + f);
                y[d] += ratio * v[d];
            }
            out.push(y.clone());
        }
        out
    }
}

/// Column-wise central differences (one-sided at the ends).
fn gradient(y: &DMatrix<f64>, dt: f64) -> DMatrix<f64> {
    let last = y.nrows() - 1;
    DMatrix::from_fn(y.nrows(), y.ncols(), |j, d| {
        let (lo, hi) = (j.saturating_sub(1), (j + 1).min(last));
        (y[(hi, d)] - y[(lo, d)]) / ((hi - lo) as f64 * dt)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::trajectory::min_jerk_line;

    #[test]
    fn dmp_without_forcing_converges_to_its_goal() {
        let dmp = Dmp {
            n_basis: 5,
            alpha: 25.0,
            beta: 6.25,
            alpha_z: 25.0 / 3.0,
            scale_amplitude: false,
        };
        let out = dmp.decode(&[0.0; 10], &[0.0, 2.0], &[1.0, -3.0], 400);
        // Critically damped with ωτ = 12.5: the residual is e^{−12.5}(1 + 12.5) ≈ 5e-5.
        assert!((out[399][0] - 1.0).abs() < 1e-3 && (out[399][1] + 3.0).abs() < 5e-3);
        // Monotone approach: no overshoot for a critically damped system at rest.
        assert!(out.windows(2).all(|w| w[1][0] >= w[0][0] - 1e-12));
    }

    #[test]
    fn dmp_imitation_reproduces_a_min_jerk_motion() {
        let dmp = Dmp {
            n_basis: 30,
            alpha: 25.0,
            beta: 6.25,
            alpha_z: 25.0 / 3.0,
            scale_amplitude: false,
        };
        let demo = min_jerk_line(&[0.0, 1.0], &[1.0, -1.0], 200);
        let w = dmp.encode(&demo, 0.01);
        let out = dmp.decode(&w, &demo[0], &demo[199], 200);
        let err = out
            .iter()
            .zip(&demo)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        // The server's own test measures 2.33e-3 of the amplitude for this fit.
        assert!(err < 6e-3, "{err}");
    }

    #[test]
    fn promp_round_trip() {
        let promp = Promp { n_basis: 15 };
        let demo = min_jerk_line(&[0.0, 1.0, -0.5], &[1.0, -1.0, 0.5], 100);
        let w = promp.encode(&demo);
        let back = promp.decode(&w, 3, 100);
        let err = back
            .iter()
            .zip(&demo)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        assert!(err < 3e-3, "{err}");
    }
}
