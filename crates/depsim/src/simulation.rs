//! The coupled simulation of a scenario: its solvers and state, advanced one step at a time.
//!
//! [`Simulation::new`] builds everything a scenario needs (the mesh with its lines on the
//! electrode edges, the flow solver, the particles, the potential with and without them, the
//! refined MST patches); [`Simulation::step`] advances by one time step in named stages, each
//! timing itself:
//!
//! 1. **electric** ([`Simulation::step`]'s `electric_forces`): the potential re-solved with the
//!    particles where they are (warm start, local correction) and the Maxwell-stress force on
//!    each (on refined patches where the mesh does not resolve it, `forces::patch`), or the
//!    point-dipole force from the particle-free field, solved once. AC scenarios (conducting
//!    media at f > 0, phase-shifted electrodes) re-solve the complex potential the same way
//!    and apply the time-averaged Maxwell-stress force and torque (the electrorotation
//!    torque), or the point dipole with the complex K (DEP, travelling-wave term, torque);
//! 2. **loads**: each particle's prescribed external force and torque added;
//! 3. **flow** ([`FlowSolver::step`], the Marchuk-Yanenko splitting): the collision barrier and
//!    the predicted positions, the Stokes step with the particles' rigid-body operator, the
//!    semi-Lagrangian advection, the DLM projection onto rigid motion, the new positions.
//!
//! [`Simulation::save_state`] / [`Simulation::restore_state`] put every number a step hands to
//! the next into a [`Checkpoint`] with its exact bits (velocity, pressure, the particles, the
//! potential, the particle positions it was solved with and the patches' state that
//! warm-start the next solve, the statistics), so that a restored simulation continues bit for
//! bit; everything else (meshes, matrices, multigrid, the particle-free field) is rebuilt from
//! the scenario. The rows of the potential matrix touched by the particles are gathered afresh
//! from the current positions at every step, and the multigrid's coarse levels are those of
//! the initial positions in both. The potential's particle positions are solver state of their
//! own: the next step's local correction works on boxes around them and the new positions
//! (boxes that skip the correction when they grow past a quarter of the mesh), so the restored
//! potential is moved to them before its first step.
//!
//! Nothing here prints, writes files or handles signals: `depsim run` (`run.rs`) is a loop
//! over [`Simulation::step`] that adds the output folder, checkpoints, progress and Ctrl-C.

use crate::checkpoint::Checkpoint;
use crate::electrostatics::{
    self, AcElectrostatics, Electrostatics, FieldError, FieldSolution, PotentialOptions,
    PotentialSolver,
};
use crate::fem::Sphere;
use crate::flow::{FlowError, FlowParams, FlowSolver};
use crate::forces::patch::{Correction, PatchForces, PatchSnapshot};
use crate::forces::{ElectricForces, ForceParticle, MstMethod, MstOptions};
use crate::limits;
use crate::linalg::cg::SolveError;
use crate::linalg::vec3::norm;
use crate::particles::{DlmError, RigidBody, Wrench};
use crate::scenario::{ForceModel, Scenario, StokesChoice, Wall};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// Why a simulation could not be set up.
#[derive(Debug, Clone)]
pub enum SetupError {
    /// The scenario asks for something this simulation does not do (the message names the
    /// key and what is allowed).
    Input(String),
    /// A solver failed while setting up (the particle-free or the first potential).
    Failed(String),
}

impl std::fmt::Display for SetupError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SetupError::Input(m) | SetupError::Failed(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for SetupError {}

/// Seconds per phase of the whole run.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct RunTimes {
    /// Potential solves \[s\].
    pub potential: f64,
    /// Electric force evaluation (MST or point dipole) \[s\].
    pub forces: f64,
    /// Stokes solves \[s\].
    pub stokes: f64,
    /// Semi-Lagrangian advection \[s\].
    pub advection: f64,
    /// DLM projection onto rigid motion \[s\].
    pub dlm: f64,
    /// Writing output (snapshots, trajectories, checkpoints; timed by the caller) \[s\].
    pub output: f64,
    /// Of `stokes`: before the solve (collocation, rigid operator, particle blocks) \[s\]
    /// (this and the three below are 0 when read from checkpoints that lack them).
    #[serde(default)]
    pub stokes_prepare: f64,
    /// Of `stokes`: the velocity preconditioner (MINRES: particle blocks and polynomial;
    /// Uzawa: the inner velocity solves) \[s\].
    #[serde(default)]
    pub stokes_velocity: f64,
    /// Of `stokes_velocity`: the particle blocks \[s\].
    #[serde(default)]
    pub stokes_blocks: f64,
    /// Of `stokes`: the pressure preconditioner \[s\].
    #[serde(default)]
    pub stokes_pressure: f64,
}

/// Solver iteration totals of a run.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct Iterations {
    /// Potential CG iterations (with the patches' coarse corrections).
    pub potential: usize,
    /// Stokes outer iterations.
    pub stokes_outer: usize,
    /// Stokes inner CG iterations, all solves together.
    pub stokes_inner: usize,
    /// DLM multiplier iterations.
    pub dlm: usize,
}

/// The electric force stage of a run. The particle-free field (for the point dipole, and the
/// PD diagnostics of an MST run) is solved and recovered once, outside this.
enum Electric {
    None,
    /// Point dipole from the particle-free field.
    Pd,
    /// Maxwell stress from the field with the particles, re-solved every step.
    Mst {
        es: Box<Electrostatics>,
        /// The refined patches of [`MstMethod::Patch`] (the default); `None` for the shell
        /// or surface integral on the mesh as it is.
        patches: Option<Box<PatchForces>>,
    },
    /// Time-averaged Maxwell stress from the complex (AC) potential with the particles,
    /// re-solved every step (warm start, local correction), by the shell integral on the
    /// mesh (or the surface rule, `solver.mst = "surface"`): the refined patches are real.
    AcMst {
        es: Box<AcElectrostatics>,
        /// Whether the torque is applied: the electrodes' phases differ (other than by 180
        /// degrees), so the field turns or travels ([`electrostatics::phases_differ`]).
        torque: bool,
    },
}

/// Why a step failed: the phase, and the solver's iterations and relative residual where it
/// reports them.
#[derive(Debug, Clone, Serialize)]
pub struct StepError {
    /// The stage that failed ("potential", "electric force", "Stokes (...)", "DLM ...").
    pub phase: String,
    /// Iterations of the failed solver, where it reports them.
    pub iterations: Option<usize>,
    /// Relative residual of the failed solver, where it reports it.
    pub residual: Option<f64>,
    /// The human-readable message.
    pub message: String,
}

impl std::fmt::Display for StepError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for StepError {}

impl StepError {
    /// A step error in `phase` with a message and no solver iterations or residual.
    pub fn other(phase: &str, message: String) -> StepError {
        StepError {
            phase: phase.to_string(),
            iterations: None,
            residual: None,
            message,
        }
    }

    fn potential(context: &str, e: FieldError) -> StepError {
        let (iterations, residual) = match &e {
            FieldError::Cg(SolveError::NoConvergence {
                iterations,
                residual,
            }) => (Some(*iterations), Some(*residual)),
            _ => (None, None),
        };
        StepError {
            phase: "potential".into(),
            iterations,
            residual,
            message: format!("{context}: {e}"),
        }
    }

    fn flow(e: FlowError) -> StepError {
        let (phase, iterations, residual) = match &e {
            FlowError::Stokes(s) => (
                format!("Stokes ({})", s.phase),
                Some(s.iteration),
                Some(s.residual).filter(|r| r.is_finite()),
            ),
            FlowError::Dlm(DlmError::Multiplier {
                iterations,
                residual,
            }) => (
                "DLM (multiplier CG)".to_string(),
                Some(*iterations),
                Some(*residual),
            ),
            FlowError::Dlm(_) => ("DLM".to_string(), None, None),
            FlowError::NotFinite { phase } => (phase.to_string(), None, None),
        };
        StepError {
            phase,
            iterations,
            residual,
            message: e.to_string(),
        }
    }
}

/// The dielectric spheres of `sc`'s particles (in its order) at the centres of `bodies`: what
/// the potential with the particles is solved with.
pub fn spheres_of(sc: &Scenario, bodies: &[RigidBody]) -> Vec<Sphere> {
    sc.particles
        .iter()
        .zip(bodies)
        .map(|(p, b)| Sphere {
            center: b.center,
            radius: b.radius,
            eps: electrostatics::sphere_permittivity(p),
        })
        .collect()
}

/// Electric force and torque on every particle at the bodies' current positions, with the
/// potential iterations of this step.
fn electric_forces(
    electric: &mut Electric,
    f0: Option<&FieldSolution>,
    sc: &Scenario,
    bodies: &[RigidBody],
    forces: &ElectricForces,
    times: &mut RunTimes,
    diag: &mut MstDiagnostics,
) -> Result<(Vec<Wrench>, usize), StepError> {
    let n = bodies.len();
    let eps_c = sc.fluid.permittivity;
    let t0 = Instant::now();
    let fp = force_particles(sc, bodies);
    match electric {
        Electric::None => Ok((vec![([0.0; 3], [0.0; 3]); n], 0)),
        Electric::Pd => {
            let f0 = f0.expect("a PD run has the particle-free field");
            let t1 = Instant::now();
            times.potential += t1.duration_since(t0).as_secs_f64();
            let r = pd_only(&fp, f0, eps_c, forces)
                .map_err(|m| StepError::other("electric force", m))?;
            times.forces += t1.elapsed().as_secs_f64();
            Ok((r, 0))
        }
        Electric::AcMst { es, torque } => {
            let torque = *torque;
            let centers: Vec<[f64; 3]> = bodies.iter().map(|b| b.center).collect();
            es.set_particles(&electrostatics::scenario_lossy_spheres(sc, &centers))
                .map_err(|e| StepError::potential("potential (particles moved)", e))?;
            let info = es
                .solve(true)
                .map_err(|e| StepError::potential("potential", e))?;
            let f0 = f0.expect("an MST run has the particle-free field");
            // The shell reads the element gradients of both parts; the surface rule needs
            // the recovered E of both.
            let field = match forces.options.method {
                MstMethod::Surface => es.field(),
                _ => es.potential_only(),
            };
            let r = timed_forces(forces, &fp, &field, f0, eps_c, t0, times)?;
            if !torque {
                return Ok((mst_wrenches(&r, bodies, diag), info.iterations));
            }
            Ok((ac_wrenches(&r, diag), info.iterations))
        }
        Electric::Mst { es, patches } => {
            es.set_particles(&spheres_of(sc, bodies))
                .map_err(|e| StepError::potential("potential (particles moved)", e))?;
            let info = es
                .solve(true)
                .map_err(|e| StepError::potential("potential", e))?;
            let f0 = f0.expect("an MST run has the particle-free field");
            if let Some(patches) = patches {
                // The patches' solves and shells count as the force; the coarse potential
                // enters the step with the last step's defects as its source (lagged
                // correction).
                let t1 = Instant::now();
                times.potential += t1.duration_since(t0).as_secs_f64();
                let res = patches
                    .compute(es, &f0.phi, Correction::Lagged)
                    .map_err(|e| StepError::other("electric force (patch)", e.to_string()))?;
                let r = forces
                    .compute_patched(&fp, &res, f0, eps_c)
                    .map_err(|e| StepError::other("electric force", e.to_string()))?;
                times.forces += t1.elapsed().as_secs_f64();
                let its = info.iterations + patches.last.coarse_iterations;
                return Ok((mst_wrenches(&r, bodies, diag), its));
            }
            // The shell integral reads the element gradients of phi: nothing is recovered.
            // The surface integral needs E alone (no grad|E|^2), and only around the
            // particles' MST surfaces (NaN elsewhere, so that any other use shows).
            let field = match forces.options.method {
                MstMethod::Patch | MstMethod::Shell => es.potential_only(),
                MstMethod::Surface => {
                    let size = sc.domain.size;
                    let frac = forces.options.clearance_fraction;
                    let balls: Vec<([f64; 3], f64)> = fp
                        .iter()
                        .map(|p| p.center)
                        .zip(crate::forces::mst_radii(&fp, size, frac))
                        .collect();
                    es.field_e_near(&balls)
                }
            };
            let r = timed_forces(forces, &fp, &field, f0, eps_c, t0, times)?;
            Ok((mst_wrenches(&r, bodies, diag), info.iterations))
        }
    }
}

/// The MST forces to apply, the diagnostics updated. A concentric (homogeneous or shelled)
/// sphere in a real field feels no electric torque: rotating it about its centre changes
/// nothing, so the energy and the torque do not depend on the angle. What the stress integral
/// gives is discretisation error (largest next to electrode edges on coarse meshes); it is
/// reported, not applied.
pub fn mst_wrenches(
    r: &[crate::forces::ParticleForces],
    bodies: &[RigidBody],
    diag: &mut MstDiagnostics,
) -> Vec<Wrench> {
    let mut unresolved = false;
    for (f, b) in r.iter().zip(bodies) {
        let fa = norm(f.force_mst) * b.radius;
        if fa > 0.0 {
            diag.spurious_torque = diag.spurious_torque.max(norm(f.torque_mst) / fa);
        }
        diag.min_clearance_cells = diag.min_clearance_cells.min(f.mst_clearance_cells);
        unresolved |= f.mst_clearance_cells < MST_RESOLVED_CELLS;
    }
    diag.unresolved_steps += usize::from(unresolved);
    r.iter().map(|f| (f.force_mst, [0.0; 3])).collect()
}

/// The forces of `compute` on `field`, the time since `t0` counted as the potential's and
/// the evaluation's as the force's.
fn timed_forces(
    forces: &ElectricForces,
    fp: &[ForceParticle],
    field: &FieldSolution,
    f0: &FieldSolution,
    eps_c: f64,
    t0: Instant,
    times: &mut RunTimes,
) -> Result<Vec<crate::forces::ParticleForces>, StepError> {
    let t1 = Instant::now();
    times.potential += t1.duration_since(t0).as_secs_f64();
    let r = forces
        .compute(fp, field, f0, eps_c)
        .map_err(|e| StepError::other("electric force", e.to_string()))?;
    times.forces += t1.elapsed().as_secs_f64();
    Ok(r)
}

/// The time-averaged MST force and torque to apply (AC with phases that differ), the
/// resolution diagnostics updated: in a rotating or travelling field the torque is the
/// electrorotation torque, physical, so it is applied (and not counted as spurious). With all
/// phases equal (or opposite) the torque on a concentric sphere is zero, and what the stress
/// integral gives is discretisation error: `mst_wrenches` reports it and applies none.
pub fn ac_wrenches(r: &[crate::forces::ParticleForces], diag: &mut MstDiagnostics) -> Vec<Wrench> {
    let mut unresolved = false;
    for f in r {
        diag.min_clearance_cells = diag.min_clearance_cells.min(f.mst_clearance_cells);
        unresolved |= f.mst_clearance_cells < MST_RESOLVED_CELLS;
    }
    diag.unresolved_steps += usize::from(unresolved);
    r.iter().map(|f| (f.force_mst, f.torque_mst)).collect()
}

/// Below this room of the MST shell ([`crate::forces::ParticleForces::mst_clearance_cells`],
/// in cells of the mesh the shell lies on: an electrode edge, a wall or another particle
/// closer to the particle's surface than this) the force is outside what the body-fitted references check
/// (`depsim validate force-near-edge`: down to 0.3 radii, 0.96 fine cells at the paper's
/// resolution, within 3 %).
pub const MST_RESOLVED_CELLS: f64 = 0.9;

/// What the MST runs report about their own force: the torque that is not applied and how
/// close the MST surfaces came to being unresolved.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct MstDiagnostics {
    /// Largest |T_MST| / (|F_MST| a) seen: the torque is not applied (see electric_forces).
    pub spurious_torque: f64,
    /// Smallest MST clearance in cells ([`crate::forces::ParticleForces::mst_clearance_cells`]).
    pub min_clearance_cells: f64,
    /// Steps with some particle's clearance under [`MST_RESOLVED_CELLS`].
    pub unresolved_steps: usize,
}

impl Default for MstDiagnostics {
    fn default() -> Self {
        MstDiagnostics {
            spurious_torque: 0.0,
            min_clearance_cells: f64::INFINITY,
            unresolved_steps: 0,
        }
    }
}

/// The force stage's view of the particles of `sc` (in its order) at the centres of `bodies`.
pub fn force_particles(sc: &Scenario, bodies: &[RigidBody]) -> Vec<ForceParticle> {
    sc.particles
        .iter()
        .zip(bodies)
        .map(|(p, b)| {
            let mut f = ForceParticle::of_particle(p, sc);
            f.center = b.center;
            f
        })
        .collect()
}

/// The point-dipole force and torque a PD run applies to the particles of `sc` (in its
/// order) at the centres of `bodies`, from the particle-free field sampled there (`free[i]`
/// at `bodies[i].center`: `forces::CentreField`; `complex`: an AC field's) on `mesh`, with the
/// force rule of [`pd_force_rule`]: what a run that holds the field in pieces (on MPI ranks)
/// needs. The serial run's arithmetic on the same samples.
pub fn pd_wrenches(
    sc: &Scenario,
    bodies: &[RigidBody],
    free: &[crate::forces::CentreField],
    complex: bool,
    mesh: &crate::mesh::Mesh,
    forces: &ElectricForces,
) -> Result<Vec<Wrench>, String> {
    let fp = force_particles(sc, bodies);
    let r = forces
        .compute_pd_sampled(&fp, free, complex, mesh, sc.fluid.permittivity)
        .map_err(|e| e.to_string())?;
    Ok(r.iter().map(|f| (f.force_pd, f.torque_pd)).collect())
}

/// The force rule of a PD run of `sc` (see [`pd_wrenches`]).
pub fn pd_force_rule(sc: &Scenario) -> Result<ElectricForces, SetupError> {
    forces_for(sc, &Electric::Pd)
}

/// The point-dipole force and torque from the particle-free field. The torque is the
/// electrorotation torque of an AC field (zero for a real one: a dipole parallel to the
/// field).
fn pd_only(
    fp: &[ForceParticle],
    f0: &FieldSolution,
    eps_c: f64,
    forces: &ElectricForces,
) -> Result<Vec<Wrench>, String> {
    let r = forces
        .compute_pd(fp, f0, eps_c)
        .map_err(|e| e.to_string())?;
    Ok(r.iter().map(|f| (f.force_pd, f.torque_pd)).collect())
}

/// The electric force stage and the particle-free potential; the potential with the particles
/// is solved cold unless a checkpoint brings it ([`Simulation::restore_state`] sets it).
fn electric_stage(
    sc: &Scenario,
    solve_with_particles: bool,
) -> Result<(Electric, Option<PotentialSolver>), SetupError> {
    let field_err = |e: FieldError| match e {
        FieldError::Input(m) => SetupError::Input(m),
        other => SetupError::Failed(other.to_string()),
    };
    let model = sc.solver.force;
    if model == ForceModel::None {
        return Ok((Electric::None, None));
    }
    let mut free = sc.clone();
    free.particles.clear();
    let mut es0 = PotentialSolver::for_scenario(&free, PotentialOptions::for_scenario(sc))
        .map_err(field_err)?;
    es0.solve(false)
        .map_err(|e| SetupError::Failed(format!("particle-free potential: {e}")))?;
    if model == ForceModel::Pd {
        return Ok((Electric::Pd, Some(es0)));
    }
    if es0.is_complex() {
        let mut es = AcElectrostatics::for_scenario(sc, PotentialOptions::time_loop_for(sc))
            .map_err(field_err)?;
        if solve_with_particles {
            es.solve(false)
                .map_err(|e| SetupError::Failed(format!("potential with the particles: {e}")))?;
        }
        let torque = electrostatics::phases_differ(sc);
        return Ok((
            Electric::AcMst {
                es: Box::new(es),
                torque,
            },
            Some(es0),
        ));
    }
    let mut es =
        Electrostatics::for_scenario(sc, PotentialOptions::time_loop_for(sc)).map_err(field_err)?;
    if solve_with_particles {
        es.solve(false)
            .map_err(|e| SetupError::Failed(format!("potential with the particles: {e}")))?;
    }
    let mst = MstOptions::for_scenario(sc);
    let patches = match mst.method {
        MstMethod::Patch => Some(Box::new(
            PatchForces::for_scenario(sc, mst.patch)
                .map_err(|e| SetupError::Failed(e.to_string()))?,
        )),
        _ => None,
    };
    Ok((
        Electric::Mst {
            es: Box::new(es),
            patches,
        },
        Some(es0),
    ))
}

/// The electric force stage of a run on its own: the force model's solvers (the potential
/// with the particles for the Maxwell stress, re-solved every step), the particle-free field,
/// the force rule, and where the potential with the particles was last set up anew. The
/// serial [`Simulation`] holds one (a run on MPI ranks holds its stages in pieces:
/// `depsim_mpi::mst`).
pub struct ElectricStage {
    electric: Electric,
    /// The particle-free field (recovered once: it never changes).
    free_field: Option<FieldSolution>,
    forces: ElectricForces,
    /// Where the particles were when the potential with them was last set up anew (a
    /// particle left or entered): that set-up's multigrid is theirs, and a resumed run
    /// rebuilds it there.
    at: Option<Vec<[f64; 3]>>,
}

impl ElectricStage {
    /// The stage of `sc`'s force model with its particles at their starting positions; the
    /// potential with the particles solved there when `solve_with_particles` (a checkpoint
    /// brings it otherwise: [`ElectricStage::restore`]).
    pub fn new(sc: &Scenario, solve_with_particles: bool) -> Result<Self, SetupError> {
        let (electric, es0) = electric_stage(sc, solve_with_particles)?;
        let free_field = es0.as_ref().map(|e| e.field());
        let forces = forces_for(sc, &electric)?;
        Ok(ElectricStage {
            electric,
            free_field,
            forces,
            at: None,
        })
    }

    /// Electric force and torque on every body of `present` (the scenario with the particles
    /// in the box) at the bodies' positions, and the potential iterations this took; the
    /// seconds go to `times`, the Maxwell stress's view of its resolution to `diag`.
    pub fn wrenches(
        &mut self,
        present: &Scenario,
        bodies: &[RigidBody],
        times: &mut RunTimes,
        diag: &mut MstDiagnostics,
    ) -> Result<(Vec<Wrench>, usize), StepError> {
        electric_forces(
            &mut self.electric,
            self.free_field.as_ref(),
            present,
            bodies,
            &self.forces,
            times,
            diag,
        )
    }

    /// Whether the force re-solves a potential that sees the particles (the Maxwell stress):
    /// then a particle that enters or leaves sets it up anew ([`ElectricStage::rebuild`]), and
    /// a particle leaves through an outlet when its stress surface reaches it.
    pub fn sees_particles(&self) -> bool {
        !matches!(self.electric, Electric::None | Electric::Pd)
    }

    /// The stage for the particles of `present`, set up with them at `at` (and solved there
    /// when `solve`); nothing to do without a potential that sees the particles. The
    /// particle-free field is the scenario's and stays.
    pub fn rebuild(
        &mut self,
        present: &Scenario,
        at: Vec<[f64; 3]>,
        solve: bool,
    ) -> Result<(), SetupError> {
        if !self.sees_particles() {
            return Ok(());
        }
        let mut placed = present.clone();
        for (p, c) in placed.particles.iter_mut().zip(&at) {
            p.center = *c;
        }
        self.electric = electric_stage(&placed, solve)?.0;
        self.forces = forces_for(present, &self.electric)?;
        self.at = Some(at);
        Ok(())
    }

    /// Where the potential with the particles was last set up anew, if a particle entered
    /// or left since the start.
    pub fn set_up_at(&self) -> Option<&[[f64; 3]]> {
        self.at.as_deref()
    }

    /// The particle-free field (None without an electric force).
    pub fn free_field(&self) -> Option<&FieldSolution> {
        self.free_field.as_ref()
    }

    /// The potential with the particles, where the force model re-solves it (MST).
    pub fn potential(&self) -> Option<&Electrostatics> {
        match &self.electric {
            Electric::Mst { es, .. } => Some(es),
            _ => None,
        }
    }

    /// The complex potential with the particles, where an AC run re-solves it.
    pub fn ac_potential(&self) -> Option<&AcElectrostatics> {
        match &self.electric {
            Electric::AcMst { es, .. } => Some(es),
            _ => None,
        }
    }

    /// See [`Simulation::fail_next_potential_solve`].
    fn fail_next_potential_solve(&mut self) -> bool {
        let options = match &mut self.electric {
            Electric::Mst { es, .. } => &mut es.options,
            Electric::AcMst { es, .. } => &mut es.options,
            _ => return false,
        };
        options.max_iter = 1;
        options.rtol = 0.0;
        options.warm_rtol = None;
        true
    }

    /// The potential with the particles into `c` (for the Maxwell stress; nothing for the
    /// point dipole, whose field is the scenario's): its values, the particles it was
    /// solved with, the patches' source and each patch box with its potential.
    pub fn save(&self, c: &mut Checkpoint) {
        if let Electric::AcMst { es, .. } = &self.electric {
            // Both parts, and the particles they were solved with (the next step's local
            // correction works around them and the new ones).
            c.push("phi", es.phi_re.clone());
            c.push("phi_im", es.phi_im.clone());
            save_ac_mst_particles(c, &es.spheres);
        }
        if let Electric::Mst { es, patches } = &self.electric {
            c.push("phi", es.phi.clone());
            let snap = patches.as_deref().map(PatchForces::snapshot);
            save_mst_state(c, &es.spheres, es.source(), snap.as_deref());
        }
    }

    /// The potential with the particles of a checkpoint written by [`ElectricStage::save`]
    /// put back, the stage set up for `present`'s particles (at "electric_at" where the
    /// checkpoint has it); `bodies`: the particles' restored states.
    pub fn restore(
        &mut self,
        c: &Checkpoint,
        present: &Scenario,
        bodies: &[RigidBody],
    ) -> Result<(), String> {
        if c.has("electric_at") {
            let at = c.array("electric_at", Some(3 * bodies.len()))?;
            let at = at.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect();
            self.rebuild(present, at, false)
                .map_err(|e| e.to_string())?;
        }
        if let Electric::AcMst { es, .. } = &mut self.electric {
            let centers = checkpoint_ac_mst_centres(c, bodies.len())?;
            es.place_particles(&electrostatics::scenario_lossy_spheres(present, &centers))
                .map_err(|e| format!("the potential with the checkpoint's particles: {e}"))?;
            let n = es.phi_re.len();
            es.set_potential(c.array("phi", Some(n))?, c.array("phi_im", Some(n))?);
        }
        if let Electric::Mst { es, patches } = &mut self.electric {
            // The potential's particles where they were when it was solved (the set-up put
            // them at the scenario's starting positions): the next step's move, and with it
            // its local correction boxes, is then the uninterrupted run's. Checkpoints
            // without "mst_particles" have the bodies' positions instead.
            let mut spheres = spheres_of(present, bodies);
            checkpoint_mst_particles(c, &mut spheres)?;
            es.place_particles(&spheres)
                .map_err(|e| format!("the potential with the checkpoint's particles: {e}"))?;
            let n = es.phi.len();
            es.set_potential(c.array("phi", Some(n))?);
            if let Some(source) = checkpoint_mst_source(c, n)? {
                es.set_source(source);
            }
            if let (Some(p), Some(f0), Some(snap)) = (
                patches,
                self.free_field.as_ref(),
                checkpoint_patch_states(c)?,
            ) {
                p.restore(es, &f0.phi, snap).map_err(|e| e.to_string())?;
            }
        }
        Ok(())
    }
}

/// What a run accumulates over its steps: times per phase, iterations, the MST's view of its
/// own resolution, the closest approach and the hard contacts.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct Statistics {
    /// Seconds per phase.
    pub times: RunTimes,
    /// Solver iteration totals.
    pub iterations: Iterations,
    /// The MST's view of its own resolution.
    pub mst: MstDiagnostics,
    /// Smallest gap between two particle surfaces or a surface and a wall \[m\].
    pub min_gap: f64,
    /// Overlaps resolved geometrically after a move (0 unless dt is too large).
    pub hard_contacts: usize,
}

impl Default for Statistics {
    fn default() -> Self {
        Statistics {
            times: RunTimes::default(),
            iterations: Iterations::default(),
            mst: MstDiagnostics::default(),
            min_gap: f64::INFINITY,
            hard_contacts: 0,
        }
    }
}

/// What one [`Simulation::step`] did.
#[derive(Clone, Debug, Serialize)]
pub struct StepReport {
    /// Steps done and the simulated time after this one \[s\].
    pub step: usize,
    /// Simulated time after this step \[s\].
    pub time: f64,
    /// Seconds of this step's stages.
    pub seconds: StepSeconds,
    /// Potential CG iterations (with the patches' coarse corrections), Stokes outer
    /// iterations, DLM multiplier iterations.
    pub potential_iterations: usize,
    /// Stokes outer iterations of this step.
    pub stokes_iterations: usize,
    /// DLM multiplier iterations of this step.
    pub dlm_iterations: usize,
    /// Smallest gap between surfaces (or a surface and a wall) after the step \[m\].
    pub min_gap: f64,
}

/// Seconds of one step's stages.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StepSeconds {
    /// Potential solve \[s\].
    pub potential: f64,
    /// Electric force evaluation \[s\].
    pub forces: f64,
    /// Stokes solve \[s\].
    pub stokes: f64,
    /// Semi-Lagrangian advection \[s\].
    pub advection: f64,
    /// DLM projection \[s\].
    pub dlm: f64,
}

/// The coupled simulation of one scenario (see the module's documentation).
pub struct Simulation {
    /// The scenario as given, and the one simulated: the same less the particles that left
    /// through an outlet (`bodies`, `ids` and its `particles` in step).
    scenario: Scenario,
    present: Scenario,
    flow: FlowSolver,
    bodies: Vec<RigidBody>,
    /// The index of each body (the scenario's particles first, then those that entered, in
    /// the order they entered), and the particles that left.
    ids: Vec<usize>,
    departed: Vec<Departure>,
    /// `[[injections]]`: how many of each entry have entered, the particles that entered
    /// (the entry, its number, the time), and the steps an entry waited for room.
    injected: Vec<usize>,
    entered: Vec<(usize, usize, f64)>,
    waits: usize,
    electric: ElectricStage,
    /// The force and torque applied to each particle in the last step (electric + external).
    applied: Vec<Wrench>,
    stats: Statistics,
}

/// A particle that moves more than [`limits::MAX_CELLS_PER_STEP`] of the cell it is in
/// during one step stops the run: the step is too long for the motion the forces drive.
pub fn check_motion(
    mesh: &crate::mesh::Mesh,
    bodies: &[RigidBody],
    dt: f64,
) -> Result<(), StepError> {
    for (i, b) in bodies.iter().enumerate() {
        let speed = norm(b.velocity);
        let h = mesh.min_cell_width_near(b.center);
        let cells = speed * dt / h;
        if cells > limits::MAX_CELLS_PER_STEP || cells.is_nan() {
            return Err(StepError::other(
                "motion",
                format!(
                    "particle {i} moves {cells:.3} cells of {h:.4e} m in one step (speed \
                     {speed:.4e} m/s, time.dt = {dt:.4e} s); at most {} cell per step gives \
                     a right answer: rerun with time.dt <= {:.4e} s",
                    limits::MAX_CELLS_PER_STEP,
                    limits::MAX_CELLS_PER_STEP * h / speed
                ),
            ));
        }
    }
    Ok(())
}

/// The flow solver's parameters of a scenario.
fn flow_params(sc: &Scenario) -> FlowParams {
    let mut params = FlowParams::new(sc.fluid.density, sc.fluid.viscosity, sc.time.dt);
    params.gravity = sc.gravity;
    match sc.solver.stokes {
        StokesChoice::Gmres => {}
        StokesChoice::Minres => params.stokes.method = crate::stokes::StokesMethod::Minres,
        StokesChoice::Uzawa => params.stokes.method = crate::stokes::StokesMethod::Uzawa,
        StokesChoice::MinresPlain => {
            params.stokes.method = crate::stokes::StokesMethod::Minres;
            params.stokes.particle_blocks = false;
            params.extrapolate = false;
            params.stokes.compact_polynomial = false;
        }
        StokesChoice::MinresF64 => {
            params.stokes.method = crate::stokes::StokesMethod::Minres;
            params.stokes.compact_polynomial = false
        }
    }
    params.stokes.rtol = sc.solver.stokes_rtol;
    params.dlm_rtol = sc.solver.dlm_rtol;
    params.stokes.outlet = sc.inflow.map(|i| i.outlet());
    params
}

/// A particle that left through a through-flow's outlet: its scenario index, when, and its
/// last state (the centre just past the outlet's plane).
#[derive(Clone, Debug, PartialEq)]
pub struct Departure {
    /// The particle's index in the scenario's `particles`.
    pub id: usize,
    /// Simulated time of the step that carried its centre past the outlet \[s\].
    pub time: f64,
    /// The outlet.
    pub wall: Wall,
    /// Its state after that step.
    pub body: RigidBody,
}

/// Each of the `count` particles a run holds (the scenario's, then the injections' entries
/// in the order they entered), by index: its last state and its fate. `bodies` are those in
/// the box (`ids` their indices) and `present` the scenario with them; `departed` those that
/// left; `range` the collision barrier's. Every index must be in one of the two.
pub fn final_states_of(
    count: usize,
    bodies: &[RigidBody],
    ids: &[usize],
    departed: &[Departure],
    present: &Scenario,
    range: f64,
) -> Vec<(RigidBody, crate::fate::Fate)> {
    let groups = crate::params::groups(present).2;
    let scale = crate::fate::speed_scale(&groups, bodies);
    let mut out: Vec<Option<(RigidBody, crate::fate::Fate)>> = vec![None; count];
    for (b, &id) in bodies.iter().zip(ids) {
        out[id] = Some((b.clone(), crate::fate::fate(present, b, range, scale)));
    }
    for d in departed {
        let fate = crate::fate::Fate::Left {
            wall: d.wall,
            time: d.time,
        };
        out[d.id] = Some((d.body.clone(), fate));
    }
    out.into_iter()
        .map(|o| o.expect("every particle is in the box or has left"))
        .collect()
}

/// Values per departure in a checkpoint: id, time, then the body's [`BODY_VALUES`].
pub const DEPARTURE_VALUES: usize = 2 + BODY_VALUES;

/// The body's values in a checkpoint: centre, radius, density, velocity, angular velocity.
pub fn body_values(b: &RigidBody) -> [f64; BODY_VALUES] {
    let mut v = [0.0; BODY_VALUES];
    v[..3].copy_from_slice(&b.center);
    v[3] = b.radius;
    v[4] = b.density;
    v[5..8].copy_from_slice(&b.velocity);
    v[8..].copy_from_slice(&b.omega);
    v
}

/// The electric force of the scenario's model: the MST rule the force model and the
/// potential allow.
fn forces_for(sc: &Scenario, electric: &Electric) -> Result<ElectricForces, SetupError> {
    // A PD run evaluates the point dipole alone (`pd_only`: `compute_pd`); its method is
    // never used, the cheap surface rule is what it builds.
    match electric {
        Electric::Pd => force_rule(sc, MstMethod::Surface),
        Electric::AcMst { .. } => ac_mst_force_rule(sc),
        _ => mst_force_rule(sc),
    }
}

/// Refuses an electric force model without electrodes (no field to move the particles).
pub fn check_force_has_field(sc: &Scenario) -> Result<(), String> {
    if sc.solver.force != ForceModel::None && sc.electrodes.is_empty() {
        return Err(format!(
            "solver.force = \"{}\": the scenario has no electrodes; use force = \"none\" for a run without a field",
            sc.solver.force.name()
        ));
    }
    Ok(())
}

/// The force rule of a Maxwell-stress run of `sc` in a real field: the scenario's method,
/// the other options the defaults.
pub fn mst_force_rule(sc: &Scenario) -> Result<ElectricForces, SetupError> {
    force_rule(sc, MstOptions::for_scenario(sc).method)
}

/// The force rule of an AC Maxwell-stress run of `sc`: the refined patches solve the real
/// potential, so for the patch method it takes the shell on the mesh (as `depsim field`
/// does); the surface rule where the scenario asks for it.
pub fn ac_mst_force_rule(sc: &Scenario) -> Result<ElectricForces, SetupError> {
    match MstOptions::for_scenario(sc).method {
        MstMethod::Patch => force_rule(sc, MstMethod::Shell),
        m => force_rule(sc, m),
    }
}

fn force_rule(sc: &Scenario, method: MstMethod) -> Result<ElectricForces, SetupError> {
    ElectricForces::for_scenario(
        MstOptions {
            method,
            ..Default::default()
        },
        sc,
    )
    .map_err(|e| SetupError::Failed(e.to_string()))
}

/// The `[[injections]]` of `scenario` due at `time`, in entry order: each enters at its
/// template's position with the liquid's velocity there (`velocity`), unless it would come
/// within `range` (the barrier's) of a particle in the box (`bodies`) or of one entering
/// before it: then it and the later ones of its entry wait for a later step (`waits` counts
/// the steps an entry waited). `injected` counts the entered of each entry. Returns the bodies,
/// their templates and (entry, number, time) of each, for the caller to admit in that order.
pub fn due_injections(
    scenario: &Scenario,
    injected: &mut [usize],
    waits: &mut usize,
    time: f64,
    bodies: &[RigidBody],
    range: f64,
    mut velocity: impl FnMut([f64; 3]) -> Option<[f64; 3]>,
) -> Vec<(RigidBody, crate::scenario::Particle, (usize, usize, f64))> {
    let t = time + 1e-9 * scenario.time.dt;
    let mut due: Vec<(RigidBody, crate::scenario::Particle, (usize, usize, f64))> = Vec::new();
    for (j, entry) in scenario.injections.iter().enumerate() {
        while injected[j] < entry.count && entry.due(injected[j]) <= t {
            let p = &entry.particle;
            let blocked = bodies.iter().chain(due.iter().map(|d| &d.0)).any(|b| {
                crate::linalg::vec3::dist(b.center, p.center) - b.radius - p.radius < range
            });
            if blocked {
                *waits += 1;
                break;
            }
            let mut body = RigidBody::new(p.center, p.radius, p.density);
            if let Some(v) = velocity(p.center) {
                body.velocity = v;
            }
            due.push((body, p.clone(), (j, injected[j], time)));
            injected[j] += 1;
        }
    }
    due
}

/// Whether `body` leaves through the outlet `wall` of a box of `size`: its centre is past the
/// wall's plane, or, with a Maxwell-stress force (`mst_range`: the barrier range), its surface
/// within that range of the plane (the stress surface needs the room inside the box).
pub fn past_outlet(body: &RigidBody, wall: Wall, size: [f64; 3], mst_range: Option<f64>) -> bool {
    let a = wall.axis();
    // How far the centre is past the plane (negative inside).
    let beyond = if wall.is_upper() {
        body.center[a] - size[a]
    } else {
        -body.center[a]
    };
    match mst_range {
        Some(range) => beyond + body.radius + range > 0.0,
        None => beyond > 0.0,
    }
}

/// Values per particle in a checkpoint: centre, radius, density, velocity, angular velocity.
pub const BODY_VALUES: usize = 11;

/// The injections' arrays of a checkpoint ([`checkpoint_injections`] reads them): per entry
/// how many entered, which entered (entry, number, time), and the waits.
pub fn save_injections(
    c: &mut Checkpoint,
    injected: &[usize],
    entered: &[(usize, usize, f64)],
    waits: usize,
) {
    c.push("injected", injected.iter().map(|&k| k as f64).collect());
    let e = entered
        .iter()
        .flat_map(|&(j, k, t)| [j as f64, k as f64, t]);
    c.push("entered", e.collect());
    c.push("injection_waits", vec![waits as f64]);
}

/// A particle that entered through an injection, as a checkpoint restores it: its body at
/// the template's place (its state follows with the bodies'), the template, and (entry, its
/// number, time).
pub type Entry = (RigidBody, crate::scenario::Particle, (usize, usize, f64));

/// The injections of checkpoint `c` of a run of `sc`: per entry how many entered, the
/// particles that entered in their order, the waits.
pub fn checkpoint_injections(
    c: &Checkpoint,
    sc: &Scenario,
) -> Result<(Vec<usize>, Vec<Entry>, usize), String> {
    let n = sc.injections.len();
    let counts = c.array("injected", Some(n))?;
    let e = c.array("entered", None)?;
    if e.len() % 3 != 0 {
        return Err(format!("entered: {} values", e.len()));
    }
    let mut entered = Vec::with_capacity(e.len() / 3);
    for v in e.chunks_exact(3) {
        if !(v[0] >= 0.0 && v[0].fract() == 0.0 && (v[0] as usize) < n) {
            return Err(format!("entered: injection {} of {n}", v[0]));
        }
        let j = v[0] as usize;
        let p = sc.injections[j].particle.clone();
        let body = RigidBody::new(p.center, p.radius, p.density);
        entered.push((body, p, (j, v[1] as usize, v[2])));
    }
    let waits = c.array("injection_waits", Some(1))?[0] as usize;
    Ok((counts.iter().map(|&k| k as usize).collect(), entered, waits))
}

/// The departures of checkpoint `c` ("departed") of a run of `sc` whose particles in the box
/// are `ids` before they are taken out: each with its place in `ids` at its turn (taking them
/// out one after the other in this order, as the run did).
pub fn checkpoint_departures(
    c: &Checkpoint,
    sc: &Scenario,
    ids: &[usize],
) -> Result<Vec<(usize, Departure)>, String> {
    let d = c.array("departed", None)?;
    if d.is_empty() || d.len() % DEPARTURE_VALUES != 0 {
        return Err(format!("departed: {} values", d.len()));
    }
    let wall = sc
        .inflow
        .map(|i| i.outlet())
        .ok_or("departed: the scenario has no outlet")?;
    let mut ids = ids.to_vec();
    let mut out = Vec::with_capacity(d.len() / DEPARTURE_VALUES);
    for v in d.chunks_exact(DEPARTURE_VALUES) {
        let id = v[0];
        let Some(i) = ids.iter().position(|&k| k as f64 == id) else {
            return Err(format!("departed: particle {id} is not in the box"));
        };
        let dep = Departure {
            id: ids.remove(i),
            time: v[1],
            wall,
            body: body_of_values(&v[2..]),
        };
        out.push((i, dep));
    }
    Ok(out)
}

/// A departure's [`DEPARTURE_VALUES`] checkpoint values: the particle's index, the time, its
/// last state.
pub fn departure_values(id: usize, time: f64, body: &RigidBody) -> [f64; DEPARTURE_VALUES] {
    let mut v = [0.0; DEPARTURE_VALUES];
    v[0] = id as f64;
    v[1] = time;
    v[2..].copy_from_slice(&body_values(body));
    v
}

/// The body of [`BODY_VALUES`] checkpoint values (see [`body_values`]).
pub fn body_of_values(v: &[f64]) -> RigidBody {
    RigidBody {
        center: [v[0], v[1], v[2]],
        radius: v[3],
        density: v[4],
        velocity: [v[5], v[6], v[7]],
        omega: [v[8], v[9], v[10]],
    }
}

/// Values per particle of the potential's particles in a checkpoint: centre, radius.
const SPHERE_VALUES: usize = 4;

/// The state of a Maxwell-stress stage with the real potential beside its "phi": the
/// particles it was solved with (the next step's local correction works around them and
/// the new ones), the patches' defects (the source the next step's first solve starts with:
/// (node, value) in the whole mesh's numbering) and each particle's patch box and potential
/// (`PatchForces::snapshot`).
pub fn save_mst_state(
    c: &mut Checkpoint,
    spheres: &[Sphere],
    source: &[(usize, f64)],
    patches: Option<&[Option<PatchSnapshot>]>,
) {
    c.push(
        "mst_particles",
        sphere_values(spheres.iter().map(|s| (s.center, s.radius))),
    );
    let (nodes, values): (Vec<f64>, Vec<f64>) = source.iter().map(|&(i, v)| (i as f64, v)).unzip();
    c.push("mst_source_nodes", nodes);
    c.push("mst_source_values", values);
    if let Some(snap) = patches {
        // Each particle's patch box (coarse cells lo, hi; NaN: none yet) and potential.
        let mut boxes = Vec::with_capacity(6 * snap.len());
        for (i, s) in snap.iter().enumerate() {
            match s {
                Some((lo, hi, phi)) => {
                    boxes.extend(lo.iter().chain(hi).map(|&v| v as f64));
                    c.push(&format!("patch_phi_{i}"), phi.clone());
                }
                None => boxes.extend([f64::NAN; 6]),
            }
        }
        c.push("patch_boxes", boxes);
    }
}

/// The particles a checkpoint's potential was solved with ("mst_particles", centre and
/// radius) put into `spheres` (one a particle); a checkpoint without them leaves `spheres`.
pub fn checkpoint_mst_particles(c: &Checkpoint, spheres: &mut [Sphere]) -> Result<(), String> {
    if c.has("mst_particles") {
        let at = c.array("mst_particles", Some(SPHERE_VALUES * spheres.len()))?;
        for (s, v) in spheres.iter_mut().zip(at.chunks_exact(SPHERE_VALUES)) {
            s.center = [v[0], v[1], v[2]];
            s.radius = v[3];
        }
    }
    Ok(())
}

/// The particles the complex potential with the particles was solved with, into a
/// checkpoint ("mst_particles": centre and radius of each).
pub fn save_ac_mst_particles(c: &mut Checkpoint, spheres: &[electrostatics::LossySphere]) {
    let at = spheres.iter().map(|s| (s.center, s.radius));
    c.push("mst_particles", sphere_values(at));
}

/// The centres of the `n` particles a checkpoint's complex potential with the particles was
/// solved with ([`save_ac_mst_particles`]).
pub fn checkpoint_ac_mst_centres(c: &Checkpoint, n: usize) -> Result<Vec<[f64; 3]>, String> {
    let at = c.array("mst_particles", Some(SPHERE_VALUES * n))?;
    Ok(at
        .chunks_exact(SPHERE_VALUES)
        .map(|v| [v[0], v[1], v[2]])
        .collect())
}

/// The patches' defects of a checkpoint ((node, value), nodes below `n`), if it has them.
pub fn checkpoint_mst_source(
    c: &Checkpoint,
    n: usize,
) -> Result<Option<Vec<(usize, f64)>>, String> {
    if !c.has("mst_source_nodes") {
        return Ok(None);
    }
    let nodes = c.array("mst_source_nodes", None)?;
    let values = c.array("mst_source_values", Some(nodes.len()))?;
    let mut source = Vec::with_capacity(nodes.len());
    for (&i, &v) in nodes.iter().zip(values) {
        if !(i >= 0.0 && i < n as f64 && i.fract() == 0.0) {
            return Err(format!("mst_source_nodes: node {i} of {n}"));
        }
        source.push((i as usize, v));
    }
    Ok(Some(source))
}

/// The patch boxes and potentials of a checkpoint, if it has them
/// ([`PatchForces::restore`]'s snapshot).
pub fn checkpoint_patch_states(
    c: &Checkpoint,
) -> Result<Option<Vec<Option<PatchSnapshot>>>, String> {
    if !c.has("patch_boxes") {
        return Ok(None);
    }
    let boxes = c.array("patch_boxes", None)?;
    let mut snap = vec![];
    for (i, b) in boxes.chunks(6).enumerate() {
        if b.iter().any(|v| v.is_nan()) {
            snap.push(None);
            continue;
        }
        if b.iter().any(|&v| !(v >= 0.0 && v.fract() == 0.0)) {
            return Err(format!("patch_boxes: particle {i}: {b:?}"));
        }
        let u = |k: usize| b[k] as usize;
        let phi = c.array(&format!("patch_phi_{i}"), None)?.to_vec();
        snap.push(Some(([u(0), u(1), u(2)], [u(3), u(4), u(5)], phi)));
    }
    Ok(Some(snap))
}

/// The potential's particles as a checkpoint array ([`SPHERE_VALUES`] each).
fn sphere_values(spheres: impl Iterator<Item = ([f64; 3], f64)>) -> Vec<f64> {
    spheres.flat_map(|(c, r)| [c[0], c[1], c[2], r]).collect()
}

impl Simulation {
    /// Everything `sc` needs, the potential with the particles solved at their starting
    /// positions. Refused: a scenario whose memory estimate exceeds this machine's, conducting
    /// media at f = 0 (conduction at DC) or phases at f = 0, an electric force without
    /// electrodes.
    pub fn new(sc: &Scenario) -> Result<Simulation, SetupError> {
        Self::build(sc, true)
    }

    /// As [`Simulation::new`], then the state of checkpoint `c` (written by
    /// [`Simulation::save_state`] for the same scenario) put back: the continuation is the
    /// uninterrupted simulation bit for bit. The potential with the particles comes from the
    /// checkpoint, so it is not solved cold.
    pub fn resume(sc: &Scenario, c: &Checkpoint) -> Result<Simulation, SetupError> {
        let mut sim = Self::build(sc, false)?;
        sim.restore_state(c).map_err(SetupError::Input)?;
        Ok(sim)
    }

    fn build(sc: &Scenario, solve_with_particles: bool) -> Result<Simulation, SetupError> {
        limits::check_run(sc).map_err(|r| SetupError::Input(r.message))?;
        let per_node = if sc.solver.force == ForceModel::None {
            crate::resources::FLOW_RUN_BYTES_PER_NODE
        } else {
            crate::resources::RUN_BYTES_PER_NODE
        };
        crate::resources::check_memory(sc, per_node, "run").map_err(SetupError::Input)?;
        check_force_has_field(sc).map_err(SetupError::Input)?;
        let mesh =
            electrostatics::scenario_mesh(sc).map_err(|e| SetupError::Input(e.to_string()))?;
        let mut flow = FlowSolver::new(mesh, flow_params(sc))
            .map_err(|e| SetupError::Failed(format!("set-up: {e}")))?;
        flow.set_wall_motion(&sc.walls);
        if let Some(inflow) = &sc.inflow {
            flow.set_inflow(inflow);
        }
        let bodies: Vec<RigidBody> = sc
            .particles
            .iter()
            .map(|p| RigidBody::new(p.center, p.radius, p.density))
            .collect();
        let electric = ElectricStage::new(sc, solve_with_particles)?;
        let applied = vec![([0.0; 3], [0.0; 3]); bodies.len()];
        Ok(Simulation {
            scenario: sc.clone(),
            present: sc.clone(),
            flow,
            ids: (0..bodies.len()).collect(),
            departed: Vec::new(),
            injected: vec![0; sc.injections.len()],
            entered: Vec::new(),
            waits: 0,
            bodies,
            electric,
            applied,
            stats: Statistics::default(),
        })
    }

    /// One time step: the electric force, the external loads, the flow step. On an error the
    /// state is that of the failed stage (the caller keeps what it wrote before).
    pub fn step(&mut self) -> Result<StepReport, StepError> {
        self.inject_due()?;
        let before = self.stats;
        let sc = &self.present;
        let (mut applied, pot_it) =
            self.electric
                .wrenches(sc, &self.bodies, &mut self.stats.times, &mut self.stats.mst)?;
        self.stats.iterations.potential += pot_it;
        for (a, p) in applied.iter_mut().zip(&sc.particles) {
            for k in 0..3 {
                a.0[k] += p.external_force[k];
                a.1[k] += p.external_torque[k];
            }
        }
        let report = self
            .flow
            .step(&mut self.bodies, &applied)
            .map_err(StepError::flow)?;
        let t = &mut self.stats.times;
        t.stokes += report.seconds.stokes;
        t.stokes_prepare += report.seconds.stokes_prepare;
        t.stokes_velocity += report.stokes.inner_seconds;
        t.stokes_blocks += report.stokes.block_seconds;
        t.stokes_pressure += report.stokes.pressure_seconds;
        t.advection += report.seconds.advection;
        t.dlm += report.seconds.dlm;
        let it = &mut self.stats.iterations;
        it.stokes_outer += report.stokes.outer_iterations;
        it.stokes_inner += report.stokes.inner_iterations;
        it.dlm += report.dlm.iterations;
        self.stats.min_gap = self.stats.min_gap.min(report.contact.min_gap);
        self.stats.hard_contacts += report.hard_contacts;
        self.check_motion()?;
        self.applied = applied;
        self.remove_departed()?;
        let now = &self.stats.times;
        Ok(StepReport {
            step: self.flow.steps,
            time: self.flow.time,
            seconds: StepSeconds {
                potential: now.potential - before.times.potential,
                forces: now.forces - before.times.forces,
                stokes: report.seconds.stokes,
                advection: report.seconds.advection,
                dlm: report.seconds.dlm,
            },
            potential_iterations: pot_it,
            stokes_iterations: report.stokes.outer_iterations,
            dlm_iterations: report.dlm.iterations,
            min_gap: report.contact.min_gap,
        })
    }

    /// The particles whose centre lies past the outlet's plane leave: they are recorded
    /// ([`Departure`]) and taken out of the flow, the DLM and the electric force; with an MST
    /// force the potential with the remaining particles is set up anew at their positions.
    /// The Maxwell stress needs a surface around the particle inside the box, so with an MST
    /// force a particle leaves earlier, when its surface comes within one barrier range (a
    /// cell) of the outlet's plane.
    fn remove_departed(&mut self) -> Result<(), StepError> {
        let Some(wall) = self.present.inflow.map(|i| i.outlet()) else {
            return Ok(());
        };
        let (size, mst) = (self.present.domain.size, self.electric.sees_particles());
        let range = self.flow.barrier().range;
        let past = |b: &RigidBody| past_outlet(b, wall, size, mst.then_some(range));
        if !self.bodies.iter().any(past) {
            return Ok(());
        }
        let mut i = 0;
        while i < self.bodies.len() {
            if past(&self.bodies[i]) {
                self.departed.push(Departure {
                    id: self.ids[i],
                    time: self.flow.time,
                    wall,
                    body: self.bodies[i].clone(),
                });
                self.take_out(i);
            } else {
                i += 1;
            }
        }
        let at: Vec<[f64; 3]> = self.bodies.iter().map(|b| b.center).collect();
        self.rebuild_electric(at, true)
            .map_err(|e| StepError::other("electric set-up (a particle left)", e.to_string()))
    }

    /// The electric stage for the remaining particles, set up with them at `at` (and solved
    /// there when `solve`); nothing to do without a potential that sees the particles.
    fn rebuild_electric(&mut self, at: Vec<[f64; 3]>, solve: bool) -> Result<(), SetupError> {
        self.electric.rebuild(&self.present, at, solve)
    }

    /// The `[[injections]]` due at the current time enter, each at its template's position
    /// with the liquid's velocity there, unless it would come within a barrier range of a
    /// particle present: then it (and the later ones of its entry) waits for a later step
    /// (counted in [`Simulation::injection_waits`]). With an MST force the potential with the
    /// particles is set up anew where they are.
    fn inject_due(&mut self) -> Result<(), StepError> {
        let range = self.flow.barrier().range;
        let (mesh, u) = (&self.flow.mesh, &self.flow.u);
        let due = due_injections(
            &self.scenario,
            &mut self.injected,
            &mut self.waits,
            self.flow.time,
            &self.bodies,
            range,
            |x| crate::flow::interpolate(mesh, u, x),
        );
        let added = !due.is_empty();
        for (body, p, entry) in due {
            self.admit(body, p, entry);
        }
        if added {
            let at: Vec<[f64; 3]> = self.bodies.iter().map(|b| b.center).collect();
            self.rebuild_electric(at, true).map_err(|e| {
                StepError::other("electric set-up (a particle entered)", e.to_string())
            })?;
        }
        Ok(())
    }

    /// Particle `i` of the box leaves every list that names it.
    fn take_out(&mut self, i: usize) {
        self.bodies.remove(i);
        self.ids.remove(i);
        self.present.particles.remove(i);
        self.applied.remove(i);
    }

    /// A particle enters: its body, its template, and (entry, number, time) of its injection;
    /// it takes the next index after the scenario's particles and those entered before it.
    fn admit(&mut self, body: RigidBody, p: crate::scenario::Particle, entry: (usize, usize, f64)) {
        self.ids
            .push(self.scenario.particles.len() + self.entered.len());
        self.entered.push(entry);
        self.bodies.push(body);
        self.present.particles.push(p);
        self.applied.push(([0.0; 3], [0.0; 3]));
    }

    /// Steps in which an injection waited because its place was taken.
    pub fn injection_waits(&self) -> usize {
        self.waits
    }

    /// The particles that entered through `[[injections]]`: (entry, its number, time).
    pub fn entered(&self) -> &[(usize, usize, f64)] {
        &self.entered
    }

    /// The particle with index `id` (the scenario's, or the template of one that entered).
    pub fn particle_spec(&self, id: usize) -> &crate::scenario::Particle {
        let n0 = self.scenario.particles.len();
        if id < n0 {
            &self.scenario.particles[id]
        } else {
            &self.scenario.injections[self.entered[id - n0].0].particle
        }
    }

    /// The particles that left through the outlet so far, in the order they left.
    pub fn departed(&self) -> &[Departure] {
        &self.departed
    }

    /// The scenario index of each particle of [`Simulation::particles`].
    pub fn particle_ids(&self) -> &[usize] {
        &self.ids
    }

    /// See [`check_motion`].
    fn check_motion(&self) -> Result<(), StepError> {
        check_motion(&self.flow.mesh, &self.bodies, self.present.time.dt)
    }

    /// The scenario simulated (as given: the particles that left included).
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// Simulated time \[s\].
    pub fn time(&self) -> f64 {
        self.flow.time
    }

    /// Steps done.
    pub fn steps(&self) -> usize {
        self.flow.steps
    }

    /// The particles in the box (those that left through an outlet are in
    /// [`Simulation::departed`]; [`Simulation::particle_ids`] names each): centre \[m\], velocity
    /// [m/s], angular velocity [1/s], radius, density.
    pub fn particles(&self) -> &[RigidBody] {
        &self.bodies
    }

    /// The force \[N\] and torque [N m] applied to each particle in the last step (electric and
    /// external; zero before the first step).
    pub fn applied(&self) -> &[Wrench] {
        &self.applied
    }

    /// The flow solver: mesh, velocity `u`, pressure `p`, barrier.
    pub fn flow(&self) -> &FlowSolver {
        &self.flow
    }

    /// The particle-free field (None without an electric force).
    pub fn free_field(&self) -> Option<&FieldSolution> {
        self.electric.free_field()
    }

    /// The potential with the particles, where the force model re-solves it (MST).
    pub fn potential(&self) -> Option<&Electrostatics> {
        self.electric.potential()
    }

    /// Where each particle of the scenario is, in its order: at a wall (and the electrode
    /// edge there), at the centre, at rest elsewhere, still moving, or out through the outlet
    /// ([`crate::fate`]).
    pub fn fates(&self) -> Vec<crate::fate::Fate> {
        self.final_states().into_iter().map(|(_, f)| f).collect()
    }

    /// The speed against which the fates call a particle at rest
    /// ([`crate::fate::speed_scale`] of the particles in the box).
    pub fn rest_speed_scale(&self) -> f64 {
        let groups = crate::params::groups(&self.present).2;
        crate::fate::speed_scale(&groups, &self.bodies)
    }

    /// Each particle of the scenario, in its order: its last state (in the box, or as it
    /// left) and its fate.
    pub fn final_states(&self) -> Vec<(RigidBody, crate::fate::Fate)> {
        final_states_of(
            self.scenario.particles.len() + self.entered.len(),
            &self.bodies,
            &self.ids,
            &self.departed,
            &self.present,
            self.flow.barrier().range,
        )
    }

    /// The statistics accumulated over the steps.
    pub fn statistics(&self) -> &Statistics {
        &self.stats
    }

    /// The statistics, for a caller that keeps some of them beside a checkpoint of its own
    /// or adds its own phases (the output time of `depsim run`).
    pub fn statistics_mut(&mut self) -> &mut Statistics {
        &mut self.stats
    }

    /// Test hook: the next potential solve gets one iteration and no tolerance, so it fails
    /// (MST only; `depsim run --fail-at-step`).
    #[doc(hidden)]
    pub fn fail_next_potential_solve(&mut self) -> bool {
        self.electric.fail_next_potential_solve()
    }

    /// The complex potential with the particles, where an AC run re-solves it.
    pub fn ac_potential(&self) -> Option<&AcElectrostatics> {
        self.electric.ac_potential()
    }

    /// Every number the next step starts from into `c`'s arrays, with its exact bits: time,
    /// particles, velocity, pressure, the last Stokes change (the next solve's extrapolated
    /// start), the Chebyshev interval, the potential with the particle positions it was solved
    /// with and its patches' source, each patch box and its potential, and the statistics that
    /// are not whole numbers ("stats"). The
    /// iteration totals, times and hard contacts go wherever the caller keeps its record
    /// ([`Simulation::statistics`]).
    pub fn save_state(&self, c: &mut Checkpoint) {
        let flow = &self.flow;
        c.push("time", vec![flow.time]);
        if !self.scenario.injections.is_empty() {
            save_injections(c, &self.injected, &self.entered, self.waits);
        }
        if !self.departed.is_empty() || !self.entered.is_empty() {
            if let Some(at) = self.electric.set_up_at() {
                c.push("electric_at", at.concat());
            }
        }
        if !self.departed.is_empty() {
            // Each departure (id, time, its last state), and where the potential with the
            // remaining particles was set up.
            let d = self.departed.iter();
            let d = d.flat_map(|d| departure_values(d.id, d.time, &d.body));
            c.push("departed", d.collect());
        }
        c.push("bodies", self.bodies.iter().flat_map(body_values).collect());
        c.push("u", flow.u.concat());
        c.push("p", flow.p.clone());
        // The extrapolated start of the next Stokes solve (FlowParams::extrapolate).
        let mut change = flow.du.concat();
        change.extend_from_slice(&flow.dp);
        c.push("stokes_change", change);
        let interval = flow
            .chebyshev_interval()
            .map_or([f64::NAN; 2], |(a, b)| [a, b]);
        c.push("stokes_interval", interval.to_vec());
        self.electric.save(c);
        let m = &self.stats.mst;
        let stats = vec![
            m.spurious_torque,
            self.stats.min_gap,
            m.min_clearance_cells,
            m.unresolved_steps as f64,
        ];
        c.push("stats", stats);
    }

    /// The departures of a checkpoint: those particles taken out as the step that carried them
    /// out did (the potential with the rest is set up by the caller where the run did it).
    fn restore_departed(&mut self, c: &Checkpoint) -> Result<(), String> {
        for (i, d) in checkpoint_departures(c, &self.scenario, &self.ids)? {
            self.departed.push(d);
            self.take_out(i);
        }
        Ok(())
    }

    /// The injections of a checkpoint: the particles that entered put in as they entered
    /// (their state follows with the bodies'), the counts and the waits.
    fn restore_entered(&mut self, c: &Checkpoint) -> Result<(), String> {
        let (counts, entered, waits) = checkpoint_injections(c, &self.scenario)?;
        for (body, p, entry) in entered {
            self.admit(body, p, entry);
        }
        self.injected = counts;
        self.waits = waits;
        Ok(())
    }

    /// The state of a [`Simulation::save_state`] checkpoint put back (the simulation built
    /// for its scenario); the step count from its header. Checkpoints without the later
    /// arrays ("stokes_change", "stokes_interval", "mst_particles", the MST source and
    /// patches, four "stats")
    /// restore what they have: the continuation then differs from an uninterrupted run within
    /// the solver tolerances.
    pub fn restore_state(&mut self, c: &Checkpoint) -> Result<(), String> {
        if c.has("entered") {
            self.restore_entered(c)?;
        }
        if c.has("departed") {
            self.restore_departed(c)?;
        }
        let flow = &mut self.flow;
        flow.time = c.array("time", Some(1))?[0];
        flow.steps = c.header.step;
        let b = c.array("bodies", Some(BODY_VALUES * self.bodies.len()))?;
        for (body, v) in self.bodies.iter_mut().zip(b.chunks_exact(BODY_VALUES)) {
            *body = body_of_values(v);
        }
        let n2 = flow.mesh.n_p2();
        let u = c.array("u", Some(3 * n2))?;
        for (k, uk) in flow.u.iter_mut().enumerate() {
            uk.copy_from_slice(&u[k * n2..(k + 1) * n2]);
        }
        let np = flow.p.len();
        flow.p.copy_from_slice(c.array("p", Some(np))?);
        if c.has("stokes_change") {
            let d = c.array("stokes_change", Some(3 * n2 + np))?;
            for (k, dk) in flow.du.iter_mut().enumerate() {
                dk.copy_from_slice(&d[k * n2..(k + 1) * n2]);
            }
            flow.dp.copy_from_slice(&d[3 * n2..]);
        }
        if c.has("stokes_interval") {
            let i = c.array("stokes_interval", Some(2))?;
            flow.set_chebyshev_interval(
                (i[0].is_finite() && i[1].is_finite()).then_some((i[0], i[1])),
            );
        }
        self.electric.restore(c, &self.present, &self.bodies)?;
        // Checkpoints before the MST-resolution record have 2 values: it starts afresh.
        let stats = match c.array("stats", None)? {
            s if s.len() >= 4 => s.to_vec(),
            s if s.len() == 2 => vec![s[0], s[1], f64::INFINITY, 0.0],
            s => {
                return Err(format!(
                    "the checkpoint's array \"stats\" has {} values, expected 4",
                    s.len()
                ))
            }
        };
        self.stats.mst = MstDiagnostics {
            spurious_torque: stats[0],
            min_clearance_cells: stats[2],
            unresolved_steps: stats[3] as usize,
        };
        self.stats.min_gap = stats[1];
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::checkpoint::Header;

    /// A shelled particle moves as the homogeneous sphere of its equivalent permittivity: the
    /// re-solved potential (MST) sees the shell, not the core alone.
    #[test]
    fn a_shelled_particle_moves_as_its_equivalent_homogeneous_sphere() {
        let mut shelled =
            Scenario::from_toml_str(include_str!("../../../scenarios/paper/fig9_mst.toml"))
                .unwrap();
        shelled.domain.cells = [16, 8, 16];
        shelled.particles[0].radius = 0.1e-3;
        shelled.particles[0].shells = vec![crate::scenario::Shell {
            thickness: 0.02e-3,
            permittivity: 0.01,
            conductivity: 0.0,
        }];
        let eps = electrostatics::sphere_permittivity(&shelled.particles[0]);
        // Core 1.5 in a shell of 0.01 (a = 0.1 mm, core 0.08 mm): well under the liquid's 1.
        assert!(eps < 0.2, "equivalent permittivity {eps}");
        let mut plain = shelled.clone();
        plain.particles[0].shells.clear();
        plain.particles[0].permittivity = eps;
        let (mut a, mut b) = (
            Simulation::new(&shelled).unwrap(),
            Simulation::new(&plain).unwrap(),
        );
        for _ in 0..2 {
            a.step().unwrap();
            b.step().unwrap();
        }
        assert_eq!(a.particles()[0].center, b.particles()[0].center);
        assert_eq!(a.applied()[0], b.applied()[0]);
    }

    /// The cage on 16x8x16 cells with one particle of 0.8 cells radius 1.08 radii from wall
    /// x- next to the left electrode's lower edge: it has a refined MST patch.
    fn near_wall() -> Scenario {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../scenarios/paper/fig9_mst.toml"))
                .unwrap();
        sc.domain.cells = [16, 8, 16];
        sc.particles[0].center = [0.104e-3, 0.25e-3, 0.206e-3];
        sc
    }

    fn checkpoint_of(sim: &Simulation) -> Checkpoint {
        let mut c = Checkpoint::new(Header {
            version: String::new(),
            scenario_toml: String::new(),
            scenario_name: String::new(),
            force: sim.scenario().solver.force.name().into(),
            step: sim.steps(),
            n_steps: 0,
            run: serde_json::Value::Null,
            arrays: vec![],
        });
        sim.save_state(&mut c);
        Checkpoint::from_bytes(&c.to_bytes()).unwrap()
    }

    /// Stepped from code: each report counts the step and the time; saved after 4 steps and
    /// resumed into a new simulation, the next 4 steps give the positions, velocities and
    /// applied forces of 8 uninterrupted steps bit for bit (the patch's box and potential and
    /// the coarse source included).
    #[test]
    fn a_resumed_simulation_continues_bit_for_bit() {
        let sc = near_wall();
        let mut sim = Simulation::new(&sc).unwrap();
        assert!(sim.potential().is_some());
        let mut saved = None;
        for k in 1..=8 {
            let r = sim.step().unwrap();
            assert_eq!(r.step, k);
            assert!((r.time - k as f64 * sc.time.dt).abs() < 1e-15);
            assert!(r.seconds.potential > 0.0 && r.seconds.stokes > 0.0);
            if k == 4 {
                let c = checkpoint_of(&sim);
                assert!(c.has("patch_boxes"), "the particle has a patch");
                saved = Some(c);
            }
        }
        let mut resumed = Simulation::resume(&sc, saved.as_ref().unwrap()).unwrap();
        assert_eq!(resumed.steps(), 4);
        for _ in 0..4 {
            resumed.step().unwrap();
        }
        assert_eq!(resumed.time().to_bits(), sim.time().to_bits());
        for (a, b) in resumed.particles().iter().zip(sim.particles()) {
            assert_eq!(a.center, b.center);
            assert_eq!(a.velocity, b.velocity);
            assert_eq!(a.omega, b.omega);
        }
        assert_eq!(resumed.applied(), sim.applied());
        assert_eq!(resumed.flow().u, sim.flow().u);
        assert_eq!(resumed.flow().p, sim.flow().p);
        assert_eq!(
            resumed.statistics().mst.unresolved_steps,
            sim.statistics().mst.unresolved_steps
        );
    }

    /// AC runs apply the electrorotation torque: with PD it is 8 pi eps0 eps_c a^3 Im K
    /// (Re E x Im E) of the particle-free field at the centre (the quadrature cage of
    /// scenarios/electrorotation.toml on 16x8x16 cells), and the MST torque is applied too and
    /// agrees within 5 %; with the same electrodes all in phase no torque is applied.
    #[test]
    fn ac_runs_apply_the_electrorotation_torque_where_the_field_turns() {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../scenarios/electrorotation.toml"))
                .unwrap();
        sc.domain.cells = [16, 8, 16];
        let mut pd = sc.clone();
        pd.solver.force = ForceModel::Pd;
        let mut sim = Simulation::new(&pd).unwrap();
        sim.step().unwrap();
        let p = &sc.particles[0];
        let k = ForceParticle::of_particle(p, &sc);
        let at = sim.free_field().unwrap().at(p.center).unwrap();
        let (r, i) = (at.e, at.e_im.unwrap());
        let c = 8.0 * std::f64::consts::PI * crate::dielectric::EPS0 * sc.fluid.permittivity;
        let want = c * p.radius.powi(3) * k.beta_im * (r[2] * i[0] - r[0] * i[2]);
        let got = sim.applied()[0].1[1];
        assert!(want.abs() > 1e-13, "{want}");
        assert!(
            ((got - want) / want).abs() < 1e-12,
            "PD torque {got} vs {want}"
        );
        assert!(
            sim.particles()[0].omega[1] * want > 0.0,
            "turns with the torque"
        );
        let mut mst = Simulation::new(&sc).unwrap();
        mst.step().unwrap();
        let t = mst.applied()[0].1[1];
        assert!(((t - want) / want).abs() < 0.05, "MST torque {t} vs {want}");
        let mut in_phase = sc.clone();
        in_phase
            .electrodes
            .iter_mut()
            .for_each(|e| e.phase_deg = 0.0);
        in_phase.electrodes[2].voltage = -10.0;
        in_phase.electrodes[3].voltage = -10.0;
        let mut sim = Simulation::new(&in_phase).unwrap();
        sim.step().unwrap();
        assert_eq!(sim.applied()[0].1, [0.0; 3]);
    }

    /// Set-up refusals come back as errors naming the key, not as panics or exits.
    #[test]
    fn a_scenario_the_simulation_cannot_run_is_refused_with_its_key() {
        let mut sc = near_wall();
        sc.electrodes.clear();
        match Simulation::new(&sc) {
            Err(SetupError::Input(m)) => assert!(m.contains("solver.force"), "{m}"),
            other => panic!("{:?}", other.err()),
        }
        // Conduction at DC is another problem (div(sigma grad phi) = 0): refused with its key.
        let mut sc = near_wall();
        sc.fluid.conductivity = 1e-3;
        match Simulation::new(&sc) {
            Err(SetupError::Input(m)) => assert!(m.contains("fluid.conductivity"), "{m}"),
            other => panic!("{:?}", other.err()),
        }
        // Phase-shifted electrodes at f = 0 have no meaning: refused with the frequency key.
        let mut sc = near_wall();
        sc.electrodes[1].phase_deg = 90.0;
        match Simulation::new(&sc) {
            Err(SetupError::Input(m)) => assert!(m.contains("field.frequency"), "{m}"),
            other => panic!("{:?}", other.err()),
        }
    }
}
