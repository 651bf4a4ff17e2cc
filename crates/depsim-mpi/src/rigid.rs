//! The particles' rigid-body operator (`depsim::particles::RigidOperator`) on a rank's slab,
//! without MPI: every rank holds the whole operator in the global numbering (the particles
//! are replicated), and a product is the sum over the ranks of each rank's part of the
//! velocity at the collocation points ([`owned_point_values`], summed by the caller), then
//! each rank's spread onto its owned nodes ([`add_owned`]). The DLM step reads and writes
//! the nodes its points interpolate from: [`owned_node_values`] gives a rank's part of those.

use crate::slab::Slab;
use depsim::particles::RigidOperator;

/// This rank's part of the velocity at the operator's points (3 values a point): the sum
/// over its owned nodes of `x` (local, the components stacked, `3 n2`); the parts of all
/// ranks sum to the point values of the whole field.
pub fn owned_point_values(op: &RigidOperator, slab: &Slab, x: &[f64], v: &mut Vec<f64>) {
    let n2 = slab.local_nodes();
    v.clear();
    v.resize(3 * op.points(), 0.0);
    op.point_values_with(
        |c, g| slab.owned_local_node(g).map_or(0.0, |l| x[c * n2 + l]),
        v,
    );
}

/// `y += A_pen x` on this rank's owned rows from the summed point values `v` of `x`
/// (overwritten).
pub fn add_owned(op: &RigidOperator, slab: &Slab, v: &mut [f64], y: &mut [f64]) {
    let n2 = slab.local_nodes();
    op.apply_points_with(v, |c, g, val| {
        if let Some(l) = slab.owned_local_node(g) {
            y[c * n2 + l] += val;
        }
    });
}

/// This rank's values of `u` (local, per component) at the global nodes `nodes`, 3 a node,
/// zero at the nodes it does not own: summed over the ranks, every node's value once.
pub fn owned_node_values(slab: &Slab, nodes: &[usize], u: &[Vec<f64>; 3], out: &mut Vec<f64>) {
    out.clear();
    out.resize(3 * nodes.len(), 0.0);
    for (i, &g) in nodes.iter().enumerate() {
        if let Some(l) = slab.owned_local_node(g) {
            for c in 0..3 {
                out[3 * i + c] = u[c][l];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use depsim::mesh::Mesh;
    use depsim::particles::{Dlm, DlmParams, RigidBody};

    /// Two particles, one across the cut between ranks 0 and 1 of 3 (the box cut along x):
    /// the ranks' point values summed, then each rank's owned rows, put together, are the
    /// serial product to rounding (the sums' order differs), and every node of the DLM's
    /// is counted once.
    #[test]
    fn the_ranks_parts_of_the_rigid_operator_sum_to_the_serial_product() {
        let mesh = Mesh::uniform([1.2e-3, 0.6e-3, 0.6e-3], [12, 6, 6]);
        let n = mesh.n_p2();
        let p = DlmParams {
            rho_l: 1000.0,
            dt: 1e-3,
            rtol: 1e-10,
            max_iter: 200,
        };
        let bodies = vec![
            RigidBody::new([0.4e-3, 0.3e-3, 0.3e-3], 0.12e-3, 1500.0),
            RigidBody::new([0.85e-3, 0.28e-3, 0.33e-3], 0.1e-3, 1200.0),
        ];
        let mut dlm = Dlm::new(&mesh);
        dlm.prepare(&mesh, &bodies, &p).unwrap();
        let d = mesh.p2_dims();
        let fixed: Vec<bool> = (0..n)
            .map(|i| {
                let q = mesh.p2_coords(i);
                (0..3).any(|k| q[k] == 0 || q[k] == d[k] - 1)
            })
            .collect();
        let mut op = RigidOperator::default();
        op.rebuild(&dlm, &bodies, |g| fixed[g], p.rho_l, p.dt, 30.0);
        let x: Vec<f64> = (0..3 * n)
            .map(|i| {
                if fixed[i % n] {
                    0.0
                } else {
                    depsim::linalg::pseudo_random(i)
                }
            })
            .collect();
        let mut serial = vec![0.0; 3 * n];
        op.apply_add(&x, &mut serial);
        let ranks = 3;
        let slabs: Vec<Slab> = (0..ranks)
            .map(|r| Slab::new(mesh.cells(), ranks, r).unwrap())
            .collect();
        assert_eq!(slabs[0].axis, 0);
        // The first particle spans the cut between ranks 0 and 1 (x = 0.4 mm, cell 4).
        assert_eq!(slabs[1].cells.start, 4);
        let local = |s: &Slab, g: &[f64]| -> Vec<f64> {
            let m = s.local_nodes();
            (0..3 * m)
                .map(|k| g[(k / m) * n + s.global_node(k % m)])
                .collect()
        };
        let mut v = vec![0.0; 3 * op.points()];
        let mut part = Vec::new();
        for s in &slabs {
            owned_point_values(&op, s, &local(s, &x), &mut part);
            v.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
        }
        let mut joined = vec![0.0; 3 * n];
        for s in &slabs {
            let m = s.local_nodes();
            let mut y = vec![0.0; 3 * m];
            add_owned(&op, s, &mut v.clone(), &mut y);
            for l in s.owned_runs().into_iter().flatten() {
                for c in 0..3 {
                    joined[c * n + s.global_node(l)] = y[c * m + l];
                }
            }
        }
        let scale = serial.iter().fold(0.0f64, |a, b| a.max(b.abs()));
        assert!(scale > 0.0);
        let diff = serial
            .iter()
            .zip(&joined)
            .fold(0.0f64, |a, (s, j)| a.max((s - j).abs()));
        assert!(diff <= 1e-13 * scale, "{diff:e} of {scale:e}");
        // The DLM's nodes: every one owned by exactly one rank.
        let u = [x[..n].to_vec(), x[n..2 * n].to_vec(), x[2 * n..].to_vec()];
        let mut sum = vec![0.0; 3 * dlm.nodes().len()];
        for s in &slabs {
            let lu = local(s, &x);
            let m = s.local_nodes();
            let lu = [
                lu[..m].to_vec(),
                lu[m..2 * m].to_vec(),
                lu[2 * m..].to_vec(),
            ];
            owned_node_values(s, dlm.nodes(), &lu, &mut part);
            sum.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
        }
        for (i, &g) in dlm.nodes().iter().enumerate() {
            for c in 0..3 {
                assert_eq!(sum[3 * i + c], u[c][g]);
            }
        }
    }
}
