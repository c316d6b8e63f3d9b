//! Contextual benchmark functions (`sphere`, `rosenbrock`): x = θ + G s with
//! G ~ N(0, 1)^{n×C} fixed by the task seed, s ~ U[1, 2]^C, reward −f(x).

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Normal, StandardNormal};

use super::{stream_rng, ContextDim, Demo, Encoding, Motion, Outcome, TaskModel};

/// Context range of every dimension (the tetherball study's choice).
const CONTEXT_RANGE: (f64, f64) = (1.0, 2.0);
/// Default sizes n × C (the tetherball study's first benchmark).
const DEFAULT_SIZE: (usize, usize) = (15, 1);
/// Parameter bounds ±this on every θ_i (our choice, wide enough for every G s).
const PARAM_BOUND: f64 = 10.0;
/// Standard deviation of the demonstrator's error around the optimum θ*(s) (ours).
const DEMO_NOISE: f64 = 0.5;
/// Stream of the task seed that draws G.
const G_STREAM: u64 = 0x6_6;
/// Context names (C ≤ 8 in the studies; more are numbered s8, s9, ...).
const CONTEXT_NAMES: [&str; 8] = ["s0", "s1", "s2", "s3", "s4", "s5", "s6", "s7"];

/// Which function.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Function {
    /// f(x) = Σ x_i².
    Sphere,
    /// f(x) = Σ 100(x_{i+1} − x_i²)² + (1 − x_i)².
    Rosenbrock,
}

impl Function {
    /// f(x).
    pub fn value(self, x: &[f64]) -> f64 {
        match self {
            Function::Sphere => x.iter().map(|v| v * v).sum(),
            Function::Rosenbrock => x
                .windows(2)
                .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
                .sum(),
        }
    }

    /// The minimizer x*.
    fn optimum(self) -> f64 {
        match self {
            Function::Sphere => 0.0,
            Function::Rosenbrock => 1.0,
        }
    }
}

/// A contextual benchmark function.
#[derive(Debug, Clone, PartialEq)]
pub struct Benchmark {
    function: Function,
    n: usize,
    c: usize,
    /// G, row-major n × C.
    g: Vec<f64>,
}

impl Benchmark {
    /// The benchmark `function` with n parameters and C contexts, G from `seed`.
    pub fn new(function: Function, n: usize, c: usize, seed: u64) -> Self {
        let mut rng = stream_rng(seed, G_STREAM);
        let g = (0..n * c).map(|_| rng.sample(StandardNormal)).collect();
        Self { function, n, c, g }
    }

    /// Parses `name` with args `""` or `"NxC"`.
    pub fn parse(name: &str, args: &str, seed: u64) -> anyhow::Result<Self> {
        let function = match name {
            "sphere" => Function::Sphere,
            _ => Function::Rosenbrock,
        };
        let (n, c) = match args {
            "" => DEFAULT_SIZE,
            _ => {
                let (n, c) = args
                    .split_once('x')
                    .ok_or_else(|| anyhow::anyhow!("{name}:{args}: expected {name}:NxC"))?;
                (n.parse()?, c.parse()?)
            }
        };
        anyhow::ensure!(
            n >= 2 && c <= CONTEXT_NAMES.len(),
            "{name}: need n ≥ 2 and C ≤ 8"
        );
        Ok(Self::new(function, n, c, seed))
    }

    /// x = θ + G s.
    fn x(&self, theta: &[f64], s: &[f64]) -> Vec<f64> {
        (0..self.n)
            .map(|i| {
                theta[i]
                    + (0..self.c)
                        .map(|j| self.g[i * self.c + j] * s[j])
                        .sum::<f64>()
            })
            .collect()
    }
}

impl TaskModel for Benchmark {
    fn spec(&self) -> String {
        let name = match self.function {
            Function::Sphere => "sphere",
            Function::Rosenbrock => "rosenbrock",
        };
        format!("{name}:{}x{}", self.n, self.c)
    }

    /// None: the thesis starts its function benchmarks from a random mean (A = 0, b ~ N(0, I)).
    fn default_demonstrations(&self) -> usize {
        0
    }

    fn context(&self) -> Vec<ContextDim> {
        CONTEXT_NAMES[..self.c]
            .iter()
            .map(|name| ContextDim {
                name,
                lower: CONTEXT_RANGE.0,
                upper: CONTEXT_RANGE.1,
            })
            .collect()
    }

    fn encoding(&self) -> Encoding {
        Encoding::Raw { dim: self.n }
    }

    fn bounds(&self) -> Option<(Vec<f64>, Vec<f64>)> {
        Some((vec![-PARAM_BOUND; self.n], vec![PARAM_BOUND; self.n]))
    }

    fn sample_context(&self, rng: &mut ChaCha8Rng) -> Vec<f64> {
        (0..self.c)
            .map(|_| rng.random_range(CONTEXT_RANGE.0..=CONTEXT_RANGE.1))
            .collect()
    }

    /// The optimum θ*(s) = x* − G s plus N(0, 0.5²) error per parameter.
    fn demonstrations(&self, n: usize, rng: &mut ChaCha8Rng) -> Vec<Demo> {
        let noise = Normal::new(0.0, DEMO_NOISE).expect("positive deviation");
        (0..n)
            .map(|_| {
                let s = self.sample_context(rng);
                let zero = vec![0.0; self.n];
                let gs = self.x(&zero, &s);
                let theta = gs
                    .iter()
                    .map(|v| {
                        (self.function.optimum() - v + rng.sample(noise))
                            .clamp(-PARAM_BOUND, PARAM_BOUND)
                    })
                    .collect();
                Demo {
                    context: s,
                    motion: Motion::Params(theta),
                    label: "optimum+noise".into(),
                    image: None,
                }
            })
            .collect()
    }

    /// Noise-free: the generator is not used.
    fn simulate(&self, motion: &Motion, context: &[f64], _rng: &mut ChaCha8Rng) -> Outcome {
        let Motion::Params(theta) = motion else {
            unreachable!("benchmark tasks are raw-encoded")
        };
        Outcome {
            reward: -self.function.value(&self.x(theta, context)),
            success: None,
        }
    }

    fn duration(&self) -> f64 {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn optimum_is_linear_in_the_context() {
        for function in [Function::Sphere, Function::Rosenbrock] {
            let task = Benchmark::new(function, 8, 4, 9);
            let s = [1.2, 1.9, 1.5, 1.0];
            let gs = task.x(&[0.0; 8], &s);
            let theta: Vec<f64> = gs.iter().map(|v| function.optimum() - v).collect();
            let out = task.episode(&theta, None, &s, 0);
            assert!(out.reward.abs() < 1e-20, "{function:?}: {}", out.reward);
            let worse = task.episode(&[0.0; 8], None, &s, 0);
            assert!(worse.reward < -0.1);
        }
        assert_eq!(Function::Rosenbrock.value(&[0.0, 0.0]), 1.0);
    }

    #[test]
    fn g_is_fixed_by_the_seed() {
        let a = Benchmark::parse("sphere", "20x2", 4).unwrap();
        assert_eq!(a, Benchmark::parse("sphere", "20x2", 4).unwrap());
        assert_ne!(a, Benchmark::parse("sphere", "20x2", 5).unwrap());
        assert_eq!(a.spec(), "sphere:20x2");
        assert!(Benchmark::parse("sphere", "20", 4).is_err());
    }

    #[test]
    fn demonstrations_are_near_the_optimum() {
        let task = Benchmark::new(Function::Sphere, 15, 1, 2);
        let demos = task.demonstrations(20, &mut stream_rng(2, 0));
        let mean_reward: f64 = super::super::test_util::demo_outcomes(&task, &demos)
            .iter()
            .map(|o| o.reward)
            .sum::<f64>()
            / 20.0;
        // E f = n σ² = 15 × 0.25 = 3.75.
        assert!(mean_reward > -6.0 && mean_reward < -2.0, "{mean_reward}");
    }
}
