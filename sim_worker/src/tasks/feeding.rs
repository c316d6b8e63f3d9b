//! Feeding (c-GPLVM paper, WAM, Cartesian): scoop from a bowl with the lowest
//! point of a 30-step end-effector path, two instructor styles.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::trajectory::{min_jerk_via, ViaPoint};
use apprentice_core::primitives::Promp;

/// Bowl position ranges (ours, around the WAM's workspace in front).
const BOWL_X: (f64, f64) = (0.45, 0.65);
/// Bowl y range.
const BOWL_Y: (f64, f64) = (-0.15, 0.15);
/// Bowl z range.
const BOWL_Z: (f64, f64) = (0.0, 0.05);
/// Steps of a path (paper) and time step (ours).
const STEPS: usize = 30;
/// Time step (s).
const DT: f64 = 0.1;
/// ProMP kernels per dimension (paper: 15 × 3 = 45 parameters).
const BASIS: usize = 15;
/// Start of every path.
const START: [f64; 3] = [0.35, -0.30, 0.30];
/// The mouth, end of every path.
const MOUTH: [f64; 3] = [0.30, 0.45, 0.40];
/// Maximum contact depth below the bowl position (m).
const MAX_DEPTH: f64 = 0.01;
/// Via-point jitter, uniform ± per axis (m).
const VIA_JITTER: f64 = 0.005;
/// Via-point time jitter, uniform ± (normalized time).
const TIME_JITTER: f64 = 0.02;
/// Index of the contact among each style's via-points.
const CONTACT_VIA: usize = 1;
/// How far (m) a demonstration may dip below its contact point elsewhere.
const CONTACT_SLACK: f64 = 0.002;
/// Success: −log10(−R) above this (paper).
const SUCCESS_LOG: f64 = 4.0;

/// The feeding task.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Feeding;

/// The via-points of instructor `style` for bowl `o` with contact depth `depth`:
/// (normalized time, offset from the bowl).
fn style_via(style: usize, depth: f64) -> Vec<(f64, [f64; 3])> {
    match style {
        // Vertical dip.
        0 => vec![
            (0.35, [0.0, 0.0, 0.12]),
            (0.50, [0.0, 0.0, -depth]),
            (0.65, [0.0, 0.0, 0.12]),
        ],
        // Lateral scoop.
        _ => vec![
            (0.30, [-0.08, 0.0, 0.06]),
            (0.45, [0.0, 0.0, -depth]),
            (0.55, [0.05, 0.0, 0.015]),
            (0.70, [0.08, 0.0, 0.12]),
        ],
    }
}

impl Feeding {
    /// One jittered path of instructor `style`; returns it with its contact height.
    fn demonstrate(
        &self,
        style: usize,
        context: &[f64],
        rng: &mut ChaCha8Rng,
    ) -> (Vec<Vec<f64>>, f64) {
        let depth = rng.random_range(0.0..MAX_DEPTH);
        let via: Vec<ViaPoint> = style_via(style, depth)
            .into_iter()
            .map(|(t, off)| ViaPoint {
                time: t + rng.random_range(-TIME_JITTER..=TIME_JITTER),
                position: (0..3)
                    .map(|d| context[1 + d] + off[d] + rng.random_range(-VIA_JITTER..=VIA_JITTER))
                    .collect(),
            })
            .collect();
        let contact = via[CONTACT_VIA].position[2];
        (min_jerk_via(&START, &MOUTH, &via, STEPS), contact)
    }
}

impl TaskModel for Feeding {
    fn spec(&self) -> String {
        "feeding".into()
    }

    /// 100, two instructors × 50 (c-GPLVM paper).
    fn default_demonstrations(&self) -> usize {
        100
    }

    fn context(&self) -> Vec<ContextDim> {
        vec![
            ContextDim {
                name: "style",
                lower: 0.0,
                upper: 1.0,
            },
            ContextDim {
                name: "bowl_x",
                lower: BOWL_X.0,
                upper: BOWL_X.1,
            },
            ContextDim {
                name: "bowl_y",
                lower: BOWL_Y.0,
                upper: BOWL_Y.1,
            },
            ContextDim {
                name: "bowl_z",
                lower: BOWL_Z.0,
                upper: BOWL_Z.1,
            },
        ]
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
        vec![
            f64::from(u8::from(rng.random_bool(0.5))),
            rng.random_range(BOWL_X.0..=BOWL_X.1),
            rng.random_range(BOWL_Y.0..=BOWL_Y.1),
            rng.random_range(BOWL_Z.0..=BOWL_Z.1),
        ]
    }

    /// Half the demonstrations per style (alternating), minimum jerk through the
    /// style's via-points with depth, position and time jitter.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|i| {
                let style = i % 2;
                let mut context = self.sample_context(rng);
                context[0] = style as f64;
                // The instructor repeats a demonstration whose path dips below
                // the contact elsewhere (a minimum-jerk overshoot), so that the
                // lowest point is the contact.
                let path = loop {
                    let (path, contact) = self.demonstrate(style, &context, rng);
                    let lowest = path.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
                    if lowest >= contact - CONTACT_SLACK {
                        break path;
                    }
                };
                Demo {
                    context,
                    motion: Motion::Trajectory(path),
                    label: ["vertical-dip", "lateral-scoop"][style].into(),
                    image: None,
                }
            })
            .collect()
    }

    /// R = −‖c_p − o_p‖² with c_p the lowest point (paper); noise-free.
    fn simulate(&self, motion: &Motion, context: &[f64], _rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("feeding is ProMP-encoded")
        };
        let lowest = path
            .iter()
            .min_by(|a, b| a[2].total_cmp(&b[2]))
            .expect("non-empty path");
        let reward = -(0..3)
            .map(|d| (lowest[d] - context[1 + d]).powi(2))
            .sum::<f64>();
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
    fn demonstrations_touch_the_bowl_through_the_promp_fit() {
        let demos = Feeding.demonstrations(100, &mut stream_rng(8, 0));
        let outcomes = demo_outcomes(&Feeding, &demos);
        let worst = outcomes.iter().map(|o| o.reward).fold(0.0, f64::min);
        assert!(worst > -1e-3, "worst demo reward {worst}");
        let successes = outcomes.iter().filter(|o| o.success == Some(true)).count();
        assert!(successes >= 50, "{successes}/100 sub-centimetre");
        // Both styles, and the approach stays ≥ 5 cm above the bowl until the dip.
        assert_eq!(
            demos.iter().filter(|d| d.label == "lateral-scoop").count(),
            50
        );
        for d in &demos {
            let Motion::Trajectory(path) = &d.motion else {
                unreachable!()
            };
            assert!(path[..6].iter().all(|p| p[2] > d.context[3] + 0.05));
        }
    }

    #[test]
    fn a_path_above_the_bowl_fails() {
        let path = vec![vec![0.5, 0.0, 0.2]; STEPS];
        let out = Feeding.simulate(
            &Motion::Trajectory(path),
            &[0.0, 0.5, 0.0, 0.02],
            &mut stream_rng(0, 0),
        );
        assert!((out.reward + 0.18f64.powi(2)).abs() < 1e-12);
        assert_eq!(out.success, Some(false));
    }
}
