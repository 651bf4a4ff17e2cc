//! `depsim convergence SCENARIO --cells 32x16x32,40x20x40 --dt 2e-4,1e-4,0.5e-4`: the paper's
//! figure 4. The scenario is run for every combination of mesh and time step (each in its own
//! folder under `--out`, with the scenario file it ran); `x_t.png` draws x(t) of one particle
//! (the paper's "particle 1" is our id 0) for all of them, and `convergence.csv` and the table
//! printed give each run's largest difference in x, y, z from the reference run (the finest
//! mesh with the smallest time step), with the reference interpolated linearly in time.

use crate::app::{check_out_dir, AppError};
use crate::output::plot::{plot_lines, Curve, LinePlot};
use crate::pictures::{parse_trajectories, Track};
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

/// Runs the study; see the module documentation.
pub fn run(
    scenario: &Path,
    cells: &str,
    dts: &str,
    particle: usize,
    out: &Path,
    overwrite: bool,
) -> Result<(), AppError> {
    let meshes = crate::bench::parse_cells(cells)?;
    let dts = parse_dts(dts)?;
    let text = std::fs::read_to_string(scenario)
        .map_err(|e| AppError::input(format!("{}: {e}", scenario.display())))?;
    let sc = crate::scenario::Scenario::from_toml_str(&text)
        .map_err(|e| AppError::input(format!("{}: {e}", scenario.display())))?;
    if particle >= sc.particles.len() {
        return Err(AppError::input(format!(
            "--particle {particle}: the scenario has particles 0..{}",
            sc.particles.len().saturating_sub(1)
        )));
    }
    // Validate every variant before running any.
    let mut cases = Vec::new();
    for c in &meshes {
        for &dt in &dts {
            let t = override_key(&text, "cells", &format!("[{}, {}, {}]", c[0], c[1], c[2]))
                .and_then(|t| override_key(&t, "dt", &format!("{dt:e}")))
                .map_err(|e| AppError::input(format!("{}: {e}", scenario.display())))?;
            crate::scenario::Scenario::from_toml_str(&t).map_err(|e| {
                AppError::input(format!(
                    "{} with cells {}x{}x{}, dt {dt:e}: {e}",
                    scenario.display(),
                    c[0],
                    c[1],
                    c[2]
                ))
            })?;
            cases.push((*c, dt, t));
        }
    }
    check_out_dir(out, overwrite)?;
    std::fs::create_dir_all(out)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
    let mut results: Vec<(String, Track)> = Vec::new();
    for (c, dt, t) in &cases {
        let name = format!("{}x{}x{}_dt{dt:e}", c[0], c[1], c[2]);
        let dir = out.join(&name);
        std::fs::create_dir_all(&dir)
            .map_err(|e| AppError::failed(format!("{}: {e}", dir.display())))?;
        let file = dir.join("scenario.toml");
        std::fs::write(&file, t)
            .map_err(|e| AppError::failed(format!("{}: {e}", file.display())))?;
        eprintln!("convergence: {name}");
        crate::run::run(&crate::run::RunArgs::quiet_into(file, dir.join("run")))?;
        let csv = std::fs::read_to_string(dir.join("run").join("trajectories.csv"))
            .map_err(|e| AppError::failed(e.to_string()))?;
        let tracks = parse_trajectories(&csv).map_err(AppError::failed)?;
        results.push((name, tracks[particle].clone()));
    }
    // Reference: the last mesh (finest as given) with the smallest time step.
    let finest = meshes.iter().map(|c| c[0] * c[1] * c[2]).max().unwrap_or(0);
    let dt_min = dts.iter().cloned().fold(f64::INFINITY, f64::min);
    let ri = cases
        .iter()
        .position(|(c, dt, _)| c[0] * c[1] * c[2] == finest && *dt == dt_min)
        .unwrap_or(0);
    let reference = results[ri].1.clone();
    let mut csv = String::from("run,max_dx_m,max_dy_m,max_dz_m,max_dx_over_radius\n");
    let a = sc.particles[particle].radius;
    println!(
        "| run (particle {particle}) | max |x - x_ref| [m] | max |y - y_ref| [m] | max |z - z_ref| [m] | max |dx| / a |"
    );
    println!("|---|---|---|---|---|");
    for (name, tr) in &results {
        let mut d = [0.0f64; 3];
        for (i, &t) in tr.t.iter().enumerate() {
            for k in 0..3 {
                if let Some(r) = at(&reference, t, k) {
                    d[k] = d[k].max((tr.x[i][k] - r).abs());
                }
            }
        }
        let tag = if name == &results[ri].0 {
            " (reference)"
        } else {
            ""
        };
        println!(
            "| {name}{tag} | {:.3e} | {:.3e} | {:.3e} | {:.4} |",
            d[0],
            d[1],
            d[2],
            d[0] / a
        );
        let _ = writeln!(
            csv,
            "{name},{:e},{:e},{:e},{:e}",
            d[0],
            d[1],
            d[2],
            d[0] / a
        );
    }
    crate::app::write_whole(&out.join("convergence.csv"), csv.as_bytes())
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
        "wrote {}, {}",
        out.join("convergence.csv").display(),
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
