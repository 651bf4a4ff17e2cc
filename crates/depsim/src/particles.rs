//! Rigid spheres in the fictitious-domain formulation: their state, the collision barrier, and
//! step (3) of the Marchuk-Yanenko splitting, the rigid-body constraint enforced by a
//! distributed Lagrange multiplier (DLM) on collocation points (Glowinski, Pan, Hesla &
//! Joseph 1999, Int. J. Multiphase Flow 25:755, section 4; the paper's section 2.2).
//!
//! # The DLM step
//! Given the velocity `u~` after the Stokes and advection steps, and for each particle its
//! velocity and angular velocity `Y~ = (U, w)` of the last step, find `u`, `Y` and the
//! multiplier `lambda` (a vector at each collocation point `x_k` of each particle) such that
//!
//! ```text
//!   rho_L/dt M (u - u~) . v + (1 - rho_L/rho_p)/dt [m (U - U~).V + I (w - w~).xi]
//!       = F.V + T.xi + sum_k lambda_k . (v(x_k) - V - xi x (x_k - X))   for all v, V, xi
//!   u(x_k) = U + w x (x_k - X)                                           for every k
//! ```
//!
//! (F, T: the non-hydrodynamic force and torque: electric, external, buoyancy-corrected
//! weight, collision barrier). The fluid-particle force `lambda` appears with opposite signs
//! in the fluid and the particle equations, so it cancels in the combined system: the total
//! momentum `rho_L sum_i m_i u_i + (rho_p - rho_L) V_p U` changes by exactly `dt sum F`, and
//! likewise the angular momentum (P2 interpolation reproduces linear functions, so the
//! multiplier's moment about the origin is the same seen from the nodes and from the points).
//! The unit tests check both.
//!
//! `M` is the HRZ-lumped (diagonal, positive) P2 mass matrix, so `u = u~ + D B^T lambda`
//! with `D = dt / (rho_L m_i)` and `B` the interpolation at the points. Eliminating `u`:
//! `Q lambda = C Y - B u~` with `Q = B D B^T` (one scalar SPD operator, the same for the three
//! components) and `(C Y)_k = U + w x r_k`; the particle equations then give the small system
//! `(M_p'/dt + C^T Q^{-1} C) Y = F + M_p' Y~/dt + C^T Q^{-1} B u~` (6 unknowns per particle,
//! `M_p' = (1 - rho_L/rho_p) diag(m, m, m, I, I, I)`; it is positive definite even for light
//! particles because `C^T Q^{-1} C` is about `rho_L V_p / dt`). Q couples only particles
//! whose points share nodes, so the step works cluster by cluster ([`Clusters`]). A
//! cluster of up to four particles takes 18 conjugate gradient solves per particle on the
//! cluster's points, and its 6n x 6n system is formed and factorised. A larger one, each of
//! whose particles has its own block of Q factorised ([`PointBlocks`], particles of up to
//! [`DENSE_POINTS_MAX`] points), solves the multiplier and the motion at once by MINRES on
//! the symmetric saddle point `[Q, -C; -C^T, -M_p'/dt] [lambda; Y] = [-B u~; -F - M_p' Y~/dt]`
//! ([`cluster_minres`]), preconditioned by those factors and each particle's own 6 x 6
//! system: one Q product an iteration. The iterations follow how closely the nearest
//! neighbours sit, not how many particles the cluster holds: 23-35 for 686 to 5586 particles
//! on a lattice whose neighbours are 0.6-1 radius apart; 35, 43 and 54 for 500, 1000 and 2000
//! random ones at least half a radius apart (more pairs near that bound), 26-30 for as many
//! at least 0.62 radius apart; a few hundred at 0.2-0.6 radius (docs/BENCHMARKS.md, "Many particles on a lattice"). The slow modes are
//! multipliers on the points of close pairs, which the particles' own blocks do not couple
//! (the collision barrier pushes apart pairs closer than a cell, 0.83 radius for those
//! particles). A large cluster with a particle of more than [`DENSE_POINTS_MAX`] points
//! takes the system by CG ([`cluster_cg`]), each product three Q solves on the cluster's
//! points. The other clusters take `Q^{-1} B u~` from three solves on their points together.
//!
//! The paper names an H1 inner product for the multiplier. In the collocation form used here
//! (as in Glowinski et al. 1999, section 4) the multiplier is a sum of point forces and its
//! pairing with a velocity is `sum_k lambda_k . v(x_k)`: the converged step is fixed by the
//! collocation points, and an H1 Gram matrix would only change the CG's iterates.
//!
//! Collocation points: the P2 velocity nodes at distance < `a - 0.5 s` from the centre
//! (`s` = the smallest P2 node spacing) and points on the sphere `|x - X| = a`, on rings of
//! equal polar spacing `SURFACE_SPACING * s` (mirror-symmetric like the mesh).
//! Without the surface points the rigid region ends at the last node inside, and the
//! hydrodynamic radius jumps by up to half a node spacing as a particle moves.

use crate::fem::p2_values;
use crate::linalg::cg::{
    pcg_from, CgParams, CgWorkspace, Identity, LinOp, LinOpMut, Preconditioner, SolveError,
};
use crate::linalg::vec3::{self, add, cross, norm, scale, sub};
use crate::linalg::Summation;
use crate::linalg::{minres, MinresError, MinresParams, MinresWorkspace};
use crate::mesh::Mesh;
use rayon::prelude::*;
use rustc_hash::FxHashMap as HashMap;
use std::fmt;

/// Spacing of the surface collocation points, in smallest P2 node spacings.
pub const SURFACE_SPACING: f64 = 1.25;

/// Force and torque on one particle (N, N m).
pub type Wrench = ([f64; 3], [f64; 3]);

/// A rigid sphere and its motion.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidBody {
    /// m.
    pub center: [f64; 3],
    /// m.
    pub radius: f64,
    /// kg/m^3.
    pub density: f64,
    /// m/s.
    pub velocity: [f64; 3],
    /// rad/s.
    pub omega: [f64; 3],
}

impl RigidBody {
    /// A body at rest with centre (m), radius (m) and density (kg/m^3).
    pub fn new(center: [f64; 3], radius: f64, density: f64) -> RigidBody {
        RigidBody {
            center,
            radius,
            density,
            velocity: [0.0; 3],
            omega: [0.0; 3],
        }
    }

    /// m^3.
    pub fn volume(&self) -> f64 {
        4.0 / 3.0 * std::f64::consts::PI * self.radius.powi(3)
    }

    /// kg.
    pub fn mass(&self) -> f64 {
        self.density * self.volume()
    }

    /// Moment of inertia of a homogeneous sphere, 2/5 m a^2 (kg m^2).
    pub fn inertia(&self) -> f64 {
        0.4 * self.mass() * self.radius * self.radius
    }

    /// Velocity of the rigid motion at `x`: `U + w x (x - X)`.
    pub fn rigid_velocity(&self, x: [f64; 3]) -> [f64; 3] {
        let r = sub(x, self.center);
        add(self.velocity, cross(self.omega, r))
    }
}

/// Why a DLM step failed.
#[derive(Clone, Debug, PartialEq)]
pub enum DlmError {
    /// The multiplier CG did not converge (a collocation set too dense for the mesh).
    Multiplier {
        /// Iterations done.
        iterations: usize,
        /// The last relative residual (NaN when the CG broke down).
        residual: f64,
    },
    /// The 6N x 6N rigid-body system is not positive definite (should not happen).
    RigidSystem {
        /// The index of the failing pivot.
        pivot: usize,
        /// The pivot's value.
        value: f64,
    },
    /// NaN or Inf in the input velocity or forces.
    NotFinite(&'static str),
    /// A particle centre outside the box.
    OutsideBox {
        /// Index of the particle.
        particle: usize,
        /// Its centre (m).
        center: [f64; 3],
    },
}

impl fmt::Display for DlmError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DlmError::Multiplier {
                iterations,
                residual,
            } => write!(
                f,
                "rigid-body constraint: multiplier CG did not converge in {iterations} iterations (relative residual {residual:.3e})"
            ),
            DlmError::RigidSystem { pivot, value } => write!(
                f,
                "rigid-body constraint: the particle system is not positive definite (pivot {pivot} = {value:.3e})"
            ),
            DlmError::NotFinite(what) => write!(f, "rigid-body constraint: {what} is NaN or infinite"),
            DlmError::OutsideBox { particle, center } => write!(
                f,
                "rigid-body constraint: particle {particle} centre {center:?} lies outside the box"
            ),
        }
    }
}

impl std::error::Error for DlmError {}

/// Iterations and residual of one DLM step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DlmInfo {
    /// Collocation points of all particles.
    pub points: usize,
    /// CG iterations, all multiplier solves together.
    pub iterations: usize,
    /// Largest final relative residual of the multiplier solves.
    pub residual: f64,
    /// Largest violation of the constraint afterwards, max_k |u(x_k) - U - w x r_k| (m/s).
    pub constraint: f64,
}

/// HRZ-lumped P2 mass matrix: each tetrahedron gives V/36 to each vertex and 4V/27 to each
/// edge midpoint (its consistent mass matrix's diagonal, 6V/420 and 32V/420, scaled to sum
/// to V). Positive, unlike row-sum lumping of P2 (which gives zero vertex masses).
pub fn lumped_mass(mesh: &Mesh) -> Vec<f64> {
    let mut m = vec![0.0; mesh.n_p2()];
    for ci in 0..mesh.n_cells() {
        cell_mass_shares(mesh, mesh.cell_coords(ci), |n, share| m[n] += share);
    }
    m
}

/// Cell `c`'s shares of [`lumped_mass`], `f(node, share)`: its tetrahedra in order, each
/// node of each.
fn cell_mass_shares(mesh: &Mesh, c: [usize; 3], mut f: impl FnMut(usize, f64)) {
    let h = mesh.cell_widths(c);
    let v = h[0] * h[1] * h[2] / 6.0;
    for t in 0..6 {
        let nodes = mesh.tet_nodes(c, t);
        for (l, &n) in nodes.iter().enumerate() {
            f(n, if l < 4 { v / 36.0 } else { 4.0 * v / 27.0 });
        }
    }
}

/// [`lumped_mass`] at the one node `g`, bit for bit: the same contributions added in the same
/// order (its cells by increasing index, their tetrahedra in order), without a vector over
/// the mesh.
pub fn lumped_mass_at(mesh: &Mesh, g: usize) -> f64 {
    let q = mesh.p2_coords(g);
    let cells = mesh.cells();
    // The cells holding the node along each axis: both sides of a grid line, one otherwise.
    let range = |k: usize| {
        let (lo, hi) = if q[k].is_multiple_of(2) {
            ((q[k] / 2).saturating_sub(1), (q[k] / 2).min(cells[k] - 1))
        } else {
            (q[k] / 2, q[k] / 2)
        };
        lo..=hi
    };
    let mut m = 0.0;
    for c2 in range(2) {
        for c1 in range(1) {
            for c0 in range(0) {
                cell_mass_shares(mesh, [c0, c1, c2], |n, share| {
                    if n == g {
                        m += share;
                    }
                });
            }
        }
    }
    m
}

/// What a [`Dlm`] knows of the mesh's nodes: vectors over the mesh, or the nodes its builds
/// touch alone.
enum NodeData {
    /// The lumped masses, and each node's collocation index + 1 while [`Dlm::prepare`] builds
    /// (0 = not touched; reset after each build).
    Whole { mass: Vec<f64>, stamp: Vec<u32> },
    /// The nodes of the last build (and of this one while it builds), each with its lumped
    /// mass, the build that touched it last and its index there; builds count from 1.
    Nodes {
        map: HashMap<usize, Touched>,
        build: u32,
    },
}

/// A node of [`NodeData::Nodes`].
struct Touched {
    mass: f64,
    build: u32,
    index: u32,
}

/// Physical data of a DLM step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DlmParams {
    /// Liquid density (kg/m^3).
    pub rho_l: f64,
    /// s.
    pub dt: f64,
    /// Relative tolerance of the multiplier CG.
    pub rtol: f64,
    /// Most multiplier CG iterations before the step fails.
    pub max_iter: usize,
}

/// The collocation points and interpolation rows of all particles, rebuilt at every step
/// into buffers that keep their capacity (no allocation once the largest set has been seen).
struct Collocation {
    /// Per point: owning particle, and position.
    owner: Vec<usize>,
    x: Vec<[f64; 3]>,
    /// Interpolation rows in local node numbering: point k uses `cols/w[ptr[k]..ptr[k+1]]`.
    ptr: Vec<usize>,
    cols: Vec<u32>,
    w: Vec<f64>,
    /// Local node -> global P2 node, its lumped mass `m` and `D = dt / (rho_L m)`.
    nodes: Vec<usize>,
    m: Vec<f64>,
    d: Vec<f64>,
    /// Per local node: the first particle whose point interpolates from it.
    node_owner: Vec<u32>,
    /// Pairs of particles whose points share a node (repeats allowed): the couplings of Q.
    links: Vec<(u32, u32)>,
}

/// The particles whose collocation points share nodes, directly or through others: `Q = B D
/// B^T` couples the points of one cluster only, so the multiplier solves and the rigid-body
/// system of the DLM step split by cluster, and the step's cost grows with the particles
/// rather than with their square. Built by [`Dlm::prepare`] in buffers that keep their
/// capacity. Each list is in increasing order within a cluster; the clusters are ordered by
/// their first particle.
#[derive(Default)]
struct Clusters {
    /// Cluster c: particles `parts[part_ptr[c]..part_ptr[c + 1]]`, points
    /// `points[point_ptr[c]..]`, local nodes `nodes[node_ptr[c]..]`.
    part_ptr: Vec<usize>,
    parts: Vec<u32>,
    point_ptr: Vec<usize>,
    points: Vec<u32>,
    node_ptr: Vec<usize>,
    nodes: Vec<u32>,
    /// Per particle: its cluster and its place in that cluster's list.
    of_part: Vec<(usize, usize)>,
    /// Per particle its first point, and one past the last point (a particle's points are
    /// consecutive).
    start: Vec<usize>,
    /// Per local node: its place in its cluster's node list.
    node_slot: Vec<u32>,
    /// Union-find parents of the particles, and per root its cluster (scratch).
    parent: Vec<usize>,
    root_cluster: Vec<usize>,
}

/// `out`: the values of `items` (cluster, value) grouped by cluster in their order, `ptr` the
/// start of each cluster's group (a counting sort into reused buffers).
fn sort_by_cluster(
    ptr: &mut Vec<usize>,
    out: &mut Vec<u32>,
    nc: usize,
    items: impl Iterator<Item = (usize, u32)> + Clone,
) {
    ptr.clear();
    ptr.resize(nc + 1, 0);
    for (c, _) in items.clone() {
        ptr[c + 1] += 1;
    }
    for c in 0..nc {
        ptr[c + 1] += ptr[c];
    }
    out.clear();
    out.resize(ptr[nc], 0);
    for (c, v) in items {
        out[ptr[c]] = v;
        ptr[c] += 1;
    }
    for c in (1..=nc).rev() {
        ptr[c] = ptr[c - 1];
    }
    ptr[0] = 0;
}

impl Clusters {
    fn len(&self) -> usize {
        self.part_ptr.len() - 1
    }

    fn find(parent: &mut [usize], mut i: usize) -> usize {
        while parent[i] != i {
            parent[i] = parent[parent[i]];
            i = parent[i];
        }
        i
    }

    /// The clusters of the `nb` particles of `col`.
    fn build(&mut self, col: &Collocation, nb: usize) {
        self.start.clear();
        self.start.resize(nb + 1, col.owner.len());
        for k in (0..col.owner.len()).rev() {
            self.start[col.owner[k]] = k;
        }
        for i in (0..nb).rev() {
            self.start[i] = self.start[i].min(self.start[i + 1]);
        }
        self.parent.clear();
        self.parent.extend(0..nb);
        for &(a, b) in &col.links {
            let (ra, rb) = (
                Self::find(&mut self.parent, a as usize),
                Self::find(&mut self.parent, b as usize),
            );
            if ra != rb {
                // The smaller index as the root: the root is the cluster's first particle.
                let (lo, hi) = (ra.min(rb), ra.max(rb));
                self.parent[hi] = lo;
            }
        }
        self.root_cluster.clear();
        self.root_cluster.resize(nb, usize::MAX);
        self.of_part.clear();
        self.of_part.resize(nb, (0, 0));
        let mut nc = 0;
        for i in 0..nb {
            let r = Self::find(&mut self.parent, i);
            if self.root_cluster[r] == usize::MAX {
                self.root_cluster[r] = nc;
                nc += 1;
            }
            self.of_part[i].0 = self.root_cluster[r];
        }
        // Counting sorts by cluster: particles, points, nodes (each stays in increasing order).
        let of_part = &self.of_part;
        sort_by_cluster(
            &mut self.part_ptr,
            &mut self.parts,
            nc,
            (0..nb).map(|i| (of_part[i].0, i as u32)),
        );
        sort_by_cluster(
            &mut self.point_ptr,
            &mut self.points,
            nc,
            (0..col.owner.len()).map(|k| (of_part[col.owner[k]].0, k as u32)),
        );
        sort_by_cluster(
            &mut self.node_ptr,
            &mut self.nodes,
            nc,
            (0..col.nodes.len()).map(|l| (of_part[col.node_owner[l] as usize].0, l as u32)),
        );
        for c in 0..nc {
            for slot in self.part_ptr[c]..self.part_ptr[c + 1] {
                let i = self.parts[slot] as usize;
                self.of_part[i].1 = slot - self.part_ptr[c];
            }
        }
        self.node_slot.clear();
        self.node_slot.resize(col.nodes.len(), 0);
        for c in 0..nc {
            for (slot, &l) in self.nodes[self.node_ptr[c]..self.node_ptr[c + 1]]
                .iter()
                .enumerate()
            {
                self.node_slot[l as usize] = slot as u32;
            }
        }
    }
}

/// Groups of the DLM step's Q solves run in parallel, each on a workspace of its own
/// ([`QWork`]): enough for two threads to balance, few enough that the memory is that of a
/// few solves whatever the particle count.
const DLM_WORKSPACES: usize = 8;

/// What one multiplier solve gave: its iterations and relative residual, or why it failed.
type SolveResult = Option<Result<(usize, f64), DlmError>>;

/// The buffers of one CG solve with Q ([`QWork::solve`]).
#[derive(Default)]
struct QWork {
    rhs: Vec<f64>,
    cg: CgWorkspace,
    tmp: Vec<f64>,
}

/// `Q = B D B^T` on the points of one cluster (or all), one component, with the node scratch
/// of its product.
struct QOp<'a> {
    col: &'a Collocation,
    cl: &'a Clusters,
    on: On<'a>,
    tmp: &'a mut [f64],
}

/// The points a Q solve is on.
#[derive(Clone, Copy)]
enum On<'a> {
    /// Every point.
    All,
    /// The points of one cluster.
    Cluster(usize),
    /// The points of one particle alone (its block of Q, for [`cluster_cg`]'s preconditioner).
    Particle(&'a OneParticle),
    /// The points of the clusters that take Q^{-1} B u~ ([`RestPoints`]).
    Rest(&'a RestPoints),
}

/// The points of the clusters outside the saddle ones ([`cluster_minres`]), in cluster order,
/// and the local nodes they interpolate from, with each node's place in that list (read
/// only at those nodes).
#[derive(Default)]
struct RestPoints {
    points: Vec<u32>,
    nodes: Vec<u32>,
    slot: Vec<u32>,
}

/// The points of one particle (a range of the collocation: a particle's points are
/// consecutive) and the local nodes they interpolate from, with each node's place in that
/// list (`u32::MAX`: not one of them).
#[derive(Default)]
struct OneParticle {
    points: std::ops::Range<usize>,
    nodes: Vec<u32>,
    slot: Vec<u32>,
}

impl OneParticle {
    /// The points of `pi` (from `start`, the first point of each particle and one past the
    /// last) and their nodes; `slot` must hold `u32::MAX` for every local node on entry, as
    /// [`OneParticle::clear`] leaves it.
    fn set(&mut self, col: &Collocation, start: &[usize], pi: usize) {
        self.slot.resize(col.nodes.len(), u32::MAX);
        self.points = start[pi]..start[pi + 1];
        self.nodes.clear();
        for k in self.points.clone() {
            for j in col.ptr[k]..col.ptr[k + 1] {
                let l = col.cols[j] as usize;
                if self.slot[l] == u32::MAX {
                    self.slot[l] = self.nodes.len() as u32;
                    self.nodes.push(l as u32);
                }
            }
        }
    }

    fn clear(&mut self) {
        for &l in &self.nodes {
            self.slot[l as usize] = u32::MAX;
        }
        self.nodes.clear();
    }
}

impl LinOpMut for QOp<'_> {
    fn nrows(&self) -> usize {
        match self.on {
            On::Cluster(c) => self.cl.point_ptr[c + 1] - self.cl.point_ptr[c],
            On::All => self.col.x.len(),
            On::Particle(op) => op.points.len(),
            On::Rest(rest) => rest.points.len(),
        }
    }
    fn apply(&mut self, x: &[f64], y: &mut [f64]) {
        let (col, cl) = (self.col, self.cl);
        match self.on {
            On::Cluster(c) => Dlm::apply_q_on(
                col,
                cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]]
                    .iter()
                    .map(|&k| k as usize),
                |l| cl.node_slot[l] as usize,
                cl.nodes[cl.node_ptr[c]..cl.node_ptr[c + 1]]
                    .iter()
                    .map(|&l| l as usize),
                self.tmp,
                x,
                y,
            ),
            On::All => Dlm::apply_q_on(
                col,
                0..col.x.len(),
                |l| l,
                0..col.nodes.len(),
                self.tmp,
                x,
                y,
            ),
            On::Particle(op) => Dlm::apply_q_on(
                col,
                op.points.clone(),
                |l| op.slot[l] as usize,
                op.nodes.iter().map(|&l| l as usize),
                self.tmp,
                x,
                y,
            ),
            On::Rest(rest) => Dlm::apply_q_on(
                col,
                rest.points.iter().map(|&k| k as usize),
                |l| rest.slot[l] as usize,
                rest.nodes.iter().map(|&l| l as usize),
                self.tmp,
                x,
                y,
            ),
        }
    }
}

impl QWork {
    fn size(&mut self, np: usize, nl: usize) {
        self.rhs.resize(np, 0.0);
        self.cg.resize(np);
        self.tmp.resize(nl, 0.0);
    }

    /// `x = Q^{-1} rhs` on the points of cluster `c` (None: all) by CG from zero (x: zero when rhs is),
    /// unpreconditioned (Q's diagonal
    /// is nearly constant), the inner products in index order (the solves run side by side,
    /// one per thread), the recurrence's residual trusted; returns (iterations, relative
    /// residual). Every buffer is written before it is read, so the result does not depend on
    /// what the workspace held.
    fn solve(
        &mut self,
        col: &Collocation,
        cl: &Clusters,
        on: On,
        x: &mut [f64],
        p: &DlmParams,
    ) -> Result<(usize, f64), DlmError> {
        self.solve_with(col, cl, on, &mut Identity, x, p)
    }

    /// [`QWork::solve`] preconditioned by `m`.
    fn solve_with(
        &mut self,
        col: &Collocation,
        cl: &Clusters,
        on: On,
        m: &mut dyn Preconditioner,
        x: &mut [f64],
        p: &DlmParams,
    ) -> Result<(usize, f64), DlmError> {
        let QWork { rhs, cg: ws, tmp } = self;
        x.fill(0.0);
        // The residual of x = 0: no product with Q.
        ws.residual_mut().copy_from_slice(rhs);
        let params = CgParams {
            rtol: p.rtol,
            atol: 0.0,
            max_iter: p.max_iter,
            summation: Summation::InOrder,
            confirm: false,
        };
        let mut q = QOp { col, cl, on, tmp };
        match pcg_from(&mut q, m, rhs, x, &params, ws, true) {
            Ok(info) => Ok((info.iterations, info.residual)),
            Err(SolveError::NoConvergence {
                iterations,
                residual,
            }) => Err(DlmError::Multiplier {
                iterations,
                residual,
            }),
            Err(SolveError::Breakdown { iteration } | SolveError::NotFinite { iteration }) => {
                Err(DlmError::Multiplier {
                    iterations: iteration,
                    residual: f64::NAN,
                })
            }
        }
    }
}

/// Step (3) of the splitting: the rigid-body constraint by the distributed Lagrange
/// multiplier. Built once per mesh; `step` does not allocate after the first steps.
pub struct Dlm {
    node_data: NodeData,
    /// P2 nodes of the mesh.
    n2: usize,
    /// Smallest P2 node spacing (m).
    spacing: f64,
    col: Collocation,
    clusters: Clusters,
    // Workspaces of the Q solves (per cluster the 18 n columns of C, then the three of B u~),
    // which are independent of one another and run in parallel, DLM_WORKSPACES groups of
    // solves; and each solve's result.
    qwork: Vec<QWork>,
    qres: Vec<SolveResult>,
    node_tmp: Vec<f64>,
    /// Per cluster: Q^{-1} C (6n columns x 3 components x the cluster's points);
    /// `task_off[t]` is where solve t's result starts, and `task_of[t]` its (cluster, column).
    qc: Vec<f64>,
    task_off: Vec<usize>,
    task_of: Vec<(u32, u32)>,
    /// Q^{-1} B u~: 3 components x points.
    qb: Vec<f64>,
    /// The multiplier on one cluster's points (3 components x points).
    lambda: Vec<f64>,
    /// Clusters of more particles than this take the rigid-body system by CG
    /// ([`cluster_cg`]); smaller ones directly.
    direct_max: usize,
    /// Per cluster: whether MINRES on its saddle point gives its multiplier
    /// ([`cluster_minres`]).
    saddle: Vec<bool>,
    /// The points of the other clusters and their Q^{-1} B u~ (3 components).
    rest: RestPoints,
    qb_rest: Vec<f64>,
    /// One cluster's excess inertia per rigid-body unknown (mass or moment over dt), and the
    /// work of its CG.
    mass_dt: Vec<f64>,
    cluster_cg: ClusterCg,
    /// One cluster's 6n x 6n rigid-body system (row-major; factorised in place), its
    /// right-hand side (the solution on return) and `C^T` of one column of Q^{-1} C (6n).
    sys: Vec<f64>,
    sys_rhs: Vec<f64>,
    ct_out: Vec<f64>,
    /// The velocity at the collocation's nodes ([`Dlm::nodes`]), for [`Dlm::step_prepared`].
    u_nodes: [Vec<f64>; 3],
}

impl Dlm {
    /// The DLM of `mesh`, with no particles yet.
    pub fn new(mesh: &Mesh) -> Dlm {
        Self::with(
            mesh,
            NodeData::Whole {
                mass: lumped_mass(mesh),
                stamp: vec![0; mesh.n_p2()],
            },
        )
    }

    /// As [`Dlm::new`], holding nothing per mesh node: the lumped masses computed at the
    /// collocation's nodes ([`lumped_mass_at`], the same bits) and kept while they stay
    /// among them, the nodes indexed by a map. For a process that holds a part of a large
    /// mesh (an MPI rank): its memory grows with the particles' nodes (a map entry of 24 bytes
    /// each), not with the mesh; each new node costs its cells' tetrahedra.
    pub fn on_nodes(mesh: &Mesh) -> Dlm {
        Self::with(
            mesh,
            NodeData::Nodes {
                map: HashMap::default(),
                build: 0,
            },
        )
    }

    fn with(mesh: &Mesh, node_data: NodeData) -> Dlm {
        let spacing = (0..3)
            .map(|k| {
                (0..mesh.axes[k].cells())
                    .map(|i| mesh.axes[k].width(i))
                    .fold(f64::INFINITY, f64::min)
            })
            .fold(f64::INFINITY, f64::min)
            / 2.0;
        Dlm {
            node_data,
            n2: mesh.n_p2(),
            spacing,
            col: Collocation {
                owner: Vec::new(),
                x: Vec::new(),
                ptr: Vec::new(),
                cols: Vec::new(),
                w: Vec::new(),
                nodes: Vec::new(),
                m: Vec::new(),
                d: Vec::new(),
                node_owner: Vec::new(),
                links: Vec::new(),
            },
            clusters: Clusters::default(),
            qwork: Vec::new(),
            qres: Vec::new(),
            node_tmp: Vec::new(),
            qc: Vec::new(),
            task_off: Vec::new(),
            task_of: Vec::new(),
            qb: Vec::new(),
            lambda: Vec::new(),
            direct_max: DIRECT_CLUSTER_MAX,
            saddle: Vec::new(),
            rest: RestPoints::default(),
            qb_rest: Vec::new(),
            mass_dt: Vec::new(),
            cluster_cg: ClusterCg {
                pb: PointBlocks {
                    dense_max: DENSE_POINTS_MAX,
                    ..PointBlocks::default()
                },
                ..ClusterCg::default()
            },
            sys: Vec::new(),
            sys_rhs: Vec::new(),
            ct_out: Vec::new(),
            u_nodes: Default::default(),
        }
    }

    /// The P2 nodes the collocation points of the last [`Dlm::prepare`] interpolate from (each
    /// once): the only nodes [`Dlm::step_prepared`] reads and writes.
    pub fn nodes(&self) -> &[usize] {
        &self.col.nodes
    }

    /// Builds the collocation points of `bodies` where they are now (for [`Dlm::step_prepared`]
    /// and [`RigidOperator::rebuild`]).
    pub fn prepare(
        &mut self,
        mesh: &Mesh,
        bodies: &[RigidBody],
        p: &DlmParams,
    ) -> Result<(), DlmError> {
        let s = self.spacing;
        let col = &mut self.col;
        col.owner.clear();
        col.x.clear();
        col.ptr.clear();
        col.cols.clear();
        col.w.clear();
        col.nodes.clear();
        col.m.clear();
        col.d.clear();
        col.node_owner.clear();
        col.links.clear();
        col.ptr.push(0);
        let d2 = mesh.p2_dims();
        if let NodeData::Nodes { build, .. } = &mut self.node_data {
            *build += 1;
        }
        let local = |col: &mut Collocation, g: usize, pi: usize, nd: &mut NodeData| -> u32 {
            let (l, mass) = match nd {
                NodeData::Whole { mass, stamp } => {
                    if stamp[g] > 0 {
                        (stamp[g] - 1, None)
                    } else {
                        stamp[g] = col.nodes.len() as u32 + 1;
                        (stamp[g] - 1, Some(mass[g]))
                    }
                }
                NodeData::Nodes { map, build } => {
                    let e = map.entry(g).or_insert_with(|| Touched {
                        mass: lumped_mass_at(mesh, g),
                        build: 0,
                        index: 0,
                    });
                    if e.build == *build {
                        (e.index, None)
                    } else {
                        e.build = *build;
                        e.index = col.nodes.len() as u32;
                        (e.index, Some(e.mass))
                    }
                }
            };
            if let Some(m) = mass {
                col.nodes.push(g);
                col.m.push(m);
                col.d.push(p.dt / (p.rho_l * m));
                col.node_owner.push(pi as u32);
            }
            let first = col.node_owner[l as usize];
            if first != pi as u32 {
                col.links.push((first, pi as u32));
            }
            l
        };
        for (pi, b) in bodies.iter().enumerate() {
            let size = mesh.size();
            if (0..3).any(|k| !(b.center[k] >= 0.0 && b.center[k] <= size[k])) {
                return Err(DlmError::OutsideBox {
                    particle: pi,
                    center: b.center,
                });
            }
            // Interior nodes: scan the half-grid index box around the sphere.
            let inner = b.radius - 0.5 * s;
            let mut lo = [0usize; 3];
            let mut hi = [0usize; 3];
            for k in 0..3 {
                let ax = &mesh.axes[k];
                let n = 2 * ax.cells();
                lo[k] = (0..=n)
                    .find(|&q| ax.half(q) >= b.center[k] - inner)
                    .unwrap_or(n);
                hi[k] = (0..=n)
                    .rev()
                    .find(|&q| ax.half(q) <= b.center[k] + inner)
                    .unwrap_or(0);
            }
            debug_assert!(d2[0] > 0);
            if inner > 0.0 {
                for k2 in lo[2]..=hi[2] {
                    for k1 in lo[1]..=hi[1] {
                        for k0 in lo[0]..=hi[0] {
                            let g = mesh.p2_index([k0, k1, k2]);
                            let x = mesh.p2_point(g);
                            if norm(sub(x, b.center)) < inner {
                                let l = local(col, g, pi, &mut self.node_data);
                                col.owner.push(pi);
                                col.x.push(x);
                                col.cols.push(l);
                                col.w.push(1.0);
                                col.ptr.push(col.cols.len());
                            }
                        }
                    }
                }
            }
            // Surface points: rings of equal polar spacing, each with a multiple of four
            // points at half-offset azimuths, so that the set is symmetric under the three
            // mirror planes through the centre (like the mesh), and a mirror-symmetric
            // configuration stays exactly symmetric.
            let spacing = SURFACE_SPACING * s;
            let n_theta = ((std::f64::consts::PI * b.radius / spacing).round() as usize).max(2);
            for j in 0..n_theta {
                let theta = (j as f64 + 0.5) * std::f64::consts::PI / n_theta as f64;
                let ring = 2.0 * std::f64::consts::PI * b.radius * theta.sin();
                let n_phi = 4 * ((ring / spacing / 4.0).round() as usize).max(1);
                for k in 0..n_phi {
                    let phi = (k as f64 + 0.5) * 2.0 * std::f64::consts::PI / n_phi as f64;
                    let x = [
                        b.center[0] + b.radius * theta.sin() * phi.cos(),
                        b.center[1] + b.radius * theta.sin() * phi.sin(),
                        b.center[2] + b.radius * theta.cos(),
                    ];
                    let Some(loc) = mesh.locate(x) else {
                        continue; // a surface point outside the box (a particle touching a wall)
                    };
                    let nodes = mesh.tet_nodes(loc.cell, loc.tet);
                    let phi_v = p2_values(loc.bary);
                    col.owner.push(pi);
                    col.x.push(x);
                    for l in 0..10 {
                        if phi_v[l].abs() > 1e-14 {
                            let li = local(col, nodes[l], pi, &mut self.node_data);
                            col.cols.push(li);
                            col.w.push(phi_v[l]);
                        }
                    }
                    col.ptr.push(col.cols.len());
                }
            }
        }
        match &mut self.node_data {
            NodeData::Whole { stamp, .. } => col.nodes.iter().for_each(|&g| stamp[g] = 0),
            NodeData::Nodes { map, build } => map.retain(|_, e| e.build == *build),
        }
        self.clusters.build(&self.col, bodies.len());
        Ok(())
    }

    /// y = Q x = B D B^T x for one component on the points `points` (x, y over them in that
    /// order), `tmp` over the nodes they interpolate from: local node `l` at `tmp[slot(l)]`,
    /// `nodes` the local nodes in slot order. Every point, a cluster's or one particle's.
    fn apply_q_on(
        col: &Collocation,
        points: impl Iterator<Item = usize> + Clone,
        slot: impl Fn(usize) -> usize,
        nodes: impl Iterator<Item = usize>,
        tmp: &mut [f64],
        x: &[f64],
        y: &mut [f64],
    ) {
        tmp.iter_mut().for_each(|t| *t = 0.0);
        for (kk, k) in points.clone().enumerate() {
            for j in col.ptr[k]..col.ptr[k + 1] {
                tmp[slot(col.cols[j] as usize)] += col.w[j] * x[kk];
            }
        }
        for (t, l) in tmp.iter_mut().zip(nodes) {
            *t *= col.d[l];
        }
        for (kk, k) in points.enumerate() {
            let mut s = 0.0;
            for j in col.ptr[k]..col.ptr[k + 1] {
                s += col.w[j] * tmp[slot(col.cols[j] as usize)];
            }
            y[kk] = s;
        }
    }

    /// One DLM step. `u` (3 components on the P2 nodes) holds `u~` on entry and the
    /// constrained velocity on exit; `bodies[i].velocity/omega` hold `Y~` on entry and the new
    /// rigid motion on exit (positions are not moved here). `force[i]`, `torque[i]`: the
    /// non-hydrodynamic force and torque (N, N m), buoyancy-corrected weight included.
    pub fn step(
        &mut self,
        mesh: &Mesh,
        bodies: &mut [RigidBody],
        force: &[[f64; 3]],
        torque: &[[f64; 3]],
        u: &mut [Vec<f64>; 3],
        p: &DlmParams,
    ) -> Result<DlmInfo, DlmError> {
        let nb = bodies.len();
        if nb == 0 {
            return Ok(DlmInfo::default());
        }
        assert_eq!(force.len(), nb);
        assert_eq!(torque.len(), nb);
        if force.iter().chain(torque).flatten().any(|v| !v.is_finite()) {
            return Err(DlmError::NotFinite("the force or torque on a particle"));
        }
        self.prepare(mesh, bodies, p)?;
        self.step_prepared(bodies, force, torque, u, p)
    }

    /// [`Dlm::step`] on the collocation of the last [`Dlm::prepare`] (same bodies).
    ///
    /// Cluster by cluster (particles whose points share nodes, [`Clusters`]): the multiplier
    /// solves of the 18 columns of C per particle on its cluster's points, then the 6 n x 6 n
    /// rigid-body system of the cluster's n particles. A column vanishes on every other
    /// cluster's points, and so do the off-cluster blocks of the system, so this is the
    /// whole-system step restricted to each block: the same operations on the same numbers,
    /// in the same order, without the zeros. The three solves of `B u~`, which spans every
    /// cluster, run over all points.
    pub fn step_prepared(
        &mut self,
        bodies: &mut [RigidBody],
        force: &[[f64; 3]],
        torque: &[[f64; 3]],
        u: &mut [Vec<f64>; 3],
        p: &DlmParams,
    ) -> Result<DlmInfo, DlmError> {
        if bodies.is_empty() {
            return Ok(DlmInfo::default());
        }
        let mut un = std::mem::take(&mut self.u_nodes);
        for (c, uc) in un.iter_mut().enumerate() {
            uc.clear();
            uc.extend(self.col.nodes.iter().map(|&g| u[c][g]));
        }
        let info = self.step_on_nodes(bodies, force, torque, &mut un, p);
        if info.is_ok() {
            for (c, uc) in un.iter().enumerate() {
                for (&g, &v) in self.col.nodes.iter().zip(uc) {
                    u[c][g] = v;
                }
            }
        }
        self.u_nodes = un;
        info
    }

    /// [`Dlm::step_prepared`] on the velocity at the collocation's nodes alone: `u[c][l]` is
    /// component c at node [`Dlm::nodes`]`()[l]` (a run on MPI ranks gathers just these). The
    /// same arithmetic on the same numbers.
    pub fn step_on_nodes(
        &mut self,
        bodies: &mut [RigidBody],
        force: &[[f64; 3]],
        torque: &[[f64; 3]],
        u: &mut [Vec<f64>; 3],
        p: &DlmParams,
    ) -> Result<DlmInfo, DlmError> {
        let nb = bodies.len();
        if nb == 0 {
            return Ok(DlmInfo::default());
        }
        let np = self.col.x.len();
        let col = &self.col;
        let cl = &self.clusters;
        assert!(
            u.iter().all(|uc| uc.len() == col.nodes.len()),
            "step_on_nodes: one value a collocation node"
        );
        if u.iter().flatten().any(|v| !v.is_finite()) {
            return Err(DlmError::NotFinite("the velocity inside a particle"));
        }
        let mut info = DlmInfo {
            points: np,
            ..DlmInfo::default()
        };
        // The solves of the columns of C as tasks: per cluster its 18 n columns (unit U_c and
        // w_c of each particle as fields on the cluster's points); each task's result is the
        // next block of `qc`, as long as its cluster has points.
        let nc = cl.len();
        self.task_off.clear();
        self.task_off.push(0);
        self.task_of.clear();
        for c in 0..nc {
            let npc = cl.point_ptr[c + 1] - cl.point_ptr[c];
            let n = cl.part_ptr[c + 1] - cl.part_ptr[c];
            if n > self.direct_max {
                continue;
            }
            for jl in 0..18 * n {
                let last = *self.task_off.last().expect("starts with 0");
                self.task_off.push(last + npc);
                self.task_of.push((c as u32, jl as u32));
            }
        }
        let ntask = self.task_of.len();
        let total = self.task_off[ntask];
        self.qc.resize(total, 0.0);
        self.qres.clear();
        self.qres.resize_with(ntask, || None);
        // DLM_WORKSPACES groups of consecutive tasks of about equal length (each group one
        // after the other on its own workspace, the groups in parallel): the memory stays
        // that of a few solves, and every solve is the same whatever the threads.
        let groups = DLM_WORKSPACES.min(ntask);
        let mut bounds = [0usize; DLM_WORKSPACES + 1];
        for g in 1..groups {
            let target = total * g / groups;
            let t = self.task_off[..ntask].partition_point(|&o| o < target);
            bounds[g] = t.max(bounds[g - 1]);
        }
        bounds[groups] = ntask;
        // At least six: cluster_cg solves a particle's six rigid motions side by side.
        if self.qwork.len() < groups.max(6) {
            self.qwork.resize_with(groups.max(6), QWork::default);
        }
        let mut outs: [&mut [f64]; DLM_WORKSPACES] = Default::default();
        let mut results: [&mut [SolveResult]; DLM_WORKSPACES] = Default::default();
        {
            let mut rest_out = &mut self.qc[..];
            let mut rest_res = &mut self.qres[..];
            for g in 0..groups {
                let len = self.task_off[bounds[g + 1]] - self.task_off[bounds[g]];
                let (a, b) = std::mem::take(&mut rest_out).split_at_mut(len);
                outs[g] = a;
                rest_out = b;
                let (a, b) = std::mem::take(&mut rest_res).split_at_mut(bounds[g + 1] - bounds[g]);
                results[g] = a;
                rest_res = b;
            }
        }
        let (task_off, task_of) = (&self.task_off, &self.task_of);
        let centres: &[RigidBody] = bodies;
        let uu: &[Vec<f64>; 3] = u;
        outs[..groups]
            .par_iter_mut()
            .zip(results[..groups].par_iter_mut())
            .zip(self.qwork[..groups].par_iter_mut())
            .enumerate()
            .for_each(|(g, ((outs, results), w))| {
                let base = task_off[bounds[g]];
                for (i, t) in (bounds[g]..bounds[g + 1]).enumerate() {
                    let (c, jl) = (task_of[t].0 as usize, task_of[t].1 as usize);
                    let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
                    w.size(points.len(), cl.node_ptr[c + 1] - cl.node_ptr[c]);
                    let out = &mut outs[task_off[t] - base..task_off[t + 1] - base];
                    {
                        let (j, comp) = (jl / 3, jl % 3);
                        let (lp, kind) = (j / 6, j % 6);
                        let pi = cl.parts[cl.part_ptr[c] + lp] as usize;
                        let mut any = false;
                        for (kk, &k) in points.iter().enumerate() {
                            let k = k as usize;
                            let v = if col.owner[k] != pi {
                                0.0
                            } else {
                                rigid_column(kind, comp, sub(col.x[k], centres[pi].center))
                            };
                            w.rhs[kk] = v;
                            any |= v != 0.0;
                        }
                        if any {
                            results[i] = Some(w.solve(col, cl, On::Cluster(c), out, p));
                        } else {
                            out.fill(0.0);
                        }
                    }
                }
            });
        // The large clusters whose every particle gets a factor of its block of Q take their
        // multiplier whole from MINRES on the saddle point (B u~ in its right-hand side), the
        // others from Q^{-1} B u~ here.
        self.saddle.clear();
        self.saddle.extend((0..nc).map(|c| {
            let parts = &cl.parts[cl.part_ptr[c]..cl.part_ptr[c + 1]];
            parts.len() > self.direct_max
                && parts.iter().all(|&pi| {
                    let pi = pi as usize;
                    cl.start[pi + 1] - cl.start[pi] <= self.cluster_cg.pb.dense_max
                })
        }));
        // Q^{-1} B u~ on the points of the other clusters, zero on the saddle clusters' (one
        // solve per component, in parallel over all of those clusters: on every point where
        // no cluster is a saddle one).
        self.qb.resize(3 * np, 0.0);
        let mut bres: [Option<Result<(usize, f64), DlmError>>; 3] = [None, None, None];
        if self.saddle.iter().any(|&s| s) {
            let rest = &mut self.rest;
            rest.points.clear();
            rest.nodes.clear();
            for c in (0..nc).filter(|&c| !self.saddle[c]) {
                rest.points
                    .extend_from_slice(&cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]]);
                rest.nodes
                    .extend_from_slice(&cl.nodes[cl.node_ptr[c]..cl.node_ptr[c + 1]]);
            }
            rest.slot.resize(col.nodes.len(), u32::MAX);
            for (i, &l) in rest.nodes.iter().enumerate() {
                rest.slot[l as usize] = i as u32;
            }
            let (nr, rest) = (rest.points.len(), &self.rest);
            self.qb_rest.resize(3 * nr, 0.0);
            if nr > 0 {
                for w in &mut self.qwork[..3] {
                    w.size(nr, rest.nodes.len());
                }
                self.qb_rest
                    .par_chunks_mut(nr)
                    .zip(self.qwork[..3].par_iter_mut())
                    .zip(bres.par_iter_mut())
                    .enumerate()
                    .for_each(|(c, ((out, w), res))| {
                        for (kk, &k) in rest.points.iter().enumerate() {
                            w.rhs[kk] = interpolate(col, &uu[c], k as usize);
                        }
                        *res = Some(w.solve(col, cl, On::Rest(rest), out, p));
                    });
            }
            self.qb.fill(0.0);
            for c in 0..3 {
                for (kk, &k) in rest.points.iter().enumerate() {
                    self.qb[c * np + k as usize] = self.qb_rest[c * nr + kk];
                }
            }
        } else {
            for w in &mut self.qwork[..3] {
                w.size(np, col.nodes.len());
            }
            self.qb
                .par_chunks_mut(np.max(1))
                .zip(self.qwork[..3].par_iter_mut())
                .zip(bres.par_iter_mut())
                .enumerate()
                .for_each(|(c, ((out, w), res))| {
                    for k in 0..np {
                        w.rhs[k] = interpolate(col, &uu[c], k);
                    }
                    *res = Some(w.solve(col, cl, On::All, out, p));
                });
        }
        // The results in order, the columns' first (the first failure is the one reported).
        for r in self.qres.iter_mut().chain(bres.iter_mut()) {
            if let Some(r) = r.take() {
                let (it, res) = r?;
                info.iterations += it;
                info.residual = info.residual.max(res);
            }
        }
        // Per cluster: the rigid-body system, the motion, the multiplier, the velocity.
        let mut task0 = 0;
        for c in 0..nc {
            let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
            let nodes = &cl.nodes[cl.node_ptr[c]..cl.node_ptr[c + 1]];
            let parts = &cl.parts[cl.part_ptr[c]..cl.part_ptr[c + 1]];
            let npc = points.len();
            let ny = 6 * parts.len();
            let direct = parts.len() <= self.direct_max;
            let qb = &self.qb;
            // The right-hand side and the excess inertia of each particle's motion.
            let rhs = &mut self.sys_rhs;
            rhs.resize(ny, 0.0);
            ct_cluster(col, cl, c, bodies, qb, true, rhs);
            let md = &mut self.mass_dt;
            md.resize(ny, 0.0);
            for (lp, &pi) in parts.iter().enumerate() {
                let b = &bodies[pi as usize];
                let pi = pi as usize;
                let excess = 1.0 - p.rho_l / b.density;
                let m = excess * b.mass() / p.dt;
                let ii = excess * b.inertia() / p.dt;
                for c in 0..3 {
                    md[6 * lp + c] = m;
                    md[6 * lp + 3 + c] = ii;
                    rhs[6 * lp + c] += force[pi][c] + m * b.velocity[c];
                    rhs[6 * lp + 3 + c] += torque[pi][c] + ii * b.omega[c];
                }
            }
            let lambda = &mut self.lambda;
            lambda.resize(3 * npc, 0.0);
            if direct {
                let qc = &self.qc[self.task_off[task0]..self.task_off[task0 + ny * 3]];
                task0 += ny * 3;
                // The 6n x 6n system (every entry is written below).
                let a = &mut self.sys;
                a.resize(ny * ny, 0.0);
                let out = &mut self.ct_out;
                out.resize(ny, 0.0);
                for j in 0..ny {
                    ct_cluster(
                        col,
                        cl,
                        c,
                        bodies,
                        &qc[j * 3 * npc..(j + 1) * 3 * npc],
                        false,
                        out,
                    );
                    for i in 0..ny {
                        a[i * ny + j] = out[i];
                    }
                }
                for i in 0..ny {
                    a[i * ny + i] += md[i];
                }
                // Symmetrise (C^T Q^{-1} C is symmetric up to the CG tolerance) and factorise.
                for i in 0..ny {
                    for j in 0..i {
                        let s = 0.5 * (a[i * ny + j] + a[j * ny + i]);
                        a[i * ny + j] = s;
                        a[j * ny + i] = s;
                    }
                }
                cholesky_solve(a, rhs, ny).map_err(|e| match e {
                    DlmError::RigidSystem { pivot, value } => DlmError::RigidSystem {
                        pivot: 6 * parts[pivot / 6] as usize + pivot % 6,
                        value,
                    },
                    e => e,
                })?;
                // lambda = Q^{-1}(C Y - B u~) = sum_j Y_j (Q^{-1}C)_j - Q^{-1} B u~.
                for comp in 0..3 {
                    for (kk, &k) in points.iter().enumerate() {
                        lambda[comp * npc + kk] = -qb[comp * np + k as usize];
                    }
                }
                let y = &*rhs;
                for j in 0..ny {
                    if y[j] == 0.0 {
                        continue;
                    }
                    let qj = &qc[j * 3 * npc..(j + 1) * 3 * npc];
                    for (l, q) in lambda.iter_mut().zip(qj) {
                        *l += y[j] * q;
                    }
                }
            } else {
                let cg = &mut self.cluster_cg;
                let (it, z_done) = cluster_cg(
                    col,
                    cl,
                    c,
                    bodies,
                    md,
                    rhs,
                    u,
                    self.saddle[c],
                    &mut self.qwork,
                    cg,
                    p,
                )?;
                info.iterations += it;
                // lambda = Q^{-1} C Y - Q^{-1} B u~ (MINRES has Q^{-1} C Y already).
                let (w, z, pb) = (&mut cg.w, &mut cg.z3, &cg.pb);
                let inner = DlmParams {
                    rtol: 0.01 * p.rtol,
                    ..*p
                };
                if !z_done {
                    info.iterations +=
                        q_inv_c(col, cl, c, bodies, &cg.x, pb, w, z, &mut self.qwork, &inner)?;
                }
                for comp in 0..3 {
                    for (kk, &k) in points.iter().enumerate() {
                        lambda[comp * npc + kk] = z[comp * npc + kk] - qb[comp * np + k as usize];
                    }
                }
                rhs.copy_from_slice(&cg.x);
            }
            let y = &*rhs;
            for (lp, &pi) in parts.iter().enumerate() {
                let b = &mut bodies[pi as usize];
                b.velocity = [y[6 * lp], y[6 * lp + 1], y[6 * lp + 2]];
                b.omega = [y[6 * lp + 3], y[6 * lp + 4], y[6 * lp + 5]];
            }
            // u = u~ + D B^T lambda.
            let node_tmp = &mut self.node_tmp;
            node_tmp.resize(nodes.len(), 0.0);
            for comp in 0..3 {
                node_tmp.iter_mut().for_each(|t| *t = 0.0);
                for (kk, &k) in points.iter().enumerate() {
                    let k = k as usize;
                    for j in col.ptr[k]..col.ptr[k + 1] {
                        node_tmp[cl.node_slot[col.cols[j] as usize] as usize] +=
                            col.w[j] * lambda[comp * npc + kk];
                    }
                }
                for (ls, &l) in nodes.iter().enumerate() {
                    let l = l as usize;
                    u[comp][l] += col.d[l] * node_tmp[ls];
                }
            }
        }
        // Constraint check.
        for k in 0..np {
            let rv = bodies[col.owner[k]].rigid_velocity(col.x[k]);
            let mut e2 = 0.0;
            for c in 0..3 {
                let mut s = 0.0;
                for j in col.ptr[k]..col.ptr[k + 1] {
                    s += col.w[j] * u[c][col.cols[j] as usize];
                }
                e2 += (s - rv[c]).powi(2);
            }
            info.constraint = info.constraint.max(e2.sqrt());
        }
        Ok(info)
    }
}

/// The largest cluster whose rigid-body system is formed and factorised: its 18 n columns of
/// `Q^{-1} C` cost n times a cluster's solve, n^2 in all, against a few tens of solves for
/// CG on the system ([`cluster_cg`]) whatever n. Pairs and triplets in contact, the common
/// case, stay direct.
const DIRECT_CLUSTER_MAX: usize = 4;

/// Work of [`cluster_cg`]: the CG vectors on the 6 n unknowns, the particles' 6 x 6
/// preconditioner factors, the factors of each particle's block of Q, and two point fields of
/// the cluster (3 components each).
#[derive(Default)]
struct ClusterCg {
    x: Vec<f64>,
    r: Vec<f64>,
    z: Vec<f64>,
    d: Vec<f64>,
    q: Vec<f64>,
    blocks: Vec<[f64; 36]>,
    w: Vec<f64>,
    z3: Vec<f64>,
    /// One particle's points and nodes, its 6 rigid motions' `Q_pp^{-1} C_p` (3 x its points
    /// each) and their right-hand side.
    one: OneParticle,
    cols: Vec<f64>,
    pb: PointBlocks,
    /// MINRES on the saddle point ([`ClusterSaddle`]): unknowns, right-hand side, work, and
    /// the operator's node scratch.
    mx: Vec<f64>,
    mb: Vec<f64>,
    mws: MinresWorkspace,
    node_tmp: Vec<f64>,
}

/// The Cholesky factor of each particle's own block of Q in a large cluster, `Q_pp = B_p D
/// B_p^T` on its points (dense, the packed lower triangle: a particle has of the order of a
/// hundred points), for two preconditioners: block Jacobi for the Q solves on the whole
/// cluster ([`BlockJacobi`]) and each particle's 6 x 6 system `C_p^T Q_pp^{-1} C_p + M_p/dt`
/// of [`cluster_cg`]. Q's ill-conditioning sits inside a particle (its points are denser than
/// the nodes they interpolate from); between particles it couples only through the nodes
/// they share, so block Jacobi takes a number of iterations that does not grow with the
/// cluster, where plain CG on a cluster took about 190 at 1e-12.
#[derive(Default)]
struct PointBlocks {
    /// Per particle of the cluster (in its order): its first point in the cluster's point
    /// list, and one past the last.
    seg: Vec<usize>,
    /// Where each particle's factor starts in `l`, and one past the last.
    off: Vec<usize>,
    l: Vec<f64>,
    /// Per node of one particle: the (point, weight) pairs that interpolate from it (CSR).
    node_ptr: Vec<usize>,
    node_pts: Vec<(u32, f64)>,
    /// The most points of a particle that gets a factor ([`DENSE_POINTS_MAX`]).
    dense_max: usize,
    /// Each factorised particle's `Q_pp^{-1}` (packed lower triangle, at its factor's offsets)
    /// for [`SaddleBlocks`] ([`PointBlocks::invert`]).
    inv: Vec<f64>,
}

impl PointBlocks {
    /// Factor particle `one`'s block of Q into the next `n (n + 1) / 2` values of `l`
    /// (`n` its points) and record its segment. A pivot below `1e-12` of its diagonal entry is
    /// raised to that: the factor serves only as a preconditioner, which may be any SPD
    /// approximation, and `Q_pp` is semidefinite where points outnumber their nodes.
    /// Returns whether it did: a particle of more than `dense_max` points gets no factor (an
    /// empty one: the identity on its segment).
    fn push(&mut self, col: &Collocation, one: &OneParticle) -> bool {
        let n = one.points.len();
        let s0 = *self.seg.last().unwrap_or(&0);
        if self.seg.is_empty() {
            self.seg.push(0);
            self.off.push(0);
        }
        self.seg.push(s0 + n);
        let o = *self.off.last().expect("starts with 0");
        if n > self.dense_max {
            self.off.push(o);
            return false;
        }
        self.off.push(o + n * (n + 1) / 2);
        self.l.resize(o + n * (n + 1) / 2, 0.0);
        // The points of each node (counting sort by the node's slot in the particle).
        let nn = one.nodes.len();
        self.node_ptr.clear();
        self.node_ptr.resize(nn + 1, 0);
        for k in one.points.clone() {
            for j in col.ptr[k]..col.ptr[k + 1] {
                self.node_ptr[one.slot[col.cols[j] as usize] as usize + 1] += 1;
            }
        }
        for i in 0..nn {
            self.node_ptr[i + 1] += self.node_ptr[i];
        }
        self.node_pts.clear();
        self.node_pts.resize(self.node_ptr[nn], (0, 0.0));
        for (kk, k) in one.points.clone().enumerate() {
            for j in col.ptr[k]..col.ptr[k + 1] {
                let sl = one.slot[col.cols[j] as usize] as usize;
                self.node_pts[self.node_ptr[sl]] = (kk as u32, col.w[j]);
                self.node_ptr[sl] += 1;
            }
        }
        for i in (1..=nn).rev() {
            self.node_ptr[i] = self.node_ptr[i - 1];
        }
        self.node_ptr[0] = 0;
        // Q_pp = sum over nodes of d_l w_il w_jl, lower triangle, then factorised in place.
        let a = &mut self.l[o..];
        a.fill(0.0);
        for (sl, &l) in one.nodes.iter().enumerate() {
            let d = col.d[l as usize];
            let pts = &self.node_pts[self.node_ptr[sl]..self.node_ptr[sl + 1]];
            for &(i, wi) in pts {
                for &(j, wj) in pts {
                    if j <= i {
                        let (i, j) = (i as usize, j as usize);
                        a[i * (i + 1) / 2 + j] += d * wi * wj;
                    }
                }
            }
        }
        cholesky_packed(a, n);
        true
    }

    fn clear(&mut self) {
        self.seg.clear();
        self.off.clear();
        self.l.clear();
    }

    /// Every factorised particle's `Q_pp^{-1}` into `inv` from its factor, the particles in
    /// parallel. Why the explicit inverse: MINRES applies it to three components at once,
    /// reading it once as a symmetric product with independent sums, where three pairs of
    /// triangular solves read the factor six times along a chain of dependent updates;
    /// computing it costs n^3 / 3 a particle, about three iterations' worth.
    fn invert(&mut self) {
        self.inv.resize(self.l.len(), 0.0);
        let n = self.seg.len().saturating_sub(1);
        invert_range(&self.off, &self.seg, &self.l, 0, n, &mut self.inv);
    }

    /// `z_c = Q_pp^{-1} r_c` for the three components `c` on the points of particles
    /// `lo..hi` (the slices start at particle `lo`'s first point), from `inv`; the two halves
    /// of the range in parallel down to [`SEGMENTS_SEQUENTIAL`] particles.
    fn apply_inverse(&self, lo: usize, hi: usize, r: [&[f64]; 3], z: [&mut [f64]; 3]) {
        if hi - lo <= SEGMENTS_SEQUENTIAL {
            let [z0, z1, z2] = z;
            for lp in lo..hi {
                let pts = self.seg[lp] - self.seg[lo]..self.seg[lp + 1] - self.seg[lo];
                sym_packed_apply3(
                    &self.inv[self.off[lp]..self.off[lp + 1]],
                    [&r[0][pts.clone()], &r[1][pts.clone()], &r[2][pts.clone()]],
                    [
                        &mut z0[pts.clone()],
                        &mut z1[pts.clone()],
                        &mut z2[pts.clone()],
                    ],
                );
            }
            return;
        }
        let mid = (lo + hi) / 2;
        let at = self.seg[mid] - self.seg[lo];
        let [z0, z1, z2] = z;
        let ((z0a, z0b), (z1a, z1b), (z2a, z2b)) = (
            z0.split_at_mut(at),
            z1.split_at_mut(at),
            z2.split_at_mut(at),
        );
        let (ra, rb) = (
            [&r[0][..at], &r[1][..at], &r[2][..at]],
            [&r[0][at..], &r[1][at..], &r[2][at..]],
        );
        rayon::join(
            || self.apply_inverse(lo, mid, ra, [z0a, z1a, z2a]),
            || self.apply_inverse(mid, hi, rb, [z0b, z1b, z2b]),
        );
    }

    /// `z = Q_pp^{-1} z` for particle `lp` on its points alone (unchanged where it has no
    /// factor).
    fn solve(&self, lp: usize, z: &mut [f64]) {
        if self.off[lp + 1] > self.off[lp] {
            solve_packed(&self.l[self.off[lp]..self.off[lp + 1]], z);
        }
    }
}

/// The most points of a particle whose block of Q [`PointBlocks`] factorises densely. A Q
/// product costs about 40 n flops on a particle's n points, the factor's solve n^2: plain CG
/// took about 190 iterations to the inner 1e-12, block Jacobi 27, so the factor pays while
/// 27 (40 n + n^2) < 190 (40 n), n below about 240. Measured (`depsim run`, 5 steps,
/// alternated with the binary without factors): 2-2.7 times faster DLM for 100 particles of
/// 1.6 cells radius, 2-2.8 times slower for 30 of 2.4 cells (about 500 points).
const DENSE_POINTS_MAX: usize = 256;

/// Particle ranges of up to this many are inverted or applied by one thread
/// ([`PointBlocks::invert`], [`PointBlocks::apply_inverse`]): a few hundred microseconds of
/// work, against the microseconds a parallel split costs.
const SEGMENTS_SEQUENTIAL: usize = 16;

/// The inverses of the factors `off[lo]..off[hi]` of `l` (particle `lp` of `seg[lp + 1] -
/// seg[lp]` points) into `inv` (the slice from `off[lo]`), the two halves of the range in
/// parallel.
fn invert_range(off: &[usize], seg: &[usize], l: &[f64], lo: usize, hi: usize, inv: &mut [f64]) {
    if hi - lo <= SEGMENTS_SEQUENTIAL {
        for lp in lo..hi {
            let (a, b) = (off[lp] - off[lo], off[lp + 1] - off[lo]);
            if b > a {
                inverse_packed(
                    &l[off[lp]..off[lp + 1]],
                    &mut inv[a..b],
                    seg[lp + 1] - seg[lp],
                );
            }
        }
        return;
    }
    let mid = (lo + hi) / 2;
    let (a, b) = inv.split_at_mut(off[mid] - off[lo]);
    rayon::join(
        || invert_range(off, seg, l, lo, mid, a),
        || invert_range(off, seg, l, mid, hi, b),
    );
}

/// `out` = (L L^T)^{-1}, packed lower triangle, for the packed factor `l` of
/// [`cholesky_packed`] of an n x n matrix: W = L^{-1} row by row in place, then W^T W row by
/// row (row i needs the rows of W from i on, which are still W), each row through a stack
/// buffer (n <= [`DENSE_POINTS_MAX`]).
fn inverse_packed(l: &[f64], out: &mut [f64], n: usize) {
    assert!(
        n <= DENSE_POINTS_MAX,
        "inverse_packed: {n} > {DENSE_POINTS_MAX} points"
    );
    out.copy_from_slice(l);
    let at = |i: usize, j: usize| i * (i + 1) / 2 + j;
    for i in 0..n {
        let d = 1.0 / out[at(i, i)];
        for j in 0..i {
            let mut s = 0.0;
            for k in j..i {
                s += out[at(i, k)] * out[at(k, j)];
            }
            out[at(i, j)] = -s * d;
        }
        out[at(i, i)] = d;
    }
    let mut row = [0.0; DENSE_POINTS_MAX];
    for i in 0..n {
        for j in 0..=i {
            let mut s = 0.0;
            for k in i..n {
                s += out[at(k, i)] * out[at(k, j)];
            }
            row[j] = s;
        }
        out[at(i, 0)..=at(i, i)].copy_from_slice(&row[..=i]);
    }
}

/// `z_c = A r_c` for three vectors at once, `A` symmetric as its packed lower triangle `a`.
fn sym_packed_apply3(a: &[f64], r: [&[f64]; 3], z: [&mut [f64]; 3]) {
    let [z0, z1, z2] = z;
    let n = z0.len();
    z0.fill(0.0);
    z1.fill(0.0);
    z2.fill(0.0);
    for i in 0..n {
        let row = &a[i * (i + 1) / 2..i * (i + 1) / 2 + i + 1];
        let (ri0, ri1, ri2) = (r[0][i], r[1][i], r[2][i]);
        let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
        for j in 0..i {
            let aij = row[j];
            s0 += aij * r[0][j];
            s1 += aij * r[1][j];
            s2 += aij * r[2][j];
            z0[j] += aij * ri0;
            z1[j] += aij * ri1;
            z2[j] += aij * ri2;
        }
        z0[i] += s0 + row[i] * ri0;
        z1[i] += s1 + row[i] * ri1;
        z2[i] += s2 + row[i] * ri2;
    }
}

/// In-place Cholesky of the packed lower triangle `a` (row i at `i (i + 1) / 2`) of an n x n
/// SPD matrix, pivots below 1e-12 of their diagonal entry raised to that (see
/// [`PointBlocks::push`]).
fn cholesky_packed(a: &mut [f64], n: usize) {
    for i in 0..n {
        let ri = i * (i + 1) / 2;
        for j in 0..=i {
            let rj = j * (j + 1) / 2;
            let mut s = a[ri + j];
            for k in 0..j {
                s -= a[ri + k] * a[rj + k];
            }
            if j == i {
                let floor = 1e-12 * a[ri + i].abs().max(f64::MIN_POSITIVE);
                a[ri + i] = s.max(floor).sqrt();
            } else {
                a[ri + j] = s / a[rj + j];
            }
        }
    }
}

/// `z = (L L^T)^{-1} z` for the packed factor `l` of [`cholesky_packed`].
fn solve_packed(l: &[f64], z: &mut [f64]) {
    let n = z.len();
    for i in 0..n {
        let ri = i * (i + 1) / 2;
        let mut s = z[i];
        for k in 0..i {
            s -= l[ri + k] * z[k];
        }
        z[i] = s / l[ri + i];
    }
    for i in (0..n).rev() {
        let ri = i * (i + 1) / 2;
        z[i] /= l[ri + i];
        let zi = z[i];
        for k in 0..i {
            z[k] -= l[ri + k] * zi;
        }
    }
}

/// Block Jacobi for the Q solves on a large cluster's points: each particle's factor of
/// [`PointBlocks`] on its segment.
struct BlockJacobi<'a>(&'a PointBlocks);

impl Preconditioner for BlockJacobi<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
        let pb = self.0;
        for lp in 0..pb.seg.len().saturating_sub(1) {
            pb.solve(lp, &mut z[pb.seg[lp]..pb.seg[lp + 1]]);
        }
    }
}

/// `z = Q^{-1} C v` on the points of cluster `c` (`w` = C v on the way; both 3 x points):
/// the rigid motions `v` (6 per particle of the cluster) as velocities at the points, then
/// the three components' solves, block-Jacobi preconditioned by `pb`, side by side on
/// `qwork[..3]`. Returns the iterations.
#[allow(clippy::too_many_arguments)]
fn q_inv_c(
    col: &Collocation,
    cl: &Clusters,
    c: usize,
    bodies: &[RigidBody],
    v: &[f64],
    pb: &PointBlocks,
    w: &mut Vec<f64>,
    z: &mut Vec<f64>,
    qwork: &mut [QWork],
    p: &DlmParams,
) -> Result<usize, DlmError> {
    let npc = cl.point_ptr[c + 1] - cl.point_ptr[c];
    let nn = cl.node_ptr[c + 1] - cl.node_ptr[c];
    w.resize(3 * npc, 0.0);
    z.resize(3 * npc, 0.0);
    c_cluster(col, cl, c, bodies, v, w);
    let mut res: [SolveResult; 3] = [None, None, None];
    z.par_chunks_mut(npc.max(1))
        .zip(w.par_chunks(npc.max(1)))
        .zip(qwork[..3].par_iter_mut())
        .zip(res.par_iter_mut())
        .for_each(|(((out, rhs), q), r)| {
            q.size(npc, nn);
            q.rhs.copy_from_slice(rhs);
            let mut m = BlockJacobi(pb);
            *r = Some(q.solve_with(col, cl, On::Cluster(c), &mut m, out, p));
        });
    let mut it = 0;
    for r in res.into_iter().flatten() {
        let r = r?;
        it += r.0;
    }
    Ok(it)
}

/// The value at collocation point `k` of the field `v` on the collocation's nodes (a row of
/// B; `v[l]` at node `col.nodes[l]`).
fn interpolate(col: &Collocation, v: &[f64], k: usize) -> f64 {
    let mut s = 0.0;
    for j in col.ptr[k]..col.ptr[k + 1] {
        s += col.w[j] * v[col.cols[j] as usize];
    }
    s
}

/// `w = C v` on the points of cluster `c` (3 x its points): the rigid motions `v` (6 per
/// particle of the cluster) as velocities at the points.
fn c_cluster(
    col: &Collocation,
    cl: &Clusters,
    c: usize,
    bodies: &[RigidBody],
    v: &[f64],
    w: &mut [f64],
) {
    let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
    let npc = points.len();
    for (kk, &k) in points.iter().enumerate() {
        let k = k as usize;
        let (pi, lp) = (col.owner[k], cl.of_part[col.owner[k]].1);
        let vk = add(
            [v[6 * lp], v[6 * lp + 1], v[6 * lp + 2]],
            cross(
                [v[6 * lp + 3], v[6 * lp + 4], v[6 * lp + 5]],
                sub(col.x[k], bodies[pi].center),
            ),
        );
        for comp in 0..3 {
            w[comp * npc + kk] = vk[comp];
        }
    }
}

/// The DLM system of a large cluster `c` as one symmetric saddle point, for MINRES:
///
/// ```text
///   [ Q    -C  ] [z]   [  0  ]
///   [ -C^T -M_d] [Y] = [-rhs ]
/// ```
///
/// (Q on each of the three components of the points, M_d the particles' diagonal M/dt),
/// whose second row is the rigid-body system `(C^T Q^{-1} C + M_d) Y = rhs` once the first
/// gives `z = Q^{-1} C Y`. Solving both at once costs one Q product an iteration where the
/// nested CG ([`cluster_cg`]) takes three Q solves of 30-40 iterations each per outer one.
struct ClusterSaddle<'a> {
    col: &'a Collocation,
    cl: &'a Clusters,
    c: usize,
    bodies: &'a [RigidBody],
    md: &'a [f64],
    /// The node scratch of the Q product and C Y at the points.
    scratch: std::sync::Mutex<(Vec<f64>, Vec<f64>)>,
}

impl LinOp for ClusterSaddle<'_> {
    fn nrows(&self) -> usize {
        3 * (self.cl.point_ptr[self.c + 1] - self.cl.point_ptr[self.c]) + self.md.len()
    }

    fn apply(&self, x: &[f64], y: &mut [f64]) {
        let (col, cl, c) = (self.col, self.cl, self.c);
        let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
        let npc = points.len();
        let mut guard = self.scratch.lock().unwrap_or_else(|e| e.into_inner());
        let (tmp, w) = &mut *guard;
        let (z, yv) = x.split_at(3 * npc);
        let (qz, ry) = y.split_at_mut(3 * npc);
        c_cluster(col, cl, c, self.bodies, yv, w);
        for comp in 0..3 {
            let r = comp * npc..(comp + 1) * npc;
            Dlm::apply_q_on(
                col,
                points.iter().map(|&k| k as usize),
                |l| cl.node_slot[l] as usize,
                cl.nodes[cl.node_ptr[c]..cl.node_ptr[c + 1]]
                    .iter()
                    .map(|&l| l as usize),
                tmp,
                &z[r.clone()],
                &mut qz[r.clone()],
            );
            for (q, wk) in qz[r.clone()].iter_mut().zip(&w[r]) {
                *q -= wk;
            }
        }
        ct_cluster(col, cl, c, self.bodies, z, false, ry);
        for ((r, m), v) in ry.iter_mut().zip(self.md).zip(yv) {
            *r = -*r - m * v;
        }
    }
}

/// The block-diagonal preconditioner of [`ClusterSaddle`]: the inverse of each particle's
/// block of Q on each component ([`PointBlocks::invert`]) and the inverse of its own 6 x 6
/// system `C_p^T Q_pp^{-1} C_p + M_p/dt`, both symmetric positive definite.
struct SaddleBlocks<'a> {
    pb: &'a PointBlocks,
    blocks: &'a [[f64; 36]],
    npc: usize,
}

impl Preconditioner for SaddleBlocks<'_> {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let (npc, pb) = (self.npc, self.pb);
        let (zl, zy) = z.split_at_mut(3 * npc);
        let (z0, rest) = zl.split_at_mut(npc);
        let (z1, z2) = rest.split_at_mut(npc);
        let rl = [&r[..npc], &r[npc..2 * npc], &r[2 * npc..3 * npc]];
        pb.apply_inverse(0, pb.seg.len().saturating_sub(1), rl, [z0, z1, z2]);
        let ry = &r[3 * npc..];
        for (lp, g) in self.blocks.iter().enumerate() {
            for a in 0..6 {
                let mut s = 0.0;
                for b in 0..6 {
                    s += g[a * 6 + b] * ry[6 * lp + b];
                }
                zy[6 * lp + a] = s;
            }
        }
    }
}

/// The rigid-body system `(C^T Q^{-1} C + M/dt) Y = rhs` of cluster `c` by preconditioned
/// CG, its product through [`q_inv_c`] (three solves on the cluster's points) and its
/// preconditioner each particle's own 6 x 6 system, `C_p^T Q_pp^{-1} C_p + M_p/dt` (exact
/// for a particle whose points share no node; the coupling through shared nodes is what the
/// iterations resolve), started from the particles' motion on entry. Stops at
/// `||r|| <= rtol ||rhs||`; `Y` in `cg.x`. Returns the iterations, inner ones included, and
/// `false`. For a `saddle` cluster (every particle gets a factor: [`Dlm::step_prepared`]
/// decides, and its `Q^{-1} B u~` is left zero), [`cluster_minres`] instead: returns `true`,
/// the multiplier in `cg.z3`.
#[allow(clippy::too_many_arguments)]
fn cluster_cg(
    col: &Collocation,
    cl: &Clusters,
    c: usize,
    bodies: &[RigidBody],
    md: &[f64],
    rhs: &[f64],
    u: &[Vec<f64>; 3],
    saddle: bool,
    qwork: &mut [QWork],
    cg: &mut ClusterCg,
    p: &DlmParams,
) -> Result<(usize, bool), DlmError> {
    let parts = &cl.parts[cl.part_ptr[c]..cl.part_ptr[c + 1]];
    let ny = 6 * parts.len();
    let mut iterations = 0;
    // The inner solves a hundred times tighter than the outer one, so that the product's
    // error stays below what the outer CG resolves.
    let inner = DlmParams {
        rtol: 0.01 * p.rtol,
        ..*p
    };
    // Each particle's factor of Q_pp, and from it the preconditioner's block: the particle's
    // own system C_p^T Q_pp^{-1} C_p + M_p/dt (the coupling through the nodes it shares with
    // its neighbours left out).
    cg.blocks.clear();
    cg.blocks.resize(parts.len(), [0.0; 36]);
    cg.pb.clear();
    for (lp, &pi) in parts.iter().enumerate() {
        let pi = pi as usize;
        cg.one.set(col, &cl.start, pi);
        let one = &cg.one;
        let factored = cg.pb.push(col, one);
        debug_assert!(
            factored || !saddle,
            "a saddle cluster's particles all get factors"
        );
        let nps = one.points.len();
        let nn = one.nodes.len();
        cg.cols.resize(18 * nps, 0.0);
        let centre = bodies[pi].center;
        if factored {
            for j in 0..6 {
                for comp in 0..3 {
                    let o = &mut cg.cols[(3 * j + comp) * nps..(3 * j + comp + 1) * nps];
                    for (kk, k) in one.points.clone().enumerate() {
                        o[kk] = rigid_column(j, comp, sub(col.x[k], centre));
                    }
                    cg.pb.solve(lp, o);
                }
            }
        } else {
            // The 18 columns by CG on the particle's points, six rigid motions side by side.
            let mut res: [SolveResult; 18] = Default::default();
            cg.cols
                .par_chunks_mut((3 * nps).max(1))
                .zip(res.par_chunks_mut(3))
                .zip(qwork[..6].par_iter_mut())
                .enumerate()
                .for_each(|(j, ((out, res), w))| {
                    w.size(nps, nn);
                    for comp in 0..3 {
                        for (kk, k) in one.points.clone().enumerate() {
                            w.rhs[kk] = rigid_column(j, comp, sub(col.x[k], centre));
                        }
                        let o = &mut out[comp * nps..(comp + 1) * nps];
                        res[comp] = Some(w.solve(col, cl, On::Particle(one), o, &inner));
                    }
                });
            for r in res.into_iter().flatten() {
                iterations += r?.0;
            }
        }
        let g = &mut cg.blocks[lp];
        for b in 0..6 {
            let z = &cg.cols[3 * b * nps..3 * (b + 1) * nps];
            let mut out = [0.0; 6];
            for (kk, k) in one.points.clone().enumerate() {
                let f = [z[kk], z[nps + kk], z[2 * nps + kk]];
                let m = cross(sub(col.x[k], centre), f);
                for comp in 0..3 {
                    out[comp] += f[comp];
                    out[3 + comp] += m[comp];
                }
            }
            for a in 0..6 {
                g[a * 6 + b] = out[a];
            }
        }
        for a in 0..6 {
            g[a * 6 + a] += md[6 * lp + a];
            for b in 0..a {
                let s = 0.5 * (g[a * 6 + b] + g[b * 6 + a]);
                g[a * 6 + b] = s;
                g[b * 6 + a] = s;
            }
        }
        *g = invert6(g);
        cg.one.clear();
    }
    let precondition = |blocks: &[[f64; 36]], r: &[f64], z: &mut [f64]| {
        for (lp, g) in blocks.iter().enumerate() {
            for a in 0..6 {
                let mut s = 0.0;
                for b in 0..6 {
                    s += g[a * 6 + b] * r[6 * lp + b];
                }
                z[6 * lp + a] = s;
            }
        }
    };
    if saddle {
        return cluster_minres(col, cl, c, bodies, md, rhs, u, cg, p)
            .map(|it| (iterations + it, true));
    }
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
    for v in [&mut cg.x, &mut cg.r, &mut cg.z, &mut cg.d, &mut cg.q] {
        v.clear();
        v.resize(ny, 0.0);
    }
    let bnorm = dot(rhs, rhs).sqrt();
    if bnorm == 0.0 {
        cg.x.fill(0.0);
        return Ok((0, false));
    }
    // From the particles' motion on entry (the rigid fit of the velocity, which the penalty
    // of the Stokes step has brought close to the answer): r = rhs - S Y~.
    for (lp, &pi) in parts.iter().enumerate() {
        let b = &bodies[pi as usize];
        cg.x[6 * lp..6 * lp + 3].copy_from_slice(&b.velocity);
        cg.x[6 * lp + 3..6 * lp + 6].copy_from_slice(&b.omega);
    }
    iterations += q_inv_c(
        col, cl, c, bodies, &cg.x, &cg.pb, &mut cg.w, &mut cg.z3, qwork, &inner,
    )?;
    ct_cluster(col, cl, c, bodies, &cg.z3, false, &mut cg.q);
    for i in 0..ny {
        cg.r[i] = rhs[i] - cg.q[i] - md[i] * cg.x[i];
    }
    if dot(&cg.r, &cg.r).sqrt() <= p.rtol * bnorm {
        return Ok((iterations, false));
    }
    precondition(&cg.blocks, &cg.r, &mut cg.z);
    cg.d.copy_from_slice(&cg.z);
    let mut rz = dot(&cg.r, &cg.z);
    for it in 0..p.max_iter {
        // q = S d.
        iterations += q_inv_c(
            col, cl, c, bodies, &cg.d, &cg.pb, &mut cg.w, &mut cg.z3, qwork, &inner,
        )?;
        ct_cluster(col, cl, c, bodies, &cg.z3, false, &mut cg.q);
        for i in 0..ny {
            cg.q[i] += md[i] * cg.d[i];
        }
        let dq = dot(&cg.d, &cg.q);
        if dq.partial_cmp(&0.0) != Some(std::cmp::Ordering::Greater) {
            return Err(DlmError::RigidSystem {
                pivot: it,
                value: dq,
            });
        }
        let alpha = rz / dq;
        for i in 0..ny {
            cg.x[i] += alpha * cg.d[i];
            cg.r[i] -= alpha * cg.q[i];
        }
        iterations += 1;
        let rnorm = dot(&cg.r, &cg.r).sqrt();
        if !rnorm.is_finite() {
            return Err(DlmError::NotFinite("the rigid-body system of a cluster"));
        }
        if rnorm <= p.rtol * bnorm {
            return Ok((iterations, false));
        }
        precondition(&cg.blocks, &cg.r, &mut cg.z);
        let rz_new = dot(&cg.r, &cg.z);
        let beta = rz_new / rz;
        rz = rz_new;
        for i in 0..ny {
            cg.d[i] = cg.z[i] + beta * cg.d[i];
        }
    }
    Err(DlmError::Multiplier {
        iterations,
        residual: dot(&cg.r, &cg.r).sqrt() / bnorm,
    })
}

/// [`cluster_cg`]'s system and the multiplier `z = Q^{-1} (C Y - B u~)` at once, by MINRES on
/// the saddle point [`ClusterSaddle`] with `-B u~` (from `u`, on the collocation's nodes) in
/// its first rows, with the
/// block-diagonal preconditioner [`SaddleBlocks`] (every particle of the cluster
/// factorised), from the particles' motion on entry and z = 0, to `rtol` of the
/// preconditioned residual. `rhs` holds no `C^T Q^{-1} B u~` for such a cluster (its
/// points' Q^{-1} B u~ is left zero). `Y` in `cg.x`, `z` in `cg.z3`; returns the iterations.
#[allow(clippy::too_many_arguments)]
fn cluster_minres(
    col: &Collocation,
    cl: &Clusters,
    c: usize,
    bodies: &[RigidBody],
    md: &[f64],
    rhs: &[f64],
    u: &[Vec<f64>; 3],
    cg: &mut ClusterCg,
    p: &DlmParams,
) -> Result<usize, DlmError> {
    let parts = &cl.parts[cl.part_ptr[c]..cl.part_ptr[c + 1]];
    let (npc, ny) = (cl.point_ptr[c + 1] - cl.point_ptr[c], 6 * parts.len());
    let n = 3 * npc + ny;
    cg.mx.clear();
    cg.mx.resize(n, 0.0);
    cg.mb.clear();
    cg.mb.resize(n, 0.0);
    for (lp, &pi) in parts.iter().enumerate() {
        let b = &bodies[pi as usize];
        let y = &mut cg.mx[3 * npc + 6 * lp..3 * npc + 6 * lp + 6];
        y[..3].copy_from_slice(&b.velocity);
        y[3..].copy_from_slice(&b.omega);
    }
    let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
    for comp in 0..3 {
        for (kk, &k) in points.iter().enumerate() {
            cg.mb[comp * npc + kk] = -interpolate(col, &u[comp], k as usize);
        }
    }
    for (b, r) in cg.mb[3 * npc..].iter_mut().zip(rhs) {
        *b = -r;
    }
    cg.mws.resize(n);
    cg.pb.invert();
    cg.node_tmp.resize(cl.node_ptr[c + 1] - cl.node_ptr[c], 0.0);
    cg.w.resize(3 * npc, 0.0);
    let op = ClusterSaddle {
        col,
        cl,
        c,
        bodies,
        md,
        scratch: std::sync::Mutex::new((
            std::mem::take(&mut cg.node_tmp),
            std::mem::take(&mut cg.w),
        )),
    };
    let mut pre = SaddleBlocks {
        pb: &cg.pb,
        blocks: &cg.blocks,
        npc,
    };
    let params = MinresParams {
        rtol: p.rtol,
        atol: 0.0,
        max_iter: p.max_iter,
    };
    let res = minres(&op, &mut pre, &cg.mb, &mut cg.mx, &params, &mut cg.mws);
    (cg.node_tmp, cg.w) = op.scratch.into_inner().unwrap_or_else(|e| e.into_inner());
    let info = res.map_err(|e| match e {
        MinresError::NoConvergence {
            iterations,
            residual,
        } => DlmError::Multiplier {
            iterations,
            residual,
        },
        MinresError::NotFinite { .. } => DlmError::NotFinite("the rigid-body system of a cluster"),
        MinresError::IndefinitePreconditioner { iteration } => DlmError::Multiplier {
            iterations: iteration,
            residual: f64::NAN,
        },
    })?;
    cg.x.clear();
    cg.x.extend_from_slice(&cg.mx[3 * npc..]);
    cg.z3.clear();
    cg.z3.extend_from_slice(&cg.mx[..3 * npc]);
    Ok(info.iterations)
}

/// Component `comp` at offset `r` from the centre of the rigid motion `kind` (0-2: unit
/// translation along x, y, z; 3-5: unit rotation about x, y, z): one column of C.
fn rigid_column(kind: usize, comp: usize, r: [f64; 3]) -> f64 {
    if kind < 3 {
        if kind == comp {
            1.0
        } else {
            0.0
        }
    } else {
        let mut e = [0.0; 3];
        e[kind - 3] = 1.0;
        cross(e, r)[comp]
    }
}

/// `out = C^T v` for a 3-component field `v` on the points of cluster `c` (6 per particle):
/// `v` over the cluster's points, or with `all` over every point.
fn ct_cluster(
    col: &Collocation,
    cl: &Clusters,
    c: usize,
    bodies: &[RigidBody],
    v: &[f64],
    all: bool,
    out: &mut [f64],
) {
    let points = &cl.points[cl.point_ptr[c]..cl.point_ptr[c + 1]];
    let stride = if all { col.x.len() } else { points.len() };
    debug_assert_eq!(v.len(), 3 * stride);
    out.iter_mut().for_each(|o| *o = 0.0);
    for (kk, &k) in points.iter().enumerate() {
        let k = k as usize;
        let i = if all { k } else { kk };
        let (pi, lp) = (col.owner[k], cl.of_part[col.owner[k]].1);
        let f = [v[i], v[stride + i], v[2 * stride + i]];
        let m = cross(sub(col.x[k], bodies[pi].center), f);
        for comp in 0..3 {
            out[6 * lp + comp] += f[comp];
            out[6 * lp + 3 + comp] += m[comp];
        }
    }
}

/// The rigid-body constraint inside the Stokes step (1): a penalty on the non-rigid part of
/// the velocity at the collocation points of each particle, the particles' excess inertia,
/// and the applied force and torque spread over the particle, as an operator added to the
/// velocity matrix `alpha M + nu K` of [`crate::stokes::Stokes`].
///
/// Why it is needed: with the mass-only constraint of step (3) alone, the viscous step (1)
/// relaxes the velocity inside each particle for a time `dt` before step (3) makes it rigid
/// again, so the liquid sees a particle whose surface slips over a layer of about
/// `sqrt(nu dt)`: measured on a sphere under a torque (a = 2.4 cells), the rotation rate came
/// out 2.2, 1.50 and 1.36 times the Stokes value at rho h^2 / (eta dt) = 2, 10 and 40. In the
/// splitting of Glowinski et al. 1999 part of the viscous term sits in the constraint step for
/// this reason; here the constraint sits in the viscous step instead, by a penalty:
///
/// ```text
///   a_pen(u, v) = kappa alpha sum_k W_k (u(x_k) - Y(u)(x_k)) . (v(x_k) - Y(v)(x_k))
///               + Y(v) . M_exc (Y(u) - Y^n) / dt  -  Y(v) . (F, T)
/// ```
///
/// with `Y(u)` the W-weighted least-squares rigid motion of `u` at the points of a particle
/// (W_k: the lumped mass of an interior node, `(spacing)^2 s` for a surface point), `M_exc`
/// the excess mass and inertia `(rho_p - rho_L) V diag(1, 1, 1, 2a^2/5, 2a^2/5, 2a^2/5)`. The penalty exerts no
/// net force or torque on the liquid (it acts only on the non-rigid part), so momentum is
/// still exchanged only through the combined system; the external force enters as a body
/// force with exactly the net force F and torque T. `Y(u)` is the particle's rigid motion at
/// the end of step (1); step (3) then removes what is left (of order 1/kappa) and the
/// disturbance of the advection step.
#[derive(Default)]
pub struct RigidOperator {
    n2: usize,
    owner: Vec<usize>,
    /// Per particle its first point, and one past the last.
    start: Vec<usize>,
    ptr: Vec<usize>,
    nodes: Vec<u32>,
    w: Vec<f64>,
    weight: Vec<f64>,
    r: Vec<[f64; 3]>,
    /// Per particle: G^{-1} (6 x 6, row-major) with G = sum_k W_k C_k^T C_k.
    ginv: Vec<[f64; 36]>,
    /// Per particle: the diagonal of M_exc / dt.
    mexc_dt: Vec<[f64; 6]>,
    kappa_alpha: f64,
    /// The nodes of `nodes`, each once (in the order they first appear).
    unique: Vec<u32>,
    /// Work of the `&self` applications (the operator is applied through `LinOp`).
    scratch: std::sync::Mutex<RigidScratch>,
}

/// [`RigidOperator`]'s work vectors: point values (3 per point) and one rigid motion per
/// particle.
#[derive(Default)]
struct RigidScratch {
    v: Vec<f64>,
    t: Vec<[f64; 6]>,
}

/// Read access to a [`RigidOperator`]'s points (for the particle-block solves of the Stokes
/// preconditioner, `stokes::local`).
pub(crate) struct RigidView<'a> {
    pub owner: &'a [usize],
    /// Per particle its first point, and one past the last (a particle's points are
    /// consecutive).
    pub start: &'a [usize],
    pub ptr: &'a [usize],
    pub nodes: &'a [u32],
    pub w: &'a [f64],
    pub weight: &'a [f64],
    pub r: &'a [[f64; 3]],
    pub ginv: &'a [[f64; 36]],
    pub mexc_dt: &'a [[f64; 6]],
    pub kappa_alpha: f64,
}

impl RigidOperator {
    pub(crate) fn view(&self) -> RigidView<'_> {
        RigidView {
            owner: &self.owner,
            start: &self.start,
            ptr: &self.ptr,
            nodes: &self.nodes,
            w: &self.w,
            weight: &self.weight,
            r: &self.r,
            ginv: &self.ginv,
            mexc_dt: &self.mexc_dt,
            kappa_alpha: self.kappa_alpha,
        }
    }

    /// The operator of `bodies` from the collocation of the last [`Dlm::prepare`], built in
    /// this operator's buffers (the time loop's: nothing is allocated once they have held the
    /// largest collocation set; `RigidOperator::default()` is the operator of no particle,
    /// which adds nothing). `fixed(n)` marks the wall nodes (left out: their values are data).
    /// `kappa` is the penalty relative to `alpha = rho/dt`.
    pub fn rebuild(
        &mut self,
        dlm: &Dlm,
        bodies: &[RigidBody],
        fixed: impl Fn(usize) -> bool,
        rho_l: f64,
        dt: f64,
        kappa: f64,
    ) {
        let col = &dlm.col;
        let np = col.x.len();
        let s = dlm.spacing;
        let surface_w = (SURFACE_SPACING * s).powi(2) * s;
        self.owner.clear();
        self.ptr.clear();
        self.ptr.push(0);
        self.nodes.clear();
        self.w.clear();
        self.weight.clear();
        self.r.clear();
        for k in 0..np {
            let pi = col.owner[k];
            let interior = col.ptr[k + 1] - col.ptr[k] == 1 && col.w[col.ptr[k]] == 1.0;
            for j in col.ptr[k]..col.ptr[k + 1] {
                let g = col.nodes[col.cols[j] as usize];
                if !fixed(g) {
                    self.nodes.push(g as u32);
                    self.w.push(col.w[j]);
                }
            }
            self.ptr.push(self.nodes.len());
            self.owner.push(pi);
            self.weight.push(if interior {
                col.m[col.cols[col.ptr[k]] as usize]
            } else {
                surface_w
            });
            self.r.push(sub(col.x[k], bodies[pi].center));
        }
        // The collocation lists each particle's points together, in particle order.
        self.start.clear();
        self.start.push(0);
        for p in 0..bodies.len() {
            let from = self.start[p];
            let to = from + self.owner[from..].iter().take_while(|&&o| o == p).count();
            self.start.push(to);
        }
        assert_eq!(
            self.start[bodies.len()],
            np,
            "collocation points grouped by particle"
        );
        // G per particle, then inverted in place.
        self.ginv.clear();
        self.ginv.resize(bodies.len(), [0.0; 36]);
        for k in 0..np {
            let g = &mut self.ginv[self.owner[k]];
            let (wk, rk) = (self.weight[k], self.r[k]);
            // C_k = [I | -[r]x]; C^T C = [[I, -[r]x], [[r]x, -[r]x^2]] ([r]x^T = -[r]x).
            let rx = [
                [0.0, -rk[2], rk[1]],
                [rk[2], 0.0, -rk[0]],
                [-rk[1], rk[0], 0.0],
            ];
            for a in 0..3 {
                g[a * 6 + a] += wk;
                for b in 0..3 {
                    g[a * 6 + 3 + b] -= wk * rx[a][b];
                    g[(3 + a) * 6 + b] += wk * rx[a][b];
                    let mut rr = 0.0;
                    for c in 0..3 {
                        rr += rx[a][c] * rx[c][b];
                    }
                    g[(3 + a) * 6 + 3 + b] -= wk * rr;
                }
            }
        }
        for g in &mut self.ginv {
            *g = invert6(g);
        }
        self.mexc_dt.clear();
        self.mexc_dt.extend(bodies.iter().map(|b| {
            let m = (b.density - rho_l) * b.volume() / dt;
            let i = 0.4 * m * b.radius * b.radius;
            [m, m, m, i, i, i]
        }));
        self.n2 = dlm.n2;
        self.kappa_alpha = kappa * rho_l / dt;
        // The collocation lists its nodes each once in the order the points first use them,
        // and `nodes` is the points' rows in the same order less the wall nodes.
        self.unique.clear();
        self.unique
            .extend(col.nodes.iter().filter(|&&g| !fixed(g)).map(|&g| g as u32));
        let scratch = self.scratch.get_mut().expect("rigid operator scratch");
        scratch.v.clear();
        scratch.v.resize(3 * np, 0.0);
    }

    fn point_values(&self, get: impl Fn(usize, usize) -> f64, v: &mut [f64]) {
        for k in 0..self.owner.len() {
            let mut s = [0.0; 3];
            for j in self.ptr[k]..self.ptr[k + 1] {
                let g = self.nodes[j] as usize;
                for c in 0..3 {
                    s[c] += self.w[j] * get(c, g);
                }
            }
            v[3 * k..3 * k + 3].copy_from_slice(&s);
        }
    }

    /// The W-weighted rigid fit `Y(u)` of a velocity field, per particle `[U; w]`, into `out`.
    pub fn fit(&self, u: &[Vec<f64>; 3], out: &mut Vec<[f64; 6]>) {
        let mut guard = self.scratch.lock().expect("rigid operator scratch");
        let v = &mut guard.v;
        self.point_values(|c, g| u[c][g], v);
        self.fit_points(v, out);
    }

    /// `t_p = G_p^{-1} sum_k W_k C_k^T v_k` per particle.
    fn fit_points(&self, v: &[f64], t: &mut Vec<[f64; 6]>) {
        t.clear();
        t.resize(self.ginv.len(), [0.0; 6]);
        for k in 0..self.owner.len() {
            let vk = [v[3 * k], v[3 * k + 1], v[3 * k + 2]];
            let m = cross(self.r[k], vk);
            let sp = &mut t[self.owner[k]];
            for c in 0..3 {
                sp[c] += self.weight[k] * vk[c];
                sp[3 + c] += self.weight[k] * m[c];
            }
        }
        for p in 0..t.len() {
            t[p] = self.ginv_times(p, &t[p]);
        }
    }

    fn ginv_times(&self, p: usize, h: &[f64; 6]) -> [f64; 6] {
        let gi = &self.ginv[p];
        let mut t = [0.0; 6];
        for a in 0..6 {
            for b in 0..6 {
                t[a] += gi[a * 6 + b] * h[b];
            }
        }
        t
    }

    /// y += D^T f with the point forces `f_k = W_k C_k t_p + pf_k` (`t_p` a rigid motion per
    /// particle, `pf` 3 per point or none).
    fn spread(&self, t: &[[f64; 6]], pf: Option<&[f64]>, mut add: impl FnMut(usize, usize, f64)) {
        for k in 0..self.owner.len() {
            let tp = &t[self.owner[k]];
            let rot = cross([tp[3], tp[4], tp[5]], self.r[k]);
            let mut f = [0.0; 3];
            for c in 0..3 {
                f[c] = self.weight[k] * (tp[c] + rot[c]);
                if let Some(pf) = pf {
                    f[c] += pf[3 * k + c];
                }
            }
            for j in self.ptr[k]..self.ptr[k + 1] {
                let g = self.nodes[j] as usize;
                for c in 0..3 {
                    add(c, g, self.w[j] * f[c]);
                }
            }
        }
    }

    /// y += A_pen x (3 n2 vectors, components concatenated):
    /// `D^T [kappa alpha W v + W C (-kappa alpha t + G^{-1} M_exc t / dt)]`, v = D x, t = Y(x).
    pub fn apply_add(&self, x: &[f64], y: &mut [f64]) {
        self.apply_scaled_add(1.0, x, y);
    }

    /// y += s A_pen x (see [`RigidOperator::apply_add`]; `s = 1` gives its bits exactly).
    pub fn apply_scaled_add(&self, scale: f64, x: &[f64], y: &mut [f64]) {
        let n = self.n2;
        self.apply_with(|c, g| x[c * n + g], |c, g, val| y[c * n + g] += scale * val);
    }

    /// `A_pen x` (see [`RigidOperator::apply_add`]) with the input read as `get(component,
    /// node)` and each node's contribution handed to `add(component, node, value)` (a node
    /// may receive several), for vectors stored otherwise than as three thirds.
    pub(crate) fn apply_with(
        &self,
        get: impl Fn(usize, usize) -> f64,
        add: impl FnMut(usize, usize, f64),
    ) {
        let mut guard = self.scratch.lock().expect("rigid operator scratch");
        let RigidScratch { v, t } = &mut *guard;
        self.point_values(get, v);
        self.apply_from_points(v, t, add);
    }

    /// The number of collocation points (3 values each in [`RigidOperator::point_values_with`]).
    pub fn points(&self) -> usize {
        self.owner.len()
    }

    /// The velocity at the points, `v[3k + c] = sum_j w_kj get(c, node_kj)`: linear in the
    /// nodal values, so a caller holding part of the nodes (an MPI rank) sums the parts.
    /// `v`: 3 [`RigidOperator::points`] values.
    pub fn point_values_with(&self, get: impl Fn(usize, usize) -> f64, v: &mut [f64]) {
        self.point_values(get, v);
    }

    /// `A_pen x` as [`RigidOperator::apply_with`] from the point values of `x`
    /// ([`RigidOperator::point_values_with`]; `v` is overwritten): the same operations in the
    /// same order.
    pub fn apply_points_with(&self, v: &mut [f64], add: impl FnMut(usize, usize, f64)) {
        let mut guard = self.scratch.lock().expect("rigid operator scratch");
        self.apply_from_points(v, &mut guard.t, add);
    }

    /// The rigid fit `Y` per particle ([`RigidOperator::fit`]) from the point values.
    pub fn fit_from_points(&self, v: &[f64], out: &mut Vec<[f64; 6]>) {
        self.fit_points(v, out);
    }

    fn apply_from_points(
        &self,
        v: &mut [f64],
        t: &mut Vec<[f64; 6]>,
        add: impl FnMut(usize, usize, f64),
    ) {
        self.fit_points(v, t);
        for k in 0..self.owner.len() {
            let s = self.kappa_alpha * self.weight[k];
            for c in 0..3 {
                v[3 * k + c] *= s;
            }
        }
        for (p, tp) in t.iter_mut().enumerate() {
            let mut m = [0.0; 6];
            for a in 0..6 {
                m[a] = self.mexc_dt[p][a] * tp[a];
            }
            let gm = self.ginv_times(p, &m);
            for a in 0..6 {
                tp[a] = -self.kappa_alpha * tp[a] + gm[a];
            }
        }
        self.spread(t, Some(v), add);
    }

    /// `f(node)` for every node the operator touches, each once.
    pub(crate) fn for_each_node(&self, mut f: impl FnMut(usize)) {
        self.unique.iter().for_each(|&g| f(g as usize));
    }

    /// The right-hand side of step (1): excess inertia `M_exc Y^n / dt` and the applied force
    /// and torque, spread as `D^T W C G^{-1} h`, whose net force and torque are exactly `h`
    /// (`sum_k W_k C_k^T C_k G^{-1} h = h`; P2 interpolation reproduces linear functions, so the
    /// nodes see the same moments). y: 3 n2.
    pub fn rhs_add(
        &self,
        bodies: &[RigidBody],
        applied: &[([f64; 3], [f64; 3])],
        y: &mut [Vec<f64>; 3],
    ) {
        self.rhs_add_with(bodies, applied, |c, g, val| y[c][g] += val);
    }

    /// [`RigidOperator::rhs_add`] with each node's contribution handed to `add(component,
    /// node, value)` (a node may receive several).
    pub fn rhs_add_with(
        &self,
        bodies: &[RigidBody],
        applied: &[([f64; 3], [f64; 3])],
        add: impl FnMut(usize, usize, f64),
    ) {
        let mut guard = self.scratch.lock().expect("rigid operator scratch");
        let t = &mut guard.t;
        t.clear();
        t.extend(bodies.iter().enumerate().map(|(p, b)| {
            let m = &self.mexc_dt[p];
            let (f, tq) = applied[p];
            let h = [
                f[0] + m[0] * b.velocity[0],
                f[1] + m[1] * b.velocity[1],
                f[2] + m[2] * b.velocity[2],
                tq[0] + m[3] * b.omega[0],
                tq[1] + m[4] * b.omega[1],
                tq[2] + m[5] * b.omega[2],
            ];
            self.ginv_times(p, &h)
        }));
        self.spread(t, None, add);
    }

    /// Adds the diagonal of the point part, kappa alpha sum_k W_k w_kj^2, to `d` (n2).
    pub fn add_diagonal(&self, d: &mut [f64]) {
        self.add_diagonal_with(|g, v| d[g] += v);
    }

    /// [`RigidOperator::add_diagonal`] with each term handed to `add(node, value)`.
    pub fn add_diagonal_with(&self, mut add: impl FnMut(usize, f64)) {
        for k in 0..self.owner.len() {
            for j in self.ptr[k]..self.ptr[k + 1] {
                add(
                    self.nodes[j] as usize,
                    self.kappa_alpha * self.weight[k] * self.w[j] * self.w[j],
                );
            }
        }
    }
}

/// Inverse of a symmetric positive definite 6 x 6 matrix (Gauss-Jordan with pivoting).
pub(crate) fn invert6(g: &[f64; 36]) -> [f64; 36] {
    let mut a = *g;
    let mut inv = [0.0; 36];
    for i in 0..6 {
        inv[i * 6 + i] = 1.0;
    }
    for c in 0..6 {
        let p = (c..6)
            .max_by(|&i, &j| a[i * 6 + c].abs().partial_cmp(&a[j * 6 + c].abs()).unwrap())
            .unwrap();
        for k in 0..6 {
            a.swap(c * 6 + k, p * 6 + k);
            inv.swap(c * 6 + k, p * 6 + k);
        }
        let d = a[c * 6 + c];
        for k in 0..6 {
            a[c * 6 + k] /= d;
            inv[c * 6 + k] /= d;
        }
        for i in 0..6 {
            if i != c {
                let f = a[i * 6 + c];
                for k in 0..6 {
                    a[i * 6 + k] -= f * a[c * 6 + k];
                    inv[i * 6 + k] -= f * inv[c * 6 + k];
                }
            }
        }
    }
    inv
}

/// Dense Cholesky solve of the small SPD rigid-body system (row-major `a`, n x n). Hand
/// written: 6N unknowns, a few microseconds; a crate would add nothing. `a` is overwritten by
/// its factor, `b` by the solution.
fn cholesky_solve(a: &mut [f64], b: &mut [f64], n: usize) -> Result<(), DlmError> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d.is_nan() || d <= 0.0 {
            return Err(DlmError::RigidSystem { pivot: j, value: d });
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k * n + i] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    Ok(())
}

/// The pairs of particles closer than a reach, by sort and sweep along the axis on which the
/// centres spread most: the collision barrier's and the hard contacts' neighbour search, in
/// time growing as N log N with the particles (a pair farther apart along that axis than the
/// reach is never looked at) rather than N^2. Its buffers keep their capacity.
#[derive(Default, Debug, Clone)]
pub struct PairSearch {
    order: Vec<u32>,
    pairs: Vec<(u32, u32)>,
}

impl PairSearch {
    /// Every pair `(i, j)`, `i < j`, whose surface gap is below `reach`, in increasing order
    /// of `(i, j)`. With `best`: pairs below `max(reach, best)` are looked at, and `best`
    /// becomes the smallest of its value and every pair's gap (exact: a pair with a smaller
    /// gap is never skipped).
    pub fn within(
        &mut self,
        bodies: &[RigidBody],
        reach: f64,
        mut best: Option<&mut f64>,
    ) -> &[(u32, u32)] {
        let n = bodies.len();
        self.pairs.clear();
        if n < 2 {
            return &self.pairs;
        }
        let spread = |k: usize| {
            let (lo, hi) = bodies
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), b| {
                    (l.min(b.center[k]), h.max(b.center[k]))
                });
            hi - lo
        };
        let axis = (0..3)
            .max_by(|&a, &b| spread(a).total_cmp(&spread(b)))
            .unwrap_or(0);
        let lo = |i: u32| bodies[i as usize].center[axis] - bodies[i as usize].radius;
        let hi = |i: u32| bodies[i as usize].center[axis] + bodies[i as usize].radius;
        self.order.clear();
        self.order.extend(0..n as u32);
        self.order
            .sort_unstable_by(|&a, &b| lo(a).total_cmp(&lo(b)).then(a.cmp(&b)));
        for (s, &i) in self.order.iter().enumerate() {
            for &j in &self.order[s + 1..] {
                let limit = match best.as_deref() {
                    Some(&b) => reach.max(b),
                    None => reach,
                };
                // Sorted by their lower ends: every later particle starts farther away.
                // (A NaN position ends the sweep too.)
                if (lo(j) - hi(i)).partial_cmp(&limit) != Some(std::cmp::Ordering::Less) {
                    break;
                }
                let (bi, bj) = (&bodies[i as usize], &bodies[j as usize]);
                let gap = norm(sub(bi.center, bj.center)) - bi.radius - bj.radius;
                if let Some(b) = best.as_deref_mut() {
                    *b = b.min(gap);
                }
                if gap < reach {
                    self.pairs.push((i.min(j), i.max(j)));
                }
            }
        }
        self.pairs.sort_unstable();
        &self.pairs
    }
}

/// The collision barrier of Glowinski et al. 1999 (their eq. 4.10-4.11): a short-range
/// repulsion between two spheres, or a sphere and its mirror image in a wall, that acts
/// only when the gap `g` is below `range`, along the line of centres, with magnitude
/// `stiffness * ((range - g) / range)^2`. The stiffness is set per contact from the force it
/// must beat: `factor` times the larger of the driving (non-hydrodynamic) force on either
/// particle and the Stokes drag `6 pi eta a |approach velocity|`, so that a pushed particle
/// rests at the gap where the barrier balances the push, `range (1 - 1/sqrt(factor))`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Barrier {
    /// m: the range (of the order of the mesh size).
    pub range: f64,
    /// Dimensionless (> 1).
    pub factor: f64,
    /// Pa s (for the drag scale).
    pub viscosity: f64,
    /// An open wall (a through-flow's outlet): no barrier and no contact there, a particle
    /// passes it.
    pub open: Option<crate::scenario::Wall>,
}

/// Which contacts the barrier saw in a step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ContactInfo {
    /// Smallest gap between two particles, or a particle and a wall, seen this step (m).
    pub min_gap: f64,
    /// Active barrier contacts.
    pub active: usize,
}

impl Barrier {
    /// Adds the barrier forces to `force` (which holds the driving forces on entry);
    /// `add_f` receives the barrier force alone, per particle (its capacity is reused), and
    /// `search` finds the pairs in range.
    pub fn apply(
        &self,
        bodies: &[RigidBody],
        size: [f64; 3],
        force: &mut [[f64; 3]],
        add_f: &mut Vec<[f64; 3]>,
        search: &mut PairSearch,
    ) -> ContactInfo {
        let n = bodies.len();
        // The driving force's size; `force` is not changed before the last loop.
        let drive = |i: usize| norm(force[i]);
        let mut info = ContactInfo {
            min_gap: f64::INFINITY,
            active: 0,
        };
        add_f.clear();
        add_f.resize(n, [0.0; 3]);
        let open = self.open.map(|w| (w.axis(), w.is_upper()));
        let wall_gap = |b: &RigidBody, k: usize, upper: bool| {
            if open == Some((k, upper)) {
                f64::INFINITY
            } else if upper {
                size[k] - b.center[k] - b.radius
            } else {
                b.center[k] - b.radius
            }
        };
        for b in bodies {
            for k in 0..3 {
                for upper in [false, true] {
                    info.min_gap = info.min_gap.min(wall_gap(b, k, upper));
                }
            }
        }
        let pairs = search.within(bodies, self.range, Some(&mut info.min_gap));
        // Each particle's pairs (with the later particles, in order), then its walls: the
        // order in which the contributions are summed.
        let mut next = 0;
        for i in 0..n {
            while next < pairs.len() && pairs[next].0 as usize == i {
                let j = pairs[next].1 as usize;
                next += 1;
                let d = sub(bodies[i].center, bodies[j].center);
                let dist = norm(d);
                let gap = dist - bodies[i].radius - bodies[j].radius;
                if gap >= self.range || dist == 0.0 {
                    continue;
                }
                let e = scale(1.0 / dist, d);
                let approach = -vec3::dot(sub(bodies[i].velocity, bodies[j].velocity), e).min(0.0);
                let a = bodies[i].radius.min(bodies[j].radius);
                let k = self.factor
                    * drive(i)
                        .max(drive(j))
                        .max(6.0 * std::f64::consts::PI * self.viscosity * a * approach);
                let mag = k * ((self.range - gap.max(0.0)) / self.range).powi(2);
                add_f[i] = add(add_f[i], scale(mag, e));
                add_f[j] = sub(add_f[j], scale(mag, e));
                info.active += 1;
            }
            for k in 0..3 {
                for upper in [false, true] {
                    let b = &bodies[i];
                    let gap = wall_gap(b, k, upper);
                    if gap >= self.range {
                        continue;
                    }
                    let sign = if upper { -1.0 } else { 1.0 };
                    let approach = (-sign * b.velocity[k]).max(0.0);
                    let kk = self.factor
                        * drive(i)
                            .max(6.0 * std::f64::consts::PI * self.viscosity * b.radius * approach);
                    let mag = kk * ((self.range - gap.max(0.0)) / self.range).powi(2);
                    add_f[i][k] += sign * mag;
                    info.active += 1;
                }
            }
        }
        for i in 0..n {
            force[i] = add(force[i], add_f[i]);
        }
        info
    }
}

/// Moves the particles by `dt (U_old + U_new) / 2` and, should a step still carry a sphere
/// into a wall or another sphere (the barrier is a force and cannot stop an arbitrarily fast
/// approach within one step), moves it back to touching and removes the approaching velocity
/// (momentum-conserving for pairs). Returns how many such hard contacts were resolved; the run
/// reports the count, and a non-zero count means the time step is too large for the barrier.
/// `search` finds the pairs that may overlap. `open`: a wall particles pass (a through-flow's
/// outlet), no contact there.
pub fn advance_positions(
    bodies: &mut [RigidBody],
    old_velocity: &[[f64; 3]],
    dt: f64,
    size: [f64; 3],
    open: Option<crate::scenario::Wall>,
    search: &mut PairSearch,
) -> usize {
    let mut hard = 0;
    for (b, v0) in bodies.iter_mut().zip(old_velocity) {
        for k in 0..3 {
            b.center[k] += 0.5 * dt * (v0[k] + b.velocity[k]);
        }
    }
    // Walls and pairs are resolved in passes until nothing overlaps (a pair pushed apart may
    // push one of them into a wall).
    // Pairs within half the smallest radius of touching are the candidates of a pass: the
    // corrections of one pass move a particle by overlaps, far less than that.
    let reach = 0.5
        * bodies
            .iter()
            .map(|b| b.radius)
            .fold(f64::INFINITY, f64::min);
    for _pass in 0..20 {
        let mut changed = 0;
        let open = open.map(|w| (w.axis(), w.is_upper()));
        for b in bodies.iter_mut() {
            for k in 0..3 {
                if open == Some((k, false)) {
                    if b.center[k] + b.radius > size[k] {
                        b.center[k] = size[k] - b.radius;
                        b.velocity[k] = b.velocity[k].min(0.0);
                        changed += 1;
                    }
                    continue;
                }
                if open == Some((k, true)) {
                    if b.center[k] - b.radius < 0.0 {
                        b.center[k] = b.radius;
                        b.velocity[k] = b.velocity[k].max(0.0);
                        changed += 1;
                    }
                    continue;
                }
                if b.center[k] - b.radius < 0.0 {
                    b.center[k] = b.radius;
                    b.velocity[k] = b.velocity[k].max(0.0);
                    changed += 1;
                }
                if b.center[k] + b.radius > size[k] {
                    b.center[k] = size[k] - b.radius;
                    b.velocity[k] = b.velocity[k].min(0.0);
                    changed += 1;
                }
            }
        }
        for &(i, j) in search.within(bodies, reach, None) {
            let (i, j) = (i as usize, j as usize);
            let d = sub(bodies[i].center, bodies[j].center);
            let dist = norm(d);
            let overlap = bodies[i].radius + bodies[j].radius - dist;
            if overlap > 1e-12 * bodies[i].radius && dist > 0.0 {
                let e = scale(1.0 / dist, d);
                let (mi, mj) = (bodies[i].mass(), bodies[j].mass());
                let (wi, wj) = (mj / (mi + mj), mi / (mi + mj));
                bodies[i].center = add(bodies[i].center, scale(overlap * wi, e));
                bodies[j].center = sub(bodies[j].center, scale(overlap * wj, e));
                let vn = vec3::dot(sub(bodies[i].velocity, bodies[j].velocity), e);
                if vn < 0.0 {
                    bodies[i].velocity = sub(bodies[i].velocity, scale(vn * wi, e));
                    bodies[j].velocity = add(bodies[j].velocity, scale(vn * wj, e));
                }
                changed += 1;
            }
        }
        hard += changed;
        if changed == 0 {
            break;
        }
    }
    hard
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(n: usize) -> (Mesh, Dlm, DlmParams) {
        let mesh = Mesh::uniform([1e-3; 3], [n; 3]);
        let dlm = Dlm::new(&mesh);
        let p = DlmParams {
            rho_l: 1000.0,
            dt: 1e-4,
            rtol: 1e-12,
            max_iter: 500,
        };
        (mesh, dlm, p)
    }

    fn field(mesh: &Mesh, f: impl Fn([f64; 3]) -> [f64; 3]) -> [Vec<f64>; 3] {
        let mut u = [
            vec![0.0; mesh.n_p2()],
            vec![0.0; mesh.n_p2()],
            vec![0.0; mesh.n_p2()],
        ];
        for n in 0..mesh.n_p2() {
            let v = f(mesh.p2_point(n));
            for c in 0..3 {
                u[c][n] = v[c];
            }
        }
        u
    }

    #[test]
    fn lumped_mass_sums_to_the_volume_and_is_positive() {
        let mesh = Mesh::uniform([1.0, 0.5, 2.0], [3, 2, 4]);
        let m = lumped_mass(&mesh);
        let total: f64 = m.iter().sum();
        assert!((total - 1.0).abs() < 1e-12, "{total}");
        assert!(m.iter().all(|&v| v > 0.0));
    }

    /// The mass at one node is the vector's, bit for bit, at every node of a graded mesh
    /// (unequal cells along every axis, so that a wrong cell or tetrahedron shows).
    #[test]
    fn the_lumped_mass_at_a_node_is_the_vectors_bit_for_bit() {
        let lines = [
            vec![0.0, 0.1, 0.25, 0.45, 0.7, 1.0],
            vec![0.0, 0.2, 0.3, 0.35, 0.5],
            vec![0.0, 0.5, 0.8, 1.0, 1.1, 1.5, 2.0],
        ];
        let axes = lines.map(|l| crate::mesh::AxisLines::from_lines(l).unwrap());
        let mesh = Mesh::new(axes);
        let widths: Vec<f64> = (0..5).map(|i| mesh.axes[0].width(i)).collect();
        assert!(widths.windows(2).any(|w| w[0] != w[1]), "{widths:?}");
        let m = lumped_mass(&mesh);
        for (g, &v) in m.iter().enumerate() {
            assert_eq!(lumped_mass_at(&mesh, g).to_bits(), v.to_bits(), "node {g}");
        }
    }

    /// A DLM that holds nothing per mesh node takes the same steps as the one with the
    /// mesh's vectors, bit for bit, over moves that bring new nodes and drop old ones; and
    /// the rigid operators built from them are the same.
    #[test]
    fn the_dlm_on_its_nodes_alone_steps_as_the_whole_one() {
        let (mesh, mut whole, p) = setup(12);
        let mut nodes = Dlm::on_nodes(&mesh);
        let mut u = field(&mesh, |x| [1e-4 * x[1] / 1e-3, -2e-4, 0.5e-4 * x[0] / 1e-3]);
        let mut u2 = u.clone();
        let start = vec![
            RigidBody::new([0.41e-3, 0.48e-3, 0.5e-3], 0.2e-3, 1200.0),
            RigidBody::new([0.40e-3, 0.5e-3, 0.83e-3], 0.1e-3, 900.0),
        ];
        let (mut b1, mut b2) = (start.clone(), start);
        let fixed = |g: usize| {
            let (q, d) = (mesh.p2_coords(g), mesh.p2_dims());
            (0..3).any(|k| q[k] == 0 || q[k] == d[k] - 1)
        };
        let force = [[1e-9, 0.0, 0.0], [0.0, -1e-9, 0.0]];
        let torque = [[0.0; 3]; 2];
        for step in 0..4 {
            for (a, b) in b1.iter_mut().zip(b2.iter_mut()) {
                a.center[0] += 0.05e-3;
                b.center[0] += 0.05e-3;
            }
            let i1 = whole
                .step(&mesh, &mut b1, &force, &torque, &mut u, &p)
                .unwrap();
            let i2 = nodes
                .step(&mesh, &mut b2, &force, &torque, &mut u2, &p)
                .unwrap();
            assert_eq!(i1.iterations, i2.iterations, "step {step}");
            assert_eq!(whole.nodes(), nodes.nodes(), "step {step}");
            for (a, b) in b1.iter().zip(&b2) {
                assert_eq!(a.velocity, b.velocity, "step {step}");
                assert_eq!(a.omega, b.omega, "step {step}");
            }
            assert_eq!(u, u2, "step {step}");
            let (mut o1, mut o2) = (RigidOperator::default(), RigidOperator::default());
            o1.rebuild(&whole, &b1, fixed, p.rho_l, p.dt, 30.0);
            o2.rebuild(&nodes, &b2, fixed, p.rho_l, p.dt, 30.0);
            assert_eq!(o1.weight, o2.weight);
            assert_eq!(o1.unique, o2.unique);
            let mut listed = vec![false; mesh.n_p2()];
            let firsts: Vec<u32> = o1
                .nodes
                .iter()
                .copied()
                .filter(|&g| !std::mem::replace(&mut listed[g as usize], true))
                .collect();
            assert_eq!(o1.unique, firsts, "each node once, in the order first used");
        }
        match &nodes.node_data {
            NodeData::Nodes { map, .. } => assert_eq!(map.len(), nodes.nodes().len()),
            NodeData::Whole { .. } => panic!("the DLM on its nodes holds a vector"),
        }
    }

    #[test]
    fn a_rigid_motion_is_left_alone() {
        // u~ already rigid everywhere and a neutrally buoyant free particle: the step must
        // return that rigid motion and not change u.
        let (mesh, mut dlm, p) = setup(12);
        let u0 = [1e-4, -2e-4, 0.5e-4];
        let w0 = [0.3, -0.1, 0.2];
        let x0 = [0.51e-3, 0.48e-3, 0.5e-3];
        let rigid = |x: [f64; 3]| add(u0, cross(w0, sub(x, x0)));
        let mut u = field(&mesh, rigid);
        let before = u.clone();
        let mut bodies = vec![RigidBody::new(x0, 0.2e-3, 1000.0)];
        let info = dlm
            .step(&mesh, &mut bodies, &[[0.0; 3]], &[[0.0; 3]], &mut u, &p)
            .unwrap();
        for c in 0..3 {
            assert!(
                (bodies[0].velocity[c] - u0[c]).abs() < 1e-12,
                "{:?}",
                bodies[0].velocity
            );
            assert!(
                (bodies[0].omega[c] - w0[c]).abs() < 1e-9,
                "{:?}",
                bodies[0].omega
            );
        }
        let du = (0..3)
            .flat_map(|c| u[c].iter().zip(&before[c]).map(|(a, b)| (a - b).abs()))
            .fold(0.0, f64::max);
        assert!(du < 1e-12, "u changed by {du}");
        assert!(info.points > 500, "{info:?}");
    }

    #[test]
    fn the_constraint_holds_and_momentum_changes_by_the_impulse() {
        // An arbitrary u~ and two particles (one heavy, one light) with forces and torques:
        // afterwards the velocity is rigid at every collocation point, and the total linear
        // and angular momentum (fluid by the lumped mass, plus the particles' excess mass)
        // changed by exactly dt times the applied force and torque.
        let (mesh, mut dlm, p) = setup(12);
        let mut u = field(&mesh, |x| {
            [
                1e-3 * (7e3 * x[1]).sin(),
                1e-3 * (5e3 * x[2]).cos(),
                1e-3 * (3e3 * x[0] * x[1] * 1e3).sin(),
            ]
        });
        let mut bodies = vec![
            RigidBody::new([0.3e-3, 0.5e-3, 0.4e-3], 0.15e-3, 2500.0),
            RigidBody::new([0.7e-3, 0.45e-3, 0.6e-3], 0.12e-3, 800.0),
        ];
        bodies[0].velocity = [1e-4, 0.0, -2e-4];
        bodies[1].omega = [0.0, 3.0, 0.0];
        let force = [[1e-9, -2e-9, 0.5e-9], [-0.3e-9, 0.0, 2e-9]];
        let torque = [[1e-13, 0.0, 0.0], [0.0, -2e-13, 1e-13]];
        let mass = lumped_mass(&mesh);
        let momentum = |u: &[Vec<f64>; 3], bodies: &[RigidBody]| {
            let mut lin = [0.0; 3];
            let mut ang = [0.0; 3];
            for n in 0..mesh.n_p2() {
                let v = scale(p.rho_l * mass[n], [u[0][n], u[1][n], u[2][n]]);
                lin = add(lin, v);
                ang = add(ang, cross(mesh.p2_point(n), v));
            }
            for b in bodies {
                let ex = b.mass() * (1.0 - p.rho_l / b.density);
                let v = scale(ex, b.velocity);
                lin = add(lin, v);
                ang = add(
                    ang,
                    add(
                        cross(b.center, v),
                        scale(b.inertia() * (1.0 - p.rho_l / b.density), b.omega),
                    ),
                );
            }
            (lin, ang)
        };
        let (l0, a0) = momentum(&u, &bodies);
        let info = dlm
            .step(&mesh, &mut bodies, &force, &torque, &mut u, &p)
            .unwrap();
        let (l1, a1) = momentum(&u, &bodies);
        assert!(info.constraint < 1e-12, "{info:?}");
        let fsum = add(force[0], force[1]);
        let tsum = add(
            add(torque[0], torque[1]),
            add(
                cross(bodies[0].center, force[0]),
                cross(bodies[1].center, force[1]),
            ),
        );
        for c in 0..3 {
            let dl = l1[c] - l0[c] - p.dt * fsum[c];
            let da = a1[c] - a0[c] - p.dt * tsum[c];
            assert!(
                dl.abs() < 1e-9 * p.dt * 3e-9,
                "linear momentum off by {dl:e} ({c})"
            );
            assert!(
                da.abs() < 1e-9 * p.dt * 3e-9 * 1e-3,
                "angular momentum off by {da:e} ({c})"
            );
        }
        println!("{info:?}");
    }

    /// The step's Q solves run in parallel, each on its own buffers: on one thread and on
    /// three the constrained velocity and the particles' motion are the same bits.
    #[test]
    fn the_dlm_step_is_bit_identical_on_one_and_three_threads() {
        let on = |threads: usize| {
            crate::linalg::on_threads(threads, || {
                let (mesh, mut dlm, p) = setup(10);
                let mut u = field(&mesh, |x| {
                    [1e-3 * (7e3 * x[1]).sin(), 1e-3 * (5e3 * x[2]).cos(), 2e-4]
                });
                let mut bodies = vec![
                    RigidBody::new([0.3e-3, 0.5e-3, 0.4e-3], 0.15e-3, 2500.0),
                    RigidBody::new([0.7e-3, 0.45e-3, 0.6e-3], 0.12e-3, 800.0),
                ];
                let force = [[1e-9, -2e-9, 0.5e-9], [-0.3e-9, 0.0, 2e-9]];
                let torque = [[1e-13, 0.0, 0.0], [0.0, -2e-13, 1e-13]];
                let info = dlm
                    .step(&mesh, &mut bodies, &force, &torque, &mut u, &p)
                    .unwrap();
                assert!(info.iterations > 0);
                let mut bits: Vec<u64> = u.iter().flatten().map(|v| v.to_bits()).collect();
                for b in &bodies {
                    bits.extend(b.velocity.iter().chain(&b.omega).map(|v| v.to_bits()));
                }
                (bits, info.iterations)
            })
        };
        let (a, ia) = on(1);
        let (b, ib) = on(3);
        assert_eq!(ia, ib);
        assert!(a == b, "the DLM step differs between one and three threads");
    }

    /// `n` spheres of radii 0.5-1 at seeded positions in a box of side `l` (overlaps allowed).
    fn random_spheres(n: usize, l: f64, seed: u64) -> Vec<RigidBody> {
        let mut i = seed as usize * 1_000_003;
        let mut next = || {
            i += 1;
            0.5 * (crate::linalg::pseudo_random(i) + 1.0)
        };
        (0..n)
            .map(|_| {
                let c = [l * next(), l * next(), 0.3 * l * next()];
                let mut b = RigidBody::new(c, 0.5 + 0.5 * next(), 1000.0 + 100.0 * next());
                b.velocity = [next() - 0.5, next() - 0.5, next() - 0.5];
                b
            })
            .collect()
    }

    #[test]
    fn the_pair_search_finds_every_close_pair_and_the_smallest_gap_of_a_thousand_spheres() {
        // Against every pair, looked at one by one.
        let bodies = random_spheres(1000, 60.0, 7);
        let mut search = PairSearch::default();
        for reach in [0.0, 0.3, 2.0] {
            let mut brute = Vec::new();
            let mut min_gap = f64::INFINITY;
            for i in 0..bodies.len() {
                for j in i + 1..bodies.len() {
                    let g = norm(sub(bodies[i].center, bodies[j].center))
                        - bodies[i].radius
                        - bodies[j].radius;
                    min_gap = min_gap.min(g);
                    if g < reach {
                        brute.push((i as u32, j as u32));
                    }
                }
            }
            let mut best = f64::INFINITY;
            let found = search.within(&bodies, reach, Some(&mut best)).to_vec();
            assert_eq!(found, brute, "reach {reach}");
            assert_eq!(best, min_gap);
            assert_eq!(search.within(&bodies, reach, None), &brute[..]);
        }
        // Spread along y rather than x, and far apart (the smallest gap is still exact).
        let far: Vec<RigidBody> = (0..200)
            .map(|i| {
                RigidBody::new(
                    [1.0, 10.0 * i as f64 + 0.01 * (i % 7) as f64, 1.0],
                    1.0,
                    1e3,
                )
            })
            .collect();
        let mut best = f64::INFINITY;
        assert!(search.within(&far, 0.5, Some(&mut best)).is_empty());
        assert!((best - 8.0).abs() < 0.07, "{best}");
    }

    #[test]
    fn the_barrier_on_a_thousand_spheres_equals_the_sum_over_every_pair() {
        // The barrier summed over every pair (i < j in order, then the walls of i), as
        // written out here, bit for bit.
        let l = 60.0;
        let bodies = random_spheres(1000, l, 11);
        let size = [l, l, 0.3 * l];
        let b = Barrier {
            range: 0.4,
            factor: 4.0,
            viscosity: 1e-3,
            open: None,
        };
        let drive: Vec<[f64; 3]> = (0..bodies.len())
            .map(|i| [1.0 + (i % 5) as f64, -0.5, 0.25 * (i % 3) as f64])
            .collect();
        let mut f = drive.clone();
        let info = b.apply(
            &bodies,
            size,
            &mut f,
            &mut Vec::new(),
            &mut PairSearch::default(),
        );
        let n = bodies.len();
        let mut add_f = vec![[0.0; 3]; n];
        let mut active = 0;
        let mut min_gap = f64::INFINITY;
        let pi = std::f64::consts::PI;
        for i in 0..n {
            for j in i + 1..n {
                let d = sub(bodies[i].center, bodies[j].center);
                let dist = norm(d);
                let gap = dist - bodies[i].radius - bodies[j].radius;
                min_gap = min_gap.min(gap);
                if gap >= b.range || dist == 0.0 {
                    continue;
                }
                let e = scale(1.0 / dist, d);
                let approach = -vec3::dot(sub(bodies[i].velocity, bodies[j].velocity), e).min(0.0);
                let a = bodies[i].radius.min(bodies[j].radius);
                let k = b.factor
                    * norm(drive[i])
                        .max(norm(drive[j]))
                        .max(6.0 * pi * b.viscosity * a * approach);
                let mag = k * ((b.range - gap.max(0.0)) / b.range).powi(2);
                add_f[i] = add(add_f[i], scale(mag, e));
                add_f[j] = sub(add_f[j], scale(mag, e));
                active += 1;
            }
            for k in 0..3 {
                for (upper, wall) in [(false, 0.0), (true, size[k])] {
                    let p = &bodies[i];
                    let gap = if upper {
                        wall - p.center[k] - p.radius
                    } else {
                        p.center[k] - p.radius - wall
                    };
                    min_gap = min_gap.min(gap);
                    if gap >= b.range {
                        continue;
                    }
                    let sign = if upper { -1.0 } else { 1.0 };
                    let approach = (-sign * p.velocity[k]).max(0.0);
                    let kk =
                        b.factor * norm(drive[i]).max(6.0 * pi * b.viscosity * p.radius * approach);
                    add_f[i][k] += sign * kk * ((b.range - gap.max(0.0)) / b.range).powi(2);
                    active += 1;
                }
            }
        }
        assert!(active > 100, "{active}");
        assert_eq!(info.active, active);
        assert_eq!(info.min_gap, min_gap);
        for i in 0..n {
            assert_eq!(f[i], add(drive[i], add_f[i]), "particle {i}");
        }
    }

    #[test]
    fn the_dlm_step_splits_into_the_clusters_of_particles_that_share_nodes() {
        // Particles 0 and 2 a fifth of a cell apart share nodes, particle 1 is alone: the
        // step with all three gives each cluster the motion of the step with that cluster
        // alone (the same solves, up to the multiplier CG's tolerance in the part that spans
        // both clusters), and the constraint holds.
        let (mesh, _, p) = setup(12);
        let h = 1e-3 / 12.0;
        let mk = |x: [f64; 3], rho: f64| RigidBody::new(x, 1.6 * h, rho);
        let all = [
            mk([0.35e-3, 0.5e-3, 0.5e-3], 1100.0),
            mk([0.8e-3, 0.8e-3, 0.2e-3], 1300.0),
            mk([0.35e-3 + 3.4 * h, 0.5e-3, 0.52e-3], 900.0),
        ];
        let u0 = field(&mesh, |x| {
            [
                x[1] * 1e-3 - x[2] * 2e-3,
                0.3e-6 + x[0] * 1e-3,
                x[0] * x[1] * 5.0,
            ]
        });
        let force = [
            [1e-12, 0.0, -2e-12],
            [0.0, 3e-12, 0.0],
            [-1e-12, 1e-12, 0.0],
        ];
        let torque = [[0.0, 1e-17, 0.0], [2e-17, 0.0, 0.0], [0.0, 0.0, -1e-17]];
        let run = |which: &[usize]| {
            let mut dlm = Dlm::new(&mesh);
            let mut bodies: Vec<RigidBody> = which.iter().map(|&i| all[i].clone()).collect();
            let f: Vec<[f64; 3]> = which.iter().map(|&i| force[i]).collect();
            let t: Vec<[f64; 3]> = which.iter().map(|&i| torque[i]).collect();
            let mut u = u0.clone();
            let info = dlm.step(&mesh, &mut bodies, &f, &t, &mut u, &p).unwrap();
            (bodies, info, dlm.clusters.len())
        };
        let (whole, info, clusters) = run(&[0, 1, 2]);
        assert_eq!(clusters, 2);
        assert!(info.constraint < 1e-9 * 1e-3, "{info:?}");
        let (pair, _, c2) = run(&[0, 2]);
        let (alone, _, c1) = run(&[1]);
        assert_eq!((c2, c1), (1, 1));
        let close = |a: &RigidBody, b: &RigidBody| {
            let scale_u = norm(b.velocity).max(1e-9);
            let scale_w = norm(b.omega).max(1e-9);
            norm(sub(a.velocity, b.velocity)) < 1e-8 * scale_u
                && norm(sub(a.omega, b.omega)) < 1e-8 * scale_w
        };
        assert!(close(&whole[0], &pair[0]), "{:?} {:?}", whole[0], pair[0]);
        assert!(close(&whole[2], &pair[1]), "{:?} {:?}", whole[2], pair[1]);
        assert!(close(&whole[1], &alone[0]), "{:?} {:?}", whole[1], alone[0]);
    }

    #[test]
    fn a_large_cluster_iteratively_moves_as_the_directly_solved_one() {
        // Six particles in a chain, neighbours a fifth of a cell apart (one cluster), with
        // different densities, forces and torques: MINRES on the saddle point and CG on the
        // rigid-body system give the motion of the formed and factorised system, to the
        // tolerances.
        let (mesh, _, p) = setup(16);
        let h = 1e-3 / 16.0;
        let a = 1.2 * h;
        let bodies0: Vec<RigidBody> = (0..6)
            .map(|i| {
                let x = [
                    0.09e-3 + i as f64 * (2.0 * a + 0.2 * h),
                    0.5e-3,
                    0.5e-3 + 0.1 * h * (i % 2) as f64,
                ];
                let mut b = RigidBody::new(x, a, 1000.0 + 150.0 * i as f64);
                b.velocity = [1e-6 * i as f64, 0.0, -2e-6];
                b
            })
            .collect();
        let u0 = field(&mesh, |x| {
            [x[2] * 2e-3, 0.3e-6 - x[0] * 1e-3, x[0] * x[1] * 5.0]
        });
        let force: Vec<[f64; 3]> = (0..6).map(|i| [1e-12 * i as f64, -1e-12, 2e-12]).collect();
        let torque: Vec<[f64; 3]> = (0..6).map(|i| [0.0, 1e-17 * (i % 3) as f64, 0.0]).collect();
        let run = |direct_max: usize, dense_max: usize| {
            let mut dlm = Dlm::new(&mesh);
            dlm.direct_max = direct_max;
            dlm.cluster_cg.pb.dense_max = dense_max;
            let mut bodies = bodies0.clone();
            let mut u = u0.clone();
            let info = dlm
                .step(&mesh, &mut bodies, &force, &torque, &mut u, &p)
                .unwrap();
            assert_eq!(dlm.clusters.len(), 1);
            (bodies, u, info)
        };
        let (direct, ud, _) = run(100, DENSE_POINTS_MAX);
        // MINRES on the saddle point (each particle's block of Q factorised), and CG on the
        // rigid-body system with the unpreconditioned inner solves of particles above the
        // dense limit.
        for dense_max in [DENSE_POINTS_MAX, 0] {
            let (iterative, ui, info) = run(0, dense_max);
            assert!(info.constraint < 1e-9 * 1e-3, "{info:?}");
            let umax = direct.iter().map(|b| norm(b.velocity)).fold(0.0, f64::max);
            let wmax = direct.iter().map(|b| norm(b.omega)).fold(0.0, f64::max);
            for (d, i) in direct.iter().zip(&iterative) {
                assert!(
                    norm(sub(d.velocity, i.velocity)) < 1e-8 * umax,
                    "{d:?} {i:?}"
                );
                assert!(norm(sub(d.omega, i.omega)) < 1e-8 * wmax, "{d:?} {i:?}");
            }
            let scale_u = ud[0].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let du = ud[0]
                .iter()
                .zip(&ui[0])
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(du < 1e-8 * scale_u, "{du} of {scale_u}");
        }
    }

    #[test]
    fn the_packed_cholesky_solves_an_spd_system() {
        // A = G G^T + n I for a pseudo-random G: the solve's residual to rounding, and the
        // factor's product L L^T back to A.
        let n = 37;
        let g: Vec<f64> = (0..n * n)
            .map(|i| crate::linalg::pseudo_random(i + 11))
            .collect();
        let a = |i: usize, j: usize| {
            (0..n).map(|k| g[i * n + k] * g[j * n + k]).sum::<f64>()
                + if i == j { n as f64 } else { 0.0 }
        };
        let mut l = vec![0.0; n * (n + 1) / 2];
        for i in 0..n {
            for j in 0..=i {
                l[i * (i + 1) / 2 + j] = a(i, j);
            }
        }
        cholesky_packed(&mut l, n);
        for i in 0..n {
            for j in 0..=i {
                let llt: f64 = (0..=j)
                    .map(|k| l[i * (i + 1) / 2 + k] * l[j * (j + 1) / 2 + k])
                    .sum();
                assert!((llt - a(i, j)).abs() < 1e-12 * a(i, i), "{i} {j}");
            }
        }
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).cos()).collect();
        let mut x = b.clone();
        solve_packed(&l, &mut x);
        for i in 0..n {
            let ax: f64 = (0..n).map(|j| a(i, j) * x[j]).sum();
            assert!(
                (ax - b[i]).abs() < 1e-12 * n as f64,
                "row {i}: {ax} vs {}",
                b[i]
            );
        }
        // The explicit inverse from the factor, applied to three vectors at once: A times
        // each result is its vector again.
        let mut inv = vec![0.0; l.len()];
        inverse_packed(&l, &mut inv, n);
        let bs: Vec<Vec<f64>> = (0..3)
            .map(|c| (0..n).map(|i| (i as f64 * 0.7 + c as f64).cos()).collect())
            .collect();
        let mut zs = vec![vec![0.0; n]; 3];
        let [z0, z1, z2] = &mut zs[..] else {
            unreachable!()
        };
        sym_packed_apply3(&inv, [&bs[0], &bs[1], &bs[2]], [z0, z1, z2]);
        for c in 0..3 {
            for i in 0..n {
                let az: f64 = (0..n).map(|j| a(i, j) * zs[c][j]).sum();
                assert!((az - bs[c][i]).abs() < 1e-12 * n as f64, "{c} {i}: {az}");
            }
        }
    }

    #[test]
    fn the_barrier_pushes_apart_along_the_line_of_centres() {
        let b = Barrier {
            range: 0.1,
            factor: 4.0,
            viscosity: 1e-3,
            open: None,
        };
        let bodies = vec![
            RigidBody::new([1.0, 1.0, 1.0], 0.3, 1000.0),
            RigidBody::new([1.65, 1.0, 1.0], 0.3, 1000.0),
        ];
        let mut f = vec![[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]];
        let info = b.apply(
            &bodies,
            [3.0; 3],
            &mut f,
            &mut Vec::new(),
            &mut PairSearch::default(),
        );
        assert_eq!(info.active, 1);
        // gap 0.05 = half the range: barrier 4 * 1 * 0.25 = 1, balancing the push.
        assert!(
            (f[0][0] - 0.0).abs() < 1e-12 && (f[1][0] - 0.0).abs() < 1e-12,
            "{f:?}"
        );
        assert!((info.min_gap - 0.05).abs() < 1e-12);
        // Wall: a sphere 0.05 from z- with a downward push of 2 is balanced.
        let bodies = vec![RigidBody::new([1.0, 1.0, 0.35], 0.3, 1000.0)];
        let mut f = vec![[0.0, 0.0, -2.0]];
        b.apply(
            &bodies,
            [3.0; 3],
            &mut f,
            &mut Vec::new(),
            &mut PairSearch::default(),
        );
        assert!(f[0][2].abs() < 1e-12, "{f:?}");
    }

    #[test]
    fn hard_contacts_are_resolved_without_overlap() {
        let mut bodies = vec![
            RigidBody::new([0.5, 0.5, 0.5], 0.2, 1000.0),
            RigidBody::new([0.85, 0.5, 0.5], 0.2, 1000.0),
        ];
        bodies[0].velocity = [1.0, 0.0, -4.0];
        let old = vec![[1.0, 0.0, -4.0], [0.0; 3]];
        let hard = advance_positions(
            &mut bodies,
            &old,
            0.1,
            [2.0; 3],
            None,
            &mut PairSearch::default(),
        );
        assert!(hard >= 2);
        let d = norm(sub(bodies[0].center, bodies[1].center));
        assert!(d >= 0.4 - 1e-12, "{d}");
        assert!(bodies[0].center[2] >= 0.2 - 1e-12);
        // Momentum of the pair conserved in the pair resolution.
        let p = add(
            scale(1.0, bodies[0].velocity),
            scale(1.0, bodies[1].velocity),
        );
        assert!((p[0] - 1.0).abs() < 1e-12, "{p:?}");
    }

    #[test]
    fn the_rigid_operator_is_symmetric_semidefinite_and_force_free() {
        let (mesh, mut dlm, p) = setup(10);
        let bodies = vec![
            RigidBody::new([0.42e-3, 0.5e-3, 0.47e-3], 0.2e-3, 1000.0),
            RigidBody::new([0.7e-3, 0.6e-3, 0.65e-3], 0.15e-3, 1000.0),
        ];
        dlm.prepare(&mesh, &bodies, &p).unwrap();
        let n = mesh.n_p2();
        let fixed: Vec<bool> = (0..n)
            .map(|i| {
                let q = mesh.p2_coords(i);
                let d = mesh.p2_dims();
                (0..3).any(|k| q[k] == 0 || q[k] == d[k] - 1)
            })
            .collect();
        let mut op = RigidOperator::default();
        op.rebuild(&dlm, &bodies, |g| fixed[g], p.rho_l, p.dt, 100.0);
        let rnd = |seed: u64| -> Vec<f64> {
            let mut lcg = crate::linalg::Lcg::new(seed);
            (0..3 * n)
                .map(|i| {
                    let u = lcg.uniform();
                    if fixed[i % n] {
                        0.0
                    } else {
                        u - 0.5
                    }
                })
                .collect()
        };
        let (x, y) = (rnd(1), rnd(2));
        let mut ax = vec![0.0; 3 * n];
        let mut ay = vec![0.0; 3 * n];
        op.apply_add(&x, &mut ax);
        op.apply_add(&y, &mut ay);
        let xay = crate::linalg::dot(&x, &ay);
        let yax = crate::linalg::dot(&y, &ax);
        assert!(
            (xay - yax).abs() <= 1e-12 * xay.abs().max(yax.abs()),
            "{xay} {yax}"
        );
        assert!(crate::linalg::dot(&x, &ax) > 0.0);
        // A rigid motion of each particle's points (one rigid field over the whole box) is
        // not penalised: neutral particles, so the operator vanishes on it.
        let (u0, w0) = ([1e-3, 2e-3, -1e-3], [3.0, -1.0, 2.0]);
        let mut rig = vec![0.0; 3 * n];
        for i in 0..n {
            let v = add(u0, cross(w0, mesh.p2_point(i)));
            for c in 0..3 {
                rig[c * n + i] = v[c];
            }
        }
        let mut ar = vec![0.0; 3 * n];
        op.apply_add(&rig, &mut ar);
        let scale = ax.iter().fold(0.0f64, |m, v| m.max(v.abs())) * 1e-2;
        let worst = ar.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        assert!(worst <= 1e-9 * scale, "{worst} vs {scale}");
        // The penalty exerts no net force: sum over the nodes of A_pen x per component.
        for c in 0..3 {
            let s: f64 = ax[c * n..(c + 1) * n].iter().sum();
            let m = ax[c * n..(c + 1) * n]
                .iter()
                .fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(s.abs() <= 1e-10 * m, "net force {s} (max entry {m})");
        }
        // The spread applied force and torque have exactly the given net force and torque.
        let applied = vec![
            ([1e-9, -2e-9, 3e-9], [1e-13, 2e-13, -1e-13]),
            ([0.0; 3], [0.0; 3]),
        ];
        let mut f = [vec![0.0; n], vec![0.0; n], vec![0.0; n]];
        op.rhs_add(&bodies, &applied, &mut f);
        let mut net = [0.0; 3];
        let mut tq = [0.0; 3];
        for i in 0..n {
            let v = [f[0][i], f[1][i], f[2][i]];
            net = add(net, v);
            tq = add(tq, cross(mesh.p2_point(i), v));
        }
        let want_t = add(applied[0].1, cross(bodies[0].center, applied[0].0));
        for c in 0..3 {
            assert!((net[c] - applied[0].0[c]).abs() < 1e-21, "{net:?}");
            assert!((tq[c] - want_t[c]).abs() < 1e-24, "{tq:?} vs {want_t:?}");
        }
    }
}
