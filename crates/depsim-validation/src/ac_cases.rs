//! The AC time-loop cases of `depsim validate` (issue 28): particles moving under the complex
//! field of `depsim run`, each against a reference that does not come from the run itself.
//!
//! - `ac-shelled-crossover`: a shelled (yeast-like) cell's MST force in the cage changes sign
//!   between the frequencies one step of `depsim cm`'s default scan (50 a decade) below and
//!   above the crossover `depsim cm` reports;
//! - `ac-travelling-wave`: a bead above a four-phase array moves along it in the direction
//!   the point-dipole travelling-wave term -4 pi eps0 eps_c a^3 Im K curl(Re E x Im E) of the
//!   particle-free field gives, and the other way when the phase sequence is reversed;
//! - `ac-lossy-bead` (long): a lossy bead in the cage below its crossover goes to an electrode
//!   edge, above it to the centre;
//! - `ac-electrorotation-spin` (long): a free bead at the centre of the quadrature-driven cage
//!   turns at T / (8 pi eta a^3 (1 + sum_walls c (a/d)^3)), T = 8 pi eps0 eps_c a^3 Im K
//!   (Re E x Im E) from the particle-free field at the centre (docs/MODEL.md section 1.6).

use crate::verification::Check;
use depsim::dielectric::{crossover_frequencies, Medium, ShelledSphere};
use depsim::electrostatics::{PotentialOptions, PotentialSolver};
use depsim::forces::{ElectricForces, ForceParticle, MstOptions};
use depsim::scenario::Scenario;
use depsim::simulation::Simulation;
use std::f64::consts::PI;

const CAGE: &str = include_str!("../../../scenarios/cage.toml");
const ELECTROROTATION: &str = include_str!("../../../scenarios/electrorotation.toml");

fn parse(src: &str) -> Result<Scenario, String> {
    Scenario::from_toml_str(src).map_err(|e| e.to_string())
}

/// The DEP cage of scenarios/cage.toml on `cells` in a dilute electrolyte (eps_c = 78,
/// sigma_c = 1e-3 S/m) at `volts` RMS, all phases 0, with `particle` (a `[[particles]]`
/// table) instead of its own, `steps` steps of `dt`.
fn electrolyte_cage(
    cells: [usize; 3],
    volts: f64,
    particle: &str,
    dt: f64,
    steps: usize,
) -> Result<Scenario, String> {
    let mut out = String::new();
    let mut section = String::new();
    for line in CAGE.lines() {
        if line.starts_with('[') {
            section = line.split(']').next().unwrap_or("").to_string();
            if section == "[[particles" {
                out += particle;
                continue;
            }
        }
        let key = line.split_whitespace().next().unwrap_or("");
        let line = match (section.as_str(), key) {
            ("[[particles", _) => continue,
            ("[domain", "cells") => format!("cells = [{}, {}, {}]", cells[0], cells[1], cells[2]),
            ("[fluid", "permittivity") => "permittivity = 78.0".into(),
            ("[fluid", "conductivity") => "conductivity = 1.0e-3".into(),
            ("[[electrodes", "voltage") => {
                let v: f64 = line
                    .split('=')
                    .nth(1)
                    .and_then(|s| s.split('#').next())
                    .and_then(|s| s.trim().parse().ok())
                    .unwrap_or(0.0);
                format!("voltage = {:?}", volts * v.signum())
            }
            ("[time", "dt") => format!("dt = {dt:e}"),
            ("[time", "end") => format!("end = {:e}", dt * steps as f64),
            ("[output", "every") => format!("every = {steps}"),
            _ => line.to_string(),
        };
        out += &line;
        out.push('\n');
    }
    parse(&out)
}

/// The polystyrene-like bead of scenarios/electrorotation.toml (eps_p = 2.55, sigma_p =
/// 1e-2 S/m, a = 0.1 mm) at `center`.
fn bead(center: [f64; 3]) -> String {
    format!(
        "[[particles]]\ncenter = [{:e}, {:e}, {:e}]\nradius = 0.1e-3\ndensity = 1000.0\n\
         permittivity = 2.55\nconductivity = 1.0e-2\n\n",
        center[0], center[1], center[2]
    )
}

/// The MST (shell) and PD forces on the particles of `sc` in its complex field.
fn static_forces(sc: &Scenario) -> Result<Vec<depsim::forces::ParticleForces>, String> {
    let opts = PotentialOptions::default();
    let mut with = PotentialSolver::for_scenario(sc, opts.clone()).map_err(|e| e.to_string())?;
    with.solve(false).map_err(|e| e.to_string())?;
    let mut free = sc.clone();
    free.particles.clear();
    let mut without = PotentialSolver::for_scenario(&free, opts).map_err(|e| e.to_string())?;
    without.solve(false).map_err(|e| e.to_string())?;
    let ps: Vec<ForceParticle> = sc
        .particles
        .iter()
        .map(|p| ForceParticle::of_particle(p, sc))
        .collect();
    ElectricForces::for_scenario(MstOptions::shell(), sc)
        .and_then(|f| f.compute(&ps, &with.field(), &without.field(), sc.fluid.permittivity))
        .map_err(|e| e.to_string())
}

/// Frequency ratio of one step of `depsim cm`'s default scan (400 points evenly in log f over
/// 1e2-1e10 Hz): 10^(8/399) = 1.047.
fn cm_scan_step() -> f64 {
    10f64.powf(8.0 / 399.0)
}

/// `ac-shelled-crossover`: a yeast-like cell (after Huang et al., Phys. Med. Biol. 37:1499,
/// 1992: cytoplasm eps 50, 0.2 S/m; membrane 8 nm, eps 6, 2.5e-7 S/m; wall 0.22 um, eps 60,
/// 1.4e-2 S/m) of radius 0.1 mm (the device's scale; the membrane and wall scaled with it, so
/// that K(f) keeps its shape and only the crossover moves) in the electrolyte cage at 32x16x32,
/// off the centre: the radial MST force points outwards (positive DEP, towards the electrode
/// edges) one scan step below the crossover and inwards one step above, or the reverse.
pub fn shelled_crossover_checks() -> Result<Vec<Check>, String> {
    let scale = 0.1e-3 / 3.0e-6;
    let cell = || {
        format!(
            "[[particles]]\ncenter = [0.38e-3, 0.25e-3, 0.42e-3]\nradius = 0.1e-3\n\
             density = 1000.0\npermittivity = 50.0\nconductivity = 0.2\n\
             shells = [{{ thickness = {:e}, permittivity = 60.0, conductivity = 1.4e-2 }}, \
             {{ thickness = {:e}, permittivity = 6.0, conductivity = 2.5e-7 }}]\n\n",
            0.22e-6 * scale,
            8e-9 * scale
        )
    };
    let probe = electrolyte_cage([32, 16, 32], 10.0, &cell(), 1e-4, 1)?;
    let p = &probe.particles[0];
    let crossings = crossover_frequencies(
        &ShelledSphere::of_particle(p),
        Medium::of_fluid(&probe.fluid),
        1e2,
        1e10,
    );
    let Some(&fc) = crossings.first() else {
        return Err("the yeast-like cell has no crossover in 1e2-1e10 Hz".into());
    };
    let outward = |f: f64| -> Result<(f64, f64), String> {
        let mut sc = electrolyte_cage([32, 16, 32], 10.0, &cell(), 1e-4, 1)?;
        sc.field.frequency = f;
        let r = static_forces(&sc)?;
        let c = sc.particles[0].center;
        let d = [c[0] - 0.5e-3, c[1] - 0.25e-3, c[2] - 0.5e-3];
        let n = (d[0] * d[0] + d[2] * d[2]).sqrt();
        let radial = |f: [f64; 3]| (f[0] * d[0] + f[2] * d[2]) / n;
        Ok((
            radial(r[0].force_mst),
            ForceParticle::of_particle(&sc.particles[0], &sc).beta,
        ))
    };
    let (below, k_below) = outward(fc / cm_scan_step())?;
    let (above, k_above) = outward(fc * cm_scan_step())?;
    let case = format!(
        "yeast-like shelled cell in the electrolyte cage, 32x16x32, crossover {fc:.4e} Hz (depsim cm); Re K = {k_below:+.3e} / {k_above:+.3e} one scan step below / above"
    );
    let changes = below * above < 0.0 && below * k_below > 0.0;
    Ok(vec![Check::at_least(
        &case,
        "radial MST force [N] one step below the crossover (above: the reference column); sign change in the sense of Re K (1 = yes)",
        below,
        above,
        "sign change",
        f64::from(u8::from(changes)),
        1.0,
    )])
}

const TRAVELLING_WAVE: &str = include_str!("../../../scenarios/travelling_wave.toml");

/// scenarios/travelling_wave.toml (a four-phase array of eight strips on wall z-, the bead
/// 0.1 mm above its middle, 1.36 MHz, 32x8x16 cells), its phase sequence reversed when
/// `reversed`, `steps` steps.
fn wave_scenario(reversed: bool, steps: usize) -> Result<Scenario, String> {
    let mut src = TRAVELLING_WAVE.replace(
        "end = 0.02 ",
        &format!("end = {:e} ", 2.0e-4 * steps as f64),
    );
    if reversed {
        src = src.replace(
            "phases = [0.0, 90.0, 180.0, 270.0]",
            "phases = [0.0, 270.0, 180.0, 90.0]",
        );
    }
    let sc = parse(&src)?;
    let second = if reversed { 270.0 } else { 90.0 };
    if sc.time.n_steps() != steps
        || sc.electrodes.len() != 8
        || sc.electrodes[1].phase_deg != second
    {
        return Err("scenarios/travelling_wave.toml changed: end or the array".into());
    }
    Ok(sc)
}

/// `ac-travelling-wave`: the bead's x displacement after 40 steps with the two phase
/// sequences; their difference (the travelling-wave part: reversing the sequence conjugates
/// the field, which keeps E . E^* and flips Re E x Im E) has the sign of the PD travelling-wave
/// force, and exceeds the common part.
pub fn travelling_wave_checks() -> Result<Vec<Check>, String> {
    let steps = 40;
    let mut dx = [0.0; 2];
    let mut predicted = [0.0; 2];
    for (k, reversed) in [false, true].into_iter().enumerate() {
        let sc = wave_scenario(reversed, steps)?;
        let r = static_forces(&sc)?;
        // The PD force's travelling-wave term alone: the full PD force minus its Re K part
        // (2 pi eps0 eps_c a^3 Re K grad(E . E^*), the standing part).
        let p = ForceParticle::of_particle(&sc.particles[0], &sc);
        let mut free = sc.clone();
        free.particles.clear();
        let mut es = PotentialSolver::for_scenario(&free, PotentialOptions::default())
            .map_err(|e| e.to_string())?;
        es.solve(false).map_err(|e| e.to_string())?;
        let f0 = es.field();
        let at = f0.at(p.center).ok_or("the bead lies outside the box")?;
        let dep = depsim::forces::dep_force(sc.fluid.permittivity, p.radius, p.beta, at.grad_e2);
        predicted[k] = r[0].force_pd_dep[0] - dep[0];
        let mut sim = Simulation::new(&sc).map_err(|e| e.to_string())?;
        for _ in 0..steps {
            sim.step().map_err(|e| e.to_string())?;
        }
        dx[k] = sim.particles()[0].center[0] - sc.particles[0].center[0];
    }
    let tw = 0.5 * (dx[0] - dx[1]);
    let common = 0.5 * (dx[0] + dx[1]);
    let case = format!(
        "bead (a = 0.05 mm, Im K < 0) 0.1 mm above a four-phase array, 1.36 MHz, 32x8x16, {steps} steps of 0.2 ms: dx = {:.3e} / {:.3e} m (0-90-180-270 / reversed); PD travelling-wave force {:.3e} / {:.3e} N",
        dx[0], dx[1], predicted[0], predicted[1]
    );
    Ok(vec![
        Check::at_least(
            &case,
            "travelling-wave displacement (dx - dx_reversed) / 2 [m] in the direction of the PD travelling-wave force",
            tw,
            predicted[0],
            "signed ratio tw / |tw| x sign(PD)",
            (tw * predicted[0]).signum(),
            1.0,
        ),
        Check::at_most(
            &case,
            "|common part (dx + dx_reversed) / 2| / |travelling-wave part|",
            common.abs() / tw.abs(),
            0.0,
            "value",
            common.abs() / tw.abs(),
            1.0,
        ),
    ])
}

/// `ac-lossy-bead`: the bead of scenarios/electrorotation.toml in the electrolyte cage
/// (32x16x32, a = 3.2 cells, 40 V, phases 0) from (0.35, 0.25, 0.40) mm, at a quarter of its
/// crossover (Re K > 0: to an electrode edge) and at four times it (Re K < 0: to the centre).
pub fn lossy_bead_checks() -> Result<Vec<Check>, String> {
    let probe = electrolyte_cage(
        [32, 16, 32],
        40.0,
        &bead([0.35e-3, 0.25e-3, 0.40e-3]),
        1e-4,
        1,
    )?;
    let p = &probe.particles[0];
    let fc = crossover_frequencies(
        &ShelledSphere::of_particle(p),
        Medium::of_fluid(&probe.fluid),
        1e2,
        1e10,
    )
    .first()
    .copied()
    .ok_or("the bead has no crossover")?;
    let mut out = vec![];
    for (f, want_edge) in [(0.25 * fc, true), (4.0 * fc, false)] {
        let steps = 400;
        let mut sc = electrolyte_cage(
            [32, 16, 32],
            40.0,
            &bead([0.35e-3, 0.25e-3, 0.40e-3]),
            1e-4,
            steps,
        )?;
        sc.field.frequency = f;
        let k = ForceParticle::of_particle(&sc.particles[0], &sc);
        let mut sim = Simulation::new(&sc).map_err(|e| e.to_string())?;
        for _ in 0..steps {
            sim.step().map_err(|e| e.to_string())?;
        }
        let fate = sim.fates().remove(0);
        let ok = matches!(
            (&fate, want_edge),
            (depsim::fate::Fate::AtWall { edge: Some(_), .. }, true)
                | (depsim::fate::Fate::AtCentre, false)
        );
        let c = sim.particles()[0].center;
        out.push(Check::at_least(
            &format!(
                "lossy bead in the electrolyte cage at {f:.4e} Hz = {} x crossover {fc:.4e} Hz (Re K = {:+.3}), 32x16x32, {steps} steps of 0.1 ms: ended at ({:.4e}, {:.4e}, {:.4e}) m, {fate}",
                f / fc,
                k.beta,
                c[0],
                c[1],
                c[2]
            ),
            if want_edge {
                "at an electrode edge (1 = yes)"
            } else {
                "at the centre (1 = yes)"
            },
            f64::from(u8::from(ok)),
            1.0,
            "fate",
            f64::from(u8::from(ok)),
            1.0,
        ));
    }
    Ok(out)
}

/// Leading-order wall corrections of a sphere's rotational drag in a box: 1 + sum over the
/// six walls of c (a/d)^3, d the centre's distance to the wall, c = zeta(3)/8 for the
/// rotation axis normal to the wall and 5/16 for an axis parallel to it (docs/MODEL.md
/// section 1.6).
pub fn rotation_wall_factor(center: [f64; 3], size: [f64; 3], a: f64, axis: usize) -> f64 {
    const ZETA3: f64 = 1.202_056_903_159_594;
    let mut f = 1.0;
    for k in 0..3 {
        let c = if k == axis { ZETA3 / 8.0 } else { 5.0 / 16.0 };
        for d in [center[k], size[k] - center[k]] {
            f += c * (a / d).powi(3);
        }
    }
    f
}

/// `ac-electrorotation-spin`: scenarios/electrorotation.toml (a = 0.1 mm at 32x16x32: 3.2
/// cells per radius, twice the paper's 1.6) with time steps of 0.5 ms, the bead free; its
/// spin about y once steady (Aitken's extrapolation of the last three samples 10 steps apart:
/// the approach is exponential once the box's slowest mode dominates) against
/// T / (8 pi eta a^3 f_walls), T_y = 8 pi eps0 eps_c a^3 Im K (Re E x Im E)_y with the
/// particle-free field at the centre.
pub fn electrorotation_spin_checks() -> Result<Vec<Check>, String> {
    let mut sc = parse(ELECTROROTATION)?;
    let steps = 100;
    sc.time.dt = 5e-4;
    sc.time.end = steps as f64 * sc.time.dt;
    let mut sim = Simulation::new(&sc).map_err(|e| e.to_string())?;
    let mut w = vec![];
    for _ in 0..steps {
        sim.step().map_err(|e| e.to_string())?;
        w.push(sim.particles()[0].omega[1]);
    }
    let (a0, a1, a2) = (w[steps - 21], w[steps - 11], w[steps - 1]);
    let den = (a2 - a1) - (a1 - a0);
    let steady = if den.abs() > 0.0 {
        a2 - (a2 - a1).powi(2) / den
    } else {
        a2
    };
    let p = &sc.particles[0];
    let k = ForceParticle::of_particle(p, &sc);
    let f0 = sim.free_field().ok_or("no particle-free field")?;
    let at = f0.at(p.center).ok_or("the centre lies outside the box")?;
    let (r, i) = (at.e, at.e_im.unwrap_or([0.0; 3]));
    let rxi_y = r[2] * i[0] - r[0] * i[2];
    let eps0 = depsim::dielectric::EPS0;
    let a = p.radius;
    let t = 8.0 * PI * eps0 * sc.fluid.permittivity * a.powi(3) * k.beta_im * rxi_y;
    let walls = rotation_wall_factor(p.center, sc.domain.size, a, 1);
    let want = t / (8.0 * PI * sc.fluid.viscosity * a.powi(3) * walls);
    let case = format!(
        "electrorotation of a free bead at the quadrature cage's centre (scenarios/electrorotation.toml, a/h = 3.2, K = {:.4} {:+.4} j, dt = 0.5 ms, {steps} steps): T_y = {t:.4e} N m, wall factor {walls:.4}; spin at the last step {a2:.4}, extrapolated {steady:.4} rad/s",
        k.beta, k.beta_im
    );
    Ok(vec![Check::at_most(
        &case,
        "steady spin Omega_y [rad/s] vs T_y / (8 pi eta a^3 f_walls)",
        steady,
        want,
        "relative difference",
        ((steady - want) / want).abs(),
        0.05,
    )])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wall factor: 1 far from every wall; next to one wall normal to the rotation axis
    /// (a/d = 0.5, the others far) 1 + zeta(3)/8 / 8, parallel 1 + (5/16) / 8.
    #[test]
    fn the_rotation_wall_factor_adds_each_walls_leading_term() {
        let far = rotation_wall_factor([0.5e3; 3], [1e3; 3], 1.0, 1);
        assert!((far - 1.0).abs() < 1e-7, "{far}");
        let big = [1e3; 3];
        let near_y = rotation_wall_factor([500.0, 2.0, 500.0], big, 1.0, 1);
        let want = 1.0 + 1.202_056_903_159_594 / 8.0 / 8.0;
        assert!((near_y - want).abs() < 1e-6, "{near_y} vs {want}");
        let near_x = rotation_wall_factor([2.0, 500.0, 500.0], big, 1.0, 1);
        assert!((near_x - (1.0 + 5.0 / 16.0 / 8.0)).abs() < 1e-6, "{near_x}");
    }

    /// The electrorotation scenario's phases (0, 90, 180, 270) differ; the cage's (0) and an
    /// antiphase pair (0, 180) do not.
    #[test]
    fn phases_that_turn_the_field_are_told_apart() {
        let er = parse(ELECTROROTATION).unwrap();
        assert!(depsim::electrostatics::phases_differ(&er));
        let mut sc = parse(CAGE).unwrap();
        assert!(!depsim::electrostatics::phases_differ(&sc));
        sc.field.frequency = 1e6;
        sc.electrodes[1].phase_deg = 180.0;
        assert!(!depsim::electrostatics::phases_differ(&sc));
        sc.electrodes[1].phase_deg = 90.0;
        assert!(depsim::electrostatics::phases_differ(&sc));
    }
}
