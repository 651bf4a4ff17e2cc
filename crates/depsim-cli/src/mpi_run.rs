//! `depsim run` on MPI ranks (the binary's feature `mpi`, started by `mpirun`): the potential
//! once (`depsim_mpi::potential::PhasorPotential`, the particle-free field as the serial run
//! solves it; of an AC field its real and imaginary parts, two real problems), then the flow
//! step by step (`depsim_mpi::flow`), with the scenario's particles replicated on every rank
//! (`mpi_particles`, `depsim_mpi::particles`; their point-dipole force and torque from the
//! particle-free field on the slabs sampled at the centres, their Maxwell-stress force on
//! the slabs by the scenario's rule, `depsim_mpi::mst`). Outputs:
//! each rank its cells'
//! velocity and pressure as `flow_NNNNNN_RRRR.vtu` every `output.every` steps and at the end,
//! rank 0 the `flow_NNNNNN.pvtu` that joins them, `flow.pvd` over those, `trajectories.csv`
//! (the serial run's rows; its header alone without particles), `summary.json` (what the run
//! did, its iterations, seconds by phase, the particles' fates and, per rank, its nodes, peak
//! memory and bytes sent a step) and `checkpoint.bin` every `output.checkpoint_every` steps and at the end. Progress and the result on rank 0. An
//! error on a rank stops every rank with that rank's line (`distributed::agree`); a signal
//! to a rank (Ctrl-C, SIGTERM) stops every rank after the same step, as the serial run.
//!
//! The checkpoint is the serial run's file (`depsim::checkpoint`, the arrays of
//! `Simulation::save_state` of a PD or force-free run; the particles' "bodies" and
//! "departed" from `mpi_particles`), written into one temporary file by every rank: rank 0
//! the header and the arrays it holds, every rank the rows it owns of the velocity, the
//! pressure and their last change (the next Stokes solve's start) at their places in the
//! serial mesh's numbering (`DistributedFlow::write_owned_state`), then rank 0 renames it; a
//! Maxwell-stress run without particles adds the particle-free potential as its potential
//! ("phi", an AC field's imaginary part "phi_im", each rank its rows), one with particles on
//! the slabs its potential with them ("phi", each rank its rows; the rest of its stage from
//! rank 0), a PD run none (every resume solves it anew, as the serial run's). So
//! `--resume` continues it on any number of ranks, the serial run continues it, and ranks
//! continue a serial checkpoint (of a scenario they run): every rank reads the header and
//! the rows of its own nodes and ghosts (`DistributedFlow::read_local_state`). On the same number of ranks the
//! continuation is the uninterrupted run bit for bit without particles (with particles the
//! velocity block's interval is estimated anew at the resume: to the printed digits); on
//! another, or serially, it differs within the Stokes tolerance (another solve of the same
//! steps).
//!
//! Not on ranks, refused in one line: the hidden failure-injection flags. On one rank these,
//! and `--resume`, go to the serial run.

use crate::app::{self, AppError};
use crate::distributed::{agree, peak_rss, per_rank, write_owned_piece, write_pvtu};
use crate::mpi_particles::{self, RunParticles, TRAJECTORIES_HEADER};
use crate::run::{RunArgs, RunInfo, SavedRun};
use depsim::checkpoint::write_values_at;
use depsim::checkpoint::{self, Checkpoint};
use depsim::electrostatics::PotentialOptions;
use depsim::flow::{pressure_on_p2, FlowParams};
use depsim::output::vtu::{write_pvd, PointData};
use depsim::resources::{
    available_bytes, check_machine_memory, MPI_AC_MST_RUN_BYTES_PER_LOCAL_NODE,
    MPI_MST_RUN_BYTES_PER_LOCAL_NODE, MPI_RUN_BYTES_PER_LOCAL_NODE,
};
use depsim::scenario::{ForceModel, Scenario, StokesChoice};
use depsim::simulation::{Iterations, RunTimes};
use depsim_mpi::field::SlabField;
use depsim_mpi::flow::{DistributedFlow, StatePlaces};
use depsim_mpi::potential::{PhasorPotential, PhiRuns, SlabComm};
use serde_json::json;
use std::path::Path;
use std::sync::atomic::Ordering;
use std::time::Instant;

/// `depsim run` under mpirun: `None` where the serial run serves (one rank with particles or
/// `--resume`), else the distributed run's outcome.
pub fn run(args: &RunArgs) -> Option<Result<(), AppError>> {
    let (rank, size) = crate::distributed::launcher_rank_size();
    if size == 1 && args.resume.is_some() {
        return None;
    }
    let loaded = load(args, size);
    if size == 1 && matches!(loaded, Ok(None)) {
        return None;
    }
    if let Ok(Some(l)) = &loaded {
        if let Some(c) = l
            .resume
            .as_ref()
            .filter(|c| c.header.step >= l.info.n_steps)
        {
            if rank == 0 {
                println!(
                    "{}: the run is complete ({} of {} steps); nothing to resume",
                    l.info.out.display(),
                    c.header.step,
                    l.info.n_steps
                );
            }
            return Some(Ok(()));
        }
    }
    Some(run_on_ranks(args, loaded))
}

/// What a run on ranks is (the scenario with `--force`, its text and name, the output
/// folder, the steps) and for `--resume` the checkpoint it continues.
struct Loaded {
    info: RunInfo,
    resume: Option<Checkpoint>,
}

/// The run, or `None` if its scenario has particles on one rank (the serial run's); what a
/// run on ranks cannot do is refused (the hidden failure-injection flags).
fn load(args: &RunArgs, size: usize) -> Result<Option<Loaded>, AppError> {
    if args.fail_at_step.is_some() || args.fail_output_at_step.is_some() {
        return Err(AppError::input(format!(
            "--fail-at-step and --fail-output-at-step are not available on {size} MPI ranks"
        )));
    }
    let loaded = match &args.resume {
        // Every rank reads the checkpoint (the run's scenario, its step, the whole state).
        Some(dir) => {
            let (info, c) = crate::run::resumed(dir, args.scenario.as_deref())?;
            Loaded {
                info,
                resume: Some(c),
            }
        }
        None => {
            let (mut sc, stem, text) = app::load_scenario_text(
                args.scenario.as_deref(),
                crate::run::DEFAULT_RUN_SCENARIO,
            )?;
            if let Some(f) = args.force {
                sc.solver.force = f;
            }
            let out = args
                .out
                .clone()
                .unwrap_or_else(|| std::path::PathBuf::from(format!("{stem}-run")));
            Loaded {
                info: RunInfo::new(sc, text, stem, out),
                resume: None,
            }
        }
    };
    let particles = loaded.info.sc.particles.len()
        + loaded
            .info
            .sc
            .injections
            .iter()
            .map(|j| j.count)
            .sum::<usize>();
    if particles > 0 && size == 1 {
        return Ok(None);
    }
    Ok(Some(loaded))
}

/// The flow's parameters of a scenario on ranks: the serial run's (density, viscosity, dt, the
/// Stokes and DLM tolerances, the outlet); the Stokes step is always GMRES there.
fn flow_params(sc: &Scenario) -> FlowParams {
    let mut params = FlowParams::new(sc.fluid.density, sc.fluid.viscosity, sc.time.dt);
    params.gravity = sc.gravity;
    params.stokes.rtol = sc.solver.stokes_rtol;
    params.dlm_rtol = sc.solver.dlm_rtol;
    params.stokes.outlet = sc.inflow.map(|i| i.outlet());
    params
}

/// This rank's cells with the velocity and the pressure at their nodes, in global
/// coordinates, as the serial `FlowSolver::write_vtu`.
fn write_piece(flow: &DistributedFlow, path: &Path) -> std::io::Result<()> {
    let s = &flow.stokes;
    let vel: Vec<[f64; 3]> = s
        .slab
        .owned_mesh_nodes()
        .iter()
        .map(|&l| [flow.u[0][l], flow.u[1][l], flow.u[2][l]])
        .collect();
    let p1: Vec<f64> = s
        .slab
        .owned_mesh_p1_nodes()
        .iter()
        .map(|&v| flow.p[v])
        .collect();
    let p2 = pressure_on_p2(&s.slab.owned_mesh(&s.global), &p1);
    write_owned_piece(
        &s.slab,
        &s.global,
        path,
        &[
            PointData::Vector("velocity [m/s]", &vel),
            PointData::Scalar("pressure [Pa]", &p2),
        ],
    )
}

/// The counters of the communicator: bytes of halo exchanges and all-reductions.
fn sent(comm: &SlabComm) -> (u64, u64) {
    (comm.halo_bytes, comm.reduce_bytes)
}

/// What the run did before this session and so far in it, for the checkpoint's record.
struct Record {
    pvd: Vec<(f64, String)>,
    iterations: usize,
    cycles: usize,
    potential_cg: usize,
    times: RunTimes,
    resumed_at: Vec<usize>,
    earlier_wall: f64,
    earlier_setup: f64,
}

impl Record {
    /// A new run's, or the one checkpoint `c` holds (of a run on ranks or a serial one).
    fn of(c: Option<&Checkpoint>) -> Result<Record, String> {
        let Some(c) = c else {
            return Ok(Record {
                pvd: Vec::new(),
                iterations: 0,
                cycles: 0,
                potential_cg: 0,
                times: RunTimes::default(),
                resumed_at: Vec::new(),
                earlier_wall: 0.0,
                earlier_setup: 0.0,
            });
        };
        let saved: SavedRun = serde_json::from_value(c.header.run.clone())
            .map_err(|e| format!("the run record does not parse: {e}"))?;
        let times = c.array("pvd_times", Some(saved.pvd_files.len()))?;
        let mut resumed_at = saved.resumed_at;
        resumed_at.push(c.header.step);
        Ok(Record {
            pvd: times.iter().copied().zip(saved.pvd_files).collect(),
            iterations: saved.iterations.stokes_outer,
            cycles: c.header.run["stokes_gmres_cycles"].as_u64().unwrap_or(0) as usize,
            potential_cg: saved.iterations.potential,
            times: saved.times,
            resumed_at,
            earlier_wall: saved.wall_seconds,
            earlier_setup: saved.setup_seconds,
        })
    }
}

/// What a checkpoint cost on rank 0: bytes, seconds of the gather and of the write.
#[derive(Default)]
struct CheckpointCost {
    step: Option<usize>,
    bytes: u64,
    /// Seconds of every rank writing its rows (from the header's being written to the last
    /// rank's sync), and of the whole checkpoint.
    rows_seconds: f64,
    write_seconds: f64,
    written: usize,
}

/// Writes `checkpoint.bin` of the state after `flow.steps` steps (collective), the serial
/// run's file, without gathering the flow: rank 0 writes the header and the arrays it holds
/// (the time, the particles and its Maxwell-stress stage, the record) into a temporary file
/// with the flow's places left open, every rank its owned rows of the velocity, the pressure
/// and their change into their places (`DistributedFlow::write_owned_state`), and once all
/// have written and synced it rank 0 renames the file over the last one. `record` holds this
/// session's totals; `phi` is this rank's rows of the Maxwell stress's potential: the
/// particle-free one of a run without particles (`DistributedPotential::owned_phi_runs`; an
/// AC field's real and imaginary parts), or the one with the particles on the slabs
/// (`RunParticles::gather`), written at their places as the flow's.
#[allow(clippy::too_many_arguments)]
fn save(
    comm: &mut SlabComm,
    flow: &DistributedFlow,
    l: &Loaded,
    record: &Record,
    session: (f64, f64),
    phi: Option<&[PhiRuns]>,
    particles: Option<&RunParticles>,
    cost: &mut CheckpointCost,
) -> Result<(), AppError> {
    let t = Instant::now();
    let rank = comm.rank_size().0;
    let path = l.info.out.join(checkpoint::FILE);
    let tmp = app::temporary_path(&path);
    let failed =
        |e: std::io::Error| AppError::failed(format!("writing into {}: {e}", l.info.out.display()));
    let (n2, n1) = flow.stokes.slab.global_counts();
    // Where the flow's arrays and the potential's parts go and the file's length (rank 0's,
    // broadcast).
    let mut places = [0.0; 6];
    let parts = ["phi", "phi_im"];
    let held = if rank == 0 {
        let saved = SavedRun {
            csv: particles.map_or(TRAJECTORIES_HEADER.into(), |p| p.csv.clone()),
            pvd_files: record.pvd.iter().map(|(_, f)| f.clone()).collect(),
            times: record.times,
            iterations: Iterations {
                potential: record.potential_cg
                    + particles.map_or(0, |p| p.totals.potential_iterations),
                stokes_outer: record.iterations,
                ..Default::default()
            },
            hard_contacts: particles.map_or(0, |p| p.totals.hard_contacts),
            resumed_at: record.resumed_at.clone(),
            wall_seconds: record.earlier_wall + session.0,
            setup_seconds: record.earlier_setup + session.1,
        };
        let mut run = serde_json::to_value(saved).expect("serialise");
        run["stokes_gmres_cycles"] = json!(record.cycles);
        run["mpi_ranks"] = json!(comm.rank_size().1);
        let mut c = Checkpoint::new(l.info.header(flow.steps, run));
        // The arrays of `Simulation::save_state`.
        c.push("time", vec![flow.time]);
        match particles {
            Some(p) => p.save(&mut c),
            None => c.push("bodies", Vec::new()),
        }
        c.push_elsewhere("u", 3 * n2);
        c.push_elsewhere("p", n1);
        c.push_elsewhere("stokes_change", 3 * n2 + n1);
        // No Chebyshev interval of the serial solver's: a serial resume finds its own.
        c.push("stokes_interval", vec![f64::NAN; 2]);
        // Without particles the Maxwell stress's potential is the particle-free one: the
        // serial run's arrays of it ("phi", an AC one's imaginary part "phi_im"), solved
        // with no particles. A PD run's checkpoint has none, as the serial run's: every
        // resume solves the particle-free potential anew.
        if let Some(phi) = phi {
            for name in &parts[..phi.len()] {
                c.push_elsewhere(name, n2);
            }
            if particles.is_none() {
                c.push("mst_particles", Vec::new());
            }
        }
        // The particle statistics: the Maxwell stress's record and the closest approach
        // (nothing met without particles).
        let stats = particles.map_or(vec![0.0, f64::INFINITY, f64::INFINITY, 0.0], |p| p.stats());
        c.push("stats", stats);
        c.push("pvd_times", record.pvd.iter().map(|(t, _)| *t).collect());
        let place = |name: &str| c.offset(name).map_or(f64::NAN, |o| o as f64);
        places = [
            place("u"),
            place("p"),
            place("stokes_change"),
            0.0,
            place("phi"),
            place("phi_im"),
        ];
        std::fs::File::create(&tmp)
            .and_then(|f| {
                c.write_held(&f)?;
                places[3] = f.metadata()?.len() as f64;
                Ok(())
            })
            .map_err(failed)
    } else {
        Ok(())
    };
    agree(comm, held)?;
    let t_rows = Instant::now();
    comm.broadcast(&mut places);
    let at = StatePlaces {
        u: places[0] as u64,
        p: places[1] as u64,
        change: places[2] as u64,
    };
    let rows = std::fs::OpenOptions::new()
        .write(true)
        .open(&tmp)
        .and_then(|f| {
            flow.write_owned_state(&f, &at)?;
            for (runs, at) in phi.unwrap_or_default().iter().zip(&places[4..]) {
                for (g0, v) in runs {
                    write_values_at(&f, *at as u64 + 8 * *g0 as u64, v)?;
                }
            }
            f.sync_all()
        })
        .map_err(failed);
    agree(comm, rows)?;
    let rows_seconds = t_rows.elapsed().as_secs_f64();
    let renamed = if rank == 0 {
        std::fs::rename(&tmp, &path).map_err(failed)
    } else {
        Ok(())
    };
    agree(comm, renamed)?;
    cost.bytes = places[3] as u64;
    cost.rows_seconds += rows_seconds;
    cost.write_seconds += t.elapsed().as_secs_f64();
    cost.step = Some(flow.steps);
    cost.written += 1;
    Ok(())
}

/// Whether the run fits the memory of every machine (collective): each rank's estimate (its
/// local P2 nodes at [`MPI_RUN_BYTES_PER_LOCAL_NODE`], or [`MPI_MST_RUN_BYTES_PER_LOCAL_NODE`]
/// with the Maxwell stress on the slabs ([`MPI_AC_MST_RUN_BYTES_PER_LOCAL_NODE`] in an AC
/// field)) summed over the ranks sharing a machine, against what that machine has. A decomposition the slabs refuse is left to
/// their set-up's message.
fn machine_memory(sc: &Scenario, comm: &mut SlabComm, slab_mst: bool) -> Result<(), AppError> {
    let (rank, size) = comm.rank_size();
    let Ok(slab) = depsim_mpi::slab::Slab::new(sc.domain.cells, size, rank) else {
        return Ok(());
    };
    let local = slab.local_dims().iter().product::<usize>() as f64;
    let per_node = if slab_mst && depsim::electrostatics::needs_complex(sc) {
        MPI_AC_MST_RUN_BYTES_PER_LOCAL_NODE
    } else if slab_mst {
        MPI_MST_RUN_BYTES_PER_LOCAL_NODE
    } else {
        MPI_RUN_BYTES_PER_LOCAL_NODE
    };
    let need = local * per_node;
    let (sums, ranks) = comm.machine_sum(&[need, local]);
    check_machine_memory(sc, sums[0], ranks, sums[1], available_bytes()).map_err(AppError::input)
}

fn run_on_ranks(args: &RunArgs, loaded: Result<Option<Loaded>, AppError>) -> Result<(), AppError> {
    let t_start = Instant::now();
    let universe =
        mpi::initialize().ok_or_else(|| AppError::failed("MPI: initialisation failed"))?;
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    crate::run::install_interrupt_handler();
    let loaded = loaded.and_then(|l| {
        let l = l.expect("particles refused in load");
        depsim::limits::check_steps(&l.info.sc, args.allow_long)
            .map_err(|r| AppError::input(r.message))?;
        depsim::simulation::check_force_has_field(&l.info.sc).map_err(AppError::input)?;
        let warnings =
            depsim::limits::check_run(&l.info.sc).map_err(|r| AppError::input(r.message))?;
        let record = Record::of(l.resume.as_ref())
            .map_err(|e| AppError::input(format!("--resume {}: {e}", l.info.out.display())))?;
        Ok((l, warnings, record))
    });
    let (mut l, warnings, mut record) = agree(&mut comm, loaded)?;
    let (sc, stem, out) = (&l.info.sc, &l.info.name, &l.info.out);
    let say = |m: String| {
        if rank == 0 && !args.silent {
            println!("{m}");
        }
    };
    if rank == 0 {
        for w in sc.warnings().into_iter().chain(warnings) {
            eprintln!("warning: {w}");
        }
        if sc.solver.stokes != StokesChoice::Gmres {
            eprintln!(
                "warning: solver.stokes = \"{}\": on MPI ranks the Stokes step is GMRES with the block \
                 preconditioner (docs/SCALING.md)",
                sc.solver.stokes.name()
            );
        }
    }
    let checked = if rank == 0 && l.resume.is_none() {
        app::check_out_dir(out, args.overwrite)
    } else {
        Ok(())
    };
    agree(&mut comm, checked)?;
    let has_particles = !(sc.particles.is_empty() && sc.injections.is_empty());
    let slab_mst = has_particles && mpi_particles::mst_on_slabs(sc);
    let fits = machine_memory(sc, &mut comm, slab_mst);
    agree(&mut comm, fits)?;

    // The particle-free potential (the serial run's, and the PD force's field): a real
    // field's, or the real and imaginary parts of an AC one; then the flow. With the Maxwell
    // stress and particles on the slabs it is the stage's (`SlabMst`, `SlabAcMst`); without
    // an electric force there is none, as in the serial run.
    let force = sc.solver.force != ForceModel::None;
    let potential = if !sc.electrodes.is_empty() && force {
        let mut free = sc.clone();
        free.particles.clear();
        let dp =
            PhasorPotential::for_scenario(&free, PotentialOptions::for_scenario(sc), &mut comm)
                .map_err(AppError::input);
        let mut dp = agree(&mut comm, dp)?;
        let info = dp.solve(&mut comm).map_err(AppError::failed);
        let info = agree(&mut comm, info)?;
        // The point dipole's field, each rank on its slab (beside the Maxwell stress on the
        // slabs too); the Maxwell stress without particles writes the potential into its
        // checkpoints, each rank its rows.
        let field = (has_particles && (sc.solver.force == ForceModel::Pd || slab_mst))
            .then(|| SlabField::recover(&dp, &[], &mut comm));
        let phi: Option<Vec<PhiRuns>> = (sc.solver.force == ForceModel::Mst && !has_particles)
            .then(|| dp.parts.iter().map(|p| p.owned_phi_runs()).collect());
        let free = slab_mst.then_some(dp);
        Some((info, phi, field, free))
    } else {
        None
    };
    let (potential, phi, field, free) = match potential {
        Some((i, phi, field, free)) => (Some(i), phi, field, free),
        None => (None, None, None, None),
    };
    let mesh =
        depsim::electrostatics::scenario_mesh(sc).map_err(|e| AppError::input(e.to_string()));
    let mesh = agree(&mut comm, mesh)?;
    let flow = DistributedFlow::new(&mesh, flow_params(sc), &mut comm)
        .map_err(|e| AppError::failed(format!("set-up: {e}")))
        .and_then(|mut f| {
            f.set_wall_motion(&sc.walls);
            if let Some(i) = &sc.inflow {
                f.set_inflow(i, &mut comm).map_err(AppError::failed)?;
            }
            if let Some(c) = &l.resume {
                f.read_local_state(c, c.header.step).map_err(|e| {
                    AppError::input(format!(
                        "--resume {}: {}: {e}",
                        out.display(),
                        checkpoint::FILE
                    ))
                })?;
            }
            Ok(f)
        });
    let mut flow = agree(&mut comm, flow)?;
    let particles = if !has_particles {
        Ok(None)
    } else {
        let resume = l.resume.is_some();
        RunParticles::new(sc, &flow, field, free, resume, &mut comm).and_then(|mut p| {
            if let Some(c) = &l.resume {
                p.restore(c, &mut comm).map_err(|e| {
                    AppError::input(format!(
                        "--resume {}: {}: {e}",
                        out.display(),
                        checkpoint::FILE
                    ))
                })?;
            }
            Ok(Some(p))
        })
    };
    let mut particles = agree(&mut comm, particles)?;
    // The checkpoint is read: let its file go (it is held open while its arrays may be read,
    // and the run's next checkpoint renames over it).
    let resumed_run = l.resume.take().is_some();
    // Rank 0 locks the folder and, for a new run, removes what an earlier run left in an
    // --overwrite folder (its snapshots would join this run's series in ParaView).
    let lock = if rank == 0 {
        let fresh = !resumed_run;
        app::lock_out_dir(out, fresh.then_some(args.overwrite)).and_then(|lock| {
            if fresh {
                crate::run::remove_run_files(out)
                    .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
            }
            Ok(Some(lock))
        })
    } else {
        Ok(None)
    };
    let _lock = agree(&mut comm, lock)?;
    let setup = t_start.elapsed().as_secs_f64();
    let n_steps = l.info.n_steps;
    let every = sc.output.every.max(1);
    let c = sc.domain.cells;
    say(format!(
        "{}: {}x{}x{} cells, {}, {n_steps} steps of {:e} s, on {size} MPI ranks (slabs along {})",
        if sc.title.is_empty() { stem } else { &sc.title },
        c[0],
        c[1],
        c[2],
        match sc.particles.len() {
            0 => "no particles".to_string(),
            1 => "1 particle".to_string(),
            n => format!("{n} particles"),
        },
        sc.time.dt,
        ["x", "y", "z"][flow.stokes.slab.axis]
    ));
    if resumed_run {
        say(format!(
            "resuming {} after step {} (t = {:.4e} s)",
            out.display(),
            flow.steps,
            flow.time
        ));
    }
    if let Some(p) = &potential {
        let its: Vec<String> = p.iter().map(|i| i.iterations.to_string()).collect();
        say(format!(
            "set-up {setup:.2} s; the particle-free potential{}: {} distributed CG iterations to {:.2e}",
            if p.len() == 2 { " (AC: its real and imaginary parts)" } else { "" },
            its.join(" + "),
            p.iter().map(|i| i.residual).fold(0.0, f64::max)
        ));
    } else {
        say(format!("set-up {setup:.2} s"));
    }

    let at_setup = sent(&comm);
    let (mut stokes_s, mut advection_s, mut output_s) = (0.0, 0.0, 0.0);
    let (mut iterations, mut cycles) = (0usize, 0usize);
    let first = flow.steps + 1;
    let mut step_seconds = Vec::with_capacity(n_steps);
    let mut failed = None;
    let mut interrupted = false;
    let mut cost = CheckpointCost::default();
    let ck = sc.output.checkpoint_every;
    let potential_cg = potential
        .as_ref()
        .map(|p| p.iter().map(|i| i.iterations).sum::<usize>());
    record.potential_cg += potential_cg.unwrap_or(0);
    // The record a checkpoint after this session's steps so far holds.
    let so_far = |record: &Record, s: [f64; 3], it: [usize; 2]| Record {
        pvd: record.pvd.clone(),
        iterations: record.iterations + it[0],
        cycles: record.cycles + it[1],
        potential_cg: record.potential_cg,
        times: RunTimes {
            stokes: record.times.stokes + s[0],
            advection: record.times.advection + s[1],
            output: record.times.output + s[2],
            ..record.times
        },
        resumed_at: record.resumed_at.clone(),
        earlier_wall: record.earlier_wall,
        earlier_setup: record.earlier_setup,
    };
    // The checkpoint of the state after the steps so far (collective).
    macro_rules! save_now {
        () => {
            let r = so_far(
                &record,
                [stokes_s, advection_s, output_s],
                [iterations, cycles],
            );
            let session = (t_start.elapsed().as_secs_f64(), setup);
            // The Maxwell stress's potential with the particles on the slabs: each rank its
            // rows, as the particle-free one's.
            let mst_phi = particles.as_mut().and_then(|p| p.gather(&mut comm));
            save(
                &mut comm,
                &flow,
                &l,
                &r,
                session,
                mst_phi.as_deref().or(phi.as_deref()),
                particles.as_ref(),
                &mut cost,
            )?;
        };
    }
    for step in first..=n_steps {
        // A signal on any rank (Ctrl-C, or a batch system's SIGTERM at its time limit) stops
        // every rank before the same step: one all-reduction of a flag a step.
        let signalled = f64::from(u8::from(crate::run::INTERRUPTED.load(Ordering::SeqCst)));
        if args.stop_after_step == Some(step - 1) || comm.max(signalled) > 0.0 {
            interrupted = true;
            break;
        }
        let t = Instant::now();
        let report = match particles.as_mut() {
            Some(p) => p.step(&mut comm, &mut flow).map(|r| (r.stokes, r.seconds)),
            None => flow.step(&mut comm).map(|r| (r.stokes, r.seconds)),
        }
        .map_err(AppError::failed);
        let (stokes_info, seconds) = match agree(&mut comm, report) {
            Ok(r) => r,
            Err(e) => {
                failed = Some((step, e));
                break;
            }
        };
        stokes_s += seconds.stokes;
        advection_s += seconds.advection;
        iterations += stokes_info.iterations;
        cycles += stokes_info.cycles;
        step_seconds.push(t.elapsed().as_secs_f64());
        let t_out = Instant::now();
        if step % every == 0 || step == n_steps {
            if let (Some(p), 0) = (&particles, rank) {
                let written = app::write_whole(&out.join("trajectories.csv"), p.csv.as_bytes())
                    .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())));
                agree(&mut comm, written)?;
            } else if particles.is_some() {
                agree(&mut comm, Ok(()))?;
            }
            let name = format!("flow_{step:06}");
            let written = write_piece(&flow, &out.join(format!("{name}_{rank:04}.vtu")))
                .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())));
            agree(&mut comm, written)?;
            record.pvd.push((flow.time, format!("{name}.pvtu")));
            if rank == 0 {
                let pieces: Vec<String> = (0..size).map(|r| format!("{name}_{r:04}.vtu")).collect();
                let index = write_pvtu(
                    &out.join(format!("{name}.pvtu")),
                    &pieces,
                    &[("velocity [m/s]", 3), ("pressure [Pa]", 1)],
                )
                .and_then(|_| write_pvd(&out.join("flow.pvd"), &record.pvd))
                .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())));
                agree(&mut comm, index)?;
            } else {
                agree(&mut comm, Ok(()))?;
            }
            say(format!(
                "step {step}/{n_steps}  t = {:.4e} s  GMRES {} iterations  {:.3} s a step",
                flow.time,
                stokes_info.iterations,
                step_seconds.iter().sum::<f64>() / step_seconds.len() as f64
            ));
        }
        if ck > 0 && step % ck == 0 && step < n_steps {
            save_now!();
        }
        output_s += t_out.elapsed().as_secs_f64();
    }
    // The end: a checkpoint unless a step failed (the last one stays) or the loop's was of
    // this step.
    if failed.is_none() && cost.step != Some(flow.steps) {
        save_now!();
    }
    let steps = flow.steps - (first - 1);
    let bytes = sent(&comm);
    let per_step = |b: u64, a: u64| {
        if steps > 0 {
            (b - a) as f64 / steps as f64
        } else {
            0.0
        }
    };
    let halo = per_rank(&mut comm, per_step(bytes.0, at_setup.0));
    let reduce = per_rank(&mut comm, per_step(bytes.1, at_setup.1));
    let setup_bytes = per_rank(&mut comm, (at_setup.0 + at_setup.1) as f64);
    let (local, _) = flow.stokes.sizes();
    let owned: usize = flow.stokes.owned_runs().iter().map(|r| r.len()).sum();
    let owned = per_rank(&mut comm, owned as f64);
    let local = per_rank(&mut comm, local as f64);
    let rss = per_rank(&mut comm, peak_rss() as f64);
    let ks = flow.stokes.seconds.clone();
    let kernels = [
        ("operator", ks.operator),
        ("velocity_block", ks.velocity),
        ("pressure_block", ks.pressure),
        ("krylov", ks.krylov),
        ("halo", comm.halo_seconds),
        ("allreduce", comm.reduce_seconds),
    ]
    .map(|(name, v)| (name, per_rank(&mut comm, v)));
    let phases = [
        ("stokes", stokes_s),
        ("advection", advection_s),
        ("output", output_s),
    ]
    .map(|(name, v)| (name, per_rank(&mut comm, v)));
    let (inlet_flux, outlet_flux) = match sc.inflow {
        Some(i) => (
            Some(-flow.wall_flux(i.wall, &mut comm)),
            Some(flow.wall_flux(i.outlet(), &mut comm)),
        ),
        None => (None, None),
    };
    let total = t_start.elapsed().as_secs_f64();
    let axis_name = ["x", "y", "z"][flow.stokes.slab.axis];
    let written = if rank == 0 {
        let status = match &failed {
            None if interrupted => json!("interrupted"),
            None => json!("completed"),
            Some(_) => json!("failed"),
        };
        let ranks: Vec<serde_json::Value> = (0..size)
            .map(|r| {
                json!({
                    "rank": r,
                    "owned_nodes": owned[r] as u64,
                    "local_nodes": local[r] as u64,
                    "peak_rss_bytes": rss[r] as u64,
                    "halo_bytes_per_step": halo[r],
                    "reduce_bytes_per_step": reduce[r],
                    "setup_bytes_sent": setup_bytes[r] as u64,
                    "seconds_by_phase": phases.iter().map(|(n, v)| (n.to_string(), json!(v[r]))).collect::<serde_json::Map<_, _>>(),
                    "stokes_seconds_by_kernel": kernels.iter().map(|(n, v)| (n.to_string(), json!(v[r]))).collect::<serde_json::Map<_, _>>(),
                })
            })
            .collect();
        let summary = json!({
            "status": status,
            "failed": failed.as_ref().map(|(s, _)| json!({"step": s})),
            "scenario": sc,
            "mpi_ranks": size,
            "slab_axis": axis_name,
            "steps": flow.steps,
            "steps_this_session": steps,
            "steps_of_run": n_steps,
            "resumed_at_steps": record.resumed_at,
            "time": flow.time,
            "seconds": {
                "total": total,
                "setup": setup,
                "per_step": if steps > 0 { (total - setup) / steps as f64 } else { 0.0 },
                "phases": {
                    "stokes": phases[0].1[0],
                    "advection": phases[1].1[0],
                    "output": phases[2].1[0],
                },
            },
            "iterations": {
                "stokes_gmres": iterations,
                "stokes_gmres_cycles": cycles,
                "potential_cg": potential_cg,
                "whole_run": {
                    "stokes": record.iterations + iterations,
                    "stokes_gmres_cycles": record.cycles + cycles,
                    "note": "Stokes iterations of every session, a serial session's its outer iterations",
                },
            },
            "inflow": sc.inflow.map(|i| json!({
                "inlet": i.wall.name(),
                "outlet": i.outlet().name(),
                "inlet_flux": inlet_flux,
                "outlet_flux": outlet_flux,
            })),
            "checkpoint": {
                "file": checkpoint::FILE,
                "step": cost.step,
                "every": ck,
                "written_this_session": cost.written,
                "bytes": cost.bytes,
                "rows_seconds": cost.rows_seconds,
                "write_seconds": cost.write_seconds,
                "resume": format!("mpirun -n P depsim run --resume {}", out.display()),
            },
            "ranks": ranks,
            "particles": particles.as_ref().map_or(Vec::new(), |p| p.summary()),
            "injections": particles.as_ref().and_then(|p| p.injections()),
            "particle_steps": particles.as_ref().map(|p| {
                let t = &p.totals;
                json!({
                    "in_box": p.count(),
                    "dlm_iterations": t.dlm_iterations,
                    "closest_approach_m": t.min_gap,
                    "hard_contacts": t.hard_contacts,
                    "replica_spread": t.replica_spread,
                    "seconds": {
                        "dlm": t.dlm_seconds,
                        "forces": t.force_seconds,
                        "potential": t.electric_times.potential,
                        "force_evaluation": t.electric_times.forces,
                    },
                    "mst": (sc.solver.force == ForceModel::Mst).then(|| json!({
                        "stage": p.mst_stage(),
                        "potential_cg": t.potential_iterations,
                        "diagnostics": t.mst,
                    })),
                    "note": "replica_spread: the largest difference of a rank's particle state from rank 0's after a step (0: identical); the Maxwell stress: its stage on the slabs (every rank), its potential's seconds and the force evaluation's inside forces, potential_cg its potential's iterations (CG; GMRES in an AC field) with the patches' coarse corrections",
                })
            }),
            "not_computed": "on MPI ranks: no pictures; the Stokes step is GMRES whatever solver.stokes says",
        });
        app::write_whole(
            &out.join("trajectories.csv"),
            particles
                .as_ref()
                .map_or(TRAJECTORIES_HEADER, |p| p.csv.as_str())
                .as_bytes(),
        )
        .and_then(|_| {
            app::write_whole(
                &out.join("summary.json"),
                serde_json::to_string_pretty(&summary)
                    .expect("JSON of plain values")
                    .as_bytes(),
            )
        })
        .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())))
    } else {
        Ok(())
    };
    agree(&mut comm, written)?;
    if let Some((step, e)) = failed {
        // The failing rank printed its line; every rank exits with its status.
        let _ = step;
        return Err(e);
    }
    if interrupted {
        let m = format!(
            "stopped after step {} of {n_steps} (t = {:.4e} s); checkpoint, trajectories.csv and \
             summary.json written. Continue with: mpirun -n P depsim run --resume {}",
            flow.steps,
            flow.time,
            out.display()
        );
        // Rank 0 says it; every rank exits with the status.
        return Err(AppError::interrupted(if rank == 0 {
            m
        } else {
            String::new()
        }));
    }
    say(format!(
        "{steps} steps in {:.2} s ({:.3} s a step: Stokes {:.3}, advection {:.3}); {iterations} GMRES iterations; \
         peak memory per rank {} MB; bytes sent per rank a step {}",
        total,
        (total - setup) / steps.max(1) as f64,
        phases[0].1[0] / steps.max(1) as f64,
        phases[1].1[0] / steps.max(1) as f64,
        rss.iter().map(|b| format!("{:.0}", b / 1e6)).collect::<Vec<_>>().join(" / "),
        halo.iter()
            .zip(&reduce)
            .map(|(h, r)| format!("{:.0}", h + r))
            .collect::<Vec<_>>()
            .join(" / ")
    ));
    say(format!(
        "wrote {}: summary.json, flow.pvd, {} snapshots of {size} pieces",
        out.display(),
        record.pvd.len()
    ));
    Ok(())
}
