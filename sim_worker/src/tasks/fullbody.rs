//! Full-body human motion (the motion-library thesis' motion discovery), a
//! stand-in for a motion-capture dataset we cannot download: 12 joint angles,
//! three per limb, demonstrated as single actions (walking, clapping, waving,
//! squatting); the target is an action nobody demonstrated, clapping while
//! walking: the arms of the clap over the legs of the walk.
//!
//! Every motion starts and ends at rest (the joint oscillations are windowed
//! by sin²(πu) over the normalized time u), so one DMP with the rest posture
//! as start and goal encodes them all.

use std::f64::consts::PI;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::trajectory::smooth_noise;
use apprentice_core::primitives::Dmp;

/// Joint angles: left arm, right arm, left leg, right leg, three each.
pub const DOF: usize = 12;
/// Joint names, in dof order.
pub const JOINTS: [&str; DOF] = [
    "l_shoulder_pitch",
    "l_shoulder_roll",
    "l_elbow",
    "r_shoulder_pitch",
    "r_shoulder_roll",
    "r_elbow",
    "l_hip_pitch",
    "l_hip_roll",
    "l_knee",
    "r_hip_pitch",
    "r_hip_roll",
    "r_knee",
];
/// The dofs of each limb (left arm, right arm, left leg, right leg).
pub const LIMBS: [[usize; 3]; 4] = [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9, 10, 11]];
/// Samples of a motion (the thesis' T = 100).
const STEPS: usize = 100;
/// Time step (s): a motion lasts 1.98 s.
const DT: f64 = 0.02;
/// DMP kernels per joint unless the spec says otherwise (ours).
const DEFAULT_BASIS: usize = 30;
/// Accepted basis counts of the spec.
const BASIS_RANGE: (usize, usize) = (2, 100);
/// Rest posture (rad): elbows and knees slightly bent (ours).
const REST: [f64; DOF] = [0.0, 0.1, 0.3, 0.0, 0.1, 0.3, 0.0, 0.0, 0.1, 0.0, 0.0, 0.1];
/// Context ranges: gait cycles per second and claps per second (ours).
const CADENCE: (f64, f64) = (0.8, 1.2);
/// Claps per second.
const CLAP_RATE: (f64, f64) = (1.6, 2.4);
/// λ of the reward exp(−λ·MSE), in 1/rad² (ours: an RMSE of 0.3 rad scores e⁻⁰·⁹).
const LAMBDA: f64 = 10.0;
/// Success: RMSE below this (rad; ours).
const SUCCESS_RMSE: f64 = 0.05;
/// A demonstrator's amplitude factor per limb, uniform range (ours).
const AMPLITUDE: (f64, f64) = (0.85, 1.15);
/// Phase jitter of a demonstration (rad, uniform half-range; ours).
const PHASE_JITTER: f64 = 0.3;
/// Smooth noise of a demonstration: kernel width (steps) and deviation (rad).
const DEMO_NOISE: (f64, f64) = (8.0, 0.01);

/// The single actions the demonstrator shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Legs alternate at the cadence, arms counter-swing.
    Walk,
    /// Standing, arms forward, hands meet at the clap rate.
    Clap,
    /// Standing, the right arm raised and waving at the clap rate.
    Wave,
    /// One squat: hips and knees bend, arms reach forward.
    Squat,
}

impl Action {
    /// Every demonstrated action, in the order demonstrations cycle through.
    pub const ALL: [Action; 4] = [Action::Walk, Action::Clap, Action::Wave, Action::Squat];

    fn label(self) -> &'static str {
        match self {
            Action::Walk => "walk",
            Action::Clap => "clap",
            Action::Wave => "wave",
            Action::Squat => "squat",
        }
    }
}

/// The variation of one performance: amplitude per limb and a phase offset.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Performance {
    amplitude: [f64; 4],
    phase: f64,
}

const CANONICAL: Performance = Performance {
    amplitude: [1.0; 4],
    phase: 0.0,
};

/// Joint offsets from rest of `action` at normalized time u ∈ [0, 1] (before
/// the window), with cadence `c` (cycles/s) and clap rate `r` (claps/s).
fn offsets(action: Action, u: f64, c: f64, r: f64, p: &Performance) -> [f64; DOF] {
    let t = u * (STEPS - 1) as f64 * DT;
    let mut q = [0.0; DOF];
    let [la, ra, ll, rl] = p.amplitude;
    match action {
        Action::Walk => {
            let g = 2.0 * PI * c * t + p.phase;
            // Legs: hip pitch ±0.4, knee flexion in swing, a little sway.
            q[6] = ll * 0.4 * g.sin();
            q[7] = ll * 0.05 * g.sin();
            q[8] = ll * 0.3 * (1.0 + (g + PI / 3.0).sin());
            q[9] = -rl * 0.4 * g.sin();
            q[10] = rl * 0.05 * g.sin();
            q[11] = rl * 0.3 * (1.0 + (g + PI + PI / 3.0).sin());
            // Arms counter-swing the legs.
            q[0] = -la * 0.3 * g.sin();
            q[2] = la * 0.1 * (1.0 + g.sin());
            q[3] = ra * 0.3 * g.sin();
            q[5] = ra * 0.1 * (1.0 - g.sin());
        }
        Action::Clap => {
            let k = 2.0 * PI * r * t + p.phase;
            let open = 0.5 * (1.0 + k.cos()); // 1 = apart, 0 = hands together
            q[0] = la * 1.0;
            q[1] = la * (0.5 * open - 0.1);
            q[2] = la * (0.6 + 0.3 * open);
            q[3] = ra * 1.0;
            q[4] = ra * (0.5 * open - 0.1);
            q[5] = ra * (0.6 + 0.3 * open);
        }
        Action::Wave => {
            let k = 2.0 * PI * r * t + p.phase;
            q[3] = ra * 2.4;
            q[4] = ra * 0.3;
            q[5] = ra * (0.8 + 0.5 * k.sin());
        }
        Action::Squat => {
            let bend = 0.5 * (1.0 - (2.0 * PI * u).cos());
            q[0] = la * 1.2 * bend;
            q[3] = ra * 1.2 * bend;
            q[6] = ll * 0.9 * bend;
            q[8] = ll * 1.3 * bend;
            q[9] = rl * 0.9 * bend;
            q[11] = rl * 1.3 * bend;
        }
    }
    q
}

/// The joint path of one or more actions superposed per limb: `arms` drives
/// dofs 0–5, `legs` dofs 6–11 (the same action for a single action).
fn path(arms: Action, legs: Action, c: f64, r: f64, p: &Performance) -> Vec<Vec<f64>> {
    (0..STEPS)
        .map(|j| {
            let u = j as f64 / (STEPS - 1) as f64;
            let window = (PI * u).sin().powi(2);
            let a = offsets(arms, u, c, r, p);
            let l = offsets(legs, u, c, r, p);
            (0..DOF)
                .map(|d| REST[d] + window * if d < 6 { a[d] } else { l[d] })
                .collect()
        })
        .collect()
}

/// The full-body task.
#[derive(Debug, Clone, PartialEq)]
pub struct Fullbody {
    basis: usize,
}

impl Fullbody {
    /// The task with `basis` kernels per joint.
    pub fn new(basis: usize) -> Self {
        Self { basis }
    }

    /// Parses the spec's args: `""` (30 kernels) or the kernel count.
    pub fn parse(args: &str) -> anyhow::Result<Self> {
        let basis = match args {
            "" => DEFAULT_BASIS,
            _ => args
                .parse()
                .map_err(|_| anyhow::anyhow!("fullbody:B takes a kernel count, got {args:?}"))?,
        };
        anyhow::ensure!(
            (BASIS_RANGE.0..=BASIS_RANGE.1).contains(&basis),
            "fullbody:B needs {} ≤ B ≤ {}, got {basis}",
            BASIS_RANGE.0,
            BASIS_RANGE.1
        );
        Ok(Self::new(basis))
    }

    /// The target of a context: clapping while walking, canonical amplitudes.
    pub fn target(&self, context: &[f64]) -> Vec<Vec<f64>> {
        path(
            Action::Clap,
            Action::Walk,
            context[0],
            context[1],
            &CANONICAL,
        )
    }
}

impl TaskModel for Fullbody {
    fn spec(&self) -> String {
        match self.basis {
            DEFAULT_BASIS => "fullbody".into(),
            b => format!("fullbody:{b}"),
        }
    }

    /// 400 (ours: the thesis gives no count for its motion-capture data).
    fn default_demonstrations(&self) -> usize {
        400
    }

    fn context(&self) -> Vec<ContextDim> {
        vec![
            ContextDim {
                name: "cadence",
                lower: CADENCE.0,
                upper: CADENCE.1,
            },
            ContextDim {
                name: "clap_rate",
                lower: CLAP_RATE.0,
                upper: CLAP_RATE.1,
            },
        ]
    }

    fn encoding(&self) -> Encoding {
        Encoding::Dmp {
            dmp: Dmp::new(self.basis),
            steps: STEPS,
            dt: DT,
            start: REST.to_vec(),
            goal: REST.to_vec(),
        }
    }

    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        vec![
            rng.random_range(CADENCE.0..=CADENCE.1),
            rng.random_range(CLAP_RATE.0..=CLAP_RATE.1),
        ]
    }

    /// Demonstration `i` performs the single action `i mod 4` (walk, clap,
    /// wave, squat) at a random context, with per-limb amplitude and phase
    /// variation and smooth noise; labelled by the action.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|i| {
                let action = Action::ALL[i % Action::ALL.len()];
                let context = self.sample_context(rng);
                let mut amplitude = [0.0; 4];
                for a in amplitude.iter_mut() {
                    *a = rng.random_range(AMPLITUDE.0..=AMPLITUDE.1);
                }
                let performance = Performance {
                    amplitude,
                    phase: rng.random_range(-PHASE_JITTER..=PHASE_JITTER),
                };
                let mut q = path(action, action, context[0], context[1], &performance);
                for d in 0..DOF {
                    let noise = smooth_noise(rng, STEPS, DEMO_NOISE.0, DEMO_NOISE.1);
                    for (j, (row, e)) in q.iter_mut().zip(noise).enumerate() {
                        let u = j as f64 / (STEPS - 1) as f64;
                        row[d] += e * (PI * u).sin().powi(2);
                    }
                }
                Demo {
                    context,
                    motion: Motion::Trajectory(q),
                    label: action.label().into(),
                    image: None,
                }
            })
            .collect()
    }

    /// exp(−λ·MSE) against clapping while walking at the context (over all
    /// joints and samples); success when the RMSE is below 0.05 rad.
    fn simulate(&self, motion: &Motion, context: &[f64], _rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(q) = motion else {
            unreachable!("fullbody is DMP-encoded")
        };
        let target = self.target(context);
        let mse = q
            .iter()
            .zip(&target)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)))
            .sum::<f64>()
            / (DOF * STEPS) as f64;
        Outcome {
            reward: (-LAMBDA * mse).exp(),
            success: Some(mse.sqrt() < SUCCESS_RMSE),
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
    fn demonstrations_are_single_actions_at_rest_at_both_ends() {
        let task = Fullbody::new(DEFAULT_BASIS);
        let demos = task.demonstrations(8, &mut stream_rng(2, 0));
        let labels: Vec<&str> = demos.iter().map(|d| d.label.as_str()).collect();
        assert_eq!(
            labels,
            ["walk", "clap", "wave", "squat", "walk", "clap", "wave", "squat"]
        );
        for d in &demos {
            let Motion::Trajectory(q) = &d.motion else {
                unreachable!()
            };
            assert_eq!((q.len(), q[0].len()), (STEPS, DOF));
            for end in [&q[0], &q[STEPS - 1]] {
                assert!(end.iter().zip(&REST).all(|(a, b)| (a - b).abs() < 1e-12));
            }
        }
        // Clapping moves only the arms, walking every limb.
        let Motion::Trajectory(clap) = &demos[1].motion else {
            unreachable!()
        };
        let spread = |q: &[Vec<f64>], d: usize| {
            q.iter().map(|r| r[d]).fold(f64::NEG_INFINITY, f64::max)
                - q.iter().map(|r| r[d]).fold(f64::INFINITY, f64::min)
        };
        assert!(spread(clap, 1) > 0.3 && spread(clap, 8) < 0.1);
        // The 30-kernel DMP fits of the demonstrations roll out close to them.
        let enc = task.encoding();
        for d in &demos {
            let w = enc.encode(&d.motion);
            let Motion::Trajectory(back) = enc.motion(&w, None) else {
                unreachable!()
            };
            let Motion::Trajectory(q) = &d.motion else {
                unreachable!()
            };
            let rmse = (back
                .iter()
                .zip(q)
                .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)))
                .sum::<f64>()
                / (DOF * STEPS) as f64)
                .sqrt();
            assert!(rmse < 0.03, "{}: {rmse}", d.label);
        }
    }

    #[test]
    fn the_target_is_the_clap_over_the_walk_and_no_single_action_reaches_it() {
        let task = Fullbody::new(DEFAULT_BASIS);
        let ctx = [1.0, 2.0];
        let target = task.target(&ctx);
        let walk = path(Action::Walk, Action::Walk, 1.0, 2.0, &CANONICAL);
        let clap = path(Action::Clap, Action::Clap, 1.0, 2.0, &CANONICAL);
        for j in 0..STEPS {
            assert_eq!(target[j][..6], clap[j][..6]);
            assert_eq!(target[j][6..], walk[j][6..]);
        }
        let own = task.simulate(&Motion::Trajectory(target), &ctx, &mut stream_rng(0, 0));
        assert_eq!((own.reward, own.success), (1.0, Some(true)));
        for single in [walk, clap] {
            let out = task.simulate(&Motion::Trajectory(single), &ctx, &mut stream_rng(0, 0));
            assert!(out.reward < 0.95 && out.success == Some(false), "{out:?}");
        }
        // Demonstrations score below the target.
        let demos = task.demonstrations(4, &mut stream_rng(1, 0));
        assert!(demo_outcomes(&task, &demos).iter().all(|o| o.reward < 0.95));
        assert_eq!(Fullbody::parse("").unwrap().spec(), "fullbody");
        assert_eq!(
            Fullbody::parse("12").unwrap().encoding().parameter_dim(),
            144
        );
        assert!(Fullbody::parse("0").is_err());
    }
}
