//! `depsim bench`: per-phase times of the potential solver on the DEP cage with one particle
//! (paper figure 8: a = 0.05 mm, eps_p = 1.5 at (0.35, 0.25, 0.40) mm): the cold solve with
//! its set-up (mesh, pattern, assembly, Dirichlet elimination, multigrid set-up, CG), the field
//! recovery, and a warm re-solve after the particle moved a tenth of a cell. Timings are
//! measurements, never assertions; the recorded numbers are docs/BENCHMARKS.md.

use crate::app::{AppError, DEFAULT_FIELD_SCENARIO};
use depsim::electrostatics::{scenario_spheres, Electrostatics, PotentialOptions};
use depsim::scenario::Scenario;
use rayon::prelude::*;
use std::time::Instant;

/// One measured repetition at one mesh.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Sample {
    pub cells: [usize; 3],
    pub dofs: usize,
    pub mesh_pattern: f64,
    pub assembly: f64,
    pub dirichlet: f64,
    pub multigrid_setup: f64,
    pub cold_solve: f64,
    pub cold_iterations: usize,
    /// Set-up plus cold solve: the number to compare with other libraries' "set-up included".
    pub cold_total: f64,
    pub recovery: f64,
    pub warm_update: f64,
    pub warm_solve: f64,
    pub warm_iterations: usize,
    pub warm_total: f64,
    pub threads: usize,
}

pub(crate) fn parse_cells(s: &str) -> Result<Vec<[usize; 3]>, AppError> {
    s.split(',')
        .map(|m| {
            let p: Vec<&str> = m.trim().split('x').collect();
            let bad = || {
                AppError::input(format!(
                    "--cells {s}: `{m}` is not NXxNYxNZ (e.g. 32x16x32), each 2..=256"
                ))
            };
            if p.len() != 3 {
                return Err(bad());
            }
            let mut c = [0usize; 3];
            for k in 0..3 {
                c[k] = p[k].parse().map_err(|_| bad())?;
                if !(2..=256).contains(&c[k]) {
                    return Err(bad());
                }
            }
            Ok(c)
        })
        .collect()
}

/// Measure one repetition.
pub fn measure(cells: [usize; 3]) -> Result<Sample, String> {
    let mut sc = Scenario::from_toml_str(DEFAULT_FIELD_SCENARIO).map_err(|e| e.to_string())?;
    sc.domain.cells = cells;
    let t0 = Instant::now();
    let mut es = Electrostatics::for_scenario(&sc, PotentialOptions::default())
        .map_err(|e| e.to_string())?;
    let t = Instant::now();
    let cold = es.solve(false).map_err(|e| e.to_string())?;
    let cold_solve = t.elapsed().as_secs_f64();
    let cold_total = t0.elapsed().as_secs_f64();
    let t = Instant::now();
    let field = es.field();
    let recovery = t.elapsed().as_secs_f64();
    drop(field);
    let mut sp = scenario_spheres(&sc);
    sp[0].center[0] += 0.1 * sc.domain.size[0] / cells[0] as f64;
    let t = Instant::now();
    let warm_update = es.set_particles(&sp).map_err(|e| e.to_string())?;
    let t1 = Instant::now();
    let warm = es.solve(true).map_err(|e| e.to_string())?;
    let warm_solve = t1.elapsed().as_secs_f64();
    let warm_total = t.elapsed().as_secs_f64();
    let s = &es.setup;
    Ok(Sample {
        cells,
        dofs: es.dofs(),
        mesh_pattern: s.mesh + s.pattern,
        assembly: s.assembly,
        dirichlet: s.dirichlet,
        multigrid_setup: s.multigrid,
        cold_solve,
        cold_iterations: cold.iterations,
        cold_total,
        recovery,
        warm_update,
        warm_solve,
        warm_iterations: warm.iterations,
        warm_total,
        threads: rayon::current_num_threads(),
    })
}

/// The middle entry after sorting (the upper one of an even count; NaN sorts last).
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `depsim bench --cells ... --repeat N [--json]`.
pub fn run(cells: &str, repeat: usize, json: bool) -> Result<(), AppError> {
    let meshes = parse_cells(cells)?;
    if repeat == 0 || repeat > 100 {
        return Err(AppError::input(format!(
            "--repeat {repeat}: allowed 1..=100"
        )));
    }
    let mut all = vec![];
    for &c in &meshes {
        for r in 0..repeat {
            eprintln!(
                "bench: {}x{}x{} cells, repetition {}/{repeat}",
                c[0],
                c[1],
                c[2],
                r + 1
            );
            all.push(measure(c).map_err(AppError::failed)?);
        }
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&all).unwrap());
        return Ok(());
    }
    println!("potential solver, DEP cage with one particle (a = 0.05 mm, eps_p = 1.5), rtol 1e-8, {} threads; median of {repeat} (min in brackets), seconds", rayon::current_num_threads());
    println!("| cells | P2 dofs | mesh+pattern | assembly | Dirichlet | multigrid set-up | cold CG (its) | cold total | field recovery | warm update | warm CG (its) | warm total |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|");
    for &c in &meshes {
        let s: Vec<&Sample> = all.iter().filter(|x| x.cells == c).collect();
        let f = |g: &dyn Fn(&Sample) -> f64| {
            let v: Vec<f64> = s.iter().map(|x| g(x)).collect();
            let mn = v.iter().cloned().fold(f64::INFINITY, f64::min);
            format!("{:.3} ({:.3})", median(v), mn)
        };
        println!(
            "| {}x{}x{} | {} | {} | {} | {} | {} | {} ({}) | {} | {} | {} | {} ({}) | {} |",
            c[0],
            c[1],
            c[2],
            s[0].dofs,
            f(&|x| x.mesh_pattern),
            f(&|x| x.assembly),
            f(&|x| x.dirichlet),
            f(&|x| x.multigrid_setup),
            f(&|x| x.cold_solve),
            s[0].cold_iterations,
            f(&|x| x.cold_total),
            f(&|x| x.recovery),
            f(&|x| x.warm_update),
            f(&|x| x.warm_solve),
            s[0].warm_iterations,
            f(&|x| x.warm_total),
        );
    }
    Ok(())
}

/// The coupled-step benchmark's scenario: the DEP cage of scenarios/cage.toml with a second
/// particle (a = 0.05 mm at (0.65, 0.25, 0.60) mm), MST force, `steps` steps of 1e-4 s, no
/// snapshots or checkpoints before the end, the given Stokes solver.
/// With `ac`, the AC case (issue 28): the same cage in a conducting liquid (eps_c = 78,
/// sigma_c = 1e-3 S/m) at 1 MHz, the electrodes in quadrature (x- 0, z- 90, x+ 180, z+ 270
/// degrees) at 40 V RMS, two lossy beads (eps_p = 2.55, sigma_p = 1e-2 S/m: K = 0.32 - 0.55 j),
/// so that eps_c Re K V^2 is about the real case's and the particles move alike; the complex
/// potential re-solved every step, the time-averaged MST force and torque (shell).
fn step_scenario(cells: [usize; 3], steps: usize, stokes: &str, ac: bool) -> String {
    let s = DEFAULT_FIELD_SCENARIO
        .replace(
            "cells = [32, 16, 32]",
            &format!("cells = [{}, {}, {}]", cells[0], cells[1], cells[2]),
        )
        .replace(
            "[time]",
            "[[particles]]\ncenter = [0.65e-3, 0.25e-3, 0.60e-3]\nradius = 0.05e-3\ndensity = 1000.0\npermittivity = 1.5\nconductivity = 0.0\n\n[time]",
        )
        .replace("[output]\nevery = 10", &format!("[output]\nevery = {steps}\ncheckpoint_every = 0"))
        .replace("\n[solver]\n", &format!("\n[solver]\nstokes = \"{stokes}\"\n"));
    let end = format!("end = {:e}", steps as f64 * 1e-4);
    let mut out = String::new();
    let mut phases = ["0.0", "180.0", "90.0", "270.0"].into_iter();
    let mut in_fluid = false;
    for line in s.lines() {
        if line.starts_with('[') {
            in_fluid = line.starts_with("[fluid]");
        }
        let key = line.split_whitespace().next().unwrap_or("");
        if line.starts_with("end = ") {
            out += &end;
        } else if ac && in_fluid && key == "permittivity" {
            out += "permittivity = 78.0";
        } else if ac && in_fluid && key == "conductivity" {
            out += "conductivity = 1.0e-3";
        } else if ac && key == "frequency" {
            out += "frequency = 1.0e6";
        } else if ac && key == "voltage" {
            out += &format!("voltage = 40.0\nphase = {}", phases.next().unwrap_or("0.0"));
        } else if ac && !in_fluid && key == "permittivity" {
            out += "permittivity = 2.55";
        } else if ac && !in_fluid && key == "conductivity" {
            out += "conductivity = 1.0e-2";
        } else {
            out += line;
        }
        out.push('\n');
    }
    out
}

/// One measured coupled run of `steps` steps.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StepSample {
    pub cells: [usize; 3],
    pub stokes_solver: String,
    /// "real" or "ac" (the complex potential, [`step_scenario`]).
    pub field: &'static str,
    /// Threads of the pool the run had.
    pub threads: usize,
    pub p2_nodes: usize,
    pub steps: usize,
    /// Seconds per step, whole and by phase (summary.json of the run, divided by the steps).
    pub per_step: f64,
    pub phases: depsim::simulation::RunTimes,
    pub setup: f64,
    /// Per step: potential CG, Stokes outer (MINRES or Uzawa) and inner iterations, DLM CG.
    pub potential_iterations: f64,
    pub stokes_outer: f64,
    pub stokes_inner: f64,
    /// Peak resident memory of the process so far (MB; /proc/self/status VmHWM).
    pub peak_rss_mb: f64,
    /// With `--threads`: the STREAM-like triad bandwidth [GB/s] on the same pool, measured
    /// just before this run (what the machine's memory gave in this round).
    pub stream_triad_gb_s: Option<f64>,
}

fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// Runs `depsim run` on the step scenario in a temporary folder and reads its summary.
pub fn measure_step(
    cells: [usize; 3],
    steps: usize,
    stokes: &str,
    ac: bool,
) -> Result<StepSample, String> {
    let field = if ac { "ac" } else { "real" };
    let dir = std::env::temp_dir().join(format!(
        "depsim-bench-step-{}-{}x{}x{}-{stokes}-{field}",
        std::process::id(),
        cells[0],
        cells[1],
        cells[2]
    ));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let scen = dir.join("scenario.toml");
    std::fs::write(&scen, step_scenario(cells, steps, stokes, ac)).map_err(|e| e.to_string())?;
    let out = dir.join("out");
    let _ = std::fs::remove_dir_all(&out);
    let args = crate::run::RunArgs {
        silent: true,
        ..crate::run::RunArgs::quiet_into(scen, out.clone())
    };
    crate::run::run(&args).map_err(|e| e.to_string())?;
    let text = std::fs::read_to_string(out.join("summary.json")).map_err(|e| e.to_string())?;
    let j: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
    let _ = std::fs::remove_dir_all(&dir);
    let n = j["steps"].as_f64().unwrap_or(f64::NAN);
    let mut ph: depsim::simulation::RunTimes =
        serde_json::from_value(j["seconds"]["phases"].clone())
            .map_err(|e| format!("summary.json seconds.phases: {e}"))?;
    for v in [
        &mut ph.potential,
        &mut ph.forces,
        &mut ph.stokes,
        &mut ph.advection,
        &mut ph.dlm,
        &mut ph.output,
        &mut ph.stokes_prepare,
        &mut ph.stokes_velocity,
        &mut ph.stokes_blocks,
        &mut ph.stokes_pressure,
    ] {
        *v /= n;
    }
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN) / n;
    let it = &j["iterations"];
    Ok(StepSample {
        cells,
        stokes_solver: stokes.to_string(),
        field,
        threads: rayon::current_num_threads(),
        p2_nodes: (2 * cells[0] + 1) * (2 * cells[1] + 1) * (2 * cells[2] + 1),
        steps: n as usize,
        per_step: j["seconds"]["per_step"].as_f64().unwrap_or(f64::NAN),
        phases: ph,
        setup: j["seconds"]["setup"].as_f64().unwrap_or(f64::NAN),
        potential_iterations: f(&it["potential"]),
        stokes_outer: f(&it["stokes_outer"]),
        stokes_inner: f(&it["stokes_inner"]),
        peak_rss_mb: peak_rss_mb(),
        stream_triad_gb_s: None,
    })
}

/// Thread counts of `--threads` (comma-separated, each 1..=256), or the pool's own count.
fn parse_threads(threads: Option<&str>) -> Result<Vec<usize>, AppError> {
    let Some(list) = threads else {
        return Ok(vec![rayon::current_num_threads()]);
    };
    list.split(',')
        .map(|t| match t.trim().parse::<usize>() {
            Ok(n) if (1..=256).contains(&n) => Ok(n),
            _ => Err(AppError::input(format!(
                "--threads {list}: \"{t}\" is not a thread count; allowed whole numbers 1..=256, comma-separated"
            ))),
        })
        .collect()
}

/// `depsim bench --step`: the coupled MST step with two particles, each mesh and solver; with
/// `threads`, each on pools of those sizes, `rounds` alternated rounds (the fastest and the
/// median reported, and the speed-up of each phase from the first count to the last).
pub fn run_step(
    cells: &str,
    steps: usize,
    solvers: &str,
    fields: &str,
    threads: Option<&str>,
    rounds: usize,
    json: bool,
) -> Result<(), AppError> {
    let meshes = parse_cells(cells)?;
    if !(1..=10_000).contains(&steps) {
        return Err(AppError::input(format!(
            "--steps {steps}: allowed 1..=10000"
        )));
    }
    let solvers: Vec<&str> = solvers.split(',').map(str::trim).collect();
    if let Some(bad) = solvers.iter().find(|s| {
        !matches!(
            **s,
            "gmres" | "minres" | "uzawa" | "minres-plain" | "minres-f64"
        )
    }) {
        return Err(AppError::input(format!(
            "--stokes {bad}: allowed \"gmres\", \"minres\", \"uzawa\", \"minres-plain\", \"minres-f64\", comma-separated"
        )));
    }
    let fields: Vec<&str> = fields.split(',').map(str::trim).collect();
    if let Some(bad) = fields.iter().find(|f| !matches!(**f, "real" | "ac")) {
        return Err(AppError::input(format!(
            "--field {bad}: allowed \"real\", \"ac\", comma-separated"
        )));
    }
    // Each Stokes solver with each field, alternated like the solvers.
    let cases: Vec<(&str, bool)> = solvers
        .iter()
        .flat_map(|&s| fields.iter().map(move |&f| (s, f == "ac")))
        .collect();
    let counts = parse_threads(threads)?;
    if threads.is_some() && !(1..=100).contains(&rounds) {
        return Err(AppError::input(format!(
            "--repeat {rounds}: allowed 1..=100 rounds with --step --threads"
        )));
    }
    let rounds = if threads.is_some() { rounds } else { 1 };
    // samples[(mesh, solver, count)]: one per round; the rounds alternate the solvers and
    // thread counts so that a slow spell of the machine falls on all of them alike. Meshes
    // outermost (in the order given): the peak memory column is the process's high-water
    // mark, so a mesh's rows show its own peak only when no larger mesh ran before.
    let mut samples: Vec<Vec<StepSample>> = vec![vec![]; meshes.len() * cases.len() * counts.len()];
    for (im, &c) in meshes.iter().enumerate() {
        for round in 0..rounds {
            for (is, &(s, ac)) in cases.iter().enumerate() {
                for (it, &t) in counts.iter().enumerate() {
                    eprintln!(
                        "bench: coupled step, {}x{}x{} cells, {s}, {} field, {steps} steps, {t} threads, round {}/{rounds}",
                        c[0], c[1], c[2], if ac { "AC" } else { "real" }, round + 1
                    );
                    let sample = if threads.is_some() {
                        // The machine's bandwidth on the same pool just before the run: the
                        // phases' speed-up is read against what the memory gave that round.
                        let (_, triad) = stream(t)?;
                        let mut sample = with_threads(t, || measure_step(c, steps, s, ac))?
                            .map_err(AppError::failed)?;
                        sample.stream_triad_gb_s = Some(triad);
                        sample
                    } else {
                        measure_step(c, steps, s, ac).map_err(AppError::failed)?
                    };
                    samples[(im * cases.len() + is) * counts.len() + it].push(sample);
                }
            }
        }
    }
    // The fastest round of each (by the whole step) and the median of each phase.
    // Its peak memory is the first round's: the process's high-water mark only grows, and
    // later rounds inherit what the other thread counts' runs of the mesh reached.
    let fastest: Vec<StepSample> = samples
        .iter()
        .map(|v| {
            let mut f = v
                .iter()
                .min_by(|a, b| a.per_step.total_cmp(&b.per_step))
                .expect("one round at least")
                .clone();
            f.peak_rss_mb = v[0].peak_rss_mb;
            f
        })
        .collect();
    if json {
        let all: Vec<serde_json::Value> = samples
            .iter()
            .zip(&fastest)
            .map(|(v, f)| serde_json::json!({"fastest": f, "rounds": v}))
            .collect();
        println!("{}", serde_json::to_string_pretty(&all).unwrap());
        return Ok(());
    }
    println!(
        "coupled step, DEP cage with two particles (a = 0.05 mm), MST force, dt = 1e-4 s, mean of {steps} steps from rest; seconds per step{}",
        if rounds > 1 {
            format!(", the fastest of {rounds} alternated rounds")
        } else {
            String::new()
        }
    );
    println!("| cells | P2 nodes | Stokes solver | field | threads | step | potential | MST | Stokes | (prepare / velocity pre. / of it blocks / pressure pre.) | advection | DLM | output | potential its | Stokes its (outer/inner) | set-up | peak RSS (MB) |");
    println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|");
    for s in &fastest {
        let ph = &s.phases;
        println!(
            "| {}x{}x{} | {} | {} | {} | {} | {:.3} | {:.3} | {:.4} | {:.3} | {:.3} / {:.3} / {:.3} / {:.3} | {:.3} | {:.4} | {:.3} | {:.1} | {:.1} / {:.1} | {:.2} | {:.0} |",
            s.cells[0], s.cells[1], s.cells[2], s.p2_nodes, s.stokes_solver, s.field, s.threads, s.per_step, ph.potential, ph.forces,
            ph.stokes, ph.stokes_prepare, ph.stokes_velocity, ph.stokes_blocks, ph.stokes_pressure, ph.advection, ph.dlm, ph.output,
            s.potential_iterations, s.stokes_outer, s.stokes_inner, s.setup, s.peak_rss_mb
        );
    }
    type Phase = fn(&StepSample) -> f64;
    let phases: [(&str, Phase); 5] = [
        ("step", |s| s.per_step),
        ("potential", |s| s.phases.potential),
        ("Stokes", |s| s.phases.stokes),
        ("advection", |s| s.phases.advection),
        ("DLM", |s| s.phases.dlm),
    ];
    if counts.len() > 1 {
        let (t0, t1) = (counts[0], *counts.last().unwrap());
        let phase_median = |v: &[StepSample], g: Phase| median(v.iter().map(g).collect());
        println!();
        println!("| cells | Stokes solver | phase | {t0} threads: fastest / median [s] | {t1} threads: fastest / median [s] | speed-up: fastest / median |");
        println!("|---|---|---|---|---|---|");
        for (im, &c) in meshes.iter().enumerate() {
            for (is, &(s, ac)) in cases.iter().enumerate() {
                let s = if ac {
                    format!("{s}, AC")
                } else {
                    s.to_string()
                };
                let k = (im * cases.len() + is) * counts.len();
                let (a, b) = (&samples[k], &samples[k + counts.len() - 1]);
                for (name, g) in phases {
                    // Each phase's fastest round on its own (the phases of one round are
                    // not all at their fastest together).
                    let fa = a.iter().map(g).fold(f64::INFINITY, f64::min);
                    let fb = b.iter().map(g).fold(f64::INFINITY, f64::min);
                    let (ma, mb) = (phase_median(a, g), phase_median(b, g));
                    println!(
                        "| {}x{}x{} | {s} | {name} | {fa:.4} / {ma:.4} | {fb:.4} / {mb:.4} | {:.2} / {:.2} |",
                        c[0], c[1], c[2], fa / fb, ma / mb
                    );
                }
                // The bandwidth measured before each of the same rounds: its best (highest)
                // and median, and the gain of the second count over the first, to read the
                // phases' speed-up against.
                let bw = |v: &[StepSample]| -> Vec<f64> {
                    v.iter().filter_map(|s| s.stream_triad_gb_s).collect()
                };
                let (ba, bb) = (bw(a), bw(b));
                if !ba.is_empty() && !bb.is_empty() {
                    let best = |x: &[f64]| x.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let (xa, xb) = (best(&ba), best(&bb));
                    let (ma, mb) = (median(ba), median(bb));
                    println!(
                        "| {}x{}x{} | {s} | STREAM triad [GB/s], before each round | {xa:.1} / {ma:.1} | {xb:.1} / {mb:.1} | {:.2} / {:.2} |",
                        c[0], c[1], c[2], xb / xa, mb / ma
                    );
                }
            }
        }
    }
    // Growth of each phase with the number of nodes between consecutive meshes (same solver
    // and thread count, fastest rounds).
    for &(solver, ac) in &cases {
        let field = if ac { "ac" } else { "real" };
        for &t in &counts {
            let v: Vec<&StepSample> = fastest
                .iter()
                .filter(|s| s.stokes_solver == *solver && s.field == field && s.threads == t)
                .collect();
            for w in v.windows(2) {
                let r = (w[1].p2_nodes as f64 / w[0].p2_nodes as f64).ln();
                let g = |f: Phase| (f(w[1]) / f(w[0])).ln() / r;
                println!(
                    "growth exponent ({solver}, {field}, {t} threads) {}x{}x{} -> {}x{}x{}: step {:.2}, potential {:.2}, Stokes {:.2}, advection {:.2}, DLM {:.2}",
                    w[0].cells[0], w[0].cells[1], w[0].cells[2], w[1].cells[0], w[1].cells[1], w[1].cells[2],
                    g(phases[0].1), g(phases[1].1), g(phases[2].1), g(phases[3].1), g(phases[4].1)
                );
            }
        }
    }
    Ok(())
}

/// `depsim bench --stokes-cold`: one cold generalised Stokes solve per mesh and solver
/// ([`bench_one`]: alpha h^2/nu = 10, rtol 1e-8, set-up included), fastest of `repeat`.
pub fn run_stokes_cold(cells: &str, repeat: usize, json: bool) -> Result<(), AppError> {
    use depsim::stokes::{StokesMethod, StokesOptions};
    let meshes = parse_cells(cells)?;
    let mut rows = Vec::new();
    for &c in &meshes {
        for method in [StokesMethod::Minres, StokesMethod::Uzawa] {
            let mut best: Option<(f64, depsim::stokes::StokesInfo)> = None;
            for _ in 0..repeat.max(1) {
                let opts = StokesOptions {
                    method,
                    ..StokesOptions::default()
                };
                let (setup, info) =
                    bench_one(c, opts).map_err(|e| AppError::failed(e.to_string()))?;
                if best
                    .as_ref()
                    .is_none_or(|b| setup + info.seconds < b.0 + b.1.seconds)
                {
                    best = Some((setup, info));
                }
            }
            let (setup, info) = best.unwrap();
            rows.push(serde_json::json!({
                "cells": c, "method": format!("{method:?}"),
                "dofs": 3 * (2 * c[0] + 1) * (2 * c[1] + 1) * (2 * c[2] + 1) + (c[0] + 1) * (c[1] + 1) * (c[2] + 1),
                "setup_s": setup, "solve_s": info.seconds, "total_s": setup + info.seconds,
                "outer_iterations": info.outer_iterations, "inner_iterations": info.inner_iterations,
                "residual": info.residual, "threads": rayon::current_num_threads(),
            }));
        }
    }
    if json {
        println!("{}", serde_json::to_string(&rows).unwrap());
    } else {
        println!("| cells | dofs | solver | set-up [s] | solve [s] | total [s] | iterations (outer / inner) |");
        println!("|---|---|---|---|---|---|---|");
        for r in &rows {
            println!(
                "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {} / {} |",
                cells_name(&r["cells"]),
                r["dofs"],
                r["method"].as_str().unwrap_or(""),
                r["setup_s"].as_f64().unwrap_or(0.0),
                r["solve_s"].as_f64().unwrap_or(0.0),
                r["total_s"].as_f64().unwrap_or(0.0),
                r["outer_iterations"],
                r["inner_iterations"]
            );
        }
    }
    Ok(())
}

/// `NXxNYxNZ` of a JSON array of three cell counts.
fn cells_name(c: &serde_json::Value) -> String {
    let c: Vec<String> = c
        .as_array()
        .map(|a| a.iter().map(|v| v.to_string()).collect())
        .unwrap_or_default();
    c.join("x")
}

/// Run `f` on a pool of `threads` threads.
fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> Result<T, AppError> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map(|pool| pool.install(f))
        .map_err(|e| AppError::failed(format!("thread pool of {threads}: {e}")))
}

/// Fastest of `repeat` timings of `f`, seconds.
fn best_of(repeat: usize, mut f: impl FnMut()) -> f64 {
    (0..repeat.max(1))
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

/// STREAM-like bandwidths [GB/s] on `threads` threads: copy (a = b, 16 bytes per entry) and
/// triad (a = b + s c, 24 bytes per entry), 2^24 entries per array (128 MB, far beyond the
/// caches), fastest of 5; rayon over fixed chunks.
fn stream(threads: usize) -> Result<(f64, f64), AppError> {
    with_threads(threads, || {
        let n = 1usize << 24;
        let mut a = vec![0.0f64; n];
        let b = vec![1.0f64; n];
        let c = vec![2.0f64; n];
        let chunk = n / 64;
        let copy = best_of(5, || {
            a.par_chunks_mut(chunk)
                .zip(b.par_chunks(chunk))
                .for_each(|(a, b)| a.copy_from_slice(b));
        });
        let triad = best_of(5, || {
            a.par_chunks_mut(chunk)
                .zip(b.par_chunks(chunk).zip(c.par_chunks(chunk)))
                .for_each(|(a, (b, c))| {
                    for ((x, y), z) in a.iter_mut().zip(b).zip(c) {
                        *x = y + 3.0 * z;
                    }
                });
        });
        std::hint::black_box(&a);
        (16.0 * n as f64 / copy / 1e9, 24.0 * n as f64 / triad / 1e9)
    })
}

/// `depsim bench --limits`: the machine's memory bandwidth (STREAM-like copy and triad), the
/// two kernels every solver phase is built from (the potential's CSR product, the fused
/// 3-vector velocity pass) against it, and each on one and on two threads, with the cold
/// potential and Stokes solves: how far from the hardware limit and how well two threads pay.
pub fn run_limits(cells: &str, json: bool) -> Result<(), AppError> {
    use depsim::stokes::{
        bench_velocity_matrix, velocity_pass, velocity_pass_planar, StokesOptions,
    };
    let meshes = parse_cells(cells)?;
    let max_threads = rayon::current_num_threads().max(1);
    let counts: Vec<usize> = if max_threads > 1 {
        vec![1, max_threads]
    } else {
        vec![1]
    };
    let mut out = serde_json::json!({"threads": counts, "stream": [], "meshes": []});
    for &t in &counts {
        let (copy, triad) = stream(t)?;
        out["stream"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"threads": t, "copy_gb_s": copy, "triad_gb_s": triad}));
    }
    for &c in &meshes {
        let mut sc = Scenario::from_toml_str(DEFAULT_FIELD_SCENARIO)
            .map_err(|e| AppError::failed(e.to_string()))?;
        sc.domain.cells = c;
        let es = Electrostatics::for_scenario(&sc, PotentialOptions::default())
            .map_err(|e| AppError::failed(e.to_string()))?;
        let ap = es.system_matrix().clone();
        drop(es);
        let av = bench_velocity_matrix(c).map_err(|e| AppError::failed(e.to_string()))?;
        let mut rows = vec![];
        for &t in &counts {
            let r = with_threads(t, || -> Result<serde_json::Value, String> {
                let n = ap.nrows;
                let x: Vec<f64> = (0..n).map(|i| (i % 97) as f64 * 0.01).collect();
                let mut y = vec![0.0; n];
                let pot_mv = best_of(20, || ap.matvec(&x, &mut y));
                let nv = av.nrows;
                let x3: Vec<f64> = (0..3 * nv).map(|i| (i % 89) as f64 * 0.01).collect();
                let mut y3 = vec![0.0; 3 * nv];
                let vel = best_of(20, || velocity_pass(&av, &x3, &mut y3));
                let planar = best_of(20, || velocity_pass_planar(&av, &x3, &mut y3));
                // The MINRES preconditioner's polynomial (degree 4: three passes), f64 with
                // separate passes against single precision fused.
                let mut pb = depsim::stokes::PolynomialBench::new(av.clone(), 4)
                    .ok_or("the velocity matrix has no compact copy")?;
                let poly64 = best_of(20, || pb.apply_f64(&x3, &mut y3));
                let poly32 = best_of(20, || pb.apply_compact(&x3, &mut y3));
                // Three potential samples (cold with set-up, then the warm re-solve): fastest.
                let samples = (0..3).map(|_| measure(c)).collect::<Result<Vec<_>, _>>()?;
                let fastest =
                    |g: fn(&Sample) -> f64| samples.iter().map(g).fold(f64::INFINITY, f64::min);
                let (cold, warm) = (fastest(|s| s.cold_total), fastest(|s| s.warm_total));
                // The time loop's solver (StokesOptions::default() is Uzawa, the reference).
                let opts = StokesOptions {
                    method: depsim::stokes::StokesMethod::Minres,
                    ..StokesOptions::default()
                };
                let (setup, info) = bench_one(c, opts).map_err(|e| e.to_string())?;
                Ok(serde_json::json!({
                    "threads": t,
                    "potential_matvec_s": pot_mv,
                    "potential_matvec_bytes": 12 * ap.vals.len() + 16 * n,
                    "potential_matvec_flops": 2 * ap.vals.len(),
                    "velocity_pass_s": vel,
                    "velocity_pass_bytes": 12 * av.vals.len() + 48 * nv,
                    "velocity_pass_flops": 6 * av.vals.len(),
                    // The same pass on the components as stored (the kernel before the
                    // interleaved one): the same bytes and flops counted.
                    "velocity_pass_planar_s": planar,
                    "velocity_pass_planar_bytes": 12 * av.vals.len() + 48 * nv,
                    "velocity_pass_planar_flops": 6 * av.vals.len(),
                    // Three passes; each also reads and writes the Chebyshev vectors (f64: the
                    // interleaved copy 56, the product 24, the update 56 bytes per row; fused:
                    // iterate 32 + 32, d 48, r 24, D^{-1} 8).
                    "polynomial_f64_s": poly64,
                    "polynomial_f64_bytes": 3 * (12 * av.vals.len() + 136 * nv),
                    "polynomial_f64_flops": 3 * (6 * av.vals.len() + 15 * nv),
                    "polynomial_compact_s": poly32,
                    "polynomial_compact_bytes": 3 * (pb.compact_bytes() + 144 * nv),
                    "polynomial_compact_flops": 3 * (6 * av.vals.len() + 15 * nv),
                    "potential_cold_total_s": cold,
                    "potential_warm_total_s": warm,
                    "stokes_cold_total_s": setup + info.seconds,
                }))
            })?
            .map_err(AppError::failed)?;
            rows.push(r);
        }
        out["meshes"]
            .as_array_mut()
            .unwrap()
            .push(serde_json::json!({"cells": c, "potential_dofs": ap.nrows, "velocity_dofs": 3 * av.nrows, "runs": rows}));
    }
    if json {
        println!("{out}");
        return Ok(());
    }
    let f = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    let mesh_name = |m: &serde_json::Value| cells_name(&m["cells"]);
    println!("| threads | STREAM copy [GB/s] | STREAM triad [GB/s] |");
    println!("|---|---|---|");
    for s in out["stream"].as_array().unwrap() {
        println!(
            "| {} | {:.1} | {:.1} |",
            s["threads"],
            f(&s["copy_gb_s"]),
            f(&s["triad_gb_s"])
        );
    }
    let triad_max = out["stream"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| f(&s["triad_gb_s"]))
        .fold(0.0, f64::max);
    println!();
    println!("| cells | threads | kernel | time [ms] | bytes [MB] | GB/s | share of the best triad | GFLOP/s |");
    println!("|---|---|---|---|---|---|---|---|");
    for m in out["meshes"].as_array().unwrap() {
        for r in m["runs"].as_array().unwrap() {
            for (name, key) in [
                ("potential CSR product", "potential_matvec"),
                (
                    "velocity 3-vector pass (interleaved, AVX2)",
                    "velocity_pass",
                ),
                (
                    "velocity 3-vector pass (as stored, before)",
                    "velocity_pass_planar",
                ),
                (
                    "Chebyshev polynomial, degree 4, f64 (before)",
                    "polynomial_f64",
                ),
                (
                    "Chebyshev polynomial, degree 4, f32 fused",
                    "polynomial_compact",
                ),
            ] {
                let t = f(&r[format!("{key}_s")]);
                let b = f(&r[format!("{key}_bytes")]);
                let fl = f(&r[format!("{key}_flops")]);
                println!(
                    "| {} | {} | {name} | {:.2} | {:.1} | {:.1} | {:.0} % | {:.2} |",
                    mesh_name(m),
                    r["threads"],
                    1e3 * t,
                    b / 1e6,
                    b / t / 1e9,
                    100.0 * b / t / 1e9 / triad_max,
                    fl / t / 1e9
                );
            }
        }
    }
    println!();
    println!(
        "| cells | phase | 1 thread [s] | {} threads [s] | speed-up |",
        counts.last().unwrap()
    );
    println!("|---|---|---|---|---|");
    for m in out["meshes"].as_array().unwrap() {
        let runs = m["runs"].as_array().unwrap();
        let (a, b) = (&runs[0], runs.last().unwrap());
        for (name, key) in [
            ("potential CSR product", "potential_matvec_s"),
            ("velocity 3-vector pass", "velocity_pass_s"),
            (
                "potential cold solve, set-up included",
                "potential_cold_total_s",
            ),
            ("potential warm re-solve", "potential_warm_total_s"),
            (
                "Stokes cold solve (MINRES), set-up included",
                "stokes_cold_total_s",
            ),
        ] {
            println!(
                "| {} | {name} | {:.4} | {:.4} | {:.2} |",
                mesh_name(m),
                f(&a[key]),
                f(&b[key]),
                f(&a[key]) / f(&b[key])
            );
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// The Stokes benchmark problem of `depsim bench --stokes-cold` and `--limits`.

use depsim::mesh::Mesh;
use depsim::stokes::{load_vector, Stokes, StokesError, StokesInfo, StokesOptions};

/// The load of the Stokes benchmarks (N/m^3) in the box `size`: smooth, not divergence-free.
pub fn bench_force(size: [f64; 3], x: [f64; 3]) -> [f64; 3] {
    use std::f64::consts::PI;
    let f0 = 1e3;
    let (a, b, c) = (
        PI * x[0] / size[0],
        PI * x[1] / size[1],
        PI * x[2] / size[2],
    );
    [
        f0 * a.sin() * b.cos() * c.sin(),
        f0 * (2.0 * a).cos() * c.sin(),
        f0 * (a + 0.5 * b).cos() * (2.0 * c).cos(),
    ]
}

/// One cold solve of the benchmark problem (1 x 0.5 x 1 mm, alpha h^2/nu = 10 with h = Lx/nx,
/// [`bench_force`], rtol 1e-8): (set-up seconds, the solve's report).
pub fn bench_one(cells: [usize; 3], opts: StokesOptions) -> Result<(f64, StokesInfo), StokesError> {
    let size = [1e-3, 0.5e-3, 1e-3];
    let mesh = Mesh::uniform(size, cells);
    let nu = 1e-3;
    let h = size[0] / cells[0] as f64;
    let t = Instant::now();
    let mut s = Stokes::new(&mesh, 10.0 * nu / (h * h), nu, opts)?;
    let setup = t.elapsed().as_secs_f64();
    let load = load_vector(&mesh, &|x| bench_force(size, x));
    let n2 = mesh.n_p2();
    let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
    let mut p = vec![0.0; mesh.n_p1()];
    let info = s.solve(&load, &mut u, &mut p)?;
    Ok((setup, info))
}

/// Times the solver at `cells` on a 1 mm x 0.5 mm x 1 mm box with nu = 1e-3 Pa s and
/// alpha = 10 nu / h^2 (h = 1 mm / `cells[0]`), rtol 1e-8: set-up, a cold solve (zero initial
/// guess, smooth body force of 1e3 N/m^3) and a warm re-solve after perturbing f by 1e-3,
/// for each option set. The solvers are built side by side and their solves interleaved,
/// three rounds, keeping the fastest of each (the build machine is shared, so timings of
/// separate runs are not comparable). One line per option set.
pub fn bench_cold(cells: [usize; 3], configs: &[StokesOptions]) -> String {
    let size = [1e-3, 0.5e-3, 1e-3];
    let mesh = Mesh::uniform(size, cells);
    let nu = 1e-3;
    let h = size[0] / cells[0] as f64;
    let alpha = 10.0 * nu / (h * h);
    let mut solvers = Vec::new();
    for opts in configs {
        let t = Instant::now();
        match Stokes::new(&mesh, alpha, nu, opts.clone()) {
            Ok(s) => solvers.push((s, t.elapsed().as_secs_f64())),
            Err(e) => return format!("set-up failed: {e}"),
        }
    }
    let force = |x: [f64; 3]| bench_force(size, x);
    let load = load_vector(&mesh, &force);
    let n2 = mesh.n_p2();
    let mut f2 = load.clone();
    for c in &mut f2 {
        for (i, x) in c.iter_mut().enumerate() {
            *x *= 1.0 + 1e-3 * ((i as f64) * 0.37).sin();
        }
    }
    type Best = Option<Result<StokesInfo, StokesError>>;
    let keep = |best: &mut Best, new: Result<StokesInfo, StokesError>| {
        let better = match (&*best, &new) {
            (None, _) => true,
            (Some(Ok(b)), Ok(n)) => n.seconds < b.seconds,
            (Some(Err(_)), _) => false,
            (Some(Ok(_)), Err(_)) => true,
        };
        if better {
            *best = Some(new);
        }
    };
    let mut best: Vec<(Best, Best)> = (0..solvers.len()).map(|_| (None, None)).collect();
    for _ in 0..3 {
        for ((s, _), (cold, warm)) in solvers.iter_mut().zip(best.iter_mut()) {
            let mut u = [vec![0.0; n2], vec![0.0; n2], vec![0.0; n2]];
            let mut p = vec![0.0; mesh.n_p1()];
            keep(cold, s.solve(&load, &mut u, &mut p));
            keep(warm, s.solve(&f2, &mut u, &mut p));
        }
    }
    let fmt = |r: &Best| {
        match r.as_ref().unwrap() {
        Ok(i) => format!(
            "{:.3} s (velocity solves {:.3} s, pressure preconditioner {:.3} s), {} outer / {} inner iterations, {} restarts, residual {:.2e}, divergence {:.2e}",
            i.seconds, i.inner_seconds, i.pressure_seconds, i.outer_iterations, i.inner_iterations, i.restarts, i.residual, i.divergence
        ),
        Err(e) => format!("failed: {e}"),
    }
    };
    let mut out = String::new();
    for ((s, setup), (cold, warm)) in solvers.iter().zip(&best) {
        let o = s.options();
        out += &format!(
            "Stokes {}x{}x{} cells, {} dofs, alpha h^2/nu = 10, {:?} (Chebyshev degree {}, ratio {}), {:?}{}, inner_rtol {:.0e}, {} threads: set-up {:.3} s; cold: {}; warm (f x (1 + 1e-3 noise)): {} (fastest of 3)\n",
            cells[0],
            cells[1],
            cells[2],
            3 * n2 + mesh.n_p1(),
            o.method,
            o.cheb_degree,
            o.cheb_ratio,
            o.inner_preconditioner,
            if o.block_inner { " block" } else { " per component" },
            o.inner_rtol,
            rayon::current_num_threads(),
            setup,
            fmt(cold),
            fmt(warm)
        );
    }
    out
}
