//! Compressed sparse row matrices and the Galerkin triple product `P^T A P`.

use super::{par_chunk, use_par};
use rayon::prelude::*;

/// Sparse matrix in CSR format.  Invariant: column indices are sorted and
/// unique within each row, `row_ptr.len() == nrows + 1`, every column
/// `< ncols`.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Csr {
    /// Number of rows.
    pub nrows: usize,
    /// Number of columns.
    pub ncols: usize,
    /// Start of each row in `col_idx` and `vals` (`nrows + 1` entries).
    pub row_ptr: Vec<usize>,
    /// Column indices, sorted within each row.
    pub col_idx: Vec<u32>,
    /// Values.
    pub vals: Vec<f64>,
}

/// Dot product of one sparse row with a dense vector.  Two accumulators for
/// pipelining; serial and parallel matvecs both call this, so they agree bit
/// for bit.
#[inline(always)]
fn sparse_dot(cols: &[u32], vals: &[f64], x: &[f64]) -> f64 {
    // Four independent sums: the loop is bound by the latency of the floating-point adds,
    // not by memory (measured: one sum made the P2 matvec 2x slower).
    let (mut s0, mut s1, mut s2, mut s3) = (0.0, 0.0, 0.0, 0.0);
    let mut cc = cols.chunks_exact(4);
    let mut vv = vals.chunks_exact(4);
    for (c, v) in (&mut cc).zip(&mut vv) {
        s0 += v[0] * x[c[0] as usize];
        s1 += v[1] * x[c[1] as usize];
        s2 += v[2] * x[c[2] as usize];
        s3 += v[3] * x[c[3] as usize];
    }
    for (c, v) in cc.remainder().iter().zip(vv.remainder()) {
        s0 += v * x[*c as usize];
    }
    (s0 + s1) + (s2 + s3)
}

impl Csr {
    /// Builds a matrix from `(row, col, value)` triplets, summing duplicates.
    pub fn from_triplets(nrows: usize, ncols: usize, t: &[(usize, usize, f64)]) -> Csr {
        assert!(
            ncols <= u32::MAX as usize,
            "Csr: too many columns for u32 indices"
        );
        // Counting sort by row, then sort each row by column and merge.
        let mut cnt = vec![0usize; nrows + 1];
        for &(i, j, _) in t {
            assert!(
                i < nrows && j < ncols,
                "Csr::from_triplets: ({i},{j}) out of range"
            );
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
        assert_eq!(
            rows.len(),
            nrows,
            "Csr::from_sorted_rows: wrong number of rows"
        );
        let nnz: usize = rows.iter().map(|r| r.len()).sum();
        let mut row_ptr = Vec::with_capacity(nrows + 1);
        let mut col_idx = Vec::with_capacity(nnz);
        row_ptr.push(0);
        for r in rows {
            debug_assert!(r.windows(2).all(|w| w[0] < w[1]), "row not sorted/unique");
            debug_assert!(
                r.iter().all(|&c| (c as usize) < ncols),
                "column out of range"
            );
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
    /// Empties the matrix to be refilled row by row as an `n x n` one (`row_ptr = [0]`),
    /// keeping its buffers.
    pub fn reset_square(&mut self, n: usize) {
        self.nrows = n;
        self.ncols = n;
        self.row_ptr.clear();
        self.col_idx.clear();
        self.vals.clear();
        self.row_ptr.push(0);
    }

    /// Number of stored entries.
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

    /// The transpose.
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

/// Calls `f(r0, r1, piece)` for blocks of at most `chunk` consecutive rows `r0..r1`, `piece`
/// being their part of `vals` (laid out by `row_ptr`), in parallel: the rows are halved
/// recursively by `rayon::join`, so nothing is allocated. Each row is handled by exactly one
/// call, so the result does not depend on the blocking.
pub(crate) fn par_row_blocks<T, F>(row_ptr: &[usize], vals: &mut [T], chunk: usize, f: &F)
where
    T: Send,
    F: Fn(usize, usize, &mut [T]) + Sync,
{
    fn split<T: Send, F: Fn(usize, usize, &mut [T]) + Sync>(
        row_ptr: &[usize],
        vals: &mut [T],
        r0: usize,
        r1: usize,
        chunk: usize,
        f: &F,
    ) {
        if r1 - r0 <= chunk {
            f(r0, r1, vals);
            return;
        }
        let mid = r0 + (r1 - r0) / 2;
        let (lo, hi) = vals.split_at_mut(row_ptr[mid] - row_ptr[r0]);
        rayon::join(
            || split(row_ptr, lo, r0, mid, chunk, f),
            || split(row_ptr, hi, mid, r1, chunk, f),
        );
    }
    let nrows = row_ptr.len() - 1;
    assert_eq!(
        vals.len(),
        row_ptr[nrows] - row_ptr[0],
        "par_row_blocks: sizes"
    );
    split(row_ptr, vals, 0, nrows, chunk.max(1), f);
}

thread_local! {
    /// [`Ptap::numeric`]'s dense row accumulator, one per thread, all zeros between rows;
    /// kept, so that the numeric phase allocates nothing once a thread has seen the size.
    static PTAP_ACC: std::cell::RefCell<Vec<f64>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Grow [`PTAP_ACC`] to `m` entries on the calling thread and on every thread of the current
/// rayon pool now (at set-up): [`Ptap::numeric`]'s blocks run on whichever thread takes them,
/// and a thread's first block would otherwise allocate its accumulator then, in some later
/// time step (crates/depsim-cli/tests/no_alloc.rs saw it).
fn presize_accumulators(m: usize) {
    let grow = || {
        PTAP_ACC.with(|acc| {
            let mut acc = acc.borrow_mut();
            if acc.len() < m {
                acc.resize(m, 0.0);
            }
        })
    };
    grow();
    if rayon::current_num_threads() > 1 {
        rayon::broadcast(|_| grow());
    }
}

/// Symbolic plan of the Galerkin product `C = P^T A P` for fixed sparsity
/// patterns of `A` (n x n) and `P` (n x m).
///
/// The product is formed row by row of `C` in one pass (Gustavson style):
/// `C[j, :] = sum_{i: P_ij != 0} P_ij sum_k A_ik P[k, :]`, accumulated in a
/// dense per-thread work vector of length `m`.  The plan keeps the pattern of
/// `P^T` (with a map back into `P.vals`, so changed values of `P` are honoured
/// too) and the pattern of `C`; the numeric phase then parallelises over rows
/// of `C` and allocates nothing once each thread has its accumulator (kept).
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
        // Symbolic and numeric phases in one traversal: the column set of each
        // row of C is collected with a marker array while the values are
        // accumulated in a dense work vector.
        let row = |(mark, acc): &mut (Vec<u32>, Vec<f64>), j: usize| -> (Vec<u32>, Vec<f64>) {
            let mut cols = Vec::new();
            for q in plan.pt_ptr[j]..plan.pt_ptr[j + 1] {
                let i = plan.pt_row[q] as usize;
                let pij = p.vals[plan.pt_src[q]];
                for (&k, &aik) in a.row_cols(i).iter().zip(a.row_vals(i)) {
                    let s = pij * aik;
                    let k = k as usize;
                    for (&l, &pkl) in p.row_cols(k).iter().zip(p.row_vals(k)) {
                        let lu = l as usize;
                        if mark[lu] != j as u32 {
                            mark[lu] = j as u32;
                            cols.push(l);
                        }
                        acc[lu] += s * pkl;
                    }
                }
            }
            cols.sort_unstable();
            let vals = cols
                .iter()
                .map(|&l| std::mem::replace(&mut acc[l as usize], 0.0))
                .collect();
            (cols, vals)
        };
        let init = || (vec![u32::MAX; m], vec![0.0; m]);
        let rows: Vec<(Vec<u32>, Vec<f64>)> = if use_par(n) {
            // Few, large tasks: `map_init` creates the work vectors once per task.
            let min_len = m.div_ceil(8 * rayon::current_num_threads().max(1)).max(64);
            (0..m)
                .into_par_iter()
                .with_min_len(min_len)
                .map_init(init, row)
                .collect()
        } else {
            let mut w = init();
            (0..m).map(|j| row(&mut w, j)).collect()
        };
        let nnz = rows.iter().map(|r| r.0.len()).sum();
        let mut c = Csr {
            nrows: m,
            ncols: m,
            row_ptr: Vec::with_capacity(m + 1),
            col_idx: Vec::with_capacity(nnz),
            vals: Vec::with_capacity(nnz),
        };
        c.row_ptr.push(0);
        for (cols, vals) in rows {
            c.col_idx.extend_from_slice(&cols);
            c.vals.extend_from_slice(&vals);
            c.row_ptr.push(c.col_idx.len());
        }
        let mut plan = plan;
        plan.c_nnz = nnz;
        presize_accumulators(m);
        (plan, c)
    }

    /// The restriction `P^T` with the current values of `p`, built from the
    /// stored transpose pattern (saves a second transpose of `P`).
    pub(crate) fn restriction(&self, p: &Csr) -> Csr {
        assert!(p.nrows == self.n && p.ncols == self.m && p.nnz() == self.p_nnz);
        Csr {
            nrows: self.m,
            ncols: self.n,
            row_ptr: self.pt_ptr.clone(),
            col_idx: self.pt_row.clone(),
            vals: self.pt_src.iter().map(|&k| p.vals[k]).collect(),
        }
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
        let fill_block = |acc: &mut [f64], r0: usize, r1: usize, out: &mut [f64]| {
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
        // The thread's accumulator (a block does not call into rayon, so a thread never
        // holds two).
        let with_acc = |r0: usize, r1: usize, out: &mut [f64]| {
            PTAP_ACC.with(|acc| {
                let mut acc = acc.borrow_mut();
                if acc.len() < m {
                    acc.resize(m, 0.0);
                }
                fill_block(&mut acc[..m], r0, r1, out);
            })
        };
        if use_par(self.n) {
            let chunk = m.div_ceil(8 * rayon::current_num_threads().max(1)).max(64);
            par_row_blocks(c_ptr, &mut c.vals, chunk, &with_acc);
        } else {
            with_acc(0, m, &mut c.vals);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small deterministic generator for test data (xorshift).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        fn unif(&mut self) -> f64 {
            (self.next() >> 11) as f64 / (1u64 << 53) as f64
        }
        fn below(&mut self, n: usize) -> usize {
            (self.next() % n as u64) as usize
        }
    }

    fn random_triplets(rng: &mut Rng, n: usize, m: usize, k: usize) -> Vec<(usize, usize, f64)> {
        (0..k)
            .map(|_| (rng.below(n), rng.below(m), rng.unif() * 2.0 - 1.0))
            .collect()
    }

    fn dense(a: &Csr) -> Vec<Vec<f64>> {
        let mut d = vec![vec![0.0; a.ncols]; a.nrows];
        for (i, row) in d.iter_mut().enumerate() {
            for k in a.row_ptr[i]..a.row_ptr[i + 1] {
                row[a.col_idx[k] as usize] += a.vals[k];
            }
        }
        d
    }

    fn check_invariants(a: &Csr) {
        assert_eq!(a.row_ptr.len(), a.nrows + 1);
        assert_eq!(a.row_ptr[a.nrows], a.nnz());
        assert_eq!(a.vals.len(), a.nnz());
        for i in 0..a.nrows {
            let c = a.row_cols(i);
            assert!(c.windows(2).all(|w| w[0] < w[1]));
            assert!(c.iter().all(|&j| (j as usize) < a.ncols));
        }
    }

    #[test]
    fn from_triplets_sums_duplicates() {
        let t = vec![
            (0, 1, 1.0),
            (2, 0, 5.0),
            (0, 1, 2.5),
            (1, 1, -1.0),
            (0, 0, 4.0),
            (2, 0, -5.0),
            (0, 1, 0.5),
        ];
        let a = Csr::from_triplets(3, 2, &t);
        check_invariants(&a);
        assert_eq!(a.row_ptr, vec![0, 2, 3, 4]);
        assert_eq!(a.col_idx, vec![0, 1, 1, 0]);
        assert_eq!(a.vals, vec![4.0, 4.0, -1.0, 0.0]);
        assert_eq!(a.find(0, 1), Some(1));
        assert_eq!(a.find(1, 0), None);
        assert_eq!(a.find(2, 0), Some(3));
        assert_eq!(a.find(5, 0), None);
        assert_eq!(a.diagonal(), vec![4.0, -1.0]);

        // Against a dense accumulation of random triplets.
        let mut rng = Rng(0x1234_5678);
        let t = random_triplets(&mut rng, 17, 11, 400);
        let a = Csr::from_triplets(17, 11, &t);
        check_invariants(&a);
        let mut d = vec![vec![0.0; 11]; 17];
        for &(i, j, v) in &t {
            d[i][j] += v;
        }
        let da = dense(&a);
        for i in 0..17 {
            for j in 0..11 {
                assert!((da[i][j] - d[i][j]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn from_sorted_rows_pattern() {
        let a = Csr::from_sorted_rows(3, 4, &[vec![0, 3], vec![], vec![1, 2, 3]]);
        check_invariants(&a);
        assert_eq!(a.row_ptr, vec![0, 2, 2, 5]);
        assert_eq!(a.vals, vec![0.0; 5]);
        assert_eq!(a.find(2, 2), Some(3));
    }

    #[test]
    fn transpose_twice_is_identity() {
        let mut rng = Rng(99);
        let t = random_triplets(&mut rng, 40, 25, 300);
        let a = Csr::from_triplets(40, 25, &t);
        let at = a.transpose();
        check_invariants(&at);
        assert_eq!((at.nrows, at.ncols), (25, 40));
        let (da, dat) = (dense(&a), dense(&at));
        for i in 0..40 {
            for j in 0..25 {
                assert_eq!(da[i][j], dat[j][i]);
            }
        }
        assert_eq!(at.transpose(), a);
    }

    #[test]
    fn matvec_parallel_equals_serial_bitwise() {
        // Large enough to take the parallel path.
        let n = 3 * crate::linalg::PAR_MIN_ROWS + 17;
        let mut rng = Rng(7);
        let mut t = Vec::new();
        for i in 0..n {
            for _ in 0..1 + rng.below(12) {
                t.push((i, rng.below(n), rng.unif() - 0.5));
            }
        }
        let a = Csr::from_triplets(n, n, &t);
        let x: Vec<f64> = (0..n).map(|_| rng.unif() - 0.5).collect();
        let mut y1 = vec![0.0; n];
        let mut y2 = vec![1.0; n];
        a.matvec_serial(&x, &mut y1);
        a.matvec(&x, &mut y2);
        assert!(y1.iter().zip(&y2).all(|(u, v)| u.to_bits() == v.to_bits()));
        // And against a naive triplet sum (different order: tolerance).
        let mut y3 = vec![0.0; n];
        for &(i, j, v) in &t {
            y3[i] += v * x[j];
        }
        assert!(y1.iter().zip(&y3).all(|(u, v)| (u - v).abs() < 1e-12));
    }

    fn dense_ptap(a: &[Vec<f64>], p: &[Vec<f64>]) -> Vec<Vec<f64>> {
        let n = a.len();
        let m = p[0].len();
        let mut c = vec![vec![0.0; m]; m];
        for (i1, row) in c.iter_mut().enumerate() {
            for (i2, cij) in row.iter_mut().enumerate() {
                let mut s = 0.0;
                for k in 0..n {
                    for l in 0..n {
                        s += p[k][i1] * a[k][l] * p[l][i2];
                    }
                }
                *cij = s;
            }
        }
        c
    }

    fn assert_close(c: &Csr, d: &[Vec<f64>]) {
        check_invariants(c);
        let dc = dense(c);
        for (rc, rd) in dc.iter().zip(d) {
            for (u, v) in rc.iter().zip(rd) {
                assert!((u - v).abs() <= 1e-12 * (1.0 + v.abs()), "{u} vs {v}");
            }
        }
        // Every structurally possible nonzero of the exact product is present.
        for (i, rd) in d.iter().enumerate() {
            for (j, v) in rd.iter().enumerate() {
                if *v != 0.0 {
                    assert!(c.find(i, j).is_some());
                }
            }
        }
    }

    fn random_a_p(rng: &mut Rng, n: usize, m: usize) -> (Csr, Csr) {
        let a = Csr::from_triplets(n, n, &random_triplets(rng, n, n, 4 * n));
        let mut tp = random_triplets(rng, n, m, 2 * n);
        tp.push((n - 1, m - 1, 1.0));
        let p = Csr::from_triplets(n, m, &tp);
        (a, p)
    }

    #[test]
    fn ptap_matches_dense() {
        let mut rng = Rng(2024);
        for &(n, m) in &[(1, 1), (5, 2), (20, 7), (33, 12)] {
            let (a, p) = random_a_p(&mut rng, n, m);
            let (_, c) = Ptap::new(&a, &p);
            assert_eq!((c.nrows, c.ncols), (m, m));
            assert_close(&c, &dense_ptap(&dense(&a), &dense(&p)));
        }
    }

    #[test]
    fn ptap_numeric_after_value_change() {
        let mut rng = Rng(31337);
        let (mut a, mut p) = random_a_p(&mut rng, 30, 9);
        let (plan, mut c) = Ptap::new(&a, &p);
        for v in a.vals.iter_mut() {
            *v = rng.unif() * 3.0 - 1.0;
        }
        for v in p.vals.iter_mut() {
            *v *= 0.5 + rng.unif();
        }
        plan.numeric(&a, &p, &mut c);
        let (_, fresh) = Ptap::new(&a, &p);
        assert_eq!(c.row_ptr, fresh.row_ptr);
        assert_eq!(c.col_idx, fresh.col_idx);
        assert_eq!(c.vals, fresh.vals);
        assert_close(&c, &dense_ptap(&dense(&a), &dense(&p)));
    }

    #[test]
    fn ptap_parallel_path_matches_serial_reference() {
        // n above the parallel threshold: compare against a serial two-step
        // product computed here with triplets.
        let n = crate::linalg::PAR_MIN_ROWS + 500;
        let m = n / 8;
        let mut rng = Rng(5);
        let mut ta = Vec::new();
        for i in 0..n {
            ta.push((i, i, 4.0));
            for _ in 0..3 {
                let j = (i + 1 + rng.below(50)) % n;
                let v = rng.unif() - 0.5;
                ta.push((i, j, v));
                ta.push((j, i, v));
            }
        }
        let a = Csr::from_triplets(n, n, &ta);
        let tp: Vec<_> = (0..n)
            .flat_map(|i| {
                [
                    (i, (i / 8).min(m - 1), 1.0),
                    (i, ((i + 4) / 8).min(m - 1), 0.5),
                ]
            })
            .collect();
        let p = Csr::from_triplets(n, m, &tp);
        let (_, c) = Ptap::new(&a, &p);
        // Reference: C = sum over A entries (k,l) of P[k,:]^T a_kl P[l,:].
        let mut tc = Vec::new();
        for k in 0..n {
            for (&l, &akl) in a.row_cols(k).iter().zip(a.row_vals(k)) {
                for (&i, &pki) in p.row_cols(k).iter().zip(p.row_vals(k)) {
                    for (&j, &plj) in p.row_cols(l as usize).iter().zip(p.row_vals(l as usize)) {
                        tc.push((i as usize, j as usize, pki * akl * plj));
                    }
                }
            }
        }
        let r = Csr::from_triplets(m, m, &tc);
        assert_eq!(c.row_ptr, r.row_ptr);
        assert_eq!(c.col_idx, r.col_idx);
        for (u, v) in c.vals.iter().zip(&r.vals) {
            assert!((u - v).abs() <= 1e-12 * (1.0 + v.abs()));
        }
    }
}
