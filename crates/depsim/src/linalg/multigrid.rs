//! Geometric multigrid preconditioner (symmetric V-cycle) for SPD systems.
//!
//! Design choices:
//! * **Galerkin coarse operators** `A_{l+1} = P_l^T A_l P_l`: the coarse
//!   operators are built algebraically from the fine matrix rather than
//!   rediscretised, so they see the dielectric coefficient exactly as the
//!   fine matrix does (including jumps across material interfaces that do not
//!   align with coarse cells) and the two-grid correction is an A-orthogonal
//!   projection.  That is what keeps the iteration count robust to
//!   permittivity contrasts.
//! * **Chebyshev-Jacobi smoothing**: a fixed polynomial in `D^{-1} A` that
//!   damps the eigenvalues in `[lambda_max / eig_ratio, 1.1 lambda_max]`.  It
//!   needs only matvecs and vector updates (fully parallel, unlike
//!   Gauss-Seidel), has no damping parameter to tune beyond the spectral
//!   estimate, and is a *symmetric* operator, so equal pre- and
//!   post-smoothing give a symmetric positive definite V-cycle that is a
//!   valid CG preconditioner.
//! * **Sparse Cholesky (faer) on the coarsest level**: an exact coarse solve
//!   (keeps the V-cycle symmetric and removes the coarse error completely);
//!   the symbolic analysis (AMD ordering, elimination tree) is done once and
//!   only the numeric factorisation is redone when the matrix values change.

use super::cg::{pcg_from, CgInfo, CgParams, CgWorkspace, LinOp, Preconditioner, SolveError};
use super::csr::{Csr, Ptap};
use super::{dot, map_mut, norm2, par_chunk, pseudo_random, use_par, zip2_mut, PAR_MIN_ROWS};
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, LltRef, SymbolicCholesky, SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use rayon::prelude::*;
use std::fmt;
use std::time::Instant;

/// Parameters of the multigrid V-cycle.
#[derive(Clone, Debug)]
pub struct MultigridParams {
    /// Degree of the Chebyshev polynomial (= matvecs per smoothing pass).
    pub smoother_degree: usize,
    /// Smoothing passes before / after the coarse correction.  Must be equal
    /// (and >= 1) so that the V-cycle is symmetric.
    pub pre_smooth: usize,
    /// Smoothing passes after the coarse correction (must equal `pre_smooth`).
    pub post_smooth: usize,
    /// A level with at most this many dofs is solved directly.
    pub coarse_max_dofs: usize,
    /// Smoothing interval is `[lambda_max / eig_ratio, 1.1 lambda_max]`.
    pub eig_ratio: f64,
    /// Lanczos steps for the estimate of `lambda_max(D^{-1} A)`.
    pub eig_iters: usize,
    /// The matrix is singular with the constants as its kernel (a Neumann Laplacian): the
    /// coarsest level is factorised with its first dof pinned (its row and column decoupled,
    /// its value 0), which solves every consistent coarse system up to a constant. The
    /// caller hands in right-hand sides orthogonal to the constants and removes the constant
    /// from the result; the finer levels keep the whole (mirror-symmetric) operator.
    pub pin_coarse: bool,
}

impl Default for MultigridParams {
    fn default() -> Self {
        MultigridParams {
            smoother_degree: 3,
            pre_smooth: 1,
            post_smooth: 1,
            coarse_max_dofs: 3000,
            eig_ratio: 8.0,
            eig_iters: 10,
            pin_coarse: false,
        }
    }
}

/// Why the multigrid hierarchy could not be built or updated.
#[derive(Debug, Clone)]
pub enum MgError {
    /// The parameters are out of range (the message says which).
    InvalidParams(String),
    /// Matrix / prolongation dimensions do not fit together.
    Shape {
        /// The level (0 = finest).
        level: usize,
        /// What does not fit.
        msg: String,
    },
    /// A diagonal entry `<= 0` (matrix not SPD, or a Dirichlet row left empty).
    NonPositiveDiagonal {
        /// The level (0 = finest).
        level: usize,
        /// The row.
        row: usize,
        /// The diagonal entry.
        value: f64,
    },
    /// Coarse-level sparse Cholesky failed (matrix not SPD).
    Cholesky {
        /// The level (0 = finest).
        level: usize,
        /// The factorisation's message.
        msg: String,
    },
}

impl fmt::Display for MgError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MgError::InvalidParams(m) => write!(f, "multigrid: invalid parameters: {m}"),
            MgError::Shape { level, msg } => write!(f, "multigrid level {level}: {msg}"),
            MgError::NonPositiveDiagonal { level, row, value } => write!(
                f,
                "multigrid level {level}: diagonal entry of row {row} is {value} (matrix not SPD)"
            ),
            MgError::Cholesky { level, msg } => write!(
                f,
                "multigrid level {level}: coarse Cholesky factorisation failed: {msg}"
            ),
        }
    }
}

impl std::error::Error for MgError {}

/// The smoother's copy of a level matrix: f32 values and i16 column offsets from the
/// diagonal (6 bytes a nonzero instead of 12). Smoothing is bound by memory bandwidth, and a
/// preconditioner needs no more than single precision.
///
/// The copy also keeps the rounding remainder of each value, `lo = f32(a - hi)` with
/// `hi = f32(a)`, so that `hi + lo` reproduces `a` to about 4e-15 relative: the CG operator
/// of the fine level ([`Multigrid::pcg`]) reads offsets, `hi` and `lo` (10 bytes a nonzero)
/// instead of the f64 CSR (12), and the smoother's bytes are a part of what it reads, so the
/// two no longer compete for the cache (measured in docs/BENCHMARKS.md).
struct Compact {
    offs: Vec<i16>,
    vals: Vec<f32>,
    lo: Vec<f32>,
}

impl Compact {
    /// The offsets (values zero until [`Compact::set_values`]); None when a column lies too
    /// far from the diagonal for an i16 offset. Rows in parallel blocks.
    fn new(a: &Csr) -> Option<Compact> {
        let nnz = a.nnz();
        let mut offs = vec![0i16; nnz];
        let bad = std::sync::atomic::AtomicBool::new(false);
        let fill = |r0: usize, r1: usize, part: &mut [i16]| {
            let base = a.row_ptr[r0];
            for i in r0..r1 {
                for k in a.row_ptr[i]..a.row_ptr[i + 1] {
                    let c = a.col_idx[k] as usize;
                    let d = c as i64 - i as i64;
                    if c >= a.ncols || d < i16::MIN as i64 || d > i16::MAX as i64 {
                        bad.store(true, std::sync::atomic::Ordering::Relaxed);
                        return;
                    }
                    part[k - base] = d as i16;
                }
            }
        };
        super::csr::par_row_blocks(&a.row_ptr, &mut offs, par_chunk(a.nrows), &fill);
        if bad.into_inner() {
            return None;
        }
        Some(Compact {
            offs,
            vals: vec![0.0; nnz],
            lo: vec![0.0; nnz],
        })
    }

    /// Copy the values at positions `range` of `a` (in parallel when the range is long).
    fn set_values(&mut self, a: &Csr, range: std::ops::Range<usize>) {
        let (hi, lo) = (&mut self.vals[range.clone()], &mut self.lo[range.clone()]);
        let src = &a.vals[range];
        let split = |(h, (l, v)): (&mut f32, (&mut f32, &f64))| {
            *h = *v as f32;
            *l = (*v - *h as f64) as f32;
        };
        if use_par(src.len()) {
            hi.par_iter_mut()
                .zip(lo.par_iter_mut().zip(src.par_iter()))
                .for_each(split);
        } else {
            hi.iter_mut().zip(lo.iter_mut().zip(src)).for_each(split);
        }
    }
}

struct Level {
    a: Csr,
    compact: Option<Compact>,
    inv_diag: Vec<f64>,
    /// Chebyshev interval centre and half width.
    theta: f64,
    delta: f64,
    lambda_max: f64,
    /// Transfer to the next coarser level (absent on the coarsest).
    transfer: Option<Transfer>,
}

struct Transfer {
    p: Csr,
    /// Restriction `P^T`, stored explicitly so that it is a row-parallel matvec.
    pt: Csr,
    ptap: Ptap,
}

/// Per-level vectors, allocated once.  Level 0 uses the caller's `r` and `z`
/// as right-hand side and solution, so its `b` and `x` stay empty.
struct Work {
    b: Vec<f64>,
    x: Vec<f64>,
    r: Vec<f64>,
    d: Vec<f64>,
    dn: Vec<f64>,
}

struct Coarse {
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    symbolic: SymbolicCholesky<usize>,
    l_vals: Vec<f64>,
    stack: MemBuffer,
    /// `MultigridParams::pin_coarse`: the values with dof 0 decoupled (`None` otherwise).
    pinned: Option<Vec<f64>>,
}

impl Coarse {
    fn new(a: &Csr, level: usize, pin: bool) -> Result<Coarse, MgError> {
        let n = a.nrows;
        // The matrix is symmetric, so its CSR arrays are also its CSC arrays.
        let col_ptr = a.row_ptr.clone();
        let row_idx: Vec<usize> = a.col_idx.iter().map(|&c| c as usize).collect();
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let symbolic = factorize_symbolic_cholesky(
            sym,
            Side::Lower,
            SymmetricOrdering::Amd,
            Default::default(),
        )
        .map_err(|e| MgError::Cholesky {
            level,
            msg: format!("{e:?}"),
        })?;
        let req = StackReq::any_of(&[
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
            symbolic.solve_in_place_scratch::<f64>(1, Par::Seq),
        ]);
        let l_vals = vec![0.0; symbolic.len_val()];
        let mut c = Coarse {
            col_ptr,
            row_idx,
            symbolic,
            l_vals,
            stack: MemBuffer::new(req),
            pinned: pin.then(|| a.vals.clone()),
        };
        c.factorize(a, level)?;
        Ok(c)
    }

    /// Numeric factorisation (the symbolic part is reused).
    fn factorize(&mut self, a: &Csr, level: usize) -> Result<(), MgError> {
        let n = a.nrows;
        let sym = SymbolicSparseColMatRef::new_checked(n, n, &self.col_ptr, None, &self.row_idx);
        let vals = match self.pinned.as_mut() {
            Some(v) => {
                v.copy_from_slice(&a.vals);
                for j in 0..n {
                    for pos in self.col_ptr[j]..self.col_ptr[j + 1] {
                        if (j == 0) != (self.row_idx[pos] == 0) {
                            v[pos] = 0.0;
                        }
                    }
                }
                &v[..]
            }
            None => &a.vals[..],
        };
        let mat = SparseColMatRef::new(sym, vals);
        self.symbolic
            .factorize_numeric_llt::<f64>(
                &mut self.l_vals,
                mat,
                Side::Lower,
                Default::default(),
                Par::Seq,
                MemStack::new(&mut self.stack),
                Default::default(),
            )
            .map_err(|e| MgError::Cholesky {
                level,
                msg: format!("{e:?}"),
            })?;
        Ok(())
    }

    fn solve(&mut self, b: &[f64], x: &mut [f64]) {
        x.copy_from_slice(b);
        if self.pinned.is_some() {
            x[0] = 0.0;
        }
        let n = x.len();
        let rhs = MatMut::from_column_major_slice_mut(x, n, 1);
        LltRef::<usize, f64>::new(&self.symbolic, &self.l_vals).solve_in_place_with_conj(
            Conj::No,
            rhs,
            Par::Seq,
            MemStack::new(&mut self.stack),
        );
    }
}

/// The sparse Cholesky factor of a symmetric positive definite matrix, the V-cycle's direct
/// solver of its coarsest level (faer's, approximate minimum degree ordering): for a coarse
/// problem that one process holds whole (the distributed preconditioner's coarse grid).
pub struct SparseLlt(Coarse);

impl SparseLlt {
    /// The factor of `a` (symmetric, each row sorted, the diagonal present).
    pub fn new(a: &Csr) -> Result<Self, MgError> {
        Coarse::new(a, 0, false).map(SparseLlt)
    }

    /// `x = A^{-1} b`.
    pub fn solve(&mut self, b: &[f64], x: &mut [f64]) {
        self.0.solve(b, x);
    }

    /// The stored entries of the factor.
    pub fn factor_entries(&self) -> usize {
        self.0.l_vals.len()
    }
}

/// The symmetric V-cycle preconditioner: the levels with their transfers and smoothers, and
/// the direct solver of the coarsest.
pub struct Multigrid {
    levels: Vec<Level>,
    work: Vec<Work>,
    lanczos: LanczosWork,
    coarse: Coarse,
    params: MultigridParams,
    setup: SetupTimes,
}

/// Wall times of the phases of [`Multigrid::new`], in seconds.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct SetupTimes {
    /// The Galerkin products `P^T A P` (symbolic and numeric) and the restrictions.
    pub galerkin: f64,
    /// The smoothers: inverse diagonals and the Lanczos estimates of `lambda_max(D^-1 A)`.
    pub smoothers: f64,
    /// The coarsest level's Cholesky factorisation.
    pub coarse: f64,
    /// All of [`Multigrid::new`].
    pub total: f64,
}

/// Largest eigenvalue of the symmetric tridiagonal matrix (alpha, beta) by
/// Sturm-sequence bisection.
pub fn tridiag_max_eig(alpha: &[f64], beta: &[f64]) -> f64 {
    let k = alpha.len();
    let off = |i: usize| if i < beta.len() { beta[i].abs() } else { 0.0 };
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for (i, &a) in alpha.iter().enumerate() {
        let r = off(i) + if i > 0 { off(i - 1) } else { 0.0 };
        lo = lo.min(a - r);
        hi = hi.max(a + r);
    }
    // Number of eigenvalues < x.
    let count_below = |x: f64| -> usize {
        let mut c = 0;
        let mut q = 1.0;
        for i in 0..k {
            let b2 = if i > 0 {
                beta[i - 1] * beta[i - 1]
            } else {
                0.0
            };
            q = alpha[i] - x - if i > 0 { b2 / q } else { 0.0 };
            if q == 0.0 {
                q = -f64::EPSILON * (x.abs() + 1.0);
            }
            if q < 0.0 {
                c += 1;
            }
        }
        c
    };
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if count_below(mid) == k {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

/// Estimate of `lambda_max(D^{-1} A)` by `iters` Lanczos steps on the
/// symmetric similar matrix `D^{-1/2} A D^{-1/2}`.  The Ritz value is a lower
/// bound that converges fast for the extreme eigenvalue; the Chebyshev
/// interval adds a 10% margin.  It is also capped by the Gershgorin bound.
fn estimate_lambda_max(a: &Csr, inv_diag: &[f64], iters: usize, ws: &mut LanczosWork) -> f64 {
    let n = a.nrows;
    let row_sum = |i: usize| a.row_vals(i).iter().map(|v| v.abs()).sum::<f64>() * inv_diag[i];
    let gersh = if use_par(n) {
        (0..n).into_par_iter().map(row_sum).reduce(|| 0.0, f64::max)
    } else {
        (0..n).map(row_sum).fold(0.0, f64::max)
    };
    if n == 0 {
        return 1.0;
    }
    let LanczosWork {
        s,
        v,
        v_old,
        t,
        w,
        alpha,
        beta,
    } = ws;
    s.clear();
    s.extend(inv_diag.iter().map(|d| d.sqrt()));
    v.clear();
    v.extend((0..n).map(pseudo_random));
    let nv = norm2(v);
    v.iter_mut().for_each(|x| *x /= nv);
    for x in [&mut *v_old, &mut *t, &mut *w] {
        x.clear();
        x.resize(n, 0.0);
    }
    alpha.clear();
    beta.clear();
    for j in 0..iters.max(1).min(n) {
        // w = D^{-1/2} A D^{-1/2} v - beta_{j-1} v_old
        map_mut(t, |i, ti| *ti = s[i] * v[i]);
        a.matvec(t, w);
        let bprev = if j > 0 { beta[j - 1] } else { 0.0 };
        map_mut(w, |i, wi| *wi = s[i] * *wi - bprev * v_old[i]);
        let al = dot(w, v);
        map_mut(w, |i, wi| *wi -= al * v[i]);
        alpha.push(al);
        let b = norm2(w);
        if b.is_nan() || b <= 1e-12 * al.abs() {
            break; // invariant subspace found: the Ritz values are exact
        }
        beta.push(b);
        std::mem::swap(v_old, v);
        map_mut(v, |i, vi| *vi = w[i] / b);
    }
    beta.truncate(alpha.len().saturating_sub(1));
    let ritz = tridiag_max_eig(alpha, beta);
    // 1.1 * ritz is the top of the smoothing interval; never beyond Gershgorin.
    ritz.min(gersh / 1.1)
}

/// Work vectors of [`estimate_lambda_max`] (n of the largest level; the Lanczos
/// coefficients), kept by the multigrid so that a refresh allocates nothing.
#[derive(Default)]
struct LanczosWork {
    s: Vec<f64>,
    v: Vec<f64>,
    v_old: Vec<f64>,
    t: Vec<f64>,
    w: Vec<f64>,
    alpha: Vec<f64>,
    beta: Vec<f64>,
}

/// `inv = 1 / diag(a)` (in its buffer), or the first diagonal entry that is not positive.
fn inverse_diagonal(a: &Csr, level: usize, inv: &mut Vec<f64>) -> Result<(), MgError> {
    let n = a.nrows.min(a.ncols);
    inv.clear();
    inv.resize(n, 0.0);
    map_mut(inv, |row, d| {
        *d = a.find(row, row).map_or(0.0, |k| a.vals[k])
    });
    if let Some(row) = inv
        .iter()
        .position(|v| v.is_nan() || *v <= 0.0 || !v.is_finite())
    {
        return Err(MgError::NonPositiveDiagonal {
            level,
            row,
            value: inv[row],
        });
    }
    map_mut(inv, |_, d| *d = 1.0 / *d);
    Ok(())
}

impl Level {
    /// Row i of the smoother's matrix times x.
    #[inline]
    fn row_dot(&self, i: usize, x: &[f64]) -> f64 {
        match &self.compact {
            Some(c) => {
                let (s, e) = (self.a.row_ptr[i], self.a.row_ptr[i + 1]);
                assert!(x.len() == self.a.ncols && e <= c.offs.len());
                let at = |o: i16| (i as isize + o as isize) as usize;
                // Four independent sums (the adds' latency bounds this loop).
                let (mut s0, mut s1, mut s2, mut s3) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                let mut oo = c.offs[s..e].chunks_exact(4);
                let mut vv = c.vals[s..e].chunks_exact(4);
                // SAFETY: Compact::new checked that every i + offset is a column of the
                // matrix, i.e. < ncols == x.len() (asserted above).
                unsafe {
                    for (o, v) in (&mut oo).zip(&mut vv) {
                        s0 += v[0] as f64 * *x.get_unchecked(at(o[0]));
                        s1 += v[1] as f64 * *x.get_unchecked(at(o[1]));
                        s2 += v[2] as f64 * *x.get_unchecked(at(o[2]));
                        s3 += v[3] as f64 * *x.get_unchecked(at(o[3]));
                    }
                    for (o, v) in oo.remainder().iter().zip(vv.remainder()) {
                        s0 += *v as f64 * *x.get_unchecked(at(*o));
                    }
                }
                (s0 + s1) + (s2 + s3)
            }
            None => self.a.row_dot(i, x),
        }
    }

    /// Row i of the level matrix times x in full precision: from the compact copy's
    /// `hi + lo` when there is one (see [`Compact`]), else from the f64 CSR.
    #[inline]
    fn row_dot_exact(&self, i: usize, x: &[f64]) -> f64 {
        match &self.compact {
            Some(c) => {
                let (s, e) = (self.a.row_ptr[i], self.a.row_ptr[i + 1]);
                assert!(x.len() == self.a.ncols && e <= c.offs.len() && e <= c.lo.len());
                let at = |o: i16| (i as isize + o as isize) as usize;
                let (mut s0, mut s1, mut s2, mut s3) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
                let mut oo = c.offs[s..e].chunks_exact(4);
                let mut hh = c.vals[s..e].chunks_exact(4);
                let mut ll = c.lo[s..e].chunks_exact(4);
                let v = |h: f32, l: f32| h as f64 + l as f64;
                // SAFETY: as in `row_dot`.
                unsafe {
                    for ((o, h), l) in (&mut oo).zip(&mut hh).zip(&mut ll) {
                        s0 += v(h[0], l[0]) * *x.get_unchecked(at(o[0]));
                        s1 += v(h[1], l[1]) * *x.get_unchecked(at(o[1]));
                        s2 += v(h[2], l[2]) * *x.get_unchecked(at(o[2]));
                        s3 += v(h[3], l[3]) * *x.get_unchecked(at(o[3]));
                    }
                    for ((o, h), l) in oo
                        .remainder()
                        .iter()
                        .zip(hh.remainder())
                        .zip(ll.remainder())
                    {
                        s0 += v(*h, *l) * *x.get_unchecked(at(*o));
                    }
                }
                (s0 + s1) + (s2 + s3)
            }
            None => self.a.row_dot(i, x),
        }
    }

    fn setup_smoother(
        &mut self,
        level: usize,
        params: &MultigridParams,
        ws: &mut LanczosWork,
    ) -> Result<(), MgError> {
        // By size, not by thread count: the smoother (and so every iterate) is then the same
        // on one thread as on many.
        if self.a.nrows >= PAR_MIN_ROWS {
            self.compact = Compact::new(&self.a);
        }
        self.update_smoother(level, params, ws)
    }

    /// The smoother after the values (not the pattern) of the level matrix changed: its f32
    /// copy, diagonal and eigenvalue estimate, in their buffers.
    fn update_smoother(
        &mut self,
        level: usize,
        params: &MultigridParams,
        ws: &mut LanczosWork,
    ) -> Result<(), MgError> {
        if let Some(c) = self.compact.as_mut() {
            c.set_values(&self.a, 0..self.a.nnz());
        }
        inverse_diagonal(&self.a, level, &mut self.inv_diag)?;
        self.lambda_max = estimate_lambda_max(&self.a, &self.inv_diag, params.eig_iters, ws);
        let hi = 1.1 * self.lambda_max;
        let lo = self.lambda_max / params.eig_ratio;
        self.theta = 0.5 * (hi + lo);
        self.delta = 0.5 * (hi - lo);
        Ok(())
    }

    /// `d = D^{-1} r / theta; x (+)= d`: first Chebyshev step.
    fn cheb_first(&self, r: &[f64], d: &mut [f64], x: &mut [f64], x_zero: bool) {
        let (inv, c) = (&self.inv_diag, 1.0 / self.theta);
        if x_zero {
            zip2_mut(d, x, |i, di, xi| {
                *di = c * inv[i] * r[i];
                *xi = *di;
            });
        } else {
            zip2_mut(d, x, |i, di, xi| {
                *di = c * inv[i] * r[i];
                *xi += *di;
            });
        }
    }

    /// One fused Chebyshev step, row by row: `r -= A d; dn = c1 d + c2 D^{-1} r;
    /// x += dn` (one pass over the matrix and the vectors).
    fn cheb_step(&self, d: &[f64], dn: &mut [f64], r: &mut [f64], x: &mut [f64], c1: f64, c2: f64) {
        let n = self.a.nrows;
        let inv = &self.inv_diag;
        let row = |i: usize, ri: &mut f64, dni: &mut f64, xi: &mut f64| {
            *ri -= self.row_dot(i, d);
            *dni = c1 * d[i] + c2 * inv[i] * *ri;
            *xi += *dni;
        };
        if !use_par(n) {
            for (i, ((ri, dni), xi)) in r
                .iter_mut()
                .zip(dn.iter_mut())
                .zip(x.iter_mut())
                .enumerate()
            {
                row(i, ri, dni, xi);
            }
            return;
        }
        let chunk = par_chunk(n);
        r.par_chunks_mut(chunk)
            .zip(dn.par_chunks_mut(chunk))
            .zip(x.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(c, ((rb, db), xb))| {
                let off = c * chunk;
                for (k, ((ri, dni), xi)) in rb
                    .iter_mut()
                    .zip(db.iter_mut())
                    .zip(xb.iter_mut())
                    .enumerate()
                {
                    row(off + k, ri, dni, xi);
                }
            });
    }

    /// `passes` applications of the degree-`degree` Chebyshev smoother.
    /// On entry `r = b - A x` (`x` is ignored and overwritten when `x_zero`);
    /// on exit `r` is the new residual if `need_residual`.
    #[allow(clippy::too_many_arguments)]
    fn smooth(
        &self,
        x: &mut [f64],
        r: &mut [f64],
        d: &mut Vec<f64>,
        dn: &mut Vec<f64>,
        passes: usize,
        degree: usize,
        mut x_zero: bool,
        need_residual: bool,
    ) {
        let sigma = self.theta / self.delta;
        for pass in 0..passes {
            self.cheb_first(r, d, x, x_zero);
            x_zero = false;
            let mut rho_old = 1.0 / sigma;
            for _ in 1..degree {
                let rho = 1.0 / (2.0 * sigma - rho_old);
                self.cheb_step(d, dn, r, x, rho * rho_old, 2.0 * rho / self.delta);
                std::mem::swap(d, dn);
                rho_old = rho;
            }
            if pass + 1 < passes || need_residual {
                let dd = &**d;
                map_mut(r, |i, ri| *ri -= self.row_dot(i, dd));
            }
        }
    }
}

/// One V-cycle on `levels` (the first is the current one) for `A x = b`,
/// starting from `x = 0`.
fn vcycle(
    levels: &[Level],
    work: &mut [Work],
    coarse: &mut Coarse,
    params: &MultigridParams,
    b: &[f64],
    x: &mut [f64],
) {
    if levels.len() == 1 {
        coarse.solve(b, x);
        return;
    }
    let lev = &levels[0];
    let tr = lev
        .transfer
        .as_ref()
        .expect("non-coarsest level has a transfer");
    let (w, rest) = work.split_first_mut().unwrap();
    let (r, d, dn) = (&mut w.r, &mut w.d, &mut w.dn);
    // Pre-smoothing from x = 0 (so r = b), ending with the residual.
    r.copy_from_slice(b);
    lev.smooth(
        x,
        r,
        d,
        dn,
        params.pre_smooth,
        params.smoother_degree,
        true,
        true,
    );
    // Coarse-grid correction: x += P A_c^{-1} P^T r (approximately, recursively).
    let next = &mut rest[0];
    tr.pt.matvec(r, &mut next.b);
    let nb = std::mem::take(&mut next.b);
    let mut nx = std::mem::take(&mut next.x);
    vcycle(&levels[1..], rest, coarse, params, &nb, &mut nx);
    tr.p.matvec_add(&nx, x);
    rest[0].b = nb;
    rest[0].x = nx;
    // Post-smoothing: the same symmetric polynomial smoother.
    {
        let xx = &*x;
        map_mut(r, |i, ri| *ri = b[i] - lev.row_dot(i, xx));
    }
    lev.smooth(
        x,
        r,
        d,
        dn,
        params.post_smooth,
        params.smoother_degree,
        false,
        false,
    );
}

impl Multigrid {
    /// a0: fine matrix (SPD, Dirichlet rows already eliminated).
    /// `prolongations[l]`: `n_l x n_{l+1}` (level l+1 coarser).  Builds the
    /// Galerkin hierarchy, the Chebyshev-Jacobi smoothers and the coarse
    /// Cholesky factorisation; stops using prolongations once a level has at
    /// most `coarse_max_dofs` dofs.
    pub fn new(
        a0: Csr,
        prolongations: Vec<Csr>,
        params: &MultigridParams,
    ) -> Result<Multigrid, MgError> {
        let t0 = Instant::now();
        if params.pre_smooth != params.post_smooth || params.pre_smooth == 0 {
            return Err(MgError::InvalidParams(format!(
                "pre_smooth ({}) and post_smooth ({}) must be equal and >= 1 for a symmetric V-cycle",
                params.pre_smooth, params.post_smooth
            )));
        }
        if params.smoother_degree == 0 {
            return Err(MgError::InvalidParams(
                "smoother_degree must be >= 1".into(),
            ));
        }
        if params.eig_ratio.is_nan() || params.eig_ratio <= 1.0 {
            return Err(MgError::InvalidParams("eig_ratio must be > 1".into()));
        }
        if a0.nrows != a0.ncols {
            return Err(MgError::Shape {
                level: 0,
                msg: format!("matrix is {} x {}, not square", a0.nrows, a0.ncols),
            });
        }
        let mut levels = vec![Level {
            a: a0,
            compact: None,
            inv_diag: Vec::new(),
            theta: 0.0,
            delta: 0.0,
            lambda_max: 0.0,
            transfer: None,
        }];
        let t_galerkin = Instant::now();
        for (l, p) in prolongations.into_iter().enumerate() {
            let a = &levels[l].a;
            if a.nrows <= params.coarse_max_dofs {
                break;
            }
            if p.nrows != a.nrows {
                return Err(MgError::Shape {
                    level: l,
                    msg: format!(
                        "prolongation has {} rows but the level has {} dofs",
                        p.nrows, a.nrows
                    ),
                });
            }
            let (ptap, ac) = Ptap::new(a, &p);
            let pt = ptap.restriction(&p);
            levels[l].transfer = Some(Transfer { p, pt, ptap });
            levels.push(Level {
                a: ac,
                compact: None,
                inv_diag: Vec::new(),
                theta: 0.0,
                delta: 0.0,
                lambda_max: 0.0,
                transfer: None,
            });
        }
        let galerkin = t_galerkin.elapsed().as_secs_f64();
        let nl = levels.len();
        let mut lanczos = LanczosWork::default();
        let t_smoothers = Instant::now();
        for (l, lev) in levels.iter_mut().enumerate().take(nl - 1) {
            lev.setup_smoother(l, params, &mut lanczos)?;
        }
        let smoothers = t_smoothers.elapsed().as_secs_f64();
        let t_coarse = Instant::now();
        let coarse = Coarse::new(&levels[nl - 1].a, nl - 1, params.pin_coarse)?;
        let coarse_seconds = t_coarse.elapsed().as_secs_f64();
        let work = levels
            .iter()
            .enumerate()
            .map(|(l, lev)| {
                let n = lev.a.nrows;
                let (nbx, nw) = if l == 0 {
                    (0, n)
                } else if l + 1 == nl {
                    (n, 0)
                } else {
                    (n, n)
                };
                Work {
                    b: vec![0.0; nbx],
                    x: vec![0.0; nbx],
                    r: vec![0.0; nw],
                    d: vec![0.0; nw],
                    dn: vec![0.0; nw],
                }
            })
            .collect();
        Ok(Multigrid {
            levels,
            work,
            lanczos,
            coarse,
            params: params.clone(),
            setup: SetupTimes {
                galerkin,
                smoothers,
                coarse: coarse_seconds,
                total: t0.elapsed().as_secs_f64(),
            },
        })
    }

    /// The level-0 matrix (the operator for CG).
    pub fn fine(&self) -> &Csr {
        &self.levels[0].a
    }

    /// Fine matrix values (same pattern); call [`Multigrid::refresh`] after
    /// changing them.
    pub fn fine_values_mut(&mut self) -> &mut [f64] {
        &mut self.levels[0].a.vals
    }

    /// The fine matrix's pattern (`row_ptr`, `col_idx`) and values, to rewrite the values in
    /// place; call [`Multigrid::refresh`] after.
    pub fn fine_parts_mut(&mut self) -> (&[usize], &[u32], &mut [f64]) {
        let a = &mut self.levels[0].a;
        (&a.row_ptr, &a.col_idx, &mut a.vals)
    }

    /// After the fine values changed: new fine diagonal and eigenvalue
    /// estimate; with `rebuild_coarse`, also the Galerkin numeric phases, the
    /// coarse smoothers and the numeric Cholesky refactorisation (symbolic
    /// parts reused).  Without it the coarse levels keep the old operators:
    /// still a valid SPD preconditioner, just a less accurate one.
    pub fn refresh(&mut self, rebuild_coarse: bool) -> Result<(), MgError> {
        let nl = self.levels.len();
        if nl == 1 {
            return self.coarse.factorize(&self.levels[0].a, 0);
        }
        self.levels[0].update_smoother(0, &self.params, &mut self.lanczos)?;
        if !rebuild_coarse {
            return Ok(());
        }
        for l in 0..nl - 1 {
            let (left, right) = self.levels.split_at_mut(l + 1);
            let fine = &left[l];
            let tr = fine.transfer.as_ref().unwrap();
            tr.ptap.numeric(&fine.a, &tr.p, &mut right[0].a);
            if l + 1 < nl - 1 {
                right[0].update_smoother(l + 1, &self.params, &mut self.lanczos)?;
            }
        }
        self.coarse.factorize(&self.levels[nl - 1].a, nl - 1)
    }

    /// After the rows `rows` of the fine matrix changed to those of `a` (same pattern):
    /// copy them in and [`Multigrid::fine_rows_changed`].
    pub fn update_fine_rows(&mut self, rows: &[usize], a: &Csr) -> Result<(), MgError> {
        let lev = &mut self.levels[0];
        assert_eq!(a.nnz(), lev.a.nnz(), "update_fine_rows: pattern changed");
        for &i in rows {
            let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
            lev.a.vals[s..e].copy_from_slice(&a.vals[s..e]);
        }
        self.fine_rows_changed(rows)
    }

    /// After the rows `rows` of the fine matrix were rewritten in place
    /// ([`Multigrid::fine_parts_mut`]): update the fine smoother's copy and diagonal on them,
    /// keeping its eigenvalue estimate and the coarse levels (the cheap update of a time step
    /// in which the particles moved a little; the preconditioner stays SPD).
    pub fn fine_rows_changed(&mut self, rows: &[usize]) -> Result<(), MgError> {
        let smoothed = self.levels.len() > 1;
        let lev = &mut self.levels[0];
        for &i in rows {
            let (s, e) = (lev.a.row_ptr[i], lev.a.row_ptr[i + 1]);
            if let Some(c) = lev.compact.as_mut() {
                c.set_values(&lev.a, s..e);
            }
            let diag = lev.a.find(i, i).map_or(0.0, |k| lev.a.vals[k]);
            if !(diag > 0.0 && diag.is_finite()) {
                return Err(MgError::NonPositiveDiagonal {
                    level: 0,
                    row: i,
                    value: diag,
                });
            }
            if smoothed {
                lev.inv_diag[i] = 1.0 / diag;
            }
        }
        if !smoothed {
            return self.coarse.factorize(&self.levels[0].a, 0);
        }
        Ok(())
    }

    /// Change the Chebyshev degree of every level's smoother (its interval is kept).
    pub fn set_smoother_degree(&mut self, degree: usize) {
        assert!(degree >= 1, "smoother degree must be >= 1");
        self.params.smoother_degree = degree;
    }

    /// Degree of the Chebyshev smoother.
    pub fn smoother_degree(&self) -> usize {
        self.params.smoother_degree
    }

    /// `(dofs, nnz)` per level, finest first.
    pub fn levels(&self) -> Vec<(usize, usize)> {
        self.levels.iter().map(|l| (l.a.nrows, l.a.nnz())).collect()
    }

    /// Estimated `lambda_max(D^{-1} A)` per smoothed level (for reports).
    pub fn lambda_max(&self) -> Vec<f64> {
        let nl = self.levels.len();
        self.levels[..nl - 1].iter().map(|l| l.lambda_max).collect()
    }

    /// Wall time of [`Multigrid::new`].
    pub fn setup_seconds(&self) -> f64 {
        self.setup.total
    }

    /// Wall times of the phases of [`Multigrid::new`].
    pub fn setup_times(&self) -> SetupTimes {
        self.setup
    }
}

/// The V-cycle on borrowed parts of a [`Multigrid`] (so that the fine operator can borrow
/// the fine level at the same time).
struct VcyclePre<'a> {
    levels: &'a [Level],
    work: &'a mut [Work],
    coarse: &'a mut Coarse,
    params: &'a MultigridParams,
}

impl Preconditioner for VcyclePre<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        vcycle(self.levels, self.work, self.coarse, self.params, r, z);
    }
}

/// The fine level's matrix as CG's operator, in full precision (`Level::row_dot_exact`).
struct FineOp<'a>(&'a Level);

impl LinOp for FineOp<'_> {
    fn nrows(&self) -> usize {
        self.0.a.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        assert!(x.len() == self.0.a.ncols && y.len() == self.0.a.nrows);
        map_mut(y, |i, yi| *yi = self.0.row_dot_exact(i, x));
    }
}

impl Multigrid {
    /// Preconditioned CG on the fine matrix with this V-cycle. The operator is the fine
    /// matrix read from the smoother's compact copy with its rounding remainders (about 4e-15
    /// relative to the f64 values; see `Compact`), or the f64 CSR when the level has no
    /// compact copy. With `residual_known`, CG starts from the residual in `ws`
    /// ([`pcg_from`]; keep it current with [`Multigrid::fine_row_dot`]).
    pub fn pcg(
        &mut self,
        b: &[f64],
        x: &mut [f64],
        params: &CgParams,
        ws: &mut CgWorkspace,
        residual_known: bool,
    ) -> Result<CgInfo, SolveError> {
        let mut pre = VcyclePre {
            levels: &self.levels,
            work: &mut self.work,
            coarse: &mut self.coarse,
            params: &self.params,
        };
        pcg_from(
            &mut &FineOp(&self.levels[0]),
            &mut pre,
            b,
            x,
            params,
            ws,
            residual_known,
        )
    }

    /// Row `i` of the operator of [`Multigrid::pcg`] times `x` (the same bits as its product).
    pub fn fine_row_dot(&self, i: usize, x: &[f64]) -> f64 {
        self.levels[0].row_dot_exact(i, x)
    }
}

impl Preconditioner for Multigrid {
    /// `z = V-cycle(r)`: one symmetric V-cycle with zero initial guess.
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        assert_eq!(r.len(), self.levels[0].a.nrows);
        assert_eq!(z.len(), r.len());
        vcycle(
            &self.levels,
            &mut self.work,
            &mut self.coarse,
            &self.params,
            r,
            z,
        );
    }
}

/// The model problem of a geometric multigrid: the 7-point finite-difference Laplacian (with a
/// variable coefficient) on the unit cube and its hierarchy of trilinear prolongations. The
/// tests and `depsim bench --measure multigrid-poisson` run the V-cycle on it, apart from any
/// finite-element assembly.
pub mod model {
    use crate::linalg::Csr;

    /// 7-point finite-difference matrix of `-div(k grad u)` on the unit cube
    /// with `n^3` interior points, homogeneous Dirichlet conditions; the
    /// coefficient on an edge is the harmonic mean of `k` at its end points.
    pub fn fd_matrix(n: usize, k: &dyn Fn(f64, f64, f64) -> f64) -> Csr {
        let h = 1.0 / (n + 1) as f64;
        let id = |i: usize, j: usize, l: usize| i + n * (j + n * l);
        let pos = |i: isize| (i + 1) as f64 * h;
        let mut t = Vec::with_capacity(7 * n * n * n);
        for l in 0..n as isize {
            for j in 0..n as isize {
                for i in 0..n as isize {
                    let row = id(i as usize, j as usize, l as usize);
                    let kc = k(pos(i), pos(j), pos(l));
                    let mut diag = 0.0;
                    for (di, dj, dl) in [
                        (-1, 0, 0),
                        (1, 0, 0),
                        (0, -1, 0),
                        (0, 1, 0),
                        (0, 0, -1),
                        (0, 0, 1),
                    ] {
                        let (a, b, c) = (i + di, j + dj, l + dl);
                        let kn = k(pos(a), pos(b), pos(c));
                        let ke = 2.0 * kc * kn / (kc + kn) / (h * h);
                        diag += ke;
                        let inside = |v: isize| v >= 0 && v < n as isize;
                        if inside(a) && inside(b) && inside(c) {
                            t.push((row, id(a as usize, b as usize, c as usize), -ke));
                        }
                    }
                    t.push((row, row, diag));
                }
            }
        }
        Csr::from_triplets(n * n * n, n * n * n, &t)
    }

    /// Trilinear interpolation from `nc^3` to `(2 nc + 1)^3` interior points.
    pub fn trilinear(nc: usize) -> Csr {
        let nf = 2 * nc + 1;
        let p1 = |i: usize| -> Vec<(usize, f64)> {
            if i % 2 == 1 {
                vec![((i - 1) / 2, 1.0)]
            } else {
                let mut v = Vec::new();
                if i / 2 >= 1 {
                    v.push((i / 2 - 1, 0.5));
                }
                if i / 2 < nc {
                    v.push((i / 2, 0.5));
                }
                v
            }
        };
        let mut t = Vec::new();
        for l in 0..nf {
            for j in 0..nf {
                for i in 0..nf {
                    let row = i + nf * (j + nf * l);
                    for &(ci, wi) in &p1(i) {
                        for &(cj, wj) in &p1(j) {
                            for &(cl, wl) in &p1(l) {
                                t.push((row, ci + nc * (cj + nc * cl), wi * wj * wl));
                            }
                        }
                    }
                }
            }
        }
        Csr::from_triplets(nf * nf * nf, nc * nc * nc, &t)
    }

    /// Prolongations n -> (n-1)/2 -> ... down to 3 points per side.
    pub fn hierarchy(n: usize) -> Vec<Csr> {
        let mut ps = Vec::new();
        let mut m = n;
        while m > 3 {
            let nc = (m - 1) / 2;
            ps.push(trilinear(nc));
            m = nc;
        }
        ps
    }
}

#[cfg(test)]
pub(crate) mod tests {
    pub(crate) use super::model::{fd_matrix, hierarchy, trilinear};
    use super::*;
    use crate::linalg::cg::{pcg, CgParams, CgWorkspace};
    use std::f64::consts::PI;

    pub(crate) fn test_params() -> MultigridParams {
        MultigridParams {
            coarse_max_dofs: 400,
            ..Default::default()
        }
    }

    fn solve(mg: &mut Multigrid, b: &[f64], rtol: f64) -> (Vec<f64>, usize) {
        let n = b.len();
        let mut x = vec![0.0; n];
        let mut ws = CgWorkspace::new(n);
        let params = CgParams {
            rtol,
            atol: 0.0,
            max_iter: 200,
            ..CgParams::default()
        };
        let a = mg.fine().clone();
        let info = pcg(&a, mg, b, &mut x, &params, &mut ws).expect("PCG with multigrid");
        assert!(info.residual <= rtol);
        (x, info.iterations)
    }

    fn rhs(n: usize) -> Vec<f64> {
        (0..n * n * n)
            .map(|i| 1.0 + 0.5 * ((i as f64) * 0.37).sin())
            .collect()
    }

    /// The singular Neumann Laplacian (7-point, on the `(c + 1)^3` vertices of `c^3` cells, no
    /// boundary terms: the constants are its kernel) with `pin_coarse`: PCG with the V-cycle
    /// solves a consistent system `L u = L u*` to `u*` up to a constant, in a number of
    /// iterations that does not grow with the mesh, and the V-cycle commutes with the mesh's
    /// mirror images (the pin sits on the coarsest level, whose constant the caller removes).
    #[test]
    fn pinned_coarse_level_solves_the_neumann_laplacian() {
        let mut its = Vec::new();
        for c in [8usize, 16, 32] {
            let m = c + 1;
            let id = |i: usize, j: usize, l: usize| i + m * (j + m * l);
            let mut t = Vec::new();
            for l in 0..m {
                for j in 0..m {
                    for i in 0..m {
                        let mut d = 0.0;
                        for (a, b, e) in [(1, 0, 0), (0, 1, 0), (0, 0, 1)] {
                            for sgn in [-1isize, 1] {
                                let q = [
                                    i as isize + sgn * a,
                                    j as isize + sgn * b,
                                    l as isize + sgn * e,
                                ];
                                if q.iter().all(|&v| v >= 0 && v < m as isize) {
                                    t.push((
                                        id(i, j, l),
                                        id(q[0] as usize, q[1] as usize, q[2] as usize),
                                        -1.0,
                                    ));
                                    d += 1.0;
                                }
                            }
                        }
                        t.push((id(i, j, l), id(i, j, l), d));
                    }
                }
            }
            let a = Csr::from_triplets(m * m * m, m * m * m, &t);
            let mut ps = Vec::new();
            let mut cells = [c; 3];
            while cells[0] > 4 {
                ps.push(crate::assembly::prolongation_p1_coarse(cells));
                cells = cells.map(|k| k / 2);
            }
            let params = MultigridParams {
                coarse_max_dofs: 200,
                pin_coarse: true,
                ..Default::default()
            };
            let mut mg = Multigrid::new(a.clone(), ps, &params).unwrap();
            assert!(mg.levels().len() >= 2);
            let n = m * m * m;
            let mean0 = |v: &mut Vec<f64>| {
                let mu = v.iter().sum::<f64>() / v.len() as f64;
                v.iter_mut().for_each(|x| *x -= mu);
            };
            let mut exact: Vec<f64> = (0..n)
                .map(|k| {
                    let (i, j, l) = (k % m, (k / m) % m, k / (m * m));
                    let x = [i, j, l].map(|v| v as f64 / c as f64);
                    (PI * x[0]).cos() * (2.0 * PI * x[1]).sin() + x[2] * x[2]
                })
                .collect();
            mean0(&mut exact);
            let mut b = vec![0.0; n];
            a.matvec(&exact, &mut b);
            let (mut x, it) = solve(&mut mg, &b, 1e-10);
            mean0(&mut x);
            let err = x
                .iter()
                .zip(&exact)
                .fold(0.0f64, |e, (p, q)| e.max((p - q).abs()));
            let size = exact.iter().fold(0.0f64, |e, q| e.max(q.abs()));
            // Mirror x -> c - x of the V-cycle's output for a mean-zero input.
            let r: Vec<f64> = (0..n).map(|k| ((k as f64) * 0.61).sin()).collect();
            let mut r = r;
            mean0(&mut r);
            let flip = |v: &[f64]| -> Vec<f64> {
                (0..n)
                    .map(|k| {
                        let (i, j, l) = (k % m, (k / m) % m, k / (m * m));
                        v[id(m - 1 - i, j, l)]
                    })
                    .collect()
            };
            let (mut z, mut zf) = (vec![0.0; n], vec![0.0; n]);
            mg.apply(&r, &mut z);
            mg.apply(&flip(&r), &mut zf);
            mean0(&mut z);
            mean0(&mut zf);
            let fz = flip(&z);
            let asym = fz
                .iter()
                .zip(&zf)
                .fold(0.0f64, |e, (p, q)| e.max((p - q).abs()))
                / z.iter().fold(0.0f64, |e, q| e.max(q.abs()));
            eprintln!(
                "{c}^3 cells: {it} PCG iterations, error {:.1e}, mirror {asym:.1e}",
                err / size
            );
            assert!(err <= 1e-8 * size, "{c}^3: error {err:e}");
            assert!(asym <= 1e-12, "{c}^3: mirror asymmetry {asym:e}");
            its.push(it);
        }
        assert!(
            its[2] <= its[0] + 3,
            "iterations grow with the mesh: {its:?}"
        );
    }

    #[test]
    fn poisson_iterations_bounded_and_mesh_independent() {
        let mut its = Vec::new();
        for &n in &[15usize, 31, 63] {
            let a = fd_matrix(n, &|_, _, _| 1.0);
            let mut mg = Multigrid::new(a, hierarchy(n), &test_params()).unwrap();
            let lv = mg.levels();
            assert_eq!(lv[0].0, n * n * n);
            assert!(lv.last().unwrap().0 <= 400);
            let (_, it) = solve(&mut mg, &rhs(n), 1e-8);
            eprintln!("n = {n}: levels {lv:?}, {it} PCG iterations");
            assert!((2..=12).contains(&it), "n = {n}: {it} iterations");
            its.push(it);
        }
        assert!(its[2] <= its[0] + 2, "iterations grow with n: {its:?}");
    }

    /// A resumed run must repeat the first session's iterates bit for bit even on another
    /// thread count: every reduction and the smoother's matrix depend on the size alone.
    #[test]
    fn multigrid_pcg_is_bit_identical_on_one_and_three_threads() {
        let n = 31; // 29,791 rows: above PAR_MIN_ROWS (blocked reductions, f32 smoother)
        assert!(n * n * n >= PAR_MIN_ROWS);
        let k = |x: f64, _: f64, _: f64| if x < 0.5 { 1.0 } else { 10.0 };
        let on = |threads: usize| {
            super::super::on_threads(threads, || {
                let mut mg =
                    Multigrid::new(fd_matrix(n, &k), hierarchy(n), &test_params()).unwrap();
                let (x, it) = solve(&mut mg, &rhs(n), 1e-10);
                (x.iter().map(|v| v.to_bits()).collect::<Vec<u64>>(), it)
            })
        };
        let (x1, it1) = on(1);
        let (x3, it3) = on(3);
        assert_eq!(it1, it3);
        assert!(x1 == x3, "the solutions differ in their bits");
    }

    #[test]
    fn jump_coefficient_converges() {
        for &n in &[31usize, 63] {
            let k = |x: f64, _: f64, _: f64| if x < 0.5 { 1.0 } else { 100.0 };
            let a = fd_matrix(n, &k);
            let mut mg = Multigrid::new(a, hierarchy(n), &test_params()).unwrap();
            let (_, it) = solve(&mut mg, &rhs(n), 1e-8);
            eprintln!("jump n = {n}: {it} PCG iterations");
            assert!((2..=20).contains(&it), "n = {n}: {it} iterations");
        }
        // A jump that does not align with any coarse grid plane, in 3 directions.
        let n = 31;
        let k = |x: f64, y: f64, z: f64| {
            if x > 0.37 && y > 0.29 && z < 0.71 {
                1000.0
            } else {
                1.0
            }
        };
        let mut mg = Multigrid::new(fd_matrix(n, &k), hierarchy(n), &test_params()).unwrap();
        let (_, it) = solve(&mut mg, &rhs(n), 1e-8);
        eprintln!("jump (block, 1000) n = {n}: {it} PCG iterations");
        assert!((2..=25).contains(&it), "{it} iterations");
    }

    #[test]
    fn manufactured_solution_second_order() {
        // u = sin(pi x) sin(pi y) sin(pi z), -lap u = 3 pi^2 u.
        let mut errs = Vec::new();
        for &n in &[31usize, 63] {
            let h = 1.0 / (n + 1) as f64;
            let mut u = Vec::with_capacity(n * n * n);
            for l in 0..n {
                for j in 0..n {
                    for i in 0..n {
                        let (x, y, z) =
                            ((i + 1) as f64 * h, (j + 1) as f64 * h, (l + 1) as f64 * h);
                        u.push((PI * x).sin() * (PI * y).sin() * (PI * z).sin());
                    }
                }
            }
            let f: Vec<f64> = u.iter().map(|v| 3.0 * PI * PI * v).collect();
            let mut mg =
                Multigrid::new(fd_matrix(n, &|_, _, _| 1.0), hierarchy(n), &test_params()).unwrap();
            let (x, _) = solve(&mut mg, &f, 1e-10);
            let err = x
                .iter()
                .zip(&u)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            // Leading FD error: (pi h)^2 / 4 relative at most.
            assert!(err <= 0.3 * (PI * h).powi(2), "n = {n}: max error {err}");
            errs.push(err);
        }
        let ratio = errs[0] / errs[1];
        eprintln!("manufactured: errors {errs:?}, ratio {ratio}");
        assert!((3.5..4.5).contains(&ratio), "not second order: {errs:?}");
    }

    #[test]
    fn vcycle_is_symmetric_positive_definite() {
        let n = 15;
        let k = |x: f64, _: f64, _: f64| if x < 0.5 { 1.0 } else { 10.0 };
        let mut mg = Multigrid::new(fd_matrix(n, &k), hierarchy(n), &test_params()).unwrap();
        let m = n * n * n;
        let u: Vec<f64> = (0..m).map(|i| ((i * 7919) % 101) as f64 - 50.0).collect();
        let v: Vec<f64> = (0..m).map(|i| ((i as f64) * 0.11).cos()).collect();
        let (mut mu, mut mv) = (vec![0.0; m], vec![0.0; m]);
        mg.apply(&u, &mut mu);
        mg.apply(&v, &mut mv);
        let d = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let (uv, vu) = (d(&mu, &v), d(&u, &mv));
        assert!(
            (uv - vu).abs() <= 1e-10 * uv.abs().max(vu.abs()),
            "{uv} vs {vu}"
        );
        assert!(d(&mu, &u) > 0.0 && d(&mv, &v) > 0.0);
        // Repeated application gives the same result (no state leaks).
        let mut mu2 = vec![0.0; m];
        mg.apply(&u, &mut mu2);
        assert_eq!(mu, mu2);
    }

    /// The CG operator read from the compact copy (f32 value + f32 remainder) reproduces the
    /// f64 matrix to rounding, and PCG with it reaches the tolerance of the f64 system.
    #[test]
    fn the_compact_operator_is_the_matrix() {
        let n = 31;
        let a = fd_matrix(n, &|x, y, z| 1.0 + 10.0 * x * y + (3.0 * z).sin().abs());
        assert!(a.nrows >= PAR_MIN_ROWS);
        let mut mg = Multigrid::new(a.clone(), hierarchy(n), &test_params()).unwrap();
        let x: Vec<f64> = (0..a.nrows).map(|i| pseudo_random(i) - 0.5).collect();
        for i in 0..a.nrows {
            let scale: f64 = a
                .row_vals(i)
                .iter()
                .zip(a.row_cols(i))
                .map(|(v, &c)| (v * x[c as usize]).abs())
                .sum();
            let d = mg.fine_row_dot(i, &x) - a.row_dot(i, &x);
            assert!(d.abs() <= 1e-14 * scale, "row {i}: {d:e} of {scale:e}");
        }
        let b = rhs(n);
        let mut u = vec![0.0; a.nrows];
        let mut ws = CgWorkspace::new(a.nrows);
        let params = CgParams {
            rtol: 1e-10,
            atol: 0.0,
            max_iter: 100,
            ..CgParams::default()
        };
        mg.pcg(&b, &mut u, &params, &mut ws, false).unwrap();
        let mut au = vec![0.0; a.nrows];
        a.matvec(&u, &mut au);
        let res = b
            .iter()
            .zip(&au)
            .map(|(p, q)| (p - q).powi(2))
            .sum::<f64>()
            .sqrt()
            / norm2(&b);
        assert!(res <= 1.0001e-10, "{res:e}");
    }

    #[test]
    fn refresh_matches_fresh_setup() {
        let n = 31;
        let k1 = |x: f64, _: f64, _: f64| if x < 0.5 { 1.0 } else { 5.0 };
        let k2 = |_: f64, y: f64, _: f64| if y < 0.4 { 50.0 } else { 1.0 };
        let a1 = fd_matrix(n, &k1);
        let a2 = fd_matrix(n, &k2);
        assert_eq!(a1.col_idx, a2.col_idx);
        let b = rhs(n);
        let mut mg = Multigrid::new(a1, hierarchy(n), &test_params()).unwrap();
        mg.fine_values_mut().copy_from_slice(&a2.vals);
        // Only the fine smoother updated: still a valid preconditioner.
        mg.refresh(false).unwrap();
        let (x_stale, it_stale) = solve(&mut mg, &b, 1e-8);
        mg.refresh(true).unwrap();
        let (x_ref, it_ref) = solve(&mut mg, &b, 1e-8);
        let mut fresh = Multigrid::new(a2, hierarchy(n), &test_params()).unwrap();
        let (x_new, it_new) = solve(&mut fresh, &b, 1e-8);
        eprintln!("refresh: stale coarse {it_stale}, rebuilt {it_ref}, fresh {it_new}");
        assert_eq!(it_ref, it_new);
        assert_eq!(x_ref, x_new);
        let diff = x_stale
            .iter()
            .zip(&x_new)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff < 1e-6 * x_new.iter().map(|v| v.abs()).fold(0.0, f64::max));
    }

    #[test]
    fn single_level_is_direct_solve() {
        let n = 7;
        let a = fd_matrix(n, &|_, _, _| 1.0);
        let mut mg = Multigrid::new(a, hierarchy(n), &test_params()).unwrap();
        assert_eq!(mg.levels().len(), 1);
        let (_, it) = solve(&mut mg, &rhs(n), 1e-10);
        assert_eq!(it, 1);
    }

    #[test]
    fn invalid_input_is_reported() {
        let n = 15;
        let bad = MultigridParams {
            pre_smooth: 1,
            post_smooth: 2,
            ..test_params()
        };
        let e = Multigrid::new(fd_matrix(n, &|_, _, _| 1.0), hierarchy(n), &bad);
        assert!(matches!(e, Err(MgError::InvalidParams(_))));
        let e = Multigrid::new(
            fd_matrix(n, &|_, _, _| 1.0),
            vec![trilinear(3)],
            &test_params(),
        );
        assert!(matches!(e, Err(MgError::Shape { level: 0, .. })));
        let mut a = fd_matrix(n, &|_, _, _| 1.0);
        let k = a.find(5, 5).unwrap();
        a.vals[k] = -1.0;
        let e = Multigrid::new(a, hierarchy(n), &test_params());
        assert!(matches!(
            e,
            Err(MgError::NonPositiveDiagonal {
                level: 0,
                row: 5,
                ..
            })
        ));
        if let Err(e) = e {
            assert!(e.to_string().contains("row 5"));
        }
    }
}
