//! The Maxwell-stress stages of `depsim run` on MPI ranks, the serial run's electric stage
//! (`simulation::ElectricStage`) with its potentials held in pieces on the slabs: for a real
//! field by the patch method, the shell rule or the surface rule [`SlabMst`], for an AC
//! field [`SlabAcMst`].
//!
//! Every step of [`SlabMst`], as the serial stage: the particles moved in the potential with
//! them (`DistributedPotential::set_particles`: the rows their cells change, on each rank its
//! local mesh), its warm solve (with the last step's patch defects as its source: the lagged
//! correction), the patch method's forces on the slabs (`PatchForces::compute_on` through
//! [`SlabCoarse`]: each patch solved by the rank owning its particle's centre when its box
//! was built) or the shell rule's (each shell integrated on a box gathered around it,
//! [`window_shell_forces`]) or the surface rule's (E recovered on the slabs around the
//! surfaces, each surface point sampled on the rank owning its cell,
//! [`surfaces_on_the_slabs`]), the particle-free field at the centres from the ranks owning
//! them (the point dipole beside the stress), and the serial arithmetic of the applied force
//! (`simulation::mst_wrenches`). Every call is collective, and every rank ends with the same
//! forces. Where particles leave or enter the stage is set up anew with them where they are
//! (the serial `ElectricStage::rebuild`).
//!
//! A checkpoint holds what the serial stage's does ([`SlabMst::save`]): "phi" (each rank
//! writes its owned rows, as the flow's), "mst_particles", the source gathered on rank 0 in
//! the global numbering, and each patch box with its potential from the rank solving it; so
//! either run continues the other's.

use crate::ac::DistributedAcPotential;
use crate::field::SlabField;
use crate::potential::{DistributedPotential, PhasorPotential, PhiRuns, SlabComm};
use crate::shells::{window_shell_forces, SlabCoarse};
use crate::slab::{global_runs, Slab};
use depsim::checkpoint::Checkpoint;
use depsim::electrostatics::{phases_differ, scenario_lossy_spheres, PotentialOptions};
use depsim::fem::Sphere;
use depsim::forces::patch::{Correction, PatchForces, PatchSnapshot};
use depsim::forces::{
    CentreField, ElectricForces, ForceError, ForceParticle, MstMethod, MstOptions, ParticleForces,
};
use depsim::mesh::Mesh;
use depsim::particles::{RigidBody, Wrench};
use depsim::scenario::Scenario;
use depsim::simulation::{
    ac_mst_force_rule, ac_wrenches, checkpoint_ac_mst_centres, checkpoint_mst_particles,
    checkpoint_mst_source, checkpoint_patch_states, force_particles, mst_force_rule, mst_wrenches,
    save_ac_mst_particles, save_mst_state, spheres_of, MstDiagnostics, RunTimes,
};
use std::time::Instant;

/// The Maxwell-stress stage of a real field on this rank's slab (the patch method, the shell
/// rule or the surface rule).
pub struct SlabMst {
    /// The potential with the particles (moving; its source the patches' defects).
    pub with: DistributedPotential,
    /// The particle-free potential at the local nodes and its field recovered on this
    /// rank's slab (its solver dropped).
    free: Vec<f64>,
    field0: SlabField,
    /// The refined patches of the patch method; `None` for the shell and the surface rule on
    /// the mesh.
    patches: Option<PatchForces>,
    forces: ElectricForces,
    options: PotentialOptions,
    /// Where the particles were when the stage was last set up anew (a particle left or
    /// entered).
    at: Option<Vec<[f64; 3]>>,
    /// The source and the patches gathered on rank 0 for the next checkpoint
    /// ([`SlabMst::gather`]).
    gathered: Vec<(usize, f64)>,
    gathered_patches: Vec<Option<PatchSnapshot>>,
}

impl SlabMst {
    /// The stage of `present`'s particles at their positions there, the particle-free
    /// potential `free` (solved, on the same slabs: only its values are kept) with its field
    /// `field0`; the potential
    /// with the particles solved unless `resume` (the checkpoint brings it). Collective.
    pub fn new(
        present: &Scenario,
        free: DistributedPotential,
        field0: SlabField,
        resume: bool,
        comm: &mut SlabComm,
    ) -> Result<SlabMst, String> {
        let options = PotentialOptions::time_loop_for(present);
        // The serial run's force rule: the scenario's method with the other options the
        // defaults.
        let forces = mst_force_rule(present).map_err(|e| e.to_string())?;
        let patches = Self::patches(present, &forces)?;
        let with = Self::potential(present, &options, !resume, comm)?;
        Ok(SlabMst {
            with,
            free: free.phi,
            field0,
            patches,
            forces,
            options,
            at: None,
            gathered: Vec::new(),
            gathered_patches: Vec::new(),
        })
    }

    /// The patch method's refined patches for `present` (none for the shell rule).
    fn patches(present: &Scenario, forces: &ElectricForces) -> Result<Option<PatchForces>, String> {
        if forces.options.method != MstMethod::Patch {
            return Ok(None);
        }
        let mst = MstOptions::for_scenario(present);
        let p = PatchForces::for_scenario(present, mst.patch).map_err(|e| e.to_string())?;
        Ok(Some(p))
    }

    /// The potential with `sc`'s particles, solved from cold if `solve`.
    fn potential(
        sc: &Scenario,
        options: &PotentialOptions,
        solve: bool,
        comm: &mut SlabComm,
    ) -> Result<DistributedPotential, String> {
        let mut with = DistributedPotential::for_moving_particles(sc, options.clone(), comm)?;
        if solve {
            with.solve(comm)
                .map_err(|e| format!("potential with the particles: {e}"))?;
        }
        Ok(with)
    }

    /// Electric force and torque on every body of `present` at the bodies' positions, and the
    /// potential's iterations (with the patches' coarse corrections); seconds into `times`,
    /// the stress's view of its resolution into `diag`. Collective.
    pub fn wrenches(
        &mut self,
        present: &Scenario,
        bodies: &[RigidBody],
        comm: &mut SlabComm,
        times: &mut RunTimes,
        diag: &mut MstDiagnostics,
    ) -> Result<(Vec<Wrench>, usize), String> {
        let t0 = Instant::now();
        self.with
            .set_particles(&spheres_of(present, bodies), comm)
            .map_err(|e| format!("potential (particles moved): {e}"))?;
        let info = self
            .with
            .solve_from(comm, true)
            .map_err(|e| format!("potential: {e}"))?;
        let t1 = Instant::now();
        times.potential += t1.duration_since(t0).as_secs_f64();
        let centres: Vec<[f64; 3]> = bodies.iter().map(|b| b.center).collect();
        let samples = centre_samples(&self.field0, &centres, comm)?;
        let eps_c = present.fluid.permittivity;
        let fp = force_particles(present, bodies);
        let global = &self.with.global;
        let force_err = |e: depsim::forces::ForceError| format!("electric force: {e}");
        let (r, coarse_its) = match self.patches.as_mut() {
            Some(patches) => {
                let res = patches
                    .compute_on(
                        &mut SlabCoarse::moving(&mut self.with, &self.free, eps_c, comm),
                        Correction::Lagged,
                    )
                    .map_err(|e| format!("electric force (patch): {e}"))?;
                let r = self
                    .forces
                    .compute_patched_sampled(&fp, &res, &samples, &self.with.global, eps_c)
                    .map_err(force_err)?;
                (r, patches.last.coarse_iterations)
            }
            None if self.forces.options.method == MstMethod::Surface => {
                // The surface rule: E recovered in the surfaces' balls alone, as serially.
                let surfaces = self.forces.surfaces(&fp, global).map_err(force_err)?;
                let w = &self.with;
                let spheres = w.spheres().expect("a moving potential");
                let field = SlabField::recover_e_near(
                    &w.slab, global, w.offset, &w.phi, spheres, &surfaces, comm,
                );
                let (forces, s) = (&self.forces, &samples);
                let r = surfaces_on_the_slabs(forces, &fp, s, &surfaces, &field, comm, eps_c)?;
                (r, 0)
            }
            None => {
                let parts = [&self.with.phi[..], &self.free];
                // The shell rule, each shell on a box gathered around it.
                let slab = &self.with.slab;
                let r = shells_on_the_mesh(
                    &self.forces,
                    &fp,
                    &samples,
                    global,
                    slab,
                    comm,
                    &parts,
                    eps_c,
                )?;
                (r, 0)
            }
        };
        times.forces += t1.elapsed().as_secs_f64();
        Ok((mst_wrenches(&r, bodies, diag), info.iterations + coarse_its))
    }

    /// The stage set up anew for `present`'s particles at `at` (a particle left or entered:
    /// the serial `ElectricStage::rebuild`), the potential with them solved if `solve`.
    /// Collective.
    pub fn rebuild(
        &mut self,
        present: &Scenario,
        at: Vec<[f64; 3]>,
        solve: bool,
        comm: &mut SlabComm,
    ) -> Result<(), String> {
        let mut placed = present.clone();
        for (p, c) in placed.particles.iter_mut().zip(&at) {
            p.center = *c;
        }
        self.with = Self::potential(&placed, &self.options, solve, comm)?;
        self.patches = Self::patches(present, &self.forces)?;
        self.at = Some(at);
        Ok(())
    }

    /// Where the stage was last set up anew, if a particle entered or left since the start.
    pub fn set_up_at(&self) -> Option<&[[f64; 3]]> {
        self.at.as_deref()
    }

    /// This rank's owned rows of the potential with the particles (runs of consecutive
    /// global nodes), and the source and the patches (each from the rank solving it)
    /// gathered on rank 0 for [`SlabMst::save`]. Collective.
    pub fn gather(&mut self, comm: &mut SlabComm) -> PhiRuns {
        // A patch as one row a value: its particle, then lo, hi and its potential.
        let (mut idx, mut val) = (vec![], vec![]);
        let here = self.patches.as_ref().map_or(vec![], |p| p.snapshot_here());
        for (i, (lo, hi, phi)) in here {
            let v = lo.iter().chain(&hi).map(|&k| k as f64).chain(phi);
            for x in v {
                idx.push(i as u64);
                val.push(x);
            }
        }
        let n = self.with.spheres().map_or(0, |s| s.len());
        self.gathered_patches = vec![None; n];
        if let Some((idx, val)) = crate::potential::gather_on_root(comm, &idx, &val) {
            let mut k = 0;
            while k < idx.len() {
                let i = idx[k] as usize;
                let end = k + idx[k..].iter().take_while(|&&j| j == idx[k]).count();
                let v = &val[k..end];
                let u = |j: usize| v[j] as usize;
                self.gathered_patches[i] =
                    Some(([u(0), u(1), u(2)], [u(3), u(4), u(5)], v[6..].to_vec()));
                k = end;
            }
        }
        let source = self.with.source();
        let idx: Vec<u64> = source
            .iter()
            .map(|&(l, _)| self.with.slab.global_node(l) as u64)
            .collect();
        let val: Vec<f64> = source.iter().map(|&(_, v)| v).collect();
        self.gathered = crate::potential::gather_on_root(comm, &idx, &val)
            .map(|(i, v)| i.into_iter().map(|i| i as usize).zip(v).collect())
            .unwrap_or_default();
        self.with.owned_phi_runs()
    }

    /// The stage's arrays of a checkpoint on rank 0 but "phi" (each rank writes its rows,
    /// [`SlabMst::gather`]): the particles the potential was solved with, the source, the
    /// patch boxes and their potentials.
    pub fn save(&self, c: &mut Checkpoint) {
        let spheres = self.with.spheres().expect("a moving potential");
        let patches = self.patches.as_ref().map(|_| &self.gathered_patches[..]);
        save_mst_state(c, spheres, &self.gathered, patches);
    }

    /// The stage of checkpoint `c` (written on ranks or by the serial run) for `present`'s
    /// particles with the restored `bodies`: set up anew at "electric_at" where it has it,
    /// the particles placed where the potential was solved, its values at this rank's local
    /// nodes, the source on the owned rows, the patches rebuilt with their potentials.
    /// Collective.
    pub fn restore(
        &mut self,
        c: &Checkpoint,
        present: &Scenario,
        bodies: &[RigidBody],
        comm: &mut SlabComm,
    ) -> Result<(), String> {
        if c.has("electric_at") {
            let at = c.array("electric_at", Some(3 * bodies.len()))?;
            let at = at.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect();
            self.rebuild(present, at, false, comm)?;
        }
        let mut spheres = spheres_of(present, bodies);
        checkpoint_mst_particles(c, &mut spheres)?;
        self.with
            .set_particles(&spheres, comm)
            .map_err(|e| format!("the potential with the checkpoint's particles: {e}"))?;
        let slab = self.with.slab.clone();
        let n = slab.global_counts().0;
        match c.array_len("phi") {
            Some(k) if k == n => {}
            Some(k) => return Err(format!("phi: {k} values for the mesh's {n} nodes")),
            None => return Err("no potential with the particles (\"phi\")".into()),
        }
        for (g0, ls) in global_runs(0..self.with.phi.len(), |l| slab.global_node(l)) {
            let len = ls.len();
            self.with.phi[ls].copy_from_slice(&c.rows("phi", g0, len)?);
        }
        let source = checkpoint_mst_source(c, n)?.unwrap_or_default();
        let owned = source
            .into_iter()
            .filter_map(|(g, v)| slab.owned_local_node(g).map(|l| (l, v)))
            .collect();
        self.with.set_source(owned, comm);
        if let (Some(patches), Some(snap)) = (self.patches.as_mut(), checkpoint_patch_states(c)?) {
            let eps_c = present.fluid.permittivity;
            patches
                .restore_on(
                    &mut SlabCoarse::moving(&mut self.with, &self.free, eps_c, comm),
                    snap,
                )
                .map_err(|e| e.to_string())?;
        }
        Ok(())
    }
}

/// The particle-free field at the particles' centres, each from the rank holding it
/// (collective); refused where a centre lies outside the box.
fn centre_samples(
    field0: &SlabField,
    centres: &[[f64; 3]],
    comm: &mut SlabComm,
) -> Result<Vec<CentreField>, String> {
    field0
        .at_points(centres, comm)
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            c.ok_or_else(|| format!("particle {i}: centre outside the particle-free field's box"))
        })
        .collect()
}

/// The Maxwell-stress stage of an AC field on this rank's slab: the serial run's
/// `Electric::AcMst` by the shell rule (the refined patches solve a real potential), its
/// potentials held in pieces. Every step, as the serial stage: the particles moved in the
/// complex potential with them ([`DistributedAcPotential::set_particles`]), its warm solve
/// (without the serial solver's local correction around the moved particles: its GMRES
/// starts from the last step's potential), the shells placed as the serial rule places them
/// (`ElectricForces::shell_geometries`), each shell's time-averaged stress integrated on a
/// box of cells gathered around it ([`window_shell_forces`], both parts of both potentials),
/// the particle-free field at the centres from the ranks owning them, and the serial
/// arithmetic of the applied force and torque (`simulation::mst_wrenches`, or
/// `simulation::ac_wrenches` where the electrodes' phases differ: the electrorotation
/// torque applied). Every call is collective, and every rank ends with the same forces.
///
/// A checkpoint holds what the serial stage's does: "phi" and "phi_im" (each rank writes
/// its owned rows, [`SlabAcMst::gather`]) and "mst_particles" (rank 0, [`SlabAcMst::save`]),
/// so either run continues the other's.
pub struct SlabAcMst {
    /// The complex potential with the particles (moving).
    pub with: DistributedAcPotential,
    /// The particle-free potential's real and imaginary part at the local nodes, and its
    /// field on this rank's slab.
    free: [Vec<f64>; 2],
    field0: SlabField,
    forces: ElectricForces,
    /// Whether the torque is applied (the electrodes' phases differ).
    torque: bool,
    options: PotentialOptions,
    /// Where the particles were when the stage was last set up anew.
    at: Option<Vec<[f64; 3]>>,
}

impl SlabAcMst {
    /// The stage of `present`'s particles at their positions there, with the particle-free
    /// AC potential `free` (solved, on the same slabs: its two parts' values are kept) and
    /// its field `field0`; the potential with the particles solved unless `resume`.
    /// Collective.
    pub fn new(
        present: &Scenario,
        free: PhasorPotential,
        field0: SlabField,
        resume: bool,
        comm: &mut SlabComm,
    ) -> Result<SlabAcMst, String> {
        let options = PotentialOptions::time_loop_for(present);
        let forces = ac_mst_force_rule(present).map_err(|e| e.to_string())?;
        let [re, im]: [DistributedPotential; 2] = free
            .parts
            .try_into()
            .map_err(|_| "the particle-free AC potential has two parts".to_string())?;
        let with = Self::potential(present, &options, !resume, comm)?;
        Ok(SlabAcMst {
            with,
            free: [re.phi, im.phi],
            field0,
            forces,
            torque: phases_differ(present),
            options,
            at: None,
        })
    }

    /// The complex potential with `sc`'s particles, solved from cold if `solve`.
    fn potential(
        sc: &Scenario,
        options: &PotentialOptions,
        solve: bool,
        comm: &mut SlabComm,
    ) -> Result<DistributedAcPotential, String> {
        let mut with = DistributedAcPotential::for_scenario(sc, options.clone(), comm)?;
        if solve {
            with.solve(comm, false)
                .map_err(|e| format!("potential with the particles: {e}"))?;
        }
        Ok(with)
    }

    /// Electric force and torque on every body of `present` at the bodies' positions, and the
    /// potential's GMRES iterations; seconds into `times`, the stress's view of its
    /// resolution into `diag`. Collective.
    pub fn wrenches(
        &mut self,
        present: &Scenario,
        bodies: &[RigidBody],
        comm: &mut SlabComm,
        times: &mut RunTimes,
        diag: &mut MstDiagnostics,
    ) -> Result<(Vec<Wrench>, usize), String> {
        let t0 = Instant::now();
        let centres: Vec<[f64; 3]> = bodies.iter().map(|b| b.center).collect();
        self.with
            .set_particles(&scenario_lossy_spheres(present, &centres), comm)
            .map_err(|e| format!("potential (particles moved): {e}"))?;
        let info = self
            .with
            .solve(comm, true)
            .map_err(|e| format!("potential: {e}"))?;
        let t1 = Instant::now();
        times.potential += t1.duration_since(t0).as_secs_f64();
        let samples = centre_samples(&self.field0, &centres, comm)?;
        let fp = force_particles(present, bodies);
        let eps_c = present.fluid.permittivity;
        let (global, slab) = (&self.with.sum.global, &self.with.sum.slab);
        let r = if self.forces.options.method == MstMethod::Surface {
            // The surface rule: both parts' field with the particles recovered on the slabs,
            // as the serial stage recovers it on the whole mesh.
            let geo: Vec<Sphere> = self.with.spheres.iter().map(|s| s.geometry()).collect();
            let parts = [&self.with.phi_re[..], &self.with.phi_im];
            let offset = self.with.sum.offset;
            let field = SlabField::recover_parts(slab, global, offset, &parts, &geo, comm);
            let surfaces = self.forces.surfaces(&fp, global);
            let surfaces = surfaces.map_err(|e| format!("electric force: {e}"))?;
            let (forces, s) = (&self.forces, &samples);
            surfaces_on_the_slabs(forces, &fp, s, &surfaces, &field, comm, eps_c)?
        } else {
            let parts = [
                &self.with.phi_re[..],
                &self.free[0],
                &self.with.phi_im,
                &self.free[1],
            ];
            shells_on_the_mesh(
                &self.forces,
                &fp,
                &samples,
                global,
                slab,
                comm,
                &parts,
                eps_c,
            )?
        };
        times.forces += t1.elapsed().as_secs_f64();
        let w = if self.torque {
            ac_wrenches(&r, diag)
        } else {
            mst_wrenches(&r, bodies, diag)
        };
        Ok((w, info.iterations))
    }

    /// The stage set up anew for `present`'s particles at `at` (a particle left or entered),
    /// the potential with them solved if `solve`. Collective.
    pub fn rebuild(
        &mut self,
        present: &Scenario,
        at: Vec<[f64; 3]>,
        solve: bool,
        comm: &mut SlabComm,
    ) -> Result<(), String> {
        let mut placed = present.clone();
        for (p, c) in placed.particles.iter_mut().zip(&at) {
            p.center = *c;
        }
        self.with = Self::potential(&placed, &self.options, solve, comm)?;
        self.at = Some(at);
        Ok(())
    }

    /// Where the stage was last set up anew, if a particle entered or left since the start.
    pub fn set_up_at(&self) -> Option<&[[f64; 3]]> {
        self.at.as_deref()
    }

    /// This rank's owned rows of the potential with the particles, its real and its
    /// imaginary part (runs of consecutive global nodes: "phi" and "phi_im").
    pub fn gather(&self) -> Vec<PhiRuns> {
        self.with.owned_phi_runs().into()
    }

    /// The stage's arrays of a checkpoint on rank 0 but "phi" and "phi_im" (each rank writes
    /// its rows): the particles the potential was solved with.
    pub fn save(&self, c: &mut Checkpoint) {
        save_ac_mst_particles(c, &self.with.spheres);
    }

    /// The stage of checkpoint `c` (written on ranks or by the serial run) for `present`'s
    /// particles with the restored `bodies`: set up anew at "electric_at" where it has it,
    /// the particles placed where the potential was solved, both parts at this rank's local
    /// nodes. Collective.
    pub fn restore(
        &mut self,
        c: &Checkpoint,
        present: &Scenario,
        bodies: &[RigidBody],
        comm: &mut SlabComm,
    ) -> Result<(), String> {
        if c.has("electric_at") {
            let at = c.array("electric_at", Some(3 * bodies.len()))?;
            let at = at.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect();
            self.rebuild(present, at, false, comm)?;
        }
        let centres = checkpoint_ac_mst_centres(c, bodies.len())?;
        self.with
            .set_particles(&scenario_lossy_spheres(present, &centres), comm)
            .map_err(|e| format!("the potential with the checkpoint's particles: {e}"))?;
        let slab = self.with.sum.slab.clone();
        let n = slab.global_counts().0;
        let with = &mut self.with;
        for (name, v) in [("phi", &mut with.phi_re), ("phi_im", &mut with.phi_im)] {
            match c.array_len(name) {
                Some(k) if k == n => {}
                Some(k) => return Err(format!("{name}: {k} values for the mesh's {n} nodes")),
                None => {
                    return Err(format!(
                        "no complex potential with the particles (\"{name}\")"
                    ))
                }
            }
            for (g0, ls) in global_runs(0..v.len(), |l| slab.global_node(l)) {
                let len = ls.len();
                v[ls].copy_from_slice(&c.rows(name, g0, len)?);
            }
        }
        Ok(())
    }
}

/// The Maxwell-stress forces of the shell rule on the mesh as it is (`forces`' rule) from the
/// potentials' local vectors `parts` on this rank's slab: with the particles and
/// particle-free, for an AC field then both imaginary parts (four); the particle-free field at
/// the particles' centres `samples`. Each shell is integrated on a box of cells gathered
/// around it ([`window_shell_forces`]), then the serial arithmetic. Collective.
#[allow(clippy::too_many_arguments)]
pub fn shells_on_the_mesh(
    forces: &ElectricForces,
    fp: &[ForceParticle],
    samples: &[CentreField],
    global: &Mesh,
    slab: &Slab,
    comm: &mut SlabComm,
    parts: &[&[f64]],
    eps_c: f64,
) -> Result<Vec<ParticleForces>, String> {
    let force_err = |e: ForceError| format!("electric force: {e}");
    let shells = forces.shell_geometries(fp, global).map_err(force_err)?;
    let rule = forces.shell_rule();
    let ft =
        window_shell_forces(global, slab, comm, parts, eps_c, &shells, rule).map_err(force_err)?;
    let shells: Vec<_> = ft.into_iter().zip(shells).collect();
    let complex = parts.len() == 4;
    forces
        .compute_shells_sampled(fp, &shells, samples, complex, global, eps_c)
        .map_err(force_err)
}

/// The Maxwell-stress forces of the surface rule (`forces`' rule) on its `surfaces`
/// (`ElectricForces::surfaces`, centre and radius) from the field with the particles
/// recovered on this rank's slab (`with`: E, and an AC field's Im E, where the surfaces lie),
/// the particle-free field at the particles' centres `samples`. Each surface's points are
/// sampled on the ranks owning their cells (one all-reduction for all of them,
/// [`SlabField::surface_e`]), then the serial integral (`forces::mst_from_surface_samples`)
/// and the serial arithmetic. Collective.
pub fn surfaces_on_the_slabs(
    forces: &ElectricForces,
    fp: &[ForceParticle],
    samples: &[CentreField],
    surfaces: &[([f64; 3], f64)],
    with: &SlabField,
    comm: &mut SlabComm,
    eps_c: f64,
) -> Result<Vec<ParticleForces>, String> {
    let force_err = |e: ForceError| format!("electric force: {e}");
    let global = &with.global;
    let rule = forces.surface_rule();
    let points: Vec<Vec<[f64; 3]>> = surfaces
        .iter()
        .map(|&(c, r)| depsim::forces::surface_points(c, r, rule))
        .collect();
    let flat: Vec<[f64; 3]> = points.iter().flatten().copied().collect();
    let mut sampled = with.surface_e(&flat, comm).into_iter();
    let mut ft = Vec::with_capacity(surfaces.len());
    for (&(c, r), pts) in surfaces.iter().zip(&points) {
        let mut e = Vec::with_capacity(pts.len());
        let mut e_im = Vec::with_capacity(pts.len());
        for x in pts {
            let (re, im) = sampled
                .next()
                .flatten()
                .ok_or_else(|| force_err(depsim::forces::surface_point_outside(*x, r, c)))?;
            e.push(re);
            if let Some(im) = im {
                e_im.push(im);
            }
        }
        let e_im = with.is_complex().then_some(&e_im[..]);
        ft.push(depsim::forces::mst_from_surface_samples(
            &e, e_im, eps_c, r, rule,
        ));
    }
    forces
        .compute_surfaces_sampled(fp, &ft, samples, with.is_complex(), global, eps_c)
        .map_err(force_err)
}
