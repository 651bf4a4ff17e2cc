//! `depsim params`: the dimensionless groups of [`depsim::params`] for every particle of a
//! scenario, as a table or JSON.

use crate::app::{load_scenario, AppError};
use depsim::params::groups;
use std::path::PathBuf;

/// `depsim params SCENARIO [--json]`.
pub fn run(scenario: Option<PathBuf>, json: bool) -> Result<(), AppError> {
    let (sc, _) = load_scenario(scenario.as_deref(), depsim::scenario::DEFAULT_RUN_SCENARIO)?;
    let (e0, l, g) = groups(&sc);
    if json {
        let v = serde_json::json!({"E0": e0, "L": l, "particles": g});
        println!("{}", serde_json::to_string_pretty(&v).expect("serialise"));
        return Ok(());
    }
    println!(
        "{}: E0 = {:.4e} V/m (largest voltage difference / L), L = Lx = {:.4e} m, f = {} Hz",
        sc.title, e0, l, sc.field.frequency
    );
    println!("  id      beta         U* [m/s]   Re         P1         P2         P3         P4         PE         L/a");
    for p in &g {
        println!(
            "  {:<4} {:>+10.4e} {:>10.4e} {:>10.4e} {:>10.4e} {:>10.4e} {:>10.4e} {:>10.4e} {:>10.4e} {:>8.2}",
            p.id, p.beta, p.u_star, p.re, p.p1, p.p2, p.p3, p.p4, p.pe, p.l_over_a
        );
    }
    if g.iter().any(|p| p.beta < 0.0) {
        println!("  (beta < 0: negative DEP; the groups use |beta|)");
    }
    Ok(())
}
