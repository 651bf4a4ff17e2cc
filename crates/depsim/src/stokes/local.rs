//! Particle blocks: exact solves of the velocity operator on the nodes around each particle,
//! the second level of the MINRES velocity preconditioner ([`super::block`]).
//!
//! Why: the rigid-body penalty of [`RigidOperator`] (`kappa alpha W (I - P)` at a particle's
//! collocation points) makes the Jacobi-scaled velocity operator `D^{-1} A~` ill-conditioned
//! inside the particles. A particle's rigid motions have a Rayleigh quotient of about
//! `1 / (1 + kappa)` of the diagonal, far below the Chebyshev interval `[lambda_max / 20, 1.1
//! lambda_max]`, and the penalty on values interpolated at the surface points leaves further
//! slow local modes; a polynomial in `D^{-1} A~` damps neither, and MINRES pays for them
//! (fig. 9's particle at 32x16x32: 39 iterations per step, 26 without the penalty). An
//! additive correction by the particles' six rigid modes alone did not help (docs/BENCHMARKS.md).
//!
//! Here the operator restricted to the nodes around each particle (the particle and the cells
//! its surface passes through, whose nodes its surface points interpolate from) is solved
//! exactly: `A_p = S (x) I_3 + U Q U^T`, with `S` the scalar part (`alpha M + nu K` restricted,
//! plus the penalty's point part `kappa alpha D^T W D`) by sparse Cholesky, and the rank-6 rigid
//! part (`U = D^T W C`, `Q = G^{-1} (M_exc / dt - kappa alpha G) G^{-1}`) by the Woodbury
//! identity `A_p^{-1} = S^{-1} - Z (I + Q H)^{-1} Q U^T S^{-1}`, `Z = S^{-1} U`, `H = U^T Z`.
//! The blocks are combined with the Chebyshev polynomial as a symmetric Schwarz step: all
//! blocks on the residual (additively, so that the result does not depend on the particles'
//! order and mirror-image pairs stay mirror images), then the polynomial on the new residual,
//! then the blocks again. `B_p A~` is an `A~`-orthogonal projection; blocks sharing no matrix
//! row commute, and the sum over `c` colour classes of mutually uncoupled blocks has
//! eigenvalues in `[0, c]`, so the correction is weighted `min(1, 2/c)`, which keeps
//! `I - w sum_p B_p A~` a non-expansion; the polynomial step is a contraction in the `A~`-norm,
//! so the whole is symmetric positive definite, as MINRES requires. Should a particle's
//! collocation points interpolate from another particle's block (particles within about a
//! cell of each other), that block is no longer the exact restriction and the step uses the
//! polynomial alone.
//!
//! A block's node set is a function of where its particle is (so a run resumed from a
//! checkpoint builds the same blocks as the uninterrupted run, bit for bit): the nodes of the
//! cells the sphere meets. The symbolic analysis (the pattern of `S`, the fill-reducing
//! ordering) is redone only when that set of cells changes; each step whose blocks are all
//! exact restrictions refactorises the values (the others apply none), which allocates
//! nothing, and a re-analysis allocates nothing either once the buffers have held the largest
//! block ([`LocalBlocks::analyses`] counts them).
//!
//! Known effect, cause not found: a sphere centred on the mesh's mirror planes in shear
//! drifts off them by 1.8e-7 a in 47 steps with the blocks (1.2e-13 a without them; still
//! 7.2e-8 a without the extrapolated start and 2.3e-7 a without advection). The drift has equal x, y and z
//! parts (along the cells' split diagonal; y is a mirror direction of the shear too), and it
//! scales with the Stokes tolerance (1.3e-8 a at rtol 1e-7, 3.1e-9 a at 1e-8). One
//! application of the operator, the blocks or the whole preconditioner is mirror-equivariant to
//! rounding (unit test `particle_blocks_are_mirror_equivariant`), so the asymmetry enters
//! elsewhere in the step: rounding grows into the antisymmetric part of the iterates up to the
//! tolerance. `depsim validate flow-couette-spin` checks the drift against that tolerance
//! (rtol gamma t a); docs/VALIDATION.md.

use crate::linalg::csr::Csr;
use crate::linalg::sparse_chol::{refill, SparseCholesky};
use crate::linalg::vec3::dist;
use crate::mesh::Mesh;
use crate::particles::{invert6, RigidOperator};
use rayon::prelude::*;

/// The cells (indices, ascending) that meet the ball of radius `r` around `centre`.
fn cells_meeting(mesh: &Mesh, centre: [f64; 3], r: f64, out: &mut Vec<u32>) {
    out.clear();
    let cells = mesh.cells();
    let mut lo = [0usize; 3];
    let mut hi = [0usize; 3];
    for k in 0..3 {
        let ax = &mesh.axes[k];
        let at = |t: f64| ax.locate(t.clamp(0.0, ax.length())).map_or(0, |(i, _)| i);
        lo[k] = at(centre[k] - r);
        hi[k] = at(centre[k] + r).min(cells[k] - 1);
    }
    for cz in lo[2]..=hi[2] {
        for cy in lo[1]..=hi[1] {
            for cx in lo[0]..=hi[0] {
                let c = [cx, cy, cz];
                let (o, w) = (mesh.cell_origin(c), mesh.cell_widths(c));
                let near: [f64; 3] = std::array::from_fn(|k| centre[k].clamp(o[k], o[k] + w[k]));
                if dist(near, centre) <= r {
                    out.push(mesh.cell_index(c) as u32);
                }
            }
        }
    }
}

#[derive(Default)]
struct LocalBlock {
    /// The cells (indices) the node set was made for.
    cells: Vec<u32>,
    /// Free P2 nodes of the block (sorted) and the rows coupled to them by the matrix.
    nodes: Vec<u32>,
    rows: Vec<u32>,
    /// The scalar part `S` (fixed pattern) and, per entry, the entry of the velocity matrix it
    /// copies.
    s: Csr,
    src: Vec<usize>,
    chol: SparseCholesky,
    /// `U` and `Z = S^{-1} U`: 6 columns of `3 n` values (column m, component c, node j at
    /// `m 3n + c n + j`); `core = (I + Q H)^{-1} Q` (6 x 6).
    u: Vec<f64>,
    z: Vec<f64>,
    core: [[f64; 6]; 6],
    rb: Vec<f64>,
    yb: Vec<f64>,
    /// Solve work (18 n: one n per solve running at once).
    wk: Vec<f64>,
}

/// The particle blocks of the current rigid operator (empty: no particles, or switched off).
#[derive(Default)]
pub(super) struct LocalBlocks {
    blocks: Vec<LocalBlock>,
    /// Global P2 node -> index in the block being worked on (`u32::MAX` elsewhere).
    map: Vec<u32>,
    /// The cells a particle meets (work of `update`), the blocks' colours (blocks of one
    /// colour share no matrix row) and the weight of the additive correction.
    cells_now: Vec<u32>,
    colour: Vec<usize>,
    /// Per P2 node the last entry of the blocks holding it (`u32::MAX`: none), per entry the
    /// one before and its block (work of `update`).
    head: Vec<u32>,
    next: Vec<u32>,
    entry_block: Vec<u32>,
    pub weight: f64,
    /// Every block is the exact restriction of the operator (see `is_empty`).
    exact: bool,
    /// A block's correction as a full vector (zero outside the block being applied).
    delta: Vec<f64>,
    /// Symbolic analyses made (node sets made), since the solver was built.
    pub analyses: usize,
}

impl LocalBlocks {
    /// No blocks to apply: no particles, or two particles so close that one's collocation
    /// points interpolate from nodes of the other's block (then a block is not the exact
    /// restriction of the operator, which the Schwarz step needs; the polynomial alone is
    /// used for that step).
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty() || !self.exact
    }

    /// The nodes of block `p` (tests).
    #[cfg(test)]
    pub fn block_nodes(&self, p: usize) -> &[u32] {
        &self.blocks[p].nodes
    }

    pub fn clear(&mut self) {
        self.blocks.clear();
    }

    /// The blocks of `rigid` (built for the particles `spheres`, same order) on the velocity
    /// matrix `a` (walls eliminated; `fixed` marks the wall nodes).
    pub fn update(
        &mut self,
        mesh: &Mesh,
        a: &Csr,
        fixed: &[bool],
        rigid: &RigidOperator,
        spheres: &[([f64; 3], f64)],
    ) -> Result<(), String> {
        let n2 = fixed.len();
        if self.map.len() != n2 {
            self.map.clear();
            self.map.resize(n2, u32::MAX);
            self.delta.clear();
            self.delta.resize(3 * n2, 0.0);
        }
        self.blocks.truncate(spheres.len());
        for (p, &(centre, radius)) in spheres.iter().enumerate() {
            // The cells the particle meets: its surface points (at distance `radius` from
            // the centre, up to rounding) lie in them.
            cells_meeting(mesh, centre, radius * (1.0 + 1e-9), &mut self.cells_now);
            let extra = self.cells_now.len() / 2;
            self.cells_now.reserve(extra);
            if self.blocks.get(p).is_none_or(|b| b.cells != self.cells_now) {
                if p == self.blocks.len() {
                    self.blocks.push(LocalBlock::default());
                }
                self.analyse(p, mesh, a, fixed)
                    .map_err(|e| format!("particle {p}: {e}"))?;
                self.analyses += 1;
            }
        }
        // Weight of the additive block correction: blocks that share no matrix row commute,
        // and each colour class of uncoupled blocks sums to one projection, so with c colours
        // the sum has eigenvalues in [0, c] (times A~); a weight min(1, 2/c) keeps
        // `I - w sum B_p A~` a non-expansion, which the Schwarz step needs to stay SPD.
        let nb = self.blocks.len();
        // Which blocks hold each node: a linked list per node (`head`, `next`), built over
        // every block's nodes, so that the two checks below look at the blocks a node is in
        // rather than at every pair of blocks (linear in the particles).
        if self.head.len() != n2 {
            self.head.clear();
            self.head.resize(n2, u32::MAX);
        }
        self.next.clear();
        self.entry_block.clear();
        for (p, b) in self.blocks.iter().enumerate() {
            for &g in &b.nodes {
                self.next.push(self.head[g as usize]);
                self.entry_block.push(p as u32);
                self.head[g as usize] = (self.entry_block.len() - 1) as u32;
            }
        }
        self.colour.clear();
        self.colour.resize(nb, 0);
        let mut colours = 0;
        for p in 0..nb {
            // The colours of the earlier blocks whose nodes include a row of this one.
            let mut used = 0u64;
            for &i in &self.blocks[p].rows {
                let mut e = self.head[i as usize];
                while e != u32::MAX {
                    let q = self.entry_block[e as usize] as usize;
                    if q < p {
                        used |= 1 << self.colour[q].min(63);
                    }
                    e = self.next[e as usize];
                }
            }
            self.colour[p] = (0..64).find(|c| used & (1 << c) == 0).unwrap_or(63);
            colours = colours.max(self.colour[p] + 1);
        }
        self.weight = if colours <= 2 {
            1.0
        } else {
            2.0 / colours as f64
        };
        // A block holds only its own particle's rigid part: no other particle's point may
        // interpolate from its nodes.
        let v = rigid.view();
        self.exact = (0..v.owner.len()).all(|k| {
            v.nodes[v.ptr[k]..v.ptr[k + 1]].iter().all(|&g| {
                let mut e = self.head[g as usize];
                while e != u32::MAX {
                    if self.entry_block[e as usize] as usize != v.owner[k] {
                        return false;
                    }
                    e = self.next[e as usize];
                }
                true
            })
        });
        for b in &self.blocks {
            for &g in &b.nodes {
                self.head[g as usize] = u32::MAX;
            }
        }
        // The values only where the blocks will be applied (`is_empty`): with a block that is
        // not the exact restriction the preconditioner uses none of them.
        if self.exact {
            for p in 0..nb {
                if !self.numeric(p, a, rigid)? {
                    return Err(format!(
                        "particle {p}: a collocation point interpolates from a node outside its block"
                    ));
                }
            }
        }
        Ok(())
    }

    /// A new node set for block `p` (the free nodes of the cells in `cells_now`) and its
    /// symbolic analysis, in the block's buffers.
    fn analyse(&mut self, p: usize, mesh: &Mesh, a: &Csr, fixed: &[bool]) -> Result<(), String> {
        let b = &mut self.blocks[p];
        let map = &mut self.map;
        b.cells.clear();
        b.cells.extend_from_slice(&self.cells_now);
        let extra = b.cells.len() / 2;
        b.cells.reserve(extra);
        // Every P2 node of the block's cells (index order over their bounding box, so the
        // nodes come sorted); `map` marks them meanwhile.
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for &k in &b.cells {
            let c = mesh.cell_coords(k as usize);
            for d in 0..3 {
                lo[d] = lo[d].min(c[d]);
                hi[d] = hi[d].max(c[d]);
            }
            for iz in 2 * c[2]..=2 * c[2] + 2 {
                for iy in 2 * c[1]..=2 * c[1] + 2 {
                    for ix in 2 * c[0]..=2 * c[0] + 2 {
                        map[mesh.p2_index([ix, iy, iz])] = 0;
                    }
                }
            }
        }
        b.nodes.clear();
        for iz in 2 * lo[2]..=2 * hi[2] + 2 {
            for iy in 2 * lo[1]..=2 * hi[1] + 2 {
                for ix in 2 * lo[0]..=2 * hi[0] + 2 {
                    let g = mesh.p2_index([ix, iy, iz]);
                    if map[g] == 0 {
                        map[g] = u32::MAX;
                        if !fixed[g] {
                            b.nodes.push(g as u32);
                        }
                    }
                }
            }
        }
        let n = b.nodes.len();
        for (i, &g) in b.nodes.iter().enumerate() {
            map[g as usize] = i as u32;
        }
        // S's pattern: the matrix's rows of the block restricted to its columns (symmetric;
        // the columns stay sorted because the local numbering follows the global one); and
        // the rows coupled to the block.
        let s = &mut b.s;
        s.reset_square(n);
        b.src.clear();
        b.rows.clear();
        for &g in &b.nodes {
            let g = g as usize;
            for q in a.row_ptr[g]..a.row_ptr[g + 1] {
                let c = a.col_idx[q];
                b.rows.push(c);
                let j = map[c as usize];
                if j != u32::MAX {
                    s.col_idx.push(j);
                    b.src.push(q);
                }
            }
            s.row_ptr.push(s.col_idx.len());
        }
        for &g in &b.nodes {
            map[g as usize] = u32::MAX;
        }
        b.rows.sort_unstable();
        b.rows.dedup();
        // Headroom for the next analyses (the block at other positions): nothing is allocated
        // again unless a block grows by half.
        for v in [&mut b.nodes, &mut b.rows, &mut s.col_idx] {
            v.reserve(v.len() / 2);
        }
        s.row_ptr.reserve(n / 2);
        b.src.reserve(b.src.len() / 2);
        refill(&mut s.vals, s.col_idx.len(), 0.0);
        refill(&mut b.u, 18 * n, 0.0);
        refill(&mut b.z, 18 * n, 0.0);
        refill(&mut b.rb, 3 * n, 0.0);
        refill(&mut b.yb, 3 * n, 0.0);
        refill(&mut b.wk, 18 * n, 0.0);
        b.chol
            .analyse(&s.row_ptr, &s.col_idx)
            .map_err(|e| e.to_string())
    }

    /// The values of block `p` for the current matrix and rigid operator, factorised; `false`
    /// if one of the particle's points interpolates from a node outside the block.
    fn numeric(&mut self, p: usize, a: &Csr, rigid: &RigidOperator) -> Result<bool, String> {
        let b = &mut self.blocks[p];
        let map = &mut self.map;
        let n = b.nodes.len();
        for (i, &g) in b.nodes.iter().enumerate() {
            map[g as usize] = i as u32;
        }
        let v = rigid.view();
        let points = || v.start[p]..v.start[p + 1];
        let covered = points().all(|k| {
            v.nodes[v.ptr[k]..v.ptr[k + 1]]
                .iter()
                .all(|&g| map[g as usize] != u32::MAX)
        });
        let mut result = Ok(covered);
        if covered {
            for (s, &q) in b.s.vals.iter_mut().zip(&b.src) {
                *s = a.vals[q];
            }
            b.u.fill(0.0);
            'points: for k in points() {
                let (wk, r) = (v.weight[k], v.r[k]);
                // C_k = [I | -[r]x]: the velocity at the point of the rigid motion (U, omega).
                let c = [
                    [1.0, 0.0, 0.0, 0.0, r[2], -r[1]],
                    [0.0, 1.0, 0.0, -r[2], 0.0, r[0]],
                    [0.0, 0.0, 1.0, r[1], -r[0], 0.0],
                ];
                for j1 in v.ptr[k]..v.ptr[k + 1] {
                    let l1 = map[v.nodes[j1] as usize] as usize;
                    for j2 in v.ptr[k]..v.ptr[k + 1] {
                        let l2 = map[v.nodes[j2] as usize] as usize;
                        match b.s.find(l1, l2) {
                            Some(e) => b.s.vals[e] += v.kappa_alpha * wk * v.w[j1] * v.w[j2],
                            None => {
                                result = Err(format!(
                                    "particle {p}: nodes of one collocation point are not coupled in the velocity matrix"
                                ));
                                break 'points;
                            }
                        }
                    }
                    for (cc, row) in c.iter().enumerate() {
                        for (m, cm) in row.iter().enumerate() {
                            b.u[m * 3 * n + cc * n + l1] += v.w[j1] * wk * cm;
                        }
                    }
                }
            }
        }
        for &g in &b.nodes {
            map[g as usize] = u32::MAX;
        }
        if result != Ok(true) {
            return result;
        }
        b.chol
            .factorize(&b.s.vals)
            .map_err(|e| format!("particle {p}: {e}"))?;
        let chol = &b.chol;
        b.u.par_chunks(n)
            .zip(b.z.par_chunks_mut(n))
            .zip(b.wk.par_chunks_mut(n))
            .for_each(|((u, z), w)| chol.solve(u, z, w));
        let mut h = [0.0; 36];
        for i in 0..6 {
            for j in 0..6 {
                let (ui, zj) = (
                    &b.u[i * 3 * n..(i + 1) * 3 * n],
                    &b.z[j * 3 * n..(j + 1) * 3 * n],
                );
                h[i * 6 + j] = ui.iter().zip(zj).map(|(x, y)| x * y).sum();
            }
        }
        let gi = &v.ginv[p];
        let mut q = [0.0; 36];
        for i in 0..6 {
            for j in 0..6 {
                let mut s = -v.kappa_alpha * gi[i * 6 + j];
                for m in 0..6 {
                    s += gi[i * 6 + m] * v.mexc_dt[p][m] * gi[m * 6 + j];
                }
                q[i * 6 + j] = s;
            }
        }
        let mut iqh = [0.0; 36];
        for i in 0..6 {
            iqh[i * 6 + i] = 1.0;
            for j in 0..6 {
                for m in 0..6 {
                    iqh[i * 6 + j] += q[i * 6 + m] * h[m * 6 + j];
                }
            }
        }
        let inv = invert6(&iqh);
        for i in 0..6 {
            for j in 0..6 {
                b.core[i][j] = (0..6).map(|m| inv[i * 6 + m] * q[m * 6 + j]).sum();
            }
        }
        if b.core.iter().flatten().any(|x| !x.is_finite()) {
            return Err(format!("particle {p}: the block's rigid part is singular"));
        }
        Ok(true)
    }

    /// The additive block correction: `z += w sum_p R_p^T A_p^{-1} R_p r` (all blocks on the
    /// same `r`, so the result does not depend on the particles' order); with `update`, `r`
    /// then becomes the residual of the new `z`, `r -= A~ (the correction)`, on the rows
    /// coupled to the blocks (`A~` = the velocity matrix `a` plus `rigid`).
    pub fn correct(
        &mut self,
        a: &Csr,
        rigid: &RigidOperator,
        z: &mut [f64],
        r: &mut [f64],
        update: bool,
    ) {
        let n2 = self.map.len();
        let w = self.weight;
        // Every block on its own (their three components' solves in parallel too: with two
        // particles, six solves for the threads instead of two rounds of three).
        let rs = &*r;
        self.blocks.par_iter_mut().for_each(|b| {
            let n = b.nodes.len();
            for c in 0..3 {
                for (x, &g) in b.rb[c * n..(c + 1) * n].iter_mut().zip(&b.nodes) {
                    *x = rs[c * n2 + g as usize];
                }
            }
            let chol = &b.chol;
            b.rb.par_chunks(n)
                .zip(b.yb.par_chunks_mut(n))
                .zip(b.wk.par_chunks_mut(n))
                .for_each(|((r, y), w)| chol.solve(r, y, w));
            let mut h = [0.0; 6];
            for (m, hm) in h.iter_mut().enumerate() {
                let um = &b.u[m * 3 * n..(m + 1) * 3 * n];
                *hm = um.iter().zip(&b.yb).map(|(x, y)| x * y).sum();
            }
            for m in 0..6 {
                let s: f64 = (0..6).map(|j| b.core[m][j] * h[j]).sum();
                let zm = &b.z[m * 3 * n..(m + 1) * 3 * n];
                b.yb.iter_mut().zip(zm).for_each(|(y, v)| *y -= v * s);
            }
            b.yb.iter_mut().for_each(|y| *y *= w);
        });
        let delta = &mut self.delta;
        for b in &self.blocks {
            let n = b.nodes.len();
            for c in 0..3 {
                for (&y, &g) in b.yb[c * n..(c + 1) * n].iter().zip(&b.nodes) {
                    z[c * n2 + g as usize] += y;
                    if update {
                        delta[c * n2 + g as usize] += y;
                    }
                }
            }
        }
        if !update {
            return;
        }
        // r -= a delta on the blocks' rows (each row once: `map` marks those done).
        for b in &self.blocks {
            let rows = &b.rows;
            let map = &self.map;
            r.par_chunks_mut(n2)
                .zip(delta.par_chunks(n2))
                .for_each(|(rc, d)| {
                    for &i in rows {
                        let i = i as usize;
                        if map[i] != u32::MAX {
                            continue;
                        }
                        let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
                        let (cols, vals) = (&a.col_idx[s..e], &a.vals[s..e]);
                        let ad: f64 = cols.iter().zip(vals).map(|(&j, v)| v * d[j as usize]).sum();
                        rc[i] -= ad;
                    }
                });
            for &i in rows {
                self.map[i as usize] = 0;
            }
        }
        rigid.apply_scaled_add(-1.0, delta, r);
        for b in &self.blocks {
            for &i in &b.rows {
                self.map[i as usize] = u32::MAX;
            }
            for c in 0..3 {
                for &g in &b.nodes {
                    delta[c * n2 + g as usize] = 0.0;
                }
            }
        }
    }

    /// `r = f - A~ z` on the nodes of all blocks (elsewhere `r` is left as it is).
    pub fn residual_on_blocks(
        &self,
        a: &Csr,
        rigid: &RigidOperator,
        f: &[f64],
        z: &[f64],
        r: &mut [f64],
    ) {
        let n2 = self.map.len();
        r.par_chunks_mut(n2)
            .zip(z.par_chunks(n2).zip(f.par_chunks(n2)))
            .for_each(|(rc, (zc, fc))| {
                for b in &self.blocks {
                    for &i in &b.nodes {
                        let i = i as usize;
                        let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
                        let (cols, vals) = (&a.col_idx[s..e], &a.vals[s..e]);
                        let az: f64 = cols
                            .iter()
                            .zip(vals)
                            .map(|(&j, v)| v * zc[j as usize])
                            .sum();
                        rc[i] = fc[i] - az;
                    }
                }
            });
        // The rigid operator acts only at the particles' points, whose nodes all lie in the
        // blocks (checked when the blocks were made).
        rigid.apply_scaled_add(-1.0, z, r);
    }
}
