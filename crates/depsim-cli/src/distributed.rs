//! `depsim field` on MPI ranks (the binary's feature `mpi`, started by `mpirun`): the
//! potential solved on slabs (`depsim_mpi::potential`), field.json on rank 0 with the probe
//! values, the bytes each rank sent and its peak memory, the potential as one .vtu per rank
//! with a .pvtu. An error on a rank stops every rank: the lowest rank that failed prints its
//! message, the others exit with its status silently.

use crate::app::{self, AppError, FieldArgs};
use depsim::electrostatics::{Electrostatics, PotentialOptions};
use depsim::mesh::Mesh;
use depsim::output::vtu::{write_vtu, PointData};
use depsim_mpi::potential::{gather_on_root, DistributedPotential, SlabComm};
use depsim_mpi::slab::Slab;
use mpi::traits::*;
use std::path::{Path, PathBuf};

const AXES: [&str; 3] = ["x", "y", "z"];

/// Whether this process was started by an MPI launcher (OpenMPI's mpirun, or a PMI one such as
/// MPICH's or Slurm's): the environment it sets.
pub fn launched_by_mpirun() -> bool {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_RANK"]
        .iter()
        .any(|v| std::env::var_os(v).is_some())
}

/// The rank and number of ranks the launcher gave this process (from its environment, without
/// starting MPI); (0, 1) when not launched so.
pub fn launcher_rank_size() -> (usize, usize) {
    let get = |names: &[&str]| {
        names
            .iter()
            .find_map(|v| std::env::var(v).ok()?.parse::<usize>().ok())
    };
    (
        get(&["OMPI_COMM_WORLD_RANK", "PMI_RANK"]).unwrap_or(0),
        get(&["OMPI_COMM_WORLD_SIZE", "PMI_SIZE"]).unwrap_or(1),
    )
}

/// The same outcome on every rank: if any rank failed, the lowest such rank prints its error
/// and every rank returns an error with its status and no message (which `main` does not
/// print again).
pub(crate) fn agree<T>(comm: &mut SlabComm, r: Result<T, AppError>) -> Result<T, AppError> {
    let (rank, size) = comm.rank_size();
    let mine = match &r {
        Ok(_) => size as f64,
        Err(_) => rank as f64,
    };
    let first = -comm.max(-mine);
    if first as usize >= size {
        return r;
    }
    let mut code = [match &r {
        Err(e) if rank == first as usize => e.code as f64,
        _ => 0.0,
    }];
    comm.sum(&mut code);
    // The message is printed before any rank exits: mpirun ends the whole job when the first
    // rank exits with a non-zero status, and a rank still printing would lose its line.
    if let Err(e) = &r {
        if rank == first as usize {
            print_error(e);
        }
    }
    comm.cart.barrier();
    Err(AppError {
        code: code[0] as i32,
        message: String::new(),
    })
}

/// The error line as `main` prints it, written out at once.
fn print_error(e: &AppError) {
    use std::io::Write;
    let mut err = std::io::stderr().lock();
    let _ = writeln!(err, "error: {e}");
    let _ = err.flush();
}

/// Peak resident memory of this process (VmHWM, bytes); 0 where /proc does not say.
pub(crate) fn peak_rss() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<u64>().ok())
        })
        .map_or(0, |kb| kb * 1024)
}

/// One number per rank on every rank (each contributes its own slot).
pub(crate) fn per_rank(comm: &mut SlabComm, v: f64) -> Vec<f64> {
    let (rank, size) = comm.rank_size();
    let mut all = vec![0.0; size];
    all[rank] = v;
    comm.sum(&mut all);
    all
}

/// The options of the solve: the serial `depsim field`'s, with `rtol` if given.
fn options(rtol: Option<f64>) -> PotentialOptions {
    let mut o = PotentialOptions::default();
    if let Some(r) = rtol {
        o.rtol = r;
        o.max_iter = 1000;
    }
    o
}

/// Extra settings of the distributed `depsim field`.
pub struct MpiFieldArgs {
    /// Solve to this relative residual instead of the default 1e-8.
    pub rtol: Option<f64>,
    /// Gather the potential on rank 0, solve serially there and report the largest relative
    /// difference at the nodes; fail above this bound.
    pub check_serial: Option<f64>,
}

/// `depsim field` on MPI ranks.
pub fn field(args: &FieldArgs, extra: &MpiFieldArgs) -> Result<(), AppError> {
    let universe =
        mpi::initialize().ok_or_else(|| AppError::failed("MPI: initialisation failed"))?;
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let loaded = app::load_scenario(args.scenario.as_deref(), app::DEFAULT_FIELD_SCENARIO)
        .and_then(|(sc, stem)| {
            if depsim::electrostatics::needs_complex(&sc) {
                return Err(AppError::input(
                    "depsim field on MPI ranks: the complex (AC) potential is not distributed yet; \
                     run it on one rank",
                ));
            }
            let probes = args
                .probes
                .iter()
                .map(|p| app::parse_probe(p, sc.domain.size))
                .collect::<Result<Vec<_>, _>>()?;
            Ok((sc, stem, probes))
        });
    let (sc, stem, probes) = agree(&mut comm, loaded)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{stem}-field")));
    // One writer: rank 0 checks the folder first, and locks it once the set-up has passed
    // (bad input leaves nothing behind); the others write their pieces into it.
    let checked = if rank == 0 {
        app::check_out_dir(&out, args.overwrite)
    } else {
        Ok(())
    };
    agree(&mut comm, checked)?;
    let say = |m: String| {
        if rank == 0 {
            if args.json {
                eprintln!("{m}");
            } else {
                println!("{m}");
            }
        }
    };
    say(format!(
        "{}, on {size} MPI ranks",
        app::field_heading(&sc, &stem)
    ));
    let opts = options(extra.rtol);
    let dp =
        DistributedPotential::for_scenario(&sc, opts.clone(), &mut comm).map_err(AppError::input);
    let mut dp = agree(&mut comm, dp)?;
    let lock = if rank == 0 {
        app::lock_out_dir(&out, Some(args.overwrite)).map(Some)
    } else {
        Ok(None)
    };
    let _lock = agree(&mut comm, lock)?;
    // The counters of the set-up (the coarse matrix's sum is most of its bytes), so that the
    // solve's are reported on their own.
    let at_setup = (
        comm.halo_bytes,
        comm.reduce_bytes,
        comm.exchanges,
        comm.reductions,
        comm.halo_seconds,
        comm.reduce_seconds,
    );
    let info = dp.solve(&mut comm).map_err(AppError::failed);
    let info = agree(&mut comm, info)?;
    // What the set-up and the solve sent, before the reporting below adds its own.
    let sent = (comm.halo_bytes - at_setup.0, comm.reduce_bytes - at_setup.1);
    let setup_bytes = at_setup.0 + at_setup.1;
    let (exchanges, reductions) = (comm.exchanges - at_setup.2, comm.reductions - at_setup.3);
    let (halo_s, reduce_s) = (
        comm.halo_seconds - at_setup.4,
        comm.reduce_seconds - at_setup.5,
    );
    let (local_nodes, owned_nodes) = dp.nodes();
    let solve_s = per_rank(&mut comm, info.seconds);
    let setup_s = per_rank(&mut comm, dp.setup_seconds);
    say(format!(
        "potential: {} P2 dofs on {size} ranks (slabs along {}), distributed CG with two-level multigrid{}: \
         {} iterations to relative residual {:.2e}; set-up {:.3} s, solve {:.3} s",
        dp.global.n_p2(),
        ["x", "y", "z"][dp.slab.axis],
        dp.coarse_grid()
            .map_or(String::new(), |c| format!(" ({} coarse vertices)", c.vertices)),
        info.iterations,
        info.residual,
        setup_s.iter().cloned().fold(0.0, f64::max),
        solve_s.iter().cloned().fold(0.0, f64::max),
    ));

    // Probe values: the rank owning each point's cell gives it.
    let mut pv = vec![0.0; 2 * probes.len()];
    for (k, &x) in probes.iter().enumerate() {
        if let Some(v) = dp.at(x) {
            pv[2 * k] = v;
            pv[2 * k + 1] = 1.0;
        }
    }
    comm.sum(&mut pv);

    // The potential: each rank its own cells.
    let piece = |r: usize| format!("field_{r:04}.vtu");
    let written = write_piece(&dp, &out.join(piece(rank)));
    agree(&mut comm, written)?;

    let check = match extra.check_serial {
        Some(bound) => Some(check_against_serial(&mut comm, &dp, &sc, &opts, bound)?),
        None => None,
    };
    let bytes = per_rank(&mut comm, (sent.0 + sent.1) as f64);
    let setup_sent = per_rank(&mut comm, setup_bytes as f64);
    let halo = per_rank(&mut comm, sent.0 as f64);
    let reduce = per_rank(&mut comm, sent.1 as f64);
    let owned = per_rank(&mut comm, owned_nodes as f64);
    let local = per_rank(&mut comm, local_nodes as f64);
    let cells = per_rank(&mut comm, dp.slab.cells.len() as f64);
    let rss = per_rank(&mut comm, peak_rss() as f64);
    let k = &dp.kernel_seconds;
    let seconds = [
        ("matvec", k.matvec.get()),
        ("vcycle", k.vcycle),
        ("coarse", k.coarse),
        ("halo", halo_s),
        ("allreduce", reduce_s),
    ]
    .map(|(name, v)| (name, per_rank(&mut comm, v)));
    let result = if rank == 0 {
        let ranks: Vec<serde_json::Value> = (0..size)
            .map(|r| {
                serde_json::json!({
                    "rank": r,
                    "cells_along_axis": cells[r] as u64,
                    "owned_nodes": owned[r] as u64,
                    "local_nodes": local[r] as u64,
                    "peak_rss_bytes": rss[r] as u64,
                    "halo_bytes_sent": halo[r] as u64,
                    "reduce_bytes_sent": reduce[r] as u64,
                    "bytes_sent": bytes[r] as u64,
                    "setup_bytes_sent": setup_sent[r] as u64,
                    "setup_seconds": setup_s[r],
                    "solve_seconds": solve_s[r],
                    "solve_seconds_by_kernel": seconds
                        .iter()
                        .map(|(name, v)| (name.to_string(), serde_json::json!(v[r])))
                        .collect::<serde_json::Map<_, _>>(),
                })
            })
            .collect();
        let probes_json: Vec<serde_json::Value> = probes
            .iter()
            .enumerate()
            .map(|(k, x)| {
                serde_json::json!({
                    "point": x,
                    "phi": if pv[2 * k + 1] == 1.0 { serde_json::json!(pv[2 * k]) } else { serde_json::Value::Null },
                })
            })
            .collect();
        let json = serde_json::json!({
            "scenario": stem,
            "mpi_ranks": size,
            "slab_axis": AXES[dp.slab.axis],
            "dofs": dp.global.n_p2(),
            "solver": {
                "method": "distributed CG; one rank: the serial multigrid V-cycle; more: two-level, block-Jacobi V-cycles of each rank's owned block balanced with a global coarse grid",
                "iterations": info.iterations,
                "residual": info.residual,
                "rtol": opts.rtol,
                "halo_exchanges": exchanges,
                "iterations_note": "halo exchanges and all-reductions of the solve (the set-up's apart, in setup_bytes_sent)",
                "allreduces": reductions,
                "coarse_grid": dp.coarse_grid(),
            },
            "probes": probes_json,
            "ranks": ranks,
            "check_serial": check,
            "not_computed": "on MPI ranks depsim field gives the potential only: no recovered E or grad|E|^2, no forces, no pictures yet",
            "pieces": (0..size).map(piece).collect::<Vec<_>>(),
        });
        let text = serde_json::to_string_pretty(&json).expect("JSON of plain values");
        let pieces: Vec<String> = (0..size).map(piece).collect();
        write_pvtu(&out.join("field.pvtu"), &pieces, &[("phi [V]", 1)])
            .and_then(|_| app::write_whole(&out.join("field.json"), text.as_bytes()))
            .map_err(|e| AppError::failed(format!("writing {}: {e}", out.display())))
            .map(|_| text)
    } else {
        Ok(String::new())
    };
    let text = agree(&mut comm, result)?;
    if rank == 0 {
        if args.json {
            println!("{text}");
        } else {
            for (k, x) in probes.iter().enumerate() {
                println!(
                    "probe ({:.4e}, {:.4e}, {:.4e}) m: phi = {:.6e} V",
                    x[0],
                    x[1],
                    x[2],
                    pv[2 * k]
                );
            }
            println!(
                "peak memory per rank: {} MB; bytes sent per rank in the solve: {}",
                rss.iter()
                    .map(|b| format!("{:.1}", b / 1e6))
                    .collect::<Vec<_>>()
                    .join(" / "),
                bytes
                    .iter()
                    .map(|b| format!("{b:.0}"))
                    .collect::<Vec<_>>()
                    .join(" / ")
            );
            println!(
                "wrote {}/field.json, field.pvtu and {size} pieces",
                out.display()
            );
        }
    }
    Ok(())
}

/// A rank's piece of the output: its cells (the owned mesh, [`Slab::owned_mesh`]), their
/// nodes' global positions, the local node of each of them, and the point data of `fields`
/// (from the local node values) written as a .vtu at `path`.
pub(crate) fn write_owned_piece(
    slab: &Slab,
    global: &Mesh,
    path: &Path,
    fields: &[PointData],
) -> std::io::Result<()> {
    let own = slab.owned_mesh(global);
    let shift = slab.owned_offset(global);
    let points: Vec<[f64; 3]> = own
        .p2_points()
        .into_iter()
        .map(|mut x| {
            x[slab.axis] += shift;
            x
        })
        .collect();
    write_vtu(path, &points, &own.all_tets(), fields, &[])
}

/// This rank's cells with the potential at their nodes, in global coordinates.
fn write_piece(dp: &DistributedPotential, path: &Path) -> Result<(), AppError> {
    let phi: Vec<f64> = dp
        .slab
        .owned_mesh_nodes()
        .iter()
        .map(|&l| dp.phi[l])
        .collect();
    write_owned_piece(
        &dp.slab,
        &dp.global,
        path,
        &[PointData::Scalar("phi [V]", &phi)],
    )
    .map_err(|e| AppError::failed(format!("writing {}: {e}", path.display())))
}

/// The ParaView index of the pieces `pieces` (file names beside it) with the point arrays
/// `arrays` (name, number of components).
pub(crate) fn write_pvtu(
    path: &Path,
    pieces: &[String],
    arrays: &[(&str, usize)],
) -> std::io::Result<()> {
    let mut s = String::from(
        "<?xml version=\"1.0\"?>\n<VTKFile type=\"PUnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\">\n\
         <PUnstructuredGrid GhostLevel=\"0\">\n<PPointData>\n",
    );
    for (name, k) in arrays {
        s.push_str(&format!(
            "<PDataArray type=\"Float64\" Name=\"{name}\" NumberOfComponents=\"{k}\"/>\n"
        ));
    }
    s.push_str(
        "</PPointData>\n<PPoints>\n<PDataArray type=\"Float64\" NumberOfComponents=\"3\"/>\n</PPoints>\n",
    );
    for p in pieces {
        s.push_str(&format!("<Piece Source=\"{p}\"/>\n"));
    }
    s.push_str("</PUnstructuredGrid>\n</VTKFile>\n");
    app::write_whole(path, s.as_bytes())
}

/// Gather the potential on rank 0, solve the same problem there with the serial solver, and
/// return the largest difference at the nodes relative to the largest |phi|; an error on
/// every rank if it exceeds `bound`.
fn check_against_serial(
    comm: &mut SlabComm,
    dp: &DistributedPotential,
    sc: &depsim::scenario::Scenario,
    opts: &PotentialOptions,
    bound: f64,
) -> Result<serde_json::Value, AppError> {
    let (_, size) = comm.rank_size();
    let mut idx = vec![];
    let mut val = vec![];
    for run in dp.owned_runs() {
        for l in run.clone() {
            idx.push(dp.slab.global_node(l) as u64);
            val.push(dp.phi[l]);
        }
    }
    let gathered = gather_on_root(comm, &idx, &val);
    let outcome = if let Some((gi, gv)) = gathered {
        let mut es = Electrostatics::for_scenario(sc, opts.clone())
            .map_err(|e| AppError::failed(format!("serial check: {e}")))?;
        let serial = es
            .solve(false)
            .map_err(|e| AppError::failed(format!("serial check: {e}")))?;
        let mut seen = vec![false; es.phi.len()];
        let scale = es.phi.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let mut worst = 0.0f64;
        for (&i, &v) in gi.iter().zip(&gv) {
            seen[i as usize] = true;
            worst = worst.max((v - es.phi[i as usize]).abs() / scale);
        }
        let all = seen.iter().all(|&s| s);
        println!(
            "serial check: {} nodes from {size} ranks (every node once: {all}), largest |phi - phi_serial| / max|phi| = {worst:.3e} \
             (bound {bound:.1e}; serial {} iterations to {:.2e})",
            gi.len(),
            serial.iterations,
            serial.residual
        );
        if !all || gi.len() != es.phi.len() || worst.is_nan() || worst > bound {
            Err(AppError::failed(format!(
                "serial check failed: relative difference {worst:.3e} above {bound:.1e}, or nodes missing"
            )))
        } else {
            Ok(serde_json::json!({
                "max_relative_difference": worst,
                "bound": bound,
                "serial_iterations": serial.iterations,
            }))
        }
    } else {
        Ok(serde_json::Value::Null)
    };
    agree(comm, outcome)
}
