//! The Stokes verification cases of `depsim validate stokes`: the manufactured solution, Couette
//! and Poiseuille flows of [`depsim::stokes`] against their rates and tolerances.

use crate::verification::{rates, Check};
use depsim::mesh::Mesh;
use depsim::stokes::*;

/// The Stokes verification cases for `depsim validate`: manufactured solution on three
/// meshes (velocity L2 rate 3, pressure L2 rate 2, also mass-dominated), Couette and
/// Poiseuille flows recovered to solver tolerance on a graded mesh.
pub fn verification_cases() -> Vec<Check> {
    let mut out = Vec::new();
    let ns = [2usize, 4, 8];
    let h_f = 0.5 / ns[2] as f64;
    for (tag, alpha) in [
        ("alpha h^2/nu << 1", 1.0),
        ("alpha h^2/nu = 10 on the finest", 10.0 / (h_f * h_f)),
    ] {
        let case = format!("Stokes manufactured (Taylor-Hood), {tag}");
        let res: Result<Vec<_>, _> = ns.iter().map(|&n| manufactured(n, alpha, 1.0)).collect();
        match res {
            Ok(res) => {
                let h: Vec<f64> = res.iter().map(|r| r.0).collect();
                let eu: Vec<f64> = res.iter().map(|r| r.1).collect();
                let ep: Vec<f64> = res.iter().map(|r| r.2).collect();
                let (ru, rp) = (rates(&h, &eu), rates(&h, &ep));
                for i in 0..ru.len() {
                    let m = format!("n = {} -> {}", ns[i], ns[i + 1]);
                    out.push(Check::in_range(
                        &case,
                        &format!("velocity L2 rate, {m}"),
                        ru[i],
                        3.0,
                        2.7,
                        3.5,
                    ));
                    // P1 pressure superconverges on these uniform meshes (measured 2.5 - 3.6).
                    out.push(Check::in_range(
                        &case,
                        &format!("pressure L2 rate, {m}"),
                        rp[i],
                        2.0,
                        1.8,
                        4.0,
                    ));
                }
            }
            Err(e) => out.push(Check::at_most(
                &case,
                &e.to_string(),
                f64::NAN,
                0.0,
                "solve",
                1.0,
                0.0,
            )),
        }
    }
    let mesh = graded_test_mesh(4);
    for (name, run) in [
        (
            "Stokes plane Couette, graded mesh, rtol 1e-10",
            couette as fn(&Mesh, f64, f64, StokesOptions) -> _,
        ),
        (
            "Stokes plane Poiseuille, graded mesh, rtol 1e-10",
            poiseuille,
        ),
    ] {
        let opts = StokesOptions {
            rtol: 1e-10,
            ..Default::default()
        };
        match run(&mesh, 10.0 / (0.125f64 * 0.125), 1.0, opts) {
            Ok((eu, ep, _)) => {
                out.push(Check::at_most(
                    name,
                    "max nodal velocity error / max |u|",
                    eu,
                    0.0,
                    "relative error",
                    eu,
                    1e-8,
                ));
                out.push(Check::at_most(
                    name,
                    "max nodal pressure error / max |p|",
                    ep,
                    0.0,
                    "relative error",
                    ep,
                    1e-6,
                ));
            }
            Err(e) => out.push(Check::at_most(
                name,
                &e.to_string(),
                f64::NAN,
                0.0,
                "solve",
                1.0,
                0.0,
            )),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manufactured_solution_converges_at_rates_3_and_2() {
        let ns = [2usize, 4, 8];
        let h_f = 0.5 / 8.0;
        let minres = StokesOptions {
            method: StokesMethod::Minres,
            ..Default::default()
        };
        // Both solvers against the exact solution; (method, alpha) pairs. MINRES only in the
        // mass-dominated regime it is built for (the time loop's): at alpha = 1 (alpha h^2/nu =
        // 0.004 on the finest mesh, the Stokes limit) its Jacobi-Chebyshev velocity block is a
        // poor preconditioner and it does not reach 1e-8 in 200 iterations (measured).
        for (opts, alpha) in [
            (StokesOptions::default(), 1.0),
            (StokesOptions::default(), 10.0 / (h_f * h_f)),
            (minres, 10.0 / (h_f * h_f)),
        ] {
            let res: Vec<_> = ns
                .iter()
                .map(|&n| manufactured_with(n, alpha, 1.0, opts.clone()).unwrap())
                .collect();
            let h: Vec<f64> = res.iter().map(|r| r.0).collect();
            let eu: Vec<f64> = res.iter().map(|r| r.1).collect();
            let ep: Vec<f64> = res.iter().map(|r| r.2).collect();
            let (ru, rp) = (rates(&h, &eu), rates(&h, &ep));
            for (i, r) in res.iter().enumerate() {
                println!(
                    "alpha {alpha:.3e} n {}: |u-u_h| {:.4e} |p-p_h| {:.4e} outer {} inner {} div {:.2e}",
                    ns[i], r.1, r.2, r.3.outer_iterations, r.3.inner_iterations, r.3.divergence
                );
            }
            println!(
                "{:?} alpha {alpha:.3e}: velocity rates {ru:?} pressure rates {rp:?}",
                opts.method
            );
            assert!(ru.iter().all(|&r| r > 2.7), "velocity rates {ru:?}");
            assert!(rp.iter().all(|&r| r > 1.8), "pressure rates {rp:?}");
        }
    }

    #[test]
    fn verification_cases_pass() {
        let checks = verification_cases();
        for c in &checks {
            println!(
                "{} | {} | {:.3e} | {} | {}",
                c.case, c.quantity, c.computed, c.tolerance, c.pass
            );
        }
        assert!(checks.len() >= 12);
        assert!(checks.iter().all(|c| c.pass));
    }
}
