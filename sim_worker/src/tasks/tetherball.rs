//! Tetherball (the CPS benchmark thesis): a 4-joint BioRob arm, driven by a DMP,
//! hits a ball swinging on a rope around a pole.
//!
//! The demonstrations come from the programmed player of docs/SIM_TASKS.md, which
//! predicts the ball path from a *noisy* estimate of the context (the spec's
//! "optionally noisy" prediction), as a robot's ball tracker would. The noise,
//! [`PREDICTION_NOISE`], is an isotropic Gaussian error of the ball's initial
//! position (σ = 3 cm) and velocity (σ = 10 cm/s) on the rope sphere, mapped to
//! the context angles: σ_θ = σ/L, σ_φ = σ/(L sin θ₀). 3 cm is the depth noise of a
//! Kinect-class sensor a couple of metres from the ball; 10 cm/s is what
//! differencing such positions over a few frames gives. Why it is needed: the
//! 5-basis DMP fit of an exact player's motion is off by up to 0.2 rad per joint
//! and 0.1 s in timing, but the racket still sweeps within 1–5 cm of the slow
//! (≈ 0.2 m/s) ball, so exact demonstrations fitted with 5 kernels hit 40/40 —
//! the spec expects ~60–75 %. With the noisy estimate the player alone hits
//! ≈ 88 % and its 5-basis fit ≈ 68 % (200 contexts); the values were picked in
//! that plausible sensor range so the fit lands inside the spec's range. The
//! player with an exact prediction ([`Tetherball::plan`] on the true context)
//! still hits every time. The hit test is the spec's, read strictly: ball centre
//! within R_hit = 0.05 m of the racket centre at some step (the racket's 0.08 m
//! radius is geometry only).

use std::f64::consts::{FRAC_PI_2, PI};

use nalgebra::{DMatrix, DVector, Isometry3, Translation3, UnitQuaternion, Vector3};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::dynamics::{inverse_dynamics, LinkInertia, GRAVITY};
use crate::sim::kinematics::{dls_pinv, Chain, DhLink};
use crate::sim::pendulum::{BallState, Pendulum};
use crate::sim::trajectory::{smooth_noise, Quintic};
use apprentice_core::primitives::Dmp;

/// Context centres and half ranges (paper): θ₀, φ₀, θ̇₀, φ̇₀.
const CONTEXT: [(&str, f64, f64); 4] = [
    ("theta0", PI / 10.0, PI / 20.0),
    ("phi0", FRAC_PI_2 + PI / 12.0, PI / 12.0),
    ("theta_dot0", 0.0, 0.1),
    ("phi_dot0", 0.7, 0.15),
];
/// Pivot of the rope (m).
const PIVOT: [f64; 3] = [0.0, 0.0, 1.80];
/// Rope length (m).
const ROPE: f64 = 1.0;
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
/// Start posture.
const Q_START: [f64; 4] = [-0.8, -0.2, 0.6, 0.3];
/// DMP goal (paper; 0.5236 as published, not π/6).
#[allow(clippy::approx_constant)]
const Q_GOAL: [f64; 4] = [0.5236, -0.6, 1.2, 0.5];
/// DMP: basis functions (paper), α, α_z (paper; β = α/4).
const DMP_BASIS: usize = 5;
/// Spring gain α.
const DMP_ALPHA: f64 = 25.0;
/// Canonical decay α_z.
const DMP_ALPHA_Z: f64 = 0.5;
/// Hit radius: ball centre within this of the racket centre (paper).
const HIT_RADIUS: f64 = 0.05;
/// Hit bonus (paper).
const HIT_BONUS: f64 = 500.0;
/// Distance penalty scale: p1 = 100(1 − exp(d²)) (paper).
const DISTANCE_SCALE: f64 = 100.0;
/// The player hits at the closest approach to the shoulder within this window (s).
const HIT_WINDOW: (f64, f64) = (0.5, 1.6);
/// Racket speed along the azimuthal tangent at the hit (m/s).
const HIT_SPEED: f64 = 1.0;
/// Racket pitch below the horizontal (rad) held by the IK null-space term; the
/// last link's angle from the vertical is the sum of the three pitch joints.
const RACKET_PITCH: f64 = 0.3;
/// Player IK: damping, iterations, null-space gain.
const PLAYER_IK: (f64, usize, f64) = (0.02, 300, 0.5);
/// The player's estimate of the ball's initial state: position σ (m) and velocity
/// σ (m/s), isotropic on the rope sphere (see the module documentation).
const PREDICTION_NOISE: (f64, f64) = (0.03, 0.1);
/// Joint tracking noise of an episode: kernel width (steps), deviation (rad).
const TRACKING_NOISE: (f64, f64) = (50.0, 1e-3);

/// The tetherball task.
#[derive(Debug, Clone, PartialEq)]
pub struct Tetherball {
    arm: Chain,
    inertia: Vec<LinkInertia>,
    pendulum: Pendulum,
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

/// Reward parts of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Score {
    /// Minimum ball–racket centre distance (m).
    pub distance: f64,
    /// Mean over time of Σ_j |τ_j| (N m).
    pub torque: f64,
}

impl Score {
    /// Whether the racket hit the ball.
    pub fn hit(&self) -> bool {
        self.distance <= HIT_RADIUS
    }

    /// p1 + p2 + p3 (paper).
    pub fn reward(&self) -> f64 {
        let p1 = DISTANCE_SCALE * (1.0 - (self.distance * self.distance).exp());
        let p3 = if self.hit() { HIT_BONUS } else { 0.0 };
        p1 - self.torque + p3
    }
}

impl Tetherball {
    /// The task: the arm on its shoulder mount, the ball on its rope.
    pub fn new() -> Self {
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
        let inertia = MASSES
            .iter()
            .zip(lengths)
            .map(|(m, a)| LinkInertia::rod(*m, a))
            .collect();
        Self {
            arm,
            inertia,
            pendulum: Pendulum::new(ROPE),
        }
    }

    /// Ball path in world coordinates, one position per motion step.
    pub fn ball_path(&self, context: &[f64]) -> Vec<Vector3<f64>> {
        let start: BallState = self
            .pendulum
            .from_spherical(context[0], context[1], context[2], context[3]);
        let pivot = Vector3::from(PIVOT);
        self.pendulum
            .simulate(start, DT, STEPS - 1)
            .iter()
            .map(|s| pivot + s.p)
            .collect()
    }

    /// The programmed player's plan from an exact prediction of the ball.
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
        let mut q = Q_START.to_vec();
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

    /// The player's noisy estimate of `context`: Gaussian errors of the ball's
    /// initial position and velocity ([`PREDICTION_NOISE`]), tangent to the rope
    /// sphere, as errors of θ₀, φ₀, θ̇₀ and φ̇₀.
    pub fn estimate(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Vec<f64> {
        use rand::Rng;
        let (position, velocity) = PREDICTION_NOISE;
        let ring = ROPE * context[0].sin();
        let scales = [
            position / ROPE,
            position / ring,
            velocity / ROPE,
            velocity / ring,
        ];
        context
            .iter()
            .zip(scales)
            .map(|(c, s)| c + s * rng.sample::<f64, _>(StandardNormal))
            .collect()
    }

    /// The plan as two quintic joint segments (start → hit → goal), sampled.
    pub fn play(&self, plan: &HitPlan) -> Vec<Vec<f64>> {
        let total = (STEPS - 1) as f64 * DT;
        let segments: Vec<(Quintic, Quintic)> = (0..4)
            .map(|j| {
                let first = Quintic::new(
                    Q_START[j],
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

    /// Distance and torque of a joint path against the ball of `context`.
    pub fn score(&self, joints: &[Vec<f64>], context: &[f64]) -> Score {
        let ball = self.ball_path(context);
        let distance = joints
            .iter()
            .zip(&ball)
            .map(|(q, b)| (self.arm.fk(q).translation.vector - b).norm())
            .fold(f64::INFINITY, f64::min);
        let n = joints.len();
        let gravity = self.arm.base.rotation.inverse() * Vector3::new(0.0, 0.0, -GRAVITY);
        let mut total = 0.0;
        for k in 0..n {
            let (lo, hi) = (k.saturating_sub(1), (k + 1).min(n - 1));
            let span = (hi - lo) as f64 * DT;
            let qd: Vec<f64> = (0..4)
                .map(|j| (joints[hi][j] - joints[lo][j]) / span)
                .collect();
            let qdd: Vec<f64> = match k == 0 || k == n - 1 {
                true => vec![0.0; 4],
                false => (0..4)
                    .map(|j| (joints[k + 1][j] - 2.0 * joints[k][j] + joints[k - 1][j]) / (DT * DT))
                    .collect(),
            };
            let tau = inverse_dynamics(&self.arm, &self.inertia, &joints[k], &qd, &qdd, gravity);
            total += tau.iter().map(|t| t.abs()).sum::<f64>();
        }
        Score {
            distance,
            torque: total / n as f64,
        }
    }

    /// The DMP of the task.
    fn dmp() -> Dmp {
        Dmp {
            n_basis: DMP_BASIS,
            alpha: DMP_ALPHA,
            beta: DMP_ALPHA / 4.0,
            alpha_z: DMP_ALPHA_Z,
            scale_amplitude: false,
        }
    }
}

impl TaskModel for Tetherball {
    fn spec(&self) -> String {
        "tetherball".into()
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
            dmp: Self::dmp(),
            steps: STEPS,
            dt: DT,
            start: Q_START.to_vec(),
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

    /// The programmed player's motions, planned from a noisy estimate of the
    /// context ([`Tetherball::estimate`]), uploaded as trajectories with the true
    /// context.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|_| {
                let context = self.sample_context(rng);
                let estimate = self.estimate(&context, rng);
                Demo {
                    motion: Motion::Trajectory(self.play(&self.plan(&estimate))),
                    context,
                    label: "programmed-player".into(),
                    image: None,
                }
            })
            .collect()
    }

    /// The arm tracks the motion kinematically (joint limits, smooth tracking
    /// noise); torques from inverse dynamics along it; `success` = hit.
    fn simulate(&self, motion: &Motion, context: &[f64], rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("tetherball is DMP-encoded")
        };
        let noise: Vec<Vec<f64>> = (0..4)
            .map(|_| smooth_noise(rng, path.len(), TRACKING_NOISE.0, TRACKING_NOISE.1))
            .collect();
        let joints: Vec<Vec<f64>> = path
            .iter()
            .enumerate()
            .map(|(k, row)| {
                let mut q: Vec<f64> = row.iter().zip(&noise).map(|(v, n)| v + n[k]).collect();
                self.arm.clamp(&mut q);
                q
            })
            .collect();
        let score = self.score(&joints, context);
        Outcome {
            reward: score.reward(),
            success: Some(score.hit()),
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
    fn programmed_player_hits_every_time_with_exact_prediction() {
        let task = Tetherball::new();
        let mut rng = stream_rng(21, 0);
        for _ in 0..20 {
            let c = task.sample_context(&mut rng);
            let plan = task.plan(&c);
            assert!(plan.ik_error < 1e-6, "IK error {}", plan.ik_error);
            assert!(plan.time >= HIT_WINDOW.0 && plan.time <= HIT_WINDOW.1);
            let joints = task.play(&plan);
            assert!(joints.iter().all(|q| task.arm.within_limits(q)), "limits");
            let score = task.score(&joints, &c);
            assert!(score.hit(), "missed by {} m", score.distance);
            assert!(score.reward() > 400.0, "{}", score.reward());
        }
    }

    #[test]
    fn five_basis_dmp_fit_of_the_demonstrations_hits_as_often_as_the_spec_expects() {
        let task = Tetherball::new();
        let demos = task.demonstrations(40, &mut stream_rng(22, 0));
        let hits = demo_outcomes(&task, &demos)
            .iter()
            .filter(|o| o.success == Some(true))
            .count();
        // The spec expects ~60–75 %; 40 contexts give a standard error of ~7 points.
        assert!((22..=32).contains(&hits), "{hits}/40 hits");
        // The misses come from the player's noisy prediction: the same contexts
        // planned exactly and fitted with 5 kernels hit (nearly) every time.
        let enc = task.encoding();
        let exact = demos
            .iter()
            .filter(|d| {
                let motion = Motion::Trajectory(task.play(&task.plan(&d.context)));
                let outcome = task.episode(&enc.encode(&motion), None, &d.context, 0);
                outcome.success == Some(true)
            })
            .count();
        assert!(exact >= 38, "{exact}/40 hits with exact prediction");
    }

    #[test]
    fn the_players_estimate_is_seeded_and_has_the_documented_spread() {
        let task = Tetherball::new();
        let c = [PI / 10.0, FRAC_PI_2 + PI / 12.0, 0.0, 0.7];
        let mut rng = stream_rng(23, 0);
        let n = 2000;
        let errors: Vec<Vec<f64>> = (0..n)
            .map(|_| {
                let e = task.estimate(&c, &mut rng);
                e.iter().zip(&c).map(|(a, b)| a - b).collect()
            })
            .collect();
        let ring = ROPE * c[0].sin();
        let expected = [
            PREDICTION_NOISE.0 / ROPE,
            PREDICTION_NOISE.0 / ring,
            PREDICTION_NOISE.1 / ROPE,
            PREDICTION_NOISE.1 / ring,
        ];
        for (j, want) in expected.iter().enumerate() {
            let rms = (errors.iter().map(|e| e[j] * e[j]).sum::<f64>() / n as f64).sqrt();
            assert!((rms / want - 1.0).abs() < 0.1, "dim {j}: {rms} vs {want}");
        }
        let again = task.estimate(&c, &mut stream_rng(23, 0));
        let first: Vec<f64> = errors[0].iter().zip(&c).map(|(e, b)| e + b).collect();
        assert_eq!(again, first);
    }
}
