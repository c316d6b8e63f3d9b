//! The `bo-ucb` run optimiser: a GP surrogate of the reward over (x, s) — x the
//! searched parameters (weights, or a latent point), s the context — and the next
//! trial by maximizing UCB at the requested context (c-GPLVM paper, Algorithm 1;
//! BO-CPS of Metzen/Fabisch).
//!
//! The state stored in a snapshot holds the settings, the search box, the fitted
//! kernel and the target standardization of the last refit. The surrogate itself
//! is rebuilt from the observations (completed trials and rewarded
//! demonstrations), which the service reads from the database; inputs are scaled
//! to the unit cube by the search box and the context bounds, so the kernel's
//! length-scales and the acquisition search live in [0, 1]^(P + C).

use std::borrow::Cow;

use faer::Mat;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

use crate::bo::{self, AcquisitionSettings, BoError, Kappa, Suggestion};
use crate::budget::{Cost, StepKind};
use crate::gp::{Ard, FitSettings, GaussianProcess, GpError, Kernel, Standardization};
use crate::kind::{fields_of, Family, KindSettings, KindState, SamplingOptimizer};
use crate::settings::{from_value_strict, SettingError};
use crate::space::{best_at_nearest_context, SearchBox, StartData};
pub use crate::space::{Greedy, Observation, Pending};

/// Salt of the refit RNG streams, so refits never share a stream with asks.
const REFIT_SEED_SALT: u64 = 0x9E37_79B9_7F4A_7C15;
/// Initial length-scale of every input column (inputs live in the unit cube).
const INITIAL_LENGTHSCALE: f64 = 0.3;
/// Initial noise variance, relative to the standardized targets' unit variance.
const INITIAL_NOISE: f64 = 1e-2;
/// Length-scale bounds of a fit (in unit-cube units): shorter than 1 % of the box
/// is interpolating noise, longer than 100 boxes is a constant.
const LENGTHSCALE_BOUNDS: [f64; 2] = [1e-2, 1e2];
/// Relative nugget ρ of the surrogate (see `gp::regression`): it factors
/// K + ρ·k₀·I. On a smooth noise-free reward the fit drives the noise to its floor
/// (1e-6) and the signal variance to its bound (1e5): cond(K) ≈ N·1e11, and every
/// factorization failed and retried with jitter. With ρ = 1e-8, cond ≤ N·1e8
/// (2e11 at N = 2,000), which a Cholesky factors the first time.
const NUGGET: f64 = 1e-8;
/// Past this many observations the kernel is fitted on a seeded random subset of
/// this size (subset of data); the surrogate still conditions on all of them.
const FIT_SUBSET: usize = 200;
/// Past `refit_every_tell_below`, a refit is also due only once the data grew by
/// 1/`REFIT_GROWTH` of what the last refit saw (10 %), so refits thin out with N.
const REFIT_GROWTH: usize = 10;

/// The BO-CPS kernel of the VTAE paper (Appendix A.4):
/// k = c₁·Matérn(ν = 1.5, ARD) + W + c₂, each hyperparameter's initial value and
/// bounds as the paper gives them.
mod paper {
    /// c₁: initial value and bounds.
    pub const SIGNAL: (f64, [f64; 2]) = (100.0, [1e-3, 1e5]);
    /// Every ARD length-scale: initial value and bounds.
    pub const LENGTHSCALE: (f64, [f64; 2]) = (1.0, [1e-2, 1e2]);
    /// W, the white-noise level: initial value and bounds.
    pub const NOISE: (f64, [f64; 2]) = (1.0, [1e-5, 1e5]);
    /// c₂, the additive constant: initial value and bounds.
    pub const BIAS: (f64, [f64; 2]) = (100.0, [1e-2, 1e5]);
}

/// The stationary kernel of the surrogate (always · constant + white).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KernelChoice {
    /// Squared exponential with ARD length-scales (the default).
    Se,
    /// Matérn 3/2 with ARD length-scales (`bo-cps`).
    Matern32,
    /// Matérn 5/2 with ARD length-scales.
    Matern52,
}

/// How κ of UCB = μ + κσ is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum KappaSchedule {
    /// κ = `kappa` on every ask.
    Fixed,
    /// κ_t = sqrt(2 ln(t^{d/2+2} π² / (3δ))) with t the observations + 1 (Srinivas et al.).
    GpUcb,
}

/// Where the first ask of a run (no completed or pending trial yet) goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoStart {
    /// The origin of the search space (the latent origin; the box centre if 0 is outside).
    Origin,
    /// The centre of the search box.
    Centre,
    /// The best rewarded demonstration among those at the nearest context.
    BestDemonstration,
    /// UCB on the surrogate like any later ask.
    Ucb,
}

/// Named default sets of settings.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BoPreset {
    /// BO-CPS as the VTAE paper configures it (Appendix A.4): the kernel
    /// c₁·Matérn 3/2 ARD + white + c₂ with the paper's initial values and bounds
    /// (the `kernel` setting picks the stationary part, `matern32` by default),
    /// on raw inputs, κ = 2.
    BoCps,
}

/// The coordinates the GP sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InputScaling {
    /// x scaled to the unit cube by the search box, s by the context bounds
    /// (the default): length-scales are fractions of the box.
    UnitCube,
    /// x and s as they are (BO-CPS): length-scales are in the space's own units.
    Raw,
}

/// Settings of `bo-ucb`; every field has a default and unknown keys are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BoUcbSettings {
    /// Preset the other defaults come from, if any.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub preset: Option<BoPreset>,
    /// Stationary kernel (default `se`; `matern32` under `bo-cps`).
    pub kernel: KernelChoice,
    /// The GP's input coordinates (default `unit-cube`; `raw` under `bo-cps`).
    pub inputs: InputScaling,
    /// The box searched, replacing the space's (the task's bounds, or a latent
    /// model's box); its length must be the searched dimension. The VTAE paper
    /// searches [−3, 3]^Q.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub search_box: Option<SearchBox>,
    /// κ of UCB (default 1, the c-GPLVM paper; 2 under `bo-cps`).
    pub kappa: f64,
    /// `fixed` κ (default) or the `gp-ucb` schedule.
    pub kappa_schedule: KappaSchedule,
    /// δ of the GP-UCB schedule, in (0, 1).
    pub delta: f64,
    /// Whether demonstrations that carry a reward join the surrogate's data.
    pub demonstrations: bool,
    /// The first ask; default: the best demonstration when there are rewarded
    /// ones, else the origin.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start: Option<BoStart>,
    /// Refit the kernel on every tell while there are fewer observations than this.
    pub refit_every_tell_below: usize,
    /// Beyond that, refit every this many new observations, or when the
    /// observations grew by 10 % since the last refit if that is later.
    pub refit_every: usize,
    /// Seeded restarts of the hyperparameter fit (besides the warm start).
    pub restarts: usize,
    /// L-BFGS iteration cap of a hyperparameter fit.
    pub fit_iterations: u64,
    /// Quasi-random candidates of the acquisition search.
    pub candidates: usize,
    /// Best candidates refined by bounded L-BFGS.
    pub refine: usize,
    /// L-BFGS iteration cap of one refinement.
    pub refine_iterations: u64,
    /// Wall-clock cap of one acquisition search in milliseconds. It only binds
    /// far beyond the usual few ms (then the ask is no longer a function of the
    /// seed alone); it bounds the time an ask holds its run's ask lock.
    pub acquisition_ms: f64,
}

impl Default for BoUcbSettings {
    fn default() -> Self {
        BoUcbSettings {
            preset: None,
            kernel: KernelChoice::Se,
            inputs: InputScaling::UnitCube,
            search_box: None,
            kappa: 1.0,
            kappa_schedule: KappaSchedule::Fixed,
            delta: 0.1,
            demonstrations: true,
            start: None,
            refit_every_tell_below: 50,
            refit_every: 10,
            restarts: 2,
            fit_iterations: 100,
            candidates: 256,
            refine: 4,
            refine_iterations: 30,
            acquisition_ms: 1000.0,
        }
    }
}

impl BoUcbSettings {
    /// Parses the settings object (without `kind`): a preset's values first, then
    /// every explicit key over them.
    pub fn parse(object: Map<String, Value>) -> Result<BoUcbSettings, SettingError> {
        let mut object = object;
        if let Some(Value::String(preset)) = object.get("preset") {
            if preset == "bo-cps" {
                object
                    .entry("kernel")
                    .or_insert_with(|| Value::String("matern32".into()));
                object.entry("kappa").or_insert_with(|| Value::from(2.0));
                object
                    .entry("inputs")
                    .or_insert_with(|| Value::String("raw".into()));
            }
        }
        let settings: BoUcbSettings = from_value_strict(Value::Object(object))?;
        settings.validate()?;
        Ok(settings)
    }

    fn validate(&self) -> Result<(), SettingError> {
        if !(self.kappa.is_finite() && self.kappa >= 0.0) {
            return Err(SettingError::new("kappa", "must be a finite number ≥ 0"));
        }
        if let Some(b) = &self.search_box {
            if b.lower.is_empty() || b.lower.len() != b.upper.len() {
                return Err(SettingError::new(
                    "search_box",
                    "needs lower and upper of one equal, non-zero length",
                ));
            }
            for (i, (lo, hi)) in b.lower.iter().zip(&b.upper).enumerate() {
                if !(lo.is_finite() && hi.is_finite() && lo < hi) {
                    return Err(SettingError::new(
                        format!("search_box.lower[{i}]"),
                        "must be finite and below search_box.upper",
                    ));
                }
            }
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return Err(SettingError::new("delta", "must be in (0, 1)"));
        }
        for (field, value, max) in [
            (
                "refit_every_tell_below",
                self.refit_every_tell_below,
                100_000,
            ),
            ("refit_every", self.refit_every, 100_000),
            ("candidates", self.candidates, 100_000),
            ("refine", self.refine, 1_000),
        ] {
            if value == 0 || value > max {
                return Err(SettingError::new(field, format!("must be in 1..={max}")));
            }
        }
        if self.refine > self.candidates {
            return Err(SettingError::new("refine", "must not exceed candidates"));
        }
        if !(self.acquisition_ms.is_finite() && self.acquisition_ms > 0.0) {
            return Err(SettingError::new(
                "acquisition_ms",
                "must be a positive number",
            ));
        }
        if self.restarts > 100 {
            return Err(SettingError::new("restarts", "must be at most 100"));
        }
        for (field, value) in [
            ("fit_iterations", self.fit_iterations),
            ("refine_iterations", self.refine_iterations),
        ] {
            if value == 0 || value > 10_000 {
                return Err(SettingError::new(field, "must be in 1..=10000"));
            }
        }
        Ok(())
    }
}

/// Why the surrogate could not answer.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BoUcbError {
    /// The GP could not be built, extended or fitted.
    #[error("surrogate: {0}")]
    Gp(#[from] GpError),
    /// The acquisition search could not run.
    #[error("acquisition: {0}")]
    Acquisition(#[from] BoError),
}

/// What one ask decided, for the run's telemetry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AskReport {
    /// How the point was chosen: `ucb`, or the configured start.
    pub chosen_by: String,
    /// UCB value at the point (absent for a start point).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acquisition: Option<f64>,
    /// Posterior mean there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mean: Option<f64>,
    /// Posterior standard deviation there.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub std: Option<f64>,
    /// κ used.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub kappa: Option<f64>,
    /// Observations in the surrogate.
    pub observations: usize,
    /// Pending trials added as fantasies.
    pub pending: usize,
    /// Time of the acquisition search, in milliseconds.
    pub milliseconds: f64,
}

/// Telemetry of the last refit, reported in the run summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefitTelemetry {
    /// Refits so far (the run's generation).
    pub generation: i64,
    /// Observations the last refit used.
    pub observations: usize,
    /// Log marginal likelihood of the standardized targets after the refit.
    pub log_marginal_likelihood: f64,
    /// The fitted kernel hyperparameters: length-scales per input (unit-cube
    /// units; searched columns first, then the context), signal and noise variance.
    pub hyperparameters: Value,
    /// Milliseconds the refit took.
    pub milliseconds: f64,
}

/// State of a `bo-ucb` run (stored in every snapshot).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoUcbState {
    /// Settings of the run.
    pub settings: BoUcbSettings,
    /// Box of the searched parameters x.
    pub search_box: SearchBox,
    /// Box of the context (the task's context bounds).
    pub context_box: SearchBox,
    /// The surrogate's kernel with the hyperparameters of the last refit.
    pub kernel: Kernel,
    /// Target mean of the last refit (the first ask standardizes by its own data).
    pub target_mean: Option<f64>,
    /// Target scale of the last refit.
    pub target_scale: Option<f64>,
    /// Refits so far.
    pub generation: i64,
    /// Observations at the last refit.
    pub fitted_on: usize,
    /// Telemetry of the last refit.
    pub last_refit: Option<RefitTelemetry>,
    /// Bounds of each kernel hyperparameter in parameter order (BO-CPS); `None`:
    /// the fixed bounds of [`LENGTHSCALE_BOUNDS`] and the GP fit's defaults.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit_bounds: Option<Vec<[f64; 2]>>,
}

impl BoUcbState {
    /// The state of a new run searching `search_box` over contexts in `context_box`.
    pub fn new(settings: BoUcbSettings, search_box: SearchBox, context_box: SearchBox) -> Self {
        let dim = search_box.lower.len() + context_box.lower.len();
        let paper = settings.preset == Some(BoPreset::BoCps);
        let lengthscale = match paper {
            true => paper::LENGTHSCALE.0,
            false => INITIAL_LENGTHSCALE,
        };
        let stationary = Ard::all(dim, lengthscale);
        let stationary = match settings.kernel {
            KernelChoice::Se => Kernel::SeArd(stationary),
            KernelChoice::Matern32 => Kernel::Matern32Ard(stationary),
            KernelChoice::Matern52 => Kernel::Matern52Ard(stationary),
        };
        let (kernel, fit_bounds) = match paper {
            // c₁·M + W + c₂; parameter order c₁, ℓ₁..ℓ_dim, W, c₂.
            true => (
                Kernel::Sum {
                    terms: vec![
                        Kernel::Product {
                            factors: vec![
                                Kernel::Constant {
                                    variance: paper::SIGNAL.0,
                                },
                                stationary,
                            ],
                        },
                        Kernel::White {
                            variance: paper::NOISE.0,
                        },
                        Kernel::Constant {
                            variance: paper::BIAS.0,
                        },
                    ],
                },
                Some(
                    std::iter::once(paper::SIGNAL.1)
                        .chain(std::iter::repeat_n(paper::LENGTHSCALE.1, dim))
                        .chain([paper::NOISE.1, paper::BIAS.1])
                        .collect(),
                ),
            ),
            false => (
                Kernel::Sum {
                    terms: vec![
                        Kernel::Product {
                            factors: vec![Kernel::Constant { variance: 1.0 }, stationary],
                        },
                        Kernel::White {
                            variance: INITIAL_NOISE,
                        },
                    ],
                },
                None,
            ),
        };
        BoUcbState {
            settings,
            search_box,
            context_box,
            kernel,
            target_mean: None,
            target_scale: None,
            generation: 0,
            fitted_on: 0,
            last_refit: None,
            fit_bounds,
        }
    }

    /// Dimension P of the searched parameters.
    pub fn dim(&self) -> usize {
        self.search_box.lower.len()
    }

    /// The GP input of (x, s): both scaled to the unit cube by their boxes, or
    /// as they are with raw inputs.
    fn input(&self, x: &[f64], context: &[f64]) -> Vec<f64> {
        if self.settings.inputs == InputScaling::Raw {
            return x.iter().chain(context).copied().collect();
        }
        let scale = |v: f64, lo: f64, hi: f64| if hi > lo { (v - lo) / (hi - lo) } else { 0.0 };
        let xs = x
            .iter()
            .zip(self.search_box.lower.iter().zip(&self.search_box.upper))
            .map(|(v, (lo, hi))| scale(*v, *lo, *hi));
        let ss = context
            .iter()
            .zip(self.context_box.lower.iter().zip(&self.context_box.upper))
            .map(|(v, (lo, hi))| scale(*v, *lo, *hi));
        xs.chain(ss).collect()
    }

    /// x from its GP coordinates (unit cube, or raw), clamped into the box.
    fn unscale(&self, u: &[f64]) -> Vec<f64> {
        if self.settings.inputs == InputScaling::Raw {
            return u
                .iter()
                .zip(self.search_box.lower.iter().zip(&self.search_box.upper))
                .map(|(u, (lo, hi))| u.clamp(*lo, *hi))
                .collect();
        }
        u.iter()
            .zip(self.search_box.lower.iter().zip(&self.search_box.upper))
            .map(|(u, (lo, hi))| (lo + u * (hi - lo)).clamp(*lo, *hi))
            .collect()
    }

    /// The surrogate on `observations` (the kernel and standardization of the last
    /// refit), or `None` without observations.
    pub fn surrogate(
        &self,
        observations: &[Observation],
    ) -> Result<Option<GaussianProcess>, GpError> {
        if observations.is_empty() {
            return Ok(None);
        }
        let inputs: Vec<Vec<f64>> = observations
            .iter()
            .map(|o| self.input(&o.x, &o.context))
            .collect();
        let x = Mat::from_fn(inputs.len(), inputs[0].len(), |i, j| inputs[i][j]);
        let y: Vec<f64> = observations.iter().map(|o| o.reward).collect();
        let standardization = match (self.target_mean, self.target_scale) {
            (Some(mean), Some(scale)) => Standardization { mean, scale },
            _ => Standardization::of(&y),
        };
        GaussianProcess::conditioned(self.kernel.clone(), x.as_ref(), &y, standardization, NUGGET)
            .map(Some)
    }

    /// Adds observations to a surrogate built on a prefix of the same data, in O(N²)
    /// per observation.
    pub fn extend(
        &self,
        gp: &mut GaussianProcess,
        observations: &[Observation],
    ) -> Result<(), GpError> {
        for o in observations {
            gp.push(&self.input(&o.x, &o.context), o.reward)?;
        }
        Ok(())
    }

    /// Whether a tell that brings the observations to `n` refits the kernel: on
    /// every new observation below `refit_every_tell_below`, then every
    /// `refit_every` or every 10 % growth, whichever is sparser (never on fewer
    /// than 2).
    pub fn refit_due(&self, n: usize) -> bool {
        let s = &self.settings;
        let gap = s.refit_every.max(self.fitted_on / REFIT_GROWTH);
        n >= 2 && n != self.fitted_on && (n < s.refit_every_tell_below || n >= self.fitted_on + gap)
    }

    /// Refits the kernel hyperparameters on `observations` (warm-started from the
    /// current ones, plus seeded restarts) and the target standardization. Past
    /// [`FIT_SUBSET`] observations the hyperparameters are fitted on a seeded
    /// random subset of that size, and the standardization is that of all of them.
    pub fn refit(&mut self, observations: &[Observation], seed: u64) -> Result<(), GpError> {
        let started = std::time::Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ REFIT_SEED_SALT);
        rng.set_stream(self.generation as u64 + 1);
        let subset = fit_subset(observations, FIT_SUBSET, &mut rng);
        let Some(mut gp) = self.surrogate(&subset)? else {
            return Ok(());
        };
        let fit = FitSettings {
            restarts: self.settings.restarts,
            max_iters: self.settings.fit_iterations,
            lengthscale_bounds: LENGTHSCALE_BOUNDS,
            param_bounds: self.fit_bounds.clone(),
            ..FitSettings::default()
        };
        let report = gp.fit(&fit, &mut rng)?;
        self.kernel = gp.kernel().clone();
        let standardization = match subset.len() < observations.len() {
            true => Standardization::of(&observations.iter().map(|o| o.reward).collect::<Vec<_>>()),
            false => gp.standardization(),
        };
        self.target_mean = Some(standardization.mean);
        self.target_scale = Some(standardization.scale);
        self.generation += 1;
        self.fitted_on = observations.len();
        self.last_refit = Some(RefitTelemetry {
            generation: self.generation,
            observations: observations.len(),
            log_marginal_likelihood: report.log_marginal_likelihood,
            hyperparameters: hyperparameters(&self.kernel),
            milliseconds: started.elapsed().as_secs_f64() * 1e3,
        });
        Ok(())
    }

    /// The search box in GP coordinates: the unit cube, or the box itself.
    fn gp_box(&self) -> (Vec<f64>, Vec<f64>) {
        match self.settings.inputs {
            InputScaling::Raw => (self.search_box.lower.clone(), self.search_box.upper.clone()),
            InputScaling::UnitCube => (vec![0.0; self.dim()], vec![1.0; self.dim()]),
        }
    }

    fn acquisition_settings(&self) -> AcquisitionSettings {
        AcquisitionSettings {
            candidates: self.settings.candidates,
            refine: self.settings.refine,
            max_iters: self.settings.refine_iterations,
            time_budget_ms: self.settings.acquisition_ms,
        }
    }

    /// The start point of the first ask, or `None` to use UCB.
    fn start_point(
        &self,
        observations: &[Observation],
        context: &[f64],
    ) -> Option<(Vec<f64>, &'static str)> {
        let origin_or_centre = || {
            let inside = self
                .search_box
                .lower
                .iter()
                .zip(&self.search_box.upper)
                .all(|(lo, hi)| *lo <= 0.0 && 0.0 <= *hi);
            if inside {
                (vec![0.0; self.dim()], "origin")
            } else {
                (self.search_box.centre(), "centre")
            }
        };
        let best = || {
            let scale: Vec<f64> = self
                .context_box
                .lower
                .iter()
                .zip(&self.context_box.upper)
                .map(|(lo, hi)| if hi > lo { hi - lo } else { 1.0 })
                .collect();
            let points: Vec<(&[f64], f64)> = observations
                .iter()
                .map(|o| (o.context.as_slice(), o.reward))
                .collect();
            best_at_nearest_context(&points, context, &scale)
                .map(|i| (observations[i].x.clone(), "best-demonstration"))
        };
        match self.settings.start {
            Some(BoStart::Ucb) => None,
            Some(BoStart::Centre) => Some((self.search_box.centre(), "centre")),
            Some(BoStart::Origin) => Some(origin_or_centre()),
            Some(BoStart::BestDemonstration) => best().or_else(|| Some(origin_or_centre())),
            None => best().or_else(|| Some(origin_or_centre())),
        }
    }

    /// The next point to try at `context`: the start point on a run's first ask
    /// (`first` — no trial completed or pending yet), otherwise the UCB maximizer
    /// on the surrogate `gp` (built on `observations`) with every pending trial
    /// added as a kriging-believer fantasy. `rng` seeds the multi-start.
    pub fn suggest(
        &self,
        gp: Option<&GaussianProcess>,
        observations: &[Observation],
        pending: &[Pending],
        context: &[f64],
        first: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Vec<f64>, AskReport), BoUcbError> {
        let started = std::time::Instant::now();
        let report = |chosen_by: &str, s: Option<&Suggestion>, kappa: Option<f64>| AskReport {
            chosen_by: chosen_by.to_owned(),
            acquisition: s.map(|s| s.value),
            mean: s.map(|s| s.mean),
            std: s.map(|s| s.std),
            kappa,
            observations: observations.len(),
            pending: pending.len(),
            milliseconds: started.elapsed().as_secs_f64() * 1e3,
        };
        if first {
            if let Some((x, how)) = self.start_point(observations, context) {
                return Ok((x, report(how, None, None)));
            }
        }
        let fantasies: Vec<Vec<f64>> = pending
            .iter()
            .map(|p| self.input(&p.x, &p.context))
            .collect();
        let surrogate = match (gp, fantasies.is_empty()) {
            (Some(gp), true) => Cow::Borrowed(gp),
            (Some(gp), false) => Cow::Owned(gp.with_fantasies(rows(&fantasies).as_ref())?),
            // Only pending points: a prior GP believing the prior mean at each of them.
            (None, false) => Cow::Owned(GaussianProcess::conditioned(
                self.kernel.clone(),
                rows(&fantasies).as_ref(),
                &vec![0.0; fantasies.len()],
                Standardization {
                    mean: 0.0,
                    scale: 1.0,
                },
                NUGGET,
            )?),
            (None, true) => {
                let (x, how) = self
                    .start_point(observations, context)
                    .unwrap_or_else(|| (self.search_box.centre(), "centre"));
                return Ok((x, report(how, None, None)));
            }
        };
        let kappa = match self.settings.kappa_schedule {
            KappaSchedule::Fixed => Kappa::Fixed {
                value: self.settings.kappa,
            },
            KappaSchedule::GpUcb => Kappa::GpUcb {
                delta: self.settings.delta,
            },
        }
        .at(observations.len() + 1, surrogate.dim());
        let gp_context = self.input(&[], context);
        let (lower, upper) = self.gp_box();
        let best = bo::maximize_ucb(
            &surrogate,
            &gp_context,
            &lower,
            &upper,
            kappa,
            &self.acquisition_settings(),
            rng,
        )?;
        Ok((
            self.unscale(&best.x),
            report("ucb", Some(&best), Some(kappa)),
        ))
    }

    /// The policy at `context`: the argmax of the posterior mean, or the start
    /// point without observations.
    pub fn greedy(
        &self,
        gp: Option<&GaussianProcess>,
        observations: &[Observation],
        context: &[f64],
        rng: &mut ChaCha8Rng,
    ) -> Result<Greedy, BoUcbError> {
        let Some(gp) = gp else {
            let (x, _) = self
                .start_point(observations, context)
                .unwrap_or_else(|| (self.search_box.centre(), "centre"));
            return Ok(Greedy {
                x,
                mean: None,
                std: None,
            });
        };
        let gp_context = self.input(&[], context);
        let (lower, upper) = self.gp_box();
        let best = bo::maximize_mean(
            gp,
            &gp_context,
            &lower,
            &upper,
            &self.acquisition_settings(),
            rng,
        )?;
        Ok(Greedy {
            x: self.unscale(&best.x),
            mean: Some(best.mean),
            std: Some(best.std),
        })
    }
}

impl KindSettings for BoUcbSettings {
    type State = BoUcbState;

    fn parse(_kind: &'static str, object: Map<String, Value>) -> Result<Self, SettingError> {
        BoUcbSettings::parse(object)
    }

    fn kind(&self) -> &'static str {
        "bo-ucb"
    }

    fn fields(&self) -> Map<String, Value> {
        fields_of(self)
    }

    fn costs(&self, data: &StartData<'_>) -> Vec<Cost> {
        let inputs = (data.parameter_dim + data.context_dim) as f64;
        // Rewarded demonstrations are the first observations (an upper bound:
        // only the rewarded ones join).
        let n = if self.demonstrations {
            data.demonstrations.len() as f64
        } else {
            0.0
        };
        let candidates = self.candidates as f64;
        let subject = format!(
            "a bo-ucb run over {inputs} inputs with {} candidates and {n} demonstrations",
            self.candidates
        );
        // An ask's time is capped by acquisition_ms; its memory is the candidate
        // set and their cross-covariances to the observations.
        let ask = Cost {
            subject: subject.clone(),
            field: "candidates",
            working_numbers: candidates * (inputs + n + 2.0) + 2.0 * n * n,
            stored_numbers: 6.0 * inputs + 16.0,
            flops: 0.0,
            step: StepKind::Request,
            way_out: "use fewer candidates, or search a latent space of the task (POST /v1/tasks/{task_id}/models)",
        };
        // A refit: each L-BFGS iteration factors the kernel matrix of the fitted
        // subset (at most FIT_SUBSET observations) and forms the gradient of every
        // hyperparameter.
        let fitted = n.min(FIT_SUBSET as f64);
        let per_iteration = fitted.powi(3) / 3.0 + 2.0 * fitted * fitted * (inputs + 2.0);
        let refit = Cost {
            subject,
            field: "fit_iterations",
            working_numbers: fitted * fitted * 4.0 + n * inputs,
            stored_numbers: 0.0,
            flops: (self.restarts as f64 + 1.0) * self.fit_iterations as f64 * per_iteration,
            step: StepKind::Fit,
            way_out: "use fewer fit_iterations or restarts, or leave the demonstrations out of the surrogate (demonstrations: false)",
        };
        vec![ask, refit]
    }

    fn start(&self, data: &StartData<'_>) -> Result<BoUcbState, SettingError> {
        let search_box = match &self.search_box {
            Some(b) if b.lower.len() != data.parameter_dim => {
                return Err(SettingError::new(
                    "search_box",
                    format!(
                        "has {} dimensions, the searched space {}",
                        b.lower.len(),
                        data.parameter_dim
                    ),
                ))
            }
            Some(b) => b.clone(),
            None => data.search_box()?,
        };
        Ok(BoUcbState::new(
            self.clone(),
            search_box,
            data.context_box.clone(),
        ))
    }
}

impl KindState for BoUcbState {
    const FAMILY: Family = Family::ModelBased;

    fn generation(&self) -> i64 {
        self.generation
    }

    fn sampling(&self) -> Option<&dyn SamplingOptimizer> {
        None
    }

    fn sampling_mut(&mut self) -> Option<&mut dyn SamplingOptimizer> {
        None
    }
}

/// All of `observations` when there are at most `size`, else `size` of them drawn
/// without replacement by `rng`, in their original order.
fn fit_subset(observations: &[Observation], size: usize, rng: &mut ChaCha8Rng) -> Vec<Observation> {
    if observations.len() <= size {
        return observations.to_vec();
    }
    let mut picked = rand::seq::index::sample(rng, observations.len(), size).into_vec();
    picked.sort_unstable();
    picked
        .into_iter()
        .map(|i| observations[i].clone())
        .collect()
}

fn rows(points: &[Vec<f64>]) -> Mat<f64> {
    Mat::from_fn(points.len(), points.first().map_or(0, Vec::len), |i, j| {
        points[i][j]
    })
}

/// The kernel's hyperparameters as the run summary shows them.
fn hyperparameters(kernel: &Kernel) -> Value {
    let mut out = Map::new();
    collect_hyperparameters(kernel, &mut out);
    Value::Object(out)
}

fn collect_hyperparameters(kernel: &Kernel, out: &mut Map<String, Value>) {
    match kernel {
        Kernel::SeArd(ard) | Kernel::Matern32Ard(ard) | Kernel::Matern52Ard(ard) => {
            out.insert("lengthscales".into(), Value::from(ard.lengthscales.clone()));
        }
        Kernel::Constant { variance } => {
            out.insert("signal_variance".into(), Value::from(*variance));
        }
        Kernel::White { variance } => {
            out.insert("noise_variance".into(), Value::from(*variance));
        }
        Kernel::Sum { terms } => terms.iter().for_each(|k| match k {
            // An additive constant (BO-CPS's c₂), not a signal variance.
            Kernel::Constant { variance } => {
                out.insert("bias_variance".into(), Value::from(*variance));
            }
            k => collect_hyperparameters(k, out),
        }),
        Kernel::Product { factors } => factors.iter().for_each(|k| collect_hyperparameters(k, out)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(settings: BoUcbSettings, lower: f64, upper: f64) -> BoUcbState {
        BoUcbState::new(
            settings,
            SearchBox {
                lower: vec![lower; 2],
                upper: vec![upper; 2],
            },
            SearchBox {
                lower: vec![0.0],
                upper: vec![10.0],
            },
        )
    }

    fn observation(x: [f64; 2], context: f64, reward: f64) -> Observation {
        Observation {
            x: x.to_vec(),
            context: vec![context],
            reward,
        }
    }

    fn first_ask(state: &BoUcbState, observations: &[Observation], context: f64) -> AskReport {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        state
            .suggest(None, observations, &[], &[context], true, &mut rng)
            .unwrap()
            .1
    }

    #[test]
    fn refits_follow_the_schedule() {
        let settings = BoUcbSettings {
            refit_every_tell_below: 5,
            refit_every: 3,
            ..BoUcbSettings::default()
        };
        let mut bo = state(settings, -1.0, 1.0);
        // Never on fewer than 2 observations; on every new one below 5.
        let due: Vec<usize> = (0..5).filter(|&n| bo.refit_due(n)).collect();
        assert_eq!(due, [2, 3, 4]);
        // Not again on the count it was fitted on.
        bo.fitted_on = 4;
        assert!(!bo.refit_due(4));
        assert!(bo.refit_due(3), "below the threshold any new count refits");
        // From 5 on, every 3 observations after the last refit.
        let due: Vec<usize> = (5..12).filter(|&n| bo.refit_due(n)).collect();
        assert_eq!(due, [7, 8, 9, 10, 11]);
        bo.fitted_on = 7;
        let due: Vec<usize> = (5..14).filter(|&n| bo.refit_due(n)).collect();
        assert_eq!(due, [10, 11, 12, 13]);
    }

    #[test]
    fn refits_thin_out_as_the_data_grows() {
        let mut bo = state(BoUcbSettings::default(), -1.0, 1.0);
        bo.fitted_on = 60;
        assert!(
            !bo.refit_due(69) && bo.refit_due(70),
            "every 10 while 10 % is less"
        );
        bo.fitted_on = 500;
        assert!(!bo.refit_due(549) && bo.refit_due(550), "every 10 % beyond");
    }

    #[test]
    fn a_refit_past_the_subset_size_fits_a_seeded_subset() {
        let observations: Vec<Observation> = (0..FIT_SUBSET + 40)
            .map(|i| {
                let t = i as f64 / (FIT_SUBSET + 40) as f64;
                let x = [2.0 * t - 1.0, (7.0 * t).sin()];
                observation(x, 10.0 * (3.0 * t).fract(), -x[0] * x[0] - 0.5 * x[1])
            })
            .collect();
        let settings = BoUcbSettings {
            restarts: 0,
            fit_iterations: 20,
            ..BoUcbSettings::default()
        };
        let refit = |seed| {
            let mut bo = state(settings.clone(), -1.0, 1.0);
            bo.refit(&observations, seed).unwrap();
            bo
        };
        let (a, b) = (refit(3), refit(3));
        assert_eq!(a.kernel, b.kernel, "deterministic given the seed");
        assert_ne!(a.kernel, refit(4).kernel, "the subset follows the seed");
        assert_eq!(a.fitted_on, FIT_SUBSET + 40);
        // The standardization is that of all observations.
        let all = Standardization::of(&observations.iter().map(|o| o.reward).collect::<Vec<_>>());
        assert_eq!(
            (a.target_mean, a.target_scale),
            (Some(all.mean), Some(all.scale))
        );
        // The surrogate conditions on every observation.
        assert_eq!(
            a.surrogate(&observations).unwrap().unwrap().n_points(),
            FIT_SUBSET + 40
        );
    }

    #[test]
    fn a_refit_records_the_count_it_was_fitted_on() {
        let mut bo = state(BoUcbSettings::default(), -1.0, 1.0);
        let observations: Vec<Observation> = (0..6)
            .map(|i| {
                let x = -1.0 + 0.4 * i as f64;
                observation([x, -x], i as f64, -x * x)
            })
            .collect();
        bo.refit(&observations, 3).unwrap();
        assert_eq!((bo.generation, bo.fitted_on), (1, 6));
        assert!(!bo.refit_due(6) && bo.refit_due(7));
        let refit = bo.last_refit.as_ref().unwrap();
        assert_eq!((refit.generation, refit.observations), (1, 6));
        assert!(refit.log_marginal_likelihood.is_finite());
    }

    #[test]
    fn the_first_ask_starts_from_the_configured_point() {
        let demos = [
            observation([0.5, 0.5], 1.0, -3.0),
            observation([-0.5, 0.2], 1.0, -1.0),
            observation([0.9, 0.9], 9.0, 5.0),
        ];
        // Default: the best demonstration at the nearest context, else the origin.
        let bo = state(BoUcbSettings::default(), -1.0, 1.0);
        let (x, report) = {
            let mut rng = ChaCha8Rng::seed_from_u64(1);
            bo.suggest(None, &demos, &[], &[2.0], true, &mut rng)
                .unwrap()
        };
        assert_eq!(
            (x, report.chosen_by.as_str()),
            (vec![-0.5, 0.2], "best-demonstration")
        );
        assert_eq!(first_ask(&bo, &demos, 8.0).chosen_by, "best-demonstration");
        assert_eq!(first_ask(&bo, &[], 2.0).chosen_by, "origin");
        // The origin outside the box falls back to its centre.
        let shifted = state(BoUcbSettings::default(), 1.0, 3.0);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (x, report) = shifted
            .suggest(None, &[], &[], &[2.0], true, &mut rng)
            .unwrap();
        assert_eq!((x, report.chosen_by.as_str()), (vec![2.0, 2.0], "centre"));
        for (start, chosen_by) in [
            (BoStart::Centre, "centre"),
            (BoStart::Origin, "origin"),
            (BoStart::BestDemonstration, "best-demonstration"),
        ] {
            let bo = state(
                BoUcbSettings {
                    start: Some(start),
                    ..BoUcbSettings::default()
                },
                -1.0,
                1.0,
            );
            assert_eq!(
                first_ask(&bo, &demos, 2.0).chosen_by,
                chosen_by,
                "{start:?}"
            );
        }
    }

    #[test]
    fn ucb_start_and_later_asks_run_the_acquisition() {
        let demos = [
            observation([0.5, 0.5], 1.0, -3.0),
            observation([-0.5, 0.2], 1.0, -1.0),
        ];
        let ucb = state(
            BoUcbSettings {
                start: Some(BoStart::Ucb),
                ..BoUcbSettings::default()
            },
            -1.0,
            1.0,
        );
        let gp = ucb.surrogate(&demos).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (x, report) = ucb
            .suggest(gp.as_ref(), &demos, &[], &[2.0], true, &mut rng)
            .unwrap();
        assert_eq!(report.chosen_by, "ucb");
        assert!(report.acquisition.is_some_and(f64::is_finite));
        assert!(x.iter().all(|v| (-1.0..=1.0).contains(v)), "{x:?}");
        // Not the first ask: UCB even with a start point configured.
        let bo = state(BoUcbSettings::default(), -1.0, 1.0);
        let gp = bo.surrogate(&demos).unwrap();
        let (_, report) = bo
            .suggest(gp.as_ref(), &demos, &[], &[2.0], false, &mut rng)
            .unwrap();
        assert_eq!((report.chosen_by.as_str(), report.observations), ("ucb", 2));
    }

    fn paper_state(lower: f64, upper: f64) -> BoUcbState {
        let settings = BoUcbSettings::parse(
            serde_json::json!({"preset": "bo-cps"})
                .as_object()
                .unwrap()
                .clone(),
        )
        .unwrap();
        state(settings, lower, upper)
    }

    #[test]
    fn the_bo_cps_preset_is_the_vtae_papers_configuration() {
        let bo = paper_state(-3.0, 3.0);
        let s = &bo.settings;
        assert_eq!(
            (s.kernel, s.kappa, s.inputs),
            (KernelChoice::Matern32, 2.0, InputScaling::Raw)
        );
        // c₁·Matérn 3/2 (ℓ = 1 on every column) + white (1) + c₂ (100), c₁ = 100.
        assert_eq!(bo.kernel, Kernel::paper_bo_cps(3));
        let bounds = bo.fit_bounds.clone().unwrap();
        assert_eq!(
            bounds,
            vec![
                [1e-3, 1e5],
                [1e-2, 1e2],
                [1e-2, 1e2],
                [1e-2, 1e2],
                [1e-5, 1e5],
                [1e-2, 1e5]
            ]
        );
        assert_eq!(bounds.len(), bo.kernel.n_params());
        // Explicit keys still win over the preset's.
        let settings = BoUcbSettings::parse(
            serde_json::json!({"preset": "bo-cps", "kappa": 1.5, "inputs": "unit-cube"})
                .as_object()
                .unwrap()
                .clone(),
        )
        .unwrap();
        assert_eq!(
            (settings.kappa, settings.inputs),
            (1.5, InputScaling::UnitCube)
        );
        // Without the preset: the kernel and bounds of before.
        assert!(state(BoUcbSettings::default(), -1.0, 1.0)
            .fit_bounds
            .is_none());
    }

    #[test]
    fn a_bo_cps_refit_stays_inside_the_papers_bounds_and_asks_inside_the_box() {
        let mut bo = paper_state(-3.0, 3.0);
        let observations: Vec<Observation> = (0..15)
            .map(|i| {
                let x = -2.8 + 0.4 * i as f64;
                let s = (i % 5) as f64 * 2.0;
                observation([x, 0.5 * x], s, -(x - 1.0).powi(2) - 0.1 * s)
            })
            .collect();
        bo.refit(&observations, 7).unwrap();
        let bounds = bo.fit_bounds.clone().unwrap();
        let params = bo.kernel.log_params();
        for (p, [lo, hi]) in params.iter().zip(&bounds) {
            let v = p.exp();
            assert!(
                *lo * (1.0 - 1e-9) <= v && v <= *hi * (1.0 + 1e-9),
                "{v} outside [{lo}, {hi}]"
            );
        }
        let hyper = &bo.last_refit.as_ref().unwrap().hyperparameters;
        assert!(hyper["bias_variance"].is_f64() && hyper["signal_variance"].is_f64());
        // Raw inputs: the GP sees (x, s) as they are, and the suggestion is in the box.
        assert_eq!(bo.input(&[1.5, -2.0], &[4.0]), vec![1.5, -2.0, 4.0]);
        let gp = bo.surrogate(&observations).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let (x, report) = bo
            .suggest(gp.as_ref(), &observations, &[], &[4.0], false, &mut rng)
            .unwrap();
        assert_eq!(report.chosen_by, "ucb");
        assert!(x.iter().all(|v| (-3.0..=3.0).contains(v)), "{x:?}");
        // The reward peaks at x₀ = 1: the greedy policy finds it.
        let greedy = bo
            .greedy(gp.as_ref(), &observations, &[4.0], &mut rng)
            .unwrap();
        assert!((greedy.x[0] - 1.0).abs() < 0.3, "{:?}", greedy.x);
    }

    #[test]
    fn an_explicit_search_box_is_validated_and_replaces_the_spaces_box() {
        let parse = |v: serde_json::Value| BoUcbSettings::parse(v.as_object().unwrap().clone());
        let ok =
            parse(serde_json::json!({"search_box": {"lower": [-3, -3], "upper": [3, 3]}})).unwrap();
        for (bad, field) in [
            (
                serde_json::json!({"lower": [1], "upper": [0]}),
                "search_box.lower[0]",
            ),
            (serde_json::json!({"lower": [], "upper": []}), "search_box"),
            (
                serde_json::json!({"lower": [0, 0], "upper": [1]}),
                "search_box",
            ),
        ] {
            let e = parse(serde_json::json!({ "search_box": bad })).unwrap_err();
            assert_eq!(e.field, field, "{e:?}");
        }
        let context_box = SearchBox {
            lower: vec![0.0],
            upper: vec![1.0],
        };
        let data = |dim| StartData {
            parameter_dim: dim,
            context_dim: 1,
            bounds: None,
            context_box: &context_box,
            demonstrations: &[],
            start_from: None,
            seed: 1,
        };
        let started = ok.start(&data(2)).unwrap();
        assert_eq!(started.search_box.lower, vec![-3.0, -3.0]);
        assert_eq!(ok.start(&data(3)).unwrap_err().field, "search_box");
    }
}
