//! Validation of the fluid-particle solver against references nobody here wrote: the rotation
//! of a free sphere in simple shear (half the shear rate, Stokes flow), the Stokes rotation
//! rate of a sphere under a torque `T / (8 pi eta a^3)` with the confinement correction of a
//! spherical container, momentum bookkeeping, a particle at rest, and (long, `--full`) the
//! settling sphere of ten Cate et al. 2002 and the wall-corrected Stokes drag of Haberman &
//! Sayre 1958. The generalised Stokes solver's own manufactured solution is in
//! [`depsim::stokes`].

use crate::verification::Check;
use depsim::flow::{FlowParams, FlowSolver};
use depsim::linalg::vec3::{norm, sub};
use depsim::mesh::Mesh;
use depsim::output::plot::{plot_lines, Curve, LinePlot};
use depsim::particles::RigidBody;
use std::f64::consts::PI;
use std::path::Path;
use std::time::Instant;

/// A prescribed far-field velocity `f(x, params)`.
type FarField = fn([f64; 3], &[f64]) -> [f64; 3];

/// Settling velocity against time: (t, w) pairs.
type Curve2 = Vec<(f64, f64)>;

/// A sphere in a box: what to simulate.
struct SphereCase {
    size: [f64; 3],
    cells: [usize; 3],
    rho: f64,
    eta: f64,
    dt: f64,
    steps: usize,
    advection: bool,
    gravity: [f64; 3],
    bodies: Vec<RigidBody>,
    /// (force, torque) per particle.
    applied: Vec<([f64; 3], [f64; 3])>,
    /// Velocity prescribed on the walls (and as the initial field), if not at rest.
    far_field: Option<FarField>,
    far_params: Vec<f64>,
}

/// The bodies after every step, and the seconds the run took.
fn simulate(
    case: &SphereCase,
    mut each: impl FnMut(usize, &FlowSolver, &[RigidBody]),
) -> Result<(Vec<RigidBody>, f64), String> {
    let t0 = Instant::now();
    let mesh = Mesh::uniform(case.size, case.cells);
    let mut params = FlowParams::new(case.rho, case.eta, case.dt);
    params.advection = case.advection;
    params.gravity = case.gravity;
    let mut flow = FlowSolver::new(mesh, params).map_err(|e| e.to_string())?;
    if let Some(f) = case.far_field {
        let pp = case.far_params.clone();
        flow.set_boundary_velocity(move |x| f(x, &pp), true);
    }
    let mut bodies = case.bodies.clone();
    // A rigid motion of the far field inside each particle to start with.
    for step in 1..=case.steps {
        flow.step(&mut bodies, &case.applied)
            .map_err(|e| format!("step {step}: {e}"))?;
        each(step, &flow, &bodies);
    }
    Ok((bodies, t0.elapsed().as_secs_f64()))
}

fn couette(x: [f64; 3], p: &[f64]) -> [f64; 3] {
    [p[0] * (x[2] - p[1]), 0.0, 0.0]
}

/// A free, neutrally buoyant sphere at the centre of simple shear `u = gamma (z - L/2) e_x`
/// (imposed on every wall: the unbounded shear flow truncated to the box; the sphere's
/// disturbance decays like r^-2, so the box walls at 5 radii change the rotation by a fraction
/// of a per cent) spins at `gamma / 2` about +y (Stokes flow: the vorticity of the shear
/// is `gamma e_y`) and does not drift.
pub fn couette_spin(cells: usize, a_over_l: f64) -> Result<Vec<Check>, String> {
    let l = 1e-3;
    let gamma = 10.0;
    let (rho, eta) = (1000.0, 1e-3);
    let h = l / cells as f64;
    // alpha / (nu / h^2) = rho h^2 / (eta dt) = 2.
    let dt = rho * h * h / (2.0 * eta);
    let a = a_over_l * l;
    let steps = (0.04 / dt).ceil() as usize; // 4 rho a^2 / eta at a = 0.1 L
    let x0 = [0.5 * l; 3];
    let case = SphereCase {
        size: [l; 3],
        cells: [cells; 3],
        rho,
        eta,
        dt,
        steps,
        advection: true,
        gravity: [0.0; 3],
        bodies: vec![RigidBody::new(x0, a, rho)],
        applied: vec![([0.0; 3], [0.0; 3])],
        far_field: Some(couette),
        far_params: vec![gamma, 0.5 * l],
    };
    let mut history = Vec::new();
    let (bodies, secs) = simulate(&case, |_, _, b| history.push(b[0].omega[1]))?;
    let b = &bodies[0];
    let w = b.omega[1];
    let re = rho * gamma * a * a / eta;
    let name = format!(
        "free sphere in shear, a/L = {a_over_l}, {cells}^3 cells (a = {:.1} cells), Re_shear = {re:.2}, {steps} steps of {dt:.2e} s, {secs:.0} s",
        a / h
    );
    let last = history[history.len() - 1];
    let prev = history[history.len() * 3 / 4];
    let drift = norm(sub(b.center, x0)) / a;
    // The mirror symmetries hold exactly only in exact arithmetic: an iterative Stokes solve
    // keeps them to its tolerance once rounding has put an antisymmetric part in (with the
    // particle blocks of the preconditioner it does: docs/VALIDATION.md). The bound for the
    // drift is then rtol x the shear velocity at the particle (gamma a) x the time run, in
    // units of a; measured 0.3-0.75 of it at rtol 1e-8, 1e-7 and 1e-6.
    let rtol = depsim::scenario::DEFAULT_GMRES_RTOL;
    let t_run = steps as f64 * dt;
    Ok(vec![
        Check::at_most(
            &name,
            "omega_y / (gamma/2)",
            w / (0.5 * gamma),
            1.0,
            "relative error",
            (w / (0.5 * gamma) - 1.0).abs(),
            0.03,
        ),
        Check::at_most(
            &name,
            "omega_y change over the last quarter of the run (steady?)",
            (last - prev) / (0.5 * gamma),
            0.0,
            "relative to gamma/2",
            ((last - prev) / (0.5 * gamma)).abs(),
            0.005,
        ),
        Check::at_most(
            &name,
            &format!(
                "drift of the centre / a (zero by the mirror symmetries, to the Stokes tolerance: \
                 rtol gamma t = {:.1e})",
                rtol * gamma * t_run
            ),
            drift,
            0.0,
            "value",
            drift,
            rtol * gamma * t_run,
        ),
        Check::at_most(
            &name,
            "|omega_x| + |omega_z| / (gamma/2) (zero by symmetry, to the Stokes tolerance rtol)",
            (b.omega[0].abs() + b.omega[2].abs()) / (0.5 * gamma),
            0.0,
            "value",
            (b.omega[0].abs() + b.omega[2].abs()) / (0.5 * gamma),
            rtol,
        ),
    ])
}

/// A sphere at the centre of a closed cubic box turned by a constant torque `T e_y` reaches
/// `w = T / (8 pi eta a^3) * k`, with `k` the confinement factor: for a sphere in a concentric
/// spherical container of radius R, k = 1 - (a/R)^3 (exact Stokes flow); the cube of side L
/// lies between the spheres R = L/2 and R = sqrt(3) L / 2, so its k lies between those two
/// values; the check takes their mean as the reference and half their difference plus the
/// tolerance as the allowance.
pub fn torque_rotation(cells: usize, a_over_l: f64, dt_factor: f64) -> Result<Vec<Check>, String> {
    let l = 1e-3;
    let (rho, eta) = (1000.0, 1e-3);
    let h = l / cells as f64;
    let dt = dt_factor * rho * h * h / eta;
    let a = a_over_l * l;
    // Re = rho w a^2 / eta = 0.05: w = 0.05 eta / (rho a^2).
    let w_stokes = 0.05 * eta / (rho * a * a);
    let torque = w_stokes * 8.0 * PI * eta * a.powi(3);
    let steps = (3.0 * rho * a * a / eta / dt).ceil() as usize;
    let x0 = [0.5 * l; 3];
    let case = SphereCase {
        size: [l; 3],
        cells: [cells; 3],
        rho,
        eta,
        dt,
        steps,
        advection: true,
        gravity: [0.0; 3],
        bodies: vec![RigidBody::new(x0, a, rho)],
        applied: vec![([0.0; 3], [0.0, torque, 0.0])],
        far_field: None,
        far_params: vec![],
    };
    let mut history = Vec::new();
    let (bodies, secs) = simulate(&case, |_, _, b| history.push(b[0].omega[1]))?;
    let w = bodies[0].omega[1];
    let k_in = 1.0 - (2.0 * a_over_l).powi(3);
    let k_out = 1.0 - (2.0 * a_over_l / 3f64.sqrt()).powi(3);
    let k = 0.5 * (k_in + k_out);
    let ratio = w / w_stokes;
    let name = format!(
        "sphere under a torque, a/L = {a_over_l}, {cells}^3 cells (a = {:.1} cells), dt = {dt:.2e} s (rho h^2/(eta dt) = {:.1}), {steps} steps, {secs:.0} s",
        a / h,
        1.0 / dt_factor
    );
    let last = history[history.len() - 1];
    let prev = history[history.len() * 4 / 5];
    Ok(vec![
        Check::at_most(
            &name,
            "omega / (T / (8 pi eta a^3))",
            ratio,
            k,
            "relative error vs mid-bound",
            (ratio / k - 1.0).abs(),
            0.03 + 0.5 * (k_out - k_in),
        ),
        Check::at_most(
            &name,
            "omega change over the last fifth of the run (steady?)",
            (last - prev) / w_stokes,
            0.0,
            "relative",
            ((last - prev) / w_stokes).abs(),
            0.01,
        ),
    ])
}

/// A free particle in a closed box with nothing acting stays at rest (exactly: the liquid
/// starts at rest and every step keeps it there); two equal particles placed as mirror images
/// and pushed towards each other by equal and opposite forces keep the total momentum
/// (liquid by the lumped mass plus the particles' excess) at zero to round-off.
pub fn momentum_checks() -> Result<Vec<Check>, String> {
    let l = 1e-3;
    let (rho, eta) = (1000.0, 1e-3);
    let cells = 12;
    let h = l / cells as f64;
    let dt = rho * h * h / (2.0 * eta);
    let mut out = Vec::new();
    // At rest.
    let case = SphereCase {
        size: [l; 3],
        cells: [cells; 3],
        rho,
        eta,
        dt,
        steps: 5,
        advection: true,
        gravity: [0.0; 3],
        bodies: vec![RigidBody::new([0.41e-3, 0.52e-3, 0.47e-3], 0.15e-3, 1500.0)],
        applied: vec![([0.0; 3], [0.0; 3])],
        far_field: None,
        far_params: vec![],
    };
    let mut umax: f64 = 0.0;
    let (bodies, _) = simulate(&case, |_, f, _| {
        umax = umax.max(f.u.iter().flatten().fold(0.0, |m: f64, v| m.max(v.abs())));
    })?;
    let v = norm(bodies[0].velocity) + norm(bodies[0].omega) * 0.15e-3 + umax;
    out.push(Check::at_most(
        "free particle, no force, closed box (5 steps)",
        "max |u| + |U| + |w| a",
        v,
        0.0,
        "m/s",
        v,
        1e-15,
    ));
    // Two particles pushed together: only the mirror-symmetric pair. Off the mirror plane the
    // no-slip walls take momentum from the liquid (measured: 18 % of a particle's momentum after
    // 10 steps, unequal particles), so a closed box does not conserve it; the DLM step's own
    // bookkeeping is checked exactly in particles::tests.
    {
        let b1 = RigidBody::new([0.3e-3, 0.5e-3, 0.5e-3], 0.12e-3, 1000.0);
        let b2 = RigidBody::new([0.7e-3, 0.5e-3, 0.5e-3], 0.12e-3, 1000.0);
        let f = 1e-9;
        let mass = depsim::particles::lumped_mass(&Mesh::uniform([l; 3], [cells; 3]));
        let case = SphereCase {
            size: [l; 3],
            cells: [cells; 3],
            rho,
            eta,
            dt,
            steps: 10,
            advection: true,
            gravity: [0.0; 3],
            bodies: vec![b1, b2],
            applied: vec![([f, 0.0, 0.0], [0.0; 3]), ([-f, 0.0, 0.0], [0.0; 3])],
            far_field: None,
            far_params: vec![],
        };
        let mut worst: f64 = 0.0;
        let (_, _) = simulate(&case, |_, flow, bodies| {
            let mut p = [0.0; 3];
            for n in 0..mass.len() {
                for c in 0..3 {
                    p[c] += rho * mass[n] * flow.u[c][n];
                }
            }
            let mut scale: f64 = 0.0;
            for b in bodies {
                let ex = (b.density - rho) * b.volume();
                for c in 0..3 {
                    p[c] += ex * b.velocity[c];
                }
                scale = scale.max(b.density * b.volume() * norm(b.velocity));
            }
            worst = worst.max(norm(p) / scale);
        })?;
        let tol = 1e-10;
        out.push(Check::at_most(
            "two particles pushed together by +-F (mirror images), 10 steps",
            "|total momentum| / max particle momentum",
            worst,
            0.0,
            "value",
            worst,
            tol,
        ));
    }
    Ok(out)
}

/// The liquid of ten Cate's case: density (kg/m^3) and viscosity (Pa s).
fn ten_cate_fluid(case: &str) -> Result<(f64, f64), String> {
    match case {
        "E1" => Ok((970.0, 0.373)),
        "E2" => Ok((965.0, 0.212)),
        "E3" => Ok((962.0, 0.113)),
        "E4" => Ok((960.0, 0.058)),
        _ => Err(format!("unknown ten Cate case {case}")),
    }
}

/// ten Cate et al. 2002 (Phys. Fluids 14:4012): a sphere d = 15 mm, rho_p = 1120 kg/m^3,
/// released with its bottom 120 mm above the floor of a 100 x 100 x 160 mm box of liquid.
/// Returns the maximum settling velocity, the curve w(t), and the seconds the run took.
pub fn ten_cate(
    case: &str,
    cells: [usize; 3],
    dt: f64,
    t_end: f64,
) -> Result<(f64, Curve2, f64), String> {
    let (rho, mu) = ten_cate_fluid(case)?;
    let size = [0.1, 0.1, 0.16];
    let a = 0.0075;
    let sc = SphereCase {
        size,
        cells,
        rho,
        eta: mu,
        dt,
        steps: (t_end / dt).round() as usize,
        advection: true,
        gravity: [0.0, 0.0, -9.81],
        bodies: vec![RigidBody::new([0.05, 0.05, 0.12 + a], a, 1120.0)],
        applied: vec![([0.0; 3], [0.0; 3])],
        far_field: None,
        far_params: vec![],
    };
    let mut curve = vec![(0.0, 0.0)];
    let (_, secs) = simulate(&sc, |step, _, b| {
        curve.push((step as f64 * dt, -b[0].velocity[2]))
    })?;
    let wmax = curve.iter().map(|c| c.1).fold(0.0, f64::max);
    Ok((wmax, curve, secs))
}

/// One run of [`ten_cate_checks`]: the case ("E1" or "E2"), the mesh and the time step (`None`:
/// rho h^2 / (mu dt) = 10, mass-dominated, the paper's regime).
pub type TenCateRun = (&'static str, [usize; 3], Option<f64>);

/// The ten Cate cases E1 and E2 on the given runs, checked against the measured maximum
/// settling velocity (within 5 %), with a picture of w(t) per case written to `pictures`
/// (`ten_cate_{case}{suffix}.png`, the case's runs together).
pub fn ten_cate_checks(
    runs: &[TenCateRun],
    pictures: Option<&Path>,
    suffix: &str,
) -> Result<Vec<Check>, String> {
    let cases = [("E1", 0.0360, 2.0), ("E2", 0.0572, 1.5)];
    if let Some(r) = runs.iter().find(|r| cases.iter().all(|c| c.0 != r.0)) {
        return Err(format!(
            "ten Cate case {}: only E1 and E2 have a measured maximum here",
            r.0
        ));
    }
    let mut out = Vec::new();
    for (case, measured, t_end) in cases {
        let mut curves = Vec::new();
        for &(_, cells, fixed_dt) in runs.iter().filter(|r| r.0 == case) {
            let h = 0.1 / cells[0] as f64;
            let (rho, mu) = ten_cate_fluid(case)?;
            let dt = fixed_dt.unwrap_or(rho * h * h / (10.0 * mu));
            // Progress on standard error: the finest of these runs take most of an hour.
            eprintln!(
                "  ten Cate {case}, {}x{}x{} cells, {} steps of {dt:.3e} s ...",
                cells[0],
                cells[1],
                cells[2],
                (t_end / dt).round()
            );
            let (wmax, curve, secs) = ten_cate(case, cells, dt, t_end)?;
            eprintln!(
                "  ten Cate {case}, {}x{}x{} cells: max {wmax:.5} m/s ({:+.1} % of {measured}), {secs:.0} s",
                cells[0],
                cells[1],
                cells[2],
                100.0 * (wmax / measured - 1.0)
            );
            let name = format!(
                "settling sphere, ten Cate {case}, {}x{}x{} cells (a = {:.1} cells), dt = {dt:.2e} s, {} steps, {secs:.0} s",
                cells[0], cells[1], cells[2], 0.0075 / h, curve.len() - 1
            );
            out.push(Check::at_most(
                &name,
                "max settling velocity (m/s)",
                wmax,
                measured,
                "relative error",
                (wmax / measured - 1.0).abs(),
                0.05,
            ));
            curves.push((format!("{}x{}x{}", cells[0], cells[1], cells[2]), curve));
        }
        if curves.is_empty() {
            continue;
        }
        if let Some(dir) = pictures {
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            let colours = [
                (0x1f, 0x77, 0xb4),
                (0xd6, 0x27, 0x28),
                (0x2c, 0xa0, 0x2c),
                (0x94, 0x67, 0xbd),
            ];
            let t_max = t_end;
            let mut plot_curves: Vec<Curve> = curves
                .iter()
                .enumerate()
                .map(|(i, (n, c))| Curve {
                    label: n.clone(),
                    xs: c.iter().map(|p| p.0).collect(),
                    ys: c.iter().map(|p| p.1).collect(),
                    colour: colours[i % colours.len()],
                    width: 2.0,
                    dashed: false,
                })
                .collect();
            plot_curves.push(Curve {
                label: format!("measured maximum {measured} m/s"),
                xs: vec![0.0, t_max],
                ys: vec![measured, measured],
                colour: (0x30, 0x30, 0x30),
                width: 1.5,
                dashed: true,
            });
            let plot = LinePlot {
                title: format!("Settling sphere, ten Cate et al. 2002, case {case}"),
                subtitle: "d = 15 mm, rho_p = 1120 kg/m^3, box 100 x 100 x 160 mm; dashed: measured maximum".into(),
                x_label: "t [s]".into(),
                y_label: "settling velocity [m/s]".into(),
                x_range: [0.0, t_max],
                y_range: [0.0, 1.3 * measured],
                log_x: false,
                curves: plot_curves,
                markers: vec![],
            };
            plot_lines(&dir.join(format!("ten_cate_{case}{suffix}.png")), &plot)
                .map_err(|e| e.to_string())?;
        }
    }
    Ok(out)
}

/// Haberman & Sayre 1958: the drag factor K = F / (6 pi eta a U) of a sphere on the axis of a
/// cylinder of radius R, l = a/R.
pub fn haberman_sayre(l: f64) -> f64 {
    (1.0 - 0.75857 * l.powi(5))
        / (1.0 - 2.1050 * l + 2.0865 * l.powi(3) - 1.7068 * l.powi(5) + 0.72603 * l.powi(6))
}

/// Drag factor K = F / (6 pi eta a U) of a sphere (radius a) translating at the centre of a
/// fixed concentric spherical container of radius b, lambda = a / b: the exact Stokes solution
/// (Williams 1915; Haberman & Sayre 1958), K = (1 - l^5) / (1 - 9/4 l + 5/2 l^3 - 9/4 l^5 + l^6).
/// Checked here against an independent solve of the stream-function problem (exact rationals)
/// at l = 0.2, 0.4, 0.6: 1.7558453, 4.1059339, 14.948133, the same to all digits.
pub fn sphere_in_sphere(l: f64) -> f64 {
    (1.0 - l.powi(5)) / (1.0 - 2.25 * l + 2.5 * l.powi(3) - 2.25 * l.powi(5) + l.powi(6))
}

/// A sphere settling at Re << 1 down the axis of a tall square box (width W, height 3W): its
/// terminal velocity gives K = (rho_p - rho) V g / (6 pi eta a U). No exact K of this box is
/// known here, but Helmholtz's minimum-dissipation theorem brackets it: the Stokes drag of a
/// body moving in a fluid domain does not decrease when the domain shrinks (the flow of the
/// smaller domain, extended by zero, is admissible in the larger one). The box lies inside
/// the infinite cylinder circumscribed about its square section (R = W / sqrt 2) and contains
/// the ball of radius W / 2 around the sphere (while the sphere is at least W / 2 from the lid
/// and the floor), so K_HS(a / (W / sqrt 2)) <= K <= K_sphere-in-sphere(a / (W / 2)). The
/// lower bound uses the Haberman-Sayre approximation of the cylinder's K.
/// The old comparison with the inscribed cylinder (R = W/2, within 10 %) is reported in the
/// quantity text only: that cylinder neither contains the box nor lies inside it.
pub fn haberman_checks(cells: usize, ratios: &[f64]) -> Result<Vec<Check>, String> {
    let w = 1e-3;
    let (rho, eta) = (1000.0, 1e-2);
    let h = w / cells as f64;
    let dt = rho * h * h / (2.0 * eta);
    let mut out = Vec::new();
    for &r in ratios {
        let a = r * w;
        // Terminal velocity ~ Re 0.01: U = 0.01 eta / (rho a); weight = 6 pi eta a U.
        let u_target = 0.01 * eta / (rho * a);
        let drho = 500.0;
        let v = 4.0 / 3.0 * PI * a.powi(3);
        let g = 6.0 * PI * eta * a * u_target * haberman_sayre(2.0 * r) / (drho * v);
        let steps =
            ((8.0 * (rho + drho) * a * a / eta).max(0.3 * rho * w * w / eta) / dt).ceil() as usize;
        let case = SphereCase {
            size: [w, w, 3.0 * w],
            cells: [cells, cells, 3 * cells],
            rho,
            eta,
            dt,
            steps,
            advection: false,
            gravity: [0.0, 0.0, -g],
            bodies: vec![RigidBody::new([0.5 * w, 0.5 * w, 2.0 * w], a, rho + drho)],
            applied: vec![([0.0; 3], [0.0; 3])],
            far_field: None,
            far_params: vec![],
        };
        let (bodies, secs) = simulate(&case, |_, _, _| {})?;
        let u = -bodies[0].velocity[2];
        let k = drho * v * g / (6.0 * PI * eta * a * u);
        let k_inscribed = haberman_sayre(2.0 * r);
        let lo = haberman_sayre(std::f64::consts::SQRT_2 * r);
        let hi = sphere_in_sphere(2.0 * r);
        let gap = bodies[0].center[2].min(case.size[2] - bodies[0].center[2]);
        if gap < 0.5 * w {
            return Err(format!(
                "settling-haberman: the sphere ended {gap:.2e} m from lid or floor, under W/2: the upper bound does not hold"
            ));
        }
        let name = format!(
            "Stokes settling on the axis of a square box, a/W = {r}, {cells}x{cells}x{} cells (a = {:.1} cells), {steps} steps, {secs:.0} s",
            3 * cells,
            a / h
        );
        out.push(Check::in_range(
            &name,
            &format!(
                "drag factor K between its bounds: circumscribed cylinder K_HS {lo:.4} <= K <= sphere in a sphere of radius W/2 {hi:.4} (inscribed cylinder K_HS {k_inscribed:.4}: K/K_HS = {:.3})",
                k / k_inscribed
            ),
            k,
            k_inscribed,
            lo,
            hi,
        ));
    }
    Ok(out)
}

/// A through-flow channel (`[inflow]`, docs/MODEL.md section 1.2) with the paper's box and
/// mesh (1 x 0.5 x 1 mm, 32x16x32 cells: the section y-z is the paper's 16 x 32 cells), inlet
/// x-, outlet x+, mean velocity 1e-4 m/s, against the series solution of the rectangular duct
/// (White, Viscous Fluid Flow, eq. 3-48; `depsim::duct`):
/// - the liquid at rest and the inlet's profile switched on: the centreline velocity at
///   mid-channel and next to the outlet after 20 steps of 0.01 s of the time loop (Stokes,
///   advection, GMRES at rtol 1e-6; 3.2 viscous times (a_min^2 / nu), the slowest mode down
///   to 5e-5) within 1 % of the series';
/// - the outflow flux equal to the inflow flux to the solver tolerance (2 Stokes steps from
///   rest without the advection at rtol 1e-10; the fluxes by a rule exact for P2 on the faces);
/// - a neutrally buoyant sphere (a = 0.1 mm = 3.2 cells, a fifth of the smaller half-width)
///   on the centreline at its Faxen velocity u_c + a^2/6 Laplace u (Laplace u = -G/mu of the
///   series; exact for the quadratic-in-section flow's sphere, the walls at 2.5 a change it by
///   O((a/h)^5)) within 3 %, averaged over steps 11-20 (the start-up from rest takes a step).
pub fn channel_checks() -> Result<Vec<Check>, String> {
    use depsim::scenario::{Inflow, Wall};
    let size = [1.0e-3, 0.5e-3, 1.0e-3];
    let cells = [32, 16, 32];
    let (rho, eta) = (1000.0, 1e-3);
    let inflow = Inflow {
        wall: Wall::XMinus,
        mean_velocity: 1e-4,
    };
    let profile = inflow.profile(size);
    let centre = [0.5 * size[0], 0.5 * size[1], 0.5 * size[2]];
    let u_c = profile.velocity([centre[1], centre[2]]);
    // `from_rest`: only the inlet's nodes keep the profile.
    let build =
        |advection: bool, rtol: f64, dt: f64, from_rest: bool| -> Result<FlowSolver, String> {
            let mut params = FlowParams::new(rho, eta, dt);
            params.advection = advection;
            params.stokes.rtol = rtol;
            params.stokes.outlet = Some(inflow.outlet());
            let mut flow =
                FlowSolver::new(Mesh::uniform(size, cells), params).map_err(|e| e.to_string())?;
            flow.set_inflow(&inflow);
            if from_rest {
                for n in 0..flow.mesh.n_p2() {
                    if flow.mesh.p2_point(n)[0] > 0.0 {
                        flow.u[0][n] = 0.0;
                    }
                }
            }
            Ok(flow)
        };
    let mut out = Vec::new();
    let mut flow = build(true, 1e-6, 1e-2, true)?;
    for step in 1..=20 {
        flow.step(&mut [], &[])
            .map_err(|e| format!("channel, step {step}: {e}"))?;
    }
    let at = |flow: &FlowSolver, x: [f64; 3]| {
        depsim::flow::interpolate(&flow.mesh, &flow.u, x).map_or(f64::NAN, |v| v[0])
    };
    let mid = at(&flow, centre);
    out.push(Check::at_most(
        "channel 32x16x32 (section 16 x 32 cells) from rest, centreline at mid-channel after 0.2 s",
        "u_c (m/s)",
        mid,
        u_c,
        "rel",
        (mid - u_c).abs() / u_c,
        0.01,
    ));
    let near_out = at(&flow, [0.95 * size[0], centre[1], centre[2]]);
    out.push(Check::at_most(
        "channel 32x16x32 from rest, centreline at x = 0.95 L (next to the outlet) after 0.2 s",
        "u_c (m/s)",
        near_out,
        u_c,
        "rel",
        (near_out - u_c).abs() / u_c,
        0.01,
    ));
    // The flux imbalance is a divergence residual, which the solve brings below its relative
    // tolerance: held to ten times that tolerance (measured 3.7e-11 at 1e-10).
    let rtol = 1e-10;
    let mut stokes = build(false, rtol, 1e-3, true)?;
    for step in 1..=2 {
        stokes
            .step(&mut [], &[])
            .map_err(|e| format!("channel flux, step {step}: {e}"))?;
    }
    let (qin, qout) = (
        -stokes.wall_flux(inflow.wall),
        stokes.wall_flux(inflow.outlet()),
    );
    out.push(Check::at_most(
        "channel 32x16x32, 2 Stokes steps from rest at rtol 1e-10: outflow against inflow",
        "flux (m^3/s)",
        qout,
        qin,
        "rel",
        (qout - qin).abs() / qin,
        10.0 * rtol,
    ));
    out.push(Check::at_most(
        "channel 32x16x32: inflow against the prescribed flow rate",
        "flux (m^3/s)",
        qin,
        profile.flow_rate(),
        "rel",
        (qin - profile.flow_rate()).abs() / profile.flow_rate(),
        1e-12,
    ));
    let a = 0.1e-3;
    let faxen = u_c + a * a / 6.0 * profile.laplacian();
    let mut bodies = vec![RigidBody::new(centre, a, rho)];
    let applied = vec![([0.0; 3], [0.0; 3])];
    let mut sphere = build(true, 1e-4, 1e-3, false)?;
    let mut mean = 0.0;
    for step in 1..=20 {
        sphere
            .step(&mut bodies, &applied)
            .map_err(|e| format!("channel sphere, step {step}: {e}"))?;
        if step > 10 {
            mean += bodies[0].velocity[0] / 10.0;
        }
    }
    out.push(Check::at_most(
        &format!(
            "channel 32x16x32, sphere a = 0.1 mm on the centreline, steps 11-20 (the Faxen term \
             is {:.2} % of u_c)",
            100.0 * (u_c - faxen) / u_c
        ),
        "U (m/s)",
        mean,
        faxen,
        "rel",
        (mean - faxen).abs() / faxen,
        0.03,
    ));
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The closed form of the sphere in a spherical container against the Stokes stream
    /// function solved here: psi = sin^2(theta) (A/r + B r + C r^2 + D r^4), the sphere of
    /// radius one moving at U = 1 (u_r = cos theta, u_theta = -sin theta: 2 f(1) = 1 and
    /// f'(1) = 1), the container at rest (f(b) = f'(b) = 0); the drag is 8 pi eta B, so
    /// K = B / (3/4).
    #[test]
    fn sphere_in_sphere_is_the_stream_function_solution() {
        for l in [0.05, 0.2, 0.4, 0.6, 0.8] {
            let b = 1.0 / l;
            let row = |r: f64, d: bool| -> [f64; 4] {
                if d {
                    [-1.0 / (r * r), 1.0, 2.0 * r, 4.0 * r.powi(3)]
                } else {
                    [1.0 / r, r, r * r, r.powi(4)]
                }
            };
            let f1 = row(1.0, false).map(|v| 2.0 * v);
            let mut m = [f1, row(1.0, true), row(b, false), row(b, true)];
            let mut rhs = [1.0, 1.0, 0.0, 0.0];
            // Gaussian elimination with partial pivoting.
            for c in 0..4 {
                let p = (c..4)
                    .max_by(|&i, &j| m[i][c].abs().total_cmp(&m[j][c].abs()))
                    .unwrap();
                m.swap(c, p);
                rhs.swap(c, p);
                for i in 0..4 {
                    if i != c {
                        let f = m[i][c] / m[c][c];
                        let mc = m[c];
                        for (x, y) in m[i].iter_mut().zip(mc) {
                            *x -= f * y;
                        }
                        rhs[i] -= f * rhs[c];
                    }
                }
            }
            let k = rhs[1] / m[1][1] / 0.75;
            let closed = sphere_in_sphere(l);
            assert!((k / closed - 1.0).abs() < 1e-9, "l = {l}: {k} vs {closed}");
        }
    }
}
