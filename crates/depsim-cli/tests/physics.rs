//! Short coarse runs of the whole simulation (`depsim run`; the MST force on 16x8x16 cells, the
//! sorter the point dipole on 40x8x8) that must
//! show the paper's qualitative physics (issue 5): a pDEP particle in the DEP cage goes to the
//! nearest electrode edge, an nDEP particle to the cage centre, and a pDEP pair attracts when in
//! line with the field and repels side by side (here in a uniform field between two full-wall
//! electrodes, where the DEP force vanishes and only the particles' interaction is left: in
//! the cage at these resolutions the DEP force separating the pair wins, see
//! docs/RESULTS.md), a particle at the wall stays at rest, and the coarse cell sorter holds the
//! viable cell and carries the heat-treated one out. About two and a half minutes in all.

use std::path::{Path, PathBuf};
use std::process::Command;

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("depsim-physics-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Per particle, (t, x, z) at every step.
type Tracks = Vec<Vec<(f64, f64, f64)>>;

/// Runs the scenario text and returns the output folder and the tracks.
fn run(name: &str, scenario: &str) -> (PathBuf, Tracks) {
    let d = scratch(name);
    let sc = d.join("s.toml");
    std::fs::write(&sc, scenario).unwrap();
    let out = d.join("out");
    let o = Command::new(env!("CARGO_BIN_EXE_depsim"))
        .args([
            "run",
            sc.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--quiet",
        ])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(0),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let mut tracks: Tracks = Vec::new();
    for line in csv.lines().skip(1) {
        let v: Vec<f64> = line.split(',').map(|x| x.parse().unwrap()).collect();
        let id = v[1] as usize;
        if tracks.len() <= id {
            tracks.resize(id + 1, Vec::new());
        }
        tracks[id].push((v[0], v[2], v[4]));
    }
    (out, tracks)
}

fn summary(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

/// The embedded default run's cage (16x8x16, V = 518 V) with one particle.
fn cage_one(eps_p: f64, dt: f64, end: f64) -> String {
    let base = include_str!("../../../scenarios/run_default.toml");
    let i = base.find("[[particles]]").unwrap();
    format!(
        "{}[[particles]]\ncenter = [0.30e-3, 0.25e-3, 0.38e-3]\nradius = 0.1e-3\ndensity = 1000.0\n\
         permittivity = {eps_p}\n\n[time]\ndt = {dt:e}\nend = {end:e}\n\n[solver]\nforce = \"mst\"\n\n\
         [output]\nevery = 1000\n",
        &base[..i]
    )
}

#[test]
fn pdep_particle_in_the_cage_goes_to_the_nearest_electrode_edge() {
    // Starts left of and below the centre: the nearest edge is the lower edge of the left
    // electrode (x = 0, z = 0.25 mm). 50 steps of 0.4 ms.
    let (out, t) = run("pdep", &cage_one(1.5, 4e-4, 0.02));
    let s = summary(&out);
    let fate = s["particles"][0]["fate"].as_str().unwrap();
    assert!(fate.contains("electrodes[0] lower z edge"), "{fate}");
    let (_, x, z) = *t[0].last().unwrap();
    // At the wall (centre one radius from it, within the barrier range of a cell) and within
    // two radii of the edge.
    assert!(x < 0.1e-3 + 0.0625e-3 + 1e-9, "x = {x:e}");
    assert!((z - 0.25e-3).abs() < 0.2e-3, "z = {z:e}");
}

#[test]
fn ndep_particle_in_the_cage_goes_to_the_centre() {
    let (_, t) = run("ndep", &cage_one(0.2, 4e-4, 0.016));
    let d = |p: &(f64, f64, f64)| ((p.1 - 0.5e-3).powi(2) + (p.2 - 0.5e-3).powi(2)).sqrt();
    let d0 = d(&t[0][0]);
    let dmin = t[0].iter().map(d).fold(f64::INFINITY, f64::min);
    let dend = d(t[0].last().unwrap());
    println!("distance to the centre: start {d0:e}, closest {dmin:e}, end {dend:e} m");
    assert!(
        dmin < 0.1 * d0 && dend < 0.15 * d0,
        "start {d0:e} closest {dmin:e} end {dend:e}"
    );
}

/// Two particles eps_p = 4 between full-wall electrodes on x- (+518 V) and x+ (-518 V).
fn uniform_pair(p: [(f64, f64); 2]) -> String {
    let mut s = String::from(
        "title = \"pair in a uniform field\"\n[domain]\nsize = [1.0e-3, 0.5e-3, 1.0e-3]\ncells = [16, 8, 16]\n\
         [fluid]\ndensity = 1000.0\nviscosity = 1.0e-3\npermittivity = 1.0\n\
         [[electrodes]]\nwall = \"x-\"\nvoltage = 518.0\n[[electrodes]]\nwall = \"x+\"\nvoltage = -518.0\n",
    );
    for (x, z) in p {
        s += &format!(
            "[[particles]]\ncenter = [{x:e}, 0.25e-3, {z:e}]\nradius = 0.1e-3\ndensity = 1000.0\npermittivity = 4.0\n"
        );
    }
    s + "[time]\ndt = 2.0e-4\nend = 2.0e-3\n[solver]\nforce = \"mst\"\n[output]\nevery = 100\n"
}

fn distances(t: &Tracks) -> (f64, f64) {
    let d = |k: usize| ((t[1][k].1 - t[0][k].1).powi(2) + (t[1][k].2 - t[0][k].2).powi(2)).sqrt();
    (d(0), d(t[0].len() - 1))
}

#[test]
fn pdep_pair_attracts_in_line_with_the_field_and_repels_side_by_side() {
    let (_, t) = run(
        "inline",
        &uniform_pair([(0.33e-3, 0.5e-3), (0.67e-3, 0.5e-3)]),
    );
    let (d0, d1) = distances(&t);
    println!("in line: centre distance {d0:e} -> {d1:e} m");
    assert!(d1 < d0 - 2e-6, "in line: {d0:e} -> {d1:e}");
    let (_, t) = run(
        "side",
        &uniform_pair([(0.5e-3, 0.33e-3), (0.5e-3, 0.67e-3)]),
    );
    let (d0, d1) = distances(&t);
    println!("side by side: centre distance {d0:e} -> {d1:e} m");
    assert!(d1 > d0 + 0.5e-6, "side by side: {d0:e} -> {d1:e}");
}

/// A pDEP particle that has reached the wall and the electrode edge stays there: the default
/// run continued to 0.08 s settles (speed 35 % of U* = 9.05e-3 m/s at 0.02 s, 1.1 % at 0.04 s)
/// and keeps the particle's speed under 1 % of U* over its last 0.02 s, its position still to
/// 1e-3 of a radius. (The surface-integral MST force made a sawtooth of +-0.5 mm/s there, 5 %
/// of U*, with a period of about 2.5 ms.)
#[test]
fn a_particle_at_the_wall_comes_to_rest_without_a_sawtooth() {
    let src = depsim::scenario::DEFAULT_RUN_SCENARIO.replace("end = 0.025 ", "end = 0.08 ");
    let (out, _) = run("rest-at-wall", &src);
    let csv = std::fs::read_to_string(out.join("trajectories.csv")).unwrap();
    let rows: Vec<Vec<f64>> = csv
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    let late: Vec<&Vec<f64>> = rows.iter().filter(|r| r[0] >= 0.06 - 1e-12).collect();
    assert!(late.len() >= 100, "{} rows after t = 0.06 s", late.len());
    let u_star = 9.051e-3;
    let fastest = late
        .iter()
        .map(|r| (r[5] * r[5] + r[6] * r[6] + r[7] * r[7]).sqrt())
        .fold(0.0, f64::max);
    assert!(
        fastest < 0.01 * u_star,
        "speed up to {fastest:e} m/s = {:.2} % of U* at the wall",
        100.0 * fastest / u_star
    );
    let (first, last) = (late[0], late[late.len() - 1]);
    let moved = ((last[2] - first[2]).powi(2) + (last[4] - first[4]).powi(2)).sqrt();
    assert!(
        moved < 1e-3 * 1e-4,
        "moved {moved:e} m over the last 0.02 s"
    );
    assert!(summary(&out)["particles"][0]["fate"]
        .as_str()
        .unwrap()
        .contains("at wall x-"));
}

/// The coarse cell sorter (scenarios/separation_coarse.toml, about a minute): at 10 MHz,
/// between the two yeasts' crossovers, the viable cell (positive DEP) is held at a strip edge
/// of the floor array and the heat-treated one (negative DEP) is carried out through the
/// outlet; the summary's per-population tally says so.
#[test]
fn the_coarse_sorter_holds_the_viable_cell_and_carries_the_heat_treated_one_out() {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenarios/separation_coarse.toml"),
    )
    .unwrap();
    let (out, tracks) = run("sorter", &text);
    let s = summary(&out);
    let pops = s["populations"].as_array().unwrap();
    let tally = |name: &str, key: &str| {
        pops.iter()
            .find(|p| p["population"] == name)
            .unwrap_or_else(|| panic!("no population {name} in {pops:?}"))[key]
            .as_u64()
            .unwrap()
    };
    assert_eq!(tally("viable", "held_at_electrodes"), 1, "{pops:?}");
    assert_eq!(tally("heat-treated", "left_through_outlet"), 1, "{pops:?}");
    // The viable cell ends on the floor at a strip edge (x = 30, 40, ..., 80 um), at rest.
    let p0 = &s["particles"][0];
    assert_eq!(p0["fate_detail"]["kind"], "at_wall", "{p0}");
    let (x, z) = (tracks[0].last().unwrap().1, tracks[0].last().unwrap().2);
    let to_edge = (0..6)
        .map(|k| (x - (30e-6 + 10e-6 * k as f64)).abs())
        .fold(f64::INFINITY, f64::min);
    assert!(
        to_edge < 4e-6 && z < 6e-6,
        "viable cell at x = {x:e}, z = {z:e}"
    );
    // The heat-treated one rose above mid-height before it left, and its rows stop there.
    let zmax = tracks[1].iter().map(|r| r.2).fold(0.0, f64::max);
    assert!(zmax > 11e-6, "heat-treated cell's highest z {zmax:e}");
    let t_left = s["particles"][1]["fate_detail"]["time"].as_f64().unwrap();
    assert!(tracks[1].last().unwrap().0 <= t_left, "rows after it left");
}
