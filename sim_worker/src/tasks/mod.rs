//! Task models: each simulated skill with its context distribution,
//! parameterization, reward, success criterion and expert demonstrator.

pub mod benchmark;
pub mod feeding;
pub mod fullbody;
pub mod reaching;
pub mod shoe;
pub mod strokes;
pub mod tetherball;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use crate::sim::render::Image;
use apprentice_core::primitives::{Dmp, Promp};

/// One named context dimension with its bounds.
#[derive(Debug, Clone, PartialEq)]
pub struct ContextDim {
    /// Name of the variable.
    pub name: &'static str,
    /// Lower bound.
    pub lower: f64,
    /// Upper bound.
    pub upper: f64,
}

/// How a task's parameters turn into a motion (the server's encodings, from `apprentice-core`).
#[derive(Debug, Clone, PartialEq)]
pub enum Encoding {
    /// The parameters are the policy itself.
    Raw {
        /// Parameter dimension.
        dim: usize,
    },
    /// Normalized Gaussian basis over time.
    Promp {
        /// The basis.
        promp: Promp,
        /// Degrees of freedom.
        dof: usize,
        /// Steps of a trajectory.
        steps: usize,
        /// Time step (s).
        dt: f64,
    },
    /// A DMP with fixed start and goal.
    Dmp {
        /// The DMP.
        dmp: Dmp,
        /// Steps of a trajectory.
        steps: usize,
        /// Time step (s).
        dt: f64,
        /// Start position.
        start: Vec<f64>,
        /// Goal position.
        goal: Vec<f64>,
    },
}

impl Encoding {
    /// Parameter dimension D.
    pub fn parameter_dim(&self) -> usize {
        match self {
            Encoding::Raw { dim } => *dim,
            Encoding::Promp { promp, dof, .. } => promp.n_basis * dof,
            Encoding::Dmp { dmp, start, .. } => dmp.n_basis * start.len(),
        }
    }

    /// The motion of a trial: its trajectory when the server sent one, otherwise
    /// the weights decoded here with the server's own primitives.
    pub fn motion(&self, weights: &[f64], trajectory: Option<Vec<Vec<f64>>>) -> Motion {
        match (self, trajectory) {
            (Encoding::Raw { .. }, _) => Motion::Params(weights.to_vec()),
            (_, Some(t)) => Motion::Trajectory(t),
            (
                Encoding::Promp {
                    promp, dof, steps, ..
                },
                None,
            ) => Motion::Trajectory(
                promp
                    .decode(weights, *dof, *steps)
                    .unwrap_or_else(|e| panic!("weights that do not fit the ProMP: {e}")),
            ),
            (
                Encoding::Dmp {
                    dmp,
                    steps,
                    dt,
                    start,
                    goal,
                },
                None,
            ) => Motion::Trajectory(
                dmp.decode(weights, start, goal, *steps, *dt)
                    .unwrap_or_else(|e| panic!("weights that do not fit the DMP: {e}")),
            ),
        }
    }

    /// Parameters of a demonstrated motion, encoded as the server encodes an
    /// uploaded trajectory.
    pub fn encode(&self, motion: &Motion) -> Vec<f64> {
        match (self, motion) {
            (_, Motion::Params(w)) => w.clone(),
            (Encoding::Promp { promp, .. }, Motion::Trajectory(t)) => {
                promp.encode(t).unwrap_or_else(|e| {
                    panic!("a demonstrator's trajectory the ProMP cannot fit: {e}")
                })
            }
            (Encoding::Dmp { dmp, dt, .. }, Motion::Trajectory(t)) => {
                dmp.encode(t, *dt)
                    .unwrap_or_else(|e| {
                        panic!("a demonstrator's trajectory the DMP cannot fit: {e}")
                    })
                    .weights
            }
            (Encoding::Raw { .. }, Motion::Trajectory(_)) => {
                unreachable!("raw tasks demonstrate parameters")
            }
        }
    }

    /// The `encoding` and `trajectory` members of the server's task body.
    fn to_json(&self) -> (Value, Value) {
        match self {
            Encoding::Raw { dim } => (json!({"kind": "raw", "dim": dim}), Value::Null),
            Encoding::Promp {
                promp,
                dof,
                steps,
                dt,
            } => (
                json!({"kind": "promp", "basis": promp.n_basis}),
                json!({"dof": dof, "steps": steps, "dt": dt}),
            ),
            Encoding::Dmp {
                dmp,
                steps,
                dt,
                start,
                goal,
            } => (
                json!({"kind": "dmp", "basis": dmp.n_basis, "alpha": dmp.alpha, "beta": dmp.beta,
                       "alpha_z": dmp.alpha_z, "scale_amplitude": dmp.scale_amplitude,
                       "start": start, "goal": goal}),
                json!({"dof": start.len(), "steps": steps, "dt": dt}),
            ),
        }
    }
}

/// What an episode executes.
#[derive(Debug, Clone, PartialEq)]
pub enum Motion {
    /// Raw parameters (benchmark functions).
    Params(Vec<f64>),
    /// Rows of `dof` values, one per time step.
    Trajectory(Vec<Vec<f64>>),
}

/// A demonstration: a trajectory or weights, its context and the instructor.
#[derive(Debug, Clone, PartialEq)]
pub struct Demo {
    /// Context of the demonstration.
    pub context: Vec<f64>,
    /// What was shown.
    pub motion: Motion,
    /// Instructor or style label.
    pub label: String,
    /// An image of the motion, for tasks that render one.
    pub image: Option<Image>,
}

impl Demo {
    /// The demonstration as an element of the server's upload body.
    pub fn to_json(&self) -> Value {
        let mut body = match &self.motion {
            Motion::Params(w) => {
                json!({"context": self.context, "weights": w, "label": self.label})
            }
            Motion::Trajectory(t) => {
                json!({"context": self.context, "trajectory": t, "label": self.label})
            }
        };
        if let Some(image) = &self.image {
            body["image"] = image.to_json();
        }
        body
    }
}

/// Result of one episode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    /// Reward (higher is better).
    pub reward: f64,
    /// Success by the task's criterion, where it has one.
    pub success: Option<bool>,
}

/// A simulated task.
pub trait TaskModel: Send + Sync {
    /// The spec string this model was built from (e.g. `sphere:15x1`).
    fn spec(&self) -> String;
    /// The context dimensions and their bounds.
    fn context(&self) -> Vec<ContextDim>;
    /// The parameterization.
    fn encoding(&self) -> Encoding;
    /// Optional box bounds on the parameters.
    fn bounds(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        None
    }
    /// Draws a context from the task's distribution.
    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64>;
    /// How many demonstrations `setup` and `adapt` upload by default: the
    /// source paper's count where it gives one (docs/SIM_TASKS.md says which).
    fn default_demonstrations(&self) -> usize;
    /// `n` demonstrations of the expert demonstrator.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo>;
    /// Simulates one episode of `motion` in `context`, drawing any noise from `rng`.
    fn simulate(&self, motion: &Motion, context: &[f64], rng: &mut ChaCha8Rng) -> Outcome;
    /// Simulated duration of an episode (s), for real-time pacing.
    fn duration(&self) -> f64;

    /// One episode: the trial's motion, with the episode's random numbers from a
    /// `ChaCha8Rng` seeded by (task, context, parameters, seed).
    fn episode(
        &self,
        weights: &[f64],
        trajectory: Option<Vec<Vec<f64>>>,
        context: &[f64],
        seed: u64,
    ) -> Outcome {
        let mut rng = episode_rng(&self.spec(), context, weights, seed);
        let motion = self.encoding().motion(weights, trajectory);
        self.simulate(&motion, context, &mut rng)
    }

    /// The body of `POST /v1/tasks` for this task; `seed` is recorded in the
    /// metadata so a worker rebuilds the same model.
    fn definition(&self, seed: u64) -> Value {
        let (encoding, trajectory) = self.encoding().to_json();
        let context: Vec<Value> = self
            .context()
            .iter()
            .map(|c| json!({"name": c.name, "lower": c.lower, "upper": c.upper}))
            .collect();
        let name = self.spec().split(':').next().unwrap_or_default().to_owned();
        let mut body = json!({
            "name": name,
            "context": context,
            "encoding": encoding,
            "metadata": {"sim_task": self.spec(), "sim_seed": seed},
        });
        if !trajectory.is_null() {
            body["trajectory"] = trajectory;
        }
        if let Some((lower, upper)) = self.bounds() {
            body["bounds"] = json!({"lower": lower, "upper": upper});
        }
        body
    }
}

/// FNV-1a over 64-bit words, finished by SplitMix64.
fn mix(words: impl IntoIterator<Item = u64>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for w in words {
        for b in w.to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    let mut z = h.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The per-episode generator, seeded from the task, the context and parameter
/// bits and the episode seed.
pub fn episode_rng(task: &str, context: &[f64], params: &[f64], seed: u64) -> ChaCha8Rng {
    let words = task
        .bytes()
        .map(u64::from)
        .chain(context.iter().map(|c| c.to_bits()))
        .chain(params.iter().map(|p| p.to_bits()))
        .chain([seed]);
    ChaCha8Rng::seed_from_u64(mix(words))
}

/// A generator for stream `index` of `seed` (contexts, demonstrations).
pub fn stream_rng(seed: u64, index: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(mix([seed, index]))
}

/// All task names with a one-line description.
pub const TASKS: &[(&str, &str)] = &[
    (
        "sphere",
        "contextual sphere −‖θ + Gs‖², spec sphere:NxC (default 15x1)",
    ),
    (
        "rosenbrock",
        "contextual Rosenbrock, spec rosenbrock:NxC (default 15x1)",
    ),
    (
        "reaching",
        "UR5 Cartesian reaching to a goal on a line (VTAE)",
    ),
    (
        "feeding",
        "WAM feeding: touch the bowl with the lowest point (c-GPLVM)",
    ),
    ("shoe", "WAM shoe fitting in joint space (c-GPLVM)"),
    (
        "tetherball",
        "BioRob tetherball with a 4-joint DMP, spec tetherball:B (default 5 basis functions; CPS thesis)",
    ),
    (
        "strokes",
        "2-D pen strokes of letter-like templates by many writers, spec strokes:B (motion library thesis)",
    ),
    (
        "fullbody",
        "12-DoF human motion, target clapping while walking, spec fullbody:B (motion library thesis)",
    ),
];

/// Builds a task model from its spec (`name` or `name:args`) and seed.
pub fn from_spec(spec: &str, seed: u64) -> anyhow::Result<Box<dyn TaskModel>> {
    let (name, args) = spec.split_once(':').unwrap_or((spec, ""));
    Ok(match name {
        "sphere" | "rosenbrock" => Box::new(benchmark::Benchmark::parse(name, args, seed)?),
        "reaching" if args.is_empty() => Box::new(reaching::Reaching::new()),
        "feeding" if args.is_empty() => Box::new(feeding::Feeding),
        "shoe" if args.is_empty() => Box::new(shoe::Shoe::new()),
        "tetherball" => Box::new(tetherball::Tetherball::parse(args)?),
        "strokes" => Box::new(strokes::Strokes::parse(args, seed)?),
        "fullbody" => Box::new(fullbody::Fullbody::parse(args)?),
        _ => anyhow::bail!("unknown task {spec:?}; `apprentice-sim tasks` lists them"),
    })
}

#[cfg(test)]
pub(crate) mod test_util {
    use super::*;

    /// Episode outcome of every demonstration, decoded through the task's
    /// encoding the way the server would (encode, then decode).
    pub fn demo_outcomes(task: &dyn TaskModel, demos: &[Demo]) -> Vec<Outcome> {
        let enc = task.encoding();
        demos
            .iter()
            .map(|d| task.episode(&enc.encode(&d.motion), None, &d.context, 0))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_builds_and_describes_itself() {
        for (name, _) in TASKS {
            let task = from_spec(name, 1).unwrap();
            let def = task.definition(1);
            assert_eq!(def["name"], *name);
            assert_eq!(
                def["context"].as_array().unwrap().len(),
                task.context().len()
            );
            let mut rng = stream_rng(1, 0);
            let c = task.sample_context(&mut rng);
            for (v, dim) in c.iter().zip(task.context()) {
                assert!(
                    *v >= dim.lower && *v <= dim.upper,
                    "{name}: {} = {v}",
                    dim.name
                );
            }
        }
        assert!(from_spec("tetherball:1", 1).is_err());
        assert!(from_spec("tetherball:3,rope", 1).is_err());
        assert_eq!(from_spec("tetherball:3", 1).unwrap().spec(), "tetherball:3");
        assert!(from_spec("juggling", 1).is_err());
    }

    #[test]
    fn same_inputs_give_bit_identical_outcomes() {
        for (name, _) in TASKS {
            let task = from_spec(name, 5).unwrap();
            let mut rng = stream_rng(5, 1);
            let demos = task.demonstrations(2, &mut rng);
            let outcomes = test_util::demo_outcomes(task.as_ref(), &demos);
            let again = test_util::demo_outcomes(task.as_ref(), &demos);
            for (a, b) in outcomes.iter().zip(&again) {
                assert_eq!(a.reward.to_bits(), b.reward.to_bits(), "{name}");
                assert_eq!(a.success, b.success);
            }
            // Demonstrations are seeded too.
            let mut rng2 = stream_rng(5, 1);
            assert_eq!(demos, task.demonstrations(2, &mut rng2), "{name}");
        }
    }
}
