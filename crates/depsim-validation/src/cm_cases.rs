//! The `cm-factor` validation case: the Clausius-Mossotti factor of [`depsim::dielectric`]
//! against closed forms.

use crate::verification::Check;
use depsim::dielectric::*;
use depsim::scenario::Shell;

/// `depsim validate cm-factor`: the Clausius-Mossotti factor against closed forms. A lossy
/// homogeneous sphere (eps_p = 2.55, sigma_p = 0.02 S/m, a polystyrene-like bead with surface
/// conductance, in eps_c = 78, sigma_c = 1e-3 S/m): K at 1e-6 Hz against the conductivity
/// formula (sigma_p - sigma_c)/(sigma_p + 2 sigma_c), K at 1e15 Hz against the permittivity
/// formula, the crossover found by the scan (zeros of Re K) against the closed form
/// [`homogeneous_crossover`] (Morgan & Green, AC Electrokinetics, eq. 3.12); a shell of zero thickness against the homogeneous
/// sphere; a cell (5 um radius, 5 nm membrane eps 8.7) whose first crossover follows the
/// membrane-capacitance law f_c1 = sqrt(2) sigma_c / (2 pi a C_mem), C_mem = eps0 eps_mem / d
/// (an approximation for a thin insulating membrane, so within 5 %).
pub fn check_cm() -> Vec<Check> {
    let case = "Clausius-Mossotti factor, bead (2.55, 0.02 S/m) in water (78, 1e-3 S/m)";
    let (p, c) = (Medium::new(2.55, 0.02), Medium::new(78.0, 0.001));
    let sphere = ShelledSphere::homogeneous(1e-6, p);
    let mut out = vec![];
    let k_low = (p.conductivity - c.conductivity) / (p.conductivity + 2.0 * c.conductivity);
    let k0 = cm_factor(&sphere, c, 1e-6);
    out.push(Check::at_most(
        case,
        "|K - K_low| at 1e-6 Hz, K_low = (sigma_p - sigma_c)/(sigma_p + 2 sigma_c)",
        k0.re,
        k_low,
        "absolute",
        (k0.re - k_low).abs() + k0.im.abs(),
        1e-9,
    ));
    let k_high = (p.permittivity - c.permittivity) / (p.permittivity + 2.0 * c.permittivity);
    let ki = cm_factor(&sphere, c, 1e15);
    out.push(Check::at_most(
        case,
        "|K - K_high| at 1e15 Hz, K_high = (eps_p - eps_c)/(eps_p + 2 eps_c)",
        ki.re,
        k_high,
        "absolute",
        (ki.re - k_high).abs() + ki.im.abs(),
        1e-6,
    ));
    let fc = homogeneous_crossover(p, c).unwrap_or(f64::NAN);
    let found = crossover_frequencies(&sphere, c, 1.0, 1e12);
    let (f1, n) = (found.first().copied().unwrap_or(f64::NAN), found.len());
    out.push(Check::at_most(
        case,
        &format!("crossover frequency [Hz] found by the scan ({n} found) vs the closed form"),
        f1,
        fc,
        "relative error",
        if n == 1 {
            (f1 - fc).abs() / fc
        } else {
            f64::INFINITY
        },
        1e-9,
    ));
    let core = Medium::new(60.0, 0.5);
    let plain = ShelledSphere::homogeneous(5e-6, core);
    let zero = ShelledSphere {
        shells: vec![Shell {
            thickness: 0.0,
            permittivity: 8.7,
            conductivity: 1e-8,
        }],
        ..plain.clone()
    };
    let water = Medium::new(78.0, 0.01);
    let dmax = [0.0, 1e2, 1e4, 1e6, 1e8, 1e10]
        .iter()
        .map(|&f| (cm_factor(&zero, water, f) - cm_factor(&plain, water, f)).abs())
        .fold(0.0, f64::max);
    out.push(Check::at_most(
        "shelled sphere with a shell of zero thickness vs the homogeneous sphere",
        "max |K_shelled - K_homogeneous| over 0, 1e2 ... 1e10 Hz",
        dmax,
        0.0,
        "absolute",
        dmax,
        1e-13,
    ));
    let cell = ShelledSphere {
        shells: vec![Shell {
            thickness: 5e-9,
            ..zero.shells[0].clone()
        }],
        ..plain
    };
    let x = crossover_frequencies(&cell, water, 1e2, 1e10);
    let c_mem = EPS0 * 8.7 / 5e-9;
    let fc1 = 2f64.sqrt() * water.conductivity / (2.0 * std::f64::consts::PI * 5e-6 * c_mem);
    let x0 = x.first().copied().unwrap_or(f64::NAN);
    out.push(Check::at_most(
        "cell: core (60, 0.5 S/m), membrane 5 nm (8.7, 1e-8 S/m), a = 5 um, in (78, 0.01 S/m)",
        &format!(
            "first crossover [Hz] ({} found) vs sqrt(2) sigma_c / (2 pi a C_mem)",
            x.len()
        ),
        x0,
        fc1,
        "relative error",
        if x.len() == 2 {
            (x0 - fc1).abs() / fc1
        } else {
            f64::INFINITY
        },
        0.05,
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cm_validation_case_passes() {
        for c in check_cm() {
            assert!(c.pass, "{c:?}");
        }
    }
}
