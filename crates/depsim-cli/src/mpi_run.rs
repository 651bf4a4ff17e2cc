//! `depsim run` on MPI ranks (the binary's feature `mpi`, started by `mpirun`) for a scenario
//! without particles: the potential once (`depsim_mpi::potential`, as the serial run solves the
//! particle-free field; none for an AC field), then the flow step by step
//! (`depsim_mpi::flow`). Outputs: each rank its cells' velocity and pressure as
//! `flow_NNNNNN_RRRR.vtu` every `output.every` steps and at the end, rank 0 the
//! `flow_NNNNNN.pvtu` that joins them, `flow.pvd` over those, `trajectories.csv` (its header:
//! no particles) and `summary.json` (what the run did, its iterations, seconds by phase and,
//! per rank, its nodes, peak memory and bytes sent a step). Progress and the result on rank
//! 0. An error on a rank stops every rank with that rank's line (`distributed::agree`).
//!
//! Not on ranks, refused in one line: a scenario with particles (the DLM step and the forces
//! are not distributed), `--resume` (no checkpoints are written on ranks) and the hidden
//! failure-injection flags. On one rank these go to the serial run.

use crate::app::{self, AppError};
use crate::distributed::{agree, peak_rss, per_rank, write_owned_piece, write_pvtu};
use crate::run::RunArgs;
use depsim::electrostatics::{needs_complex, PotentialOptions};
use depsim::flow::{pressure_on_p2, FlowParams};
use depsim::output::vtu::{write_pvd, PointData};
use depsim::scenario::{Scenario, StokesChoice};
use depsim_mpi::flow::DistributedFlow;
use depsim_mpi::potential::{DistributedPotential, SlabComm};
use serde_json::json;
use std::path::Path;
use std::time::Instant;

/// `depsim run` under mpirun: `None` where the serial run serves (one rank with particles or
/// `--resume`), else the distributed run's outcome.
pub fn run(args: &RunArgs) -> Option<Result<(), AppError>> {
    let (_, size) = crate::distributed::launcher_rank_size();
    if size == 1 && args.resume.is_some() {
        return None;
    }
    let loaded = load(args, size);
    if size == 1 && matches!(loaded, Ok(None)) {
        return None;
    }
    Some(run_on_ranks(args, loaded))
}

/// The scenario (with `--force`), its name and the output folder, or `None` if it has
/// particles (the serial run's on one rank; refused on more).
fn load(
    args: &RunArgs,
    size: usize,
) -> Result<Option<(Scenario, String, std::path::PathBuf)>, AppError> {
    if args.resume.is_some() {
        return Err(AppError::input(format!(
            "depsim run --resume on {size} MPI ranks: runs on MPI ranks write no checkpoints yet; \
             resume on one rank"
        )));
    }
    if args.fail_at_step.is_some() || args.fail_output_at_step.is_some() {
        return Err(AppError::input(format!(
            "--fail-at-step and --fail-output-at-step are not available on {size} MPI ranks"
        )));
    }
    let (mut sc, stem, _) =
        app::load_scenario_text(args.scenario.as_deref(), crate::run::DEFAULT_RUN_SCENARIO)?;
    if let Some(f) = args.force {
        sc.solver.force = f;
    }
    let particles = sc.particles.len() + sc.injections.iter().map(|j| j.count).sum::<usize>();
    if particles > 0 {
        if size == 1 {
            return Ok(None);
        }
        return Err(AppError::input(format!(
            "depsim run on {size} MPI ranks: the scenario has {particles} particle{}, and the particles' DLM \
             step and forces are not distributed yet (only scenarios without [[particles]] and [[injections]] \
             run on ranks); run it on one rank",
            if particles == 1 { "" } else { "s" }
        )));
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| std::path::PathBuf::from(format!("{stem}-run")));
    Ok(Some((sc, stem, out)))
}

/// The flow's parameters of a scenario on ranks: the serial run's (density, viscosity, dt, the
/// Stokes tolerance, the outlet); the Stokes step is always GMRES there.
fn flow_params(sc: &Scenario) -> FlowParams {
    let mut params = FlowParams::new(sc.fluid.density, sc.fluid.viscosity, sc.time.dt);
    params.gravity = sc.gravity;
    params.stokes.rtol = sc.solver.stokes_rtol;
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

fn run_on_ranks(
    args: &RunArgs,
    loaded: Result<Option<(Scenario, String, std::path::PathBuf)>, AppError>,
) -> Result<(), AppError> {
    let t_start = Instant::now();
    let universe =
        mpi::initialize().ok_or_else(|| AppError::failed("MPI: initialisation failed"))?;
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let loaded = loaded.and_then(|l| {
        let (sc, stem, out) = l.expect("particles refused in load");
        depsim::limits::check_steps(&sc, args.allow_long)
            .map_err(|r| AppError::input(r.message))?;
        let warnings = depsim::limits::check_run(&sc).map_err(|r| AppError::input(r.message))?;
        Ok((sc, stem, out, warnings))
    });
    let (sc, stem, out, warnings) = agree(&mut comm, loaded)?;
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
    let checked = if rank == 0 {
        app::check_out_dir(&out, args.overwrite)
    } else {
        Ok(())
    };
    agree(&mut comm, checked)?;

    // The potential (a real field: the serial run's particle-free field), then the flow.
    let potential = if !sc.electrodes.is_empty() && !needs_complex(&sc) {
        let dp = DistributedPotential::for_scenario(&sc, PotentialOptions::default(), &mut comm)
            .map_err(AppError::input);
        let mut dp = agree(&mut comm, dp)?;
        let info = dp.solve(&mut comm).map_err(AppError::failed);
        Some(agree(&mut comm, info)?)
    } else {
        None
    };
    let mesh =
        depsim::electrostatics::scenario_mesh(&sc).map_err(|e| AppError::input(e.to_string()));
    let mesh = agree(&mut comm, mesh)?;
    let flow = DistributedFlow::new(&mesh, flow_params(&sc), &mut comm)
        .map_err(|e| AppError::failed(format!("set-up: {e}")))
        .and_then(|mut f| {
            f.set_wall_motion(&sc.walls);
            if let Some(i) = &sc.inflow {
                f.set_inflow(i, &mut comm).map_err(AppError::failed)?;
            }
            Ok(f)
        });
    let mut flow = agree(&mut comm, flow)?;
    // Rank 0 locks the folder and removes what an earlier run left in an --overwrite folder
    // (its snapshots would join this run's series in ParaView).
    let lock = if rank == 0 {
        app::lock_out_dir(&out, Some(args.overwrite)).and_then(|l| {
            crate::run::remove_run_files(&out)
                .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
            Ok(Some(l))
        })
    } else {
        Ok(None)
    };
    let _lock = agree(&mut comm, lock)?;
    let setup = t_start.elapsed().as_secs_f64();
    let n_steps = sc.time.n_steps();
    let every = sc.output.every.max(1);
    let c = sc.domain.cells;
    say(format!(
        "{}: {}x{}x{} cells, no particles, {n_steps} steps of {:e} s, on {size} MPI ranks (slabs along {})",
        if sc.title.is_empty() { &stem } else { &sc.title },
        c[0],
        c[1],
        c[2],
        sc.time.dt,
        ["x", "y", "z"][flow.stokes.slab.axis]
    ));
    if let Some(p) = &potential {
        say(format!(
            "set-up {setup:.2} s; the particle-free potential: {} distributed CG iterations to {:.2e}",
            p.iterations, p.residual
        ));
    } else {
        say(format!("set-up {setup:.2} s"));
    }

    let at_setup = sent(&comm);
    let mut pvd: Vec<(f64, String)> = Vec::new();
    let (mut stokes_s, mut advection_s, mut output_s) = (0.0, 0.0, 0.0);
    let (mut iterations, mut cycles) = (0usize, 0usize);
    let mut step_seconds = Vec::with_capacity(n_steps);
    let mut failed = None;
    for step in 1..=n_steps {
        let t = Instant::now();
        let report = flow.step(&mut comm).map_err(AppError::failed);
        let report = match agree(&mut comm, report) {
            Ok(r) => r,
            Err(e) => {
                failed = Some((step, e));
                break;
            }
        };
        stokes_s += report.seconds.stokes;
        advection_s += report.seconds.advection;
        iterations += report.stokes.iterations;
        cycles += report.stokes.cycles;
        step_seconds.push(t.elapsed().as_secs_f64());
        let t_out = Instant::now();
        if step % every == 0 || step == n_steps {
            let name = format!("flow_{step:06}");
            let written = write_piece(&flow, &out.join(format!("{name}_{rank:04}.vtu")))
                .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())));
            agree(&mut comm, written)?;
            if rank == 0 {
                let pieces: Vec<String> = (0..size).map(|r| format!("{name}_{r:04}.vtu")).collect();
                pvd.push((flow.time, format!("{name}.pvtu")));
                let index = write_pvtu(
                    &out.join(format!("{name}.pvtu")),
                    &pieces,
                    &[("velocity [m/s]", 3), ("pressure [Pa]", 1)],
                )
                .and_then(|_| write_pvd(&out.join("flow.pvd"), &pvd))
                .map_err(|e| AppError::failed(format!("writing into {}: {e}", out.display())));
                agree(&mut comm, index)?;
            } else {
                agree(&mut comm, Ok(()))?;
            }
            say(format!(
                "step {step}/{n_steps}  t = {:.4e} s  GMRES {} iterations  {:.3} s a step",
                flow.time,
                report.stokes.iterations,
                step_seconds.iter().sum::<f64>() / step_seconds.len() as f64
            ));
        }
        output_s += t_out.elapsed().as_secs_f64();
    }
    let steps = flow.steps;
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
            "steps": steps,
            "steps_of_run": n_steps,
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
                "potential_cg": potential.as_ref().map(|p| p.iterations),
            },
            "inflow": sc.inflow.map(|i| json!({
                "inlet": i.wall.name(),
                "outlet": i.outlet().name(),
                "inlet_flux": inlet_flux,
                "outlet_flux": outlet_flux,
            })),
            "checkpoint": {"file": null, "note": "runs on MPI ranks write no checkpoint; --resume is refused on ranks"},
            "ranks": ranks,
            "particles": [],
            "not_computed": "on MPI ranks: no checkpoint, no pictures; the Stokes step is GMRES whatever solver.stokes says",
        });
        app::write_whole(
            &out.join("trajectories.csv"),
            b"t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz\n",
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
        pvd.len()
    ));
    Ok(())
}
