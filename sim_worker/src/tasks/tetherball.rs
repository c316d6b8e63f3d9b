//! Tetherball (the CPS benchmark thesis): a 4-joint BioRob arm, driven by a DMP
//! through a torque-controlled PD loop, hits a ball on a rope tied to a pole.
//!
//! Physics (docs/SIM_TASKS.md): the ball is a sphere on a rope that winds onto
//! the pole ([`Tether`]); the arm is a Newton–Euler rigid-body model driven by
//! PD control with gravity compensation under torque limits, so it lags the
//! commanded DMP path; the racket is a disc that hits the ball with a
//! restitution impulse, which changes the ball's path and kicks the arm. A hit
//! is a contact event. The arm starts at the DMP goal (start pose = goal pose,
//! as in the thesis). The programmed player plans from the exact ball path
//! (the thesis' ODE prediction) and its demonstrations are the joint paths the
//! arm actually executed; nothing is tuned to a target hit rate.

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3};
use rand_chacha::ChaCha8Rng;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::dynamics::{forward_dynamics, inverse_dynamics, mass_matrix, LinkInertia, GRAVITY};
use crate::sim::kinematics::{dls_pinv, Chain, DhLink};
use crate::sim::tether::{BallState, Tether};
use crate::sim::trajectory::Quintic;
use apprentice_core::primitives::Dmp;

/// Context centres and half ranges (paper): θ₀, φ₀, θ̇₀, φ̇₀.
const CONTEXT: [(&str, f64, f64); 4] = [
    ("theta0", PI / 10.0, PI / 20.0),
    ("phi0", FRAC_PI_2 + PI / 12.0, PI / 12.0),
    ("theta_dot0", 0.0, 0.1),
    ("phi_dot0", 0.7, 0.15),
];
/// Height of the rope's knot on the pole axis (m).
const POLE_TOP: f64 = 1.80;
/// Rope length (m).
const ROPE: f64 = 1.0;
/// Pole radius and rope diameter (m; ours) of the `pole` variant; the thesis
/// simulates a pendulum (no pole, nothing to wind onto).
const POLE: (f64, f64) = (0.03, 0.01);
/// Restitution of the ball on the pole (ours).
const POLE_RESTITUTION: f64 = 0.5;
/// Ball radius (m) and mass (kg; ours).
const BALL: (f64, f64) = (0.05, 0.1);
/// Coefficient of restitution of the ball on the racket (ours).
const RESTITUTION: f64 = 0.6;
/// Racket disc radius (m).
const RACKET_RADIUS: f64 = 0.08;
/// Time step (paper) and steps of a motion (paper).
const DT: f64 = 0.002;
/// Steps (T = 1200 × 0.002 s).
const STEPS: usize = 1200;
/// Link lengths of the three pitch links (m).
const LINKS: [f64; 3] = [0.307, 0.310, 0.09];
/// Link masses: yaw, upper arm, forearm, wrist (kg).
const MASSES: [f64; 4] = [1.5, 1.35, 0.53, 0.35];
/// Racket centre beyond the last link (m).
const RACKET_OFFSET: f64 = 0.06;
/// Shoulder: distance from the pole (m), azimuth (deg), height (m).
const SHOULDER: (f64, f64, f64) = (0.85, 285.0, 0.95);
/// Joint limits.
const LIMITS: [(f64, f64); 4] = [
    (-FRAC_PI_2, FRAC_PI_2),
    (-FRAC_PI_2, FRAC_PI_2),
    (-0.2, 2.6),
    (-1.6, 1.6),
];
/// DMP goal and start pose of the arm (paper; 0.5236 as published, not π/6).
#[allow(clippy::approx_constant)]
const Q_GOAL: [f64; 4] = [0.5236, -0.6, 1.2, 0.5];
/// DMP: default basis functions (paper; the thesis gives C-MORE 4), α, α_z
/// (paper; β = α/4).
const DMP_BASIS: usize = 5;
/// Basis counts `tetherball:B` accepts.
const BASIS_RANGE: (usize, usize) = (2, 20);
/// Spring gain α.
const DMP_ALPHA: f64 = 25.0;
/// Canonical decay α_z.
const DMP_ALPHA_Z: f64 = 0.5;
/// Hit bonus (paper).
const HIT_BONUS: f64 = 500.0;
/// Distance penalty scale: p1 = 100(1 − exp(d²)) (paper).
const DISTANCE_SCALE: f64 = 100.0;
/// PD loop (ours): natural frequency ω (rad/s) and damping ratio ζ of every
/// joint, K_p = ω²M_jj, K_d = 2ζωM_jj with M the mass matrix at the goal pose.
const PD: (f64, f64) = (25.0, 1.0);
/// Motor torque limits per joint (N m; ours, about twice the largest gravity load).
const TORQUE_LIMITS: [f64; 4] = [10.0, 10.0, 5.0, 2.0];
/// The player hits at the closest approach to the shoulder within this window (s).
const HIT_WINDOW: (f64, f64) = (0.5, 1.6);
/// Racket speed along the azimuthal tangent at the hit (m/s).
const HIT_SPEED: f64 = 1.0;
/// Racket pitch below the horizontal (rad) held by the IK null-space term; the
/// last link's angle from the vertical is the sum of the three pitch joints.
const RACKET_PITCH: f64 = 0.3;
/// Initial guess of the player's IK (a posture, not the arm's start pose).
const IK_SEED: [f64; 4] = [-0.8, -0.2, 0.6, 0.3];
/// Player IK: damping, iterations, null-space gain.
const PLAYER_IK: (f64, usize, f64) = (0.02, 300, 0.5);

/// The tetherball task.
#[derive(Debug, Clone, PartialEq)]
pub struct Tetherball {
    arm: Chain,
    inertia: Vec<LinkInertia>,
    tether: Tether,
    basis: usize,
    pole: bool,
    /// PD gains (K_p, K_d) per joint.
    gains: Vec<(f64, f64)>,
}

impl Default for Tetherball {
    fn default() -> Self {
        Self::new()
    }
}

/// The player's plan for one context.
#[derive(Debug, Clone, PartialEq)]
pub struct HitPlan {
    /// Hit time (s).
    pub time: f64,
    /// Posture at the hit.
    pub q_hit: Vec<f64>,
    /// Joint velocities at the hit.
    pub qd_hit: Vec<f64>,
    /// Racket position error of the hit posture (m).
    pub ik_error: f64,
}

/// What one episode did.
#[derive(Debug, Clone, PartialEq)]
pub struct Rally {
    /// Joint angles the arm went through, one row per step.
    pub joints: Vec<Vec<f64>>,
    /// Ball states, one per step.
    pub ball: Vec<BallState>,
    /// Steps at which the racket hit the ball (contact impulses).
    pub contacts: Vec<usize>,
    /// Minimum gap between the ball's surface and the racket (m; 0 at contact).
    pub gap: f64,
    /// Mean over time of Σ_j |τ_j| of the motor torques (N m).
    pub torque: f64,
    /// Largest |τ_j| / limit_j over the episode (≤ 1).
    pub peak_load: f64,
}

impl Rally {
    /// Whether the racket hit the ball.
    pub fn hit(&self) -> bool {
        !self.contacts.is_empty()
    }

    /// p1 + p2 + p3 (paper): p1 = 100(1 − exp(d²)), p2 = −J, p3 = 500 on a hit.
    pub fn reward(&self) -> f64 {
        let p1 = DISTANCE_SCALE * (1.0 - (self.gap * self.gap).exp());
        let p3 = if self.hit() { HIT_BONUS } else { 0.0 };
        p1 - self.torque + p3
    }
}

/// A ball–racket contact: the normal from the racket to the ball's centre and
/// the racket point it touches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    /// Unit normal, racket → ball centre.
    pub normal: Vector3<f64>,
    /// Closest point of the racket disc (world).
    pub point: Vector3<f64>,
    /// Distance from the ball's surface to the racket (negative when overlapping).
    pub gap: f64,
}

impl Tetherball {
    /// The thesis' task: 5 DMP basis functions, the ball on a pendulum.
    pub fn new() -> Self {
        Self::with(DMP_BASIS, false)
    }

    /// `tetherball[:ARGS]`, ARGS a comma list of a basis count B (DMP basis
    /// functions per joint, default 5) and `pole` (the rope winds onto a pole the
    /// ball bounces off), e.g. `tetherball:4`, `tetherball:pole`, `tetherball:4,pole`.
    pub fn parse(args: &str) -> anyhow::Result<Self> {
        let (mut basis, mut pole) = (DMP_BASIS, false);
        for arg in args.split(',').filter(|a| !a.is_empty()) {
            match arg {
                "pole" => pole = true,
                _ => {
                    basis = arg.parse().map_err(|_| {
                        anyhow::anyhow!("tetherball takes a basis count or `pole`, got {arg:?}")
                    })?
                }
            }
        }
        anyhow::ensure!(
            (BASIS_RANGE.0..=BASIS_RANGE.1).contains(&basis),
            "tetherball:B needs {} ≤ B ≤ {}, got {basis}",
            BASIS_RANGE.0,
            BASIS_RANGE.1
        );
        Ok(Self::with(basis, pole))
    }

    /// The task with `basis` DMP basis functions per joint, the ball on a rope
    /// winding onto a pole when `pole`, else on a pendulum: the arm on its
    /// shoulder mount, the ball on its rope.
    pub fn with(basis: usize, pole: bool) -> Self {
        let az = SHOULDER.1.to_radians();
        let shoulder = Vector3::new(SHOULDER.0 * az.cos(), SHOULDER.0 * az.sin(), SHOULDER.2);
        // Zero yaw faces the pole.
        let facing = (-shoulder.y).atan2(-shoulder.x);
        let base = Isometry3::from_parts(
            Translation3::from(shoulder),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), facing),
        );
        // Yaw, then three pitch joints; q2 = 0 points the upper arm straight up
        // and positive pitch leans forward.
        let mut links = vec![
            DhLink::new(0.0, -FRAC_PI_2, 0.0, LIMITS[0].0, LIMITS[0].1),
            DhLink {
                offset: -FRAC_PI_2,
                ..DhLink::new(LINKS[0], 0.0, 0.0, LIMITS[1].0, LIMITS[1].1)
            },
        ];
        links.push(DhLink::new(LINKS[1], 0.0, 0.0, LIMITS[2].0, LIMITS[2].1));
        links.push(DhLink::new(LINKS[2], 0.0, 0.0, LIMITS[3].0, LIMITS[3].1));
        let arm = Chain {
            base,
            links,
            tool: Isometry3::translation(RACKET_OFFSET, 0.0, 0.0),
        };
        let lengths = [0.0, LINKS[0], LINKS[1], LINKS[2]];
        let inertia: Vec<LinkInertia> = MASSES
            .iter()
            .zip(lengths)
            .map(|(m, a)| LinkInertia::rod(*m, a))
            .collect();
        let m = mass_matrix(&arm, &inertia, &Q_GOAL);
        let (omega, zeta) = PD;
        let gains = (0..4)
            .map(|j| (omega * omega * m[(j, j)], 2.0 * zeta * omega * m[(j, j)]))
            .collect();
        Self {
            arm,
            inertia,
            tether: match pole {
                true => {
                    Tether::new(ROPE, POLE_TOP, POLE.0, POLE.1).with_ball(BALL.0, POLE_RESTITUTION)
                }
                false => Tether::new(ROPE, POLE_TOP, 0.0, 0.0),
            },
            basis,
            pole,
            gains,
        }
    }

    /// Gravity in the arm's base frame.
    fn gravity(&self) -> Vector3<f64> {
        self.arm.base.rotation.inverse() * Vector3::new(0.0, 0.0, -GRAVITY)
    }

    /// The ball's start state in `context`.
    fn ball_start(&self, context: &[f64]) -> BallState {
        self.tether
            .from_spherical(context[0], context[1], context[2], context[3])
    }

    /// Ball centres without the arm (the player's prediction), one per step.
    pub fn ball_path(&self, context: &[f64]) -> Vec<Vector3<f64>> {
        self.tether
            .simulate(self.ball_start(context), DT, STEPS - 1)
            .iter()
            .map(|s| s.p)
            .collect()
    }

    /// The ball–racket geometry at joint angles `q` for a ball centred at `ball`:
    /// the racket is a disc of radius [`RACKET_RADIUS`] about the racket centre,
    /// its face normal the last pitch axis (the direction a yaw swing moves it).
    pub fn contact(&self, q: &[f64], ball: &Vector3<f64>) -> Contact {
        let racket = self.arm.fk(q);
        let centre = racket.translation.vector;
        let face = racket.rotation * Vector3::z();
        let offset = ball - centre;
        let mut in_plane = offset - face * offset.dot(&face);
        if in_plane.norm() > RACKET_RADIUS {
            in_plane *= RACKET_RADIUS / in_plane.norm();
        }
        let point = centre + in_plane;
        let separation = ball - point;
        let distance = separation.norm();
        let normal = match distance > 1e-12 {
            true => separation / distance,
            false => face,
        };
        Contact {
            normal,
            point,
            gap: distance - BALL.0,
        }
    }

    /// The linear Jacobian (3 × 4) of the racket point `point` (world).
    fn point_jacobian(&self, q: &[f64], point: &Vector3<f64>) -> DMatrix<f64> {
        let jac = self.arm.jacobian(q);
        let r = point - self.arm.fk(q).translation.vector;
        let mut out = jac.rows(0, 3).into_owned();
        for j in 0..4 {
            let w = Vector3::new(jac[(3, j)], jac[(4, j)], jac[(5, j)]);
            let dv = w.cross(&r);
            for i in 0..3 {
                out[(i, j)] += dv[i];
            }
        }
        out
    }

    /// The restitution impulse of a contact on an approaching ball: changes the
    /// ball's velocity `v` and the arm's joint velocities `qd` (mass matrix `m`)
    /// so that the normal relative speed reverses with factor `restitution`
    /// (frictionless). Returns the impulse on the ball (N s), 0 when separating.
    pub fn impulse(
        &self,
        contact: &Contact,
        q: &[f64],
        m: &DMatrix<f64>,
        qd: &mut [f64],
        v: &mut Vector3<f64>,
        restitution: f64,
    ) -> f64 {
        let jac = self.point_jacobian(q, &contact.point);
        let n = DVector::from_column_slice(contact.normal.as_slice());
        let racket_v = &jac * DVector::from_column_slice(qd);
        let approach = contact.normal.dot(v) - n.dot(&racket_v);
        if approach >= 0.0 {
            return 0.0;
        }
        let m_inv = m.clone().cholesky().expect("mass matrix").inverse();
        let jt_n = jac.transpose() * &n;
        let arm_inverse_mass = jt_n.dot(&(&m_inv * &jt_n));
        let j = -(1.0 + restitution) * approach / (1.0 / BALL.1 + arm_inverse_mass);
        *v += contact.normal * (j / BALL.1);
        let kick = &m_inv * jt_n * j;
        for (qdi, k) in qd.iter_mut().zip(kick.iter()) {
            *qdi -= k;
        }
        j
    }

    /// Plays the commanded joint path `path` against the ball of `context`: PD
    /// with gravity compensation, torques clipped to the limits, forward
    /// dynamics by Newton–Euler (semi-implicit Euler at the task's dt), the ball
    /// on its tether, racket contacts with restitution.
    pub fn rally(&self, path: &[Vec<f64>], context: &[f64]) -> Rally {
        let gravity = self.gravity();
        let n = path.len();
        let mut q = path[0].clone();
        let mut qd = vec![0.0; 4];
        let mut ball = self.ball_start(context);
        let mut out = Rally {
            joints: Vec::with_capacity(n),
            ball: Vec::with_capacity(n),
            contacts: Vec::new(),
            gap: f64::INFINITY,
            torque: 0.0,
            peak_load: 0.0,
        };
        for k in 0..n {
            out.joints.push(q.clone());
            out.ball.push(ball);
            let contact = self.contact(&q, &ball.p);
            out.gap = out.gap.min(contact.gap.max(0.0));
            let m = mass_matrix(&self.arm, &self.inertia, &q);
            if contact.gap <= 0.0 {
                let j = self.impulse(&contact, &q, &m, &mut qd, &mut ball.v, RESTITUTION);
                if j > 0.0 {
                    out.contacts.push(k);
                }
            }
            let (lo, hi) = (k.saturating_sub(1), (k + 1).min(n - 1));
            let g = inverse_dynamics(&self.arm, &self.inertia, &q, &[0.0; 4], &[0.0; 4], gravity);
            let tau: Vec<f64> = (0..4)
                .map(|j| {
                    let qd_want = (path[hi][j] - path[lo][j]) / ((hi - lo).max(1) as f64 * DT);
                    let (kp, kd) = self.gains[j];
                    let raw = kp * (path[k][j] - q[j]) + kd * (qd_want - qd[j]) + g[j];
                    raw.clamp(-TORQUE_LIMITS[j], TORQUE_LIMITS[j])
                })
                .collect();
            out.torque += tau.iter().map(|t| t.abs()).sum::<f64>() / n as f64;
            let load = tau
                .iter()
                .zip(TORQUE_LIMITS)
                .map(|(t, l)| t.abs() / l)
                .fold(0.0, f64::max);
            out.peak_load = out.peak_load.max(load);
            let qdd = forward_dynamics(&self.arm, &self.inertia, &m, &q, &qd, &tau, gravity);
            for j in 0..4 {
                qd[j] += qdd[j] * DT;
                q[j] += qd[j] * DT;
                let (lower, upper) = LIMITS[j];
                // A joint at its hard stop loses the velocity that pushes into it.
                if (q[j] <= lower && qd[j] < 0.0) || (q[j] >= upper && qd[j] > 0.0) {
                    qd[j] = 0.0;
                }
                q[j] = q[j].clamp(lower, upper);
            }
            ball = self.tether.step(&ball, DT);
        }
        out
    }

    /// The programmed player's plan from its prediction of the ball (the
    /// tether without the arm, from the exact context).
    pub fn plan(&self, context: &[f64]) -> HitPlan {
        let ball = self.ball_path(context);
        let shoulder = self.arm.base.translation.vector;
        let first = (HIT_WINDOW.0 / DT).round() as usize;
        let last = (HIT_WINDOW.1 / DT).round() as usize;
        let k = (first..=last)
            .min_by(|&a, &b| {
                (ball[a] - shoulder)
                    .norm()
                    .total_cmp(&(ball[b] - shoulder).norm())
            })
            .expect("non-empty window");
        let target = ball[k];
        // Position IK with a null-space term holding the racket pitch.
        let (lambda, iters, gain) = PLAYER_IK;
        let mut q = IK_SEED.to_vec();
        let pitch_jac = DMatrix::from_row_slice(1, 4, &[0.0, 1.0, 1.0, 1.0]);
        for _ in 0..iters {
            let e = target - self.arm.fk(&q).translation.vector;
            let jac = self.arm.jacobian(&q).rows(0, 3).into_owned();
            let pinv = dls_pinv(&jac, lambda);
            let pitch_err = FRAC_PI_2 + RACKET_PITCH - (q[1] + q[2] + q[3]);
            let secondary = dls_pinv(&pitch_jac, 1e-3) * (gain * pitch_err);
            let null = DMatrix::identity(4, 4) - &pinv * &jac;
            let dq = &pinv * DVector::from_column_slice(e.as_slice()) + null * secondary;
            for (qi, d) in q.iter_mut().zip(dq.iter()) {
                *qi += d.clamp(-0.2, 0.2);
            }
            self.arm.clamp(&mut q);
        }
        let ik_error = (target - self.arm.fk(&q).translation.vector).norm();
        // Racket velocity along the ball's azimuthal tangent about the pole.
        let phi = target.y.atan2(target.x);
        let v = Vector3::new(-phi.sin(), phi.cos(), 0.0) * HIT_SPEED;
        let jac = self.arm.jacobian(&q).rows(0, 3).into_owned();
        let qd = dls_pinv(&jac, 1e-3) * DVector::from_column_slice(v.as_slice());
        HitPlan {
            time: k as f64 * DT,
            q_hit: q,
            qd_hit: qd.iter().copied().collect(),
            ik_error,
        }
    }

    /// The plan as two quintic joint segments (goal pose → hit → goal pose), sampled.
    pub fn play(&self, plan: &HitPlan) -> Vec<Vec<f64>> {
        let total = (STEPS - 1) as f64 * DT;
        let segments: Vec<(Quintic, Quintic)> = (0..4)
            .map(|j| {
                let first = Quintic::new(
                    Q_GOAL[j],
                    0.0,
                    0.0,
                    plan.q_hit[j],
                    plan.qd_hit[j],
                    0.0,
                    plan.time,
                );
                let second = Quintic::new(
                    plan.q_hit[j],
                    plan.qd_hit[j],
                    0.0,
                    Q_GOAL[j],
                    0.0,
                    0.0,
                    total - plan.time,
                );
                (first, second)
            })
            .collect();
        (0..STEPS)
            .map(|k| {
                let t = k as f64 * DT;
                segments
                    .iter()
                    .map(|(a, b)| match t <= plan.time {
                        true => a.position(t),
                        false => b.position(t - plan.time),
                    })
                    .collect()
            })
            .collect()
    }

    /// The DMP of the task.
    fn dmp(&self) -> Dmp {
        Dmp {
            n_basis: self.basis,
            alpha: DMP_ALPHA,
            beta: DMP_ALPHA / 4.0,
            alpha_z: DMP_ALPHA_Z,
            scale_amplitude: false,
        }
    }
}

impl TaskModel for Tetherball {
    fn spec(&self) -> String {
        let basis = (self.basis != DMP_BASIS).then(|| self.basis.to_string());
        let args: Vec<String> = basis
            .into_iter()
            .chain(self.pole.then(|| "pole".into()))
            .collect();
        match args.is_empty() {
            true => "tetherball".into(),
            false => format!("tetherball:{}", args.join(",")),
        }
    }

    /// 10 (CPS benchmark thesis, its final experiment).
    fn default_demonstrations(&self) -> usize {
        10
    }

    fn context(&self) -> Vec<ContextDim> {
        CONTEXT
            .iter()
            .map(|(name, centre, half)| ContextDim {
                name,
                lower: centre - half,
                upper: centre + half,
            })
            .collect()
    }

    fn encoding(&self) -> Encoding {
        Encoding::Dmp {
            dmp: self.dmp(),
            steps: STEPS,
            dt: DT,
            start: Q_GOAL.to_vec(),
            goal: Q_GOAL.to_vec(),
        }
    }

    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        use rand::Rng;
        CONTEXT
            .iter()
            .map(|(_, centre, half)| centre + rng.random_range(-half..=*half))
            .collect()
    }

    /// The programmed player's motions as the arm executed them (the thesis
    /// records the simulator's joint positions), with their contexts.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|_| {
                let context = self.sample_context(rng);
                let commanded = self.play(&self.plan(&context));
                Demo {
                    motion: Motion::Trajectory(self.rally(&commanded, &context).joints),
                    context,
                    label: "programmed-player".into(),
                    image: None,
                }
            })
            .collect()
    }

    /// The torque-controlled arm plays the motion against the ball
    /// ([`Tetherball::rally`]); `success` = a racket contact. Deterministic.
    fn simulate(&self, motion: &Motion, context: &[f64], _rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("tetherball is DMP-encoded")
        };
        let rally = self.rally(path, context);
        Outcome {
            reward: rally.reward(),
            success: Some(rally.hit()),
        }
    }

    fn duration(&self) -> f64 {
        (STEPS - 1) as f64 * DT
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::{stream_rng, test_util::demo_outcomes};

    #[test]
    fn goal_pose_of_the_arm() {
        // Yaw 30° off the pole direction; the pitch chain in its plane by hand:
        // cumulative angles from the vertical −0.6, 0.6, 1.1.
        let task = Tetherball::new();
        let tip = task.arm.fk(&Q_GOAL).translation.vector - task.arm.base.translation.vector;
        let angles: [f64; 3] = [-0.6, 0.6, 1.1];
        let lengths = [LINKS[0], LINKS[1], LINKS[2] + RACKET_OFFSET];
        let forward: f64 = angles
            .iter()
            .zip(lengths)
            .map(|(a, l): (&f64, f64)| l * a.sin())
            .sum();
        let up: f64 = angles
            .iter()
            .zip(lengths)
            .map(|(a, l): (&f64, f64)| l * a.cos())
            .sum();
        let facing = task.arm.base.rotation * Vector3::x();
        let side = Vector3::z().cross(&facing);
        let yaw = Q_GOAL[0];
        let expected = (facing * yaw.cos() + side * yaw.sin()) * forward + Vector3::z() * up;
        assert!((tip - expected).norm() < 1e-12, "{tip} vs {expected}");
        // Zero yaw faces the pole.
        let to_pole = -task.arm.base.translation.vector.xy().normalize();
        assert!((facing.xy() - to_pole).norm() < 1e-12);
    }

    #[test]
    fn start_pose_is_the_goal_pose() {
        let Encoding::Dmp { start, goal, .. } = Tetherball::new().encoding() else {
            panic!("DMP")
        };
        assert_eq!(start, goal);
        assert_eq!(start, Q_GOAL.to_vec());
        assert_eq!(
            Tetherball::parse("4").unwrap().encoding().parameter_dim(),
            16
        );
        assert!(Tetherball::parse("1").is_err());
        assert!(Tetherball::parse("x").is_err());
        assert_eq!(
            Tetherball::parse("4,pole").unwrap().spec(),
            "tetherball:4,pole"
        );
        assert_eq!(Tetherball::parse("5").unwrap().spec(), "tetherball");
    }

    /// A ball in contact with the racket of `task` at `q`, moving with `v`, and
    /// the arm moving with `qd`.
    fn touching(task: &Tetherball, q: &[f64]) -> Contact {
        let racket = task.arm.fk(q);
        let face = racket.rotation * Vector3::z();
        let edge = racket.rotation * Vector3::x() * 0.03;
        let ball = racket.translation.vector + edge + face * (BALL.0 - 1e-4);
        let contact = task.contact(q, &ball);
        assert!(contact.gap < 0.0 && (contact.normal - face).norm() < 1e-9);
        contact
    }

    #[test]
    fn contact_impulse_reverses_the_normal_speed_and_balances_momentum() {
        let task = Tetherball::new();
        let q = [0.2, -0.3, 1.4, 0.6];
        let m = mass_matrix(&task.arm, &task.inertia, &q);
        let contact = touching(&task, &q);
        let jac = task.point_jacobian(&q, &contact.point);
        let before_qd = [0.8, -0.4, 0.3, 1.0];
        let before_v = Vector3::new(0.3, -0.2, 0.1) - contact.normal * 1.5;
        let relative = |qd: &[f64], v: &Vector3<f64>| {
            v - Vector3::from_iterator((&jac * DVector::from_column_slice(qd)).iter().copied())
        };
        let kinetic = |qd: &[f64], v: &Vector3<f64>| {
            let qd = DVector::from_column_slice(qd);
            0.5 * BALL.1 * v.norm_squared() + 0.5 * qd.dot(&(&m * &qd))
        };
        for e in [0.0, 0.6, 1.0] {
            let (mut qd, mut v) = (before_qd, before_v);
            let j = task.impulse(&contact, &q, &m, &mut qd, &mut v, e);
            assert!(j > 0.0);
            let (u0, u1) = (relative(&before_qd, &before_v), relative(&qd, &v));
            let n = contact.normal;
            // Newton's restitution law along the normal, no friction along the face.
            assert!((u1.dot(&n) + e * u0.dot(&n)).abs() < 1e-12, "e = {e}");
            let tangent = |u: Vector3<f64>| u - n * u.dot(&n);
            assert!((tangent(u1) - tangent(u0)).norm() < 1e-12);
            // Ball momentum change = impulse along n; the arm gets the opposite
            // impulse through the contact Jacobian: M Δq̇ = −Jᵀ n j.
            assert!(((v - before_v) * BALL.1 - n * j).norm() < 1e-12);
            let dqd = DVector::from_iterator(4, qd.iter().zip(before_qd).map(|(a, b)| a - b));
            let expected = -(jac.transpose() * DVector::from_column_slice(n.as_slice())) * j;
            assert!((&m * dqd - expected).norm() < 1e-10);
            // Kinetic energy: kept at e = 1, lost ½μ(1 − e²)u_n² otherwise.
            let lost = kinetic(&before_qd, &before_v) - kinetic(&qd, &v);
            let mu = j / ((1.0 + e) * -u0.dot(&n));
            let expected_loss = 0.5 * mu * (1.0 - e * e) * u0.dot(&n).powi(2);
            assert!(
                (lost - expected_loss).abs() < 1e-10,
                "e = {e}: {lost} vs {expected_loss}"
            );
        }
        // A separating ball gets no impulse.
        let (mut qd, mut v) = ([0.0; 4], contact.normal);
        assert_eq!(task.impulse(&contact, &q, &m, &mut qd, &mut v, 0.6), 0.0);
        assert_eq!(v, contact.normal);
    }

    #[test]
    fn racket_is_a_disc() {
        let task = Tetherball::new();
        let racket = task.arm.fk(&Q_GOAL);
        let (c, face) = (racket.translation.vector, racket.rotation * Vector3::z());
        let along = racket.rotation * Vector3::x();
        // In front of the face: the gap is the distance to the plane minus the radius.
        let front = task.contact(&Q_GOAL, &(c + along * 0.05 + face * 0.2));
        assert!((front.gap - (0.2 - BALL.0)).abs() < 1e-12);
        // Beyond the rim in the plane: the gap is measured from the rim.
        let beside = task.contact(&Q_GOAL, &(c + along * 0.3));
        assert!((beside.gap - (0.3 - RACKET_RADIUS - BALL.0)).abs() < 1e-12);
        assert!((beside.normal - along).norm() < 1e-12);
    }

    #[test]
    fn player_hits_and_the_hit_changes_the_balls_path() {
        let task = Tetherball::new();
        let mut rng = stream_rng(21, 0);
        let mut hits = 0;
        for _ in 0..20 {
            let c = task.sample_context(&mut rng);
            let plan = task.plan(&c);
            assert!(plan.ik_error < 1e-6, "IK error {}", plan.ik_error);
            let commanded = task.play(&plan);
            let rally = task.rally(&commanded, &c);
            assert!(rally.peak_load <= 1.0);
            assert!(rally.joints.iter().all(|q| task.arm.within_limits(q)));
            if !rally.hit() {
                continue;
            }
            hits += 1;
            // Before the first contact the ball follows the prediction; after it,
            // the racket has pushed it off the predicted path.
            let first = rally.contacts[0];
            let predicted = task.ball_path(&c);
            assert!((rally.ball[first].p - predicted[first]).norm() < 1e-12);
            let after = (first + 50).min(STEPS - 1);
            assert!((rally.ball[after].p - predicted[after]).norm() > 0.01);
            assert!(rally.reward() > 400.0, "{}", rally.reward());
        }
        // The PD loop lags the plan, so the player misses sometimes.
        assert!(hits >= 12, "{hits}/20 hits");
    }

    #[test]
    fn the_arm_lags_its_command_and_honours_its_torque_limits() {
        let task = Tetherball::new();
        let c = [PI / 10.0, FRAC_PI_2 + PI / 12.0, 0.0, 0.7];
        let commanded = task.play(&task.plan(&c));
        let rally = task.rally(&commanded, &c);
        // Tracking error of the racket: millimetres to centimetres, as a PD
        // loop of 4 Hz bandwidth without feed-forward gives.
        let error = commanded
            .iter()
            .zip(&rally.joints)
            .map(|(a, b)| {
                (task.arm.fk(a).translation.vector - task.arm.fk(b).translation.vector).norm()
            })
            .fold(0.0, f64::max);
        assert!((0.005..0.08).contains(&error), "tracking error {error} m");
        // A violent command (a 1.5 rad step on every joint) saturates the motors.
        let step: Vec<Vec<f64>> = (0..STEPS)
            .map(|k| match k < 10 {
                true => Q_GOAL.to_vec(),
                false => Q_GOAL.iter().map(|q| q - 1.5).collect(),
            })
            .collect();
        let jerk = task.rally(&step, &c);
        assert!((jerk.peak_load - 1.0).abs() < 1e-12, "saturated");
        let mean_bound: f64 = TORQUE_LIMITS.iter().sum();
        assert!(jerk.torque <= mean_bound);
    }

    #[test]
    fn demonstrations_are_the_executed_motions_and_their_fits_are_reported() {
        let task = Tetherball::new();
        let demos = task.demonstrations(10, &mut stream_rng(22, 0));
        let fitted = demo_outcomes(&task, &demos);
        let hits = fitted.iter().filter(|o| o.success == Some(true)).count();
        // Replaying an executed path lags it once more, so the fit hits less
        // often than the player; it must still land some hits to start from.
        assert!((1..=10).contains(&hits), "{hits}/10 hits");
        for d in &demos {
            let Motion::Trajectory(t) = &d.motion else {
                panic!()
            };
            assert_eq!(t.len(), STEPS);
            assert_eq!(t[0], Q_GOAL.to_vec());
        }
    }
}
