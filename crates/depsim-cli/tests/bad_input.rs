//! The corpus of bad scenario files (crates/depsim-cli/tests/bad_scenarios/*.toml): every one must be refused by
//! `depsim field` and `depsim run` with exit status 2, one line on standard error that names
//! the key path (its first line says `# expect: <text>`), no panic, and no output folder. A
//! file whose second line is `# commands: run` is checked with `depsim run` only: the limits
//! of a time-dependent run (time step against the motion, Reynolds number, step count) do not
//! concern a field solve.

use std::path::PathBuf;
use std::process::Command;

fn corpus() -> Vec<PathBuf> {
    let dir = PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/tests/bad_scenarios"));
    let mut v: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    v.sort();
    v
}

/// A corpus file as text for its header lines: some files hold invalid UTF-8 on purpose.
fn header_text(f: &std::path::Path) -> String {
    String::from_utf8_lossy(&std::fs::read(f).unwrap()).into_owned()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("depsim-bad-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn the_corpus_has_at_least_80_files_each_with_an_expectation() {
    let files = corpus();
    assert!(files.len() >= 80, "{} files", files.len());
    for f in &files {
        let src = header_text(f);
        assert!(src.starts_with("# expect: "), "{}", f.display());
    }
}

#[test]
fn every_bad_scenario_is_refused_cleanly_by_field_and_run() {
    let d = scratch("corpus");
    let mut failures = Vec::new();
    for f in corpus() {
        let src = header_text(&f);
        let expect = src
            .lines()
            .next()
            .unwrap()
            .trim_start_matches("# expect: ")
            .trim()
            .to_string();
        let commands: Vec<&str> = match src.lines().nth(1) {
            Some(l) if l.starts_with("# commands: ") => l["# commands: ".len()..]
                .split(',')
                .map(str::trim)
                .collect(),
            _ => vec!["field", "run"],
        };
        for cmd in commands {
            let out = d.join(format!(
                "{}-{cmd}",
                f.file_stem().unwrap().to_string_lossy()
            ));
            let o = Command::new(env!("CARGO_BIN_EXE_depsim"))
                .args([cmd, f.to_str().unwrap(), "--out", out.to_str().unwrap()])
                .env("DEPSIM_MAX_MEMORY_GB", "1")
                .env("RUST_BACKTRACE", "1")
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&o.stderr).to_string();
            let lines: Vec<&str> = err.lines().filter(|l| !l.starts_with("warning:")).collect();
            let ok = o.status.code() == Some(2)
                && lines.len() == 1
                && lines[0].starts_with("error: ")
                && err.contains(&expect)
                && !err.contains("panicked")
                && !out.exists();
            if !ok {
                failures.push(format!(
                    "{} ({cmd}): status {:?}, out exists {}, stderr:\n{err}",
                    f.display(),
                    o.status.code(),
                    out.exists()
                ));
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn electrodes_all_at_one_voltage_is_a_warning_not_an_error() {
    let d = scratch("same-voltage");
    let src = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scenarios/cage.toml"
    ))
    .unwrap()
    .replace("cells = [32, 16, 32]", "cells = [8, 4, 8]")
    .replace("radius = 0.05e-3", "radius = 0.15e-3")
    .replace(
        "center = [0.35e-3, 0.25e-3, 0.40e-3]",
        "center = [0.5e-3, 0.25e-3, 0.5e-3]",
    )
    .replace("voltage = -518.0", "voltage = 518.0");
    let p = d.join("same.toml");
    std::fs::write(&p, src).unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_depsim"))
        .args([
            "field",
            p.to_str().unwrap(),
            "--out",
            d.join("out").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    assert!(
        err.contains("warning: all 4 electrodes are at the same voltage"),
        "{err}"
    );
}
