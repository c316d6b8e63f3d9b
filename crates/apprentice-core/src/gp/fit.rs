//! Hyperparameter fitting: maximize the log marginal likelihood of the
//! standardized targets over the log hyperparameters by L-BFGS with analytic
//! gradients, inside per-kind log bounds (box reparametrisation, see
//! `optim`), warm-started from the current values, plus seeded restarts
//! drawn log-uniformly in a data-scaled box inside the bounds (see
//! `restart_box`); the best start wins.

use faer::MatRef;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::dense::{self, Rows};
use super::kernel::{Kernel, ParamKind};
use super::regression::{
    conditioning, lml_dk, lml_value, GaussianProcess, GpError, Standardization,
};
use crate::lbfgs::{minimize_in_box, CostTolerance, Lbfgs};
use crate::linalg;

/// L-BFGS memory of the box-bounded minimizations (hyperparameter fits and the
/// acquisition refinements of [`crate::bo`]).
pub(crate) const BOX_MEMORY: usize = 7;
/// L-BFGS stops at this gradient norm of the LML (in the box coordinates)...
const FIT_TOL_GRAD: f64 = 1e-6;
/// ...or when the LML changes by less than this in an iteration.
const FIT_TOL_COST: f64 = 1e-9;

macro_rules! defaults {
    ($($name:ident: $ty:ty = $value:expr;)*) => { $(fn $name() -> $ty { $value })* };
}
defaults! {
    default_restarts: usize = 2;
    default_max_iters: u64 = 100;
    default_lengthscale_bounds: [f64; 2] = [1e-5, 1e5];
    default_variance_bounds: [f64; 2] = [1e-5, 1e5];
    default_noise_bounds: [f64; 2] = [1e-6, 1e5];
}

/// Settings of [`GaussianProcess::fit`]. Bounds are on the plain values (the
/// targets are standardized, so variance and noise bounds are relative to the
/// targets' variance).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitSettings {
    /// Random restarts besides the warm start (default 2).
    #[serde(default = "default_restarts")]
    pub restarts: usize,
    /// L-BFGS iterations per start (default 100).
    #[serde(default = "default_max_iters")]
    pub max_iters: u64,
    /// Bounds of every length-scale (default 1e-5..1e5, scikit-learn's).
    #[serde(default = "default_lengthscale_bounds")]
    pub lengthscale_bounds: [f64; 2],
    /// Bounds of every constant variance (default 1e-5..1e5).
    #[serde(default = "default_variance_bounds")]
    pub variance_bounds: [f64; 2],
    /// Bounds of every white-noise variance (default 1e-6..1e5: a noise floor
    /// of 1e-6 of the targets' variance).
    #[serde(default = "default_noise_bounds")]
    pub noise_bounds: [f64; 2],
    /// Bounds of each hyperparameter in the kernel's parameter order, replacing
    /// the three per-kind bounds above when given (e.g. BO-CPS bounds its two
    /// constant kernels differently); its length must be the kernel's number of
    /// parameters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub param_bounds: Option<Vec<[f64; 2]>>,
}

impl Default for FitSettings {
    fn default() -> Self {
        FitSettings {
            restarts: default_restarts(),
            max_iters: default_max_iters(),
            lengthscale_bounds: default_lengthscale_bounds(),
            variance_bounds: default_variance_bounds(),
            noise_bounds: default_noise_bounds(),
            param_bounds: None,
        }
    }
}

impl FitSettings {
    /// Checks every setting; the error names the offending field.
    pub fn validate(&self) -> Result<(), GpError> {
        if self.max_iters == 0 {
            return Err(GpError::Setting {
                field: "max_iters",
                message: "must be at least 1",
            });
        }
        let each = self
            .param_bounds
            .iter()
            .flatten()
            .map(|b| ("param_bounds", *b));
        for (field, [lo, hi]) in [
            ("lengthscale_bounds", self.lengthscale_bounds),
            ("variance_bounds", self.variance_bounds),
            ("noise_bounds", self.noise_bounds),
        ]
        .into_iter()
        .chain(each)
        {
            if !(lo.is_finite() && hi.is_finite() && lo > 0.0 && lo <= hi) {
                return Err(GpError::Setting {
                    field,
                    message: "must be [low, high] with 0 < low <= high, finite",
                });
            }
        }
        Ok(())
    }

    /// Lower and upper log bounds of each hyperparameter of `kernel`.
    fn log_bounds(&self, kernel: &Kernel) -> Result<(Vec<f64>, Vec<f64>), GpError> {
        if let Some(bounds) = &self.param_bounds {
            if bounds.len() != kernel.n_params() {
                return Err(GpError::Setting {
                    field: "param_bounds",
                    message: "must have one entry per kernel hyperparameter",
                });
            }
            return Ok(bounds.iter().map(|[lo, hi]| (lo.ln(), hi.ln())).unzip());
        }
        Ok(kernel
            .param_kinds()
            .into_iter()
            .map(|kind| {
                let [lo, hi] = match kind {
                    ParamKind::Lengthscale { .. } => self.lengthscale_bounds,
                    ParamKind::Variance => self.variance_bounds,
                    ParamKind::Noise => self.noise_bounds,
                };
                (lo.ln(), hi.ln())
            })
            .unzip())
    }
}

/// The log box restarts are drawn from, inside the bounds `lower`..`upper`: a
/// length-scale within [0.1, 10] × the range of its input column (1 for a constant
/// column), a constant variance within [0.1, 10] and a noise within [1e-4, 0.1]
/// (the targets are standardized).
///
/// Deliberately narrower than the bounds (scikit-learn draws from the whole
/// bounds box): starts at length-scales of 1e±5 sit on flat plateaus of the LML,
/// and with few points such a start can win with a degenerate fit (all
/// length-scales at a bound) that later warm starts never leave.
fn restart_box(kernel: &Kernel, x: Rows<'_>, lower: &[f64], upper: &[f64]) -> (Vec<f64>, Vec<f64>) {
    kernel
        .param_kinds()
        .into_iter()
        .enumerate()
        .map(|(i, kind)| {
            let (lo, hi) = match kind {
                ParamKind::Lengthscale { column } => {
                    let values = (0..x.n).map(|r| x.row(r)[column]);
                    let min = values.clone().fold(f64::INFINITY, f64::min);
                    let max = values.fold(f64::NEG_INFINITY, f64::max);
                    let range = if max > min { max - min } else { 1.0 };
                    (0.1 * range, 10.0 * range)
                }
                ParamKind::Variance => (0.1, 10.0),
                ParamKind::Noise => (1e-4, 0.1),
            };
            (
                lo.ln().clamp(lower[i], upper[i]),
                hi.ln().clamp(lower[i], upper[i]),
            )
        })
        .unzip()
}

/// What a fit did.
#[derive(Debug, Clone, PartialEq)]
pub struct FitReport {
    /// LML at the warm start (the hyperparameters before the fit, clamped into the
    /// bounds), on the refreshed standardization; −∞ if it could not be evaluated.
    pub initial_log_marginal_likelihood: f64,
    /// LML at the chosen hyperparameters.
    pub log_marginal_likelihood: f64,
    /// Which start won: 0 the warm start, i ≥ 1 the i-th restart.
    pub best_start: usize,
    /// LML evaluations over all starts.
    pub evaluations: usize,
}

/// LML of the standardized targets `yt` under K + ρ·k₀·I (ρ = `nugget`, see
/// the regression module) and its gradient in the log parameters, `None` where
/// the covariance cannot be factored.
fn lml_and_gradient(
    kernel: &Kernel,
    x: Rows<'_>,
    yt: &[f64],
    log_params: &[f64],
    nugget: f64,
) -> Option<(f64, Vec<f64>)> {
    let mut kernel = kernel.clone();
    kernel.set_log_params(log_params).ok()?;
    let n = x.n;
    let (mut k, leaves) = kernel.matrix_with_leaves(x);
    let diagonal = conditioning(&kernel, nugget);
    (0..n).for_each(|i| k[i + i * n] += diagonal);
    let (chol, _) = linalg::jittered_cholesky(MatRef::from_column_major_slice(&k, n, n)).ok()?;
    let l = dense::col_major(chol.as_ref());
    let mut alpha = yt.to_vec();
    linalg::forward_solve(&l, &mut alpha);
    linalg::backward_solve(&l, &mut alpha);
    let lml = lml_value(yt, &alpha, chol.as_ref());
    let g = lml_dk(chol.as_ref(), &alpha);
    let mut dtheta = Vec::with_capacity(kernel.n_params());
    kernel.backprop_raw(x, &g, 1.0, &mut dtheta, None, Some(&mut leaves.iter()));
    if nugget > 0.0 {
        // d(ρ·k₀·tr G)/d log θ = ρ·tr G·dk₀/d log θ.
        let trace: f64 = (0..n).map(|i| g[i + i * n]).sum();
        dtheta
            .iter_mut()
            .zip(kernel.prior_variance_log_grad())
            .for_each(|(d, v)| *d += nugget * trace * v);
    }
    Some((lml, dtheta))
}

impl GaussianProcess {
    /// Refits the hyperparameters by maximizing the LML (see the module doc), after
    /// re-standardizing the targets from all current data (pushed points included).
    /// The kernel's hyperparameters become the best found; the warm start is the
    /// current values, so the LML never drops below theirs (clamped to the bounds).
    /// Deterministic given `rng`'s state.
    pub fn fit<R: Rng>(
        &mut self,
        settings: &FitSettings,
        rng: &mut R,
    ) -> Result<FitReport, GpError> {
        settings.validate()?;
        self.standardization = Standardization::of(&self.y);
        let yt = self.standardized_targets();
        let rows = self.rows();
        let (lower, upper) = settings.log_bounds(&self.kernel)?;
        let warm: Vec<f64> = self
            .kernel
            .log_params()
            .iter()
            .zip(lower.iter().zip(&upper))
            .map(|(v, (lo, hi))| v.clamp(*lo, *hi))
            .collect();
        let nugget = self.nugget();
        let objective = |p: &[f64], grad: &mut [f64]| {
            let (lml, g) = lml_and_gradient(&self.kernel, rows, &yt, p, nugget)?;
            grad.iter_mut().zip(&g).for_each(|(o, v)| *o = -v);
            Some(-lml)
        };
        let initial = lml_and_gradient(&self.kernel, rows, &yt, &warm, nugget)
            .map_or(f64::NEG_INFINITY, |(v, _)| v);
        let budget = Lbfgs {
            memory: BOX_MEMORY,
            max_iters: settings.max_iters,
            max_evaluations: 3 * settings.max_iters as usize + 20,
            deadline: None,
            tol_grad: FIT_TOL_GRAD,
            tol_cost: CostTolerance::Absolute(FIT_TOL_COST),
            stall: None,
        };
        let (start_lo, start_hi) = restart_box(&self.kernel, rows, &lower, &upper);
        let mut best: Option<(f64, Vec<f64>, usize)> = None;
        let mut evaluations = 0;
        for start in 0..=settings.restarts {
            let x0: Vec<f64> = if start == 0 {
                warm.clone()
            } else {
                start_lo
                    .iter()
                    .zip(&start_hi)
                    .map(|(lo, hi)| {
                        if lo < hi {
                            rng.random_range(*lo..*hi)
                        } else {
                            *lo
                        }
                    })
                    .collect()
            };
            if let Some(m) = minimize_in_box(objective, &x0, &lower, &upper, &budget, &|_| false) {
                evaluations += m.evaluations;
                if best.as_ref().is_none_or(|(v, _, _)| m.value < *v) {
                    best = Some((m.value, m.x, start));
                }
            }
        }
        let (_, params, best_start) = best.unwrap_or((f64::INFINITY, warm, 0));
        self.kernel.set_log_params(&params)?;
        self.refactor()?;
        Ok(FitReport {
            initial_log_marginal_likelihood: initial,
            log_marginal_likelihood: self.log_marginal_likelihood(),
            best_start,
            evaluations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::kernel::Ard;
    use crate::gp::regression::tests::data;
    use faer::Mat;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use serde::Deserialize;

    #[derive(Deserialize)]
    struct Fixture {
        cases: Vec<Case>,
    }

    #[derive(Deserialize)]
    struct Case {
        name: String,
        kernel: String,
        x: Vec<Vec<f64>>,
        y: Vec<f64>,
        constant: f64,
        lengthscales: Vec<f64>,
        noise: f64,
        x_test: Vec<Vec<f64>>,
        mean: Vec<f64>,
        std: Vec<f64>,
        lml: f64,
        fitted_lml: f64,
    }

    fn fixture() -> Fixture {
        serde_json::from_str(include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/gp_sklearn.json"
        )))
        .unwrap()
    }

    fn rows(v: &[Vec<f64>]) -> Mat<f64> {
        Mat::from_fn(v.len(), v[0].len(), |i, j| v[i][j])
    }

    /// sklearn's `ConstantKernel * base + WhiteKernel`.
    fn kernel_of(case: &Case) -> Kernel {
        let ard = Ard::all(case.lengthscales.len(), 1.0);
        let ard = Ard {
            lengthscales: case.lengthscales.clone(),
            ..ard
        };
        let base = match case.kernel.as_str() {
            "se-ard" => Kernel::SeArd(ard),
            "matern32-ard" => Kernel::Matern32Ard(ard),
            "matern52-ard" => Kernel::Matern52Ard(ard),
            other => panic!("unknown kernel {other}"),
        };
        Kernel::Sum {
            terms: vec![
                Kernel::Product {
                    factors: vec![
                        Kernel::Constant {
                            variance: case.constant,
                        },
                        base,
                    ],
                },
                Kernel::White {
                    variance: case.noise,
                },
            ],
        }
    }

    #[test]
    fn matches_scikit_learn_at_fixed_hyperparameters() {
        for case in fixture().cases {
            let x = rows(&case.x);
            let gp = GaussianProcess::new(kernel_of(&case), x.as_ref(), &case.y).unwrap();
            assert_eq!(gp.jitter(), 0.0);
            let lml = gp.log_marginal_likelihood();
            assert!(
                (lml - case.lml).abs() < 1e-8 * (1.0 + case.lml.abs()),
                "{}: LML {lml} vs {}",
                case.name,
                case.lml
            );
            let (means, vars) = gp.predict_batch(rows(&case.x_test).as_ref());
            for i in 0..means.len() {
                let rel = (means[i] - case.mean[i]).abs() / case.mean[i].abs().max(1e-3);
                assert!(rel < 1e-8, "{}: mean {i} off by {rel}", case.name);
                // sklearn's std includes the white noise (kernel.diag).
                let var = vars[i] + gp.noise_variance();
                let reference = case.std[i] * case.std[i];
                let rel = (var - reference).abs() / reference;
                assert!(rel < 1e-8, "{}: variance {i} off by {rel}", case.name);
            }
        }
    }

    #[test]
    fn fit_reaches_scikit_learns_optimum() {
        for case in fixture().cases {
            let x = rows(&case.x);
            let mut gp = GaussianProcess::new(kernel_of(&case), x.as_ref(), &case.y).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let settings = FitSettings {
                restarts: 5,
                ..FitSettings::default()
            };
            let report = gp.fit(&settings, &mut rng).unwrap();
            assert!((report.initial_log_marginal_likelihood - case.lml).abs() < 1e-8);
            assert!(report.log_marginal_likelihood >= report.initial_log_marginal_likelihood);
            assert!(
                report.log_marginal_likelihood >= case.fitted_lml - 1e-3,
                "{}: fitted LML {} vs sklearn's {}",
                case.name,
                report.log_marginal_likelihood,
                case.fitted_lml
            );
            assert!((gp.log_marginal_likelihood() - report.log_marginal_likelihood).abs() < 1e-12);
        }
    }

    #[test]
    fn fit_is_deterministic_and_respects_bounds() {
        let (x, y) = data(25, 2, 21);
        let settings = FitSettings {
            noise_bounds: [0.1, 1.0],
            lengthscale_bounds: [0.2, 3.0],
            ..FitSettings::default()
        };
        let run = || {
            let mut gp = GaussianProcess::new(Kernel::default_se(2), x.as_ref(), &y).unwrap();
            let report = gp
                .fit(&settings, &mut ChaCha8Rng::seed_from_u64(5))
                .unwrap();
            (gp.kernel().log_params(), report)
        };
        let (p1, r1) = run();
        let (p2, r2) = run();
        assert_eq!(p1, p2);
        assert_eq!(r1, r2);
        let kinds = Kernel::default_se(2).param_kinds();
        for (v, kind) in p1.iter().zip(kinds) {
            let [lo, hi] = match kind {
                ParamKind::Lengthscale { .. } => settings.lengthscale_bounds,
                ParamKind::Variance => settings.variance_bounds,
                ParamKind::Noise => settings.noise_bounds,
            };
            assert!(*v >= lo.ln() - 1e-12 && *v <= hi.ln() + 1e-12);
        }
        // The data is nearly noise-free, so the noise sits on its lower bound.
        assert!((p1[3] - 0.1f64.ln()).abs() < 1e-6, "{p1:?}");
        // A refit from the optimum stays there.
        let mut kernel = Kernel::default_se(2);
        kernel.set_log_params(&p1).unwrap();
        let mut gp = GaussianProcess::new(kernel, x.as_ref(), &y).unwrap();
        let again = FitSettings {
            restarts: 0,
            ..settings.clone()
        };
        let r = gp.fit(&again, &mut ChaCha8Rng::seed_from_u64(6)).unwrap();
        assert!((r.log_marginal_likelihood - r1.log_marginal_likelihood).abs() < 1e-6);
    }

    #[test]
    fn the_nuggets_lml_gradient_matches_finite_differences() {
        let (x, y) = data(12, 3, 4);
        let xs = dense::row_major(x.as_ref());
        let rows = Rows {
            data: &xs,
            n: 12,
            d: 3,
        };
        let yt: Vec<f64> = {
            let s = Standardization::of(&y);
            y.iter().map(|v| (v - s.mean) / s.scale).collect()
        };
        let nugget = 1e-2;
        for kernel in [
            Kernel::default_se(3),
            Kernel::bo_cps(3),
            Kernel::paper_bo_cps(3),
        ] {
            let theta: Vec<f64> = kernel.log_params().iter().map(|v| v - 0.3).collect();
            let (_, analytic) = lml_and_gradient(&kernel, rows, &yt, &theta, nugget).unwrap();
            let h = 1e-6;
            let numeric: Vec<f64> = (0..theta.len())
                .map(|p| {
                    let at = |delta: f64| {
                        let mut t = theta.clone();
                        t[p] += delta;
                        lml_and_gradient(&kernel, rows, &yt, &t, nugget).unwrap().0
                    };
                    (at(h) - at(-h)) / (2.0 * h)
                })
                .collect();
            let e = crate::gp::kernel::tests::rel_err(&analytic, &numeric);
            assert!(e < 1e-6, "{kernel:?}: LML gradient error {e}");
            // The nugget changes the likelihood (it is part of the model).
            let plain = lml_and_gradient(&kernel, rows, &yt, &theta, 0.0).unwrap().0;
            let conditioned = lml_and_gradient(&kernel, rows, &yt, &theta, nugget)
                .unwrap()
                .0;
            assert!((plain - conditioned).abs() > 1e-6);
        }
    }

    #[test]
    fn settings_defaults_and_validation() {
        let parsed: FitSettings = serde_json::from_value(serde_json::json!({})).unwrap();
        assert_eq!(parsed, FitSettings::default());
        let parsed: FitSettings =
            serde_json::from_value(serde_json::json!({"restarts": 0, "noise_bounds": [1e-4, 1]}))
                .unwrap();
        assert_eq!(parsed.restarts, 0);
        assert_eq!(parsed.noise_bounds, [1e-4, 1.0]);
        assert!(serde_json::from_value::<FitSettings>(serde_json::json!({"bogus": 1})).is_err());
        let bad = FitSettings {
            variance_bounds: [1.0, 0.5],
            ..FitSettings::default()
        };
        assert!(matches!(
            bad.validate(),
            Err(GpError::Setting {
                field: "variance_bounds",
                ..
            })
        ));
        let bad = FitSettings {
            max_iters: 0,
            ..FitSettings::default()
        };
        assert!(bad.validate().is_err());
    }
}
