//! Dense linear-algebra helpers: jittered Cholesky, solves by triangular
//! substitution (over `faer` matrices, and in place on plain column-major buffers
//! for the hot loops), log-determinants, the Gaussian entropy and ridge least
//! squares.
//!
//! The `faer` functions take inputs by shared reference and return fresh matrices.

use faer::linalg::triangular_solve::{
    solve_lower_triangular_in_place, solve_upper_triangular_in_place,
};
use faer::{Mat, MatRef, Par, Side};
use thiserror::Error;

/// First jitter, relative to the mean of the diagonal.
const JITTER_START: f64 = 1e-6;
/// Growth factor of the jitter between tries.
const JITTER_GROWTH: f64 = 10.0;
/// Number of jittered tries after the plain attempt fails.
const JITTER_TRIES: usize = 5;

/// Errors of the linear-algebra helpers.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LinalgError {
    /// A matrix could not be allocated (its size came from a client).
    #[error("{what}: cannot allocate {numbers} numbers")]
    OutOfMemory {
        /// Which matrix.
        what: &'static str,
        /// How many `f64`s it needed.
        numbers: usize,
    },
    /// A matrix that must be square is not.
    #[error("{what} must be square, got {rows}x{cols}")]
    NotSquare {
        /// Which argument.
        what: &'static str,
        /// Its number of rows.
        rows: usize,
        /// Its number of columns.
        cols: usize,
    },
    /// Two arguments have incompatible shapes.
    #[error("{what}: {found} rows, expected {expected}")]
    RowMismatch {
        /// Which argument.
        what: &'static str,
        /// Rows found.
        found: usize,
        /// Rows expected.
        expected: usize,
    },
    /// A matrix has no columns where at least one is needed.
    #[error("{what} has no columns")]
    NoColumns {
        /// Which argument.
        what: &'static str,
    },
    /// A matrix contains NaN or an infinity.
    #[error("{what} contains a non-finite value")]
    NonFinite {
        /// Which argument.
        what: &'static str,
    },
    /// The regularization strength is negative or not finite.
    #[error("relative lambda must be finite and >= 0, got {0}")]
    InvalidLambda(f64),
    /// Cholesky failed even with the largest jitter.
    #[error("matrix is not positive definite, even with jitter {last_jitter:e} ({tries} jittered tries)")]
    NotPositiveDefinite {
        /// Number of jittered attempts made.
        tries: usize,
        /// Largest jitter tried.
        last_jitter: f64,
    },
}

/// Cholesky factor `L` (lower, `A = L Lᵀ`) of a symmetric PSD matrix, adding
/// jitter to the diagonal when needed.
///
/// Tries `A` as is; on failure tries `A + εI` with ε = mean(diag A)·1e-6, then
/// ×10 each time, for up to 5 jittered tries (ε starts at 1e-6 when the mean
/// diagonal is not positive). Returns `(L, ε)`, with ε = 0 when no jitter was
/// needed. Only the lower triangle of `a` is read.
pub fn jittered_cholesky(a: MatRef<'_, f64>) -> Result<(Mat<f64>, f64), LinalgError> {
    let n = a.nrows();
    if a.ncols() != n {
        return Err(LinalgError::NotSquare {
            what: "matrix",
            rows: n,
            cols: a.ncols(),
        });
    }
    if !a.is_all_finite() {
        return Err(LinalgError::NonFinite { what: "matrix" });
    }
    if let Ok(llt) = a.llt(Side::Lower) {
        return Ok((llt.L().to_owned(), 0.0));
    }
    let mean_diag = (0..n).map(|i| a[(i, i)]).sum::<f64>() / n as f64;
    let scale = if mean_diag > 0.0 { mean_diag } else { 1.0 };
    let mut jitter = scale * JITTER_START;
    for _ in 0..JITTER_TRIES {
        let mut shifted = a.to_owned();
        for i in 0..n {
            shifted[(i, i)] += jitter;
        }
        if let Ok(llt) = shifted.llt(Side::Lower) {
            return Ok((llt.L().to_owned(), jitter));
        }
        jitter *= JITTER_GROWTH;
    }
    Err(LinalgError::NotPositiveDefinite {
        tries: JITTER_TRIES,
        last_jitter: jitter / JITTER_GROWTH,
    })
}

/// Solves `L Lᵀ X = B` by forward then backward triangular substitution.
///
/// `l` is a square lower Cholesky factor (its upper triangle is ignored) and
/// `b` has as many rows as `l`.
pub fn cholesky_solve(l: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Result<Mat<f64>, LinalgError> {
    if l.ncols() != l.nrows() {
        return Err(LinalgError::NotSquare {
            what: "cholesky factor",
            rows: l.nrows(),
            cols: l.ncols(),
        });
    }
    if b.nrows() != l.nrows() {
        return Err(LinalgError::RowMismatch {
            what: "right-hand side",
            found: b.nrows(),
            expected: l.nrows(),
        });
    }
    let mut x = b.to_owned();
    solve_lower_triangular_in_place(l, x.as_mut(), Par::Seq);
    solve_upper_triangular_in_place(l.transpose(), x.as_mut(), Par::Seq);
    Ok(x)
}

/// Solves `L X = B` for a square lower-triangular `l` (its upper triangle is
/// ignored); `b` has as many rows as `l`.
pub fn solve_lower(l: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    let mut x = b.to_owned();
    solve_lower_triangular_in_place(l, x.as_mut(), Par::Seq);
    x
}

/// Defines a function whose body is compiled twice: for the portable x86-64
/// baseline (two f64 lanes) and with AVX2 (four lanes), picked at run time by
/// what the CPU has (detected once, then a cached flag). The arithmetic is the
/// same in both (no fused multiply-adds), so are the results.
macro_rules! widest_simd {
    ($(#[$doc:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$doc])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    portable($($arg),*)
                }
                if std::is_x86_feature_detected!("avx2") {
                    // SAFETY: this CPU has AVX2, checked just above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}

/// Solves `L x = b` in place; `l` is an n×n column-major lower-triangular factor
/// as a plain buffer (the hot loops keep their factors in `Vec<f64>`).
pub(crate) fn forward_solve(l: &[f64], b: &mut [f64]) {
    forward_solve_strided(l, b.len(), b);
}

widest_simd! {
    /// [`forward_solve`] with column `j` of the factor at `l[j * stride..]`
    /// (`stride` ≥ n: a factor stored with room for more rows).
    pub(crate) fn forward_solve_strided(l: &[f64], stride: usize, b: &mut [f64]) {
        let n = b.len();
        for j in 0..n {
            let col = &l[j * stride..j * stride + n];
            b[j] /= col[j];
            let bj = b[j];
            for (bi, lij) in b[j + 1..].iter_mut().zip(&col[j + 1..]) {
                *bi -= lij * bj;
            }
        }
    }
}

/// Solves `Lᵀ x = b` in place; `l` is an n×n column-major lower-triangular factor.
pub(crate) fn backward_solve(l: &[f64], b: &mut [f64]) {
    backward_solve_strided(l, b.len(), b);
}

widest_simd! {
    /// [`backward_solve`] with column `j` of the factor at `l[j * stride..]`.
    pub(crate) fn backward_solve_strided(l: &[f64], stride: usize, b: &mut [f64]) {
        let n = b.len();
        for j in (0..n).rev() {
            let col = &l[j * stride..j * stride + n];
            b[j] = (b[j] - dot_portable(&b[j + 1..], &col[j + 1..])) / col[j];
        }
    }
}

widest_simd! {
    /// Dot product (four partial sums, so that the loop vectorizes).
    pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
        dot_portable(a, b)
    }
}

/// [`dot`]'s loop, for inlining into other vectorized loops.
#[inline(always)]
fn dot_portable(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0.0; 4];
    let (ca, cb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..4 {
            acc[k] += x[k] * y[k];
        }
    }
    (acc[0] + acc[1]) + (acc[2] + acc[3]) + tail
}

widest_simd! {
    /// Rank-m update of a Cholesky factor in place: `l` (n×n column-major,
    /// lower) becomes the factor of `L Lᵀ + Σ_r v_r v_rᵀ` for the m vectors
    /// `vs` holds one after the other (length m·n), in O(mn²): each v_r is
    /// rotated into the factor column by column (Golub & Van Loan §6.5.4), all
    /// of them while a column is at hand. `vs` is overwritten. Returns false
    /// (and leaves `l` partly updated) if a diagonal entry stops being a
    /// positive finite number; the caller then factors the matrix anew.
    pub(crate) fn cholesky_rank_update(l: &mut [f64], vs: &mut [f64]) -> bool {
        let n = l.len().isqrt();
        for k in 0..n {
            let col = &mut l[k * n..(k + 1) * n];
            for v in vs.chunks_exact_mut(n) {
                let (diag, vk) = (col[k], v[k]);
                let r = (diag * diag + vk * vk).sqrt();
                if !(r.is_finite() && diag > 0.0) {
                    return false;
                }
                let (c, s, inv_c) = (r / diag, vk / diag, diag / r);
                col[k] = r;
                for (lik, vi) in col[k + 1..].iter_mut().zip(&mut v[k + 1..]) {
                    *lik = (*lik + s * *vi) * inv_c;
                    *vi = c * *vi - s * *lik;
                }
            }
        }
        true
    }
}

widest_simd! {
    /// `y += alpha · L x` for an n×n column-major lower-triangular `l` (its
    /// upper triangle is not read), n = `x.len()` = `y.len()`: for each column j,
    /// `y[j..] += alpha · x_j · L[j.., j]`.
    pub(crate) fn lower_matvec_add(l: &[f64], alpha: f64, x: &[f64], y: &mut [f64]) {
        let n = x.len();
        for (j, xj) in x.iter().enumerate() {
            let scaled = alpha * xj;
            let col = &l[j * n + j..(j + 1) * n];
            for (yi, lij) in y[j..].iter_mut().zip(col) {
                *yi += scaled * lij;
            }
        }
    }
}

/// Differential entropy ½(D ln 2πe + ln det Σ) of a D-dimensional Gaussian, from
/// the Cholesky factor of Σ.
pub fn gaussian_entropy(chol: MatRef<'_, f64>) -> f64 {
    let d = chol.nrows() as f64;
    0.5 * (d * (2.0 * std::f64::consts::PI * std::f64::consts::E).ln()
        + log_det_from_cholesky(chol))
}

/// `ln det(L Lᵀ) = 2 Σ ln L_ii`, read from the diagonal of a Cholesky factor.
///
/// Reads the leading diagonal only; a non-positive diagonal entry gives NaN or −∞.
pub fn log_det_from_cholesky(l: MatRef<'_, f64>) -> f64 {
    let n = l.nrows().min(l.ncols());
    2.0 * (0..n).map(|i| l[(i, i)].ln()).sum::<f64>()
}

/// Ridge least squares: solves `(XᵀX + λI) W = XᵀY` for `W` (p×k), with
/// `λ = relative_lambda · trace(XᵀX) / p`, via [`jittered_cholesky`].
///
/// `x` is the n×p design, `y` the n×k targets.
pub fn ridge_least_squares(
    x: MatRef<'_, f64>,
    y: MatRef<'_, f64>,
    relative_lambda: f64,
) -> Result<Mat<f64>, LinalgError> {
    let p = x.ncols();
    if p == 0 {
        return Err(LinalgError::NoColumns { what: "design" });
    }
    if y.nrows() != x.nrows() {
        return Err(LinalgError::RowMismatch {
            what: "targets",
            found: y.nrows(),
            expected: x.nrows(),
        });
    }
    if !(relative_lambda.is_finite() && relative_lambda >= 0.0) {
        return Err(LinalgError::InvalidLambda(relative_lambda));
    }
    if !x.is_all_finite() {
        return Err(LinalgError::NonFinite { what: "design" });
    }
    if !y.is_all_finite() {
        return Err(LinalgError::NonFinite { what: "targets" });
    }
    let mut gram = x.transpose() * x;
    let trace = (0..p).map(|i| gram[(i, i)]).sum::<f64>();
    let lambda = relative_lambda * trace / p as f64;
    for i in 0..p {
        gram[(i, i)] += lambda;
    }
    let rhs = x.transpose() * y;
    let (l, _) = jittered_cholesky(gram.as_ref())?;
    cholesky_solve(l.as_ref(), rhs.as_ref())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gp::dense::col_major;

    fn max_abs_diff(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> f64 {
        assert_eq!((a.nrows(), a.ncols()), (b.nrows(), b.ncols()));
        let mut m = 0.0_f64;
        for j in 0..a.ncols() {
            for i in 0..a.nrows() {
                m = m.max((a[(i, j)] - b[(i, j)]).abs());
            }
        }
        m
    }

    /// A well-conditioned SPD matrix: `M Mᵀ + n I` with a deterministic `M`.
    fn spd(n: usize) -> Mat<f64> {
        let m = Mat::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 5) as f64 - 2.0);
        let mut a = &m * m.transpose();
        for i in 0..n {
            a[(i, i)] += n as f64;
        }
        a
    }

    #[test]
    fn cholesky_reconstructs_matrix() {
        let a = spd(6);
        let (l, jitter) = jittered_cholesky(a.as_ref()).unwrap();
        assert_eq!(jitter, 0.0);
        // Upper triangle of L is zero.
        for j in 1..6 {
            for i in 0..j {
                assert_eq!(l[(i, j)], 0.0);
            }
        }
        let back = &l * l.transpose();
        assert!(max_abs_diff(back.as_ref(), a.as_ref()) < 1e-12);
    }

    #[test]
    fn solve_has_tiny_residual() {
        let a = spd(5);
        let b = Mat::from_fn(5, 3, |i, j| (i as f64 - 2.0) * (j as f64 + 1.0));
        let (l, _) = jittered_cholesky(a.as_ref()).unwrap();
        let x = cholesky_solve(l.as_ref(), b.as_ref()).unwrap();
        let residual = &a * &x - &b;
        assert!(max_abs_diff(residual.as_ref(), Mat::<f64>::zeros(5, 3).as_ref()) < 1e-12);
    }

    #[test]
    fn log_det_matches_known_values() {
        // det [[4, 2], [2, 3]] = 8.
        let a = Mat::from_fn(2, 2, |i, j| [[4.0, 2.0], [2.0, 3.0]][i][j]);
        let (l, _) = jittered_cholesky(a.as_ref()).unwrap();
        assert!((log_det_from_cholesky(l.as_ref()) - 8.0_f64.ln()).abs() < 1e-12);
        // Against the eigenvalues of a larger matrix.
        let a = spd(6);
        let (l, _) = jittered_cholesky(a.as_ref()).unwrap();
        let eig = a.self_adjoint_eigenvalues(Side::Lower).unwrap();
        let expected: f64 = eig.iter().map(|e| e.ln()).sum();
        assert!((log_det_from_cholesky(l.as_ref()) - expected).abs() < 1e-10);
    }

    #[test]
    fn jitter_kicks_in_for_singular_psd() {
        // Rank one: v vᵀ with v = (1, 2, 3); mean diagonal 14/3.
        let v = [1.0, 2.0, 3.0];
        let a = Mat::from_fn(3, 3, |i, j| v[i] * v[j]);
        let (l, jitter) = jittered_cholesky(a.as_ref()).unwrap();
        assert!(jitter > 0.0);
        let base = 14.0 / 3.0 * 1e-6;
        // One of base · 10^k for k = 0..5.
        assert!((0..5).any(|k| (jitter / (base * 10f64.powi(k)) - 1.0).abs() < 1e-12));
        let mut shifted = a.clone();
        for i in 0..3 {
            shifted[(i, i)] += jitter;
        }
        let back = &l * l.transpose();
        assert!(max_abs_diff(back.as_ref(), shifted.as_ref()) < 1e-12);
        // The zero matrix also factors (absolute jitter).
        let (_, jitter) = jittered_cholesky(Mat::<f64>::zeros(2, 2).as_ref()).unwrap();
        assert_eq!(jitter, 1e-6);
    }

    #[test]
    fn cholesky_rejects_bad_input() {
        let indefinite = Mat::from_fn(2, 2, |i, j| if i == j { -1.0 } else { 0.0 });
        assert!(matches!(
            jittered_cholesky(indefinite.as_ref()),
            Err(LinalgError::NotPositiveDefinite { tries: 5, .. })
        ));
        let rect = Mat::<f64>::zeros(2, 3);
        assert!(jittered_cholesky(rect.as_ref()).is_err());
        let mut nan = spd(2);
        nan[(0, 1)] = f64::NAN;
        assert!(jittered_cholesky(nan.as_ref()).is_err());
        let l = spd(3);
        assert!(cholesky_solve(l.as_ref(), Mat::<f64>::zeros(2, 1).as_ref()).is_err());
        assert!(cholesky_solve(rect.as_ref(), Mat::<f64>::zeros(2, 1).as_ref()).is_err());
    }

    #[test]
    fn buffer_solves_and_dot() {
        // L = [[2, 0], [1, 3]] column-major: L x = (4, 11) → x = (2, 3); Lᵀ y = (7, 9) → y = (2, 3).
        let l = [2.0, 1.0, 0.0, 3.0];
        let mut b = [4.0, 11.0];
        forward_solve(&l, &mut b);
        assert_eq!(b, [2.0, 3.0]);
        let mut b = [7.0, 9.0];
        backward_solve(&l, &mut b);
        assert_eq!(b, [2.0, 3.0]);
        assert_eq!(dot(&[1.0, 2.0], &[3.0, 4.0]), 11.0);
        let long: Vec<f64> = (0..11).map(|i| i as f64).collect();
        assert_eq!(dot(&long, &long), 385.0);
        // Against the faer solve on a larger factor.
        let (chol, _) = jittered_cholesky(spd(6).as_ref()).unwrap();
        let rhs = Mat::from_fn(6, 1, |i, _| i as f64 - 2.5);
        let expected = solve_lower(chol.as_ref(), rhs.as_ref());
        let buffer = col_major(chol.as_ref());
        let mut x: Vec<f64> = (0..6).map(|i| rhs[(i, 0)]).collect();
        forward_solve(&buffer, &mut x);
        assert!((0..6).all(|i| (x[i] - expected[(i, 0)]).abs() < 1e-12));
    }

    #[test]
    fn rank_updates_match_a_fresh_factorization() {
        let n = 9;
        let a = spd(n);
        let (chol, _) = jittered_cholesky(a.as_ref()).unwrap();
        let mut factor = col_major(chol.as_ref());
        let mut updated = a.clone();
        let mut vs = Vec::new();
        for round in 0..3 {
            let v: Vec<f64> = (0..n)
                .map(|i| ((i * 5 + round * 3) % 7) as f64 - 3.0)
                .collect();
            for i in 0..n {
                for j in 0..n {
                    updated[(i, j)] += v[i] * v[j];
                }
            }
            vs.extend_from_slice(&v);
        }
        assert!(cholesky_rank_update(&mut factor, &mut vs));
        let (expected, jitter) = jittered_cholesky(updated.as_ref()).unwrap();
        assert_eq!(jitter, 0.0);
        let ours = MatRef::from_column_major_slice(&factor, n, n);
        assert!(max_abs_diff(ours, expected.as_ref()) < 1e-12);
        // A factor with a zero on its diagonal cannot be updated.
        let mut singular = vec![0.0; 4];
        assert!(!cholesky_rank_update(&mut singular, &mut [1.0, 1.0]));
    }

    #[test]
    fn lower_matvec_add_matches_faer() {
        let n = 7;
        let (chol, _) = jittered_cholesky(spd(n).as_ref()).unwrap();
        let buffer = col_major(chol.as_ref());
        let x: Vec<f64> = (0..n).map(|i| i as f64 - 3.0).collect();
        let mut y = vec![1.0; n];
        lower_matvec_add(&buffer, 0.5, &x, &mut y);
        let expected = &chol * Mat::from_fn(n, 1, |i, _| x[i]);
        assert!((0..n).all(|i| (y[i] - (1.0 + 0.5 * expected[(i, 0)])).abs() < 1e-12));
    }

    #[test]
    fn gaussian_entropy_matches_the_closed_form() {
        // Σ = diag(4, 9): ½(2 ln 2πe + ln 36).
        let chol = Mat::from_fn(2, 2, |i, j| if i == j { [2.0, 3.0][i] } else { 0.0 });
        let two_pi_e = 2.0 * std::f64::consts::PI * std::f64::consts::E;
        let expected = 0.5 * (2.0 * two_pi_e.ln() + 36f64.ln());
        assert!((gaussian_entropy(chol.as_ref()) - expected).abs() < 1e-12);
    }

    #[test]
    fn ridge_recovers_exact_coefficients() {
        let (n, p, k) = (40, 4, 2);
        let x = Mat::from_fn(n, p, |i, j| ((i as f64 + 1.0) * (j as f64 + 0.5)).sin());
        let w = Mat::from_fn(p, k, |i, j| i as f64 - 1.5 * j as f64 + 0.25);
        let y = &x * &w;
        let x_before = x.clone();
        let fitted = ridge_least_squares(x.as_ref(), y.as_ref(), 1e-12).unwrap();
        assert!(max_abs_diff(fitted.as_ref(), w.as_ref()) < 1e-8);
        assert_eq!(x, x_before);
    }

    #[test]
    fn ridge_rejects_bad_input() {
        let x = Mat::<f64>::zeros(3, 2);
        assert!(ridge_least_squares(x.as_ref(), Mat::<f64>::zeros(4, 1).as_ref(), 0.0).is_err());
        assert!(ridge_least_squares(x.as_ref(), Mat::<f64>::zeros(3, 1).as_ref(), -1.0).is_err());
        let empty = Mat::<f64>::zeros(3, 0);
        assert!(
            ridge_least_squares(empty.as_ref(), Mat::<f64>::zeros(3, 1).as_ref(), 0.0).is_err()
        );
        // All-zero design: jitter rescues it and the answer is zero.
        let w = ridge_least_squares(x.as_ref(), Mat::<f64>::zeros(3, 1).as_ref(), 0.0).unwrap();
        assert_eq!(w, Mat::<f64>::zeros(2, 1));
    }
}
