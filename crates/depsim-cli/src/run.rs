//! `depsim run`: the command-line loop over [`Simulation::step`] (`depsim::simulation`: the
//! solvers, the staged step, the checkpointed state), with the output folder, checkpoints,
//! progress and Ctrl-C.
//!
//! Output folder: `trajectories.csv` (rewritten whole at every output interval, so it is
//! always complete), `flow_NNNNNN.vtu` snapshots with `flow.pvd`, `checkpoint.bin` (every
//! `output.checkpoint_every` steps, at the end and when interrupted) and `summary.json` (the
//! scenario, timings per phase, iteration counts, the final state and fate of every particle,
//! the closest approach, the status: running, completed, interrupted, or failed with the step,
//! phase, iterations, residual and message). Every file is written whole (temporary file,
//! then rename), so whatever stops a run leaves each of them complete.
//!
//! Ctrl-C (SIGINT, also SIGTERM and SIGHUP) finishes the step, writes the checkpoint,
//! trajectories.csv and summary.json ("interrupted") and exits with status 130; `depsim run --resume DIR` continues to the end.
//! The continuation is the uninterrupted run bit for bit: the checkpoint ([`depsim::checkpoint`])
//! holds the simulation's state ([`Simulation::save_state`]) and the run's record (the csv
//! text, the snapshots written, the statistics, the wall time of the earlier sessions).

use crate::app::{check_out_dir, load_scenario_text, lock_out_dir, write_whole, AppError};
use depsim::checkpoint::{self, Checkpoint, Header};
use depsim::fate::Fate;
use depsim::linalg::vec3::{norm, sub};
use depsim::output::vtu::write_pvd;
use depsim::particles::{RigidBody, Wrench};
use depsim::scenario::{ForceModel, Scenario};
use depsim::simulation::{
    Iterations, RunTimes, SetupError, Simulation, StepError, MST_RESOLVED_CELLS,
};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

pub use depsim::scenario::DEFAULT_RUN_SCENARIO;

/// Options of `depsim run`.
pub struct RunArgs {
    pub scenario: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub force: Option<ForceModel>,
    pub overwrite: bool,
    /// No progress bar (tests, logs).
    pub quiet: bool,
    /// More than `limits::MAX_STEPS` steps allowed.
    pub allow_long: bool,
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
            allow_long: false,
            resume: None,
            stop_after_step: None,
            fail_at_step: None,
            fail_output_at_step: None,
            silent: false,
        }
    }
}

/// Set by Ctrl-C (SIGINT), SIGTERM (a batch system's time limit, `kill`) or SIGHUP; the loop
/// stops after the step it is in.
pub(crate) static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// The handler of [`INTERRUPTED`]: the first signal asks the run to stop after its step, a
/// second exits at once.
pub(crate) fn install_interrupt_handler() {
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

/// What a run is: its scenario (with `--force` applied), the scenario's text and name, the
/// output folder, the number of steps.
pub(crate) struct RunInfo {
    pub(crate) sc: Scenario,
    pub(crate) text: String,
    pub(crate) name: String,
    pub(crate) out: PathBuf,
    pub(crate) n_steps: usize,
}

impl RunInfo {
    pub(crate) fn new(sc: Scenario, text: String, name: String, out: PathBuf) -> RunInfo {
        let n_steps = sc.time.n_steps();
        RunInfo {
            sc,
            text,
            name,
            out,
            n_steps,
        }
    }

    /// The header of a checkpoint of the state after `step` steps; `run` is the run's record.
    pub(crate) fn header(&self, step: usize, run: Value) -> Header {
        Header {
            version: env!("CARGO_PKG_VERSION").to_string(),
            scenario_toml: self.text.clone(),
            scenario_name: self.name.clone(),
            force: self.sc.solver.force.name().to_string(),
            step,
            n_steps: self.n_steps,
            run,
            arrays: Vec::new(),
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
pub(crate) fn resumed(
    dir: &Path,
    scenario: Option<&Path>,
) -> Result<(RunInfo, Checkpoint), AppError> {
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

/// What the loop accumulates besides the simulation: the output so far, the sessions' wall
/// time. A checkpoint holds all of it with the simulation's state (`SavedRun`, the arrays of
/// [`Simulation::save_state`] and "pvd_times").
struct Progress {
    /// Steps done.
    step: usize,
    csv: String,
    pvd: Vec<(f64, String)>,
    /// Steps at which the run was resumed, and the last checkpoint's step.
    resumed_at: Vec<usize>,
    checkpoint_step: Option<usize>,
    /// Wall and set-up seconds of the earlier sessions, and this session's.
    earlier_wall: f64,
    earlier_setup: f64,
    session_start: Instant,
    session_setup: f64,
}

/// trajectories.csv's columns.
pub(crate) const TRAJECTORIES_HEADER: &str = "t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz\n";

/// trajectories.csv's rows at time `t`: one per particle in the box, named by its scenario
/// index `ids[k]`, with the applied force `f[k]` (a run's on ranks too).
pub(crate) fn push_trajectory_rows(
    csv: &mut String,
    t: f64,
    bodies: &[RigidBody],
    ids: &[usize],
    f: &[Wrench],
) {
    for (k, (b, &i)) in bodies.iter().zip(ids).enumerate() {
        let _ = writeln!(
            csv,
            "{t:.9e},{i},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
            b.center[0], b.center[1], b.center[2], b.velocity[0], b.velocity[1], b.velocity[2],
            b.omega[0], b.omega[1], b.omega[2], f[k].0[0], f[k].0[1], f[k].0[2]
        );
    }
}

/// The integer and text part of [`Progress`] in a checkpoint header.
/// A run on MPI ranks (`mpi_run`) writes the same record, its own totals added under other
/// keys, which this one ignores.
#[derive(Serialize, Deserialize)]
pub(crate) struct SavedRun {
    pub(crate) csv: String,
    pub(crate) pvd_files: Vec<String>,
    pub(crate) times: RunTimes,
    pub(crate) iterations: Iterations,
    pub(crate) hard_contacts: usize,
    pub(crate) resumed_at: Vec<usize>,
    pub(crate) wall_seconds: f64,
    pub(crate) setup_seconds: f64,
}

impl Progress {
    /// A new run: the csv header and the initial rows.
    fn new(session_start: Instant, bodies: &[RigidBody]) -> Progress {
        let mut p = Progress {
            step: 0,
            csv: String::from(TRAJECTORIES_HEADER),
            pvd: Vec::new(),
            resumed_at: Vec::new(),
            checkpoint_step: None,
            earlier_wall: 0.0,
            earlier_setup: 0.0,
            session_start,
            session_setup: 0.0,
        };
        let ids: Vec<usize> = (0..bodies.len()).collect();
        p.push_rows(0.0, bodies, &ids, &vec![([0.0; 3], [0.0; 3]); bodies.len()]);
        p
    }

    /// One row per particle in the box, named by its scenario index (a particle that left
    /// through an outlet has no rows after it left).
    fn push_rows(&mut self, t: f64, bodies: &[RigidBody], ids: &[usize], f: &[Wrench]) {
        push_trajectory_rows(&mut self.csv, t, bodies, ids, f);
    }

    /// Wall and set-up seconds of the whole run so far.
    fn wall(&self) -> f64 {
        self.earlier_wall + self.session_start.elapsed().as_secs_f64()
    }

    fn setup(&self) -> f64 {
        self.earlier_setup + self.session_setup
    }

    /// Writes the checkpoint of the state after `self.step` steps.
    fn save(&mut self, info: &RunInfo, sim: &Simulation) -> std::io::Result<()> {
        let st = sim.statistics();
        let saved = SavedRun {
            csv: self.csv.clone(),
            pvd_files: self.pvd.iter().map(|(_, f)| f.clone()).collect(),
            times: st.times,
            iterations: st.iterations,
            hard_contacts: st.hard_contacts,
            resumed_at: self.resumed_at.clone(),
            wall_seconds: self.wall(),
            setup_seconds: self.setup(),
        };
        let mut c = Checkpoint::new(
            info.header(self.step, serde_json::to_value(saved).expect("serialise")),
        );
        sim.save_state(&mut c);
        c.push("pvd_times", self.pvd.iter().map(|(t, _)| *t).collect());
        write_whole(&info.out.join(checkpoint::FILE), &c.to_bytes())?;
        self.checkpoint_step = Some(self.step);
        Ok(())
    }

    /// The progress checkpoint `c` records, its statistics put into `sim` (restored from
    /// the same checkpoint by [`Simulation::resume`]).
    fn restore(
        c: &Checkpoint,
        session_start: Instant,
        sim: &mut Simulation,
    ) -> Result<Progress, String> {
        let saved: SavedRun = serde_json::from_value(c.header.run.clone())
            .map_err(|e| format!("the run record does not parse: {e}"))?;
        let times = c.array("pvd_times", Some(saved.pvd_files.len()))?;
        let stats = sim.statistics_mut();
        stats.times = saved.times;
        stats.iterations = saved.iterations;
        stats.hard_contacts = saved.hard_contacts;
        let mut resumed_at = saved.resumed_at;
        resumed_at.push(c.header.step);
        Ok(Progress {
            step: c.header.step,
            csv: saved.csv,
            pvd: times.iter().copied().zip(saved.pvd_files).collect(),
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

/// How a run stands, with what a user needs to continue or to see why it stopped.
enum Status {
    Running,
    Completed,
    Interrupted(Interrupted),
    Failed(Failed),
}

/// Where an interrupted run stopped and how to continue it.
#[derive(Serialize)]
struct Interrupted {
    step: usize,
    time: f64,
    resume: String,
}

/// The step that failed, why, and the last checkpoint.
#[derive(Serialize)]
struct Failed {
    step: usize,
    time: f64,
    #[serde(flatten)]
    error: StepError,
    last_checkpoint_step: Option<usize>,
}

impl Status {
    fn name(&self) -> &'static str {
        match self {
            Status::Running => "running",
            Status::Completed => "completed",
            Status::Interrupted(_) => "interrupted",
            Status::Failed(_) => "failed",
        }
    }
}

/// summary.json.
#[derive(Serialize)]
struct Summary<'a> {
    /// "running", "completed", "interrupted", "failed"; the last two with their details under
    /// the key of the same name.
    status: &'static str,
    #[serde(skip_serializing_if = "Option::is_none")]
    interrupted: Option<&'a Interrupted>,
    #[serde(skip_serializing_if = "Option::is_none")]
    failed: Option<&'a Failed>,
    scenario: &'a Scenario,
    groups: SummaryGroups,
    steps: usize,
    steps_of_run: usize,
    time: f64,
    seconds: SummarySeconds,
    iterations: Iterations,
    field: FieldSummary,
    /// Real fields only: the torque of a concentric sphere in a real field is discretisation
    /// error, not applied; an AC run applies the (electrorotation) torque.
    #[serde(skip_serializing_if = "Option::is_none")]
    mst_torque_not_applied: Option<TorqueNotApplied>,
    mst_resolution: MstResolution,
    collision_barrier: BarrierSummary,
    checkpoint: CheckpointSummary,
    #[serde(skip_serializing_if = "Option::is_none")]
    inflow: Option<InflowSummary>,
    #[serde(skip_serializing_if = "Option::is_none")]
    injections: Option<InjectionSummary>,
    resumed_at_steps: &'a [usize],
    /// Per population (where any particle has a `population`): held at electrodes, left
    /// through the outlet, in the channel.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    populations: Vec<depsim::fate::PopulationTally>,
    particles: Vec<ParticleSummary>,
}

#[derive(Serialize)]
struct SummaryGroups {
    #[serde(rename = "E0")]
    e0: f64,
    #[serde(rename = "L")]
    l: f64,
    particles: Vec<depsim::params::Groups>,
}

#[derive(Serialize)]
struct SummarySeconds {
    total: f64,
    setup: f64,
    per_step: f64,
    phases: RunTimes,
}

/// The field a run's particles feel: its frequency, whether the potential is the complex (AC)
/// one, and whether the electric torque is applied (AC: the point dipole's always, the
/// Maxwell stress's where the electrodes' phases differ, so that the field turns or travels).
#[derive(Serialize)]
struct FieldSummary {
    frequency_hz: f64,
    complex: bool,
    torque_applied: bool,
}

#[derive(Serialize)]
struct TorqueNotApplied {
    max_ratio_to_force_times_radius: f64,
}

#[derive(Serialize)]
struct MstResolution {
    min_clearance_cells: Option<f64>,
    resolved_above_cells: f64,
    unresolved_steps: usize,
}

#[derive(Serialize)]
struct BarrierSummary {
    range_m: f64,
    factor: f64,
    closest_approach_m: f64,
    hard_contacts: usize,
}

/// A through-flow: inlet, outlet, mean and centreline velocity, flow rate, the channel's
/// Reynolds number `rho U_mean D_h / eta` (D_h = 4 area / perimeter, the hydraulic diameter)
/// and the flux balance of the final velocity (inlet in, outlet out, m^3/s).
#[derive(Serialize)]
struct InflowSummary {
    inlet: &'static str,
    outlet: &'static str,
    mean_velocity: f64,
    centreline_velocity: f64,
    flow_rate: f64,
    hydraulic_diameter: f64,
    reynolds: f64,
    inlet_flux: f64,
    outlet_flux: f64,
}

/// The summary's `inflow` of the scenario's through-flow and the flow's final velocity.
fn inflow_summary(sc: &Scenario, flow: &depsim::flow::FlowSolver) -> Option<InflowSummary> {
    let i = sc.inflow?;
    let profile = i.profile(sc.domain.size);
    let w = i.section(sc.domain.size);
    let d_h = 4.0 * w[0] * w[1] / (2.0 * (w[0] + w[1]));
    Some(InflowSummary {
        inlet: i.wall.name(),
        outlet: i.outlet().name(),
        mean_velocity: i.mean_velocity,
        centreline_velocity: profile.velocity([0.5 * w[0], 0.5 * w[1]]),
        flow_rate: profile.flow_rate(),
        hydraulic_diameter: d_h,
        reynolds: sc.fluid.density * i.mean_velocity * d_h / sc.fluid.viscosity,
        inlet_flux: -flow.wall_flux(i.wall),
        outlet_flux: flow.wall_flux(i.outlet()),
    })
}

/// `[[injections]]`: the particles that entered (their ids follow the scenario's particles),
/// those still to come, and the steps in which an entry waited because another particle
/// took its place (a warning: the stream is denser than the channel carries it away).
#[derive(Serialize)]
struct InjectionSummary {
    entered: usize,
    pending: usize,
    waited_steps: usize,
}

#[derive(Serialize)]
struct CheckpointSummary {
    file: &'static str,
    step: Option<usize>,
    every: usize,
    resume: String,
}

/// One particle's line of the summary: where it started and is, and its fate in words and
/// as a typed value.
#[derive(Serialize)]
struct ParticleSummary {
    id: usize,
    /// `[[particles]] population` ("" when not given).
    population: String,
    /// When it entered through `[[injections]]` (s; none for the scenario's own particles).
    #[serde(skip_serializing_if = "Option::is_none")]
    entered_at: Option<f64>,
    start: [f64; 3],
    center: [f64; 3],
    velocity: [f64; 3],
    omega: [f64; 3],
    distance_travelled: f64,
    fate: String,
    fate_detail: Fate,
    /// Re K and Im K of the Clausius-Mossotti factor at the scenario frequency (shells
    /// included): Re K > 0 positive DEP (towards high field), < 0 negative; Im K drives the
    /// travelling-wave force and the electrorotation torque.
    cm_re: f64,
    cm_im: f64,
    /// "positive", "negative" or "none" (Re K = 0: at the crossover).
    dep: &'static str,
}

/// Re K and Im K of particle `p` at the scenario frequency.
fn cm_of(sc: &Scenario, p: &depsim::scenario::Particle) -> (f64, f64) {
    let k = depsim::forces::ForceParticle::of_particle(p, sc);
    (k.beta, k.beta_im)
}

/// "positive", "negative" or "none" for Re K.
fn dep_sign(re: f64) -> &'static str {
    if re > 0.0 {
        "positive"
    } else if re < 0.0 {
        "negative"
    } else {
        "none"
    }
}

/// The tally of each population, none when no particle has a population; at rest as the
/// fates call it ([`depsim::fate::at_rest`] against [`Simulation::rest_speed_scale`]).
fn populations(
    sim: &Simulation,
    particles: &[ParticleSummary],
) -> Vec<depsim::fate::PopulationTally> {
    if particles.iter().all(|p| p.population.is_empty()) {
        return Vec::new();
    }
    let scale = sim.rest_speed_scale();
    depsim::fate::tally(particles.iter().map(|p| {
        (
            p.population.as_str(),
            &p.fate_detail,
            depsim::fate::at_rest(p.velocity, scale),
        )
    }))
}

/// Writes summary.json; returns each particle's entry.
fn write_summary(
    info: &RunInfo,
    sim: &Simulation,
    progress: &Progress,
    status: &Status,
) -> std::io::Result<Vec<ParticleSummary>> {
    let sc = &info.sc;
    let (flow, st) = (sim.flow(), sim.statistics());
    let (e0, l, groups) = depsim::params::groups(sc);
    let ac = !sc.electrodes.is_empty() && depsim::electrostatics::needs_complex(sc);
    // The PD torque is applied in every AC run (zero without phases); the MST torque where
    // the phases differ (`simulation`).
    let torque_applied = ac
        && (sc.solver.force == depsim::scenario::ForceModel::Pd
            || depsim::electrostatics::phases_differ(sc));
    let particles: Vec<ParticleSummary> = sim
        .final_states()
        .into_iter()
        .enumerate()
        .map(|(i, (b, fate))| {
            let spec = sim.particle_spec(i);
            let (cm_re, cm_im) = cm_of(sc, spec);
            ParticleSummary {
                id: i,
                population: spec.population.clone(),
                entered_at: i
                    .checked_sub(sc.particles.len())
                    .and_then(|k| sim.entered().get(k))
                    .map(|e| e.2),
                start: spec.center,
                center: b.center,
                velocity: b.velocity,
                omega: b.omega,
                distance_travelled: norm(sub(b.center, spec.center)),
                fate: fate.to_string(),
                fate_detail: fate,
                cm_re,
                cm_im,
                dep: dep_sign(cm_re),
            }
        })
        .collect();
    let steps = flow.steps;
    let (wall, setup) = (progress.wall(), progress.setup());
    let summary = Summary {
        status: status.name(),
        interrupted: match status {
            Status::Interrupted(i) => Some(i),
            _ => None,
        },
        failed: match status {
            Status::Failed(f) => Some(f),
            _ => None,
        },
        scenario: sc,
        groups: SummaryGroups {
            e0,
            l,
            particles: groups,
        },
        steps,
        steps_of_run: info.n_steps,
        time: sim.time(),
        seconds: SummarySeconds {
            total: wall,
            setup,
            per_step: if steps > 0 {
                (wall - setup) / steps as f64
            } else {
                0.0
            },
            phases: st.times,
        },
        iterations: st.iterations,
        field: FieldSummary {
            frequency_hz: sc.field.frequency,
            complex: ac,
            torque_applied,
        },
        mst_torque_not_applied: (!torque_applied).then_some(TorqueNotApplied {
            max_ratio_to_force_times_radius: st.mst.spurious_torque,
        }),
        mst_resolution: MstResolution {
            min_clearance_cells: Some(st.mst.min_clearance_cells).filter(|c| c.is_finite()),
            resolved_above_cells: MST_RESOLVED_CELLS,
            unresolved_steps: st.mst.unresolved_steps,
        },
        collision_barrier: BarrierSummary {
            range_m: flow.barrier().range,
            factor: flow.barrier().factor,
            closest_approach_m: st.min_gap,
            hard_contacts: st.hard_contacts,
        },
        checkpoint: CheckpointSummary {
            file: checkpoint::FILE,
            step: progress.checkpoint_step,
            every: sc.output.checkpoint_every,
            resume: info.resume_command(),
        },
        inflow: inflow_summary(sc, flow),
        injections: (!sc.injections.is_empty()).then(|| InjectionSummary {
            entered: sim.entered().len(),
            pending: sc.injections.iter().map(|j| j.count).sum::<usize>() - sim.entered().len(),
            waited_steps: sim.injection_waits(),
        }),
        resumed_at_steps: &progress.resumed_at,
        populations: populations(sim, &particles),
        particles,
    };
    write_whole(
        &info.out.join("summary.json"),
        serde_json::to_string_pretty(&summary)
            .expect("serialise")
            .as_bytes(),
    )?;
    Ok(summary.particles)
}

/// `depsim run`, and `depsim run --resume DIR`.
pub fn run(args: &RunArgs) -> Result<(), AppError> {
    // On one of the pool's threads: parallel loops started from outside the pool go through
    // rayon's global job queue, which allocates on the way (22-25 times a step measured at
    // 16^3 cells; crates/depsim-cli/tests/no_alloc.rs); started from inside they do not.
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
    // What cannot give a right answer is refused before any set-up (exit 2).
    let refused = |r: depsim::limits::Refusal| AppError::input(r.message);
    depsim::limits::check_steps(sc, args.allow_long).map_err(refused)?;
    let limit_warnings = depsim::limits::check_run(sc).map_err(refused)?;
    for w in sc.warnings().into_iter().chain(limit_warnings) {
        eprintln!("warning: {w}");
    }
    if args.fail_at_step.is_some() && sc.solver.force != ForceModel::Mst {
        return Err(AppError::input(
            "--fail-at-step makes the potential solve fail: it needs force = \"mst\"",
        ));
    }
    let setup_err = |e: SetupError| match e {
        SetupError::Input(m) => AppError::input(m),
        SetupError::Failed(m) => AppError::failed(m),
    };
    let (mut sim, mut progress) = match &saved {
        Some(c) => {
            let refuse =
                |m: String| AppError::input(format!("--resume {}: {m}", info.out.display()));
            let mut sim = Simulation::resume(sc, c).map_err(|e| match e {
                SetupError::Input(m) => refuse(m),
                other => setup_err(other),
            })?;
            let progress = Progress::restore(c, t_start, &mut sim).map_err(refuse)?;
            (sim, progress)
        }
        None => {
            let sim = Simulation::new(sc).map_err(setup_err)?;
            let progress = Progress::new(t_start, sim.particles());
            (sim, progress)
        }
    };
    progress.session_setup = t_start.elapsed().as_secs_f64();
    // The checkpoint is read: let its file go (it is held open while its arrays may be read,
    // and the run's next checkpoint renames over it).
    let resumed_run = saved.is_some();
    drop(saved);
    let out = &info.out;
    let io = |e: std::io::Error| AppError::failed(format!("writing to {}: {e}", out.display()));
    let _lock = lock_out_dir(out, (!resumed_run).then_some(args.overwrite))?;
    install_interrupt_handler();
    if !resumed_run {
        // What an earlier run left in an --overwrite folder is not this run's: its checkpoint
        // would be resumed, its snapshots would join this run's series in ParaView.
        remove_run_files(out).map_err(io)?;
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
        sim.particles().len(),
        sc.solver.force.name(),
        n_steps,
        sc.time.dt
    );
    if resumed_run {
        say!(
            "resuming {} after step {} (t = {:.4e} s)",
            out.display(),
            progress.step,
            sim.time()
        );
    }
    say!(
        "set-up {:.2} s; collision barrier range {:.3e} m ({} cell)",
        progress.session_setup,
        sim.flow().barrier().range,
        sim.flow().params().barrier_cells
    );
    write_summary(&info, &sim, &progress, &Status::Running).map_err(io)?;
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
            sim.fail_next_potential_solve();
        }
        if let Err(e) = sim.step() {
            break Outcome::Failed(step, e);
        }
        progress.step = step;
        let t_out = Instant::now();
        progress.push_rows(
            sim.time(),
            sim.particles(),
            sim.particle_ids(),
            sim.applied(),
        );
        // An output error (a full disk, a folder removed) stops the run like a failed solve:
        // the files written before stay whole, the summary says what failed, if it can.
        let written = (|| -> std::io::Result<()> {
            if args.fail_output_at_step == Some(step) {
                return Err(std::io::Error::other("injected output failure (test)"));
            }
            if step % every == 0 || step == n_steps {
                write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes())?;
                let name = format!("flow_{step:06}.vtu");
                sim.flow().write_vtu(&out.join(&name))?;
                progress.pvd.push((sim.time(), name));
                write_pvd(&out.join("flow.pvd"), &progress.pvd)?;
            }
            let ck = sc.output.checkpoint_every;
            if ck > 0 && step % ck == 0 && step < n_steps {
                progress.save(&info, &sim)?;
                write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes())?;
                write_summary(&info, &sim, &progress, &Status::Running)?;
            }
            Ok(())
        })();
        sim.statistics_mut().times.output += t_out.elapsed().as_secs_f64();
        if let Err(e) = written {
            break Outcome::Failed(
                step,
                StepError::other("output", format!("writing into {}: {e}", out.display())),
            );
        }
        bar.set_message(format!("{:.4e} s", sim.time()));
        bar.set_position(step as u64);
    };
    bar.finish_and_clear();

    // The end: a checkpoint unless a step failed half-way (the last one stays), the
    // trajectories, the summary.
    if !matches!(outcome, Outcome::Failed(..)) {
        progress.save(&info, &sim).map_err(io)?;
    }
    // Tried before the summary, reported after it: a failing disk may still take the summary.
    let trajectories = write_whole(&out.join("trajectories.csv"), progress.csv.as_bytes());
    let status = match &outcome {
        Outcome::Completed => Status::Completed,
        Outcome::Interrupted => Status::Interrupted(Interrupted {
            step: progress.step,
            time: sim.time(),
            resume: info.resume_command(),
        }),
        Outcome::Failed(step, e) => Status::Failed(Failed {
            step: *step,
            time: sim.time(),
            error: e.clone(),
            last_checkpoint_step: progress.checkpoint_step,
        }),
    };
    let particles = write_summary(&info, &sim, &progress, &status).map_err(io)?;
    trajectories.map_err(io)?;
    // Pictures from the whole history (a drawing problem is reported, never fatal).
    if let Err(e) = run_pictures(&info, &sim, &progress.csv) {
        eprintln!(
            "warning: the pictures of {} were not drawn: {e}",
            out.display()
        );
    }
    if !args.silent {
        let failed = matches!(outcome, Outcome::Failed(..));
        report(&info, &sim, &progress, &particles, failed);
    }
    match outcome {
        Outcome::Completed => Ok(()),
        Outcome::Interrupted => Err(AppError::interrupted(format!(
            "interrupted after step {} of {} (t = {:.4e} s); checkpoint, trajectories.csv and \
             summary.json written. Continue with: {}",
            progress.step,
            n_steps,
            sim.time(),
            info.resume_command()
        ))),
        Outcome::Failed(step, e) => Err(AppError::failed(format!(
            "step {step} (t = {:.4e} s): {}; the files written so far are complete (summary.json marks the run failed)",
            sim.time(), e.message
        ))),
    }
}

/// The files a run writes, removed from `dir` (the others stay): checkpoint, trajectories,
/// summary, pictures, `flow.pvd` and every `flow_NNNNNN.vtu` (and a run's on MPI ranks,
/// `flow_NNNNNN.pvtu` and `flow_NNNNNN_RRRR.vtu`), and their temporary files.
pub(crate) fn remove_run_files(dir: &Path) -> std::io::Result<()> {
    const NAMES: &[&str] = &[
        checkpoint::FILE,
        "trajectories.csv",
        "summary.json",
        "flow.pvd",
        "trajectory.png",
        "z_t.png",
        "w_t.png",
    ];
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let name = e.file_name().to_string_lossy().into_owned();
        let stem = name.strip_suffix(".tmp").unwrap_or(&name);
        let digits = |n: &str| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit());
        let snapshot = stem.strip_prefix("flow_").is_some_and(|r| {
            r.strip_suffix(".pvtu").is_some_and(digits)
                || r.strip_suffix(".vtu").is_some_and(|n| {
                    digits(n)
                        || n.split_once('_')
                            .is_some_and(|(a, b)| digits(a) && digits(b))
                })
        });
        if (NAMES.contains(&stem) || snapshot) && e.file_type()?.is_file() {
            std::fs::remove_file(e.path())?;
        }
    }
    Ok(())
}

/// trajectory.png (positions over log|E| of the particle-free field), z_t.png, w_t.png.
fn run_pictures(info: &RunInfo, sim: &Simulation, csv: &str) -> std::io::Result<()> {
    let tracks = crate::pictures::parse_trajectories(csv).map_err(std::io::Error::other)?;
    let sc = &info.sc;
    let specs: Vec<depsim::scenario::Particle> = (0..sc.particles.len() + sim.entered().len())
        .map(|i| sim.particle_spec(i).clone())
        .collect();
    let title = if sc.title.is_empty() {
        "depsim run".to_string()
    } else {
        sc.title.clone()
    };
    crate::pictures::trajectory_picture(
        &info.out.join("trajectory.png"),
        sc,
        &specs,
        sim.free_field(),
        &tracks,
        &title,
    )?;
    crate::pictures::zw_pictures(&info.out, &[(String::new(), tracks)], None, &title, None)?;
    Ok(())
}

/// The end-of-run lines on standard output.
fn report(
    info: &RunInfo,
    sim: &Simulation,
    progress: &Progress,
    particles: &[ParticleSummary],
    failed: bool,
) {
    let sc = &info.sc;
    let (flow, st) = (sim.flow(), sim.statistics());
    let steps = flow.steps;
    let (wall, setup) = (progress.wall(), progress.setup());
    let times = &st.times;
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
    for (i, p) in particles.iter().enumerate() {
        let (s0, c) = (p.start, p.center);
        println!(
            "particle {i}: ({:.4e}, {:.4e}, {:.4e}) -> ({:.4e}, {:.4e}, {:.4e}) m, {}",
            s0[0], s0[1], s0[2], c[0], c[1], c[2], p.fate
        );
    }
    if !sc.electrodes.is_empty() {
        let (e0, _, g) = depsim::params::groups(sc);
        for p in &g {
            println!(
                "particle {}: beta = {:+.4}, U* = {:.3e} m/s, Re = {:.3e}, P1 = {:.3e}, P2 = {:.3e}, P3 = {:.3e}, P4 = {:.3e}, PE = {:.3e} (E0 = {:.3e} V/m)",
                p.id, p.beta, p.u_star, p.re, p.p1, p.p2, p.p3, p.p4, p.pe, e0
            );
        }
        if depsim::electrostatics::needs_complex(sc) {
            for (i, p) in particles.iter().enumerate() {
                let w = p.omega;
                println!(
                    "particle {i}: at {:.4e} Hz K = {:+.4} {:+.4} j ({} DEP), spin ({:.3e}, {:.3e}, {:.3e}) rad/s",
                    sc.field.frequency, p.cm_re, p.cm_im, p.dep, w[0], w[1], w[2]
                );
            }
        }
    }
    for t in populations(sim, particles) {
        println!("{t}");
    }
    if sim.injection_waits() > 0 {
        eprintln!(
            "warning: injections waited {} step(s) for their place to clear (a stream denser \
             than the flow carries its particles away); summary.json injections has the counts",
            sim.injection_waits()
        );
    }
    let m = &st.mst;
    if m.unresolved_steps > 0 {
        eprintln!(
            "warning: in {} step(s) a particle's surface came within {:.2} (fine) cells of an \
             electrode edge, a wall or another particle (checked against body-fitted references \
             from {MST_RESOLVED_CELLS}): the MST force there is outside the validated range \
             (docs/VALIDATION.md, forces near walls and electrode edges); refine the mesh or \
             compare with the PD run",
            m.unresolved_steps, m.min_clearance_cells
        );
    }
    println!(
        "closest approach {:.3e} m (barrier range {:.3e} m), hard contacts {}; {} {}",
        st.min_gap,
        flow.barrier().range,
        st.hard_contacts,
        if failed {
            "the run failed (below); what it wrote is complete in"
        } else {
            "wrote"
        },
        info.out.display()
    );
}

fn force_model(name: &str) -> Option<ForceModel> {
    [ForceModel::Mst, ForceModel::Pd, ForceModel::None]
        .into_iter()
        .find(|&f| f.name() == name)
}
