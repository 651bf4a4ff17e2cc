//! Restarted GMRES with right preconditioning (Saad & Schultz, SIAM J. Sci. Stat. Comput. 7,
//! 1986; Saad, Iterative Methods for Sparse Linear Systems, 2nd ed., sections 6.5 and 9.3):
//! a cycle of at most `m` iterations builds an orthonormal basis `v_0 .. v_k` of the Krylov
//! space of `A M^{-1}` from the residual `r_0` (the Arnoldi process), reduces its Hessenberg
//! matrix to triangular form by Givens rotations as it grows (so that the residual norm of the
//! least-squares problem `min ||beta e_1 - H y||` is known at every iteration), and at the end
//! adds `M^{-1} V y` to the iterate; a restart begins the next cycle from the new residual.
//!
//! The cycle ([`cycle`]) is written once. What differs between problems, the operator, the
//! preconditioner, the inner product and the kernels that orthogonalise, is behind
//! [`Arnoldi`]: [`gmres`] is the method for a [`LinOp`] and a [`Preconditioner`] in the
//! Euclidean inner product with modified Gram-Schmidt (the complex potential's solver); the
//! Stokes saddle point implements [`Arnoldi`] itself (classical Gram-Schmidt in fused sweeps
//! in a weighted inner product, `crate::stokes`'s `block::gmres`).
//!
//! Written here rather than taken from a crate: no maintained Rust crate offers GMRES over a
//! user-supplied operator, preconditioner and inner product without allocating per iteration.

use super::cg::{LinOp, Preconditioner};
use super::{dot, map_mut};

/// Why GMRES stopped without a solution.
#[derive(Clone, Debug, PartialEq)]
pub enum GmresError {
    /// `max_iter` reached; `residual` is the norm of the last residual.
    NoConvergence {
        /// Iterations done.
        iterations: usize,
        /// The norm of the last residual.
        residual: f64,
    },
    /// NaN or infinity at the given iteration (0 = in the input or the initial residual).
    NotFinite {
        /// The iteration (0 = in the input or the initial residual).
        iteration: usize,
    },
    /// A squared norm of the inner product came out negative: the operator that weighs it
    /// (for the Stokes solver a preconditioner block) is not positive definite.
    Indefinite {
        /// The iteration at which it came out negative.
        iteration: usize,
    },
}

impl GmresError {
    /// The same error with its iteration counted from `iterations` earlier ones on.
    pub fn after(self, iterations: usize) -> GmresError {
        match self {
            GmresError::NoConvergence {
                iterations: it,
                residual,
            } => GmresError::NoConvergence {
                iterations: iterations + it,
                residual,
            },
            GmresError::NotFinite { iteration } => GmresError::NotFinite {
                iteration: iterations + iteration,
            },
            GmresError::Indefinite { iteration } => GmresError::Indefinite {
                iteration: iterations + iteration,
            },
        }
    }
}

impl std::fmt::Display for GmresError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            GmresError::NoConvergence {
                iterations,
                residual,
            } => write!(
                f,
                "GMRES did not converge in {iterations} iterations (residual {residual:.3e})"
            ),
            GmresError::NotFinite { iteration } => {
                write!(
                    f,
                    "GMRES produced a non-finite value at iteration {iteration}"
                )
            }
            GmresError::Indefinite { iteration } => write!(
                f,
                "GMRES at iteration {iteration}: the inner product is not positive definite"
            ),
        }
    }
}

impl std::error::Error for GmresError {}

/// The problem's half of a GMRES cycle: the basis `v_i`, the operator, the preconditioner and
/// the inner product `<., .>` with its norm.
pub trait Arnoldi {
    /// Sets `v_0` to the residual `r_0` the cycle starts from and returns `||r_0||`.
    fn start(&mut self) -> Result<f64, GmresError>;
    /// `v_0 = r_0 / beta`, `beta = ||r_0|| > 0`.
    fn normalize_start(&mut self, beta: f64);
    /// One Arnoldi step: `w = A M^{-1} v_k` orthogonalised against `v_0 .. v_k`, the
    /// coefficients `<w, v_i>` added into `h[..=k]` (zero on entry), and `v_{k+1} = w / ||w||`
    /// where `||w|| > 0`; returns `||w||`. An error names iteration `k + 1`.
    fn extend(&mut self, k: usize, h: &mut [f64]) -> Result<f64, GmresError>;
    /// Adds the cycle's correction `M^{-1} sum_i y_i v_i` (`i < y.len()`) to the iterate.
    fn correct(&mut self, y: &[f64]);
}

/// The Hessenberg matrix of a cycle of at most `m` iterations (column `j` at
/// `h[j * (m + 1)..]`), its Givens rotations, the rotated right-hand side and the small
/// solution; allocated once.
pub struct Hessenberg {
    m: usize,
    h: Vec<f64>,
    cs: Vec<f64>,
    sn: Vec<f64>,
    g: Vec<f64>,
    y: Vec<f64>,
}

impl Hessenberg {
    /// For cycles of at most `m >= 1` iterations (`m = 0` is taken as 1).
    pub fn new(m: usize) -> Hessenberg {
        let m = m.max(1);
        Hessenberg {
            m,
            h: vec![0.0; (m + 1) * m],
            cs: vec![0.0; m],
            sn: vec![0.0; m],
            g: vec![0.0; m + 1],
            y: vec![0.0; m],
        }
    }

    /// The most iterations of a cycle.
    pub fn restart(&self) -> usize {
        self.m
    }
}

/// What a cycle did.
#[derive(Clone, Copy, Debug)]
pub struct Cycle {
    /// Iterations done.
    pub iterations: usize,
    /// The norm of the residual at the end, by the recurrence.
    pub residual: f64,
    /// `||r_0||`, the norm of the residual the cycle started from.
    pub initial: f64,
}

/// One cycle: at most `max_iter` iterations (and at most [`Hessenberg::restart`]), until the
/// residual's norm is at most `tol`. A start already within `tol`, or `max_iter = 0`, leaves
/// the iterate as it is.
pub fn cycle<A: Arnoldi + ?Sized>(
    arn: &mut A,
    hs: &mut Hessenberg,
    tol: f64,
    max_iter: usize,
) -> Result<Cycle, GmresError> {
    let m = hs.m;
    let max_iter = max_iter.min(m);
    let Hessenberg {
        h, cs, sn, g, y, ..
    } = hs;
    let beta = arn.start()?;
    if beta <= tol || beta == 0.0 || max_iter == 0 {
        return Ok(Cycle {
            iterations: 0,
            residual: beta,
            initial: beta,
        });
    }
    arn.normalize_start(beta);
    g.fill(0.0);
    g[0] = beta;
    let mut k = 0;
    let mut res = beta;
    while k < max_iter {
        let hk = &mut h[k * (m + 1)..(k + 1) * (m + 1)];
        hk.fill(0.0);
        let hn = arn.extend(k, hk)?;
        hk[k + 1] = hn;
        // Apply the earlier rotations to column k, then a new one to zero h[k + 1].
        for i in 0..k {
            let (a, b) = (hk[i], hk[i + 1]);
            hk[i] = cs[i] * a + sn[i] * b;
            hk[i + 1] = -sn[i] * a + cs[i] * b;
        }
        let r = hk[k].hypot(hk[k + 1]);
        let (ck, sk) = if r > 0.0 {
            (hk[k] / r, hk[k + 1] / r)
        } else {
            (1.0, 0.0)
        };
        cs[k] = ck;
        sn[k] = sk;
        hk[k] = r;
        hk[k + 1] = 0.0;
        g[k + 1] = -sk * g[k];
        g[k] *= ck;
        res = g[k + 1].abs();
        k += 1;
        if !res.is_finite() {
            return Err(GmresError::NotFinite { iteration: k });
        }
        if res <= tol || hn == 0.0 {
            break;
        }
    }
    // y = R^{-1} g by back substitution.
    for i in (0..k).rev() {
        let mut acc = g[i];
        for j in i + 1..k {
            acc -= h[j * (m + 1) + i] * y[j];
        }
        y[i] = acc / h[i * (m + 1) + i];
    }
    arn.correct(&y[..k]);
    Ok(Cycle {
        iterations: k,
        residual: res,
        initial: beta,
    })
}

/// Stopping rule and iteration limit of [`gmres`] (the restart length is the workspace's).
#[derive(Clone, Copy, Debug)]
pub struct GmresParams {
    /// Stop when `||b - A x|| <= tol` (Euclidean, absolute).
    pub tol: f64,
    /// Most iterations, all cycles together.
    pub max_iter: usize,
}

/// What [`gmres`] did; residuals are Euclidean norms of the true residual `b - A x`.
#[derive(Clone, Copy, Debug)]
pub struct GmresInfo {
    /// Iterations done.
    pub iterations: usize,
    /// Final `||b - A x||`.
    pub residual: f64,
    /// `||b - A x0||` for the initial guess.
    pub initial_residual: f64,
}

/// Work of [`gmres`] for `n` unknowns and cycles of `restart` iterations, allocated once.
pub struct GmresWorkspace {
    /// The basis, `restart + 1` vectors.
    v: Vec<Vec<f64>>,
    /// `M^{-1} v_k`, and the correction's `M^{-1} V y`.
    z: Vec<f64>,
    hs: Hessenberg,
}

impl GmresWorkspace {
    /// A workspace for `n` unknowns and cycles of `restart` iterations.
    pub fn new(n: usize, restart: usize) -> GmresWorkspace {
        let hs = Hessenberg::new(restart);
        GmresWorkspace {
            v: (0..=hs.restart()).map(|_| vec![0.0; n]).collect(),
            z: vec![0.0; n],
            hs,
        }
    }
}

/// The Euclidean Arnoldi process of a [`LinOp`] with a [`Preconditioner`] on the right.
struct Euclidean<'a> {
    a: &'a dyn LinOp,
    m: &'a mut dyn Preconditioner,
    b: &'a [f64],
    x: &'a mut [f64],
    v: &'a mut [Vec<f64>],
    z: &'a mut [f64],
}

impl Arnoldi for Euclidean<'_> {
    fn start(&mut self) -> Result<f64, GmresError> {
        let (b, r) = (self.b, &mut self.v[0]);
        self.a.apply(self.x, r);
        map_mut(r, |i, ri| *ri = b[i] - *ri);
        let beta = dot(r, r).sqrt();
        if !beta.is_finite() {
            return Err(GmresError::NotFinite { iteration: 0 });
        }
        Ok(beta)
    }

    fn normalize_start(&mut self, beta: f64) {
        map_mut(&mut self.v[0], |_, v| *v /= beta);
    }

    fn extend(&mut self, k: usize, h: &mut [f64]) -> Result<f64, GmresError> {
        let (basis, rest) = self.v.split_at_mut(k + 1);
        let w = &mut rest[0];
        self.m.apply(&basis[k], self.z);
        self.a.apply(self.z, w);
        // Modified Gram-Schmidt: each coefficient from the vector already orthogonalised
        // against the basis vectors before it.
        for (vi, hi) in basis.iter().zip(h.iter_mut()) {
            let c = dot(w, vi);
            *hi = c;
            map_mut(w, |j, wj| *wj -= c * vi[j]);
        }
        let hn = dot(w, w).sqrt();
        if !hn.is_finite() {
            return Err(GmresError::NotFinite { iteration: k + 1 });
        }
        if hn > 0.0 {
            map_mut(w, |_, wj| *wj /= hn);
        }
        Ok(hn)
    }

    fn correct(&mut self, y: &[f64]) {
        // t = V y in the first basis vector not used by y, then x += M^{-1} t.
        let (basis, rest) = self.v.split_at_mut(y.len());
        let t = &mut rest[0];
        t.fill(0.0);
        for (vi, &yi) in basis.iter().zip(y) {
            map_mut(t, |j, tj| *tj += yi * vi[j]);
        }
        self.m.apply(t, self.z);
        let z = &*self.z;
        map_mut(self.x, |j, xj| *xj += z[j]);
    }
}

/// Solves `A x = b` by restarted GMRES, right preconditioned by `M`, in the Euclidean inner
/// product; `x` holds the initial guess on entry. Each cycle starts from the true residual
/// `b - A x`, and the solve stops when its norm is at most `params.tol`. No allocation when
/// `ws` has the right size.
pub fn gmres(
    a: &dyn LinOp,
    m: &mut dyn Preconditioner,
    b: &[f64],
    x: &mut [f64],
    params: &GmresParams,
    ws: &mut GmresWorkspace,
) -> Result<GmresInfo, GmresError> {
    let n = a.nrows();
    assert!(
        b.len() == n && x.len() == n && ws.z.len() == n,
        "gmres: sizes"
    );
    let GmresWorkspace { v, z, hs } = ws;
    let mut arn = Euclidean { a, m, b, x, v, z };
    let mut iterations = 0;
    let mut initial = None;
    loop {
        let c = cycle(
            &mut arn,
            hs,
            params.tol,
            params.max_iter.saturating_sub(iterations),
        )
        .map_err(|e| e.after(iterations))?;
        let initial_residual = *initial.get_or_insert(c.initial);
        if c.initial <= params.tol {
            return Ok(GmresInfo {
                iterations,
                residual: c.initial,
                initial_residual,
            });
        }
        if c.iterations == 0 {
            return Err(GmresError::NoConvergence {
                iterations,
                residual: c.initial,
            });
        }
        iterations += c.iterations;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::cg::{Identity, Jacobi};
    use crate::linalg::csr::Csr;

    /// A non-symmetric tridiagonal matrix: convection-diffusion, `3 x_i - 1.4 x_{i-1} - 0.6
    /// x_{i+1}` (diagonally dominant).
    fn convection(n: usize) -> Csr {
        let mut t = Vec::new();
        for i in 0..n {
            t.push((i, i, 3.0));
            if i > 0 {
                t.push((i, i - 1, -1.4));
            }
            if i + 1 < n {
                t.push((i, i + 1, -0.6));
            }
        }
        Csr::from_triplets(n, n, &t)
    }

    fn residual(a: &Csr, b: &[f64], x: &[f64]) -> f64 {
        let mut ax = vec![0.0; b.len()];
        a.matvec(x, &mut ax);
        ax.iter()
            .zip(b)
            .map(|(p, q)| (p - q) * (p - q))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn gmres_solves_a_nonsymmetric_system_with_and_without_restarts() {
        let n = 60;
        let a = convection(n);
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).sin() + 0.5).collect();
        let bn = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        let params = GmresParams {
            tol: 1e-11 * bn,
            max_iter: 500,
        };
        let mut counts = Vec::new();
        for restart in [80, 5] {
            for jacobi in [false, true] {
                let mut x = vec![0.0; n];
                let mut ws = GmresWorkspace::new(n, restart);
                let info = if jacobi {
                    gmres(&a, &mut Jacobi::new(&a), &b, &mut x, &params, &mut ws)
                } else {
                    gmres(&a, &mut Identity, &b, &mut x, &params, &mut ws)
                }
                .unwrap();
                let r = residual(&a, &b, &x);
                assert!(r <= params.tol, "restart {restart}: {r:e}");
                // The reported residual is the true one.
                assert!(
                    (info.residual - r).abs() <= 1e-12 * bn,
                    "{:e} {r:e}",
                    info.residual
                );
                assert!((info.initial_residual - bn).abs() <= 1e-14 * bn);
                counts.push(info.iterations);
            }
        }
        // Restarting loses the Krylov space: never fewer iterations.
        assert!(
            counts[2] >= counts[0] && counts[3] >= counts[1],
            "{counts:?}"
        );
        assert!(counts[0] > 0 && counts[0] <= n, "{counts:?}");
    }

    #[test]
    fn gmres_warm_start_limits_and_bad_input() {
        let n = 30;
        let a = convection(n);
        let b = vec![1.0; n];
        let mut ws = GmresWorkspace::new(n, 10);
        let tight = GmresParams {
            tol: 1e-12,
            max_iter: 200,
        };
        let mut x = vec![0.0; n];
        gmres(&a, &mut Identity, &b, &mut x, &tight, &mut ws).unwrap();
        // From the solution: no iteration.
        let info = gmres(&a, &mut Identity, &b, &mut x, &tight, &mut ws).unwrap();
        assert_eq!(info.iterations, 0);
        // Too few iterations allowed.
        let mut x = vec![0.0; n];
        let few = GmresParams {
            tol: 1e-12,
            max_iter: 3,
        };
        match gmres(&a, &mut Identity, &b, &mut x, &few, &mut ws) {
            Err(GmresError::NoConvergence {
                iterations,
                residual: left,
            }) => {
                assert_eq!(iterations, 3);
                let r = residual(&a, &b, &x);
                assert!((left - r).abs() <= 1e-12 * r, "{left:e} {r:e}");
            }
            other => panic!("expected NoConvergence, got {other:?}"),
        }
        // A NaN in b.
        let mut bad = b.clone();
        bad[4] = f64::NAN;
        let r = gmres(&a, &mut Identity, &bad, &mut vec![0.0; n], &tight, &mut ws);
        assert_eq!(r.unwrap_err(), GmresError::NotFinite { iteration: 0 });
    }
}
