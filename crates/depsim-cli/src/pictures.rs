//! Pictures of a run, in the paper's style, drawn from its `trajectories.csv`:
//! - `trajectory.png`: the particles' positions at fixed time intervals in the plane
//!   y = Ly/2, coloured red-yellow-green-blue from start to end, over the isolines of
//!   log10|E| of the particle-free field and the electrodes (paper figures 3, 6, 7);
//! - `z_t.png`, `w_t.png`: the z coordinate and z velocity of every particle against time
//!   (figures 9-11); `depsim compare` draws them for two runs, e.g. PD against MST.
//!
//! Drawn from the csv (not from state kept in memory), so a resumed run draws its whole
//! history.

use crate::app::{plane_overlay, sample_plane};
use depsim::electrostatics::FieldSolution;
use depsim::output::plot::{plot_isolines, plot_lines, rygb, Curve, Grid2, LinePlot, ParticleMark};
use depsim::scenario::{Particle, Scenario};
use std::io;
use std::path::{Path, PathBuf};

/// One particle's history: times, positions, velocities (SI).
#[derive(Clone, Debug, Default)]
pub struct Track {
    pub t: Vec<f64>,
    pub x: Vec<[f64; 3]>,
    pub v: Vec<[f64; 3]>,
}

/// Parses a run's trajectories.csv (`t,id,x,y,z,u,v,w,...`) into one track per particle id.
pub fn parse_trajectories(csv: &str) -> Result<Vec<Track>, String> {
    let mut tracks: Vec<Track> = Vec::new();
    for (n, line) in csv.lines().enumerate().skip(1) {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        let num = |k: usize| -> Result<f64, String> {
            f.get(k)
                .and_then(|s| s.trim().parse::<f64>().ok())
                .ok_or_else(|| {
                    format!(
                        "trajectories.csv line {}: column {} is not a number",
                        n + 1,
                        k + 1
                    )
                })
        };
        let id = num(1)? as usize;
        if id > 100_000 {
            return Err(format!("trajectories.csv line {}: particle id {id}", n + 1));
        }
        if tracks.len() <= id {
            tracks.resize(id + 1, Track::default());
        }
        let tr = &mut tracks[id];
        tr.t.push(num(0)?);
        tr.x.push([num(2)?, num(3)?, num(4)?]);
        tr.v.push([num(5)?, num(6)?, num(7)?]);
    }
    Ok(tracks)
}

/// Snapshots drawn in `trajectory.png`.
const SNAPSHOTS: usize = 12;

/// `trajectory.png`: positions at `SNAPSHOTS` equally spaced times over log10|E| of `field`
/// (grey without a field); `particles`: each track id's particle (the scenario's, then those
/// that entered through `[[injections]]`). Circles are drawn at 0.6 of the particle radius,
/// as the paper draws them smaller than the particles for clarity.
pub fn trajectory_picture(
    path: &Path,
    sc: &Scenario,
    particles: &[Particle],
    field: Option<&FieldSolution>,
    tracks: &[Track],
    title: &str,
) -> io::Result<()> {
    let s = sc.domain.size;
    let y0 = 0.5 * s[1];
    let nx = 200;
    let nz = (200.0 * s[2] / s[0]).round().max(8.0) as usize;
    let grid = match field {
        Some(f) => {
            let (xs, zs, pts) = sample_plane(f, s, y0, nx, nz);
            let emax = pts
                .iter()
                .map(|p| p.abs_e)
                .fold(0.0, f64::max)
                .max(f64::MIN_POSITIVE);
            Grid2 {
                xs,
                zs,
                values: pts
                    .iter()
                    .map(|p| p.abs_e.max(1e-4 * emax).log10())
                    .collect(),
            }
        }
        None => Grid2 {
            xs: (0..nx)
                .map(|i| (i as f64 + 0.5) * s[0] / nx as f64)
                .collect(),
            zs: (0..nz)
                .map(|i| (i as f64 + 0.5) * s[2] / nz as f64)
                .collect(),
            values: vec![f64::NAN; nx * nz],
        },
    };
    let mut overlay = plane_overlay(sc, y0);
    overlay.particles.clear();
    let t_end = tracks
        .iter()
        .filter_map(|t| t.t.last().copied())
        .fold(0.0, f64::max);
    // With populations, each its own colour (and more snapshots, for the paths through a
    // channel); else red to blue in time.
    let pops = populations(particles);
    let snapshots = if pops.is_empty() {
        SNAPSHOTS
    } else {
        3 * SNAPSHOTS
    };
    let dt_snap = t_end / (snapshots - 1) as f64;
    for k in 0..snapshots {
        let tk = dt_snap * k as f64;
        for (id, tr) in tracks.iter().enumerate() {
            // Only while the particle is in the box (a particle that left has no rows after).
            let (Some(&t0), Some(&t1)) = (tr.t.first(), tr.t.last()) else {
                continue;
            };
            if tk < t0 - 0.5 * dt_snap || tk > t1 + 0.5 * dt_snap {
                continue;
            }
            let Some(i) = nearest(&tr.t, tk) else {
                continue;
            };
            let a = particles.get(id).map_or(0.0, |p| p.radius);
            let colour = match particles.get(id) {
                Some(p) if !pops.is_empty() => {
                    let j = pops.iter().position(|q| *q == p.population).unwrap_or(0);
                    COLOURS[j % COLOURS.len()]
                }
                _ => rygb(k as f64 / (snapshots - 1) as f64),
            };
            overlay.particles.push(ParticleMark {
                center: [tr.x[i][0], tr.x[i][2]],
                radius: 0.6 * a,
                arrow: None,
                fill: Some(colour),
            });
        }
    }
    let colours = if pops.is_empty() {
        format!("red t = 0 to blue {} ms", three_digits(1e3 * t_end))
    } else {
        let names: Vec<String> = pops
            .iter()
            .enumerate()
            .map(|(j, p)| {
                format!(
                    "{} {}",
                    COLOUR_NAMES[j % COLOURS.len()],
                    if p.is_empty() { "(none)" } else { p.as_str() }
                )
            })
            .collect();
        format!("to {} ms: {}", three_digits(1e3 * t_end), names.join(", "))
    };
    // With populations the colours say which is which; the DEP signs would not fit too.
    let signs = if pops.is_empty() {
        dep_signs(sc)
    } else {
        String::new()
    };
    plot_isolines(
        path,
        &format!(
            "{}positions every {} ms, {colours}; circles 0.6 a{signs}",
            if title.chars().count() <= 24 {
                format!("{title}: ")
            } else {
                String::new()
            },
            three_digits(1e3 * dt_snap),
        ),
        &grid,
        "log10 |E| of the particle-free field  [V/m]",
        if field.is_some() { 14 } else { 0 },
        &overlay,
    )
}

/// For an AC field (conducting media, phases): which particles are under positive and which
/// under negative DEP at the scenario's frequency (the sign of Re K, shells included), as
/// "; +DEP: 0, 2; -DEP: 1"; empty for a real field (K is the DC one, as the summary gives).
fn dep_signs(sc: &Scenario) -> String {
    if sc.electrodes.is_empty() || !depsim::electrostatics::needs_complex(sc) {
        return String::new();
    }
    let (mut pos, mut neg) = (vec![], vec![]);
    for (i, p) in sc.particles.iter().enumerate() {
        let k = depsim::forces::ForceParticle::of_particle(p, sc).beta;
        if k > 0.0 {
            pos.push(i.to_string());
        } else if k < 0.0 {
            neg.push(i.to_string());
        }
    }
    let mut out = String::new();
    for (name, ids) in [("+DEP", pos), ("-DEP", neg)] {
        if !ids.is_empty() {
            out += &format!("; {name}: {}", ids.join(", "));
        }
    }
    out
}

/// `x` to three significant digits, without trailing zeros (90.909 -> "90.9", 1000 -> "1000"),
/// so that the picture's title fits its width.
fn three_digits(x: f64) -> String {
    if !(x.is_finite() && x > 0.0) {
        return format!("{x}");
    }
    let decimals = (2 - x.log10().floor() as i32).max(0) as usize;
    let s = format!("{x:.decimals$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

fn nearest(t: &[f64], x: f64) -> Option<usize> {
    (0..t.len()).min_by(|&a, &b| (t[a] - x).abs().total_cmp(&(t[b] - x).abs()))
}

/// The populations of `particles` in the order they first appear, none when no particle has
/// one.
fn populations(particles: &[Particle]) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    if particles.iter().all(|p| p.population.is_empty()) {
        return out;
    }
    for p in particles {
        if !out.contains(&p.population) {
            out.push(p.population.clone());
        }
    }
    out
}

/// The names of [`COLOURS`], for titles.
const COLOUR_NAMES: [&str; 6] = ["blue", "red", "green", "purple", "orange", "cyan"];

/// Line colours of the run pictures (one per particle or run).
pub(crate) const COLOURS: [(u8, u8, u8); 6] = [
    (31, 119, 180),
    (214, 39, 40),
    (44, 160, 44),
    (148, 103, 189),
    (255, 127, 14),
    (23, 190, 207),
];

/// `z_t.png` and `w_t.png` in `dir`: z and w (mm, mm/s) against t (ms) of every particle of
/// every run (`runs`: label, tracks; a run after the first is dashed). `only`: one particle.
/// With one particle drawn per run, each run has its own colour (else each particle id).
/// `mark_w`: a dashed horizontal line across w(t) at this velocity (m/s) with its label.
pub fn zw_pictures(
    dir: &Path,
    runs: &[(String, Vec<Track>)],
    only: Option<usize>,
    title: &str,
    mark_w: Option<(f64, &str)>,
) -> io::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let one_each = runs
        .iter()
        .all(|(_, tracks)| only.is_some() || tracks.len() == 1);
    for (file, what, label, k) in [
        ("z_t.png", "z", "z  [mm]", 0usize),
        ("w_t.png", "w", "w (z velocity)  [mm/s]", 1usize),
    ] {
        let mut curves = Vec::new();
        let (mut lo, mut hi, mut tmax) = (f64::INFINITY, f64::NEG_INFINITY, 0.0f64);
        for (r, (name, tracks)) in runs.iter().enumerate() {
            for (id, tr) in tracks.iter().enumerate() {
                if only.is_some_and(|o| o != id) {
                    continue;
                }
                let ys: Vec<f64> = (0..tr.t.len())
                    .map(|i| 1e3 * if k == 0 { tr.x[i][2] } else { tr.v[i][2] })
                    .collect();
                for &y in &ys {
                    lo = lo.min(y);
                    hi = hi.max(y);
                }
                tmax = tmax.max(tr.t.last().copied().unwrap_or(0.0));
                curves.push(Curve {
                    label: if name.is_empty() {
                        format!("particle {id}")
                    } else {
                        format!("{name}, particle {id}")
                    },
                    xs: tr.t.iter().map(|t| 1e3 * t).collect(),
                    ys,
                    colour: COLOURS[if one_each { r } else { id } % COLOURS.len()],
                    width: 2.0,
                    dashed: r > 0 && !one_each,
                });
            }
        }
        if curves.is_empty() || !lo.is_finite() {
            continue;
        }
        if let (1, Some((w, label))) = (k, mark_w) {
            let y = 1e3 * w;
            lo = lo.min(y);
            hi = hi.max(y);
            curves.push(Curve {
                label: label.to_string(),
                xs: vec![0.0, 1e3 * tmax],
                ys: vec![y, y],
                colour: (0x30, 0x30, 0x30),
                width: 1.5,
                dashed: true,
            });
        }
        let pad = 0.06 * (hi - lo).max(1e-9 * hi.abs().max(1e-12));
        let path = dir.join(file);
        plot_lines(
            &path,
            &LinePlot {
                title: format!("{title}: {what}(t)"),
                subtitle: String::new(),
                x_label: "t  [ms]".into(),
                y_label: label.into(),
                x_range: [0.0, (1e3 * tmax).max(1e-9)],
                y_range: [lo - pad, hi + pad],
                log_x: false,
                curves,
                markers: Vec::new(),
            },
        )?;
        out.push(path);
    }
    Ok(out)
}

/// First time at which the particle is within `tol` (m) of its final position.
pub fn arrival_time(tr: &Track, tol: f64) -> Option<f64> {
    let last = *tr.x.last()?;
    tr.x.iter().zip(&tr.t).find_map(|(x, &t)| {
        let d =
            ((x[0] - last[0]).powi(2) + (x[1] - last[1]).powi(2) + (x[2] - last[2]).powi(2)).sqrt();
        (d < tol).then_some(t)
    })
}

/// `depsim compare RUN... [--particle N] [--out DIR]`: z(t) and w(t) of several runs in one
/// picture each (the first solid, the others dashed), and a table of final positions and
/// arrival times (within 1 % of Lx of the final position).
pub fn compare(
    runs: &[PathBuf],
    particle: Option<usize>,
    out: &Path,
    overwrite: bool,
    mark_w: Option<f64>,
) -> Result<(), crate::app::AppError> {
    use crate::app::AppError;
    if runs.len() < 2 {
        return Err(AppError::input(
            "compare: give at least two run folders".to_string(),
        ));
    }
    if let Some(w) = mark_w {
        if !w.is_finite() {
            return Err(AppError::input(format!(
                "--mark-w {w}: must be a finite velocity in m/s"
            )));
        }
    }
    let mut sets = Vec::new();
    let mut lx = f64::NAN;
    for r in runs {
        let csv = std::fs::read_to_string(r.join("trajectories.csv")).map_err(|e| {
            AppError::input(format!(
                "{}: no readable trajectories.csv ({e})",
                r.display()
            ))
        })?;
        let tracks = parse_trajectories(&csv)
            .map_err(|e| AppError::input(format!("{}: {e}", r.display())))?;
        let summary: serde_json::Value = std::fs::read_to_string(r.join("summary.json"))
            .ok()
            .and_then(|s| serde_json::from_str(&s).ok())
            .unwrap_or(serde_json::Value::Null);
        let force = summary["scenario"]["solver"]["force"]
            .as_str()
            .unwrap_or("")
            .to_uppercase();
        lx = summary["scenario"]["domain"]["size"][0]
            .as_f64()
            .unwrap_or(lx);
        let name = r
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        // A flow-only run (force "none") is named by its folder alone.
        let label = if force.is_empty() || force == "NONE" {
            name
        } else {
            format!("{force} ({name})")
        };
        if let Some(p) = particle {
            if p >= tracks.len() {
                return Err(AppError::input(format!(
                    "--particle {p}: {} has particles 0..{}",
                    r.display(),
                    tracks.len().saturating_sub(1)
                )));
            }
        }
        sets.push((label, tracks));
    }
    crate::app::check_out_dir(out, overwrite)?;
    std::fs::create_dir_all(out)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
    let mark = mark_w.map(|w| format!("w = {w:.4} m/s (--mark-w)"));
    let files = zw_pictures(out, &sets, particle, "compare", mark_w.zip(mark.as_deref()))
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
    let tol = 0.01 * if lx.is_finite() { lx } else { 1e-3 };
    println!(
        "| run | particle | final x, y, z [mm] | arrival (within {:.3} mm of the end) [s] |",
        tol * 1e3
    );
    println!("|---|---|---|---|");
    for (label, tracks) in &sets {
        for (id, tr) in tracks.iter().enumerate() {
            if particle.is_some_and(|p| p != id) {
                continue;
            }
            let x = tr.x.last().copied().unwrap_or([f64::NAN; 3]);
            println!(
                "| {label} | {id} | {:.4}, {:.4}, {:.4} | {} |",
                1e3 * x[0],
                1e3 * x[1],
                1e3 * x[2],
                arrival_time(tr, tol).map_or("-".into(), |t| format!("{t:.4}"))
            );
        }
    }
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_in_titles_have_three_significant_digits() {
        assert_eq!(three_digits(90.909), "90.9");
        assert_eq!(three_digits(1000.0), "1000");
        assert_eq!(three_digits(2.5), "2.5");
        assert_eq!(three_digits(0.012345), "0.0123");
        assert_eq!(three_digits(45.0), "45");
    }

    #[test]
    fn parses_a_trajectories_file_and_refuses_garbage() {
        let csv = "t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz\n\
                   0,0,1,2,3,4,5,6,0,0,0,0,0,0\n0,1,7,8,9,1,1,1,0,0,0,0,0,0\n\
                   1e-4,0,1.5,2,3,4,5,6.5,0,0,0,0,0,0\n";
        let t = parse_trajectories(csv).unwrap();
        assert_eq!(t.len(), 2);
        assert_eq!(t[0].t, vec![0.0, 1e-4]);
        assert_eq!(t[0].x[1], [1.5, 2.0, 3.0]);
        assert_eq!(t[0].v[1][2], 6.5);
        assert_eq!(t[1].x[0], [7.0, 8.0, 9.0]);
        let e = parse_trajectories("h\n0,0,x,1,1,1,1,1\n").unwrap_err();
        assert!(e.contains("line 2"), "{e}");
    }

    #[test]
    fn rygb_runs_from_red_to_blue() {
        let (r, g, b) = rygb(0.0);
        assert!(r > 200 && g < 50 && b < 50);
        let (r, g, b) = rygb(1.0);
        assert!(b > 200 && r < 50 && g < 100);
        let (r, g, _) = rygb(1.0 / 3.0);
        assert!(r > 200 && g > 150);
    }
}
