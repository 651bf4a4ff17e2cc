//! The generalised Stokes step (`depsim::stokes`) solved on MPI ranks, each holding only its
//! slab ([`crate::slab`]): `alpha u - nu Laplace u + grad p = f`, `div u = 0`, the velocity
//! given on every wall but a through-flow's traction-free outlet, Taylor-Hood P2-P1 elements.
//!
//! Each rank assembles the library's matrices ([`depsim::stokes::taylor_hood_matrices`]) on its
//! local mesh (owned cells plus the ghost cells below): the owned rows of `A = alpha M + nu K`,
//! of `B^T` (P2 rows) and of `B`, `M_p`, `L_p` (P1 rows: the P1 vertices are the P2 grid's
//! vertex subset, so a vertex belongs to the rank owning its P2 node, [`Slab::p1_halo`]) are
//! the global ones. The solve is restarted GMRES, right-preconditioned, on the whole saddle
//! point for the correction of the initial guess, as the serial time loop's default
//! (`StokesMethod::Gmres`), with the same block upper-triangular preconditioner
//!
//! ```text
//!   z_p = -Ŝ^{-1} r_p,   z_u = Â^{-1} (r_u - B^T z_p)
//! ```
//!
//! - `Â^{-1}`: the Chebyshev polynomial of degree `cheb_degree` in `D^{-1} A` on
//!   `[lambda_max / cheb_ratio, 1.1 lambda_max]` (`lambda_max` by `eig_iters` Lanczos steps with
//!   all-reduced inner products): only products with `A` and the diagonal, so the same
//!   operator on any number of ranks (up to rounding).
//! - `Ŝ^{-1} = gamma (nu M_p^{-1} + alpha L̃^{-1})` (Cahouet-Chabard, `M_p` lumped, `gamma =
//!   gmres_pressure_scale`), projected on zero sum in a closed box. `L̃^{-1}`: on one rank the
//!   serial V-cycle of `L_p`; on more the two-level operator of the distributed potential
//!   (`crate::potential`): each rank's V-cycle of its owned block (block Jacobi, the ghost
//!   vertex plane above held at zero) balanced with a coarse correction on a global grid
//!   (`Q r + (I - Q L) B (I - L Q) r`).
//!
//! Products need the ghosts: before each, the halo exchange of the velocity's three
//! components and of the pressure. GMRES's inner products are sums over the owned entries,
//! all-reduced (classical Gram-Schmidt, repeated where the norm falls below 1e-4 of what it
//! was: two all-reductions an iteration, of `j + 2` numbers and of one). The norm is the
//! diagonal `W = diag(D^{-1}, nu / m + alpha / diag L_p)` (the serial GMRES weighs the
//! pressure residual by `Ŝ^{-1}` itself, which with the two-level `L̃^{-1}` is not
//! symmetric); the solve stops at `||r||_W <= rtol E / 2` with the serial yardstick
//! `E = (u . A u + F_free . D^{-1} F_free)^(1/2)`, confirmed by the true residual at the end
//! of each cycle.

use crate::coarse::CoarseGrid;
use crate::potential::{block_of, Coarse, CoarseForm, HaloBuffers, SlabComm, COARSE_MAX_VERTICES};
use crate::rigid::{add_owned, owned_point_values};
use crate::slab::{Halo, Slab};
use depsim::assembly;
use depsim::linalg::cg::Preconditioner;
use depsim::linalg::multigrid::{tridiag_max_eig, MultigridParams};
use depsim::linalg::{Csr, Multigrid};
use depsim::mesh::Mesh;
use depsim::particles::RigidOperator;
use depsim::scenario::Wall;
use depsim::stokes::{taylor_hood_matrices, StokesOptions};
use std::ops::Range;
use std::time::Instant;

/// The coarsest level of each rank's pressure V-cycle, as the serial block solvers'.
const PRESSURE_COARSE_MAX: usize = 500;

/// GMRES stops at this fraction of `rtol`, as the serial GMRES.
const GMRES_TOL_FACTOR: f64 = 0.5;

/// What a distributed Stokes solve did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct DistributedStokesInfo {
    /// GMRES iterations.
    pub iterations: usize,
    /// GMRES cycles (restarts plus one).
    pub cycles: usize,
    /// The final true `||r||_W / E`.
    pub residual: f64,
    /// Seconds of the solve.
    pub seconds: f64,
}

/// Seconds of a rank's kernels, summed over its solves.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StokesSeconds {
    /// Products with the saddle-point operator (A, B, B^T; halo exchanges included).
    pub operator: f64,
    /// The velocity block (the Chebyshev polynomial; its products included).
    pub velocity: f64,
    /// The pressure block (mass, V-cycle, coarse correction; its products included).
    pub pressure: f64,
    /// Gram-Schmidt and the update (their all-reductions included).
    pub krylov: f64,
}

/// One rank's part of the Stokes problem of one time step size.
pub struct DistributedStokes {
    /// The rank's slab.
    pub slab: Slab,
    /// The global mesh's lines.
    pub global: Mesh,
    /// The local mesh (owned cells plus the ghost cells below), shifted by `offset`.
    pub mesh: Mesh,
    /// Where the local mesh starts along the slab axis (m).
    pub offset: f64,
    alpha: f64,
    nu: f64,
    opts: StokesOptions,
    n2: usize,
    n1: usize,
    /// Owned P2 nodes and P1 vertices as runs of local indices.
    runs2: Vec<Range<usize>>,
    runs1: Vec<Range<usize>>,
    halo2: Halo,
    halo1: Halo,
    a: Csr,
    mass: Csr,
    b: [Csr; 3],
    /// `B^T` per component, wall rows zero.
    bt: [Csr; 3],
    /// The pressure Laplacian, `p = 0` on an outlet's vertices (`StokesOptions::outlet`).
    lp: Csr,
    /// Velocity walls, by local P2 node.
    fixed: Vec<bool>,
    /// `1 / diag A` off the walls, 0 on them (with the particles' operator, of `A + A_pen`).
    inv_diag: Vec<f64>,
    /// `diag A`.
    diag: Vec<f64>,
    /// The particles' rigid-body operator (`depsim::particles::RigidOperator`), every rank
    /// the whole of it in the global numbering: `A_pen` is added to `A` in every product.
    rigid: Option<RigidOperator>,
    /// The point values of a rigid product (work of `rigid_add`, kept between products).
    rigid_values: std::sync::Mutex<Vec<f64>>,
    /// The lumped P1 mass and the W weight of the pressure residual.
    pmass: Vec<f64>,
    wp: Vec<f64>,
    /// The box's volume (the sum of the lumped mass) and its vertex count.
    volume: f64,
    n1_global: f64,
    /// A traction-free outlet: the pressure is unique, nothing is projected.
    open: bool,
    /// The pressure V-cycle of the owned block, on the owned mesh's vertex numbering, and the
    /// local vertex of each of its vertices.
    mg: Multigrid,
    block_nodes: Vec<usize>,
    /// The block's vertices on the held plane.
    held: Vec<bool>,
    block_r: Vec<f64>,
    block_z: Vec<f64>,
    /// The coarse correction of `L_p` (more than one rank).
    coarse: Option<Coarse>,
    /// The Chebyshev interval's centre and half-width.
    theta: f64,
    delta: f64,
    buf: HaloBuffers,
    /// Seconds of the set-up on this rank.
    pub setup_seconds: f64,
    /// Seconds by kernel.
    pub seconds: StokesSeconds,
}

/// The velocity walls of the local mesh: the nodes on a global wall other than the outlet.
fn wall_nodes(slab: &Slab, global: &Mesh, outlet: Option<Wall>) -> Vec<bool> {
    let d = global.p2_dims();
    (0..slab.local_nodes())
        .map(|n| {
            let q = global.p2_coords(slab.global_node(n));
            Wall::ALL.iter().any(|&w| {
                let a = w.axis();
                Some(w) != outlet && q[a] == if w.is_upper() { d[a] - 1 } else { 0 }
            })
        })
        .collect()
}

/// The P1 prolongations of the serial pressure V-cycle for a mesh of `cells`: halving where
/// every axis is even, else the uneven trilinear coarsening, while above `max_dofs`.
fn p1_prolongations(mut cells: [usize; 3], max_dofs: usize) -> Vec<Csr> {
    let mut ps = Vec::new();
    let mut dofs = cells.iter().map(|c| c + 1).product::<usize>();
    while cells.iter().all(|&c| c >= 2) && dofs > max_dofs {
        if cells.iter().all(|&c| c % 2 == 0) {
            ps.push(assembly::prolongation_p1_coarse(cells));
            cells = cells.map(|c| c / 2);
        } else {
            let (p, coarse) = assembly::prolongation_q1_uneven(cells);
            ps.push(p);
            cells = coarse;
        }
        dofs = cells.iter().map(|c| c + 1).product();
    }
    ps
}

/// The sum of `a[i] b[i] w[i]` over the runs (`w` = 1 where `None`), in order.
fn wdot(runs: &[Range<usize>], a: &[f64], b: &[f64], w: Option<&[f64]>) -> f64 {
    let mut s = 0.0;
    for r in runs {
        for i in r.clone() {
            s += a[i] * b[i] * w.map_or(1.0, |w| w[i]);
        }
    }
    s
}

impl DistributedStokes {
    /// Set up this rank's part of the Stokes problem on `global` for `alpha = rho / dt` and
    /// `nu` with the serial solver's options (`method`, the tolerances and the block
    /// preconditioner's settings are read; the solve is always the GMRES above).
    pub fn new(
        global: &Mesh,
        alpha: f64,
        nu: f64,
        opts: StokesOptions,
        comm: &mut SlabComm,
    ) -> Result<DistributedStokes, String> {
        let t0 = Instant::now();
        if !(alpha.is_finite() && nu.is_finite() && alpha > 0.0 && nu > 0.0) {
            return Err(format!(
                "Stokes set-up: alpha = {alpha}, nu = {nu}: on MPI ranks both must be finite and > 0"
            ));
        }
        let (rank, size) = comm.rank_size();
        let slab = Slab::new(global.cells(), size, rank)?;
        let mesh = slab.local_mesh(global);
        let offset = slab.offset(global);
        let th = taylor_hood_matrices(&mesh, alpha, nu);
        let (n1, n2) = (mesh.n_p1(), mesh.n_p2());
        let fixed = wall_nodes(&slab, global, opts.outlet);
        let mut bt = th.b.clone().map(|b| b.transpose());
        for m in &mut bt {
            for (i, _) in fixed.iter().enumerate().filter(|(_, f)| **f) {
                let (s0, e0) = (m.row_ptr[i], m.row_ptr[i + 1]);
                m.vals[s0..e0].fill(0.0);
            }
        }
        let diag = th.a_raw.diagonal();
        let inv_diag: Vec<f64> = diag
            .iter()
            .zip(&fixed)
            .map(|(d, &f)| if f { 0.0 } else { 1.0 / d })
            .collect();
        // p = 0 on the outlet's vertices of the Laplacian (the serial `pressure_dirichlet`).
        let gd = global.p2_dims();
        let outlet_vertex: Vec<bool> = (0..n1)
            .map(|v| {
                opts.outlet.is_some_and(|w| {
                    let q = global.p2_coords(slab.global_node(slab.p2_of_p1(v)));
                    q[w.axis()] == if w.is_upper() { gd[w.axis()] - 1 } else { 0 }
                })
            })
            .collect();
        let mut lp = th.lp;
        for r in 0..n1 {
            for e in lp.row_ptr[r]..lp.row_ptr[r + 1] {
                let c = lp.col_idx[e] as usize;
                if c != r && (outlet_vertex[r] || outlet_vertex[c]) {
                    lp.vals[e] = 0.0;
                }
            }
        }
        let pmass: Vec<f64> = (0..n1).map(|i| th.mp.row_vals(i).iter().sum()).collect();
        let lp_diag = lp.diagonal();
        let wp: Vec<f64> = (0..n1)
            .map(|i| nu / pmass[i] + alpha / lp_diag[i])
            .collect();
        let runs2 = slab.owned_runs();
        let runs1 = slab.p1_owned_runs();
        let mut sums = [
            runs1
                .iter()
                .flat_map(|r| r.clone())
                .map(|i| pmass[i])
                .sum::<f64>(),
            runs1.iter().map(|r| r.len()).sum::<usize>() as f64,
        ];
        comm.sum(&mut sums);
        let open = opts.outlet.is_some();

        // The owned block of L_p on the owned mesh's vertices; the vertex plane above (the
        // neighbour's) held at zero.
        let own_mesh = slab.owned_mesh(global);
        let block_nodes = slab.owned_mesh_p1_nodes();
        let top = slab.local_p1_dims()[slab.axis] - 1;
        let held: Vec<bool> = (0..n1)
            .map(|v| {
                let d = slab.local_p1_dims();
                let q = [v % d[0], (v / d[0]) % d[1], v / (d[0] * d[1])];
                !slab.is_last() && q[slab.axis] == top
            })
            .collect();
        let block = block_of(&lp, &block_nodes, &held);
        // A block without a Dirichlet vertex is a Neumann Laplacian: its coarsest level pinned.
        let dirichlet = block_nodes.iter().any(|&v| held[v] || outlet_vertex[v]);
        let params = MultigridParams {
            coarse_max_dofs: PRESSURE_COARSE_MAX,
            pin_coarse: !dirichlet,
            ..MultigridParams::default()
        };
        let mg = Multigrid::new(
            block,
            p1_prolongations(own_mesh.cells(), PRESSURE_COARSE_MAX),
            &params,
        )
        .map_err(|e| format!("Stokes set-up: the pressure V-cycle: {e}"))?;

        let coarse = if size > 1 {
            let grid = CoarseGrid::at_most(global.cells(), COARSE_MAX_VERTICES);
            let mut fixed2 = vec![false; n2];
            for (v, &o) in outlet_vertex.iter().enumerate() {
                fixed2[slab.p2_of_p1(v)] = o;
            }
            let rows = grid.interpolation(&slab, fixed2);
            let p2 = |v: usize| slab.p2_of_p1(v);
            // A closed box's pressure Laplacian (Neumann all round) is singular.
            let form = if open {
                CoarseForm::Auto
            } else {
                CoarseForm::Singular
            };
            Some(
                Coarse::new(&lp, &runs1, rows, grid.vertices(), p2, form, comm)
                    .map_err(|e| format!("Stokes set-up: the pressure {e}"))?,
            )
        } else {
            None
        };
        let nb = block_nodes.len();
        let mut s = DistributedStokes {
            halo2: slab.halo(),
            halo1: slab.p1_halo(),
            slab,
            global: global.clone(),
            mesh,
            offset,
            alpha,
            nu,
            n2,
            n1,
            runs2,
            runs1,
            a: th.a_raw,
            mass: th.mass,
            b: th.b,
            bt,
            lp,
            fixed,
            inv_diag,
            diag,
            rigid: None,
            rigid_values: std::sync::Mutex::new(Vec::new()),
            pmass,
            wp,
            volume: sums[0],
            n1_global: sums[1],
            open,
            mg,
            held: block_nodes.iter().map(|&v| held[v]).collect(),
            block_nodes,
            block_r: vec![0.0; nb],
            block_z: vec![0.0; nb],
            coarse,
            theta: 0.0,
            delta: 0.0,
            buf: HaloBuffers::default(),
            setup_seconds: 0.0,
            seconds: StokesSeconds::default(),
            opts,
        };
        s.estimate_interval(comm);
        s.setup_seconds = t0.elapsed().as_secs_f64();
        Ok(s)
    }

    /// The number of local P2 nodes and P1 vertices.
    pub fn sizes(&self) -> (usize, usize) {
        (self.n2, self.n1)
    }

    /// The owned P2 nodes as runs of local indices.
    pub fn owned_runs(&self) -> &[Range<usize>] {
        &self.runs2
    }

    /// The owned P1 vertices as runs of local indices.
    pub fn owned_p1_runs(&self) -> &[Range<usize>] {
        &self.runs1
    }

    /// Whether local P2 node `n` carries velocity data (a wall other than the outlet).
    pub fn is_fixed(&self, n: usize) -> bool {
        self.fixed[n]
    }

    /// The ghosts of the velocity's components from the neighbours.
    pub fn exchange_u(&mut self, comm: &mut SlabComm, u: &mut [f64]) {
        for c in u.chunks_mut(self.n2) {
            comm.exchange(&self.halo2, c, &mut self.buf);
        }
    }

    /// The ghosts of a P1 vector from the neighbours.
    pub fn exchange_p(&mut self, comm: &mut SlabComm, p: &mut [f64]) {
        comm.exchange(&self.halo1, p, &mut self.buf);
    }

    /// Adds the particles' rigid-body operator to `A` for the following solves, or removes it
    /// (`None`): the Jacobi diagonal gets its diagonal, and the Chebyshev interval of the
    /// velocity block is estimated anew for `A + A_pen` where `estimate`, where the operator
    /// comes or goes, and at its first use (collective; every rank the same operator). The
    /// serial time loop likewise keeps the interval for `depsim::flow::INTERVAL_STEPS` steps:
    /// the operator changes little from step to step. The caller adds
    /// `RigidOperator::rhs_add_with` to the load.
    pub fn set_rigid(&mut self, comm: &mut SlabComm, rigid: Option<RigidOperator>, estimate: bool) {
        let had = self.rigid.is_some();
        for (i, d) in self.inv_diag.iter_mut().enumerate() {
            *d = if self.fixed[i] { 0.0 } else { self.diag[i] };
        }
        if let Some(r) = rigid.as_ref() {
            let slab = &self.slab;
            let d = &mut self.inv_diag;
            r.add_diagonal_with(|g, v| {
                if let Some(l) = slab.local_node(g) {
                    d[l] += v;
                }
            });
        }
        for d in self.inv_diag.iter_mut() {
            if *d != 0.0 {
                *d = 1.0 / *d;
            }
        }
        self.rigid = rigid;
        if had != self.rigid.is_some() || (estimate && had) {
            self.estimate_interval(comm);
        }
    }

    /// The rigid-body operator in use, taken out (to be rebuilt in its buffers and handed
    /// back to [`DistributedStokes::set_rigid`]).
    pub fn take_rigid(&mut self) -> Option<RigidOperator> {
        self.rigid.take()
    }

    /// The rigid-body operator in use.
    pub fn rigid(&self) -> Option<&RigidOperator> {
        self.rigid.as_ref()
    }

    /// The Chebyshev interval `[lambda_max / cheb_ratio, 1.1 lambda_max]` of the velocity
    /// block from the Lanczos estimate of `lambda_max(D^{-1} A)` (collective).
    fn estimate_interval(&mut self, comm: &mut SlabComm) {
        let lmax = self.lanczos_max(comm);
        let (lo, hi) = (lmax / self.opts.cheb_ratio, 1.1 * lmax);
        self.theta = 0.5 * (hi + lo);
        self.delta = 0.5 * (hi - lo);
    }

    /// `y += A_pen x` on the owned rows (`x` stacked, `3 n2`): each rank's part of the
    /// velocity at the collocation points from its owned nodes, the parts summed over the
    /// ranks (one all-reduction of 3 values a point), then every rank spreads the points'
    /// forces onto its owned nodes. Nothing without particles.
    fn rigid_add(&self, comm: &mut SlabComm, x: &[f64], y: &mut [f64]) {
        let Some(r) = self.rigid.as_ref() else {
            return;
        };
        let mut guard = self.rigid_values.lock().unwrap_or_else(|e| e.into_inner());
        let v = &mut *guard;
        owned_point_values(r, &self.slab, x, v);
        comm.sum(v);
        add_owned(r, &self.slab, v, y);
    }

    /// `y_c = s M x_c` on the owned rows (the ghosts of `x` current).
    pub fn mass_apply3(&self, x: &[Vec<f64>; 3], y: &mut [Vec<f64>; 3], s: f64) {
        for c in 0..3 {
            for r in &self.runs2 {
                for i in r.clone() {
                    let (cols, vals) = (self.mass.row_cols(i), self.mass.row_vals(i));
                    y[c][i] = s * cols
                        .iter()
                        .zip(vals)
                        .map(|(&j, &v)| v * x[c][j as usize])
                        .sum::<f64>();
                }
            }
        }
    }

    /// `y = A x` on the owned rows of every component (`x` stacked, `3 n2`; ghosts current),
    /// the three components in one pass over the matrix (read once for all three). `free`: the
    /// eliminated operator, the wall rows zero; `x` must then vanish on the walls (every
    /// Krylov vector does: the residual's and the operator's wall rows are zero, and so is
    /// `D^{-1}` there), so that the wall columns drop out by themselves.
    fn apply_a(&self, x: &[f64], y: &mut [f64], free: bool) {
        let n2 = self.n2;
        let (x0, rest) = x.split_at(n2);
        let (x1, x2) = rest.split_at(n2);
        let (y0, rest) = y.split_at_mut(n2);
        let (y1, y2) = rest.split_at_mut(n2);
        for r in &self.runs2 {
            for i in r.clone() {
                if free && self.fixed[i] {
                    (y0[i], y1[i], y2[i]) = (0.0, 0.0, 0.0);
                    continue;
                }
                let (lo, hi) = (self.a.row_ptr[i], self.a.row_ptr[i + 1]);
                let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
                for (&j, &v) in self.a.col_idx[lo..hi].iter().zip(&self.a.vals[lo..hi]) {
                    let j = j as usize;
                    s0 += v * x0[j];
                    s1 += v * x1[j];
                    s2 += v * x2[j];
                }
                (y0[i], y1[i], y2[i]) = (s0, s1, s2);
            }
        }
    }

    /// `y_u += B^T x_p` on the owned rows (walls' rows zero).
    fn add_bt(&self, xp: &[f64], yu: &mut [f64]) {
        let n2 = self.n2;
        for c in 0..3 {
            let m = &self.bt[c];
            for r in &self.runs2 {
                for i in r.clone() {
                    yu[c * n2 + i] += m
                        .row_cols(i)
                        .iter()
                        .zip(m.row_vals(i))
                        .map(|(&j, &v)| v * xp[j as usize])
                        .sum::<f64>();
                }
            }
        }
    }

    /// `y_p = B x_u` on the owned vertices.
    fn apply_b(&self, xu: &[f64], yp: &mut [f64]) {
        let n2 = self.n2;
        for r in &self.runs1 {
            for i in r.clone() {
                let mut s = 0.0;
                for c in 0..3 {
                    let m = &self.b[c];
                    s += m
                        .row_cols(i)
                        .iter()
                        .zip(m.row_vals(i))
                        .map(|(&j, &v)| v * xu[c * n2 + j as usize])
                        .sum::<f64>();
                }
                yp[i] = s;
            }
        }
    }

    /// `y = L_p x` on the owned vertices.
    fn apply_lp(&self, x: &[f64], y: &mut [f64]) {
        for r in &self.runs1 {
            for i in r.clone() {
                y[i] = self
                    .lp
                    .row_cols(i)
                    .iter()
                    .zip(self.lp.row_vals(i))
                    .map(|(&j, &v)| v * x[j as usize])
                    .sum::<f64>();
            }
        }
    }

    /// The eliminated saddle-point operator: `y = [A x_u + B^T x_p; B x_u]` on the owned rows
    /// (`x = [x_u (3 n2); x_p (n1)]`, zero on the walls; its ghosts brought up to date).
    fn operator(&mut self, comm: &mut SlabComm, x: &mut [f64], y: &mut [f64]) {
        let t = Instant::now();
        let n = 3 * self.n2;
        let (xu, xp) = x.split_at_mut(n);
        self.exchange_u(comm, xu);
        self.exchange_p(comm, xp);
        let (yu, yp) = y.split_at_mut(n);
        self.apply_a(xu, yu, true);
        self.rigid_add(comm, xu, yu);
        self.add_bt(xp, yu);
        self.apply_b(xu, yp);
        self.seconds.operator += t.elapsed().as_secs_f64();
    }

    /// `lambda_max(D^{-1} A)` of the eliminated operator by Lanczos on `D^{-1/2} A D^{-1/2}`
    /// (the start vector a function of the global node index, the same on any rank count).
    fn lanczos_max(&mut self, comm: &mut SlabComm) -> f64 {
        let (n2, n) = (self.n2, 3 * self.n2);
        let sq: Vec<f64> = self.inv_diag.iter().map(|d| d.sqrt()).collect();
        let mut v = vec![0.0; n];
        for c in 0..3 {
            for r in &self.runs2 {
                for i in r.clone() {
                    if !self.fixed[i] {
                        let g = self.slab.global_node(i) * 3 + c;
                        v[c * n2 + i] = depsim::linalg::pseudo_random(g);
                    }
                }
            }
        }
        let runs3: Vec<Range<usize>> = (0..3)
            .flat_map(|c| {
                self.runs2
                    .iter()
                    .map(move |r| r.start + c * n2..r.end + c * n2)
            })
            .collect();
        let mut nv = [wdot(&runs3, &v, &v, None)];
        comm.sum(&mut nv);
        v.iter_mut().for_each(|x| *x /= nv[0].sqrt());
        let (mut w, mut t, mut v_old) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let iters = self.opts.eig_iters.clamp(1, 64);
        let (mut al, mut be) = (vec![], vec![]);
        for j in 0..iters {
            for k in 0..n {
                t[k] = sq[k % n2] * v[k];
            }
            self.exchange_u(comm, &mut t);
            self.apply_a(&t, &mut w, true);
            self.rigid_add(comm, &t, &mut w);
            let bprev = if j > 0 { be[j - 1] } else { 0.0 };
            for k in 0..n {
                w[k] = sq[k % n2] * w[k] - bprev * v_old[k];
            }
            let mut a = [wdot(&runs3, &w, &v, None)];
            comm.sum(&mut a);
            w.iter_mut().zip(&v).for_each(|(wi, vi)| *wi -= a[0] * vi);
            al.push(a[0]);
            let mut b = [wdot(&runs3, &w, &w, None)];
            comm.sum(&mut b);
            let b = b[0].sqrt();
            if b.is_nan() || b <= 1e-12 * a[0].abs() {
                break;
            }
            be.push(b);
            v_old.copy_from_slice(&v);
            v.iter_mut().zip(&w).for_each(|(vi, wi)| *vi = wi / b);
        }
        let m = al.len();
        tridiag_max_eig(&al, &be[..m.saturating_sub(1)])
    }

    /// `z = Â^{-1} r`: the Chebyshev polynomial `p(D^{-1} A) D^{-1} r` (the serial block
    /// solvers' recurrence); `cd`, `cr` scratch of `3 n2`.
    fn velocity_block(
        &mut self,
        comm: &mut SlabComm,
        r: &[f64],
        z: &mut [f64],
        cd: &mut [f64],
        cr: &mut [f64],
    ) {
        let t = Instant::now();
        let n2 = self.n2;
        let (theta, delta) = (self.theta, self.delta);
        let c = 1.0 / theta;
        for k in 0..3 * n2 {
            cd[k] = c * self.inv_diag[k % n2] * r[k];
            z[k] = cd[k];
        }
        let sigma = theta / delta;
        let mut rho = 1.0 / sigma;
        for _ in 1..self.opts.cheb_degree {
            self.exchange_u(comm, z);
            self.apply_a(z, cr, true);
            self.rigid_add(comm, z, cr);
            let rho_new = 1.0 / (2.0 * sigma - rho);
            let (c1, c2) = (rho_new * rho, 2.0 * rho_new / delta);
            for k in 0..3 * n2 {
                cd[k] = c1 * cd[k] + c2 * self.inv_diag[k % n2] * (r[k] - cr[k]);
                z[k] += cd[k];
            }
            rho = rho_new;
        }
        self.seconds.velocity += t.elapsed().as_secs_f64();
    }

    /// The sum of `v` over the owned vertices, over all ranks.
    fn p_sum(&self, comm: &mut SlabComm, v: &[f64]) -> f64 {
        let mut s = [self
            .runs1
            .iter()
            .flat_map(|r| r.clone())
            .map(|i| v[i])
            .sum::<f64>()];
        comm.sum(&mut s);
        s[0]
    }

    /// `z = L̃^{-1} r` on the owned vertices: the owned block's V-cycle (one rank: the serial
    /// V-cycle), on more ranks balanced with the coarse correction.
    fn laplacian_inverse(&mut self, comm: &mut SlabComm, r: &mut [f64], z: &mut [f64]) {
        let Some(mut co) = self.coarse.take() else {
            self.block(r, z);
            return;
        };
        let n1 = self.n1;
        let (mut q1, mut t, mut u) = (vec![0.0; n1], vec![0.0; n1], vec![0.0; n1]);
        let node = |v: usize| self.slab.p2_of_p1(v);
        co.apply(comm, &self.runs1, node, r, &mut q1);
        self.exchange_p(comm, &mut q1);
        self.apply_lp(&q1, &mut t);
        for run in &self.runs1 {
            for i in run.clone() {
                t[i] = r[i] - t[i];
            }
        }
        self.block(&t, z);
        self.exchange_p(comm, z);
        self.apply_lp(z, &mut t);
        let node = |v: usize| self.slab.p2_of_p1(v);
        co.apply(comm, &self.runs1, node, &t, &mut u);
        for run in &self.runs1 {
            for i in run.clone() {
                z[i] += q1[i] - u[i];
            }
        }
        self.coarse = Some(co);
    }

    /// `z = B r` on the owned vertices: the owned block's V-cycle, the vertex plane above
    /// held at zero (its entries of `z` are the neighbour's, replaced at the next exchange).
    fn block(&mut self, r: &[f64], z: &mut [f64]) {
        for (k, &l) in self.block_nodes.iter().enumerate() {
            self.block_r[k] = if self.held[k] { 0.0 } else { r[l] };
        }
        self.mg.apply(&self.block_r, &mut self.block_z);
        for (k, &l) in self.block_nodes.iter().enumerate() {
            z[l] = self.block_z[k];
        }
    }

    /// `z = Ŝ^{-1} r = gamma (nu M_p^{-1} r + alpha Q L̃^{-1} Q r)`, Q the projection on zero
    /// sum in a closed box (the serial block solvers' pressure block).
    fn pressure_block(&mut self, comm: &mut SlabComm, r: &[f64], z: &mut [f64]) {
        let t0 = Instant::now();
        let n1 = self.n1;
        let mean = if self.open {
            0.0
        } else {
            self.p_sum(comm, r) / self.n1_global
        };
        let mut t1: Vec<f64> = r.iter().map(|x| x - mean).collect();
        let mut t2 = vec![0.0; n1];
        self.laplacian_inverse(comm, &mut t1, &mut t2);
        let m2 = if self.open {
            0.0
        } else {
            self.p_sum(comm, &t2) / self.n1_global
        };
        let g = self.opts.gmres_pressure_scale;
        let (nu, alpha) = (g * self.nu, g * self.alpha);
        for run in &self.runs1 {
            for i in run.clone() {
                z[i] = nu * r[i] / self.pmass[i] + alpha * (t2[i] - m2);
            }
        }
        self.seconds.pressure += t0.elapsed().as_secs_f64();
    }

    /// `z = P^{-1} r`, the block upper-triangular preconditioner (`w`, `cd`, `cr` scratch of
    /// `3 n2`).
    fn precondition(
        &mut self,
        comm: &mut SlabComm,
        r: &[f64],
        z: &mut [f64],
        scratch: &mut [Vec<f64>; 3],
    ) {
        let n = 3 * self.n2;
        let (ru, rp) = r.split_at(n);
        let (zu, zp) = z.split_at_mut(n);
        self.pressure_block(comm, rp, zp);
        zp.iter_mut().for_each(|x| *x = -*x);
        let [w, cd, cr] = scratch;
        w.fill(0.0);
        self.exchange_p(comm, zp);
        self.add_bt(zp, w);
        for k in 0..n {
            w[k] = ru[k] - w[k];
        }
        self.velocity_block(comm, w, zu, cd, cr);
    }

    /// `<x, y>_W` over the owned entries of all ranks, for several `y` at once, and `<x, x>_W`
    /// after them where `with_self`: one all-reduction.
    fn wdots(&self, comm: &mut SlabComm, x: &[f64], ys: &[Vec<f64>], with_self: bool) -> Vec<f64> {
        let n = 3 * self.n2;
        let mut out: Vec<f64> = ys
            .iter()
            .map(Vec::as_slice)
            .chain(with_self.then_some(x))
            .map(|y| {
                let mut s = 0.0;
                for c in 0..3 {
                    for r in &self.runs2 {
                        for i in r.clone() {
                            let k = c * self.n2 + i;
                            s += x[k] * y[k] * self.inv_diag[i];
                        }
                    }
                }
                s + wdot(&self.runs1, &x[n..], &y[n..], Some(&self.wp))
            })
            .collect();
        comm.sum(&mut out);
        out
    }

    /// The residual `r = [F - A u - B^T p; -B u]` on the owned rows (walls' rows zero; in a
    /// closed box the pressure part's sum removed), `u`, `p` with their ghosts brought up to
    /// date.
    fn residual(&mut self, comm: &mut SlabComm, f: &[f64], x: &mut [f64], r: &mut [f64]) {
        let n = 3 * self.n2;
        {
            let (xu, xp) = x.split_at_mut(n);
            self.exchange_u(comm, xu);
            self.exchange_p(comm, xp);
        }
        let (xu, xp) = x.split_at(n);
        let (ru, rp) = r.split_at_mut(n);
        self.apply_a(xu, ru, false);
        self.rigid_add(comm, xu, ru);
        self.add_bt(xp, ru);
        for c in 0..3 {
            for run in &self.runs2 {
                for i in run.clone() {
                    let k = c * self.n2 + i;
                    ru[k] = if self.fixed[i] { 0.0 } else { f[k] - ru[k] };
                }
            }
        }
        self.apply_b(xu, rp);
        // A closed box: the component along the P1 mass vector removed (the serial
        // `divergence_residual`; nonzero only where the wall data carry a net flux).
        let mean = if self.open {
            0.0
        } else {
            self.p_sum(comm, rp) / self.volume
        };
        for run in &self.runs1 {
            for i in run.clone() {
                rp[i] = mean * self.pmass[i] - rp[i];
            }
        }
    }

    /// Solve. On entry `u` holds the initial guess off the walls and the wall data on them,
    /// `p` the initial pressure (local vectors: the owned entries are read); `f` the load
    /// (owned rows). On return `u`, `p` hold the solution, their ghosts current; in a closed
    /// box `p` has zero mean.
    pub fn solve(
        &mut self,
        comm: &mut SlabComm,
        f: &[Vec<f64>; 3],
        u: &mut [Vec<f64>; 3],
        p: &mut [f64],
    ) -> Result<DistributedStokesInfo, String> {
        let t0 = Instant::now();
        let (n2, n1) = (self.n2, self.n1);
        let n = 3 * n2;
        let mut x = vec![0.0; n + n1];
        let mut fs = vec![0.0; n];
        for c in 0..3 {
            x[c * n2..(c + 1) * n2].copy_from_slice(&u[c]);
            fs[c * n2..(c + 1) * n2].copy_from_slice(&f[c]);
        }
        x[n..].copy_from_slice(p);
        let bad = x.iter().chain(&fs).any(|v| !v.is_finite());
        let bad = comm.max(if bad { 1.0 } else { 0.0 }) > 0.0;
        if bad {
            return Err("Stokes solve: the load or the initial guess is not finite".into());
        }
        // The yardstick E = (u . A u + F_free . D^{-1} F_free)^(1/2).
        let mut au = vec![0.0; n];
        {
            let (xu, _) = x.split_at_mut(n);
            self.exchange_u(comm, xu);
        }
        self.apply_a(&x[..n], &mut au, false);
        self.rigid_add(comm, &x[..n], &mut au);
        let mut e = [0.0, 0.0];
        for c in 0..3 {
            for r in &self.runs2 {
                for i in r.clone() {
                    let k = c * n2 + i;
                    e[0] += x[k] * au[k];
                    e[1] += fs[k] * fs[k] * self.inv_diag[i];
                }
            }
        }
        drop(au);
        comm.sum(&mut e);
        let scale = (e[0].max(0.0) + e[1].max(0.0)).sqrt();
        let mut info = DistributedStokesInfo::default();
        if scale == 0.0 {
            u.iter_mut().for_each(|c| c.fill(0.0));
            p.fill(0.0);
            info.seconds = t0.elapsed().as_secs_f64();
            return Ok(info);
        }
        let tol = GMRES_TOL_FACTOR * self.opts.rtol * scale;
        let m = self.opts.gmres_restart.max(2);
        let mut r = vec![0.0; n + n1];
        let mut basis: Vec<Vec<f64>> = Vec::with_capacity(m + 1);
        let mut zs: Vec<Vec<f64>> = Vec::with_capacity(m);
        let mut w = vec![0.0; n + n1];
        let mut scratch = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        let max_iter = self.opts.max_outer;
        let rel;
        loop {
            self.residual(comm, &fs, &mut x, &mut r);
            let beta = self.wdots(comm, &r, &[], true)[0].sqrt();
            if !beta.is_finite() {
                return Err(format!(
                    "Stokes solve: GMRES residual not finite after {} iterations",
                    info.iterations
                ));
            }
            if beta <= tol {
                rel = beta / scale;
                break;
            }
            if info.iterations >= max_iter {
                return Err(format!(
                    "Stokes solve: GMRES did not converge in {max_iter} iterations (relative residual {:.3e}, \
                     tolerance {:.1e})",
                    beta / scale,
                    GMRES_TOL_FACTOR * self.opts.rtol
                ));
            }
            info.cycles += 1;
            basis.clear();
            zs.clear();
            basis.push(r.iter().map(|v| v / beta).collect());
            let mut g = vec![0.0; m + 1];
            g[0] = beta;
            let mut h: Vec<Vec<f64>> = Vec::with_capacity(m);
            let mut rot: Vec<(f64, f64)> = Vec::with_capacity(m);
            for j in 0..m {
                let mut z = vec![0.0; n + n1];
                self.precondition(comm, &basis[j], &mut z, &mut scratch);
                self.operator(comm, &mut z, &mut w);
                zs.push(z);
                let tk = Instant::now();
                // Classical Gram-Schmidt (the products with the basis and the norm of w in one
                // all-reduction, the new norm in a second), repeated once where the norm fell
                // below 1e-4 of what it was (as the serial GMRES: the basis then orthogonal to
                // about eps / 1e-4).
                let mut hj = vec![0.0; j + 2];
                let mut before = f64::INFINITY;
                let mut hn = 0.0;
                for pass in 0..2 {
                    let mut c = self.wdots(comm, &w, &basis[..=j], true);
                    let ww = c.pop().expect("the norm");
                    if pass == 0 {
                        before = ww.sqrt();
                    }
                    for (k, ck) in c.iter().enumerate() {
                        hj[k] += ck;
                        w.iter_mut()
                            .zip(&basis[k])
                            .for_each(|(wi, vi)| *wi -= ck * vi);
                    }
                    hn = self.wdots(comm, &w, &[], true)[0].sqrt();
                    if hn >= 1e-4 * before {
                        break;
                    }
                }
                hj[j + 1] = hn;
                for (k, &(c, s)) in rot.iter().enumerate() {
                    let (a, b) = (hj[k], hj[k + 1]);
                    hj[k] = c * a + s * b;
                    hj[k + 1] = -s * a + c * b;
                }
                let (a, b) = (hj[j], hj[j + 1]);
                let d = a.hypot(b);
                let (c, s) = if d == 0.0 { (1.0, 0.0) } else { (a / d, b / d) };
                rot.push((c, s));
                hj[j] = d;
                hj[j + 1] = 0.0;
                g[j + 1] = -s * g[j];
                g[j] *= c;
                h.push(hj);
                info.iterations += 1;
                self.seconds.krylov += tk.elapsed().as_secs_f64();
                if g[j + 1].abs() <= tol || hn == 0.0 || info.iterations >= max_iter || j + 1 == m {
                    break;
                }
                basis.push(w.iter().map(|v| v / hn).collect());
            }
            // y = H^{-1} g, x += Z y.
            let tk = Instant::now();
            let k = h.len();
            let mut y = vec![0.0; k];
            for i in (0..k).rev() {
                let mut s = g[i];
                for jj in i + 1..k {
                    s -= h[jj][i] * y[jj];
                }
                y[i] = s / h[i][i];
            }
            for (zj, yj) in zs.iter().zip(&y) {
                x.iter_mut().zip(zj).for_each(|(xi, zi)| *xi += yj * zi);
            }
            self.seconds.krylov += tk.elapsed().as_secs_f64();
        }
        info.residual = rel;
        // The closed box's pressure: its mass-weighted mean removed.
        if !self.open {
            let xp = &x[n..];
            let mut s = [wdot(&self.runs1, xp, &self.pmass, None)];
            comm.sum(&mut s);
            let mean = s[0] / self.volume;
            x[n..].iter_mut().for_each(|v| *v -= mean);
        }
        {
            let (xu, xp) = x.split_at_mut(n);
            self.exchange_u(comm, xu);
            self.exchange_p(comm, xp);
        }
        for c in 0..3 {
            u[c].copy_from_slice(&x[c * n2..(c + 1) * n2]);
        }
        p.copy_from_slice(&x[n..]);
        info.seconds = t0.elapsed().as_secs_f64();
        Ok(info)
    }
}
