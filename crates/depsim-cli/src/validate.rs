//! `depsim validate`: runs the cases of [`depsim_validation::validate`] and prints computed vs
//! reference, tolerance and pass/fail (the table recorded in docs/VALIDATION.md).

use crate::app::AppError;
use depsim_validation::validate::{run_case, table, CASES, FULL_CASES};
use std::time::Instant;

/// `depsim validate [CASE]... [--json]`.
pub fn run(cases: &[String], json: bool, full: bool) -> Result<(), AppError> {
    let names: Vec<String> = if cases.is_empty() {
        CASES
            .iter()
            .chain(if full { &FULL_CASES[..] } else { &[] })
            .map(|s| s.to_string())
            .collect()
    } else {
        cases.to_vec()
    };
    for n in &names {
        if !CASES.contains(&n.as_str()) && !FULL_CASES.contains(&n.as_str()) {
            return Err(AppError::input(format!(
                "validate: unknown case `{n}`; allowed: {}, and with --full or by name: {}",
                CASES.join(", "),
                FULL_CASES.join(", ")
            )));
        }
    }
    let mut all = vec![];
    let mut timings = vec![];
    for n in &names {
        let t = Instant::now();
        eprintln!("validate: running {n} ...");
        let checks = run_case(n).map_err(|e| AppError::failed(format!("case {n}: {e}")))?;
        let secs = t.elapsed().as_secs_f64();
        eprintln!(
            "validate: {n}: {} checks, {} failed, {secs:.1} s",
            checks.len(),
            checks.iter().filter(|c| !c.pass).count()
        );
        for c in &checks {
            eprintln!(
                "  {} | {}: {:.6e} (reference {:.6e}, {} {:.3e}, tolerance {}) {}",
                c.case,
                c.quantity,
                c.computed,
                c.reference,
                c.measure,
                c.error,
                c.tolerance,
                if c.pass { "pass" } else { "FAIL" }
            );
        }
        timings.push((n.clone(), secs));
        all.extend(checks);
    }
    let failed = all.iter().filter(|c| !c.pass).count();
    if json {
        let j = serde_json::json!({"checks": all, "seconds": timings, "failed": failed});
        println!("{}", serde_json::to_string_pretty(&j).unwrap());
    } else {
        print!("{}", table(&all));
        println!(
            "\n{} checks, {} passed, {} failed",
            all.len(),
            all.len() - failed,
            failed
        );
    }
    if failed > 0 {
        return Err(AppError::failed(format!(
            "{failed} validation check(s) failed"
        )));
    }
    Ok(())
}
