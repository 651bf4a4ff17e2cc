//! The velocity pass `y_c = A x_c` for the three components at once (the kernel of every
//! Stokes iteration), on the components interleaved.
//!
//! The vectors of the Stokes solver keep the components one after the other; read so, each
//! matrix entry needs three loads and three multiply-adds from three places in memory, and the
//! pass is bound by those dependent chains, not by the matrix's bytes (docs/BENCHMARKS.md: a
//! stencil form without index and value streams was no faster). Here `x` is first copied
//! into `(x0, x1, x2, 0)` quadruples (one pass over 3 vectors), so that each entry is one
//! 32-byte load and one four-wide fused multiply-add (AVX2 + FMA, chosen at run time; other
//! machines run the same sums in the same order without SIMD).

use crate::linalg::csr::Csr;
use rayon::prelude::*;
use std::cell::RefCell;

thread_local! {
    /// The interleaved copy of `x` (4 values per node), kept per calling thread: after the
    /// first pass on a mesh nothing is allocated.
    static QUADS: RefCell<Vec<f64>> = const { RefCell::new(Vec::new()) };
}

const PAR_MIN: usize = 20_000;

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
    assert!(a.ncols == n && x.len() == 3 * n && y.len() == 3 * n);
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
        let par = rayon::current_num_threads() > 1 && n >= PAR_MIN;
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
        super::row_chunks3(y, n, par, |first, y0, y1, y2| rows(a, q, first, y0, y1, y2));
    });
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
}
