//! GMRES on the whole saddle point with the block upper-triangular preconditioner
//!
//! ```text
//!   P = [ Â   B^T ]     P^{-1} r:   z_p = -Ŝ^{-1} r_p,   z_u = Â^{-1} (r_u - B^T z_p)
//!       [ 0   -Ŝ  ]
//! ```
//!
//! with `Â^{-1}` and `Ŝ^{-1}` the velocity and pressure blocks of the MINRES preconditioner
//! (the module above: the Chebyshev polynomial followed by the particle blocks, which MINRES
//! also puts before it for symmetry; Cahouet-Chabard). With
//! exact blocks `K P^{-1} = [I 0; B A^{-1} I]`: one eigenvalue, 1, and GMRES would finish in
//! two iterations. With the approximate blocks the eigenvalues of `K P^{-1}` cluster where
//! those of `A Â^{-1}` and of `S Ŝ^{-1}` lie, all on one side of zero (Elman, Silvester &
//! Wathen, Finite Elements and Fast Iterative Solvers, 2nd ed., sections 4.2 and 9.2), where
//! MINRES with the block-diagonal preconditioner sees two clusters, one on each side: measured
//! in the time loop, 9-10 GMRES iterations a step against 18 MINRES iterations for the same
//! tolerance (docs/BENCHMARKS.md). The price: `K P^{-1}` is not symmetric, so the Krylov basis
//! is kept (restarted GMRES, `StokesOptions::gmres_restart` vectors), and the two blocks run
//! one after the other instead of concurrently.
//!
//! The pressure block is the Cahouet-Chabard operator times `γ = StokesOptions::
//! gmres_pressure_scale` (2). It bounds the Schur complement from above: with `A = alpha M +
//! nu K` (plus the rigid operator, which only lowers `S`), `B (alpha M)^{-1} B^T <= L_p /
//! alpha` (the L2 projection of `grad p` onto the velocity space is no longer than `grad p`)
//! and `B (nu K)^{-1} B^T <= M_p / nu` (`||div u|| <= ||grad u||`), and the inverse of a Schur
//! complement is superadditive in `A`, so `S^{-1} >= alpha L_p^{-1} + nu M_p^{-1}`; the lumped
//! `M_p` (which dominates the consistent one) keeps the bound, the V-cycle for `L_p^{-1}` and
//! the particle cells' weights make it approximate. The eigenvalues of `S Ŝ^{-1}` therefore lie
//! in about `(c, 1]`, `c` of the order of the squared inf-sup constant, below the velocity
//! block's cluster at 1 (the largest 0.87 at `alpha h^2 / nu = 10` and 0.74 at 0.1 on 6^3 cells
//! with the exact Laplacian: `the_schur_complement_lies_below_the_cahouet_chabard_operator`);
//! `γ` moves them to straddle it. Measured in the time loop: 10.3
//! GMRES iterations a step at `γ = 1`, 9.4 at 1.5, 9.2 at 2 to 3 (docs/BENCHMARKS.md,
//! coupled step). `γ` also weighs the pressure residual in the W norm below: the stopping test
//! is `sqrt(γ)` stricter on it, never looser.
//!
//! Right preconditioning: GMRES minimises the true residual `r = b - K x` in the norm
//! `<r, r>_W = r_u . D^{-1} r_u + r_p . Ŝ^{-1} r_p` (`D` the diagonal of `Ã`: the norm of the
//! load in the fluid step's yardstick `E`, `Stokes::energy_scale`; `Ŝ^{-1}` the dual norm of
//! the pressure residual that MINRES uses too). The pressure parts' `Ŝ^{-1}` images are what
//! the next preconditioner application needs anyway (`z_p = -Ŝ^{-1} v_p`), so the W-products
//! cost no extra `Ŝ^{-1}`, and it runs beside the velocity products of the Gram-Schmidt step,
//! which do not need it. The preconditioner's `B^T z_p` is reused by the operator (`K z =
//! [Ã z_u + B^T z_p; B z_u]`): one `Ã`, one `B`, one `B^T`, one `Â^{-1}` and one `Ŝ^{-1}` per
//! iteration, as MINRES. The solve stops at half the `rtol` of MINRES (`Stokes::solve_gmres`).
//!
//! The operator's velocity pass runs on the single-precision copy of `Ã` that the polynomial
//! uses (`stokes::pass::compact_pass`, f64 sums of the rounded entries): GMRES then solves a
//! system within about 1e-7 of the true one, and the end of each cycle checks the true residual
//! in f64 (`Stokes::block_residual`); a restart from it is a step of iterative refinement, so
//! tight tolerances are still reached (the unit tests solve to 1e-9). In the time loop (rtol
//! 1e-5) fig. 9's first 400 steps took 8.9 instead of 8.7 iterations a step (with the one-sided
//! particle blocks) and moved by 1.0e-10 m.
//!
//! Orthogonalisation: classical Gram-Schmidt, each basis vector read once for the products
//! (all in one sweep over node chunks, the new vector's chunk from cache) and once for the
//! update (which also forms the new norm). Repeated once only if the norm falls below 1e-4 of
//! what it was: the basis then keeps its orthogonality to about `eps / 1e-4`, far below what
//! the solve's tolerances notice (the usual criterion, `1/sqrt(2)`, "twice is enough":
//! Giraud, Langou & Rozloznik, Comput. Math. Appl. 50, 2005, keeps it at `eps` and repeated
//! the sweep in nearly every iteration of these fast-converging solves).
//!
//! Written here rather than taken from a crate: no maintained Rust crate offers GMRES over a
//! user-supplied operator, preconditioner and inner product without allocating per iteration.

use super::{b3_apply, bt3_add, BlockPre, SaddleOp};
use crate::linalg::cg::LinOp;
use crate::linalg::gmres::{self, Arnoldi, Cycle, GmresError, Hessenberg};
use crate::linalg::{dot_in_order, par_copy, par_fill};
use rayon::prelude::*;

const CHUNK: usize = 8192;

/// Work of [`gmres_cycle`], allocated once per size.
pub(in crate::stokes) struct GmresWork {
    basis: Basis,
    /// The cycle's Hessenberg matrix.
    hs: Hessenberg,
}

/// The Krylov basis of a cycle and the work of its Arnoldi steps.
struct Basis {
    /// Krylov vectors kept before a restart.
    m: usize,
    /// Arnoldi basis `[u (3 n2); p (n1)]`, `m + 1` vectors.
    v: Vec<Vec<f64>>,
    /// `Ŝ^{-1}` of each basis vector's pressure part (n1).
    s: Vec<Vec<f64>>,
    /// The velocity part of `P^{-1} v_i` (3 n2), `m` vectors.
    zu: Vec<Vec<f64>>,
    /// `B^T Ŝ^{-1} v_p` and the velocity preconditioner's input (3 n2).
    w: Vec<f64>,
    t: Vec<f64>,
    /// The Gram-Schmidt coefficients.
    c: Vec<f64>,
    /// Chunk sums of the fused Gram-Schmidt sweeps.
    part: Vec<f64>,
}

impl GmresWork {
    /// Work for restarts after `m >= 1` iterations.
    pub(in crate::stokes) fn new(n2: usize, n1: usize, m: usize) -> Self {
        let n = 3 * n2 + n1;
        let m = m.max(1);
        GmresWork {
            basis: Basis {
                m,
                v: (0..=m).map(|_| vec![0.0; n]).collect(),
                s: (0..=m).map(|_| vec![0.0; n1]).collect(),
                zu: (0..m).map(|_| vec![0.0; 3 * n2]).collect(),
                w: vec![0.0; 3 * n2],
                t: vec![0.0; 3 * n2],
                c: vec![0.0; m + 2],
                part: vec![0.0; n2.div_ceil(NODE_CHUNK) * (m + 2)],
            },
            hs: Hessenberg::new(m),
        }
    }
}

/// `sum_k a_k b_k d_(k mod d.len())` over equal-length velocity vectors (3 components),
/// in chunks summed in order (independent of the thread count, no allocation).
pub(in crate::stokes) fn wdot_u(a: &[f64], b: &[f64], d: &[f64]) -> f64 {
    let n2 = d.len();
    let mut total = -0.0;
    for c in 0..3 {
        let (ac, bc) = (&a[c * n2..(c + 1) * n2], &b[c * n2..(c + 1) * n2]);
        total += crate::linalg::dot_weighted_chunked(ac, bc, d);
    }
    total
}

/// `<x, y>_W` for `x = [x_u; x_p]`, `y = [y_u; ·]` with `sy = Ŝ^{-1} y_p` given.
fn wdot(x: &[f64], y: &[f64], sy: &[f64], d: &[f64]) -> f64 {
    let n = 3 * d.len();
    wdot_u(&x[..n], &y[..n], d) + dot_in_order(&x[n..], sy)
}

/// Node chunks of the fused Gram-Schmidt sweeps.
const NODE_CHUNK: usize = 4096;

/// `out[i] = <q_u, v_i,u>_D` for every basis vector, and the return value `<q_u, q_u>_D`, in one
/// sweep over node chunks (q's chunk read from cache for each basis vector); the chunk sums go
/// through `part` (`ceil(n2 / NODE_CHUNK) * (m + 2)`, `m >= basis.len()`) and are added in
/// order.
fn multi_wdot(
    qu: &[f64],
    basis: &[Vec<f64>],
    d: &[f64],
    m: usize,
    part: &mut [f64],
    out: &mut [f64],
) -> f64 {
    let n2 = d.len();
    let k = basis.len();
    let stride = m + 2;
    let nch = n2.div_ceil(NODE_CHUNK);
    part[..nch * stride]
        .par_chunks_mut(stride)
        .enumerate()
        .for_each(|(ci, ps)| {
            let (o, e) = (ci * NODE_CHUNK, ((ci + 1) * NODE_CHUNK).min(n2));
            let dc = &d[o..e];
            let wd = |b: &[f64]| -> f64 {
                let mut acc = 0.0;
                for c in 0..3 {
                    let (a, b) = (&qu[c * n2 + o..c * n2 + e], &b[c * n2 + o..c * n2 + e]);
                    acc += a
                        .iter()
                        .zip(b)
                        .zip(dc)
                        .map(|((x, y), w)| x * y * w)
                        .sum::<f64>();
                }
                acc
            };
            for (i, vi) in basis.iter().enumerate() {
                ps[i] = wd(vi);
            }
            ps[k] = wd(qu);
        });
    for (i, o) in out[..=k].iter_mut().enumerate() {
        let mut t = -0.0;
        for ci in 0..nch {
            t += part[ci * stride + i];
        }
        *o = t;
    }
    out[k]
}

/// `q_u -= sum_i c_i v_i,u`; returns `<q_u, q_u>_D` of the result (same sweep).
fn subtract_norm(
    qu: &mut [f64],
    basis: &[Vec<f64>],
    c: &[f64],
    d: &[f64],
    part: &mut [f64],
) -> f64 {
    let n2 = d.len();
    let nch = n2.div_ceil(NODE_CHUNK);
    let (q0, rest) = qu.split_at_mut(n2);
    let (q1, q2) = rest.split_at_mut(n2);
    part[..nch]
        .par_iter_mut()
        .zip(
            q0.par_chunks_mut(NODE_CHUNK).zip(
                q1.par_chunks_mut(NODE_CHUNK)
                    .zip(q2.par_chunks_mut(NODE_CHUNK)),
            ),
        )
        .enumerate()
        .for_each(|(ci, (ps, (a0, (a1, a2))))| {
            let o = ci * NODE_CHUNK;
            let len = a0.len();
            let dc = &d[o..o + len];
            let mut acc = 0.0;
            for (comp, a) in [a0, a1, a2].into_iter().enumerate() {
                let off = comp * n2 + o;
                for (vi, ci) in basis.iter().zip(c) {
                    let vs = &vi[off..off + len];
                    a.iter_mut().zip(vs).for_each(|(x, y)| *x -= ci * y);
                }
                acc += a.iter().zip(dc).map(|(x, w)| x * x * w).sum::<f64>();
            }
            *ps = acc;
        });
    let mut t = -0.0;
    for ps in &part[..nch] {
        t += ps;
    }
    t
}

/// The Arnoldi process of the saddle point (module documentation) for [`linalg::gmres::cycle`]:
/// the basis `[u; p]` with the `Ŝ^{-1}` images of its pressure parts, `K` applied to
/// `z_k = P^{-1} v_k` with the preconditioner's `B^T z_p` reused, classical Gram-Schmidt in the
/// W inner product in fused sweeps; the correction `x = sum_i y_i z_i` from `x = 0`.
struct SaddleArnoldi<'s, 'o, 'p> {
    op: &'s SaddleOp<'o>,
    pre: &'s mut BlockPre<'p>,
    b: &'s [f64],
    x: &'s mut [f64],
    gw: &'s mut Basis,
}

impl Arnoldi for SaddleArnoldi<'_, '_, '_> {
    /// `v_0 = b`, `x = 0`.
    fn start(&mut self) -> Result<f64, GmresError> {
        let inv_diag = self.pre.v.inv_diag;
        let n = 3 * inv_diag.len();
        let Basis { v, s, .. } = &mut *self.gw;
        par_copy(&mut v[0], self.b);
        self.pre.p.apply(&self.b[n..], &mut s[0]);
        let beta2 = wdot(&v[0], &v[0], &s[0], inv_diag);
        if !beta2.is_finite() {
            return Err(GmresError::NotFinite { iteration: 0 });
        }
        if beta2 < 0.0 {
            return Err(GmresError::Indefinite { iteration: 0 });
        }
        par_fill(self.x, 0.0);
        Ok(beta2.sqrt())
    }

    fn normalize_start(&mut self, beta: f64) {
        let Basis { v, s, .. } = &mut *self.gw;
        let inv = 1.0 / beta;
        v[0].par_iter_mut().for_each(|a| *a *= inv);
        s[0].iter_mut().for_each(|a| *a *= inv);
    }

    fn extend(&mut self, k: usize, hk: &mut [f64]) -> Result<f64, GmresError> {
        let (op, pre) = (self.op, &mut *self.pre);
        let inv_diag = pre.v.inv_diag;
        let n = 3 * inv_diag.len();
        let Basis {
            m,
            v,
            s,
            zu,
            w,
            t,
            c,
            part,
        } = &mut *self.gw;
        let m = *m;
        // z_k = P^{-1} v_k: z_p = -s_k, z_u = Â^{-1} (v_u + B^T s_k).
        par_fill(w, 0.0);
        bt3_add(op.bt, &s[k], w);
        t.par_iter_mut()
            .zip(v[k][..n].par_iter().zip(w.par_iter()))
            .for_each(|(ti, (vi, wi))| *ti = vi + wi);
        pre.v.apply(t, &mut zu[k]);
        // q = K z_k = [Ã z_u - B^T s_k; B z_u], in v[k + 1].
        let (basis, rest) = v.split_at_mut(k + 1);
        let q = &mut rest[0];
        {
            let (qu, qp) = q.split_at_mut(n);
            match pre.v.compact {
                Some(m) => {
                    super::super::pass::compact_pass(m, &zu[k], qu);
                    if let Some(r) = op.vel.rigid {
                        r.apply_add(&zu[k], qu);
                    }
                }
                None => op.vel.apply(&zu[k], qu),
            }
            qu.par_iter_mut()
                .zip(w.par_iter())
                .for_each(|(a, b)| *a -= b);
            b3_apply(op.b, &zu[k], qp);
        }
        let (sb, srest) = s.split_at_mut(k + 1);
        let sq = &mut srest[0];
        // Classical Gram-Schmidt in the W inner product: the velocity products (one sweep for
        // all basis vectors) beside the pressure block's Ŝ^{-1} q_p, which they do not need.
        let mut norm2 = 0.0;
        for pass in 0..2 {
            let (qu, qp) = q.split_at_mut(n);
            let before = if pass == 0 {
                let pp = &mut pre.p;
                let ((), qq) = rayon::join(
                    || pp.apply(qp, sq),
                    || multi_wdot(qu, basis, inv_diag, m, part, c),
                );
                qq + dot_in_order(qp, sq)
            } else {
                multi_wdot(qu, basis, inv_diag, m, part, c);
                norm2
            };
            for (ci, si) in c.iter_mut().zip(sb.iter()) {
                *ci += dot_in_order(qp, si);
            }
            let nu2 = subtract_norm(qu, basis, &c[..=k], inv_diag, part);
            for ((vi, si), ci) in basis.iter().zip(sb.iter()).zip(&c[..=k]) {
                qp.iter_mut().zip(&vi[n..]).for_each(|(a, b)| *a -= ci * b);
                sq.iter_mut().zip(si).for_each(|(a, b)| *a -= ci * b);
            }
            hk[..=k].iter_mut().zip(&c[..=k]).for_each(|(a, b)| *a += b);
            norm2 = nu2 + dot_in_order(qp, sq);
            if !norm2.is_finite() {
                return Err(GmresError::NotFinite { iteration: k + 1 });
            }
            if norm2 < 0.0 {
                return Err(GmresError::Indefinite { iteration: k + 1 });
            }
            // Once more only if the norm fell below 1e-4 of what it was (module doc).
            if norm2 >= 1e-8 * before {
                break;
            }
        }
        let hn = norm2.sqrt();
        if hn > 0.0 {
            let inv = 1.0 / hn;
            q.par_iter_mut().for_each(|a| *a *= inv);
            sq.iter_mut().for_each(|a| *a *= inv);
        }
        Ok(hn)
    }

    /// `x = sum_i y_i z_i` (`z_p = -s_i`; `x = 0` from `start`).
    fn correct(&mut self, y: &[f64]) {
        let k = y.len();
        let n = 3 * self.pre.v.inv_diag.len();
        let Basis { s, zu, .. } = &*self.gw;
        let (xu, xp) = self.x.split_at_mut(n);
        xu.par_chunks_mut(CHUNK).enumerate().for_each(|(j, xs)| {
            let o = j * CHUNK;
            for (zi, yi) in zu[..k].iter().zip(y) {
                let zs = &zi[o..o + xs.len()];
                xs.iter_mut().zip(zs).for_each(|(a, b)| *a += yi * b);
            }
        });
        for (si, yi) in s[..k].iter().zip(y) {
            xp.iter_mut().zip(si).for_each(|(a, b)| *a -= yi * b);
        }
    }
}

/// One restarted-GMRES cycle on `K x = b` from `x = 0` (x: `[u; p]`), at most `max_iter`
/// iterations (at most the work's restart length), until the residual's W-norm is at most
/// `tol`.
pub(in crate::stokes) fn gmres_cycle(
    op: &SaddleOp,
    pre: &mut BlockPre,
    b: &[f64],
    x: &mut [f64],
    gw: &mut GmresWork,
    tol: f64,
    max_iter: usize,
) -> Result<Cycle, GmresError> {
    let GmresWork { basis, hs } = gw;
    let mut arn = SaddleArnoldi {
        op,
        pre,
        b,
        x,
        gw: basis,
    };
    gmres::cycle(&mut arn, hs, tol, max_iter)
}
