//! Handwritten pen strokes (the motion-library thesis' imitation experiments),
//! a stand-in for a handwriting dataset we cannot download: 2-D single strokes
//! of letter-like templates, each writer with its own affine distortion,
//! timing and via-point offsets, encoded by a 2-dof DMP.
//!
//! The context is a target stroke: a template id and a writer id; the reward
//! is exp(−λ·MSE) between the rolled-out stroke and that writer's stroke of
//! that template. Episodes decode the weights with the target's own start and
//! goal (the DMP's endpoints come from the context, as in the thesis, where
//! the DMP is given the target's endpoints); a trajectory the server sends is
//! not used.
//!
//! Every demonstration carries a 32 × 32 grayscale image of its stroke (the
//! thesis' perception coupling): the stroke at a fixed scale, centred, drawn
//! with a random pen width and position jitter; [`Strokes::target_image`]
//! draws a target stroke the same way. The image shows the shape, not where on
//! the paper it was written: the trajectory starts at the origin anyway.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::Normal;

use super::{episode_rng, stream_rng, ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};
use crate::sim::render::{draw_path, Frame, Image};
use crate::sim::trajectory::{min_jerk_via, ViaPoint};
use apprentice_core::primitives::Dmp;

/// Samples of a stroke (the thesis' T = 100).
pub const STEPS: usize = 100;
/// Time step (s): a stroke lasts 0.99 s.
const DT: f64 = 0.01;
/// DMP kernels per dof unless the spec says otherwise (ours).
const DEFAULT_BASIS: usize = 25;
/// Accepted basis counts of the spec.
const BASIS_RANGE: (usize, usize) = (2, 100);
/// Writers a context can name (ours).
pub const WRITERS: usize = 100;
/// λ of the reward exp(−λ·MSE), in 1/(letter height)² (ours: an RMSE of 0.1
/// letter heights scores e⁻¹).
const LAMBDA: f64 = 100.0;
/// Success: RMSE below this many letter heights (ours).
const SUCCESS_RMSE: f64 = 0.05;
/// A writer's rotation (rad), axis scales, shear: uniform half-ranges (ours).
const ROTATION: f64 = 0.2;
/// Axis scale range.
const SCALE: (f64, f64) = (0.8, 1.2);
/// Shear half-range.
const SHEAR: f64 = 0.25;
/// A writer's time warp u ↦ u^γ of the via-point times, γ range (ours).
const GAMMA: (f64, f64) = (0.8, 1.25);
/// Sd of a writer's offset of each via-point of each template (letter heights).
const WRITER_VIA_SD: f64 = 0.04;
/// Sd of one repetition's via-point jitter (letter heights) and time jitter.
const REPEAT_JITTER: (f64, f64) = (0.015, 0.015);
/// Stream offset of the writers' styles in the task seed.
const STYLE_STREAM: u64 = 0x5_7_0_0_0_0;
/// Stream offset of the demonstrations' image jitter in the task seed (apart
/// from the demonstrations' own stream, so images leave the strokes unchanged).
const IMAGE_STREAM: u64 = 0x1_3_a_9_e_0_0_0;
/// Side of a stroke's image in pixels (ours).
pub const IMAGE_SIDE: usize = 32;
/// Side of the square of paper an image shows, centred on the stroke, in
/// letter heights: the widest of 3000 strokes (a sheared `w`) spans 2.62 (ours).
const PAPER_SIDE: f64 = 3.0;
/// Pen width range in pixels (ours).
const PEN_WIDTH: (f64, f64) = (1.0, 2.5);
/// Half-range of the image's position jitter in pixels (ours).
const IMAGE_SHIFT: f64 = 2.0;

/// Letter-like single-stroke templates: polylines in the unit box, drawn in
/// order (first point = pen down, last = pen up).
const TEMPLATES: &[(&str, &[[f64; 2]])] = &[
    (
        "a",
        &[
            [0.75, 0.75],
            [0.45, 0.95],
            [0.15, 0.6],
            [0.35, 0.2],
            [0.7, 0.45],
            [0.75, 0.8],
            [0.8, 0.15],
            [0.95, 0.05],
        ],
    ),
    (
        "b",
        &[
            [0.2, 1.0],
            [0.2, 0.5],
            [0.2, 0.0],
            [0.6, 0.1],
            [0.7, 0.4],
            [0.4, 0.55],
            [0.2, 0.4],
        ],
    ),
    (
        "c",
        &[[0.8, 0.8], [0.5, 1.0], [0.15, 0.6], [0.3, 0.1], [0.8, 0.2]],
    ),
    (
        "d",
        &[
            [0.7, 0.5],
            [0.35, 0.6],
            [0.2, 0.25],
            [0.5, 0.05],
            [0.75, 0.3],
            [0.8, 1.0],
            [0.8, 0.0],
        ],
    ),
    (
        "e",
        &[
            [0.2, 0.5],
            [0.8, 0.6],
            [0.5, 0.95],
            [0.15, 0.55],
            [0.4, 0.05],
            [0.85, 0.2],
        ],
    ),
    ("f", &[[0.8, 0.95], [0.55, 1.0], [0.45, 0.6], [0.45, 0.0]]),
    (
        "g",
        &[
            [0.75, 0.8],
            [0.4, 0.9],
            [0.25, 0.55],
            [0.6, 0.4],
            [0.75, 0.8],
            [0.7, 0.0],
            [0.3, 0.05],
        ],
    ),
    (
        "h",
        &[
            [0.2, 1.0],
            [0.2, 0.0],
            [0.3, 0.5],
            [0.6, 0.6],
            [0.75, 0.3],
            [0.8, 0.0],
        ],
    ),
    ("i", &[[0.3, 0.6], [0.5, 0.7], [0.5, 0.1], [0.7, 0.0]]),
    ("j", &[[0.6, 0.8], [0.6, 0.2], [0.45, 0.0], [0.2, 0.15]]),
    (
        "k",
        &[
            [0.2, 1.0],
            [0.2, 0.0],
            [0.25, 0.35],
            [0.7, 0.7],
            [0.35, 0.4],
            [0.8, 0.0],
        ],
    ),
    (
        "l",
        &[
            [0.3, 0.3],
            [0.6, 0.8],
            [0.45, 1.0],
            [0.3, 0.6],
            [0.4, 0.1],
            [0.75, 0.05],
        ],
    ),
    (
        "m",
        &[
            [0.1, 0.0],
            [0.15, 0.7],
            [0.3, 0.65],
            [0.4, 0.0],
            [0.5, 0.65],
            [0.7, 0.65],
            [0.8, 0.0],
        ],
    ),
    (
        "n",
        &[[0.15, 0.0], [0.2, 0.7], [0.5, 0.7], [0.7, 0.4], [0.75, 0.0]],
    ),
    (
        "o",
        &[
            [0.5, 0.9],
            [0.15, 0.5],
            [0.5, 0.05],
            [0.85, 0.5],
            [0.5, 0.9],
            [0.3, 0.85],
        ],
    ),
    (
        "p",
        &[
            [0.2, 0.0],
            [0.2, 0.9],
            [0.6, 0.95],
            [0.75, 0.7],
            [0.5, 0.5],
            [0.2, 0.55],
        ],
    ),
    (
        "q",
        &[
            [0.7, 0.7],
            [0.3, 0.85],
            [0.25, 0.5],
            [0.65, 0.45],
            [0.7, 0.0],
            [0.85, 0.15],
        ],
    ),
    ("r", &[[0.2, 0.0], [0.2, 0.7], [0.45, 0.75], [0.75, 0.7]]),
    (
        "s",
        &[
            [0.8, 0.85],
            [0.45, 0.95],
            [0.25, 0.7],
            [0.7, 0.35],
            [0.6, 0.05],
            [0.2, 0.1],
        ],
    ),
    ("t", &[[0.45, 1.0], [0.45, 0.1], [0.6, 0.0], [0.8, 0.1]]),
    (
        "u",
        &[
            [0.15, 0.8],
            [0.2, 0.2],
            [0.45, 0.0],
            [0.7, 0.25],
            [0.75, 0.8],
            [0.8, 0.0],
        ],
    ),
    ("v", &[[0.1, 0.9], [0.45, 0.0], [0.85, 0.9]]),
    (
        "w",
        &[
            [0.05, 0.9],
            [0.25, 0.0],
            [0.5, 0.6],
            [0.75, 0.0],
            [0.95, 0.9],
        ],
    ),
    (
        "y",
        &[
            [0.15, 0.85],
            [0.5, 0.35],
            [0.8, 0.85],
            [0.45, 0.0],
            [0.2, 0.05],
        ],
    ),
    ("z", &[[0.15, 0.85], [0.8, 0.85], [0.2, 0.1], [0.85, 0.1]]),
    (
        "2",
        &[
            [0.2, 0.8],
            [0.5, 1.0],
            [0.8, 0.75],
            [0.2, 0.05],
            [0.85, 0.05],
        ],
    ),
    (
        "3",
        &[
            [0.2, 0.9],
            [0.7, 0.85],
            [0.45, 0.55],
            [0.8, 0.3],
            [0.5, 0.0],
            [0.15, 0.1],
        ],
    ),
];

/// Number of templates.
pub const TEMPLATE_COUNT: usize = TEMPLATES.len();

/// A writer's style: one affine map and time warp, and an offset of every
/// via-point of every template.
#[derive(Debug, Clone, PartialEq)]
struct Style {
    /// Row-major 2 × 2 linear map (rotation · shear · scale).
    affine: [f64; 4],
    /// Time warp exponent γ.
    gamma: f64,
    /// Per template, per point, the writer's offset.
    offsets: Vec<Vec<[f64; 2]>>,
}

/// The strokes task.
#[derive(Debug, Clone, PartialEq)]
pub struct Strokes {
    basis: usize,
    seed: u64,
}

impl Strokes {
    /// The task with `basis` kernels per dof; writers' styles from `seed`.
    pub fn new(basis: usize, seed: u64) -> Self {
        Self { basis, seed }
    }

    /// Parses the spec's args: `""` (25 kernels) or the kernel count.
    pub fn parse(args: &str, seed: u64) -> anyhow::Result<Self> {
        let basis = match args {
            "" => DEFAULT_BASIS,
            _ => args
                .parse()
                .map_err(|_| anyhow::anyhow!("strokes:B takes a kernel count, got {args:?}"))?,
        };
        anyhow::ensure!(
            (BASIS_RANGE.0..=BASIS_RANGE.1).contains(&basis),
            "strokes:B needs {} ≤ B ≤ {}, got {basis}",
            BASIS_RANGE.0,
            BASIS_RANGE.1
        );
        Ok(Self::new(basis, seed))
    }

    fn dmp(&self) -> Dmp {
        Dmp::new(self.basis)
    }

    /// The style of writer `writer` (a function of the task seed).
    fn style(&self, writer: usize) -> Style {
        let mut rng = stream_rng(self.seed.wrapping_add(STYLE_STREAM), writer as u64);
        let theta = rng.random_range(-ROTATION..=ROTATION);
        let (sx, sy) = (
            rng.random_range(SCALE.0..=SCALE.1),
            rng.random_range(SCALE.0..=SCALE.1),
        );
        let k = rng.random_range(-SHEAR..=SHEAR);
        let (c, s) = (theta.cos(), theta.sin());
        // R · [[1, k], [0, 1]] · diag(sx, sy)
        let affine = [c * sx, (c * k - s) * sy, s * sx, (s * k + c) * sy];
        let gamma = rng.random_range(GAMMA.0..=GAMMA.1);
        let normal = Normal::new(0.0, WRITER_VIA_SD).expect("positive deviation");
        let offsets = TEMPLATES
            .iter()
            .map(|(_, points)| {
                points
                    .iter()
                    .map(|_| [rng.sample(normal), rng.sample(normal)])
                    .collect()
            })
            .collect();
        Style {
            affine,
            gamma,
            offsets,
        }
    }

    /// The (template, writer) of a context, rounded and clamped to the valid ids.
    fn ids(context: &[f64]) -> (usize, usize) {
        let id = |v: f64, n: usize| (v.round().max(0.0) as usize).min(n - 1);
        (id(context[0], TEMPLATE_COUNT), id(context[1], WRITERS))
    }

    /// Writer `writer`'s stroke of template `template`, with one repetition's
    /// via-point and time jitter drawn from `jitter` (none when `None`):
    /// minimum jerk through the distorted points at their warped arc-length
    /// times, translated to start at the origin.
    fn stroke(
        &self,
        template: usize,
        writer: usize,
        jitter: Option<&mut ChaCha8Rng>,
    ) -> Vec<Vec<f64>> {
        let style = self.style(writer);
        let points = TEMPLATES[template].1;
        let mut moved: Vec<[f64; 2]> = points
            .iter()
            .zip(&style.offsets[template])
            .map(|(p, o)| {
                let (x, y) = (p[0] + o[0], p[1] + o[1]);
                let a = &style.affine;
                [a[0] * x + a[1] * y, a[2] * x + a[3] * y]
            })
            .collect();
        // Via-point times: cumulative chord length, warped by γ.
        let mut length = vec![0.0];
        for w in points.windows(2) {
            let step = ((w[1][0] - w[0][0]).powi(2) + (w[1][1] - w[0][1]).powi(2)).sqrt();
            length.push(length[length.len() - 1] + step);
        }
        let total = length[length.len() - 1];
        let mut times: Vec<f64> = length
            .iter()
            .map(|l| (l / total).powf(style.gamma))
            .collect();
        if let Some(rng) = jitter {
            let via = Normal::new(0.0, REPEAT_JITTER.0).expect("positive deviation");
            let time = Normal::new(0.0, REPEAT_JITTER.1).expect("positive deviation");
            for p in moved.iter_mut() {
                p[0] += rng.sample(via);
                p[1] += rng.sample(via);
            }
            for t in times[1..points.len() - 1].iter_mut() {
                *t = (*t + rng.sample(time)).clamp(0.05, 0.95);
            }
        }
        let origin = moved[0];
        let shifted: Vec<Vec<f64>> = moved
            .iter()
            .map(|p| vec![p[0] - origin[0], p[1] - origin[1]])
            .collect();
        let last = shifted.len() - 1;
        let via: Vec<ViaPoint> = (1..last)
            .map(|i| ViaPoint {
                time: times[i],
                position: shifted[i].clone(),
            })
            .collect();
        min_jerk_via(&shifted[0], &shifted[last], &via, STEPS)
    }

    /// The target stroke of a context.
    pub fn target(&self, context: &[f64]) -> Vec<Vec<f64>> {
        let (template, writer) = Self::ids(context);
        self.stroke(template, writer, None)
    }

    /// An image of the target stroke of a context, with pen width and position
    /// jitter drawn from `rng`.
    pub fn target_image(&self, context: &[f64], rng: &mut ChaCha8Rng) -> Image {
        let (template, writer) = Self::ids(context);
        render(&self.stroke(template, writer, None), rng)
    }
}

/// A stroke drawn centred on its bounding box at the fixed scale, with a pen
/// width and a shift drawn from `rng`.
fn render(stroke: &[Vec<f64>], rng: &mut ChaCha8Rng) -> Image {
    let centre = |k: usize| {
        let lo = stroke.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
        let hi = stroke
            .iter()
            .map(|p| p[k])
            .fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    };
    let frame = Frame {
        lower: [centre(0) - 0.5 * PAPER_SIDE, centre(1) - 0.5 * PAPER_SIDE],
        extent: PAPER_SIDE,
        side: IMAGE_SIDE,
        shift: [
            rng.random_range(-IMAGE_SHIFT..=IMAGE_SHIFT),
            rng.random_range(-IMAGE_SHIFT..=IMAGE_SHIFT),
        ],
    };
    draw_path(stroke, frame, rng.random_range(PEN_WIDTH.0..=PEN_WIDTH.1))
}

impl TaskModel for Strokes {
    fn spec(&self) -> String {
        match self.basis {
            DEFAULT_BASIS => "strokes".into(),
            b => format!("strokes:{b}"),
        }
    }

    /// 5921 (the thesis' single-stroke UJI characters).
    fn default_demonstrations(&self) -> usize {
        5921
    }

    fn context(&self) -> Vec<ContextDim> {
        vec![
            ContextDim {
                name: "template",
                lower: 0.0,
                upper: (TEMPLATE_COUNT - 1) as f64,
            },
            ContextDim {
                name: "writer",
                lower: 0.0,
                upper: (WRITERS - 1) as f64,
            },
        ]
    }

    /// A 2-dof DMP; the endpoints the server is told are the mean pen-up point
    /// of the undistorted templates (start at the origin), episodes use the
    /// target's own.
    fn encoding(&self) -> Encoding {
        let mut goal = vec![0.0; 2];
        for (_, points) in TEMPLATES {
            let (first, last) = (points[0], points[points.len() - 1]);
            goal[0] += (last[0] - first[0]) / TEMPLATE_COUNT as f64;
            goal[1] += (last[1] - first[1]) / TEMPLATE_COUNT as f64;
        }
        Encoding::Dmp {
            dmp: self.dmp(),
            steps: STEPS,
            dt: DT,
            start: vec![0.0; 2],
            goal,
        }
    }

    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        vec![
            rng.random_range(0..TEMPLATE_COUNT) as f64,
            rng.random_range(0..WRITERS) as f64,
        ]
    }

    /// Demonstration `i` writes template `i mod K` by a random writer, with
    /// one repetition's jitter; labelled by the template.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        (0..n)
            .map(|i| {
                let template = i % TEMPLATE_COUNT;
                let writer = rng.random_range(0..WRITERS);
                let stroke = self.stroke(template, writer, Some(rng));
                let mut pen = stream_rng(self.seed.wrapping_add(IMAGE_STREAM), i as u64);
                Demo {
                    context: vec![template as f64, writer as f64],
                    image: Some(render(&stroke, &mut pen)),
                    motion: Motion::Trajectory(stroke),
                    label: TEMPLATES[template].0.into(),
                }
            })
            .collect()
    }

    /// exp(−λ·MSE) against the target stroke (over both coordinates and all
    /// samples); success when the RMSE is below 0.05 letter heights.
    fn simulate(&self, motion: &Motion, context: &[f64], _rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Trajectory(path) = motion else {
            unreachable!("strokes are DMP-encoded")
        };
        let target = self.target(context);
        let mse = path
            .iter()
            .zip(&target)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)))
            .sum::<f64>()
            / (2 * STEPS) as f64;
        Outcome {
            reward: (-LAMBDA * mse).exp(),
            success: Some(mse.sqrt() < SUCCESS_RMSE),
        }
    }

    fn duration(&self) -> f64 {
        (STEPS - 1) as f64 * DT
    }

    /// Decodes the weights with the target's start and goal and compares.
    fn episode(
        &self,
        weights: &[f64],
        _trajectory: Option<Vec<Vec<f64>>>,
        context: &[f64],
        seed: u64,
    ) -> Outcome {
        let mut rng = episode_rng(&self.spec(), context, weights, seed);
        let target = self.target(context);
        let path = self
            .dmp()
            .decode(weights, &target[0], &target[STEPS - 1], STEPS, DT)
            .unwrap_or_else(|e| panic!("weights that do not fit the DMP: {e}"));
        self.simulate(&Motion::Trajectory(path), context, &mut rng)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::test_util::demo_outcomes;

    #[test]
    fn a_thousand_demonstrations_of_every_template_fit_the_dmp() {
        let task = Strokes::new(DEFAULT_BASIS, 3);
        const { assert!(TEMPLATE_COUNT >= 20) };
        let demos = task.demonstrations(1000, &mut stream_rng(3, 1));
        assert_eq!(demos.len(), 1000);
        let mut seen = vec![0; TEMPLATE_COUNT];
        for d in &demos {
            seen[d.context[0] as usize] += 1;
            let Motion::Trajectory(t) = &d.motion else {
                unreachable!()
            };
            assert_eq!(t.len(), STEPS);
            assert!(
                t[0].iter().all(|v| v.abs() < 1e-12),
                "strokes start at the origin"
            );
        }
        assert!(seen.iter().all(|&c| c >= 1000 / TEMPLATE_COUNT));
        // Every stroke has its image, inked and inside the frame (ink on the
        // border rows and columns in at most 1 % of them: the widest writers).
        let mut touching = 0;
        for d in &demos {
            let image = d.image.as_ref().expect("strokes carry images");
            assert_eq!(image.pixels.len(), IMAGE_SIDE * IMAGE_SIDE);
            assert!(image.pixels.iter().sum::<f64>() > 10.0);
            let border = (0..IMAGE_SIDE).flat_map(|k| {
                [
                    k,
                    (IMAGE_SIDE - 1) * IMAGE_SIDE + k,
                    k * IMAGE_SIDE,
                    k * IMAGE_SIDE + IMAGE_SIDE - 1,
                ]
            });
            let edge_ink: f64 = border.map(|i| image.pixels[i]).sum();
            touching += usize::from(edge_ink > 0.0);
        }
        assert!(touching <= 10, "{touching} images touch the border");
        // Images of one target differ by the pen and the position only.
        let a = task.target_image(&[3.0, 5.0], &mut stream_rng(1, 0));
        let b = task.target_image(&[3.0, 5.0], &mut stream_rng(1, 1));
        assert_ne!(a, b);
        assert_eq!(a, task.target_image(&[3.0, 5.0], &mut stream_rng(1, 0)));
        // The 25-kernel DMP of a jittered repetition is close to its writer's
        // target (the repetition jitter plus the fit error).
        let outcomes = demo_outcomes(&task, &demos[..60]);
        let mean = outcomes.iter().map(|o| o.reward).sum::<f64>() / 60.0;
        assert!(mean > 0.6, "mean demonstration reward {mean}");
    }

    #[test]
    fn the_target_itself_scores_one_and_other_writers_less() {
        let task = Strokes::new(DEFAULT_BASIS, 9);
        let ctx = [4.0, 17.0];
        let target = task.target(&ctx);
        let out = task.simulate(
            &Motion::Trajectory(target.clone()),
            &ctx,
            &mut stream_rng(0, 0),
        );
        assert_eq!(out.reward, 1.0);
        assert_eq!(out.success, Some(true));
        // The DMP fit of the target, rolled out with the target's endpoints.
        let w = task.encoding().encode(&Motion::Trajectory(target));
        let fitted = task.episode(&w, None, &ctx, 0);
        assert!(fitted.reward > 0.95, "{}", fitted.reward);
        // Another writer's stroke of the same template, and another template.
        let other = task.episode(&w, None, &[4.0, 18.0], 0);
        let letter = task.episode(&w, None, &[5.0, 17.0], 0);
        assert!(other.reward < fitted.reward && letter.reward < other.reward.max(0.9));
        // Writers differ, the seed fixes them.
        assert_ne!(task.target(&[4.0, 18.0]), task.target(&ctx));
        assert_eq!(
            Strokes::new(DEFAULT_BASIS, 9).target(&ctx),
            task.target(&ctx)
        );
        assert_ne!(
            Strokes::new(DEFAULT_BASIS, 10).target(&ctx),
            task.target(&ctx)
        );
    }

    #[test]
    fn spec_sets_the_basis() {
        assert_eq!(Strokes::parse("", 1).unwrap().spec(), "strokes");
        let t = Strokes::parse("8", 1).unwrap();
        assert_eq!(t.spec(), "strokes:8");
        assert_eq!(t.encoding().parameter_dim(), 16);
        assert!(Strokes::parse("1", 1).is_err());
        assert!(Strokes::parse("x", 1).is_err());
    }
}
