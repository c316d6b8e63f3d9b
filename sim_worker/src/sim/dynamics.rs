//! Recursive Newton–Euler inverse dynamics of a DH chain.

use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

use super::kinematics::Chain;

/// Standard gravity (m/s²).
pub const GRAVITY: f64 = 9.81;

/// Mass properties of one link, in the frame of its joint's DH transform (frame i).
#[derive(Debug, Clone, PartialEq)]
pub struct LinkInertia {
    /// Mass (kg).
    pub mass: f64,
    /// Centre of mass in frame i (m).
    pub com: Vector3<f64>,
    /// Inertia tensor about the centre of mass, frame i axes (kg m²).
    pub inertia: Matrix3<f64>,
}

impl LinkInertia {
    /// A slender rod from the previous joint origin to this one (DH length `a`
    /// along −x of frame i), plus a point-mass radius of gyration floor.
    pub fn rod(mass: f64, a: f64) -> Self {
        let along = mass * a * a / 12.0;
        // A small floor keeps the tensor positive definite for a = 0 links.
        let floor = mass * 1e-4;
        Self {
            mass,
            com: Vector3::new(-a / 2.0, 0.0, 0.0),
            inertia: Matrix3::from_diagonal(&Vector3::new(floor, along + floor, along + floor)),
        }
    }
}

/// Joint torques `τ = M(q)q̈ + C(q, q̇)q̇ + g(q)` by recursive Newton–Euler.
///
/// `gravity` is the gravity vector in the base frame (e.g. `(0, 0, −9.81)`).
pub fn inverse_dynamics(
    chain: &Chain,
    inertia: &[LinkInertia],
    q: &[f64],
    qd: &[f64],
    qdd: &[f64],
    gravity: Vector3<f64>,
) -> Vec<f64> {
    let n = chain.dof();
    let z = Vector3::z();
    // Rotation of frame i in frame i−1, and origin i from origin i−1 in frame i.
    let mut rot = Vec::with_capacity(n);
    let mut offset = Vec::with_capacity(n);
    for (link, &qi) in chain.links.iter().zip(q) {
        let t = link.transform(qi);
        let r = t.rotation.to_rotation_matrix().into_inner();
        offset.push(r.transpose() * t.translation.vector);
        rot.push(r);
    }
    let mut omega = vec![Vector3::zeros(); n];
    let mut omega_dot = vec![Vector3::zeros(); n];
    let mut acc_com = vec![Vector3::zeros(); n];
    let (mut w, mut wd, mut a) = (Vector3::zeros(), Vector3::zeros(), -gravity);
    for i in 0..n {
        let rt = rot[i].transpose();
        let w_prev = w;
        w = rt * (w_prev + z * qd[i]);
        wd = rt * (wd + z * qdd[i] + w_prev.cross(&(z * qd[i])));
        a = rt * a + wd.cross(&offset[i]) + w.cross(&w.cross(&offset[i]));
        let c = inertia[i].com;
        acc_com[i] = a + wd.cross(&c) + w.cross(&w.cross(&c));
        omega[i] = w;
        omega_dot[i] = wd;
    }
    let mut tau = vec![0.0; n];
    let (mut f_next, mut n_next) = (Vector3::zeros(), Vector3::zeros());
    for i in (0..n).rev() {
        let link = &inertia[i];
        // Child force and moment expressed in frame i.
        let (f_child, n_child) = match i + 1 < n {
            true => (rot[i + 1] * f_next, rot[i + 1] * n_next),
            false => (Vector3::zeros(), Vector3::zeros()),
        };
        let f_com = acc_com[i] * link.mass;
        let f = f_child + f_com;
        let iw = link.inertia * omega[i];
        // Moments about origin i−1 (which sits at −offset from origin i).
        let m = n_child
            + offset[i].cross(&f_child)
            + (offset[i] + link.com).cross(&f_com)
            + link.inertia * omega_dot[i]
            + omega[i].cross(&iw);
        let axis = rot[i].transpose() * z;
        tau[i] = m.dot(&axis);
        f_next = f;
        n_next = m;
    }
    tau
}

/// The joint-space mass matrix M(q), column j = the torques of unit q̈_j
/// without gravity or velocity.
pub fn mass_matrix(chain: &Chain, inertia: &[LinkInertia], q: &[f64]) -> DMatrix<f64> {
    let n = chain.dof();
    let zero = vec![0.0; n];
    let mut m = DMatrix::zeros(n, n);
    for j in 0..n {
        let mut unit = zero.clone();
        unit[j] = 1.0;
        let column = inverse_dynamics(chain, inertia, q, &zero, &unit, Vector3::zeros());
        m.set_column(j, &DVector::from_vec(column));
    }
    m
}

/// Joint accelerations q̈ = M(q)⁻¹(τ − C(q, q̇)q̇ − g(q)) under torques `tau`, with
/// the mass matrix `m` = [`mass_matrix`] at `q` (the caller reuses it).
pub fn forward_dynamics(
    chain: &Chain,
    inertia: &[LinkInertia],
    m: &DMatrix<f64>,
    q: &[f64],
    qd: &[f64],
    tau: &[f64],
    gravity: Vector3<f64>,
) -> Vec<f64> {
    let n = chain.dof();
    let bias = inverse_dynamics(chain, inertia, q, qd, &vec![0.0; n], gravity);
    let rhs = DVector::from_iterator(n, tau.iter().zip(&bias).map(|(t, b)| t - b));
    let qdd = m
        .clone()
        .cholesky()
        .expect("a mass matrix is positive definite")
        .solve(&rhs);
    qdd.iter().copied().collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::kinematics::{wam, DhLink};
    use nalgebra::Isometry3;

    fn planar_two_link() -> (Chain, Vec<LinkInertia>) {
        let links = vec![
            DhLink::new(0.5, 0.0, 0.0, -10.0, 10.0),
            DhLink::new(0.4, 0.0, 0.0, -10.0, 10.0),
        ];
        let chain = Chain {
            // Joint axes horizontal (world y after the base rotation), so gravity acts.
            base: Isometry3::rotation(Vector3::x() * std::f64::consts::FRAC_PI_2),
            links,
            tool: Isometry3::identity(),
        };
        let inertia = vec![LinkInertia::rod(2.0, 0.5), LinkInertia::rod(1.0, 0.4)];
        (chain, inertia)
    }

    /// Gravity in the base frame of a chain whose base is rotated in the world.
    fn base_gravity(chain: &Chain) -> Vector3<f64> {
        chain.base.rotation.inverse() * Vector3::new(0.0, 0.0, -GRAVITY)
    }

    /// Potential energy of the chain's link masses in the world.
    fn potential(chain: &Chain, inertia: &[LinkInertia], q: &[f64]) -> f64 {
        let frames = chain.frames(q);
        inertia
            .iter()
            .enumerate()
            .map(|(i, l)| l.mass * GRAVITY * (frames[i + 1] * nalgebra::Point3::from(l.com)).z)
            .sum()
    }

    #[test]
    fn static_torques_are_the_gradient_of_potential_energy() {
        let chain = wam();
        let inertia: Vec<LinkInertia> = chain
            .links
            .iter()
            .enumerate()
            .map(|(i, l)| LinkInertia::rod(1.0 + i as f64 * 0.3, l.a.abs().max(0.1)))
            .collect();
        let q = [0.2, 0.7, -0.4, 1.1, 0.3, -0.6, 0.5];
        let tau = inverse_dynamics(
            &chain,
            &inertia,
            &q,
            &[0.0; 7],
            &[0.0; 7],
            base_gravity(&chain),
        );
        let h = 1e-6;
        for j in 0..7 {
            let (mut qp, mut qm) = (q, q);
            qp[j] += h;
            qm[j] -= h;
            let grad =
                (potential(&chain, &inertia, &qp) - potential(&chain, &inertia, &qm)) / (2.0 * h);
            assert!(
                (tau[j] - grad).abs() < 1e-6,
                "joint {j}: {} vs {grad}",
                tau[j]
            );
        }
    }

    #[test]
    fn two_link_arm_matches_the_textbook_equations() {
        let (chain, inertia) = planar_two_link();
        let (q, qd, qdd) = ([0.4, -0.9], [1.3, -0.7], [0.5, 2.0]);
        let tau = inverse_dynamics(&chain, &inertia, &q, &qd, &qdd, base_gravity(&chain));
        // Closed form for two rods with centres at half length (Spong, ch. 7).
        let (m1, m2, l1, l2) = (2.0, 1.0, 0.5, 0.4);
        let (lc1, lc2) = (l1 / 2.0, l2 / 2.0);
        let (i1, i2) = (inertia[0].inertia[(2, 2)], inertia[1].inertia[(2, 2)]);
        let c2 = q[1].cos();
        let s2 = q[1].sin();
        let d11 = m1 * lc1 * lc1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2) + i1 + i2;
        let d12 = m2 * (lc2 * lc2 + l1 * lc2 * c2) + i2;
        let d22 = m2 * lc2 * lc2 + i2;
        let hh = -m2 * l1 * lc2 * s2;
        // Base rotated +90° about x: DH x axis stays horizontal, gravity along −y_base,
        // so the height of a point is its y coordinate in the base frame.
        let g1 =
            (m1 * lc1 + m2 * l1) * GRAVITY * q[0].cos() + m2 * lc2 * GRAVITY * (q[0] + q[1]).cos();
        let g2 = m2 * lc2 * GRAVITY * (q[0] + q[1]).cos();
        let t1 = d11 * qdd[0] + d12 * qdd[1] + 2.0 * hh * qd[0] * qd[1] + hh * qd[1] * qd[1] + g1;
        let t2 = d12 * qdd[0] + d22 * qdd[1] - hh * qd[0] * qd[0] + g2;
        assert!((tau[0] - t1).abs() < 1e-10, "{} vs {t1}", tau[0]);
        assert!((tau[1] - t2).abs() < 1e-10, "{} vs {t2}", tau[1]);
    }

    #[test]
    fn forward_dynamics_inverts_inverse_dynamics() {
        let (chain, inertia) = planar_two_link();
        let (q, qd, qdd) = ([0.4, -0.9], [1.3, -0.7], [0.5, 2.0]);
        let g = base_gravity(&chain);
        let tau = inverse_dynamics(&chain, &inertia, &q, &qd, &qdd, g);
        let m = mass_matrix(&chain, &inertia, &q);
        assert!((&m - m.transpose()).norm() < 1e-12, "symmetric");
        let back = forward_dynamics(&chain, &inertia, &m, &q, &qd, &tau, g);
        for (a, b) in back.iter().zip(qdd) {
            assert!((a - b).abs() < 1e-10, "{a} vs {b}");
        }
    }
}
