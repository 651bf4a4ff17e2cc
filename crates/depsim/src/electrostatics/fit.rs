//! Gradient and Hessian of the potential at the P2 nodes by a local least-squares fit: a
//! polynomial of degree four fitted to the potential on the 5 x 5 x 5 block of P2 nodes around
//! each node (the nodes form a tensor-product lattice, the cells' vertices and their edge, face
//! and body midpoints), differentiated at the node. It gives grad|E|^2 = 2 H grad phi (and the
//! AC field's curl(Re E x Im E)) where the averaged element derivatives of
//! [`super::FieldSolution`] are first-order accurate at best.
//!
//! Why by hand: this is the polynomial-preserving recovery of Zhang and Naga (SIAM J. Sci.
//! Comput. 26:1192, 2005) applied to the second derivatives, a fit of degree k + 2 for P_k
//! elements; no crate does patch recovery, and on this lattice the fit's weights depend only on
//! the block's node offsets, so they are computed once per distinct block shape (5 per axis
//! on a uniform mesh, the centred block and four shifted ones at the walls, so 125; more where
//! grid lines were snapped) and each node
//! costs nine dot products of length 125.
//!
//! Five nodes per direction are the fewest that determine a quartic; the block spans one cell
//! each way. Near a wall it is shifted inwards (one-sided). A node whose block reaches into a
//! cell a particle touches gets no fit (the potential has a kink at the particle surface):
//! there the caller keeps the averaged derivatives. Measured against the independent 2D
//! reference of the particle-free devices (docs/VALIDATION.md): the worst grad|E|^2 error at
//! 32x16x32 cells 9.2 / 10.0 % -> 1.62 / 1.68 % (side wall / cage), the cage's median 0.94 % ->
//! 0.21 %.

use crate::mesh::Mesh;
use rayon::prelude::*;
use std::collections::HashMap;

/// Nodes per direction in the block (2 each side).
const BLOCK: usize = 5;
/// Degree of the fitted polynomial.
const DEGREE: usize = 4;

/// grad phi and the Hessian (xx, yy, zz, xy, xz, yz) at one node.
pub(super) type Derivs = ([f64; 3], [f64; 6]);

/// The exponents of the monomials of degree <= DEGREE.
fn monomials() -> Vec<[i32; 3]> {
    let mut v = vec![];
    for t in 0..=DEGREE as i32 {
        for a in (0..=t).rev() {
            for b in (0..=(t - a)).rev() {
                v.push([a, b, t - a - b]);
            }
        }
    }
    v
}

/// d^n t^a / dt^n at t.
fn dpow(a: i32, n: i32, t: f64) -> f64 {
    if a < n {
        return 0.0;
    }
    let f: f64 = ((a - n + 1)..=a).map(f64::from).product();
    f * t.powi(a - n)
}

/// The weights turning the block's 125 values into the derivatives of the fit at the centre
/// node: gradient (x, y, z) and Hessian (xx, yy, zz, xy, xz, yz), per unit offset.
/// `offsets[k]` are the block's node offsets along axis k from the centre node, in units of
/// that axis's mean node spacing. The polynomial is fitted in coordinates scaled to [-1, 1]
/// over the block (well conditioned also for the one-sided blocks at walls).
fn block_weights(offsets: &[[f64; BLOCK]; 3]) -> Option<[[f64; BLOCK * BLOCK * BLOCK]; 9]> {
    let mono = monomials();
    let m = mono.len();
    let n = BLOCK * BLOCK * BLOCK;
    let mid: [f64; 3] = std::array::from_fn(|k| 0.5 * (offsets[k][0] + offsets[k][BLOCK - 1]));
    let half: [f64; 3] = std::array::from_fn(|k| 0.5 * (offsets[k][BLOCK - 1] - offsets[k][0]));
    let scaled = |k: usize, o: f64| (o - mid[k]) / half[k];
    // Design matrix and normal matrix, equal weights: Gaussian weights about the node (width
    // 2 or 3 node spacings) were tried and converge worse at the walls' one-sided blocks
    // (`depsim validate recovery`: order 1.3 instead of 2.0 from 16 to 32 cells at width 2).
    let mut a = vec![vec![0.0; m]; n];
    for q in 0..n {
        let o = [
            offsets[0][q % BLOCK],
            offsets[1][(q / BLOCK) % BLOCK],
            offsets[2][q / (BLOCK * BLOCK)],
        ];
        let r = [scaled(0, o[0]), scaled(1, o[1]), scaled(2, o[2])];
        for (j, e) in mono.iter().enumerate() {
            a[q][j] = r[0].powi(e[0]) * r[1].powi(e[1]) * r[2].powi(e[2]);
        }
    }
    let mut nm = vec![vec![0.0; m]; m];
    for q in 0..n {
        for i in 0..m {
            let ai = a[q][i];
            for j in 0..=i {
                nm[i][j] += ai * a[q][j];
            }
        }
    }
    // Cholesky N = L L^T (lower triangle).
    let n00 = nm[0][0];
    for j in 0..m {
        let mut d = nm[j][j];
        for k in 0..j {
            d -= nm[j][k] * nm[j][k];
        }
        if d <= 1e-12 * n00 {
            return None;
        }
        let d = d.sqrt();
        nm[j][j] = d;
        for i in (j + 1)..m {
            let mut s = nm[i][j];
            for k in 0..j {
                s -= nm[i][k] * nm[j][k];
            }
            nm[i][j] = s / d;
        }
    }
    // The nine derivative functionals at the centre node (t0 in scaled coordinates) applied to
    // the monomials: d_r . c, with c = N^{-1} A^T v, so the weights are A N^{-1} d_r.
    let t0: [f64; 3] = std::array::from_fn(|k| scaled(k, 0.0));
    let orders: [[i32; 3]; 9] = [
        [1, 0, 0],
        [0, 1, 0],
        [0, 0, 1],
        [2, 0, 0],
        [0, 2, 0],
        [0, 0, 2],
        [1, 1, 0],
        [1, 0, 1],
        [0, 1, 1],
    ];
    let mut out = [[0.0; BLOCK * BLOCK * BLOCK]; 9];
    for (row, ord) in out.iter_mut().zip(&orders) {
        // d/d(offset) = (1/half) d/d(scaled).
        let unit: f64 = (0..3).map(|k| half[k].powi(-ord[k])).product();
        let mut z: Vec<f64> = mono
            .iter()
            .map(|e| unit * (0..3).map(|k| dpow(e[k], ord[k], t0[k])).product::<f64>())
            .collect();
        for i in 0..m {
            let mut s = z[i];
            for k in 0..i {
                s -= nm[i][k] * z[k];
            }
            z[i] = s / nm[i][i];
        }
        for i in (0..m).rev() {
            let mut s = z[i];
            for k in (i + 1)..m {
                s -= nm[k][i] * z[k];
            }
            z[i] = s / nm[i][i];
        }
        for q in 0..n {
            row[q] = (0..m).map(|j| a[q][j] * z[j]).sum::<f64>();
        }
    }
    Some(out)
}

/// Node coordinates of the P2 lattice along each axis.
fn lattice(mesh: &Mesh) -> [Vec<f64>; 3] {
    let d = mesh.p2_dims();
    std::array::from_fn(|k| {
        (0..d[k])
            .map(|i| {
                let mut p = [0usize; 3];
                p[k] = i;
                mesh.p2_point(mesh.p2_index(p))[k]
            })
            .collect()
    })
}

/// The fitted grad phi and Hessian at every P2 node, or `None` where the node's block reaches
/// into one of `touched` (sorted cell indices: the cells a particle touches). `None` for every
/// node if the lattice has fewer than five nodes along an axis.
pub(super) fn fit_derivatives(mesh: &Mesh, touched: &[usize], phi: &[f64]) -> Vec<Option<Derivs>> {
    let dims = mesh.p2_dims();
    let n = mesh.n_p2();
    if dims.iter().any(|&d| d < BLOCK) {
        return vec![None; n];
    }
    let x = lattice(mesh);
    let nc = mesh.cells();
    let mut blocked = vec![false; mesh.n_cells()];
    for &c in touched {
        blocked[c] = true;
    }
    // Per axis and lattice index: the block's first index, its offsets (scaled) and scale.
    type Axis = Vec<(usize, [f64; BLOCK], f64)>;
    let axes: [Axis; 3] = std::array::from_fn(|k| {
        (0..dims[k])
            .map(|i| {
                let s = i.saturating_sub(BLOCK / 2).min(dims[k] - BLOCK);
                let scale = (x[k][s + BLOCK - 1] - x[k][s]) / (BLOCK - 1) as f64;
                // Offsets rounded to 1e-12 of a spacing, so that blocks of one shape share one
                // set of weights whatever the rounding of the coordinates.
                let o = std::array::from_fn(|q| {
                    ((x[k][s + q] - x[k][i]) / scale * 1e12).round() / 1e12
                });
                (s, o, scale)
            })
            .collect()
    });
    // Blocks depend on the index along each axis only through their offsets: number the
    // distinct offsets per axis (ids[k][i]) and compute the weights once per combination,
    // stored node by node (wq[q][r]) for the gather below.
    let mut ids: [Vec<usize>; 3] = Default::default();
    let mut reps: [Vec<usize>; 3] = Default::default();
    for k in 0..3 {
        let mut seen: HashMap<[u64; BLOCK], usize> = HashMap::new();
        for (i, a) in axes[k].iter().enumerate() {
            let next = seen.len();
            let id = *seen.entry(a.1.map(f64::to_bits)).or_insert(next);
            if id == next {
                reps[k].push(i);
            }
            ids[k].push(id);
        }
    }
    let nid = [reps[0].len(), reps[1].len(), reps[2].len()];
    type Weights = Box<[[f64; 9]; BLOCK * BLOCK * BLOCK]>;
    let shapes: Vec<Option<Weights>> = (0..nid[0] * nid[1] * nid[2])
        .into_par_iter()
        .map(|c| {
            let id = [c % nid[0], (c / nid[0]) % nid[1], c / (nid[0] * nid[1])];
            let off: [[f64; BLOCK]; 3] = std::array::from_fn(|k| axes[k][reps[k][id[k]]].1);
            block_weights(&off).map(|w| {
                let mut t = Box::new([[0.0; 9]; BLOCK * BLOCK * BLOCK]);
                for (r, row) in w.iter().enumerate() {
                    for (q, v) in row.iter().enumerate() {
                        t[q][r] = *v;
                    }
                }
                t
            })
        })
        .collect();
    (0..n)
        .into_par_iter()
        .with_min_len(256)
        .map(|node| {
            let p = mesh.p2_coords(node);
            let s = [axes[0][p[0]].0, axes[1][p[1]].0, axes[2][p[2]].0];
            // Cells the block covers: lattice indices s..s+4 lie in cells s/2 ..= (s+3)/2.
            for ck in (s[2] / 2)..=((s[2] + BLOCK - 2) / 2).min(nc[2] - 1) {
                for cj in (s[1] / 2)..=((s[1] + BLOCK - 2) / 2).min(nc[1] - 1) {
                    for ci in (s[0] / 2)..=((s[0] + BLOCK - 2) / 2).min(nc[0] - 1) {
                        if blocked[mesh.cell_index([ci, cj, ck])] {
                            return None;
                        }
                    }
                }
            }
            let shape = ids[0][p[0]] + nid[0] * (ids[1][p[1]] + nid[1] * ids[2][p[2]]);
            let w = shapes[shape].as_ref()?;
            let mut c = [0.0; 9];
            for q2 in 0..BLOCK {
                for q1 in 0..BLOCK {
                    let row = mesh.p2_index([s[0], s[1] + q1, s[2] + q2]);
                    for q0 in 0..BLOCK {
                        let v = phi[row + q0];
                        let wq = &w[q0 + BLOCK * (q1 + BLOCK * q2)];
                        for r in 0..9 {
                            c[r] += wq[r] * v;
                        }
                    }
                }
            }
            let h = [axes[0][p[0]].2, axes[1][p[1]].2, axes[2][p[2]].2];
            let grad = [c[0] / h[0], c[1] / h[1], c[2] / h[2]];
            let hess = [
                c[3] / (h[0] * h[0]),
                c[4] / (h[1] * h[1]),
                c[5] / (h[2] * h[2]),
                c[6] / (h[0] * h[1]),
                c[7] / (h[0] * h[2]),
                c[8] / (h[1] * h[2]),
            ];
            Some((grad, hess))
        })
        .collect()
}

/// H v for the symmetric Hessian (xx, yy, zz, xy, xz, yz).
pub(super) fn hess_times(h: &[f64; 6], v: [f64; 3]) -> [f64; 3] {
    [
        h[0] * v[0] + h[3] * v[1] + h[4] * v[2],
        h[3] * v[0] + h[1] * v[1] + h[5] * v[2],
        h[4] * v[0] + h[5] * v[1] + h[2] * v[2],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fit reproduces every polynomial of degree four exactly, on a uniform and on a
    /// non-uniform (snapped) lattice, at interior nodes and at nodes beside walls.
    #[test]
    fn the_fit_is_exact_for_quartics() {
        use crate::mesh::AxisLines;
        let uniform = Mesh::uniform([1.0, 0.6, 0.8], [6, 4, 5]);
        let snapped = Mesh::new([
            AxisLines::snapped(1.0, 6, &[0.33], "x").unwrap(),
            AxisLines::uniform(0.6, 4),
            AxisLines::snapped(0.8, 5, &[0.1, 0.55], "z").unwrap(),
        ]);
        let f = |x: [f64; 3]| {
            1.0 + 0.3 * x[0] - 2.0 * x[1] + x[0] * x[1] * x[2] + 0.7 * x[0].powi(4)
                - 1.1 * x[1].powi(2) * x[2].powi(2)
                + 0.4 * x[2].powi(3) * x[0]
        };
        let grad = |x: [f64; 3]| {
            [
                0.3 + x[1] * x[2] + 2.8 * x[0].powi(3) + 0.4 * x[2].powi(3),
                -2.0 + x[0] * x[2] - 2.2 * x[1] * x[2].powi(2),
                x[0] * x[1] - 2.2 * x[1].powi(2) * x[2] + 1.2 * x[2].powi(2) * x[0],
            ]
        };
        let hess = |x: [f64; 3]| {
            [
                8.4 * x[0].powi(2),
                -2.2 * x[2].powi(2),
                -2.2 * x[1].powi(2) + 2.4 * x[2] * x[0],
                x[2],
                x[1] + 1.2 * x[2].powi(2),
                x[0] - 4.4 * x[1] * x[2],
            ]
        };
        for mesh in [uniform, snapped] {
            let phi: Vec<f64> = mesh.p2_points().into_iter().map(f).collect();
            let d = fit_derivatives(&mesh, &[], &phi);
            let mut worst: f64 = 0.0;
            for (n, p) in mesh.p2_points().into_iter().enumerate() {
                let (g, h) = d[n].expect("no particle: every node fitted");
                let (ge, he) = (grad(p), hess(p));
                for k in 0..3 {
                    worst = worst.max((g[k] - ge[k]).abs());
                }
                for k in 0..6 {
                    worst = worst.max((h[k] - he[k]).abs());
                }
            }
            assert!(worst < 1e-9, "largest derivative error {worst:e}");
        }
    }

    /// Nodes whose block reaches into a touched cell get no fit, the others do.
    #[test]
    fn blocks_touching_a_particle_cell_are_left_out() {
        let mesh = Mesh::uniform([1.0, 1.0, 1.0], [6, 6, 6]);
        let phi = vec![0.0; mesh.n_p2()];
        let touched = [mesh.cell_index([3, 3, 3])];
        let d = fit_derivatives(&mesh, &touched, &phi);
        // Lattice node (7,7,7) is the centre of cell (3,3,3); (1,1,1) is two cells away.
        assert!(d[mesh.p2_index([7, 7, 7])].is_none());
        // Along x: node 5's block (nodes 3..=7) covers cells 1..=3, node 4's (2..=6) cells
        // 1..=2, ending on the face of cell 3.
        assert!(d[mesh.p2_index([5, 7, 7])].is_none());
        assert!(d[mesh.p2_index([4, 7, 7])].is_some());
        assert!(d[mesh.p2_index([1, 1, 1])].is_some());
    }
}
