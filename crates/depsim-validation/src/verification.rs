//! Verification cases of the field solver against references nobody here wrote: exact
//! polynomial reproduction, a manufactured solution with its measured convergence rates, the
//! dielectric sphere in a uniform field (exact: 3 eps_c / (eps_p + 2 eps_c) E0 inside), the
//! particle-free device fields against an independent 2D finite-difference computation of the
//! cross-section ([`crate::reference2d`]), and the symmetries of the DEP cage.
//!
//! Each case returns [`Check`]s (computed, reference, tolerance, pass); `depsim validate`
//! prints them and docs/VALIDATION.md records the table. The unit tests run the cheap ones.

use depsim::assembly::{self, Dirichlet, P2Pattern, Scatter};
use depsim::electrostatics::{build_multigrid, ElectrodePatch, Electrostatics, PotentialOptions};
use depsim::fem::{self, CellReference, Sphere};
use depsim::linalg::cg::{pcg, CgParams, CgWorkspace};
use depsim::linalg::multigrid::MultigridParams;
use depsim::mesh::{AxisLines, Mesh};
use depsim::scenario::{Scenario, Wall};

/// One verified number.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Check {
    pub case: String,
    pub quantity: String,
    pub computed: f64,
    pub reference: f64,
    /// What is compared against `tolerance` (an error, a rate, ...), and how.
    pub measure: String,
    pub error: f64,
    pub tolerance: String,
    pub pass: bool,
}

impl Check {
    /// `error <= tol` passes.
    pub fn at_most(
        case: &str,
        quantity: &str,
        computed: f64,
        reference: f64,
        measure: &str,
        error: f64,
        tol: f64,
    ) -> Check {
        Check {
            case: case.into(),
            quantity: quantity.into(),
            computed,
            reference,
            measure: measure.into(),
            error,
            tolerance: format!("<= {tol:.3e}"),
            pass: error <= tol,
        }
    }

    /// `error >= tol` passes (a model that must be seen to fail, by at least this much).
    pub fn at_least(
        case: &str,
        quantity: &str,
        computed: f64,
        reference: f64,
        measure: &str,
        error: f64,
        tol: f64,
    ) -> Check {
        Check {
            tolerance: format!(">= {tol:.3e}"),
            pass: error >= tol,
            ..Check::at_most(case, quantity, computed, reference, measure, error, tol)
        }
    }

    /// `lo <= computed <= hi` passes (rates).
    pub fn in_range(
        case: &str,
        quantity: &str,
        computed: f64,
        reference: f64,
        lo: f64,
        hi: f64,
    ) -> Check {
        Check {
            case: case.into(),
            quantity: quantity.into(),
            computed,
            reference,
            measure: "value".into(),
            error: computed,
            tolerance: format!("in [{lo}, {hi}]"),
            pass: computed >= lo && computed <= hi,
        }
    }
}

/// Max abs error of P2 interpolation of a full quadratic at random points of a graded mesh.
pub fn p2_interpolation_error() -> f64 {
    let mesh = Mesh::new([
        AxisLines::snapped(1.0, 5, &[0.33], "x").unwrap(),
        AxisLines::uniform(0.7, 3),
        AxisLines::snapped(1.3, 4, &[0.2], "z").unwrap(),
    ]);
    let q = |x: [f64; 3]| {
        1.0 + 0.3 * x[0] - 2.0 * x[1] + x[2] + 1.5 * x[0] * x[0] - 0.7 * x[1] * x[1]
            + 0.2 * x[2] * x[2]
            + 0.9 * x[0] * x[1]
            - 1.1 * x[1] * x[2]
            + 0.4 * x[0] * x[2]
    };
    let vals: Vec<f64> = (0..mesh.n_p2()).map(|n| q(mesh.p2_point(n))).collect();
    let mut lcg = depsim::linalg::Lcg::new(7);
    let mut rnd = || lcg.uniform();
    let mut err: f64 = 0.0;
    for _ in 0..5000 {
        let x = [rnd(), 0.7 * rnd(), 1.3 * rnd()];
        let loc = mesh.locate(x).unwrap();
        let nodes = mesh.tet_nodes(loc.cell, loc.tet);
        let w = fem::p2_values(loc.bary);
        let v: f64 = (0..10).map(|a| w[a] * vals[nodes[a]]).sum();
        err = err.max((v - q(x)).abs());
    }
    err
}

/// Errors of the manufactured solution u = sin(pi x) sin(pi y) sin(pi z) + x of
/// -div(eps grad u) = f, eps = 1 + x^2/2 + yz/4, on the unit cube with n^3 cells and u
/// imposed on the whole boundary: (h, L2 error, H1-seminorm error, CG iterations).
pub fn manufactured(n: usize) -> (f64, f64, f64, usize) {
    use std::f64::consts::PI;
    let u = |x: [f64; 3]| (PI * x[0]).sin() * (PI * x[1]).sin() * (PI * x[2]).sin() + x[0];
    let grad_u = |x: [f64; 3]| {
        let (sx, sy, sz) = ((PI * x[0]).sin(), (PI * x[1]).sin(), (PI * x[2]).sin());
        let (cx, cy, cz) = ((PI * x[0]).cos(), (PI * x[1]).cos(), (PI * x[2]).cos());
        [
            PI * cx * sy * sz + 1.0,
            PI * sx * cy * sz,
            PI * sx * sy * cz,
        ]
    };
    let eps = |x: [f64; 3]| 1.0 + 0.5 * x[0] * x[0] + 0.25 * x[1] * x[2];
    let f = |x: [f64; 3]| {
        let g = grad_u(x);
        let ge = [x[0], 0.25 * x[2], 0.25 * x[1]];
        let lap = -3.0 * PI * PI * (PI * x[0]).sin() * (PI * x[1]).sin() * (PI * x[2]).sin();
        -(ge[0] * g[0] + ge[1] * g[1] + ge[2] * g[2] + eps(x) * lap)
    };
    let mesh = Mesh::uniform([1.0, 1.0, 1.0], [n, n, n]);
    let reference = CellReference::new();
    let scatter = Scatter::new(&reference);
    let pattern = P2Pattern::new(&mesh, &reference);
    let rule = fem::tet_rule_collapsed(4);
    let phys = |c: [usize; 3], g: &fem::TetGeom, l: [f64; 4]| {
        let o = mesh.cell_origin(c);
        let h = mesh.cell_widths(c);
        let mut x = [0.0; 3];
        for v in 0..4 {
            for k in 0..3 {
                x[k] += l[v] * (o[k] + g.corners[v][k] * h[k]);
            }
        }
        x
    };
    let mut raw = vec![0.0; pattern.matrix.nnz()];
    assembly::assemble(&mesh, &pattern, &scatter, &reference, &mut raw, |c, k| {
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        for t in 0..6 {
            let g = fem::tet_geom(h, r, t);
            let nodes = depsim::mesh::tet_block_nodes(r, t);
            for &(l, w) in &rule {
                let e = eps(phys(c, &g, l)) * w * g.volume;
                let gr = fem::p2_grads(&g, l);
                for i in 0..10 {
                    for j in 0..10 {
                        k[nodes[i]][nodes[j]] +=
                            e * (gr[i][0] * gr[j][0] + gr[i][1] * gr[j][1] + gr[i][2] * gr[j][2]);
                    }
                }
            }
        }
        true
    });
    let mut load = vec![0.0; mesh.n_p2()];
    for ci in 0..mesh.n_cells() {
        let c = mesh.cell_coords(ci);
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        for t in 0..6 {
            let g = fem::tet_geom(h, r, t);
            let nodes = mesh.tet_nodes(c, t);
            for &(l, w) in &rule {
                let fv = f(phys(c, &g, l)) * w * g.volume;
                let phi = fem::p2_values(l);
                for a in 0..10 {
                    load[nodes[a]] += fv * phi[a];
                }
            }
        }
    }
    let d = mesh.p2_dims();
    let mut fixed = vec![false; mesh.n_p2()];
    let mut value = vec![0.0; mesh.n_p2()];
    for node in 0..mesh.n_p2() {
        let p = mesh.p2_coords(node);
        if (0..3).any(|k| p[k] == 0 || p[k] == d[k] - 1) {
            fixed[node] = true;
            value[node] = u(mesh.p2_point(node));
        }
    }
    let bc = Dirichlet { fixed, value };
    let mut sys = pattern.matrix.clone();
    let mut b = vec![0.0; mesh.n_p2()];
    assembly::eliminate_dirichlet(&pattern.matrix, &raw, &load, &bc, &mut sys.vals, &mut b);
    let mut mg =
        build_multigrid(&mesh, sys.clone(), &bc, &MultigridParams::default()).expect("multigrid");
    let mut x: Vec<f64> = (0..mesh.n_p2())
        .map(|i| if bc.fixed[i] { bc.value[i] } else { 0.0 })
        .collect();
    let mut ws = CgWorkspace::new(mesh.n_p2());
    let info = pcg(
        &sys,
        &mut mg,
        &b,
        &mut x,
        &CgParams {
            rtol: 1e-12,
            atol: 0.0,
            max_iter: 500,
            ..CgParams::default()
        },
        &mut ws,
    )
    .expect("cg");
    let mut l2 = 0.0;
    let mut h1 = 0.0;
    for ci in 0..mesh.n_cells() {
        let c = mesh.cell_coords(ci);
        let (h, r) = (mesh.cell_widths(c), Mesh::reflection(c));
        for t in 0..6 {
            let g = fem::tet_geom(h, r, t);
            let nodes = mesh.tet_nodes(c, t);
            for &(l, w) in &rule {
                let p = phys(c, &g, l);
                let phi = fem::p2_values(l);
                let gr = fem::p2_grads(&g, l);
                let mut uh = 0.0;
                let mut guh = [0.0; 3];
                for a in 0..10 {
                    uh += x[nodes[a]] * phi[a];
                    for k in 0..3 {
                        guh[k] += x[nodes[a]] * gr[a][k];
                    }
                }
                let gu = grad_u(p);
                l2 += w * g.volume * (uh - u(p)).powi(2);
                h1 += w
                    * g.volume
                    * ((guh[0] - gu[0]).powi(2)
                        + (guh[1] - gu[1]).powi(2)
                        + (guh[2] - gu[2]).powi(2));
            }
        }
    }
    (1.0 / n as f64, l2.sqrt(), h1.sqrt(), info.iterations)
}

/// Observed rates log(e_i / e_{i+1}) / log(h_i / h_{i+1}).
pub fn rates(h: &[f64], e: &[f64]) -> Vec<f64> {
    (0..h.len() - 1)
        .map(|i| (e[i] / e[i + 1]).ln() / (h[i] / h[i + 1]).ln())
        .collect()
}

/// The recovered field of the harmonic potential phi = 1/|x - x0| (x0 outside the box, exact
/// potential on every wall, no particles) on n x n/2 x n cells of a 1 x 0.5 x 1 box: the
/// largest nodal errors of E and of grad|E|^2 over all P2 nodes, walls included, each relative
/// to its largest exact value.
pub fn recovery_errors_harmonic(n: usize) -> (f64, f64) {
    let x0 = [-0.5, 0.3, 1.4];
    let phi = move |x: [f64; 3]| {
        1.0 / ((x[0] - x0[0]).powi(2) + (x[1] - x0[1]).powi(2) + (x[2] - x0[2]).powi(2)).sqrt()
    };
    let es = crate::force_cases::exact_box([1.0, 0.5, 1.0], [n, n / 2, n], 1.0, &[], &phi)
        .expect("exact-box potential solve");
    let field = es.field();
    let (mut err, mut big) = ([0.0f64; 2], [0.0f64; 2]);
    for (i, x) in es.mesh.p2_points().into_iter().enumerate() {
        let d = [x[0] - x0[0], x[1] - x0[1], x[2] - x0[2]];
        let r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
        // E = -grad phi = d / r^3, |E|^2 = r^-4, grad|E|^2 = -4 d / r^6.
        let exact = [
            d.map(|v| v / r2.powf(1.5)),
            d.map(|v| -4.0 * v / r2.powi(3)),
        ];
        let got = [field.e[i], field.grad_e2[i]];
        for j in 0..2 {
            let e = (0..3)
                .map(|k| (got[j][k] - exact[j][k]).powi(2))
                .sum::<f64>();
            err[j] = err[j].max(e.sqrt());
            big[j] = big[j].max((0..3).map(|k| exact[j][k].powi(2)).sum::<f64>().sqrt());
        }
    }
    (err[0] / big[0], err[1] / big[1])
}

/// Convergence of the recovered E and grad|E|^2 ([`recovery_errors_harmonic`]) against the
/// exact field: observed orders of the largest nodal error.
pub fn check_recovery(ns: &[usize]) -> Vec<Check> {
    let res: Vec<(f64, f64)> = ns.iter().map(|&n| recovery_errors_harmonic(n)).collect();
    let h: Vec<f64> = ns.iter().map(|&n| 1.0 / n as f64).collect();
    let case = "recovered field of phi = 1/|x - x0| (exact potential on the box, no particles)";
    let mut out = vec![];
    // Expected: third order for E (the fit's gradient), second for grad|E|^2 (its Hessian).
    for (j, (name, expect, lo)) in [("E", 3.0, 2.5), ("grad|E|^2", 2.0, 1.8)]
        .into_iter()
        .enumerate()
    {
        let e: Vec<f64> = res.iter().map(|r| if j == 0 { r.0 } else { r.1 }).collect();
        let r = rates(&h, &e);
        for i in 0..r.len() {
            out.push(Check::in_range(
                case,
                &format!(
                    "{name}: order of the largest nodal error, n = {} -> {} ({:.2e} -> {:.2e})",
                    ns[i],
                    ns[i + 1],
                    e[i],
                    e[i + 1]
                ),
                r[i],
                expect,
                lo,
                4.5,
            ));
        }
    }
    out
}

pub fn check_manufactured(ns: &[usize]) -> Vec<Check> {
    let res: Vec<_> = ns.iter().map(|&n| manufactured(n)).collect();
    let h: Vec<f64> = res.iter().map(|r| r.0).collect();
    let l2: Vec<f64> = res.iter().map(|r| r.1).collect();
    let h1: Vec<f64> = res.iter().map(|r| r.2).collect();
    let rl2 = rates(&h, &l2);
    let rh1 = rates(&h, &h1);
    let mut out = vec![];
    for i in 0..rl2.len() {
        let tag = format!("n = {} -> {}", ns[i], ns[i + 1]);
        out.push(Check::in_range(
            "manufactured div(eps grad u) = f",
            &format!("L2 rate, {tag}"),
            rl2[i],
            3.0,
            2.7,
            3.3,
        ));
        out.push(Check::in_range(
            "manufactured div(eps grad u) = f",
            &format!("H1 rate, {tag}"),
            rh1[i],
            2.0,
            1.8,
            2.2,
        ));
    }
    out
}

/// A sphere of radius `a` at the centre of a cube of side `l` between electrodes covering
/// x- (at `v`) and x+ (at 0): the mean of the raw field over points well inside the sphere,
/// against 3 eps_c / (eps_p + 2 eps_c) E0 with E0 = v / l. Returns (a/h, relative error of
/// Ex inside, max relative transverse component, iterations).
pub fn sphere_in_uniform_field(
    n: usize,
    a_over_l: f64,
    eps_p: f64,
    depth: u32,
    exact_bc: bool,
) -> (f64, f64, f64, usize) {
    sphere_in_uniform_field_with(n, a_over_l, eps_p, depth, exact_bc, true)
}

/// As [`sphere_in_uniform_field`], choosing the cut-cell treatment: `laminate` (the default
/// of the solver) or the exact integration of the permittivity jump.
pub fn sphere_in_uniform_field_with(
    n: usize,
    a_over_l: f64,
    eps_p: f64,
    depth: u32,
    exact_bc: bool,
    laminate: bool,
) -> (f64, f64, f64, usize) {
    let l = 1.0;
    let v = 1.0;
    let mesh = Mesh::uniform([l, l, l], [n, n, n]);
    let a = a_over_l * l;
    let c = [0.5 * l, 0.5 * l, 0.5 * l];
    let electrodes = if exact_bc {
        // Every wall an electrode carrying the exact potential of a sphere in an unbounded
        // uniform field: phi = -E0 (x - xc) (1 - beta a^3 / r^3) outside, V/2 at the centre.
        let beta = (eps_p - 1.0) / (eps_p + 2.0);
        let e0 = v / l;
        Wall::ALL
            .iter()
            .map(|&w| ElectrodePatch {
                wall: w,
                extent: [[0.0, l]; 3],
                voltage: f64::NAN,
            })
            .map(|mut e| {
                e.extent[e.wall.axis()] = if e.wall.is_upper() {
                    [l, l]
                } else {
                    [0.0, 0.0]
                };
                e
            })
            .collect::<Vec<_>>()
            .into_iter()
            .map(|e| (e, beta, e0))
            .map(|(e, _, _)| e)
            .collect::<Vec<_>>()
    } else {
        vec![
            ElectrodePatch {
                wall: Wall::XMinus,
                extent: [[0.0, 0.0], [0.0, l], [0.0, l]],
                voltage: v,
            },
            ElectrodePatch {
                wall: Wall::XPlus,
                extent: [[l, l], [0.0, l], [0.0, l]],
                voltage: 0.0,
            },
        ]
    };
    let exact_phi = move |x: [f64; 3]| {
        let beta = (eps_p - 1.0) / (eps_p + 2.0);
        let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        0.5 * v - v / l * d[0] * (1.0 - beta * a.powi(3) / r.powi(3))
    };
    let opts = PotentialOptions {
        cut_depth: depth,
        laminate,
        rtol: 1e-10,
        ..Default::default()
    };
    let sphere = [Sphere {
        center: c,
        radius: a,
        eps: eps_p,
    }];
    let mut es = if exact_bc {
        Electrostatics::new_with_dirichlet(mesh, 1.0, &electrodes, &exact_phi, &sphere, opts)
            .expect("setup")
    } else {
        Electrostatics::new(mesh, 1.0, &electrodes, &sphere, opts).expect("setup")
    };
    let info = es.solve(false).expect("solve");
    let field = es.field();
    let exact = 3.0 / (eps_p + 2.0) * v / l;
    // Average over points inside r < a/2 (a regular lattice), raw element gradient.
    let m = 6;
    let mut sum = [0.0; 3];
    let mut count = 0.0;
    for i in 0..m {
        for j in 0..m {
            for k in 0..m {
                let p = [
                    c[0] + a * (-0.5 + (i as f64 + 0.5) / m as f64),
                    c[1] + a * (-0.5 + (j as f64 + 0.5) / m as f64),
                    c[2] + a * (-0.5 + (k as f64 + 0.5) / m as f64),
                ];
                if ((p[0] - c[0]).powi(2) + (p[1] - c[1]).powi(2) + (p[2] - c[2]).powi(2)).sqrt()
                    > 0.5 * a
                {
                    continue;
                }
                let e = field.raw_e(p).unwrap();
                for q in 0..3 {
                    sum[q] += e[q];
                }
                count += 1.0;
            }
        }
    }
    let mean = [sum[0] / count, sum[1] / count, sum[2] / count];
    let h = l / n as f64;
    (
        (a / h),
        (mean[0] - exact) / exact,
        mean[1].abs().max(mean[2].abs()) / exact,
        info.iterations,
    )
}

/// Cross-section electrodes of a scenario whose electrodes are full depth in y.
pub fn cross_section(sc: &Scenario) -> Option<Vec<crate::reference2d::Electrode2d>> {
    use crate::reference2d::{Electrode2d, Side};
    let mut out = vec![];
    for e in &sc.electrodes {
        if e.extent[1][0] > 0.0
            || (e.extent[1][1] - sc.domain.size[1]).abs() > 1e-12 * sc.domain.size[1]
        {
            return None;
        }
        let (side, lo, hi) = match e.wall {
            Wall::XMinus => (Side::XMinus, e.extent[2][0], e.extent[2][1]),
            Wall::XPlus => (Side::XPlus, e.extent[2][0], e.extent[2][1]),
            Wall::ZMinus => (Side::ZMinus, e.extent[0][0], e.extent[0][1]),
            Wall::ZPlus => (Side::ZPlus, e.extent[0][0], e.extent[0][1]),
            _ => return None,
        };
        out.push(Electrode2d {
            side,
            lo,
            hi,
            voltage: e.voltage,
        });
    }
    Some(out)
}

/// Electrode end points in the xz plane.
fn electrode_ends(sc: &Scenario) -> Vec<[f64; 2]> {
    let (lx, lz) = (sc.domain.size[0], sc.domain.size[2]);
    let mut out = vec![];
    for e in &sc.electrodes {
        match e.wall {
            Wall::XMinus | Wall::XPlus => {
                let x = if e.wall == Wall::XMinus { 0.0 } else { lx };
                out.push([x, e.extent[2][0]]);
                out.push([x, e.extent[2][1]]);
            }
            Wall::ZMinus | Wall::ZPlus => {
                let z = if e.wall == Wall::ZMinus { 0.0 } else { lz };
                out.push([e.extent[0][0], z]);
                out.push([e.extent[0][1], z]);
            }
            _ => {}
        }
    }
    out
}

/// Comparison points: a lattice on y = Ly/2 at least 0.1 L from every electrode end and
/// 0.05 L from the walls.
pub fn comparison_points(sc: &Scenario, m: usize) -> Vec<[f64; 3]> {
    let s = sc.domain.size;
    let l = s[0].max(s[2]);
    let ends = electrode_ends(sc);
    let mut out = vec![];
    for i in 0..=m {
        for k in 0..=m {
            let x = s[0] * (0.05 + 0.9 * i as f64 / m as f64);
            let z = s[2] * (0.05 + 0.9 * k as f64 / m as f64);
            if ends
                .iter()
                .all(|e| ((x - e[0]).powi(2) + (z - e[1]).powi(2)).sqrt() >= 0.1 * l)
            {
                out.push([x, 0.5 * s[1], z]);
            }
        }
    }
    out
}

/// Errors of the particle-free 3D field against the 2D reference at the comparison points.
#[derive(Clone, Debug)]
pub struct DeviceErrors {
    pub points: usize,
    /// Worst pointwise relative error of |E| (relative to the local value, floored at 5 % of
    /// the largest value over the points: the cage centre has |E| = 0) and its point.
    pub worst_e: (f64, [f64; 3], f64, f64),
    pub median_e: f64,
    /// Worst error of |E| relative to the largest |E| over the points (the field scale).
    pub worst_e_scale: f64,
    /// The same three for the vector grad|E|^2 (x and z components).
    pub worst_g: (f64, [f64; 3], f64, f64),
    pub median_g: f64,
    pub worst_g_scale: f64,
    /// Largest |E_y| / max |E| (the 3D field must not vary in y).
    pub worst_y: f64,
}

/// The particle-free field of a device (its scenario's mesh) against the 2D reference.
pub fn device_errors(
    sc: &Scenario,
    reference: &crate::reference2d::Field2d,
) -> Result<DeviceErrors, String> {
    let mut sc0 = sc.clone();
    sc0.particles.clear();
    let mut es = Electrostatics::for_scenario(&sc0, PotentialOptions::default())
        .map_err(|e| e.to_string())?;
    es.solve(false).map_err(|e| e.to_string())?;
    let field = es.field();
    let pts = comparison_points(sc, 16);
    let ref_e: Vec<f64> = pts.iter().map(|p| reference.abs_e(p[0], p[2])).collect();
    let ref_g: Vec<[f64; 2]> = pts.iter().map(|p| reference.grad_e2(p[0], p[2])).collect();
    let got: Vec<_> = pts.iter().map(|p| field.at(*p).unwrap()).collect();
    let emax = ref_e.iter().cloned().fold(0.0, f64::max);
    let gmag: Vec<f64> = ref_g
        .iter()
        .map(|g| (g[0] * g[0] + g[1] * g[1]).sqrt())
        .collect();
    let gmax = gmag.iter().cloned().fold(0.0, f64::max);
    let mut ee = vec![];
    let mut eg = vec![];
    let mut d = DeviceErrors {
        points: pts.len(),
        worst_e: (0.0, [0.0; 3], 0.0, 0.0),
        median_e: 0.0,
        worst_e_scale: 0.0,
        worst_g: (0.0, [0.0; 3], 0.0, 0.0),
        median_g: 0.0,
        worst_g_scale: 0.0,
        worst_y: 0.0,
    };
    for i in 0..pts.len() {
        let de = (got[i].abs_e - ref_e[i]).abs();
        let e_rel = de / ref_e[i].max(0.05 * emax);
        let dg = ((got[i].grad_e2[0] - ref_g[i][0]).powi(2)
            + (got[i].grad_e2[2] - ref_g[i][1]).powi(2))
        .sqrt();
        let g_rel = dg / gmag[i].max(0.05 * gmax);
        let gm = (got[i].grad_e2[0].powi(2) + got[i].grad_e2[2].powi(2)).sqrt();
        if e_rel > d.worst_e.0 {
            d.worst_e = (e_rel, pts[i], got[i].abs_e, ref_e[i]);
        }
        if g_rel > d.worst_g.0 {
            d.worst_g = (g_rel, pts[i], gm, gmag[i]);
        }
        d.worst_e_scale = d.worst_e_scale.max(de / emax);
        d.worst_g_scale = d.worst_g_scale.max(dg / gmax);
        d.worst_y = d.worst_y.max(got[i].e[1].abs() / emax);
        ee.push(e_rel);
        eg.push(g_rel);
    }
    let med = |mut v: Vec<f64>| {
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v[v.len() / 2]
    };
    d.median_e = med(ee);
    d.median_g = med(eg);
    Ok(d)
}

/// The 2D reference of a device whose electrodes are full depth on the x and z walls.
pub fn reference_2d(
    sc: &Scenario,
    quality: crate::reference2d::Quality,
) -> Result<crate::reference2d::Field2d, String> {
    let els = cross_section(sc).ok_or("electrodes are not full depth on x/z walls")?;
    crate::reference2d::Field2d::solve(sc.domain.size[0], sc.domain.size[2], &els, quality)
}

/// The particle-free field of a device against the 2D reference: at the scenario's mesh
/// (the accuracy targets, pointwise and relative to the field scale), and the
/// observed convergence order of the median |E| error on cubic-cell meshes with 16, 32 and
/// 64 cells in x and z.
pub fn device_vs_2d(
    sc: &Scenario,
    quality: crate::reference2d::Quality,
) -> Result<Vec<Check>, String> {
    let reference = reference_2d(sc, quality)?;
    let d = device_errors(sc, &reference)?;
    let c = sc.domain.cells;
    let name = format!(
        "{} vs 2D reference, {}x{}x{} cells, {} points",
        sc.title, c[0], c[1], c[2], d.points
    );
    let pt = |p: [f64; 3]| format!("({:.3}, {:.3}) mm", p[0] * 1e3, p[2] * 1e3);
    let mut out = vec![
        Check::at_most(
            &name,
            &format!("|E| [V/m], worst point {}", pt(d.worst_e.1)),
            d.worst_e.2,
            d.worst_e.3,
            "relative error, pointwise",
            d.worst_e.0,
            5e-3,
        ),
        Check::at_most(
            &name,
            "|E|, median over the points",
            d.median_e,
            0.0,
            "relative error, pointwise",
            d.median_e,
            5e-3,
        ),
        Check::at_most(
            &name,
            "|E|, worst point",
            d.worst_e_scale,
            0.0,
            "error / max|E|",
            d.worst_e_scale,
            5e-3,
        ),
        Check::at_most(
            &name,
            &format!("|grad|E|^2| [V^2/m^3], worst point {}", pt(d.worst_g.1)),
            d.worst_g.2,
            d.worst_g.3,
            "relative error (vector), pointwise",
            d.worst_g.0,
            2e-2,
        ),
        Check::at_most(
            &name,
            "grad|E|^2, median over the points",
            d.median_g,
            0.0,
            "relative error (vector), pointwise",
            d.median_g,
            2e-2,
        ),
        Check::at_most(
            &name,
            "grad|E|^2, worst point",
            d.worst_g_scale,
            0.0,
            "error / max|grad|E|^2|",
            d.worst_g_scale,
            2e-2,
        ),
        Check::at_most(
            &name,
            "|E_y| / max|E|",
            d.worst_y,
            0.0,
            "max",
            d.worst_y,
            1e-6,
        ),
    ];
    // Mesh convergence on cubic cells (n x n/2 x n); flat cells (few in y) would do for a
    // y-independent field, but their stretched tetrahedra spoil derivatives.
    let ns = [16usize, 32, 64];
    let mut med = vec![];
    let mut worst = vec![];
    for &n in &ns {
        let mut m = sc.clone();
        m.particles.clear();
        m.domain.cells = [n, n / 2, n];
        let d = device_errors(&m, &reference)?;
        med.push(d.median_e);
        worst.push(d.worst_e.0);
    }
    let h: Vec<f64> = ns.iter().map(|&n| 1.0 / n as f64).collect();
    let r = rates(&h, &med);
    let rw = rates(&h, &worst);
    for i in 0..r.len() {
        out.push(Check::in_range(
            &format!("{}: |E| error against cells (n x n/2 x n)", sc.title),
            &format!(
                "observed order of the median error, n = {} -> {} ({:.2e} -> {:.2e}; worst {:.2e} -> {:.2e}, order {:.2})",
                ns[i],
                ns[i + 1],
                med[i],
                med[i + 1],
                worst[i],
                worst[i + 1],
                rw[i]
            ),
            r[i],
            2.0,
            0.8,
            3.5,
        ));
    }
    Ok(out)
}

/// The electrode-edge correction ([`depsim::electrostatics::EDGE_SHIFT_P2`]): the median and
/// worst |E| error against the 2D reference with and without it, at the scenario's mesh.
pub fn edge_correction_effect(
    sc: &Scenario,
    quality: crate::reference2d::Quality,
) -> Result<Vec<Check>, String> {
    let reference = reference_2d(sc, quality)?;
    let mut on = sc.clone();
    on.field.edge_correction = true;
    let mut off = sc.clone();
    off.field.edge_correction = false;
    let a = device_errors(&on, &reference)?;
    let b = device_errors(&off, &reference)?;
    let name = format!("{}: electrode-edge correction", sc.title);
    Ok(vec![
        Check::at_most(
            &name,
            &format!(
                "median |E| error with / without ({:.2e} / {:.2e})",
                a.median_e, b.median_e
            ),
            a.median_e / b.median_e,
            1.0,
            "ratio",
            a.median_e / b.median_e,
            0.5,
        ),
        Check::at_most(
            &name,
            &format!(
                "worst |E| error with / without ({:.2e} / {:.2e})",
                a.worst_e.0, b.worst_e.0
            ),
            a.worst_e.0 / b.worst_e.0,
            1.0,
            "ratio",
            a.worst_e.0 / b.worst_e.0,
            0.5,
        ),
    ])
}

/// Symmetries of the particle-free cage: |E| at the centre, and the largest relative
/// difference of |E| between points related by the mirror x -> L - x, z -> L - z and the swap
/// x <-> z, over a lattice on y = Ly/2.
pub fn cage_symmetry(sc: &Scenario) -> Result<Vec<Check>, String> {
    let mut sc0 = sc.clone();
    sc0.particles.clear();
    let mut es = Electrostatics::for_scenario(
        &sc0,
        PotentialOptions {
            rtol: 1e-10,
            ..Default::default()
        },
    )
    .map_err(|e| e.to_string())?;
    es.solve(false).map_err(|e| e.to_string())?;
    let field = es.field();
    let s = sc.domain.size;
    let e0 = sc.max_voltage_difference() / s[0];
    let centre = field.at([0.5 * s[0], 0.5 * s[1], 0.5 * s[2]]).unwrap();
    let m = 12;
    let mut worst: f64 = 0.0;
    for i in 0..=m {
        for k in 0..=m {
            let x = s[0] * (0.04 + 0.92 * i as f64 / m as f64);
            let z = s[2] * (0.04 + 0.92 * k as f64 / m as f64);
            let y = 0.5 * s[1];
            let base = field.at([x, y, z]).unwrap().abs_e;
            for q in [
                [s[0] - x, y, z],
                [x, y, s[2] - z],
                [z * s[0] / s[2], y, x * s[2] / s[0]],
            ] {
                let other = field.at(q).unwrap().abs_e;
                worst = worst.max((other - base).abs() / e0);
            }
        }
    }
    let name = "DEP cage symmetries (particle-free)";
    Ok(vec![
        Check::at_most(
            name,
            "|E| at the centre / E0",
            centre.abs_e / e0,
            0.0,
            "value",
            centre.abs_e / e0,
            1e-7,
        ),
        Check::at_most(
            name,
            "mirror and swap: max | |E|(p) - |E|(q) | / E0",
            worst,
            0.0,
            "value",
            worst,
            1e-7,
        ),
    ])
}

// ---------------------------------------------------------------------------------------------
// AC (complex potential) cases: a lossy sphere in a uniform complex field with the exact
// potential on the whole box, in-phase (interior field) and rotating (electrorotation torque),
// and a shelled cell in a linear field (force sign between its crossovers).

use depsim::dielectric::Complex;
use depsim::electrostatics::{AcElectrode, AcElectrostatics, LossySphere};
use depsim::forces::{self, ForceParticle, MstOptions, SphereRule};

fn c3(a: [Complex; 3], b: [f64; 3]) -> Complex {
    let mut s = Complex::real(0.0);
    for k in 0..3 {
        s = s + b[k] * a[k];
    }
    s
}

/// Every wall an electrode whose nodes take the exact potential (NaN voltage).
fn exact_walls(size: [f64; 3]) -> Vec<AcElectrode> {
    Wall::ALL
        .iter()
        .map(|&w| {
            let mut extent = [[0.0, size[0]], [0.0, size[1]], [0.0, size[2]]];
            let k = w.axis();
            extent[k] = if w.is_upper() {
                [size[k], size[k]]
            } else {
                [0.0, 0.0]
            };
            AcElectrode {
                patch: ElectrodePatch {
                    wall: w,
                    extent,
                    voltage: f64::NAN,
                },
                phase_deg: 0.0,
            }
        })
        .collect()
}

/// A lossy sphere (a = 0.2, centre of the unit cube, n^3 cells) of relative complex
/// permittivity `eps_p` in a liquid of `eps_c`, in the uniform complex field `e0` + the linear
/// real field `q` (x - x_c) (q symmetric traceless, may be zero), with the exact
/// unbounded-medium potential on the whole box: outside, phi = -(E0.d)(1 - K a^3/r^3) -
/// (d.Q.d/2)(1 - G2 a^5/r^5), K = (eps_p - eps_c)/(eps_p + 2 eps_c), G2 = 2 (eps_p -
/// eps_c)/(2 eps_p + 3 eps_c), in complex arithmetic (superposition holds for complex
/// coefficients). Returns the solved problem.
pub fn lossy_sphere_exact_box(
    n: usize,
    eps_p: Complex,
    eps_c: Complex,
    e0: [Complex; 3],
    q: [[f64; 3]; 3],
    options: PotentialOptions,
) -> Result<(AcElectrostatics, depsim::linalg::cg::CgInfo), String> {
    let g = depsim::electrostatics::ac::GmresParams::default();
    lossy_sphere_exact_box_with(n, eps_p, eps_c, e0, q, options, g)
}

/// As [`lossy_sphere_exact_box`] with the GMRES parameters given.
pub fn lossy_sphere_exact_box_with(
    n: usize,
    eps_p: Complex,
    eps_c: Complex,
    e0: [Complex; 3],
    q: [[f64; 3]; 3],
    options: PotentialOptions,
    gmres: depsim::electrostatics::ac::GmresParams,
) -> Result<(AcElectrostatics, depsim::linalg::cg::CgInfo), String> {
    let (a, c) = (0.2, [0.5; 3]);
    let k = (eps_p - eps_c) / (eps_p + 2.0 * eps_c);
    let g2 = 2.0 * ((eps_p - eps_c) / (2.0 * eps_p + 3.0 * eps_c));
    let phi = move |x: [f64; 3]| {
        let d = [x[0] - c[0], x[1] - c[1], x[2] - c[2]];
        let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let one = Complex::real(1.0);
        let dqd: f64 = (0..3)
            .map(|i| (0..3).map(|j| d[i] * q[i][j] * d[j]).sum::<f64>())
            .sum();
        let lin = -(c3(e0, d) * (one - (a / r).powi(3) * k));
        let quad = -(0.5 * dqd) * (one - (a / r).powi(5) * g2);
        lin + quad
    };
    let sphere = LossySphere {
        center: c,
        radius: a,
        eps: eps_p,
    };
    let mut es = AcElectrostatics::new_with_dirichlet(
        Mesh::uniform([1.0; 3], [n; 3]),
        eps_c,
        &exact_walls([1.0; 3]),
        &phi,
        &[sphere],
        options,
    )
    .map_err(|e| e.to_string())?;
    es.gmres = gmres;
    let info = es.solve(false).map_err(|e| e.to_string())?;
    Ok((es, info))
}

/// The interior field of a lossy sphere in a uniform complex field against the exact
/// 3 eps_c / (eps_p + 2 eps_c) E0 = (1 - K) E0: mean raw element field over r < a/2, complex
/// vector error |E_h - E| / |E|. Returns (a/h, error, GMRES iterations).
pub fn lossy_sphere_interior(
    n: usize,
    eps_p: Complex,
    eps_c: Complex,
    e0: [Complex; 3],
) -> Result<(f64, f64, usize), String> {
    let opts = PotentialOptions {
        rtol: 1e-10,
        ..Default::default()
    };
    let (es, info) = lossy_sphere_exact_box(n, eps_p, eps_c, e0, [[0.0; 3]; 3], opts)?;
    let field = es.field();
    let (a, c) = (0.2, [0.5; 3]);
    let m = 6;
    let (mut sr, mut si, mut count) = ([0.0; 3], [0.0; 3], 0.0);
    for i in 0..m {
        for j in 0..m {
            for l in 0..m {
                let p = [
                    c[0] + a * (-0.5 + (i as f64 + 0.5) / m as f64),
                    c[1] + a * (-0.5 + (j as f64 + 0.5) / m as f64),
                    c[2] + a * (-0.5 + (l as f64 + 0.5) / m as f64),
                ];
                let r2: f64 = (0..3).map(|k| (p[k] - c[k]).powi(2)).sum();
                if r2.sqrt() > 0.5 * a {
                    continue;
                }
                let (er, ei) = (field.raw_e(p).unwrap(), field.raw_e_im(p).unwrap());
                for k in 0..3 {
                    sr[k] += er[k];
                    si[k] += ei[k];
                }
                count += 1.0;
            }
        }
    }
    let inside = 3.0 * eps_c / (eps_p + 2.0 * eps_c);
    let (mut err2, mut ref2) = (0.0, 0.0);
    for k in 0..3 {
        let ex = inside * e0[k];
        err2 += (sr[k] / count - ex.re).powi(2) + (si[k] / count - ex.im).powi(2);
        ref2 += ex.re * ex.re + ex.im * ex.im;
    }
    Ok((a * n as f64, (err2 / ref2).sqrt(), info.iterations))
}

/// (MST torque, MST force, closed-form torque).
pub type ErResult = ([f64; 3], [f64; 3], [f64; 3]);

/// Electrorotation: the sphere in the rotating field E0 = (1, 0, j) (RMS phasor; the field
/// turns in the xz-plane with constant |E| and E . E^* = 2), the exact potential on the box.
/// Returns (MST torque, MST force, closed-form torque -4 pi eps0 eps_c a^3 Im K Im(E0 x E0^*))
/// in N m and N (E in V/m, lengths in m: the unit cube).
pub fn electrorotation(n: usize, eps_p: Complex, eps_c: Complex) -> Result<ErResult, String> {
    let e0 = [
        Complex::real(1.0),
        Complex::real(0.0),
        Complex::new(0.0, 1.0),
    ];
    let opts = PotentialOptions {
        rtol: 1e-10,
        ..Default::default()
    };
    let (es, _) = lossy_sphere_exact_box(n, eps_p, eps_c, e0, [[0.0; 3]; 3], opts)?;
    let field = es.field();
    let k = (eps_p - eps_c) / (eps_p + 2.0 * eps_c);
    let p = ForceParticle::with_cm([0.5; 3], 0.2, k);
    let mo = MstOptions::default();
    let rule = SphereRule::gauss_product(mo.rule_points).map_err(|e| e.to_string())?;
    let r = forces::mst_radius(&[p], 0, [1.0; 3], mo.clearance_fraction);
    let (f, t) = forces::mst_on_sphere(&field, eps_c.re, p.center, r, &rule, mo.sample)
        .map_err(|e| e.to_string())?;
    // Im(E0 x E0^*) = Im((1,0,j) x (1,0,-j)) = (0, 2, 0).
    let exact_y = -4.0
        * std::f64::consts::PI
        * depsim::dielectric::EPS0
        * eps_c.re
        * 0.2f64.powi(3)
        * k.im
        * 2.0;
    Ok((t, f, [0.0, exact_y, 0.0]))
}

/// A shelled cell (the membrane model of [`depsim::dielectric`]'s tests: radius 5 um,
/// cytoplasm 60 / 0.5 S/m, membrane 5 nm of 8.7 / 1e-8 S/m, in 78 / 0.01 S/m) as its
/// equivalent homogeneous sphere at `f` Hz, scaled into the unit box (a = 0.2; the field
/// problem depends only on the relative complex permittivities), in the linear field of the
/// force cases (E0 + Q d, real, in phase). Returns (MST x-force / exact, beta = Re K, GMRES
/// iterations, liquid loss tangent) with exact = 2 pi eps0 eps_c a^3 Re K grad|E|^2.
pub fn shelled_cell_force(n: usize, f: f64) -> Result<(f64, f64, usize, f64), String> {
    use depsim::dielectric::{cm_factor, Medium, ShelledSphere};
    use depsim::scenario::Shell;
    let cell = ShelledSphere {
        radius: 5e-6,
        core: Medium::new(60.0, 0.5),
        shells: vec![Shell {
            thickness: 5e-9,
            permittivity: 8.7,
            conductivity: 1e-8,
        }],
    };
    let liquid = Medium::new(78.0, 0.01);
    let eq = LossySphere::equivalent([0.5; 3], &cell, f);
    let eps_c = depsim::electrostatics::ac::relative_complex(78.0, 0.01, f);
    let k = cm_factor(&cell, liquid, f);
    let e0 = [Complex::real(0.2), Complex::real(-0.1), Complex::real(1.0)];
    let q = [[-0.6, 0.45, 0.0], [0.45, -0.9, 0.3], [0.0, 0.3, 1.5]];
    let opts = PotentialOptions {
        rtol: 1e-10,
        ..Default::default()
    };
    let (es, info) = lossy_sphere_exact_box(n, eq.eps, eps_c, e0, q, opts)?;
    let field = es.field();
    let p = ForceParticle::with_cm([0.5; 3], 0.2, k);
    let mo = MstOptions::default();
    let rule = SphereRule::gauss_product(mo.rule_points).map_err(|e| e.to_string())?;
    let r = forces::mst_radius(&[p], 0, [1.0; 3], mo.clearance_fraction);
    let (fm, _) = forces::mst_on_sphere(&field, eps_c.re, p.center, r, &rule, mo.sample)
        .map_err(|e| e.to_string())?;
    // grad|E|^2 = 2 Q E0.
    let qe: Vec<f64> = (0..3)
        .map(|i| (0..3).map(|j| q[i][j] * e0[j].re).sum::<f64>())
        .collect();
    let exact = forces::dep_force(eps_c.re, 0.2, k.re, [2.0 * qe[0], 2.0 * qe[1], 2.0 * qe[2]]);
    // the z component dominates (grad|E|^2 = 2 Q E0 = (-0.33, 0.57, 3.0))
    Ok((
        fm[2] / exact[2],
        k.re,
        info.iterations,
        -eps_c.im / eps_c.re,
    ))
}

/// GMRES (PRESB) iterations of the lossy sphere in a uniform field for meshes `ns` and liquid
/// loss tangents `tans` (eps_c* = 1 - j tan), particle eps_p* = 4 - j 0.1 tan (a tenth of
/// the liquid's loss), rtol 1e-8: rows per mesh.
pub fn presb_iterations(ns: &[usize], tans: &[f64]) -> Result<Vec<Vec<usize>>, String> {
    block_iterations(ns, tans, depsim::electrostatics::ac::GmresParams::default())
}

/// As [`presb_iterations`] with any GMRES parameters (preconditioner, V-cycles).
pub fn block_iterations(
    ns: &[usize],
    tans: &[f64],
    gmres: depsim::electrostatics::ac::GmresParams,
) -> Result<Vec<Vec<usize>>, String> {
    let mut out = vec![];
    for &n in ns {
        let mut row = vec![];
        for &t in tans {
            let e0 = [
                Complex::real(1.0),
                Complex::real(0.0),
                Complex::new(0.0, 0.5),
            ];
            let (_, info) = lossy_sphere_exact_box_with(
                n,
                Complex::new(4.0, -0.1 * t),
                Complex::new(1.0, -t),
                e0,
                [[0.0; 3]; 3],
                PotentialOptions::default(),
                gmres,
            )?;
            row.push(info.iterations);
        }
        out.push(row);
    }
    Ok(out)
}

/// The complex solver on a real problem (the dielectric sphere between electrodes on x- and
/// x+, all phases 0, no losses) against the real solver: max |Im phi| (exactly 0 expected)
/// and max |Re phi - phi_real| / V (solver tolerance). Returns them and both iteration counts.
pub fn complex_equals_real(n: usize) -> Result<(f64, f64, usize, usize), String> {
    let l = 1.0;
    let mk = |wall: Wall, v: f64| {
        let mut extent = [[0.0, l]; 3];
        let k = wall.axis();
        extent[k] = if wall.is_upper() { [l, l] } else { [0.0, 0.0] };
        ElectrodePatch {
            wall,
            extent,
            voltage: v,
        }
    };
    let patches = vec![mk(Wall::XMinus, 1.0), mk(Wall::XPlus, 0.0)];
    let sphere = Sphere {
        center: [0.45, 0.5, 0.55],
        radius: 0.2,
        eps: 4.0,
    };
    let opts = PotentialOptions {
        rtol: 1e-10,
        ..Default::default()
    };
    let mesh = Mesh::uniform([l; 3], [n; 3]);
    let mut real = Electrostatics::new(mesh.clone(), 1.0, &patches, &[sphere], opts.clone())
        .map_err(|e| e.to_string())?;
    let ri = real.solve(false).map_err(|e| e.to_string())?;
    let ac_el: Vec<AcElectrode> = patches
        .iter()
        .map(|p| AcElectrode {
            patch: p.clone(),
            phase_deg: 0.0,
        })
        .collect();
    let ls = LossySphere {
        center: sphere.center,
        radius: sphere.radius,
        eps: Complex::real(4.0),
    };
    let mut ac = AcElectrostatics::new(mesh, Complex::real(1.0), &ac_el, &[ls], opts)
        .map_err(|e| e.to_string())?;
    let ci = ac.solve(false).map_err(|e| e.to_string())?;
    let im = ac.phi_im.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let diff = ac
        .phi_re
        .iter()
        .zip(&real.phi)
        .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
    Ok((im, diff, ri.iterations, ci.iterations))
}

/// The `depsim validate` checks of the AC solver.
pub fn ac_checks() -> Vec<Check> {
    let mut out = vec![];
    let fail = |case: &str, e: String| Check {
        case: case.into(),
        quantity: format!("error: {e}"),
        computed: f64::NAN,
        reference: f64::NAN,
        measure: "-".into(),
        error: f64::NAN,
        tolerance: "-".into(),
        pass: false,
    };
    let case = "complex solver on a real problem (sphere eps_p = 4 between x- and x+, 16^3)";
    match complex_equals_real(16) {
        Ok((im, diff, ri, ci)) => {
            out.push(Check::at_most(
                case,
                "max |Im phi| / V",
                im,
                0.0,
                "value",
                im,
                0.0,
            ));
            out.push(Check::at_most(
                case,
                &format!("max |Re phi - phi_real| / V (CG {ri} its, GMRES {ci} its, rtol 1e-10)"),
                diff,
                0.0,
                "value",
                diff,
                1e-8,
            ));
        }
        Err(e) => out.push(fail(case, e)),
    }
    let case = "lossy sphere at the CM crossover (eps_c* = 1 - 3j, eps_p* = 4, K = 0.5j), uniform complex E0, exact potential on the box";
    let e0 = [
        Complex::real(1.0),
        Complex::real(0.0),
        Complex::new(0.0, 0.5),
    ];
    for n in [16usize, 24, 32] {
        match lossy_sphere_interior(n, Complex::real(4.0), Complex::new(1.0, -3.0), e0) {
            Ok((ah, err, its)) => out.push(Check::at_most(
                case,
                &format!("|E_inside - 3 eps_c*/(eps_p* + 2 eps_c*) E0| / |..| at a/h = {ah:.1} ({its} GMRES its)"),
                err,
                0.0,
                "relative error (complex vector)",
                err,
                0.01,
            )),
            Err(e) => out.push(fail(case, e)),
        }
    }
    let case = "electrorotation: sphere (eps_c* = 1 - 3j, eps_p* = 4) in the rotating field E0 = (1, 0, j), exact potential on the box";
    for n in [16usize, 24] {
        match electrorotation(n, Complex::real(4.0), Complex::new(1.0, -3.0)) {
            Ok((t, f, ex)) => {
                let err =
                    ((t[0] - ex[0]).powi(2) + (t[1] - ex[1]).powi(2) + (t[2] - ex[2]).powi(2))
                        .sqrt()
                        / ex[1].abs();
                out.push(Check::at_most(
                    case,
                    &format!(
                        "MST torque T_y [N m] vs -4 pi eps0 eps_c a^3 Im K E.E^* at a/h = {:.1}",
                        0.2 * n as f64
                    ),
                    t[1],
                    ex[1],
                    "relative error (vector)",
                    err,
                    0.03,
                ));
                let fr = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() / (ex[1].abs() / 0.2);
                out.push(Check::at_most(
                    case,
                    &format!("|F_MST| / (|T| / a) at a/h = {:.1}", 0.2 * n as f64),
                    fr,
                    0.0,
                    "value",
                    fr,
                    0.01,
                ));
            }
            Err(e) => out.push(fail(case, e)),
        }
    }
    let case = "shelled cell (membrane) in a linear field, equivalent sphere, between and below its crossovers";
    for (n, f, tol) in [
        (16usize, 1e3, 0.05),
        (16, 1e6, 0.07),
        (24, 1e3, 0.05),
        (24, 1e6, 0.07),
    ] {
        match shelled_cell_force(n, f) {
            Ok((ratio, beta, its, tan)) => {
                if f == 1e6 {
                    // Re K = 0.92 is a high contrast; the MST error there is the real solver's
                    // own at the same contrast (eps_p/eps_c = 35.5, beta = 0.920), shown beside.
                    let real = crate::force_cases::linear_field_problem(n, 35.5, 1.0, 1.0)
                        .map_err(|e| e.to_string())
                        .and_then(|(es, p, exact)| {
                            let field = es.field();
                            let mo = MstOptions::default();
                            let rule = SphereRule::gauss_product(mo.rule_points)
                                .map_err(|e| e.to_string())?;
                            let r = forces::mst_radius(&[p], 0, [1.0; 3], mo.clearance_fraction);
                            forces::mst_on_sphere(&field, 1.0, p.center, r, &rule, mo.sample)
                                .map(|(f, _)| f[2] / exact[2])
                                .map_err(|e| e.to_string())
                        });
                    match real {
                        Ok(rr) => out.push(Check::at_most(
                            case,
                            &format!("the 1 MHz ratio vs the real solver's F_z/exact at the same contrast (eps_p/eps_c = 35.5) and a/h = {:.1}", 0.2 * n as f64),
                            ratio,
                            rr,
                            "difference of ratios",
                            (ratio - rr).abs(),
                            0.01,
                        )),
                        Err(e) => out.push(fail(case, e)),
                    }
                }
                out.push(Check::at_most(
                case,
                &format!("F_MST,z / (2 pi eps0 eps_c a^3 Re K grad|E|^2)_z at {f:.0e} Hz, a/h = {:.1} (Re K = {beta:.3}, liquid loss tangent {tan:.0}, {its} GMRES its)", 0.2 * n as f64),
                ratio,
                1.0,
                "relative error (same sign as Re K)",
                (ratio - 1.0).abs(),
                tol,
            ));
            }
            Err(e) => out.push(fail(case, e)),
        }
    }
    let tans = [0.0, 1.0, 10.0, 1e3];
    let ns = [8usize, 16, 32];
    match presb_iterations(&ns, &tans) {
        Ok(rows) => {
            for (n, row) in ns.iter().zip(&rows) {
                let worst = *row.iter().max().unwrap() as f64;
                out.push(Check::at_most(
                    "GMRES (PRESB) iterations, lossy sphere, rtol 1e-8, loss tangent 0, 1, 10, 1e3",
                    &format!("{n}^3 cells: iterations {row:?}; the worst"),
                    worst,
                    0.0,
                    "iterations",
                    worst,
                    40.0,
                ));
            }
        }
        Err(e) => out.push(fail("GMRES (PRESB) iterations", e)),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The recovered E and grad|E|^2 of a smooth exact potential converge at their orders
    /// (third and second) everywhere, the walls' one-sided fitting blocks included: the checks
    /// of `depsim validate recovery`. Measured for grad|E|^2: 6.6e-2, 1.15e-2, 2.9e-3 at n = 8,
    /// 16, 32 (orders 2.50, 1.98); the averaged derivative the fit replaced: 0.30, 0.17, 8.6e-2
    /// (orders 0.85, 0.94).
    #[test]
    fn the_recovered_field_of_a_harmonic_potential_converges_at_its_orders() {
        for c in check_recovery(&[8, 16, 32]) {
            assert!(
                c.pass,
                "{}: {} (tolerance {})",
                c.quantity, c.error, c.tolerance
            );
        }
    }

    #[test]
    fn p2_reproduces_quadratics_exactly() {
        assert!(p2_interpolation_error() < 1e-12);
    }

    #[test]
    fn manufactured_p2_converges_at_rate_3_in_l2_and_2_in_h1() {
        let checks = check_manufactured(&[4, 8, 16]);
        for c in &checks {
            assert!(c.pass, "{c:?}");
        }
    }

    #[test]
    fn uniform_field_without_particles_is_exact() {
        // Electrodes covering x- and x+: phi is linear, which P2 reproduces exactly.
        let mesh = Mesh::uniform([1.0, 0.5, 1.0], [4, 2, 4]);
        let e = [
            ElectrodePatch {
                wall: Wall::XMinus,
                extent: [[0.0, 0.0], [0.0, 0.5], [0.0, 1.0]],
                voltage: 2.0,
            },
            ElectrodePatch {
                wall: Wall::XPlus,
                extent: [[1.0, 1.0], [0.0, 0.5], [0.0, 1.0]],
                voltage: 0.0,
            },
        ];
        let mut es = Electrostatics::new(
            mesh,
            1.0,
            &e,
            &[],
            PotentialOptions {
                rtol: 1e-12,
                ..Default::default()
            },
        )
        .unwrap();
        es.solve(false).unwrap();
        let f = es.field();
        let p = f.at([0.3, 0.2, 0.7]).unwrap();
        assert!((p.phi - 2.0 * 0.7).abs() < 1e-10);
        assert!((p.e[0] - 2.0).abs() < 1e-9 && p.e[1].abs() < 1e-9 && p.e[2].abs() < 1e-9);
        assert!(p.grad_e2.iter().all(|g| g.abs() < 1e-8));
    }

    #[test]
    fn device_field_converges_to_the_2d_reference_and_edge_correction_helps() {
        let src = include_str!("../../../scenarios/cage_empty.toml");
        let sc = Scenario::from_toml_str(src).unwrap();
        let els = cross_section(&sc).unwrap();
        let reference =
            crate::reference2d::Field2d::solve(1e-3, 1e-3, &els, crate::reference2d::Quality::Test)
                .unwrap();
        let run = |n: usize, corr: bool| {
            let mut m = sc.clone();
            m.domain.cells = [n, n / 2, n];
            m.field.edge_correction = corr;
            device_errors(&m, &reference).unwrap()
        };
        let (c16, c32, p32) = (run(16, true), run(32, true), run(32, false));
        assert!(c32.worst_y < 1e-6);
        // the median error falls under refinement, and the correction cuts it
        assert!(
            c32.median_e < 0.6 * c16.median_e,
            "{} -> {}",
            c16.median_e,
            c32.median_e
        );
        assert!(
            c32.median_e < 0.5 * p32.median_e,
            "with {} without {}",
            c32.median_e,
            p32.median_e
        );
        assert!(c32.worst_e.0 < 0.5 * p32.worst_e.0);
    }

    #[test]
    fn cage_field_is_symmetric_to_solver_tolerance() {
        let src = include_str!("../../../scenarios/cage_empty.toml");
        let mut sc = Scenario::from_toml_str(src).unwrap();
        sc.domain.cells = [16, 2, 16];
        for c in cage_symmetry(&sc).unwrap() {
            assert!(c.pass, "{c:?}");
        }
    }

    #[test]
    fn dielectric_sphere_in_uniform_field() {
        let (ah, err, transverse, _) = sphere_in_uniform_field(16, 0.2, 4.0, 3, true);
        assert!(ah > 3.0);
        assert!(err.abs() < 0.01, "interior field error {err}");
        assert!(transverse < 0.01);
    }

    #[test]
    fn complex_solver_on_a_real_problem_equals_the_real_solver() {
        let (im, diff, _, _) = complex_equals_real(8).unwrap();
        assert_eq!(im, 0.0);
        assert!(diff < 1e-8, "max |Re phi - phi| = {diff:e}");
    }

    #[test]
    fn lossy_sphere_at_crossover_interior_field_is_exact() {
        let e0 = [
            Complex::real(1.0),
            Complex::real(0.0),
            Complex::new(0.0, 0.5),
        ];
        let (ah, err, its) =
            lossy_sphere_interior(16, Complex::real(4.0), Complex::new(1.0, -3.0), e0).unwrap();
        println!("a/h = {ah}, error {err:.3e}, {its} GMRES its");
        assert!(err < 0.01, "interior field error {err}");
    }

    #[test]
    fn electrorotation_torque_matches_the_dipole_closed_form() {
        let (t, f, ex) = electrorotation(16, Complex::real(4.0), Complex::new(1.0, -3.0)).unwrap();
        println!("T = {t:?}, exact {ex:?}, F = {f:?}");
        assert!((t[1] / ex[1] - 1.0).abs() < 0.03);
        assert!(t[0].abs() + t[2].abs() < 0.01 * ex[1].abs());
        assert!((f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt() < 0.01 * ex[1].abs() / 0.2);
    }

    #[test]
    fn zero_thickness_shell_field_equals_the_homogeneous_sphere() {
        use depsim::dielectric::{Medium, ShelledSphere};
        let core = Medium::new(60.0, 0.5);
        let mut shelled = ShelledSphere::homogeneous(0.2, core);
        shelled.shells.push(depsim::scenario::Shell {
            thickness: 0.0,
            permittivity: 8.7,
            conductivity: 1e-8,
        });
        let f = 1e6;
        let eps_c = depsim::electrostatics::ac::relative_complex(78.0, 0.01, f);
        let solve = |s: &ShelledSphere| {
            let ls = LossySphere::equivalent([0.5; 3], s, f);
            let e0 = [Complex::real(1.0), Complex::real(0.0), Complex::real(0.0)];
            lossy_sphere_exact_box(
                8,
                ls.eps,
                eps_c,
                e0,
                [[0.0; 3]; 3],
                PotentialOptions::default(),
            )
            .unwrap()
            .0
        };
        let (a, b) = (
            solve(&shelled),
            solve(&ShelledSphere::homogeneous(0.2, core)),
        );
        let d = a
            .phi_re
            .iter()
            .zip(&b.phi_re)
            .chain(a.phi_im.iter().zip(&b.phi_im))
            .fold(0.0f64, |m, (x, y)| m.max((x - y).abs()));
        assert!(d < 1e-12, "{d:e}");
    }

    #[test]
    fn shelled_cell_force_reverses_between_its_crossovers() {
        // a/h = 3.2: the MST force follows Re K in sign and size (5 % at Re K = 0.92, a
        // high-contrast sphere, where the real solver errs as much: `depsim validate ac`).
        let (r_low, b_low, _, tan) = shelled_cell_force(16, 1e3).unwrap();
        let (r_mid, b_mid, _, _) = shelled_cell_force(16, 1e6).unwrap();
        println!("1 kHz: ratio {r_low}, beta {b_low}, loss tangent {tan}; 1 MHz: ratio {r_mid}, beta {b_mid}");
        assert!(b_low < 0.0 && b_mid > 0.0);
        assert!((r_low - 1.0).abs() < 0.05 && (r_mid - 1.0).abs() < 0.07);
    }

    #[test]
    fn presb_iterations_stay_bounded_in_mesh_and_loss_tangent() {
        let rows = presb_iterations(&[8, 16], &[0.0, 1.0, 1e3]).unwrap();
        println!("{rows:?}");
        for r in &rows {
            for &i in r {
                assert!((2..=40).contains(&i), "{rows:?}");
            }
        }
    }
}
