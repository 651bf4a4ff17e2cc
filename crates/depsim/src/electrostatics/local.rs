//! Local defect correction before a warm re-solve: when a particle moves a little, the residual
//! of the previous potential under the new matrix lives only in the rows of the cells the
//! particle touched (old or new position). A few Jacobi-preconditioned CG iterations on the
//! box of P2 nodes around the particle (its cells plus `margin` cells each way, zero correction
//! on the box's faces inside the domain) remove most of it before the global multigrid CG
//! starts: what is left sits on the box's faces, where the field change has decayed.
//!
//! Measured on the DEP cage at 32x16x32 cells (a = 1.6 cells, a move of a tenth of a cell, the
//! move of `depsim bench`): the global residual before CG falls 2.4x / 8.5x / 20x / 37x / 55x
//! with a margin of 0 / 1 / 2 / 3 / 4 cells (343 / 1331 / 3375 / 6859 / 12167 box nodes, 14 /
//! 21 / 24 / 29 / 32 local iterations; 0.8 / 2.4 / 5.7 ms at margins 1 / 2 / 3 in a loaded
//! first measurement, 3.9 ms at 3 in a quiet one with the step table below), and
//! the warm re-solve needs 3 global iterations instead of 4 from a margin of 1 on; with a
//! margin of 3 and the warm smoother one degree higher, 2 (`PotentialOptions`;
//! docs/BENCHMARKS.md). A local tolerance of 1e-1 instead of 1e-2 gave 3 iterations again.
//!
//! Why by hand: it is a subdomain solve on an index box of this lattice, a few dozen lines; the
//! local matrix is the global one's rows restricted to the box, extracted in order (the box's
//! lexicographic node order is the global one's restricted, so the columns stay sorted).

use crate::fem::Sphere;
use crate::linalg::cg::{pcg, CgParams, CgWorkspace, Jacobi};
use crate::linalg::csr::Csr;
use crate::mesh::Mesh;

/// Relative reduction of the local residual the local CG aims at: the global multigrid CG
/// takes over from there, so a rough local solve is enough (1e-2: 29 local iterations at a
/// margin of 3 in the measurement above; the global residual is then limited by the box faces,
/// not by the local solve; 1e-1 was too rough, see above).
const LOCAL_RTOL: f64 = 1e-2;
/// Local CG iterations at most (a correction that has not converged is still applied: any
/// change of the start is corrected by the global solve; this only bounds the cost).
const LOCAL_MAX_ITER: usize = 100;

/// A box of more than this fraction (1/MAX_SHARE) of the mesh's nodes is not corrected (its
/// local iterations would cost about as much as the global iteration they save: at 16x8x16
/// cells the margin-3 box of the cage particle is 18 % of the nodes and still saves one).
const MAX_SHARE: usize = 4;

/// Inclusive half-grid (P2 node) index ranges of a correction box.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct NodeBox {
    pub lo: [usize; 3],
    pub hi: [usize; 3],
}

impl NodeBox {
    /// The box around the cells that `spheres` (a particle's old and new positions) reach,
    /// widened by `margin` cells each way and clipped to the mesh. Its nodes are those strictly
    /// inside the widened cell box, plus those on the domain's walls where the box meets them
    /// (natural or Dirichlet rows there are solved too; Dirichlet rows keep a zero correction).
    pub fn around(mesh: &Mesh, spheres: &[Sphere], margin: usize) -> NodeBox {
        let mut lo = [0usize; 3];
        let mut hi = [0usize; 3];
        for k in 0..3 {
            let ax = &mesh.axes[k];
            let n = ax.cells();
            let (mut a, mut b) = (f64::INFINITY, f64::NEG_INFINITY);
            for s in spheres {
                a = a.min(s.center[k] - s.radius);
                b = b.max(s.center[k] + s.radius);
            }
            let c0 = ax.locate(a.max(0.0)).map(|x| x.0).unwrap_or(0);
            let c1 = ax.locate(b.min(ax.length())).map(|x| x.0).unwrap_or(n - 1);
            let c0 = c0.saturating_sub(margin);
            let c1 = (c1 + margin).min(n - 1);
            lo[k] = if c0 == 0 { 0 } else { 2 * c0 + 1 };
            hi[k] = if c1 == n - 1 { 2 * n } else { 2 * c1 + 1 };
        }
        NodeBox { lo, hi }
    }

    /// The box widened by `by` nodes each way, clipped to the mesh's nodes.
    pub fn grown(&self, mesh: &Mesh, by: usize) -> NodeBox {
        let d = mesh.p2_dims();
        NodeBox {
            lo: [0, 1, 2].map(|k| self.lo[k].saturating_sub(by)),
            hi: [0, 1, 2].map(|k| (self.hi[k] + by).min(d[k] - 1)),
        }
    }

    /// Calls `f` with the index of every node of the box (lexicographic, x fastest).
    pub fn for_each_node(&self, mesh: &Mesh, mut f: impl FnMut(usize)) {
        for z in self.lo[2]..=self.hi[2] {
            for y in self.lo[1]..=self.hi[1] {
                for x in self.lo[0]..=self.hi[0] {
                    f(mesh.p2_index([x, y, z]));
                }
            }
        }
    }

    /// Whether the two boxes share a node.
    pub fn meets(&self, other: &NodeBox) -> bool {
        (0..3).all(|k| self.lo[k] <= other.hi[k] && other.lo[k] <= self.hi[k])
    }

    fn dims(&self) -> [usize; 3] {
        [0, 1, 2].map(|k| self.hi[k] - self.lo[k] + 1)
    }

    pub fn nodes(&self) -> usize {
        self.dims().iter().product()
    }
}

/// What one local correction did.
#[derive(Clone, Copy, Debug, Default)]
pub(super) struct LocalInfo {
    pub nodes: usize,
    pub iterations: usize,
}

/// Buffers of the local correction, kept between steps.
#[derive(Default)]
pub(super) struct LocalCorrector {
    a: Csr,
    r: Vec<f64>,
    d: Vec<f64>,
    ws: Option<CgWorkspace>,
    /// Lattice steps (dx, dy, dz), each in -2..=2, of every column offset `c - row` a P2 row
    /// can have, at `offset + omax` (built for the node dimensions `dims`): the box's local
    /// column indices without three divisions per entry (the margin-3 correction at 32x16x32,
    /// median of 21 one after the other: 4.59 ms with the divisions, 3.86 ms without).
    steps: Vec<[i8; 3]>,
    omax: usize,
    dims: [usize; 3],
    /// What the last [`LocalCorrector::solve_box`] did (0 iterations: no correction to add).
    pub info: LocalInfo,
}

impl LocalCorrector {
    /// The step table for a lattice of `dims` nodes (P2 rows reach two nodes each way);
    /// false when an axis has fewer than 5 nodes (one cell), where offsets are ambiguous.
    fn set_dims(&mut self, dims: [usize; 3]) -> bool {
        if dims.iter().any(|&n| n < 5) {
            return false;
        }
        if self.dims == dims && !self.steps.is_empty() {
            return true;
        }
        let (d0, d1) = (dims[0] as isize, dims[1] as isize);
        let omax = (2 + 2 * d0 + 2 * d0 * d1) as usize;
        self.steps = vec![[0; 3]; 2 * omax + 1];
        for oz in -2isize..=2 {
            for oy in -2isize..=2 {
                for ox in -2isize..=2 {
                    let o = ox + d0 * (oy + d1 * oz);
                    self.steps[(o + omax as isize) as usize] = [ox as i8, oy as i8, oz as i8];
                }
            }
        }
        self.omax = omax;
        self.dims = dims;
        true
    }

    /// `phi += d` on the box's nodes, `d` an approximate solution of `A_bb d = (b - A phi)_b`
    /// with `A_bb` the rows and columns of `sys` on the box (zero correction outside):
    /// [`LocalCorrector::solve_box`] then [`LocalCorrector::apply`].
    #[cfg(test)]
    pub fn correct(
        &mut self,
        mesh: &Mesh,
        sys: &Csr,
        b: &[f64],
        phi: &mut [f64],
        bx: &NodeBox,
    ) -> LocalInfo {
        self.solve_box(mesh, sys, b, phi, bx);
        self.apply(mesh, phi, bx);
        self.info
    }

    /// `d` of [`LocalCorrector::correct`] for the current `phi`, kept for `apply`, and what
    /// it took in `self.info` (0 iterations: no correction); reads `phi` only on the box and
    /// the one node around it (the box's rows; a face inside the domain lies on a cell's
    /// mid-plane, whose nodes couple one step out).
    pub fn solve_box(&mut self, mesh: &Mesh, sys: &Csr, b: &[f64], phi: &[f64], bx: &NodeBox) {
        self.info = LocalInfo::default();
        if !self.restrict(mesh, sys, bx) {
            return;
        }
        self.r.clear();
        bx.for_each_node(mesh, |g| self.r.push(b[g] - sys.row_dot(g, phi)));
        let iterations = self.local_solve(bx.nodes());
        self.info = LocalInfo {
            nodes: bx.nodes(),
            iterations,
        };
    }

    /// `self.a` = the rows and columns of `sys` on the box (box order, x fastest); false
    /// (nothing built) for a box too large to pay (a particle near most of the mesh costs as
    /// much as global iterations) or a mesh of one cell along an axis (no step table).
    fn restrict(&mut self, mesh: &Mesh, sys: &Csr, bx: &NodeBox) -> bool {
        if bx.nodes() > mesh.n_p2() / MAX_SHARE || !self.set_dims(mesh.p2_dims()) {
            return false;
        }
        restrict_into(&self.steps, self.omax, mesh, sys, bx, &mut self.a);
        true
    }

    /// `self.d` = an approximate solution of `self.a d = self.r` (Jacobi CG from zero to
    /// [`LOCAL_RTOL`]); the iterations, 0 when the solve broke down or went non-finite (a
    /// correction that stopped early is still a correction; one that broke down, which it
    /// cannot on an SPD matrix short of rounding, is dropped).
    fn local_solve(&mut self, n: usize) -> usize {
        self.d.clear();
        self.d.resize(n, 0.0);
        let ws = self.ws.get_or_insert_with(|| CgWorkspace::new(n));
        let mut jacobi = Jacobi::new(&self.a);
        let params = CgParams {
            rtol: LOCAL_RTOL,
            atol: 0.0,
            max_iter: LOCAL_MAX_ITER,
            ..CgParams::default()
        };
        let iterations = match pcg(&self.a, &mut jacobi, &self.r, &mut self.d, &params, ws) {
            Ok(info) => info.iterations,
            Err(crate::linalg::cg::SolveError::NoConvergence { iterations, .. }) => iterations,
            Err(_) => 0,
        };
        if self.d.iter().all(|v| v.is_finite()) {
            iterations
        } else {
            0
        }
    }

    /// `phi += d` on the box (nothing if the last solve made no correction).
    pub fn apply(&self, mesh: &Mesh, phi: &mut [f64], bx: &NodeBox) {
        if self.info.iterations == 0 {
            return;
        }
        let mut l = 0;
        for z in bx.lo[2]..=bx.hi[2] {
            for y in bx.lo[1]..=bx.hi[1] {
                for x in bx.lo[0]..=bx.hi[0] {
                    phi[mesh.p2_index([x, y, z])] += self.d[l];
                    l += 1;
                }
            }
        }
    }
}

/// The corrections of `boxes` (one corrector each in `local`) on `state`: `solve` reads the
/// state on a box and the one node around it, `apply` writes it on the box. Boxes none of
/// which meets another's shell are solved from the same state side by side (two particles on
/// two threads), which gives the bits one after the other would; otherwise one after the
/// other, each from the state the ones before left. The real and the complex potential share
/// this order.
pub(super) fn correct_boxes<L: Send, S: Sync>(
    mesh: &Mesh,
    boxes: &[NodeBox],
    local: &mut [L],
    state: &mut S,
    solve: impl Fn(&mut L, &S, &NodeBox) + Sync,
    apply: impl Fn(&L, &mut S, &NodeBox),
) {
    use rayon::prelude::*;
    let m = boxes.len();
    let independent = (0..m).all(|j| (j + 1..m).all(|k| !boxes[j].meets(&boxes[k].grown(mesh, 1))));
    let local = &mut local[..m];
    if independent {
        let st = &*state;
        local
            .par_iter_mut()
            .zip(boxes.par_iter())
            .for_each(|(lc, bx)| solve(lc, st, bx));
        for (lc, bx) in local.iter().zip(boxes) {
            apply(lc, state, bx);
        }
    } else {
        for (lc, bx) in local.iter_mut().zip(boxes) {
            solve(lc, state, bx);
            apply(lc, state, bx);
        }
    }
}

/// The boxes of a move from `old` to `new` spheres, pushed onto `moved`: for each particle
/// that moved one box around both positions, or one around each when the move is long enough
/// for that to be smaller; a box around every new sphere when the count changed.
pub(super) fn queue_moves(
    mesh: &Mesh,
    old: &[Sphere],
    new: &[Sphere],
    margin: usize,
    moved: &mut Vec<NodeBox>,
) {
    if old.len() != new.len() {
        moved.extend(new.iter().map(|s| NodeBox::around(mesh, &[*s], margin)));
        return;
    }
    for (o, n) in old.iter().zip(new) {
        if o.center != n.center || o.radius != n.radius {
            let both = NodeBox::around(mesh, &[*o, *n], margin);
            let a = NodeBox::around(mesh, &[*o], margin);
            let b = NodeBox::around(mesh, &[*n], margin);
            if both.nodes() <= a.nodes() + b.nodes() {
                moved.push(both);
            } else {
                moved.push(a);
                moved.push(b);
            }
        }
    }
}

/// The local correction of the complex potential (`super::ac`): the conjugate block system
/// `[K', -K''; K'', K'] [x; y] = [f; g]` (x = Re phi, y = -Im phi) restricted to the box,
/// approximately solved by [`AC_LOCAL_SWEEPS`] Richardson sweeps with the PRESB
/// preconditioner, the box's K' + K'' solved by the same Jacobi CG as the real correction:
/// h = C(f + g), dy = C(g - K'' h), dx = h - dy. PRESB's spectrum lies in [1/2, 1] for any
/// loss tangent (`super::ac`), so each sweep at least halves the error; GMRES takes over from
/// there.
/// PRESB sweeps of the complex local correction. Measured on the electrorotation cage at
/// 16x8x16 cells (a = 1.6 cells moved by a tenth of a cell, margin 1;
/// `ac::tests::a_moved_particle_re_solved_warm_is_the_fresh_cold_solve`): the residual GMRES
/// starts from falls 1.5x / 3.6x / 6.7x / 9.1x / 10.2x after 1 / 2 / 3 / 4 / 10 sweeps (the
/// last the box faces' limit; the real correction's is 8.5x at this margin). In the coupled
/// step at 32x16x32 (`depsim bench --step --field ac`, margin 3) 1 / 3 / 6 sweeps left 5 / 3
/// / 2 GMRES iterations a step, the local part costing 29 / 64 / 131 ms and GMRES 0.39 /
/// 0.28 / 0.22 s (the machine loaded by other jobs): 3 is about as fast as 6 at half the
/// local work.
const AC_LOCAL_SWEEPS: usize = 3;

#[derive(Default)]
pub(super) struct AcLocalCorrector {
    /// K' + K'' on the box, its right-hand side and solution buffers.
    sum: LocalCorrector,
    /// K'' on the box.
    ks: Csr,
    g: Vec<f64>,
    dx: Vec<f64>,
    dy: Vec<f64>,
    /// What the last [`AcLocalCorrector::solve_box`] did (0 iterations: no correction).
    pub info: LocalInfo,
}

impl AcLocalCorrector {
    /// The correction of the box for the current potential (`re`, `im`: its real and
    /// imaginary parts; `b`: the block right-hand side `[f; g]`; `sum`: K' + K''), kept for
    /// `apply`. Reads the potential on the box and the one node around it.
    #[allow(clippy::too_many_arguments)]
    pub fn solve_box(
        &mut self,
        mesh: &Mesh,
        sum: &Csr,
        kr: &Csr,
        ks: &Csr,
        b: &[f64],
        re: &[f64],
        im: &[f64],
        bx: &NodeBox,
    ) {
        self.info = LocalInfo::default();
        if !self.sum.restrict(mesh, sum, bx) {
            return;
        }
        restrict_into(&self.sum.steps, self.sum.omax, mesh, ks, bx, &mut self.ks);
        let n2 = mesh.n_p2();
        let n = bx.nodes();
        // f - (K' x - K'' y) and g - (K'' x + K' y) with x = re, y = -im.
        let (r, g) = (&mut self.sum.r, &mut self.g);
        r.clear();
        g.clear();
        bx.for_each_node(mesh, |i| {
            let (krr, kri) = (kr.row_dot(i, re), kr.row_dot(i, im));
            let (ksr, ksi) = (ks.row_dot(i, re), ks.row_dot(i, im));
            r.push(b[i] - krr - ksi);
            g.push(b[n2 + i] - ksr + kri);
        });
        // Richardson sweeps with PRESB on the box residual [f; g]: h = C(f + g),
        // dy = C(g - K'' h), dx = h - dy, then the residual of the block system updated.
        let f0 = self.sum.r.clone();
        let g0 = self.g.clone();
        let (mut f, mut gg) = (f0.clone(), g0.clone());
        self.dx.clear();
        self.dx.resize(n, 0.0);
        self.dy.clear();
        self.dy.resize(n, 0.0);
        let mut total = 0;
        for sweep in 0..AC_LOCAL_SWEEPS {
            if sweep > 0 {
                // f = f0 - (K' dx - K'' dy), g = g0 - (K'' dx + K' dy) on the box.
                for l in 0..n {
                    let (a, b) = (
                        self.sum.a.row_dot(l, &self.dx),
                        self.sum.a.row_dot(l, &self.dy),
                    );
                    let (c, d) = (self.ks.row_dot(l, &self.dx), self.ks.row_dot(l, &self.dy));
                    // K' = (K' + K'') - K''.
                    f[l] = f0[l] - ((a - c) - d);
                    gg[l] = g0[l] - (c + (b - d));
                }
            }
            self.sum.r.clear();
            self.sum.r.extend(f.iter().zip(&gg).map(|(a, b)| a + b));
            let it_h = self.sum.local_solve(n);
            if it_h == 0 {
                break;
            }
            let h = std::mem::take(&mut self.sum.d);
            self.sum.r.clear();
            for l in 0..n {
                self.sum.r.push(gg[l] - self.ks.row_dot(l, &h));
            }
            let it_y = self.sum.local_solve(n);
            if it_y == 0 {
                break;
            }
            for l in 0..n {
                self.dy[l] += self.sum.d[l];
                self.dx[l] += h[l] - self.sum.d[l];
            }
            total += it_h + it_y;
        }
        self.info = LocalInfo {
            nodes: n,
            iterations: total,
        };
    }

    /// The correction added on the box: `re += dx`, `im -= dy` (nothing if the last solve
    /// made none).
    pub fn apply(&self, mesh: &Mesh, re: &mut [f64], im: &mut [f64], bx: &NodeBox) {
        if self.info.iterations == 0 {
            return;
        }
        let mut l = 0;
        bx.for_each_node(mesh, |i| {
            re[i] += self.dx[l];
            im[i] -= self.dy[l];
            l += 1;
        });
    }
}

/// `out` = the rows and columns of `sys` on the box `bx` (box order, x fastest), with the
/// step table `steps` (offset `omax`) of [`LocalCorrector::set_dims`] for the mesh's nodes.
fn restrict_into(
    steps: &[[i8; 3]],
    omax: usize,
    mesh: &Mesh,
    sys: &Csr,
    bx: &NodeBox,
    out: &mut Csr,
) {
    let d = bx.dims();
    let omax = omax as isize;
    // The local index of column c of the row at lattice point p (local index l).
    let local = |g: usize, c: usize, p: [usize; 3], l: usize| -> Option<u32> {
        let st = steps[(c as isize - g as isize + omax) as usize];
        for k in 0..3 {
            let q = p[k] as isize + st[k] as isize;
            if q < bx.lo[k] as isize || q > bx.hi[k] as isize {
                return None;
            }
        }
        let dl = st[0] as isize + d[0] as isize * (st[1] as isize + d[1] as isize * st[2] as isize);
        Some((l as isize + dl) as u32)
    };
    out.reset_square(bx.nodes());
    let mut l = 0;
    for z in bx.lo[2]..=bx.hi[2] {
        for y in bx.lo[1]..=bx.hi[1] {
            for x in bx.lo[0]..=bx.hi[0] {
                let g = mesh.p2_index([x, y, z]);
                for pos in sys.row_ptr[g]..sys.row_ptr[g + 1] {
                    let c = sys.col_idx[pos] as usize;
                    if let Some(lc) = local(g, c, [x, y, z], l) {
                        out.col_idx.push(lc);
                        out.vals.push(sys.vals[pos]);
                    }
                }
                out.row_ptr.push(out.col_idx.len());
                l += 1;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::electrostatics::{scenario_spheres, Electrostatics, PotentialOptions};

    /// The box matrix from the step table is the global matrix restricted to the box, found
    /// the slow way (each column's lattice coordinates by division), for a box inside the mesh
    /// and one at a wall.
    #[test]
    fn the_box_matrix_is_the_restriction_of_the_global_one() {
        let mut sc =
            crate::scenario::Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO)
                .unwrap();
        sc.domain.cells = [16, 8, 16];
        let es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        let (mesh, sys) = (&es.mesh, es.system_matrix());
        let mut near_wall = scenario_spheres(&sc)[0];
        near_wall.center[0] = 0.06e-3;
        for sphere in [scenario_spheres(&sc)[0], near_wall] {
            let bx = NodeBox::around(mesh, &[sphere], 1);
            let mut lc = LocalCorrector::default();
            let mut phi = es.phi.clone();
            let b = vec![0.0; phi.len()];
            lc.correct(mesh, sys, &b, &mut phi, &bx);
            let d = bx.dims();
            let mut rows = 0;
            for z in bx.lo[2]..=bx.hi[2] {
                for y in bx.lo[1]..=bx.hi[1] {
                    for x in bx.lo[0]..=bx.hi[0] {
                        let g = mesh.p2_index([x, y, z]);
                        let mut want = vec![];
                        for (pos, &c) in sys.row_cols(g).iter().enumerate() {
                            let p = mesh.p2_coords(c as usize);
                            if (0..3).all(|k| p[k] >= bx.lo[k] && p[k] <= bx.hi[k]) {
                                let l = (p[0] - bx.lo[0])
                                    + d[0] * ((p[1] - bx.lo[1]) + d[1] * (p[2] - bx.lo[2]));
                                want.push((l as u32, sys.vals[sys.row_ptr[g] + pos]));
                            }
                        }
                        let got: Vec<(u32, f64)> =
                            lc.a.row_cols(rows)
                                .iter()
                                .copied()
                                .zip(lc.a.row_vals(rows).iter().copied())
                                .collect();
                        assert_eq!(got, want, "row {rows} of the box");
                        rows += 1;
                    }
                }
            }
            assert_eq!(rows, lc.a.nrows);
        }
    }

    /// Two boxes none of which meets the other's one-node shell, corrected from the same phi
    /// (as `Electrostatics::correct_locally` does on two threads), give the bits of one after
    /// the other; boxes one node closer (sharing shell nodes) do not, so the criterion is not
    /// looser than it must be (its tight case is the first pair here).
    #[test]
    fn independent_boxes_corrected_side_by_side_equal_one_after_the_other() {
        let mut sc =
            crate::scenario::Scenario::from_toml_str(crate::scenario::DEFAULT_FIELD_SCENARIO)
                .unwrap();
        sc.domain.cells = [24, 12, 24];
        let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).unwrap();
        es.solve(false).unwrap();
        let (mesh, sys, b) = (&es.mesh, es.system_matrix(), &es.b);
        // A start with a residual everywhere (faces inside the domain on odd indices).
        let start: Vec<f64> = (0..es.phi.len())
            .map(|i| es.phi[i] * (1.0 + 1e-3 * (((i * 7919) % 101) as f64 / 101.0 - 0.5)))
            .collect();
        let one = NodeBox {
            lo: [5, 1, 5],
            hi: [21, 23, 21],
        };
        for (gap, independent) in [(23, true), (22, false)] {
            let two = NodeBox {
                lo: [gap, 1, 7],
                hi: [gap + 16, 23, 23],
            };
            assert_eq!(!one.meets(&two.grown(mesh, 1)), independent);
            let (mut c1, mut c2) = (LocalCorrector::default(), LocalCorrector::default());
            let mut serial = start.clone();
            c1.correct(mesh, sys, b, &mut serial, &one);
            c2.correct(mesh, sys, b, &mut serial, &two);
            let mut side = start.clone();
            c1.solve_box(mesh, sys, b, &side, &one);
            c2.solve_box(mesh, sys, b, &side, &two);
            assert!(c1.info.iterations > 0 && c2.info.iterations > 0);
            c1.apply(mesh, &mut side, &one);
            c2.apply(mesh, &mut side, &two);
            let same = serial
                .iter()
                .zip(&side)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert_eq!(same, independent, "gap at node {gap}");
        }
    }
}
