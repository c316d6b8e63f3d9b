//! The one adaptor over argmin's L-BFGS (More–Thuente line search): [`minimize`]
//! without bounds, [`minimize_in_box`] within a box.
//!
//! argmin's `Executor` runs to the end and its observers must be `'static`, so
//! the loop of `Executor::run` is written out here (init, termination checks,
//! `next_iter`, best-state update), with a callback after every iteration that
//! can watch and stop the run. The best point of every evaluation is kept, also
//! when argmin stops with an error (its line search failing, or the evaluation
//! budget spent); argmin's line search has no evaluation limit of its own.
//!
//! Bounds are handled by the reparametrisation x = c + h·sin z (c the box centre,
//! h its half-width): the map is smooth and unbounded in z, so plain L-BFGS
//! applies and every iterate is feasible; a bound is reached at z = ±π/2 where
//! dx/dz = 0, so an optimum on the boundary is a stationary point in z. The price
//! is a damped gradient next to a bound, so starts are pulled 0.1 % of the
//! half-width inside the box.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::time::Instant;

use argmin::core::{
    CostFunction, Error as ArgminError, Gradient, IterState, Problem, Solver, State,
    TerminationStatus,
};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

/// A start is pulled this fraction of the half-width inside the box.
const START_MARGIN: f64 = 1e-3;

/// When an iteration's change of the objective stops L-BFGS.
#[derive(Debug, Clone, Copy)]
pub(crate) enum CostTolerance {
    /// A change below this value.
    Absolute(f64),
    /// A change below this fraction of max(1, |f(x0)|); x0 is evaluated once more
    /// before L-BFGS starts, to know f(x0).
    RelativeToStart(f64),
}

/// Stop once the best value has improved by less than `tolerance` over the last
/// `window` iterations.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Stall {
    /// Iterations over which the improvement is judged.
    pub window: usize,
    /// Smallest improvement over `window` iterations that keeps the run going.
    pub tolerance: f64,
}

/// Settings and limits of one minimization.
#[derive(Debug, Clone)]
pub(crate) struct Lbfgs {
    /// L-BFGS memory (pairs of the inverse-Hessian approximation).
    pub memory: usize,
    /// Iteration cap.
    pub max_iters: u64,
    /// Objective evaluations allowed.
    pub max_evaluations: usize,
    /// No evaluation after this instant (the start is always evaluated).
    pub deadline: Option<Instant>,
    /// L-BFGS stops when the gradient norm falls below this (an invalid value
    /// leaves argmin's default).
    pub tol_grad: f64,
    /// L-BFGS stops when an iteration changes the objective by less than this.
    pub tol_cost: CostTolerance,
    /// Optional stop on a stalled best value.
    pub stall: Option<Stall>,
}

/// The best point seen.
#[derive(Debug, Clone)]
pub(crate) struct Minimum<R> {
    /// Its coordinates.
    pub x: Vec<f64>,
    /// Its objective value.
    pub value: f64,
    /// The objective's report (second output) at that point.
    pub report: R,
    /// Completed L-BFGS iterations.
    pub iterations: usize,
    /// Evaluations spent.
    pub evaluations: usize,
    /// Whether the callback stopped the run.
    pub stopped: bool,
    /// argmin's error, when it stopped with one (the best point is still valid).
    pub error: Option<String>,
}

struct Best<R> {
    value: f64,
    report: R,
    x: Vec<f64>,
}

struct Work<R> {
    evaluations: usize,
    grad: Vec<f64>,
    last_x: Vec<f64>,
    last_grad: Vec<f64>,
    best: Option<Best<R>>,
}

struct Wrapped<'a, F, R> {
    f: F,
    settings: &'a Lbfgs,
    work: RefCell<Work<R>>,
}

impl<F, R> Wrapped<'_, F, R>
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, R)>,
    R: Copy,
{
    fn visit(&self, x: &[f64]) -> Result<f64, ArgminError> {
        let work = &mut *self.work.borrow_mut();
        let past_deadline = self.settings.deadline.is_some_and(|d| Instant::now() > d);
        if work.evaluations >= self.settings.max_evaluations
            || (work.evaluations > 0 && past_deadline)
            || x.iter().any(|v| !v.is_finite())
        {
            return Err(ArgminError::msg(
                "evaluation budget spent or non-finite step",
            ));
        }
        work.evaluations += 1;
        work.grad.fill(0.0);
        let (value, report) = (self.f)(x, &mut work.grad)
            .filter(|(v, _)| v.is_finite() && work.grad.iter().all(|g| g.is_finite()))
            .ok_or_else(|| ArgminError::msg("objective could not be evaluated"))?;
        std::mem::swap(&mut work.grad, &mut work.last_grad);
        work.last_x.copy_from_slice(x);
        if work.best.as_ref().is_none_or(|b| value < b.value) {
            work.best = Some(Best {
                value,
                report,
                x: x.to_vec(),
            });
        }
        Ok(value)
    }
}

impl<F, R> CostFunction for &Wrapped<'_, F, R>
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, R)>,
    R: Copy,
{
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, x: &Vec<f64>) -> Result<f64, ArgminError> {
        self.visit(x)
    }
}

impl<F, R> Gradient for &Wrapped<'_, F, R>
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, R)>,
    R: Copy,
{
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
/// gradient of `value` into `grad` (zeroed before each call), or `None` where it
/// cannot be evaluated; `report` is any value to hand to `progress(iteration,
/// report at the best point)`, which is called after each iteration and stops the
/// run by returning `false`. Returns `None` if no evaluation succeeded.
pub(crate) fn minimize<F, R>(
    f: F,
    x0: Vec<f64>,
    settings: &Lbfgs,
    progress: &mut dyn FnMut(usize, R) -> bool,
) -> Option<Minimum<R>>
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, R)>,
    R: Copy,
{
    let n = x0.len();
    let wrapped = Wrapped {
        f,
        settings,
        work: RefCell::new(Work {
            evaluations: 0,
            grad: vec![0.0; n],
            last_x: vec![f64::NAN; n],
            last_grad: vec![0.0; n],
            best: None,
        }),
    };
    let outcome = run(&wrapped, x0, settings, progress);
    let work = wrapped.work.into_inner();
    work.best.map(|best| Minimum {
        x: best.x,
        value: best.value,
        report: best.report,
        iterations: outcome.iterations,
        evaluations: work.evaluations,
        stopped: outcome.stopped,
        error: outcome.error,
    })
}

/// Minimizes `f` over the box [`lower`, `upper`] from `x0` (pulled into the box).
/// `f(x, grad)` returns the value and writes the gradient (zeroed before each
/// call), or `None` where it cannot be evaluated. After each iteration `stop`
/// sees the best point so far (box coordinates) and ends the run by returning
/// `true` (then [`Minimum::stopped`]). Returns the best point evaluated, `None`
/// if none was.
pub(crate) fn minimize_in_box<F>(
    f: F,
    x0: &[f64],
    lower: &[f64],
    upper: &[f64],
    settings: &Lbfgs,
    stop: &dyn Fn(&[f64]) -> bool,
) -> Option<Minimum<()>>
where
    F: Fn(&[f64], &mut [f64]) -> Option<f64>,
{
    let n = x0.len();
    let centre: Vec<f64> = (0..n).map(|i| 0.5 * (lower[i] + upper[i])).collect();
    let half: Vec<f64> = (0..n).map(|i| 0.5 * (upper[i] - lower[i])).collect();
    let to_box = |z: &[f64]| -> Vec<f64> {
        (0..z.len())
            .map(|i| centre[i] + half[i] * z[i].sin())
            .collect()
    };
    let z0: Vec<f64> = (0..n)
        .map(|i| {
            if half[i] > 0.0 {
                let t = (x0[i] - centre[i]) / half[i];
                t.clamp(-1.0 + START_MARGIN, 1.0 - START_MARGIN).asin()
            } else {
                0.0
            }
        })
        .collect();
    // The best point so far in box coordinates, for `stop`.
    let best: RefCell<Option<(f64, Vec<f64>)>> = RefCell::new(None);
    let in_z = |z: &[f64], grad_z: &mut [f64]| {
        let x = to_box(z);
        let mut grad_x = vec![0.0; n];
        let value = f(&x, &mut grad_x)?;
        for i in 0..n {
            grad_z[i] = grad_x[i] * half[i] * z[i].cos();
        }
        let mut best = best.borrow_mut();
        if value.is_finite() && best.as_ref().is_none_or(|(b, _)| value < *b) {
            *best = Some((value, x));
        }
        Some((value, ()))
    };
    let mut go_on = |_, _| best.borrow().as_ref().is_none_or(|(_, x)| !stop(x));
    let mut m = minimize(in_z, z0, settings, &mut go_on)?;
    m.x = to_box(&m.x);
    Some(m)
}

/// How [`run`] ended.
struct Outcome {
    iterations: usize,
    stopped: bool,
    error: Option<String>,
}

/// argmin's iteration state and solver for `Vec<f64>` parameters.
type Iter = IterState<Vec<f64>, Vec<f64>, (), (), (), f64>;
type Solver64 = LBFGS<MoreThuenteLineSearch<Vec<f64>, Vec<f64>, f64>, Vec<f64>, Vec<f64>, f64>;

/// The loop of argmin's `Executor::run` with a callback and the stall stop.
fn run<F, R>(
    wrapped: &Wrapped<'_, F, R>,
    x0: Vec<f64>,
    settings: &Lbfgs,
    progress: &mut dyn FnMut(usize, R) -> bool,
) -> Outcome
where
    F: Fn(&[f64], &mut [f64]) -> Option<(f64, R)>,
    R: Copy,
{
    let mut outcome = Outcome {
        iterations: 0,
        stopped: false,
        error: None,
    };
    let tol_cost = match settings.tol_cost {
        CostTolerance::Absolute(tol) => tol,
        CostTolerance::RelativeToStart(relative) => match wrapped.visit(&x0) {
            Ok(first) => relative * first.abs().max(1.0),
            Err(e) => {
                outcome.error = Some(e.to_string());
                return outcome;
            }
        },
    };
    // Invalid tolerances leave argmin's defaults.
    let solver: Solver64 = LBFGS::new(MoreThuenteLineSearch::new(), settings.memory);
    let solver = solver
        .clone()
        .with_tolerance_grad(settings.tol_grad)
        .unwrap_or(solver);
    let mut solver = solver
        .clone()
        .with_tolerance_cost(tol_cost)
        .unwrap_or(solver);
    let mut problem = Problem::new(wrapped);
    let state = Iter::new().param(x0).max_iters(settings.max_iters);
    let mut state = match solver.init(&mut problem, state) {
        Ok((state, _)) => state,
        Err(e) => {
            outcome.error = Some(e.to_string());
            return outcome;
        }
    };
    state.update();
    let best_value = || {
        wrapped
            .work
            .borrow()
            .best
            .as_ref()
            .map(|b| (b.value, b.report))
    };
    // The best value after each iteration, the last `window` + 1 of them.
    let mut recent = VecDeque::new();
    if let Some((value, _)) = best_value() {
        recent.push_back(value);
    }
    loop {
        if !state.terminated() {
            let status = <Solver64 as Solver<&Wrapped<'_, F, R>, Iter>>::terminate_internal(
                &mut solver,
                &state,
            );
            if let TerminationStatus::Terminated(reason) = status {
                state = state.terminate_with(reason);
            }
        }
        if state.terminated() {
            return outcome;
        }
        match solver.next_iter(&mut problem, state) {
            Ok((next, _)) => state = next,
            Err(e) => {
                outcome.error = Some(e.to_string());
                return outcome;
            }
        }
        state.update();
        state.increment_iter();
        outcome.iterations += 1;
        let Some((best, report)) = best_value() else {
            return outcome;
        };
        if !progress(outcome.iterations, report) {
            outcome.stopped = true;
            return outcome;
        }
        if let Some(stall) = settings.stall {
            recent.push_back(best);
            if recent.len() > stall.window {
                let old = recent.pop_front().expect("non-empty");
                if old - best < stall.tolerance {
                    return outcome;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The settings of the latent fits' tests: no deadline, relative cost tolerance.
    fn unbounded(max_iters: u64, stall_tolerance: f64) -> Lbfgs {
        Lbfgs {
            memory: 10,
            max_iters,
            max_evaluations: 20 * max_iters as usize + 10,
            deadline: None,
            tol_grad: 1e-8,
            tol_cost: CostTolerance::RelativeToStart(1e-11),
            stall: Some(Stall {
                window: 10,
                tolerance: stall_tolerance,
            }),
        }
    }

    fn boxed(max_evaluations: usize) -> Lbfgs {
        Lbfgs {
            memory: 7,
            max_iters: 100,
            max_evaluations,
            deadline: None,
            tol_grad: 1e-10,
            tol_cost: CostTolerance::Absolute(0.0),
            stall: None,
        }
    }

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
            &unbounded(500, 0.0),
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
        assert_eq!(m.value, -m.report);
    }

    #[test]
    fn callback_stops_and_failures_give_none() {
        let m = minimize(
            rosenbrock,
            vec![-1.2, 1.0],
            &unbounded(500, 0.0),
            &mut |i, _| i < 3,
        )
        .unwrap();
        assert!(m.stopped);
        assert_eq!(m.iterations, 3);
        let fail = |_: &[f64], _: &mut [f64]| None::<(f64, ())>;
        assert!(minimize(fail, vec![0.0], &unbounded(5, 0.0), &mut |_, _| true).is_none());
    }

    #[test]
    fn a_stalled_run_stops_after_the_window() {
        // f(x0) = 24.2, so no window can gain 100: that tolerance stops after
        // exactly one window; a tiny one runs on to the minimum.
        let run = |stall_tolerance: f64| {
            minimize(
                rosenbrock,
                vec![-1.2, 1.0],
                &unbounded(500, stall_tolerance),
                &mut |_, _| true,
            )
            .unwrap()
        };
        let stalled = run(100.0);
        assert_eq!(stalled.iterations, 10);
        assert!(!stalled.stopped);
        let full = run(1e-30);
        assert!(full.iterations > 10 && (full.x[0] - 1.0).abs() < 1e-5);
    }

    #[test]
    fn finds_interior_and_boundary_minima_in_a_box() {
        // (x0 − 0.3)² + (x1 − 5)² on [−1, 1]²: minimum at (0.3, 1).
        let f = |x: &[f64], g: &mut [f64]| {
            g[0] = 2.0 * (x[0] - 0.3);
            g[1] = 2.0 * (x[1] - 5.0);
            Some((x[0] - 0.3).powi(2) + (x[1] - 5.0).powi(2))
        };
        let m = minimize_in_box(
            f,
            &[-0.9, 0.0],
            &[-1.0, -1.0],
            &[1.0, 1.0],
            &boxed(500),
            &|_| false,
        )
        .unwrap();
        assert!((m.x[0] - 0.3).abs() < 1e-6, "{:?}", m.x);
        assert!((m.x[1] - 1.0).abs() < 1e-6, "{:?}", m.x);
        assert!(m.evaluations <= 500);
        let mut g = [0.0; 2];
        assert_eq!(m.value, f(&m.x, &mut g).unwrap());
    }

    #[test]
    fn the_box_run_stops_when_its_best_point_satisfies_stop() {
        let f = |x: &[f64], g: &mut [f64]| {
            g[0] = 2.0 * (x[0] - 0.3);
            Some((x[0] - 0.3).powi(2))
        };
        let near = |x: &[f64]| (x[0] - 0.3).abs() < 0.1;
        let stopped = minimize_in_box(f, &[-0.9], &[-1.0], &[1.0], &boxed(500), &near).unwrap();
        assert!(stopped.stopped && near(&stopped.x), "{stopped:?}");
        let full = minimize_in_box(f, &[-0.9], &[-1.0], &[1.0], &boxed(500), &|_| false).unwrap();
        assert!(!full.stopped && (full.x[0] - 0.3).abs() < 1e-6);
        assert!(stopped.evaluations < full.evaluations);
    }

    #[test]
    fn the_box_respects_the_evaluation_budget_and_failures() {
        let f = |x: &[f64], g: &mut [f64]| {
            g[0] = 1.0;
            Some(x[0])
        };
        let m = minimize_in_box(f, &[0.5], &[-1.0], &[1.0], &boxed(3), &|_| false).unwrap();
        assert!(m.evaluations <= 3);
        assert!(m.x[0] < 0.5);
        let fail = |_: &[f64], _: &mut [f64]| None;
        assert!(minimize_in_box(fail, &[0.0], &[-1.0], &[1.0], &boxed(500), &|_| false).is_none());
    }
}
