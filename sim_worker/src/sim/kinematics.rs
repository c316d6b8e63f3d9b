//! Serial-chain kinematics in standard Denavit–Hartenberg form: forward
//! kinematics, the geometric Jacobian and damped-least-squares inverse kinematics.

use nalgebra::{DMatrix, DVector, Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// One revolute joint with its standard DH parameters:
/// `T = Rz(θ + offset) · Tz(d) · Tx(a) · Rx(α)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DhLink {
    /// Link length a (m).
    pub a: f64,
    /// Link twist α (rad).
    pub alpha: f64,
    /// Link offset d (m).
    pub d: f64,
    /// Constant added to the joint angle (rad).
    pub offset: f64,
    /// Lower joint limit (rad).
    pub lower: f64,
    /// Upper joint limit (rad).
    pub upper: f64,
}

impl DhLink {
    /// A joint without offset and with the given limits.
    pub const fn new(a: f64, alpha: f64, d: f64, lower: f64, upper: f64) -> Self {
        Self {
            a,
            alpha,
            d,
            offset: 0.0,
            lower,
            upper,
        }
    }

    /// The homogeneous transform of this link at joint angle `q`.
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        let theta = q + self.offset;
        let (st, ct) = theta.sin_cos();
        // Rz(θ)·Rx(α) as a product of half-angle quaternions.
        let (sz, cz) = (theta / 2.0).sin_cos();
        let (sx, cx) = (self.alpha / 2.0).sin_cos();
        let rotation =
            UnitQuaternion::new_unchecked(Quaternion::new(cz * cx, cz * sx, sz * sx, sz * cx));
        let translation = Translation3::new(self.a * ct, self.a * st, self.d);
        Isometry3::from_parts(translation, rotation)
    }
}

/// A serial chain of revolute DH joints on a base pose, with a fixed tool transform.
#[derive(Debug, Clone, PartialEq)]
pub struct Chain {
    /// Pose of the robot base in the world.
    pub base: Isometry3<f64>,
    /// The joints, base to tip.
    pub links: Vec<DhLink>,
    /// Tool frame relative to the last joint frame.
    pub tool: Isometry3<f64>,
}

/// Options of the damped-least-squares solver.
#[derive(Debug, Clone, PartialEq)]
pub struct DlsOptions {
    /// Damping λ of `Jᵀ(JJᵀ + λ²I)⁻¹`.
    pub lambda: f64,
    /// Iteration cap.
    pub max_iters: usize,
    /// Stop when the task error norm falls below this.
    pub tolerance: f64,
    /// Largest joint change per iteration (rad), per joint.
    pub max_step: f64,
    /// Preferred posture and gain of the null-space pull, if any.
    pub posture: Option<(Vec<f64>, f64)>,
}

impl DlsOptions {
    /// Plain DLS with damping `lambda` and at most `max_iters` iterations.
    pub fn new(lambda: f64, max_iters: usize) -> Self {
        Self {
            lambda,
            max_iters,
            tolerance: 1e-6,
            max_step: 0.2,
            posture: None,
        }
    }
}

/// Result of an IK solve.
#[derive(Debug, Clone, PartialEq)]
pub struct IkSolution {
    /// Joint angles reached (within limits).
    pub q: Vec<f64>,
    /// Final task-space error norm.
    pub error: f64,
    /// Whether the error fell below the tolerance.
    pub converged: bool,
}

/// A 6-D pose error `[Δp; Δω]` (world frame) from `current` to `target`.
pub fn pose_error(current: &Isometry3<f64>, target: &Isometry3<f64>) -> [f64; 6] {
    let dp = target.translation.vector - current.translation.vector;
    let dr = (target.rotation * current.rotation.inverse()).scaled_axis();
    [dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]
}

impl Chain {
    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.links.len()
    }

    /// World poses of frames 0..=n (frame 0 is the base; frame i follows joint i).
    pub fn frames(&self, q: &[f64]) -> Vec<Isometry3<f64>> {
        let mut frames = Vec::with_capacity(self.links.len() + 1);
        let mut t = self.base;
        frames.push(t);
        for (link, &qi) in self.links.iter().zip(q) {
            t *= link.transform(qi);
            frames.push(t);
        }
        frames
    }

    /// World pose of the tool at joint angles `q`.
    pub fn fk(&self, q: &[f64]) -> Isometry3<f64> {
        let frames = self.frames(q);
        frames[frames.len() - 1] * self.tool
    }

    /// The 6 × n geometric Jacobian of the tool point (rows: linear, angular; world frame).
    pub fn jacobian(&self, q: &[f64]) -> DMatrix<f64> {
        let frames = self.frames(q);
        let tip = (frames[frames.len() - 1] * self.tool).translation.vector;
        let mut jac = DMatrix::zeros(6, self.dof());
        for i in 0..self.dof() {
            let z = frames[i].rotation * Vector3::z();
            let p = frames[i].translation.vector;
            let v = z.cross(&(tip - p));
            for r in 0..3 {
                jac[(r, i)] = v[r];
                jac[(r + 3, i)] = z[r];
            }
        }
        jac
    }

    /// Clamps joint angles to the limits in place.
    pub fn clamp(&self, q: &mut [f64]) {
        for (qi, link) in q.iter_mut().zip(&self.links) {
            *qi = qi.clamp(link.lower, link.upper);
        }
    }

    /// Whether every joint is within its limits.
    pub fn within_limits(&self, q: &[f64]) -> bool {
        q.iter()
            .zip(&self.links)
            .all(|(qi, l)| *qi >= l.lower && *qi <= l.upper)
    }

    /// DLS IK to a full pose target (6-D error), warm-started at `q0`.
    pub fn ik_pose(&self, target: &Isometry3<f64>, q0: &[f64], opts: &DlsOptions) -> IkSolution {
        self.solve(q0, opts, |chain, q| {
            let e = pose_error(&chain.fk(q), target);
            (DVector::from_row_slice(&e), chain.jacobian(q))
        })
    }

    /// DLS IK to a tool position (3-D error), warm-started at `q0`.
    pub fn ik_position(&self, target: &Vector3<f64>, q0: &[f64], opts: &DlsOptions) -> IkSolution {
        self.solve(q0, opts, |chain, q| {
            let e = target - chain.fk(q).translation.vector;
            let jac = chain.jacobian(q).rows(0, 3).into_owned();
            (DVector::from_column_slice(e.as_slice()), jac)
        })
    }

    /// The DLS iteration over a task given as `(error, Jacobian)` of the joints.
    fn solve<F>(&self, q0: &[f64], opts: &DlsOptions, task: F) -> IkSolution
    where
        F: Fn(&Chain, &[f64]) -> (DVector<f64>, DMatrix<f64>),
    {
        let n = self.dof();
        let mut q = q0.to_vec();
        self.clamp(&mut q);
        let (mut e, mut jac) = task(self, &q);
        for _ in 0..opts.max_iters {
            if e.norm() < opts.tolerance {
                break;
            }
            let pinv = dls_pinv(&jac, opts.lambda);
            let mut dq = &pinv * &e;
            if let Some((pref, gain)) = &opts.posture {
                let null = DMatrix::identity(n, n) - &pinv * &jac;
                let pull =
                    DVector::from_iterator(n, pref.iter().zip(&q).map(|(p, x)| gain * (p - x)));
                dq += null * pull;
            }
            for (qi, d) in q.iter_mut().zip(dq.iter()) {
                *qi += d.clamp(-opts.max_step, opts.max_step);
            }
            self.clamp(&mut q);
            (e, jac) = task(self, &q);
        }
        let error = e.norm();
        IkSolution {
            q,
            error,
            converged: error < opts.tolerance,
        }
    }
}

/// Damped pseudo-inverse `Jᵀ(JJᵀ + λ²I)⁻¹` (n × m for an m × n Jacobian).
pub fn dls_pinv(jac: &DMatrix<f64>, lambda: f64) -> DMatrix<f64> {
    let m = jac.nrows();
    let gram = jac * jac.transpose() + DMatrix::identity(m, m) * (lambda * lambda);
    let inv = gram
        .cholesky()
        .map(|c| c.inverse())
        .unwrap_or_else(|| DMatrix::zeros(m, m));
    jac.transpose() * inv
}

/// The UR5 arm in standard DH (VTAE reaching task), base at the world origin.
pub fn ur5() -> Chain {
    use std::f64::consts::{FRAC_PI_2, PI};
    let d = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823];
    let a = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0];
    let alpha = [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0];
    let links = (0..6)
        .map(|i| DhLink::new(a[i], alpha[i], d[i], -2.0 * PI, 2.0 * PI))
        .collect();
    Chain {
        base: Isometry3::identity(),
        links,
        tool: Isometry3::identity(),
    }
}

/// The 7-DoF Barrett WAM in standard DH with a 0.15 m tool along the flange z axis.
pub fn wam() -> Chain {
    use std::f64::consts::FRAC_PI_2;
    let alpha = [
        -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, FRAC_PI_2, -FRAC_PI_2, FRAC_PI_2, 0.0,
    ];
    let a = [0.0, 0.0, 0.045, -0.045, 0.0, 0.0, 0.0];
    let d = [0.0, 0.0, 0.55, 0.0, 0.3, 0.0, 0.06];
    // 3.14 is the published WAM limit, not π.
    #[allow(clippy::approx_constant)]
    let limits = [
        (-2.6, 2.6),
        (-1.985, 1.985),
        (-2.8, 2.8),
        (-0.9, 3.14),
        (-4.55, 1.25),
        (-1.571, 1.571),
        (-3.0, 3.0),
    ];
    let links = (0..7)
        .map(|i| DhLink::new(a[i], alpha[i], d[i], limits[i].0, limits[i].1))
        .collect();
    Chain {
        base: Isometry3::identity(),
        links,
        tool: Isometry3::translation(0.0, 0.0, 0.15),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ur5_home_pose_is_the_published_one() {
        // All joints zero: the arm lies stretched along −x.
        let p = ur5().fk(&[0.0; 6]).translation.vector;
        let expected = Vector3::new(-0.81725, -0.19145, -0.005491);
        assert!((p - expected).norm() < 1e-12, "{p}");
    }

    #[test]
    fn wam_zero_pose_points_straight_up() {
        // a3 and a4 cancel; the arm stands vertical: 0.55 + 0.3 + 0.06 + 0.15 tool.
        let pose = wam().fk(&[0.0; 7]);
        let p = pose.translation.vector;
        assert!((p - Vector3::new(0.0, 0.0, 1.06)).norm() < 1e-12, "{p}");
        let z = pose.rotation * Vector3::z();
        assert!((z - Vector3::z()).norm() < 1e-12);
        // Elbow at 90°: the forearm sticks out horizontally.
        let bent = wam().fk(&[0.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2, 0.0, 0.0, 0.0]);
        assert!((bent.translation.vector.z - (0.55 + 0.045)).abs() < 1e-12);
    }

    #[test]
    fn link_transform_is_rz_then_rx() {
        let link = DhLink {
            offset: 0.2,
            ..DhLink::new(0.3, -0.7, 0.4, -3.0, 3.0)
        };
        let t = link.transform(0.5);
        let expected = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.7)
            * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), -0.7);
        assert!((t.rotation.to_rotation_matrix().matrix() - expected.matrix()).norm() < 1e-15);
        let p = t.translation.vector;
        assert!((p - Vector3::new(0.3 * 0.7f64.cos(), 0.3 * 0.7f64.sin(), 0.4)).norm() < 1e-15);
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        let chain = wam();
        let q = [0.3, -0.4, 0.5, 1.2, -0.7, 0.4, 0.9];
        let jac = chain.jacobian(&q);
        let h = 1e-6;
        for j in 0..7 {
            let (mut qp, mut qm) = (q, q);
            qp[j] += h;
            qm[j] -= h;
            let (tp, tm) = (chain.fk(&qp), chain.fk(&qm));
            let dp = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            let dr = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
            for r in 0..3 {
                assert!((jac[(r, j)] - dp[r]).abs() < 1e-7);
                assert!((jac[(r + 3, j)] - dr[r]).abs() < 1e-7);
            }
        }
    }

    #[test]
    fn dls_ik_reaches_random_reachable_poses() {
        // Targets are FK of random joint vectors; start from a perturbed posture.
        use rand::{Rng, SeedableRng};
        let chain = wam();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut solved = 0;
        let trials = 50;
        for _ in 0..trials {
            let q: Vec<f64> = chain
                .links
                .iter()
                .map(|l| rng.random_range(l.lower * 0.6..l.upper * 0.6))
                .collect();
            let target = chain.fk(&q);
            let start: Vec<f64> = q.iter().map(|x| x + rng.random_range(-0.3..0.3)).collect();
            let sol = chain.ik_pose(&target, &start, &DlsOptions::new(0.01, 300));
            solved += usize::from(sol.converged);
        }
        // Local DLS from within 0.3 rad (joint limits can block the way back).
        assert!(solved >= trials * 9 / 10, "{solved}/{trials}");
    }
}
