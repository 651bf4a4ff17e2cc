//! The tensor-product tetrahedral mesh of the box and its P1 / P2 node numbering.
//!
//! The box `[0,Lx] x [0,Ly] x [0,Lz]` is cut by grid lines (one list per axis) into
//! `nx x ny x nz` hexahedral cells, each split into six tetrahedra. The split is the
//! *reflected Kuhn* (J1) triangulation: cell `(i,j,k)` uses the Kuhn split along its main
//! diagonal after reflecting its local coordinate along every axis whose index is odd.
//! Neighbouring cells then agree on the diagonal of their shared face (the face diagonal only
//! depends on the two tangential reflections, which both cells share), so the mesh is
//! conforming, and it is mirror-symmetric about the box centre in every axis when the cell
//! counts are even and the grid lines are symmetric. The plain Kuhn split is not: it would
//! break the four-fold symmetry of the DEP cage at the level of the discretisation error.
//!
//! Every edge of this mesh joins a vertex `v` to `v + e`, `e` in `{-1,0,1}^3`, and each
//! half-integer index point is the midpoint of exactly one edge. The P2 nodes are therefore the
//! `(2nx+1) x (2ny+1) x (2nz+1)` grid of "half lines" (grid lines and the midpoints between
//! them): a tensor product again, 139,425 nodes for 32x16x32 cells, as in the paper.
//!
//! Grid lines are uniform, except that the line nearest to each electrode edge is moved onto
//! it, and the lines between two such fixed lines are spread uniformly again (docs/MODEL.md section 2):
//! an electrode is then a union of cell faces and its Dirichlet nodes are exact.

use crate::scenario::Wall;

/// Grid lines of one axis: strictly increasing, first 0, last the box length.
#[derive(Clone, Debug)]
pub struct AxisLines {
    /// The line coordinates (m).
    pub lines: Vec<f64>,
    /// Cell-index guess scale for O(1) location: cells / length.
    inv_mean: f64,
}

impl AxisLines {
    /// Uniform lines, then the nearest interior line moved onto each target coordinate and the
    /// lines between fixed lines spread uniformly. Fails (with a message) when two targets
    /// compete for one line or would make a cell thinner than a quarter of the uniform width.
    pub fn snapped(
        length: f64,
        cells: usize,
        targets: &[f64],
        axis_name: &str,
    ) -> Result<Self, String> {
        Self::graded(length, cells, targets, axis_name, 1.0, [false, false])
    }

    /// As [`AxisLines::snapped`], and within each segment between fixed lines the cells next to
    /// every end that is an electrode edge (where the field is singular) are `grading` times
    /// smaller than uniform, growing geometrically away from it (1 = uniform); the number of
    /// cells per segment does not change.
    /// `walls[0]`, `walls[1]`: whether the walls at 0 and at `length` carry electrode edges
    /// (the lines are then drawn towards those walls too).
    pub fn graded(
        length: f64,
        cells: usize,
        targets: &[f64],
        axis_name: &str,
        grading: f64,
        walls: [bool; 2],
    ) -> Result<Self, String> {
        let h = length / cells as f64;
        let tol = 1e-9 * length;
        let mut anchors: Vec<(usize, f64)> = vec![(0, 0.0), (cells, length)];
        let mut sorted: Vec<f64> = targets
            .iter()
            .copied()
            .filter(|&t| t > tol && t < length - tol)
            .collect();
        sorted.sort_by(|a, b| a.partial_cmp(b).unwrap());
        sorted.dedup_by(|a, b| (*a - *b).abs() <= tol);
        for &t in &sorted {
            let i = (t / h).round() as usize;
            if i == 0 || i >= cells {
                return Err(format!(
                    "electrode edge at {axis_name} = {t:.6e} m lies within half a cell of the wall; \
                     domain.cells along {axis_name} = {cells} cannot resolve it: use more cells"
                ));
            }
            if let Some(&(_, other)) = anchors.iter().find(|&&(j, _)| j == i) {
                return Err(format!(
                    "electrode edges at {axis_name} = {other:.6e} m and {t:.6e} m fall on the same grid line \
                     with {cells} cells along {axis_name}: use more cells"
                ));
            }
            anchors.push((i, t));
        }
        anchors.sort_by_key(|a| a.0);
        let mut lines = vec![0.0; cells + 1];
        for w in anchors.windows(2) {
            let (i0, x0) = w[0];
            let (i1, x1) = w[1];
            let left = (i0 != 0 || walls[0]) && grading > 1.0;
            let right = (i1 != cells || walls[1]) && grading > 1.0;
            let sizes = graded_sizes(i1 - i0, left, right, grading);
            let mut x = x0;
            for (j, &hs) in sizes.iter().enumerate() {
                lines[i0 + j] = x;
                x += hs * (x1 - x0);
            }
            lines[i1] = x1;
        }
        for i in 0..cells {
            if lines[i + 1] - lines[i] < 0.25 * h / grading {
                return Err(format!(
                    "electrode edges along {axis_name} make a cell of width {:.3e} m (uniform width {h:.3e} m): \
                     use more cells along {axis_name}",
                    lines[i + 1] - lines[i]
                ));
            }
        }
        Ok(AxisLines {
            lines,
            inv_mean: cells as f64 / length,
        })
    }

    /// Lines given explicitly (strictly increasing, the first 0); `None` otherwise.
    pub fn from_lines(lines: Vec<f64>) -> Option<Self> {
        if lines.len() < 2
            || lines[0] != 0.0
            || lines
                .windows(2)
                .any(|w| w[1].partial_cmp(&w[0]) != Some(std::cmp::Ordering::Greater))
        {
            return None;
        }
        let inv_mean = (lines.len() - 1) as f64 / lines[lines.len() - 1];
        Some(AxisLines { lines, inv_mean })
    }

    /// `cells` equal cells over `length` (m).
    pub fn uniform(length: f64, cells: usize) -> Self {
        Self::snapped(length, cells, &[], "").expect("uniform lines never fail")
    }

    /// Number of cells.
    pub fn cells(&self) -> usize {
        self.lines.len() - 1
    }

    /// The box length along this axis (m).
    pub fn length(&self) -> f64 {
        *self.lines.last().unwrap()
    }

    /// Width of cell `i` (m).
    pub fn width(&self, i: usize) -> f64 {
        self.lines[i + 1] - self.lines[i]
    }

    /// Coordinate of half-line `p` (even: grid line p/2; odd: midpoint of cell p/2).
    pub fn half(&self, p: usize) -> f64 {
        if p.is_multiple_of(2) {
            self.lines[p / 2]
        } else {
            0.5 * (self.lines[p / 2] + self.lines[p / 2 + 1])
        }
    }

    /// Cell index holding `x` and the local coordinate in \[0,1\]; points on a line go to the
    /// cell above it except on the last line. `None` outside [0, length] (beyond round-off).
    pub fn locate(&self, x: f64) -> Option<(usize, f64)> {
        let n = self.cells();
        let len = self.length();
        let tol = 1e-12 * len;
        if !(x >= -tol && x <= len + tol) {
            return None;
        }
        // Lines are never more than about one cell from uniform, so a guess and a few steps
        // locate the cell in constant time.
        let mut i = ((x * self.inv_mean) as isize).clamp(0, n as isize - 1) as usize;
        while i > 0 && x < self.lines[i] {
            i -= 1;
        }
        while i + 1 < n && x >= self.lines[i + 1] {
            i += 1;
        }
        let t = ((x - self.lines[i]) / self.width(i)).clamp(0.0, 1.0);
        Some((i, t))
    }
}

/// Relative cell sizes (summing to 1) of a segment of `m` cells whose singular ends get cells
/// `f` times smaller than uniform, growing geometrically away from them (two singular ends:
/// the two halves mirror each other).
fn graded_sizes(m: usize, left: bool, right: bool, f: f64) -> Vec<f64> {
    let one_sided = |m: usize, f: f64| -> Vec<f64> {
        // h_j = h0 r^j, h0 = 1/(m f), sum = 1: solve (r^m - 1)/(r - 1) = m f for r >= 1.
        if m <= 1 || f <= 1.0 {
            return vec![1.0 / m.max(1) as f64; m.max(1)];
        }
        let target = m as f64 * f;
        let g = |r: f64| {
            if (r - 1.0).abs() < 1e-12 {
                m as f64
            } else {
                (r.powi(m as i32) - 1.0) / (r - 1.0)
            }
        };
        let (mut lo, mut hi) = (1.0, 2.0f64);
        while g(hi) < target {
            hi *= 2.0;
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if g(mid) < target {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        let r = 0.5 * (lo + hi);
        let h0 = 1.0 / target;
        (0..m).map(|j| h0 * r.powi(j as i32)).collect()
    };
    match (left, right) {
        (false, false) => vec![1.0 / m as f64; m],
        (true, false) => one_sided(m, f),
        (false, true) => one_sided(m, f).into_iter().rev().collect(),
        (true, true) => {
            // mirror halves; an odd count gets a middle cell as large as the largest
            let half = m / 2;
            let mut a = one_sided(half.max(1), f);
            if m % 2 == 1 {
                let last = *a.last().unwrap();
                a.push(last);
            }
            let mut b: Vec<f64> = a[..half].iter().rev().copied().collect();
            let mut out = a;
            out.append(&mut b);
            let total: f64 = out.iter().sum();
            out.iter_mut().for_each(|x| *x /= total);
            out
        }
    }
}

/// Local corner numbering of a cell: bit 0 = x, bit 1 = y, bit 2 = z.
pub fn corner_offset(c: usize) -> [usize; 3] {
    [c & 1, (c >> 1) & 1, (c >> 2) & 1]
}

/// The six axis permutations, in a fixed order (tetrahedron `t` of a cell uses `PERMS[t]`).
pub const PERMS: [[usize; 3]; 6] = [
    [0, 1, 2],
    [0, 2, 1],
    [1, 0, 2],
    [1, 2, 0],
    [2, 0, 1],
    [2, 1, 0],
];

/// Local edge order of a P2 tetrahedron (VTK's QUADRATIC_TETRA order).
pub const TET_EDGES: [[usize; 2]; 6] = [[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]];

/// Index of a point in the 3x3x3 block of P2 nodes of a cell, from block coordinates in {0,1,2}.
pub fn block_index(b: [usize; 3]) -> usize {
    b[0] + 3 * b[1] + 9 * b[2]
}

/// Block coordinates of block index `l`.
pub fn block_coords(l: usize) -> [usize; 3] {
    [l % 3, (l / 3) % 3, l / 9]
}

/// The ten P2 nodes of tetrahedron `t` of a cell with reflection flags `r` (bit k set: axis k
/// reflected), as indices into the cell's 3x3x3 block, in VTK order (4 vertices, then edges).
pub fn tet_block_nodes(r: usize, t: usize) -> [usize; 10] {
    let p = PERMS[t];
    // Chain of corners in the reflected frame: 0 -> e_p0 -> e_p0 + e_p1 -> (1,1,1).
    let mut corners = [[0usize; 3]; 4];
    let mut c = [0usize; 3];
    corners[0] = c;
    for s in 0..3 {
        c[p[s]] = 1;
        corners[s + 1] = c;
    }
    // Back to the cell frame.
    for cc in corners.iter_mut() {
        for k in 0..3 {
            if (r >> k) & 1 == 1 {
                cc[k] = 1 - cc[k];
            }
        }
    }
    let mut out = [0usize; 10];
    for v in 0..4 {
        out[v] = block_index([2 * corners[v][0], 2 * corners[v][1], 2 * corners[v][2]]);
    }
    for (e, [a, b]) in TET_EDGES.iter().enumerate() {
        let m = [
            corners[*a][0] + corners[*b][0],
            corners[*a][1] + corners[*b][1],
            corners[*a][2] + corners[*b][2],
        ];
        out[4 + e] = block_index(m);
    }
    out
}

/// A point located in the mesh.
#[derive(Clone, Copy, Debug)]
pub struct Location {
    /// The cell's index along each axis.
    pub cell: [usize; 3],
    /// Tetrahedron within the cell (0..6).
    pub tet: usize,
    /// Barycentric coordinates of the point in that tetrahedron (vertex order of `tet_block_nodes`).
    pub bary: [f64; 4],
}

/// The box mesh.
#[derive(Clone, Debug)]
pub struct Mesh {
    /// The grid lines along x, y and z.
    pub axes: [AxisLines; 3],
}

impl Mesh {
    /// The mesh of the box with these grid lines.
    pub fn new(axes: [AxisLines; 3]) -> Self {
        Mesh { axes }
    }

    /// Uniform mesh of a box.
    pub fn uniform(size: [f64; 3], cells: [usize; 3]) -> Self {
        Mesh::new([
            AxisLines::uniform(size[0], cells[0]),
            AxisLines::uniform(size[1], cells[1]),
            AxisLines::uniform(size[2], cells[2]),
        ])
    }

    /// Cells along each axis.
    pub fn cells(&self) -> [usize; 3] {
        [
            self.axes[0].cells(),
            self.axes[1].cells(),
            self.axes[2].cells(),
        ]
    }

    /// The box size along each axis (m).
    pub fn size(&self) -> [f64; 3] {
        [
            self.axes[0].length(),
            self.axes[1].length(),
            self.axes[2].length(),
        ]
    }

    /// Number of cells.
    pub fn n_cells(&self) -> usize {
        let c = self.cells();
        c[0] * c[1] * c[2]
    }

    /// Number of tetrahedra (6 per cell).
    pub fn n_tets(&self) -> usize {
        6 * self.n_cells()
    }

    /// P1 node grid dimensions (vertices).
    pub fn p1_dims(&self) -> [usize; 3] {
        let c = self.cells();
        [c[0] + 1, c[1] + 1, c[2] + 1]
    }

    /// P2 node grid dimensions (half lines).
    pub fn p2_dims(&self) -> [usize; 3] {
        let c = self.cells();
        [2 * c[0] + 1, 2 * c[1] + 1, 2 * c[2] + 1]
    }

    /// Number of P1 nodes (vertices).
    pub fn n_p1(&self) -> usize {
        let d = self.p1_dims();
        d[0] * d[1] * d[2]
    }

    /// Number of P2 nodes.
    pub fn n_p2(&self) -> usize {
        let d = self.p2_dims();
        d[0] * d[1] * d[2]
    }

    /// Linear index of P2 node at half-grid coordinates `p`.
    #[inline]
    pub fn p2_index(&self, p: [usize; 3]) -> usize {
        let d = self.p2_dims();
        p[0] + d[0] * (p[1] + d[1] * p[2])
    }

    /// Half-grid coordinates of P2 node `n`.
    #[inline]
    pub fn p2_coords(&self, n: usize) -> [usize; 3] {
        let d = self.p2_dims();
        [n % d[0], (n / d[0]) % d[1], n / (d[0] * d[1])]
    }

    /// Linear index of P1 node (vertex) `v`.
    #[inline]
    pub fn p1_index(&self, v: [usize; 3]) -> usize {
        let d = self.p1_dims();
        v[0] + d[0] * (v[1] + d[1] * v[2])
    }

    /// The P2 node of vertex `v`.
    pub fn p1_to_p2(&self, v: [usize; 3]) -> usize {
        self.p2_index([2 * v[0], 2 * v[1], 2 * v[2]])
    }

    /// Position of P2 node `n`.
    pub fn p2_point(&self, n: usize) -> [f64; 3] {
        let p = self.p2_coords(n);
        [
            self.axes[0].half(p[0]),
            self.axes[1].half(p[1]),
            self.axes[2].half(p[2]),
        ]
    }

    /// All P2 node positions.
    pub fn p2_points(&self) -> Vec<[f64; 3]> {
        (0..self.n_p2()).map(|n| self.p2_point(n)).collect()
    }

    /// Reflection flags of cell `c` (J1 triangulation: odd index = reflected axis).
    #[inline]
    pub fn reflection(c: [usize; 3]) -> usize {
        (c[0] & 1) | ((c[1] & 1) << 1) | ((c[2] & 1) << 2)
    }

    /// Linear cell index.
    #[inline]
    pub fn cell_index(&self, c: [usize; 3]) -> usize {
        let n = self.cells();
        c[0] + n[0] * (c[1] + n[1] * c[2])
    }

    /// Per-axis cell coordinates of linear cell index `i` (inverse of [`Mesh::cell_index`]).
    #[inline]
    pub fn cell_coords(&self, i: usize) -> [usize; 3] {
        let n = self.cells();
        [i % n[0], (i / n[0]) % n[1], i / (n[0] * n[1])]
    }

    /// Global P2 node of block index `l` of cell `c`.
    #[inline]
    pub fn cell_node(&self, c: [usize; 3], l: usize) -> usize {
        let b = block_coords(l);
        self.p2_index([2 * c[0] + b[0], 2 * c[1] + b[1], 2 * c[2] + b[2]])
    }

    /// Cell widths.
    pub fn cell_widths(&self, c: [usize; 3]) -> [f64; 3] {
        [
            self.axes[0].width(c[0]),
            self.axes[1].width(c[1]),
            self.axes[2].width(c[2]),
        ]
    }

    /// The smallest width of the cell holding `x` (clamped into the box).
    pub fn min_cell_width_near(&self, x: [f64; 3]) -> f64 {
        let mut w = f64::INFINITY;
        for (k, ax) in self.axes.iter().enumerate() {
            let t = x[k].clamp(0.0, ax.length());
            let i = ax.locate(t).map_or(0, |(i, _)| i);
            w = w.min(ax.width(i));
        }
        w
    }

    /// Lower corner of a cell.
    pub fn cell_origin(&self, c: [usize; 3]) -> [f64; 3] {
        [
            self.axes[0].lines[c[0]],
            self.axes[1].lines[c[1]],
            self.axes[2].lines[c[2]],
        ]
    }

    /// Global P2 nodes of tetrahedron `t` of cell `c`, VTK order.
    pub fn tet_nodes(&self, c: [usize; 3], t: usize) -> [usize; 10] {
        let r = Self::reflection(c);
        let loc = tet_block_nodes(r, t);
        let mut out = [0; 10];
        for i in 0..10 {
            out[i] = self.cell_node(c, loc[i]);
        }
        out
    }

    /// All tetrahedra as P2 node lists (for output).
    pub fn all_tets(&self) -> Vec<[usize; 10]> {
        let mut out = Vec::with_capacity(self.n_tets());
        for ci in 0..self.n_cells() {
            let c = self.cell_coords(ci);
            for t in 0..6 {
                out.push(self.tet_nodes(c, t));
            }
        }
        out
    }

    /// Locate a point: the tetrahedron holding it and its barycentric coordinates, in constant
    /// time (axis lookups, then a sort of three local coordinates). `None` outside the box.
    pub fn locate(&self, x: [f64; 3]) -> Option<Location> {
        let mut cell = [0usize; 3];
        let mut xi = [0.0; 3];
        for k in 0..3 {
            let (i, t) = self.axes[k].locate(x[k])?;
            cell[k] = i;
            xi[k] = t;
        }
        let r = Self::reflection(cell);
        for (k, v) in xi.iter_mut().enumerate() {
            if (r >> k) & 1 == 1 {
                *v = 1.0 - *v;
            }
        }
        // The Kuhn simplex holding xi is the one whose permutation sorts xi descending.
        let mut p = [0usize, 1, 2];
        p.sort_by(|&a, &b| xi[b].partial_cmp(&xi[a]).unwrap().then(a.cmp(&b)));
        let tet = PERMS.iter().position(|q| *q == p).unwrap();
        let bary = [
            1.0 - xi[p[0]],
            xi[p[0]] - xi[p[1]],
            xi[p[1]] - xi[p[2]],
            xi[p[2]],
        ];
        Some(Location { cell, tet, bary })
    }

    /// P2 nodes lying on a wall (a plane of the half grid).
    pub fn wall_nodes(&self, wall: Wall) -> Vec<usize> {
        let d = self.p2_dims();
        let a = wall.axis();
        let fixed = if wall.is_upper() { d[a] - 1 } else { 0 };
        let [t0, t1] = wall.tangential_axes();
        let mut out = Vec::with_capacity(d[t0] * d[t1]);
        for j in 0..d[t1] {
            for i in 0..d[t0] {
                let mut p = [0; 3];
                p[a] = fixed;
                p[t0] = i;
                p[t1] = j;
                out.push(self.p2_index(p));
            }
        }
        out
    }

    /// Boundary triangles of a wall as six P2 nodes each (3 vertices, then the midpoints of
    /// edges (0,1), (1,2), (0,2)), outward orientation not implied.
    pub fn wall_faces(&self, wall: Wall) -> Vec<[usize; 6]> {
        let a = wall.axis();
        let n = self.cells();
        let [t0, t1] = wall.tangential_axes();
        let layer = if wall.is_upper() { n[a] - 1 } else { 0 };
        let mut out = Vec::new();
        for j in 0..n[t1] {
            for i in 0..n[t0] {
                let mut c = [0; 3];
                c[a] = layer;
                c[t0] = i;
                c[t1] = j;
                let r = Self::reflection(c);
                let wall_side = if wall.is_upper() { 2 } else { 0 };
                for t in 0..6 {
                    let nodes = tet_block_nodes(r, t);
                    let on: Vec<usize> = (0..4)
                        .filter(|&v| block_coords(nodes[v])[a] == wall_side)
                        .collect();
                    if on.len() == 3 {
                        let v = [nodes[on[0]], nodes[on[1]], nodes[on[2]]];
                        let mid = |x: usize, y: usize| {
                            let bx = block_coords(x);
                            let by = block_coords(y);
                            block_index([
                                (bx[0] + by[0]) / 2,
                                (bx[1] + by[1]) / 2,
                                (bx[2] + by[2]) / 2,
                            ])
                        };
                        let loc = [
                            v[0],
                            v[1],
                            v[2],
                            mid(v[0], v[1]),
                            mid(v[1], v[2]),
                            mid(v[0], v[2]),
                        ];
                        let mut g = [0; 6];
                        for q in 0..6 {
                            g[q] = self.cell_node(c, loc[q]);
                        }
                        out.push(g);
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vol(p: [[f64; 3]; 4]) -> f64 {
        let a = [p[1][0] - p[0][0], p[1][1] - p[0][1], p[1][2] - p[0][2]];
        let b = [p[2][0] - p[0][0], p[2][1] - p[0][1], p[2][2] - p[0][2]];
        let c = [p[3][0] - p[0][0], p[3][1] - p[0][1], p[3][2] - p[0][2]];
        (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]))
            / 6.0
    }

    #[test]
    fn six_tets_fill_each_cell() {
        let m = Mesh::uniform([1.0, 2.0, 3.0], [3, 2, 2]);
        for ci in 0..m.n_cells() {
            let c = m.cell_coords(ci);
            let w = m.cell_widths(c);
            let mut total = 0.0;
            for t in 0..6 {
                let n = m.tet_nodes(c, t);
                let v = vol([
                    m.p2_point(n[0]),
                    m.p2_point(n[1]),
                    m.p2_point(n[2]),
                    m.p2_point(n[3]),
                ]);
                assert!(v.abs() > 1e-12);
                total += v.abs();
            }
            assert!((total - w[0] * w[1] * w[2]).abs() < 1e-12);
        }
    }

    #[test]
    fn mesh_is_conforming_every_interior_face_shared_by_two_tets() {
        use std::collections::HashMap;
        let m = Mesh::uniform([1.0, 1.0, 1.0], [3, 3, 2]);
        let mut faces: HashMap<[usize; 3], usize> = HashMap::new();
        for ci in 0..m.n_cells() {
            let c = m.cell_coords(ci);
            for t in 0..6 {
                let n = m.tet_nodes(c, t);
                for skip in 0..4 {
                    let mut f: Vec<usize> = (0..4).filter(|&v| v != skip).map(|v| n[v]).collect();
                    f.sort();
                    *faces.entry([f[0], f[1], f[2]]).or_default() += 1;
                }
            }
        }
        // A face used once must lie on the boundary; a conforming mesh uses interior faces twice.
        let d = m.p2_dims();
        for (f, count) in faces {
            assert!(count <= 2);
            if count == 1 {
                let on_boundary = (0..3).any(|k| {
                    f.iter().all(|&n| m.p2_coords(n)[k] == 0)
                        || f.iter().all(|&n| m.p2_coords(n)[k] == d[k] - 1)
                });
                assert!(on_boundary, "hanging face {f:?}");
            }
        }
    }

    #[test]
    fn edge_midpoints_are_midpoints() {
        let m = Mesh::new([
            AxisLines::snapped(1.0, 8, &[0.3], "x").unwrap(),
            AxisLines::uniform(0.5, 4),
            AxisLines::snapped(1.0, 8, &[0.2, 0.8], "z").unwrap(),
        ]);
        for ci in 0..m.n_cells() {
            let c = m.cell_coords(ci);
            for t in 0..6 {
                let n = m.tet_nodes(c, t);
                for (e, [a, b]) in TET_EDGES.iter().enumerate() {
                    let pa = m.p2_point(n[*a]);
                    let pb = m.p2_point(n[*b]);
                    let pm = m.p2_point(n[4 + e]);
                    for k in 0..3 {
                        assert!((0.5 * (pa[k] + pb[k]) - pm[k]).abs() < 1e-14);
                    }
                }
            }
        }
    }

    #[test]
    fn snapping_puts_lines_on_targets() {
        let a = AxisLines::snapped(1e-3, 32, &[0.2e-3, 0.4e-3, 0.6e-3, 0.8e-3], "z").unwrap();
        for t in [0.2e-3, 0.4e-3, 0.6e-3, 0.8e-3] {
            assert!(a.lines.iter().any(|&l| (l - t).abs() < 1e-18));
        }
        // symmetric targets give symmetric lines
        for i in 0..=32 {
            assert!((a.lines[i] + a.lines[32 - i] - 1e-3).abs() < 1e-15);
        }
        assert!(AxisLines::snapped(1.0, 4, &[0.5, 0.52], "z").is_err());
    }

    #[test]
    fn point_location_recovers_points() {
        let m = Mesh::new([
            AxisLines::snapped(1.0, 6, &[0.3], "x").unwrap(),
            AxisLines::uniform(0.5, 3),
            AxisLines::uniform(1.0, 5),
        ]);
        let mut lcg = crate::linalg::Lcg::new(12345);
        let mut rnd = || lcg.uniform();
        for _ in 0..2000 {
            let x = [rnd(), 0.5 * rnd(), rnd()];
            let loc = m.locate(x).unwrap();
            assert!(loc.bary.iter().all(|&b| b >= -1e-14));
            let n = m.tet_nodes(loc.cell, loc.tet);
            let mut y = [0.0; 3];
            for v in 0..4 {
                let p = m.p2_point(n[v]);
                for k in 0..3 {
                    y[k] += loc.bary[v] * p[k];
                }
            }
            for k in 0..3 {
                assert!((x[k] - y[k]).abs() < 1e-13);
            }
        }
        assert!(m.locate([1.1, 0.1, 0.1]).is_none());
    }

    #[test]
    fn wall_faces_tile_the_wall() {
        let m = Mesh::uniform([1.0, 0.5, 2.0], [4, 2, 3]);
        for w in Wall::ALL {
            let faces = m.wall_faces(w);
            let [t0, t1] = w.tangential_axes();
            let s = m.size();
            let mut area = 0.0;
            for f in &faces {
                let p: Vec<[f64; 3]> = f[..3].iter().map(|&n| m.p2_point(n)).collect();
                let u = [p[1][t0] - p[0][t0], p[1][t1] - p[0][t1]];
                let v = [p[2][t0] - p[0][t0], p[2][t1] - p[0][t1]];
                area += 0.5 * (u[0] * v[1] - u[1] * v[0]).abs();
                for &n in f {
                    let q = m.p2_point(n);
                    let want = if w.is_upper() { s[w.axis()] } else { 0.0 };
                    assert!((q[w.axis()] - want).abs() < 1e-14);
                }
            }
            assert!((area - s[t0] * s[t1]).abs() < 1e-12, "{w:?}");
        }
    }
}
