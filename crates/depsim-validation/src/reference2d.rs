//! Independent 2D reference solution for devices whose field does not vary in y.
//!
//! # Problem
//! Laplace's equation for the potential `phi(x, z)` on the rectangle `[0, lx] x [0, lz]`
//! (uniform permittivity). Electrodes are segments of the four sides held at fixed
//! potentials (Dirichlet, end points included); the rest of the boundary is insulating
//! (zero normal derivative). The 3D code solves the same physics with P2 finite elements
//! on tetrahedra; this module uses an entirely different method so that it can serve as an
//! independent reference for `phi`, `E = -grad phi`, `|E|` and `grad |E|^2`.
//!
//! # Method
//! 1. **Discretisation**: the classical 5-point finite-difference Laplacian on a uniform,
//!    vertex-centred grid. Insulating walls are imposed by even reflection (ghost node
//!    `u_{-1} = u_{1}`), which is second-order accurate and, written in the equivalent
//!    finite-volume (half-cell) form, gives a symmetric positive definite matrix. The grid
//!    is chosen so that **every electrode end point is a grid node** on every level (the
//!    end points must be rational fractions of the side length with denominator <= 1000).
//! 2. **Linear solver**: preconditioned conjugate gradients with a geometric multigrid
//!    V-cycle (red-black Gauss-Seidel, symmetric ordering, full weighting / bilinear
//!    transfer, re-discretised coarse operators, dense Cholesky on the coarsest grid),
//!    parallelised with rayon. Solved to a relative residual of 1e-12, starting from the
//!    interpolated solution of the next coarser level.
//! 3. **Singularities and Richardson extrapolation**: at a Dirichlet/Neumann switch point
//!    on a straight wall `phi ~ r^(1/2)`, and the 5-point scheme then has a *global*
//!    ("pollution") error of order `h^(2*lambda_k)` with `lambda_k = 1/2, 3/2, ...`, i.e.
//!    `h, h^3, ...`, on top of the regular `h^2, h^4, ...` expansion of the smooth part.
//!    Because the end points are nodes on all levels, the error has an expansion in
//!    integer powers of `h`, which is removed by repeated Richardson extrapolation over a
//!    sequence of grids `h_k = h_0 / 2^k` with orders `1, 2, 3, 4, ...`. These orders were
//!    measured (`depsim bench --measure reference2d-orders`, grids L/40 .. L/2560): the observed order of
//!    the raw levels is 1.00, and 2.0, 3.0, 4.0 after eliminating 1, 2, 3 orders.
//!    Extrapolation is applied to the six *linear* quantities `phi, phi_x, phi_z, phi_xx,
//!    phi_xz, phi_zz`; `|E|` and `grad |E|^2 = 2 (phi_x grad phi_x + phi_z grad phi_z)` are
//!    formed from the extrapolated values.
//! 4. **Evaluation between nodes**: on each level, the value and first and second
//!    derivatives at an arbitrary point come from the tensor-product degree-7 Lagrange
//!    interpolant on the surrounding 8 x 8 nodes (Fornberg weights). Its error
//!    (`O(h^6)` for second derivatives) is negligible at the points where the reference is
//!    meant to be used: at least `0.1 L` from every electrode end point and `0.05 L` from
//!    the walls (`L = min(lx, lz)`). Closer to a wall the stencil is shifted inwards and
//!    stays valid, but close to an electrode end point the result is not accurate.
//! 5. **Error estimate**: [`Field2d::error_estimate`] evaluates, on a 37 x 37 sample grid
//!    over `[0.05, 0.95]^2` (restricted to points at least `0.1 L` from all end points), the
//!    difference between the best extrapolation and the extrapolation of one order less
//!    (i.e. the usual estimate of the error of the second-best value, which is an upper
//!    bound for the best one in the asymptotic regime), relative to the local magnitude,
//!    floored at 5 % of the maximum magnitude over the sample points.
//!
//! Quality levels: `Quality::Test` uses grids `h = L/80 ... L/640` (4 levels, about 0.5 s
//! on 2 cores, estimated error ~6e-6 for |E| and ~6e-5 for grad|E|^2 on the side-wall and
//! cage devices), `Quality::Validate` uses `h = L/160 ... L/2560` (5 levels, about 8 s,
//! estimated error ~4e-9 and ~5e-8). Test-quality results agree with Validate to within
//! Test's own error estimate.
//!
//! Electrode end points are nodes on every level, so they must be rational fractions of
//! the side with denominator <= 1000 (otherwise `solve` returns `Err`), as must be
//! electrodes touching each other or a corner with different voltages (an unresolvable
//! potential jump).
//!
//! The module depends only on `rayon`; it is self-contained.

use rayon::prelude::*;

/// Side of the rectangle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    /// x = 0
    XMinus,
    /// x = lx
    XPlus,
    /// z = 0
    ZMinus,
    /// z = lz
    ZPlus,
}

/// An electrode: segment `[lo, hi]` of a side (tangential coordinate: z for the x-sides,
/// x for the z-sides, in metres) at a fixed potential.
#[derive(Clone, Copy, Debug)]
pub struct Electrode2d {
    pub side: Side,
    pub lo: f64,
    pub hi: f64,
    pub voltage: f64,
}

/// Resolution of the reference solution.
#[derive(Clone, Copy, Debug)]
pub enum Quality {
    /// Grids L/80 .. L/640 (4 levels): about a second.
    Test,
    /// Grids L/160 .. L/2560 (5 levels): well under 30 s.
    Validate,
}

/// Solver configuration (private): coarsest grid cells along `min(lx, lz)`, number of
/// Richardson levels (each refined by 2) and the orders eliminated.
#[derive(Clone, Copy, Debug)]
struct Config {
    n_coarse: usize,
    levels: usize,
}

impl Quality {
    fn config(self) -> Config {
        match self {
            Quality::Test => Config {
                n_coarse: 80,
                levels: 4,
            },
            Quality::Validate => Config {
                n_coarse: 160,
                levels: 5,
            },
        }
    }
}

/// Orders of the error expansion of the 5-point scheme with r^(1/2) singularities at nodes.
const ORDERS: [f64; 8] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0];
/// Relative residual tolerance of the linear solver.
const SOLVE_TOL: f64 = 1e-12;
/// Largest number of cells per direction on the finest grid.
const MAX_CELLS: usize = 8192;
/// Interpolation stencil width (nodes per direction).
const STENCIL: usize = 8;

// ---------------------------------------------------------------------------------------
// Grid and operator
// ---------------------------------------------------------------------------------------

/// A vertex-centred grid with nodes `(i hx, j hz)`, `0 <= i <= nx`, `0 <= j <= nz`,
/// stored row by row (`p = j (nx+1) + i`), with its Dirichlet mask.
#[derive(Clone)]
struct Grid {
    nx: usize,
    nz: usize,
    hx: f64,
    hz: f64,
    dir: Vec<bool>,
}

impl Grid {
    fn n1(&self) -> usize {
        self.nx + 1
    }
    fn len(&self) -> usize {
        (self.nx + 1) * (self.nz + 1)
    }

    /// Sum of `w_pq u_q` over the neighbours and the diagonal `sum w_pq` of node (i, j) in
    /// the symmetric (half-cell) form of the 5-point operator with reflecting walls.
    #[inline(always)]
    fn nbr<F: Fn(usize) -> f64>(&self, get: F, i: usize, j: usize) -> (f64, f64) {
        let n1 = self.nx + 1;
        let p = j * n1 + i;
        let wx = if j == 0 || j == self.nz { 0.5 } else { 1.0 } / (self.hx * self.hx);
        let wz = if i == 0 || i == self.nx { 0.5 } else { 1.0 } / (self.hz * self.hz);
        let mut s = 0.0;
        let mut d = 0.0;
        if i > 0 {
            s += wx * get(p - 1);
            d += wx;
        }
        if i < self.nx {
            s += wx * get(p + 1);
            d += wx;
        }
        if j > 0 {
            s += wz * get(p - n1);
            d += wz;
        }
        if j < self.nz {
            s += wz * get(p + n1);
            d += wz;
        }
        (s, d)
    }

    /// `out = A u` on free nodes, 0 on Dirichlet nodes (u includes Dirichlet values).
    fn apply(&self, u: &[f64], out: &mut [f64]) {
        let n1 = self.n1();
        out.par_chunks_mut(n1)
            .enumerate()
            .with_min_len(8)
            .for_each(|(j, row)| {
                for (i, o) in row.iter_mut().enumerate() {
                    let p = j * n1 + i;
                    if self.dir[p] {
                        *o = 0.0;
                    } else {
                        let (s, d) = self.nbr(|k| u[k], i, j);
                        *o = d * u[p] - s;
                    }
                }
            });
    }

    /// One red (color 0) or black (color 1) Gauss-Seidel half-sweep for `A e = r`.
    fn gs(&self, e: &mut [f64], r: &[f64], color: usize) {
        let n1 = self.n1();
        let nx = self.nx;
        let ptr = SyncPtr(e.as_mut_ptr());
        (0..self.nz + 1)
            .into_par_iter()
            .with_min_len(8)
            .for_each(|j| {
                let base = ptr.get();
                let start = (color + j) % 2;
                for i in (start..=nx).step_by(2) {
                    let p = j * n1 + i;
                    if self.dir[p] {
                        continue;
                    }
                    // SAFETY: within one half-sweep each thread writes only nodes of one
                    // colour in its own rows and reads only nodes of the other colour, so
                    // no location is written while it is read or written elsewhere.
                    // All indices are inside the array (checked by `nbr`'s bounds logic).
                    let (s, d) = self.nbr(|k| unsafe { *base.add(k) }, i, j);
                    unsafe { *base.add(p) = (r[p] + s) / d };
                }
            });
    }

    /// Coarse grid by injection of the Dirichlet mask (None if not possible).
    fn coarsen(&self) -> Option<Grid> {
        if !self.nx.is_multiple_of(2) || !self.nz.is_multiple_of(2) || self.nx < 4 || self.nz < 4 {
            return None;
        }
        let (cx, cz) = (self.nx / 2, self.nz / 2);
        let n1 = self.n1();
        let mut dir = vec![false; (cx + 1) * (cz + 1)];
        for jc in 0..=cz {
            for ic in 0..=cx {
                dir[jc * (cx + 1) + ic] = self.dir[2 * jc * n1 + 2 * ic];
            }
        }
        if !dir.iter().any(|&d| d) {
            return None;
        }
        Some(Grid {
            nx: cx,
            nz: cz,
            hx: 2.0 * self.hx,
            hz: 2.0 * self.hz,
            dir,
        })
    }
}

#[derive(Clone, Copy)]
struct SyncPtr(*mut f64);
// SAFETY: used only for the colour-disjoint accesses of `Grid::gs`.
unsafe impl Sync for SyncPtr {}
unsafe impl Send for SyncPtr {}
impl SyncPtr {
    fn get(&self) -> *mut f64 {
        self.0
    }
}

/// Full-weighting restriction (transpose of bilinear interpolation, divided by 4).
fn restrict(f: &Grid, c: &Grid, rf: &[f64], rc: &mut [f64]) {
    let n1 = f.n1();
    let c1 = c.n1();
    rc.par_chunks_mut(c1).enumerate().for_each(|(jc, row)| {
        for (ic, o) in row.iter_mut().enumerate() {
            if c.dir[jc * c1 + ic] {
                *o = 0.0;
                continue;
            }
            let (i, j) = (2 * ic as isize, 2 * jc as isize);
            let mut s = 0.0;
            for dj in -1isize..=1 {
                let jj = j + dj;
                if jj < 0 || jj > f.nz as isize {
                    continue;
                }
                let wj = if dj == 0 { 1.0 } else { 0.5 };
                for di in -1isize..=1 {
                    let ii = i + di;
                    if ii < 0 || ii > f.nx as isize {
                        continue;
                    }
                    let wi = if di == 0 { 1.0 } else { 0.5 };
                    s += wi * wj * rf[jj as usize * n1 + ii as usize];
                }
            }
            *o = 0.25 * s;
        }
    });
}

/// `ef += P ec` (bilinear interpolation), skipping Dirichlet nodes.
fn prolong_add(f: &Grid, c: &Grid, ec: &[f64], ef: &mut [f64]) {
    let n1 = f.n1();
    let c1 = c.n1();
    ef.par_chunks_mut(n1).enumerate().for_each(|(j, row)| {
        let (jc, fj) = (j / 2, j % 2);
        for (i, o) in row.iter_mut().enumerate() {
            if f.dir[j * n1 + i] {
                continue;
            }
            let (ic, fi) = (i / 2, i % 2);
            let at = |a: usize, b: usize| ec[b * c1 + a];
            let v = match (fi, fj) {
                (0, 0) => at(ic, jc),
                (1, 0) => 0.5 * (at(ic, jc) + at(ic + 1, jc)),
                (0, _) => 0.5 * (at(ic, jc) + at(ic, jc + 1)),
                _ => 0.25 * (at(ic, jc) + at(ic + 1, jc) + at(ic, jc + 1) + at(ic + 1, jc + 1)),
            };
            *o += v;
        }
    });
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.par_chunks(4096)
        .zip(b.par_chunks(4096))
        .map(|(x, y)| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>())
        .sum()
}

// ---------------------------------------------------------------------------------------
// Multigrid hierarchy and PCG
// ---------------------------------------------------------------------------------------

enum Coarse {
    /// Dense Cholesky factor (row-major lower triangle) over the free nodes.
    Chol { idx: Vec<usize>, l: Vec<f64> },
    /// Too large for a dense factor: symmetric Gauss-Seidel sweeps.
    Sweeps(usize),
}

struct Hier {
    grids: Vec<Grid>,
    coarse: Coarse,
}

struct Work {
    r: Vec<f64>,
    e: Vec<f64>,
    t: Vec<f64>,
}

const NU: usize = 2;

impl Hier {
    fn new(fine: Grid) -> Hier {
        let mut grids = vec![fine];
        while let Some(c) = grids.last().unwrap().coarsen() {
            grids.push(c);
        }
        let g = grids.last().unwrap();
        let idx: Vec<usize> = (0..g.len()).filter(|&p| !g.dir[p]).collect();
        let n = idx.len();
        let coarse = if n <= 2500 {
            let mut pos = vec![usize::MAX; g.len()];
            for (a, &p) in idx.iter().enumerate() {
                pos[p] = a;
            }
            let mut m = vec![0.0; n * n];
            let n1 = g.n1();
            let mut unit = vec![0.0; g.len()];
            for (a, &p) in idx.iter().enumerate() {
                let (i, j) = (p % n1, p / n1);
                // column structure via nbr with indicator functions
                let (_, d) = g.nbr(|_| 0.0, i, j);
                m[a * n + a] = d;
                for q in [p.wrapping_sub(1), p + 1, p.wrapping_sub(n1), p + n1] {
                    if q < g.len() && pos[q] != usize::MAX {
                        // `nbr` only reads true neighbours, so this yields w_pq (or 0).
                        unit[q] = 1.0;
                        let (s, _) = g.nbr(|k| unit[k], i, j);
                        m[a * n + pos[q]] -= s;
                        unit[q] = 0.0;
                    }
                }
            }
            // in-place Cholesky (lower)
            for k in 0..n {
                let mut d = m[k * n + k];
                for s in 0..k {
                    d -= m[k * n + s] * m[k * n + s];
                }
                let d = d.sqrt();
                m[k * n + k] = d;
                for r in k + 1..n {
                    let mut v = m[r * n + k];
                    for s in 0..k {
                        v -= m[r * n + s] * m[k * n + s];
                    }
                    m[r * n + k] = v / d;
                }
            }
            Coarse::Chol { idx, l: m }
        } else {
            Coarse::Sweeps(40)
        };
        Hier { grids, coarse }
    }

    fn work(&self) -> Vec<Work> {
        self.grids
            .iter()
            .map(|g| Work {
                r: vec![0.0; g.len()],
                e: vec![0.0; g.len()],
                t: vec![0.0; g.len()],
            })
            .collect()
    }

    /// V-cycle: `ws[l].e ~= A^{-1} ws[l].r` (symmetric positive definite preconditioner).
    fn vcycle(&self, ws: &mut [Work], l: usize) {
        let g = &self.grids[l];
        if l + 1 == self.grids.len() {
            let w = &mut ws[l];
            match &self.coarse {
                Coarse::Chol { idx, l: m } => {
                    let n = idx.len();
                    let mut y: Vec<f64> = idx.iter().map(|&p| w.r[p]).collect();
                    for k in 0..n {
                        let mut v = y[k];
                        for s in 0..k {
                            v -= m[k * n + s] * y[s];
                        }
                        y[k] = v / m[k * n + k];
                    }
                    for k in (0..n).rev() {
                        let mut v = y[k];
                        for s in k + 1..n {
                            v -= m[s * n + k] * y[s];
                        }
                        y[k] = v / m[k * n + k];
                    }
                    w.e.fill(0.0);
                    for (a, &p) in idx.iter().enumerate() {
                        w.e[p] = y[a];
                    }
                }
                Coarse::Sweeps(n) => {
                    w.e.fill(0.0);
                    for _ in 0..*n {
                        g.gs(&mut w.e, &w.r, 0);
                        g.gs(&mut w.e, &w.r, 1);
                    }
                    for _ in 0..*n {
                        g.gs(&mut w.e, &w.r, 1);
                        g.gs(&mut w.e, &w.r, 0);
                    }
                }
            }
            return;
        }
        {
            let (cur, rest) = ws.split_at_mut(l + 1);
            let w = &mut cur[l];
            w.e.fill(0.0);
            for _ in 0..NU {
                g.gs(&mut w.e, &w.r, 0);
                g.gs(&mut w.e, &w.r, 1);
            }
            g.apply(&w.e, &mut w.t);
            w.t.par_iter_mut()
                .zip(w.r.par_iter())
                .for_each(|(t, r)| *t = r - *t);
            restrict(g, &self.grids[l + 1], &w.t, &mut rest[0].r);
        }
        self.vcycle(ws, l + 1);
        let (cur, rest) = ws.split_at_mut(l + 1);
        let w = &mut cur[l];
        prolong_add(g, &self.grids[l + 1], &rest[0].e, &mut w.e);
        for _ in 0..NU {
            g.gs(&mut w.e, &w.r, 1);
            g.gs(&mut w.e, &w.r, 0);
        }
    }

    /// Solve `A u = 0` on the free nodes of level `l` (Dirichlet values already in `u`).
    fn pcg(&self, ws: &mut [Work], l: usize, u: &mut [f64]) -> Result<usize, String> {
        let g = &self.grids[l];
        let n = g.len();
        // norm of the right-hand side (free values set to zero)
        let mut ud: Vec<f64> = u
            .iter()
            .zip(&g.dir)
            .map(|(&v, &d)| if d { v } else { 0.0 })
            .collect();
        let mut r = vec![0.0; n];
        g.apply(&ud, &mut r);
        let bnorm = dot(&r, &r).sqrt();
        if bnorm == 0.0 {
            u.copy_from_slice(&ud);
            return Ok(0);
        }
        g.apply(u, &mut r);
        r.par_iter_mut().for_each(|v| *v = -*v);
        let mut q = std::mem::take(&mut ud);
        let mut p = vec![0.0; n];
        let mut rz = 0.0;
        for it in 0..300 {
            if dot(&r, &r).sqrt() <= SOLVE_TOL * bnorm {
                return Ok(it);
            }
            ws[l].r.copy_from_slice(&r);
            self.vcycle(ws, l);
            let z = &ws[l].e;
            let rz_new = dot(&r, z);
            let beta = if it == 0 { 0.0 } else { rz_new / rz };
            rz = rz_new;
            p.par_iter_mut()
                .zip(z.par_iter())
                .for_each(|(p, z)| *p = z + beta * *p);
            g.apply(&p, &mut q);
            let alpha = rz / dot(&p, &q);
            u.par_iter_mut()
                .zip(p.par_iter())
                .for_each(|(u, p)| *u += alpha * p);
            r.par_iter_mut()
                .zip(q.par_iter())
                .for_each(|(r, q)| *r -= alpha * q);
        }
        Err("reference2d: PCG did not converge".into())
    }
}

/// Bilinear interpolation of a coarse solution to the grid twice as fine.
fn prolong_full(c_nx: usize, c_nz: usize, uc: &[f64]) -> Vec<f64> {
    let (nx, nz) = (2 * c_nx, 2 * c_nz);
    let c = Grid {
        nx: c_nx,
        nz: c_nz,
        hx: 1.0,
        hz: 1.0,
        dir: vec![],
    };
    let f = Grid {
        nx,
        nz,
        hx: 1.0,
        hz: 1.0,
        dir: vec![false; (nx + 1) * (nz + 1)],
    };
    let mut uf = vec![0.0; f.len()];
    prolong_add(&f, &c, uc, &mut uf);
    uf
}

// ---------------------------------------------------------------------------------------
// Evaluation
// ---------------------------------------------------------------------------------------

/// Fornberg weights for derivatives 0..=2 at `t` from nodes 0, 1, ..., STENCIL-1.
fn fornberg(t: f64, n: usize) -> [[f64; STENCIL]; 3] {
    let mut c = [[0.0; STENCIL]; 3];
    let m = 2usize;
    let mut c1 = 1.0;
    let mut c4 = -t;
    c[0][0] = 1.0;
    for i in 1..n {
        let xi = i as f64;
        let mn = i.min(m);
        let mut c2 = 1.0;
        let c5 = c4;
        c4 = xi - t;
        for j in 0..i {
            let c3 = xi - j as f64;
            c2 *= c3;
            if j == i - 1 {
                for k in (1..=mn).rev() {
                    c[k][i] = c1 * (k as f64 * c[k - 1][i - 1] - c5 * c[k][i - 1]) / c2;
                }
                c[0][i] = -c1 * c5 * c[0][i - 1] / c2;
            }
            for k in (1..=mn).rev() {
                c[k][j] = (c4 * c[k][j] - k as f64 * c[k - 1][j]) / c3;
            }
            c[0][j] = c4 * c[0][j] / c3;
        }
        c1 = c2;
    }
    c
}

/// A solved level: grid size and nodal potential.
struct LevelSol {
    nx: usize,
    nz: usize,
    hx: f64,
    hz: f64,
    u: Vec<f64>,
}

/// Linear quantities `[phi, phi_x, phi_z, phi_xx, phi_xz, phi_zz]`.
type Lin = [f64; 6];

impl LevelSol {
    fn eval(&self, x: f64, z: f64) -> Lin {
        let sx = STENCIL.min(self.nx + 1);
        let sz = STENCIL.min(self.nz + 1);
        let start = |v: f64, h: f64, n: usize, s: usize| -> usize {
            let k = (v / h).floor() as isize - (s as isize / 2 - 1);
            k.clamp(0, (n + 1 - s) as isize) as usize
        };
        let i0 = start(x, self.hx, self.nx, sx);
        let j0 = start(z, self.hz, self.nz, sz);
        let wx = fornberg(x / self.hx - i0 as f64, sx);
        let wz = fornberg(z / self.hz - j0 as f64, sz);
        let n1 = self.nx + 1;
        let mut out = [0.0; 6];
        for (b, full) in self.u.chunks_exact(n1).skip(j0).take(sz).enumerate() {
            let row = &full[i0..i0 + sx];
            let (mut r0, mut r1, mut r2) = (0.0, 0.0, 0.0);
            for (a, &v) in row.iter().enumerate() {
                r0 += wx[0][a] * v;
                r1 += wx[1][a] * v;
                r2 += wx[2][a] * v;
            }
            out[0] += wz[0][b] * r0;
            out[1] += wz[0][b] * r1;
            out[2] += wz[1][b] * r0;
            out[3] += wz[0][b] * r2;
            out[4] += wz[1][b] * r1;
            out[5] += wz[2][b] * r0;
        }
        let (ihx, ihz) = (1.0 / self.hx, 1.0 / self.hz);
        out[1] *= ihx;
        out[2] *= ihz;
        out[3] *= ihx * ihx;
        out[4] *= ihx * ihz;
        out[5] *= ihz * ihz;
        out
    }
}

/// Richardson weights: `T[k][j] = T[k][j-1] + (T[k][j-1] - T[k-1][j-1]) / (2^p_j - 1)`.
/// Returns (best = T[K-1][K-1], second = T[K-1][K-2]) as weight vectors over the levels.
fn richardson_weights(k_levels: usize) -> (Vec<f64>, Vec<f64>) {
    let unit = |k: usize| {
        let mut v = vec![0.0; k_levels];
        v[k] = 1.0;
        v
    };
    let mut prev: Vec<Vec<f64>> = (0..k_levels).map(unit).collect();
    let mut second = prev[k_levels - 1].clone();
    for &p in ORDERS.iter().take(k_levels - 1) {
        let f = 1.0 / (2f64.powf(p) - 1.0);
        let next: Vec<Vec<f64>> = (1..prev.len())
            .map(|k| {
                prev[k]
                    .iter()
                    .zip(&prev[k - 1])
                    .map(|(a, b)| a + (a - b) * f)
                    .collect()
            })
            .collect();
        second = prev.last().unwrap().clone();
        prev = next;
    }
    (prev.pop().unwrap(), second)
}

fn combine(raw: &[Lin], w: &[f64]) -> Lin {
    let mut out = [0.0; 6];
    for (r, &wk) in raw.iter().zip(w) {
        for c in 0..6 {
            out[c] += wk * r[c];
        }
    }
    out
}

fn abs_e_of(l: &Lin) -> f64 {
    (l[1] * l[1] + l[2] * l[2]).sqrt()
}

fn grad_e2_of(l: &Lin) -> [f64; 2] {
    [
        2.0 * (l[1] * l[3] + l[2] * l[4]),
        2.0 * (l[1] * l[4] + l[2] * l[5]),
    ]
}

// ---------------------------------------------------------------------------------------
// Field2d
// ---------------------------------------------------------------------------------------

/// Reference 2D field (Richardson-extrapolated finite-difference solution).
pub struct Field2d {
    lx: f64,
    lz: f64,
    sols: Vec<LevelSol>,
    w_best: Vec<f64>,
    w_second: Vec<f64>,
    ends: Vec<[f64; 2]>,
    err: (f64, f64),
}

/// Dirichlet segment (side, lo, hi) of the general internal problem.
type Seg = (Side, f64, f64);

fn side_len(side: Side, lx: f64, lz: f64) -> f64 {
    match side {
        Side::XMinus | Side::XPlus => lz,
        Side::ZMinus | Side::ZPlus => lx,
    }
}

fn seg_point(side: Side, t: f64, lx: f64, lz: f64) -> [f64; 2] {
    match side {
        Side::XMinus => [0.0, t],
        Side::XPlus => [lx, t],
        Side::ZMinus => [t, 0.0],
        Side::ZPlus => [t, lz],
    }
}

/// Smallest denominator b <= 1000 such that all fractions are multiples of 1/b.
fn denominator(fracs: &[f64]) -> Option<usize> {
    (1..=1000usize).find(|&b| {
        fracs.iter().all(|&f| {
            let v = f * b as f64;
            (v - v.round()).abs() < 1e-7
        })
    })
}

impl Field2d {
    /// Solve the 2D problem; see the module documentation.
    pub fn solve(
        lx: f64,
        lz: f64,
        electrodes: &[Electrode2d],
        quality: Quality,
    ) -> Result<Field2d, String> {
        Self::solve_cfg(lx, lz, electrodes, quality.config())
    }

    fn solve_cfg(
        lx: f64,
        lz: f64,
        electrodes: &[Electrode2d],
        cfg: Config,
    ) -> Result<Field2d, String> {
        if electrodes.is_empty() {
            return Err("reference2d: no electrodes".into());
        }
        let tol = 1e-9 * lx.max(lz);
        for (a, ea) in electrodes.iter().enumerate() {
            if !ea.voltage.is_finite() {
                return Err("reference2d: non-finite voltage".into());
            }
            for eb in &electrodes[a + 1..] {
                if ea.voltage == eb.voltage {
                    continue;
                }
                let conflict = if ea.side == eb.side {
                    ea.hi >= eb.lo - tol && eb.hi >= ea.lo - tol
                } else {
                    // a common corner covered by both
                    let ca = [
                        seg_point(ea.side, ea.lo, lx, lz),
                        seg_point(ea.side, ea.hi, lx, lz),
                    ];
                    let cb = [
                        seg_point(eb.side, eb.lo, lx, lz),
                        seg_point(eb.side, eb.hi, lx, lz),
                    ];
                    ca.iter().any(|p| {
                        cb.iter()
                            .any(|q| (p[0] - q[0]).abs() < tol && (p[1] - q[1]).abs() < tol)
                    })
                };
                if conflict {
                    return Err(format!(
                        "reference2d: electrodes {ea:?} and {eb:?} touch with different voltages"
                    ));
                }
            }
        }
        let segs: Vec<Seg> = electrodes.iter().map(|e| (e.side, e.lo, e.hi)).collect();
        let els = electrodes.to_vec();
        let data = move |x: f64, z: f64| -> f64 {
            for e in &els {
                let t = match e.side {
                    Side::XMinus if x.abs() < tol => z,
                    Side::XPlus if (x - lx).abs() < tol => z,
                    Side::ZMinus if z.abs() < tol => x,
                    Side::ZPlus if (z - lz).abs() < tol => x,
                    _ => continue,
                };
                if t >= e.lo - tol && t <= e.hi + tol {
                    return e.voltage;
                }
            }
            0.0
        };
        Self::solve_general(lx, lz, &segs, &data, cfg)
    }

    /// General problem: Dirichlet segments `segs` with data `g(x, z)` (evaluated at the
    /// Dirichlet nodes), insulating elsewhere.
    fn solve_general(
        lx: f64,
        lz: f64,
        segs: &[Seg],
        g: &(dyn Fn(f64, f64) -> f64 + Sync),
        cfg: Config,
    ) -> Result<Field2d, String> {
        if !(lx > 0.0 && lz > 0.0 && lx.is_finite() && lz.is_finite()) {
            return Err("reference2d: invalid box".into());
        }
        let mut fx = vec![0.0];
        let mut fz = vec![0.0];
        for &(side, lo, hi) in segs {
            let len = side_len(side, lx, lz);
            if !(lo < hi && lo >= -1e-12 * len && hi <= len * (1.0 + 1e-12)) {
                return Err(format!(
                    "reference2d: invalid segment {side:?} [{lo}, {hi}]"
                ));
            }
            let list = match side {
                Side::XMinus | Side::XPlus => &mut fz,
                Side::ZMinus | Side::ZPlus => &mut fx,
            };
            list.push(lo / len);
            list.push(hi / len);
        }
        let bx = denominator(&fx).ok_or("reference2d: electrode ends not on a rational grid")?;
        let bz = denominator(&fz).ok_or("reference2d: electrode ends not on a rational grid")?;
        let lmin = lx.min(lz);
        let ht = lmin / cfg.n_coarse as f64;
        let nx0 = bx * ((lx / (ht * bx as f64)).round() as usize).max(1);
        let nz0 = bz * ((lz / (ht * bz as f64)).round() as usize).max(1);
        let k = cfg.levels;
        let scale = 1usize << (k - 1);
        let (nxf, nzf) = (nx0 * scale, nz0 * scale);
        if nxf > MAX_CELLS || nzf > MAX_CELLS {
            return Err(format!("reference2d: grid {nxf} x {nzf} too large"));
        }
        // finest grid with Dirichlet mask
        let (hx, hz) = (lx / nxf as f64, lz / nzf as f64);
        let n1 = nxf + 1;
        let mut dir = vec![false; n1 * (nzf + 1)];
        for &(side, lo, hi) in segs {
            let (h, n) = match side {
                Side::XMinus | Side::XPlus => (hz, nzf),
                _ => (hx, nxf),
            };
            let a = ((lo / h) - 1e-6).ceil().max(0.0) as usize;
            let b = ((hi / h + 1e-6).floor() as usize).min(n);
            for t in a..=b {
                let p = match side {
                    Side::XMinus => t * n1,
                    Side::XPlus => t * n1 + nxf,
                    Side::ZMinus => t,
                    Side::ZPlus => nzf * n1 + t,
                };
                dir[p] = true;
            }
        }
        let hier = Hier::new(Grid {
            nx: nxf,
            nz: nzf,
            hx,
            hz,
            dir,
        });
        if hier.grids.len() < k {
            return Err("reference2d: multigrid hierarchy too short".into());
        }
        let mut ws = hier.work();
        let mut sols: Vec<LevelSol> = Vec::with_capacity(k);
        for lev in 0..k {
            let l = k - 1 - lev;
            let gr = &hier.grids[l];
            let mut u = match sols.last() {
                Some(s) => prolong_full(s.nx, s.nz, &s.u),
                None => vec![0.0; gr.len()],
            };
            let m1 = gr.n1();
            u.par_chunks_mut(m1).enumerate().for_each(|(j, row)| {
                for (i, v) in row.iter_mut().enumerate() {
                    if gr.dir[j * m1 + i] {
                        *v = g(i as f64 * gr.hx, j as f64 * gr.hz);
                    }
                }
            });
            hier.pcg(&mut ws, l, &mut u)?;
            sols.push(LevelSol {
                nx: gr.nx,
                nz: gr.nz,
                hx: gr.hx,
                hz: gr.hz,
                u,
            });
        }
        drop(ws);
        let (w_best, w_second) = richardson_weights(k);
        let mut ends = Vec::new();
        for &(side, lo, hi) in segs {
            ends.push(seg_point(side, lo, lx, lz));
            ends.push(seg_point(side, hi, lx, lz));
        }
        let mut f = Field2d {
            lx,
            lz,
            sols,
            w_best,
            w_second,
            ends,
            err: (0.0, 0.0),
        };
        f.err = f.estimate();
        Ok(f)
    }

    /// Sample points: 37 x 37 grid on [0.05, 0.95]^2 at least 0.1 L from all end points.
    fn sample_points(&self) -> Vec<[f64; 2]> {
        let lmin = self.lx.min(self.lz);
        let mut pts = Vec::new();
        for a in 0..37 {
            for b in 0..37 {
                let x = self.lx * (0.05 + 0.025 * a as f64);
                let z = self.lz * (0.05 + 0.025 * b as f64);
                let far = self.ends.iter().all(|e| {
                    ((x - e[0]).powi(2) + (z - e[1]).powi(2)).sqrt() >= 0.1 * lmin - 1e-12
                });
                if far {
                    pts.push([x, z]);
                }
            }
        }
        pts
    }

    fn raw(&self, x: f64, z: f64) -> Vec<Lin> {
        self.sols.iter().map(|s| s.eval(x, z)).collect()
    }

    fn estimate(&self) -> (f64, f64) {
        let pts = self.sample_points();
        let vals: Vec<(Lin, Lin)> = pts
            .par_iter()
            .map(|p| {
                let r = self.raw(p[0], p[1]);
                (combine(&r, &self.w_best), combine(&r, &self.w_second))
            })
            .collect();
        let max_e = vals.iter().map(|v| abs_e_of(&v.0)).fold(0.0, f64::max);
        let max_g = vals
            .iter()
            .map(|v| norm2(grad_e2_of(&v.0)))
            .fold(0.0, f64::max);
        let mut ee: f64 = 0.0;
        let mut eg: f64 = 0.0;
        for (b, s) in &vals {
            let de = norm2([b[1] - s[1], b[2] - s[2]]);
            ee = ee.max(de / abs_e_of(b).max(0.05 * max_e).max(f64::MIN_POSITIVE));
            let gb = grad_e2_of(b);
            let gs = grad_e2_of(s);
            let dg = norm2([gb[0] - gs[0], gb[1] - gs[1]]);
            eg = eg.max(dg / norm2(gb).max(0.05 * max_g).max(f64::MIN_POSITIVE));
        }
        (ee, eg)
    }

    fn lin(&self, x: f64, z: f64) -> Lin {
        combine(&self.raw(x, z), &self.w_best)
    }

    /// Potential (V).
    pub fn phi(&self, x: f64, z: f64) -> f64 {
        self.lin(x, z)[0]
    }

    /// Electric field `[Ex, Ez] = -grad phi` (V/m).
    pub fn e(&self, x: f64, z: f64) -> [f64; 2] {
        let l = self.lin(x, z);
        [-l[1], -l[2]]
    }

    /// `|E|` (V/m).
    pub fn abs_e(&self, x: f64, z: f64) -> f64 {
        abs_e_of(&self.lin(x, z))
    }

    /// `[d|E|^2/dx, d|E|^2/dz]` (V^2/m^3).
    pub fn grad_e2(&self, x: f64, z: f64) -> [f64; 2] {
        grad_e2_of(&self.lin(x, z))
    }

    /// Estimated maximum relative error of `|E|` and of `|grad |E|^2|` at points at least
    /// 0.1 L from every electrode end point and 0.05 L from the walls: the difference
    /// between the best and the second-best Richardson extrapolation over a sample grid
    /// (relative to the local magnitude, floored at 5 % of the maximum over the samples).
    pub fn error_estimate(&self) -> (f64, f64) {
        self.err
    }
}

fn norm2(v: [f64; 2]) -> f64 {
    (v[0] * v[0] + v[1] * v[1]).sqrt()
}

// The benchmark devices and tables of the measurements (`depsim bench --measure`), shared
// with the tests.

const L: f64 = 1e-3;
/// Required accuracy with Quality::Validate (|E|, grad|E|^2); Test: 4x looser.
const REQ_VALIDATE: (f64, f64) = (5e-4, 2e-3);
const REQ_TEST: (f64, f64) = (2e-3, 8e-3);

fn side_wall() -> Vec<Electrode2d> {
    vec![
        Electrode2d {
            side: Side::XMinus,
            lo: 0.6 * L,
            hi: 0.8 * L,
            voltage: 1.0,
        },
        Electrode2d {
            side: Side::XMinus,
            lo: 0.2 * L,
            hi: 0.4 * L,
            voltage: -1.0,
        },
    ]
}

fn cage() -> Vec<Electrode2d> {
    let mk = |side, v| Electrode2d {
        side,
        lo: 0.25 * L,
        hi: 0.75 * L,
        voltage: v,
    };
    vec![
        mk(Side::XMinus, 1.0),
        mk(Side::XPlus, 1.0),
        mk(Side::ZMinus, -1.0),
        mk(Side::ZPlus, -1.0),
    ]
}

/// Observed orders log2(d_k / d_{k+1}) of the successive differences of a sequence.
fn orders(v: &[f64]) -> Vec<f64> {
    let d: Vec<f64> = v.windows(2).map(|w| w[1] - w[0]).collect();
    d.windows(2).map(|w| (w[0] / w[1]).abs().log2()).collect()
}

/// One Richardson step eliminating order p from a level sequence.
fn eliminate(v: &[f64], p: f64) -> Vec<f64> {
    let f = 1.0 / (2f64.powf(p) - 1.0);
    v.windows(2).map(|w| w[1] + (w[1] - w[0]) * f).collect()
}

/// Max relative errors (|E|, grad|E|^2) of `f` against `r` over `r`'s sample points.
fn max_rel_err(f: &Field2d, r: &Field2d) -> (f64, f64) {
    let pts = r.sample_points();
    let rv: Vec<Lin> = pts.iter().map(|p| r.lin(p[0], p[1])).collect();
    let me = rv.iter().map(abs_e_of).fold(0.0, f64::max);
    let mg = rv.iter().map(|v| norm2(grad_e2_of(v))).fold(0.0, f64::max);
    let (mut te, mut tg) = (0.0f64, 0.0f64);
    for (p, v) in pts.iter().zip(&rv) {
        let w = f.lin(p[0], p[1]);
        te = te.max(norm2([w[1] - v[1], w[2] - v[2]]) / abs_e_of(v).max(0.05 * me));
        let (a, b) = (grad_e2_of(&w), grad_e2_of(v));
        tg = tg.max(norm2([a[0] - b[0], a[1] - b[1]]) / norm2(b).max(0.05 * mg));
    }
    (te, tg)
}

/// The accuracy table of Quality::Validate against Quality::Test on the side-wall and cage
/// devices, with the error estimates and the field at six points each (`depsim bench
/// --measure reference2d-table`); an error when either quality misses its requirement.
pub fn validate_table(out: &mut dyn std::io::Write) -> Result<(), String> {
    for (name, els, pts) in [
        (
            "side wall",
            side_wall(),
            vec![
                [0.1, 0.5],
                [0.2, 0.55],
                [0.3, 0.7],
                [0.6, 0.35],
                [0.15, 0.15],
                [0.5, 0.9],
            ],
        ),
        (
            "DEP cage",
            cage(),
            vec![
                [0.5, 0.5],
                [0.4, 0.5],
                [0.3, 0.6],
                [0.2, 0.4],
                [0.6, 0.15],
                [0.8, 0.7],
            ],
        ),
    ] {
        let t = std::time::Instant::now();
        let v = Field2d::solve(L, L, &els, Quality::Validate)?;
        let tv = t.elapsed().as_secs_f64();
        let t = std::time::Instant::now();
        let f = Field2d::solve(L, L, &els, Quality::Test)?;
        let tt = t.elapsed().as_secs_f64();
        let (ee, eg) = v.error_estimate();
        writeln!(out, "\n{name}: Validate {tv:.2} s, Test {tt:.2} s")
            .map_err(crate::measurements::io_error)?;
        writeln!(
            out,
            "  Validate error estimate: |E| {ee:.2e}, grad|E|^2 {eg:.2e}"
        )
        .map_err(crate::measurements::io_error)?;
        let sv: Vec<Lin> = v
            .sample_points()
            .iter()
            .map(|p| v.lin(p[0], p[1]))
            .collect();
        let fe = 0.05 * sv.iter().map(abs_e_of).fold(0.0, f64::max);
        let fg = 0.05 * sv.iter().map(|l| norm2(grad_e2_of(l))).fold(0.0, f64::max);
        let (te, tg) = f.error_estimate();
        let (xe, xg) = max_rel_err(&f, &v);
        writeln!(out, "  Test estimate: |E| {te:.2e}, grad|E|^2 {tg:.2e}; Test vs Validate: {xe:.2e}, {xg:.2e}").map_err(crate::measurements::io_error)?;
        writeln!(
            out,
            "  {:>6} {:>6} {:>14} {:>14} {:>14} {:>10} {:>10}",
            "x/L", "z/L", "|E| V/m", "dE2/dx", "dE2/dz", "est |E|", "est grad"
        )
        .map_err(crate::measurements::io_error)?;
        for p in pts {
            let (x, z) = (p[0] * L, p[1] * L);
            let raw = v.raw(x, z);
            let b = combine(&raw, &v.w_best);
            let s = combine(&raw, &v.w_second);
            let g = grad_e2_of(&b);
            let gs = grad_e2_of(&s);
            let de = norm2([b[1] - s[1], b[2] - s[2]]) / abs_e_of(&b).max(fe);
            let dg = norm2([g[0] - gs[0], g[1] - gs[1]]) / norm2(g).max(fg);
            writeln!(
                out,
                "  {:>6.3} {:>6.3} {:>14.8e} {:>14.8e} {:>14.8e} {:>10.1e} {:>10.1e}",
                p[0],
                p[1],
                abs_e_of(&b),
                g[0],
                g[1],
                de,
                dg
            )
            .map_err(crate::measurements::io_error)?;
        }
        if !(ee < REQ_VALIDATE.0 && eg < REQ_VALIDATE.1) {
            return Err(format!(
                "{name}: the Validate error estimate ({ee:.2e}, {eg:.2e}) misses the requirement {REQ_VALIDATE:?}"
            ));
        }
        if !(xe < REQ_TEST.0 && xg < REQ_TEST.1 && xe <= te && xg <= tg) {
            return Err(format!(
                "{name}: Test against Validate ({xe:.2e}, {xg:.2e}) misses the requirement {REQ_TEST:?} or exceeds Test's estimate ({te:.2e}, {tg:.2e})"
            ));
        }
    }
    Ok(())
}

/// Richardson table of observed orders on a long grid sequence h = L/40 .. L/2560
/// (`depsim bench --measure reference2d-orders`): raw ~1, then ~2, ~3, ~4 after eliminating
/// orders 1, 2, 3 -- the integer-power expansion used by the extrapolation.
pub fn orders_table(out: &mut dyn std::io::Write) -> Result<(), String> {
    for (name, els) in [("side wall", side_wall()), ("cage", cage())] {
        let cfg = Config {
            n_coarse: 40,
            levels: 7,
        };
        let f = Field2d::solve_cfg(L, L, &els, cfg)?;
        writeln!(out, "{name}:").map_err(crate::measurements::io_error)?;
        for p in [[0.2, 0.55], [0.3, 0.7], [0.6, 0.35], [0.15, 0.15]] {
            let raw = f.raw(p[0] * L, p[1] * L);
            for (c, q) in [
                (1usize, "phi_x"),
                (2, "phi_z"),
                (3, "phi_xx"),
                (4, "phi_xz"),
            ] {
                let mut v: Vec<f64> = raw.iter().map(|r| r[c]).collect();
                let scale = v.last().unwrap().abs();
                let mut line = format!("  {p:?} {q:>6}:");
                for &p in ORDERS.iter().take(4) {
                    line += &format!(
                        " [{}]",
                        orders(&v)
                            .iter()
                            .map(|o| format!("{o:.2}"))
                            .collect::<Vec<_>>()
                            .join(" ")
                    );
                    v = eliminate(&v, p);
                }
                writeln!(out, "{line}  |scale| {scale:.2e}")
                    .map_err(crate::measurements::io_error)?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn linear_potential_is_exact() {
        let els = [
            Electrode2d {
                side: Side::XMinus,
                lo: 0.0,
                hi: L,
                voltage: 1.0,
            },
            Electrode2d {
                side: Side::XPlus,
                lo: 0.0,
                hi: L,
                voltage: -1.0,
            },
        ];
        let f = Field2d::solve(L, L, &els, Quality::Test).unwrap();
        let e0 = 2.0 / L;
        for &(x, z) in &[(0.5, 0.5), (0.1, 0.9), (0.33, 0.07), (0.93, 0.61)] {
            let (x, z) = (x * L, z * L);
            assert!((f.phi(x, z) - (1.0 - 2.0 * x / L)).abs() < 1e-10);
            let e = f.e(x, z);
            assert!(
                (e[0] - e0).abs() < 1e-9 * e0 && e[1].abs() < 1e-9 * e0,
                "{e:?}"
            );
            assert!((f.abs_e(x, z) - e0).abs() < 1e-9 * e0);
            let g = f.grad_e2(x, z);
            assert!(norm2(g) < 1e-7 * e0 * e0 / L, "{g:?}");
        }
        // grad|E|^2 vanishes identically here, so its *relative* estimate is rounding
        // noise over rounding noise; the absolute check above is the relevant one.
        let (ee, _) = f.error_estimate();
        assert!(ee < 1e-9, "{ee}");
    }

    /// phi = cos(pi x / L) cosh(pi z / L) / cosh(pi): insulating x-sides, Dirichlet data on
    /// the whole z-sides. Raw FD levels converge with order 2; the extrapolation is exact
    /// to much higher accuracy.
    #[test]
    fn separable_harmonic_order_two() {
        let k = std::f64::consts::PI / L;
        let c = std::f64::consts::PI.cosh();
        let exact = move |x: f64, z: f64| -> Lin {
            let (cx, sx, ch, sh) = ((k * x).cos(), (k * x).sin(), (k * z).cosh(), (k * z).sinh());
            [
                cx * ch / c,
                -k * sx * ch / c,
                k * cx * sh / c,
                -k * k * cx * ch / c,
                -k * k * sx * sh / c,
                k * k * cx * ch / c,
            ]
        };
        let data = move |x: f64, z: f64| exact(x, z)[0];
        let segs = [(Side::ZMinus, 0.0, L), (Side::ZPlus, 0.0, L)];
        let cfg = Config {
            n_coarse: 40,
            levels: 3,
        };
        let f = Field2d::solve_general(L, L, &segs, &data, cfg).unwrap();
        let pts = f.sample_points();
        let ex: Vec<Lin> = pts.iter().map(|p| exact(p[0], p[1])).collect();
        let me = ex.iter().map(abs_e_of).fold(0.0, f64::max);
        let mg = ex.iter().map(|v| norm2(grad_e2_of(v))).fold(0.0, f64::max);
        let err = |w: &dyn Fn(&[f64; 2]) -> Lin| -> (f64, f64) {
            let (mut a, mut b) = (0.0f64, 0.0f64);
            for (p, v) in pts.iter().zip(&ex) {
                let u = w(p);
                a = a.max(norm2([u[1] - v[1], u[2] - v[2]]) / abs_e_of(v).max(0.05 * me));
                let (g, h) = (grad_e2_of(&u), grad_e2_of(v));
                b = b.max(norm2([g[0] - h[0], g[1] - h[1]]) / norm2(h).max(0.05 * mg));
            }
            (a, b)
        };
        let lev: Vec<(f64, f64)> = (0..3)
            .map(|l| err(&|p: &[f64; 2]| f.sols[l].eval(p[0], p[1])))
            .collect();
        for w in lev.windows(2) {
            let (oe, og) = ((w[0].0 / w[1].0).log2(), (w[0].1 / w[1].1).log2());
            println!("levels errors {w:?}: orders {oe:.3} {og:.3}");
            assert!((1.9..2.1).contains(&oe), "order |E| {oe}");
            assert!((1.9..2.1).contains(&og), "order grad|E|^2 {og}");
        }
        let best = err(&|p: &[f64; 2]| f.lin(p[0], p[1]));
        println!(
            "extrapolated error {best:?}, estimate {:?}",
            f.error_estimate()
        );
        assert!(best.0 < 1e-6 && best.1 < 1e-5, "{best:?}");
        let est = f.error_estimate();
        assert!(
            est.0 >= best.0 && est.1 >= best.1,
            "estimate not conservative"
        );
    }

    fn self_convergence(els: &[Electrode2d], pts: &[[f64; 2]]) {
        let t = Instant::now();
        let f = Field2d::solve(L, L, els, Quality::Test).unwrap();
        println!("Quality::Test solve {:.2} s", t.elapsed().as_secs_f64());
        let mut raw_orders = Vec::new();
        for p in pts {
            let raw = f.raw(p[0] * L, p[1] * L);
            let e: Vec<f64> = raw.iter().map(abs_e_of).collect();
            let g: Vec<f64> = raw.iter().map(|r| norm2(grad_e2_of(r))).collect();
            for (name, v) in [("|E|", e), ("|grad|E|^2|", g)] {
                let o1 = orders(&v);
                let o2 = orders(&eliminate(&v, 1.0));
                println!("  {p:?} {name}: raw orders {o1:.3?}, after h^1 elimination {o2:.3?}");
                let last = *o1.last().unwrap();
                // A few quantities are pre-asymptotic on these coarse grids or have a small
                // h^1 coefficient; the median order is checked below. Eliminating h^1 must
                // raise the order.
                assert!((0.3..3.5).contains(&last), "{p:?} {name}: order {last}");
                assert!((1.5..4.0).contains(&o2[0]), "{p:?} {name}: order {}", o2[0]);
                raw_orders.push(last);
            }
        }
        raw_orders.sort_by(f64::total_cmp);
        let median = raw_orders[raw_orders.len() / 2];
        println!("  median raw order {median:.3}");
        assert!((0.9..1.1).contains(&median), "median raw order {median}");
        let (ee, eg) = f.error_estimate();
        println!("  error estimate |E| {ee:.2e}, grad|E|^2 {eg:.2e}");
        assert!(ee < REQ_TEST.0 && eg < REQ_TEST.1);
        // In fact Test already meets the Validate requirement.
        assert!(ee < REQ_VALIDATE.0 && eg < REQ_VALIDATE.1);
    }

    #[test]
    fn self_convergence_side_wall() {
        let pts = [
            [0.2, 0.55],
            [0.3, 0.7],
            [0.6, 0.35],
            [0.15, 0.15],
            [0.5, 0.9],
        ];
        self_convergence(&side_wall(), &pts);
    }

    #[test]
    fn self_convergence_cage() {
        let pts = [[0.3, 0.6], [0.2, 0.4], [0.6, 0.15], [0.35, 0.6], [0.8, 0.7]];
        self_convergence(&cage(), &pts);
    }

    #[test]
    fn cage_symmetries() {
        let f = Field2d::solve(L, L, &cage(), Quality::Test).unwrap();
        let e_ref = f.abs_e(0.5 * L, 0.1 * L);
        let g_ref = norm2(f.grad_e2(0.3 * L, 0.3 * L));
        assert!(f.abs_e(0.5 * L, 0.5 * L) < 1e-8 * e_ref);
        assert!(norm2(f.grad_e2(0.5 * L, 0.5 * L)) < 1e-8 * g_ref);
        assert!(f.phi(0.5 * L, 0.5 * L).abs() < 1e-9);
        for &(x, z) in &[
            (0.1, 0.2),
            (0.3, 0.45),
            (0.37, 0.81),
            (0.6, 0.13),
            (0.52, 0.5),
        ] {
            let (x, z) = (x * L, z * L);
            let a = f.abs_e(x, z);
            for (b, what) in [(f.abs_e(L - x, z), "x mirror"), (f.abs_e(z, x), "diagonal")] {
                assert!(
                    (a - b).abs() < 1e-7 * e_ref,
                    "{what} at ({x}, {z}): {a} vs {b}"
                );
            }
            let g = f.grad_e2(x, z);
            let gm = f.grad_e2(L - x, z);
            let gt = f.grad_e2(z, x);
            let dm = norm2([g[0] + gm[0], g[1] - gm[1]]) / g_ref;
            let dt = norm2([g[0] - gt[1], g[1] - gt[0]]) / g_ref;
            println!(
                "({x}, {z}): mirror {dm:.2e} diagonal {dt:.2e} |g|/g_ref {:.3}",
                norm2(g) / g_ref
            );
            // The 8x8 interpolation window is not mirror-symmetric for points on or near
            // grid lines, so the mirror symmetry only holds to the interpolation error.
            assert!(dm < 2e-5 && dt < 2e-5);
            // phi is antisymmetric under x <-> z (electrodes +V on x-sides, -V on z-sides)
            assert!((f.phi(x, z) + f.phi(z, x)).abs() < 1e-9);
        }
    }

    #[test]
    fn invalid_input_is_rejected() {
        let mut els = cage();
        els[0].lo = 0.0; // touches the -V electrode on z- at the corner
        els[2].lo = 0.0;
        assert!(Field2d::solve(L, L, &els, Quality::Test).is_err());
        let e = [Electrode2d {
            side: Side::XMinus,
            lo: 0.2 * L,
            hi: 0.2 * L * std::f64::consts::SQRT_2,
            voltage: 1.0,
        }];
        assert!(Field2d::solve(L, L, &e, Quality::Test).is_err());
        assert!(Field2d::solve(L, L, &[], Quality::Test).is_err());
    }
}
