//! Preconditioned conjugate gradients, and the operator and preconditioner traits every
//! Krylov solver of [`super`] takes.
//!
//! Written here rather than taken from a crate: the solves of the time loop run in workspaces
//! sized once ([`CgWorkspace`]) and sum their inner products in an order fixed by the vector
//! length ([`Summation`]), so that a step allocates nothing and gives the same bits on any
//! number of threads.

use super::csr::Csr;
use super::{map_mut, zip2_mut, Summation};
use std::fmt;

/// A linear operator `y = A x` (square, SPD for use with [`pcg`]).
pub trait LinOp: Sync {
    /// Number of rows (= columns).
    fn nrows(&self) -> usize;
    /// `y = A x`.
    fn apply(&self, x: &[f64], y: &mut [f64]);
}

impl LinOp for Csr {
    fn nrows(&self) -> usize {
        self.nrows
    }
    fn apply(&self, x: &[f64], y: &mut [f64]) {
        self.matvec(x, y)
    }
}

/// A linear operator that writes into scratch of its own while it applies (`&mut self`), for
/// [`pcg_from`]; every shared [`LinOp`] is one.
pub trait LinOpMut {
    /// Number of rows (= columns).
    fn nrows(&self) -> usize;
    /// `y = A x`.
    fn apply(&mut self, x: &[f64], y: &mut [f64]);
}

impl<T: LinOp + ?Sized> LinOpMut for &T {
    fn nrows(&self) -> usize {
        LinOp::nrows(*self)
    }
    fn apply(&mut self, x: &[f64], y: &mut [f64]) {
        LinOp::apply(*self, x, y)
    }
}

/// `z = M^{-1} r` for a symmetric positive definite `M`.  `&mut self` lets a
/// preconditioner keep its work vectors and avoid allocating per call.
pub trait Preconditioner {
    /// `z = M^{-1} r`.
    fn apply(&mut self, r: &[f64], z: &mut [f64]);

    /// Whether `M = I`: CG then reads `r` where it would read `z` and takes `r . z = ||r||^2`
    /// from the norm it has computed (no copy, one reduction less per iteration).
    fn is_identity(&self) -> bool {
        false
    }
}

/// No preconditioning: `z = r`.
pub struct Identity;

impl Preconditioner for Identity {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
    }
    fn is_identity(&self) -> bool {
        true
    }
}

/// Diagonal (Jacobi) preconditioner.
pub struct Jacobi {
    inv_diag: Vec<f64>,
}

impl Jacobi {
    /// Panics if a diagonal entry is not positive (the matrix is not SPD).
    pub fn new(a: &Csr) -> Jacobi {
        let inv_diag = a
            .diagonal()
            .iter()
            .enumerate()
            .map(|(i, &d)| {
                assert!(d > 0.0, "Jacobi: diagonal entry {i} is {d}, not positive");
                1.0 / d
            })
            .collect();
        Jacobi { inv_diag }
    }
}

impl Preconditioner for Jacobi {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        let d = &self.inv_diag;
        map_mut(z, |i, zi| *zi = d[i] * r[i]);
    }
}

/// Parameters of [`pcg`].
#[derive(Clone, Copy, Debug)]
pub struct CgParams {
    /// Stop when `||b - A x|| <= rtol ||b||` ...
    pub rtol: f64,
    /// ... or when `||b - A x|| <= atol`.
    pub atol: f64,
    /// Most iterations before [`SolveError::NoConvergence`].
    pub max_iter: usize,
    /// How the inner products and norms are summed.
    pub summation: Summation,
    /// Confirm convergence with the true residual `b - A x` (one more product with `A`), and
    /// restart from it where the recurrence drifted away. Off, the recurrence's residual is
    /// trusted: for short, well-conditioned solves made many times per step (the DLM
    /// multiplier's).
    pub confirm: bool,
}

impl Default for CgParams {
    fn default() -> Self {
        CgParams {
            rtol: 1e-8,
            atol: 0.0,
            max_iter: 500,
            summation: Summation::Blocked,
            confirm: true,
        }
    }
}

/// What a converged CG solve did.
#[derive(Clone, Copy, Debug)]
pub struct CgInfo {
    /// Iterations done.
    pub iterations: usize,
    /// Final `||b - A x||_2 / ||b||_2` (the true residual, recomputed at the end, with
    /// [`CgParams::confirm`]; else the recurrence's).
    pub residual: f64,
    /// `||b - A x0||_2 / ||b||_2` for the initial guess.
    pub initial_residual: f64,
}

/// Why a CG solve failed.
#[derive(Debug, Clone)]
pub enum SolveError {
    /// `max_iter` reached; `residual` is relative to `||b||`.
    NoConvergence {
        /// Iterations done.
        iterations: usize,
        /// The last residual's norm relative to `||b||`.
        residual: f64,
    },
    /// A NaN or infinity appeared (in `b`, `x0`, the operator or the
    /// preconditioner) at the given iteration (0 = before the first one).
    NotFinite {
        /// The iteration (0 = before the first one).
        iteration: usize,
    },
    /// `p^T A p <= 0` or `r^T M^{-1} r <= 0`: operator or preconditioner not SPD.
    Breakdown {
        /// The iteration at which it broke down.
        iteration: usize,
    },
}

impl fmt::Display for SolveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SolveError::NoConvergence {
                iterations,
                residual,
            } => write!(
                f,
                "CG did not converge in {iterations} iterations (relative residual {residual:.3e})"
            ),
            SolveError::NotFinite { iteration } => {
                write!(f, "CG produced a non-finite value at iteration {iteration}")
            }
            SolveError::Breakdown { iteration } => write!(
                f,
                "CG breakdown at iteration {iteration}: operator or preconditioner not positive definite"
            ),
        }
    }
}

impl std::error::Error for SolveError {}

/// Work vectors for [`pcg`]; create once per problem size and reuse (`Default`: empty, sized by
/// [`CgWorkspace::resize`]).
#[derive(Default)]
pub struct CgWorkspace {
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

impl CgWorkspace {
    /// A workspace for systems of `n` unknowns.
    pub fn new(n: usize) -> CgWorkspace {
        CgWorkspace {
            r: vec![0.0; n],
            z: vec![0.0; n],
            p: vec![0.0; n],
            q: vec![0.0; n],
        }
    }

    /// The residual `b - A x` a successful [`pcg`] left (see there).
    pub fn residual(&self) -> &[f64] {
        &self.r
    }

    /// The residual for [`pcg_from`] to start from.
    pub fn residual_mut(&mut self) -> &mut [f64] {
        &mut self.r
    }

    /// Work for systems of `n` unknowns, in the capacity the vectors have (no allocation
    /// once they have held `n`); the residual keeps its first entries.
    pub fn resize(&mut self, n: usize) {
        for v in [&mut self.r, &mut self.z, &mut self.p, &mut self.q] {
            v.resize(n, 0.0);
        }
    }
}

/// After the recurrence says "converged", the true residual is checked; if
/// rounding made the two drift apart, CG restarts from the true residual, at
/// most this many times.
const MAX_RESTARTS: usize = 3;

/// Solves `A x = b` by preconditioned CG; `x` holds the initial guess on
/// entry.  Convergence: `||b - A x|| <= max(rtol ||b||, atol)`.  `b == 0`
/// returns `x = 0` at once.  No allocation when `ws` has the right size.
///
/// On a successful return with `b != 0` and [`CgParams::confirm`], `ws.residual()` holds
/// the true residual `b - A x` of the returned `x` (computed by one product with `A`).
pub fn pcg(
    a: &dyn LinOp,
    m: &mut dyn Preconditioner,
    b: &[f64],
    x: &mut [f64],
    params: &CgParams,
    ws: &mut CgWorkspace,
) -> Result<CgInfo, SolveError> {
    let mut a = a;
    pcg_from(&mut a, m, b, x, params, ws, false)
}

/// As [`pcg`]; with `residual_known`, starting from the residual the caller left in
/// `ws.residual_mut()`, which must be `b - A x` for the given `x` (for example the one a
/// previous solve left there, updated in the rows where `A`, `b` or `x` changed since): saves
/// the initial product with `A`. A wrong residual cannot make the solve return a wrong `x`
/// when [`CgParams::confirm`] is on: convergence is confirmed with the true residual, and CG
/// restarts from it when the two differ. The operator may have scratch of its own
/// ([`LinOpMut`]; a `&impl LinOp` is one).
pub fn pcg_from<A: LinOpMut + ?Sized>(
    a: &mut A,
    m: &mut dyn Preconditioner,
    b: &[f64],
    x: &mut [f64],
    params: &CgParams,
    ws: &mut CgWorkspace,
    residual_known: bool,
) -> Result<CgInfo, SolveError> {
    let n = a.nrows();
    assert!(
        !residual_known || ws.r.len() == n,
        "pcg_from: no residual of this size"
    );
    assert_eq!(b.len(), n, "pcg: b has wrong length");
    assert_eq!(x.len(), n, "pcg: x has wrong length");
    ws.resize(n);
    let CgWorkspace { r, z, p, q } = ws;
    let sum = params.summation;
    let identity = m.is_identity();

    let bnorm = sum.dot(b, b).sqrt();
    if !bnorm.is_finite() {
        return Err(SolveError::NotFinite { iteration: 0 });
    }
    if bnorm == 0.0 {
        x.fill(0.0);
        r.fill(0.0);
        return Ok(CgInfo {
            iterations: 0,
            residual: 0.0,
            initial_residual: 0.0,
        });
    }
    let tol = (params.rtol * bnorm).max(params.atol);

    let mut rnorm = if residual_known {
        // A given residual that says "converged" is confirmed (it may be stale).
        match sum.dot(r, r).sqrt() {
            g if g <= tol && params.confirm => true_residual(a, b, x, r, sum),
            g => g,
        }
    } else {
        true_residual(a, b, x, r, sum)
    };
    if !rnorm.is_finite() {
        return Err(SolveError::NotFinite { iteration: 0 });
    }
    let initial_residual = rnorm / bnorm;
    let mut it = 0usize;
    let mut restarts = 0usize;
    'outer: loop {
        if rnorm <= tol {
            return Ok(CgInfo {
                iterations: it,
                residual: rnorm / bnorm,
                initial_residual,
            });
        }
        // (Re)start: p = z = M^{-1} r.
        let mut rz = if identity {
            rnorm * rnorm
        } else {
            m.apply(r, z);
            sum.dot(r, z)
        };
        if !rz.is_finite() {
            return Err(SolveError::NotFinite { iteration: it });
        }
        if rz <= 0.0 {
            return Err(SolveError::Breakdown { iteration: it });
        }
        p.copy_from_slice(if identity { &r[..] } else { &z[..] });
        loop {
            if it >= params.max_iter {
                return Err(SolveError::NoConvergence {
                    iterations: it,
                    residual: rnorm / bnorm,
                });
            }
            it += 1;
            a.apply(p, q);
            let pq = sum.dot(p, q);
            if !pq.is_finite() {
                return Err(SolveError::NotFinite { iteration: it });
            }
            if pq <= 0.0 {
                return Err(SolveError::Breakdown { iteration: it });
            }
            let alpha = rz / pq;
            {
                let (pp, qq) = (&*p, &*q);
                zip2_mut(x, r, |i, xi, ri| {
                    *xi += alpha * pp[i];
                    *ri -= alpha * qq[i];
                });
            }
            let rr = sum.dot(r, r);
            rnorm = rr.sqrt();
            if !rnorm.is_finite() {
                return Err(SolveError::NotFinite { iteration: it });
            }
            if rnorm <= tol {
                if !params.confirm {
                    continue 'outer;
                }
                // Confirm with the true residual (one extra matvec per solve).
                rnorm = true_residual(a, b, x, r, sum);
                if !rnorm.is_finite() {
                    return Err(SolveError::NotFinite { iteration: it });
                }
                if rnorm <= tol || restarts >= MAX_RESTARTS {
                    if rnorm <= tol {
                        continue 'outer;
                    }
                    return Err(SolveError::NoConvergence {
                        iterations: it,
                        residual: rnorm / bnorm,
                    });
                }
                restarts += 1;
                continue 'outer;
            }
            let rz_new = if identity {
                rr
            } else {
                m.apply(r, z);
                sum.dot(r, z)
            };
            if !rz_new.is_finite() {
                return Err(SolveError::NotFinite { iteration: it });
            }
            if rz_new <= 0.0 {
                return Err(SolveError::Breakdown { iteration: it });
            }
            let beta = rz_new / rz;
            rz = rz_new;
            let zz = if identity { &*r } else { &*z };
            map_mut(p, |i, pi| *pi = zz[i] + beta * *pi);
        }
    }
}

/// `r = b - A x`; returns `||r||`.
fn true_residual<A: LinOpMut + ?Sized>(
    a: &mut A,
    b: &[f64],
    x: &[f64],
    r: &mut [f64],
    sum: Summation,
) -> f64 {
    a.apply(x, r);
    map_mut(r, |i, ri| *ri = b[i] - *ri);
    sum.dot(r, r).sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::norm2;

    /// Starting from the residual a solve left (updated where x changed) gives the same
    /// iterates as computing it; a wrong residual still ends at the right solution.
    #[test]
    fn pcg_from_a_given_residual() {
        let n = 40;
        let a = to_csr(&spd_dense(n));
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let params = CgParams {
            rtol: 1e-10,
            atol: 0.0,
            max_iter: 500,
            ..CgParams::default()
        };
        let mut x0: Vec<f64> = (0..n).map(|i| 0.01 * i as f64).collect();
        let mut ws = CgWorkspace::new(n);
        let mut jac = Jacobi::new(&a);
        let fresh = {
            let mut x = x0.clone();
            let info = pcg(&a, &mut jac, &b, &mut x, &params, &mut ws).unwrap();
            (x, info)
        };
        // The residual pcg leaves is b - A x.
        let mut ax = vec![0.0; n];
        a.matvec(&fresh.0, &mut ax);
        for i in 0..n {
            assert!((ws.residual()[i] - (b[i] - ax[i])).abs() < 1e-12);
        }
        // Given the correct residual of x0: bit for bit the same solve.
        a.matvec(&x0, &mut ax);
        for i in 0..n {
            ws.residual_mut()[i] = b[i] - ax[i];
        }
        let info = pcg_from(&mut &a, &mut jac, &b, &mut x0, &params, &mut ws, true).unwrap();
        assert_eq!(info.iterations, fresh.1.iterations);
        assert!(x0
            .iter()
            .zip(&fresh.0)
            .all(|(p, q)| p.to_bits() == q.to_bits()));
        // A wrong (stale) residual, large or already "converged": CG's true-residual check
        // restarts it; the answer holds.
        for stale in [1e-3, 0.0] {
            let mut x: Vec<f64> = vec![0.0; n];
            ws.residual_mut().fill(stale);
            let info = pcg_from(&mut &a, &mut jac, &b, &mut x, &params, &mut ws, true).unwrap();
            a.matvec(&x, &mut ax);
            let res = (0..n).map(|i| (b[i] - ax[i]).powi(2)).sum::<f64>().sqrt() / norm2(&b);
            assert!(res <= 1e-10, "stale {stale}: {res:e} after {info:?}");
        }
    }

    /// SPD test matrix: B^T B + n I with a deterministic pseudo-random B.
    fn spd_dense(n: usize) -> Vec<Vec<f64>> {
        let mut lcg = crate::linalg::Lcg::new(12345);
        let mut rnd = || lcg.uniform() - 0.5;
        let b: Vec<Vec<f64>> = (0..n).map(|_| (0..n).map(|_| rnd()).collect()).collect();
        let mut a = vec![vec![0.0; n]; n];
        for i in 0..n {
            for j in 0..n {
                a[i][j] = (0..n).map(|k| b[k][i] * b[k][j]).sum::<f64>();
            }
            a[i][i] += 0.1 * n as f64;
        }
        a
    }

    fn to_csr(a: &[Vec<f64>]) -> Csr {
        let n = a.len();
        let t: Vec<_> = (0..n)
            .flat_map(|i| (0..n).map(move |j| (i, j)))
            .map(|(i, j)| (i, j, a[i][j]))
            .collect();
        Csr::from_triplets(n, n, &t)
    }

    /// Gaussian elimination with partial pivoting (independent reference).
    fn gauss_solve(a: &[Vec<f64>], b: &[f64]) -> Vec<f64> {
        let n = b.len();
        let mut m: Vec<Vec<f64>> = a.to_vec();
        let mut x = b.to_vec();
        for k in 0..n {
            let piv = (k..n)
                .max_by(|&i, &j| m[i][k].abs().total_cmp(&m[j][k].abs()))
                .unwrap();
            m.swap(k, piv);
            x.swap(k, piv);
            let (top, bottom) = m.split_at_mut(k + 1);
            let pivot_row = &top[k];
            for (off, row) in bottom.iter_mut().enumerate() {
                let f = row[k] / pivot_row[k];
                for (rj, pj) in row[k..].iter_mut().zip(&pivot_row[k..]) {
                    *rj -= f * pj;
                }
                x[k + 1 + off] -= f * x[k];
            }
        }
        for k in (0..n).rev() {
            let s: f64 = (k + 1..n).map(|j| m[k][j] * x[j]).sum();
            x[k] = (x[k] - s) / m[k][k];
        }
        x
    }

    #[test]
    fn pcg_identity_matches_gaussian_elimination() {
        let n = 30;
        let ad = spd_dense(n);
        let a = to_csr(&ad);
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin() + 0.3).collect();
        let xref = gauss_solve(&ad, &b);
        let mut ws = CgWorkspace::new(n);
        let params = CgParams {
            rtol: 1e-12,
            ..Default::default()
        };
        for pre in 0..2 {
            let mut x = vec![0.0; n];
            let info = if pre == 0 {
                pcg(&a, &mut Identity, &b, &mut x, &params, &mut ws).unwrap()
            } else {
                pcg(&a, &mut Jacobi::new(&a), &b, &mut x, &params, &mut ws).unwrap()
            };
            assert!(info.iterations > 0 && info.iterations <= 3 * n);
            assert!(info.residual <= 1e-12);
            assert!((info.initial_residual - 1.0).abs() < 1e-15);
            let err = x
                .iter()
                .zip(&xref)
                .map(|(u, v)| (u - v).abs())
                .fold(0.0, f64::max);
            let xmax = xref.iter().map(|v| v.abs()).fold(0.0, f64::max);
            assert!(err <= 1e-9 * xmax, "error {err}");
            // Reported residual is the true one, relative to ||b||.
            let mut ax = vec![0.0; n];
            a.matvec(&x, &mut ax);
            let rr = ax
                .iter()
                .zip(&b)
                .map(|(u, v)| (u - v) * (u - v))
                .sum::<f64>()
                .sqrt()
                / b.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((rr - info.residual).abs() <= 1e-3 * rr + 1e-16);
        }
    }

    #[test]
    fn pcg_warm_start_and_zero_rhs() {
        let n = 20;
        let ad = spd_dense(n);
        let a = to_csr(&ad);
        let b: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
        let xref = gauss_solve(&ad, &b);
        let mut ws = CgWorkspace::new(n);
        let params = CgParams::default();
        // Warm start at the solution: converged at once, relative to ||b||.
        let mut x = xref.clone();
        let info = pcg(&a, &mut Identity, &b, &mut x, &params, &mut ws).unwrap();
        assert_eq!(info.iterations, 0);
        assert!(info.initial_residual < 1e-8);
        // b = 0 -> x = 0, whatever the initial guess.
        let mut x = vec![3.0; n];
        let info = pcg(&a, &mut Identity, &vec![0.0; n], &mut x, &params, &mut ws).unwrap();
        assert_eq!(info.iterations, 0);
        assert!(x.iter().all(|&v| v == 0.0));
    }

    #[test]
    fn pcg_no_convergence_when_max_iter_too_small() {
        let n = 30;
        let a = to_csr(&spd_dense(n));
        let b = vec![1.0; n];
        let mut x = vec![0.0; n];
        let mut ws = CgWorkspace::new(n);
        let params = CgParams {
            rtol: 1e-12,
            atol: 0.0,
            max_iter: 2,
            ..CgParams::default()
        };
        match pcg(&a, &mut Identity, &b, &mut x, &params, &mut ws) {
            Err(SolveError::NoConvergence {
                iterations,
                residual,
            }) => {
                assert_eq!(iterations, 2);
                assert!(residual > 1e-12 && residual < 1.0);
            }
            other => panic!("expected NoConvergence, got {other:?}"),
        }
        let e = SolveError::NoConvergence {
            iterations: 2,
            residual: 0.5,
        };
        assert!(e.to_string().contains("2 iterations"));
    }

    #[test]
    fn pcg_nan_in_b_is_not_finite() {
        let n = 10;
        let a = to_csr(&spd_dense(n));
        let mut b = vec![1.0; n];
        b[3] = f64::NAN;
        let mut x = vec![0.0; n];
        let mut ws = CgWorkspace::new(n);
        let r = pcg(&a, &mut Identity, &b, &mut x, &CgParams::default(), &mut ws);
        assert!(
            matches!(r, Err(SolveError::NotFinite { iteration: 0 })),
            "{r:?}"
        );
    }

    #[test]
    fn pcg_indefinite_is_breakdown() {
        // diag(1, -1): p^T A p <= 0 for b = (1, 1).
        let a = Csr::from_triplets(2, 2, &[(0, 0, 1.0), (1, 1, -1.0)]);
        let mut x = vec![0.0; 2];
        let mut ws = CgWorkspace::new(2);
        let r = pcg(
            &a,
            &mut Identity,
            &[1.0, 1.0],
            &mut x,
            &CgParams::default(),
            &mut ws,
        );
        assert!(
            matches!(r, Err(SolveError::Breakdown { iteration: 1 })),
            "{r:?}"
        );
    }
}
