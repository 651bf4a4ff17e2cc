//! Global assembly on the structured P2 node grid: the sparsity pattern, parallel (row-wise)
//! assembly of cell matrices, Dirichlet elimination, and the multigrid transfer operators.
//!
//! The pattern is built without sorting: every matrix entry couples a node `p` to `p + o` with
//! `o` in `[-2,2]^3` (half-grid units), so a row's columns are a 125-bit mask over offsets,
//! and offsets in mask order are columns in increasing order. The position of a column in a
//! row is then `row_ptr[p] + popcount(mask_p below bit(o))`: no search. Assembly gathers
//! each row from the (at most eight) cells around its node, so rows are independent and
//! written once, in parallel. (A scatter by cell parity classes, tried first, streamed the
//! whole matrix eight times and was slower.)

use crate::fem::{CellMatrix, CellReference};
use crate::linalg::csr::Csr;
use crate::mesh::{block_coords, tet_block_nodes, Mesh, PERMS, TET_EDGES};
use rayon::prelude::*;

#[inline]
fn offset_bit(o: [isize; 3]) -> u32 {
    ((o[2] + 2) * 25 + (o[1] + 2) * 5 + (o[0] + 2)) as u32
}

/// The P2 sparsity pattern of a mesh with its per-row offset masks.
pub struct P2Pattern {
    /// Per P2 node, the bit mask of the neighbour offsets it couples to.
    pub masks: Vec<u128>,
    /// The pattern as a matrix (values zero).
    pub matrix: Csr,
}

/// Cells containing half-grid coordinate `p` along an axis of `n` cells.
fn cells_along(p: usize, n: usize) -> std::ops::Range<usize> {
    if p % 2 == 1 {
        p / 2..p / 2 + 1
    } else {
        (p / 2).saturating_sub(1)..(p / 2 + 1).min(n)
    }
}

impl P2Pattern {
    /// The pattern of `mesh`.
    pub fn new(mesh: &Mesh, reference: &CellReference) -> Self {
        // Local masks: for reflection r and block node a, the offsets to its coupled nodes.
        let mut local = [[0u128; 27]; 8];
        for (r, lm) in local.iter_mut().enumerate() {
            for &(a, b) in &reference.pairs[r] {
                let ba = block_coords(a as usize);
                let bb = block_coords(b as usize);
                let o = [
                    bb[0] as isize - ba[0] as isize,
                    bb[1] as isize - ba[1] as isize,
                    bb[2] as isize - ba[2] as isize,
                ];
                lm[a as usize] |= 1u128 << offset_bit(o);
            }
        }
        let d = mesh.p2_dims();
        let n = mesh.cells();
        let nn = mesh.n_p2();
        let masks: Vec<u128> = (0..nn)
            .into_par_iter()
            .map(|node| {
                let p = mesh.p2_coords(node);
                let mut m = 0u128;
                for cz in cells_along(p[2], n[2]) {
                    for cy in cells_along(p[1], n[1]) {
                        for cx in cells_along(p[0], n[0]) {
                            let c = [cx, cy, cz];
                            let b = [p[0] - 2 * cx, p[1] - 2 * cy, p[2] - 2 * cz];
                            m |= local[Mesh::reflection(c)][crate::mesh::block_index(b)];
                        }
                    }
                }
                m
            })
            .collect();
        let mut row_ptr = Vec::with_capacity(nn + 1);
        row_ptr.push(0usize);
        for m in &masks {
            row_ptr.push(row_ptr.last().unwrap() + m.count_ones() as usize);
        }
        let nnz = *row_ptr.last().unwrap();
        let mut col_idx = vec![0u32; nnz];
        // Fill columns in parallel by rows.
        let stride = [1isize, d[0] as isize, (d[0] * d[1]) as isize];
        {
            let chunks = split_by_rows(&mut col_idx, &row_ptr);
            chunks.into_par_iter().for_each(|(first_row, slice)| {
                let mut pos = 0;
                let mut row = first_row;
                while pos < slice.len() {
                    let mut m = masks[row];
                    while m != 0 {
                        let bit = m.trailing_zeros() as isize;
                        m &= m - 1;
                        let o = [bit % 5 - 2, (bit / 5) % 5 - 2, bit / 25 - 2];
                        let q =
                            row as isize + o[0] * stride[0] + o[1] * stride[1] + o[2] * stride[2];
                        slice[pos] = q as u32;
                        pos += 1;
                    }
                    row += 1;
                }
            });
        }
        let vals = vec![0.0; nnz];
        P2Pattern {
            masks,
            matrix: Csr {
                nrows: nn,
                ncols: nn,
                row_ptr,
                col_idx,
                vals,
            },
        }
    }
}

/// Split `data` (indexed like a CSR value array) into about 64 chunks of whole rows.
fn split_by_rows<'a, T>(data: &'a mut [T], row_ptr: &[usize]) -> Vec<(usize, &'a mut [T])> {
    let nrows = row_ptr.len() - 1;
    let nchunks = 64.min(nrows.max(1));
    let mut out = Vec::with_capacity(nchunks);
    let mut rest = data;
    let mut start_row = 0;
    for c in 0..nchunks {
        let end_row = if c + 1 == nchunks {
            nrows
        } else {
            (nrows * (c + 1)) / nchunks
        };
        let len = row_ptr[end_row] - row_ptr[start_row];
        let (head, tail) = rest.split_at_mut(len);
        out.push((start_row, head));
        rest = tail;
        start_row = end_row;
    }
    out
}

/// Per-pair data of the row assembly: for reflection r, the coupled block-node pairs (a, b)
/// in `CellReference::pairs` order and the mask of offset bits below (b - a).
pub struct Scatter {
    pairs: Vec<Vec<(u8, u8)>>,
    low: Vec<Vec<u128>>,
    /// `range[r][a]`: the pairs (a, *) of block node a are `pairs[r][s..e]`.
    range: Vec<[(usize, usize); 27]>,
}

impl Scatter {
    /// The pair data of `reference`.
    pub fn new(reference: &CellReference) -> Self {
        let mut low = Vec::with_capacity(8);
        for r in 0..8 {
            low.push(
                reference.pairs[r]
                    .iter()
                    .map(|&(a, b)| {
                        let ba = block_coords(a as usize);
                        let bb = block_coords(b as usize);
                        let o = [
                            bb[0] as isize - ba[0] as isize,
                            bb[1] as isize - ba[1] as isize,
                            bb[2] as isize - ba[2] as isize,
                        ];
                        (1u128 << offset_bit(o)) - 1
                    })
                    .collect(),
            );
        }
        let mut range = vec![[(0usize, 0usize); 27]; 8];
        for r in 0..8 {
            for a in 0..27 {
                let s = reference.pairs[r]
                    .iter()
                    .position(|&(x, _)| x as usize == a)
                    .unwrap();
                let e = s + reference.pairs[r]
                    .iter()
                    .filter(|&&(x, _)| x as usize == a)
                    .count();
                assert!(
                    reference.pairs[r][s..e]
                        .iter()
                        .all(|&(x, _)| x as usize == a),
                    "pairs grouped by row"
                );
                range[r][a] = (s, e);
            }
        }
        Scatter {
            pairs: reference.pairs.clone(),
            low,
            range,
        }
    }
}

/// What one cell contributes to the matrix, as seen from the gather assembly.
pub enum CellContribution<'a> {
    /// Nothing (the cell is skipped).
    Zero,
    /// `sum_k w[k] * axis_pairs[r][k]`: a constant coefficient (see
    /// [`CellReference::constant_pairs`]).
    Scaled([f64; 3]),
    /// One value per coupled pair, in `CellReference::pairs[r]` order.
    Pairs(&'a [f64]),
}

/// Row-oriented ("gather") assembly: every row is summed from the at most eight cells that
/// hold its node and written once, so the matrix is streamed through once instead of once per
/// parity class, and rows are independent (parallel without colouring). `rows = None`
/// assembles all rows, else only the listed ones (their values are overwritten).
pub fn assemble_rows<'a, F>(
    mesh: &Mesh,
    pattern: &P2Pattern,
    scatter: &Scatter,
    reference: &CellReference,
    vals: &mut [f64],
    rows: Option<&[usize]>,
    contribution: F,
) where
    F: Fn([usize; 3]) -> CellContribution<'a> + Sync,
{
    let n = mesh.cells();
    let row_ptr = &pattern.matrix.row_ptr;
    let one_row = |node: usize, out: &mut [f64]| {
        out.fill(0.0);
        let mask = pattern.masks[node];
        let p = mesh.p2_coords(node);
        for cz in cells_along(p[2], n[2]) {
            for cy in cells_along(p[1], n[1]) {
                for cx in cells_along(p[0], n[0]) {
                    let c = [cx, cy, cz];
                    let r = Mesh::reflection(c);
                    let a = crate::mesh::block_index([p[0] - 2 * cx, p[1] - 2 * cy, p[2] - 2 * cz]);
                    let (s, e) = scatter.range[r][a];
                    let low = &scatter.low[r][s..e];
                    match contribution(c) {
                        CellContribution::Zero => {}
                        CellContribution::Scaled(w) => {
                            let [m0, m1, m2] = &reference.axis_pairs[r];
                            for (q, l) in (s..e).zip(low) {
                                out[(mask & l).count_ones() as usize] +=
                                    w[0] * m0[q] + w[1] * m1[q] + w[2] * m2[q];
                            }
                        }
                        CellContribution::Pairs(v) => {
                            for (q, l) in (s..e).zip(low) {
                                out[(mask & l).count_ones() as usize] += v[q];
                            }
                        }
                    }
                }
            }
        }
    };
    match rows {
        None => {
            let chunks = split_by_rows(vals, row_ptr);
            chunks.into_par_iter().for_each(|(first, slice)| {
                let off = row_ptr[first];
                let mut row = first;
                let mut pos = 0;
                while pos < slice.len() {
                    let len = row_ptr[row + 1] - row_ptr[row];
                    one_row(
                        row,
                        &mut slice[row_ptr[row] - off..row_ptr[row] - off + len],
                    );
                    pos += len;
                    row += 1;
                }
            });
        }
        Some(list) => {
            for &row in list {
                one_row(row, &mut vals[row_ptr[row]..row_ptr[row + 1]]);
            }
        }
    }
}

/// Assemble dense 27x27 cell matrices (all cells): `cell_matrix(cell, out)` adds into a
/// zeroed matrix and returns false to skip the cell. The cells' pair values are computed in
/// parallel, then gathered row by row like [`assemble_rows`] (for general kernels such as
/// variable coefficients; the potential solver passes constant cells without storing them).
pub fn assemble<F>(
    mesh: &Mesh,
    pattern: &P2Pattern,
    scatter: &Scatter,
    reference: &CellReference,
    vals: &mut [f64],
    cell_matrix: F,
) where
    F: Fn([usize; 3], &mut CellMatrix) -> bool + Sync,
{
    let cells: Vec<Option<Vec<f64>>> = (0..mesh.n_cells())
        .into_par_iter()
        .map(|ci| {
            let c = mesh.cell_coords(ci);
            let mut k: CellMatrix = [[0.0; 27]; 27];
            if !cell_matrix(c, &mut k) {
                return None;
            }
            let r = Mesh::reflection(c);
            Some(
                scatter.pairs[r]
                    .iter()
                    .map(|&(a, b)| k[a as usize][b as usize])
                    .collect(),
            )
        })
        .collect();
    assemble_rows(
        mesh,
        pattern,
        scatter,
        reference,
        vals,
        None,
        |c| match &cells[mesh.cell_index(c)] {
            Some(v) => CellContribution::Pairs(v),
            None => CellContribution::Zero,
        },
    );
}

/// Dirichlet data: for each node, `Some(value)` if fixed.
#[derive(Clone, Debug)]
pub struct Dirichlet {
    /// Whether each node is fixed.
    pub fixed: Vec<bool>,
    /// The value of each fixed node.
    pub value: Vec<f64>,
}

impl Dirichlet {
    /// Number of fixed nodes.
    pub fn count(&self) -> usize {
        self.fixed.iter().filter(|&&f| f).count()
    }
}

/// Symmetric elimination of Dirichlet nodes: from the raw assembled values `raw` (the
/// pattern's layout), produce the system matrix (rows and columns of fixed nodes cleared but
/// for their diagonal, which keeps its value so the scale of the matrix is not disturbed) and
/// the right-hand side (`b_f = f_f - A_fd u_d`, `b_d = A_dd u_d`). Row by row, in parallel:
/// the matrix is symmetric, so row i alone determines b_i.
pub fn eliminate_dirichlet(
    a: &Csr,
    raw: &[f64],
    load: &[f64],
    bc: &Dirichlet,
    vals: &mut [f64],
    b: &mut [f64],
) {
    let chunks = split_by_rows(vals, &a.row_ptr);
    let mut bparts = Vec::with_capacity(chunks.len());
    let mut rest = &mut b[..];
    let mut prev = 0;
    for (first, _) in chunks.iter().skip(1) {
        let (h, t) = rest.split_at_mut(first - prev);
        bparts.push(h);
        rest = t;
        prev = *first;
    }
    bparts.push(rest);
    chunks
        .into_par_iter()
        .zip(bparts)
        .for_each(|((first, slice), bpart)| {
            let off = a.row_ptr[first];
            for (k, bi) in bpart.iter_mut().enumerate() {
                let i = first + k;
                *bi = eliminate_row(a, raw, load[i], bc, i, slice, off);
            }
        });
}

/// b_i of the eliminated system alone (what [`eliminate_row`] returns, the matrix left as it
/// is): a_ii u_i on a fixed row, f_i - sum a_ij u_j over the fixed columns on a free one.
pub fn eliminated_rhs(a: &Csr, raw: &[f64], load_i: f64, bc: &Dirichlet, i: usize) -> f64 {
    let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
    if bc.fixed[i] {
        (s..e)
            .find(|&pos| a.col_idx[pos] as usize == i)
            .map_or(0.0, |pos| raw[pos] * bc.value[i])
    } else {
        let mut bi = load_i;
        for pos in s..e {
            let j = a.col_idx[pos] as usize;
            if bc.fixed[j] {
                bi -= raw[pos] * bc.value[j];
            }
        }
        bi
    }
}

/// Row `i` of the eliminated system from the raw values, written into `vals` (which starts at
/// value position `off`); returns b_i. A fixed row keeps only its diagonal (b_i = a_ii u_i);
/// a free row loses its fixed columns (b_i = f_i - sum a_ij u_j).
pub fn eliminate_row(
    a: &Csr,
    raw: &[f64],
    load_i: f64,
    bc: &Dirichlet,
    i: usize,
    vals: &mut [f64],
    off: usize,
) -> f64 {
    let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
    for pos in s..e {
        let j = a.col_idx[pos] as usize;
        // A fixed row keeps its diagonal, a free row its free columns.
        let keep = if bc.fixed[i] { j == i } else { !bc.fixed[j] };
        vals[pos - off] = if keep { raw[pos] } else { 0.0 };
    }
    eliminated_rhs(a, raw, load_i, bc, i)
}

/// Prolongation from P1 (vertices) to P2 on the same mesh: vertex values copied, each edge
/// midpoint the mean of its two end vertices. Rows of `fixed` P2 nodes are left empty, so
/// coarse corrections never touch Dirichlet values.
pub fn prolongation_p1_to_p2(mesh: &Mesh, fixed: &[bool]) -> Csr {
    let n = mesh.cells();
    let nn = mesh.n_p2();
    // Row `node`: its (P1 vertex, weight) entries, `count` of them (0, 1 or 2).
    let row = |node: usize| -> ([(usize, f64); 2], usize) {
        if fixed[node] {
            return ([(0, 0.0); 2], 0);
        }
        let p = mesh.p2_coords(node);
        if p.iter().all(|&x| x % 2 == 0) {
            let v = mesh.p1_index([p[0] / 2, p[1] / 2, p[2] / 2]);
            return ([(v, 1.0), (0, 0.0)], 1);
        }
        // A cell holding the node and the edge of that cell whose midpoint it is.
        let mut c = [0usize; 3];
        for k in 0..3 {
            c[k] = if p[k] % 2 == 1 {
                p[k] / 2
            } else {
                (p[k] / 2).min(n[k] - 1)
            };
        }
        let b = [p[0] - 2 * c[0], p[1] - 2 * c[1], p[2] - 2 * c[2]];
        let r = Mesh::reflection(c);
        let target = crate::mesh::block_index(b);
        let mut found = None;
        'outer: for t in 0..6 {
            let nodes = tet_block_nodes(r, t);
            for (e, [va, vb]) in TET_EDGES.iter().enumerate() {
                if nodes[4 + e] == target {
                    found = Some((nodes[*va], nodes[*vb]));
                    break 'outer;
                }
            }
        }
        let (la, lb) = found.expect("every half-grid point is an edge midpoint");
        let vertex = |l: usize| {
            let bb = block_coords(l);
            mesh.p1_index([c[0] + bb[0] / 2, c[1] + bb[1] / 2, c[2] + bb[2] / 2])
        };
        ([(vertex(la), 0.5), (vertex(lb), 0.5)], 2)
    };
    // Rows in parallel, in row order (the same matrix on any thread count).
    let trip: Vec<(usize, usize, f64)> = (0..nn)
        .into_par_iter()
        .flat_map_iter(|node| {
            let (e, k) = row(node);
            e.into_iter().take(k).map(move |(v, w)| (node, v, w))
        })
        .collect();
    Csr::from_triplets(nn, mesh.n_p1(), &trip)
}

/// Prolongation between vertex grids `fine = 2 * coarse` cells per axis: linear interpolation
/// on the coarse J1 triangulation in index space (each fine vertex is a coarse vertex or the
/// midpoint of a coarse edge).
pub fn prolongation_p1_coarse(fine_cells: [usize; 3]) -> Csr {
    let nc = [fine_cells[0] / 2, fine_cells[1] / 2, fine_cells[2] / 2];
    let df = [fine_cells[0] + 1, fine_cells[1] + 1, fine_cells[2] + 1];
    let dc = [nc[0] + 1, nc[1] + 1, nc[2] + 1];
    let nf = df[0] * df[1] * df[2];
    let mut trip = Vec::with_capacity(2 * nf);
    for f in 0..nf {
        let v = [f % df[0], (f / df[0]) % df[1], f / (df[0] * df[1])];
        let mut c = [0usize; 3];
        let mut xi = [0.0f64; 3];
        for k in 0..3 {
            c[k] = (v[k] / 2).min(nc[k] - 1);
            xi[k] = (v[k] as f64 - 2.0 * c[k] as f64) / 2.0;
        }
        let r = Mesh::reflection(c);
        let mut xr = xi;
        for (k, x) in xr.iter_mut().enumerate() {
            if (r >> k) & 1 == 1 {
                *x = 1.0 - *x;
            }
        }
        let mut p = [0usize, 1, 2];
        p.sort_by(|&a, &b| xr[b].partial_cmp(&xr[a]).unwrap().then(a.cmp(&b)));
        let t = PERMS.iter().position(|q| *q == p).unwrap();
        let bary = [
            1.0 - xr[p[0]],
            xr[p[0]] - xr[p[1]],
            xr[p[1]] - xr[p[2]],
            xr[p[2]],
        ];
        let nodes = tet_block_nodes(r, t);
        for vtx in 0..4 {
            if bary[vtx].abs() < 1e-14 {
                continue;
            }
            let bb = block_coords(nodes[vtx]);
            let cv = [c[0] + bb[0] / 2, c[1] + bb[1] / 2, c[2] + bb[2] / 2];
            trip.push((f, cv[0] + dc[0] * (cv[1] + dc[1] * cv[2]), bary[vtx]));
        }
    }
    Csr::from_triplets(nf, dc[0] * dc[1] * dc[2], &trip)
}

/// Prolongation from the vertex grid of `coarse_cells(fine_cells)` cells per axis to that of
/// `fine_cells`, for grids that do not halve: along each axis the coarse grid keeps every other
/// line and the last one (an odd count leaves one coarse cell a single fine cell wide), and the
/// prolongation is the tensor product of the 1D linear interpolations in index space
/// (trilinear). The coarse space is not nested in the fine P1 space of the J1 tetrahedra, so
/// this is no exact restriction of finite-element spaces, but a full-rank interpolation that
/// reproduces linear functions: the Galerkin operator `P^T A P` is SPD and the V-cycle a valid
/// preconditioner (the pressure block's V-cycle on meshes like ten Cate's 32x32x51, which
/// [`prolongation_p1_coarse`] cannot coarsen).
pub fn prolongation_q1_uneven(fine_cells: [usize; 3]) -> (Csr, [usize; 3]) {
    // Per axis: (coarse index, weight) parents of every fine line, and the coarse cell count.
    let axis = |n: usize| -> (Vec<[(usize, f64); 2]>, usize) {
        let m = n.div_ceil(2);
        let parents = (0..=n)
            .map(|i| {
                if i == n {
                    [(m, 1.0), (m, 0.0)]
                } else if i % 2 == 0 {
                    [(i / 2, 1.0), (i / 2, 0.0)]
                } else {
                    [(i / 2, 0.5), (i / 2 + 1, 0.5)]
                }
            })
            .collect();
        (parents, m)
    };
    let (px, mx) = axis(fine_cells[0]);
    let (py, my) = axis(fine_cells[1]);
    let (pz, mz) = axis(fine_cells[2]);
    let coarse = [mx, my, mz];
    let dc = [mx + 1, my + 1];
    let nf = px.len() * py.len() * pz.len();
    let mut trip = Vec::with_capacity(8 * nf);
    let mut f = 0;
    for kz in &pz {
        for ky in &py {
            for kx in &px {
                for &(cz, wz) in kz {
                    for &(cy, wy) in ky {
                        for &(cx, wx) in kx {
                            let w = wx * wy * wz;
                            if w != 0.0 {
                                trip.push((f, cx + dc[0] * (cy + dc[1] * cz), w));
                            }
                        }
                    }
                }
                f += 1;
            }
        }
    }
    let ncoarse = (mx + 1) * (my + 1) * (mz + 1);
    (Csr::from_triplets(nf, ncoarse, &trip), coarse)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The uneven prolongation reproduces every linear function of the fine grid's index
    /// coordinates, sums to one in each row, and has the coarse grid's size.
    #[test]
    fn the_uneven_prolongation_reproduces_linear_functions() {
        for fine in [[5, 4, 3], [51, 2, 7], [4, 4, 4]] {
            let (p, coarse) = prolongation_q1_uneven(fine);
            assert_eq!(
                coarse,
                [
                    fine[0].div_ceil(2),
                    fine[1].div_ceil(2),
                    fine[2].div_ceil(2)
                ]
            );
            // The fine index of every coarse line: every other one, then the last.
            let line = |j: usize, n: usize| (2 * j).min(n) as f64;
            let lin = |x: f64, y: f64, z: f64| 1.0 + 2.0 * x - 3.0 * y + 0.5 * z;
            let dc = [coarse[0] + 1, coarse[1] + 1, coarse[2] + 1];
            let xc: Vec<f64> = (0..dc[0] * dc[1] * dc[2])
                .map(|c| {
                    let v = [c % dc[0], (c / dc[0]) % dc[1], c / (dc[0] * dc[1])];
                    lin(
                        line(v[0], fine[0]),
                        line(v[1], fine[1]),
                        line(v[2], fine[2]),
                    )
                })
                .collect();
            assert_eq!(p.ncols, xc.len());
            let mut y = vec![0.0; p.nrows];
            p.matvec(&xc, &mut y);
            let df = [fine[0] + 1, fine[1] + 1];
            for (f, yf) in y.iter().enumerate() {
                let v = [f % df[0], (f / df[0]) % df[1], f / (df[0] * df[1])];
                let want = lin(v[0] as f64, v[1] as f64, v[2] as f64);
                assert!(
                    (yf - want).abs() < 1e-12,
                    "{fine:?} node {v:?}: {yf} vs {want}"
                );
                let sum: f64 = p.row_vals(f).iter().sum();
                assert!((sum - 1.0).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn pattern_matches_tet_connectivity() {
        let mesh = Mesh::uniform([1.0, 1.0, 1.0], [3, 2, 4]);
        let reference = CellReference::new();
        let pat = P2Pattern::new(&mesh, &reference);
        let mut set = std::collections::BTreeSet::new();
        for ci in 0..mesh.n_cells() {
            let c = mesh.cell_coords(ci);
            for t in 0..6 {
                let nodes = mesh.tet_nodes(c, t);
                for &a in &nodes {
                    for &b in &nodes {
                        set.insert((a, b));
                    }
                }
            }
        }
        assert_eq!(set.len(), pat.matrix.nnz());
        for (a, b) in set {
            assert!(pat.matrix.find(a, b).is_some());
        }
    }

    #[test]
    fn p1_prolongations_reproduce_linear_functions() {
        let mesh = Mesh::uniform([1.0, 1.0, 1.0], [4, 2, 4]);
        let fixed = vec![false; mesh.n_p2()];
        let p = prolongation_p1_to_p2(&mesh, &fixed);
        let f = |x: [f64; 3]| 1.0 + 2.0 * x[0] - 3.0 * x[1] + 0.5 * x[2];
        let d1 = mesh.p1_dims();
        let coarse: Vec<f64> = (0..mesh.n_p1())
            .map(|i| {
                let v = [i % d1[0], (i / d1[0]) % d1[1], i / (d1[0] * d1[1])];
                f(mesh.p2_point(mesh.p1_to_p2(v)))
            })
            .collect();
        let mut fine = vec![0.0; mesh.n_p2()];
        p.matvec_serial(&coarse, &mut fine);
        for (n, v) in fine.iter().enumerate() {
            assert!((v - f(mesh.p2_point(n))).abs() < 1e-13);
        }
        let pc = prolongation_p1_coarse([4, 2, 4]);
        let cm = Mesh::uniform([1.0, 1.0, 1.0], [2, 1, 2]);
        let dc = cm.p1_dims();
        let cvals: Vec<f64> = (0..cm.n_p1())
            .map(|i| {
                let v = [i % dc[0], (i / dc[0]) % dc[1], i / (dc[0] * dc[1])];
                f(cm.p2_point(cm.p1_to_p2(v)))
            })
            .collect();
        let mut fv = vec![0.0; mesh.n_p1()];
        pc.matvec_serial(&cvals, &mut fv);
        for (i, v) in fv.iter().enumerate() {
            let w = [i % d1[0], (i / d1[0]) % d1[1], i / (d1[0] * d1[1])];
            assert!((v - f(mesh.p2_point(mesh.p1_to_p2(w)))).abs() < 1e-13);
        }
    }
}
