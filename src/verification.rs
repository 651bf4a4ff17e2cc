//! Verification cases of the field solver against references nobody here wrote: exact
//! polynomial reproduction, a manufactured solution with its measured convergence rates, the
//! dielectric sphere in a uniform field (exact: 3 eps_c / (eps_p + 2 eps_c) E0 inside), the
//! particle-free device fields against an independent 2D finite-difference computation of the
//! cross-section ([`crate::reference2d`]), and the symmetries of the DEP cage.
//!
//! Each case returns [`Check`]s (computed, reference, tolerance, pass); `depsim validate`
//! prints them and docs/VALIDATION.md records the table. The unit tests run the cheap ones.

use crate::assembly::{self, Dirichlet, P2Pattern, Scatter};
use crate::electrostatics::{build_multigrid, ElectrodePatch, Electrostatics, PotentialOptions};
use crate::fem::{self, CellReference, Sphere};
use crate::linalg::cg::{pcg, CgParams, CgWorkspace};
use crate::linalg::multigrid::MultigridParams;
use crate::mesh::{AxisLines, Mesh};
use crate::scenario::{Scenario, Wall};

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
    let mut s = 7u64;
    let mut rnd = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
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
            let nodes = crate::mesh::tet_block_nodes(r, t);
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
    let mut mg = build_multigrid(&mesh, &sys, &bc, &MultigridParams::default()).expect("multigrid");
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

/// The electrode-edge correction ([`crate::electrostatics::EDGE_SHIFT_P2`]): the median and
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

#[cfg(test)]
mod tests {
    use super::*;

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
        let src = include_str!("../scenarios/cage_empty.toml");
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
        let src = include_str!("../scenarios/cage_empty.toml");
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
}
