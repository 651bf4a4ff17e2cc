//! The dimensionless groups of the paper's eqs. (24)-(25) for every particle
//! of a scenario (docs/MODEL.md section 1): beta = Re K at the scenario frequency, the velocity scale
//! U* = 2 eps0 eps_c |beta| a^2 E0^2 / (3 eta L), Re, P1-P4 and PE, with E0 = (largest voltage
//! difference) / L and L = Lx (the distance between the cage's side electrodes, the paper's
//! domain width). Where beta < 0 (negative DEP) the groups use |beta|. Printed by
//! `depsim params` and written into a run's summary.json.

use crate::forces::ForceParticle;
use crate::scenario::Scenario;
use std::f64::consts::PI;

/// The groups of one particle.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Groups {
    /// Index of the particle in the scenario's `particles`.
    pub id: usize,
    /// Re K.
    pub beta: f64,
    /// Im K.
    pub beta_im: f64,
    /// m/s.
    pub u_star: f64,
    /// Particle Reynolds number `rho_L U* a / eta`.
    pub re: f64,
    /// `P1 = 6 pi eta a^2 / (m U*)` (docs/MODEL.md section 1.8).
    pub p1: f64,
    /// `P2 = 3 pi eps0 eps_c beta^2 a^3 E0^2 / (4 m U*^2)`.
    pub p2: f64,
    /// `P3 = 4 pi eps0 eps_c |beta| a^4 E0^2 / (m U*^2 L)`.
    pub p3: f64,
    /// `P4 = P2 / P3 = 3 |beta| L / (16 a)`.
    pub p4: f64,
    /// `PE = eps0 eps_c E0^2 a^3 / (m U*^2)`.
    pub pe: f64,
    /// L / a (the paper's h').
    pub l_over_a: f64,
}

/// The field scale and the groups of every particle.
pub fn groups(sc: &Scenario) -> (f64, f64, Vec<Groups>) {
    let eps0 = crate::forces::EPS0;
    let l = sc.domain.size[0];
    let e0 = sc.max_voltage_difference() / l;
    let eps_c = sc.fluid.permittivity;
    let (rho, eta) = (sc.fluid.density, sc.fluid.viscosity);
    let out = sc
        .particles
        .iter()
        .enumerate()
        .map(|(id, p)| {
            let k = ForceParticle::of_particle(p, sc);
            let (beta, a) = (k.beta, p.radius);
            let b = beta.abs();
            let m = p.density * 4.0 / 3.0 * PI * a.powi(3);
            let u = 2.0 * eps0 * eps_c * b * a * a * e0 * e0 / (3.0 * eta * l);
            let (u2, u_safe) = (u * u, if u > 0.0 { u } else { f64::NAN });
            Groups {
                id,
                beta,
                beta_im: k.beta_im,
                u_star: u,
                re: rho * u * a / eta,
                p1: 6.0 * PI * eta * a * a / (m * u_safe),
                p2: 3.0 * PI * eps0 * eps_c * beta * beta * a.powi(3) * e0 * e0 / (4.0 * m * u2),
                p3: 4.0 * PI * eps0 * eps_c * b * a.powi(4) * e0 * e0 / (m * u2 * l),
                p4: 3.0 * b * l / (16.0 * a),
                pe: eps0 * eps_c * e0 * e0 * a.powi(3) / (m * u2),
                l_over_a: l / a,
            }
        })
        .collect();
    (e0, l, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cage_scenario_has_the_groups_its_file_derives() {
        // scenarios/cage.toml chose V = 518 V for the paper's Re = 0.113 and states
        // U* = 2.263e-3 m/s, Re = 0.1131 (its own arithmetic, eqs. 24-25).
        let sc = Scenario::from_toml_str(include_str!("../../../scenarios/cage.toml")).unwrap();
        let (e0, _, g) = groups(&sc);
        assert!((e0 - 1.036e6).abs() < 1.0);
        let p = &g[0];
        assert!((p.beta - 0.5 / 3.5).abs() < 1e-12);
        assert!((p.u_star / 2.263e-3 - 1.0).abs() < 1e-3, "{}", p.u_star);
        assert!((p.re / 0.1131 - 1.0).abs() < 1e-3, "{}", p.re);
        assert!((p.p4 - 3.0 * p.beta * 1e-3 / (16.0 * 5e-5)).abs() < 1e-12);
        // P4 = P2 / P3 (eq. 25).
        assert!((p.p2 / p.p3 / p.p4 - 1.0).abs() < 1e-12);
    }
}
