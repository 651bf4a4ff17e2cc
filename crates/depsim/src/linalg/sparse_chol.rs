//! Sparse Cholesky factorisation `P A P^T = L L^T` of a small symmetric positive definite
//! matrix whose pattern changes now and then, in buffers that are reused: analysing a new
//! pattern allocates nothing once the buffers have held the largest one.
//!
//! Why not faer's sparse Cholesky (used for the multigrid's coarsest levels, whose pattern
//! never changes): its symbolic analysis returns a newly allocated structure, and the time
//! loop re-analyses the particle blocks of the Stokes preconditioner (`stokes::local`) as the
//! particles move, which must not allocate. The fill-reducing ordering is still faer's
//! approximate minimum degree (`amd::order`, which works in a caller-provided stack); the
//! elimination tree, the row patterns and the numeric factorisation are the up-looking
//! algorithms of Davis, Direct Methods for Sparse Linear Systems (SIAM 2006), ch. 4
//! (`cs_etree`, `cs_ereach`, `cs_chol`), which suit the few-thousand-unknown blocks here.

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::sparse::linalg::amd;
use faer::sparse::SymbolicSparseColMatRef;

const NONE: usize = usize::MAX;

/// See the module documentation. `analyse` a pattern, then `factorize` values on it (as many
/// times as they change) and `solve`.
#[derive(Default)]
pub struct SparseCholesky {
    n: usize,
    /// `perm[new] = old`, `pinv[old] = new`.
    perm: Vec<usize>,
    pinv: Vec<usize>,
    /// Upper triangle of `P A P^T` by columns (`ci` rows <= column), with, per entry, the index
    /// of its value in the caller's value array.
    cp: Vec<usize>,
    ci: Vec<usize>,
    cmap: Vec<usize>,
    parent: Vec<usize>,
    /// `L` by columns, the diagonal first in each.
    lp: Vec<usize>,
    li: Vec<usize>,
    lx: Vec<f64>,
    /// Work: next free slot per column, marks, the row pattern stack, a dense row, and the
    /// ordering's scratch (with the size it was made for).
    next: Vec<usize>,
    mark: Vec<usize>,
    stack: Vec<usize>,
    x: Vec<f64>,
    rows: Vec<usize>,
    amd_stack: Option<MemBuffer>,
    amd_for: (usize, usize),
}

/// Why a factorisation failed.
#[derive(Debug, Clone, PartialEq)]
pub enum CholError {
    /// faer's ordering refused the pattern.
    Ordering(String),
    /// A pivot was not positive (the matrix is not positive definite), at this column.
    NotPositive {
        /// The column of the pivot.
        column: usize,
        /// The pivot's value.
        pivot: f64,
    },
}

impl std::fmt::Display for CholError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CholError::Ordering(e) => write!(f, "ordering failed: {e}"),
            CholError::NotPositive { column, pivot } => write!(
                f,
                "pivot {pivot:e} at column {column}: the matrix is not positive definite"
            ),
        }
    }
}

/// Clears `v` and fills it with `n` copies of `x`; when its capacity does not suffice it
/// grows to 1.5 n, so that the slightly larger patterns of later analyses (a particle block
/// at another position) fit without allocating again.
pub(crate) fn refill<T: Clone>(v: &mut Vec<T>, n: usize, x: T) {
    v.clear();
    if v.capacity() < n {
        v.reserve(n + n / 2);
    }
    v.resize(n, x);
}

impl SparseCholesky {
    /// Analyses the symmetric pattern `row_ptr`/`col_idx` (CSR of the whole matrix, each row
    /// sorted, the diagonal present): ordering, elimination tree, the pattern of L.
    pub fn analyse(&mut self, row_ptr: &[usize], col_idx: &[u32]) -> Result<(), CholError> {
        let n = row_ptr.len() - 1;
        let nnz = row_ptr[n];
        self.n = n;
        // Ordering (the CSR arrays of a symmetric pattern are also its CSC arrays).
        refill(&mut self.rows, nnz, 0);
        for (r, &c) in self.rows.iter_mut().zip(col_idx) {
            *r = c as usize;
        }
        refill(&mut self.perm, n, 0);
        refill(&mut self.pinv, n, 0);
        if n > 0 {
            if self.amd_stack.is_none() || self.amd_for.0 < n || self.amd_for.1 < nnz {
                let (cn, cz) = (n + n / 2, nnz + nnz / 2);
                self.amd_stack = Some(MemBuffer::new(amd::order_scratch::<usize>(cn, cz)));
                self.amd_for = (cn, cz);
            }
            let sym = SymbolicSparseColMatRef::new_checked(n, n, row_ptr, None, &self.rows);
            let stack = self.amd_stack.as_mut().expect("made above");
            amd::order(
                &mut self.perm,
                &mut self.pinv,
                sym,
                amd::Control::default(),
                MemStack::new(stack),
            )
            .map_err(|e| CholError::Ordering(format!("{e:?}")))?;
        }
        // Upper triangle of the permuted matrix by columns: count, then place.
        refill(&mut self.cp, n + 1, 0);
        for i in 0..n {
            for q in row_ptr[i]..row_ptr[i + 1] {
                let (pi, pj) = (self.pinv[i], self.pinv[col_idx[q] as usize]);
                if pi <= pj {
                    self.cp[pj + 1] += 1;
                }
            }
        }
        for k in 0..n {
            self.cp[k + 1] += self.cp[k];
        }
        let m = self.cp[n];
        refill(&mut self.ci, m, 0);
        refill(&mut self.cmap, m, 0);
        refill(&mut self.next, n, 0);
        self.next.copy_from_slice(&self.cp[..n]);
        for i in 0..n {
            for q in row_ptr[i]..row_ptr[i + 1] {
                let (pi, pj) = (self.pinv[i], self.pinv[col_idx[q] as usize]);
                if pi <= pj {
                    let e = self.next[pj];
                    self.next[pj] += 1;
                    self.ci[e] = pi;
                    self.cmap[e] = q;
                }
            }
        }
        // Elimination tree (cs_etree on the upper triangle, with path compression).
        refill(&mut self.parent, n, NONE);
        refill(&mut self.mark, n, NONE); // the ancestor array here
        for k in 0..n {
            for e in self.cp[k]..self.cp[k + 1] {
                let mut i = self.ci[e];
                while i != NONE && i < k {
                    let up = self.mark[i];
                    self.mark[i] = k;
                    if up == NONE {
                        self.parent[i] = k;
                    }
                    i = up;
                }
            }
        }
        // Column counts of L from the row patterns (row k of L: the reach of column k of the
        // upper triangle in the tree).
        refill(&mut self.lp, n + 1, 0);
        refill(&mut self.mark, n, NONE);
        refill(&mut self.stack, n, 0);
        for k in 0..n {
            let top = self.ereach(k);
            for t in top..n {
                self.lp[self.stack[t] + 1] += 1;
            }
            self.lp[k + 1] += 1; // the diagonal
        }
        for k in 0..n {
            self.lp[k + 1] += self.lp[k];
        }
        let nl = self.lp[n];
        refill(&mut self.li, nl, 0);
        refill(&mut self.lx, nl, 0.0);
        refill(&mut self.x, n, 0.0);
        Ok(())
    }

    /// The pattern of row `k` of L in `stack[top..n]` (topological order); returns `top`.
    fn ereach(&mut self, k: usize) -> usize {
        let n = self.n;
        let mut top = n;
        self.mark[k] = k;
        for e in self.cp[k]..self.cp[k + 1] {
            let mut i = self.ci[e];
            if i > k {
                continue;
            }
            let mut len = 0;
            while self.mark[i] != k {
                self.stack[len] = i;
                len += 1;
                self.mark[i] = k;
                i = self.parent[i];
            }
            while len > 0 {
                len -= 1;
                top -= 1;
                self.stack[top] = self.stack[len];
            }
        }
        top
    }

    /// Numeric factorisation of the values `vals` (indexed as the analysed pattern's `col_idx`).
    pub fn factorize(&mut self, vals: &[f64]) -> Result<(), CholError> {
        let n = self.n;
        self.mark.fill(NONE);
        for k in 0..n {
            self.next[k] = self.lp[k];
        }
        for k in 0..n {
            let top = self.ereach(k);
            for e in self.cp[k]..self.cp[k + 1] {
                self.x[self.ci[e]] += vals[self.cmap[e]];
            }
            let mut d = self.x[k];
            self.x[k] = 0.0;
            for t in top..n {
                let i = self.stack[t];
                let lki = self.x[i] / self.lx[self.lp[i]];
                self.x[i] = 0.0;
                for p in self.lp[i] + 1..self.next[i] {
                    self.x[self.li[p]] -= self.lx[p] * lki;
                }
                d -= lki * lki;
                let p = self.next[i];
                self.next[i] += 1;
                self.li[p] = k;
                self.lx[p] = lki;
            }
            if d.is_nan() || d <= 0.0 {
                return Err(CholError::NotPositive {
                    column: k,
                    pivot: d,
                });
            }
            let p = self.next[k];
            self.next[k] += 1;
            self.li[p] = k;
            self.lx[p] = d.sqrt();
        }
        Ok(())
    }

    /// `x = A^{-1} b` (`work`: n values).
    pub fn solve(&self, b: &[f64], x: &mut [f64], work: &mut [f64]) {
        let n = self.n;
        for (new, &old) in self.perm.iter().enumerate() {
            work[new] = b[old];
        }
        for j in 0..n {
            let (s, e) = (self.lp[j], self.lp[j + 1]);
            let yj = work[j] / self.lx[s];
            work[j] = yj;
            for p in s + 1..e {
                work[self.li[p]] -= self.lx[p] * yj;
            }
        }
        for j in (0..n).rev() {
            let (s, e) = (self.lp[j], self.lp[j + 1]);
            let mut yj = work[j];
            for p in s + 1..e {
                yj -= self.lx[p] * work[self.li[p]];
            }
            work[j] = yj / self.lx[s];
        }
        for (new, &old) in self.perm.iter().enumerate() {
            x[old] = work[new];
        }
    }

    /// Entries of L (after `analyse`).
    pub fn nnz_l(&self) -> usize {
        self.lp.last().copied().unwrap_or(0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::csr::Csr;

    /// The 3D 7-point Laplacian plus a shift on an `m^3` grid (SPD), as CSR.
    fn laplacian(m: usize, shift: f64) -> Csr {
        let idx = |i: usize, j: usize, k: usize| i + m * (j + m * k);
        let mut t = Vec::new();
        for k in 0..m {
            for j in 0..m {
                for i in 0..m {
                    let r = idx(i, j, k);
                    t.push((r, r, 6.0 + shift));
                    let mut nb = |a: usize, b: usize, c: usize| t.push((r, idx(a, b, c), -1.0));
                    if i > 0 {
                        nb(i - 1, j, k);
                    }
                    if i + 1 < m {
                        nb(i + 1, j, k);
                    }
                    if j > 0 {
                        nb(i, j - 1, k);
                    }
                    if j + 1 < m {
                        nb(i, j + 1, k);
                    }
                    if k > 0 {
                        nb(i, j, k - 1);
                    }
                    if k + 1 < m {
                        nb(i, j, k + 1);
                    }
                }
            }
        }
        Csr::from_triplets(m * m * m, m * m * m, &t)
    }

    /// Solves against a known solution on two patterns one after the other (the second
    /// analysed in the buffers of the first) and refactorises new values on a pattern.
    #[test]
    fn solves_match_a_known_solution_across_patterns_and_values() {
        let mut chol = SparseCholesky::default();
        for (m, shift) in [(9, 0.5), (6, 0.0), (9, 2.0)] {
            let a = laplacian(m, shift);
            let n = a.nrows;
            chol.analyse(&a.row_ptr, &a.col_idx).unwrap();
            chol.factorize(&a.vals).unwrap();
            let want: Vec<f64> = (0..n)
                .map(|i| ((i * 7919) % 101) as f64 / 50.0 - 1.0)
                .collect();
            let mut b = vec![0.0; n];
            a.matvec_serial(&want, &mut b);
            let (mut x, mut w) = (vec![0.0; n], vec![0.0; n]);
            chol.solve(&b, &mut x, &mut w);
            let err = x
                .iter()
                .zip(&want)
                .fold(0.0f64, |e, (p, q)| e.max((p - q).abs()));
            // A dense factor would hold n(n+1)/2 entries; the ordering keeps far fewer.
            println!(
                "m = {m}: n = {n}, nnz(L) = {}, max error {err:.2e}",
                chol.nnz_l()
            );
            assert!(err < 1e-12, "{err:e}");
            assert!(chol.nnz_l() < n * (n + 1) / 8, "{}", chol.nnz_l());
        }
    }

    #[test]
    fn an_indefinite_matrix_is_refused_with_its_column() {
        let a = laplacian(4, -7.0); // 6 - 7 < 0 on the diagonal: indefinite
        let mut chol = SparseCholesky::default();
        chol.analyse(&a.row_ptr, &a.col_idx).unwrap();
        assert!(matches!(
            chol.factorize(&a.vals),
            Err(CholError::NotPositive { .. })
        ));
    }
}
