//! The commands behind the `depsim` binary: each takes parsed arguments, does its work, and
//! returns an [`AppError`] with the exit status of docs/MODEL.md section 4 (1 a check or run failed,
//! 2 bad input, nothing run or written).

use depsim::electrostatics::{FieldSolution, PointField, PotentialSolver};
use depsim::field_study::{FieldStudy, StudyError};
use depsim::forces::ParticleForces;
use depsim::output::plot::{
    plot_arrows, plot_isolines, ElectrodeMark, Grid2, Overlay, ParticleMark,
};
use depsim::output::vtu::{write_vtu, CellData, PointData};
use depsim::scenario::{Scenario, Wall};
use rayon::prelude::*;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

pub use depsim::scenario::DEFAULT_FIELD_SCENARIO;

/// An error that ends a command, with its exit status.
#[derive(Debug)]
pub struct AppError {
    pub code: i32,
    pub message: String,
}

impl AppError {
    pub fn input(m: impl Into<String>) -> Self {
        AppError {
            code: 2,
            message: m.into(),
        }
    }
    pub fn failed(m: impl Into<String>) -> Self {
        AppError {
            code: 1,
            message: m.into(),
        }
    }
    /// Stopped on request (Ctrl-C) with everything written: exit status 130, as a shell
    /// reports a process ended by SIGINT.
    pub fn interrupted(m: impl Into<String>) -> Self {
        AppError {
            code: 130,
            message: m.into(),
        }
    }
}

impl std::fmt::Display for AppError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.message)
    }
}

/// Load a scenario file, or the embedded default when `path` is None.
pub fn load_scenario(path: Option<&Path>, default: &str) -> Result<(Scenario, String), AppError> {
    load_scenario_text(path, default).map(|(sc, stem, _)| (sc, stem))
}

/// [`load_scenario`], with the scenario's TOML text (what a run's checkpoint keeps).
pub fn load_scenario_text(
    path: Option<&Path>,
    default: &str,
) -> Result<(Scenario, String, String), AppError> {
    match path {
        Some(p) => {
            let (sc, text) =
                Scenario::from_file_with_text(p).map_err(|e| AppError::input(e.to_string()))?;
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_else(|| "scenario".into());
            Ok((sc, stem, text))
        }
        None => {
            let sc = Scenario::from_toml_str(default)
                .map_err(|e| AppError::input(format!("embedded default scenario: {e}")))?;
            Ok((sc, "default".into(), default.to_string()))
        }
    }
}

/// Parse a `--probe X,Y,Z` value (metres) and check it lies in the box.
pub fn parse_probe(s: &str, size: [f64; 3]) -> Result<[f64; 3], AppError> {
    let parts: Vec<&str> = s.split(',').map(|p| p.trim()).collect();
    let bad = || {
        AppError::input(format!(
            "--probe {s}: expected three numbers X,Y,Z in metres, e.g. --probe 5e-4,2.5e-4,5e-4"
        ))
    };
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut x = [0.0; 3];
    for k in 0..3 {
        x[k] = parts[k].parse::<f64>().map_err(|_| bad())?;
    }
    depsim::field_study::check_probe(x, size)
        .map_err(|m| AppError::input(format!("--probe {s}: {m}")))?;
    Ok(x)
}

/// Refuse an existing, non-empty output folder unless `overwrite`.
pub fn check_out_dir(dir: &Path, overwrite: bool) -> Result<(), AppError> {
    if dir.exists() {
        if !dir.is_dir() {
            return Err(AppError::input(format!(
                "--out {}: exists and is not a folder",
                dir.display()
            )));
        }
        if holds_files(dir) && !overwrite {
            return Err(AppError::input(format!(
                "--out {}: the folder exists and is not empty; pass --overwrite to replace its files, or choose another --out",
                dir.display()
            )));
        }
    }
    Ok(())
}

/// Whether `dir` holds anything besides a lock file.
fn holds_files(dir: &Path) -> bool {
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .any(|e| e.file_name() != depsim::output::LOCK_FILE)
        })
        .unwrap_or(false)
}

/// Create `dir` if needed and lock it for this process for as long as the returned lock
/// lives (one writer per folder: `output::lock`). A folder another depsim holds is refused
/// (exit 2). With `fresh = Some(overwrite)` the folder must still be empty unless
/// `overwrite`: another run may have filled it since `check_out_dir` looked.
pub fn lock_out_dir(
    dir: &Path,
    fresh: Option<bool>,
) -> Result<depsim::output::OutputLock, AppError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", dir.display())))?;
    let (lock, note) = depsim::output::OutputLock::acquire(dir).map_err(|e| match e {
        held @ depsim::output::LockError::Held { .. } => {
            AppError::input(format!("--out {}: {held}", dir.display()))
        }
        other => AppError::failed(format!("--out {}: {other}", dir.display())),
    })?;
    if let Some(n) = note {
        eprintln!("warning: {n}");
    }
    if let Some(overwrite) = fresh {
        check_out_dir(dir, overwrite)?;
    }
    Ok(lock)
}

/// The temporary file a whole output is written into before it is renamed over `path`
/// (`checkpoint.bin` -> `checkpoint.bin.tmp`).
pub fn temporary_path(path: &Path) -> std::path::PathBuf {
    path.with_extension(format!(
        "{}.tmp",
        path.extension()
            .map(|e| e.to_string_lossy().into_owned())
            .unwrap_or_default()
    ))
}

/// Write a file whole: temporary file in the same folder, then rename.
pub fn write_whole(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = temporary_path(path);
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)
}

/// Options of `depsim field`.
pub struct FieldArgs {
    pub scenario: Option<PathBuf>,
    pub out: Option<PathBuf>,
    pub probes: Vec<String>,
    pub json: bool,
    pub overwrite: bool,
}

/// The first line `depsim field` prints: the scenario's title (or file stem), its cells and
/// particle count.
pub fn field_heading(sc: &Scenario, stem: &str) -> String {
    let c = sc.domain.cells;
    format!(
        "{}: {}x{}x{} cells, particles: {}",
        if sc.title.is_empty() { stem } else { &sc.title },
        c[0],
        c[1],
        c[2],
        sc.particles.len()
    )
}

/// The electrodes and particles of a scenario as seen in the plane y = y0.
pub fn plane_overlay(sc: &Scenario, y0: f64) -> Overlay {
    let s = sc.domain.size;
    let mut electrodes = vec![];
    for e in &sc.electrodes {
        if y0 < e.extent[1][0] || y0 > e.extent[1][1] {
            continue;
        }
        let (from, to) = match e.wall {
            Wall::XMinus => ([0.0, e.extent[2][0]], [0.0, e.extent[2][1]]),
            Wall::XPlus => ([s[0], e.extent[2][0]], [s[0], e.extent[2][1]]),
            Wall::ZMinus => ([e.extent[0][0], 0.0], [e.extent[0][1], 0.0]),
            Wall::ZPlus => ([e.extent[0][0], s[2]], [e.extent[0][1], s[2]]),
            _ => continue,
        };
        electrodes.push(ElectrodeMark {
            from,
            to,
            voltage: e.voltage,
        });
    }
    let particles = sc
        .particles
        .iter()
        .filter(|p| (p.center[1] - y0).abs() < p.radius)
        .map(|p| ParticleMark {
            center: [p.center[0], p.center[2]],
            radius: (p.radius * p.radius - (p.center[1] - y0).powi(2)).sqrt(),
            arrow: None,
            fill: None,
        })
        .collect();
    Overlay {
        lx: s[0],
        lz: s[2],
        electrodes,
        particles,
    }
}

/// Put the in-plane direction of each particle's force on its outline (particles cut by the
/// plane, in scenario order, as `plane_overlay` lists them).
fn attach_force_arrows(overlay: &mut Overlay, sc: &Scenario, y0: f64, forces: &[[f64; 3]]) {
    if forces.len() != sc.particles.len() {
        return;
    }
    let visible = sc
        .particles
        .iter()
        .zip(forces)
        .filter(|(p, _)| (p.center[1] - y0).abs() < p.radius);
    for (mark, (_, f)) in overlay.particles.iter_mut().zip(visible) {
        if (f[0] * f[0] + f[2] * f[2]) > 0.0 {
            mark.arrow = Some([f[0], f[2]]);
        }
    }
}

/// Sample the field on the plane y = y0: `n x m` cell-centred points.
pub fn sample_plane(
    field: &FieldSolution,
    size: [f64; 3],
    y0: f64,
    nx: usize,
    nz: usize,
) -> (Vec<f64>, Vec<f64>, Vec<PointField>) {
    let (xs, zs) = cell_centres(size, nx, nz);
    let pts: Vec<PointField> = (0..nx * nz)
        .into_par_iter()
        .map(|i| {
            field
                .at([xs[i % nx], y0, zs[i / nx]])
                .expect("inside the box")
        })
        .collect();
    (xs, zs, pts)
}

/// `nx` cell-centred coordinates along x and `nz` along z of a box of `size`.
fn cell_centres(size: [f64; 3], nx: usize, nz: usize) -> (Vec<f64>, Vec<f64>) {
    let xs = (0..nx)
        .map(|i| size[0] * (i as f64 + 0.5) / nx as f64)
        .collect();
    let zs = (0..nz)
        .map(|k| size[2] * (k as f64 + 0.5) / nz as f64)
        .collect();
    (xs, zs)
}

/// The points the two mid-plane pictures sample on y = Ly/2: a grid of 240 cell-centred
/// points along x (`xs`, `zs`; `grid` row by row) and the arrows' coarser grid.
pub struct PlanePoints {
    pub y0: f64,
    pub xs: Vec<f64>,
    pub zs: Vec<f64>,
    pub grid: Vec<[f64; 3]>,
    pub arrows: Vec<[f64; 3]>,
}

impl PlanePoints {
    /// The points of `sc`'s box.
    pub fn of(sc: &Scenario) -> PlanePoints {
        let s = sc.domain.size;
        let y0 = 0.5 * s[1];
        let (nx, nz) = (240, (240.0 * s[2] / s[0]).round().max(8.0) as usize);
        let (xs, zs) = cell_centres(s, nx, nz);
        let grid = (0..nx * nz).map(|i| [xs[i % nx], y0, zs[i / nx]]).collect();
        let na = 22usize;
        let nza = ((na as f64) * s[2] / s[0]).round().max(4.0) as usize;
        let mut arrows = Vec::with_capacity(na * nza);
        for k in 0..nza {
            for i in 0..na {
                arrows.push([
                    s[0] * (i as f64 + 0.5) / na as f64,
                    y0,
                    s[2] * (k as f64 + 0.5) / nza as f64,
                ]);
            }
        }
        PlanePoints {
            y0,
            xs,
            zs,
            grid,
            arrows,
        }
    }
}

/// Draw the two mid-plane pictures (log10|E| isolines; grad|E|^2 arrows over its magnitude)
/// of `field`. `forces[i]`, when given, is drawn as an arrow on particle i (its direction in
/// the plane).
pub fn plane_pictures(
    dir: &Path,
    sc: &Scenario,
    field: &FieldSolution,
    tag: &str,
    forces: &[[f64; 3]],
) -> std::io::Result<Vec<PathBuf>> {
    let pts = PlanePoints::of(sc);
    let grid: Vec<PointField> = pts
        .grid
        .par_iter()
        .map(|&x| field.at(x).expect("inside the box"))
        .collect();
    let arrows: Vec<Option<PointField>> = pts.arrows.iter().map(|&x| field.at(x)).collect();
    draw_plane_pictures(dir, sc, &pts, &grid, &arrows, tag, forces)
}

/// [`plane_pictures`] from the field sampled at `pts` (`grid`, `arrows`: one per point, in
/// order): for a field held elsewhere (on MPI ranks).
pub fn draw_plane_pictures(
    dir: &Path,
    sc: &Scenario,
    pts: &PlanePoints,
    grid: &[PointField],
    arrows: &[Option<PointField>],
    tag: &str,
    forces: &[[f64; 3]],
) -> std::io::Result<Vec<PathBuf>> {
    let y0 = pts.y0;
    let emax = grid
        .iter()
        .map(|p| p.abs_e)
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let log_e: Vec<f64> = grid
        .iter()
        .map(|p| p.abs_e.max(1e-4 * emax).log10())
        .collect();
    let g: Vec<f64> = grid
        .iter()
        .map(|p| (p.grad_e2[0].powi(2) + p.grad_e2[2].powi(2)).sqrt())
        .collect();
    let gmax = g.iter().cloned().fold(0.0, f64::max).max(f64::MIN_POSITIVE);
    let log_g: Vec<f64> = g.iter().map(|v| v.max(1e-6 * gmax).log10()).collect();
    let mut overlay = plane_overlay(sc, y0);
    attach_force_arrows(&mut overlay, sc, y0, forces);
    let title = tag;
    let p1 = dir.join("log_e.png");
    plot_isolines(
        &p1,
        &format!("{title}: log10 |E| on y = {:.3} mm", y0 * 1e3),
        &Grid2 {
            xs: pts.xs.clone(),
            zs: pts.zs.clone(),
            values: log_e,
        },
        "log10 |E|  [V/m]",
        14,
        &overlay,
    )?;
    let mut marks = Vec::with_capacity(arrows.len());
    for (x, p) in pts.arrows.iter().zip(arrows) {
        if let Some(p) = p {
            let (gx, gz) = (p.grad_e2[0], p.grad_e2[2]);
            let m = (gx * gx + gz * gz).sqrt();
            if m > 1e-9 * gmax {
                marks.push(([x[0], x[2]], [gx / m, gz / m]));
            }
        }
    }
    let p2 = dir.join("grad_e2.png");
    plot_arrows(
        &p2,
        &format!(
            "{title}: grad |E|^2 on y = {:.3} mm (arrows: pDEP direction)",
            y0 * 1e3
        ),
        &Grid2 {
            xs: pts.xs.clone(),
            zs: pts.zs.clone(),
            values: log_g,
        },
        "log10 |grad |E|^2|  [V^2/m^3]",
        &marks,
        &overlay,
    )?;
    Ok(vec![p1, p2])
}

/// Write the fields for ParaView: phi, E, |E|, log10|E|, grad|E|^2 at the P2 nodes (AC: the
/// real parts, |E| = sqrt(E . E^*), and the imaginary parts beside), the mean relative
/// permittivity (real part) per tetrahedron.
pub fn write_field_vtu(
    path: &Path,
    es: &PotentialSolver,
    field: &FieldSolution,
) -> std::io::Result<()> {
    let pts = es.mesh().p2_points();
    let tets = es.mesh().all_tets();
    let abs_e = field.abs_e_nodes();
    let emax = abs_e
        .iter()
        .cloned()
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    let log_e: Vec<f64> = abs_e.iter().map(|v| v.max(1e-6 * emax).log10()).collect();
    let eps = es.tet_eps();
    let mut data = vec![
        PointData::Scalar("phi [V]", &field.phi),
        PointData::Vector("E [V/m]", &field.e),
        PointData::Scalar("abs_E [V/m]", &abs_e),
        PointData::Scalar("log10_abs_E", &log_e),
        PointData::Vector("grad_E2 [V^2/m^3]", &field.grad_e2),
    ];
    if field.is_complex() {
        data.push(PointData::Scalar("phi_im [V]", &field.phi_im));
        data.push(PointData::Vector("E_im [V/m]", &field.e_im));
    }
    write_vtu(
        path,
        &pts,
        &tets,
        &data,
        &[CellData::Scalar("eps [relative]", &eps)],
    )
}

/// `depsim field`: solve the potential with the particles at their initial positions; probe
/// values; .vtu fields; mid-plane pictures.
pub fn field(args: &FieldArgs) -> Result<(), AppError> {
    let (sc, stem) = load_scenario(args.scenario.as_deref(), DEFAULT_FIELD_SCENARIO)?;
    let probes: Vec<[f64; 3]> = args
        .probes
        .iter()
        .map(|p| parse_probe(p, sc.domain.size))
        .collect::<Result<_, _>>()?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{stem}-field")));
    check_out_dir(&out, args.overwrite)?;
    let say = |m: String| {
        if args.json {
            eprintln!("{m}");
        } else {
            println!("{m}");
        }
    };
    for w in sc.warnings() {
        eprintln!("warning: {w}");
    }
    say(field_heading(&sc, &stem));
    let FieldStudy {
        solver: es,
        info,
        field,
        forces,
        mst_used,
        caveats,
        seconds,
    } = depsim::field_study::solve(&sc).map_err(|e| match e {
        StudyError::Input(m) => AppError::input(m),
        StudyError::Failed(m) => AppError::failed(m),
    })?;
    let (t_setup, t_solve, t_forces, t_rec) = (
        seconds.setup,
        seconds.solve,
        seconds.forces,
        seconds.recovery,
    );
    say(format!(
        "potential{}: {} P2 dofs, {} {} iterations to relative residual {:.2e}; set-up {:.3} s, solve {:.3} s, field recovery {:.3} s",
        if es.is_complex() { " (complex, AC)" } else { "" },
        es.dofs(),
        info.iterations,
        es.method(),
        info.residual,
        t_setup,
        t_solve,
        t_rec
    ));
    let values: Vec<PointField> = probes
        .iter()
        .map(|&p| field.at(p).expect("probe inside the box"))
        .collect();
    for c in caveats.iter().flatten() {
        eprintln!("warning: {c}");
    }
    if !forces.is_empty() {
        say(format!(
            "forces: {t_forces:.3} s (MST by the {} integral; with the particle-free solve the \
             point-dipole model needs)",
            mst_used.name()
        ));
    }
    if !args.json {
        print_forces(&forces, true);
    }
    if !args.json {
        for v in &values {
            print_probe(v);
        }
    }
    let particles = particles_json(&sc, &forces, &caveats);
    let json = serde_json::json!({
        "scenario": sc.title,
        "probes": values,
        "particles": particles,
        "solve": {
            "dofs": es.dofs(),
            "iterations": info.iterations,
            "residual": info.residual,
            "seconds": t_setup + t_solve,
            "setup": es.setup(),
            "method": es.method(),
            "mst_method": mst_used,
            "solve_seconds": t_solve,
            "recovery_seconds": t_rec,
            "forces_seconds": t_forces,
            "multigrid_levels": es.multigrid_levels(),
        },
    });
    let _lock = lock_out_dir(&out, Some(args.overwrite))?;
    let t = Instant::now();
    let io = |e: std::io::Error| AppError::failed(format!("writing to {}: {e}", out.display()));
    write_field_vtu(&out.join("field.vtu"), &es, &field).map_err(io)?;
    let arrows: Vec<[f64; 3]> = forces.iter().map(|f| f.force_mst).collect();
    let pics = plane_pictures(&out, &sc, &field, &stem, &arrows).map_err(io)?;
    write_whole(
        &out.join("field.json"),
        serde_json::to_string_pretty(&json).unwrap().as_bytes(),
    )
    .map_err(io)?;
    say(format!(
        "wrote {} ({}, {}, field.json) in {:.2} s",
        out.join("field.vtu").display(),
        pics[0].file_name().unwrap().to_string_lossy(),
        pics[1].file_name().unwrap().to_string_lossy(),
        t.elapsed().as_secs_f64()
    ));
    if args.json {
        println!("{}", serde_json::to_string_pretty(&json).unwrap());
    }
    Ok(())
}

/// The force lines of `depsim field`, one a particle (serially and on MPI ranks); `mst`:
/// whether the Maxwell stress was computed.
pub(crate) fn print_forces(forces: &[ParticleForces], mst: bool) {
    let n3 = |v: [f64; 3]| format!("({:.4e}, {:.4e}, {:.4e})", v[0], v[1], v[2]);
    let or_not = |v: [f64; 3], unit: &str| {
        if mst {
            format!("{} {unit}", n3(v))
        } else {
            "not computed".into()
        }
    };
    for (i, f) in forces.iter().enumerate() {
        println!(
            "particle {i}: F_MST = {}, F_PD = {} N (DEP {}, pair {}), T_MST = {}, T_PD = {} N m; PD validity: a/l = {}, gap/a = {}",
            or_not(f.force_mst, "N"),
            n3(f.force_pd),
            n3(f.force_pd_dep),
            n3(f.force_pd_pair),
            or_not(f.torque_mst, "N m"),
            n3(f.torque_pd),
            f.pd_size_ratio.map(|v| format!("{v:.3}")).unwrap_or_else(|| "-".into()),
            f.gap_nearest_radii.map(|v| format!("{v:.2}")).unwrap_or_else(|| "-".into()),
        );
    }
}

/// field.json's "particles": each particle of `sc` with its forces, what is nearest to it,
/// whether its stress shell is resolved, and its caveats (serially and on MPI ranks).
pub(crate) fn particles_json(
    sc: &Scenario,
    forces: &[ParticleForces],
    caveats: &[Vec<String>],
) -> Vec<serde_json::Value> {
    sc.particles
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut v = serde_json::json!({"id": i, "center": p.center, "radius": p.radius, "permittivity": p.permittivity});
            if let Some(f) = forces.get(i) {
                let fj = serde_json::to_value(f).expect("forces serialise");
                if let (Some(o), Some(extra)) = (v.as_object_mut(), fj.as_object()) {
                    o.extend(extra.clone());
                    let (what, gap) = depsim::field_study::nearest_obstacle(sc, i);
                    o.insert("nearest".into(), serde_json::json!({"what": what, "gap": gap}));
                    o.insert(
                        "mst_resolved".into(),
                        serde_json::json!(
                            f.mst_clearance_cells >= depsim::simulation::MST_RESOLVED_CELLS
                        ),
                    );
                    o.insert("warnings".into(), serde_json::json!(caveats[i]));
                }
            }
            v
        })
        .collect()
}

/// The probe lines of `depsim field` (serially and on MPI ranks).
pub(crate) fn print_probe(v: &PointField) {
    println!(
        "probe ({:.4e}, {:.4e}, {:.4e}) m: phi = {:.6e} V, E = ({:.6e}, {:.6e}, {:.6e}) V/m, |E| = {:.6e} V/m, grad|E|^2 = ({:.6e}, {:.6e}, {:.6e}) V^2/m^3",
        v.point[0], v.point[1], v.point[2], v.phi, v.e[0], v.e[1], v.e[2], v.abs_e, v.grad_e2[0], v.grad_e2[1], v.grad_e2[2]
    );
    if let (Some(p), Some(e)) = (v.phi_im, v.e_im) {
        println!(
            "      imaginary parts (RMS phasors; |E| above is sqrt(E . E^*)): phi = {p:.6e} V, E = ({:.6e}, {:.6e}, {:.6e}) V/m",
            e[0], e[1], e[2]
        );
    }
}
