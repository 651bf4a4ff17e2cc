//! Sparse linear algebra for depsim: CSR matrices, a Galerkin triple product, the Krylov
//! solvers (preconditioned conjugate gradients, preconditioned MINRES, restarted GMRES) behind
//! the operator and preconditioner traits of [`cg`], a geometric multigrid preconditioner
//! (Chebyshev-Jacobi smoothing, Galerkin coarse operators, sparse Cholesky on the coarsest
//! level), the dot products, and the small 3-vector functions of [`vec3`].
//!
//! The module depends only on external crates (`rayon`, `faer`) and on its own
//! `super::` paths, so the folder can be moved between crates unchanged.
//!
//! Parallelism: rayon is used for matvecs, smoother sweeps and vector
//! operations from [`PAR_MIN_LEN`] rows on; below, the serial code is faster
//! than the fork/join overhead.  Every parallel kernel computes each output
//! entry exactly as its serial counterpart, and the reductions use a fixed
//! blocking from [`PAR_MIN_ROWS`] entries on (whatever the thread count), so
//! results do not depend on the thread count or scheduling.

pub mod cg;
pub mod csr;
pub mod gmres;
pub mod minres;
pub mod multigrid;
pub mod sparse_chol;
pub mod vec3;

pub use cg::{
    pcg, CgInfo, CgParams, CgWorkspace, Identity, Jacobi, LinOp, Preconditioner, SolveError,
};
pub use csr::{Csr, Ptap};
pub use minres::{minres, MinresError, MinresInfo, MinresParams, MinresWorkspace};
pub use multigrid::{MgError, Multigrid, MultigridParams, SparseLlt};

/// Seeded uniform numbers in [0, 1) from a 64-bit linear congruential generator (Knuth's
/// MMIX constants, the top 53 bits): the same sequence on every machine, for test data,
/// benchmarks and validation samples (no dependency for a handful of numbers).
pub struct Lcg(u64);

impl Lcg {
    /// The generator started at `seed`.
    pub fn new(seed: u64) -> Self {
        Lcg(seed)
    }

    /// The next number in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

use rayon::prelude::*;

/// From this length on, dot products sum in `RED_BLOCKS` fixed blocks (below, in one serial
/// pass), and multigrid levels from this size on smooth with a single-precision copy: both by
/// size, not by thread count, so that every result is the same on any number of threads.
pub const PAR_MIN_ROWS: usize = 20_000;

/// Row-wise and element-wise kernels with at least this many rows (entries) run in parallel
/// (`use_par`). Measured on 2 threads (docs/BENCHMARKS.md): with 20,000, the P1 pressure vectors of a
/// 32x16x32 mesh (18,513 entries) and every P2 vector of a 16x8x16 mesh (18,513) ran serially;
/// with 4096 the coupled step at 16x8x16 took 0.069 instead of 0.099 s and at 32x16x32
/// 7 % less (docs/BENCHMARKS.md), the same arithmetic. 2048 and 8192 measured the same.
pub const PAR_MIN_LEN: usize = 4096;

/// Number of fixed blocks used by the deterministic parallel reductions (also the Stokes
/// true residual's norms, `Stokes::block_residual`).
pub(crate) const RED_BLOCKS: usize = 64;

#[inline]
pub(crate) fn use_par(n: usize) -> bool {
    n >= PAR_MIN_LEN && rayon::current_num_threads() > 1
}

/// Rows per parallel task: a few tasks per thread for load balance, but big
/// enough that rayon's per-task overhead is negligible.
#[inline]
pub(crate) fn par_chunk(n: usize) -> usize {
    let t = rayon::current_num_threads().max(1);
    n.div_ceil(8 * t).max(2048)
}

// The dot products. Each sums in an order fixed by the vector length alone (never by the
// thread count), so every result is the same on any number of threads; they differ in that
// order, and a result computed with one keeps its bits only with the same one:
// - [`dot`]: four accumulators, from PAR_MIN_ROWS on in RED_BLOCKS blocks (the potential's and
//   the velocity solves' CG, the multigrid, AC GMRES);
// - [`dot_chunked`], [`dot_weighted_chunked`]: one accumulator per chunk of 8192 entries, the
//   chunks added in order (the Stokes solvers' norms and products);
// - [`dot_in_order`]: one accumulator over the whole vector (short vectors: the DLM
//   multiplier's CG, which runs many solves side by side, and GMRES's pressure parts).

#[inline]
fn dot_serial(a: &[f64], b: &[f64]) -> f64 {
    // Four independent accumulators: better pipelining, fixed summation order.
    let mut s = [0.0f64; 4];
    let mut ca = a.chunks_exact(4);
    let mut cb = b.chunks_exact(4);
    for (x, y) in (&mut ca).zip(&mut cb) {
        s[0] += x[0] * y[0];
        s[1] += x[1] * y[1];
        s[2] += x[2] * y[2];
        s[3] += x[3] * y[3];
    }
    for (x, y) in ca.remainder().iter().zip(cb.remainder()) {
        s[0] += x * y;
    }
    (s[0] + s[1]) + (s[2] + s[3])
}

/// Dot product; on long vectors blocked in a fixed way (parallel over the blocks when
/// there are threads), so the result is bit-for-bit reproducible whatever the thread count,
/// one thread included: the summation order depends on the length alone.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let n = a.len();
    if n < PAR_MIN_ROWS {
        return dot_serial(a, b);
    }
    let chunk = n.div_ceil(RED_BLOCKS);
    let mut part = [0.0f64; RED_BLOCKS];
    part.par_iter_mut()
        .zip(a.par_chunks(chunk).zip(b.par_chunks(chunk)))
        .for_each(|(p, (x, y))| *p = dot_serial(x, y));
    part.iter().sum()
}

pub(crate) fn norm2(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

/// `sum_i a_i b_i` with one accumulator in index order, on the calling thread.
#[inline]
pub(crate) fn dot_in_order(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `sum_i a_i b_i`: [`dot_in_order`] below [`PAR_MIN_ROWS`], else in chunks of 8192 entries
/// (in parallel), the chunk sums added in order.
pub(crate) fn dot_chunked(a: &[f64], b: &[f64]) -> f64 {
    chunked_sum(a.len(), |r| dot_in_order(&a[r.clone()], &b[r]))
}

/// `sum_i a_i b_i d_i`, summed as [`dot_chunked`].
pub(crate) fn dot_weighted_chunked(a: &[f64], b: &[f64], d: &[f64]) -> f64 {
    chunked_sum(a.len(), |r| {
        a[r.clone()]
            .iter()
            .zip(&b[r.clone()])
            .zip(&d[r])
            .map(|((x, y), w)| x * y * w)
            .sum()
    })
}

/// `sum` of `part(range)` over `0..len` in chunks of 8192 (in one serial pass below
/// [`PAR_MIN_ROWS`]), the chunk sums added in order.
fn chunked_sum<F>(len: usize, part: F) -> f64
where
    F: Fn(std::ops::Range<usize>) -> f64 + Sync,
{
    const CHUNK: usize = 8192;
    const PASS: usize = 256;
    if len < PAR_MIN_ROWS {
        return part(0..len);
    }
    let mut sums = [0.0f64; PASS];
    // -0.0 is the identity of +, so the running total adds the chunk sums exactly as
    // `Iterator::sum` over all of them would.
    let mut total = -0.0;
    for start in (0..len).step_by(PASS * CHUNK) {
        let end = (start + PASS * CHUNK).min(len);
        let k = (end - start).div_ceil(CHUNK);
        sums[..k].par_iter_mut().enumerate().for_each(|(c, s)| {
            let a = start + c * CHUNK;
            *s = part(a..(a + CHUNK).min(end));
        });
        for s in &sums[..k] {
            total += s;
        }
    }
    total
}

/// How a Krylov solver sums its inner products ([`cg::CgParams::summation`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Summation {
    /// `dot`.
    #[default]
    Blocked,
    /// `dot_in_order`.
    InOrder,
}

impl Summation {
    #[inline]
    pub(crate) fn dot(self, a: &[f64], b: &[f64]) -> f64 {
        match self {
            Summation::Blocked => dot(a, b),
            Summation::InOrder => dot_in_order(a, b),
        }
    }
}

/// Applies `f(i, a_i, b_i)` elementwise over two equally long mutable slices
/// (parallel on long vectors).
pub(crate) fn zip2_mut<F>(a: &mut [f64], b: &mut [f64], f: F)
where
    F: Fn(usize, &mut f64, &mut f64) + Sync,
{
    assert_eq!(a.len(), b.len());
    let n = a.len();
    if !use_par(n) {
        for (i, (x, y)) in a.iter_mut().zip(b.iter_mut()).enumerate() {
            f(i, x, y);
        }
        return;
    }
    let chunk = par_chunk(n);
    a.par_chunks_mut(chunk)
        .zip(b.par_chunks_mut(chunk))
        .enumerate()
        .for_each(|(c, (xa, xb))| {
            let off = c * chunk;
            for (k, (x, y)) in xa.iter_mut().zip(xb.iter_mut()).enumerate() {
                f(off + k, x, y);
            }
        });
}

/// Applies `f(i, a_i)` elementwise (parallel on long vectors).
pub(crate) fn map_mut<F>(a: &mut [f64], f: F)
where
    F: Fn(usize, &mut f64) + Sync,
{
    let n = a.len();
    if !use_par(n) {
        for (i, x) in a.iter_mut().enumerate() {
            f(i, x);
        }
        return;
    }
    let chunk = par_chunk(n);
    a.par_chunks_mut(chunk).enumerate().for_each(|(c, xa)| {
        let off = c * chunk;
        for (k, x) in xa.iter_mut().enumerate() {
            f(off + k, x);
        }
    });
}

/// `a[i] = v` for every entry (parallel on long vectors: a serial fill of a velocity vector,
/// 3.3 MB at 32x16x32, leaves the second core idle for a third of a millisecond).
pub(crate) fn par_fill(a: &mut [f64], v: f64) {
    if !use_par(a.len()) {
        a.fill(v);
        return;
    }
    let chunk = par_chunk(a.len());
    a.par_chunks_mut(chunk).for_each(|x| x.fill(v));
}

/// `dst = src` (parallel on long vectors, as [`par_fill`]).
pub(crate) fn par_copy(dst: &mut [f64], src: &[f64]) {
    assert_eq!(dst.len(), src.len());
    if !use_par(dst.len()) {
        dst.copy_from_slice(src);
        return;
    }
    let chunk = par_chunk(dst.len());
    dst.par_chunks_mut(chunk)
        .zip(src.par_chunks(chunk))
        .for_each(|(d, s)| d.copy_from_slice(s));
}

/// Tests: `f` run on a pool of `threads` threads (the thread-count independence checks).
#[cfg(test)]
pub(crate) fn on_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("a thread pool")
        .install(f)
}

/// Deterministic pseudo-random numbers in [-1, 1), one per index (the splitmix64 mixing
/// function), reproducible on any machine and thread count: the Lanczos start vectors (which
/// must contain all eigencomponents, which a smooth vector such as all-ones does not), and the
/// seeded particle placements of tests and measurements.
pub fn pseudo_random(i: usize) -> f64 {
    let mut z = (i as u64).wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 52) as f64 - 1.0
}
