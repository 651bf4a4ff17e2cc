//! `depsim run`: the time loop. Each step solves the potential with the particles where they
//! are (warm-started; MST only), computes the electric force by the chosen model, and advances
//! flow and particles by one Marchuk-Yanenko step ([`crate::flow`]).
//!
//! Output folder: `trajectories.csv` (rewritten whole at every output interval, so it is
//! always complete), `flow_NNNNNN.vtu` snapshots with `flow.pvd`, `checkpoint.bin` (every
//! `output.checkpoint_every` steps, at the end and when interrupted) and `summary.json` (the
//! scenario, timings per phase, iteration counts, the final state and fate of every particle,
//! the closest approach, the status: running, completed, interrupted, or failed with the step,
//! phase, iterations, residual and message). Every file is written whole (temporary file,
//! then rename), so whatever stops a run leaves each of them complete.
//!
//! Ctrl-C finishes the step, writes the checkpoint, trajectories.csv and summary.json
//! ("interrupted") and exits with status 130; `depsim run --resume DIR` continues to the end.
//! The continuation is the uninterrupted run bit for bit: the checkpoint ([`crate::checkpoint`])
//! holds, with their exact bits, all numbers a step hands to the next (velocity, pressure, the
//! particles' state, the potential that warm-starts the next MST solve, the time, the run's
//! accumulated statistics and output), and everything else (meshes, matrices, multigrid, the
//! particle-free field) is rebuilt from the scenario as the first session built it. The rows
//! of the potential matrix touched by the particles are gathered afresh from the current
//! positions at every step, and the multigrid's coarse levels are those of the initial
//! positions in both sessions, so no other solver state survives a step.

use crate::app::{check_out_dir, load_scenario_text, write_whole, AppError};
use crate::checkpoint::{self, Checkpoint, Header};
use crate::electrostatics::{self, Electrostatics, FieldError, FieldSolution, PotentialOptions};
use crate::fem::Sphere;
use crate::flow::{FlowError, FlowParams, FlowSolver};
use crate::forces::patch::{Correction, PatchForces};
use crate::forces::{ElectricForces, ForceParticle, MstMethod, MstOptions};
use crate::linalg::cg::SolveError;
use crate::output::vtu::{write_pvd, write_vtu, PointData};
use crate::particles::{norm, sub, DlmError, RigidBody, Wrench};
use crate::scenario::{ForceModel, Scenario};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// The embedded default of `depsim run`.
pub const DEFAULT_RUN_SCENARIO: &str = include_str!("../scenarios/run_default.toml");

/// Options of `depsim run`.
pub struct RunArgs {
    pub scenario: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub force: Option<ForceModel>,
    pub overwrite: bool,
    /// No progress bar (tests, logs).
    pub quiet: bool,
    /// Continue the run in this folder from its checkpoint (`scenario`, when given, must be
    /// the run's; `out`, `force` and `overwrite` are not used).
    pub resume: Option<PathBuf>,
    /// Tests: stop after this step exactly as Ctrl-C would.
    pub stop_after_step: Option<usize>,
    /// Tests of the failure path: at this step the potential CG gets one iteration and no
    /// tolerance, so it fails there (a real non-convergence; MST runs only).
    pub fail_at_step: Option<usize>,
    /// Tests of the output-failure path: writing this step's output fails as a full disk
    /// would (an I/O error from the output phase).
    pub fail_output_at_step: Option<usize>,
    /// Nothing on standard output (the benchmark's runs: its caller prints a table or JSON
    /// there); warnings and errors still go to standard error.
    pub silent: bool,
}

impl RunArgs {
    /// A fresh quiet run of `scenario` into `out` (replaced), as the benchmark and the
    /// convergence study start them.
    pub fn quiet_into(scenario: PathBuf, out: PathBuf) -> RunArgs {
        RunArgs {
            scenario: Some(scenario),
            out: Some(out),
            force: None,
            overwrite: true,
            quiet: true,
            resume: None,
            stop_after_step: None,
            fail_at_step: None,
            fail_output_at_step: None,
            silent: false,
        }
    }
}

/// Set by Ctrl-C (SIGINT); the loop stops after the step it is in.
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

fn install_interrupt_handler() {
    // ctrlc refuses a second handler (a second run in one process): the first one serves.
    let _ = ctrlc::set_handler(|| {
        if INTERRUPTED.swap(true, Ordering::SeqCst) {
            eprintln!(
                "\nsecond interrupt: exiting now; the files written so far are complete, and \
                 --resume continues from the last checkpoint"
            );
            std::process::exit(130);
        }
        eprintln!(
            "\ninterrupt: finishing this step, then writing the checkpoint and the summary \
             (Ctrl-C again exits at once)"
        );
    });
}

/// Seconds per phase of the whole run.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
pub struct RunTimes {
    pub potential: f64,
    pub forces: f64,
    pub stokes: f64,
    pub advection: f64,
    pub dlm: f64,
    pub output: f64,
    /// Of `stokes`: before the solve (collocation, rigid operator, particle blocks), the
    /// velocity preconditioner (MINRES: particle blocks and polynomial; Uzawa:
    /// the inner velocity solves), of that the particle blocks, and the pressure
    /// preconditioner (absent from checkpoints written before they were timed: 0).
    #[serde(default)]
    pub stokes_prepare: f64,
    #[serde(default)]
    pub stokes_velocity: f64,
    #[serde(default)]
    pub stokes_blocks: f64,
    #[serde(default)]
    pub stokes_pressure: f64,
}

/// Solver iteration totals of a run.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize)]
struct Iterations {
    potential: usize,
    stokes_outer: usize,
    stokes_inner: usize,
    dlm: usize,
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
}

/// Why a step failed: the phase, and the solver's iterations and relative residual where it
/// reports them.
#[derive(Debug)]
struct StepError {
    phase: String,
    iterations: Option<usize>,
    residual: Option<f64>,
    message: String,
}

impl StepError {
    fn other(phase: &str, message: String) -> StepError {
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

fn spheres_of(sc: &Scenario, bodies: &[RigidBody]) -> Vec<Sphere> {
    sc.particles
        .iter()
        .zip(bodies)
        .map(|(p, b)| Sphere {
            center: b.center,
            radius: b.radius,
            eps: p.permittivity,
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
    let fp: Vec<ForceParticle> = sc
        .particles
        .iter()
        .zip(bodies)
        .map(|(p, b)| {
            let mut f = ForceParticle::of_particle(p, sc);
            f.center = b.center;
            f
        })
        .collect();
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
                let r = forces.compute_patched(&fp, &res, f0, eps_c).map_err(|e| {
                    StepError::other("electric force", format!("electric force: {e}"))
                })?;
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
                    let balls: Vec<([f64; 3], f64)> = (0..fp.len())
                        .map(|i| (fp[i].center, crate::forces::mst_radius(&fp, i, size, frac)))
                        .collect();
                    es.field_e_near(&balls)
                }
            };
            let t1 = Instant::now();
            times.potential += t1.duration_since(t0).as_secs_f64();
            let r = forces
                .compute(&fp, &field, f0, eps_c)
                .map_err(|e| StepError::other("electric force", format!("electric force: {e}")))?;
            times.forces += t1.elapsed().as_secs_f64();
            Ok((mst_wrenches(&r, bodies, diag), info.iterations))
        }
    }
}

/// The MST forces to apply, the diagnostics updated. A concentric (homogeneous or shelled)
/// sphere in a real field feels no electric torque: rotating it about its centre changes
/// nothing, so the energy and the torque do not depend on the angle. What the stress integral
/// gives is discretisation error (largest next to electrode edges on coarse meshes); it is
/// reported, not applied.
fn mst_wrenches(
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

/// Below this room of the MST shell ([`crate::forces::ParticleForces::mst_clearance_cells`],
/// in cells of the mesh the shell lies on: an electrode edge, a wall or another particle
/// closer to the particle's surface than this) the force is outside what the body-fitted references check
/// (`depsim validate force-near-edge`: down to 0.3 radii, 0.96 fine cells at the paper's
/// resolution, within 3 %).
pub const MST_RESOLVED_CELLS: f64 = 0.9;

/// What the MST runs report about their own force: the torque that is not applied and how
/// close the MST surfaces came to being unresolved.
#[derive(Clone, Copy, Debug)]
struct MstDiagnostics {
    /// Largest |T_MST| / (|F_MST| a) seen: the torque is not applied (see electric_forces).
    spurious_torque: f64,
    /// Smallest MST clearance in cells ([`crate::forces::ParticleForces::mst_clearance_cells`]).
    min_clearance_cells: f64,
    /// Steps with some particle's clearance under [`MST_RESOLVED_CELLS`].
    unresolved_steps: usize,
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

/// The point-dipole force from the particle-free field (passed as both fields: the MST part of
/// `compute` is not used).
fn pd_only(
    fp: &[ForceParticle],
    f0: &FieldSolution,
    eps_c: f64,
    forces: &ElectricForces,
) -> Result<Vec<Wrench>, String> {
    let r = forces
        .compute(fp, f0, f0, eps_c)
        .map_err(|e| format!("electric force: {e}"))?;
    Ok(r.iter().map(|f| (f.force_pd, [0.0; 3])).collect())
}

/// The speed against which [`fate`] calls a particle at rest: the larger of the fastest
/// particle's speed and the scenario's largest DEP velocity scale U* (`params`; zero without a
/// field). With the particles' own speeds alone a symmetric pair creeping together towards its
/// resting place (fig. 7a: 6 um/s, 0.6 % of U*, after 0.5 s) would never be at rest.
fn speed_scale(groups: &[crate::params::Groups], bodies: &[RigidBody]) -> f64 {
    let u_star = groups.iter().map(|g| g.u_star).fold(0.0, f64::max);
    bodies
        .iter()
        .map(|b| norm(b.velocity))
        .fold(u_star.max(1e-30), f64::max)
}

/// Where a particle ended: at a wall (and the electrode edge there), at the centre, at rest
/// elsewhere (slower than 5 % of `speed_scale`), or still moving.
fn fate(sc: &Scenario, b: &RigidBody, range: f64, speed_scale: f64) -> String {
    let size = sc.domain.size;
    // Touching a wall (within two barrier ranges)?
    let mut best: Option<(f64, usize, bool)> = None;
    for k in 0..3 {
        for upper in [false, true] {
            let gap = if upper {
                size[k] - b.center[k] - b.radius
            } else {
                b.center[k] - b.radius
            };
            if gap < 2.0 * range && best.is_none_or(|(g, _, _)| gap < g) {
                best = Some((gap, k, upper));
            }
        }
    }
    if let Some((_, k, upper)) = best {
        let wall = crate::scenario::Wall::ALL
            .iter()
            .copied()
            .find(|w| w.axis() == k && w.is_upper() == upper)
            .expect("six walls");
        // The nearest electrode edge on that wall.
        let mut edge: Option<(f64, String)> = None;
        for (ei, e) in sc.electrodes.iter().enumerate() {
            if e.wall != wall {
                continue;
            }
            for t in wall.tangential_axes() {
                if e.extent[t][0] <= 0.0 && e.extent[t][1] >= size[t] {
                    continue; // full extent: no edge along this axis
                }
                for (side, x) in [("lower", e.extent[t][0]), ("upper", e.extent[t][1])] {
                    let d = (b.center[t] - x).abs();
                    if edge.as_ref().is_none_or(|(dd, _)| d < *dd) {
                        let axis = ["x", "y", "z"][t];
                        edge = Some((
                            d,
                            format!("electrodes[{ei}] {side} {axis} edge ({axis} = {x:e} m)"),
                        ));
                    }
                }
            }
        }
        return match edge {
            Some((d, s)) if d < 2.0 * b.radius => format!("at wall {}, {s}", wall.name()),
            _ => format!("at wall {}", wall.name()),
        };
    }
    let centre = [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0];
    let speed = norm(b.velocity);
    let d = norm([b.center[0] - centre[0], 0.0, b.center[2] - centre[2]]);
    if speed < 0.05 * speed_scale {
        if d < 0.1 * size[0].min(size[2]) {
            return "at the centre (xz)".into();
        }
        // At rest elsewhere: e.g. held beside another particle (fig. 11's nDEP pair side by
        // side at the centre, figs. 6c/6d's chain on the mid-plane).
        return format!("at rest, {d:.2e} m from the centre (xz)");
    }
    "still moving".into()
}

/// What a run is: its scenario (with `--force` applied), the scenario's text and name, the
/// output folder, the number of steps.
struct RunInfo {
    sc: Scenario,
    text: String,
    name: String,
    out: PathBuf,
    n_steps: usize,
}

impl RunInfo {
    fn new(sc: Scenario, text: String, name: String, out: PathBuf) -> RunInfo {
        let n_steps = sc.time.n_steps();
        RunInfo {
            sc,
            text,
            name,
            out,
            n_steps,
        }
    }

    fn resume_command(&self) -> String {
        format!("depsim run --resume {}", self.out.display())
    }
}

/// A new run: the scenario (or the embedded default) and an output folder that does not
/// exist, is empty, or may be overwritten.
fn fresh(args: &RunArgs) -> Result<RunInfo, AppError> {
    let (mut sc, stem, text) = load_scenario_text(args.scenario.as_deref(), DEFAULT_RUN_SCENARIO)?;
    if let Some(f) = args.force {
        sc.solver.force = f;
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{stem}-run")));
    check_out_dir(&out, args.overwrite)?;
    Ok(RunInfo::new(sc, text, stem, out))
}

/// The run in `dir` and its checkpoint; `scenario`, when given, must be the run's own.
fn resumed(dir: &Path, scenario: Option<&Path>) -> Result<(RunInfo, Checkpoint), AppError> {
    let refuse = |m: String| AppError::input(format!("--resume {}: {m}", dir.display()));
    if !dir.is_dir() {
        return Err(refuse("no such folder".into()));
    }
    let path = dir.join(checkpoint::FILE);
    if !path.is_file() {
        return Err(refuse(format!(
            "no {} there, so nothing to resume (a run writes one every output.checkpoint_every \
             steps, at its end and when interrupted)",
            checkpoint::FILE
        )));
    }
    let c = Checkpoint::read(&path).map_err(|e| refuse(format!("{}: {e}", checkpoint::FILE)))?;
    let h = &c.header;
    let mut sc = Scenario::from_toml_str(&h.scenario_toml).map_err(|e| {
        refuse(format!(
            "the scenario stored in {} is refused: {e}",
            checkpoint::FILE
        ))
    })?;
    if let Some(p) = scenario {
        let (given, _, _) = load_scenario_text(Some(p), DEFAULT_RUN_SCENARIO)?;
        if given != sc {
            let diff = first_difference(
                &serde_json::to_value(&sc).expect("serialise"),
                &serde_json::to_value(&given).expect("serialise"),
                "",
            )
            .unwrap_or_default();
            return Err(refuse(format!(
                "{} is not the scenario of this run ({diff}); resume without SCENARIO to \
                 continue with the run's own, or start a new run with --out",
                p.display()
            )));
        }
    }
    sc.solver.force = force_model(&h.force).ok_or_else(|| {
        refuse(format!(
            "{}: unknown force model \"{}\"",
            checkpoint::FILE,
            h.force
        ))
    })?;
    if h.version != env!("CARGO_PKG_VERSION") {
        eprintln!(
            "warning: the checkpoint was written by depsim {}, this is {}: the continuation may \
             differ from an uninterrupted run",
            h.version,
            env!("CARGO_PKG_VERSION")
        );
    }
    let info = RunInfo::new(
        sc,
        h.scenario_toml.clone(),
        h.scenario_name.clone(),
        dir.to_path_buf(),
    );
    if info.n_steps != h.n_steps {
        return Err(refuse(format!(
            "{} says {} steps, its scenario {}",
            checkpoint::FILE,
            h.n_steps,
            info.n_steps
        )));
    }
    Ok((info, c))
}

/// The first key where two serialised scenarios differ, as `key = A in the run, B in the file`.
fn first_difference(run: &Value, given: &Value, path: &str) -> Option<String> {
    match (run, given) {
        (Value::Object(a), Value::Object(b)) => a.iter().find_map(|(k, va)| {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            first_difference(va, b.get(k).unwrap_or(&Value::Null), &p)
        }),
        (Value::Array(a), Value::Array(b)) if a.len() != b.len() => Some(format!(
            "{path}: {} entries in the run, {} in the file",
            a.len(),
            b.len()
        )),
        (Value::Array(a), Value::Array(b)) => a
            .iter()
            .zip(b)
            .enumerate()
            .find_map(|(i, (x, y))| first_difference(x, y, &format!("{path}[{i}]"))),
        _ if run == given => None,
        _ => Some(format!("{path} = {run} in the run, {given} in the file")),
    }
}

/// The electric force stage and the particle-free potential; the potential with the particles
/// is solved cold unless a checkpoint brings it (`Progress::restore` sets it).
fn electric_stage(
    sc: &Scenario,
    solve_with_particles: bool,
) -> Result<(Electric, Option<Electrostatics>), AppError> {
    let field_err = |e: FieldError| match e {
        FieldError::Input(m) => AppError::input(m),
        other => AppError::failed(other.to_string()),
    };
    let model = sc.solver.force;
    if model == ForceModel::None {
        return Ok((Electric::None, None));
    }
    let mut free = sc.clone();
    free.particles.clear();
    let mut es0 =
        Electrostatics::for_scenario(&free, PotentialOptions::default()).map_err(field_err)?;
    es0.solve(false)
        .map_err(|e| AppError::failed(format!("particle-free potential: {e}")))?;
    if model == ForceModel::Pd {
        return Ok((Electric::Pd, Some(es0)));
    }
    let mut es =
        Electrostatics::for_scenario(sc, PotentialOptions::time_loop()).map_err(field_err)?;
    if solve_with_particles {
        es.solve(false)
            .map_err(|e| AppError::failed(format!("potential with the particles: {e}")))?;
    }
    let mst = MstOptions::for_scenario(sc);
    let patches = match mst.method {
        MstMethod::Patch => Some(Box::new(
            PatchForces::for_scenario(sc, mst.patch)
                .map_err(|e| AppError::failed(e.to_string()))?,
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

/// What the loop accumulates besides the solvers' state: the output so far and the summary's
/// numbers. A checkpoint holds all of it (`SavedRun` and the arrays of [`Progress::save`]).
struct Progress {
    /// Steps done.
    step: usize,
    csv: String,
    pvd: Vec<(f64, String)>,
    times: RunTimes,
    iterations: Iterations,
    mst: MstDiagnostics,
    min_gap: f64,
    hard_contacts: usize,
    /// Steps at which the run was resumed, and the last checkpoint's step.
    resumed_at: Vec<usize>,
    checkpoint_step: Option<usize>,
    /// Wall and set-up seconds of the earlier sessions, and this session's.
    earlier_wall: f64,
    earlier_setup: f64,
    session_start: Instant,
    session_setup: f64,
}

/// The integer and text part of [`Progress`] in a checkpoint header.
#[derive(Serialize, Deserialize)]
struct SavedRun {
    csv: String,
    pvd_files: Vec<String>,
    times: RunTimes,
    iterations: Iterations,
    hard_contacts: usize,
    resumed_at: Vec<usize>,
    wall_seconds: f64,
    setup_seconds: f64,
}

/// Values per particle in a checkpoint: centre, radius, density, velocity, angular velocity.
const BODY_VALUES: usize = 11;

impl Progress {
    /// A new run: the csv header and the initial rows.
    fn new(session_start: Instant, bodies: &[RigidBody]) -> Progress {
        let mut p = Progress {
            step: 0,
            csv: String::from("t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz\n"),
            pvd: Vec::new(),
            times: RunTimes::default(),
            iterations: Iterations::default(),
            mst: MstDiagnostics::default(),
            min_gap: f64::INFINITY,
            hard_contacts: 0,
            resumed_at: Vec::new(),
            checkpoint_step: None,
            earlier_wall: 0.0,
            earlier_setup: 0.0,
            session_start,
            session_setup: 0.0,
        };
        p.push_rows(0.0, bodies, &vec![([0.0; 3], [0.0; 3]); bodies.len()]);
        p
    }

    fn push_rows(&mut self, t: f64, bodies: &[RigidBody], f: &[Wrench]) {
        for (i, b) in bodies.iter().enumerate() {
            let _ = writeln!(
                self.csv,
                "{t:.9e},{i},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
                b.center[0], b.center[1], b.center[2], b.velocity[0], b.velocity[1], b.velocity[2],
                b.omega[0], b.omega[1], b.omega[2], f[i].0[0], f[i].0[1], f[i].0[2]
            );
        }
    }

    /// Wall and set-up seconds of the whole run so far.
    fn wall(&self) -> f64 {
        self.earlier_wall + self.session_start.elapsed().as_secs_f64()
    }

    fn setup(&self) -> f64 {
        self.earlier_setup + self.session_setup
    }

    /// Writes the checkpoint of the state after `self.step` steps.
    fn save(
        &mut self,
        info: &RunInfo,
        flow: &FlowSolver,
        bodies: &[RigidBody],
        electric: &Electric,
    ) -> std::io::Result<()> {
        let saved = SavedRun {
            csv: self.csv.clone(),
            pvd_files: self.pvd.iter().map(|(_, f)| f.clone()).collect(),
            times: self.times,
            iterations: self.iterations,
            hard_contacts: self.hard_contacts,
            resumed_at: self.resumed_at.clone(),
            wall_seconds: self.wall(),
            setup_seconds: self.setup(),
        };
        let mut c = Checkpoint::new(Header {
            version: env!("CARGO_PKG_VERSION").to_string(),
            scenario_toml: info.text.clone(),
            scenario_name: info.name.clone(),
            force: force_name(info.sc.solver.force).to_string(),
            step: self.step,
            n_steps: info.n_steps,
            run: serde_json::to_value(saved).expect("serialise"),
            arrays: Vec::new(),
        });
        c.push("time", vec![flow.time]);
        c.push(
            "bodies",
            bodies
                .iter()
                .flat_map(|b| {
                    let mut v = Vec::with_capacity(BODY_VALUES);
                    v.extend(b.center);
                    v.extend([b.radius, b.density]);
                    v.extend(b.velocity);
                    v.extend(b.omega);
                    v
                })
                .collect(),
        );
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
        if let Electric::Mst { es, .. } = electric {
            c.push("phi", es.phi.clone());
            // The patches' defects, the source the next step's first solve starts with.
            let (nodes, values): (Vec<f64>, Vec<f64>) =
                es.source().iter().map(|&(i, v)| (i as f64, v)).unzip();
            c.push("mst_source_nodes", nodes);
            c.push("mst_source_values", values);
        }
        if let Electric::Mst {
            patches: Some(p), ..
        } = electric
        {
            // Each particle's patch box (coarse cells lo, hi; NaN: none yet) and potential.
            let snap = p.snapshot();
            let mut boxes = Vec::with_capacity(6 * snap.len());
            for (i, s) in snap.into_iter().enumerate() {
                match s {
                    Some((lo, hi, phi)) => {
                        boxes.extend(lo.iter().chain(&hi).map(|&v| v as f64));
                        c.push(&format!("patch_phi_{i}"), phi);
                    }
                    None => boxes.extend([f64::NAN; 6]),
                }
            }
            c.push("patch_boxes", boxes);
        }
        c.push("pvd_times", self.pvd.iter().map(|(t, _)| *t).collect());
        let m = &self.mst;
        let stats = vec![
            m.spurious_torque,
            self.min_gap,
            m.min_clearance_cells,
            m.unresolved_steps as f64,
        ];
        c.push("stats", stats);
        write_whole(&info.out.join(checkpoint::FILE), &c.to_bytes())?;
        self.checkpoint_step = Some(self.step);
        Ok(())
    }

    /// The state of checkpoint `c` put back into the solvers (built for its scenario) and the
    /// progress it records.
    fn restore(
        c: &Checkpoint,
        session_start: Instant,
        flow: &mut FlowSolver,
        bodies: &mut [RigidBody],
        electric: &mut Electric,
        free: Option<&FieldSolution>,
    ) -> Result<Progress, String> {
        let saved: SavedRun = serde_json::from_value(c.header.run.clone())
            .map_err(|e| format!("the run record does not parse: {e}"))?;
        flow.time = c.array("time", Some(1))?[0];
        flow.steps = c.header.step;
        let b = c.array("bodies", Some(BODY_VALUES * bodies.len()))?;
        for (body, v) in bodies.iter_mut().zip(b.chunks_exact(BODY_VALUES)) {
            body.center = [v[0], v[1], v[2]];
            body.radius = v[3];
            body.density = v[4];
            body.velocity = [v[5], v[6], v[7]];
            body.omega = [v[8], v[9], v[10]];
        }
        let n2 = flow.mesh.n_p2();
        let u = c.array("u", Some(3 * n2))?;
        for (k, uk) in flow.u.iter_mut().enumerate() {
            uk.copy_from_slice(&u[k * n2..(k + 1) * n2]);
        }
        let np = flow.p.len();
        flow.p.copy_from_slice(c.array("p", Some(np))?);
        // Checkpoints before the extrapolated Stokes start have no "stokes_change": the next
        // solve then starts from u^n, p^n (same tolerance; not bit-identical to an
        // uninterrupted run).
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
        if let Electric::Mst { es, .. } = electric {
            let n = es.phi.len();
            es.set_potential(c.array("phi", Some(n))?);
            if c.has("mst_source_nodes") {
                let nodes = c.array("mst_source_nodes", None)?;
                let values = c.array("mst_source_values", Some(nodes.len()))?;
                let mut source = Vec::with_capacity(nodes.len());
                for (&i, &v) in nodes.iter().zip(values) {
                    if !(i >= 0.0 && i < n as f64 && i.fract() == 0.0) {
                        return Err(format!("mst_source_nodes: node {i} of {n}"));
                    }
                    source.push((i as usize, v));
                }
                es.set_source(source);
            }
        }
        if let (
            Electric::Mst {
                es,
                patches: Some(p),
            },
            Some(f0),
        ) = (electric, free)
        {
            if c.has("patch_boxes") {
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
                p.restore(es, &f0.phi, snap).map_err(|e| e.to_string())?;
            }
        }
        let times = c.array("pvd_times", Some(saved.pvd_files.len()))?;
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
        let mut resumed_at = saved.resumed_at;
        resumed_at.push(c.header.step);
        Ok(Progress {
            step: c.header.step,
            csv: saved.csv,
            pvd: times.iter().copied().zip(saved.pvd_files).collect(),
            times: saved.times,
            iterations: saved.iterations,
            mst: MstDiagnostics {
                spurious_torque: stats[0],
                min_clearance_cells: stats[2],
                unresolved_steps: stats[3] as usize,
            },
            min_gap: stats[1],
            hard_contacts: saved.hard_contacts,
            resumed_at,
            checkpoint_step: Some(c.header.step),
            earlier_wall: saved.wall_seconds,
            earlier_setup: saved.setup_seconds,
            session_start,
            session_setup: 0.0,
        })
    }
}

/// How the loop ended.
enum Outcome {
    Completed,
    Interrupted,
    Failed(usize, StepError),
}

/// One step: the electric force, the flow step, the statistics. Returns the applied force
/// and torque on every particle.
fn advance(
    electric: &mut Electric,
    f0: Option<&FieldSolution>,
    sc: &Scenario,
    forces: &ElectricForces,
    flow: &mut FlowSolver,
    bodies: &mut [RigidBody],
    progress: &mut Progress,
) -> Result<Vec<Wrench>, StepError> {
    let (mut applied, pot_it) = electric_forces(
        electric,
        f0,
        sc,
        bodies,
        forces,
        &mut progress.times,
        &mut progress.mst,
    )?;
    progress.iterations.potential += pot_it;
    for (a, p) in applied.iter_mut().zip(&sc.particles) {
        for k in 0..3 {
            a.0[k] += p.external_force[k];
            a.1[k] += p.external_torque[k];
        }
    }
    let report = flow.step(bodies, &applied).map_err(StepError::flow)?;
    let t = &mut progress.times;
    t.stokes += report.seconds.stokes;
    t.stokes_prepare += report.seconds.stokes_prepare;
    t.stokes_velocity += report.stokes.inner_seconds;
    t.stokes_blocks += report.stokes.block_seconds;
    t.stokes_pressure += report.stokes.pressure_seconds;
    t.advection += report.seconds.advection;
    t.dlm += report.seconds.dlm;
    let it = &mut progress.iterations;
    it.stokes_outer += report.stokes.outer_iterations;
    it.stokes_inner += report.stokes.inner_iterations;
    it.dlm += report.dlm.iterations;
    progress.min_gap = progress.min_gap.min(report.contact.min_gap);
    progress.hard_contacts += report.hard_contacts;
    Ok(applied)
}

/// Writes summary.json with `status` ("running", "completed", "interrupted", "failed") and
/// `detail` under the key of the same name; returns each particle's entry.
fn write_summary(
    info: &RunInfo,
    flow: &FlowSolver,
    bodies: &[RigidBody],
    progress: &Progress,
    status: &str,
    detail: Value,
) -> std::io::Result<Vec<Value>> {
    let sc = &info.sc;
    let (e0, l, groups) = crate::params::groups(sc);
    let speed_scale = speed_scale(&groups, bodies);
    let range = flow.barrier().range;
    let particles: Vec<Value> = bodies
        .iter()
        .enumerate()
        .map(|(i, b)| {
            serde_json::json!({
                "id": i,
                "start": sc.particles[i].center,
                "center": b.center,
                "velocity": b.velocity,
                "omega": b.omega,
                "distance_travelled": norm(sub(b.center, sc.particles[i].center)),
                "fate": fate(sc, b, range, speed_scale),
            })
        })
        .collect();
    let steps = flow.steps;
    let (wall, setup) = (progress.wall(), progress.setup());
    let groups_json = serde_json::json!({"E0": e0, "L": l, "particles": groups});
    let mut summary = serde_json::json!({
        "status": status,
        "scenario": sc,
        "groups": groups_json,
        "steps": steps,
        "steps_of_run": info.n_steps,
        "time": flow.time,
        "seconds": {"total": wall, "setup": setup, "per_step": if steps > 0 { (wall - setup) / steps as f64 } else { 0.0 }, "phases": progress.times},
        "iterations": progress.iterations,
        "mst_torque_not_applied": {"max_ratio_to_force_times_radius": progress.mst.spurious_torque},
        "mst_resolution": {
            "min_clearance_cells": if progress.mst.min_clearance_cells.is_finite() { Some(progress.mst.min_clearance_cells) } else { None },
            "resolved_above_cells": MST_RESOLVED_CELLS,
            "unresolved_steps": progress.mst.unresolved_steps,
        },
        "collision_barrier": {"range_m": range, "factor": flow.barrier().factor, "closest_approach_m": progress.min_gap, "hard_contacts": progress.hard_contacts},
        "checkpoint": {"file": checkpoint::FILE, "step": progress.checkpoint_step, "every": sc.output.checkpoint_every, "resume": info.resume_command()},
        "resumed_at_steps": progress.resumed_at,
        "particles": particles,
    });
    if !detail.is_null() {
        summary[status] = detail;
    }
    write_whole(
        &info.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)
            .expect("serialise")
            .as_bytes(),
    )?;
    Ok(particles)
}

/// `depsim run`, and `depsim run --resume DIR`.
pub fn run(args: &RunArgs) -> Result<(), AppError> {
    // On one of the pool's threads: parallel loops started from outside the pool go through
    // rayon's global job queue, which allocates on the way (22-25 times a step measured at
    // 16^3 cells; tests/no_alloc.rs); started from inside they do not.
    rayon::scope(|_| run_in_pool(args))
}

fn run_in_pool(args: &RunArgs) -> Result<(), AppError> {
    let t_start = Instant::now();
    let (info, saved) = match &args.resume {
        Some(dir) => {
            let (info, c) = resumed(dir, args.scenario.as_deref())?;
            (info, Some(c))
        }
        None => (fresh(args)?, None),
    };
    if let Some(c) = &saved {
        if c.header.step >= info.n_steps {
            println!(
                "{}: the run is complete ({} of {} steps); nothing to resume",
                info.out.display(),
                c.header.step,
                info.n_steps
            );
            return Ok(());
        }
    }
    let sc = &info.sc;
    let per_node = if sc.solver.force == ForceModel::None {
        crate::resources::FLOW_RUN_BYTES_PER_NODE
    } else {
        crate::resources::RUN_BYTES_PER_NODE
    };
    crate::resources::check_memory(sc, per_node, "run").map_err(AppError::input)?;
    for w in sc.warnings() {
        eprintln!("warning: {w}");
    }
    if sc.solver.force != ForceModel::None && crate::electrostatics::needs_complex(sc) {
        return Err(AppError::input(
            "field.frequency / conductivities / electrode phases: this scenario needs the complex (AC) potential, \
             which `depsim field` solves but `depsim run` does not yet couple to the flow; use `depsim field`, or force = \"none\""
                .to_string(),
        ));
    }
    if sc.solver.force != ForceModel::None && sc.electrodes.is_empty() {
        return Err(AppError::input(format!(
            "solver.force = \"{}\": the scenario has no electrodes; use force = \"none\" for a run without a field",
            force_name(sc.solver.force)
        )));
    }
    if args.fail_at_step.is_some() && sc.solver.force != ForceModel::Mst {
        return Err(AppError::input(
            "--fail-at-step makes the potential solve fail: it needs force = \"mst\"",
        ));
    }
    let mesh = electrostatics::scenario_mesh(sc).map_err(|e| AppError::input(e.to_string()))?;
    let mut params = FlowParams::new(sc.fluid.density, sc.fluid.viscosity, sc.time.dt);
    params.gravity = sc.gravity;
    match sc.solver.stokes {
        crate::scenario::StokesChoice::Gmres => {}
        crate::scenario::StokesChoice::Minres => {
            params.stokes.method = crate::stokes::StokesMethod::Minres
        }
        crate::scenario::StokesChoice::Uzawa => {
            params.stokes.method = crate::stokes::StokesMethod::Uzawa
        }
        crate::scenario::StokesChoice::MinresPlain => {
            params.stokes.method = crate::stokes::StokesMethod::Minres;
            params.stokes.particle_blocks = false;
            params.extrapolate = false;
            params.stokes.compact_polynomial = false;
        }
        crate::scenario::StokesChoice::MinresF64 => {
            params.stokes.method = crate::stokes::StokesMethod::Minres;
            params.stokes.compact_polynomial = false
        }
    }
    params.stokes.rtol = sc.solver.stokes_rtol;
    let mut flow =
        FlowSolver::new(mesh, params).map_err(|e| AppError::failed(format!("set-up: {e}")))?;
    flow.set_wall_motion(&sc.walls);
    let mut bodies: Vec<RigidBody> = sc
        .particles
        .iter()
        .map(|p| RigidBody::new(p.center, p.radius, p.density))
        .collect();
    let (mut electric, es0) = electric_stage(sc, saved.is_none())?;
    // The particle-free field never changes: recovered once (it was every step: 0.06 s at
    // 32x16x32).
    let f0 = es0.as_ref().map(|e| e.field());
    // A PD run evaluates `compute` on the particle-free field alone (`pd_only`); its MST part
    // is not used, so it takes the cheap surface rule instead of the shell.
    let method = match electric {
        Electric::Pd => MstMethod::Surface,
        _ => MstOptions::for_scenario(sc).method,
    };
    let forces = ElectricForces::for_scenario(
        MstOptions {
            method,
            ..Default::default()
        },
        sc,
    )
    .map_err(|e| AppError::failed(e.to_string()))?;
    let mut progress = match &saved {
        Some(c) => Progress::restore(
            c,
            t_start,
            &mut flow,
            &mut bodies,
            &mut electric,
            f0.as_ref(),
        )
        .map_err(|e| AppError::input(format!("--resume {}: {e}", info.out.display())))?,
        None => Progress::new(t_start, &bodies),
    };
    progress.session_setup = t_start.elapsed().as_secs_f64();
    let out = &info.out;
    let io = |e: std::io::Error| AppError::failed(format!("writing to {}: {e}", out.display()));
    std::fs::create_dir_all(out)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
    install_interrupt_handler();
    if saved.is_none() {
        // A checkpoint left by an earlier run in an --overwrite folder is not this run's.
        match std::fs::remove_file(out.join(checkpoint::FILE)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => return Err(io(e)),
            _ => {}
        }
    }

    // Standard output's lines, unless the caller prints its own (`RunArgs::silent`).
    macro_rules! say {
        ($($t:tt)*) => {
            if !args.silent {
                println!($($t)*);
            }
        };
    }
    let n_steps = info.n_steps;
    let every = sc.output.every.max(1);
    let c = sc.domain.cells;
    say!(
        "{}: {}x{}x{} cells, {} particles, force = {}, {} steps of {:e} s",
        if sc.title.is_empty() {
            &info.name
        } else {
            &sc.title
        },
        c[0],
        c[1],
        c[2],
        bodies.len(),
        force_name(sc.solver.force),
        n_steps,
        sc.time.dt
    );
    if saved.is_some() {
        say!(
            "resuming {} after step {} (t = {:.4e} s)",
            out.display(),
            progress.step,
            flow.time
        );
    }
    say!(
        "set-up {:.2} s; collision barrier range {:.3e} m ({} cell)",
        progress.session_setup,
        flow.barrier().range,
        flow.params().barrier_cells
    );
    write_summary(&info, &flow, &bodies, &progress, "running", Value::Null).map_err(io)?;
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        let b = ProgressBar::new(n_steps as u64);
        b.set_style(
            ProgressStyle::with_template(
                "{bar:40} step {pos}/{len}  t = {msg}  {per_sec}  eta {eta}",
            )
            .expect("template"),
        );
        b.set_position(progress.step as u64);
        b.reset_eta();
        b
    };

    let outcome = loop {
        if progress.step >= n_steps {
            break Outcome::Completed;
        }
        if INTERRUPTED.load(Ordering::SeqCst) || args.stop_after_step == Some(progress.step) {
            break Outcome::Interrupted;
        }
        let step = progress.step + 1;
        if args.fail_at_step == Some(step) {
            if let Electric::Mst { es, .. } = &mut electric {
                es.options.max_iter = 1;
                es.options.rtol = 0.0;
                es.options.warm_rtol = None;
            }
        }
        let applied = match advance(
            &mut electric,
            f0.as_ref(),
            sc,
            &forces,
            &mut flow,
            &mut bodies,
            &mut progress,
        ) {
            Ok(a) => a,
            Err(e) => break Outcome::Failed(step, e),
        };
        progress.step = step;
        let t_out = Instant::now();
        progress.push_rows(flow.time, &bodies, &applied);
        // An output error (a full disk, a folder removed) stops the run like a failed solve:
        // the files written before stay whole, the summary says what failed, if it can.
        let written = (|| -> std::io::Result<()> {
            if args.fail_output_at_step == Some(step) {
                return Err(std::io::Error::other("injected output failure (test)"));
            }
            if step % every == 0 || step == n_steps {
                write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes())?;
                let name = format!("flow_{step:06}.vtu");
                write_flow_vtu(&out.join(&name), &flow)?;
                progress.pvd.push((flow.time, name));
                write_pvd(&out.join("flow.pvd"), &progress.pvd)?;
            }
            let ck = sc.output.checkpoint_every;
            if ck > 0 && step % ck == 0 && step < n_steps {
                progress.save(&info, &flow, &bodies, &electric)?;
                write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes())?;
                write_summary(&info, &flow, &bodies, &progress, "running", Value::Null)?;
            }
            Ok(())
        })();
        progress.times.output += t_out.elapsed().as_secs_f64();
        if let Err(e) = written {
            break Outcome::Failed(
                step,
                StepError::other("output", format!("writing into {}: {e}", out.display())),
            );
        }
        bar.set_message(format!("{:.4e} s", flow.time));
        bar.set_position(step as u64);
    };
    bar.finish_and_clear();

    // The end: a checkpoint unless a step failed half-way (the last one stays), the
    // trajectories, the summary.
    if !matches!(outcome, Outcome::Failed(..)) {
        progress
            .save(&info, &flow, &bodies, &electric)
            .map_err(io)?;
    }
    // Tried before the summary, reported after it: a failing disk may still take the summary.
    let trajectories = write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes());
    let (status, detail) = match &outcome {
        Outcome::Completed => ("completed", Value::Null),
        Outcome::Interrupted => (
            "interrupted",
            serde_json::json!({"step": progress.step, "time": flow.time, "resume": info.resume_command()}),
        ),
        Outcome::Failed(step, e) => (
            "failed",
            serde_json::json!({"step": step, "time": flow.time, "phase": e.phase,
                "iterations": e.iterations, "residual": e.residual, "message": e.message,
                "last_checkpoint_step": progress.checkpoint_step}),
        ),
    };
    let particles = write_summary(&info, &flow, &bodies, &progress, status, detail).map_err(io)?;
    trajectories.map_err(io)?;
    // Pictures from the whole history (a drawing problem is reported, never fatal).
    if let Err(e) = run_pictures(&info, f0.as_ref(), &progress.csv) {
        eprintln!(
            "warning: the pictures of {} were not drawn: {e}",
            out.display()
        );
    }
    if !args.silent {
        report(&info, &flow, &bodies, &progress, &particles);
    }
    match outcome {
        Outcome::Completed => Ok(()),
        Outcome::Interrupted => Err(AppError::interrupted(format!(
            "interrupted after step {} of {} (t = {:.4e} s); checkpoint, trajectories.csv and \
             summary.json written. Continue with: {}",
            progress.step,
            n_steps,
            flow.time,
            info.resume_command()
        ))),
        Outcome::Failed(step, e) => Err(AppError::failed(format!(
            "step {step} (t = {:.4e} s): {}; the files written so far are complete (summary.json marks the run failed)",
            flow.time, e.message
        ))),
    }
}

/// trajectory.png (positions over log|E| of the particle-free field), z_t.png, w_t.png.
fn run_pictures(info: &RunInfo, field: Option<&FieldSolution>, csv: &str) -> std::io::Result<()> {
    let tracks = crate::pictures::parse_trajectories(csv).map_err(std::io::Error::other)?;
    let sc = &info.sc;
    let title = if sc.title.is_empty() {
        "depsim run".to_string()
    } else {
        sc.title.clone()
    };
    crate::pictures::trajectory_picture(
        &info.out.join("trajectory.png"),
        sc,
        field,
        &tracks,
        &title,
    )?;
    crate::pictures::zw_pictures(&info.out, &[(String::new(), tracks)], None, &title, None)?;
    Ok(())
}

/// The end-of-run lines on standard output.
fn report(
    info: &RunInfo,
    flow: &FlowSolver,
    bodies: &[RigidBody],
    progress: &Progress,
    particles: &[Value],
) {
    let sc = &info.sc;
    let steps = flow.steps;
    let (wall, setup) = (progress.wall(), progress.setup());
    let times = &progress.times;
    println!(
        "{} steps, t = {:.4e} s, {wall:.1} s ({:.3} s/step): potential {:.1} s, forces {:.1} s, Stokes {:.1} s, advection {:.1} s, DLM {:.1} s, output {:.1} s",
        steps,
        flow.time,
        if steps > 0 { (wall - setup) / steps as f64 } else { 0.0 },
        times.potential,
        times.forces,
        times.stokes,
        times.advection,
        times.dlm,
        times.output
    );
    for (i, b) in bodies.iter().enumerate() {
        let s0 = sc.particles[i].center;
        println!(
            "particle {i}: ({:.4e}, {:.4e}, {:.4e}) -> ({:.4e}, {:.4e}, {:.4e}) m, {}",
            s0[0],
            s0[1],
            s0[2],
            b.center[0],
            b.center[1],
            b.center[2],
            particles[i]["fate"].as_str().unwrap_or("")
        );
    }
    if !sc.electrodes.is_empty() {
        let (e0, _, g) = crate::params::groups(sc);
        for p in &g {
            println!(
                "particle {}: beta = {:+.4}, U* = {:.3e} m/s, Re = {:.3e}, P1 = {:.3e}, P2 = {:.3e}, P3 = {:.3e}, P4 = {:.3e}, PE = {:.3e} (E0 = {:.3e} V/m)",
                p.id, p.beta, p.u_star, p.re, p.p1, p.p2, p.p3, p.p4, p.pe, e0
            );
        }
    }
    let m = &progress.mst;
    if m.unresolved_steps > 0 {
        println!(
            "warning: in {} step(s) a particle's surface came within {:.2} (fine) cells of an \
             electrode edge, a wall or another particle (checked against body-fitted references \
             from {MST_RESOLVED_CELLS}): the MST force there is outside the validated range \
             (docs/VALIDATION.md, forces near walls and electrode edges); refine the mesh or \
             compare with the PD run",
            m.unresolved_steps, m.min_clearance_cells
        );
    }
    println!(
        "closest approach {:.3e} m (barrier range {:.3e} m), hard contacts {}; wrote {}",
        progress.min_gap,
        flow.barrier().range,
        progress.hard_contacts,
        info.out.display()
    );
}

fn force_name(f: ForceModel) -> &'static str {
    match f {
        ForceModel::Mst => "mst",
        ForceModel::Pd => "pd",
        ForceModel::None => "none",
    }
}

fn force_model(name: &str) -> Option<ForceModel> {
    [ForceModel::Mst, ForceModel::Pd, ForceModel::None]
        .into_iter()
        .find(|&f| force_name(f) == name)
}

/// Velocity and pressure for ParaView (pressure from the P1 vertices, linear along edges).
pub fn write_flow_vtu(path: &Path, flow: &FlowSolver) -> std::io::Result<()> {
    let mesh = &flow.mesh;
    let pts = mesh.p2_points();
    let tets = mesh.all_tets();
    let vel: Vec<[f64; 3]> = (0..mesh.n_p2())
        .map(|n| [flow.u[0][n], flow.u[1][n], flow.u[2][n]])
        .collect();
    let p2 = pressure_on_p2(mesh, &flow.p);
    write_vtu(
        path,
        &pts,
        &tets,
        &[
            PointData::Vector("velocity [m/s]", &vel),
            PointData::Scalar("pressure [Pa]", &p2),
        ],
        &[],
    )
}

/// P1 pressure at the P2 nodes: vertices carry their value, each edge midpoint the mean of
/// its edge's two vertices (exactly the linear interpolant on every tetrahedron).
pub fn pressure_on_p2(mesh: &crate::mesh::Mesh, p: &[f64]) -> Vec<f64> {
    const EDGES: [[usize; 2]; 6] = [[0, 1], [1, 2], [0, 2], [0, 3], [1, 3], [2, 3]];
    let mut out = vec![0.0; mesh.n_p2()];
    let p1 = |n: usize| {
        let q = mesh.p2_coords(n);
        p[mesh.p1_index([q[0] / 2, q[1] / 2, q[2] / 2])]
    };
    for t in mesh.all_tets() {
        for l in 0..4 {
            out[t[l]] = p1(t[l]);
        }
        for (e, [a, b]) in EDGES.iter().enumerate() {
            out[t[4 + e]] = 0.5 * (p1(t[*a]) + p1(t[*b]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fates_name_an_edge_the_centre_rest_or_motion() {
        let sc = Scenario::from_toml_str(include_str!("../scenarios/cage.toml")).unwrap();
        let (range, scale) = (3e-5, 1e-3);
        let mut b = RigidBody::new([0.5e-3, 0.25e-3, 0.5e-3], 0.05e-3, 1000.0);
        assert_eq!(fate(&sc, &b, range, scale), "at the centre (xz)");
        // fig. 11's pair: at rest side by side, 0.108 mm from the centre
        b.center = [0.6077e-3, 0.25e-3, 0.5e-3];
        b.radius = 0.1e-3;
        assert_eq!(
            fate(&sc, &b, range, scale),
            "at rest, 1.08e-4 m from the centre (xz)"
        );
        b.velocity = [1e-4, 0.0, 0.0];
        assert_eq!(fate(&sc, &b, range, scale), "still moving");
        // A symmetric pair creeping towards the centre at 0.6 % of U* (fig. 7a at 0.5 s): the
        // scale is U*, not the pair's own (equal) speed.
        let mut pair = [b.clone(), b.clone()];
        for (p, x) in pair.iter_mut().zip([0.4423e-3, 0.5577e-3]) {
            p.center = [x, 0.25e-3, 0.5014e-3];
            p.radius = 0.05e-3;
            p.velocity = [0.0, 0.0, -6.3e-6];
        }
        let groups = crate::params::groups(&sc).2;
        let u_star = groups[0].u_star;
        assert!(u_star > 1e-4, "{u_star}");
        assert_eq!(speed_scale(&groups, &pair), u_star);
        assert_eq!(
            fate(&sc, &pair[0], range, speed_scale(&groups, &pair)),
            "at the centre (xz)"
        );
        // Without the U* scale it would be "still moving".
        assert_eq!(fate(&sc, &pair[0], range, 6.3e-6), "still moving");
        // against wall x- at the upper edge (z = 0.75 mm) of the electrode there
        b.center = [0.1e-3 + 1e-5, 0.25e-3, 0.749e-3];
        let f = fate(&sc, &b, range, scale);
        assert!(
            f.starts_with("at wall x-, electrodes[0] upper z edge"),
            "{f}"
        );
    }
}
