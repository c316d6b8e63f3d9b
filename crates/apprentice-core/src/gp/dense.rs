//! Plain buffers for the hot loops, and conversions at the `faer` boundary.
//!
//! Kernel matrices, inputs and Cholesky factors live in `Vec<f64>` inside the GP
//! code: element access through `faer` indexing is slow in unoptimized (test)
//! builds, and single right-hand-side triangular solves are faster hand-rolled
//! (those solves and the dot product are in [`crate::linalg`]).

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::inverse as llt_inverse;
use faer::{Mat, MatRef, Par};

/// Row-major points: `n` rows of `d` coordinates.
#[derive(Clone, Copy)]
pub(crate) struct Rows<'a> {
    /// `n * d` values, row after row.
    pub data: &'a [f64],
    /// Number of points.
    pub n: usize,
    /// Coordinates per point.
    pub d: usize,
}

impl<'a> Rows<'a> {
    /// Row `i`.
    pub fn row(&self, i: usize) -> &'a [f64] {
        &self.data[i * self.d..(i + 1) * self.d]
    }
}

/// Column-major copy of `m`.
pub(crate) fn col_major(m: MatRef<'_, f64>) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for j in 0..m.ncols() {
        match m.col(j).try_as_col_major() {
            Some(c) => out.extend_from_slice(c.as_slice()),
            None => out.extend(m.col(j).iter().copied()),
        }
    }
    out
}

/// Row-major copy of `m`.
pub(crate) fn row_major(m: MatRef<'_, f64>) -> Vec<f64> {
    let (r, c) = (m.nrows(), m.ncols());
    let cm = col_major(m);
    let mut out = vec![0.0; r * c];
    for j in 0..c {
        for i in 0..r {
            out[i * c + j] = cm[i + j * r];
        }
    }
    out
}

/// A `faer` matrix from a column-major buffer.
pub(crate) fn mat_from_col_major(v: &[f64], rows: usize, cols: usize) -> Mat<f64> {
    let mut m = Mat::zeros(rows, cols);
    for j in 0..cols {
        m.col_as_slice_mut(j)
            .copy_from_slice(&v[j * rows..(j + 1) * rows]);
    }
    m
}

/// A `faer` matrix from a row-major buffer.
pub(crate) fn mat_from_row_major(v: &[f64], rows: usize, cols: usize) -> Mat<f64> {
    let mut cm = vec![0.0; rows * cols];
    for i in 0..rows {
        for j in 0..cols {
            cm[i + j * rows] = v[i * cols + j];
        }
    }
    mat_from_col_major(&cm, rows, cols)
}

/// K⁻¹ (full, column-major n×n) from the lower Cholesky factor `l` of K, by
/// faer's triangular inverse and triangular product (about a third of the flops
/// of solving against the identity).
pub(crate) fn inverse_from_cholesky(l: MatRef<'_, f64>) -> Vec<f64> {
    let n = l.nrows();
    let mut inv = Mat::<f64>::zeros(n, n);
    let mut buffer = MemBuffer::new(llt_inverse::inverse_scratch::<f64>(n, Par::Seq));
    llt_inverse::inverse(inv.as_mut(), l, Par::Seq, MemStack::new(&mut buffer));
    // Only the lower triangle is written: mirror it.
    let mut out = col_major(inv.as_ref());
    for j in 0..n {
        for i in j + 1..n {
            out[j + i * n] = out[i + j * n];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_and_solves() {
        let m = Mat::from_fn(3, 2, |i, j| (i * 2 + j) as f64);
        assert_eq!(col_major(m.as_ref()), vec![0.0, 2.0, 4.0, 1.0, 3.0, 5.0]);
        assert_eq!(row_major(m.as_ref()), vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(mat_from_col_major(&col_major(m.as_ref()), 3, 2), m);
        assert_eq!(mat_from_row_major(&row_major(m.as_ref()), 3, 2), m);
        // A transposed view is not column-major: the fallback path.
        assert_eq!(col_major(m.transpose()), row_major(m.as_ref()));
        // K = L Lᵀ = [[4, 2], [2, 10]]: K⁻¹ = [[10, −2], [−2, 4]] / 36.
        let l = [2.0, 1.0, 0.0, 3.0];
        let inv = inverse_from_cholesky(mat_from_col_major(&l, 2, 2).as_ref());
        let expected = [10.0 / 36.0, -2.0 / 36.0, -2.0 / 36.0, 4.0 / 36.0];
        assert!(inv
            .iter()
            .zip(&expected)
            .all(|(a, b)| (a - b).abs() < 1e-15));
    }
}
