//! The `depsim` binary as a user meets it: exit statuses, JSON on standard output, the output
//! folder, and bad input refused with nothing written.

use std::path::{Path, PathBuf};
use std::process::Command;

fn depsim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_depsim"))
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("depsim-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small cage scenario (16x8x16 cells) so the tests stay quick.
fn small_cage(dir: &Path) -> PathBuf {
    let src = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/scenarios/cage.toml"))
        .unwrap();
    let src = src.replace("cells = [32, 16, 32]", "cells = [16, 8, 16]");
    let p = dir.join("small.toml");
    std::fs::write(&p, src).unwrap();
    p
}

#[test]
fn field_json_is_the_only_stdout_and_files_are_written() {
    let d = scratch("json");
    let sc = small_cage(&d);
    let out = d.join("out");
    let o = depsim()
        .args([
            "field",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--json",
            "--probe",
            "5e-4,2.5e-4,5e-4",
            "--probe",
            "3e-4,2.5e-4,3e-4",
        ])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("stdout is JSON and nothing else");
    let probes = v["probes"].as_array().unwrap();
    assert_eq!(probes.len(), 2);
    // The cage centre: |E| vanishes by symmetry (the particle is off-centre, so only nearly).
    let centre = probes[0]["abs_e"].as_f64().unwrap();
    let other = probes[1]["abs_e"].as_f64().unwrap();
    assert!(centre < 0.05 * other, "centre {centre}, other {other}");
    assert_eq!(v["solve"]["dofs"].as_u64().unwrap(), 33 * 17 * 33);
    for f in ["field.vtu", "log_e.png", "grad_e2.png", "field.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // A second run into the same folder is refused (exit 2) and leaves it as it was.
    let before = std::fs::metadata(out.join("field.vtu"))
        .unwrap()
        .modified()
        .unwrap();
    let o = depsim()
        .args([
            "field",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    assert_eq!(
        std::fs::metadata(out.join("field.vtu"))
            .unwrap()
            .modified()
            .unwrap(),
        before
    );
}

#[test]
fn bad_scenario_exits_2_names_the_key_and_writes_nothing() {
    let d = scratch("bad");
    let sc = small_cage(&d);
    let src = std::fs::read_to_string(&sc)
        .unwrap()
        .replace("radius = 0.05e-3", "radius = -0.05e-3");
    let bad = d.join("bad.toml");
    std::fs::write(&bad, src).unwrap();
    let out = d.join("out");
    let o = depsim()
        .args([
            "field",
            bad.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("particles[0].radius"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!out.exists(), "nothing may be written on bad input");
}

#[test]
fn probe_outside_the_box_is_refused() {
    let d = scratch("probe");
    let sc = small_cage(&d);
    let out = d.join("out");
    let o = depsim()
        .args([
            "field",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--probe",
            "2e-3,1e-4,1e-4",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("outside the box"));
    assert!(!out.exists());
    let o = depsim()
        .args([
            "field",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--probe",
            "1,2",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn unknown_validation_case_is_bad_input() {
    let o = depsim()
        .args(["validate", "no-such-case"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("allowed"));
}

#[test]
fn validate_runs_a_case_and_prints_the_table() {
    let o = depsim()
        .args(["validate", "p2-interpolation", "manufactured"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("| case |") && s.contains("0 failed"), "{s}");
}

#[test]
fn every_command_has_help() {
    for c in [
        vec!["--help"],
        vec!["field", "--help"],
        vec!["validate", "--help"],
        vec!["bench", "--help"],
    ] {
        let o = depsim().args(&c).output().unwrap();
        assert!(o.status.success());
        assert!(!o.stdout.is_empty());
    }
}
