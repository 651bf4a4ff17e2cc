//! The generalised Stokes problem, step (1) of the Marchuk-Yanenko splitting of the particulate
//! flow: `alpha u - nu Laplace u + grad p = f`, `div u = 0` in the box, `u = g` on every wall,
//! Taylor-Hood elements (P2 velocity, P1 pressure) on the mesh of [`crate::mesh`].
//! `alpha = rho / dt` (kg m^-3 s^-1) and `nu` is the dynamic viscosity (Pa s), so every term is
//! a force density (N/m^3).
//!
//! Discretely, with `A = alpha M + nu K` (the scalar P2 matrix, one copy per component) and
//! `B_c[k][i] = -int q_k d_c phi_i` (so that `B^T p = int grad p . phi` for test functions that
//! vanish on the walls):
//!
//! ```text
//!   A u + B^T p = F,   B u = 0,   u = g at every P2 node on a wall,   int p = 0.
//! ```
//!
//! Method: Uzawa / conjugate gradient on the pressure (Glowinski, Handbook of Numerical
//! Analysis IX, 2003, the CG algorithm for the generalised Stokes problem): CG on the Schur
//! complement `S = B A^{-1} B^T` with the Cahouet-Chabard preconditioner
//! `S^{-1} ~ C = nu M_p^{-1} + alpha L_p^{-1}` (M_p the P1 mass matrix, L_p the P1 Laplacian
//! with natural (Neumann) conditions). Each outer iteration costs one vector velocity solve
//! `A u_bar = B^T w` (three scalar systems with the same matrix, solved as one block CG with a
//! fused three-vector matvec) and two sparse Cholesky solves on the pressure mesh.
//!
//! Both `S` and `L_p` are singular with the constants as kernel (all walls Dirichlet).
//! The divergence residual is kept in the range of `S` by removing its component along the
//! P1 mass vector `m = M_p 1` (that is `int q (div u - c) = 0` with `c` the mean of div u:
//! it is nonzero only when the discrete boundary data carry a net flux, reported as
//! [`StokesInfo::boundary_flux`]); `L_p` is factorised with one vertex pinned and its solution
//! re-projected onto mean zero, which is exact for such right-hand sides.
//!
//! Convergence is measured as `||r||_C = (r . C r)^(1/2)` for the divergence residual `r = B u`,
//! relative to `E = (u . A u + F_free . D^{-1} F_free)^(1/2)` (D = diag A). Both are powers
//! (W): `||r||_C` is about the energy norm of the velocity change that the remaining pressure
//! correction would cause, `u . A u` the energy of the velocity (the `F` term keeps the scale
//! when the load is a pure gradient and the velocity vanishes). The yardstick depends on the
//! data and the solution only, not on the initial guess, so a warm start from a converged
//! solution takes no outer iteration. At the end the momentum equation is re-solved from the
//! final pressure and the divergence recomputed from the result: with inexact inner solves
//! the recursively updated velocity (`u -= rho u_bar`) still has `B u = r` exactly, but drifts
//! from `A^{-1}(F - B^T p)` (Uzawa/CG loses orthogonality); if the re-solved velocity misses
//! the tolerance, CG restarts from its true residual ([`StokesInfo::restarts`]).
//!
//! Measured choices (`bench_cold` (depsim-cli): 32x16x32 cells, 436,788 dofs, 1 mm x 0.5 mm x 1 mm,
//! alpha h^2/nu = 10, rtol 1e-8, the solvers built side by side and their solves interleaved,
//! fastest of three, 2 threads, on the shared 2-core build machine while other jobs kept its
//! load at 5-6, so the absolute times are not those of a quiet machine and thread scaling
//! could not be measured: the first line with 1 thread took 6.2 s, with 2 threads 6.8 s):
//!
//! | inner solve                            | cold solve | outer / inner it. | warm re-solve |
//! |----------------------------------------|-----------:|------------------:|--------------:|
//! | Jacobi, block of 3, inner_rtol 1e-6    |  6.2 s     | 22 / 496          |  2.8 s        |
//! | Jacobi, one component at a time, 1e-6  |  8.8 s     | 22 / 1476         |  4.3 s        |
//! | V-cycle (P2 -> P1 -> ...), block, 1e-6 |  8.4 s     | 19 / 84           |  4.8 s        |
//!
//! So the default is Jacobi block CG with inner_rtol 1e-6: 1.37x faster than the multigrid
//! preconditioner (a V-cycle costs about as much as 8 Jacobi iterations and saves only about
//! 6x in iterations at this mass-dominated ratio) and 1.43x faster than three separate CGs
//! (the fused matvec reads the matrix once for three vectors). In an earlier interleaved run
//! inner_rtol 1e-10 took 1.45x longer than 1e-6 (19 / 680 iterations against 20 / 440): the
//! looser inner solves cost at most one restart of the outer CG ([`StokesInfo::restarts`]).
//! Velocity solves are 87 % of the time, the pressure preconditioner (two Cholesky solves
//! side by side) 8 %. An f32 copy of the matrix for the search-direction solves was tried
//! and gave no measurable gain (10.7 against 10.8 ms per block iteration), so it is not kept.

use crate::assembly::{self, Dirichlet, P2Pattern, Scatter};
use crate::fem::{self, CellMatrix, CellReference};
use crate::linalg::cg::{pcg, CgInfo, CgParams, CgWorkspace, LinOp, Preconditioner, SolveError};
use crate::linalg::csr::Csr;
use crate::linalg::multigrid::{Multigrid, MultigridParams};
use crate::linalg::{dot_chunked, par_copy};
use crate::mesh::{block_coords, corner_offset, tet_block_nodes, Mesh};
use crate::particles::RigidOperator;
use crate::scenario::Wall;
use rayon::prelude::*;
use std::fmt;
use std::time::Instant;

mod block;
pub use block::PolynomialBench;
mod local;
mod pass;

/// Largest coarsest level of the pressure V-cycle of the block solvers (see `Stokes::new`).
const PRESSURE_COARSE_MAX: usize = 500;

/// How [`Stokes::solve`] solves the saddle-point system.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StokesMethod {
    /// Uzawa / CG on the pressure Schur complement with inner velocity CG solves (module doc).
    Uzawa,
    /// Preconditioned MINRES on the whole system, a Chebyshev polynomial for the velocity block
    /// and Cahouet-Chabard for the pressure (`block` module doc).
    Minres,
    /// Restarted GMRES on the whole system with the block upper-triangular preconditioner of
    /// the same two blocks (`block` module, `gmres`).
    Gmres,
}

impl StokesMethod {
    /// MINRES or GMRES: the whole saddle point with the block preconditioner.
    pub fn is_block(self) -> bool {
        matches!(self, StokesMethod::Minres | StokesMethod::Gmres)
    }
}

/// Preconditioner of the inner velocity solves `A x = b`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum InnerPreconditioner {
    /// Diagonal scaling. A is mass-dominated at the time steps of interest
    /// (alpha h^2 / nu ~ 10), so D^{-1} A is well conditioned (about 22 iterations per
    /// solve to 1e-6 at 32x16x32) and the cheapest iteration wins: 1.37x faster overall than
    /// [`InnerPreconditioner::Multigrid`] there (module table). In the viscous regime
    /// (alpha h^2/nu << 1) the iteration count grows like 1/h and the V-cycle is the choice.
    Jacobi,
    /// The Galerkin V-cycle of [`crate::linalg::multigrid`] on A (P2 -> P1 -> coarser P1).
    Multigrid,
}

/// Options of [`Stokes`].
#[derive(Clone, Debug)]
pub struct StokesOptions {
    /// Outer tolerance: `||B u||_C <= rtol * E` (see the module documentation: relative to the
    /// energy of the velocity and of the load, not to the initial residual).
    pub rtol: f64,
    /// Most outer iterations before the solve fails.
    pub max_outer: usize,
    /// Inner tolerance: search-direction solves `A u_bar = B^T w` to `inner_rtol * ||B^T w||`;
    /// the first and the final momentum solve to `min(inner_rtol, rtol / 100)` times the size
    /// of the terms of the momentum balance. Looser than rtol is
    /// allowed and measured cheaper (1e-6: at most one outer restart, 1.45x faster than 1e-10):
    /// the recursively updated velocity then drifts from `A^{-1}(F - B^T p)`, the final
    /// momentum solve exposes it and the outer CG restarts from the true residual.
    pub inner_rtol: f64,
    /// Most iterations of one inner velocity solve.
    pub max_inner: usize,
    /// Preconditioner of the inner velocity CG solves.
    pub inner_preconditioner: InnerPreconditioner,
    /// Solve the three velocity components as one block CG (one fused matvec reads the matrix
    /// once for all three) instead of three CGs one after the other.
    pub block_inner: bool,
    /// How the saddle-point system is solved.
    pub method: StokesMethod,
    /// The block solvers (GMRES, MINRES): degree of the Chebyshev polynomial approximating the velocity block's
    /// inverse (operator passes per MINRES iteration), its interval `[lambda_max / cheb_ratio,
    /// 1.1 lambda_max]`, and the Lanczos steps of the `lambda_max` estimate.
    pub cheb_degree: usize,
    /// The Chebyshev interval's lower end is `lambda_max / cheb_ratio`.
    pub cheb_ratio: f64,
    /// Lanczos steps of the `lambda_max` estimate.
    pub eig_iters: usize,
    /// The block solvers (GMRES, MINRES): the Cahouet-Chabard operator with exact Cholesky solves (as Uzawa) instead
    /// of the lumped P1 mass and a multigrid V-cycle for the P1 Laplacian.
    pub exact_pressure: bool,
    /// The block solvers (GMRES, MINRES): exact solves on the nodes around each particle combined with the
    /// Chebyshev polynomial (`stokes::local`; set with [`Stokes::set_particle_regions`]).
    pub particle_blocks: bool,
    /// The block solvers (GMRES, MINRES): the Chebyshev polynomial on a single-precision copy of the velocity
    /// matrix, each step one fused sweep (`stokes::pass::chebyshev_compact`), instead of the
    /// f64 matrix with separate passes.
    pub compact_polynomial: bool,
    /// GMRES only: Krylov vectors kept before a restart (each `3 n2 + n1` values plus a
    /// `3 n2` velocity image). The time loop needs 5-18 iterations a step (docs/BENCHMARKS.md).
    pub gmres_restart: usize,
    /// GMRES only: the pressure block `Ŝ^{-1}` (Cahouet-Chabard) times this factor, in the
    /// preconditioner and in the W norm (`block::gmres`). The eigenvalues of `S Ŝ^{-1}` lie in
    /// about `(0, 1]` (module documentation of `block::gmres`); the block-triangular preconditioner's
    /// other eigenvalues cluster at 1, and the factor moves the pressure's towards them.
    /// Measured (docs/BENCHMARKS.md, coupled step): GMRES iterations per step of the coupled
    /// bench at 16x8x16 / 32x16x32 / 40x20x40 cells 7.8 / 10.3 / 10.9 at 1, 7.2 / 9.2 / 9.6 at
    /// 2, flat to 3. MINRES (block-diagonal) needs more iterations with any factor above 1 and
    /// keeps 1.
    pub gmres_pressure_scale: f64,
    /// MINRES and GMRES: compute `StokesInfo::divergence` (an L2 projection and two velocity
    /// passes, 17 ms a step at 32x16x32, 8 % of the solve); `false` (the time loop, which does
    /// not read it) reports NaN.
    pub report_divergence: bool,
    /// A traction-free ("do nothing") outlet: the velocity on this wall's face (off its edges,
    /// which belong to the side walls) is unknown, the natural condition of the Laplacian form
    /// `nu du/dn - p n = 0` holds there. The pressure is then unique (no mean removed, no
    /// pinned vertex) and the Cahouet-Chabard Laplacian takes `p = 0` on the outlet's vertices
    /// (module documentation). `None`: every wall carries velocity data.
    pub outlet: Option<Wall>,
}

impl Default for StokesOptions {
    fn default() -> Self {
        StokesOptions {
            rtol: 1e-8,
            max_outer: 200,
            inner_rtol: 1e-6,
            max_inner: 2000,
            inner_preconditioner: InnerPreconditioner::Jacobi,
            block_inner: true,
            method: StokesMethod::Uzawa,
            cheb_degree: 4,
            cheb_ratio: 20.0,
            eig_iters: 12,
            exact_pressure: false,
            particle_blocks: true,
            compact_polynomial: true,
            gmres_restart: 20,
            gmres_pressure_scale: 2.0,
            report_divergence: true,
            outlet: None,
        }
    }
}

/// What a solve did.
#[derive(Clone, Copy, Debug)]
pub struct StokesInfo {
    /// Outer iterations (Uzawa CG, GMRES or MINRES).
    pub outer_iterations: usize,
    /// Inner CG iterations, all solves together (a block iteration counts once).
    pub inner_iterations: usize,
    /// Final `||B u||_C / E` of the re-solved velocity (the outer criterion, true residual).
    pub residual: f64,
    /// Wall-clock seconds of the solve.
    pub seconds: f64,
    /// `||Pi div u_h||_L2 / ||grad u_h||_L2` (Pi the L2 projection on P1, mean removed), i.e.
    /// `(r . M_p^{-1} r)^(1/2) / (u . K u)^(1/2)`; the numerator alone (m^1.5/s) when
    /// `grad u_h = 0`.
    /// NaN where not computed (`StokesOptions::report_divergence`).
    pub divergence: f64,
    /// Net outflow of the boundary data `int_walls g . n` (m^3/s); the discrete problem is
    /// solvable only up to it (zero for compatible data).
    pub boundary_flux: f64,
    /// `||F - A u - B^T p||` on the free nodes after the final velocity solve, relative to
    /// `||F|| + ||A u|| + ||B^T p||` (the final solve goes to `min(inner_rtol, rtol / 100)`).
    pub momentum_residual: f64,
    /// Times the outer CG restarted from the true residual: the recursively updated velocity
    /// had drifted from `A^{-1}(F - B^T p)` (inexact inner solves).
    pub restarts: usize,
    /// Of `seconds`: in the velocity solves (MINRES: the velocity preconditioner), and in the
    /// pressure preconditioner.
    pub inner_seconds: f64,
    /// Of `seconds`: in the pressure preconditioner.
    pub pressure_seconds: f64,
    /// The block solvers, of `inner_seconds`: in the particle blocks (`stokes::local`).
    pub block_seconds: f64,
}

impl StokesInfo {
    /// The report of a solve whose load and wall data vanish (u = 0, p = 0), after `inner`
    /// velocity iterations taking `inner_seconds`.
    fn zero_load(t0: Instant, inner: usize, inner_seconds: f64) -> StokesInfo {
        StokesInfo {
            outer_iterations: 0,
            inner_iterations: inner,
            residual: 0.0,
            seconds: t0.elapsed().as_secs_f64(),
            divergence: 0.0,
            boundary_flux: 0.0,
            momentum_residual: 0.0,
            restarts: 0,
            inner_seconds,
            pressure_seconds: 0.0,
            block_seconds: 0.0,
        }
    }
}

/// Where a solve failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StokesPhase {
    /// While setting up the solver.
    Setup,
    /// The input data failed its checks (e.g. a value that is not finite).
    Input,
    /// In the outer (pressure or block) iteration.
    OuterCg,
    /// In an inner velocity solve.
    InnerVelocity,
    /// In the pressure preconditioner.
    PressurePreconditioner,
}

impl fmt::Display for StokesPhase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = match self {
            StokesPhase::Setup => "set-up",
            StokesPhase::Input => "input check",
            StokesPhase::OuterCg => "outer (pressure) CG",
            StokesPhase::InnerVelocity => "inner velocity solve",
            StokesPhase::PressurePreconditioner => "pressure preconditioner",
        };
        f.write_str(s)
    }
}

/// Why a Stokes solve failed: where, at which outer iteration, the residual and a message.
#[derive(Clone, Debug)]
pub struct StokesError {
    /// Where the solve failed.
    pub phase: StokesPhase,
    /// Outer iteration at which it happened (0 = before the first).
    pub iteration: usize,
    /// The relevant relative residual (outer, or the inner solve's), NaN when none.
    pub residual: f64,
    /// What went wrong, in words.
    pub detail: String,
}

impl fmt::Display for StokesError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "Stokes solver failed in the {} at outer iteration {} (relative residual {:.3e}): {}",
            self.phase, self.iteration, self.residual, self.detail
        )
    }
}

impl std::error::Error for StokesError {}

fn err(phase: StokesPhase, iteration: usize, residual: f64, detail: String) -> StokesError {
    StokesError {
        phase,
        iteration,
        residual,
        detail,
    }
}

/// Unit-cube reference data of the Taylor-Hood kernels that [`CellReference`] does not have,
/// per reflection pattern r: the P2 mass matrix, and on the eight cell corners (the P1 nodes)
/// the P1 mass, the P1 axis stiffness and the divergence coupling to the 27 P2 block nodes.
struct TaylorHoodReference {
    mass2: Vec<Box<CellMatrix>>,
    mass1: [[[f64; 8]; 8]; 8],
    stiff1: [[[[f64; 8]; 8]; 3]; 8],
    /// `div[r][c][k][l] = -int_cube lambda_k d_c phi_l`.
    div: [[[[f64; 27]; 8]; 3]; 8],
    /// Coupled columns of corner k: `p1_mask[r][k]` over corners, `p2_mask[r][k]` over block nodes.
    p1_mask: [[u32; 8]; 8],
    p2_mask: [[u32; 8]; 8],
}

fn corner_of_block(l: usize) -> usize {
    let b = block_coords(l);
    b[0] / 2 + 2 * (b[1] / 2) + 4 * (b[2] / 2)
}

impl TaylorHoodReference {
    fn new() -> Self {
        let mut s = TaylorHoodReference {
            mass2: (0..8).map(|_| Box::new([[0.0; 27]; 27])).collect(),
            mass1: [[[0.0; 8]; 8]; 8],
            stiff1: [[[[0.0; 8]; 8]; 3]; 8],
            div: [[[[0.0; 27]; 8]; 3]; 8],
            p1_mask: [[0; 8]; 8],
            p2_mask: [[0; 8]; 8],
        };
        // Degree 5: exact for P2 x P2 and P1 x grad P2.
        let rule = fem::tet_rule_collapsed(4);
        for r in 0..8 {
            for t in 0..6 {
                let g = fem::tet_geom([1.0; 3], r, t);
                let nodes = tet_block_nodes(r, t);
                let corners: Vec<usize> = nodes[..4].iter().map(|&l| corner_of_block(l)).collect();
                for a in 0..4 {
                    for b in 0..4 {
                        let (ka, kb) = (corners[a], corners[b]);
                        s.p1_mask[r][ka] |= 1 << kb;
                        let delta = if a == b { 2.0 } else { 1.0 };
                        s.mass1[r][ka][kb] += g.volume / 20.0 * delta;
                        for k in 0..3 {
                            s.stiff1[r][k][ka][kb] +=
                                g.volume * g.grad_bary[a][k] * g.grad_bary[b][k];
                        }
                    }
                    for &l in &nodes {
                        s.p2_mask[r][corners[a]] |= 1 << l;
                    }
                }
                for &(l, w) in &rule {
                    let phi = fem::p2_values(l);
                    let gr = fem::p2_grads(&g, l);
                    let wv = w * g.volume;
                    for i in 0..10 {
                        for j in 0..10 {
                            s.mass2[r][nodes[i]][nodes[j]] += wv * phi[i] * phi[j];
                        }
                        for a in 0..4 {
                            for c in 0..3 {
                                s.div[r][c][corners[a]][nodes[i]] -= wv * l[a] * gr[i][c];
                            }
                        }
                    }
                }
            }
        }
        s
    }
}

/// Matrices whose rows are the P1 test functions (vertices), gathered from the at most eight
/// cells around each vertex; columns are P1 nodes or (`p2_cols`) P2 nodes. `value(cell, corner,
/// local)` gives the K matrices' entries of one cell for the row's corner and a local column
/// (a corner, or a block node) among `masks[reflection][corner]`.
fn gather_vertex_rows<const K: usize, F>(
    mesh: &Mesh,
    p2_cols: bool,
    masks: &[[u32; 8]; 8],
    value: F,
) -> Vec<Csr>
where
    F: Fn([usize; 3], usize, usize) -> [f64; K] + Sync,
{
    let d1 = mesh.p1_dims();
    let span = if p2_cols { 5 } else { 3 };
    let ncols = if p2_cols { mesh.n_p2() } else { mesh.n_p1() };
    let rows: Vec<(Vec<u32>, Vec<[f64; K]>)> = (0..mesh.n_p1())
        .into_par_iter()
        .map(|row| {
            let v = [row % d1[0], (row / d1[0]) % d1[1], row / (d1[0] * d1[1])];
            let (acc, used) = vertex_row(mesh, p2_cols, masks, &value, row);
            // Offsets in (z, y, x) order are columns in increasing order.
            let mut cols = Vec::new();
            let mut vals = Vec::new();
            for idx in 0..span * span * span {
                if used[idx] {
                    let o = [idx % span, (idx / span) % span, idx / (span * span)];
                    let col = if p2_cols {
                        mesh.p2_index([
                            2 * v[0] + o[0] - 2,
                            2 * v[1] + o[1] - 2,
                            2 * v[2] + o[2] - 2,
                        ])
                    } else {
                        mesh.p1_index([v[0] + o[0] - 1, v[1] + o[1] - 1, v[2] + o[2] - 1])
                    };
                    cols.push(col as u32);
                    vals.push(acc[idx]);
                }
            }
            (cols, vals)
        })
        .collect();
    let mut row_ptr = Vec::with_capacity(rows.len() + 1);
    row_ptr.push(0usize);
    for (c, _) in &rows {
        row_ptr.push(row_ptr.last().unwrap() + c.len());
    }
    let col_idx: Vec<u32> = rows.iter().flat_map(|(c, _)| c.iter().copied()).collect();
    (0..K)
        .map(|k| Csr {
            nrows: mesh.n_p1(),
            ncols,
            row_ptr: row_ptr.clone(),
            col_idx: col_idx.clone(),
            vals: rows
                .iter()
                .flat_map(|(_, v)| v.iter().map(move |x| x[k]))
                .collect(),
        })
        .collect()
}

/// One row of [`gather_vertex_rows`]: the K entries at each column offset `idx` (in (z, y, x)
/// order, `span^3` of them) and whether the row has that column.
fn vertex_row<const K: usize, F>(
    mesh: &Mesh,
    p2_cols: bool,
    masks: &[[u32; 8]; 8],
    value: &F,
    row: usize,
) -> ([[f64; K]; 125], [bool; 125])
where
    F: Fn([usize; 3], usize, usize) -> [f64; K],
{
    let n = mesh.cells();
    let d1 = mesh.p1_dims();
    let span = if p2_cols { 5 } else { 3 };
    let v = [row % d1[0], (row / d1[0]) % d1[1], row / (d1[0] * d1[1])];
    let mut acc = [[0.0; K]; 125];
    let mut used = [false; 125];
    for cz in v[2].saturating_sub(1)..(v[2] + 1).min(n[2]) {
        for cy in v[1].saturating_sub(1)..(v[1] + 1).min(n[1]) {
            for cx in v[0].saturating_sub(1)..(v[0] + 1).min(n[0]) {
                let c = [cx, cy, cz];
                let corner = (v[0] - cx) + 2 * (v[1] - cy) + 4 * (v[2] - cz);
                let mut m = masks[Mesh::reflection(c)][corner];
                while m != 0 {
                    let l = m.trailing_zeros() as usize;
                    m &= m - 1;
                    // Offset of the column from the row's node, shifted to be >= 0.
                    let o = if p2_cols {
                        let b = block_coords(l);
                        [
                            2 * c[0] + b[0] + 2 - 2 * v[0],
                            2 * c[1] + b[1] + 2 - 2 * v[1],
                            2 * c[2] + b[2] + 2 - 2 * v[2],
                        ]
                    } else {
                        let b = corner_offset(l);
                        [
                            c[0] + b[0] + 1 - v[0],
                            c[1] + b[1] + 1 - v[1],
                            c[2] + b[2] + 1 - v[2],
                        ]
                    };
                    let idx = o[0] + span * (o[1] + span * o[2]);
                    let val = value(c, corner, l);
                    for k in 0..K {
                        acc[idx][k] += val[k];
                    }
                    used[idx] = true;
                }
            }
        }
    }
    (acc, used)
}

/// The spheres each cell may meet, for [`pressure_weights`]: per cell `list[ptr[c]..ptr[c +
/// 1]]`, every sphere whose bounding box grown by the largest cell half-diagonal reaches the
/// cell (a superset of those within `r + half` of the cell's middle). Built by a pass over
/// each sphere's box of cells, so the cost is the cells plus the particles times the cells
/// each covers, not their product; the buffers keep their capacity.
#[derive(Default)]
struct CellSpheres {
    ptr: Vec<u32>,
    list: Vec<u32>,
    half_max: f64,
    /// The narrowest cell along each axis: the most cells a sphere's box can cover, to which
    /// `list` is reserved, so that a sphere moving to finer cells does not allocate.
    min_width: [f64; 3],
}

impl CellSpheres {
    /// The cells along axis `k` whose interval meets `[lo, hi]`.
    fn cell_range(mesh: &Mesh, k: usize, lo: f64, hi: f64) -> std::ops::Range<usize> {
        let lines = &mesh.axes[k].lines;
        let n = lines.len() - 1;
        let first = lines.partition_point(|&x| x <= lo).saturating_sub(1).min(n);
        let last = lines.partition_point(|&x| x < hi).min(n);
        first..last.max(first)
    }

    /// `f(sphere, cell)` for every cell of each sphere's grown box, sphere by sphere.
    fn each_cell(
        mesh: &Mesh,
        half_max: f64,
        spheres: &[([f64; 3], f64)],
        mut f: impl FnMut(u32, usize),
    ) {
        let n = mesh.cells();
        for (i, (ctr, r)) in spheres.iter().enumerate() {
            let reach = r + half_max;
            let range = |k: usize| Self::cell_range(mesh, k, ctr[k] - reach, ctr[k] + reach);
            for cz in range(2) {
                for cy in range(1) {
                    for cx in range(0) {
                        f(i as u32, cx + n[0] * (cy + n[1] * cz));
                    }
                }
            }
        }
    }

    fn build(&mut self, mesh: &Mesh, spheres: &[([f64; 3], f64)]) {
        if self.half_max == 0.0 {
            let n = mesh.cells();
            let w = |k: usize| (0..n[k]).map(|i| mesh.axes[k].width(i)).fold(0.0, f64::max);
            self.half_max = 0.5 * (w(0) * w(0) + w(1) * w(1) + w(2) * w(2)).sqrt();
            self.min_width = std::array::from_fn(|k| {
                (0..n[k])
                    .map(|i| mesh.axes[k].width(i))
                    .fold(f64::INFINITY, f64::min)
            });
        }
        let most: usize = spheres
            .iter()
            .map(|(_, r)| {
                let reach = r + self.half_max;
                (0..3)
                    .map(|k| {
                        ((2.0 * reach / self.min_width[k]).ceil() as usize + 2).min(mesh.cells()[k])
                    })
                    .product::<usize>()
            })
            .sum();
        let nc = mesh.n_cells();
        let (ptr, list) = (&mut self.ptr, &mut self.list);
        // A counting sort of the (sphere, cell) pairs by cell.
        ptr.clear();
        ptr.resize(nc + 1, 0);
        Self::each_cell(mesh, self.half_max, spheres, |_, c| ptr[c + 1] += 1);
        for c in 0..nc {
            ptr[c + 1] += ptr[c];
        }
        list.clear();
        list.reserve(most);
        list.resize(ptr[nc] as usize, 0);
        Self::each_cell(mesh, self.half_max, spheres, |i, c| {
            list[ptr[c] as usize] = i;
            ptr[c] += 1;
        });
        for c in (1..=nc).rev() {
            ptr[c] = ptr[c - 1];
        }
        ptr[0] = 0;
    }
}

/// The pressure Laplacian's cell weights `1 / (1 + kappa phi)` for the particles `spheres`
/// (`phi` the volume fraction inside them, from 4^3 sub-points; each cell tests only the
/// spheres `near` lists for it, cells with none are weight 1), written into `coeff`; `rows`
/// gets the sorted vertex rows of the cells whose weight changed.
fn pressure_weights(
    mesh: &Mesh,
    spheres: &[([f64; 3], f64)],
    kappa: f64,
    near: &mut CellSpheres,
    coeff: &mut [f64],
    rows: &mut Vec<usize>,
) {
    near.build(mesh, spheres);
    let n = mesh.cells();
    let d1 = mesh.p1_dims();
    rows.clear();
    for cz in 0..n[2] {
        for cy in 0..n[1] {
            for cx in 0..n[0] {
                let c = [cx, cy, cz];
                let k = mesh.cell_index(c);
                let cand = &near.list[near.ptr[k] as usize..near.ptr[k + 1] as usize];
                let mut inside = 0usize;
                if !cand.is_empty() {
                    let (o, h) = (mesh.cell_origin(c), mesh.cell_widths(c));
                    let half = 0.5 * (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt();
                    let mid = [o[0] + 0.5 * h[0], o[1] + 0.5 * h[1], o[2] + 0.5 * h[2]];
                    let near = cand.iter().any(|&i| {
                        let (ctr, r) = spheres[i as usize];
                        let d = [mid[0] - ctr[0], mid[1] - ctr[1], mid[2] - ctr[2]];
                        (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() < r + half
                    });
                    for q in 0..if near { 64 } else { 0 } {
                        let x = [
                            o[0] + (0.125 + 0.25 * (q % 4) as f64) * h[0],
                            o[1] + (0.125 + 0.25 * ((q / 4) % 4) as f64) * h[1],
                            o[2] + (0.125 + 0.25 * (q / 16) as f64) * h[2],
                        ];
                        if cand.iter().any(|&i| {
                            let (ctr, r) = spheres[i as usize];
                            let d = [x[0] - ctr[0], x[1] - ctr[1], x[2] - ctr[2]];
                            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r * r
                        }) {
                            inside += 1;
                        }
                    }
                }
                let w = 1.0 / (1.0 + kappa * inside as f64 / 64.0);
                if coeff[k] != w {
                    coeff[k] = w;
                    // The cell's eight vertices: the rows its weight enters.
                    for corner in 0..8 {
                        let v = [
                            cx + (corner & 1),
                            cy + ((corner >> 1) & 1),
                            cz + (corner >> 2),
                        ];
                        rows.push(v[0] + d1[0] * (v[1] + d1[1] * v[2]));
                    }
                }
            }
        }
    }
    rows.sort_unstable();
    rows.dedup();
}

/// The rows `rows` of the pressure Laplacian with a weight per cell (`coeff`: the particle
/// weights of [`Stokes::set_particle_regions`]), written in place into `vals`, laid out by the
/// `row_ptr` of [`gather_vertex_rows`]; serial (the rows around the particles: a few hundred a
/// step), nothing allocated. Each row is a fixed-order sum over its cells, so rewriting some
/// rows gives the bits a whole regather would.
fn weighted_laplacian_rows(
    mesh: &Mesh,
    coeff: &[f64],
    stiff1: &[[[[f64; 8]; 8]; 3]; 8],
    mask: &[[u32; 8]; 8],
    rows: &[usize],
    row_ptr: &[usize],
    vals: &mut [f64],
) {
    let value = |c: [usize; 3], k: usize, m: usize| {
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        let v = h[0] * h[1] * h[2] * coeff[mesh.cell_index(c)];
        let s = &stiff1[r];
        [v / (h[0] * h[0]) * s[0][k][m]
            + v / (h[1] * h[1]) * s[1][k][m]
            + v / (h[2] * h[2]) * s[2][k][m]]
    };
    for &row in rows {
        let (acc, used) = vertex_row(mesh, false, mask, &value, row);
        let out = &mut vals[row_ptr[row]..row_ptr[row + 1]];
        let mut pos = 0;
        for idx in 0..27 {
            // The 3^3 column offsets of a P1 row, as `vertex_row` numbers them.
            if used[idx] {
                out[pos] = acc[idx][0];
                pos += 1;
            }
        }
        assert_eq!(pos, out.len(), "regather: pattern changed");
    }
}

/// The P1 vertices on the outlet wall, by vertex (empty without an outlet).
fn outlet_vertices(mesh: &Mesh, outlet: Option<Wall>) -> Vec<bool> {
    let Some(w) = outlet else {
        return Vec::new();
    };
    let dims = mesh.p1_dims();
    let (a, at) = (w.axis(), if w.is_upper() { dims[w.axis()] - 1 } else { 0 });
    let mut mark = vec![false; mesh.n_p1()];
    for i in 0..dims[0] {
        for j in 0..dims[1] {
            for k in 0..dims[2] {
                if [i, j, k][a] == at {
                    mark[mesh.p1_index([i, j, k])] = true;
                }
            }
        }
    }
    mark
}

/// The Dirichlet condition `p = 0` on the marked vertices of the pressure Laplacian, in the
/// rows `rows` of the matrix (`row_ptr`, `cols`, `vals`): a marked row keeps only its diagonal,
/// every other row loses its marked columns, so the matrix stays symmetric and positive
/// definite with the diagonal's scale (the V-cycle's smoother and coarse levels see the
/// Laplacian of the free vertices and a diagonal on the outlet).
fn pressure_dirichlet(
    row_ptr: &[usize],
    cols: &[u32],
    vals: &mut [f64],
    rows: &[usize],
    marked: &[bool],
) {
    for &r in rows {
        for e in row_ptr[r]..row_ptr[r + 1] {
            let c = cols[e] as usize;
            if c != r && (marked[r] || marked[c]) {
                vals[e] = 0.0;
            }
        }
    }
}

/// Runs `rows(first, y0, y1, y2)` over the three component slices of `y` (each `n` long) in
/// row chunks: in parallel when `par`, else in one call.
fn row_chunks3<F>(y: &mut [f64], n: usize, par: bool, rows: F)
where
    F: Fn(usize, &mut [f64], &mut [f64], &mut [f64]) + Sync,
{
    let (y0, rest) = y.split_at_mut(n);
    let (y1, y2) = rest.split_at_mut(n);
    chunks3([y0, y1, y2], par, rows);
}

/// [`row_chunks3`] on three separate slices of one length.
fn chunks3<F>(y: [&mut [f64]; 3], par: bool, rows: F)
where
    F: Fn(usize, &mut [f64], &mut [f64], &mut [f64]) + Sync,
{
    let [y0, y1, y2] = y;
    if !par {
        rows(0, y0, y1, y2);
        return;
    }
    let chunk = crate::linalg::par_chunk(y0.len());
    y0.par_chunks_mut(chunk)
        .zip(y1.par_chunks_mut(chunk))
        .zip(y2.par_chunks_mut(chunk))
        .enumerate()
        .for_each(|(ci, ((a0, a1), a2))| rows(ci * chunk, a0, a1, a2));
}

/// The same scalar matrix applied to the three thirds of a vector, reading the matrix once.
struct Block3<'a>(&'a Csr);

impl LinOp for Block3<'_> {
    fn nrows(&self) -> usize {
        3 * self.0.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        pass::velocity_pass(self.0, x, y);
    }
}

impl Block3<'_> {
    /// The pass on the components as stored (one after the other: three loads and three
    /// multiply-adds per entry), as before `stokes::pass`; kept for `depsim bench --limits`.
    fn apply_planar(&self, x: &[f64], y: &mut [f64]) {
        let n = self.0.nrows;
        assert!(x.len() == 3 * n && y.len() == 3 * n);
        let (x0, rest) = x.split_at(n);
        let (x1, x2) = rest.split_at(n);
        let (y0, rest) = y.split_at_mut(n);
        let (y1, y2) = rest.split_at_mut(n);
        planar_product(self.0, [x0, x1, x2], 1.0, [y0, y1, y2]);
    }
}

/// `y_c = s A x_c` for three planar components, the matrix read once (rows in parallel chunks).
fn planar_product(a: &Csr, x: [&[f64]; 3], s: f64, y: [&mut [f64]; 3]) {
    let n = a.nrows;
    let [x0, x1, x2] = x;
    let rows = |first: usize, a0: &mut [f64], a1: &mut [f64], a2: &mut [f64]| {
        for k in 0..a0.len() {
            let i = first + k;
            let (b, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
            let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
            for (&c, &v) in a.col_idx[b..e].iter().zip(&a.vals[b..e]) {
                let j = c as usize;
                s0 += v * x0[j];
                s1 += v * x1[j];
                s2 += v * x2[j];
            }
            a0[k] = s * s0;
            a1[k] = s * s1;
            a2[k] = s * s2;
        }
    };
    chunks3(y, crate::linalg::use_par(n), rows);
}

/// `Block3` plus the rigid-particle operator (which couples the components).
struct WithRigid<'a>(&'a Csr, &'a RigidOperator);

impl LinOp for WithRigid<'_> {
    fn nrows(&self) -> usize {
        3 * self.0.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        Block3(self.0).apply(x, y);
        self.1.apply_add(x, y);
    }
}

/// `z_i = d_{i mod n} r_i`: Jacobi for one component or for the block of three.
struct DiagPre<'a>(&'a [f64]);

impl Preconditioner for DiagPre<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let n = self.0.len();
        for (zc, rc) in z.chunks_mut(n).zip(r.chunks(n)) {
            if rc.len() >= 20_000 && rayon::current_num_threads() > 1 {
                zc.par_chunks_mut(4096)
                    .zip(rc.par_chunks(4096))
                    .zip(self.0.par_chunks(4096))
                    .for_each(|((z, r), d)| {
                        for k in 0..z.len() {
                            z[k] = d[k] * r[k];
                        }
                    });
            } else {
                for k in 0..zc.len() {
                    zc[k] = self.0[k] * rc[k];
                }
            }
        }
    }
}

/// A V-cycle on each third of a block vector.
struct BlockMg<'a>(&'a mut Multigrid);

impl Preconditioner for BlockMg<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let n = r.len() / 3;
        for (zc, rc) in z.chunks_mut(n).zip(r.chunks(n)) {
            self.0.apply(rc, zc);
        }
    }
}

/// The inner solver `A_sys x = b` for the three velocity components at once (x, b: 3 n2).
struct VelocitySolver {
    a: Csr,
    /// The single-precision copy of `a` for the MINRES polynomial (`compact_polynomial`).
    compact: Option<pass::Compact>,
    inv_diag: Vec<f64>,
    /// The diagonal of `a` without the rigid-particle operator.
    base_diag: Vec<f64>,
    /// Workspace of `set_rigid` (the diagonal with the rigid operator's part).
    diag_work: Vec<f64>,
    /// The rigid-body constraint of the particles, added to `a` (see
    /// [`crate::particles::RigidOperator`]); with it the inner solve is the block Jacobi CG.
    rigid: Option<RigidOperator>,
    mg: Option<Multigrid>,
    block: bool,
    ws3: CgWorkspace,
    ws1: CgWorkspace,
    /// Wall time spent in `solve` since the counter was last reset.
    seconds: f64,
}

impl VelocitySolver {
    fn solve(&mut self, b: &[f64], x: &mut [f64], params: &CgParams) -> Result<CgInfo, SolveError> {
        let t = Instant::now();
        let r = self.solve_untimed(b, x, params);
        self.seconds += t.elapsed().as_secs_f64();
        r
    }

    fn solve_untimed(
        &mut self,
        b: &[f64],
        x: &mut [f64],
        params: &CgParams,
    ) -> Result<CgInfo, SolveError> {
        if let Some(rigid) = self.rigid.as_ref() {
            let op = WithRigid(&self.a, rigid);
            return pcg(
                &op,
                &mut DiagPre(&self.inv_diag),
                b,
                x,
                params,
                &mut self.ws3,
            );
        }
        if self.block {
            let op = Block3(&self.a);
            match self.mg.as_mut() {
                Some(mg) => pcg(&op, &mut BlockMg(mg), b, x, params, &mut self.ws3),
                None => pcg(
                    &op,
                    &mut DiagPre(&self.inv_diag),
                    b,
                    x,
                    params,
                    &mut self.ws3,
                ),
            }
        } else {
            let n = self.a.nrows;
            let mut total = CgInfo {
                iterations: 0,
                residual: 0.0,
                initial_residual: 0.0,
            };
            for (bc, xc) in b.chunks(n).zip(x.chunks_mut(n)) {
                let info = match self.mg.as_mut() {
                    Some(mg) => pcg(&self.a, mg, bc, xc, params, &mut self.ws1),
                    None => pcg(
                        &self.a,
                        &mut DiagPre(&self.inv_diag),
                        bc,
                        xc,
                        params,
                        &mut self.ws1,
                    ),
                }?;
                total.iterations += info.iterations;
                total.residual = total.residual.max(info.residual);
                total.initial_residual = total.initial_residual.max(info.initial_residual);
            }
            Ok(total)
        }
    }
}

/// Work vectors of [`Stokes::solve`], allocated once.
struct Work {
    /// Velocity and load, three components concatenated (3 n2).
    u: Vec<f64>,
    f: Vec<f64>,
    /// Right-hand side and solution of the inner solves (3 n2).
    rhs: Vec<f64>,
    sol: Vec<f64>,
    /// Pressure-space vectors (n1).
    r: Vec<f64>,
    g: Vec<f64>,
    w: Vec<f64>,
    sw: Vec<f64>,
    t1: Vec<f64>,
    t2: Vec<f64>,
}

/// The generalised Stokes solver on one mesh for fixed alpha and nu.
pub struct Stokes {
    mesh: Mesh,
    alpha: f64,
    nu: f64,
    opts: StokesOptions,
    n2: usize,
    n1: usize,
    boundary: Vec<usize>,
    /// Consistent P2 mass matrix (no boundary conditions).
    mass: Csr,
    /// `alpha M + nu K` before elimination.
    a_raw: Csr,
    velocity: VelocitySolver,
    /// `B_c` (n1 x n2) and their transposes.
    b: [Csr; 3],
    bt: [Csr; 3],
    /// `m = M_p 1` (the integral of each P1 basis function) and the box volume.
    pmass: Vec<f64>,
    volume: f64,
    /// Exact (Cholesky) solves with M_p and with L_p pinned at vertex 0: Uzawa's pressure
    /// preconditioner, and the block methods' with `exact_pressure`; `None` otherwise (the
    /// V-cycle `lp_mg` replaces them; a factorisation took 0.25 s at 32x16x32).
    mp: Option<Multigrid>,
    lp: Option<Multigrid>,
    /// The P1 mass matrix, its Jacobi preconditioner and CG work: `M_p^{-1}` of the divergence
    /// report (`StokesInfo::divergence`, [`mass_inverse`]), for every method.
    mp_mat: Csr,
    mp_jacobi: crate::linalg::cg::Jacobi,
    mp_ws: CgWorkspace,
    /// MINRES path: V-cycle on the pinned P1 Laplacian (None: exact solves), its coefficient
    /// per cell (`1 / (1 + kappa chi)`, chi = 1 for cells whose centre lies in a particle) and
    /// the reference data to reassemble it.
    lp_mg: Option<Multigrid>,
    /// `work.rhs` holds `Ã work.u` from [`Stokes::energy_scale`], for the block solvers' first
    /// residual to take instead of a pass of its own (cleared by that residual).
    au_in_rhs: bool,
    lp_coeff: Vec<f64>,
    /// The P1 rows (vertices of the cells) whose Laplacian weights changed at the last
    /// [`Stokes::set_particle_regions`], sized for every vertex so that it never allocates.
    lp_rows: Vec<usize>,
    /// The spheres each cell may meet, for the weights.
    lp_near: CellSpheres,
    th_stiff1: Box<[[[[f64; 8]; 8]; 3]; 8]>,
    th_p1_mask: [[u32; 8]; 8],
    work: Work,
    /// Wall nodes (velocity data), by P2 node.
    fixed: Vec<bool>,
    /// A traction-free outlet (`StokesOptions::outlet`): the pressure is unique, nothing is
    /// projected; `p_outlet` marks the P1 vertices on it (the Laplacian's Dirichlet vertices;
    /// empty without an outlet).
    open: bool,
    p_outlet: Vec<bool>,
    /// Work of the MINRES path, allocated at its first solve.
    block: Option<block::BlockWork>,
    local: local::LocalBlocks,
    setup_seconds: f64,
    pressure_seconds: f64,
}

impl Stokes {
    /// Pattern, matrices (A, M, B, M_p, L_p), Dirichlet elimination on all walls, the inner
    /// preconditioner and the two pressure Cholesky factorisations.
    pub fn new(
        mesh: &Mesh,
        alpha: f64,
        nu: f64,
        opts: StokesOptions,
    ) -> Result<Stokes, StokesError> {
        let t0 = Instant::now();
        let setup_err = |d: String| err(StokesPhase::Setup, 0, f64::NAN, d);
        if !(alpha.is_finite() && nu.is_finite() && alpha >= 0.0 && nu >= 0.0 && alpha + nu > 0.0) {
            return Err(setup_err(format!(
                "alpha = {alpha}, nu = {nu}: both must be finite and >= 0, not both 0"
            )));
        }
        if !(opts.rtol > 0.0 && opts.inner_rtol > 0.0) {
            return Err(setup_err(format!(
                "rtol = {}, inner_rtol = {}: both must be > 0",
                opts.rtol, opts.inner_rtol
            )));
        }
        let mesh = mesh.clone();
        let (n1, n2) = (mesh.n_p1(), mesh.n_p2());
        let reference = CellReference::new();
        let scatter = Scatter::new(&reference);
        let pattern = P2Pattern::new(&mesh, &reference);
        let th = TaylorHoodReference::new();

        let TaylorHoodMatrices {
            mass,
            a_raw,
            b,
            mp: mp_mat,
            lp: mut lp_mat,
        } = assemble_taylor_hood(&mesh, alpha, nu, &reference, &scatter, &pattern, &th);
        let mut boundary: Vec<usize> = Wall::ALL
            .iter()
            .filter(|&&w| Some(w) != opts.outlet)
            .flat_map(|&w| mesh.wall_nodes(w))
            .collect();
        boundary.sort_unstable();
        boundary.dedup();
        let mut fixed = vec![false; n2];
        for &i in &boundary {
            fixed[i] = true;
        }
        let bc = Dirichlet {
            fixed: fixed.clone(),
            value: vec![0.0; n2],
        };
        let mut a_sys = pattern.matrix.clone();
        let mut dummy = vec![0.0; n2];
        assembly::eliminate_dirichlet(
            &pattern.matrix,
            &a_raw.vals,
            &vec![0.0; n2],
            &bc,
            &mut a_sys.vals,
            &mut dummy,
        );
        let diag = a_sys.diagonal();
        if let Some((i, d)) = diag
            .iter()
            .enumerate()
            .find(|(_, d)| d.is_nan() || **d <= 0.0)
        {
            return Err(setup_err(format!("diagonal of A at node {i} is {d}")));
        }
        let inv_diag: Vec<f64> = diag.iter().map(|d| 1.0 / d).collect();
        let mg = match opts.inner_preconditioner {
            InnerPreconditioner::Jacobi => None,
            InnerPreconditioner::Multigrid => Some(
                crate::electrostatics::build_multigrid(
                    &mesh,
                    a_sys.clone(),
                    &bc,
                    &MultigridParams::default(),
                )
                .map_err(|e| setup_err(e.to_string()))?,
            ),
        };

        let mut bt = [b[0].transpose(), b[1].transpose(), b[2].transpose()];
        // Wall rows of B^T are never used (the walls carry data, not unknowns): zero them once.
        for m in &mut bt {
            for &i in &boundary {
                let (s0, e0) = (m.row_ptr[i], m.row_ptr[i + 1]);
                m.vals[s0..e0].fill(0.0);
            }
        }
        let p_outlet = outlet_vertices(&mesh, opts.outlet);
        if opts.outlet.is_some() {
            let rows: Vec<usize> = (0..n1).collect();
            pressure_dirichlet(
                &lp_mat.row_ptr,
                &lp_mat.col_idx,
                &mut lp_mat.vals,
                &rows,
                &p_outlet,
            );
        }
        let pmass: Vec<f64> = (0..n1).map(|i| mp_mat.row_vals(i).iter().sum()).collect();
        let volume: f64 = pmass.iter().sum();
        // Both the V-cycle and the direct solve of the Uzawa path work on the singular Neumann
        // Laplacian, pinned at vertex 0 of their coarsest level (`MultigridParams::pin_coarse`;
        // for the direct solve that is the only level).
        let pre_err = |e: crate::linalg::MgError| {
            err(
                StokesPhase::PressurePreconditioner,
                0,
                f64::NAN,
                e.to_string(),
            )
        };
        let direct = MultigridParams::default();
        // MINRES and GMRES: a V-cycle on the Neumann Laplacian (P1 -> coarser P1 while the
        // cells halve), its coarsest level pinned at its vertex 0. Pinning vertex 0 of the
        // fine level instead (as before) made the V-cycle's output lose the mesh's mirror
        // symmetry near that vertex (2.8e-2 of its size on 12^3 cells once the V-cycle had
        // two levels; `particle_blocks_are_mirror_equivariant`); a constant from the pinned
        // coarse solve is removed by the projection after it.
        // The coarsest level at most PRESSURE_COARSE_MAX dofs: the time loop refactorises it
        // whenever a particle changes the Laplacian's weights (nearly every step), and a
        // Cholesky of 2601 dofs (32x16x32 with the multigrid default 3000) took 5 ms of the
        // 10 ms refresh; with 405 dofs the Stokes step's set-up is 6 ms shorter
        // (docs/BENCHMARKS.md, coupled step).
        // With an outlet the Laplacian has its Dirichlet vertices and is not singular.
        let pressure_mg = MultigridParams {
            coarse_max_dofs: PRESSURE_COARSE_MAX,
            pin_coarse: opts.outlet.is_none(),
            ..MultigridParams::default()
        };
        let lp_mg = if opts.method.is_block() && !opts.exact_pressure {
            let mut ps = Vec::new();
            let mut cells = mesh.cells();
            let mut dofs = n1;
            // Halving where every axis has an even cell count (the nested P1 spaces), else the
            // uneven trilinear coarsening (an odd axis keeps its last line: 51 -> 26 cells).
            while cells.iter().all(|&c| c >= 2) && dofs > pressure_mg.coarse_max_dofs {
                if cells.iter().all(|&c| c % 2 == 0) {
                    ps.push(assembly::prolongation_p1_coarse(cells));
                    cells = [cells[0] / 2, cells[1] / 2, cells[2] / 2];
                } else {
                    let (p, coarse) = assembly::prolongation_q1_uneven(cells);
                    ps.push(p);
                    cells = coarse;
                }
                dofs = (cells[0] + 1) * (cells[1] + 1) * (cells[2] + 1);
            }
            Some(Multigrid::new(lp_mat.clone(), ps, &pressure_mg).map_err(pre_err)?)
        } else {
            None
        };
        let (mp, lp) = if lp_mg.is_none() {
            (
                Some(Multigrid::new(mp_mat.clone(), vec![], &direct).map_err(pre_err)?),
                Some(Multigrid::new(lp_mat, vec![], &pressure_mg).map_err(pre_err)?),
            )
        } else {
            (None, None)
        };
        let mp_jacobi = crate::linalg::cg::Jacobi::new(&mp_mat);

        let block = opts.block_inner;
        Ok(Stokes {
            alpha,
            nu,
            n1,
            n2,
            boundary,
            mass,
            a_raw,
            velocity: VelocitySolver {
                compact: if opts.method.is_block() && opts.compact_polynomial {
                    pass::Compact::new(&a_sys)
                } else {
                    None
                },
                a: a_sys,
                inv_diag,
                base_diag: diag.clone(),
                diag_work: diag.clone(),
                rigid: None,
                mg,
                block,
                ws3: CgWorkspace::new(if block { 3 * n2 } else { 1 }),
                ws1: CgWorkspace::new(if block { 1 } else { n2 }),
                seconds: 0.0,
            },
            b,
            bt,
            pmass,
            volume,
            mp,
            lp,
            lp_mg,
            mp_ws: CgWorkspace::new(n1),
            mp_jacobi,
            mp_mat,
            au_in_rhs: false,
            lp_coeff: vec![1.0; mesh.n_cells()],
            lp_rows: Vec::with_capacity(8 * mesh.n_cells()),
            lp_near: CellSpheres::default(),
            th_stiff1: Box::new(th.stiff1),
            th_p1_mask: th.p1_mask,
            work: Work {
                u: vec![0.0; 3 * n2],
                f: vec![0.0; 3 * n2],
                rhs: vec![0.0; 3 * n2],
                sol: vec![0.0; 3 * n2],
                r: vec![0.0; n1],
                g: vec![0.0; n1],
                w: vec![0.0; n1],
                sw: vec![0.0; n1],
                t1: vec![0.0; n1],
                t2: vec![0.0; n1],
            },
            mesh,
            open: opts.outlet.is_some(),
            p_outlet,
            opts,
            fixed,
            block: None,
            local: Default::default(),
            setup_seconds: t0.elapsed().as_secs_f64(),
            pressure_seconds: 0.0,
        })
    }

    /// Adds the rigid-body constraint of the particles (the penalty, excess inertia: see
    /// [`RigidOperator`]) to the velocity operator for the following solves, or removes it
    /// (`None`). The caller adds [`RigidOperator::rhs_add`] to the load. The inner solve is then
    /// the block CG with Jacobi, whatever `inner_preconditioner` says.
    pub fn set_rigid(&mut self, rigid: Option<RigidOperator>) {
        let v = &mut self.velocity;
        v.diag_work.copy_from_slice(&v.base_diag);
        if let Some(r) = rigid.as_ref() {
            r.add_diagonal(&mut v.diag_work);
        }
        v.inv_diag
            .iter_mut()
            .zip(&v.diag_work)
            .for_each(|(x, y)| *x = 1.0 / y);
        if rigid.is_none() {
            self.local.clear();
        }
        v.rigid = rigid;
        if let Some(b) = self.block.as_mut() {
            b.interval = None;
        }
    }

    /// [`Stokes::set_rigid`] with the operator in use (or an empty one) after `rebuild` has
    /// rebuilt it in place ([`RigidOperator::rebuild`]: its buffers are reused, so the time
    /// loop allocates nothing here).
    pub fn rebuild_rigid(&mut self, rebuild: impl FnOnce(&mut RigidOperator)) {
        let mut op = self.velocity.rigid.take().unwrap_or_default();
        rebuild(&mut op);
        self.set_rigid(Some(op));
    }

    /// MINRES path: the particles as spheres `(centre, radius)` with the rigid-body penalty
    /// `kappa` (relative to alpha) of [`Stokes::set_rigid`]. Inside a rigid particle the velocity
    /// block is `(1 + kappa) alpha M`, so the Schur complement is `1 + kappa` times smaller there
    /// than the Cahouet-Chabard operator assumes: the P1 Laplacian of the pressure
    /// preconditioner gets the coefficient `1 / (1 + kappa)` in the cells whose centre lies in a
    /// particle (reassembled and the V-cycle refreshed only when that set of cells changes).
    /// Measured: without it MINRES needed 3.3x the iterations of the particle-free problem.
    pub fn set_particle_regions(
        &mut self,
        spheres: &[([f64; 3], f64)],
        kappa: f64,
    ) -> Result<(), StokesError> {
        if self.lp_mg.is_none() {
            return Ok(());
        }
        // The particle blocks (velocity) and the pressure V-cycle's refresh are independent:
        // on two threads they run side by side (5.7 and 5.5 ms a step at 32x16x32 with two
        // particles; the prepare phase 12-15 ms instead of 17-18 one after the other:
        // docs/BENCHMARKS.md, coupled step).
        let Self {
            local,
            velocity,
            mesh,
            fixed,
            opts,
            lp_rows,
            lp_coeff,
            lp_near,
            lp_mg,
            th_stiff1,
            th_p1_mask,
            p_outlet,
            ..
        } = self;
        let blocks = || -> Result<(), StokesError> {
            match velocity.rigid.as_ref() {
                Some(r) if opts.particle_blocks => local
                    .update(mesh, &velocity.a, fixed, r, spheres)
                    .map_err(|e| {
                        err(
                            StokesPhase::InnerVelocity,
                            0,
                            f64::NAN,
                            format!("particle block of the velocity preconditioner: {e}"),
                        )
                    }),
                _ => {
                    local.clear();
                    Ok(())
                }
            }
        };
        let pressure = || -> Result<(), StokesError> {
            pressure_weights(mesh, spheres, kappa, lp_near, lp_coeff, lp_rows);
            if lp_rows.is_empty() {
                return Ok(());
            }
            // The rows of the changed cells' vertices reassembled into the V-cycle's fine
            // matrix in place (the pattern never changes; every other row is as it was, and
            // each row is what a whole regather would give, bit for bit: `vertex_row` sums
            // its cells in a fixed order), then the whole hierarchy refreshed.
            let mg = lp_mg.as_mut().unwrap();
            let (row_ptr, cols, vals) = mg.fine_parts_mut();
            weighted_laplacian_rows(
                mesh, lp_coeff, th_stiff1, th_p1_mask, lp_rows, row_ptr, vals,
            );
            if !p_outlet.is_empty() {
                pressure_dirichlet(row_ptr, cols, vals, lp_rows, p_outlet);
            }
            mg.refresh(true).map_err(|e| {
                err(
                    StokesPhase::PressurePreconditioner,
                    0,
                    f64::NAN,
                    e.to_string(),
                )
            })
        };
        let (b, p) = rayon::join(blocks, pressure);
        b.and(p)
    }

    /// MINRES: the Chebyshev interval of the velocity polynomial in use (`None`: not yet
    /// estimated for the current operator).
    pub fn chebyshev_interval(&self) -> Option<(f64, f64)> {
        self.block.as_ref().and_then(|b| b.interval)
    }

    /// MINRES: use `interval` (from [`Stokes::chebyshev_interval`], for an earlier rigid
    /// operator) instead of estimating one for the current operator (`None`: estimate). Should
    /// the preconditioner then prove not positive definite, the solve re-estimates it.
    pub fn set_chebyshev_interval(&mut self, interval: Option<(f64, f64)>) {
        if !self.opts.method.is_block() {
            return;
        }
        if self.block.is_none() {
            self.block = Some(block::BlockWork::new(self.n2, self.n1));
        }
        let b = self.block.as_mut().expect("made above");
        b.interval = interval;
        b.kept_interval = interval.is_some();
    }

    /// Symbolic analyses of the particle blocks made so far (each time a particle crosses
    /// into another cell of their lattice; see `stokes::local`).
    pub fn particle_block_analyses(&self) -> usize {
        self.local.analyses
    }

    /// The rigid-body operator in use.
    pub fn rigid(&self) -> Option<&RigidOperator> {
        self.velocity.rigid.as_ref()
    }

    /// Boundary (wall) P2 nodes, sorted; `u[c][n]` for these n is Dirichlet data in `solve`.
    pub fn boundary_nodes(&self) -> &[usize] {
        &self.boundary
    }

    /// The mesh of the velocity (P2) and the pressure (P1).
    pub fn mesh(&self) -> &Mesh {
        &self.mesh
    }

    /// Seconds spent in [`Stokes::new`].
    pub fn setup_seconds(&self) -> f64 {
        self.setup_seconds
    }

    /// The options the solver was built with.
    pub fn options(&self) -> &StokesOptions {
        &self.opts
    }

    /// y = M x with the consistent scalar P2 mass matrix (no boundary conditions); the caller
    /// builds alpha M u_old with it.
    pub fn mass_apply(&self, x: &[f64], y: &mut [f64]) {
        self.mass.matvec(x, y);
    }

    /// `y_c = s M x_c` for the three components at once: the mass matrix (28 entries a row,
    /// 46 MB at 32x16x32) read once instead of three times (the three products took 7.5 ms a
    /// time step; the set-up about 3 ms shorter with this).
    pub fn mass_apply3(&self, x: &[Vec<f64>; 3], y: &mut [Vec<f64>; 3], s: f64) {
        let n = self.mass.nrows;
        let [y0, y1, y2] = y;
        planar_product(
            &self.mass,
            [&x[0][..n], &x[1][..n], &x[2][..n]],
            s,
            [&mut y0[..n], &mut y1[..n], &mut y2[..n]],
        );
    }

    /// Load vector `int f(x) . phi_i dx` of a vector function, by the conical Gauss rule with 5
    /// points per direction (exact for polynomial f of degree <= 5 times P2).
    pub fn load_vector(&self, f: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync)) -> [Vec<f64>; 3] {
        load_vector(&self.mesh, f)
    }

    /// Solve. On entry `u` holds the initial guess in the interior and the Dirichlet data at
    /// the boundary nodes (kept), `p` the initial pressure guess (P1); `f` the load vectors
    /// (length n2 each: `int f . phi_i` plus whatever the caller adds, e.g. alpha M u_old).
    /// On return `p` has zero mean.
    pub fn solve(
        &mut self,
        f: &[Vec<f64>; 3],
        u: &mut [Vec<f64>; 3],
        p: &mut [f64],
    ) -> Result<StokesInfo, StokesError> {
        let t0 = Instant::now();
        let (n1, n2) = (self.n1, self.n2);
        assert_eq!(
            p.len(),
            n1,
            "Stokes::solve: p must have mesh.n_p1() entries"
        );
        for c in 0..3 {
            assert_eq!(
                f[c].len(),
                n2,
                "Stokes::solve: f[{c}] must have n_p2 entries"
            );
            assert_eq!(
                u[c].len(),
                n2,
                "Stokes::solve: u[{c}] must have n_p2 entries"
            );
        }
        let bad = |what: &str, c: usize, v: &[f64]| -> Result<(), StokesError> {
            // The scan in parallel, the first bad entry found serially (only on failure).
            if v.par_iter().any(|x| !x.is_finite()) {
                let i = v
                    .iter()
                    .position(|x| !x.is_finite())
                    .expect("one is not finite");
                return Err(err(
                    StokesPhase::Input,
                    0,
                    f64::NAN,
                    format!("{what}[{c}][{i}] = {} is not finite", v[i]),
                ));
            }
            Ok(())
        };
        for c in 0..3 {
            bad("f", c, &f[c])?;
            bad("u", c, &u[c])?;
        }
        bad("p", 0, p)?;
        for c in 0..3 {
            par_copy(&mut self.work.u[c * n2..(c + 1) * n2], &u[c]);
            par_copy(&mut self.work.f[c * n2..(c + 1) * n2], &f[c]);
        }
        let rtol = self.opts.rtol;
        self.velocity.seconds = 0.0;
        self.pressure_seconds = 0.0;
        if self.opts.method.is_block() {
            let scale = self.energy_scale();
            self.au_in_rhs = scale != 0.0;
            let info = if scale == 0.0 {
                p.fill(0.0);
                self.work.u.fill(0.0);
                StokesInfo::zero_load(t0, 0, 0.0)
            } else if self.opts.method == StokesMethod::Gmres {
                self.solve_gmres(p, scale, t0)?
            } else {
                self.solve_minres(p, scale, t0)?
            };
            for c in 0..3 {
                par_copy(&mut u[c], &self.work.u[c * n2..(c + 1) * n2]);
            }
            return Ok(info);
        }
        let mut inner = 0usize;
        let mut outer = 0usize;

        // Velocity of the initial pressure, then the yardstick E and the residual r = B u.
        let inner_rtol = self.opts.inner_rtol;
        let final_rtol = inner_rtol.min(1e-2 * rtol);
        // Tight from the start: an inexact u here would be "corrected" through the pressure
        // by the outer CG and then undone by the final re-solve (a restart).
        inner += self.momentum_solve(p, 0, final_rtol)?.0;
        let mut scale = self.energy_scale();
        if scale == 0.0 {
            // F = 0 and g = 0: u = 0, p = 0.
            p.fill(0.0);
            for c in &mut *u {
                c.fill(0.0);
            }
            return Ok(StokesInfo::zero_load(t0, inner, self.velocity.seconds));
        }
        self.divergence_residual();
        let mut gamma = self.precondition(0)?;
        self.work.w.copy_from_slice(&self.work.g);
        let mut restarts = 0usize;
        let max_restarts = 10;
        let mut momentum;
        let (residual, flux) = loop {
            if !gamma.is_finite() {
                return Err(err(
                    StokesPhase::OuterCg,
                    outer,
                    f64::NAN,
                    "the preconditioned residual is not finite".into(),
                ));
            }
            if gamma.sqrt() <= rtol * scale {
                // Recursion says converged: re-solve the momentum equation from p and check the
                // true divergence residual with the current yardstick.
                let (it, left) = self.momentum_solve(p, outer, final_rtol)?;
                inner += it;
                momentum = left;
                scale = self.energy_scale();
                let flux = self.divergence_residual();
                gamma = self.precondition(outer)?;
                let rel = gamma.max(0.0).sqrt() / scale;
                if rel <= rtol {
                    break (rel, flux);
                }
                if restarts >= max_restarts {
                    return Err(err(
                        StokesPhase::OuterCg,
                        outer,
                        rel,
                        format!(
                            "the true residual stays above rtol = {rtol:.1e} after {restarts} restarts \
                             (inner_rtol = {:.1e} too loose?)",
                            self.opts.inner_rtol
                        ),
                    ));
                }
                restarts += 1;
                self.work.w.copy_from_slice(&self.work.g);
                continue;
            }
            if outer >= self.opts.max_outer {
                return Err(err(
                    StokesPhase::OuterCg,
                    outer,
                    gamma.sqrt() / scale,
                    format!(
                        "no convergence in max_outer = {} iterations",
                        self.opts.max_outer
                    ),
                ));
            }
            outer += 1;
            // u_bar = A^{-1} B^T w (zero on the walls), S w = B u_bar.
            {
                let Work { rhs, sol, w, .. } = &mut self.work;
                for c in 0..3 {
                    self.bt[c].matvec(w, &mut rhs[c * n2..(c + 1) * n2]);
                    for &i in &self.boundary {
                        rhs[c * n2 + i] = 0.0;
                    }
                }
                sol.fill(0.0);
                let params = CgParams {
                    rtol: self.opts.inner_rtol,
                    atol: 0.0,
                    max_iter: self.opts.max_inner,
                    ..CgParams::default()
                };
                let info = self
                    .velocity
                    .solve(rhs, sol, &params)
                    .map_err(|e| inner_err(e, outer))?;
                inner += info.iterations;
            }
            {
                let Work { sol, sw, t1, .. } = &mut self.work;
                sw.fill(0.0);
                for c in 0..3 {
                    self.b[c].matvec(&sol[c * n2..(c + 1) * n2], t1);
                    sw.iter_mut().zip(t1.iter()).for_each(|(s, t)| *s += t);
                }
                if !self.open {
                    let mean = sw.iter().sum::<f64>() / self.volume;
                    sw.iter_mut()
                        .zip(&self.pmass)
                        .for_each(|(s, m)| *s -= mean * m);
                }
            }
            let Work {
                u: uu,
                sol,
                r,
                w,
                sw,
                ..
            } = &mut self.work;
            let den = dot_chunked(w, sw);
            if !(den > 0.0 && den.is_finite()) {
                return Err(err(
                    StokesPhase::OuterCg,
                    outer,
                    gamma.sqrt() / scale,
                    format!("w . S w = {den:e}: breakdown (S or C not positive definite, or NaN)"),
                ));
            }
            let rho = gamma / den;
            p.iter_mut()
                .zip(w.iter())
                .for_each(|(pi, wi)| *pi += rho * wi);
            r.iter_mut()
                .zip(sw.iter())
                .for_each(|(ri, si)| *ri -= rho * si);
            uu.par_iter_mut()
                .zip(sol.par_iter())
                .for_each(|(ui, si)| *ui -= rho * si);
            let gamma_new = self.precondition(outer)?;
            let beta = gamma_new / gamma;
            gamma = gamma_new;
            let Work { g, w, .. } = &mut self.work;
            w.iter_mut()
                .zip(g.iter())
                .for_each(|(wi, gi)| *wi = gi + beta * *wi);
        };

        // Zero mean pressure (closed box), output, and the divergence of the final velocity
        // (r holds B u).
        self.remove_pressure_mean(p);
        for c in 0..3 {
            u[c].copy_from_slice(&self.work.u[c * n2..(c + 1) * n2]);
        }
        let divergence = self.relative_divergence();
        Ok(StokesInfo {
            outer_iterations: outer,
            inner_iterations: inner,
            residual,
            seconds: t0.elapsed().as_secs_f64(),
            divergence,
            boundary_flux: flux,
            momentum_residual: momentum,
            restarts,
            inner_seconds: self.velocity.seconds,
            pressure_seconds: self.pressure_seconds,
            block_seconds: 0.0,
        })
    }

    /// `u += A^{-1} (F - A u - B^T p)` on the free nodes (the walls keep their data). The
    /// inner tolerance is relative to the size of the terms of the balance, so a converged
    /// state costs no iteration. Returns the inner iterations and the relative momentum
    /// residual left (Euclidean, relative to the same sum of term sizes).
    fn momentum_solve(
        &mut self,
        p: &[f64],
        outer: usize,
        tol: f64,
    ) -> Result<(usize, f64), StokesError> {
        let n2 = self.n2;
        let Work { u, f, rhs, sol, .. } = &mut self.work;
        Block3(&self.a_raw).apply(u, rhs);
        if let Some(r) = self.velocity.rigid.as_ref() {
            r.apply_add(u, rhs);
        }
        let (mut nf, mut na, mut nb) = (0.0, 0.0, 0.0);
        for c in 0..3 {
            let s = &mut sol[c * n2..(c + 1) * n2];
            self.bt[c].matvec(p, s);
            for &i in &self.boundary {
                rhs[c * n2 + i] = 0.0;
                s[i] = 0.0;
            }
        }
        for (k, (ri, si)) in rhs.iter_mut().zip(sol.iter()).enumerate() {
            nf += f[k] * f[k];
            na += *ri * *ri;
            nb += si * si;
            *ri = f[k] - *ri - si;
        }
        for c in 0..3 {
            for &i in &self.boundary {
                nf -= f[c * n2 + i] * f[c * n2 + i];
                rhs[c * n2 + i] = 0.0;
            }
        }
        let nf = nf.max(0.0);
        let balance = nf.sqrt() + na.sqrt() + nb.sqrt();
        let rnorm = dot_chunked(rhs, rhs).sqrt();
        sol.fill(0.0);
        let params = CgParams {
            rtol: tol,
            atol: tol * balance,
            max_iter: self.opts.max_inner,
            ..CgParams::default()
        };
        let info = self
            .velocity
            .solve(rhs, sol, &params)
            .map_err(|e| inner_err(e, outer))?;
        u.par_iter_mut()
            .zip(sol.par_iter())
            .for_each(|(ui, si)| *ui += si);
        let left = if balance > 0.0 {
            info.residual * rnorm / balance
        } else {
            0.0
        };
        Ok((info.iterations, left))
    }

    #[cfg(test)]
    fn is_fixed(&self, i: usize) -> bool {
        self.boundary.binary_search(&i).is_ok()
    }

    /// `E = (u . A u + F_free . D^{-1} F_free)^(1/2)` (W^(1/2)).
    fn energy_scale(&mut self) -> f64 {
        let n2 = self.n2;
        let Work { u, f, rhs, .. } = &mut self.work;
        Block3(&self.a_raw).apply(u, rhs);
        if let Some(r) = self.velocity.rigid.as_ref() {
            r.apply_add(u, rhs);
        }
        let e = dot_chunked(u, rhs);
        let d = &self.velocity.inv_diag;
        let mut s = 0.0;
        for c in 0..3 {
            let fc = &f[c * n2..(c + 1) * n2];
            s += fc.iter().zip(d).map(|(x, di)| x * x * di).sum::<f64>();
        }
        for c in 0..3 {
            for &i in &self.boundary {
                let x = f[c * n2 + i];
                s -= x * x * d[i];
            }
        }
        (e.max(0.0) + s.max(0.0)).sqrt()
    }

    /// `r = B u` with its component along `m` removed; returns the net boundary outflow
    /// `int div u = -sum r` before the removal.
    fn divergence_residual(&mut self) -> f64 {
        let n2 = self.n2;
        let Work { u, r, t1, .. } = &mut self.work;
        r.fill(0.0);
        for c in 0..3 {
            self.b[c].matvec(&u[c * n2..(c + 1) * n2], t1);
            r.iter_mut().zip(t1.iter()).for_each(|(a, b)| *a += b);
        }
        let total: f64 = r.iter().sum();
        if !self.open {
            let mean = total / self.volume;
            r.iter_mut()
                .zip(&self.pmass)
                .for_each(|(a, m)| *a -= mean * m);
        }
        -total
    }

    /// A closed box's pressure is defined up to a constant: its mass-weighted mean is removed.
    /// With an outlet the pressure is unique and kept.
    pub(crate) fn remove_pressure_mean(&self, p: &mut [f64]) {
        if !self.open {
            let mean = dot_chunked(&self.pmass, p) / self.volume;
            p.iter_mut().for_each(|x| *x -= mean);
        }
    }

    /// Whether the solver has a traction-free outlet (`StokesOptions::outlet`).
    pub fn has_outlet(&self) -> bool {
        self.open
    }

    /// `g = C r = nu M_p^{-1} r + alpha L_p^{-1} r` (L_p on mean-zero functions); returns r . g.
    fn precondition(&mut self, outer: usize) -> Result<f64, StokesError> {
        let t = Instant::now();
        let r = self.precondition_untimed(outer);
        self.pressure_seconds += t.elapsed().as_secs_f64();
        r
    }

    fn precondition_untimed(&mut self, outer: usize) -> Result<f64, StokesError> {
        let Work { r, g, t1, t2, .. } = &mut self.work;
        t1.copy_from_slice(r);
        // The two Cholesky solves are sequential inside: run them side by side.
        let mp = self.mp.as_mut().expect("Uzawa factorises M_p");
        let lp = self.lp.as_mut().expect("Uzawa factorises L_p");
        rayon::join(|| mp.apply(r, g), || lp.apply(t1, t2));
        let mean = if self.open {
            0.0
        } else {
            dot_chunked(&self.pmass, t2) / self.volume
        };
        let (nu, alpha) = (self.nu, self.alpha);
        g.iter_mut()
            .zip(t2.iter())
            .for_each(|(gi, ti)| *gi = nu * *gi + alpha * (ti - mean));
        let gamma = dot_chunked(r, g);
        if !gamma.is_finite() {
            return Err(err(
                StokesPhase::PressurePreconditioner,
                outer,
                f64::NAN,
                "C r is not finite".into(),
            ));
        }
        Ok(gamma)
    }

    /// `(r . M_p^{-1} r)^(1/2) / (u . K u)^(1/2)` for the current r = B u (mean removed).
    fn relative_divergence(&mut self) -> f64 {
        let Work {
            u, r, rhs, sol, t1, ..
        } = &mut self.work;
        if !mass_inverse(&self.mp_mat, &mut self.mp_jacobi, &mut self.mp_ws, r, t1) {
            return f64::NAN;
        }
        let num = dot_chunked(r, t1).max(0.0).sqrt();
        if self.nu == 0.0 {
            return num;
        }
        // u . K u = (u . A u - alpha u . M u) / nu.
        Block3(&self.a_raw).apply(u, rhs);
        Block3(&self.mass).apply(u, sol);
        let uku = (dot_chunked(u, rhs) - self.alpha * dot_chunked(u, sol)) / self.nu;
        if uku > 0.0 {
            num / uku.sqrt()
        } else {
            num
        }
    }
}

/// The raw matrices of the Taylor-Hood system on a mesh (no boundary conditions): what
/// [`Stokes::new`] assembles before it eliminates the walls. The distributed solver
/// (crates/depsim-mpi) assembles them on each rank's local mesh.
pub struct TaylorHoodMatrices {
    /// The consistent scalar P2 mass matrix `M`.
    pub mass: Csr,
    /// `alpha M + nu K` (scalar P2, one copy per velocity component).
    pub a_raw: Csr,
    /// `B_c[k][i] = -int q_k d_c phi_i` (P1 rows, P2 columns), per component `c`.
    pub b: [Csr; 3],
    /// The P1 mass matrix `M_p`.
    pub mp: Csr,
    /// The P1 Laplacian `L_p` with natural (Neumann) conditions.
    pub lp: Csr,
}

/// [`TaylorHoodMatrices`] of `mesh` for `alpha` and `nu`.
pub fn taylor_hood_matrices(mesh: &Mesh, alpha: f64, nu: f64) -> TaylorHoodMatrices {
    let reference = CellReference::new();
    let scatter = Scatter::new(&reference);
    let pattern = P2Pattern::new(mesh, &reference);
    let th = TaylorHoodReference::new();
    assemble_taylor_hood(mesh, alpha, nu, &reference, &scatter, &pattern, &th)
}

fn assemble_taylor_hood(
    mesh: &Mesh,
    alpha: f64,
    nu: f64,
    reference: &CellReference,
    scatter: &Scatter,
    pattern: &P2Pattern,
    th: &TaylorHoodReference,
) -> TaylorHoodMatrices {
    let vol = |h: [f64; 3]| h[0] * h[1] * h[2];
    let mut mass = pattern.matrix.clone();
    assembly::assemble(mesh, pattern, scatter, reference, &mut mass.vals, |c, k| {
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        let v = vol(h);
        for &(a, b) in &reference.pairs[r] {
            let (a, b) = (a as usize, b as usize);
            k[a][b] = v * th.mass2[r][a][b];
        }
        true
    });
    let mut a_raw = pattern.matrix.clone();
    assembly::assemble(
        mesh,
        pattern,
        scatter,
        reference,
        &mut a_raw.vals,
        |c, k| {
            let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
            let v = vol(h);
            for &(a, b) in &reference.pairs[r] {
                let (a, b) = (a as usize, b as usize);
                k[a][b] = alpha * v * th.mass2[r][a][b];
            }
            reference.add_constant(r, h, nu, k);
            true
        },
    );

    let b: [Csr; 3] = gather_vertex_rows::<3, _>(mesh, true, &th.p2_mask, |c, k, l| {
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        let v = vol(h);
        [
            v / h[0] * th.div[r][0][k][l],
            v / h[1] * th.div[r][1][k][l],
            v / h[2] * th.div[r][2][k][l],
        ]
    })
    .try_into()
    .unwrap();
    let [mp_mat, lp_mat]: [Csr; 2] =
        gather_vertex_rows::<2, _>(mesh, false, &th.p1_mask, |c, k, l| {
            let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
            let v = vol(h);
            let s = &th.stiff1[r];
            [
                v * th.mass1[r][k][l],
                v / (h[0] * h[0]) * s[0][k][l]
                    + v / (h[1] * h[1]) * s[1][k][l]
                    + v / (h[2] * h[2]) * s[2][k][l],
            ]
        })
        .try_into()
        .unwrap();
    TaylorHoodMatrices {
        mass,
        a_raw,
        b,
        mp: mp_mat,
        lp: lp_mat,
    }
}

/// `x = M_p^{-1} r` for the divergence report: CG on the well-conditioned P1 mass matrix
/// (about 20 iterations) to the rounding level of a direct solve; false if it did not converge.
fn mass_inverse(
    m: &Csr,
    jacobi: &mut crate::linalg::cg::Jacobi,
    ws: &mut CgWorkspace,
    r: &[f64],
    x: &mut [f64],
) -> bool {
    x.fill(0.0);
    let params = CgParams {
        rtol: 1e-13,
        atol: 0.0,
        max_iter: 200,
        ..CgParams::default()
    };
    pcg(m, jacobi, r, x, &params, ws).is_ok()
}

fn inner_err(e: SolveError, outer: usize) -> StokesError {
    let residual = match e {
        SolveError::NoConvergence { residual, .. } => residual,
        _ => f64::NAN,
    };
    err(StokesPhase::InnerVelocity, outer, residual, e.to_string())
}

/// Physical point of barycentric point `l` of tetrahedron geometry `g` in cell `c`.
fn tet_point(mesh: &Mesh, c: [usize; 3], g: &fem::TetGeom, l: [f64; 4]) -> [f64; 3] {
    let o = mesh.cell_origin(c);
    let h = mesh.cell_widths(c);
    let mut x = [0.0; 3];
    for v in 0..4 {
        for k in 0..3 {
            x[k] += l[v] * (o[k] + g.corners[v][k] * h[k]);
        }
    }
    x
}

/// `int f . phi_i` on a mesh (conical Gauss rule, 5 points per direction).
pub fn load_vector(mesh: &Mesh, f: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync)) -> [Vec<f64>; 3] {
    let rule = fem::tet_rule_collapsed(5);
    let cells: Vec<[[f64; 27]; 3]> = (0..mesh.n_cells())
        .into_par_iter()
        .map(|ci| {
            let c = mesh.cell_coords(ci);
            let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
            let mut out = [[0.0; 27]; 3];
            for t in 0..6 {
                let g = fem::tet_geom(h, r, t);
                let nodes = tet_block_nodes(r, t);
                for &(l, w) in &rule {
                    let fv = f(tet_point(mesh, c, &g, l));
                    let phi = fem::p2_values(l);
                    for a in 0..10 {
                        for k in 0..3 {
                            out[k][nodes[a]] += w * g.volume * fv[k] * phi[a];
                        }
                    }
                }
            }
            out
        })
        .collect();
    let mut load = [
        vec![0.0; mesh.n_p2()],
        vec![0.0; mesh.n_p2()],
        vec![0.0; mesh.n_p2()],
    ];
    for (ci, cell) in cells.iter().enumerate() {
        let c = mesh.cell_coords(ci);
        for l in 0..27 {
            let node = mesh.cell_node(c, l);
            for k in 0..3 {
                load[k][node] += cell[k][l];
            }
        }
    }
    load
}

/// L2 errors of a P2 velocity and a P1 pressure against exact fields, the exact pressure
/// taken with its mean removed (the discrete one has zero mean): (velocity, pressure).
pub fn l2_errors(
    mesh: &Mesh,
    u: &[Vec<f64>; 3],
    p: &[f64],
    u_exact: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync),
    p_exact: &(dyn Fn([f64; 3]) -> f64 + Sync),
) -> (f64, f64) {
    let rule = fem::tet_rule_collapsed(5);
    let p1 = |node: usize| {
        let q = mesh.p2_coords(node);
        mesh.p1_index([q[0] / 2, q[1] / 2, q[2] / 2])
    };
    // Pass 0: mean of the exact pressure; pass 1: the errors.
    let integrate = |pmean: f64| -> [f64; 3] {
        (0..mesh.n_cells())
            .into_par_iter()
            .map(|ci| {
                let c = mesh.cell_coords(ci);
                let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
                let mut s = [0.0; 3];
                for t in 0..6 {
                    let g = fem::tet_geom(h, r, t);
                    let nodes = mesh.tet_nodes(c, t);
                    for &(l, w) in &rule {
                        let x = tet_point(mesh, c, &g, l);
                        let wv = w * g.volume;
                        let pe = p_exact(x);
                        s[0] += wv * pe;
                        let phi = fem::p2_values(l);
                        let ue = u_exact(x);
                        for k in 0..3 {
                            let uh: f64 = (0..10).map(|a| phi[a] * u[k][nodes[a]]).sum();
                            s[1] += wv * (uh - ue[k]).powi(2);
                        }
                        let ph: f64 = (0..4).map(|a| l[a] * p[p1(nodes[a])]).sum();
                        s[2] += wv * (ph - (pe - pmean)).powi(2);
                    }
                }
                s
            })
            .reduce(|| [0.0; 3], |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]])
    };
    let size = mesh.size();
    let pmean = integrate(0.0)[0] / (size[0] * size[1] * size[2]);
    let s = integrate(pmean);
    (s[1].sqrt(), s[2].sqrt())
}

/// Dirichlet data and initial guess: the exact velocity at the wall nodes, zero inside.
pub fn boundary_data(solver: &Stokes, g: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync)) -> [Vec<f64>; 3] {
    let mesh = solver.mesh();
    let n2 = mesh.n_p2();
    let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
    for &i in solver.boundary_nodes() {
        let v = g(mesh.p2_point(i));
        for k in 0..3 {
            u[k][i] = v[k];
        }
    }
    u
}

/// The manufactured solution: a sum of two divergence-free plane waves
/// `u = sum_j (k_j x a_j) cos(k_j . x + theta_j)` (so `Laplace u = -sum |k_j|^2 ...`, a
/// genuinely three-dimensional field that does not vanish on the walls) and
/// `p = cos(2x) sin(3y + 1/2) + z^2`.
pub struct Manufactured;

impl Manufactured {
    const WAVES: [([f64; 3], [f64; 3], f64); 2] = [
        ([2.0, 3.0, 1.0], [0.0, 0.0, 1.0], 0.3),
        ([-1.0, 2.0, 3.0], [1.0, 0.0, 0.0], 1.1),
    ];

    /// (u, Laplace u).
    pub fn velocity(x: [f64; 3]) -> ([f64; 3], [f64; 3]) {
        let mut u = [0.0; 3];
        let mut lap = [0.0; 3];
        for (k, a, th) in Self::WAVES {
            let c = crate::linalg::vec3::cross(k, a);
            let kk = k[0] * k[0] + k[1] * k[1] + k[2] * k[2];
            let cs = (k[0] * x[0] + k[1] * x[1] + k[2] * x[2] + th).cos();
            for i in 0..3 {
                u[i] += c[i] * cs;
                lap[i] -= kk * c[i] * cs;
            }
        }
        (u, lap)
    }

    /// The exact pressure `p(x)`.
    pub fn pressure(x: [f64; 3]) -> f64 {
        (2.0 * x[0]).cos() * (3.0 * x[1] + 0.5).sin() + x[2] * x[2]
    }

    /// The gradient of the exact pressure.
    pub fn grad_pressure(x: [f64; 3]) -> [f64; 3] {
        [
            -2.0 * (2.0 * x[0]).sin() * (3.0 * x[1] + 0.5).sin(),
            3.0 * (2.0 * x[0]).cos() * (3.0 * x[1] + 0.5).cos(),
            2.0 * x[2],
        ]
    }

    /// The load `f = alpha u - nu Laplace u + grad p` of the exact solution, for `alpha` and
    /// `nu`.
    pub fn force(x: [f64; 3], alpha: f64, nu: f64) -> [f64; 3] {
        let (u, lap) = Self::velocity(x);
        let gp = Self::grad_pressure(x);
        [
            alpha * u[0] - nu * lap[0] + gp[0],
            alpha * u[1] - nu * lap[1] + gp[1],
            alpha * u[2] - nu * lap[2] + gp[2],
        ]
    }
}

/// One manufactured-solution run on the 1 x 0.5 x 1 box with `[2n, n, 2n]` cells:
/// (h, velocity L2 error, pressure L2 error, info).
pub fn manufactured(
    n: usize,
    alpha: f64,
    nu: f64,
) -> Result<(f64, f64, f64, StokesInfo), StokesError> {
    manufactured_with(n, alpha, nu, StokesOptions::default())
}

/// [`manufactured`] with the given solver options (e.g. the MINRES path).
pub fn manufactured_with(
    n: usize,
    alpha: f64,
    nu: f64,
    opts: StokesOptions,
) -> Result<(f64, f64, f64, StokesInfo), StokesError> {
    let mesh = Mesh::uniform([1.0, 0.5, 1.0], [2 * n, n, 2 * n]);
    let mut s = Stokes::new(&mesh, alpha, nu, opts)?;
    let f = s.load_vector(&|x| Manufactured::force(x, alpha, nu));
    let mut u = boundary_data(&s, &|x| Manufactured::velocity(x).0);
    let mut p = vec![0.0; mesh.n_p1()];
    let info = s.solve(&f, &mut u, &mut p)?;
    let (eu, ep) = l2_errors(
        &mesh,
        &u,
        &p,
        &|x| Manufactured::velocity(x).0,
        &Manufactured::pressure,
    );
    Ok((0.5 / n as f64, eu, ep, info))
}

/// An exact discrete solution imposed through its wall values: (max nodal velocity error /
/// max |u|, max nodal pressure error / max |p - mean| (or absolute when p is constant), info).
pub fn exact_flow(
    mesh: &Mesh,
    alpha: f64,
    nu: f64,
    u_exact: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync),
    p_exact: &(dyn Fn([f64; 3]) -> f64 + Sync),
    f: &(dyn Fn([f64; 3]) -> [f64; 3] + Sync),
    opts: StokesOptions,
) -> Result<(f64, f64, StokesInfo), StokesError> {
    let mut s = Stokes::new(mesh, alpha, nu, opts)?;
    let load = s.load_vector(f);
    let mut u = boundary_data(&s, u_exact);
    let mut p = vec![0.0; mesh.n_p1()];
    let info = s.solve(&load, &mut u, &mut p)?;
    let (mut eu, mut umax) = (0.0f64, 0.0f64);
    for n in 0..mesh.n_p2() {
        let v = u_exact(mesh.p2_point(n));
        for k in 0..3 {
            eu = eu.max((u[k][n] - v[k]).abs());
            umax = umax.max(v[k].abs());
        }
    }
    // Exact pressure with the discrete mean (int p_h = 0) removed.
    let d1 = mesh.p1_dims();
    let pe: Vec<f64> = (0..mesh.n_p1())
        .map(|i| {
            let v = [i % d1[0], (i / d1[0]) % d1[1], i / (d1[0] * d1[1])];
            p_exact(mesh.p2_point(mesh.p1_to_p2(v)))
        })
        .collect();
    let mean = s.pmass.iter().zip(&pe).map(|(m, x)| m * x).sum::<f64>() / s.volume;
    let (mut ep, mut pmax) = (0.0f64, 0.0f64);
    for i in 0..pe.len() {
        ep = ep.max((p[i] - (pe[i] - mean)).abs());
        pmax = pmax.max((pe[i] - mean).abs());
    }
    Ok((eu / umax.max(f64::MIN_POSITIVE), ep / pmax.max(1.0), info))
}

/// A graded 1 x 0.5 x 1 mesh (lines snapped to off-grid targets, so cells differ in width).
pub fn graded_test_mesh(n: usize) -> Mesh {
    use crate::mesh::AxisLines;
    Mesh::new([
        AxisLines::graded(1.0, 2 * n, &[0.3], "x", 2.0, [true, false]).unwrap(),
        AxisLines::snapped(0.5, n, &[0.21], "y").unwrap(),
        AxisLines::graded(1.0, 2 * n, &[0.55], "z", 1.5, [false, true]).unwrap(),
    ])
}

/// Plane Couette flow `u = (gamma (z - z0), 0, 0)`, p = 0, on `mesh`.
pub fn couette(
    mesh: &Mesh,
    alpha: f64,
    nu: f64,
    opts: StokesOptions,
) -> Result<(f64, f64, StokesInfo), StokesError> {
    let (gamma, z0) = (2.0, 0.3);
    let u = move |x: [f64; 3]| [gamma * (x[2] - z0), 0.0, 0.0];
    exact_flow(
        mesh,
        alpha,
        nu,
        &u,
        &|_| 0.0,
        &move |x| {
            let v = u(x);
            [alpha * v[0], 0.0, 0.0]
        },
        opts,
    )
}

/// Plane Poiseuille flow between z = 0 and z = Lz driven by `p = -G x`:
/// `u = (G / (2 nu) z (Lz - z), 0, 0)` (plus `alpha u` in the load).
pub fn poiseuille(
    mesh: &Mesh,
    alpha: f64,
    nu: f64,
    opts: StokesOptions,
) -> Result<(f64, f64, StokesInfo), StokesError> {
    let lz = mesh.size()[2];
    let g = 3.0;
    let u = move |x: [f64; 3]| [g / (2.0 * nu) * x[2] * (lz - x[2]), 0.0, 0.0];
    exact_flow(
        mesh,
        alpha,
        nu,
        &u,
        &move |x| -g * x[0],
        &move |x| {
            let v = u(x);
            [alpha * v[0], 0.0, 0.0]
        },
        opts,
    )
}

/// The velocity block `alpha M + nu K` (walls eliminated) of the benchmark problem of
/// `depsim bench --stokes-cold` on `cells`, and one product with it on three vectors at once (the pass that
/// MINRES and its Chebyshev polynomial repeat), for the roofline of `depsim bench --limits`.
pub fn bench_velocity_matrix(cells: [usize; 3]) -> Result<Csr, StokesError> {
    let size = [1e-3, 0.5e-3, 1e-3];
    let mesh = Mesh::uniform(size, cells);
    let nu = 1e-3;
    let h = size[0] / cells[0] as f64;
    let s = Stokes::new(&mesh, 10.0 * nu / (h * h), nu, StokesOptions::default())?;
    Ok(s.velocity.a)
}

/// `y = A x` on the three components of `x` (each `a.nrows` long): the fused velocity pass
/// (`stokes::pass`: on the components interleaved).
pub fn velocity_pass(a: &Csr, x: &[f64], y: &mut [f64]) {
    Block3(a).apply(x, y);
}

/// The same pass on the components as stored (the kernel before `stokes::pass`), for
/// `depsim bench --limits`.
pub fn velocity_pass_planar(a: &Csr, x: &[f64], y: &mut [f64]) {
    Block3(a).apply_planar(x, y);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn divergence_matrix_annihilates_constants_and_matches_flux() {
        // B^T 1 = 0 on interior rows; sum_k (B u)_k = -int div u for a linear field.
        let mesh = graded_test_mesh(2);
        let s = Stokes::new(&mesh, 1.0, 1.0, StokesOptions::default()).unwrap();
        let ones = vec![1.0; mesh.n_p1()];
        let mut y = vec![0.0; mesh.n_p2()];
        for c in 0..3 {
            s.bt[c].matvec(&ones, &mut y);
            for (i, v) in y.iter().enumerate() {
                if !s.is_fixed(i) {
                    assert!(v.abs() < 1e-13, "B^T 1 at {i}: {v}");
                }
            }
        }
        let u: Vec<f64> = (0..mesh.n_p2())
            .map(|i| 2.0 * mesh.p2_point(i)[0])
            .collect();
        let mut r = vec![0.0; mesh.n_p1()];
        s.b[0].matvec(&u, &mut r);
        let total: f64 = r.iter().sum();
        assert!((total + 2.0 * 0.5).abs() < 1e-12, "{total}");
        assert!((s.volume - 0.5).abs() < 1e-13);
    }

    #[test]
    fn couette_and_poiseuille_are_exact_on_a_graded_mesh() {
        // P2 holds the velocities and P1 the pressures: the discrete solution is exact and
        // the nodal errors are the solver's. The energy criterion weighs the pressure by the
        // force scale (alpha u dominates when alpha h^2/nu >> 1), so at rtol = 1e-8 the
        // Poiseuille pressure is good to ~2e-5 only; rtol = 1e-10 gives ~100x less.
        let mesh = graded_test_mesh(3);
        for rtol in [1e-8, 1e-10] {
            let (tu, tp) = (100.0 * rtol, 1e4 * rtol);
            for alpha in [0.0, 1000.0] {
                let opts = || StokesOptions {
                    rtol,
                    ..Default::default()
                };
                let (eu, ep, info) = couette(&mesh, alpha, 1.0, opts()).unwrap();
                println!("rtol {rtol:.0e} Couette alpha {alpha}: velocity {eu:.2e} pressure {ep:.2e} {info:?}");
                assert!(eu < tu && ep < tp);
                let (eu, ep, info) = poiseuille(&mesh, alpha, 1.0, opts()).unwrap();
                println!("rtol {rtol:.0e} Poiseuille alpha {alpha}: velocity {eu:.2e} pressure {ep:.2e} {info:?}");
                assert!(eu < tu && ep < tp);
            }
        }
    }

    /// Solver, load, velocity (boundary data, zero inside) and pressure of the manufactured case.
    type Case = (Stokes, [Vec<f64>; 3], [Vec<f64>; 3], Vec<f64>);

    fn setup(n: usize, opts: StokesOptions) -> Case {
        let mesh = Mesh::uniform([1.0, 0.5, 1.0], [2 * n, n, 2 * n]);
        let h = 0.5 / n as f64;
        let alpha = 10.0 / (h * h);
        let s = Stokes::new(&mesh, alpha, 1.0, opts).unwrap();
        let f = s.load_vector(&|x| Manufactured::force(x, alpha, 1.0));
        let u = boundary_data(&s, &|x| Manufactured::velocity(x).0);
        let p = vec![0.0; mesh.n_p1()];
        (s, f, u, p)
    }

    #[test]
    fn warm_start_from_the_solution_takes_at_most_one_outer_iteration() {
        let (mut s, f, mut u, mut p) = setup(4, StokesOptions::default());
        let first = s.solve(&f, &mut u, &mut p).unwrap();
        let second = s.solve(&f, &mut u, &mut p).unwrap();
        println!("cold {first:?}\nwarm {second:?}");
        assert!(first.outer_iterations > 3);
        assert!(second.outer_iterations <= 1, "{second:?}");
        assert!(second.residual <= 1e-8);
    }

    #[test]
    fn divergence_at_the_solution_is_below_the_outer_tolerance() {
        for rtol in [1e-6, 1e-8, 1e-10] {
            let opts = StokesOptions {
                rtol,
                ..Default::default()
            };
            let (mut s, f, mut u, mut p) = setup(4, opts);
            let info = s.solve(&f, &mut u, &mut p).unwrap();
            println!("rtol {rtol:.0e}: {info:?}");
            assert!(info.residual <= rtol);
            assert!(info.divergence <= 10.0 * rtol, "{info:?}");
        }
    }

    #[test]
    fn the_divergence_reports_mass_solve_matches_the_factorised_mass_matrix() {
        // The divergence report solves with M_p by CG; Uzawa's Cholesky factor of the same
        // matrix gives the reference.
        let (mut s, ..) = setup(3, StokesOptions::default());
        let n1 = s.n1;
        let mut r: Vec<f64> = (0..n1)
            .map(|k| ((k * 104729) % 89) as f64 / 89.0 - 0.5)
            .collect();
        let mean = r.iter().sum::<f64>() / n1 as f64;
        r.iter_mut().for_each(|x| *x -= mean);
        let (mut cg, mut chol) = (vec![0.0; n1], vec![0.0; n1]);
        assert!(mass_inverse(
            &s.mp_mat,
            &mut s.mp_jacobi,
            &mut s.mp_ws,
            &r,
            &mut cg
        ));
        s.mp.as_mut()
            .expect("Uzawa factorises M_p")
            .apply(&r, &mut chol);
        let scale = chol.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let err = cg
            .iter()
            .zip(&chol)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-11 * scale,
            "CG against Cholesky: {err:e} of {scale:e}"
        );
        // The block methods factorise neither M_p nor L_p.
        let block = setup(
            3,
            StokesOptions {
                method: StokesMethod::Minres,
                ..Default::default()
            },
        );
        assert!(block.0.mp.is_none() && block.0.lp.is_none());
    }

    #[test]
    fn loose_inner_solves_are_caught_by_the_true_residual_check() {
        // With inner_rtol above rtol the recursively updated velocity drifts from
        // A^{-1}(F - B^T p) (Uzawa/CG loses orthogonality); the final re-solve exposes it and
        // CG restarts. The result must be as accurate as with tight inner solves.
        let tight_opts = StokesOptions {
            inner_rtol: 1e-10,
            ..Default::default()
        };
        let (mut s, f, mut u0, mut p0) = setup(4, tight_opts);
        let tight = s.solve(&f, &mut u0, &mut p0).unwrap();
        println!("inner 1e-10: {tight:?}");
        for inner_rtol in [1e-3, 1e-4, 1e-6, 1e-8] {
            let opts = StokesOptions {
                inner_rtol,
                ..Default::default()
            };
            let (mut s, f, mut u, mut p) = setup(4, opts);
            let info = s.solve(&f, &mut u, &mut p).unwrap();
            println!("inner {inner_rtol:.0e}: {info:?}");
            assert!(info.residual <= 1e-8 && info.momentum_residual <= 1e-10);
            if inner_rtol >= 1e-4 {
                assert!(info.restarts > 0, "{info:?}");
            }
            let du = (0..3)
                .flat_map(|c| u[c].iter().zip(&u0[c]).map(|(a, b)| (a - b).abs()))
                .fold(0.0, f64::max);
            assert!(du < 1e-6, "du {du:e}");
        }
    }

    #[test]
    fn non_finite_input_is_an_error_not_a_panic() {
        let (mut s, f, mut u, mut p) = setup(2, StokesOptions::default());
        let mut bad = f.clone();
        bad[1][7] = f64::NAN;
        let e = s.solve(&bad, &mut u, &mut p).unwrap_err();
        assert_eq!(e.phase, StokesPhase::Input);
        assert!(e.to_string().contains("f[1][7]"), "{e}");
        p[3] = f64::INFINITY;
        let e = s.solve(&f, &mut u, &mut p).unwrap_err();
        assert_eq!(e.phase, StokesPhase::Input);
        let mesh = Mesh::uniform([1.0; 3], [2; 3]);
        let e = Stokes::new(&mesh, f64::NAN, 1.0, StokesOptions::default())
            .err()
            .unwrap();
        assert_eq!(e.phase, StokesPhase::Setup);
    }

    #[test]
    fn inner_variants_agree() {
        let mut sols = Vec::new();
        for (pre, block) in [
            (InnerPreconditioner::Jacobi, true),
            (InnerPreconditioner::Jacobi, false),
            (InnerPreconditioner::Multigrid, true),
        ] {
            let opts = StokesOptions {
                inner_preconditioner: pre,
                block_inner: block,
                ..Default::default()
            };
            let (mut s, f, mut u, mut p) = setup(4, opts);
            let info = s.solve(&f, &mut u, &mut p).unwrap();
            println!("{pre:?} block {block}: {info:?}");
            sols.push((u, p));
        }
        for (u, p) in &sols[1..] {
            let du = (0..3)
                .flat_map(|c| u[c].iter().zip(&sols[0].0[c]).map(|(a, b)| (a - b).abs()))
                .fold(0.0, f64::max);
            let dp = p
                .iter()
                .zip(&sols[0].1)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(du < 1e-6 && dp < 1e-4, "du {du:e} dp {dp:e}");
        }
    }

    #[test]
    fn minres_and_gmres_agree_with_uzawa_and_warm_start_for_free() {
        let (mut s, f, mut u0, mut p0) = setup(
            4,
            StokesOptions {
                rtol: 1e-12,
                inner_rtol: 1e-13,
                ..Default::default()
            },
        );
        let uz = s.solve(&f, &mut u0, &mut p0).unwrap();
        for (method, degree, ratio, exact_pressure) in [
            (StokesMethod::Minres, 1, 20.0, false),
            (StokesMethod::Minres, 4, 20.0, false),
            (StokesMethod::Minres, 6, 30.0, false),
            (StokesMethod::Minres, 4, 20.0, true),
            (StokesMethod::Gmres, 1, 20.0, false),
            (StokesMethod::Gmres, 4, 20.0, false),
            (StokesMethod::Gmres, 4, 20.0, true),
        ] {
            let opts = StokesOptions {
                method,
                gmres_restart: 60,
                cheb_degree: degree,
                cheb_ratio: ratio,
                exact_pressure,
                ..Default::default()
            };
            let (mut s, f, mut u, mut p) = setup(4, opts);
            let info = s.solve(&f, &mut u, &mut p).unwrap();
            println!("Uzawa {uz:?}\n{method:?} degree {degree}: {info:?}");
            assert!(info.residual <= 2e-8 && info.divergence <= 1e-7, "{info:?}");
            let du = (0..3)
                .flat_map(|c| u[c].iter().zip(&u0[c]).map(|(a, b)| (a - b).abs()))
                .fold(0.0, f64::max);
            let umax = u0.iter().flatten().fold(0.0f64, |m, v| m.max(v.abs()));
            let dp = p
                .iter()
                .zip(&p0)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            let pmax = p0.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            println!("du/umax {:.2e} dp/pmax {:.2e}", du / umax, dp / pmax);
            assert!(du < 1e-6 * umax && dp < 1e-4 * pmax, "du {du:e} dp {dp:e}");
            let again = s.solve(&f, &mut u, &mut p).unwrap();
            assert_eq!(again.outer_iterations, 0, "{again:?}");
        }
    }

    /// The pressure Laplacian's particle weights are regathered only on the rows of the cells
    /// whose weight changed: after each of several moves the V-cycle's fine matrix must be,
    /// bit for bit, every row regathered with the current weights (and after the particle
    /// left, the matrix without particles), and each move must have changed it (16x8x16
    /// cells: a hierarchy of two levels).
    #[test]
    fn the_particle_weights_from_cell_lists_equal_those_of_every_sphere_tested_everywhere() {
        // 300 pseudo-random spheres of 0.3-1.8 cells on a graded mesh (some overlapping, some
        // past the walls): the weights from the per-cell candidate lists against every cell
        // tested against every sphere, bit for bit, and the changed rows of a second set.
        let mesh = graded_test_mesh(8);
        let size = mesh.size();
        let h = size[0] / mesh.cells()[0] as f64;
        let spheres = |seed: usize| -> Vec<([f64; 3], f64)> {
            (0..300)
                .map(|i| {
                    let r = |k: usize| 0.5 * (crate::linalg::pseudo_random(seed + 4 * i + k) + 1.0);
                    (
                        [
                            1.1 * size[0] * r(0) - 0.05 * size[0],
                            size[1] * r(1),
                            size[2] * r(2),
                        ],
                        h * (0.3 + 1.5 * r(3)),
                    )
                })
                .collect()
        };
        let brute = |sp: &[([f64; 3], f64)], kappa: f64| -> Vec<f64> {
            let n = mesh.cells();
            let mut w = vec![0.0; mesh.n_cells()];
            for cz in 0..n[2] {
                for cy in 0..n[1] {
                    for cx in 0..n[0] {
                        let c = [cx, cy, cz];
                        let (o, h) = (mesh.cell_origin(c), mesh.cell_widths(c));
                        let inside = (0..64)
                            .filter(|q| {
                                let x = [
                                    o[0] + (0.125 + 0.25 * (q % 4) as f64) * h[0],
                                    o[1] + (0.125 + 0.25 * ((q / 4) % 4) as f64) * h[1],
                                    o[2] + (0.125 + 0.25 * (q / 16) as f64) * h[2],
                                ];
                                sp.iter().any(|(ctr, r)| {
                                    let d = [x[0] - ctr[0], x[1] - ctr[1], x[2] - ctr[2]];
                                    d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r * r
                                })
                            })
                            .count();
                        w[mesh.cell_index(c)] = 1.0 / (1.0 + kappa * inside as f64 / 64.0);
                    }
                }
            }
            w
        };
        let kappa = 7.0;
        let mut near = CellSpheres::default();
        let mut coeff = vec![1.0; mesh.n_cells()];
        let mut rows = Vec::new();
        let first = spheres(1);
        pressure_weights(&mesh, &first, kappa, &mut near, &mut coeff, &mut rows);
        let want = brute(&first, kappa);
        assert!(want.iter().filter(|&&w| w != 1.0).count() > mesh.n_cells() / 10);
        assert_eq!(coeff, want);
        let second = spheres(5000);
        pressure_weights(&mesh, &second, kappa, &mut near, &mut coeff, &mut rows);
        let want2 = brute(&second, kappa);
        assert_eq!(coeff, want2);
        // The rows: the vertices of exactly the cells whose weight changed.
        let d1 = mesh.p1_dims();
        let mut expect = Vec::new();
        for k in 0..mesh.n_cells() {
            if want[k] != want2[k] {
                let c = mesh.cell_coords(k);
                for corner in 0..8 {
                    let v = [
                        c[0] + (corner & 1),
                        c[1] + ((corner >> 1) & 1),
                        c[2] + (corner >> 2),
                    ];
                    expect.push(v[0] + d1[0] * (v[1] + d1[1] * v[2]));
                }
            }
        }
        expect.sort_unstable();
        expect.dedup();
        assert_eq!(rows, expect);
    }

    #[test]
    fn the_particle_weights_regathered_row_by_row_equal_a_whole_regather() {
        let mesh = Mesh::uniform([1.0, 0.5, 1.0], [16, 8, 16]);
        let opts = StokesOptions {
            method: StokesMethod::Gmres,
            ..Default::default()
        };
        let fine = |s: &Stokes| s.lp_mg.as_ref().unwrap().fine().vals.clone();
        let (r, kappa) = (0.12, 30.0);
        // Small moves and large ones, each way (every corner of the changed cells matters).
        let path = [
            [0.40, 0.25, 0.45],
            [0.43, 0.26, 0.47],
            [0.58, 0.21, 0.63],
            [0.36, 0.29, 0.38],
        ];
        let mut moving = Stokes::new(&mesh, 1e3, 1.0, opts.clone()).unwrap();
        let untouched = fine(&moving);
        let mut last = untouched.clone();
        for c in path {
            moving.set_particle_regions(&[(c, r)], kappa).unwrap();
            let now = fine(&moving);
            let changed = now.iter().zip(&last).filter(|(a, b)| a != b).count();
            assert!(changed > 0, "the move to {c:?} changed no entry");
            // The reference: every row gathered with the current weights.
            let mut want = now.clone();
            let all: Vec<usize> = (0..mesh.n_p1()).collect();
            weighted_laplacian_rows(
                &mesh,
                &moving.lp_coeff,
                &moving.th_stiff1,
                &moving.th_p1_mask,
                &all,
                &moving.lp_mg.as_ref().unwrap().fine().row_ptr,
                &mut want,
            );
            let differ = now
                .iter()
                .zip(&want)
                .filter(|(a, b)| a.to_bits() != b.to_bits())
                .count();
            assert_eq!(
                differ, 0,
                "at {c:?}: {differ} entries differ from a whole regather"
            );
            last = now;
        }
        moving.set_particle_regions(&[], kappa).unwrap();
        assert!(fine(&moving)
            .iter()
            .zip(&untouched)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }
}
