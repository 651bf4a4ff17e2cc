//! The cases of `depsim validate`: their names ([`CASES`], [`FULL_CASES`]), each run by name
//! ([`run_case`]) to its [`Check`]s against the references of [`crate::verification`] and the
//! other case modules, and the markdown [`table`] recorded in docs/VALIDATION.md. The command
//! that prints them is depsim-cli's `validate`.

use crate::flow_validation as fv;
use crate::reference2d::Quality;
use crate::verification::{self as v, Check};
use depsim::electrostatics::{scenario_spheres, Electrostatics, PotentialOptions};
use depsim::fem::Sphere;
use depsim::scenario::Scenario;
use depsim::scenario::DEFAULT_FIELD_SCENARIO;

/// All case names, in the order they run.
pub const CASES: [&str; 21] = [
    "p2-interpolation",
    "manufactured",
    "recovery",
    "sphere-uniform",
    "cut-cell",
    "side-wall-2d",
    "cage-2d",
    "edge-correction",
    "cage-symmetry",
    "force-linear-field",
    "force-quadratic-field",
    "force-pair",
    "force-single-sphere",
    "cm-factor",
    "ac",
    "ac-shelled-crossover",
    "ac-travelling-wave",
    "stokes",
    "flow-momentum",
    "flow-couette-spin",
    "flow-torque",
];

/// The long cases, run by `depsim validate --full` or by name (tens of minutes here).
pub const FULL_CASES: [&str; 7] = [
    "channel-flow",
    "force-near-edge",
    "ac-lossy-bead",
    "ac-electrorotation-spin",
    "settling-ten-cate",
    "settling-ten-cate-fine",
    "settling-haberman",
];

fn scenario(src: &str) -> Scenario {
    Scenario::from_toml_str(src).expect("shipped scenario parses")
}

const SIDE_WALL: &str = include_str!("../../../scenarios/side_wall_empty.toml");
const CAGE: &str = include_str!("../../../scenarios/cage_empty.toml");
const ELECTROROTATION: &str = include_str!("../../../scenarios/electrorotation.toml");

/// The electrorotation scenario (four electrodes at phases 0, 90, 180, 270; lossy bead at the
/// centre): the MST torque against the point-dipole closed form -4 pi eps0 eps_c a^3 Im K
/// Im(E x E^*) with the particle-free field at the centre, and the net force against T / a.
pub fn electrorotation_scenario_checks() -> Result<Vec<Check>, String> {
    use depsim::electrostatics::PotentialSolver;
    use depsim::forces::{ElectricForces, ForceParticle, MstOptions};
    let sc = scenario(ELECTROROTATION);
    let opts = PotentialOptions::default();
    let mut with = PotentialSolver::for_scenario(&sc, opts.clone()).map_err(|e| e.to_string())?;
    let info = with.solve(false).map_err(|e| e.to_string())?;
    let mut free = sc.clone();
    free.particles.clear();
    let mut without = PotentialSolver::for_scenario(&free, opts).map_err(|e| e.to_string())?;
    without.solve(false).map_err(|e| e.to_string())?;
    let (f1, f0) = (with.field(), without.field());
    let ps: Vec<ForceParticle> = sc
        .particles
        .iter()
        .map(|p| ForceParticle::of_particle(p, &sc))
        .collect();
    let r = ElectricForces::for_scenario(MstOptions::shell(), &sc)
        .and_then(|f| f.compute(&ps, &f1, &f0, sc.fluid.permittivity))
        .map_err(|e| e.to_string())?;
    let case = format!(
        "electrorotation scenario (scenarios/electrorotation.toml, 32x16x32, a/h = 3.2, K = {:.3} {:+.3} j, {} GMRES its)",
        ps[0].beta, ps[0].beta_im, info.iterations
    );
    let (t, tpd) = (r[0].torque_mst, r[0].torque_pd);
    let f = r[0].force_mst;
    let tn = (t[0] * t[0] + t[1] * t[1] + t[2] * t[2]).sqrt();
    let fr = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() / (tn / ps[0].radius);
    Ok(vec![
        Check::at_most(
            &case,
            "T_MST,y [N m] vs the point-dipole torque -4 pi eps0 eps_c a^3 Im K Im(E x E^*) (particle-free E at the centre)",
            t[1],
            tpd[1],
            "relative difference",
            ((t[1] - tpd[1]) / tpd[1]).abs(),
            0.03,
        ),
        Check::at_most(
            &case,
            "|F_MST| / (|T_MST| / a)",
            fr,
            0.0,
            "value",
            fr,
            1e-6,
        ),
    ])
}

/// The dielectric sphere (eps_p = 4, a = 0.2 L) in a uniform field on three meshes: with the
/// exact unbounded-medium potential imposed on the whole box (discretisation error alone), and
/// between two electrodes covering x- and x+ (the set-up; includes the finite box).
pub fn sphere_checks() -> Vec<Check> {
    let mut out = vec![];
    let ns = [16usize, 24, 32];
    let name = "sphere in uniform field, eps_p = 4, a = 0.2 L, exact potential on the box";
    let mut errs_exact = vec![];
    for &n in &ns {
        let (ah, err, tr, _) = v::sphere_in_uniform_field(n, 0.2, 4.0, 3, true);
        let (_, err_x, _, _) = v::sphere_in_uniform_field_with(n, 0.2, 4.0, 3, true, false);
        errs_exact.push(err_x.abs());
        out.push(Check::at_most(
            name,
            &format!(
                "E_x inside / (3/(eps_p+2) E0) - 1 at a/h = {ah:.1}, laminate cut cells (default)"
            ),
            1.0 + err,
            1.0,
            "relative error",
            err.abs(),
            0.01,
        ));
        out.push(Check::at_most(
            name,
            &format!("the same with the jump integrated exactly in cut cells (error {:.2e}): laminate error / this", err_x.abs()),
            err.abs() / err_x.abs(),
            0.0,
            "ratio",
            err.abs() / err_x.abs(),
            0.5,
        ));
        out.push(Check::at_most(
            name,
            &format!("transverse E inside / E_inside at a/h = {ah:.1}"),
            tr,
            0.0,
            "value",
            tr,
            1e-3,
        ));
    }
    out.push(Check::at_most(
        name,
        "exact cut-cell integration: error at a/h = 6.4 / error at a/h = 3.2 (falls under refinement)",
        errs_exact[2] / errs_exact[0],
        0.0,
        "ratio",
        errs_exact[2] / errs_exact[0],
        0.8,
    ));
    for &n in &ns {
        let (ah, err, _, _) = v::sphere_in_uniform_field(n, 0.2, 4.0, 3, false);
        out.push(Check::at_most(
            "sphere in uniform field, eps_p = 4, a = 0.2 L, electrodes on x- and x+ (finite box)",
            &format!("E_x inside / (3/(eps_p+2) E0) - 1 at a/h = {ah:.1}"),
            1.0 + err,
            1.0,
            "relative error (box images included)",
            err.abs(),
            0.05,
        ));
    }
    out
}

/// The effect of the sub-tetrahedron depth in cut cells: on the field inside the sphere, and
/// on the x-force on the particle of the DEP cage (a = 0.05 mm, eps_p = 1.5), computed
/// independently of any stress integral as F = eps0 dW/dx at fixed electrode potentials
/// (W = 1/2 int eps |grad phi|^2), by central differences with a tenth-of-a-cell shift.
pub fn cut_cell_checks() -> Vec<Check> {
    let mut out = vec![];
    let mut fields = vec![];
    for depth in [0u32, 1, 3, 5] {
        let (_, err, _, _) = v::sphere_in_uniform_field(16, 0.2, 4.0, depth, true);
        fields.push((depth, err));
    }
    // Depth 3 (the default) must agree with depth 5; the lower depths are reported (their
    // error depends on how the sphere happens to cut the grid, so it need not fall steadily).
    let best = fields.last().unwrap().1;
    let diffs: Vec<f64> = fields.iter().map(|&(_, e)| (e - best).abs()).collect();
    out.push(Check::at_most(
        "cut-cell integration: interior field of the sphere (a/h = 3.2)",
        &format!(
            "E_x error at depth 3 minus error at depth 5 (depth 0: {:.2e}, depth 1: {:.2e})",
            diffs[0], diffs[1]
        ),
        fields[2].1,
        best,
        "difference of relative errors",
        diffs[2],
        1e-3,
    ));
    let sc = scenario(DEFAULT_FIELD_SCENARIO);
    let eps0 = depsim::dielectric::EPS0;
    let h = sc.domain.size[0] / sc.domain.cells[0] as f64;
    let mut forces = vec![];
    for depth in [0u32, 1, 3, 5] {
        let f = energy_force_x(&sc, depth, 0.1 * h) * eps0;
        forces.push((depth, f));
    }
    let fbest = forces.last().unwrap().1;
    let fd: Vec<f64> = forces
        .iter()
        .map(|&(_, f)| ((f - fbest) / fbest).abs())
        .collect();
    out.push(Check::at_most(
        "cut-cell integration: F_x = eps0 dW/dx on the cage particle (a = 1.6 h)",
        &format!(
            "F_x [N] at depth 3 vs depth 5 (depth 0: {:.1} %, depth 1: {:.1} % off)",
            100.0 * fd[0],
            100.0 * fd[1]
        ),
        forces[2].1,
        fbest,
        "relative difference",
        fd[2],
        0.01,
    ));
    out
}

/// dW/dx (W per eps0) of the first particle of a scenario by a central difference.
pub fn energy_force_x(sc: &Scenario, depth: u32, dx: f64) -> f64 {
    let spheres = scenario_spheres(sc);
    let mut w = [0.0; 2];
    let opts = PotentialOptions {
        cut_depth: depth,
        rtol: 1e-11,
        ..Default::default()
    };
    let mut es = Electrostatics::for_scenario(sc, opts).expect("setup");
    for (k, s) in [-1.0, 1.0].iter().enumerate() {
        let mut sp: Vec<Sphere> = spheres.clone();
        sp[0].center[0] += s * dx;
        es.set_particles(&sp).expect("update");
        es.rebuild_preconditioner().expect("rebuild");
        es.solve(false).expect("solve");
        w[k] = es.energy();
    }
    (w[1] - w[0]) / (2.0 * dx)
}

const FIG9: &str = include_str!("../../../scenarios/paper/fig9_mst.toml");

/// The body-fitted reference forces (NGSolve, the spheres as a material, curved elements of
/// order 4, the mesh refined along the electrode edges: bench/reference/README.md).
const FORCE_REFERENCE: &str = include_str!("../../../bench/reference/forces.json");

#[derive(serde::Deserialize)]
struct ReferenceFile {
    cases: Vec<ReferenceCase>,
}

#[derive(serde::Deserialize)]
struct ReferenceSphere {
    /// mm
    center: [f64; 3],
    /// mm
    radius: f64,
    eps_p: f64,
}

/// The reference's own convergence: its relative change with order 3 instead of 4, with a
/// second stress radius, and without the refinement along the electrode edges.
#[derive(serde::Deserialize)]
struct ReferenceConvergence {
    order3: Option<f64>,
    radius2: Option<f64>,
    no_edge_refinement: Option<f64>,
}

#[derive(serde::Deserialize)]
struct ReferenceCase {
    name: String,
    spheres: Vec<ReferenceSphere>,
    /// eps0 V^2 at +-1 V, per sphere.
    force: Vec<[f64; 3]>,
    convergence: ReferenceConvergence,
}

/// The meshes of `force-near-edge`: a = 0.8 / 1.6 / 3.2 cells for a = 0.05 mm.
const NEAR_EDGE_MESHES: [usize; 3] = [16, 32, 64];

/// The forces on spheres in the DEP cage of figs. 9-11 where pDEP particles collect (next to
/// walls x- and z-, at and beside electrode edges, gaps 0.3-4 radii, eps_p 1.5 and 0.5, a
/// pair 0.5 a apart next to a wall) against the body-fitted reference, on the paper's mesh
/// (32x16x32) and on 64x32x64; the 16x8x16 errors and PD's are reported beside them. Targets
/// (vector error of the MST force): 5 % where every gap is at least 0.3 a, 2 % where every gap
/// to a wall or another particle is at least 2 a.
pub fn near_edge_checks() -> Result<Vec<Check>, String> {
    use depsim::forces::patch::{Correction, PatchForces};
    use depsim::forces::{ElectricForces, ForceParticle, MstOptions};
    let reference: ReferenceFile = serde_json::from_str(FORCE_REFERENCE)
        .map_err(|e| format!("bench/reference/forces.json: {e}"))?;
    let base = scenario(FIG9);
    let v = base.electrodes[0].voltage.abs();
    let unit = depsim::dielectric::EPS0 * v * v;
    let rel = crate::force_cases::rel_err;
    // by_mesh[mesh][case][sphere] = (MST, the shell on the mesh as it is, PD) in eps0 V^2.
    type MstPd = ([f64; 3], [f64; 3], [f64; 3]);
    let mut by_mesh: Vec<Vec<Vec<MstPd>>> = vec![];
    for &n in &NEAR_EDGE_MESHES {
        let mut sc = base.clone();
        sc.domain.cells = [n, n / 2, n];
        let mut free = sc.clone();
        free.particles.clear();
        let opts = PotentialOptions::default();
        let mut empty =
            Electrostatics::for_scenario(&free, opts.clone()).map_err(|e| e.to_string())?;
        empty.solve(false).map_err(|e| e.to_string())?;
        let f0 = empty.field();
        let forces =
            ElectricForces::for_scenario(MstOptions::default(), &sc).map_err(|e| e.to_string())?;
        let on_mesh =
            ElectricForces::for_scenario(MstOptions::shell(), &sc).map_err(|e| e.to_string())?;
        let mut es = Electrostatics::for_scenario(&sc, opts).map_err(|e| e.to_string())?;
        let mut rows = vec![];
        for case in &reference.cases {
            sc.particles = case
                .spheres
                .iter()
                .map(|s| {
                    let mut p = base.particles[0].clone();
                    p.center = s.center.map(|c| c * 1e-3);
                    p.radius = s.radius * 1e-3;
                    p.permittivity = s.eps_p;
                    p
                })
                .collect();
            es.set_particles(&scenario_spheres(&sc))
                .map_err(|e| e.to_string())?;
            es.rebuild_preconditioner().map_err(|e| e.to_string())?;
            es.set_source(vec![]);
            es.solve(false).map_err(|e| e.to_string())?;
            let ps: Vec<ForceParticle> = sc
                .particles
                .iter()
                .map(|p| ForceParticle::of_particle(p, &sc))
                .collect();
            let eps_c = sc.fluid.permittivity;
            let named = |e: depsim::forces::ForceError| format!("{}: {e}", case.name);
            let shell = on_mesh
                .compute(&ps, &es.potential_only(), &f0, eps_c)
                .map_err(named)?;
            let mut patches =
                PatchForces::for_scenario(&sc, forces.options.patch.clone()).map_err(named)?;
            let res = patches
                .compute(&mut es, &f0.phi, Correction::Iterate(1))
                .map_err(named)?;
            let r = forces
                .compute_patched(&ps, &res, &f0, eps_c)
                .map_err(named)?;
            rows.push(
                r.iter()
                    .zip(&shell)
                    .map(|(f, g)| {
                        (
                            f.force_mst.map(|c| c / unit),
                            g.force_mst.map(|c| c / unit),
                            f.force_pd.map(|c| c / unit),
                        )
                    })
                    .collect(),
            );
        }
        by_mesh.push(rows);
    }
    let size = base.domain.size.map(|c| c * 1e3);
    let mut out = vec![];
    for (k, case) in reference.cases.iter().enumerate() {
        for (s, sp) in case.spheres.iter().enumerate() {
            // The smallest gap to a wall or another sphere, in radii.
            let mut gap = f64::INFINITY;
            for d in 0..3 {
                gap = gap
                    .min(sp.center[d] - sp.radius)
                    .min(size[d] - sp.center[d] - sp.radius);
            }
            for (t, q) in case.spheres.iter().enumerate() {
                if t != s {
                    let d = (0..3)
                        .map(|i| (q.center[i] - sp.center[i]).powi(2))
                        .sum::<f64>()
                        .sqrt();
                    gap = gap.min(d - sp.radius - q.radius);
                }
            }
            let gap = gap / sp.radius;
            let tol = if gap >= 2.0 - 1e-9 { 0.02 } else { 0.05 };
            let fref = case.force[s];
            let err = |m: usize| rel(by_mesh[m][k][s].0, fref);
            let on_mesh = |m: usize| rel(by_mesh[m][k][s].1, fref);
            let pd = |m: usize| rel(by_mesh[m][k][s].2, fref);
            let conv = &case.convergence;
            let pct = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.2}", 100.0 * v));
            let name = format!(
                "{}{}: a = {} mm, eps_p = {}, centre ({}, {}, {}) mm, gap {gap:.2} a; reference \
                 converged to {} / {} / {} % (order 3, second radius, no edge refinement)",
                case.name,
                if case.spheres.len() > 1 {
                    format!(" (sphere {s})")
                } else {
                    String::new()
                },
                sp.radius,
                sp.eps_p,
                sp.center[0],
                sp.center[1],
                sp.center[2],
                pct(conv.order3),
                pct(conv.radius2),
                pct(conv.no_edge_refinement)
            );
            for (m, &n) in NEAR_EDGE_MESHES.iter().enumerate().skip(1) {
                let f = by_mesh[m][k][s].0;
                out.push(Check::at_most(
                    &name,
                    &format!(
                        "F_MST x [eps0 V^2] at {n}x{}x{n} (a = {:.1} cells; F = ({:.3e}, {:.3e}, \
                         {:.3e}), reference ({:.3e}, {:.3e}, {:.3e})); error at 16x8x16: {:.1} %; \
                         the shell on the mesh as it is: {:.1} %; PD's error: {:.1} %",
                        n / 2,
                        sp.radius * n as f64 / size[0],
                        f[0],
                        f[1],
                        f[2],
                        fref[0],
                        fref[1],
                        fref[2],
                        100.0 * err(0),
                        100.0 * on_mesh(m),
                        100.0 * pd(m)
                    ),
                    f[0],
                    fref[0],
                    "relative error (vector)",
                    err(m),
                    tol,
                ));
            }
        }
    }
    Ok(out)
}

/// Run one case by name.
pub fn run_case(name: &str) -> Result<Vec<Check>, String> {
    match name {
        "p2-interpolation" => {
            let e = v::p2_interpolation_error();
            Ok(vec![Check::at_most(
                "P2 interpolation of a full quadratic (graded mesh, 5000 points)",
                "max abs error",
                e,
                0.0,
                "value",
                e,
                1e-12,
            )])
        }
        "manufactured" => Ok(v::check_manufactured(&[4, 8, 16])),
        "recovery" => Ok(v::check_recovery(&[8, 16, 32])),
        "sphere-uniform" => Ok(sphere_checks()),
        "cut-cell" => Ok(cut_cell_checks()),
        "side-wall-2d" => v::device_vs_2d(&scenario(SIDE_WALL), Quality::Validate),
        "cage-2d" => v::device_vs_2d(&scenario(CAGE), Quality::Validate),
        "edge-correction" => {
            let mut out = v::edge_correction_effect(&scenario(SIDE_WALL), Quality::Test)?;
            out.extend(v::edge_correction_effect(&scenario(CAGE), Quality::Test)?);
            Ok(out)
        }
        "cage-symmetry" => v::cage_symmetry(&scenario(CAGE)),
        "force-linear-field" => Ok(crate::force_cases::check_linear_field()),
        "force-quadratic-field" => Ok(crate::force_cases::check_quadratic_field()),
        "force-pair" => Ok(crate::force_cases::check_pair_table()),
        "force-single-sphere" => Ok(crate::force_cases::check_single_sphere()),
        "cm-factor" => Ok(crate::cm_cases::check_cm()),
        "stokes" => Ok(crate::stokes_cases::verification_cases()),
        "flow-momentum" => fv::momentum_checks(),
        "flow-couette-spin" => fv::couette_spin(24, 0.1),
        "channel-flow" => fv::channel_checks(),
        "flow-torque" => {
            let mut out = Vec::new();
            for cells in [12, 16, 20] {
                out.extend(fv::torque_rotation(cells, 0.2, 0.5)?);
            }
            Ok(out)
        }
        "settling-ten-cate" => fv::ten_cate_checks(
            &[
                ("E1", [16, 16, 26], None),
                ("E1", [20, 20, 32], None),
                ("E2", [16, 16, 26], None),
                ("E2", [20, 20, 32], None),
            ],
            Some(std::path::Path::new("docs/img")),
            "",
        ),
        // The finest meshes run here: E1 at a = 4.8 cells with twice the time step of
        // scenarios/ten_cate_e1.toml (the maximum moved by +0.2 % when it was doubled on
        // 32x32x51: docs/VALIDATION.md), E2 at a = 2.4 cells (about 50 + 4 min here).
        "settling-ten-cate-fine" => fv::ten_cate_checks(
            &[
                ("E1", [64, 64, 102], Some(5.08e-3)),
                ("E2", [32, 32, 51], None),
            ],
            Some(std::path::Path::new("docs/img")),
            "_fine",
        ),
        "settling-haberman" => fv::haberman_checks(16, &[0.1, 0.2, 0.3]),
        "force-near-edge" => near_edge_checks(),
        "ac-shelled-crossover" => crate::ac_cases::shelled_crossover_checks(),
        "ac-travelling-wave" => crate::ac_cases::travelling_wave_checks(),
        "ac-lossy-bead" => crate::ac_cases::lossy_bead_checks(),
        "ac-electrorotation-spin" => crate::ac_cases::electrorotation_spin_checks(),
        "ac" => {
            let mut out = v::ac_checks();
            out.extend(electrorotation_scenario_checks()?);
            Ok(out)
        }
        other => Err(format!(
            "unknown case `{other}`; allowed: {}, {}",
            CASES.join(", "),
            FULL_CASES.join(", ")
        )),
    }
}

/// Format a table of checks (markdown, so it can be pasted into docs/VALIDATION.md).
pub fn table(checks: &[Check]) -> String {
    let mut s = String::from("| case | quantity | computed | reference | measure | error | tolerance | result |\n|---|---|---|---|---|---|---|---|\n");
    for c in checks {
        let esc = |t: &str| t.replace('|', "\\|");
        s.push_str(&format!(
            "| {} | {} | {:.6e} | {:.6e} | {} | {:.3e} | {} | {} |\n",
            esc(&c.case),
            esc(&c.quantity),
            c.computed,
            c.reference,
            esc(&c.measure),
            c.error,
            c.tolerance,
            if c.pass { "pass" } else { "FAIL" }
        ));
    }
    s
}
