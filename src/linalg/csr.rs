//! Compressed sparse row matrices and the Galerkin triple product `P^T A P`.

use super::{par_chunk, use_par};
use rayon::prelude::*;

/// Sparse matrix in CSR format.  Invariant: column indices are sorted and
/// unique within each row, `row_ptr.len() == nrows + 1`, every column
/// `< ncols`.
#[derive(Clone, Debug, PartialEq)]
pub struct Csr {
    pub nrows: usize,
    pub ncols: usize,
    pub row_ptr: Vec<usize>,
    pub col_idx: Vec<u32>,
    pub vals: Vec<f64>,
}

/// Dot product of one sparse row with a dense vector.  Two accumulators for
/// pipelining; serial and parallel matvecs both call this, so they agree bit
/// for bit.
#[inline(always)]
fn sparse_dot(cols: &[u32], vals: &[f64], x: &[f64]) -> f64 {
    let mut s0 = 0.0;
    let mut s1 = 0.0;
    let mut cc = cols.chunks_exact(2);
    let mut vv = vals.chunks_exact(2);
    for (c, v) in (&mut cc).zip(&mut vv) {
        s0 += v[0] * x[c[0] as usize];
        s1 += v[1] * x[c[1] as usize];
    }
    if let (Some(c), Some(v)) = (cc.remainder().first(), vv.remainder().first()) {
        s0 += v * x[*c as usize];
    }
    s0 + s1
}

impl Csr {
    /// Builds a matrix from `(row, col, value)` triplets, summing duplicates.
    pub fn from_triplets(nrows: usize, ncols: usize, t: &[(usize, usize, f64)]) -> Csr {
        assert!(ncols <= u32::MAX as usize, "Csr: too many columns for u32 indices");
        // Counting sort by row, then sort each row by column and merge.
        let mut cnt = vec![0usize; nrows + 1];
        for &(i, j, _) in t {
            assert!(i < nrows && j < ncols, "Csr::from_triplets: ({i},{j}) out of range");
            cnt[i + 1] += 1;
        }
        for i in 0..nrows {
            cnt[i + 1] += cnt[i];
        }
        let mut next = cnt.clone();
        let mut tmp: Vec<(u32, f64)> = vec![(0, 0.0); t.len()];
        for &(i, j, v) in t {
            tmp[next[i]] = (j as u32, v);
            next[i] += 1;
        }
        let mut row_ptr = Vec::with_capacity(nrows + 1);
        let mut col_idx = Vec::with_capacity(t.len());
        let mut vals = Vec::with_capacity(t.len());
        row_ptr.push(0);
        for i in 0..nrows {
            let row = &mut tmp[cnt[i]..cnt[i + 1]];
            // Stable sort keeps the summation order of duplicates = input order.
            row.sort_by_key(|e| e.0);
            let start = col_idx.len();
            for &(j, v) in row.iter() {
                if col_idx.len() > start && *col_idx.last().unwrap() == j {
                    *vals.last_mut().unwrap() += v;
                } else {
                    col_idx.push(j);
                    vals.push(v);
                }
            }
            row_ptr.push(col_idx.len());
        }
        Csr {
            nrows,
            ncols,
            row_ptr,
            col_idx,
            vals,
        }
    }

    /// Builds a pattern-only matrix (all values zero) from sorted, duplicate
    /// free column lists.
    pub fn from_sorted_rows(nrows: usize, ncols: usize, rows: &[Vec<u32>]) -> Csr {
        assert_eq!(rows.len(), nrows, "Csr::from_sorted_rows: wrong number of rows");
        let nnz: usize = rows.iter().map(|r| r.len()).sum();
        let mut row_ptr = Vec::with_capacity(nrows + 1);
        let mut col_idx = Vec::with_capacity(nnz);
        row_ptr.push(0);
        for r in rows {
            debug_assert!(r.windows(2).all(|w| w[0] < w[1]), "row not sorted/unique");
            debug_assert!(r.iter().all(|&c| (c as usize) < ncols), "column out of range");
            col_idx.extend_from_slice(r);
            row_ptr.push(col_idx.len());
        }
        Csr {
            nrows,
            ncols,
            row_ptr,
            col_idx,
            vals: vec![0.0; nnz],
        }
    }

    #[inline]
    pub fn nnz(&self) -> usize {
        self.col_idx.len()
    }

    /// Column indices of row `i`.
    #[inline]
    pub fn row_cols(&self, i: usize) -> &[u32] {
        &self.col_idx[self.row_ptr[i]..self.row_ptr[i + 1]]
    }

    /// Values of row `i`.
    #[inline]
    pub fn row_vals(&self, i: usize) -> &[f64] {
        &self.vals[self.row_ptr[i]..self.row_ptr[i + 1]]
    }

    /// Position of entry `(i, j)` in `vals` (binary search within the row).
    pub fn find(&self, i: usize, j: usize) -> Option<usize> {
        if i >= self.nrows || j >= self.ncols {
            return None;
        }
        let s = self.row_ptr[i];
        self.row_cols(i)
            .binary_search(&(j as u32))
            .ok()
            .map(|k| s + k)
    }

    /// `(A x)_i`.
    #[inline(always)]
    pub(crate) fn row_dot(&self, i: usize, x: &[f64]) -> f64 {
        let (s, e) = (self.row_ptr[i], self.row_ptr[i + 1]);
        sparse_dot(&self.col_idx[s..e], &self.vals[s..e], x)
    }

    /// `y = A x`, parallel over row blocks on large matrices.
    pub fn matvec(&self, x: &[f64], y: &mut [f64]) {
        assert_eq!(x.len(), self.ncols, "Csr::matvec: x has wrong length");
        assert_eq!(y.len(), self.nrows, "Csr::matvec: y has wrong length");
        if !use_par(self.nrows) {
            return self.matvec_serial(x, y);
        }
        let chunk = par_chunk(self.nrows);
        y.par_chunks_mut(chunk).enumerate().for_each(|(c, yb)| {
            let r0 = c * chunk;
            for (k, yi) in yb.iter_mut().enumerate() {
                *yi = self.row_dot(r0 + k, x);
            }
        });
    }

    /// `y = A x` on the calling thread.
    pub fn matvec_serial(&self, x: &[f64], y: &mut [f64]) {
        assert_eq!(x.len(), self.ncols, "Csr::matvec: x has wrong length");
        assert_eq!(y.len(), self.nrows, "Csr::matvec: y has wrong length");
        for (i, yi) in y.iter_mut().enumerate() {
            *yi = self.row_dot(i, x);
        }
    }

    /// `y += A x` (used for the prolongation `x_fine += P x_coarse`).
    pub(crate) fn matvec_add(&self, x: &[f64], y: &mut [f64]) {
        assert_eq!(x.len(), self.ncols);
        assert_eq!(y.len(), self.nrows);
        super::map_mut(y, |i, yi| *yi += self.row_dot(i, x));
    }

    /// Transpose together with, for every entry of the transpose, the position
    /// of the same entry in `self.vals`.
    pub(crate) fn transpose_with_map(&self) -> (Csr, Vec<usize>) {
        assert!(self.nrows <= u32::MAX as usize);
        let mut ptr = vec![0usize; self.ncols + 1];
        for &j in &self.col_idx {
            ptr[j as usize + 1] += 1;
        }
        for j in 0..self.ncols {
            ptr[j + 1] += ptr[j];
        }
        let nnz = self.nnz();
        let mut next = ptr.clone();
        let mut col_idx = vec![0u32; nnz];
        let mut vals = vec![0.0; nnz];
        let mut map = vec![0usize; nnz];
        // Rows are visited in increasing order, so the transposed rows come out
        // sorted.
        for i in 0..self.nrows {
            for k in self.row_ptr[i]..self.row_ptr[i + 1] {
                let j = self.col_idx[k] as usize;
                let q = next[j];
                next[j] += 1;
                col_idx[q] = i as u32;
                vals[q] = self.vals[k];
                map[q] = k;
            }
        }
        (
            Csr {
                nrows: self.ncols,
                ncols: self.nrows,
                row_ptr: ptr,
                col_idx,
                vals,
            },
            map,
        )
    }

    pub fn transpose(&self) -> Csr {
        self.transpose_with_map().0
    }

    /// Diagonal entries (0 where a row stores no diagonal entry).
    pub fn diagonal(&self) -> Vec<f64> {
        let n = self.nrows.min(self.ncols);
        (0..n)
            .map(|i| self.find(i, i).map_or(0.0, |k| self.vals[k]))
            .collect()
    }
}

/// Splits `vals` (laid out by `row_ptr`) into mutable pieces, one per block of
/// `chunk` consecutive rows, so that row blocks can be filled in parallel.
fn split_rows_mut<'a>(
    row_ptr: &[usize],
    mut vals: &'a mut [f64],
    chunk: usize,
) -> Vec<(usize, usize, &'a mut [f64])> {
    let nrows = row_ptr.len() - 1;
    let mut out = Vec::with_capacity(nrows.div_ceil(chunk.max(1)));
    let mut r0 = 0;
    while r0 < nrows {
        let r1 = (r0 + chunk).min(nrows);
        let (head, tail) = vals.split_at_mut(row_ptr[r1] - row_ptr[r0]);
        out.push((r0, r1, head));
        vals = tail;
        r0 = r1;
    }
    out
}

/// Symbolic plan of the Galerkin product `C = P^T A P` for fixed sparsity
/// patterns of `A` (n x n) and `P` (n x m).
///
/// The product is formed row by row of `C` in one pass (Gustavson style):
/// `C[j, :] = sum_{i: P_ij != 0} P_ij sum_k A_ik P[k, :]`, accumulated in a
/// dense per-thread work vector of length `m`.  The plan keeps the pattern of
/// `P^T` (with a map back into `P.vals`, so changed values of `P` are honoured
/// too) and the pattern of `C`; the numeric phase then needs no allocation
/// beyond one accumulator per task and parallelises over rows of `C`.
#[derive(Clone, Debug)]
pub struct Ptap {
    n: usize,
    m: usize,
    a_nnz: usize,
    p_nnz: usize,
    c_nnz: usize,
    /// Pattern of P^T: for coarse row j, the fine rows i with P_ij != 0 ...
    pt_ptr: Vec<usize>,
    pt_row: Vec<u32>,
    /// ... and the position of P_ij in `p.vals`.
    pt_src: Vec<usize>,
}

impl Ptap {
    /// Symbolic and numeric phase; returns the plan and `C = P^T A P`.
    pub fn new(a: &Csr, p: &Csr) -> (Ptap, Csr) {
        assert_eq!(a.nrows, a.ncols, "Ptap: A must be square");
        assert_eq!(p.nrows, a.nrows, "Ptap: P must have as many rows as A");
        let (n, m) = (p.nrows, p.ncols);
        let (pt, pt_src) = p.transpose_with_map();
        let plan = Ptap {
            n,
            m,
            a_nnz: a.nnz(),
            p_nnz: p.nnz(),
            c_nnz: 0,
            pt_ptr: pt.row_ptr,
            pt_row: pt.col_idx,
            pt_src,
        };
        // Symbolic: the column set of each row of C, found with a marker array.
        let sym_row = |mark: &mut Vec<u32>, j: usize| -> Vec<u32> {
            let mut cols = Vec::new();
            for &i in &plan.pt_row[plan.pt_ptr[j]..plan.pt_ptr[j + 1]] {
                for &k in a.row_cols(i as usize) {
                    for &l in p.row_cols(k as usize) {
                        if mark[l as usize] != j as u32 {
                            mark[l as usize] = j as u32;
                            cols.push(l);
                        }
                    }
                }
            }
            cols.sort_unstable();
            cols
        };
        let rows: Vec<Vec<u32>> = if use_par(n) {
            (0..m)
                .into_par_iter()
                .map_init(|| vec![u32::MAX; m], |mark, j| sym_row(mark, j))
                .collect()
        } else {
            let mut mark = vec![u32::MAX; m];
            (0..m).map(|j| sym_row(&mut mark, j)).collect()
        };
        let mut c = Csr::from_sorted_rows(m, m, &rows);
        drop(rows);
        let mut plan = plan;
        plan.c_nnz = c.nnz();
        plan.numeric(a, p, &mut c);
        (plan, c)
    }

    /// Numeric phase: recomputes the values of `c` for new values of `a`
    /// and/or `p` (patterns must be the ones given to [`Ptap::new`]).
    pub fn numeric(&self, a: &Csr, p: &Csr, c: &mut Csr) {
        assert!(
            a.nrows == self.n && a.ncols == self.n && a.nnz() == self.a_nnz,
            "Ptap::numeric: pattern of A changed"
        );
        assert!(
            p.nrows == self.n && p.ncols == self.m && p.nnz() == self.p_nnz,
            "Ptap::numeric: pattern of P changed"
        );
        assert!(
            c.nrows == self.m && c.ncols == self.m && c.nnz() == self.c_nnz,
            "Ptap::numeric: C does not have the planned pattern"
        );
        let m = self.m;
        let c_ptr = &c.row_ptr;
        let c_col = &c.col_idx;
        let fill_block = |acc: &mut Vec<f64>, r0: usize, r1: usize, out: &mut [f64]| {
            let base = c_ptr[r0];
            for j in r0..r1 {
                for q in self.pt_ptr[j]..self.pt_ptr[j + 1] {
                    let i = self.pt_row[q] as usize;
                    let pij = p.vals[self.pt_src[q]];
                    let (ac, av) = (a.row_cols(i), a.row_vals(i));
                    for (&k, &aik) in ac.iter().zip(av) {
                        let s = pij * aik;
                        let k = k as usize;
                        let (pc, pv) = (p.row_cols(k), p.row_vals(k));
                        for (&l, &pkl) in pc.iter().zip(pv) {
                            acc[l as usize] += s * pkl;
                        }
                    }
                }
                for pos in c_ptr[j]..c_ptr[j + 1] {
                    let l = c_col[pos] as usize;
                    out[pos - base] = acc[l];
                    acc[l] = 0.0;
                }
            }
        };
        if use_par(self.n) {
            let chunk = m.div_ceil(8 * rayon::current_num_threads().max(1)).max(64);
            let blocks = split_rows_mut(c_ptr, &mut c.vals, chunk);
            blocks
                .into_par_iter()
                .for_each_init(|| vec![0.0; m], |acc, (r0, r1, out)| fill_block(acc, r0, r1, out));
        } else {
            let mut acc = vec![0.0; m];
            fill_block(&mut acc, 0, m, &mut c.vals);
        }
    }
}
