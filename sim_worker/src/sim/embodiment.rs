//! Paired motions of a human and two robots, after the thesis' shared-GPLVM
//! data (its chapter on human-to-robot transfer): 16 key bimanual poses,
//! quintic Hermite motions between them (zero velocity and acceleration at
//! both ends) sampled at 40 Hz, the human going back and forth 3 times.
//!
//! * **Human** upper body: 2 arms × 9 DoF (shoulder, elbow and wrist, 3
//!   rotations each, as a motion-capture suit reports them), arm pointing down
//!   at zero. The shoulder's three rotations and the elbow's flexion place the
//!   elbow and the wrist; the elbow's other two rotations twist the forearm
//!   and the wrist's three rotate the hand.
//! * **Robots**: 2 arms × 7 revolute joints (shoulder pitch, roll, yaw; elbow;
//!   forearm yaw; wrist pitch, roll), two models with different link lengths
//!   and joint limits ([`Robot::tall`], WALK-MAN-like; [`Robot::compact`],
//!   COMAN-like). A robot's joint targets come from the human's *clean* motion:
//!   its elbow and wrist positions relative to the shoulder, scaled by the
//!   ratio of arm lengths, reached by damped-least-squares IK over the four
//!   arm joints (from the rest posture, with a weak pull to it, so a target is
//!   a function of the pose and not of the path to it); forearm yaw and wrist
//!   copy the human's forearm twist and wrist flexion, clamped to the limits.
//! * The recorded human motion is the clean motion plus what a demonstrator
//!   and a suit add: a smooth per-leg deviation (σ [`HUMAN_DEVIATION`] rad,
//!   vanishing at the key poses) and white sensor noise (σ [`HUMAN_NOISE`] rad).
//!
//! As the thesis: training motions start at the neutral pose (pose 0) and go
//! to each other pose and back; test motions join two non-neutral poses.

use nalgebra::{DMatrix, DVector, Rotation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use super::trajectory::{smooth_noise, Quintic};

/// Recording rate (Hz).
pub const RATE_HZ: f64 = 40.0;
/// Duration of one motion between two key poses (s).
pub const LEG_SECONDS: f64 = 1.5;
/// Back-and-forth repetitions of every motion.
pub const REPETITIONS: usize = 3;
/// Joints of a human arm.
pub const HUMAN_ARM_DOF: usize = 9;
/// Joints of a robot arm.
pub const ROBOT_ARM_DOF: usize = 7;
/// Smooth deviation of the human from the clean motion (rad).
pub const HUMAN_DEVIATION: f64 = 0.08;
/// Sensor noise of the human recording (rad).
pub const HUMAN_NOISE: f64 = 0.02;

/// Iterations of the IK of one frame.
const IK_ITERS: usize = 100;
/// Weight μ of the IK's pull to the rest posture (m² per rad²).
const POSTURE_WEIGHT: f64 = 1e-3;

/// A human arm's lengths (m): upper arm and forearm.
const HUMAN_ARM: (f64, f64) = (0.30, 0.27);

/// The 4 arm angles (shoulder pitch, roll, yaw; elbow flexion) of the
/// per-arm key poses; pose 0 is neutral. Bimanual poses pair them (see [`key_pose`]).
const ARM_POSES: [[f64; 4]; 16] = [
    [0.0, 0.10, 0.0, 0.20],
    [-1.50, 0.10, 0.0, 0.10],
    [-1.50, 0.20, 0.30, 1.40],
    [-0.60, 1.30, 0.0, 0.20],
    [-0.30, 1.40, -0.50, 1.60],
    [-2.60, 0.30, 0.0, 0.20],
    [-2.20, 0.60, 0.40, 1.20],
    [-0.90, 0.30, 0.60, 2.00],
    [0.40, 0.30, 0.0, 0.80],
    [-1.10, 0.90, -0.30, 0.60],
    [-1.80, 1.00, 0.20, 0.40],
    [-0.50, 0.20, -0.60, 1.90],
    [-1.20, 0.10, 0.90, 1.00],
    [-2.00, 1.20, -0.20, 0.90],
    [-0.20, 0.70, 0.30, 1.20],
    [-1.60, 0.50, -0.70, 1.70],
];

/// The bimanual key pose `k` (0..16): 18 human joint values, right arm then left.
/// The right arm takes arm pose k; the left arm the same (symmetric gestures)
/// for even k and arm pose (k + 5) mod 15 + 1 for odd k (asymmetric ones).
pub fn key_pose(k: usize) -> Vec<f64> {
    let left = if k.is_multiple_of(2) {
        k
    } else {
        (k + 5) % 15 + 1
    };
    let mut pose = Vec::with_capacity(2 * HUMAN_ARM_DOF);
    for (arm, index) in [(0, k), (1, left)] {
        let [pitch, roll, yaw, elbow] = ARM_POSES[index];
        // Forearm twist, carrying angle, wrist: small motions tied to the pose.
        let twist = 0.4 * yaw - 0.2 * elbow;
        let carry = 0.05 + 0.05 * elbow;
        let wrist = [0.3 * roll - 0.1, 0.2 * elbow, 0.15 * pitch];
        let sign = if arm == 0 { 1.0 } else { -1.0 };
        pose.extend([pitch, sign * roll, sign * yaw, elbow, sign * twist, carry]);
        pose.extend([wrist[0], sign * wrist[1], wrist[2]]);
    }
    pose
}

/// Elbow and wrist positions (shoulder frame) of a 9-DoF human arm.
pub fn human_arm_points(q: &[f64]) -> (Vector3<f64>, Vector3<f64>) {
    arm_points(q[0], q[1], q[2], q[3], HUMAN_ARM)
}

/// Elbow and wrist of a shoulder (pitch about y, roll about x, yaw about z) and
/// an elbow flexion about the upper arm's y, for links `(upper, fore)`.
fn arm_points(
    pitch: f64,
    roll: f64,
    yaw: f64,
    elbow: f64,
    links: (f64, f64),
) -> (Vector3<f64>, Vector3<f64>) {
    let shoulder = Rotation3::from_axis_angle(&Vector3::y_axis(), pitch)
        * Rotation3::from_axis_angle(&Vector3::x_axis(), roll)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
    let down = Vector3::new(0.0, 0.0, -1.0);
    let e = shoulder * (down * links.0);
    let fore = shoulder * Rotation3::from_axis_angle(&Vector3::y_axis(), -elbow);
    (e, e + fore * (down * links.1))
}

/// A robot model: link lengths and joint limits of its 7-DoF arms.
#[derive(Debug, Clone, PartialEq)]
pub struct Robot {
    /// Name, as the data files use it.
    pub name: &'static str,
    /// Upper arm and forearm lengths (m).
    pub links: (f64, f64),
    /// (lower, upper) limits of the 7 joints of the right arm (rad); the left
    /// arm's roll, yaw, forearm yaw and wrist roll limits are mirrored.
    pub limits: [(f64, f64); ROBOT_ARM_DOF],
}

impl Robot {
    /// A human-scale robot with wide joint ranges (WALK-MAN-like).
    pub fn tall() -> Robot {
        Robot {
            name: "tall",
            links: (0.31, 0.30),
            limits: [
                (-3.0, 1.0),
                (-0.3, 1.7),
                (-1.6, 1.6),
                (0.0, 2.4),
                (-1.6, 1.6),
                (-1.0, 1.0),
                (-0.8, 0.8),
            ],
        }
    }

    /// A smaller robot with narrower joint ranges (COMAN-like).
    pub fn compact() -> Robot {
        Robot {
            name: "compact",
            links: (0.18, 0.20),
            limits: [
                (-2.4, 0.6),
                (0.0, 1.2),
                (-0.9, 0.9),
                (0.0, 1.8),
                (-1.2, 1.2),
                (-0.6, 0.6),
                (-0.5, 0.5),
            ],
        }
    }

    /// Joint targets (7) of one arm from the human arm's 9 values, warm-started
    /// at `previous` (7 values). `sign` is +1 for the right arm, −1 for the left.
    pub fn arm_targets(&self, human: &[f64], previous: &[f64], sign: f64) -> Vec<f64> {
        let limit = |j: usize| {
            let (lo, hi) = self.limits[j];
            let mirrored = sign < 0.0 && matches!(j, 1 | 2 | 4 | 6);
            if mirrored {
                (-hi, -lo)
            } else {
                (lo, hi)
            }
        };
        let human_length = HUMAN_ARM.0 + HUMAN_ARM.1;
        let scale = (self.links.0 + self.links.1) / human_length;
        let (he, hw) = human_arm_points(human);
        let target: Vec<f64> = (he * scale)
            .iter()
            .chain((hw * scale).iter())
            .copied()
            .collect();
        let target = DVector::from_vec(target);
        let points = |q: &[f64]| {
            let (e, w) = arm_points(q[0], q[1], q[2], q[3], self.links);
            DVector::from_iterator(6, e.iter().chain(w.iter()).copied())
        };
        let rest = &self.rest()[if sign < 0.0 { ROBOT_ARM_DOF } else { 0 }..];
        let mut q: Vec<f64> = previous[..4].to_vec();
        // Damped least squares with a finite-difference Jacobian (6 × 4).
        for _ in 0..IK_ITERS {
            let error = &target - points(&q);
            if error.norm() < 1e-6 {
                break;
            }
            let h = 1e-6;
            let base = points(&q);
            let jac = DMatrix::from_fn(6, 4, |r, c| {
                let mut dq = q.clone();
                dq[c] += h;
                (points(&dq)[r] - base[r]) / h
            });
            // min ‖J Δq − e‖² + μ‖q + Δq − q_rest‖²: the posture term makes the
            // solution unique where the targets leave a joint free (the
            // shoulder yaw of a straight arm), so targets do not depend on the path.
            let jtj = jac.transpose() * &jac + DMatrix::identity(4, 4) * POSTURE_WEIGHT;
            let Some(inv) = jtj.try_inverse() else { break };
            let pull = DVector::from_iterator(4, (0..4).map(|j| rest[j] - q[j]));
            let step = inv * (jac.transpose() * error + pull * POSTURE_WEIGHT);
            // Converged, or at the least-squares point of an unreachable target.
            if step.norm() < 1e-7 {
                break;
            }
            for (j, s) in step.iter().enumerate() {
                let (lo, hi) = limit(j);
                q[j] = (q[j] + s.clamp(-0.3, 0.3)).clamp(lo, hi);
            }
        }
        // Forearm yaw from the twist, wrist pitch and roll from the human's wrist.
        for (j, value) in [(4, human[4]), (5, human[6]), (6, human[7])] {
            let (lo, hi) = limit(j);
            q.push(value.clamp(lo, hi));
        }
        q
    }

    /// The robot's 14 joint targets of a human pose (18 values).
    pub fn targets(&self, human: &[f64], previous: &[f64]) -> Vec<f64> {
        let mut out = self.arm_targets(&human[..HUMAN_ARM_DOF], &previous[..ROBOT_ARM_DOF], 1.0);
        out.extend(self.arm_targets(&human[HUMAN_ARM_DOF..], &previous[ROBOT_ARM_DOF..], -1.0));
        out
    }

    /// The robot's rest posture: mid-range shoulder and elbow, zero elsewhere.
    fn rest(&self) -> Vec<f64> {
        let arm = [0.0, 0.2, 0.0, 0.3, 0.0, 0.0, 0.0];
        let mut q = arm.to_vec();
        q.extend(
            arm.iter()
                .enumerate()
                .map(|(j, v)| if matches!(j, 1 | 2 | 4 | 6) { -v } else { *v }),
        );
        q
    }
}

/// One recorded motion: paired frames at 40 Hz.
#[derive(Debug, Clone, PartialEq)]
pub struct Motion {
    /// The key poses it goes between.
    pub poses: (usize, usize),
    /// Recorded human joint values, 18 per frame.
    pub human: Vec<Vec<f64>>,
    /// Each robot's joint targets, 14 per frame, in the order of the robots.
    pub robots: Vec<Vec<Vec<f64>>>,
}

/// The clean human motion from key pose `a` to `b` and back, `REPETITIONS` times.
fn clean_motion(a: usize, b: usize) -> Vec<Vec<f64>> {
    let (pa, pb) = (key_pose(a), key_pose(b));
    let steps = (LEG_SECONDS * RATE_HZ).round() as usize;
    let mut frames = Vec::new();
    for leg in 0..2 * REPETITIONS {
        let (from, to) = if leg.is_multiple_of(2) {
            (&pa, &pb)
        } else {
            (&pb, &pa)
        };
        let segments: Vec<Quintic> = from
            .iter()
            .zip(to)
            .map(|(x0, x1)| Quintic::new(*x0, 0.0, 0.0, *x1, 0.0, 0.0, LEG_SECONDS))
            .collect();
        // Every leg but the first starts at the previous leg's last frame.
        let first = usize::from(leg > 0);
        for j in first..=steps {
            let t = j as f64 / RATE_HZ;
            frames.push(segments.iter().map(|s| s.position(t)).collect());
        }
    }
    frames
}

/// The recorded motion from `a` to `b` (and back) for `robots`: robot targets
/// from the clean human motion, the human recording with its deviation and
/// noise drawn from `rng`.
pub fn record(a: usize, b: usize, robots: &[Robot], rng: &mut ChaCha8Rng) -> Motion {
    let clean = clean_motion(a, b);
    let robot_frames = robots
        .iter()
        .map(|robot| {
            // Every frame's IK starts at the rest posture: the targets are a
            // function of the human pose, not of the path to it.
            let rest = robot.rest();
            clean
                .iter()
                .map(|frame| robot.targets(frame, &rest))
                .collect()
        })
        .collect();
    let steps = (LEG_SECONDS * RATE_HZ).round() as usize;
    let dof = 2 * HUMAN_ARM_DOF;
    // A smooth deviation per leg and joint, vanishing at the key poses.
    let mut deviation = vec![vec![0.0; dof]; clean.len()];
    for leg in 0..2 * REPETITIONS {
        let start = if leg == 0 { 0 } else { leg * steps };
        for d in 0..dof {
            let bump = smooth_noise(rng, steps + 1, 8.0, HUMAN_DEVIATION);
            for (j, v) in bump.iter().enumerate() {
                if let Some(row) = deviation.get_mut(start + j) {
                    row[d] = *v;
                }
            }
        }
    }
    let human = clean
        .iter()
        .zip(&deviation)
        .map(|(frame, dev)| {
            frame
                .iter()
                .zip(dev)
                .map(|(x, e)| x + e + HUMAN_NOISE * rng.sample::<f64, _>(StandardNormal))
                .collect()
        })
        .collect();
    Motion {
        poses: (a, b),
        human,
        robots: robot_frames,
    }
}

/// Paired frames of the protocol: `train` (motions from the neutral pose to
/// each other pose, every `stride`-th frame from a random phase) and `test`
/// (motions between non-neutral poses 1↔2, 3↔4, …, 15↔1, every
/// `test_stride`-th frame), recorded with `seed`.
#[derive(Debug, Clone, PartialEq)]
pub struct PairedData {
    /// Training frames.
    pub train: Frames,
    /// Test frames.
    pub test: Frames,
}

/// Paired frames: human rows and each robot's rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frames {
    /// Human joint values, 18 per frame.
    pub human: Vec<Vec<f64>>,
    /// Each robot's joint targets, 14 per frame.
    pub robots: Vec<Vec<Vec<f64>>>,
}

impl Frames {
    fn push(&mut self, motion: &Motion, stride: usize, phase: usize) {
        if self.robots.is_empty() {
            self.robots = vec![Vec::new(); motion.robots.len()];
        }
        for j in (phase..motion.human.len()).step_by(stride) {
            self.human.push(motion.human[j].clone());
            for (out, frames) in self.robots.iter_mut().zip(&motion.robots) {
                out.push(frames[j].clone());
            }
        }
    }
}

/// The paired training and test data of the protocol (see [`PairedData`]).
pub fn paired_data(robots: &[Robot], stride: usize, test_stride: usize, seed: u64) -> PairedData {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut train = Frames::default();
    for b in 1..16 {
        let motion = record(0, b, robots, &mut rng);
        let phase = rng.random_range(0..stride);
        train.push(&motion, stride, phase);
    }
    let mut test = Frames::default();
    for a in (1..16).step_by(2) {
        let b = if a == 15 { 1 } else { a + 1 };
        let motion = record(a, b, robots, &mut rng);
        test.push(&motion, test_stride, 0);
    }
    PairedData { train, test }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robots_reach_the_scaled_human_elbow_and_wrist_within_their_limits() {
        for robot in [Robot::tall(), Robot::compact()] {
            let mut previous = robot.rest();
            for k in 0..16 {
                let human = key_pose(k);
                let q = robot.targets(&human, &previous);
                assert_eq!(q.len(), 2 * ROBOT_ARM_DOF);
                let (he, hw) = human_arm_points(&human[..9]);
                let scale = (robot.links.0 + robot.links.1) / (HUMAN_ARM.0 + HUMAN_ARM.1);
                let (re, rw) = arm_points(q[0], q[1], q[2], q[3], robot.links);
                let miss = (re - he * scale).norm().max((rw - hw * scale).norm());
                // Reached up to the mismatch of the link ratios, unless a limit binds.
                let at_limit = (0..4).any(|j| {
                    let (lo, hi) = robot.limits[j];
                    (q[j] - lo).abs() < 1e-9 || (q[j] - hi).abs() < 1e-9
                });
                assert!(
                    miss < 0.05 || at_limit,
                    "{} pose {k}: miss {miss}",
                    robot.name
                );
                for (j, v) in q[..7].iter().enumerate() {
                    let (lo, hi) = robot.limits[j];
                    assert!(
                        *v >= lo - 1e-12 && *v <= hi + 1e-12,
                        "{} joint {j}",
                        robot.name
                    );
                }
                previous = q;
            }
        }
    }

    #[test]
    fn motions_are_quintic_at_40_hz_and_go_back_and_forth() {
        let clean = clean_motion(0, 3);
        let steps = (LEG_SECONDS * RATE_HZ) as usize;
        assert_eq!(clean.len(), 2 * REPETITIONS * steps + 1);
        let close = |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-9);
        assert!(close(&clean[0], &key_pose(0)));
        assert!(close(&clean[steps], &key_pose(3)));
        assert!(close(&clean[2 * steps], &key_pose(0)));
        // Zero velocity at the key poses: the first step moves very little.
        let first = (clean[1][0] - clean[0][0]).abs();
        let middle = (clean[steps / 2 + 1][0] - clean[steps / 2][0]).abs();
        assert!(first < 0.01 * middle, "{first} vs {middle}");
    }

    #[test]
    fn paired_data_is_deterministic_per_seed_and_differs_between_seeds() {
        let robots = [Robot::tall(), Robot::compact()];
        let a = paired_data(&robots, 20, 20, 1);
        assert_eq!(a, paired_data(&robots, 20, 20, 1));
        assert_ne!(a.train.human, paired_data(&robots, 20, 20, 2).train.human);
        assert_eq!(a.train.human.len(), a.train.robots[1].len());
        assert_eq!(a.train.human[0].len(), 18);
        assert_eq!(a.test.robots[0][0].len(), 14);
        // The robots differ: the compact robot's limits bind where the tall one's do not.
        assert_ne!(a.train.robots[0], a.train.robots[1]);
    }
}
