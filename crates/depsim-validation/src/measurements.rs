//! Measurements behind documented choices: what `depsim bench --measure NAME` runs. They
//! check nothing (a measurement that meets a requirement it states reports an error when
//! it misses it); their numbers are recorded in docs/VALIDATION.md and docs/BENCHMARKS.md.

use crate::force_cases::{linear_field_problem, pair_in_uniform_field, rel_err, PAIR_TABLE};
use crate::verification::block_iterations;
use depsim::electrostatics::ac::{BlockPreconditioner, GmresParams};
use depsim::forces::{mst_on_sphere, mst_radius, FieldSample, MstOptions, SphereRule};
use depsim::linalg::vec3::dot;
use std::io::Write;
use std::time::Instant;

/// One named measurement.
pub struct Measurement {
    /// The name `depsim bench --measure` takes.
    pub name: &'static str,
    /// What it measures and how long it takes here (2 cores).
    pub what: &'static str,
    /// Run it, writing its table to `out`.
    pub run: fn(&mut dyn Write) -> Result<(), String>,
}

/// A write error as the measurements' error text.
pub fn io_error(e: std::io::Error) -> String {
    format!("writing the measurement: {e}")
}

/// The measurements of this crate.
pub const MEASUREMENTS: &[Measurement] = &[
    Measurement {
        name: "mst-radius-rule",
        what: "MST error of a sphere in a linear field against the stress-surface radius, the \
               sphere rule and the field sample (recovered or raw), 16-24 cells (a minute)",
        run: mst_radius_rule,
    },
    Measurement {
        name: "mst-convergence",
        what: "MST error against the mesh (linear field, 16-40 cells) and the pair force against \
               the body-fitted table for three pair meshes (minutes)",
        run: mst_convergence,
    },
    Measurement {
        name: "mst-high-contrast",
        what: "the real solver's MST at the contrast of the shelled cell at 1 MHz (eps_p/eps_c = \
               35.5) at a/h = 3.2 and 4.8 (seconds)",
        run: mst_high_contrast,
    },
    Measurement {
        name: "ac-block-preconditioners",
        what:
            "GMRES iterations of the complex potential against the mesh and the loss tangent \
               for PRESB with one and two V-cycles and the block-diagonal preconditioner (a minute)",
        run: ac_block_preconditioners,
    },
    Measurement {
        name: "reference2d-table",
        what: "the 2D reference's Validate quality against its Test quality: error estimates and \
               the field at six points of the side-wall and cage devices (seconds)",
        run: crate::reference2d::validate_table,
    },
    Measurement {
        name: "reference2d-orders",
        what: "observed orders of the 2D reference's Richardson sequence on grids L/40 .. L/2560 \
               (minutes)",
        run: crate::reference2d::orders_table,
    },
];

/// The linear-field sphere (eps_p/eps_c = 4, eps_c = 2) on n^3 cells: the MST error against
/// the dipole force for stress-surface radii 1 + 0.75 frac (a), rules of 6-24 points, and the
/// recovered or raw field.
fn mst_radius_rule(out: &mut dyn Write) -> Result<(), String> {
    for n in [16usize, 20, 24] {
        let (es, p, exact) = linear_field_problem(n, 4.0, 2.0, 1.0).map_err(|e| e.to_string())?;
        let field = es.field();
        for how in [FieldSample::Recovered, FieldSample::Raw] {
            for frac in [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0] {
                let mut line = format!("n={n} {how:?} R/a={:.3}:", 1.0 + frac * 0.75);
                for rn in [6, 8, 12, 16, 24] {
                    let rule = SphereRule::gauss_product(rn).map_err(|e| e.to_string())?;
                    let r = mst_radius(&[p], 0, [1.0; 3], frac);
                    let (f, _) = mst_on_sphere(&field, 2.0, p.center, r, &rule, how)
                        .map_err(|e| e.to_string())?;
                    line += &format!(" {rn}:{:.2e}", rel_err(f, exact));
                }
                writeln!(out, "{line}").map_err(io_error)?;
            }
        }
    }
    Ok(())
}

/// The MST error of the linear-field sphere against the mesh (signed along the exact force and
/// as a vector), then the pair of spheres against the body-fitted table's second row.
fn mst_convergence(out: &mut dyn Write) -> Result<(), String> {
    for n in [16usize, 24, 32, 40] {
        let (es, p, exact) = linear_field_problem(n, 4.0, 2.0, 1.0).map_err(|e| e.to_string())?;
        let field = es.field();
        let rule = SphereRule::gauss_product(12).map_err(|e| e.to_string())?;
        let mut line = format!("linear n={n} a/h={:.1}:", 0.2 * n as f64);
        for frac in [0.6, 0.8, 1.0] {
            let r = mst_radius(&[p], 0, [1.0; 3], frac);
            let (f, _) = mst_on_sphere(&field, 2.0, p.center, r, &rule, FieldSample::Recovered)
                .map_err(|e| e.to_string())?;
            let proj = dot(f, exact) / dot(exact, exact) - 1.0;
            line += &format!(
                " frac {frac}: signed {proj:+.3e} vec {:.3e};",
                rel_err(f, exact)
            );
        }
        writeln!(out, "{line}").map_err(io_error)?;
    }
    for (cpr, bx) in [(4usize, 6usize), (4, 8), (6, 6)] {
        let t = Instant::now();
        let r = pair_in_uniform_field(4.0, 1.0, true, cpr, bx, &MstOptions::shell())
            .map_err(|e| e.to_string())?;
        writeln!(
            out,
            "pair 4/1.0 par cpr={cpr} box={bx}: {:?} exact {} ({:.1} s)",
            r,
            PAIR_TABLE[1].2,
            t.elapsed().as_secs_f64()
        )
        .map_err(io_error)?;
    }
    Ok(())
}

/// The real (DC) solver at the contrast of the shelled cell at 1 MHz (Re K = 0.917): its MST
/// error at a/h = 3.2 and 4.8, to set beside the complex case's.
fn mst_high_contrast(out: &mut dyn Write) -> Result<(), String> {
    for n in [16, 24] {
        let (es, p, exact) = linear_field_problem(n, 35.5, 1.0, 1.0).map_err(|e| e.to_string())?;
        let field = es.field();
        let rule = SphereRule::gauss_product(12).map_err(|e| e.to_string())?;
        let r = mst_radius(&[p], 0, [1.0; 3], 1.0);
        let (f, _) = mst_on_sphere(&field, 1.0, p.center, r, &rule, FieldSample::Recovered)
            .map_err(|e| e.to_string())?;
        writeln!(
            out,
            "real, eps_p/eps_c = 35.5 (beta {:.3}), n = {n}: F_z / exact_z = {:.4}",
            p.beta,
            f[2] / exact[2]
        )
        .map_err(io_error)?;
    }
    Ok(())
}

/// GMRES iterations of the complex potential (exact potential on the box) on 8-32 cells for
/// loss tangents 0 .. 1e3, for three block preconditioners, with the wall time of each.
fn ac_block_preconditioners(out: &mut dyn Write) -> Result<(), String> {
    let tans = [0.0, 0.1, 1.0, 10.0, 100.0, 1e3];
    let ns = [8, 16, 24, 32];
    for (name, g) in [
        ("PRESB, 1 V-cycle", GmresParams::default()),
        (
            "PRESB, 2 V-cycles",
            GmresParams {
                vcycles: 2,
                ..Default::default()
            },
        ),
        (
            "block diagonal, 1 V-cycle",
            GmresParams {
                preconditioner: BlockPreconditioner::BlockDiagonal,
                ..Default::default()
            },
        ),
    ] {
        let t = Instant::now();
        let rows = block_iterations(&ns, &tans, g)?;
        writeln!(
            out,
            "{name}: tangents {tans:?}: {rows:?} ({:.1} s)",
            t.elapsed().as_secs_f64()
        )
        .map_err(io_error)?;
    }
    Ok(())
}
