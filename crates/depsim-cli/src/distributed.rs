//! `depsim field` on MPI ranks (the binary's feature `mpi`, started by `mpirun`): the
//! potential solved on slabs (`depsim_mpi::potential`; an AC field without particles as its
//! real and imaginary parts, two real problems; with particles the complex system,
//! `depsim_mpi::ac`), field.json on rank 0 with the probe values, the particles' forces (the
//! point dipole; the Maxwell stress of the serial patch method on the slabs,
//! `depsim_mpi::shells`, of an AC field the serial shell rule on boxes gathered around the
//! shells, the surface rule's points sampled from the field recovered on the slabs), the bytes each rank sent and its peak memory, the field as one .vtu per rank with
//! a .pvtu. An error on a rank stops every rank: the lowest rank that failed prints its
//! message, the others exit with its status silently.

use crate::app::{self, AppError, FieldArgs};
use depsim::electrostatics::{PotentialOptions, PotentialSolver};
use depsim::forces::patch::{Correction, PatchForces};
use depsim::forces::{
    CentreField, ElectricForces, ForceError, ForceParticle, MstMethod, MstOptions, ParticleForces,
};
use depsim::mesh::Mesh;
use depsim::output::vtu::{write_vtu, PointData};
use depsim::scenario::{MstChoice, Scenario};
use depsim_mpi::ac::DistributedAcPotential;
use depsim_mpi::field::SlabField;
use depsim_mpi::mst::{shells_on_the_mesh, surfaces_on_the_slabs};
use depsim_mpi::potential::{
    gather_rows_on_root, DistributedPotential, KernelSeconds, PhasorPotential, SlabComm, SolveInfo,
};
use depsim_mpi::slab::Slab;
use mpi::traits::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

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

/// The options of the solve: the serial `depsim field`'s (the scenario's `potential_rtol`
/// included), with `rtol` if given.
fn options(sc: &depsim::scenario::Scenario, rtol: Option<f64>) -> PotentialOptions {
    let mut o = PotentialOptions::for_scenario(sc);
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

/// The potential `depsim field` solves on the ranks: real problems (a real field's, the parts
/// of an AC one without particles), or the complex system of an AC field with particles.
enum FieldPotential {
    Parts(PhasorPotential),
    Ac(Box<DistributedAcPotential>),
}

impl FieldPotential {
    /// Set up for `sc` (collective).
    fn for_scenario(
        sc: &depsim::scenario::Scenario,
        opts: &PotentialOptions,
        comm: &mut SlabComm,
    ) -> Result<FieldPotential, String> {
        if depsim::electrostatics::needs_complex(sc) && !sc.particles.is_empty() {
            DistributedAcPotential::for_scenario(sc, opts.clone(), comm)
                .map(|a| FieldPotential::Ac(Box::new(a)))
        } else {
            PhasorPotential::for_scenario(sc, opts.clone(), comm).map(FieldPotential::Parts)
        }
    }

    /// The real problem whose slab, meshes, coarse grid and node counts are the potential's
    /// (the real part; K' + K'' of the complex system).
    fn main(&self) -> &DistributedPotential {
        match self {
            FieldPotential::Parts(pp) => &pp.parts[0],
            FieldPotential::Ac(ac) => &ac.sum,
        }
    }

    /// The potential at the local nodes: the real part, and an AC field's imaginary part.
    fn values(&self) -> Vec<&[f64]> {
        match self {
            FieldPotential::Parts(pp) => pp.parts.iter().map(|p| &p.phi[..]).collect(),
            FieldPotential::Ac(ac) => vec![&ac.phi_re, &ac.phi_im],
        }
    }

    fn is_complex(&self) -> bool {
        self.values().len() == 2
    }

    /// Solve from cold (collective): each real problem, or the complex system once.
    fn solve(&mut self, comm: &mut SlabComm) -> Result<Vec<SolveInfo>, String> {
        match self {
            FieldPotential::Parts(pp) => pp.solve(comm),
            FieldPotential::Ac(ac) => ac.solve(comm, false).map(|i| vec![i]),
        }
    }

    fn setup_seconds(&self) -> f64 {
        match self {
            FieldPotential::Parts(pp) => pp.parts.iter().map(|p| p.setup_seconds).sum(),
            FieldPotential::Ac(ac) => ac.setup_seconds,
        }
    }

    fn kernels(&self) -> Vec<&KernelSeconds> {
        match self {
            FieldPotential::Parts(pp) => pp.parts.iter().map(|p| &p.kernel_seconds).collect(),
            FieldPotential::Ac(ac) => vec![&ac.sum.kernel_seconds],
        }
    }
}

/// `depsim field` on MPI ranks.
pub fn field(args: &FieldArgs, extra: &MpiFieldArgs) -> Result<(), AppError> {
    let universe =
        mpi::initialize().ok_or_else(|| AppError::failed("MPI: initialisation failed"))?;
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let loaded = app::load_scenario(args.scenario.as_deref(), app::DEFAULT_FIELD_SCENARIO)
        .and_then(|(sc, stem)| {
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
    let opts = options(&sc, extra.rtol);
    let dp = FieldPotential::for_scenario(&sc, &opts, &mut comm).map_err(AppError::input);
    let mut pp = agree(&mut comm, dp)?;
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
    let infos = pp.solve(&mut comm).map_err(AppError::failed);
    let infos = agree(&mut comm, infos)?;
    let dp = pp.main();
    let complex = pp.is_complex();
    let ac_particles = matches!(pp, FieldPotential::Ac(_));
    // What the set-up and the solve sent, before the reporting below adds its own.
    let sent = (comm.halo_bytes - at_setup.0, comm.reduce_bytes - at_setup.1);
    let setup_bytes = at_setup.0 + at_setup.1;
    let (exchanges, reductions) = (comm.exchanges - at_setup.2, comm.reductions - at_setup.3);
    let (halo_s, reduce_s) = (
        comm.halo_seconds - at_setup.4,
        comm.reduce_seconds - at_setup.5,
    );
    let (local_nodes, owned_nodes) = dp.nodes();
    // The parts' sums (one part for a real field).
    let iterations: usize = infos.iter().map(|i| i.iterations).sum();
    let residual = infos.iter().map(|i| i.residual).fold(0.0, f64::max);
    let solve_s = per_rank(&mut comm, infos.iter().map(|i| i.seconds).sum());
    let setup_s = per_rank(&mut comm, pp.setup_seconds());
    let its: Vec<String> = infos.iter().map(|i| i.iterations.to_string()).collect();
    say(format!(
        "potential{}: {} P2 dofs on {size} ranks (slabs along {}), {} with two-level multigrid{}: \
         {} iterations to relative residual {:.2e}; set-up {:.3} s, solve {:.3} s",
        if ac_particles {
            " (complex, AC, with the particles: the conjugate block system)"
        } else if complex {
            " (complex, AC: its real and imaginary parts, two real solves)"
        } else {
            ""
        },
        dp.global.n_p2(),
        ["x", "y", "z"][dp.slab.axis],
        if ac_particles {
            "distributed GMRES with PRESB"
        } else {
            "distributed CG"
        },
        dp.coarse_grid().map_or(String::new(), |c| format!(
            " ({} coarse vertices)",
            c.vertices
        )),
        its.join(" + "),
        residual,
        setup_s.iter().cloned().fold(0.0, f64::max),
        solve_s.iter().cloned().fold(0.0, f64::max),
    ));

    // The field, each rank on its slab (the serial recovery; with particles in two halves,
    // E exchanged between them).
    let t = Instant::now();
    let spheres = depsim::electrostatics::scenario_spheres(&sc);
    let field = SlabField::recover_parts(
        &dp.slab,
        &dp.global,
        dp.offset,
        &pp.values(),
        &spheres,
        &mut comm,
    );
    let recovery_s = per_rank(&mut comm, t.elapsed().as_secs_f64());

    // The probes' field: the rank owning each point's cell gives it; so the mid-plane
    // pictures' points, drawn by rank 0 as the serial `depsim field` draws them.
    let probe_fields = field.at_points(&probes, &mut comm);
    let plane = app::PlanePoints::of(&sc);
    let mut plane_fields =
        field.at_points(&[&plane.grid[..], &plane.arrows[..]].concat(), &mut comm);
    let arrow_fields = plane_fields.split_off(plane.grid.len());

    // The forces on the particles: PD from the particle-free field at the centres, the
    // Maxwell stress by the scenario's rule on the slabs.
    let t = Instant::now();
    let forces = if sc.particles.is_empty() {
        None
    } else {
        let f = match &mut pp {
            FieldPotential::Parts(p) => {
                particle_forces(&sc, &opts, &mut p.parts[0], &spheres, &field, &mut comm)
            }
            FieldPotential::Ac(ac) => ac_particle_forces(&sc, &opts, ac, &field, &mut comm),
        };
        Some(agree(&mut comm, f)?)
    };
    let forces_s = t.elapsed().as_secs_f64();
    let dp = pp.main();

    // The potential and the field: each rank its own cells.
    let piece = |r: usize| format!("field_{r:04}.vtu");
    let owned_abs_e = field.on_owned_mesh(&field.field.abs_e_nodes());
    let abs_e_max = comm.max(owned_abs_e.iter().cloned().fold(0.0, f64::max));
    let written = write_piece(&field, &owned_abs_e, abs_e_max, &out.join(piece(rank)));
    agree(&mut comm, written)?;

    let check = match extra.check_serial {
        Some(bound) => Some(check_against_serial(
            &mut comm,
            dp,
            &pp.values(),
            &sc,
            &opts,
            bound,
        )?),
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
    let k = |f: fn(&KernelSeconds) -> f64| pp.kernels().into_iter().map(f).sum();
    let seconds = [
        ("matvec", k(|k| k.matvec.get())),
        ("vcycle", k(|k| k.vcycle)),
        ("coarse", k(|k| k.coarse)),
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
                    "recovery_seconds": recovery_s[r],
                    "solve_seconds_by_kernel": seconds
                        .iter()
                        .map(|(name, v)| (name.to_string(), serde_json::json!(v[r])))
                        .collect::<serde_json::Map<_, _>>(),
                })
            })
            .collect();
        let probes_json: Vec<serde_json::Value> = probes
            .iter()
            .zip(&probe_fields)
            .map(|(x, c)| match c {
                // The serial field.json's probe.
                Some(c) => serde_json::to_value(c.field).expect("JSON of plain values"),
                None => serde_json::json!({ "point": x, "phi": serde_json::Value::Null }),
            })
            .collect();
        let json = serde_json::json!({
            "scenario": stem,
            "mpi_ranks": size,
            "slab_axis": AXES[dp.slab.axis],
            "dofs": dp.global.n_p2(),
            "solver": {
                "method": if ac_particles {
                    "distributed restarted GMRES of the conjugate block system with PRESB, its inner solves of K' + K'': one rank the serial multigrid V-cycle; more: two-level, block-Jacobi V-cycles of each rank's owned block balanced with a global coarse grid"
                } else {
                    "distributed CG; one rank: the serial multigrid V-cycle; more: two-level, block-Jacobi V-cycles of each rank's owned block balanced with a global coarse grid"
                },
                "iterations": iterations,
                "residual": residual,
                "parts": if complex && !ac_particles {
                    serde_json::json!({
                        "note": "the AC potential without particles: its real and imaginary parts, two real solves (iterations: their sum, residual: the larger)",
                        "iterations": infos.iter().map(|i| i.iterations).collect::<Vec<_>>(),
                        "residuals": infos.iter().map(|i| i.residual).collect::<Vec<_>>(),
                    })
                } else {
                    serde_json::Value::Null
                },
                "rtol": opts.rtol,
                "halo_exchanges": exchanges,
                "iterations_note": "halo exchanges and all-reductions of the solve (the set-up's apart, in setup_bytes_sent)",
                "allreduces": reductions,
                "coarse_grid": dp.coarse_grid(),
            },
            "probes": probes_json,
            "ranks": ranks,
            "check_serial": check,
            "particles": forces.as_ref().map_or(vec![], |f| f.json(&sc)),
            "forces_seconds": forces.as_ref().map(|_| forces_s),
            "pieces": (0..size).map(piece).collect::<Vec<_>>(),
        });
        let text = serde_json::to_string_pretty(&json).expect("JSON of plain values");
        let pieces: Vec<String> = (0..size).map(piece).collect();
        let arrays = &FIELD_ARRAYS[..if complex { 7 } else { 5 }];
        let grid: Option<Vec<_>> = plane_fields
            .iter()
            .map(|c| c.as_ref().map(|c| c.field))
            .collect();
        let arrows: Vec<_> = arrow_fields
            .iter()
            .map(|c| c.as_ref().map(|c| c.field))
            .collect();
        write_pvtu(&out.join("field.pvtu"), &pieces, arrays)
            .and_then(|_| match &grid {
                Some(g) => {
                    let shown = forces.as_ref().map_or(vec![], |f| f.arrows());
                    app::draw_plane_pictures(&out, &sc, &plane, g, &arrows, &stem, &shown)
                }
                None => Err(std::io::Error::other(
                    "a point of the mid-plane outside the box",
                )),
            })
            .and_then(|_| app::write_whole(&out.join("field.json"), text.as_bytes()))
            .map_err(|e| AppError::failed(format!("writing {}: {e}", out.display())))
            .map(|_| text)
    } else {
        Ok(String::new())
    };
    let text = agree(&mut comm, result)?;
    if rank == 0 {
        if let Some(f) = &forces {
            for c in f.caveats.iter().flatten() {
                eprintln!("warning: {c}");
            }
        }
        if args.json {
            println!("{text}");
        } else {
            if let Some(f) = &forces {
                println!(
                    "forces: {forces_s:.3} s (MST by the {} integral on the slabs; with the particle-free \
                     solve the point-dipole model needs)",
                    f.mst_used.name()
                );
                app::print_forces(&f.forces, true);
            }
            for (c, x) in probe_fields.iter().zip(&probes) {
                match c {
                    Some(c) => app::print_probe(&c.field),
                    None => println!(
                        "probe ({:.4e}, {:.4e}, {:.4e}) m: outside the box",
                        x[0], x[1], x[2]
                    ),
                }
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
                "wrote {}/field.json, field.pvtu and {size} pieces, log_e.png, grad_e2.png",
                out.display()
            );
        }
    }
    Ok(())
}

/// The forces of `depsim field` on MPI ranks.
struct RankForces {
    forces: Vec<ParticleForces>,
    caveats: Vec<Vec<String>>,
    /// The Maxwell-stress rule used (an AC field takes the shell where the scenario asks for
    /// patches, as serially).
    mst_used: MstChoice,
}

impl RankForces {
    /// The forces and their caveats as the serial `depsim field`'s, by the rule `mst_used`.
    fn computed(
        sc: &Scenario,
        global: &Mesh,
        forces: Vec<ParticleForces>,
        mst_used: MstChoice,
    ) -> Self {
        RankForces {
            caveats: depsim::field_study::caveats(sc, global, &forces),
            forces,
            mst_used,
        }
    }

    /// field.json's "particles", as the serial one's.
    fn json(&self, sc: &Scenario) -> Vec<serde_json::Value> {
        app::particles_json(sc, &self.forces, &self.caveats)
    }

    /// The arrows of the mid-plane pictures: the MST force, as serially.
    fn arrows(&self) -> Vec<[f64; 3]> {
        self.forces.iter().map(|f| f.force_mst).collect()
    }
}

/// The particle-free potential of `sc` solved on the slabs, its field on each slab, and that
/// field at the particles' centres (collective).
fn particle_free_samples(
    sc: &Scenario,
    opts: &PotentialOptions,
    comm: &mut SlabComm,
) -> Result<(PhasorPotential, Vec<CentreField>), AppError> {
    let mut free_sc = sc.clone();
    free_sc.particles.clear();
    let failed = |e: String| AppError::failed(format!("particle-free potential: {e}"));
    let mut free = PhasorPotential::for_scenario(&free_sc, opts.clone(), comm).map_err(failed)?;
    free.solve(comm).map_err(failed)?;
    let field0 = SlabField::recover(&free, &[], comm);
    let centres: Vec<[f64; 3]> = sc.particles.iter().map(|p| p.center).collect();
    let samples = field0
        .at_points(&centres, comm)
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            c.ok_or_else(|| AppError::failed(format!("particles[{i}]: centre outside the box")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((free, samples))
}

/// The forces on the particles of a real field solved with them (`with`, the spheres
/// `spheres`): the particle-free potential solved on the same slabs, its field at the centres
/// (PD), and the Maxwell stress of the serial `depsim field`: the patch method with its one
/// defect correction (`depsim_mpi::shells::SlabCoarse`; `with` is left as solved), or the
/// shell rule on the mesh (`depsim_mpi::mst::shells_on_the_mesh`, each shell on a box gathered
/// around it), or the surface rule on `field`, the field with the particles recovered on the
/// slabs (`depsim_mpi::mst::surfaces_on_the_slabs`). Collective.
fn particle_forces(
    sc: &Scenario,
    opts: &PotentialOptions,
    with: &mut DistributedPotential,
    spheres: &[depsim::fem::Sphere],
    field: &SlabField,
    comm: &mut SlabComm,
) -> Result<RankForces, AppError> {
    let (free, samples) = particle_free_samples(sc, opts, comm)?;
    let eps_c = sc.fluid.permittivity;
    let fp: Vec<ForceParticle> = spheres
        .iter()
        .map(|s| ForceParticle::dc(s, eps_c))
        .collect();
    let mst = MstOptions::for_scenario(sc);
    let force_err = |e: ForceError| AppError::failed(e.to_string());
    let stage = ElectricForces::for_scenario(mst.clone(), sc).map_err(force_err)?;
    let forces = if mst.method == MstMethod::Surface {
        let surfaces = stage.surfaces(&fp, &with.global).map_err(force_err)?;
        surfaces_on_the_slabs(&stage, &fp, &samples, &surfaces, field, comm, eps_c)
            .map_err(AppError::failed)?
    } else if mst.method == MstMethod::Patch {
        // The serial `depsim field`'s: one defect correction where a particle has a patch.
        // The correction changes the coarse potential; what is reported (the serial check's
        // gather included) is the coarse solution as solved, so it is put back.
        let mut patches = PatchForces::for_scenario(sc, mst.patch.clone()).map_err(force_err)?;
        let solved = with.phi.clone();
        let mut coarse = depsim_mpi::shells::SlabCoarse {
            with,
            free: &free.parts[0].phi,
            spheres: spheres.to_vec(),
            eps_c,
            comm,
        };
        let res = patches
            .compute_on(&mut coarse, Correction::Iterate(1))
            .map_err(force_err)?;
        with.set_source(vec![], comm);
        with.phi = solved;
        stage
            .compute_patched_sampled(&fp, &res, &samples, &with.global, eps_c)
            .map_err(force_err)?
    } else {
        let parts = [&with.phi[..], &free.parts[0].phi];
        let (global, slab) = (&with.global, &with.slab);
        shells_on_the_mesh(&stage, &fp, &samples, global, slab, comm, &parts, eps_c)
            .map_err(AppError::failed)?
    };
    Ok(RankForces::computed(
        sc,
        &with.global,
        forces,
        sc.solver.mst,
    ))
}

/// The forces on the particles of an AC field solved with them (`with`): the particle-free
/// potential's two parts solved on the same slabs, its field at the centres (PD and the
/// electrorotation torque), and the time-averaged Maxwell stress of the serial `depsim field`
/// for an AC field, the shell on the mesh where the scenario asks for patches or shells
/// (`depsim_mpi::mst::shells_on_the_mesh`, each shell on a box gathered around it), or the
/// surface rule on `field`, the field with the particles recovered on the slabs (both parts,
/// `depsim_mpi::mst::surfaces_on_the_slabs`). Collective.
fn ac_particle_forces(
    sc: &Scenario,
    opts: &PotentialOptions,
    with: &DistributedAcPotential,
    field: &SlabField,
    comm: &mut SlabComm,
) -> Result<RankForces, AppError> {
    let (free, samples) = particle_free_samples(sc, opts, comm)?;
    let eps_c = sc.fluid.permittivity;
    let fp: Vec<ForceParticle> = sc
        .particles
        .iter()
        .map(|p| ForceParticle::of_particle(p, sc))
        .collect();
    let force_err = |e: ForceError| AppError::failed(e.to_string());
    // The serial `depsim field`'s rule: the shell where the scenario asks for patches.
    let (mst, mst_used) = match MstOptions::for_scenario(sc) {
        m if m.method == MstMethod::Patch => (MstOptions::shell(), MstChoice::Shell),
        m => (m, sc.solver.mst),
    };
    let stage = ElectricForces::for_scenario(mst, sc).map_err(force_err)?;
    let (global, slab) = (&with.sum.global, &with.sum.slab);
    if stage.options.method == MstMethod::Surface {
        let surfaces = stage.surfaces(&fp, global).map_err(force_err)?;
        let forces = surfaces_on_the_slabs(&stage, &fp, &samples, &surfaces, field, comm, eps_c)
            .map_err(AppError::failed)?;
        return Ok(RankForces::computed(sc, global, forces, mst_used));
    }
    let parts = [
        &with.phi_re[..],
        &free.parts[0].phi,
        &with.phi_im,
        &free.parts[1].phi,
    ];
    let forces = shells_on_the_mesh(&stage, &fp, &samples, global, slab, comm, &parts, eps_c)
        .map_err(AppError::failed)?;
    Ok(RankForces::computed(sc, global, forces, mst_used))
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

/// The point arrays of a piece with the field, the serial field.vtu's: the first five for a
/// real field, all seven for an AC one.
const FIELD_ARRAYS: [(&str, usize); 7] = [
    ("phi [V]", 1),
    ("E [V/m]", 3),
    ("abs_E [V/m]", 1),
    ("log10_abs_E", 1),
    ("grad_E2 [V^2/m^3]", 3),
    ("phi_im [V]", 1),
    ("E_im [V/m]", 3),
];

/// This rank's cells with the potential at their nodes, the recovered E, |E|, log10 |E|
/// (floored at 1e-6 of `abs_e_max`, the largest |E| of all ranks, as the serial file's) and
/// grad|E|^2, and an AC field's imaginary parts: the serial field.vtu's arrays, in global
/// coordinates.
fn write_piece(
    field: &SlabField,
    abs_e: &[f64],
    abs_e_max: f64,
    path: &Path,
) -> Result<(), AppError> {
    let f = field;
    let floor = abs_e_max.max(f64::MIN_POSITIVE) * 1e-6;
    let log_e: Vec<f64> = abs_e.iter().map(|v| v.max(floor).log10()).collect();
    let (phi, e, grad_e2) = (
        f.on_owned_mesh(&f.field.phi),
        f.on_owned_mesh(&f.field.e),
        f.on_owned_mesh(&f.field.grad_e2),
    );
    let mut data = vec![
        PointData::Scalar(FIELD_ARRAYS[0].0, &phi),
        PointData::Vector(FIELD_ARRAYS[1].0, &e),
        PointData::Scalar(FIELD_ARRAYS[2].0, abs_e),
        PointData::Scalar(FIELD_ARRAYS[3].0, &log_e),
        PointData::Vector(FIELD_ARRAYS[4].0, &grad_e2),
    ];
    let (phi_im, e_im) = if f.is_complex() {
        (
            f.on_owned_mesh(&f.field.phi_im),
            f.on_owned_mesh(&f.field.e_im),
        )
    } else {
        (Vec::new(), Vec::new())
    };
    if f.is_complex() {
        data.push(PointData::Scalar(FIELD_ARRAYS[5].0, &phi_im));
        data.push(PointData::Vector(FIELD_ARRAYS[6].0, &e_im));
    }
    write_owned_piece(&f.slab, &f.global, path, &data)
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

/// Gather the potential (its parts `parts` at the local nodes of `dp`'s slab) on rank 0, solve
/// the same problem there with the serial solver (the complex one for an AC field), and
/// return the largest difference at the nodes relative to
/// the largest |phi| (each part; an AC field's |phi| the phasor's modulus); an error on every
/// rank if it exceeds `bound`.
fn check_against_serial(
    comm: &mut SlabComm,
    dp: &DistributedPotential,
    parts: &[&[f64]],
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
            val.extend(parts.iter().map(|p| p[l]));
        }
    }
    let per = parts.len();
    let gathered = gather_rows_on_root(comm, &idx, &val, per);
    // Rank 0's comparison; its outcome, an error included, then agreed on every rank.
    let compare = |gi: Vec<u64>, gv: Vec<f64>| -> Result<serde_json::Value, AppError> {
        let mut es = PotentialSolver::for_scenario(sc, opts.clone())
            .map_err(|e| AppError::failed(format!("serial check: {e}")))?;
        let serial = es
            .solve(false)
            .map_err(|e| AppError::failed(format!("serial check: {e}")))?;
        let want: Vec<&[f64]> = match &es {
            PotentialSolver::Real(s) => vec![&s.phi],
            PotentialSolver::Complex(s) => vec![&s.phi_re, &s.phi_im],
        };
        if want.len() != per {
            return Err(AppError::failed(format!(
                "serial check: the serial solver has {} parts, the ranks {per}",
                want.len()
            )));
        }
        let n = want[0].len();
        let mut seen = vec![false; n];
        let scale = (0..n)
            .map(|i| want.iter().map(|w| w[i] * w[i]).sum::<f64>())
            .fold(0.0f64, f64::max)
            .sqrt();
        let mut worst = vec![0.0f64; per];
        for (&i, v) in gi.iter().zip(gv.chunks_exact(per)) {
            let i = i as usize;
            seen[i] = true;
            for (j, w) in want.iter().enumerate() {
                worst[j] = worst[j].max((v[j] - w[i]).abs() / scale);
            }
        }
        let all = seen.iter().all(|&s| s);
        let largest = worst.iter().cloned().fold(0.0f64, f64::max);
        println!(
            "serial check: {} nodes from {size} ranks (every node once: {all}), largest |phi - phi_serial| / max|phi| = {}{} \
             (bound {bound:.1e}; serial {} iterations to {:.2e})",
            gi.len(),
            worst.iter().map(|w| format!("{w:.3e}")).collect::<Vec<_>>().join(" / "),
            if per == 2 { " (real / imaginary part)" } else { "" },
            serial.iterations,
            serial.residual
        );
        if !all || gi.len() != n || worst.iter().any(|w| w.is_nan()) || largest > bound {
            Err(AppError::failed(format!(
                "serial check failed: relative difference {largest:.3e} above {bound:.1e}, or nodes missing"
            )))
        } else {
            Ok(serde_json::json!({
                "max_relative_difference": largest,
                "max_relative_difference_by_part": worst,
                "bound": bound,
                "serial_iterations": serial.iterations,
            }))
        }
    };
    let outcome = match gathered {
        Some((gi, gv)) => compare(gi, gv),
        None => Ok(serde_json::Value::Null),
    };
    agree(comm, outcome)
}
