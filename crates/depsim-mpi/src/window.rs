//! A box of the global mesh's cells around a point, as a mesh of its own, with its nodes in
//! the global numbering: where the ranks gather the potentials a stress shell reads
//! (`crate::shells`). No MPI.

use crate::slab::Slab;
use depsim::forces::patch::Patch;
use depsim::mesh::Mesh;

/// A box of the global mesh's cells around a shell, and its nodes in the global numbering.
pub struct Window {
    /// The box's cells as a mesh of its own (factor 1: the global cells, shifted to the box's
    /// corner).
    pub patch: Patch,
    /// The global P2 node of each of the box mesh's nodes.
    pub nodes: Vec<usize>,
}

impl Window {
    /// The cells of `global` within `reach` of `center` along each axis and one cell more on
    /// each side inside the box (two below where the first would be odd): the box's outer
    /// cells then lie beyond `reach` (the shell integral takes a mesh's outermost cells for
    /// walls, and these are not; where the box meets the device's wall its outer cells are
    /// the wall's).
    pub fn around(global: &Mesh, center: [f64; 3], reach: f64) -> Window {
        let (mut lo, mut hi) = Patch::cells_around(global, center, reach);
        let cells = global.cells();
        for k in 0..3 {
            lo[k] = lo[k].saturating_sub(1);
            // An even first cell: the box's cells are then split into tetrahedra as the
            // global mesh's (the split alternates with the cell's parity, `Mesh::reflection`).
            lo[k] -= lo[k] % 2;
            hi[k] = (hi[k] + 1).min(cells[k]);
        }
        let patch = Patch::from_cells(global, lo, hi, 1);
        let nodes = (0..patch.mesh.n_p2())
            .map(|q| {
                let p = patch.mesh.p2_coords(q);
                global.p2_index([0, 1, 2].map(|k| p[k] + 2 * lo[k]))
            })
            .collect();
        Window { patch, nodes }
    }

    /// This rank's values of the local vector `v` at the box's nodes it owns, added to `out`
    /// (zero elsewhere): summed over the ranks, every node's value once.
    pub fn add_owned(&self, slab: &Slab, v: &[f64], out: &mut [f64]) {
        for (o, &g) in out.iter_mut().zip(&self.nodes) {
            if let Some(l) = slab.owned_local_node(g) {
                *o += v[l];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use depsim::mesh::AxisLines;

    /// On a graded mesh, around points in the middle, by a wall and in a corner: the box holds
    /// every cell the ball of `reach` touches, its outer cells lie beyond the ball except on
    /// the device's walls, it starts on an even cell, and each box node is its global node.
    #[test]
    fn a_window_holds_the_ball_and_maps_its_nodes_onto_the_global_ones() {
        let lines = [
            vec![0.0, 0.1, 0.25, 0.45, 0.7, 1.0, 1.2, 1.3, 1.5],
            vec![0.0, 0.2, 0.3, 0.35, 0.5, 0.6, 0.8],
            vec![0.0, 0.5, 0.8, 1.0, 1.1, 1.5, 2.0],
        ];
        let global = Mesh::new(lines.map(|l| AxisLines::from_lines(l).unwrap()));
        let cells = global.cells();
        for (center, reach) in [
            ([0.72, 0.33, 1.05], 0.12),
            ([0.05, 0.4, 1.0], 0.2),
            ([1.45, 0.75, 1.9], 0.3),
        ] {
            let w = Window::around(&global, center, reach);
            let (lo, hi) = (w.patch.lo, w.patch.hi);
            for k in 0..3 {
                assert_eq!(lo[k] % 2, 0, "{center:?}: first cell {lo:?}");
                let ax = &global.axes[k];
                // The ball's extent lies inside the box; the box's outer cells beyond it.
                assert!(ax.lines[lo[k]] <= (center[k] - reach).max(0.0));
                assert!(ax.lines[hi[k]] >= (center[k] + reach).min(ax.length()));
                if lo[k] > 0 {
                    assert!(
                        ax.lines[lo[k] + 1] <= center[k] - reach,
                        "{center:?} axis {k}"
                    );
                }
                if hi[k] < cells[k] {
                    assert!(
                        ax.lines[hi[k] - 1] >= center[k] + reach,
                        "{center:?} axis {k}"
                    );
                }
            }
            for (q, &g) in w.nodes.iter().enumerate() {
                let x = w.patch.to_global(w.patch.mesh.p2_point(q));
                let y = global.p2_point(g);
                assert!((0..3).all(|k| (x[k] - y[k]).abs() < 1e-12), "{x:?} {y:?}");
            }
        }
    }
}
