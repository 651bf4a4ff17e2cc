//! `depsim run`: the time loop. Each step solves the potential with the particles where they
//! are (warm-started; MST only), computes the electric force by the chosen model, and advances
//! flow and particles by one Marchuk-Yanenko step ([`crate::flow`]).
//!
//! Output folder: `trajectories.csv` (rewritten whole at every output interval, so it is
//! always complete), `flow_NNNNNN.vtu` snapshots with `flow.pvd`, and `summary.json` (the
//! scenario, timings per phase, iteration counts, the final state and fate of every particle,
//! the closest approach; on a failed solve `"status": "failed"` with the step, phase and
//! message, written before the command exits).

use crate::app::{check_out_dir, load_scenario, write_whole, AppError};
use crate::electrostatics::{self, Electrostatics, FieldSolution, PotentialOptions};
use crate::fem::Sphere;
use crate::flow::{FlowParams, FlowSolver};
use crate::forces::{ElectricForces, ForceParticle, MstOptions};
use crate::output::vtu::{write_pvd, write_vtu, PointData};
use crate::particles::{norm, sub, RigidBody, Wrench};
use crate::scenario::{ForceModel, Scenario};
use indicatif::{ProgressBar, ProgressStyle};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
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
}

/// Seconds per phase of the whole run.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct RunTimes {
    pub potential: f64,
    pub forces: f64,
    pub stokes: f64,
    pub advection: f64,
    pub dlm: f64,
    pub output: f64,
}

/// The electric force stage of a run.
enum Electric {
    None,
    /// Point dipole from the particle-free field (solved once).
    Pd {
        es0: Box<Electrostatics>,
    },
    /// Maxwell stress from the field with the particles, re-solved every step.
    Mst {
        es: Box<Electrostatics>,
        es0: Box<Electrostatics>,
    },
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
    sc: &Scenario,
    bodies: &[RigidBody],
    forces: &ElectricForces,
    times: &mut RunTimes,
    spurious_torque: &mut f64,
) -> Result<(Vec<Wrench>, usize), String> {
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
        Electric::Pd { es0 } => {
            let f0 = es0.field();
            let t1 = Instant::now();
            times.potential += t1.duration_since(t0).as_secs_f64();
            let r = pd_only(&fp, &f0, eps_c, forces)?;
            times.forces += t1.elapsed().as_secs_f64();
            Ok((r, 0))
        }
        Electric::Mst { es, es0 } => {
            es.set_particles(&spheres_of(sc, bodies))
                .map_err(|e| format!("potential (particles moved): {e}"))?;
            let info = es.solve(true).map_err(|e| format!("potential: {e}"))?;
            let field = es.field();
            let f0 = es0.field();
            let t1 = Instant::now();
            times.potential += t1.duration_since(t0).as_secs_f64();
            let r = forces
                .compute(&fp, &field, &f0, eps_c)
                .map_err(|e| format!("electric force: {e}"))?;
            times.forces += t1.elapsed().as_secs_f64();
            // A concentric (homogeneous or shelled) sphere in a real field feels no electric
            // torque: rotating it about its centre changes nothing, so the energy and the
            // torque do not depend on the angle. What the surface rule gives is discretisation
            // error (largest next to electrode edges on coarse meshes: 118 rad/s of spin on the
            // default run's particle resting at an edge); it is reported, not applied.
            for (f, b) in r.iter().zip(bodies) {
                let fa = norm(f.force_mst) * b.radius;
                if fa > 0.0 {
                    *spurious_torque = spurious_torque.max(norm(f.torque_mst) / fa);
                }
            }
            Ok((
                r.iter().map(|f| (f.force_mst, [0.0; 3])).collect(),
                info.iterations,
            ))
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

/// Where a particle ended.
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
    if d < 0.1 * size[0].min(size[2]) && speed < 0.05 * speed_scale {
        return "at the centre (xz)".into();
    }
    "still moving".into()
}

/// `depsim run`.
pub fn run(args: &RunArgs) -> Result<(), AppError> {
    let (mut sc, stem) = load_scenario(args.scenario.as_deref(), DEFAULT_RUN_SCENARIO)?;
    if let Some(f) = args.force {
        sc.solver.force = f;
    }
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{stem}-run")));
    check_out_dir(&out, args.overwrite)?;
    crate::resources::check_memory(&sc, crate::resources::RUN_BYTES_PER_NODE, "run")
        .map_err(AppError::input)?;
    for w in sc.warnings() {
        eprintln!("warning: {w}");
    }
    if sc.solver.force != ForceModel::None && crate::electrostatics::needs_complex(&sc) {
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
    let t_start = Instant::now();
    let mesh = electrostatics::scenario_mesh(&sc).map_err(|e| AppError::input(e.to_string()))?;
    let mut params = FlowParams::new(sc.fluid.density, sc.fluid.viscosity, sc.time.dt);
    params.gravity = sc.gravity;
    let mut flow =
        FlowSolver::new(mesh, params).map_err(|e| AppError::failed(format!("set-up: {e}")))?;
    flow.set_wall_motion(&sc.walls);
    let mut bodies: Vec<RigidBody> = sc
        .particles
        .iter()
        .map(|p| RigidBody::new(p.center, p.radius, p.density))
        .collect();
    let field_err = |e: electrostatics::FieldError| match e {
        electrostatics::FieldError::Input(m) => AppError::input(m),
        other => AppError::failed(other.to_string()),
    };
    let mut electric = match sc.solver.force {
        ForceModel::None => Electric::None,
        model => {
            let mut free = sc.clone();
            free.particles.clear();
            let mut es0 = Electrostatics::for_scenario(&free, PotentialOptions::default())
                .map_err(field_err)?;
            es0.solve(false)
                .map_err(|e| AppError::failed(format!("particle-free potential: {e}")))?;
            if model == ForceModel::Pd {
                Electric::Pd { es0: Box::new(es0) }
            } else {
                let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default())
                    .map_err(field_err)?;
                es.solve(false)
                    .map_err(|e| AppError::failed(format!("potential with the particles: {e}")))?;
                Electric::Mst {
                    es: Box::new(es),
                    es0: Box::new(es0),
                }
            }
        }
    };
    let forces =
        ElectricForces::new(MstOptions::default()).map_err(|e| AppError::failed(e.to_string()))?;
    let setup = t_start.elapsed().as_secs_f64();
    std::fs::create_dir_all(&out)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;

    let n_steps = (sc.time.end / sc.time.dt).round().max(1.0) as usize;
    let every = sc.output.every.max(1);
    let c = sc.domain.cells;
    println!(
        "{}: {}x{}x{} cells, {} particles, force = {}, {} steps of {:e} s",
        if sc.title.is_empty() {
            &stem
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
    println!(
        "set-up {setup:.2} s; collision barrier range {:.3e} m ({} cell)",
        flow.barrier().range,
        flow.params().barrier_cells
    );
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
        b
    };

    let mut csv = String::from("t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz\n");
    let mut times = RunTimes::default();
    // Largest |T_MST| / (|F_MST| a) seen: the torque is not applied (see electric_forces).
    let mut spurious_torque: f64 = 0.0;
    let mut iterations = Iterations::default();
    let mut pvd: Vec<(f64, String)> = Vec::new();
    let mut min_gap = f64::INFINITY;
    let mut hard_contacts = 0usize;
    let mut applied_last = vec![([0.0; 3], [0.0; 3]); bodies.len()];
    let rows = |csv: &mut String, t: f64, bodies: &[RigidBody], f: &[([f64; 3], [f64; 3])]| {
        for (i, b) in bodies.iter().enumerate() {
            let _ = writeln!(
                csv,
                "{t:.9e},{i},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e},{:.9e}",
                b.center[0], b.center[1], b.center[2], b.velocity[0], b.velocity[1], b.velocity[2],
                b.omega[0], b.omega[1], b.omega[2], f[i].0[0], f[i].0[1], f[i].0[2]
            );
        }
    };
    rows(&mut csv, 0.0, &bodies, &applied_last);
    let io = |e: std::io::Error| AppError::failed(format!("writing to {}: {e}", out.display()));
    let mut failure: Option<(usize, String)> = None;
    for step in 1..=n_steps {
        let (mut applied, pot_it) = match electric_forces(
            &mut electric,
            &sc,
            &bodies,
            &forces,
            &mut times,
            &mut spurious_torque,
        ) {
            Ok(v) => v,
            Err(e) => {
                failure = Some((step, e));
                break;
            }
        };
        iterations.potential += pot_it;
        for (a, p) in applied.iter_mut().zip(&sc.particles) {
            for k in 0..3 {
                a.0[k] += p.external_force[k];
                a.1[k] += p.external_torque[k];
            }
        }
        let report = match flow.step(&mut bodies, &applied) {
            Ok(r) => r,
            Err(e) => {
                failure = Some((step, e.to_string()));
                break;
            }
        };
        times.stokes += report.seconds.stokes;
        times.advection += report.seconds.advection;
        times.dlm += report.seconds.dlm;
        iterations.stokes_outer += report.stokes.outer_iterations;
        iterations.stokes_inner += report.stokes.inner_iterations;
        iterations.dlm += report.dlm.iterations;
        min_gap = min_gap.min(report.contact.min_gap);
        hard_contacts += report.hard_contacts;
        applied_last = applied;
        let t_out = Instant::now();
        rows(&mut csv, flow.time, &bodies, &applied_last);
        if step % every == 0 || step == n_steps {
            write_whole(&out.join("trajectories.csv"), csv.as_bytes()).map_err(io)?;
            let name = format!("flow_{step:06}.vtu");
            write_flow_vtu(&out.join(&name), &flow).map_err(io)?;
            pvd.push((flow.time, name));
            write_pvd(&out.join("flow.pvd"), &pvd).map_err(io)?;
        }
        times.output += t_out.elapsed().as_secs_f64();
        bar.set_message(format!("{:.4e} s", flow.time));
        bar.inc(1);
    }
    bar.finish_and_clear();
    write_whole(&out.join("trajectories.csv"), csv.as_bytes()).map_err(io)?;
    let speed_scale = bodies
        .iter()
        .map(|b| norm(b.velocity))
        .fold(1e-30, f64::max);
    let range = flow.barrier().range;
    let particles: Vec<serde_json::Value> = bodies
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
                "fate": fate(&sc, b, range, speed_scale),
            })
        })
        .collect();
    let steps_done = flow.steps;
    let wall = t_start.elapsed().as_secs_f64();
    let groups_json = {
        let (e0, l, g) = crate::params::groups(&sc);
        serde_json::json!({"E0": e0, "L": l, "particles": g})
    };
    let summary = serde_json::json!({
        "status": if failure.is_some() { "failed" } else { "completed" },
        "failure": failure.as_ref().map(|(s, m)| serde_json::json!({"step": s, "time": flow.time, "message": m})),
        "scenario": sc,
        "groups": groups_json,
        "steps": steps_done,
        "time": flow.time,
        "seconds": {"total": wall, "setup": setup, "per_step": if steps_done > 0 { (wall - setup) / steps_done as f64 } else { 0.0 }, "phases": times},
        "iterations": iterations,
        "mst_torque_not_applied": {"max_ratio_to_force_times_radius": spurious_torque},
        "collision_barrier": {"range_m": range, "factor": flow.barrier().factor, "closest_approach_m": min_gap, "hard_contacts": hard_contacts},
        "particles": particles,
    });
    write_whole(
        &out.join("summary.json"),
        serde_json::to_string_pretty(&summary)
            .expect("serialise")
            .as_bytes(),
    )
    .map_err(io)?;
    println!(
        "{} steps, t = {:.4e} s, {wall:.1} s ({:.3} s/step): potential {:.1} s, forces {:.1} s, Stokes {:.1} s, advection {:.1} s, DLM {:.1} s, output {:.1} s",
        steps_done,
        flow.time,
        if steps_done > 0 { (wall - setup) / steps_done as f64 } else { 0.0 },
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
        let (e0, _, g) = crate::params::groups(&sc);
        for p in &g {
            println!(
                "particle {}: beta = {:+.4}, U* = {:.3e} m/s, Re = {:.3e}, P1 = {:.3e}, P2 = {:.3e}, P3 = {:.3e}, P4 = {:.3e}, PE = {:.3e} (E0 = {:.3e} V/m)",
                p.id, p.beta, p.u_star, p.re, p.p1, p.p2, p.p3, p.p4, p.pe, e0
            );
        }
    }
    println!(
        "closest approach {:.3e} m (barrier range {:.3e} m), hard contacts {}; wrote {}",
        min_gap,
        range,
        hard_contacts,
        out.display()
    );
    if let Some((step, m)) = failure {
        return Err(AppError::failed(format!(
            "step {step} (t = {:.4e} s): {m}; the files written so far are complete (summary.json marks the run failed)",
            flow.time
        )));
    }
    Ok(())
}

/// Solver iteration totals of a run.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
struct Iterations {
    potential: usize,
    stokes_outer: usize,
    stokes_inner: usize,
    dlm: usize,
}

fn force_name(f: ForceModel) -> &'static str {
    match f {
        ForceModel::Mst => "mst",
        ForceModel::Pd => "pd",
        ForceModel::None => "none",
    }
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
