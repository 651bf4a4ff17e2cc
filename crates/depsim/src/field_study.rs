//! What `depsim field` computes, as one call for every front end (the command line and the
//! Python package): the potential of a scenario with its particles at their initial
//! positions, the recovered field, and the electric force on every particle (MST with the
//! particles present, by `[solver] mst`; the point dipole from a particle-free solve), with
//! the caveats where the MST force is outside its validated range.

use crate::electrostatics::{FieldError, FieldSolution, PotentialOptions, PotentialSolver};
use crate::forces::patch::{Correction, PatchForces};
use crate::forces::{ElectricForces, ForceParticle, MstMethod, MstOptions, ParticleForces};
use crate::linalg::cg::CgInfo;
use crate::linalg::vec3;
use crate::mesh::Mesh;
use crate::scenario::{MstChoice, Scenario, Wall};
use crate::simulation::MST_RESOLVED_CELLS;
use std::time::Instant;

/// Why the field of a scenario was not computed.
#[derive(Debug, Clone)]
pub enum StudyError {
    /// The scenario is refused before any solve (the message says why; exit status 2).
    Input(String),
    /// A solve or the force computation failed (exit status 1).
    Failed(String),
}

impl std::fmt::Display for StudyError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StudyError::Input(m) | StudyError::Failed(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for StudyError {}

/// The solved field of a scenario and the forces on its particles.
pub struct FieldStudy {
    /// The potential solver with the solution (real or complex by scenario).
    pub solver: PotentialSolver,
    /// Iterations and residual of the cold solve.
    pub info: CgInfo,
    /// The recovered field of the potential with the particles (as solved, before any
    /// defect correction of the patches).
    pub field: FieldSolution,
    /// The forces on each particle, in scenario order (empty without particles).
    pub forces: Vec<ParticleForces>,
    /// The MST method used (an AC field takes the shell where the scenario asks for
    /// patches).
    pub mst_used: MstChoice,
    /// Per particle, the lines that say where its MST force is outside the validated range.
    pub caveats: Vec<Vec<String>>,
    /// Seconds: set-up of the solver, the cold solve, the forces (with the particle-free
    /// solve), the field recovery.
    pub seconds: StudySeconds,
}

/// Wall-clock seconds of the parts of [`solve`].
#[derive(Clone, Copy, Debug, Default)]
pub struct StudySeconds {
    /// Building the potential solver.
    pub setup: f64,
    /// The cold solve.
    pub solve: f64,
    /// The forces, with the particle-free solve the point dipole needs.
    pub forces: f64,
    /// The field recovery.
    pub recovery: f64,
}

/// Solves the potential of `sc` with its particles at their initial positions, the field,
/// and the force on every particle; the memory check comes first.
pub fn solve(sc: &Scenario) -> Result<FieldStudy, StudyError> {
    crate::resources::check_memory(sc, crate::resources::FIELD_BYTES_PER_NODE, "field")
        .map_err(StudyError::Input)?;
    let t0 = Instant::now();
    let mut es = PotentialSolver::for_scenario(sc, PotentialOptions::for_scenario(sc)).map_err(
        |e| match e {
            FieldError::Input(m) => StudyError::Input(m),
            other => StudyError::Failed(other.to_string()),
        },
    )?;
    let t_setup = t0.elapsed().as_secs_f64();
    let t = Instant::now();
    let info = es
        .solve(false)
        .map_err(|e| StudyError::Failed(format!("potential (cold solve): {e}")))?;
    let t_solve = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mst_used = match (sc.solver.mst, es.is_complex()) {
        (MstChoice::Patch, true) => MstChoice::Shell,
        (m, _) => m,
    };
    let forces = if sc.particles.is_empty() {
        vec![]
    } else {
        forces(sc, &mut es)?
    };
    let t_forces = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let field = es.field();
    let t_rec = t.elapsed().as_secs_f64();
    let caveats = caveats(sc, es.mesh(), &forces);
    Ok(FieldStudy {
        solver: es,
        info,
        field,
        forces,
        mst_used,
        caveats,
        seconds: StudySeconds {
            setup: t_setup,
            solve: t_solve,
            forces: t_forces,
            recovery: t_rec,
        },
    })
}

/// The forces: MST from the potential with the particles (on refined patches for a real
/// field, the shell on the mesh for an AC one), PD from the particle-free field.
fn forces(sc: &Scenario, es: &mut PotentialSolver) -> Result<Vec<ParticleForces>, StudyError> {
    let mut free = sc.clone();
    free.particles.clear();
    let mut es0 = PotentialSolver::for_scenario(&free, PotentialOptions::for_scenario(sc))
        .map_err(|e| StudyError::Failed(format!("particle-free potential: {e}")))?;
    es0.solve(false)
        .map_err(|e| StudyError::Failed(format!("particle-free potential: {e}")))?;
    let field0 = es0.field();
    let eps_c = sc.fluid.permittivity;
    let fp: Vec<ForceParticle> = match &*es {
        PotentialSolver::Real(r) => r
            .spheres
            .iter()
            .map(|s| ForceParticle::dc(s, eps_c))
            .collect(),
        PotentialSolver::Complex(_) => sc
            .particles
            .iter()
            .map(|p| ForceParticle::of_particle(p, sc))
            .collect(),
    };
    let failed = |e: crate::forces::ForceError| StudyError::Failed(e.to_string());
    let opts = MstOptions::for_scenario(sc);
    match es {
        PotentialSolver::Real(r) if opts.method == MstMethod::Patch => {
            let mut patches = PatchForces::for_scenario(sc, opts.patch.clone()).map_err(failed)?;
            // The defect correction changes the coarse potential; the field reported is the
            // coarse solution as solved.
            let (phi, source) = (r.phi.clone(), r.source().to_vec());
            let res = patches
                .compute(r, &field0.phi, Correction::Iterate(1))
                .map_err(failed)?;
            r.set_source(source);
            r.set_potential(&phi);
            ElectricForces::for_scenario(opts, sc)
                .and_then(|f| f.compute_patched(&fp, &res, &field0, eps_c))
                .map_err(failed)
        }
        // An AC field, or the shell or surface integral on the mesh as it is (AC fields take
        // the shell where the scenario asks for patches).
        _ => {
            let opts = match opts.method {
                MstMethod::Patch => MstOptions::shell(),
                _ => opts,
            };
            ElectricForces::for_scenario(opts, sc)
                .and_then(|f| f.compute(&fp, &es.field(), &field0, eps_c))
                .map_err(failed)
        }
    }
}

/// The force checks of `depsim validate force-near-edge` hold from 1.6 cells per radius with
/// the shell at least a cell clear of the electrode edges; these lines say so where not,
/// naming what is close and whether the two force models still agree in direction.
pub fn caveats(sc: &Scenario, mesh: &Mesh, forces: &[ParticleForces]) -> Vec<Vec<String>> {
    let mut caveats: Vec<Vec<String>> = vec![Vec::new(); forces.len()];
    for (i, (p, f)) in sc.particles.iter().zip(forces).enumerate() {
        let h = mesh.min_cell_width_near(p.center);
        let (what, gap) = nearest_obstacle(sc, i);
        if p.radius / h < 1.5 {
            caveats[i].push(format!(
                "particles[{i}].radius = {:e} m spans {:.2} cells; the Maxwell-stress force is \
                 validated from 1.6 cells per radius (docs/VALIDATION.md, forces near walls and \
                 electrode edges): treat force_mst as a rough estimate",
                p.radius,
                p.radius / h
            ));
        } else if f.mst_clearance_cells < MST_RESOLVED_CELLS {
            caveats[i].push(format!(
                "particles[{i}]'s surface is {gap:.3e} m ({:.3} radii) from {what}, {:.2} cells of \
                 the mesh its stress shell lies on (body-fitted references check from {}): \
                 force_mst there is outside the validated range (docs/VALIDATION.md, forces near \
                 walls and electrode edges); refine the mesh",
                gap / p.radius,
                f.mst_clearance_cells,
                MST_RESOLVED_CELLS
            ));
        }
        let (m, d) = (f.force_mst, f.force_pd);
        let angle = cosine(m, d).clamp(-1.0, 1.0).acos().to_degrees();
        let (nm, nd) = (vec3::norm(m), vec3::norm(d));
        let flipped: Vec<&str> = (0..3)
            .filter(|&k| m[k] * d[k] < 0.0 && m[k].abs() > 0.1 * nm && d[k].abs() > 0.1 * nd)
            .map(|k| ["x", "y", "z"][k])
            .collect();
        if !caveats[i].is_empty() && (angle > 30.0 || !flipped.is_empty()) {
            caveats[i].push(format!(
                "particles[{i}]: force_mst and force_pd differ in direction by {angle:.0} degrees{} \
                 with the surface {gap:.3e} m from {what}: neither is reliable there (the point \
                 dipole knows no wall or electrode edge, the MST is unresolved)",
                if flipped.is_empty() {
                    String::new()
                } else {
                    format!(" (opposite signs in {})", flipped.join(", "))
                }
            ));
        }
    }
    caveats
}

/// Checks that a probe point lies in the box of size `size` (m): `Err` says which coordinate
/// lies outside and what is allowed.
pub fn check_probe(x: [f64; 3], size: [f64; 3]) -> Result<(), String> {
    for k in 0..3 {
        if !x[k].is_finite() || x[k] < 0.0 || x[k] > size[k] {
            let axis = ["x", "y", "z"][k];
            return Err(format!(
                "{axis} = {} lies outside the box; allowed: 0 <= {axis} <= {:e} m",
                x[k], size[k]
            ));
        }
    }
    Ok(())
}

/// The cosine of the angle between two vectors (1 where either is zero).
fn cosine(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (dot, n) = (vec3::dot(a, b), vec3::norm(a) * vec3::norm(b));
    if n > 0.0 {
        dot / n
    } else {
        1.0
    }
}

/// What is nearest to particle `i`'s surface and the gap \[m\]: a wall ("wall x-"), an
/// electrode edge ("the upper z edge of electrodes\[0\]", distance to the edge line) or another
/// particle ("particles\[1\]").
pub fn nearest_obstacle(sc: &Scenario, i: usize) -> (String, f64) {
    let p = &sc.particles[i];
    let (c, a, size) = (p.center, p.radius, sc.domain.size);
    let mut best = (String::new(), f64::INFINITY);
    let mut consider = |what: String, gap: f64| {
        if gap < best.1 {
            best = (what, gap);
        }
    };
    for w in Wall::ALL {
        let k = w.axis();
        let plane = if w.is_upper() { size[k] } else { 0.0 };
        consider(format!("wall {w}"), (c[k] - plane).abs() - a);
    }
    for (ei, e) in sc.electrodes.iter().enumerate() {
        for (t, side, line) in crate::forces::shell::edges_of(e, size) {
            let (side, axis) = (["lower", "upper"][side], ["x", "y", "z"][t]);
            consider(
                format!("the {side} {axis} edge of electrodes[{ei}]"),
                line.distance(c) - a,
            );
        }
    }
    for (j, q) in sc.particles.iter().enumerate() {
        if j != i {
            consider(
                format!("particles[{j}]"),
                vec3::dist(q.center, c) - a - q.radius,
            );
        }
    }
    best
}
