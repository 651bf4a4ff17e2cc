//! The Maxwell-stress force on MPI ranks for the particles whose stress shells lie on the
//! mesh's own cells: each shell's integral reads the potentials with and without the
//! particles in the cells it crosses alone, so they are gathered on a box of cells around it
//! (every rank its owned nodes of the box, one all-reduction for all boxes, [`Window`]) and
//! the serial integral runs on the box (`PatchForces::coarse_shell_force`, the box's
//! coordinates shifted to its corner). Where the serial patch method would refine a patch
//! around a particle (near a wall, an electrode edge or another particle,
//! `PatchForces::placements`) there is no force here: [`coarse_shell_forces`] says which.

use crate::potential::{DistributedPotential, SlabComm};
use crate::slab::Slab;
use depsim::fem::Sphere;
use depsim::forces::patch::{Patch, PatchForces, PatchResult, Placement};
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

/// The Maxwell-stress force and torque of every particle of `spheres` (global coordinates)
/// from the potential solved with them (`with`) and without them (`free`) on the same slabs,
/// as the serial patch method gives them where every shell lies on the coarse cells; `Err`
/// names the first particle that needs a refined patch. Collective; every rank gets the
/// results.
pub fn coarse_shell_forces(
    patches: &PatchForces,
    with: &DistributedPotential,
    free: &DistributedPotential,
    spheres: &[Sphere],
    eps_c: f64,
    comm: &mut SlabComm,
) -> Result<Vec<PatchResult>, String> {
    let global = &with.global;
    let mut shells = Vec::with_capacity(spheres.len());
    for (i, p) in patches.placements(global, spheres).into_iter().enumerate() {
        match p {
            Placement::Coarse { shell, h } => shells.push((shell, h)),
            Placement::Patch { h_coarse, .. } => {
                return Err(format!(
                    "particles[{i}] is too close to a wall, an electrode edge or another particle \
                     for its stress shell on the cells of {h_coarse:.3e} m there: the serial patch \
                     method refines a patch around it, which the ranks do not; run on one rank for \
                     its force_mst"
                ))
            }
        }
    }
    // Each box holds the cells its shell reaches (the integral's points lie within the outer
    // radius; the box's lines are the global mesh's).
    let windows: Vec<Window> = shells
        .iter()
        .map(|(g, _)| Window::around(global, g.center, g.r2))
        .collect();
    let total: usize = windows.iter().map(|w| 2 * w.nodes.len()).sum();
    let mut values = vec![0.0; total];
    let mut at = 0;
    for w in &windows {
        let n = w.nodes.len();
        w.add_owned(&with.slab, &with.phi, &mut values[at..at + n]);
        w.add_owned(&free.slab, &free.phi, &mut values[at + n..at + 2 * n]);
        at += 2 * n;
    }
    comm.sum(&mut values);
    let mut at = 0;
    let mut out = Vec::with_capacity(shells.len());
    for (w, (g, h)) in windows.iter().zip(shells) {
        let n = w.nodes.len();
        let (phi, phi0) = values[at..at + 2 * n].split_at(n);
        at += 2 * n;
        let (force, torque) = patches
            .coarse_shell_force(&w.patch, phi, phi0, eps_c, &g)
            .map_err(|e| e.to_string())?;
        out.push(PatchResult {
            force,
            torque,
            shell: g,
            h_fine: h,
        });
    }
    Ok(out)
}
