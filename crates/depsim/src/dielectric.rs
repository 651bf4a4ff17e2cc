//! The Clausius-Mossotti factor of homogeneous and shelled spheres (paper eq. 10, docs/MODEL.md section 1).
//!
//! Complex permittivity `eps* = eps0 eps_r - j sigma / omega` (omega = 2 pi f, SI units), and
//!
//! ```text
//! K(omega) = (eps_p* - eps_c*) / (eps_p* + 2 eps_c*),     beta = Re K,
//! ```
//!
//! with `eps_p*` the particle's and `eps_c*` the liquid's. K is computed from the complex
//! admittivities `y = j omega eps* = sigma + j omega eps0 eps_r` instead: K and the shell
//! formula below are ratios of quantities of degree one in eps*, so multiplying every eps* by
//! `j omega` changes nothing, and `y` neither overflows as omega -> 0 nor loses digits when
//! `sigma / omega` dwarfs `eps0 eps_r`.
//!
//! Limits (homogeneous sphere):
//! * f -> 0 with a conducting medium (sigma_p + 2 sigma_c > 0): `K -> (sigma_p - sigma_c) /
//!   (sigma_p + 2 sigma_c)`; with both media insulating: `K = (eps_p - eps_c) / (eps_p + 2
//!   eps_c)`, real and the same at every frequency (the paper's case);
//! * f -> infinity: `K -> (eps_p - eps_c) / (eps_p + 2 eps_c)`.
//!
//! `f = 0` (DC) is evaluated as the limit f -> 0, not by putting omega = 0 into a formula that
//! would then read 0/0 for insulating layers (see [`cm_factor`]).
//!
//! Shelled spheres (a cell: membrane over cytoplasm; a bead with a coating) are reduced to one
//! homogeneous sphere of the same outer radius by the standard recursive formula (Irimajiri,
//! Hanai & Inouye 1979; Jones, *Electromechanics of Particles*, 1995, section 3.4): a core (or
//! inner equivalent sphere) of radius `a_in` and complex permittivity `eps_in*` inside a shell
//! of outer radius `a_out` and `eps_shell*` is equivalent to a homogeneous sphere of radius
//! `a_out` with
//!
//! ```text
//! eps_eq* = eps_shell* [ (a_out/a_in)^3 + 2 rho ] / [ (a_out/a_in)^3 - rho ],
//! rho     = (eps_in* - eps_shell*) / (eps_in* + 2 eps_shell*),
//! ```
//!
//! applied from the core outwards, one shell at a time.
//!
//! **Shell order: outermost first.** `ShelledSphere::shells[0]` is the outer surface layer (a
//! cell's membrane), the last entry lies directly on the core; the same order as
//! `[[particles.shells]]` in a scenario file. The core's radius is the particle radius minus
//! the sum of the shell thicknesses.

use crate::scenario::{Fluid, Particle, Shell};
use serde::Serialize;
use std::f64::consts::PI;
use std::ops::{Add, Div, Mul, Neg, Sub};

/// Vacuum permittivity (F/m), CODATA 2018.
pub const EPS0: f64 = 8.854_187_812_8e-12;

/// A complex number: just what the Clausius-Mossotti algebra needs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Complex {
    /// Real part.
    pub re: f64,
    /// Imaginary part.
    pub im: f64,
}

impl Complex {
    /// `re + j im`.
    pub const fn new(re: f64, im: f64) -> Complex {
        Complex { re, im }
    }
    /// `re + j 0`.
    pub const fn real(re: f64) -> Complex {
        Complex { re, im: 0.0 }
    }
    /// |z|.
    pub fn abs(self) -> f64 {
        self.re.hypot(self.im)
    }
}

impl Add for Complex {
    type Output = Complex;
    fn add(self, o: Complex) -> Complex {
        Complex::new(self.re + o.re, self.im + o.im)
    }
}

impl Sub for Complex {
    type Output = Complex;
    fn sub(self, o: Complex) -> Complex {
        Complex::new(self.re - o.re, self.im - o.im)
    }
}

impl Mul for Complex {
    type Output = Complex;
    fn mul(self, o: Complex) -> Complex {
        Complex::new(
            self.re * o.re - self.im * o.im,
            self.re * o.im + self.im * o.re,
        )
    }
}

impl Mul<Complex> for f64 {
    type Output = Complex;
    fn mul(self, z: Complex) -> Complex {
        Complex::new(self * z.re, self * z.im)
    }
}

impl Div for Complex {
    type Output = Complex;
    /// Smith's algorithm: no overflow for large components.
    fn div(self, o: Complex) -> Complex {
        if o.re.abs() >= o.im.abs() {
            let r = o.im / o.re;
            let d = o.re + o.im * r;
            Complex::new((self.re + self.im * r) / d, (self.im - self.re * r) / d)
        } else {
            let r = o.re / o.im;
            let d = o.re * r + o.im;
            Complex::new((self.re * r + self.im) / d, (self.im * r - self.re) / d)
        }
    }
}

impl Neg for Complex {
    type Output = Complex;
    fn neg(self) -> Complex {
        Complex::new(-self.re, -self.im)
    }
}

/// A homogeneous lossy dielectric: relative permittivity and conductivity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Medium {
    /// Relative permittivity eps_r (> 0).
    pub permittivity: f64,
    /// S/m (>= 0).
    pub conductivity: f64,
}

impl Medium {
    /// A medium of relative `permittivity` and `conductivity` (S/m).
    pub const fn new(permittivity: f64, conductivity: f64) -> Medium {
        Medium {
            permittivity,
            conductivity,
        }
    }

    /// The suspending liquid of a scenario.
    pub fn of_fluid(f: &Fluid) -> Medium {
        Medium::new(f.permittivity, f.conductivity)
    }

    /// Complex permittivity `eps* = eps0 eps_r - j sigma / omega` (F/m) at `f > 0` Hz.
    pub fn complex_permittivity(&self, f: f64) -> Complex {
        Complex::new(
            EPS0 * self.permittivity,
            -self.conductivity / (2.0 * PI * f),
        )
    }

    /// Complex admittivity `y = j omega eps* = sigma + j omega eps0 eps_r` (S/m) at `f >= 0` Hz.
    pub fn admittivity(&self, f: f64) -> Complex {
        Complex::new(self.conductivity, 2.0 * PI * f * EPS0 * self.permittivity)
    }
}

/// A sphere of radius `radius` (m): a core of `core` inside `shells`, **outermost first**.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ShelledSphere {
    /// Outer radius (m).
    pub radius: f64,
    /// The core's medium.
    pub core: Medium,
    /// The shells, outermost first.
    pub shells: Vec<Shell>,
}

impl ShelledSphere {
    /// A sphere without shells.
    pub fn homogeneous(radius: f64, m: Medium) -> ShelledSphere {
        ShelledSphere {
            radius,
            core: m,
            shells: Vec::new(),
        }
    }

    /// The particle of a scenario (its permittivity and conductivity are the core's).
    pub fn of_particle(p: &Particle) -> ShelledSphere {
        ShelledSphere {
            radius: p.radius,
            core: Medium::new(p.permittivity, p.conductivity),
            shells: p.shells.clone(),
        }
    }

    /// Checks what the formulas need: radius > 0, permittivities > 0, conductivities >= 0,
    /// thicknesses >= 0 (0 is allowed here and is an exact no-op), their sum < radius.
    pub fn check(&self) -> Result<(), String> {
        let fin = |x: f64| x.is_finite();
        if !(fin(self.radius) && self.radius > 0.0) {
            return Err(format!(
                "radius = {}: must be a finite number > 0 (m)",
                self.radius
            ));
        }
        let layer = |what: String, m: Medium| -> Result<(), String> {
            if !(fin(m.permittivity) && m.permittivity > 0.0) {
                return Err(format!(
                    "{what} permittivity = {}: must be a finite number > 0 (relative)",
                    m.permittivity
                ));
            }
            if !(fin(m.conductivity) && m.conductivity >= 0.0) {
                return Err(format!(
                    "{what} conductivity = {}: must be a finite number >= 0 (S/m)",
                    m.conductivity
                ));
            }
            Ok(())
        };
        layer("core".into(), self.core)?;
        let mut total = 0.0;
        for (i, s) in self.shells.iter().enumerate() {
            layer(
                format!("shell {i}"),
                Medium::new(s.permittivity, s.conductivity),
            )?;
            if !(fin(s.thickness) && s.thickness >= 0.0) {
                return Err(format!(
                    "shell {i} thickness = {}: must be a finite number >= 0 (m)",
                    s.thickness
                ));
            }
            total += s.thickness;
        }
        if total >= self.radius {
            return Err(format!(
                "the shells are {total:e} m thick in all: must be less than the radius {:e} m \
                 (a core must remain)",
                self.radius
            ));
        }
        Ok(())
    }

    /// Layers from the core outwards: (medium, delta = (a_out/a_in)^3 - 1) for each shell.
    fn layers_outwards(&self) -> impl Iterator<Item = (Medium, f64)> + '_ {
        let mut outer = self.radius;
        let radii: Vec<(f64, f64)> = self
            .shells
            .iter()
            .map(|s| {
                let r = (outer, outer - s.thickness);
                outer -= s.thickness;
                r
            })
            .collect();
        self.shells
            .iter()
            .zip(radii)
            .rev()
            .map(|(s, (a_out, a_in))| {
                // a_out^3 - a_in^3 = t (a_out^2 + a_out a_in + a_in^2), no cancellation
                let t = a_out - a_in;
                (
                    Medium::new(s.permittivity, s.conductivity),
                    t * (a_out * a_out + a_out * a_in + a_in * a_in) / a_in.powi(3),
                )
            })
    }

    /// The equivalent homogeneous complex admittivity `sigma + j omega eps0 eps_r` (S/m) at
    /// `f > 0` Hz, by the recursive shell formula.
    pub fn equivalent_admittivity(&self, f: f64) -> Complex {
        let mut y = self.core.admittivity(f);
        for (shell, delta) in self.layers_outwards() {
            y = shell_formula(y, shell.admittivity(f), delta);
        }
        y
    }

    /// The equivalent homogeneous complex permittivity `eps0 eps_r - j sigma/omega` (F/m) at
    /// `f > 0` Hz.
    pub fn equivalent_permittivity(&self, f: f64) -> Complex {
        let y = self.equivalent_admittivity(f);
        let w = 2.0 * PI * f;
        // eps* = y / (j omega)
        Complex::new(y.im / w, -y.re / w)
    }

    /// The equivalent relative permittivity as f -> infinity (conductivities drop out).
    pub fn equivalent_high_frequency_permittivity(&self) -> f64 {
        let mut e = self.core.permittivity;
        for (shell, delta) in self.layers_outwards() {
            e = shell_formula(Complex::real(e), Complex::real(shell.permittivity), delta).re;
        }
        e
    }

    /// The leading term of the equivalent admittivity as f -> 0 (see [`DcAdmittivity`]).
    pub fn equivalent_dc(&self) -> DcAdmittivity {
        let mut y = DcAdmittivity::of(self.core);
        for (shell, delta) in self.layers_outwards() {
            y = y.inside(DcAdmittivity::of(shell), delta);
        }
        y
    }
}

/// `eps_eq = eps_shell [r3 + 2 rho] / [r3 - rho]`, `rho = (eps_in - eps_shell) / (eps_in + 2
/// eps_shell)`, `r3 = (a_out/a_in)^3 = 1 + delta`, evaluated in the equal form
///
/// ```text
/// eps_eq = eps_shell [3 eps_in + delta (eps_in + 2 eps_shell)] / [3 eps_shell + delta (eps_in + 2 eps_shell)]
/// ```
///
/// (multiply through by `eps_in + 2 eps_shell`), which has no cancellation for a thin shell
/// (delta -> 0, rho -> 1 for a membrane on a conductor) and gives `eps_in` at delta = 0.
/// Homogeneous of degree one, so it holds for permittivities and admittivities alike.
fn shell_formula(inner: Complex, shell: Complex, delta: f64) -> Complex {
    let s = inner + 2.0 * shell;
    shell * (3.0 * inner + delta * s) / (3.0 * shell + delta * s)
}

/// The leading term of an admittivity `y(omega) = sigma + j omega eps0 eps_r` as omega -> 0:
/// `y ~ sigma` where `sigma > 0`, else `y ~ j omega eps0 eps_r` (only then is `permittivity`
/// used). Equivalent spheres keep this form: a conducting core inside an insulating shell
/// looks, at DC, like an insulator of permittivity `eps_shell (r3 + 2) / (r3 - 1)` (the
/// shell's rho -> 1; `(3 + delta) / delta` with `delta = r3 - 1`); an insulating core inside a conducting shell like a conductor
/// (rho -> -1/2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DcAdmittivity {
    /// Conductivity (S/m); the leading term where > 0.
    pub conductivity: f64,
    /// Relative permittivity, used only where `conductivity` is 0.
    pub permittivity: f64,
}

impl DcAdmittivity {
    fn of(m: Medium) -> DcAdmittivity {
        DcAdmittivity {
            conductivity: m.conductivity,
            permittivity: m.permittivity,
        }
    }

    /// This sphere inside a shell of `shell`, `delta = (a_out/a_in)^3 - 1`.
    fn inside(self, shell: DcAdmittivity, delta: f64) -> DcAdmittivity {
        if delta == 0.0 {
            return self; // a shell of zero thickness
        }
        let real = |a: f64, b: f64| shell_formula(Complex::real(a), Complex::real(b), delta).re;
        match (self.conductivity > 0.0, shell.conductivity > 0.0) {
            // shell conducting: sigma decides (rho -> -1/2 for an insulating core)
            (_, true) => DcAdmittivity {
                conductivity: real(self.conductivity, shell.conductivity),
                permittivity: f64::NAN,
            },
            // conducting core, insulating shell: rho -> 1
            (true, false) => DcAdmittivity {
                conductivity: 0.0,
                permittivity: shell.permittivity * (3.0 + delta) / delta,
            },
            (false, false) => DcAdmittivity {
                conductivity: 0.0,
                permittivity: real(self.permittivity, shell.permittivity),
            },
        }
    }
}

/// The Clausius-Mossotti factor of a homogeneous sphere of `p` in `c` at `f >= 0` Hz.
pub fn cm_homogeneous(p: Medium, c: Medium, f: f64) -> Complex {
    cm_factor(&ShelledSphere::homogeneous(1.0, p), c, f)
}

/// The Clausius-Mossotti factor `K = (eps_p* - eps_c*) / (eps_p* + 2 eps_c*)` of the sphere `p`
/// (shells reduced to the equivalent homogeneous sphere) in the liquid `c` at `f >= 0` Hz.
///
/// At `f = 0` it is the limit f -> 0: `(sigma_p - sigma_c) / (sigma_p + 2 sigma_c)` when either
/// side conducts at DC (1 for a conductor in an insulator, -1/2 for an insulator in a
/// conductor), `(eps_p - eps_c) / (eps_p + 2 eps_c)` when neither does; always real.
pub fn cm_factor(p: &ShelledSphere, c: Medium, f: f64) -> Complex {
    if f > 0.0 {
        let yp = p.equivalent_admittivity(f);
        let yc = c.admittivity(f);
        return (yp - yc) / (yp + 2.0 * yc);
    }
    let dp = p.equivalent_dc();
    let (sp, sc) = (dp.conductivity, c.conductivity);
    if sp > 0.0 || sc > 0.0 {
        Complex::real((sp - sc) / (sp + 2.0 * sc))
    } else {
        let (ep, ec) = (dp.permittivity, c.permittivity);
        Complex::real((ep - ec) / (ep + 2.0 * ec))
    }
}

/// `beta = Re K` (paper eq. 10) at `f >= 0` Hz.
pub fn beta(p: &ShelledSphere, c: Medium, f: f64) -> f64 {
    cm_factor(p, c, f).re
}

/// K as f -> infinity: `(eps_p - eps_c) / (eps_p + 2 eps_c)` with the equivalent
/// high-frequency permittivity of a shelled sphere.
pub fn high_frequency_limit(p: &ShelledSphere, c: Medium) -> f64 {
    let ep = p.equivalent_high_frequency_permittivity();
    (ep - c.permittivity) / (ep + 2.0 * c.permittivity)
}

/// The closed-form crossover frequency (Hz) of a homogeneous lossy sphere, where Re K = 0.
///
/// With `Delta_e = eps0 (eps_p - eps_c)`, `Sigma_e = eps0 (eps_p + 2 eps_c)`,
/// `Delta_s = sigma_p - sigma_c`, `Sigma_s = sigma_p + 2 sigma_c`,
/// `K = (Delta_e - j Delta_s/omega) / (Sigma_e - j Sigma_s/omega)`, so
/// `Re K = (Delta_e Sigma_e + Delta_s Sigma_s / omega^2) / |Sigma_e - j Sigma_s/omega|^2`,
/// which vanishes at
///
/// ```text
/// f_c = 1/(2 pi eps0) sqrt( (sigma_c - sigma_p)(sigma_p + 2 sigma_c)
///                           / ((eps_p - eps_c)(eps_p + 2 eps_c)) )
/// ```
///
/// (relative permittivities). It exists (`Some`) when the radicand is positive and finite:
/// `sigma_p < sigma_c` with `eps_p > eps_c` (positive DEP at high frequency), or the reverse.
pub fn homogeneous_crossover(p: Medium, c: Medium) -> Option<f64> {
    let num = (c.conductivity - p.conductivity) * (p.conductivity + 2.0 * c.conductivity);
    let den = (p.permittivity - c.permittivity) * (p.permittivity + 2.0 * c.permittivity);
    let q = num / den;
    (q.is_finite() && q > 0.0).then(|| q.sqrt() / (2.0 * PI * EPS0))
}

/// `n >= 2` frequencies from `fmin` to `fmax` (both > 0), evenly spaced in log f, ends exact.
pub fn log_grid(fmin: f64, fmax: f64, n: usize) -> Vec<f64> {
    assert!(
        n >= 2 && fmin > 0.0 && fmax > fmin,
        "log_grid({fmin}, {fmax}, {n})"
    );
    let (a, b) = (fmin.ln(), fmax.ln());
    (0..n)
        .map(|i| match i {
            0 => fmin,
            _ if i == n - 1 => fmax,
            _ => (a + (b - a) * i as f64 / (n - 1) as f64).exp(),
        })
        .collect()
}

/// Points per decade of the scan that brackets the crossovers.
const SCAN_PER_DECADE: f64 = 200.0;

/// The crossover frequencies (Hz) in `[fmin, fmax]`, increasing: the zeros of Re K where it
/// changes sign, bracketed on a log grid of 200 points per decade and refined by bisection in
/// ln f to a relative width of 1e-13. Zeros closer together than the grid spacing (a double
/// root, a touch without a sign change) are not reported; a K that is 0 everywhere (identical
/// media) has none.
pub fn crossover_frequencies(p: &ShelledSphere, c: Medium, fmin: f64, fmax: f64) -> Vec<f64> {
    let n = (((fmax / fmin).log10() * SCAN_PER_DECADE).ceil() as usize).max(2) + 1;
    let fs = log_grid(fmin, fmax, n);
    let b: Vec<f64> = fs.iter().map(|&f| beta(p, c, f)).collect();
    let mut out = Vec::new();
    for i in 0..n - 1 {
        if b[i] == 0.0 {
            let prev = b[..i].iter().rev().find(|v| **v != 0.0);
            let next = b[i + 1..].iter().find(|v| **v != 0.0);
            if let (Some(u), Some(v)) = (prev, next) {
                if u.signum() != v.signum() && b[i - 1] != 0.0 {
                    out.push(fs[i]);
                }
            }
            continue;
        }
        if b[i + 1] != 0.0 && b[i].signum() != b[i + 1].signum() {
            let (mut lo, mut hi) = (fs[i].ln(), fs[i + 1].ln());
            let s_lo = b[i].signum();
            for _ in 0..200 {
                let mid = 0.5 * (lo + hi);
                if hi - lo < 1e-13 * mid.abs().max(1.0) {
                    break;
                }
                let v = beta(p, c, mid.exp());
                if v == 0.0 {
                    lo = mid;
                    hi = mid;
                    break;
                }
                if v.signum() == s_lo {
                    lo = mid;
                } else {
                    hi = mid;
                }
            }
            out.push((0.5 * (lo + hi)).exp());
        }
    }
    out
}

/// Highest frequency a spectrum reaches (Hz): beyond it the quasi-static model (sphere much
/// smaller than the wavelength) has long stopped holding for any particle depsim can mesh.
pub const MAX_SPECTRUM_FREQUENCY: f64 = 1e15;

/// Most frequencies in one spectrum.
pub const MAX_SPECTRUM_POINTS: usize = 100_000;

/// The Clausius-Mossotti spectrum of a sphere in a medium (what `depsim cm` reports): K(f)
/// on a log grid, its limits and its crossover frequencies.
#[derive(Debug, Clone)]
pub struct Spectrum {
    /// The frequencies (Hz), log-spaced from `fmin` to `fmax`.
    pub freqs: Vec<f64>,
    /// K at each frequency.
    pub k: Vec<Complex>,
    /// Re K at f -> 0.
    pub dc: f64,
    /// K at f -> infinity.
    pub high: f64,
    /// The frequencies (Hz) in `fmin..=fmax` where Re K changes sign.
    pub crossovers: Vec<f64>,
    /// The closed-form crossover of a homogeneous sphere, where it lies in the range.
    pub closed_form: Option<f64>,
}

impl Spectrum {
    /// The checks of [`Spectrum::compute`] on the range alone: `fmin` and `fmax` finite and
    /// positive, `fmin < fmax <= MAX_SPECTRUM_FREQUENCY`, `2 <= points <= MAX_SPECTRUM_POINTS`.
    pub fn check_range(fmin: f64, fmax: f64, points: usize, flag: &str) -> Result<(), String> {
        for (name, v) in [("fmin", fmin), ("fmax", fmax)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "{flag}{name} {v}: must be a finite number > 0 (Hz)"
                ));
            }
        }
        if fmax <= fmin || fmax > MAX_SPECTRUM_FREQUENCY {
            return Err(format!(
                "{flag}fmin {fmin:e} {flag}fmax {fmax:e}: need 0 < fmin < fmax <= \
                 {MAX_SPECTRUM_FREQUENCY:e} Hz"
            ));
        }
        if !(2..=MAX_SPECTRUM_POINTS).contains(&points) {
            return Err(format!(
                "{flag}points {points}: must be in 2..={MAX_SPECTRUM_POINTS}"
            ));
        }
        Ok(())
    }

    /// K(f) of `sphere` in `medium` at `points` frequencies from `fmin` to `fmax` (Hz). Both
    /// are checked, and so are the sphere and the medium; `flag` is put before the names
    /// `fmin`, `fmax` and `points` in the messages (`"--"` on the command line).
    pub fn compute(
        sphere: &ShelledSphere,
        medium: Medium,
        fmin: f64,
        fmax: f64,
        points: usize,
        flag: &str,
    ) -> Result<Spectrum, String> {
        Spectrum::check_range(fmin, fmax, points, flag)?;
        sphere.check()?;
        ShelledSphere::homogeneous(1.0, medium)
            .check()
            .map_err(|e| e.replace("core", "medium"))?;
        let freqs = log_grid(fmin, fmax, points);
        let k = freqs
            .iter()
            .map(|&f| cm_factor(sphere, medium, f))
            .collect();
        let closed_form = if sphere.shells.is_empty() {
            homogeneous_crossover(sphere.core, medium).filter(|f| (fmin..=fmax).contains(f))
        } else {
            None
        };
        Ok(Spectrum {
            freqs,
            k,
            dc: cm_factor(sphere, medium, 0.0).re,
            high: high_frequency_limit(sphere, medium),
            crossovers: crossover_frequencies(sphere, medium, fmin, fmax),
            closed_form,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs().max(1e-300)
    }

    /// A polystyrene-like bead in a dilute electrolyte: pDEP at low frequency (surface
    /// conductance makes the bead the better conductor), nDEP at high frequency.
    const BEAD: Medium = Medium::new(2.55, 0.02);
    const WATER: Medium = Medium::new(78.0, 0.001);

    fn cell() -> (ShelledSphere, Medium) {
        (
            ShelledSphere {
                radius: 5e-6,
                core: Medium::new(60.0, 0.5),
                shells: vec![Shell {
                    thickness: 5e-9,
                    permittivity: 8.7,
                    conductivity: 1e-8,
                }],
            },
            Medium::new(78.0, 0.01),
        )
    }

    #[test]
    fn complex_division_inverts_multiplication() {
        let a = Complex::new(1.5, -2.0);
        let b = Complex::new(-0.3, 4.0);
        let q = (a * b) / b;
        assert!((q - a).abs() < 1e-14);
        let q = (a * b) / a;
        assert!((q - b).abs() < 1e-14);
        let q = a / Complex::new(1e-3, 1e200);
        assert!(q.re.is_finite() && q.im.is_finite());
    }

    #[test]
    fn low_frequency_limit_is_the_conductivity_formula() {
        for (p, c) in [
            (BEAD, WATER),
            (Medium::new(60.0, 0.5), Medium::new(78.0, 0.01)),
            (Medium::new(2.5, 0.0), Medium::new(78.0, 0.01)),
            (Medium::new(2.5, 1e-3), Medium::new(1.0, 0.0)),
        ] {
            let exact = (p.conductivity - c.conductivity) / (p.conductivity + 2.0 * c.conductivity);
            let k0 = cm_homogeneous(p, c, 0.0);
            assert_eq!(k0.im, 0.0);
            assert!((k0.re - exact).abs() < 1e-15, "{p:?} {c:?}: {k0:?}");
            let k = cm_homogeneous(p, c, 1e-3);
            assert!((k.re - exact).abs() < 1e-9, "{p:?} {c:?}: {k:?} vs {exact}");
            assert!(k.im.abs() < 1e-9);
        }
        // an insulator in a conductor and a conductor in an insulator
        assert_eq!(
            cm_homogeneous(Medium::new(2.5, 0.0), Medium::new(78.0, 0.01), 0.0).re,
            -0.5
        );
        assert_eq!(
            cm_homogeneous(Medium::new(2.5, 1e-3), Medium::new(1.0, 0.0), 0.0).re,
            1.0
        );
    }

    #[test]
    fn high_frequency_limit_is_the_permittivity_formula() {
        for (p, c) in [
            (BEAD, WATER),
            (Medium::new(60.0, 0.5), Medium::new(78.0, 0.01)),
        ] {
            let exact = (p.permittivity - c.permittivity) / (p.permittivity + 2.0 * c.permittivity);
            let k = cm_homogeneous(p, c, 1e16);
            assert!((k.re - exact).abs() < 1e-9, "{k:?} vs {exact}");
            assert!(k.im.abs() < 1e-6);
            let s = ShelledSphere::homogeneous(1e-6, p);
            assert!((high_frequency_limit(&s, c) - exact).abs() < 1e-15);
        }
    }

    #[test]
    fn non_conducting_media_give_the_real_constant_dc_factor() {
        // the paper's particles: eps_p = 1.2 and 0.2 in eps_c = 1, no conductivity
        for ep in [1.2, 0.2, 1.5, 4.0] {
            let (p, c) = (Medium::new(ep, 0.0), Medium::new(1.0, 0.0));
            let exact = (ep - 1.0) / (ep + 2.0);
            for f in [0.0, 1e-3, 1.0, 1e3, 1e6, 1e9, 1e12] {
                let k = cm_homogeneous(p, c, f);
                assert!((k.re - exact).abs() < 1e-15, "f = {f}: {k:?} vs {exact}");
                assert_eq!(k.im, 0.0, "f = {f}");
            }
            assert!(
                crossover_frequencies(&ShelledSphere::homogeneous(1e-6, p), c, 1.0, 1e12)
                    .is_empty()
            );
        }
    }

    #[test]
    fn complex_permittivity_and_admittivity_agree() {
        let m = Medium::new(78.0, 0.01);
        let f = 1e5;
        let e = m.complex_permittivity(f);
        assert!(rel(e.re, 78.0 * EPS0) < 1e-15);
        assert!(rel(e.im, -0.01 / (2.0 * PI * f)) < 1e-15);
        let s = ShelledSphere::homogeneous(1e-6, m);
        let e2 = s.equivalent_permittivity(f);
        assert!(rel(e2.re, e.re) < 1e-14 && rel(e2.im, e.im) < 1e-14);
        // K from eps* directly, as eq. 10 writes it
        let (p, c) = (BEAD, WATER);
        let (ep, ec) = (p.complex_permittivity(f), c.complex_permittivity(f));
        let k = (ep - ec) / (ep + 2.0 * ec);
        let k2 = cm_homogeneous(p, c, f);
        assert!((k - k2).abs() < 1e-14);
    }

    #[test]
    fn homogeneous_crossover_matches_the_closed_form() {
        for (p, c) in [
            (BEAD, WATER),
            (Medium::new(10.0, 1e-4), Medium::new(2.0, 1e-3)),
            (Medium::new(60.0, 0.5), Medium::new(78.0, 0.01)),
        ] {
            let fc = homogeneous_crossover(p, c).expect("a crossover exists");
            let found = crossover_frequencies(&ShelledSphere::homogeneous(1e-6, p), c, 1.0, 1e12);
            assert_eq!(found.len(), 1, "{found:?}");
            assert!(rel(found[0], fc) < 1e-10, "{} vs {fc}", found[0]);
            // and Re K really vanishes there, changing sign
            assert!(cm_homogeneous(p, c, fc).re.abs() < 1e-12);
            let below = cm_homogeneous(p, c, 0.9 * fc).re;
            let above = cm_homogeneous(p, c, 1.1 * fc).re;
            assert!(below * above < 0.0);
        }
        // none where the conductivity and permittivity contrasts agree in sign
        assert!(homogeneous_crossover(Medium::new(2.5, 0.0), Medium::new(78.0, 0.01)).is_none());
        assert!(homogeneous_crossover(Medium::new(80.0, 1.0), Medium::new(78.0, 0.01)).is_none());
        assert!(homogeneous_crossover(Medium::new(1.2, 0.0), Medium::new(1.0, 0.0)).is_none());
    }

    #[test]
    fn zero_thickness_shell_equals_the_homogeneous_sphere() {
        let core = Medium::new(60.0, 0.5);
        let c = Medium::new(78.0, 0.01);
        let plain = ShelledSphere::homogeneous(5e-6, core);
        for shell in [
            Shell {
                thickness: 0.0,
                permittivity: 8.7,
                conductivity: 1e-8,
            },
            Shell {
                thickness: 0.0,
                permittivity: 3.0,
                conductivity: 0.0,
            },
        ] {
            let s = ShelledSphere {
                shells: vec![shell.clone()],
                ..plain.clone()
            };
            for f in [0.0, 1e2, 1e4, 1e6, 1e8, 1e10] {
                let (a, b) = (cm_factor(&s, c, f), cm_factor(&plain, c, f));
                assert!((a - b).abs() < 1e-13, "f = {f}: {a:?} vs {b:?}");
            }
            // a vanishingly thin shell tends to the same values (the membrane effect scales
            // with its thickness: 1e-14 of the radius moves K by ~1e-8)
            let thin = ShelledSphere {
                shells: vec![Shell {
                    thickness: 5e-6 * 1e-14,
                    ..shell
                }],
                ..plain.clone()
            };
            for f in [1e2, 1e6, 1e10] {
                let (a, b) = (cm_factor(&thin, c, f), cm_factor(&plain, c, f));
                assert!((a - b).abs() < 1e-6, "f = {f}: {a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn shell_of_core_material_equals_the_homogeneous_sphere() {
        let c = Medium::new(78.0, 0.01);
        for core in [Medium::new(60.0, 0.5), Medium::new(2.5, 0.0)] {
            let plain = ShelledSphere::homogeneous(5e-6, core);
            let s = ShelledSphere {
                shells: vec![
                    Shell {
                        thickness: 1e-6,
                        permittivity: core.permittivity,
                        conductivity: core.conductivity,
                    };
                    3
                ],
                ..plain.clone()
            };
            for f in [0.0, 1e2, 1e4, 1e6, 1e8, 1e10] {
                let (a, b) = (cm_factor(&s, c, f), cm_factor(&plain, c, f));
                assert!((a - b).abs() < 1e-13, "f = {f}: {a:?} vs {b:?}");
            }
        }
    }

    #[test]
    fn split_shell_equals_the_whole_shell() {
        // two adjacent shells of one material act as one shell of their summed thickness
        let (mut cell, c) = cell();
        cell.shells.push(Shell {
            thickness: 0.5e-6,
            permittivity: 30.0,
            conductivity: 0.1,
        });
        let mut split = cell.clone();
        split.shells[1].thickness = 0.2e-6;
        split.shells.insert(
            2,
            Shell {
                thickness: 0.3e-6,
                ..split.shells[1].clone()
            },
        );
        for f in [0.0, 1e2, 1e4, 1e6, 1e8, 1e10] {
            let (a, b) = (cm_factor(&cell, c, f), cm_factor(&split, c, f));
            assert!((a - b).abs() < 1e-12, "f = {f}: {a:?} vs {b:?}");
        }
        // the order matters: outermost first
        let mut swapped = cell.clone();
        swapped.shells.swap(0, 1);
        assert!((cm_factor(&swapped, c, 1e5) - cm_factor(&cell, c, 1e5)).abs() > 1e-2);
    }

    #[test]
    fn cell_has_two_crossovers_and_the_membrane_capacitance_law() {
        let (cell, c) = cell();
        let x = crossover_frequencies(&cell, c, 1e2, 1e10);
        assert_eq!(x.len(), 2, "{x:?}");
        assert!((1e4..1e5).contains(&x[0]), "first crossover {} Hz", x[0]);
        assert!((1e7..1e9).contains(&x[1]), "second crossover {} Hz", x[1]);
        // f_c1 ~ sqrt(2) sigma_m / (2 pi a C_mem), C_mem = eps0 eps_mem / d
        let c_mem = EPS0 * 8.7 / 5e-9;
        let fc1 = 2f64.sqrt() * c.conductivity / (2.0 * PI * 5e-6 * c_mem);
        assert!(rel(x[0], fc1) < 0.05, "{} vs {fc1}", x[0]);
        // above the membrane's relaxation the membrane is transparent: the second crossover
        // tends to the homogeneous cytoplasm's
        let fc2 = homogeneous_crossover(cell.core, c).unwrap();
        assert!(rel(x[1], fc2) < 0.05, "{} vs {fc2}", x[1]);
        // nDEP below f_c1, pDEP between, nDEP above f_c2
        assert!(beta(&cell, c, 1e3) < 0.0);
        assert!(beta(&cell, c, 1e6) > 0.0);
        assert!(beta(&cell, c, 1e10) < 0.0);
        // limits: the insulating-ish membrane makes the cell an insulator at DC
        let k0 = cm_factor(&cell, c, 0.0).re;
        let dc = cell.equivalent_dc();
        let exact = (dc.conductivity - 0.01) / (dc.conductivity + 0.02);
        assert!((k0 - exact).abs() < 1e-15);
        assert!((k0 + 0.5).abs() < 1e-3, "{k0}");
        assert!((cm_factor(&cell, c, 1e-2).re - k0).abs() < 1e-6);
        let kinf = high_frequency_limit(&cell, c);
        assert!((cm_factor(&cell, c, 1e16).re - kinf).abs() < 1e-8);
    }

    #[test]
    fn dc_limit_of_insulating_layers_is_continuous() {
        let c = Medium::new(78.0, 0.01);
        // an insulating shell around a conductor, in a conductor: K(0) = -1/2
        let s = ShelledSphere {
            radius: 5e-6,
            core: Medium::new(60.0, 0.5),
            shells: vec![Shell {
                thickness: 5e-9,
                permittivity: 8.7,
                conductivity: 0.0,
            }],
        };
        assert_eq!(cm_factor(&s, c, 0.0).re, -0.5);
        assert!((cm_factor(&s, c, 1e-3).re + 0.5).abs() < 1e-9);
        // everything insulating: the real permittivity formula of the equivalent sphere
        let ins = Medium::new(78.0, 0.0);
        let s2 = ShelledSphere {
            core: Medium::new(60.0, 0.0),
            ..s.clone()
        };
        for f in [0.0, 1.0, 1e6] {
            let k = cm_factor(&s2, ins, f);
            let ep = s2.equivalent_high_frequency_permittivity();
            assert!((k.re - (ep - 78.0) / (ep + 156.0)).abs() < 1e-14, "{k:?}");
        }
        // a conducting core behind an insulating shell in an insulating liquid: the DC
        // equivalent permittivity eps_s (r3 + 2)/(r3 - 1) (a perfect conductor inside)
        let s3 = ShelledSphere {
            core: Medium::new(60.0, 0.5),
            ..s.clone()
        };
        let k0 = cm_factor(&s3, ins, 0.0).re;
        let k_small = cm_factor(&s3, ins, 1e-6).re;
        assert!((k0 - k_small).abs() < 1e-9, "{k0} vs {k_small}");
    }

    #[test]
    fn check_refuses_impossible_spheres() {
        let (cell, _) = cell();
        assert!(cell.check().is_ok());
        let mut bad = cell.clone();
        bad.shells[0].thickness = 5e-6;
        assert!(bad.check().unwrap_err().contains("less than the radius"));
        let mut bad = cell.clone();
        bad.core.permittivity = 0.0;
        assert!(bad.check().is_err());
        let mut bad = cell;
        bad.shells[0].conductivity = -1.0;
        assert!(bad.check().is_err());
    }

    #[test]
    fn log_grid_has_exact_ends_and_even_log_spacing() {
        let g = log_grid(1e2, 1e10, 9);
        assert_eq!(g[0], 1e2);
        assert_eq!(g[8], 1e10);
        for (i, f) in g.iter().enumerate() {
            assert!(rel(*f, 10f64.powi(2 + i as i32)) < 1e-12);
        }
    }

    #[test]
    fn spectrum_checks_its_range_and_media() {
        let bead = ShelledSphere::homogeneous(1e-5, Medium::new(2.5, 1e-2));
        let water = Medium::new(78.0, 1e-3);
        let err = |r: Result<Spectrum, String>| r.expect_err("refused");
        assert!(err(Spectrum::compute(&bead, water, 1e6, 1e3, 10, "--"))
            .starts_with("--fmin 1e6 --fmax 1e3: need 0 < fmin < fmax"));
        assert!(err(Spectrum::compute(&bead, water, 1e3, 1e6, 1, "")).starts_with("points 1:"));
        assert!(err(Spectrum::compute(&bead, water, -1.0, 1e6, 10, "")).starts_with("fmin -1:"));
        let dry = Medium::new(0.0, 0.0);
        assert!(err(Spectrum::compute(&bead, dry, 1e3, 1e6, 10, ""))
            .starts_with("medium permittivity = 0"));
        // The bisected crossover is the closed form's; K at the ends of the grid is cm_factor.
        let s = Spectrum::compute(&bead, water, 1e3, 1e9, 61, "").expect("valid");
        let fc = homogeneous_crossover(bead.core, water).expect("a crossover");
        assert_eq!(s.crossovers.len(), 1);
        assert!(rel(s.crossovers[0], fc) < 1e-9);
        assert_eq!(s.closed_form, Some(fc));
        assert_eq!(s.k[60], cm_factor(&bead, water, 1e9));
        assert_eq!(s.freqs.len(), 61);
    }
}
