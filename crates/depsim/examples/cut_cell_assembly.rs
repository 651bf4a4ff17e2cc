//! The potential's assembly against the particle count: N particles of radius 0.01 mm (0.64
//! cells) placed at random (fixed seed, centres at least 0.022 mm apart) in the DEP cage at
//! 64x32x64 cells; prints the assembly's seconds and the whole set-up's. The cut cells'
//! assembly looks at each cell's own spheres alone (`electrostatics::spheres_by_cell`), so
//! its cost grows linearly with N (docs/BENCHMARKS.md, "Cut-cell assembly").
//!
//! `RAYON_NUM_THREADS=1 cargo run --release -p depsim --example cut_cell_assembly -- 4000`

use depsim::electrostatics::{Electrostatics, PotentialOptions};
use depsim::scenario::{Scenario, DEFAULT_FIELD_SCENARIO};

fn main() {
    let n: usize = match std::env::args().nth(1).map(|a| a.parse()) {
        Some(Ok(n)) => n,
        _ => {
            eprintln!("usage: cut_cell_assembly N (the particle count, an integer >= 0)");
            std::process::exit(2);
        }
    };
    let mut sc = Scenario::from_toml_str(DEFAULT_FIELD_SCENARIO).expect("the embedded scenario");
    sc.domain.cells = [64, 32, 64];
    let template = sc.particles[0].clone();
    sc.particles.clear();
    // Seeded: the same positions on every machine.
    let mut lcg = depsim::linalg::Lcg::new(0);
    let mut uniform = || lcg.uniform();
    let mut centres: Vec<[f64; 3]> = vec![];
    let min2 = 0.022e-3f64 * 0.022e-3;
    while centres.len() < n {
        let c = [
            0.05e-3 + 0.9e-3 * uniform(),
            0.05e-3 + 0.4e-3 * uniform(),
            0.05e-3 + 0.9e-3 * uniform(),
        ];
        if centres
            .iter()
            .all(|q| (0..3).map(|i| (c[i] - q[i]).powi(2)).sum::<f64>() > min2)
        {
            centres.push(c);
        }
    }
    for c in centres {
        let mut p = template.clone();
        p.center = c;
        p.radius = 0.01e-3;
        sc.particles.push(p);
    }
    let t = std::time::Instant::now();
    let es = match Electrostatics::for_scenario(&sc, PotentialOptions::default()) {
        Ok(es) => es,
        Err(e) => {
            eprintln!("set-up failed: {e}");
            std::process::exit(1);
        }
    };
    println!(
        "{n} particles: assembly {:.3} s, set-up {:.3} s",
        es.setup.assembly,
        t.elapsed().as_secs_f64()
    );
}
