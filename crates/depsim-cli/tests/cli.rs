//! The `depsim` binary as a user meets it: exit statuses, JSON on standard output, the output
//! folder, and bad input refused with nothing written.

use std::path::{Path, PathBuf};
use std::process::Command;

fn depsim() -> Command {
    Command::new(env!("CARGO_BIN_EXE_depsim"))
}

/// Run the binary with `args`, capturing its output.
fn run(args: &[&str]) -> std::process::Output {
    depsim().args(args).output().unwrap()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("depsim-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small cage scenario (16x8x16 cells) so the tests stay quick.
fn small_cage(dir: &Path) -> PathBuf {
    let src = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scenarios/cage.toml"
    ))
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
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--probe",
        "5e-4,2.5e-4,5e-4",
        "--probe",
        "3e-4,2.5e-4,3e-4",
    ]);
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
    // Both force models for the particle; a single particle has no pair force, and the MST
    // and point-dipole forces point the same way (pDEP towards the nearest electrode edge).
    let p = &v["particles"][0];
    let mst: Vec<f64> = p["force_mst"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let pd: Vec<f64> = p["force_pd"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let pair: Vec<f64> = p["force_pd_pair"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!(pair.iter().all(|x| *x == 0.0));
    let dot: f64 = mst.iter().zip(&pd).map(|(a, b)| a * b).sum();
    let nm = mst.iter().map(|a| a * a).sum::<f64>().sqrt();
    let np = pd.iter().map(|a| a * a).sum::<f64>().sqrt();
    assert!(nm > 0.0 && dot > 0.9 * nm * np, "mst {mst:?} pd {pd:?}");
    assert!(p["torque_mst"].is_array() && p["pd_size_ratio"].is_number());
    for f in ["field.vtu", "log_e.png", "grad_e2.png", "field.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // A second run into the same folder is refused (exit 2) and leaves it as it was.
    let before = std::fs::metadata(out.join("field.vtu"))
        .unwrap()
        .modified()
        .unwrap();
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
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
    let o = run(&[
        "field",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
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
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--probe",
        "2e-3,1e-4,1e-4",
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("outside the box"));
    assert!(!out.exists());
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--probe",
        "1,2",
    ]);
    assert_eq!(o.status.code(), Some(2));
}

#[test]
fn unknown_validation_case_is_bad_input() {
    let o = run(&["validate", "no-such-case"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("allowed"));
}

#[test]
fn validate_runs_a_case_and_prints_the_table() {
    let o = run(&["validate", "p2-interpolation", "manufactured"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("| case |") && s.contains("0 failed"), "{s}");
}

#[test]
fn bench_measure_lists_runs_and_refuses_unknown_names() {
    let o = run(&["bench", "--measure", "list"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    for name in [
        "multigrid-poisson",
        "patch-mst-growth",
        "reference2d-orders",
    ] {
        assert!(s.lines().any(|l| l.starts_with(name)), "{s}");
    }
    let o = run(&["bench", "--measure", "no-such"]);
    assert_eq!(o.status.code(), Some(2));
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        e.contains("--measure no-such") && e.contains("multigrid-poisson"),
        "{e}"
    );
    // The V-cycle preconditions the 63^3 Poisson problem to 1e-8 in a handful of iterations,
    // independent of the mesh (6 here; a broken hierarchy takes hundreds or fails).
    let o = run(&["bench", "--measure", "multigrid-poisson"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    let it: usize = s
        .lines()
        .find_map(|l| l.strip_prefix("PCG to 1e-8: "))
        .and_then(|l| l.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{s}"));
    assert!((3..=12).contains(&it), "{s}");
}

#[test]
fn every_command_has_help() {
    for c in [
        vec!["--help"],
        vec!["field", "--help"],
        vec!["validate", "--help"],
        vec!["bench", "--help"],
        vec!["cm", "--help"],
        vec!["run", "--help"],
        vec!["params", "--help"],
        vec!["sweep", "--help"],
        vec!["compare", "--help"],
        vec!["convergence", "--help"],
    ] {
        let o = run(&c);
        assert!(o.status.success());
        assert!(!o.stdout.is_empty());
    }
    // The exit statuses the top-level help lists include the interrupt's.
    let top = String::from_utf8(run(&["--help"]).stdout).unwrap();
    for code in ["0 success", "1 a check", "2 bad input", "130 interrupted"] {
        assert!(
            top.contains(code),
            "--help must list exit status {code}: {top}"
        );
    }
    assert!(!top.contains("later versions"), "{top}");
}

/// Warnings go to standard error, results to standard output: a particle whose surface starts
/// 0.3 cells from wall x- has its MST force under-resolved, and the run says so on stderr only.
#[test]
fn run_warnings_go_to_stderr() {
    let d = scratch("stderr-only");
    let sc = cage_scenario(
        &d.join("wall.toml"),
        "one particle next to wall x-",
        "[16, 8, 16]",
        "end = 4.0e-4",
        "every = 4\ncheckpoint_every = 5",
        &[cage_particle([0.12e-3, 0.25e-3, 0.5e-3], 0.0)],
    );
    let out = d.join("out");
    let o = run_into(&sc, &out, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(stderr.contains("warning: in 2 step(s)"), "{stderr}");
    assert!(!stdout.contains("warning"), "{stdout}");
    assert!(stdout.contains("; wrote"), "{stdout}");
}

/// The cell of the dielectric tests: cytoplasm in a 5 nm membrane, radius 5 um, in a dilute
/// electrolyte, given on the command line.
const CELL: &[&str] = &[
    "cm",
    "--permittivity",
    "60",
    "--conductivity",
    "0.5",
    "--radius",
    "5e-6",
    "--shell",
    "5e-9,8.7,1e-8",
    "--medium-permittivity",
    "78",
    "--medium-conductivity",
    "0.01",
    "--points",
    "120",
];

#[test]
fn cm_json_is_the_only_stdout_and_files_are_written() {
    let d = scratch("cm-json");
    let out = d.join("out");
    let o = depsim()
        .args(CELL)
        .args(["--out", out.to_str().unwrap(), "--json"])
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("stdout is JSON and nothing else");
    let x: Vec<f64> = v["crossovers_hz"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    assert_eq!(x.len(), 2, "{x:?}");
    assert!(
        (1e4..1e5).contains(&x[0]) && (1e7..1e9).contains(&x[1]),
        "{x:?}"
    );
    assert_eq!(v["f"].as_array().unwrap().len(), 120);
    assert_eq!(v["re_k"].as_array().unwrap().len(), 120);
    assert_eq!(v["particle"]["shells"].as_array().unwrap().len(), 1);
    assert!((v["limits"]["dc"].as_f64().unwrap() + 0.5).abs() < 1e-3);
    let csv = std::fs::read_to_string(out.join("cm.csv")).unwrap();
    assert_eq!(csv.lines().next(), Some("f,re_k,im_k"));
    assert_eq!(csv.lines().count(), 121);
    let png = std::fs::read(out.join("cm.png")).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(out.join("cm.json").is_file());
    // Not again into the same folder without --overwrite; with it, yes.
    let o = depsim()
        .args(CELL)
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&o.stderr).contains("--overwrite"));
    let o = depsim()
        .args(CELL)
        .args(["--out", out.to_str().unwrap(), "--overwrite"])
        .output()
        .unwrap();
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("crossovers (Re K = 0)"), "{text}");
}

#[test]
fn cm_reads_shells_of_a_scenario_particle() {
    let d = scratch("cm-scenario");
    let sc = small_cage(&d);
    let src = std::fs::read_to_string(&sc)
        .unwrap()
        .replace("conductivity = 0.0", "conductivity = 0.01")
        .replace("permittivity = 1.0", "permittivity = 78.0");
    let src = format!(
        "{src}\n[[particles.shells]]\nthickness = 1e-6\npermittivity = 8.7\nconductivity = 1e-8\n"
    );
    let p = d.join("shelled.toml");
    std::fs::write(&p, src).unwrap();
    let out = d.join("out");
    let o = run(&[
        "cm",
        p.to_str().unwrap(),
        "--particle",
        "0",
        "--json",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["particle"]["shells"][0]["thickness"].as_f64(), Some(1e-6));
    assert_eq!(v["medium"]["conductivity"].as_f64(), Some(0.01));
    assert!(out.join("cm.png").is_file());
    // an unknown key inside a shell is refused with the key path and a suggestion
    let bad = d.join("bad.toml");
    let text = std::fs::read_to_string(&p)
        .unwrap()
        .replace("thickness = 1e-6", "thicknes = 1e-6");
    std::fs::write(&bad, text).unwrap();
    let out2 = d.join("out2");
    let o = run(&["cm", bad.to_str().unwrap(), "--out", out2.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("particles[0].shells[0].thicknes")
            && err.contains("did you mean \"thickness\""),
        "{err}"
    );
    assert!(!out2.exists());
}

#[test]
fn cm_bad_input_exits_2_and_writes_nothing() {
    let d = scratch("cm-bad");
    let out = d.join("out");
    for args in [
        vec!["cm", "--particle", "3"],
        vec!["cm", "--fmin", "1e6", "--fmax", "1e3"],
        vec!["cm", "--fmin", "-1"],
        vec!["cm", "--points", "1"],
        vec!["cm", "--conductivity", "0.1"],
        vec!["cm", "--permittivity", "2", "--shell", "1e-9,8"],
        vec![
            "cm",
            "--permittivity",
            "2",
            "--radius",
            "1e-6",
            "--shell",
            "x",
        ],
        vec!["cm", "--permittivity", "2", "--medium-conductivity", "-1"],
        vec!["cm", "--permittivity", "nan"],
        vec!["cm", "no-such-file.toml"],
    ] {
        let o = depsim()
            .args(&args)
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("error"), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(o.stdout.is_empty(), "{args:?}");
        assert!(
            !out.exists(),
            "{args:?}: nothing may be written on bad input"
        );
    }
}

#[test]
fn field_runs_the_electrorotation_scenario_with_the_json_schema_and_a_torque_along_y() {
    let d = scratch("er");
    let src = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scenarios/electrorotation.toml"
    ))
    .unwrap();
    let src = src.replace("cells = [32, 16, 32]", "cells = [16, 8, 16]");
    let sc = d.join("er.toml");
    std::fs::write(&sc, src).unwrap();
    let out = d.join("out");
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--json",
        "--probe",
        "3e-4,2.5e-4,5e-4",
    ]);
    assert!(
        o.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is JSON");
    let p = &v["particles"][0];
    for key in [
        "force_mst",
        "torque_mst",
        "force_pd",
        "force_pd_dep",
        "force_pd_pair",
    ] {
        assert_eq!(p[key].as_array().map(|a| a.len()), Some(3), "{key}");
    }
    let t: Vec<f64> = p["torque_mst"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let tpd = p["torque_pd"][1].as_f64().unwrap();
    // co-field rotation (Im K < 0) about +y; MST and PD within 10 % on this coarse mesh
    assert!(
        t[1] > 0.0 && (t[1] / tpd - 1.0).abs() < 0.1,
        "{t:?} vs {tpd}"
    );
    assert!(t[0].abs() + t[2].abs() < 1e-6 * t[1]);
    let probe = &v["probes"][0];
    assert!(probe["E_im"].as_array().is_some() && probe["phi_im"].as_f64().is_some());
    assert!(out.join("field.vtu").exists());
}

#[test]
fn conduction_at_dc_is_refused_with_exit_2_and_nothing_written() {
    let d = scratch("dc-cond");
    let sc = small_cage(&d);
    let src = std::fs::read_to_string(&sc).unwrap().replace(
        "conductivity = 0.0                   # S/m",
        "conductivity = 0.01",
    );
    assert!(src.contains("conductivity = 0.01"));
    let bad = d.join("dc.toml");
    std::fs::write(&bad, src).unwrap();
    let out = d.join("out");
    let o = run(&[
        "field",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("fluid.conductivity") && err.contains("DC"),
        "{err}"
    );
    assert!(!out.exists(), "nothing may be written on bad input");
}

/// A sphere settling under gravity in a closed box, no field: a few steps of `depsim run`.
#[test]
fn run_without_a_field_writes_trajectories_snapshots_and_summary() {
    let d = scratch("run");
    let sc = d.join("settle.toml");
    std::fs::write(
        &sc,
        "title = \"settling sphere, no field\"\n\
         [domain]\nsize = [1.0e-3, 1.0e-3, 1.0e-3]\ncells = [6, 6, 6]\n\
         [fluid]\ndensity = 1000.0\nviscosity = 1.0e-3\n\
         [[particles]]\ncenter = [0.5e-3, 0.5e-3, 0.6e-3]\nradius = 0.2e-3\ndensity = 2000.0\npermittivity = 2.0\n\
         [gravity]\nacceleration = [0.0, 0.0, -9.81]\n\
         [time]\ndt = 4.0e-4\nend = 1.6e-3\n\
         [solver]\nforce = \"none\"\n[output]\nevery = 2\n",
    )
    .unwrap();
    let out = d.join("out");
    let o = run(&[
        "run",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(0), "{err}");
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows[0], "t,id,x,y,z,u,v,w,wx,wy,wz,fx,fy,fz");
    assert_eq!(rows.len(), 1 + 5, "{csv}");
    // It sinks: z decreases, w < 0.
    let last: Vec<f64> = rows[5].split(',').map(|v| v.parse().unwrap()).collect();
    assert!(last[4] < 0.6e-3 && last[7] < 0.0, "{csv}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["status"], "completed");
    assert_eq!(summary["steps"], 4);
    assert!(out.join("flow.pvd").exists() && out.join("flow_000004.vtu").exists());
    for png in ["trajectory.png", "z_t.png", "w_t.png"] {
        let b = std::fs::read(out.join(png)).unwrap();
        assert!(b.starts_with(b"\x89PNG"), "{png}");
    }
    // The folder is not reused without --overwrite.
    let o = run(&[
        "run",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ]);
    assert_eq!(o.status.code(), Some(2));
}

/// The DEP cage on 8x4x8 cells with two particles, MST force (the potential is re-solved,
/// warm-started, every step), 12 steps, snapshots every 4, checkpoints every 5: about a second
/// a run here.
fn tiny_mst_cage(dir: &Path) -> PathBuf {
    cage_scenario(
        &dir.join("tiny.toml"),
        "tiny cage, two particles, MST",
        "[8, 4, 8]",
        "end = 2.4e-3",
        "every = 4\ncheckpoint_every = 5",
        &[
            cage_particle([0.30e-3, 0.25e-3, 0.38e-3], 0.0),
            cage_particle([0.68e-3, 0.25e-3, 0.64e-3], 0.0),
        ],
    )
}

/// The cage of scenarios/cage.toml (its box, fluid and four electrodes at +-518 V, the MST
/// force, dt = 2e-4 s) on `cells` cells with `particles` ([`cage_particle`]), written to `path`;
/// `time` and `output`: the lines of the [time] table after dt and of the [output] table.
fn cage_scenario(
    path: &Path,
    title: &str,
    cells: &str,
    time: &str,
    output: &str,
    particles: &[String],
) -> PathBuf {
    let electrode = |wall: &str, axis: &str, v: f64| {
        format!("[[electrodes]]\nwall = \"{wall}\"\n{axis} = [0.25e-3, 0.75e-3]\nvoltage = {v:?}\n")
    };
    let src = format!(
        "title = \"{title}\"\n\
         [domain]\nsize = [1.0e-3, 0.5e-3, 1.0e-3]\ncells = {cells}\n\
         [fluid]\ndensity = 1000.0\nviscosity = 1.0e-3\npermittivity = 1.0\n\
         {}{}{}{}{}\
         [time]\ndt = 2.0e-4\n{time}\n\
         [solver]\nforce = \"mst\"\n\
         [output]\n{output}\n",
        electrode("x-", "z", 518.0),
        electrode("x+", "z", 518.0),
        electrode("z-", "x", -518.0),
        electrode("z+", "x", -518.0),
        particles.concat(),
    );
    std::fs::write(path, src).unwrap();
    path.to_path_buf()
}

/// A particle of radius 0.1 mm, eps_p = 1.5, neutrally buoyant, at `center`, with an
/// external force `fz` along z (none when 0).
fn cage_particle(center: [f64; 3], fz: f64) -> String {
    let [x, y, z] = center;
    let mut p = format!(
        "[[particles]]\ncenter = [{x:e}, {y:e}, {z:e}]\nradius = 0.1e-3\ndensity = 1000.0\npermittivity = 1.5\n"
    );
    if fz != 0.0 {
        p += &format!("external_force = [0.0, 0.0, {fz:e}]\n");
    }
    p
}

/// `depsim convergence` on the tiny cage: 2 meshes x 2 time steps, the reference row is zero.
#[test]
fn convergence_runs_every_combination_and_tabulates_differences() {
    let d = scratch("convergence");
    let sc = tiny_mst_cage(&d);
    let out = d.join("conv");
    let o = run(&[
        "convergence",
        sc.to_str().unwrap(),
        "--cells",
        "8x4x8,10x4x10",
        "--dt",
        "4e-4,2e-4",
        "--out",
        out.to_str().unwrap(),
    ]);
    exits_with(&o, 0);
    let csv = std::fs::read_to_string(out.join("convergence.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 5, "{csv}");
    let reference = rows
        .iter()
        .find(|r| r.starts_with("10x4x10_dt2e-4"))
        .unwrap();
    assert!(reference.ends_with(",0e0,0e0,0e0,0e0"), "{reference}");
    // The others differ, but by less than a particle radius in this short run.
    for r in &rows[1..] {
        let v: f64 = r.rsplit(',').next().unwrap().parse().unwrap();
        assert!(v < 1.0, "{r}");
    }
    assert!(std::fs::read(out.join("x_t.png"))
        .unwrap()
        .starts_with(b"\x89PNG"));
    assert!(out.join("8x4x8_dt4e-4").join("scenario.toml").exists());
    // A time step that is not a number is refused before anything runs.
    let o = run(&[
        "convergence",
        sc.to_str().unwrap(),
        "--dt",
        "1e-4,fast",
        "--out",
        d.join("c2").to_str().unwrap(),
    ]);
    assert!(exits_with(&o, 2).contains("--dt"));
    assert!(!d.join("c2").exists());
}

/// `depsim convergence --runs` (the paper's design: not every combination) and `--resume`:
/// complete runs are reused, a missing one is run, the tables do not change; a case whose
/// scenario file was edited is refused.
#[test]
fn convergence_runs_given_pairs_and_resumes() {
    let d = scratch("convergence_runs");
    let sc = tiny_mst_cage(&d);
    let out = d.join("conv");
    let args = [
        "convergence",
        sc.to_str().unwrap(),
        "--runs",
        "8x4x8@4e-4,8x4x8@2e-4,10x4x10@4e-4",
        "--out",
        out.to_str().unwrap(),
    ];
    exits_with(&run(&args), 0);
    let csv = std::fs::read_to_string(out.join("convergence.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    // The reference is the finest mesh at its smallest time step.
    assert!(csv.contains("10x4x10_dt4e-4,0e0,0e0,0e0,0e0"), "{csv}");
    let pairs = std::fs::read_to_string(out.join("convergence_pairs.csv")).unwrap();
    let rows: Vec<&str> = pairs.lines().skip(1).collect();
    assert_eq!(rows.len(), 2, "{pairs}");
    assert!(rows[0].starts_with("8x4x8_dt4e-4,8x4x8_dt2e-4,"), "{pairs}");
    assert!(
        rows[1].starts_with("8x4x8_dt4e-4,10x4x10_dt4e-4,"),
        "{pairs}"
    );
    // Without --resume an existing study is refused; with it, a removed run is redone and the
    // others reused: the same tables.
    assert!(exits_with(&run(&args), 2).contains("--overwrite"));
    std::fs::remove_dir_all(out.join("8x4x8_dt2e-4").join("run")).unwrap();
    let mut resume = args.to_vec();
    resume.push("--resume");
    let o = run(&resume);
    exits_with(&o, 0);
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(log.contains("8x4x8_dt4e-4 (resuming"), "{log}");
    assert_eq!(
        std::fs::read_to_string(out.join("convergence.csv")).unwrap(),
        csv
    );
    assert_eq!(
        std::fs::read_to_string(out.join("convergence_pairs.csv")).unwrap(),
        pairs
    );
    // A case's scenario edited since: refused, naming the file.
    let f = out.join("10x4x10_dt4e-4").join("scenario.toml");
    let text = std::fs::read_to_string(&f).unwrap();
    std::fs::write(&f, text.replace("end = ", "# edited\nend = ")).unwrap();
    assert!(exits_with(&run(&resume), 2).contains("10x4x10_dt4e-4"));
}

/// `depsim compare`: MST against PD on the tiny cage; pictures and the table of both runs.
#[test]
fn compare_draws_two_runs_and_tabulates_them() {
    let d = scratch("compare");
    let sc = tiny_mst_cage(&d);
    let (a, b, c) = (d.join("mst"), d.join("pd"), d.join("cmp"));
    exits_with(&run_into(&sc, &a, &[]), 0);
    exits_with(&run_into(&sc, &b, &["--force", "pd"]), 0);
    let o = run(&[
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        c.to_str().unwrap(),
    ]);
    exits_with(&o, 0);
    let table = String::from_utf8_lossy(&o.stdout);
    assert!(
        table.contains("| MST (mst) | 0 |") && table.contains("| PD (pd) | 1 |"),
        "{table}"
    );
    for png in ["z_t.png", "w_t.png"] {
        assert!(std::fs::read(c.join(png)).unwrap().starts_with(b"\x89PNG"));
    }
    // One folder only, a missing one, a particle that does not exist: refused with status 2.
    exits_with(&run(&["compare", a.to_str().unwrap()]), 2);
    let missing = d.join("nothing");
    let o = run(&[
        "compare",
        a.to_str().unwrap(),
        missing.to_str().unwrap(),
        "--out",
        d.join("c2").to_str().unwrap(),
    ]);
    assert!(exits_with(&o, 2).contains("trajectories.csv"));
    let o = run(&[
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--particle",
        "7",
        "--out",
        d.join("c3").to_str().unwrap(),
    ]);
    assert!(exits_with(&o, 2).contains("--particle 7"));
    // One particle of each run, a marked velocity: drawn; a velocity that is not finite: refused.
    let o = run(&[
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--particle",
        "0",
        "--mark-w",
        "-1e-4",
        "--out",
        d.join("c4").to_str().unwrap(),
    ]);
    exits_with(&o, 0);
    assert!(std::fs::read(d.join("c4").join("w_t.png"))
        .unwrap()
        .starts_with(b"\x89PNG"));
    let o = run(&[
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--mark-w",
        "inf",
        "--out",
        d.join("c5").to_str().unwrap(),
    ]);
    assert!(exits_with(&o, 2).contains("--mark-w inf"));
}

/// Asserts the exit status (showing standard error if it is another) and returns standard error.
fn exits_with(o: &std::process::Output, code: i32) -> String {
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(code), "{err}");
    err
}

fn run_into(sc: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "run",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

fn summary_of(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

/// The files of `dir` with their bytes, sorted by name.
fn folder_contents(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<_> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (p.display().to_string(), std::fs::read(&p).unwrap())
        })
        .collect();
    v.sort();
    v
}

/// summary.json of a run folder without what may differ between an uninterrupted run and a
/// stopped and resumed one: the timings, the resume history, the resume command's folder.
fn summary_without_timings(out: &Path) -> serde_json::Value {
    let mut s = summary_of(out);
    let o = s.as_object_mut().unwrap();
    o.remove("seconds");
    o.remove("resumed_at_steps");
    o["checkpoint"].as_object_mut().unwrap().remove("resume");
    s
}

/// Two run folders hold the same run: the same files, each byte for byte (trajectories,
/// snapshots, pictures), summary.json without its timings, and the state in their final
/// checkpoints bit for bit (the header's timings and resume history may differ). Returns
/// the final checkpoint's step.
fn assert_same_run(a: &Path, b: &Path) -> usize {
    let names = |d: &Path| -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n != "summary.json" && n != "checkpoint.bin")
            .collect();
        v.sort();
        v
    };
    let files = names(a);
    assert_eq!(files, names(b), "{} and {}", a.display(), b.display());
    assert!(files.iter().any(|f| f.ends_with(".vtu")), "{files:?}");
    for f in &files {
        let (x, y) = (
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
        );
        assert!(
            x == y,
            "{f} differs between {} and {}",
            a.display(),
            b.display()
        );
    }
    assert_eq!(
        summary_without_timings(a),
        summary_without_timings(b),
        "summary.json of {} and {}",
        a.display(),
        b.display()
    );
    let read = |d: &Path| depsim::checkpoint::Checkpoint::read(&d.join("checkpoint.bin")).unwrap();
    let (ca, cb) = (read(a), read(b));
    assert_eq!(ca.header.step, cb.header.step);
    assert_eq!(ca.header.arrays, cb.header.arrays);
    assert_eq!(ca.header.run["csv"], cb.header.run["csv"]);
    assert_eq!(ca.header.run["iterations"], cb.header.run["iterations"]);
    for (name, _) in &ca.header.arrays {
        let bits = |c: &depsim::checkpoint::Checkpoint| -> Vec<u64> {
            c.array(name, None)
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert!(bits(&ca) == bits(&cb), "checkpoint array {name} differs");
    }
    ca.header.step
}

/// docs/MODEL.md section 7: a run stopped and resumed from its checkpoint gives the uninterrupted run's
/// result: trajectories, snapshots and the final state (velocity, pressure, particles,
/// potential) bit for bit. Two uninterrupted runs agree bit for bit first (the parallel
/// reductions have a fixed order), or the comparison would prove nothing.
#[test]
fn a_run_stopped_at_a_checkpoint_and_resumed_is_bit_identical_to_the_uninterrupted_run() {
    let d = scratch("resume");
    let sc = tiny_mst_cage(&d);
    stopped_at_5_and_resumed_is_the_uninterrupted_run(&d, &sc);
}

/// The same for an AC run (issue 28): the tiny cage in a conducting liquid with its
/// electrodes in quadrature and two lossy beads, the complex potential re-solved every step
/// (warm start, local correction) and the time-averaged MST force and electrorotation torque;
/// its checkpoint holds both parts of the potential.
#[test]
fn an_ac_run_stopped_at_a_checkpoint_and_resumed_is_bit_identical_to_the_uninterrupted_run() {
    let d = scratch("resume-ac");
    let sc = tiny_mst_cage(&d);
    let src = std::fs::read_to_string(&sc).unwrap();
    let mut phases = [0.0, 180.0, 90.0, 270.0].iter();
    let mut ac = String::new();
    for line in src.lines() {
        let line = match line {
            "permittivity = 1.0" => {
                "permittivity = 78.0\nconductivity = 1.0e-3\n[field]\nfrequency = 1.0e6".to_string()
            }
            "permittivity = 1.5" => "permittivity = 2.55\nconductivity = 1.0e-2".to_string(),
            l if l.starts_with("voltage = ") => {
                format!("voltage = 30.0\nphase = {:?}", phases.next().unwrap())
            }
            l => l.to_string(),
        };
        ac += &line;
        ac.push('\n');
    }
    let sc = d.join("tiny_ac.toml");
    std::fs::write(&sc, ac).unwrap();
    stopped_at_5_and_resumed_is_the_uninterrupted_run(&d, &sc);
    let s = summary_of(&d.join("split"));
    assert_eq!(s["field"]["complex"], true);
    assert_eq!(s["field"]["frequency_hz"], 1.0e6);
    assert!(s.get("mst_torque_not_applied").is_none());
    for p in s["particles"].as_array().unwrap() {
        // The bead at 1 MHz, eps 2.55, 1e-2 S/m in eps 78, 1e-3 S/m (`depsim cm`).
        let (re, im) = (p["cm_re"].as_f64().unwrap(), p["cm_im"].as_f64().unwrap());
        assert!(re > 0.0 && im < 0.0 && p["dep"] == "positive", "{p}");
        // Electrorotation about y: the quadrature field turns in the xz-plane.
        let w = p["omega"].as_array().unwrap();
        assert!(w[1].as_f64().unwrap().abs() > 0.0, "{p}");
    }
    let c = depsim::checkpoint::Checkpoint::read(&d.join("split").join("checkpoint.bin")).unwrap();
    assert!(c.has("phi_im") && c.has("mst_particles"));
}

/// Runs `sc` whole twice (the same bits) and stopped after step 5 then resumed (the same bits
/// as the whole run), in folders under `d`.
fn stopped_at_5_and_resumed_is_the_uninterrupted_run(d: &Path, sc: &Path) {
    let sc = sc.to_path_buf();
    let (whole, again, split) = (d.join("whole"), d.join("again"), d.join("split"));
    for out in [&whole, &again] {
        let o = run_into(&sc, out, &[]);
        exits_with(&o, 0);
    }
    assert_eq!(assert_same_run(&whole, &again), 12);

    // Stopped after step 5 (a checkpoint step) the way Ctrl-C stops it.
    let o = run_into(&sc, &split, &["--stop-after-step", "5"]);
    let err = exits_with(&o, 130);
    assert!(
        err.contains(&format!("depsim run --resume {}", split.display())),
        "{err}"
    );
    let s = summary_of(&split);
    assert_eq!(s["status"], "interrupted");
    assert_eq!(s["interrupted"]["step"], 5);
    assert_eq!(s["checkpoint"]["step"], 5);
    assert_eq!(s["steps"], 5);
    let csv = std::fs::read_to_string(split.join("trajectories.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + 6 * 2, "{csv}");

    let o = run(&["run", "--resume", split.to_str().unwrap(), "--quiet"]);
    exits_with(&o, 0);
    let s = summary_of(&split);
    assert_eq!(s["status"], "completed");
    assert_eq!(s["steps"], 12);
    assert_eq!(s["resumed_at_steps"], serde_json::json!([5]));
    assert_same_run(&whole, &split);
    // A complete run has nothing to resume, and says so.
    let o = run(&["run", "--resume", split.to_str().unwrap(), "--quiet"]);
    assert_eq!(o.status.code(), Some(0));
    assert!(String::from_utf8_lossy(&o.stdout).contains("nothing to resume"));
}

/// Ctrl-C itself (SIGINT) at whatever step the run is in: it finishes the step, writes the
/// checkpoint and exits with 130; the resumed run is the uninterrupted one.
#[cfg(unix)]
#[test]
fn sigint_stops_after_the_step_and_the_resumed_run_is_the_uninterrupted_one() {
    signal_stops_after_the_step("INT");
}

/// The same for SIGTERM, what a batch system sends at a job's time limit.
#[cfg(unix)]
#[test]
fn sigterm_stops_after_the_step_and_the_resumed_run_is_the_uninterrupted_one() {
    signal_stops_after_the_step("TERM");
}

/// A run sent `signal` once its trajectories are written stops after its step with its
/// checkpoint and exit status 130, and resumed is the uninterrupted run.
#[cfg(unix)]
fn signal_stops_after_the_step(signal: &str) {
    let d = scratch(&format!("sig{signal}"));
    let sc = tiny_mst_cage(&d);
    let (whole, split) = (d.join("whole"), d.join("split"));
    let o = run_into(&sc, &whole, &[]);
    exits_with(&o, 0);
    let child = depsim()
        .args([
            "run",
            sc.to_str().unwrap(),
            "--out",
            split.to_str().unwrap(),
            "--quiet",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The handler is in place before summary.json is first written; wait for step 4's output.
    let t0 = std::time::Instant::now();
    while !split.join("trajectories.csv").exists() {
        assert!(t0.elapsed().as_secs() < 60, "no output after a minute");
        std::thread::sleep(std::time::Duration::from_millis(5));
    }
    let k = Command::new("kill")
        .args([format!("-{signal}"), child.id().to_string()])
        .status()
        .unwrap();
    assert!(k.success());
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(
        o.status.code(),
        Some(130),
        "finished before the signal? {err}"
    );
    assert!(
        err.contains("finishing this step") && err.contains("--resume"),
        "{err}"
    );
    let s = summary_of(&split);
    assert_eq!(s["status"], "interrupted");
    let step = s["interrupted"]["step"].as_u64().unwrap();
    assert!((4..12).contains(&step), "stopped after step {step}");
    assert_eq!(s["checkpoint"]["step"], step);
    let o = run(&["run", "--resume", split.to_str().unwrap(), "--quiet"]);
    exits_with(&o, 0);
    assert_same_run(&whole, &split);
}

/// The cage on 16x8x16 cells with contacts early on, 100 steps of 1e-4 s: particle 0 1.6
/// barrier ranges from the wall x- below the left electrode's lower edge, drawn into the
/// barrier range of the wall by the field from step 52 (MST); particle 1 above it, pushed down
/// by an external force of 0.29 uN into the barrier range of particle 0 from step 19.
/// The MST patches, their defects and the potential's local correction near the wall all come
/// into play. Snapshots every 5 steps, checkpoints every 5.
fn contact_cage(dir: &Path) -> PathBuf {
    let path = cage_scenario(
        &dir.join("contact.toml"),
        "cage with wall and particle contacts",
        "[16, 8, 16]",
        "end = 1.0e-2",
        "every = 5\ncheckpoint_every = 5",
        &[
            cage_particle([0.2e-3, 0.25e-3, 0.30e-3], 0.0),
            cage_particle([0.2e-3, 0.25e-3, 0.58e-3], -2.9e-7),
        ],
    );
    // The push's Stokes drag speed (0.15 m/s) allows at most 1.07e-4 s a step (crates/depsim/src/limits.rs).
    let text = std::fs::read_to_string(&path).unwrap();
    std::fs::write(&path, text.replace("dt = 2.0e-4", "dt = 1.0e-4")).unwrap();
    path
}

/// Per row of a run's trajectories (0: the start) the smallest gap between a particle's surface
/// and a wall, and between two particles' surfaces [m] (all particles of radius `radius`).
fn contact_gaps(out: &Path, size: [f64; 3], radius: f64, particles: usize) -> Vec<(f64, f64)> {
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let centres: Vec<[f64; 3]> = csv
        .lines()
        .skip(1)
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
            [v[2], v[3], v[4]]
        })
        .collect();
    centres
        .chunks(particles)
        .map(|c| {
            let wall = c
                .iter()
                .flat_map(|x| (0..3).map(move |k| x[k].min(size[k] - x[k]) - radius))
                .fold(f64::INFINITY, f64::min);
            let mut pair = f64::INFINITY;
            for i in 0..c.len() {
                for j in i + 1..c.len() {
                    let d = (0..3).map(|k| (c[i][k] - c[j][k]).powi(2)).sum::<f64>();
                    pair = pair.min(d.sqrt() - 2.0 * radius);
                }
            }
            (wall, pair)
        })
        .collect()
}

/// splitmix64 from a fixed seed: the stops of the resume property test, the same every run.
struct StopPicker(u64);

impl StopPicker {
    fn pick(&mut self, candidates: &[usize], what: &str) -> usize {
        assert!(
            !candidates.is_empty(),
            "no step {what}: the scenario changed?"
        );
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        candidates[((z ^ (z >> 31)) % candidates.len() as u64) as usize]
    }
}

/// The seed of the stops (see [`resume_anywhere_is_the_uninterrupted_run`]).
const RESUME_STOP_SEED: u64 = 0x2023_0d15_ea5e;

/// Property: a run stopped at any step and resumed is the uninterrupted run, byte for byte
/// (trajectories, snapshots, pictures, summary.json without timings, the final checkpoint's
/// state). The run of [`contact_cage`] with force `force` is stopped at five steps drawn
/// from RESUME_STOP_SEED, in the phases the whole run goes through (read from its
/// trajectories): before any contact, in the barrier range of the other particle but not yet
/// of a wall, the first steps in a wall's range, at the wall, later at the wall. Each stop is
/// resumed from the stopped folder; the first four stop as Ctrl-C does (checkpoint at the
/// stop), the last as a killed run would (an output failure: the run goes on from the last
/// periodic checkpoint, retracing steps). Each session's trajectories and snapshots up to its
/// stop are the uninterrupted run's, and the end is the uninterrupted run's.
fn resume_anywhere_is_the_uninterrupted_run(force: &str) {
    let d = scratch(&format!("resume-anywhere-{force}"));
    let sc = contact_cage(&d);
    let (whole, split) = (d.join("whole"), d.join("split"));
    exits_with(&run_into(&sc, &whole, &["--force", force]), 0);
    let s = summary_of(&whole);
    let n = s["steps"].as_u64().unwrap() as usize;
    let range = s["collision_barrier"]["range_m"].as_f64().unwrap();
    assert!(
        s["collision_barrier"]["closest_approach_m"]
            .as_f64()
            .unwrap()
            < 0.5 * range
    );
    let gaps = contact_gaps(&whole, [1.0e-3, 0.5e-3, 1.0e-3], 0.1e-3, 2);
    assert_eq!(gaps.len(), n + 1);
    let first = |f: &dyn Fn(&(f64, f64)) -> bool| (1..=n).find(|&k| f(&gaps[k])).unwrap();
    let pair = first(&|g| g.1 < range);
    let wall = first(&|g| g.0 < range);
    let steps = |lo: usize, hi: usize, f: &dyn Fn(&(f64, f64)) -> bool| -> Vec<usize> {
        (lo..hi.min(n)).filter(|&k| f(&gaps[k])).collect()
    };
    let mut picker = StopPicker(RESUME_STOP_SEED);
    let stops = [
        picker.pick(&steps(1, pair, &|g| g.0 >= range), "before the contacts"),
        picker.pick(&steps(pair, wall, &|g| g.1 < range), "in the pair contact"),
        picker.pick(
            &steps(wall, wall + 4, &|g| g.0 < range),
            "as the wall comes",
        ),
        picker.pick(&steps(wall + 4, wall + 10, &|g| g.0 < range), "at the wall"),
        picker.pick(&steps(wall + 16, n, &|g| g.0 < range), "later at the wall"),
    ];
    eprintln!("{force}: stops {stops:?} (pair contact from step {pair}, wall from {wall})");
    let csv_whole = std::fs::read_to_string(whole.join("trajectories.csv")).unwrap();
    let rows = |k: usize| csv_whole.lines().take(1 + 2 * (k + 1)).collect::<Vec<_>>();
    let sc_arg = sc.to_str().unwrap().to_string();
    let split_arg = split.to_str().unwrap().to_string();
    let mut resumed_from = vec![];
    for (i, &stop) in stops.iter().enumerate() {
        let killed = i == stops.len() - 1;
        let at = stop.to_string();
        let flag = if killed {
            "--fail-output-at-step"
        } else {
            "--stop-after-step"
        };
        let mut args: Vec<&str> = if i == 0 {
            vec!["run", &sc_arg, "--out", &split_arg, "--force", force]
        } else {
            vec!["run", "--resume", &split_arg]
        };
        args.extend(["--quiet", flag, &at]);
        let o = run(&args);
        exits_with(&o, if killed { 1 } else { 130 });
        let csv = std::fs::read_to_string(split.join("trajectories.csv")).unwrap();
        // Its trajectories and snapshots so far are the uninterrupted run's.
        let same = csv.lines().collect::<Vec<_>>() == rows(stop)
            && std::fs::read_dir(&split).unwrap().all(|e| {
                let f = e.unwrap().file_name();
                !f.to_str().unwrap().ends_with(".vtu")
                    || std::fs::read(split.join(&f)).unwrap()
                        == std::fs::read(whole.join(&f)).unwrap()
            });
        assert!(
            same,
            "{force}: stops {stops:?} (pair contact from step {pair}, wall from {wall}): the session \
             resumed from {resumed_from:?} differs from the uninterrupted run by step {stop}"
        );
        let c = depsim::checkpoint::Checkpoint::read(&split.join("checkpoint.bin")).unwrap();
        // At the wall the MST force is on a refined patch, whose state the checkpoint holds.
        assert!(force != "mst" || stop < wall || c.has("patch_boxes"));
        resumed_from.push(c.header.step);
    }
    assert!(resumed_from[4] > stops[3], "{resumed_from:?} {stops:?}");
    eprintln!("{force}: resumed at steps {resumed_from:?}");
    exits_with(&run(&["run", "--resume", &split_arg, "--quiet"]), 0);
    let s = summary_of(&split);
    assert_eq!(s["resumed_at_steps"], serde_json::json!(resumed_from));
    assert_eq!(assert_same_run(&whole, &split), n);
}

#[test]
fn a_run_stopped_anywhere_through_the_contacts_resumes_bit_identically_mst() {
    resume_anywhere_is_the_uninterrupted_run("mst");
}

#[test]
fn a_run_stopped_anywhere_through_the_contacts_resumes_bit_identically_pd() {
    resume_anywhere_is_the_uninterrupted_run("pd");
}

/// `--resume` needs a checkpoint and the run's own scenario; refusals exit 2 and touch nothing.
#[test]
fn resume_without_a_checkpoint_or_with_another_scenario_is_refused() {
    let d = scratch("resume-refused");
    let sc = tiny_mst_cage(&d);
    let refused = |args: &[&str], expect: &str| {
        let o = run(args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(expect), "{args:?}: {err}");
    };
    let missing = d.join("missing");
    refused(
        &["run", "--resume", missing.to_str().unwrap()],
        "no such folder",
    );
    assert!(!missing.exists());
    let empty = d.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    std::fs::write(empty.join("notes.txt"), "mine").unwrap();
    refused(
        &["run", "--resume", empty.to_str().unwrap()],
        "no checkpoint.bin",
    );
    assert_eq!(std::fs::read_dir(&empty).unwrap().count(), 1);

    let out = d.join("out");
    let o = run_into(&sc, &out, &["--stop-after-step", "1"]);
    assert_eq!(o.status.code(), Some(130));
    let before = folder_contents(&out);
    let other = d.join("other.toml");
    let src = std::fs::read_to_string(&sc).unwrap();
    std::fs::write(&other, src.replace("end = 2.4e-3", "end = 3.0e-3")).unwrap();
    refused(
        &[
            "run",
            other.to_str().unwrap(),
            "--resume",
            out.to_str().unwrap(),
        ],
        "time.end = 0.0024 in the run, 0.003 in the file",
    );
    // The run's own scenario is accepted (checked in the first test); --out, --force and
    // --overwrite do not go with --resume.
    for extra in [["--out", "x"], ["--force", "pd"]] {
        let mut a = vec!["run", "--resume", out.to_str().unwrap()];
        a.extend_from_slice(&extra);
        refused(&a, "cannot be used with");
    }
    refused(
        &["run", "--resume", out.to_str().unwrap(), "--overwrite"],
        "cannot be used with",
    );
    // A damaged checkpoint is refused, not trusted.
    let bad = d.join("bad");
    std::fs::create_dir_all(&bad).unwrap();
    let ck = std::fs::read(out.join("checkpoint.bin")).unwrap();
    std::fs::write(bad.join("checkpoint.bin"), &ck[..ck.len() - 8]).unwrap();
    refused(
        &["run", "--resume", bad.to_str().unwrap()],
        "checkpoint.bin: truncated",
    );
    let after = folder_contents(&out);
    assert!(before == after, "a refused --resume changed the folder");
}

/// An existing output folder is left alone without --overwrite; with it, a stale checkpoint
/// of the earlier run does not survive.
#[test]
fn a_run_into_an_existing_folder_is_refused_and_the_folder_untouched() {
    let d = scratch("existing");
    let sc = tiny_mst_cage(&d);
    let out = d.join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("summary.json"), "{\"status\": \"mine\"}").unwrap();
    std::fs::write(out.join("checkpoint.bin"), "not this run's").unwrap();
    let before = folder_contents(&out);
    let o = run_into(&sc, &out, &[]);
    let err = exits_with(&o, 2);
    assert!(err.contains("--overwrite"), "{err}");
    assert!(
        folder_contents(&out) == before,
        "a refused run changed the folder"
    );
    // With --overwrite (and a failure at step 1, so no checkpoint of its own is written).
    let o = run_into(&sc, &out, &["--overwrite", "--fail-at-step", "1"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(!out.join("checkpoint.bin").exists());
    assert_eq!(summary_of(&out)["status"], "failed");
}

/// `--overwrite` removes what an earlier run wrote (its snapshots would join the new series in
/// ParaView) and leaves the user's own files.
#[test]
fn overwrite_removes_the_earlier_runs_files_and_keeps_the_others() {
    let d = scratch("overwrite");
    let sc = tiny_mst_cage(&d);
    let out = d.join("out");
    std::fs::create_dir_all(&out).unwrap();
    for f in [
        "flow_999999.vtu",
        "flow_000004.vtu.tmp",
        "flow_000003.pvtu",
        "flow_000003_0001.vtu",
        "trajectory.png",
        "flow.pvd",
    ] {
        std::fs::write(out.join(f), "from an earlier run").unwrap();
    }
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    std::fs::write(out.join("flow_final.vtu"), "mine too").unwrap();
    let o = run_into(&sc, &out, &["--overwrite"]);
    exits_with(&o, 0);
    assert!(!out.join("flow_999999.vtu").exists());
    assert!(!out.join("flow_000004.vtu.tmp").exists());
    // A run's on MPI ranks: the index and the pieces.
    assert!(!out.join("flow_000003.pvtu").exists());
    assert!(!out.join("flow_000003_0001.vtu").exists());
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "mine"
    );
    assert!(out.join("flow_final.vtu").exists());
    let pvd = std::fs::read_to_string(out.join("flow.pvd")).unwrap();
    assert!(
        pvd.contains("flow_000004.vtu") && !pvd.contains("999999"),
        "{pvd}"
    );
}

/// A scenario path that is not a regular file (a device that never ends, a FIFO that would
/// block, a folder) or is larger than 16 MiB is refused at once with exit status 2.
#[test]
fn a_scenario_that_is_not_a_small_regular_file_is_refused_at_once() {
    let d = scratch("not-a-file");
    let fifo = d.join("pipe.toml");
    let made = Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .is_ok_and(|s| s.success());
    let big = d.join("big.toml");
    std::fs::write(&big, vec![b' '; (16 << 20) + 1]).unwrap();
    let mut paths = vec![PathBuf::from("/dev/zero"), d.clone(), big];
    if made {
        paths.push(fifo);
    }
    for p in paths {
        for cmd in ["field", "run", "params"] {
            let t = std::time::Instant::now();
            let o = run(&[cmd, p.to_str().unwrap()]);
            let err = exits_with(&o, 2);
            assert!(
                err.contains("not a regular file")
                    || err.contains("a folder")
                    || err.contains("larger than 16 MiB"),
                "{cmd} {}: {err}",
                p.display()
            );
            assert!(t.elapsed().as_secs_f64() < 5.0, "{cmd} {}", p.display());
        }
    }
}

/// An output failure (a full disk) stops the run like a failed solve: the summary names the
/// output phase, and what was written before stays whole.
#[test]
fn an_output_failure_stops_the_run_and_the_summary_says_so() {
    let d = scratch("output-failed");
    let sc = tiny_mst_cage(&d);
    let out = d.join("out");
    let o = run_into(&sc, &out, &["--fail-output-at-step", "6"]);
    let err = exits_with(&o, 1);
    assert!(err.contains("step 6") && err.contains("output"), "{err}");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        stdout.contains("the run failed") && !stdout.contains("; wrote"),
        "a failed run must not end with \"wrote DIR\": {stdout}"
    );
    let s = summary_of(&out);
    assert_eq!(s["status"], "failed");
    assert_eq!(s["failed"]["step"], 6);
    assert_eq!(s["failed"]["phase"], "output");
    assert!(s["failed"]["message"]
        .as_str()
        .unwrap()
        .contains("injected output failure"));
    // trajectories.csv is complete: header and whole rows up to the failed step.
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    assert!(csv.starts_with("t,id,x,y,z"));
    assert!(csv.ends_with('\n') && csv.lines().skip(1).all(|l| l.split(',').count() == 14));
}

/// docs/MODEL.md section 7: a solver that fails stops the run with the step, phase and residual;
/// everything written so far stays complete and readable.
#[test]
fn a_failed_solve_is_reported_in_the_summary_and_the_files_stay_readable() {
    let d = scratch("failed");
    let sc = tiny_mst_cage(&d);
    let out = d.join("out");
    let o = run_into(&sc, &out, &["--fail-at-step", "7"]);
    let err = exits_with(&o, 1);
    assert!(
        err.contains("step 7") && err.contains("did not converge"),
        "{err}"
    );
    let s = summary_of(&out);
    assert_eq!(s["status"], "failed");
    let f = &s["failed"];
    assert_eq!(f["step"], 7);
    assert_eq!(f["phase"], "potential");
    assert_eq!(f["iterations"], 1);
    let r = f["residual"].as_f64().unwrap();
    assert!(r > 0.0 && r.is_finite(), "{f}");
    assert_eq!(f["last_checkpoint_step"], 5);
    assert_eq!(s["steps"], 6);
    // Steps 0 to 6, two particles, 14 numbers a row.
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 1 + 7 * 2, "{csv}");
    for r in &rows[1..] {
        let v: Vec<f64> = r.split(',').map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 14);
    }
    let c = depsim::checkpoint::Checkpoint::read(&out.join("checkpoint.bin")).unwrap();
    assert_eq!(c.header.step, 5);
    assert!(out.join("flow_000004.vtu").is_file() && out.join("flow.pvd").is_file());
}

/// `bench --step --json` prints JSON and nothing else on standard output (the runs it
/// measures say nothing there), one entry per mesh, solver and thread count, each with its
/// rounds; a bad thread count is refused naming the option.
#[test]
fn the_step_benchmark_prints_json_only_and_compares_thread_counts() {
    let o = run(&[
        "bench",
        "--step",
        "--json",
        "--steps",
        "1",
        "--cells",
        "12x6x12",
        "--threads",
        "1,2",
        "--repeat",
        "2",
    ]);
    exits_with(&o, 0);
    let v: serde_json::Value =
        serde_json::from_slice(&o.stdout).expect("stdout is JSON and nothing else");
    let entries = v.as_array().unwrap();
    assert_eq!(entries.len(), 2);
    for (e, threads) in entries.iter().zip([1, 2]) {
        assert_eq!(e["fastest"]["threads"], threads);
        assert_eq!(e["rounds"].as_array().unwrap().len(), 2);
        assert_eq!(e["fastest"]["steps"], 1);
        // Each round carries the bandwidth measured on its pool just before it.
        for r in e["rounds"].as_array().unwrap() {
            let bw = r["stream_triad_gb_s"].as_f64().expect("a triad bandwidth");
            assert!(bw.is_finite() && bw > 0.0, "{bw}");
        }
    }
    let o = run(&["bench", "--step", "--threads", "1,0"]);
    assert!(exits_with(&o, 2).contains("--threads 1,0"));
    let o = run(&["bench", "--step", "--threads", "1,2", "--repeat", "0"]);
    assert!(exits_with(&o, 2).contains("--repeat 0"));
}

/// One writer per output folder: a second run, `--resume` or `field` into a folder a run
/// holds is refused with exit 2 naming the holder's pid, and leaves the run's files alone;
/// the holder removes its lock when it ends; the lock file of a killed run is taken over with
/// a warning.
#[test]
fn a_folder_a_run_is_writing_into_is_locked_for_others() {
    let d = scratch("lock");
    let sc = tiny_mst_cage(&d);
    let text = std::fs::read_to_string(&sc)
        .unwrap()
        .replace("end = 2.4e-3", "end = 4.0e-2");
    let sc = d.join("longer.toml");
    std::fs::write(&sc, text).unwrap();
    let out = d.join("out");
    let lock = out.join(".depsim.lock");
    let mut first = depsim()
        .args([
            "run",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    // Locked, and a checkpoint there for --resume to find.
    while !(lock.exists() && out.join("checkpoint.bin").exists()) {
        assert!(
            t0.elapsed().as_secs() < 60,
            "the run never locked its folder"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let pid = first.id().to_string();
    for extra in [vec!["--overwrite"], vec!["--resume", out.to_str().unwrap()]] {
        let mut args = vec!["run"];
        if extra[0] != "--resume" {
            args.extend([sc.to_str().unwrap(), "--out", out.to_str().unwrap()]);
        }
        args.extend(extra);
        let o = run(&args);
        let err = exits_with(&o, 2);
        assert!(
            err.contains("another depsim process") && err.contains(&pid),
            "{args:?}: {err}"
        );
    }
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--overwrite",
    ]);
    assert!(exits_with(&o, 2).contains("another depsim process"));
    assert!(first.wait().unwrap().success());
    assert!(!lock.exists(), "the run removes its lock when it ends");
    assert_eq!(summary_of(&out)["status"], "completed");

    // The lock file a killed run leaves (its pid, no lock held) does not stop the next run.
    let out2 = d.join("out2");
    std::fs::create_dir_all(&out2).unwrap();
    std::fs::write(out2.join(".depsim.lock"), "4194303\n").unwrap();
    let o = run_into(&d.join("tiny.toml"), &out2, &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("took over the lock of process 4194303"),
        "{err}"
    );
    assert!(!out2.join(".depsim.lock").exists());
}

/// A time step the speed-scale check lets through (0.25 cells per step at U*) but in which the
/// particle, speeding up at the electrode edge, moves more than half a cell: the run stops
/// there as failed (phase "motion"), never "completed", and says which time step would do.
#[test]
fn a_particle_moving_more_than_half_a_cell_in_a_step_stops_the_run() {
    let d = scratch("motion");
    let src = depsim::scenario::DEFAULT_RUN_SCENARIO
        .replace("dt = 2.0e-4 ", "dt = 1.7e-3 ")
        .replace("end = 0.025 ", "end = 0.034 ");
    let sc = d.join("long_steps.toml");
    std::fs::write(&sc, src).unwrap();
    let out = d.join("out");
    let o = run_into(&sc, &out, &[]);
    let err = exits_with(&o, 1);
    assert!(
        err.contains("cells of 6.2500e-5 m in one step") && err.contains("time.dt <="),
        "{err}"
    );
    let s = summary_of(&out);
    assert_eq!(s["status"], "failed");
    assert_eq!(s["failed"]["phase"], "motion");

    // A step far too long is refused before anything runs.
    let src = depsim::scenario::DEFAULT_RUN_SCENARIO
        .replace("dt = 2.0e-4 ", "dt = 0.5 ")
        .replace("end = 0.025 ", "end = 5.0 ");
    std::fs::write(&sc, src).unwrap();
    let out = d.join("out2");
    let err = exits_with(&run_into(&sc, &out, &[]), 2);
    assert!(
        err.contains("time.dt = 5.0000e-1 s") && err.contains("72.405 cells"),
        "{err}"
    );
    assert!(!out.exists());
}

/// `depsim field` with a particle 1e-10 m from wall x- (paper mesh, a = 1.6 cells): the
/// warning names the wall and the gap, says that MST and PD disagree (opposite x components
/// here), and field.json marks the force unresolved with the nearest obstacle.
#[test]
fn field_names_what_a_particle_touches_and_flags_disagreeing_forces() {
    let d = scratch("field-near-wall");
    let src = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../scenarios/cage.toml"
    ))
    .unwrap()
    .replace(
        "center = [0.35e-3, 0.25e-3, 0.40e-3]",
        "center = [0.0500001e-3, 0.25e-3, 0.40e-3]",
    );
    let sc = d.join("near.toml");
    std::fs::write(&sc, src).unwrap();
    let out = d.join("out");
    let o = run(&[
        "field",
        sc.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("1.000e-10 m (0.000 radii) from wall x-"),
        "{err}"
    );
    assert!(err.contains("opposite signs in x"), "{err}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("field.json")).unwrap()).unwrap();
    let p = &j["particles"][0];
    assert_eq!(p["nearest"]["what"], "wall x-");
    assert_eq!(p["mst_resolved"], false);
    assert_eq!(p["warnings"].as_array().unwrap().len(), 2);
    let (fm, fd) = (&p["force_mst"], &p["force_pd"]);
    assert!(fm[0].as_f64().unwrap() * fd[0].as_f64().unwrap() < 0.0);
}

#[test]
fn a_sweep_expands_runs_resumes_collects_and_writes_a_job_array() {
    let d = scratch("sweep");
    let src = std::fs::read_to_string(small_cage(&d)).unwrap();
    let src = src
        .lines()
        .map(|l| {
            if l.starts_with("end = ") {
                "end = 4.0e-4"
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    std::fs::write(d.join("base.toml"), src).unwrap();
    let sweep = d.join("study.toml");
    std::fs::write(
        &sweep,
        "scenario = \"base.toml\"\n[grid]\n\"electrodes[0].voltage\" = [300.0, 600.0]\n\
         \"particles[*].radius\" = [5.0e-5, 6.0e-5]\n",
    )
    .unwrap();
    let out = d.join("study");
    let (s, o) = (sweep.to_str().unwrap(), out.to_str().unwrap());
    let r = run(&["sweep", s, "--out", o, "--jobs", "2"]);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        r.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&r.stderr)
    );
    assert!(
        stdout.contains("4 runs in") && stdout.contains("4 to run"),
        "{stdout}"
    );
    let manifest = std::fs::read_to_string(out.join("manifest.jsonl")).unwrap();
    let lines: Vec<serde_json::Value> = manifest
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    assert_eq!(lines[3]["run"], "run-0003");
    assert_eq!(lines[3]["parameters"]["electrodes[0].voltage"], 600.0);
    assert_eq!(lines[3]["parameters"]["particles[*].radius"], 6.0e-5);
    assert!(lines[0]["git_commit"]
        .as_str()
        .is_some_and(|c| !c.is_empty()));
    let sc = depsim::scenario::Scenario::from_file(&out.join("run-0002/scenario.toml")).unwrap();
    assert_eq!(
        (sc.electrodes[0].voltage, sc.electrodes[1].voltage),
        (600.0, 518.0)
    );
    assert_eq!(sc.particles[0].radius, 5.0e-5);
    for i in 0..4 {
        let j: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.join(format!("run-{i:04}/summary.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(j["status"], "completed", "run {i}");
    }
    // Started again: nothing to do; with one run's folder gone: that run only.
    let r = run(&["sweep", s, "--out", o]);
    assert!(String::from_utf8_lossy(&r.stdout).contains("4 completed, 0 to run"));
    std::fs::remove_dir_all(out.join("run-0001")).unwrap();
    let r = run(&["sweep", s, "--out", o]);
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert!(
        r.status.success() && stdout.contains("3 completed, 1 to run"),
        "{stdout}"
    );
    assert!(stdout.contains("run-0001: completed"), "{stdout}");
    // Collected: one row per run and particle, the parameters beside the fate.
    let r = run(&["sweep", "--collect", o]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let csv = std::fs::read_to_string(out.join("sweep.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(
        rows[0],
        "run,electrodes[0].voltage,particles[*].radius,status,particle,fate,arrival_time_s,x,y,z"
    );
    assert_eq!(rows.len(), 5, "{csv}");
    assert!(
        rows[4].starts_with("run-0003,600.0,0.00006,completed,0,still moving,,"),
        "{csv}"
    );
    // A job array instead.
    let r = run(&["sweep", s, "--out", o, "--slurm"]);
    assert!(r.status.success());
    let script = std::fs::read_to_string(out.join("sweep.slurm")).unwrap();
    assert!(
        script.contains("#SBATCH --array=0-3") && script.contains("--task"),
        "{script}"
    );
    // Another sweep into that folder, and a key past the scenario's list: refused, exit 2.
    std::fs::write(
        &sweep,
        "scenario = \"base.toml\"\n[grid]\n\"particles[3].radius\" = [5.0e-5]\n",
    )
    .unwrap();
    let r = run(&["sweep", s, "--out", d.join("other").to_str().unwrap()]);
    assert_eq!(r.status.code(), Some(2));
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(
        e.contains("particles[3].radius") && e.contains("index 3"),
        "{e}"
    );
    assert!(!d.join("other").exists());
    std::fs::write(
        &sweep,
        "scenario = \"base.toml\"\n[grid]\n\"field.frequenzy\" = [0.0]\n",
    )
    .unwrap();
    let r = run(&["sweep", s, "--out", o]);
    assert_eq!(r.status.code(), Some(2));
    let e = String::from_utf8_lossy(&r.stderr);
    assert!(e.contains("frequenzy"), "{e}");
}

/// A through-flow channel (`[inflow]`, issue 29): two beads over a floor array, MST; the one
/// next to the outlet leaves after a few steps with its fate and time in summary.json and no
/// csv rows after it; the run stopped after the departure (step 8) and resumed, and one
/// stopped before it (step 2), are the uninterrupted run bit for bit.
#[test]
fn a_particle_leaves_through_the_outlet_and_the_resumed_run_is_the_uninterrupted_one() {
    let d = scratch("inflow");
    let sc = d.join("channel.toml");
    std::fs::write(&sc, include_str!("data/tiny_channel.toml")).unwrap();
    let (whole, again) = (d.join("whole"), d.join("again"));
    for out in [&whole, &again] {
        exits_with(&run_into(&sc, out, &[]), 0);
    }
    assert_eq!(assert_same_run(&whole, &again), 12);
    let s = summary_of(&whole);
    let p = &s["particles"][0];
    let fate = p["fate"].as_str().unwrap();
    assert!(fate.starts_with("left through x+ at t = "), "{fate}");
    assert_eq!(p["fate_detail"]["kind"], "left");
    let t_left = p["fate_detail"]["time"].as_f64().unwrap();
    assert!(t_left > 0.0 && t_left < 0.008, "{t_left}");
    assert_eq!(s["particles"][1]["fate"], "still moving");
    assert_eq!(s["inflow"]["outlet"], "x+");
    let q = s["inflow"]["flow_rate"].as_f64().unwrap();
    assert!((q - 4.0e-11).abs() < 1e-24, "{q}");
    // Particle 0's rows stop at the step before it left; particle 1 has every step's.
    let csv = std::fs::read_to_string(whole.join("trajectories.csv")).unwrap();
    let rows = |id: &str| {
        csv.lines()
            .skip(1)
            .filter(|l| l.split(',').nth(1) == Some(id))
            .map(|l| l.split(',').next().unwrap().parse::<f64>().unwrap())
            .collect::<Vec<f64>>()
    };
    let (r0, r1) = (rows("0"), rows("1"));
    assert_eq!(r1.len(), 13);
    assert!(r0.len() < 9, "{}", r0.len());
    assert!(*r0.last().unwrap() < t_left, "{r0:?} {t_left}");
    for stop in ["2", "8"] {
        let split = d.join(format!("split{stop}"));
        exits_with(&run_into(&sc, &split, &["--stop-after-step", stop]), 130);
        let o = run(&["run", "--resume", split.to_str().unwrap(), "--quiet"]);
        exits_with(&o, 0);
        assert_same_run(&whole, &split);
    }
    // A stream of five through `[[injections]]` (every 4 ms from 2 ms) next to the inlet:
    // the first enters at t = 2 ms with the next id and its label; the later ones wait while
    // it is in their place (the stream is denser than the flow carries it away), counted in
    // the summary; stopped after the entry (step 5) and resumed: the same run.
    let src = std::fs::read_to_string(&sc).unwrap().replace(
        "[time]",
        "[[injections]]\ntime = 0.002\nperiod = 0.004\ncount = 5\n[injections.particle]\n\
         center = [0.04e-3, 0.1e-3, 0.08e-3]\nradius = 0.02e-3\npermittivity = 2.0\n\
         population = \"stream\"\n[time]",
    );
    let sc = d.join("stream.toml");
    std::fs::write(&sc, src).unwrap();
    let whole = d.join("stream_whole");
    exits_with(&run_into(&sc, &whole, &[]), 0);
    let s = summary_of(&whole);
    let p = &s["particles"][2];
    assert_eq!(p["population"], "stream");
    assert_eq!(p["entered_at"], 0.002);
    assert_eq!(s["injections"]["entered"], 1);
    assert_eq!(s["injections"]["pending"], 4);
    assert!(
        s["injections"]["waited_steps"].as_u64().unwrap() > 0,
        "{}",
        s["injections"]
    );
    let split = d.join("stream_split");
    exits_with(&run_into(&sc, &split, &["--stop-after-step", "5"]), 130);
    exits_with(
        &run(&["run", "--resume", split.to_str().unwrap(), "--quiet"]),
        0,
    );
    assert_same_run(&whole, &split);
}
