//! Reaching with a simulated UR5 (VTAE paper): a Cartesian end-effector path,
//! tracked step by step with damped-least-squares IK, tool pointing down.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::Normal;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::kinematics::{ur5, Chain, DlsOptions};
use crate::sim::trajectory::{min_jerk_via, smooth_noise, ViaPoint};
use apprentice_core::primitives::Promp;

/// Goal y range (paper).
const GOAL_Y: (f64, f64) = (-0.4, -0.15);
/// Goal x (paper) and z (ours).
const GOAL_X: f64 = 0.35;
/// Goal height (ours).
const GOAL_Z: f64 = 0.35;
/// End-effector start.
const START: [f64; 3] = [0.35, 0.0, 0.35];
/// Steps and time step of a motion.
const STEPS: usize = 100;
/// Time step (s).
const DT: f64 = 0.01;
/// ProMP kernels per Cartesian dimension (ours; 3 × 10 = 30 parameters).
const BASIS: usize = 10;
/// DLS damping and iteration cap per step.
const IK_LAMBDA: f64 = 0.05;
/// Iterations per time step.
const IK_ITERS: usize = 20;
/// Joint speed limit (rad/s).
const MAX_JOINT_SPEED: f64 = std::f64::consts::PI;
/// Mean and deviation of the demonstrator's mid-path bump (m).
const BUMP: (f64, f64) = (0.05, 0.01);
/// Smooth noise of the demonstrations: kernel width (steps) and deviation (m).
const DEMO_NOISE: (f64, f64) = (12.0, 0.003);
/// Joint tracking noise of an episode: kernel width (steps) and deviation (rad).
const TRACKING_NOISE: (f64, f64) = (10.0, 2e-4);
/// A posture with the tool down near the start, the seed of the start IK.
const SEED_POSTURE: [f64; 6] = [0.317, -1.209, -2.072, -1.432, 1.571, -1.254];

/// The reaching task.
#[derive(Debug, Clone, PartialEq)]
pub struct Reaching {
    arm: Chain,
    q_start: Vec<f64>,
}

impl Default for Reaching {
    fn default() -> Self {
        Self::new()
    }
}

impl Reaching {
    /// The task, with the start posture solved once by IK.
    pub fn new() -> Self {
        let arm = ur5();
        let target = tool_down(&START);
        let sol = arm.ik_pose(&target, &SEED_POSTURE, &DlsOptions::new(0.01, 500));
        assert!(sol.converged, "UR5 start pose unreachable: {}", sol.error);
        Self {
            arm,
            q_start: sol.q,
        }
    }

    /// Tracks a Cartesian path with DLS IK; returns the joint path.
    pub fn track(&self, path: &[Vec<f64>], noise: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let opts = DlsOptions {
            max_step: 1.0,
            ..DlsOptions::new(IK_LAMBDA, IK_ITERS)
        };
        let max_step = MAX_JOINT_SPEED * DT;
        let mut q = self.q_start.clone();
        let mut out = Vec::with_capacity(path.len());
        for (j, p) in path.iter().enumerate() {
            let sol = self.arm.ik_pose(&tool_down(p), &q, &opts);
            for (i, (qi, target)) in q.iter_mut().zip(&sol.q).enumerate() {
                *qi += (target - *qi).clamp(-max_step, max_step) + noise[i][j];
            }
            out.push(q.clone());
        }
        out
    }
}

/// The pose at `p` with the tool z axis pointing down.
fn tool_down(p: &[f64]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
    )
}

impl TaskModel for Reaching {
    fn spec(&self) -> String {
        "reaching".into()
    }

    /// 249 (VTAE paper).
    fn default_demonstrations(&self) -> usize {
        249
    }

    fn context(&self) -> Vec<ContextDim> {
        vec![ContextDim {
            name: "goal_y",
            lower: GOAL_Y.0,
            upper: GOAL_Y.1,
        }]
    }

    fn encoding(&self) -> Encoding {
        Encoding::Promp {
            promp: Promp { n_basis: BASIS },
            dof: 3,
            steps: STEPS,
            dt: DT,
        }
    }

    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        vec![rng.random_range(GOAL_Y.0..=GOAL_Y.1)]
    }

    /// Minimum jerk start → goal through a mid-path via-point lifted (even
    /// demonstrations) or shifted in x (odd) by N(0.05, 0.01) m, plus smooth noise.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        let bump = Normal::new(BUMP.0, BUMP.1).expect("positive deviation");
        (0..n)
            .map(|i| {
                let context = self.sample_context(rng);
                let goal = [GOAL_X, context[0], GOAL_Z];
                let mut mid: Vec<f64> = START
                    .iter()
                    .zip(&goal)
                    .map(|(a, b)| (a + b) / 2.0)
                    .collect();
                let (axis, label) = match i % 2 {
                    0 => (2, "lift"),
                    _ => (0, "shift"),
                };
                mid[axis] += rng.sample(bump);
                let via = [ViaPoint {
                    time: 0.5,
                    position: mid,
                }];
                let mut path = min_jerk_via(&START, &goal, &via, STEPS);
                for d in 0..3 {
                    let noise = smooth_noise(rng, STEPS, DEMO_NOISE.0, DEMO_NOISE.1);
                    for (row, e) in path.iter_mut().zip(noise) {
                        row[d] += e;
                    }
                }
                Demo {
                    context,
                    motion: Motion::Trajectory(path),
                    label: label.into(),
                    image: None,
                }
            })
            .collect()
    }

    /// Reward −‖FK(q_final) − goal‖ (paper); no success criterion.
    fn simulate(&self, motion: &Motion, context: &[f64], rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("reaching is ProMP-encoded")
        };
        let noise: Vec<Vec<f64>> = (0..6)
            .map(|_| smooth_noise(rng, path.len(), TRACKING_NOISE.0, TRACKING_NOISE.1))
            .collect();
        let joints = self.track(path, &noise);
        let tip = self.arm.fk(&joints[joints.len() - 1]).translation.vector;
        let goal = Vector3::new(GOAL_X, context[0], GOAL_Z);
        Outcome {
            reward: -(tip - goal).norm(),
            success: None,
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
    fn start_posture_puts_the_tool_at_the_start() {
        let task = Reaching::new();
        let pose = task.arm.fk(&task.q_start);
        assert!((pose.translation.vector - Vector3::from(START)).norm() < 1e-6);
        let down = pose.rotation * Vector3::z();
        assert!((down + Vector3::z()).norm() < 1e-6);
    }

    #[test]
    fn ik_tracks_every_demonstration_to_its_goal() {
        let task = Reaching::new();
        let demos = task.demonstrations(10, &mut stream_rng(4, 0));
        let outcomes = demo_outcomes(&task, &demos);
        // The 10-kernel fit of a noisy demonstration ends within ~1 cm of its goal.
        let worst = outcomes.iter().map(|o| o.reward).fold(0.0, f64::min);
        assert!(worst > -0.02, "worst demo reward {worst}");
        // Every IK step of the raw path converges: the tool follows the path.
        let Motion::Trajectory(path) = &demos[0].motion else {
            unreachable!()
        };
        let zero = vec![vec![0.0; path.len()]; 6];
        let joints = task.track(path, &zero);
        let off = path
            .iter()
            .zip(&joints)
            .map(|(p, q)| {
                (task.arm.fk(q).translation.vector - Vector3::new(p[0], p[1], p[2])).norm()
            })
            .fold(0.0, f64::max);
        assert!(off < 1e-3, "tracking error {off}");
    }

    #[test]
    fn a_motion_that_stays_home_scores_the_goal_distance() {
        let task = Reaching::new();
        let home = vec![START.to_vec(); STEPS];
        let out = task.simulate(&Motion::Trajectory(home), &[-0.3], &mut stream_rng(0, 0));
        assert!((out.reward + 0.3).abs() < 2e-3, "{}", out.reward);
    }
}
