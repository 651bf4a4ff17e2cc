//! Preconditioned MINRES for symmetric (possibly indefinite) systems with a symmetric positive
//! definite preconditioner: Paige & Saunders (SIAM J. Numer. Anal. 12, 1975), in the form of
//! their reference implementation `minres.m` (Choi, Paige & Saunders), which minimises
//! `||b - A x||_{M^{-1}}` over the Krylov space of `M^{-1} A`. Used for the saddle-point
//! system of the generalised Stokes problem ([`crate::stokes`]), where CG does not apply.
//!
//! Written here rather than taken from a crate: no maintained Rust crate offers preconditioned
//! MINRES over a user-supplied operator and preconditioner without allocating per iteration.

use super::cg::{LinOp, Preconditioner};
use super::{dot, map_mut, zip2_mut};

/// What a solve did.
#[derive(Clone, Copy, Debug)]
pub struct MinresInfo {
    /// Iterations done.
    pub iterations: usize,
    /// `||b - A x||_{M^{-1}} / ||b||_{M^{-1}}` from the recurrence (not recomputed).
    pub residual: f64,
    /// The same for the initial guess.
    pub initial_residual: f64,
}

/// Why a solve failed.
#[derive(Clone, Debug, PartialEq)]
pub enum MinresError {
    /// `max_iter` reached; the residual is relative, as in [`MinresInfo::residual`].
    NoConvergence {
        /// Iterations done.
        iterations: usize,
        /// The last relative residual, as in [`MinresInfo::residual`].
        residual: f64,
    },
    /// NaN or infinity at the given iteration (0 = in the input).
    NotFinite {
        /// The iteration (0 = in the input).
        iteration: usize,
    },
    /// `r . M^{-1} r < 0`: the preconditioner is not positive definite.
    IndefinitePreconditioner {
        /// The iteration at which it was found.
        iteration: usize,
    },
}

impl std::fmt::Display for MinresError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            MinresError::NoConvergence {
                iterations,
                residual,
            } => write!(
                f,
                "MINRES did not converge in {iterations} iterations (relative residual {residual:.3e})"
            ),
            MinresError::NotFinite { iteration } => {
                write!(f, "MINRES produced a non-finite value at iteration {iteration}")
            }
            MinresError::IndefinitePreconditioner { iteration } => write!(
                f,
                "MINRES at iteration {iteration}: the preconditioner is not positive definite"
            ),
        }
    }
}

impl std::error::Error for MinresError {}

/// Work vectors of [`minres`], allocated once per size.
pub struct MinresWorkspace {
    r1: Vec<f64>,
    r2: Vec<f64>,
    y: Vec<f64>,
    v: Vec<f64>,
    w: Vec<f64>,
    w1: Vec<f64>,
    w2: Vec<f64>,
}

impl MinresWorkspace {
    /// A workspace for `n` unknowns.
    pub fn new(n: usize) -> Self {
        let z = || vec![0.0; n];
        MinresWorkspace {
            r1: z(),
            r2: z(),
            y: z(),
            v: z(),
            w: z(),
            w1: z(),
            w2: z(),
        }
    }

    /// Sized for `n` unknowns, keeping the capacity it has (no allocation once it held
    /// that many).
    pub fn resize(&mut self, n: usize) {
        for v in [
            &mut self.r1,
            &mut self.r2,
            &mut self.y,
            &mut self.v,
            &mut self.w,
            &mut self.w1,
            &mut self.w2,
        ] {
            v.resize(n, 0.0);
        }
    }
}

impl Default for MinresWorkspace {
    fn default() -> Self {
        MinresWorkspace::new(0)
    }
}

/// Stopping rule and iteration limit of [`minres`].
#[derive(Clone, Copy, Debug)]
pub struct MinresParams {
    /// Relative tolerance, of `||b||_{M^{-1}}`.
    pub rtol: f64,
    /// Absolute tolerance of `||b - A x||_{M^{-1}}`.
    pub atol: f64,
    /// Most iterations.
    pub max_iter: usize,
}

/// Solves `A x = b`, `x` holding the initial guess. Stops when the preconditioned residual
/// `||b - A x||_{M^{-1}}` is at most `max(rtol * ||b||_{M^{-1}}, atol)` (so the criterion
/// does not depend on the initial guess). `b = 0` gives `x = 0`.
pub fn minres(
    a: &dyn LinOp,
    m: &mut dyn Preconditioner,
    b: &[f64],
    x: &mut [f64],
    params: &MinresParams,
    ws: &mut MinresWorkspace,
) -> Result<MinresInfo, MinresError> {
    let MinresParams {
        rtol,
        atol,
        max_iter,
    } = *params;
    let n = a.nrows();
    assert!(
        b.len() == n && x.len() == n && ws.r1.len() == n,
        "minres: sizes"
    );
    let MinresWorkspace {
        r1,
        r2,
        y,
        v,
        w,
        w1,
        w2,
    } = ws;
    // ||b||_{M^{-1}}, the yardstick.
    m.apply(b, y);
    let bnorm2 = dot(b, y);
    if !bnorm2.is_finite() {
        return Err(MinresError::NotFinite { iteration: 0 });
    }
    if bnorm2 < 0.0 {
        return Err(MinresError::IndefinitePreconditioner { iteration: 0 });
    }
    if bnorm2 == 0.0 {
        x.fill(0.0);
        return Ok(MinresInfo {
            iterations: 0,
            residual: 0.0,
            initial_residual: 0.0,
        });
    }
    let bnorm = bnorm2.sqrt();
    let tol = (rtol * bnorm).max(atol);
    a.apply(x, r1);
    zip2_mut(r1, r2, |i, r, s| {
        *r = b[i] - *r;
        *s = *r;
    });
    m.apply(r1, y);
    let beta1_2 = dot(r1, y);
    if !beta1_2.is_finite() {
        return Err(MinresError::NotFinite { iteration: 0 });
    }
    if beta1_2 < 0.0 {
        return Err(MinresError::IndefinitePreconditioner { iteration: 0 });
    }
    let beta1 = beta1_2.sqrt();
    let initial_residual = beta1 / bnorm;
    if beta1 <= tol {
        return Ok(MinresInfo {
            iterations: 0,
            residual: initial_residual,
            initial_residual,
        });
    }
    w.fill(0.0);
    w2.fill(0.0);
    let (mut oldb, mut beta, mut dbar, mut epsln, mut phibar) = (0.0, beta1, 0.0, 0.0, beta1);
    let (mut cs, mut sn) = (-1.0f64, 0.0f64);
    for itn in 1..=max_iter {
        let s = 1.0 / beta;
        map_mut(v, |i, vi| *vi = s * y[i]);
        a.apply(v, y);
        if itn >= 2 {
            let c = beta / oldb;
            map_mut(y, |i, yi| *yi -= c * r1[i]);
        }
        let alfa = dot(v, y);
        let c = alfa / beta;
        map_mut(y, |i, yi| *yi -= c * r2[i]);
        // r1 <- r2, r2 <- y; y is overwritten by M^{-1} r2 below.
        std::mem::swap(r1, r2);
        std::mem::swap(r2, y);
        m.apply(r2, y);
        oldb = beta;
        let b2 = dot(r2, y);
        if !b2.is_finite() {
            return Err(MinresError::NotFinite { iteration: itn });
        }
        if b2 < 0.0 {
            return Err(MinresError::IndefinitePreconditioner { iteration: itn });
        }
        beta = b2.sqrt();
        let oldeps = epsln;
        let delta = cs * dbar + sn * alfa;
        let gbar = sn * dbar - cs * alfa;
        epsln = sn * beta;
        dbar = -cs * beta;
        let gamma = gbar.hypot(beta).max(f64::EPSILON);
        cs = gbar / gamma;
        sn = beta / gamma;
        let phi = cs * phibar;
        phibar *= sn;
        let denom = 1.0 / gamma;
        // w1 <- w2 <- w <- (v - oldeps w1 - delta w2) / gamma; x += phi w.
        std::mem::swap(w1, w2);
        std::mem::swap(w2, w);
        {
            let (w1, w2, v) = (&*w1, &*w2, &*v);
            zip2_mut(w, x, |i, wi, xi| {
                *wi = (v[i] - oldeps * w1[i] - delta * w2[i]) * denom;
                *xi += phi * *wi;
            });
        }
        if !phibar.is_finite() {
            return Err(MinresError::NotFinite { iteration: itn });
        }
        if phibar <= tol || beta == 0.0 {
            return Ok(MinresInfo {
                iterations: itn,
                residual: phibar / bnorm,
                initial_residual,
            });
        }
    }
    Err(MinresError::NoConvergence {
        iterations: max_iter,
        residual: phibar / bnorm,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::cg::{Identity, Jacobi};
    use crate::linalg::csr::Csr;

    fn prm(rtol: f64, max_iter: usize) -> MinresParams {
        MinresParams {
            rtol,
            atol: 0.0,
            max_iter,
        }
    }

    /// A saddle-point matrix [[A, B^T], [B, 0]] with A the 1D Laplacian plus mass (n x n)
    /// and B a discrete difference (m x n), as a dense row-major array and as CSR.
    fn saddle(n: usize, m: usize) -> (Vec<f64>, Csr) {
        let t = n + m;
        let mut d = vec![0.0; t * t];
        for i in 0..n {
            d[i * t + i] = 3.0;
            if i > 0 {
                d[i * t + i - 1] = -1.0;
            }
            if i + 1 < n {
                d[i * t + i + 1] = -1.0;
            }
        }
        for k in 0..m {
            let (j0, j1) = (2 * k, 2 * k + 1);
            for (j, v) in [(j0, 1.0), (j1, -0.5)] {
                d[(n + k) * t + j] = v;
                d[j * t + n + k] = v;
            }
        }
        let mut row_ptr = vec![0];
        let mut col_idx = vec![];
        let mut vals = vec![];
        for i in 0..t {
            for j in 0..t {
                if d[i * t + j] != 0.0 {
                    col_idx.push(j as u32);
                    vals.push(d[i * t + j]);
                }
            }
            row_ptr.push(col_idx.len());
        }
        (
            d,
            Csr {
                nrows: t,
                ncols: t,
                row_ptr,
                col_idx,
                vals,
            },
        )
    }

    /// Gaussian elimination with partial pivoting (the independent reference).
    fn dense_solve(mut a: Vec<f64>, mut b: Vec<f64>) -> Vec<f64> {
        let n = b.len();
        for k in 0..n {
            let p = (k..n)
                .max_by(|&i, &j| a[i * n + k].abs().total_cmp(&a[j * n + k].abs()))
                .unwrap();
            for j in 0..n {
                a.swap(k * n + j, p * n + j);
            }
            b.swap(k, p);
            for i in k + 1..n {
                let f = a[i * n + k] / a[k * n + k];
                for j in k..n {
                    a[i * n + j] -= f * a[k * n + j];
                }
                b[i] -= f * b[k];
            }
        }
        let mut x = vec![0.0; n];
        for k in (0..n).rev() {
            let s: f64 = (k + 1..n).map(|j| a[k * n + j] * x[j]).sum();
            x[k] = (b[k] - s) / a[k * n + k];
        }
        x
    }

    /// `z = r` on the first block, `z = r / 2` on the second (SPD, not the identity).
    struct TwoBlock(usize);
    impl Preconditioner for TwoBlock {
        fn apply(&mut self, r: &[f64], z: &mut [f64]) {
            for (i, (zi, ri)) in z.iter_mut().zip(r).enumerate() {
                *zi = if i < self.0 { *ri / 3.0 } else { 2.0 * *ri };
            }
        }
    }

    #[test]
    fn minres_solves_an_indefinite_saddle_point_system() {
        let (n, m) = (40, 15);
        let (d, a) = saddle(n, m);
        let b: Vec<f64> = (0..n + m).map(|i| ((i * 7 % 11) as f64) - 5.0).collect();
        let exact = dense_solve(d, b.clone());
        for pre in 0..2 {
            let mut x = vec![0.0; n + m];
            let mut ws = MinresWorkspace::new(n + m);
            let info = if pre == 0 {
                minres(&a, &mut Identity, &b, &mut x, &prm(1e-12, 500), &mut ws)
            } else {
                minres(&a, &mut TwoBlock(n), &b, &mut x, &prm(1e-12, 500), &mut ws)
            }
            .unwrap();
            let err = x
                .iter()
                .zip(&exact)
                .map(|(p, q)| (p - q).abs())
                .fold(0.0, f64::max);
            let scale = exact.iter().map(|v| v.abs()).fold(0.0, f64::max);
            assert!(err <= 1e-9 * scale, "pre {pre}: error {err:e}, {info:?}");
            // Exact arithmetic: at most n + m iterations.
            assert!(info.iterations <= n + m, "{info:?}");
        }
    }

    #[test]
    fn minres_on_spd_matches_the_exact_solution_and_reports_a_warm_start() {
        let (n, m) = (30, 0);
        let (d, a) = saddle(n, m);
        let b: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
        let exact = dense_solve(d, b.clone());
        let mut x = vec![0.0; n];
        let mut ws = MinresWorkspace::new(n);
        let mut jac = Jacobi::new(&a);
        minres(&a, &mut jac, &b, &mut x, &prm(1e-13, 200), &mut ws).unwrap();
        for (p, q) in x.iter().zip(&exact) {
            assert!((p - q).abs() < 1e-11, "{p} vs {q}");
        }
        // From the solution: no iteration.
        let info = minres(&a, &mut jac, &b, &mut x, &prm(1e-10, 200), &mut ws).unwrap();
        assert_eq!(info.iterations, 0);
        // A too small max_iter is reported, not hidden.
        let mut x0 = vec![0.0; n];
        let e = minres(&a, &mut jac, &b, &mut x0, &prm(1e-13, 2), &mut ws).unwrap_err();
        assert!(matches!(
            e,
            MinresError::NoConvergence { iterations: 2, .. }
        ));
    }
}
