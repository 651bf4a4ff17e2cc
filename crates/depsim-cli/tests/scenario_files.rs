//! Every scenario file shipped in scenarios/ (and scenarios/paper/) parses, and each paper case
//! says what the paper found, which voltage was chosen and why, and how long it takes here;
//! each is within the limits a run checks (crates/depsim/src/limits.rs).

use std::path::PathBuf;

#[test]
fn every_shipped_scenario_parses_and_paper_cases_document_themselves() {
    let root = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios"));
    let mut n = 0;
    let mut paper = 0;
    for dir in [root.clone(), root.join("paper")] {
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_none_or(|x| x != "toml") {
                continue;
            }
            let src = std::fs::read_to_string(&p).unwrap();
            let sc = match depsim::scenario::Scenario::from_toml_str(&src) {
                Ok(sc) => sc,
                Err(e) => panic!("{}: {e}", p.display()),
            };
            // Within what a run resolves, without --allow-long.
            if let Err(r) = depsim::limits::check_run(&sc) {
                panic!("{}: {}", p.display(), r.message);
            }
            if let Err(r) = depsim::limits::check_steps(&sc, false) {
                panic!("{}: {}", p.display(), r.message);
            }
            let h = depsim::limits::smallest_cell(&sc);
            if let Some(s) = depsim::limits::speed_scales(&sc).first() {
                eprintln!(
                    "{}: {} = {:.3e} m/s, {:.4} cells per step",
                    p.display(),
                    s.what,
                    s.speed,
                    s.speed * sc.time.dt / h
                );
            }
            n += 1;
            if dir.ends_with("paper") {
                paper += 1;
                for needle in [
                    "# Paper Fig.",
                    "The paper's result:",
                    "# Voltage V =",
                    "Run time here",
                ] {
                    assert!(src.contains(needle), "{}: no `{needle}`", p.display());
                }
            }
        }
    }
    assert!(n >= 20, "{n} scenario files");
    // 3a, 3d, 6a-d, 7a-d, and 9, 10, 11 each as MST and PD; 6c perturbed off its mirror plane;
    // 7a at the radius of the paper's printed P4.
    assert_eq!(paper, 18);
}

#[test]
fn every_shipped_sweep_expands_into_valid_scenarios() {
    let dir = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scenarios/sweeps"
    ));
    let mut n = 0;
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_none_or(|x| x != "toml") {
            continue;
        }
        let (_, runs) = match depsim_cli::sweep::expand(&p) {
            Ok(r) => r,
            Err(e) => panic!("{}: {}", p.display(), e.message),
        };
        assert!(!runs.is_empty(), "{}", p.display());
        let src = std::fs::read_to_string(&p).unwrap();
        assert!(
            src.starts_with('#') && src.contains("Expected"),
            "{}: no header",
            p.display()
        );
        n += 1;
    }
    assert!(n >= 1);
}
