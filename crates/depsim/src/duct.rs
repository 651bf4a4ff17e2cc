//! Fully developed laminar flow in a rectangular duct: the inlet profile of a through-flow
//! channel (`[inflow]`, docs/MODEL.md section 1.2).
//!
//! The section is `[0, w0] x [0, w1]`; with half-widths `a <= b` and centred coordinates
//! `-a <= y <= a`, `-b <= z <= b` the axial velocity of a pressure gradient `G = -dp/dx` is the
//! series (White, Viscous Fluid Flow, 3rd ed., eq. 3-48)
//!
//! ```text
//! u(y, z) = 16 a^2 G / (mu pi^3) sum_{i odd} (-1)^((i-1)/2) [1 - cosh(i pi z / 2a) / cosh(i pi b / 2a)] cos(i pi y / 2a) / i^3
//! Q       = 4 b a^3 G / (3 mu) [1 - 192 a / (pi^5 b) sum_{i odd} tanh(i pi b / 2a) / i^5]
//! ```
//!
//! and `mu Laplace u = -G` everywhere in the section. The first part of the velocity series is
//! the Fourier series of the plane Poiseuille parabola `G / (2 mu) (a^2 - y^2)`, summed here in
//! closed form; what is left (the cosh part) falls off as `exp(-i pi (b - |z|) / 2a)`. The same
//! solution written with the roles of the two axes exchanged falls off as
//! `exp(-i pi (a - |y|) / 2b)`; each point takes the form whose terms fall off faster, so a
//! point a cell from a wall needs a few hundred terms for 1e-15 and the centre a handful.
//! The flow-rate series is summed as `sum 1/i^5` in closed form (`(31/32) zeta(5)`) less the
//! exponentially small `sum (1 - tanh) / i^5`.

use std::f64::consts::PI;

/// zeta(5) (Apery-like constant; OEIS A013663).
const ZETA5: f64 = 1.036_927_755_143_37;

/// Terms of the cosh part are summed until their bound is below this fraction of the
/// plane-parabola scale `G a^2 / mu`.
const SERIES_EPS: f64 = 1e-16;

/// The fully developed profile of one rectangular section, scaled to a mean velocity.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DuctProfile {
    /// The section's widths along its two axes (m).
    pub widths: [f64; 2],
    /// The mean velocity over the section (m/s).
    pub mean: f64,
    /// `G / mu` (1/(m s)) of that mean velocity.
    pub g_over_mu: f64,
}

impl DuctProfile {
    /// The profile of the section `[0, w0] x [0, w1]` with mean velocity `mean`.
    pub fn new(widths: [f64; 2], mean: f64) -> DuctProfile {
        let (a, b) = half_widths(widths);
        DuctProfile {
            widths,
            mean,
            g_over_mu: mean / (a * a * mean_factor(a, b)),
        }
    }

    /// The flow rate `mean w0 w1` (m^3/s).
    pub fn flow_rate(&self) -> f64 {
        self.mean * self.widths[0] * self.widths[1]
    }

    /// `Laplace u = -G / mu` (1/(m s)), the same at every point of the section.
    pub fn laplacian(&self) -> f64 {
        -self.g_over_mu
    }

    /// The axial velocity at section coordinates `s` (m, in `[0, w0] x [0, w1]`); 0 on and
    /// outside the section's edges.
    pub fn velocity(&self, s: [f64; 2]) -> f64 {
        let y = [s[0] - 0.5 * self.widths[0], s[1] - 0.5 * self.widths[1]];
        let h = [0.5 * self.widths[0], 0.5 * self.widths[1]];
        if y[0].abs() >= h[0] || y[1].abs() >= h[1] {
            return 0.0;
        }
        // Across axis k (half-width h[k], coordinate y[k]) the parabola, the cosh part along
        // the other axis: its terms fall off with rate pi (h[o] - |y[o]|) / (2 h[k]).
        let rate = |k: usize| PI * (h[1 - k] - y[1 - k].abs()) / (2.0 * h[k]);
        let k = if rate(0) >= rate(1) { 0 } else { 1 };
        self.g_over_mu * series(h[k], h[1 - k], y[k], y[1 - k])
    }
}

/// `(a, b)`, the smaller and the larger half-width.
fn half_widths(widths: [f64; 2]) -> (f64, f64) {
    let (a, b) = (0.5 * widths[0], 0.5 * widths[1]);
    (a.min(b), a.max(b))
}

/// `mean / (G a^2 / mu) = (1/3) [1 - 192 a / (pi^5 b) sum_{i odd} tanh(i pi b / 2a) / i^5]`
/// for `a <= b`.
fn mean_factor(a: f64, b: f64) -> f64 {
    // sum tanh(x_i)/i^5 = (31/32) zeta(5) - sum (1 - tanh(x_i))/i^5, the last exponentially
    // small: 1 - tanh x = 2 e^{-2x} / (1 + e^{-2x}).
    let mut tail = 0.0;
    let mut i = 1.0f64;
    loop {
        let e = (-i * PI * b / a).exp();
        let term = 2.0 * e / (1.0 + e) / i.powi(5);
        tail += term;
        if term < 1e-18 {
            break;
        }
        i += 2.0;
    }
    let s = 31.0 / 32.0 * ZETA5 - tail;
    (1.0 - 192.0 * a / (PI.powi(5) * b) * s) / 3.0
}

/// `u / (G / mu)` at the centred point `(y, z)`, `|y| < a`, `|z| < b`, as the parabola across
/// `a` less the cosh series along `b` (either may be the smaller half-width).
fn series(a: f64, b: f64, y: f64, z: f64) -> f64 {
    let parabola = 0.5 * (a * a - y * y);
    let c = 16.0 * a * a / PI.powi(3);
    let rate = PI * (b - z.abs()) / (2.0 * a);
    let mut sum = 0.0;
    let mut i = 1usize;
    loop {
        let fi = i as f64;
        let x = fi * PI / (2.0 * a);
        // cosh(x z) / cosh(x b) without overflow.
        let ratio =
            ((x * (z.abs() - b)).exp() + (-x * (z.abs() + b)).exp()) / (1.0 + (-2.0 * x * b).exp());
        let sign = if (i / 2).is_multiple_of(2) { 1.0 } else { -1.0 };
        sum += sign * ratio * (x * y).cos() / (fi * fi * fi);
        // The rest is below sum_{j > i} e^{-j rate} / j^3 < e^{-i rate} / (i^3 (1 - e^{-2 rate})).
        let bound = (-fi * rate).exp() / (fi * fi * fi * (1.0 - (-2.0 * rate).exp()).max(1e-300));
        if c * bound < SERIES_EPS * a * a || i > 2_000_000 {
            break;
        }
        i += 2;
    }
    parabola - c * sum
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Composite Gauss-Legendre (5 points) of `f` over the section, `n x n` panels.
    fn integrate(p: &DuctProfile, n: usize) -> f64 {
        let x = [
            -0.906_179_845_938_664,
            -0.538_469_310_105_683,
            0.0,
            0.538_469_310_105_683,
            0.906_179_845_938_664,
        ];
        let w = [
            0.236_926_885_056_189,
            0.478_628_670_499_366,
            0.568_888_888_888_889,
            0.478_628_670_499_366,
            0.236_926_885_056_189,
        ];
        let h = [p.widths[0] / n as f64, p.widths[1] / n as f64];
        let mut s = 0.0;
        for i in 0..n {
            for j in 0..n {
                for (a, wa) in x.iter().zip(&w) {
                    for (b, wb) in x.iter().zip(&w) {
                        let q = [
                            (i as f64 + 0.5 + 0.5 * a) * h[0],
                            (j as f64 + 0.5 + 0.5 * b) * h[1],
                        ];
                        s += 0.25 * wa * wb * h[0] * h[1] * p.velocity(q);
                    }
                }
            }
        }
        s
    }

    /// The flow-rate series equals the integral of the velocity series (quadrature).
    #[test]
    fn the_flow_rate_is_the_integral_of_the_profile() {
        for widths in [[1.0e-3, 1.0e-3], [2.0e-4, 1.0e-4], [1.0e-4, 5.0e-4]] {
            let p = DuctProfile::new(widths, 2.5e-4);
            let q = integrate(&p, 40);
            let rel = (q - p.flow_rate()).abs() / p.flow_rate();
            assert!(
                rel < 1e-8,
                "{widths:?}: {q:e} against {:e}: {rel:e}",
                p.flow_rate()
            );
        }
    }

    /// The square duct's published numbers (Shah & London, Laminar Flow Forced Convection in
    /// Ducts, 1978, table 44; White, Viscous Fluid Flow, section 3-3.3): u_max / u_mean = 2.0962
    /// (4 decimals: one unit of the last place allowed) and the Fanning friction number
    /// f Re = D_h^2 G / (2 mu U) = 14.227 (D_h = the side).
    #[test]
    fn the_square_duct_has_the_published_peak_to_mean_ratio_and_friction() {
        let p = DuctProfile::new([1.0, 1.0], 1.0);
        let r = p.velocity([0.5, 0.5]);
        assert!((r - 2.0962).abs() < 1e-4, "{r}");
        let f_re = p.g_over_mu / 2.0;
        assert!((f_re - 14.227).abs() < 1e-3, "{f_re}");
    }

    /// A wide duct tends to the plane Poiseuille parabola: u = 3/2 U (1 - (y/a)^2) away from the
    /// far side walls, the error falling as a / b.
    #[test]
    fn a_wide_duct_tends_to_the_plane_parabola() {
        let mut last = f64::INFINITY;
        for aspect in [10.0, 100.0, 1000.0] {
            let p = DuctProfile::new([2.0, 2.0 * aspect], 1.0);
            let mut err = 0.0f64;
            for y in [0.05, 0.3, 0.5, 0.9, 1.0, 1.5] {
                let exact = 1.5 * (1.0 - (y - 1.0f64).powi(2));
                err = err.max((p.velocity([y, aspect]) - exact).abs());
            }
            // Mean 1 over the section: the side-wall layers (width ~a) take a fraction ~a/b of
            // the flow, so the centre runs faster than 3/2 by about 0.63 a/b (the 192/pi^5 term).
            assert!(err < 1.2 / aspect, "a/b = 1/{aspect}: {err:e}");
            assert!(err < 0.2 * last, "a/b = 1/{aspect}: {err:e} after {last:e}");
            last = err;
        }
    }

    /// Both forms of the series (the parabola across either axis) agree, the Laplacian is
    /// -G/mu by finite differences, and the velocity vanishes on the edges.
    #[test]
    fn both_series_forms_agree_and_solve_the_poisson_problem() {
        let p = DuctProfile::new([3.0, 2.0], 1.0);
        let (a, b) = (1.0, 1.5);
        for &(y, z) in &[
            (0.1, 0.2),
            (-0.7, 1.2),
            (0.9, -0.3),
            (0.0, 0.0),
            (0.95, 1.45),
        ] {
            // y across the half-width 1 (axis 1), z across 1.5 (axis 0).
            let u1 = series(a, b, y, z);
            let u2 = series(b, a, z, y);
            assert!((u1 - u2).abs() < 1e-13, "({y}, {z}): {u1} against {u2}");
        }
        let h = 1e-3;
        for s in [[1.5, 1.0], [0.4, 0.3], [2.7, 1.6]] {
            let v = |dx: f64, dy: f64| p.velocity([s[0] + dx, s[1] + dy]);
            let lap =
                (v(h, 0.0) + v(-h, 0.0) + v(0.0, h) + v(0.0, -h) - 4.0 * v(0.0, 0.0)) / (h * h);
            let rel = (lap - p.laplacian()).abs() / p.laplacian().abs();
            assert!(rel < 1e-5, "{s:?}: {lap} against {}", p.laplacian());
        }
        for s in [[0.0, 1.0], [3.0, 0.5], [1.0, 0.0], [2.0, 2.0]] {
            assert_eq!(p.velocity(s), 0.0);
        }
        assert!(p.velocity([1e-9, 1.0]) < 1e-8);
    }
}
