//! Shoe fitting (c-GPLVM paper, 7-DoF WAM, joint space): bring the shoe to an
//! approach pose 12 cm in front of the leg, then slide it on.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::kinematics::{wam, Chain, DlsOptions};
use crate::sim::trajectory::min_jerk_blend;
use apprentice_core::primitives::Promp;

/// Leg position ranges (ours).
const POS_X: (f64, f64) = (0.55, 0.75);
/// Leg y range.
const POS_Y: (f64, f64) = (-0.15, 0.15);
/// Leg z range.
const POS_Z: (f64, f64) = (-0.30, -0.15);
/// Half range of the leg's yaw about z (rad).
const YAW: f64 = 0.5;
/// Half range of the leg's pitch around π/2 about y (rad).
const PITCH: f64 = 0.35;
/// Approach distance back along the shoe axis (m).
const APPROACH: f64 = 0.12;
/// Steps of a motion (paper) and time step (ours).
const STEPS: usize = 50;
/// Time step (s).
const DT: f64 = 0.1;
/// The step at which the approach pose is imposed (ours: 70 % of the motion).
const APPROACH_STEP: usize = 35;
/// ProMP kernels per joint (paper: 15 × 7 = 105 parameters).
const BASIS: usize = 15;
/// The arm's start posture (ours).
const Q_START: [f64; 7] = [0.0, 0.3, 0.0, 1.6, 0.0, 0.5, 0.0];
/// Preferred postures of the two instructors: elbow in, elbow out.
const Q_PREF: [[f64; 7]; 2] = [
    [0.0, 0.3, 0.0, 1.6, 0.0, 0.5, 0.0],
    [0.0, 0.3, 1.2, 1.6, -1.2, 0.5, 0.0],
];
/// Demonstrator's two-stage DLS: damping and iterations of stage 1 (with the
/// null-space pull of the given gain) and of stage 2.
const STAGE1: (f64, usize, f64) = (0.1, 10, 0.5);
/// Stage 2 damping and iterations.
const STAGE2: (f64, usize) = (0.01, 20);
/// IK tolerance for accepting a context (6-D pose error).
const ACCEPT_TOL: f64 = 1e-4;
/// An instructor declines a leg pose whose demonstration ends farther than this
/// from the goal (m).
const DEMO_ACCEPT: f64 = 0.01;
/// Success: −log10(−R) above this (paper).
const SUCCESS_LOG: f64 = 1.5;
/// Joint tracking noise of an episode: uniform ± per joint and step (rad).
const TRACKING_NOISE: f64 = 2e-4;

/// The shoe-fitting task.
#[derive(Debug, Clone, PartialEq)]
pub struct Shoe {
    arm: Chain,
}

impl Default for Shoe {
    fn default() -> Self {
        Self::new()
    }
}

/// Goal pose of a context `[x, y, z, qw, qx, qy, qz]`.
fn goal_pose(c: &[f64]) -> Isometry3<f64> {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(c[3], c[4], c[5], c[6]));
    Isometry3::from_parts(Translation3::new(c[0], c[1], c[2]), q)
}

/// The approach pose: the goal moved back along its z (shoe) axis.
fn approach_pose(goal: &Isometry3<f64>) -> Isometry3<f64> {
    let back = goal.rotation * Vector3::new(0.0, 0.0, -APPROACH);
    Isometry3::from_parts(
        Translation3::from(goal.translation.vector + back),
        goal.rotation,
    )
}

/// Squared 7-D pose distance: position² + quaternion² (sign-aligned).
fn pose_distance2(a: &Isometry3<f64>, b: &Isometry3<f64>) -> f64 {
    let dp = (a.translation.vector - b.translation.vector).norm_squared();
    let (qa, qb) = (a.rotation.coords, b.rotation.coords);
    dp + (qa - qb).norm_squared().min((qa + qb).norm_squared())
}

impl Shoe {
    /// The task on the WAM.
    pub fn new() -> Self {
        Self { arm: wam() }
    }

    /// One demonstrator IK step: DLS with the null-space pull to `pref`, then a
    /// refinement, warm-started at `q`.
    fn track_step(&self, target: &Isometry3<f64>, q: &[f64], pref: &[f64]) -> Vec<f64> {
        let stage1 = DlsOptions {
            posture: Some((pref.to_vec(), STAGE1.2)),
            tolerance: 0.0,
            ..DlsOptions::new(STAGE1.0, STAGE1.1)
        };
        let q1 = self.arm.ik_pose(target, q, &stage1).q;
        self.arm
            .ik_pose(target, &q1, &DlsOptions::new(STAGE2.0, STAGE2.1))
            .q
    }

    /// Whether the goal and approach poses of a context are reachable from the start.
    fn reachable(&self, c: &[f64]) -> bool {
        let goal = goal_pose(c);
        let opts = DlsOptions::new(0.02, 400);
        [approach_pose(&goal), goal].iter().all(|pose| {
            let sol = self.arm.ik_pose(
                pose,
                &Q_START,
                &DlsOptions {
                    tolerance: ACCEPT_TOL,
                    ..opts.clone()
                },
            );
            sol.converged
        })
    }

    /// The demonstrator's joint path for context `c` and instructor `style`.
    pub fn demonstrate(&self, c: &[f64], style: usize) -> Vec<Vec<f64>> {
        let goal = goal_pose(c);
        let approach = approach_pose(&goal);
        let start = self.arm.fk(&Q_START);
        let mut q = Q_START.to_vec();
        let mut path = Vec::with_capacity(STEPS);
        for j in 0..STEPS {
            let target = match j <= APPROACH_STEP {
                true => interpolate(&start, &approach, j as f64 / APPROACH_STEP as f64),
                false => {
                    let s = (j - APPROACH_STEP) as f64 / (STEPS - 1 - APPROACH_STEP) as f64;
                    interpolate(&approach, &goal, s)
                }
            };
            q = self.track_step(&target, &q, &Q_PREF[style]);
            path.push(q.clone());
        }
        path
    }
}

/// Minimum-jerk position blend and slerp between two poses.
fn interpolate(a: &Isometry3<f64>, b: &Isometry3<f64>, s: f64) -> Isometry3<f64> {
    let t = min_jerk_blend(s);
    let p = a.translation.vector.lerp(&b.translation.vector, t);
    Isometry3::from_parts(Translation3::from(p), a.rotation.slerp(&b.rotation, t))
}

impl TaskModel for Shoe {
    fn spec(&self) -> String {
        "shoe".into()
    }

    /// 40 (c-GPLVM paper).
    fn default_demonstrations(&self) -> usize {
        40
    }

    fn context(&self) -> Vec<ContextDim> {
        vec![
            ContextDim {
                name: "leg_x",
                lower: POS_X.0,
                upper: POS_X.1,
            },
            ContextDim {
                name: "leg_y",
                lower: POS_Y.0,
                upper: POS_Y.1,
            },
            ContextDim {
                name: "leg_z",
                lower: POS_Z.0,
                upper: POS_Z.1,
            },
            ContextDim {
                name: "leg_qw",
                lower: 0.0,
                upper: 1.0,
            },
            ContextDim {
                name: "leg_qx",
                lower: -1.0,
                upper: 1.0,
            },
            ContextDim {
                name: "leg_qy",
                lower: -1.0,
                upper: 1.0,
            },
            ContextDim {
                name: "leg_qz",
                lower: -1.0,
                upper: 1.0,
            },
        ]
    }

    fn encoding(&self) -> Encoding {
        Encoding::Promp {
            promp: Promp { n_basis: BASIS },
            dof: 7,
            steps: STEPS,
            dt: DT,
        }
    }

    /// Position uniform in the box, orientation R_z(U(±0.5)) R_y(π/2 + U(±0.35)),
    /// quaternion with w ≥ 0; rejects poses whose goal or approach IK fails.
    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        loop {
            let yaw = rng.random_range(-YAW..=YAW);
            let pitch = std::f64::consts::FRAC_PI_2 + rng.random_range(-PITCH..=PITCH);
            let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
                * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), pitch);
            let q = match r.w < 0.0 {
                true => -r.into_inner(),
                false => r.into_inner(),
            };
            let c = vec![
                rng.random_range(POS_X.0..=POS_X.1),
                rng.random_range(POS_Y.0..=POS_Y.1),
                rng.random_range(POS_Z.0..=POS_Z.1),
                q.w,
                q.i,
                q.j,
                q.k,
            ];
            if self.reachable(&c) {
                return c;
            }
        }
    }

    /// Alternating instructors "elbow in" and "elbow out"; an instructor whose
    /// preferred posture runs into a joint limit and misses the goal by more
    /// than 1 cm declines that leg pose and is given another.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|i| {
                let style = i % 2;
                loop {
                    let context = self.sample_context(rng);
                    let path = self.demonstrate(&context, style);
                    let end = self.arm.fk(&path[STEPS - 1]).translation.vector;
                    if (end - goal_pose(&context).translation.vector).norm() <= DEMO_ACCEPT {
                        break Demo {
                            motion: Motion::Trajectory(path),
                            context,
                            label: ["elbow-in", "elbow-out"][style].into(),
                            image: None,
                        };
                    }
                }
            })
            .collect()
    }

    /// R = −d(p_A^des, p_A)² − d(p_F^des, p_F)² (paper form) at the approach step
    /// and the last step, joints clamped to their limits, small tracking noise.
    fn simulate(&self, motion: &Motion, context: &[f64], rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("shoe fitting is ProMP-encoded")
        };
        let executed = |row: &Vec<f64>, rng: &mut ChaCha8Rng| {
            let mut q: Vec<f64> = row
                .iter()
                .map(|v| v + rng.random_range(-TRACKING_NOISE..=TRACKING_NOISE))
                .collect();
            self.arm.clamp(&mut q);
            self.arm.fk(&q)
        };
        let goal = goal_pose(context);
        let pa = executed(&path[APPROACH_STEP.min(path.len() - 1)], rng);
        let pf = executed(&path[path.len() - 1], rng);
        let reward = -pose_distance2(&approach_pose(&goal), &pa) - pose_distance2(&goal, &pf);
        Outcome {
            reward,
            success: Some(-(-reward).log10() > SUCCESS_LOG),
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
    fn demonstrations_end_within_a_centimetre_of_the_goal() {
        let task = Shoe::new();
        let demos = task.demonstrations(6, &mut stream_rng(11, 0));
        for d in &demos {
            let Motion::Trajectory(path) = &d.motion else {
                unreachable!()
            };
            // The approach pose is met at its via-point (the path is an IK track).
            let pa = task.arm.fk(&path[APPROACH_STEP]);
            assert!(pose_distance2(&pa, &approach_pose(&goal_pose(&d.context))) < 1e-4);
            assert!(path.iter().all(|q| task.arm.within_limits(q)));
            // Unit quaternion, canonical sign.
            let q = &d.context[3..];
            assert!((q.iter().map(|v| v * v).sum::<f64>() - 1.0).abs() < 1e-12 && q[0] >= 0.0);
        }
        // On the same leg pose the two instructors hold different elbows.
        let c = &demos[0].context;
        let (a, b) = (task.demonstrate(c, 0), task.demonstrate(c, 1));
        let gap = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x[2] - y[2]).abs())
            .sum::<f64>()
            / STEPS as f64;
        assert!(gap > 0.3, "mean |Δq3| {gap}");
        // Through the 15-kernel ProMP fit every demonstration still succeeds.
        for o in demo_outcomes(&task, &demos) {
            assert_eq!(o.success, Some(true), "{}", o.reward);
        }
    }

    #[test]
    fn staying_at_the_start_fails() {
        let task = Shoe::new();
        let c = task.sample_context(&mut stream_rng(3, 3));
        let still = vec![Q_START.to_vec(); STEPS];
        let out = task.simulate(&Motion::Trajectory(still), &c, &mut stream_rng(0, 0));
        assert_eq!(out.success, Some(false));
        assert!(out.reward < -0.1);
    }
}
