//! Trajectory generation: minimum-jerk lines, minimum-jerk paths through
//! via-points, quintic segments and smooth correlated noise.

use nalgebra::{DMatrix, DVector};
use rand::Rng;
use rand_distr::StandardNormal;

/// The minimum-jerk blend `10s³ − 15s⁴ + 6s⁵` of normalized time `s ∈ [0, 1]`.
pub fn min_jerk_blend(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 + s * (-15.0 + 6.0 * s))
}

/// `steps` rows of the minimum-jerk straight line from `x0` to `x1`.
pub fn min_jerk_line(x0: &[f64], x1: &[f64], steps: usize) -> Vec<Vec<f64>> {
    (0..steps)
        .map(|j| {
            let b = min_jerk_blend(j as f64 / (steps - 1).max(1) as f64);
            x0.iter().zip(x1).map(|(a, c)| a + (c - a) * b).collect()
        })
        .collect()
}

/// One via-point: normalized time in (0, 1) and position.
#[derive(Debug, Clone, PartialEq)]
pub struct ViaPoint {
    /// Normalized time in [0, 1].
    pub time: f64,
    /// Position (one value per dimension).
    pub position: Vec<f64>,
}

/// Discrete minimum-jerk path of `steps` rows: minimizes the summed squared third
/// differences subject to rest at `start` (rows 0–2 equal) and at `end` (last three
/// rows equal) and to the via-points (at the nearest row). One KKT system, solved
/// once for all dimensions.
pub fn min_jerk_via(start: &[f64], end: &[f64], via: &[ViaPoint], steps: usize) -> Vec<Vec<f64>> {
    assert!(steps >= 7, "min_jerk_via needs at least 7 steps");
    let n = steps;
    let dims = start.len();
    // D3: (n − 3) × n third-difference operator; Q = D3ᵀ D3.
    let mut d3 = DMatrix::zeros(n - 3, n);
    for r in 0..n - 3 {
        for (k, c) in [-1.0, 3.0, -3.0, 1.0].iter().enumerate() {
            d3[(r, r + k)] = *c;
        }
    }
    let q = d3.transpose() * &d3;
    // Constraints: rows 0, 1, 2 = start; rows n−3, n−2, n−1 = end; via rows.
    let mut rows: Vec<(usize, Vec<f64>)> = Vec::new();
    for j in 0..3 {
        rows.push((j, start.to_vec()));
        rows.push((n - 1 - j, end.to_vec()));
    }
    for v in via {
        let j = (v.time * (n - 1) as f64).round() as usize;
        let j = j.clamp(3, n - 4);
        rows.retain(|(k, _)| *k != j);
        rows.push((j, v.position.clone()));
    }
    let m = rows.len();
    let mut kkt = DMatrix::zeros(n + m, n + m);
    kkt.view_mut((0, 0), (n, n)).copy_from(&(q * 2.0));
    for (c, (j, _)) in rows.iter().enumerate() {
        kkt[(n + c, *j)] = 1.0;
        kkt[(*j, n + c)] = 1.0;
    }
    let lu = kkt.lu();
    let columns: Vec<DVector<f64>> = (0..dims)
        .map(|d| {
            let mut rhs = DVector::zeros(n + m);
            for (c, (_, p)) in rows.iter().enumerate() {
                rhs[n + c] = p[d];
            }
            lu.solve(&rhs)
                .expect("the KKT system of distinct rows is regular")
        })
        .collect();
    (0..n)
        .map(|j| columns.iter().map(|c| c[j]).collect())
        .collect()
}

/// A quintic polynomial segment matching position, velocity and acceleration at
/// both ends over `duration` seconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Quintic {
    coeffs: [f64; 6],
    duration: f64,
}

impl Quintic {
    /// The segment from `(x0, v0, a0)` to `(x1, v1, a1)` over `duration > 0`.
    pub fn new(x0: f64, v0: f64, a0: f64, x1: f64, v1: f64, a1: f64, duration: f64) -> Self {
        let t = duration;
        let (t2, t3) = (t * t, t * t * t);
        let (t4, t5) = (t3 * t, t3 * t2);
        let c3 =
            (20.0 * (x1 - x0) - (8.0 * v1 + 12.0 * v0) * t - (3.0 * a0 - a1) * t2) / (2.0 * t3);
        let c4 = (30.0 * (x0 - x1) + (14.0 * v1 + 16.0 * v0) * t + (3.0 * a0 - 2.0 * a1) * t2)
            / (2.0 * t4);
        let c5 = (12.0 * (x1 - x0) - 6.0 * (v1 + v0) * t - (a0 - a1) * t2) / (2.0 * t5);
        Self {
            coeffs: [x0, v0, a0 / 2.0, c3, c4, c5],
            duration,
        }
    }

    /// Position at time `t` (clamped to the segment).
    pub fn position(&self, t: f64) -> f64 {
        let t = t.clamp(0.0, self.duration);
        self.coeffs.iter().rev().fold(0.0, |acc, c| acc * t + c)
    }

    /// Velocity at time `t` (clamped to the segment).
    pub fn velocity(&self, t: f64) -> f64 {
        let t = t.clamp(0.0, self.duration);
        let c = &self.coeffs;
        c[1] + t * (2.0 * c[2] + t * (3.0 * c[3] + t * (4.0 * c[4] + t * 5.0 * c[5])))
    }
}

/// Smooth correlated noise: white Gaussian noise convolved with a Gaussian kernel
/// of `width` steps, scaled to standard deviation `sigma`, and tapered by
/// `sin(πs)` so it vanishes at both ends. `steps` values.
pub fn smooth_noise<R: Rng>(rng: &mut R, steps: usize, width: f64, sigma: f64) -> Vec<f64> {
    let half = (3.0 * width).ceil() as isize;
    let white: Vec<f64> = (0..steps as isize + 2 * half)
        .map(|_| rng.sample(StandardNormal))
        .collect();
    let kernel: Vec<f64> = (-half..=half)
        .map(|k| (-(k as f64).powi(2) / (2.0 * width * width)).exp())
        .collect();
    let norm = kernel.iter().map(|k| k * k).sum::<f64>().sqrt();
    (0..steps)
        .map(|j| {
            let s = j as f64 / (steps - 1).max(1) as f64;
            let v: f64 = kernel.iter().zip(&white[j..]).map(|(k, w)| k * w).sum();
            sigma * v / norm * (std::f64::consts::PI * s).sin()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn min_jerk_line_rests_at_the_ends() {
        let path = min_jerk_line(&[0.0, 1.0], &[1.0, -1.0], 101);
        assert_eq!(path[0], vec![0.0, 1.0]);
        assert_eq!(path[100], vec![1.0, -1.0]);
        assert!((path[50][0] - 0.5).abs() < 1e-12);
        assert!((path[1][0] - path[0][0]).abs() < 1e-4);
    }

    #[test]
    fn via_path_passes_the_via_points_and_rests() {
        let via = [ViaPoint {
            time: 0.5,
            position: vec![2.0, -1.0],
        }];
        let path = min_jerk_via(&[0.0, 0.0], &[1.0, 1.0], &via, 31);
        assert!((path[15][0] - 2.0).abs() < 1e-9 && (path[15][1] + 1.0).abs() < 1e-9);
        for j in 0..3 {
            assert!(path[j].iter().all(|v| v.abs() < 1e-9));
            assert!(path[30 - j].iter().all(|v| (v - 1.0).abs() < 1e-9));
        }
        // Without via-points the discrete optimum is close to the continuous
        // minimum-jerk line.
        let free = min_jerk_via(&[0.0], &[1.0], &[], 61);
        let line = min_jerk_line(&[0.0], &[1.0], 61);
        let err = free
            .iter()
            .zip(&line)
            .map(|(a, b)| (a[0] - b[0]).abs())
            .fold(0.0, f64::max);
        assert!(err < 0.05, "{err}");
    }

    #[test]
    fn quintic_matches_its_boundary_conditions() {
        let seg = Quintic::new(0.3, -0.2, 0.5, 1.1, 0.7, -0.4, 0.8);
        assert!((seg.position(0.0) - 0.3).abs() < 1e-12);
        assert!((seg.velocity(0.0) + 0.2).abs() < 1e-12);
        assert!((seg.position(0.8) - 1.1).abs() < 1e-12);
        assert!((seg.velocity(0.8) - 0.7).abs() < 1e-12);
        let h = 1e-5;
        let acc_end = (seg.velocity(0.8) - seg.velocity(0.8 - h)) / h;
        assert!((acc_end + 0.4).abs() < 1e-3, "{acc_end}");
    }

    #[test]
    fn smooth_noise_is_smooth_tapered_and_seeded() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let noise = smooth_noise(&mut rng, 200, 10.0, 0.01);
        assert_eq!(noise[0], 0.0);
        assert!(noise[199].abs() < 1e-15);
        let rms = (noise.iter().map(|x| x * x).sum::<f64>() / 200.0).sqrt();
        assert!(rms > 0.002 && rms < 0.02, "{rms}");
        // Neighbouring samples are strongly correlated.
        let jump = noise
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(jump < 0.003, "{jump}");
        let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        assert_eq!(noise, smooth_noise(&mut again, 200, 10.0, 0.01));
    }
}
