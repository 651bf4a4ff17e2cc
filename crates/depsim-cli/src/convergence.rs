//! `depsim convergence SCENARIO --cells 32x16x32,40x20x40 --dt 2e-4,1e-4,0.5e-4`: the paper's
//! figure 4. The scenario is run for every combination of mesh and time step, or for the
//! pairs given with `--runs` (the paper's own study: the three time steps on the first mesh,
//! the second mesh at 1e-4 s), each in its own folder under `--out` with the scenario file it
//! ran. `x_t.png` draws x(t) of one particle (the paper's "particle 1" is our id 0) for all of
//! them. `convergence.csv` and the first table printed give each run's largest difference in
//! x, y, z from the reference run (the finest mesh, at its smallest time step), with the
//! reference interpolated linearly in time; `convergence_pairs.csv` and the second table the
//! differences between neighbours: each time step against the next smaller one on the same
//! mesh, and each mesh against the next finer one at the same time step.
//!
//! A study takes hours: `--resume` continues one in an existing `--out`, reusing the runs that
//! are complete and resuming the others from their checkpoints (`depsim run --resume`).

use crate::app::{check_out_dir, lock_out_dir, AppError};
use crate::pictures::{parse_trajectories, Track};
use depsim::output::plot::{plot_lines, Curve, LinePlot};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Replaces the value of the first line `key = ...` (outside comments) by `value`.
fn override_key(text: &str, key: &str, value: &str) -> Result<String, String> {
    let mut out = String::with_capacity(text.len() + 64);
    let mut done = false;
    for line in text.lines() {
        let t = line.trim_start();
        let is_key = !done
            && t.strip_prefix(key)
                .is_some_and(|r| r.trim_start().starts_with('='));
        if is_key {
            let _ = writeln!(
                out,
                "{key} = {value}                 # set by depsim convergence"
            );
            done = true;
        } else {
            out += line;
            out.push('\n');
        }
    }
    if done {
        Ok(out)
    } else {
        Err(format!(
            "the scenario has no `{key} = ...` line to override"
        ))
    }
}

fn parse_dts(s: &str) -> Result<Vec<f64>, AppError> {
    s.split(',')
        .map(|v| {
            let x: f64 = v.trim().parse().map_err(|_| {
                AppError::input(format!("--dt {s}: `{v}` is not a number (s), e.g. 1e-4"))
            })?;
            if !(x.is_finite() && x > 0.0) {
                return Err(AppError::input(format!("--dt {s}: {v} must be > 0 (s)")));
            }
            Ok(x)
        })
        .collect()
}

/// The `--runs` list: `NXxNYxNZ@DT` pairs, comma-separated.
fn parse_runs(s: &str) -> Result<Vec<([usize; 3], f64)>, AppError> {
    s.split(',')
        .map(|item| {
            let (c, dt) = item.trim().split_once('@').ok_or_else(|| {
                AppError::input(format!(
                    "--runs {s}: `{item}` is not NXxNYxNZ@DT, e.g. 32x16x32@1e-4"
                ))
            })?;
            let cells = crate::bench::parse_cells(c)?;
            if cells.len() != 1 {
                return Err(AppError::input(format!(
                    "--runs {s}: `{item}` names more than one mesh"
                )));
            }
            let dt = parse_dts(dt)?;
            Ok((cells[0], dt[0]))
        })
        .collect()
}

/// Largest |a - b| per component over the times of `a`, with `b` interpolated in time.
fn max_difference(a: &Track, b: &Track) -> [f64; 3] {
    let mut d = [0.0f64; 3];
    for (i, &t) in a.t.iter().enumerate() {
        for k in 0..3 {
            if let Some(r) = at(b, t, k) {
                d[k] = d[k].max((a.x[i][k] - r).abs());
            }
        }
    }
    d
}

/// One row of a difference table: printed (Markdown, `md` labels) and appended to `csv`.
fn difference_row(md: &str, csv_label: &str, d: [f64; 3], a: f64, csv: &mut String) {
    println!(
        "| {md} | {:.3e} | {:.3e} | {:.3e} | {:.4} |",
        d[0],
        d[1],
        d[2],
        d[0] / a
    );
    let _ = writeln!(
        csv,
        "{csv_label},{:e},{:e},{:e},{:e}",
        d[0],
        d[1],
        d[2],
        d[0] / a
    );
}

/// Linear interpolation of component `k` of the track at time `t` (None outside it).
fn at(tr: &Track, t: f64, k: usize) -> Option<f64> {
    let i = tr.t.partition_point(|&s| s < t);
    if i == tr.t.len() {
        return (tr
            .t
            .last()
            .is_some_and(|&e| (e - t).abs() <= 1e-9 * t.abs().max(1e-30)))
        .then(|| tr.x[i - 1][k]);
    }
    if i == 0 {
        return (tr.t[0] == t).then(|| tr.x[0][k]);
    }
    let (t0, t1) = (tr.t[i - 1], tr.t[i]);
    let u = (t - t0) / (t1 - t0);
    Some(tr.x[i - 1][k] + u * (tr.x[i][k] - tr.x[i - 1][k]))
}

/// What `depsim convergence` runs and where.
pub struct Study<'a> {
    pub scenario: &'a Path,
    pub cells: &'a str,
    pub dts: &'a str,
    /// Explicit `NXxNYxNZ@DT` pairs instead of every combination of `cells` and `dts`.
    pub runs: Option<&'a str>,
    pub particle: usize,
    pub out: &'a Path,
    pub overwrite: bool,
    /// Continue a study in `out`: reuse complete runs, resume the others.
    pub resume: bool,
}

/// Runs the study; see the module documentation.
pub fn run(study: &Study) -> Result<(), AppError> {
    let (scenario, particle, out) = (study.scenario, study.particle, study.out);
    let pairs: Vec<([usize; 3], f64)> = match study.runs {
        Some(r) => parse_runs(r)?,
        None => {
            let meshes = crate::bench::parse_cells(study.cells)?;
            let dts = parse_dts(study.dts)?;
            meshes
                .iter()
                .flat_map(|c| dts.iter().map(move |&dt| (*c, dt)))
                .collect()
        }
    };
    let (sc, text) = depsim::scenario::Scenario::from_file_with_text(scenario)
        .map_err(|e| AppError::input(e.to_string()))?;
    if particle >= sc.particles.len() {
        return Err(AppError::input(format!(
            "--particle {particle}: the scenario has particles 0..{}",
            sc.particles.len().saturating_sub(1)
        )));
    }
    // Validate every variant before running any.
    let mut cases = Vec::new();
    for &(c, dt) in &pairs {
        let t = override_key(&text, "cells", &format!("[{}, {}, {}]", c[0], c[1], c[2]))
            .and_then(|t| override_key(&t, "dt", &format!("{dt:e}")))
            .map_err(|e| AppError::input(format!("{}: {e}", scenario.display())))?;
        depsim::scenario::Scenario::from_toml_str(&t).map_err(|e| {
            AppError::input(format!(
                "{} with cells {}x{}x{}, dt {dt:e}: {e}",
                scenario.display(),
                c[0],
                c[1],
                c[2]
            ))
        })?;
        cases.push((c, dt, t));
    }
    if !study.resume {
        check_out_dir(out, study.overwrite)?;
    }
    let _lock = lock_out_dir(out, (!study.resume).then_some(study.overwrite))?;
    let mut results: Vec<(String, Track)> = Vec::new();
    for (c, dt, t) in &cases {
        let name = format!("{}x{}x{}_dt{dt:e}", c[0], c[1], c[2]);
        let dir = out.join(&name);
        std::fs::create_dir_all(&dir)
            .map_err(|e| AppError::failed(format!("{}: {e}", dir.display())))?;
        let file = dir.join("scenario.toml");
        let run_dir = dir.join("run");
        let checkpoint = run_dir.join(depsim::checkpoint::FILE);
        let mut args = crate::run::RunArgs::quiet_into(file.clone(), run_dir.clone());
        if study.resume && checkpoint.exists() {
            // The run's own scenario must be this case's (the run checks it against its
            // checkpoint too).
            let old = std::fs::read_to_string(&file).unwrap_or_default();
            if old != *t {
                return Err(AppError::input(format!(
                    "--resume: {} is not the scenario this study would run for {name} (another \
                     scenario, or the file was edited); use another --out, or --overwrite to \
                     start again",
                    file.display()
                )));
            }
            eprintln!("convergence: {name} (resuming {})", run_dir.display());
            args.resume = Some(run_dir.clone());
        } else {
            crate::app::write_whole(&file, t.as_bytes())
                .map_err(|e| AppError::failed(format!("{}: {e}", file.display())))?;
            eprintln!("convergence: {name}");
        }
        crate::run::run(&args).inspect_err(|_| {
            eprintln!(
                "convergence: {name} stopped; the same command with --resume continues the study"
            );
        })?;
        let csv = std::fs::read_to_string(run_dir.join("trajectories.csv"))
            .map_err(|e| AppError::failed(e.to_string()))?;
        let tracks = parse_trajectories(&csv).map_err(AppError::failed)?;
        results.push((name, tracks[particle].clone()));
    }
    // Reference: the finest mesh at the smallest time step it was run with.
    let size = |c: &[usize; 3]| c[0] * c[1] * c[2];
    let finest = cases.iter().map(|(c, _, _)| size(c)).max().unwrap_or(0);
    let dt_min = cases
        .iter()
        .filter(|(c, _, _)| size(c) == finest)
        .map(|(_, dt, _)| *dt)
        .fold(f64::INFINITY, f64::min);
    let ri = cases
        .iter()
        .position(|(c, dt, _)| size(c) == finest && *dt == dt_min)
        .unwrap_or(0);
    let reference = results[ri].1.clone();
    let mut csv = String::from("run,max_dx_m,max_dy_m,max_dz_m,max_dx_over_radius\n");
    let a = sc.particles[particle].radius;
    println!(
        "| run (particle {particle}) | max |x - x_ref| [m] | max |y - y_ref| [m] | max |z - z_ref| [m] | max |dx| / a |"
    );
    println!("|---|---|---|---|---|");
    for (name, tr) in &results {
        let d = max_difference(tr, &reference);
        let tag = if name == &results[ri].0 {
            " (reference)"
        } else {
            ""
        };
        difference_row(&format!("{name}{tag}"), name, d, a, &mut csv);
    }
    crate::app::write_whole(&out.join("convergence.csv"), csv.as_bytes())
        .map_err(|e| AppError::failed(e.to_string()))?;
    // Neighbours: each time step against the next smaller on its mesh, each mesh against the
    // next finer at its time step.
    let mut pairs_csv = String::from("run,against,max_dx_m,max_dy_m,max_dz_m,max_dx_over_radius\n");
    println!();
    println!("| run (particle {particle}) | against | max |dx| [m] | max |dy| [m] | max |dz| [m] | max |dx| / a |");
    println!("|---|---|---|---|---|---|");
    for (i, (c, dt, _)) in cases.iter().enumerate() {
        let smaller_dt = (0..cases.len())
            .filter(|&j| cases[j].0 == *c && cases[j].1 < *dt)
            .max_by(|&a, &b| cases[a].1.total_cmp(&cases[b].1));
        let finer_mesh = (0..cases.len())
            .filter(|&j| cases[j].1 == *dt && size(&cases[j].0) > size(c))
            .min_by_key(|&j| size(&cases[j].0));
        for j in [smaller_dt, finer_mesh].into_iter().flatten() {
            let d = max_difference(&results[i].1, &results[j].1);
            let (r, s) = (&results[i].0, &results[j].0);
            difference_row(
                &format!("{r} | {s}"),
                &format!("{r},{s}"),
                d,
                a,
                &mut pairs_csv,
            );
        }
    }
    crate::app::write_whole(&out.join("convergence_pairs.csv"), pairs_csv.as_bytes())
        .map_err(|e| AppError::failed(e.to_string()))?;
    let colours = crate::pictures::COLOURS;
    let (mut lo, mut hi, mut tmax) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
    let curves: Vec<Curve> = results
        .iter()
        .enumerate()
        .map(|(i, (name, tr))| {
            let ys: Vec<f64> = tr.x.iter().map(|x| 1e3 * x[0]).collect();
            for &y in &ys {
                lo = lo.min(y);
                hi = hi.max(y);
            }
            tmax = tmax.max(tr.t.last().copied().unwrap_or(0.0));
            Curve {
                label: name.replace('_', ", "),
                xs: tr.t.iter().map(|t| 1e3 * t).collect(),
                ys,
                colour: colours[i % colours.len()],
                width: 2.0,
                dashed: i % 2 == 1,
            }
        })
        .collect();
    let pad = 0.06 * (hi - lo).max(1e-9);
    let png: PathBuf = out.join("x_t.png");
    plot_lines(
        &png,
        &LinePlot {
            title: format!("x(t) of particle {particle}: meshes and time steps (paper fig. 4)"),
            subtitle: sc.title.clone(),
            x_label: "t  [ms]".into(),
            y_label: "x  [mm]".into(),
            x_range: [0.0, (1e3 * tmax).max(1e-9)],
            y_range: [lo - pad, hi + pad],
            log_x: false,
            curves,
            markers: Vec::new(),
        },
    )
    .map_err(|e| AppError::failed(format!("{}: {e}", png.display())))?;
    println!(
        "wrote {}, {}, {}",
        out.join("convergence.csv").display(),
        out.join("convergence_pairs.csv").display(),
        png.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_the_key_line_not_comments() {
        let t = "# cells = [1, 1, 1] in a comment\n[domain]\ncells = [32, 16, 32]   # note\n[time]\ndt = 1e-4\n";
        let o = override_key(t, "cells", "[8, 4, 8]").unwrap();
        assert!(o.contains("# cells = [1, 1, 1] in a comment"));
        assert!(o.contains("cells = [8, 4, 8]"));
        assert!(!o.contains("[32, 16, 32]"));
        assert!(override_key(t, "end", "1").is_err());
    }

    #[test]
    fn interpolates_inside_and_refuses_outside() {
        let tr = Track {
            t: vec![0.0, 1.0, 2.0],
            x: vec![[0.0; 3], [2.0, 0.0, 0.0], [4.0, 0.0, 0.0]],
            v: vec![[0.0; 3]; 3],
        };
        assert_eq!(at(&tr, 0.5, 0), Some(1.0));
        assert_eq!(at(&tr, 2.0, 0), Some(4.0));
        assert_eq!(at(&tr, 0.0, 0), Some(0.0));
        assert_eq!(at(&tr, 2.5, 0), None);
    }
}
