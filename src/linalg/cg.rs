//! Preconditioned conjugate gradients.

use super::csr::Csr;
use super::{dot, map_mut, norm2, zip2_mut};
use std::fmt;

/// A linear operator `y = A x` (square, SPD for use with [`pcg`]).
pub trait LinOp: Sync {
    fn nrows(&self) -> usize;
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

/// `z = M^{-1} r` for a symmetric positive definite `M`.  `&mut self` lets a
/// preconditioner keep its work vectors and avoid allocating per call.
pub trait Preconditioner {
    fn apply(&mut self, r: &[f64], z: &mut [f64]);
}

/// No preconditioning: `z = r`.
pub struct Identity;

impl Preconditioner for Identity {
    fn apply(&mut self, r: &[f64], z: &mut [f64]) {
        z.copy_from_slice(r);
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

#[derive(Clone, Copy, Debug)]
pub struct CgParams {
    /// Stop when `||b - A x|| <= rtol ||b||` ...
    pub rtol: f64,
    /// ... or when `||b - A x|| <= atol`.
    pub atol: f64,
    pub max_iter: usize,
}

impl Default for CgParams {
    fn default() -> Self {
        CgParams {
            rtol: 1e-8,
            atol: 0.0,
            max_iter: 500,
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub struct CgInfo {
    pub iterations: usize,
    /// Final `||b - A x||_2 / ||b||_2` (true residual, recomputed at the end).
    pub residual: f64,
    /// `||b - A x0||_2 / ||b||_2` for the initial guess.
    pub initial_residual: f64,
}

#[derive(Debug, Clone)]
pub enum SolveError {
    /// `max_iter` reached; `residual` is relative to `||b||`.
    NoConvergence { iterations: usize, residual: f64 },
    /// A NaN or infinity appeared (in `b`, `x0`, the operator or the
    /// preconditioner) at the given iteration (0 = before the first one).
    NotFinite { iteration: usize },
    /// `p^T A p <= 0` or `r^T M^{-1} r <= 0`: operator or preconditioner not SPD.
    Breakdown { iteration: usize },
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

/// Work vectors for [`pcg`]; create once per problem size and reuse.
pub struct CgWorkspace {
    r: Vec<f64>,
    z: Vec<f64>,
    p: Vec<f64>,
    q: Vec<f64>,
}

impl CgWorkspace {
    pub fn new(n: usize) -> CgWorkspace {
        CgWorkspace {
            r: vec![0.0; n],
            z: vec![0.0; n],
            p: vec![0.0; n],
            q: vec![0.0; n],
        }
    }

    fn resize(&mut self, n: usize) {
        if self.r.len() != n {
            *self = CgWorkspace::new(n);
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
pub fn pcg(
    a: &dyn LinOp,
    m: &mut dyn Preconditioner,
    b: &[f64],
    x: &mut [f64],
    params: &CgParams,
    ws: &mut CgWorkspace,
) -> Result<CgInfo, SolveError> {
    let n = a.nrows();
    assert_eq!(b.len(), n, "pcg: b has wrong length");
    assert_eq!(x.len(), n, "pcg: x has wrong length");
    ws.resize(n);
    let CgWorkspace { r, z, p, q } = ws;

    let bnorm = norm2(b);
    if !bnorm.is_finite() {
        return Err(SolveError::NotFinite { iteration: 0 });
    }
    if bnorm == 0.0 {
        x.fill(0.0);
        return Ok(CgInfo {
            iterations: 0,
            residual: 0.0,
            initial_residual: 0.0,
        });
    }
    let tol = (params.rtol * bnorm).max(params.atol);

    // r = b - A x
    let true_residual = |x: &[f64], r: &mut [f64]| -> f64 {
        a.apply(x, r);
        map_mut(r, |i, ri| *ri = b[i] - *ri);
        norm2(r)
    };
    let mut rnorm = true_residual(x, r);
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
        m.apply(r, z);
        let mut rz = dot(r, z);
        if !rz.is_finite() {
            return Err(SolveError::NotFinite { iteration: it });
        }
        if rz <= 0.0 {
            return Err(SolveError::Breakdown { iteration: it });
        }
        p.copy_from_slice(z);
        loop {
            if it >= params.max_iter {
                return Err(SolveError::NoConvergence {
                    iterations: it,
                    residual: rnorm / bnorm,
                });
            }
            it += 1;
            a.apply(p, q);
            let pq = dot(p, q);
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
            rnorm = norm2(r);
            if !rnorm.is_finite() {
                return Err(SolveError::NotFinite { iteration: it });
            }
            if rnorm <= tol {
                // Confirm with the true residual (one extra matvec per solve).
                rnorm = true_residual(x, r);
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
            m.apply(r, z);
            let rz_new = dot(r, z);
            if !rz_new.is_finite() {
                return Err(SolveError::NotFinite { iteration: it });
            }
            if rz_new <= 0.0 {
                return Err(SolveError::Breakdown { iteration: it });
            }
            let beta = rz_new / rz;
            rz = rz_new;
            let zz = &*z;
            map_mut(p, |i, pi| *pi = zz[i] + beta * *pi);
        }
    }
}
