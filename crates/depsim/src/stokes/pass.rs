//! The velocity kernels of the MINRES step, on the three components interleaved.
//!
//! The vectors of the Stokes solver keep the components one after the other; read so, each
//! matrix entry needs three loads and three multiply-adds from three places in memory, and the
//! pass is bound by those dependent chains, not by the matrix's bytes (docs/BENCHMARKS.md: a
//! stencil form without index and value streams was no faster). Here `x` is first copied
//! into `(x0, x1, x2, 0)` quadruples (one pass over 3 vectors), so that each entry is one
//! 32-byte load and one four-wide fused multiply-add (AVX2 + FMA, chosen at run time; other
//! machines run the same sums in the same order without SIMD):
//! - [`velocity_pass`]: `y_c = A x_c` on the f64 matrix (MINRES's operator);
//! - [`Compact`] and [`chebyshev_compact`]: the preconditioner's Chebyshev polynomial on a
//!   single-precision copy of the matrix, its iterate kept interleaved between steps and each
//!   step one sweep (product and update together).

use crate::linalg::csr::Csr;
use rayon::prelude::*;
use std::cell::RefCell;

thread_local! {
    /// The interleaved copy of `x` (4 values per node), kept per calling thread: after the
    /// first pass on a mesh nothing is allocated.
    static QUADS: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

/// Rows `first..first + y0.len()` of `y_c = A x_c` from the quadruples `q`.
fn rows_portable(a: &Csr, q: &[f64], first: usize, y0: &mut [f64], y1: &mut [f64], y2: &mut [f64]) {
    for k in 0..y0.len() {
        let i = first + k;
        let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
        let mut acc = [[0.0f64; 4]; 2];
        for (t, (&c, &v)) in a.col_idx[s..e].iter().zip(&a.vals[s..e]).enumerate() {
            let x = &q[4 * c as usize..4 * c as usize + 4];
            let acc = &mut acc[t & 1];
            for l in 0..4 {
                acc[l] = v.mul_add(x[l], acc[l]);
            }
        }
        y0[k] = acc[0][0] + acc[1][0];
        y1[k] = acc[0][1] + acc[1][1];
        y2[k] = acc[0][2] + acc[1][2];
    }
}

/// [`rows_portable`] with AVX2 + FMA (the same operations in the same order: bit for bit the
/// same result).
///
/// # Safety
/// The CPU must support AVX2 and FMA; every column of `a` must be `< q.len() / 4`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn rows_avx2(
    a: &Csr,
    q: &[f64],
    first: usize,
    y0: &mut [f64],
    y1: &mut [f64],
    y2: &mut [f64],
) {
    use std::arch::x86_64::*;
    let qp = q.as_ptr();
    for k in 0..y0.len() {
        let i = first + k;
        let (s, e) = (a.row_ptr[i], a.row_ptr[i + 1]);
        let cols = &a.col_idx[s..e];
        let vals = &a.vals[s..e];
        let mut acc0 = _mm256_setzero_pd();
        let mut acc1 = _mm256_setzero_pd();
        let mut t = 0;
        while t + 1 < cols.len() {
            let (c0, c1) = (
                *cols.get_unchecked(t) as usize,
                *cols.get_unchecked(t + 1) as usize,
            );
            let v0 = _mm256_set1_pd(*vals.get_unchecked(t));
            let v1 = _mm256_set1_pd(*vals.get_unchecked(t + 1));
            acc0 = _mm256_fmadd_pd(v0, _mm256_loadu_pd(qp.add(4 * c0)), acc0);
            acc1 = _mm256_fmadd_pd(v1, _mm256_loadu_pd(qp.add(4 * c1)), acc1);
            t += 2;
        }
        if t < cols.len() {
            let c0 = *cols.get_unchecked(t) as usize;
            let v0 = _mm256_set1_pd(*vals.get_unchecked(t));
            acc0 = _mm256_fmadd_pd(v0, _mm256_loadu_pd(qp.add(4 * c0)), acc0);
        }
        let sum = _mm256_add_pd(acc0, acc1);
        let mut out = [0.0f64; 4];
        _mm256_storeu_pd(out.as_mut_ptr(), sum);
        y0[k] = out[0];
        y1[k] = out[1];
        y2[k] = out[2];
    }
}

fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

fn rows(a: &Csr, q: &[f64], first: usize, y0: &mut [f64], y1: &mut [f64], y2: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: the features were detected; `velocity_pass` checked the columns.
        unsafe { rows_avx2(a, q, first, y0, y1, y2) };
        return;
    }
    rows_portable(a, q, first, y0, y1, y2);
}

/// `y_c = A x_c`, c = 0, 1, 2, the components of `x` and `y` one after the other (each
/// `a.nrows` long); `a` square. Parallel over row chunks when worthwhile.
pub(super) fn velocity_pass(a: &Csr, x: &[f64], y: &mut [f64]) {
    let n = a.nrows;
    assert!(a.ncols == n);
    interleaved_pass(n, x, y, |q, first, y0, y1, y2| {
        rows(a, q, first, y0, y1, y2)
    });
}

/// [`velocity_pass`] on the single-precision copy `m` (f64 sums of the rounded entries): the
/// GMRES operator's velocity part (`stokes::block::gmres`).
pub(super) fn compact_pass(m: &Compact, x: &[f64], y: &mut [f64]) {
    let simd = has_avx2_fma();
    interleaved_pass(m.n, x, y, |q, first, y0, y1, y2| {
        let mut buf = [[0.0f64; 4]; BLOCK];
        let len = y0.len();
        let mut b0 = 0;
        while b0 < len {
            let b1 = (b0 + BLOCK).min(len);
            let out = &mut buf[..b1 - b0];
            compact_rows(m, q, first + b0, out, simd);
            for (t, o) in out.iter().enumerate() {
                y0[b0 + t] = o[0];
                y1[b0 + t] = o[1];
                y2[b0 + t] = o[2];
            }
            b0 = b1;
        }
    });
}

/// Copies `x` (3 n, planar) into this thread's quadruples `q` and runs `rows_of(q, first, y0,
/// y1, y2)` on chunks of rows of the planar `y`.
fn interleaved_pass<F>(n: usize, x: &[f64], y: &mut [f64], rows_of: F)
where
    F: Fn(&[f64], usize, &mut [f64], &mut [f64], &mut [f64]) + Sync,
{
    assert!(x.len() == 3 * n && y.len() == 3 * n);
    QUADS.with(|cell| {
        // A pass from inside another on this thread (not made today) would find the copy in
        // use: it gets its own.
        let mut own;
        let mut guard = cell.try_borrow_mut();
        let q: &mut Vec<f64> = match guard.as_deref_mut() {
            Ok(q) => q,
            Err(_) => {
                own = Vec::new();
                &mut own
            }
        };
        if q.len() < 4 * n {
            q.resize(4 * n, 0.0);
        }
        let q = &mut q[..4 * n];
        let (x0, rest) = x.split_at(n);
        let (x1, x2) = rest.split_at(n);
        let par = crate::linalg::use_par(n);
        const CH: usize = 4096;
        let fill = |k: usize, qs: &mut [f64]| {
            for (t, v) in qs.chunks_exact_mut(4).enumerate() {
                let j = k * CH + t;
                v[0] = x0[j];
                v[1] = x1[j];
                v[2] = x2[j];
                v[3] = 0.0;
            }
        };
        if par {
            q.par_chunks_mut(4 * CH)
                .enumerate()
                .for_each(|(k, qs)| fill(k, qs));
        } else {
            q.chunks_mut(4 * CH)
                .enumerate()
                .for_each(|(k, qs)| fill(k, qs));
        }
        let q = &*q;
        super::row_chunks3(y, n, par, |first, y0, y1, y2| rows_of(q, first, y0, y1, y2));
    });
}

/// Column positions of [`Compact`], as offsets into the interleaved vector from the row's
/// quadruple, `4 (col - row)`: in 16 bits when every entry fits, i.e. `|col - row| <= 8191`
/// (a P2 row reaches two node layers in z, `2 (2 nx + 1)(2 ny + 1)` nodes: 4,290 at
/// 32x16x32, 6,642 at 40x20x40 cells; 64x32x64 needs 32 bits), else in 32 bits. The kernel then adds the offset to the row's address with no shift.
enum Cols {
    Rel16(Vec<i16>),
    Rel32(Vec<i32>),
}

/// A single-precision copy of the velocity matrix for the Chebyshev polynomial of the MINRES
/// preconditioner: 4-byte values and 2-byte column offsets, half the bytes of the f64 CSR
/// (12 per entry), which the polynomial's passes stream three times per MINRES iteration.
/// Rounding the entries to f32 changes the preconditioner by about 1e-7 relative, not the
/// operator MINRES solves (that stays f64); the rounded matrix is as symmetric as `A`, so the
/// polynomial stays a symmetric positive definite operator on the same interval.
pub(super) struct Compact {
    n: usize,
    row_ptr: Vec<u32>,
    cols: Cols,
    vals: Vec<f32>,
}

impl Compact {
    /// The copy of a square `a` (`None` when it is too large for 32-bit positions).
    pub(super) fn new(a: &Csr) -> Option<Compact> {
        let n = a.nrows;
        if a.ncols != n || a.vals.len() > u32::MAX as usize || 4 * n > i32::MAX as usize {
            return None;
        }
        let row_ptr: Vec<u32> = a.row_ptr.iter().map(|&p| p as u32).collect();
        let off = |i: usize, c: u32| 4 * (c as i64 - i as i64);
        let fits = (0..n).all(|i| {
            a.col_idx[a.row_ptr[i]..a.row_ptr[i + 1]]
                .iter()
                .all(|&c| i16::try_from(off(i, c)).is_ok())
        });
        let all = || {
            (0..n).flat_map(move |i| {
                a.col_idx[a.row_ptr[i]..a.row_ptr[i + 1]]
                    .iter()
                    .map(move |&c| off(i, c))
            })
        };
        let cols = if fits {
            Cols::Rel16(all().map(|o| o as i16).collect())
        } else {
            Cols::Rel32(all().map(|o| o as i32).collect())
        };
        let vals = a.vals.iter().map(|&v| v as f32).collect();
        Some(Compact {
            n,
            row_ptr,
            cols,
            vals,
        })
    }

    /// Bytes the matrix streams per product.
    pub(super) fn bytes(&self) -> usize {
        let idx = match &self.cols {
            Cols::Rel16(c) => 2 * c.len(),
            Cols::Rel32(c) => 4 * c.len(),
        };
        idx + 4 * self.vals.len() + 4 * self.row_ptr.len()
    }
}

/// A column offset of [`Compact`] (in f64 units of the interleaved vector).
trait Col: Copy + Send + Sync {
    fn off(self) -> isize;
}

impl Col for i16 {
    #[inline(always)]
    fn off(self) -> isize {
        self as isize
    }
}

impl Col for i32 {
    #[inline(always)]
    fn off(self) -> isize {
        self as isize
    }
}

/// `out[k] = (A q)_{first + k}` (four lanes: the three components and a zero) for the rows of
/// one block: four multiply-add chains over the first multiple of four entries of a row (the
/// rest on the first), summed `(0 + 1) + (2 + 3)`.
fn compact_rows_portable<C: Col>(
    row_ptr: &[u32],
    cols: &[C],
    vals: &[f32],
    q: &[f64],
    first: usize,
    out: &mut [[f64; 4]],
) {
    for (k, o) in out.iter_mut().enumerate() {
        let i = first + k;
        let (s, e) = (row_ptr[i] as usize, row_ptr[i + 1] as usize);
        let mut acc = [[0.0f64; 4]; 4];
        let len = e - s;
        for (t, (&c, &v)) in cols[s..e].iter().zip(&vals[s..e]).enumerate() {
            let j = (4 * i as isize + c.off()) as usize;
            let x = &q[j..j + 4];
            let acc = &mut acc[if t < len & !3 { t & 3 } else { 0 }];
            for l in 0..4 {
                acc[l] = (v as f64).mul_add(x[l], acc[l]);
            }
        }
        for l in 0..4 {
            o[l] = (acc[0][l] + acc[1][l]) + (acc[2][l] + acc[3][l]);
        }
    }
}

/// [`compact_rows_portable`] with AVX2 + FMA, bit for bit the same: four values converted at
/// once and spread to the lanes by permutes, the offset added to the row's address.
///
/// # Safety
/// The CPU must support AVX2 and FMA; every column must be `< q.len() / 4`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn compact_rows_avx2<C: Col>(
    row_ptr: &[u32],
    cols: &[C],
    vals: &[f32],
    q: &[f64],
    first: usize,
    out: &mut [[f64; 4]],
) {
    use std::arch::x86_64::*;
    let qp = q.as_ptr();
    for (k, o) in out.iter_mut().enumerate() {
        let i = first + k;
        let (s, e) = (row_ptr[i] as usize, row_ptr[i + 1] as usize);
        let cs = cols.get_unchecked(s..e);
        let vs = vals.get_unchecked(s..e);
        let base = qp.add(4 * i);
        let mut acc = [_mm256_setzero_pd(); 4];
        let mut t = 0;
        while t + 3 < cs.len() {
            let v4 = _mm256_cvtps_pd(_mm_loadu_ps(vs.as_ptr().add(t)));
            let x0 = _mm256_loadu_pd(base.offset(cs.get_unchecked(t).off()));
            let x1 = _mm256_loadu_pd(base.offset(cs.get_unchecked(t + 1).off()));
            let x2 = _mm256_loadu_pd(base.offset(cs.get_unchecked(t + 2).off()));
            let x3 = _mm256_loadu_pd(base.offset(cs.get_unchecked(t + 3).off()));
            acc[0] = _mm256_fmadd_pd(_mm256_permute4x64_pd::<0x00>(v4), x0, acc[0]);
            acc[1] = _mm256_fmadd_pd(_mm256_permute4x64_pd::<0x55>(v4), x1, acc[1]);
            acc[2] = _mm256_fmadd_pd(_mm256_permute4x64_pd::<0xAA>(v4), x2, acc[2]);
            acc[3] = _mm256_fmadd_pd(_mm256_permute4x64_pd::<0xFF>(v4), x3, acc[3]);
            t += 4;
        }
        while t < cs.len() {
            let x = _mm256_loadu_pd(base.offset(cs.get_unchecked(t).off()));
            let v = _mm256_set1_pd(*vs.get_unchecked(t) as f64);
            acc[0] = _mm256_fmadd_pd(v, x, acc[0]);
            t += 1;
        }
        let sum = _mm256_add_pd(_mm256_add_pd(acc[0], acc[1]), _mm256_add_pd(acc[2], acc[3]));
        _mm256_storeu_pd(o.as_mut_ptr(), sum);
    }
}

/// The compact product for the rows of one block, SIMD when the CPU has it.
fn compact_rows(m: &Compact, q: &[f64], first: usize, out: &mut [[f64; 4]], simd: bool) {
    debug_assert!(q.len() == 4 * m.n && first + out.len() <= m.n);
    macro_rules! go {
        ($cols:expr) => {{
            #[cfg(target_arch = "x86_64")]
            if simd {
                // SAFETY: the features were detected by the caller; every column is a row of
                // the square matrix, so `< q.len() / 4`.
                unsafe { compact_rows_avx2(&m.row_ptr, $cols, &m.vals, q, first, out) };
                return;
            }
            let _ = simd;
            compact_rows_portable(&m.row_ptr, $cols, &m.vals, q, first, out)
        }};
    }
    match &m.cols {
        Cols::Rel16(c) => go!(c),
        Cols::Rel32(c) => go!(c),
    }
}

/// Work of [`chebyshev_compact`]: two interleaved iterates (4 values per node) and the rigid
/// operator's contribution (3 n, zero between calls).
#[derive(Default)]
pub(super) struct ChebWork {
    q: [Vec<f64>; 2],
    ar: Vec<f64>,
}

/// Rows per block of the fused step: the block's products (32 bytes a row) stay in L1.
const BLOCK: usize = 256;

/// The new iterate's rows written planar (the last step) or interleaved.
fn put_planar<'a>(
    (z0, z1, z2): (&'a mut [f64], &'a mut [f64], &'a mut [f64]),
) -> impl FnMut(usize, [f64; 3]) + 'a {
    move |k, v| {
        z0[k] = v[0];
        z1[k] = v[1];
        z2[k] = v[2];
    }
}

fn put_quads(qn: &mut [f64]) -> impl FnMut(usize, [f64; 3]) + '_ {
    move |k, v| qn[4 * k..4 * k + 4].copy_from_slice(&[v[0], v[1], v[2], 0.0])
}

/// What every chunk of a fused Chebyshev step reads (see [`chebyshev_compact`]): the
/// matrix, the iterate `q` (interleaved), `D^{-1}`, `r` and the step's coefficients.
struct Sweep<'a> {
    m: &'a Compact,
    q: &'a [f64],
    inv: &'a [f64],
    r: [&'a [f64]; 3],
    c: (f64, f64),
    simd: bool,
}

impl Sweep<'_> {
    /// One chunk of rows (`first..`): the products block by block, then the updates of `d`
    /// and the new iterate, handed to `put(k, z_new)`.
    #[inline(always)]
    fn rows<P: FnMut(usize, [f64; 3])>(
        &self,
        first: usize,
        (d0, d1, d2): (&mut [f64], &mut [f64], &mut [f64]),
        mut put: P,
    ) {
        let Sweep {
            m,
            q,
            inv,
            r: [r0, r1, r2],
            c: (c1, c2),
            simd,
        } = *self;
        let mut buf = [[0.0f64; 4]; BLOCK];
        let len = d0.len();
        let mut b0 = 0;
        while b0 < len {
            let b1 = (b0 + BLOCK).min(len);
            let out = &mut buf[..b1 - b0];
            compact_rows(m, q, first + b0, out, simd);
            for (t, a) in out.iter().enumerate() {
                let k = b0 + t;
                let i = first + k;
                let s = c2 * inv[i];
                let dk = [
                    c1 * d0[k] + s * (r0[i] - a[0]),
                    c1 * d1[k] + s * (r1[i] - a[1]),
                    c1 * d2[k] + s * (r2[i] - a[2]),
                ];
                d0[k] = dk[0];
                d1[k] = dk[1];
                d2[k] = dk[2];
                put(
                    k,
                    [q[4 * i] + dk[0], q[4 * i + 1] + dk[1], q[4 * i + 2] + dk[2]],
                );
            }
            b0 = b1;
        }
    }
}

/// `z = p(D^{-1} A~) D^{-1} r`: the Chebyshev iteration of `stokes::block::chebyshev` (degree
/// `degree`, interval `[theta - delta, theta + delta]`, from zero) with `A~ = A_f32 + R` (`m`
/// the compact copy of the velocity matrix, `R` the particles' rigid operator, applied in f64)
/// and every step one sweep: the product of a block of rows, then at once the update of the
/// search direction `d` (planar, 3 n) and of the iterate, which lives interleaved (the next
/// step's product reads it as 32-byte quadruples; the last step writes `z` planar). `R z` is
/// formed first on the particles' nodes and folded in after the sweep there (the update is
/// linear in `A~ z`), so the sweep reads no extra stream.
#[allow(clippy::too_many_arguments)]
pub(super) fn chebyshev_compact(
    m: &Compact,
    rigid: Option<&crate::particles::RigidOperator>,
    inv: &[f64],
    degree: usize,
    theta: f64,
    delta: f64,
    d: &mut [f64],
    work: &mut ChebWork,
    r: &[f64],
    z: &mut [f64],
) {
    let n = m.n;
    assert!(inv.len() == n && d.len() == 3 * n && r.len() == 3 * n && z.len() == 3 * n);
    let c = 1.0 / theta;
    let (r0, rest) = r.split_at(n);
    let (r1, r2) = rest.split_at(n);
    let rc = [r0, r1, r2];
    let par = crate::linalg::use_par(n);
    // Serially: one chunk (rayon then runs it on the calling thread).
    let chunk = if par {
        crate::linalg::par_chunk(n)
    } else {
        n.max(1)
    };
    if degree <= 1 {
        super::row_chunks3(z, n, par, |first, z0, z1, z2| {
            for k in 0..z0.len() {
                let i = first + k;
                let s = c * inv[i];
                z0[k] = s * r0[i];
                z1[k] = s * r1[i];
                z2[k] = s * r2[i];
            }
        });
        return;
    }
    for q in work.q.iter_mut() {
        if q.len() < 4 * n {
            q.resize(4 * n, 0.0);
        }
    }
    if work.ar.len() < 3 * n {
        work.ar.resize(3 * n, 0.0);
    }
    let [qa, qb] = &mut work.q;
    let (mut qold, mut qnew) = (&mut qa[..4 * n], &mut qb[..4 * n]);
    let ar = &mut work.ar[..3 * n];
    // d = z = c D^{-1} r.
    {
        let (d0, rest) = d.split_at_mut(n);
        let (d1, d2) = rest.split_at_mut(n);
        let init =
            |first: usize, (d0, d1, d2): (&mut [f64], &mut [f64], &mut [f64]), qs: &mut [f64]| {
                for k in 0..d0.len() {
                    let i = first + k;
                    let s = c * inv[i];
                    d0[k] = s * r0[i];
                    d1[k] = s * r1[i];
                    d2[k] = s * r2[i];
                    qs[4 * k..4 * k + 4].copy_from_slice(&[d0[k], d1[k], d2[k], 0.0]);
                }
            };
        d0.par_chunks_mut(chunk)
            .zip(d1.par_chunks_mut(chunk))
            .zip(d2.par_chunks_mut(chunk))
            .zip(qold.par_chunks_mut(4 * chunk))
            .enumerate()
            .for_each(|(ci, (((a, b), e), qs))| init(ci * chunk, (a, b, e), qs));
    }
    let simd = has_avx2_fma();
    let sigma = theta / delta;
    let mut rho = 1.0 / sigma;
    for step in 1..degree {
        let last = step + 1 == degree;
        let rho_new = 1.0 / (2.0 * sigma - rho);
        let (c1, c2) = (rho_new * rho, 2.0 * rho_new / delta);
        // R z (one thread, particle by particle) beside the sweep, which neither reads nor
        // writes `ar`: the other thread takes the sweep's blocks meanwhile.
        let q = &*qold;
        let rigid_part = || {
            if let Some(rg) = rigid {
                rg.apply_with(|cc, g| q[4 * g + cc], |cc, g, v| ar[cc * n + g] += v);
            }
        };
        let sweep_part = || {
            let (d0, rest) = d.split_at_mut(n);
            let (d1, d2) = rest.split_at_mut(n);
            let sw = Sweep {
                m,
                q,
                inv,
                r: rc,
                c: (c1, c2),
                simd,
            };
            let ds = d0
                .par_chunks_mut(chunk)
                .zip(d1.par_chunks_mut(chunk))
                .zip(d2.par_chunks_mut(chunk));
            if last {
                let (z0, rest) = z.split_at_mut(n);
                let (z1, z2) = rest.split_at_mut(n);
                let zs = z0
                    .par_chunks_mut(chunk)
                    .zip(z1.par_chunks_mut(chunk))
                    .zip(z2.par_chunks_mut(chunk));
                ds.zip(zs)
                    .enumerate()
                    .for_each(|(ci, (((a, b), e), ((x, y), w)))| {
                        sw.rows(ci * chunk, (a, b, e), put_planar((x, y, w)))
                    });
            } else {
                ds.zip(qnew.par_chunks_mut(4 * chunk)).enumerate().for_each(
                    |(ci, (((a, b), e), qn))| sw.rows(ci * chunk, (a, b, e), put_quads(qn)),
                );
            }
        };
        rayon::join(rigid_part, sweep_part);
        if let Some(rg) = rigid {
            // Fold R z in on the particles' nodes: d and the new iterate lose c2 D^{-1} (R z);
            // each node once (its contribution is zeroed when folded).
            rg.for_each_node(|g| {
                let v = [ar[g], ar[n + g], ar[2 * n + g]];
                if v == [0.0; 3] {
                    return;
                }
                let s = c2 * inv[g];
                for cc in 0..3 {
                    let t = s * v[cc];
                    d[cc * n + g] -= t;
                    if last {
                        z[cc * n + g] -= t;
                    } else {
                        qnew[4 * g + cc] -= t;
                    }
                    ar[cc * n + g] = 0.0;
                }
            });
        }
        std::mem::swap(&mut qold, &mut qnew);
        rho = rho_new;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The interleaved pass equals the plain CSR product of each component (to rounding), and
    /// its SIMD and portable kernels agree bit for bit.
    #[test]
    fn the_interleaved_pass_is_the_csr_product_of_each_component() {
        let a = crate::stokes::bench_velocity_matrix([8, 4, 8]).unwrap();
        let n = a.nrows;
        let x: Vec<f64> = (0..3 * n)
            .map(|i| ((i * 7919) % 1013) as f64 / 500.0 - 1.0)
            .collect();
        let mut y = vec![0.0; 3 * n];
        velocity_pass(&a, &x, &mut y);
        let mut want = vec![0.0; n];
        for c in 0..3 {
            a.matvec_serial(&x[c * n..(c + 1) * n], &mut want);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (p, w) in y[c * n..(c + 1) * n].iter().zip(&want) {
                assert!((p - w).abs() <= 1e-13 * scale, "{p} {w}");
            }
        }
        let mut q = vec![0.0; 4 * n];
        for j in 0..n {
            for c in 0..3 {
                q[4 * j + c] = x[c * n + j];
            }
        }
        let (mut p0, mut p1, mut p2) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        rows_portable(&a, &q, 0, &mut p0, &mut p1, &mut p2);
        assert_eq!(
            [&y[..n], &y[n..2 * n], &y[2 * n..]],
            [&p0[..], &p1[..], &p2[..]]
        );
    }

    /// The compact product is the CSR product of the f32-rounded matrix (to rounding); its
    /// SIMD and portable kernels agree bit for bit, and so do 16- and 32-bit offsets.
    #[test]
    fn the_compact_product_is_the_product_of_the_rounded_matrix() {
        let mut a = crate::stokes::bench_velocity_matrix([6, 4, 6]).unwrap();
        a.vals.iter_mut().for_each(|v| *v = *v as f32 as f64);
        let n = a.nrows;
        let m = Compact::new(&a).unwrap();
        assert!(matches!(m.cols, Cols::Rel16(_)));
        let q: Vec<f64> = (0..4 * n)
            .map(|i| {
                if i % 4 == 3 {
                    0.0
                } else {
                    ((i * 7919) % 1013) as f64 / 500.0 - 1.0
                }
            })
            .collect();
        let mut out = vec![[0.0; 4]; n];
        compact_rows(&m, &q, 0, &mut out, false);
        let mut want = vec![0.0; n];
        for c in 0..3 {
            let x: Vec<f64> = (0..n).map(|j| q[4 * j + c]).collect();
            a.matvec_serial(&x, &mut want);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for (o, w) in out.iter().zip(&want) {
                assert!((o[c] - w).abs() <= 1e-13 * scale, "{} {w}", o[c]);
            }
        }
        assert!(out.iter().all(|o| o[3] == 0.0));
        if has_avx2_fma() {
            let mut simd = vec![[0.0; 4]; n];
            // In blocks, as the sweep calls it.
            for (b, chunk) in simd.chunks_mut(BLOCK).enumerate() {
                compact_rows(&m, &q, b * BLOCK, chunk, true);
            }
            assert_eq!(simd, out);
        }
        let wide = Compact {
            cols: match &m.cols {
                Cols::Rel16(c) => Cols::Rel32(c.iter().map(|&o| o as i32).collect()),
                Cols::Rel32(c) => Cols::Rel32(c.clone()),
            },
            row_ptr: m.row_ptr.clone(),
            vals: m.vals.clone(),
            n,
        };
        let mut out32 = vec![[0.0; 4]; n];
        compact_rows(&wide, &q, 0, &mut out32, has_avx2_fma());
        assert_eq!(out32, out);
    }
}
