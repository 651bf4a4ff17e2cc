//! The generalised Stokes system solved whole: preconditioned MINRES on
//!
//! ```text
//!   [ A~  B^T ] [du]   [F - A~ u0 - B^T p0]
//!   [ B   0   ] [dp] = [    - B u0        ]
//! ```
//!
//! (`A~ = alpha M + nu K` plus the particles' rigid-body operator, `du = 0` on the walls), with
//! the block-diagonal preconditioner `diag(P_u, P_p)` of Silvester & Wathen / Elman,
//! Silvester & Wathen (Finite Elements and Fast Iterative Solvers, 2nd ed., ch. 4 and 9):
//! - `P_u^{-1}`: a fixed Chebyshev polynomial of degree `cheb_degree` in `D^{-1} A~` (D the
//!   diagonal) on `[lambda_max / cheb_ratio, 1.1 lambda_max]`, `lambda_max` by a few Lanczos
//!   steps when the rigid operator has changed (kept for `flow::INTERVAL_STEPS` steps in the
//!   time loop, re-estimated at once if it proves too short). With particles, exact solves on
//!   the cells each one meets (`stokes::local`, additive among themselves) come before and
//!   after the polynomial: a symmetric multiplicative Schwarz step (for GMRES, which needs no
//!   symmetry, after it only: the same iterations, one block solve less). A fixed polynomial is a linear, symmetric,
//!   positive definite operator, as MINRES requires (inner CG solves are not). In the
//!   mass-dominated regime of the time loop (`alpha h^2 / nu ~ 10`) D^{-1} A~ is well
//!   conditioned and a low degree approximates A~^{-1} well. By default
//!   (`StokesOptions::compact_polynomial`) the polynomial runs on a single-precision copy of
//!   A~'s matrix part, each step one fused sweep (`stokes::pass::chebyshev_compact`): still
//!   a fixed symmetric positive definite operator, within 1e-7 of the f64 one.
//! - `P_p^{-1} = nu M_p^{-1} + alpha L_p^{-1}`: the Cahouet-Chabard approximation of the inverse
//!   Schur complement, with `M_p` lumped (its row sums) and `L_p^{-1}` one multigrid V-cycle
//!   on the P1 Neumann Laplacian (P1 -> coarser P1, Chebyshev-Jacobi smoothing, Cholesky on
//!   the coarsest level, pinned there at its vertex 0), between projections on mean-zero vectors so
//!   that the operator stays symmetric. Both are spectrally equivalent to the exact solves the
//!   Uzawa path uses (`exact_pressure` selects those), at a small fraction of their cost.
//!
//! Against Uzawa/CG with inner CG solves (the other [`super::StokesMethod`]), which spends a
//! whole velocity solve per outer iteration, MINRES spends `cheb_degree` operator passes per
//! iteration; measured in docs/BENCHMARKS.md.
//!
//! The time loop's default is GMRES with the block upper-triangular preconditioner of the
//! same two blocks ([`gmres`] module: about half the iterations for the same tolerance);
//! MINRES is kept as `[solver] stokes = "minres"`.
//!
//! Convergence: MINRES minimises `||r||_{P^{-1}}` (the preconditioned residual, `r = (r_u,
//! r_p)`), whose pressure part is the Uzawa criterion `||B u||_C`; it stops when this is at most
//! `rtol * E` with the same yardstick `E` as the Uzawa path (the energy of the velocity and of the
//! load), so a warm start from a converged state costs no iteration. At the end the true
//! residual is recomputed; if rounding made the recurrence drift past `2 rtol E`, MINRES
//! restarts from the true residual (`StokesInfo::restarts`).

use super::{err, Block3, Stokes, StokesError, StokesInfo, StokesPhase};
use crate::linalg::cg::{LinOp, Preconditioner};
use crate::linalg::csr::Csr;
use crate::linalg::gmres::GmresError;
use crate::linalg::minres::{minres, MinresError, MinresParams, MinresWorkspace};
use crate::linalg::multigrid::tridiag_max_eig;
use crate::linalg::pseudo_random;
use crate::linalg::{dot_chunked, par_copy, par_fill, Multigrid, RED_BLOCKS};
use crate::particles::RigidOperator;
use rayon::prelude::*;
use std::time::Instant;

mod gmres;

/// GMRES stops at this fraction of `rtol` (see [`Stokes::solve_gmres`]).
const GMRES_TOL_FACTOR: f64 = 0.5;

/// `y_p = sum_c B_c x_c` for three matrices with one pattern (the column indices read once).
fn b3_apply(b: &[Csr; 3], xu: &[f64], yp: &mut [f64]) {
    let n2 = b[0].ncols;
    let (x0, rest) = xu.split_at(n2);
    let (x1, x2) = rest.split_at(n2);
    let row = |i: usize| -> f64 {
        let (s, e) = (b[0].row_ptr[i], b[0].row_ptr[i + 1]);
        let cols = &b[0].col_idx[s..e];
        let (v0, v1, v2) = (&b[0].vals[s..e], &b[1].vals[s..e], &b[2].vals[s..e]);
        let mut acc = 0.0;
        for k in 0..cols.len() {
            let j = cols[k] as usize;
            acc += v0[k] * x0[j] + v1[k] * x1[j] + v2[k] * x2[j];
        }
        acc
    };
    if !crate::linalg::use_par(yp.len()) {
        for (i, y) in yp.iter_mut().enumerate() {
            *y = row(i);
        }
    } else {
        yp.par_chunks_mut(1024).enumerate().for_each(|(c, ys)| {
            for (k, y) in ys.iter_mut().enumerate() {
                *y = row(c * 1024 + k);
            }
        });
    }
}

/// `y_c += B_c^T x_p` for the three transposes (one pattern; wall rows are zero).
fn bt3_add(bt: &[Csr; 3], xp: &[f64], yu: &mut [f64]) {
    let n2 = bt[0].nrows;
    let rows = |first: usize, a0: &mut [f64], a1: &mut [f64], a2: &mut [f64]| {
        for k in 0..a0.len() {
            let i = first + k;
            let (s, e) = (bt[0].row_ptr[i], bt[0].row_ptr[i + 1]);
            let cols = &bt[0].col_idx[s..e];
            let (v0, v1, v2) = (&bt[0].vals[s..e], &bt[1].vals[s..e], &bt[2].vals[s..e]);
            let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
            for q in 0..cols.len() {
                let x = xp[cols[q] as usize];
                s0 += v0[q] * x;
                s1 += v1[q] * x;
                s2 += v2[q] * x;
            }
            a0[k] += s0;
            a1[k] += s1;
            a2[k] += s2;
        }
    };
    super::row_chunks3(yu, n2, crate::linalg::use_par(n2), rows);
}

/// `A~ = alpha M + nu K` (walls eliminated) plus the rigid-body operator, on 3 n2 vectors.
#[derive(Clone, Copy)]
struct VelOp<'a> {
    a: &'a Csr,
    rigid: Option<&'a RigidOperator>,
}

impl LinOp for VelOp<'_> {
    fn nrows(&self) -> usize {
        3 * self.a.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        Block3(self.a).apply(x, y);
        if let Some(r) = self.rigid {
            r.apply_add(x, y);
        }
    }
}

/// The saddle-point operator on `[du (3 n2); dp (n1)]`.
struct SaddleOp<'a> {
    vel: VelOp<'a>,
    b: &'a [Csr; 3],
    bt: &'a [Csr; 3],
}

impl LinOp for SaddleOp<'_> {
    fn nrows(&self) -> usize {
        self.vel.nrows() + self.b[0].nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let n = self.vel.nrows();
        let (xu, xp) = x.split_at(n);
        let (yu, yp) = y.split_at_mut(n);
        self.vel.apply(xu, yu);
        bt3_add(self.bt, xp, yu);
        b3_apply(self.b, xu, yp);
    }
}

/// What one MINRES run works with (see [`Stokes::minres_parts`]).
struct MinresParts<'a> {
    op: SaddleOp<'a>,
    pre: BlockPre<'a>,
    rhs: &'a mut Vec<f64>,
    x: &'a mut Vec<f64>,
    ws: &'a mut MinresWorkspace,
}

/// Work vectors and spectral data of the MINRES path (allocated at its first solve).
pub(super) struct BlockWork {
    ws: MinresWorkspace,
    /// Right-hand side and correction, `[u-part; p-part]`.
    rhs: Vec<f64>,
    x: Vec<f64>,
    /// Chebyshev and Lanczos work vectors (3 n2).
    cd: Vec<f64>,
    cr: Vec<f64>,
    ct: Vec<f64>,
    /// Pressure work vectors (n1).
    pt1: Vec<f64>,
    pt2: Vec<f64>,
    pt3: Vec<f64>,
    /// Chebyshev interval `[lo, hi]` of `D^{-1} A~`; `None` = to be estimated. `kept_interval`:
    /// it was estimated for an earlier operator.
    pub(super) interval: Option<(f64, f64)>,
    pub(super) kept_interval: bool,
    /// `D^{-1/2}` of the velocity block (n2), for the Lanczos estimate.
    sq: Vec<f64>,
    lr: Vec<f64>,
    lz: Vec<f64>,
    /// Work of the fused single-precision polynomial.
    cheb: super::pass::ChebWork,
    /// The GMRES path's Krylov basis (made at its first solve).
    gm: Option<gmres::GmresWork>,
    /// `int div u = -sum B u` of the last [`Stokes::block_residual`].
    flux: f64,
}

impl BlockWork {
    pub(super) fn new(n2: usize, n1: usize) -> Self {
        let n = 3 * n2 + n1;
        BlockWork {
            ws: MinresWorkspace::new(n),
            rhs: vec![0.0; n],
            x: vec![0.0; n],
            cd: vec![0.0; 3 * n2],
            cr: vec![0.0; 3 * n2],
            ct: vec![0.0; 3 * n2],
            pt1: vec![0.0; n1],
            pt2: vec![0.0; n1],
            pt3: vec![0.0; n1],
            interval: None,
            kept_interval: false,
            sq: vec![0.0; n2],
            lr: vec![0.0; 3 * n2],
            lz: vec![0.0; 3 * n2],
            cheb: Default::default(),
            gm: None,
            flux: 0.0,
        }
    }
}

/// Largest Ritz value of `D^{-1/2} A~ D^{-1/2}` after `iters` Lanczos steps (the Chebyshev
/// interval's top; the same estimate as the multigrid smoothers' `estimate_lambda_max`, on the
/// 3-component operator). `sq` (n2) receives `D^{-1/2}`; v, w, t, v_old: 3 n2.
#[allow(clippy::too_many_arguments)]
fn lanczos_max(
    op: &VelOp,
    inv_diag: &[f64],
    iters: usize,
    sq: &mut [f64],
    v: &mut [f64],
    w: &mut [f64],
    t: &mut [f64],
    v_old: &mut [f64],
) -> f64 {
    let n2 = inv_diag.len();
    sq.iter_mut().zip(inv_diag).for_each(|(s, d)| *s = d.sqrt());
    // Wall rows are decoupled with eigenvalue 1 (only their diagonal is kept): harmless.
    v.iter_mut()
        .enumerate()
        .for_each(|(i, x)| *x = pseudo_random(i));
    let nv = dot_chunked(v, v).sqrt();
    v.iter_mut().for_each(|x| *x /= nv);
    v_old.fill(0.0);
    let mut alpha = [0.0; 64];
    let mut beta = [0.0; 64];
    let iters = iters.clamp(1, 64);
    let mut m = 0;
    for j in 0..iters {
        for (tc, vc) in t.chunks_mut(n2).zip(v.chunks(n2)) {
            tc.iter_mut()
                .zip(vc.iter().zip(sq.iter()))
                .for_each(|(ti, (vi, si))| *ti = si * vi);
        }
        op.apply(t, w);
        let bprev = if j > 0 { beta[j - 1] } else { 0.0 };
        for (wc, oc) in w.chunks_mut(n2).zip(v_old.chunks(n2)) {
            wc.iter_mut()
                .zip(oc.iter().zip(sq.iter()))
                .for_each(|(wi, (oi, si))| *wi = si * *wi - bprev * oi);
        }
        let al = dot_chunked(w, v);
        w.iter_mut()
            .zip(v.iter())
            .for_each(|(wi, vi)| *wi -= al * vi);
        alpha[j] = al;
        m = j + 1;
        let b = dot_chunked(w, w).sqrt();
        if b.is_nan() || b <= 1e-12 * al.abs() {
            break;
        }
        beta[j] = b;
        v_old.copy_from_slice(v);
        v.iter_mut().zip(w.iter()).for_each(|(vi, wi)| *vi = wi / b);
    }
    tridiag_max_eig(&alpha[..m], &beta[..m.saturating_sub(1)])
}

/// `f(d_i, z_i, w_i, r_i, a_i)` over 3 n2 vectors, `d` (n2) repeated for each component
/// (`a` = 0 when None); parallel in fixed chunks.
fn per_component<F>(d: &[f64], z: &mut [f64], w: &mut [f64], r: &[f64], a: Option<&[f64]>, f: F)
where
    F: Fn(f64, &mut f64, &mut f64, f64, f64) + Sync,
{
    let n2 = d.len();
    const CH: usize = 4096;
    for c in 0..3 {
        let rng = c * n2..(c + 1) * n2;
        let (zc, wc, rc) = (&mut z[rng.clone()], &mut w[rng.clone()], &r[rng.clone()]);
        let ac = a.map(|a| &a[rng]);
        zc.par_chunks_mut(CH)
            .zip(wc.par_chunks_mut(CH))
            .enumerate()
            .for_each(|(k, (zs, ws))| {
                let o = k * CH;
                for q in 0..zs.len() {
                    let i = o + q;
                    f(
                        d[i],
                        &mut zs[q],
                        &mut ws[q],
                        rc[i],
                        ac.map_or(0.0, |a| a[i]),
                    );
                }
            });
    }
}

/// `z = p(D^{-1} A~) D^{-1} r`: `degree` steps of the Chebyshev iteration from zero on the
/// interval `[theta - delta, theta + delta]` (`cd`, `cr`: work, 3 n2).
#[allow(clippy::too_many_arguments)]
fn chebyshev(
    vel: &VelOp,
    inv: &[f64],
    degree: usize,
    theta: f64,
    delta: f64,
    cd: &mut [f64],
    cr: &mut [f64],
    r: &[f64],
    z: &mut [f64],
) {
    let c = 1.0 / theta;
    per_component(inv, z, cd, r, None, |d, zi, di, ri, _| {
        *di = c * d * ri;
        *zi = *di;
    });
    let sigma = theta / delta;
    let mut rho = 1.0 / sigma;
    for _ in 1..degree {
        vel.apply(z, cr);
        let rho_new = 1.0 / (2.0 * sigma - rho);
        let (c1, c2) = (rho_new * rho, 2.0 * rho_new / delta);
        per_component(inv, z, cd, r, Some(cr), |d, zi, di, ri, ai| {
            *di = c1 * *di + c2 * d * (ri - ai);
            *zi += *di;
        });
        rho = rho_new;
    }
}

/// The Chebyshev polynomial of the MINRES preconditioner alone, on a matrix without particles
/// (degree, interval `[lambda_max / 20, 1.1 lambda_max]` as in the time loop), in f64 with
/// separate passes and single-precision fused (`super::pass::chebyshev_compact`): the
/// kernel pair of `depsim bench --limits`.
pub struct PolynomialBench {
    a: Csr,
    compact: super::pass::Compact,
    inv: Vec<f64>,
    degree: usize,
    theta: f64,
    delta: f64,
    cd: Vec<f64>,
    cr: Vec<f64>,
    cheb: super::pass::ChebWork,
}

impl PolynomialBench {
    /// The bench on `a` with a polynomial of `degree` (`None` when `a` is too large for the
    /// single-precision copy).
    pub fn new(a: Csr, degree: usize) -> Option<Self> {
        let n = a.nrows;
        let compact = super::pass::Compact::new(&a)?;
        let inv: Vec<f64> = a.diagonal().iter().map(|d| 1.0 / d).collect();
        let (mut v, mut w, mut t, mut o) = (
            vec![0.0; 3 * n],
            vec![0.0; 3 * n],
            vec![0.0; 3 * n],
            vec![0.0; 3 * n],
        );
        let mut sq = vec![0.0; n];
        let op = VelOp { a: &a, rigid: None };
        let top = 1.1 * lanczos_max(&op, &inv, 12, &mut sq, &mut v, &mut w, &mut t, &mut o);
        let lo = top / 20.0;
        Some(PolynomialBench {
            compact,
            inv,
            degree,
            theta: 0.5 * (top + lo),
            delta: 0.5 * (top - lo),
            cd: vec![0.0; 3 * n],
            cr: vec![0.0; 3 * n],
            cheb: Default::default(),
            a,
        })
    }

    /// Bytes the single-precision matrix streams per product.
    pub fn compact_bytes(&self) -> usize {
        self.compact.bytes()
    }

    /// `z = p(D^{-1} A) D^{-1} r` in f64, separate passes (3 n vectors).
    pub fn apply_f64(&mut self, r: &[f64], z: &mut [f64]) {
        let op = VelOp {
            a: &self.a,
            rigid: None,
        };
        chebyshev(
            &op,
            &self.inv,
            self.degree,
            self.theta,
            self.delta,
            &mut self.cd,
            &mut self.cr,
            r,
            z,
        );
    }

    /// The same on the single-precision matrix, fused.
    pub fn apply_compact(&mut self, r: &[f64], z: &mut [f64]) {
        super::pass::chebyshev_compact(
            &self.compact,
            None,
            &self.inv,
            self.degree,
            self.theta,
            self.delta,
            &mut self.cd,
            &mut self.cheb,
            r,
            z,
        );
    }
}

/// `diag(P_u^{-1}, P_p^{-1})`; see the module documentation. The two blocks are independent
/// and applied concurrently (`rayon::join`): the pressure V-cycle, on a mesh too small to split
/// over threads, runs beside the velocity part instead of after it.
struct BlockPre<'a> {
    v: VelPre<'a>,
    p: PresPre<'a>,
}

/// The velocity block of [`BlockPre`]: particle blocks around the Chebyshev polynomial.
struct VelPre<'a> {
    vel: VelOp<'a>,
    inv_diag: &'a [f64],
    degree: usize,
    theta: f64,
    delta: f64,
    cd: &'a mut Vec<f64>,
    cr: &'a mut Vec<f64>,
    /// Seconds in this block (overlapping the pressure block's), of them in the particle
    /// blocks.
    seconds: f64,
    block_seconds: f64,
    /// Operator passes spent in the velocity polynomial.
    passes: usize,
    local: Option<&'a mut super::local::LocalBlocks>,
    /// The particle blocks before and after the polynomial (symmetric, for MINRES), or after
    /// it only (GMRES: the same iterations, one block solve less per application).
    symmetric: bool,
    lr: &'a mut Vec<f64>,
    lz: &'a mut Vec<f64>,
    /// The single-precision matrix of the polynomial and its work (`None`: the f64 passes).
    compact: Option<&'a super::pass::Compact>,
    cheb: &'a mut super::pass::ChebWork,
}

/// The pressure block of [`BlockPre`]: the Cahouet-Chabard operator.
struct PresPre<'a> {
    /// Exact `M_p^{-1}` (Cholesky), or `None`: the lumped mass `pmass`.
    mp: Option<&'a mut Multigrid>,
    pmass: &'a [f64],
    /// Project on mean zero (a closed box's singular Laplacian); false with an outlet.
    project: bool,
    lp: &'a mut Multigrid,
    nu: f64,
    alpha: f64,
    pt1: &'a mut Vec<f64>,
    pt2: &'a mut Vec<f64>,
    pt3: &'a mut Vec<f64>,
    /// The factor on the whole block (`StokesOptions::gmres_pressure_scale`; 1 for MINRES).
    scale: f64,
    seconds: f64,
}

impl VelPre<'_> {
    /// The Chebyshev polynomial `z = p(D^{-1} A~) D^{-1} r` on the current interval.
    fn polynomial(&mut self, r: &[f64], z: &mut [f64]) {
        let (theta, delta) = (self.theta, self.delta);
        let (cd, cr) = (&mut *self.cd, &mut *self.cr);
        if let Some(m) = self.compact {
            super::pass::chebyshev_compact(
                m,
                self.vel.rigid,
                self.inv_diag,
                self.degree,
                theta,
                delta,
                cd,
                self.cheb,
                r,
                z,
            );
        } else {
            chebyshev(
                &self.vel,
                self.inv_diag,
                self.degree,
                theta,
                delta,
                cd,
                cr,
                r,
                z,
            );
        }
        self.passes += self.degree - 1;
    }

    /// `z_u = P_u^{-1} r_u`.
    fn apply(&mut self, ru: &[f64], zu: &mut [f64]) {
        let t = Instant::now();
        match (self.local.take(), self.vel.rigid) {
            (Some(local), Some(rigid)) if !local.is_empty() => {
                // Multiplicative Schwarz step: particle blocks (symmetric case), polynomial,
                // particle blocks.
                let a = self.vel.a;
                let (mut lr, mut lz) = (std::mem::take(self.lr), std::mem::take(self.lz));
                let tb = Instant::now();
                par_fill(zu, 0.0);
                par_copy(&mut lr, ru);
                if self.symmetric {
                    local.correct(a, rigid, zu, &mut lr, true);
                }
                let tp = Instant::now();
                self.polynomial(&lr, &mut lz);
                let tq = Instant::now();
                zu.par_iter_mut()
                    .zip(lz.par_iter())
                    .for_each(|(a, b)| *a += b);
                local.residual_on_blocks(a, rigid, ru, zu, &mut lr);
                local.correct(a, rigid, zu, &mut lr, false);
                self.block_seconds += (tp - tb).as_secs_f64() + tq.elapsed().as_secs_f64();
                (*self.lr, *self.lz) = (lr, lz);
                self.local = Some(local);
            }
            (local, _) => {
                self.local = local;
                self.polynomial(ru, zu);
            }
        }
        self.seconds += t.elapsed().as_secs_f64();
    }
}

impl PresPre<'_> {
    /// `z = nu M_p^{-1} r + alpha Q L~^{-1} Q r`, Q the Euclidean projection on mean zero and
    /// L~^{-1} the V-cycle on the Neumann Laplacian (or its direct solve, `exact_pressure`),
    /// pinned at vertex 0 of its coarsest level.
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let t = Instant::now();
        let n1 = r.len();
        let mean = if self.project {
            r.iter().sum::<f64>() / n1 as f64
        } else {
            0.0
        };
        self.pt1
            .iter_mut()
            .zip(r)
            .for_each(|(t, ri)| *t = ri - mean);
        let lp = &mut *self.lp;
        let (pt1, pt2, pt3) = (&*self.pt1, &mut *self.pt2, &mut *self.pt3);
        match self.mp.as_deref_mut() {
            Some(mp) => {
                rayon::join(|| mp.apply(r, pt3), || lp.apply(pt1, pt2));
            }
            None => {
                pt3.iter_mut()
                    .zip(r.iter().zip(self.pmass))
                    .for_each(|(z, (ri, m))| *z = ri / m);
                lp.apply(pt1, pt2);
            }
        }
        let m2 = if self.project {
            pt2.iter().sum::<f64>() / n1 as f64
        } else {
            0.0
        };
        let (nu, alpha) = (self.scale * self.nu, self.scale * self.alpha);
        z.iter_mut()
            .zip(pt3.iter().zip(pt2.iter()))
            .for_each(|(zi, (a, b))| *zi = nu * a + alpha * (b - m2));
        self.seconds += t.elapsed().as_secs_f64();
    }
}

impl Preconditioner for BlockPre<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let n = 3 * self.v.inv_diag.len();
        let (ru, rp) = r.split_at(n);
        let (zu, zp) = z.split_at_mut(n);
        let (v, p) = (&mut self.v, &mut self.p);
        rayon::join(|| v.apply(ru, zu), || p.apply(rp, zp));
    }
}

impl Stokes {
    /// `rhs = [F - A~ u - B^T p (walls: 0); -B u (mean removed)]` for the current `work.u`, `p`;
    /// returns `(||F_free||, ||A~ u||_free, ||B^T p||_free)` (Euclidean) for the momentum
    /// residual's yardstick.
    fn block_residual(&mut self, p: &[f64]) -> (f64, f64, f64) {
        let n2 = self.n2;
        let n = 3 * n2;
        let bw = self.block.as_mut().expect("block work");
        let (ru, rp) = bw.rhs.split_at_mut(n);
        let (u, f, t) = (&self.work.u, &self.work.f, &mut self.work.rhs);
        if std::mem::take(&mut self.au_in_rhs) {
            // The same product, already made by `energy_scale` for the same u.
            par_copy(ru, t);
        } else {
            Block3(&self.a_raw).apply(u, ru);
            if let Some(r) = self.velocity.rigid.as_ref() {
                r.apply_add(u, ru);
            }
        }
        par_fill(t, 0.0);
        bt3_add(&self.bt, p, t);
        // ru = f - A u - B^T p off the walls, with the three terms' squared norms: in
        // the linear algebra's RED_BLOCKS fixed blocks (each summed in order, then the blocks
        // in order), so the norms do not depend on the thread count.
        // One fused pass: the norms are read off the same entries the residual is formed from.
        let fixed = &self.fixed;
        let chunk = n.div_ceil(RED_BLOCKS).max(1);
        let mut part = [[0.0f64; 3]; RED_BLOCKS];
        let (f, t) = (&f[..], &t[..]);
        part.par_iter_mut()
            .zip(ru.par_chunks_mut(chunk))
            .enumerate()
            .for_each(|(b, (s, rb))| {
                let o = b * chunk;
                for (j, r) in rb.iter_mut().enumerate() {
                    let k = o + j;
                    if fixed[k % n2] {
                        *r = 0.0;
                        continue;
                    }
                    s[0] += f[k] * f[k];
                    s[1] += *r * *r;
                    s[2] += t[k] * t[k];
                    *r = f[k] - *r - t[k];
                }
            });
        let (mut nf, mut na, mut nb) = (0.0, 0.0, 0.0);
        for s in &part {
            nf += s[0];
            na += s[1];
            nb += s[2];
        }
        b3_apply(&self.b, u, rp);
        let total: f64 = rp.iter().sum();
        bw.flux = -total;
        let mean = if self.open { 0.0 } else { total / self.volume };
        rp.iter_mut()
            .zip(&self.pmass)
            .for_each(|(r, m)| *r = -(*r - mean * m));
        (nf.sqrt(), na.sqrt(), nb.sqrt())
    }

    /// The saddle-point operator and the block preconditioner on the current rigid operator and
    /// Chebyshev interval `[lo, hi]`, with the right-hand side, correction and MINRES work.
    fn minres_parts(&mut self, lo: f64, hi: f64) -> MinresParts<'_> {
        let vel = VelOp {
            a: &self.velocity.a,
            rigid: self.velocity.rigid.as_ref(),
        };
        let BlockWork {
            ws,
            rhs,
            x,
            cd,
            cr,
            pt1,
            pt2,
            pt3,
            lr,
            lz,
            cheb,
            ..
        } = self.block.as_mut().expect("block work");
        let (mp, lp) = match self.lp_mg.as_mut() {
            Some(m) => (None, m),
            None => (
                self.mp.as_mut(),
                self.lp.as_mut().expect("exact_pressure factorises L_p"),
            ),
        };
        MinresParts {
            op: SaddleOp {
                vel,
                b: &self.b,
                bt: &self.bt,
            },
            pre: BlockPre {
                v: VelPre {
                    vel,
                    inv_diag: &self.velocity.inv_diag,
                    degree: self.opts.cheb_degree,
                    theta: 0.5 * (hi + lo),
                    delta: 0.5 * (hi - lo),
                    cd,
                    cr,
                    seconds: 0.0,
                    block_seconds: 0.0,
                    passes: 0,
                    local: Some(&mut self.local),
                    symmetric: self.opts.method != super::StokesMethod::Gmres,
                    lr,
                    lz,
                    compact: self.velocity.compact.as_ref(),
                    cheb,
                },
                p: PresPre {
                    mp,
                    project: !self.open,
                    pmass: &self.pmass,
                    lp,
                    nu: self.nu,
                    alpha: self.alpha,
                    pt1,
                    pt2,
                    pt3,
                    scale: if self.opts.method == super::StokesMethod::Gmres {
                        self.opts.gmres_pressure_scale
                    } else {
                        1.0
                    },
                    seconds: 0.0,
                },
            },
            rhs,
            x,
            ws,
        }
    }

    /// The Chebyshev interval of the velocity polynomial: kept, or estimated (Lanczos) for
    /// the current rigid operator; allocates the block work at the first solve.
    fn ensure_interval(&mut self) -> (f64, f64) {
        let (n1, n2) = (self.n1, self.n2);
        let n = 3 * n2;
        if self.block.is_none() {
            self.block = Some(BlockWork::new(n2, n1));
        }
        let opts = self.opts.clone();
        // Chebyshev interval (re-estimated whenever the rigid operator changed).
        if self.block.as_ref().unwrap().interval.is_none() {
            let bw = self.block.as_mut().unwrap();
            let op = VelOp {
                a: &self.velocity.a,
                rigid: self.velocity.rigid.as_ref(),
            };
            let BlockWork {
                cd, cr, ct, x, sq, ..
            } = bw;
            let hi = lanczos_max(
                &op,
                &self.velocity.inv_diag,
                opts.eig_iters,
                sq,
                cd,
                cr,
                ct,
                &mut x[..n],
            );
            let top = 1.1 * hi;
            bw.interval = Some((top / opts.cheb_ratio, top));
            bw.kept_interval = false;
        }
        self.block.as_ref().unwrap().interval.unwrap()
    }

    /// The end of a block solve: the momentum residual of the last true residual (`norms` from
    /// [`Stokes::block_residual`]), the pressure's mass-weighted mean removed, the divergence.
    #[allow(clippy::too_many_arguments)]
    fn finish_block(
        &mut self,
        p: &mut [f64],
        norms: (f64, f64, f64),
        outer_iterations: usize,
        passes: usize,
        residual: f64,
        restarts: usize,
        seconds: [f64; 3],
        t0: Instant,
    ) -> StokesInfo {
        let n = 3 * self.n2;
        let (nf, na, nb) = norms;
        let bw = self.block.as_ref().unwrap();
        let ru = &bw.rhs[..n];
        let balance = nf + na + nb;
        let momentum = if balance > 0.0 {
            dot_chunked(ru, ru).sqrt() / balance
        } else {
            0.0
        };
        self.remove_pressure_mean(p);
        let (flux, divergence) = if self.opts.report_divergence {
            (self.divergence_residual(), self.relative_divergence())
        } else {
            // Sum of B u from the last true residual.
            (self.block.as_ref().unwrap().flux, f64::NAN)
        };
        StokesInfo {
            outer_iterations,
            inner_iterations: passes,
            residual,
            seconds: t0.elapsed().as_secs_f64(),
            divergence,
            boundary_flux: flux,
            momentum_residual: momentum,
            restarts,
            inner_seconds: seconds[0],
            pressure_seconds: seconds[1],
            block_seconds: seconds[2],
        }
    }

    /// The GMRES path of [`Stokes::solve`] (`StokesMethod::Gmres`, [`gmres`] module): as
    /// [`Stokes::solve_minres`], a kept Chebyshev interval that fails is re-estimated once.
    pub(super) fn solve_gmres(
        &mut self,
        p: &mut [f64],
        scale: f64,
        t0: Instant,
    ) -> Result<StokesInfo, StokesError> {
        self.with_interval_retry(p, scale, t0, Stokes::solve_gmres_once, |e| {
            e.phase != StokesPhase::Setup
        })
    }

    /// `once`, and if it fails as `retry` says with a Chebyshev interval kept from an earlier
    /// operator, `once` again with the interval re-estimated.
    fn with_interval_retry(
        &mut self,
        p: &mut [f64],
        scale: f64,
        t0: Instant,
        once: fn(&mut Stokes, &mut [f64], f64, Instant) -> Result<StokesInfo, StokesError>,
        retry: impl Fn(&StokesError) -> bool,
    ) -> Result<StokesInfo, StokesError> {
        let kept = self.block.as_ref().is_some_and(|b| b.kept_interval);
        match once(self, p, scale, t0) {
            Err(e) if kept && retry(&e) => {
                let bw = self.block.as_mut().expect("made by the first try");
                bw.interval = None;
                bw.kept_interval = false;
                once(self, p, scale, t0)
            }
            r => r,
        }
    }

    /// `u += x_u`, `p += x_p` (the block work's correction).
    fn add_correction(&mut self, p: &mut [f64]) {
        let n = 3 * self.n2;
        let (xu, xp) = self.block.as_ref().unwrap().x.split_at(n);
        self.work
            .u
            .par_iter_mut()
            .zip(xu.par_iter())
            .for_each(|(ui, di)| *ui += di);
        p.iter_mut().zip(xp).for_each(|(pi, di)| *pi += di);
    }

    fn solve_gmres_once(
        &mut self,
        p: &mut [f64],
        scale: f64,
        t0: Instant,
    ) -> Result<StokesInfo, StokesError> {
        let n = 3 * self.n2;
        let (lo, hi) = self.ensure_interval();
        let opts = self.opts.clone();
        let mut gw = match self.block.as_mut().unwrap().gm.take() {
            Some(g) => g,
            None => gmres::GmresWork::new(self.n2, self.n1, opts.gmres_restart),
        };
        // Half rtol: the W norm weighs smooth velocity residuals less than MINRES's
        // preconditioner norm does. At the same rtol the manufactured solution's pressure came
        // out up to 1.7x less accurate than MINRES's; at half rtol it is as accurate
        // (`minres_and_gmres_agree_with_uzawa_and_warm_start_for_free`).
        let atol = GMRES_TOL_FACTOR * opts.rtol * scale;
        let mut iterations = 0usize;
        let mut restarts = 0usize;
        let mut seconds = [0.0; 3];
        let mut passes = 0usize;
        self.block_residual(p);
        let result = loop {
            let MinresParts {
                op,
                mut pre,
                rhs,
                x,
                ..
            } = self.minres_parts(lo, hi);
            let cycle = gmres::gmres_cycle(
                &op,
                &mut pre,
                rhs,
                x,
                &mut gw,
                atol,
                opts.max_outer.saturating_sub(iterations),
            );
            seconds[0] += pre.v.seconds;
            seconds[1] += pre.p.seconds;
            seconds[2] += pre.v.block_seconds;
            passes += pre.v.passes;
            let cycle = match cycle {
                Ok(c) => c,
                Err(GmresError::NotFinite { iteration: it }) => {
                    break Err(err(
                        StokesPhase::OuterCg,
                        iterations + it,
                        f64::NAN,
                        "GMRES produced a non-finite value".into(),
                    ))
                }
                Err(GmresError::Indefinite { iteration: it }) => {
                    break Err(err(
                        StokesPhase::PressurePreconditioner,
                        iterations + it,
                        f64::NAN,
                        "the pressure preconditioner is not positive definite".into(),
                    ))
                }
                Err(GmresError::NoConvergence { .. }) => {
                    unreachable!("a GMRES cycle ends at its iteration limit without an error")
                }
            };
            iterations += cycle.iterations;
            self.add_correction(p);
            // The true residual in the W norm (its pressure part needs the pressure block only).
            let norms = self.block_residual(p);
            let MinresParts {
                mut pre, rhs, x, ..
            } = self.minres_parts(lo, hi);
            pre.p.apply(&rhs[n..], &mut x[n..]);
            seconds[1] += pre.p.seconds;
            let r2 = gmres::wdot_u(&rhs[..n], &rhs[..n], pre.v.inv_diag)
                + dot_chunked(&rhs[n..], &x[n..]);
            let r = r2.max(0.0).sqrt() / scale;
            if r <= 2.0 * GMRES_TOL_FACTOR * opts.rtol {
                break Ok((norms, r));
            }
            if iterations >= opts.max_outer {
                break Err(err(
                    StokesPhase::OuterCg,
                    iterations,
                    r,
                    format!(
                        "GMRES did not converge in max_outer = {} iterations",
                        opts.max_outer
                    ),
                ));
            }
            if cycle.residual <= atol {
                // Converged by the recurrence, not in truth: rounding; restart from the truth.
                restarts += 1;
                if restarts > 3 {
                    break Err(err(
                        StokesPhase::OuterCg,
                        iterations,
                        r,
                        format!(
                            "the true residual stays above rtol = {:.1e} after {restarts} GMRES restarts",
                            opts.rtol
                        ),
                    ));
                }
            }
        };
        self.block.as_mut().unwrap().gm = Some(gw);
        let (norms, residual) = result?;
        Ok(self.finish_block(
            p, norms, iterations, passes, residual, restarts, seconds, t0,
        ))
    }

    /// The MINRES path of [`Stokes::solve`]; `work.u`, `work.f` hold the initial guess and load.
    /// With a Chebyshev interval kept from an earlier operator ([`Stokes::set_chebyshev_interval`])
    /// a preconditioner found not positive definite (the interval too short for the new
    /// operator) is re-estimated and the solve continued once.
    pub(super) fn solve_minres(
        &mut self,
        p: &mut [f64],
        scale: f64,
        t0: Instant,
    ) -> Result<StokesInfo, StokesError> {
        self.with_interval_retry(p, scale, t0, Stokes::solve_minres_once, |e| {
            e.phase == StokesPhase::PressurePreconditioner
        })
    }

    fn solve_minres_once(
        &mut self,
        p: &mut [f64],
        scale: f64,
        t0: Instant,
    ) -> Result<StokesInfo, StokesError> {
        let (lo, hi) = self.ensure_interval();
        let opts = self.opts.clone();
        let mut iterations = 0usize;
        let mut restarts = 0usize;
        let mut vel_seconds = 0.0;
        let mut pressure_seconds = 0.0;
        let mut block_seconds = 0.0;
        let mut passes = 0usize;
        let atol = opts.rtol * scale;
        // The residual of the initial guess; after each MINRES run it is recomputed (the true
        // residual) and, if a restart is needed, is the next run's right-hand side.
        self.block_residual(p);
        let mut norms;
        let residual = loop {
            let prm = MinresParams {
                rtol: 0.0,
                atol,
                max_iter: opts.max_outer.saturating_sub(iterations),
            };
            let MinresParts {
                op,
                mut pre,
                rhs,
                x,
                ws,
            } = self.minres_parts(lo, hi);
            x.fill(0.0);
            let res = minres(&op, &mut pre, rhs, x, &prm, ws);
            vel_seconds += pre.v.seconds;
            pressure_seconds += pre.p.seconds;
            block_seconds += pre.v.block_seconds;
            passes += pre.v.passes;
            let info = res.map_err(|e| match e {
                MinresError::NoConvergence {
                    iterations: it,
                    residual: r,
                } => err(
                    StokesPhase::OuterCg,
                    iterations + it,
                    r,
                    format!(
                        "MINRES did not converge in max_outer = {} iterations",
                        opts.max_outer
                    ),
                ),
                MinresError::NotFinite { iteration } => err(
                    StokesPhase::OuterCg,
                    iterations + iteration,
                    f64::NAN,
                    "MINRES produced a non-finite value".into(),
                ),
                MinresError::IndefinitePreconditioner { iteration } => err(
                    StokesPhase::PressurePreconditioner,
                    iterations + iteration,
                    f64::NAN,
                    "the block preconditioner is not positive definite (Chebyshev interval?)"
                        .into(),
                ),
            })?;
            iterations += info.iterations;
            // Apply the correction.
            self.add_correction(p);
            // True residual in the preconditioner's norm.
            norms = self.block_residual(p);
            let MinresParts {
                mut pre, rhs, x, ..
            } = self.minres_parts(lo, hi);
            pre.apply(rhs, x);
            passes += pre.v.passes;
            let r = dot_chunked(rhs, x).max(0.0).sqrt() / scale;
            if r <= 2.0 * opts.rtol || restarts >= 3 {
                break r;
            }
            restarts += 1;
        };
        if residual > 2.0 * opts.rtol {
            return Err(err(
                StokesPhase::OuterCg,
                iterations,
                residual,
                format!(
                    "the true residual stays above rtol = {:.1e} after {restarts} MINRES restarts",
                    opts.rtol
                ),
            ));
        }
        Ok(self.finish_block(
            p,
            norms,
            iterations,
            passes,
            residual,
            restarts,
            [vel_seconds, pressure_seconds, block_seconds],
            t0,
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::flow::FlowParams;
    use crate::mesh::Mesh;
    use crate::particles::{Dlm, DlmParams, RigidBody};

    /// A Stokes solver on `n^3` cells of a 1 mm box in the time loop's regime (alpha h^2 / nu
    /// = 10) with one heavy particle of radius 0.2 mm (2.4 cells at n = 12) under the
    /// rigid-body penalty, and a load: a smooth body force plus an applied force and torque.
    fn particle_case(n: usize, particle_blocks: bool) -> (Stokes, [Vec<f64>; 3]) {
        particle_case_at(n, [0.45, 0.5, 0.55], 1500.0, particle_blocks)
    }

    /// The same with the particle's centre at `at` (fractions of the box) and density `rho_p`.
    fn particle_case_at(
        n: usize,
        at: [f64; 3],
        rho_p: f64,
        particle_blocks: bool,
    ) -> (Stokes, [Vec<f64>; 3]) {
        let l = 1e-3;
        let (rho, eta) = (1000.0, 1e-3);
        let h = l / n as f64;
        let dt = rho * h * h / (10.0 * eta);
        let mesh = Mesh::uniform([l; 3], [n; 3]);
        let mut opts = FlowParams::new(rho, eta, dt).stokes;
        // The tolerance these tests' bounds were set for (tighter than the time loop's
        // default).
        opts.rtol = 1e-6;
        opts.particle_blocks = particle_blocks;
        let mut s = Stokes::new(&mesh, rho / dt, eta, opts).unwrap();
        let bodies = [RigidBody::new(at.map(|f| f * l), 0.2 * l, rho_p)];
        let mut dlm = Dlm::new(&mesh);
        let dp = DlmParams {
            rho_l: rho,
            dt,
            rtol: 1e-10,
            max_iter: 100,
        };
        dlm.prepare(&mesh, &bodies, &dp).unwrap();
        let n2 = mesh.n_p2();
        let mut fixed = vec![false; n2];
        s.boundary_nodes().iter().for_each(|&i| fixed[i] = true);
        s.rebuild_rigid(|op| op.rebuild(&dlm, &bodies, |g| fixed[g], rho, dt, 30.0));
        let pts = mesh.p2_points();
        let mut f = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        for (c, fc) in f.iter_mut().enumerate() {
            let g: Vec<f64> = pts
                .iter()
                .map(|x| (3e3 * x[(c + 1) % 3] + c as f64).sin() * 1e3)
                .collect();
            s.mass_apply(&g, fc);
        }
        let applied = [([1e-9, -2e-9, 0.5e-9], [1e-14, 0.0, -2e-14])];
        s.rigid().unwrap().rhs_add(&bodies, &applied, &mut f);
        s.set_particle_regions(&[(bodies[0].center, bodies[0].radius)], 30.0)
            .unwrap();
        (s, f)
    }

    /// The three-vector mass product of the time loop's right-hand side is the mass matrix
    /// applied to each component (to rounding: the same products, summed in another order).
    #[test]
    fn fused_mass_product_is_the_mass_matrix_on_each_component() {
        let (s, _) = particle_case_at(8, [0.5; 3], 1000.0, true);
        let n2 = s.n2;
        let u = pseudo(3, &vec![false; 3 * n2], 3 * n2);
        let x = [
            u[..n2].to_vec(),
            u[n2..2 * n2].to_vec(),
            u[2 * n2..].to_vec(),
        ];
        let mut y = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        s.mass_apply3(&x, &mut y, 2.5);
        for c in 0..3 {
            let mut yc = vec![0.0; n2];
            s.mass_apply(&x[c], &mut yc);
            yc.iter_mut().for_each(|v| *v *= 2.5);
            let m = yc.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let e = y[c]
                .iter()
                .zip(&yc)
                .fold(0.0f64, |e, (a, b)| e.max((a - b).abs()))
                / m;
            assert!(m > 0.0 && e < 1e-14, "component {c}: {e:.2e}");
        }
    }

    fn pseudo(seed: u64, fixed: &[bool], n: usize) -> Vec<f64> {
        let mut lcg = crate::linalg::Lcg::new(seed);
        (0..n)
            .map(|i| {
                let u = lcg.uniform();
                if fixed[i % fixed.len()] {
                    0.0
                } else {
                    u - 0.5
                }
            })
            .collect()
    }

    /// The fused single-precision polynomial is the f64 Chebyshev iteration on the rounded
    /// matrix: with entries that are already f32 numbers, both give the same `z` to rounding
    /// (the rigid operator's part folded in after each sweep included), for every degree; on
    /// the f64 matrix they differ by the rounding of the entries only.
    #[test]
    fn the_fused_polynomial_is_the_chebyshev_iteration_on_the_rounded_matrix() {
        let (s, _) = particle_case(10, true);
        let n2 = s.n2;
        let rigid = s.velocity.rigid.as_ref();
        assert!(rigid.is_some());
        let mut a32 = s.velocity.a.clone();
        a32.vals.iter_mut().for_each(|v| *v = *v as f32 as f64);
        let inv = &s.velocity.inv_diag;
        let r = pseudo(3, &s.fixed, 3 * n2);
        let (mut cd, mut cr) = (vec![0.0; 3 * n2], vec![0.0; 3 * n2]);
        let mut cheb = super::super::pass::ChebWork::default();
        let (theta, delta) = (0.55, 0.45);
        let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
        // The exact check is the rounded matrix (1e-13). On the f64 matrix the entries differ
        // by up to 2^-24 = 6e-8 relative; measured 3-5e-8 for degrees 2-5. The bound 1e-6
        // allows that rounding an amplification of 16, and still catches any error of the
        // fused update or the rigid fold, which would be of order one.
        for (a, tol) in [(&a32, 1e-13), (&s.velocity.a, 1e-6)] {
            let compact = super::super::pass::Compact::new(a).unwrap();
            for degree in 1..=5 {
                let vel = VelOp { a, rigid };
                let mut want = vec![0.0; 3 * n2];
                chebyshev(
                    &vel, inv, degree, theta, delta, &mut cd, &mut cr, &r, &mut want,
                );
                let mut got = vec![0.0; 3 * n2];
                super::super::pass::chebyshev_compact(
                    &compact, rigid, inv, degree, theta, delta, &mut cd, &mut cheb, &r, &mut got,
                );
                let diff: Vec<f64> = got.iter().zip(&want).map(|(a, b)| a - b).collect();
                let rel = norm(&diff) / norm(&want);
                println!("degree {degree}: relative difference {rel:.2e} (tolerance {tol:e})");
                assert!(rel <= tol, "degree {degree}: {rel:e}");
            }
        }
        // The rigid part's work vector is left zero for the next call.
        let mut again = vec![0.0; 3 * n2];
        let compact = super::super::pass::Compact::new(&a32).unwrap();
        super::super::pass::chebyshev_compact(
            &compact, rigid, inv, 4, theta, delta, &mut cd, &mut cheb, &r, &mut again,
        );
        let mut first = vec![0.0; 3 * n2];
        let mut fresh = super::super::pass::ChebWork::default();
        super::super::pass::chebyshev_compact(
            &compact, rigid, inv, 4, theta, delta, &mut cd, &mut fresh, &r, &mut first,
        );
        assert_eq!(again, first);
    }

    /// A block correction on the residual of a vector living on the block recovers that
    /// vector and leaves no residual anywhere: the block solve (sparse Cholesky + Woodbury for the rigid
    /// part) inverts the operator restricted to the block, and the residual update is exact.
    #[test]
    fn a_particle_block_inverts_the_operator_on_its_nodes() {
        let (s, _) = particle_case(12, true);
        let mut s = s;
        assert!(!s.local.is_empty());
        let n2 = s.n2;
        let vel = VelOp {
            a: &s.velocity.a,
            rigid: s.velocity.rigid.as_ref(),
        };
        // y: random on the block's nodes, zero elsewhere.
        let mut on_block = vec![false; n2];
        for g in s.local.block_nodes(0) {
            on_block[*g as usize] = true;
        }
        let count = on_block.iter().filter(|&&b| b).count();
        assert!(count > 200, "{count} block nodes");
        let mut y = pseudo(7, &s.fixed, 3 * n2);
        for (i, v) in y.iter_mut().enumerate() {
            if !on_block[i % n2] {
                *v = 0.0;
            }
        }
        let mut r = vec![0.0; 3 * n2];
        vel.apply(&y, &mut r);
        let r0 = r.iter().map(|v| v * v).sum::<f64>().sqrt();
        let mut z = vec![0.0; 3 * n2];
        let a = &s.velocity.a;
        let rigid = s.velocity.rigid.as_ref().unwrap();
        s.local.correct(a, rigid, &mut z, &mut r, true);
        let ymax = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let err = z
            .iter()
            .zip(&y)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        let rres = r.iter().map(|v| v * v).sum::<f64>().sqrt();
        println!(
            "block nodes {count}: max |z - y| / max |y| = {:.2e}, residual {:.2e}",
            err / ymax,
            rres / r0
        );
        assert!(err <= 1e-9 * ymax, "{err:e}");
        assert!(rres <= 1e-9 * r0, "{rres:e}");
    }

    /// The preconditioner with particle blocks is symmetric and positive definite (MINRES
    /// needs both): <x, P y> = <y, P x> and <x, P x> > 0 for random vectors.
    #[test]
    fn the_preconditioner_with_particle_blocks_is_symmetric_positive_definite() {
        let (mut s, f) = particle_case(12, true);
        // MINRES's form (GMRES's puts the blocks after the polynomial only).
        s.opts.method = super::super::StokesMethod::Minres;
        let n2 = s.n2;
        let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        let mut p = vec![0.0; s.n1];
        s.solve(&f, &mut u, &mut p).unwrap();
        let (lo, hi) = s.block.as_ref().unwrap().interval.unwrap();
        let n = 3 * n2 + s.n1;
        let fixed3: Vec<bool> = (0..n)
            .map(|i| if i < 3 * n2 { s.fixed[i % n2] } else { false })
            .collect();
        let parts = s.minres_parts(lo, hi);
        let mut pre = parts.pre;
        for seeds in [(1, 2), (3, 4), (5, 6)] {
            let x = pseudo(seeds.0, &fixed3, n);
            let y = pseudo(seeds.1, &fixed3, n);
            let (mut px, mut py) = (vec![0.0; n], vec![0.0; n]);
            pre.apply(&x, &mut px);
            pre.apply(&y, &mut py);
            let xpy: f64 = x.iter().zip(&py).map(|(a, b)| a * b).sum();
            let ypx: f64 = y.iter().zip(&px).map(|(a, b)| a * b).sum();
            let xpx: f64 = x.iter().zip(&px).map(|(a, b)| a * b).sum();
            println!("<x,Py> {xpy:e} <y,Px> {ypx:e} <x,Px> {xpx:e}");
            assert!((xpy - ypx).abs() <= 1e-10 * xpy.abs().max(ypx.abs()));
            assert!(xpx > 0.0);
        }
    }

    /// With and without the particle blocks MINRES reaches the same solution (to its
    /// tolerance); the blocks take fewer iterations.
    #[test]
    fn particle_blocks_change_the_iterations_not_the_solution() {
        let mut sols = Vec::new();
        for blocks in [false, true] {
            let (mut s, f) = particle_case(12, blocks);
            // MINRES, for which the blocks were made: GMRES's iterations barely change with
            // them (39 without, 36 with in this case).
            s.opts.method = super::super::StokesMethod::Minres;
            let n2 = s.n2;
            let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
            let mut p = vec![0.0; s.n1];
            let info = s.solve(&f, &mut u, &mut p).unwrap();
            println!("particle blocks {blocks}: {info:?}");
            sols.push((u, info.outer_iterations));
        }
        let rel = relative_difference(&sols[0].0, &sols[1].0);
        println!("max |du| / max |u| = {rel:.2e}");
        assert!(rel <= 1e-4, "{rel:e}");
        assert!(
            (sols[1].1 as f64) < 0.9 * sols[0].1 as f64,
            "iterations without / with blocks: {} / {}",
            sols[0].1,
            sols[1].1
        );
    }

    /// GMRES with the block-triangular preconditioner and MINRES with the block-diagonal one
    /// solve the same system: with a particle (rigid operator and particle blocks), tightly,
    /// both give the same velocity and pressure; GMRES in fewer iterations, and its
    /// recurrence's residual is the true one (no restart).
    #[test]
    fn gmres_and_minres_give_the_same_solution_with_a_particle() {
        let sols: Vec<_> = [
            super::super::StokesMethod::Minres,
            super::super::StokesMethod::Gmres,
        ]
        .into_iter()
        .map(|method| {
            let (u, p, info) = tight_particle_solve(
                method,
                40,
                super::super::StokesOptions::default().gmres_pressure_scale,
            );
            assert_eq!(info.restarts, 0, "{method:?}");
            (u, p, info.outer_iterations)
        })
        .collect();
        let du = relative_difference(&sols[0].0, &sols[1].0);
        let pmax = sols[0].1.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let dp = sols[0]
            .1
            .iter()
            .zip(&sols[1].1)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
            / pmax;
        println!(
            "max |du| / max |u| = {du:.2e}, max |dp| / max |p| = {dp:.2e}, iterations {} / {}",
            sols[0].2, sols[1].2
        );
        assert!(du <= 1e-6 && dp <= 1e-4, "{du:e} {dp:e}");
        assert!(
            sols[1].2 < sols[0].2,
            "GMRES {} MINRES {}",
            sols[1].2,
            sols[0].2
        );
    }

    /// The pressure block scaled by 2 (the default) and unscaled: the same solution, and the
    /// scaled block in fewer GMRES iterations (the eigenvalues of `S Ŝ^{-1}` in `(c, 1]`,
    /// `gmres` module documentation).
    #[test]
    fn the_scaled_pressure_block_takes_fewer_gmres_iterations() {
        let sols: Vec<_> = [1.0, 2.0]
            .into_iter()
            .map(|scale| {
                let (u, _, info) =
                    tight_particle_solve(super::super::StokesMethod::Gmres, 40, scale);
                (u, info.outer_iterations)
            })
            .collect();
        let rel = relative_difference(&sols[0].0, &sols[1].0);
        assert!(rel <= 1e-6, "{rel:e}");
        assert!(sols[1].1 < sols[0].1, "{} {}", sols[0].1, sols[1].1);
    }

    /// The bound behind the pressure scale (`gmres` module documentation): the Cahouet-Chabard
    /// operator with the lumped P1 mass and an exact Laplacian solve (one level: the direct,
    /// pinned solve) satisfies `S <= Ŝ`, so the eigenvalues of `Ŝ^{-1} S` lie in `(0, 1]`, in
    /// the mass-dominated and in the viscous regime. The largest one by power iteration in the
    /// `S` inner product (Rayleigh quotients from below), `S p = B A^{-1} B^T p` with a CG
    /// velocity solve to 1e-13, `Ŝ^{-1}` the time loop's own pressure block: 0.868 at alpha
    /// h^2/nu = 10, 0.735 at 0.1 on 6^3 cells unscaled, twice that with the default scale 2
    /// (the small eigenvalues moved towards 1). The lower limit only guards the estimate.
    #[test]
    fn the_schur_complement_lies_below_the_cahouet_chabard_operator() {
        let n = 6;
        let l = 1e-3;
        let mesh = Mesh::uniform([l; 3], [n; 3]);
        let nu = 1e-3;
        let h = l / n as f64;
        for alpha_h2_nu in [10.0, 0.1] {
            let mut lambdas = Vec::new();
            for scale in [1.0, 2.0] {
                let alpha = alpha_h2_nu * nu / (h * h);
                let opts = super::super::StokesOptions {
                    method: super::super::StokesMethod::Gmres,
                    gmres_pressure_scale: scale,
                    ..super::super::StokesOptions::default()
                };
                let mut s = Stokes::new(&mesh, alpha, nu, opts).unwrap();
                let (n1, n2) = (s.n1, s.n2);
                assert_eq!(
                    s.lp_mg.as_ref().unwrap().levels().len(),
                    1,
                    "an exact solve"
                );
                let cg = crate::linalg::cg::CgParams {
                    rtol: 1e-13,
                    atol: 0.0,
                    max_iter: 5000,
                    ..crate::linalg::cg::CgParams::default()
                };
                let (lo, hi) = s.ensure_interval();
                let mut p: Vec<f64> = (0..n1).map(|i| pseudo_random(i) - 0.5).collect();
                let (mut w, mut x) = (vec![0.0; 3 * n2], vec![0.0; 3 * n2]);
                let (mut q, mut z) = (vec![0.0; n1], vec![0.0; n1]);
                let mut lambda = 0.0f64;
                for _ in 0..60 {
                    // q = S p, z = Ŝ^{-1} q.
                    w.fill(0.0);
                    bt3_add(&s.bt, &p, &mut w);
                    x.fill(0.0);
                    s.velocity.solve(&w, &mut x, &cg).unwrap();
                    b3_apply(&s.b, &x, &mut q);
                    s.minres_parts(lo, hi).pre.p.apply(&q, &mut z);
                    let pq: f64 = p.iter().zip(&q).map(|(a, b)| a * b).sum();
                    let qz: f64 = q.iter().zip(&z).map(|(a, b)| a * b).sum();
                    lambda = lambda.max(qz / pq);
                    let norm = z.iter().map(|v| v * v).sum::<f64>().sqrt();
                    p.iter_mut().zip(&z).for_each(|(a, b)| *a = b / norm);
                }
                println!(
                    "alpha h^2/nu = {alpha_h2_nu}, scale {scale}: lambda_max(Ŝ^-1 S) >= {lambda:.6}"
                );
                lambdas.push(lambda);
            }
            assert!(lambdas[0] <= 1.0 + 1e-9, "{alpha_h2_nu}: {lambdas:?}");
            assert!(lambdas[0] >= 0.5, "{alpha_h2_nu}: {lambdas:?}");
            // The scale multiplies the operator the time loop uses.
            assert!((lambdas[1] / lambdas[0] - 2.0).abs() <= 1e-6, "{lambdas:?}");
        }
    }

    /// `max |a - b| / max |a|` over the three components.
    fn relative_difference(a: &[Vec<f64>; 3], b: &[Vec<f64>; 3]) -> f64 {
        let umax = a.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
        let du = (0..3)
            .flat_map(|c| a[c].iter().zip(&b[c]).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        du / umax
    }

    /// The particle case solved from zero to rtol 1e-9 by `method` (GMRES restarting after
    /// `restart` iterations, its pressure block times `pressure_scale`).
    fn tight_particle_solve(
        method: super::super::StokesMethod,
        restart: usize,
        pressure_scale: f64,
    ) -> ([Vec<f64>; 3], Vec<f64>, StokesInfo) {
        let (mut s, f) = particle_case(12, true);
        s.opts.method = method;
        s.opts.rtol = 1e-9;
        s.opts.gmres_restart = restart;
        s.opts.gmres_pressure_scale = pressure_scale;
        let n2 = s.n2;
        let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        let mut p = vec![0.0; s.n1];
        let info = s.solve(&f, &mut u, &mut p).unwrap();
        println!("{method:?}, restart {restart}, pressure scale {pressure_scale}: {info:?}");
        (u, p, info)
    }

    /// The whole GMRES solve with a particle (its parallel fills, copies, Gram-Schmidt sweeps
    /// and the true residual's blocked norms) gives the same bits on one and on three threads:
    /// the solution, the iterations and the reported momentum residual.
    #[test]
    fn the_gmres_solve_is_bit_identical_on_one_and_three_threads() {
        let solve = |threads| {
            crate::linalg::on_threads(threads, || {
                tight_particle_solve(
                    super::super::StokesMethod::Gmres,
                    40,
                    super::super::StokesOptions::default().gmres_pressure_scale,
                )
            })
        };
        let (u1, p1, i1) = solve(1);
        let (u3, p3, i3) = solve(3);
        assert!(u1.iter().zip(&u3).all(|(a, b)| a == b), "velocity differs");
        assert!(p1 == p3, "pressure differs");
        assert_eq!(i1.outer_iterations, i3.outer_iterations);
        assert_eq!(
            i1.momentum_residual.to_bits(),
            i3.momentum_residual.to_bits()
        );
        assert!(i1.momentum_residual > 0.0 && i1.momentum_residual.is_finite());
    }

    /// A GMRES solve longer than its restart length restarts and still converges to the
    /// solution of the unrestarted one.
    #[test]
    fn restarted_gmres_converges_to_the_same_solution() {
        let sols: Vec<_> = [40, 3]
            .into_iter()
            .map(|restart| {
                let (u, _, info) = tight_particle_solve(
                    super::super::StokesMethod::Gmres,
                    restart,
                    super::super::StokesOptions::default().gmres_pressure_scale,
                );
                assert!(info.residual <= 2e-9, "{info:?}");
                (u, info.outer_iterations)
            })
            .collect();
        assert!(
            sols[1].1 > 3 && sols[1].1 > sols[0].1,
            "{} {}",
            sols[0].1,
            sols[1].1
        );
        let rel = relative_difference(&sols[0].0, &sols[1].0);
        assert!(rel <= 1e-6, "{rel:e}");
    }

    /// `x` mirrored in `axis` (x_k -> L - x_k, u_k -> -u_k; the pressure part, if any, moved).
    fn mirror(mesh: &Mesh, axis: usize, x: &[f64]) -> Vec<f64> {
        let (n2, d, d1) = (mesh.n_p2(), mesh.p2_dims(), mesh.p1_dims());
        let mut y = vec![0.0; x.len()];
        for g in 0..n2 {
            let mut c = mesh.p2_coords(g);
            c[axis] = d[axis] - 1 - c[axis];
            let m = mesh.p2_index(c);
            for k in 0..3 {
                let sign = if k == axis { -1.0 } else { 1.0 };
                y[k * n2 + m] = sign * x[k * n2 + g];
            }
        }
        for v in 0..x.len() - 3 * n2 {
            let mut c = [v % d1[0], (v / d1[0]) % d1[1], v / (d1[0] * d1[1])];
            c[axis] = d1[axis] - 1 - c[axis];
            y[3 * n2 + mesh.p1_index(c)] = x[3 * n2 + v];
        }
        y
    }

    /// Largest difference of `mirror(f(x))` and `f(mirror(x))`, relative to max |f(x)|.
    fn equivariance(
        mesh: &Mesh,
        axis: usize,
        x: &[f64],
        mut f: impl FnMut(&[f64]) -> Vec<f64>,
    ) -> f64 {
        let fx = f(x);
        let fmx = f(&mirror(mesh, axis, x));
        let scale = fx.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mfx = mirror(mesh, axis, &fx);
        mfx.iter()
            .zip(&fmx)
            .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()))
            / scale
    }

    /// For a particle centred on the mesh's three mirror planes, the operator, the particle
    /// blocks and the whole MINRES preconditioner map a mirror image to the mirror image, to
    /// rounding.
    #[test]
    fn particle_blocks_are_mirror_equivariant() {
        let (mut s, f) = particle_case_at(12, [0.5; 3], 1000.0, true);
        let mesh = s.mesh.clone();
        let (n2, n1) = (s.n2, s.n1);
        let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
        let mut p = vec![0.0; n1];
        s.solve(&f, &mut u, &mut p).unwrap();
        let (lo, hi) = s.block.as_ref().unwrap().interval.unwrap();
        let n = 3 * n2 + n1;
        let fixed3: Vec<bool> = (0..n).map(|i| i < 3 * n2 && s.fixed[i % n2]).collect();
        let x = pseudo(11, &fixed3, n);
        for axis in 0..3 {
            let a = &s.velocity.a;
            let rigid = s.velocity.rigid.as_ref().unwrap();
            let vel = VelOp {
                a,
                rigid: Some(rigid),
            };
            let xu = &x[..3 * n2];
            let op = equivariance(&mesh, axis, xu, |x| {
                let mut y = vec![0.0; 3 * n2];
                vel.apply(x, &mut y);
                y
            });
            let blocks = equivariance(&mesh, axis, xu, |x| {
                let (mut z, mut r) = (vec![0.0; 3 * n2], x.to_vec());
                s.local.correct(a, rigid, &mut z, &mut r, true);
                z
            });
            let parts = s.minres_parts(lo, hi);
            let mut pre = parts.pre;
            let whole = equivariance(&mesh, axis, &x, |x| {
                let mut z = vec![0.0; n];
                pre.apply(x, &mut z);
                z
            });
            println!(
                "axis {axis}: operator {op:.2e}, blocks {blocks:.2e}, preconditioner {whole:.2e}"
            );
            // The pressure V-cycle has its own rounding asymmetry, about 1e-13.
            assert!(op <= 1e-13 && blocks <= 1e-13 && whole <= 1e-11);
        }
    }
}
