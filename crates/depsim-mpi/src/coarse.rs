//! The global coarse space of the distributed preconditioner, without MPI: a grid of every
//! `f`-th grid line of the mesh (and the last) along each axis, and the trilinear
//! interpolation of its vertex values, in index space, at the P2 nodes of a rank's local mesh.
//!
//! The interpolation reproduces every function linear in the grid indices and has full
//! rank, so `P^T A P` is SPD and the coarse correction `P (P^T A P)^{-1} P^T` a valid
//! additive term of a CG preconditioner (as `depsim::assembly::prolongation_q1_uneven` for the
//! serial hierarchy's grids that do not halve). The coarse grid is the same on every rank;
//! each rank holds the rows of its local nodes only.

use crate::slab::Slab;

/// The coarse grid: along each axis the fine grid-line indices of its lines.
#[derive(Clone, Debug)]
pub struct CoarseGrid {
    /// Per axis, the fine grid lines kept (0, f, 2f, ..., and the last).
    pub lines: [Vec<usize>; 3],
}

impl CoarseGrid {
    /// Every `f`-th line of `cells` and the last, per axis.
    pub fn new(cells: [usize; 3], f: usize) -> Self {
        let axis = |n: usize| {
            let mut l: Vec<usize> = (0..n).step_by(f.max(1)).collect();
            l.push(n);
            l
        };
        CoarseGrid {
            lines: [axis(cells[0]), axis(cells[1]), axis(cells[2])],
        }
    }

    /// The coarsest grid of at most `max_vertices` vertices whose factor is a power of two
    /// (at least 2), or the grid of factor 2 if none is that small.
    pub fn at_most(cells: [usize; 3], max_vertices: usize) -> Self {
        let mut f = 2;
        let mut best = CoarseGrid::new(cells, f);
        while best.vertices() > max_vertices && cells.iter().any(|&c| c > f) {
            f *= 2;
            best = CoarseGrid::new(cells, f);
        }
        best
    }

    /// The number of coarse vertices.
    pub fn vertices(&self) -> usize {
        self.lines.iter().map(Vec::len).product()
    }

    /// The index of coarse vertex `v`.
    pub fn index(&self, v: [usize; 3]) -> usize {
        v[0] + self.lines[0].len() * (v[1] + self.lines[1].len() * v[2])
    }

    /// The coarse vertices along one axis that interpolate at half-line `p` and their weights.
    fn axis_weights(&self, k: usize, p: usize) -> [(usize, f64); 2] {
        let l = &self.lines[k];
        let s = 0.5 * p as f64;
        let j = match l.iter().rposition(|&x| (x as f64) <= s) {
            Some(j) if j + 1 < l.len() => j,
            _ => l.len() - 2,
        };
        let (a, b) = (l[j] as f64, l[j + 1] as f64);
        let t = (s - a) / (b - a);
        [(j, 1.0 - t), (j + 1, t)]
    }

    /// The interpolation at the local nodes of `slab`, zero at the nodes `fixed` holds.
    pub fn interpolation(&self, slab: &Slab, fixed: Vec<bool>) -> Interpolation {
        let d = slab.local_dims();
        let start = slab.local_planes().start;
        let axes = [0, 1, 2].map(|k| {
            let first = if k == slab.axis { start } else { 0 };
            (first..first + d[k])
                .map(|p| {
                    let [(a, wa), (b, wb)] = self.axis_weights(k, p);
                    [(a as u32, wa), (b as u32, wb)]
                })
                .collect()
        });
        Interpolation {
            axes,
            dims: d,
            coarse: [self.lines[0].len(), self.lines[1].len()],
            fixed,
        }
    }
}

/// The rows of P at a rank's local nodes, held as its three one-dimensional factors (a few
/// numbers per grid line, nothing per node).
pub struct Interpolation {
    axes: [Vec<[(u32, f64); 2]>; 3],
    dims: [usize; 3],
    coarse: [usize; 2],
    fixed: Vec<bool>,
}

impl Interpolation {
    /// Call `f(vertex, weight)` for every coarse vertex of the row of local node `n` (none for a
    /// fixed node; zero weights left out).
    #[inline]
    pub fn row(&self, n: usize, mut f: impl FnMut(usize, f64)) {
        if self.fixed[n] {
            return;
        }
        let d = self.dims;
        let p = [n % d[0], (n / d[0]) % d[1], n / (d[0] * d[1])];
        let [wx, wy, wz] = [0, 1, 2].map(|k| self.axes[k][p[k]]);
        for &(cz, az) in &wz {
            for &(cy, ay) in &wy {
                for &(cx, ax) in &wx {
                    let w = ax * ay * az;
                    if w != 0.0 {
                        let v = cx as usize
                            + self.coarse[0] * (cy as usize + self.coarse[1] * cz as usize);
                        f(v, w);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every row of a free node sums to one and reproduces a function linear in the grid
    /// indices; fixed nodes have empty rows; on every rank of a few decompositions.
    #[test]
    fn the_interpolation_reproduces_linear_functions_on_every_slab() {
        for (cells, f) in [([4, 3, 9], 2), ([8, 4, 6], 4), ([5, 7, 3], 2)] {
            let g = CoarseGrid::new(cells, f);
            let lin = |x: f64, y: f64, z: f64| 1.0 + 2.0 * x - 0.5 * y + 3.0 * z;
            let axis = crate::slab::slab_axis(cells);
            for p in 1..=crate::slab::max_ranks(cells[axis]) {
                for r in 0..p {
                    let s = Slab::new(cells, p, r).unwrap();
                    let mut fixed = vec![false; s.local_nodes()];
                    fixed[0] = true;
                    let p = g.interpolation(&s, fixed);
                    let mut first = vec![];
                    p.row(0, |c, w| first.push((c, w)));
                    assert!(first.is_empty());
                    let d = s.local_dims();
                    for n in 1..s.local_nodes() {
                        let mut row = vec![];
                        p.row(n, |c, w| row.push((c, w)));
                        let mut q = [n % d[0], (n / d[0]) % d[1], n / (d[0] * d[1])];
                        q[s.axis] += s.local_planes().start;
                        let want = lin(0.5 * q[0] as f64, 0.5 * q[1] as f64, 0.5 * q[2] as f64);
                        let (mut sum, mut got) = (0.0, 0.0);
                        for (c, w) in row {
                            let nx = g.lines[0].len();
                            let ny = g.lines[1].len();
                            let v = [c % nx, (c / nx) % ny, c / (nx * ny)];
                            let x = [0, 1, 2].map(|k| g.lines[k][v[k]] as f64);
                            sum += w;
                            got += w * lin(x[0], x[1], x[2]);
                        }
                        assert!((sum - 1.0).abs() < 1e-14);
                        assert!((got - want).abs() < 1e-12, "{got} {want}");
                    }
                }
            }
        }
    }

    #[test]
    fn the_coarse_grid_is_the_coarsest_power_of_two_under_the_cap() {
        let g = CoarseGrid::at_most([64, 32, 64], 1000);
        assert_eq!(g.lines[0], vec![0, 8, 16, 24, 32, 40, 48, 56, 64]);
        assert_eq!(g.vertices(), 9 * 5 * 9);
        assert_eq!(CoarseGrid::new([5, 2, 3], 2).lines[0], vec![0, 2, 4, 5]);
    }
}
