//! `depsim params`: the dimensionless groups of [`depsim::params`] for every particle of a
//! scenario and its electrodes (`[[electrode_arrays]]` expanded), as a table or JSON.

use crate::app::{load_scenario, AppError};
use depsim::params::groups;
use std::path::PathBuf;

/// `depsim params SCENARIO [--json]`.
pub fn run(scenario: Option<PathBuf>, json: bool) -> Result<(), AppError> {
    let (sc, _) = load_scenario(scenario.as_deref(), depsim::scenario::DEFAULT_RUN_SCENARIO)?;
    let (e0, l, g) = groups(&sc);
    if json {
        let v = serde_json::json!({"E0": e0, "L": l, "particles": g, "electrodes": sc.electrodes});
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
    // Every electrode the potential sees, [[electrode_arrays]] expanded (after the plain
    // [[electrodes]], in order).
    println!(
        "  electrodes ({}; [[electrode_arrays]] expanded after [[electrodes]]):",
        sc.electrodes.len()
    );
    println!("  id    wall  x [m]                     y [m]                     z [m]                     V [V]       phase [deg]");
    for (i, e) in sc.electrodes.iter().enumerate() {
        let r = |k: usize| format!("[{:.4e}, {:.4e}]", e.extent[k][0], e.extent[k][1]);
        println!(
            "  {i:<5} {:<5} {:<25} {:<25} {:<25} {:>+10.4e} {:>8.2}",
            e.wall.name(),
            r(0),
            r(1),
            r(2),
            e.voltage,
            e.phase_deg
        );
    }
    Ok(())
}
