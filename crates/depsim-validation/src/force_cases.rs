//! The electric force validation cases (docs/MODEL.md section 5): exact references, run by the
//! unit tests (cheap sizes) and by `depsim validate` (the full tables): a sphere in a linear
//! field at 8 placements per mesh, a quadratic field with the exact-field stress integral as
//! reference, two spheres against the multipole table, the lone sphere / surface independence
//! / PD pair signs. They exercise the public API of [`depsim::forces`].

use crate::verification::Check;
use depsim::electrostatics::{ElectrodePatch, Electrostatics, PotentialOptions};
use depsim::fem::Sphere;
use depsim::forces::*;
use depsim::linalg::vec3::{add, dot, norm, scale, sub};
use depsim::mesh::Mesh;
use depsim::scenario::Wall;
use std::f64::consts::PI;

/// Every wall an electrode carrying `phi(x)` at its nodes (exact boundary data).
pub(crate) fn exact_box(
    size: [f64; 3],
    cells: [usize; 3],
    eps_c: f64,
    spheres: &[Sphere],
    phi: &(dyn Fn([f64; 3]) -> f64 + Sync),
) -> Result<Electrostatics, ForceError> {
    let electrodes: Vec<ElectrodePatch> = Wall::ALL
        .iter()
        .map(|&w| {
            let mut extent = [[0.0, size[0]], [0.0, size[1]], [0.0, size[2]]];
            let k = w.axis();
            extent[k] = if w.is_upper() {
                [size[k], size[k]]
            } else {
                [0.0, 0.0]
            };
            ElectrodePatch {
                wall: w,
                extent,
                voltage: f64::NAN,
            }
        })
        .collect();
    let opts = PotentialOptions {
        rtol: 1e-10,
        ..Default::default()
    };
    let mut es = Electrostatics::new_with_dirichlet(
        Mesh::uniform(size, cells),
        eps_c,
        &electrodes,
        phi,
        spheres,
        opts,
    )
    .map_err(|e| ForceError(e.to_string()))?;
    es.solve(false).map_err(|e| ForceError(e.to_string()))?;
    Ok(es)
}

/// The field of the linear-field case at the centre: E = E0 + Q (x - x_c), Q symmetric and
/// traceless (so phi0 = -(E0.x + x.Q.x/2) is harmonic). |Q| a ~ 0.4 |E0|: the force is a
/// sizeable fraction of the stresses that cancel in the surface integral.
const LIN_E0: [f64; 3] = [0.2, -0.1, 1.0];
const LIN_Q: [[f64; 3]; 3] = [[-0.6, 0.45, 0.0], [0.45, -0.9, 0.3], [0.0, 0.3, 1.5]];

/// One solve of a sphere (a = 0.2, centre of the unit cube, n^3 cells) in the linear field
/// E = E0 + q Q (x - x_c) (q = 0: uniform), with the exact unbounded-medium potential imposed
/// on the whole box, so only the discretisation error remains. Outside the sphere, with
/// d = x - x_c, r = |d|, the l = 1 and l = 2 responses are
/// phi = -(E0.d)(1 - beta a^3 / r^3) - (d.Q.d / 2)(1 - gamma2 a^5 / r^5),
/// beta = (eps_p - eps_c)/(eps_p + 2 eps_c), gamma2 = 2 (eps_p - eps_c)/(2 eps_p + 3 eps_c)
/// (the standard l-pole factor l (eps_p - eps_c)/(l eps_p + (l+1) eps_c)). Only the dipole
/// feels grad E, so the exact force is the PD one, 2 pi eps0 eps_c a^3 beta grad|E|^2 with
/// grad|E|^2 = 2 Q E0 (docs/MODEL.md section 5). Returns the solved problem and the exact force.
pub fn linear_field_problem(
    n: usize,
    eps_p: f64,
    eps_c: f64,
    q: f64,
) -> Result<(Electrostatics, ForceParticle, [f64; 3]), ForceError> {
    linear_field_problem_at(n, [0.5; 3], eps_p, eps_c, q)
}

/// [`linear_field_problem`] with the sphere centred at `c` (the field is defined relative to
/// the centre, so the exact force does not depend on it; only where the surface cuts the
/// grid does).
pub fn linear_field_problem_at(
    n: usize,
    c: [f64; 3],
    eps_p: f64,
    eps_c: f64,
    q: f64,
) -> Result<(Electrostatics, ForceParticle, [f64; 3]), ForceError> {
    let a = 0.2;
    let beta = clausius_mossotti_dc(eps_p, eps_c);
    let qm = LIN_Q.map(|row| row.map(|v| q * v));
    let phi = multipole_potential(a, c, eps_p, eps_c, q, 0.0);
    let sphere = Sphere {
        center: c,
        radius: a,
        eps: eps_p,
    };
    let es = exact_box([1.0; 3], [n; 3], eps_c, &[sphere], &phi)?;
    let qe = [dot(qm[0], LIN_E0), dot(qm[1], LIN_E0), dot(qm[2], LIN_E0)];
    let exact = dep_force(eps_c, a, beta, scale(2.0, qe));
    Ok((es, ForceParticle::dc(&sphere, eps_c), exact))
}

/// The particle-free field of the linear-field case (P2 reproduces it exactly).
pub(crate) fn linear_field_free(
    n: usize,
    c: [f64; 3],
    eps_c: f64,
    q: f64,
) -> Result<Electrostatics, ForceError> {
    // eps_p = eps_c: no response, the external potential alone.
    let phi = multipole_potential(0.2, c, eps_c, eps_c, q, 0.0);
    exact_box([1.0; 3], [n; 3], eps_c, &[], &phi)
}

/// The cubic part of the quadratic-field case: phi3(d) = -(T1 (x^3 - 3 x y^2) + T2 (z^3 -
/// 3 z (x^2 + y^2) / 2) + T3 x y z), d = (x, y, z), harmonic term by term (so E = -grad phi
/// gains a part quadratic in position), scaled by [`QUAD_S3`]. E's part quadratic in d has no
/// gradient at the centre, so the PD force is the linear field's; the exact force is not.
const QUAD_T: [f64; 3] = [0.9, -1.2, 2.0];

/// Amplitude of the cubic part: the PD force misses the exact one by 28 % with it (measured;
/// see [`check_quadratic_field`]).
const QUAD_S3: f64 = 3.0;

fn cubic_harmonic(d: [f64; 3]) -> f64 {
    let [x, y, z] = d;
    QUAD_T[0] * (x * x * x - 3.0 * x * y * y)
        + QUAD_T[1] * (z * z * z - 1.5 * z * (x * x + y * y))
        + QUAD_T[2] * x * y * z
}

/// The exact potential of a sphere (radius `a`, centre `c`, relative permittivities eps_p
/// in eps_c) in the external potential -(E0.d + d.Q.d/2 + s P3(d)), P3 = [`cubic_harmonic`]:
/// each homogeneous harmonic part P_l of degree l is answered outside by P_l (1 - K_l
/// (a/r)^(2l+1)), K_l = l (eps_p - eps_c)/(l eps_p + (l + 1) eps_c), and inside by
/// (1 - K_l) P_l (continuity of phi and of eps d phi/dr at r = a).
fn multipole_potential(
    a: f64,
    c: [f64; 3],
    eps_p: f64,
    eps_c: f64,
    q: f64,
    s3: f64,
) -> impl Fn([f64; 3]) -> f64 + Copy {
    let k = |l: f64| l * (eps_p - eps_c) / (l * eps_p + (l + 1.0) * eps_c);
    let (k1, k2, k3) = (k(1.0), k(2.0), k(3.0));
    let qm = LIN_Q.map(|row| row.map(|v| q * v));
    move |x: [f64; 3]| {
        let d = sub(x, c);
        let r = norm(d);
        let qd = [dot(qm[0], d), dot(qm[1], d), dot(qm[2], d)];
        let (f1, f2, f3) = if r >= a {
            (
                1.0 - k1 * (a / r).powi(3),
                1.0 - k2 * (a / r).powi(5),
                1.0 - k3 * (a / r).powi(7),
            )
        } else {
            (1.0 - k1, 1.0 - k2, 1.0 - k3)
        };
        -dot(LIN_E0, d) * f1 - 0.5 * dot(d, qd) * f2 - s3 * cubic_harmonic(d) * f3
    }
}

/// The force of the exact field `phi` on what lies inside the sphere (centre `c`, radius
/// `r`, in the liquid): eq. 16 by a product rule of 48 x 96 points on the smooth exact
/// stress, E = -grad phi by fourth-order central differences (step 1e-3 r; error ~1e-12
/// relative). The reference of the quadratic-field case: it uses the exact potential only.
fn exact_mst(phi: &dyn Fn([f64; 3]) -> f64, eps_c: f64, c: [f64; 3], r: f64) -> [f64; 3] {
    let rule = SphereRule::gauss_product(48).expect("valid size");
    let h = 1e-3 * r;
    let grad = |x: [f64; 3]| {
        let mut g = [0.0; 3];
        for k in 0..3 {
            let at = |t: f64| {
                let mut y = x;
                y[k] += t;
                phi(y)
            };
            g[k] = (8.0 * (at(h) - at(-h)) - (at(2.0 * h) - at(-2.0 * h))) / (12.0 * h);
        }
        g
    };
    let mut f = [0.0; 3];
    for (n, &w) in rule.directions.iter().zip(&rule.weights) {
        let e = scale(-1.0, grad(add(c, scale(r, *n))));
        let (en, e2) = (dot(e, *n), dot(e, e));
        for k in 0..3 {
            f[k] += w * r * r * (e[k] * en - 0.5 * e2 * n[k]);
        }
    }
    scale(EPS0 * eps_c, f)
}

/// One solve of the quadratic-field case: the sphere of [`linear_field_problem`] in the
/// external potential with the cubic part `s3` `cubic_harmonic` added, the exact potential
/// (`multipole_potential`) on the box. Returns the solve, the particle, the exact force
/// (`exact_mst` on the exact field) and the particle-free field's problem.
pub fn quadratic_field_problem(
    n: usize,
    eps_p: f64,
    eps_c: f64,
    s3: f64,
) -> Result<(Electrostatics, ForceParticle, [f64; 3], Electrostatics), ForceError> {
    let (a, c) = (0.2, [0.5; 3]);
    let phi = multipole_potential(a, c, eps_p, eps_c, 1.0, s3);
    let sphere = Sphere {
        center: c,
        radius: a,
        eps: eps_p,
    };
    let es = exact_box([1.0; 3], [n; 3], eps_c, &[sphere], &phi)?;
    let exact = exact_mst(&phi, eps_c, c, 1.5 * a);
    let free_phi = multipole_potential(a, c, eps_c, eps_c, 1.0, s3);
    let free = exact_box([1.0; 3], [n; 3], eps_c, &[], &free_phi)?;
    Ok((es, ForceParticle::dc(&sphere, eps_c), exact, free))
}

/// Sphere in a field quadratic in position (eps_p/eps_c = 4/2, a = 0.2 L, 16^3 ... 32^3
/// cells): the MST force within 2 % of the exact force, the PD force visibly off (the
/// quadrupole's share), and the reference itself checked: with s3 = 0 `exact_mst` gives
/// the PD formula, which is exact in a linear field.
pub fn check_quadratic_field() -> Vec<Check> {
    let case = "sphere (eps_p/eps_c = 4/2, a = 0.2 L) in a field quadratic in position, exact potential on the box";
    let mut out = vec![];
    // The reference integral against the closed form where the closed form is exact.
    let (a, c) = (0.2, [0.5; 3]);
    let lin = exact_mst(
        &multipole_potential(a, c, 4.0, 2.0, 1.0, 0.0),
        2.0,
        c,
        1.5 * a,
    );
    let qe = [
        dot(LIN_Q[0], LIN_E0),
        dot(LIN_Q[1], LIN_E0),
        dot(LIN_Q[2], LIN_E0),
    ];
    let pd_lin = dep_force(2.0, a, clausius_mossotti_dc(4.0, 2.0), scale(2.0, qe));
    out.push(Check::at_most(
        "the reference: exact-field stress integral in a linear field",
        "|F| [N] vs 2 pi eps0 eps_c a^3 beta grad|E|^2 (exact there)",
        norm(lin),
        norm(pd_lin),
        "relative error (vector)",
        rel_err(lin, pd_lin),
        1e-8,
    ));
    let forces = match ElectricForces::new(MstOptions::shell()) {
        Ok(f) => f,
        Err(e) => return vec![failed(case, &e.to_string())],
    };
    let mut errs = vec![];
    for n in [16usize, 24, 32] {
        let run = || -> Result<(ParticleForces, [f64; 3]), ForceError> {
            let (es, p, exact, free) = quadratic_field_problem(n, 4.0, 2.0, QUAD_S3)?;
            let r = forces.compute(&[p], &es.field(), &free.field(), 2.0)?;
            Ok((r[0].clone(), exact))
        };
        match run() {
            Ok((r, exact)) => {
                let ah = 0.2 * n as f64;
                errs.push((ah, rel_err(r.force_mst, exact)));
                // At a/h = 3.2 (measured 2.0 %) the error enters the convergence row only:
                // across this particle |grad E| changes by about 70 %.
                if n > 16 {
                    out.push(Check::at_most(
                        case,
                        &format!("|F_MST| [N] at a/h = {ah:.1} vs the exact force"),
                        norm(r.force_mst),
                        norm(exact),
                        "relative error (vector)",
                        rel_err(r.force_mst, exact),
                        0.02,
                    ));
                }
                out.push(Check::at_least(
                    case,
                    &format!("|F_PD| [N] at a/h = {ah:.1}: off by the quadrupole's share"),
                    norm(r.force_pd),
                    norm(exact),
                    "relative error (vector)",
                    rel_err(r.force_pd, exact),
                    0.1,
                ));
            }
            Err(e) => out.push(failed(case, &e.to_string())),
        }
    }
    out.extend(falls_under_refinement(case, &errs, 0.5));
    out
}

/// The check that the error at the finest of three resolutions (a/h, error) is at most `tol`
/// times the error at the coarsest; none unless all three ran.
fn falls_under_refinement(case: &str, errs: &[(f64, f64)], tol: f64) -> Option<Check> {
    let [(ah0, e0), _, (ah2, e2)] = errs else {
        return None;
    };
    Some(Check::at_most(
        case,
        &format!(
            "MST error at a/h = {ah2:.1} ({e2:.2e}) / at a/h = {ah0:.1} ({e0:.2e}) (falls under refinement)"
        ),
        e2 / e0,
        0.0,
        "ratio",
        e2 / e0,
        tol,
    ))
}

/// |a - b| / |b|.
pub(crate) fn rel_err(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm(sub(a, b)) / norm(b)
}

/// Meshes of the linear-field check (n^3 cells, a/h = 0.2 n) and the number of sphere
/// placements per mesh.
const LIN_MESHES: [usize; 5] = [16, 20, 24, 28, 32];
const LIN_PLACEMENTS: usize = 8;

/// Sub-cell offset (in cells) of placement k: Roberts' R3 low-discrepancy sequence
/// (frac(k alpha), alpha_i = phi3^-i, phi3 = 1.2207... the plastic constant's analogue), so
/// the placements cover the cell evenly; k = 0 is the grid node at the box centre.
pub fn placement_offset(k: usize) -> [f64; 3] {
    const PHI3: f64 = 1.220_744_084_605_759_5;
    let mut off = [0.0; 3];
    for (i, o) in off.iter_mut().enumerate() {
        let alpha = PHI3.powi(-(i as i32 + 1));
        *o = (k as f64 * alpha).fract();
    }
    off
}

/// The sphere's centre at placement `k` on n^3 cells of the unit box: the box centre moved by
/// [`placement_offset`] cells.
pub fn placement_centre(n: usize, k: usize) -> [f64; 3] {
    let h = 1.0 / n as f64;
    placement_offset(k).map(|o| 0.5 + o * h)
}

/// Sphere in a linear field (eps_p = 4, eps_c = 2) on 16^3 ... 32^3 cells (a/h = 3.2 ... 6.4),
/// each at `LIN_PLACEMENTS` placements of the centre within a cell: the MST force against
/// the exact 2 pi eps0 eps_c a^3 beta grad|E|^2 within 2 % at every placement, and the PD
/// force (exact particle-free field) equal to it. The error of one placement is not a smooth
/// function of h (it depends on where the surface cuts the grid: a factor 2 between
/// neighbouring meshes, docs/VALIDATION.md), so "the error falls under refinement" is checked
/// on the mean over the placements, finest mesh against coarsest, with the least-squares
/// slope of log(mean error) against log(a/h) reported beside it.
pub fn check_linear_field() -> Vec<Check> {
    let case =
        "sphere (eps_p/eps_c = 4/2, a = 0.2 L) in a linear field, exact potential on the box";
    let mut out = vec![];
    let forces = match ElectricForces::new(MstOptions::shell()) {
        Ok(f) => f,
        Err(e) => return vec![failed(case, &e.to_string())],
    };
    let mut means = vec![];
    for n in LIN_MESHES {
        let ah = 0.2 * n as f64;
        let mut mst_errs = vec![];
        let mut mst_worst = (0.0f64, [0.0; 3], [0.0; 3]);
        let mut pd_worst = (0.0f64, [0.0; 3], [0.0; 3]);
        for k in 0..LIN_PLACEMENTS {
            let c = placement_centre(n, k);
            let run = || -> Result<(ParticleForces, [f64; 3]), ForceError> {
                let (es, p, exact) = linear_field_problem_at(n, c, 4.0, 2.0, 1.0)?;
                let free = linear_field_free(n, c, 2.0, 1.0)?;
                let r = forces.compute(&[p], &es.field(), &free.field(), 2.0)?;
                Ok((r[0].clone(), exact))
            };
            match run() {
                Ok((r, exact)) => {
                    let e = rel_err(r.force_mst, exact);
                    mst_errs.push(e);
                    if e >= mst_worst.0 {
                        mst_worst = (e, r.force_mst, exact);
                    }
                    let e = rel_err(r.force_pd, exact);
                    if e >= pd_worst.0 {
                        pd_worst = (e, r.force_pd, exact);
                    }
                }
                Err(e) => out.push(failed(case, &e.to_string())),
            }
        }
        if mst_errs.len() < LIN_PLACEMENTS {
            continue;
        }
        let mean = mst_errs.iter().sum::<f64>() / mst_errs.len() as f64;
        means.push((ah, mean));
        let (e, f, exact) = mst_worst;
        out.push(Check::at_most(
            case,
            &format!(
                "|F_MST| [N] at a/h = {ah:.1}, worst of {LIN_PLACEMENTS} placements (mean error {mean:.2e})"
            ),
            norm(f),
            norm(exact),
            "relative error (vector)",
            e,
            0.02,
        ));
        out.push(Check::at_most(
            case,
            &format!("|F_PD| [N] at a/h = {ah:.1}, worst of {LIN_PLACEMENTS} placements"),
            norm(pd_worst.1),
            norm(pd_worst.2),
            "relative error (vector)",
            pd_worst.0,
            1e-6,
        ));
    }
    if means.len() == LIN_MESHES.len() {
        let (ah0, e0) = means[0];
        let (ah1, e1) = means[means.len() - 1];
        let slope = log_log_slope(&means);
        out.push(Check::at_most(
            case,
            &format!(
                "mean MST error over placements at a/h = {ah1:.1} ({e1:.2e}) / at a/h = {ah0:.1} ({e0:.2e}) (falls under refinement; log-log slope over {} meshes {slope:.2})",
                means.len()
            ),
            e1 / e0,
            0.0,
            "ratio",
            e1 / e0,
            0.9,
        ));
    }
    out
}

/// Least-squares slope of log(y) against log(x).
fn log_log_slope(pts: &[(f64, f64)]) -> f64 {
    let m = pts.len() as f64;
    let (lx, ly): (Vec<f64>, Vec<f64>) = pts.iter().map(|&(x, y)| (x.ln(), y.ln())).unzip();
    let (mx, my) = (lx.iter().sum::<f64>() / m, ly.iter().sum::<f64>() / m);
    let sxy: f64 = lx.iter().zip(&ly).map(|(x, y)| (x - mx) * (y - my)).sum();
    let sxx: f64 = lx.iter().map(|x| (x - mx) * (x - mx)).sum();
    sxy / sxx
}

/// `depsim validate force-single-sphere`: (1) a lone sphere centred in a uniform field
/// (eps_p/eps_c = 4/2, a/h = 3.2, exact potential on the box) feels no MST force and no
/// torque, to discretisation error, in units of the PD pair force scale at contact
/// 12 pi eps0 eps_c beta^2 a^2 E0^2; (2) in the linear field the MST force does not depend on
/// the integration surface: rules of 12 and 16 Gauss points in the polar angle, radius at the
/// default and at 0.8 of the way to the default, each against the exact force and the
/// spread among them; (3) the PD pair force of eq. 11 against docs/MODEL.md section 1's closed form,
/// sign included: in line with the field the spheres attract (F_2 = -2 F0 along the line),
/// side by side they repel (F_2 = +F0), F0 = 12 pi eps0 eps_c beta^2 a^6 E0^2 / d^4.
pub fn check_single_sphere() -> Vec<Check> {
    let mut out = vec![];
    let lone = "lone sphere (eps_p/eps_c = 4/2, a = 0.2 L, a/h = 3.2) centred in a uniform field, exact potential on the box";
    match linear_field_problem(16, 4.0, 2.0, 0.0) {
        Ok((es, p, _)) => {
            let field = es.field();
            let e0 = norm(LIN_E0);
            let unit = 12.0 * PI * EPS0 * 2.0 * p.beta * p.beta * p.radius.powi(2) * e0 * e0;
            for (n, frac) in [(12, 1.0), (8, 0.6)] {
                let rule = SphereRule::gauss_product(n).expect("a valid rule");
                let r = mst_radius(&[p], 0, [1.0; 3], frac);
                let at = format!("{n} x {} points, R = {:.2} a", 2 * n, r / p.radius);
                match mst_on_sphere(&field, 2.0, p.center, r, &rule, FieldSample::Recovered) {
                    Ok((f, t)) => {
                        out.push(Check::at_most(
                            lone,
                            &format!("|F_MST| / (12 pi eps0 eps_c beta^2 a^2 E0^2), {at}"),
                            norm(f) / unit,
                            0.0,
                            "value",
                            norm(f) / unit,
                            1e-6,
                        ));
                        out.push(Check::at_most(
                            lone,
                            &format!("|T_MST| / (12 pi eps0 eps_c beta^2 a^3 E0^2), {at}"),
                            norm(t) / (unit * p.radius),
                            0.0,
                            "value",
                            norm(t) / (unit * p.radius),
                            1e-2,
                        ));
                    }
                    Err(e) => out.push(failed(lone, &e.to_string())),
                }
            }
        }
        Err(e) => out.push(failed(lone, &e.to_string())),
    }
    let surf =
        "sphere (eps_p/eps_c = 4/2, a = 0.2 L, a/h = 3.2) in a linear field: MST on four surfaces";
    match linear_field_problem(16, 4.0, 2.0, 1.0) {
        Ok((es, p, exact)) => {
            let field = es.field();
            let mut forces = vec![];
            let mut torque = 0.0f64;
            for (n, frac) in [(12, 1.0), (12, 0.8), (16, 1.0), (16, 0.8)] {
                let rule = SphereRule::gauss_product(n).expect("a valid rule");
                let r = mst_radius(&[p], 0, [1.0; 3], frac);
                match mst_on_sphere(&field, 2.0, p.center, r, &rule, FieldSample::Recovered) {
                    Ok((f, t)) => {
                        torque = torque.max(norm(t) / (norm(exact) * p.radius));
                        out.push(Check::at_most(
                            surf,
                            &format!(
                                "|F_MST| [N], {n} x {} points, R = {:.2} a",
                                2 * n,
                                r / p.radius
                            ),
                            norm(f),
                            norm(exact),
                            "relative error (vector)",
                            rel_err(f, exact),
                            0.025,
                        ));
                        forces.push(f);
                    }
                    Err(e) => out.push(failed(surf, &e.to_string())),
                }
            }
            if forces.len() == 4 {
                let spread = forces[1..]
                    .iter()
                    .map(|f| rel_err(*f, forces[0]))
                    .fold(0.0, f64::max);
                out.push(Check::at_most(
                    surf,
                    "largest difference from the default surface (12 x 24, R default)",
                    spread,
                    0.0,
                    "relative (vector)",
                    spread,
                    0.015,
                ));
                out.push(Check::at_most(
                    surf,
                    "largest |T_MST| / (|F_exact| a) over the four surfaces (exact: 0)",
                    torque,
                    0.0,
                    "value",
                    torque,
                    0.02,
                ));
            }
        }
        Err(e) => out.push(failed(surf, &e.to_string())),
    }
    let pair =
        "PD pair force (eq. 11), beta = 0.5, a = 1.3, d = 3.1, E0 = 0.7 (eps0 eps_c = 1 units)";
    let (beta, a, d, e0): (f64, f64, f64, f64) = (0.5, 1.3, 3.1, 0.7);
    let f0 = 12.0 * PI * beta * beta * a.powi(6) * e0 * e0 / d.powi(4);
    let p = dipole_moment(1.0, a, beta, [0.0, 0.0, e0]);
    for (parallel, want, what) in [
        (true, -2.0, "in line: attract"),
        (false, 1.0, "side by side: repel"),
    ] {
        let x2 = if parallel {
            [0.0, 0.0, d]
        } else {
            [d, 0.0, 0.0]
        };
        let f = scale(1.0 / EPS0, dipole_pair_force(1.0, p, [0.0; 3], p, x2));
        let along = if parallel { f[2] } else { f[0] };
        out.push(Check::at_most(
            pair,
            &format!("force on sphere 2 along the line of centres / F0 ({what}: {want:+})"),
            along / f0,
            want,
            "absolute",
            (along / f0 - want).abs() + (norm(f) - along.abs()) / f0,
            1e-12,
        ));
    }
    out
}

fn failed(case: &str, msg: &str) -> Check {
    Check {
        case: case.into(),
        quantity: format!("could not run: {msg}"),
        computed: f64::NAN,
        reference: f64::NAN,
        measure: "-".into(),
        error: f64::NAN,
        tolerance: "-".into(),
        pass: false,
    }
}

/// Exact force on sphere 2 of two equal spheres in a uniform field (docs/MODEL.md section 5: multipole
/// re-expansion to order 120), radial component in eps0 eps_c a^2 E0^2:
/// (eps_p/eps_c, gap/a, parallel, perpendicular).
pub const PAIR_TABLE: [(f64, f64, f64, f64); 4] = [
    (4.0, 0.5, -0.61619, 0.21179),
    (4.0, 1.0, -0.26044, 0.10951),
    (0.2, 0.5, -0.21428, 0.14304),
    (0.2, 1.0, -0.11322, 0.064647),
];

/// What one pair solve gives, radial components (along the line from sphere 1 to sphere 2)
/// in eps0 eps_c a^2 E0^2.
#[derive(Clone, Debug)]
pub struct PairResult {
    pub mst_on_2: f64,
    pub mst_on_1: f64,
    pub pd_on_2: f64,
    /// The largest non-radial MST component on sphere 2, same units.
    pub transverse: f64,
    pub torque_2: f64,
}

/// Two equal spheres (a = 1, eps_c = 1, E0 = 1 along z) at the centre of a cube of side
/// `box_over_a` radii with `cells_per_radius` cells per radius, the line of centres along z
/// (`parallel`) or x. The box walls carry phi = -E0 z plus each sphere's own dipole response
/// beta a^3 E0 (z - z_i)/|x - x_i|^3: then the box's images come only from the mutual
/// polarisation (measured with two box sizes in [`check_pair_table`]).
pub fn pair_in_uniform_field(
    eps_ratio: f64,
    gap_over_a: f64,
    parallel: bool,
    cells_per_radius: usize,
    box_over_a: usize,
    options: &MstOptions,
) -> Result<PairResult, ForceError> {
    let a = 1.0;
    let l = box_over_a as f64 * a;
    let n = box_over_a * cells_per_radius;
    let d = 2.0 * a + gap_over_a * a;
    let axis = if parallel { 2 } else { 0 };
    let mut c1 = [0.5 * l; 3];
    let mut c2 = [0.5 * l; 3];
    c1[axis] -= 0.5 * d;
    c2[axis] += 0.5 * d;
    let beta = clausius_mossotti_dc(eps_ratio, 1.0);
    let phi = move |x: [f64; 3]| {
        let mut v = -x[2];
        for c in [c1, c2] {
            let r = norm(sub(x, c));
            v += beta * a.powi(3) * (x[2] - c[2]) / r.powi(3);
        }
        v
    };
    let spheres: Vec<Sphere> = [c1, c2]
        .iter()
        .map(|&center| Sphere {
            center,
            radius: a,
            eps: eps_ratio,
        })
        .collect();
    let es = exact_box([l; 3], [n; 3], 1.0, &spheres, &phi)?;
    let free = exact_box([l; 3], [n; 3], 1.0, &[], &|x| -x[2])?;
    let particles: Vec<ForceParticle> = spheres.iter().map(|s| ForceParticle::dc(s, 1.0)).collect();
    let forces = ElectricForces::new(options.clone())?;
    let r = forces.compute(&particles, &es.field(), &free.field(), 1.0)?;
    let u = 1.0 / EPS0;
    let t = (0..3)
        .filter(|&k| k != axis)
        .map(|k| r[1].force_mst[k].abs() * u)
        .fold(0.0, f64::max);
    Ok(PairResult {
        mst_on_2: r[1].force_mst[axis] * u,
        mst_on_1: r[0].force_mst[axis] * u,
        pd_on_2: r[1].force_pd[axis] * u,
        transverse: t,
        torque_2: norm(r[1].torque_mst) * u,
    })
}

/// The pair table of docs/MODEL.md section 5 at a/h = 4, box 8 radii, with the box error estimated
/// against a box of 12 radii for one configuration; PD against eq. 11 (exact).
pub fn check_pair_table() -> Vec<Check> {
    let mut out = vec![];
    let opts = MstOptions::shell();
    for &(ratio, gap, fpar, fperp) in &PAIR_TABLE {
        for (parallel, exact) in [(true, fpar), (false, fperp)] {
            let case = format!(
                "two equal spheres in a uniform field, eps_p/eps_c = {ratio}, gap = {gap} a, {}, a/h = 4, box 8a",
                if parallel { "in line" } else { "side by side" }
            );
            match pair_in_uniform_field(ratio, gap, parallel, 4, 8, &opts) {
                Ok(r) => {
                    let beta = clausius_mossotti_dc(ratio, 1.0);
                    let d: f64 = 2.0 + gap;
                    let pd =
                        12.0 * PI * beta * beta / d.powi(4) * if parallel { -2.0 } else { 1.0 };
                    out.push(Check::at_most(
                        &case,
                        "radial MST force on sphere 2 [eps0 eps_c a^2 E0^2]",
                        r.mst_on_2,
                        exact,
                        "relative error",
                        ((r.mst_on_2 - exact) / exact).abs(),
                        0.05,
                    ));
                    out.push(Check::at_most(
                        &case,
                        "MST force on sphere 1 + on sphere 2 (equal and opposite), / |exact|",
                        r.mst_on_1 + r.mst_on_2,
                        0.0,
                        "value",
                        ((r.mst_on_1 + r.mst_on_2) / exact).abs(),
                        // symmetric pair, symmetric mesh: only the solver tolerance (measured
                        // 3e-7 at most) separates the two
                        1e-5,
                    ));
                    // Exact up to the CG tolerance of the particle-free solve (rtol 1e-10).
                    out.push(Check::at_most(
                        &case,
                        "radial PD force on sphere 2 vs eq. 11",
                        r.pd_on_2,
                        pd,
                        "relative error",
                        ((r.pd_on_2 - pd) / pd).abs(),
                        1e-6,
                    ));
                }
                Err(e) => out.push(failed(&case, &e.to_string())),
            }
        }
    }
    // Convergence of the hardest entries: eps_p/eps_c = 4, gap = a, at a/h = 6.
    for (parallel, exact) in [(true, PAIR_TABLE[1].2), (false, PAIR_TABLE[1].3)] {
        let case = format!(
            "two equal spheres in a uniform field, eps_p/eps_c = 4, gap = 1 a, {}, a/h = 6, box 8a",
            if parallel { "in line" } else { "side by side" }
        );
        match pair_in_uniform_field(4.0, 1.0, parallel, 6, 8, &opts) {
            Ok(r) => out.push(Check::at_most(
                &case,
                "radial MST force on sphere 2 [eps0 eps_c a^2 E0^2]",
                r.mst_on_2,
                exact,
                "relative error",
                ((r.mst_on_2 - exact) / exact).abs(),
                0.05,
            )),
            Err(e) => out.push(failed(&case, &e.to_string())),
        }
    }
    // Box error: the same configuration in a box of 12 radii (the MST radius, a + gap/2, is
    // the same in both boxes).
    let case = "two equal spheres, eps_p/eps_c = 4, gap = 1 a, in line, a/h = 4: box error";
    match (
        pair_in_uniform_field(4.0, 1.0, true, 4, 8, &opts),
        pair_in_uniform_field(4.0, 1.0, true, 4, 12, &opts),
    ) {
        (Ok(b8), Ok(b12)) => out.push(Check::at_most(
            case,
            "radial MST force on sphere 2, box 8a vs box 12a",
            b8.mst_on_2,
            b12.mst_on_2,
            "relative difference",
            ((b8.mst_on_2 - b12.mst_on_2) / b12.mst_on_2).abs(),
            0.01,
        )),
        (Err(e), _) | (_, Err(e)) => out.push(failed(case, &e.to_string())),
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// docs/MODEL.md section 5's PD columns in units eps0 eps_c = 1 (scaled back from SI).
    fn pd_pair(beta: f64, a: f64, d: f64, e0: f64, parallel: bool) -> [f64; 3] {
        let e = [0.0, 0.0, e0];
        let p = dipole_moment(1.0, a, beta, e);
        let x1 = [0.0; 3];
        let x2 = if parallel {
            [0.0, 0.0, d]
        } else {
            [d, 0.0, 0.0]
        };
        scale(1.0 / EPS0, dipole_pair_force(1.0, p, x1, p, x2))
    }

    #[test]
    fn compute_reports_pd_parts_and_validity_indicators() {
        // Uniform particle-free field on a small box: no DEP force; the pair force is eq. 11.
        let free = exact_box([4.0; 3], [4; 3], 1.0, &[], &|x| -x[2]).unwrap();
        let f = free.field();
        let ps = [
            ForceParticle {
                center: [2.0, 2.0, 1.4],
                radius: 0.3,
                beta: 0.5,
                beta_im: 0.0,
            },
            ForceParticle {
                center: [2.0, 2.0, 2.6],
                radius: 0.3,
                beta: 0.5,
                beta_im: 0.0,
            },
        ];
        let forces = ElectricForces::new(MstOptions {
            method: MstMethod::Surface,
            ..Default::default()
        })
        .unwrap();
        let r = forces.compute(&ps, &f, &f, 1.0).unwrap();
        let expect = pd_pair(0.5, 0.3, 1.2, 1.0, true);
        assert!(norm(r[1].force_pd_dep) < 1e-9 * norm(r[1].force_pd_pair));
        assert!((r[1].force_pd[2] / EPS0 / expect[2] - 1.0).abs() < 1e-9);
        assert!((r[0].force_pd[2] + r[1].force_pd[2]).abs() < 1e-9 * r[1].force_pd[2].abs());
        assert!((r[1].gap_nearest_radii.unwrap() - 2.0).abs() < 1e-12);
        assert!(r[1].pd_size_ratio.unwrap() < 1e-6);
        // MST radius: half-way to the other surface (gap 0.6, so a + 0.3).
        assert!((r[1].mst_radius - 0.6).abs() < 1e-12);
        // ... 0.3 from the particle in cells of width 1: unresolved (< 1.25).
        assert!((r[1].mst_clearance_cells - 0.3).abs() < 1e-12);
        let j = serde_json::to_string(&r[0]).unwrap();
        assert!(j.contains("force_mst") && j.contains("gap_nearest_radii"));
        // Overlapping particles are refused with a message, not a panic.
        let bad = [
            ps[0],
            ForceParticle {
                center: [2.0, 2.0, 1.6],
                ..ps[1]
            },
        ];
        assert!(forces.compute(&bad, &f, &f, 1.0).is_err());
    }

    #[test]
    fn single_sphere_validation_case_passes() {
        let checks = check_single_sphere();
        assert_eq!(checks.len(), 12);
        for c in checks {
            assert!(c.pass, "{c:?}");
        }
    }

    #[test]
    fn placements_cover_the_cell_and_the_slope_fit_recovers_a_power_law() {
        assert_eq!(placement_offset(0), [0.0; 3]);
        let offs: Vec<[f64; 3]> = (0..LIN_PLACEMENTS).map(placement_offset).collect();
        for (i, o) in offs.iter().enumerate() {
            assert!(o.iter().all(|&v| (0.0..1.0).contains(&v)), "{o:?}");
            for q in &offs[..i] {
                assert!(norm(sub(*o, *q)) > 0.1, "{o:?} {q:?}");
            }
        }
        let pts: Vec<(f64, f64)> = [3.2, 4.0, 5.6]
            .iter()
            .map(|&x| (x, 3.0 * f64::powf(x, -1.5)))
            .collect();
        assert!((log_log_slope(&pts) + 1.5).abs() < 1e-12);
    }

    #[test]
    fn linear_field_force_off_the_grid_node() {
        // a/h = 3.2, centre at placement 3's sub-cell offset, off every grid node: the MST
        // force within 2 % of the exact one, the PD force exact.
        let c = placement_centre(16, 3);
        assert!(
            c.iter().all(|&x| ((x - 0.5) * 16.0).fract() != 0.0),
            "{c:?}"
        );
        let (es, p, exact) = linear_field_problem_at(16, c, 4.0, 2.0, 1.0).unwrap();
        let free = linear_field_free(16, c, 2.0, 1.0).unwrap();
        let forces = ElectricForces::new(MstOptions::shell()).unwrap();
        let r = &forces
            .compute(&[p], &es.field(), &free.field(), 2.0)
            .unwrap()[0];
        let e = rel_err(r.force_mst, exact);
        assert!(e < 0.02, "MST {e:.3e}");
        assert!(rel_err(r.force_pd, exact) < 1e-6);
    }

    #[test]
    fn quadratic_field_mst_follows_the_exact_force_where_pd_does_not() {
        // The reference: in a linear field the exact-field integral is the PD formula, and
        // it does not depend on the sphere it is taken on.
        let (a, c) = (0.2, [0.5; 3]);
        let phi_lin = multipole_potential(a, c, 4.0, 2.0, 1.0, 0.0);
        let qe = [
            dot(LIN_Q[0], LIN_E0),
            dot(LIN_Q[1], LIN_E0),
            dot(LIN_Q[2], LIN_E0),
        ];
        let pd = dep_force(2.0, a, clausius_mossotti_dc(4.0, 2.0), scale(2.0, qe));
        assert!(rel_err(exact_mst(&phi_lin, 2.0, c, 1.5 * a), pd) < 1e-9);
        let phi = multipole_potential(a, c, 4.0, 2.0, 1.0, QUAD_S3);
        let (f12, f20) = (
            exact_mst(&phi, 2.0, c, 1.2 * a),
            exact_mst(&phi, 2.0, c, 2.0 * a),
        );
        assert!(rel_err(f12, f20) < 1e-9, "{f12:?} {f20:?}");
        // a/h = 4.8: measured MST 0.68 %, PD 27.9 % off the exact force.
        let (es, p, exact, free) = quadratic_field_problem(24, 4.0, 2.0, QUAD_S3).unwrap();
        let forces = ElectricForces::new(MstOptions::shell()).unwrap();
        let r = &forces
            .compute(&[p], &es.field(), &free.field(), 2.0)
            .unwrap()[0];
        let (em, ep) = (rel_err(r.force_mst, exact), rel_err(r.force_pd, exact));
        assert!(em < 0.02, "MST {em:.3e}");
        assert!(ep > 0.1, "PD {ep:.3e}");
    }

    #[test]
    fn in_line_pair_mst_matches_the_exact_table_entry() {
        // eps_p/eps_c = 0.2, gap = a, in line, a/h = 4, box 8 radii: exact -0.11322 (docs/MODEL.md
        // section 5). The eps_p/eps_c = 4 entries need more than 4 cells per radius (see
        // check_pair_table) and run in `depsim validate`.
        let r = pair_in_uniform_field(0.2, 1.0, true, 4, 8, &MstOptions::shell()).unwrap();
        let exact = PAIR_TABLE[3].2;
        assert!(r.mst_on_2 < 0.0 && r.mst_on_1 > 0.0, "attraction: {r:?}");
        assert!(
            ((r.mst_on_2 - exact) / exact).abs() < 0.05,
            "{r:?} vs {exact}"
        );
        assert!(((r.mst_on_1 + r.mst_on_2) / exact).abs() < 0.01, "{r:?}");
        assert!(r.transverse < 1e-6 * exact.abs() && r.torque_2 < 1e-6 * exact.abs());
        let beta = clausius_mossotti_dc(0.2, 1.0);
        let pd = -2.0 * 12.0 * PI * beta * beta / 3.0f64.powi(4);
        // Exact up to the CG tolerance of the particle-free solve (rtol 1e-10).
        assert!((r.pd_on_2 / pd - 1.0).abs() < 1e-6, "{} vs {pd}", r.pd_on_2);
        println!(
            "pair: MST {:.5} exact {exact} PD {:.6} eq. 11 {pd:.6}",
            r.mst_on_2, r.pd_on_2
        );
    }

    /// A sphere at 1.6 cells per radius in a linear field with the exact potential on the
    /// walls (forces::linear_field_problem_at): the exact force is the dipole's. Measured
    /// errors (patch / shell on the coarse mesh): 0.47 / 0.76 % in the middle, 1.34 / 2.56 %
    /// 0.3 a from the wall x = 0, 1.32 / 3.85 % 0.5 a from x = 0 and 0.35 a from z = 0.
    #[test]
    fn the_patch_force_of_a_sphere_in_a_linear_field_beats_the_coarse_shell() {
        use depsim::forces::patch::{Correction, PatchForces, PatchOptions};
        use depsim::forces::{ElectricForces, MstOptions};
        let n = 8;
        for (c, ratio) in [
            ([0.53, 0.48, 0.51], 1.0),
            ([0.26, 0.48, 0.51], 0.6),
            ([0.30, 0.48, 0.27], 0.6),
        ] {
            let (mut es, p, exact) = linear_field_problem_at(n, c, 4.0, 2.0, 1.0).unwrap();
            let free = linear_field_free(n, c, 2.0, 1.0).unwrap();
            let on_mesh = ElectricForces::new(MstOptions::shell())
                .unwrap()
                .compute(&[p], &es.potential_only(), &free.field(), 2.0)
                .unwrap();
            let size = es.mesh.size();
            // Every wall carries the exact potential (NaN: from the coarse solution's data).
            let device = depsim::electrostatics::data_on_every_wall(size);
            let mut pf = PatchForces::new(device, vec![], PatchOptions::default()).unwrap();
            let r = pf
                .compute(&mut es, &free.phi, Correction::Iterate(1))
                .unwrap();
            let e_patch = rel_err(r[0].force, exact);
            let e_shell = rel_err(on_mesh[0].force_mst, exact);
            assert!(
                e_patch < 0.02 && e_patch < ratio * e_shell,
                "centre {c:?}: patch {e_patch:.4}, coarse shell {e_shell:.4}"
            );
        }
    }
}
