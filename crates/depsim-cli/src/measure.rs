//! `depsim bench --measure NAME`: the measurements behind documented choices, apart from the
//! benchmarks proper (`depsim bench`, `--step`, `--stokes-cold`, `--limits`). Those of the
//! solvers' cost live here; those of the verification cases in
//! `depsim_validation::measurements`. Each writes a table and asserts nothing; the recorded
//! numbers are docs/BENCHMARKS.md and docs/VALIDATION.md.

use crate::app::AppError;
use depsim::electrostatics::{scenario_spheres, Electrostatics, PotentialOptions};
use depsim::fem::Sphere;
use depsim::forces::patch::{Correction, PatchForces, PatchOptions};
use depsim::forces::{ElectricForces, ForceParticle, MstMethod, MstOptions};
use depsim::linalg::cg::{pcg, CgParams, CgWorkspace, Preconditioner};
use depsim::linalg::multigrid::{model, Multigrid, MultigridParams};
use depsim::linalg::vec3::add;
use depsim::scenario::{ForceModel, Particle, Scenario};
use depsim::simulation::{RunTimes, Simulation};
use depsim::stokes::{InnerPreconditioner, StokesMethod, StokesOptions};
use depsim_validation::measurements::{io_error, Measurement, MEASUREMENTS};
use std::io::Write;
use std::time::Instant;

/// The measurements of the solvers' cost.
const SOLVER_MEASUREMENTS: &[Measurement] = &[
    Measurement {
        name: "multigrid-poisson",
        what: "the V-cycle on the 7-point Poisson problem with 63^3 unknowns: levels, \
               lambda_max, set-up by phase, a V-cycle against the fine matrix product, PCG to \
               1e-8 (seconds)",
        run: multigrid_poisson,
    },
    Measurement {
        name: "stokes-configs",
        what: "one cold Stokes solve at 32x16x32 (the problem of `--stokes-cold`) for the inner \
               preconditioners (Jacobi, multigrid), block or scalar inner solves, inner \
               tolerances 1e-4 .. 1e-10, and MINRES (minutes)",
        run: stokes_configs,
    },
    Measurement {
        name: "mst-ten-particles",
        what: "the surface MST force of 10 particles in the cage at 32x16x32 against the warm \
               potential solve and the field recovery, sphere rules of 8, 12, 16 points \
               (seconds)",
        run: mst_ten_particles,
    },
    Measurement {
        name: "shell-mst-growth",
        what: "the shell MST's cost on 32-64 cells and 1-8 particles in the cage, fastest of 5 \
               (a minute)",
        run: shell_mst_growth,
    },
    Measurement {
        name: "particle-growth",
        what: "the coupled step per phase against the particle count: N = 1, 10, 100 random \
               particles of 1.6 cells radius in the cage at 32x16x32 (MST), and N = 1000 of 1.2 \
               cells radius at 48x24x48 with the PD force (and N = 100 there); three steps after a first (minutes)",
        run: particle_growth,
    },
    Measurement {
        name: "particle-density",
        what: "the coupled step per phase at a fixed particle density: N = 500, 1000, 2000 \
               random particles of 1.2 cells radius (PD) in the cage stretched along x to 0.5, \
               1 and 2 mm (24, 48, 96 cells); three steps after a first (minutes, 6 GB at 2000)",
        run: particle_density,
    },
    Measurement {
        name: "particle-lattice",
        what: "the coupled step per phase with the particles' neighbourhoods alike at every N: \
               particles of 1.2 cells radius (PD) on a cubic lattice of 2.8 radii, jittered by \
               0.1 radius, in the cage stretched along x to 0.5, 1 and 2 mm: N = 686, 1372, \
               2744; three steps after a first (minutes, 9 GB at 2744)",
        run: particle_lattice,
    },
    Measurement {
        name: "patch-mst-growth",
        what: "the patch force's cost a step (boxes kept, particles moved a twentieth of a cell, \
               one lagged correction) on 32-64 cells and 1-8 particles next to the side walls, \
               and the first call that builds the boxes (minutes)",
        run: patch_mst_growth,
    },
];

/// Every measurement: the solvers' and the verification cases'.
pub fn all() -> impl Iterator<Item = &'static Measurement> {
    SOLVER_MEASUREMENTS.iter().chain(MEASUREMENTS.iter())
}

/// Run the measurement `name` (`list`: print the names and what each measures).
pub fn run(name: &str) -> Result<(), AppError> {
    let mut out = std::io::stdout().lock();
    if name == "list" {
        for m in all() {
            writeln!(out, "{:<26} {}", m.name, m.what)
                .map_err(|e| AppError::failed(e.to_string()))?;
        }
        return Ok(());
    }
    let m = all().find(|m| m.name == name).ok_or_else(|| {
        let names: Vec<&str> = all().map(|m| m.name).collect();
        AppError::input(format!(
            "--measure {name}: no such measurement; one of list, {}",
            names.join(", ")
        ))
    })?;
    eprintln!("{}: {}", m.name, m.what);
    eprintln!("threads: {}", rayon::current_num_threads());
    (m.run)(&mut out).map_err(|e| AppError::failed(format!("--measure {name}: {e}")))
}

fn text(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// Fastest wall time of `reps` calls, in seconds.
fn fastest(reps: usize, mut f: impl FnMut()) -> f64 {
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn multigrid_poisson(out: &mut dyn Write) -> Result<(), String> {
    let n = 63;
    let a = model::fd_matrix(n, &|_, _, _| 1.0);
    let m = a.nrows;
    let params = MultigridParams {
        coarse_max_dofs: 400,
        ..Default::default()
    };
    let mut mg = Multigrid::new(a, model::hierarchy(n), &params).map_err(text)?;
    let s = mg.setup_times();
    writeln!(out, "levels (dofs, nnz): {:?}", mg.levels()).map_err(io_error)?;
    writeln!(out, "lambda_max(D^-1 A): {:?}", mg.lambda_max()).map_err(io_error)?;
    writeln!(
        out,
        "set-up {:.1} ms: Galerkin products {:.1} ms, smoothers (Lanczos) {:.1} ms, coarse Cholesky {:.1} ms",
        1e3 * s.total,
        1e3 * s.galerkin,
        1e3 * s.smoothers,
        1e3 * s.coarse
    )
    .map_err(io_error)?;
    let refresh_fine = fastest(5, || mg.refresh(false).unwrap());
    let refresh_all = fastest(5, || mg.refresh(true).unwrap());
    writeln!(
        out,
        "refresh: fine smoother {:.1} ms, every level (Galerkin numeric, smoothers, Cholesky) {:.1} ms",
        1e3 * refresh_fine,
        1e3 * refresh_all
    )
    .map_err(io_error)?;
    let b: Vec<f64> = (0..m)
        .map(|i| 1.0 + 0.5 * ((i as f64) * 0.37).sin())
        .collect();
    let mut z = vec![0.0; m];
    let vc = fastest(20, || mg.apply(&b, &mut z));
    let a = mg.fine().clone();
    let mut y = vec![0.0; m];
    let mv_s = fastest(50, || a.matvec_serial(&b, &mut y));
    let mv_p = fastest(50, || a.matvec(&b, &mut y));
    writeln!(
        out,
        "V-cycle {:.2} ms = {:.1} parallel fine products; product serial {:.2} ms, parallel {:.2} ms ({:.2}x, {} threads)",
        1e3 * vc,
        vc / mv_p,
        1e3 * mv_s,
        1e3 * mv_p,
        mv_s / mv_p,
        rayon::current_num_threads()
    )
    .map_err(io_error)?;
    let mut x = vec![0.0; m];
    let mut ws = CgWorkspace::new(m);
    let cg = CgParams {
        rtol: 1e-8,
        atol: 0.0,
        max_iter: 200,
        ..CgParams::default()
    };
    let t = Instant::now();
    let info = pcg(&a, &mut mg, &b, &mut x, &cg, &mut ws).map_err(text)?;
    writeln!(
        out,
        "PCG to 1e-8: {} iterations, {:.1} ms",
        info.iterations,
        1e3 * t.elapsed().as_secs_f64()
    )
    .map_err(io_error)
}

fn stokes_configs(out: &mut dyn Write) -> Result<(), String> {
    let configs = [
        (
            "Jacobi, block inner, 1e-10",
            InnerPreconditioner::Jacobi,
            true,
            1e-10,
        ),
        (
            "Jacobi, block inner, 1e-6",
            InnerPreconditioner::Jacobi,
            true,
            1e-6,
        ),
        (
            "Jacobi, block inner, 1e-4",
            InnerPreconditioner::Jacobi,
            true,
            1e-4,
        ),
        (
            "Jacobi, scalar inner, 1e-10",
            InnerPreconditioner::Jacobi,
            false,
            1e-10,
        ),
        (
            "Jacobi, scalar inner, 1e-6",
            InnerPreconditioner::Jacobi,
            false,
            1e-6,
        ),
        (
            "multigrid, block inner, 1e-10",
            InnerPreconditioner::Multigrid,
            true,
            1e-10,
        ),
        (
            "multigrid, block inner, 1e-6",
            InnerPreconditioner::Multigrid,
            true,
            1e-6,
        ),
        ("MINRES", InnerPreconditioner::Jacobi, true, 1e-6),
    ];
    for (name, pre, block, inner_rtol) in configs {
        let opts = StokesOptions {
            inner_preconditioner: pre,
            block_inner: block,
            inner_rtol,
            method: if name == "MINRES" {
                StokesMethod::Minres
            } else {
                StokesMethod::Uzawa
            },
            ..Default::default()
        };
        writeln!(out, "{name}:").map_err(io_error)?;
        write!(out, "{}", crate::bench::bench_cold([32, 16, 32], &[opts])).map_err(io_error)?;
    }
    Ok(())
}

/// The cage (scenarios/cage.toml) on `n` x n/2 x n cells, and its particle-free potential,
/// solved.
fn growth_cage(n: usize) -> Result<(Scenario, Electrostatics), String> {
    let mut sc =
        Scenario::from_toml_str(include_str!("../../../scenarios/cage.toml")).map_err(text)?;
    sc.domain.cells = [n, n / 2, n];
    let mut free = sc.clone();
    free.particles.clear();
    let mut empty =
        Electrostatics::for_scenario(&free, PotentialOptions::default()).map_err(text)?;
    empty.solve(false).map_err(text)?;
    Ok((sc, empty))
}

/// `n` copies of the cage's particle in rows of four, 3 radii apart.
fn growth_particles(base: &Scenario, n: usize) -> Vec<Particle> {
    (0..n)
        .map(|k| {
            let mut p = base.particles[0].clone();
            p.center = [
                0.2e-3 + 0.15e-3 * (k % 4) as f64,
                0.25e-3,
                0.3e-3 + 0.3e-3 * (k / 4) as f64,
            ];
            p
        })
        .collect()
}

fn mst_ten_particles(out: &mut dyn Write) -> Result<(), String> {
    let (mut sc, free_es) = growth_cage(32)?;
    let proto = sc.particles[0].clone();
    sc.particles.clear();
    for i in 0..5 {
        for z in [0.35e-3, 0.65e-3] {
            let mut p = proto.clone();
            p.center = [0.2e-3 + 0.15e-3 * i as f64, 0.25e-3, z];
            sc.particles.push(p);
        }
    }
    let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default()).map_err(text)?;
    es.solve(false).map_err(text)?;
    let moved: Vec<Sphere> = scenario_spheres(&sc)
        .iter()
        .map(|s| Sphere {
            center: add(s.center, [1e-6, 0.0, 0.5e-6]),
            ..*s
        })
        .collect();
    let t = Instant::now();
    es.set_particles(&moved).map_err(text)?;
    let info = es.solve(true).map_err(text)?;
    let t_solve = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let field = es.field();
    let t_rec = t.elapsed().as_secs_f64();
    let free = free_es.field();
    let particles: Vec<ForceParticle> = moved.iter().map(|s| ForceParticle::dc(s, 1.0)).collect();
    for n in [8usize, 12, 16] {
        let forces = ElectricForces::new(MstOptions {
            method: MstMethod::Surface,
            rule_points: n,
            ..Default::default()
        })
        .map_err(text)?;
        let mut err = None;
        let t_mst = fastest(20, || {
            if let Err(e) = forces.compute(&particles, &field, &free, 1.0) {
                err = Some(e.to_string());
            }
        });
        if let Some(e) = err {
            return Err(e);
        }
        writeln!(
            out,
            "32x16x32, 10 particles, rule {} points: forces {:.3e} s; warm update+solve {:.3e} s ({} it), recovery {:.3e} s; forces / (solve + recovery) = {:.2} %",
            forces.rule().len(),
            t_mst,
            t_solve,
            info.iterations,
            t_rec,
            100.0 * t_mst / (t_solve + t_rec)
        )
        .map_err(io_error)?;
    }
    Ok(())
}

fn shell_mst_growth(out: &mut dyn Write) -> Result<(), String> {
    for n in [32usize, 48, 64] {
        let (mut sc, empty) = growth_cage(n)?;
        let base = sc.clone();
        let f0 = empty.field();
        for np in [1usize, 2, 4, 8] {
            sc.particles = growth_particles(&base, np);
            let mut es =
                Electrostatics::for_scenario(&sc, PotentialOptions::default()).map_err(text)?;
            es.solve(false).map_err(text)?;
            let field = es.potential_only();
            let ps: Vec<ForceParticle> = sc
                .particles
                .iter()
                .map(|p| ForceParticle::of_particle(p, &sc))
                .collect();
            let forces = ElectricForces::for_scenario(MstOptions::shell(), &sc).map_err(text)?;
            forces.compute(&ps, &field, &f0, 1.0).map_err(text)?;
            let best = fastest(5, || {
                std::hint::black_box(forces.compute(&ps, &field, &f0, 1.0).ok());
            });
            writeln!(
                out,
                "{n}x{}x{n} ({} P2 nodes), {np} particles: shell MST {:.2} ms",
                n / 2,
                es.mesh.n_p2(),
                best * 1e3
            )
            .map_err(io_error)?;
        }
    }
    Ok(())
}

fn patch_mst_growth(out: &mut dyn Write) -> Result<(), String> {
    for n in [32usize, 48, 64] {
        let (mut sc, empty) = growth_cage(n)?;
        let base = sc.clone();
        for np in [1usize, 2, 4, 8] {
            // Next to the side walls (0.6 a from them), where the patches are used.
            sc.particles = growth_particles(&base, np);
            for (k, p) in sc.particles.iter_mut().enumerate() {
                p.center[0] = if k < 4 { 0.08e-3 } else { 0.92e-3 };
                p.center[2] = 0.2e-3 + 0.2e-3 * (k % 4) as f64;
            }
            let mut es =
                Electrostatics::for_scenario(&sc, PotentialOptions::time_loop()).map_err(text)?;
            es.solve(false).map_err(text)?;
            let mut pf = PatchForces::for_scenario(&sc, PatchOptions::default()).map_err(text)?;
            let t = Instant::now();
            pf.compute(&mut es, &empty.phi, Correction::Lagged)
                .map_err(text)?;
            let build = t.elapsed().as_secs_f64();
            let h = 1e-3 / n as f64;
            let mut best = f64::INFINITY;
            for step in 0..5 {
                for p in &mut sc.particles {
                    p.center[0] += 0.05 * h * if step % 2 == 0 { 1.0 } else { -1.0 };
                }
                es.set_particles(&scenario_spheres(&sc)).map_err(text)?;
                es.solve(true).map_err(text)?;
                let t = Instant::now();
                std::hint::black_box(
                    pf.compute(&mut es, &empty.phi, Correction::Lagged)
                        .map_err(text)?,
                );
                best = best.min(t.elapsed().as_secs_f64());
            }
            writeln!(
                out,
                "{n}x{}x{n} ({} P2 nodes), {np} particles: patch MST {:.1} ms a step \
                 ({} fine nodes), first call with the boxes built {:.0} ms",
                n / 2,
                es.mesh.n_p2(),
                best * 1e3,
                pf.last.fine_nodes,
                build * 1e3
            )
            .map_err(io_error)?;
        }
    }
    Ok(())
}

/// `n` copies of `proto` at seeded pseudo-random positions in the box, at least `gap` radii
/// apart and from the walls (rejection sampling; an error when they do not fit).
fn random_particles(
    sc: &Scenario,
    proto: &Particle,
    n: usize,
    gap: f64,
) -> Result<Vec<Particle>, String> {
    let a = proto.radius;
    let size = sc.domain.size;
    let mut i = 0;
    let mut next = || {
        i += 1;
        0.5 * (depsim::linalg::pseudo_random(i) + 1.0)
    };
    let mut out: Vec<Particle> = Vec::with_capacity(n);
    let margin = a * (1.0 + gap);
    let mut tries = 0usize;
    while out.len() < n {
        tries += 1;
        if tries > 1000 * n {
            return Err(format!(
                "{n} particles of radius {a:e} m do not fit {gap} radii apart"
            ));
        }
        let c: [f64; 3] = std::array::from_fn(|k| margin + (size[k] - 2.0 * margin) * next());
        if out.iter().any(|q| {
            let d = depsim::linalg::vec3::norm(depsim::linalg::vec3::sub(q.center, c));
            d < 2.0 * a * (1.0 + gap / 2.0)
        }) {
            continue;
        }
        let mut p = proto.clone();
        p.center = c;
        out.push(p);
    }
    Ok(out)
}

/// The per-step phases of steps 2..=4 of `sc`.
fn measured_steps(sc: &Scenario) -> Result<(f64, RunTimes, f64, f64), String> {
    let t = Instant::now();
    let mut sim = Simulation::new(sc).map_err(text)?;
    let setup = t.elapsed().as_secs_f64();
    sim.step().map_err(text)?;
    let before = sim.statistics().times;
    let dlm_before = sim.statistics().iterations.dlm;
    let steps = 3;
    let t = Instant::now();
    for _ in 0..steps {
        sim.step().map_err(text)?;
    }
    let wall = t.elapsed().as_secs_f64() / steps as f64;
    let now = sim.statistics().times;
    let per = |a: f64, b: f64| (a - b) / steps as f64;
    let d = RunTimes {
        potential: per(now.potential, before.potential),
        forces: per(now.forces, before.forces),
        stokes: per(now.stokes, before.stokes),
        advection: per(now.advection, before.advection),
        dlm: per(now.dlm, before.dlm),
        output: 0.0,
        stokes_prepare: per(now.stokes_prepare, before.stokes_prepare),
        stokes_velocity: per(now.stokes_velocity, before.stokes_velocity),
        stokes_blocks: per(now.stokes_blocks, before.stokes_blocks),
        stokes_pressure: per(now.stokes_pressure, before.stokes_pressure),
    };
    let dlm_it = (sim.statistics().iterations.dlm - dlm_before) as f64 / steps as f64;
    Ok((setup, d, wall, dlm_it))
}

/// The header of [`particle_growth`]'s and [`particle_density`]'s tables.
fn growth_header(out: &mut dyn Write) -> Result<(), String> {
    writeln!(
        out,
        "{:>9} {:>5} {:>6} | {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} | {:>8} {:>8} {:>6}",
        "mesh",
        "N",
        "force",
        "step",
        "potent.",
        "forces",
        "stokes",
        "(prep.)",
        "advect.",
        "dlm",
        "dlm it.",
        "set-up",
        "gap/a"
    )
    .map_err(io_error)
}

/// One row of [`growth_header`]'s table: `n` random particles like `proto` in `sc`.
fn growth_row(
    out: &mut dyn Write,
    sc: &mut Scenario,
    proto: &Particle,
    n: usize,
) -> Result<(), String> {
    sc.particles = random_particles(sc, proto, n, 0.5)?;
    scenario_row(out, sc)
}

/// One row of [`growth_header`]'s table: the steps of `sc` with its particles.
fn scenario_row(out: &mut dyn Write, sc: &Scenario) -> Result<(), String> {
    let n = sc.particles.len();
    let gap = closest_gap(&sc.particles);
    let (setup, t, wall, dlm_it) = measured_steps(sc)?;
    let cells = sc.domain.cells;
    writeln!(
        out,
        "{:>9} {n:>5} {:>6} | {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} | {:>8.0} {:>8.2} {gap:>6.3}",
        format!("{}x{}x{}", cells[0], cells[1], cells[2]),
        format!("{:?}", sc.solver.force).to_lowercase(),
        wall,
        t.potential,
        t.forces,
        t.stokes,
        t.stokes_prepare,
        t.advection,
        t.dlm,
        dlm_it,
        setup
    )
    .map_err(io_error)
}

fn particle_growth(out: &mut dyn Write) -> Result<(), String> {
    growth_header(out)?;
    for (cells, radius, force, counts) in [
        (
            [32usize, 16, 32],
            0.05e-3,
            ForceModel::Mst,
            &[1usize, 10, 100][..],
        ),
        ([48, 24, 48], 0.025e-3, ForceModel::Pd, &[100, 1000][..]),
    ] {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../scenarios/cage.toml")).map_err(text)?;
        sc.domain.cells = cells;
        sc.solver.force = force;
        let mut proto = sc.particles[0].clone();
        proto.radius = radius;
        for &n in counts {
            growth_row(out, &mut sc, &proto, n)?;
        }
    }
    Ok(())
}

/// The smallest surface gap between two of `particles` at the start, in radii of the first
/// (infinite for fewer than two).
fn closest_gap(particles: &[Particle]) -> f64 {
    let centres: Vec<[f64; 3]> = particles.iter().map(|p| p.center).collect();
    let radii: Vec<f64> = particles.iter().map(|p| p.radius).collect();
    let tree = depsim::neighbours::SphereTree::new(&centres, &radii);
    let gap = (0..particles.len())
        .filter_map(|i| tree.nearest(i).map(|(_, g)| g))
        .fold(f64::INFINITY, f64::min);
    gap / radii.first().copied().unwrap_or(1.0)
}

/// Particles like `proto` on a cubic lattice of spacing `spacing` radii filling `sc`'s box
/// (the first at 1.3 radii from the walls), each moved by up to `jitter` radii along each axis
/// (seeded).
fn lattice_particles(sc: &Scenario, proto: &Particle, spacing: f64, jitter: f64) -> Vec<Particle> {
    let a = proto.radius;
    let size = sc.domain.size;
    let (first, step) = (1.3 * a, spacing * a);
    let count: [usize; 3] =
        std::array::from_fn(|k| ((size[k] - 2.0 * first) / step).floor() as usize + 1);
    let mut i = 0;
    let mut out = Vec::with_capacity(count.iter().product());
    for ix in 0..count[0] {
        for iy in 0..count[1] {
            for iz in 0..count[2] {
                let mut p = proto.clone();
                p.center = std::array::from_fn(|k| {
                    i += 1;
                    first
                        + step * [ix, iy, iz][k] as f64
                        + jitter * a * depsim::linalg::pseudo_random(i)
                });
                out.push(p);
            }
        }
    }
    out
}

/// The cage of scenarios/cage.toml stretched along x by `scale` (its electrodes with it) on
/// 48 cells a millimetre, with the PD force, and its particle at 1.2 cells radius.
fn stretched_cage(scale: f64) -> Result<(Scenario, Particle), String> {
    let mut sc =
        Scenario::from_toml_str(include_str!("../../../scenarios/cage.toml")).map_err(text)?;
    sc.domain.size[0] *= scale;
    sc.domain.cells = [(48.0 * scale) as usize, 24, 48];
    for e in &mut sc.electrodes {
        e.extent[0] = [e.extent[0][0] * scale, e.extent[0][1] * scale];
    }
    sc.solver.force = ForceModel::Pd;
    let mut proto = sc.particles[0].clone();
    proto.radius = 0.025e-3;
    Ok((sc, proto))
}

/// The step with the particles' neighbourhoods alike at every N: [`stretched_cage`] at 0.5, 1
/// and 2 mm with particles of 1.2 cells radius on a jittered lattice ([`lattice_particles`],
/// 2.8 radii apart: neighbours 0.8 radius apart share nodes, so one cluster spans the box).
/// Random placement ([`particle_density`]) brings the closest pairs closer as N grows; here the
/// closest gap stays within 0.6-1.0 radius whatever N.
fn particle_lattice(out: &mut dyn Write) -> Result<(), String> {
    growth_header(out)?;
    for scale in [0.5, 1.0, 2.0] {
        let (mut sc, proto) = stretched_cage(scale)?;
        sc.particles = lattice_particles(&sc, &proto, 2.8, 0.1);
        scenario_row(out, &sc)?;
    }
    Ok(())
}

/// The step at a fixed particle density: the cage of scenarios/cage.toml stretched along x
/// (its electrodes with it) to 0.5, 1 and 2 mm on 48 cells a millimetre, 500 particles a
/// millimetre of 1.2 cells radius, PD: every phase's growth with N where the mesh grows
/// with it, and the DLM's in one cluster that spans the box.
fn particle_density(out: &mut dyn Write) -> Result<(), String> {
    growth_header(out)?;
    for scale in [0.5, 1.0, 2.0] {
        let (mut sc, proto) = stretched_cage(scale)?;
        growth_row(out, &mut sc, &proto, (1000.0 * scale) as usize)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_lattice_fills_the_box_with_its_gaps() {
        let (sc, proto) = stretched_cage(0.5).unwrap();
        let ps = lattice_particles(&sc, &proto, 2.8, 0.1);
        // 0.5 x 0.5 x 1 mm, a = 25 um: floor((L - 2.6 a) / 2.8 a) + 1 = 7, 7, 14.
        assert_eq!(ps.len(), 7 * 7 * 14);
        let a = proto.radius;
        for p in &ps {
            for k in 0..3 {
                assert!(p.center[k] >= a && p.center[k] <= sc.domain.size[k] - a);
            }
        }
        // Neighbours 2.8 a apart, each moved by under 0.1 a per axis: the gap is at least
        // 2.8 a - 0.2 a - 2 a = 0.6 a, and the unjittered lattice's is 0.8 a.
        let gap = closest_gap(&ps);
        assert!((0.6..0.8).contains(&gap), "{gap}");
        let exact = closest_gap(&lattice_particles(&sc, &proto, 2.8, 0.0));
        assert!((exact - 0.8).abs() < 1e-9, "{exact}");
    }
}
