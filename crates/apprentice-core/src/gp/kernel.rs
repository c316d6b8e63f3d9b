//! Covariance functions: SE-ARD, Matérn 3/2 and 5/2 ARD, white noise, constant,
//! and sums and products of them; every stationary leaf reads a chosen subset of
//! the input columns.
//!
//! Hyperparameters are stored as plain positive values (length-scales and
//! variances, as written in a run's settings); optimisation and every gradient
//! work on their natural logarithms, in depth-first order of the kernel tree
//! (see [`Kernel::log_params`]).
//!
//! The stationary leaves have unit variance, as scikit-learn's `RBF`/`Matern`:
//! scale them by a product with [`Kernel::Constant`]. [`Kernel::White`] adds its
//! variance to the diagonal of the training matrix only (as scikit-learn's
//! `WhiteKernel`): it is zero between distinct evaluations, so it never appears in
//! a cross-covariance k(x*, X).

use faer::{Mat, MatRef};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::dense::{self, Rows};

const SQRT3: f64 = 1.732_050_807_568_877_2;
const SQRT5: f64 = 2.236_067_977_499_79;

/// A kernel that cannot be used, with the reason.
#[derive(Debug, Clone, PartialEq, Error)]
#[error("{0}")]
pub struct KernelError(pub String);

/// Columns and length-scales of a stationary ARD leaf.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ard {
    /// Input columns the leaf reads (distinct, in any order).
    pub columns: Vec<usize>,
    /// One positive length-scale per entry of `columns`.
    pub lengthscales: Vec<f64>,
}

impl Ard {
    /// All columns `0..dim`, each with length-scale `lengthscale`.
    pub fn all(dim: usize, lengthscale: f64) -> Ard {
        Ard {
            columns: (0..dim).collect(),
            lengthscales: vec![lengthscale; dim],
        }
    }

    /// The points' chosen columns divided by their length-scales, row-major n×p.
    fn scaled(&self, x: Rows<'_>) -> Vec<f64> {
        let mut z = Vec::with_capacity(x.n * self.columns.len());
        for i in 0..x.n {
            let row = x.row(i);
            z.extend(
                self.columns
                    .iter()
                    .zip(&self.lengthscales)
                    .map(|(&c, &l)| row[c] / l),
            );
        }
        z
    }
}

/// A covariance function; serialized as an object tagged by `kind`.
///
/// With r² = Σ_c ((x_c − x'_c)/ℓ_c)² over the leaf's columns:
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Kernel {
    /// Squared exponential, exp(−r²/2).
    SeArd(Ard),
    /// Matérn 3/2, (1 + √3 r) exp(−√3 r).
    Matern32Ard(Ard),
    /// Matérn 5/2, (1 + √5 r + 5r²/3) exp(−√5 r).
    Matern52Ard(Ard),
    /// White noise: `variance` on the training diagonal, 0 elsewhere.
    White {
        /// Noise variance (positive).
        variance: f64,
    },
    /// The constant `variance` for every pair of inputs.
    Constant {
        /// The constant (positive).
        variance: f64,
    },
    /// Sum of the terms (at least one).
    Sum {
        /// The summed kernels.
        terms: Vec<Kernel>,
    },
    /// Elementwise product of the factors (at least one).
    Product {
        /// The multiplied kernels.
        factors: Vec<Kernel>,
    },
}

/// What a hyperparameter is, which chooses its fitting bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ParamKind {
    /// A length-scale of an ARD leaf, for input column `column`.
    Lengthscale {
        /// The input column it scales.
        column: usize,
    },
    /// The value of a [`Kernel::Constant`].
    Variance,
    /// The variance of a [`Kernel::White`].
    Noise,
}

/// The radial profile of a stationary leaf.
#[derive(Clone, Copy)]
enum Shape {
    Se,
    Matern32,
    Matern52,
}

impl Shape {
    /// k and dk/du at u = r² (both finite at u = 0).
    fn eval(self, u: f64) -> (f64, f64) {
        match self {
            Shape::Se => {
                let k = (-0.5 * u).exp();
                (k, -0.5 * k)
            }
            Shape::Matern32 => {
                let s = SQRT3 * u.sqrt();
                let e = (-s).exp();
                ((1.0 + s) * e, -1.5 * e)
            }
            Shape::Matern52 => {
                let s = SQRT5 * u.sqrt();
                let e = (-s).exp();
                ((1.0 + s + s * s / 3.0) * e, -5.0 / 6.0 * (1.0 + s) * e)
            }
        }
    }

    /// As [`Shape::eval`] given k(u) already: dk/du without a second exponential.
    fn slope_at(self, u: f64, k: f64) -> (f64, f64) {
        match self {
            Shape::Se => (k, -0.5 * k),
            Shape::Matern32 => {
                let s = SQRT3 * u.sqrt();
                (k, -1.5 * k / (1.0 + s))
            }
            Shape::Matern52 => {
                let s = SQRT5 * u.sqrt();
                (k, -5.0 / 6.0 * (1.0 + s) * k / (1.0 + s + s * s / 3.0))
            }
        }
    }
}

/// Squared distance of two scaled rows.
fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// Elementwise product of every buffer but the `skip`-th (ones when there is none).
fn product_except(parts: &[Vec<f64>], skip: usize, len: usize) -> Vec<f64> {
    let mut out = vec![1.0; len];
    for (_, p) in parts.iter().enumerate().filter(|(i, _)| *i != skip) {
        out.iter_mut().zip(p).for_each(|(o, v)| *o *= v);
    }
    out
}

/// Row-major copy of a matrix as [`Rows`] storage.
/// The product of `values` without entry `skip`.
fn product_except_scalar(values: &[f64], skip: usize) -> f64 {
    values
        .iter()
        .enumerate()
        .filter(|(i, _)| *i != skip)
        .map(|(_, v)| v)
        .product()
}

fn rows_of(m: MatRef<'_, f64>) -> (Vec<f64>, usize, usize) {
    (dense::row_major(m), m.nrows(), m.ncols())
}

fn positive(what: &str, v: f64) -> Result<(), KernelError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(KernelError(format!("{what} must be positive, got {v}")))
    }
}

impl Kernel {
    /// Checks the kernel for inputs with `input_dim` columns: leaves' columns
    /// non-empty, distinct and in range, one length-scale each, every
    /// hyperparameter positive and finite, sums and products non-empty.
    pub fn validate(&self, input_dim: usize) -> Result<(), KernelError> {
        match self {
            Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => {
                if a.columns.is_empty() {
                    return Err(KernelError("a leaf must read at least one column".into()));
                }
                if a.columns.len() != a.lengthscales.len() {
                    return Err(KernelError(format!(
                        "{} columns but {} lengthscales",
                        a.columns.len(),
                        a.lengthscales.len()
                    )));
                }
                for (i, &c) in a.columns.iter().enumerate() {
                    if c >= input_dim {
                        return Err(KernelError(format!(
                            "column {c} out of range for {input_dim} input columns"
                        )));
                    }
                    if a.columns[..i].contains(&c) {
                        return Err(KernelError(format!("column {c} repeated in a leaf")));
                    }
                }
                a.lengthscales
                    .iter()
                    .try_for_each(|&l| positive("lengthscale", l))
            }
            Kernel::White { variance } => positive("white variance", *variance),
            Kernel::Constant { variance } => positive("constant variance", *variance),
            Kernel::Sum { terms: parts } | Kernel::Product { factors: parts } => {
                if parts.is_empty() {
                    return Err(KernelError("a sum or product needs a part".into()));
                }
                parts.iter().try_for_each(|k| k.validate(input_dim))
            }
        }
    }

    /// Number of hyperparameters.
    pub fn n_params(&self) -> usize {
        match self {
            Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => {
                a.lengthscales.len()
            }
            Kernel::White { .. } | Kernel::Constant { .. } => 1,
            Kernel::Sum { terms: parts } | Kernel::Product { factors: parts } => {
                parts.iter().map(Kernel::n_params).sum()
            }
        }
    }

    /// Natural logarithms of the hyperparameters, depth first (a leaf's
    /// length-scales in the order of its columns).
    pub fn log_params(&self) -> Vec<f64> {
        let mut out = Vec::with_capacity(self.n_params());
        self.visit_params(&mut |v, _| out.push(v.ln()));
        out
    }

    /// The kind of each hyperparameter, in the order of [`Kernel::log_params`].
    pub fn param_kinds(&self) -> Vec<ParamKind> {
        let mut out = Vec::with_capacity(self.n_params());
        self.visit_params(&mut |_, kind| out.push(kind));
        out
    }

    fn visit_params(&self, f: &mut impl FnMut(f64, ParamKind)) {
        match self {
            Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => a
                .lengthscales
                .iter()
                .zip(&a.columns)
                .for_each(|(&l, &column)| f(l, ParamKind::Lengthscale { column })),
            Kernel::White { variance } => f(*variance, ParamKind::Noise),
            Kernel::Constant { variance } => f(*variance, ParamKind::Variance),
            Kernel::Sum { terms: parts } | Kernel::Product { factors: parts } => {
                parts.iter().for_each(|k| k.visit_params(f))
            }
        }
    }

    /// Sets the hyperparameters to `exp(log_params)` (order of [`Kernel::log_params`]).
    pub fn set_log_params(&mut self, log_params: &[f64]) -> Result<(), KernelError> {
        if log_params.len() != self.n_params() {
            return Err(KernelError(format!(
                "{} log parameters for a kernel with {}",
                log_params.len(),
                self.n_params()
            )));
        }
        let mut it = log_params.iter();
        self.assign(&mut || it.next().map_or(f64::NAN, |v| v.exp()));
        Ok(())
    }

    fn assign(&mut self, next: &mut impl FnMut() -> f64) {
        match self {
            Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => {
                a.lengthscales.iter_mut().for_each(|l| *l = next())
            }
            Kernel::White { variance } | Kernel::Constant { variance } => *variance = next(),
            Kernel::Sum { terms: parts } | Kernel::Product { factors: parts } => {
                parts.iter_mut().for_each(|k| k.assign(next))
            }
        }
    }

    fn leaf(&self) -> Option<(&Ard, Shape)> {
        match self {
            Kernel::SeArd(a) => Some((a, Shape::Se)),
            Kernel::Matern32Ard(a) => Some((a, Shape::Matern32)),
            Kernel::Matern52Ard(a) => Some((a, Shape::Matern52)),
            _ => None,
        }
    }

    /// k(x, x) = k(0): the prior variance (every supported kernel is stationary, so
    /// it does not depend on x and its gradient in x is zero). `with_noise` adds
    /// the white-noise terms (the variance of a noisy observation).
    pub fn prior_variance(&self, with_noise: bool) -> f64 {
        match self {
            Kernel::SeArd(_) | Kernel::Matern32Ard(_) | Kernel::Matern52Ard(_) => 1.0,
            Kernel::White { variance } => {
                if with_noise {
                    *variance
                } else {
                    0.0
                }
            }
            Kernel::Constant { variance } => *variance,
            Kernel::Sum { terms } => terms.iter().map(|k| k.prior_variance(with_noise)).sum(),
            Kernel::Product { factors } => factors
                .iter()
                .map(|k| k.prior_variance(with_noise))
                .product(),
        }
    }

    /// d k(x, x) / d(log θ) without the white noise, in the order of
    /// [`Kernel::log_params`]: the gradient of [`Kernel::prior_variance`]`(false)`.
    pub fn prior_variance_log_grad(&self) -> Vec<f64> {
        match self {
            Kernel::SeArd(a) | Kernel::Matern32Ard(a) | Kernel::Matern52Ard(a) => {
                vec![0.0; a.lengthscales.len()]
            }
            Kernel::White { .. } => vec![0.0],
            Kernel::Constant { variance } => vec![*variance],
            Kernel::Sum { terms } => terms
                .iter()
                .flat_map(Kernel::prior_variance_log_grad)
                .collect(),
            Kernel::Product { factors } => {
                let values: Vec<f64> = factors.iter().map(|f| f.prior_variance(false)).collect();
                factors
                    .iter()
                    .enumerate()
                    .flat_map(|(i, f)| {
                        let others = product_except_scalar(&values, i);
                        f.prior_variance_log_grad()
                            .into_iter()
                            .map(move |g| g * others)
                    })
                    .collect()
            }
        }
    }

    /// The training covariance K(X, X) (n×n), white noise on the diagonal.
    pub fn matrix(&self, x: MatRef<'_, f64>) -> Mat<f64> {
        let (data, n, d) = rows_of(x);
        let k = self.matrix_raw(Rows { data: &data, n, d });
        dense::mat_from_col_major(&k, n, n)
    }

    /// The cross-covariance K(A, B) (rows of `a` × rows of `b`), without white noise.
    pub fn cross(&self, a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
        let (da, na, d) = rows_of(a);
        let (db, nb, _) = rows_of(b);
        let k = self.cross_raw(
            Rows {
                data: &da,
                n: na,
                d,
            },
            Rows {
                data: &db,
                n: nb,
                d,
            },
        );
        dense::mat_from_col_major(&k, na, nb)
    }

    /// k(x*, X) for one point `x` (length = input columns) against the rows of `b`,
    /// and its Jacobian dk_j/dx*_c (rows of `b` × input columns).
    pub fn cross_point_grad(&self, x: &[f64], b: MatRef<'_, f64>) -> (Vec<f64>, Mat<f64>) {
        let (db, n, d) = rows_of(b);
        let (k, jac) = self.cross_point_grad_raw(x, Rows { data: &db, n, d });
        (k, dense::mat_from_row_major(&jac, n, x.len()))
    }

    /// K(X, X) as an n×n column-major buffer (white noise on the diagonal).
    pub(crate) fn matrix_raw(&self, x: Rows<'_>) -> Vec<f64> {
        let mut out = vec![0.0; x.n * x.n];
        self.eval_into(x, x, true, 1.0, &mut out, None);
        out
    }

    /// K(X, X) as [`Kernel::matrix_raw`], and each stationary leaf's unscaled
    /// k(X, X) in tree order: [`Kernel::backprop_raw`] reads its values from
    /// there instead of evaluating the exponentials again.
    pub(crate) fn matrix_with_leaves(&self, x: Rows<'_>) -> (Vec<f64>, Vec<Vec<f64>>) {
        self.eval_with_leaves(x, x, true)
    }

    /// K(A, B) as an na×nb column-major buffer (no white noise).
    pub(crate) fn cross_raw(&self, a: Rows<'_>, b: Rows<'_>) -> Vec<f64> {
        let mut out = vec![0.0; a.n * b.n];
        self.eval_into(a, b, false, 1.0, &mut out, None);
        out
    }

    /// K(A, B) as [`Kernel::cross_raw`], and each stationary leaf's unscaled
    /// k(A, B) in tree order: [`Kernel::backprop_cross_raw`] reads its values
    /// from there instead of evaluating the exponentials again.
    pub(crate) fn cross_with_leaves(&self, a: Rows<'_>, b: Rows<'_>) -> (Vec<f64>, Vec<Vec<f64>>) {
        self.eval_with_leaves(a, b, false)
    }

    /// K(A, B) (see [`Kernel::eval_into`] for `train`) and its leaf matrices.
    fn eval_with_leaves(&self, a: Rows<'_>, b: Rows<'_>, train: bool) -> (Vec<f64>, Vec<Vec<f64>>) {
        let mut out = vec![0.0; a.n * b.n];
        let mut leaves = Vec::new();
        self.eval_into(a, b, train, 1.0, &mut out, Some(&mut leaves));
        (out, leaves)
    }

    /// The value of a [`Kernel::Constant`] (products fold these into a scale).
    fn constant(&self) -> Option<f64> {
        match self {
            Kernel::Constant { variance } => Some(*variance),
            _ => None,
        }
    }

    /// Adds `scale`·K(A, B) to `out` (na×nb column-major). `train`: `a` and `b` are
    /// the same training points (symmetric, white noise on the diagonal). With
    /// `leaves`, every stationary leaf appends its unscaled matrix.
    fn eval_into(
        &self,
        a: Rows<'_>,
        b: Rows<'_>,
        train: bool,
        scale: f64,
        out: &mut [f64],
        mut leaves: Option<&mut Vec<Vec<f64>>>,
    ) {
        let (na, nb) = (a.n, b.n);
        if let Some((ard, shape)) = self.leaf() {
            let p = ard.columns.len();
            let za = ard.scaled(a);
            if train {
                // The leaf's own matrix (diagonal k(0) = 1), kept for the
                // backward pass when asked.
                let mut values = vec![0.0; na * na];
                for j in 0..na {
                    let zj = &za[j * p..(j + 1) * p];
                    values[j + j * na] = 1.0;
                    for i in j + 1..na {
                        let k = shape.eval(sq_dist(&za[i * p..(i + 1) * p], zj)).0;
                        values[i + j * na] = k;
                        values[j + i * na] = k;
                    }
                }
                out.iter_mut()
                    .zip(&values)
                    .for_each(|(o, v)| *o += scale * v);
                if let Some(leaves) = leaves {
                    leaves.push(values);
                }
            } else {
                let zb = ard.scaled(b);
                let mut values = leaves.as_ref().map(|_| vec![0.0; na * nb]);
                for j in 0..nb {
                    let zj = &zb[j * p..(j + 1) * p];
                    let col = &mut out[j * na..(j + 1) * na];
                    for (i, o) in col.iter_mut().enumerate() {
                        let k = shape.eval(sq_dist(&za[i * p..(i + 1) * p], zj)).0;
                        *o += scale * k;
                        if let Some(values) = values.as_mut() {
                            values[i + j * na] = k;
                        }
                    }
                }
                if let (Some(leaves), Some(values)) = (leaves, values) {
                    leaves.push(values);
                }
            }
            return;
        }
        match self {
            Kernel::White { variance } => {
                if train {
                    (0..na).for_each(|i| out[i + i * na] += scale * variance);
                }
            }
            Kernel::Constant { variance } => out.iter_mut().for_each(|o| *o += scale * variance),
            Kernel::Sum { terms } => {
                for t in terms {
                    t.eval_into(a, b, train, scale, out, leaves.as_deref_mut());
                }
            }
            Kernel::Product { factors } => {
                let scale = scale * factors.iter().filter_map(Kernel::constant).product::<f64>();
                let full: Vec<&Kernel> =
                    factors.iter().filter(|f| f.constant().is_none()).collect();
                match full.as_slice() {
                    [] => out.iter_mut().for_each(|o| *o += scale),
                    [only] => only.eval_into(a, b, train, scale, out, leaves),
                    _ => {
                        let mut prod = vec![1.0; na * nb];
                        for f in full {
                            let mut part = vec![0.0; na * nb];
                            f.eval_into(a, b, train, 1.0, &mut part, leaves.as_deref_mut());
                            prod.iter_mut().zip(&part).for_each(|(o, v)| *o *= v);
                        }
                        out.iter_mut().zip(&prod).for_each(|(o, v)| *o += scale * v);
                    }
                }
            }
            _ => unreachable!("leaves handled above"),
        }
    }

    /// k(x*, B) and its Jacobian, row-major (rows of `b`) × x.len().
    pub(crate) fn cross_point_grad_raw(&self, x: &[f64], b: Rows<'_>) -> (Vec<f64>, Vec<f64>) {
        let mut k = vec![0.0; b.n];
        let mut jac = vec![0.0; b.n * x.len()];
        self.cross_point_grad_into(x, b, 1.0, &mut k, &mut jac);
        (k, jac)
    }

    /// Adds `scale`·k(x*, B) to `k` and `scale`·dk/dx* to `jac` (row-major n × d).
    fn cross_point_grad_into(
        &self,
        x: &[f64],
        b: Rows<'_>,
        scale: f64,
        k: &mut [f64],
        jac: &mut [f64],
    ) {
        let (n, d) = (b.n, x.len());
        if let Some((ard, shape)) = self.leaf() {
            let inv: Vec<f64> = ard.lengthscales.iter().map(|l| 1.0 / l).collect();
            let mut diff = vec![0.0; ard.columns.len()];
            for j in 0..n {
                let row = b.row(j);
                for (c, &col) in ard.columns.iter().enumerate() {
                    diff[c] = (x[col] - row[col]) * inv[c];
                }
                let (kv, dk) = shape.eval(diff.iter().map(|v| v * v).sum());
                k[j] += scale * kv;
                let jrow = &mut jac[j * d..(j + 1) * d];
                for (c, &col) in ard.columns.iter().enumerate() {
                    jrow[col] += scale * dk * 2.0 * diff[c] * inv[c];
                }
            }
            return;
        }
        match self {
            Kernel::White { .. } => {}
            Kernel::Constant { variance } => k.iter_mut().for_each(|v| *v += scale * variance),
            Kernel::Sum { terms } => {
                for t in terms {
                    t.cross_point_grad_into(x, b, scale, k, jac);
                }
            }
            Kernel::Product { factors } => {
                let scale = scale * factors.iter().filter_map(Kernel::constant).product::<f64>();
                let full: Vec<&Kernel> =
                    factors.iter().filter(|f| f.constant().is_none()).collect();
                match full.as_slice() {
                    [] => k.iter_mut().for_each(|v| *v += scale),
                    [only] => only.cross_point_grad_into(x, b, scale, k, jac),
                    _ => {
                        let (values, jacs): (Vec<Vec<f64>>, Vec<Vec<f64>>) =
                            full.iter().map(|f| f.cross_point_grad_raw(x, b)).unzip();
                        for (i, ji) in jacs.iter().enumerate() {
                            let others = product_except(&values, i, n);
                            for j in 0..n {
                                for c in 0..d {
                                    jac[j * d + c] += scale * others[j] * ji[j * d + c];
                                }
                            }
                        }
                        let all = product_except(&values, usize::MAX, n);
                        k.iter_mut().zip(&all).for_each(|(v, a)| *v += scale * a);
                    }
                }
            }
            _ => unreachable!("leaves handled above"),
        }
    }

    /// For L = `scale`·Σ_ij G_ij K_ij with `g` = G an n×n column-major buffer:
    /// appends dL/d(log θ) to `dtheta`, adds dL/dX (row-major n×d) to `dx` if
    /// given, and returns L itself (what a constant factor's gradient is).
    /// `leaves`: the leaf matrices of [`Kernel::matrix_with_leaves`] at the
    /// same `x`, read in tree order instead of evaluating k again.
    pub(crate) fn backprop_raw(
        &self,
        x: Rows<'_>,
        g: &[f64],
        scale: f64,
        dtheta: &mut Vec<f64>,
        mut dx: Option<&mut [f64]>,
        mut leaves: Option<&mut std::slice::Iter<'_, Vec<f64>>>,
    ) -> f64 {
        let n = x.n;
        if let Some((ard, shape)) = self.leaf() {
            let p = ard.columns.len();
            let z = ard.scaled(x);
            let values = leaves.and_then(Iterator::next);
            // du/dx_ic = 2 Δ_c / ℓ_c = −du/dx_jc.
            let two_over: Vec<f64> = ard.lengthscales.iter().map(|l| 2.0 / l).collect();
            let mut dlog = vec![0.0; p];
            let mut dx_j = vec![0.0; p];
            // The diagonal: k(0) = 1, no gradient.
            let mut contraction = scale * (0..n).map(|i| g[i + i * n]).sum::<f64>();
            for j in 0..n {
                let zj = &z[j * p..(j + 1) * p];
                dx_j.iter_mut().for_each(|v| *v = 0.0);
                for i in j + 1..n {
                    let zi = &z[i * p..(i + 1) * p];
                    // K_ij and K_ji: the same value, both depending on x_i and x_j.
                    let gs = scale * (g[i + j * n] + g[j + i * n]);
                    let u = sq_dist(zi, zj);
                    let (k, dk) = match values {
                        Some(v) => shape.slope_at(u, v[i + j * n]),
                        None => shape.eval(u),
                    };
                    contraction += gs * k;
                    let sym = gs * dk;
                    match dx.as_deref_mut() {
                        Some(dx) => {
                            let row = &mut dx[i * x.d..(i + 1) * x.d];
                            for c in 0..p {
                                let diff = zi[c] - zj[c];
                                // du/d log ℓ_c = −2 (Δ_c/ℓ_c)².
                                dlog[c] -= 2.0 * sym * diff * diff;
                                let step = sym * two_over[c] * diff;
                                row[ard.columns[c]] += step;
                                dx_j[c] -= step;
                            }
                        }
                        None => {
                            for c in 0..p {
                                let diff = zi[c] - zj[c];
                                dlog[c] -= 2.0 * sym * diff * diff;
                            }
                        }
                    }
                }
                if let Some(dx) = dx.as_deref_mut() {
                    for c in 0..p {
                        dx[j * x.d + ard.columns[c]] += dx_j[c];
                    }
                }
            }
            dtheta.extend(dlog);
            return contraction;
        }
        match self {
            Kernel::White { variance } => {
                let c = scale * variance * (0..n).map(|i| g[i + i * n]).sum::<f64>();
                dtheta.push(c);
                c
            }
            Kernel::Constant { variance } => {
                let c = scale * variance * g.iter().sum::<f64>();
                dtheta.push(c);
                c
            }
            Kernel::Sum { terms } => terms
                .iter()
                .map(|t| {
                    t.backprop_raw(
                        x,
                        g,
                        scale,
                        dtheta,
                        dx.as_deref_mut(),
                        leaves.as_deref_mut(),
                    )
                })
                .sum(),
            Kernel::Product { factors } => Kernel::backprop_product(
                factors,
                scale,
                g,
                dtheta,
                |f| f.matrix_raw(x),
                |f, gi, scale, dtheta| {
                    f.backprop_raw(
                        x,
                        gi,
                        scale,
                        dtheta,
                        dx.as_deref_mut(),
                        leaves.as_deref_mut(),
                    )
                },
            ),
            _ => unreachable!("leaves handled above"),
        }
    }
}

impl Kernel {
    /// The product rule of both backward passes over `factors`: each
    /// non-constant factor's pass (`factor_pass(f, G', scale, dtheta)`) sees G
    /// times the other non-constant factors' values (`values(f)`, only when
    /// there are several); every constant's gradient is the product's L.
    fn backprop_product(
        factors: &[Kernel],
        scale: f64,
        g: &[f64],
        dtheta: &mut Vec<f64>,
        values: impl Fn(&Kernel) -> Vec<f64>,
        mut factor_pass: impl FnMut(&Kernel, &[f64], f64, &mut Vec<f64>) -> f64,
    ) -> f64 {
        let scale = scale * factors.iter().filter_map(Kernel::constant).product::<f64>();
        let full: Vec<&Kernel> = factors.iter().filter(|f| f.constant().is_none()).collect();
        let parts: Vec<Vec<f64>> = if full.len() > 1 {
            full.iter().map(|f| values(f)).collect()
        } else {
            Vec::new()
        };
        let mut constant_slots = Vec::new();
        let mut contraction = None;
        let mut index = 0;
        for f in factors {
            if f.constant().is_some() {
                constant_slots.push(dtheta.len());
                dtheta.push(0.0);
                continue;
            }
            let weighted = (!parts.is_empty()).then(|| {
                let mut gi = product_except(&parts, index, g.len());
                gi.iter_mut().zip(g).for_each(|(o, v)| *o *= v);
                gi
            });
            contraction = Some(factor_pass(
                f,
                weighted.as_deref().unwrap_or(g),
                scale,
                dtheta,
            ));
            index += 1;
        }
        let c = contraction.unwrap_or_else(|| scale * g.iter().sum::<f64>());
        constant_slots.into_iter().for_each(|i| dtheta[i] = c);
        c
    }

    /// For L = `scale`·Σ_ij G_ij K(A, B)_ij with `g` = G an na×nb column-major
    /// buffer (no white noise: a cross-covariance): appends dL/d(log θ) to
    /// `dtheta`, adds dL/dA and dL/dB (row-major, like `a` and `b`) to `da` and
    /// `db` when given, and returns L. Unlike [`Kernel::backprop_raw`] the two
    /// sides are distinct points (the inducing inputs of a sparse GP).
    /// `leaves`: the leaf matrices of [`Kernel::cross_with_leaves`] at the same
    /// `a` and `b`, read in tree order instead of evaluating k again.
    // The symmetric pass's arguments plus the second side's points and gradient.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn backprop_cross_raw(
        &self,
        a: Rows<'_>,
        b: Rows<'_>,
        g: &[f64],
        scale: f64,
        dtheta: &mut Vec<f64>,
        mut da: Option<&mut [f64]>,
        mut db: Option<&mut [f64]>,
        mut leaves: Option<&mut std::slice::Iter<'_, Vec<f64>>>,
    ) -> f64 {
        let (na, nb) = (a.n, b.n);
        if let Some((ard, shape)) = self.leaf() {
            let p = ard.columns.len();
            let (za, zb) = (ard.scaled(a), ard.scaled(b));
            let values = leaves.and_then(Iterator::next);
            let two_over: Vec<f64> = ard.lengthscales.iter().map(|l| 2.0 / l).collect();
            let mut dlog = vec![0.0; p];
            let mut contraction = 0.0;
            for j in 0..nb {
                let zj = &zb[j * p..(j + 1) * p];
                for i in 0..na {
                    let zi = &za[i * p..(i + 1) * p];
                    let gs = scale * g[i + j * na];
                    let u = sq_dist(zi, zj);
                    let (k, dk) = match values {
                        Some(v) => shape.slope_at(u, v[i + j * na]),
                        None => shape.eval(u),
                    };
                    contraction += gs * k;
                    let slope = gs * dk;
                    for c in 0..p {
                        let diff = zi[c] - zj[c];
                        // du/d log ℓ_c = −2 (Δ_c/ℓ_c)²; du/da_ic = 2 Δ_c/ℓ_c = −du/db_jc.
                        dlog[c] -= 2.0 * slope * diff * diff;
                        let step = slope * two_over[c] * diff;
                        if let Some(da) = da.as_deref_mut() {
                            da[i * a.d + ard.columns[c]] += step;
                        }
                        if let Some(db) = db.as_deref_mut() {
                            db[j * b.d + ard.columns[c]] -= step;
                        }
                    }
                }
            }
            dtheta.extend(dlog);
            return contraction;
        }
        match self {
            Kernel::White { .. } => {
                dtheta.push(0.0);
                0.0
            }
            Kernel::Constant { variance } => {
                let c = scale * variance * g.iter().sum::<f64>();
                dtheta.push(c);
                c
            }
            Kernel::Sum { terms } => terms
                .iter()
                .map(|t| {
                    t.backprop_cross_raw(
                        a,
                        b,
                        g,
                        scale,
                        dtheta,
                        da.as_deref_mut(),
                        db.as_deref_mut(),
                        leaves.as_deref_mut(),
                    )
                })
                .sum(),
            Kernel::Product { factors } => Kernel::backprop_product(
                factors,
                scale,
                g,
                dtheta,
                |f| f.cross_raw(a, b),
                |f, gi, scale, dtheta| {
                    f.backprop_cross_raw(
                        a,
                        b,
                        gi,
                        scale,
                        dtheta,
                        da.as_deref_mut(),
                        db.as_deref_mut(),
                        leaves.as_deref_mut(),
                    )
                },
            ),
            _ => unreachable!("leaves handled above"),
        }
    }
}

/// Kernels the tests of the GP, BO and latent modules share.
#[cfg(test)]
impl Kernel {
    /// The default BO surrogate: constant · SE-ARD over all `dim` columns + white
    /// (constant 1, length-scales 1, noise 1e-2, for standardized targets).
    pub fn default_se(dim: usize) -> Kernel {
        Kernel::Sum {
            terms: vec![
                Kernel::Product {
                    factors: vec![
                        Kernel::Constant { variance: 1.0 },
                        Kernel::SeArd(Ard::all(dim, 1.0)),
                    ],
                },
                Kernel::White { variance: 1e-2 },
            ],
        }
    }

    /// The VTAE paper's BO-CPS kernel c₁·Matérn 3/2 ARD + white + c₂ at its
    /// initial values (as `bo_ucb` builds it under the `bo-cps` preset).
    pub fn paper_bo_cps(dim: usize) -> Kernel {
        Kernel::Sum {
            terms: vec![
                Kernel::Product {
                    factors: vec![
                        Kernel::Constant { variance: 100.0 },
                        Kernel::Matern32Ard(Ard::all(dim, 1.0)),
                    ],
                },
                Kernel::White { variance: 1.0 },
                Kernel::Constant { variance: 100.0 },
            ],
        }
    }

    /// Matérn 3/2 ARD · constant + white over all `dim` columns (length-scales 1,
    /// constant 1, noise 1e-2); the `bo-cps` preset's kernel before it took the
    /// VTAE paper's form (see `paper_bo_cps`).
    pub fn bo_cps(dim: usize) -> Kernel {
        Kernel::Sum {
            terms: vec![
                Kernel::Product {
                    factors: vec![
                        Kernel::Matern32Ard(Ard::all(dim, 1.0)),
                        Kernel::Constant { variance: 1.0 },
                    ],
                },
                Kernel::White { variance: 1e-2 },
            ],
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_mat(rows: usize, cols: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
        Mat::from_fn(rows, cols, |_, _| rng.random_range(-1.0..1.0))
    }

    fn se(columns: Vec<usize>, lengthscales: Vec<f64>) -> Kernel {
        Kernel::SeArd(Ard {
            columns,
            lengthscales,
        })
    }

    /// One kernel of each kind and several combinations, over 4 input columns.
    pub(crate) fn zoo() -> Vec<Kernel> {
        let m32 = Kernel::Matern32Ard(Ard {
            columns: vec![0, 2],
            lengthscales: vec![0.7, 1.9],
        });
        let m52 = Kernel::Matern52Ard(Ard {
            columns: vec![3, 1],
            lengthscales: vec![1.3, 0.6],
        });
        let latent = se(vec![0, 1], vec![0.8, 1.4]);
        let context = se(vec![2, 3], vec![1.1, 0.5]);
        vec![
            se(vec![0, 1, 2, 3], vec![0.9, 1.7, 0.6, 2.2]),
            m32.clone(),
            m52.clone(),
            Kernel::White { variance: 0.3 },
            Kernel::Constant { variance: 1.7 },
            Kernel::default_se(4),
            Kernel::bo_cps(4),
            Kernel::paper_bo_cps(4),
            Kernel::Sum {
                terms: vec![latent.clone(), context.clone(), m52.clone()],
            },
            Kernel::Product {
                factors: vec![
                    Kernel::Constant { variance: 2.0 },
                    latent,
                    context,
                    Kernel::White { variance: 0.2 },
                ],
            },
            Kernel::Sum {
                terms: vec![
                    Kernel::Product {
                        factors: vec![m32, Kernel::Constant { variance: 0.5 }, m52],
                    },
                    Kernel::White { variance: 0.05 },
                ],
            },
        ]
    }

    /// max |a − f| / max(‖f‖∞, 1e-3): the relative error of a gradient vector.
    /// Central differences (step `h`) of `f` in each log parameter of `kernel`.
    pub(crate) fn log_param_differences(
        kernel: &Kernel,
        h: f64,
        f: impl Fn(&Kernel) -> f64,
    ) -> Vec<f64> {
        let theta = kernel.log_params();
        (0..theta.len())
            .map(|p| {
                let at = |delta: f64| {
                    let mut t = theta.clone();
                    t[p] += delta;
                    let mut k = kernel.clone();
                    k.set_log_params(&t).unwrap();
                    f(&k)
                };
                (at(h) - at(-h)) / (2.0 * h)
            })
            .collect()
    }

    pub(crate) fn rel_err(analytic: &[f64], numeric: &[f64]) -> f64 {
        assert_eq!(analytic.len(), numeric.len());
        let scale = numeric.iter().fold(1e-3_f64, |m, v| m.max(v.abs()));
        analytic
            .iter()
            .zip(numeric)
            .map(|(a, f)| (a - f).abs())
            .fold(0.0, f64::max)
            / scale
    }

    fn contract(k: &Kernel, x: MatRef<'_, f64>, g: MatRef<'_, f64>) -> f64 {
        let m = k.matrix(x);
        let mut s = 0.0;
        for j in 0..m.ncols() {
            for i in 0..m.nrows() {
                s += g[(i, j)] * m[(i, j)];
            }
        }
        s
    }

    #[test]
    fn cached_leaves_give_the_same_matrix_and_gradients() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        for kernel in zoo() {
            let x = random_mat(9, 4, &mut rng);
            let g = dense::col_major(random_mat(9, 9, &mut rng).as_ref());
            let data = dense::row_major(x.as_ref());
            let rows = Rows {
                data: &data,
                n: 9,
                d: 4,
            };
            let (k, leaves) = kernel.matrix_with_leaves(rows);
            assert_eq!(k, kernel.matrix_raw(rows), "{kernel:?}");
            let backprop = |leaves: Option<&mut std::slice::Iter<'_, Vec<f64>>>| {
                let (mut dtheta, mut dx) = (Vec::new(), vec![0.0; 36]);
                let c = kernel.backprop_raw(rows, &g, 1.0, &mut dtheta, Some(&mut dx), leaves);
                dtheta.push(c);
                dtheta.extend(dx);
                dtheta
            };
            let mut iter = leaves.iter();
            let (cached, plain) = (backprop(Some(&mut iter)), backprop(None));
            assert!(iter.next().is_none(), "{kernel:?}: every leaf read");
            assert!(rel_err(&cached, &plain) < 1e-13, "{kernel:?}");
        }
    }

    /// dL/d(log θ) and (with `inputs`) dL/dX of L = Σ G_ij K_ij(X).
    fn gradients(
        kernel: &Kernel,
        x: MatRef<'_, f64>,
        g: MatRef<'_, f64>,
        inputs: bool,
    ) -> (Vec<f64>, Mat<f64>) {
        let (data, n, d) = rows_of(x);
        let g = dense::col_major(g);
        let (mut dtheta, mut dx) = (Vec::new(), vec![0.0; n * d]);
        let rows = Rows { data: &data, n, d };
        let dx_out = inputs.then_some(dx.as_mut_slice());
        kernel.backprop_raw(rows, &g, 1.0, &mut dtheta, dx_out, None);
        (dtheta, dense::mat_from_row_major(&dx, n, d))
    }

    #[test]
    fn matrix_gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let h = 1e-6;
        for kernel in zoo() {
            kernel.validate(4).unwrap();
            let x = random_mat(7, 4, &mut rng);
            let g = random_mat(7, 7, &mut rng);
            let (dtheta, dx) = gradients(&kernel, x.as_ref(), g.as_ref(), true);
            assert_eq!(dtheta, gradients(&kernel, x.as_ref(), g.as_ref(), false).0);
            let numeric =
                log_param_differences(&kernel, h, |k| contract(k, x.as_ref(), g.as_ref()));
            let e = rel_err(&dtheta, &numeric);
            assert!(e < 1e-5, "{kernel:?}: log-param gradient error {e}");
            let mut analytic = Vec::new();
            let mut numeric = Vec::new();
            for i in 0..7 {
                for c in 0..4 {
                    let at = |delta: f64| {
                        let mut xp = x.clone();
                        xp[(i, c)] += delta;
                        contract(&kernel, xp.as_ref(), g.as_ref())
                    };
                    analytic.push(dx[(i, c)]);
                    numeric.push((at(h) - at(-h)) / (2.0 * h));
                }
            }
            let e = rel_err(&analytic, &numeric);
            assert!(e < 1e-5, "{kernel:?}: input gradient error {e}");
        }
    }

    #[test]
    fn prior_variance_gradient_matches_finite_differences() {
        let h = 1e-6;
        for kernel in zoo() {
            let numeric = log_param_differences(&kernel, h, |k| k.prior_variance(false));
            let analytic = kernel.prior_variance_log_grad();
            assert_eq!(analytic.len(), kernel.n_params(), "{kernel:?}");
            let e = rel_err(&analytic, &numeric);
            assert!(e < 1e-6, "{kernel:?}: prior-variance gradient error {e}");
        }
    }

    #[test]
    fn cross_gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let h = 1e-6;
        let (na, nb, d) = (6, 4, 4);
        for kernel in zoo() {
            let a = random_mat(na, d, &mut rng);
            let b = random_mat(nb, d, &mut rng);
            let g = random_mat(na, nb, &mut rng);
            let contract = |k: &Kernel, a: &Mat<f64>, b: &Mat<f64>| -> f64 {
                let kab = k.cross(a.as_ref(), b.as_ref());
                (0..na)
                    .flat_map(|i| (0..nb).map(move |j| (i, j)))
                    .map(|(i, j)| g[(i, j)] * kab[(i, j)])
                    .sum()
            };
            let (ra, rb, gc) = (
                dense::row_major(a.as_ref()),
                dense::row_major(b.as_ref()),
                dense::col_major(g.as_ref()),
            );
            let (ka, kb) = (
                Rows {
                    data: &ra,
                    n: na,
                    d,
                },
                Rows {
                    data: &rb,
                    n: nb,
                    d,
                },
            );
            let (mut dtheta, mut da, mut db) = (Vec::new(), vec![0.0; na * d], vec![0.0; nb * d]);
            let value = kernel.backprop_cross_raw(
                ka,
                kb,
                &gc,
                1.0,
                &mut dtheta,
                Some(&mut da),
                Some(&mut db),
                None,
            );
            assert!((value - contract(&kernel, &a, &b)).abs() < 1e-10 * value.abs().max(1.0));
            // The same pass reading the forward pass's leaf values.
            let (values, leaves) = kernel.cross_with_leaves(ka, kb);
            assert_eq!(values, kernel.cross_raw(ka, kb));
            let (mut dtheta_l, mut da_l, mut db_l) =
                (Vec::new(), vec![0.0; na * d], vec![0.0; nb * d]);
            let mut iter = leaves.iter();
            let value_l = kernel.backprop_cross_raw(
                ka,
                kb,
                &gc,
                1.0,
                &mut dtheta_l,
                Some(&mut da_l),
                Some(&mut db_l),
                Some(&mut iter),
            );
            assert!(iter.next().is_none(), "{kernel:?}: every leaf read");
            let close = |x: &[f64], y: &[f64]| {
                x.len() == y.len()
                    && x.iter()
                        .zip(y)
                        .all(|(u, v)| (u - v).abs() <= 1e-12 * u.abs().max(1.0))
            };
            assert!((value_l - value).abs() <= 1e-12 * value.abs().max(1.0));
            assert!(close(&dtheta_l, &dtheta) && close(&da_l, &da) && close(&db_l, &db));
            let theta = kernel.log_params();
            let numeric: Vec<f64> = (0..theta.len())
                .map(|p| {
                    let at = |delta: f64| {
                        let mut t = theta.clone();
                        t[p] += delta;
                        let mut k = kernel.clone();
                        k.set_log_params(&t).unwrap();
                        contract(&k, &a, &b)
                    };
                    (at(h) - at(-h)) / (2.0 * h)
                })
                .collect();
            let e = rel_err(&dtheta, &numeric);
            assert!(e < 1e-5, "{kernel:?}: log-param gradient error {e}");
            for (side, analytic) in [(0, &da), (1, &db)] {
                let rows = if side == 0 { na } else { nb };
                let mut numeric = Vec::new();
                for i in 0..rows {
                    for c in 0..d {
                        let at = |delta: f64| {
                            let (mut ap, mut bp) = (a.clone(), b.clone());
                            if side == 0 {
                                ap[(i, c)] += delta;
                            } else {
                                bp[(i, c)] += delta;
                            }
                            contract(&kernel, &ap, &bp)
                        };
                        numeric.push((at(h) - at(-h)) / (2.0 * h));
                    }
                }
                let e = rel_err(analytic, &numeric);
                assert!(e < 1e-5, "{kernel:?}: side {side} input gradient error {e}");
            }
        }
    }

    #[test]
    fn cross_point_gradient_matches_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let h = 1e-6;
        for kernel in zoo() {
            let b = random_mat(6, 4, &mut rng);
            let x: Vec<f64> = (0..4).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (k, jac) = kernel.cross_point_grad(&x, b.as_ref());
            let xm = Mat::from_fn(1, 4, |_, c| x[c]);
            let cross = kernel.cross(xm.as_ref(), b.as_ref());
            for j in 0..6 {
                assert!((cross[(0, j)] - k[j]).abs() < 1e-14);
            }
            for c in 0..4 {
                let at = |delta: f64| {
                    let mut xp = x.clone();
                    xp[c] += delta;
                    kernel.cross_point_grad(&xp, b.as_ref()).0
                };
                let (plus, minus) = (at(h), at(-h));
                let numeric: Vec<f64> = (0..6).map(|j| (plus[j] - minus[j]) / (2.0 * h)).collect();
                let analytic: Vec<f64> = (0..6).map(|j| jac[(j, c)]).collect();
                let e = rel_err(&analytic, &numeric);
                assert!(e < 1e-5, "{kernel:?}: cross gradient error {e}");
            }
        }
    }

    #[test]
    fn white_noise_only_on_the_training_diagonal() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let x = random_mat(5, 4, &mut rng);
        for kernel in zoo() {
            let train = kernel.matrix(x.as_ref());
            let cross = kernel.cross(x.as_ref(), x.as_ref());
            for i in 0..5 {
                for j in 0..5 {
                    assert!((train[(i, j)] - train[(j, i)]).abs() < 1e-15);
                    if i != j {
                        assert_eq!(train[(i, j)], cross[(i, j)]);
                    }
                }
                assert!((train[(i, i)] - kernel.prior_variance(true)).abs() < 1e-14);
                assert!((cross[(i, i)] - kernel.prior_variance(false)).abs() < 1e-14);
            }
        }
        // Known values: SE at r = 1 and Matérn 3/2 / 5/2 at r = 1.
        let a = Mat::from_fn(1, 1, |_, _| 0.0);
        let b = Mat::from_fn(1, 1, |_, _| 2.0);
        let ard = Ard {
            columns: vec![0],
            lengthscales: vec![2.0],
        };
        let value = |k: Kernel| k.cross(a.as_ref(), b.as_ref())[(0, 0)];
        assert!((value(Kernel::SeArd(ard.clone())) - (-0.5f64).exp()).abs() < 1e-15);
        let m32 = (1.0 + SQRT3) * (-SQRT3).exp();
        assert!((value(Kernel::Matern32Ard(ard.clone())) - m32).abs() < 1e-15);
        let m52 = (1.0 + SQRT5 + 5.0 / 3.0) * (-SQRT5).exp();
        assert!((value(Kernel::Matern52Ard(ard)) - m52).abs() < 1e-15);
    }

    #[test]
    fn serde_round_trip_and_validation() {
        for kernel in zoo() {
            let text = serde_json::to_string(&kernel).unwrap();
            let back: Kernel = serde_json::from_str(&text).unwrap();
            assert_eq!(back, kernel);
        }
        let json = serde_json::json!({
            "kind": "sum",
            "terms": [
                {"kind": "product", "factors": [
                    {"kind": "matern32-ard", "columns": [0, 1], "lengthscales": [1.0, 1.0]},
                    {"kind": "constant", "variance": 1.0}
                ]},
                {"kind": "white", "variance": 0.01}
            ]
        });
        let parsed: Kernel = serde_json::from_value(json).unwrap();
        assert_eq!(parsed, Kernel::bo_cps(2));
        let unknown = serde_json::json!({"kind": "white", "variance": 1.0, "extra": 2});
        assert!(serde_json::from_value::<Kernel>(unknown).is_err());
        let unknown_leaf = serde_json::json!({
            "kind": "se-ard", "columns": [0], "lengthscales": [1.0], "variance": 2.0
        });
        assert!(serde_json::from_value::<Kernel>(unknown_leaf).is_err());

        assert!(Kernel::default_se(3).validate(3).is_ok());
        assert!(Kernel::default_se(3).validate(2).is_err());
        assert!(se(vec![0, 0], vec![1.0, 1.0]).validate(2).is_err());
        assert!(se(vec![0], vec![1.0, 1.0]).validate(2).is_err());
        assert!(se(vec![], vec![]).validate(2).is_err());
        assert!(se(vec![0], vec![-1.0]).validate(2).is_err());
        assert!(Kernel::White { variance: 0.0 }.validate(1).is_err());
        assert!(Kernel::Sum { terms: vec![] }.validate(1).is_err());
    }

    #[test]
    fn log_params_round_trip_in_tree_order() {
        let mut k = Kernel::default_se(2);
        assert_eq!(k.n_params(), 4);
        assert_eq!(
            k.param_kinds(),
            vec![
                ParamKind::Variance,
                ParamKind::Lengthscale { column: 0 },
                ParamKind::Lengthscale { column: 1 },
                ParamKind::Noise
            ]
        );
        let p = [0.5f64.ln(), 2.0f64.ln(), 3.0f64.ln(), 1e-3f64.ln()];
        k.set_log_params(&p).unwrap();
        let back = k.log_params();
        assert!(back.iter().zip(&p).all(|(a, b)| (a - b).abs() < 1e-15));
        assert!(matches!(&k, Kernel::Sum { terms } if matches!(&terms[1],
            Kernel::White { variance } if (variance - 1e-3).abs() < 1e-18)));
        assert!(k.set_log_params(&p[..3]).is_err());
    }
}
