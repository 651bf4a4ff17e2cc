//! The slab decomposition of the box mesh over MPI ranks, without MPI: which cells and P2
//! nodes each rank owns, the ghost nodes around them, the rank's own mesh and the index maps
//! of the halo exchange.
//!
//! The box is cut along one axis (the one with most cells; ties go to the highest, z before
//! y before x, the slowest index of the node numbering, so that a slab's nodes are one
//! contiguous run) into `ranks` slabs of whole pairs of cells (the last also takes the odd
//! cell of an odd count), the first ranks one pair thicker where they do not share evenly.
//! Every slab starts at an even cell: the J1 split of a cell depends on the parity of its
//! index (`Mesh::reflection`), so a mesh of the slab's own cells splits every cell as the
//! global mesh does, and each slab halves along the axis as the multigrid coarsens it. The P2 nodes lie on the half-line planes `0..=2n` along that axis; rank `r`,
//! owning cells `c0..c1`, owns the node planes `2 c0 .. 2 c1` (its lower grid plane and
//! everything up to, not including, its upper grid plane), the last rank also the wall plane
//! `2n`: every node has exactly one owner.
//!
//! A row of the P2 matrix at a grid plane `2c` couples to the planes `2c - 2 ..= 2c + 2`, at a
//! mid-plane `2c + 1` to `2c ..= 2c + 2`. The owned rows of rank `r` therefore reach two planes
//! below its slab (`2 c0 - 2`, `2 c0 - 1`: the top of rank `r - 1`) and one above (`2 c1`: the
//! bottom plane of rank `r + 1`), and they are assembled from the cells `c0 - 1 .. c1`. That
//! is the rank's local mesh: its cells plus the two cells below (`c0 - 1` is odd; starting at
//! the even `c0 - 2` keeps the global split), held in coordinates shifted so that it starts
//! at 0 along the axis.
//! The ghosts are the local nodes on the planes `2 c0 - 2`, `2 c0 - 1` and `2 c1`; the plane
//! pair below them that the extra cell brings is never read (no owned row reaches it).
//! Every rank needs at least a pair of cells (one would do for the ghosts to belong to the
//! neighbours only; the pairs keep the split and the coarsening).

use depsim::electrostatics::ElectrodePatch;
use depsim::fem::Sphere;
use depsim::mesh::{AxisLines, Mesh};
use std::ops::Range;

/// The axis the box is cut along: the one with most cells, ties to the highest.
pub fn slab_axis(cells: [usize; 3]) -> usize {
    let mut axis = 2;
    for k in [1, 0] {
        if cells[k] > cells[axis] {
            axis = k;
        }
    }
    axis
}

/// The cells `c0..c1` along the slab axis that rank `rank` of `ranks` owns out of `cells`:
/// whole pairs, the first `(cells / 2) % ranks` ranks one pair more than the others, the odd
/// cell of an odd count to the last. Needs `ranks <= max(1, cells / 2)` ([`max_ranks`]).
pub fn cell_range(cells: usize, ranks: usize, rank: usize) -> Range<usize> {
    let pairs = cells / 2;
    let (q, extra) = (pairs / ranks, pairs % ranks);
    let start = 2 * (rank * q + rank.min(extra));
    let odd = if rank + 1 == ranks { cells % 2 } else { 0 };
    start..start + 2 * (q + usize::from(rank < extra)) + odd
}

/// The most ranks a slab axis of `cells` cells takes: a pair of cells each.
pub fn max_ranks(cells: usize) -> usize {
    (cells / 2).max(1)
}

/// One rank's part of the mesh.
#[derive(Clone, Debug)]
pub struct Slab {
    /// This rank.
    pub rank: usize,
    /// The number of ranks.
    pub ranks: usize,
    /// The axis the box is cut along.
    pub axis: usize,
    /// The global cell counts.
    pub global_cells: [usize; 3],
    /// The owned cells along the axis (global indices).
    pub cells: Range<usize>,
    /// The cells of the local mesh along the axis: the owned ones and two below (not on
    /// rank 0).
    pub local_cells: Range<usize>,
}

impl Slab {
    /// Rank `rank` of `ranks` on a mesh of `cells`; refused (one line) when a rank would have
    /// no cell.
    pub fn new(cells: [usize; 3], ranks: usize, rank: usize) -> Result<Slab, String> {
        let axis = slab_axis(cells);
        if ranks == 0 || rank >= ranks {
            return Err(format!("rank {rank} of {ranks} ranks"));
        }
        if ranks > max_ranks(cells[axis]) {
            return Err(format!(
                "{ranks} MPI ranks for domain.cells = {cells:?}: the slabs are cut along {} with {} cells, \
                 at most {} ranks (two cells each)",
                ["x", "y", "z"][axis],
                cells[axis],
                max_ranks(cells[axis])
            ));
        }
        let own = cell_range(cells[axis], ranks, rank);
        // The cell below, its start rounded down to an even cell (see the module's notes).
        let local_cells = (own.start.saturating_sub(1) & !1)..own.end;
        Ok(Slab {
            rank,
            ranks,
            axis,
            global_cells: cells,
            cells: own,
            local_cells,
        })
    }

    /// Whether this is the last rank (which owns the upper wall plane).
    pub fn is_last(&self) -> bool {
        self.rank + 1 == self.ranks
    }

    /// The node planes (global half-line indices along the axis) this rank owns.
    pub fn owned_planes(&self) -> Range<usize> {
        2 * self.cells.start..2 * self.cells.end + usize::from(self.is_last())
    }

    /// The node planes of the local mesh (global indices): owned and ghosts.
    pub fn local_planes(&self) -> Range<usize> {
        2 * self.local_cells.start..2 * self.local_cells.end + 1
    }

    /// The P2 node dimensions of the local mesh.
    pub fn local_dims(&self) -> [usize; 3] {
        let mut d = self.global_cells.map(|c| 2 * c + 1);
        d[self.axis] = self.local_planes().len();
        d
    }

    /// The P2 node dimensions of the global mesh.
    pub fn global_dims(&self) -> [usize; 3] {
        self.global_cells.map(|c| 2 * c + 1)
    }

    /// The number of local nodes (owned and ghosts).
    pub fn local_nodes(&self) -> usize {
        self.local_dims().iter().product()
    }

    /// The local mesh: the global mesh's lines, along the axis only those of the local cells,
    /// shifted to start at 0 (by [`Slab::offset`]).
    pub fn local_mesh(&self, global: &Mesh) -> Mesh {
        self.sub_mesh(global, self.local_cells.clone())
    }

    /// The mesh of the owned cells alone, shifted by [`Slab::owned_offset`]: its nodes are the
    /// owned planes and, but on the last rank, the ghost plane above. The block the rank's
    /// preconditioner inverts and the rank's piece of the output live on it.
    pub fn owned_mesh(&self, global: &Mesh) -> Mesh {
        self.sub_mesh(global, self.cells.clone())
    }

    /// As [`Slab::offset`], for [`Slab::owned_mesh`].
    pub fn owned_offset(&self, global: &Mesh) -> f64 {
        global.axes[self.axis].lines[self.cells.start]
    }

    /// For each node of [`Slab::owned_mesh`] (in its numbering), the local node.
    pub fn owned_mesh_nodes(&self) -> Vec<usize> {
        let first = 2 * self.cells.start - self.local_planes().start;
        self.plane_nodes(first..self.local_planes().len())
    }

    fn sub_mesh(&self, global: &Mesh, cells: Range<usize>) -> Mesh {
        let lines = &global.axes[self.axis].lines[cells.start..=cells.end];
        let shift = lines[0];
        let sub = AxisLines::from_lines(lines.iter().map(|x| x - shift).collect())
            .expect("a slab's lines increase from 0");
        let mut axes = global.axes.clone();
        axes[self.axis] = sub;
        Mesh::new(axes)
    }

    /// The coordinate along the axis where the local mesh starts (m): add it to a local
    /// position to get the global one.
    pub fn offset(&self, global: &Mesh) -> f64 {
        global.axes[self.axis].lines[self.local_cells.start]
    }

    /// The local plane (along the axis) of global plane `p`, if the local mesh has it.
    pub fn local_plane(&self, p: usize) -> Option<usize> {
        let r = self.local_planes();
        r.contains(&p).then(|| p - r.start)
    }

    /// The global index of local node `n`.
    pub fn global_node(&self, n: usize) -> usize {
        let (l, g) = (self.local_dims(), self.global_dims());
        let mut p = [n % l[0], (n / l[0]) % l[1], n / (l[0] * l[1])];
        p[self.axis] += self.local_planes().start;
        p[0] + g[0] * (p[1] + g[1] * p[2])
    }

    /// The local index of global node `n`, if the local mesh has it.
    pub fn local_node(&self, n: usize) -> Option<usize> {
        let (l, g) = (self.local_dims(), self.global_dims());
        let mut p = [n % g[0], (n / g[0]) % g[1], n / (g[0] * g[1])];
        p[self.axis] = self.local_plane(p[self.axis])?;
        Some(p[0] + l[0] * (p[1] + l[1] * p[2]))
    }

    /// The local index of global node `n` if this rank owns it.
    pub fn owned_local_node(&self, n: usize) -> Option<usize> {
        let g = self.global_dims();
        let stride = [1, g[0], g[0] * g[1]][self.axis];
        let plane = (n / stride) % g[self.axis];
        if self.owned_planes().contains(&plane) {
            self.local_node(n)
        } else {
            None
        }
    }

    /// The local nodes on the local planes `planes` (local indices along the axis), ascending.
    pub fn plane_nodes(&self, planes: Range<usize>) -> Vec<usize> {
        nodes_on_planes(self.local_dims(), self.axis, planes)
    }

    /// The owned local nodes as runs of consecutive indices, ascending (one run when the axis
    /// is z).
    pub fn owned_runs(&self) -> Vec<Range<usize>> {
        let own = self.owned_planes();
        let first = own.start - self.local_planes().start;
        runs_of(self.plane_nodes(first..first + own.len()).into_iter())
    }

    /// The electrodes as the local mesh sees them (`offset`: [`Slab::offset`]): shifted along
    /// the axis; one on a wall across the axis only where the local mesh reaches that wall
    /// (its end planes elsewhere are interior planes of the box; rank 1's local mesh reaches
    /// the lower wall when rank 0 owns two cells).
    pub fn local_electrodes(
        &self,
        offset: f64,
        electrodes: &[ElectrodePatch],
    ) -> Vec<ElectrodePatch> {
        electrodes
            .iter()
            .filter(|e| {
                e.wall.axis() != self.axis
                    || if e.wall.is_upper() {
                        self.is_last()
                    } else {
                        self.local_cells.start == 0
                    }
            })
            .map(|e| {
                let mut e = e.clone();
                for x in &mut e.extent[self.axis] {
                    *x -= offset;
                }
                e
            })
            .collect()
    }

    /// Spheres (global coordinates) as the local mesh sees them (`offset`: [`Slab::offset`]):
    /// shifted along the axis.
    pub fn local_spheres(&self, offset: f64, spheres: &[Sphere]) -> Vec<Sphere> {
        spheres
            .iter()
            .map(|s| {
                let mut s = *s;
                s.center[self.axis] -= offset;
                s
            })
            .collect()
    }

    /// The halo exchange's index maps (local indices, in the order both sides agree on).
    pub fn halo(&self) -> Halo {
        let own = self.owned_planes();
        let lp = self.local_planes();
        let (o0, o1) = (own.start - lp.start, own.end - lp.start);
        let g0 = o0.saturating_sub(2);
        let none = Vec::new;
        let below = self.rank > 0;
        let above = !self.is_last();
        Halo {
            // To rank - 1: the first owned plane, its ghost above.
            send_down: if below {
                self.plane_nodes(o0..o0 + 1)
            } else {
                none()
            },
            // From rank - 1: the two planes below the owned ones.
            recv_down: if below {
                self.plane_nodes(g0..o0)
            } else {
                none()
            },
            // To rank + 1: the two top owned planes, its ghosts below.
            send_up: if above {
                self.plane_nodes(o1 - 2..o1)
            } else {
                none()
            },
            // From rank + 1: the plane above the owned ones.
            recv_up: if above {
                self.plane_nodes(o1..lp.len())
            } else {
                none()
            },
        }
    }
}

impl Slab {
    /// The P1 vertex dimensions of the local mesh (the grid lines of its cells).
    pub fn local_p1_dims(&self) -> [usize; 3] {
        let l = self.local_dims();
        l.map(|d| d / 2 + 1)
    }

    /// The local P1 vertex of local P2 node `n`, if `n` is a vertex (every coordinate even).
    pub fn p1_of_p2(&self, n: usize) -> Option<usize> {
        let (l, v) = (self.local_dims(), self.local_p1_dims());
        let p = [n % l[0], (n / l[0]) % l[1], n / (l[0] * l[1])];
        p.iter()
            .all(|c| c % 2 == 0)
            .then(|| p[0] / 2 + v[0] * (p[1] / 2 + v[1] * (p[2] / 2)))
    }

    /// The local P2 node of local P1 vertex `v`.
    pub fn p2_of_p1(&self, v: usize) -> usize {
        let (l, d) = (self.local_dims(), self.local_p1_dims());
        let q = [v % d[0], (v / d[0]) % d[1], v / (d[0] * d[1])];
        2 * q[0] + l[0] * (2 * q[1] + l[1] * 2 * q[2])
    }

    /// For each P1 vertex of [`Slab::owned_mesh`] (in its numbering), the local vertex.
    pub fn owned_mesh_p1_nodes(&self) -> Vec<usize> {
        let p2 = self.owned_mesh_nodes();
        let mut d = self.global_cells.map(|c| c + 1);
        d[self.axis] = self.cells.len() + 1;
        let d2 = d.map(|v| 2 * v - 1);
        let mut out = Vec::with_capacity(d.iter().product());
        for k in 0..d[2] {
            for j in 0..d[1] {
                for i in 0..d[0] {
                    let n = 2 * i + d2[0] * (2 * j + d2[1] * 2 * k);
                    out.push(self.p1_of_p2(p2[n]).expect("a vertex"));
                }
            }
        }
        out
    }

    /// Whether this rank counts the wall face of a wall normal to `wall_axis` whose nodes' lowest
    /// half-line plane along the slab axis is `pmin`: on a wall across the slab axis the rank
    /// owning that plane, on the others the rank owning the face's cell. Every face is one
    /// rank's, and all its nodes are that rank's local nodes.
    pub fn owns_wall_face(&self, wall_axis: usize, pmin: usize) -> bool {
        if wall_axis == self.axis {
            self.owned_planes().contains(&pmin)
        } else {
            self.cells.contains(&(pmin / 2))
        }
    }

    /// The owned local P1 vertices (the vertices among the owned P2 nodes) as runs of
    /// consecutive indices, ascending.
    pub fn p1_owned_runs(&self) -> Vec<Range<usize>> {
        runs_of(
            self.owned_runs()
                .into_iter()
                .flatten()
                .filter_map(|n| self.p1_of_p2(n)),
        )
    }

    /// The halo exchange's index maps of P1 vectors (local vertex indices): the P2 halo's
    /// vertices. A P1 row (the pressure mass and Laplacian) reaches one vertex plane either
    /// side, a divergence row (P1 row, P2 columns) the P2 planes the P2 rows reach, and a
    /// gradient row (P2 row, P1 columns) the vertex planes of the cells around its node: all
    /// within the P2 ghosts, whose vertex planes these are.
    pub fn p1_halo(&self) -> Halo {
        let h = self.halo();
        let f = |v: &[usize]| v.iter().filter_map(|&n| self.p1_of_p2(n)).collect();
        Halo {
            send_down: f(&h.send_down),
            recv_down: f(&h.recv_down),
            send_up: f(&h.send_up),
            recv_up: f(&h.recv_up),
        }
    }
}

impl Slab {
    /// The global P1 vertex (the serial mesh's numbering, `Mesh::p1_index`) of local P1
    /// vertex `v`.
    pub fn global_p1(&self, v: usize) -> usize {
        let d = self.local_p1_dims();
        let mut q = [v % d[0], (v / d[0]) % d[1], v / (d[0] * d[1])];
        q[self.axis] += self.local_cells.start;
        let g = self.global_cells.map(|c| c + 1);
        q[0] + g[0] * (q[1] + g[1] * q[2])
    }

    /// The number of P2 nodes and of P1 vertices of the global mesh.
    pub fn global_counts(&self) -> (usize, usize) {
        (
            self.global_dims().iter().product(),
            self.global_cells.iter().map(|c| c + 1).product(),
        )
    }
}

/// The field's recovery on a slab (`crate::field`, with MPI): the serial recovery's fit
/// reads the 5 x 5 x 5 block of P2 nodes around each node, two planes each way, shifted inwards
/// only at the box's walls. The nodes of the owned cells (planes `2 c0 ..= 2 c1`) therefore
/// read the planes `2 c0 - 2 ..= 2 c1 + 2`: the local nodes (owned planes and ghosts) and the
/// two planes above the ghost plane, owned by the rank above (it owns at least four). They are
/// recovered on the mesh of the local cells and the cell above (the field mesh), so that their
/// blocks are centred as on the global mesh; the field mesh's lowest pair of planes (the
/// local mesh's, below the ghosts) holds no potential and its recovered values are never
/// read.
impl Slab {
    /// The cells of the field mesh along the axis: the local cells and the one above (none
    /// at the upper wall).
    pub fn field_cells(&self) -> Range<usize> {
        let n = self.global_cells[self.axis];
        self.local_cells.start..(self.cells.end + 1).min(n)
    }

    /// The field mesh: the global mesh's lines, along the axis those of
    /// [`Slab::field_cells`], shifted to start at 0 by [`Slab::offset`] (as the local mesh).
    pub fn field_mesh(&self, global: &Mesh) -> Mesh {
        self.sub_mesh(global, self.field_cells())
    }

    /// The P2 node dimensions of the field mesh.
    pub fn field_dims(&self) -> [usize; 3] {
        let mut d = self.global_dims();
        d[self.axis] = 2 * self.field_cells().len() + 1;
        d
    }

    /// For each local node, its index on the field mesh (the field mesh's planes start with
    /// the local mesh's).
    pub fn field_nodes_of_local(&self) -> Vec<usize> {
        let (l, f) = (self.local_dims(), self.field_dims());
        (0..self.local_nodes())
            .map(|n| {
                let (i, j, k) = (n % l[0], (n / l[0]) % l[1], n / (l[0] * l[1]));
                i + f[0] * (j + f[1] * k)
            })
            .collect()
    }

    /// The field mesh's nodes on its planes `planes` (indices along the axis), ascending.
    pub fn field_plane_nodes(&self, planes: Range<usize>) -> Vec<usize> {
        nodes_on_planes(self.field_dims(), self.axis, planes)
    }

    /// The exchange that completes the field mesh's potential (indices on the field mesh):
    /// planes `2 c0 + 1`, `2 c0 + 2` to the rank below, planes `2 c1 + 1`, `2 c1 + 2` from the
    /// rank above; nothing upwards.
    pub fn field_halo(&self) -> Halo {
        let start = 2 * self.local_cells.start;
        let (c0, c1) = (2 * self.cells.start, 2 * self.cells.end);
        Halo {
            send_down: if self.rank > 0 {
                self.field_plane_nodes(c0 + 1 - start..c0 + 3 - start)
            } else {
                Vec::new()
            },
            recv_up: if self.is_last() {
                Vec::new()
            } else {
                self.field_plane_nodes(c1 + 1 - start..c1 + 3 - start)
            },
            ..Halo::default()
        }
    }

    /// The exchange that completes E at the field mesh's nodes beside a cut, for the
    /// recovery with particles (`FieldSolution::recover_e_averaged`, then `recover_with_e`:
    /// grad|E|^2 at a node reads E two planes each way, and E is right only at the planes
    /// `2 c0 ..= 2 c1`): [`Slab::field_halo`]'s planes, and planes `2 c1 - 2`, `2 c1 - 1` to
    /// the rank above, planes `2 c0 - 2`, `2 c0 - 1` from the rank below.
    pub fn field_e_halo(&self) -> Halo {
        let start = 2 * self.local_cells.start;
        let (c0, c1) = (2 * self.cells.start, 2 * self.cells.end);
        Halo {
            send_up: if self.is_last() {
                Vec::new()
            } else {
                self.field_plane_nodes(c1 - 2 - start..c1 - start)
            },
            recv_down: if self.rank > 0 {
                self.field_plane_nodes(c0 - 2 - start..c0 - start)
            } else {
                Vec::new()
            },
            ..self.field_halo()
        }
    }

    /// The cell of the field mesh holding global cell `c` (indices per axis).
    pub fn field_cell(&self, mut c: [usize; 3]) -> [usize; 3] {
        c[self.axis] -= self.local_cells.start;
        c
    }
}

/// The nodes of a lattice of `dims` nodes on its planes `planes` across `axis` (indices
/// along it), ascending.
fn nodes_on_planes(dims: [usize; 3], axis: usize, planes: Range<usize>) -> Vec<usize> {
    let mut out = Vec::with_capacity(planes.len() * dims.iter().product::<usize>() / dims[axis]);
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                if planes.contains(&[i, j, k][axis]) {
                    out.push(i + dims[0] * (j + dims[1] * k));
                }
            }
        }
    }
    out
}

/// Indices `locals` (ascending, and ascending in `global` too) in runs consecutive in both:
/// each run's first global index and its local range (a rank's rows written at their places
/// of a file in the global numbering, or read from there, one write or read a run).
pub fn global_runs(
    locals: impl Iterator<Item = usize>,
    global: impl Fn(usize) -> usize,
) -> Vec<(usize, Range<usize>)> {
    let mut runs: Vec<(usize, Range<usize>)> = Vec::new();
    for l in locals {
        let g = global(l);
        match runs.last_mut() {
            Some((g0, r)) if *g0 + r.len() == g && r.end == l => r.end += 1,
            _ => runs.push((g, l..l + 1)),
        }
    }
    runs
}

/// Rows gathered from the ranks (each index of `idx` with `per` values of `val`, row after
/// row) put in global order, one array after another: value `c` of the row of index `i` at
/// `c * n + i`. Every index of `0..n` must come exactly once (the owned rows of all ranks).
pub fn place_rows(n: usize, per: usize, idx: &[u64], val: &[f64]) -> Result<Vec<f64>, String> {
    if val.len() != per * idx.len() {
        return Err(format!(
            "{} values for {} rows of {per}",
            val.len(),
            idx.len()
        ));
    }
    let mut out = vec![0.0; per * n];
    let mut seen = vec![false; n];
    for (r, &i) in idx.iter().enumerate() {
        let i = i as usize;
        if i >= n || std::mem::replace(&mut seen[i], true) {
            return Err(format!("row {i} of {n}: out of range or twice"));
        }
        for c in 0..per {
            out[c * n + i] = val[per * r + c];
        }
    }
    match seen.iter().position(|&s| !s) {
        Some(i) => Err(format!("row {i} of {n}: missing")),
        None => Ok(out),
    }
}

/// Ascending indices as runs of consecutive ones.
fn runs_of(nodes: impl Iterator<Item = usize>) -> Vec<Range<usize>> {
    let mut runs: Vec<Range<usize>> = vec![];
    for n in nodes {
        match runs.last_mut() {
            Some(r) if r.end == n => r.end += 1,
            _ => runs.push(n..n + 1),
        }
    }
    runs
}

/// The local indices a rank sends to and receives from its neighbours along the axis
/// (`down`: rank - 1, `up`: rank + 1; empty where there is none).
#[derive(Clone, Debug, Default)]
pub struct Halo {
    /// Owned nodes sent to rank - 1 (its ghosts above).
    pub send_down: Vec<usize>,
    /// Ghost nodes received from rank - 1.
    pub recv_down: Vec<usize>,
    /// Owned nodes sent to rank + 1 (its ghosts below).
    pub send_up: Vec<usize>,
    /// Ghost nodes received from rank + 1.
    pub recv_up: Vec<usize>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use depsim::assembly::{Dirichlet, P2Pattern};
    use depsim::electrostatics::{assemble_system, PotentialOptions};
    use depsim::fem::CellReference;

    /// The owned rows of every rank, each a field's value at its global node, placed in
    /// global order give that field back; each local node and vertex reads the global entry
    /// of its position (the P1 vertex through the P2 node at it, `Mesh::p1_index` of half its
    /// half-line coordinates).
    #[test]
    fn owned_rows_of_all_ranks_place_every_global_node_once() {
        for cells in [[4, 3, 6], [6, 4, 4], [3, 5, 4]] {
            let g = Mesh::uniform([1.0, 1.0, 1.0], cells);
            let (n2, n1) = (g.n_p2(), g.n_p1());
            for ranks in 1..=max_ranks(cells[slab_axis(cells)]) {
                let (mut i2, mut v2, mut i1, mut v1) = (vec![], vec![], vec![], vec![]);
                for rank in 0..ranks {
                    let s = Slab::new(cells, ranks, rank).unwrap();
                    assert_eq!(s.global_counts(), (n2, n1));
                    for n in s.owned_runs().into_iter().flatten() {
                        let k = s.global_node(n);
                        i2.push(k as u64);
                        v2.extend([k as f64, -(k as f64)]);
                    }
                    for v in s.p1_owned_runs().into_iter().flatten() {
                        i1.push(s.global_p1(v) as u64);
                        v1.push(s.global_p1(v) as f64);
                    }
                    let d = s.local_p1_dims();
                    for v in 0..d.iter().product() {
                        let q = g.p2_coords(s.global_node(s.p2_of_p1(v)));
                        assert_eq!(s.global_p1(v), g.p1_index(q.map(|c| c / 2)));
                    }
                }
                let a = place_rows(n2, 2, &i2, &v2).unwrap();
                assert!((0..n2).all(|k| a[k] == k as f64 && a[n2 + k] == -(k as f64)));
                let b = place_rows(n1, 1, &i1, &v1).unwrap();
                assert!((0..n1).all(|k| b[k] == k as f64), "{cells:?} on {ranks}");
            }
        }
    }

    #[test]
    fn rows_missing_twice_or_out_of_range_are_refused() {
        assert!(place_rows(3, 1, &[0, 2], &[1.0, 2.0])
            .unwrap_err()
            .contains("row 1 of 3: missing"));
        assert!(place_rows(2, 1, &[0, 0], &[1.0, 2.0])
            .unwrap_err()
            .contains("twice"));
        assert!(place_rows(2, 1, &[0, 2], &[1.0, 2.0]).is_err());
        assert!(place_rows(2, 2, &[0, 1], &[1.0, 2.0]).is_err());
        assert_eq!(
            place_rows(2, 2, &[1, 0], &[1.0, 2.0, 3.0, 4.0]).unwrap(),
            [3.0, 1.0, 4.0, 2.0]
        );
    }

    #[test]
    fn the_axis_is_the_one_with_most_cells_ties_to_the_highest() {
        assert_eq!(slab_axis([32, 16, 32]), 2);
        assert_eq!(slab_axis([40, 16, 32]), 0);
        assert_eq!(slab_axis([8, 16, 16]), 2);
        assert_eq!(slab_axis([8, 16, 4]), 1);
        assert_eq!(slab_axis([5, 5, 5]), 2);
    }

    #[test]
    fn the_cell_ranges_cover_the_axis_in_order_and_differ_by_at_most_one() {
        for n in 1..40 {
            for p in 1..=max_ranks(n) {
                let rs: Vec<_> = (0..p).map(|r| cell_range(n, p, r)).collect();
                assert_eq!(rs[0].start, 0);
                assert_eq!(rs[p - 1].end, n);
                for w in rs.windows(2) {
                    assert_eq!(w[0].end, w[1].start);
                }
                let (lo, hi) = (
                    rs.iter().map(|r| r.len()).min().unwrap(),
                    rs.iter().map(|r| r.len()).max().unwrap(),
                );
                assert!(lo >= 1 && hi - lo <= 2, "{n} cells, {p} ranks: {rs:?}");
                assert!(rs.iter().all(|r| r.start % 2 == 0));
            }
        }
    }

    #[test]
    fn more_ranks_than_cells_along_the_axis_are_refused_in_one_line() {
        let e = Slab::new([4, 3, 5], 3, 0).unwrap_err();
        assert!(e.contains("3 MPI ranks") && e.contains("at most 2"), "{e}");
        assert!(!e.contains('\n'));
        assert!(Slab::new([4, 3, 5], 2, 1).is_ok());
        assert!(Slab::new([1, 1, 1], 1, 0).is_ok());
    }

    /// The slabs of a few meshes and rank counts, one cell each up to a single rank, the cut
    /// along every axis in turn.
    fn cases() -> Vec<([usize; 3], usize)> {
        let mut out = vec![];
        for cells in [[2, 3, 5], [3, 6, 2], [7, 2, 3], [4, 4, 4], [3, 4, 9]] {
            let n = cells[slab_axis(cells)];
            for p in 1..=max_ranks(n) {
                out.push((cells, p));
            }
        }
        out
    }

    #[test]
    fn every_node_has_exactly_one_owner_and_local_and_global_indices_agree() {
        for (cells, p) in cases() {
            let g = cells.map(|c| 2 * c + 1);
            let mut owners = vec![0usize; g.iter().product()];
            for r in 0..p {
                let s = Slab::new(cells, p, r).unwrap();
                for run in s.owned_runs() {
                    for n in run {
                        owners[s.global_node(n)] += 1;
                        assert_eq!(s.local_node(s.global_node(n)), Some(n));
                    }
                }
                let owned: std::collections::HashSet<usize> =
                    s.owned_runs().into_iter().flatten().collect();
                for n in 0..s.local_nodes() {
                    assert_eq!(s.local_node(s.global_node(n)), Some(n));
                    let own = owned.contains(&n).then_some(n);
                    assert_eq!(s.owned_local_node(s.global_node(n)), own);
                }
            }
            assert!(owners.iter().all(|&c| c == 1), "{cells:?} on {p} ranks");
        }
    }

    #[test]
    fn the_slab_axis_runs_are_one_when_cut_along_z() {
        let s = Slab::new([3, 4, 6], 3, 1).unwrap();
        assert_eq!(s.axis, 2);
        assert_eq!(s.owned_runs().len(), 1);
        let s = Slab::new([6, 4, 3], 3, 1).unwrap();
        assert_eq!(s.axis, 0);
        assert_eq!(s.owned_runs().len(), 9 * 7);
    }

    /// The ghosts a rank receives are exactly the nodes its neighbour sends, in the same
    /// order, and every one is owned by that neighbour.
    #[test]
    fn the_halo_maps_of_neighbours_match_and_the_ghosts_are_theirs() {
        for (cells, p) in cases() {
            let slabs: Vec<Slab> = (0..p).map(|r| Slab::new(cells, p, r).unwrap()).collect();
            let halos: Vec<Halo> = slabs.iter().map(Slab::halo).collect();
            let global = |s: &Slab, v: &[usize]| -> Vec<usize> {
                v.iter().map(|&n| s.global_node(n)).collect::<Vec<_>>()
            };
            for r in 0..p {
                let (s, h) = (&slabs[r], &halos[r]);
                if r + 1 < p {
                    let (t, ht) = (&slabs[r + 1], &halos[r + 1]);
                    assert_eq!(global(s, &h.send_up), global(t, &ht.recv_down));
                    assert_eq!(global(s, &h.recv_up), global(t, &ht.send_down));
                    let own = t.owned_planes();
                    let dims = t.global_dims();
                    for g in global(s, &h.recv_up) {
                        let q = [
                            g % dims[0],
                            (g / dims[0]) % dims[1],
                            g / (dims[0] * dims[1]),
                        ];
                        assert!(own.contains(&q[t.axis]));
                    }
                } else {
                    assert!(h.send_up.is_empty() && h.recv_up.is_empty());
                }
                if r == 0 {
                    assert!(h.send_down.is_empty() && h.recv_down.is_empty());
                }
                // Owned plus received is the local mesh from the plane 2 c0 - 2 up, once each.
                let mut seen = vec![0; s.local_nodes()];
                let floor = s
                    .local_plane(s.owned_planes().start.saturating_sub(2))
                    .unwrap();
                for n in s.plane_nodes(0..floor) {
                    seen[n] = 1;
                }
                for n in s.owned_runs().into_iter().flatten() {
                    seen[n] += 1;
                }
                for &n in h.recv_down.iter().chain(&h.recv_up) {
                    seen[n] += 1;
                }
                assert!(seen.iter().all(|&c| c == 1), "{cells:?}, rank {r} of {p}");
            }
        }
    }

    /// Every column of every owned row of the global P2 matrix is a node of the local mesh,
    /// and the local mesh's pattern has the same columns in that row (all its cells are
    /// there): the rank's rows are complete.
    #[test]
    fn the_owned_rows_are_complete_on_the_local_mesh() {
        let reference = CellReference::new();
        for (cells, p) in cases() {
            let mesh = Mesh::uniform([1.0, 1.5, 2.0], cells);
            let a = P2Pattern::new(&mesh, &reference).matrix;
            for r in 0..p {
                let s = Slab::new(cells, p, r).unwrap();
                let local = s.local_mesh(&mesh);
                assert_eq!(local.n_p2(), s.local_nodes());
                let la = P2Pattern::new(&local, &reference).matrix;
                for n in s.owned_runs().into_iter().flatten() {
                    let g = s.global_node(n);
                    let mut want: Vec<usize> = a
                        .row_cols(g)
                        .iter()
                        .map(|&c| {
                            s.local_node(c as usize)
                                .expect("a column off the local mesh")
                        })
                        .collect();
                    want.sort_unstable();
                    let got: Vec<usize> = la.row_cols(n).iter().map(|&c| c as usize).collect();
                    assert_eq!(got, want, "{cells:?}, rank {r} of {p}, node {g}");
                }
            }
        }
    }

    /// The owned rows of the local matrix are the global matrix's rows, value by value (the
    /// local mesh splits its cells as the global one does), on a graded mesh.
    #[test]
    fn the_owned_rows_of_the_local_matrix_are_the_global_ones() {
        let options = PotentialOptions::default();
        for (cells, p) in cases() {
            let axes = [0, 1, 2].map(|k| {
                let n = cells[k];
                AxisLines::from_lines((0..=n).map(|i| (i * i + 3 * i) as f64 * 0.1).collect())
                    .unwrap()
            });
            let mesh = Mesh::new(axes);
            let none = |m: &Mesh| Dirichlet {
                fixed: vec![false; m.n_p2()],
                value: vec![0.0; m.n_p2()],
            };
            let (a, _, _) = assemble_system(&mesh, 2.0, &[], &none(&mesh), &options);
            for r in 0..p {
                let s = Slab::new(cells, p, r).unwrap();
                let local = s.local_mesh(&mesh);
                let (la, _, _) = assemble_system(&local, 2.0, &[], &none(&local), &options);
                for n in s.owned_runs().into_iter().flatten() {
                    let g = s.global_node(n);
                    for (&c, &v) in la.row_cols(n).iter().zip(la.row_vals(n)) {
                        let k = a.find(g, s.global_node(c as usize)).unwrap();
                        let w = a.vals[k];
                        assert!((v - w).abs() <= 1e-13 * w.abs().max(1.0), "{v} {w}");
                    }
                }
            }
        }
    }

    /// On every rank the local electrodes fix exactly the local nodes the global electrodes
    /// fix, with their values: the side-wall device cut along z (electrodes along the cut) and
    /// along x (its electrodes on the wall across the cut), the cage cut along z and y.
    #[test]
    fn the_local_dirichlet_nodes_are_the_global_ones() {
        use depsim::electrostatics::{electrode_dirichlet, scenario_electrodes, scenario_mesh};
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/");
        for (file, cells) in [
            ("side_wall.toml", [16, 8, 16]),
            ("side_wall.toml", [16, 8, 8]),
            ("cage.toml", [16, 8, 16]),
            ("cage.toml", [16, 24, 16]),
        ] {
            let mut sc = depsim::scenario::Scenario::from_file(std::path::Path::new(&format!(
                "{root}{file}"
            )))
            .unwrap();
            sc.domain.cells = cells;
            let mesh = scenario_mesh(&sc).unwrap();
            let electrodes = scenario_electrodes(&sc).unwrap();
            let global = electrode_dirichlet(&mesh, &electrodes);
            assert!(global.count() > 0);
            for p in 1..=max_ranks(cells[slab_axis(cells)]) {
                for r in 0..p {
                    let s = Slab::new(cells, p, r).unwrap();
                    let local = s.local_mesh(&mesh);
                    let off = s.offset(&mesh);
                    let bc = electrode_dirichlet(&local, &s.local_electrodes(off, &electrodes));
                    for n in 0..local.n_p2() {
                        let g = s.global_node(n);
                        assert_eq!(
                            bc.fixed[n], global.fixed[g],
                            "{file} {cells:?} rank {r} of {p}"
                        );
                        if bc.fixed[n] {
                            assert_eq!(bc.value[n], global.value[g]);
                        }
                    }
                }
            }
        }
    }

    /// The P1 maps: every vertex has exactly one owner, the P1 halo's received vertices are
    /// what the neighbour sends (the same global vertices, in order), and every column of an
    /// owned row of the global P1 Laplacian, divergence and gradient is a local vertex or node.
    #[test]
    fn the_p1_vertices_have_one_owner_and_their_rows_are_local() {
        let mesh_of_cells = |c: [usize; 3]| Mesh::uniform([1.0, 1.5, 2.0], c);
        for (cells, p) in cases() {
            let mesh = mesh_of_cells(cells);
            let th = depsim::stokes::taylor_hood_matrices(&mesh, 1.0, 1.0);
            let gp1 = |s: &Slab, v: usize| -> usize {
                let q = mesh.p2_coords(s.global_node(s.p2_of_p1(v)));
                mesh.p1_index([q[0] / 2, q[1] / 2, q[2] / 2])
            };
            let mut owners = vec![0usize; mesh.n_p1()];
            let slabs: Vec<Slab> = (0..p).map(|r| Slab::new(cells, p, r).unwrap()).collect();
            for (r, s) in slabs.iter().enumerate() {
                let local = s.local_mesh(&mesh);
                assert_eq!(local.p1_dims(), s.local_p1_dims());
                let mut have = vec![false; mesh.n_p1()];
                for v in 0..local.n_p1() {
                    assert_eq!(s.p1_of_p2(s.p2_of_p1(v)), Some(v));
                    have[gp1(s, v)] = true;
                }
                let mut have2 = vec![false; mesh.n_p2()];
                for n in 0..s.local_nodes() {
                    have2[s.global_node(n)] = true;
                }
                for v in s.p1_owned_runs().into_iter().flatten() {
                    let g = gp1(s, v);
                    owners[g] += 1;
                    assert!(th.lp.row_cols(g).iter().all(|&c| have[c as usize]));
                    assert!(th.b[0].row_cols(g).iter().all(|&c| have2[c as usize]));
                }
                let bt = th.b[1].transpose();
                for n in s.owned_runs().into_iter().flatten() {
                    let g = s.global_node(n);
                    assert!(bt.row_cols(g).iter().all(|&c| have[c as usize]));
                }
                let h = s.p1_halo();
                if r + 1 < p {
                    let (t, ht) = (&slabs[r + 1], slabs[r + 1].p1_halo());
                    let up: Vec<usize> = h.send_up.iter().map(|&v| gp1(s, v)).collect();
                    let down: Vec<usize> = ht.recv_down.iter().map(|&v| gp1(t, v)).collect();
                    assert_eq!(up, down);
                    let up: Vec<usize> = h.recv_up.iter().map(|&v| gp1(s, v)).collect();
                    let down: Vec<usize> = ht.send_down.iter().map(|&v| gp1(t, v)).collect();
                    assert_eq!(up, down);
                    assert!(!h.recv_up.is_empty());
                }
            }
            assert!(owners.iter().all(|&c| c == 1), "{cells:?} on {p} ranks");
        }
    }

    /// Every wall face is counted by exactly one rank, which holds all its nodes.
    #[test]
    fn every_wall_face_has_one_rank_holding_its_nodes() {
        for (cells, p) in cases() {
            let mesh = Mesh::uniform([1.0, 1.5, 2.0], cells);
            let slabs: Vec<Slab> = (0..p).map(|r| Slab::new(cells, p, r).unwrap()).collect();
            for w in depsim::scenario::Wall::ALL {
                for f in mesh.wall_faces(w) {
                    let axis = slabs[0].axis;
                    let pmin = f.iter().map(|&n| mesh.p2_coords(n)[axis]).min().unwrap();
                    let owners: Vec<&Slab> = slabs
                        .iter()
                        .filter(|s| s.owns_wall_face(w.axis(), pmin))
                        .collect();
                    assert_eq!(owners.len(), 1, "{cells:?} on {p} ranks, {w:?}");
                    assert!(f.iter().all(|&n| owners[0].local_node(n).is_some()));
                }
            }
        }
    }

    fn mesh_of(s: &Slab) -> Mesh {
        Mesh::uniform([1.0, 1.5, 2.0], s.global_cells)
    }

    /// The owned mesh's nodes are the local nodes from the first owned plane up, and its
    /// points are theirs shifted.
    #[test]
    fn the_owned_mesh_is_the_owned_planes_and_the_ghost_above() {
        for (cells, p) in cases() {
            for r in 0..p {
                let s = Slab::new(cells, p, r).unwrap();
                let mesh = mesh_of(&s);
                let (own, local) = (s.owned_mesh(&mesh), s.local_mesh(&mesh));
                let map = s.owned_mesh_nodes();
                assert_eq!(map.len(), own.n_p2());
                let shift = s.owned_offset(&mesh) - s.offset(&mesh);
                let p1 = s.owned_mesh_p1_nodes();
                assert_eq!(p1.len(), own.n_p1());
                let d = own.p1_dims();
                for (w, &v) in p1.iter().enumerate() {
                    let q = [w % d[0], (w / d[0]) % d[1], w / (d[0] * d[1])];
                    assert_eq!(map[own.p1_to_p2(q)], s.p2_of_p1(v));
                }
                for (n, &l) in map.iter().enumerate() {
                    let (x, y) = (own.p2_point(n), local.p2_point(l));
                    let d = (0..3).map(|k| y[k] - x[k]).collect::<Vec<_>>();
                    assert!(d.iter().enumerate().all(|(k, &d)| {
                        let want = if k == s.axis { shift } else { 0.0 };
                        (d - want).abs() < 1e-14
                    }));
                }
            }
        }
    }

    #[test]
    fn the_local_mesh_is_the_global_one_shifted() {
        let mesh = Mesh::uniform([1.0, 1.5, 2.0], [2, 3, 5]);
        let s = Slab::new([2, 3, 5], 2, 1).unwrap();
        assert_eq!(s.cells, 2..5);
        assert_eq!(s.local_cells, 0..5);
        assert_eq!(s.offset(&mesh), 0.0);
        let s = Slab::new([2, 3, 9], 3, 2).unwrap();
        assert_eq!((s.cells.clone(), s.local_cells.clone()), (6..9, 4..9));
        let mesh = mesh_of(&s);
        let local = s.local_mesh(&mesh);
        let off = s.offset(&mesh);
        assert!((off - 8.0 / 9.0).abs() < 1e-15);
        for n in 0..local.n_p2() {
            let (x, y) = (local.p2_point(n), mesh.p2_point(s.global_node(n)));
            assert!((x[2] + off - y[2]).abs() < 1e-14 && x[0] == y[0] && x[1] == y[1]);
        }
    }

    /// Each rank's field recovered on its field mesh from its local nodes and the planes the
    /// rank above sends ([`Slab::field_halo`]) is the global recovery at the nodes of its owned
    /// cells, the field sampled in those cells the global field's sample there, for a real
    /// and an AC potential, on uniform and graded lines cut along x and z. The planes the
    /// field mesh holds no potential on are NaN: a block reading one shows.
    #[test]
    fn the_field_recovered_on_each_slab_is_the_global_recovery_in_its_cells() {
        use depsim::electrostatics::FieldSolution;
        use depsim::forces::CentreField;
        let graded = |n: usize, len: f64| {
            let mut x = vec![0.0];
            for i in 0..n {
                x.push(x[i] + len / n as f64 * (1.0 + 0.3 * ((i % 3) as f64 - 1.0)));
            }
            let l = x[n];
            AxisLines::from_lines(x.iter().map(|v| v * len / l).collect()).unwrap()
        };
        let meshes = [
            Mesh::uniform([1.2e-3, 0.5e-3, 0.4e-3], [12, 5, 4]),
            Mesh::new([graded(5, 0.5e-3), graded(4, 0.4e-3), graded(11, 1.1e-3)]),
        ];
        for g in &meshes {
            let cells = g.cells();
            let re: Vec<f64> = (0..g.n_p2())
                .map(|n| {
                    let x = g.p2_point(n).map(|v| v * 1e3);
                    (3.0 * x[0]).sin() * (2.0 * x[1]).cosh() + x[0] * x[2] * x[2]
                })
                .collect();
            let im: Vec<f64> = (0..g.n_p2())
                .map(|n| {
                    let x = g.p2_point(n).map(|v| v * 1e3);
                    (x[2] - x[1]).exp() - x[0] * x[1]
                })
                .collect();
            let whole = [
                FieldSolution::recover(g, &re, &[]),
                FieldSolution::recover_complex(g, &re, &im, &[]),
            ];
            let scale = |v: &[[f64; 3]]| {
                v.iter()
                    .map(|a| a.iter().map(|x| x.abs()).fold(0.0, f64::max))
                    .fold(0.0, f64::max)
            };
            let axis = slab_axis(cells);
            for ranks in 1..=max_ranks(cells[axis]) {
                let slabs: Vec<Slab> = (0..ranks)
                    .map(|r| Slab::new(cells, ranks, r).unwrap())
                    .collect();
                for s in &slabs {
                    let fdims = s.field_dims();
                    let global_of_field = |n: usize| field_global(s, n);
                    let fill = |v: &[f64]| slab_potential(&slabs, s.rank, v);
                    let fm = s.field_mesh(g);
                    let parts = [
                        FieldSolution::recover(&fm, &fill(&re), &[]),
                        FieldSolution::recover_complex(&fm, &fill(&re), &fill(&im), &[]),
                    ];
                    for (w, f) in whole.iter().zip(&parts) {
                        let (se, sg) = (scale(&w.e), scale(&w.grad_e2));
                        let planes = 2 * s.cells.start..=2 * s.cells.end;
                        let mut worst = [0.0f64; 3];
                        // NaN (a plane without potential read) counts as worst.
                        let up = |w: &mut f64, d: f64| {
                            *w = if d.is_nan() { f64::INFINITY } else { w.max(d) }
                        };
                        for n in 0..fm.n_p2() {
                            let q = [
                                n % fdims[0],
                                (n / fdims[0]) % fdims[1],
                                n / (fdims[0] * fdims[1]),
                            ][axis];
                            if !planes.contains(&(q + 2 * s.local_cells.start)) {
                                continue;
                            }
                            let gn = global_of_field(n);
                            for k in 0..3 {
                                up(&mut worst[0], (f.e[n][k] - w.e[gn][k]).abs() / se);
                                up(
                                    &mut worst[1],
                                    (f.grad_e2[n][k] - w.grad_e2[gn][k]).abs() / sg,
                                );
                                if w.is_complex() {
                                    let st = scale(&w.twist);
                                    up(&mut worst[2], (f.twist[n][k] - w.twist[gn][k]).abs() / st);
                                }
                            }
                        }
                        assert!(
                            worst.iter().all(|&d| d <= 1e-13),
                            "{ranks} ranks, rank {}: {worst:?}",
                            s.rank
                        );
                        // Samples in the owned cells, located on the global mesh.
                        for t in 0..40 {
                            let u = |k: usize, a: f64| (t as f64 * a + 0.37 * k as f64).fract();
                            let mut x: [f64; 3] = std::array::from_fn(|k| {
                                u(k, [0.618, 0.414, 0.732][k]) * g.size()[k]
                            });
                            let lo = g.axes[axis].lines[s.cells.start];
                            let hi = g.axes[axis].lines[s.cells.end];
                            x[axis] = lo + u(3, 0.577) * (hi - lo);
                            if t == 0 {
                                x[axis] = lo;
                            }
                            let loc = g.locate(x).unwrap();
                            assert!(s.cells.contains(&loc.cell[axis]));
                            let nodes = fm.tet_nodes(s.field_cell(loc.cell), loc.tet);
                            let a = CentreField::sample_in(f, x, &nodes, loc.bary);
                            let b = CentreField::sample(w, x).unwrap();
                            let d = |p: [f64; 3], q: [f64; 3], sc: f64| {
                                (0..3).map(|k| (p[k] - q[k]).abs() / sc).fold(0.0, f64::max)
                            };
                            assert!(
                                d(a.field.e, b.field.e, se) <= 1e-13
                                    && d(a.field.grad_e2, b.field.grad_e2, sg) <= 1e-13
                            );
                            assert_eq!(a.twist.is_some(), b.twist.is_some());
                            if let (Some(p), Some(q)) = (a.twist, b.twist) {
                                assert!(d(p, q, scale(&w.twist)) <= 1e-13);
                            }
                            assert!(
                                (a.field.phi - b.field.phi).abs()
                                    <= 1e-13 * re.iter().fold(0.0f64, |m, v| m.max(v.abs()))
                            );
                        }
                    }
                }
            }
        }
    }

    /// The global P2 node of node `n` of slab `s`'s field mesh.
    fn field_global(s: &Slab, n: usize) -> usize {
        let f = s.field_dims();
        let mut p = [n % f[0], (n / f[0]) % f[1], n / (f[0] * f[1])];
        p[s.axis] += 2 * s.local_cells.start;
        let d = s.global_dims();
        p[0] + d[0] * (p[1] + d[1] * p[2])
    }

    /// The global field `v` on rank `r`'s field mesh as the ranks would hold it: its local
    /// nodes but the lowest pair of planes below the ghosts (never read), then the planes the
    /// rank above sends ([`Slab::field_halo`]); NaN elsewhere, so that a read of them shows.
    fn slab_potential(slabs: &[Slab], r: usize, v: &[f64]) -> Vec<f64> {
        let s = &slabs[r];
        let mut x = vec![f64::NAN; s.field_dims().iter().product()];
        let skip = if s.rank > 0 { 2 } else { 0 };
        let l = s.local_dims();
        for (n, &f) in s.field_nodes_of_local().iter().enumerate() {
            let q = [n % l[0], (n / l[0]) % l[1], n / (l[0] * l[1])][s.axis];
            if q >= skip {
                x[f] = v[s.global_node(n)];
            }
        }
        if !s.is_last() {
            let up = &slabs[r + 1];
            let (sent, recv) = (up.field_halo().send_down, s.field_halo().recv_up);
            assert_eq!(sent.len(), recv.len());
            for (&a, &b) in sent.iter().zip(&recv) {
                assert_eq!(field_global(s, b), field_global(up, a));
                x[b] = v[field_global(up, a)];
            }
        }
        x
    }

    /// With particles (the recovery in two halves, E exchanged between them as
    /// `depsim_mpi::field` does: [`Slab::field_e_halo`]) each slab's field at the nodes of
    /// its owned cells is the global recovery's: two spheres, one across a cut of 2 and 3
    /// ranks, on a mesh cut along x.
    #[test]
    fn with_particles_each_slabs_field_is_the_global_recovery_in_its_cells() {
        use depsim::electrostatics::FieldSolution;
        use depsim::fem::Sphere;
        let g = Mesh::uniform([1.2e-3, 0.5e-3, 0.4e-3], [12, 5, 4]);
        let cells = g.cells();
        let spheres = [
            Sphere {
                center: [0.6e-3, 0.25e-3, 0.2e-3],
                radius: 0.12e-3,
                eps: 2.0,
            },
            Sphere {
                center: [0.41e-3, 0.2e-3, 0.17e-3],
                radius: 0.08e-3,
                eps: 4.0,
            },
        ];
        let re: Vec<f64> = (0..g.n_p2())
            .map(|n| {
                let x = g.p2_point(n).map(|v| v * 1e3);
                let inside = spheres.iter().any(|s| {
                    (0..3)
                        .map(|k| (x[k] * 1e-3 - s.center[k]).powi(2))
                        .sum::<f64>()
                        < s.radius * s.radius
                });
                (3.0 * x[0]).sin() * (2.0 * x[1]).cosh()
                    + x[0] * x[2] * x[2]
                    + if inside { 0.3 * x[1] } else { 0.0 }
            })
            .collect();
        let whole = FieldSolution::recover(&g, &re, &spheres);
        let scale = |v: &[[f64; 3]]| v.iter().flatten().fold(0.0f64, |m, x| m.max(x.abs()));
        let (se, sg) = (scale(&whole.e), scale(&whole.grad_e2));
        let axis = slab_axis(cells);
        for ranks in 1..=max_ranks(cells[axis]) {
            let slabs: Vec<Slab> = (0..ranks)
                .map(|r| Slab::new(cells, ranks, r).unwrap())
                .collect();
            let local: Vec<(Mesh, Vec<f64>, Vec<Sphere>)> = slabs
                .iter()
                .map(|s| {
                    let moved = s.local_spheres(s.offset(&g), &spheres);
                    (s.field_mesh(&g), slab_potential(&slabs, s.rank, &re), moved)
                })
                .collect();
            let e: Vec<Vec<[f64; 3]>> = local
                .iter()
                .map(|(m, phi, sp)| FieldSolution::recover_e_averaged(m, phi, sp))
                .collect();
            for (r, s) in slabs.iter().enumerate() {
                let mut er = e[r].clone();
                let h = s.field_e_halo();
                if r + 1 < ranks {
                    for (&a, &b) in slabs[r + 1].field_e_halo().send_down.iter().zip(&h.recv_up) {
                        er[b] = e[r + 1][a];
                    }
                }
                if r > 0 {
                    for (&a, &b) in slabs[r - 1].field_e_halo().send_up.iter().zip(&h.recv_down) {
                        assert_eq!(field_global(&slabs[r - 1], a), field_global(s, b));
                        er[b] = e[r - 1][a];
                    }
                }
                let (m, phi, sp) = &local[r];
                let f = FieldSolution::recover_with_e(m, phi, sp, er);
                let planes = 2 * s.cells.start..=2 * s.cells.end;
                let fd = s.field_dims();
                let mut worst = [0.0f64; 2];
                for n in 0..m.n_p2() {
                    let q = [n % fd[0], (n / fd[0]) % fd[1], n / (fd[0] * fd[1])][axis];
                    if !planes.contains(&(q + 2 * s.local_cells.start)) {
                        continue;
                    }
                    let gn = field_global(s, n);
                    for k in 0..3 {
                        for (w, d) in worst.iter_mut().zip([
                            (f.e[n][k] - whole.e[gn][k]).abs() / se,
                            (f.grad_e2[n][k] - whole.grad_e2[gn][k]).abs() / sg,
                        ]) {
                            *w = if d.is_nan() { f64::INFINITY } else { w.max(d) };
                        }
                    }
                }
                assert!(
                    worst.iter().all(|&d| d <= 1e-13),
                    "{ranks} ranks, rank {r}: {worst:?}"
                );
            }
        }
    }
}
