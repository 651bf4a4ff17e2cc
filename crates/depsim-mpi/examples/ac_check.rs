//! The complex (AC) potential with lossy particles on MPI ranks against the serial solver,
//! under `mpirun -n P`: the potential of `SCENARIO` (an AC field with particles) solved on
//! the ranks (`DistributedAcPotential`) and by the serial `AcElectrostatics` on every rank,
//! both from cold to `rtol`, then its particles moved in `MOVES` steps of 0.3 of a cell along
//! the slab axis (across the cuts between the slabs) and 0.1 of a cell across it
//! (`set_particles` on both) and re-solved warm. At every position both parts must agree at
//! every owned node to `bound` of the largest |phi|. Rank 0 prints the largest differences
//! and the GMRES iterations of both.
//!
//! `ac_check SCENARIO [moves] [rtol] [bound]` (defaults 4, 1e-12 and 1e-9).

use depsim::electrostatics::{scenario_lossy_spheres, AcElectrostatics, PotentialOptions};
use depsim::scenario::Scenario;
use depsim_mpi::ac::DistributedAcPotential;
use depsim_mpi::potential::SlabComm;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .expect("ac_check SCENARIO [moves] [rtol] [bound]");
    let moves: usize = args.get(1).map_or(4, |a| a.parse().expect("a count"));
    let rtol: f64 = args.get(2).map_or(1e-12, |a| a.parse().expect("a number"));
    let bound: f64 = args.get(3).map_or(1e-9, |a| a.parse().expect("a number"));
    let universe = mpi::initialize().expect("MPI");
    let mut comm = SlabComm::new(&universe.world());
    let (rank, size) = comm.rank_size();
    let mut sc = Scenario::from_toml_str(&std::fs::read_to_string(path).expect("the scenario"))
        .expect("a scenario");
    assert!(!sc.particles.is_empty(), "{path}: no particles");
    let opts = PotentialOptions {
        rtol,
        max_iter: 2000,
        ..PotentialOptions::default()
    };
    let mut serial = AcElectrostatics::for_scenario(&sc, opts.clone()).expect("the serial set-up");
    let mut dist =
        DistributedAcPotential::for_scenario(&sc, opts, &mut comm).expect("the distributed set-up");
    let axis = dist.sum.slab.axis;
    let h: Vec<f64> = (0..3)
        .map(|k| sc.domain.size[k] / sc.domain.cells[k] as f64)
        .collect();
    let across = (axis + 1) % 3;
    let mut worst = 0.0f64;
    let mut rows_changed = 0usize;
    for step in 0..=moves {
        if step > 0 {
            for p in &mut sc.particles {
                let sign = if ((step - 1) / 2) % 2 == 0 { 1.0 } else { -1.0 };
                p.center[axis] += sign * 0.3 * h[axis];
                p.center[across] += 0.1 * h[across];
            }
            let centres: Vec<[f64; 3]> = sc.particles.iter().map(|p| p.center).collect();
            let spheres = scenario_lossy_spheres(&sc, &centres);
            serial.set_particles(&spheres).expect("the serial move");
            rows_changed += dist
                .set_particles(&spheres, &mut comm)
                .expect("the distributed move");
        }
        let s = serial.solve(step > 0).expect("the serial solve");
        let d = dist
            .solve(&mut comm, step > 0)
            .expect("the distributed solve");
        let slab = &dist.sum.slab;
        let (mut diff, mut max) = (0.0f64, 0.0f64);
        for l in dist.sum.owned_runs().iter().cloned().flatten() {
            let g = slab.global_node(l);
            diff = diff
                .max((dist.phi_re[l] - serial.phi_re[g]).abs())
                .max((dist.phi_im[l] - serial.phi_im[g]).abs());
            max = max.max(serial.phi_re[g].hypot(serial.phi_im[g]));
        }
        let rel = comm.max(diff) / comm.max(max);
        worst = worst.max(rel);
        if rank == 0 {
            println!(
                "{size} ranks, {}: phi within {rel:.2e} of max |phi| ({} distributed GMRES \
                 iterations, {} serial)",
                if step == 0 {
                    "cold".to_string()
                } else {
                    format!("move {step}")
                },
                d.iterations,
                s.iterations
            );
        }
    }
    let rows = comm.max(rows_changed as f64);
    if rank == 0 {
        println!(
            "{size} ranks: {moves} moves ({rows} rows changed on the busiest rank), phi within \
             {worst:.2e} (bound {bound:e})"
        );
    }
    assert!(
        moves == 0 || rows > 0.0,
        "no row changed: the particles did not move"
    );
    assert!(worst <= bound, "phi differs by {worst:e} > {bound:e}");
}
