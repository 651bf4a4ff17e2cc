//! What a run can resolve, checked before it starts (docs/MODEL.md section 4.2, "Limits of a
//! run"): the speeds the scenario sets, the distance a particle moves in one step against the
//! cell, the particle Reynolds number against the flow solver's range, and the number of steps.
//!
//! The speed scales are estimates a user can check by hand:
//! - U* of every particle (paper eq. 24; `depsim params`), the DEP velocity scale;
//! - the Stokes settling speed 2 |rho_p - rho_f| |g| a^2 / (9 eta) under gravity;
//! - the Stokes drag speed |F_ext| / (6 pi eta a) of an external force, and the surface speed
//!   |T_ext| / (8 pi eta a^2) of an external torque;
//! - the speed of every sliding wall;
//! - the centreline speed of a through-flow (`[inflow]`).
//!
//! Near electrode edges a particle can move a few times faster than U* (the default run peaks
//! at 2.8 U*), so the step limit at the scale speed leaves room, and the time loop checks the
//! particles' real speed every step ([`MAX_CELLS_PER_STEP`]).

use crate::linalg::vec3::norm;
use crate::scenario::Scenario;
use std::f64::consts::PI;

/// The most a particle moving at the largest speed scale may move in one step, in cells.
pub const MAX_SCALE_CELLS_PER_STEP: f64 = 0.25;
/// The most any particle may move in one step, in cells of the mesh where it is (the time
/// loop stops the run past it): the DLM constraint, the collision barrier (one cell) and the
/// MST patch all assume the particle moves a small part of a cell per step.
pub const MAX_CELLS_PER_STEP: f64 = 0.5;
/// The largest particle Reynolds number rho U a / eta a run accepts. The flow solver is
/// checked against measured settling up to ten Cate E2 (docs/VALIDATION.md: Re = 3.9 on the
/// diameter at the measured speed, 3.1 by this module's radius and Stokes settling speed);
/// beyond 100 the wake separates and the boundary layer (of thickness about a / sqrt(Re)) is
/// thinner than a tenth of the radius, which no mesh a run affords resolves.
pub const MAX_REYNOLDS: f64 = 100.0;
/// Above this particle Reynolds number (by this module's estimate) a run warns: beyond the
/// validated range.
pub const VALIDATED_REYNOLDS: f64 = 4.0;
/// The shortest time step \[s\]: below a picosecond the liquid is not a continuum.
pub const MIN_DT: f64 = 1e-12;
/// The most steps a run takes without `--allow-long`: at 0.05-0.5 s per step here, 14 hours
/// to 6 days of computing.
pub const MAX_STEPS: f64 = 1.0e6;
/// The most steps any run takes: step counts are exact integers in an f64 up to 2^53.
pub const MAX_STEPS_ALLOWED_LONG: f64 = 9.007_199_254_740_992e15;

/// One speed the scenario sets.
#[derive(Clone, Debug, PartialEq)]
pub struct SpeedScale {
    /// m/s.
    pub speed: f64,
    /// The radius of the particle whose Reynolds number it sets \[m\]: its own, for a wall the
    /// largest particle's (None without particles).
    pub radius: Option<f64>,
    /// The scenario key that sets it (named in a refusal).
    pub key: String,
    /// That key's value as the scenario holds it.
    pub value: String,
    /// What it is, for a message: "U* of particles\[0\]".
    pub what: String,
}

/// Every speed scale of the scenario (module doc), largest first.
pub fn speed_scales(sc: &Scenario) -> Vec<SpeedScale> {
    let eta = sc.fluid.viscosity;
    let mut out = Vec::new();
    if !sc.electrodes.is_empty() && sc.solver.force != crate::scenario::ForceModel::None {
        let (_, _, groups) = crate::params::groups(sc);
        for g in groups {
            out.push(SpeedScale {
                speed: g.u_star,
                radius: Some(sc.particles[g.id].radius),
                key: "fluid.viscosity".into(),
                value: sci(eta),
                what: format!("U* of particles[{}]", g.id),
            });
        }
    }
    let g = norm(sc.gravity);
    for (i, p) in sc.particles.iter().enumerate() {
        let a = p.radius;
        let settle = 2.0 * (p.density - sc.fluid.density).abs() * g * a * a / (9.0 * eta);
        if settle > 0.0 {
            out.push(SpeedScale {
                speed: settle,
                radius: Some(a),
                key: format!("particles[{i}].density"),
                value: sci(p.density),
                what: format!("the Stokes settling speed of particles[{i}]"),
            });
        }
        // An external torque spins the sphere at T / (8 pi eta a^3): its surface at that times a.
        let t = norm(p.external_torque);
        if t > 0.0 {
            out.push(SpeedScale {
                speed: t / (8.0 * PI * eta * a * a),
                radius: Some(a),
                key: format!("particles[{i}].external_torque"),
                value: vec(p.external_torque),
                what: format!("the surface speed an external torque spins particles[{i}] at"),
            });
        }
        let f = norm(p.external_force);
        if f > 0.0 {
            out.push(SpeedScale {
                speed: f / (6.0 * PI * eta * a),
                radius: Some(a),
                key: format!("particles[{i}].external_force"),
                value: vec(p.external_force),
                what: format!("the Stokes drag speed of particles[{i}]'s external force"),
            });
        }
    }
    // A particle in the flow a wall drives meets it at about the wall's speed.
    let largest = sc.particles.iter().map(|p| p.radius).reduce(f64::max);
    for (i, w) in sc.walls.iter().enumerate() {
        out.push(SpeedScale {
            speed: norm(w.velocity),
            radius: largest,
            key: format!("walls[{i}].velocity"),
            value: vec(w.velocity),
            what: format!("the speed of walls[{i}]"),
        });
    }
    // A particle carried by a through-flow moves at up to its peak (centreline) speed.
    if let Some(inflow) = &sc.inflow {
        let profile = inflow.profile(sc.domain.size);
        let w = inflow.section(sc.domain.size);
        out.push(SpeedScale {
            speed: profile.velocity([0.5 * w[0], 0.5 * w[1]]),
            radius: largest,
            key: "inflow.mean_velocity".to_string(),
            value: sci(inflow.mean_velocity),
            what: "the centreline speed of the inflow".to_string(),
        });
    }
    // NaN (a zero viscosity cannot pass the scenario checks, but 0/0 must not hide) first.
    out.sort_by(|a, b| {
        b.speed
            .partial_cmp(&a.speed)
            .unwrap_or(std::cmp::Ordering::Less)
    });
    out
}

/// The smallest cell width the mesh will have \[m\]: the uniform width divided by the grading.
pub fn smallest_cell(sc: &Scenario) -> f64 {
    let d = &sc.domain;
    (0..3)
        .map(|k| d.size[k] / d.cells[k] as f64)
        .fold(f64::INFINITY, f64::min)
        / d.grading
}

/// A refusal: the key, and the line that names the value, the bound and the reason.
#[derive(Clone, Debug, PartialEq)]
pub struct Refusal {
    /// The key path of the refused value.
    pub key: String,
    /// The line that names the value, the bound and the reason.
    pub message: String,
}

/// The checks a run makes before it starts (module doc): `Err` for what cannot give a right
/// answer, else the warnings for what is legal but outside the validated range.
pub fn check_run(sc: &Scenario) -> Result<Vec<String>, Refusal> {
    let dt = sc.time.dt;
    let h = smallest_cell(sc);
    let mut warnings = Vec::new();
    let scales = speed_scales(sc);
    let eta = sc.fluid.viscosity;
    let rho = sc.fluid.density;
    for s in &scales {
        let Some(a) = s.radius else { continue };
        let re = rho * s.speed * a / eta;
        if re > MAX_REYNOLDS || re.is_nan() {
            return Err(Refusal {
                key: s.key.clone(),
                message: format!(
                    "{} = {}: the particle Reynolds number rho U a / eta = {} (U = {} = {} m/s, \
                     a = {} m, fluid.viscosity = {} Pa s, fluid.density = {} kg/m^3) exceeds \
                     {MAX_REYNOLDS}; the flow solver is validated to Re = 3.1 by this estimate (ten \
                     Cate E2) and cannot resolve the wake beyond {MAX_REYNOLDS}",
                    s.key,
                    s.value,
                    sci(re),
                    s.what,
                    sci(s.speed),
                    sci(a),
                    sci(eta),
                    sci(rho)
                ),
            });
        }
        if re > VALIDATED_REYNOLDS {
            warnings.push(format!(
                "the particle Reynolds number rho U a / eta = {} ({}) is above the validated \
                 range (ten Cate E2 is Re = 3.1 by this estimate): the flow is computed, not \
                 checked",
                sci(re),
                s.what
            ));
        }
    }
    if let Some(s) = scales.first() {
        let cells = s.speed * dt / h;
        if cells > MAX_SCALE_CELLS_PER_STEP || cells.is_nan() {
            return Err(Refusal {
                key: "time.dt".into(),
                message: format!(
                    "time.dt = {} s: at {} = {} m/s a particle moves {} cells of {} m in one \
                     step; at most {MAX_SCALE_CELLS_PER_STEP} cell is allowed (the particle \
                     motion, its collision barrier and the MST patch assume small moves): \
                     time.dt <= {} s",
                    sci(dt),
                    s.what,
                    sci(s.speed),
                    sig(cells),
                    sci(h),
                    sci(MAX_SCALE_CELLS_PER_STEP * h / s.speed)
                ),
            });
        }
    }
    Ok(warnings)
}

/// The step-count limit: at most [`MAX_STEPS`] unless `allow_long`, never more than
/// [`MAX_STEPS_ALLOWED_LONG`].
pub fn check_steps(sc: &Scenario, allow_long: bool) -> Result<(), Refusal> {
    let steps = sc.time.end / sc.time.dt;
    let limit = if allow_long {
        MAX_STEPS_ALLOWED_LONG
    } else {
        MAX_STEPS
    };
    if steps <= limit {
        return Ok(());
    }
    Err(Refusal {
        key: "time.end".into(),
        message: format!(
            "time.end = {} s: with time.dt = {} s that is {} steps; at most {} {}",
            sci(sc.time.end),
            sci(sc.time.dt),
            sci(steps),
            sci(limit),
            if allow_long {
                "steps can be counted exactly"
            } else {
                "steps without --allow-long (days of computing here at 0.05-0.5 s per step)"
            }
        ),
    })
}

fn vec(v: [f64; 3]) -> String {
    format!("[{}, {}, {}]", sci(v[0]), sci(v[1]), sci(v[2]))
}

fn sci(x: f64) -> String {
    format!("{x:.4e}")
}

fn sig(x: f64) -> String {
    format!("{x:.3}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn default_run() -> Scenario {
        Scenario::from_toml_str(crate::scenario::DEFAULT_RUN_SCENARIO).unwrap()
    }

    /// U* of the default run by hand (its scenario file: 9.05e-3 m/s).
    #[test]
    fn the_default_runs_speed_scale_is_its_u_star() {
        let s = speed_scales(&default_run());
        assert_eq!(s.len(), 1);
        assert!((s[0].speed - 9.051e-3).abs() < 1e-6, "{s:?}");
        assert!(check_run(&default_run()).unwrap().is_empty());
    }

    #[test]
    fn a_step_that_moves_a_particle_across_cells_is_refused_naming_the_bound() {
        let mut sc = default_run();
        sc.time.dt = 0.5;
        sc.time.end = 5.0;
        let r = check_run(&sc).unwrap_err();
        assert_eq!(r.key, "time.dt");
        // 9.051e-3 m/s * 0.5 s / 6.25e-5 m = 72.4 cells; bound 0.25 * 6.25e-5 / 9.051e-3.
        assert!(r.message.contains("72.405 cells"), "{}", r.message);
        assert!(
            r.message.contains("time.dt <= 1.7264e-3 s"),
            "{}",
            r.message
        );
    }

    #[test]
    fn an_absurd_viscosity_or_wall_speed_is_refused_by_the_reynolds_number() {
        let mut sc = default_run();
        sc.fluid.viscosity = 1e-300;
        let r = check_run(&sc).unwrap_err();
        assert_eq!(r.key, "fluid.viscosity");
        assert!(r.message.contains("Reynolds number"), "{}", r.message);

        let mut sc = default_run();
        sc.walls.push(crate::scenario::WallMotion {
            wall: crate::scenario::Wall::ZMinus,
            velocity: [1e10, 0.0, 0.0],
        });
        let r = check_run(&sc).unwrap_err();
        assert_eq!(r.key, "walls[0].velocity");
        assert!(r.message.contains("the speed of walls[0]"), "{}", r.message);
        assert!(
            r.message.contains("[1.0000e10, 0.0000e0, 0.0000e0]"),
            "{}",
            r.message
        );

        // Without particles a wall speed has no Reynolds number here; the step limit refuses.
        sc.particles.clear();
        sc.solver.force = crate::scenario::ForceModel::None;
        let r = check_run(&sc).unwrap_err();
        assert_eq!(r.key, "time.dt");
    }

    #[test]
    fn settling_speed_by_hand() {
        let mut sc = default_run();
        sc.solver.force = crate::scenario::ForceModel::None;
        sc.gravity = [0.0, 0.0, -9.81];
        sc.particles[0].density = 1100.0;
        let a = sc.particles[0].radius;
        let s = speed_scales(&sc);
        let want = 2.0 * 100.0 * 9.81 * a * a / (9.0 * sc.fluid.viscosity);
        assert_eq!(s.len(), 1);
        assert!((s[0].speed - want).abs() < 1e-12 * want, "{s:?}");
        assert_eq!(s[0].key, "particles[0].density");
    }

    #[test]
    fn step_counts_past_the_limit_need_allow_long_and_stay_countable() {
        let mut sc = default_run();
        sc.time.dt = 1e-9;
        sc.time.end = 0.16;
        let r = check_steps(&sc, false).unwrap_err();
        assert_eq!(r.key, "time.end");
        assert!(r.message.contains("--allow-long"), "{}", r.message);
        assert!(check_steps(&sc, true).is_ok());
        sc.time.end = 1e300;
        assert!(check_steps(&sc, true).is_err());
        assert!(check_steps(&default_run(), false).is_ok());
    }
}
