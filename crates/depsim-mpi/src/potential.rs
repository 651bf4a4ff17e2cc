//! The electric potential solved on MPI ranks, each holding only its slab ([`crate::slab`]):
//! its local mesh, its rows of the matrix and its part of every vector.
//!
//! Each rank assembles its local mesh (owned cells plus the ghost cells below) with the
//! library's assembly ([`depsim::electrostatics::assemble_system`]): the owned rows are the
//! global matrix's rows, the ghost columns those of the neighbours' nodes. The solve is CG on
//! the owned rows: before each product the ghost values come from the neighbours (the halo
//! exchange on the Cartesian communicator), the inner products are sums over the owned nodes
//! in fixed blocks and then one `MPI_Allreduce` (two numbers at a time where CG needs two).
//! The preconditioner on one rank is the library's multigrid V-cycle, the serial solver's
//! exactly. On more it is two-level: the block-Jacobi V-cycle `B` (each rank the multigrid of
//! the block of its owned nodes: the matrix on its own cells with the ghost plane above held
//! fixed) balanced with a coarse correction `Q = P A_c^{-1} P^T` on a global grid of every
//! `f`-th grid line ([`crate::coarse`], at most [`POTENTIAL_COARSE_MAX_VERTICES`] vertices;
//! `A_c` assembled once from every rank's rows, dense and factored on each rank up to
//! [`COARSE_MAX_VERTICES`], above that sparse and factored on rank 0): `Q r + (I - Q A) B (I -
//! A Q) r`. The blocks alone lose the coupling across the cuts (6 -> 40 -> 60 iterations on 1 /
//! 2 / 4 ranks for the cage at 64x32x64); with the coarse grid of every 8th line (405 vertices)
//! 6 -> 21 -> 24 -> 26 on 1 / 2 / 4 / 8, of every 2nd line (18,513) 6 -> 10 -> 13 -> 13, for
//! three products with A an iteration instead of one.

use crate::coarse::{CoarseGrid, Interpolation};
use crate::slab::{Halo, Slab};
use depsim::assembly::Dirichlet;
use depsim::electrostatics::{
    assemble_system, build_multigrid, electrode_dirichlet, needs_complex, particle_free_parts,
    scenario_electrodes, scenario_mesh, scenario_spheres, ParticleAssembly, PotentialOptions,
};
use depsim::fem::Sphere;
use depsim::linalg::cg::Preconditioner;
use depsim::linalg::{Csr, Multigrid, SparseLlt};
use depsim::mesh::Mesh;
use depsim::scenario::Scenario;
use faer::linalg::solvers::{Llt, Solve};
use mpi::collective::SystemOperation;
use mpi::datatype::PartitionMut;
use mpi::point_to_point::send_receive_into_with_tags;
use mpi::topology::{CartesianCommunicator, Rank};
use mpi::traits::*;
use std::ops::Range;
use std::time::Instant;

/// The communicator of the slabs: a one-dimensional Cartesian communicator along the slab
/// axis, the neighbours below and above, and the bytes this rank sent.
pub struct SlabComm {
    /// The Cartesian communicator (rank order = slab order).
    pub cart: CartesianCommunicator,
    down: Option<Rank>,
    up: Option<Rank>,
    /// Bytes this rank sent in halo exchanges (the payload).
    pub halo_bytes: u64,
    /// Bytes this rank contributed to all-reductions (the payload: 8 per number reduced; what
    /// the MPI library moves for it depends on its algorithm, about twice that for a ring or
    /// tree).
    pub reduce_bytes: u64,
    /// Halo exchanges done.
    pub exchanges: u64,
    /// All-reductions done.
    pub reductions: u64,
    /// Seconds in halo exchanges (with the waits for the neighbours).
    pub halo_seconds: f64,
    /// Seconds in all-reductions (with the waits for the slowest rank).
    pub reduce_seconds: f64,
}

impl SlabComm {
    /// The Cartesian communicator over all ranks of `world`, in a line.
    pub fn new<C: Communicator>(world: &C) -> SlabComm {
        let p = world.size();
        let cart = world
            .create_cartesian_communicator(&[p], &[false], false)
            .expect("every rank is in the Cartesian communicator");
        let (down, up) = cart.shift(0, 1);
        SlabComm {
            cart,
            down,
            up,
            halo_bytes: 0,
            reduce_bytes: 0,
            exchanges: 0,
            reductions: 0,
            halo_seconds: 0.0,
            reduce_seconds: 0.0,
        }
    }

    /// This rank and the number of ranks.
    pub fn rank_size(&self) -> (usize, usize) {
        (self.cart.rank() as usize, self.cart.size() as usize)
    }

    /// Sum `v` over all ranks, element by element (in rank order on every rank: the MPI
    /// library's reduction is deterministic for a fixed rank count).
    pub fn sum(&mut self, v: &mut [f64]) {
        let t = Instant::now();
        let local = v.to_vec();
        self.cart
            .all_reduce_into(&local[..], v, SystemOperation::sum());
        self.reduce_bytes += 8 * v.len() as u64;
        self.reductions += 1;
        self.reduce_seconds += t.elapsed().as_secs_f64();
    }

    /// Rank 0's `v` on every rank (the same length on all).
    pub fn broadcast(&mut self, v: &mut [f64]) {
        let t = Instant::now();
        self.cart.process_at_rank(0).broadcast_into(v);
        self.reduce_bytes += 8 * v.len() as u64;
        self.reductions += 1;
        self.reduce_seconds += t.elapsed().as_secs_f64();
    }

    /// Every rank's `v` (lengths may differ), concatenated in rank order on every rank, and
    /// where this rank's part starts in it.
    pub fn all_gather(&mut self, v: &[f64]) -> (Vec<f64>, usize) {
        let t = Instant::now();
        let (rank, size) = self.rank_size();
        let mut counts = vec![0i32; size];
        self.cart
            .all_gather_into(&(v.len() as i32), &mut counts[..]);
        let displs = displacements(&counts, 1);
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let mut all = vec![0.0; total];
        self.cart.all_gather_varcount_into(
            v,
            &mut PartitionMut::new(&mut all[..], &counts[..], &displs[..]),
        );
        self.reduce_bytes += 8 * v.len() as u64 + 4;
        self.reductions += 2;
        self.reduce_seconds += t.elapsed().as_secs_f64();
        (all, displs[rank] as usize)
    }

    /// `v` summed over the ranks on this rank's machine (those sharing its memory), element
    /// by element, and how many they are.
    pub fn machine_sum(&mut self, v: &[f64]) -> (Vec<f64>, usize) {
        let machine = self.cart.split_shared(self.cart.rank());
        let local: Vec<f64> = v.iter().copied().chain([1.0]).collect();
        let mut out = vec![0.0; local.len()];
        machine.all_reduce_into(&local[..], &mut out[..], SystemOperation::sum());
        self.reduce_bytes += 8 * local.len() as u64;
        self.reductions += 1;
        let ranks = out.pop().expect("the count") as usize;
        (out, ranks)
    }

    /// The largest of `v` over all ranks.
    pub fn max(&mut self, v: f64) -> f64 {
        let mut out = 0.0;
        self.cart
            .all_reduce_into(&v, &mut out, SystemOperation::max());
        self.reduce_bytes += 8;
        self.reductions += 1;
        out
    }

    /// The ghost values of `x` from the neighbours: first upwards (each rank's two top owned
    /// planes to the rank above), then downwards (the first owned plane to the rank below).
    pub fn exchange(&mut self, halo: &Halo, x: &mut [f64], buf: &mut HaloBuffers) {
        let t = Instant::now();
        self.shift(
            &halo.send_up,
            &halo.recv_down,
            self.up,
            self.down,
            x,
            buf,
            1,
        );
        self.shift(
            &halo.send_down,
            &halo.recv_up,
            self.down,
            self.up,
            x,
            buf,
            2,
        );
        self.exchanges += 1;
        self.halo_seconds += t.elapsed().as_secs_f64();
    }

    #[allow(clippy::too_many_arguments)]
    fn shift(
        &mut self,
        send: &[usize],
        recv: &[usize],
        to: Option<Rank>,
        from: Option<Rank>,
        x: &mut [f64],
        buf: &mut HaloBuffers,
        tag: i32,
    ) {
        buf.send.clear();
        buf.send.extend(send.iter().map(|&i| x[i]));
        buf.recv.resize(recv.len(), 0.0);
        match (to, from) {
            (Some(t), Some(f)) => {
                send_receive_into_with_tags(
                    &buf.send[..],
                    &self.cart.process_at_rank(t),
                    tag,
                    &mut buf.recv[..],
                    &self.cart.process_at_rank(f),
                    tag,
                );
            }
            (Some(t), None) => self
                .cart
                .process_at_rank(t)
                .send_with_tag(&buf.send[..], tag),
            (None, Some(f)) => {
                self.cart
                    .process_at_rank(f)
                    .receive_into_with_tag(&mut buf.recv[..], tag);
            }
            (None, None) => {}
        }
        if to.is_some() {
            self.halo_bytes += 8 * send.len() as u64;
        }
        if from.is_some() {
            for (&i, &v) in recv.iter().zip(&buf.recv) {
                x[i] = v;
            }
        }
    }
}

/// Each rank's `(index, value)` pairs gathered on rank 0, in rank order (`None` on the other
/// ranks): the owned entries of a distributed vector with their global indices.
pub fn gather_on_root(comm: &SlabComm, idx: &[u64], val: &[f64]) -> Option<(Vec<u64>, Vec<f64>)> {
    gather_rows_on_root(comm, idx, val, 1)
}

/// As [`gather_on_root`] with `per` values a row: `val` holds `per` values for each index of
/// `idx`, row after row, and so does the gathered vector.
pub fn gather_rows_on_root(
    comm: &SlabComm,
    idx: &[u64],
    val: &[f64],
    per: usize,
) -> Option<(Vec<u64>, Vec<f64>)> {
    assert_eq!(val.len(), per * idx.len(), "per values a row");
    let (rank, size) = comm.rank_size();
    let root = comm.cart.process_at_rank(0);
    let n = idx.len() as i32;
    if rank == 0 {
        let mut counts = vec![0i32; size];
        root.gather_into_root(&n, &mut counts[..]);
        let displs = |k: i32| displacements(&counts, k);
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        let (mut gi, mut gv) = (vec![0u64; total], vec![0.0; per * total]);
        root.gather_varcount_into_root(
            idx,
            &mut PartitionMut::new(&mut gi[..], &counts[..], &displs(1)[..]),
        );
        let counts_v: Vec<i32> = counts.iter().map(|&c| per as i32 * c).collect();
        root.gather_varcount_into_root(
            val,
            &mut PartitionMut::new(&mut gv[..], &counts_v[..], &displs(per as i32)[..]),
        );
        Some((gi, gv))
    } else {
        root.gather_into(&n);
        root.gather_varcount_into(idx);
        root.gather_varcount_into(val);
        None
    }
}

/// Calls `f(column in the block, value)` for each entry of row `l` of `a` that the block of
/// [`block_of`] keeps: columns off the block (`to_block` `u32::MAX`) dropped, the row and
/// columns of `held` (a Dirichlet plane) reduced to the diagonal.
fn block_row(a: &Csr, l: usize, held: &[bool], to_block: &[u32], mut f: impl FnMut(u32, f64)) {
    for (&c, &v) in a.row_cols(l).iter().zip(a.row_vals(l)) {
        let c = c as usize;
        let keep = if held[l] {
            c == l
        } else {
            to_block[c] != u32::MAX && (!held[c] || c == l)
        };
        if keep {
            f(to_block[c], v);
        }
    }
}

/// For each local node its row in the block of the rows `nodes` (`u32::MAX`: none).
fn block_index(n: usize, nodes: &[usize]) -> Vec<u32> {
    let mut to_block = vec![u32::MAX; n];
    for (k, &l) in nodes.iter().enumerate() {
        to_block[l] = k as u32;
    }
    to_block
}

/// Where each rank's part starts in a gathered vector of `k * counts[r]` values from rank `r`.
fn displacements(counts: &[i32], k: i32) -> Vec<i32> {
    counts
        .iter()
        .scan(0, |a, &c| {
            let d = *a;
            *a += k * c;
            Some(d)
        })
        .collect()
}

/// The block of the rows `nodes` (local indices, in the block's order) of `a`: columns off the
/// block dropped, the rows and columns of `held` (a Dirichlet plane) reduced to the diagonal.
pub(crate) fn block_of(a: &Csr, nodes: &[usize], held: &[bool]) -> Csr {
    let to_block = block_index(a.nrows, nodes);
    let nb = nodes.len();
    let mut block = Csr {
        nrows: nb,
        ncols: nb,
        row_ptr: Vec::with_capacity(nb + 1),
        col_idx: Vec::new(),
        vals: Vec::new(),
    };
    block.row_ptr.push(0);
    for &l in nodes {
        block_row(a, l, held, &to_block, |c, v| {
            block.col_idx.push(c);
            block.vals.push(v);
        });
        block.row_ptr.push(block.col_idx.len());
    }
    block
}

/// The coarse correction of the potential's preconditioner from the owned rows of `a` on
/// `slab` (`fixed`: the local Dirichlet nodes), its factor of the form `form`: the coarse grid
/// of at most [`POTENTIAL_COARSE_MAX_VERTICES`] vertices of the global mesh's `cells`.
fn potential_coarse(
    a: &Csr,
    slab: &Slab,
    cells: [usize; 3],
    fixed: &[bool],
    form: CoarseForm,
    comm: &mut SlabComm,
) -> Result<Coarse, String> {
    let grid = CoarseGrid::at_most(cells, POTENTIAL_COARSE_MAX_VERTICES);
    let rows = grid.interpolation(slab, fixed.to_vec());
    Coarse::new(
        a,
        &slab.owned_runs(),
        rows,
        grid.vertices(),
        |i| i,
        form,
        comm,
    )
}

/// Scratch of the halo exchange.
#[derive(Default)]
pub struct HaloBuffers {
    send: Vec<f64>,
    recv: Vec<f64>,
}

/// What a distributed solve did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SolveInfo {
    /// CG iterations.
    pub iterations: usize,
    /// The final true relative residual `||b - A phi|| / ||b_free||`.
    pub residual: f64,
    /// Seconds of the solve on this rank (set-up not included).
    pub seconds: f64,
}

/// The sum of `a[i] b[i]` over the owned runs, in fixed blocks of 1024 summed in order (the
/// same bits for any thread count).
pub(crate) fn owned_dot(runs: &[Range<usize>], a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for r in runs {
        for (x, y) in a[r.clone()].chunks(1024).zip(b[r.clone()].chunks(1024)) {
            s += x.iter().zip(y).map(|(u, v)| u * v).sum::<f64>();
        }
    }
    s
}

/// The most vertices of a coarse grid whose matrix is dense (`coarse::CoarseGrid::at_most`; the
/// Stokes step's pressure grid): it is summed over the ranks once (8 n^2 bytes) and factored
/// on every rank. Larger grids are sparse and factored on rank 0 ([`Coarse::new`]).
pub const COARSE_MAX_VERTICES: usize = 1000;

/// The most vertices of the potential's coarse grid. The cage at 64x32x64 cells on 2 / 4 / 8
/// ranks takes 21 / 24 / 26 CG iterations with 405 vertices (every 8th line), 14 / 18 / 18
/// with 2601 (every 4th) and 10 / 13 / 13 with 18,513 (every 2nd: a factor of 100 MB on rank 0,
/// 0.1-0.8 s more set-up, a solve faster on a quiet machine; docs/SCALING.md). The 4 mm channel of docs/SCALING.md's model (1024 x 128 x
/// 96 cells) gets every 8th line, 28,509 vertices: two coarse cells a slab on 64 ranks.
pub const POTENTIAL_COARSE_MAX_VERTICES: usize = 30_000;

/// What [`DistributedPotential::coarse_grid`] reports.
#[derive(Clone, Debug, serde::Serialize)]
pub struct CoarseInfo {
    /// Coarse vertices.
    pub vertices: usize,
    /// Where and how the coarse matrix is factored.
    pub form: &'static str,
    /// Stored entries of the factor on this rank.
    pub factor_entries: usize,
}

/// The factor of the coarse matrix.
enum CoarseFactor {
    /// Dense, the same on every rank (at most [`COARSE_MAX_VERTICES`] vertices).
    Dense(Llt<f64>),
    /// Sparse, on rank 0 alone (`None` on the others), with a right-hand side's buffer.
    Sparse(Option<Box<SparseLlt>>, Vec<f64>),
}

/// Which coarse matrix [`Coarse::new`] factors, and how.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum CoarseForm {
    /// Dense up to [`COARSE_MAX_VERTICES`] vertices, sparse above.
    Auto,
    /// Dense.
    Dense,
    /// Sparse (rank 0's factor).
    Sparse,
    /// `A` has the constants as its kernel (dense only).
    Singular,
}

/// The coarse correction of a two-level preconditioner: the interpolation at the local
/// nodes, the Cholesky factor of the coarse matrix `P^T A P` and a coarse vector. `node` maps
/// a row (and column) of `A` to its node of the interpolation (the identity for P2 vectors; a
/// P1 vertex's P2 node for pressures).
pub(crate) struct Coarse {
    rows: Interpolation,
    factor: CoarseFactor,
    v: Vec<f64>,
    /// Stored entries of the factor (on the rank that holds it).
    factor_entries: usize,
}

/// Calls `f(c1, c2, value)` for every entry of `P_i^T (A P)_i`, the part of `P^T A P` of each
/// owned row `i` of `a`.
fn galerkin_rows(
    a: &Csr,
    runs: &[Range<usize>],
    rows: &Interpolation,
    node: impl Fn(usize) -> usize,
    mut f: impl FnMut(usize, usize, f64),
) {
    let mut ap: Vec<(usize, f64)> = Vec::with_capacity(64);
    for run in runs {
        for i in run.clone() {
            ap.clear();
            for (&j, &v) in a.row_cols(i).iter().zip(a.row_vals(i)) {
                rows.row(node(j as usize), |c, w| {
                    match ap.iter_mut().find(|e| e.0 == c) {
                        Some(e) => e.1 += v * w,
                        None => ap.push((c, v * w)),
                    }
                });
            }
            rows.row(node(i), |c1, w1| {
                for &(c2, t) in &ap {
                    f(c1, c2, w1 * t);
                }
            });
        }
    }
}

impl Coarse {
    /// The coarse matrix from each rank's owned rows of `a`, summed over the ranks, and its
    /// factor. A coarse vertex that no free node reaches gets a unit diagonal (its correction
    /// is zero). [`CoarseForm::Singular`]: `A` has the constants as its kernel (a Neumann
    /// Laplacian), and so has `P^T A P` (P reproduces the constants): the coarse matrix is then
    /// factored with `d 1 1^T / n` added (`d` its mean diagonal), which leaves its solutions for
    /// right-hand sides of zero sum as they are, up to a constant (dense grids only).
    ///
    /// [`CoarseForm::Auto`]: up to [`COARSE_MAX_VERTICES`] vertices the matrix is dense, summed
    /// over the ranks and factored on every rank. Above, each rank sums its part in a sparse
    /// map, rank 0 gathers
    /// the parts (in rank order, so the sums do not depend on timing), factors the sparse
    /// matrix (faer's Cholesky, as the serial V-cycle's coarsest level) and solves the coarse
    /// systems, whose solutions it broadcasts: the coarse grid can then follow the mesh (its
    /// matrix 27 entries a vertex, not n^2) at the price of one broadcast an application.
    pub(crate) fn new(
        a: &Csr,
        runs: &[Range<usize>],
        rows: Interpolation,
        n: usize,
        node: impl Fn(usize) -> usize,
        form: CoarseForm,
        comm: &mut SlabComm,
    ) -> Result<Coarse, String> {
        let singular = form == CoarseForm::Singular;
        let sparse = match form {
            CoarseForm::Sparse => true,
            CoarseForm::Dense | CoarseForm::Singular => false,
            CoarseForm::Auto => n > COARSE_MAX_VERTICES,
        };
        if singular && n > COARSE_MAX_VERTICES {
            return Err(format!(
                "a singular coarse matrix of {n} vertices: the dense form only (at most \
                 {COARSE_MAX_VERTICES})"
            ));
        }
        if sparse {
            let mut part: std::collections::HashMap<u64, f64> = Default::default();
            galerkin_rows(a, runs, &rows, node, |c1, c2, v| {
                *part.entry((c1 * n + c2) as u64).or_insert(0.0) += v;
            });
            let mut part: Vec<(u64, f64)> = part.into_iter().collect();
            part.sort_unstable_by_key(|e| e.0);
            let (idx, val): (Vec<u64>, Vec<f64>) = part.into_iter().unzip();
            let factored = gather_on_root(comm, &idx, &val).map(|(idx, val)| {
                // Every diagonal present (a zero one, no free node reaching the vertex, becomes 1).
                let mut t: Vec<(usize, usize, f64)> = (0..n).map(|k| (k, k, 0.0)).collect();
                t.extend(
                    idx.iter()
                        .zip(&val)
                        .map(|(&k, &v)| ((k / n as u64) as usize, (k % n as u64) as usize, v)),
                );
                let mut ac = Csr::from_triplets(n, n, &t);
                for k in 0..n {
                    for e in ac.row_ptr[k]..ac.row_ptr[k + 1] {
                        if ac.col_idx[e] as usize == k && ac.vals[e] == 0.0 {
                            ac.vals[e] = 1.0;
                        }
                    }
                }
                SparseLlt::new(&ac)
                    .map(Box::new)
                    .map_err(|e| format!("the coarse matrix: {e}"))
            });
            let mut ok = [match &factored {
                None | Some(Ok(_)) => 1.0,
                Some(Err(_)) => 0.0,
            }];
            comm.broadcast(&mut ok);
            let factor = match factored {
                Some(Err(e)) => return Err(e),
                _ if ok[0] == 0.0 => {
                    return Err("the coarse matrix: its factor failed on rank 0".into())
                }
                f => f.map(|f| f.expect("checked")),
            };
            return Ok(Coarse {
                rows,
                factor_entries: factor.as_ref().map_or(0, |f| f.factor_entries()),
                factor: CoarseFactor::Sparse(factor, vec![0.0; n]),
                v: vec![0.0; n],
            });
        }
        let mut ac = vec![0.0; n * n];
        galerkin_rows(a, runs, &rows, node, |c1, c2, v| ac[c1 * n + c2] += v);
        comm.sum(&mut ac);
        for k in 0..n {
            if ac[k * n + k] == 0.0 {
                ac[k * n + k] = 1.0;
            }
        }
        if singular {
            let d = (0..n).map(|k| ac[k * n + k]).sum::<f64>() / n as f64;
            ac.iter_mut().for_each(|x| *x += d / n as f64);
        }
        let factor = faer::Mat::from_fn(n, n, |i, j| ac[i * n + j])
            .llt(faer::Side::Lower)
            .map_err(|e| format!("the coarse matrix: {e:?}"))?;
        Ok(Coarse {
            rows,
            factor: CoarseFactor::Dense(factor),
            v: vec![0.0; n],
            factor_entries: n * (n + 1) / 2,
        })
    }

    /// `z = P A_c^{-1} P^T r` on the owned rows (the restriction summed over the ranks, the
    /// coarse system solved on every rank, or on rank 0 and broadcast). Returns the seconds
    /// outside the collectives.
    pub(crate) fn apply(
        &mut self,
        comm: &mut SlabComm,
        runs: &[Range<usize>],
        node: impl Fn(usize) -> usize,
        r: &[f64],
        z: &mut [f64],
    ) -> f64 {
        let t = Instant::now();
        let c = &mut self.v;
        c.fill(0.0);
        for run in runs {
            for i in run.clone() {
                self.rows.row(node(i), |k, w| c[k] += w * r[i]);
            }
        }
        let mut seconds = t.elapsed().as_secs_f64();
        comm.sum(c);
        let t = Instant::now();
        match &mut self.factor {
            CoarseFactor::Dense(f) => f.solve_in_place(faer::ColMut::from_slice_mut(c)),
            CoarseFactor::Sparse(f, b) => {
                if let Some(f) = f {
                    b.copy_from_slice(c);
                    f.solve(b, c);
                }
                seconds += t.elapsed().as_secs_f64();
                comm.broadcast(c);
            }
        }
        let t = Instant::now();
        for run in runs {
            for i in run.clone() {
                let mut v = 0.0;
                self.rows.row(node(i), |k, w| v += w * c[k]);
                z[i] = v;
            }
        }
        seconds += t.elapsed().as_secs_f64();
        seconds
    }
}

/// A rank's local mesh and its system: what [`DistributedPotential`] is set up from.
pub(crate) struct LocalSystem {
    pub slab: Slab,
    pub global: Mesh,
    pub mesh: Mesh,
    pub offset: f64,
    /// The matrix with the Dirichlet rows and columns eliminated, its right-hand side, and the
    /// Dirichlet data.
    pub a: Csr,
    pub b: Vec<f64>,
    pub bc: Dirichlet,
}

/// One rank's part of the potential problem.
pub struct DistributedPotential {
    /// The rank's slab.
    pub slab: Slab,
    /// The global mesh's lines (the tensor product; no node data).
    pub global: Mesh,
    /// The local mesh (owned cells plus the ghost cells below), shifted by `offset`.
    pub mesh: Mesh,
    /// Where the local mesh starts along the slab axis (m).
    pub offset: f64,
    a: Csr,
    b: Vec<f64>,
    /// The electrodes' Dirichlet data on the local nodes.
    bc: Dirichlet,
    runs: Vec<Range<usize>>,
    halo: Halo,
    /// The preconditioner: the V-cycle of the owned block, on the owned mesh's numbering.
    mg: Multigrid,
    /// For each node of the owned mesh, its local node; for each local node its row in the
    /// owned block (`u32::MAX`: none), and the plane the block holds fixed.
    block_nodes: Vec<usize>,
    to_block: Vec<u32>,
    held: Vec<bool>,
    /// The coarse correction (more than one rank).
    coarse: Option<Coarse>,
    /// Scratch vectors of the two-level preconditioner.
    scratch: [Vec<f64>; 3],
    block_r: Vec<f64>,
    block_z: Vec<f64>,
    buf: HaloBuffers,
    /// The potential on the local nodes (ghosts current after a solve).
    pub phi: Vec<f64>,
    /// The extra source in `b` on the owned rows ([`DistributedPotential::set_source`]), and
    /// whether any rank has one.
    source: Vec<(usize, f64)>,
    source_anywhere: bool,
    /// The solver's options.
    pub options: PotentialOptions,
    /// The liquid's relative permittivity.
    pub eps_c: f64,
    /// What moves the particles ([`DistributedPotential::for_moving_particles`]).
    moving: Option<Box<Moving>>,
    /// Seconds of this rank's set-up.
    pub setup_seconds: f64,
    /// Seconds of this rank's products with A (owned rows), V-cycles of its block, and coarse
    /// corrections (without their all-reductions).
    pub kernel_seconds: KernelSeconds,
}

/// A rank's rows of a potential in runs of consecutive global nodes (each run's first global
/// node and its values): [`DistributedPotential::owned_phi_runs`].
pub type PhiRuns = Vec<(usize, Vec<f64>)>;

/// An owned row of [`DistributedPotential::owned_system`]: its global node, its (global
/// column, value) pairs and its right-hand side.
pub type OwnedRow = (usize, Vec<(usize, f64)>, f64);

/// What [`DistributedPotential::set_particles`] needs: the local assembly and the particles
/// (device coordinates) as the matrix has them.
struct Moving {
    asm: ParticleAssembly,
    spheres: Vec<Sphere>,
}

/// Seconds of a rank's kernels, summed over its solves.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct KernelSeconds {
    /// Products with A on the owned rows.
    pub matvec: std::cell::Cell<f64>,
    /// V-cycles of the owned block.
    pub vcycle: f64,
    /// The coarse corrections' restriction, solve and interpolation.
    pub coarse: f64,
}

impl DistributedPotential {
    /// Set up this rank's part of the scenario's potential problem (particle-free or with
    /// its dielectric particles, as `depsim field` solves it).
    pub fn for_scenario(
        sc: &Scenario,
        options: PotentialOptions,
        comm: &mut SlabComm,
    ) -> Result<Self, String> {
        Self::new(sc, options, comm, false)
    }

    /// [`DistributedPotential::for_scenario`] with what moving its particles needs kept
    /// ([`DistributedPotential::set_particles`]: the local assembly, about the matrix's size
    /// again).
    pub fn for_moving_particles(
        sc: &Scenario,
        options: PotentialOptions,
        comm: &mut SlabComm,
    ) -> Result<Self, String> {
        Self::new(sc, options, comm, true)
    }

    fn new(
        sc: &Scenario,
        options: PotentialOptions,
        comm: &mut SlabComm,
        movable: bool,
    ) -> Result<Self, String> {
        let t = Instant::now();
        let (rank, size) = comm.rank_size();
        let global = scenario_mesh(sc).map_err(|e| e.to_string())?;
        let electrodes = scenario_electrodes(sc).map_err(|e| e.to_string())?;
        let slab = Slab::new(global.cells(), size, rank)?;
        let mesh = slab.local_mesh(&global);
        let offset = slab.offset(&global);
        let bc = electrode_dirichlet(&mesh, &slab.local_electrodes(offset, &electrodes));
        let fixed_count = {
            let mut n = [bc.fixed.iter().filter(|&&f| f).count() as f64];
            comm.sum(&mut n);
            n[0]
        };
        if fixed_count == 0.0 {
            return Err("electrodes: no mesh node lies on any electrode".into());
        }
        let device_spheres = scenario_spheres(sc);
        let spheres = slab.local_spheres(offset, &device_spheres);
        let eps_c = sc.fluid.permittivity;
        let (a, b, asm) = assemble_system(&mesh, eps_c, &spheres, &bc, &options);
        let moving = movable.then(|| {
            Box::new(Moving {
                asm,
                spheres: device_spheres,
            })
        });
        let local = LocalSystem {
            slab,
            global,
            mesh,
            offset,
            a,
            b,
            bc,
        };
        let mut dp = Self::from_system(local, options, eps_c, comm)?;
        dp.moving = moving;
        dp.setup_seconds = t.elapsed().as_secs_f64();
        Ok(dp)
    }

    /// This rank's part of a potential problem from its local system (`a`, `b` with the
    /// Dirichlet data `bc` eliminated, as `assemble_system` gives them on the local mesh):
    /// the owned block's V-cycle and, on more than one rank, the coarse grid (collective).
    /// `eps_c` is the liquid's relative permittivity the system has.
    pub(crate) fn from_system(
        local: LocalSystem,
        options: PotentialOptions,
        eps_c: f64,
        comm: &mut SlabComm,
    ) -> Result<Self, String> {
        let t = Instant::now();
        let size = comm.rank_size().1;
        let LocalSystem {
            slab,
            global,
            mesh,
            offset,
            a,
            b,
            bc,
        } = local;
        // The owned block on the owned mesh: the rows of its nodes with the columns of the
        // ghosts below dropped; the ghost plane above (not on the last rank) held fixed, its
        // row the diagonal alone, as an electrode's.
        let own_mesh = slab.owned_mesh(&global);
        let block_nodes = slab.owned_mesh_nodes();
        let top = slab.local_planes().len() - 1;
        let ghost_top: Vec<bool> = {
            let mut g = vec![false; mesh.n_p2()];
            if !slab.is_last() {
                for n in slab.plane_nodes(top..top + 1) {
                    g[n] = true;
                }
            }
            g
        };
        let block = block_of(&a, &block_nodes, &ghost_top);
        let nb = block_nodes.len();
        let block_bc = Dirichlet {
            fixed: block_nodes
                .iter()
                .map(|&l| bc.fixed[l] || ghost_top[l])
                .collect(),
            value: vec![0.0; block_nodes.len()],
        };
        let mg = build_multigrid(&own_mesh, block, &block_bc, &options.multigrid)
            .map_err(|e| e.to_string())?;

        let coarse = if size > 1 {
            Some(
                potential_coarse(&a, &slab, global.cells(), &bc.fixed, CoarseForm::Auto, comm)
                    .map_err(|e| format!("potential set-up: {e}"))?,
            )
        } else {
            None
        };

        let phi = (0..mesh.n_p2())
            .map(|i| if bc.fixed[i] { bc.value[i] } else { 0.0 })
            .collect();
        let nl = mesh.n_p2();
        Ok(DistributedPotential {
            runs: slab.owned_runs(),
            halo: slab.halo(),
            slab,
            global,
            mesh,
            offset,
            a,
            b,
            bc,
            mg,
            to_block: block_index(nl, &block_nodes),
            held: ghost_top,
            block_nodes,
            coarse,
            scratch: [(); 3].map(|_| vec![0.0; if size > 1 { nl } else { 0 }]),
            block_r: vec![0.0; nb],
            block_z: vec![0.0; nb],
            buf: HaloBuffers::default(),
            phi,
            source: Vec::new(),
            source_anywhere: false,
            options,
            eps_c,
            moving: None,
            setup_seconds: t.elapsed().as_secs_f64(),
            kernel_seconds: KernelSeconds::default(),
        })
    }

    /// The coarse grid of the preconditioner on more than one rank: its vertices, the form of
    /// its factor and the factor's stored entries on this rank (0 on the ranks without it).
    pub fn coarse_grid(&self) -> Option<CoarseInfo> {
        self.coarse.as_ref().map(|c| CoarseInfo {
            vertices: c.v.len(),
            form: match c.factor {
                CoarseFactor::Dense(_) => "dense, on every rank",
                CoarseFactor::Sparse(..) => "sparse Cholesky on rank 0, broadcast",
            },
            factor_entries: c.factor_entries,
        })
    }

    /// The largest difference, relative to the largest value, between the coarse correction
    /// of a random residual by the coarse grid's factor and by the other form of factor
    /// (sparse on rank 0 against dense on every rank), on this rank's owned nodes; `None` on
    /// one rank (no coarse grid). The factor's coarse matrix is the same in both, so they agree
    /// to rounding (collective; a check of `examples/pd_check.rs`).
    pub fn coarse_forms_differ(&mut self, comm: &mut SlabComm) -> Result<Option<f64>, String> {
        let Some(co) = self.coarse.as_mut() else {
            return Ok(None);
        };
        let n = co.v.len();
        if n > 4 * COARSE_MAX_VERTICES {
            return Err(format!(
                "{n} coarse vertices: too many for the dense form (8 n^2 bytes)"
            ));
        }
        let sparse = matches!(co.factor, CoarseFactor::Sparse(..));
        let form = if sparse {
            CoarseForm::Dense
        } else {
            CoarseForm::Sparse
        };
        let cells = self.global.cells();
        let mut other = potential_coarse(&self.a, &self.slab, cells, &self.bc.fixed, form, comm)?;
        let nl = self.phi.len();
        // A residual that is not smooth: a fixed pseudo-random value at each global node.
        let r: Vec<f64> = (0..nl)
            .map(|l| {
                let g = self.slab.global_node(l) as u64;
                let h = g.wrapping_mul(0x9E37_79B9_7F4A_7C15).rotate_left(17);
                (h % 2001) as f64 / 1000.0 - 1.0
            })
            .collect();
        let (mut z1, mut z2) = (vec![0.0; nl], vec![0.0; nl]);
        co.apply(comm, &self.runs, |i| i, &r, &mut z1);
        other.apply(comm, &self.runs, |i| i, &r, &mut z2);
        let (mut d, mut m) = (0.0f64, 0.0f64);
        for i in self.runs.iter().cloned().flatten() {
            d = d.max((z1[i] - z2[i]).abs());
            m = m.max(z1[i].abs());
        }
        let dm = [comm.max(d), comm.max(m)];
        Ok(Some(dm[0] / dm[1]))
    }

    /// The potential at every node in the serial numbering on rank 0, `None` on the others
    /// (collective).
    pub fn gather_phi(&self, comm: &SlabComm) -> Result<Option<Vec<f64>>, String> {
        let (mut idx, mut val) = (Vec::new(), Vec::new());
        for l in self.owned_runs().iter().cloned().flatten() {
            idx.push(self.slab.global_node(l) as u64);
            val.push(self.phi[l]);
        }
        match gather_on_root(comm, &idx, &val) {
            Some((i, v)) => {
                crate::slab::place_rows(self.slab.global_counts().0, 1, &i, &v).map(Some)
            }
            None => Ok(None),
        }
    }

    /// The potential at the owned nodes in runs of consecutive global indices (each run's
    /// first global node and its values): this rank's rows of the potential in the serial
    /// numbering, to be written at their places of a file (`depsim::checkpoint`).
    pub fn owned_phi_runs(&self) -> PhiRuns {
        self.owned_runs_of(&self.phi)
    }

    /// The local vector `v` at the owned nodes in runs of consecutive global indices, as
    /// [`DistributedPotential::owned_phi_runs`].
    pub fn owned_runs_of(&self, v: &[f64]) -> PhiRuns {
        let owned = self.owned_runs().iter().cloned().flatten();
        crate::slab::global_runs(owned, |n| self.slab.global_node(n))
            .into_iter()
            .map(|(g0, ls)| (g0, v[ls].to_vec()))
            .collect()
    }

    /// Number of local nodes (owned and ghosts) and of owned nodes.
    pub fn nodes(&self) -> (usize, usize) {
        (self.mesh.n_p2(), self.runs.iter().map(|r| r.len()).sum())
    }

    /// The owned nodes as runs of local indices.
    pub fn owned_runs(&self) -> &[Range<usize>] {
        &self.runs
    }

    /// `y = A x` on the owned rows (the other entries of `y` untouched).
    fn matvec(&self, x: &[f64], y: &mut [f64]) {
        use rayon::prelude::*;
        let t = Instant::now();
        let a = &self.a;
        for r in &self.runs {
            y[r.clone()]
                .par_chunks_mut(4096)
                .enumerate()
                .for_each(|(k, chunk)| {
                    let first = r.start + 4096 * k;
                    for (j, yi) in chunk.iter_mut().enumerate() {
                        let i = first + j;
                        let (lo, hi) = (a.row_ptr[i], a.row_ptr[i + 1]);
                        *yi = a.col_idx[lo..hi]
                            .iter()
                            .zip(&a.vals[lo..hi])
                            .map(|(&c, &v)| v * x[c as usize])
                            .sum();
                    }
                });
        }
        let m = &self.kernel_seconds.matvec;
        m.set(m.get() + t.elapsed().as_secs_f64());
    }

    /// `z = M r` on the owned nodes: the owned block's V-cycle.
    fn block(&mut self, r: &[f64], z: &mut [f64]) {
        for (k, &l) in self.block_nodes.iter().enumerate() {
            self.block_r[k] = if self.bc.fixed[l] { 0.0 } else { r[l] };
        }
        let t = Instant::now();
        self.mg.apply(&self.block_r, &mut self.block_z);
        self.kernel_seconds.vcycle += t.elapsed().as_secs_f64();
        for (k, &l) in self.block_nodes.iter().enumerate() {
            z[l] = self.block_z[k];
        }
    }

    /// `z = Q r = P A_c^{-1} P^T r` on the owned nodes.
    fn coarse(&mut self, comm: &mut SlabComm, r: &[f64], z: &mut [f64]) {
        if let Some(co) = self.coarse.as_mut() {
            self.kernel_seconds.coarse += co.apply(comm, &self.runs, |i| i, r, z);
        }
    }

    /// `y = A x` on the owned rows, the ghosts of `x` brought up to date first.
    fn product(&mut self, comm: &mut SlabComm, x: &mut [f64], y: &mut [f64]) {
        comm.exchange(&self.halo, x, &mut self.buf);
        self.matvec(x, y);
    }

    /// `z = M r`: on one rank the owned block's V-cycle (the serial preconditioner); on more,
    /// the balanced two-level form `Q r + (I - Q A) B (I - A Q) r` of that block-Jacobi
    /// V-cycle `B` with the coarse correction `Q` (symmetric positive definite, so CG applies).
    pub(crate) fn precondition(&mut self, comm: &mut SlabComm, r: &[f64], z: &mut [f64]) {
        if self.coarse.is_none() {
            self.block(r, z);
            return;
        }
        let mut s = std::mem::take(&mut self.scratch);
        let [q1, t, u] = &mut s;
        self.coarse(comm, r, q1);
        self.product(comm, q1, t);
        for run in &self.runs {
            for i in run.clone() {
                t[i] = r[i] - t[i];
            }
        }
        self.block(t, z);
        self.product(comm, z, t);
        self.coarse(comm, t, u);
        for run in &self.runs {
            for i in run.clone() {
                z[i] += q1[i] - u[i];
            }
        }
        self.scratch = s;
    }

    /// `r = b - A phi` on the owned rows (ghosts of `phi` brought up to date first); returns
    /// `||r||^2` over all ranks.
    fn residual(&mut self, comm: &mut SlabComm, r: &mut [f64]) -> f64 {
        comm.exchange(&self.halo, &mut self.phi, &mut self.buf);
        self.matvec(&self.phi, r);
        for run in &self.runs {
            for i in run.clone() {
                r[i] = self.b[i] - r[i];
            }
        }
        let mut s = [owned_dot(&self.runs, r, r)];
        comm.sum(&mut s);
        s[0]
    }

    /// Move the particles to `spheres` (device coordinates; a potential set up by
    /// [`DistributedPotential::for_moving_particles`]), as the serial solver's
    /// `Electrostatics::set_particles` on the local mesh: the rows of every local node of the
    /// cells the previous or the new spheres touch gathered again and re-eliminated (the
    /// source put back on them), the owned block's rows rewritten and its V-cycle's fine
    /// level updated. The coarse levels (the block's and the coarse grid's) keep the set-up's
    /// matrix, as the serial solver's, unless `rebuild_coarse_on_update` (then collective):
    /// still symmetric positive definite preconditioners. Returns the local rows changed.
    pub fn set_particles(
        &mut self,
        spheres: &[Sphere],
        comm: &mut SlabComm,
    ) -> Result<usize, String> {
        let local = self.move_rows(spheres);
        // The move itself has no collective: whether it failed anywhere is agreed on first.
        if comm.max(f64::from(u8::from(local.is_err()))) > 0.0 {
            return Err(local
                .err()
                .unwrap_or_else(|| "failed on another rank".into()));
        }
        if self.options.rebuild_coarse_on_update {
            self.rebuild_coarse(comm)?;
        }
        local
    }

    /// The coarse levels of the owned block's V-cycle and the coarse grid rebuilt from the
    /// current matrix (collective).
    pub(crate) fn rebuild_coarse(&mut self, comm: &mut SlabComm) -> Result<(), String> {
        self.mg
            .refresh(true)
            .map_err(|e| format!("multigrid refresh: {e}"))?;
        if self.coarse.is_some() {
            let cells = self.global.cells();
            let co = potential_coarse(
                &self.a,
                &self.slab,
                cells,
                &self.bc.fixed,
                CoarseForm::Auto,
                comm,
            )?;
            self.coarse = Some(co);
        }
        Ok(())
    }

    /// This rank's part of [`DistributedPotential::set_particles`]: the rows re-assembled and
    /// re-eliminated, the block's rows rewritten and its fine level updated.
    fn move_rows(&mut self, spheres: &[Sphere]) -> Result<usize, String> {
        let m = self
            .moving
            .as_deref_mut()
            .ok_or("set_particles: a potential set up without its assembly")?;
        let local = self.slab.local_spheres(self.offset, spheres);
        let rows = m
            .asm
            .move_particles(&self.mesh, self.eps_c, &local, &self.options);
        for &i in &rows {
            self.b[i] = m.asm.eliminate_row(&self.bc, i, &mut self.a.vals);
        }
        for &(i, v) in &self.source {
            if rows.binary_search(&i).is_ok() {
                self.b[i] += v;
            }
        }
        m.spheres = spheres.to_vec();
        self.rows_changed(&rows)?;
        Ok(rows.len())
    }

    /// The matrix's local rows `rows` (sorted) have new values: the owned block's rows
    /// rewritten from them and its V-cycle's fine level updated (its coarse levels and the
    /// coarse grid keep theirs).
    pub(crate) fn rows_changed(&mut self, rows: &[usize]) -> Result<(), String> {
        let (row_ptr, _, vals) = self.mg.fine_parts_mut();
        let mut block_rows = Vec::with_capacity(rows.len());
        for &l in rows {
            let k = self.to_block[l];
            if k == u32::MAX {
                continue;
            }
            let mut e = row_ptr[k as usize];
            block_row(&self.a, l, &self.held, &self.to_block, |_, v| {
                vals[e] = v;
                e += 1;
            });
            debug_assert_eq!(e, row_ptr[k as usize + 1]);
            block_rows.push(k as usize);
        }
        block_rows.sort_unstable();
        self.mg
            .fine_rows_changed(&block_rows)
            .map_err(|e| format!("multigrid update: {e}"))
    }

    /// The ghosts of the local vector `x` brought up to date from their owners (collective).
    pub(crate) fn exchange(&mut self, comm: &mut SlabComm, x: &mut [f64]) {
        comm.exchange(&self.halo, x, &mut self.buf);
    }

    /// The local matrix, for a solver that changes its rows (then
    /// [`DistributedPotential::rows_changed`]).
    pub(crate) fn matrix_mut(&mut self) -> &mut Csr {
        &mut self.a
    }

    /// The particles the matrix has (device coordinates), where they move
    /// ([`DistributedPotential::for_moving_particles`]).
    pub fn spheres(&self) -> Option<&[Sphere]> {
        self.moving.as_ref().map(|m| &m.spheres[..])
    }

    /// The owned rows of the matrix and the right-hand side, in local order: for comparing
    /// two set-ups.
    pub fn owned_system(&self) -> Vec<OwnedRow> {
        let a = &self.a;
        self.runs
            .iter()
            .cloned()
            .flatten()
            .map(|i| {
                let row = a
                    .row_cols(i)
                    .iter()
                    .zip(a.row_vals(i))
                    .map(|(&c, &v)| (self.slab.global_node(c as usize), v))
                    .collect();
                (self.slab.global_node(i), row, self.b[i])
            })
            .collect()
    }

    /// The owned block's matrix (the fine level of its V-cycle).
    pub fn block_matrix(&self) -> &Csr {
        self.mg.fine()
    }

    /// Whether local node `l` is fixed (an electrode's).
    pub fn is_fixed(&self, l: usize) -> bool {
        self.bc.fixed[l]
    }

    /// Replace the extra nodal source added to the right-hand side (owned free local node,
    /// value; the previous source taken out first), as the serial solver's `set_source`
    /// (collective: whether any rank has one is kept, [`DistributedPotential::source_set`]).
    pub fn set_source(&mut self, source: Vec<(usize, f64)>, comm: &mut SlabComm) {
        for &(i, v) in &self.source {
            self.b[i] -= v;
        }
        for &(i, v) in &source {
            self.b[i] += v;
        }
        self.source = source;
        self.source_anywhere = comm.max(if self.source.is_empty() { 0.0 } else { 1.0 }) > 0.0;
    }

    /// This rank's part of the extra source (owned local row, value).
    pub fn source(&self) -> &[(usize, f64)] {
        &self.source
    }

    /// Whether a source is set on any rank.
    pub fn source_set(&self) -> bool {
        self.source_anywhere
    }

    /// `b - A psi` (with the source of [`DistributedPotential::set_source`]) at the owned
    /// local rows `rows` (`psi` local, its ghosts consistent with the neighbours'): the serial
    /// `residual_at`'s rows.
    pub fn residual_rows(&self, psi: &[f64], rows: &[usize]) -> Vec<f64> {
        let a = &self.a;
        rows.iter()
            .map(|&i| {
                let (lo, hi) = (a.row_ptr[i], a.row_ptr[i + 1]);
                let ax: f64 = a.col_idx[lo..hi]
                    .iter()
                    .zip(&a.vals[lo..hi])
                    .map(|(&c, &v)| v * psi[c as usize])
                    .sum();
                self.b[i] - ax
            })
            .collect()
    }

    /// Solve from the electrodes' values (zero elsewhere) to `options.rtol` relative to the
    /// free nodes' right-hand side, as the serial solver's cold solve.
    pub fn solve(&mut self, comm: &mut SlabComm) -> Result<SolveInfo, String> {
        self.solve_from(comm, false)
    }

    /// [`DistributedPotential::solve`], from the current potential where `warm` (to
    /// `options.warm_rtol` where it is given, as the serial solver's warm solve).
    pub fn solve_from(&mut self, comm: &mut SlabComm, warm: bool) -> Result<SolveInfo, String> {
        let t = Instant::now();
        let n = self.mesh.n_p2();
        if !warm {
            for (i, p) in self.phi.iter_mut().enumerate() {
                if !self.bc.fixed[i] {
                    *p = 0.0;
                }
            }
        }
        let rtol = match (warm, self.options.warm_rtol) {
            (true, Some(r)) => r,
            _ => self.options.rtol,
        };
        let mut norms = [0.0, 0.0];
        for run in &self.runs {
            for i in run.clone() {
                norms[usize::from(self.bc.fixed[i])] += self.b[i] * self.b[i];
            }
        }
        comm.sum(&mut norms);
        let bf = norms[0].sqrt();
        if bf == 0.0 {
            comm.exchange(&self.halo, &mut self.phi, &mut self.buf);
            return Ok(SolveInfo {
                iterations: 0,
                residual: 0.0,
                seconds: t.elapsed().as_secs_f64(),
            });
        }
        let tol = rtol * bf;
        // A warm re-solve smooths with the serial solver's warm degree (the residual left
        // after a move is small).
        let degree = self.mg.smoother_degree();
        if let (Some(d), true) = (self.options.warm_smoother_degree, warm) {
            self.mg.set_smoother_degree(d);
        }
        let res = self.cg(comm, n, tol, bf, rtol);
        self.mg.set_smoother_degree(degree);
        let (it, rnorm) = res?;
        comm.exchange(&self.halo, &mut self.phi, &mut self.buf);
        Ok(SolveInfo {
            iterations: it,
            residual: rnorm / bf,
            seconds: t.elapsed().as_secs_f64(),
        })
    }

    /// Preconditioned CG from the current potential to the absolute residual `tol` (`bf`:
    /// the free rows' right-hand side norm, `rtol` its relative form, for the messages);
    /// returns the iterations and the final residual norm.
    fn cg(
        &mut self,
        comm: &mut SlabComm,
        n: usize,
        tol: f64,
        bf: f64,
        rtol: f64,
    ) -> Result<(usize, f64), String> {
        let (mut r, mut z, mut p, mut q) = (vec![0.0; n], vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let mut rnorm = self.residual(comm, &mut r).sqrt();
        let mut it = 0;
        let mut restarts = 0;
        'outer: loop {
            if rnorm <= tol {
                break;
            }
            self.precondition(comm, &r, &mut z);
            let mut rz = [owned_dot(&self.runs, &r, &z)];
            comm.sum(&mut rz);
            let mut rz = rz[0];
            p.copy_from_slice(&z);
            loop {
                if it >= self.options.max_iter {
                    return Err(format!(
                        "potential solve failed in distributed CG: no convergence in {it} iterations \
                         (relative residual {:.3e}, tolerance {:.1e})",
                        rnorm / bf,
                        rtol
                    ));
                }
                it += 1;
                comm.exchange(&self.halo, &mut p, &mut self.buf);
                self.matvec(&p, &mut q);
                let mut pq = [owned_dot(&self.runs, &p, &q)];
                comm.sum(&mut pq);
                if pq[0].is_nan() || pq[0] <= 0.0 {
                    return Err(format!(
                        "potential solve failed in distributed CG: breakdown at iteration {it} (p.Ap = {:e})",
                        pq[0]
                    ));
                }
                let alpha = rz / pq[0];
                for run in &self.runs {
                    for i in run.clone() {
                        self.phi[i] += alpha * p[i];
                        r[i] -= alpha * q[i];
                    }
                }
                self.precondition(comm, &r, &mut z);
                let mut s = [owned_dot(&self.runs, &r, &r), owned_dot(&self.runs, &r, &z)];
                comm.sum(&mut s);
                rnorm = s[0].sqrt();
                if !rnorm.is_finite() {
                    return Err(format!(
                        "potential solve failed in distributed CG: not finite at iteration {it}"
                    ));
                }
                if rnorm <= tol {
                    // Confirmed with the true residual; restarted from it where the
                    // recurrence drifted (at most twice).
                    rnorm = self.residual(comm, &mut r).sqrt();
                    if rnorm <= tol || restarts == 2 {
                        break 'outer;
                    }
                    restarts += 1;
                    continue 'outer;
                }
                let beta = s[1] / rz;
                rz = s[1];
                for run in &self.runs {
                    for i in run.clone() {
                        p[i] = z[i] + beta * p[i];
                    }
                }
            }
        }
        Ok((it, rnorm))
    }
}

/// The potential of a scenario on ranks as real problems ([`DistributedPotential`]): the
/// scenario's own for a real field; for an AC field without particles its real and its
/// imaginary part (`depsim::electrostatics::particle_free_parts`: two Laplace problems, the
/// electrodes' voltages V cos(phase) and V sin(phase)). An AC field with particles is not
/// done: a lossy particle or liquid around them couples the two parts (the system is truly
/// complex).
pub struct PhasorPotential {
    /// The real part, then for an AC field the imaginary part.
    pub parts: Vec<DistributedPotential>,
}

impl PhasorPotential {
    /// Set up this rank's part of each real problem of `sc` (as [`DistributedPotential`]).
    pub fn for_scenario(
        sc: &Scenario,
        options: PotentialOptions,
        comm: &mut SlabComm,
    ) -> Result<Self, String> {
        if !needs_complex(sc) {
            let dp = DistributedPotential::for_scenario(sc, options, comm)?;
            return Ok(PhasorPotential { parts: vec![dp] });
        }
        if !sc.particles.is_empty() {
            return Err(format!(
                "the complex (AC) potential with {} particle{}: on MPI ranks its real and \
                 imaginary parts are two real problems without particles (a lossy particle or \
                 liquid around them couples the two); on MPI ranks the AC potential without \
                 particles",
                sc.particles.len(),
                if sc.particles.len() == 1 { "" } else { "s" }
            ));
        }
        let parts = particle_free_parts(sc)
            .iter()
            .map(|p| DistributedPotential::for_scenario(p, options.clone(), comm))
            .collect::<Result<_, _>>()?;
        Ok(PhasorPotential { parts })
    }

    /// Whether it is an AC potential (two parts).
    pub fn is_complex(&self) -> bool {
        self.parts.len() == 2
    }

    /// Solve each part ([`DistributedPotential::solve`]); what each solve did.
    pub fn solve(&mut self, comm: &mut SlabComm) -> Result<Vec<SolveInfo>, String> {
        self.parts.iter_mut().map(|p| p.solve(comm)).collect()
    }

    /// Each part at every node in the serial numbering on rank 0, `None` on the others
    /// (collective).
    pub fn gather_phi(&self, comm: &SlabComm) -> Result<Option<Vec<Vec<f64>>>, String> {
        // Every part's gather on every rank (each is collective; none skipped after an
        // error), then rank 0's parts.
        let all: Vec<_> = self.parts.iter().map(|p| p.gather_phi(comm)).collect();
        let all = all.into_iter().collect::<Result<Vec<_>, _>>()?;
        Ok(all.into_iter().collect())
    }
}
