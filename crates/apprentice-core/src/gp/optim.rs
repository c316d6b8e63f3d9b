//! Box-bounded minimization by argmin's L-BFGS on the reparametrisation
//! x = c + h·sin z (c the box centre, h its half-width).
//!
//! The choice: the map is smooth and unbounded in z, so plain L-BFGS applies and
//! every iterate is feasible; a bound is reached at z = ±π/2 where dx/dz = 0, so
//! an optimum on the boundary is a stationary point in z. The price is a damped
//! gradient next to a bound, so starts are pulled 0.1 % of the half-width
//! inside the box. The best point of every evaluation is kept, also when argmin
//! stops with an error (its line search failing, or the budget spent).

use std::cell::RefCell;
use std::time::Instant;

use argmin::core::{CostFunction, Error as ArgminError, Executor, Gradient};
use argmin::solver::linesearch::MoreThuenteLineSearch;
use argmin::solver::quasinewton::LBFGS;

/// L-BFGS memory.
const MEMORY: usize = 7;
/// A start is pulled this fraction of the half-width inside the box.
const START_MARGIN: f64 = 1e-3;

/// Limits of one minimization.
pub(crate) struct Budget {
    /// L-BFGS iterations.
    pub max_iters: u64,
    /// Objective evaluations (argmin's line search has no limit of its own).
    pub max_evaluations: usize,
    /// No evaluation after this instant (the start is always evaluated).
    pub deadline: Option<Instant>,
    /// L-BFGS stops when the gradient norm (in z) falls below this.
    pub tol_grad: f64,
    /// L-BFGS stops when the objective changes by less than this in an iteration.
    pub tol_cost: f64,
}

/// The best point seen.
pub(crate) struct BoxMinimum {
    /// Its coordinates (inside the box).
    pub x: Vec<f64>,
    /// Its objective value.
    pub value: f64,
    /// Evaluations spent.
    pub evaluations: usize,
}

struct State {
    evaluations: usize,
    last_z: Vec<f64>,
    last_grad: Vec<f64>,
    best: Option<(f64, Vec<f64>)>,
}

struct Problem<'a, F> {
    f: F,
    centre: Vec<f64>,
    half: Vec<f64>,
    budget: &'a Budget,
    state: RefCell<State>,
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<f64>> Problem<'_, F> {
    fn visit(&self, z: &[f64]) -> Result<f64, ArgminError> {
        let state = &mut *self.state.borrow_mut();
        let past_deadline = self.budget.deadline.is_some_and(|d| Instant::now() > d);
        if state.evaluations >= self.budget.max_evaluations
            || (state.evaluations > 0 && past_deadline)
            || z.iter().any(|v| !v.is_finite())
        {
            return Err(ArgminError::msg("budget spent or non-finite step"));
        }
        state.evaluations += 1;
        let x: Vec<f64> = (0..z.len())
            .map(|i| self.centre[i] + self.half[i] * z[i].sin())
            .collect();
        let mut gx = vec![0.0; x.len()];
        let value = (self.f)(&x, &mut gx)
            .filter(|v| v.is_finite() && gx.iter().all(|g| g.is_finite()))
            .ok_or_else(|| ArgminError::msg("objective failed"))?;
        for i in 0..z.len() {
            state.last_grad[i] = gx[i] * self.half[i] * z[i].cos();
        }
        state.last_z.copy_from_slice(z);
        if state.best.as_ref().is_none_or(|(b, _)| value < *b) {
            state.best = Some((value, x));
        }
        Ok(value)
    }
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<f64>> CostFunction for &Problem<'_, F> {
    type Param = Vec<f64>;
    type Output = f64;
    fn cost(&self, z: &Vec<f64>) -> Result<f64, ArgminError> {
        self.visit(z)
    }
}

impl<F: Fn(&[f64], &mut [f64]) -> Option<f64>> Gradient for &Problem<'_, F> {
    type Param = Vec<f64>;
    type Gradient = Vec<f64>;
    fn gradient(&self, z: &Vec<f64>) -> Result<Vec<f64>, ArgminError> {
        if self.state.borrow().last_z != *z {
            self.visit(z)?;
        }
        Ok(self.state.borrow().last_grad.clone())
    }
}

/// Minimizes `f` over the box [`lower`, `upper`] from `x0` (clamped into the box).
///
/// `f(x, grad)` returns the value and writes the gradient, or `None` where it
/// cannot be evaluated. Returns the best point evaluated, `None` if none was.
pub(crate) fn minimize_in_box<F>(
    f: F,
    x0: &[f64],
    lower: &[f64],
    upper: &[f64],
    budget: &Budget,
) -> Option<BoxMinimum>
where
    F: Fn(&[f64], &mut [f64]) -> Option<f64>,
{
    let n = x0.len();
    let centre: Vec<f64> = (0..n).map(|i| 0.5 * (lower[i] + upper[i])).collect();
    let half: Vec<f64> = (0..n).map(|i| 0.5 * (upper[i] - lower[i])).collect();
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
    let problem = Problem {
        f,
        centre,
        half,
        budget,
        state: RefCell::new(State {
            evaluations: 0,
            last_z: vec![f64::NAN; n],
            last_grad: vec![0.0; n],
            best: None,
        }),
    };
    // The outcome only matters through the best point seen (invalid tolerances
    // leave argmin's defaults).
    let solver = LBFGS::new(MoreThuenteLineSearch::new(), MEMORY);
    let solver = solver
        .clone()
        .with_tolerance_grad(budget.tol_grad)
        .unwrap_or(solver);
    let solver = solver
        .clone()
        .with_tolerance_cost(budget.tol_cost)
        .unwrap_or(solver);
    let _ = Executor::new(&problem, solver)
        .configure(|s| s.param(z0).max_iters(budget.max_iters))
        .timer(false)
        .run();
    let state = problem.state.into_inner();
    state.best.map(|(value, x)| BoxMinimum {
        x,
        value,
        evaluations: state.evaluations,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn budget() -> Budget {
        Budget {
            max_iters: 100,
            max_evaluations: 500,
            deadline: None,
            tol_grad: 1e-10,
            tol_cost: 0.0,
        }
    }

    #[test]
    fn finds_interior_and_boundary_minima() {
        // (x0 − 0.3)² + (x1 − 5)² on [−1, 1]²: minimum at (0.3, 1).
        let f = |x: &[f64], g: &mut [f64]| {
            g[0] = 2.0 * (x[0] - 0.3);
            g[1] = 2.0 * (x[1] - 5.0);
            Some((x[0] - 0.3).powi(2) + (x[1] - 5.0).powi(2))
        };
        let m = minimize_in_box(f, &[-0.9, 0.0], &[-1.0, -1.0], &[1.0, 1.0], &budget()).unwrap();
        assert!((m.x[0] - 0.3).abs() < 1e-6, "{:?}", m.x);
        assert!((m.x[1] - 1.0).abs() < 1e-6, "{:?}", m.x);
        assert!(m.evaluations <= 500);
    }

    #[test]
    fn respects_the_evaluation_budget_and_failures() {
        let f = |x: &[f64], g: &mut [f64]| {
            g[0] = 1.0;
            Some(x[0])
        };
        let tight = Budget {
            max_iters: 100,
            max_evaluations: 3,
            deadline: None,
            tol_grad: 1e-10,
            tol_cost: 0.0,
        };
        let m = minimize_in_box(f, &[0.5], &[-1.0], &[1.0], &tight).unwrap();
        assert!(m.evaluations <= 3);
        assert!(m.x[0] < 0.5);
        let fail = |_: &[f64], _: &mut [f64]| None;
        assert!(minimize_in_box(fail, &[0.0], &[-1.0], &[1.0], &budget()).is_none());
    }
}
