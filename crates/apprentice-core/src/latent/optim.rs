//! Unconstrained minimization by argmin's L-BFGS (More–Thuente line search),
//! driven one iteration at a time so that a callback can watch and stop it.
//!
//! argmin's `Executor` runs to the end and its observers must be `'static`, so
//! the loop of `Executor::run` is written out here (init, termination checks,
//! `next_iter`, best-state update). The best point of every evaluation is kept,
//! also when argmin stops with an error (its line search failing).

use std::cell::RefCell;

use argmin::core::{
    CostFunction, Error as ArgminError, Gradient, IterState, Problem, Solver, State,
    TerminationStatus,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

/// L-BFGS memory.
const MEMORY: usize = 10;
/// Gradient-norm tolerance of L-BFGS.
const TOL_GRAD: f64 = 1e-8;
/// An iteration changing the cost by less than this, relative to max(1, |f(x0)|), stops.
const REL_TOL_COST: f64 = 1e-11;
/// Evaluations allowed per iteration (the line search has no limit of its own).
const EVALUATIONS_PER_ITER: usize = 20;

/// Limits and tolerances of one minimization.
pub(super) struct Budget {
    /// L-BFGS iterations.
    pub max_iters: usize,
    /// Stop once the best value has improved by less than this over the last
    /// [`STALL_WINDOW`] iterations (0: only the iteration cap and L-BFGS's own
    /// tolerances stop).
    pub stall_tolerance: f64,
}

/// Iterations over which [`Budget::stall_tolerance`] is judged.
pub(super) const STALL_WINDOW: usize = 10;

/// The best point seen.
pub(super) struct Minimum {
    /// Its coordinates.
    pub x: Vec<f64>,
    /// The objective's report (second output) at that point.
    pub report: f64,
    /// Completed L-BFGS iterations.
    pub iterations: usize,
    /// Whether the callback stopped the run.
    pub stopped: bool,
}

struct Work {
    evaluations: usize,
    max_evaluations: usize,
    last_x: Vec<f64>,
    last_grad: Vec<f64>,
    best: Option<(f64, f64, Vec<f64>)>,
}

struct Wrapped<F> {
    f: F,
    work: RefCell<Work>,
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<(f64, f64)>> Wrapped<F> {
    fn visit(&self, x: &[f64]) -> Result<f64, ArgminError> {
        let work = &mut *self.work.borrow_mut();
        if work.evaluations >= work.max_evaluations || x.iter().any(|v| !v.is_finite()) {
            return Err(ArgminError::msg(
                "evaluation budget spent or non-finite step",
            ));
        }
        work.evaluations += 1;
        let mut grad = vec![0.0; x.len()];
        let (value, report) = (self.f)(x, &mut grad)
            .filter(|(v, _)| v.is_finite() && grad.iter().all(|g| g.is_finite()))
            .ok_or_else(|| ArgminError::msg("objective could not be evaluated"))?;
        work.last_grad = grad;
        work.last_x.clear();
        work.last_x.extend_from_slice(x);
        if work.best.as_ref().is_none_or(|(b, _, _)| value < *b) {
            work.best = Some((value, report, x.to_vec()));
        }
        Ok(value)
    }
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<(f64, f64)>> CostFunction for &Wrapped<F> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, x: &Vec<f64>) -> Result<f64, ArgminError> {
        self.visit(x)
    }
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<(f64, f64)>> Gradient for &Wrapped<F> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, x: &Vec<f64>) -> Result<Vec<f64>, ArgminError> {
        if self.work.borrow().last_x != *x {
            self.visit(x)?;
        }
        Ok(self.work.borrow().last_grad.clone())
    }
}

/// Minimizes `f` from `x0`. `f(x, grad)` returns `(value, report)` and writes the
/// gradient of `value`, or `None` where it cannot be evaluated; `report` is any
/// number to hand to `progress(iteration, report at the best point)`, which is
/// called after each iteration and stops the run by returning `false`.
/// Returns `None` if no evaluation succeeded.
pub(super) fn minimize<F>(
    f: F,
    x0: Vec<f64>,
    budget: &Budget,
    progress: &mut dyn FnMut(usize, f64) -> bool,
) -> Option<Minimum>
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, f64)>,
{
    let n = x0.len();
    let wrapped = Wrapped {
        f,
        work: RefCell::new(Work {
            evaluations: 0,
            max_evaluations: EVALUATIONS_PER_ITER * budget.max_iters + 10,
            last_x: vec![f64::NAN; n],
            last_grad: vec![0.0; n],
            best: None,
        }),
    };
    let (iterations, stopped) = run(&wrapped, x0, budget, progress);
    let work = wrapped.work.into_inner();
    work.best.map(|(_, report, x)| Minimum {
        x,
        report,
        iterations,
        stopped,
    })
}

/// argmin's iteration state and solver for `Vec<f64>` parameters.
type Iter = IterState<Vec<f64>, Vec<f64>, (), (), (), f64>;
type Lbfgs = LBFGS<MoreThuenteLineSearch<Vec<f64>, Vec<f64>, f64>, Vec<f64>, Vec<f64>, f64>;

/// The loop of argmin's `Executor::run` with a callback; returns (iterations, stopped).
fn run<F: Fn(&[f64], &mut [f64]) -> Option<(f64, f64)>>(
    wrapped: &Wrapped<F>,
    x0: Vec<f64>,
    budget: &Budget,
    progress: &mut dyn FnMut(usize, f64) -> bool,
) -> (usize, bool) {
    let mut problem = Problem::new(wrapped);
    let Ok(first) = wrapped.visit(&x0) else {
        return (0, false);
    };
    let tol_cost = REL_TOL_COST * first.abs().max(1.0);
    let Ok(mut solver) = LBFGS::new(MoreThuenteLineSearch::new(), MEMORY)
        .with_tolerance_grad(TOL_GRAD)
        .and_then(|s| s.with_tolerance_cost(tol_cost))
    else {
        return (0, false);
    };
    let state = Iter::new().param(x0).max_iters(budget.max_iters as u64);
    let Ok((mut state, _)) = solver.init(&mut problem, state) else {
        return (0, false);
    };
    state.update();
    let mut iterations = 0;
    // The best value after each iteration, the last STALL_WINDOW + 1 of them.
    let mut recent = std::collections::VecDeque::with_capacity(STALL_WINDOW + 1);
    recent.push_back(first);
    loop {
        if !state.terminated() {
            let status =
                <Lbfgs as Solver<&Wrapped<F>, Iter>>::terminate_internal(&mut solver, &state);
            if let TerminationStatus::Terminated(reason) = status {
                state = state.terminate_with(reason);
            }
        }
        if state.terminated() {
            return (iterations, false);
        }
        match solver.next_iter(&mut problem, state) {
            Ok((next, _)) => state = next,
            Err(_) => return (iterations, false),
        }
        state.update();
        state.increment_iter();
        iterations += 1;
        let (best, report) = wrapped
            .work
            .borrow()
            .best
            .as_ref()
            .map_or((f64::NAN, f64::NAN), |b| (b.0, b.1));
        if !progress(iterations, report) {
            return (iterations, true);
        }
        recent.push_back(best);
        if recent.len() > STALL_WINDOW {
            let old = recent.pop_front().expect("non-empty");
            if old - best < budget.stall_tolerance {
                return (iterations, false);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rosenbrock(x: &[f64], g: &mut [f64]) -> Option<(f64, f64)> {
        let (a, b) = (x[0], x[1]);
        g[0] = -2.0 * (1.0 - a) - 400.0 * a * (b - a * a);
        g[1] = 200.0 * (b - a * a);
        let v = (1.0 - a).powi(2) + 100.0 * (b - a * a).powi(2);
        Some((v, -v))
    }

    #[test]
    fn minimizes_rosenbrock_and_reports_progress() {
        let mut seen = Vec::new();
        let m = minimize(
            rosenbrock,
            vec![-1.2, 1.0],
            &Budget {
                max_iters: 500,
                stall_tolerance: 0.0,
            },
            &mut |i, r| {
                seen.push((i, r));
                true
            },
        )
        .unwrap();
        assert!(
            (m.x[0] - 1.0).abs() < 1e-5 && (m.x[1] - 1.0).abs() < 1e-5,
            "{:?}",
            m.x
        );
        assert!(!m.stopped);
        assert_eq!(seen.len(), m.iterations);
        assert!(seen.iter().enumerate().all(|(k, (i, _))| *i == k + 1));
        // The report is that of the best point: non-decreasing here.
        assert!(seen.windows(2).all(|w| w[1].1 >= w[0].1));
        let mut g = [0.0; 2];
        assert_eq!(m.report, rosenbrock(&m.x, &mut g).unwrap().1);
    }

    #[test]
    fn callback_stops_and_failures_give_none() {
        let m = minimize(
            rosenbrock,
            vec![-1.2, 1.0],
            &Budget {
                max_iters: 500,
                stall_tolerance: 0.0,
            },
            &mut |i, _| i < 3,
        )
        .unwrap();
        assert!(m.stopped);
        assert_eq!(m.iterations, 3);
        let fail = |_: &[f64], _: &mut [f64]| None;
        assert!(minimize(
            fail,
            vec![0.0],
            &Budget {
                max_iters: 5,
                stall_tolerance: 0.0
            },
            &mut |_, _| true
        )
        .is_none());
    }

    #[test]
    fn a_stalled_run_stops_after_the_window() {
        // f(x0) = 24.2, so no window can gain 100: that tolerance stops after
        // exactly one window; a tiny one runs on to the minimum.
        let run = |stall_tolerance: f64| {
            let budget = Budget {
                max_iters: 500,
                stall_tolerance,
            };
            minimize(rosenbrock, vec![-1.2, 1.0], &budget, &mut |_, _| true).unwrap()
        };
        let stalled = run(100.0);
        assert_eq!(stalled.iterations, STALL_WINDOW);
        assert!(!stalled.stopped);
        let full = run(1e-30);
        assert!(full.iterations > STALL_WINDOW && (full.x[0] - 1.0).abs() < 1e-5);
    }
}
