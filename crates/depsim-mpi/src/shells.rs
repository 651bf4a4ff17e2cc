//! The Maxwell-stress force of the serial patch method on MPI ranks ([`SlabCoarse`]: the
//! potentials held in pieces as `PatchForces::compute_on` reads and corrects them).
//!
//! A shell that lies on the mesh's own cells reads the potentials with and without the
//! particles in the cells it crosses alone: they are gathered on a box of cells around it
//! (every rank its owned nodes of the box, one all-reduction for all boxes, [`Window`]) and
//! the serial integral runs on the box (`shell::shell_force_real`, the box's coordinates
//! shifted to its corner by `Patch::shell_in`).
//!
//! A refined patch (a particle near a wall, an electrode edge or another particle) is solved
//! by the rank owning its particle's centre when its box is built (the others keep the box's
//! bounds alone): its boundary data at its faces' nodes come from the rank owning each
//! point's cell (the serial interpolation on the global mesh; every rank's points gathered,
//! one all-reduction), its defects go to every rank (gathered in particle order, as the
//! serial solver adds them) and enter the coarse equations on the ranks owning their rows,
//! the coarse potential is solved again on the slabs, and its force and torque are summed
//! over the ranks (zeros but on its own).

use crate::potential::{DistributedPotential, SlabComm};
use crate::slab::Slab;
use crate::window::Window;
use depsim::electrostatics::{FieldError, PotentialOptions};
use depsim::fem::Sphere;
use depsim::forces::patch::{interpolate_at, locate_clamped, CoarsePotential, ForceTorque};
use depsim::forces::shell::{self, ShellGeometry, ShellRule};
use depsim::forces::ForceError;
use depsim::linalg::cg::CgInfo;
use depsim::mesh::Mesh;

/// The potential with the particles (`with`) and the particle-free one (`free`) on the same
/// slabs, as [`PatchForces::compute_on`] reads and corrects them; every call collective.
pub struct SlabCoarse<'a> {
    /// The potential with the particles (the coarse one the patches correct).
    pub with: &'a mut DistributedPotential,
    /// The particle-free potential on the same slabs (local nodes, ghosts current).
    pub free: &'a [f64],
    /// The particles, in the device's coordinates.
    pub spheres: Vec<Sphere>,
    /// The liquid's relative permittivity.
    pub eps_c: f64,
    /// The communicator.
    pub comm: &'a mut SlabComm,
}

impl<'a> SlabCoarse<'a> {
    /// The potentials of a run's Maxwell-stress stage: `with` set up to move its particles
    /// (`DistributedPotential::for_moving_particles`), its spheres those it has.
    pub fn moving(
        with: &'a mut DistributedPotential,
        free: &'a [f64],
        eps_c: f64,
        comm: &'a mut SlabComm,
    ) -> SlabCoarse<'a> {
        let spheres = with.spheres().expect("a moving potential").to_vec();
        SlabCoarse {
            with,
            free,
            spheres,
            eps_c,
            comm,
        }
    }

    /// Whether this rank owns the cell of `loc` (on the global mesh).
    fn owns(&self, loc: &depsim::mesh::Location) -> bool {
        let slab = &self.with.slab;
        slab.cells.contains(&loc.cell[slab.axis])
    }

    /// This rank's part of the P2 interpolant of `v` (local) at `x`: the serial interpolation
    /// where the rank owns the cell holding `x` on the global mesh, 0 elsewhere.
    fn owned_value(&self, v: &[f64], x: [f64; 3]) -> f64 {
        let (global, slab) = (&self.with.global, &self.with.slab);
        let loc = locate_clamped(global, x);
        if !self.owns(&loc) {
            return 0.0;
        }
        interpolate_at(global, &loc, |n| {
            v[slab.local_node(n).expect("an owned cell's nodes are local")]
        })
    }
}

impl CoarsePotential for SlabCoarse<'_> {
    fn device_mesh(&self) -> &Mesh {
        &self.with.global
    }

    fn spheres(&self) -> &[Sphere] {
        &self.spheres
    }

    fn eps_c(&self) -> f64 {
        self.eps_c
    }

    fn options(&self) -> &PotentialOptions {
        &self.with.options
    }

    fn has_source(&self) -> bool {
        self.with.source_set()
    }

    fn values_at(&mut self, free: bool, xs: &[[f64; 3]]) -> Vec<f64> {
        // Every rank's points (its own patches'), each rank's part of the interpolant at all
        // of them summed, and this rank's share taken back.
        let flat: Vec<f64> = xs.iter().flatten().copied().collect();
        let (all, start) = self.comm.all_gather(&flat);
        let v = if free { self.free } else { &self.with.phi };
        let mut out: Vec<f64> = all
            .chunks_exact(3)
            .map(|x| self.owned_value(v, [x[0], x[1], x[2]]))
            .collect();
        self.comm.sum(&mut out);
        out[start / 3..start / 3 + xs.len()].to_vec()
    }

    fn solves_here(&self, x: [f64; 3]) -> bool {
        self.owns(&locate_clamped(&self.with.global, x))
    }

    fn all_defects(&mut self, mine: Vec<(usize, Vec<(usize, f64)>)>) -> Vec<(usize, f64)> {
        // (particle, node, value) triplets of every rank, in particle order (a particle's
        // pairs all come from the one rank solving it, in their order).
        let flat: Vec<f64> = mine
            .iter()
            .flat_map(|(i, d)| d.iter().flat_map(move |&(c, v)| [*i as f64, c as f64, v]))
            .collect();
        let (all, _) = self.comm.all_gather(&flat);
        let mut triplets: Vec<&[f64]> = all.chunks_exact(3).collect();
        triplets.sort_by_key(|t| t[0] as usize);
        triplets.iter().map(|t| (t[1] as usize, t[2])).collect()
    }

    fn sum_over_processes(&mut self, v: &mut [f64]) {
        self.comm.sum(v);
    }

    fn any_failed(&mut self, failed: bool) -> bool {
        self.comm.max(f64::from(u8::from(failed))) > 0.0
    }

    fn set_defects(&mut self, fine: &[(usize, f64)]) {
        let with = &mut *self.with;
        with.set_source(vec![], self.comm);
        if fine.is_empty() {
            return;
        }
        let slab = &with.slab;
        let mut psi = with.phi.clone();
        let mut rows = vec![];
        for &(c, v) in fine {
            if let Some(l) = slab.local_node(c) {
                if !with.is_fixed(l) {
                    psi[l] = v;
                    if slab.owned_local_node(c).is_some() {
                        rows.push((c, l));
                    }
                }
            }
        }
        rows.sort_unstable();
        rows.dedup();
        let local: Vec<usize> = rows.iter().map(|&(_, l)| l).collect();
        let r = with.residual_rows(&psi, &local);
        with.set_source(
            local.into_iter().zip(r).map(|(i, v)| (i, -v)).collect(),
            self.comm,
        );
    }

    fn resolve(&mut self) -> Result<CgInfo, FieldError> {
        let info = self
            .with
            .solve_from(self.comm, true)
            .map_err(|e| FieldError::Solve {
                phase: "coarse potential with the patches' defects",
                error: e,
            })?;
        Ok(CgInfo {
            iterations: info.iterations,
            residual: info.residual,
            initial_residual: f64::NAN,
        })
    }

    fn coarse_shell_forces(
        &mut self,
        shells: &[ShellGeometry],
        rule: &ShellRule,
    ) -> Result<Vec<ForceTorque>, ForceError> {
        let (global, slab) = (&self.with.global, &self.with.slab);
        let parts = [&self.with.phi[..], self.free];
        window_shell_forces(global, slab, self.comm, &parts, self.eps_c, shells, rule)
    }
}

/// The shell integral of each of `shells` (on the global mesh `global`) from the local
/// vectors `parts` of this rank's `slab`: the potential with the particles and the
/// particle-free one, for an AC field then their imaginary parts (four). Each part is
/// gathered on a box of cells around its shell ([`Window`]: the cells the integral's points
/// reach, within the outer radius; every rank its owned nodes of the box, one all-reduction
/// for all boxes) and the serial integral runs on the box (`shell::shell_force_nodal`).
/// Collective.
pub fn window_shell_forces(
    global: &Mesh,
    slab: &Slab,
    comm: &mut SlabComm,
    parts: &[&[f64]],
    eps_c: f64,
    shells: &[ShellGeometry],
    rule: &ShellRule,
) -> Result<Vec<ForceTorque>, ForceError> {
    let windows: Vec<Window> = shells
        .iter()
        .map(|g| Window::around(global, g.center, g.r2))
        .collect();
    let k = parts.len();
    let total: usize = windows.iter().map(|w| k * w.nodes.len()).sum();
    let mut values = vec![0.0; total];
    let mut at = 0;
    for w in &windows {
        let n = w.nodes.len();
        for p in parts {
            w.add_owned(slab, p, &mut values[at..at + n]);
            at += n;
        }
    }
    comm.sum(&mut values);
    let mut at = 0;
    let mut out = Vec::with_capacity(shells.len());
    for (w, g) in windows.iter().zip(shells) {
        let n = w.nodes.len();
        let v: Vec<&[f64]> = values[at..at + k * n].chunks(n).collect();
        at += k * n;
        let im = (k == 4).then(|| (v[2], v[3]));
        let local = w.patch.shell_in(g);
        out.push(shell::shell_force_nodal(
            &w.patch.mesh,
            v[0],
            v[1],
            im,
            eps_c,
            &local,
            rule,
        )?);
    }
    Ok(out)
}
