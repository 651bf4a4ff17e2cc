//! `depsim bench`: per-phase times of the potential solver on the DEP cage with one particle
//! (paper figure 8: a = 0.05 mm, eps_p = 1.5 at (0.35, 0.25, 0.40) mm): the cold solve with
//! its set-up (mesh, pattern, assembly, Dirichlet elimination, multigrid set-up, CG), the field
//! recovery, and a warm re-solve after the particle moved a tenth of a cell. Timings are
//! measurements, never assertions; the recorded numbers are docs/BENCHMARKS.md.

use crate::app::{AppError, DEFAULT_FIELD_SCENARIO};
use crate::electrostatics::{scenario_spheres, Electrostatics, PotentialOptions};
use crate::scenario::Scenario;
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

fn parse_cells(s: &str) -> Result<Vec<[usize; 3]>, AppError> {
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

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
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
